//! The training configuration: one tree whose `Default` is the project's default run, with the
//! paper's DDPG hyperparameters inside. Files give any subset, and a file may start from another
//! (`base`); `validate` names a bad field.

use std::path::Path;

use crl_rollout_worker::WorkerConfig;
use crl_shared::EnvConfig;
use serde::{Deserialize, Serialize};

use crate::ddpg::{DdpgConfig, Td3Config};
use crate::sac::SacConfig;

/// Deepest chain of `base` files a configuration may name; a chain that loops ends here.
pub const MAX_BASE_DEPTH: usize = 8;

/// `table` (read from `path`) laid over its `base` file, which is laid over its own, and so on.
fn layered(path: &Path, mut table: toml::Table, depth: usize) -> Result<toml::Table, String> {
    let Some(base) = table.remove("base") else { return Ok(table) };
    let toml::Value::String(base) = base else {
        return Err(format!("{}: `base` must be a file name in quotes, got {base}", path.display()));
    };
    if depth == MAX_BASE_DEPTH {
        return Err(format!(
            "{}: more than {MAX_BASE_DEPTH} `base` files deep; do the `base` files name each other in a loop?",
            path.display()
        ));
    }
    let base_path = path.parent().unwrap_or(Path::new(".")).join(&base);
    let (_, base_table) = read_table(&base_path).map_err(|e| format!("{e} (the base of {})", path.display()))?;
    let mut merged = layered(&base_path, base_table, depth + 1)?;
    overlay(&mut merged, table);
    Ok(merged)
}

/// The text of a configuration file and the table it parses to.
fn read_table(path: &Path) -> Result<(String, toml::Table), String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let table = text.parse().map_err(|e| format!("cannot parse {}: {e}", path.display()))?;
    Ok((text, table))
}

