//! A one-step safety shield round any controller (shielding in the sense of Alshiekh et al.,
//! "Safe reinforcement learning via shielding", 2018). Where the action a controller proposes
//! would bring the robot within a margin of colliding on the next step, the shield replaces it
//! with a nearby action whose next step keeps the margin: the proposal slid onto the boundary of
//! the safe actions, or else the nearest safe one of a fixed candidate set. Elsewhere it passes
//! the action through unchanged.
//!
//! The shield reads the env's state (the curvatures and the obstacles), which a deployed
//! controller has too, and previews each candidate by stepping a copy of the env, so the check is
//! the env's own collision rule, body or tip, moving obstacles included. It is an inference-time
//! addition: a shielded policy is reported as such, beside the policy alone.

use crate::controller::Controller;
use crate::env::{Env, Status};
use crate::kinematics::SECTIONS;
use crate::oracle::MOVES;

/// What the shield did over the steps it saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ShieldCounts {
    /// Actions it checked.
    pub steps: u64,
    /// Actions it replaced with a safer one.
    pub replaced: u64,
    /// Steps where no candidate kept the margin; it took the one with the most clearance.
    pub none_safe: u64,
}

/// A controller with a one-step shield in front of it.
pub struct Shield<'a> {
    inner: &'a mut dyn Controller,
    /// Clearance in metres, beyond the collision distance, that the next step must keep.
    margin: f64,
    counts: ShieldCounts,
}

impl<'a> Shield<'a> {
    /// Shields `inner`, keeping `margin` metres (0 or more, finite) beyond the collision distance.
    pub fn new(inner: &'a mut dyn Controller, margin: f64) -> Result<Self, String> {
        check_margin(margin)?;
        Ok(Self { inner, margin, counts: ShieldCounts::default() })
    }

    /// What it has done so far.
    pub fn counts(&self) -> ShieldCounts {
        self.counts
    }

    /// The action to take in `env` instead of `proposed`, counted.
    pub fn shielded_action(&mut self, env: &Env, proposed: [f32; SECTIONS]) -> [f32; SECTIONS] {
        let (action, verdict) = shield_action(env, proposed, self.margin);
        self.counts.steps += 1;
        self.counts.replaced += u64::from(verdict != Verdict::Kept);
        self.counts.none_safe += u64::from(verdict == Verdict::NoneSafe);
        action
    }
}

/// A shield margin is a finite number of metres, 0 or more.
pub fn check_margin(margin: f64) -> Result<(), String> {
    match margin.is_finite() && margin >= 0.0 {
        true => Ok(()),
        false => Err(format!("the shield margin must be 0 or more metres, got {margin}")),
    }
}

/// What [`shield_action`] did with a proposal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It kept the margin, and passed unchanged.
    Kept,
    /// It was replaced by a nearby action that keeps the margin.
    Replaced,
    /// No candidate kept the margin; the one with the most clearance replaced it.
    NoneSafe,
}

/// The action to take in `env` instead of `proposed`, keeping `margin` metres beyond the
/// collision distance on the next step: the proposal itself where it does; else the proposal
/// projected onto the margin's boundary; else the candidate nearest the proposal that keeps it.
pub fn shield_action(env: &Env, proposed: [f32; SECTIONS], margin: f64) -> ([f32; SECTIONS], Verdict) {
    if step_slack(env, &proposed).is_some_and(|s| s >= margin) {
        return (proposed, Verdict::Kept);
    }
    if let Some(projected) = project(env, proposed, margin) {
        return (projected, Verdict::Replaced);
    }
    let mut candidates = candidates(proposed);
    candidates.sort_by(|a, b| action_distance(a, &proposed).total_cmp(&action_distance(b, &proposed)));
    let mut best: Option<([f32; SECTIONS], f64)> = None;
    for c in candidates {
        let Some(slack) = step_slack(env, &c) else { continue };
        if slack >= margin {
            return (c, Verdict::Replaced);
        }
        if best.is_none_or(|(_, b)| slack > b) {
            best = Some((c, slack));
        }
    }
    // Every candidate comes within the margin only where the obstacles move into the robot;
    // then the one that keeps most clearance.
    (best.map_or(proposed, |(c, _)| c), Verdict::NoneSafe)
}

impl Controller for Shield<'_> {
    fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]) {
        self.inner.act_batch(envs, obs, actions);
        for (env, out) in envs.iter().zip(actions.chunks_exact_mut(SECTIONS)) {
            let proposed: [f32; SECTIONS] = std::array::from_fn(|i| out[i]);
            out.copy_from_slice(&self.shielded_action(env, proposed));
        }
    }
}

/// How far beyond the collision distance the robot is after one step of `action` from `env`'s
/// state, metres (negative for a collision, by how far); infinite after a success (the episode
/// is over, safely), and `None` for an action the env refuses.
fn step_slack(env: &Env, action: &[f32; SECTIONS]) -> Option<f64> {
    let mut next = env.clone();
    let outcome = next.step(action).ok()?;
    let collision_clearance = next.config().d_col() - next.config().r_obs;
    match outcome.status {
        Status::Success => Some(f64::INFINITY),
        _ => Some(next.clearance() - collision_clearance),
    }
}

/// Newton steps of [`project`].
const PROJECTION_STEPS: usize = 6;
/// Finite-difference step of the slack's gradient, in action units.
const GRADIENT_STEP: f32 = 0.02;

