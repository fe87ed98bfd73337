//! The learner core of continuum-rl: the replay buffer, DDPG on candle, the local trainer, and
//! checkpoints. It takes transitions and returns actor weights.
//!
//! Must not know: gRPC or sockets (the services wrap this core), or how workers run their
//! environments beyond the transitions they send.

pub mod checkpoint;
pub mod checkpoint_store;
pub mod config;
pub mod core;
pub mod ddpg;
pub mod figures;
pub mod fused;
pub mod label_loss;
pub mod label_weight;
pub mod nstep;
pub mod optim;
pub mod priority;
pub mod replay;
pub mod report;
pub mod run_dir;
pub mod sac;
pub mod second_thread;
pub mod service;
pub mod sgemm;
pub mod tensorboard;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{Progress, TrainObserver, Trainer};
