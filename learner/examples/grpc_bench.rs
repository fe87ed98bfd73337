//! Learner ingest capacity, Act latency and weight broadcast over real gRPC on loopback.
//!
//! Run: `cargo run --release -p crl-learner --example grpc_bench [SECTION...]`, sections
//! `ingest`, `broadcast`, `load`, `queries` (default: all).
//!
//! Starts a learner in this process (paper networks, `easy`, replay ratio 0 so it only
//! ingests), then for 1, 2, 4 and 8 synthetic producers (worker sessions streaming valid
//! 64-row batches as fast as credits allow) prints transitions/s received over 3 s, and the
//! latency of 2,000 sequential batch-1 `Act` calls (p50, p99) and their rate. Then a second
//! learner that trains (one update per transition, new weights every `publish_every` updates)
//! and, for 1, 2 and 4 producers, the weight broadcast latency: from the moment the learner
//! starts packing a version to the moment a producer has unpacked it into an actor, as a worker
//! does (one clock, so the difference is exact).
//!
//! `load`: 32 producers against one ingesting learner for 30 s (`LOAD_SECS`), transitions/s and this
//! process's resident memory every 5 s (the replay fills in the first seconds, then memory must
//! stay flat). `queries`: 1, 8 and 64 concurrent clients, each on its own connection, calling
//! batch-1 `Act` for 5 s: calls/s and latency p50/p99. The learner shares this process (and the
//! two cores) with the clients, so the memory figure includes both.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crl_learner::config::TrainConfig;
use crl_learner::trainer::TrainObserver;
use crl_proto::v1 as pb;
use pb::learner_client::LearnerClient;
use pb::learner_message::Kind as Down;
use pb::worker_message::Kind as Up;
use tokio_stream::StreamExt;

// The allocator `crl` uses, so the in-process learner's memory behaves as the real one's.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Quiet;
impl TrainObserver for Quiet {}

/// A worker session that streams synthetic transitions as credits allow until `stop`; with
/// `broadcast`, it unpacks every policy it is sent and records the latency in microseconds.
async fn producer(addr: String, id: u64, stop: Instant, broadcast: Option<Arc<Mutex<Vec<f64>>>>) {
    let mut c = LearnerClient::connect(addr).await.unwrap().max_decoding_message_size(64 << 20);
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tx.send(pb::WorkerMessage { kind: Some(Up::Hello(pb::Hello { worker_id: id, scenario: String::new(), num_envs: 8 })) }).await.unwrap();
    let mut down = c.worker_session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let Some(Ok(pb::LearnerMessage { kind: Some(Down::Welcome(w)) })) = down.next().await else { panic!("no welcome") };
    let (rows, d) = (w.rows_per_message as usize, w.obs_dim as usize);
    let batch = pb::TransitionBatch {
        policy_version: 0,
        episode_ids: vec![0; rows],
        obs: vec![0.1; rows * d],
        actions: vec![0.2; rows * 3],
        rewards: vec![-1.0; rows],
        next_obs: vec![0.1; rows * d],
        terminal: vec![false; rows],
        truncated: vec![false; rows],
        labels: vec![],
        demonstration: false,
    };
    let mut credits = 0u64;
    while Instant::now() < stop {
        while credits < rows as u64 {
            match down.next().await {
                Some(Ok(pb::LearnerMessage { kind: Some(Down::Credits(k)) })) => credits += k.rows,
                Some(Ok(pb::LearnerMessage { kind: Some(Down::Policy(p)) })) => {
                    if let Some(lat) = &broadcast {
                        let exported = crl_shared::export::ExportedActor::from_bytes(&p.safetensors).unwrap();
                        crl_shared::network::Mlp::from_weights(&exported.weights).unwrap();
                        lat.lock().unwrap().push((crl_shared::unix_micros() - p.published_unix_micros) as f64);
                    }
                }
                Some(Ok(_)) => {}
                _ => return,
            }
        }
        credits -= rows as u64;
        if tx.send(pb::WorkerMessage { kind: Some(Up::Transitions(batch.clone())) }).await.is_err() {
            return;
        }
    }
}

