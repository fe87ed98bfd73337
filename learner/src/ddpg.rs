//! DDPG (Lillicrap et al.; the paper's section 3.2): actor, critic, their targets and optimisers,
//! and the update, in the paper's order. With a second critic ([`Ddpg::with_twin_critic`]) the
//! same agent is TD3 (Fujimoto et al. 2018): clipped double-Q targets, target policy smoothing
//! and delayed actor and target updates.

use candle_core::{Device, Result, Tensor};
use crl_shared::network::{Architecture, Mlp, MlpSpec, OutputActivation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::optim::{soft_update, Adam, AdamConfig, AdamState};
use crate::replay::Batch;
use crate::second_thread::SecondThread;

/// DDPG's hyperparameters; `Default` is the paper's Table 4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    /// Actor architecture (Table 2; A2 is the paper's).
    pub actor_architecture: Architecture,
    /// Critic architecture.
    pub critic_architecture: Architecture,
    /// Bound of the uniform init of both output layers.
    pub final_layer_init: f64,
    /// Actor optimiser (Table 3: lr 1e-3).
    pub actor_optim: AdamConfig,
    /// Critic optimiser.
    pub critic_optim: AdamConfig,
    /// Discount factor gamma (0.99).
    pub gamma: f64,
    /// Soft target update rate tau (eq. 22: 0.001; CleanRL's 0.005 is not the paper's).
    pub tau: f64,
    /// Minibatch size (128).
    pub batch_size: usize,
    /// Steps per stored transition: the target sums `n_step` rewards before bootstrapping
    /// (1: the paper's one-step target).
    pub n_step: usize,
    /// Update implementation.
    pub kernel: UpdateKernel,
    /// Weight of the behaviour-cloning term on demonstrations in the actor loss (0: plain DDPG;
    /// fused kernel only).
    pub bc_weight: f64,
    /// Loss of the regression onto labels: DAgger's update and the behaviour-cloning term.
    pub bc_loss: BcLoss,
    /// Candidate actions of the actor (`crl_shared::action_heads`): 1 is the paper's actor; `K >= 2`
    /// is a multiple-choice actor, trained by a winner-takes-all regression (DAgger only, since a
    /// critic takes one action).
    pub action_heads: usize,
    /// Extra weight of a DAgger label whose state has the robot near an obstacle
    /// (`crate::label_weight`): up to `1 + gain` at contact, 1 beyond
    /// `label_proximity_radius`, scaled to a mean of 1 per batch. 0: every label alike.
    pub label_proximity_gain: f64,
    /// Clearance beyond `d_col`, metres, inside which a label weighs more (2 cm).
    pub label_proximity_radius: f64,
    /// Threads of the fused update: its matrix products, Adam and the soft update (the result is
    /// bit-identical for any count).
    /// 1 by default: two threads took 0.58-1.25x the one-thread time in the bench on the machines
    /// measured, and a training run's second core is already busy with the rollout worker
    /// (`docs/learner.md`).
    pub threads: usize,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        Self {
            actor_architecture: Architecture::A2,
            critic_architecture: Architecture::A2,
            final_layer_init: 3e-3,
            actor_optim: AdamConfig::default(),
            critic_optim: AdamConfig::default(),
            gamma: 0.99,
            tau: 0.001,
            batch_size: 128,
            n_step: 1,
            kernel: UpdateKernel::Fused,
            threads: 1,
            bc_weight: 0.0,
            bc_loss: BcLoss::Mse,
            action_heads: 1,
            label_proximity_gain: 0.0,
            label_proximity_radius: 0.02,
        }
    }
}

/// TD3's own hyperparameters (`[td3]`, used with `learner = "td3"`); the defaults are the TD3
/// paper's for actions in `[-1, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Standard deviation of the Gaussian noise on the target action (0.2).
    pub policy_noise: f64,
    /// That noise is clipped to `[-noise_clip, noise_clip]` (0.5).
    pub noise_clip: f64,
    /// Critic updates per actor update; the targets move with the actor (2).
    pub policy_delay: u64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self { policy_noise: 0.2, noise_clip: 0.5, policy_delay: 2 }
    }
}

