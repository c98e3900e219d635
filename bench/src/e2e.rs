//! `yonder-bench e2e`: latency end to end on the running stack with the simulated plant. A real
//! `yonder launch` stack (plant-sim, command-filter, control, supervisor-feed, gateway) on an
//! isolated bus, driven by the real operator (`services::operator::run_with`, the scenario's
//! operator) over loopback UDP with no emulated delay, and observed by a bench-side subscriber:
//!
//! * vision frame capture → the wheel command that used it: `publish_ns − pose_origin_ns`
//!   of every wheel command, against the frame's age when the tick began (`origin_ns −
//!   pose_origin_ns`, same samples): what the 30 Hz camera and the 50 ms loop's phase cost
//!   before Yonder does anything;
//! * operator datagram received by the gateway → the wheel command that started it:
//!   `publish_ns` of the first wheel command whose started range holds command k, minus
//!   `arrival_ns` of k on `operator/command`; against the first tick after the receipt (the
//!   ideal pipeline with this loop period), and with the gateway → `filter/command` hop;
//! * compute time and wake-up lateness per control tick, from the histogram log the control
//!   service writes when it stops.
//!
//! Nothing here changes the stack: it is configured like production (control loop SCHED_FIFO
//! on its own CPU, `/dev/cpu_dma_latency` 0, the other services on the other CPU).

use crate::ipc::PolicyArg;
use crate::lateness::GOAL_COMPUTE_P99_US;
use crate::report::{Case, Goal, PlotSpec, Report, Series, num};
use crate::stack::{BenchStack, StackSpec, applied_rt, free_udp_port, repo_path, yonder_binary};
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use ipc_types::*;
use services::bus::Bus;
use services::clock::monotonic_ns;
use services::health::new_histogram;
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use teleop::sim::Architecture;

/// How long the recorder keeps reading after the operator finished.
const TAIL: Duration = Duration::from_millis(300);

#[derive(Debug, clap::Args)]
pub struct E2eArgs {
    /// Seconds the operator issues commands, per architecture (default 30, or 8 with --quick).
    #[arg(long)]
    pub seconds: Option<f64>,
    #[arg(long)]
    pub quick: bool,
    /// Architectures to run, one stack each (`direct`, `I`, `II`, `III`, `final`): final is
    /// production, direct executes each command on the first tick after its arrival.
    #[arg(long, value_delimiter = ',', default_values = ["final", "direct"])]
    pub architectures: Vec<String>,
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
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl E2eArgs {
    pub fn seconds(&self) -> f64 {
        self.seconds.unwrap_or(if self.quick { 8.0 } else { 30.0 })
    }
}

/// One wheel command as the bench saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WheelObs {
    pub publish_ns: i64,
    /// `header.origin_ns`: the tick's wake-up.
    pub tick_ns: i64,
    /// Capture stamp of the pose the tick used; 0 if none.
    pub pose_origin_ns: i64,
    pub epoch: u64,
    pub started_first: u32,
    pub started_count: u32,
}

impl WheelObs {
    pub fn of(w: &WheelCmdV2) -> Self {
        Self {
            publish_ns: stamp_i64(w.header.publish_ns),
            tick_ns: stamp_i64(w.header.origin_ns),
            pose_origin_ns: stamp_i64(w.pose_origin_ns),
            epoch: w.epoch,
            started_first: w.started_first,
            started_count: w.started_count,
        }
    }
}

/// A command (epoch, index) and a time stamp of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandObs {
    pub epoch: u64,
    pub index: u32,
    pub at_ns: i64,
}

/// Capture → wheel command, and the frame's age when the tick began, ns (wheel commands
/// without a pose are skipped).
pub fn capture_latencies(wheels: &[WheelObs]) -> (Vec<i64>, Vec<i64>) {
    wheels
        .iter()
        .filter(|w| w.pose_origin_ns > 0)
        .map(|w| {
            (
                w.publish_ns - w.pose_origin_ns,
                w.tick_ns - w.pose_origin_ns,
            )
        })
        .unzip()
}

