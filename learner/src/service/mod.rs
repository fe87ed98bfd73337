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
use crl_proto::v1 as pb;
use crl_shared::export::ExportedActor;
use crl_shared::network::Mlp;
use crl_shared::observation::ObservationLayout;
use crl_shared::Scenario;
use tokio::sync::{mpsc, watch, Notify};

use crate::config::TrainConfig;
use crate::core::LearnerCore;
use crate::trainer::TrainObserver;
use rate_limiter::RateLimiter;
use state::{Counters, Inbound, Published, Shared};

/// Largest message the learner accepts (bytes): a worker batch of 64 instances x 16 steps with
/// the richest observation is well under 1 MiB.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

/// Steps per instance a worker packs into one transition message.
const STEPS_PER_MESSAGE: u32 = 8;

/// Transitions the workers may run ahead of the updates (the limiter's band).
const RATE_TOLERANCE: u64 = 2_000;

fn shared_state(cfg: &TrainConfig, scenario: Scenario, first: Published, inbox: Option<mpsc::Sender<Inbound>>) -> Arc<Shared> {
    let layout = ObservationLayout::new(&cfg.env, scenario.obstacle_count());
    Arc::new(Shared {
        env: cfg.env.clone(),
        scenario,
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
    })
}

/// Serves the Learner service, health and reflection on `listen` until `stop` resolves.
async fn serve(shared: Arc<Shared>, listen: SocketAddr, stop: impl std::future::Future<Output = ()> + Send) -> Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<pb::learner_server::LearnerServer<grpc::LearnerService>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("reflection service")?;
    let learner = pb::learner_server::LearnerServer::new(grpc::LearnerService::new(shared))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(64 << 20);
    tracing::info!(%listen, "learner listening");
    tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection)
        .add_service(learner)
        .serve_with_shutdown(listen, stop)
        .await
        .with_context(|| format!("gRPC server on {listen}"))
}

/// Trains `cfg` on `scenario` with remote workers while serving queries. `obs` (the run
/// directory) sees the run. With `exit_when_done`, the server stops after the final evaluation
/// (and a grace period for workers to hear the shutdown); otherwise it keeps serving the final
/// policy until Ctrl-C.
pub fn train(
    cfg: TrainConfig,
    scenario: Scenario,
    listen: SocketAddr,
    metrics_listen: Option<SocketAddr>,
    mut obs: Box<dyn TrainObserver + Send>,
    exit_when_done: bool,
) -> Result<Arc<Shared>> {
    cfg.validate().map_err(anyhow::Error::msg)?;
    let obs_dim = ObservationLayout::new(&cfg.env, scenario.obstacle_count()).dim();
    let core = LearnerCore::new(&cfg, obs_dim)?;
    let first = Published::new(core.agent.actor().deep_clone()?, 0, &cfg.env, &scenario.name)?;
    let (tx, rx) = mpsc::channel(64);
    let shared = shared_state(&cfg, scenario, first, Some(tx));
    let thread_shared = shared.clone();
    let learner = std::thread::Builder::new().name("learner".into()).spawn(move || -> Result<()> {
        let out = learner_thread::run(cfg, core, thread_shared.clone(), rx, obs.as_mut());
        thread_shared.done.send_replace(true);
        out
    })?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let mut done = shared.done.subscribe();
    let stop = async move {
        if exit_when_done {
            let _ = done.wait_for(|d| *d).await;
            tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        } else {
            let _ = tokio::signal::ctrl_c().await;
        }
    };
    if let Some(addr) = metrics_listen {
        let m = shared.clone();
        rt.spawn(async move {
            if let Err(e) = metrics::serve(m, addr).await {
                tracing::error!(%addr, error = %e, "metrics server stopped");
            }
        });
    }
    rt.block_on(serve(shared.clone(), listen, stop))?;
    if learner.is_finished() {
        learner.join().map_err(|_| anyhow::anyhow!("the learner thread panicked"))??;
    }
    Ok(shared)
}

/// Serves a committed policy file (no training) until Ctrl-C.
pub fn serve_policy(actor: ExportedActor, scenario: Scenario, listen: SocketAddr) -> Result<()> {
    let net = Mlp::from_weights(&actor.weights).map_err(anyhow::Error::msg)?;
    let cfg = TrainConfig { env: actor.env.clone(), scenario: scenario.name.clone(), ..TrainConfig::default() };
    let first = Published::new(net, actor.version, &cfg.env, &scenario.name)?;
    let shared = shared_state(&cfg, scenario, first, None);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    rt.block_on(serve(shared, listen, async {
        let _ = tokio::signal::ctrl_c().await;
    }))
}
