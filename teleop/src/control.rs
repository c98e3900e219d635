//! The remote robot's execution of commands (spec §7.5, §10, [R-8]): what the control loop does
//! every T_r in each architecture, with the obstacle guard of §9.2 and the safety rules of the
//! link (epochs, stale and missing commands, blocked paths).
//!
//! The same [`Controller`] runs in the deterministic simulation and in the `control` service.
//! It reads no clock: every call gets `now_ns`.
//!
//! Epochs: the remote site owns the epoch. Whenever the path the robot holds can no longer be
//! trusted (an operator stop, a path blocked by an obstacle, a missing or stale command, link
//! silence under `stop-after`) the controller drops everything, restarts the path at the
//! robot's posture, increments the epoch and asks for a re-synchronising feedback. Commands of
//! older epochs are never executed; the operator adopts the new epoch and re-synchronises its
//! virtual robot to the reported posture. Epochs are 64 bits and only ever grow.
//!
//! The stop that always arrives: an operator stop halts the robot at the next tick and is
//! latched: no command runs until one arrives that the operator issued after that stop
//! ([`Available::after_stop`]), i.e. until the operator drives again explicitly. The operator
//! numbers its stops and resends one until the robot acknowledges it
//! ([`ControlOutput::stop_ack`]); a resent stop the robot has already executed changes nothing.
//!
//! Link silence ([`LinkSilence`]): by default the robot finishes the path it received and
//! stops (Δs → 0, the thesis's behaviour); with `StopAfter` it stops once nothing has been
//! heard from the operator for that long.

use crate::env::Ranges;
use crate::kinematics::{Pose, Twist};
use crate::path::{FollowMode, PathParams, PathTracker};
use crate::robot::RobotParams;
use crate::supervisor::{ObstacleGuard, ObstacleGuardParams};
use crate::time::s_to_ns;
use crate::validate::Violations;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// How the robot executes the commands it receives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExecutionMode {
    /// Architectures direct and I: apply each command when it arrives, hold it until the next.
    HoldOnArrival,
    /// Architecture II: run each filter output for exactly T from its emission; stop when
    /// starved [R-8].
    FixedWindow,
    /// Architectures III and final: Path Generator and uni-vector Path Follower (§8).
    PathFollowing,
}

/// Why the controller dropped its commands and started a new epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResyncReason {
    /// An operator stop (it bypasses the command queue).
    OperatorStop,
    /// The obstacle guard held the robot while path remained, for `blocked-after-s`.
    Blocked,
    /// A command index was skipped: the path would continue from the wrong place.
    MissingCommand,
    /// A command was older than `max-command-age-s` when it became available.
    StaleCommand,
    /// The controller (re)started: whatever the operator believes about the path is void.
    Startup,
    /// A new operator session (an operator that connects or reconnects, or a restarted
    /// gateway): its virtual robot must start from where the real one is now, not from where
    /// the epoch began. Our choice; the thesis has one session.
    NewSession,
    /// Nothing was heard from the operator for the `stop-after` time of [`LinkSilence`].
    LinkSilence,
}

/// What the robot does when the link falls silent (`[control] on-link-silence`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LinkSilence {
    /// Finish the path received, then stop (Δs → 0): the thesis's behaviour.
    #[default]
    FinishPath,
    /// Stop (a new epoch at the robot's posture) once nothing has been heard for this long.
    StopAfter { after_ns: i64 },
}

/// Controller parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ControlParams {
    /// How long the obstacle guard's stop may hold the robot while path remains before the path
    /// is declared blocked and dropped (s) [A-11: our choice; the thesis has no such rule].
    pub blocked_after_s: f64,
    /// A command older than this (issue to availability, s) is not executed and starts a new
    /// epoch; 0 disables the rule.
    pub max_command_age_s: f64,
    /// Restart the path when a command index is skipped (path following only).
    pub resync_on_gap: bool,
}

impl Default for ControlParams {
    fn default() -> Self {
        Self {
            blocked_after_s: 1.0,
            max_command_age_s: 0.0,
            resync_on_gap: true,
        }
    }
}

impl ControlParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "blocked-after-s", self.blocked_after_s, 0.05, 600.0);
        v.range(
            prefix,
            "max-command-age-s",
            self.max_command_age_s,
            0.0,
            3_600.0,
        );
    }
}

/// A command as it becomes available to the controller: on arrival (hold-on-arrival) or when
/// the Command Filter emits it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Available {
    pub index: u32,
    pub epoch: u64,
    /// The newest operator stop the operator issued before this command (0: none): a command
    /// issued after the latched stop releases it.
    pub after_stop: u32,
    pub twist: Twist,
    /// The operator's issue time on this site's clock (for the age rule).
    pub issue_ns: i64,
    /// When it became available.
    pub at_ns: i64,
}

