//! The learner behind gRPC: the `continuum_rl.v1.Learner` service (worker sessions and policy
//! queries), gRPC health and server reflection, over the learner core. The core itself knows
//! nothing of this module.
//!
//! - `state`: what handlers and the learner thread share (policy, limiter, counters, inbox);
//! - `learner_thread`: the core fed from worker streams, on its own OS thread;
//! - `rate_limiter`: samples-per-insert flow control (credits);
//! - `validate`: request checks; `grpc`: the handlers; `metrics`: Prometheus text over HTTP.

pub mod grpc;
pub mod learner_thread;
pub mod metrics;
pub mod rate_limiter;
pub mod state;
pub mod validate;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use crl_proto::auth::Tokens;
use crl_proto::v1 as pb;
use crl_shared::export::ExportedActor;
use crl_shared::observation::ObservationLayout;
use crl_shared::Scenario;
use tokio::sync::{mpsc, watch, Notify};

use crate::checkpoint::LearnerSnapshot;
use crate::checkpoint_store::CheckpointStore;
use crate::config::TrainConfig;
use crate::core::LearnerCore;
use crate::trainer::TrainObserver;
pub use learner_thread::Ended;
use rate_limiter::RateLimiter;
use state::{Counters, Inbound, Published, Shared};

/// Largest message the learner accepts (bytes): a worker batch of 64 instances x 16 steps with
/// the richest observation is well under 1 MiB.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

/// Steps per instance a worker packs into one transition message.
const STEPS_PER_MESSAGE: u32 = 8;

/// How long a stopping learner waits for open connections to close.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(5);

/// Transitions the workers may run ahead of the updates (the limiter's band).
const RATE_TOLERANCE: u64 = 2_000;

/// The state handlers share; `mix` holds one scenario, or the several a mix trains (workers
/// choose among them; the first is what queries are checked against).
fn shared_state(cfg: &TrainConfig, mix: Vec<Scenario>, first: Published, inbox: Option<mpsc::Sender<Inbound>>) -> Arc<Shared> {
    let scenario = mix[0].clone();
    let layout = ObservationLayout::new(&cfg.env, scenario.obstacle_count());
    let trained = crl_shared::scenario::mix_name(&mix);
    Arc::new(Shared {
        env: cfg.env.clone(),
        scenario,
        mix,
        trained,
        worker_cfg: cfg.worker.clone(),
        run_seed: cfg.seed,
        obs_dim: layout.dim(),
        layout: layout.field_names(),
        steps_per_message: STEPS_PER_MESSAGE,
        policy: watch::channel(Arc::new(first)).0,
        limiter: Mutex::new(RateLimiter::new(cfg.schedule.updates_per_env_step, RATE_TOLERANCE)),
        room: Notify::new(),
        counters: Mutex::new(Counters::default()),
        workers: Mutex::new(Default::default()),
        inbox,
        done: watch::channel(false).0,
        stopping: watch::channel(false).0,
    })
}

/// How much one learner takes on at once; over a bound a caller gets RESOURCE_EXHAUSTED at
/// once, never a queue that grows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Worker sessions open at once.
    pub max_workers: usize,
    /// Queries (`Act`, `GetPolicy`, `Rollout`, `Status`) in flight at once.
    pub max_queries: usize,
    /// `WatchPolicy` streams open at once.
    pub max_watchers: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_workers: 256, max_queries: 128, max_watchers: 64 }
    }
}

/// Who may call and over what: tokens, TLS, bounds.
#[derive(Clone, Default)]
pub struct Access {
    /// Bearer tokens by role (open when empty).
    pub tokens: Tokens,
    /// TLS settings (plaintext when absent).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// Bounds on workers and queries.
    pub limits: Limits,
}

