//! Distributed training end to end: a real `crl learner` and real `crl rollout-worker`
//! processes on loopback, and a real gRPC client.

use std::process::Command;
use std::time::{Duration, Instant};

use crl_proto::v1 as pb;
use crl_tests::local_cluster::*;
use crl_tests::{binary, crl};

#[tokio::test(flavor = "current_thread")]
async fn a_learner_and_two_workers_train_over_grpc_and_survive_worker_loss_and_bad_requests() {
    let dir = fresh_dir("crl-dist");
    let cfg = dir.join("dist.toml");
    // Small networks (A1) and a small budget keep this short; publish every 20 updates.
    std::fs::write(&cfg, SMALL_CONFIG).unwrap();
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let addr = format!("http://{listen}");
    let metrics = format!("127.0.0.1:{}", free_port());
    let _learner = learner_in(&dir, &cfg, &listen, &["--metrics-listen", &metrics]);
    let mut client = connect(&addr).await;
    let w1 = worker(&addr, 1);
    let worker_metrics = format!("127.0.0.1:{}", free_port());
    let _w2 = worker_with(&addr, 2, &["--metrics-listen", &worker_metrics]);

    // Both connect; updates run and new versions are published.
    let s =
        wait_for(&mut client, "two workers and 200 updates", |s| s.workers.len() == 2 && s.updates >= 200 && s.policy_version >= 200).await;
    assert!(s.training);
    assert!(s.inserts >= 256 && s.replay_size > 0, "{s:?}");
    assert!(s.workers.iter().all(|w| w.transitions > 0), "every worker contributed: {s:?}");

    // Act answers with actions in [-1, 1] and the version used.
    let obs_dim = client.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner().obs_dim as usize;
    let act = client
        .act(pb::ActRequest {
            input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 2, values: vec![0.1; 2 * obs_dim] })),
            shield_margin: None,
        })
        .await
        .expect("act answers")
        .into_inner();
    assert_eq!(act.actions.len(), 6);
    assert!(act.actions.iter().all(|a| (-1.0..=1.0).contains(a)), "{:?}", act.actions);
    assert!(act.version > 0);

    // Malformed requests get INVALID_ARGUMENT and change nothing.
    let wrong_size = pb::ActRequest {
        input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: vec![0.0; obs_dim + 1] })),
        shield_margin: None,
    };
    let err = client.act(wrong_size).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
    let mut nan = vec![0.0; obs_dim];
    nan[0] = f32::NAN;
    let err = client
        .act(pb::ActRequest {
            input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: nan })),
            shield_margin: None,
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("NaN"), "{}", err.message());
    let bad_task = pb::Task { curvatures: vec![0.0, 0.0], goal_x: 0.1, goal_y: 0.2, obstacles: vec![] };
    let err = client.act(pb::ActRequest { input: Some(pb::act_request::Input::Task(bad_task)), shield_margin: None }).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);

    // A task answers too, and a rollout returns a trajectory.
    let task = pb::Task {
        curvatures: vec![1.0, 2.0, 3.0],
        goal_x: 0.1,
        goal_y: 0.2,
        obstacles: vec![pb::Obstacle { x: 0.3, y: 0.3, ..Default::default() }],
    };
    let r = client
        .rollout(pb::RolloutRequest { task: Some(task), max_steps: 20, shield_margin: None, lookahead_rollouts: None })
        .await
        .expect("rollout answers")
        .into_inner();
    assert!(!r.steps.is_empty() && r.steps.len() <= 20);

    // Killing one worker leaves training running on the other.
    drop(w1);
    let before = wait_for(&mut client, "worker 1 to be dropped", |s| s.workers.len() == 1).await;
    let after = wait_for(&mut client, "training to go on with one worker", |s| s.updates >= before.updates + 100).await;
    assert_eq!(after.workers[0].worker_id, 2);

    // Prometheus metrics over HTTP carry the same counters.
    let page = http_get(&metrics, "/metrics");
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    let updates: f64 = page
        .lines()
        .find_map(|l| l.strip_prefix("crl_updates_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no crl_updates_total in {page}"));
    assert!(updates >= after.updates as f64, "{updates} < {}", after.updates);
    assert!(page.contains("crl_worker_env_steps_per_second{worker=\"2\"}"), "{page}");
    for name in ["crl_samples_per_second ", "crl_episode_return ", "crl_policy_lag ", "crl_replay_size "] {
        assert!(page.contains(name), "no {name}in {page}");
    }
    // So does the worker's own page: its steps, its one session, the version it acts with and
    // how long that version took to arrive.
    let page = http_get(&worker_metrics, "/metrics");
    let value = |name: &str| metric(&page, name).unwrap_or_else(|| panic!("no {name} in {page}"));
    assert!(value("crl_worker_env_steps_total") > 0.0, "{page}");
    assert_eq!(value("crl_worker_sessions_total"), 1.0, "{page}");
    assert!(value("crl_worker_policy_version") > 0.0, "{page}");
    let latency = value("crl_worker_broadcast_latency_seconds");
    assert!(latency > 0.0 && latency < 10.0, "{page}");

    // A restarted worker reconnects under its id.
    let _w1 = worker(&addr, 1);
    wait_for(&mut client, "worker 1 to reconnect", |s| s.workers.iter().any(|w| w.worker_id == 1 && w.transitions > 0)).await;
    let _ = std::fs::remove_dir_all(&dir);
}

