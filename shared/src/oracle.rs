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
use crate::geometry::{distance, Point};
use crate::kinematics::{backbone, damped_inverse, forward, jacobian, rate_limited_action, Curvatures, SECTIONS};
use crate::oracle_grid::{node_q, node_tips, BodyRows, NodeTest};

/// Oracle parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OracleConfig {
    /// Grid spacing in 1/m (0.1 gives the figures of `anchors.md`).
    pub grid_step: f64,
    /// Within this tip-goal distance, metres, the demonstrator stops following the grid and
    /// closes in with the [`finishing_action`].
    pub approach_radius: f64,
    /// Extra clearance in metres a grid node keeps beyond `d_col`, so the path between two free
    /// nodes (which the search does not check) stays clear too.
    pub node_margin: f64,
    /// Goal nodes are free nodes whose tip lies within this many metres of the goal, or within
    /// the env's goal tolerance when that is larger (0: the tolerance). A coarse grid has few
    /// nodes within 5 mm of a goal, often none; a radius of about `approach_radius` keeps one.
    pub goal_radius: f64,
    /// The demonstrator's action is the mean of its next `horizon` actions along its own path
    /// from the state (1: its action there). Where its rule switches back and forth (sliding
    /// along the edge of the node margin), the mean is the net way it goes, which a network can
    /// learn; the switching actions themselves average to a standstill in a regression.
    pub horizon: u32,
    /// When set, a label follows the learner's own action where routes are nearly as good: of
    /// the clear moves within this many grid moves of the fewest left (and still closer to the
    /// goal than here), the one closest in direction to the action the learner took. Where two
    /// ways round an obstacle cost about the same, the teacher's rule flips between them across
    /// a boundary in state space, and a regression learns their mean, which heads into the
    /// obstacle; following the learner's side removes the flip. Unset: the fewest moves.
    pub follow_learner: Option<u16>,
    /// `follow_learner` follows only a learner action at least this long (Euclidean norm of
    /// the three components, each in [-1, 1]). Below it the action's direction is mostly
    /// noise, and labels that follow it flip between near-best moves from one step to the
    /// next; the fewest-moves label is the same at every visit.
    pub follow_min_norm: f64,
    /// With moving obstacles, the controller solves the grid again, from where the robot is,
    /// once any obstacle has moved this many metres since the last solve. The grid itself treats
    /// the obstacles as still.
    pub replan_distance: f64,
    /// With moving obstacles, each solve also keeps its nodes clear of where every obstacle will
    /// be over the next this many seconds, along its current velocity (0: only where it is now).
    /// Meant for a reactive student, which cannot replan as the teacher does: labels that keep
    /// off the path ahead of an obstacle, not only off where it is. Where the swept obstacles
    /// leave no way from the robot, the solve falls back to the obstacles where they are. One
    /// run on `medium-moving` showed no gain (docs/moving-obstacles.md).
    pub sweep_time: f64,
    /// When the final approach stalls against an obstacle (a step would close in, but only an
    /// unsafe one), move toward more clearance while keeping the tip-goal distance, so the body
    /// makes room for the next step in. Off: toward more room from the curvature limits, as in
    /// every stall. Measured on whole-body collision (docs/body-collision.md, session 30).
    pub make_room: bool,
    /// The final approach searches the lattice of whole env steps within this many steps of the
    /// robot's configuration on every axis for a fewest-steps way into the goal tolerance, and
    /// takes its first move; where the lattice holds none, the one-step finisher acts (0: always
    /// the one-step finisher). See [`crate::oracle_finish`].
    pub finish_search: u16,
    /// Where the node margin leaves the start no way that fits the episode (none at all, or one
    /// longer than the step cap less [`FINISH_ALLOWANCE`]), solve again with the near-goal
    /// margin on the same grid, then on the finest grid at [`LAST_RESORT_MARGIN`], and keep the
    /// first way that fits, else the shortest ([`fallbacks`]). Off: solve again only where the
    /// start has no way at all, with the near-goal margin and then the finest grid at it, as
    /// before session 47. On easy the teacher with it succeeds on 98.4% of 500 held-out episodes
    /// against 98.0%, its students in 5 minutes no better (docs/learner.md, session 47).
    pub fit_fallbacks: bool,
}

impl Default for OracleConfig {
    fn default() -> Self {
        Self {
            grid_step: 0.1,
            approach_radius: 0.01,
            node_margin: 0.003,
            goal_radius: 0.0,
            horizon: 1,
            follow_learner: None,
            follow_min_norm: 1e-3,
            replan_distance: 0.003,
            sweep_time: 0.0,
            make_room: false,
            finish_search: 0,
            fit_fallbacks: false,
        }
    }
}

/// The largest [`OracleConfig::finish_search`]: a lattice of 61^3 (227k) nodes per search.
pub const MAX_FINISH_SEARCH: u16 = 30;

impl OracleConfig {
    /// The first out-of-range field, as its name and what is wrong with it. One check for the
    /// config file (`[worker.oracle]`) and the `crl simulate` flags, which each name the field
    /// their own way.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let positive = |field, v: f64| match v.is_finite() && v > 0.0 {
            true => Ok(()),
            false => Err((field, format!("must be a positive number, got {v}"))),
        };
        let at_least_zero = |field, v: f64| match v.is_finite() && v >= 0.0 {
            true => Ok(()),
            false => Err((field, format!("must be 0 or more, got {v}"))),
        };
        positive("grid_step", self.grid_step)?;
        positive("replan_distance", self.replan_distance)?;
        at_least_zero("approach_radius", self.approach_radius)?;
        at_least_zero("node_margin", self.node_margin)?;
        at_least_zero("goal_radius", self.goal_radius)?;
        at_least_zero("sweep_time", self.sweep_time)?;
        at_least_zero("follow_min_norm", self.follow_min_norm)?;
        if self.finish_search > MAX_FINISH_SEARCH {
            let got = self.finish_search;
            return Err((
                "finish_search",
                format!("must be at most {MAX_FINISH_SEARCH} env steps (a lattice of (2n+1)^3 nodes per search), got {got}"),
            ));
        }
        Ok(())
    }
}

const UNREACHED: u16 = u16::MAX;

/// A node the search may not enter (an obstacle too close, or the border), while it searches;
/// [`backward_search`] leaves it [`UNREACHED`].
const BLOCKED: u16 = u16::MAX - 1;

/// The 26 neighbours of a node of a padded `p x p x p` grid, as index offsets, in the order of
/// [`MOVES`] (so an offset's index names its move).
pub(crate) fn neighbour_offsets(p: usize) -> [isize; 26] {
    let p = p as isize;
    MOVES.map(|d| (d[0] as isize * p + d[1] as isize) * p + d[2] as isize)
}

/// Breadth-first search from `goals` over a padded `p x p x p` grid whose `cells` are
/// [`BLOCKED`], [`UNREACHED`] (free) or 0 (the goals): afterwards each cell holds its moves to
/// the nearest goal, or [`UNREACHED`]. One array and one comparison per neighbour, rather than a
/// free mask beside the distances: the comparison is the search's unpredictable branch, and it
/// was most of a solve (BFS distances do not depend on the visiting order, so the result is the
/// two-array search's, tested).
fn backward_search(mut cells: Vec<u16>, goals: Vec<u32>, p: usize) -> Vec<u16> {
    let offsets = neighbour_offsets(p);
    let mut queue = VecDeque::from(goals);
    while let Some(i) = queue.pop_front() {
        let i = i as usize;
        // Capped below BLOCKED, which no real grid comes near (a 101-node axis needs ~300 moves).
        let next = (cells[i] + 1).min(BLOCKED - 1);
        for off in offsets {
            let j = (i as isize + off) as usize;
            if cells[j] == UNREACHED {
                cells[j] = next;
                queue.push_back(j as u32);
            }
        }
    }
    for c in cells.iter_mut().filter(|c| **c == BLOCKED) {
        *c = UNREACHED;
    }
    cells
}

