//! `crl train` and `crl eval`.

use std::io::IsTerminal;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use clap::Args;
use crl_learner::checkpoint::LOCAL_STEM;
use crl_learner::checkpoint_store::CheckpointStore;
use crl_learner::report;
use crl_learner::run_dir::{utc_stamp, RunDir};
use crl_learner::{Progress, TrainConfig, TrainObserver, Trainer};
use crl_rollout_worker::EpisodeSummary;
use crl_shared::controller::{ActionGain, Controller, MeanAction};
use crl_shared::evaluation::{evaluate_mix, EpisodeRecord, Rate, Summary};
use crl_shared::export::ExportedActor;
use crl_shared::inference::{ActorPolicy, MlpInference};
use crl_shared::lookahead::{Lookahead, LookaheadConfig, LookaheadCounts};
use crl_shared::seeds::evaluation_seeds;
use crl_shared::shield::Shield;
use crl_shared::{EnvConfig, Scenario, ScenarioRegistry, Status};
use serde::Serialize;
use serde_json::json;

use crate::sim_commands::EnvSource;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Scenario (overrides the config file's `scenario`); `easy+medium+hard` trains one policy
    /// across several (with `env.obstacle_slots`).
    #[arg(long)]
    scenario: Option<String>,
    /// Training configuration (TOML; any subset of `TrainConfig`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run seed (overrides the config file).
    #[arg(long)]
    seed: Option<u64>,
    /// Env-step budget (overrides `schedule.total_env_steps`).
    #[arg(long)]
    steps: Option<u64>,
    /// Wall-time budget in seconds (overrides `schedule.time_budget_s`).
    #[arg(long)]
    time_budget: Option<f64>,
    /// Experiment name, part of the run directory's name.
    #[arg(long, default_value = "ddpg")]
    name: String,
    /// Where run directories go.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Extra scenarios (TOML `[[scenario]]` tables).
    #[arg(long, value_name = "FILE")]
    scenarios: Option<PathBuf>,
    /// Also copy the trained actor to this path.
    #[arg(long, value_name = "FILE")]
    pub(crate) export: Option<PathBuf>,
    /// Continue a stopped run from its `checkpoint.safetensors` (its configuration is kept;
    /// `--steps` and `--time-budget` may extend the budget).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["scenario", "config", "seed"])]
    pub(crate) resume: Option<PathBuf>,
}

impl TrainArgs {
    /// `--steps` and `--time-budget` over a schedule (new or resumed).
    pub(crate) fn apply_budget(&self, s: &mut crl_learner::config::ScheduleConfig) {
        if let Some(n) = self.steps {
            s.total_env_steps = n;
        }
        if let Some(t) = self.time_budget {
            s.time_budget_s = t;
        }
    }
}

/// Live progress on stderr: one rewritten line on a terminal, a line every 10 s otherwise.
struct ProgressBar {
    start: Instant,
    last: f64,
    tty: bool,
    recent: std::collections::VecDeque<bool>,
    last_eval: Option<f64>,
    total_steps: u64,
}

impl ProgressBar {
    fn print(&mut self, t: &Progress, force: bool) {
        let now = self.start.elapsed().as_secs_f64();
        let every = if self.tty { 0.5 } else { 10.0 };
        if !force && now - self.last < every {
            return;
        }
        let rate = |n: u64| if now > 0.0 { n as f64 / now } else { 0.0 };
        let train =
            if self.recent.is_empty() { 0.0 } else { 100.0 * self.recent.iter().filter(|s| **s).count() as f64 / self.recent.len() as f64 };
        let eval = self.last_eval.map_or("-".into(), |e| format!("{:.0}%", 100.0 * e));
        let line = format!(
            "[{:>6.0}s] steps {}/{} ({:.0}/s) updates {} ({:.0}/s) episodes {} train-success(last 100) {:.0}% eval {}",
            now,
            t.env_steps,
            self.total_steps,
            rate(t.env_steps),
            t.updates,
            rate(t.updates),
            t.episodes,
            train,
            eval
        );
        if self.tty {
            eprint!("\r{line}\x1b[K");
        } else {
            eprintln!("{line}");
        }
        self.last = now;
    }
}

