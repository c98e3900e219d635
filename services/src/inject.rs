//! `yonder inject SCENARIO --config FILE`: an operator stand-in on the robot PC. It runs the
//! scenario's operator through the local site (posture estimator, and the supervisor in the
//! final architecture) and publishes the commands on `operator/command` every T, as the gateway
//! would, reading `remote/feedback` back. With `--with-delay` the scenario's link models delay
//! each direction locally; otherwise there is no link delay.

use crate::bus::Bus;
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::scenario_io::load_scenario;
use crate::shutdown::Shutdown;
use crate::stack::bus_config;
use anyhow::Context;
use ipc_types::*;
use rt_config::StackConfig;
use std::collections::BTreeMap;
use std::path::PathBuf;
use teleop::Pose;
use teleop::delay::{LOCAL_TO_REMOTE_STREAM, Link, REMOTE_TO_LOCAL_STREAM, stream_seed};
use teleop::local::{FeedbackIn, LocalSite, Outgoing};
use teleop::sim::{Architecture, ScenarioOperator};
use teleop::time::s_to_ns;

#[derive(Debug, clap::Args)]
pub struct InjectArgs {
    /// The scenario whose operator drives (script, sine or waypoint).
    pub scenario: PathBuf,
    /// The running stack's configuration (bus root path and prefix, architecture).
    #[arg(long)]
    pub config: PathBuf,
    /// Delay each direction with the scenario's link models.
    #[arg(long)]
    pub with_delay: bool,
    /// Stop issuing commands after this many seconds (default: the scenario's duration).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Seed of the link models (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seconds to keep reading feedback after the last command.
    #[arg(long, default_value_t = 2.0)]
    pub drain_s: f64,
}

/// What an injection run did.
#[derive(Debug, Default, Clone, Copy)]
pub struct InjectSummary {
    pub commands: u64,
    pub stops: u64,
    pub feedback: u64,
    pub resyncs: u64,
    pub last_virtual: Pose,
    pub last_real: Option<Pose>,
}