/// The commands that started in one tick: `len` consecutive indices from `first`, in order.
///
/// One run of consecutive indices is what the wheel command carries (`started_first`,
/// `started_count`) and what the path follower produces (a path passes its commands in order).
/// In the modes with a waiting queue, a command after a missing index waits for the next tick,
/// so that no index that never arrived is reported as started. There is no capacity: however many
/// commands start at once (after a long link cut), each one is reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Started {
    first: u32,
    len: u32,
}

impl Started {
    /// Appends `k`, which must continue the run (see [`Started::continues`]).
    fn push(&mut self, k: u32) {
        assert!(self.continues(k), "command {k} does not continue {self:?}");
        if self.len == 0 {
            self.first = k;
        }
        self.len += 1;
    }

    /// The run `first..=last` (path following).
    fn span(first: u32, last: u32) -> Self {
        assert!(
            first <= last,
            "command span {first}..={last} runs backwards"
        );
        Self {
            first,
            len: last - first + 1,
        }
    }

    /// True when `k` would continue the run.
    fn continues(&self, k: u32) -> bool {
        self.len == 0 || self.first.checked_add(self.len) == Some(k)
    }

    /// The first index of the run.
    pub fn first(&self) -> Option<u32> {
        (self.len > 0).then_some(self.first)
    }

    /// The last index of the run: the command the robot executes after this tick.
    pub fn last(&self) -> Option<u32> {
        (self.len > 0).then(|| self.first + (self.len - 1))
    }

    /// Number of commands that started.
    pub fn len(&self) -> u32 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Every index that started, in order.
    pub fn iter(&self) -> impl Iterator<Item = u32> + use<> {
        let (first, len) = (self.first, self.len);
        (0..len).map(move |i| first + i)
    }
}

/// What one tick decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// The twist asked of the robot, before the robot loop's rate limits.
    pub target: Twist,
    /// Forward speed cap from the obstacle guard (∞ when inactive).
    pub forward_cap_cm_s: f64,
    /// Commands that started this tick: send feedback (k, P_r, d_r) for each [R-1].
    pub started: Started,
    /// The command being executed (or whose path segment is active).
    pub active: Option<u32>,
    /// Path follower's lateral error (0 when not following a path).
    pub lateral_error_cm: f64,
    /// Set when this tick started a new epoch: send a re-synchronising feedback with the
    /// robot's posture and the new epoch.
    pub resync: Option<ResyncReason>,
    pub epoch: u64,
    /// An operator stop holds the robot.
    pub stop_latched: bool,
    /// The newest operator stop executed in this operator session (0: none): the
    /// acknowledgement the operator waits for.
    pub stop_ack: u32,
    /// The guard's hard stop is active.
    pub safety_stop: bool,
    /// The guard's speed limit U_l is active.
    pub speed_limited: bool,
}

/// Counters for health reporting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct ControlCounters {
    pub started: u64,
    pub stale_epoch: u64,
    pub too_old: u64,
    pub gaps: u64,
    pub blocked: u64,
    pub stops: u64,
    /// Stops resent by the operator that had already been executed.
    pub repeated_stops: u64,
    /// Commands refused because a stop was latched and they were issued before it.
    pub held_by_stop: u64,
    /// Times the robot stopped for link silence.
    pub silence_stops: u64,
    pub path_full: u64,
    pub out_of_order: u64,
}

