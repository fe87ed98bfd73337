//! Prometheus metrics over plain HTTP (`GET /metrics`, text format 0.0.4), for the learner's and
//! the worker's `--metrics-listen`: a tiny HTTP/1.1 responder on tokio (every request gets the
//! page; that is all a scraper needs), and the worker's own counters.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering::Relaxed};
use std::sync::Arc;
use std::time::Instant;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Appends one metric with its help and type lines.
pub fn write_metric(out: &mut String, name: &str, kind: &str, help: &str, value: f64) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
}

/// Serves `render()` on `addr` from a task on `rt`, logging why if the server stops.
pub fn spawn(rt: &tokio::runtime::Runtime, addr: SocketAddr, render: impl Fn() -> String + Send + Sync + 'static) {
    let render: Arc<dyn Fn() -> String + Send + Sync> = Arc::new(render);
    rt.spawn(async move {
        if let Err(e) = serve(addr, render).await {
            tracing::error!(%addr, error = %e, "metrics server stopped");
        }
    });
}

/// Answers every HTTP request on `addr` with `render()` until the task is dropped.
async fn serve(addr: SocketAddr, render: Arc<dyn Fn() -> String + Send + Sync>) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    tracing::info!(%addr, "metrics on http://{addr}/metrics");
    loop {
        let (mut sock, _) = listener.accept().await?;
        let render = render.clone();
        tokio::spawn(async move {
            // Read the request head (bounded); its path does not matter.
            let mut buf = [0u8; 4096];
            let mut seen = 0;
            while seen < buf.len() {
                match sock.read(&mut buf[seen..]).await {
                    Ok(0) | Err(_) => return,
                    Ok(n) => seen += n,
                }
                if buf[..seen].windows(4).any(|w| w == b"\r\n\r\n") {
                    break;
                }
            }
            let body = render();
            let head = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = sock.write_all(head.as_bytes()).await;
            let _ = sock.write_all(body.as_bytes()).await;
        });
    }
}

/// What a worker process counts, shared between its client loop and its metrics page.
#[derive(Debug)]
pub struct WorkerMetrics {
    started: Instant,
    /// Env steps, summed over instances, over every session.
    pub env_steps: AtomicU64,
    /// Training episodes finished.
    pub episodes: AtomicU64,
    /// Episodes that reached the goal.
    pub successes: AtomicU64,
    /// Sessions started with a learner (1 + reconnects).
    pub sessions: AtomicU64,
    /// Policy version it acts with.
    pub policy_version: AtomicU64,
    /// Broadcast latency of the last adopted policy, microseconds (learner clock to worker
    /// clock; exact only where both run on one clock).
    pub broadcast_latency_us: AtomicI64,
}

impl Default for WorkerMetrics {
    fn default() -> Self {
        Self {
            started: Instant::now(),
            env_steps: AtomicU64::new(0),
            episodes: AtomicU64::new(0),
            successes: AtomicU64::new(0),
            sessions: AtomicU64::new(0),
            policy_version: AtomicU64::new(0),
            broadcast_latency_us: AtomicI64::new(0),
        }
    }
}

impl WorkerMetrics {
    /// The metrics page of worker `id`.
    pub fn render(&self, id: u64) -> String {
        let mut out = String::new();
        let steps = self.env_steps.load(Relaxed) as f64;
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        write_metric(&mut out, "crl_worker_id", "gauge", "This worker's id.", id as f64);
        write_metric(&mut out, "crl_worker_env_steps_total", "counter", "Env steps, summed over instances.", steps);
        write_metric(&mut out, "crl_worker_env_steps_per_second", "gauge", "Env steps per second since the process started.", steps / secs);
        write_metric(&mut out, "crl_worker_episodes_total", "counter", "Training episodes finished.", self.episodes.load(Relaxed) as f64);
        write_metric(
            &mut out,
            "crl_worker_successes_total",
            "counter",
            "Training episodes that reached the goal.",
            self.successes.load(Relaxed) as f64,
        );
        write_metric(
            &mut out,
            "crl_worker_sessions_total",
            "counter",
            "Learner sessions started (1 + reconnects).",
            self.sessions.load(Relaxed) as f64,
        );
        write_metric(
            &mut out,
            "crl_worker_policy_version",
            "gauge",
            "Policy version the worker acts with.",
            self.policy_version.load(Relaxed) as f64,
        );
        let latency = self.broadcast_latency_us.load(Relaxed) as f64 * 1e-6;
        write_metric(
            &mut out,
            "crl_worker_broadcast_latency_seconds",
            "gauge",
            "From the learner packing the last adopted policy to its adoption here.",
            latency,
        );
        out
    }
}
