//! The evaluation protocol (`environment.md` section 6): deterministic episodes on named seeds,
//! success / collision / timeout rates with 95% Wilson intervals, the effectiveness score and the
//! trajectory metrics.

use std::fmt;
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::config::EnvConfig;
use crate::controller::{run_until_done, Controller};
use crate::env::{Env, Status};
use crate::error::EnvError;
use crate::geometry::distance;
use crate::scenario::Scenario;

/// Episodes the effectiveness score averages over (the authors' test script).
pub const EFFECTIVENESS_EPISODES: usize = 10;

/// Normal quantile of the 95% interval.
const Z95: f64 = 1.959_963_984_540_054;

/// What one evaluation episode did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode seed.
    pub seed: u64,
    /// How it ended.
    pub status: Status,
    /// Steps taken.
    pub steps: u32,
    /// Undiscounted return.
    pub episode_return: f64,
    /// Distance travelled by the tip, metres.
    pub path_length: f64,
    /// Mean Euclidean norm of `a_t - a_{t-1}` over the episode's steps (the first step compares
    /// with a zero action).
    pub smoothness: f64,
    /// Tip-goal distance at the end, metres.
    pub final_error: f64,
    /// Least distance from a checked point to an obstacle surface over the episode, metres
    /// (`None` without obstacles).
    pub min_clearance: Option<f64>,
}

/// A proportion with its 95% Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rate {
    /// Episodes counted.
    pub count: usize,
    /// Episodes in all.
    pub total: usize,
    /// `count / total`.
    pub rate: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
}

impl Rate {
    /// `count` of `total` with the Wilson interval at 95%.
    pub fn wilson(count: usize, total: usize) -> Self {
        if total == 0 {
            return Self { count, total, rate: 0.0, low: 0.0, high: 1.0 };
        }
        let n = total as f64;
        let p = count as f64 / n;
        let z2 = Z95 * Z95;
        let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
        let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
        Self { count, total, rate: p, low: (centre - half).max(0.0), high: (centre + half).min(1.0) }
    }
}

impl fmt::Display for Rate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:5.1}% [{:5.1}, {:5.1}]", 100.0 * self.rate, 100.0 * self.low, 100.0 * self.high)
    }
}

/// The metrics of spec section 6 over a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// Episodes run.
    pub episodes: usize,
    /// Reached the goal without collision.
    pub success: Rate,
    /// Ended in a collision.
    pub collision: Rate,
    /// Hit the step cap.
    pub timeout: Rate,
    /// Mean steps at episode end over the first 10 episodes, a failure counting `max_steps`;
    /// lower is better.
    pub effectiveness_score: f64,
    /// Mean tip path length, metres.
    pub mean_path_length: f64,
    /// Mean of the per-episode smoothness.
    pub mean_smoothness: f64,
    /// Mean final tip-goal distance, metres.
    pub mean_final_error: f64,
    /// Mean of the per-episode least clearance, metres (`None` without obstacles).
    pub mean_min_clearance: Option<f64>,
    /// Mean undiscounted return.
    pub mean_return: f64,
}

/// The effectiveness score of episodes given, in order, as their steps when they succeeded (`None`
/// when not): the mean over the first [`EFFECTIVENESS_EPISODES`], a failure counting `max_steps`
/// (0 without episodes).
pub fn effectiveness_score(successes: impl Iterator<Item = Option<u32>>, max_steps: u32) -> f64 {
    let first: Vec<f64> = successes.take(EFFECTIVENESS_EPISODES).map(|s| s.unwrap_or(max_steps) as f64).collect();
    if first.is_empty() {
        0.0
    } else {
        first.iter().sum::<f64>() / first.len() as f64
    }
}