/// Starts a learner with `cfg` (paper networks, `easy`) on a free loopback port in a thread of
/// this process; returns its address.
fn start_learner(cfg: TrainConfig) -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let listen: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let scenario = crl_shared::ScenarioRegistry::default().get("easy").unwrap().clone();
    let opts = crl_learner::service::ServeOptions {
        listen,
        metrics_listen: None,
        exit_when_done: false,
        checkpoint: None,
        access: Default::default(),
    };
    let snap = crl_learner::service::fresh(cfg, vec![scenario]).unwrap();
    std::thread::spawn(move || crl_learner::service::train(snap, opts, Box::new(Quiet)));
    format!("http://{listen}")
}

async fn connect(addr: &str) -> LearnerClient<tonic::transport::Channel> {
    loop {
        match LearnerClient::connect(addr.to_string()).await {
            Ok(c) => break c,
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
}

/// The `p`th percentile of sorted values (NaN when there are none).
fn percentile(sorted: &[f64], p: usize) -> f64 {
    sorted.get((sorted.len() * p / 100).min(sorted.len().saturating_sub(1))).copied().unwrap_or(f64::NAN)
}

/// Resident memory in MiB (Linux) of this process, or of the learner named by
/// `BENCH_LEARNER_PID` when it runs apart.
fn rss_mib() -> f64 {
    let pid = std::env::var("BENCH_LEARNER_PID").unwrap_or_else(|_| "self".into());
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(f64::NAN);
    kib / 1024.0
}

/// 32 producers for `LOAD_SECS` (default 30) s: inserts/s and memory per 5 s window.
async fn load(addr: &str) {
    let secs: u64 = std::env::var("LOAD_SECS").ok().and_then(|v| v.parse().ok()).unwrap_or(30);
    let mut client = connect(addr).await;
    let stop = Instant::now() + Duration::from_secs(secs);
    let tasks: Vec<_> = (0..32u64).map(|i| tokio::spawn(producer(addr.to_string(), 1000 + i, stop, None))).collect();
    let mut last = (Instant::now(), client.status(pb::StatusRequest {}).await.unwrap().into_inner().inserts);
    for window in 1..=secs / 5 {
        tokio::time::sleep(Duration::from_secs(5)).await;
        let s = client.status(pb::StatusRequest {}).await.unwrap().into_inner();
        let rate = (s.inserts - last.1) as f64 / last.0.elapsed().as_secs_f64();
        println!(
            "load, 32 producers, {:>2}-{:>2} s: {:>9.0} transitions/s, {} workers connected, replay {}, learner RSS {:.1} MiB",
            (window - 1) * 5,
            window * 5,
            rate,
            s.workers.len(),
            s.replay_size,
            rss_mib()
        );
        last = (Instant::now(), s.inserts);
    }
    for t in tasks {
        let _ = t.await;
    }
}

/// `n` concurrent clients calling batch-1 `Act` for 5 s.
async fn queries(addr: &str, n: usize, obs_dim: usize) {
    let req = pb::ActRequest {
        input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: vec![0.1; obs_dim] })),
        shield_margin: None,
    };
    let stop = Instant::now() + Duration::from_secs(5);
    let t0 = Instant::now();
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let (addr, req) = (addr.to_string(), req.clone());
            tokio::spawn(async move {
                let mut c = connect(&addr).await;
                let (mut lat, mut refused) = (Vec::new(), 0u64);
                while Instant::now() < stop {
                    let t = Instant::now();
                    match c.act(req.clone()).await {
                        Ok(_) => lat.push(t.elapsed().as_secs_f64() * 1e6),
                        Err(_) => refused += 1,
                    }
                }
                (lat, refused)
            })
        })
        .collect();
    let (mut lat, mut refused) = (Vec::new(), 0);
    for t in tasks {
        let (l, r) = t.await.unwrap();
        lat.extend(l);
        refused += r;
    }
    let secs = t0.elapsed().as_secs_f64();
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!(
        "queries, {n:>2} concurrent clients, Act batch 1: {:>6.0} calls/s, p50 {:>6.0} us, p99 {:>6.0} us, {refused} refused",
        lat.len() as f64 / secs,
        percentile(&lat, 50),
        percentile(&lat, 99)
    );
}

