//! The rollout worker core of continuum-rl: vectorised environments, a local copy of the actor
//! for batched inference, and exploration noise. It takes actor weights and returns blocks of
//! transitions and episode summaries.
//!
//! Must not know: gRPC, sockets or the learner's internals. The local mode drives it over
//! in-process channels; the distributed mode wraps it in a stream client.

pub mod noise;
pub mod worker;

pub use noise::{ActionNoise, NoiseConfig};
pub use worker::{Demonstrator, EpisodeSummary, RolloutWorker, TransitionBlock, WorkerConfig, WorkerState};
