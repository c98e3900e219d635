//! The deterministic simulation's speed: the wall time of running one scenario under each of
//! the five architectures, repeated, as percentiles; each architecture against `direct` (the
//! one without estimator, filter or path follower), and all five together.
//!
//! And the waypoint operator's planner on a large map: building the occupancy and clearance of
//! a 30 × 30 m map with 1 000 small circles and planning across it, against the same on the
//! empty map of that size (what the obstacles cost).

use crate::report::{Case, Report};
use hdrhistogram::Histogram;
use std::path::PathBuf;
use std::time::Instant;
use teleop::env::Map;
use teleop::planner::{GridPlanner, PlannerParams};
use teleop::sim::{self, Architecture};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The scenario.
    #[arg(default_value = "scenarios/thesis-sim.toml")]
    pub scenario: PathBuf,
    /// Repetitions after one warm-up run (default 50, or 10 with --quick).
    #[arg(long)]
    pub iterations: Option<u32>,
    /// Repetitions of the planner cases (default 5, or 2 with --quick).
    #[arg(long)]
    pub planner_iterations: Option<u32>,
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
    let planner_iterations = args
        .planner_iterations
        .unwrap_or(if args.quick { 2 } else { 5 });
    planner_cases(planner_iterations, &mut report)?;
    report.link_baselines();
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

/// Side of the large planner map (cm) and its number of circles.
const PLANNER_MAP_CM: f64 = 3000.0;
const PLANNER_CIRCLES: usize = 1000;

/// A 30 × 30 m map with 1 000 circles of radius 5 to 9 cm on a jittered 85 cm grid, clear of
/// the corners where the plan starts and ends; or the same map without the circles.
fn planner_map(with_circles: bool) -> anyhow::Result<Map> {
    let mut b = Map::builder(PLANNER_MAP_CM, PLANNER_MAP_CM).name("planner-bench");
    if with_circles {
        for i in 0..PLANNER_CIRCLES {
            let x = 250.0 + (i % 32) as f64 * 85.0 + ((i * 37) % 23) as f64;
            let y = 250.0 + (i / 32) as f64 * 85.0 + ((i * 53) % 29) as f64;
            b = b.circle(x, y, 5.0 + (i % 5) as f64);
        }
    }
    b.build()
        .map_err(|e| anyhow::anyhow!("planner bench map: {e}"))
}

/// Wall time of what the waypoint operator does at start-up (`GridPlanner::try_new` and
/// `set_obstacles` from the map's `point_blocked`), and of one plan corner to corner, on the
/// large map with and without its circles. The plan may expand every cell (`max-expansions` =
/// the cell count): the default 100 000 bounds a plan to a part of such a map.
fn planner_cases(iterations: u32, report: &mut Report) -> anyhow::Result<()> {
    let mut params = PlannerParams::default();
    let (start, goal) = (
        (100.0, 100.0),
        (PLANNER_MAP_CM - 100.0, PLANNER_MAP_CM - 100.0),
    );
    let mut probe = GridPlanner::try_new(&params, PLANNER_MAP_CM, PLANNER_MAP_CM)
        .map_err(|e| anyhow::anyhow!("planner bench: {e}"))?;
    let (nx, ny) = probe.grid_size();
    params.max_expansions = u32::try_from(nx * ny)?;
    probe.set_obstacles(|_, _| false);
    drop(probe);
    report.setting(
        "planner",
        format!(
            "{PLANNER_MAP_CM} × {PLANNER_MAP_CM} cm map ({nx} × {ny} cells of {} cm), \
             {PLANNER_CIRCLES} circles, plan ({}, {}) → ({}, {}), {iterations} iterations",
            params.resolution_cm, start.0, start.1, goal.0, goal.1
        ),
    );
    let new_hist = || Histogram::<u64>::new_with_bounds(1, 3_600_000_000_000, 3);
    let (empty_build, empty_plan) = (
        "planner start-up, empty 30 × 30 m map",
        "planner plan, empty 30 × 30 m map",
    );
    for (with_circles, build_name, plan_name) in [
        (false, empty_build, empty_plan),
        (
            true,
            "planner start-up, 30 × 30 m map, 1000 circles",
            "planner plan, 30 × 30 m map, 1000 circles",
        ),
    ] {
        let map = planner_map(with_circles)?;
        let (mut build, mut plan) = (new_hist()?, new_hist()?);
        for _ in 0..iterations {
            let t0 = Instant::now();
            let mut planner = GridPlanner::try_new(&params, map.width_cm(), map.height_cm())
                .map_err(|e| anyhow::anyhow!("planner bench: {e}"))?;
            planner.set_obstacles(|x, y| map.point_blocked(x, y));
            build.saturating_record(t0.elapsed().as_nanos() as u64);
            let t1 = Instant::now();
            let waypoints = planner
                .try_plan(start, goal)
                .map_err(|e| anyhow::anyhow!("planner bench: no plan across the map: {e}"))?
                .len();
            plan.saturating_record(t1.elapsed().as_nanos() as u64);
            std::hint::black_box(waypoints);
        }
        let mut b = Case::from_histogram(build_name, "start-up", "ms", &build, 1e6);
        let mut p = Case::from_histogram(plan_name, "plan", "ms", &plan, 1e6);
        if with_circles {
            b = b.against(empty_build);
            p = p.against(empty_plan);
        }
        report.cases.push(b);
        report.cases.push(p);
    }
    Ok(())
}
