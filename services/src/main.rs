//! `yonder`: the multi-call binary.

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "yonder",
    version,
    about = "Drive a real robot over the internet from a local simulator."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a scenario in the deterministic simulation under each architecture.
    Experiment(services::experiment::ExperimentArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment(a) => services::experiment::run(&a),
    }
}
