//! The learner thread: the learner core fed from worker streams. It drains the inbox, runs
//! updates while the rate limiter allows, publishes every `publish_every` updates, evaluates on
//! the schedule, checkpoints every `schedule.checkpoint_every` updates and when asked to stop,
//! and finishes with a final evaluation. It owns all training state; the async handlers only see
//! what it publishes.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use crl_shared::seeds::evaluation_seeds;
use crl_shared::Status;
use tokio::sync::mpsc::error::TryRecvError;
use tokio::sync::mpsc::Receiver;

use super::state::{Inbound, Published, Shared};
use crate::checkpoint::LearnerSnapshot;
use crate::checkpoint_store::CheckpointStore;
use crate::config::TrainConfig;
use crate::core::LearnerCore;
use crate::trainer::{Progress, TrainObserver};

/// How the learner thread ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The budget is spent and the final evaluation done.
    Finished,
    /// Asked to stop before the end (checkpointed when a checkpoint path is set).
    Stopped,
}

/// Runs training to its budget, from `snap`'s counters. `obs` sees episodes, updates and
/// evaluations (the run directory); `checkpoint`, when set, is where the state is saved.
pub fn run(
    snap: LearnerSnapshot,
    shared: Arc<Shared>,
    mut inbox: Receiver<Inbound>,
    obs: &mut dyn TrainObserver,
    checkpoint: Option<CheckpointStore>,
) -> Result<Ended> {
    crate::fused::flush_denormals();
    let LearnerSnapshot { cfg, scenarios, mut core, progress: mut p } = snap;
    let s = cfg.schedule.clone();
    // Wall time accumulates across restarts.
    let start = Instant::now() - std::time::Duration::from_secs_f64(p.wall_s);
    // (updates, env steps) of the last checkpoint: a stop just after a periodic save would
    // otherwise write the same state again and push an older generation out.
    let last_saved = std::cell::Cell::new((p.updates, p.env_steps));
    let save = |core: &LearnerCore, p: &Progress, obs: &mut dyn TrainObserver| -> Result<()> {
        obs.flush()?;
        if last_saved.replace((p.updates, p.env_steps)) == (p.updates, p.env_steps) && p.updates > 0 {
            return Ok(());
        }
        match &checkpoint {
            Some(store) => {
                let path = store.save(&crate::checkpoint::learner_to_bytes(&cfg, &scenarios, core, p)?)?;
                tracing::info!(updates = p.updates, env_steps = p.env_steps, path = %path.display(), "checkpoint written");
                Ok(())
            }
            None => Ok(()),
        }
    };
    let mut next_eval = match s.eval_every_env_steps {
        0 => u64::MAX,
        every => (p.env_steps / every + 1) * every,
    };
    let mut rate_mark = (Instant::now(), p.updates, p.env_steps, core.samples);
    let mut saw_policy_rows = cfg.worker.demo_steps == 0 || p.env_steps > cfg.worker.demo_steps;
    loop {
        // Everything that has arrived, then updates while the band allows.
        loop {
            let msg = match inbox.try_recv() {
                Ok(m) => m,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => return Ok(Ended::Stopped),
            };
            if handle(&mut core, &shared, &mut p, &mut saw_policy_rows, msg, obs) {
                save(&core, &p, obs)?;
                return Ok(Ended::Stopped);
            }
        }
        if core.ready() && saw_policy_rows {
            let mut limiter = shared.limiter.lock().unwrap();
            if !limiter.is_warm() {
                limiter.set_warm();
                shared.room.notify_waiters();
            }
        }
        let may = shared.limiter.lock().unwrap().may_update();
        if may {
            if core.clone_once()? {
                publish(&core, &shared, p.updates + 1)?;
            }
            let stats = core.update(p.env_steps)?;
            p.updates += 1;
            shared.limiter.lock().unwrap().updated();
            if p.updates.is_multiple_of(s.publish_every) {
                publish(&core, &shared, p.updates)?;
                p.policy_version = p.updates;
            }
            if s.checkpoint_every > 0 && p.updates.is_multiple_of(s.checkpoint_every) {
                p.wall_s = start.elapsed().as_secs_f64();
                save(&core, &p, obs)?;
            }
            if p.updates.is_multiple_of(100) {
                p.wall_s = start.elapsed().as_secs_f64();
                obs.update(&p, &stats);
            }
            if p.updates.is_multiple_of(16) {
                shared.room.notify_waiters();
            }
        } else {
            shared.room.notify_waiters();
            // Nothing to do until a worker sends more.
            match inbox.blocking_recv() {
                Some(m) => {
                    if handle(&mut core, &shared, &mut p, &mut saw_policy_rows, m, obs) {
                        p.wall_s = start.elapsed().as_secs_f64();
                        save(&core, &p, obs)?;
                        return Ok(Ended::Stopped);
                    }
                }
                None => return Ok(Ended::Stopped),
            }
        }
        {
            let mut c = shared.counters.lock().unwrap();
            c.updates = p.updates;
            c.samples = core.samples;
            c.replay_size = core.replay.len() as u64;
            c.inserts = p.env_steps;
            c.episodes = p.episodes;
            c.successes = p.successes;
            let dt = rate_mark.0.elapsed().as_secs_f64();
            if dt >= 1.0 {
                c.updates_per_s = (p.updates - rate_mark.1) as f64 / dt;
                c.inserts_per_s = (p.env_steps - rate_mark.2) as f64 / dt;
                c.samples_per_s = (core.samples - rate_mark.3) as f64 / dt;
                rate_mark = (Instant::now(), p.updates, p.env_steps, core.samples);
            }
        }
        p.wall_s = start.elapsed().as_secs_f64();
        if p.env_steps >= next_eval {
            next_eval += s.eval_every_env_steps;
            evaluate(&core, &cfg, &shared, &p, s.eval_episodes, obs)?;
        }
        if p.env_steps >= s.total_env_steps || (s.time_budget_s > 0.0 && p.wall_s >= s.time_budget_s) {
            publish(&core, &shared, p.updates.max(1))?;
            evaluate(&core, &cfg, &shared, &p, s.final_eval_episodes, obs)?;
            save(&core, &p, obs)?;
            shared.done.send_replace(true);
            return Ok(Ended::Finished);
        }
    }
}