struct Observers<'a> {
    run: &'a mut RunDir,
    bar: ProgressBar,
    checkpoint: CheckpointStore,
}

impl TrainObserver for Observers<'_> {
    fn episode(&mut self, t: &Progress, e: &EpisodeSummary) {
        self.run.episode(t, e);
        self.bar.recent.push_back(e.status == Status::Success);
        if self.bar.recent.len() > 100 {
            self.bar.recent.pop_front();
        }
        self.bar.print(t, false);
    }
    fn update(&mut self, t: &Progress, s: &crl_learner::ddpg::UpdateStats) {
        self.run.update(t, s);
        self.bar.print(t, false);
    }
    fn evaluation(&mut self, t: &Progress, s: &Summary) {
        self.run.evaluation(t, s);
        self.bar.last_eval = Some(s.success.rate);
        self.bar.print(t, true);
    }
    fn checkpoint(&mut self, t: &Trainer) -> Result<()> {
        self.run.flush()?;
        self.checkpoint.save(&crl_learner::checkpoint::to_bytes(t)?).map(drop)
    }
}

/// A training configuration file, parsed and validated; errors name the file.
pub(crate) fn read_config(path: &Path) -> Result<TrainConfig> {
    TrainConfig::from_toml_file(path).map_err(anyhow::Error::msg)
}

fn load_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match &a.config {
        Some(p) => read_config(p)?,
        None => TrainConfig::default(),
    };
    if let Some(s) = &a.scenario {
        cfg.scenario = s.clone();
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    a.apply_budget(&mut cfg.schedule);
    cfg.validate().map_err(anyhow::Error::msg)?;
    Ok(cfg)
}

/// A new run: its resolved configuration, scenario, and run directory (named
/// `<scenario>-<name>-s<seed>-<UTC time>`, holding `config.toml`).
pub(crate) struct FreshRun {
    pub(crate) cfg: TrainConfig,
    /// One scenario, or a mix (`easy+medium+hard`).
    pub(crate) scenarios: Vec<crl_shared::Scenario>,
    pub(crate) path: PathBuf,
    pub(crate) run: RunDir,
}

/// Resolves `a` into a configuration and scenario and opens the new run's directory (`pinned`,
/// or a new one under `--runs-dir`); `crl train` and `crl learner` start runs the same way.
pub(crate) fn start_run(a: &TrainArgs, pinned: Option<&Path>) -> Result<FreshRun> {
    let cfg = load_config(a)?;
    let reg = EnvSource { env_config: None, scenarios: a.scenarios.clone() }.load()?.1;
    let scenarios = reg.get_mix(&cfg.scenario)?;
    let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let path = match pinned {
        Some(p) => p.to_path_buf(),
        None => a.runs_dir.join(format!("{}-{}-s{}-{}", cfg.scenario, a.name, cfg.seed, utc_stamp(now))),
    };
    let run = RunDir::open(&path, false)?;
    std::fs::write(path.join("config.toml"), toml::to_string_pretty(&cfg)?)?;
    Ok(FreshRun { cfg, scenarios, path, run })
}

