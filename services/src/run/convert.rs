//! The remote site's messages as `teleop::remote` types and back: all that the remote-site
//! services (`command-filter`, `control`, `supervisor-feed`, the gateway's epoch gate) do
//! besides owning their loop and ports. The policy is `teleop::remote`'s, the same the
//! simulation runs; these conversions carry every field the next process reads.
//!
//! Stamps cross as `u64` ([`stamp_u64`], [`stamp_i64`]): the robot PC's monotonic clock is never
//! negative, so they round-trip.

use ipc_types::{
    CommandKind, FilterCommandV2, OperatorCommandV2, RANGE_SENSORS, RemoteFeedbackV2,
    RobotRangesV1, VisionPoseV1, WheelCmdV2, stamp_i64, stamp_u64,
};
use teleop::Twist;
use teleop::control::{Available, ResyncReason};
use teleop::remote::{
    ControlInput, ControlTick, FilterOutput, PoseSample, RangeSample, RemoteFeedback, TickReport,
    Uplink,
};

/// teleop's reason as its `ipc-types` code.
pub fn wire_reason(r: ResyncReason) -> ipc_types::ResyncReason {
    match r {
        ResyncReason::OperatorStop => ipc_types::ResyncReason::OperatorStop,
        ResyncReason::Blocked => ipc_types::ResyncReason::Blocked,
        ResyncReason::MissingCommand => ipc_types::ResyncReason::MissingCommand,
        ResyncReason::StaleCommand => ipc_types::ResyncReason::StaleCommand,
        ResyncReason::Startup => ipc_types::ResyncReason::Startup,
        ResyncReason::NewSession => ipc_types::ResyncReason::NewSession,
        ResyncReason::LinkSilence => ipc_types::ResyncReason::LinkSilence,
    }
}

/// An `ipc-types` reason as teleop's.
pub fn teleop_reason(r: ipc_types::ResyncReason) -> ResyncReason {
    match r {
        ipc_types::ResyncReason::OperatorStop => ResyncReason::OperatorStop,
        ipc_types::ResyncReason::Blocked => ResyncReason::Blocked,
        ipc_types::ResyncReason::MissingCommand => ResyncReason::MissingCommand,
        ipc_types::ResyncReason::StaleCommand => ResyncReason::StaleCommand,
        ipc_types::ResyncReason::Startup => ResyncReason::Startup,
        ipc_types::ResyncReason::NewSession => ResyncReason::NewSession,
        ipc_types::ResyncReason::LinkSilence => ResyncReason::LinkSilence,
    }
}

/// `operator/command` as the filter takes it; `None` for a kind this version does not know
/// (it never reaches the robot).
pub fn uplink(c: &OperatorCommandV2) -> Option<Uplink> {
    Some(match c.kind()? {
        CommandKind::Command => Uplink::Command {
            index: c.index,
            epoch: c.epoch,
            after_stop: c.after_stop,
            twist: Twist::new(c.v_cm_s, c.omega_rad_s),
            issue_ns: c.issue_ns,
        },
        CommandKind::Stop => Uplink::Stop {
            index: c.index,
            epoch: c.epoch,
            stop_id: c.stop_id,
        },
        CommandKind::Resync => Uplink::NewSession { epoch: c.epoch },
    })
}

/// A filter output as `filter/command`.
pub fn filter_message(o: &FilterOutput) -> FilterCommandV2 {
    match *o {
        FilterOutput::Command(e) => FilterCommandV2 {
            emit_ns: stamp_u64(e.emit_ns),
            issue_ns: e.issue_ns,
            v_cm_s: e.twist.v,
            omega_rad_s: e.twist.omega,
            index: e.index,
            epoch: e.epoch,
            after_stop: e.after_stop,
            backlog: e.backlog,
            catch_up: u8::from(e.backlog > 0),
            kind: CommandKind::Command as u8,
            ..FilterCommandV2::default()
        },
        FilterOutput::Stop {
            index,
            epoch,
            stop_id,
            at_ns,
        } => FilterCommandV2 {
            kind: CommandKind::Stop as u8,
            epoch,
            index,
            stop_id,
            emit_ns: stamp_u64(at_ns),
            ..FilterCommandV2::default()
        },
        FilterOutput::NewSession { epoch, at_ns } => FilterCommandV2 {
            kind: CommandKind::Resync as u8,
            epoch,
            emit_ns: stamp_u64(at_ns),
            ..FilterCommandV2::default()
        },
    }
}

