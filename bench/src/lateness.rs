//! `yonder-bench loop`: wake-up lateness of the control loop against cyclictest, in the same
//! run, at the same period, policy, priority, CPU and power-management setting, idle and under
//! one busy-looping hog per CPU.
//!
//! The measured loop is the production machinery: a `services::bus::Bus` with the control
//! service's topics, `PeriodicTimer` on absolute deadlines, a real `ControlCore::tick` of the
//! final architecture on live inputs, the wheel-command publish, `LoopStats` and the 1 Hz
//! `HealthReporter`, in the order `services::run::control::run` runs them; so the compute
//! time per tick is measured too. A plant stand-in answers each tick with a new pose, ranges
//! and every 0.4 s a new command, after the measured compute time (in production it is
//! another process).

use crate::cyclictest::{self, Outcome};
use crate::hog::{Hogs, online_cpus};
use crate::ipc::PolicyArg;
use crate::report::{Case, Goal, PlotSpec, Report, Series, num};
use anyhow::{Context, anyhow};
use hdrhistogram::Histogram;
use ipc_types::*;
use rt_config::{RtSettings, SchedPolicy};
use services::bus::{Bus, BusConfig, Pub};
use services::clock::{PeriodicTimer, monotonic_ns};
use services::health::{HealthConfig, HealthReporter, LoopStats, new_histogram};
use services::run::control::ControlCore;
use std::time::Instant;
use teleop::remote::RemoteParams;
use teleop::sim::Architecture;
use teleop::{Pose, Twist};

/// The goal: loop lateness p99.9 at most cyclictest's p99.9 plus this, µs.
pub const GOAL_LATENESS_MARGIN_US: f64 = 50.0;
/// The goal: compute time per tick p99 below this, µs.
pub const GOAL_COMPUTE_P99_US: f64 = 50.0;
/// Ticks run before recording (first-touch page faults, iceoryx2 connections); cyclictest
/// has no such option, so its first ticks count.
pub const WARMUP_TICKS: u64 = 3;
/// The Command Filter's period T the stand-in plant sends commands at, s (Table 4.4).
const COMMAND_PERIOD_S: f64 = 0.4;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Load {
    /// Nothing else runs (besides whatever else this machine runs).
    Idle,
    /// One busy-looping SCHED_OTHER process per CPU.
    Hog,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Dma {
    /// `/dev/cpu_dma_latency` held at 0 µs (no deep idle states).
    Held,
    /// Not held by the benchmark.
    Off,
}

/// One measured configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    pub period_ms: u64,
    pub policy: SchedPolicy,
    pub load: Load,
    pub dma: Dma,
    /// Wall time of each of the two runs (cyclictest, Yonder), s.
    pub seconds: f64,
}

impl LoopConfig {
    pub fn name(&self) -> String {
        format!(
            "{}ms {} {} {}",
            self.period_ms,
            self.policy,
            match self.load {
                Load::Idle => "idle",
                Load::Hog => "hog",
            },
            match self.dma {
                Dma::Held => "dma0",
                Dma::Off => "dma-off",
            }
        )
    }

    pub fn period_ns(&self) -> i64 {
        i64::try_from(self.period_ms).unwrap_or(i64::MAX / 2_000_000) * 1_000_000
    }

    /// Ticks per run: `seconds / period`, at least 10.
    pub fn ticks(&self) -> u64 {
        ((self.seconds * 1000.0 / self.period_ms as f64) as u64).max(10)
    }
}

