//! The stream client: a thin adapter that runs the worker core against a remote learner over
//! one long-lived `WorkerSession` stream. Hello up; the learner's Welcome says what to run;
//! then transitions go up as credits allow and new actor weights come down. When the learner
//! goes away the client reconnects with jittered exponential backoff and starts fresh episodes.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::Duration;

use crl_proto::v1 as pb;
use crl_shared::export::ExportedActor;
use crl_shared::inference::MlpInference;
use crl_shared::{EnvConfig, Scenario, Status};
use pb::learner_client::LearnerClient;
use pb::learner_message::Kind as Down;
use pb::worker_message::Kind as Up;
use rand::Rng;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;

use crate::metrics::WorkerMetrics;
use crate::worker::{EpisodeSummary, RolloutWorker, TransitionBlock, WorkerConfig};

/// How a worker process finds and talks to its learner.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Learner address, e.g. `http://127.0.0.1:50051`.
    pub learner: String,
    /// This worker's id (unique among the learner's workers).
    pub worker_id: u64,
    /// Environment instances (0: the learner's `worker.num_envs`).
    pub num_envs: u32,
    /// Scenario this worker expects ("" accepts the learner's).
    pub scenario: String,
    /// First reconnect delay; doubles per failed try up to `max_backoff`, with full jitter.
    pub initial_backoff: Duration,
    /// Longest reconnect delay.
    pub max_backoff: Duration,
    /// Give up after this many consecutive failed connects (0: never).
    pub max_retries: u32,
    /// Counters for the worker's metrics page (`crl rollout-worker --metrics-listen`).
    pub metrics: Arc<WorkerMetrics>,
    /// Bearer token with the worker role, when the learner requires one.
    pub token: Option<crl_proto::auth::Secret>,
    /// TLS settings, when the learner serves TLS (its address is then https://).
    pub tls: Option<tonic::transport::ClientTlsConfig>,
}

/// Why a session ended.
#[derive(Debug)]
pub enum SessionEnd {
    /// The learner said so (training finished); the worker should exit.
    Shutdown(String),
    /// The connection failed or dropped; reconnect. `true` when the session had started (so the
    /// backoff starts over).
    Lost(String, bool),
    /// The learner refused this worker (bad hello); retrying will not help.
    Refused(String),
}

/// Runs sessions until the learner shuts the worker down; reconnects in between.
pub async fn run(cfg: ClientConfig) -> Result<String, String> {
    let mut session = 0u64;
    let mut failures = 0u32;
    let mut had_session = false;
    loop {
        match run_session(&cfg, session, had_session).await {
            SessionEnd::Shutdown(reason) => return Ok(reason),
            SessionEnd::Refused(reason) => return Err(reason),
            SessionEnd::Lost(reason, started) => {
                had_session |= started;
                failures = if started { 1 } else { failures + 1 };
                if cfg.max_retries > 0 && failures > cfg.max_retries {
                    return Err(format!("gave up after {} failed connects to {}: {reason}", cfg.max_retries, cfg.learner));
                }
                let delay = backoff(&cfg, failures, &mut rand::rng());
                tracing::warn!(worker = cfg.worker_id, %reason, ?delay, "learner session lost; reconnecting");
                tokio::time::sleep(delay).await;
            }
        }
        session += 1;
    }
}

/// Full-jitter exponential backoff: uniform in `[0, min(max, initial * 2^(tries-1))]`.
pub fn backoff(cfg: &ClientConfig, tries: u32, rng: &mut impl Rng) -> Duration {
    let cap = cfg.initial_backoff.saturating_mul(1u32 << tries.saturating_sub(1).min(16)).min(cfg.max_backoff);
    cap.mul_f64(rng.random::<f64>()).max(Duration::from_millis(10))
}