/// TD3's second critic, its target and optimiser, and the smoothing-noise stream.
pub struct TwinCritic {
    pub(crate) cfg: Td3Config,
    pub(crate) critic: Mlp,
    pub(crate) target: Mlp,
    pub(crate) opt: Adam,
    pub(crate) rng: ChaCha8Rng,
}

impl TwinCritic {
    /// `n` target-smoothing noise values: `clip(N(0, policy_noise), -noise_clip, noise_clip)`.
    pub(crate) fn smoothing_noise(&mut self, n: usize) -> Vec<f32> {
        let (sigma, clip) = (self.cfg.policy_noise, self.cfg.noise_clip);
        (0..n).map(|_| (self.rng.sample::<f64, _>(StandardNormal) * sigma).clamp(-clip, clip) as f32).collect()
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Mean squared TD error of the critic before its step (eq. 20).
    pub critic_loss: f32,
    /// `-mean Q(s, mu(s))` before the actor step (eq. 18-19).
    pub actor_loss: f32,
    /// Mean `Q(s, a)` of the batch.
    pub q_mean: f32,
}

/// A prioritised batch's importance-sampling weights as an `(n, 1)` column; `None` for a
/// uniform batch (which carries no weights).
pub(crate) fn weight_column(weights: &[f32], device: &Device) -> Result<Option<Tensor>> {
    match weights.is_empty() {
        true => Ok(None),
        false => Tensor::from_slice(weights, (weights.len(), 1), device).map(Some),
    }
}

/// Eq. 20's critic loss, `mean(w td^2)`, with `w = 1` when the batch is uniform: the one
/// regression every critic of DDPG, TD3 and SAC descends.
pub(crate) fn weighted_mse(td: &Tensor, weights: Option<&Tensor>) -> Result<Tensor> {
    match weights {
        None => td.sqr()?.mean_all(),
        Some(w) => (td.sqr()? * w)?.mean_all(),
    }
}

/// The loss of a regression onto demonstrated or labelled actions, per action component.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BcLoss {
    /// `(mu - a)^2`: fits the labels' mean. Where labels near one state disagree (two ways round
    /// an obstacle) the mean of opposite moves is a standstill.
    #[default]
    Mse,
    /// `|mu - a|`: fits the labels' median per component, which sits with the larger share of
    /// disagreeing labels instead of between them.
    L1,
}

/// Which implementation runs an update. Both compute the same equations; a test pins them
/// together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum UpdateKernel {
    /// Hand-written forward/backward passes on candle's CPU storage (`fused`).
    #[default]
    Fused,
    /// candle's autograd, the reference.
    Candle,
}

/// The four networks and two optimisers.
pub struct Ddpg {
    pub(crate) cfg: DdpgConfig,
    pub(crate) actor: Mlp,
    pub(crate) critic: Mlp,
    pub(crate) actor_target: Mlp,
    pub(crate) critic_target: Mlp,
    pub(crate) actor_opt: Adam,
    pub(crate) critic_opt: Adam,
    pub(crate) updates: u64,
    device: Device,
    pub(crate) scratch: crate::fused::FusedScratch,
    matmul: Option<crate::sgemm::Matmul>,
    /// Updates before this count train only the critic (warm-up after behaviour cloning).
    pub(crate) actor_frozen_until: u64,
    /// TD3's second critic; `None` is DDPG. SAC has one too.
    pub(crate) twin: Option<TwinCritic>,
    /// SAC's policy spread and temperature; `Some` makes every update SAC's (`crate::sac`).
    pub(crate) sac: Option<crate::sac::SacState>,
}

/// The actor's output width: the action, or a multiple-choice actor's candidates (the robot's
/// actions) and scores.
fn actor_width(cfg: &DdpgConfig, act_dim: usize) -> usize {
    match cfg.action_heads {
        0 | 1 => act_dim,
        k => crl_shared::action_heads::width_for_heads(k),
    }
}