pub fn train(a: TrainArgs) -> Result<()> {
    let (mut trainer, run_path, mut run) = match &a.resume {
        Some(dir) => {
            let mut trainer = crl_learner::checkpoint::load(&CheckpointStore::new(dir, LOCAL_STEM, 1))?;
            a.apply_budget(&mut trainer.cfg.schedule);
            eprintln!("crl: resuming {} at {} env steps, {} updates", dir.display(), trainer.progress.env_steps, trainer.progress.updates);
            let run = RunDir::open(dir, true)?;
            (trainer, dir.clone(), run)
        }
        None => {
            let fresh = start_run(&a, None)?;
            (Trainer::mixed(fresh.cfg, fresh.scenarios)?, fresh.path, fresh.run)
        }
    };
    let cfg = trainer.cfg.clone();
    eprintln!("crl: training {} up to {} env steps in {}", cfg.scenario, cfg.schedule.total_env_steps, run_path.display());
    let bar = ProgressBar {
        start: Instant::now(),
        last: 0.0,
        tty: std::io::stderr().is_terminal(),
        recent: Default::default(),
        last_eval: None,
        total_steps: cfg.schedule.total_env_steps,
    };
    let store = CheckpointStore::new(&run_path, LOCAL_STEM, cfg.schedule.keep_checkpoints);
    let mut obs = Observers { run: &mut run, bar, checkpoint: store.clone() };
    let summary = trainer.run(&mut obs)?;
    obs.bar.print(&trainer.progress, true);
    if obs.bar.tty {
        eprintln!();
    }
    run.flush()?;
    let actor = ExportedActor {
        weights: trainer.core.policy().to_weights()?,
        env: cfg.env.clone(),
        scenario: cfg.scenario.clone(),
        version: trainer.progress.updates,
    };
    let bytes = actor.to_bytes().map_err(anyhow::Error::msg)?;
    std::fs::write(run_path.join("actor.safetensors"), &bytes)?;
    for (k, weights) in trainer.core.policies().into_iter().enumerate().skip(1) {
        let student = ExportedActor { weights: weights.to_weights()?, ..actor.clone() };
        std::fs::write(run_path.join(format!("actor-student{k}.safetensors")), student.to_bytes().map_err(anyhow::Error::msg)?)?;
    }
    if let Some(p) = &a.export {
        std::fs::write(p, &bytes).with_context(|| format!("cannot write {}", p.display()))?;
    }
    let report = json!({ "progress": trainer.progress, "final_evaluation": summary });
    std::fs::write(run_path.join("final_eval.json"), serde_json::to_string_pretty(&report)?)?;
    store.save(&crl_learner::checkpoint::to_bytes(&trainer)?)?;
    // A mix draws its last scenario (the hardest, in the usual easy+medium+hard order).
    let drawn = trainer.scenarios().last().context("a trainer has a scenario")?;
    match crl_learner::figures::write_run_figures(&run_path, &actor, drawn, cfg.schedule.eval_seed) {
        Ok(files) => eprintln!("crl: figures in {}", files[0].parent().map(|p| p.display().to_string()).unwrap_or_default()),
        // Figures are a convenience; a missing font must not throw away a finished run.
        Err(e) => eprintln!("crl: warning: figures not drawn: {e:#}"),
    }
    out!("{}", summary.table())?;
    outln!(
        "{:<22}{:.1} s ({} env steps, {} updates)",
        "training wall time",
        trainer.progress.wall_s,
        trainer.progress.env_steps,
        trainer.progress.updates
    )?;
    outln!("{:<22}{}", "run directory", run_path.display())?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct ActArgs {
    /// Exported actor.
    #[arg(long, value_name = "FILE")]
    policy: PathBuf,
    /// One observation, comma-separated, in the actor's layout (`observation_fields`).
    #[arg(long, allow_hyphen_values = true)]
    obs: String,
}

/// `crl act`: the deterministic action of an exported actor for one observation, as JSON.
pub fn act(a: ActArgs) -> Result<()> {
    let actor = load_actor(&a.policy)?;
    let obs: Vec<f32> = a
        .obs
        .split(',')
        .enumerate()
        .map(|(i, v)| {
            let x: f32 = v.trim().parse().with_context(|| format!("--obs value {} is {:?}, not a number", i + 1, v.trim()))?;
            if x.is_finite() {
                Ok(x)
            } else {
                bail!("--obs value {} is {x}, expected a finite number", i + 1)
            }
        })
        .collect::<Result<_>>()?;
    if obs.len() != actor.weights.spec.in_dim {
        bail!("--obs has {} values, the actor expects {}", obs.len(), actor.weights.spec.in_dim);
    }
    let net = MlpInference::from_weights(&actor.weights).map_err(anyhow::Error::msg)?;
    let action = net.act(&obs, 1).map_err(anyhow::Error::msg)?;
    outln!("{}", json!({ "action": action, "version": actor.version }))?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct FiguresArgs {
    /// A run directory (with `actor.safetensors` and `episodes.csv`).
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// First evaluation seed of the traced test episodes.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Extra scenarios (TOML `[[scenario]]` tables).
    #[arg(long, value_name = "FILE")]
    scenarios: Option<PathBuf>,
}

/// `crl figures`: the paper's Figures 4-7 for a finished run.
pub fn figures(a: FiguresArgs) -> Result<()> {
    let actor = load_actor(&a.run.join("actor.safetensors"))?;
    let reg = EnvSource { env_config: None, scenarios: a.scenarios.clone() }.load()?.1;
    let mix = reg.get_mix(&actor.scenario)?;
    let scenario = mix.last().context("a mix names at least one scenario")?;
    for f in crl_learner::figures::write_run_figures(&a.run, &actor, scenario, a.seed)? {
        outln!("{}", f.display())?;
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct CurvesArgs {
    /// Output PNG.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Run directories (each with `actor.safetensors` and `evals.csv`); each is one line, labelled
    /// by its folder name, in the panel of the scenario it trained on.
    #[arg(required = true, value_name = "RUN")]
    runs: Vec<PathBuf>,
}

/// `crl curves`: the time-to-success figure of the report, for any runs.
pub fn curves(a: CurvesArgs) -> Result<()> {
    let mut panels: Vec<(String, Vec<crl_learner::figures::SuccessCurve>)> = Vec::new();
    for run in &a.runs {
        let scenario = load_actor(&run.join("actor.safetensors"))?.scenario;
        let cols = crl_learner::run_dir::read_columns(&run.join("evals.csv"), &["wall_s", "success"])?;
        let points: Vec<(f64, f64)> = cols[0].iter().copied().zip(cols[1].iter().copied()).collect();
        let label = run.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| run.display().to_string());
        match panels.iter_mut().find(|(s, _)| *s == scenario) {
            Some((_, lines)) => lines.push((label, points)),
            None => panels.push((scenario, vec![(label, points)])),
        }
    }
    crl_learner::figures::time_to_success(&a.out, &panels)?;
    outln!("{}", a.out.display())?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Exported actor (`actor.safetensors` of a run, or a file under policies/). Several
    /// (`--policy A B`), trained with one environment configuration, act as an ensemble: the
    /// mean of their actions.
    #[arg(long, value_name = "FILE", num_args = 1.., required = true)]
    policy: Vec<PathBuf>,
    /// Scenario; defaults to the one the actor was trained on (each of a mix, with one summary).
    #[arg(long)]
    scenario: Option<String>,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// First episode seed.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Extra scenarios (TOML `[[scenario]]` tables).
    #[arg(long, value_name = "FILE")]
    scenarios: Option<PathBuf>,
    /// Put a one-step safety shield in front of the policy that keeps this many metres beyond
    /// the collision distance (`crl_shared::shield`); reported as a shielded policy.
    #[arg(long, value_name = "METRES")]
    shield: Option<f64>,
    /// Multiply the policies' (mean) action by this gain and clamp it to the action range
    /// (`crl_shared::controller::ActionGain`): a probe of how much of a failure is pace. Not
    /// with `--shield`, `--lookahead` or `--lookahead-each`.
    #[arg(long, value_name = "GAIN", default_value_t = 1.0, conflicts_with_all = ["shield", "lookahead", "lookahead_each"])]
    action_gain: f64,
    /// Plan with this many rollouts of the policy on copies of the env before acting
    /// (`crl_shared::lookahead`, the policy's own among them); reported as a look-ahead. Several
    /// counts (`--lookahead 32 64`) give a look-ahead with each, every episode planned by each
    /// on a copy of the env and following the best. Not with `--shield`: a rollout's detour
    /// would step past the shield.
    #[arg(long, value_name = "ROLLOUTS", num_args = 1.., conflicts_with = "shield")]
    lookahead: Vec<usize>,
    /// Largest constant action offset of a look-ahead rollout's detour, per component.
    #[arg(long, default_value_t = LookaheadConfig::default().detour_size, requires = "lookahead")]
    detour_size: f32,
    /// Longest detour of a look-ahead rollout, steps.
    #[arg(long, default_value_t = LookaheadConfig::default().detour_steps, requires = "lookahead")]
    detour_steps: u32,
    /// Most legs of a look-ahead rollout's detour: each rollout draws 1 to this many, each a
    /// constant offset of its own for a length of its own.
    #[arg(long, default_value_t = LookaheadConfig::default().detour_legs, requires = "lookahead")]
    detour_legs: u32,
    /// Largest gain of a look-ahead rollout: each perturbed one scales its actions by a gain
    /// drawn from 1 to this (1: none).
    #[arg(long, default_value_t = LookaheadConfig::default().detour_gain, requires = "lookahead")]
    detour_gain: f32,
    /// Steps of a look-ahead plan that misses the goal taken before planning again.
    #[arg(long, default_value_t = LookaheadConfig::default().replan_every, requires = "lookahead")]
    replan_every: u32,
    /// Plan again from scratch, not against the rest of the plan before (as before session 38).
    #[arg(long, requires = "lookahead")]
    replan_from_scratch: bool,
    /// With several `--policy`, give each its own look-ahead (one per `--lookahead` count), not
    /// their mean action one: every episode is planned by each of them on a copy of the env, and
    /// follows the best.
    #[arg(long, requires = "lookahead")]
    lookahead_each: bool,
    /// Also report success over the episodes the solvability oracle solves within the step cap
    /// (the grid search of `crl report`, on every core), and the solvable episodes missed.
    #[arg(long)]
    solvable: bool,
    /// Read the oracle's verdicts from this directory when they are there, and keep them there
    /// (`crl report`'s cache files; `docs/results/runs` holds the first 100 of each scenario).
    #[arg(long, value_name = "DIR", requires = "solvable")]
    oracle_cache: Option<PathBuf>,
}

/// Success over the episodes the solvability oracle solves within the step cap.
#[derive(Debug, Serialize)]
struct OverSolvable {
    /// The oracle's grid spacing, 1/m.
    grid_step: f64,
    success: Rate,
    /// Seeds of the solvable episodes not reached.
    missed: Vec<u64>,
}

impl std::fmt::Display for OverSolvable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let missed: Vec<String> = self.missed.iter().map(u64::to_string).collect();
        write!(f, "{}/{} {} (oracle grid {} 1/m)", self.success.count, self.success.total, self.success, self.grid_step)?;
        if !missed.is_empty() {
            write!(f, "; missed seeds {}", missed.join(" "))?;
        }
        Ok(())
    }
}

/// [`OverSolvable`] of `records`, the episodes of `scenario` from `seeds`, the oracle's verdicts
/// read from or kept in `cache` where one is given.
fn over_solvable(
    env: &EnvConfig,
    scenario: &Scenario,
    seeds: Range<u64>,
    records: &[EpisodeRecord],
    cache: Option<&Path>,
) -> Result<OverSolvable> {
    let grid_step = report::SOLVABILITY_GRID;
    let verdicts = report::cached_oracle_verdicts(cache, env, scenario, seeds, grid_step)?;
    let missed = records
        .iter()
        .filter(|e| e.status != Status::Success && verdicts.is_solvable(e.seed, env.max_steps) == Some(true))
        .map(|e| e.seed)
        .collect();
    Ok(OverSolvable { grid_step, success: verdicts.success_over_solvable(records, env.max_steps), missed })
}

/// What the look-aheads of [`evaluate_planned`] did.
pub(crate) struct Planned {
    /// Look-aheads run (controllers times rollout counts).
    pub members: usize,
    /// Their counts, summed.
    pub counts: LookaheadCounts,
}

/// [`evaluate_mix`] of `acting`'s one controller, or, with look-ahead configurations (one per
/// set of `acting`), of a look-ahead of each controller of each set, the episode following the
/// best of them (`Lookahead::best_of_each`); with a look-ahead also its member count and counts
/// (summed over the members).
pub(crate) fn evaluate_planned(
    env: &EnvConfig,
    scenarios: &[Scenario],
    acting: Vec<Vec<&mut dyn Controller>>,
    lookahead: &[LookaheadConfig],
    seeds: Range<u64>,
) -> Result<(Summary, Vec<EpisodeRecord>, Option<Planned>)> {
    debug_assert_eq!(acting.len(), lookahead.len().max(1), "one set of controllers per look-ahead configuration");
    if lookahead.is_empty() {
        let mut one: Vec<&mut dyn Controller> = acting.into_iter().flatten().collect();
        debug_assert_eq!(one.len(), 1, "several controllers act only in a look-ahead");
        let (summary, records) = evaluate_mix(env, scenarios, &mut *one[0], seeds)?;
        return Ok((summary, records, None));
    }
    let mut planners = acting
        .into_iter()
        .zip(lookahead)
        .flat_map(|(set, &cfg)| set.into_iter().map(move |c| Lookahead::new(c, cfg)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("--lookahead: {e}"))?;
    let members = planners.len();
    let (summary, records) = match planners.as_mut_slice() {
        [one] => evaluate_mix(env, scenarios, one, seeds)?,
        each => {
            let mut best =
                Lookahead::best_of_each(each.iter_mut().map(|p| p as &mut dyn Controller).collect()).map_err(anyhow::Error::msg)?;
            evaluate_mix(env, scenarios, &mut best, seeds)?
        }
    };
    let counts = planners.iter().map(Lookahead::counts).fold(LookaheadCounts::default(), |sum, c| sum + c);
    Ok((summary, records, Some(Planned { members, counts })))
}

/// Loads the actors of `paths` (one or more), refusing one trained with another environment
/// configuration than the first: policies evaluated together read the same observations.
pub(crate) fn load_alike(paths: &[PathBuf]) -> Result<Vec<ExportedActor>> {
    let members = paths.iter().map(|p| load_actor(p)).collect::<Result<Vec<_>>>()?;
    if let Some(i) = members.iter().position(|m| m.env != members[0].env) {
        bail!(
            "{} was trained with another environment configuration than {}; an ensemble averages policies that read the same observations",
            paths[i].display(),
            paths[0].display()
        );
    }
    Ok(members)
}

/// `copies` sets of controllers of `members`, one per look-ahead: each look-ahead borrows the
/// controllers it rolls out.
pub(crate) fn actor_sets(members: &[ExportedActor], copies: usize) -> Result<Vec<Vec<ActorPolicy>>> {
    (0..copies)
        .map(|_| members.iter().map(|m| ActorPolicy::from_weights(&m.weights)).collect::<Result<Vec<_>, _>>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)
}

/// Loads an exported actor file with a message that names it.
pub fn load_actor(path: &Path) -> Result<ExportedActor> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read policy {}", path.display()))?;
    ExportedActor::from_bytes(&bytes)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("policy {} is not a usable actor", path.display()))
}

