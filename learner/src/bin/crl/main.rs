//! `crl`, the front door of continuum-rl: the command line over the simulator, the learner and
//! the gRPC services.
//!
//! Exit codes: 0 success, 2 any error (bad arguments, unreadable or invalid files, unknown
//! scenario). Errors print once, on one line, prefixed `crl: error:`.

/// `print!` that returns an error instead of panicking when stdout fails; a reader that went
/// away (`crl eval --json | head`) ends the output without an error.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::write_stdout(&std::fmt::format(format_args!($($arg)*)))
    };
}

/// [`out!`] with a newline.
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::write_stdout(&std::fmt::format(format_args!("{}\n", format_args!($($arg)*))))
    };
}

mod report_command;
mod service_commands;
mod sim_commands;
mod trace_command;
mod train_commands;

use std::process::ExitCode;

// mimalloc rather than the system allocator: under 32 streaming workers glibc's malloc let the
// learner's resident memory creep by about 0.2 MiB/s (freed memory it kept; the live heap was
// flat), mimalloc holds it flat (docs/reliability.md, "Load").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};

/// Train and evaluate obstacle-avoiding controllers for a planar three-section continuum robot.
#[derive(Debug, Parser)]
#[command(name = "crl", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Forward kinematics of one configuration, as JSON `{"x":..,"y":..,"heading":..}`.
    Fk(sim_commands::FkArgs),
    /// The generated episode of a scenario and seed, as JSON.
    Episode(sim_commands::EpisodeArgs),
    /// Run a controller over evaluation episodes and print the metrics.
    Simulate(sim_commands::SimulateArgs),
    /// Train a policy in local single-node mode; ends with an evaluation.
    Train(train_commands::TrainArgs),
    /// Evaluate an exported actor by the evaluation protocol.
    Eval(train_commands::EvalArgs),
    /// The action of an exported actor for one observation, as JSON.
    Act(train_commands::ActArgs),
    /// Draw the paper's Figures 4-7 for a finished run.
    Figures(train_commands::FiguresArgs),
    /// Evaluation success against wall time for finished runs, one panel per scenario (PNG).
    Curves(train_commands::CurvesArgs),
    /// One evaluation episode of a run's policy, step by step, beside its oracle teacher's label
    /// at each state (CSV).
    Trace(trace_command::TraceArgs),
    /// The paper-reproduction report: train (or load) every run, evaluate, write results.md.
    Report(report_command::ReportArgs),
    /// Train with remote rollout workers over gRPC, and serve policy queries.
    Learner(service_commands::LearnerArgs),
    /// A rollout worker: run environments with the learner's newest policy, stream transitions.
    RolloutWorker(service_commands::WorkerArgs),
    /// Serve an exported actor over gRPC (Act, GetPolicy, Rollout, Status), without training.
    Serve(service_commands::ServeArgs),
    /// Call a running learner: status, act, policy.
    Query(service_commands::QueryArgs),
}

/// Writes `text` to stdout (what [`out!`] and [`outln!`] call).
fn write_stdout(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    match stdout.write_all(text.as_bytes()).and_then(|()| stdout.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.map_err(|e| anyhow::anyhow!("cannot write to stdout: {e}")),
    }
}

fn main() -> ExitCode {
    // candle's matrix products are slower on two threads than on one for these small matrices
    // (`../shared/spec/anchors.md`); one thread is also what makes runs reproducible.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fk(a) => sim_commands::fk(a),
        Command::Episode(a) => sim_commands::episode(a),
        Command::Simulate(a) => sim_commands::simulate(a),
        Command::Train(a) => train_commands::train(a),
        Command::Eval(a) => train_commands::eval(a),
        Command::Figures(a) => train_commands::figures(a),
        Command::Curves(a) => train_commands::curves(a),
        Command::Trace(a) => trace_command::trace(a),
        Command::Act(a) => train_commands::act(a),
        Command::Report(a) => report_command::report(a),
        Command::Learner(a) => service_commands::learner(a),
        Command::RolloutWorker(a) => service_commands::rollout_worker(a),
        Command::Serve(a) => service_commands::serve(a),
        Command::Query(a) => service_commands::query(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("crl: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