/// Lays `over` onto `into`: tables merge key by key, any other value replaces the one below.
fn overlay(into: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (into.get_mut(&key), value) {
            (Some(toml::Value::Table(below)), toml::Value::Table(above)) => overlay(below, above),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

/// Most DAgger students one run may train side by side (`schedule.students`).
pub const MAX_STUDENTS: usize = 8;

/// How training interleaves acting and learning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Stop after this many env steps (summed over instances).
    pub total_env_steps: u64,
    /// Stop after this much wall time in seconds (0: no limit).
    pub time_budget_s: f64,
    /// Updates start once the replay holds this many transitions.
    pub min_replay: usize,
    /// Gradient updates per env step (the replay ratio; the paper: 1).
    pub updates_per_env_step: f64,
    /// Replay capacity in transitions (the paper: 1e6).
    pub replay_capacity: usize,
    /// Workers get the new actor every this many updates.
    pub publish_every: u64,
    /// Local mode: the worker takes its next env step on a second thread while the learner runs
    /// the updates the earlier steps earned, so it acts with a policy one env step older. The
    /// schedule is fixed, so a run still reproduces bit for bit; off reproduces the runs made
    /// before it existed.
    pub overlap_acting: bool,
    /// Evaluate the deterministic actor every this many env steps (0: only at the end).
    pub eval_every_env_steps: u64,
    /// Episodes per periodic evaluation.
    pub eval_episodes: u64,
    /// Episodes of the final evaluation.
    pub final_eval_episodes: u64,
    /// First seed of every evaluation (below 2^63, disjoint from training seeds).
    pub eval_seed: u64,
    /// Write a checkpoint every this many updates (0: only at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk: the newest and the ones before it, for falling back past a
    /// corrupt file (at least 1).
    pub keep_checkpoints: usize,
    /// Behaviour-cloning steps of the actor on the replay (the baseline's demonstrations) when
    /// the worker's demonstration phase ends (0: none).
    pub bc_updates: u64,
    /// Updates after behaviour cloning that train only the critic, so the actor's first policy
    /// gradients come from a critic that has evaluated the cloned policy.
    pub critic_warmup_updates: u64,
    /// Capacity of the expert-label buffer when `worker.label_actions` is on (the DAgger
    /// aggregate: every visited state with the demonstrator's action there).
    pub label_capacity: usize,
    /// Both learning rates fall linearly with the env steps, from their configured values at
    /// the start to this fraction of them at `total_env_steps` (1: constant, the paper).
    pub final_lr_fraction: f64,
    /// DAgger: after each update the target actor (otherwise unused) moves this fraction of the
    /// way to the actor, a Polyak average over about `1 / tau` updates, and that average is the
    /// policy: the workers act with it, and the evaluations, the exported actor and the policy
    /// service use it. 0: off, the actor is the policy.
    pub policy_average_tau: f64,
    /// DAgger: this many students, each from its own initial weights, learn side by side from
    /// the one label buffer, one update each in turn (so the updates are shared, not
    /// multiplied). The evaluations act with the mean of their policies (an ensemble over
    /// initialisations, `crl_shared::controller::MeanAction`); the workers act with the first,
    /// and the run exports the first as `actor.safetensors` and student `k` as
    /// `actor-student{k}.safetensors` (`crl eval --policy` of all of them is the ensemble).
    /// Checkpoints hold every student. 1: one student.
    pub students: usize,
    /// DAgger with several students, local mode: the worker acts with the mean of every
    /// student's policy, the ensemble the evaluations run, so the labels come from the states
    /// that policy visits (Ross et al.'s DAgger asks for the learned policy's own states). Off:
    /// the workers act with the first student alone. The learner service refuses it (its
    /// workers receive one actor).
    pub workers_act_with_mean: bool,
}

impl ScheduleConfig {
    /// The learning-rate factor after `env_steps` env steps.
    pub fn lr_scale(&self, env_steps: u64) -> f64 {
        let done = (env_steps as f64 / self.total_env_steps.max(1) as f64).min(1.0);
        1.0 - (1.0 - self.final_lr_fraction) * done
    }
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            total_env_steps: 100_000,
            time_budget_s: 0.0,
            min_replay: 1_000,
            updates_per_env_step: 1.0,
            replay_capacity: 1_000_000,
            publish_every: 1,
            overlap_acting: false,
            eval_every_env_steps: 10_000,
            eval_episodes: 50,
            final_eval_episodes: 100,
            eval_seed: 1_000_000,
            checkpoint_every: 0,
            keep_checkpoints: 3,
            bc_updates: 0,
            critic_warmup_updates: 0,
            label_capacity: 1_000_000,
            final_lr_fraction: 1.0,
            policy_average_tau: 0.0,
            students: 1,
            workers_act_with_mean: false,
        }
    }
}

/// Prioritised replay (Schaul et al. 2016, proportional) of the buffer the learner's loss
/// samples: the replay for DDPG (priority: the TD error), the label buffer for DAgger (priority:
/// the distance between the actor's action and the label). Off by default (the paper samples
/// uniformly).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PriorityConfig {
    /// Sample by priority instead of uniformly.
    pub enabled: bool,
    /// Priority exponent: `P(i) ~ (|error_i| + epsilon)^alpha`, in [0, 1] (0: uniform).
    pub alpha: f64,
    /// Importance-sampling exponent at the start; it rises linearly with the env steps to
    /// `final_beta` at `schedule.total_env_steps` (1: full correction).
    pub beta: f64,
    /// Importance-sampling exponent at the end of the budget.
    pub final_beta: f64,
    /// Added to every error, so no slot's priority is zero.
    pub epsilon: f64,
}

impl Default for PriorityConfig {
    fn default() -> Self {
        // Schaul et al.'s proportional variant: alpha 0.6, beta 0.4 annealed to 1.
        Self { enabled: false, alpha: 0.6, beta: 0.4, final_beta: 1.0, epsilon: 1e-3 }
    }
}

impl PriorityConfig {
    /// The importance-sampling exponent after `done` (0..=1) of the budget.
    pub fn beta_at(&self, done: f64) -> f64 {
        self.beta + (self.final_beta - self.beta) * done.clamp(0.0, 1.0)
    }
}

