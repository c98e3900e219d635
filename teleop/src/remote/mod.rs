//! The remote site (spec §7–9, §10): the robot PC's whole policy, the mirror of
//! [`crate::local::LocalSite`]. What arrives from the operator passes the epoch gate and the
//! Command Filter, the controller executes it every T_r (path generator, path follower,
//! obstacle guard, epochs and their resync reasons, pose freshness, invalid ranges), and the
//! feed reports every command start and every new epoch back.
//!
//! On the robot PC these parts are separate processes, so [`RemoteSite`] is made of the four
//! parts each of them owns: [`EpochGate`] (`gateway`), [`RemoteFilter`] (`command-filter`),
//! [`RemoteControl`] (`control`) and [`RemoteFeed`] (`supervisor-feed`); the services only
//! convert between their `ipc-types` messages and these types. The deterministic simulation
//! owns all four in one [`RemoteSite`], which wires them as the topics do, so what the
//! simulation shows is what the robot runs.
//!
//! It reads no clock and does no I/O: every call gets `now_ns`, and what is to be sent comes
//! back as [`RemoteEvent`]s. Nothing allocates after `new`.

mod control;
mod feed;
mod filter;
mod gate;

pub use control::{
    ControlInput, ControlPartCounters, ControlTick, NOTHING_SEEN_CM, PoseSample, RangeSample,
    RemoteControl,
};
pub use feed::{RemoteFeed, RemoteFeedback};
pub use filter::{FilterCounters, FilterOutput, RemoteFilter};
pub use gate::EpochGate;

use crate::arch::Architecture;
use crate::control::{ControlParams, ResyncReason};
use crate::filter::{FilterParams, FilteredCommand};
use crate::kinematics::{Pose, Twist};
use crate::path::PathParams;
use crate::robot::RobotParams;
use crate::scenario::Scenario;
use crate::supervisor::ObstacleGuardParams;
use crate::time::s_to_ns;
use crate::validate::Violations;

/// What arrives at the remote site from the operator, as the gateway hands it on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Uplink {
    /// u_r(i), to be driven for one period T.
    Command {
        index: u32,
        epoch: u64,
        /// The newest operator stop issued before this command (0: none): a command issued
        /// after a latched stop releases it.
        after_stop: u32,
        twist: Twist,
        /// The operator's issue time on this site's clock (for the age rule).
        issue_ns: i64,
    },
    /// Operator stop `stop_id` (numbered per operator session, resent until acknowledged):
    /// it bypasses the command queue.
    Stop {
        index: u32,
        epoch: u64,
        stop_id: u32,
    },
    /// A new operator session (the gateway's request, before the session's first message):
    /// the robot starts a new epoch at its posture then.
    NewSession { epoch: u64 },
}

/// What one control tick tells the feed: the part of `robot/wheel_cmd` that is not for the
/// wheels.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickReport {
    pub epoch: u64,
    /// The newest operator stop executed in this operator session (0: none).
    pub stop_ack: u32,
    /// An operator stop holds the robot.
    pub stop_latched: bool,
    /// The measured posture the tick used (zero without one) and its capture stamp; when
    /// commands started, the posture at which the first of them started (interpolated by the
    /// path follower between this tick and the previous one).
    pub pose: Pose,
    pub pose_ns: i64,
    /// The commands `started_first ..` (`started_count` of them) started at this tick.
    pub started_first: u32,
    pub started_count: u32,
    /// The obstacle guard's hard stop is active.
    pub safety_stop: bool,
    /// This tick started a new epoch, for this reason.
    pub resync: Option<ResyncReason>,
}

/// Everything the remote site's policy is configured with: the scenario's `[remote]` or the
/// stack's `[thesis]` and `[control]` sections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RemoteParams {
    pub architecture: Architecture,
    /// T, the operator's command period (s).
    pub command_period_s: f64,
    /// T_p, the filter's period in architectures III and final (s).
    pub processing_time_s: f64,
    /// Bound of the Command Queue [A-3].
    pub queue_capacity: usize,
    pub control: ControlParams,
    pub robot: RobotParams,
    pub path: PathParams,
    pub guard: ObstacleGuardParams,
    /// A posture older than this (capture to tick) holds the robot (ns).
    pub pose_timeout_ns: i64,
}

