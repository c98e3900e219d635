//! The deterministic simulation's speed: the wall time of running one scenario under each of
//! the five architectures, repeated, as percentiles; each architecture against `direct` (the
//! one without estimator, filter or path follower), and all five together.

use crate::report::{Case, Report};
use hdrhistogram::Histogram;
use std::path::PathBuf;
use std::time::Instant;
use teleop::sim::{self, Architecture};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The scenario.
    #[arg(default_value = "scenarios/thesis-sim.toml")]
    pub scenario: PathBuf,
    /// Repetitions after one warm-up run (default 50, or 10 with --quick).
    #[arg(long)]
    pub iterations: Option<u32>,
    #[arg(long)]
    pub quick: bool,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

pub fn run(args: &SimArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    let iterations = args.iterations.unwrap_or(if args.quick { 10 } else { 50 });
    let scenario = services::scenario_io::load_scenario(&args.scenario)?;
    let seed = scenario.file.seed;
    let new_hist = || Histogram::<u64>::new_with_bounds(1, 600_000_000_000, 3);
    let mut per_arch = Vec::new();
    for arch in Architecture::ALL {
        per_arch.push((arch, new_hist()?));
    }
    let mut all = new_hist()?;
    // Warm-up run, which also counts the simulated ticks.
    let ticks: usize = Architecture::ALL
        .iter()
        .map(|&a| sim::run(&scenario, a, seed).ticks.len())
        .sum();
    for _ in 0..iterations {
        let mut total_ns = 0u64;
        for (arch, h) in &mut per_arch {
            let t0 = Instant::now();
            std::hint::black_box(sim::run(&scenario, *arch, seed).ticks.len());
            let ns = t0.elapsed().as_nanos() as u64;
            total_ns += ns;
            h.saturating_record(ns);
        }
        all.saturating_record(total_ns);
    }
    let name = &scenario.file.name;
    let mut report = Report::new(
        "sim",
        "Wall time of the deterministic simulation of one scenario, per architecture",
    );
    report.setting("scenario", args.scenario.display());
    report.setting("iterations", iterations);
    report.setting(
        "simulated",
        format!(
            "{ticks} robot ticks of 50 ms ({:.0} s) per 5 architectures",
            ticks as f64 * 0.05
        ),
    );
    let direct = format!("{name} {}", Architecture::Direct.name());
    for (arch, h) in &per_arch {
        let case_name = format!("{name} {}", arch.name());
        let mut c = Case::from_histogram(&case_name, arch.name(), "ms", h, 1e6);
        if *arch != Architecture::Direct {
            c = c.against(&direct);
        }
        report.cases.push(c);
    }
    report.cases.push(Case::from_histogram(
        &format!("{name} × 5 architectures"),
        "all five",
        "ms",
        &all,
        1e6,
    ));
    report.link_baselines();
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}