/// `filter/command` as the controller takes it; `None` for an unknown kind (it never moves
/// the robot).
pub fn control_input(c: &FilterCommandV2) -> Option<ControlInput> {
    Some(match CommandKind::from_u8(c.kind)? {
        CommandKind::Stop => ControlInput::Stop { stop_id: c.stop_id },
        CommandKind::Resync => ControlInput::NewSession,
        CommandKind::Command => ControlInput::Command(Available {
            index: c.index,
            epoch: c.epoch,
            after_stop: c.after_stop,
            twist: Twist::new(c.v_cm_s, c.omega_rad_s),
            issue_ns: c.issue_ns,
            at_ns: stamp_i64(c.emit_ns),
        }),
    })
}

/// `vision/pose` as a posture measurement.
pub fn pose_sample(p: &VisionPoseV1) -> PoseSample {
    PoseSample {
        pose: teleop::Pose::new(p.x_cm, p.y_cm, p.theta_rad),
        quality: p.quality,
        stamp_ns: stamp_i64(p.capture_ns),
    }
}

/// `robot/ranges` as a range reading, with its invalid bits.
pub fn range_sample(r: &RobotRangesV1) -> RangeSample {
    let mut invalid = 0u8;
    for i in 0..RANGE_SENSORS {
        if r.status & RobotRangesV1::invalid_bit(i) != 0 {
            invalid |= 1 << i;
        }
    }
    RangeSample {
        ranges: r.ranges_cm,
        invalid,
        stamp_ns: stamp_i64(r.header.origin_ns),
    }
}

/// A control tick as `robot/wheel_cmd`.
pub fn wheel_message(t: &ControlTick) -> WheelCmdV2 {
    let mut cmd = WheelCmdV2 {
        tick: t.tick,
        epoch: t.epoch,
        stop_ack: t.stop_ack,
        v_cm_s: t.twist.v,
        omega_rad_s: t.twist.omega,
        left_cm_s: t.wheels.left_cm_s,
        right_cm_s: t.wheels.right_cm_s,
        forward_cap_cm_s: f64::INFINITY,
        ..WheelCmdV2::default()
    };
    if t.stop_latched {
        cmd.flags |= WheelCmdV2::STOP_LATCHED;
    }
    let (Some((_, pose_ns)), Some(out)) = (t.pose, t.output) else {
        // No usable pose: the robot is held.
        cmd.flags |= WheelCmdV2::NO_POSE | WheelCmdV2::STOP;
        return cmd;
    };
    let report = t.report();
    cmd.pose_origin_ns = stamp_u64(pose_ns);
    cmd.pose_x_cm = report.pose.x;
    cmd.pose_y_cm = report.pose.y;
    cmd.pose_theta_rad = report.pose.theta;
    cmd.forward_cap_cm_s = out.forward_cap_cm_s;
    cmd.started_first = report.started_first;
    cmd.started_count = report.started_count;
    if let Some(k) = out.active {
        cmd.active_index = k;
        cmd.flags |= WheelCmdV2::ACTIVE;
    }
    if out.safety_stop {
        cmd.flags |= WheelCmdV2::SAFETY_STOP;
    }
    if out.speed_limited {
        cmd.flags |= WheelCmdV2::SPEED_LIMITED;
    }
    if t.twist == Twist::ZERO {
        cmd.flags |= WheelCmdV2::STOP;
    }
    if let Some(reason) = out.resync {
        cmd.flags |= WheelCmdV2::RESYNC;
        cmd.resync_reason = wire_reason(reason).code();
    }
    cmd
}

