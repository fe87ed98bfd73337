//! SAC (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications") on the DDPG
//! agent: two critics bootstrapping from the smaller target (TD3's second critic, reused), a
//! tanh-squashed Gaussian policy trained through the reparameterisation, the entropy bonus in
//! the target and the actor loss, and a temperature learned toward a target entropy.
//!
//! One deviation keeps the actor file format: the policy's log standard deviation is a learned
//! vector, not a second output head, so the actor network is DDPG's and `tanh(mean(s))` is
//! exactly the exported deterministic actor. The workers act with that actor plus their
//! configured noise (SAC is off-policy, so any behaviour policy's data is valid), not by
//! sampling the learned distribution. Runs on candle's autograd (no fused kernel).

use candle_core::{Device, Result, Tensor, Var};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::ddpg::{weight_column, weighted_mse, Ddpg, Td3Config, UpdateStats};
use crate::optim::{Adam, AdamConfig};
use crate::replay::Batch;

/// SAC's own hyperparameters (`[sac]`, used with `learner = "sac"`); the rest of `[ddpg]`
/// (networks, learning rates, gamma, tau, batch) applies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// The temperature alpha at the start: the weight of the entropy bonus.
    pub init_alpha: f64,
    /// Learn alpha so that the policy's entropy tracks `target_entropy`; off: alpha stays.
    pub autotune: bool,
    /// The entropy the temperature steers toward (Haarnoja et al.: minus the action dimension).
    pub target_entropy: f64,
    /// Adam learning rate of `log alpha`.
    pub alpha_lr: f64,
    /// The policy's log standard deviation at the start (per action component).
    pub init_log_std: f64,
    /// Lower bound of the log standard deviation (a tanh maps the parameter into the bounds, so
    /// the gradient never vanishes at a clamp).
    pub log_std_min: f64,
    /// Upper bound of the log standard deviation.
    pub log_std_max: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        // CleanRL's continuous-action SAC: alpha 0.2 learned, target entropy -|A|, log std in
        // [-5, 2].
        Self {
            init_alpha: 0.2,
            autotune: true,
            target_entropy: -3.0,
            alpha_lr: 1e-3,
            init_log_std: -1.0,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

impl SacConfig {
    /// Checks ranges; the message names the field (under `sac.`).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let bad = |f: &str, why: String| Err(format!("invalid configuration field `sac.{f}`: {why}"));
        if !(self.init_alpha.is_finite() && self.init_alpha > 0.0) {
            return bad("init_alpha", format!("must be a positive number, got {}", self.init_alpha));
        }
        if !(self.alpha_lr.is_finite() && self.alpha_lr > 0.0) {
            return bad("alpha_lr", format!("must be a positive number, got {}", self.alpha_lr));
        }
        if !self.target_entropy.is_finite() {
            return bad("target_entropy", format!("must be a finite number, got {}", self.target_entropy));
        }
        if !(self.log_std_min.is_finite() && self.log_std_max.is_finite() && self.log_std_min < self.log_std_max) {
            return bad("log_std_min", format!("must be finite and below log_std_max ({} vs {})", self.log_std_min, self.log_std_max));
        }
        if !(self.init_log_std > self.log_std_min && self.init_log_std < self.log_std_max) {
            return bad(
                "init_log_std",
                format!(
                    "must lie strictly between log_std_min and log_std_max ({} not in ({}, {}))",
                    self.init_log_std, self.log_std_min, self.log_std_max
                ),
            );
        }
        Ok(())
    }

    /// The second critic's settings: SAC moves the actor on every update and adds no target
    /// smoothing noise (its own noise is the policy's).
    pub fn twin_config() -> Td3Config {
        Td3Config { policy_noise: 0.0, noise_clip: 0.0, policy_delay: 1 }
    }
}

/// SAC's parameters beyond DDPG's networks and TD3's second critic: the log standard deviation
/// (through its bounding tanh) and the log temperature, with their optimisers.
pub struct SacState {
    pub(crate) cfg: SacConfig,
    /// `(1, act_dim)`; `log_std = min + (max - min) (tanh(raw) + 1) / 2`.
    pub(crate) log_std_raw: Var,
    /// `(1, 1)`.
    pub(crate) log_alpha: Var,
    /// Steps `log_std_raw` at the actor's learning rate.
    pub(crate) std_opt: Adam,
    /// Steps `log_alpha` at `alpha_lr`.
    pub(crate) alpha_opt: Adam,
}