/// The remote robot's command execution. See the module documentation.
///
/// ```
/// use teleop::control::{Available, ControlParams, Controller, ExecutionMode, ResyncReason};
/// use teleop::path::PathParams;
/// use teleop::{Pose, RobotParams, Twist};
///
/// const TR: i64 = 50_000_000;
/// let robot = RobotParams::table_4_4();
/// let mut c = Controller::new(
///     ExecutionMode::FixedWindow, ControlParams::default(), &robot, &PathParams::default(),
///     None, 0.4, Pose::default(),
/// )
/// .unwrap();
/// let u = Available { index: 0, epoch: 0, after_stop: 0, twist: Twist::new(10.0, 0.0), issue_ns: 0, at_ns: 0 };
/// assert!(c.command(u));
/// let clear = [40.0; 5];
/// // Architecture II runs each command for exactly T = 8 T_r from its emission [R-8].
/// let moving = (0..12)
///     .filter(|&s| c.tick(s * TR, Pose::default(), &clear, robot.v_max_cm_s).target.v > 0.0)
///     .count();
/// assert_eq!(moving, 8);
/// // Operator stop 1 drops everything and starts a new epoch at the next tick.
/// c.stop(1);
/// let out = c.tick(12 * TR, Pose::default(), &clear, robot.v_max_cm_s);
/// assert_eq!((out.resync, out.epoch), (Some(ResyncReason::OperatorStop), 1));
/// assert!(!c.command(u), "epoch 0 is void");
/// ```
#[derive(Debug, Clone)]
pub struct Controller {
    mode: ExecutionMode,
    params: ControlParams,
    period_ns: i64,
    command_period_ns: i64,
    tracker: PathTracker,
    guard: Option<ObstacleGuard>,
    epoch: u64,
    /// The newest stop executed in this operator session, and whether it still holds.
    stop_ack: u32,
    stop_latched: bool,
    silence: LinkSilence,
    /// When the operator was last heard (`None`: not yet).
    heard_ns: Option<i64>,
    /// The silence rule fired for the current silence.
    silence_stopped: bool,
    /// Last index accepted in this epoch.
    last_index: Option<u32>,
    /// Commands available but not yet started (hold-on-arrival and fixed window).
    waiting: VecDeque<Available>,
    /// The command being executed: (index, twist, end of its window for fixed window).
    current: Option<(u32, Twist, i64)>,
    blocked_ticks: u32,
    pending_resync: Option<ResyncReason>,
    counters: ControlCounters,
    /// The last tick's time: time never goes back.
    last_tick_ns: i64,
}

impl Controller {
    /// `guard: None` runs without the obstacle guard (architectures without sensors).
    pub fn new(
        mode: ExecutionMode,
        params: ControlParams,
        robot: &RobotParams,
        path: &PathParams,
        guard: Option<ObstacleGuardParams>,
        command_period_s: f64,
        start: Pose,
    ) -> Result<Self, Violations> {
        let mut v = Violations::new();
        params.validate("control", &mut v);
        robot.validate("robot", &mut v);
        path.validate("path", &mut v);
        v.into_result()?;
        let guard = guard.map(ObstacleGuard::new).transpose()?;
        Ok(Self {
            mode,
            params,
            period_ns: s_to_ns(robot.period_s),
            command_period_ns: s_to_ns(command_period_s),
            tracker: PathTracker::new(path, robot, command_period_s, start),
            guard,
            epoch: 0,
            stop_ack: 0,
            stop_latched: false,
            silence: LinkSilence::FinishPath,
            heard_ns: None,
            silence_stopped: false,
            last_index: None,
            waiting: VecDeque::with_capacity(1024),
            current: None,
            blocked_ticks: 0,
            pending_resync: None,
            counters: ControlCounters::default(),
            last_tick_ns: i64::MIN,
        })
    }

    pub fn mode(&self) -> ExecutionMode {
        self.mode
    }

    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The policy for link silence (default [`LinkSilence::FinishPath`]).
    pub fn set_link_silence(&mut self, policy: LinkSilence) {
        self.silence = policy;
    }

    pub fn link_silence(&self) -> LinkSilence {
        self.silence
    }

    /// The operator was heard at `at_ns` (an authentic datagram of any kind reached the
    /// robot): the silence rule counts from the latest.
    pub fn heard(&mut self, at_ns: i64) {
        if self.heard_ns.is_none_or(|t| at_ns > t) {
            self.heard_ns = Some(at_ns);
            self.silence_stopped = false;
        }
    }

    /// Whether an operator stop holds the robot.
    pub fn stop_latched(&self) -> bool {
        self.stop_latched
    }

    /// The newest operator stop executed in this operator session.
    pub fn stop_ack(&self) -> u32 {
        self.stop_ack
    }

    pub fn counters(&self) -> ControlCounters {
        self.counters
    }

    pub fn tracker(&self) -> &PathTracker {
        &self.tracker
    }

    /// True when the controller has nothing to execute (the robot should be at rest).
    pub fn idle(&self) -> bool {
        match self.mode {
            ExecutionMode::HoldOnArrival => self.waiting.is_empty(),
            ExecutionMode::FixedWindow => self.waiting.is_empty() && self.current.is_none(),
            ExecutionMode::PathFollowing => {
                self.tracker.generator().pending_len() == 0 && self.current.is_none()
            }
        }
    }

    /// The start vertex of the next command's path (path following), for metrics.
    pub fn path_end(&self) -> Pose {
        self.tracker.generator().end_pose()
    }

