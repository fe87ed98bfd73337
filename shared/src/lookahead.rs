//! Policy-guided look-ahead: a controller that plans by rolling a policy out on copies of the
//! env before it acts (in the spirit of the rollout algorithms of Bertsekas, and of search
//! guided by a learned policy). From the robot's state it runs the policy itself and
//! `rollouts - 1` perturbed versions of it (each starts with a detour of one to a few legs, each
//! a constant offset of random direction and length, then follows the policy, every action
//! scaled by a gain of its own) to the step cap, all batched through the policy. Where one
//! reaches the goal it follows the fewest-steps one to the end; the env is deterministic, so the
//! episode repeats the rollout state for state. Where none does, it takes `replan_every` steps of
//! the best (no collision, then the least final error) and plans again, and the rest of the plan
//! before competes with the new rollouts (as in receding-horizon control warm-started with the
//! last plan), so an episode never ends worse than a plan it had.
//!
//! Like the shield, it reads the env's state and steps copies of it (the env's own rules, moving
//! obstacles included): it is a model-based addition at run time, reported as such beside the
//! policy alone. It never does worse than the policy at the start: the unperturbed rollout is the
//! policy's own episode, so an episode the policy reaches the goal in is one it reaches too.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::controller::{run_until_done, run_until_done_observing, Controller};
use crate::env::{Env, Status};
use crate::geometry::{distance, Point};
use crate::kinematics::{forward, Curvatures, SECTIONS};

/// A waypoint counts as reached within this many goal tolerances of it: near enough to have
/// gone that way, without spending the step cap on a point that is not the goal.
const WAYPOINT_REACHED_TOLERANCES: f64 = 4.0;

/// How [`Lookahead`] searches.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LookaheadConfig {
    /// Rollouts per plan, the policy's own among them (1 or more).
    pub rollouts: usize,
    /// Largest size of a detour's constant action offset, per component (0 or more).
    pub detour_size: f32,
    /// Longest detour, steps (1 or more); each rollout draws its length up to this.
    pub detour_steps: u32,
    /// Most legs of a detour (1 or more): a rollout draws 1 to this many, each a constant offset
    /// of its own for a length of its own, one after another (a way round that turns).
    pub detour_legs: u32,
    /// Largest gain of a perturbed rollout (1 or more; 1, none): each draws one from 1 to this
    /// and scales its every action by it: a way round travelled faster, for goals the step cap
    /// leaves too little time to reach at the policy's own pace.
    pub detour_gain: f32,
    /// Share of the perturbed rollouts (0 to 1; 0, none) whose detour is a waypoint in place of
    /// legs: the policy is shown a goal of its own, a random reachable point, until its tip comes
    /// near it or the detour's steps run out, then the real goal. A way round chosen by where it
    /// passes, driven by the policy's own obstacle avoidance.
    pub waypoint_share: f32,
    /// Shortcut rollouts per plan that misses the goal (0: none). Each replays the chosen plan
    /// with a stretch of it, from one of its configurations to a later one, replaced by the
    /// straight line between them in curvature space at the most rate the line allows, then the
    /// plan's later actions and, once they run out, the policy; the best that ends better than
    /// the plan replaces it. Path shortcutting, as motion planners smooth a found path: where the
    /// search found a way in too slow for the step cap, the same way with its loops cut out.
    pub shortcuts: usize,
    /// Steps of a plan that does not reach the goal taken before planning again (1 or more).
    pub replan_every: u32,
    /// Whether a new plan competes with the rest of the one before (the incumbent, whose end is
    /// known without simulating it), so that an episode never ends worse than a plan it had.
    pub keep_incumbent: bool,
}

impl Default for LookaheadConfig {
    /// Detours of up to three legs of up to 300 steps each, gains up to 4, the incumbent kept:
    /// over 500 body episodes per scenario, 2.8 to 5.8 points more goals than one leg of up to 60
    /// from scratch, and 1.6 to 2.2 more than the same legs without gains or incumbent
    /// (`docs/body-collision.md`).
    fn default() -> Self {
        Self {
            rollouts: 32,
            detour_size: 1.0,
            detour_steps: 300,
            detour_legs: 3,
            detour_gain: 4.0,
            waypoint_share: 0.0,
            shortcuts: 0,
            replan_every: 25,
            keep_incumbent: true,
        }
    }
}

