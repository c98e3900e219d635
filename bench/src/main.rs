//! `yonder-bench`: Yonder's benchmarks. Every case prints one line with HdrHistogram
//! percentiles and, where it has one, the ratio to a baseline measured in the same run.

mod report;
mod sim;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "yonder-bench",
    version,
    about = "Yonder's latency and throughput benchmarks."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Deterministic simulation: wall time to run a scenario under every architecture.
    Sim(sim::SimArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Sim(a) => sim::run(&a),
    }
}