    /// A command became available. Returns false when it was not accepted.
    ///
    /// Contract (asserted): the twist is finite; the caller refuses one that is not (the
    /// remote site's control part counts it).
    pub fn command(&mut self, c: Available) -> bool {
        assert!(
            c.twist.is_finite(),
            "command {} with twist {:?}",
            c.index,
            c.twist
        );
        if c.epoch < self.epoch {
            self.counters.stale_epoch += 1;
            return false;
        }
        if c.epoch > self.epoch {
            // Only this site starts epochs; a newer one is a protocol error of the peer.
            self.counters.stale_epoch += 1;
            return false;
        }
        if self.stop_latched {
            if c.after_stop < self.stop_ack {
                // Issued before the operator's stop: the stop holds.
                self.counters.held_by_stop += 1;
                return false;
            }
            // The operator drives again, explicitly, after the stop.
            self.stop_latched = false;
        }
        if let Some(last) = self.last_index
            && c.index <= last
        {
            self.counters.out_of_order += 1;
            return false;
        }
        if self.params.max_command_age_s > 0.0
            && c.at_ns - c.issue_ns > s_to_ns(self.params.max_command_age_s)
        {
            self.counters.too_old += 1;
            self.request_resync(ResyncReason::StaleCommand);
            return false;
        }
        let gap = self.last_index.is_some_and(|last| c.index > last + 1);
        if gap && self.mode == ExecutionMode::PathFollowing && self.params.resync_on_gap {
            self.counters.gaps += 1;
            self.request_resync(ResyncReason::MissingCommand);
            return false;
        }
        self.last_index = Some(c.index);
        match self.mode {
            ExecutionMode::HoldOnArrival | ExecutionMode::FixedWindow => {
                if self.waiting.len() == self.waiting.capacity() {
                    self.waiting.pop_front();
                }
                self.waiting.push_back(c);
                true
            }
            ExecutionMode::PathFollowing => match self.tracker.push(c.index, c.twist) {
                Ok(()) => true,
                Err(_) => {
                    self.counters.path_full += 1;
                    false
                }
            },
        }
    }

    /// Starts counting epochs at `epoch` and announces a new epoch at the first tick, at the
    /// measured posture. A restarted control process uses this with an epoch taken from the
    /// monotonic clock in ms (64 bits), so that its epochs are newer than any its predecessor
    /// issued: that one started earlier and started at most one epoch per tick, and a tick is
    /// at least 1 ms.
    pub fn start_unsynchronised(&mut self, epoch: u64) {
        assert!(epoch >= self.epoch, "epochs never go back");
        self.epoch = epoch;
        self.request_resync(ResyncReason::Startup);
    }

    /// Operator stop `stop_id` (1, 2, … per operator session; 0 for an unnumbered stop, which
    /// always executes): halt at the next tick, start a new epoch, and hold the robot until a
    /// command issued after this stop arrives. A stop already executed (a resend) changes
    /// nothing.
    pub fn stop(&mut self, stop_id: u32) {
        if stop_id != 0 && stop_id <= self.stop_ack {
            self.counters.repeated_stops += 1;
            return;
        }
        self.counters.stops += 1;
        // An unnumbered stop (another operator's, or a tool's) leaves the driver's numbering.
        if stop_id != 0 {
            self.stop_ack = stop_id;
        }
        self.stop_latched = true;
        self.request_resync(ResyncReason::OperatorStop);
    }

    /// A new operator session began: start a new epoch at the next tick, announced at the
    /// posture measured then. The new operator learns the epoch from that announcement, which
    /// every service is up to relay (an earlier one may have been published before the relay
    /// subscribed), and nothing of an earlier session's epoch can run for it. Its stops are
    /// numbered afresh; a stop latched by the previous session is released (the new session
    /// starts from the robot at rest, and drives from its own first command).
    pub fn new_session(&mut self) {
        self.stop_ack = 0;
        self.stop_latched = false;
        self.request_resync(ResyncReason::NewSession);
    }

    fn request_resync(&mut self, reason: ResyncReason) {
        // The first reason wins until the tick carries it out.
        self.pending_resync.get_or_insert(reason);
    }

    fn resync(&mut self, at: Pose) {
        self.tracker.reset(at);
        self.waiting.clear();
        self.current = None;
        self.last_index = None;
        self.blocked_ticks = 0;
        // 2⁶⁴ epochs cannot be started (one per tick at most); the assert documents it.
        self.epoch = self.epoch.checked_add(1).expect("epochs exhausted");
    }

    /// The waiting command that may start now: due, and continuing the run that started this
    /// tick (a command after a missing index waits for the next tick; see [`Started`]).
    fn next_due(&self, now_ns: i64, started: &Started) -> Option<Available> {
        self.waiting
            .front()
            .copied()
            .filter(|c| c.at_ns <= now_ns && started.continues(c.index))
    }

