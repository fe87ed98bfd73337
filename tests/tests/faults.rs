//! Faults, with real processes on loopback: the learner killed (-9) halfway through writing a
//! checkpoint, the newest checkpoint corrupted on disk, the learner stalled (SIGSTOP) while its
//! worker keeps running, a worker killed (-9) mid-stream. After each, training goes on from what
//! was checkpointed, memory stays within the stated bound, and the log says what happened.
//! (A network cut between containers is in `compose.rs`.)

use std::path::{Path, PathBuf};
use std::time::Duration;

use crl_learner::checkpoint::learner_from_bytes;
use crl_learner::checkpoint_store::{CheckpointStore, PAUSE_MID_WRITE_ENV};
use crl_tests::local_cluster::*;

fn saved_updates(path: &Path) -> u64 {
    learner_from_bytes(&std::fs::read(path).unwrap()).unwrap_or_else(|e| panic!("{}: {e:#}", path.display())).progress.updates
}

/// The bound every learner in these tests stays under after its fault (its replay holds a few
/// thousand transitions; the networks, optimiser and buffers take the rest).
const LEARNER_RSS_BOUND_KIB: u64 = 256 * 1024;

fn assert_memory_bounded(p: &Proc, after: &str) {
    let rss = rss_kib(p.0.id());
    eprintln!("learner RSS after {after}: {rss} KiB");
    assert!(rss < LEARNER_RSS_BOUND_KIB, "learner RSS {rss} KiB after {after}, over the {LEARNER_RSS_BOUND_KIB} KiB bound");
}

fn learner_args<'a>(cfg: &'a Path, listen: &'a str, run: &'a Path) -> [&'a str; 6] {
    ["--config", cfg.to_str().unwrap(), "--listen", listen, "--run-dir", run.to_str().unwrap()]
}

/// What every test here starts from: a scratch directory, a small configuration that
/// checkpoints every 50 updates and keeps 3, a run directory and a free loopback address.
struct Setup {
    dir: PathBuf,
    cfg: PathBuf,
    run: PathBuf,
    listen: String,
    addr: String,
}

fn setup(name: &str) -> Setup {
    let dir = fresh_dir(name);
    let cfg = dir.join("small.toml");
    std::fs::write(&cfg, format!("{SMALL_CONFIG}checkpoint_every = 50\nkeep_checkpoints = 3\n")).unwrap();
    let listen = format!("127.0.0.1:{}", free_port());
    Setup { run: dir.join("run"), addr: format!("http://{listen}"), dir, cfg, listen }
}

