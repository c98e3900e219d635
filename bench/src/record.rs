//! `yonder-bench record`: what the recorder costs, in one run. A real `yonder launch` stack
//! with the simulated plant (control SCHED_FIFO on its own CPU where permitted, as in
//! production), driven by `yonder inject` throughout; first `seconds` without a recorder (the
//! baseline), then `seconds` with `yonder record` writing every topic to a file.
//!
//! Measured per phase: the control loop's wake-up lateness, from every `robot/wheel_cmd` (its
//! `origin_ns` is the tick's wake-up; the lateness is taken relative to the least late tick of
//! the whole run, since the timer's first deadline is not on the bus), the CPU time of the
//! control process and, in the second phase, of the recorder (`/proc/<pid>/stat`), and what
//! the recorder received, missed and wrote.

use crate::e2e::{Placement, PlantSpec, stack_sections_for};
use crate::ipc::PolicyArg;
use crate::report::{Case, Report, Table};
use crate::stack::{BenchStack, StackSpec, yonder_binary};
use anyhow::Context;
use hdrhistogram::Histogram;
use ipc_types::*;
use services::bus::Bus;
use services::clock::monotonic_ns;
use services::health::new_histogram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// Seconds per phase (default 30, or 8 with --quick).
    #[arg(long)]
    pub seconds: Option<f64>,
    #[arg(long)]
    pub quick: bool,
    /// Scheduling policy of the control loop.
    #[arg(long, value_enum, default_value = "fifo")]
    pub policy: PolicyArg,
    /// Real-time priority of the control loop.
    #[arg(long, default_value_t = 80)]
    pub priority: u8,
    /// CPU of the control loop, CPU of every other service and of the recorder.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [1, 0])]
    pub cpus: Vec<usize>,
    /// The yonder binary (default: the one beside yonder-bench).
    #[arg(long)]
    pub yonder: Option<PathBuf>,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl RecordArgs {
    pub fn seconds(&self) -> f64 {
        self.seconds.unwrap_or(if self.quick { 8.0 } else { 30.0 })
    }
}

/// utime + stime of `pid`, ns; `None` once it is gone.
fn cpu_ns(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name may hold spaces; the fields after it are fixed.
    let rest = text.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (u, s): (u64, u64) = (f.get(11)?.parse().ok()?, f.get(12)?.parse().ok()?);
    // SAFETY: sysconf has no preconditions.
    let hz = u64::try_from(unsafe { libc::sysconf(libc::_SC_CLK_TCK) }).unwrap_or(100);
    Some((u + s) * 1_000_000_000 / hz.max(1))
}

/// One phase: wheel-command wake-up times and the CPU used by the watched processes.
struct Phase {
    wake_ns: Vec<i64>,
    cpu_ns: Vec<u64>,
    wall_ns: i64,
}

fn observe(bus: &Bus, seconds: f64, pids: &[u32]) -> anyhow::Result<Phase> {
    let mut wheel = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let cpu0: Vec<u64> = pids.iter().map(|p| cpu_ns(*p).unwrap_or(0)).collect();
    let t0 = monotonic_ns();
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut wake_ns = Vec::with_capacity((seconds * 25.0) as usize);
    while Instant::now() < end {
        wheel.drain(monotonic_ns(), |w| {
            wake_ns.push(stamp_i64(w.header.origin_ns))
        });
        std::thread::sleep(Duration::from_millis(10));
    }
    let wall_ns = monotonic_ns() - t0;
    let cpu_ns = pids
        .iter()
        .zip(cpu0)
        .map(|(p, c0)| cpu_ns(*p).unwrap_or(c0).saturating_sub(c0))
        .collect();
    Ok(Phase {
        wake_ns,
        cpu_ns,
        wall_ns,
    })
}

/// Lateness above the least late tick, ns, of the phases' wake-ups (one period `period_ns`).
fn lateness(phases: &[&[i64]], period_ns: i64) -> Vec<Histogram<u64>> {
    let reference = phases
        .iter()
        .flat_map(|p| p.iter())
        .copied()
        .min()
        .unwrap_or(0);
    // Centred on the reference, so a tick a little earlier than it is not a period late.
    let phase_of = |t: i64| (t - reference + period_ns / 2).rem_euclid(period_ns) - period_ns / 2;
    let floor = phases
        .iter()
        .flat_map(|p| p.iter())
        .map(|t| phase_of(*t))
        .min()
        .unwrap_or(0);
    phases
        .iter()
        .map(|p| {
            let mut h = new_histogram();
            for t in *p {
                h.saturating_record(u64::try_from(phase_of(*t) - floor).unwrap_or(0));
            }
            h
        })
        .collect()
}

