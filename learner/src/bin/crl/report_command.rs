//! `crl report`: trains (or loads) every run the reproduction report needs, evaluates them, the
//! classical baseline and the oracle on the same episodes, and writes `results.md` with its
//! figures. The trainings are `crl train` processes, `--jobs` at a time (the local mode uses one
//! core each).

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use clap::Args;
use crl_learner::report::{self, CommittedPolicies, Job, PolicyEval, Provenance, ReportInputs, RunOutcome, Variant};
use crl_learner::run_dir::utc_stamp;
use crl_learner::TrainConfig;
use crl_shared::controller::Controller;
use crl_shared::controller::{BaselineConfig, JacobianBaseline};
use crl_shared::evaluation::{evaluate, EpisodeRecord, Summary};
use crl_shared::export::ExportedActor;
use crl_shared::inference::ActorPolicy;
use crl_shared::lookahead::LookaheadConfig;
use crl_shared::seeds::evaluation_seeds;
use crl_shared::{CollisionMode, EnvConfig, Scenario, ScenarioRegistry};

use crate::train_commands::{actor_sets, evaluate_planned, load_alike};

/// Env steps per second of one local training run with one update per env step, measured on the
/// development machine (2-core Xeon, one run per core): what the plan's time estimate assumes.
const ENV_STEPS_PER_S: f64 = 180.0;

/// Fewest env steps a budgeted run gets: every one of its 8 environments finishes at least one
/// 500-step episode, so the run has training returns to plot and a convergence episode.
const MIN_STEPS: u64 = 4_000;

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Seeds per Table 5 configuration and scenario.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=100))]
    seeds: u64,
    /// Seeds per ablation (Tables 2 and 3, the open choices); at most `--seeds`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100))]
    ablation_seeds: u64,
    /// Evaluation episodes per run (the protocol: 100).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    episodes: u64,
    /// First evaluation seed (disjoint from training seeds).
    #[arg(long, default_value_t = 1_000_000)]
    eval_seed: u64,
    /// Bound on the training's wall time in minutes: every run still to train gets an equal
    /// share (as its env-step and wall-time budget; at least what one episode per environment
    /// needs). Evaluation and the oracle come on top (the plan says how long). Without it each
    /// configuration trains for its own `schedule.total_env_steps`.
    #[arg(long, conflicts_with = "from_runs")]
    budget_minutes: Option<f64>,
    /// Training runs at a time.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..=64))]
    jobs: u64,
    /// Where the report's training runs go; runs already finished there are reused.
    #[arg(long, default_value = "runs/report")]
    runs_dir: PathBuf,
    /// Train nothing: read every run from this directory (an earlier report's `--runs-dir`).
    #[arg(long, value_name = "DIR")]
    from_runs: Option<PathBuf>,
    /// The Markdown file to write; figures go into a folder beside it named after it.
    #[arg(long, default_value = "docs/results.md")]
    out: PathBuf,
    /// Grid spacing of the solvability oracle, 1/m.
    #[arg(long, default_value_t = report::SOLVABILITY_GRID)]
    oracle_grid: f64,
    /// Our best configuration (default: the built-in copy of configs/dagger-follow.toml).
    #[arg(long, value_name = "FILE")]
    best_config: Option<PathBuf>,
    /// Also evaluate the committed policies in this folder on the report's episodes (`S`, `all`,
    /// `S-body` with `-seed1` and `-seed2`, and `S-moving` where there is one, each
    /// `.safetensors`): each alone, and the whole-body students with a look-ahead each. The
    /// look-ahead takes minutes.
    #[arg(long, value_name = "DIR")]
    policies: Option<PathBuf>,
    /// Rollouts of each whole-body student's look-ahead there; several counts give a look-ahead
    /// with each (`crl eval --lookahead`).
    #[arg(long, value_name = "ROLLOUTS", num_args = 1.., default_values_t = [LookaheadConfig::default().rollouts], requires = "policies")]
    policies_lookahead: Vec<usize>,
}

/// One evaluation per seed: its summary and episodes.
type SeedEvals = Vec<(Summary, Vec<EpisodeRecord>)>;

/// The policy files of one row, read once: their actors, and their paths for the messages.
struct RowFiles {
    paths: Vec<PathBuf>,
    actors: Vec<ExportedActor>,
}

impl RowFiles {
    /// Loads `paths`, which must share their environment (`load_alike`).
    fn load(paths: Vec<PathBuf>) -> Result<Self> {
        Ok(Self { actors: load_alike(&paths)?, paths })
    }

