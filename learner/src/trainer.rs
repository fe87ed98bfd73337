//! The local single-node trainer: one [`RolloutWorker`] and the learner core with a fixed
//! interleaving (one env step of every instance, then the updates it has earned), so a run is
//! reproduced bit for bit from its seed. With `schedule.overlap_acting` the worker's step runs on
//! a second thread beside the updates the earlier steps earned: still a fixed schedule, so still
//! reproducible, with the worker one env step behind the learner's actor.

use std::time::Instant;

use anyhow::{Context, Result};
use crl_rollout_worker::{EpisodeSummary, RolloutWorker, TransitionBlock};
use crl_shared::evaluation::Summary;
use crl_shared::inference::MlpInference;
use crl_shared::seeds::evaluation_seeds;
use crl_shared::{Scenario, Status};

use crate::config::TrainConfig;
use crate::core::LearnerCore;
use crate::ddpg::UpdateStats;

/// Something that watches training: the run directory, a progress bar, a test.
pub trait TrainObserver {
    /// A training episode ended.
    fn episode(&mut self, _t: &Progress, _e: &EpisodeSummary) {}
    /// An update ran (called every `log_every` updates with that update's stats).
    fn update(&mut self, _t: &Progress, _s: &UpdateStats) {}
    /// A periodic or final evaluation finished.
    fn evaluation(&mut self, _t: &Progress, _s: &Summary) {}
    /// Asked after each env step; `true` stops training (e.g. Ctrl-C).
    fn should_stop(&mut self) -> bool {
        false
    }
    /// A checkpoint is due (every `schedule.checkpoint_every` updates); the observer writes it.
    fn checkpoint(&mut self, _t: &Trainer) -> Result<()> {
        Ok(())
    }
    /// What has been written so far should reach the disk (a checkpoint was just taken).
    fn flush(&mut self) -> Result<()> {
        Ok(())
    }
}

/// Counters of a run.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Progress {
    /// Env steps, summed over instances.
    pub env_steps: u64,
    /// Gradient updates.
    pub updates: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Training episodes that succeeded.
    pub successes: u64,
    /// Wall time of this process's part of the run, seconds.
    pub wall_s: f64,
    /// Policy version the worker acts with.
    pub policy_version: u64,
}

/// The whole state of a local run: what a checkpoint saves.
pub struct Trainer {
    /// The configuration.
    pub cfg: TrainConfig,
    /// Replay, labels and the algorithm.
    pub core: LearnerCore,
    /// The worker.
    pub worker: RolloutWorker,
    /// Counters.
    pub progress: Progress,
    /// Updates earned but not yet run (fractional replay ratios).
    pub update_credit: f64,
    /// What the worker's instances run, round robin (one scenario, or a mix).
    scenarios: Vec<Scenario>,
    block: TransitionBlock,
    episodes: Vec<EpisodeSummary>,
}

/// Updates between observer `update` calls.
const LOG_EVERY: u64 = 100;

/// The local worker's id (its n-step queues are the ones a checkpoint saves).
pub(crate) const WORKER_ID: u64 = 0;

impl Trainer {
    /// A fresh run.
    pub fn new(cfg: TrainConfig, scenario: Scenario) -> Result<Self> {
        Self::mixed(cfg, vec![scenario])
    }

    /// A fresh run across several scenarios: the worker's instance `i` runs `scenarios[i % len]`,
    /// and evaluations cover each of them on the same seeds ([`crl_shared::evaluation::evaluate_mix`]). Their observations
    /// must have one size (`env.obstacle_slots`).
    pub fn mixed(cfg: TrainConfig, scenarios: Vec<Scenario>) -> Result<Self> {
        cfg.validate().map_err(anyhow::Error::msg)?;
        let first = scenarios.first().context("no scenario to train on")?;
        let obs_dim = crl_shared::observation::ObservationLayout::new(&cfg.env, first.obstacle_count()).dim();
        let mut core = LearnerCore::new(&cfg, obs_dim)?;
        core.nstep_for(WORKER_ID, cfg.worker.num_envs);
        let actor = MlpInference::from_mlp(core.policy())?;
        let worker = RolloutWorker::mixed(WORKER_ID, &cfg.env, &scenarios, cfg.worker.clone(), actor, cfg.seed)?;
        Ok(Self {
            core,
            worker,
            progress: Progress::default(),
            update_credit: 0.0,
            scenarios,
            block: TransitionBlock::default(),
            episodes: Vec::new(),
            cfg,
        })
    }

    /// The scenarios trained on (one, or the mix in its order).
    pub fn scenarios(&self) -> &[Scenario] {
        &self.scenarios
    }

    /// One env step of every instance, then the updates it earned (with `overlap_acting`: beside
    /// the updates the earlier steps earned).
    pub fn step(&mut self, obs: &mut dyn TrainObserver) -> Result<()> {
        if self.cfg.schedule.overlap_acting {
            return self.step_overlapped(obs);
        }
        let demonstrating = self.worker.is_demonstrating();
        self.worker.step(&mut self.block, &mut self.episodes)?;
        let n = self.ingest_block(demonstrating, obs);
        if !self.core.ready() || self.worker.is_demonstrating() {
            // Demonstrations fill the replay; learning starts when they end.
            return Ok(());
        }
        if self.core.clone_once()? {
            self.worker.set_ensemble(acting_members(&self.core, &self.cfg.schedule)?, self.progress.updates + 1);
        }
        self.update_credit += n as f64 * self.cfg.schedule.updates_per_env_step;
        let due = self.take_due_updates();
        let published = run_updates(&mut self.core, &mut self.progress, &self.cfg.schedule, due, obs)?;
        self.publish(published);
        Ok(())
    }