/// What [`command_starts`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Starts {
    /// Per started command: publish of the first wheel command whose started range holds it,
    /// minus the command's stamp, ns.
    pub latency_ns: Vec<i64>,
    /// Per started command: publish of the first wheel command whose tick began at or after
    /// the command's stamp, minus that stamp, ns (the ideal pipeline).
    pub next_tick_ns: Vec<i64>,
    /// Commands no wheel command started (still queued when the run ended, or refused).
    pub never_started: usize,
    /// Commands the wheel stream started before their stamp (cannot happen; counted so it is
    /// seen).
    pub inconsistent: usize,
}

/// Matches every command of `commands` to the first wheel command that started it.
/// `wheels` in publish order.
pub fn command_starts(commands: &[CommandObs], wheels: &[WheelObs]) -> Starts {
    let mut first_start: HashMap<(u64, u32), i64> = HashMap::new();
    for w in wheels {
        for k in 0..w.started_count {
            first_start
                .entry((w.epoch, w.started_first.wrapping_add(k)))
                .or_insert(w.publish_ns);
        }
    }
    let mut out = Starts::default();
    for c in commands {
        let Some(&start) = first_start.get(&(c.epoch, c.index)) else {
            out.never_started += 1;
            continue;
        };
        if start < c.at_ns {
            out.inconsistent += 1;
            continue;
        }
        out.latency_ns.push(start - c.at_ns);
        let next = wheels.partition_point(|w| w.tick_ns < c.at_ns);
        if let Some(w) = wheels.get(next) {
            out.next_tick_ns.push(w.publish_ns - c.at_ns);
        }
    }
    out
}

/// For each command of `later` the time since the same (epoch, index) in `earlier`, ns.
pub fn hop_latencies(earlier: &[CommandObs], later: &[CommandObs]) -> Vec<i64> {
    let at: HashMap<(u64, u32), i64> = earlier
        .iter()
        .map(|c| ((c.epoch, c.index), c.at_ns))
        .collect();
    later
        .iter()
        .filter_map(|c| at.get(&(c.epoch, c.index)).map(|t| c.at_ns - t))
        .collect()
}

fn histogram_of(values_ns: &[i64]) -> Histogram<u64> {
    let mut h = new_histogram();
    for v in values_ns {
        h.saturating_record(u64::try_from(*v).unwrap_or(0));
    }
    h
}

/// Where the stack's services run and how the control loop is scheduled: the control loop
/// alone on `control_cpu` (as config/robot.toml has it), every other service on `other_cpu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub policy: PolicyArg,
    pub priority: u8,
    pub control_cpu: usize,
    pub other_cpu: usize,
}

/// The simulated plant: its map (an absolute path) and start posture.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantSpec {
    pub map: PathBuf,
    pub start_x_cm: f64,
    pub start_y_cm: f64,
    pub start_theta_deg: f64,
}

impl PlantSpec {
    /// The thesis-sim map and start, which `scenarios/thesis-sim.toml` drives.
    pub fn thesis_sim() -> Self {
        Self {
            map: repo_path("maps/thesis-sim.toml"),
            start_x_cm: 30.0,
            start_y_cm: 40.0,
            start_theta_deg: 0.0,
        }
    }
}

/// The stack's configuration sections besides `[stack]`.
pub fn stack_sections(args: &E2eArgs, gateway_port: u16) -> String {
    let placement = Placement {
        policy: args.policy,
        priority: args.priority,
        control_cpu: args.cpus[0],
        other_cpu: args.cpus[1],
    };
    stack_sections_for(&placement, &PlantSpec::thesis_sim(), gateway_port)
}