impl SacState {
    /// Fresh parameters at `init_log_std` and `init_alpha`, for `act_dim` action components.
    pub fn new(cfg: SacConfig, act_dim: usize, actor_optim: AdamConfig) -> Result<Self> {
        // Inverts the bounding map at the initial value.
        let unit = 2.0 * (cfg.init_log_std - cfg.log_std_min) / (cfg.log_std_max - cfg.log_std_min) - 1.0;
        let raw = Tensor::full(unit.atanh() as f32, (1, act_dim), &Device::Cpu)?;
        let alpha = Tensor::full(cfg.init_alpha.ln() as f32, (1, 1), &Device::Cpu)?;
        Self::from_tensors(cfg, raw, alpha, actor_optim)
    }

    /// From stored values (a checkpoint's), optimisers at zero.
    pub fn from_tensors(cfg: SacConfig, log_std_raw: Tensor, log_alpha: Tensor, actor_optim: AdamConfig) -> Result<Self> {
        let (log_std_raw, log_alpha) = (Var::from_tensor(&log_std_raw)?, Var::from_tensor(&log_alpha)?);
        let std_opt = Adam::new(vec![log_std_raw.clone()], actor_optim);
        let alpha_opt = Adam::new(vec![log_alpha.clone()], AdamConfig { lr: cfg.alpha_lr, ..actor_optim });
        Ok(Self { cfg, log_std_raw, log_alpha, std_opt, alpha_opt })
    }

    /// The bounded log standard deviation, `(1, act_dim)`, differentiable in the raw parameter.
    pub fn log_std(&self) -> Result<Tensor> {
        let (lo, hi) = (self.cfg.log_std_min, self.cfg.log_std_max);
        ((self.log_std_raw.as_tensor().tanh()? + 1.0)? * (0.5 * (hi - lo)))? + lo
    }

    /// The temperature now.
    pub fn alpha(&self) -> Result<f32> {
        self.log_alpha.as_tensor().exp()?.flatten_all()?.to_vec1::<f32>().map(|v| v[0])
    }
}

/// `n` standard-normal draws from `rng`.
pub(crate) fn standard_normal(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.sample::<f64, _>(StandardNormal) as f32).collect()
}

impl Ddpg {
    /// Makes this agent SAC: a second critic initialised from `seed` and the policy's spread
    /// and temperature at their configured starts.
    pub fn with_sac(self, cfg: SacConfig, seed: u64) -> Result<Self> {
        let sac = SacState::new(cfg, self.actor.spec().out_dim, self.cfg.actor_optim)?;
        self.with_twin_critic(SacConfig::twin_config(), seed)?.with_sac_state(sac)
    }

    /// Attaches SAC's parameters (after a second critic).
    pub fn with_sac_state(mut self, sac: SacState) -> Result<Self> {
        if self.twin.is_none() {
            candle_core::bail!("SAC needs the second critic first");
        }
        if sac.log_std_raw.dims() != [1, self.actor.spec().out_dim] || sac.log_alpha.dims() != [1, 1] {
            candle_core::bail!(
                "SAC parameters of the wrong shape: log std {:?}, log alpha {:?}",
                sac.log_std_raw.dims(),
                sac.log_alpha.dims()
            );
        }
        self.sac = Some(sac);
        Ok(self)
    }

    /// SAC's parameters, if this agent is SAC.
    pub fn sac(&self) -> Option<&SacState> {
        self.sac.as_ref()
    }