/// Network shapes for an observation and action size.
pub fn network_specs(cfg: &DdpgConfig, obs_dim: usize, act_dim: usize) -> (MlpSpec, MlpSpec) {
    let (ah, aa) = cfg.actor_architecture.spec();
    let (ch, ca) = cfg.critic_architecture.spec();
    (
        MlpSpec { in_dim: obs_dim, hidden: ah, out_dim: actor_width(cfg, act_dim), activation: aa, output: OutputActivation::Tanh },
        MlpSpec { in_dim: obs_dim + act_dim, hidden: ch, out_dim: 1, activation: ca, output: OutputActivation::Linear },
    )
}

impl Ddpg {
    /// Fresh networks from `seed`; targets start as copies of the online networks.
    pub fn new(cfg: DdpgConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        let device = Device::Cpu;
        let (actor_spec, critic_spec) = network_specs(&cfg, obs_dim, act_dim);
        let actor = Mlp::new(actor_spec, cfg.final_layer_init, crl_shared::seeds::mix(seed ^ 0xA), &device)?;
        let critic = Mlp::new(critic_spec, cfg.final_layer_init, crl_shared::seeds::mix(seed ^ 0xC), &device)?;
        Self::from_networks(cfg, actor, critic, None)
    }

    /// Assembles an agent from online networks and, if given, their targets.
    pub fn from_networks(cfg: DdpgConfig, actor: Mlp, critic: Mlp, targets: Option<(Mlp, Mlp)>) -> Result<Self> {
        let (actor_target, critic_target) = match targets {
            Some(t) => t,
            None => (actor.deep_clone()?, critic.deep_clone()?),
        };
        let actor_opt = Adam::new(actor.vars(), cfg.actor_optim);
        let critic_opt = Adam::new(critic.vars(), cfg.critic_optim);
        Ok(Self {
            cfg,
            actor,
            critic,
            actor_target,
            critic_target,
            actor_opt,
            critic_opt,
            updates: 0,
            device: Device::Cpu,
            scratch: Default::default(),
            matmul: None,
            actor_frozen_until: 0,
            twin: None,
            sac: None,
        })
    }

    /// Makes this agent TD3: a second critic initialised from `seed` (its target a copy).
    pub fn with_twin_critic(self, cfg: Td3Config, seed: u64) -> Result<Self> {
        let critic = Mlp::new(self.critic.spec().clone(), self.cfg.final_layer_init, crl_shared::seeds::mix(seed ^ 0xC2), &self.device)?;
        let target = critic.deep_clone()?;
        let rng = ChaCha8Rng::seed_from_u64(crl_shared::seeds::mix(seed ^ 0x7D3));
        self.with_twin(cfg, critic, target, rng)
    }

    /// Attaches a given second critic, its target and noise stream: a checkpoint's.
    pub fn with_twin(mut self, cfg: Td3Config, critic: Mlp, target: Mlp, rng: ChaCha8Rng) -> Result<Self> {
        if critic.spec() != self.critic.spec() || target.spec() != self.critic.spec() {
            candle_core::bail!("the second critic's shape differs from the first's");
        }
        let opt = Adam::new(critic.vars(), self.cfg.critic_optim);
        self.twin = Some(TwinCritic { cfg, critic, target, opt, rng });
        Ok(self)
    }

    /// TD3's second critic, if this agent is TD3.
    pub fn twin(&self) -> Option<&TwinCritic> {
        self.twin.as_ref()
    }

    /// Restores the second critic's optimiser state (after [`Self::with_twin`]).
    pub fn restore_twin_optimiser(&mut self, s: AdamState) -> std::result::Result<(), String> {
        self.twin.as_mut().ok_or("this agent has no second critic")?.opt.restore(s)
    }

    /// Whether this update (counting from 0) moves the actor and the targets: every update for
    /// DDPG, every `policy_delay`-th for TD3.
    pub(crate) fn is_policy_update(&self) -> bool {
        match &self.twin {
            Some(t) => (self.updates + 1).is_multiple_of(t.cfg.policy_delay),
            None => true,
        }
    }

    /// One update with the configured kernel and thread count.
    pub fn step(&mut self, b: &Batch) -> Result<UpdateStats> {
        self.step_with_demos(b, None)
    }

