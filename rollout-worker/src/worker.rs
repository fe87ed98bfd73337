//! The worker core: a [`VecEnv`] driven by a local copy of the actor (one batched forward for
//! all instances) plus per-instance exploration noise, producing blocks of transitions stamped
//! with the policy version that chose them.

use candle_core::Result as CandleResult;
use crl_shared::controller::{Controller, JacobianBaseline};
use crl_shared::env::Status;
use crl_shared::inference::{DenseKernel, MlpInference};
use crl_shared::kinematics::SECTIONS;
use crl_shared::network::MlpWeights;
use crl_shared::oracle::OracleController;
use crl_shared::shield::shield_action;
use crl_shared::vec_env::{VecEnv, VecStep};
use crl_shared::{EnvConfig, EnvError, Scenario};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::noise::{ActionNoise, NoiseConfig};

/// How a worker acts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerConfig {
    /// Environment instances this worker steps together.
    pub num_envs: usize,
    /// Exploration noise.
    pub noise: NoiseConfig,
    /// Env steps (summed over instances) with uniform random actions before the actor acts
    /// (the warm-up of SB3's `learning_starts` / TD3's start steps).
    pub random_steps: u64,
    /// Env steps (summed over instances, after the random ones) acted by the classical
    /// baseline controller plus the exploration noise: demonstrations for the replay and for
    /// behaviour cloning (0: none, the paper's setting).
    pub demo_steps: u64,
    /// Who acts during the demonstration phase.
    pub demonstrator: Demonstrator,
    /// The oracle's parameters when it demonstrates.
    pub oracle: crl_shared::oracle::OracleConfig,
    /// Ask the demonstrator for its action at every state the worker visits, whoever acts, and
    /// send it with the transition (`TransitionBlock::labels`): the expert labels of DAgger
    /// (Ross et al. 2011). The labels are teaching signal only; they never drive the env.
    pub label_actions: bool,
    /// With the oracle demonstrating or labelling, solve each instance's next episode's grid on
    /// another thread while the episode before it runs
    /// ([`crl_shared::oracle::OracleController::solve_ahead`]). The labels are the same either
    /// way; off, every solve runs in the step that needs it.
    pub solve_ahead: bool,
    /// Send each label as the action the robot would apply ([`crl_shared::Env::applied_action`]):
    /// a component pushing a curvature past its limit is cut to what reaches the limit. The
    /// robot moves the same either way; the student is not asked to push against a wall.
    pub applied_labels: bool,
    /// Act with the actor's weights rounded to f16 where the processor has F16C and AVX-512 or
    /// AVX2 ([`DenseKernel::HALF`]), with actions that differ from the f32 ones by a few 1e-3
    /// (at most 5.0e-3 along the committed policies' episodes).
    /// It pays with one instance per worker and many steps per published actor: 1.2-1.8x as fast
    /// as f32 at batch 1, no faster from batch 8, and each new actor's f16 copy costs about
    /// 200-250 us (docs/learner.md, sessions 22-23). Elsewhere, and always in evaluation and the
    /// policy server, f32.
    pub half_weights: bool,
    /// Put a one-step safety shield ([`crl_shared::shield`]) keeping this many metres beyond
    /// the collision distance in front of the actor's (noisy) actions; unset, none. With DAgger
    /// labels, the student then keeps going where it would have collided, and its teacher
    /// labels the states along the obstacles it would not otherwise reach. Acting only; the
    /// policy learns nothing of the shield, and evaluation runs it bare unless asked.
    pub shield: Option<f64>,
}

/// The controller that demonstrates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Demonstrator {
    /// The damped least-squares baseline (`crl simulate --policy baseline`).
    #[default]
    Baseline,
    /// The grid-search oracle (`crl simulate --policy oracle`); it sees the obstacles, so it is a
    /// teacher at training time only, never part of the trained policy.
    Oracle,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            num_envs: 1,
            noise: NoiseConfig::default(),
            random_steps: 0,
            demo_steps: 0,
            demonstrator: Demonstrator::Baseline,
            oracle: Default::default(),
            label_actions: false,
            solve_ahead: true,
            applied_labels: false,
            half_weights: false,
            shield: None,
        }
    }
}