pub fn run(args: &InjectArgs) -> anyhow::Result<InjectSummary> {
    let scenario = load_scenario(&args.scenario)?;
    let cfg = StackConfig::load(&args.config)?;
    // The commands go to the Command Filter: without it nothing would run, and opening the bus
    // would leave its root path and a shared-memory segment behind.
    crate::stats::require_running(
        &cfg,
        &args.config,
        Some(rt_config::ServiceKind::CommandFilter),
    )?;
    let arch: Architecture = cfg.architecture();
    let shutdown =
        Shutdown::install_signal_handlers().context("inject: installing signal handlers")?;
    let bus = Bus::open(&format!("inject-{}", std::process::id()), &bus_config(&cfg))
        .context("inject: opening the bus")?;
    let mut commands = bus
        .publisher_on(OPERATOR_COMMAND_TOPIC)
        .context("inject: operator/command (is a gateway running?)")?;
    let mut feedback = bus.subscriber_on(REMOTE_FEEDBACK_TOPIC)?;
    let f = &scenario.file;
    let mut est = f.local.estimator;
    est.period_s = f.local.period_s;
    let supervisor =
        (arch == Architecture::Final).then_some((f.local.supervisor, f.remote.sensors));
    let mut local = LocalSite::new(
        est,
        arch != Architecture::Direct,
        supervisor,
        scenario.virtual_map.clone(),
        scenario.start(),
    )
    .map_err(|v| anyhow::anyhow!("{}: {v}", args.scenario.display()))?;
    let mut operator = ScenarioOperator::new(&scenario, &local.view(0));
    let seed = args.seed.unwrap_or(f.seed);
    let mut links = args.with_delay.then(|| {
        (
            Link::new(
                &f.link.local_to_remote,
                stream_seed(seed, LOCAL_TO_REMOTE_STREAM),
            ),
            Link::new(
                &f.link.remote_to_local,
                stream_seed(seed, REMOTE_TO_LOCAL_STREAM),
            ),
        )
    });
    let period_ns = s_to_ns(f.local.period_s);
    let start = monotonic_ns() + period_ns;
    if let Some((up, down)) = links.as_mut() {
        *up = up.clone().with_epoch_ns(start);
        *down = down.clone().with_epoch_ns(start);
    }
    let end_issue = start + s_to_ns(args.duration_s.unwrap_or(f.duration_s));
    let session = (std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
        & 0xffff_ffff) as u32;
    // Messages held by the local link models, keyed by (release time, order of sending).
    let mut up_queue: BTreeMap<(i64, u64), OperatorCommandV2> = BTreeMap::new();
    let mut down_queue: BTreeMap<(i64, u64), RemoteFeedbackV2> = BTreeMap::new();
    let mut seq = 0u64;
    let mut summary = InjectSummary::default();
    let mut next_step = start;
    let mut last_command_ns = start;
    let mut i_started = false;
    loop {
        if shutdown.is_requested() {
            break;
        }
        let now = monotonic_ns();
        feedback.drain(now, |fb| {
            let arrival = match links.as_mut() {
                Some((_, down)) => down.send(now),
                None => Some(now),
            };
            if let Some(a) = arrival {
                seq += 1;
                down_queue.insert((a, seq), *fb);
            }
        });
        while let Some(entry) = down_queue.first_entry() {
            if entry.key().0 > now {
                break;
            }
            let fb = entry.remove();
            summary.feedback += 1;
            let pose = Pose::new(fb.x_cm, fb.y_cm, fb.theta_rad);
            summary.last_real = Some(pose);
            local.on_feedback(
                &FeedbackIn {
                    j: fb.index,
                    epoch: fb.epoch,
                    stop_ack: fb.stop_ack,
                    pose,
                    ranges: fb.ranges_cm,
                    measured_ns: stamp_i64(fb.pose_ns),
                    resync: fb.flags & RemoteFeedbackV2::RESYNC != 0,
                },
                now,
            );
        }
        while let Some(entry) = up_queue.first_entry() {
            if entry.key().0 > now {
                break;
            }
            let c = entry.remove();
            let msg = OperatorCommandV2 {
                arrival_ns: stamp_u64(now),
                ..c
            };
            commands
                .publish(msg, now)
                .context("inject: publishing operator/command")?;
        }
        let issuing = now < end_issue && !local.is_done();
        if issuing && now >= next_step {
            i_started = true;
            let step = local.step(next_step, &mut operator);
            summary.last_virtual = step.virtual_pose;
            summary.resyncs += u64::from(step.resynced);
            let msg = match step.outgoing {
                Outgoing::Command {
                    index,
                    epoch,
                    after_stop,
                    twist,
                    issue_ns,
                } => {
                    summary.commands += 1;
                    Some(OperatorCommandV2 {
                        kind: CommandKind::Command as u8,
                        index,
                        epoch,
                        after_stop,
                        session,
                        v_cm_s: twist.v,
                        omega_rad_s: twist.omega,
                        issue_ns,
                        operator_send_ns: stamp_u64(issue_ns),
                        ..OperatorCommandV2::default()
                    })
                }
                Outgoing::Stop {
                    index,
                    epoch,
                    stop_id,
                } => {
                    summary.stops += 1;
                    Some(OperatorCommandV2 {
                        kind: CommandKind::Stop as u8,
                        index,
                        epoch,
                        stop_id,
                        session,
                        issue_ns: next_step,
                        ..OperatorCommandV2::default()
                    })
                }
                Outgoing::Hold | Outgoing::Nothing => None,
            };
            if let Some(m) = msg {
                let arrival = match links.as_mut() {
                    Some((up, _)) => up.send(next_step),
                    None => Some(next_step),
                };
                if let Some(a) = arrival {
                    seq += 1;
                    up_queue.insert((a, seq), m);
                }
                last_command_ns = next_step;
            }
            next_step += period_ns;
            continue;
        }
        if i_started
            && !issuing
            && up_queue.is_empty()
            && now > last_command_ns + s_to_ns(args.drain_s)
        {
            break;
        }
        let mut wake = now + 1_000_000;
        if issuing {
            wake = wake.min(next_step);
        }
        if let Some((&(at, _), _)) = up_queue.first_key_value() {
            wake = wake.min(at);
        }
        sleep_until_ns(wake.max(now));
    }
    tracing::info!(
        "{} commands, {} stops, {} feedback, {} resyncs; virtual robot at ({:.1}, {:.1}), last real ({})",
        summary.commands,
        summary.stops,
        summary.feedback,
        summary.resyncs,
        summary.last_virtual.x,
        summary.last_virtual.y,
        summary
            .last_real
            .map_or("none".to_string(), |p| format!("{:.1}, {:.1}", p.x, p.y)),
    );
    Ok(summary)
}
