//! The environment's configuration: every constant of `environment.md` is a field here with its
//! default, and nothing else in the simulator hard-codes one.
//!
//! Files deserialize into these structs with unknown fields refused; [`EnvConfig::validate`] then
//! checks ranges and relations and names the offending field.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::kinematics::SECTIONS;

/// The robot and its control loop (`environment.md` sections 1-2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Section arc lengths in metres.
    pub section_lengths: [f64; SECTIONS],
    /// Lowest curvature in 1/m (the authors' earlier code; the paper gives none).
    pub k_min: f64,
    /// Highest curvature in 1/m.
    pub k_max: f64,
    /// Curvature rate at action 1.0, in 1/m/s.
    pub kdot_max: f64,
    /// Control period in seconds.
    pub dt: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self { section_lengths: [0.1, 0.1, 0.1], k_min: -4.0, k_max: 16.0, kdot_max: 1.0, dt: 0.05 }
    }
}

impl RobotConfig {
    /// Total backbone length in metres; the observation's position scale.
    pub fn total_length(&self) -> f64 {
        self.section_lengths.iter().sum()
    }
}

/// Which points are tested against obstacles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CollisionMode {
    /// Only the tip (the paper's setting, eq. 7).
    #[default]
    Tip,
    /// Points along the whole backbone (the paper's future work).
    Body,
}

/// The order of the observation's per-obstacle slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ObstacleOrder {
    /// The scenario's own order (`hard`: the obstacle placed across the approach first).
    #[default]
    Scenario,
    /// Nearest first, by the distance that collides (the tip's, or the body's with body
    /// collision); ties keep the scenario's order. Slot 1 is then always the obstacle that
    /// matters most, so a network's weights for it serve every obstacle that comes close, and
    /// the observation no longer depends on the order the obstacles were generated in.
    NearestFirst,
}

/// The observation layout (`environment.md` section 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationPreset {
    /// `[x, y, x_goal, y_goal, d_1 .. d_N]`, eq. 10 as written, unscaled. The default until
    /// another preset measurably beats it in the default learner (`environment.md` section 4).
    #[default]
    Paper,
    /// Scaled positions, goal offset, curvatures and per-obstacle offsets and clearances.
    Rich,
    /// `rich` plus kinematic features: the damped least-squares action that moves the tip toward
    /// the goal, and for each obstacle the one that moves it straight away. Both are functions of
    /// the state (curvatures, goal, obstacles) that an MLP would otherwise have to learn.
    Kinematic,
    /// `kinematic` plus, per obstacle, where the robot's body comes nearest to it: the offset from
    /// that backbone point to the centre, its clearance and its position along the robot. For
    /// whole-body collision, where the tip's distances no longer say what collides.
    Body,
    /// `body` plus, per obstacle, the damped least-squares action that moves that nearest backbone
    /// point straight away from it: the tip's away action of `kinematic`, for whatever part of the
    /// body is closest. Where the body, not the tip, is about to touch, the tip's away action can
    /// point the wrong way.
    BodyAway,
}

/// Parameters of the `kinematic` observation features.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// Tip displacement in metres the features ask for (goal direction, capped at the distance).
    pub step_length: f64,
    /// Damping of the least-squares inverse, m^2.
    pub damping: f64,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self { step_length: 0.002, damping: 0.003 }
    }
}

/// Reward weights (`environment.md` section 5, paper eq. 12-17). The reward is
/// `-w_goal e/e0 + w_progress (e_prev - e)/e0 - w_time dt + proximity - obstacle + terminal`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Weight of the normalised goal distance, eq. 13.
    pub goal_weight: f64,
    /// Weight of the normalised progress, eq. 14 (positive: progress is rewarded).
    pub progress_weight: f64,
    /// Time penalty per second of episode, eq. 15 (charged as `time_weight * dt` per step).
    pub time_weight: f64,
    /// Radius in metres inside which the proximity bonus is paid, eq. 17.
    pub proximity_radius: f64,
    /// Slope of the proximity bonus `w (radius - e)`, eq. 17.
    pub proximity_weight: f64,
    /// Weight of the obstacle penalty `w (1 - d / d_safe)`, eq. 16.
    pub obstacle_weight: f64,
    /// Penalty radius in metres; `None` means `d_col` (the paper uses one radius for both).
    pub d_safe: Option<f64>,
    /// Floor in metres on the normaliser `e0` of eq. 13-14, so a short start cannot inflate the
    /// goal term; 0 keeps the paper's literal normaliser.
    pub e0_floor: f64,
    /// Paid once on success. Must beat hovering: about best step reward / (1 - gamma).
    pub success_bonus: f64,
    /// Charged once on collision. Must outweigh the discounted cost of staying alive.
    pub collision_penalty: f64,
}

