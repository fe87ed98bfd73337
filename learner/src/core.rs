//! The learner core: what turns transitions into actor weights, whoever delivers them. It owns
//! the replay, the label (or demonstration) buffer, the per-source n-step queues and the
//! algorithm state. The local trainer feeds it in-process; the gRPC service feeds it from worker
//! streams. Neither the interleaving of acting and learning nor any transport lives here.

use std::collections::BTreeMap;
use std::ops::Range;

use anyhow::{Context, Result};
use crl_rollout_worker::TransitionBlock;
use crl_shared::controller::{Controller, MeanAction};
use crl_shared::evaluation::{evaluate_mix, EpisodeRecord, Summary};
use crl_shared::inference::ActorPolicy;
use crl_shared::kinematics::SECTIONS;
use crl_shared::network::Mlp;
use crl_shared::{EnvConfig, Scenario};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{LearnerKind, TrainConfig};
use crate::ddpg::{Ddpg, UpdateStats};
use crate::label_weight::ProximityWeights;
use crate::nstep::{NStep, Step};
use crate::replay::{Batch, ReplayBuffer, Transition};

/// `source`'s n-step queues in `all`, made for `instances` environments on first use (a free
/// function so `ingest` can hold them beside the buffers it fills).
fn queues_of<'a>(all: &'a mut BTreeMap<u64, NStep>, cfg: &TrainConfig, source: u64, instances: usize) -> &'a mut NStep {
    all.entry(source).or_insert_with(|| NStep::new(cfg.ddpg.n_step, cfg.ddpg.gamma, instances))
}

/// The weights of `cfg.init_actor`, checked against the actor `cfg` trains: the same network
/// shape and the same observation preset. A run that observes more fields (obstacle velocities)
/// starts from the actor widened by zero weights for them ([`ExportedActor::widened_to`]).
///
/// [`ExportedActor::widened_to`]: crl_shared::export::ExportedActor::widened_to
fn initial_actor(path: &str, cfg: &TrainConfig) -> Result<crl_shared::network::MlpWeights> {
    let bytes = std::fs::read(path).with_context(|| format!("init_actor: cannot read {path}"))?;
    let actor = crl_shared::export::ExportedActor::from_bytes(&bytes).map_err(|e| anyhow::anyhow!("init_actor {path}: {e}"))?;
    if actor.env.observation != cfg.env.observation {
        anyhow::bail!(
            "init_actor {path} acts on the {:?} observation, the run uses {:?} (set env.observation to match)",
            actor.env.observation,
            cfg.env.observation
        );
    }
    actor.widened_to(&cfg.env).map_err(|e| anyhow::anyhow!("init_actor {path}: {e}"))
}

/// Replay, labels, n-step queues and the agent.
pub struct LearnerCore {
    pub(crate) cfg: TrainConfig,
    /// The algorithm state.
    pub agent: Ddpg,
    /// Replay.
    pub replay: ReplayBuffer,
    /// Replay sampling RNG.
    pub sample_rng: ChaCha8Rng,
    /// What the behaviour-cloning term and DAgger learn from: with `label_actions`, every visited
    /// state with the demonstrator's action there; otherwise the demonstration phase's
    /// transitions (when `demo_steps > 0`).
    pub(crate) demos: Option<ReplayBuffer>,
    /// One n-step queue set per source (worker id), made on its first block.
    pub(crate) nstep: BTreeMap<u64, NStep>,
    /// Behaviour cloning has run (or is not configured).
    pub(crate) cloned: bool,
    /// Transitions sampled so far (batch rows), for the samples-per-insert rate limiter.
    pub samples: u64,
    batch: Batch,
    demo_batch: Batch,
    /// DAgger's labels weighted by proximity to the obstacles, when configured.
    proximity: Option<ProximityWeights>,
    /// The other DAgger students (`schedule.students - 1`), each from its own initial weights;
    /// `agent` is the first.
    pub students: Vec<Ddpg>,
    /// DAgger updates so far: update `n` steps student `n % schedule.students`.
    pub(crate) turn: u64,
}

