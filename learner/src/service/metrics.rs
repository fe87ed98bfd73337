//! The learner's Prometheus page: its counters and rates, per-worker rates, policy lag, and the
//! last evaluation (served by `crl_rollout_worker::metrics::spawn`, as the worker's page is).

use std::fmt::Write as _;

use super::state::Shared;

/// The metrics page.
pub fn render(s: &Shared) -> String {
    let c = s.counters.lock().unwrap().clone();
    let mut out = String::new();
    let mut metric =
        |name: &str, kind: &str, help: &str, value: f64| crl_rollout_worker::metrics::write_metric(&mut out, name, kind, help, value);
    metric("crl_updates_total", "counter", "Gradient updates.", c.updates as f64);
    metric("crl_inserts_total", "counter", "Transitions received from workers.", c.inserts as f64);
    metric("crl_samples_total", "counter", "Transitions sampled into update batches.", c.samples as f64);
    metric("crl_replay_size", "gauge", "Transitions held in the replay buffer.", c.replay_size as f64);
    metric("crl_updates_per_second", "gauge", "Updates per second over the last second or so.", c.updates_per_s);
    metric("crl_inserts_per_second", "gauge", "Inserts per second over the last second or so.", c.inserts_per_s);
    metric("crl_samples_per_second", "gauge", "Transitions sampled into batches per second over the last second or so.", c.samples_per_s);
    metric("crl_policy_version", "gauge", "Newest published policy version.", s.current().version as f64);
    metric("crl_policy_lag", "gauge", "Moving average of learner version minus acting version.", c.policy_lag);
    metric("crl_episodes_total", "counter", "Training episodes finished.", c.episodes as f64);
    metric("crl_successes_total", "counter", "Training episodes that reached the goal.", c.successes as f64);
    metric("crl_episode_return", "gauge", "Moving average of the training episodes' returns (weight 0.01 each).", c.episode_return);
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