    /// The collision rule the files were trained with.
    fn rule(&self) -> CollisionMode {
        self.actors[0].env.collision
    }
}

/// Each of `files` alone on `scenario`'s episodes of `seeds`.
fn evaluate_files(files: &RowFiles, scenario: &Scenario, seeds: &Range<u64>) -> Result<SeedEvals> {
    files
        .actors
        .iter()
        .zip(&files.paths)
        .map(|(actor, path)| {
            actor.check_fits(scenario).map_err(anyhow::Error::msg).with_context(|| format!("policy {}", path.display()))?;
            let mut policy = ActorPolicy::from_weights(&actor.weights).map_err(anyhow::Error::msg)?;
            Ok(evaluate(&actor.env, scenario, &mut policy, seeds.clone())?)
        })
        .collect()
}

/// The look-ahead of each `--policies-lookahead` count, refused with that flag's name where it
/// cannot run.
fn lookahead_configs(rollouts: &[usize]) -> Result<Vec<LookaheadConfig>> {
    rollouts
        .iter()
        .map(|&rollouts| {
            let cfg = LookaheadConfig { rollouts, ..LookaheadConfig::default() };
            cfg.check().map_err(|e| anyhow::anyhow!("--policies-lookahead: {e}"))?;
            Ok(cfg)
        })
        .collect()
}

/// A look-ahead of each of `files` with each of `rollouts`, the episode following the best
/// (`crl eval --lookahead-each`), and the env steps simulated per episode.
fn evaluate_lookahead_each(files: &RowFiles, scenario: &Scenario, seeds: &Range<u64>, rollouts: &[usize]) -> Result<PolicyEval> {
    let actors = &files.actors;
    let cfgs = lookahead_configs(rollouts)?;
    let mut sets = actor_sets(actors, cfgs.len())?;
    let acting = sets.iter_mut().map(|set| set.iter_mut().map(|p| p as &mut dyn Controller).collect()).collect();
    let (summary, records, planned) = evaluate_planned(&actors[0].env, std::slice::from_ref(scenario), acting, &cfgs, seeds.clone())?;
    let simulated = planned.map(|p| p.counts.simulated_steps as f64 / records.len().max(1) as f64);
    let counts: Vec<String> = rollouts.iter().map(usize::to_string).collect();
    Ok(PolicyEval {
        scenario: scenario.name.clone(),
        what: format!("the three students, a look-ahead of each ({} rollouts), the best episode", counts.join(" and ")),
        evals: vec![(summary, records)],
        judged_by: Some(files.rule()),
        simulated_per_episode: simulated,
    })
}

/// How a row names a collision rule.
fn rule_words(rule: CollisionMode) -> &'static str {
    match rule {
        CollisionMode::Tip => "tip collision",
        CollisionMode::Body => "whole-body collision",
    }
}

/// The committed policies of `dir` on the report's episodes, scenario by scenario.
fn evaluate_committed(dir: &Path, reg: &ScenarioRegistry, seeds: &Range<u64>, rollouts: &[usize]) -> Result<CommittedPolicies> {
    let file = |name: &str| dir.join(format!("{name}.safetensors"));
    // Each row says the collision rule its files were trained with, read from them (`{rule}` in
    // its text stands for that rule's name), and is judged by the oracle of that rule where
    // `judged` (the oracle judges still obstacles only).
    let row = |scenario: &Scenario, what: &str, files: &RowFiles, judged: bool| -> Result<PolicyEval> {
        Ok(PolicyEval {
            scenario: scenario.name.clone(),
            what: what.replace("{rule}", rule_words(files.rule())),
            evals: evaluate_files(files, scenario, seeds)?,
            judged_by: judged.then(|| files.rule()),
            simulated_per_episode: None,
        })
    };
    let all = RowFiles::load(vec![file("all")])?;
    let mut rows = Vec::new();
    for name in report::SCENARIOS {
        let scenario = reg.get(name)?;
        rows.push(row(scenario, &format!("`{name}.safetensors`, {{rule}}"), &RowFiles::load(vec![file(name)])?, true)?);
        rows.push(row(scenario, "`all.safetensors` (one policy for the three scenarios), {rule}", &all, true)?);
        // The students are read once for both their rows.
        let students =
            RowFiles::load(vec![file(&format!("{name}-body")), file(&format!("{name}-body-seed1")), file(&format!("{name}-body-seed2"))])?;
        rows.push(row(scenario, &format!("`{name}-body.safetensors`, `-seed1`, `-seed2` ({{rule}}), alone"), &students, true)?);
        rows.push(evaluate_lookahead_each(&students, scenario, seeds, rollouts)?);
        let moving = file(&format!("{name}-moving"));
        if moving.is_file() {
            let scenario = reg.get(&format!("{name}-moving"))?;
            rows.push(row(scenario, &format!("`{name}-moving.safetensors`, moving obstacles"), &RowFiles::load(vec![moving])?, false)?);
        }
    }
    Ok(CommittedPolicies { dir: dir.display().to_string(), lookahead_rollouts: rollouts.to_vec(), rows })
}

