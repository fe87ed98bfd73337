//! The paper-reproduction report (`crl report`): which training runs it needs, what it reads
//! back from each run directory, the oracle ceiling, the aggregation across seeds, and the
//! Markdown it writes. Starting the trainings (as `crl train` processes) and the progress output
//! live in the `crl` binary.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use crl_shared::config::{CollisionMode, ObservationPreset};
use crl_shared::evaluation::{convergence_episode, effectiveness_score, evaluate, EpisodeRecord, Rate, Summary};
use crl_shared::export::ExportedActor;
use crl_shared::inference::ActorPolicy;
use crl_shared::network::Architecture;
use crl_shared::oracle::{GridOracle, OracleConfig};
use crl_shared::scenario::BUILTIN_MOTION;
use crl_shared::{EnvConfig, Scenario, Status};
use serde::{Deserialize, Serialize};

use crate::config::{LearnerKind, TrainConfig};

/// Our best configuration, as committed (`configs/dagger-follow.toml`).
pub const BEST_CONFIG: &str = include_str!("../../configs/dagger-follow.toml");

/// The scenarios of Table 5.
pub const SCENARIOS: [&str; 3] = ["easy", "medium", "hard"];

/// The scenario the ablations (Tables 2 and 3, the open choices) run on.
pub const ABLATION_SCENARIO: &str = "easy";

/// The paper's Table 5 (section 4.2 of the paper in `shared/paper/`): success %, effectiveness
/// score, training hours (RTX 4090), convergence episode.
pub const PAPER_TABLE5: [(&str, f64, f64, f64, u32); 3] =
    [("easy", 94.0, 215.2, 2.9, 900), ("medium", 89.0, 283.7, 3.5, 1000), ("hard", 79.0, 351.9, 4.1, 1500)];

/// One training configuration of the report.
#[derive(Debug, Clone)]
pub struct Variant {
    /// Short name: part of run directory names and the report's row keys.
    pub name: &'static str,
    /// What it is, for the tables.
    pub what: String,
    /// The configuration.
    pub cfg: TrainConfig,
}

/// Every variant: the paper's DDPG, our best (`best_source` says where its configuration came
/// from), and the ablations (on [`ABLATION_SCENARIO`]).
pub fn variants(best: &TrainConfig, best_source: &str) -> Vec<Variant> {
    let paper = TrainConfig::default();
    let with = |base: &TrainConfig, edit: &dyn Fn(&mut TrainConfig)| {
        let mut c = base.clone();
        edit(&mut c);
        c
    };
    let arch = |a: Architecture| {
        with(&paper, &|c| {
            c.ddpg.actor_architecture = a;
            c.ddpg.critic_architecture = a;
        })
    };
    let lr = |v: f64| {
        with(&paper, &|c| {
            c.ddpg.actor_optim.lr = v;
            c.ddpg.critic_optim.lr = v;
        })
    };
    vec![
        Variant { name: "paper", what: "DDPG as the paper configures it (Table 4)".into(), cfg: paper.clone() },
        Variant { name: "best", what: format!("our best ({})", best_source), cfg: best.clone() },
        Variant {
            name: "td3",
            what: "TD3 with the paper's settings (clipped double Q, target smoothing, delayed actor; `[td3]` defaults)".into(),
            cfg: with(&paper, &|c| c.learner = LearnerKind::Td3),
        },
        Variant {
            name: "sac",
            what: "SAC with the paper's settings (two critics, learned temperature; `[sac]` defaults)".into(),
            cfg: with(&paper, &|c| c.learner = LearnerKind::Sac),
        },
        Variant {
            name: "body",
            what: "our best with whole-body collision and the `body` observation".into(),
            cfg: with(best, &|c| {
                c.env.collision = CollisionMode::Body;
                c.env.observation = ObservationPreset::Body;
            }),
        },
        Variant {
            name: "per",
            what: "DDPG with the paper's settings and prioritised replay (`[prioritized_replay] enabled = true`: proportional, alpha 0.6, beta 0.4 annealed to 1)".into(),
            cfg: with(&paper, &|c| c.prioritized_replay.enabled = true),
        },
        Variant {
            name: "moving",
            what: "our best on moving obstacles (`<scenario>-moving`), their velocities observed, the oracle solving again after 1 cm of motion".into(),
            cfg: with(best, &|c| {
                c.env.observe_velocities = true;
                c.worker.oracle.replan_distance = 0.01;
            }),
        },
        Variant { name: "arch-a1", what: "A1: [256, 128] ReLU".into(), cfg: arch(Architecture::A1) },
        Variant { name: "arch-a3", what: "A3: [512, 512] leaky ReLU".into(), cfg: arch(Architecture::A3) },
        Variant { name: "arch-a4", what: "A4: [128, 128, 128] tanh".into(), cfg: arch(Architecture::A4) },
        Variant { name: "lr-0.005", what: "learning rate 0.005".into(), cfg: lr(0.005) },
        Variant { name: "lr-0.0001", what: "learning rate 0.0001".into(), cfg: lr(0.0001) },
        Variant {
            name: "dsafe-0.025",
            what: "d_safe 0.025 (= d_col, no warning band)".into(),
            cfg: with(&paper, &|c| c.env.reward.d_safe = Some(0.025)),
        },
        Variant { name: "dsafe-0.1", what: "d_safe 0.1".into(), cfg: with(&paper, &|c| c.env.reward.d_safe = Some(0.1)) },
        Variant { name: "penalty-0", what: "collision penalty 0".into(), cfg: with(&paper, &|c| c.env.reward.collision_penalty = 0.0) },
        Variant {
            name: "penalty-1000",
            what: "collision penalty 1000".into(),
            cfg: with(&paper, &|c| c.env.reward.collision_penalty = 1000.0),
        },
        Variant {
            name: "obs-paper",
            what: "our best with the `paper` observation".into(),
            cfg: with(best, &|c| c.env.observation = ObservationPreset::Paper),
        },
        Variant {
            name: "obs-rich",
            what: "our best with the `rich` observation".into(),
            cfg: with(best, &|c| c.env.observation = ObservationPreset::Rich),
        },
    ]
}

/// One training run the report needs.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Job {
    /// [`Variant::name`].
    pub variant: &'static str,
    /// Scenario.
    pub scenario: String,
    /// Run seed.
    pub seed: u64,
}

impl Job {
    /// The prefix of its run directory's name (`crl train --name <variant>` writes
    /// `<scenario>-<variant>-s<seed>-<UTC time>`).
    pub fn dir_prefix(&self) -> String {
        format!("{}-{}-s{}-", self.scenario, self.variant, self.seed)
    }

    /// `variant scenario seed`, for progress lines.
    pub fn label(&self) -> String {
        format!("{} {} seed {}", self.variant, self.scenario, self.seed)
    }
}

