//! The simulator subcommands: `fk`, `episode`, `simulate`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use crl_shared::controller::{BaselineConfig, JacobianBaseline};
use crl_shared::evaluation::evaluate;
use crl_shared::kinematics::forward;
use crl_shared::seeds::evaluation_seeds;
use crl_shared::{EnvConfig, Scenario, ScenarioRegistry};
use serde_json::json;

/// Where the environment configuration and extra scenarios come from.
#[derive(Debug, Args)]
pub struct EnvSource {
    /// Environment configuration (TOML, fields of `EnvConfig`; missing fields keep defaults).
    #[arg(long, value_name = "FILE")]
    pub env_config: Option<PathBuf>,
    /// Extra scenarios (TOML `[[scenario]]` tables) added to the built-in ones.
    #[arg(long, value_name = "FILE")]
    pub scenarios: Option<PathBuf>,
}

impl EnvSource {
    /// Reads and validates the configuration and the scenario registry.
    pub fn load(&self) -> Result<(EnvConfig, ScenarioRegistry)> {
        let cfg = match &self.env_config {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
                EnvConfig::from_toml_str(&text).with_context(|| format!("in {}", p.display()))?
            }
            None => EnvConfig::default(),
        };
        let mut reg = ScenarioRegistry::default();
        if let Some(p) = &self.scenarios {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            reg.load_toml_str(&text).with_context(|| format!("in {}", p.display()))?;
        }
        Ok((cfg, reg))
    }

    /// The configuration and the named scenario.
    pub fn scenario(&self, name: &str) -> Result<(EnvConfig, Scenario)> {
        let (cfg, reg) = self.load()?;
        let s = reg.get(name)?.clone();
        Ok((cfg, s))
    }
}

#[derive(Debug, Args)]
pub struct FkArgs {
    /// Curvatures in 1/m, comma-separated: K1,K2,K3.
    #[arg(long, value_name = "K1,K2,K3", allow_hyphen_values = true)]
    q: String,
    #[command(flatten)]
    env: EnvSource,
}

pub fn fk(a: FkArgs) -> Result<()> {
    let (cfg, _) = a.env.load()?;
    let parts: Vec<&str> = a.q.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        bail!("--q needs three comma-separated curvatures, got {} in {:?}", parts.len(), a.q);
    }
    let mut q = [0.0; 3];
    for (i, p) in parts.iter().enumerate() {
        let v: f64 = p.parse().with_context(|| format!("--q component {} is {:?}, not a number", i + 1, p))?;
        if !v.is_finite() {
            bail!("--q component {} is {v}, expected a finite number", i + 1);
        }
        q[i] = v;
    }
    let pose = forward(&q, &cfg.robot.section_lengths);
    outln!("{}", json!({ "x": pose.x, "y": pose.y, "heading": pose.heading }))?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct EpisodeArgs {
    /// Scenario name (built in: easy, medium, hard, easy-fixed, medium-fixed, hard-fixed, free,
    /// easy-moving, medium-moving, hard-moving).
    #[arg(long)]
    scenario: String,
    /// Episode seed.
    #[arg(long)]
    seed: u64,
    #[command(flatten)]
    env: EnvSource,
}