impl RemoteParams {
    /// The thesis's simulation parameters (Table 4.4) for `architecture`, with a 200 ms pose
    /// timeout (the stack's default).
    pub fn thesis(architecture: Architecture) -> Self {
        Self {
            architecture,
            command_period_s: 0.4,
            processing_time_s: 0.05,
            queue_capacity: 4096,
            control: ControlParams::default(),
            robot: RobotParams::table_4_4(),
            path: PathParams::default(),
            guard: ObstacleGuardParams::default(),
            pose_timeout_ns: 200_000_000,
        }
    }

    /// What the simulation of `sc` runs under `architecture`. Every tick of the simulation
    /// measures a fresh posture, so the pose timeout is one robot period.
    pub fn from_scenario(sc: &Scenario, architecture: Architecture) -> Self {
        let f = &sc.file;
        Self {
            architecture,
            command_period_s: f.local.period_s,
            processing_time_s: f.remote.filter.processing_time_s,
            queue_capacity: f.remote.filter.queue_capacity,
            control: f.remote.control,
            robot: f.remote.robot,
            path: f.remote.path,
            guard: f.remote.guard,
            pose_timeout_ns: s_to_ns(f.remote.robot.period_s),
        }
    }

    /// The Command Filter of the architecture; `None` where commands pass through on arrival.
    pub fn filter(&self) -> Option<FilterParams> {
        self.architecture
            .filter_period_s(self.command_period_s, self.processing_time_s)
            .map(|generator_period_s| FilterParams {
                generator_period_s,
                queue_capacity: self.queue_capacity,
            })
    }

    /// Range-checks the filter's parameters (the controller's are checked by
    /// [`RemoteControl::new`]).
    pub fn validate_filter(&self, v: &mut Violations) {
        if let Some(f) = self.filter() {
            f.validate("filter", v);
        }
    }
}

/// Which feedback a [`RemoteEvent::Feedback`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeedbackKind {
    /// Command j started.
    Started,
    /// The controller started a new epoch: the announcement.
    Announcement,
    /// The announcement again, for an operator still in an older epoch.
    Repeat,
}

/// What the remote site did, in order, for the caller to send and to record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RemoteEvent {
    /// The filter released `command` and the controller accepted it or not (older epoch,
    /// duplicate, too old, after a gap). `path_start`: where its path starts (the end of the
    /// path before it; path following).
    Released {
        command: FilteredCommand,
        accepted: bool,
        path_start: Pose,
    },
    /// A feedback for the operator.
    Feedback(RemoteFeedback, FeedbackKind),
    /// A command of an epoch older than the announced one was refused at the gate (the
    /// StaleEpoch notice: the announcement is due again).
    StaleRefused {
        index: u32,
        epoch: u64,
        announced_epoch: u64,
    },
}

/// The remote site: the four parts wired as the robot PC's topics wire them. See the module
/// documentation.
///
/// ```
/// use teleop::remote::{FeedbackKind, PoseSample, RangeSample, RemoteEvent, RemoteParams, RemoteSite, Uplink};
/// use teleop::{Architecture, Pose, Twist};
///
/// let params = RemoteParams::thesis(Architecture::III);
/// let mut site = RemoteSite::new(&params, Pose::default(), 0).unwrap();
/// let mut events = Vec::new();
/// let u = Uplink::Command { index: 0, epoch: 0, after_stop: 0, twist: Twist::new(20.0, 0.0), issue_ns: 0 };
/// site.receive(&u, 10_000_000, &mut |e| events.push(e));
/// site.advance(60_000_000, &mut |e| events.push(e)); // T_p later: released
/// site.on_pose(&PoseSample { pose: Pose::default(), quality: 100, stamp_ns: 90_000_000 });
/// site.on_ranges(&RangeSample { ranges: [40.0; 5], invalid: 0, stamp_ns: 90_000_000 });
/// let tick = site.tick(100_000_000, &mut |e| events.push(e));
/// assert!(tick.twist.v > 0.0);
/// assert!(matches!(events[0], RemoteEvent::Released { accepted: true, .. }));
/// assert!(matches!(events[1], RemoteEvent::Feedback(f, FeedbackKind::Started) if f.j == 0));
///
/// // An operator stop: a new epoch, announced at once.
/// site.receive(&Uplink::Stop { index: 1, epoch: 0, stop_id: 1 }, 110_000_000, &mut |e| events.push(e));
/// site.on_pose(&PoseSample { pose: Pose::default(), quality: 100, stamp_ns: 140_000_000 });
/// site.tick(150_000_000, &mut |e| events.push(e));
/// assert!(matches!(events.last(), Some(RemoteEvent::Feedback(f, FeedbackKind::Announcement)) if f.epoch == 1));
/// // The operator missed it and drives on in epoch 0: refused, and announced again.
/// let stale = Uplink::Command { index: 2, epoch: 0, after_stop: 1, twist: Twist::ZERO, issue_ns: 0 };
/// site.receive(&stale, 160_000_000, &mut |e| events.push(e));
/// site.announce(160_000_000, &mut |e| events.push(e));
/// assert!(matches!(events.last(), Some(RemoteEvent::Feedback(f, FeedbackKind::Repeat)) if f.epoch == 1));
/// ```
#[derive(Debug, Clone)]
pub struct RemoteSite {
    pub gate: EpochGate<RemoteFeedback>,
    pub filter: RemoteFilter,
    pub control: RemoteControl,
    pub feed: RemoteFeed,
    /// The stops the robot acknowledged, as the last feedback towards the operator said: a
    /// repeated announcement carries it.
    stop_ack: u32,
}

