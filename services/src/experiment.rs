//! `yonder experiment`: runs a scenario through the deterministic simulation under each
//! requested architecture, prints the metrics table (or JSON), with `--out` writes the time
//! series as CSV and the plots as SVG, and with `--record` each run as an MCAP recording.

use crate::plot;
use crate::scenario_io::load_scenario;
use anyhow::Context;
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use teleop::scenario::Scenario;
use teleop::sim::{self, Architecture, Metrics, Trace};
use teleop::time::ns_to_s;

/// Which architectures to run: `all`, one name, or a comma-separated list (`I,II,final`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ArchSelection {
    All,
    Some(Vec<Architecture>),
}

impl std::str::FromStr for ArchSelection {
    type Err = sim::UnknownArchitecture;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("all") {
            return Ok(ArchSelection::All);
        }
        s.split(',')
            .map(|a| a.trim().parse())
            .collect::<Result<Vec<_>, _>>()
            .map(ArchSelection::Some)
    }
}

impl ArchSelection {
    pub fn list(&self) -> Vec<Architecture> {
        match self {
            ArchSelection::All => Architecture::ALL.to_vec(),
            ArchSelection::Some(a) => a.clone(),
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// The scenario file (see docs/scenarios.md).
    pub scenario: PathBuf,
    /// Architecture: all, direct, I, II, III or final.
    #[arg(long, default_value = "all")]
    pub arch: ArchSelection,
    /// Seed of the delays, losses and noise (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write the time series (CSV), the metrics (JSON) and the plots (SVG) into this directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Write each architecture's run as an MCAP recording `DIR/<arch>.mcap`, in the schema of
    /// the operator's recordings (docs/recording.md).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// The JSON document of one experiment.
#[derive(Debug, Serialize)]
pub struct Report {
    pub scenario: String,
    pub seed: u64,
    pub results: Vec<Metrics>,
    /// The path follower options of spec §8.6 under architecture III.
    pub path_follower_options: Vec<OptionRow>,
}

#[derive(Debug, Serialize)]
pub struct OptionRow {
    pub option: String,
    #[serde(flatten)]
    pub metrics: Metrics,
}

pub fn run(args: &ExperimentArgs) -> anyhow::Result<()> {
    let scenario = load_scenario(&args.scenario)?;
    let seed = args.seed.unwrap_or(scenario.file.seed);
    let archs = runnable(&args.scenario, &scenario, &args.arch)?;
    let traces: Vec<(Architecture, Trace)> = archs
        .iter()
        .map(|&a| (a, sim::run(&scenario, a, seed)))
        .collect();
    let results: Vec<Metrics> = traces
        .iter()
        .map(|(a, t)| Metrics::from_trace(a.name(), t))
        .collect();
    let path_follower_options =
        if args.arch == ArchSelection::All && archs.contains(&Architecture::III) {
            sim::path_follower_variants(&scenario)
                .into_iter()
                .map(|(name, s)| OptionRow {
                    option: name.to_string(),
                    metrics: Metrics::from_trace("III", &sim::run(&s, Architecture::III, seed)),
                })
                .collect()
        } else {
            Vec::new()
        };
    let report = Report {
        scenario: scenario.file.name.clone(),
        seed,
        results,
        path_follower_options,
    };
    // A closed stdout (`| head`) drops the rest of the text; the files are still written.
    if args.json {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        crate::output::write(
            crate::output::Stream::Stdout,
            format_args!("{}", table(&scenario, &report)),
        );
    }
    if let Some(dir) = &args.record {
        for (a, t) in &traces {
            let path = dir.join(format!("{}.mcap", a.name()));
            crate::recording::site::write_trace(&path, &scenario, *a, seed, t)
                .with_context(|| format!("experiment --record {}", dir.display()))?;
        }
        if !args.json {
            crate::outln!(
                "\nwrote {} MCAP recording(s) to {}",
                traces.len(),
                dir.display()
            );
        }
    }
    if let Some(dir) = &args.out {
        write_outputs(dir, &scenario, &traces, &report)?;
        if !args.json {
            crate::outln!("\nwrote CSV, JSON and SVG plots to {}", dir.display());
        }
    }
    Ok(())
}

/// The architectures of `selection` that can run `scenario` (`Architecture::violations`): with
/// `all`, the others are skipped with a warning; an architecture named explicitly that cannot
/// run it is an error naming the rule.
pub fn runnable(
    path: &Path,
    scenario: &Scenario,
    selection: &ArchSelection,
) -> anyhow::Result<Vec<Architecture>> {
    let mut archs = Vec::new();
    for arch in selection.list() {
        let v = arch.violations(&scenario.file);
        if v.is_empty() {
            archs.push(arch);
        } else if *selection == ArchSelection::All {
            tracing::warn!("{}: architecture {arch} not run: {v}", path.display());
        } else {
            anyhow::bail!(
                "{}: architecture {arch} cannot run this scenario:\n{v}",
                path.display()
            );
        }
    }
    Ok(archs)
}

fn opt_bool(b: Option<bool>) -> &'static str {
    match b {
        Some(true) => "yes",
        Some(false) => "no",
        None => "-",
    }
}

/// The human-readable table.
pub fn table(scenario: &Scenario, report: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "scenario {} (seed {}): {}",
        scenario.file.name, report.seed, scenario.file.description
    );
    let _ = writeln!(
        s,
        "{:<7} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9} {:>6} {:>9} {:>6} {:>7}",
        "arch",
        "err rms",
        "err max",
        "Δt final",
        "Δt max",
        "dur err",
        "executed",
        "coll",
        "clear",
        "goal",
        "resync"
    );
    let _ = writeln!(
        s,
        "{:<7} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9} {:>6} {:>9} {:>6} {:>7}",
        "", "cm", "cm", "s", "s", "s", "", "", "cm", "", ""
    );
    for m in &report.results {
        let _ = writeln!(
            s,
            "{:<7} {:>9.2} {:>9.2} {:>10.2} {:>10.2} {:>9.3} {:>9} {:>6} {:>9.1} {:>6} {:>7}",
            m.arch,
            m.path_error_rms_cm,
            m.path_error_max_cm,
            m.time_diff_final_s,
            m.time_diff_max_s,
            m.duration_error_rms_s,
            format!("{}/{}", m.commands_executed, m.commands_issued),
            m.collisions,
            m.min_clearance_cm,
            opt_bool(m.goal_reached),
            m.resyncs
        );
    }
    if !report.path_follower_options.is_empty() {
        let _ = writeln!(s, "\npath follower options (spec §8.6), architecture III:");
        let _ = writeln!(
            s,
            "{:<24} {:>9} {:>9} {:>11} {:>11} {:>10}",
            "option", "err rms", "err max", "lateral rms", "v ripple", "Δt final"
        );
        let _ = writeln!(
            s,
            "{:<24} {:>9} {:>9} {:>11} {:>11} {:>10}",
            "", "cm", "cm", "cm", "cm/s", "s"
        );
        for r in &report.path_follower_options {
            let m = &r.metrics;
            let _ = writeln!(
                s,
                "{:<24} {:>9.2} {:>9.2} {:>11.2} {:>11.2} {:>10.2}",
                r.option,
                m.path_error_rms_cm,
                m.path_error_max_cm,
                m.lateral_error_rms_cm,
                m.speed_ripple_cm_s,
                m.time_diff_final_s
            );
        }
    }
    let d = report.results.first();
    if let Some(m) = d {
        let _ = writeln!(
            s,
            "\ndelay local→remote mean {:.3} s max {:.3} s; remote→local mean {:.3} s max {:.3} s",
            m.delay_lr_mean_s, m.delay_lr_max_s, m.delay_rl_mean_s, m.delay_rl_max_s
        );
    }
    s
}

fn opt_s(t: Option<i64>) -> String {
    t.map_or(String::new(), |t| format!("{:.6}", ns_to_s(t)))
}

fn write_file(dir: &Path, name: &str, text: &str) -> anyhow::Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// Writes the CSV time series, the JSON report and the plots.
pub fn write_outputs(
    dir: &Path,
    scenario: &Scenario,
    traces: &[(Architecture, Trace)],
    report: &Report,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the output directory", dir.display()))?;
    write_file(dir, "report.json", &serde_json::to_string_pretty(report)?)?;
    for (arch, t) in traces {
        let a = arch.name();
        write_file(dir, &format!("{a}-commands.csv"), &commands_csv(t))?;
        write_file(dir, &format!("{a}-ticks.csv"), &ticks_csv(t))?;
        write_file(dir, &format!("{a}-packets.csv"), &packets_csv(t))?;
        write_file(dir, &format!("{a}-local.csv"), &local_csv(t))?;
        if !t.cells_hit.is_empty() {
            let mut s = String::from("p,q\n");
            for (p, q) in &t.cells_hit {
                let _ = writeln!(s, "{p},{q}");
            }
            write_file(dir, &format!("{a}-cells.csv"), &s)?;
        }
        write_file(
            dir,
            &format!("{a}-paths.svg"),
            &plot::paths(scenario, &[(*arch, t)])?,
        )?;
    }
    write_file(
        dir,
        "paths.svg",
        &plot::paths(
            scenario,
            traces
                .iter()
                .map(|(a, t)| (*a, t))
                .collect::<Vec<_>>()
                .as_slice(),
        )?,
    )?;
    write_file(dir, "time-difference.svg", &plot::time_difference(traces)?)?;
    write_file(dir, "command-number.svg", &plot::command_number(traces)?)?;
    if let Some((_, t)) = traces.last() {
        write_file(dir, "delays.svg", &plot::delays(t)?)?;
    }
    write_file(dir, "signal.svg", &plot::signal(traces)?)?;
    Ok(())
}

fn commands_csv(t: &Trace) -> String {
    let mut s = String::from(
        "k,v_cm_s,omega_rad_s,issue_s,virtual_x_cm,virtual_y_cm,virtual_theta_rad,arrival_s,emit_s,start_s,real_x_cm,real_y_cm,real_theta_rad,path_error_cm,time_diff_s\n",
    );
    for c in &t.commands {
        let (rx, ry, rt, err) = match c.start_pose {
            Some(p) => (
                format!("{:.4}", p.x),
                format!("{:.4}", p.y),
                format!("{:.5}", p.theta),
                format!("{:.4}", c.virtual_pose.distance(p)),
            ),
            None => Default::default(),
        };
        let diff = c.start_ns.map_or(String::new(), |st| {
            format!("{:.6}", ns_to_s(st - c.issue_ns))
        });
        let _ = writeln!(
            s,
            "{},{},{},{:.6},{:.4},{:.4},{:.5},{},{},{},{rx},{ry},{rt},{err},{diff}",
            c.k,
            c.twist.v,
            c.twist.omega,
            ns_to_s(c.issue_ns),
            c.virtual_pose.x,
            c.virtual_pose.y,
            c.virtual_pose.theta,
            opt_s(c.arrival_ns),
            opt_s(c.emit_ns),
            opt_s(c.start_ns)
        );
    }
    s
}

fn ticks_csv(t: &Trace) -> String {
    let mut s = String::from(
        "t_s,x_cm,y_cm,theta_rad,target_v_cm_s,target_omega_rad_s,v_cm_s,omega_rad_s,active,backlog,min_range_cm,forward_cap_cm_s,lateral_error_cm,colliding\n",
    );
    for k in &t.ticks {
        let cap = if k.forward_cap_cm_s.is_finite() {
            format!("{:.3}", k.forward_cap_cm_s)
        } else {
            String::new()
        };
        let _ = writeln!(
            s,
            "{:.3},{:.4},{:.4},{:.5},{:.4},{:.4},{:.4},{:.4},{},{},{:.3},{cap},{:.4},{}",
            ns_to_s(k.t_ns),
            k.pose.x,
            k.pose.y,
            k.pose.theta,
            k.target.v,
            k.target.omega,
            k.executed.v,
            k.executed.omega,
            k.active.map_or(String::new(), |a| a.to_string()),
            k.backlog,
            k.min_range_cm,
            k.lateral_error_cm,
            u8::from(k.colliding)
        );
    }
    s
}

fn packets_csv(t: &Trace) -> String {
    let mut s = String::from("direction,index,send_s,arrival_s,delay_s\n");
    for (dir, list) in [
        ("local-to-remote", &t.local_to_remote),
        ("remote-to-local", &t.remote_to_local),
    ] {
        for p in list {
            let delay = p
                .arrival_ns
                .map_or(String::new(), |a| format!("{:.6}", ns_to_s(a - p.send_ns)));
            let _ = writeln!(
                s,
                "{dir},{},{:.6},{},{delay}",
                p.index,
                ns_to_s(p.send_ns),
                opt_s(p.arrival_ns)
            );
        }
    }
    s
}

fn local_csv(t: &Trace) -> String {
    let mut s = String::from(
        "i,t_s,virtual_x_cm,virtual_y_cm,virtual_theta_rad,feedback_applied,occupied_cells\n",
    );
    for l in &t.local {
        let _ = writeln!(
            s,
            "{},{:.3},{:.4},{:.4},{:.5},{},{}",
            l.i,
            ns_to_s(l.t_ns),
            l.virtual_pose.x,
            l.virtual_pose.y,
            l.virtual_pose.theta,
            l.feedback_applied,
            l.occupied_cells
        );
    }
    s
}
