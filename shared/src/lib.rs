//! The simulated task of continuum-rl: a planar three-section constant-curvature robot among
//! circular obstacles, exactly as `environment.md` specifies it.
//!
//! Owns: kinematics, episode generation, scenarios as data, the reward, observation layouts, the
//! vectorised environment, evaluation metrics, and the classical baseline controller.
//!
//! Must not know: tokio, tonic, files or the network. candle is its tensor layer only for the
//! network definitions both the learner and the workers run (`network`). Configuration arrives parsed from
//! strings; IO belongs to the binaries. That keeps this crate deterministic and cheap to test.
//!
//! Layout:
//! - [`kinematics`]: forward kinematics (closed form and chained transforms), backbone, Jacobians.
//! - [`config`]: every constant of the spec as a field with its default, and validation.
//! - [`scenario`], [`episode`]: placement rules as data, and rejection-sampled episodes.
//! - [`reward`], [`observation`]: pure functions of the state.
//! - [`env`], [`vec_env`]: one instance, and many with automatic reset.
//! - [`controller`], [`evaluation`]: what picks actions, and the evaluation protocol.
//! - [`shield`]: a one-step safety shield round any controller, for evaluation.
//! - [`network`]: the actor and critic MLPs (candle), their weights as plain data.
//! - [`inference`]: the actor's forward pass on plain slices, and the actor as a controller.
//! - [`action_heads`]: an actor's output as an action (one head, or a multiple-choice actor's pick).

pub mod action_heads;
mod backbone_table;
pub mod config;
pub mod controller;
pub mod env;
pub mod episode;
pub mod error;
pub mod evaluation;
pub mod export;
pub mod geometry;
pub mod inference;
pub mod kinematics;
pub mod lookahead;
pub mod network;
pub mod observation;
pub mod oracle;
mod oracle_finish;
mod oracle_grid;
pub mod reward;
pub mod scenario;
pub mod seeds;
pub mod shield;
pub mod vec_env;

pub use config::{CollisionMode, EnvConfig, ObservationPreset, ObstacleOrder, RewardConfig, RobotConfig};
pub use env::{Env, Status, StepOutcome};
pub use error::{ConfigError, EnvError};
pub use scenario::{Scenario, ScenarioRegistry};

/// Microseconds since the Unix epoch on this machine's clock (0 when the clock is set before
/// it): the time stamp of a published policy, so a worker on the same clock measures the
/// broadcast latency.
pub fn unix_micros() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros() as i64)
}
