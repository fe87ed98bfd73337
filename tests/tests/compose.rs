//! The compose deployment for real: images built from a clean state, a learner and rollout
//! workers in containers, scaled, one worker stopped, another cut off the network and
//! reconnected, the learner restarted, Act queried from outside, and everything torn down.
//!
//! It needs a Docker engine, so it is ignored by a plain `cargo test`; `.ci/run` runs it with
//! `--ignored` where `docker info` answers and reports it as skipped where it does not.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crl_proto::v1 as pb;
use pb::learner_client::LearnerClient;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// `docker compose` where the v2 plugin exists, else the older `docker-compose`.
fn compose_program() -> Vec<String> {
    let v2 = Command::new("docker").args(["compose", "version"]).output().map(|o| o.status.success()).unwrap_or(false);
    if v2 {
        vec!["docker".into(), "compose".into()]
    } else {
        vec!["docker-compose".into()]
    }
}

/// One compose project with its own name and host ports.
struct Stack {
    program: Vec<String>,
    project: String,
    env: Vec<(String, String)>,
}

impl Stack {
    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.program[0]);
        c.args(&self.program[1..]);
        c.args(["-f", repo().join("deploy/docker-compose.yml").to_str().unwrap(), "-p", &self.project]);
        c.args(args);
        c.envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    fn run(&self, args: &[&str]) -> String {
        let out = self.command(args).output().expect("compose runs");
        assert!(out.status.success(), "compose {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Leftovers of the project: containers, networks, volumes (by compose's project label).
    fn leftovers(&self) -> Vec<String> {
        let label = format!("label=com.docker.compose.project={}", self.project);
        let mut left = Vec::new();
        for kind in [&["ps", "-a"][..], &["network", "ls"], &["volume", "ls"]] {
            let out = Command::new("docker").args(kind).args(["-q", "--filter", &label]).output().unwrap();
            left.extend(String::from_utf8_lossy(&out.stdout).lines().map(|l| format!("{}: {l}", kind[0])));
        }
        left
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let _ = self.command(&["down", "-v", "--remove-orphans", "-t", "5"]).output();
    }
}

/// A container's memory use in MiB, from `docker stats` ("97.5MiB / 23.4GiB").
fn memory_mib(container: &str) -> f64 {
    let out = Command::new("docker").args(["stats", "--no-stream", "--format", "{{.MemUsage}}", container]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let used = text.split('/').next().unwrap_or("").trim();
    let (num, unit) = used.split_at(used.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(used.len()));
    let value: f64 = num.trim().parse().unwrap_or_else(|_| panic!("docker stats gave {text:?}"));
    value
        * match unit {
            "B" => 1.0 / (1024.0 * 1024.0),
            "KiB" | "kB" => 1.0 / 1024.0,
            "MiB" | "MB" => 1.0,
            "GiB" | "GB" => 1024.0,
            other => panic!("unknown unit {other:?} in docker stats {text:?}"),
        }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

async fn status(addr: &str) -> Option<pb::StatusResponse> {
    let mut c = LearnerClient::connect(addr.to_string()).await.ok()?;
    c.status(pb::StatusRequest {}).await.ok().map(|r| r.into_inner())
}

async fn wait_for(addr: &str, what: &str, secs: u64, done: impl Fn(&pb::StatusResponse) -> bool) -> pb::StatusResponse {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut last = None;
    loop {
        if let Some(s) = status(addr).await {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}; last status {last:?}");
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

#[tokio::test(flavor = "current_thread")]
#[ignore = "needs a Docker engine: .ci/run runs it with --ignored where one answers"]
async fn the_compose_stack_trains_scales_survives_restarts_and_tears_down_cleanly() {
    let t0 = Instant::now();
    // A clean state: the project's images are removed and built again (the base image is made
    // only when missing; building it is deploy/base-image.sh's job and is timed there).
    let tag = format!("test{}", std::process::id());
    let build = Command::new(repo().join("deploy/build.sh")).env("TAG", &tag).status().expect("build.sh runs");
    assert!(build.success(), "deploy/build.sh failed");
    let built = t0.elapsed();

    let port = free_port();
    let addr = format!("http://127.0.0.1:{port}");
    let stack = Stack {
        program: compose_program(),
        project: format!("crltest{}", std::process::id()),
        env: vec![
            ("TAG".into(), tag.clone()),
            ("SCENARIO".into(), "smoke".into()),
            ("LEARNER_PORT".into(), port.to_string()),
            ("METRICS_PORT".into(), free_port().to_string()),
        ],
    };
    stack.run(&["up", "-d", "--scale", "rollout-worker=2"]);

    // Two workers connect and training advances.
    let s = wait_for(&addr, "2 workers and updates", 300, |s| s.workers.len() == 2 && s.updates >= 100).await;
    assert_eq!(s.scenario, "easy");

    // Scaled to four, four are connected.
    stack.run(&["up", "-d", "--no-recreate", "--scale", "rollout-worker=4"]);
    wait_for(&addr, "4 workers", 180, |s| s.workers.len() == 4).await;

    // One worker container stopped: the learner drops it and training goes on.
    let ids = stack.run(&["ps", "-q", "rollout-worker"]);
    let victim = ids.lines().next().expect("a worker container").trim().to_string();
    assert!(Command::new("docker").args(["stop", "-t", "2", &victim]).status().unwrap().success());
    let before = wait_for(&addr, "3 workers after the stop", 120, |s| s.workers.len() == 3).await;
    let before = wait_for(&addr, "training to go on", 120, |s| s.updates >= before.updates + 50).await;

    // Another worker cut off the network (`docker network disconnect`): the learner's HTTP/2
    // keepalive drops its session; connected again, the worker finds the learner on its own.
    let cut = ids.lines().nth(1).expect("a second worker").trim().to_string();
    let network = format!("{}_default", stack.project);
    let docker_ok = |args: &[&str]| assert!(Command::new("docker").args(args).status().unwrap().success(), "docker {args:?}");
    let learner_id = stack.run(&["ps", "-q", "learner"]).trim().to_string();
    let ended_sessions = || {
        let out = Command::new("docker").args(["logs", &learner_id]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
        text.matches("worker session ended").count()
    };
    let ended_before = ended_sessions();
    docker_ok(&["network", "disconnect", &network, &cut]);
    wait_for(&addr, "the cut-off worker dropped", 120, |s| s.workers.len() == 2).await;
    docker_ok(&["network", "connect", &network, &cut]);
    wait_for(&addr, "the cut-off worker back", 180, |s| s.workers.len() == 3).await;
    // The learner's log says what happened, and its memory stays within the stated bound.
    assert!(ended_sessions() > ended_before, "the learner's log does not mention the cut-off session");
    let mem = memory_mib(&learner_id);
    eprintln!("compose test: learner memory after the network cut {mem:.0} MiB");
    assert!(mem < 1024.0, "learner memory {mem} MiB after the network cut, over the 1 GiB bound");

    // The learner restarted: it resumes from its checkpoint at no lower a version, and the
    // workers reconnect.
    stack.run(&["restart", "-t", "60", "learner"]);
    let after = wait_for(&addr, "the learner back with its workers", 300, |s| s.workers.len() == 3).await;
    assert!(
        after.policy_version >= before.policy_version,
        "version {} after the restart, {} before",
        after.policy_version,
        before.policy_version
    );
    assert!(after.updates >= before.updates, "updates {} after the restart, {} before", after.updates, before.updates);

    // Act from outside the stack, through the published port.
    let mut c = LearnerClient::connect(addr.clone()).await.unwrap();
    let obs_dim = c.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner().obs_dim as usize;
    let req = pb::ActRequest {
        input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: vec![0.1; obs_dim] })),
        shield_margin: None,
    };
    let act = c.act(req).await.expect("Act answers from outside").into_inner();
    assert_eq!(act.actions.len(), 3);
    assert!(act.actions.iter().all(|a| (-1.0..=1.0).contains(a)));

    // Down: nothing of the project is left.
    stack.run(&["down", "-v", "--remove-orphans", "-t", "30"]);
    let left = stack.leftovers();
    assert!(left.is_empty(), "left behind: {left:?}");
    for image in ["continuum-rl-learner", "continuum-rl-worker"] {
        let _ = Command::new("docker").args(["image", "rm", &format!("{image}:{tag}")]).output();
    }
    eprintln!("compose test: images built in {:.0} s, whole test {:.0} s", built.as_secs_f64(), t0.elapsed().as_secs_f64());
}