impl RemoteSite {
    /// The remote site of `params.architecture`, the path starting at `start`, the filter's
    /// clock at `now_ns`.
    pub fn new(params: &RemoteParams, start: Pose, now_ns: i64) -> Result<Self, Violations> {
        let mut v = Violations::new();
        params.validate_filter(&mut v);
        v.into_result()?;
        Ok(Self {
            gate: EpochGate::new(),
            filter: RemoteFilter::new(params.filter(), now_ns),
            control: RemoteControl::new(params, start)?,
            feed: RemoteFeed::new(),
            stop_ack: 0,
        })
    }

    /// Commands inside the Command Filter.
    pub fn backlog(&self) -> usize {
        self.filter.backlog()
    }

    /// Nothing left to execute: the filter is empty and the controller idle.
    pub fn idle(&self) -> bool {
        self.filter.backlog() == 0 && self.control.controller().idle()
    }

    /// The next time something happens without an input: a release of the filter or a
    /// repeated announcement (the control ticks are the caller's).
    pub fn next_event_ns(&self) -> Option<i64> {
        match (self.filter.next_event_ns(), self.gate.next_due_ns()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// `u` arrived from the operator at `now_ns`.
    pub fn receive(&mut self, u: &Uplink, now_ns: i64, events: &mut impl FnMut(RemoteEvent)) {
        // Anything from the operator counts for the link-silence rule, refused or not.
        self.control.heard(now_ns);
        match *u {
            Uplink::Command { index, epoch, .. } if !self.gate.admit(epoch, now_ns) => {
                events(RemoteEvent::StaleRefused {
                    index,
                    epoch,
                    announced_epoch: self.gate.epoch().unwrap_or(epoch),
                });
                return;
            }
            // The new operator must learn the epoch of its run; its stops are numbered afresh.
            Uplink::NewSession { .. } => {
                self.gate.restart(now_ns);
                self.stop_ack = 0;
            }
            // A stop the robot already executed: its acknowledgement was lost, so it goes
            // again with the announcement.
            Uplink::Stop { stop_id, .. } if stop_id <= self.stop_ack => {
                self.gate.request(now_ns);
            }
            _ => {}
        }
        let control = &mut self.control;
        self.filter
            .on_uplink(u, now_ns, &mut |o| release(control, &o, events));
    }

    /// Runs the filter to `now_ns`.
    pub fn advance(&mut self, now_ns: i64, events: &mut impl FnMut(RemoteEvent)) {
        let control = &mut self.control;
        self.filter
            .advance(now_ns, &mut |o| release(control, &o, events));
    }

    /// The latest posture measurement, for the next tick.
    pub fn on_pose(&mut self, p: &PoseSample) {
        self.control.on_pose(p);
    }

    /// The latest range reading: for the guard, and for the feedback as measured.
    pub fn on_ranges(&mut self, r: &RangeSample) {
        self.control.on_ranges(r);
        self.feed.on_ranges(&r.ranges);
    }

    /// One control tick at `now_ns`; the feedback it calls for goes to `events`.
    pub fn tick(&mut self, now_ns: i64, events: &mut impl FnMut(RemoteEvent)) -> ControlTick {
        let t = self.control.tick(now_ns);
        let gate = &mut self.gate;
        let stop_ack = &mut self.stop_ack;
        self.feed.on_tick(&t.report(), &mut |f| {
            *stop_ack = f.stop_ack;
            let kind = match f.resync {
                Some(_) => {
                    gate.on_announcement(f.epoch, f);
                    FeedbackKind::Announcement
                }
                None => FeedbackKind::Started,
            };
            events(RemoteEvent::Feedback(f, kind));
        });
        t
    }

    /// The announcement again at `now_ns`, if an operator needs it.
    pub fn announce(&mut self, now_ns: i64, events: &mut impl FnMut(RemoteEvent)) {
        if let Some(f) = self.gate.take_due(now_ns) {
            let f = RemoteFeedback {
                stop_ack: self.stop_ack,
                ..f
            };
            events(RemoteEvent::Feedback(f, FeedbackKind::Repeat));
        }
    }
}

/// A filter output reaches the controller (`filter/command` → `control`).
fn release(control: &mut RemoteControl, o: &FilterOutput, events: &mut impl FnMut(RemoteEvent)) {
    let path_start = control.path_start();
    let accepted = control.on_input(&o.control_input());
    if let FilterOutput::Command(command) = *o {
        events(RemoteEvent::Released {
            command,
            accepted,
            path_start,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Available;
    use crate::env::N_SENSORS;

    const TR: i64 = 50_000_000;
    const CLEAR: [f64; N_SENSORS] = [40.0; N_SENSORS];

    fn pose_at(stamp_ns: i64) -> PoseSample {
        PoseSample {
            pose: Pose::default(),
            quality: 100,
            stamp_ns,
        }
    }

    fn drive(index: u32, epoch: u64) -> Uplink {
        Uplink::Command {
            index,
            epoch,
            after_stop: 0,
            twist: Twist::new(20.0, 0.0),
            issue_ns: 0,
        }
    }

    fn available(index: u32, v: f64) -> ControlInput {
        ControlInput::Command(Available {
            index,
            epoch: 0,
            after_stop: 0,
            twist: Twist::new(v, 0.0),
            issue_ns: 0,
            at_ns: 0,
        })
    }

    fn control(arch: Architecture) -> RemoteControl {
        RemoteControl::new(&RemoteParams::thesis(arch), Pose::default()).unwrap()
    }

    #[test]
    fn gate_repeats_the_newest_announcement_at_most_every_interval() {
        let mut g = EpochGate::new();
        g.request(0);
        assert_eq!(g.next_due_ns(), None, "nothing announced yet");
        assert_eq!(g.take_due(0), None);
        g.on_announcement(2, 'b');
        g.on_announcement(1, 'a');
        assert_eq!(
            g.announcement(),
            Some('b'),
            "an older announcement never replaces"
        );
        // The request made before anything was announced is served once there is something.
        assert_eq!(g.take_due(10), Some('b'));
        assert!(!g.admit(1, 20) && !g.admit(0, 30));
        let interval = EpochGate::<char>::REPEAT_INTERVAL_NS;
        assert_eq!(g.next_due_ns(), Some(10 + interval));
        assert_eq!(g.take_due(10 + interval - 1), None);
        assert_eq!(g.take_due(10 + interval), Some('b'));
        assert_eq!(g.take_due(10 + 2 * interval), None, "not requested again");
        assert!(
            g.admit(2, 40) && g.admit(3, 50),
            "the epoch and newer ones pass"
        );
        assert_eq!((g.stale_refused, g.repeats), (2, 2));
    }

    #[test]
    fn filter_refuses_what_it_must_not_queue_and_counts_it() {
        let p = FilterParams {
            generator_period_s: 0.4,
            queue_capacity: 8,
        };
        let mut f = RemoteFilter::new(Some(p), 0);
        let mut out = Vec::new();
        let nan = Uplink::Command {
            index: 0,
            epoch: 3,
            after_stop: 0,
            twist: Twist::new(f64::NAN, 0.0),
            issue_ns: 0,
        };
        f.on_uplink(&nan, 1, &mut |o| out.push(o));
        assert_eq!(
            (f.counters().invalid, f.epoch(), f.backlog()),
            (1, 0, 0),
            "a command that is not finite adopts no epoch"
        );
        for k in 1..4 {
            f.on_uplink(&drive(k, 0), 2, &mut |o| out.push(o));
        }
        assert_eq!(f.backlog(), 3);
        f.on_uplink(&Uplink::NewSession { epoch: 0 }, 3, &mut |o| out.push(o));
        assert_eq!(f.backlog(), 0, "a new session flushes");
        assert_eq!(
            out.last(),
            Some(&FilterOutput::NewSession { epoch: 0, at_ns: 3 })
        );
        assert_eq!(out.len(), 1, "nothing was released before the flush");
    }

    #[test]
    fn control_holds_the_robot_without_a_usable_posture() {
        let mut c = control(Architecture::III);
        assert!(c.on_input(&available(0, 20.0)));
        assert_eq!(c.tick(TR).pose, None, "never measured");
        c.on_pose(&PoseSample {
            quality: 0,
            ..pose_at(TR)
        });
        c.on_pose(&PoseSample {
            pose: Pose::new(f64::NAN, 0.0, 0.0),
            ..pose_at(TR)
        });
        let t = c.tick(2 * TR);
        assert_eq!(
            (t.pose, t.twist),
            (None, Twist::ZERO),
            "no detection, not finite"
        );
        c.on_pose(&pose_at(2 * TR));
        let moving = c.tick(3 * TR);
        assert!(moving.twist.v > 0.0);
        assert_eq!(moving.report().started_count, 1);
        // 200 ms later the same posture is too old: held, the path untouched.
        let held = c.tick(2 * TR + 200_000_001);
        assert_eq!((held.pose, held.twist), (None, Twist::ZERO));
        assert_eq!(c.counters().no_pose, 3);
        assert_eq!(
            c.controller().counters().started,
            1,
            "the controller did not run"
        );
        assert!((c.path_start().x - 8.0).abs() < 1e-9, "the path is kept");
    }

    #[test]
    fn control_treats_invalid_or_missing_ranges_as_an_obstacle_under_the_guard() {
        for invalid in [0b0_0100u8, 0] {
            let mut c = control(Architecture::Final);
            assert!(c.on_input(&available(0, 20.0)));
            c.on_pose(&pose_at(TR));
            if invalid != 0 {
                c.on_ranges(&RangeSample {
                    ranges: CLEAR,
                    invalid,
                    stamp_ns: TR,
                });
            }
            let t = c.tick(TR);
            let out = t.output.unwrap();
            assert!(out.safety_stop, "invalid {invalid:#b}");
            assert!(t.twist.v <= 0.0);
        }
        let mut nan = CLEAR;
        nan[0] = f64::NAN;
        let s = RangeSample {
            ranges: nan,
            invalid: 0,
            stamp_ns: 0,
        };
        assert_eq!(s.trusted()[0], 0.0);
        // Without a guard the readings do not matter.
        let mut c = control(Architecture::III);
        assert!(c.on_input(&available(0, 20.0)));
        c.on_pose(&pose_at(TR));
        assert!(c.tick(TR).twist.v > 0.0);
    }

    #[test]
    fn control_refuses_a_non_finite_command_and_halts_at_a_new_epoch() {
        let mut c = control(Architecture::I);
        assert!(!c.on_input(&available(0, f64::INFINITY)));
        assert_eq!(c.counters().invalid, 1);
        assert!(c.on_input(&available(1, 20.0)));
        for k in 1..=10 {
            c.on_pose(&pose_at(k * TR));
            c.tick(k * TR);
        }
        assert!(c.tick(10 * TR).twist.v > 10.0);
        assert!(c.on_input(&ControlInput::Stop { stop_id: 1 }));
        let t = c.tick(11 * TR);
        assert_eq!(
            t.twist,
            Twist::ZERO,
            "the wheels stop at once, not ramp down"
        );
        assert_eq!(t.report().resync, Some(ResyncReason::OperatorStop));
        assert_eq!(t.epoch, 1);
    }

    #[test]
    fn a_new_session_makes_the_announcement_due() {
        let mut site =
            RemoteSite::new(&RemoteParams::thesis(Architecture::III), Pose::default(), 0).unwrap();
        let mut events = Vec::new();
        site.on_pose(&pose_at(TR));
        site.receive(&Uplink::NewSession { epoch: 0 }, TR, &mut |e| {
            events.push(e)
        });
        site.tick(TR, &mut |e| events.push(e));
        let announced = |e: &RemoteEvent, kind| {
            matches!(e, RemoteEvent::Feedback(f, k) if *k == kind
                && f.resync == Some(ResyncReason::NewSession) && f.epoch == 1)
        };
        assert!(
            announced(&events[0], FeedbackKind::Announcement),
            "{events:?}"
        );
        // The gateway asked for the announcement when the session began: the new one goes out.
        assert_eq!(site.next_event_ns(), Some(TR));
        site.announce(TR, &mut |e| events.push(e));
        assert!(announced(&events[1], FeedbackKind::Repeat), "{events:?}");
        assert!(site.idle());
    }
}
