//! Which nodes of the oracle's curvature grid are free and which are goals, computed fast and
//! decided exactly as the plain rule decides them.
//!
//! A solve visits every node (a million on the 0.2 grid). The plain rule runs forward kinematics
//! at each node and a `hypot` per obstacle and for the goal; in a DAgger run that was about 60%
//! of the wall time (perf: `hypot`, `sincos`, the solve loop). Two things make it cheap without
//! changing a single decision:
//! - the tip of every node depends only on the robot and the grid, so it is computed once per
//!   process ([`node_tips`]) with the same `forward` call, bit for bit;
//! - a squared distance settles every comparison that is not within a relative `SCREEN` of its
//!   threshold; the few that are fall back to the plain `hypot` expression;
//! - with whole-body collision, the backbone of sections 1 and 2 depends only on `(a, b)` and
//!   section 3's points in its own frame only on `c`, so a node costs one rotation per section-3
//!   point instead of a backbone's thirty `sin_cos` ([`BodyRows`], on
//!   [`crate::backbone_table`]); the screen above absorbs the rounding of the tabled points.

use std::sync::{Arc, Mutex, OnceLock};

use crate::backbone_table::{nearest_squared, BackboneTable, Row};
use crate::config::{CollisionMode, EnvConfig, RobotConfig};
use crate::geometry::{distance, distance_squared, Point};
use crate::kinematics::{forward, Curvatures};
use crate::oracle::clearance;

/// Relative distance from a threshold inside which the exact `hypot` comparison decides. Squared
/// distances are off by a few ulps, about 1e-16 relative; this leaves ten orders of magnitude.
const SCREEN: f64 = 1e-6;

/// Largest grid whose tips are kept (16 bytes a node: 32 MiB). The 0.2 grid has 1.03M nodes;
/// the 0.1 fallback grid (8.1M) is computed on the fly instead.
const MAX_CACHED_NODES: usize = 1 << 21;

/// Grids kept at once; one process uses one or two.
const MAX_CACHED_GRIDS: usize = 4;

/// The curvatures of node `(a, b, c)` of a grid from `k_min` in steps of `grid_step`.
pub(crate) fn node_q(k_min: f64, grid_step: f64, a: usize, b: usize, c: usize) -> Curvatures {
    [k_min + a as f64 * grid_step, k_min + b as f64 * grid_step, k_min + c as f64 * grid_step]
}

/// A grid's identity: its step, origin, size and the robot's section lengths, as bits.
type GridKey = [u64; 6];
/// The grids whose tips are kept, oldest first.
type TipTables = Mutex<Vec<(GridKey, Arc<Vec<Point>>)>>;

/// The tip of every node of the `n`-per-axis grid, index `(a n + b) n + c`, computed once per
/// process and shared; `None` for a grid too large to keep.
pub(crate) fn node_tips(robot: &RobotConfig, grid_step: f64, n: usize) -> Option<Arc<Vec<Point>>> {
    if n.checked_pow(3).is_none_or(|nodes| nodes > MAX_CACHED_NODES) {
        return None;
    }
    static TABLES: OnceLock<TipTables> = OnceLock::new();
    let l = &robot.section_lengths;
    let key = [grid_step.to_bits(), robot.k_min.to_bits(), n as u64, l[0].to_bits(), l[1].to_bits(), l[2].to_bits()];
    // A poisoned lock only means another thread panicked mid-insert; the table list is still valid.
    let mut tables = TABLES.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, tips)) = tables.iter().find(|(k, _)| *k == key) {
        return Some(Arc::clone(tips));
    }
    let mut tips = Vec::with_capacity(n * n * n);
    for a in 0..n {
        for b in 0..n {
            for c in 0..n {
                tips.push(forward(&node_q(robot.k_min, grid_step, a, b, c), l).point());
            }
        }
    }
    let tips = Arc::new(tips);
    if tables.len() == MAX_CACHED_GRIDS {
        tables.remove(0);
    }
    tables.push((key, Arc::clone(&tips)));
    Some(tips)
}

/// The whole-body test's shared work over a grid: its [`BackboneTable`], every axis holding the
/// grid's curvatures.
pub(crate) struct BodyRows(BackboneTable);

/// One node's view of [`BodyRows`]: its row and its index on the third axis.
pub(crate) struct BodyNode<'a> {
    table: &'a BackboneTable,
    row: &'a Row,
    c: usize,
}

