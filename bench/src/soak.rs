//! `yonder-bench soak`: a long run of the whole stack, ten minutes by default. A real
//! `yonder launch` stack (plant-sim, command-filter, control, supervisor-feed, gateway; control
//! SCHED_FIFO on its own CPU as in production), the link emulator (`services::netem`) between
//! the operator and the gateway with the scenario's delay and loss, and the scenario's
//! operator in process (`scenarios/soak.toml`: the waypoint operator lapping the thesis-sim
//! map). It reports:
//!
//! * resident memory per process, sampled with `yonder stats --once --json` every
//!   `--sample-s` (and `/proc` for the launcher and this process): at the end of the warm-up,
//!   at the end, the largest growth after the warm-up and the trend;
//! * the link's accounting in both directions: datagrams the emulator took in, dropped (its
//!   loss model, its queue, the end-of-run cut) and forwarded, against what the other side
//!   read; feedback published by the robot against feedback the operator received, commands
//!   issued against commands the gateway published and the control loop started;
//! * control overruns and service restarts, from the last `yonder stats`;
//! * wake-up lateness and compute time of every control tick of the run, from the histogram
//!   log the control service writes when it stops;
//! * the clock-sync round trip of every ping the operator made.
//!
//! The baseline of the loop's lateness, measured in the same run: a thread of this process
//! that does nothing but sleep to 50 ms deadlines on the control loop's CPU, with its policy
//! and one priority level below it. What both see is the platform (a descheduled vCPU stops
//! even a SCHED_FIFO thread); what only the control loop sees is Yonder's. The CPU steal time
//! the kernel counted is reported beside it.
//!
//! The end-of-run cut: the robot→operator direction is cut `--settle-s` after the issue window
//! closes (the robot has finished its last command by then, so no feedback is pending), and
//! the operator keeps reading for 3 s more. Every datagram the emulator forwarded before the
//! cut has then reached the operator, so forwarded − read is exactly what was lost outside the
//! emulator. Without the cut, the datagrams still on the way when the operator stops would be
//! indistinguishable from a real loss.
//!
//! Nothing here asserts timing; goals are evaluated in the report.

use crate::e2e::{Placement, PlantSpec, stack_sections_for};
use crate::ipc::PolicyArg;
use crate::lateness::{GOAL_COMPUTE_P99_US, GOAL_LATENESS_MARGIN_US};
use crate::report::{Case, Goal, PlotSpec, Report, Series, Table, num};
use crate::stack::{BenchStack, StackSpec, applied_rt, free_udp_port, repo_path, yonder_binary};
use anyhow::{Context, bail};
use ipc_types::*;
use serde_json::Value;
use services::bus::Bus;
use services::clock::monotonic_ns;
use services::netem::{DirectionStats, Netem, NetemConfig, Outage, OutageDirection};
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop::delay::LinkSpec;
use teleop::sim::Architecture;

/// The stack the soak runs, in launch order.
pub const SERVICES: [&str; 5] = [
    "plant-sim",
    "command-filter",
    "control",
    "supervisor-feed",
    "gateway",
];
/// The launcher's row in the memory table.
pub const LAUNCHER: &str = "launch";
/// This process's row: the operator, the link emulator and the recorder.
pub const BENCH: &str = "yonder-bench";
/// How long the operator keeps reading after the end-of-run cut: more than the largest delay
/// of any shipped profile row that is clipped below 1 s (same-domain: 0.89 s).
const READ_AFTER_CUT_S: f64 = 3.0;
/// How long after the emulator stopped the final `yonder stats` is taken: the services publish
/// their health every second, so their counters then include every datagram.
const FINAL_STATS_AFTER: Duration = Duration::from_millis(2500);
/// The recorder's poll period (every subscriber's buffer holds ≥ 200 ms of its topic).
const POLL: Duration = Duration::from_millis(5);

#[derive(Debug, clap::Args)]
pub struct SoakArgs {
    /// Seconds the operator issues commands.
    #[arg(long, default_value_t = 600.0)]
    pub seconds: f64,
    /// Memory is compared from the first sample this many seconds into the run (default 30,
    /// or a quarter of --seconds when that is shorter).
    #[arg(long)]
    pub warmup_s: Option<f64>,
    /// Period of the `yonder stats` samples (s).
    #[arg(long, default_value_t = 10.0)]
    pub sample_s: f64,
    /// Seconds after the issue window closes at which the robot→operator direction is cut
    /// (the robot has finished by then; see the module documentation).
    #[arg(long, default_value_t = 5.0)]
    pub settle_s: f64,
    /// Largest RSS growth after the warm-up that counts as flat (KiB per process).
    #[arg(long, default_value_t = 1024)]
    pub rss_growth_limit_kib: u64,
    /// The scenario: the plant's map and start, the operator, and the emulator's link models
    /// and seed.
    #[arg(long, default_value = "scenarios/soak.toml")]
    pub scenario: PathBuf,
    /// The architecture the stack runs (`direct`, `I`, `II`, `III`, `final`).
    #[arg(long, default_value = "final")]
    pub architecture: String,
    /// Scheduling policy of the control loop (fifo as in config/robot.toml; a warning, not a
    /// failure, where not permitted).
    #[arg(long, value_enum, default_value = "fifo")]
    pub policy: PolicyArg,
    /// Real-time priority of the control loop.
    #[arg(long, default_value_t = 80)]
    pub priority: u8,
    /// CPU of the control loop, CPU of every other service.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [1, 0])]
    pub cpus: Vec<usize>,
    /// The yonder binary (default: the one beside yonder-bench).
    #[arg(long)]
    pub yonder: Option<PathBuf>,
    /// Also write `report.md` (machine, goals, the soak's tables) into --out.
    #[command(flatten)]
    pub out: crate::OutArgs,
}

/// The default warm-up (s).
pub const WARMUP_S: f64 = 30.0;

impl SoakArgs {
    /// `--warmup-s`, or its default.
    pub fn warmup_s(&self) -> f64 {
        self.warmup_s.unwrap_or(WARMUP_S.min(self.seconds / 4.0))
    }