/// A candidate move: moves left from its end, the tip-goal distance there, its direction.
type Move = (u16, f64, [f64; SECTIONS]);

/// Nodes whose tip lies within this many metres beyond the goal radius keep only
/// `NEAR_GOAL_MARGIN` (when the node margin is larger).
const NEAR_GOAL: f64 = 0.02;
const NEAR_GOAL_MARGIN: f64 = 0.003;

/// The grid the oracle falls back to when a coarser one finds no way (1/m).
const FINEST_GRID: f64 = 0.1;

/// Env steps an episode keeps beyond the grid's way for the final approach: with
/// [`OracleConfig::fit_fallbacks`], a solve whose way from the start is longer than the step cap
/// less this does not fit ([`GridOracle::solve`]).
const FINISH_ALLOWANCE: u32 = 40;

/// The settings [`GridOracle::solve`] tries, in order: `cfg`, then where its margin is wider
/// than [`NEAR_GOAL_MARGIN`] that margin on the same grid. Then, with
/// [`OracleConfig::fit_fallbacks`], where the margin is wider than [`LAST_RESORT_MARGIN`], the
/// finest grid with that; without, on a grid coarser than [`FINEST_GRID`], the finest grid at
/// the near-goal margin. (On 500 held-out episodes each of easy and hard, the finest grid at the
/// near-goal margin fitted in none of the episodes that came to it, so with `fit_fallbacks` the
/// last resort takes its place rather than adding a second solve of 8.1M nodes.)
fn fallbacks(cfg: OracleConfig) -> Vec<OracleConfig> {
    let mut settings = vec![cfg];
    if cfg.node_margin > NEAR_GOAL_MARGIN {
        settings.push(OracleConfig { node_margin: NEAR_GOAL_MARGIN, ..cfg });
    }
    if cfg.fit_fallbacks && cfg.node_margin > LAST_RESORT_MARGIN {
        settings.push(OracleConfig { grid_step: cfg.grid_step.min(FINEST_GRID), node_margin: LAST_RESORT_MARGIN, ..cfg });
    } else if !cfg.fit_fallbacks && cfg.node_margin > NEAR_GOAL_MARGIN && cfg.grid_step > FINEST_GRID {
        settings.push(OracleConfig { grid_step: FINEST_GRID, node_margin: NEAR_GOAL_MARGIN, ..cfg });
    }
    settings
}