impl BodyRows {
    /// The tables of the `n`-per-axis grid of `grid_step` for `env`'s robot.
    pub(crate) fn new(env: &EnvConfig, grid_step: f64, n: usize) -> Self {
        let axis: Vec<f64> = (0..n).map(|v| node_q(env.robot.k_min, grid_step, v, 0, 0)[0]).collect();
        let curvatures = [axis.clone(), axis.clone(), axis];
        Self(BackboneTable::new(&env.robot.section_lengths, env.body_points_per_section, curvatures))
    }

    /// Row `(a, b)` against `test`'s obstacles.
    pub(crate) fn row(&self, test: &NodeTest, a: usize, b: usize) -> Row {
        self.0.row(a, b, Some(test.obstacles))
    }

    /// Node `c` of `row`.
    pub(crate) fn node<'a>(&'a self, row: &'a Row, c: usize) -> BodyNode<'a> {
        BodyNode { table: &self.0, row, c }
    }
}

/// The free / goal test of one solve: an episode's obstacles and goal, a node margin.
pub(crate) struct NodeTest<'a> {
    pub(crate) env: &'a EnvConfig,
    pub(crate) obstacles: &'a [Point],
    pub(crate) goal: Point,
    /// Free nodes whose tip is within this distance of the goal are goals.
    pub(crate) goal_radius: f64,
    /// Tips within this distance of the goal keep only `near_goal_margin`.
    pub(crate) near_goal_radius: f64,
    /// Clearance beyond `d_col` a free node keeps.
    pub(crate) margin: f64,
    /// The same within `near_goal_radius` of the goal.
    pub(crate) near_goal_margin: f64,
}

fn squared(x: f64) -> f64 {
    x * x
}