pub fn episode(a: EpisodeArgs) -> Result<()> {
    let (cfg, s) = a.env.scenario(&a.scenario)?;
    let e = crl_shared::episode::generate(&s, &cfg, a.seed)?;
    let mut out = json!({
        "scenario": s.name,
        "seed": e.seed,
        "q0": e.q0,
        "start_tip": e.start,
        "goal": e.goal,
        "goal_q": e.goal_q,
        "obstacles": e.obstacles,
        "r_obs": cfg.r_obs,
        "margin": cfg.margin,
        "d_col": cfg.d_col(),
        "d_safe": cfg.d_safe(),
        "goal_tolerance": cfg.goal_tolerance,
    });
    if !e.velocities.is_empty() {
        out["velocities"] = json!(e.velocities);
    }
    outln!("{}", serde_json::to_string_pretty(&out)?)?;
    Ok(())
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PolicyKind {
    /// Damped least-squares inverse Jacobian with a repulsive field (no learning).
    Baseline,
    /// The grid-search oracle over curvature space (knows the obstacles; the ceiling).
    Oracle,
}

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scenario name.
    #[arg(long, default_value = "easy")]
    scenario: String,
    /// Which controller acts.
    #[arg(long, value_enum, default_value = "baseline")]
    policy: PolicyKind,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// First episode seed; episodes use seeds S, S+1, ...
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print JSON (summary and per-episode records) instead of a table.
    #[arg(long)]
    json: bool,
    /// Oracle grid spacing in 1/m (`--policy oracle`).
    #[arg(long, default_value_t = crl_shared::oracle::OracleConfig::default().grid_step)]
    grid_step: f64,
    /// Extra clearance in metres the oracle's grid nodes keep beyond d_col (`--policy oracle`).
    #[arg(long, default_value_t = crl_shared::oracle::OracleConfig::default().node_margin)]
    node_margin: f64,
    /// Radius in metres within which the oracle's grid nodes count as goal nodes (0: the goal
    /// tolerance; `--policy oracle`).
    #[arg(long, default_value_t = 0.0)]
    goal_radius: f64,
    /// The oracle acts with the mean of its next this many actions (`--policy oracle`).
    #[arg(long, default_value_t = 1)]
    horizon: u32,
    /// With moving obstacles, the oracle solves again once one has moved this many metres
    /// (`--policy oracle`).
    #[arg(long, default_value_t = 0.003)]
    replan_distance: f64,
    /// With moving obstacles, the oracle's solves keep clear of where each obstacle will be over
    /// this many seconds (`--policy oracle`; 0: where they are).
    #[arg(long, default_value_t = 0.0)]
    sweep_time: f64,
    /// When the oracle's final approach stalls against an obstacle, it moves toward more
    /// clearance (`--policy oracle`; `[worker.oracle] make_room`).
    #[arg(long)]
    make_room: bool,
    /// The oracle's final approach searches the lattice of whole env steps this many steps
    /// round the robot (`--policy oracle`; `[worker.oracle] finish_search`; 0: off).
    #[arg(long, default_value_t = 0)]
    finish_search: u16,
    /// Where the oracle's margin leaves the start no way that fits the episode's step cap, it
    /// solves again with narrower margins (`--policy oracle`; `[worker.oracle] fit_fallbacks`).
    #[arg(long)]
    fit_fallbacks: bool,
    #[command(flatten)]
    env: EnvSource,
}

pub fn simulate(a: SimulateArgs) -> Result<()> {
    let (cfg, s) = a.env.scenario(&a.scenario)?;
    let seeds = evaluation_seeds(a.seed, a.episodes).map_err(anyhow::Error::msg)?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let mut baseline = JacobianBaseline::new(BaselineConfig::default());
    let oracle_cfg = crl_shared::oracle::OracleConfig {
        grid_step: a.grid_step,
        node_margin: a.node_margin,
        goal_radius: a.goal_radius,
        horizon: a.horizon,
        replan_distance: a.replan_distance,
        sweep_time: a.sweep_time,
        make_room: a.make_room,
        finish_search: a.finish_search,
        fit_fallbacks: a.fit_fallbacks,
        ..Default::default()
    };
    if let Err((field, why)) = oracle_cfg.validate() {
        bail!("--{} {why}", field.replace('_', "-"));
    }
    let mut oracle = crl_shared::oracle::OracleController::new(oracle_cfg);
    let ctrl: &mut dyn crl_shared::controller::Controller = match a.policy {
        PolicyKind::Baseline => &mut baseline,
        PolicyKind::Oracle => &mut oracle,
    };
    let (summary, records) = evaluate(&cfg, &s, ctrl, seeds)?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&json!({ "summary": summary, "episodes": records }))?)?;
    } else {
        out!("{}", summary.table())?;
    }
    Ok(())
}
