//! The remote site's control policy, what the `control` service runs every T_r: the
//! [`Controller`] of the architecture (path generator, path follower, obstacle guard, epochs)
//! fed with the filter's releases, the freshness of its inputs, and the robot's rate limits on
//! the wheel command.
//!
//! - No usable posture (never measured, quality 0, not finite, or older than the pose
//!   timeout): the robot is held, the controller does not run and its path stays untouched.
//! - A range reading marked invalid, or not finite, is an obstacle at the sensor (0 cm): never
//!   drive into doubt. Without fresh ranges the guard assumes the worst (0 cm everywhere);
//!   without a guard they are unused.
//! - A command whose twist is not finite is never executed (counted).
//! - The tick that starts a new epoch halts the wheels at once.

use super::{RemoteParams, TickReport};
use crate::control::{Available, ControlOutput, Controller, LinkSilence};
use crate::env::{N_SENSORS, Ranges};
use crate::kinematics::{Pose, Twist, WheelSpeeds};
use crate::robot::{RobotLoop, RobotParams};
use crate::validate::Violations;

/// What a range reads when nothing is in view and the guard is off (cm): the sensors' D_max
/// (Table 4.4).
pub const NOTHING_SEEN_CM: f64 = 40.0;

/// What reaches the controller from the Command Filter (`filter/command`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ControlInput {
    /// A released command, available from its emission.
    Command(Available),
    /// Operator stop `stop_id` (see [`Controller::stop`]): halt, start a new epoch at the
    /// next tick, and hold until a command issued after it.
    Stop { stop_id: u32 },
    /// A new operator session: start a new epoch at the next tick.
    NewSession,
}

/// A posture measurement (`vision/pose`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    pub pose: Pose,
    /// Detection quality 0..=100; 0 is no detection.
    pub quality: u8,
    /// When the frame was captured, on this site's clock.
    pub stamp_ns: i64,
}

/// One reading of the IR range sensors (`robot/ranges`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSample {
    /// Sensor m = −2..=2 in order (cm).
    pub ranges: Ranges,
    /// Bit i set: sensor i's reading is invalid.
    pub invalid: u8,
    pub stamp_ns: i64,
}

impl RangeSample {
    /// The readings the guard may trust: an invalid or non-finite one is an obstacle at the
    /// sensor.
    pub fn trusted(&self) -> Ranges {
        let mut r = self.ranges;
        for (i, x) in r.iter_mut().enumerate() {
            if self.invalid & (1 << i) != 0 || !x.is_finite() {
                *x = 0.0;
            }
        }
        r
    }
}

/// What one control tick decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlTick {
    /// Tick number, from 1.
    pub tick: u64,
    /// The epoch executed after this tick.
    pub epoch: u64,
    /// The newest operator stop executed in this operator session (0: none).
    pub stop_ack: u32,
    /// An operator stop holds the robot.
    pub stop_latched: bool,
    /// The measured posture the tick used and its capture stamp; `None`: no usable posture,
    /// the robot is held and the controller did not run.
    pub pose: Option<(Pose, i64)>,
    /// The controller's decision; `None` without a usable posture.
    pub output: Option<ControlOutput>,
    /// The twist for the wheels: the controller's target through the robot's rate limits and
    /// saturation (zero when held or at a new epoch).
    pub twist: Twist,
    pub wheels: WheelSpeeds,
}

impl ControlTick {
    /// What the feed needs of this tick (what `robot/wheel_cmd` carries to it).
    pub fn report(&self) -> TickReport {
        let (pose, pose_ns) = self.pose.unwrap_or_default();
        let mut r = TickReport {
            epoch: self.epoch,
            stop_ack: self.stop_ack,
            stop_latched: self.stop_latched,
            pose,
            pose_ns,
            started_first: 0,
            started_count: 0,
            safety_stop: false,
            resync: None,
        };
        if let Some(out) = &self.output {
            if let Some(first) = out.started.first() {
                r.started_first = first;
                r.started_count = out.started.len();
            }
            r.safety_stop = out.safety_stop;
            r.resync = out.resync;
        }
        r
    }
}

/// Commands the control part refused before the controller saw them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ControlPartCounters {
    /// Releases with a twist that is not finite.
    pub invalid: u64,
    /// Ticks without a usable posture.
    pub no_pose: u64,
}

/// The control part of the remote site. See the module documentation.
///
/// ```
/// use teleop::control::Available;
/// use teleop::remote::{ControlInput, PoseSample, RemoteControl, RemoteParams};
/// use teleop::{Architecture, Pose, Twist};
///
/// let params = RemoteParams::thesis(Architecture::III);
/// let mut control = RemoteControl::new(&params, Pose::default()).unwrap();
/// let u = Available { index: 0, epoch: 0, after_stop: 0, twist: Twist::new(20.0, 0.0), issue_ns: 0, at_ns: 0 };
/// assert!(control.on_input(&ControlInput::Command(u)));
/// // No posture measured yet: the robot is held.
/// assert_eq!(control.tick(50_000_000).pose, None);
/// control.on_pose(&PoseSample { pose: Pose::default(), quality: 100, stamp_ns: 90_000_000 });
/// let tick = control.tick(100_000_000);
/// assert_eq!(tick.report().started_first, 0);
/// assert_eq!(tick.report().started_count, 1);
/// assert!(tick.twist.v > 0.0 && tick.twist.v <= params.robot.v_max_cm_s);
/// ```
#[derive(Debug, Clone)]
pub struct RemoteControl {
    controller: Controller,
    limiter: RobotLoop,
    robot: RobotParams,
    pose_timeout_ns: i64,
    guard: bool,
    pose: Option<(Pose, i64)>,
    ranges: Option<(Ranges, i64)>,
    tick: u64,
    last_tick_ns: i64,
    counters: ControlPartCounters,
}