impl NodeTest<'_> {
    /// `(free, goal)` of the node at `q` whose tip is `tip`; with whole-body collision `body`,
    /// when given, is the node's part of [`BodyRows`] (without it the plain backbone is used).
    pub(crate) fn classify(&self, q: &Curvatures, tip: &Point, body: Option<&BodyNode>) -> (bool, bool) {
        // Beyond the near-goal radius the node is neither near the goal nor a goal (the goal
        // radius is the smaller), so the exact distance is needed only inside it.
        let to_goal = if distance_squared(tip, &self.goal) > squared(self.near_goal_radius * (1.0 + SCREEN)) {
            f64::INFINITY
        } else {
            distance(tip, &self.goal)
        };
        let margin = if to_goal <= self.near_goal_radius { self.near_goal_margin } else { self.margin };
        let free = match self.env.collision {
            CollisionMode::Tip => self.tip_clear(tip, margin),
            CollisionMode::Body => match body {
                Some(node) => self.body_clear(node, q, margin),
                None => clearance(self.env, self.obstacles, q) >= margin,
            },
        };
        (free, free && to_goal <= self.goal_radius)
    }

    /// `clearance(q) >= margin` for the whole backbone, settled by the squared distances of
    /// `node`'s points wherever the nearest is not within `SCREEN` of the limit.
    fn body_clear(&self, node: &BodyNode, q: &Curvatures, margin: f64) -> bool {
        let limit = self.env.d_col() + margin;
        if limit > 0.0 {
            let min_sq = node.table.section3(node.row, node.c).fold(node.row.min_sq, |m, p| m.min(nearest_squared(&p, self.obstacles)));
            if min_sq < squared(limit * (1.0 - SCREEN)) {
                return false;
            }
            if min_sq > squared(limit * (1.0 + SCREEN)) {
                return true;
            }
        }
        clearance(self.env, self.obstacles, q) >= margin
    }

    /// `nearest - d_col >= margin` over the tip's `hypot` distances, settled by squared distances
    /// wherever no obstacle is within `SCREEN` of the limit.
    fn tip_clear(&self, tip: &Point, margin: f64) -> bool {
        let d_col = self.env.d_col();
        let limit = d_col + margin;
        if limit > 0.0 {
            let (inside, outside) = (squared(limit * (1.0 - SCREEN)), squared(limit * (1.0 + SCREEN)));
            let mut settled = true;
            for o in self.obstacles {
                let s = distance_squared(tip, o);
                if s < inside {
                    return false;
                }
                settled &= s > outside;
            }
            if settled {
                return true;
            }
        }
        let nearest = self.obstacles.iter().map(|o| distance(tip, o)).fold(f64::INFINITY, f64::min);
        nearest - d_col >= margin
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::generate;
    use crate::scenario::ScenarioRegistry;

    /// The rule as the solve used to apply it: forward kinematics and `hypot` at every node.
    fn plain(t: &NodeTest, q: &Curvatures) -> (bool, bool) {
        let tip = forward(q, &t.env.robot.section_lengths).point();
        let near_goal = distance(&tip, &t.goal) <= t.near_goal_radius;
        let margin = if near_goal { t.near_goal_margin } else { t.margin };
        let clear = clearance(t.env, t.obstacles, q) >= margin;
        (clear, clear && distance(&tip, &t.goal) <= t.goal_radius)
    }

    #[test]
    fn the_fast_node_test_decides_every_node_as_the_plain_rule() {
        let reg = ScenarioRegistry::default();
        for collision in [CollisionMode::Tip, CollisionMode::Body] {
            let env = EnvConfig { collision, ..EnvConfig::default() };
            let (step, n) = (0.4, 51);
            let tips = node_tips(&env.robot, step, n).unwrap();
            let rows = BodyRows::new(&env, step, n);
            let (mut free, mut goals, mut blocked) = (0, 0, 0);
            for (k, name) in ["easy", "medium", "hard", "hard-fixed"].iter().enumerate() {
                let seeds = if collision == CollisionMode::Tip { 3 } else { 1 };
                for seed in 0..seeds {
                    let e = generate(reg.get(name).unwrap(), &env, 100 * k as u64 + seed).unwrap();
                    for (margin, goal_radius) in [(0.01, 0.01), (0.003, 0.0)] {
                        let goal_radius = env.goal_tolerance.max(goal_radius);
                        let t = NodeTest {
                            env: &env,
                            obstacles: &e.obstacles,
                            goal: e.goal,
                            goal_radius,
                            near_goal_radius: goal_radius + 0.02,
                            margin,
                            near_goal_margin: margin.min(0.003),
                        };
                        for a in 0..n {
                            for b in 0..n {
                                let row = rows.row(&t, a, b);
                                for c in 0..n {
                                    let q = node_q(env.robot.k_min, step, a, b, c);
                                    let tip = tips[(a * n + b) * n + c];
                                    assert_eq!(tip, forward(&q, &env.robot.section_lengths).point());
                                    let plain = plain(&t, &q);
                                    let node = rows.node(&row, c);
                                    let body = (collision == CollisionMode::Body).then_some(&node);
                                    assert_eq!(t.classify(&q, &tip, body), plain, "{name} seed {seed} node {a} {b} {c}");
                                    let fast = t.classify(&q, &tip, None);
                                    assert_eq!(fast, plain, "{name} seed {seed} node {a} {b} {c}, no rows");
                                    free += fast.0 as usize;
                                    goals += fast.1 as usize;
                                    blocked += !fast.0 as usize;
                                }
                            }
                        }
                    }
                }
            }
            assert!(free > 0 && goals > 0 && blocked > 0, "{collision:?}: {free} free, {goals} goals, {blocked} blocked");
        }
    }

    /// Right at the limit the squared distances cannot decide, and the plain comparison does.
    #[test]
    fn a_tip_at_the_limit_is_decided_by_the_plain_comparison() {
        let env = EnvConfig::default();
        let margin = 0.01;
        let limit = env.d_col() + margin;
        let obstacles = [[0.0, 0.0]];
        let t = NodeTest {
            env: &env,
            obstacles: &obstacles,
            goal: [1.0, 1.0],
            goal_radius: 0.005,
            near_goal_radius: 0.025,
            margin,
            near_goal_margin: 0.003,
        };
        for x in [limit * (1.0 - 1e-3), limit * (1.0 - 1e-12), limit, limit * (1.0 + 1e-12), limit * (1.0 + 1e-3)] {
            let tip = [x, 0.0];
            assert_eq!(t.tip_clear(&tip, margin), distance(&tip, &obstacles[0]) - env.d_col() >= margin, "x = {x}");
        }
        assert!(!t.tip_clear(&[limit * (1.0 - 1e-3), 0.0], margin) && t.tip_clear(&[limit * (1.0 + 1e-3), 0.0], margin));
    }

    #[test]
    fn tip_tables_are_shared_and_large_grids_are_not_kept() {
        let robot = RobotConfig::default();
        let a = node_tips(&robot, 0.4, 51).unwrap();
        let b = node_tips(&robot, 0.4, 51).unwrap();
        assert!(Arc::ptr_eq(&a, &b), "the second call reuses the first table");
        assert!(node_tips(&robot, 0.1, 201).is_none(), "8.1M nodes are computed on the fly");
    }
}
