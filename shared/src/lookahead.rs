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
//!
//! [`Lookahead::over`] searches several controllers' rollouts at once, and
//! [`Lookahead::best_of_each`] runs one whole episode of each of several controllers (look-aheads
//! of students trained alike, `crl eval --lookahead-each`) and follows the best.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::controller::{run_until_done, Controller};
use crate::env::{Env, Status};
use crate::kinematics::{Curvatures, SECTIONS};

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
        Self { rollouts: 32, detour_size: 1.0, detour_steps: 300, detour_legs: 3, detour_gain: 4.0, replan_every: 25, keep_incumbent: true }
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
    /// Of those, plans where no member's own rollout did, a perturbed one did.
    pub rescued: u64,
    /// Env steps simulated by the rollouts.
    pub simulated_steps: u64,
    /// Plans that kept the rest of the plan before, no new rollout ending better.
    pub incumbent_kept: u64,
}

impl std::ops::Add for LookaheadCounts {
    type Output = Self;

    /// The counts of two look-aheads together.
    fn add(self, o: Self) -> Self {
        Self {
            plans: self.plans + o.plans,
            plans_to_goal: self.plans_to_goal + o.plans_to_goal,
            rescued: self.rescued + o.rescued,
            simulated_steps: self.simulated_steps + o.simulated_steps,
            incumbent_kept: self.incumbent_kept + o.incumbent_kept,
        }
    }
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

/// A controller that plans with rollouts of one controller, or of each of several, before each
/// stretch it acts.
pub struct Lookahead<'a> {
    /// The controllers rolled out, each with `cfg.rollouts` of its own (its own unperturbed first).
    members: Vec<&'a mut dyn Controller>,
    cfg: LookaheadConfig,
    /// The plan each running episode follows, by episode seed (the plan checks the scenario).
    plans: HashMap<u64, Plan>,
    counts: LookaheadCounts,
}

impl<'a> Lookahead<'a> {
    /// `inner` guided by a search of `cfg`.
    pub fn new(inner: &'a mut dyn Controller, cfg: LookaheadConfig) -> Result<Self, String> {
        Self::over(vec![inner], cfg)
    }

    /// A search of `cfg` over each of `members` (one or more): every plan rolls each out, itself
    /// and `cfg.rollouts - 1` perturbed versions of it, and keeps the best of them all.
    pub fn over(members: Vec<&'a mut dyn Controller>, cfg: LookaheadConfig) -> Result<Self, String> {
        cfg.check()?;
        if members.is_empty() {
            return Err("a look-ahead needs at least one controller to roll out".into());
        }
        Ok(Self { members, cfg, plans: HashMap::new(), counts: LookaheadCounts::default() })
    }

    /// One episode of each of `members` (one or more) on a copy of the env from its start, and
    /// the episode follows the best: never worse than any of them alone. Over look-aheads of
    /// policies trained alike (`crl eval --lookahead-each`), whose failures differ, it reaches
    /// the goal wherever one of them does.
    pub fn best_of_each(members: Vec<&'a mut dyn Controller>) -> Result<Self, String> {
        let whole_episodes = LookaheadConfig { rollouts: 1, replan_every: u32::MAX, ..LookaheadConfig::default() };
        Self::over(members, whole_episodes)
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
        let per_member = self.cfg.rollouts;
        let n = per_member * self.members.len();
        let detours: Vec<Detour> = (0..n).map(|i| self.detour(env, i)).collect();
        let mut sims: Vec<Env> = vec![env.clone(); n];
        let mut actions: Vec<Vec<[f32; SECTIONS]>> = vec![Vec::new(); n];
        let mut before: Vec<Vec<Curvatures>> = vec![Vec::new(); n];
        let mut ends: Vec<Option<RolloutEnd>> = vec![None; n];
        let counts = &mut self.counts;
        // Member `m` rolls out rollouts `m * per_member..`, in one batch through it.
        let spans = sims.chunks_mut(per_member).zip(actions.chunks_mut(per_member)).zip(before.chunks_mut(per_member));
        let spans = spans.zip(ends.chunks_mut(per_member)).zip(detours.chunks(per_member));
        for (member, ((((sims, actions), before), ends), detours)) in self.members.iter_mut().zip(spans) {
            let rolled_out = run_until_done(sims, &mut **member, |i, sim, proposed| {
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
        }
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
        self.counts.plans += 1;
        let reaches_goal = plan.end.status == Status::Success;
        self.counts.plans_to_goal += u64::from(reaches_goal);
        let own_reach_goal = ends.iter().step_by(per_member).any(|e| e.status == Status::Success);
        self.counts.rescued += u64::from(reaches_goal && !own_reach_goal);
        let len = plan.actions.len();
        plan.keep = if reaches_goal { len } else { len.min(self.cfg.replan_every as usize) };
        plan
    }

    /// Rollout `i`'s perturbation from `env`'s state: none for a member's own rollout (the first
    /// of its `cfg.rollouts`), else drawn from a stream of the episode, step and rollout, so a plan
    /// is the same whatever batch it is made in.
    fn detour(&self, env: &Env, i: usize) -> Detour {
        if i.is_multiple_of(self.cfg.rollouts) {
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
        Detour { legs, gain }
    }
}

/// How one rollout departs from the policy: each leg's offset added to its action for the leg's
/// steps, the legs one after another from the plan's start, then none; every action of it scaled
/// by its gain.
struct Detour {
    legs: Vec<([f32; SECTIONS], u32)>,
    gain: f32,
}

impl Detour {
    /// The policy's own rollout.
    const NONE: Detour = Detour { legs: Vec::new(), gain: 1.0 };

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
        let detour = Detour { legs: vec![([0.5; SECTIONS], 2), ([-0.25; SECTIONS], 3)], gain: 1.0 };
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

    /// The best of each ends every episode as the best-ranked of its members' episodes alone
    /// (the first on a tie), record for record.
    #[test]
    fn the_best_of_each_ends_every_episode_as_its_best_member_would() {
        let (cfg, scenario) = hard_body();
        let configs = [BaselineConfig::default(), BaselineConfig { swirl: -1.0, ..BaselineConfig::default() }];
        let alone: Vec<Vec<_>> =
            configs.iter().map(|c| evaluate(&cfg, &scenario, &mut JacobianBaseline::new(c.clone()), 0..24).unwrap().1).collect();
        let mut members: Vec<JacobianBaseline> = configs.iter().cloned().map(JacobianBaseline::new).collect();
        let mut best = Lookahead::best_of_each(members.iter_mut().map(|m| m as &mut dyn Controller).collect()).unwrap();
        let (_, records) = evaluate(&cfg, &scenario, &mut best, 0..24).unwrap();
        let end = |r: &crate::evaluation::EpisodeRecord| RolloutEnd { status: r.status, steps: r.steps, error: r.final_error }.rank();
        let mut second_better = 0;
        for ((a, b), r) in alone[0].iter().zip(&alone[1]).zip(&records) {
            let expected = if end(b) < end(a) { b } else { a };
            second_better += usize::from(end(b) < end(a));
            assert_eq!(r, expected, "seed {}", a.seed);
        }
        assert!(second_better > 0 && second_better < records.len(), "each member is best somewhere: {second_better}");
        assert!(Lookahead::best_of_each(Vec::new()).is_err(), "no members");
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
        ] {
            let err = Lookahead::new(&mut inner, cfg).err().unwrap_or_default();
            assert!(err.contains(word), "{cfg:?}: {err}");
        }
    }
}
