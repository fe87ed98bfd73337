//! An oracle: breadth-first search over a grid of curvature space with the same per-step rate
//! limit and collision test as the environment. It says whether an episode is solvable at all,
//! in how few moves, and which way to go from any configuration, so it can also act as a
//! demonstrator.
//!
//! The grid has spacing `grid_step` in each curvature over `[k_min, k_max]`; a move goes to one of
//! the 26 neighbours (each curvature -step, 0 or +step) and takes `step / (kdot_max dt)` env
//! steps (2 with the defaults). A node is free when its checked points (tip, or backbone with body
//! collision) keep `d_col` from every obstacle; goal nodes are free nodes whose tip is within the
//! goal tolerance. One backward search from the goal nodes labels every node with its move count.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::config::{CollisionMode, EnvConfig};
use crate::controller::Controller;
use crate::env::Env;
use crate::episode::Episode;
use crate::geometry::distance;
use crate::kinematics::{backbone, damped_inverse, forward, jacobian, rate_limited_action, Curvatures, SECTIONS};

/// Oracle parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OracleConfig {
    /// Grid spacing in 1/m (0.1 gives the figures of `anchors.md`).
    pub grid_step: f64,
    /// Within this tip-goal distance, metres, the demonstrator stops following the grid and
    /// closes in with the damped least-squares step.
    pub approach_radius: f64,
    /// Extra clearance in metres a grid node keeps beyond `d_col`, so the path between two free
    /// nodes (which the search does not check) stays clear too.
    pub node_margin: f64,
    /// Goal nodes are free nodes whose tip lies within this many metres of the goal, or within
    /// the env's goal tolerance when that is larger (0: the tolerance). A coarse grid has few
    /// nodes within 5 mm of a goal, often none; a radius of about `approach_radius` keeps one.
    pub goal_radius: f64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        Self { grid_step: 0.1, approach_radius: 0.01, node_margin: 0.003, goal_radius: 0.0 }
    }
}

const UNREACHED: u16 = u16::MAX;

/// Move counts to the goal over the curvature grid of one episode.
///
/// The grid is stored with a one-node border on every side that is never free, so the 26
/// neighbours of an interior node are plain index offsets.
pub struct GridOracle {
    cfg: OracleConfig,
    k_min: f64,
    /// Nodes per axis, without the border.
    n: usize,
    /// Moves to the nearest goal node, `UNREACHED` where blocked, cut off or on the border.
    dist: Vec<u16>,
    env_steps_per_move: f64,
}

impl GridOracle {
    /// Searches the grid of `episode` (one backward BFS from every goal node).
    pub fn solve(env: &EnvConfig, episode: &Episode, cfg: OracleConfig) -> Self {
        let r = &env.robot;
        let n = ((r.k_max - r.k_min) / cfg.grid_step).round() as usize + 1;
        let p = n + 2;
        let mut dist = vec![UNREACHED; p * p * p];
        let mut free = vec![false; p * p * p];
        let keep = env.d_col() + cfg.node_margin;
        let goal_radius = env.goal_tolerance.max(cfg.goal_radius);
        let mut queue = VecDeque::new();
        for a in 0..n {
            for b in 0..n {
                for c in 0..n {
                    let q = [r.k_min + a as f64 * cfg.grid_step, r.k_min + b as f64 * cfg.grid_step, r.k_min + c as f64 * cfg.grid_step];
                    let tip = forward(&q, &r.section_lengths).point();
                    let clear = match env.collision {
                        CollisionMode::Tip => episode.obstacles.iter().all(|o| distance(&tip, o) >= keep),
                        CollisionMode::Body => {
                            let pts = backbone(&q, &r.section_lengths, env.body_points_per_section);
                            episode.obstacles.iter().all(|o| pts.iter().all(|pt| distance(pt, o) >= keep))
                        }
                    };
                    let i = ((a + 1) * p + (b + 1)) * p + (c + 1);
                    free[i] = clear;
                    if clear && distance(&tip, &episode.goal) <= goal_radius {
                        dist[i] = 0;
                        queue.push_back(i);
                    }
                }
            }
        }
        let mut offsets = [0isize; 26];
        let mut k = 0;
        for da in -1..=1isize {
            for db in -1..=1isize {
                for dc in -1..=1isize {
                    if (da, db, dc) != (0, 0, 0) {
                        offsets[k] = (da * p as isize + db) * p as isize + dc;
                        k += 1;
                    }
                }
            }
        }
        while let Some(i) = queue.pop_front() {
            let next = dist[i].saturating_add(1);
            for off in offsets {
                let j = (i as isize + off) as usize;
                if free[j] && dist[j] == UNREACHED {
                    dist[j] = next;
                    queue.push_back(j);
                }
            }
        }
        Self { cfg, k_min: r.k_min, n, dist, env_steps_per_move: cfg.grid_step / (r.kdot_max * r.dt) }
    }

    fn nearest(&self, q: &Curvatures) -> usize {
        let p = self.n + 2;
        let idx = |k: f64| (((k - self.k_min) / self.cfg.grid_step).round().max(0.0) as usize).min(self.n - 1) + 1;
        (idx(q[0]) * p + idx(q[1])) * p + idx(q[2])
    }

    /// Fewest env steps from `q` to the goal along the grid, or `None` when no path exists.
    pub fn steps_from(&self, q: &Curvatures) -> Option<u32> {
        let d = self.dist[self.nearest(q)];
        (d != UNREACHED).then(|| (d as f64 * self.env_steps_per_move).round() as u32)
    }

