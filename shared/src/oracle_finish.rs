//! The oracle's final approach as a search rather than one greedy step: breadth-first over the
//! lattice of whole env steps around the robot's configuration, out from it, to the nearest
//! lattice node whose tip is within the goal tolerance.
//!
//! A node is `q + max_step * (i, j, k)` for integers `|i|, |j|, |k| <= half_width`, so a move
//! between neighbours is exactly one env step with every action component -1, 0 or +1, and a
//! path on the lattice is a trajectory the env follows state for state, each state checked as
//! the env checks it. The one-step finisher stalls where the goal lies beside an obstacle and
//! the body must first move out of the way; the lattice finds such detours
//! (docs/body-collision.md, session 31). The search tests a node only when it first reaches it,
//! and stops at the first layer that holds a goal, so a short way costs a small ball of nodes.
//! A node's test shares its work with the lattice's rows on a [`BackboneTable`], as the grid
//! oracle's does ([`LatticeBody`]).

use crate::backbone_table::{nearest_squared, BackboneTable, Row};
use crate::config::{CollisionMode, EnvConfig};
use crate::env::Env;
use crate::geometry::{distance, Point};
use crate::kinematics::{Curvatures, SECTIONS};
use crate::oracle::{neighbour_offsets, FINISH_CLEARANCE, MOVES};

/// Lattice nodes count as goals when their tip is this much inside the goal tolerance, so a
/// rounding difference between the lattice and the env's own update cannot lose the success.
const GOAL_SLACK: f64 = 1e-4;

/// What the search knows of a node: not reached yet, reached but not clear, the start, or
/// reached by the move of that index into [`MOVES`].
const UNSEEN: u8 = u8::MAX;
const NOT_CLEAR: u8 = u8::MAX - 1;
const START: u8 = u8::MAX - 2;

/// The moves of a fewest-steps path over the lattice of `half_width` steps around `env`'s
/// configuration to a clear node whose tip is within the goal tolerance, each an action; of the
/// goal nodes of the first layer that holds any, the one nearest the goal. `None` when the
/// lattice holds no such path, or the tip is within the tolerance already.
pub(crate) fn finish_plan(env: &Env, half_width: usize) -> Option<Vec<[f32; SECTIONS]>> {
    let cfg = env.config();
    let r = &cfg.robot;
    let step = r.kdot_max * r.dt;
    let goal = env.episode().goal;
    let tolerance = cfg.goal_tolerance - GOAL_SLACK;
    let q = *env.q();
    if env.error() < tolerance {
        return None;
    }
    // Stored with a border of nodes marked not clear, so the 26 neighbours are index offsets.
    let side = 2 * half_width + 1;
    let p = side + 2;
    let offsets = neighbour_offsets(p);
    let coords = |i: usize| [i / (p * p) - 1, (i / p) % p - 1, i % p - 1];
    let mut how = vec![NOT_CLEAR; p * p * p];
    for a in 1..=side {
        for b in 1..=side {
            let row = (a * p + b) * p;
            how[row + 1..=row + side].fill(UNSEEN);
        }
    }
    let mut body = LatticeBody::new(cfg, env.obstacles(), &q, step, half_width);
    let start = ((half_width + 1) * p + half_width + 1) * p + half_width + 1;
    how[start] = START;
    let mut layer = vec![start];
    while !layer.is_empty() {
        let mut next = Vec::new();
        // (tip-goal distance, node) of the nearest goal node of this layer.
        let mut reached: Option<(f64, usize)> = None;
        for &i in &layer {
            for (m, off) in offsets.iter().enumerate() {
                let j = (i as isize + off) as usize;
                if how[j] != UNSEEN {
                    continue;
                }
                // The env clips at the limits, which would take the robot off the lattice.
                let Some(tip) = body.clear_tip(coords(j)) else {
                    how[j] = NOT_CLEAR;
                    continue;
                };
                how[j] = m as u8;
                let e = distance(&tip, &goal);
                if e < tolerance && reached.is_none_or(|(best, _)| e < best) {
                    reached = Some((e, j));
                }
                next.push(j);
            }
        }
        if let Some((_, mut j)) = reached {
            let mut plan = Vec::new();
            while how[j] != START {
                let m = how[j] as usize;
                plan.push(MOVES[m].map(|v| v as f32));
                j = (j as isize - offsets[m]) as usize;
            }
            plan.reverse();
            return Some(plan);
        }
        layer = next;
    }
    None
}

