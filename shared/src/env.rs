//! One environment instance: reset from a seed, step with Gymnasium's terminated/truncated split
//! (`environment.md` sections 2, 5, 6).
//!
//! A step clips the action to `[-1, 1]^3`, integrates `q <- clip(q + kdot_max a dt)`, takes the
//! tip from exact forward kinematics, then tests collision (tip or body), success and the step cap
//! in that order: a step that both collides and reaches the goal is a collision.

use crate::config::{CollisionMode, EnvConfig};
use crate::episode::{generate, Episode};
use crate::error::{ConfigError, EnvError};
use crate::geometry::{distance, distance_squared, Point};
use crate::kinematics::{backbone_into, forward, Curvatures, SECTIONS};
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
}

/// A single simulated robot among the obstacles of one scenario.
#[derive(Debug, Clone)]
pub struct Env {
    cfg: EnvConfig,
    scenario: Scenario,
    layout: ObservationLayout,
    episode: Episode,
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
    /// the scenario's, since the observation size depends on it.
    pub fn reset_to(&mut self, episode: Episode) {
        debug_assert_eq!(episode.obstacles.len(), self.scenario.obstacle_count());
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
        EnvState { episode: self.episode.clone(), q: self.q, steps: self.steps, status: self.status, last_action: self.last_action }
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
        let initial_error = distance(&s.episode.start, &s.episode.goal);
        self.reset_to(s.episode);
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

    fn update_distances(&mut self) {
        for (d, c) in self.tip_distances.iter_mut().zip(&self.episode.obstacles) {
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
                for ((d, n), c) in self.contact_distances.iter_mut().zip(&mut self.nearest).zip(&self.episode.obstacles) {
                    let (at, d2) = self
                        .body
                        .iter()
                        .map(|p| distance_squared(p, c))
                        .enumerate()
                        .fold((0, f64::INFINITY), |best, (i, d2)| if d2 < best.1 { (i, d2) } else { best });
                    *d = d2.sqrt();
                    // Point `at` is the `(at % per + 1)`-th of `per` along section `at / per`.
                    let (section, part) = (at / per, (at % per + 1) as f64 / per as f64);
                    let arc = lengths[..section].iter().sum::<f64>() + part * lengths[section];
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
                obstacles: &self.episode.obstacles,
                tip_distances: &self.tip_distances,
                contact_distances: &self.contact_distances,
                nearest: &self.nearest,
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
    /// The current episode's definition.
    pub fn episode(&self) -> &Episode {
        &self.episode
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
