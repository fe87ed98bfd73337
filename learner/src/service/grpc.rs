//! The `continuum_rl.v1.Learner` service: thin handlers over [`Shared`]. The worker session
//! validates every message before anything reaches the learner thread.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crl_proto::v1 as pb;
use crl_rollout_worker::client::{status_from_name, status_name};
use crl_rollout_worker::EpisodeSummary;
use crl_shared::controller::{run_until_done, Controller};
use crl_shared::inference::{ActorPolicy, MlpInference};
use crl_shared::kinematics::SECTIONS;
use crl_shared::lookahead::{Lookahead, LookaheadConfig};
use crl_shared::shield::{shield_action, Verdict};
use crl_shared::{Env, Status as EpStatus};
use pb::learner_message::Kind as Down;
use pb::worker_message::Kind as Up;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::state::{Inbound, Shared, WorkerInfo};
use super::validate;
use super::Limits;
use crl_proto::auth::{Role, Tokens};

/// The service.
pub struct LearnerService {
    shared: Arc<Shared>,
    tokens: Tokens,
    max_workers: usize,
    /// One per query (`Act`, `GetPolicy`, `Rollout`, `Status`) in flight.
    queries: Slots,
    /// One per open `WatchPolicy` stream.
    watchers: Slots,
}

/// A fixed number of slots; over it a caller is refused at once with RESOURCE_EXHAUSTED rather
/// than queued, so a flood cannot grow memory (clients retry with backoff).
#[derive(Debug, Clone)]
pub struct Slots {
    free: Arc<Semaphore>,
    /// The flag that sets the bound, for the message.
    flag: &'static str,
}

impl Slots {
    /// `n` slots, bounded by the command-line flag `flag`.
    pub fn new(n: usize, flag: &'static str) -> Self {
        Self { free: Arc::new(Semaphore::new(n)), flag }
    }

    /// A slot for `call`, held until the permit drops.
    pub fn take(&self, call: &str) -> Result<OwnedSemaphorePermit, Status> {
        self.free
            .clone()
            .try_acquire_owned()
            .map_err(|_| Status::resource_exhausted(format!("{call}: this server is at its limit ({}); retry with backoff", self.flag)))
    }
}