impl Summary {
    /// Summarises records; `max_steps` is what a failed episode counts in the effectiveness score.
    pub fn of(scenario: &str, records: &[EpisodeRecord], max_steps: u32) -> Self {
        let n = records.len();
        let count = |s: Status| records.iter().filter(|r| r.status == s).count();
        let mean = |f: &dyn Fn(&EpisodeRecord) -> f64| if n == 0 { 0.0 } else { records.iter().map(f).sum::<f64>() / n as f64 };
        let clearances: Vec<f64> = records.iter().filter_map(|r| r.min_clearance).collect();
        Self {
            scenario: scenario.to_string(),
            episodes: n,
            success: Rate::wilson(count(Status::Success), n),
            collision: Rate::wilson(count(Status::Collision), n),
            timeout: Rate::wilson(count(Status::Truncated), n),
            effectiveness_score: effectiveness_score(records.iter().map(|r| (r.status == Status::Success).then_some(r.steps)), max_steps),
            mean_path_length: mean(&|r| r.path_length),
            mean_smoothness: mean(&|r| r.smoothness),
            mean_final_error: mean(&|r| r.final_error),
            mean_min_clearance: (!clearances.is_empty()).then(|| clearances.iter().sum::<f64>() / clearances.len() as f64),
            mean_return: mean(&|r| r.episode_return),
        }
    }

    /// A fixed-width text table, one metric per line.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let clearance = self.mean_min_clearance.map_or("-".to_string(), |c| format!("{:.4} m", c));
        let rows = [
            ("scenario", self.scenario.clone()),
            ("episodes", self.episodes.to_string()),
            ("success [95% CI]", self.success.to_string()),
            ("collision [95% CI]", self.collision.to_string()),
            ("timeout [95% CI]", self.timeout.to_string()),
            ("effectiveness score", format!("{:.1} steps", self.effectiveness_score)),
            ("mean path length", format!("{:.4} m", self.mean_path_length)),
            ("mean smoothness", format!("{:.4}", self.mean_smoothness)),
            ("mean final error", format!("{:.4} m", self.mean_final_error)),
            ("mean min clearance", clearance),
            ("mean return", format!("{:.2}", self.mean_return)),
        ];
        for (k, v) in rows {
            s.push_str(&format!("{k:<22}{v}\n"));
        }
        s
    }
}

/// Accumulates one episode's metrics step by step.
#[derive(Debug, Clone)]
pub struct EpisodeTracker {
    rec: EpisodeRecord,
    prev_action: [f32; 3],
    action_change: f64,
}

impl EpisodeTracker {
    /// Starts tracking the episode `env` has just been reset to.
    pub fn start(env: &Env) -> Self {
        let has_obstacles = !env.episode().obstacles.is_empty();
        let rec = EpisodeRecord {
            seed: env.episode().seed,
            status: Status::Running,
            steps: 0,
            episode_return: 0.0,
            path_length: 0.0,
            smoothness: 0.0,
            final_error: env.error(),
            min_clearance: has_obstacles.then(|| env.clearance()),
        };
        Self { rec, prev_action: [0.0; 3], action_change: 0.0 }
    }

    /// Steps `env` with `action` and records the step.
    pub fn step(&mut self, env: &mut Env, action: &[f32]) -> Result<Status, EnvError> {
        let before = env.tip();
        let out = env.step(action)?;
        let applied = env.last_action();
        self.action_change += (0..3).map(|i| ((applied[i] - self.prev_action[i]) as f64).powi(2)).sum::<f64>().sqrt();
        self.prev_action = applied;
        let r = &mut self.rec;
        r.path_length += distance(&before, &env.tip());
        r.episode_return += out.reward;
        r.status = out.status;
        r.steps = env.steps();
        r.final_error = env.error();
        if let Some(c) = r.min_clearance.as_mut() {
            *c = c.min(env.clearance());
        }
        Ok(out.status)
    }

    /// The record so far (complete once the status is done).
    pub fn finish(mut self) -> EpisodeRecord {
        self.rec.smoothness = self.action_change / self.rec.steps.max(1) as f64;
        self.rec
    }
}

/// Everything that happened in one episode, step by step (for figures and `Rollout` replies).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Trace {
    /// The episode.
    pub episode: crate::episode::Episode,
    /// Curvatures before the first step and after each step (`steps + 1` entries).
    pub q: Vec<[f64; 3]>,
    /// Tip positions, same indexing as `q`.
    pub tips: Vec<[f64; 2]>,
    /// Applied (clipped) actions, one per step.
    pub actions: Vec<[f32; 3]>,
    /// The summary record.
    pub record: EpisodeRecord,
}