    /// `a = tanh(mean(s) + std eps)` and `log pi(a | s)` (`(n, 1)`), differentiable in the
    /// actor and the log standard deviation.
    pub(crate) fn sample_policy(&self, sac: &SacState, obs: &Tensor, eps: &Tensor) -> Result<(Tensor, Tensor)> {
        let mean = self.actor.forward_pre_output(obs)?;
        let log_std = sac.log_std()?;
        let u = (mean + eps.broadcast_mul(&log_std.exp()?)?)?;
        let a = u.tanh()?;
        // log N(u; mean, std) with u - mean = std eps; then the tanh's change of variables.
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let gauss = ((eps.sqr()? * -0.5)?.broadcast_sub(&log_std)? - half_log_2pi)?.sum_keepdim(1)?;
        let squash = ((a.sqr()?.neg()? + (1.0 + 1e-6))?.log()?).sum_keepdim(1)?;
        Ok((a, (gauss - squash)?))
    }

    /// One SAC update on `b`: the soft target from the online policy at `s'`, both critics'
    /// regression, the actor and log-std step on `alpha log pi - min Q`, the temperature step,
    /// and the soft target update.
    pub(crate) fn update_sac(&mut self, b: &Batch) -> Result<UpdateStats> {
        let (n, obs_dim, act_dim) = (b.len, self.actor.spec().in_dim, self.actor.spec().out_dim);
        let dev = Device::Cpu;
        let obs = Tensor::from_slice(&b.obs, (n, obs_dim), &dev)?;
        let actions = Tensor::from_slice(&b.actions, (n, act_dim), &dev)?;
        let rewards = Tensor::from_slice(&b.rewards, (n, 1), &dev)?;
        let next_obs = Tensor::from_slice(&b.next_obs, (n, obs_dim), &dev)?;
        let discount = Tensor::from_slice(&b.discount, (n, 1), &dev)?;
        let Some(twin) = self.twin.as_mut() else {
            candle_core::bail!("update_sac on an agent without a second critic");
        };
        let (eps_next, eps) = (standard_normal(&mut twin.rng, n * act_dim), standard_normal(&mut twin.rng, n * act_dim));
        // Lent out of `self` so its optimisers can step beside the networks'.
        let Some(mut sac) = self.sac.take() else {
            candle_core::bail!("update_sac on an agent without SAC's parameters");
        };
        let out = self.sac_step(&mut sac, &obs, &actions, &rewards, &next_obs, &discount, &b.weights, eps_next, eps);
        self.sac = Some(sac);
        out
    }