impl Default for RewardConfig {
    /// The project's default: the paper's terms with the spec's two traps defused and a penalty
    /// zone wider than the collision radius.
    fn default() -> Self {
        Self {
            goal_weight: 1.0,
            progress_weight: 2.0,
            time_weight: 0.1,
            proximity_radius: 0.02,
            proximity_weight: 5.0,
            obstacle_weight: 2.0,
            d_safe: Some(0.05),
            e0_floor: 0.05,
            success_bonus: 10.0,
            collision_penalty: 100.0,
        }
    }
}

impl RewardConfig {
    /// The paper's terms read literally: penalty radius `d_col`, no floor, no terminal terms.
    pub fn paper() -> Self {
        Self { d_safe: None, e0_floor: 0.0, success_bonus: 0.0, collision_penalty: 0.0, ..Self::default() }
    }
}

/// Bounds on the rejection sampling of episodes (`environment.md` section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GenerationConfig {
    /// Goals are redrawn while the goal is closer than this to the start tip, in metres.
    pub min_goal_distance: f64,
    /// Extra distance in metres, beyond `d_col`, every obstacle centre keeps from the start tip and
    /// the goal.
    pub placement_clearance: f64,
    /// Draws of one obstacle before the goal is redrawn.
    pub obstacle_tries: u32,
    /// Goals drawn for one start before the start is redrawn.
    pub goal_tries: u32,
    /// Starts drawn before generation gives up with an error (only an impossible custom scenario
    /// gets there).
    pub start_tries: u32,
}

impl Default for GenerationConfig {
    fn default() -> Self {
        Self { min_goal_distance: 0.02, placement_clearance: 0.01, obstacle_tries: 200, goal_tries: 50, start_tries: 200 }
    }
}

/// The most obstacle slots an observation may have (an exported actor's obstacle count is found
/// by trying layouts up to this size).
pub const MAX_OBSTACLE_SLOTS: usize = 64;

/// Everything the simulator needs besides the scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// The robot and its control loop.
    pub robot: RobotConfig,
    /// Step cap; reaching it truncates (bootstraps), it does not terminate.
    pub max_steps: u32,
    /// Success radius in metres (the authors' code: 5 mm).
    pub goal_tolerance: f64,
    /// Obstacle radius in metres.
    pub r_obs: f64,
    /// Safety margin in metres; `d_col = r_obs + margin`.
    pub margin: f64,
    /// Tip-only or whole-body collision.
    pub collision: CollisionMode,
    /// Backbone points per section checked in body mode (the section tips included).
    pub body_points_per_section: usize,
    /// Observation layout.
    pub observation: ObservationPreset,
    /// Order of the observation's per-obstacle slots.
    pub obstacle_order: ObstacleOrder,
    /// Observation slots for obstacles; 0: one per obstacle of the scenario. Set, the layout has
    /// this many slots whatever the scenario, with one more field per slot (1: an obstacle is
    /// there, 0: the slot is empty and all its fields are 0), so one actor fits scenarios with
    /// different obstacle counts (at most this many).
    pub obstacle_slots: usize,
    /// Append each obstacle's velocity to the observation (`vx / velocity_scale`,
    /// `vy / velocity_scale`, per slot after every other field; zeros where obstacles stay put),
    /// for scenarios with moving obstacles.
    pub observe_velocities: bool,
    /// The speed, m/s, that an observed velocity component of 1 stands for.
    pub velocity_scale: f64,
    /// Append the clipped action of the last step (zeros after a reset), after the velocities: a
    /// reactive policy that sees which way it was going can keep going that way, where two ways
    /// round an obstacle are nearly as good and its labels pick either.
    pub observe_last_action: bool,
    /// Parameters of the `kinematic` observation's features.
    pub features: FeatureConfig,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Episode generation bounds.
    pub generation: GenerationConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            robot: RobotConfig::default(),
            max_steps: 500,
            goal_tolerance: 0.005,
            r_obs: 0.02,
            margin: 0.005,
            collision: CollisionMode::Tip,
            body_points_per_section: 10,
            observation: ObservationPreset::Paper,
            obstacle_order: ObstacleOrder::Scenario,
            obstacle_slots: 0,
            observe_velocities: false,
            velocity_scale: 0.01,
            observe_last_action: false,
            features: FeatureConfig::default(),
            reward: RewardConfig::default(),
            generation: GenerationConfig::default(),
        }
    }
}

impl EnvConfig {
    /// The paper's setting read literally: `paper` observation and reward, tip collision.
    pub fn paper() -> Self {
        Self { observation: ObservationPreset::Paper, reward: RewardConfig::paper(), ..Self::default() }
    }

    /// Collision distance `d_col = r_obs + margin` (eq. 7).
    pub fn d_col(&self) -> f64 {
        self.r_obs + self.margin
    }

    /// Penalty radius actually in force.
    pub fn d_safe(&self) -> f64 {
        self.reward.d_safe.unwrap_or_else(|| self.d_col())
    }

    /// Distance every obstacle centre keeps from the start tip and the goal.
    pub fn placement_distance(&self) -> f64 {
        self.d_col() + self.generation.placement_clearance
    }

