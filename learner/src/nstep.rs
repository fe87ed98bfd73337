//! n-step transitions: per environment instance, the last `n` steps are held back and emitted as
//! `(s_t, a_t, sum_{i<k} gamma^i r_{t+i}, s_{t+k}, gamma^k or 0)`, with `k = n` mid-episode and the
//! remaining steps flushed when the episode ends (terminal: discount 0; truncated: `gamma^k`).
//! With `n = 1` it passes every transition straight through.

use std::collections::VecDeque;

use crate::replay::Transition;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct Pending {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: f32,
}

/// Per-instance queues of the steps not yet emitted.
#[derive(Debug, Clone)]
pub struct NStep {
    n: usize,
    gamma: f32,
    queues: Vec<VecDeque<Pending>>,
}

/// One environment step of one instance.
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// Observation acted on.
    pub obs: &'a [f32],
    /// Action taken.
    pub action: &'a [f32],
    /// Reward.
    pub reward: f32,
    /// Successor observation.
    pub next_obs: &'a [f32],
    /// The successor is terminal.
    pub terminal: bool,
    /// The episode ended here (terminal or truncated).
    pub done: bool,
}

impl NStep {
    /// Queues for `instances` environments.
    pub fn new(n: usize, gamma: f64, instances: usize) -> Self {
        Self { n: n.max(1), gamma: gamma as f32, queues: vec![VecDeque::new(); instances] }
    }

    /// The steps held back, per instance, for a checkpoint (JSON).
    pub fn state_json(&self) -> String {
        serde_json::to_string(&self.queues).unwrap_or_default()
    }

    /// Restores the held-back steps from [`Self::state_json`].
    pub fn restore_json(&mut self, json: &str) -> Result<(), String> {
        let q: Vec<VecDeque<Pending>> = serde_json::from_str(json).map_err(|e| format!("n-step state: {e}"))?;
        if q.len() != self.queues.len() || q.iter().any(|d| d.len() >= self.n.max(2)) {
            return Err(format!("n-step state has {} queues, expected {} of fewer than {} steps", q.len(), self.queues.len(), self.n));
        }
        self.queues = q;
        Ok(())
    }

    /// Records a step of instance `i` and emits every transition that is now complete.
    pub fn push(&mut self, i: usize, s: Step<'_>, mut emit: impl FnMut(Transition<'_>)) {
        let q = &mut self.queues[i];
        q.push_back(Pending { obs: s.obs.to_vec(), action: s.action.to_vec(), reward: s.reward });
        let emit_front = |q: &mut VecDeque<Pending>, emit: &mut dyn FnMut(Transition<'_>), gamma: f32, terminal: bool| {
            let k = q.len();
            let reward: f32 = q.iter().enumerate().map(|(j, p)| gamma.powi(j as i32) * p.reward).sum();
            let discount = if terminal { 0.0 } else { gamma.powi(k as i32) };
            let first = q.pop_front().expect("non-empty");
            emit(Transition { obs: &first.obs, action: &first.action, reward, next_obs: s.next_obs, discount });
        };
        if s.done {
            while !q.is_empty() {
                emit_front(q, &mut emit, self.gamma, s.terminal);
            }
        } else if q.len() >= self.n {
            emit_front(q, &mut emit, self.gamma, false);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(n: usize, rewards: &[f32], last_terminal: bool) -> Vec<(f32, f32, f32, f32)> {
        let mut ns = NStep::new(n, 0.5, 1);
        let mut out = Vec::new();
        for (t, &r) in rewards.iter().enumerate() {
            let obs = [t as f32];
            let next = [t as f32 + 1.0];
            let done = t + 1 == rewards.len();
            let step = Step { obs: &obs, action: &[0.0], reward: r, next_obs: &next, terminal: done && last_terminal, done };
            ns.push(0, step, |tr| out.push((tr.obs[0], tr.reward, tr.next_obs[0], tr.discount)));
        }
        out
    }

    #[test]
    fn one_step_passes_transitions_through() {
        assert_eq!(run(1, &[1.0, 2.0], true), vec![(0.0, 1.0, 1.0, 0.5), (1.0, 2.0, 2.0, 0.0)]);
    }

    #[test]
    fn three_step_sums_discounted_rewards_and_flushes_at_the_end() {
        let out = run(3, &[1.0, 2.0, 4.0, 8.0], true);
        assert_eq!(out[0], (0.0, 1.0 + 0.5 * 2.0 + 0.25 * 4.0, 3.0, 0.125));
        // The episode ends terminally after step 3: the rest flush with discount 0.
        assert_eq!(out[1], (1.0, 2.0 + 0.5 * 4.0 + 0.25 * 8.0, 4.0, 0.0));
        assert_eq!(out[2], (2.0, 4.0 + 0.5 * 8.0, 4.0, 0.0));
        assert_eq!(out[3], (3.0, 8.0, 4.0, 0.0));
    }

    #[test]
    fn a_truncated_episode_still_bootstraps_its_tail() {
        let out = run(3, &[1.0, 1.0], false);
        assert_eq!(out, vec![(0.0, 1.5, 2.0, 0.25), (1.0, 1.0, 2.0, 0.5)]);
    }
}
