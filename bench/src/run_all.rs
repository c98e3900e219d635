//! `yonder-bench run-all [--quick] --out DIR`: every benchmark part in one run, each writing
//! `{part}.json` and its plots into DIR, and one `report.md` with the machine, every goal's
//! verdict and every part's table. Full run < 10 minutes, `--quick` < 2 minutes.
//!
//! Adding a part is one function `fn(&Ctx) -> anyhow::Result<Report>` and one line in
//! [`PARTS`]; a part that fails is reported as failed and the others still run.

use crate::ipc::{IpcArgs, Mode, PayloadSize, PolicyArg, Transport};
use crate::lateness::{Dma, Load, LoopConfig};
use crate::report::{Report, goals_table};
use crate::{OutArgs, write_outputs};
use anyhow::Context;
use rt_config::SchedPolicy;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct RunAllArgs {
    /// Short runs: the whole report in under 2 minutes.
    #[arg(long)]
    pub quick: bool,
    /// Where report.md, the JSON files and the plots go (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Run only these parts (default: all).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
}

/// What every part gets.
#[derive(Debug, Clone)]
pub struct Ctx {
    pub quick: bool,
    /// The output directory, for parts that write more than their JSON and plots.
    #[allow(dead_code)]
    pub out: PathBuf,
}

/// A benchmark part of the report.
#[derive(Debug, Clone, Copy)]
pub struct Part {
    pub name: &'static str,
    pub run: fn(&Ctx) -> anyhow::Result<Report>,
}

/// The parts, in the order they run and appear in report.md.
pub const PARTS: &[Part] = &[
    Part {
        name: "ipc",
        run: ipc_part,
    },
    Part {
        name: "loop",
        run: loop_part,
    },
    Part {
        name: "sim",
        run: sim_part,
    },
    Part {
        name: "e2e",
        run: e2e_part,
    },
    Part {
        name: "gateway",
        run: gateway_part,
    },
    Part {
        name: "netem",
        run: netem_part,
    },
    Part {
        name: "console",
        run: console_part,
    },
    Part {
        name: "record",
        run: record_part,
    },
];

/// Part 7: the recorder's cost, 30 s per phase (8 s quick).
fn record_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::record::run(&crate::record::RecordArgs {
        seconds: None,
        quick: ctx.quick,
        policy: PolicyArg::Fifo,
        priority: 80,
        cpus: vec![1, 0],
        yonder: None,
        out: OutArgs::default(),
    })
}

/// Part 1: every transport, mode and payload; 100k round trips per case (10k quick).
fn ipc_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::ipc::run(&IpcArgs {
        iterations: None,
        quick: ctx.quick,
        warmup: None,
        rounds: 4,
        transports: Transport::ALL.to_vec(),
        modes: vec![Mode::Poll, Mode::Wait],
        payloads: vec![PayloadSize::B64, PayloadSize::K4],
        cpus: vec![0, 1],
        policy: PolicyArg::Fifo,
        priority: 80,
        cpu_dma_latency_us: None,
        timeout_ms: 2000,
        out: OutArgs::default(),
    })
}

/// Part 2: the full matrix at 1 ms; at 50 ms the full matrix (quick: FIFO with
/// cpu_dma_latency held, idle and loaded, the production setting).
fn loop_part(ctx: &Ctx) -> anyhow::Result<Report> {
    let mut configs = Vec::new();
    let matrix = |period_ms: u64, seconds: f64, out: &mut Vec<LoopConfig>| {
        for policy in [SchedPolicy::Other, SchedPolicy::Fifo] {
            for load in [Load::Idle, Load::Hog] {
                for dma in [Dma::Held, Dma::Off] {
                    out.push(LoopConfig {
                        period_ms,
                        policy,
                        load,
                        dma,
                        seconds,
                    });
                }
            }
        }
    };
    if ctx.quick {
        for load in [Load::Idle, Load::Hog] {
            configs.push(LoopConfig {
                period_ms: 50,
                policy: SchedPolicy::Fifo,
                load,
                dma: Dma::Held,
                seconds: 5.0,
            });
        }
        matrix(1, 2.5, &mut configs);
    } else {
        matrix(50, 10.0, &mut configs);
        matrix(1, 10.0, &mut configs);
    }
    crate::lateness::run_configs(&configs, 4, 80, 1, "cyclictest")
}

/// The existing simulation-speed benchmark.
fn sim_part(ctx: &Ctx) -> anyhow::Result<Report> {
    let relative = PathBuf::from("scenarios/thesis-sim.toml");
    let scenario = if relative.exists() {
        relative
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/thesis-sim.toml")
    };
    crate::sim::run(&crate::sim::SimArgs {
        scenario,
        iterations: None,
        planner_iterations: None,
        quick: ctx.quick,
        out: OutArgs::default(),
    })
}