impl LookaheadConfig {
    /// Refuses a search that cannot run: no rollouts, no detour steps, a non-finite or negative
    /// detour, or a plan never left.
    pub fn check(&self) -> Result<(), String> {
        const MAX_ROLLOUTS: usize = 4096;
        const MAX_LEGS: u32 = 16;
        const MAX_GAIN: f32 = 16.0;
        if !(1..=MAX_ROLLOUTS).contains(&self.rollouts) {
            return Err(format!("look-ahead rollouts must be 1 to {MAX_ROLLOUTS}, got {}", self.rollouts));
        }
        if !(self.detour_size.is_finite() && self.detour_size >= 0.0) {
            return Err(format!("the look-ahead detour size must be 0 or more, got {}", self.detour_size));
        }
        if self.detour_steps == 0 || self.replan_every == 0 {
            return Err("look-ahead detour steps and replan interval must be 1 or more".into());
        }
        if !(1..=MAX_LEGS).contains(&self.detour_legs) {
            return Err(format!("look-ahead detour legs must be 1 to {MAX_LEGS}, got {}", self.detour_legs));
        }
        if !(self.detour_gain.is_finite() && (1.0..=MAX_GAIN).contains(&self.detour_gain)) {
            return Err(format!("the look-ahead detour gain must be 1 to {MAX_GAIN}, got {}", self.detour_gain));
        }
        if self.shortcuts > MAX_ROLLOUTS {
            return Err(format!("look-ahead shortcuts must be 0 to {MAX_ROLLOUTS}, got {}", self.shortcuts));
        }
        if !(0.0..=1.0).contains(&self.waypoint_share) {
            return Err(format!("the look-ahead waypoint share must be 0 to 1, got {}", self.waypoint_share));
        }
        Ok(())
    }
}

/// What the look-ahead did over the episodes it saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LookaheadCounts {
    /// Plans made.
    pub plans: u64,
    /// Plans with a rollout that reached the goal.
    pub plans_to_goal: u64,
    /// Of those, plans where the policy's own rollout did not, a perturbed one did.
    pub rescued: u64,
    /// Env steps simulated by the rollouts.
    pub simulated_steps: u64,
    /// Plans that kept the rest of the plan before, no new rollout ending better.
    pub incumbent_kept: u64,
    /// Plans whose chosen rollout a shortcut of it replaced.
    pub shortcut: u64,
}

/// A rollout's actions from the state where its plan began, and the curvatures before each.
struct Plan {
    /// The scenario it was made in: episodes of one seed in two scenarios follow their own.
    scenario: String,
    /// Env step at which `actions[0]` is taken.
    first_step: u32,
    actions: Vec<[f32; SECTIONS]>,
    /// The robot's curvatures before each action: the check that the env follows the plan.
    before: Vec<Curvatures>,
    /// Actions of it to take before planning again (all of them where it reaches the goal).
    keep: usize,
    /// How it ends, all of it taken.
    end: RolloutEnd,
}

impl Plan {
    /// The index of the plan's next action, where `env` is still on the plan: in its scenario, at
    /// one of its steps, with the curvatures the plan had there.
    fn step_on_plan(&self, env: &Env) -> Option<usize> {
        let i = env.steps().checked_sub(self.first_step)? as usize;
        let on_plan = self.scenario == env.scenario().name && i < self.actions.len() && self.before[i] == *env.q();
        on_plan.then_some(i)
    }

    /// The plan's action for `env`'s state, where the env is still on it and within its kept steps.
    fn action_for(&self, env: &Env) -> Option<[f32; SECTIONS]> {
        self.step_on_plan(env).filter(|&i| i < self.keep).map(|i| self.actions[i])
    }

    /// The plan's steps not yet taken, where `env` has taken exactly those it was to keep and is
    /// still on it: a plan from `env`'s state that ends as this one does.
    fn remainder(mut self, env: &Env) -> Option<Plan> {
        let i = self.step_on_plan(env).filter(|&i| i == self.keep)?;
        self.actions.drain(..i);
        self.before.drain(..i);
        self.first_step = env.steps();
        Some(self)
    }
}

/// A rollout's end, ordered for choosing: a success (fewer steps first), then an episode that did
/// not collide (less final error first), then a collision (later first).
#[derive(Debug, Clone, Copy)]
struct RolloutEnd {
    status: Status,
    steps: u32,
    error: f64,
}

impl RolloutEnd {
    fn rank(&self) -> (u8, f64) {
        match self.status {
            Status::Success => (0, f64::from(self.steps)),
            Status::Collision => (2, -f64::from(self.steps)),
            _ => (1, self.error),
        }
    }
}

/// A controller that plans with rollouts of `inner` before each stretch it acts.
pub struct Lookahead<'a> {
    inner: &'a mut dyn Controller,
    cfg: LookaheadConfig,
    /// The plan each running episode follows, by episode seed (the plan checks the scenario).
    plans: HashMap<u64, Plan>,
    counts: LookaheadCounts,
}

impl<'a> Lookahead<'a> {
    /// `inner` guided by a search of `cfg`.
    pub fn new(inner: &'a mut dyn Controller, cfg: LookaheadConfig) -> Result<Self, String> {
        cfg.check()?;
        Ok(Self { inner, cfg, plans: HashMap::new(), counts: LookaheadCounts::default() })
    }

    /// What it has done so far.
    pub fn counts(&self) -> LookaheadCounts {
        self.counts
    }

