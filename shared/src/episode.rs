//! Episode generation: from a seed, a start configuration, a reachable goal and the scenario's
//! obstacles, by rejection sampling that never emits an episode breaking a rule
//! (`environment.md` section 3).
//!
//! Order of draws, all from one ChaCha8 stream seeded by the episode seed:
//! 1. start `q0 ~ U[k_min, k_max]^3`; for fixed layouts redraw while a fixed centre is within the
//!    placement distance of the start tip (or, with body collision, of any start backbone point);
//! 2. goal `qg ~ U^3`, `g = FK(qg)`; redraw while `|tip0 - g| < min_goal_distance` (and, for fixed
//!    layouts, while a fixed centre is within the placement distance of `g`);
//! 3. each obstacle in turn, redrawn up to `obstacle_tries` times until it keeps the placement
//!    distance from the start tip and goal (and from the start backbone in body mode) and, near the
//!    goal, `min_separation_radii * r_obs` from the earlier ones. An obstacle that exhausts its
//!    tries redraws the goal; `goal_tries` goals exhaust the start; `start_tries` starts give
//!    [`EnvError::GenerationFailed`].
//!
//! A scenario with `motion` then draws each obstacle's velocity (speed, then direction) from a
//! second ChaCha8 stream of the same seed (stream 1), so its start, goal and obstacles are
//! exactly those of the same scenario without motion.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{CollisionMode, EnvConfig};
use crate::error::EnvError;
use crate::geometry::{distance, Point};
use crate::kinematics::{backbone, forward, Curvatures};
use crate::scenario::{Motion, Placement, Scenario};

/// Everything that defines one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// The seed it was generated from.
    pub seed: u64,
    /// Start curvatures in 1/m.
    pub q0: Curvatures,
    /// Start tip `[x, y]` in metres.
    pub start: Point,
    /// Goal curvatures the goal point was made from (proof of reachability).
    pub goal_q: Curvatures,
    /// Goal point `[x, y]` in metres.
    pub goal: Point,
    /// Obstacle centres `[x, y]` in metres, at the start.
    pub obstacles: Vec<Point>,
    /// Obstacle velocities `[vx, vy]` in m/s at the start, one per obstacle; empty when they do
    /// not move.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub velocities: Vec<Point>,
}

/// Draws `U[lo, hi]` (and `lo` when the range is empty, which `Rng::random_range` would refuse).
fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn random_q(rng: &mut ChaCha8Rng, cfg: &EnvConfig) -> Curvatures {
    let (lo, hi) = (cfg.robot.k_min, cfg.robot.k_max);
    [uniform(rng, lo, hi), uniform(rng, lo, hi), uniform(rng, lo, hi)]
}

/// Generates the episode of `seed` in `scenario`.
pub fn generate(scenario: &Scenario, cfg: &EnvConfig, seed: u64) -> Result<Episode, EnvError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let lengths = &cfg.robot.section_lengths;
    let keep = cfg.placement_distance();
    let clear_of = |c: &Point, pts: &[Point]| pts.iter().all(|p| distance(c, p) >= keep);
    let fixed: &[Point] = match &scenario.placement {
        Placement::Fixed { centres } => centres,
        _ => &[],
    };
    for _ in 0..cfg.generation.start_tries {
        let q0 = random_q(&mut rng, cfg);
        let start = forward(&q0, lengths).point();
        // Points every obstacle must keep clear of at the start: the tip, or the whole body.
        let start_points = match cfg.collision {
            CollisionMode::Tip => vec![start],
            CollisionMode::Body => backbone(&q0, lengths, cfg.body_points_per_section),
        };
        if !fixed.iter().all(|c| clear_of(c, &start_points)) {
            continue;
        }
        for _ in 0..cfg.generation.goal_tries {
            let goal_q = random_q(&mut rng, cfg);
            let goal = forward(&goal_q, lengths).point();
            if distance(&start, &goal) < cfg.generation.min_goal_distance || !fixed.iter().all(|c| distance(c, &goal) >= keep) {
                continue;
            }
            let admissible = |c: &Point| clear_of(c, &start_points) && distance(c, &goal) >= keep;
            if let Some(obstacles) = place_obstacles(&scenario.placement, cfg, &mut rng, start, goal, admissible) {
                let velocities = scenario.motion.as_ref().map(|m| draw_velocities(m, seed, obstacles.len())).unwrap_or_default();
                return Ok(Episode { seed, q0, start, goal_q, goal, obstacles, velocities });
            }
        }
    }
    Err(EnvError::GenerationFailed { scenario: scenario.name.clone(), seed, starts: cfg.generation.start_tries })
}