/// The configuration sections besides `[stack]` for any placement and plant.
pub fn stack_sections_for(p: &Placement, plant: &PlantSpec, gateway_port: u16) -> String {
    let (control_cpu, other_cpu) = (p.control_cpu, p.other_cpu);
    let policy = rt_config::SchedPolicy::from(p.policy);
    format!(
        "[plant-sim]\nmap = \"{}\"\nstart = {{ x-cm = {:?}, y-cm = {:?}, theta-deg = {:?} }}\n\n\
         [plant-sim.rt]\ncpu-affinity = [{other_cpu}]\n\n\
         [command-filter.rt]\ncpu-affinity = [{other_cpu}]\n\n\
         [supervisor-feed.rt]\ncpu-affinity = [{other_cpu}]\n\n\
         [control.rt]\npolicy = \"{policy}\"\npriority = {}\ncpu-affinity = [{control_cpu}]\n\
         lock-memory = true\ncpu-dma-latency-us = 0\nrequire = false\n\n\
         [gateway]\nlisten = \"127.0.0.1:{gateway_port}\"\nkey-file = \"robot.key\"\n@OPERATORS@\n\n\
         [gateway.rt]\ncpu-affinity = [{other_cpu}]\n",
        plant.map.display(),
        plant.start_x_cm,
        plant.start_y_cm,
        plant.start_theta_deg,
        p.priority,
    )
}

/// The operator's configuration: straight to the gateway, no link emulator, with the
/// stack's `operator.key` and the robot's public key.
pub fn operator_text(
    arch: Architecture,
    gateway_port: u16,
    seconds: f64,
    robot: &services::link::PublicKey,
) -> String {
    format!(
        "[operator]\ngateway = \"127.0.0.1:{gateway_port}\"\nbind = \"127.0.0.1:0\"\n\
         key-file = \"operator.key\"\nrobot-public-key = \"{robot}\"\nscenario = \"{}\"\n\
         architecture = \"{}\"\nduration-s = {seconds}\ndrain-s = 1.0\nstatus = false\n",
        repo_path("scenarios/thesis-sim.toml").display(),
        arch.name()
    )
}

/// What one stack run recorded.
#[derive(Debug, Default)]
struct Recording {
    wheels: Vec<WheelObs>,
    arrivals: Vec<CommandObs>,
    filtered: Vec<CommandObs>,
    operator: String,
    compute: Option<Histogram<u64>>,
    lateness: Option<Histogram<u64>>,
    /// The control service's real-time settings as it applied them.
    control_rt: Option<String>,
    /// Samples the bench's own subscribers missed (sequence gaps), all three topics.
    missed: u64,
}

