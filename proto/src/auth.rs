//! Bearer tokens in gRPC metadata (`authorization: Bearer <token>`), with two roles: a worker
//! token may open worker sessions (and push transitions on them); a reader token may query the
//! policy and the status. A learner with no tokens configured is open (local runs, tests), and
//! says so when it starts. Tokens come from a file or the environment and are never logged:
//! [`Secret`] prints as `***`.

use std::path::Path;

use tonic::metadata::{MetadataMap, MetadataValue};
use tonic::Status;

/// The environment variables a learner reads its tokens from (when no token file is given),
/// and the one a client reads its own token from.
pub const WORKER_TOKEN_ENV: &str = "CRL_WORKER_TOKEN";
/// See [`WORKER_TOKEN_ENV`].
pub const READER_TOKEN_ENV: &str = "CRL_READER_TOKEN";
/// A client's token (`crl rollout-worker`, `crl query`) when no `--token-file` is given.
pub const CLIENT_TOKEN_ENV: &str = "CRL_TOKEN";

/// The variable's value, `None` when it is unset or blank (compose passes `${VAR:-}` through
/// as an empty string).
fn env_token(var: &str) -> Option<String> {
    std::env::var(var).ok().filter(|v| !v.trim().is_empty())
}

/// What a token allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Open worker sessions and push transitions.
    Worker,
    /// Query the policy and the status.
    Reader,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Role::Worker => "worker",
            Role::Reader => "reader",
        }
    }
}

/// A token: compared in constant time, printed as `***`.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps `token` (surrounding white space dropped). Refuses an empty one, or one that cannot
    /// travel in an HTTP/2 header.
    pub fn new(token: &str) -> Result<Self, String> {
        let t = token.trim();
        if t.is_empty() {
            return Err("the token is empty".into());
        }
        if !t.bytes().all(|b| b.is_ascii_graphic()) {
            return Err("a token may hold only visible ASCII characters (no spaces)".into());
        }
        Ok(Self(t.to_string()))
    }

    /// Reads a client's token: `file` when given, else `CRL_TOKEN`; `None` when neither is set
    /// (a blank variable counts as unset).
    pub fn for_client(file: Option<&Path>) -> Result<Option<Self>, String> {
        match file {
            Some(f) => {
                let text = std::fs::read_to_string(f).map_err(|e| format!("cannot read token file {}: {e}", f.display()))?;
                Self::new(&text).map(Some).map_err(|e| format!("token file {}: {e}", f.display()))
            }
            None => match env_token(CLIENT_TOKEN_ENV) {
                Some(v) => Self::new(&v).map(Some).map_err(|e| format!("{CLIENT_TOKEN_ENV}: {e}")),
                None => Ok(None),
            },
        }
    }

    /// Adds this token to a request's metadata.
    pub fn attach(&self, md: &mut MetadataMap) {
        let value: MetadataValue<_> = format!("Bearer {}", self.0).parse().expect("checked to be visible ASCII");
        md.insert("authorization", value);
    }

    /// Constant-time equality (no early exit on the first differing byte).
    fn matches(&self, other: &str) -> bool {
        let (a, b) = (self.0.as_bytes(), other.as_bytes());
        a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("***")
    }
}

/// The tokens a learner accepts, by role. No tokens at all: every call is allowed.
#[derive(Debug, Clone, Default)]
pub struct Tokens {
    worker: Vec<Secret>,
    reader: Vec<Secret>,
}

impl Tokens {
    /// Accepts every call.
    pub fn open() -> Self {
        Self::default()
    }

    /// Whether no token is configured.
    pub fn is_open(&self) -> bool {
        self.worker.is_empty() && self.reader.is_empty()
    }