/// Which learner turns experience into the actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerKind {
    /// DDPG (the paper), optionally with a behaviour-cloning term (`ddpg.bc_weight`).
    #[default]
    Ddpg,
    /// DAgger (Ross et al. 2011): the actor regresses on the demonstrator's labels at the
    /// states its own noisy rollouts visit; no critic. Needs `worker.label_actions`.
    Dagger,
    /// TD3 (Fujimoto et al. 2018): DDPG with a second critic (clipped double-Q targets), target
    /// policy smoothing and delayed actor updates (`[td3]`); the rest of `[ddpg]` applies.
    Td3,
    /// SAC (Haarnoja et al. 2018): two critics, a tanh-Gaussian policy and the entropy bonus
    /// with a learned temperature (`[sac]`; `crate::sac` says where it departs); the rest of
    /// `[ddpg]` applies.
    Sac,
}

impl LearnerKind {
    /// Learners with TD3's second critic.
    pub fn has_twin_critic(self) -> bool {
        matches!(self, Self::Td3 | Self::Sac)
    }
}

/// Everything a training run needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Scenario name.
    pub scenario: String,
    /// Run seed: networks, noise, replay sampling and training episodes derive from it.
    pub seed: u64,
    /// The environment.
    pub env: EnvConfig,
    /// The learner.
    pub learner: LearnerKind,
    /// DDPG's hyperparameters (with `learner = "dagger"`, only the actor's network and optimiser
    /// and the batch size are used).
    pub ddpg: DdpgConfig,
    /// TD3's own hyperparameters (with `learner = "td3"`).
    pub td3: Td3Config,
    /// SAC's own hyperparameters (with `learner = "sac"`).
    pub sac: SacConfig,
    /// How the (local) worker acts.
    pub worker: WorkerConfig,
    /// Acting/learning interleaving and budgets.
    pub schedule: ScheduleConfig,
    /// How the learner's loss samples its buffer.
    pub prioritized_replay: PriorityConfig,
    /// Start the actor from this exported actor file (`actor.safetensors` of a run, or one under
    /// `policies/`) instead of a fresh initialisation: fine-tuning a trained policy. Unset: fresh.
    pub init_actor: Option<String>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            scenario: "easy".into(),
            seed: 0,
            env: EnvConfig::default(),
            learner: LearnerKind::Ddpg,
            ddpg: DdpgConfig::default(),
            td3: Td3Config::default(),
            sac: SacConfig::default(),
            worker: WorkerConfig { num_envs: 8, ..WorkerConfig::default() },
            schedule: ScheduleConfig::default(),
            prioritized_replay: PriorityConfig::default(),
            init_actor: None,
        }
    }
}