impl WorkerConfig {
    /// The kernel the actor runs on: f16 weights where asked for and available, else the
    /// fastest f32 one.
    pub fn inference_kernel(&self) -> DenseKernel {
        match (self.half_weights, DenseKernel::best_half()) {
            (true, Some(half)) => half,
            _ => DenseKernel::best(),
        }
    }
}

/// A block of transitions from one step of every instance, row-major per field.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TransitionBlock {
    /// Worker that produced it.
    pub worker_id: u64,
    /// Policy version that chose these actions (0 = random warm-up or the initial actor).
    pub policy_version: u64,
    /// Episode id (per worker) of each row.
    pub episode_ids: Vec<u64>,
    /// `(n, obs_dim)`.
    pub obs: Vec<f32>,
    /// `(n, 3)`, after noise and clipping: what the environment executed.
    pub actions: Vec<f32>,
    /// `(n,)`.
    pub rewards: Vec<f32>,
    /// `(n, obs_dim)`.
    pub next_obs: Vec<f32>,
    /// `(n,)`: the successor is terminal (success or collision).
    pub terminal: Vec<bool>,
    /// `(n,)`: the episode was cut by the step cap.
    pub truncated: Vec<bool>,
    /// `(n, 3)`: the demonstrator's own action at `obs` (before noise) when it was asked (the
    /// demonstration phase, or every step with `label_actions`), else empty.
    pub labels: Vec<f32>,
}

impl TransitionBlock {
    /// Rows in the block.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// A finished training episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeSummary {
    /// Worker that ran it.
    pub worker_id: u64,
    /// Episode id within the worker.
    pub episode_id: u64,
    /// Undiscounted return.
    pub episode_return: f64,
    /// Steps.
    pub length: u32,
    /// How it ended.
    pub status: Status,
}

/// The mutable state of a [`RolloutWorker`] other than its actor weights, for checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerState {
    /// The environments.
    pub envs: crl_shared::vec_env::VecEnvState,
    /// Noise process state per instance.
    pub noise: Vec<Vec<f64>>,
    /// Action RNG.
    pub rng: crl_shared::seeds::RngState,
    /// Env steps taken.
    pub env_steps: u64,
    /// Next episode id to hand out.
    pub next_episode_id: u64,
    /// Episode id per instance.
    pub episode_ids: Vec<u64>,
    /// Return so far per instance.
    pub returns: Vec<f64>,
    /// Length so far per instance.
    pub lengths: Vec<u32>,
    /// Policy version acting.
    pub version: u64,
}

/// Runs environment instances with the newest policy it has been given.
pub struct RolloutWorker {
    id: u64,
    cfg: WorkerConfig,
    /// `cfg.inference_kernel()`, chosen once.
    kernel: DenseKernel,
    envs: VecEnv,
    actor: MlpInference,
    /// The rest of an ensemble whose mean action the worker takes ([`Self::set_ensemble`]);
    /// empty: the actor alone.
    ensemble_rest: Vec<MlpInference>,
    version: u64,
    noise: Vec<ActionNoise>,
    rng: ChaCha8Rng,
    env_steps: u64,
    next_episode_id: u64,
    episode_ids: Vec<u64>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    actions: Vec<f32>,
    step_out: VecStep,
    baseline: JacobianBaseline,
    oracle: OracleController,
}

impl RolloutWorker {
    /// A worker with `cfg.num_envs` instances seeded from `(run_seed, id)`, acting with `actor`
    /// (version 0) until a newer policy arrives.
    pub fn new(
        id: u64,
        env: &EnvConfig,
        scenario: &Scenario,
        cfg: WorkerConfig,
        actor: MlpInference,
        run_seed: u64,
    ) -> std::result::Result<Self, EnvError> {
        Self::mixed(id, env, std::slice::from_ref(scenario), cfg, actor, run_seed)
    }