/// The proposal moved onto the boundary of the safe actions, by Newton steps along the slack's
/// gradient: the least change of action, so the robot slides along the obstacle rather than
/// stopping in front of it. `None` where the slack is flat or the steps do not get there.
fn project(env: &Env, proposed: [f32; SECTIONS], margin: f64) -> Option<[f32; SECTIONS]> {
    // Aim a little inside the boundary, so rounding leaves the result safe.
    let target = margin + 1e-5;
    let mut a = proposed;
    for _ in 0..PROJECTION_STEPS {
        let slack = step_slack(env, &a)?;
        if slack >= margin {
            return Some(a);
        }
        let mut gradient = [0.0f64; SECTIONS];
        for (i, g) in gradient.iter_mut().enumerate() {
            let (mut up, mut down) = (a, a);
            up[i] = (up[i] + GRADIENT_STEP).min(1.0);
            down[i] = (down[i] - GRADIENT_STEP).max(-1.0);
            let (slack_up, slack_down) = (step_slack(env, &up)?, step_slack(env, &down)?);
            // A nudge that already keeps the margin (a success among them) is as near as any.
            for (nudged, s) in [(up, slack_up), (down, slack_down)] {
                if s >= margin {
                    return Some(nudged);
                }
            }
            *g = (slack_up - slack_down) / (up[i] - down[i]) as f64;
        }
        let norm2: f64 = gradient.iter().map(|g| g * g).sum();
        if norm2.is_nan() || norm2 <= 1e-12 {
            return None;
        }
        let t = (target - slack) / norm2;
        a = std::array::from_fn(|i| (a[i] as f64 + t * gradient[i]).clamp(-1.0, 1.0) as f32);
    }
    step_slack(env, &a).is_some_and(|s| s >= margin).then_some(a)
}

/// The actions the shield considers: the proposal scaled down toward a standstill, and each of
/// the 26 lattice directions at three lengths. A standstill is always among them, and with still
/// obstacles it keeps the clearance the robot has now.
fn candidates(proposed: [f32; SECTIONS]) -> Vec<[f32; SECTIONS]> {
    let mut out: Vec<[f32; SECTIONS]> = [0.75f32, 0.5, 0.25, 0.0].iter().map(|&s| proposed.map(|v| v * s)).collect();
    for scale in [1.0f32, 0.5, 0.25] {
        out.extend(MOVES.iter().map(|m| m.map(|v| v as f32 * scale)));
    }
    out
}

fn action_distance(a: &[f32; SECTIONS], b: &[f32; SECTIONS]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{CollisionMode, EnvConfig};
    use crate::controller::{BaselineConfig, JacobianBaseline};
    use crate::evaluation::evaluate;
    use crate::scenario::ScenarioRegistry;

    /// Drives straight at full rate, whatever the state: on most obstacle episodes it collides.
    struct FullAhead([f32; SECTIONS]);
    impl Controller for FullAhead {
        fn act_batch(&mut self, _envs: &[&Env], _obs: &[f32], actions: &mut [f32]) {
            for out in actions.chunks_exact_mut(SECTIONS) {
                out.copy_from_slice(&self.0);
            }
        }
    }

    fn body_config() -> EnvConfig {
        EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() }
    }

    /// The shield's promise: with still obstacles, a shielded controller never collides, while the
    /// same controller bare does.
    #[test]
    fn a_shielded_controller_never_collides_among_still_obstacles() {
        let cfg = body_config();
        let scenario = ScenarioRegistry::default().get("hard").unwrap().clone();
        let action = [1.0, -1.0, 1.0];
        let (bare, _) = evaluate(&cfg, &scenario, &mut FullAhead(action), 0..40).unwrap();
        assert!(bare.collision.count >= 8, "the bare controller should collide often: {bare:?}");
        let mut inner = FullAhead(action);
        let mut shield = Shield::new(&mut inner, 0.001).unwrap();
        let (shielded, _) = evaluate(&cfg, &scenario, &mut shield, 0..40).unwrap();
        assert_eq!(shielded.collision.count, 0, "{shielded:?}");
        let counts = shield.counts();
        assert!(counts.replaced > 0 && counts.replaced < counts.steps, "{counts:?}");
        assert_eq!(counts.none_safe, 0, "a standstill is always safe among still obstacles");
    }

    /// Where no step would collide, the shield (margin 0) changes nothing: every episode the bare
    /// baseline finishes without a collision comes out the same shielded, and those it ends in a
    /// collision do not.
    #[test]
    fn the_shield_leaves_episodes_without_a_collision_as_they_were() {
        let cfg = body_config();
        let scenario = ScenarioRegistry::default().get("medium").unwrap().clone();
        let mut baseline = JacobianBaseline::new(BaselineConfig::default());
        let (bare_summary, bare) = evaluate(&cfg, &scenario, &mut baseline, 0..40).unwrap();
        let mut inner = JacobianBaseline::new(BaselineConfig::default());
        let mut shield = Shield::new(&mut inner, 0.0).unwrap();
        let (_, shielded) = evaluate(&cfg, &scenario, &mut shield, 0..40).unwrap();
        assert!(bare_summary.collision.count > 0 && bare_summary.collision.count < 40, "{bare_summary:?}");
        for (b, s) in bare.iter().zip(&shielded) {
            match b.status {
                Status::Collision => assert_ne!(s.status, Status::Collision, "seed {}", b.seed),
                _ => assert_eq!(b, s, "seed {}", b.seed),
            }
        }
    }

    #[test]
    fn a_negative_or_nan_margin_is_refused() {
        let mut inner = FullAhead([0.0; SECTIONS]);
        assert!(Shield::new(&mut inner, -0.001).is_err());
        assert!(Shield::new(&mut inner, f64::NAN).err().is_some_and(|e| e.contains("margin")));
    }
}
