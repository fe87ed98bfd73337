//! DDPG (Lillicrap et al.; the paper's section 3.2): actor, critic, their targets and optimisers,
//! and the update, in the paper's order.

use candle_core::{Device, Result, Tensor};
use crl_shared::network::{Architecture, Mlp, MlpSpec, OutputActivation};
use serde::{Deserialize, Serialize};

use crate::optim::{soft_update, Adam, AdamConfig, AdamState};
use crate::replay::Batch;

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
    /// Threads of the fused update's matrix products (the result is bit-identical for any count).
    /// 1 by default: on the development machine the hand-off to a second rayon thread costs more
    /// than it saves at these sizes (`docs/learner.md`).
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
        }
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
    scratch: crate::fused::FusedScratch,
    matmul: Option<crate::sgemm::Matmul>,
    /// Updates before this count train only the critic (warm-up after behaviour cloning).
    pub(crate) actor_frozen_until: u64,
}

/// Network shapes for an observation and action size.
pub fn network_specs(cfg: &DdpgConfig, obs_dim: usize, act_dim: usize) -> (MlpSpec, MlpSpec) {
    let (ah, aa) = cfg.actor_architecture.spec();
    let (ch, ca) = cfg.critic_architecture.spec();
    (
        MlpSpec { in_dim: obs_dim, hidden: ah, out_dim: act_dim, activation: aa, output: OutputActivation::Tanh },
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
        })
    }

    /// One update with the configured kernel and thread count.
    pub fn step(&mut self, b: &Batch) -> Result<UpdateStats> {
        self.step_with_demos(b, None)
    }

    /// One update, with a demonstration batch for the behaviour-cloning term when configured.
    pub fn step_with_demos(&mut self, b: &Batch, demos: Option<&Batch>) -> Result<UpdateStats> {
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
        let next_actions = self.actor_target.forward(&next_obs)?;
        let q_next = self.critic_target.forward(&Tensor::cat(&[&next_obs, &next_actions], 1)?)?;
        let y = (rewards + (discount * q_next)?)?.detach();

        // Eq. 20: critic regression onto y, each row weighted by its importance-sampling weight
        // under prioritised replay (1 when uniform).
        let q = self.critic.forward(&Tensor::cat(&[&obs, &actions], 1)?)?;
        let td = (&q - &y)?;
        let critic_loss = match b.weights.is_empty() {
            true => td.sqr()?.mean_all()?,
            false => {
                self.scratch.td_errors = td.flatten_all()?.to_vec1()?;
                (td.sqr()? * Tensor::from_slice(&b.weights, (n, 1), &self.device)?)?.mean_all()?
            }
        };
        let grads = critic_loss.backward()?;
        self.critic_opt.step(&grads)?;

        // Eq. 18-19: the actor ascends Q(s, mu(s)) (through the critic just updated).
        let mu = self.actor.forward(&obs)?;
        let actor_loss = self.critic.forward(&Tensor::cat(&[&obs, &mu], 1)?)?.mean_all()?.neg()?;
        let grads = actor_loss.backward()?;
        self.actor_opt.step(&grads)?;

        // Eq. 22: targets trail the online networks.
        soft_update(&self.actor_target.vars(), &self.actor.vars(), self.cfg.tau)?;
        soft_update(&self.critic_target.vars(), &self.critic.vars(), self.cfg.tau)?;
        self.updates += 1;
        Ok(UpdateStats {
            critic_loss: critic_loss.to_scalar::<f32>()?,
            actor_loss: actor_loss.to_scalar::<f32>()?,
            q_mean: q.mean_all()?.to_scalar::<f32>()?,
        })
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
mod tests {
    use super::*;

    fn batch(n: usize, obs_dim: usize, discount: f32, reward: f32) -> Batch {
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

    fn small() -> DdpgConfig {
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