    #[allow(clippy::too_many_arguments)]
    fn sac_step(
        &mut self,
        sac: &mut SacState,
        obs: &Tensor,
        actions: &Tensor,
        rewards: &Tensor,
        next_obs: &Tensor,
        discount: &Tensor,
        weights: &[f32],
        eps_next: Vec<f32>,
        eps: Vec<f32>,
    ) -> Result<UpdateStats> {
        let (n, act_dim) = actions.dims2()?;
        let dev = Device::Cpu;
        let alpha = sac.alpha()? as f64;
        let twin = self.twin.as_ref().expect("with_sac_state checked the second critic");

        // y = r + gamma^k (1 - terminal) (min Q'(s', a') - alpha log pi(a' | s')), a' ~ pi(s').
        let eps_next = Tensor::from_vec(eps_next, (n, act_dim), &dev)?;
        let (a_next, logp_next) = self.sample_policy(sac, next_obs, &eps_next)?;
        let next_sa = Tensor::cat(&[next_obs, &a_next], 1)?;
        let q_next = self.critic_target.forward(&next_sa)?.minimum(&twin.target.forward(&next_sa)?)?;
        let y = (rewards + (discount * (q_next - (logp_next * alpha)?)?)?)?.detach();

        let sa = Tensor::cat(&[obs, actions], 1)?;
        let w = weight_column(weights, &dev)?;
        let td2 = (twin.critic.forward(&sa)? - &y)?;
        let grads2 = weighted_mse(&td2, w.as_ref())?.backward()?;
        let q1 = self.critic.forward(&sa)?;
        let td1 = (&q1 - &y)?;
        if w.is_some() {
            self.scratch.td_errors = td1.flatten_all()?.to_vec1()?;
        }
        let critic_loss = weighted_mse(&td1, w.as_ref())?;
        let grads1 = critic_loss.backward()?;
        self.critic_opt.step(&grads1)?;
        self.twin.as_mut().expect("checked above").opt.step(&grads2)?;
        let twin = self.twin.as_ref().expect("checked above");

        // The actor (and the spread) descend alpha log pi(a | s) - min Q(s, a), a = tanh(mean + std eps),
        // through the critics just updated.
        let mut actor_loss = 0.0;
        let eps = Tensor::from_vec(eps, (n, act_dim), &dev)?;
        let (a, logp) = self.sample_policy(sac, obs, &eps)?;
        if self.updates >= self.actor_frozen_until {
            let sa_pi = Tensor::cat(&[obs, &a], 1)?;
            let q_pi = self.critic.forward(&sa_pi)?.minimum(&twin.critic.forward(&sa_pi)?)?;
            let loss = ((&logp * alpha)? - q_pi)?.mean_all()?;
            let grads = loss.backward()?;
            self.actor_opt.step(&grads)?;
            sac.std_opt.step(&grads)?;
            actor_loss = loss.to_scalar::<f32>()?;
            if sac.cfg.autotune {
                // d/d(log alpha) of -log alpha (log pi + target): alpha rises while the entropy
                // (-log pi) is below the target and falls while it is above.
                let gap = (logp.detach() + sac.cfg.target_entropy)?;
                let loss = sac.log_alpha.as_tensor().broadcast_mul(&gap)?.mean_all()?.neg()?;
                sac.alpha_opt.step(&loss.backward()?)?;
            }
        }
        self.soft_update_targets(None)?;
        self.updates += 1;
        let q_mean = q1.mean_all()?.to_scalar::<f32>()?;
        Ok(UpdateStats { critic_loss: critic_loss.to_scalar::<f32>()?, actor_loss, q_mean })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddpg::tests::{batch, small};

    fn agent(cfg: SacConfig, seed: u64) -> Ddpg {
        Ddpg::new(small(), 5, 3, seed).unwrap().with_sac(cfg, seed).unwrap()
    }

    /// The sampled action and its log density against the textbook formula in f64:
    /// `log pi(a) = sum_j log N(u_j; m_j, s_j) - log(1 - tanh(u_j)^2)`, `u = m + s eps`; the
    /// spread starts at `init_log_std` and the temperature at `init_alpha`.
    #[test]
    fn the_policy_density_is_the_squashed_gaussian_one() {
        let cfg = SacConfig { init_log_std: -0.7, init_alpha: 0.3, ..SacConfig::default() };
        let a = agent(cfg, 2);
        let sac = a.sac().unwrap();
        let log_std: Vec<f32> = sac.log_std().unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(log_std.iter().all(|v| (v + 0.7).abs() < 1e-5), "{log_std:?}");
        assert!((sac.alpha().unwrap() - 0.3).abs() < 1e-6);

        let (n, d) = (4, 5);
        let obs_v: Vec<f32> = (0..n * d).map(|i| (i as f32 * 0.41).sin()).collect();
        let eps_v: Vec<f32> = (0..n * 3).map(|i| (i as f32 * 0.77).cos() * 1.5).collect();
        let obs = Tensor::from_slice(&obs_v, (n, d), &Device::Cpu).unwrap();
        let eps = Tensor::from_slice(&eps_v, (n, 3), &Device::Cpu).unwrap();
        let (act, logp) = a.sample_policy(sac, &obs, &eps).unwrap();
        let mean: Vec<f32> = a.actor().forward_pre_output(&obs).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let act: Vec<f32> = act.flatten_all().unwrap().to_vec1().unwrap();
        let logp: Vec<f32> = logp.flatten_all().unwrap().to_vec1().unwrap();
        let s = (-0.7f64).exp();
        for row in 0..n {
            let mut want = 0.0;
            for j in 0..3 {
                let k = row * 3 + j;
                let u = mean[k] as f64 + s * eps_v[k] as f64;
                assert!((act[k] as f64 - u.tanh()).abs() < 1e-5, "row {row}, component {j}");
                let gauss = -0.5 * ((u - mean[k] as f64) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                want += gauss - (1.0 - u.tanh().powi(2) + 1e-6).ln();
            }
            assert!((logp[row] as f64 - want).abs() < 1e-3, "row {row}: {} vs {want}", logp[row]);
        }
    }

    /// The temperature rises while the policy's entropy is below the target and falls while it
    /// is above; off, it stays.
    #[test]
    fn the_temperature_follows_the_entropy_target() {
        let b = batch(32, 5, 0.99, -1.0);
        let alpha_after = |target_entropy: f64, autotune: bool| {
            let mut a = agent(SacConfig { target_entropy, autotune, ..SacConfig::default() }, 3);
            for _ in 0..20 {
                a.step(&b).unwrap();
            }
            a.sac().unwrap().alpha().unwrap()
        };
        // The policy's entropy starts near 1 (0.5 ln(2 pi e) - 1 per component, less the squash).
        let (up, down, fixed) = (alpha_after(10.0, true), alpha_after(-50.0, true), alpha_after(-50.0, false));
        assert!(up > 0.2 * 1.01, "alpha {up} should rise toward a high entropy target");
        assert!(down < 0.2 * 0.99, "alpha {down} should fall with a low one");
        assert!((fixed - 0.2).abs() < 1e-6, "without autotune alpha stays: {fixed}");
    }

    /// With every successor terminal the soft target is the reward alone (no bootstrap and no
    /// entropy bonus): both critics converge to it.
    #[test]
    fn terminal_transitions_take_the_reward_alone() {
        let mut cfg = small();
        cfg.critic_optim.lr = 3e-3;
        let mut a = Ddpg::new(cfg, 5, 3, 0).unwrap().with_sac(SacConfig::default(), 0).unwrap();
        let b = batch(32, 5, 0.0, 2.0);
        for _ in 0..300 {
            a.step(&b).unwrap();
        }
        let s = a.step(&b).unwrap();
        assert!((s.q_mean - 2.0).abs() < 0.05, "Q = {}", s.q_mean);
        let sa = Tensor::cat(
            &[Tensor::from_slice(&b.obs, (32, 5), &Device::Cpu).unwrap(), Tensor::from_slice(&b.actions, (32, 3), &Device::Cpu).unwrap()],
            1,
        )
        .unwrap();
        let q2 = a.twin().unwrap().critic.forward(&sa).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
        assert!((q2 - 2.0).abs() < 0.05, "second critic Q = {q2}");
    }

    /// The actor step moves the policy toward higher Q: with a reward that favours positive
    /// actions (a critic trained on it), the mean action rises.
    #[test]
    fn the_actor_climbs_the_critic() {
        let mut cfg = small();
        cfg.critic_optim.lr = 3e-3;
        let mut a =
            Ddpg::new(cfg, 5, 3, 1).unwrap().with_sac(SacConfig { autotune: false, init_alpha: 0.01, ..SacConfig::default() }, 1).unwrap();
        let mut b = batch(64, 5, 0.0, 0.0);
        // Reward = sum of the action's components: Q(s, a) = sum a is best at a = (1, 1, 1).
        b.rewards = b.actions.chunks(3).map(|c| c.iter().sum()).collect();
        let obs = Tensor::from_slice(&b.obs, (64, 5), &Device::Cpu).unwrap();
        let mean_action = |a: &Ddpg| a.actor().forward(&obs).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
        let before = mean_action(&a);
        for _ in 0..400 {
            a.step(&b).unwrap();
        }
        let after = mean_action(&a);
        assert!(after > before + 0.3, "mean action {before} -> {after}");
    }

    #[test]
    fn bad_settings_are_named() {
        for (edit, field) in [
            ((|c: &mut SacConfig| c.init_alpha = 0.0) as fn(&mut SacConfig), "init_alpha"),
            (|c| c.alpha_lr = f64::NAN, "alpha_lr"),
            (|c| c.target_entropy = f64::INFINITY, "target_entropy"),
            (|c| c.log_std_min = 3.0, "log_std_min"),
            (|c| c.init_log_std = 2.0, "init_log_std"),
        ] {
            let mut c = SacConfig::default();
            edit(&mut c);
            assert!(c.validate().unwrap_err().contains(&format!("sac.{field}")), "{field}");
        }
        SacConfig::default().validate().unwrap();
    }
}
