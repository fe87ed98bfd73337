//! The distributed commands: `crl learner` (train with remote workers, serve queries),
//! `crl serve` (serve a policy file), `crl rollout-worker`, and `crl query` (call the learner
//! from a terminal).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use crl_proto::v1 as pb;

use crate::train_commands::{load_actor, start_run, FreshRun, TrainArgs};
use crl_learner::checkpoint::LEARNER_STEM;
use crl_learner::checkpoint_store::CheckpointStore;
use crl_learner::run_dir::RunDir;
use crl_learner::service::validate::task_message;
use crl_learner::service::{Access, Limits};
use crl_shared::export::ExportedActor;

#[derive(Debug, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    run: TrainArgs,
    /// Address to serve gRPC on.
    #[arg(long, default_value = "0.0.0.0:50051")]
    listen: SocketAddr,
    /// Stop serving once training has finished (default: keep serving the final policy).
    #[arg(long)]
    exit_when_done: bool,
    /// Also serve Prometheus metrics over HTTP on this address (e.g. 0.0.0.0:9464).
    #[arg(long)]
    metrics_listen: Option<SocketAddr>,
    /// Keep the run in this directory, resuming from its newest usable checkpoint
    /// (`learner-checkpoint.safetensors`, else the older generations kept beside it) when it has
    /// one (what a restarted container does); without it, each start is a new run under
    /// `--runs-dir`.
    #[arg(long, value_name = "DIR")]
    run_dir: Option<PathBuf>,
    #[command(flatten)]
    access: AccessArgs,
}

/// Who may call a server and how much it takes on at once (over a bound: RESOURCE_EXHAUSTED).
#[derive(Debug, Args)]
struct AccessArgs {
    /// Bearer tokens: a file of `worker TOKEN` / `reader TOKEN` lines (default: the
    /// CRL_WORKER_TOKEN and CRL_READER_TOKEN variables; with neither, the server is open).
    #[arg(long, value_name = "FILE")]
    tokens: Option<PathBuf>,
    /// Serve TLS with this certificate chain (PEM; with --tls-key). Clients then use https://.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The TLS certificate's private key (PEM, PKCS#8 or RSA).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Worker sessions open at once (1 to 1,000,000).
    #[arg(long, default_value_t = Limits::default().max_workers as u32, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    max_workers: u32,
    /// Queries (Act, GetPolicy, Rollout, Status) in flight at once (1 to 1,000,000).
    #[arg(long, default_value_t = Limits::default().max_queries as u32, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    max_queries: u32,
    /// WatchPolicy streams open at once (1 to 1,000,000).
    #[arg(long, default_value_t = Limits::default().max_watchers as u32, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    max_watchers: u32,
}

impl AccessArgs {
    fn access(&self) -> Result<Access> {
        let tokens = crl_proto::auth::Tokens::load(self.tokens.as_deref()).map_err(anyhow::Error::msg)?;
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let cfg = crl_proto::tls::server_config(cert, key).map_err(anyhow::Error::msg)?;
                Some(crl_proto::tls::check_server_config(cfg, cert, key).map_err(anyhow::Error::msg)?)
            }
            _ => None,
        };
        let limits = Limits {
            max_workers: self.max_workers as usize,
            max_queries: self.max_queries as usize,
            max_watchers: self.max_watchers as usize,
        };
        Ok(Access { tokens, tls, limits })
    }
}

/// How a client reaches a server over TLS.
#[derive(Debug, Args)]
struct ClientTlsArgs {
    /// Trust this CA certificate (PEM) and talk TLS; the address must then be https://.
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// Name to check the server's certificate against (default: the address's host).
    #[arg(long, value_name = "NAME", requires = "tls_ca")]
    tls_domain: Option<String>,
}

impl ClientTlsArgs {
    fn config(&self) -> Result<Option<tonic::transport::ClientTlsConfig>> {
        self.tls_ca
            .as_deref()
            .map(|ca| crl_proto::tls::client_config(ca, self.tls_domain.as_deref()))
            .transpose()
            .map_err(anyhow::Error::msg)
    }
}

