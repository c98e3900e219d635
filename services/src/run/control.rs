//! `control`: the 50 ms loop of the remote site (spec §8.6, §9.2): every tick it reads the
//! Command Filter's output, the vision pose and the range readings, runs the [`Controller`]
//! (path generator, uni-vector path follower, obstacle guard) and the robot's rate limits, and
//! publishes the wheel command.
//!
//! The loop runs on absolute deadlines, counts overruns, records wake-up lateness and compute
//! time, and allocates nothing per tick but the one block iceoryx2 boxes per loan.
//!
//! The link's policies live in the [`Controller`]: the latched operator stop and the
//! `[control] on-link-silence` rule; this service only hands it the stop ids, the commands'
//! `after_stop` and, from `link/state`, when the gateway last heard the driving operator.

use super::common::{Service, finish};
use super::convert::{control_input, pose_sample, range_sample, wheel_message};
use crate::clock::{PeriodicTimer, monotonic_ns};
use crate::health::LoopStats;
use crate::stack::remote_params;
use ipc_types::*;
use rt_config::{ServiceKind, StackConfig};
use std::path::Path;
use teleop::Pose;
use teleop::control::{Controller, LinkSilence};
use teleop::remote::{RemoteControl, RemoteParams};

/// Everything one control tick computes, without the ports: [`RemoteControl`] between
/// `filter/command`, `vision/pose`, `robot/ranges` and `robot/wheel_cmd`. Testable, and
/// allocation-free.
#[derive(Debug)]
pub struct ControlCore {
    control: RemoteControl,
}

impl ControlCore {
    /// The controller of `params.architecture`, its path starting at `start`.
    pub fn new(params: &RemoteParams, start: Pose) -> anyhow::Result<Self> {
        let control = RemoteControl::new(params, start)
            .map_err(|v| anyhow::anyhow!("control parameters:\n{v}"))?;
        Ok(Self { control })
    }

    /// The controller a stack configuration describes: what `yonder run control` runs.
    pub fn from_config(cfg: &StackConfig) -> anyhow::Result<Self> {
        let mut core = Self::new(&remote_params(cfg), cfg.plant_sim().start.pose())?;
        core.set_link_silence(cfg.control().on_link_silence.policy());
        Ok(core)
    }

    /// See [`Controller::set_link_silence`].
    pub fn set_link_silence(&mut self, policy: LinkSilence) {
        self.control.set_link_silence(policy);
    }

    /// `link/state`: the gateway last heard the driving operator at `last_rx_ns`.
    pub fn on_link_state(&mut self, l: &LinkStateV2) {
        if l.last_rx_ns != 0 {
            self.control.heard(stamp_i64(l.last_rx_ns));
        }
    }

    pub fn controller(&self) -> &Controller {
        self.control.controller()
    }

    /// See [`Controller::start_unsynchronised`].
    pub fn start_unsynchronised(&mut self, epoch: u64) {
        self.control.start_unsynchronised(epoch);
    }

    /// A Command Filter output (or a stop it forwarded). An unknown kind never moves the robot.
    pub fn on_filter_command(&mut self, c: &FilterCommandV2) {
        if let Some(input) = control_input(c) {
            self.control.on_input(&input);
        }
    }

    pub fn on_pose(&mut self, p: &VisionPoseV1) {
        self.control.on_pose(&pose_sample(p));
    }

    pub fn on_ranges(&mut self, r: &RobotRangesV1) {
        self.control.on_ranges(&range_sample(r));
    }

