//! Error types of the simulator. Messages are lowercase phrases that name the field or value at
//! fault and what was expected, so a person can act on them.

use thiserror::Error;

/// A configuration or scenario file that cannot be used.
#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum ConfigError {
    /// The text is not valid TOML for the expected structure (unknown or mistyped field); the
    /// message carries the parser's line and column.
    #[error("cannot parse configuration: {0}")]
    Parse(String),
    /// A field parsed but its value is out of range or contradicts another field.
    #[error("invalid configuration field `{field}`: {reason}")]
    Invalid {
        /// Dotted path of the field, e.g. `robot.k_max` or `scenario[2].slots[0].u`.
        field: String,
        /// What was expected and what arrived.
        reason: String,
    },
}

impl ConfigError {
    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid { field: field.into(), reason: reason.into() }
    }
}

/// A request to the simulator that it cannot carry out.
#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum EnvError {
    /// No scenario of that name is built in or loaded.
    #[error("unknown scenario `{name}`; known scenarios: {known}")]
    UnknownScenario {
        /// The name asked for.
        name: String,
        /// Comma-separated list of the names that exist.
        known: String,
    },
    /// An action had the wrong number of components.
    #[error("action has {got} components, expected {expected}")]
    ActionSize {
        /// Components expected (3 per environment instance).
        expected: usize,
        /// Components received.
        got: usize,
    },
    /// An action component was NaN or infinite; out-of-range finite values are clipped instead.
    #[error("action component {index} is {value}, expected a finite number")]
    NonFiniteAction {
        /// Index of the offending component.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// Rejection sampling found no episode obeying every placement rule within the configured
    /// bounds; only a custom scenario with impossible ranges gets here.
    #[error("scenario `{scenario}` produced no valid episode for seed {seed} after {starts} starts; its placement ranges leave no room")]
    GenerationFailed {
        /// The scenario.
        scenario: String,
        /// The episode seed.
        seed: u64,
        /// Starts tried.
        starts: u32,
    },
    /// The environment's configuration or scenario failed validation.
    #[error("{0}")]
    InvalidConfig(String),
    /// `step` was called on an episode that already ended.
    #[error("the episode has ended; call reset before stepping again")]
    EpisodeOver,
}