/// The methods of Table 5: the paper's DDPG, TD3 with the same settings (beyond the paper), our
/// best.
pub const TABLE5_VARIANTS: [&str; 4] = ["paper", "td3", "sac", "best"];

/// The variants trained on every scenario over `--seeds` seeds: Table 5's and the future work
/// of the paper (whole-body collision, prioritised replay, moving obstacles); the rest are
/// ablations on [`ABLATION_SCENARIO`].
pub const EVERY_SCENARIO_VARIANTS: [&str; 7] = ["paper", "td3", "sac", "best", "body", "per", "moving"];

/// The variants whose runs train and evaluate on each scenario in motion, `<scenario>-moving`.
pub const MOVING_VARIANTS: [&str; 1] = ["moving"];

/// The scenario the runs of `variant` for the report's `scenario` train and evaluate on.
pub fn run_scenario(variant: &str, scenario: &str) -> String {
    match MOVING_VARIANTS.contains(&variant) {
        true => format!("{scenario}-moving"),
        false => scenario.to_string(),
    }
}

/// Whether `variant` is one of Table 5's methods.
pub fn in_table5(variant: &str) -> bool {
    TABLE5_VARIANTS.contains(&variant)
}

/// Whether `variant` is trained on every scenario (else it is an ablation).
pub fn on_every_scenario(variant: &str) -> bool {
    EVERY_SCENARIO_VARIANTS.contains(&variant)
}

/// The runs on every scenario (`seeds` seeds each), then the ablations' (`ablation_seeds` seeds
/// on [`ABLATION_SCENARIO`]; their paper and best rows reuse Table 5's).
pub fn jobs(variants: &[Variant], seeds: u64, ablation_seeds: u64) -> Vec<Job> {
    let mut out = Vec::new();
    for v in variants.iter().filter(|v| on_every_scenario(v.name)) {
        for s in SCENARIOS {
            out.extend((0..seeds).map(|seed| Job { variant: v.name, scenario: run_scenario(v.name, s), seed }));
        }
    }
    for v in variants.iter().filter(|v| !on_every_scenario(v.name)) {
        out.extend((0..ablation_seeds).map(|seed| Job { variant: v.name, scenario: ABLATION_SCENARIO.into(), seed }));
    }
    out
}

/// Where the report keeps its evaluation of a run, inside the run directory: with it a run needs
/// no actor to be read again (the runs kept beside `results.md` have none).
pub const REPORT_EVAL_FILE: &str = "report_eval.json";

/// The files of a run the report reads, all small: what [`keep_run`] copies.
const KEPT_FILES: [&str; 5] = ["config.toml", "final_eval.json", "episodes.csv", "evals.csv", REPORT_EVAL_FILE];

/// The report's evaluation of one run: the protocol's per-episode records on `seeds`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StoredEval {
    first_seed: u64,
    episodes: u64,
    records: Vec<EpisodeRecord>,
}

/// The finished run directory of `job` under `runs` (the newest when there are several), or
/// `None`. A directory counts as finished once it holds `final_eval.json` and the actor or the
/// report's evaluation.
pub fn find_run(runs: &Path, job: &Job) -> Option<PathBuf> {
    let prefix = job.dir_prefix();
    let mut found: Vec<PathBuf> = std::fs::read_dir(runs)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .filter(|p| p.join("final_eval.json").is_file() && (p.join("actor.safetensors").is_file() || p.join(REPORT_EVAL_FILE).is_file()))
        .collect();
    found.sort();
    found.pop()
}

/// A periodic evaluation of a run (`evals.csv`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CurvePoint {
    /// Env steps when it ran.
    pub env_steps: u64,
    /// Training wall time when it ran, seconds.
    pub wall_s: f64,
    /// Success rate.
    pub success: f64,
}

/// What the report takes from one finished run.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The run.
    pub job: Job,
    /// Its directory.
    pub dir: PathBuf,
    /// The report's own evaluation of the run's actor.
    pub summary: Summary,
    /// Its episodes.
    pub records: Vec<EpisodeRecord>,
    /// Training wall time, seconds.
    pub wall_s: f64,
    /// Env steps trained.
    pub env_steps: u64,
    /// Training episodes.
    pub train_episodes: usize,
    /// [`convergence_episode`] of its training returns.
    pub convergence: Option<usize>,
    /// Its periodic evaluations.
    pub curve: Vec<CurvePoint>,
    /// The env-step budget it was trained with (`schedule.total_env_steps`).
    pub budget_steps: u64,
    /// Its wall-time cap in seconds (0: none).
    pub budget_s: f64,
}

#[derive(Deserialize)]
struct FinalEval {
    progress: crate::trainer::Progress,
}

/// `cfg` with the schedule (budgets, evaluation cadence) of `like`: two configurations that
/// differ only in how long and how often they evaluate train the same way.
fn without_schedule(cfg: &TrainConfig, like: &TrainConfig) -> TrainConfig {
    TrainConfig { schedule: like.schedule.clone(), seed: like.seed, scenario: like.scenario.clone(), ..cfg.clone() }
}

