//! `corra`: the workstation command. A thin dispatcher: one module per subcommand.

mod bench;
mod demo;
mod experiment;
mod plot;
mod plotting;
mod report;
mod solve;
mod top;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Counts heap allocations so that `corra bench` can report them.
#[global_allocator]
static GLOBAL: shm_types::alloc_count::CountingAlloc = shm_types::alloc_count::CountingAlloc;

#[derive(Debug, Parser)]
#[command(name = "corra", version, about = "CorrA workstation command")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Solve one scenario offline and print the plan as JSON.
    Solve(solve::SolveArgs),
    /// Time the solver (cold solves and warm MPC steps) for the paper's horizons.
    Bench(bench::BenchArgs),
    /// Run the whole system on the built-in simulator; print a summary and write plots.
    Demo(demo::DemoArgs),
    /// Live view of the processes' health records (`--once --json` for scripts).
    Top(top::TopArgs),
    /// The demo's report (summary, metrics, plots) for a controller flight recording.
    Plot(plot::PlotArgs),
    /// The paper's tables (lambda success, solve time per horizon, travel efficiency)
    /// for CorrA against a potential-field baseline on generated scenes (`merge`: the
    /// shards of a `--shard I/N` sweep).
    #[command(args_conflicts_with_subcommands = true)]
    Experiment(experiment::ExperimentArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Solve(a) => solve::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Top(a) => top::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Experiment(a) => experiment::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("corra: {e:#}");
            ExitCode::from(2)
        }
    }
}
