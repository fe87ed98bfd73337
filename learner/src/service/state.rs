//! What the gRPC handlers and the learner thread share: the published policy, the rate
//! limiter, counters for `Status`, and the inbox of worker traffic.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use crl_rollout_worker::{EpisodeSummary, TransitionBlock, WorkerConfig};
use crl_shared::evaluation::Summary;
use crl_shared::export::ExportedActor;
use crl_shared::inference::MlpInference;
use crl_shared::network::MlpWeights;
use crl_shared::{EnvConfig, Scenario};
use tokio::sync::{mpsc, watch, Notify};

use super::rate_limiter::RateLimiter;

/// One published actor version.
pub struct Published {
    /// Version (updates when published).
    pub version: u64,
    /// The network, for `Act` and `Rollout`.
    pub actor: MlpInference,
    /// The same as safetensors bytes (`continuum-rl.actor.v1`), for workers and `GetPolicy`.
    pub bytes: Arc<Vec<u8>>,
    /// When packing began, microseconds since the Unix epoch (for the broadcast latency).
    pub published_unix_micros: i64,
}

impl Published {
    /// Packs the actor `weights` as version `version`.
    pub fn new(weights: MlpWeights, version: u64, env: &EnvConfig, scenario: &str) -> anyhow::Result<Self> {
        let published_unix_micros = crl_shared::unix_micros();
        let actor = MlpInference::from_weights(&weights).map_err(anyhow::Error::msg)?;
        let exported = ExportedActor { weights, env: env.clone(), scenario: scenario.into(), version };
        let bytes = exported.to_bytes().map_err(anyhow::Error::msg)?;
        Ok(Self { version, actor, bytes: Arc::new(bytes), published_unix_micros })
    }
}

/// Worker traffic for the learner thread.
pub enum Inbound {
    /// One message's worth of transitions, already validated: `steps` blocks of `num_envs` rows.
    Transitions { worker: u64, blocks: Vec<TransitionBlock>, demonstration: bool },
    /// Finished episodes.
    Episodes { worker: u64, episodes: Vec<EpisodeSummary> },
    /// The worker's session ended.
    Gone { worker: u64 },
    /// The process is asked to stop (SIGTERM, Ctrl-C): checkpoint, then end the run here.
    Stop,
}

/// Per-worker counters.
#[derive(Debug, Clone, Default)]
pub struct WorkerInfo {
    /// Instances.
    pub num_envs: u32,
    /// Transitions received.
    pub transitions: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// When the session started.
    pub since: Option<std::time::Instant>,
    /// Latest policy version it acted with.
    pub acting_version: u64,
    /// The scenario it runs.
    pub scenario: String,
}

impl WorkerInfo {
    /// Transitions per second since the session started.
    pub fn env_steps_per_s(&self) -> f64 {
        let secs = self.since.map_or(0.0, |t| t.elapsed().as_secs_f64());
        if secs > 0.0 {
            self.transitions as f64 / secs
        } else {
            0.0
        }
    }
}

/// Counters for `Status`.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    /// Gradient updates.
    pub updates: u64,
    /// Transitions received.
    pub inserts: u64,
    /// Transitions sampled (batch rows).
    pub samples: u64,
    /// Replay size.
    pub replay_size: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Of which succeeded.
    pub successes: u64,
    /// Moving average of (learner version - acting version) over received batches.
    pub policy_lag: f64,
    /// Moving average (weight 0.01 per episode) of the training episodes' returns.
    pub episode_return: f64,
    /// Rates over the last second or so.
    pub updates_per_s: f64,
    /// Inserts per second.
    pub inserts_per_s: f64,
    /// Transitions sampled into update batches per second.
    pub samples_per_s: f64,
    /// Last evaluation with its env-step count.
    pub last_evaluation: Option<(u64, Summary)>,
}

/// The learner process's shared state.
pub struct Shared {
    /// The environment the policy acts in.
    pub env: EnvConfig,
    /// The scenario trained (or served); for a mix, its first.
    pub scenario: Scenario,
    /// Every scenario trained: `scenario` alone, or the mix workers choose from (and tasks: a
    /// task runs in the one with its obstacle count).
    pub mix: Vec<Scenario>,
    /// The name policies are published under: `scenario`'s, or the mix's (`easy+medium+hard`).
    pub trained: String,
    /// What workers run (sent in the welcome).
    pub worker_cfg: WorkerConfig,
    /// Run seed.
    pub run_seed: u64,
    /// Observation size and names.
    pub obs_dim: usize,
    /// Observation entry names.
    pub layout: Vec<String>,
    /// Rows per transition message asked of workers (per env instance: this many steps).
    pub steps_per_message: u32,
    /// The newest policy.
    pub policy: watch::Sender<Arc<Published>>,
    /// The samples-per-insert limiter.
    pub limiter: Mutex<RateLimiter>,
    /// Woken when updates make room for inserts.
    pub room: Notify,
    /// Counters.
    pub counters: Mutex<Counters>,
    /// Connected workers.
    pub workers: Mutex<BTreeMap<u64, WorkerInfo>>,
    /// To the learner thread (None: serving a policy file, no training).
    pub inbox: Option<mpsc::Sender<Inbound>>,
    /// Becomes true when training has finished (workers are told to shut down).
    pub done: watch::Sender<bool>,
    /// Becomes true when this process is stopping before the end (SIGTERM): worker sessions
    /// end with UNAVAILABLE, so the workers reconnect to the next learner.
    pub stopping: watch::Sender<bool>,
}

impl Shared {
    /// The current policy.
    pub fn current(&self) -> Arc<Published> {
        self.policy.borrow().clone()
    }

    /// True while training runs.
    pub fn training(&self) -> bool {
        self.inbox.is_some() && !*self.done.borrow()
    }
}