/// Reads a finished run of `variant` and evaluates its actor on `seeds` of `scenario` by the
/// protocol. A run trained with another configuration than the variant's (beyond its schedule),
/// or whose actor is for another scenario, is refused with the directory named.
pub fn read_run(job: &Job, variant: &Variant, dir: &Path, scenario: &Scenario, seeds: std::ops::Range<u64>) -> Result<RunOutcome> {
    let cfg_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&cfg_path).with_context(|| format!("cannot read {}", cfg_path.display()))?;
    let trained = TrainConfig::from_toml_str(&text).map_err(|e| anyhow!("{}: {e}", cfg_path.display()))?;
    if without_schedule(&trained, &variant.cfg) != variant.cfg {
        bail!(
            "{} was trained with a different configuration than the report's `{}` ({}); move it out of the runs directory",
            dir.display(),
            variant.name,
            variant.what
        );
    }
    let final_eval: FinalEval = serde_json::from_str(
        &std::fs::read_to_string(dir.join("final_eval.json")).with_context(|| format!("cannot read {}/final_eval.json", dir.display()))?,
    )
    .with_context(|| format!("{}/final_eval.json is not a training report", dir.display()))?;
    if trained.scenario != job.scenario {
        bail!("{} was trained on `{}`, not `{}`", dir.display(), trained.scenario, job.scenario);
    }
    let (first_seed, episodes) = (seeds.start, seeds.end - seeds.start);
    let stored = std::fs::read_to_string(dir.join(REPORT_EVAL_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<StoredEval>(&t).ok())
        .filter(|e| e.first_seed == first_seed && e.episodes == episodes && e.records.len() as u64 == episodes);
    let records = match stored {
        Some(e) => e.records,
        None => {
            let path = dir.join("actor.safetensors");
            let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
            let actor = ExportedActor::from_bytes(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?;
            if actor.scenario != job.scenario {
                bail!("{} was trained on `{}`, not `{}`", path.display(), actor.scenario, job.scenario);
            }
            actor.check_fits(scenario).map_err(|e| anyhow!("{}: {e}", path.display()))?;
            let mut policy = ActorPolicy::from_weights(&actor.weights).map_err(|e| anyhow!("{}: {e}", path.display()))?;
            let (_, records) = evaluate(&actor.env, scenario, &mut policy, seeds)?;
            let keep = StoredEval { first_seed, episodes, records: records.clone() };
            // Only a cache of what the actor gives; a read-only directory is no error.
            let _ = std::fs::write(dir.join(REPORT_EVAL_FILE), serde_json::to_string(&keep)?);
            records
        }
    };
    let summary = Summary::of(&scenario.name, &records, trained.env.max_steps);
    let returns = crate::figures::read_episode_returns(dir)?;
    let evals = crate::run_dir::read_columns(&dir.join("evals.csv"), &["env_steps", "wall_s", "success"])?;
    let curve =
        (0..evals[0].len()).map(|i| CurvePoint { env_steps: evals[0][i] as u64, wall_s: evals[1][i], success: evals[2][i] }).collect();
    Ok(RunOutcome {
        job: job.clone(),
        dir: dir.to_path_buf(),
        summary,
        records,
        wall_s: final_eval.progress.wall_s,
        env_steps: final_eval.progress.env_steps,
        train_episodes: returns.len(),
        convergence: convergence_episode(&returns),
        curve,
        budget_steps: trained.schedule.total_env_steps,
        budget_s: trained.schedule.time_budget_s,
    })
}

/// Copies what the report read of `run` into `into/<run directory name>/`: [`KEPT_FILES`] and,
/// with `figures`, its `figures/` folder. Such a copy is enough for `crl report --from-runs`.
pub fn keep_run(run: &RunOutcome, into: &Path, figures: bool) -> Result<()> {
    let name = run.dir.file_name().ok_or_else(|| anyhow!("{} has no name", run.dir.display()))?;
    let dest = into.join(name);
    std::fs::create_dir_all(&dest).with_context(|| format!("cannot create {}", dest.display()))?;
    for f in KEPT_FILES {
        std::fs::copy(run.dir.join(f), dest.join(f)).with_context(|| format!("cannot copy {}/{f}", run.dir.display()))?;
    }
    let figs = run.dir.join("figures");
    if figures && figs.is_dir() {
        std::fs::create_dir_all(dest.join("figures"))?;
        for e in std::fs::read_dir(&figs)? {
            let e = e?;
            std::fs::copy(e.path(), dest.join("figures").join(e.file_name()))?;
        }
    }
    Ok(())
}

/// The oracle's verdict on each evaluation episode: its fewest env steps, `None` when no path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OracleVerdicts {
    /// Scenario.
    pub scenario: String,
    /// Grid spacing, 1/m.
    pub grid_step: f64,
    /// First episode seed.
    pub first_seed: u64,
    /// Fewest env steps per episode, in seed order.
    pub fewest_steps: Vec<Option<u32>>,
}

/// The solvability oracle's grid spacing, 1/m (`anchors.md`).
pub const SOLVABILITY_GRID: f64 = 0.1;

/// The oracle for solvability: the environment's own collision test (no extra node margin) and
/// its goal tolerance, on a `grid_step` grid (0.1 in `anchors.md`).
pub fn solvability_oracle(grid_step: f64) -> OracleConfig {
    OracleConfig { grid_step, node_margin: 0.0, goal_radius: 0.0, ..OracleConfig::default() }
}

/// Searches every episode of `seeds` (on `threads` threads).
pub fn oracle_verdicts(
    cfg: &EnvConfig,
    scenario: &Scenario,
    seeds: std::ops::Range<u64>,
    grid_step: f64,
    threads: usize,
) -> Result<OracleVerdicts> {
    let first_seed = seeds.start;
    let all: Vec<u64> = seeds.collect();
    let chunk = all.len().div_ceil(threads.max(1)).max(1);
    let oc = solvability_oracle(grid_step);
    let parts: Vec<Result<Vec<Option<u32>>>> = std::thread::scope(|s| {
        let handles: Vec<_> = all
            .chunks(chunk)
            .map(|seeds| {
                s.spawn(move || {
                    seeds
                        .iter()
                        .map(|&seed| {
                            let e = crl_shared::episode::generate(scenario, cfg, seed)?;
                            Ok(GridOracle::solve(cfg, &e, oc).steps_from(&e.q0))
                        })
                        .collect()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow!("an oracle thread panicked")))).collect()
    });
    let mut fewest_steps = Vec::new();
    for p in parts {
        fewest_steps.extend(p?);
    }
    Ok(OracleVerdicts { scenario: scenario.name.clone(), grid_step, first_seed, fewest_steps })
}

/// The oracle cache's file name for these episodes, grid and collision rule (`-body` for the
/// whole backbone).
pub fn oracle_file(env: &EnvConfig, scenario: &str, grid: f64, first_seed: u64, episodes: u64) -> String {
    let rule = if env.collision == CollisionMode::Body { "-body" } else { "" };
    format!("oracle-{scenario}{rule}-grid{grid}-seed{first_seed}-n{episodes}.json")
}

/// The oracle's verdicts for `scenario`, from a cache file in `dir` when one matches, else
/// searched (on every core) and kept there; without a `dir`, searched.
pub fn cached_oracle_verdicts(
    dir: Option<&Path>,
    env: &EnvConfig,
    scenario: &crl_shared::Scenario,
    seeds: std::ops::Range<u64>,
    grid: f64,
) -> Result<OracleVerdicts> {
    let n = seeds.end - seeds.start;
    let cache = dir.map(|d| d.join(oracle_file(env, &scenario.name, grid, seeds.start, n)));
    if let Some(v) =
        cache.as_ref().and_then(|c| std::fs::read_to_string(c).ok()).and_then(|t| serde_json::from_str::<OracleVerdicts>(&t).ok())
    {
        return Ok(v);
    }
    let t0 = Instant::now();
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let v = oracle_verdicts(env, scenario, seeds, grid, threads)?;
    let rule = if env.collision == CollisionMode::Body { ", whole-body collision" } else { "" };
    eprintln!("crl: oracle on {}{rule} ({n} episodes) in {:.0} s", scenario.name, t0.elapsed().as_secs_f64());
    // The cache only saves time; a read-only directory must not stop the caller.
    if let (Some(dir), Some(cache)) = (dir, &cache) {
        if let Err(e) = std::fs::create_dir_all(dir).and_then(|_| std::fs::write(cache, serde_json::to_string(&v).unwrap_or_default())) {
            eprintln!("crl: warning: oracle verdicts not cached in {}: {e}", cache.display());
        }
    }
    Ok(v)
}

impl OracleVerdicts {
    /// Whether the episode of `seed` has a path within `max_steps` (`None`: not searched).
    pub fn is_solvable(&self, seed: u64, max_steps: u32) -> Option<bool> {
        let i = usize::try_from(seed.checked_sub(self.first_seed)?).ok()?;
        self.fewest_steps.get(i).map(|s| s.is_some_and(|n| n <= max_steps))
    }

    /// Success over those of `records` with a path within `max_steps`.
    pub fn success_over_solvable<'r>(&self, records: impl IntoIterator<Item = &'r EpisodeRecord>, max_steps: u32) -> Rate {
        let solvable: Vec<&EpisodeRecord> = records.into_iter().filter(|e| self.is_solvable(e.seed, max_steps) == Some(true)).collect();
        Rate::wilson(solvable.iter().filter(|e| e.status == Status::Success).count(), solvable.len())
    }

    /// Episodes with a path within `max_steps`.
    pub fn solvable(&self, max_steps: u32) -> Rate {
        Rate::wilson(self.fewest_steps.iter().filter(|s| s.is_some_and(|n| n <= max_steps)).count(), self.fewest_steps.len())
    }

    /// The effectiveness score the oracle would get: its fewest steps over the first 10
    /// episodes, an unsolvable one counting `max_steps`.
    pub fn effectiveness(&self, max_steps: u32) -> f64 {
        effectiveness_score(self.fewest_steps.iter().map(|s| s.filter(|&n| n <= max_steps)), max_steps)
    }

    /// Median fewest steps over the solvable episodes.
    pub fn median_steps(&self) -> Option<u32> {
        let mut v: Vec<u32> = self.fewest_steps.iter().flatten().copied().collect();
        v.sort_unstable();
        v.get(v.len() / 2).copied()
    }
}