    /// One control tick at `now_ns` with the measured posture and ranges.
    ///
    /// Contract (asserted, in release builds too): `now_ns` never goes back, no range is NaN
    /// (the caller turns an invalid reading into an obstacle at the sensor), `v_max_cm_s` is
    /// positive and finite, and the target is finite. A posture that is not finite is an
    /// operating condition: the path follower stands still.
    pub fn tick(
        &mut self,
        now_ns: i64,
        measured: Pose,
        ranges: &Ranges,
        v_max_cm_s: f64,
    ) -> ControlOutput {
        assert!(
            now_ns >= self.last_tick_ns,
            "controller tick at {now_ns} ns after one at {} ns",
            self.last_tick_ns
        );
        assert!(
            !ranges.iter().any(|r| r.is_nan()),
            "range readings {ranges:?} hold NaN"
        );
        assert!(
            v_max_cm_s.is_finite() && v_max_cm_s > 0.0,
            "v_max = {v_max_cm_s} cm/s"
        );
        self.last_tick_ns = now_ns;
        let out = self.decide(now_ns, measured, ranges, v_max_cm_s);
        assert!(out.target.is_finite(), "controller target {:?}", out.target);
        out
    }

    fn decide(
        &mut self,
        now_ns: i64,
        measured: Pose,
        ranges: &Ranges,
        v_max_cm_s: f64,
    ) -> ControlOutput {
        let (cap, safety_stop, speed_limited) = match &self.guard {
            Some(g) => {
                let cap = g.forward_cap_cm_s(ranges, v_max_cm_s);
                (cap, cap <= 0.0, cap.is_finite() && cap > 0.0)
            }
            None => (f64::INFINITY, false, false),
        };
        let mut out = ControlOutput {
            target: Twist::ZERO,
            forward_cap_cm_s: cap,
            started: Started::default(),
            active: None,
            lateral_error_cm: 0.0,
            resync: None,
            epoch: self.epoch,
            stop_latched: self.stop_latched,
            stop_ack: self.stop_ack,
            safety_stop,
            speed_limited,
        };
        if let LinkSilence::StopAfter { after_ns } = self.silence
            && let Some(heard) = self.heard_ns
            && !self.silence_stopped
            && now_ns.saturating_sub(heard) >= after_ns
        {
            self.silence_stopped = true;
            self.counters.silence_stops += 1;
            self.request_resync(ResyncReason::LinkSilence);
        }
        if let Some(reason) = self.pending_resync.take() {
            self.resync(measured);
            out.resync = Some(reason);
            out.epoch = self.epoch;
            return out;
        }
        let wants_forward;
        match self.mode {
            ExecutionMode::HoldOnArrival => {
                while let Some(c) = self.next_due(now_ns, &out.started) {
                    self.waiting.pop_front();
                    out.started.push(c.index);
                    self.current = Some((c.index, c.twist, i64::MAX));
                }
                if let Some((k, t, _)) = self.current {
                    out.target = t;
                    out.active = Some(k);
                }
                wants_forward = out.target.v > 0.0;
            }
            ExecutionMode::FixedWindow => {
                while let Some(c) = self.next_due(now_ns, &out.started) {
                    self.waiting.pop_front();
                    out.started.push(c.index);
                    self.current = Some((c.index, c.twist, c.at_ns + self.command_period_ns));
                }
                if self.current.is_some_and(|(_, _, end)| now_ns >= end) {
                    self.current = None;
                }
                if let Some((k, t, _)) = self.current {
                    out.target = t;
                    out.active = Some(k);
                }
                wants_forward = out.target.v > 0.0;
            }
            ExecutionMode::PathFollowing => {
                let f = self.tracker.step(measured, cap);
                if let Some(span) = f.started_commands {
                    out.started = Started::span(span.first, span.last);
                }
                out.target = f.target;
                out.active = f.active_command;
                out.lateral_error_cm = f.lateral_error_cm;
                wants_forward = f.mode == FollowMode::Line && f.remaining_cm > 1.0;
            }
        }
        self.counters.started += u64::from(out.started.len());
        if !out.safety_stop {
            out.target.v = out.target.v.min(cap);
        }
        // A guard stop that holds the robot while it still has somewhere to go blocks the path.
        if safety_stop && wants_forward {
            self.blocked_ticks += 1;
            if self.blocked_ticks as i64 * self.period_ns >= s_to_ns(self.params.blocked_after_s) {
                self.counters.blocked += 1;
                self.request_resync(ResyncReason::Blocked);
            }
        } else {
            self.blocked_ticks = 0;
        }
        if safety_stop {
            out.target.v = out.target.v.min(0.0);
        }
        if self.stop_latched {
            // Nothing can be queued while a stop holds (commands are refused), but the
            // assertion keeps the invariant where it matters: a latched stop never moves.
            assert!(
                out.started.is_empty(),
                "a command started under a latched stop"
            );
            out.target = Twist::ZERO;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::N_SENSORS;

    const CLEAR: Ranges = [40.0; N_SENSORS];
    const TR: i64 = 50_000_000;
    const T: i64 = 400_000_000;

    fn controller(mode: ExecutionMode, guard: bool) -> Controller {
        Controller::new(
            mode,
            ControlParams::default(),
            &RobotParams::table_4_4(),
            &PathParams::default(),
            guard.then(ObstacleGuardParams::default),
            0.4,
            Pose::default(),
        )
        .unwrap()
    }

    fn cmd(index: u32, v: f64, at_ns: i64) -> Available {
        Available {
            index,
            epoch: 0,
            after_stop: 0,
            twist: Twist::new(v, 0.0),
            issue_ns: index as i64 * T,
            at_ns,
        }
    }

    #[test]
    fn hold_on_arrival_applies_the_latest_arrival_and_holds_it() {
        let mut c = controller(ExecutionMode::HoldOnArrival, false);
        c.command(cmd(0, 10.0, 5));
        c.command(cmd(1, 20.0, 6));
        let out = c.tick(TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(out.started.iter().collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(out.target.v, 20.0);
        let later = c.tick(100 * TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(later.target.v, 20.0);
        assert!(later.started.is_empty());
    }

    /// Issue 14, finding 10: after a long link cut far more than 32 commands arrive in one tick;
    /// every one of them is reported as started (feedback for each), the last one drives.
    #[test]
    fn a_burst_of_arrivals_reports_every_start_and_drives_the_last() {
        for mode in [ExecutionMode::HoldOnArrival, ExecutionMode::FixedWindow] {
            let mut c = controller(mode, false);
            for k in 0..100 {
                assert!(c.command(cmd(k, 1.0 + k as f64 / 10.0, 5)));
            }
            let out = c.tick(TR, Pose::default(), &CLEAR, 30.0);
            assert_eq!(
                out.started.iter().collect::<Vec<_>>(),
                (0..100).collect::<Vec<_>>(),
                "{mode:?}"
            );
            assert_eq!(out.active, Some(99), "{mode:?}");
            assert_eq!(out.target.v, 1.0 + 99.0 / 10.0, "{mode:?}");
            assert_eq!(c.counters().started, 100, "{mode:?}");
        }
    }

    /// Zero-length commands (the operator standing still) are all passed in one tick.
    #[test]
    fn path_following_reports_every_zero_length_command_passed_in_one_tick() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        for k in 0..60 {
            assert!(c.command(cmd(k, 0.0, 0)));
        }
        assert!(c.command(cmd(60, 20.0, 0)));
        let out = c.tick(TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(out.started.first(), Some(0));
        assert_eq!(out.started.last(), Some(out.active.unwrap()));
        assert!(out.started.len() > 32, "{:?}", out.started);
        assert_eq!(c.counters().started, u64::from(out.started.len()));
    }

    /// A command after a missing index is not reported in the same run: it starts at the next
    /// tick, so no index that never arrived is claimed as started.
    #[test]
    fn a_missing_index_splits_the_starts_over_two_ticks() {
        let mut c = controller(ExecutionMode::HoldOnArrival, false);
        for k in [0, 1, 2, 4, 5] {
            assert!(c.command(cmd(k, 10.0 + k as f64, 5)));
        }
        let first = c.tick(TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(first.started.iter().collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(first.active, Some(2));
        let second = c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(second.started.iter().collect::<Vec<_>>(), vec![4, 5]);
        assert_eq!(second.active, Some(5));
        assert!(
            c.tick(3 * TR, Pose::default(), &CLEAR, 30.0)
                .started
                .is_empty()
        );
    }

    #[test]
    fn fixed_window_runs_each_command_for_exactly_t_then_stops() {
        let mut c = controller(ExecutionMode::FixedWindow, false);
        c.command(cmd(0, 10.0, 0));
        let mut moving = 0;
        for s in 0..20 {
            if c.tick(s * TR, Pose::default(), &CLEAR, 30.0).target.v > 0.0 {
                moving += 1;
            }
        }
        assert_eq!(moving, 8, "T / T_r ticks");
    }

    #[test]
    fn older_epoch_and_repeated_indices_are_not_executed() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        assert!(c.command(cmd(0, 10.0, 0)));
        assert!(!c.command(cmd(0, 10.0, 0)));
        c.stop(1);
        let out = c.tick(TR, Pose::new(1.0, 2.0, 0.0), &CLEAR, 30.0);
        assert_eq!(out.resync, Some(ResyncReason::OperatorStop));
        assert_eq!(out.epoch, 1);
        assert!(!c.command(cmd(1, 10.0, 2 * TR)), "epoch 0 after the stop");
        let mut fresh = cmd(5, 10.0, 2 * TR);
        fresh.epoch = 1;
        fresh.after_stop = 1;
        assert!(c.command(fresh), "a new epoch starts with any index");
        assert_eq!(c.counters().stale_epoch, 1);
    }

    #[test]
    fn missing_command_restarts_the_path() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.command(cmd(0, 10.0, 0));
        assert!(!c.command(cmd(2, 10.0, T)));
        let out = c.tick(TR, Pose::new(3.0, 0.0, 0.0), &CLEAR, 30.0);
        assert_eq!(out.resync, Some(ResyncReason::MissingCommand));
        assert_eq!(c.path_end(), Pose::new(3.0, 0.0, 0.0));
    }

    #[test]
    fn stale_command_is_refused_and_reported() {
        let mut c = Controller::new(
            ExecutionMode::PathFollowing,
            ControlParams {
                max_command_age_s: 1.0,
                ..ControlParams::default()
            },
            &RobotParams::table_4_4(),
            &PathParams::default(),
            None,
            0.4,
            Pose::default(),
        )
        .unwrap();
        assert!(!c.command(Available {
            index: 0,
            epoch: 0,
            after_stop: 0,
            twist: Twist::new(10.0, 0.0),
            issue_ns: 0,
            at_ns: 2 * 1_000_000_000
        }));
        assert_eq!(
            c.tick(TR, Pose::default(), &CLEAR, 30.0).resync,
            Some(ResyncReason::StaleCommand)
        );
    }

    #[test]
    fn guard_stop_blocks_the_path_after_the_timeout() {
        let mut c = controller(ExecutionMode::PathFollowing, true);
        for k in 0..10 {
            c.command(cmd(k, 20.0, 0));
        }
        let wall = [3.0; N_SENSORS];
        let mut resync_at = None;
        for s in 0..40 {
            let out = c.tick(s * TR, Pose::default(), &wall, 30.0);
            assert!(
                out.target.v <= 0.0,
                "never forward into an obstacle closer than the stop distance"
            );
            if out.resync.is_some() {
                resync_at = Some(s);
                break;
            }
        }
        // 1 s of blocked ticks, then the resync tick.
        assert_eq!(resync_at, Some(20));
        assert_eq!(c.epoch(), 1);
        assert!(c.idle());
    }

    #[test]
    fn unsynchronised_start_announces_an_epoch_at_the_measured_posture() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.start_unsynchronised(1000);
        assert!(
            !c.command(cmd(0, 10.0, 0)),
            "nothing runs before the announcement"
        );
        let here = Pose::new(12.0, 34.0, 1.0);
        let out = c.tick(TR, here, &CLEAR, 30.0);
        assert_eq!((out.resync, out.epoch), (Some(ResyncReason::Startup), 1001));
        assert_eq!(c.path_end(), here);
    }

    #[test]
    fn a_new_session_starts_an_epoch_at_the_posture_then() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        assert!(c.command(cmd(0, 10.0, 0)));
        c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        c.new_session();
        let here = Pose::new(5.0, 6.0, 0.5);
        let out = c.tick(3 * TR, here, &CLEAR, 30.0);
        assert_eq!((out.resync, out.epoch), (Some(ResyncReason::NewSession), 1));
        assert_eq!(c.path_end(), here);
        assert!(!c.command(cmd(1, 10.0, 0)), "the old epoch is void");
    }

    #[test]
    fn a_stop_is_latched_until_a_command_issued_after_it_and_a_resend_changes_nothing() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        assert!(c.command(cmd(0, 20.0, 0)));
        c.tick(TR, Pose::default(), &CLEAR, 30.0);
        c.stop(1);
        let out = c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(
            (out.resync, out.epoch),
            (Some(ResyncReason::OperatorStop), 1)
        );
        assert!(out.stop_latched);
        assert_eq!(out.stop_ack, 1);
        assert_eq!(out.target, Twist::ZERO);
        // The resend of stop 1 arrives later: no new epoch, still acknowledged.
        c.stop(1);
        let out = c.tick(3 * TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!((out.resync, out.epoch, out.stop_ack), (None, 1, 1));
        assert_eq!(c.counters().repeated_stops, 1);
        // A command of the new epoch issued before the stop (after_stop 0) does not move it.
        let mut before = cmd(1, 20.0, 4 * TR);
        before.epoch = 1;
        assert!(!c.command(before));
        assert_eq!(c.counters().held_by_stop, 1);
        for k in 4..10 {
            let out = c.tick(k * TR, Pose::default(), &CLEAR, 30.0);
            assert_eq!(out.target, Twist::ZERO, "tick {k}");
            assert!(out.stop_latched);
        }
        // The operator drives again: a command issued after stop 1.
        let mut after = cmd(2, 20.0, 10 * TR);
        after.epoch = 1;
        after.after_stop = 1;
        assert!(c.command(after));
        assert!(!c.stop_latched());
        let out = c.tick(11 * TR, Pose::default(), &CLEAR, 30.0);
        assert!(out.target.v > 0.0);
        // Stop 2 is new.
        c.stop(2);
        assert_eq!(c.tick(12 * TR, Pose::default(), &CLEAR, 30.0).epoch, 2);
    }

    #[test]
    fn a_new_session_numbers_stops_afresh_and_releases_the_latch() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.stop(5);
        c.tick(TR, Pose::default(), &CLEAR, 30.0);
        c.new_session();
        let out = c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        assert_eq!(out.resync, Some(ResyncReason::NewSession));
        assert!(!out.stop_latched);
        c.stop(1);
        assert_eq!(
            c.tick(3 * TR, Pose::default(), &CLEAR, 30.0).resync,
            Some(ResyncReason::OperatorStop),
            "the new session's stop 1 is not the old session's"
        );
    }

    #[test]
    fn link_silence_finishes_the_path_by_default_or_stops_after_the_configured_time() {
        for (policy, expect_stop) in [
            (LinkSilence::FinishPath, None),
            (LinkSilence::StopAfter { after_ns: 10 * TR }, Some(11)),
        ] {
            let mut c = controller(ExecutionMode::PathFollowing, false);
            c.set_link_silence(policy);
            for k in 0..20 {
                c.command(cmd(k, 20.0, 0));
            }
            c.heard(TR);
            let mut stopped_at = None;
            for k in 1..40 {
                let out = c.tick(k * TR, Pose::default(), &CLEAR, 30.0);
                if out.resync == Some(ResyncReason::LinkSilence) {
                    assert!(stopped_at.is_none(), "once per silence");
                    stopped_at = Some(k);
                }
            }
            assert_eq!(stopped_at, expect_stop, "{policy:?}");
        }
        // Heard again: the rule is re-armed.
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.set_link_silence(LinkSilence::StopAfter { after_ns: 2 * TR });
        c.heard(0);
        c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        c.heard(3 * TR);
        assert_eq!(c.tick(4 * TR, Pose::default(), &CLEAR, 30.0).resync, None);
        assert_eq!(
            c.tick(5 * TR, Pose::default(), &CLEAR, 30.0).resync,
            Some(ResyncReason::LinkSilence)
        );
        assert_eq!(c.counters().silence_stops, 2);
    }

    #[test]
    fn epochs_are_64_bits_and_cross_the_old_32_bit_boundary() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.start_unsynchronised(u64::from(u32::MAX));
        assert_eq!(c.tick(TR, Pose::default(), &CLEAR, 30.0).epoch, 1 << 32);
        let mut next = cmd(0, 10.0, 2 * TR);
        next.epoch = 1 << 32;
        assert!(c.command(next));
    }

    #[test]
    fn guard_limits_speed_near_obstacles_in_every_mode() {
        for mode in [ExecutionMode::HoldOnArrival, ExecutionMode::FixedWindow] {
            let mut c = controller(mode, true);
            c.command(cmd(0, 30.0, 0));
            let near = [15.0; N_SENSORS];
            let out = c.tick(TR, Pose::default(), &near, 30.0);
            assert_eq!(out.target.v, 10.0);
            assert!(out.speed_limited);
        }
    }

    // The step contract: a bug in the caller stops the program, in release builds too.

    #[test]
    #[should_panic(expected = "controller tick at")]
    fn tick_back_in_time_is_a_bug() {
        let mut c = controller(ExecutionMode::PathFollowing, false);
        c.tick(2 * TR, Pose::default(), &CLEAR, 30.0);
        c.tick(TR, Pose::default(), &CLEAR, 30.0);
    }

    #[test]
    #[should_panic(expected = "hold NaN")]
    fn nan_range_reading_is_a_bug_of_the_caller() {
        let mut c = controller(ExecutionMode::PathFollowing, true);
        let mut r = CLEAR;
        r[2] = f64::NAN;
        c.tick(TR, Pose::default(), &r, 30.0);
    }

    #[test]
    #[should_panic(expected = "with twist")]
    fn non_finite_command_is_a_bug_of_the_caller() {
        let mut c = controller(ExecutionMode::HoldOnArrival, false);
        c.command(cmd(0, f64::INFINITY, 0));
    }
}