/// One session: connect, hello, then act and stream until it ends. HTTP/2 pings on the
/// connection (`crl_proto::KEEPALIVE_*`) end it when the learner stops answering (a network
/// cut, a dead host), and the worker reconnects. `had_session`: an earlier
/// session of this worker ran, so the learner may still hold it for a while (a cut connection
/// is noticed only when its keepalive fails) and a taken id is worth retrying.
async fn run_session(cfg: &ClientConfig, session: u64, had_session: bool) -> SessionEnd {
    let endpoint = match crl_proto::tls::endpoint(&cfg.learner, cfg.tls.as_ref()) {
        Ok(e) => e
            .connect_timeout(Duration::from_secs(5))
            .http2_keep_alive_interval(crl_proto::KEEPALIVE_INTERVAL)
            .keep_alive_timeout(crl_proto::KEEPALIVE_TIMEOUT)
            .keep_alive_while_idle(true),
        Err(e) => return SessionEnd::Refused(e),
    };
    let mut client = match endpoint.connect().await {
        Ok(ch) => LearnerClient::new(ch).max_decoding_message_size(64 << 20),
        Err(e) => return SessionEnd::Lost(format!("cannot connect: {e}"), false),
    };
    let fatal = |code: tonic::Code| refusal(code) && !(had_session && code == tonic::Code::AlreadyExists);
    let (tx, rx) = mpsc::channel::<pb::WorkerMessage>(16);
    let hello = pb::Hello { worker_id: cfg.worker_id, scenario: cfg.scenario.clone(), num_envs: cfg.num_envs };
    if tx.send(pb::WorkerMessage { kind: Some(Up::Hello(hello)) }).await.is_err() {
        return SessionEnd::Lost("stream closed before hello".into(), false);
    }
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    if let Some(t) = &cfg.token {
        t.attach(request.metadata_mut());
    }
    let mut down = match client.worker_session(request).await {
        Ok(r) => r.into_inner(),
        Err(s) if fatal(s.code()) => return SessionEnd::Refused(s.message().to_string()),
        // Our own old session, not yet noticed gone: retry, without counting it against
        // `max_retries` (the learner frees the id within its keepalive timeout).
        Err(s) if s.code() == tonic::Code::AlreadyExists => return SessionEnd::Lost(format!("session refused: {}", s.message()), true),
        Err(s) => return SessionEnd::Lost(format!("session refused: {}", s.message()), false),
    };
    let welcome = match down.next().await {
        Some(Ok(pb::LearnerMessage { kind: Some(Down::Welcome(w)) })) => w,
        Some(Err(s)) if fatal(s.code()) => return SessionEnd::Refused(s.message().to_string()),
        other => return SessionEnd::Lost(format!("expected a welcome, got {other:?}"), false),
    };
    // The learner sends the current policy right after the welcome; it fixes the actor's shape.
    let first = match down.next().await {
        Some(Ok(pb::LearnerMessage { kind: Some(Down::Policy(p)) })) => p,
        other => return SessionEnd::Lost(format!("expected the first policy, got {other:?}"), false),
    };
    let mut worker = match build_worker(cfg, &welcome, &first, session) {
        Ok(w) => w,
        Err(e) => return SessionEnd::Refused(e),
    };
    let rows_per_message = (welcome.rows_per_message as usize).max(worker.num_envs());
    let mut credits: u64 = 0;
    let mut pending = TransitionBlock::default();
    let mut pending_demo = false;
    let mut block = TransitionBlock::default();
    let mut episodes: Vec<EpisodeSummary> = Vec::new();
    let m = &cfg.metrics;
    m.sessions.fetch_add(1, Relaxed);
    m.policy_version.store(first.version, Relaxed);
    tracing::info!(worker = cfg.worker_id, session, envs = worker.num_envs(), "session started");
    loop {
        // Take every message that is already there, then act if credits allow.
        loop {
            let msg = if credits >= worker.num_envs() as u64 {
                match tokio::time::timeout(Duration::ZERO, down.next()).await {
                    Ok(m) => m,
                    Err(_) => break,
                }
            } else {
                down.next().await
            };
            match msg {
                None => return SessionEnd::Lost("learner closed the stream".into(), true),
                Some(Err(s)) => return SessionEnd::Lost(format!("stream error: {}", s.message()), true),
                Some(Ok(pb::LearnerMessage { kind })) => match kind {
                    Some(Down::Credits(c)) => credits += c.rows,
                    Some(Down::Policy(p)) => {
                        if let Err(e) = adopt_policy(&mut worker, &p, m) {
                            return SessionEnd::Refused(format!("policy version {}: {e}", p.version));
                        }
                    }
                    Some(Down::Shutdown(s)) => return SessionEnd::Shutdown(s.reason),
                    Some(Down::Welcome(_)) | None => {}
                },
            }
        }
        let demonstrating = worker.is_demonstrating();
        if demonstrating != pending_demo && !pending.is_empty() {
            if let Err(e) = flush(&tx, &mut pending, pending_demo).await {
                return e;
            }
        }
        pending_demo = demonstrating;
        if let Err(e) = worker.step(&mut block, &mut episodes) {
            return SessionEnd::Refused(format!("worker step failed: {e}"));
        }
        credits = credits.saturating_sub(block.len() as u64);
        m.env_steps.fetch_add(block.len() as u64, Relaxed);
        m.episodes.fetch_add(episodes.len() as u64, Relaxed);
        m.successes.fetch_add(episodes.iter().filter(|e| e.status == Status::Success).count() as u64, Relaxed);
        append(&mut pending, &block);
        if pending.len() >= rows_per_message {
            if let Err(e) = flush(&tx, &mut pending, pending_demo).await {
                return e;
            }
        }
        if !episodes.is_empty() {
            let msg = pb::EpisodeSummaries { episodes: episodes.drain(..).map(episode_to_proto).collect() };
            if tx.send(pb::WorkerMessage { kind: Some(Up::Episodes(msg)) }).await.is_err() {
                return SessionEnd::Lost("learner went away".into(), true);
            }
        }
    }
}

/// Codes that say the learner will not take this worker as it is (a bad hello, a taken id, a
/// missing or wrong token): retrying cannot help.
fn refusal(code: tonic::Code) -> bool {
    use tonic::Code::*;
    matches!(code, InvalidArgument | AlreadyExists | Unauthenticated | PermissionDenied)
}