    /// One update, with a demonstration batch for the behaviour-cloning term when configured.
    pub fn step_with_demos(&mut self, b: &Batch, demos: Option<&Batch>) -> Result<UpdateStats> {
        if self.sac.is_some() {
            // SAC runs on candle's autograd whatever the kernel (`config::validate` refuses a
            // behaviour-cloning term with it).
            return self.update_sac(b);
        }
        match self.cfg.kernel {
            UpdateKernel::Candle => self.update(b),
            UpdateKernel::Fused => self.with_fused_buffers(|agent, scratch, mm| agent.update_fused_with_demos(b, demos, scratch, mm)),
        }
    }

    /// One DDPG update on `b`: target (eq. 21), critic step (eq. 20), actor step (eq. 19), soft
    /// target update (eq. 22).
    pub fn update(&mut self, b: &Batch) -> Result<UpdateStats> {
        let n = b.len;
        let obs_dim = self.actor.spec().in_dim;
        let act_dim = self.actor.spec().out_dim;
        let obs = Tensor::from_slice(&b.obs, (n, obs_dim), &self.device)?;
        let actions = Tensor::from_slice(&b.actions, (n, act_dim), &self.device)?;
        let rewards = Tensor::from_slice(&b.rewards, (n, 1), &self.device)?;
        let next_obs = Tensor::from_slice(&b.next_obs, (n, obs_dim), &self.device)?;
        let discount = Tensor::from_slice(&b.discount, (n, 1), &self.device)?;

        // Eq. 21: y = r + gamma^k (1 - terminal) Q'(s', mu'(s')), the discount stored per
        // transition (k = 1 in the paper). Only terminal states mask the bootstrap; a truncated
        // episode's last transition bootstraps like any other.
        let mut next_actions = self.actor_target.forward(&next_obs)?;
        if let Some(twin) = self.twin.as_mut() {
            // TD3: smoothed target action, clipped to the action range.
            let noise = Tensor::from_vec(twin.smoothing_noise(n * act_dim), (n, act_dim), &self.device)?;
            next_actions = (next_actions + noise)?.clamp(-1f32, 1f32)?;
        }
        let next_sa = Tensor::cat(&[&next_obs, &next_actions], 1)?;
        let mut q_next = self.critic_target.forward(&next_sa)?;
        if let Some(twin) = &self.twin {
            // TD3: the smaller of the two target critics.
            q_next = q_next.minimum(&twin.target.forward(&next_sa)?)?;
        }
        let y = (rewards + (discount * q_next)?)?.detach();

        // Eq. 20: critic regression onto y, each row weighted by its importance-sampling weight
        // under prioritised replay (1 when uniform).
        let sa = Tensor::cat(&[&obs, &actions], 1)?;
        let weights = weight_column(&b.weights, &self.device)?;
        let regress = |critic: &Mlp| -> Result<(Tensor, Tensor, Tensor)> {
            let q = critic.forward(&sa)?;
            let td = (&q - &y)?;
            let loss = weighted_mse(&td, weights.as_ref())?;
            Ok((q, td, loss))
        };
        if let Some(twin) = self.twin.as_mut() {
            let (_, _, loss) = regress(&twin.critic)?;
            twin.opt.step(&loss.backward()?)?;
        }
        let (q, td, critic_loss) = regress(&self.critic)?;
        if weights.is_some() {
            self.scratch.td_errors = td.flatten_all()?.to_vec1()?;
        }
        let grads = critic_loss.backward()?;
        self.critic_opt.step(&grads)?;

        // Eq. 18-19: the actor ascends Q(s, mu(s)) (through the critic just updated); TD3 only
        // every `policy_delay` updates, and its targets with it.
        let mut actor_loss = 0.0;
        if self.is_policy_update() {
            let mu = self.actor.forward(&obs)?;
            let loss = self.critic.forward(&Tensor::cat(&[&obs, &mu], 1)?)?.mean_all()?.neg()?;
            let grads = loss.backward()?;
            self.actor_opt.step(&grads)?;
            actor_loss = loss.to_scalar::<f32>()?;
            self.soft_update_targets(None)?;
        }
        self.updates += 1;
        Ok(UpdateStats { critic_loss: critic_loss.to_scalar::<f32>()?, actor_loss, q_mean: q.mean_all()?.to_scalar::<f32>()? })
    }