impl LearnerService {
    /// Serves `shared` to callers holding one of `tokens` (everyone when it is open), within
    /// `limits`.
    pub fn new(shared: Arc<Shared>, tokens: Tokens, limits: Limits) -> Self {
        Self {
            shared,
            tokens,
            max_workers: limits.max_workers,
            queries: Slots::new(limits.max_queries, "--max-queries concurrent queries"),
            watchers: Slots::new(limits.max_watchers, "--max-watchers policy watchers"),
        }
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

fn policy_message(p: &super::state::Published) -> pb::LearnerMessage {
    pb::LearnerMessage {
        kind: Some(Down::Policy(pb::PolicyWeights {
            version: p.version,
            safetensors: p.bytes.as_ref().clone(),
            published_unix_micros: p.published_unix_micros,
        })),
    }
}

/// An environment standing at the start of the episode `t` describes (validated first), in the
/// scenario of the mix that fits it (`validate::task_scenario`).
fn task_env(s: &Shared, t: &pb::Task) -> Result<Env, Status> {
    let scenario = validate::task_scenario(&s.mix, t);
    let episode = validate::task(t, &s.env, scenario)?;
    let mut env = Env::new(s.env.clone(), scenario.clone(), 0).map_err(|e| Status::internal(e.to_string()))?;
    env.reset_to(episode);
    Ok(env)
}

/// `action` (one row) put through the one-step shield keeping `margin`, in place, and what the
/// shield did; without a margin it is left as the policy gave it.
fn shielded(env: &Env, action: &mut [f32], margin: Option<f64>) -> pb::ShieldVerdict {
    let Some(margin) = margin else { return pb::ShieldVerdict::Off };
    let proposed = std::array::from_fn(|i| action[i]);
    let (safe, verdict) = shield_action(env, proposed, margin);
    action.copy_from_slice(&safe);
    match verdict {
        Verdict::Kept => pb::ShieldVerdict::Kept,
        Verdict::Replaced => pb::ShieldVerdict::Replaced,
        Verdict::NoneSafe => pb::ShieldVerdict::NoneSafe,
    }
}

/// One episode of `actor` from `env`'s state, at most `cap` steps: behind the shield where a
/// margin is given, or planned by a look-ahead where its configuration is (never both).
fn roll_out(
    env: &mut Env,
    cap: u32,
    actor: &MlpInference,
    margin: Option<f64>,
    lookahead: Option<LookaheadConfig>,
) -> Result<(Vec<pb::RolloutStep>, EpStatus), Status> {
    let mut policy = ActorPolicy::new(actor.clone());
    let mut planner;
    let ctrl: &mut dyn Controller = match lookahead {
        Some(cfg) => {
            planner = Lookahead::new(&mut policy, cfg).map_err(Status::invalid_argument)?;
            &mut planner
        }
        None => &mut policy,
    };
    let mut steps = Vec::new();
    let mut status = EpStatus::Running;
    run_until_done(std::slice::from_mut(env), ctrl, |_, env, proposed| {
        let mut a = proposed.to_vec();
        let shield = shielded(env, &mut a, margin);
        let out = env.step(&a).map_err(|e| Status::internal(e.to_string()))?;
        let tip = env.tip();
        steps.push(pb::RolloutStep {
            curvatures: env.q().to_vec(),
            tip_x: tip[0],
            tip_y: tip[1],
            action: a,
            error: env.error(),
            shield: shield as i32,
        });
        status = out.status;
        Ok::<_, Status>(out.status.done() || steps.len() >= cap as usize)
    })?;
    Ok((steps, status))
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerService {
    type WorkerSessionStream = BoxStream<pb::LearnerMessage>;

    async fn worker_session(&self, req: Request<Streaming<pb::WorkerMessage>>) -> Result<Response<Self::WorkerSessionStream>, Status> {
        self.tokens.check(req.metadata(), Role::Worker, "WorkerSession")?;
        let shared = self.shared.clone();
        let Some(inbox) = shared.inbox.clone().filter(|_| shared.training()) else {
            return Err(Status::failed_precondition(
                "this learner is not training (serving a policy, or training finished); no workers are needed",
            ));
        };
        let mut up = req.into_inner();
        let hello = match up.next().await {
            Some(Ok(pb::WorkerMessage { kind: Some(Up::Hello(h)) })) => h,
            Some(Ok(_)) => return Err(Status::invalid_argument("the first message of a worker session must be a Hello")),
            Some(Err(e)) => return Err(e),
            None => return Err(Status::invalid_argument("the worker session ended before its Hello")),
        };
        // A worker that names no scenario gets one of the mix by its id (round robin).
        let scenario = match hello.scenario.as_str() {
            "" => &shared.mix[(hello.worker_id % shared.mix.len() as u64) as usize],
            name => shared.mix.iter().find(|s| s.name == name).ok_or_else(|| {
                Status::invalid_argument(format!("worker expects scenario {name:?} but this learner trains {:?}", shared.trained))
            })?,
        };
        let num_envs = if hello.num_envs == 0 { shared.worker_cfg.num_envs as u32 } else { hello.num_envs };
        if num_envs > validate::MAX_NUM_ENVS {
            return Err(Status::invalid_argument(format!("num_envs must lie in 1..={}, got {num_envs}", validate::MAX_NUM_ENVS)));
        }
        let steps_per_message = validate::steps_per_message(num_envs, shared.obs_dim, shared.steps_per_message)?;
        let id = hello.worker_id;
        {
            let mut w = shared.workers.lock().unwrap();
            if w.contains_key(&id) {
                return Err(Status::already_exists(format!("worker id {id} is already connected; give each worker its own --id")));
            }
            if w.len() >= self.max_workers {
                return Err(Status::resource_exhausted(format!(
                    "this learner already has {} workers, its limit (--max-workers); this worker will retry",
                    w.len()
                )));
            }
            w.insert(id, WorkerInfo { num_envs, since: Some(Instant::now()), scenario: scenario.name.clone(), ..WorkerInfo::default() });
        }
        tracing::info!(worker = id, num_envs, scenario = %scenario.name, "worker connected");
        let (tx, rx) = mpsc::channel::<Result<pb::LearnerMessage, Status>>(16);
        let welcome = pb::Welcome {
            env_json: serde_json::to_string(&shared.env).unwrap_or_default(),
            scenario_json: serde_json::to_string(scenario).unwrap_or_default(),
            worker_json: serde_json::to_string(&shared.worker_cfg).unwrap_or_default(),
            run_seed: shared.run_seed ^ id.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            obs_dim: shared.obs_dim as u32,
            act_dim: SECTIONS as u32,
            observation_layout: shared.layout.clone(),
            rows_per_message: num_envs * steps_per_message,
        };
        tokio::spawn(async move {
            let mut policy_rx = shared.policy.subscribe();
            let mut done_rx = shared.done.subscribe();
            let mut stopping_rx = shared.stopping.subscribe();
            let mut outstanding = 0u64;
            let chunk = num_envs as u64 * steps_per_message as u64;
            let end = |reason: &str| tracing::info!(worker = id, reason, "worker session ended");
            let first = policy_rx.borrow_and_update().clone();
            if tx.send(Ok(pb::LearnerMessage { kind: Some(Down::Welcome(welcome)) })).await.is_err()
                || tx.send(Ok(policy_message(&first))).await.is_err()
            {
                end("gone before welcome");
            } else {
                loop {
                    // Keep about two messages' worth of credit with the worker.
                    while outstanding < 2 * chunk && shared.limiter.lock().unwrap().try_grant(chunk) {
                        outstanding += chunk;
                        if tx.send(Ok(pb::LearnerMessage { kind: Some(Down::Credits(pb::Credits { rows: chunk })) })).await.is_err() {
                            break;
                        }
                    }
                    let room = shared.room.notified();
                    tokio::select! {
                        msg = up.next() => match msg {
                            None => { end("worker closed the stream"); break; }
                            Some(Err(e)) => { end(&format!("stream error: {}", e.message())); break; }
                            Some(Ok(pb::WorkerMessage { kind: Some(Up::Transitions(b)) })) => {
                                let demonstration = b.demonstration;
                                match validate::transitions(b, id, num_envs as usize, shared.obs_dim) {
                                    Ok(blocks) => {
                                        let rows: u64 = blocks.iter().map(|b| b.len() as u64).sum();
                                        outstanding = outstanding.saturating_sub(rows);
                                        if inbox.send(Inbound::Transitions { worker: id, blocks, demonstration }).await.is_err() {
                                            break;
                                        }
                                    }
                                    Err(status) => {
                                        tracing::warn!(worker = id, error = status.message(), "refused a transition batch");
                                        let _ = tx.send(Err(status)).await;
                                        break;
                                    }
                                }
                            }
                            Some(Ok(pb::WorkerMessage { kind: Some(Up::Episodes(e)) })) => {
                                if let Err(s) = validate::episodes(&e) {
                                    tracing::warn!(worker = id, error = %s.message(), "refused episode summaries");
                                    let _ = tx.send(Err(s)).await;
                                    break;
                                }
                                let episodes = e.episodes.into_iter().map(|e| EpisodeSummary {
                                    worker_id: id, episode_id: e.episode_id, episode_return: e.episode_return,
                                    length: e.length, status: status_from_name(&e.status).unwrap_or(EpStatus::Truncated),
                                }).collect();
                                if inbox.send(Inbound::Episodes { worker: id, episodes }).await.is_err() {
                                    break;
                                }
                            }
                            Some(Ok(_)) => {
                                let _ = tx.send(Err(Status::invalid_argument("a worker sends Hello only once, first"))).await;
                                break;
                            }
                        },
                        changed = policy_rx.changed() => {
                            if changed.is_err() { break; }
                            let p = policy_rx.borrow_and_update().clone();
                            if tx.send(Ok(policy_message(&p))).await.is_err() { end("gone"); break; }
                        }
                        _ = stopping_rx.changed() => {
                            let _ = tx.send(Err(Status::unavailable("the learner is stopping; reconnect to its successor"))).await;
                            end("learner stopping");
                            break;
                        }
                        _ = done_rx.changed() => {
                            let reason = "training finished".to_string();
                            let _ = tx.send(Ok(pb::LearnerMessage { kind: Some(Down::Shutdown(pb::Shutdown { reason })) })).await;
                            end("training finished");
                            break;
                        }
                        _ = room => {}
                        _ = tokio::time::sleep(Duration::from_millis(200)) => {}
                    }
                }
            }
            shared.limiter.lock().unwrap().revoke(outstanding);
            shared.workers.lock().unwrap().remove(&id);
            let _ = inbox.send(Inbound::Gone { worker: id }).await;
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx)) as Self::WorkerSessionStream))
    }

    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        self.tokens.check(req.metadata(), Role::Reader, "Act")?;
        let _slot = self.queries.take("Act")?;
        let s = &self.shared;
        let r = req.into_inner();
        let margin = validate::shield_margin(r.shield_margin)?;
        let (obs, rows, env) = match r.input {
            Some(pb::act_request::Input::Observations(_)) if margin.is_some() => {
                return Err(Status::invalid_argument(
                    "the shield previews the next step from the robot's state: send a task, not observations",
                ))
            }
            Some(pb::act_request::Input::Observations(o)) => {
                let rows = validate::observations(&o, s.obs_dim)?;
                (o.values, rows, None)
            }
            Some(pb::act_request::Input::Task(t)) => {
                let env = task_env(s, &t)?;
                (env.observation(), 1, Some(env))
            }
            None => return Err(Status::invalid_argument("give either observations or a task")),
        };
        let p = s.current();
        let mut actions = p.actor.act(&obs, rows).map_err(Status::internal)?;
        let shield = env.map_or(pb::ShieldVerdict::Off, |env| shielded(&env, &mut actions, margin));
        Ok(Response::new(pb::ActResponse { version: p.version, rows: rows as u32, actions, shield: shield as i32 }))
    }