/// Two-sided 95% Student-t quantile for `df` degrees of freedom (standard tables to 30, then
/// the normal quantile, at most 2% too small).
fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101,
        2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    if df == 0 {
        f64::NAN
    } else {
        T.get(df - 1).copied().unwrap_or(1.96)
    }
}

/// One variant on one scenario, over its seeds.
#[derive(Debug, Clone)]
pub struct Aggregate {
    /// Success rate of each seed's run.
    pub per_seed: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// 95% t-interval of the mean across seeds (`None` with one seed), clipped to [0, 1].
    pub across_seeds: Option<(f64, f64)>,
    /// Success over all seeds' episodes pooled, with its Wilson interval.
    pub pooled: Rate,
    /// Success over the pooled episodes the oracle finds solvable.
    pub solvable: Rate,
    /// Collision rate, pooled.
    pub collision: f64,
    /// Mean effectiveness score.
    pub effectiveness: f64,
    /// Mean training wall time, seconds.
    pub wall_s: f64,
    /// Mean env steps trained.
    pub env_steps: f64,
    /// Convergence episode of each run.
    pub convergence: Vec<Option<usize>>,
}

/// Aggregates `runs` (one variant, one scenario), judging solvability within `max_steps` by
/// `oracle`.
pub fn aggregate(runs: &[&RunOutcome], oracle: Option<&OracleVerdicts>, max_steps: u32) -> Aggregate {
    let evals: Vec<(&Summary, &[EpisodeRecord])> = runs.iter().map(|r| (&r.summary, r.records.as_slice())).collect();
    let n = runs.len().max(1) as f64;
    Aggregate {
        wall_s: runs.iter().map(|r| r.wall_s).sum::<f64>() / n,
        env_steps: runs.iter().map(|r| r.env_steps as f64).sum::<f64>() / n,
        convergence: runs.iter().map(|r| r.convergence).collect(),
        ..aggregate_evals(&evals, oracle, max_steps)
    }
}

/// Aggregates evaluations of one method over seeds (its summary and episodes per seed), as
/// [`aggregate`] does, without training times.
pub fn aggregate_evals(evals: &[(&Summary, &[EpisodeRecord])], oracle: Option<&OracleVerdicts>, max_steps: u32) -> Aggregate {
    let per_seed: Vec<f64> = evals.iter().map(|(s, _)| s.success.rate).collect();
    let n = per_seed.len();
    let mean = per_seed.iter().sum::<f64>() / n.max(1) as f64;
    let across_seeds = (n > 1).then(|| {
        let sd = (per_seed.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        let half = t95(n - 1) * sd / (n as f64).sqrt();
        ((mean - half).max(0.0), (mean + half).min(1.0))
    });
    let all: Vec<&EpisodeRecord> = evals.iter().flat_map(|(_, r)| r.iter()).collect();
    let pooled = Rate::wilson(all.iter().filter(|r| r.status == Status::Success).count(), all.len());
    Aggregate {
        mean,
        across_seeds,
        pooled,
        solvable: oracle.map_or(pooled, |o| o.success_over_solvable(all.iter().copied(), max_steps)),
        collision: all.iter().filter(|r| r.status == Status::Collision).count() as f64 / all.len().max(1) as f64,
        effectiveness: evals.iter().map(|(s, _)| s.effectiveness_score).sum::<f64>() / n.max(1) as f64,
        wall_s: 0.0,
        env_steps: 0.0,
        convergence: Vec::new(),
        per_seed,
    }
}

/// Where the report came from, for its header.
#[derive(Debug, Clone)]
pub struct Provenance {
    /// The command line.
    pub command: String,
    /// The `crl report` commands that trained the runs read (when they were trained by one).
    pub trained_by: Option<String>,
    /// `git` commit (with `-dirty` when the tree had changes), or `unknown`.
    pub commit: String,
    /// UTC date.
    pub date: String,
    /// Processor and core count.
    pub machine: String,
    /// How the runs were budgeted, in words.
    pub budget: String,
}

/// One method row of the committed policies' table: a policy file (or one recipe's seeds, or a
/// look-ahead over them) the report evaluates without training it.
#[derive(Debug, Clone)]
pub struct PolicyEval {
    /// Scenario evaluated.
    pub scenario: String,
    /// What it is, as its row says.
    pub what: String,
    /// Per seed: its summary and episodes.
    pub evals: Vec<(Summary, Vec<EpisodeRecord>)>,
    /// The collision rule the oracle judges its episodes' solvability by (`None`: not judged, as
    /// with moving obstacles).
    pub judged_by: Option<CollisionMode>,
    /// Env steps a look-ahead simulated per episode, where it planned.
    pub simulated_per_episode: Option<f64>,
}

/// The committed policies, evaluated by the report (`crl report --policies DIR`).
#[derive(Debug, Clone)]
pub struct CommittedPolicies {
    /// The folder they were read from.
    pub dir: String,
    /// Rollouts of each student's look-ahead (one look-ahead per count).
    pub lookahead_rollouts: Vec<usize>,
    /// The rows, scenario by scenario.
    pub rows: Vec<PolicyEval>,
}

/// Everything the Markdown is made from.
pub struct ReportInputs<'a> {
    /// Header facts.
    pub provenance: &'a Provenance,
    /// The variants.
    pub variants: &'a [Variant],
    /// Every finished run.
    pub runs: &'a [RunOutcome],
    /// Baseline evaluation per scenario.
    pub baseline: &'a BTreeMap<String, Summary>,
    /// Oracle verdicts per scenario.
    pub oracle: &'a BTreeMap<String, OracleVerdicts>,
    /// The same with whole-body collision.
    pub body_oracle: &'a BTreeMap<String, OracleVerdicts>,
    /// Evaluation episodes per run and their first seed.
    pub episodes: u64,
    /// First evaluation seed.
    pub eval_seed: u64,
    /// Step cap of an episode.
    pub max_steps: u32,
    /// Figure paths relative to the Markdown file, per scenario: Figures 4-7 of `best` seed 0.
    pub figures: &'a BTreeMap<String, Vec<String>>,
    /// The time-to-success figure, relative to the Markdown file.
    pub time_to_success: Option<String>,
    /// Episodes of each periodic evaluation of a run.
    pub periodic_episodes: u64,
    /// The committed policies' evaluations, where the report was asked for them.
    pub committed: Option<&'a CommittedPolicies>,
}