/// Runs the episode `env` is at to its end with `ctrl`, keeping every state.
pub fn trace_episode(env: &mut Env, ctrl: &mut dyn Controller) -> Result<Trace, EnvError> {
    let mut tracker = EpisodeTracker::start(env);
    let mut trace =
        Trace { episode: env.episode().clone(), q: vec![*env.q()], tips: vec![env.tip()], actions: vec![], record: tracker.rec.clone() };
    run_until_done(std::slice::from_mut(env), ctrl, |_, env, action| {
        let done = tracker.step(env, action)?.done();
        trace.q.push(*env.q());
        trace.tips.push(env.tip());
        trace.actions.push(env.last_action());
        Ok::<_, EnvError>(done)
    })?;
    trace.record = tracker.finish();
    Ok(trace)
}

/// Runs the episode `env` is at to its end with `ctrl` and records it.
pub fn run_episode(env: &mut Env, ctrl: &mut dyn Controller) -> Result<EpisodeRecord, EnvError> {
    Ok(trace_episode(env, ctrl)?.record)
}

/// Evaluates `ctrl` on the episodes of `seeds` in `scenario`. All episodes run in lockstep, so a
/// learned policy acts on every running episode with one batched forward pass.
pub fn evaluate(
    cfg: &EnvConfig,
    scenario: &Scenario,
    ctrl: &mut dyn Controller,
    seeds: Range<u64>,
) -> Result<(Summary, Vec<EpisodeRecord>), EnvError> {
    let mut envs = Vec::new();
    for seed in seeds {
        envs.push(Env::new(cfg.clone(), scenario.clone(), seed)?);
    }
    let mut trackers: Vec<Option<EpisodeTracker>> = envs.iter().map(|e| Some(EpisodeTracker::start(e))).collect();
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; envs.len()];
    run_until_done(&mut envs, ctrl, |i, env, action| {
        let tracker = trackers[i].as_mut().expect("running episodes have trackers");
        let done = tracker.step(env, action)?.done();
        if done {
            records[i] = trackers[i].take().map(EpisodeTracker::finish);
        }
        Ok::<_, EnvError>(done)
    })?;
    let records: Vec<EpisodeRecord> = records.into_iter().map(|r| r.expect("every episode finished")).collect();
    Ok((Summary::of(&scenario.name, &records, cfg.max_steps), records))
}

/// [`evaluate`] on each of `scenarios` with the same seeds, summarised together under the
/// scenarios' names joined by `+`. The records interleave the scenarios (episode 0 of each, then
/// episode 1 of each, ...), so the effectiveness score's first episodes come from all of them. A
/// scenario listed twice (a training weight) is evaluated once.
pub fn evaluate_mix(
    cfg: &EnvConfig,
    scenarios: &[Scenario],
    ctrl: &mut dyn Controller,
    seeds: Range<u64>,
) -> Result<(Summary, Vec<EpisodeRecord>), EnvError> {
    let mut distinct: Vec<&Scenario> = Vec::with_capacity(scenarios.len());
    for s in scenarios {
        if !distinct.iter().any(|d| d.name == s.name) {
            distinct.push(s);
        }
    }
    if let [one] = distinct[..] {
        return evaluate(cfg, one, ctrl, seeds);
    }
    let mut each = Vec::with_capacity(distinct.len());
    for s in distinct {
        each.push(evaluate(cfg, s, ctrl, seeds.clone())?.1.into_iter());
    }
    let mut records = Vec::with_capacity(each.iter().map(|r| r.len()).sum());
    for _ in seeds {
        records.extend(each.iter_mut().filter_map(Iterator::next));
    }
    Ok((Summary::of(&crate::scenario::mix_name(scenarios), &records, cfg.max_steps), records))
}

/// Episodes the training-return moving average of [`convergence_episode`] spans.
pub const CONVERGENCE_WINDOW: usize = 100;