/// Each obstacle's velocity: a speed from `motion.speed`, then a uniform direction.
fn draw_velocities(motion: &Motion, seed: u64, n: usize) -> Vec<Point> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1);
    (0..n)
        .map(|_| {
            let speed = uniform(&mut rng, motion.speed[0], motion.speed[1]);
            let a = uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI);
            [speed * a.cos(), speed * a.sin()]
        })
        .collect()
}

/// Places every obstacle of the rule, or `None` when one exhausts its tries.
fn place_obstacles(
    placement: &Placement,
    cfg: &EnvConfig,
    rng: &mut ChaCha8Rng,
    start: Point,
    goal: Point,
    admissible: impl Fn(&Point) -> bool,
) -> Option<Vec<Point>> {
    let tries = cfg.generation.obstacle_tries;
    match placement {
        Placement::Fixed { centres } => Some(centres.clone()),
        Placement::NearPath { slots } => {
            let d = [goal[0] - start[0], goal[1] - start[1]];
            let len = d[0].hypot(d[1]);
            let n = [-d[1] / len, d[0] / len];
            let mut out = Vec::with_capacity(slots.len());
            for slot in slots {
                let c = (0..tries).map(|_| {
                    let u = uniform(rng, slot.u[0], slot.u[1]);
                    let v = uniform(rng, slot.v[0], slot.v[1]);
                    [start[0] + u * d[0] + v * n[0], start[1] + u * d[1] + v * n[1]]
                });
                out.push(c.into_iter().find(&admissible)?);
            }
            Some(out)
        }
        Placement::NearGoal { count, rho, first_within_deg, min_separation_radii } => {
            let min_sep = min_separation_radii * cfg.r_obs;
            // Angle, clockwise from +y, of the direction from the goal to the start.
            let toward_start = (start[0] - goal[0]).atan2(start[1] - goal[1]);
            let half = first_within_deg.to_radians();
            let mut out: Vec<Point> = Vec::with_capacity(*count);
            for i in 0..*count {
                let c = (0..tries).map(|_| {
                    let a = if i == 0 {
                        toward_start + uniform(rng, -half, half)
                    } else {
                        uniform(rng, -std::f64::consts::PI, std::f64::consts::PI)
                    };
                    let r = uniform(rng, rho[0], rho[1]);
                    [goal[0] + r * a.sin(), goal[1] + r * a.cos()]
                });
                let found = c.into_iter().find(|c| admissible(c) && out.iter().all(|o| distance(o, c) >= min_sep))?;
                out.push(found);
            }
            Some(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioRegistry;

    /// Checks every rule of `environment.md` section 3 on one episode.
    fn assert_rules(s: &Scenario, cfg: &EnvConfig, e: &Episode) {
        let keep = cfg.placement_distance();
        let r = &cfg.robot;
        for k in e.q0.iter().chain(e.goal_q.iter()) {
            assert!((r.k_min..=r.k_max).contains(k), "seed {}: curvature {k} out of range", e.seed);
        }
        assert_eq!(forward(&e.q0, &r.section_lengths).point(), e.start);
        assert_eq!(forward(&e.goal_q, &r.section_lengths).point(), e.goal);
        assert!(distance(&e.start, &e.goal) >= 0.02, "seed {}: goal too close", e.seed);
        assert_eq!(e.obstacles.len(), s.obstacle_count());
        for c in &e.obstacles {
            assert!(distance(c, &e.start) >= keep && distance(c, &e.goal) >= keep, "seed {}: obstacle {c:?} too close", e.seed);
        }
        let (p0, g) = (e.start, e.goal);
        let d = [g[0] - p0[0], g[1] - p0[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        match &s.placement {
            Placement::NearPath { slots } => {
                for (c, slot) in e.obstacles.iter().zip(slots) {
                    let rel = [c[0] - p0[0], c[1] - p0[1]];
                    let u = (rel[0] * d[0] + rel[1] * d[1]) / len2;
                    let v = (d[0] * rel[1] - d[1] * rel[0]) / len2.sqrt();
                    assert!(u >= slot.u[0] - 1e-9 && u <= slot.u[1] + 1e-9, "seed {}: u = {u}", e.seed);
                    assert!(v >= slot.v[0] - 1e-9 && v <= slot.v[1] + 1e-9, "seed {}: v = {v}", e.seed);
                }
            }
            Placement::NearGoal { rho, first_within_deg, min_separation_radii, .. } => {
                for (i, c) in e.obstacles.iter().enumerate() {
                    let r = distance(c, &g);
                    assert!(r >= rho[0] - 1e-9 && r <= rho[1] + 1e-9, "seed {}: rho = {r}", e.seed);
                    for o in &e.obstacles[..i] {
                        assert!(distance(o, c) >= min_separation_radii * cfg.r_obs - 1e-12);
                    }
                }
                let c = e.obstacles[0];
                let to_c = (c[0] - g[0]).atan2(c[1] - g[1]);
                let to_s = (p0[0] - g[0]).atan2(p0[1] - g[1]);
                let diff = (to_c - to_s + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
                assert!(diff.abs() <= first_within_deg.to_radians() + 1e-9, "seed {}: first at {diff} rad", e.seed);
            }
            Placement::Fixed { centres } => assert_eq!(&e.obstacles, centres),
        }
        match &s.motion {
            None => assert!(e.velocities.is_empty(), "seed {}", e.seed),
            Some(m) => {
                assert_eq!(e.velocities.len(), e.obstacles.len());
                for (c, v) in e.obstacles.iter().zip(&e.velocities) {
                    let speed = v[0].hypot(v[1]);
                    assert!(speed >= m.speed[0] - 1e-12 && speed <= m.speed[1] + 1e-12, "seed {}: speed {speed}", e.seed);
                    assert!(m.holds(c), "seed {}: {c:?} starts outside the motion box", e.seed);
                }
            }
        }
    }

    #[test]
    fn motion_changes_nothing_but_the_velocities() {
        let cfg = EnvConfig::default();
        let reg = ScenarioRegistry::default();
        for name in ["easy", "medium", "hard"] {
            let (still, moving) = (reg.get(name).unwrap(), reg.get(&format!("{name}-moving")).unwrap());
            for seed in 0..200u64 {
                let (a, b) = (generate(still, &cfg, seed).unwrap(), generate(moving, &cfg, seed).unwrap());
                assert_eq!(Episode { velocities: vec![], ..b.clone() }, a, "{name} seed {seed}");
                assert_eq!(b, generate(moving, &cfg, seed).unwrap());
            }
        }
    }

    /// The built-in box holds every tip the robot can reach, so obstacles bounce outside the
    /// robot's reach, never inside it.
    #[test]
    fn moving_bounds_hold_the_workspace() {
        let cfg = EnvConfig::default();
        let b = crate::scenario::BUILTIN_MOTION.bounds;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20_000 {
            let q = random_q(&mut rng, &cfg);
            for p in backbone(&q, &cfg.robot.section_lengths, 4) {
                for k in 0..2 {
                    assert!(p[k] > b[k][0] + cfg.d_col() && p[k] < b[k][1] - cfg.d_col(), "{p:?} at {q:?}");
                }
            }
        }
    }

    #[test]
    fn every_builtin_scenario_obeys_its_rules_over_ten_thousand_episodes() {
        let cfg = EnvConfig::default();
        for s in ScenarioRegistry::default().builtins_for_test() {
            for seed in 0..10_000u64 {
                let e = generate(&s, &cfg, seed).unwrap();
                assert_rules(&s, &cfg, &e);
            }
        }
    }

    #[test]
    fn body_collision_starts_keep_the_whole_backbone_clear() {
        let cfg = EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() };
        for name in ["easy", "hard", "hard-fixed"] {
            let s = ScenarioRegistry::default().get(name).unwrap().clone();
            for seed in 0..500u64 {
                let e = generate(&s, &cfg, seed).unwrap();
                assert_rules(&s, &cfg, &e);
                for p in backbone(&e.q0, &cfg.robot.section_lengths, cfg.body_points_per_section) {
                    for c in &e.obstacles {
                        assert!(distance(c, &p) >= cfg.placement_distance());
                    }
                }
            }
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_episode() {
        let cfg = EnvConfig::default();
        let s = ScenarioRegistry::default().get("medium").unwrap().clone();
        assert_eq!(generate(&s, &cfg, 42).unwrap(), generate(&s, &cfg, 42).unwrap());
        assert_ne!(generate(&s, &cfg, 42).unwrap(), generate(&s, &cfg, 43).unwrap());
    }

    #[test]
    fn an_impossible_custom_scenario_fails_with_an_error_not_a_hang() {
        let mut reg = ScenarioRegistry::default();
        // An obstacle on the start tip can never keep its distance.
        reg.load_toml_str(
            "[[scenario]]\nname = \"on-start\"\n[scenario.placement]\nkind = \"near-path\"\nslots = [{ u = [0.0, 0.0], v = [0.0, 0.0] }]\n",
        )
        .unwrap();
        let cfg =
            EnvConfig { generation: crate::config::GenerationConfig { start_tries: 3, ..Default::default() }, ..EnvConfig::default() };
        let err = generate(reg.get("on-start").unwrap(), &cfg, 7).unwrap_err();
        assert!(matches!(err, EnvError::GenerationFailed { .. }), "{err}");
    }

    impl ScenarioRegistry {
        fn builtins_for_test(&self) -> Vec<Scenario> {
            self.names().iter().map(|n| self.get(n).unwrap().clone()).collect()
        }
    }
}
