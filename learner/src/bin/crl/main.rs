//! `crl`, the front door of continuum-rl: the command line over the simulator, the learner and
//! (later) the services.
//!
//! Exit codes: 0 success, 2 any error (bad arguments, unreadable or invalid files, unknown
//! scenario). Errors print once, on one line, prefixed `crl: error:`.

mod sim_commands;

use std::process::ExitCode;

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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fk(a) => sim_commands::fk(a),
        Command::Episode(a) => sim_commands::episode(a),
        Command::Simulate(a) => sim_commands::simulate(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("crl: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