/// Applies one message; true when it asks the thread to stop.
fn handle(
    core: &mut LearnerCore,
    shared: &Shared,
    p: &mut Progress,
    saw_policy_rows: &mut bool,
    msg: Inbound,
    obs: &mut dyn TrainObserver,
) -> bool {
    match msg {
        Inbound::Transitions { worker, blocks, demonstration } => {
            let version = shared.current().version;
            let mut rows = 0u64;
            for b in &blocks {
                core.ingest(worker, b, demonstration);
                rows += b.len() as u64;
                let lag = version.saturating_sub(b.policy_version) as f64;
                let mut c = shared.counters.lock().unwrap();
                c.policy_lag = if p.env_steps == 0 { lag } else { 0.99 * c.policy_lag + 0.01 * lag };
            }
            // Learning starts when demonstrations end (as in the local mode).
            *saw_policy_rows |= !demonstration;
            p.env_steps += rows;
            shared.limiter.lock().unwrap().received(rows);
            if let Some(w) = shared.workers.lock().unwrap().get_mut(&worker) {
                w.transitions += rows;
                w.acting_version = blocks.last().map_or(w.acting_version, |b| b.policy_version);
            }
        }
        Inbound::Episodes { worker, episodes } => {
            // The average is updated here only, so it can be read, advanced and stored back
            // without holding the counters while the run directory writes its rows.
            let mut mean = shared.counters.lock().unwrap().episode_return;
            for e in &episodes {
                mean = if p.episodes == 0 { e.episode_return } else { 0.99 * mean + 0.01 * e.episode_return };
                p.episodes += 1;
                p.successes += (e.status == Status::Success) as u64;
                obs.episode(p, e);
            }
            shared.counters.lock().unwrap().episode_return = mean;
            if let Some(w) = shared.workers.lock().unwrap().get_mut(&worker) {
                w.episodes += episodes.len() as u64;
            }
        }
        Inbound::Gone { worker } => core.drop_source(worker),
        Inbound::Stop => return true,
    }
    false
}

fn publish(core: &LearnerCore, shared: &Shared, version: u64) -> Result<()> {
    let published = Published::new(core.policy().to_weights()?, version, &shared.env, &shared.trained)?;
    shared.policy.send_replace(Arc::new(published));
    Ok(())
}

fn evaluate(
    core: &LearnerCore,
    cfg: &TrainConfig,
    shared: &Shared,
    p: &Progress,
    episodes: u64,
    obs: &mut dyn TrainObserver,
) -> Result<()> {
    let seeds = evaluation_seeds(cfg.schedule.eval_seed, episodes).map_err(anyhow::Error::msg)?;
    let (summary, _) = core.evaluate(&cfg.env, &shared.mix, seeds)?;
    obs.evaluation(p, &summary);
    shared.counters.lock().unwrap().last_evaluation = Some((p.env_steps, summary));
    Ok(())
}
