//! `crl trace`: one evaluation episode of a run's policy, step by step, beside the label its
//! oracle teacher gives at each state, as CSV. This is how a DAgger student's failures are read:
//! where it stalls, the trace shows whether the teacher still knows its move there. Each row also
//! gives the tip and the obstacles where the simulator has them, so an analysis of a collision
//! needs no kinematics or obstacle motion of its own; the last row is the state the episode ended
//! in, with no action or label.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use crl_shared::controller::Controller;
use crl_shared::evaluation::trace_episode;
use crl_shared::geometry::Point;
use crl_shared::inference::ActorPolicy;
use crl_shared::oracle::OracleController;
use crl_shared::seeds::evaluation_seeds;
use crl_shared::Env;

use crate::sim_commands::EnvSource;
use crate::train_commands::{load_actor, read_config};

#[derive(Debug, Args)]
pub struct TraceArgs {
    /// A run directory (with `actor.safetensors` and `config.toml`); the teacher is its
    /// `worker.oracle`.
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// Episode seed, as `crl eval --seed` numbers them (held-out seeds start at 1,000,000).
    #[arg(long)]
    seed: u64,
    /// Scenario (default: the one the actor trained on; required for a mix).
    #[arg(long)]
    scenario: Option<String>,
    /// Extra scenarios (TOML `[[scenario]]` tables).
    #[arg(long, value_name = "FILE")]
    scenarios: Option<PathBuf>,
}

/// What the trace lacks at one state (its curvatures and tip are the trace's own `q` and `tips`).
struct State {
    error: f64,
    clearance: f64,
    obstacles: Vec<Point>,
}

impl State {
    fn of(env: &Env) -> State {
        State { error: env.error(), clearance: env.clearance(), obstacles: env.obstacles().to_vec() }
    }

    /// The state's columns with `q` and `tip`, in the header's order around the action and label
    /// columns.
    fn columns(&self, q: &[f64; 3], tip: &Point) -> (String, String) {
        let [q1, q2, q3] = *q;
        let before = format!("{:.6},{:.6},{q1:.4},{q2:.4},{q3:.4}", self.error, self.clearance);
        let mut after = format!("{:.6},{:.6}", tip[0], tip[1]);
        for [x, y] in &self.obstacles {
            after.push_str(&format!(",{x:.6},{y:.6}"));
        }
        (before, after)
    }
}

/// A state before one step, with the actor's action before clipping and what the teacher would
/// have done there.
struct Row {
    state: State,
    action: [f32; 3],
    label: [f32; 3],
}

/// The actor acting, and the teacher labelling every state it visits as a labelling worker
/// does: following the actor's own action where `follow_learner` is set.
struct Labelled {
    actor: ActorPolicy,
    teacher: OracleController,
    rows: Vec<Row>,
}

impl Controller for Labelled {
    fn act_batch(&mut self, envs: &[&Env], obs: &[f32], actions: &mut [f32]) {
        self.actor.act_batch(envs, obs, actions);
        let mut label = [0.0f32; 3];
        self.teacher.label_batch(envs, Some(&*actions), &mut label);
        self.rows.push(Row { state: State::of(envs[0]), action: [actions[0], actions[1], actions[2]], label });
    }
}

pub fn trace(a: TraceArgs) -> Result<()> {
    let actor = load_actor(&a.run.join("actor.safetensors"))?;
    let cfg = read_config(&a.run.join("config.toml"))?;
    let reg = EnvSource { env_config: None, scenarios: a.scenarios.clone() }.load()?.1;
    let name = a.scenario.as_deref().unwrap_or(&actor.scenario);
    let mix = reg.get_mix(name)?;
    let [scenario] = mix.as_slice() else {
        bail!("the policy trained on the mix `{name}`; name one scenario of it with --scenario");
    };
    actor.check_fits(scenario).map_err(anyhow::Error::msg)?;
    evaluation_seeds(a.seed, 1).map_err(anyhow::Error::msg)?;
    let mut env = Env::new(actor.env.clone(), scenario.clone(), a.seed).context("generating the episode")?;
    let mut ctrl = Labelled {
        actor: ActorPolicy::from_weights(&actor.weights).map_err(anyhow::Error::msg)?,
        teacher: OracleController::new(cfg.worker.oracle),
        rows: Vec::new(),
    };
    let trace = trace_episode(&mut env, &mut ctrl)?;
    let obstacle_columns: String = (1..=env.obstacles().len()).map(|i| format!(",obstacle{i}_x,obstacle{i}_y")).collect();
    outln!("step,error,clearance,q1,q2,q3,action1,action2,action3,label1,label2,label3,tip_x,tip_y{obstacle_columns}")?;
    for (t, r) in ctrl.rows.iter().enumerate() {
        let (before, after) = r.state.columns(&trace.q[t], &trace.tips[t]);
        let [a1, a2, a3] = r.action;
        let [l1, l2, l3] = r.label;
        outln!("{t},{before},{a1:.5},{a2:.5},{a3:.5},{l1:.5},{l2:.5},{l3:.5},{after}")?;
    }
    let end = ctrl.rows.len();
    let (before, after) = State::of(&env).columns(&trace.q[end], &trace.tips[end]);
    outln!("{end},{before},,,,,,,{after}")?;
    let rec = &trace.record;
    eprintln!("episode {}: {:?} after {} steps, final error {:.4} m", rec.seed, rec.status, rec.steps, rec.final_error);
    Ok(())
}