/// The link emulator's accuracy, 5000 datagrams per case (2000 quick).
fn netem_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::netem::run(&crate::netem::NetemArgs {
        datagrams: None,
        quick: ctx.quick,
        out: OutArgs::default(),
    })
}

/// Part 3: the running stack with the simulated plant, final and direct architecture, 30 s
/// of driving each (8 s quick).
fn e2e_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::e2e::run(&crate::e2e::E2eArgs {
        seconds: None,
        quick: ctx.quick,
        architectures: vec!["final".into(), "direct".into()],
        policy: PolicyArg::Fifo,
        priority: 80,
        cpus: vec![1, 0],
        yonder: None,
        out: OutArgs::default(),
    })
}

/// Part 5: the operator's T-loop with and without the browser console, two rounds of 30 s per
/// case (one of 15 s quick).
fn console_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::console::run(&crate::console::ConsoleArgs {
        seconds: None,
        rounds: None,
        quick: ctx.quick,
        yonder: None,
        cases: Vec::new(),
        out: OutArgs::default(),
    })
}

/// Part 4: authenticated round trip vs raw UDP echo (100k round trips per case, 10k quick),
/// the core in process, and the rate sweep (1 s per rate, 0.5 s quick).
fn gateway_part(ctx: &Ctx) -> anyhow::Result<Report> {
    crate::gateway::run(&crate::gateway::GatewayArgs {
        iterations: None,
        quick: ctx.quick,
        warmup: None,
        rounds: 4,
        modes: vec![Mode::Poll, Mode::Wait],
        rates: vec![1000, 5000, 20_000, 50_000, 100_000],
        step_s: None,
        cpus: vec![0, 1],
        policy: PolicyArg::Fifo,
        priority: 80,
        timeout_ms: 2000,
        yonder: None,
        out: OutArgs::default(),
    })
}

/// Facts about the machine that decide how to read the numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct MachineInfo {
    pub rows: Vec<(String, String)>,
}

fn read_trimmed(path: &str) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_string())
}

/// The preemption model named in `uname -v` (`PREEMPT_RT`, `PREEMPT_DYNAMIC`, `PREEMPT`, or
/// none of them).
pub fn preempt_model(uname_v: &str) -> &'static str {
    if uname_v.contains("PREEMPT_RT") {
        "PREEMPT_RT"
    } else if uname_v.contains("PREEMPT_DYNAMIC") {
        "PREEMPT_DYNAMIC"
    } else if uname_v.contains("PREEMPT") {
        "PREEMPT"
    } else {
        "none named (voluntary or no forced preemption)"
    }
}

/// The current dynamic preemption mode, e.g. `none voluntary (full)` with the active one in
/// parentheses, where debugfs shows it.
fn dynamic_preempt() -> Option<String> {
    read_trimmed("/sys/kernel/debug/sched/preempt")
}

/// The effective `/dev/cpu_dma_latency` value, µs (opening and closing it requests nothing).
fn cpu_dma_latency_now() -> Option<i32> {
    use std::os::unix::fs::FileExt;
    let f = std::fs::File::open(rt_config::CPU_DMA_LATENCY_PATH).ok()?;
    let mut b = [0u8; 4];
    f.read_exact_at(&mut b, 0).ok()?;
    Some(i32::from_ne_bytes(b))
}

pub fn machine_info() -> MachineInfo {
    let nproc = std::thread::available_parallelism()
        .map(|n| n.get().to_string())
        .unwrap_or_else(|_| "?".into());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "?".into());
    let release = read_trimmed("/proc/sys/kernel/osrelease").unwrap_or_else(|| "?".into());
    let version = read_trimmed("/proc/sys/kernel/version").unwrap_or_else(|| "?".into());
    let mut rows = vec![
        ("nproc".to_string(), nproc),
        ("CPU".to_string(), cpu),
        ("kernel (uname -r)".to_string(), release),
        ("uname -v".to_string(), version.clone()),
        (
            "preempt model".to_string(),
            preempt_model(&version).to_string(),
        ),
    ];
    if let Some(p) = dynamic_preempt() {
        rows.push(("preempt mode (debugfs)".to_string(), p));
    }
    if let Some(us) = cpu_dma_latency_now() {
        rows.push((
            "cpu_dma_latency at start".to_string(),
            format!("{us} µs (2000000000 = no request held)"),
        ));
    }
    if let Some(rt) = read_trimmed("/proc/sys/kernel/sched_rt_runtime_us") {
        rows.push(("sched_rt_runtime_us".to_string(), rt));
    }
    if let Some(l) = read_trimmed("/proc/loadavg") {
        rows.push(("load average at start".to_string(), l));
    }
    rows.push((
        "cyclictest".to_string(),
        crate::cyclictest::version("cyclictest").unwrap_or_else(|| "not installed".into()),
    ));
    MachineInfo { rows }
}

