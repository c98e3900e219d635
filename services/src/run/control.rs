//! `control`: the 50 ms loop of the remote site (spec §8.6, §9.2): every tick it reads the
//! Command Filter's output, the vision pose and the range readings, runs the [`Controller`]
//! (path generator, uni-vector path follower, obstacle guard) and the robot's rate limits, and
//! publishes the wheel command.
//!
//! The loop runs on absolute deadlines, counts overruns, records wake-up lateness and compute
//! time, and allocates nothing per tick but the one block iceoryx2 boxes per loan.

use super::common::{Service, finish};
use crate::clock::{PeriodicTimer, monotonic_ns};
use crate::health::LoopStats;
use ipc_types::*;
use rt_config::{ServiceKind, StackConfig};
use std::path::Path;
use teleop::control::{Available, ControlParams, Controller, ExecutionMode, ResyncReason};
use teleop::env::{N_SENSORS, Ranges};
use teleop::path::PathParams;
use teleop::sim::Architecture;
use teleop::supervisor::ObstacleGuardParams;
use teleop::{Pose, RobotLoop, RobotParams, Twist, WheelSpeeds};

/// How each architecture executes commands at the robot.
pub fn execution_mode(arch: Architecture) -> ExecutionMode {
    match arch {
        Architecture::Direct | Architecture::I => ExecutionMode::HoldOnArrival,
        Architecture::II => ExecutionMode::FixedWindow,
        Architecture::III | Architecture::Final => ExecutionMode::PathFollowing,
    }
}

/// The obstacle guard is part of the final architecture only (spec §10.4).
pub fn guard_for(arch: Architecture, guard: ObstacleGuardParams) -> Option<ObstacleGuardParams> {
    (arch == Architecture::Final).then_some(guard)
}

/// Everything one control tick computes, without the ports: testable, and allocation-free.
#[derive(Debug)]
pub struct ControlCore {
    controller: Controller,
    limiter: RobotLoop,
    robot: RobotParams,
    pose_timeout_ns: i64,
    guard: bool,
    pose: Option<(Pose, u64)>,
    ranges: Option<(Ranges, u64)>,
    tick: u64,
}