/// The worker core for this session, from the learner's welcome and first policy. Each session
/// gets its own episode seeds (fresh episodes after a reconnect).
fn build_worker(cfg: &ClientConfig, w: &pb::Welcome, first: &pb::PolicyWeights, session: u64) -> Result<RolloutWorker, String> {
    let env: EnvConfig = serde_json::from_str(&w.env_json).map_err(|e| format!("welcome env: {e}"))?;
    let scenario: Scenario = serde_json::from_str(&w.scenario_json).map_err(|e| format!("welcome scenario: {e}"))?;
    let mut wc: WorkerConfig = serde_json::from_str(&w.worker_json).map_err(|e| format!("welcome worker config: {e}"))?;
    if cfg.num_envs > 0 {
        wc.num_envs = cfg.num_envs as usize;
    }
    let exported = ExportedActor::from_bytes(&first.safetensors).map_err(|e| format!("first policy: {e}"))?;
    let actor = MlpInference::from_weights(&exported.weights)?;
    let seed = crl_shared::seeds::mix(w.run_seed ^ crl_shared::seeds::mix(session.wrapping_add(1)));
    let mut worker = RolloutWorker::new(cfg.worker_id, &env, &scenario, wc, actor.clone(), seed).map_err(|e| e.to_string())?;
    worker.set_actor(actor, first.version);
    Ok(worker)
}

fn adopt_policy(worker: &mut RolloutWorker, p: &pb::PolicyWeights, m: &WorkerMetrics) -> Result<(), String> {
    let actor = ExportedActor::from_bytes(&p.safetensors)?;
    if !worker.set_policy(&actor.weights, p.version)? {
        return Ok(());
    }
    m.policy_version.store(p.version, Relaxed);
    if p.published_unix_micros > 0 {
        let latency_us = crl_shared::unix_micros() - p.published_unix_micros;
        m.broadcast_latency_us.store(latency_us, Relaxed);
        tracing::debug!(version = p.version, latency_us, "adopted policy (latency exact on a shared clock)");
    }
    Ok(())
}

fn append(into: &mut TransitionBlock, b: &TransitionBlock) {
    into.policy_version = b.policy_version;
    into.worker_id = b.worker_id;
    into.episode_ids.extend_from_slice(&b.episode_ids);
    into.obs.extend_from_slice(&b.obs);
    into.actions.extend_from_slice(&b.actions);
    into.rewards.extend_from_slice(&b.rewards);
    into.next_obs.extend_from_slice(&b.next_obs);
    into.terminal.extend_from_slice(&b.terminal);
    into.truncated.extend_from_slice(&b.truncated);
    into.labels.extend_from_slice(&b.labels);
}

async fn flush(tx: &mpsc::Sender<pb::WorkerMessage>, b: &mut TransitionBlock, demonstration: bool) -> Result<(), SessionEnd> {
    let batch = pb::TransitionBatch {
        policy_version: b.policy_version,
        episode_ids: std::mem::take(&mut b.episode_ids),
        obs: std::mem::take(&mut b.obs),
        actions: std::mem::take(&mut b.actions),
        rewards: std::mem::take(&mut b.rewards),
        next_obs: std::mem::take(&mut b.next_obs),
        terminal: std::mem::take(&mut b.terminal),
        truncated: std::mem::take(&mut b.truncated),
        labels: std::mem::take(&mut b.labels),
        demonstration,
    };
    tx.send(pb::WorkerMessage { kind: Some(Up::Transitions(batch)) }).await.map_err(|_| SessionEnd::Lost("learner went away".into(), true))
}

/// The status a wire name stands for ([`status_name`]'s inverse; `None` for an unknown name).
pub fn status_from_name(name: &str) -> Option<Status> {
    [Status::Success, Status::Collision, Status::Truncated, Status::Running].into_iter().find(|s| status_name(*s) == name)
}

/// The wire name of an episode's end.
pub fn status_name(s: Status) -> &'static str {
    match s {
        Status::Success => "success",
        Status::Collision => "collision",
        Status::Truncated => "timeout",
        Status::Running => "running",
    }
}

fn episode_to_proto(e: EpisodeSummary) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        episode_id: e.episode_id,
        episode_return: e.episode_return,
        length: e.length,
        status: status_name(e.status).into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn backoff_grows_to_its_cap_and_stays_jittered() {
        let cfg = ClientConfig {
            learner: String::new(),
            worker_id: 0,
            num_envs: 0,
            scenario: String::new(),
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
            max_retries: 0,
            metrics: Default::default(),
            token: None,
            tls: None,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for tries in 1..20 {
            let cap = Duration::from_millis(100).saturating_mul(1 << (tries - 1).min(16)).min(Duration::from_secs(2));
            let draws: Vec<Duration> = (0..200).map(|_| backoff(&cfg, tries, &mut rng)).collect();
            assert!(draws.iter().all(|d| *d <= cap.max(Duration::from_millis(10))), "try {tries}: a delay above {cap:?}");
            let distinct: std::collections::BTreeSet<_> = draws.iter().collect();
            assert!(distinct.len() > 100, "try {tries}: delays are not jittered");
        }
    }
}