fn start_recorder(yonder: &Path, stack: &BenchStack, cpu: usize) -> anyhow::Result<Child> {
    let out = stack.dir.join("bench.mcap");
    let mut child = Command::new(yonder)
        .args(["record", "--config"])
        .arg(stack.config_path())
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting yonder record")?;
    // The recorder runs where the other services run: the control CPU stays its own.
    let mut set = [0u64; 16];
    set[cpu / 64] |= 1 << (cpu % 64);
    // SAFETY: the mask is a valid cpu_set_t-sized buffer; the pid is our child's.
    unsafe {
        libc::sched_setaffinity(
            libc::pid_t::try_from(child.id()).unwrap_or(0),
            std::mem::size_of_val(&set),
            set.as_ptr().cast(),
        );
    }
    // Wait until it has subscribed: its file appears with the first message.
    let t0 = Instant::now();
    while !out.exists() {
        if let Some(s) = child.try_wait()? {
            anyhow::bail!("yonder record exited with {s} before recording");
        }
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(30),
            "yonder record wrote nothing in 30 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(child)
}

pub fn run(args: &RecordArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    let yonder = yonder_binary(args.yonder.as_deref())?;
    let seconds = args.seconds();
    let placement = Placement {
        policy: args.policy,
        priority: args.priority,
        control_cpu: args.cpus[0],
        other_cpu: args.cpus[1],
    };
    let spec = StackSpec {
        tag: "rec".into(),
        services: ["plant-sim", "command-filter", "control", "supervisor-feed"]
            .map(String::from)
            .to_vec(),
        architecture: "final".into(),
        health_period_ms: 1000,
        keys: false,
        sections: stack_sections_for(&placement, &PlantSpec::thesis_sim(), 0),
    };
    let mut stack = BenchStack::start(&yonder, &spec)?;
    let bus = Bus::open(&format!("bench-rec-{}", std::process::id()), &stack.bus)?;
    let mut health = bus.subscriber::<HealthV1>(&health_topic("control"), HEALTH_QOS)?;
    let t0 = Instant::now();
    let control_pid = loop {
        if let Some(h) = health.latest(monotonic_ns()) {
            break h.pid;
        }
        anyhow::ensure!(t0.elapsed() < Duration::from_secs(10), "no health/control");
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut inject = Command::new(&yonder)
        .args([
            "inject",
            &crate::stack::repo_path("scenarios/soak.toml")
                .display()
                .to_string(),
        ])
        .arg("--config")
        .arg(stack.config_path())
        .args(["--duration-s", &format!("{}", 2.0 * seconds + 30.0)])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("starting yonder inject")?;
    // Let the first commands arrive before measuring.
    std::thread::sleep(Duration::from_secs(2));
    let without = observe(&bus, seconds, &[control_pid])?;
    let recorder = start_recorder(&yonder, &stack, args.cpus[1])?;
    let with = observe(&bus, seconds, &[control_pid, recorder.id()])?;
    // SAFETY: signalling our own children, not yet reaped.
    unsafe {
        libc::kill(
            libc::pid_t::try_from(recorder.id()).unwrap_or(0),
            libc::SIGINT,
        );
    }
    let rec_out = recorder
        .wait_with_output()
        .context("waiting for yonder record")?;
    let _ = inject.kill();
    let _ = inject.wait();
    drop(health);
    drop(bus);
    stack.stop()?;

    let period_ns = 50_000_000;
    let h = lateness(&[&without.wake_ns, &with.wake_ns], period_ns);
    let mut report = Report::new(
        "record",
        "The recorder's cost: control-loop lateness without and with `yonder record` on the \
         bus, and the recorder's CPU",
    );
    report.setting("seconds per phase", seconds);
    report.setting(
        "control loop",
        format!(
            "{:?}/{} on CPU {}",
            args.policy, args.priority, args.cpus[0]
        ),
    );
    report.setting("recorder and other services on CPU", args.cpus[1]);
    report.setting("driver", "yonder inject scenarios/soak.toml");
    let base = "control lateness, no recorder";
    report
        .cases
        .push(Case::from_histogram(base, "lateness", "µs", &h[0], 1e3));
    report.cases.push(
        Case::from_histogram(
            "control lateness, recorder running",
            "lateness",
            "µs",
            &h[1],
            1e3,
        )
        .against(base),
    );
    let pct = |cpu: u64, wall: i64| 100.0 * cpu as f64 / wall.max(1) as f64;
    let mut t = Table::new(
        "CPU time per phase (% of one core)",
        &["no recorder", "recorder running"],
    );
    t.row_heading = "process".into();
    t.push_named(
        "control",
        vec![
            pct(without.cpu_ns[0], without.wall_ns),
            pct(with.cpu_ns[0], with.wall_ns),
        ],
    );
    t.push_named(
        "yonder record",
        vec![0.0, pct(with.cpu_ns[1], with.wall_ns)],
    );
    report.tables.push(t);
    let summary = String::from_utf8_lossy(&rec_out.stdout);
    report
        .notes
        .push(format!("lateness is relative to the least late tick of the whole run (the timer's first deadline is not on the bus); ticks: {} and {}", without.wake_ns.len(), with.wake_ns.len()));
    for line in summary.lines().filter(|l| !l.trim().is_empty()) {
        report.notes.push(format!("recorder: {line}"));
    }
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lateness_is_the_phase_above_the_least_late_tick() {
        let p = 50_000_000;
        let a = [1_000 + 3 * p, 1_200 + 4 * p, 5_000 + 5 * p];
        let b = [1_500 + 9 * p];
        let h = lateness(&[&a, &b], p);
        assert_eq!(h[0].min(), 0);
        assert!((h[0].max() as i64 - 4_000).abs() <= 4);
        assert!((h[1].max() as i64 - 500).abs() <= 1);
    }

    #[test]
    fn own_cpu_time_is_readable_and_grows() {
        let pid = std::process::id();
        let a = cpu_ns(pid).unwrap();
        let t = Instant::now();
        let mut x = 0u64;
        while t.elapsed() < Duration::from_millis(50) {
            x = x.wrapping_mul(31).wrapping_add(1);
        }
        assert!(x != 1);
        assert!(cpu_ns(pid).unwrap() >= a);
    }
}