/// Episodes of each periodic evaluation during a report's run (the final one has `--episodes`).
const PERIODIC_EPISODES: u64 = 50;

/// Per-run budget: env steps and a wall-time cap (`None`: the configuration's own).
#[derive(Debug, Clone, Copy)]
struct RunBudget {
    steps: Option<u64>,
    seconds: Option<f64>,
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown processor".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{cpu}, {cores} cores")
}

/// Where a runs directory records the `crl report` commands that trained its runs.
const TRAINED_BY: &str = "trained-by.txt";

/// This process's command line, with the program shown as `crl`.
fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().map(|s| if s.contains(' ') { format!("'{s}'") } else { s }).collect();
    if let Some(first) = args.first_mut() {
        *first = "crl".into();
    }
    args.join(" ")
}

fn commit() -> String {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "--short", "HEAD"]) {
        Some(c) if git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty()) => format!("{c}-dirty"),
        Some(c) => c,
        None => "unknown".into(),
    }
}

/// The configuration a job trains with: its variant's, evaluated like the report evaluates.
fn job_config(v: &Variant, episodes: u64, eval_seed: u64, budget: RunBudget) -> TrainConfig {
    let mut c = v.cfg.clone();
    let steps = budget.steps.unwrap_or(c.schedule.total_env_steps);
    c.schedule.total_env_steps = steps;
    if let Some(s) = budget.seconds {
        c.schedule.time_budget_s = s;
    }
    // Ten periodic evaluations make the time-to-success curve.
    c.schedule.eval_every_env_steps = (steps / 10).max(1);
    c.schedule.eval_episodes = episodes.min(PERIODIC_EPISODES);
    c.schedule.final_eval_episodes = episodes;
    c.schedule.eval_seed = eval_seed;
    c
}

fn spawn(exe: &Path, cfg_path: &Path, job: &Job, runs: &Path, log: &Path) -> Result<Child> {
    let log_file = std::fs::File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    Command::new(exe)
        .arg("train")
        .arg("--config")
        .arg(cfg_path)
        .args(["--scenario", &job.scenario, "--seed", &job.seed.to_string(), "--name", job.variant])
        .arg("--runs-dir")
        .arg(runs)
        .stdin(Stdio::null())
        .stdout(log_file.try_clone()?)
        .stderr(log_file)
        .spawn()
        .with_context(|| format!("cannot start {} train", exe.display()))
}

/// Training processes in flight; whatever is still running when this is dropped (an error, a
/// failed run) is killed and reaped, so no training outlives the report.
struct Running<'a>(Vec<(Child, &'a Job, Instant, PathBuf)>);