    async fn get_policy(&self, req: Request<pb::GetPolicyRequest>) -> Result<Response<pb::Policy>, Status> {
        self.tokens.check(req.metadata(), Role::Reader, "GetPolicy")?;
        let _slot = self.queries.take("GetPolicy")?;
        let s = &self.shared;
        let p = s.current();
        Ok(Response::new(pb::Policy {
            version: p.version,
            safetensors: p.bytes.as_ref().clone(),
            obs_dim: s.obs_dim as u32,
            act_dim: SECTIONS as u32,
            observation_layout: s.layout.clone(),
            scenario: s.trained.clone(),
        }))
    }

    type WatchPolicyStream = BoxStream<pb::PolicyVersion>;

    async fn watch_policy(&self, req: Request<pb::WatchPolicyRequest>) -> Result<Response<Self::WatchPolicyStream>, Status> {
        self.tokens.check(req.metadata(), Role::Reader, "WatchPolicy")?;
        let slot = self.watchers.take("WatchPolicy")?;
        let mut rx = self.shared.policy.subscribe();
        let mut stopping = self.shared.stopping.subscribe();
        let shared = self.shared.clone();
        let (tx, out) = mpsc::channel(4);
        tokio::spawn(async move {
            let _slot = slot; // held for the stream's life
            loop {
                let v = rx.borrow_and_update().version;
                let updates = shared.counters.lock().unwrap().updates;
                if tx.send(Ok(pb::PolicyVersion { version: v, updates })).await.is_err() {
                    break;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { break },
                    // A client that went away frees its slot now, not at the next version
                    // (which, serving a fixed policy, never comes).
                    _ = tx.closed() => break,
                    // The stream would otherwise hold the server's graceful shutdown open.
                    _ = stopping.changed() => {
                        let _ = tx.send(Err(Status::unavailable("the learner is stopping"))).await;
                        break;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out)) as Self::WatchPolicyStream))
    }

    async fn rollout(&self, req: Request<pb::RolloutRequest>) -> Result<Response<pb::RolloutResponse>, Status> {
        self.tokens.check(req.metadata(), Role::Reader, "Rollout")?;
        let _slot = self.queries.take("Rollout")?;
        let s = &self.shared;
        let r = req.into_inner();
        let task = r.task.ok_or_else(|| Status::invalid_argument("a rollout needs a task"))?;
        let margin = validate::shield_margin(r.shield_margin)?;
        let lookahead = validate::lookahead(r.lookahead_rollouts, margin)?;
        let mut env = task_env(s, &task)?;
        let cap = if r.max_steps == 0 { s.env.max_steps } else { r.max_steps.min(s.env.max_steps) };
        let p = s.current();
        let version = p.version;
        // An episode (and a look-ahead's planning, many episodes) is CPU work: off the runtime's
        // threads, so other calls keep being answered.
        let (steps, status) = tokio::task::spawn_blocking(move || roll_out(&mut env, cap, &p.actor, margin, lookahead))
            .await
            .map_err(|e| Status::internal(format!("the rollout stopped: {e}")))??;
        Ok(Response::new(pb::RolloutResponse { version, status: status_name(status).into(), steps }))
    }

    async fn status(&self, req: Request<pb::StatusRequest>) -> Result<Response<pb::StatusResponse>, Status> {
        self.tokens.check(req.metadata(), Role::Reader, "Status")?;
        let _slot = self.queries.take("Status")?;
        let s = &self.shared;
        let c = s.counters.lock().unwrap().clone();
        let workers = s
            .workers
            .lock()
            .unwrap()
            .iter()
            .map(|(id, w)| pb::WorkerStatus {
                worker_id: *id,
                num_envs: w.num_envs,
                transitions: w.transitions,
                episodes: w.episodes,
                env_steps_per_s: w.env_steps_per_s(),
                acting_version: w.acting_version,
                scenario: w.scenario.clone(),
            })
            .collect();
        let last_evaluation = c.last_evaluation.as_ref().map(|(steps, e)| pb::Evaluation {
            env_steps: *steps,
            episodes: e.episodes as u64,
            success: e.success.rate,
            collision: e.collision.rate,
            timeout: e.timeout.rate,
        });
        Ok(Response::new(pb::StatusResponse {
            scenario: s.trained.clone(),
            training: s.training(),
            policy_version: s.current().version,
            updates: c.updates,
            inserts: c.inserts,
            samples: c.samples,
            replay_size: c.replay_size,
            updates_per_s: c.updates_per_s,
            inserts_per_s: c.inserts_per_s,
            episodes: c.episodes,
            successes: c.successes,
            workers,
            last_evaluation,
            policy_lag: c.policy_lag,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::Slots;

    #[test]
    fn slots_refuse_over_the_bound_at_once_and_free_on_drop() {
        let slots = Slots::new(2, "--max-queries concurrent queries");
        let a = slots.take("Act").unwrap();
        let _b = slots.take("Act").unwrap();
        let err = slots.take("Rollout").unwrap_err();
        assert_eq!(err.code(), tonic::Code::ResourceExhausted);
        assert!(err.message().contains("Rollout") && err.message().contains("--max-queries"), "{}", err.message());
        drop(a);
        assert!(slots.take("Act").is_ok(), "a freed slot is taken again");
    }
}