fn pct(v: f64) -> String {
    format!("{:.1}%", 100.0 * v)
}

fn interval(a: &Aggregate) -> String {
    match a.across_seeds {
        Some((lo, hi)) => format!("{} [{:.1}, {:.1}]", pct(a.mean), 100.0 * lo, 100.0 * hi),
        None => pct(a.mean),
    }
}

fn seeds_list(a: &Aggregate) -> String {
    a.per_seed.iter().map(|v| format!("{:.0}", 100.0 * v)).collect::<Vec<_>>().join(", ")
}

fn convergence(a: &Aggregate) -> String {
    a.convergence.iter().map(|c| c.map_or("-".into(), |c| c.to_string())).collect::<Vec<_>>().join(", ")
}

/// The learner of `cfg`, as its config name.
fn learner_name(cfg: &TrainConfig) -> String {
    match cfg.learner {
        LearnerKind::Ddpg => "DDPG".into(),
        LearnerKind::Dagger => "DAgger".into(),
        LearnerKind::Td3 => "TD3".into(),
        LearnerKind::Sac => "SAC".into(),
    }
}

impl ReportInputs<'_> {
    /// One row of a method table: the runs of `variant` for `scenario` (on the scenario they
    /// ran, [`run_scenario`]) over their seeds, "over solvable" judged by `oracle` (a dash
    /// without one).
    fn method_row(&self, o: &mut String, scenario: &str, variant: &str, oracle: Option<&OracleVerdicts>, what: &str) {
        let runs = self.runs_of(variant, &run_scenario(variant, scenario));
        if runs.is_empty() {
            let _ = writeln!(o, "| {scenario} | {what} | not run | | | | | |");
            return;
        }
        let a = aggregate(&runs, oracle, self.max_steps);
        let solvable = oracle.map_or("-".to_string(), |_| a.solvable.to_string());
        let _ = writeln!(
            o,
            "| {scenario} | {what} | {} | {} | {solvable} | {} | {:.1} | {:.0} |",
            interval(&a),
            seeds_list(&a),
            pct(a.collision),
            a.effectiveness,
            a.env_steps
        );
    }

    /// Whole-body collision (the paper's future work): our best with the tip checked (Table 5)
    /// beside our best trained and evaluated with the whole backbone checked, and the oracle
    /// under each rule.
    fn body_section(&self, o: &mut String) {
        let env = crl_shared::EnvConfig::default();
        o.push_str("## Beyond the paper: whole-body collision\n\n");
        let _ = writeln!(
            o,
            "The paper checks only the tip against the obstacles (its Fig. 4 shows the backbone crossing them). Here {} points per section along the whole backbone are checked, in training and in evaluation, on the same held-out episodes; the `body` observation adds, per obstacle, the backbone point nearest to it. \"Over solvable\" counts the episodes the oracle solves under the same rule.\n",
            env.body_points_per_section
        );
        o.push_str(METHOD_HEADER);
        for scenario in SCENARIOS {
            self.method_row(o, scenario, "best", self.oracle.get(scenario), "our best, tip collision (Table 5)");
            self.method_row(o, scenario, "body", self.body_oracle.get(scenario), "our best, whole-body collision, `body` observation");
            for (oracle, rule) in [(self.oracle.get(scenario), "tip"), (self.body_oracle.get(scenario), "whole-body")] {
                if let Some(v) = oracle {
                    let _ = writeln!(
                        o,
                        "| {scenario} | oracle ceiling, {rule} collision | {} | | | | {:.1} | |",
                        v.solvable(self.max_steps),
                        v.effectiveness(self.max_steps)
                    );
                }
            }
        }
        o.push('\n');
    }

    /// The committed policies (trained at full budgets, beyond a report's), evaluated here on
    /// the same episodes: their success against the paper's and the oracle's ceiling.
    fn committed_section(&self, o: &mut String, c: &CommittedPolicies) {
        let counts: Vec<String> = c.lookahead_rollouts.iter().map(usize::to_string).collect();
        o.push_str("## Beyond the paper: the committed policies\n\n");
        let _ = writeln!(
            o,
            "The actors under `{}/`, trained at full budgets (`policies/README.md` gives each one's command), evaluated by this report on the same episodes: each file alone, and with whole-body collision also the three seeds' students each planning with {} rollouts (`crl eval --lookahead {} --lookahead-each`: each plays the episode on a copy of the env and it follows the best; `docs/body-collision.md`). With several seeds, success is their mean with its 95% t-interval and \"over solvable\" pools their episodes, judged by the oracle under the row's collision rule (moving obstacles are not judged: a dash). The last column is the env steps the look-ahead simulated per episode.\n",
            c.dir,
            counts.join(" and "),
            counts.join(" ")
        );
        o.push_str("| scenario | policy | success | per seed | over solvable | collision | effectiveness | simulated steps per episode |\n|---|---|---|---|---|---|---|---|\n");
        for row in &c.rows {
            let oracle = match row.judged_by {
                Some(CollisionMode::Body) => self.body_oracle.get(&row.scenario),
                Some(_) => self.oracle.get(&row.scenario),
                None => None,
            };
            let evals: Vec<(&Summary, &[EpisodeRecord])> = row.evals.iter().map(|(s, r)| (s, r.as_slice())).collect();
            let a = aggregate_evals(&evals, oracle, self.max_steps);
            let solvable = oracle.map_or("-".to_string(), |_| a.solvable.to_string());
            let planned = row.simulated_per_episode.map_or(String::new(), |n| format!("{n:.0}"));
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} | {solvable} | {} | {:.1} | {planned} |",
                row.scenario,
                row.what,
                interval(&a),
                seeds_list(&a),
                pct(a.collision),
                a.effectiveness
            );
        }
        o.push('\n');
    }

    /// Prioritised replay (beyond the paper): the paper's DDPG sampling uniformly (Table 5) and
    /// by priority, on the same budget and episodes.
    fn priority_section(&self, o: &mut String) {
        o.push_str("## Beyond the paper: prioritised replay\n\n");
        o.push_str("DDPG with the paper's settings, its replay sampled uniformly (Table 5) and by priority (Schaul et al. 2016, proportional: a sum tree, priority `(|TD error| + epsilon)^alpha`, importance-sampling weights with beta annealed to 1 over the run; `learner/src/priority.rs`), with the same budget and held-out episodes.\n\n");
        o.push_str(METHOD_HEADER);
        for scenario in SCENARIOS {
            let oracle = self.oracle.get(scenario);
            self.method_row(o, scenario, "paper", oracle, "DDPG, paper settings, uniform replay (Table 5)");
            self.method_row(o, scenario, "per", oracle, "DDPG, paper settings, prioritised replay");
        }
        o.push('\n');
    }

    /// Moving obstacles (the paper's future work): our best on still obstacles (Table 5) beside
    /// our best trained and evaluated with the same episodes in motion.
    fn moving_section(&self, o: &mut String) {
        o.push_str("## Beyond the paper: moving obstacles\n\n");
        let _ = writeln!(
            o,
            "In `<scenario>-moving` every obstacle keeps a constant velocity ({:.0}-{:.0} mm/s) and is reflected at a bounding box; an episode seed gives the same goal and starting obstacles as in the still scenario (`docs/moving-obstacles.md`). Our best trained and evaluated on moving obstacles sees each obstacle's velocity, and its oracle teacher solves again whenever an obstacle has moved 1 cm. The oracle's solvability is judged on still obstacles, so moving rows have no \"over solvable\" (a dash).\n",
            BUILTIN_MOTION.speed[0] * 1e3,
            BUILTIN_MOTION.speed[1] * 1e3
        );
        o.push_str(METHOD_HEADER);
        for scenario in SCENARIOS {
            self.method_row(o, scenario, "best", self.oracle.get(scenario), "our best, still obstacles (Table 5)");
            self.method_row(o, scenario, "moving", None, "our best, moving obstacles, velocities observed");
        }
        o.push('\n');
    }

    fn best(&self) -> Option<&Variant> {
        self.variants.iter().find(|v| v.name == "best")
    }

    fn runs_of(&self, variant: &str, scenario: &str) -> Vec<&RunOutcome> {
        self.runs.iter().filter(|r| r.job.variant == variant && r.job.scenario == scenario).collect()
    }

    fn agg(&self, variant: &str, scenario: &str) -> Option<Aggregate> {
        let runs = self.runs_of(variant, scenario);
        (!runs.is_empty()).then(|| aggregate(&runs, self.oracle.get(scenario), self.max_steps))
    }

    /// Ablation rows: the variants named in `rows` on [`ABLATION_SCENARIO`], with the seeds the
    /// ablation variants ran (the reused paper / best rows keep only those seeds, so every row
    /// compares the same seeds).
    fn ablation_table(&self, out: &mut String, rows: &[(&str, &str)]) {
        let seeds: Vec<u64> = self
            .runs
            .iter()
            .filter(|r| rows.iter().any(|(v, _)| *v == r.job.variant) && !on_every_scenario(r.job.variant))
            .map(|r| r.job.seed)
            .collect();
        out.push_str("| setting | success | collision | effectiveness | env steps | wall | paper says |\n|---|---|---|---|---|---|---|\n");
        for (name, paper_says) in rows {
            let runs: Vec<&RunOutcome> =
                self.runs_of(name, ABLATION_SCENARIO).into_iter().filter(|r| seeds.is_empty() || seeds.contains(&r.job.seed)).collect();
            let what = self.variants.iter().find(|v| v.name == *name).map_or(*name, |v| v.what.as_str());
            if runs.is_empty() {
                let _ = writeln!(out, "| {what} | not run | | | | | {paper_says} |");
                continue;
            }
            let a = aggregate(&runs, self.oracle.get(ABLATION_SCENARIO), self.max_steps);
            let _ = writeln!(
                out,
                "| {what} | {} | {} | {:.1} | {:.0} | {:.0} s | {paper_says} |",
                interval(&a),
                pct(a.collision),
                a.effectiveness,
                a.env_steps,
                a.wall_s
            );
        }
        out.push('\n');
    }

    /// The whole `results.md`.
    pub fn markdown(&self) -> String {
        let p = self.provenance;
        let mut o = String::new();
        o.push_str("# Results: the paper reproduced, and how we compare\n\n");
        let _ = writeln!(
            o,
            "Every measured number and figure below was written by `crl report` (the paper's own figures are quoted from its Table 5).\n\n\
             - command: `{}`\n- commit: `{}`\n- date: {}\n- machine: {}\n- runs trained by: {}\n- budget: {}\n- evaluation: {} episodes per run, seeds {}.. \
             (disjoint from training), deterministic policy, the protocol of `environment.md` section 6\n",
            p.command,
            p.commit,
            p.date,
            p.machine,
            p.trained_by.as_deref().unwrap_or("this command"),
            p.budget,
            self.episodes,
            self.eval_seed
        );

        o.push_str("## Table 5: the paper beside ours\n\n");
        o.push_str(
            "Success is the mean over seeds with its 95% t-interval across seeds (per-seed values after it); \
             \"pooled\" is over all seeds' episodes with its Wilson interval. Effectiveness: mean steps over the first 10 \
             episodes, a failure counting the step cap (lower is better). Convergence: the first training episode from which \
             the 100-episode average return stays within 5% of its range of its final value (per seed).\n\n",
        );
        o.push_str("| scenario | method | success | per seed | pooled | over solvable | collision | effectiveness | training time | env steps | convergence episode |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
        for (scenario, success, eff, hours, conv) in PAPER_TABLE5 {
            let _ = writeln!(o, "| {scenario} | paper (RTX 4090) | {success:.0}% | | | | | {eff:.1} | {hours} h | | {conv} |");
            for variant in TABLE5_VARIANTS {
                let what = match variant {
                    "paper" => "DDPG, paper settings (ours)".to_string(),
                    "td3" => "TD3, paper settings (ours, beyond the paper)".to_string(),
                    "sac" => "SAC, paper settings (ours, beyond the paper)".to_string(),
                    _ => format!("our best ({})", self.best().map_or("-".into(), |b| learner_name(&b.cfg))),
                };
                match self.agg(variant, scenario) {
                    Some(a) => {
                        let _ = writeln!(
                            o,
                            "| {scenario} | {what} | {} | {} | {} | {} | {} | {:.1} | {:.0} s | {:.0} | {} |",
                            interval(&a),
                            seeds_list(&a),
                            a.pooled,
                            a.solvable,
                            pct(a.collision),
                            a.effectiveness,
                            a.wall_s,
                            a.env_steps,
                            convergence(&a)
                        );
                    }
                    None => {
                        let _ = writeln!(o, "| {scenario} | {what} | not run | | | | | | | | |");
                    }
                }
            }
            if let Some(b) = self.baseline.get(scenario) {
                let _ = writeln!(
                    o,
                    "| {scenario} | classical baseline (Jacobian + repulsion) | {} | | {} | | {} | {:.1} | none | | |",
                    pct(b.success.rate),
                    b.success,
                    pct(b.collision.rate),
                    b.effectiveness_score
                );
            }
            if let Some(v) = self.oracle.get(scenario) {
                let _ = writeln!(
                    o,
                    "| {scenario} | oracle ceiling (grid {} 1/m: solvable, fewest steps) | {} | | {} | | | {:.1} | none | | |",
                    v.grid_step,
                    pct(v.solvable(self.max_steps).rate),
                    v.solvable(self.max_steps),
                    v.effectiveness(self.max_steps)
                );
            }
        }
        o.push('\n');

        o.push_str("## The oracle: what is solvable, and in how few steps\n\n");
        o.push_str("A breadth-first search over a grid of curvature space with the environment's rate limit and collision test (`shared/src/oracle.rs`), on the same evaluation episodes.\n\n");
        o.push_str("| scenario | solvable | fewest env steps, median | effectiveness the oracle would score |\n|---|---|---|---|\n");
        for (scenario, v) in SCENARIOS.iter().filter_map(|s| self.oracle.get(*s).map(|v| (s, v))) {
            let _ = writeln!(
                o,
                "| {scenario} | {} | {} | {:.1} |",
                v.solvable(self.max_steps),
                v.median_steps().map_or("-".into(), |m| m.to_string()),
                v.effectiveness(self.max_steps)
            );
        }
        o.push('\n');

        let _ = writeln!(o, "## Table 2 re-run: architectures (DDPG, paper settings, {ABLATION_SCENARIO})\n");
        self.ablation_table(
            &mut o,
            &[
                ("arch-a1", "unstable convergence"),
                ("paper", "A2 [400, 300, 200] ReLU: best performance"),
                ("arch-a3", "slower training"),
                ("arch-a4", "poor learning"),
            ],
        );
        let _ = writeln!(o, "## Table 3 re-run: learning rates (DDPG, paper settings, {ABLATION_SCENARIO})\n");
        self.ablation_table(
            &mut o,
            &[("paper", "0.001: stable, best balance"), ("lr-0.005", "unstable, high variance"), ("lr-0.0001", "slow convergence")],
        );
        let _ = writeln!(o, "## The choices the paper leaves open ({ABLATION_SCENARIO})\n");
        let defaults = crl_shared::EnvConfig::default();
        let ours = format!("ours: d_safe {}, collision penalty {}", defaults.d_safe(), defaults.reward.collision_penalty);
        let best_obs = self.best().map_or("-".into(), |b| format!("{:?}", b.cfg.env.observation).to_lowercase());
        let _ = writeln!(
            o,
            "Reward settings act through DDPG's reward, so they are measured on the paper's DDPG (a learner that imitates the oracle ignores the reward); {ours}. The observation preset is measured on our best configuration, whose preset is `{best_obs}`.\n"
        );
        self.ablation_table(
            &mut o,
            &[
                ("dsafe-0.025", "d_safe not given"),
                ("paper", ours.as_str()),
                ("dsafe-0.1", ""),
                ("penalty-0", "no collision penalty stated"),
                ("penalty-1000", ""),
            ],
        );
        let ours_obs = format!("ours: `{best_obs}`");
        self.ablation_table(&mut o, &[("obs-paper", "eq. 10 as written"), ("obs-rich", ""), ("best", ours_obs.as_str())]);
        self.body_section(&mut o);
        self.priority_section(&mut o);
        self.moving_section(&mut o);
        if let Some(c) = self.committed {
            self.committed_section(&mut o, c);
        }
        o.push_str(LONGER_RUNS);

        o.push_str("## Time to success\n\n");
        let _ = writeln!(
            o,
            "Periodic evaluation success ({} episodes each) against training wall time, every run of Table 5.\n",
            self.periodic_episodes
        );
        if let Some(f) = &self.time_to_success {
            let _ = writeln!(o, "![time to success]({f})\n");
        }
        o.push_str("## Figures 4-7 (our best, seed 0)\n\n");
        for (scenario, files) in SCENARIOS.iter().filter_map(|s| self.figures.get(*s).map(|f| (s, f))) {
            let _ = writeln!(o, "### {scenario}\n");
            for f in files {
                let _ = writeln!(o, "![{scenario}]({f})\n");
            }
        }
        o.push_str(DEVIATIONS);
        if self.best().is_some_and(|b| b.cfg.learner == LearnerKind::Dagger) {
            o.push_str("- Our best configuration is not DDPG: it is DAgger from a grid-search oracle that sees the obstacles at training time only; the trained actor acts on its observation alone and is evaluated exactly like the DDPG actors.\n");
        }
        o
    }
}

