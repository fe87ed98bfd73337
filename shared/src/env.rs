//! One environment instance: reset from a seed, step with Gymnasium's terminated/truncated split
//! (`environment.md` sections 2, 5, 6).
//!
//! A step clips the action to `[-1, 1]^3`, integrates `q <- clip(q + kdot_max a dt)`, takes the
//! tip from exact forward kinematics, then tests collision (tip or body), success and the step cap
//! in that order: a step that both collides and reaches the goal is a collision.
//!
//! In a scenario with `motion`, every obstacle first moves by `v dt` in the same step, bouncing
//! off the walls of the scenario's box, and the tests see where it moved to.

use crate::config::{CollisionMode, EnvConfig};
use crate::episode::{generate, Episode};
use crate::error::{ConfigError, EnvError};
use crate::geometry::{distance, distance_squared, Point};
use crate::kinematics::{backbone_arc, backbone_into, forward, Curvatures, SECTIONS};
use crate::observation::{NearestPoint, ObservationInputs, ObservationLayout};
use crate::reward::{step_reward, RewardInputs};
use crate::scenario::Scenario;

/// How a step left the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    /// The episode goes on.
    Running,
    /// The tip reached the goal tolerance without collision (terminal).
    Success,
    /// A checked point came closer than `d_col` to an obstacle centre (terminal).
    Collision,
    /// The step cap was reached (truncation: bootstrap the value).
    Truncated,
}

impl Status {
    /// Terminal in the MDP sense: the bootstrap is masked.
    pub fn terminated(self) -> bool {
        matches!(self, Status::Success | Status::Collision)
    }
    /// Cut off by the step cap.
    pub fn truncated(self) -> bool {
        self == Status::Truncated
    }
    /// The episode is over either way.
    pub fn done(self) -> bool {
        self != Status::Running
    }
}

/// The result of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Reward of this step.
    pub reward: f64,
    /// How the step left the episode.
    pub status: Status,
}

/// The mutable state of an [`Env`], for checkpoints; everything else is derived from it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvState {
    /// The episode being run.
    pub episode: Episode,
    /// Current curvatures.
    pub q: Curvatures,
    /// Steps taken.
    pub steps: u32,
    /// Status after the last step.
    pub status: Status,
    /// Clipped action of the last step.
    pub last_action: [f32; SECTIONS],
    /// Where the obstacles are now, when they move (empty: where the episode placed them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<Point>,
    /// Their velocities now, when they move (a bounce flips a component).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub velocities: Vec<Point>,
}

/// A single simulated robot among the obstacles of one scenario.
#[derive(Debug, Clone)]
pub struct Env {
    cfg: EnvConfig,
    scenario: Scenario,
    layout: ObservationLayout,
    episode: Episode,
    /// Obstacle centres now: the episode's, moved in a scenario with motion.
    obstacles: Vec<Point>,
    /// Obstacle velocities now (empty: they do not move).
    velocities: Vec<Point>,
    q: Curvatures,
    tip: Point,
    error: f64,
    /// Tip-goal distance at the start, the reward's normaliser.
    initial_error: f64,
    steps: u32,
    status: Status,
    /// Tip-to-centre distance of each obstacle (observation).
    tip_distances: Vec<f64>,
    /// Distance of the nearest checked point to each obstacle (collision and penalty): the tip
    /// distances in tip mode, the nearest backbone point in body mode.
    contact_distances: Vec<f64>,
    /// The checked point nearest to each obstacle (the `body` observation).
    nearest: Vec<NearestPoint>,
    /// Scratch for backbone points in body mode, reused every step.
    body: Vec<Point>,
    last_action: [f32; SECTIONS],
}

impl Env {
    /// A new instance, reset to the episode of `seed`.
    pub fn new(cfg: EnvConfig, scenario: Scenario, seed: u64) -> Result<Self, EnvError> {
        cfg.validate().map_err(config_to_env)?;
        scenario.validate("scenario").map_err(config_to_env)?;
        let n = scenario.obstacle_count();
        if cfg.obstacle_slots > 0 && n > cfg.obstacle_slots {
            return Err(EnvError::InvalidConfig(format!(
                "scenario `{}` has {n} obstacles but env.obstacle_slots is {}; raise it to at least {n}",
                scenario.name, cfg.obstacle_slots
            )));
        }
        let episode = generate(&scenario, &cfg, seed)?;
        Ok(Self::with_episode(cfg, scenario, episode))
    }