    /// One tick at `now_ns`: the wheel command to publish.
    pub fn tick(&mut self, now_ns: i64) -> WheelCmdV2 {
        wheel_message(&self.control.tick(now_ns))
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::Control, config)?;
    let cfg = &svc.cfg;
    let mut core = ControlCore::from_config(cfg)?;
    // A (re)started controller knows nothing of the path the operator drove: it announces a new
    // epoch at the robot's posture. Milliseconds of the monotonic clock, in 64 bits, keep
    // epochs increasing across restarts for 584 million years of uptime (32 bits wrapped after
    // 49.7 days, and a restarted control then announced an epoch older than the others knew).
    core.start_unsynchronised(epoch_base(monotonic_ns()));
    let mut commands = svc.bus.subscriber_on(FILTER_COMMAND_TOPIC)?;
    let mut link = svc.bus.subscriber_on(LINK_STATE_TOPIC)?;
    let mut poses = svc.bus.subscriber_on(VISION_POSE_TOPIC)?;
    let mut ranges = svc.bus.subscriber_on(ROBOT_RANGES_TOPIC)?;
    let mut wheel = svc.bus.publisher_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut stats = LoopStats::new("control");
    let mut health = svc.health(monotonic_ns())?;
    let period_ns = cfg.control_period_ns();
    let mut timer = PeriodicTimer::new(period_ns, monotonic_ns() + period_ns);
    let mut publish_errors = 0u64;
    let mut first_publish_error: Option<String> = None;
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        let tick = timer.wait();
        let now = tick.woke_ns;
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        if let Some(l) = link.latest(now) {
            core.on_link_state(&l);
        }
        commands.drain(now, |c| core.on_filter_command(c));
        if let Some(p) = poses.latest(now) {
            core.on_pose(&p);
        }
        if let Some(r) = ranges.latest(now) {
            core.on_ranges(&r);
        }
        let cmd = core.tick(now);
        // Without a pose the robot is held: the service is alive but not doing its job.
        health.set_state(if cmd.flags & WheelCmdV2::NO_POSE != 0 {
            ServiceState::Degraded
        } else {
            ServiceState::Running
        });
        if let Err(e) = wheel.publish(cmd, now) {
            // Counted, never logged in the tick: the first error is kept for the summary.
            health.count_error();
            publish_errors += 1;
            first_publish_error.get_or_insert_with(|| e.to_string());
        }
        stats.record(&tick, monotonic_ns() - now);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [
                &mut commands,
                &mut poses,
                &mut ranges,
                &mut wheel,
                &mut link,
            ],
        );
    }
    svc.stopping();
    // Leave the plant a stop, so it does not wait for its watchdog.
    let stop = WheelCmdV2 {
        flags: WheelCmdV2::STOP,
        tick: u64::MAX,
        ..WheelCmdV2::default()
    };
    let _ = wheel.publish(stop, monotonic_ns());
    tracing::info!(
        "{} ticks, {} overrun(s) (deadlines missed)",
        stats.ticks(),
        stats.overruns()
    );
    if let Some(e) = first_publish_error {
        tracing::error!("{publish_errors} wheel command(s) could not be published; the first: {e}");
    }
    finish(
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [
            &mut commands,
            &mut poses,
            &mut ranges,
            &mut wheel,
            &mut link,
        ],
    );
    Ok(())
}