/// One learner trains one policy across a mix (`free+easy`, one obstacle slot): each worker
/// names the scenario it runs, or is given one by its id; the status says which each runs; a
/// worker asking for a scenario outside the mix is refused; the policy is published under the
/// mix's name.
#[tokio::test(flavor = "current_thread")]
async fn one_learner_trains_a_mix_with_workers_per_scenario() {
    let dir = fresh_dir("crl-mix");
    let cfg = dir.join("mix.toml");
    std::fs::write(&cfg, format!("scenario = \"free+easy\"\n[env]\nobstacle_slots = 1\n{SMALL_CONFIG}")).unwrap();
    let listen = format!("127.0.0.1:{}", free_port());
    let addr = format!("http://{listen}");
    let _learner = learner_in(&dir, &cfg, &listen, &[]);
    let mut c = connect(&addr).await;
    let _free = worker_with(&addr, 1, &["--scenario", "free"]);
    let _easy = worker_with(&addr, 2, &["--scenario", "easy"]);
    let _by_id = worker(&addr, 5); // no --scenario: 5 mod 2 picks the mix's second, easy
    let s = wait_for(&mut c, "three workers of the mix training", |s| {
        s.workers.len() == 3 && s.workers.iter().all(|w| w.transitions > 0) && s.updates >= 50
    })
    .await;
    assert_eq!(s.scenario, "free+easy");
    let runs: Vec<(u64, &str)> = s.workers.iter().map(|w| (w.worker_id, w.scenario.as_str())).collect();
    assert_eq!(runs, [(1, "free"), (2, "easy"), (5, "easy")]);
    let err = hello_only(&mut c, pb::Hello { worker_id: 9, scenario: "hard".into(), num_envs: 2 }).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("\"hard\"") && err.message().contains("free+easy"), "{}", err.message());
    // A task runs in the scenario of the mix with its obstacle count; other counts are refused.
    let task = |n: usize| pb::Task {
        curvatures: vec![1.0, 2.0, 3.0],
        goal_x: 0.1,
        goal_y: 0.2,
        obstacles: vec![pb::Obstacle { x: 0.3, y: 0.3, ..Default::default() }; n],
    };
    for n in [0, 1] {
        let r = c
            .rollout(pb::RolloutRequest { task: Some(task(n)), max_steps: 5, shield_margin: None, lookahead_rollouts: None })
            .await
            .expect("a task of the mix runs");
        assert!(!r.into_inner().steps.is_empty());
    }
    let err = c
        .rollout(pb::RolloutRequest { task: Some(task(2)), max_steps: 5, shield_margin: None, lookahead_rollouts: None })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
    let p = c.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner();
    assert_eq!(p.scenario, "free+easy");
    assert!(p.observation_layout.last().is_some_and(|f| f == "present_1"), "{:?}", p.observation_layout);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--run-dir`: SIGTERM makes the learner checkpoint and exit; started again on the same
/// directory it resumes at the counters and version it stopped at, and its worker rides through
/// the restart by reconnecting.
#[tokio::test(flavor = "current_thread")]
async fn a_stopped_learner_resumes_from_its_checkpoint_and_its_worker_reconnects() {
    let dir = fresh_dir("crl-resume");
    let cfg = dir.join("small.toml");
    std::fs::write(&cfg, format!("{SMALL_CONFIG}checkpoint_every = 50\n")).unwrap();
    let run = dir.join("run");
    let listen = format!("127.0.0.1:{}", free_port());
    let addr = format!("http://{listen}");
    let start_learner = || learner(&["--config", cfg.to_str().unwrap(), "--listen", &listen, "--run-dir", run.to_str().unwrap()]);
    let learner = start_learner();
    let mut client = connect(&addr).await;
    let _w = worker(&addr, 7);
    wait_for(&mut client, "updates before the stop", |s| s.updates >= 150).await;
    // The blocking wait below stalls this runtime, so close the connection first.
    drop(client);
    let pid = learner.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let mut learner = learner;
    let exit = learner.0.wait().expect("the learner exits on SIGTERM");
    assert!(exit.success(), "the learner exits cleanly on SIGTERM: {exit:?}");
    let ckpt = run.join("learner-checkpoint.safetensors");
    assert!(ckpt.exists(), "a checkpoint was written on SIGTERM");
    let saved = crl_learner::checkpoint::learner_from_bytes(&std::fs::read(&ckpt).unwrap()).expect("the checkpoint loads");
    assert!(saved.progress.updates >= 150, "{:?}", saved.progress);

    let _learner = start_learner();
    let mut client = connect(&addr).await;
    let s = status(&mut client).await;
    assert!(s.updates >= saved.progress.updates, "resumed at {} updates, saved {}", s.updates, saved.progress.updates);
    assert!(s.policy_version >= saved.progress.updates, "version {} below the saved {}", s.policy_version, saved.progress.updates);
    // The counters in Status are refreshed by the learner thread as it goes, so new inserts
    // are waited for rather than asserted at the first status that shows updates.
    wait_for(&mut client, "the worker to reconnect and training to go on", |t| {
        t.workers.iter().any(|w| w.worker_id == 7 && w.transitions > 0)
            && t.updates >= saved.progress.updates + 50
            && t.inserts > saved.progress.env_steps
    })
    .await;
    let _ = std::fs::remove_dir_all(&dir);
}

/// The Python example (`examples/query_learner.py`, grpcio with code generated from proto/)
/// against a real learner process. CI installs grpcio; elsewhere the check is skipped, loudly.
#[test]
fn the_python_grpc_example_queries_a_real_learner() {
    let have = Command::new("python3").args(["-c", "import grpc, grpc_tools"]).status().map(|s| s.success()).unwrap_or(false);
    if !have {
        eprintln!("SKIPPED: python3 with grpcio and grpcio-tools not found (CI installs them)");
        return;
    }
    let dir = fresh_dir("crl-py");
    let listen = format!("127.0.0.1:{}", free_port());
    // With tokens, so the example's reader token (CRL_TOKEN) is exercised too.
    let tokens = dir.join("tokens.txt");
    std::fs::write(&tokens, "worker py-w\nreader py-r\n").unwrap();
    let _learner =
        learner(&["--scenario", "medium", "--listen", &listen, "--runs-dir", dir.to_str().unwrap(), "--tokens", tokens.to_str().unwrap()]);
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/query_learner.py");
    let deadline = Instant::now() + Duration::from_secs(60);
    let out = loop {
        let out = Command::new("python3").arg(&script).arg(&listen).env("CRL_TOKEN", "py-r").output().expect("python runs");
        if out.status.success() || Instant::now() > deadline {
            break out;
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the example failed: {stderr}");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(report["scenario"], "medium");
    assert_eq!(report["wrong_size_act"], "INVALID_ARGUMENT");
    assert_eq!(report["action"].as_array().unwrap().len(), 3);
    assert_eq!(report["task_action"].as_array().map(|a| a.len()), Some(3), "{report}");
    let shield = report["task_shield"].as_str().unwrap_or_default();
    assert!(["SHIELD_VERDICT_KEPT", "SHIELD_VERDICT_REPLACED"].contains(&shield), "{report}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--tokens`: every call needs a token of the right role. No token or an unknown one:
