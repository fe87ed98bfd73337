//! Distributed training end to end: a real `crl learner` and real `crl rollout-worker`
//! processes on loopback, and a real gRPC client.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crl_proto::v1 as pb;
use crl_tests::binary;
use pb::learner_client::LearnerClient;

/// Kills the process when the test ends, pass or fail.
struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn worker(addr: &str, id: u64) -> Proc {
    let child = Command::new(binary("crl"))
        .args(["rollout-worker", "--learner", addr, "--id", &id.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("worker starts");
    Proc(child)
}

async fn status(c: &mut LearnerClient<tonic::transport::Channel>) -> pb::StatusResponse {
    c.status(pb::StatusRequest {}).await.expect("status answers").into_inner()
}

/// Polls `status` until `done` holds or the deadline passes.
async fn wait_for(
    c: &mut LearnerClient<tonic::transport::Channel>,
    what: &str,
    done: impl Fn(&pb::StatusResponse) -> bool,
) -> pb::StatusResponse {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let s = status(c).await;
        if done(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}; last status {s:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "current_thread")]
async fn a_learner_and_two_workers_train_over_grpc_and_survive_worker_loss_and_bad_requests() {
    let dir = std::env::temp_dir().join(format!("crl-dist-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("dist.toml");
    // Small networks (A1) and a small budget keep this short; publish every 20 updates.
    std::fs::write(
        &cfg,
        "[ddpg]\nactor_architecture = \"A1\"\ncritic_architecture = \"A1\"\n[worker]\nnum_envs = 4\n\
         [schedule]\ntotal_env_steps = 1000000\nmin_replay = 256\npublish_every = 20\neval_every_env_steps = 0\nfinal_eval_episodes = 2\n",
    )
    .unwrap();
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let addr = format!("http://{listen}");
    let _learner = Proc(
        Command::new(binary("crl"))
            .args(["learner", "--config", cfg.to_str().unwrap(), "--listen", &listen, "--runs-dir", dir.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("learner starts"),
    );
    let mut client = {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match LearnerClient::connect(addr.clone()).await {
                Ok(c) => break c,
                Err(e) => {
                    assert!(Instant::now() < deadline, "learner never listened: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
        }
    };
    let w1 = worker(&addr, 1);
    let _w2 = worker(&addr, 2);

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
        })
        .await
        .expect("act answers")
        .into_inner();
    assert_eq!(act.actions.len(), 6);
    assert!(act.actions.iter().all(|a| (-1.0..=1.0).contains(a)), "{:?}", act.actions);
    assert!(act.version > 0);

    // Malformed requests get INVALID_ARGUMENT and change nothing.
    let wrong_size =
        pb::ActRequest { input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: vec![0.0; obs_dim + 1] })) };
    let err = client.act(wrong_size).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
    let mut nan = vec![0.0; obs_dim];
    nan[0] = f32::NAN;
    let err = client
        .act(pb::ActRequest { input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: nan })) })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("NaN"), "{}", err.message());
    let bad_task = pb::Task { curvatures: vec![0.0, 0.0], goal_x: 0.1, goal_y: 0.2, obstacles: vec![] };
    let err = client.act(pb::ActRequest { input: Some(pb::act_request::Input::Task(bad_task)) }).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);

    // A task answers too, and a rollout returns a trajectory.
    let task = pb::Task { curvatures: vec![1.0, 2.0, 3.0], goal_x: 0.1, goal_y: 0.2, obstacles: vec![pb::Obstacle { x: 0.3, y: 0.3 }] };
    let r = client.rollout(pb::RolloutRequest { task: Some(task), max_steps: 20 }).await.expect("rollout answers").into_inner();
    assert!(!r.steps.is_empty() && r.steps.len() <= 20);

    // Killing one worker leaves training running on the other.
    drop(w1);
    let before = wait_for(&mut client, "worker 1 to be dropped", |s| s.workers.len() == 1).await;
    let after = wait_for(&mut client, "training to go on with one worker", |s| s.updates >= before.updates + 100).await;
    assert_eq!(after.workers[0].worker_id, 2);

    // A restarted worker reconnects under its id.
    let _w1 = worker(&addr, 1);
    wait_for(&mut client, "worker 1 to reconnect", |s| s.workers.iter().any(|w| w.worker_id == 1 && w.transitions > 0)).await;
    let _ = std::fs::remove_dir_all(&dir);
}