    /// The action for `env`: its plan's next one, planning first where it has none to follow.
    fn action(&mut self, env: &Env) -> [f32; SECTIONS] {
        let seed = env.episode().seed;
        if self.plans.get(&seed).and_then(|p| p.action_for(env)).is_none() {
            let incumbent = self.plans.remove(&seed).filter(|_| self.cfg.keep_incumbent).and_then(|p| p.remainder(env));
            let plan = self.plan(env, incumbent);
            self.plans.insert(seed, plan);
        }
        let plan = &self.plans[&seed];
        let i = (env.steps() - plan.first_step) as usize;
        let action = plan.actions[i];
        // After its kept steps the next step plans again, against the plan's rest; a plan's last
        // step ends its episode.
        if i + 1 >= plan.actions.len() {
            self.plans.remove(&seed);
        }
        action
    }

    /// Rolls the policy and its perturbed versions out from `env`'s state and keeps the best,
    /// or the `incumbent` (the rest of the plan before) where none ends better.
    fn plan(&mut self, env: &Env, incumbent: Option<Plan>) -> Plan {
        let n = self.cfg.rollouts;
        let detours: Vec<Detour> = (0..n).map(|i| self.detour(env, i)).collect();
        let mut sims: Vec<Env> = vec![env.clone(); n];
        let mut actions: Vec<Vec<[f32; SECTIONS]>> = vec![Vec::new(); n];
        let mut before: Vec<Vec<Curvatures>> = vec![Vec::new(); n];
        let mut ends: Vec<Option<RolloutEnd>> = vec![None; n];
        let counts = &mut self.counts;
        // A waypoint, once reached or timed out, is left for good.
        let mut heading_for_waypoint: Vec<bool> = detours.iter().map(|d| d.waypoint.is_some()).collect();
        let (start, reached) = (env.steps(), WAYPOINT_REACHED_TOLERANCES * env.config().goal_tolerance);
        let observe = |i: usize, sim: &Env, out: &mut [f32]| {
            if let (true, Some(w)) = (heading_for_waypoint[i], detours[i].waypoint) {
                heading_for_waypoint[i] = sim.steps() - start < w.steps && distance(&sim.tip(), &w.point) > reached;
                if heading_for_waypoint[i] {
                    return sim.observe_toward(w.point, out);
                }
            }
            sim.observe(out)
        };
        let rolled_out = run_until_done_observing(&mut sims, &mut *self.inner, observe, |i, sim, proposed| {
            let (offset, gain) = (detours[i].offset_at(actions[i].len() as u32), detours[i].gain);
            let a: [f32; SECTIONS] = std::array::from_fn(|k| ((proposed[k] + offset[k]) * gain).clamp(-1.0, 1.0));
            before[i].push(*sim.q());
            actions[i].push(a);
            counts.simulated_steps += 1;
            // A policy that proposes NaN ends its rollout as a failure, and is never chosen.
            let status = sim.step(&a).map_or(Status::Collision, |o| o.status);
            if status.done() {
                ends[i] = Some(RolloutEnd { status, steps: sim.steps(), error: sim.error() });
            }
            Ok::<_, std::convert::Infallible>(status.done())
        });
        let Ok(()) = rolled_out;
        let ends: Vec<RolloutEnd> = ends.into_iter().map(|e| e.expect("every rollout ended")).collect();
        let best = (0..n).min_by(|&a, &b| ends[a].rank().partial_cmp(&ends[b].rank()).expect("finite ranks")).expect("one rollout");
        let mut plan = match incumbent {
            Some(incumbent) if incumbent.end.rank() <= ends[best].rank() => {
                self.counts.incumbent_kept += 1;
                incumbent
            }
            _ => Plan {
                scenario: env.scenario().name.clone(),
                first_step: env.steps(),
                actions: std::mem::take(&mut actions[best]),
                before: std::mem::take(&mut before[best]),
                keep: 0,
                end: ends[best],
            },
        };
        if plan.end.status != Status::Success {
            if let Some(shorter) = self.shortcut(env, &plan) {
                self.counts.shortcut += 1;
                plan = shorter;
            }
        }
        self.counts.plans += 1;
        let reaches_goal = plan.end.status == Status::Success;
        self.counts.plans_to_goal += u64::from(reaches_goal);
        self.counts.rescued += u64::from(reaches_goal && ends[0].status != Status::Success);
        let len = plan.actions.len();
        plan.keep = if reaches_goal { len } else { len.min(self.cfg.replan_every as usize) };
        plan
    }

