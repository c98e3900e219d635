//! `yonder-bench`: Yonder's benchmarks. Every case prints one line with HdrHistogram
//! percentiles (p50/p90/p99/p99.9/max) and the ratio of its p99 to a baseline measured in the
//! same run; `--json FILE` writes the report, `--out DIR` the report and its SVG plots.
//! `run-all` runs every part and writes `report.md`.
//!
//! Benchmarks never assert timing: they report numbers and evaluate goals in the report.

mod console;
mod cyclictest;
mod e2e;
mod gateway;
mod hog;
mod ipc;
mod lateness;
mod netem;
mod plot;
mod record;
mod report;
mod run_all;
mod sim;
mod soak;
mod stack;

use anyhow::Context;
use clap::{Parser, Subcommand};
use report::Report;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "yonder-bench",
    version,
    about = "Yonder's latency and throughput benchmarks, each against a baseline of the same run."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Deterministic simulation: wall time to run a scenario under every architecture.
    Sim(sim::SimArgs),
    /// IPC hop latency: Yonder's ports vs raw iceoryx2, sockets and crossbeam.
    Ipc(ipc::IpcArgs),
    /// Control-loop wake-up lateness and compute time vs cyclictest.
    Loop(lateness::LoopArgs),
    /// End to end on a running stack: capture → wheel command, gateway → wheel command,
    /// compute per tick.
    E2e(e2e::E2eArgs),
    /// Gateway: authenticated round trip vs a raw UDP echo, highest rate with no loss.
    Gateway(gateway::GatewayArgs),
    /// Link emulator: measured − model delay per datagram vs the direct loopback path.
    Netem(netem::NetemArgs),
    /// The operator's T-loop with and without the browser console (0 and 5 tabs): issue-time
    /// jitter, the state rate and the page's frame rate in headless Chromium.
    Console(console::ConsoleArgs),
    /// The recorder's cost: control-loop lateness without and with `yonder record`, its CPU.
    Record(record::RecordArgs),
    /// Every benchmark, with report.md, JSON and plots in --out.
    RunAll(run_all::RunAllArgs),
    /// Soak: the whole stack for ten minutes through the link emulator; memory per process,
    /// message accounting, overruns, whole-run loop timing (report.md in --out).
    Soak(soak::SoakArgs),
    /// The echo peer of one ipc case (started by `ipc`).
    #[command(hide = true)]
    IpcEcho(ipc::EchoArgs),
    /// The echo peer of one gateway case (started by `gateway`).
    #[command(hide = true)]
    GatewayEcho(gateway::EchoArgs),
    /// A busy-looping CPU hog (started by `loop`).
    #[command(hide = true)]
    Hog(hog::HogArgs),
}

/// Where a single benchmark writes its results.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct OutArgs {
    /// Write the report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write `{benchmark}.json` and the plots (SVG) into this directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Prints one line per case (with its ratio), the goal verdicts and the notes, and writes
/// the JSON and plots `out` asks for. (Progress lines go to stderr while cases run.)
pub fn write_outputs(report: &Report, out: &OutArgs) -> anyhow::Result<()> {
    for line in report.lines() {
        services::outln!("{line}");
    }
    let json = report.to_json()?;
    if let Some(path) = &out.json {
        std::fs::write(path, &json).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(dir) = &out.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("{}.json", report.benchmark));
        std::fs::write(&path, &json).with_context(|| format!("writing {}", path.display()))?;
        for spec in &report.plots {
            if let Some(svg) = plot::percentile_svg(spec, &report.cases)? {
                let path = dir.join(&spec.file);
                std::fs::write(&path, svg)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    services::logging::init("bench");
    match cli.command {
        Command::Sim(a) => write_outputs(&sim::run(&a)?, &a.out),
        Command::Ipc(a) => write_outputs(&ipc::run(&a)?, &a.out),
        Command::Loop(a) => write_outputs(&lateness::run(&a)?, &a.out),
        Command::E2e(a) => write_outputs(&e2e::run(&a)?, &a.out),
        Command::Gateway(a) => write_outputs(&gateway::run(&a)?, &a.out),
        Command::Netem(a) => write_outputs(&netem::run(&a)?, &a.out),
        Command::Console(a) => write_outputs(&console::run(&a)?, &a.out),
        Command::Record(a) => write_outputs(&record::run(&a)?, &a.out),
        Command::RunAll(a) => run_all::run(&a),
        Command::Soak(a) => {
            let machine = run_all::machine_info();
            let report = soak::run(&a)?;
            write_outputs(&report, &a.out)?;
            if let Some(dir) = &a.out.out {
                let path = dir.join("report.md");
                std::fs::write(&path, soak::markdown(&report, &machine))
                    .with_context(|| format!("writing {}", path.display()))?;
                services::outln!("{} written", path.display());
            }
            Ok(())
        }
        Command::GatewayEcho(a) => gateway::run_echo(&a),
        Command::IpcEcho(a) => ipc::run_echo(&a),
        Command::Hog(a) => hog::run(&a),
    }
}