impl LearnerCore {
    /// A fresh core for observations of `obs_dim` entries.
    pub fn new(cfg: &TrainConfig, obs_dim: usize) -> Result<Self> {
        let mut agent = Ddpg::new(cfg.ddpg.clone(), obs_dim, SECTIONS, cfg.seed)?;
        match cfg.learner {
            LearnerKind::Td3 => agent = agent.with_twin_critic(cfg.td3, cfg.seed)?,
            LearnerKind::Sac => agent = agent.with_sac(cfg.sac, cfg.seed)?,
            LearnerKind::Ddpg | LearnerKind::Dagger => {}
        }
        let mut students = Vec::with_capacity(cfg.schedule.students.saturating_sub(1));
        for k in 1..cfg.schedule.students as u64 {
            students.push(Ddpg::new(cfg.ddpg.clone(), obs_dim, SECTIONS, crl_shared::seeds::mix(cfg.seed ^ (k << 48)))?);
        }
        if let Some(path) = &cfg.init_actor {
            let weights = initial_actor(path, cfg)?;
            for a in std::iter::once(&mut agent).chain(students.iter_mut()) {
                a.load_actor(&weights)?;
            }
        }
        // Prioritised replay applies to the buffer the learner's own loss samples.
        let p = &cfg.prioritized_replay;
        let prioritize = |buffer: ReplayBuffer, learner: LearnerKind| match p.enabled && cfg.learner == learner {
            true => {
                let mut b = buffer.with_priorities(p.alpha, p.epsilon);
                b.set_beta(p.beta_at(0.0));
                b
            }
            false => buffer,
        };
        let replay = prioritize(ReplayBuffer::new(cfg.schedule.replay_capacity, obs_dim, SECTIONS), LearnerKind::Ddpg);
        let demos = match (cfg.worker.label_actions, cfg.worker.demo_steps) {
            (true, _) => Some(prioritize(ReplayBuffer::new(cfg.schedule.label_capacity, obs_dim, SECTIONS), LearnerKind::Dagger)),
            (false, 0) => None,
            (false, steps) => Some(ReplayBuffer::new(steps as usize, obs_dim, SECTIONS)),
        };
        Ok(Self {
            agent,
            replay,
            sample_rng: ChaCha8Rng::seed_from_u64(crl_shared::seeds::mix(cfg.seed ^ 0x5A3F1E)),
            demos,
            nstep: BTreeMap::new(),
            cloned: false,
            samples: 0,
            batch: Batch::default(),
            demo_batch: Batch::default(),
            proximity: ProximityWeights::new(&cfg.env, obs_dim, cfg.ddpg.label_proximity_gain, cfg.ddpg.label_proximity_radius)?,
            students,
            turn: 0,
            cfg: cfg.clone(),
        })
    }

    /// The n-step queues of `source`, made for `instances` environments on first use.
    pub fn nstep_for(&mut self, source: u64, instances: usize) -> &mut NStep {
        queues_of(&mut self.nstep, &self.cfg, source, instances)
    }

    /// Forgets what a source left half-done (a worker that went away): its held-back steps.
    pub fn drop_source(&mut self, source: u64) {
        self.nstep.remove(&source);
    }