pub fn eval(a: EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let members = load_alike(&a.policy)?;
    let actor = &members[0];
    let mut reg = ScenarioRegistry::default();
    if let Some(p) = &a.scenarios {
        reg.load_toml_str(&std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?)?;
    }
    // Without --scenario, a policy trained on a mix is evaluated on every scenario of it.
    let scenarios = reg.get_mix(a.scenario.as_deref().unwrap_or(&actor.scenario))?;
    for (m, path) in members.iter().zip(&a.policy) {
        for s in &scenarios {
            m.check_fits(s).map_err(anyhow::Error::msg).with_context(|| format!("policy {}", path.display()))?;
        }
    }
    if a.solvable && scenarios.len() > 1 {
        bail!("--solvable judges one scenario, and {} is a mix of {}; name one with --scenario", actor.scenario, scenarios.len());
    }
    if let Some(s) = scenarios.iter().find(|s| a.solvable && s.motion.is_some()) {
        bail!("--solvable judges still obstacles, and {} moves them", s.name);
    }
    let seeds = evaluation_seeds(a.seed, a.episodes).map_err(anyhow::Error::msg)?;
    let lookahead: Vec<LookaheadConfig> = a
        .lookahead
        .iter()
        .map(|&rollouts| LookaheadConfig {
            rollouts,
            detour_size: a.detour_size,
            detour_steps: a.detour_steps,
            detour_legs: a.detour_legs,
            detour_gain: a.detour_gain,
            replan_every: a.replan_every,
            keep_incumbent: !a.replan_from_scratch,
        })
        .collect();
    let mut actors = actor_sets(&members, lookahead.len().max(1))?;
    let mut means: Vec<MeanAction>;
    let mut acting: Vec<Vec<&mut dyn Controller>> =
        actors.iter_mut().map(|set| set.iter_mut().map(|p| p as &mut dyn Controller).collect()).collect();
    // Without `--lookahead-each` the policies of a set act as one, by their mean action.
    if !a.lookahead_each {
        means = acting.into_iter().map(MeanAction::new).collect::<Result<_, _>>().map_err(anyhow::Error::msg)?;
        acting = means.iter_mut().map(|m| vec![m as &mut dyn Controller]).collect();
    }
    let mut gains: Vec<ActionGain>;
    if a.action_gain != 1.0 {
        gains = acting
            .into_iter()
            .flatten()
            .map(|c| ActionGain::new(c, a.action_gain))
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("--action-gain: {e}"))?;
        acting = gains.iter_mut().map(|g| vec![g as &mut dyn Controller]).collect();
    }
    let (summary, records, shield, lookahead) = match a.shield {
        None => {
            let (summary, records, planned) = evaluate_planned(&actor.env, &scenarios, acting, &lookahead, seeds.clone())?;
            let rollouts: Vec<usize> = lookahead.iter().map(|c| c.rollouts).collect();
            let planned =
                planned.map(|p| json!({ "config": lookahead[0], "rollout_counts": rollouts, "members": p.members, "counts": p.counts }));
            (summary, records, None, planned)
        }
        Some(margin) => {
            // `--shield` conflicts with `--lookahead`, which `--lookahead-each` requires: one
            // set, acting by the policies' mean action.
            let [policy] = <[_; 1]>::try_from(acting.into_iter().flatten().collect::<Vec<_>>())
                .map_err(|_| anyhow::anyhow!("--shield guards the policies' mean action"))?;
            let mut shield = Shield::new(policy, margin).map_err(|e| anyhow::anyhow!("--shield: {e}"))?;
            let (summary, records) = evaluate_mix(&actor.env, &scenarios, &mut shield, seeds.clone())?;
            (summary, records, Some(json!({ "margin": margin, "counts": shield.counts() })), None)
        }
    };
    let solvable = match a.solvable {
        true => Some(over_solvable(&actor.env, &scenarios[0], seeds, &records, a.oracle_cache.as_deref())?),
        false => None,
    };
    if a.json {
        let mut out = json!({ "summary": summary, "episodes": records, "policy_version": actor.version });
        if let Some(solvable) = &solvable {
            out["solvable"] = serde_json::to_value(solvable)?;
        }
        if let Some(shield) = shield {
            out["shield"] = shield;
        }
        if let Some(lookahead) = lookahead {
            out["lookahead"] = lookahead;
        }
        outln!("{}", serde_json::to_string_pretty(&out)?)?;
    } else {
        out!("{}", summary.table())?;
        if let Some(shield) = shield {
            outln!("shield: {shield}")?;
        }
        if let Some(lookahead) = lookahead {
            outln!("lookahead: {lookahead}")?;
        }
        if let Some(solvable) = solvable {
            outln!("over solvable: {solvable}")?;
        }
    }
    Ok(())
}
