//! Helpers for the end-to-end tests in `tests/tests/`: they run the real binaries as separate
//! processes, the way a user does.

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::OnceLock;

/// Path of a workspace binary, built (in the profile this test runs under) on first use.
///
/// Cargo builds binaries only for tests of their own package, so this crate asks cargo once.
pub fn binary(name: &str) -> PathBuf {
    static BUILT: OnceLock<()> = OnceLock::new();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let profile = if cfg!(debug_assertions) { "debug" } else { "release" };
    BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(&root).args(["build", "--quiet", "--bins", "-p", "crl-learner"]);
        // Cargo gives this test process the variables of its own package; ring's build script
        // watches CARGO_MANIFEST_DIR, so passing them on would rebuild the TLS stack (and all
        // above it) whenever a test and a plain `cargo build` take turns.
        for (k, _) in std::env::vars_os() {
            let k = k.to_string_lossy();
            if ["CARGO_MANIFEST_", "CARGO_PKG_", "CARGO_CRATE_", "CARGO_BIN_", "CARGO_PRIMARY_PACKAGE", "CARGO_TARGET_TMPDIR"]
                .iter()
                .any(|p| k.starts_with(p))
            {
                cmd.env_remove(k.as_ref());
            }
        }
        if profile == "release" {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo runs");
        assert!(status.success(), "building the binaries failed");
    });
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| root.join("target"));
    target.join(profile).join(name)
}

/// Runs `crl` with `args` and returns its output.
pub fn crl(args: &[&str]) -> Output {
    Command::new(binary("crl")).args(args).output().expect("crl starts")
}

pub mod local_cluster;