    fn with_episode(cfg: EnvConfig, scenario: Scenario, episode: Episode) -> Self {
        let n = scenario.obstacle_count();
        let layout = ObservationLayout::new(&cfg, n);
        let body = Vec::with_capacity(SECTIONS * cfg.body_points_per_section);
        let mut env = Self {
            cfg,
            scenario,
            layout,
            episode: episode.clone(),
            obstacles: Vec::with_capacity(n),
            velocities: Vec::with_capacity(n),
            q: [0.0; SECTIONS],
            tip: [0.0; 2],
            error: 0.0,
            initial_error: 0.0,
            steps: 0,
            status: Status::Running,
            tip_distances: vec![0.0; n],
            contact_distances: vec![0.0; n],
            nearest: vec![NearestPoint::default(); n],
            body,
            last_action: [0.0; SECTIONS],
        };
        env.reset_to(episode);
        env
    }

    /// Starts the episode of `seed`.
    pub fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        let episode = generate(&self.scenario, &self.cfg, seed)?;
        self.reset_to(episode);
        Ok(())
    }

    /// Starts a given episode (for `Rollout` requests and replays). Its obstacle count must match
    /// the scenario's, since the observation size depends on it; without velocities its
    /// obstacles stay put, whatever the scenario's motion.
    pub fn reset_to(&mut self, episode: Episode) {
        debug_assert_eq!(episode.obstacles.len(), self.scenario.obstacle_count());
        debug_assert!(episode.velocities.is_empty() || episode.velocities.len() == episode.obstacles.len());
        self.obstacles.clone_from(&episode.obstacles);
        self.velocities.clone_from(&episode.velocities);
        if self.scenario.motion.is_none() {
            self.velocities.clear();
        }
        self.q = episode.q0;
        self.tip = forward(&self.q, &self.cfg.robot.section_lengths).point();
        self.error = distance(&self.tip, &episode.goal);
        self.initial_error = self.error;
        self.episode = episode;
        self.steps = 0;
        self.status = Status::Running;
        self.last_action = [0.0; SECTIONS];
        self.update_distances();
    }

    /// The state to checkpoint.
    pub fn state(&self) -> EnvState {
        let moving = !self.velocities.is_empty();
        EnvState {
            episode: self.episode.clone(),
            q: self.q,
            steps: self.steps,
            status: self.status,
            last_action: self.last_action,
            obstacles: if moving { self.obstacles.clone() } else { Vec::new() },
            velocities: self.velocities.clone(),
        }
    }

    /// Resumes from a checkpointed state; it must belong to this scenario (same obstacle count).
    pub fn restore(&mut self, s: EnvState) -> Result<(), EnvError> {
        if s.episode.obstacles.len() != self.scenario.obstacle_count() {
            return Err(EnvError::InvalidConfig(format!(
                "checkpointed episode has {} obstacles, scenario `{}` has {}",
                s.episode.obstacles.len(),
                self.scenario.name,
                self.scenario.obstacle_count()
            )));
        }
        let n = s.episode.obstacles.len();
        for (what, v) in [("velocities", &s.velocities), ("obstacles", &s.obstacles), ("episode velocities", &s.episode.velocities)] {
            if !v.is_empty() && v.len() != n {
                return Err(EnvError::InvalidConfig(format!("checkpointed state has {} {what} for {n} obstacles", v.len())));
            }
        }
        // Positions and velocities of moving obstacles are stored together, or not at all.
        if s.obstacles.is_empty() != s.velocities.is_empty() {
            return Err(EnvError::InvalidConfig(format!(
                "checkpointed state has {} obstacle positions but {} velocities",
                s.obstacles.len(),
                s.velocities.len()
            )));
        }
        let initial_error = distance(&s.episode.start, &s.episode.goal);
        self.reset_to(s.episode);
        if !s.velocities.is_empty() && self.scenario.motion.is_some() {
            self.obstacles = s.obstacles;
            self.velocities = s.velocities;
        }
        self.initial_error = initial_error;
        self.q = s.q;
        self.tip = forward(&self.q, &self.cfg.robot.section_lengths).point();
        self.error = distance(&self.tip, &self.episode.goal);
        self.steps = s.steps;
        self.status = s.status;
        self.last_action = s.last_action;
        self.update_distances();
        Ok(())
    }

    /// Applies one action (three curvature-rate commands in `[-1, 1]`; finite values outside are
    /// clipped, NaN or infinity is an error and changes nothing).
    pub fn step(&mut self, action: &[f32]) -> Result<StepOutcome, EnvError> {
        if action.len() != SECTIONS {
            return Err(EnvError::ActionSize { expected: SECTIONS, got: action.len() });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction { index, value });
        }
        if self.status.done() {
            return Err(EnvError::EpisodeOver);
        }
        let r = self.cfg.robot;
        self.move_obstacles();
        for i in 0..SECTIONS {
            let a = action[i].clamp(-1.0, 1.0);
            self.last_action[i] = a;
            self.q[i] = (self.q[i] + r.kdot_max * a as f64 * r.dt).clamp(r.k_min, r.k_max);
        }
        let error_before = self.error;
        self.tip = forward(&self.q, &r.section_lengths).point();
        self.error = distance(&self.tip, &self.episode.goal);
        self.steps += 1;
        self.update_distances();
        let d_col = self.cfg.d_col();
        let collision = self.contact_distances.iter().any(|&d| d < d_col);
        let success = !collision && self.error <= self.cfg.goal_tolerance;
        self.status = if collision {
            Status::Collision
        } else if success {
            Status::Success
        } else if self.steps >= self.cfg.max_steps {
            Status::Truncated
        } else {
            Status::Running
        };
        let reward = step_reward(
            &self.cfg.reward,
            &RewardInputs {
                error_before,
                error_after: self.error,
                initial_error: self.initial_error,
                obstacle_distances: &self.contact_distances,
                d_safe: self.cfg.d_safe(),
                dt: r.dt,
                success,
                collision,
            },
        );
        Ok(StepOutcome { reward, status: self.status })
    }

    /// Advances moving obstacles by one control period, reflecting them at the box walls.
    fn move_obstacles(&mut self) {
        let Some(motion) = &self.scenario.motion else { return };
        let dt = self.cfg.robot.dt;
        for (c, v) in self.obstacles.iter_mut().zip(&mut self.velocities) {
            for k in 0..2 {
                let [lo, hi] = motion.bounds[k];
                c[k] += v[k] * dt;
                if c[k] < lo {
                    c[k] = 2.0 * lo - c[k];
                    v[k] = v[k].abs();
                } else if c[k] > hi {
                    c[k] = 2.0 * hi - c[k];
                    v[k] = -v[k].abs();
                }
            }
        }
    }

    fn update_distances(&mut self) {
        for (d, c) in self.tip_distances.iter_mut().zip(&self.obstacles) {
            *d = distance(&self.tip, c);
        }
        match self.cfg.collision {
            CollisionMode::Tip => {
                self.contact_distances.copy_from_slice(&self.tip_distances);
                self.nearest.fill(NearestPoint { point: self.tip, arc: 1.0 });
            }
            CollisionMode::Body => {
                self.body.clear();
                let (lengths, per) = (&self.cfg.robot.section_lengths, self.cfg.body_points_per_section);
                backbone_into(&self.q, lengths, per, &mut self.body);
                for ((d, n), c) in self.contact_distances.iter_mut().zip(&mut self.nearest).zip(&self.obstacles) {
                    let (at, d2) = self
                        .body
                        .iter()
                        .map(|p| distance_squared(p, c))
                        .enumerate()
                        .fold((0, f64::INFINITY), |best, (i, d2)| if d2 < best.1 { (i, d2) } else { best });
                    *d = d2.sqrt();
                    let arc = backbone_arc(lengths, per, at);
                    *n = NearestPoint { point: self.body[at], arc: arc / lengths.iter().sum::<f64>() };
                }
            }
        }
    }

    /// Writes the current observation into `out` (length [`Self::obs_dim`]).
    pub fn observe(&self, out: &mut [f32]) {
        self.layout.write(
            &ObservationInputs {
                tip: self.tip,
                goal: self.episode.goal,
                q: &self.q,
                obstacles: &self.obstacles,
                velocities: &self.velocities,
                tip_distances: &self.tip_distances,
                contact_distances: &self.contact_distances,
                nearest: &self.nearest,
                last_action: self.last_action,
            },
            out,
        );
    }

    /// The current observation as a new vector.
    pub fn observation(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.obs_dim()];
        self.observe(&mut v);
        v
    }

    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.layout.dim()
    }
    /// Observation layout.
    pub fn layout(&self) -> &ObservationLayout {
        &self.layout
    }
    /// The configuration in force.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    /// The current episode's definition (its obstacles where they started).
    pub fn episode(&self) -> &Episode {
        &self.episode
    }
    /// Obstacle centres now (the episode's, unless they move).
    pub fn obstacles(&self) -> &[Point] {
        &self.obstacles
    }
    /// Obstacle velocities now, m/s (empty when they do not move).
    pub fn velocities(&self) -> &[Point] {
        &self.velocities
    }
    /// Current curvatures.
    pub fn q(&self) -> &Curvatures {
        &self.q
    }
    /// Current tip.
    pub fn tip(&self) -> Point {
        self.tip
    }
    /// Current tip-goal distance, metres.
    pub fn error(&self) -> f64 {
        self.error
    }
    /// Steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }
    /// Status after the last step.
    pub fn status(&self) -> Status {
        self.status
    }
    /// The clipped action of the last step.
    pub fn last_action(&self) -> [f32; SECTIONS] {
        self.last_action
    }
    /// The action the next step would apply for `action`: each component within [-1, 1] and,
    /// where a curvature is near its limit, only as far as the limit. Stepping with it moves the
    /// robot as stepping with `action` does; a teacher's label pushing past a limit says more than
    /// the robot can do.
    pub fn applied_action(&self, action: &[f32; SECTIONS]) -> [f32; SECTIONS] {
        let r = &self.cfg.robot;
        let max_step = r.kdot_max * r.dt;
        std::array::from_fn(|i| {
            let (low, high) = ((r.k_min - self.q[i]) / max_step, (r.k_max - self.q[i]) / max_step);
            (action[i].clamp(-1.0, 1.0) as f64).clamp(low.min(0.0), high.max(0.0)) as f32
        })
    }
    /// Least distance from a checked point to an obstacle surface (`d - r_obs`), metres;
    /// infinite without obstacles.
    pub fn clearance(&self) -> f64 {
        self.contact_distances.iter().fold(f64::INFINITY, |m, &d| m.min(d - self.cfg.r_obs))
    }
}

