//! `supervisor-feed`: publishes `remote/feedback` (j, P_r(j), d_r(j)) at each command start,
//! for the local site's posture estimator and environment supervisor, and a
//! re-synchronising feedback whenever the controller starts a new epoch.

use super::common::{Service, finish};
use super::convert::{feedback_message, tick_report};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use ipc_types::*;
use rt_config::ServiceKind;
use std::path::Path;
use teleop::remote::RemoteFeed;

/// What `health/supervisor-feed`'s counters mean.
pub const COUNTERS: [&str; 4] = ["publish_errors", "", "", ""];

/// The feedback assembler without its ports: [`RemoteFeed`] between `robot/wheel_cmd`,
/// `robot/ranges` and `remote/feedback`.
#[derive(Debug, Default)]
pub struct FeedCore {
    feed: RemoteFeed,
}

impl FeedCore {
    /// The latest range reading, as measured (invalid readings included: the operator's map
    /// gets them as the acquisition reported them).
    pub fn on_ranges(&mut self, r: &RobotRangesV1) {
        self.feed.on_ranges(&r.ranges_cm);
    }

    /// The feedback a wheel command calls for.
    pub fn on_wheel_cmd(&mut self, w: &WheelCmdV2, out: &mut impl FnMut(RemoteFeedbackV2)) {
        self.feed
            .on_tick(&tick_report(w), &mut |f| out(feedback_message(&f)));
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::SupervisorFeed, config)?;
    let cfg = &svc.cfg;
    let mut core = FeedCore::default();
    let mut wheel = svc.bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut ranges = svc.bus.subscriber_on(ROBOT_RANGES_TOPIC)?;
    let mut feedback = svc.bus.publisher_on(REMOTE_FEEDBACK_TOPIC)?;
    let mut stats = LoopStats::new("supervisor-feed");
    let mut health = svc.health(monotonic_ns())?;
    let poll_ns = i64::try_from(cfg.supervisor_feed().poll_us)? * 1_000;
    let mut errors = 0u64;
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        let now = monotonic_ns();
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        if let Some(r) = ranges.latest(now) {
            core.on_ranges(&r);
        }
        wheel.drain(now, |w| {
            core.on_wheel_cmd(w, &mut |f| {
                if feedback.publish(f, stamp_i64(f.pose_ns)).is_err() {
                    errors += 1;
                }
            })
        });
        // A late subscriber (a restarted gateway) gets the last feedback from the history.
        let _ = feedback.update_connections();
        health.counters_mut()[0] = errors;
        stats.record_values(0, monotonic_ns() - now, 0);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [&mut wheel, &mut ranges, &mut feedback],
        );
        sleep_until_ns(now + poll_ns);
    }
    svc.stopping();
    finish(
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut wheel, &mut ranges, &mut feedback],
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_feedback_per_started_command_and_one_for_a_resync() {
        let mut f = FeedCore::default();
        let mut out = vec![];
        let w = WheelCmdV2 {
            started_first: 4,
            started_count: 2,
            pose_x_cm: 3.0,
            epoch: 0,
            ..WheelCmdV2::default()
        };
        f.on_wheel_cmd(&w, &mut |m| out.push(m));
        assert_eq!(out.iter().map(|m| m.index).collect::<Vec<_>>(), vec![4, 5]);
        assert!(out.iter().all(|m| m.x_cm == 3.0 && m.flags == 0));
        let r = WheelCmdV2 {
            flags: WheelCmdV2::RESYNC,
            resync_reason: 2,
            epoch: 1,
            ..WheelCmdV2::default()
        };
        f.on_wheel_cmd(&r, &mut |m| out.push(m));
        let last = out.last().unwrap();
        assert_eq!((last.index, last.epoch, last.resync_reason), (5, 1, 2));
        assert_eq!(
            last.flags & (RemoteFeedbackV2::RESYNC | RemoteFeedbackV2::BLOCKED),
            RemoteFeedbackV2::RESYNC | RemoteFeedbackV2::BLOCKED
        );
    }

    #[test]
    fn the_stop_acknowledgement_and_latch_travel_with_the_resync() {
        let mut f = FeedCore::default();
        let mut out = vec![];
        let w = WheelCmdV2 {
            flags: WheelCmdV2::RESYNC | WheelCmdV2::STOP_LATCHED,
            resync_reason: 1,
            stop_ack: 3,
            epoch: 7,
            ..WheelCmdV2::default()
        };
        f.on_wheel_cmd(&w, &mut |m| out.push(m));
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].stop_ack, out[0].epoch), (3, 7));
        assert_ne!(out[0].flags & RemoteFeedbackV2::STOP_LATCHED, 0);
    }
}