/// UNAUTHENTICATED; the other role's: PERMISSION_DENIED. A worker without the worker token is
/// refused and exits with the reason (and does not print the token it was given); with it, it
/// trains; `crl query` with the reader token answers.
#[tokio::test(flavor = "current_thread")]
async fn a_learner_with_tokens_answers_only_the_right_role() {
    let dir = fresh_dir("crl-auth");
    let cfg = dir.join("small.toml");
    std::fs::write(&cfg, SMALL_CONFIG).unwrap();
    let tokens = dir.join("tokens.txt");
    std::fs::write(&tokens, "# roles\nworker w-secret-1\nreader r-secret-2\n").unwrap();
    let (worker_file, reader_file) = (dir.join("worker.token"), dir.join("reader.token"));
    std::fs::write(&worker_file, "w-secret-1\n").unwrap();
    std::fs::write(&reader_file, "r-secret-2\n").unwrap();
    let listen = format!("127.0.0.1:{}", free_port());
    let addr = format!("http://{listen}");
    let _learner = learner_in(&dir, &cfg, &listen, &["--tokens", tokens.to_str().unwrap()]);
    let mut c = connect(&addr).await;

    let err = c.status(pb::StatusRequest {}).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated, "{err:?}");
    assert!(err.message().contains("needs a reader token"), "{}", err.message());
    let err = c.status(with_token(pb::StatusRequest {}, "guess")).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated, "{err:?}");
    let err = c.get_policy(with_token(pb::GetPolicyRequest {}, "w-secret-1")).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::PermissionDenied, "{err:?}");
    assert!(c.status(with_token(pb::StatusRequest {}, "r-secret-2")).await.is_ok());

    for (token_file, needle) in [(None, "needs a worker token"), (Some(&reader_file), "a reader token may not call WorkerSession")] {
        let mut cmd = Command::new(binary("crl"));
        cmd.args(["rollout-worker", "--learner", &addr, "--id", "5"]).env_remove("CRL_TOKEN");
        if let Some(f) = token_file {
            cmd.arg("--token-file").arg(f);
        }
        let out = run_to_end(&mut cmd, 30);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "a refused worker exits with an error: {stderr}");
        assert!(stderr.contains(needle), "{stderr}");
        assert!(!stderr.contains("r-secret-2"), "the token was printed: {stderr}");
    }

    let _w = worker_with(&addr, 1, &["--token-file", worker_file.to_str().unwrap()]);
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let s = c.status(with_token(pb::StatusRequest {}, "r-secret-2")).await.expect("status").into_inner();
        if s.updates >= 50 && s.workers.len() == 1 {
            break;
        }
        assert!(Instant::now() < deadline, "the worker with the worker token never trained: {s:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let out = run_to_end(
        Command::new(binary("crl")).args(["query", "--learner", &addr, "--token-file", reader_file.to_str().unwrap(), "status"]),
        30,
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"updates\""));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `crl serve` on the committed whole-body hard policy, over real gRPC. The same hard tasks
/// rolled out with and without `shield_margin`: alone the policy collides on some of them;
/// behind the shield it collides on none, every step says what the shield did, and some steps
/// were replaced. The shield previews the step from the robot's state, so a request that gives
/// observations instead of a task, or a negative margin, is refused.
#[tokio::test(flavor = "current_thread")]
async fn a_served_policy_rolls_out_behind_the_shield_without_collisions() {
    let served = ServedHardBody::start();
    let (listen, actor) = (&served.listen, &served.actor);
    let mut c = connect(&format!("http://{listen}")).await;
    let task = |seed| served.task(seed);
    let verdicts = |r: &pb::RolloutResponse, v: pb::ShieldVerdict| r.steps.iter().filter(|s| s.shield == v as i32).count();
    let (mut alone, mut shielded, mut replaced) = (0, 0, 0);
    for seed in SHIELD_TASK_SEEDS {
        let rollout = |margin| pb::RolloutRequest { task: Some(task(seed)), max_steps: 0, shield_margin: margin, lookahead_rollouts: None };
        let r = c.rollout(rollout(None)).await.expect("a rollout answers").into_inner();
        assert_eq!(verdicts(&r, pb::ShieldVerdict::Off), r.steps.len(), "seed {seed}: no shield was asked for");
        alone += usize::from(r.status == "collision");
        let r = c.rollout(rollout(Some(0.001))).await.expect("a shielded rollout answers").into_inner();
        assert_eq!(verdicts(&r, pb::ShieldVerdict::Off), 0, "seed {seed}: every step went through the shield");
        shielded += usize::from(r.status == "collision");
        replaced += verdicts(&r, pb::ShieldVerdict::Replaced);
    }
    assert!(alone > 0, "the policy alone collided on none of the tasks, so they test nothing");
    assert_eq!(shielded, 0, "behind the shield no rollout may collide ({alone} collided alone)");
    assert!(replaced > 0);
    // `crl query rollout` draws the task from its seed, the same way; 1000015 is one where the
    // policy alone collides.
    let query = |extra: &[&str]| {
        let out = crl(&[&["query", "--learner", &format!("http://{listen}"), "rollout", "--seed", "1000015"], extra].concat());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("one JSON object")
    };
    let (bare, guarded) = (query(&[]), query(&["--shield", "0.001"]));
    assert_eq!((&bare["status"], &bare["shield"]), (&"collision".into(), &serde_json::Value::Null), "{bare}");
    assert_ne!(guarded["status"], "collision", "{guarded}");
    assert!(guarded["shield"]["replaced"].as_u64() > Some(0), "{guarded}");
    let obs = pb::Observations { rows: 1, values: vec![0.0; actor.weights.spec.in_dim] };
    let cases = [
        (
            "observations",
            pb::ActRequest { input: Some(pb::act_request::Input::Observations(obs)), shield_margin: Some(0.001) },
            "send a task",
        ),
        ("negative margin", pb::ActRequest { input: Some(pb::act_request::Input::Task(task(1))), shield_margin: Some(-1.0) }, "0 or more"),
    ];
    for (what, req, why) in cases {
        let err = c.act(req).await.expect_err(what);
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{what}: {err:?}");
        assert!(err.message().contains(why), "{what}: {}", err.message());
    }
}