/// The head of every method table (whole-body collision, prioritised replay, moving obstacles).
const METHOD_HEADER: &str =
    "| scenario | method | success | per seed | over solvable | collision | effectiveness | env steps |\n|---|---|---|---|---|---|---|---|\n";

/// Where the runs too long for a report's budget are measured (each takes 25-45 minutes here).
const LONGER_RUNS: &str = "## Beyond the paper, at full budgets\n\n\
Some runs take 25-45 minutes each on this machine, too long for a report's budget, so the report does not train them. \
Their measured results, each with the command that reproduces it, are in: \
`policies/README.md` (the committed per-scenario policies), \
`docs/one-policy.md` (one policy trained across easy, medium and hard, three seeds, against the per-scenario ones), \
`docs/body-collision.md` (whole-body collision: policies for all three scenarios at 300k env steps, against the oracle's ceiling, and the students' look-ahead portfolios on all 500 held-out episodes of each scenario against the oracle's verdicts, where the 98% target is measured) and \
`docs/moving-obstacles.md` (moving obstacles: the still policies on them, and policies trained on them).\n\n";

/// The deviations from the paper (`environment.md`, last section), each with its reason.
const DEVIATIONS: &str = "## Deviations from the paper\n\n\
- Eq. (1): the rotation sign is read so that positive curvature bends the section counter-clockwise, as the authors' code does; as printed it contradicts their figures.\n\
- Eq. (10): the observation has 4 + N entries (tip, goal, one distance per obstacle); the paper's count of 6 + N does not match its own list. The `rich` and `kinematic` presets add scaled and derived features, measured above.\n\
- Eq. (14)/(15): signs read as the authors' code does (a penalty is negative), since as printed the reward would favour moving away from the goal.\n\
- Constants the paper does not give (section lengths, curvature range, dt, kdot_max, goal tolerance, obstacle radius and margin, scenario placement) are fixed in `environment.md`; the tolerance (5 mm) is the authors' code's.\n\
- The collision penalty and d_safe are not stated; ours are in the ablation table above, with the alternatives measured.\n\
- The tip position comes from forward kinematics, not from integrating the Jacobian, so it never drifts.\n";