fn main() {
    let sections: Vec<String> = std::env::args().skip(1).collect();
    let want = |s: &str| sections.is_empty() || sections.iter().any(|x| x == s);
    let mut cfg = TrainConfig::default();
    cfg.schedule.updates_per_env_step = 0.0;
    cfg.schedule.total_env_steps = u64::MAX / 2;
    cfg.schedule.eval_every_env_steps = 0;
    cfg.schedule.replay_capacity = 200_000;
    // BENCH_LEARNER=http://host:port (and BENCH_LEARNER_PID): a learner in another process, so
    // its memory is read apart from the producers' (`bench/ingest-only.toml`), for `load` and
    // `queries`.
    let addr = std::env::var("BENCH_LEARNER").unwrap_or_else(|_| start_learner(cfg.clone()));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    if want("load") {
        rt.block_on(load(&addr));
    }
    if want("queries") {
        rt.block_on(async {
            let obs_dim = connect(&addr).await.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner().obs_dim as usize;
            for n in [1, 8, 64] {
                queries(&addr, n, obs_dim).await;
            }
        });
    }
    if want("ingest") {
        rt.block_on(async {
            let mut client = connect(&addr).await;
            let mut next_id = 1;
            for n in [1u64, 2, 4, 8] {
                let before = client.status(pb::StatusRequest {}).await.unwrap().into_inner().inserts;
                let t0 = Instant::now();
                let stop = t0 + Duration::from_secs(3);
                let tasks: Vec<_> = (0..n).map(|i| tokio::spawn(producer(addr.clone(), next_id + i, stop, None))).collect();
                next_id += n;
                for t in tasks {
                    let _ = t.await;
                }
                let after = client.status(pb::StatusRequest {}).await.unwrap().into_inner().inserts;
                let rate = (after - before) as f64 / t0.elapsed().as_secs_f64();
                println!("ingest, {n} producer(s) x 8 envs, 64-row batches  {:>10.0} transitions/s", rate);
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            let obs_dim = client.get_policy(pb::GetPolicyRequest {}).await.unwrap().into_inner().obs_dim as usize;
            let req = pb::ActRequest {
                input: Some(pb::act_request::Input::Observations(pb::Observations { rows: 1, values: vec![0.1; obs_dim] })),
                shield_margin: None,
            };
            let mut lat = Vec::new();
            let t0 = Instant::now();
            for _ in 0..2000 {
                let t = Instant::now();
                client.act(req.clone()).await.unwrap();
                lat.push(t.elapsed().as_secs_f64() * 1e6);
            }
            let total = t0.elapsed().as_secs_f64();
            lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
            println!(
                "Act, batch 1, sequential: p50 {:.0} us, p99 {:.0} us, {:.0} calls/s",
                percentile(&lat, 50),
                percentile(&lat, 99),
                2000.0 / total
            );
        });
    }
    if !want("broadcast") {
        return;
    }
    // Broadcast: a learner that trains and publishes every 10 updates (configs/distributed-easy.toml).
    cfg.schedule.updates_per_env_step = 1.0;
    cfg.schedule.publish_every = 10;
    let addr = start_learner(cfg);
    rt.block_on(async {
        let mut client = connect(&addr).await;
        let mut next_id = 1;
        for n in [1u64, 2, 4] {
            let lat = Arc::new(Mutex::new(Vec::new()));
            let before = client.status(pb::StatusRequest {}).await.unwrap().into_inner();
            let t0 = Instant::now();
            let stop = t0 + Duration::from_secs(5);
            let tasks: Vec<_> = (0..n).map(|i| tokio::spawn(producer(addr.clone(), next_id + i, stop, Some(lat.clone())))).collect();
            next_id += n;
            for t in tasks {
                let _ = t.await;
            }
            let after = client.status(pb::StatusRequest {}).await.unwrap().into_inner();
            let mut lat = std::mem::take(&mut *lat.lock().unwrap());
            lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let secs = t0.elapsed().as_secs_f64();
            println!(
                "broadcast, {n} producer(s), publish every 10 updates: {} deliveries, p50 {:.0} us, p99 {:.0} us ({:.0} updates/s)",
                lat.len(),
                percentile(&lat, 50),
                percentile(&lat, 99),
                (after.updates - before.updates) as f64 / secs
            );
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    });
}