fn run_stack(
    args: &E2eArgs,
    arch: Architecture,
    yonder: &std::path::Path,
) -> anyhow::Result<Recording> {
    let port = free_udp_port()?;
    let seconds = args.seconds();
    let spec = StackSpec {
        tag: format!("e2e{}", arch.name()),
        services: [
            "plant-sim",
            "command-filter",
            "control",
            "supervisor-feed",
            "gateway",
        ]
        .map(String::from)
        .to_vec(),
        architecture: arch.name().to_string(),
        health_period_ms: 1000,
        keys: true,
        sections: stack_sections(args, port),
    };
    tracing::info!("e2e {arch}: starting the stack");
    let mut stack = BenchStack::start(yonder, &spec)?;
    let op_path = stack.dir.join("operator.toml");
    let robot = stack
        .robot_public
        .context("the e2e stack was made with keys")?;
    std::fs::write(&op_path, operator_text(arch, port, seconds, &robot))
        .with_context(|| format!("writing {}", op_path.display()))?;
    let op_cfg = OperatorConfig::load(&op_path)?;
    let mut rec = Recording::default();
    {
        let bus = Bus::open(&format!("bench-e2e-{}", std::process::id()), &stack.bus)?;
        let mut wheel = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
        let mut commands = bus.subscriber_on(OPERATOR_COMMAND_TOPIC)?;
        let mut filtered = bus.subscriber_on(FILTER_COMMAND_TOPIC)?;
        let expected = (seconds * 25.0) as usize + 1000;
        rec.wheels.reserve(expected);
        tracing::info!("e2e {arch}: the operator drives for {seconds} s");
        let operator = std::thread::spawn(move || {
            services::operator::run_with(&op_cfg, false, &Shutdown::new())
        });
        let deadline = Instant::now() + Duration::from_secs_f64(seconds + 30.0);
        let mut finished_at: Option<Instant> = None;
        loop {
            let now = monotonic_ns();
            wheel.drain(now, |w| rec.wheels.push(WheelObs::of(w)));
            commands.drain(now, |c| {
                if c.kind() == Some(CommandKind::Command) {
                    rec.arrivals.push(CommandObs {
                        epoch: c.epoch,
                        index: c.index,
                        at_ns: stamp_i64(c.arrival_ns),
                    });
                }
            });
            filtered.drain(now, |c| {
                if CommandKind::from_u8(c.kind) == Some(CommandKind::Command) {
                    rec.filtered.push(CommandObs {
                        epoch: c.epoch,
                        index: c.index,
                        at_ns: stamp_i64(c.header.publish_ns),
                    });
                }
            });
            match finished_at {
                Some(t) if t.elapsed() >= TAIL => break,
                None if operator.is_finished() => finished_at = Some(Instant::now()),
                _ => {}
            }
            if Instant::now() > deadline {
                bail!("the operator did not finish within {seconds} s + 30 s");
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let run = operator
            .join()
            .map_err(|_| anyhow::anyhow!("the operator thread panicked"))??;
        let m = &run.metrics;
        rec.operator = format!(
            "{}/{} commands executed, {} resyncs, path error rms {} cm, {} datagrams dropped",
            m.commands_executed,
            m.commands_issued,
            m.resyncs,
            teleop::sim::fmt_opt(m.path_error_rms_cm, 2),
            run.dropped_datagrams
        );
        rec.missed = wheel.lost() + commands.lost() + filtered.lost();
        // The bench's ports and node leave the bus before the stack stops.
        drop((wheel, commands, filtered, bus));
    }
    let log = stack.stop()?;
    rec.control_rt = applied_rt(&log, "control");
    for (tag, h) in stack.histograms("control")? {
        match tag.as_str() {
            "loop:control:compute" => rec.compute = Some(h),
            "loop:control:lateness" => rec.lateness = Some(h),
            _ => {}
        }
    }
    Ok(rec)
}

pub fn run(args: &E2eArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    if args.cpus.len() != 2 {
        bail!(
            "--cpus takes two CPUs (control loop, the other services), got {:?}",
            args.cpus
        );
    }
    let archs: Vec<Architecture> = args
        .architectures
        .iter()
        .map(|a| a.parse::<Architecture>())
        .collect::<Result<_, _>>()?;
    let yonder = yonder_binary(args.yonder.as_deref())?;
    let mut report = Report::new(
        "e2e",
        "End to end on the running stack with the simulated plant, operator over loopback UDP \
         without emulated delay",
    );
    report.setting("operator seconds per architecture", args.seconds());
    report.setting("scenario", "scenarios/thesis-sim.toml");
    report.setting(
        "control loop",
        format!(
            "{:?}/{} on CPU {}, memory locked, cpu_dma_latency 0",
            args.policy, args.priority, args.cpus[0]
        ),
    );
    report.setting("other services on CPU", args.cpus[1]);
    report.setting("yonder", yonder.display());
    for arch in archs {
        let a = arch.name();
        let rec = match run_stack(args, arch, &yonder) {
            Ok(r) => r,
            Err(e) => {
                tracing::error!("e2e {a}: failed: {e:#}");
                report.notes.push(format!("{a}: failed: {e:#}"));
                continue;
            }
        };
        let (capture, age) = capture_latencies(&rec.wheels);
        let starts = command_starts(&rec.arrivals, &rec.wheels);
        let hop = hop_latencies(&rec.arrivals, &rec.filtered);
        let names = CaseNames::new(a);
        let ms = |name: &str, label: &str, v: &[i64]| {
            Case::from_histogram(name, label, "ms", &histogram_of(v), 1e6)
        };
        let mut cases = vec![
            ms(&names.capture, "capture → wheel command", &capture).against(&names.age),
            ms(&names.age, "frame age at tick start", &age),
            ms(
                &names.gateway,
                "gateway receipt → wheel command",
                &starts.latency_ns,
            )
            .against(&names.next_tick),
            ms(
                &names.next_tick,
                "gateway receipt → next tick",
                &starts.next_tick_ns,
            ),
            ms(&names.filter, "gateway receipt → filter/command", &hop),
        ];
        let mut series_loop = Vec::new();
        if let Some(h) = &rec.compute {
            cases.push(Case::from_histogram(
                &names.compute,
                "compute per tick",
                "µs",
                h,
                1000.0,
            ));
            series_loop.push((names.compute.clone(), "compute per tick"));
        } else {
            report.notes.push(format!(
                "{a}: the control service wrote no compute histogram"
            ));
        }
        if let Some(h) = &rec.lateness {
            cases.push(Case::from_histogram(
                &names.lateness,
                "wake-up lateness",
                "µs",
                h,
                1000.0,
            ));
            series_loop.push((names.lateness.clone(), "wake-up lateness"));
        }
        tracing::info!(
            "e2e {a}: {} wheel commands, {} commands started",
            rec.wheels.len(),
            starts.latency_ns.len()
        );
        report.cases.extend(cases);
        let rule = format!("compute per tick p99 < {GOAL_COMPUTE_P99_US} µs ({a} stack)");
        report.goals.push(match report.case(&names.compute) {
            Some(c) if c.samples > 0 => Goal::at_most(
                &rule,
                &names.compute,
                c.p99,
                GOAL_COMPUTE_P99_US,
                "µs",
                format!(
                    "p99 {} µs, max {} µs over {} ticks",
                    num(c.p99),
                    num(c.max),
                    c.samples
                ),
            ),
            _ => Goal::skipped(&rule, &names.compute, "no compute histogram".into()),
        });
        let s = |case: &str, label: &str, dashed: bool| Series {
            case: case.to_string(),
            label: label.to_string(),
            dashed,
        };
        report.plots.push(PlotSpec {
            file: format!("e2e-{a}-capture.svg"),
            title: format!("vision frame capture → wheel command ({a} architecture)"),
            y_label: "latency (ms)".into(),
            series: vec![
                s(&names.capture, "capture → wheel cmd", false),
                s(&names.age, "frame age at tick start", true),
            ],
        });
        report.plots.push(PlotSpec {
            file: format!("e2e-{a}-command.svg"),
            title: format!("gateway receipt → wheel command ({a} architecture)"),
            y_label: "latency (ms)".into(),
            series: vec![
                s(&names.gateway, "gateway → wheel cmd", false),
                s(&names.next_tick, "gateway → next tick", true),
                s(&names.filter, "gateway → filter/command", false),
            ],
        });
        if !series_loop.is_empty() {
            report.plots.push(PlotSpec {
                file: format!("e2e-{a}-loop.svg"),
                title: format!("control loop on the stack ({a} architecture)"),
                y_label: "time (µs)".into(),
                series: series_loop.iter().map(|(c, l)| s(c, l, false)).collect(),
            });
        }
        report.notes.push(format!(
            "{a}: operator: {}; {} wheel commands, {} commands received by the gateway, {} \
             started, {} not started by the end of the run{}",
            rec.operator,
            rec.wheels.len(),
            rec.arrivals.len(),
            starts.latency_ns.len(),
            starts.never_started,
            if starts.inconsistent > 0 {
                format!(
                    ", {} started before they arrived (inconsistent)",
                    starts.inconsistent
                )
            } else {
                String::new()
            }
        ));
        report.notes.push(format!(
            "{a}: control loop as applied: {}",
            rec.control_rt.as_deref().unwrap_or("not reported")
        ));
        if rec.missed > 0 {
            report.notes.push(format!(
                "{a}: the bench's subscribers missed {} samples (sequence gaps): the cases \
                 lack them",
                rec.missed
            ));
        }
    }
    report.link_baselines();
    report.notes.extend(
        [
            "capture → wheel cmd = the wheel command's publish_ns − pose_origin_ns (capture \
             stamp of the pose the tick used); its baseline, frame age at tick start = \
             origin_ns (the tick's wake-up) − pose_origin_ns of the same command: the wait for \
             the next 30 Hz frame and the 50 ms tick, which no implementation avoids; the \
             difference is the tick's own work",
            "gateway → wheel cmd = publish_ns of the first wheel command whose started range \
             holds command k − arrival_ns of k on operator/command (the gateway's poll \
             iteration that read the datagram, ≤ [gateway] poll-us = 500 µs after it arrived); \
             baseline gateway → next tick = publish_ns of the first tick that began after \
             arrival_ns: the pipeline that starts every command on the very next tick",
            "III and final: the Command Filter emits each command T_p = 50 ms after its arrival \
             (o_k = max(a_k, o_k−1) + T_p) and the path follower starts it when the robot \
             reaches its path segment, so gateway → wheel cmd is mostly the architecture's \
             design, not processing; gateway → filter/command shows the T_p part",
            "compute and lateness: the control service's own histograms since start \
             (loop:control:compute = wake-up to after the wheel-command publish), read from the \
             histogram log it writes on Ctrl-C",
            "the operator's T = 0.4 s and the 50 ms tick both run on CLOCK_MONOTONIC periods, so \
             their phase, and with it gateway → next tick, is nearly constant within one run and \
             anywhere in 0–50 ms between runs",
        ]
        .map(String::from),
    );
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

/// The case names of one architecture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaseNames {
    pub capture: String,
    pub age: String,
    pub gateway: String,
    pub next_tick: String,
    pub filter: String,
    pub compute: String,
    pub lateness: String,
}

impl CaseNames {
    pub fn new(arch: &str) -> Self {
        let n = |what: &str| format!("{arch} {what}");
        Self {
            capture: n("capture → wheel cmd"),
            age: n("frame age at tick"),
            gateway: n("gateway → wheel cmd"),
            next_tick: n("gateway → next tick"),
            filter: n("gateway → filter/command"),
            compute: n("compute per tick"),
            lateness: n("loop lateness"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wheel(tick_ms: i64, pose_ms: i64, epoch: u64, first: u32, count: u32) -> WheelObs {
        WheelObs {
            publish_ns: tick_ms * 1_000_000 + 20_000,
            tick_ns: tick_ms * 1_000_000,
            pose_origin_ns: pose_ms * 1_000_000,
            epoch,
            started_first: first,
            started_count: count,
        }
    }

    fn cmd(epoch: u64, index: u32, at_ms: i64) -> CommandObs {
        CommandObs {
            epoch,
            index,
            at_ns: at_ms * 1_000_000,
        }
    }

    #[test]
    fn capture_latency_is_publish_minus_capture_and_skips_ticks_without_pose() {
        let w = [
            wheel(50, 40, 0, 0, 0),
            wheel(100, 0, 0, 0, 0),
            wheel(150, 133, 0, 0, 0),
        ];
        let (capture, age) = capture_latencies(&w);
        assert_eq!(capture, vec![10_020_000, 17_020_000]);
        assert_eq!(age, vec![10_000_000, 17_000_000]);
    }

    #[test]
    fn command_starts_use_the_first_wheel_command_whose_range_holds_it() {
        let wheels = [
            wheel(50, 40, 1, 0, 0),
            // Commands 0 and 1 of epoch 1 start together at 100 ms.
            wheel(100, 90, 1, 0, 2),
            // Command 2 starts at 150 ms; a later tick claims it again and must not count.
            wheel(150, 140, 1, 2, 1),
            wheel(200, 190, 1, 2, 1),
            // Epoch 2 restarts the indices.
            wheel(250, 240, 2, 0, 1),
        ];
        let commands = [
            cmd(1, 0, 60),
            cmd(1, 1, 99),
            cmd(1, 2, 120),
            cmd(2, 0, 230),
            // Never started.
            cmd(2, 1, 240),
            // Epoch 0 never ran.
            cmd(0, 0, 10),
        ];
        let s = command_starts(&commands, &wheels);
        assert_eq!(
            s.latency_ns,
            vec![40_020_000, 1_020_000, 30_020_000, 20_020_000]
        );
        // The next tick after 60 ms is at 100, after 99 at 100, after 120 at 150, after 230
        // at 250.
        assert_eq!(
            s.next_tick_ns,
            vec![40_020_000, 1_020_000, 30_020_000, 20_020_000]
        );
        assert_eq!((s.never_started, s.inconsistent), (2, 0));
        // A start before the arrival is inconsistent, not a negative latency.
        let s = command_starts(&[cmd(1, 0, 500)], &wheels);
        assert_eq!((s.latency_ns.len(), s.inconsistent), (0, 1));
    }

    #[test]
    fn next_tick_is_earlier_than_the_start_when_the_path_queues() {
        let wheels = [
            wheel(100, 90, 0, 0, 0),
            wheel(150, 140, 0, 0, 0),
            wheel(200, 190, 0, 0, 1),
        ];
        let s = command_starts(&[cmd(0, 0, 60)], &wheels);
        assert_eq!(s.latency_ns, vec![140_020_000]);
        assert_eq!(s.next_tick_ns, vec![40_020_000]);
    }

    #[test]
    fn hop_latency_pairs_epoch_and_index() {
        let a = [cmd(0, 0, 10), cmd(0, 1, 20), cmd(1, 0, 30)];
        let b = [cmd(1, 0, 81), cmd(0, 1, 70), cmd(3, 3, 99)];
        assert_eq!(hop_latencies(&a, &b), vec![51_000_000, 50_000_000]);
    }

    #[test]
    fn generated_stack_and_operator_configs_are_valid() {
        use clap::Parser;
        #[derive(Parser)]
        struct P {
            #[command(flatten)]
            a: E2eArgs,
        }
        let args = P::parse_from(["x", "--quick"]).a;
        assert_eq!(args.seconds(), 8.0);
        let dir = std::env::temp_dir().join(format!("yonder-bench-e2e-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let spec = StackSpec {
            tag: "t".into(),
            services: [
                "plant-sim",
                "command-filter",
                "control",
                "supervisor-feed",
                "gateway",
            ]
            .map(String::from)
            .to_vec(),
            architecture: "final".into(),
            health_period_ms: 1000,
            keys: false,
            sections: stack_sections(&args, 7799),
        };
        let bus = services::bus::BusConfig {
            root_path: dir.join("iox"),
            prefix: "ybt".into(),
        };
        let keys = services::keygen::LocalKeys::create(&dir).unwrap();
        let text =
            crate::stack::with_operator(&crate::stack::config_text(&spec, &dir, &bus), &keys);
        let path = dir.join("stack.toml");
        let cfg =
            rt_config::StackConfig::parse(&path, &text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(cfg.control().rt.priority, 80);
        assert_eq!(cfg.control().rt.cpu_affinity, vec![1]);
        assert_eq!(cfg.gateway().listen, "127.0.0.1:7799");
        let op = operator_text(Architecture::Final, 7799, 12.0, &keys.robot_public);
        let op_path = dir.join("operator.toml");
        std::fs::write(&op_path, &op).unwrap();
        let o = OperatorConfig::load(&op_path).unwrap_or_else(|e| panic!("{e:#}\n{op}"));
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(o.gateway.port(), 7799);
        assert_eq!(o.architecture, Architecture::Final);
        assert_eq!(o.section.duration_s, Some(12.0));
    }
}