fn config_to_env(e: ConfigError) -> EnvError {
    EnvError::InvalidConfig(e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioRegistry;
    use proptest::prelude::*;

    fn env(name: &str, seed: u64) -> Env {
        Env::new(EnvConfig::default(), ScenarioRegistry::default().get(name).unwrap().clone(), seed).unwrap()
    }

    #[test]
    fn nearest_first_slots_are_the_scenario_slots_sorted_by_what_collides() {
        use crate::config::{ObservationPreset, ObstacleOrder};
        let hard = ScenarioRegistry::default().get("hard").unwrap().clone();
        for (collision, preset) in [(CollisionMode::Tip, ObservationPreset::Kinematic), (CollisionMode::Body, ObservationPreset::Body)] {
            let cfg = EnvConfig { collision, observation: preset, ..EnvConfig::default() };
            let sorted_cfg = EnvConfig { obstacle_order: ObstacleOrder::NearestFirst, ..cfg.clone() };
            let mut plain = Env::new(cfg, hard.clone(), 7).unwrap();
            let mut sorted = Env::new(sorted_cfg, hard.clone(), 7).unwrap();
            let mut reordered = 0;
            for seed in 0..20 {
                plain.reset(seed).unwrap();
                let episode = plain.episode().clone();
                // The scenario's order, sorted by what collides: the plain layout of that episode
                // must be the nearest-first layout of the original one.
                let mut by_distance: Vec<usize> = (0..episode.obstacles.len()).collect();
                by_distance.sort_by(|&a, &b| plain.contact_distances[a].total_cmp(&plain.contact_distances[b]));
                reordered += usize::from(by_distance.windows(2).any(|w| w[0] > w[1]));
                let mut permuted = episode.clone();
                permuted.obstacles = by_distance.iter().map(|&i| episode.obstacles[i]).collect();
                plain.reset_to(permuted);
                sorted.reset_to(episode.clone());
                assert_eq!(sorted.observation(), plain.observation(), "seed {seed}, {collision:?}");
                // Any order of the same obstacles gives the same nearest-first observation.
                let mut reversed = episode.clone();
                reversed.obstacles.reverse();
                let first = sorted.observation();
                sorted.reset_to(reversed);
                assert_eq!(sorted.observation(), first, "seed {seed}, {collision:?}");
            }
            assert!(reordered >= 5, "the cases must include episodes the sort reorders ({reordered} of 20)");
        }
    }

    /// A moving scenario in a small box, so that bounces happen within a short episode.
    fn in_a_box(name: &str, bounds: [[f64; 2]; 2]) -> Scenario {
        let s = ScenarioRegistry::default().get(name).unwrap().clone();
        Scenario { motion: Some(crate::scenario::Motion { speed: [0.05, 0.1], bounds }), ..s }
    }

    #[test]
    fn moving_obstacles_travel_straight_and_bounce_off_the_box_at_constant_speed() {
        let motion = crate::scenario::BUILTIN_MOTION;
        let bounds = motion.bounds;
        let cfg = EnvConfig::default();
        let mut bounces = 0;
        for seed in 0..40 {
            let mut e = Env::new(cfg.clone(), in_a_box("hard", bounds), seed).unwrap();
            let speeds: Vec<f64> = e.velocities().iter().map(|v| v[0].hypot(v[1])).collect();
            while !e.status().done() {
                let (before, v_before) = (e.obstacles().to_vec(), e.velocities().to_vec());
                e.step(&[0.0; SECTIONS]).unwrap();
                for (i, (c, v)) in e.obstacles().iter().zip(e.velocities()).enumerate() {
                    assert!(motion.holds(c), "seed {seed}: {c:?} left the box");
                    assert!((v[0].hypot(v[1]) - speeds[i]).abs() < 1e-12, "a bounce keeps the speed");
                    for k in 0..2 {
                        let straight = before[i][k] + v_before[i][k] * cfg.robot.dt;
                        if v[k] == v_before[i][k] {
                            assert!((c[k] - straight).abs() < 1e-12, "seed {seed}: off the straight line");
                        } else {
                            // Reflected: as far inside the wall as the straight step went past it.
                            let wall = if v[k] > 0.0 { bounds[k][0] } else { bounds[k][1] };
                            assert!((c[k] - wall + (straight - wall)).abs() < 1e-12, "seed {seed}: not a mirror image");
                            assert_eq!(v[k], -v_before[i][k]);
                            bounces += 1;
                        }
                    }
                }
                assert_eq!(e.obstacles().len(), 3);
            }
        }
        assert!(bounces >= 20, "{bounces} bounces");
    }

    #[test]
    fn a_moving_obstacle_can_run_into_a_robot_that_stands_still() {
        // Hand-made: an obstacle 3.1 cm from the tip heading straight at it.
        let s = in_a_box("easy", [[-1.0, 1.0], [-1.0, 1.0]]);
        let mut e = Env::new(EnvConfig::default(), s, 5).unwrap();
        let mut ep = e.episode().clone();
        let tip = e.tip();
        ep.obstacles = vec![[tip[0] + 0.031, tip[1]]];
        ep.velocities = vec![[-0.05, 0.0]];
        e.reset_to(ep);
        let mut status = Status::Running;
        for _ in 0..100 {
            status = e.step(&[0.0; SECTIONS]).unwrap().status;
            if status.done() {
                break;
            }
        }
        assert_eq!(status, Status::Collision);
        // 6 mm to close at 2.5 mm per step: the third step collides.
        assert_eq!(e.steps(), 3);
    }

    #[test]
    fn a_restored_moving_episode_continues_as_the_uninterrupted_one() {
        let s = in_a_box("medium", [[-0.1, 0.3], [-0.1, 0.3]]);
        let mut a = Env::new(EnvConfig::default(), s.clone(), 11).unwrap();
        let action = |t: u32| [0.3 * (t as f32 * 0.1).sin(), -0.2, 0.5];
        for t in 0..30 {
            a.step(&action(t)).unwrap();
        }
        let state = a.state();
        assert_eq!(state.obstacles, a.obstacles());
        assert_ne!(state.obstacles, state.episode.obstacles, "the obstacles have moved");
        let json = serde_json::to_string(&state).unwrap();
        let mut b = Env::new(EnvConfig::default(), s, 0).unwrap();
        b.restore(serde_json::from_str(&json).unwrap()).unwrap();
        for t in 30..60 {
            if a.status().done() {
                break;
            }
            assert_eq!(a.step(&action(t)).unwrap(), b.step(&action(t)).unwrap());
            assert_eq!((a.obstacles(), a.velocities(), a.observation()), (b.obstacles(), b.velocities(), b.observation()));
        }
        // A state of still obstacles stores no positions, so its JSON is what it was before motion.
        let still = env("medium", 11).state();
        assert!(still.obstacles.is_empty() && still.velocities.is_empty());
        assert!(!serde_json::to_string(&still).unwrap().contains("velocities"));
        // A state whose counts disagree is refused, not run.
        let mut bad = a.state();
        bad.velocities.pop();
        assert!(b.restore(bad).unwrap_err().to_string().contains("velocities"));
        let mut bad = a.state();
        bad.obstacles.clear();
        assert!(b.restore(bad).unwrap_err().to_string().contains("positions"));
    }

    #[test]
    fn observed_velocities_end_the_vector_and_follow_their_obstacle_slot() {
        use crate::config::{ObservationPreset, ObstacleOrder};
        let s = ScenarioRegistry::default().get("hard-moving").unwrap().clone();
        for order in [ObstacleOrder::Scenario, ObstacleOrder::NearestFirst] {
            let cfg = EnvConfig { observation: ObservationPreset::Kinematic, obstacle_order: order, ..EnvConfig::default() };
            let seeing = EnvConfig { observe_velocities: true, ..cfg.clone() };
            let (blind, mut e) = (Env::new(cfg, s.clone(), 3).unwrap(), Env::new(seeing.clone(), s.clone(), 3).unwrap());
            assert_eq!(e.obs_dim(), blind.obs_dim() + 6);
            assert_eq!(
                e.layout().field_names()[blind.obs_dim()..],
                ["vx_obs1/V", "vy_obs1/V", "vx_obs2/V", "vy_obs2/V", "vx_obs3/V", "vy_obs3/V"]
            );
            let (x, y) = (e.observation(), blind.observation());
            assert_eq!(x[..y.len()], y[..], "the other fields are unchanged");
            // Slot i's velocity belongs to the obstacle whose offset is in slot i.
            let tip = e.tip();
            let len = seeing.robot.total_length();
            for slot in 0..3 {
                let (dx, dy) = (x[7 + 3 * slot] as f64 * len + tip[0], x[8 + 3 * slot] as f64 * len + tip[1]);
                let i = e.obstacles().iter().position(|c| (c[0] - dx).abs() < 1e-6 && (c[1] - dy).abs() < 1e-6).unwrap();
                let v = e.velocities()[i];
                let got = &x[y.len() + 2 * slot..y.len() + 2 * slot + 2];
                assert_eq!(got, [(v[0] / 0.01) as f32, (v[1] / 0.01) as f32], "{order:?} slot {slot}");
            }
            // Without motion the fields are there, and zero.
            let still = ScenarioRegistry::default().get("hard").unwrap().clone();
            e = Env::new(seeing, still, 3).unwrap();
            assert!(e.observation()[y.len()..].iter().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn the_observed_last_action_is_the_clipped_action_of_the_last_step() {
        use crate::config::ObservationPreset;
        let s = ScenarioRegistry::default().get("easy").unwrap().clone();
        let cfg = EnvConfig { observation: ObservationPreset::Body, collision: CollisionMode::Body, ..EnvConfig::default() };
        let acting = EnvConfig { observe_last_action: true, ..cfg.clone() };
        let (mut blind, mut e) = (Env::new(cfg, s.clone(), 5).unwrap(), Env::new(acting, s, 5).unwrap());
        assert_eq!(e.layout().field_names()[blind.obs_dim()..], ["last_action_1", "last_action_2", "last_action_3"]);
        assert_eq!(e.observation()[blind.obs_dim()..], [0.0; SECTIONS], "nothing was done yet");
        for a in [[0.5, -2.0, 0.25], [-1.0, 0.0, 3.0]] {
            e.step(&a).unwrap();
            blind.step(&a).unwrap();
            let (x, y) = (e.observation(), blind.observation());
            assert_eq!(x[..y.len()], y[..], "the other fields are unchanged");
            assert_eq!(x[y.len()..], a.map(|v: f32| v.clamp(-1.0, 1.0)));
        }
        e.reset(6).unwrap();
        assert_eq!(e.observation()[blind.obs_dim()..], [0.0; SECTIONS], "a reset clears it");
    }

    #[test]
    fn bad_actions_are_errors_that_change_nothing() {
        let mut e = env("easy", 1);
        let before = (*e.q(), e.steps());
        assert_eq!(e.step(&[0.0, 0.0]), Err(EnvError::ActionSize { expected: 3, got: 2 }));
        assert!(matches!(e.step(&[0.0, f32::NAN, 0.0]), Err(EnvError::NonFiniteAction { index: 1, .. })));
        assert!(matches!(e.step(&[f32::INFINITY, 0.0, 0.0]), Err(EnvError::NonFiniteAction { index: 0, .. })));
        assert_eq!((*e.q(), e.steps()), before);
    }

    #[test]
    fn out_of_range_actions_are_clipped_to_the_rate_limit() {
        let mut e = env("free", 3);
        let q0 = *e.q();
        e.step(&[5.0, -5.0, 0.5]).unwrap();
        let dq: Vec<f64> = (0..3).map(|i| e.q()[i] - q0[i]).collect();
        let limit = 1.0 * 0.05;
        for (i, want) in [limit, -limit, 0.5 * limit].iter().enumerate() {
            let inside = (e.q()[i] - 16.0).abs() < 1e-12 || (e.q()[i] + 4.0).abs() < 1e-12;
            assert!(inside || (dq[i] - want).abs() < 1e-9, "section {i}: dq {}", dq[i]);
        }
        assert_eq!(e.last_action(), [1.0, -1.0, 0.5]);
    }

    #[test]
    fn the_applied_action_moves_the_robot_as_the_action_does() {
        let r = EnvConfig::default().robot;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
        let mut limited = 0;
        for seed in 0..40 {
            let mut e = env("free", seed);
            // Drive one curvature against a limit, then compare random actions both ways.
            let push = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 1.0, -1.0]][seed as usize % 4];
            for _ in 0..rand::Rng::random_range(&mut rng, 0..400) {
                if e.status().done() {
                    break;
                }
                e.step(&push).unwrap();
            }
            if e.status().done() {
                continue;
            }
            let action: [f32; 3] = std::array::from_fn(|_| rand::Rng::random_range(&mut rng, -1.5f32..1.5));
            let applied = e.applied_action(&action);
            assert!(applied.iter().all(|a| (-1.0..=1.0).contains(a)), "{applied:?}");
            limited += applied.iter().zip(&action).filter(|(a, b)| a.abs() < b.abs().min(1.0) - 1e-6).count();
            let (mut direct, mut via) = (e.clone(), e.clone());
            direct.step(&action).unwrap();
            via.step(&applied).unwrap();
            for i in 0..3 {
                assert!((direct.q()[i] - via.q()[i]).abs() < 1e-6, "seed {seed} section {i}: {:?} vs {:?}", direct.q(), via.q());
                assert!((r.k_min..=r.k_max).contains(&via.q()[i]));
            }
        }
        // Some cases had a curvature at a limit, so the check saw the limit applied.
        assert!(limited >= 5, "only {limited} components were limited");
    }

    #[test]
    fn the_step_cap_truncates_and_does_not_terminate() {
        let cfg = EnvConfig { max_steps: 3, ..EnvConfig::default() };
        let mut e = Env::new(cfg, ScenarioRegistry::default().get("free").unwrap().clone(), 5).unwrap();
        let mut last = None;
        for _ in 0..3 {
            last = Some(e.step(&[0.0, 0.0, 0.0]).unwrap());
        }
        let s = last.unwrap().status;
        assert!(s.truncated() && !s.terminated());
        assert_eq!(e.step(&[0.0; 3]), Err(EnvError::EpisodeOver));
    }

    #[test]
    fn driving_into_an_obstacle_is_a_terminal_collision_with_its_penalty() {
        // Put an obstacle right where the first step lands the tip.
        let mut e = env("easy", 11);
        let mut probe = e.clone();
        probe.step(&[1.0, 1.0, 1.0]).unwrap();
        let mut ep = e.episode().clone();
        ep.obstacles[0] = [probe.tip()[0] + 0.01, probe.tip()[1]];
        e.reset_to(ep);
        let out = e.step(&[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(out.status, Status::Collision);
        assert!(out.status.terminated());
        assert!(out.reward < -99.0, "collision penalty 100 applies: {}", out.reward);
    }

    #[test]
    fn reaching_the_goal_is_a_terminal_success_with_its_bonus() {
        let mut e = env("free", 2);
        let mut ep = e.episode().clone();
        // A goal exactly one step away along the all-ones action.
        let mut probe = e.clone();
        probe.step(&[1.0, 1.0, 1.0]).unwrap();
        ep.goal = probe.tip();
        e.reset_to(ep);
        let out = e.step(&[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(out.status, Status::Success);
        assert!(out.reward > 9.0);
    }

    #[test]
    fn body_collision_sees_an_obstacle_the_tip_misses() {
        let mut tip_env = env("easy", 4);
        let cfg = EnvConfig { collision: CollisionMode::Body, ..EnvConfig::default() };
        let mut body_env = Env::new(cfg, ScenarioRegistry::default().get("easy").unwrap().clone(), 4).unwrap();
        // An obstacle on the middle of the backbone, far from the tip.
        let mid = crate::kinematics::backbone(tip_env.q(), &[0.1; 3], 10)[12];
        for e in [&mut tip_env, &mut body_env] {
            let mut ep = e.episode().clone();
            ep.obstacles[0] = mid;
            e.reset_to(ep);
        }
        assert_eq!(tip_env.step(&[0.0; 3]).unwrap().status, Status::Running);
        assert_eq!(body_env.step(&[0.0; 3]).unwrap().status, Status::Collision);
    }

    /// The `body` observation names the backbone point nearest each obstacle: on an obstacle
    /// centred on the 12th backbone point (the 2nd of 10 on section 2) its offset is zero, its
    /// clearance `-d_col / L` and its arc position 0.4; with tip collision the point is the tip.
    #[test]
    fn the_body_observation_gives_the_backbone_point_nearest_each_obstacle() {
        let easy = ScenarioRegistry::default().get("easy").unwrap().clone();
        let make = |collision| {
            let cfg = EnvConfig { collision, observation: crate::ObservationPreset::Body, ..EnvConfig::default() };
            Env::new(cfg, easy.clone(), 4).unwrap()
        };
        let (mut body_env, mut tip_env) = (make(CollisionMode::Body), make(CollisionMode::Tip));
        let mid = crate::kinematics::backbone(body_env.q(), &[0.1; 3], 10)[12];
        for e in [&mut body_env, &mut tip_env] {
            let mut ep = e.episode().clone();
            ep.obstacles[0] = mid;
            e.reset_to(ep);
        }
        let (l, d_col) = (0.3, body_env.config().d_col());
        let names = body_env.layout.field_names();
        assert_eq!(names.len(), body_env.obs_dim());
        let at = names.iter().position(|n| n == "(x_obs1-x_near1)/L").unwrap();
        let obs = body_env.observation();
        assert!(obs[at].abs() < 1e-6 && obs[at + 1].abs() < 1e-6, "{:?}", &obs[at..]);
        assert!((obs[at + 2] as f64 + d_col / l).abs() < 1e-6, "{:?}", &obs[at..]);
        assert!((obs[at + 3] - 0.4).abs() < 1e-6, "{:?}", &obs[at..]);
        let obs = tip_env.observation();
        let tip = tip_env.tip();
        assert!((obs[at] as f64 - (mid[0] - tip[0]) / l).abs() < 1e-6 && obs[at + 3] == 1.0, "{:?}", &obs[at..]);
    }

    proptest! {
        #[test]
        fn curvatures_never_leave_their_limits(seed in 0u64..1000, actions in proptest::collection::vec(proptest::array::uniform3(-1e6f32..1e6f32), 1..400)) {
            let cfg = EnvConfig { max_steps: 10_000, ..EnvConfig::default() };
            let mut e = Env::new(cfg, ScenarioRegistry::default().get("free").unwrap().clone(), seed).unwrap();
            for (t, a) in actions.iter().enumerate() {
                let out = e.step(a).unwrap();
                for k in e.q() {
                    prop_assert!((-4.0..=16.0).contains(k), "k = {k}");
                }
                // An episode can end at the goal on the way; keep driving a fresh one.
                if out.status.done() {
                    e.reset(seed + 1 + t as u64).unwrap();
                }
            }
        }
    }
}