    /// Stores one block from `source` (one env step of each of its instances). `demonstrating`:
    /// the demonstrator chose the block's actions. Returns the transitions it completed.
    pub fn ingest(&mut self, source: u64, b: &TransitionBlock, demonstrating: bool) -> usize {
        let (d, n) = (self.replay.obs_dim(), b.len());
        let labelled = self.cfg.worker.label_actions && b.labels.len() == n * SECTIONS;
        let before = self.replay.inserts();
        let nstep = queues_of(&mut self.nstep, &self.cfg, source, n);
        for i in 0..n {
            if let (true, Some(labels)) = (labelled, self.demos.as_mut()) {
                let o = &b.obs[i * d..(i + 1) * d];
                let action = &b.labels[i * SECTIONS..(i + 1) * SECTIONS];
                labels.push(Transition { obs: o, action, reward: 0.0, next_obs: o, discount: 0.0 });
            }
            let step = Step {
                obs: &b.obs[i * d..(i + 1) * d],
                action: &b.actions[i * SECTIONS..(i + 1) * SECTIONS],
                reward: b.rewards[i],
                next_obs: &b.next_obs[i * d..(i + 1) * d],
                terminal: b.terminal[i],
                done: b.terminal[i] || b.truncated[i],
            };
            let replay = &mut self.replay;
            match self.demos.as_mut().filter(|_| demonstrating && !labelled) {
                Some(demos) => nstep.push(i, step, |t| {
                    demos.push(t);
                    replay.push(t)
                }),
                None => nstep.push(i, step, |t| replay.push(t)),
            }
        }
        (self.replay.inserts() - before) as usize
    }

    /// Enough replay to start updating.
    pub fn ready(&self) -> bool {
        self.replay.len() >= self.cfg.schedule.min_replay
    }

    /// Runs the behaviour-cloning phase if it is configured and has not run. Returns true when it
    /// ran now (the caller publishes the cloned actor).
    pub fn clone_once(&mut self) -> Result<bool> {
        if self.cloned {
            return Ok(false);
        }
        if self.cfg.schedule.bc_updates == 0 {
            // No cloning phase; an actor that starts trained (`init_actor`) still waits for a
            // critic that has evaluated it.
            self.cloned = true;
            for agent in std::iter::once(&mut self.agent).chain(self.students.iter_mut()) {
                agent.freeze_actor_for(self.cfg.schedule.critic_warmup_updates);
            }
            return Ok(false);
        }
        self.cloned = true;
        // Clean expert labels when there are any; else the demonstrations as executed.
        let source = self.demos.as_ref().filter(|_| self.cfg.worker.label_actions).unwrap_or(&self.replay);
        for agent in std::iter::once(&mut self.agent).chain(self.students.iter_mut()) {
            for _ in 0..self.cfg.schedule.bc_updates {
                source.sample(&mut self.sample_rng, self.cfg.ddpg.batch_size, &mut self.batch);
                agent.behaviour_clone(&self.batch)?;
            }
            agent.sync_targets()?;
            agent.freeze_actor_for(self.cfg.schedule.critic_warmup_updates);
        }
        Ok(true)
    }

    /// The policy: what the workers act with and the evaluations, the exported file and the
    /// policy service use. The actor, or its Polyak average with `schedule.policy_average_tau`.
    pub fn policy(&self) -> &Mlp {
        self.policy_of(&self.agent)
    }

    /// Every student's policy, the first (what [`LearnerCore::policy`] is) first.
    pub fn policies(&self) -> Vec<&Mlp> {
        std::iter::once(&self.agent).chain(&self.students).map(|a| self.policy_of(a)).collect()
    }