    /// [`Self::new`] across several scenarios, instance `i` running `scenarios[i % len]`
    /// ([`VecEnv::mixed`]).
    pub fn mixed(
        id: u64,
        env: &EnvConfig,
        scenarios: &[Scenario],
        cfg: WorkerConfig,
        actor: MlpInference,
        run_seed: u64,
    ) -> std::result::Result<Self, EnvError> {
        let n = cfg.num_envs;
        let oracle = OracleController::new(cfg.oracle);
        let envs = VecEnv::mixed(env, scenarios, n, run_seed, id << 32)?;
        let noise = (0..n).map(|_| ActionNoise::new(cfg.noise, SECTIONS)).collect();
        let rng = ChaCha8Rng::seed_from_u64(crl_shared::seeds::mix(run_seed ^ crl_shared::seeds::mix(id ^ 0x5eed)));
        let mut worker = Self {
            id,
            kernel: cfg.inference_kernel(),
            cfg,
            envs,
            actor,
            ensemble_rest: Vec::new(),
            version: 0,
            noise,
            rng,
            env_steps: 0,
            next_episode_id: n as u64,
            episode_ids: (0..n as u64).collect(),
            returns: vec![0.0; n],
            lengths: vec![0; n],
            actions: vec![0.0; n * SECTIONS],
            step_out: VecStep::default(),
            baseline: JacobianBaseline::default(),
            oracle,
        };
        worker.solve_every_instance_ahead(true)?;
        Ok(worker)
    }

    /// Whether the oracle will be asked again, and its grids are to be solved ahead.
    fn solves_ahead(&self) -> bool {
        self.cfg.solve_ahead
            && self.cfg.demonstrator == Demonstrator::Oracle
            && (self.cfg.label_actions || self.env_steps < self.cfg.random_steps + self.cfg.demo_steps)
    }

    /// Queues the oracle grid of every instance's next episode, and of the current one when it
    /// is at its start (`current`).
    fn solve_every_instance_ahead(&mut self, current: bool) -> std::result::Result<(), EnvError> {
        if !self.solves_ahead() {
            return Ok(());
        }
        for (i, env) in self.envs.envs().iter().enumerate() {
            if current {
                self.oracle.solve_ahead(i, env.config(), env.episode().clone());
            }
            self.oracle.solve_ahead(i, env.config(), self.envs.upcoming_episode(i)?);
        }
        Ok(())
    }

    /// Switches to a newer policy; an older or equal version is ignored.
    pub fn set_policy(&mut self, weights: &MlpWeights, version: u64) -> std::result::Result<bool, String> {
        if version <= self.version {
            return Ok(false);
        }
        if weights.spec != *self.actor.spec() {
            return Err(format!("policy version {version} has a different network shape than this worker's actor"));
        }
        self.actor = MlpInference::from_weights(weights)?;
        self.ensemble_rest.clear();
        self.version = version;
        Ok(true)
    }

    /// Switches to a newer actor network handed over in-process (local mode); an older or equal
    /// version is ignored.
    pub fn set_actor(&mut self, actor: MlpInference, version: u64) {
        self.set_ensemble(vec![actor], version);
    }

    /// Switches to a newer ensemble handed over in-process: the worker acts with the mean of
    /// `members`' actions, summed in their order as [`crl_shared::controller::MeanAction`] sums
    /// them, so it takes the action an evaluation of the same members takes. The first member
    /// is [`Self::actor`]. An older or equal version, or a member of another shape, is ignored.
    pub fn set_ensemble(&mut self, members: Vec<MlpInference>, version: u64) {
        if version <= self.version || members.is_empty() || members.iter().any(|m| m.spec() != self.actor.spec()) {
            return;
        }
        self.adopt(members);
        self.version = version;
    }

    /// Acts with `members` from now on, the first as the actor; at least one, of the actor's shape.
    fn adopt(&mut self, mut members: Vec<MlpInference>) {
        self.ensemble_rest = members.split_off(1);
        self.actor = members.pop().expect("one member left");
    }

