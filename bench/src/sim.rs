//! The deterministic simulation's speed: the wall time of running one scenario under all five
//! architectures, repeated, as percentiles.

use crate::report::Case;
use hdrhistogram::Histogram;
use std::path::PathBuf;
use std::time::Instant;
use teleop::sim::{self, Architecture};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The scenario.
    #[arg(default_value = "scenarios/thesis-sim.toml")]
    pub scenario: PathBuf,
    /// Repetitions after one warm-up run.
    #[arg(long, default_value_t = 50)]
    pub iterations: u32,
    /// Write the cases as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    let scenario = services::scenario_io::load_scenario(&args.scenario)?;
    let seed = scenario.file.seed;
    let all = || {
        let mut ticks = 0usize;
        for arch in Architecture::ALL {
            ticks += sim::run(&scenario, arch, seed).ticks.len();
        }
        ticks
    };
    let ticks = all();
    let mut h = Histogram::<u64>::new_with_bounds(1, 600_000_000_000, 3)?;
    for _ in 0..args.iterations {
        let t0 = Instant::now();
        std::hint::black_box(all());
        h.saturating_record(t0.elapsed().as_nanos() as u64);
    }
    let case = Case::from_histogram(
        &format!("sim {} × 5 architectures", scenario.file.name),
        "ms",
        &h,
        1e6,
    );
    println!("{}", case.line());
    println!(
        "  ({ticks} robot ticks of 50 ms simulated per run, {:.0} s of robot time)",
        ticks as f64 * 0.05
    );
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&[case])?)?;
    }
    Ok(())
}