impl RemoteControl {
    /// The controller of `params.architecture` with the path starting at `start`.
    pub fn new(params: &RemoteParams, start: Pose) -> Result<Self, Violations> {
        let arch = params.architecture;
        let guard = arch.guard(params.guard);
        let controller = Controller::new(
            arch.execution_mode(),
            params.control,
            &params.robot,
            &params.path,
            guard,
            params.command_period_s,
            start,
        )?;
        let mut v = Violations::new();
        v.range_int(
            "control",
            "pose-timeout-ns",
            params.pose_timeout_ns,
            0,
            i64::MAX / 4,
        );
        v.into_result()?;
        Ok(Self {
            controller,
            limiter: RobotLoop::new(params.robot, start),
            robot: params.robot,
            pose_timeout_ns: params.pose_timeout_ns,
            guard: guard.is_some(),
            pose: None,
            ranges: None,
            tick: 0,
            last_tick_ns: i64::MIN,
            counters: ControlPartCounters::default(),
        })
    }

    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    pub fn counters(&self) -> ControlPartCounters {
        self.counters
    }

    /// Where the path of the next accepted command starts (path following).
    pub fn path_start(&self) -> Pose {
        self.controller.path_end()
    }

    /// See [`Controller::start_unsynchronised`].
    pub fn start_unsynchronised(&mut self, epoch: u64) {
        self.controller.start_unsynchronised(epoch);
    }

    /// See [`Controller::set_link_silence`].
    pub fn set_link_silence(&mut self, policy: LinkSilence) {
        self.controller.set_link_silence(policy);
    }

    /// The operator was heard at `at_ns` (see [`Controller::heard`]).
    pub fn heard(&mut self, at_ns: i64) {
        self.controller.heard(at_ns);
    }

    /// A release of the filter, a stop or a new session. Returns whether it was accepted (a
    /// stop and a new session always are).
    pub fn on_input(&mut self, input: &ControlInput) -> bool {
        match *input {
            ControlInput::Stop { stop_id } => {
                self.controller.stop(stop_id);
                true
            }
            ControlInput::NewSession => {
                self.controller.new_session();
                true
            }
            ControlInput::Command(c) => {
                if !c.twist.is_finite() {
                    self.counters.invalid += 1;
                    return false;
                }
                self.controller.command(c)
            }
        }
    }

    /// The latest posture measurement; one without a detection or not finite is ignored.
    pub fn on_pose(&mut self, p: &PoseSample) {
        if p.quality > 0 && p.pose.is_finite() {
            self.pose = Some((p.pose, p.stamp_ns));
        }
    }

    /// The latest range reading.
    pub fn on_ranges(&mut self, r: &RangeSample) {
        self.ranges = Some((r.trusted(), r.stamp_ns));
    }

    /// One tick at `now_ns`, which never goes back.
    pub fn tick(&mut self, now_ns: i64) -> ControlTick {
        assert!(
            now_ns >= self.last_tick_ns,
            "control tick at {now_ns} ns after one at {} ns",
            self.last_tick_ns
        );
        self.last_tick_ns = now_ns;
        self.tick += 1;
        let timeout = self.pose_timeout_ns;
        let fresh = |stamp: i64| now_ns.saturating_sub(stamp) <= timeout;
        let Some((pose, pose_ns)) = self.pose.filter(|&(_, s)| fresh(s)) else {
            // No usable pose: hold the robot, leave the path untouched.
            self.counters.no_pose += 1;
            self.limiter.halt();
            return ControlTick {
                tick: self.tick,
                epoch: self.controller.epoch(),
                stop_ack: self.controller.stop_ack(),
                stop_latched: self.controller.stop_latched(),
                pose: None,
                output: None,
                twist: Twist::ZERO,
                wheels: WheelSpeeds::default(),
            };
        };
        let ranges = match self.ranges.filter(|&(_, s)| fresh(s)) {
            Some((r, _)) => r,
            // Without fresh ranges the guard must assume the worst; without a guard they are
            // unused.
            None => [if self.guard { 0.0 } else { NOTHING_SEEN_CM }; N_SENSORS],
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
        let r = &self.robot;
        assert!(
            twist.is_finite()
                && twist.v.abs() <= r.v_max_cm_s
                && twist.omega.abs() <= r.omega_max_rad_s,
            "wheel command {twist:?} beyond the robot's limits"
        );
        ControlTick {
            tick: self.tick,
            epoch: out.epoch,
            stop_ack: out.stop_ack,
            stop_latched: out.stop_latched,
            pose: Some((pose, pose_ns)),
            output: Some(out),
            twist,
            wheels: WheelSpeeds::from_twist(twist, r.wheel_separation_cm),
        }
    }
}