    /// Parses a TOML document (an `[env]`-less body of this struct) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every range and relation; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        for (i, l) in r.section_lengths.iter().enumerate() {
            positive(&format!("robot.section_lengths[{i}]"), *l)?;
        }
        finite("robot.k_min", r.k_min)?;
        finite("robot.k_max", r.k_max)?;
        if r.k_min >= r.k_max {
            return Err(ConfigError::invalid("robot.k_max", format!("must exceed robot.k_min ({}), got {}", r.k_min, r.k_max)));
        }
        positive("robot.kdot_max", r.kdot_max)?;
        positive("robot.dt", r.dt)?;
        if self.max_steps == 0 {
            return Err(ConfigError::invalid("max_steps", "must be at least 1, got 0"));
        }
        positive("goal_tolerance", self.goal_tolerance)?;
        positive("r_obs", self.r_obs)?;
        non_negative("margin", self.margin)?;
        if self.collision == CollisionMode::Body && self.body_points_per_section == 0 {
            return Err(ConfigError::invalid("body_points_per_section", "must be at least 1 with collision = \"body\""));
        }
        positive("velocity_scale", self.velocity_scale)?;
        if self.obstacle_slots > MAX_OBSTACLE_SLOTS {
            return Err(ConfigError::invalid(
                "obstacle_slots",
                format!("must be at most {MAX_OBSTACLE_SLOTS}, got {}", self.obstacle_slots),
            ));
        }
        positive("features.step_length", self.features.step_length)?;
        positive("features.damping", self.features.damping)?;
        let w = &self.reward;
        for (name, v) in [
            ("reward.goal_weight", w.goal_weight),
            ("reward.progress_weight", w.progress_weight),
            ("reward.time_weight", w.time_weight),
            ("reward.proximity_weight", w.proximity_weight),
            ("reward.obstacle_weight", w.obstacle_weight),
            ("reward.e0_floor", w.e0_floor),
            ("reward.success_bonus", w.success_bonus),
            ("reward.collision_penalty", w.collision_penalty),
            ("reward.proximity_radius", w.proximity_radius),
        ] {
            non_negative(name, v)?;
        }
        if let Some(d) = w.d_safe {
            positive("reward.d_safe", d)?;
        }
        let g = &self.generation;
        non_negative("generation.min_goal_distance", g.min_goal_distance)?;
        non_negative("generation.placement_clearance", g.placement_clearance)?;
        for (name, v) in [
            ("generation.obstacle_tries", g.obstacle_tries),
            ("generation.goal_tries", g.goal_tries),
            ("generation.start_tries", g.start_tries),
        ] {
            if v == 0 {
                return Err(ConfigError::invalid(name, "must be at least 1, got 0"));
            }
        }
        Ok(())
    }
}

fn finite(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, format!("must be a finite number, got {v}")))
    }
}

fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, format!("must be greater than 0, got {v}")))
    }
}

fn non_negative(field: &str, v: f64) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, format!("must be 0 or more, got {v}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_match_the_spec() {
        let c = EnvConfig::default();
        c.validate().unwrap();
        assert_eq!(c.d_col(), 0.025);
        assert!((c.placement_distance() - 0.035).abs() < 1e-15);
        EnvConfig::paper().validate().unwrap();
        assert_eq!(EnvConfig::paper().d_safe(), 0.025);
    }

    #[test]
    fn a_partial_file_keeps_the_other_defaults() {
        let c = EnvConfig::from_toml_str("max_steps = 200\n[reward]\nsuccess_bonus = 20.0\n").unwrap();
        assert_eq!(c.max_steps, 200);
        assert_eq!(c.reward.success_bonus, 20.0);
        assert_eq!(c.robot, RobotConfig::default());
    }

    #[test]
    fn an_unknown_field_is_refused_by_name() {
        let err = EnvConfig::from_toml_str("[robot]\nk_maxx = 3.0\n").unwrap_err().to_string();
        assert!(err.contains("k_maxx"), "{err}");
    }

    #[test]
    fn an_out_of_range_value_names_the_field() {
        let err = EnvConfig::from_toml_str("[robot]\nk_min = 20.0\n").unwrap_err().to_string();
        assert!(err.contains("robot.k_max") && err.contains("20"), "{err}");
        let err = EnvConfig::from_toml_str("[reward]\nd_safe = -0.1\n").unwrap_err().to_string();
        assert!(err.contains("reward.d_safe"), "{err}");
        let err = EnvConfig::from_toml_str("dt = 0.1\n").unwrap_err().to_string();
        assert!(err.contains("dt"), "{err}");
        let err = EnvConfig::from_toml_str("obstacle_slots = 65\n").unwrap_err().to_string();
        assert!(err.contains("obstacle_slots") && err.contains("at most 64"), "{err}");
    }

    #[test]
    fn a_wrongly_typed_value_is_a_parse_error_with_its_location() {
        let err = EnvConfig::from_toml_str("max_steps = \"many\"\n").unwrap_err().to_string();
        assert!(err.contains("max_steps") && err.contains("line 1"), "{err}");
    }
}