    /// Every range violation, each naming its flag.
    pub fn validate(&self) -> anyhow::Result<()> {
        let mut errors = Vec::new();
        let mut check = |ok: bool, msg: String| {
            if !ok {
                errors.push(msg);
            }
        };
        check(
            self.seconds.is_finite() && self.seconds >= 1.0 && self.seconds <= 86_400.0,
            format!("--seconds {}: must be between 1 and 86400", self.seconds),
        );
        let warmup_s = self.warmup_s();
        check(
            warmup_s.is_finite() && warmup_s >= 0.0 && warmup_s < self.seconds,
            format!(
                "--warmup-s {warmup_s}: must be at least 0 and less than --seconds {}",
                self.seconds
            ),
        );
        check(
            self.sample_s.is_finite() && self.sample_s >= 1.0 && self.sample_s <= 600.0,
            format!("--sample-s {}: must be between 1 and 600", self.sample_s),
        );
        check(
            self.settle_s.is_finite() && self.settle_s >= 0.5 && self.settle_s <= 120.0,
            format!("--settle-s {}: must be between 0.5 and 120", self.settle_s),
        );
        check(
            self.cpus.len() == 2,
            format!(
                "--cpus takes two CPUs (control loop, the other services), got {:?}",
                self.cpus
            ),
        );
        if errors.is_empty() {
            Ok(())
        } else {
            bail!("{}", errors.join("\n"))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Samples and what is computed from them (pure, tested without a stack)

/// One process in one sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcSample {
    pub name: String,
    pub pid: u32,
    pub rss_kib: u64,
    pub restarts: u32,
}

/// One sample of the running stack.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Seconds since the operator started.
    pub t_s: f64,
    pub processes: Vec<ProcSample>,
    /// Steal time per CPU so far (`/proc/stat`, clock ticks): time the hypervisor ran
    /// something else while this guest's vCPU wanted to run.
    pub steal_ticks: Vec<u64>,
    /// The whole `yonder stats --once --json` report (the sampler keeps only the latest).
    pub stats: Value,
}

/// The services of a `yonder stats --json` report: name, pid, rss_kb, restarts.
pub fn services_of(stats: &Value) -> Vec<ProcSample> {
    stats["services"]
        .as_array()
        .map(|list| {
            list.iter()
                .filter_map(|s| {
                    Some(ProcSample {
                        name: s["name"].as_str()?.to_string(),
                        pid: u32::try_from(s["pid"].as_u64()?).ok()?,
                        rss_kib: s["rss_kb"].as_u64()?,
                        restarts: u32::try_from(s["restarts"].as_u64().unwrap_or(0))
                            .unwrap_or(u32::MAX),
                    })
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Steal ticks of every `cpuN` line of a `/proc/stat` text, by N (the eighth value: user,
/// nice, system, idle, iowait, irq, softirq, steal).
pub fn steal_per_cpu(stat: &str) -> Vec<u64> {
    let mut out: Vec<u64> = Vec::new();
    for line in stat.lines() {
        let mut f = line.split_whitespace();
        let Some(n) = f
            .next()
            .and_then(|c| c.strip_prefix("cpu"))
            .and_then(|n| n.parse::<usize>().ok())
        else {
            continue;
        };
        let steal = f.nth(7).and_then(|v| v.parse().ok()).unwrap_or(0);
        if out.len() <= n {
            out.resize(n + 1, 0);
        }
        out[n] = steal;
    }
    out
}

/// Steal time of one CPU over the samples.
#[derive(Debug, Clone, PartialEq)]
pub struct StealRow {
    pub cpu: usize,
    /// Seconds of steal between the first and the last sample.
    pub steal_s: f64,
    /// `steal_s` over the time between the first and the last sample, %.
    pub share_pct: f64,
    /// The largest share in one interval between consecutive samples, %.
    pub max_interval_pct: f64,
}

/// One row per CPU from the samples' steal counters (`ticks_per_s`: `sysconf(_SC_CLK_TCK)`).
pub fn steal_rows(samples: &[Sample], ticks_per_s: f64) -> Vec<StealRow> {
    let (Some(first), Some(last)) = (samples.first(), samples.last()) else {
        return Vec::new();
    };
    let span_s = last.t_s - first.t_s;
    let cpus = first.steal_ticks.len().min(last.steal_ticks.len());
    (0..cpus)
        .map(|cpu| {
            let ticks = |s: &Sample| s.steal_ticks.get(cpu).copied().unwrap_or(0) as f64;
            let steal_s = (ticks(last) - ticks(first)).max(0.0) / ticks_per_s;
            let max_interval_pct = samples
                .windows(2)
                .filter(|w| w[1].t_s > w[0].t_s)
                .map(|w| {
                    (ticks(&w[1]) - ticks(&w[0])).max(0.0) / ticks_per_s / (w[1].t_s - w[0].t_s)
                        * 100.0
                })
                .fold(0.0, f64::max);
            StealRow {
                cpu,
                steal_s,
                share_pct: if span_s > 0.0 {
                    steal_s / span_s * 100.0
                } else {
                    0.0
                },
                max_interval_pct,
            }
        })
        .collect()
}

/// An issued command: its epoch, index and issue time (CLOCK_MONOTONIC ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Issued {
    pub epoch: u64,
    pub index: u32,
    pub issue_ns: i64,
}

/// The issued commands the gateway never published, split in two: those issued after the
/// robot had announced a newer epoch (at `announcements`: epoch and publish time of each
/// resynchronising feedback), which the gateway refuses by design (the first commands, before
/// the operator learns the robot's epoch, and the ones on the way during a resync), and the
/// rest, which the link lost. Returns (refused as stale, lost).
pub fn missing_commands(
    issued: &[Issued],
    delivered: &HashSet<(u64, u32)>,
    announcements: &[(u64, i64)],
) -> (u64, u64) {
    let mut stale = 0;
    let mut lost = 0;
    for c in issued {
        if delivered.contains(&(c.epoch, c.index)) {
            continue;
        }
        if announcements
            .iter()
            .any(|&(e, t)| e > c.epoch && t <= c.issue_ns)
        {
            stale += 1;
        } else {
            lost += 1;
        }
    }
    (stale, lost)
}

/// `VmRSS` of a `/proc/<pid>/status` text, KiB.
pub fn vm_rss_kib(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

fn rss_of_pid(pid: &str) -> Option<u64> {
    vm_rss_kib(&std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?)
}

/// Memory of one process over the run.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryRow {
    pub name: String,
    /// RSS at the first sample at or after the warm-up (KiB).
    pub start_kib: u64,
    /// RSS at the last sample (KiB).
    pub end_kib: u64,
    /// Largest RSS from the warm-up on (KiB).
    pub max_kib: u64,
    /// `max_kib − start_kib`.
    pub max_growth_kib: u64,
    /// Least-squares slope of RSS over time from the warm-up on (KiB per minute).
    pub trend_kib_per_min: f64,
    /// Samples from the warm-up on.
    pub samples: usize,
    /// Process ids seen from the warm-up on (more than one: the service restarted, and the
    /// growth compares different processes).
    pub pids: usize,
    /// Restarts the launcher counted, at the last sample.
    pub restarts: u32,
}

/// Least-squares slope of `y` over `x`; 0 with fewer than two distinct x.
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if points.len() < 2 {
        return 0.0;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 { 0.0 } else { sxy / sxx }
}

/// One row per process (in the order they first appear) from the samples at or after
/// `warmup_s`; a process with no such sample is left out.
pub fn memory_rows(samples: &[Sample], warmup_s: f64) -> Vec<MemoryRow> {
    let mut names: Vec<&str> = Vec::new();
    for s in samples {
        for p in &s.processes {
            if !names.contains(&p.name.as_str()) {
                names.push(&p.name);
            }
        }
    }
    names
        .iter()
        .filter_map(|name| {
            let series: Vec<(f64, &ProcSample)> = samples
                .iter()
                .filter(|s| s.t_s >= warmup_s)
                .filter_map(|s| {
                    s.processes
                        .iter()
                        .find(|p| p.name == *name)
                        .map(|p| (s.t_s, p))
                })
                .collect();
            let (_, first) = series.first()?;
            let (_, last) = series.last()?;
            let max_kib = series.iter().map(|(_, p)| p.rss_kib).max()?;
            let mut pids: Vec<u32> = series.iter().map(|(_, p)| p.pid).collect();
            pids.sort_unstable();
            pids.dedup();
            let points: Vec<(f64, f64)> = series
                .iter()
                .map(|(t, p)| (*t / 60.0, p.rss_kib as f64))
                .collect();
            Some(MemoryRow {
                name: (*name).to_string(),
                start_kib: first.rss_kib,
                end_kib: last.rss_kib,
                max_kib,
                max_growth_kib: max_kib.saturating_sub(first.rss_kib),
                trend_kib_per_min: slope(&points),
                samples: series.len(),
                pids: pids.len(),
                restarts: last.restarts,
            })
        })
        .collect()
}

/// One direction of the link, counted by the emulator and by the side that reads it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DatagramBalance {
    /// Taken in by the emulator from the sending side.
    pub sent: u64,
    /// Dropped by the link model's loss.
    pub model_loss: u64,
    /// Dropped by the emulator otherwise: queue full, too long, send failed, still queued
    /// when it stopped.
    pub other_drops: u64,
    /// Dropped inside an outage window (the end-of-run cut).
    pub cut: u64,
    pub forwarded: u64,
    /// Read by the receiving side (accepted or refused by its checks).
    pub received: u64,
}

impl DatagramBalance {
    pub fn of(d: &DirectionStats, received: u64) -> Self {
        Self {
            sent: d.received,
            model_loss: d.lost,
            other_drops: d.queue_full + d.oversize + d.send_errors + d.undelivered_at_exit,
            cut: d.outage,
            forwarded: d.forwarded,
            received,
        }
    }

    /// Everything the emulator dropped except the end-of-run cut.
    pub fn emulator_drops(&self) -> u64 {
        self.model_loss + self.other_drops
    }

    /// Forwarded by the emulator but never read by the receiver (negative: read more than was
    /// forwarded, a counting error).
    pub fn lost_beyond_emulator(&self) -> i64 {
        self.forwarded as i64 - self.received as i64
    }

    /// The emulator's own counts add up: taken in = forwarded + every kind of drop.
    pub fn emulator_counts_close(&self) -> bool {
        self.sent == self.forwarded + self.model_loss + self.other_drops + self.cut
    }

    /// The table row: sent, model loss, other drops, cut, forwarded, received, lost beyond.
    pub fn row(&self) -> Vec<f64> {
        vec![
            self.sent as f64,
            self.model_loss as f64,
            self.other_drops as f64,
            self.cut as f64,
            self.forwarded as f64,
            self.received as f64,
            self.lost_beyond_emulator() as f64,
        ]
    }

    pub const COLUMNS: [&'static str; 7] = [
        "sent",
        "emulator loss",
        "emulator other drops",
        "end-of-run cut",
        "forwarded",
        "received",
        "lost beyond emulator",
    ];
}

/// Of `lost` messages of one kind, how many cannot be put down to the emulator, which dropped
/// `emulator_drops` datagrams of every kind in that direction while `other_losses` datagrams
/// were lost or refused elsewhere (the receiver's checks, a bus subscriber, a failed send, or
/// a datagram balance that does not close). With no other loss every lost message was one of
/// the emulator's drops, if there were that many; otherwise at most `other_losses` of them
/// are unexplained.
pub fn lost_beyond(lost: u64, emulator_drops: u64, other_losses: u64) -> u64 {
    lost.saturating_sub(emulator_drops)
        .max(lost.min(other_losses))
}

/// `(epoch, index)` of every command a wheel command started.
pub fn started_commands(first: u32, count: u32, epoch: u64, out: &mut HashSet<(u64, u32)>) {
    for k in 0..count {
        out.insert((epoch, first.wrapping_add(k)));
    }
}

/// One `remote/feedback` sample as the recorder saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeedbackObs {
    pub epoch: u64,
    pub index: u32,
    pub resync: bool,
    pub publish_ns: i64,
}

/// Feedback the robot sent for the operator: non-resynchronising samples published before
/// `cut_ns` (the operator records those; resync announcements are resent by the gateway on
/// demand, so their count is not the datagrams'), and how many were published after it.
pub fn feedback_sent(feedback: &[FeedbackObs], cut_ns: i64) -> (u64, u64) {
    let regular = feedback.iter().filter(|f| !f.resync);
    let before = regular.clone().filter(|f| f.publish_ns < cut_ns).count() as u64;
    let after = regular.filter(|f| f.publish_ns >= cut_ns).count() as u64;
    (before, after)
}

/// `v` to one decimal, without a negative zero.
fn round1(v: f64) -> f64 {
    (v * 10.0).round() / 10.0 + 0.0
}

/// `v` to two decimals, without a negative zero.
fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0 + 0.0
}

/// A number from a `yonder stats` JSON object.
fn u64_at(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or(0)
}

/// The service `name`'s row of a stats report.
fn service<'a>(stats: &'a Value, name: &str) -> Option<&'a Value> {
    stats["services"]
        .as_array()?
        .iter()
        .find(|s| s["name"] == name)
}

/// Samples lost by `service`'s subscriber of `topic`.
fn topic_lost(stats: &Value, topic: &str, service: &str) -> u64 {
    stats["topics"]
        .as_array()
        .and_then(|list| {
            list.iter().find(|t| {
                t["name"] == topic && t["service"] == service && t["role"] == "subscriber"
            })
        })
        .map_or(0, |t| u64_at(t, "lost"))
}

/// The `control` loop's (ticks, overruns) in a stats report.
fn control_loop(stats: &Value) -> Option<(u64, u64)> {
    stats["loops"]
        .as_array()?
        .iter()
        .find(|l| l["service"] == "control" && l["name"] == "control")
        .map(|l| (u64_at(l, "ticks"), u64_at(l, "overruns")))
}

// ---------------------------------------------------------------------------------------------
// The run

/// `yonder stats --once --json` of the stack, with the launcher's and this process's memory.
fn take_sample(
    yonder: &Path,
    config: &Path,
    launcher_pid: Option<u32>,
    t0: Instant,
) -> anyhow::Result<Sample> {
    let out = Command::new(yonder)
        .args(["stats", "--once", "--json", "--config"])
        .arg(config)
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .with_context(|| format!("running {} stats", yonder.display()))?;
    let t_s = t0.elapsed().as_secs_f64();
    if !out.status.success() {
        bail!("yonder stats exited with {}", out.status);
    }
    let stats: Value = serde_json::from_slice(&out.stdout).context("yonder stats: not JSON")?;
    let mut processes = services_of(&stats);
    if let Some(pid) = launcher_pid
        && let Some(rss) = rss_of_pid(&pid.to_string())
    {
        processes.push(ProcSample {
            name: LAUNCHER.into(),
            pid,
            rss_kib: rss,
            restarts: 0,
        });
    }
    if let Some(rss) = rss_of_pid("self") {
        processes.push(ProcSample {
            name: BENCH.into(),
            pid: std::process::id(),
            rss_kib: rss,
            restarts: 0,
        });
    }
    let steal_ticks = std::fs::read_to_string("/proc/stat")
        .map(|s| steal_per_cpu(&s))
        .unwrap_or_default();
    Ok(Sample {
        t_s,
        processes,
        steal_ticks,
        stats,
    })
}

/// Samples every `period` from `t0` until `stop`; failures are counted, not fatal.
fn sample_until(
    yonder: &Path,
    config: &Path,
    launcher_pid: Option<u32>,
    t0: Instant,
    period: Duration,
    stop: &AtomicBool,
) -> (Vec<Sample>, Vec<String>) {
    let mut samples: Vec<Sample> = Vec::new();
    let mut errors = Vec::new();
    let mut next = t0;
    while !stop.load(Ordering::Relaxed) {
        if Instant::now() >= next {
            match take_sample(yonder, config, launcher_pid, t0) {
                Ok(s) => {
                    tracing::info!(
                        "soak: {:>4.0} s: {}",
                        s.t_s,
                        s.processes
                            .iter()
                            .map(|p| format!("{} {} KiB", p.name, p.rss_kib))
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                    // Only the latest whole report is kept: the rest is in `processes`.
                    if let Some(prev) = samples.last_mut() {
                        prev.stats = Value::Null;
                    }
                    samples.push(s);
                }
                Err(e) => errors.push(format!("{:.0} s: {e:#}", t0.elapsed().as_secs_f64())),
            }
            while next <= Instant::now() {
                next += period;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    (samples, errors)
}

/// What the baseline sleeper measured.
#[derive(Debug)]
struct Sleeper {
    lateness: hdrhistogram::Histogram<u64>,
    overruns: u64,
    ticks: u64,
    /// The real-time settings as applied.
    rt: String,
}

/// Sleeps to absolute deadlines `period_ns` apart with `rt` applied to this thread, recording
/// the wake-up lateness, until `stop`.
fn sleep_probe(period_ns: i64, rt: &rt_config::RtSettings, stop: &AtomicBool) -> Sleeper {
    let applied = match rt_config::apply(rt) {
        Ok(r) => r.to_string(),
        Err(e) => format!("not applied: {e}"),
    };
    let mut lateness = services::health::new_histogram();
    let mut overruns = 0;
    let mut ticks = 0;
    let mut timer = services::clock::PeriodicTimer::new(period_ns, monotonic_ns() + period_ns);
    while !stop.load(Ordering::Relaxed) {
        let tick = timer.wait();
        lateness.saturating_record(u64::try_from(tick.lateness_ns).unwrap_or(0));
        overruns += tick.missed;
        ticks += 1;
    }
    Sleeper {
        lateness,
        overruns,
        ticks,
        rt: applied,
    }
}

/// What the recorder saw on the stack's bus.
#[derive(Debug, Default)]
struct Recording {
    feedback: Vec<FeedbackObs>,
    /// `(epoch, index)` of every command the gateway published.
    delivered: HashSet<(u64, u32)>,
    command_samples: u64,
    stops: u64,
    /// `(epoch, index)` of every command the control loop started.
    executed: HashSet<(u64, u32)>,
    wheel_samples: u64,
    /// Samples the recorder's own subscribers missed (feedback, commands, wheel).
    missed: [u64; 3],
}

/// Everything one soak run measured.
#[derive(Debug)]
struct Run {
    rec: Recording,
    op: services::operator::OperatorRun,
    netem: services::netem::NetemStats,
    samples: Vec<Sample>,
    sample_errors: Vec<String>,
    /// The end-of-run cut, on CLOCK_MONOTONIC (ns).
    cut_ns: i64,
    /// When the operator finished, s after it started.
    operator_s: f64,
    lateness: Option<hdrhistogram::Histogram<u64>>,
    compute: Option<hdrhistogram::Histogram<u64>>,
    sleeper: Sleeper,
    control_rt: Option<String>,
    log_warnings: Vec<String>,
}

fn operator_text(
    gateway: std::net::SocketAddr,
    scenario: &Path,
    arch: Architecture,
    seconds: f64,
    drain_s: f64,
    robot: &services::link::PublicKey,
) -> String {
    format!(
        "[operator]\ngateway = \"{gateway}\"\nbind = \"127.0.0.1:0\"\nkey-file = \"operator.key\"\n\
         robot-public-key = \"{robot}\"\nscenario = \"{}\"\narchitecture = \"{}\"\nduration-s = {seconds:?}\ndrain-s = {drain_s:?}\n\
         status = false\n",
        scenario.display(),
        arch.name()
    )
}

fn run_soak(
    args: &SoakArgs,
    arch: Architecture,
    scenario_path: &Path,
    scenario: &teleop::scenario::Scenario,
    yonder: &Path,
) -> anyhow::Result<Run> {
    let f = &scenario.file;
    let port = free_udp_port()?;
    let real_map = f.maps.real.as_deref().unwrap_or(&f.maps.virtual_map);
    let plant = PlantSpec {
        map: std::fs::canonicalize(
            scenario_path
                .parent()
                .unwrap_or(Path::new("."))
                .join(real_map),
        )
        .with_context(|| format!("{}: maps.real {real_map}", scenario_path.display()))?,
        start_x_cm: f.start.x_cm,
        start_y_cm: f.start.y_cm,
        start_theta_deg: f.start.theta_deg,
    };
    let placement = Placement {
        policy: args.policy,
        priority: args.priority,
        control_cpu: args.cpus[0],
        other_cpu: args.cpus[1],
    };
    let spec = StackSpec {
        tag: "soak".into(),
        services: SERVICES.map(String::from).to_vec(),
        architecture: arch.name().to_string(),
        health_period_ms: 1000,
        keys: true,
        sections: stack_sections_for(&placement, &plant, port),
    };
    tracing::info!("soak: starting the stack");
    let mut stack = BenchStack::start(yonder, &spec)?;
    let gateway: std::net::SocketAddr = format!("127.0.0.1:{port}").parse()?;
    let cut_s = args.seconds + args.settle_s;
    let mut netem_cfg = NetemConfig::new(
        "127.0.0.1:0".parse()?,
        gateway,
        f.link.local_to_remote.clone(),
        f.link.remote_to_local.clone(),
        f.seed,
    );
    netem_cfg.outages = vec![Outage {
        start_s: cut_s,
        duration_s: 1.0e6,
        direction: OutageDirection::RemoteToLocal,
    }];
    let netem = Netem::bind(netem_cfg)?;
    let front = netem.listen_addr()?;
    let op_path = stack.dir.join("operator.toml");
    std::fs::write(
        &op_path,
        operator_text(
            front,
            scenario_path,
            arch,
            args.seconds,
            args.settle_s + READ_AFTER_CUT_S,
            &stack
                .robot_public
                .context("the soak stack was made with keys")?,
        ),
    )
    .with_context(|| format!("writing {}", op_path.display()))?;
    let op_cfg = OperatorConfig::load(&op_path)?;

    let bus = Bus::open(&format!("bench-soak-{}", std::process::id()), &stack.bus)?;
    let mut feedback = bus.subscriber_on(REMOTE_FEEDBACK_TOPIC)?;
    let mut commands = bus.subscriber_on(OPERATOR_COMMAND_TOPIC)?;
    let mut wheel = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut rec = Recording::default();

    let stop_netem = Arc::new(AtomicBool::new(false));
    let netem_stop = stop_netem.clone();
    let netem_t0 = monotonic_ns();
    let netem_thread = std::thread::spawn(move || netem.run(&netem_stop));
    let cut_ns = netem_t0 + (cut_s * 1e9) as i64;
    let t0 = Instant::now();
    tracing::info!(
        "soak: the operator drives for {} s through the link emulator {front} → gateway {gateway}",
        args.seconds
    );
    let operator =
        std::thread::spawn(move || services::operator::run_with(&op_cfg, false, &Shutdown::new()));
    let stop_sleeper = Arc::new(AtomicBool::new(false));
    let sleeper = {
        let stop = stop_sleeper.clone();
        let rt = rt_config::RtSettings {
            policy: rt_config::SchedPolicy::from(args.policy),
            priority: args.priority.saturating_sub(1).max(1),
            cpu_affinity: vec![args.cpus[0]],
            lock_memory: false,
            cpu_dma_latency_us: None,
            require: false,
        };
        let period_ns = 50_000_000;
        std::thread::spawn(move || sleep_probe(period_ns, &rt, &stop))
    };
    let stop_sampler = Arc::new(AtomicBool::new(false));
    let sampler = {
        let stop = stop_sampler.clone();
        let (yonder, config, pid) = (
            yonder.to_path_buf(),
            stack.config_path(),
            stack.launcher_pid(),
        );
        let period = Duration::from_secs_f64(args.sample_s);
        std::thread::spawn(move || sample_until(&yonder, &config, pid, t0, period, &stop))
    };
    let deadline =
        t0 + Duration::from_secs_f64(args.seconds + args.settle_s + READ_AFTER_CUT_S + 60.0);
    loop {
        let now = monotonic_ns();
        feedback.drain(now, |s| {
            rec.feedback.push(FeedbackObs {
                epoch: s.epoch,
                index: s.index,
                resync: s.flags & RemoteFeedbackV2::RESYNC != 0,
                publish_ns: stamp_i64(s.header.publish_ns),
            })
        });
        commands.drain(now, |c| {
            rec.command_samples += 1;
            match c.kind() {
                Some(CommandKind::Command) => {
                    rec.delivered.insert((c.epoch, c.index));
                }
                Some(CommandKind::Stop) => rec.stops += 1,
                _ => {}
            }
        });
        wheel.drain(now, |w| {
            rec.wheel_samples += 1;
            started_commands(w.started_first, w.started_count, w.epoch, &mut rec.executed);
        });
        if operator.is_finished() {
            break;
        }
        if Instant::now() > deadline {
            stop_sampler.store(true, Ordering::Relaxed);
            stop_sleeper.store(true, Ordering::Relaxed);
            stop_netem.store(true, Ordering::Relaxed);
            bail!("the operator did not finish within the run + 60 s");
        }
        std::thread::sleep(POLL);
    }
    let operator_s = t0.elapsed().as_secs_f64();
    let op = operator.join();
    stop_netem.store(true, Ordering::Relaxed);
    stop_sleeper.store(true, Ordering::Relaxed);
    let netem = netem_thread.join();
    let sleeper = sleeper
        .join()
        .map_err(|_| anyhow::anyhow!("the baseline sleeper thread panicked"))?;
    let op = op.map_err(|_| anyhow::anyhow!("the operator thread panicked"))?;
    let op = match op {
        Ok(op) => op,
        Err(e) => {
            stop_sampler.store(true, Ordering::Relaxed);
            return Err(e.context("the operator failed"));
        }
    };
    let netem = netem
        .map_err(|_| anyhow::anyhow!("the link emulator thread panicked"))?
        .context("the link emulator failed")?;
    rec.missed = [feedback.lost(), commands.lost(), wheel.lost()];
    // The recorder's ports and node leave the bus before the stack stops.
    drop((feedback, commands, wheel, bus));
    std::thread::sleep(FINAL_STATS_AFTER);
    stop_sampler.store(true, Ordering::Relaxed);
    let (mut samples, mut sample_errors) = sampler
        .join()
        .map_err(|_| anyhow::anyhow!("the sampler thread panicked"))?;
    match take_sample(yonder, &stack.config_path(), stack.launcher_pid(), t0) {
        Ok(s) => samples.push(s),
        Err(e) => sample_errors.push(format!("final sample: {e:#}")),
    }
    tracing::info!("soak: stopping the stack");
    let log = stack.stop()?;
    let mut lateness = None;
    let mut compute = None;
    for (tag, h) in stack.histograms("control")? {
        match tag.as_str() {
            "loop:control:compute" => compute = Some(h),
            "loop:control:lateness" => lateness = Some(h),
            _ => {}
        }
    }
    let log_warnings = log
        .lines()
        .filter(|l| {
            let l = l.to_lowercase();
            ["warning", "error", "exited with", "killed by", "panicked"]
                .iter()
                .any(|w| l.contains(w))
        })
        .take(20)
        .map(String::from)
        .collect();
    Ok(Run {
        rec,
        op,
        netem,
        samples,
        sample_errors,
        cut_ns,
        operator_s,
        lateness,
        compute,
        sleeper,
        control_rt: applied_rt(&log, "control"),
        log_warnings,
    })
}

/// A link model in words: the profile row's statistics where it is one, always its TOML.
fn describe_link(spec: &LinkSpec) -> String {
    let exact = serde_json::to_string(spec).unwrap_or_else(|e| format!("(not printable: {e})"));
    match &spec.model {
        teleop::delay::DelayModelSpec::Profile {
            profile,
            clip_to_max,
        } => {
            let s = profile.stats();
            format!(
                "{profile:?} profile (Table 4.2/4.3: mean {} ms, std {} ms, min {} ms, max {} ms; \
                 shifted log-normal{}), {:.1} % loss, {:?}: {exact}",
                s.mean_ms,
                s.std_ms,
                s.min_ms,
                s.max_ms,
                if *clip_to_max {
                    " clipped at the max"
                } else {
                    ""
                },
                spec.loss * 100.0,
                spec.delivery
            )
        }
        _ => exact,
    }
}

pub fn run(args: &SoakArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    args.validate()?;
    let arch: Architecture = args.architecture.parse()?;
    let scenario_path = if args.scenario.is_absolute() || args.scenario.exists() {
        args.scenario.clone()
    } else {
        repo_path(&args.scenario.to_string_lossy())
    };
    let scenario_path = std::fs::canonicalize(&scenario_path)
        .with_context(|| format!("--scenario {}", args.scenario.display()))?;
    let scenario = services::scenario_io::load_scenario(&scenario_path)?;
    let yonder = yonder_binary(args.yonder.as_deref())?;
    let f = &scenario.file;
    let mut report = Report::new(
        "soak",
        "Soak: the whole stack with the simulated plant, the link emulator and the scenario's \
         operator, memory, message accounting and control-loop timing over the whole run",
    );
    report.setting("operator seconds", args.seconds);
    report.setting("warm-up s", args.warmup_s());
    report.setting("stats sample period s", args.sample_s);
    report.setting("scenario", scenario_path.display());
    report.setting("architecture", arch.name());
    report.setting("link seed", f.seed);
    report.setting(
        "link operator → robot",
        describe_link(&f.link.local_to_remote),
    );
    report.setting(
        "link robot → operator",
        describe_link(&f.link.remote_to_local),
    );
    report.setting(
        "control loop",
        format!(
            "{:?}/{} on CPU {}, memory locked, cpu_dma_latency 0",
            args.policy, args.priority, args.cpus[0]
        ),
    );
    report.setting("other services on CPU", args.cpus[1]);
    report.setting("yonder", yonder.display());

    let run = run_soak(args, arch, &scenario_path, &scenario, &yonder)?;
    evaluate(args, &run, &mut report);
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

fn evaluate(args: &SoakArgs, run: &Run, report: &mut Report) {
    let last = run.samples.last().map(|s| &s.stats);
    let null = Value::Null;
    let last = last.unwrap_or(&null);

    // Memory.
    let rows = memory_rows(&run.samples, args.warmup_s());
    let mut mem = Table::named(
        format!(
            "resident memory per process (KiB), from the first sample at ≥ {} s to the last",
            args.warmup_s()
        ),
        "process",
        &[
            "start KiB",
            "end KiB",
            "max KiB",
            "max growth KiB",
            "trend KiB/min",
            "samples",
            "restarts",
        ],
    );
    for r in &rows {
        mem.push_named(
            &r.name,
            vec![
                r.start_kib as f64,
                r.end_kib as f64,
                r.max_kib as f64,
                r.max_growth_kib as f64,
                round1(r.trend_kib_per_min),
                r.samples as f64,
                f64::from(r.restarts),
            ],
        );
        if r.name == BENCH {
            continue;
        }
        let rule = format!(
            "memory flat: {} RSS growth after the warm-up ≤ {} KiB",
            r.name, args.rss_growth_limit_kib
        );
        report.goals.push(if r.pids > 1 {
            Goal::skipped(
                &rule,
                &r.name,
                format!("{} processes over the run (restarted)", r.pids),
            )
        } else {
            Goal::at_most(
                &rule,
                &r.name,
                r.max_growth_kib as f64,
                args.rss_growth_limit_kib as f64,
                "KiB",
                format!(
                    "{} → {} KiB (max {}), trend {} KiB/min over {} samples",
                    r.start_kib,
                    r.end_kib,
                    r.max_kib,
                    num(r.trend_kib_per_min),
                    r.samples
                ),
            )
        });
    }
    report.tables.push(mem);
    let mut series = Table::new("RSS samples (KiB)", &["t s"]);
    let names: Vec<String> = rows.iter().map(|r| r.name.clone()).collect();
    series
        .columns
        .extend(names.iter().map(|n| format!("{n} KiB")));
    for s in &run.samples {
        let mut row = vec![round1(s.t_s)];
        for n in &names {
            row.push(
                s.processes
                    .iter()
                    .find(|p| &p.name == n)
                    .map_or(f64::NAN, |p| p.rss_kib as f64),
            );
        }
        series.rows.push(row);
    }
    report.tables.push(series);

    // The link, datagram by datagram.
    let gw = service(last, "gateway");
    let gw_counter = |k: &str| gw.map_or(0, |g| u64_at(&g["counters"], k));
    let op_rx_dropped = run.op.rx.dropped_total();
    // Read by the operator: transport datagrams (accepted or dropped), handshake responses
    // (each one a session) and datagrams from another address.
    let rl = DatagramBalance::of(
        &run.netem.remote_to_local,
        run.op.rx.accepted + run.op.rx.handshakes + op_rx_dropped + run.op.foreign,
    );
    // Read by the gateway: transport datagrams (accepted or dropped) and the initiations it
    // answered, with a handshake response or a cookie (dropped ones are among the drops).
    let link_count = |k: &str| last["link"][k].as_u64().unwrap_or(0);
    let lr = DatagramBalance::of(
        &run.netem.local_to_remote,
        gw_counter("rx_accepted")
            + gw_counter("rx_dropped")
            + link_count("handshakes")
            + link_count("cookie_replies"),
    );
    let mut dgrams = Table::named(
        "datagrams per direction: the link emulator's counts against what the other side read",
        "direction",
        &DatagramBalance::COLUMNS,
    );
    dgrams.push_named("robot → operator", rl.row());
    dgrams.push_named("operator → robot", lr.row());
    report.tables.push(dgrams);
    for (name, b) in [("robot → operator", &rl), ("operator → robot", &lr)] {
        report.goals.push(Goal::at_most(
            &format!("{name} datagrams lost beyond the emulator's drops = 0"),
            name,
            b.lost_beyond_emulator().unsigned_abs() as f64,
            0.0,
            "datagrams",
            format!(
                "{} forwarded, {} read; the emulator dropped {} ({} by its loss model) and \
                 {} in the end-of-run cut",
                b.forwarded,
                b.received,
                b.emulator_drops(),
                b.model_loss,
                b.cut
            ),
        ));
        if !b.emulator_counts_close() {
            report.notes.push(format!(
                "{name}: the emulator's counts do not add up: {} taken in ≠ {} forwarded + {} \
                 lost + {} other + {} cut",
                b.sent, b.forwarded, b.model_loss, b.other_drops, b.cut
            ));
        }
    }

    // Feedback and commands.
    let (fb_sent, fb_late) = feedback_sent(&run.rec.feedback, run.cut_ns);
    let fb_received = run.op.trace.remote_to_local.len() as u64;
    let fb_lost = fb_sent.saturating_sub(fb_received);
    let fb_other = op_rx_dropped
        + rl.lost_beyond_emulator().unsigned_abs()
        + gw_counter("send_failures")
        + topic_lost(last, "remote/feedback", "gateway")
        + run.rec.missed[0];
    let fb_beyond = lost_beyond(fb_lost, rl.emulator_drops(), fb_other);
    let issued_list: Vec<Issued> = run
        .op
        .trace
        .commands
        .iter()
        .zip(&run.op.command_epochs)
        .map(|(c, e)| Issued {
            epoch: *e,
            index: c.k,
            issue_ns: c.issue_ns,
        })
        .collect();
    let announcements: Vec<(u64, i64)> = run
        .rec
        .feedback
        .iter()
        .filter(|f| f.resync)
        .map(|f| (f.epoch, f.publish_ns))
        .collect();
    let issued = issued_list.len() as u64;
    let delivered = run.rec.delivered.len() as u64;
    let executed = run.rec.executed.len() as u64;
    let (cmd_stale, cmd_lost) = missing_commands(&issued_list, &run.rec.delivered, &announcements);
    let cmd_other =
        gw_counter("rx_dropped") + lr.lost_beyond_emulator().unsigned_abs() + run.rec.missed[1];
    let cmd_beyond = lost_beyond(cmd_lost, lr.emulator_drops(), cmd_other);
    let mut msgs = Table::named(
        "messages: feedback (robot → operator) and commands (operator → robot)",
        "message",
        &[
            "sent",
            "received",
            "refused as stale epoch",
            "lost",
            "emulator drops (all datagrams, this direction)",
            "lost beyond emulator",
            "executed",
        ],
    );
    msgs.push_named(
        "feedback",
        vec![
            fb_sent as f64,
            fb_received as f64,
            0.0,
            fb_lost as f64,
            rl.emulator_drops() as f64,
            fb_beyond as f64,
            f64::NAN,
        ],
    );
    msgs.push_named(
        "commands",
        vec![
            issued as f64,
            delivered as f64,
            cmd_stale as f64,
            cmd_lost as f64,
            lr.emulator_drops() as f64,
            cmd_beyond as f64,
            executed as f64,
        ],
    );
    report.tables.push(msgs);
    report.goals.push(Goal::at_most(
        "feedback lost beyond the emulator's drops = 0",
        "feedback",
        fb_beyond as f64,
        0.0,
        "messages",
        format!(
            "{fb_sent} sent, {fb_received} received, {fb_lost} lost; the emulator dropped {} \
             robot → operator datagrams; other losses {fb_other}",
            rl.emulator_drops()
        ),
    ));
    report.goals.push(Goal::at_most(
        "commands lost beyond the emulator's drops = 0",
        "commands",
        cmd_beyond as f64,
        0.0,
        "messages",
        format!(
            "{issued} issued, {delivered} delivered, {executed} executed, {cmd_stale} refused \
             as stale epoch, {cmd_lost} lost; the emulator dropped {} operator → robot \
             datagrams; other losses {cmd_other}",
            lr.emulator_drops()
        ),
    ));

    // Overruns and restarts.
    let restarts: u64 = services_of(last)
        .iter()
        .map(|s| u64::from(s.restarts))
        .sum();
    match control_loop(last) {
        Some((ticks, overruns)) => {
            report.goals.push(Goal::at_most(
                "control overruns = 0",
                "control",
                overruns as f64,
                0.0,
                "ticks",
                format!(
                    "{overruns} overruns in {ticks} ticks; the bare sleeper on the same CPU: {} \
                     in {}",
                    run.sleeper.overruns, run.sleeper.ticks
                ),
            ));
        }
        None => report.goals.push(Goal::skipped(
            "control overruns = 0",
            "control",
            "the last yonder stats had no control loop".into(),
        )),
    }
    report
        .goals
        .push(if services_of(last).len() == SERVICES.len() {
            Goal::at_most(
                "service restarts = 0",
                "stack",
                restarts as f64,
                0.0,
                "restarts",
                format!("{restarts} restarts counted by the launcher"),
            )
        } else {
            Goal::skipped(
                "service restarts = 0",
                "stack",
                format!(
                    "the last yonder stats reported {} of {} services",
                    services_of(last).len(),
                    SERVICES.len()
                ),
            )
        });

    // Steal time: a descheduled vCPU stops even a SCHED_FIFO thread.
    let ticks_per_s = {
        // SAFETY: sysconf only reads a system constant.
        let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
        if t > 0 { t as f64 } else { 100.0 }
    };
    let steal = steal_rows(&run.samples, ticks_per_s);
    if !steal.is_empty() {
        let mut t = Table::named(
            "CPU steal time (the hypervisor ran something else while the vCPU wanted to run)",
            "CPU",
            &[
                "steal s",
                "% of the run",
                "largest % in one sample interval",
            ],
        );
        for r in &steal {
            t.push_named(
                format!(
                    "{}{}",
                    r.cpu,
                    if r.cpu == args.cpus[0] {
                        " (control)"
                    } else {
                        ""
                    }
                ),
                vec![
                    round2(r.steal_s),
                    round2(r.share_pct),
                    round2(r.max_interval_pct),
                ],
            );
        }
        report.tables.push(t);
    }

    // Control-loop timing over the whole run.
    let lateness_case = "control wake-up lateness, whole run";
    let compute_case = "control compute per tick, whole run";
    let sleeper_case = "bare 50 ms sleeper on the control CPU (baseline)";
    let mut loop_series = Vec::new();
    if let Some(h) = &run.lateness {
        report.cases.push(
            Case::from_histogram(lateness_case, "wake-up lateness", "µs", h, 1000.0)
                .against(sleeper_case),
        );
        loop_series.push((lateness_case, "control wake-up lateness"));
    } else {
        report
            .notes
            .push("the control service wrote no lateness histogram".into());
    }
    if let Some(h) = &run.compute {
        report.cases.push(Case::from_histogram(
            compute_case,
            "compute per tick",
            "µs",
            h,
            1000.0,
        ));
        loop_series.push((compute_case, "compute per tick"));
    }
    report.cases.push(Case::from_histogram(
        sleeper_case,
        "bare sleeper",
        "µs",
        &run.sleeper.lateness,
        1000.0,
    ));
    loop_series.push((sleeper_case, "bare sleeper (baseline)"));
    report.link_baselines();
    let rule = format!(
        "control lateness p99.9 ≤ the bare sleeper's + {GOAL_LATENESS_MARGIN_US} µs (whole run)"
    );
    report.goals.push(
        match (report.case(lateness_case), report.case(sleeper_case)) {
            (Some(c), Some(b)) if c.samples > 0 && b.samples > 0 => Goal::at_most(
                &rule,
                lateness_case,
                c.p999,
                b.p999 + GOAL_LATENESS_MARGIN_US,
                "µs",
                format!(
                    "control p99.9 {} µs over {} ticks, sleeper p99.9 {} µs over {} ticks \
                     ({} overruns)",
                    num(c.p999),
                    c.samples,
                    num(b.p999),
                    b.samples,
                    run.sleeper.overruns
                ),
            ),
            _ => Goal::skipped(&rule, lateness_case, "a histogram is missing".into()),
        },
    );
    let rule = format!("compute per tick p99 < {GOAL_COMPUTE_P99_US} µs (whole run)");
    report.goals.push(match report.case(compute_case) {
        Some(c) if c.samples > 0 => Goal::at_most(
            &rule,
            compute_case,
            c.p99,
            GOAL_COMPUTE_P99_US,
            "µs",
            format!(
                "p99 {} µs, p99.9 {} µs, max {} µs over {} ticks",
                num(c.p99),
                num(c.p999),
                num(c.max),
                c.samples
            ),
        ),
        _ => Goal::skipped(&rule, compute_case, "no compute histogram".into()),
    });
    let s = |case: &str, label: &str| Series {
        case: case.to_string(),
        label: label.to_string(),
        dashed: false,
    };
    if !loop_series.is_empty() {
        report.plots.push(PlotSpec {
            file: "soak-loop.svg".into(),
            title: "control loop over the whole soak run".into(),
            y_label: "time (µs)".into(),
            series: loop_series.iter().map(|(c, l)| s(c, l)).collect(),
        });
    }

    // Clock sync.
    let rtt_case = "clock-sync round trip, operator";
    if !run.op.clock_rtt.is_empty() {
        report.cases.push(Case::from_histogram(
            rtt_case,
            "clock-sync round trip",
            "ms",
            &run.op.clock_rtt,
            1e6,
        ));
        report.plots.push(PlotSpec {
            file: "soak-rtt.svg".into(),
            title: "clock-sync round trip through the link emulator".into(),
            y_label: "round trip (ms)".into(),
            series: vec![s(rtt_case, "operator's pings")],
        });
    }
    let link = &last["link"];
    report.notes.push(format!(
        "clock sync at the end: operator best round trip of its window {}, offset {}; the \
         gateway's {} (its link/state rtt_ns_last)",
        run.op
            .clock_rtt_best_ns
            .map_or("-".into(), |r| format!("{} ms", num(r as f64 / 1e6))),
        run.op
            .clock_offset_ns
            .map_or("-".into(), |o| format!("{o} ns")),
        link["rtt_ns_last"]
            .as_u64()
            .map_or("-".into(), |r| format!("{} ms", num(r as f64 / 1e6))),
    ));

    // What the numbers mean, and what else happened.
    let m = &run.op.metrics;
    let mut reasons: Vec<(String, usize)> = Vec::new();
    for n in &run.op.notices {
        let r = format!("{:?}", n.reason);
        match reasons.iter_mut().find(|(k, _)| *k == r) {
            Some((_, c)) => *c += 1,
            None => reasons.push((r, 1)),
        }
    }
    report.notes.push(format!(
        "operator: ran {:.0} s, {} commands issued, {} operator stops reached the gateway, {} \
         commands executed by its own count (feedback), {} resyncs, {} notices{}; path error \
         rms {} cm, max {} cm",
        run.operator_s,
        m.commands_issued,
        run.rec.stops,
        m.commands_executed,
        m.resyncs,
        run.op.notices.len(),
        if reasons.is_empty() {
            String::new()
        } else {
            format!(
                " ({})",
                reasons
                    .iter()
                    .map(|(r, c)| format!("{r} {c}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        m.path_error_rms_cm.map_or("-".into(), num),
        m.path_error_max_cm.map_or("-".into(), num)
    ));
    report.notes.push(format!(
        "accounting: feedback sent = remote/feedback samples without the resync flag published \
         before the end-of-run cut (resync announcements are resent by the gateway on demand, so \
         they are not counted; {fb_late} regular ones were published after the cut and are left \
         out); received = feedback the operator recorded. Commands: issued by the operator, \
         delivered = distinct (epoch, index) the gateway published on operator/command, refused \
         as stale epoch = not delivered and issued after the robot had announced a newer epoch \
         (the gateway drops those by design: the first command, before the operator learns the \
         robot's epoch, and the ones on the way while a resync reaches the operator), lost = \
         the other undelivered ones, executed = distinct (epoch, index) the control loop started \
         (robot/wheel_cmd). {} delivered commands were not executed: a lost command makes the \
         robot restart its path at its posture in a new epoch, refusing the command that showed \
         the gap and those of the old epoch already past the gateway.",
        delivered.saturating_sub(executed)
    ));
    report.notes.push(
        "lost beyond emulator: datagrams the emulator forwarded minus the datagrams the other \
         side read (accepted or refused), so 0 means every datagram that went missing was one \
         the emulator dropped; for a message kind, the lost messages that cannot be put down \
         to the emulator's drops of that direction (0 when nothing else lost or refused a \
         datagram; otherwise at most that many)"
            .into(),
    );
    report.notes.push(format!(
        "end-of-run cut: robot → operator cut at {} s of emulator time ({} s after the issue \
         window), the operator read {READ_AFTER_CUT_S} s longer",
        num(args.seconds + args.settle_s),
        num(args.settle_s)
    ));
    for (name, d) in [
        ("operator → robot", &run.netem.local_to_remote),
        ("robot → operator", &run.netem.remote_to_local),
    ] {
        report.notes.push(format!(
            "emulator {name}: largest model delay {} ms, held back in order {}, most queued {}, \
             its own lateness p50 {} µs p99 {} µs max {} µs",
            num(d.max_model_delay_ms),
            d.held,
            d.max_queue_depth,
            num(d.lateness_us_p50),
            num(d.lateness_us_p99),
            num(d.lateness_us_max)
        ));
    }
    report.notes.push(format!(
        "recorder: {} wheel commands, {} operator/command samples; its own subscribers missed \
         {} feedback, {} command and {} wheel samples",
        run.rec.wheel_samples,
        run.rec.command_samples,
        run.rec.missed[0],
        run.rec.missed[1],
        run.rec.missed[2]
    ));
    report.notes.push(format!(
        "control loop as applied: {}; the baseline sleeper: {} ({} ticks, {} overruns)",
        run.control_rt.as_deref().unwrap_or("not reported"),
        run.sleeper.rt,
        run.sleeper.ticks,
        run.sleeper.overruns
    ));
    report.notes.push(format!(
        "memory: services' rss_kb from yonder stats, {LAUNCHER} and {BENCH} from /proc; \
         {BENCH} holds the operator's run record and the recorder's sets, which grow with the \
         run by design, so it has no goal"
    ));
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        report
            .notes
            .push(format!("load average at the end: {}", l.trim()));
    }
    if !run.sample_errors.is_empty() {
        report.notes.push(format!(
            "{} stats samples failed: {}",
            run.sample_errors.len(),
            run.sample_errors.join("; ")
        ));
    }
    for w in &run.log_warnings {
        report.notes.push(format!("stack log: {w}"));
    }
}

/// `report.md` of a soak run: the machine, the goals and the report's section.
pub fn markdown(report: &Report, machine: &crate::run_all::MachineInfo) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Yonder soak\n\nRun `bench/soak --out DIR`: {:.0} s in all. Absolute numbers are \
         this machine's.\n\n## Machine\n\n| | |\n|---|---|",
        report.elapsed_s
    );
    for (k, v) in &machine.rows {
        let _ = writeln!(s, "| {k} | {} |", v.replace('|', "\\|"));
    }
    let met = report.goals.iter().filter(|g| g.met == Some(true)).count();
    let not_met = report.goals.iter().filter(|g| g.met == Some(false)).count();
    let _ = writeln!(
        s,
        "\n## Goals\n\n{met} met, {not_met} not met, {} not evaluated.\n\n{}",
        report.goals.len() - met - not_met,
        crate::report::goals_table(&report.goals)
    );
    let _ = writeln!(s, "{}", report.markdown(false));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct P {
        #[command(flatten)]
        a: SoakArgs,
    }

    fn proc(name: &str, pid: u32, rss_kib: u64) -> ProcSample {
        ProcSample {
            name: name.into(),
            pid,
            rss_kib,
            restarts: 0,
        }
    }

    fn sample(t_s: f64, processes: Vec<ProcSample>) -> Sample {
        Sample {
            t_s,
            processes,
            steal_ticks: Vec::new(),
            stats: Value::Null,
        }
    }

    #[test]
    fn defaults_are_ten_minutes_after_a_30_s_warm_up_sampled_every_10_s() {
        let a = P::parse_from(["x"]).a;
        assert_eq!(
            (a.seconds, a.warmup_s(), a.sample_s, a.settle_s),
            (600.0, 30.0, 10.0, 5.0)
        );
        assert_eq!(a.cpus, vec![1, 0]);
        assert_eq!(a.policy, PolicyArg::Fifo);
        a.validate().unwrap();
        // A short run warms up for a quarter of it.
        assert_eq!(P::parse_from(["x", "--seconds", "20"]).a.warmup_s(), 5.0);
        P::parse_from(["x", "--seconds", "20"])
            .a
            .validate()
            .unwrap();
        let bad = P::parse_from([
            "x",
            "--seconds",
            "20",
            "--warmup-s",
            "30",
            "--sample-s",
            "0.5",
        ])
        .a;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("--warmup-s 30"), "{e}");
        assert!(e.contains("--sample-s 0.5"), "{e}");
        assert!(!e.contains("--seconds 20: must"), "{e}");
        assert_eq!(e.lines().count(), 2, "{e}");
    }

    #[test]
    fn stats_json_gives_name_pid_rss_and_restarts_and_proc_status_gives_vm_rss() {
        let stats = serde_json::json!({
            "services": [
                {"name": "control", "pid": 42, "rss_kb": 5120, "restarts": 1, "state": "running"},
                {"name": "gateway", "pid": 43, "rss_kb": 3072, "restarts": 0},
                {"name": "broken"}
            ],
            "topics": [
                {"name": "remote/feedback", "service": "gateway", "role": "subscriber", "lost": 3},
                {"name": "remote/feedback", "service": "supervisor-feed", "role": "publisher", "lost": 9}
            ],
            "loops": [{"name": "control", "service": "control", "ticks": 12000, "overruns": 2}]
        });
        assert_eq!(
            services_of(&stats),
            vec![
                ProcSample {
                    restarts: 1,
                    ..proc("control", 42, 5120)
                },
                proc("gateway", 43, 3072)
            ]
        );
        assert_eq!(topic_lost(&stats, "remote/feedback", "gateway"), 3);
        assert_eq!(topic_lost(&stats, "remote/feedback", "control"), 0);
        assert_eq!(control_loop(&stats), Some((12000, 2)));
        assert_eq!(services_of(&Value::Null), vec![]);
        let status = "Name:\tyonder\nVmPeak:\t  9000 kB\nVmRSS:\t    4321 kB\nThreads:\t1\n";
        assert_eq!(vm_rss_kib(status), Some(4321));
        assert_eq!(vm_rss_kib("Name: x\n"), None);
        assert!(rss_of_pid("self").is_some_and(|k| k > 0));
    }

    #[test]
    fn memory_rows_start_after_the_warm_up_and_find_growth_trend_and_restarts() {
        let samples = vec![
            // Warm-up: not counted.
            sample(0.0, vec![proc("a", 1, 100), proc("b", 2, 500)]),
            sample(30.0, vec![proc("a", 1, 1000), proc("b", 2, 500)]),
            sample(90.0, vec![proc("a", 1, 1300), proc("b", 3, 400)]),
            sample(150.0, vec![proc("a", 1, 1200), proc("b", 3, 400)]),
        ];
        let rows = memory_rows(&samples, 30.0);
        assert_eq!(rows.len(), 2);
        let a = &rows[0];
        assert_eq!(a.name, "a");
        assert_eq!(
            (a.start_kib, a.end_kib, a.max_kib, a.max_growth_kib),
            (1000, 1200, 1300, 300)
        );
        assert_eq!((a.samples, a.pids), (3, 1));
        // Points (0.5, 1000), (1.5, 1300), (2.5, 1200) min: slope 100 KiB/min.
        assert!(
            (a.trend_kib_per_min - 100.0).abs() < 1e-9,
            "{}",
            a.trend_kib_per_min
        );
        let b = &rows[1];
        // Shrinking is no growth; a new pid is a restart.
        assert_eq!((b.max_growth_kib, b.pids), (0, 2));
        assert!(b.trend_kib_per_min < 0.0);
        // A process that appears only in the warm-up has no row.
        let only_early = vec![sample(0.0, vec![proc("c", 9, 1)]), sample(40.0, vec![])];
        assert!(memory_rows(&only_early, 30.0).is_empty());
    }

    #[test]
    fn rounding_never_shows_a_negative_zero() {
        assert_eq!(round1(-0.04).to_string(), "0");
        assert_eq!(round1(-0.06), -0.1);
        assert_eq!(round2(1.234), 1.23);
        assert_eq!(crate::report::cell(round1(-0.001)), "0");
    }

    #[test]
    fn slope_is_least_squares_and_zero_without_spread() {
        assert_eq!(slope(&[]), 0.0);
        assert_eq!(slope(&[(1.0, 5.0)]), 0.0);
        assert_eq!(slope(&[(1.0, 5.0), (1.0, 7.0)]), 0.0);
        assert!((slope(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]) - 2.0).abs() < 1e-12);
        assert!(slope(&[(0.0, 4.0), (1.0, 4.0), (2.0, 4.0)]).abs() < 1e-12);
    }

    #[test]
    fn datagram_balance_closes_when_every_forwarded_datagram_was_read() {
        let d = DirectionStats {
            received: 1000,
            forwarded: 970,
            lost: 10,
            outage: 15,
            queue_full: 1,
            oversize: 1,
            send_errors: 1,
            undelivered_at_exit: 2,
            ..DirectionStats::default()
        };
        let b = DatagramBalance::of(&d, 970);
        assert!(b.emulator_counts_close());
        assert_eq!(b.emulator_drops(), 15);
        assert_eq!(b.cut, 15);
        assert_eq!(b.lost_beyond_emulator(), 0);
        assert_eq!(b.row(), vec![1000.0, 10.0, 5.0, 15.0, 970.0, 970.0, 0.0]);
        assert_eq!(b.row().len(), DatagramBalance::COLUMNS.len());
        // Two never read; one read too many is a counting error, shown negative.
        assert_eq!(DatagramBalance::of(&d, 968).lost_beyond_emulator(), 2);
        assert_eq!(DatagramBalance::of(&d, 971).lost_beyond_emulator(), -1);
        let odd = DirectionStats {
            received: 1001,
            ..d
        };
        assert!(!DatagramBalance::of(&odd, 970).emulator_counts_close());
    }

    #[test]
    fn lost_beyond_counts_what_the_emulator_cannot_explain() {
        // Nothing lost elsewhere: every lost message is one of the emulator's drops.
        assert_eq!(lost_beyond(5, 12, 0), 0);
        assert_eq!(lost_beyond(0, 12, 3), 0);
        // More lost than the emulator dropped.
        assert_eq!(lost_beyond(14, 12, 0), 2);
        // Losses elsewhere: at most that many are unexplained.
        assert_eq!(lost_beyond(5, 12, 2), 2);
        assert_eq!(lost_beyond(5, 12, 9), 5);
    }

    #[test]
    fn feedback_sent_counts_regular_samples_before_the_cut() {
        let fb = |index: u32, resync: bool, publish_ns: i64| FeedbackObs {
            epoch: 1,
            index,
            resync,
            publish_ns,
        };
        let list = [
            fb(0, true, 10),
            fb(0, false, 20),
            fb(1, false, 30),
            fb(1, true, 40),
            fb(2, false, 100),
            fb(3, false, 200),
        ];
        assert_eq!(feedback_sent(&list, 100), (2, 2));
        assert_eq!(feedback_sent(&[], 100), (0, 0));
    }

    #[test]
    fn steal_is_read_per_cpu_and_summed_over_the_samples() {
        let stat = "cpu  10 0 5 100 0 0 0 30 0 0\ncpu0 5 0 2 50 0 0 0 10 0 0\n\
                    cpu1 5 0 3 50 0 0 0 20 0 0\nintr 12345\nctxt 99\n";
        assert_eq!(steal_per_cpu(stat), vec![10, 20]);
        assert_eq!(steal_per_cpu("cpu3 1 2 3 4 5 6 7 8\n"), vec![0, 0, 0, 8]);
        let at = |t_s: f64, steal: Vec<u64>| Sample {
            steal_ticks: steal,
            ..sample(t_s, vec![])
        };
        // 100 ticks/s: CPU 1 loses 1 s in the first 10 s and 0.5 s in the next 10.
        let samples = [
            at(0.0, vec![0, 0]),
            at(10.0, vec![0, 100]),
            at(20.0, vec![10, 150]),
        ];
        let rows = steal_rows(&samples, 100.0);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].cpu, 1);
        assert!((rows[1].steal_s - 1.5).abs() < 1e-9);
        assert!((rows[1].share_pct - 7.5).abs() < 1e-9);
        assert!((rows[1].max_interval_pct - 10.0).abs() < 1e-9);
        assert!((rows[0].steal_s - 0.1).abs() < 1e-9);
        assert!(steal_rows(&[], 100.0).is_empty());
    }

    #[test]
    fn missing_commands_issued_after_a_newer_epoch_are_refused_not_lost() {
        let c = |epoch: u64, index: u32, issue_ns: i64| Issued {
            epoch,
            index,
            issue_ns,
        };
        // The robot announced epoch 7 at 5 and epoch 8 at 100.
        let announcements = [(7, 5), (8, 100)];
        let issued = [
            c(0, 0, 10),  // before the operator knew epoch 7: refused
            c(7, 1, 20),  // delivered
            c(7, 2, 60),  // lost on the link
            c(7, 3, 110), // issued after epoch 8 was announced: refused
            c(8, 4, 150), // delivered
            c(8, 5, 190), // lost
        ];
        let delivered: HashSet<(u64, u32)> = [(7, 1), (8, 4)].into_iter().collect();
        assert_eq!(
            missing_commands(&issued, &delivered, &announcements),
            (2, 2)
        );
        assert_eq!(missing_commands(&issued, &delivered, &[]), (0, 4));
        let all: HashSet<(u64, u32)> = issued.iter().map(|c| (c.epoch, c.index)).collect();
        assert_eq!(missing_commands(&issued, &all, &announcements), (0, 0));
    }

    #[test]
    fn started_commands_are_distinct_epoch_index_pairs() {
        let mut set = HashSet::new();
        started_commands(4, 2, 1, &mut set);
        started_commands(5, 1, 1, &mut set);
        started_commands(0, 0, 1, &mut set);
        started_commands(u32::MAX, 2, 2, &mut set);
        let mut v: Vec<_> = set.into_iter().collect();
        v.sort_unstable();
        assert_eq!(v, vec![(1, 4), (1, 5), (2, 0), (2, u32::MAX)]);
    }

    #[test]
    fn soak_scenario_configures_a_valid_stack_operator_and_link() {
        let path = repo_path("scenarios/soak.toml");
        let sc = services::scenario_io::load_scenario(&path).unwrap();
        let f = &sc.file;
        // A waypoint operator with far more laps than ten minutes hold, 1 % loss both ways.
        assert!(matches!(
            f.operator,
            teleop::scenario::OperatorSpec::Waypoint { ref params, .. } if params.laps >= 20
        ));
        assert_eq!(f.link.local_to_remote.loss, 0.01);
        assert_eq!(f.link.remote_to_local.loss, 0.01);
        let text = describe_link(&f.link.remote_to_local);
        assert!(text.starts_with("SameDomain profile"), "{text}");
        assert!(
            text.contains("1.0 % loss") && text.contains("\"loss\":0.01"),
            "{text}"
        );
        let dir =
            std::env::temp_dir().join(format!("yonder-bench-soak-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let plant = PlantSpec {
            map: repo_path("maps/thesis-sim.toml"),
            start_x_cm: f.start.x_cm,
            start_y_cm: f.start.y_cm,
            start_theta_deg: f.start.theta_deg,
        };
        let placement = Placement {
            policy: PolicyArg::Fifo,
            priority: 80,
            control_cpu: 1,
            other_cpu: 0,
        };
        let spec = StackSpec {
            tag: "t".into(),
            services: SERVICES.map(String::from).to_vec(),
            architecture: "final".into(),
            health_period_ms: 1000,
            keys: false,
            sections: stack_sections_for(&placement, &plant, 7788),
        };
        let bus = services::bus::BusConfig {
            root_path: dir.join("iox"),
            prefix: "ybt".into(),
        };
        let keys = services::keygen::LocalKeys::create(&dir).unwrap();
        let text =
            crate::stack::with_operator(&crate::stack::config_text(&spec, &dir, &bus), &keys);
        let cfg = rt_config::StackConfig::parse(&dir.join("stack.toml"), &text)
            .unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(cfg.control().rt.cpu_affinity, vec![1]);
        assert_eq!(cfg.gateway().listen, "127.0.0.1:7788");
        let op = operator_text(
            "127.0.0.1:7790".parse().unwrap(),
            &path,
            Architecture::Final,
            600.0,
            8.0,
            &keys.robot_public,
        );
        let op_path = dir.join("operator.toml");
        std::fs::write(&op_path, &op).unwrap();
        let o = OperatorConfig::load(&op_path).unwrap_or_else(|e| panic!("{e:#}\n{op}"));
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(o.gateway.port(), 7790);
        assert_eq!(o.section.duration_s, Some(600.0));
        assert_eq!(o.section.drain_s, 8.0);
        assert!(!o.section.status);
    }
}