/// A connected channel to `url` (TLS when `tls` is given).
async fn channel(url: &str, tls: Option<&tonic::transport::ClientTlsConfig>) -> Result<tonic::transport::Channel> {
    let endpoint = crl_proto::tls::endpoint(url, tls).map_err(anyhow::Error::msg)?;
    endpoint.connect().await.with_context(|| format!("cannot reach the learner at {url}"))
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

pub fn learner(a: LearnerArgs) -> Result<()> {
    init_tracing();
    if a.run.resume.is_some() || a.run.export.is_some() {
        bail!("`crl learner` does not take --resume or --export; use --run-dir DIR to resume, and find the final actor in the run directory as policy.safetensors");
    }
    let access = a.access.access()?;
    let resumable = a.run_dir.as_deref().map(|d| CheckpointStore::new(d, LEARNER_STEM, 1)).filter(CheckpointStore::exists);
    let (snap, run_path, run) = match (&a.run_dir, resumable) {
        (Some(dir), Some(store)) => {
            let (mut snap, path) = store
                .load_newest(crl_learner::checkpoint::learner_from_bytes)?
                .with_context(|| format!("the checkpoints in {} went away while the learner started", dir.display()))?;
            a.run.apply_budget(&mut snap.cfg.schedule);
            eprintln!(
                "crl: learner resuming {} from {} at {} env steps, {} updates",
                dir.display(),
                path.display(),
                snap.progress.env_steps,
                snap.progress.updates
            );
            let run = RunDir::open(dir, true)?;
            (snap, dir.clone(), run)
        }
        (pinned, _) => {
            let FreshRun { cfg, scenarios, path, run } = start_run(&a.run, pinned.as_deref())?;
            (crl_learner::service::fresh(cfg, scenarios)?, path, run)
        }
    };
    eprintln!(
        "crl: learner training {} up to {} env steps in {}, listening on {}",
        snap.cfg.scenario,
        snap.cfg.schedule.total_env_steps,
        run_path.display(),
        a.listen
    );
    let opts = crl_learner::service::ServeOptions {
        listen: a.listen,
        metrics_listen: a.metrics_listen,
        exit_when_done: a.exit_when_done,
        checkpoint: Some(CheckpointStore::new(&run_path, LEARNER_STEM, snap.cfg.schedule.keep_checkpoints)),
        access,
    };
    let (shared, ended) = crl_learner::service::train(snap, opts, Box::new(run))?;
    let p = shared.current();
    std::fs::write(run_path.join("policy.safetensors"), p.bytes.as_slice())?;
    eprintln!("crl: learner {ended:?}; policy version {} in {}", p.version, run_path.join("policy.safetensors").display());
    Ok(())
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Exported actor to serve (no training).
    #[arg(long, value_name = "FILE")]
    policy: PathBuf,
    /// Address to serve gRPC on.
    #[arg(long, default_value = "0.0.0.0:50051")]
    listen: SocketAddr,
    /// Scenario whose obstacle count tasks must match (default: the one the actor was trained on).
    #[arg(long)]
    scenario: Option<String>,
    /// Tokens, TLS and bounds as for `crl learner` (readers query; no one may open a worker
    /// session on a served policy anyway).
    #[command(flatten)]
    access: AccessArgs,
}

pub fn serve(a: ServeArgs) -> Result<()> {
    init_tracing();
    let actor = load_actor(&a.policy)?;
    let reg = crl_shared::ScenarioRegistry::default();
    let name = a.scenario.as_deref().unwrap_or(&actor.scenario);
    let [scenario] = <[_; 1]>::try_from(reg.get_mix(name)?)
        .map_err(|_| anyhow::anyhow!("this policy was trained on the mix {name}; pass --scenario to pick the one to serve"))?;
    actor.check_fits(&scenario).map_err(anyhow::Error::msg)?;
    eprintln!("crl: serving {} (version {}) on {}", a.policy.display(), actor.version, a.listen);
    crl_learner::service::serve_policy(actor, scenario, a.listen, a.access.access()?)
}

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// Learner address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    learner: String,
    /// This worker's id, unique among the learner's workers (default: derived from the host
    /// name and the process id).
    #[arg(long)]
    id: Option<u64>,
    /// Environment instances (default: the learner's `worker.num_envs`).
    #[arg(long, default_value_t = 0)]
    num_envs: u32,
    /// Scenario this worker runs, one the learner trains (default: the learner's; with a mix,
    /// the learner picks one by this worker's id, round robin).
    #[arg(long, default_value = "")]
    scenario: String,
    /// Give up after this many consecutive failed connects (0: never).
    #[arg(long, default_value_t = 0)]
    max_retries: u32,
    /// Also serve this worker's Prometheus metrics over HTTP on this address (e.g.
    /// 0.0.0.0:9465): env steps, episodes, sessions, policy version, broadcast latency.
    #[arg(long)]
    metrics_listen: Option<std::net::SocketAddr>,
    /// File holding this worker's bearer token (default: the CRL_TOKEN variable; with neither,
    /// no token is sent).
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: ClientTlsArgs,
}