    /// Eq. 22: targets trail the online networks (TD3's second target too).
    /// Moves the target actor `tau` of the way to the actor (DAgger's policy average; DAgger has
    /// no other use for it).
    pub(crate) fn average_actor(&self, tau: f64) -> Result<()> {
        soft_update(&self.actor_target.vars(), &self.actor.vars(), tau, None)
    }

    /// Long parameters are split over `second` when it is given (the fused update's engine).
    pub(crate) fn soft_update_targets(&self, mut second: Option<&mut SecondThread>) -> Result<()> {
        soft_update(&self.actor_target.vars(), &self.actor.vars(), self.cfg.tau, second.as_deref_mut())?;
        soft_update(&self.critic_target.vars(), &self.critic.vars(), self.cfg.tau, second.as_deref_mut())?;
        if let Some(t) = &self.twin {
            soft_update(&t.target.vars(), &t.critic.vars(), self.cfg.tau, second)?;
        }
        Ok(())
    }

    /// One behaviour-cloning step of the actor toward the batch's actions (fused kernel).
    pub fn behaviour_clone(&mut self, b: &Batch) -> Result<f32> {
        self.with_fused_buffers(|agent, scratch, mm| agent.behaviour_clone_fused(b, scratch, mm))
    }

    /// Per-row `Q(s, a) - y` of the last critic step on a prioritised (weighted) batch: what
    /// prioritised replay ranks by (the fused kernel fills it on every step, the candle one on
    /// weighted batches).
    pub fn td_errors(&self) -> &[f32] {
        &self.scratch.td_errors
    }

    /// Per-row `|mu(s) - a|` of the last behaviour-cloning step (DAgger's priorities).
    pub fn label_errors(&self) -> &[f32] {
        &self.scratch.label_errors
    }

    /// Runs `f` with the fused kernel's reused buffers and matrix engine (made on first use)
    /// lent out of `self`, so `f` can take `&mut self` as well.
    fn with_fused_buffers<T>(
        &mut self,
        f: impl FnOnce(&mut Self, &mut crate::fused::FusedScratch, &mut crate::sgemm::Matmul) -> Result<T>,
    ) -> Result<T> {
        let mut scratch = std::mem::take(&mut self.scratch);
        let mut mm = self.matmul.take().unwrap_or_else(|| crate::sgemm::Matmul::new(crate::sgemm::best_kernel(), self.cfg.threads));
        let out = f(self, &mut scratch, &mut mm);
        self.scratch = scratch;
        self.matmul = Some(mm);
        out
    }

    /// Scales both learning rates to `scale` times their configured values (a schedule).
    pub fn scale_learning_rates(&mut self, scale: f64) {
        self.actor_opt.set_lr(self.cfg.actor_optim.lr * scale);
        self.critic_opt.set_lr(self.cfg.critic_optim.lr * scale);
        if let Some(t) = self.twin.as_mut() {
            t.opt.set_lr(self.cfg.critic_optim.lr * scale);
        }
        if let Some(s) = self.sac.as_mut() {
            s.std_opt.set_lr(self.cfg.actor_optim.lr * scale);
        }
    }

    /// The next `updates` updates train only the critic (the fused kernel's warm-up).
    pub fn freeze_actor_for(&mut self, updates: u64) {
        self.actor_frozen_until = self.updates + updates;
    }

    /// Starts the actor (and its target) from `w`, which must have the actor's shape.
    pub fn load_actor(&self, w: &crl_shared::network::MlpWeights) -> anyhow::Result<()> {
        if &w.spec != self.actor.spec() {
            anyhow::bail!("the initial actor is {:?}, the configured one {:?}", w.spec, self.actor.spec());
        }
        let net = Mlp::from_weights(w).map_err(anyhow::Error::msg)?;
        self.actor.copy_from(&net)?;
        self.actor_target.copy_from(&net)?;
        Ok(())
    }