/// `crl serve` plans before it acts where a Rollout asks (`lookahead_rollouts`): on hard tasks
/// 1000004-1000007 the committed whole-body policy alone reaches one goal, and planning with 32
/// rollouts of it reaches more (`crl query rollout --lookahead` too). A look-ahead with no
/// rollouts, with more than the server allows, or together with the shield is refused.
#[tokio::test(flavor = "current_thread")]
async fn a_served_policy_plans_with_rollouts_of_itself_where_asked() {
    let served = ServedHardBody::start();
    let listen = &served.listen;
    let mut c = connect(&format!("http://{listen}")).await;
    let rollout = |seed, lookahead, margin| pb::RolloutRequest {
        task: Some(served.task(seed)),
        max_steps: 0,
        shield_margin: margin,
        lookahead_rollouts: lookahead,
    };
    let (mut alone, mut planned) = (0, 0);
    for seed in 1_000_004..1_000_008 {
        let r = c.rollout(rollout(seed, None, None)).await.expect("a rollout answers").into_inner();
        alone += usize::from(r.status == "success");
        let r = c.rollout(rollout(seed, Some(32), None)).await.expect("a planned rollout answers").into_inner();
        assert!(r.steps.iter().all(|s| s.shield == pb::ShieldVerdict::Off as i32), "seed {seed}: no shield was asked for");
        planned += usize::from(r.status == "success");
    }
    assert_eq!(alone, 1, "the policy alone should reach one of the four goals");
    assert!(planned >= 3, "planning reached {planned} of the four goals");
    let out = crl(&["query", "--learner", &format!("http://{listen}"), "rollout", "--seed", "1000004", "--lookahead", "32"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!((&v["status"], &v["lookahead"]), (&"success".into(), &32.into()), "{v}");
    for (lookahead, margin, why) in [(0, None, "1 to 256, got 0"), (257, None, "1 to 256, got 257"), (8, Some(0.001), "shield_margin")] {
        let err = c.rollout(rollout(1_000_004, Some(lookahead), margin)).await.expect_err("refused");
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{lookahead}: {err:?}");
        assert!(err.message().contains(why), "{lookahead}: {}", err.message());
    }
}

/// `crl serve` of the committed whole-body hard policy on a free port, and the tasks of its
/// held-out hard episodes.
struct ServedHardBody {
    actor: crl_shared::export::ExportedActor,
    hard: crl_shared::Scenario,
    listen: String,
    _server: Proc,
}

impl ServedHardBody {
    fn start() -> Self {
        let policy = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../policies/hard-body.safetensors");
        let actor = crl_shared::export::ExportedActor::from_bytes(&std::fs::read(&policy).unwrap()).unwrap();
        let hard = crl_shared::ScenarioRegistry::default().get("hard").unwrap().clone();
        let listen = format!("127.0.0.1:{}", free_port());
        let _server = server(&["--policy", policy.to_str().unwrap(), "--listen", &listen]);
        Self { actor, hard, listen, _server }
    }

    /// The task of hard episode `seed`, drawn for the served policy's robot.
    fn task(&self, seed: u64) -> pb::Task {
        crl_learner::service::validate::task_message(&crl_shared::episode::generate(&self.hard, &self.actor.env, seed).unwrap())
    }
}

/// Hard tasks (episode seeds of the held-out evaluation range) among which the committed
/// whole-body policy collides on some when it acts alone.
const SHIELD_TASK_SEEDS: std::ops::Range<u64> = 1_000_000..1_000_030;

/// `deploy/make-test-cert.sh DIR`: a test CA and a server certificate for 127.0.0.1.
fn test_certs(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/make-test-cert.sh");
    let out = Command::new(script).arg(dir).output().expect("make-test-cert.sh runs (it needs openssl)");
    assert!(out.status.success(), "make-test-cert.sh: {}", String::from_utf8_lossy(&out.stderr));
    (dir.join("ca.pem"), dir.join("server.pem"), dir.join("server.key"))
}

/// A client of `url` trusting `ca`, connected on first use, so a failed handshake shows as the
/// call's status.
fn tls_client(url: &str, ca: &std::path::Path) -> pb::learner_client::LearnerClient<tonic::transport::Channel> {
    let tls = crl_proto::tls::client_config(ca, None).unwrap();
    pb::learner_client::LearnerClient::new(crl_proto::tls::endpoint(url, Some(&tls)).unwrap().connect_lazy())
}

/// `--tls-cert/--tls-key`: the learner speaks only TLS. A worker trusting its CA trains over
/// https://, `crl query --tls-ca` answers; a plaintext client is cut off (a transport error)
/// and a TLS client that trusts another CA is refused with UNAVAILABLE; a certificate that is not PEM stops the learner
/// at start with the file named.
#[tokio::test(flavor = "current_thread")]
async fn a_learner_with_tls_answers_only_clients_that_trust_its_certificate() {
    let dir = fresh_dir("crl-tls");
    let (ca, cert, key) = test_certs(&dir.join("certs"));
    let (other_ca, _, _) = test_certs(&dir.join("other"));
    let cfg = dir.join("small.toml");
    std::fs::write(&cfg, SMALL_CONFIG).unwrap();
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let url = format!("https://127.0.0.1:{port}");
    let _learner = learner_in(&dir, &cfg, &listen, &["--tls-cert", cert.to_str().unwrap(), "--tls-key", key.to_str().unwrap()]);
    let _w = worker_with(&url, 1, &["--tls-ca", ca.to_str().unwrap()]);
    let mut c = tls_client(&url, &ca);
    let deadline = Instant::now() + Duration::from_secs(60);
    while c.status(pb::StatusRequest {}).await.is_err() {
        assert!(Instant::now() < deadline, "the TLS learner never answered");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_for(&mut c, "the TLS worker training", |s| s.workers.iter().any(|w| w.worker_id == 1 && w.transitions > 0) && s.updates >= 50)
        .await;

    let plain = tonic::transport::Endpoint::from_shared(format!("http://{listen}")).unwrap().connect_lazy();
    let err = pb::learner_client::LearnerClient::new(plain).status(pb::StatusRequest {}).await.unwrap_err();
    // The server answers a request that is not a TLS handshake with a TLS alert and hangs up;
    // depending on when the client reads, tonic reports that as UNKNOWN ("transport error"),
    // INTERNAL ("h2 protocol error": the alert read as a frame) or UNAVAILABLE. Never an answer.
    let transport = [tonic::Code::Unknown, tonic::Code::Internal, tonic::Code::Unavailable];
    assert!(transport.contains(&err.code()), "plaintext to the TLS port: {err:?}");
    let err = tls_client(&url, &other_ca).status(pb::StatusRequest {}).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable, "a client that trusts another CA: {err:?}");
    assert!(format!("{err:?}").to_lowercase().contains("certificate"), "{err:?}");

    let out = run_to_end(Command::new(binary("crl")).args(["query", "--learner", &url, "--tls-ca", ca.to_str().unwrap(), "status"]), 60);
    assert!(out.status.success(), "crl query over TLS: {}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["training"], true);
    let out = run_to_end(Command::new(binary("crl")).args(["query", "--learner", &url, "status"]), 60);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--tls-ca"), "https:// without a CA is refused");

    let junk = dir.join("junk.pem");
    std::fs::write(&junk, "not a certificate").unwrap();
    let args = ["learner", "--config", cfg.to_str().unwrap(), "--listen", &format!("127.0.0.1:{}", free_port())];
    let out = run_to_end(
        Command::new(binary("crl")).args(args).args(["--tls-cert", junk.to_str().unwrap(), "--tls-key", key.to_str().unwrap()]),
        60,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("junk.pem") && stderr.contains("not PEM"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every kind of bad input, against a learner with room for one worker and one policy watcher:
/// each gets its status code, and training goes on with the one good worker.
#[tokio::test(flavor = "current_thread")]
async fn every_kind_of_bad_input_gets_its_status_code_and_training_goes_on() {
    use tonic::Code;
    let dir = fresh_dir("crl-bad");
    let cfg = dir.join("small.toml");
    std::fs::write(&cfg, SMALL_CONFIG).unwrap();
    let listen = format!("127.0.0.1:{}", free_port());
    let addr = format!("http://{listen}");
    let _learner = learner_in(&dir, &cfg, &listen, &["--max-workers", "1", "--max-watchers", "1"]);
    let mut c = connect(&addr).await;
    let _w = worker(&addr, 1);
    let before = wait_for(&mut c, "the one worker training", |s| s.workers.len() == 1 && s.updates >= 20).await;
    let obs_dim = c.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner().obs_dim as usize;
    let act = |rows: u32, values: Vec<f32>| pb::ActRequest {
        input: Some(pb::act_request::Input::Observations(pb::Observations { rows, values })),
        shield_margin: None,
    };
    let mut inf = vec![0.0; obs_dim];
    inf[1] = f32::INFINITY;
    let cases: Vec<(&str, pb::ActRequest, Code)> = vec![
        ("wrong size", act(1, vec![0.0; obs_dim - 1]), Code::InvalidArgument),
        ("NaN", act(1, vec![f32::NAN; obs_dim]), Code::InvalidArgument),
        ("inf", act(1, inf), Code::InvalidArgument),
        ("too many rows", act(1 << 20, vec![]), Code::InvalidArgument),
        ("empty", pb::ActRequest { input: None, shield_margin: None }, Code::InvalidArgument),
        // Over the 4 MiB message bound: tonic refuses it before decoding.
        ("huge", act(300_000, vec![0.0; 300_000 * obs_dim]), Code::OutOfRange),
    ];
    for (what, req, code) in cases {
        let err = c.act(req).await.expect_err(what);
        assert_eq!(err.code(), code, "{what}: {err:?}");
    }
    let err = c.rollout(pb::RolloutRequest { task: None, max_steps: 5, shield_margin: None, lookahead_rollouts: None }).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "rollout without a task: {err:?}");
    // Bytes that are no protobuf message at all: tonic's decoder refuses them (INTERNAL,
    // "failed to decode Protobuf message") before any handler runs.
    let err = raw_unary(&addr, "/continuum_rl.v1.Learner/Act", vec![0xff; 64]).await.unwrap_err();
    assert_eq!(err.code(), Code::Internal, "garbage: {err:?}");
    assert!(err.message().contains("decode"), "{err:?}");

    let hello = |id: u64, scenario: &str| pb::Hello { worker_id: id, scenario: scenario.into(), num_envs: 2 };
    let err = hello_only(&mut c, hello(9, "no-such-scenario")).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "unknown scenario: {err:?}");
    let err = hello_only(&mut c, hello(1, "")).await.unwrap_err();
    assert_eq!(err.code(), Code::AlreadyExists, "a taken worker id: {err:?}");
    let err = hello_only(&mut c, hello(2, "")).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "a second worker over --max-workers 1: {err:?}");
    let watching = c.watch_policy(pb::WatchPolicyRequest {}).await.expect("one watcher fits");
    let err = c.watch_policy(pb::WatchPolicyRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "a second watcher over --max-watchers 1: {err:?}");
    // A watcher that goes away frees its slot (without waiting for the next policy version).
    drop(watching);
    let deadline = Instant::now() + Duration::from_secs(10);
    while let Err(e) = c.watch_policy(pb::WatchPolicyRequest {}).await {
        assert!(e.code() == Code::ResourceExhausted && Instant::now() < deadline, "the slot was never freed: {e:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let after = wait_for(&mut c, "training on", |s| s.updates >= before.updates + 100).await;
    assert_eq!(after.workers.len(), 1, "only the good worker is connected: {after:?}");
    assert_eq!(after.workers[0].worker_id, 1);
    let _ = std::fs::remove_dir_all(&dir);
}