/// kill -9 while the second checkpoint is half written (a fault-injection pause holds it
/// there): the torn temporary file is ignored, the learner restarts from the first checkpoint,
/// and its worker reconnects and training goes on.
#[tokio::test(flavor = "current_thread")]
async fn a_learner_killed_halfway_through_a_checkpoint_restarts_from_the_last_good_one() {
    let Setup { dir, cfg, run, listen, addr } = setup("crl-fault-torn");
    let (newest, tmp) = (run.join("learner-checkpoint.safetensors"), run.join("learner-checkpoint.tmp"));
    let first = learner_logged(&learner_args(&cfg, &listen, &run), None, &[(PAUSE_MID_WRITE_ENV, "4000")]);
    let _w = worker(&addr, 3);
    // The first checkpoint is complete once the fixed name exists; a temporary file beside it
    // is the second one, paused halfway.
    wait_until("a second checkpoint halfway written", 120, || newest.exists() && tmp.metadata().map(|m| m.len() > 0).unwrap_or(false));
    signal(first.0.id(), "-KILL");
    let torn = learner_from_bytes(&std::fs::read(&tmp).unwrap());
    assert!(torn.is_err(), "the temporary file is torn, so it does not load");
    let saved = saved_updates(&newest);
    assert_eq!(saved, 50, "the first checkpoint holds 50 updates");
    drop(first);

    let log = dir.join("restart.log");
    let second = learner_logged(&learner_args(&cfg, &listen, &run), Some(&log), &[]);
    let mut c = connect(&addr).await;
    let s = status(&mut c).await;
    assert!(s.updates >= saved, "resumed at {} updates, checkpointed {saved}", s.updates);
    wait_for(&mut c, "the worker back and training on", |t| {
        t.workers.iter().any(|w| w.worker_id == 3 && w.transitions > 0) && t.updates >= saved + 100
    })
    .await;
    assert_memory_bounded(&second, "a kill -9 mid-checkpoint and restart");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("resuming") && text.contains("learner-checkpoint.safetensors at"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// One byte of the newest checkpoint flipped: the checksum catches it, the file is set aside as
/// `.corrupt`, the learner resumes from the generation before and says so.
#[tokio::test(flavor = "current_thread")]
async fn a_corrupt_newest_checkpoint_is_set_aside_and_the_one_before_resumed() {
    let Setup { dir, cfg, run, listen, addr } = setup("crl-fault-corrupt");
    let mut first = learner_logged(&learner_args(&cfg, &listen, &run), None, &[]);
    let mut c = connect(&addr).await;
    let _w = worker(&addr, 4);
    wait_for(&mut c, "three checkpoints", |s| s.updates >= 170).await;
    drop(c);
    signal(first.0.id(), "-TERM");
    assert!(first.0.wait().unwrap().success(), "SIGTERM: checkpoint and exit 0");
    let newest = run.join("learner-checkpoint.safetensors");
    let files = CheckpointStore::new(&run, "learner-checkpoint", 3).candidates();
    assert_eq!(files.len(), 3, "keep_checkpoints = 3: the newest and two before it, got {files:?}");
    assert_eq!(files[0], newest);
    let previous = files[1].clone();
    let (latest, fallback) = (saved_updates(&newest), saved_updates(&previous));
    assert!(fallback <= latest, "{fallback} > {latest}");
    // One bit of the last value (in the data section, so the file still parses).
    let mut bytes = std::fs::read(&newest).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&newest, bytes).unwrap();

    let log = dir.join("restart.log");
    let second = learner_logged(&learner_args(&cfg, &listen, &run), Some(&log), &[]);
    let mut c = connect(&addr).await;
    let s = status(&mut c).await;
    assert!(s.updates >= fallback, "resumed at {} updates; the fallback holds {fallback}", s.updates);
    wait_for(&mut c, "training on from the fallback", |t| t.updates >= fallback + 50).await;
    assert_memory_bounded(&second, "a fall-back past a corrupt checkpoint");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("checksum mismatch") && text.contains("fell back"), "{text}");
    let resumed = format!("from {} at", previous.display());
    assert!(text.contains(&resumed) && text.contains(&format!("{fallback} updates")), "no {resumed:?} in {text}");
    assert!(run.join("learner-checkpoint.safetensors.corrupt").exists(), "the bad file is kept aside");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The learner stopped (SIGSTOP) for six seconds while its worker runs: the worker, out of
/// credits, stops stepping and holds its memory (bound: 32 MiB over its size before the stall);
/// on SIGCONT training goes on. Then the worker is killed (-9) mid-stream and the learner's log
/// says the session ended.
#[tokio::test(flavor = "current_thread")]
async fn a_stalled_learner_holds_its_worker_in_bounded_memory_and_a_killed_worker_is_logged() {
    let Setup { dir, cfg, run, listen, addr } = setup("crl-fault-stall");
    let log = dir.join("learner.log");
    let l = learner_logged(&learner_args(&cfg, &listen, &run), Some(&log), &[]);
    let metrics = format!("127.0.0.1:{}", free_port());
    let w = worker_with(&addr, 5, &["--metrics-listen", &metrics]);
    let mut c = connect(&addr).await;
    let before = wait_for(&mut c, "training under way", |s| s.updates >= 100).await;
    drop(c);
    let steps = || metric(&http_get(&metrics, "/metrics"), "crl_worker_env_steps_total").expect("worker steps");
    let rss_before = rss_kib(w.0.id());

    signal(l.0.id(), "-STOP");
    std::thread::sleep(Duration::from_millis(500)); // credits in flight are spent
    let stalled_at = steps();
    let mut rss_max = 0;
    for _ in 0..11 {
        std::thread::sleep(Duration::from_millis(500));
        rss_max = rss_max.max(rss_kib(w.0.id()));
    }
    let stalled_steps = steps() - stalled_at;
    signal(l.0.id(), "-CONT");
    eprintln!("stall: worker {stalled_steps} env steps in 5.5 s; RSS {rss_before} KiB before, at most {rss_max} KiB during");
    assert!(stalled_steps < 1000.0, "the worker kept stepping without credits: {stalled_steps} env steps in 5.5 s");
    assert!(rss_max < rss_before + 32 * 1024, "worker memory grew from {rss_before} KiB to {rss_max} KiB during the stall");

    let mut c = connect(&addr).await;
    let after = wait_for(&mut c, "training on after the stall", |s| s.updates >= before.updates + 200 && s.workers.len() == 1).await;
    assert!(after.inserts > before.inserts);
    assert_memory_bounded(&l, "a 6 s stall");
    drop(c);
    let logged_before = std::fs::read_to_string(&log).unwrap().len();
    signal(w.0.id(), "-KILL");
    wait_until("the learner to log the lost session", 60, || {
        std::fs::read_to_string(&log).map(|t| t[logged_before..].contains("worker session ended")).unwrap_or(false)
    });
    assert_memory_bounded(&l, "a worker killed mid-stream");
    drop(w);
    drop(l);
    let _ = std::fs::remove_dir_all(&dir);
}