/// A worker id from the host name and the process id: containers all run their worker as
/// process 1, so the process id alone would give every container the same id.
fn default_worker_id() -> u64 {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let fnv = host.trim().bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    crl_shared::seeds::mix(fnv ^ std::process::id() as u64) % 1_000_000_000
}

pub fn rollout_worker(a: WorkerArgs) -> Result<()> {
    init_tracing();
    let worker_id = a.id.unwrap_or_else(default_worker_id);
    let metrics = std::sync::Arc::new(crl_rollout_worker::metrics::WorkerMetrics::default());
    let cfg = crl_rollout_worker::client::ClientConfig {
        learner: a.learner,
        worker_id,
        num_envs: a.num_envs,
        scenario: a.scenario,
        initial_backoff: Duration::from_millis(200),
        max_backoff: Duration::from_secs(10),
        max_retries: a.max_retries,
        metrics: metrics.clone(),
        token: crl_proto::auth::Secret::for_client(a.token_file.as_deref()).map_err(anyhow::Error::msg)?,
        tls: a.tls.config()?,
    };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    if let Some(addr) = a.metrics_listen {
        crl_rollout_worker::metrics::spawn(&rt, addr, move || metrics.render(worker_id));
    }
    match rt.block_on(crl_rollout_worker::client::run(cfg)) {
        Ok(reason) => {
            eprintln!("crl: worker stopped: {reason}");
            Ok(())
        }
        Err(e) => bail!("worker: {e}"),
    }
}

#[derive(Debug, Args)]
pub struct QueryArgs {
    /// Learner address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    learner: String,
    /// File holding a reader token (default: the CRL_TOKEN variable; with neither, none is sent).
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: ClientTlsArgs,
    #[command(subcommand)]
    what: Query,
}

#[derive(Debug, Subcommand)]
enum Query {
    /// Counters, rates, workers and the last evaluation, as JSON.
    Status,
    /// The action for one observation (comma-separated floats), as JSON.
    Act {
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        obs: Vec<f32>,
    },
    /// One episode of the served policy, as JSON: its end, its length and what the shield did.
    /// The episode is drawn here from its seed, for the policy's own robot and scenario.
    Rollout {
        /// Episode seed (those of `crl eval --seed`; 1000000 and up are the held-out ones).
        #[arg(long)]
        seed: u64,
        /// Scenario to draw it from (default: the one the policy was trained on).
        #[arg(long)]
        scenario: Option<String>,
        /// Put a one-step safety shield in front of the policy that keeps this many metres
        /// beyond the collision distance (`crl_shared::shield`).
        #[arg(long, value_name = "METRES", allow_negative_numbers = true)]
        shield: Option<f64>,
        /// Let the server plan with this many rollouts of the policy before acting
        /// (`crl_shared::lookahead`).
        #[arg(long, value_name = "ROLLOUTS")]
        lookahead: Option<u32>,
    },
    /// Save the current policy as a safetensors file.
    Policy {
        #[arg(long)]
        out: PathBuf,
    },
    /// The standard gRPC health check of the Learner service: exits 0 when it is serving (what
    /// the container health checks and Kubernetes probes run).
    Health {
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 3.0)]
        timeout: f64,
    },
}

/// `grpc.health.v1.Health/Check` for the Learner service.
async fn health_check(addr: &str, tls: Option<&tonic::transport::ClientTlsConfig>, timeout: f64) -> Result<()> {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    let check = async {
        let channel = channel(addr, tls).await?;
        let service = "continuum_rl.v1.Learner".to_string();
        let r = HealthClient::new(channel).check(HealthCheckRequest { service }).await?.into_inner();
        anyhow::Ok(r.status())
    };
    match tokio::time::timeout(Duration::from_secs_f64(timeout), check).await {
        Err(_) => bail!("no health answer from {addr} within {timeout} s"),
        Ok(Err(e)) => bail!("health check of {addr} failed: {e:#}"),
        Ok(Ok(ServingStatus::Serving)) => {
            outln!("SERVING")?;
            Ok(())
        }
        Ok(Ok(other)) => bail!("the learner at {addr} reports {other:?}"),
    }
}

/// `msg` as a request carrying `token`, when there is one.
fn authed<T>(msg: T, token: &Option<crl_proto::auth::Secret>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token {
        t.attach(r.metadata_mut());
    }
    r
}