impl Drop for Running<'_> {
    fn drop(&mut self) {
        for (child, ..) in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Trains the jobs that have no finished run in `runs`, `jobs` at a time.
fn train_missing(a: &ReportArgs, variants: &[Variant], todo: &[Job], budget: RunBudget) -> Result<()> {
    let exe = std::env::current_exe().context("cannot find the crl executable")?;
    let (configs, logs) = (a.runs_dir.join("configs"), a.runs_dir.join("logs"));
    for d in [&configs, &logs] {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    // Every configuration file is complete before the first process reads one.
    let mut cfg_paths = BTreeMap::new();
    for job in todo {
        if cfg_paths.contains_key(job.variant) {
            continue;
        }
        let v = report::variant(variants, job.variant)?;
        let path = configs.join(format!("{}.toml", v.name));
        std::fs::write(&path, toml::to_string_pretty(&job_config(v, a.episodes, a.eval_seed, budget))?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        cfg_paths.insert(job.variant, path);
    }
    let start = Instant::now();
    let mut queue: std::collections::VecDeque<&Job> = todo.iter().collect();
    let mut running = Running(Vec::new());
    let mut done = 0;
    while !queue.is_empty() || !running.0.is_empty() {
        while running.0.len() < a.jobs as usize {
            let Some(job) = queue.pop_front() else { break };
            let log = logs.join(format!("{}train.log", job.dir_prefix()));
            running.0.push((spawn(&exe, &cfg_paths[job.variant], job, &a.runs_dir, &log)?, job, Instant::now(), log));
            eprintln!("crl report: [{}/{}] {} started", done + running.0.len(), todo.len(), job.label());
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut still = Vec::new();
        for (mut child, job, t0, log) in std::mem::take(&mut running.0) {
            let status = match child.try_wait() {
                Ok(s) => s,
                Err(e) => {
                    running.0.push((child, job, t0, log));
                    running.0.extend(still);
                    return Err(e).context("cannot poll a training process");
                }
            };
            match status {
                None => still.push((child, job, t0, log)),
                Some(status) if status.success() => {
                    done += 1;
                    let per_run = start.elapsed().as_secs_f64() / done as f64;
                    let left = (todo.len() - done) as f64 * per_run;
                    eprintln!(
                        "crl report: [{done}/{}] {} finished in {:.0} s; about {:.0} min left",
                        todo.len(),
                        job.label(),
                        t0.elapsed().as_secs_f64(),
                        left / 60.0
                    );
                }
                Some(status) => {
                    running.0.extend(still);
                    bail!("training {} failed ({status}); its output is in {}", job.label(), log.display());
                }
            }
        }
        running.0 = still;
    }
    Ok(())
}

/// The Figures 4-7 files of a kept run, relative to the Markdown's folder, when all are there.
fn kept_figures(kept: &Path, run: &RunOutcome, rel: &str) -> Result<Vec<String>> {
    let name = run.dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let mut out = Vec::new();
    for file in ["fig4_trajectories.png", "fig5_returns.png", "fig6_errors.png", "fig7_episode.png"] {
        let path = kept.join(&name).join("figures").join(file);
        if !path.is_file() {
            bail!("{} is missing (drawn by crl train; is a font installed?)", path.display());
        }
        out.push(format!("{rel}/{name}/figures/{file}"));
    }
    Ok(out)
}

pub fn report(a: ReportArgs) -> Result<()> {
    if a.ablation_seeds > a.seeds {
        bail!("--ablation-seeds ({}) must not exceed --seeds ({})", a.ablation_seeds, a.seeds);
    }
    if let Some(m) = a.budget_minutes {
        if !(m.is_finite() && m > 0.0) {
            bail!("--budget-minutes must be a positive number of minutes, got {m}");
        }
    }
    if !(a.oracle_grid.is_finite() && a.oracle_grid >= 0.05) {
        bail!("--oracle-grid must be at least 0.05 1/m (finer grids take hours), got {}", a.oracle_grid);
    }
    // Refused before any training or evaluation, not minutes into the report.
    lookahead_configs(&a.policies_lookahead)?;
    let best = match &a.best_config {
        Some(p) => crate::train_commands::read_config(p)?,
        None => TrainConfig::from_toml_str(report::BEST_CONFIG).map_err(anyhow::Error::msg)?,
    };
    let best_source = a.best_config.as_ref().map_or("configs/dagger-follow.toml".to_string(), |p| p.display().to_string());
    let variants = report::variants(&best, &best_source);
    let jobs = report::jobs(&variants, a.seeds, a.ablation_seeds);
    let seeds = evaluation_seeds(a.eval_seed, a.episodes).map_err(anyhow::Error::msg)?;
    let runs_dir = a.from_runs.clone().unwrap_or_else(|| a.runs_dir.clone());
    let todo: Vec<Job> = jobs.iter().filter(|j| report::find_run(&runs_dir, j).is_none()).cloned().collect();

    // The plan, before anything runs.
    let budget = match a.budget_minutes {
        Some(m) if !todo.is_empty() => {
            // At least the time the fewest steps take, so every run ends an episode per env.
            let floor = MIN_STEPS as f64 / ENV_STEPS_PER_S;
            let share = (m * 60.0 * a.jobs as f64 / todo.len() as f64).max(floor);
            if share <= floor {
                eprintln!("crl report: warning: --budget-minutes {m} is below what {} runs need; each gets {floor:.0} s", todo.len());
            }
            RunBudget { steps: Some(((share * ENV_STEPS_PER_S).min(1e9) as u64).max(MIN_STEPS)), seconds: Some(share) }
        }
        _ => RunBudget { steps: None, seconds: None },
    };
    let budget_words = match (a.from_runs.is_some(), budget.steps, budget.seconds) {
        (true, ..) => format!("read from the runs in {} (trained earlier)", runs_dir.display()),
        (false, Some(steps), Some(secs)) => {
            let own: Vec<u64> = variants.iter().map(|v| v.cfg.schedule.total_env_steps).collect();
            format!(
                "--budget-minutes {}: each run up to {steps} env steps and {secs:.0} s of wall time (the configurations' own budgets are {}-{} env steps)",
                a.budget_minutes.unwrap_or(0.0),
                own.iter().min().unwrap_or(&0),
                own.iter().max().unwrap_or(&0)
            )
        }
        _ => "each configuration's own env-step budget (`schedule.total_env_steps`)".into(),
    };
    if let Some(dir) = &a.from_runs {
        if !todo.is_empty() {
            let missing: Vec<String> = todo.iter().map(|j| format!("{}*", j.dir_prefix())).collect();
            bail!("{} has no finished run for {} of the report's {} runs: {}", dir.display(), todo.len(), jobs.len(), missing.join(", "));
        }
    } else {
        let estimate_s: f64 = todo
            .iter()
            .map(|j| {
                let own = report::variant(&variants, j.variant).map(|v| v.cfg.schedule.total_env_steps).unwrap_or(0) as f64;
                budget.seconds.unwrap_or(f64::INFINITY).min(budget.steps.map_or(own, |s| s as f64) / ENV_STEPS_PER_S)
            })
            .sum::<f64>()
            / a.jobs as f64;
        let oracle_s = 0.8 * (a.episodes as f64) * 3.0 * (0.1 / a.oracle_grid).powi(3) / 2.0;
        eprintln!(
            "crl report: {} runs ({} already finished in {}), {} at a time; {budget_words}. Estimated {:.0} min of training plus about {:.0} min of evaluation and oracle search.",
            jobs.len(),
            jobs.len() - todo.len(),
            runs_dir.display(),
            a.jobs,
            estimate_s / 60.0,
            oracle_s / 60.0 + 0.5
        );
        if !todo.is_empty() {
            // Which command trained the runs, for reports rebuilt later from them.
            let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
            let line = format!("`{}` at commit `{}`, {} UTC, {}\n", command_line(), commit(), utc_stamp(now), machine());
            std::fs::create_dir_all(&a.runs_dir).with_context(|| format!("cannot create {}", a.runs_dir.display()))?;
            let path = a.runs_dir.join(TRAINED_BY);
            let old = std::fs::read_to_string(&path).unwrap_or_default();
            std::fs::write(&path, old + &line).with_context(|| format!("cannot write {}", path.display()))?;
        }
        train_missing(&a, &variants, &todo, budget)?;
    }

    // Evaluate every run, the baseline and the oracle on the same episodes.
    let reg = ScenarioRegistry::default();
    let env = EnvConfig::default();
    let mut outcomes = Vec::new();
    for job in &jobs {
        let dir = report::find_run(&runs_dir, job)
            .with_context(|| format!("the run {} did not finish in {}", job.label(), runs_dir.display()))?;
        let v = report::variant(&variants, job.variant)?;
        outcomes.push(
            report::read_run(job, v, &dir, reg.get(&job.scenario)?, seeds.clone()).with_context(|| format!("run {}", dir.display()))?,
        );
    }
    // What the runs read were actually trained with (reused runs may come from another budget).
    let span = |f: &dyn Fn(&RunOutcome) -> f64| {
        let (lo, hi) = outcomes.iter().map(f).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        if lo == hi {
            format!("{lo:.0}")
        } else {
            format!("{lo:.0}-{hi:.0}")
        }
    };
    let budget_words = format!(
        "{budget_words}; the {} runs read had env-step budgets of {} and wall caps of {} s (0: none)",
        outcomes.len(),
        span(&|r| r.budget_steps as f64),
        span(&|r| r.budget_s)
    );
    let md_dir = a.out.parent().map(Path::to_path_buf).unwrap_or_default();
    let stem = a.out.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "results".into());
    let fig_dir = md_dir.join(&stem);
    let (mut baseline, mut oracle, mut figures) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
    let mut body_oracle = BTreeMap::new();
    let body_env = EnvConfig { collision: CollisionMode::Body, ..env.clone() };
    for name in report::SCENARIOS {
        let scenario = reg.get(name)?;
        let (summary, _) = evaluate(&env, scenario, &mut JacobianBaseline::new(BaselineConfig::default()), seeds.clone())?;
        baseline.insert(name.to_string(), summary);
        oracle.insert(name.to_string(), report::cached_oracle_verdicts(Some(&runs_dir), &env, scenario, seeds.clone(), a.oracle_grid)?);
        body_oracle
            .insert(name.to_string(), report::cached_oracle_verdicts(Some(&runs_dir), &body_env, scenario, seeds.clone(), a.oracle_grid)?);
    }
    // What the report read, kept beside the document (no actors or checkpoints), so that
    // `crl report --from-runs <folder>/runs` rebuilds it without training.
    let kept = fig_dir.join("runs");
    let same = |x: &Path, y: &Path| x.canonicalize().ok().zip(y.canonicalize().ok()).is_some_and(|(x, y)| x == y);
    if !same(&kept, &runs_dir) {
        let _ = std::fs::remove_dir_all(&kept);
        std::fs::create_dir_all(&kept).with_context(|| format!("cannot create {}", kept.display()))?;
        for r in &outcomes {
            let pictured = report::first_run(&outcomes, "best", &r.job.scenario).is_some_and(|f| f.dir == r.dir);
            report::keep_run(r, &kept, pictured)?;
        }
        if let Err(e) = std::fs::copy(runs_dir.join(TRAINED_BY), kept.join(TRAINED_BY)) {
            eprintln!("crl report: warning: {} not kept: {e}", runs_dir.join(TRAINED_BY).display());
        }
        for (env, verdicts) in [(&env, &oracle), (&body_env, &body_oracle)] {
            for (name, v) in verdicts {
                let path = kept.join(report::oracle_file(env, name, v.grid_step, v.first_seed, v.fewest_steps.len() as u64));
                std::fs::write(&path, serde_json::to_string(v)?).with_context(|| format!("cannot write {}", path.display()))?;
            }
        }
    }
    for name in report::SCENARIOS {
        if let Some(run) = report::first_run(&outcomes, "best", name) {
            // crl train skips figures without a font; the tables still come out.
            match kept_figures(&kept, run, &format!("{stem}/runs")) {
                Ok(files) => {
                    figures.insert(name.to_string(), files);
                }
                Err(e) => eprintln!("crl report: warning: no Figures 4-7 for {name}: {e:#}"),
            }
        }
    }
    let panels: Vec<(String, Vec<crl_learner::figures::SuccessCurve>)> = report::SCENARIOS
        .iter()
        .map(|s| {
            let curves = outcomes
                .iter()
                .filter(|r| r.job.scenario == *s && report::in_table5(r.job.variant))
                .map(|r| (format!("{} s{}", r.job.variant, r.job.seed), r.curve.iter().map(|p| (p.wall_s, p.success)).collect()))
                .collect();
            (s.to_string(), curves)
        })
        .collect();
    std::fs::create_dir_all(&fig_dir).with_context(|| format!("cannot create {}", fig_dir.display()))?;
    crl_learner::figures::time_to_success(&fig_dir.join("time_to_success.png"), &panels)?;

    let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let provenance = Provenance {
        command: command_line(),
        trained_by: std::fs::read_to_string(runs_dir.join(TRAINED_BY)).ok().map(|t| t.lines().collect::<Vec<_>>().join("; ")),
        commit: commit(),
        date: format!("{} UTC", utc_stamp(now)),
        machine: machine(),
        budget: budget_words,
    };
    let committed = match &a.policies {
        Some(dir) => {
            let t0 = Instant::now();
            eprintln!("crl report: evaluating the committed policies in {} (the look-ahead takes minutes)", dir.display());
            let c = evaluate_committed(dir, &reg, &seeds, &a.policies_lookahead)?;
            eprintln!("crl report: committed policies evaluated in {:.0} s", t0.elapsed().as_secs_f64());
            Some(c)
        }
        None => None,
    };
    let inputs = ReportInputs {
        provenance: &provenance,
        variants: &variants,
        runs: &outcomes,
        baseline: &baseline,
        oracle: &oracle,
        body_oracle: &body_oracle,
        episodes: a.episodes,
        eval_seed: a.eval_seed,
        max_steps: env.max_steps,
        figures: &figures,
        time_to_success: Some(format!("{stem}/time_to_success.png")),
        periodic_episodes: a.episodes.min(PERIODIC_EPISODES),
        committed: committed.as_ref(),
    };
    std::fs::write(&a.out, inputs.markdown()).with_context(|| format!("cannot write {}", a.out.display()))?;
    eprintln!("crl report: wrote {} and {}", a.out.display(), fig_dir.display());
    Ok(())
}