#[derive(Debug, clap::Args)]
pub struct LoopArgs {
    /// Loop periods, ms.
    #[arg(long, value_delimiter = ',', default_values = ["50", "1"])]
    pub period_ms: Vec<u64>,
    /// Scheduling policies.
    #[arg(long, value_delimiter = ',', default_values = ["other", "fifo"])]
    pub policies: Vec<PolicyArg>,
    /// CPU load.
    #[arg(long, value_delimiter = ',', default_values = ["idle", "hog"])]
    pub loads: Vec<Load>,
    /// `/dev/cpu_dma_latency` at 0 or not.
    #[arg(long, value_delimiter = ',', default_values = ["held", "off"])]
    pub dma: Vec<Dma>,
    /// Seconds per run (each configuration runs cyclictest, then the loop); default 10, or 3
    /// with --quick.
    #[arg(long)]
    pub seconds: Option<f64>,
    #[arg(long)]
    pub quick: bool,
    /// Each configuration alternates cyclictest and the loop in this many rounds (merged), so
    /// a drift in background load hits both alike.
    #[arg(long, default_value_t = 4)]
    pub rounds: u64,
    /// Real-time priority (fifo/rr), the control service's default.
    #[arg(long, default_value_t = 80)]
    pub priority: u8,
    /// The CPU both loops run on (the control service's).
    #[arg(long, default_value_t = 1)]
    pub cpu: usize,
    /// The cyclictest executable.
    #[arg(long, default_value = "cyclictest")]
    pub cyclictest: String,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl LoopArgs {
    /// The cartesian product of the flags.
    pub fn configs(&self) -> Vec<LoopConfig> {
        let seconds = self.seconds.unwrap_or(if self.quick { 3.0 } else { 10.0 });
        let mut v = Vec::new();
        for &period_ms in &self.period_ms {
            for &policy in &self.policies {
                for &load in &self.loads {
                    for &dma in &self.dma {
                        v.push(LoopConfig {
                            period_ms,
                            policy: policy.into(),
                            load,
                            dma,
                            seconds,
                        });
                    }
                }
            }
        }
        v
    }
}

/// What the loop measured, ns.
#[derive(Debug)]
pub struct LoopOutput {
    pub lateness: Histogram<u64>,
    pub compute: Histogram<u64>,
    pub overruns: u64,
    pub publish_errors: u64,
    pub rt: String,
}

/// Stands in for plant-sim and the Command Filter: integrates the wheel command into the next
/// pose, reports free space on all sensors, and sends a new command every 0.4 s.
struct Plant {
    pose: Pose,
    frame: u64,
    last_ns: i64,
    next_command_ns: i64,
    index: u32,
    pose_pub: Pub<VisionPoseV1>,
    ranges_pub: Pub<RobotRangesV1>,
    command_pub: Pub<FilterCommandV2>,
}

impl Plant {
    fn answer(&mut self, cmd: &WheelCmdV2, now_ns: i64) -> Result<(), services::PublishError> {
        let dt_s = (now_ns - self.last_ns).max(0) as f64 * 1e-9;
        self.last_ns = now_ns;
        self.pose = self
            .pose
            .advance(Twist::new(cmd.v_cm_s, cmd.omega_rad_s), dt_s);
        self.frame += 1;
        let pose = VisionPoseV1 {
            x_cm: self.pose.x,
            y_cm: self.pose.y,
            theta_rad: self.pose.theta,
            frame: self.frame,
            capture_ns: stamp_u64(now_ns),
            quality: 100,
            ..VisionPoseV1::default()
        };
        self.pose_pub.publish(pose, now_ns)?;
        let ranges = RobotRangesV1 {
            ranges_cm: [100.0; RANGE_SENSORS],
            ..RobotRangesV1::default()
        };
        self.ranges_pub.publish(ranges, now_ns)?;
        if now_ns >= self.next_command_ns {
            self.next_command_ns = now_ns + (COMMAND_PERIOD_S * 1e9) as i64;
            // Straight, left, straight, right: the path generator and follower both work.
            let omega = [0.0, 0.5, 0.0, -0.5][self.index as usize % 4];
            let c = FilterCommandV2 {
                emit_ns: stamp_u64(now_ns),
                issue_ns: now_ns,
                v_cm_s: 20.0,
                omega_rad_s: omega,
                index: self.index,
                epoch: cmd.epoch,
                kind: CommandKind::Command as u8,
                ..FilterCommandV2::default()
            };
            self.index += 1;
            self.command_pub.publish(c, now_ns)?;
        }
        Ok(())
    }
}

/// Runs the control loop for `WARMUP_TICKS + ticks` periods on the calling thread, after
/// applying `rt` to it.
pub fn control_loop(period_ns: i64, ticks: u64, rt: &RtSettings) -> anyhow::Result<LoopOutput> {
    let report = rt_config::apply(rt).context("loop: real-time settings")?;
    let domain = BusConfig::isolated("bloop");
    let result = control_loop_on(&domain, period_ns, ticks, report.to_string());
    drop(report);
    let _ = domain.remove_domain();
    result
}

fn control_loop_on(
    domain: &BusConfig,
    period_ns: i64,
    ticks: u64,
    rt: String,
) -> anyhow::Result<LoopOutput> {
    let bus = Bus::open("control", domain)?;
    let start = Pose::default();
    let mut plant = Plant {
        pose: start,
        frame: 0,
        last_ns: monotonic_ns(),
        next_command_ns: 0,
        index: 0,
        pose_pub: bus.publisher_on(VISION_POSE_TOPIC)?,
        ranges_pub: bus.publisher_on(ROBOT_RANGES_TOPIC)?,
        command_pub: bus.publisher_on(FILTER_COMMAND_TOPIC)?,
    };
    // The loop's side, as `services::run::control::run` builds it.
    let params = RemoteParams {
        command_period_s: COMMAND_PERIOD_S,
        ..RemoteParams::thesis(Architecture::Final)
    };
    let mut core = ControlCore::new(&params, start)?;
    let mut commands = bus.subscriber_on(FILTER_COMMAND_TOPIC)?;
    let mut poses = bus.subscriber_on(VISION_POSE_TOPIC)?;
    let mut ranges = bus.subscriber_on(ROBOT_RANGES_TOPIC)?;
    let mut wheel = bus.publisher_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut warm = LoopStats::new("control-warmup");
    let mut stats = LoopStats::new("control");
    let mut health = HealthReporter::new(&bus, HealthConfig::default(), monotonic_ns())?;
    let mut publish_errors = 0u64;
    plant.answer(&WheelCmdV2::default(), monotonic_ns())?;
    let mut timer = PeriodicTimer::new(period_ns, monotonic_ns() + period_ns);
    for k in 0..WARMUP_TICKS + ticks {
        let tick = timer.wait();
        let now = tick.woke_ns;
        commands.drain(now, |c| core.on_filter_command(c));
        if let Some(p) = poses.latest(now) {
            core.on_pose(&p);
        }
        if let Some(r) = ranges.latest(now) {
            core.on_ranges(&r);
        }
        let cmd = core.tick(now);
        if wheel.publish(cmd, now).is_err() {
            health.count_error();
            publish_errors += 1;
        }
        let s = if k < WARMUP_TICKS {
            &mut warm
        } else {
            &mut stats
        };
        s.record(&tick, monotonic_ns() - now);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut *s],
            &mut [&mut commands, &mut poses, &mut ranges, &mut wheel],
        );
        if plant.answer(&cmd, monotonic_ns()).is_err() {
            publish_errors += 1;
        }
    }
    // Folds the last interval into the totals.
    stats.snapshot();
    Ok(LoopOutput {
        lateness: stats.lateness().total().clone(),
        compute: stats.compute().total().clone(),
        overruns: stats.overruns(),
        publish_errors,
        rt,
    })
}

