//! `yonder`: the multi-call binary.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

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
    /// Create the link's pre-shared key (a file only the operator PC and the robot PC hold).
    Keygen(KeygenArgs),
    /// The link emulator: a UDP proxy that applies the delay models in each direction.
    Netem(services::netem::NetemArgs),
}

#[derive(Debug, clap::Args)]
struct KeygenArgs {
    /// Where to write the key (64 hex digits, mode 0600).
    #[arg(long, required_unless_present = "check")]
    out: Option<PathBuf>,
    /// Replace an existing key file.
    #[arg(long)]
    force: bool,
    /// Instead of creating a key, load FILE as the gateway and operator would and print its
    /// fingerprint (compare it on both PCs).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["out", "force"])]
    check: Option<PathBuf>,
}

fn keygen(a: &KeygenArgs) -> anyhow::Result<()> {
    use services::link::keys;
    if let Some(path) = &a.check {
        let k = keys::load_key_file(path)?;
        println!(
            "{}: valid key, fingerprint {}",
            path.display(),
            k.fingerprint_hex()
        );
        return Ok(());
    }
    let path = a.out.as_ref().context("--out FILE is required")?;
    let key = keys::generate_key()?;
    keys::write_key_file(path, &key, a.force)?;
    println!(
        "{}: new link key, fingerprint {}. Copy it to the other PC over a secure channel \
         (e.g. scp) and keep it mode 0600.",
        path.display(),
        keys::Keys::from_bytes(&key).fingerprint_hex()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Experiment(a) => services::experiment::run(&a),
        Command::Keygen(a) => keygen(&a),
        Command::Netem(a) => services::netem::run(&a),
    }
}
