//! The rollout worker core of continuum-rl: vectorised environments, a local copy of the actor
//! for batched inference, and exploration noise. It takes actor weights and returns blocks of
//! transitions and episode summaries.
//!
//! Must not know: the learner's internals. The core (`worker`, `noise`) knows no gRPC either: the
//! local mode drives it in-process; `client` is the thin adapter that streams it to a remote
//! learner.

pub mod client;
pub mod metrics;
pub mod noise;
pub mod worker;

pub use noise::{ActionNoise, NoiseConfig};
pub use worker::{Demonstrator, EpisodeSummary, RolloutWorker, TransitionBlock, WorkerConfig, WorkerState};