impl TrainConfig {
    /// Parses TOML (any subset of fields) and validates.
    pub fn from_toml_str(text: &str) -> Result<Self, String> {
        let cfg: Self = toml::from_str(text).map_err(|e| format!("cannot parse training configuration: {e}"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and validates a configuration file. A file may begin from another with
    /// `base = "other.toml"` (a path relative to this file): it takes every setting of that
    /// file, and its own settings replace them table by table, so a variant names only what it
    /// changes (`[worker.oracle] follow_min_norm = 0.6` changes that one field and keeps the
    /// base's other oracle settings). A base may have a base of its own, up to
    /// [`MAX_BASE_DEPTH`] files deep.
    pub fn from_toml_file(path: &Path) -> Result<Self, String> {
        let (text, table) = read_table(path)?;
        if !table.contains_key("base") {
            // The text itself, for messages that point at the line.
            return Self::from_toml_str(&text).map_err(|e| format!("{}: {e}", path.display()));
        }
        let merged = layered(path, table, 0)?;
        let cfg: Self = toml::Value::Table(merged)
            .try_into()
            .map_err(|e| format!("cannot parse training configuration {} (with its base files): {e}", path.display()))?;
        cfg.validate().map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    /// Checks ranges; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        self.env.validate().map_err(|e| match e {
            crl_shared::ConfigError::Invalid { field, reason } => format!("invalid configuration field `env.{field}`: {reason}"),
            other => other.to_string(),
        })?;
        let d = &self.ddpg;
        let bad = |f: &str, why: String| Err(format!("invalid configuration field `{f}`: {why}"));
        if !(0.0..1.0).contains(&d.gamma) {
            return bad("ddpg.gamma", format!("must lie in [0, 1), got {}", d.gamma));
        }
        if !(d.tau > 0.0 && d.tau <= 1.0) {
            return bad("ddpg.tau", format!("must lie in (0, 1], got {}", d.tau));
        }
        if d.batch_size == 0 {
            return bad("ddpg.batch_size", "must be at least 1, got 0".into());
        }
        if !(1..=crl_shared::action_heads::MAX_HEADS).contains(&d.action_heads) {
            return bad("ddpg.action_heads", format!("must lie in 1..={}, got {}", crl_shared::action_heads::MAX_HEADS, d.action_heads));
        }
        if d.action_heads > 1 && self.learner != LearnerKind::Dagger {
            return bad(
                "ddpg.action_heads",
                format!(
                    "a multiple-choice actor learns from labels (learner = \"dagger\"); {:?} has a critic that takes one action",
                    self.learner
                ),
            );
        }
        if !(d.label_proximity_gain.is_finite() && d.label_proximity_gain >= 0.0) {
            return bad("ddpg.label_proximity_gain", format!("must be 0 or more, got {}", d.label_proximity_gain));
        }
        if !(d.label_proximity_radius.is_finite() && d.label_proximity_radius > 0.0) {
            return bad("ddpg.label_proximity_radius", format!("must be a positive distance in metres, got {}", d.label_proximity_radius));
        }
        if d.label_proximity_gain > 0.0 && self.learner != LearnerKind::Dagger {
            return bad(
                "ddpg.label_proximity_gain",
                format!("weighs DAgger's labels (learner = \"dagger\"); {:?} regresses on none", self.learner),
            );
        }
        for (f, o) in [("ddpg.actor_optim", &d.actor_optim), ("ddpg.critic_optim", &d.critic_optim)] {
            if !(o.lr.is_finite() && o.lr > 0.0) {
                return bad(&format!("{f}.lr"), format!("must be a positive number, got {}", o.lr));
            }
        }
        if self.worker.num_envs == 0 {
            return bad("worker.num_envs", "must be at least 1, got 0".into());
        }
        if let Err((field, why)) = self.worker.oracle.validate() {
            return bad(&format!("worker.oracle.{field}"), why);
        }
        if let Some(Err(why)) = self.worker.shield.map(crl_shared::shield::check_margin) {
            return bad("worker.shield", why);
        }
        let s = &self.schedule;
        if s.replay_capacity == 0 {
            return bad("schedule.replay_capacity", "must be at least 1, got 0".into());
        }
        if !(s.updates_per_env_step.is_finite() && s.updates_per_env_step >= 0.0) {
            return bad("schedule.updates_per_env_step", format!("must be 0 or more, got {}", s.updates_per_env_step));
        }
        if s.publish_every == 0 {
            return bad("schedule.publish_every", "must be at least 1, got 0".into());
        }
        if s.keep_checkpoints == 0 {
            return bad("schedule.keep_checkpoints", "must be at least 1 (the newest), got 0".into());
        }
        if s.min_replay > s.replay_capacity {
            return bad(
                "schedule.min_replay",
                format!("{} exceeds schedule.replay_capacity {}, so updates would never start", s.min_replay, s.replay_capacity),
            );
        }
        if !(s.final_lr_fraction > 0.0 && s.final_lr_fraction <= 1.0) {
            return bad("schedule.final_lr_fraction", format!("must be in (0, 1], got {}", s.final_lr_fraction));
        }
        if !(0.0..=1.0).contains(&s.policy_average_tau) {
            return bad("schedule.policy_average_tau", format!("must lie in [0, 1], got {}", s.policy_average_tau));
        }
        if s.policy_average_tau > 0.0 && self.learner != LearnerKind::Dagger {
            return bad(
                "schedule.policy_average_tau",
                format!("averages DAgger's actor; {:?} keeps its target actor for its own targets (set it to 0)", self.learner),
            );
        }
        if !(1..=MAX_STUDENTS).contains(&s.students) {
            return bad("schedule.students", format!("must be 1 to {MAX_STUDENTS}, got {}", s.students));
        }
        if s.students > 1 && self.learner != LearnerKind::Dagger {
            return bad(
                "schedule.students",
                format!("trains DAgger students side by side; {:?} has one actor (set it to 1)", self.learner),
            );
        }
        if self.worker.label_actions && s.label_capacity == 0 {
            return bad("schedule.label_capacity", "must be at least 1 when worker.label_actions is on, got 0".into());
        }
        let p = &self.prioritized_replay;
        // Above 1 a large error's priority can overflow f32 and poison the whole tree.
        if !(0.0..=1.0).contains(&p.alpha) {
            return bad("prioritized_replay.alpha", format!("must lie in [0, 1], got {}", p.alpha));
        }
        for (f, v) in [("prioritized_replay.beta", p.beta), ("prioritized_replay.final_beta", p.final_beta)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(f, format!("must lie in [0, 1], got {v}"));
            }
        }
        if !(p.epsilon.is_finite() && p.epsilon > 0.0) {
            return bad("prioritized_replay.epsilon", format!("must be a positive number, got {}", p.epsilon));
        }
        let t = &self.td3;
        for (f, v) in [("td3.policy_noise", t.policy_noise), ("td3.noise_clip", t.noise_clip)] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, format!("must be a finite number >= 0, got {v}"));
            }
        }
        if t.policy_delay == 0 {
            return bad("td3.policy_delay", "must be at least 1, got 0".into());
        }
        self.sac.validate()?;
        if self.learner == LearnerKind::Sac && d.bc_weight > 0.0 {
            return bad(
                "ddpg.bc_weight",
                format!("the behaviour-cloning term is DDPG's and TD3's; set it to 0 with learner = \"sac\" (got {})", d.bc_weight),
            );
        }
        if self.learner == LearnerKind::Dagger && !self.worker.label_actions {
            return bad("learner", "\"dagger\" needs expert labels: set worker.label_actions = true".into());
        }
        crl_shared::seeds::evaluation_seeds(s.eval_seed, s.eval_episodes.max(s.final_eval_episodes))
            .map_err(|e| format!("schedule.eval_seed: {e}"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_falls_linearly_to_its_final_fraction_and_stays() {
        let s = ScheduleConfig { total_env_steps: 1000, final_lr_fraction: 0.1, ..ScheduleConfig::default() };
        assert_eq!(s.lr_scale(0), 1.0);
        assert!((s.lr_scale(500) - 0.55).abs() < 1e-12);
        assert!((s.lr_scale(1000) - 0.1).abs() < 1e-12);
        assert!((s.lr_scale(5000) - 0.1).abs() < 1e-12, "past the budget it stays at the final fraction");
        assert_eq!(ScheduleConfig::default().lr_scale(12_345), 1.0, "the default is the paper's constant rate");
        let p = PriorityConfig::default();
        assert_eq!((p.beta_at(0.0), p.beta_at(0.5), p.beta_at(2.0)), (0.4, 0.7, 1.0));
        let mut cfg = TrainConfig::default();
        cfg.schedule.final_lr_fraction = 0.0;
        assert!(cfg.validate().unwrap_err().contains("final_lr_fraction"));
        for (edit, field) in [
            ((|c: &mut PriorityConfig| c.alpha = -1.0) as fn(&mut PriorityConfig), "alpha"),
            (|c| c.beta = 1.5, "beta"),
            (|c| c.final_beta = f64::NAN, "final_beta"),
            (|c| c.epsilon = 0.0, "epsilon"),
        ] {
            let mut cfg = TrainConfig::default();
            edit(&mut cfg.prioritized_replay);
            assert!(cfg.validate().unwrap_err().contains(&format!("prioritized_replay.{field}")), "{field}");
        }
        for (value, field) in [
            (0.0, "grid_step"),
            (f64::NAN, "replan_distance"),
            (-1.0, "replan_distance"),
            (-0.1, "sweep_time"),
            (f64::INFINITY, "sweep_time"),
            (-0.5, "follow_min_norm"),
            (f64::INFINITY, "follow_min_norm"),
            (-0.001, "node_margin"),
            (f64::NAN, "goal_radius"),
            (-0.01, "approach_radius"),
        ] {
            let mut cfg = TrainConfig::default();
            let o = &mut cfg.worker.oracle;
            match field {
                "grid_step" => o.grid_step = value,
                "replan_distance" => o.replan_distance = value,
                "sweep_time" => o.sweep_time = value,
                "node_margin" => o.node_margin = value,
                "goal_radius" => o.goal_radius = value,
                "approach_radius" => o.approach_radius = value,
                _ => o.follow_min_norm = value,
            }
            assert!(cfg.validate().unwrap_err().contains(&format!("worker.oracle.{field}")), "{field} = {value}");
        }
        let mut cfg = TrainConfig::default();
        cfg.worker.shield = Some(-0.001);
        assert!(cfg.validate().unwrap_err().contains("worker.shield"));
        let mut cfg = TrainConfig::default();
        cfg.worker.oracle.finish_search = crl_shared::oracle::MAX_FINISH_SEARCH;
        assert_eq!(cfg.validate(), Ok(()));
        cfg.worker.oracle.finish_search += 1;
        assert!(cfg.validate().unwrap_err().contains("worker.oracle.finish_search"));
    }

    /// A multiple-choice actor needs DAgger's labels and at most `MAX_HEADS` heads; 0 is refused.
    #[test]
    fn action_heads_are_checked_against_the_learner_and_their_range() {
        for (learner, heads, refused) in [
            (LearnerKind::Dagger, 4, None),
            (LearnerKind::Ddpg, 1, None),
            (LearnerKind::Ddpg, 2, Some("learns from labels")),
            (LearnerKind::Td3, 4, Some("learns from labels")),
            (LearnerKind::Dagger, 0, Some("must lie in 1..=16, got 0")),
            (LearnerKind::Dagger, 17, Some("got 17")),
        ] {
            let mut cfg = TrainConfig { learner, ..TrainConfig::default() };
            cfg.ddpg.action_heads = heads;
            cfg.worker.label_actions = learner == LearnerKind::Dagger;
            match (cfg.validate(), refused) {
                (Ok(()), None) => {}
                (Err(e), Some(why)) => assert!(e.contains("`ddpg.action_heads`") && e.contains(why), "{e}"),
                (got, want) => panic!("{learner:?} with {heads} heads: {got:?}, expected {want:?}"),
            }
        }
    }

    /// Label proximity weights: a gain of 0 or more and a positive radius, finite, and a gain
    /// only where DAgger has labels to weigh.
    #[test]
    fn label_proximity_weights_are_checked_against_the_learner_and_their_range() {
        for (learner, gain, radius, refused) in [
            (LearnerKind::Dagger, 3.0, 0.02, None),
            (LearnerKind::Ddpg, 0.0, 0.02, None),
            (LearnerKind::Ddpg, 1.0, 0.02, Some(("gain", "weighs DAgger's labels"))),
            (LearnerKind::Dagger, -1.0, 0.02, Some(("gain", "got -1"))),
            (LearnerKind::Dagger, f64::NAN, 0.02, Some(("gain", "got NaN"))),
            (LearnerKind::Dagger, 3.0, 0.0, Some(("radius", "positive distance"))),
            (LearnerKind::Dagger, 3.0, f64::INFINITY, Some(("radius", "got inf"))),
        ] {
            let mut cfg = TrainConfig { learner, ..TrainConfig::default() };
            (cfg.ddpg.label_proximity_gain, cfg.ddpg.label_proximity_radius) = (gain, radius);
            cfg.worker.label_actions = learner == LearnerKind::Dagger;
            match (cfg.validate(), refused) {
                (Ok(()), None) => {}
                (Err(e), Some((field, why))) => {
                    assert!(e.contains(&format!("`ddpg.label_proximity_{field}`")) && e.contains(why), "{e}")
                }
                (got, want) => panic!("{learner:?}, gain {gain}, radius {radius}: {got:?}, expected {want:?}"),
            }
        }
    }

    /// A file in a fresh temporary folder of its own, for the `base` tests.
    fn write_configs(test: &str, files: &[(&str, &str)]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("crl-config-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        for (name, text) in files {
            std::fs::write(dir.join(name), text).unwrap();
        }
        dir
    }

    /// A variant's settings replace its base's field by field, tables merging, through a chain
    /// of bases named relative to each file; the result is the one full file would give.
    #[test]
    fn a_variant_lays_its_settings_over_its_base_chain() {
        let dir = write_configs(
            "chain",
            &[
                ("root.toml", "seed = 3\n[worker.oracle]\ngrid_step = 0.2\nhorizon = 8\n[schedule]\ntotal_env_steps = 1000\n"),
                ("sub/mid.toml", "base = \"../root.toml\"\n[worker.oracle]\nhorizon = 4\n"),
                ("sub/top.toml", "base = \"mid.toml\"\nseed = 5\n[worker.oracle]\nfollow_min_norm = 0.6\n"),
            ],
        );
        let top = TrainConfig::from_toml_file(&dir.join("sub/top.toml")).unwrap();
        let whole = TrainConfig::from_toml_str(
            "seed = 5\n[worker.oracle]\ngrid_step = 0.2\nhorizon = 4\nfollow_min_norm = 0.6\n[schedule]\ntotal_env_steps = 1000\n",
        )
        .unwrap();
        assert_eq!(top, whole);
        assert_ne!(top, TrainConfig::default());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A loop of bases, a missing base, a base that is not a string, and a bad field that only
    /// the merged file has are each refused with the file named.
    #[test]
    fn bad_base_chains_are_refused_with_the_file_named() {
        let dir = write_configs(
            "bad",
            &[
                ("a.toml", "base = \"b.toml\"\n"),
                ("b.toml", "base = \"a.toml\"\n"),
                ("missing.toml", "base = \"nowhere.toml\"\n"),
                ("number.toml", "base = 7\n"),
                ("root.toml", "[worker.oracle]\ngrid_step = 0.2\n"),
                ("unknown.toml", "base = \"root.toml\"\n[worker.oracle]\ngrid_stepp = 0.1\n"),
                ("invalid.toml", "base = \"root.toml\"\n[worker.oracle]\ngrid_step = -1.0\n"),
            ],
        );
        let err = |name: &str| TrainConfig::from_toml_file(&dir.join(name)).unwrap_err();
        assert!(err("a.toml").contains("in a loop"), "{}", err("a.toml"));
        assert!(err("missing.toml").contains("nowhere.toml"), "{}", err("missing.toml"));
        assert!(err("number.toml").contains("`base` must be a file name"), "{}", err("number.toml"));
        assert!(err("unknown.toml").contains("grid_stepp"), "{}", err("unknown.toml"));
        assert!(err("invalid.toml").contains("worker.oracle.grid_step"), "{}", err("invalid.toml"));
        assert!(err("invalid.toml").contains("invalid.toml"), "{}", err("invalid.toml"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Every configuration under `configs/` (the ones the docs' commands use) and
    /// `deploy/configs/` (the compose and Kubernetes ones) parses and validates.
    #[test]
    fn every_committed_configuration_is_valid() {
        for (dir, least) in [("../configs", 20), ("../deploy/configs", 4)] {
            let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
            let mut seen = 0;
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.extension().is_some_and(|e| e == "toml") {
                    TrainConfig::from_toml_file(&path).unwrap_or_else(|e| panic!("{e}"));
                    seen += 1;
                }
            }
            assert!(seen >= least, "found only {seen} configurations in {}", dir.display());
        }
    }
}