    /// The demonstrator's action at `env`'s state, defined for any configuration, on the grid or
    /// off it (a learner asks it about the states it visits): of the 26 moves of one grid step
    /// from `q` itself, the one whose end has the fewest moves left, ties broken by the tip's
    /// distance to the goal there. Moving by whole grid steps keeps `q`'s offset from the grid,
    /// so the path runs parallel to a grid path instead of cutting its corners. Near the goal,
    /// or where no move leads anywhere, the damped least-squares step.
    pub fn action(&self, env: &Env) -> [f32; SECTIONS] {
        let q = *env.q();
        let r = &env.config().robot;
        let goal = env.episode().goal;
        let max_step = r.kdot_max * r.dt;
        let here = self.dist[self.nearest(&q)];
        let mut best: Option<(u16, f64, [f64; SECTIONS])> = None;
        // Off the free grid (the node margin blocks the nearest node), look up to three grid
        // steps out for the way back onto it.
        let reach = if here == UNREACHED { 3 } else { 1 };
        if env.error() > self.cfg.approach_radius && here != 0 {
            for steps in 1..=reach {
                for dir in MOVES {
                    let len = steps as f64 * self.cfg.grid_step;
                    let end: Curvatures = std::array::from_fn(|s| (q[s] + dir[s] * len).clamp(r.k_min, r.k_max));
                    let d = self.dist[self.nearest(&end)];
                    if d == UNREACHED {
                        continue;
                    }
                    let e = distance(&forward(&end, &r.section_lengths).point(), &goal);
                    if best.is_none_or(|(bd, be, _)| (d, e) < (bd, be)) {
                        best = Some((d, e, dir));
                    }
                }
                if best.is_some() {
                    break;
                }
            }
        }
        match best {
            Some((d, _, dir)) if here == UNREACHED || d < here => dir.map(|v| v as f32),
            _ => {
                let tip = env.tip();
                let dx = [goal[0] - tip[0], goal[1] - tip[1]];
                let jac = jacobian(&q, &r.section_lengths);
                rate_limited_action(damped_inverse(&jac, dx, 0.003), max_step).map(|v| v as f32)
            }
        }
    }
}

/// The 26 grid moves: each curvature -1, 0 or +1 grid steps, not all zero.
const MOVES: [[f64; SECTIONS]; 26] = {
    let mut m = [[0.0; SECTIONS]; 26];
    let mut k = 0;
    let mut code = 0;
    while code < 27 {
        if code != 13 {
            m[k] = [(code / 9) as f64 - 1.0, ((code / 3) % 3) as f64 - 1.0, (code % 3) as f64 - 1.0];
            k += 1;
        }
        code += 1;
    }
    m
};

/// The oracle as a controller: it solves each new episode's grid once (keyed by seed, start and
/// goal) and follows it.
#[derive(Default)]
pub struct OracleController {
    cfg: OracleConfig,
    /// One solved grid per environment slot of the batch, with the episode it belongs to.
    solved: Vec<Option<(Episode, GridOracle)>>,
}

impl OracleController {
    /// A controller with these parameters.
    pub fn new(cfg: OracleConfig) -> Self {
        Self { cfg, solved: Vec::new() }
    }
}

impl Controller for OracleController {
    fn act_batch(&mut self, envs: &[&Env], _obs: &[f32], actions: &mut [f32]) {
        self.solved.resize_with(envs.len().max(self.solved.len()), || None);
        for (slot, (env, out)) in envs.iter().zip(actions.chunks_exact_mut(SECTIONS)).enumerate() {
            let fresh = !matches!(&self.solved[slot], Some((e, _)) if e == env.episode());
            if fresh {
                self.solved[slot] = Some((env.episode().clone(), GridOracle::solve(env.config(), env.episode(), self.cfg)));
            }
            let (_, grid) = self.solved[slot].as_ref().expect("solved above");
            out.copy_from_slice(&grid.action(env));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioRegistry;

    /// Follows one solved grid to the end of the episode.
    fn follow(name: &str, seed: u64) -> (Option<u32>, crate::env::Status, u32) {
        let cfg = EnvConfig::default();
        let s = ScenarioRegistry::default().get(name).unwrap().clone();
        let mut env = Env::new(cfg.clone(), s, seed).unwrap();
        let grid = GridOracle::solve(&cfg, env.episode(), OracleConfig::default());
        let solvable = grid.steps_from(env.q());
        loop {
            let a = grid.action(&env);
            let out = env.step(&a).unwrap();
            if out.status.done() {
                return (solvable, out.status, env.steps());
            }
        }
    }

    #[test]
    fn the_oracle_reaches_the_goal_of_solvable_episodes_without_collision() {
        for (name, seed) in [("free", 0), ("easy", 1), ("easy", 2), ("hard", 3)] {
            let (solvable, status, steps) = follow(name, seed);
            let fewest = solvable.unwrap_or_else(|| panic!("{name} seed {seed} should be solvable"));
            assert_eq!(status, crate::env::Status::Success, "{name} seed {seed}: {status:?} after {steps} steps (grid says {fewest})");
            // Following the grid costs about what the grid says, plus the final approach.
            assert!(steps <= fewest + 60, "{name} seed {seed}: {steps} steps for a {fewest}-step grid path");
        }
    }
}
