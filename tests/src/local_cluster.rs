//! A learner and workers as real processes on loopback, and the client calls the tests make
//! of them (`tests/tests/distributed.rs`, `tests/tests/faults.rs`).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crl_proto::v1 as pb;
use pb::learner_client::LearnerClient;

use crate::binary;

/// Kills the process when the test ends, pass or fail.
pub struct Proc(pub Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A `crl learner` process with these arguments, its output discarded.
pub fn learner(args: &[&str]) -> Proc {
    learner_logged(args, None, &[])
}

/// A `crl learner` process whose log (stderr) goes to `log` when given, with extra environment
/// variables.
pub fn learner_logged(args: &[&str], log: Option<&std::path::Path>, env: &[(&str, &str)]) -> Proc {
    crl_process("learner", args, log, env)
}

/// A `crl serve` process (a fixed policy, no training) with these arguments, its output discarded.
pub fn server(args: &[&str]) -> Proc {
    crl_process("serve", args, None, &[])
}

/// `crl <command> <args>`, its log (stderr) in `log` when given, with extra environment variables.
fn crl_process(command: &str, args: &[&str], log: Option<&std::path::Path>, env: &[(&str, &str)]) -> Proc {
    let stderr = match log {
        Some(p) => Stdio::from(std::fs::File::create(p).expect("log file")),
        None => Stdio::null(),
    };
    let child = Command::new(binary("crl"))
        .arg(command)
        .args(args)
        .envs(env.iter().copied())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .unwrap_or_else(|e| panic!("crl {command} starts: {e}"));
    Proc(child)
}

/// Sends `signal` (`-KILL`, `-STOP`, ...) to `pid`.
pub fn signal(pid: u32, signal: &str) {
    assert!(Command::new("kill").args([signal, &pid.to_string()]).status().unwrap().success(), "kill {signal} {pid}");
}

/// Resident memory of `pid` in KiB (Linux `/proc`).
pub fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("process is alive");
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok()).expect("VmRSS")
}

/// Waits (blocking) until `done` holds, failing after `secs`.
pub fn wait_until(what: &str, secs: u64, done: impl Fn() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A value from a Prometheus text page.
pub fn metric(page: &str, name: &str) -> Option<f64> {
    page.lines().find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' '))).and_then(|v| v.trim().parse().ok())
}

/// An empty scratch directory for one test.
pub fn fresh_dir(prefix: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A learner with configuration `cfg` listening on `listen`, its runs under `dir`, plus `extra`.
pub fn learner_in(dir: &std::path::Path, cfg: &std::path::Path, listen: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["--config", cfg.to_str().unwrap(), "--listen", listen, "--runs-dir", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    learner(&args)
}

pub fn worker(addr: &str, id: u64) -> Proc {
    worker_with(addr, id, &[])
}

/// A worker process with extra command-line arguments.
pub fn worker_with(addr: &str, id: u64, extra: &[&str]) -> Proc {
    let child = Command::new(binary("crl"))
        .args(["rollout-worker", "--learner", addr, "--id", &id.to_string()])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("worker starts");
    Proc(child)
}

pub fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("metrics port answers");
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

pub async fn status(c: &mut LearnerClient<tonic::transport::Channel>) -> pb::StatusResponse {
    c.status(pb::StatusRequest {}).await.expect("status answers").into_inner()
}

/// Polls `status` until `done` holds or the deadline passes.
pub async fn wait_for(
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

/// A client, once the learner listens.
pub async fn connect(addr: &str) -> LearnerClient<tonic::transport::Channel> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        match LearnerClient::connect(addr.to_string()).await {
            Ok(c) => return c,
            Err(e) => {
                assert!(Instant::now() < deadline, "learner never listened: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// A small, fast configuration: A1 networks, 4 instances per worker.
pub const SMALL_CONFIG: &str = "[ddpg]\nactor_architecture = \"A1\"\ncritic_architecture = \"A1\"\n[worker]\nnum_envs = 4\n\
     [schedule]\ntotal_env_steps = 1000000\nmin_replay = 256\npublish_every = 20\neval_every_env_steps = 0\nfinal_eval_episodes = 2\n";

/// Runs `cmd` to its end (killed and failed after `secs`), with its output.
pub fn run_to_end(cmd: &mut Command, secs: u64) -> std::process::Output {
    let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("command starts");
    let deadline = Instant::now() + Duration::from_secs(secs);
    while child.try_wait().expect("wait").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("{cmd:?} still running after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().expect("output")
}

/// `msg` as a request carrying `token`.
pub fn with_token<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

/// A gRPC codec that sends bytes as they are and reads the answer as bytes: how a test puts a
/// garbage message on the wire where a protobuf one belongs.
#[derive(Debug, Clone, Copy, Default)]
pub struct RawCodec;

/// The encoder and decoder of [`RawCodec`].
#[derive(Debug, Clone, Copy, Default)]
pub struct RawBytes;

impl tonic::codec::Encoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        let n = bytes::Buf::remaining(src);
        Ok(Some(bytes::Buf::copy_to_bytes(src, n).to_vec()))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawBytes;
    type Decoder = RawBytes;
    fn encoder(&mut self) -> RawBytes {
        RawBytes
    }
    fn decoder(&mut self) -> RawBytes {
        RawBytes
    }
}

/// Calls the unary method `path` (e.g. `/continuum_rl.v1.Learner/Act`) with `body` as the raw
/// message bytes.
pub async fn raw_unary(addr: &str, path: &'static str, body: Vec<u8>) -> Result<Vec<u8>, tonic::Status> {
    let channel = tonic::transport::Endpoint::from_shared(addr.to_string()).unwrap().connect_lazy();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(path);
    grpc.unary(tonic::Request::new(body), path, RawCodec).await.map(tonic::Response::into_inner)
}

/// Opens a worker session that sends only `hello`; the learner's answer to it.
pub async fn hello_only(
    c: &mut LearnerClient<tonic::transport::Channel>,
    hello: pb::Hello,
) -> Result<tonic::Streaming<pb::LearnerMessage>, tonic::Status> {
    let first = pb::WorkerMessage { kind: Some(pb::worker_message::Kind::Hello(hello)) };
    // The stream stays open (pending) after the hello, as a real worker's does.
    let up = tokio_stream::StreamExt::chain(tokio_stream::iter(vec![first]), tokio_stream::pending());
    c.worker_session(up).await.map(tonic::Response::into_inner)
}