/// Serves the Learner service, health and reflection on `listen` until `stop` resolves.
async fn serve(shared: Arc<Shared>, listen: SocketAddr, access: Access, stop: impl std::future::Future<Output = ()> + Send) -> Result<()> {
    let Access { tokens, tls, limits } = access;
    if tokens.is_open() {
        tracing::warn!(%listen, "no tokens configured: anyone who reaches this address may train and query (see --tokens)");
    }
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<pb::learner_server::LearnerServer<grpc::LearnerService>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("reflection service")?;
    let learner = pb::learner_server::LearnerServer::new(grpc::LearnerService::new(shared, tokens, limits))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(64 << 20);
    tracing::info!(%listen, tls = tls.is_some(), "learner listening");
    let mut server = tonic::transport::Server::builder();
    if let Some(t) = tls {
        server = server.tls_config(t).context("TLS settings")?;
    }
    server
        // A worker cut off the network stops answering pings; its session (and its id and
        // worker slot) is released instead of held open forever.
        .http2_keepalive_interval(Some(crl_proto::KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(crl_proto::KEEPALIVE_TIMEOUT))
        .add_service(health_service)
        .add_service(reflection)
        .add_service(learner)
        .serve_with_shutdown(listen, stop)
        .await
        .with_context(|| format!("gRPC server on {listen}"))
}

/// Where and how the learner serves.
pub struct ServeOptions {
    /// gRPC address.
    pub listen: SocketAddr,
    /// Prometheus metrics address, if any.
    pub metrics_listen: Option<SocketAddr>,
    /// Stop serving after the final evaluation (and a grace period for workers to hear the
    /// shutdown); otherwise keep serving the final policy until SIGTERM or Ctrl-C.
    pub exit_when_done: bool,
    /// Where the learner checkpoints (every `schedule.checkpoint_every` updates, on SIGTERM or
    /// Ctrl-C, and at the end).
    pub checkpoint: Option<CheckpointStore>,
    /// Tokens, TLS and bounds.
    pub access: Access,
}

/// A fresh learner's state: a new core, zero counters. With several scenarios (a mix) their
/// observations must have one size (`env.obstacle_slots`).
pub fn fresh(cfg: TrainConfig, scenarios: Vec<Scenario>) -> Result<LearnerSnapshot> {
    cfg.validate().map_err(anyhow::Error::msg)?;
    refuse_local_only(&cfg)?;
    let obs_dim = check_mix(&cfg, &scenarios)?;
    let core = LearnerCore::new(&cfg, obs_dim)?;
    Ok(LearnerSnapshot { cfg, scenarios, core, progress: Default::default() })
}

/// Settings only the local trainer carries out, refused here rather than dropped.
fn refuse_local_only(cfg: &TrainConfig) -> Result<()> {
    if cfg.schedule.workers_act_with_mean {
        anyhow::bail!("schedule.workers_act_with_mean is local mode only (`crl train`): remote workers receive one actor; set it to false");
    }
    Ok(())
}

/// The observation size every scenario of `scenarios` shares, or why there is none.
pub(crate) fn check_mix(cfg: &TrainConfig, scenarios: &[Scenario]) -> Result<usize> {
    let first = scenarios.first().ok_or_else(|| anyhow::anyhow!("no scenario to train on"))?;
    // Building one environment of each checks the slot count against its obstacles.
    let envs = crl_shared::vec_env::VecEnv::mixed(&cfg.env, scenarios, scenarios.len(), cfg.seed, 0)?;
    debug_assert_eq!(envs.obs_dim(), ObservationLayout::new(&cfg.env, first.obstacle_count()).dim());
    Ok(envs.obs_dim())
}

/// Resolves on SIGTERM (what `docker stop` and Kubernetes send) or Ctrl-C.
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(t) => t,
            Err(_) => return std::future::pending().await,
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

/// Trains `snap` (fresh or resumed) with remote workers while serving queries. `obs` (the run
/// directory) sees the run. Returns the shared state (the final policy) and how the run ended.
pub fn train(snap: LearnerSnapshot, opts: ServeOptions, mut obs: Box<dyn TrainObserver + Send>) -> Result<(Arc<Shared>, Ended)> {
    snap.cfg.validate().map_err(anyhow::Error::msg)?;
    refuse_local_only(&snap.cfg)?;
    let version = snap.progress.updates;
    check_mix(&snap.cfg, &snap.scenarios)?;
    let first = Published::new(snap.core.policy().to_weights()?, version, &snap.cfg.env, &crl_shared::scenario::mix_name(&snap.scenarios))?;
    let (tx, rx) = mpsc::channel(64);
    let shared = shared_state(&snap.cfg, snap.scenarios.clone(), first, Some(tx.clone()));
    let thread_shared = shared.clone();
    let checkpoint = opts.checkpoint.clone();
    // `done` tells workers training is over (they exit); a stop for a restart only ends the
    // thread, so the workers' sessions drop and they reconnect to the next learner.
    let (exited_tx, mut exited) = watch::channel(false);
    let learner = std::thread::Builder::new().name("learner".into()).spawn(move || -> Result<Ended> {
        let out = learner_thread::run(snap, thread_shared.clone(), rx, obs.as_mut(), checkpoint);
        if out.is_err() {
            thread_shared.done.send_replace(true);
        }
        exited_tx.send_replace(true);
        out
    })?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let mut finished = shared.done.subscribe();
    let stopping = shared.clone();
    let exit_when_done = opts.exit_when_done;
    let stop = async move {
        let training_ended = async move {
            let _ = finished.wait_for(|d| *d).await;
        };
        tokio::select! {
            _ = training_ended, if exit_when_done => {
                tokio::time::sleep(std::time::Duration::from_millis(500)).await;
            }
            _ = shutdown_signal() => {
                tracing::info!("stop requested: checkpointing");
                let _ = tx.send(Inbound::Stop).await;
                let _ = exited.wait_for(|e| *e).await;
                // Open worker streams would hold the graceful shutdown forever.
                stopping.stopping.send_replace(true);
            }
        }
    };
    if let Some(addr) = opts.metrics_listen {
        let m = shared.clone();
        crl_rollout_worker::metrics::spawn(&rt, addr, move || metrics::render(&m));
    }
    // A graceful shutdown waits for every connection to finish; a client that never closes its
    // own would hold the process forever, so a stop gets a few seconds, then the process goes.
    let mut stopped = shared.stopping.subscribe();
    let deadline = async move {
        let _ = stopped.wait_for(|s| *s).await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
        tracing::warn!("connections still open after the shutdown grace period; closing them");
    };
    rt.block_on(async {
        tokio::select! {
            served = serve(shared.clone(), opts.listen, opts.access.clone(), stop) => served,
            _ = deadline => Ok(()),
        }
    })?;
    let ended =
        if learner.is_finished() { learner.join().map_err(|_| anyhow::anyhow!("the learner thread panicked"))?? } else { Ended::Stopped };
    Ok((shared, ended))
}

/// Serves a committed policy file (no training) until Ctrl-C.
pub fn serve_policy(actor: ExportedActor, scenario: Scenario, listen: SocketAddr, access: Access) -> Result<()> {
    let cfg = TrainConfig { env: actor.env.clone(), scenario: scenario.name.clone(), ..TrainConfig::default() };
    let first = Published::new(actor.weights, actor.version, &cfg.env, &scenario.name)?;
    let shared = shared_state(&cfg, vec![scenario], first, None);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    rt.block_on(serve(shared, listen, access, async {
        let _ = tokio::signal::ctrl_c().await;
    }))
}
