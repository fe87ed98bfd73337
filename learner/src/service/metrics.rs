//! Prometheus metrics over plain HTTP (`GET /metrics`, text format 0.0.4): the learner's
//! counters and rates, per-worker rates, policy lag, and the last evaluation. A tiny HTTP/1.1
//! responder on tokio is all a scraper needs; every request gets the metrics.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::Arc;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::state::Shared;

/// The metrics page.
pub fn render(s: &Shared) -> String {
    let c = s.counters.lock().unwrap().clone();
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
    };
    metric("crl_updates_total", "counter", "Gradient updates.", c.updates as f64);
    metric("crl_inserts_total", "counter", "Transitions received from workers.", c.inserts as f64);
    metric("crl_samples_total", "counter", "Transitions sampled into update batches.", c.samples as f64);
    metric("crl_replay_size", "gauge", "Transitions held in the replay buffer.", c.replay_size as f64);
    metric("crl_updates_per_second", "gauge", "Updates per second over the last second or so.", c.updates_per_s);
    metric("crl_inserts_per_second", "gauge", "Inserts per second over the last second or so.", c.inserts_per_s);
    metric("crl_policy_version", "gauge", "Newest published policy version.", s.current().version as f64);
    metric("crl_policy_lag", "gauge", "Moving average of learner version minus acting version.", c.policy_lag);
    metric("crl_episodes_total", "counter", "Training episodes finished.", c.episodes as f64);
    metric("crl_successes_total", "counter", "Training episodes that reached the goal.", c.successes as f64);
    if let Some((_, e)) = &c.last_evaluation {
        metric("crl_eval_success", "gauge", "Success rate of the last evaluation.", e.success.rate);
    }
    let workers = s.workers.lock().unwrap();
    metric("crl_workers_connected", "gauge", "Connected rollout workers.", workers.len() as f64);
    let _ = writeln!(out, "# HELP crl_worker_env_steps_per_second Env steps per second of one worker.");
    let _ = writeln!(out, "# TYPE crl_worker_env_steps_per_second gauge");
    for (id, w) in workers.iter() {
        let _ = writeln!(out, "crl_worker_env_steps_per_second{{worker=\"{id}\"}} {}", w.env_steps_per_s());
    }
    out
}

/// Answers every HTTP request on `addr` with [`render`] until the task is dropped.
pub async fn serve(shared: Arc<Shared>, addr: SocketAddr) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    tracing::info!(%addr, "metrics on http://{addr}/metrics");
    loop {
        let (mut sock, _) = listener.accept().await?;
        let shared = shared.clone();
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
            let body = render(&shared);
            let head = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = sock.write_all(head.as_bytes()).await;
            let _ = sock.write_all(body.as_bytes()).await;
        });
    }
}
