//! The wire contract between the learner, the rollout workers and policy clients: the code
//! generated from `continuum_rl/v1/learner.proto`. It knows nothing of training; the learner and
//! worker crates convert between these messages and their own types at the edge. `auth` is how
//! a bearer token travels with a call and which calls each role may make; `tls` sets up TLS for
//! servers and clients.

pub mod auth;
pub mod tls;

/// HTTP/2 keepalive of every long-lived connection (worker sessions, both ends): a ping this
/// often, and the connection closed when one goes this long unanswered, so a peer cut off the
/// network is noticed within their sum instead of never.
pub const KEEPALIVE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(5);
/// See [`KEEPALIVE_INTERVAL`].
pub const KEEPALIVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Package `continuum_rl.v1`.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("continuum_rl.v1");

    /// The encoded file descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("continuum_rl_v1_descriptor");
}