/// The node test of the lattice, on a [`BackboneTable`] whose axes hold the lattice's
/// curvatures, with each row computed when a node of it is first tested. The test keeps every
/// checked point (the env's: the tip, or the base and the whole backbone) more than
/// [`FINISH_CLEARANCE`] beyond `d_col`, on squared distances: the decision can differ from the
/// env's `hypot` only within rounding of that threshold, where the node is still 1 mm clear.
struct LatticeBody<'a> {
    obstacles: &'a [Point],
    body: bool,
    /// `(d_col + FINISH_CLEARANCE)^2`: a point must be farther than this from every obstacle.
    limit_sq: f64,
    side: usize,
    table: BackboneTable,
    /// Per row `(a, b)`, once computed.
    rows: Vec<Option<Row>>,
    k_range: (f64, f64),
}

impl<'a> LatticeBody<'a> {
    fn new(cfg: &EnvConfig, obstacles: &'a [Point], q: &Curvatures, step: f64, half_width: usize) -> Self {
        let r = &cfg.robot;
        let side = 2 * half_width + 1;
        let body = cfg.collision == CollisionMode::Body;
        // Tip collision checks only each section's end (the tip is section 3's).
        let per_section = if body { cfg.body_points_per_section } else { 1 };
        let curvatures = std::array::from_fn(|s| (0..side).map(|v| q[s] + step * (v as f64 - half_width as f64)).collect());
        let limit = cfg.d_col() + FINISH_CLEARANCE;
        Self {
            obstacles,
            body,
            limit_sq: limit * limit,
            side,
            table: BackboneTable::new(&r.section_lengths, per_section, curvatures),
            rows: vec![None; side * side],
            k_range: (r.k_min, r.k_max),
        }
    }