    /// The best of `cfg.shortcuts` shortcuts of `plan` (made from `env`'s state), where one ends
    /// better than it.
    fn shortcut(&mut self, env: &Env, plan: &Plan) -> Option<Plan> {
        let cuts = self.shortcuts_of(env, plan);
        if cuts.is_empty() {
            return None;
        }
        let n = cuts.len();
        let mut sims: Vec<Env> = vec![env.clone(); n];
        let mut actions: Vec<Vec<[f32; SECTIONS]>> = vec![Vec::new(); n];
        let mut before: Vec<Vec<Curvatures>> = vec![Vec::new(); n];
        let mut ends: Vec<Option<RolloutEnd>> = vec![None; n];
        let counts = &mut self.counts;
        let rolled_out = run_until_done(&mut sims, &mut *self.inner, |i, sim, proposed| {
            let t = actions[i].len();
            let a = cuts[i].action_at(t, &plan.actions).unwrap_or_else(|| std::array::from_fn(|k| proposed[k].clamp(-1.0, 1.0)));
            before[i].push(*sim.q());
            actions[i].push(a);
            counts.simulated_steps += 1;
            let status = sim.step(&a).map_or(Status::Collision, |o| o.status);
            if status.done() {
                ends[i] = Some(RolloutEnd { status, steps: sim.steps(), error: sim.error() });
            }
            Ok::<_, std::convert::Infallible>(status.done())
        });
        let Ok(()) = rolled_out;
        let ends: Vec<RolloutEnd> = ends.into_iter().map(|e| e.expect("every rollout ended")).collect();
        let best = (0..n).min_by(|&a, &b| ends[a].rank().partial_cmp(&ends[b].rank()).expect("finite ranks")).expect("one shortcut");
        (ends[best].rank() < plan.end.rank()).then(|| Plan {
            scenario: env.scenario().name.clone(),
            first_step: env.steps(),
            actions: std::mem::take(&mut actions[best]),
            before: std::mem::take(&mut before[best]),
            keep: 0,
            end: ends[best],
        })
    }

    /// Up to `cfg.shortcuts` shortcuts of `plan`, each between two of its configurations where the
    /// straight line takes fewer steps than the plan did, drawn from a stream of the episode and
    /// step (apart from the detours').
    fn shortcuts_of(&self, env: &Env, plan: &Plan) -> Vec<Shortcut> {
        let len = plan.before.len();
        if self.cfg.shortcuts == 0 || len < 3 {
            return Vec::new();
        }
        let robot = &env.config().robot;
        let max_step = robot.kdot_max * robot.dt;
        let stream = (u64::from(env.steps()) << 32) | 0xFFFF_FFFF;
        let mut rng = ChaCha8Rng::seed_from_u64(env.episode().seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut cuts = Vec::with_capacity(self.cfg.shortcuts);
        // A few draws per shortcut wanted: a pair on a straight stretch saves nothing.
        for _ in 0..4 * self.cfg.shortcuts {
            if cuts.len() == self.cfg.shortcuts {
                break;
            }
            let from = rng.random_range(0..len - 1);
            let to = rng.random_range(from + 1..len);
            let (a, b) = (plan.before[from], plan.before[to]);
            let widest = (0..SECTIONS).map(|k| (b[k] - a[k]).abs()).fold(0.0, f64::max);
            let steps = ((widest / max_step).ceil() as usize).max(1);
            if steps < to - from {
                let line = std::array::from_fn(|k| ((b[k] - a[k]) / (steps as f64 * max_step)) as f32);
                cuts.push(Shortcut { from, line, steps, to });
            }
        }
        cuts
    }

    /// Rollout `i`'s perturbation from `env`'s state: none for the policy's own rollout (`i = 0`),
    /// else drawn from a stream of the episode, step and rollout, so a plan is the same whatever
    /// batch it is made in.
    fn detour(&self, env: &Env, i: usize) -> Detour {
        if i == 0 {
            return Detour::NONE;
        }
        let stream = (u64::from(env.steps()) << 32) | i as u64;
        let mut rng = ChaCha8Rng::seed_from_u64(env.episode().seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let leg = |rng: &mut ChaCha8Rng| {
            let offset = std::array::from_fn(|_| rng.random_range(-1.0f32..=1.0) * self.cfg.detour_size);
            (offset, rng.random_range(1..=self.cfg.detour_steps))
        };
        // The first leg is drawn before the leg count, so one-leg detours are those of before legs.
        let mut legs = vec![leg(&mut rng)];
        if self.cfg.detour_legs > 1 {
            let count = rng.random_range(1..=self.cfg.detour_legs);
            legs.extend((1..count).map(|_| leg(&mut rng)));
        }
        // Drawn last, and only where asked for, so searches without it are those of before gains.
        let gain = match self.cfg.detour_gain > 1.0 {
            true => rng.random_range(1.0..=self.cfg.detour_gain),
            false => 1.0,
        };
        // Drawn after the gain, likewise; a waypoint, reachable as goals are (`episode`), takes
        // the place of the legs.
        if self.cfg.waypoint_share > 0.0 && rng.random::<f32>() < self.cfg.waypoint_share {
            let robot = &env.config().robot;
            let q: Curvatures = std::array::from_fn(|_| rng.random_range(robot.k_min..=robot.k_max));
            let point = forward(&q, &robot.section_lengths).point();
            let waypoint = Waypoint { point, steps: rng.random_range(1..=self.cfg.detour_steps) };
            return Detour { legs: Vec::new(), gain, waypoint: Some(waypoint) };
        }
        Detour { legs, gain, waypoint: None }
    }
}

/// How one rollout departs from the policy: each leg's offset added to its action for the leg's
/// steps, the legs one after another from the plan's start, then none; or, with a waypoint, the
/// policy heading for it first; every action of it scaled by its gain.
struct Detour {
    legs: Vec<([f32; SECTIONS], u32)>,
    gain: f32,
    waypoint: Option<Waypoint>,
}

/// A goal a rollout's policy is shown before the real one.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Waypoint {
    point: Point,
    /// Most steps spent heading for it.
    steps: u32,
}

impl Detour {
    /// The policy's own rollout.
    const NONE: Detour = Detour { legs: Vec::new(), gain: 1.0, waypoint: None };