/// The convergence episode (`environment.md` section 6): the first training episode (counted
/// from 1) from which on the 100-episode moving average of the training return stays within 5%
/// of its whole range of its final value. The average is taken over full windows only (from
/// episode 100 on), so a few noisy early episodes do not widen the range. `None` with fewer than
/// 100 episodes or a non-finite return.
pub fn convergence_episode(returns: &[f64]) -> Option<usize> {
    if returns.len() < CONVERGENCE_WINDOW || returns.iter().any(|r| !r.is_finite()) {
        return None;
    }
    let avg: Vec<f64> = returns.windows(CONVERGENCE_WINDOW).map(|w| w.iter().sum::<f64>() / CONVERGENCE_WINDOW as f64).collect();
    let last = *avg.last()?;
    let (lo, hi) = avg.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let band = 0.05 * (hi - lo);
    // Walk back from the end while the average stays in the band; avg[k] ends at episode k + 100.
    let settled = avg.iter().rev().take_while(|v| (*v - last).abs() <= band).count();
    Some(avg.len() - settled + CONVERGENCE_WINDOW)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mixed_evaluation_is_each_scenarios_evaluation_interleaved() {
        let reg = crate::ScenarioRegistry::default();
        let mix = reg.get_mix("easy+hard").unwrap();
        let cfg = EnvConfig::default();
        let mut ctrl = crate::controller::JacobianBaseline::default();
        let (summary, records) = evaluate_mix(&cfg, &mix, &mut ctrl, 10..14).unwrap();
        let (easy, easy_records) = evaluate(&cfg, &mix[0], &mut ctrl, 10..14).unwrap();
        let (hard, hard_records) = evaluate(&cfg, &mix[1], &mut ctrl, 10..14).unwrap();
        assert_eq!((summary.scenario.as_str(), summary.episodes), ("easy+hard", 8));
        assert_eq!(summary.success.count, easy.success.count + hard.success.count);
        let interleaved: Vec<EpisodeRecord> = easy_records.into_iter().zip(hard_records).flat_map(|(e, h)| [e, h]).collect();
        assert_eq!(records, interleaved);
        assert_eq!(evaluate_mix(&cfg, &mix[..1], &mut ctrl, 10..14).unwrap().0, easy, "one scenario is plain evaluate");
        let weighted = reg.get_mix("easy+hard+hard").unwrap();
        let (once, once_records) = evaluate_mix(&cfg, &weighted, &mut ctrl, 10..14).unwrap();
        assert_eq!((once.episodes, once_records), (8, records), "a scenario listed twice is evaluated once");
    }

    #[test]
    fn convergence_is_where_the_moving_average_settles_for_good() {
        assert_eq!(convergence_episode(&[]), None);
        assert_eq!(convergence_episode(&[3.0; 99]), None, "no full window yet");
        assert_eq!(convergence_episode(&[3.0; 150]), Some(100), "a flat curve has converged at the first full window");
        // -100 for 300 episodes, then 0: the average climbs over episodes 301-400 and is within
        // 5% of the range (5) of its final 0 once it holds 95 zeros, at episode 395.
        let mut r = vec![-100.0; 300];
        r.extend(vec![0.0; 300]);
        assert_eq!(convergence_episode(&r), Some(395));
        // One bad late episode (551) sits in every window to the end: the final average is -10,
        // 10 away from the 0 before it, so convergence moves to episode 551.
        let mut late = r.clone();
        late[550] = -1000.0;
        assert_eq!(convergence_episode(&late), Some(551));
        late[10] = f64::NAN;
        assert_eq!(convergence_episode(&late), None);
    }

    #[test]
    fn wilson_interval_matches_a_hand_computed_case() {
        // 94 of 100: centre 0.9248, half-width 0.0506 (standard tables).
        let r = Rate::wilson(94, 100);
        assert!((r.low - 0.8752).abs() < 1e-3 && (r.high - 0.9722).abs() < 1e-3, "{r:?}");
        let all = Rate::wilson(10, 10);
        assert!(all.high > 1.0 - 1e-12 && (all.low - 10.0 / (10.0 + Z95 * Z95)).abs() < 1e-12, "{all:?}");
    }

    #[test]
    fn effectiveness_counts_failures_as_max_steps_over_the_first_ten() {
        let rec = |status, steps| EpisodeRecord {
            seed: 0,
            status,
            steps,
            episode_return: 0.0,
            path_length: 0.0,
            smoothness: 0.0,
            final_error: 0.0,
            min_clearance: None,
        };
        let mut v = vec![rec(Status::Success, 100); 9];
        v.push(rec(Status::Collision, 20));
        v.push(rec(Status::Success, 1)); // the 11th is not counted
        let s = Summary::of("x", &v, 500);
        assert!((s.effectiveness_score - (900.0 + 500.0) / 10.0).abs() < 1e-12);
        assert_eq!(s.success.count, 10);
        assert_eq!(s.collision.count, 1);
    }
}