    /// The actions of the `n` observations `obs`: the actor's, or the ensemble's mean.
    fn act(&self, obs: &[f32], n: usize) -> std::result::Result<Vec<f32>, String> {
        let mut actions = self.actor.act_with(self.kernel, obs, n)?;
        if self.ensemble_rest.is_empty() {
            return Ok(actions);
        }
        for member in &self.ensemble_rest {
            let theirs = member.act_with(self.kernel, obs, n)?;
            actions.iter_mut().zip(&theirs).for_each(|(a, t)| *a += t);
        }
        let count = (self.ensemble_rest.len() + 1) as f32;
        actions.iter_mut().for_each(|a| *a /= count);
        Ok(actions)
    }

    /// The state to checkpoint (the actor is saved separately, as tensors).
    pub fn state(&self) -> WorkerState {
        WorkerState {
            envs: self.envs.state(),
            noise: self.noise.iter().map(|n| n.state().to_vec()).collect(),
            rng: crl_shared::seeds::RngState::of(&self.rng),
            env_steps: self.env_steps,
            next_episode_id: self.next_episode_id,
            episode_ids: self.episode_ids.clone(),
            returns: self.returns.clone(),
            lengths: self.lengths.clone(),
            version: self.version,
        }
    }

    /// Resumes from a checkpoint with the actor that was acting then, or the ensemble
    /// ([`Self::members`]: the actor first).
    pub fn restore(&mut self, s: WorkerState, members: Vec<MlpInference>) -> std::result::Result<(), String> {
        let n = self.envs.len();
        if s.noise.len() != n || s.episode_ids.len() != n || s.returns.len() != n || s.lengths.len() != n {
            return Err(format!("checkpointed worker state is for a different number of instances than {n}"));
        }
        if members.is_empty() {
            return Err("checkpoint holds no worker actor".into());
        }
        if members.iter().any(|m| m.spec() != self.actor.spec()) {
            return Err("checkpointed worker actor has a different network shape".into());
        }
        self.envs.restore(s.envs).map_err(|e| e.to_string())?;
        for (noise, st) in self.noise.iter_mut().zip(&s.noise) {
            noise.set_state(st)?;
        }
        self.rng = s.rng.restore()?;
        self.env_steps = s.env_steps;
        self.next_episode_id = s.next_episode_id;
        self.episode_ids = s.episode_ids;
        self.returns = s.returns;
        self.lengths = s.lengths;
        self.version = s.version;
        self.adopt(members);
        // The instances are mid-episode now: what was solving ahead was for other episodes.
        self.oracle.forget_ahead();
        self.solve_every_instance_ahead(false).map_err(|e| e.to_string())
    }

    /// True while the baseline controller acts (the demonstration phase).
    pub fn is_demonstrating(&self) -> bool {
        self.env_steps >= self.cfg.random_steps && self.env_steps < self.cfg.random_steps + self.cfg.demo_steps
    }

    /// The actor acting now.
    pub fn actor(&self) -> &MlpInference {
        &self.actor
    }

    /// Every network acting now: the actor, then the rest of the ensemble, if any.
    pub fn members(&self) -> impl Iterator<Item = &MlpInference> {
        std::iter::once(&self.actor).chain(&self.ensemble_rest)
    }

    /// Episodes whose oracle grid was solved ahead ([`WorkerConfig::solve_ahead`]).
    pub fn oracle_grids_solved_ahead(&self) -> u64 {
        self.oracle.served_ahead()
    }