pub fn query(a: QueryArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let tls = a.tls.config()?;
    if let Query::Health { timeout } = a.what {
        return rt.block_on(health_check(&a.learner, tls.as_ref(), timeout));
    }
    let token = crl_proto::auth::Secret::for_client(a.token_file.as_deref()).map_err(anyhow::Error::msg)?;
    rt.block_on(async {
        let mut c = pb::learner_client::LearnerClient::new(channel(&a.learner, tls.as_ref()).await?).max_decoding_message_size(64 << 20);
        let fail = |s: tonic::Status| anyhow::anyhow!("{:?}: {}", s.code(), s.message());
        match a.what {
            Query::Status => {
                let s = c.status(authed(pb::StatusRequest {}, &token)).await.map_err(fail)?.into_inner();
                let workers: Vec<_> = s
                    .workers
                    .iter()
                    .map(|w| {
                        serde_json::json!({"worker_id": w.worker_id, "num_envs": w.num_envs, "transitions": w.transitions,
                        "episodes": w.episodes, "env_steps_per_s": w.env_steps_per_s, "acting_version": w.acting_version,
                        "scenario": w.scenario})
                    })
                    .collect();
                let eval = s.last_evaluation.map(|e| {
                    serde_json::json!({"env_steps": e.env_steps, "episodes": e.episodes,
                    "success": e.success, "collision": e.collision, "timeout": e.timeout})
                });
                outln!(
                    "{}",
                    serde_json::to_string_pretty(&serde_json::json!({
                        "scenario": s.scenario, "training": s.training, "policy_version": s.policy_version,
                        "updates": s.updates, "inserts": s.inserts, "samples": s.samples, "replay_size": s.replay_size,
                        "updates_per_s": s.updates_per_s, "inserts_per_s": s.inserts_per_s, "episodes": s.episodes,
                        "successes": s.successes, "policy_lag": s.policy_lag, "workers": workers, "last_evaluation": eval,
                    }))?
                )?;
            }
            Query::Act { obs } => {
                let req = pb::ActRequest {
                    input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: obs })),
                    shield_margin: None,
                };
                let r = c.act(authed(req, &token)).await.map_err(fail)?.into_inner();
                outln!("{}", serde_json::json!({"version": r.version, "action": r.actions}))?;
            }
            Query::Rollout { seed, scenario, shield, lookahead } => {
                let p = c.get_policy(authed(pb::GetPolicyRequest {}, &token)).await.map_err(fail)?.into_inner();
                let actor = ExportedActor::from_bytes(&p.safetensors).map_err(anyhow::Error::msg).context("the served policy")?;
                let reg = crl_shared::ScenarioRegistry::default();
                let chosen = scenario.is_some();
                let name = scenario.unwrap_or(p.scenario);
                let from = reg.get(&name).map_err(anyhow::Error::from).with_context(|| match chosen {
                    true => format!("--scenario {name}"),
                    false => format!(
                        "the policy was trained on {name:?}, a mix or not a built-in scenario; pass --scenario to name a built-in one to draw from"
                    ),
                })?;
                let episode = crl_shared::episode::generate(from, &actor.env, seed)?;
                let req = pb::RolloutRequest { task: Some(task_message(&episode)), max_steps: 0, shield_margin: shield, lookahead_rollouts: lookahead };
                let r = c.rollout(authed(req, &token)).await.map_err(fail)?.into_inner();
                let count = |v: pb::ShieldVerdict| r.steps.iter().filter(|s| s.shield == v as i32).count();
                let shield = shield.map(|margin| {
                    use pb::ShieldVerdict::*;
                    serde_json::json!({"margin": margin, "kept": count(Kept), "replaced": count(Replaced), "none_safe": count(NoneSafe)})
                });
                outln!(
                    "{}",
                    serde_json::json!({"version": r.version, "scenario": name, "seed": seed, "status": r.status,
                    "steps": r.steps.len(), "final_error": r.steps.last().map(|s| s.error), "shield": shield, "lookahead": lookahead})
                )?;
            }
            Query::Policy { out } => {
                let p = c.get_policy(authed(pb::GetPolicyRequest {}, &token)).await.map_err(fail)?.into_inner();
                std::fs::write(&out, &p.safetensors).with_context(|| format!("cannot write {}", out.display()))?;
                eprintln!("crl: policy version {} ({} bytes) written to {}", p.version, p.safetensors.len(), out.display());
            }
            // Answered above, before a Learner client is made.
            Query::Health { .. } => {}
        }
        Ok(())
    })
}