    fn policy_of<'a>(&self, agent: &'a Ddpg) -> &'a Mlp {
        if self.cfg.schedule.policy_average_tau > 0.0 {
            agent.targets().0
        } else {
            agent.actor()
        }
    }

    /// Evaluates the deterministic policy on `seeds` of each scenario of `mix`: with several
    /// students, the mean of their actions.
    pub fn evaluate(&self, env: &EnvConfig, mix: &[Scenario], seeds: Range<u64>) -> Result<(Summary, Vec<EpisodeRecord>)> {
        let mut members = self.policies().into_iter().map(ActorPolicy::from_mlp).collect::<candle_core::Result<Vec<_>>>()?;
        let out = match members.as_mut_slice() {
            [one] => evaluate_mix(env, mix, one, seeds),
            all => {
                let mut mean = MeanAction::new(all.iter_mut().map(|m| m as &mut dyn Controller).collect()).map_err(anyhow::Error::msg)?;
                evaluate_mix(env, mix, &mut mean, seeds)
            }
        };
        out.context("evaluation")
    }

    /// One gradient update of the configured learner, `env_steps` into the run (for the
    /// learning-rate schedule).
    pub fn update(&mut self, env_steps: u64) -> Result<UpdateStats> {
        self.samples += self.cfg.ddpg.batch_size as u64;
        if self.cfg.schedule.final_lr_fraction < 1.0 {
            self.agent.scale_learning_rates(self.cfg.schedule.lr_scale(env_steps));
        }
        if self.cfg.prioritized_replay.enabled {
            let done = env_steps as f64 / self.cfg.schedule.total_env_steps.max(1) as f64;
            let beta = self.cfg.prioritized_replay.beta_at(done);
            self.replay.set_beta(beta);
            if let Some(d) = self.demos.as_mut() {
                d.set_beta(beta);
            }
        }
        match self.cfg.learner {
            LearnerKind::Dagger => self.imitation_update(),
            // TD3 and SAC share the replay side; the agent holds their own parameters.
            LearnerKind::Ddpg | LearnerKind::Td3 | LearnerKind::Sac => self.replay_update(),
        }
    }

    /// One DAgger step: the actor regresses on a batch of expert labels.
    fn imitation_update(&mut self) -> Result<UpdateStats> {
        let labels = self.demos.as_mut().filter(|d| !d.is_empty()).context("DAgger has no expert labels yet")?;
        labels.sample(&mut self.sample_rng, self.cfg.ddpg.batch_size, &mut self.demo_batch);
        if let Some(p) = self.proximity.as_mut() {
            p.apply(&mut self.demo_batch);
        }
        let k = (self.turn % (self.students.len() as u64 + 1)) as usize;
        self.turn += 1;
        let agent = if k == 0 { &mut self.agent } else { &mut self.students[k - 1] };
        let bc_loss = agent.behaviour_clone(&self.demo_batch)?;
        labels.update_priorities(&self.demo_batch, agent.label_errors());
        if self.cfg.schedule.policy_average_tau > 0.0 {
            agent.average_actor(self.cfg.schedule.policy_average_tau)?;
        }
        Ok(UpdateStats { actor_loss: bc_loss, ..UpdateStats::default() })
    }

    /// One DDPG, TD3 or SAC update on a replay batch (with a batch of demonstrations or labels
    /// for the behaviour-cloning term when `ddpg.bc_weight > 0`).
    fn replay_update(&mut self) -> Result<UpdateStats> {
        self.replay.sample(&mut self.sample_rng, self.cfg.ddpg.batch_size, &mut self.batch);
        let demos = match &self.demos {
            Some(d) if self.cfg.ddpg.bc_weight > 0.0 && !d.is_empty() => {
                d.sample(&mut self.sample_rng, self.cfg.ddpg.batch_size, &mut self.demo_batch);
                Some(&self.demo_batch)
            }
            _ => None,
        };
        let stats = self.agent.step_with_demos(&self.batch, demos)?;
        self.replay.update_priorities(&self.batch, self.agent.td_errors());
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crl_shared::export::ExportedActor;

    /// A core that starts from an exported actor holds exactly its weights (online and target),
    /// and its actor waits `critic_warmup_updates` updates for the critic; a file for another
    /// observation is refused with both presets named.
    #[test]
    fn an_initial_actor_is_loaded_and_waits_for_the_critic() {
        let mut cfg = TrainConfig::default();
        cfg.env.observation = crl_shared::config::ObservationPreset::Rich;
        cfg.schedule.critic_warmup_updates = 7;
        let dim = crl_shared::observation::ObservationLayout::new(&cfg.env, 1).dim();
        let source = Ddpg::new(cfg.ddpg.clone(), dim, SECTIONS, 99).unwrap();
        let weights = source.actor().to_weights().unwrap();
        let file = std::env::temp_dir().join(format!("crl-init-actor-{}.safetensors", std::process::id()));
        let exported = ExportedActor { weights: weights.clone(), env: cfg.env.clone(), scenario: "easy".into(), version: 1 };
        std::fs::write(&file, exported.to_bytes().unwrap()).unwrap();
        cfg.init_actor = Some(file.to_string_lossy().into_owned());

        let mut core = LearnerCore::new(&cfg, dim).unwrap();
        assert_eq!(core.agent.actor().to_weights().unwrap(), weights);
        assert_eq!(core.agent.targets().0.to_weights().unwrap(), weights);
        assert!(!core.clone_once().unwrap(), "no cloning phase to publish");
        assert_eq!(core.agent.actor_frozen_until, 7);
        assert!(!core.clone_once().unwrap());
        assert_eq!(core.agent.actor_frozen_until, 7, "the warm-up starts once");

        let mut other = cfg.clone();
        other.env.observation = crl_shared::config::ObservationPreset::Kinematic;
        let err = LearnerCore::new(&other, dim).err().expect("a mismatched observation is refused").to_string();
        assert!(err.contains("Rich") && err.contains("Kinematic"), "{err}");
        std::fs::remove_file(&file).unwrap();
    }

    /// A DAgger run on labels, with the small A1 actor and batches of 4.
    fn small_dagger_config() -> TrainConfig {
        let mut cfg = TrainConfig { learner: LearnerKind::Dagger, ..TrainConfig::default() };
        cfg.worker.label_actions = true;
        cfg.ddpg.batch_size = 4;
        cfg.ddpg.actor_architecture = crl_shared::network::Architecture::A1;
        cfg
    }

    /// Every parameter of `m`, flattened in order.
    fn values(m: &Mlp) -> Vec<f32> {
        m.to_weights().unwrap().tensors.into_iter().flat_map(|(_, _, v)| v).collect()
    }

    /// `n` transitions of one episode with `d`-wide observations, each with an expert label.
    fn labelled_block(d: usize, n: usize) -> TransitionBlock {
        TransitionBlock {
            obs: (0..n * d).map(|i| (i as f32 * 0.3).sin()).collect(),
            actions: vec![0.1; n * SECTIONS],
            rewards: vec![-1.0; n],
            next_obs: (0..n * d).map(|i| (i as f32 * 0.7).cos()).collect(),
            terminal: vec![false; n],
            truncated: vec![false; n],
            labels: vec![0.5; n * SECTIONS],
            episode_ids: vec![0; n],
            ..TransitionBlock::default()
        }
    }

    /// With prioritised replay on, an update re-prices exactly the rows it sampled: DAgger's
    /// label buffer by label error, DDPG's replay by TD error; the other buffer stays uniform.
    #[test]
    fn updates_set_the_priorities_of_the_rows_they_sampled() {
        for learner in [LearnerKind::Dagger, LearnerKind::Ddpg] {
            let mut cfg = TrainConfig { learner, ..TrainConfig::default() };
            cfg.worker.label_actions = true;
            cfg.prioritized_replay.enabled = true;
            cfg.ddpg.batch_size = 4;
            cfg.ddpg.actor_architecture = crl_shared::network::Architecture::A1;
            cfg.ddpg.critic_architecture = crl_shared::network::Architecture::A1;
            let d = 5;
            let mut core = LearnerCore::new(&cfg, d).unwrap();
            core.ingest(0, &labelled_block(d, 3), false);
            let (main, other) = match learner {
                LearnerKind::Dagger => (core.demos.as_ref().unwrap(), &core.replay),
                LearnerKind::Ddpg | LearnerKind::Td3 | LearnerKind::Sac => (&core.replay, core.demos.as_ref().unwrap()),
            };
            assert_eq!(main.priority(0), Some(1.0), "{learner:?}: new rows start at the largest priority");
            assert_eq!(other.priority(0), None, "{learner:?}: the other buffer is uniform");
            core.update(0).unwrap();
            let main = if learner == LearnerKind::Dagger { core.demos.as_ref().unwrap() } else { &core.replay };
            let errors = if learner == LearnerKind::Dagger { core.agent.label_errors().to_vec() } else { core.agent.td_errors().to_vec() };
            let sampled: std::collections::BTreeSet<usize> = core.demo_batch.slots.iter().chain(&core.batch.slots).copied().collect();
            assert!(!sampled.is_empty() && errors.len() == 4, "{learner:?}");
            for slot in sampled {
                let p = main.priority(slot).unwrap();
                assert!(p != 1.0 && p > 0.0, "{learner:?}: slot {slot} re-priced to {p}");
            }
        }
    }

    /// With `ddpg.label_proximity_gain`, a DAgger update regresses on its labels weighted by
    /// the clearance their observations carry: in `labelled_block`'s rows (the paper layout,
    /// one obstacle), row 2 sits inside the collision distance and weighs `1 + gain` against
    /// 1 for the two rows far from it, before the batch is scaled to a mean of 1.
    #[test]
    fn dagger_labels_near_an_obstacle_weigh_more() {
        let d = 5;
        let mut cfg = small_dagger_config();
        cfg.ddpg.batch_size = 6;
        cfg.ddpg.label_proximity_gain = 3.0;
        cfg.validate().unwrap();
        let mut core = LearnerCore::new(&cfg, d).unwrap();
        core.ingest(0, &labelled_block(d, 3), false);
        core.update(0).unwrap();
        let b = &core.demo_batch;
        let near = |row: usize| b.obs[row * d + 4] < cfg.env.d_col() as f32;
        assert_eq!(b.weights.len(), 6);
        let mean = b.weights.iter().sum::<f32>() / 6.0;
        assert!((mean - 1.0).abs() < 1e-5, "{:?}", b.weights);
        let (far, close): (Vec<usize>, Vec<usize>) = (0..6).partition(|&r| !near(r));
        assert!(!far.is_empty() && !close.is_empty(), "slots {:?}", b.slots);
        for (&f, &c) in far.iter().zip(close.iter().cycle()) {
            assert!((b.weights[c] / b.weights[f] - 4.0).abs() < 1e-4, "{:?}", b.weights);
        }
    }

    /// With `schedule.policy_average_tau`, each DAgger update moves the policy (the target
    /// actor) `tau` of the way to the updated actor and nothing else; without it the policy is
    /// the actor. DDPG, which needs its target actor for its targets, refuses the option.
    #[test]
    fn the_policy_is_the_actor_or_its_polyak_average() {
        let d = 5;
        let block = labelled_block(d, 3);
        let mut cfg = small_dagger_config();
        let mut plain = LearnerCore::new(&cfg, d).unwrap();
        cfg.schedule.policy_average_tau = 0.25;
        cfg.validate().unwrap();
        let mut averaged = LearnerCore::new(&cfg, d).unwrap();
        for core in [&mut plain, &mut averaged] {
            core.ingest(0, &block, false);
        }
        let before = values(averaged.policy());
        assert_eq!(before, values(averaged.agent.actor()), "the average starts at the actor");
        for _ in 0..3 {
            let start = values(averaged.policy());
            plain.update(0).unwrap();
            averaged.update(0).unwrap();
            // The same seed and batches: the actors take the same steps; only the policy differs.
            assert_eq!(values(plain.agent.actor()), values(averaged.agent.actor()));
            assert_eq!(values(plain.policy()), values(plain.agent.actor()));
            let actor = values(averaged.agent.actor());
            let policy = values(averaged.policy());
            assert_ne!(policy, actor, "the average lags the actor");
            for ((p, s), a) in policy.iter().zip(&start).zip(&actor) {
                assert!((p - (0.75 * s + 0.25 * a)).abs() <= 1e-6 * (1.0 + a.abs()), "{p} from {s} towards {a}");
            }
        }

        cfg.learner = LearnerKind::Ddpg;
        let err = cfg.validate().unwrap_err();
        assert!(err.contains("schedule.policy_average_tau") && err.contains("Ddpg"), "{err}");
        cfg.learner = LearnerKind::Dagger;
        cfg.schedule.policy_average_tau = 1.5;
        assert!(cfg.validate().unwrap_err().contains("[0, 1]"));
    }

    /// With `schedule.students = 3`, update `n` steps student `n % 3` alone; the first student
    /// starts and takes its first step as a one-student run's does; the others start from weights of
    /// their own; and the evaluation acts with the mean of the three policies. DDPG and counts
    /// outside 1..=8 are refused.
    #[test]
    fn students_learn_in_turn_from_one_buffer_and_are_evaluated_as_their_mean() {
        let d = 5;
        let block = labelled_block(d, 3);
        let mut cfg = small_dagger_config();
        cfg.schedule.policy_average_tau = 0.25;
        let mut one = LearnerCore::new(&cfg, d).unwrap();
        cfg.schedule.students = 3;
        cfg.validate().unwrap();
        let mut three = LearnerCore::new(&cfg, d).unwrap();
        for core in [&mut one, &mut three] {
            core.ingest(0, &block, false);
        }
        let all = |c: &LearnerCore| c.policies().into_iter().map(values).collect::<Vec<_>>();
        let start = all(&three);
        assert_eq!(start.len(), 3);
        assert_eq!(start[0], values(one.policy()), "the first student is the one-student run's");
        assert!(start[0] != start[1] && start[1] != start[2] && start[0] != start[2], "each student starts from its own weights");
        let mut last = start;
        for n in 0..6 {
            three.update(0).unwrap();
            let now = all(&three);
            for (k, (now, last)) in now.iter().zip(&last).enumerate() {
                assert_eq!(now != last, k == n % 3, "update {n}: only student {} moves", n % 3);
            }
            if n == 0 {
                one.update(0).unwrap();
                assert_eq!(now[0], values(one.policy()), "the first update is the one-student run's, batch and all");
            }
            last = now;
        }

        let easy = crl_shared::Scenario::builtins().into_iter().find(|s| s.name == "easy").unwrap();
        let mix = std::slice::from_ref(&easy);
        let seeds = 1_000_000..1_000_003;
        let (summary, records) = three.evaluate(&cfg.env, mix, seeds.clone()).unwrap();
        let mut members = three.policies().into_iter().map(|m| ActorPolicy::from_mlp(m).unwrap()).collect::<Vec<_>>();
        let mut mean = MeanAction::new(members.iter_mut().map(|m| m as &mut dyn Controller).collect()).unwrap();
        let (expected, expected_records) = evaluate_mix(&cfg.env, mix, &mut mean, seeds.clone()).unwrap();
        assert_eq!((summary, &records), (expected, &expected_records), "the evaluation is the students' mean");
        let (_, first_alone) = evaluate_mix(&cfg.env, mix, &mut members[0], seeds).unwrap();
        assert_ne!(records, first_alone, "not the first student alone");

        cfg.schedule.students = 0;
        assert!(cfg.validate().unwrap_err().contains("schedule.students"));
        cfg.schedule.students = 9;
        assert!(cfg.validate().unwrap_err().contains("1 to 8"));
        cfg.schedule.students = 2;
        cfg.schedule.policy_average_tau = 0.0;
        cfg.learner = LearnerKind::Ddpg;
        let err = cfg.validate().unwrap_err();
        assert!(err.contains("schedule.students") && err.contains("Ddpg"), "{err}");
    }
}