/// The node margin of the oracle's last solve, metres: 1 mm beyond the clearance its moves keep
/// between nodes ([`FINISH_CLEARANCE`]). Of easy's 100 held-out episodes (seed 1000000), 1000039
/// starts cut off from the goal at [`NEAR_GOAL_MARGIN`] on the finest grid but not at this
/// margin; without it the teacher went back and forth at the start for the whole episode.
const LAST_RESORT_MARGIN: f64 = 0.002;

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
    /// Searches the grid of `episode` (one backward BFS from every goal node). Where the node
    /// margin leaves the start cut off from every goal (a narrow gap), or with
    /// [`OracleConfig::fit_fallbacks`] its way is too long for the episode, it searches again
    /// with looser settings ([`fallbacks`]). The first whose way fits serves, else the one with
    /// the shortest way, so a wide margin never makes a solvable episode unsolvable.
    pub fn solve(env: &EnvConfig, episode: &Episode, cfg: OracleConfig) -> Self {
        Self::solve_first_fitting(env, episode, fallbacks(cfg))
    }

    /// [`GridOracle::solve`] for obstacles that move at `episode.velocities`: keeping clear of
    /// their paths over the next [`OracleConfig::sweep_time`] seconds too, where that leaves a way
    /// from `episode.q0`, else of the obstacles as they stand (with still obstacles or no sweep,
    /// `solve` itself). No finer grid for the swept obstacles: where they cut the robot off (one
    /// heading for it), the obstacles as they stand decide, and the finer grid is the dear solve.
    pub fn solve_moving(env: &EnvConfig, episode: &Episode, cfg: OracleConfig) -> Self {
        let swept = swept_obstacles(&episode.obstacles, &episode.velocities, cfg.sweep_time);
        // The caller's margin and the near-goal one, on the caller's grid.
        let narrowest = cfg.node_margin.min(NEAR_GOAL_MARGIN);
        let on_this_grid = fallbacks(cfg).into_iter().take_while(|c| c.grid_step == cfg.grid_step && c.node_margin >= narrowest);
        let ahead = (swept.len() > episode.obstacles.len())
            .then(|| Self::solve_first_fitting(env, &Episode { obstacles: swept, ..episode.clone() }, on_this_grid))
            .filter(|grid| grid.steps_from(&episode.q0).is_some());
        ahead.unwrap_or_else(|| Self::solve(env, episode, cfg))
    }

    /// The first solve of `settings` whose way from the start fits the episode (with
    /// `fit_fallbacks`, at most the step cap less [`FINISH_ALLOWANCE`] env steps; without, any
    /// way), else the one with the shortest way, the last when none has one. Each solve runs
    /// only when the ones before it do not fit.
    fn solve_first_fitting(env: &EnvConfig, episode: &Episode, settings: impl IntoIterator<Item = OracleConfig>) -> Self {
        let mut best: Option<(Option<u32>, Self)> = None;
        for cfg in settings {
            let fits = if cfg.fit_fallbacks { env.max_steps.saturating_sub(FINISH_ALLOWANCE) } else { u32::MAX };
            let grid = Self::solve_with_margin(env, episode, cfg);
            let steps = grid.steps_from(&episode.q0);
            if steps.is_some_and(|s| s <= fits) {
                return grid;
            }
            let shorter = |b: &Option<u32>| match (steps, b) {
                (Some(s), Some(b)) => s < *b,
                (Some(_), None) => true,
                (None, b) => b.is_none(),
            };
            if best.as_ref().is_none_or(|(b, _)| shorter(b)) {
                best = Some((steps, grid));
            }
        }
        best.expect("the settings start with the caller's own").1
    }

    fn solve_with_margin(env: &EnvConfig, episode: &Episode, cfg: OracleConfig) -> Self {
        let r = &env.robot;
        let n = ((r.k_max - r.k_min) / cfg.grid_step).round() as usize + 1;
        let p = n + 2;
        // Every cell starts blocked, the border included; clear nodes become free.
        let mut cells = vec![BLOCKED; p * p * p];
        let mut goals = Vec::new();
        let test = node_test(env, episode, &cfg);
        let tips = node_tips(r, cfg.grid_step, n);
        let body = (env.collision == CollisionMode::Body).then(|| BodyRows::new(env, cfg.grid_step, n));
        for a in 0..n {
            for b in 0..n {
                let row = body.as_ref().map(|rows| rows.row(&test, a, b));
                for c in 0..n {
                    let q = node_q(r.k_min, cfg.grid_step, a, b, c);
                    let tip = tips.as_ref().map_or_else(|| forward(&q, &r.section_lengths).point(), |t| t[(a * n + b) * n + c]);
                    let node = body.as_ref().zip(row.as_ref()).map(|(rows, row)| rows.node(row, c));
                    let (clear, goal) = test.classify(&q, &tip, node.as_ref());
                    let i = ((a + 1) * p + (b + 1)) * p + (c + 1);
                    // A goal node is clear (`classify`).
                    if goal {
                        cells[i] = 0;
                        goals.push(i as u32);
                    } else if clear {
                        cells[i] = UNREACHED;
                    }
                }
            }
        }
        let dist = backward_search(cells, goals, p);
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
    /// or where no move leads anywhere, the [`finishing_action`] (a one-step search).
    pub fn action(&self, env: &Env) -> [f32; SECTIONS] {
        self.action_following(env, None)
    }

    /// [`GridOracle::action`], or with `learner` (the learner's action at this state) and
    /// `follow_learner` set, the near-best move closest to it.
    pub fn action_following(&self, env: &Env, learner: Option<[f32; SECTIONS]>) -> [f32; SECTIONS] {
        self.action_searching(env, learner, true)
    }

    /// Whether `env`'s state is in the final approach: at a goal node, or within
    /// `approach_radius` of the goal.
    fn approaching(&self, env: &Env) -> bool {
        env.error() <= self.cfg.approach_radius || self.dist[self.nearest(env.q())] == 0
    }

    /// The way in over the lattice of whole env steps ([`OracleConfig::finish_search`]), when
    /// it is on and `env` is in the final approach.
    fn finish_plan(&self, env: &Env) -> Option<Vec<[f32; SECTIONS]>> {
        self.searches_the_lattice(env).then(|| crate::oracle_finish::finish_plan(env, self.cfg.finish_search as usize)).flatten()
    }

    /// Whether the final approach at `env`'s state searches the lattice: `finish_search` is on
    /// and the state is in the final approach.
    fn searches_the_lattice(&self, env: &Env) -> bool {
        self.cfg.finish_search > 0 && self.approaching(env)
    }

    /// [`GridOracle::action_following`]; `search`: whether the final approach may search the
    /// lattice (off where the caller found it holds no way in).
    fn action_searching(&self, env: &Env, learner: Option<[f32; SECTIONS]>, search: bool) -> [f32; SECTIONS] {
        if search {
            if let Some(plan) = self.finish_plan(env) {
                return plan[0];
            }
        }
        let q = *env.q();
        let cfg = env.config();
        let r = &cfg.robot;
        let goal = env.episode().goal;
        let obstacles = env.obstacles();
        let here = self.dist[self.nearest(&q)];
        let follow = match (self.cfg.follow_learner, learner) {
            (Some(slack), Some(a)) => unit(a, self.cfg.follow_min_norm).map(|a| (slack, a)),
            _ => None,
        };
        let mut best: Option<Move> = None;
        // Off the free grid (the node margin blocks the nearest node), look up to three grid
        // steps out for the way back onto it.
        let reach = if here == UNREACHED { 3 } else { 1 };
        if env.error() > self.cfg.approach_radius && here != 0 {
            for steps in 1..=reach {
                let mut options = Vec::new();
                for dir in MOVES {
                    let len = steps as f64 * self.cfg.grid_step;
                    let end: Curvatures = std::array::from_fn(|s| (q[s] + dir[s] * len).clamp(r.k_min, r.k_max));
                    let d = self.dist[self.nearest(&end)];
                    if d == UNREACHED {
                        continue;
                    }
                    let e = distance(&forward(&end, &r.section_lengths).point(), &goal);
                    options.push((d, e, dir));
                }
                // The search checks nodes, not the way between them: refuse a move whose
                // first grid step would touch an obstacle.
                options.sort_by(|x, y| (x.0, x.1).partial_cmp(&(y.0, y.1)).unwrap_or(std::cmp::Ordering::Equal));
                best = match follow {
                    None => options.into_iter().find(|(_, _, dir)| self.move_is_clear(cfg, obstacles, &q, dir)),
                    Some((slack, a)) => {
                        let clear: Vec<_> = options.into_iter().filter(|(_, _, dir)| self.move_is_clear(cfg, obstacles, &q, dir)).collect();
                        let fewest = clear.first().map(|o| o.0);
                        fewest
                            .and_then(|f| {
                                let near_best =
                                    clear.into_iter().filter(|o| o.0 <= f.saturating_add(slack) && (here == UNREACHED || o.0 < here));
                                // Highest cosine with the learner's action; the sort above breaks ties.
                                near_best.fold(None, |acc: Option<(Move, f64)>, o| {
                                    let c = cosine(&o.2, &a);
                                    match acc {
                                        Some((_, bc)) if bc >= c - 1e-9 => acc,
                                        _ => Some((o, c)),
                                    }
                                })
                            })
                            .map(|(o, _)| o)
                    }
                };
                if best.is_some() {
                    break;
                }
            }
        }
        match best {
            Some((d, _, dir)) if here == UNREACHED || d < here => dir.map(|v| v as f32),
            _ if here == 0 || env.error() <= self.cfg.approach_radius => finishing_action(env, self.cfg.make_room),
            // No move parallel to the grid is clear: head for a nearby node instead, which
            // removes the offset from the grid that brought the robot this close.
            // Pressed against an obstacle with nowhere to go: back away; otherwise close in.
            _ => self.steer_to_node(env, here).unwrap_or_else(|| {
                if clearance(env.config(), env.obstacles(), env.q()) < self.cfg.node_margin {
                    escape_action(env)
                } else {
                    finishing_action(env, self.cfg.make_room)
                }
            }),
        }
    }

    /// Toward the best node within two grid steps of the nearest one (fewest moves left, then
    /// the tip's distance to the goal) whose straight way from `q` is clear, at the full rate
    /// along the largest curvature change. `None` when no such node improves on `here`.
    fn steer_to_node(&self, env: &Env, here: u16) -> Option<[f32; SECTIONS]> {
        let q = *env.q();
        let cfg = env.config();
        let r = &cfg.robot;
        let max_step = r.kdot_max * r.dt;
        let goal = env.episode().goal;
        let p = self.n + 2;
        let centre = self.nearest(&q);
        let (ca, cb, cc) = (centre / (p * p), (centre / p) % p, centre % p);
        let mut options = Vec::new();
        for da in -2..=2isize {
            for db in -2..=2isize {
                for dc in -2..=2isize {
                    let (a, b, c) = (ca as isize + da, cb as isize + db, cc as isize + dc);
                    if [a, b, c].iter().any(|&v| v < 1 || v > self.n as isize) {
                        continue;
                    }
                    let i = ((a as usize * p) + b as usize) * p + c as usize;
                    let d = self.dist[i];
                    if d == UNREACHED || (here != UNREACHED && d >= here) {
                        continue;
                    }
                    // Indices here count the border node; the grid's own start at 0.
                    let node = node_q(self.k_min, self.cfg.grid_step, a as usize - 1, b as usize - 1, c as usize - 1);
                    let e = distance(&forward(&node, &r.section_lengths).point(), &goal);
                    options.push((d, e, node));
                }
            }
        }
        options.sort_by(|x, y| (x.0, x.1).partial_cmp(&(y.0, y.1)).unwrap_or(std::cmp::Ordering::Equal));
        options.into_iter().find_map(|(_, _, node)| {
            let delta: [f64; SECTIONS] = std::array::from_fn(|s| node[s] - q[s]);
            let span = delta.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if span < 1e-9 {
                return None;
            }
            let steps = (span / max_step).ceil() as usize;
            let clear = (1..=steps).all(|i| {
                let t = (i as f64 / steps as f64).min(1.0);
                let qi: Curvatures = std::array::from_fn(|s| q[s] + delta[s] * t);
                clearance(cfg, env.obstacles(), &qi) > FINISH_CLEARANCE
            });
            clear.then(|| delta.map(|v| (v / span) as f32))
        })
    }

    /// The mean of the next `horizon` actions of [`GridOracle::action`] along its own path from
    /// `env`'s state (fewer when the episode ends first).
    pub fn smoothed_action(&self, env: &Env) -> [f32; SECTIONS] {
        self.smoothed_action_following(env, None)
    }

    /// [`GridOracle::smoothed_action`] with every action of the look-ahead following `learner`
    /// (see [`OracleConfig::follow_learner`]), so the mean stays on the learner's side.
    pub fn smoothed_action_following(&self, env: &Env, learner: Option<[f32; SECTIONS]>) -> [f32; SECTIONS] {
        // In the final approach with a way in over the lattice, the look-ahead is that way's
        // next moves (one search, not one per step); where it has none, no step searches again.
        let horizon = self.cfg.horizon.max(1) as usize;
        let searching = self.searches_the_lattice(env);
        if searching {
            if let Some(plan) = crate::oracle_finish::finish_plan(env, self.cfg.finish_search as usize) {
                return mean_action(&plan[..plan.len().min(horizon)]);
            }
        }
        // This state's search is settled above (no way in, or none to search for).
        let first = self.action_searching(env, learner, false);
        let mut ahead = vec![first];
        let mut sim = env.clone();
        while ahead.len() < horizon {
            match sim.step(&ahead[ahead.len() - 1]) {
                Ok(out) if !out.status.done() => {}
                _ => break,
            }
            ahead.push(self.action_searching(&sim, learner, !searching));
        }
        mean_action(&ahead)
    }

    /// Whether following `dir` at the full rate for one grid step keeps every checked point
    /// beyond `d_col` at each env step on the way.
    fn move_is_clear(&self, cfg: &EnvConfig, obstacles: &[Point], q: &Curvatures, dir: &[f64; SECTIONS]) -> bool {
        let r = &cfg.robot;
        let step = r.kdot_max * r.dt;
        let n = self.env_steps_per_move.ceil() as usize;
        (1..=n).all(|i| {
            let qi: Curvatures = std::array::from_fn(|s| (q[s] + dir[s] * step * i as f64).clamp(r.k_min, r.k_max));
            clearance(cfg, obstacles, &qi) > FINISH_CLEARANCE
        })
    }
}