/// The Table 5 run of `variant` with the lowest seed on `scenario`, if any.
pub fn first_run<'a>(runs: &'a [RunOutcome], variant: &str, scenario: &str) -> Option<&'a RunOutcome> {
    runs.iter().filter(|r| r.job.variant == variant && r.job.scenario == scenario).min_by_key(|r| r.job.seed)
}

/// The variant of `name`.
pub fn variant<'a>(variants: &'a [Variant], name: &str) -> Result<&'a Variant> {
    match variants.iter().find(|v| v.name == name) {
        Some(v) => Ok(v),
        None => bail!("no report variant `{name}`"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(variant: &'static str, seed: u64, statuses: &[Status]) -> RunOutcome {
        let records: Vec<EpisodeRecord> = statuses
            .iter()
            .enumerate()
            .map(|(i, &status)| EpisodeRecord {
                seed: i as u64,
                status,
                steps: 200,
                episode_return: 0.0,
                path_length: 0.0,
                smoothness: 0.0,
                final_error: 0.0,
                min_clearance: None,
            })
            .collect();
        RunOutcome {
            job: Job { variant, scenario: "easy".into(), seed },
            dir: PathBuf::new(),
            summary: Summary::of("easy", &records, 500),
            records,
            wall_s: 10.0,
            env_steps: 1000,
            train_episodes: 5,
            convergence: Some(3),
            curve: Vec::new(),
            budget_steps: 1000,
            budget_s: 0.0,
        }
    }

    #[test]
    fn the_plan_has_table5_on_every_scenario_and_ablations_on_one() {
        let best = TrainConfig::from_toml_str(BEST_CONFIG).unwrap();
        let v = variants(&best, "configs/dagger-follow.toml");
        let j = jobs(&v, 3, 1);
        assert_eq!(j.iter().filter(|j| j.variant == "paper").count(), 9);
        assert_eq!(j.iter().filter(|j| j.variant == "best").count(), 9);
        assert_eq!(j.iter().filter(|j| j.variant == "td3").count(), 9);
        assert_eq!(j.iter().filter(|j| j.variant == "sac").count(), 9);
        assert_eq!(j.iter().filter(|j| j.variant == "body").count(), 9);
        assert_eq!(j.iter().filter(|j| j.variant == "per").count(), 9);
        let moving: Vec<&str> = j.iter().filter(|j| j.variant == "moving").map(|j| j.scenario.as_str()).collect();
        assert_eq!(moving.len(), 9);
        assert!(moving.iter().all(|s| s.ends_with("-moving")), "{moving:?}");
        assert_eq!(j.len(), 63 + (v.len() - 7));
        assert!(j.iter().filter(|j| !on_every_scenario(j.variant)).all(|j| j.scenario == ABLATION_SCENARIO && j.seed == 0));
        let names: std::collections::BTreeSet<&str> = v.iter().map(|v| v.name).collect();
        assert_eq!(names.len(), v.len(), "variant names are unique");
        for v in &v {
            v.cfg.validate().unwrap_or_else(|e| panic!("{}: {e}", v.name));
        }
        assert_eq!(variant(&v, "arch-a4").unwrap().cfg.ddpg.actor_architecture, Architecture::A4);
    }

    #[test]
    fn aggregation_gives_the_seed_interval_pooled_rate_and_solvable_rate() {
        use Status::*;
        let a = outcome("paper", 0, &[Success, Success, Collision, Truncated]);
        let b = outcome("paper", 1, &[Success, Success, Success, Truncated]);
        // Episode 3 (index 3) is unsolvable: both runs' timeouts there do not count against them.
        let oracle = OracleVerdicts {
            scenario: "easy".into(),
            grid_step: 0.1,
            first_seed: 0,
            fewest_steps: vec![Some(100), Some(120), Some(150), None],
        };
        let g = aggregate(&[&a, &b], Some(&oracle), 500);
        assert_eq!(g.per_seed, vec![0.5, 0.75]);
        assert!((g.mean - 0.625).abs() < 1e-12);
        // sd = 0.1768, half-width 12.706 * 0.1768 / sqrt 2 = 1.588: clipped to [0, 1].
        assert_eq!(g.across_seeds, Some((0.0, 1.0)));
        assert_eq!((g.pooled.count, g.pooled.total), (5, 8));
        assert_eq!((g.solvable.count, g.solvable.total), (5, 6));
        assert!((g.collision - 0.125).abs() < 1e-12);
        assert_eq!(oracle.solvable(500).count, 3);
        assert_eq!(oracle.solvable(120).count, 2, "a path longer than the step cap cannot succeed");
        // Three seeds: 0.5, 0.75, 0.5 -> mean 7/12, sd 0.1443, half-width 4.303 * 0.1443 / sqrt 3
        // = 0.359: [0.225, 0.942], inside [0, 1].
        let c = outcome("paper", 2, &[Success, Success, Collision, Collision]);
        let g = aggregate(&[&a, &b, &c], None, 500);
        let (lo, hi) = g.across_seeds.unwrap();
        let m = 7.0 / 12.0;
        let half = 4.303 * (((0.5f64 - m).powi(2) * 2.0 + (0.75f64 - m).powi(2)) / 2.0).sqrt() / 3f64.sqrt();
        assert!(lo > 0.0 && hi < 1.0 && (lo - (m - half)).abs() < 1e-9 && (hi - (m + half)).abs() < 1e-9, "{lo} {hi}");
        assert_eq!(oracle.median_steps(), Some(120));
        assert!((oracle.effectiveness(500) - (100.0 + 120.0 + 150.0 + 500.0) / 4.0).abs() < 1e-12);
    }

    #[test]
    fn a_run_directory_is_found_by_its_prefix_only_when_finished() {
        let dir = std::env::temp_dir().join(format!("crl-report-find-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let job = Job { variant: "arch-a1", scenario: "easy".into(), seed: 2 };
        let run = dir.join("easy-arch-a1-s2-20261213-120000");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::create_dir_all(dir.join("easy-arch-a1-s20-20261213-130000")).unwrap();
        assert_eq!(find_run(&dir, &job), None, "unfinished");
        std::fs::write(run.join("final_eval.json"), "{}").unwrap();
        std::fs::write(run.join("actor.safetensors"), "x").unwrap();
        assert_eq!(find_run(&dir, &job), Some(run));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