/// What the feed takes of `robot/wheel_cmd`. A resync flag with a reason this version does
/// not know is still a new epoch: it is announced as a restart of the controller.
pub fn tick_report(w: &WheelCmdV2) -> TickReport {
    let resync = (w.flags & WheelCmdV2::RESYNC != 0)
        .then(|| w.resync().map_or(ResyncReason::Startup, teleop_reason));
    TickReport {
        epoch: w.epoch,
        stop_ack: w.stop_ack,
        stop_latched: w.flags & WheelCmdV2::STOP_LATCHED != 0,
        pose: teleop::Pose::new(w.pose_x_cm, w.pose_y_cm, w.pose_theta_rad),
        pose_ns: stamp_i64(w.pose_origin_ns),
        started_first: w.started_first,
        started_count: w.started_count,
        safety_stop: w.flags & WheelCmdV2::SAFETY_STOP != 0,
        resync,
    }
}

/// A feedback as `remote/feedback`.
pub fn feedback_message(f: &RemoteFeedback) -> RemoteFeedbackV2 {
    let mut flags = 0;
    if f.safety_stop {
        flags |= RemoteFeedbackV2::SAFETY_STOP;
    }
    if f.resync.is_some() {
        flags |= RemoteFeedbackV2::RESYNC;
    }
    if f.blocked() {
        flags |= RemoteFeedbackV2::BLOCKED;
    }
    if f.stop_latched {
        flags |= RemoteFeedbackV2::STOP_LATCHED;
    }
    RemoteFeedbackV2 {
        pose_ns: stamp_u64(f.pose_ns),
        x_cm: f.pose.x,
        y_cm: f.pose.y,
        theta_rad: f.pose.theta,
        ranges_cm: f.ranges,
        index: f.j,
        epoch: f.epoch,
        flags,
        resync_reason: f.resync.map_or(0, |r| wire_reason(r).code()),
        stop_ack: f.stop_ack,
        ..RemoteFeedbackV2::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resync_reasons_round_trip_through_their_codes() {
        for r in ipc_types::ResyncReason::ALL {
            assert_eq!(wire_reason(teleop_reason(r)), r);
        }
        // The codes the operator's notices and the fault tests read.
        assert_eq!(wire_reason(ResyncReason::OperatorStop).code(), 1);
        assert_eq!(wire_reason(ResyncReason::Blocked).code(), 2);
        assert_eq!(wire_reason(ResyncReason::NewSession).code(), 6);
    }

    #[test]
    fn unknown_kinds_never_reach_the_robot() {
        let c = OperatorCommandV2 {
            kind: 9,
            v_cm_s: 20.0,
            ..OperatorCommandV2::default()
        };
        assert_eq!(uplink(&c), None);
        assert_eq!(
            uplink(&OperatorCommandV2::default()),
            None,
            "a zeroed sample"
        );
        let f = FilterCommandV2 {
            kind: 0,
            v_cm_s: 20.0,
            ..FilterCommandV2::default()
        };
        assert_eq!(control_input(&f), None);
    }

    #[test]
    fn range_status_bits_become_the_invalid_mask() {
        let r = RobotRangesV1 {
            ranges_cm: [1.0, 2.0, 3.0, 4.0, 5.0],
            status: RobotRangesV1::invalid_bit(1)
                | RobotRangesV1::invalid_bit(4)
                | RobotRangesV1::STALE,
            ..RobotRangesV1::default()
        };
        let s = range_sample(&r);
        assert_eq!(s.invalid, 0b1_0010);
        assert_eq!(s.trusted(), [1.0, 0.0, 3.0, 4.0, 0.0]);
    }

    #[test]
    fn an_unknown_resync_reason_is_still_a_new_epoch() {
        let w = WheelCmdV2 {
            flags: WheelCmdV2::RESYNC,
            resync_reason: 77,
            epoch: 4,
            ..WheelCmdV2::default()
        };
        let r = tick_report(&w);
        assert_eq!((r.epoch, r.resync), (4, Some(ResyncReason::Startup)));
        assert_eq!(tick_report(&WheelCmdV2::default()).resync, None);
    }
}