    /// Copies the online networks into the targets (after behaviour cloning).
    pub fn sync_targets(&self) -> Result<()> {
        self.actor_target.copy_from(&self.actor)?;
        if let Some(t) = &self.twin {
            t.target.copy_from(&t.critic)?;
        }
        self.critic_target.copy_from(&self.critic)
    }

    /// The online actor.
    pub fn actor(&self) -> &Mlp {
        &self.actor
    }
    /// The online critic.
    pub fn critic(&self) -> &Mlp {
        &self.critic
    }
    /// The target networks `(actor, critic)`.
    pub fn targets(&self) -> (&Mlp, &Mlp) {
        (&self.actor_target, &self.critic_target)
    }
    /// The optimiser states `(actor, critic)`.
    pub fn optimiser_states(&self) -> (AdamState, AdamState) {
        (self.actor_opt.state(), self.critic_opt.state())
    }
    /// Restores optimiser states and the update counter from a checkpoint.
    pub fn restore_optimisers(&mut self, actor: AdamState, critic: AdamState, updates: u64) -> std::result::Result<(), String> {
        self.actor_opt.restore(actor)?;
        self.critic_opt.restore(critic)?;
        self.updates = updates;
        Ok(())
    }
    /// Updates performed.
    pub fn updates(&self) -> u64 {
        self.updates
    }
    /// The configuration.
    pub fn config(&self) -> &DdpgConfig {
        &self.cfg
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A deterministic batch of `n` rows with a constant reward and discount.
    pub(crate) fn batch(n: usize, obs_dim: usize, discount: f32, reward: f32) -> Batch {
        Batch {
            len: n,
            obs: (0..n * obs_dim).map(|i| (i as f32 * 0.13).sin()).collect(),
            actions: (0..n * 3).map(|i| (i as f32 * 0.29).cos()).collect(),
            rewards: vec![reward; n],
            next_obs: (0..n * obs_dim).map(|i| (i as f32 * 0.17).cos()).collect(),
            discount: vec![discount; n],
            ..Batch::default()
        }
    }

    /// The paper's settings with the small A1 networks.
    pub(crate) fn small() -> DdpgConfig {
        DdpgConfig { actor_architecture: Architecture::A1, critic_architecture: Architecture::A1, ..DdpgConfig::default() }
    }

    /// With every successor terminal the target is the reward alone: the critic fitted on a
    /// constant reward converges to it, whatever the target networks say.
    #[test]
    fn terminal_transitions_do_not_bootstrap() {
        let mut agent = Ddpg::new(DdpgConfig { critic_optim: AdamConfig { lr: 3e-3, ..Default::default() }, ..small() }, 5, 3, 0).unwrap();
        let b = batch(32, 5, 0.0, 2.0);
        for _ in 0..300 {
            agent.update(&b).unwrap();
        }
        let s = agent.update(&b).unwrap();
        assert!((s.q_mean - 2.0).abs() < 0.05, "Q = {}", s.q_mean);
    }

    /// Without termination the critic's target includes gamma Q'(s'): with reward 1 and the
    /// slow targets it moves well past the reward alone.
    #[test]
    fn non_terminal_transitions_bootstrap() {
        let cfg = DdpgConfig { tau: 0.05, critic_optim: AdamConfig { lr: 3e-3, ..Default::default() }, ..small() };
        let mut agent = Ddpg::new(cfg, 5, 3, 0).unwrap();
        let b = batch(32, 5, 0.99, 1.0);
        for _ in 0..400 {
            agent.update(&b).unwrap();
        }
        let s = agent.update(&b).unwrap();
        assert!(s.q_mean > 3.0, "Q = {} should grow toward 1 / (1 - 0.99)", s.q_mean);
    }

    fn values(nets: &[&Mlp]) -> Vec<f32> {
        nets.iter().flat_map(|m| m.to_weights().unwrap().tensors.into_iter().flat_map(|(_, _, v)| v)).collect()
    }

    /// TD3 moves the actor and every target only on each `policy_delay`-th update; both critics
    /// move on every one.
    #[test]
    fn td3_delays_the_actor_and_the_targets() {
        let td3 = Td3Config { policy_delay: 3, ..Td3Config::default() };
        let mut agent = Ddpg::new(small(), 5, 3, 1).unwrap().with_twin_critic(td3, 1).unwrap();
        let b = batch(32, 5, 0.99, 1.0);
        let slow = |a: &Ddpg| {
            let t = a.twin().unwrap();
            values(&[a.actor(), a.targets().0, a.targets().1, &t.target])
        };
        let fast = |a: &Ddpg| values(&[a.critic(), &a.twin().unwrap().critic]);
        let (slow0, mut fast_before) = (slow(&agent), fast(&agent));
        for k in 1..=2 {
            let s = agent.step(&b).unwrap();
            assert_eq!(slow(&agent), slow0, "update {k} moved the actor or a target");
            assert_eq!(s.actor_loss, 0.0);
            let f = fast(&agent);
            assert_ne!(f, fast_before, "update {k} left a critic alone");
            fast_before = f;
        }
        agent.step(&b).unwrap();
        let moved = slow(&agent);
        let actor_len = values(&[agent.actor()]).len();
        assert_ne!(moved[..actor_len], slow0[..actor_len], "the third update moves the actor");
        assert_ne!(moved[actor_len..], slow0[actor_len..], "and the targets");
    }

    /// The target bootstraps from the smaller target critic: with the second target critic the
    /// first's plus 10 the TD errors are DDPG's; with it minus 10 every bootstrapping row's
    /// target falls by `10 discount`.
    #[test]
    fn td3_bootstraps_from_the_smaller_of_its_target_critics() {
        let b = batch(32, 5, 0.9, 0.5);
        let mut ddpg = Ddpg::new(small(), 5, 3, 4).unwrap();
        ddpg.step(&b).unwrap();
        let reference = ddpg.td_errors().to_vec();
        let no_noise = Td3Config { policy_noise: 0.0, ..Td3Config::default() };
        for shift in [10.0f32, -10.0] {
            let fresh = Ddpg::new(small(), 5, 3, 4).unwrap();
            let target = fresh.targets().1.deep_clone().unwrap();
            let bias = &target.layers().last().unwrap().bias;
            bias.set(&(bias.as_tensor() + shift as f64).unwrap()).unwrap();
            let rng = ChaCha8Rng::seed_from_u64(0);
            let mut td3 = fresh.with_twin(no_noise, Ddpg::new(small(), 5, 3, 9).unwrap().critic().clone(), target, rng).unwrap();
            td3.step(&b).unwrap();
            let expect_shift = shift.min(0.0);
            for (i, (got, want)) in td3.td_errors().iter().zip(&reference).enumerate() {
                let want = want - 0.9 * expect_shift;
                assert!((got - want).abs() < 1e-4, "shift {shift}, row {i}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn td3_smoothing_noise_is_gaussian_and_clipped() {
        let agent = |cfg| Ddpg::new(small(), 5, 3, 1).unwrap().with_twin_critic(cfg, 1).unwrap();
        let mut a = agent(Td3Config { policy_noise: 1.0, noise_clip: 0.5, policy_delay: 2 });
        let e = a.twin.as_mut().unwrap().smoothing_noise(10_000);
        assert!(e.iter().all(|v| v.abs() <= 0.5));
        let at_clip = e.iter().filter(|v| v.abs() == 0.5).count();
        // P(|N(0, 1)| > 0.5) = 0.617.
        assert!((5_700..6_600).contains(&at_clip), "{at_clip} of 10000 clipped");
        let mut a = agent(Td3Config { policy_noise: 0.2, noise_clip: 10.0, policy_delay: 2 });
        let e = a.twin.as_mut().unwrap().smoothing_noise(10_000);
        let mean = e.iter().sum::<f32>() / 1e4;
        let sd = (e.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 1e4).sqrt();
        assert!(mean.abs() < 0.01 && (sd - 0.2).abs() < 0.01, "mean {mean}, sd {sd}");
    }

    #[test]
    fn the_same_seed_and_batches_give_bit_identical_updates() {
        let b = batch(16, 7, 0.99, -0.5);
        let run = || {
            let mut a = Ddpg::new(small(), 7, 3, 9).unwrap();
            (0..5).map(|_| a.update(&b).unwrap()).collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }
}