    /// The policy version acting now.
    pub fn policy_version(&self) -> u64 {
        self.version
    }
    /// Env steps taken, summed over instances.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }
    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.envs.obs_dim()
    }
    /// Number of instances.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Steps every instance once: fills `out` with one transition per instance (replacing its
    /// contents) and appends finished episodes to `episodes`.
    pub fn step(&mut self, out: &mut TransitionBlock, episodes: &mut Vec<EpisodeSummary>) -> CandleResult<()> {
        let n = self.envs.len();
        let d = self.envs.obs_dim();
        out.worker_id = self.id;
        out.policy_version = self.version;
        out.obs.clear();
        out.obs.extend_from_slice(self.envs.obs());
        out.labels.clear();
        let random = self.env_steps < self.cfg.random_steps;
        let demonstrating = self.is_demonstrating();
        let learner_acts = !random && !demonstrating;
        if learner_acts {
            self.actions = self.act(self.envs.obs(), n).map_err(candle_core::Error::msg)?;
        }
        if demonstrating || self.cfg.label_actions {
            let envs: Vec<&crl_shared::Env> = self.envs.envs().iter().collect();
            out.labels.resize(n * SECTIONS, 0.0);
            match self.cfg.demonstrator {
                // Both demonstrators' labels come within the action range (the baseline's through
                // `rate_limited_action`, the oracle's through its own clamp).
                Demonstrator::Baseline => self.baseline.act_batch(&envs, self.envs.obs(), &mut out.labels),
                // The learner's own (noise-free) action, for labels that follow its route choice.
                Demonstrator::Oracle => self.oracle.label_batch(&envs, learner_acts.then_some(&self.actions[..]), &mut out.labels),
            }
            if self.cfg.applied_labels {
                for (env, label) in envs.iter().zip(out.labels.chunks_exact_mut(SECTIONS)) {
                    let applied = env.applied_action(&std::array::from_fn(|i| label[i]));
                    label.copy_from_slice(&applied);
                }
            }
        }
        if random {
            for a in self.actions.iter_mut() {
                *a = self.rng.random_range(-1.0f32..=1.0);
            }
        } else {
            if demonstrating {
                self.actions.copy_from_slice(&out.labels);
            }
            for (i, noise) in self.noise.iter_mut().enumerate() {
                noise.perturb(&mut self.rng, &mut self.actions[i * SECTIONS..(i + 1) * SECTIONS], 1.0);
            }
        }
        for a in self.actions.iter_mut() {
            *a = a.clamp(-1.0, 1.0);
        }
        if let (Some(margin), true) = (self.cfg.shield, learner_acts) {
            for (env, a) in self.envs.envs().iter().zip(self.actions.chunks_exact_mut(SECTIONS)) {
                let (shielded, _) = shield_action(env, std::array::from_fn(|i| a[i]), margin);
                a.copy_from_slice(&shielded);
            }
        }
        self.envs.step(&self.actions, &mut self.step_out).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        self.env_steps += n as u64;
        out.actions.clear();
        out.actions.extend_from_slice(&self.actions);
        out.rewards.clear();
        out.rewards.extend_from_slice(&self.step_out.rewards);
        out.next_obs.clear();
        out.next_obs.extend_from_slice(&self.step_out.next_obs[..n * d]);
        out.terminal.clear();
        out.truncated.clear();
        out.episode_ids.clear();
        for i in 0..n {
            let status = self.step_out.statuses[i];
            out.terminal.push(status.terminated());
            out.truncated.push(status.truncated());
            out.episode_ids.push(self.episode_ids[i]);
            self.returns[i] += self.step_out.rewards[i] as f64;
            self.lengths[i] += 1;
            if status.done() {
                episodes.push(EpisodeSummary {
                    worker_id: self.id,
                    episode_id: self.episode_ids[i],
                    episode_return: self.returns[i],
                    length: self.lengths[i],
                    status,
                });
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
                self.episode_ids[i] = self.next_episode_id;
                self.next_episode_id += 1;
                self.noise[i].reset();
                if self.solves_ahead() {
                    let (env, next) = (&self.envs.envs()[i], self.envs.upcoming_episode(i));
                    let next = next.map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                    self.oracle.solve_ahead(i, env.config(), next);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use crl_shared::network::{Activation, Mlp, MlpSpec, OutputActivation};
    use crl_shared::oracle::OracleConfig;
    use crl_shared::scenario::ScenarioRegistry;

    /// A worker whose oracle demonstrates for 24 env steps and then labels every step of a
    /// small actor's, on short `medium` episodes (many resets) and a coarse grid (fast solves).
    fn labelling_worker(solve_ahead: bool) -> RolloutWorker {
        let env = EnvConfig { max_steps: 12, ..EnvConfig::default() };
        let scenario = ScenarioRegistry::default().get("medium").unwrap().clone();
        let in_dim = crl_shared::observation::ObservationLayout::new(&env, 2).dim();
        let spec = MlpSpec { in_dim, hidden: vec![16], out_dim: SECTIONS, activation: Activation::Relu, output: OutputActivation::Tanh };
        let actor = MlpInference::from_mlp(&Mlp::new(spec, 3e-3, 1, &Device::Cpu).unwrap()).unwrap();
        let cfg = WorkerConfig {
            num_envs: 3,
            demonstrator: Demonstrator::Oracle,
            demo_steps: 24,
            label_actions: true,
            oracle: OracleConfig { grid_step: 0.5, ..OracleConfig::default() },
            solve_ahead,
            ..WorkerConfig::default()
        };
        RolloutWorker::new(0, &env, &scenario, cfg, actor, 7).unwrap()
    }

    fn steps(w: &mut RolloutWorker, n: usize) -> Vec<(TransitionBlock, Vec<EpisodeSummary>)> {
        (0..n)
            .map(|_| {
                let (mut block, mut episodes) = (TransitionBlock::default(), Vec::new());
                w.step(&mut block, &mut episodes).unwrap();
                (block, episodes)
            })
            .collect()
    }

    /// With `shield` set, the actor's noisy actions never collide among still obstacles, where
    /// the same worker without it does; the transitions carry the shielded actions.
    #[test]
    fn a_shielded_worker_acts_without_collisions() {
        let env = EnvConfig { max_steps: 150, collision: crl_shared::config::CollisionMode::Body, ..EnvConfig::default() };
        let scenario = ScenarioRegistry::default().get("hard").unwrap().clone();
        let in_dim = crl_shared::observation::ObservationLayout::new(&env, 3).dim();
        let spec = MlpSpec { in_dim, hidden: vec![16], out_dim: SECTIONS, activation: Activation::Relu, output: OutputActivation::Tanh };
        let actor = MlpInference::from_mlp(&Mlp::new(spec, 3e-3, 1, &Device::Cpu).unwrap()).unwrap();
        let collisions = |shield: Option<f64>| {
            // Wide, slow noise drives the robot far in one direction: into the obstacles.
            let noise = NoiseConfig::OrnsteinUhlenbeck { theta: 0.15, sigma: 4.0, dt: 0.01 };
            let cfg = WorkerConfig { num_envs: 4, noise, shield, ..WorkerConfig::default() };
            let mut w = RolloutWorker::new(0, &env, &scenario, cfg, actor.clone(), 3).unwrap();
            let run = steps(&mut w, 600);
            assert!(run.iter().all(|(b, _)| b.actions.iter().all(|a| (-1.0..=1.0).contains(a))));
            run.iter().flat_map(|(_, e)| e).filter(|e| e.status == crl_shared::env::Status::Collision).count()
        };
        assert!(collisions(None) >= 3, "the bare worker should collide: {}", collisions(None));
        assert_eq!(collisions(Some(0.0003)), 0);
    }

    /// Given an ensemble, a noise-free worker takes the action an evaluation of the same members
    /// takes (`MeanAction` over `ActorPolicy`s), not its first member's; an older version or a
    /// member of another shape is ignored, and a single actor set later replaces the ensemble.
    #[test]
    fn a_worker_given_an_ensemble_acts_with_the_mean_an_evaluation_takes() {
        use crl_shared::controller::{Controller, MeanAction};
        use crl_shared::inference::ActorPolicy;
        let env = EnvConfig::default();
        let scenario = ScenarioRegistry::default().get("hard").unwrap().clone();
        let in_dim = crl_shared::observation::ObservationLayout::new(&env, 3).dim();
        let spec = |hidden| MlpSpec {
            in_dim,
            hidden: vec![hidden],
            out_dim: SECTIONS,
            activation: Activation::Relu,
            output: OutputActivation::Tanh,
        };
        let net = |seed| MlpInference::from_mlp(&Mlp::new(spec(16), 0.5, seed, &Device::Cpu).unwrap()).unwrap();
        let members = [net(1), net(2), net(3)];
        let cfg = WorkerConfig { num_envs: 4, noise: NoiseConfig::Gaussian { sigma: 0.0 }, ..WorkerConfig::default() };
        let mut w = RolloutWorker::new(0, &env, &scenario, cfg, members[0].clone(), 5).unwrap();
        w.set_ensemble(members.to_vec(), 1);
        assert_eq!(w.members().count(), 3);
        let mut policies: Vec<ActorPolicy> = members.iter().cloned().map(ActorPolicy::new).collect();
        let mut mean = MeanAction::new(policies.iter_mut().map(|p| p as &mut dyn Controller).collect()).unwrap();
        for (block, _) in steps(&mut w, 5) {
            // `ActorPolicy` reads only the observations; the envs give the batch its size.
            let envs: Vec<crl_shared::Env> = (0..4).map(|i| crl_shared::Env::new(env.clone(), scenario.clone(), i).unwrap()).collect();
            let mut want = vec![0.0; block.actions.len()];
            mean.act_batch(&envs.iter().collect::<Vec<_>>(), &block.obs, &mut want);
            assert_eq!(block.actions, want);
            assert_ne!(block.actions, members[0].act(&block.obs, 4).unwrap(), "not the first member alone");
        }
        w.set_ensemble(vec![net(4), net(5)], 1);
        w.set_ensemble(vec![net(4), MlpInference::from_mlp(&Mlp::new(spec(8), 0.5, 6, &Device::Cpu).unwrap()).unwrap()], 2);
        assert_eq!(w.members().count(), 3, "an old version and a foreign shape change nothing");
        w.set_actor(net(4), 3);
        assert_eq!(w.members().count(), 1);
    }

    #[test]
    fn half_weights_pick_the_f16_kernel_only_where_the_processor_runs_it() {
        assert_eq!(WorkerConfig::default().inference_kernel(), DenseKernel::best());
        let half = WorkerConfig { half_weights: true, ..WorkerConfig::default() };
        let want = [DenseKernel::Avx512Half, DenseKernel::Avx2Half, DenseKernel::best()].into_iter().find(|k| k.is_available());
        assert_eq!(Some(half.inference_kernel()), want);
    }

    #[test]
    fn grids_solved_ahead_give_the_labels_and_steps_of_grids_solved_in_place() {
        let (mut ahead, mut inline) = (labelling_worker(true), labelling_worker(false));
        let (a, b) = (steps(&mut ahead, 40), steps(&mut inline, 40));
        assert!(a.iter().all(|(block, _)| block.labels.len() == 3 * SECTIONS));
        assert_eq!(a, b);
        let restarted: usize = a[..a.len() - 1].iter().map(|(_, e)| e.len()).sum();
        assert!(restarted >= 6, "{restarted} episodes ended");
        // Every episode started on a grid solved ahead: the three first ones and each restart
        // before the last step (the last step's restarts have not been labelled yet).
        assert_eq!(ahead.oracle_grids_solved_ahead(), 3 + restarted as u64);
        assert_eq!(inline.oracle_grids_solved_ahead(), 0);

        // Restored mid-episode, a worker queues only the next episodes and goes on as before.
        let mut restored = labelling_worker(true);
        restored.restore(ahead.state(), vec![ahead.actor().clone()]).unwrap();
        assert_eq!(steps(&mut restored, 20), steps(&mut ahead, 20));
        assert!(restored.oracle_grids_solved_ahead() > 0);
    }
}