    /// The tip of the node at indices `at` when the node lies within the curvature limits and
    /// every checked point keeps clear; `None` otherwise.
    fn clear_tip(&mut self, at: [usize; SECTIONS]) -> Option<Point> {
        let (lo, hi) = self.k_range;
        if (0..SECTIONS).any(|s| !(lo..=hi).contains(&self.table.curvature(s, at[s]))) {
            return None;
        }
        let i = at[0] * self.side + at[1];
        // In tip mode the row measures nothing: only the tip is checked.
        let obstacles = self.body.then_some(self.obstacles);
        let row = *self.rows[i].get_or_insert_with(|| self.table.row(at[0], at[1], obstacles));
        if row.min_sq <= self.limit_sq {
            return None;
        }
        let mut tip = None;
        for p in self.table.section3(&row, at[2]) {
            tip = Some(p);
            if self.body && nearest_squared(&p, self.obstacles) <= self.limit_sq {
                return None;
            }
        }
        tip.filter(|t| self.body || nearest_squared(t, self.obstacles) > self.limit_sq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::CollisionMode;
    use crate::kinematics::forward;
    use crate::oracle::{clearance, GridOracle, OracleConfig};
    use crate::scenario::ScenarioRegistry;
    use crate::Status;
    use rand::{Rng, SeedableRng};

    /// The shared-work node test against the plain rule (`oracle::clearance`, the env's points),
    /// node by node, in both collision modes, with obstacles placed beside the robot so both
    /// verdicts occur; only nodes within rounding of the threshold may differ.
    #[test]
    fn the_lattice_node_test_decides_as_the_plain_clearance_rule() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        let hard = ScenarioRegistry::default().get("hard").unwrap().clone();
        for collision in [CollisionMode::Tip, CollisionMode::Body] {
            let cfg = EnvConfig { collision, ..EnvConfig::default() };
            let r = &cfg.robot;
            let (mut clear, mut blocked) = (0, 0);
            for seed in 0..12u64 {
                let env = Env::new(cfg.clone(), hard.clone(), 31_000 + seed).unwrap();
                let mut q: Curvatures = std::array::from_fn(|_| rng.random_range(r.k_min..r.k_max));
                // Every third lattice straddles a curvature limit.
                if seed % 3 == 0 {
                    q[(seed / 3) as usize % SECTIONS] = r.k_max - 0.07;
                }
                // Obstacles about `d_col` from the robot's checked points (the tip in tip mode),
                // so the lattice holds clear and blocked nodes; in tip mode the episode's too.
                let points = crate::kinematics::backbone(&q, &r.section_lengths, cfg.body_points_per_section);
                let mut obstacles = if collision == CollisionMode::Tip { env.obstacles().to_vec() } else { Vec::new() };
                let checked = if collision == CollisionMode::Body { &points[..] } else { &points[points.len() - 1..] };
                let mut placed = 0;
                while placed < 2 {
                    let o = [rng.random_range(-0.35..0.35), rng.random_range(-0.1..0.35)];
                    let gap = checked.iter().map(|p| distance(p, &o)).fold(f64::INFINITY, f64::min) - cfg.d_col();
                    if (-0.004..0.006).contains(&gap) {
                        obstacles.push(o);
                        placed += 1;
                    }
                }
                let half_width = 4;
                let step = r.kdot_max * r.dt;
                let mut body = LatticeBody::new(&cfg, &obstacles, &q, step, half_width);
                let side = 2 * half_width + 1;
                for i in 0..side * side * side {
                    let at = [i / (side * side), (i / side) % side, i % side];
                    let k: Curvatures = std::array::from_fn(|s| q[s] + step * (at[s] as f64 - half_width as f64));
                    let inside = k.iter().all(|v| (r.k_min..=r.k_max).contains(v));
                    let c = clearance(&cfg, &obstacles, &k);
                    let got = body.clear_tip(at);
                    if inside && (c - FINISH_CLEARANCE).abs() > 1e-9 {
                        assert_eq!(got.is_some(), c > FINISH_CLEARANCE, "{collision:?} seed {seed} node {at:?}: clearance {c}");
                    }
                    if !inside {
                        assert!(got.is_none(), "{collision:?}: a node beyond the limits is never clear");
                    }
                    if let Some(tip) = got {
                        let want = forward(&k, &r.section_lengths).point();
                        assert!(distance(&tip, &want) < 1e-12, "{collision:?}: tip {tip:?} against {want:?}");
                        clear += 1;
                    } else {
                        blocked += 1;
                    }
                }
            }
            assert!(clear > 100 && blocked > 100, "{collision:?}: {clear} clear and {blocked} blocked nodes");
        }
    }

    /// Three whole-body episodes of easy where the one-step finisher of the 3 mm teacher stalls
    /// for good 6 mm from the goal: at the state where it has stalled (step 480 of 500), the
    /// lattice has a way in, and the env, stepped along it, follows it state for state into the
    /// goal without a collision (the tolerance less [`GOAL_SLACK`] is met only at its end, but a node
    /// before it may fall within the slack); with `finish_search` the teacher as a controller succeeds.
    #[test]
    fn where_the_one_step_finisher_stalls_the_lattice_plan_leads_the_env_into_the_goal() {
        let cfg = EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() };
        let easy = ScenarioRegistry::default().get("easy").unwrap().clone();
        let teacher = |finish_search| OracleConfig {
            grid_step: 0.2,
            goal_radius: 0.01,
            node_margin: 0.003,
            horizon: 8,
            finish_search,
            ..OracleConfig::default()
        };
        for seed in [1_000_005, 1_000_073, 1_000_097] {
            let mut env = Env::new(cfg.clone(), easy.clone(), seed).unwrap();
            let grid = GridOracle::solve(&cfg, env.episode(), teacher(0));
            while env.steps() < 480 {
                let out = env.step(&grid.smoothed_action(&env)).unwrap();
                assert!(!out.status.done(), "seed {seed}: the plain teacher ended early ({:?})", out.status);
            }
            assert!(env.error() > cfg.goal_tolerance && env.error() < 0.007, "seed {seed}: stalled at {}", env.error());
            let plan = finish_plan(&env, 20).unwrap_or_else(|| panic!("seed {seed}: no way in on the lattice"));
            assert!(plan.len() <= 20, "seed {seed}: {} moves", plan.len());
            let (q0, step) = (*env.q(), cfg.robot.kdot_max * cfg.robot.dt);
            let mut offset = [0.0; SECTIONS];
            let mut status = Status::Running;
            for (i, a) in plan.iter().enumerate() {
                let out = env.step(a).unwrap();
                for s in 0..SECTIONS {
                    offset[s] += a[s] as f64;
                }
                let on_lattice: Curvatures = std::array::from_fn(|s| q0[s] + step * offset[s]);
                assert!((0..SECTIONS).all(|s| (env.q()[s] - on_lattice[s]).abs() < 1e-9), "seed {seed}: off the lattice");
                assert!(clearance(&cfg, env.obstacles(), env.q()) > FINISH_CLEARANCE, "seed {seed}: move {i} grazes");
                status = out.status;
                if status.done() {
                    break;
                }
            }
            // Nodes of earlier layers may lie within the last 0.1 mm of the tolerance.
            assert_eq!(status, Status::Success, "seed {seed}: the plan of {} moves ends at the goal", plan.len());
            let mut env = Env::new(cfg.clone(), easy.clone(), seed).unwrap();
            let grid = GridOracle::solve(&cfg, env.episode(), teacher(20));
            let status = loop {
                let out = env.step(&grid.smoothed_action(&env)).unwrap();
                if out.status.done() {
                    break out.status;
                }
            };
            assert_eq!(status, Status::Success, "seed {seed}: the searching teacher");
        }
    }
}