    /// The offset at step `t` of the rollout.
    fn offset_at(&self, mut t: u32) -> [f32; SECTIONS] {
        for &(offset, steps) in &self.legs {
            if t < steps {
                return offset;
            }
            t -= steps;
        }
        [0.0; SECTIONS]
    }
}

/// A plan replayed with its steps `from..to` replaced by `steps` steps of the constant action
/// `line`, the straight way in curvature space between the configurations before each.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Shortcut {
    from: usize,
    line: [f32; SECTIONS],
    steps: usize,
    to: usize,
}

impl Shortcut {
    /// The action at step `t` of the replay of a plan of `actions`; none once the plan's actions
    /// run out (the policy's turn).
    fn action_at(&self, t: usize, actions: &[[f32; SECTIONS]]) -> Option<[f32; SECTIONS]> {
        if t < self.from {
            return Some(actions[t]);
        }
        if t < self.from + self.steps {
            return Some(self.line);
        }
        actions.get(self.to + (t - self.from - self.steps)).copied()
    }
}

impl Controller for Lookahead<'_> {
    fn act_batch(&mut self, envs: &[&Env], _obs: &[f32], actions: &mut [f32]) {
        for (env, out) in envs.iter().zip(actions.chunks_exact_mut(SECTIONS)) {
            out.copy_from_slice(&self.action(env));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CollisionMode, EnvConfig};
    use crate::controller::{BaselineConfig, JacobianBaseline};
    use crate::evaluation::evaluate;
    use crate::scenario::ScenarioRegistry;

    fn hard_body() -> (EnvConfig, crate::scenario::Scenario) {
        let cfg = EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() };
        (cfg, ScenarioRegistry::default().get("hard").unwrap().clone())
    }

    fn small() -> LookaheadConfig {
        LookaheadConfig { rollouts: 8, ..LookaheadConfig::default() }
    }

    /// The detours of the eight rollouts of a plan from `env`'s state under `cfg`.
    fn detours_of(cfg: LookaheadConfig, env: &Env) -> Vec<Detour> {
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        let lookahead = Lookahead::new(&mut inner, cfg).unwrap();
        (0..8).map(|i| lookahead.detour(env, i)).collect()
    }

    type Evaluation = (crate::evaluation::Summary, Vec<crate::evaluation::EpisodeRecord>);

    /// The classical baseline on hard episodes `seeds` with whole-body collision, alone and
    /// planned with `cfg`, and what the look-ahead did.
    fn alone_and_planned(cfg: LookaheadConfig, seeds: std::ops::Range<u64>) -> (Evaluation, Evaluation, LookaheadCounts) {
        let (env, scenario) = hard_body();
        let mut bare = JacobianBaseline::new(BaselineConfig::default());
        let alone = evaluate(&env, &scenario, &mut bare, seeds.clone()).unwrap();
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        let mut lookahead = Lookahead::new(&mut inner, cfg).unwrap();
        let planned = evaluate(&env, &scenario, &mut lookahead, seeds).unwrap();
        (alone, planned, lookahead.counts())
    }

    /// The promise: every episode the controller reaches the goal in, the look-ahead reaches it
    /// in too (its own rollout is among the plan's), in no more steps; and as it ranks
    /// collisions last, it collides less. (With the classical baseline as the rollout policy it
    /// gains no success on these episodes; `cli::the_lookahead_reaches_goals_its_policy_alone_misses`
    /// shows the gain with a trained policy.)
    #[test]
    fn the_lookahead_keeps_every_success_of_its_controller_and_collides_less() {
        let ((bare_summary, bare_records), (summary, records), counts) = alone_and_planned(small(), 0..30);
        assert!(bare_summary.success.count > 0, "{bare_summary:?}");
        for (b, l) in bare_records.iter().zip(&records) {
            if b.status == Status::Success {
                assert_eq!(l.status, Status::Success, "seed {}", b.seed);
                assert!(l.steps <= b.steps, "seed {}: the fewest-steps success is taken", b.seed);
            }
        }
        assert!(
            2 * summary.collision.count <= bare_summary.collision.count + 1,
            "look-ahead {summary:?} against the bare baseline {bare_summary:?}"
        );
        assert!(counts.plans > 30 && counts.plans_to_goal >= bare_summary.success.count as u64, "{counts:?}");
    }

    /// With one rollout a plan is the controller's own continuation, so the look-ahead follows it
    /// step for step: the episodes come out as the controller's alone.
    #[test]
    fn a_lookahead_of_one_rollout_is_its_controller() {
        let ((_, expected), (_, records), counts) = alone_and_planned(LookaheadConfig { rollouts: 1, ..small() }, 0..12);
        assert_eq!(records, expected);
        assert_eq!(counts.rescued, 0);
    }

    /// A plan is a pure function of the episode's state: one episode at a time or all in one
    /// batch, the episodes come out the same.
    #[test]
    fn the_lookahead_plans_the_same_whatever_batch_it_runs_in() {
        let (cfg, scenario) = hard_body();
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        let mut together = Lookahead::new(&mut inner, small()).unwrap();
        let (_, batched) = evaluate(&cfg, &scenario, &mut together, 40..46).unwrap();
        for (seed, expected) in (40..46).zip(&batched) {
            let mut inner = JacobianBaseline::new(BaselineConfig::default());
            let mut alone = Lookahead::new(&mut inner, small()).unwrap();
            let (_, one) = evaluate(&cfg, &scenario, &mut alone, seed..seed + 1).unwrap();
            assert_eq!(&one[0], expected, "seed {seed}");
        }
    }

    /// A detour's legs follow one another, then the policy acts alone.
    #[test]
    fn a_detour_offsets_by_each_leg_in_turn() {
        let detour = Detour { legs: vec![([0.5; SECTIONS], 2), ([-0.25; SECTIONS], 3)], gain: 1.0, waypoint: None };
        let offsets: Vec<f32> = (0..7).map(|t| detour.offset_at(t)[0]).collect();
        assert_eq!(offsets, [0.5, 0.5, -0.25, -0.25, -0.25, 0.0, 0.0]);
        assert_eq!(Detour::NONE.offset_at(0), [0.0; SECTIONS]);
    }

    /// More legs add turns to the detours without moving their first legs, so a search of one
    /// leg is the one it was before legs; the policy's own rollout stays unperturbed.
    #[test]
    fn more_legs_keep_each_detour_first_leg() {
        let (cfg, scenario) = hard_body();
        let env = Env::new(cfg, scenario, 7).unwrap();
        let one = detours_of(LookaheadConfig { detour_legs: 1, ..small() }, &env);
        let three = detours_of(LookaheadConfig { detour_legs: 3, ..small() }, &env);
        assert!(one[0].legs.is_empty() && three[0].legs.is_empty());
        for (a, b) in one.iter().zip(&three).skip(1) {
            assert_eq!(a.legs.len(), 1);
            assert_eq!(a.legs[0], b.legs[0]);
            assert!((1..=3).contains(&b.legs.len()));
        }
        assert!(three.iter().any(|d| d.legs.len() > 1), "some detour of eight turns");
    }

    /// A gain scales a perturbed rollout's actions and leaves its legs as they were drawn without
    /// one; the policy's own rollout keeps gain 1.
    #[test]
    fn a_gain_leaves_each_detours_legs_as_drawn_without_one() {
        let (cfg, scenario) = hard_body();
        let env = Env::new(cfg, scenario, 7).unwrap();
        let plain = detours_of(LookaheadConfig { detour_gain: 1.0, ..small() }, &env);
        let gained = detours_of(LookaheadConfig { detour_gain: 4.0, ..small() }, &env);
        assert!(plain.iter().all(|d| d.gain == 1.0));
        assert_eq!(gained[0].gain, 1.0);
        for (a, b) in plain.iter().zip(&gained) {
            assert_eq!(a.legs, b.legs);
            assert!((1.0..=4.0).contains(&b.gain), "{}", b.gain);
        }
        assert!(gained.iter().any(|d| d.gain > 2.0), "some rollout of eight speeds up");
    }

    /// A waypoint takes the place of a detour's legs and leaves its gain, and the detours
    /// without one, as they were drawn without waypoints; each waypoint is a reachable point.
    #[test]
    fn a_waypoint_replaces_a_detours_legs_and_leaves_the_rest_as_drawn() {
        let (cfg, scenario) = hard_body();
        let env = Env::new(cfg, scenario, 7).unwrap();
        let plain = detours_of(small(), &env);
        let some = detours_of(LookaheadConfig { waypoint_share: 0.5, ..small() }, &env);
        let all = detours_of(LookaheadConfig { waypoint_share: 1.0, ..small() }, &env);
        assert!(plain.iter().all(|d| d.waypoint.is_none()));
        assert!(some[0].waypoint.is_none() && all[0].waypoint.is_none(), "the policy's own rollout stays as it is");
        let length: f64 = env.config().robot.section_lengths.iter().sum();
        for (p, (s, a)) in plain.iter().zip(some.iter().zip(&all)).skip(1) {
            let w = a.waypoint.expect("a share of 1 gives every perturbed rollout a waypoint");
            assert!(a.legs.is_empty() && a.gain == p.gain);
            assert!(distance(&w.point, &[0.0, 0.0]) <= length && (1..=small().detour_steps).contains(&w.steps), "{w:?}");
            match s.waypoint {
                Some(_) => assert!(s.legs.is_empty()),
                None => assert_eq!(s.legs, p.legs),
            }
            assert_eq!(s.gain, p.gain);
        }
        assert!(
            some.iter().any(|d| d.waypoint.is_some()) && some.iter().skip(1).any(|d| d.waypoint.is_none()),
            "a share of one half mixes"
        );
    }

    /// Records, per step, how many of the rollouts it acts for were shown another goal than their
    /// env's own.
    struct GoalWatcher {
        inner: JacobianBaseline,
        shown_another_goal: Vec<usize>,
    }

    impl Controller for GoalWatcher {
        fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]) {
            let dim = obs.len() / envs.len();
            let other = envs.iter().zip(obs.chunks_exact(dim)).filter(|(e, o)| e.observation() != *o).count();
            self.shown_another_goal.push(other);
            self.inner.act_batch(envs, obs, actions);
        }
    }

    /// A waypoint rollout's policy is shown the waypoint from the plan's start, for at most the
    /// waypoint's steps, then the real goal for good; the policy's own rollout sees only that.
    #[test]
    fn a_waypoint_rollout_heads_for_its_waypoint_then_the_goal() {
        let (cfg, scenario) = hard_body();
        let env = Env::new(cfg, scenario, 7).unwrap();
        let mut watcher = GoalWatcher { inner: JacobianBaseline::new(BaselineConfig::default()), shown_another_goal: Vec::new() };
        let mut lookahead = Lookahead::new(&mut watcher, LookaheadConfig { rollouts: 2, waypoint_share: 1.0, ..small() }).unwrap();
        let w = lookahead.detour(&env, 1).waypoint.unwrap();
        lookahead.plan(&env, None);
        let shown = std::mem::take(&mut watcher.shown_another_goal);
        assert_eq!(shown[0], 1, "{shown:?}");
        let heading = shown.iter().take_while(|&&n| n == 1).count();
        assert!(heading <= w.steps as usize && shown[heading..].iter().all(|&n| n == 0), "{w:?}: {shown:?}");
    }

    /// A shortcut replays the plan up to its start, takes its line, then the plan's actions from
    /// its end, then leaves the policy to act.
    #[test]
    fn a_shortcut_replays_the_plan_round_its_line() {
        let actions: Vec<[f32; SECTIONS]> = (0..6).map(|t| [t as f32 / 10.0; SECTIONS]).collect();
        let cut = Shortcut { from: 1, line: [0.9; SECTIONS], steps: 2, to: 4 };
        let taken: Vec<Option<f32>> = (0..6).map(|t| cut.action_at(t, &actions).map(|a| a[0])).collect();
        assert_eq!(taken, [Some(0.0), Some(0.9), Some(0.9), Some(0.4), Some(0.5), None]);
    }

    /// A plan that wanders out and back before it heads in: its shortcuts cut the loop, each
    /// saving steps, and the best of them reaches the goal sooner by most of the loop's length.
    #[test]
    fn a_shortcut_cuts_a_loop_out_of_a_plan() {
        let (cfg, scenario) = hard_body();
        let mut baseline = JacobianBaseline::new(BaselineConfig::default());
        let (_, records) = evaluate(&cfg, &scenario, &mut baseline, 0..30).unwrap();
        let seed = records.iter().find(|r| r.status == Status::Success && r.steps < 400).expect("a baseline success").seed;
        let env = Env::new(cfg, scenario, seed).unwrap();
        // Twenty steps out along the first curvature and twenty back, then the baseline.
        let (mut sim, mut actions, mut before) = (env.clone(), Vec::new(), Vec::new());
        let out_and_back = (0..40).map(|t| if t < 20 { [0.5, 0.0, 0.0] } else { [-0.5, 0.0, 0.0] });
        for a in out_and_back {
            before.push(*sim.q());
            actions.push(a);
            assert!(!sim.step(&a).unwrap().status.done());
        }
        while !sim.status().done() {
            let a = baseline.act(&sim);
            before.push(*sim.q());
            actions.push(a);
            sim.step(&a).unwrap();
        }
        assert_eq!(sim.status(), Status::Success, "the loop leaves the baseline's way in as it was");
        let end = RolloutEnd { status: sim.status(), steps: sim.steps(), error: sim.error() };
        let plan = Plan { scenario: env.scenario().name.clone(), first_step: 0, actions, before, keep: 0, end };
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        let mut lookahead = Lookahead::new(&mut inner, LookaheadConfig { shortcuts: 32, ..small() }).unwrap();
        let cuts = lookahead.shortcuts_of(&env, &plan);
        assert_eq!(cuts.len(), 32);
        assert!(cuts.iter().all(|c| c.steps < c.to - c.from && c.line.iter().all(|a| a.abs() <= 1.0)), "{cuts:?}");
        let shorter = lookahead.shortcut(&env, &plan).expect("a shortcut that ends better");
        assert_eq!(shorter.end.status, Status::Success);
        assert!(shorter.end.steps + 25 <= end.steps, "{} steps against {}", shorter.end.steps, end.steps);
        assert_eq!(shorter.actions.len(), shorter.end.steps as usize);
    }

    /// The rest of a plan is a plan from where its kept steps end, and only from there.
    #[test]
    fn a_plans_remainder_starts_where_its_kept_steps_end() {
        let (cfg, scenario) = hard_body();
        let mut env = Env::new(cfg, scenario, 3).unwrap();
        let end = RolloutEnd { status: Status::Truncated, steps: 500, error: 0.1 };
        let (mut actions, mut before) = (Vec::new(), Vec::new());
        let mut sim = env.clone();
        for t in 0..6 {
            let a = [0.1 * t as f32, -0.2, 0.3];
            before.push(*sim.q());
            actions.push(a);
            sim.step(&a).unwrap();
        }
        let name = env.scenario().name.clone();
        let plan = || Plan { scenario: name.clone(), first_step: 0, actions: actions.clone(), before: before.clone(), keep: 4, end };
        assert!(plan().remainder(&env).is_none(), "at the plan's start, its kept steps are still to take");
        for a in &actions[..4] {
            env.step(a).unwrap();
        }
        let rest = plan().remainder(&env).expect("on the plan after its kept steps");
        assert_eq!((rest.first_step, &rest.actions[..], &rest.before[..]), (4, &actions[4..], &before[4..]));
        let mut off = env.clone();
        off.step(&[1.0, 1.0, 1.0]).unwrap();
        let mut late = env.clone();
        late.step(&actions[4]).unwrap();
        assert!(Plan { keep: 5, ..plan() }.remainder(&off).is_none(), "off the plan");
        assert!(plan().remainder(&late).is_none(), "past the kept steps");
    }

    /// With the incumbent kept, no episode ends worse than its first plan's chosen rollout
    /// (ranked as plans are): each plan is the best of the new rollouts and the rest of the last.
    #[test]
    fn with_the_incumbent_an_episode_never_ends_worse_than_its_first_plan() {
        let (cfg, scenario) = hard_body();
        // Planning from scratch ends worse on seeds 12 and 14: a collision 93 steps before the
        // first plan's, and a collision after a first plan that did not collide.
        for seed in 10..16 {
            let env = Env::new(cfg.clone(), scenario.clone(), seed).unwrap();
            let mut inner = JacobianBaseline::new(BaselineConfig::default());
            let mut lookahead = Lookahead::new(&mut inner, LookaheadConfig { detour_gain: 4.0, ..small() }).unwrap();
            let first = lookahead.plan(&env, None).end;
            let (_, records) = evaluate(&cfg, &scenario, &mut lookahead, seed..seed + 1).unwrap();
            let r = &records[0];
            let ended = RolloutEnd { status: r.status, steps: r.steps, error: r.final_error };
            assert!(ended.rank() <= first.rank(), "seed {seed}: ended {ended:?}, first plan {first:?}");
        }
    }

    #[test]
    fn a_search_that_cannot_run_is_refused() {
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        for (cfg, word) in [
            (LookaheadConfig { rollouts: 0, ..small() }, "rollouts"),
            (LookaheadConfig { detour_size: f32::NAN, ..small() }, "detour size"),
            (LookaheadConfig { detour_size: -0.5, ..small() }, "detour size"),
            (LookaheadConfig { replan_every: 0, ..small() }, "replan"),
            (LookaheadConfig { detour_steps: 0, ..small() }, "detour steps"),
            (LookaheadConfig { detour_legs: 0, ..small() }, "legs"),
            (LookaheadConfig { detour_legs: 17, ..small() }, "legs"),
            (LookaheadConfig { detour_gain: 0.5, ..small() }, "gain"),
            (LookaheadConfig { detour_gain: f32::INFINITY, ..small() }, "gain"),
            (LookaheadConfig { shortcuts: 5000, ..small() }, "shortcuts"),
            (LookaheadConfig { waypoint_share: 1.5, ..small() }, "waypoint share"),
            (LookaheadConfig { waypoint_share: f32::NAN, ..small() }, "waypoint share"),
        ] {
            let err = Lookahead::new(&mut inner, cfg).err().unwrap_or_default();
            assert!(err.contains(word), "{cfg:?}: {err}");
        }
    }
}