    /// The overlapped step: the updates already earned run on this thread while the worker steps
    /// on another with the actor it holds; then the new block is ingested and earns its updates,
    /// which the next step runs.
    fn step_overlapped(&mut self, obs: &mut dyn TrainObserver) -> Result<()> {
        if self.core.ready() && !self.worker.is_demonstrating() && self.core.clone_once()? {
            self.worker.set_ensemble(acting_members(&self.core, &self.cfg.schedule)?, self.progress.updates + 1);
        }
        let demonstrating = self.worker.is_demonstrating();
        let due = self.take_due_updates();
        let (acted, learned) = std::thread::scope(|scope| {
            let acting = scope.spawn(|| self.worker.step(&mut self.block, &mut self.episodes));
            let learned = run_updates(&mut self.core, &mut self.progress, &self.cfg.schedule, due, obs);
            (acting.join(), learned)
        });
        let published = learned?;
        acted.map_err(|_| anyhow::anyhow!("the worker thread panicked"))??;
        self.publish(published);
        let n = self.ingest_block(demonstrating, obs);
        if self.core.ready() && !self.worker.is_demonstrating() {
            self.update_credit += n as f64 * self.cfg.schedule.updates_per_env_step;
        }
        Ok(())
    }

    /// The whole updates the credit holds, taken out of it (subtracting a whole number is exact,
    /// so this leaves the same fraction as taking them one at a time).
    fn take_due_updates(&mut self) -> u64 {
        let due = self.update_credit.floor();
        self.update_credit -= due;
        due as u64
    }

    /// Hands the worker the policy [`run_updates`] published, if any.
    fn publish(&mut self, published: Option<(Vec<MlpInference>, u64)>) {
        if let Some((members, version)) = published {
            self.worker.set_ensemble(members, version);
            self.progress.policy_version = version;
        }
    }

    /// Hands the worker's last block to the core and counts it and its finished episodes;
    /// returns its env steps.
    fn ingest_block(&mut self, demonstrating: bool, obs: &mut dyn TrainObserver) -> usize {
        let n = self.block.len();
        self.core.ingest(WORKER_ID, &self.block, demonstrating);
        self.progress.env_steps += n as u64;
        for e in self.episodes.drain(..) {
            self.progress.episodes += 1;
            self.progress.successes += (e.status == Status::Success) as u64;
            obs.episode(&self.progress, &e);
        }
        n
    }

    /// Evaluates the current deterministic actor on `episodes` evaluation episodes (of each
    /// scenario of a mix).
    pub fn evaluate(&self, episodes: u64) -> Result<Summary> {
        let seeds = evaluation_seeds(self.cfg.schedule.eval_seed, episodes).map_err(anyhow::Error::msg)?;
        Ok(self.core.evaluate(&self.cfg.env, &self.scenarios, seeds)?.0)
    }

    /// Trains until the step or time budget, evaluating periodically and at the end. Returns the
    /// final evaluation.
    pub fn run(&mut self, obs: &mut dyn TrainObserver) -> Result<Summary> {
        let start = Instant::now();
        let wall0 = self.progress.wall_s;
        let s = self.cfg.schedule.clone();
        let mut next_eval =
            self.progress.env_steps.checked_div(s.eval_every_env_steps).map_or(u64::MAX, |k| (k + 1) * s.eval_every_env_steps);
        while self.progress.env_steps < s.total_env_steps {
            if s.time_budget_s > 0.0 && start.elapsed().as_secs_f64() >= s.time_budget_s {
                break;
            }
            let updates_before = self.progress.updates;
            self.step(obs)?;
            self.progress.wall_s = wall0 + start.elapsed().as_secs_f64();
            if s.checkpoint_every > 0 && self.progress.updates / s.checkpoint_every > updates_before / s.checkpoint_every {
                obs.checkpoint(self)?;
            }
            if self.progress.env_steps >= next_eval {
                next_eval += s.eval_every_env_steps;
                let summary = self.evaluate(s.eval_episodes)?;
                obs.evaluation(&self.progress, &summary);
            }
            if obs.should_stop() {
                break;
            }
        }
        let summary = self.evaluate(s.final_eval_episodes)?;
        self.progress.wall_s = wall0 + start.elapsed().as_secs_f64();
        obs.evaluation(&self.progress, &summary);
        Ok(summary)
    }
}

/// The networks the worker acts with: the policy, or with `schedule.workers_act_with_mean`
/// every student's (the ensemble that is evaluated).
fn acting_members(core: &LearnerCore, schedule: &crate::config::ScheduleConfig) -> Result<Vec<MlpInference>> {
    match schedule.workers_act_with_mean {
        true => core.policies().into_iter().map(|p| Ok(MlpInference::from_mlp(p)?)).collect(),
        false => Ok(vec![MlpInference::from_mlp(core.policy())?]),
    }
}

/// Runs `due` updates and returns the acting networks as of the last publishing point among them
/// (`publish_every`), with their version. The worker does not act in between, so that is the only
/// one it would ever see; the networks are copied out once, not at every publishing point.
fn run_updates(
    core: &mut LearnerCore,
    progress: &mut Progress,
    schedule: &crate::config::ScheduleConfig,
    due: u64,
    obs: &mut dyn TrainObserver,
) -> Result<Option<(Vec<MlpInference>, u64)>> {
    let last_publish = (progress.updates + due) / schedule.publish_every * schedule.publish_every;
    let mut published = None;
    for _ in 0..due {
        let stats = core.update(progress.env_steps)?;
        progress.updates += 1;
        if progress.updates == last_publish {
            published = Some((acting_members(core, schedule)?, progress.updates));
        }
        if progress.updates.is_multiple_of(LOG_EVERY) {
            obs.update(progress, &stats);
        }
    }
    Ok(published)
}