impl ControlCore {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        arch: Architecture,
        control: ControlParams,
        robot: RobotParams,
        path: &PathParams,
        guard: ObstacleGuardParams,
        command_period_s: f64,
        start: Pose,
        pose_timeout_ns: i64,
    ) -> anyhow::Result<Self> {
        let guard = guard_for(arch, guard);
        let controller = Controller::new(
            execution_mode(arch),
            control,
            &robot,
            path,
            guard,
            command_period_s,
            start,
        )
        .map_err(|v| anyhow::anyhow!("control parameters:\n{v}"))?;
        Ok(Self {
            controller,
            limiter: RobotLoop::new(robot, start),
            robot,
            pose_timeout_ns,
            guard: guard.is_some(),
            pose: None,
            ranges: None,
            tick: 0,
        })
    }

    /// The controller a stack configuration describes: what `yonder run control` runs.
    pub fn from_config(cfg: &StackConfig) -> anyhow::Result<Self> {
        let t = cfg.thesis();
        let pose_timeout_ns = i64::try_from(cfg.control().pose_timeout_ms)
            .ok()
            .and_then(|ms| ms.checked_mul(1_000_000))
            .ok_or_else(|| anyhow::anyhow!("control.pose-timeout-ms does not fit in ns"))?;
        Self::new(
            cfg.architecture(),
            t.control,
            t.robot,
            &t.path,
            t.guard,
            t.command_period_s,
            cfg.plant_sim().start.pose(),
            pose_timeout_ns,
        )
    }

    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// See [`Controller::start_unsynchronised`].
    pub fn start_unsynchronised(&mut self, epoch: u32) {
        self.controller.start_unsynchronised(epoch);
    }

    /// A Command Filter output (or a stop it forwarded).
    pub fn on_filter_command(&mut self, c: &FilterCommandV1) {
        match CommandKind::from_u8(c.kind) {
            Some(CommandKind::Stop) => self.controller.stop(),
            Some(CommandKind::Resync) => self.controller.new_session(),
            Some(CommandKind::Command) => {
                self.controller.command(Available {
                    index: c.index,
                    epoch: c.epoch,
                    twist: Twist::new(c.v_cm_s, c.omega_rad_s),
                    issue_ns: c.issue_ns,
                    at_ns: stamp_i64(c.emit_ns),
                });
            }
            // An unknown kind never moves the robot.
            None => {}
        }
    }

    pub fn on_pose(&mut self, p: &VisionPoseV1) {
        let pose = Pose::new(p.x_cm, p.y_cm, p.theta_rad);
        if p.quality > 0 && pose.is_finite() {
            self.pose = Some((pose, p.capture_ns));
        }
    }

    pub fn on_ranges(&mut self, r: &RobotRangesV1) {
        let mut ranges = r.ranges_cm;
        for (i, x) in ranges.iter_mut().enumerate() {
            // An invalid reading counts as an obstacle at the sensor: never drive into doubt.
            if r.status & RobotRangesV1::invalid_bit(i) != 0 || !x.is_finite() {
                *x = 0.0;
            }
        }
        self.ranges = Some((ranges, r.header.origin_ns));
    }

    /// One tick at `now_ns`: the wheel command to publish.
    pub fn tick(&mut self, now_ns: i64) -> WheelCmdV1 {
        self.tick += 1;
        let fresh = |stamp: u64| now_ns - stamp_i64(stamp) <= self.pose_timeout_ns;
        let mut cmd = WheelCmdV1 {
            tick: self.tick,
            epoch: self.controller.epoch(),
            forward_cap_cm_s: f64::INFINITY,
            ..WheelCmdV1::default()
        };
        let Some((pose, pose_stamp)) = self.pose.filter(|(_, s)| fresh(*s)) else {
            // No usable pose: hold the robot, leave the path untouched.
            self.limiter.halt();
            cmd.flags = WheelCmdV1::NO_POSE | WheelCmdV1::STOP;
            return cmd;
        };
        let ranges = match self.ranges.filter(|(_, s)| fresh(*s)) {
            Some((r, _)) => r,
            // Without fresh ranges the guard must assume the worst; without a guard they are unused.
            None => [if self.guard { 0.0 } else { 40.0 }; N_SENSORS],
        };
        let out = self
            .controller
            .tick(now_ns, pose, &ranges, self.robot.v_max_cm_s);
        let twist = if out.resync.is_some() {
            self.limiter.halt();
            Twist::ZERO
        } else {
            self.limiter.step(out.target, out.forward_cap_cm_s);
            self.limiter.twist()
        };
        let wheels = WheelSpeeds::from_twist(twist, self.robot.wheel_separation_cm);
        cmd.v_cm_s = twist.v;
        cmd.omega_rad_s = twist.omega;
        cmd.left_cm_s = wheels.left_cm_s;
        cmd.right_cm_s = wheels.right_cm_s;
        cmd.pose_origin_ns = pose_stamp;
        cmd.pose_x_cm = pose.x;
        cmd.pose_y_cm = pose.y;
        cmd.pose_theta_rad = pose.theta;
        cmd.forward_cap_cm_s = out.forward_cap_cm_s;
        cmd.epoch = out.epoch;
        if let Some(first) = out.started.first() {
            cmd.started_first = first;
            cmd.started_count = out.started.len();
        }
        if let Some(k) = out.active {
            cmd.active_index = k;
            cmd.flags |= WheelCmdV1::ACTIVE;
        }
        if out.safety_stop {
            cmd.flags |= WheelCmdV1::SAFETY_STOP;
        }
        if out.speed_limited {
            cmd.flags |= WheelCmdV1::SPEED_LIMITED;
        }
        if twist == Twist::ZERO {
            cmd.flags |= WheelCmdV1::STOP;
        }
        if let Some(reason) = out.resync {
            cmd.flags |= WheelCmdV1::RESYNC;
            cmd.resync_reason = match reason {
                ResyncReason::OperatorStop => 1,
                ResyncReason::Blocked => 2,
                ResyncReason::MissingCommand => 3,
                ResyncReason::StaleCommand => 4,
                ResyncReason::Startup => 5,
                ResyncReason::NewSession => 6,
            };
        }
        cmd
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::Control, config)?;
    let cfg = &svc.cfg;
    let mut core = ControlCore::from_config(cfg)?;
    // A (re)started controller knows nothing of the path the operator drove: it announces a new
    // epoch at the robot's posture. Milliseconds of the monotonic clock keep epochs increasing
    // across restarts.
    core.start_unsynchronised((monotonic_ns() / 1_000_000) as u32);
    let mut commands = svc.bus.subscriber_on(FILTER_COMMAND_TOPIC)?;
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
        commands.drain(now, |c| core.on_filter_command(c));
        if let Some(p) = poses.latest(now) {
            core.on_pose(&p);
        }
        if let Some(r) = ranges.latest(now) {
            core.on_ranges(&r);
        }
        let cmd = core.tick(now);
        // Without a pose the robot is held: the service is alive but not doing its job.
        health.set_state(if cmd.flags & WheelCmdV1::NO_POSE != 0 {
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
            &mut [&mut commands, &mut poses, &mut ranges, &mut wheel],
        );
    }
    svc.stopping();
    // Leave the plant a stop, so it does not wait for its watchdog.
    let stop = WheelCmdV1 {
        flags: WheelCmdV1::STOP,
        tick: u64::MAX,
        ..WheelCmdV1::default()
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
        &mut [&mut commands, &mut poses, &mut ranges, &mut wheel],
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn core(arch: Architecture) -> ControlCore {
        ControlCore::new(
            arch,
            ControlParams::default(),
            RobotParams::table_4_4(),
            &PathParams::default(),
            ObstacleGuardParams::default(),
            0.4,
            Pose::default(),
            200_000_000,
        )
        .unwrap()
    }

    fn pose(x: f64, t: i64) -> VisionPoseV1 {
        VisionPoseV1 {
            x_cm: x,
            quality: 100,
            capture_ns: stamp_u64(t),
            ..VisionPoseV1::default()
        }
    }

    fn command(index: u32, v: f64, emit: i64) -> FilterCommandV1 {
        FilterCommandV1 {
            index,
            v_cm_s: v,
            emit_ns: stamp_u64(emit),
            kind: CommandKind::Command as u8,
            ..FilterCommandV1::default()
        }
    }

    #[test]
    fn no_pose_holds_the_robot() {
        let mut c = core(Architecture::III);
        c.on_filter_command(&command(0, 20.0, 0));
        let cmd = c.tick(50_000_000);
        assert_eq!(cmd.flags & WheelCmdV1::NO_POSE, WheelCmdV1::NO_POSE);
        assert_eq!(cmd.v_cm_s, 0.0);
        // A stale pose is no pose.
        c.on_pose(&pose(0.0, 0));
        assert_eq!(
            c.tick(500_000_000).flags & WheelCmdV1::NO_POSE,
            WheelCmdV1::NO_POSE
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
        assert_eq!(cmd.flags & WheelCmdV1::ACTIVE, WheelCmdV1::ACTIVE);
    }

    #[test]
    fn final_architecture_without_ranges_never_drives_forward() {
        let mut c = core(Architecture::Final);
        c.on_filter_command(&command(0, 20.0, 0));
        for k in 1..10 {
            c.on_pose(&pose(0.0, k * 50_000_000));
            let cmd = c.tick(k * 50_000_000);
            assert!(cmd.v_cm_s <= 0.0);
            assert_eq!(cmd.flags & WheelCmdV1::SAFETY_STOP, WheelCmdV1::SAFETY_STOP);
        }
    }

    #[test]
    fn stop_starts_a_new_epoch_and_flags_resync() {
        let mut c = core(Architecture::III);
        c.on_pose(&pose(0.0, 0));
        c.on_filter_command(&FilterCommandV1 {
            kind: CommandKind::Stop as u8,
            ..FilterCommandV1::default()
        });
        let cmd = c.tick(10_000_000);
        assert_eq!(cmd.flags & WheelCmdV1::RESYNC, WheelCmdV1::RESYNC);
        assert_eq!((cmd.epoch, cmd.resync_reason), (1, 1));
    }

    #[test]
    fn a_new_session_starts_a_new_epoch_and_the_old_one_is_void() {
        let mut c = core(Architecture::III);
        c.on_pose(&pose(0.0, 0));
        c.on_filter_command(&command(0, 10.0, 0));
        c.tick(10_000_000);
        c.on_filter_command(&FilterCommandV1 {
            kind: CommandKind::Resync as u8,
            ..FilterCommandV1::default()
        });
        c.on_filter_command(&command(1, 10.0, 20_000_000));
        let cmd = c.tick(60_000_000);
        assert_eq!(cmd.flags & WheelCmdV1::RESYNC, WheelCmdV1::RESYNC);
        assert_eq!((cmd.epoch, cmd.resync_reason), (1, 6));
        assert_eq!(cmd.flags & WheelCmdV1::STOP, WheelCmdV1::STOP, "{cmd:?}");
    }
}