/// The mean of `actions` (not empty), summed in f64.
fn mean_action(actions: &[[f32; SECTIONS]]) -> [f32; SECTIONS] {
    let n = actions.len() as f64;
    std::array::from_fn(|s| (actions.iter().map(|a| a[s] as f64).sum::<f64>() / n) as f32)
}

/// `v` scaled to unit length, or `None` when it is no longer than `min_norm`.
fn unit(v: [f32; SECTIONS], min_norm: f64) -> Option<[f64; SECTIONS]> {
    let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    (n > min_norm.max(1e-9)).then(|| v.map(|x| x as f64 / n))
}

/// Cosine of the angle between `dir` and the unit vector `unit`.
fn cosine(dir: &[f64; SECTIONS], unit: &[f64; SECTIONS]) -> f64 {
    let n = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
    dir.iter().zip(unit).map(|(d, u)| d * u).sum::<f64>() / n
}

/// Clearance the finishing step and the grid moves keep beyond `d_col`, metres.
pub(crate) const FINISH_CLEARANCE: f64 = 0.001;

/// The node test of one solve. Goals may lie 1 cm from an obstacle's edge (the scenario rule),
/// where the full margin would leave no goal node, so near the goal the margin shrinks.
fn node_test<'a>(env: &'a EnvConfig, episode: &'a Episode, cfg: &OracleConfig) -> NodeTest<'a> {
    let goal_radius = env.goal_tolerance.max(cfg.goal_radius);
    NodeTest {
        env,
        obstacles: &episode.obstacles,
        goal: episode.goal,
        goal_radius,
        near_goal_radius: goal_radius + NEAR_GOAL,
        margin: cfg.node_margin,
        near_goal_margin: cfg.node_margin.min(NEAR_GOAL_MARGIN),
    }
}

/// The closest any checked point (the tip, or the backbone with body collision) of `q` comes to
/// an obstacle, less `d_col`: negative means a collision.
pub(crate) fn clearance(env: &EnvConfig, obstacles: &[Point], q: &Curvatures) -> f64 {
    let r = &env.robot;
    let nearest = |p: &Point| obstacles.iter().map(|o| distance(p, o)).fold(f64::INFINITY, f64::min);
    let d = match env.collision {
        CollisionMode::Tip => nearest(&forward(q, &r.section_lengths).point()),
        CollisionMode::Body => {
            backbone(q, &r.section_lengths, env.body_points_per_section).iter().map(nearest).fold(f64::INFINITY, f64::min)
        }
    };
    d - env.d_col()
}

/// Where no clear grid move leads on (the robot is close to an obstacle): of the 26 directions
/// at the full rate, the one that gains the most clearance in one env step, ties broken by the
/// tip-goal distance.
fn escape_action(env: &Env) -> [f32; SECTIONS] {
    let q = *env.q();
    let cfg = env.config();
    let r = &cfg.robot;
    let max_step = r.kdot_max * r.dt;
    let goal = env.episode().goal;
    let mut best: Option<(f64, f64, [f64; SECTIONS])> = None;
    for m in MOVES {
        let next: Curvatures = std::array::from_fn(|s| (q[s] + m[s] * max_step).clamp(r.k_min, r.k_max));
        let c = clearance(cfg, env.obstacles(), &next);
        let e = distance(&forward(&next, &r.section_lengths).point(), &goal);
        if best.is_none_or(|(bc, be, _)| (-c, e) < (-bc, be)) {
            best = Some((c, e, m));
        }
    }
    best.map_or([0.0; SECTIONS], |(_, _, a)| a.map(|v| v as f32))
}

/// The final approach (near the goal): of the damped
/// least-squares step and the 26 directions at full, half and quarter rate, the one that brings
/// the tip closest to the goal in one env step while keeping clear of the obstacles. A search
/// over steps, unlike the least-squares step alone, keeps going where the Jacobian is nearly
/// singular (a goal near the edge of the workspace). `make_room`: see [`OracleConfig::make_room`].
pub fn finishing_action(env: &Env, make_room: bool) -> [f32; SECTIONS] {
    let q = *env.q();
    let cfg = env.config();
    let r = &cfg.robot;
    let goal = env.episode().goal;
    let max_step = r.kdot_max * r.dt;
    let tip = env.tip();
    let jac = jacobian(&q, &r.section_lengths);
    let dls = rate_limited_action(damped_inverse(&jac, [goal[0] - tip[0], goal[1] - tip[1]], 0.003), max_step);
    // The self-motion direction (tip fixed to first order): the cross product of the
    // Jacobian's position rows, at the full rate.
    let n = [
        jac[0][1] * jac[1][2] - jac[0][2] * jac[1][1],
        jac[0][2] * jac[1][0] - jac[0][0] * jac[1][2],
        jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0],
    ];
    let n_peak = n.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    let null = n.map(|v| v / n_peak);
    let candidates: Vec<[f64; SECTIONS]> = std::iter::once(dls)
        .chain([1.0, 0.5, 0.25].into_iter().flat_map(|s| MOVES.map(|m| m.map(|v| v * s))))
        .chain([null, null.map(|v| -v)])
        .collect();
    let e_now = env.error();
    // (unsafe, error, room to the nearest curvature limit, clearance, action) per candidate.
    let scored: Vec<_> = candidates
        .iter()
        .map(|a| {
            let next: Curvatures = std::array::from_fn(|s| (q[s] + a[s] * max_step).clamp(r.k_min, r.k_max));
            let clear = clearance(cfg, env.obstacles(), &next);
            let e = distance(&forward(&next, &r.section_lengths).point(), &goal);
            let room = next.iter().fold(f64::INFINITY, |m, k| m.min((k - r.k_min).min(r.k_max - k)));
            (clear <= FINISH_CLEARANCE, e, room, clear, *a)
        })
        .collect();
    // Safe candidates first, then the smaller error.
    let best = scored.iter().min_by(|x, y| (x.0, x.1).partial_cmp(&(y.0, y.1)).unwrap_or(std::cmp::Ordering::Equal));
    if let Some(b) = best.filter(|b| b.0 || b.1 < e_now - STALL) {
        return b.4.map(|v| v as f32);
    }
    // Stalled: any safe move that keeps the error, the self-motion among them. Against an
    // obstacle (a step would close in, but only an unsafe one) and with `make_room`, toward more
    // clearance, so the body makes room for the next step in. Otherwise (a singular Jacobian, a
    // curvature at its limit) toward more room from the curvature limits. (Neither rescues a
    // goal node on the wrong side of a limit; nothing local does.)
    let blocked = make_room && scored.iter().any(|c| c.0 && c.1 < e_now - STALL);
    let gain = |c: &(bool, f64, f64, f64, [f64; SECTIONS])| if blocked { c.3 } else { c.2 };
    scored
        .iter()
        .filter(|c| !c.0 && c.1 <= e_now + STALL)
        .max_by(|x, y| gain(x).partial_cmp(&gain(y)).unwrap_or(std::cmp::Ordering::Equal))
        .map_or([0.0; SECTIONS], |c| c.4.map(|v| v as f32))
}