/// Adds `from` into `into` (both have the project's bounds, so this never resizes).
fn merge(into: &mut Histogram<u64>, from: &Histogram<u64>) {
    let added = into.add(from);
    debug_assert!(added.is_ok());
}

/// Measures the configurations in order and builds the report.
pub fn run_configs(
    configs: &[LoopConfig],
    rounds: u64,
    priority: u8,
    cpu: usize,
    cyclictest_program: &str,
) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    let mut report = Report::new(
        "loop",
        "Control-loop wake-up lateness (PeriodicTimer + ControlCore::tick + LoopStats) against cyclictest, same period/policy/priority/CPU",
    );
    report.setting("cpu", cpu);
    report.setting("rounds (cyclictest, then Yonder, alternately)", rounds);
    report.setting("priority (fifo)", priority);
    report.setting("memory", "locked (both)");
    report.setting("warm-up ticks per round (Yonder only)", WARMUP_TICKS);
    let ct_version = cyclictest::version(cyclictest_program);
    match &ct_version {
        Some(v) => report.setting("cyclictest", v),
        None => report.notes.push(format!(
            "cyclictest ({cyclictest_program}) not found: the comparison is skipped; install it \
             (Debian: apt-get install rt-tests)"
        )),
    }
    let hog_cpus = online_cpus();
    for cfg in configs {
        let name = cfg.name();
        let ticks = cfg.ticks();
        let rounds = rounds.clamp(1, ticks);
        let _hogs = match cfg.load {
            Load::Hog => Some(Hogs::start(&hog_cpus)?),
            Load::Idle => None,
        };
        let ct_name = format!("{name} cyclictest");
        let y_name = format!("{name} yonder");
        let c_name = format!("{name} compute");
        // cyclictest's merged rounds; `None` once it failed (or is missing).
        let mut ct_hist = ct_version.as_ref().map(|_| new_histogram());
        let mut ct_overflows = 0u64;
        let mut ct_max_us = 0u64;
        let mut ct_samples = 0u64;
        let mut loop_out: Option<LoopOutput> = None;
        let mut loop_failed = false;
        let rt = RtSettings {
            policy: cfg.policy,
            priority,
            cpu_affinity: vec![cpu],
            lock_memory: true,
            cpu_dma_latency_us: (cfg.dma == Dma::Held).then_some(0),
            require: false,
        };
        let hist_max_us = (cfg.period_ms * 10_000).clamp(20_000, 100_000);
        for round in 0..rounds {
            let n = ticks / rounds
                + if round + 1 == rounds {
                    ticks % rounds
                } else {
                    0
                };
            if let Some(h) = &mut ct_hist {
                let opts = cyclictest::Options {
                    program: cyclictest_program.to_string(),
                    period_us: cfg.period_ms * 1000,
                    loops: n,
                    policy: cfg.policy,
                    priority,
                    cpu,
                    dma_latency_zero: cfg.dma == Dma::Held,
                    hist_max_us,
                };
                match cyclictest::run(&opts) {
                    Outcome::Ran(out) => {
                        merge(h, &out.histogram_ns());
                        ct_overflows += out.overflows;
                        ct_max_us = ct_max_us.max(out.max_us.unwrap_or(0));
                        ct_samples += out.samples();
                    }
                    Outcome::Missing(m) | Outcome::Failed(m) => {
                        tracing::info!("loop {ct_name}: {m}");
                        report.notes.push(format!("{ct_name}: {m}"));
                        ct_hist = None;
                    }
                }
            }
            if loop_failed {
                continue;
            }
            let period_ns = cfg.period_ns();
            let rt = rt.clone();
            let out = std::thread::spawn(move || control_loop(period_ns, n, &rt))
                .join()
                .map_err(|_| anyhow!("the loop thread panicked"))?;
            match (out, &mut loop_out) {
                (Ok(o), None) => loop_out = Some(o),
                (Ok(o), Some(acc)) => {
                    merge(&mut acc.lateness, &o.lateness);
                    merge(&mut acc.compute, &o.compute);
                    acc.overruns += o.overruns;
                    acc.publish_errors += o.publish_errors;
                }
                (Err(e), _) => {
                    tracing::error!("loop {y_name}: failed: {e:#}");
                    report.notes.push(format!("{y_name}: failed: {e:#}"));
                    loop_failed = true;
                }
            }
        }
        let ct_case = ct_hist.map(|h| {
            let c = Case::from_histogram(&ct_name, "cyclictest", "µs", &h, 1000.0);
            tracing::info!("{}", c.line());
            c
        });
        if ct_case.is_some() {
            if ct_samples != ticks {
                report
                    .notes
                    .push(format!("{ct_name}: {ct_samples} samples for {ticks} loops"));
            }
            if ct_overflows > 0 {
                report.notes.push(format!(
                    "{ct_name}: {ct_overflows} samples above {hist_max_us} µs counted at \
                     its max {ct_max_us} µs"
                ));
            }
        }
        let out = match (loop_out, loop_failed) {
            (Some(o), false) => o,
            _ => {
                if let Some(c) = ct_case {
                    report.cases.push(c);
                }
                continue;
            }
        };
        let mut y =
            Case::from_histogram(&y_name, "Yonder control loop", "µs", &out.lateness, 1000.0);
        if ct_case.is_some() {
            y = y.against(&ct_name);
        }
        let c = Case::from_histogram(&c_name, "compute per tick", "µs", &out.compute, 1000.0);
        tracing::info!("{}", y.line());
        tracing::info!("{}", c.line());
        if out.overruns > 0 || out.publish_errors > 0 || out.rt.contains("warning") {
            report.notes.push(format!(
                "{y_name}: {} overruns, {} publish errors; {}",
                out.overruns, out.publish_errors, out.rt
            ));
        }
        let lateness_rule = format!(
            "loop lateness p99.9 ≤ cyclictest p99.9 + {GOAL_LATENESS_MARGIN_US} µs ({name})"
        );
        report.goals.push(match &ct_case {
            Some(ct) => Goal::at_most(
                &lateness_rule,
                &y_name,
                y.p999,
                ct.p999 + GOAL_LATENESS_MARGIN_US,
                "µs",
                format!(
                    "Yonder p99.9 {} µs, cyclictest p99.9 {} µs ({} samples each)",
                    num(y.p999),
                    num(ct.p999),
                    y.samples
                ),
            ),
            None => Goal::skipped(
                &lateness_rule,
                &y_name,
                "cyclictest did not run (see notes)".to_string(),
            ),
        });
        report.goals.push(Goal::at_most(
            &format!("compute per tick p99 < {GOAL_COMPUTE_P99_US} µs ({name})"),
            &c_name,
            c.p99,
            GOAL_COMPUTE_P99_US,
            "µs",
            format!("p99 {} µs, max {} µs", num(c.p99), num(c.max)),
        ));
        if let Some(ct) = ct_case {
            report.cases.push(ct);
        }
        report.cases.push(y);
        report.cases.push(c);
    }
    // One picture per period and policy: Yonder beside cyclictest for each load and DMA setting.
    let mut groups: Vec<(u64, SchedPolicy)> = Vec::new();
    for c in configs {
        if !groups.contains(&(c.period_ms, c.policy)) {
            groups.push((c.period_ms, c.policy));
        }
    }
    for (period_ms, policy) in groups {
        let mut series = Vec::new();
        for c in configs
            .iter()
            .filter(|c| c.period_ms == period_ms && c.policy == policy)
        {
            let n = c.name();
            let short = n.splitn(3, ' ').nth(2).unwrap_or(&n).to_string();
            series.push(Series {
                case: format!("{n} yonder"),
                label: format!("Yonder {short}"),
                dashed: false,
            });
            series.push(Series {
                case: format!("{n} cyclictest"),
                label: format!("cyclictest {short}"),
                dashed: true,
            });
        }
        report.plots.push(PlotSpec {
            file: format!("loop-{period_ms}ms-{policy}.svg"),
            title: format!("wake-up lateness, {period_ms} ms period, {policy}"),
            y_label: "lateness (µs)".to_string(),
            series,
        });
    }
    report.link_baselines();
    report.notes.extend(
        [
            "each configuration alternates cyclictest and the Yonder loop in rounds, one after \
             the other on the same CPU under the same load (the hogs run through both); \
             lateness = wake-up time − deadline, absolute clock_nanosleep deadlines in both",
            "cyclictest reports whole microseconds (Yonder: ns); with fewer than 1000 samples \
             p99.9 is the maximum, so at 50 ms the p99.9 goal is a statement about single \
             spikes (host preemption on a VM)",
            "compute = from wake-up to after the wheel-command publish, as the control service \
             records it: drain commands, latest pose and ranges, ControlCore::tick (final \
             architecture, path following, obstacle guard), publish",
        ]
        .map(String::from),
    );
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

pub fn run(args: &LoopArgs) -> anyhow::Result<Report> {
    run_configs(
        &args.configs(),
        args.rounds,
        args.priority,
        args.cpu,
        &args.cyclictest,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_names_and_ticks() {
        let c = LoopConfig {
            period_ms: 50,
            policy: SchedPolicy::Fifo,
            load: Load::Hog,
            dma: Dma::Held,
            seconds: 5.0,
        };
        assert_eq!(c.name(), "50ms fifo hog dma0");
        assert_eq!(c.ticks(), 100);
        assert_eq!(c.period_ns(), 50_000_000);
        let short = LoopConfig { seconds: 0.01, ..c };
        assert_eq!(short.ticks(), 10);
    }

    #[test]
    fn control_loop_runs_the_real_tick_and_records_every_tick() {
        let rt = RtSettings::default();
        let out = control_loop(1_000_000, 30, &rt).unwrap();
        assert_eq!(out.lateness.len(), 30);
        assert_eq!(out.compute.len(), 30);
        assert!(out.compute.min() > 0);
        assert_eq!(out.publish_errors, 0);
    }
}