/// The first epoch of a control process started at `now_ns` (monotonic): the clock in ms.
pub fn epoch_base(now_ns: i64) -> u64 {
    u64::try_from(now_ns / 1_000_000).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop::Architecture;

    fn core(arch: Architecture) -> ControlCore {
        ControlCore::new(&RemoteParams::thesis(arch), Pose::default()).unwrap()
    }

    fn pose(x: f64, t: i64) -> VisionPoseV1 {
        VisionPoseV1 {
            x_cm: x,
            quality: 100,
            capture_ns: stamp_u64(t),
            ..VisionPoseV1::default()
        }
    }

    fn command(index: u32, v: f64, emit: i64) -> FilterCommandV2 {
        FilterCommandV2 {
            index,
            v_cm_s: v,
            emit_ns: stamp_u64(emit),
            kind: CommandKind::Command as u8,
            ..FilterCommandV2::default()
        }
    }

    #[test]
    fn no_pose_holds_the_robot() {
        let mut c = core(Architecture::III);
        c.on_filter_command(&command(0, 20.0, 0));
        let cmd = c.tick(50_000_000);
        assert_eq!(cmd.flags & WheelCmdV2::NO_POSE, WheelCmdV2::NO_POSE);
        assert_eq!(cmd.v_cm_s, 0.0);
        // A stale pose is no pose.
        c.on_pose(&pose(0.0, 0));
        assert_eq!(
            c.tick(500_000_000).flags & WheelCmdV2::NO_POSE,
            WheelCmdV2::NO_POSE
        );
    }

    #[test]
    fn path_following_reports_started_commands_and_moves() {
        let mut c = core(Architecture::III);
        c.on_filter_command(&command(0, 20.0, 0));
        c.on_pose(&pose(0.0, 40_000_000));
        let cmd = c.tick(50_000_000);
        assert_eq!((cmd.started_first, cmd.started_count), (0, 1));
        assert!(cmd.v_cm_s > 0.0);
        assert_eq!(cmd.flags & WheelCmdV2::ACTIVE, WheelCmdV2::ACTIVE);
    }

    #[test]
    fn final_architecture_without_ranges_never_drives_forward() {
        let mut c = core(Architecture::Final);
        c.on_filter_command(&command(0, 20.0, 0));
        for k in 1..10 {
            c.on_pose(&pose(0.0, k * 50_000_000));
            let cmd = c.tick(k * 50_000_000);
            assert!(cmd.v_cm_s <= 0.0);
            assert_eq!(cmd.flags & WheelCmdV2::SAFETY_STOP, WheelCmdV2::SAFETY_STOP);
        }
    }

    #[test]
    fn stop_starts_a_new_epoch_and_flags_resync() {
        let mut c = core(Architecture::III);
        c.on_pose(&pose(0.0, 0));
        c.on_filter_command(&FilterCommandV2 {
            kind: CommandKind::Stop as u8,
            ..FilterCommandV2::default()
        });
        let cmd = c.tick(10_000_000);
        assert_eq!(cmd.flags & WheelCmdV2::RESYNC, WheelCmdV2::RESYNC);
        assert_eq!((cmd.epoch, cmd.resync_reason), (1, 1));
        assert_eq!(cmd.resync(), Some(ResyncReason::OperatorStop));
    }

    /// A control restarted after 49.7 days of uptime (the old 32-bit epoch's wrap) announces
    /// an epoch above its predecessor's, and the commands of that epoch run.
    #[test]
    fn epochs_started_across_the_old_32_bit_wrap_keep_growing() {
        let before_wrap = (u64::from(u32::MAX) - 10_000) as i64 * 1_000_000;
        let after_wrap = (u64::from(u32::MAX) + 10_000) as i64 * 1_000_000;
        let mut old = core(Architecture::III);
        old.start_unsynchronised(epoch_base(before_wrap));
        old.on_pose(&pose(0.0, before_wrap));
        let announced_before = old.tick(before_wrap + 1).epoch;
        let mut restarted = core(Architecture::III);
        restarted.start_unsynchronised(epoch_base(after_wrap));
        restarted.on_pose(&pose(0.0, after_wrap));
        let announced = restarted.tick(after_wrap + 1).epoch;
        assert!(
            announced > announced_before,
            "{announced} <= {announced_before}"
        );
        assert!(announced > u64::from(u32::MAX));
        let mut c = command(0, 20.0, after_wrap + 2);
        c.epoch = announced;
        restarted.on_filter_command(&c);
        restarted.on_pose(&pose(0.0, after_wrap + 50_000_000));
        let cmd = restarted.tick(after_wrap + 50_000_000);
        assert_eq!((cmd.started_first, cmd.started_count), (0, 1));
    }

    #[test]
    fn a_latched_stop_is_reported_and_released_by_a_later_command() {
        let mut c = core(Architecture::III);
        c.on_pose(&pose(0.0, 0));
        c.on_filter_command(&FilterCommandV2 {
            kind: CommandKind::Stop as u8,
            stop_id: 2,
            ..FilterCommandV2::default()
        });
        let cmd = c.tick(10_000_000);
        assert_eq!((cmd.stop_ack, cmd.resync_reason), (2, 1));
        assert_ne!(cmd.flags & WheelCmdV2::STOP_LATCHED, 0);
        let mut drive = command(0, 20.0, 20_000_000);
        drive.epoch = 1;
        drive.after_stop = 2;
        c.on_filter_command(&drive);
        c.on_pose(&pose(0.0, 40_000_000));
        let cmd = c.tick(50_000_000);
        assert_eq!(cmd.flags & WheelCmdV2::STOP_LATCHED, 0);
        assert!(cmd.v_cm_s > 0.0);
    }

    #[test]
    fn link_silence_from_link_state_stops_the_robot_after_the_configured_time() {
        let mut c = core(Architecture::III);
        c.set_link_silence(LinkSilence::StopAfter {
            after_ns: 200_000_000,
        });
        c.on_link_state(&LinkStateV2 {
            last_rx_ns: 1_000_000,
            ..LinkStateV2::default()
        });
        c.on_pose(&pose(0.0, 0));
        assert_eq!(c.tick(100_000_000).resync_reason, 0);
        c.on_pose(&pose(0.0, 200_000_000));
        let cmd = c.tick(201_000_000);
        assert_eq!(cmd.resync_reason, 7, "{cmd:?}");
    }

    #[test]
    fn a_new_session_starts_a_new_epoch_and_the_old_one_is_void() {
        let mut c = core(Architecture::III);
        c.on_pose(&pose(0.0, 0));
        c.on_filter_command(&command(0, 10.0, 0));
        c.tick(10_000_000);
        c.on_filter_command(&FilterCommandV2 {
            kind: CommandKind::Resync as u8,
            ..FilterCommandV2::default()
        });
        c.on_filter_command(&command(1, 10.0, 20_000_000));
        let cmd = c.tick(60_000_000);
        assert_eq!(cmd.flags & WheelCmdV2::RESYNC, WheelCmdV2::RESYNC);
        assert_eq!((cmd.epoch, cmd.resync_reason), (1, 6));
        assert_eq!(cmd.resync(), Some(ResyncReason::NewSession));
        assert_eq!(cmd.flags & WheelCmdV2::STOP, WheelCmdV2::STOP, "{cmd:?}");
    }
}