    /// Parses a token file: one `ROLE TOKEN` per line (`worker` or `reader`), `#` comments and
    /// blank lines ignored. `source` names the file in errors.
    pub fn parse(text: &str, source: &str) -> Result<Self, String> {
        let mut t = Self::default();
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let mut parts = line.split_whitespace();
            let (role, token) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
            if parts.next().is_some() {
                return Err(format!("{source} line {}: expected `ROLE TOKEN`, got more", i + 1));
            }
            let secret = Secret::new(token).map_err(|e| format!("{source} line {}: {e}", i + 1))?;
            match role {
                "worker" => t.worker.push(secret),
                "reader" => t.reader.push(secret),
                other => return Err(format!("{source} line {}: unknown role `{other}` (expected worker or reader)", i + 1)),
            }
        }
        if t.is_open() {
            return Err(format!("{source} holds no tokens; leave the option out to run without them"));
        }
        Ok(t)
    }

    /// From `file` when given, else from `CRL_WORKER_TOKEN` / `CRL_READER_TOKEN` (either may be
    /// unset or blank); open when none of them is set.
    pub fn load(file: Option<&Path>) -> Result<Self, String> {
        if let Some(f) = file {
            let text = std::fs::read_to_string(f).map_err(|e| format!("cannot read token file {}: {e}", f.display()))?;
            return Self::parse(&text, &f.display().to_string());
        }
        let mut t = Self::default();
        for (var, into) in [(WORKER_TOKEN_ENV, &mut t.worker), (READER_TOKEN_ENV, &mut t.reader)] {
            if let Some(v) = env_token(var) {
                into.push(Secret::new(&v).map_err(|e| format!("{var}: {e}"))?);
            }
        }
        Ok(t)
    }

    /// Allows a call that needs `role`: UNAUTHENTICATED without a known token, PERMISSION_DENIED
    /// with a token of the other role.
    pub fn check(&self, md: &MetadataMap, role: Role, call: &str) -> Result<(), Status> {
        if self.is_open() {
            return Ok(());
        }
        let Some(value) = md.get("authorization") else {
            return Err(Status::unauthenticated(format!("{call} needs a {} token: send `authorization: Bearer <token>`", role.name())));
        };
        let token = value.to_str().ok().and_then(|v| v.strip_prefix("Bearer ")).map(str::trim).unwrap_or("");
        let (mine, other, other_role) = match role {
            Role::Worker => (&self.worker, &self.reader, Role::Reader),
            Role::Reader => (&self.reader, &self.worker, Role::Worker),
        };
        // Check every token of both roles, so the time taken does not say which one matched.
        let is_mine = mine.iter().fold(false, |m, s| m | s.matches(token));
        let is_other = other.iter().fold(false, |m, s| m | s.matches(token));
        if is_mine {
            Ok(())
        } else if is_other {
            Err(Status::permission_denied(format!("a {} token may not call {call}; it needs a {} token", other_role.name(), role.name())))
        } else {
            Err(Status::unauthenticated(format!("{call}: the bearer token is not one this learner accepts")))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(token: Option<&str>) -> MetadataMap {
        let mut md = MetadataMap::new();
        if let Some(t) = token {
            Secret::new(t).unwrap().attach(&mut md);
        }
        md
    }

    #[test]
    fn roles_are_told_apart_and_unknown_tokens_refused() {
        let t = Tokens::parse("# tokens\nworker w-123\nreader r-456 # a comment\n\n", "test").unwrap();
        assert!(t.check(&with(Some("w-123")), Role::Worker, "WorkerSession").is_ok());
        assert!(t.check(&with(Some("r-456")), Role::Reader, "Act").is_ok());
        let code = |md, role| t.check(&md, role, "x").unwrap_err().code();
        assert_eq!(code(with(Some("r-456")), Role::Worker), tonic::Code::PermissionDenied);
        assert_eq!(code(with(Some("w-123")), Role::Reader), tonic::Code::PermissionDenied);
        assert_eq!(code(with(Some("w-1234")), Role::Worker), tonic::Code::Unauthenticated);
        assert_eq!(code(with(None), Role::Reader), tonic::Code::Unauthenticated);
        let mut raw = MetadataMap::new();
        raw.insert("authorization", "w-123".parse().unwrap());
        assert_eq!(code(raw, Role::Worker), tonic::Code::Unauthenticated, "the Bearer scheme is required");
        assert!(Tokens::open().check(&with(None), Role::Worker, "x").is_ok());
    }

    #[test]
    fn bad_token_files_are_refused_with_the_line() {
        for (text, needle) in [
            ("admin x\n", "unknown role `admin`"),
            ("worker\n", "line 1: the token is empty"),
            ("worker a b\n", "line 1: expected `ROLE TOKEN`"),
            ("# nothing\n", "holds no tokens"),
        ] {
            let e = Tokens::parse(text, "tokens.txt").unwrap_err();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        assert!(Secret::new("has space").is_err());
        assert_eq!(format!("{:?}", Secret::new("s3cret").unwrap()), "***");
    }
}