/// The whole `report.md`.
pub fn markdown(
    quick: bool,
    elapsed_s: f64,
    machine: &MachineInfo,
    reports: &[Report],
    failures: &[(String, String)],
) -> String {
    let mut s = String::new();
    let budget_s = if quick { 120.0 } else { 600.0 };
    let _ = writeln!(
        s,
        "# Yonder benchmarks{}\n\nRun `bench/run-all{} --out DIR`: {:.0} s in all (budget {:.0} s{}).\n\
         Every ratio compares two cases measured in this run; absolute numbers are this machine's.\n",
        if quick { " (quick)" } else { "" },
        if quick { " --quick" } else { "" },
        elapsed_s,
        budget_s,
        if elapsed_s > budget_s {
            ", EXCEEDED"
        } else {
            ""
        }
    );
    let _ = writeln!(s, "## Machine\n\n| | |\n|---|---|");
    for (k, v) in &machine.rows {
        let _ = writeln!(s, "| {k} | {} |", v.replace('|', "\\|"));
    }
    let goals: Vec<_> = reports
        .iter()
        .flat_map(|r| r.goals.iter().cloned())
        .collect();
    let met = goals.iter().filter(|g| g.met == Some(true)).count();
    let not_met = goals.iter().filter(|g| g.met == Some(false)).count();
    let skipped = goals.len() - met - not_met;
    let _ = writeln!(
        s,
        "\n## Goals\n\n{met} met, {not_met} not met, {skipped} not evaluated.\n\n{}",
        goals_table(&goals)
    );
    if !failures.is_empty() {
        let _ = writeln!(s, "## Failed parts\n");
        for (name, e) in failures {
            let _ = writeln!(s, "- {name}: {e}");
        }
        let _ = writeln!(s);
    }
    for r in reports {
        // The goals are all in the table above.
        let _ = writeln!(s, "{}", r.markdown(false));
    }
    s
}

pub fn run(args: &RunAllArgs) -> anyhow::Result<()> {
    let t_start = Instant::now();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let ctx = Ctx {
        quick: args.quick,
        out: args.out.clone(),
    };
    let machine = machine_info();
    for (k, v) in &machine.rows {
        services::outln!("{k}: {v}");
    }
    let mut reports = Vec::new();
    let mut failures = Vec::new();
    for part in PARTS {
        if !args.only.is_empty() && !args.only.iter().any(|o| o == part.name) {
            continue;
        }
        services::outln!("\n=== {} ===", part.name);
        match (part.run)(&ctx) {
            Ok(report) => {
                write_outputs(
                    &report,
                    &OutArgs {
                        json: None,
                        out: Some(args.out.clone()),
                    },
                )?;
                reports.push(report);
            }
            Err(e) => {
                tracing::error!("part {} failed: {e:#}", part.name);
                failures.push((part.name.to_string(), format!("{e:#}")));
            }
        }
    }
    let elapsed = t_start.elapsed().as_secs_f64();
    let md = markdown(args.quick, elapsed, &machine, &reports, &failures);
    let path = args.out.join("report.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    services::outln!("\n{} written ({elapsed:.0} s)", path.display());
    if !failures.is_empty() {
        anyhow::bail!("{} part(s) failed: see {}", failures.len(), path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Case, Goal};

    #[test]
    fn preempt_model_reads_uname_v() {
        assert_eq!(
            preempt_model("#1 SMP PREEMPT_DYNAMIC @0"),
            "PREEMPT_DYNAMIC"
        );
        assert_eq!(preempt_model("#1 SMP PREEMPT_RT Debian"), "PREEMPT_RT");
        assert_eq!(preempt_model("#1 SMP PREEMPT Fri"), "PREEMPT");
        assert!(preempt_model("#1 SMP Debian").starts_with("none"));
    }

    #[test]
    fn report_md_has_machine_goals_and_every_part() {
        let mut a = Report::new("ipc", "hops");
        let h = {
            let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 1_000_000, 3).unwrap();
            h.record(1000).unwrap();
            h
        };
        a.cases
            .push(Case::from_histogram("x", "x", "µs", &h, 1000.0));
        a.goals
            .push(Goal::at_most("r ≤ 1.25", "x", 1.1, 1.25, "×", "d".into()));
        let b = Report::new("loop", "lateness");
        let m = MachineInfo {
            rows: vec![("nproc".into(), "2".into())],
        };
        let md = markdown(true, 90.0, &m, &[a, b], &[("sim".into(), "boom".into())]);
        assert!(md.starts_with("# Yonder benchmarks (quick)"));
        assert!(md.contains("| nproc | 2 |"));
        assert!(md.contains("1 met, 0 not met, 0 not evaluated."));
        assert!(md.contains("## ipc") && md.contains("## loop"));
        assert!(md.contains("- sim: boom"));
        assert!(!md.contains("EXCEEDED"));
        assert!(markdown(true, 200.0, &m, &[], &[]).contains("EXCEEDED"));
    }

    #[test]
    fn every_part_has_a_unique_name() {
        let mut names: Vec<_> = PARTS.iter().map(|p| p.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), PARTS.len());
    }
}
