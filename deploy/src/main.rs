//! `corra`: the workstation command. A thin dispatcher: one module per subcommand.

mod bench;
mod solve;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Counts heap allocations so that `corra bench` can report them (a thin wrapper around
/// the system allocator with an atomic counter).
#[global_allocator]
static GLOBAL: bench::CountingAlloc = bench::CountingAlloc;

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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Solve(a) => solve::run(a),
        Command::Bench(a) => bench::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("corra: {e:#}");
            ExitCode::from(2)
        }
    }
}