/// Error change per step, metres, below which the final approach counts as stalled.
const STALL: f64 = 1e-5;

/// The 26 grid moves: each curvature -1, 0 or +1 grid steps, not all zero.
pub(crate) const MOVES: [[f64; SECTIONS]; 26] = {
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
/// goal) and follows it; with moving obstacles it solves again whenever one has moved
/// [`OracleConfig::replan_distance`] since the last solve.
#[derive(Default)]
pub struct OracleController {
    cfg: OracleConfig,
    /// One solved grid per environment slot of the batch, with the episode it belongs to.
    solved: Vec<Option<Solved>>,
    /// Per slot, the grids of episodes it has not reached yet, solving on other threads
    /// ([`Self::solve_ahead`]), oldest first.
    ahead: Vec<VecDeque<Ahead>>,
    /// Fresh solves that a grid solved ahead served.
    served_ahead: u64,
}

/// A grid being solved on another thread for an episode a slot will run.
struct Ahead {
    episode: Episode,
    solving: std::thread::JoinHandle<GridOracle>,
}

impl Ahead {
    /// Whether `env` is at the start of this episode: the state its grid was solved from.
    fn starts(&self, env: &Env) -> bool {
        &self.episode == env.episode() && env.q() == &self.episode.q0 && env.obstacles() == self.episode.obstacles.as_slice()
    }
}

/// Largest gap between the points that stand for one swept obstacle, metres. Discs of radius
/// `d_col` (2.5 cm) whose centres are 1 cm apart cover the capsule between them to within 0.5 mm.
const SWEEP_SPACING: f64 = 0.01;
const MAX_SWEEP_POINTS: usize = 64;

/// `obstacles` and, for each that moves, points along its path over the next `seconds` at its
/// velocity, at most [`SWEEP_SPACING`] apart. The bounding box's reflections are left out: the
/// box lies beyond the robot's reach (`moving_bounds_hold_the_workspace`), so a reflected path
/// point could only matter where no node is.
fn swept_obstacles(obstacles: &[Point], velocities: &[Point], seconds: f64) -> Vec<Point> {
    let mut points = obstacles.to_vec();
    for (o, v) in obstacles.iter().zip(velocities) {
        let travel = seconds * v[0].hypot(v[1]);
        // Bounded, so a fast obstacle or a long sweep costs at most that many points (wider gaps).
        let n = ((travel / SWEEP_SPACING).ceil() as usize).min(MAX_SWEEP_POINTS);
        points.extend((1..=n).map(|i| {
            let t = seconds * i as f64 / n as f64;
            [o[0] + v[0] * t, o[1] + v[1] * t]
        }));
    }
    points
}

/// A grid solved for one episode, with the obstacle centres it was solved for.
struct Solved {
    episode: Episode,
    obstacles: Vec<Point>,
    grid: GridOracle,
}

impl Solved {
    fn new(env: &Env, cfg: OracleConfig) -> Self {
        let grid = if env.velocities().is_empty() {
            GridOracle::solve(env.config(), env.episode(), cfg)
        } else {
            // The episode as it stands: obstacles where they are, starting from here.
            let now = Episode {
                q0: *env.q(),
                obstacles: env.obstacles().to_vec(),
                velocities: env.velocities().to_vec(),
                ..env.episode().clone()
            };
            GridOracle::solve_moving(env.config(), &now, cfg)
        };
        Self::from_grid(env, grid)
    }

    /// `grid`, solved for `env`'s episode as it stands now (in place or ahead).
    fn from_grid(env: &Env, grid: GridOracle) -> Self {
        Self { episode: env.episode().clone(), obstacles: env.obstacles().to_vec(), grid }
    }

    fn serves(&self, env: &Env, replan_distance: f64) -> bool {
        &self.episode == env.episode() && self.obstacles.iter().zip(env.obstacles()).all(|(a, b)| distance(a, b) < replan_distance)
    }
}

impl OracleController {
    /// A controller with these parameters.
    pub fn new(cfg: OracleConfig) -> Self {
        Self { cfg, solved: Vec::new(), ahead: Vec::new(), served_ahead: 0 }
    }

    /// How many episodes started on a grid solved ahead.
    pub fn served_ahead(&self) -> u64 {
        self.served_ahead
    }

    /// Starts solving the grid of `episode`, which `slot` will run later, on another thread. The
    /// label call that meets the episode at its start takes that grid instead of solving it
    /// there: the same pure function of the episode and the config, so every label is the one
    /// it would have been. A training worker knows its instances' next episodes in advance
    /// (their seeds are a fixed sequence), so the solve, most of a labelling worker's time,
    /// runs beside the episode before it.
    pub fn solve_ahead(&mut self, slot: usize, env: &EnvConfig, episode: Episode) {
        if self.ahead.len() <= slot {
            self.ahead.resize_with(slot + 1, VecDeque::new);
        }
        let (cfg, env, of) = (self.cfg, env.clone(), episode.clone());
        // `solve_moving`, as the episode's first label call would solve it in place.
        let solving = std::thread::spawn(move || GridOracle::solve_moving(&env, &of, cfg));
        self.ahead[slot].push_back(Ahead { episode, solving });
    }

    /// Drops every grid solving ahead (a worker restored from a checkpoint runs other episodes).
    pub fn forget_ahead(&mut self) {
        self.ahead.clear();
    }

    /// The grid for `slot`'s fresh solve at `env`: one solved ahead for this episode's start,
    /// else solved here. Grids queued for episodes before this one are dropped.
    fn fresh(&mut self, slot: usize, env: &Env) -> Solved {
        let Some(k) = self.ahead.get(slot).and_then(|queue| queue.iter().position(|a| a.starts(env))) else {
            return Solved::new(env, self.cfg);
        };
        let a = self.ahead[slot].drain(..=k).next_back().expect("the position was found above");
        // A panic in the solve resurfaces here, as it would have solving in place.
        let grid = a.solving.join().unwrap_or_else(|e| std::panic::resume_unwind(e));
        self.served_ahead += 1;
        Solved::from_grid(env, grid)
    }
}

impl Controller for OracleController {
    fn act_batch(&mut self, envs: &[&Env], _obs: &[f32], actions: &mut [f32]) {
        self.label_batch(envs, None, actions);
    }
}

impl OracleController {
    /// Its actions for `envs`, as labels for a learner that took `learner` there (one row per
    /// env; used when `follow_learner` is set, see [`OracleConfig::follow_learner`]), each
    /// within the action range [-1, 1].
    pub fn label_batch(&mut self, envs: &[&Env], learner: Option<&[f32]>, actions: &mut [f32]) {
        self.solved.resize_with(envs.len().max(self.solved.len()), || None);
        for (slot, (env, out)) in envs.iter().zip(actions.chunks_exact_mut(SECTIONS)).enumerate() {
            let serves = |solved: &Option<Solved>| matches!(solved, Some(s) if s.serves(env, self.cfg.replan_distance));
            if !serves(&self.solved[slot]) {
                // A batch whose finished episodes drop out (an evaluation) shifts its envs to
                // lower slots: take the grid this env's episode already has, rather than solve
                // it again at every shift.
                match (0..self.solved.len()).find(|&k| k != slot && serves(&self.solved[k])) {
                    Some(k) => self.solved.swap(slot, k),
                    None => self.solved[slot] = Some(self.fresh(slot, env)),
                }
            }
            let grid = &self.solved[slot].as_ref().expect("solved above").grid;
            let own = learner.map(|a| std::array::from_fn(|s| a[slot * SECTIONS + s]));
            for (o, v) in out.iter_mut().zip(grid.smoothed_action_following(env, own)) {
                *o = v.clamp(-1.0, 1.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioRegistry;
    use rand::{Rng, SeedableRng};

    /// The search as it was written first: a free mask beside the distances.
    fn two_array_search(free: &[bool], goals: &[usize], p: usize) -> Vec<u16> {
        let mut dist = vec![UNREACHED; p * p * p];
        let mut queue: VecDeque<usize> = goals.iter().copied().collect();
        for &g in goals {
            dist[g] = 0;
        }
        while let Some(i) = queue.pop_front() {
            for off in neighbour_offsets(p) {
                let j = (i as isize + off) as usize;
                if free[j] && dist[j] == UNREACHED {
                    dist[j] = dist[i] + 1;
                    queue.push_back(j);
                }
            }
        }
        dist
    }

    #[test]
    fn the_one_array_search_gives_the_two_array_distances() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (n, density, goal_count) in [(6, 0.9, 1), (12, 0.7, 3), (20, 0.5, 5), (20, 0.35, 2), (30, 0.8, 0)] {
            let p = n + 2;
            let interior = |i: usize| {
                let (a, b, c) = (i / (p * p), (i / p) % p, i % p);
                [a, b, c].iter().all(|&x| x >= 1 && x <= n)
            };
            let free: Vec<bool> = (0..p * p * p).map(|i| interior(i) && rng.random_bool(density)).collect();
            let open: Vec<usize> = (0..p * p * p).filter(|&i| free[i]).collect();
            let goals: Vec<usize> = (0..goal_count)
                .map(|_| open[rng.random_range(0..open.len())])
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect();
            let mut cells: Vec<u16> = free.iter().map(|&f| if f { UNREACHED } else { BLOCKED }).collect();
            for &g in &goals {
                cells[g] = 0;
            }
            let want = two_array_search(&free, &goals, p);
            let got = backward_search(cells, goals.iter().map(|&g| g as u32).collect(), p);
            assert_eq!(got, want, "n {n} density {density}");
            let reached = got.iter().filter(|&&d| d != UNREACHED).count();
            assert!(goal_count == 0 || reached > goals.len(), "n {n}: the search went somewhere ({reached} reached)");
        }
    }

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

    /// The demonstrator settings DAgger trains with (`configs/dagger-oracle-margin.toml`): a
    /// coarse grid, a 1 cm node margin. It must not collide, and must succeed on nearly every
    /// episode of a fixed set (the 100-episode figures are in docs/learner.md).
    #[test]
    fn the_wide_margin_demonstrator_succeeds_without_collision() {
        {
            let oc = OracleConfig { grid_step: 0.2, goal_radius: 0.01, node_margin: 0.01, ..OracleConfig::default() };
            let cfg = EnvConfig::default();
            let mut successes = 0;
            let seeds = 12u64;
            for seed in 0..seeds {
                let scenario = if seed % 2 == 0 { "easy" } else { "hard" };
                let mut env = Env::new(cfg.clone(), ScenarioRegistry::default().get(scenario).unwrap().clone(), 5_000 + seed).unwrap();
                let grid = GridOracle::solve(&cfg, env.episode(), oc);
                let status = follow_grid(&grid, &mut env);
                assert_ne!(status, crate::env::Status::Collision, "{scenario} seed {}", 5_000 + seed);
                successes += (status == crate::env::Status::Success) as usize;
            }
            assert!(successes >= 11, "{successes} of {seeds} episodes succeeded");
        }
    }

    /// A teacher that follows its learner's route choice must still lead to the goal, however
    /// bad the learner: here one that always wants the opposite of the plain label. Every label
    /// is a near-best move that makes progress, so the episode still ends at the goal, and the
    /// labels do differ from the plain ones (the option changes something).
    #[test]
    fn labels_that_follow_a_contrary_learner_still_lead_to_the_goal_without_collision() {
        let oc = OracleConfig { grid_step: 0.2, goal_radius: 0.01, node_margin: 0.01, follow_learner: Some(1), ..OracleConfig::default() };
        let cfg = EnvConfig::default();
        let (mut successes, mut differing) = (0, 0);
        for seed in 0..6u64 {
            let scenario = if seed % 2 == 0 { "medium" } else { "hard" };
            let mut env = Env::new(cfg.clone(), ScenarioRegistry::default().get(scenario).unwrap().clone(), 7_000 + seed).unwrap();
            let grid = GridOracle::solve(&cfg, env.episode(), oc);
            let status = loop {
                let plain = grid.action(&env);
                let followed = grid.action_following(&env, Some(plain.map(|v| -v)));
                differing += (followed != plain) as usize;
                assert_eq!(grid.action_following(&env, None), plain, "no learner action: the plain rule");
                let out = env.step(&followed).unwrap();
                if out.status.done() {
                    break out.status;
                }
            };
            assert_ne!(status, crate::env::Status::Collision, "{scenario} seed {}", 7_000 + seed);
            successes += (status == crate::env::Status::Success) as usize;
        }
        assert!(successes >= 5, "{successes} of 6 episodes succeeded");
        assert!(differing > 0, "following the learner never changed a label");
    }

    /// Two whole-body episodes of easy where the plain final approach stalls 6 mm from the goal,
    /// a backbone point against an obstacle: making room first (`make_room`) reaches the goal.
    #[test]
    fn making_room_finishes_where_the_plain_final_approach_stalls_against_the_body() {
        let cfg = EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() };
        let easy = ScenarioRegistry::default().get("easy").unwrap().clone();
        for seed in [1_000_073, 1_000_097] {
            let mut ends = Vec::new();
            for make_room in [false, true] {
                let oc = OracleConfig {
                    grid_step: 0.2,
                    goal_radius: 0.01,
                    node_margin: 0.003,
                    horizon: 8,
                    make_room,
                    ..OracleConfig::default()
                };
                let mut env = Env::new(cfg.clone(), easy.clone(), seed).unwrap();
                let grid = GridOracle::solve(&cfg, env.episode(), oc);
                let status = loop {
                    let out = env.step(&grid.smoothed_action(&env)).unwrap();
                    if out.status.done() {
                        break out.status;
                    }
                };
                ends.push((status, env.error()));
            }
            let (plain, room) = (ends[0], ends[1]);
            assert!(plain.0 == crate::env::Status::Truncated && plain.1 < 0.007, "seed {seed}: plain {plain:?}");
            assert_eq!(room.0, crate::env::Status::Success, "seed {seed}: making room {room:?}");
        }
    }

    /// `follow_min_norm` is where following starts: a learner action shorter than it gets the
    /// plain label, a longer one the label its direction gets at any length.
    #[test]
    fn a_learner_action_shorter_than_follow_min_norm_gets_the_plain_label() {
        let oc = OracleConfig {
            grid_step: 0.2,
            goal_radius: 0.01,
            node_margin: 0.01,
            follow_learner: Some(1),
            follow_min_norm: 0.5,
            ..OracleConfig::default()
        };
        let cfg = EnvConfig::default();
        let mut env = Env::new(cfg.clone(), ScenarioRegistry::default().get("hard").unwrap().clone(), 7_001).unwrap();
        let grid = GridOracle::solve(&cfg, env.episode(), oc);
        let mut differing = 0;
        for _ in 0..200 {
            let plain = grid.action(&env);
            let norm = plain.iter().map(|v| v * v).sum::<f32>().sqrt();
            let contrary = |len: f32| plain.map(|v| -v * len / norm);
            assert_eq!(grid.action_following(&env, Some(contrary(0.45))), plain, "below the norm: the plain rule");
            let followed = grid.action_following(&env, Some(contrary(0.55)));
            assert_eq!(grid.action_following(&env, Some(contrary(1.7))), followed, "above it, only the direction counts");
            differing += (followed != plain) as usize;
            if env.step(&plain).unwrap().status.done() {
                break;
            }
        }
        assert!(differing > 0, "following the learner never changed a label");
    }

    /// Steps `env` with `grid`'s action until the episode ends; its end status.
    fn follow_grid(grid: &GridOracle, env: &mut Env) -> crate::env::Status {
        loop {
            let out = env.step(&grid.action(env)).unwrap();
            if out.status.done() {
                return out.status;
            }
        }
    }

    /// Runs the oracle controller over `seeds` of `scenario`: (successes, collisions, solves,
    /// steps of each episode).
    fn control(scenario: &crate::Scenario, oc: OracleConfig, seeds: std::ops::Range<u64>) -> (usize, usize, usize, Vec<u32>) {
        let cfg = EnvConfig::default();
        let mut ctrl = OracleController::new(oc);
        let (mut successes, mut collisions, mut solves, mut steps) = (0, 0, 0, Vec::new());
        for seed in seeds {
            let mut env = Env::new(cfg.clone(), scenario.clone(), seed).unwrap();
            let status = loop {
                let mut a = [0.0; SECTIONS];
                let before = ctrl.solved.first().and_then(|s| s.as_ref()).map(|s| s.obstacles.clone());
                ctrl.act_batch(&[&env], &[], &mut a);
                let after = ctrl.solved[0].as_ref().map(|s| s.obstacles.clone());
                solves += usize::from(before != after);
                let out = env.step(&a).unwrap();
                if out.status.done() {
                    break out.status;
                }
            };
            successes += usize::from(status == crate::env::Status::Success);
            collisions += usize::from(status == crate::env::Status::Collision);
            steps.push(if status == crate::env::Status::Success { env.steps() } else { u32::MAX });
        }
        (successes, collisions, solves, steps)
    }

    /// With obstacles at 1-2 cm/s ([`fast_hard`]), the controller that
    /// solves again as they move reaches the goal without a collision, and sooner than the same
    /// controller solving once per episode, whose path goes round where the obstacles were.
    #[test]
    fn solving_again_as_obstacles_move_finds_shorter_ways_without_collision() {
        let fast = fast_hard();
        let oc = fast_teacher(0.0);
        let seeds = 0..16;
        let (successes, collisions, solves, steps) = control(&fast, oc, seeds.clone());
        let once = control(&fast, OracleConfig { replan_distance: 1e9, ..oc }, seeds.clone());
        assert_eq!(once.2, 16, "one solve per episode");
        assert!(solves > 2 * 16, "it solved again within episodes ({solves} solves)");
        assert_eq!(collisions, 0, "{successes} successes");
        assert!(successes >= 14 && successes >= once.0, "{successes} of 16, against {} solving once", once.0);
        let both: Vec<(u32, u32)> =
            steps.iter().zip(&once.3).filter(|(a, b)| **a < u32::MAX && **b < u32::MAX).map(|(a, b)| (*a, *b)).collect();
        let (again, single) = both.iter().fold((0, 0), |(x, y), (a, b)| (x + a, y + b));
        assert!((again as f64) < 0.9 * single as f64, "steps on the episodes both solve: {again} against {single}");
    }

    /// DAgger's teacher (`configs/dagger-moving.toml`: the 0.2 grid, solving again after 1 cm of
    /// motion), keeping off the obstacles' next `sweep_time` seconds of travel.
    fn fast_teacher(sweep_time: f64) -> OracleConfig {
        OracleConfig { grid_step: 0.2, goal_radius: 0.01, node_margin: 0.01, replan_distance: 0.01, sweep_time, ..OracleConfig::default() }
    }

    /// Obstacles at 1-2 cm/s, twice the built-in scenarios' top speed.
    fn fast_hard() -> crate::Scenario {
        let hard = ScenarioRegistry::default().get("hard-moving").unwrap().clone();
        crate::Scenario { motion: Some(crate::scenario::Motion { speed: [0.01, 0.02], ..crate::scenario::BUILTIN_MOTION }), ..hard }
    }

    #[test]
    fn a_swept_obstacle_is_its_path_ahead_at_most_one_spacing_apart() {
        let obstacles = [[0.1, 0.2], [0.0, 0.05], [0.2, 0.1]];
        let velocities = [[0.006, -0.008], [0.0, 0.0], [-0.3, 0.0]];
        assert_eq!(swept_obstacles(&obstacles, &velocities, 0.0), obstacles, "no time, no sweep");
        assert_eq!(swept_obstacles(&obstacles, &[], 3.0), obstacles, "still obstacles, no sweep");
        let swept = swept_obstacles(&obstacles, &velocities, 3.0);
        assert_eq!(&swept[..3], &obstacles, "the obstacles come first, where they are");
        // The first sweeps 3 cm in three points; the still one none; the fast one 90 cm in at
        // most MAX_SWEEP_POINTS.
        let (first, fast) = (&swept[3..6], &swept[6..]);
        assert_eq!(fast.len(), MAX_SWEEP_POINTS);
        for (o, v, path) in [(obstacles[0], velocities[0], first), (obstacles[2], velocities[2], fast)] {
            let end = path.last().unwrap();
            assert!(distance(end, &[o[0] + 3.0 * v[0], o[1] + 3.0 * v[1]]) < 1e-12, "ends where it will be in 3 s: {end:?}");
            let gaps: Vec<f64> = std::iter::once(&o).chain(path).zip(path).map(|(a, b)| distance(a, b)).collect();
            let spacing = if path.len() == MAX_SWEEP_POINTS { 0.9 / MAX_SWEEP_POINTS as f64 } else { SWEEP_SPACING };
            assert!(gaps.iter().all(|g| (g - gaps[0]).abs() < 1e-12 && *g <= spacing + 1e-12), "{gaps:?}");
        }
    }

    /// Every node a swept solve can reach keeps `d_col` plus the near-goal margin from each
    /// obstacle's path over the sweep (less the 0.5 mm the spacing can cut off the capsule),
    /// where the solve of the obstacles as they stand reaches nodes on that path.
    #[test]
    fn a_swept_solve_keeps_its_nodes_off_the_obstacles_paths_ahead() {
        let (scenario, cfg) = (fast_hard(), EnvConfig::default());
        let oc = fast_teacher(2.0);
        let r = &cfg.robot;
        let mut swept_solves = 0;
        for seed in 0..6 {
            let env = Env::new(cfg.clone(), scenario.clone(), seed).unwrap();
            let swept = Solved::new(&env, oc).grid;
            let plain = Solved::new(&env, OracleConfig { sweep_time: 0.0, ..oc }).grid;
            if swept.dist == plain.dist {
                continue; // fell back: no way from the start clear of the paths
            }
            swept_solves += 1;
            // Within the capsule of `d_col` plus the near-goal margin round an obstacle's path.
            let on_path = |q: &Curvatures| {
                let tip = forward(q, &r.section_lengths).point();
                env.obstacles().iter().zip(env.velocities()).any(|(o, v)| {
                    let end = [o[0] + v[0] * oc.sweep_time, o[1] + v[1] * oc.sweep_time];
                    let (dx, dy) = (end[0] - o[0], end[1] - o[1]);
                    let t = (((tip[0] - o[0]) * dx + (tip[1] - o[1]) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
                    distance(&tip, &[o[0] + t * dx, o[1] + t * dy]) < cfg.d_col() + NEAR_GOAL_MARGIN - 5e-4
                })
            };
            let reached_on_path = |grid: &GridOracle| {
                let (n, p, mut count) = (grid.n, grid.n + 2, 0);
                for (a, b, c) in (0..n).flat_map(|a| (0..n).flat_map(move |b| (0..n).map(move |c| (a, b, c)))) {
                    let q = node_q(r.k_min, grid.cfg.grid_step, a, b, c);
                    count += usize::from(grid.dist[((a + 1) * p + (b + 1)) * p + (c + 1)] != UNREACHED && on_path(&q));
                }
                count
            };
            assert_eq!(reached_on_path(&swept), 0, "seed {seed}: a reachable node on an obstacle's path");
            assert!(reached_on_path(&plain) > 0, "seed {seed}: the plain solve reaches no node on the paths either");
        }
        assert!(swept_solves >= 4, "only {swept_solves} of 6 swept solves kept a way from the start");
    }

    /// A grid solved ahead for a moving episode is the swept one its first label call would
    /// solve in place, so a worker's labels do not depend on `solve_ahead`.
    #[test]
    fn a_moving_episode_solved_ahead_gets_the_swept_grid_it_would_solve_in_place() {
        let (scenario, cfg) = (fast_hard(), EnvConfig::default());
        let oc = fast_teacher(2.0);
        let mut swept_differs = 0;
        for seed in 0..3 {
            let env = Env::new(cfg.clone(), scenario.clone(), seed).unwrap();
            let (mut ahead, mut in_place) = (OracleController::new(oc), OracleController::new(oc));
            ahead.solve_ahead(0, &cfg, env.episode().clone());
            let (mut a, mut b) = ([0.0; SECTIONS], [0.0; SECTIONS]);
            ahead.label_batch(&[&env], None, &mut a);
            in_place.label_batch(&[&env], None, &mut b);
            assert_eq!(ahead.served_ahead(), 1, "seed {seed}: the grid solved ahead served the start");
            let grid = |c: &OracleController| c.solved[0].as_ref().unwrap().grid.dist.clone();
            assert!(grid(&ahead) == grid(&in_place) && a == b, "seed {seed}");
            swept_differs += usize::from(grid(&in_place) != GridOracle::solve(&cfg, env.episode(), oc).dist);
        }
        assert!(swept_differs > 0, "no episode's start was swept");
    }

    /// The teacher that keeps clear of the paths ahead still reaches the goal without collision
    /// where obstacles move at 1-2 cm/s, falling back to the obstacles as they stand wherever the
    /// paths leave it no way.
    #[test]
    fn a_teacher_that_keeps_off_the_paths_ahead_reaches_the_goal_without_collision() {
        let (successes, collisions, _, _) = control(&fast_hard(), fast_teacher(2.0), 0..16);
        assert_eq!(collisions, 0, "{successes} successes");
        assert!(successes >= 14, "{successes} of 16");
    }

    #[test]
    fn a_margin_that_cuts_the_start_off_falls_back_to_a_narrower_one() {
        // An obstacle 1 cm beyond d_col from the start tip: a 2 cm node margin blocks every node
        // near the start, so only the fallback finds a way.
        let cfg = EnvConfig::default();
        let env = Env::new(cfg.clone(), ScenarioRegistry::default().get("easy").unwrap().clone(), 3).unwrap();
        let mut episode = env.episode().clone();
        let tip = episode.start;
        episode.obstacles = vec![[tip[0] + cfg.d_col() + 0.01, tip[1]]];
        let oc = OracleConfig { grid_step: 0.2, goal_radius: 0.01, node_margin: 0.02, ..OracleConfig::default() };
        let wide_only = GridOracle::solve_with_margin(&cfg, &episode, oc);
        let grid = GridOracle::solve(&cfg, &episode, oc);
        assert!(wide_only.steps_from(&episode.q0).is_none(), "the test needs a start the wide margin cuts off");
        assert!(grid.steps_from(&episode.q0).is_some(), "the fallback finds a way");
    }

    #[test]
    fn the_fallbacks_loosen_the_margin_then_the_grid_and_never_tighten() {
        let settings = |cfg: OracleConfig| -> Vec<(f64, f64)> { fallbacks(cfg).iter().map(|c| (c.grid_step, c.node_margin)).collect() };
        let plain = OracleConfig { grid_step: 0.2, node_margin: 0.01, ..OracleConfig::default() };
        let fit = OracleConfig { fit_fallbacks: true, ..plain };
        assert_eq!(settings(plain), [(0.2, 0.01), (0.2, NEAR_GOAL_MARGIN), (FINEST_GRID, NEAR_GOAL_MARGIN)]);
        assert_eq!(settings(fit), [(0.2, 0.01), (0.2, NEAR_GOAL_MARGIN), (FINEST_GRID, LAST_RESORT_MARGIN)]);
        // The default grid and margin: nothing looser without `fit_fallbacks`, the last resort with.
        assert_eq!(settings(OracleConfig::default()), [(FINEST_GRID, NEAR_GOAL_MARGIN)]);
        let default_fit = OracleConfig { fit_fallbacks: true, ..OracleConfig::default() };
        assert_eq!(settings(default_fit), [(FINEST_GRID, NEAR_GOAL_MARGIN), (FINEST_GRID, LAST_RESORT_MARGIN)]);
        let tight = OracleConfig { node_margin: 0.001, fit_fallbacks: true, ..OracleConfig::default() };
        assert_eq!(fallbacks(tight), [tight], "a margin at or below the last resort's is never widened");
    }

    /// Two of easy's held-out episodes (docs/learner.md, session 47) where the 1 cm teacher
    /// timed out: 1000039 starts cut off from the goal on every grid at the near-goal margin,
    /// and 1000081's way at the teacher's own margin takes the whole episode. With
    /// `fit_fallbacks` the solve falls back to a way that fits, and the teacher follows it into
    /// the goal; without, both still time out.
    #[test]
    fn a_start_cut_off_or_too_far_at_the_usual_margins_gets_a_way_that_fits() {
        let cfg = EnvConfig::default();
        let easy = ScenarioRegistry::default().get("easy").unwrap().clone();
        let plain = OracleConfig { grid_step: 0.2, goal_radius: 0.01, node_margin: 0.01, ..OracleConfig::default() };
        let teacher = OracleConfig { fit_fallbacks: true, ..plain };
        let fits = cfg.max_steps - FINISH_ALLOWANCE;
        let usual = fallbacks(plain);
        for seed in [1_000_039, 1_000_081] {
            let mut env = Env::new(cfg.clone(), easy.clone(), seed).unwrap();
            let q0 = env.episode().q0;
            let steps_with = |c: &OracleConfig| GridOracle::solve_with_margin(&cfg, env.episode(), *c).steps_from(&q0);
            if seed == 1_000_039 {
                let cut_off: Vec<_> = usual.iter().map(steps_with).collect();
                assert_eq!(cut_off, [None, None, None], "seed {seed}: the test needs a start every plain setting cuts off");
            } else {
                let own = steps_with(&teacher);
                assert!(own.is_some_and(|s| s > fits), "seed {seed}: the test needs a way too long to fit, got {own:?}");
            }
            let grid = GridOracle::solve(&cfg, env.episode(), teacher);
            let steps = grid.steps_from(&q0);
            assert!(steps.is_some_and(|s| s <= fits), "seed {seed}: the solve's way takes {steps:?} steps, more than {fits}");
            let plain_env = &mut env.clone();
            assert_eq!(follow_grid(&grid, &mut env), crate::env::Status::Success, "seed {seed}: the teacher after {} steps", env.steps());
            let plain_grid = GridOracle::solve(&cfg, plain_env.episode(), plain);
            assert_eq!(follow_grid(&plain_grid, plain_env), crate::env::Status::Truncated, "seed {seed}: without fit_fallbacks");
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
