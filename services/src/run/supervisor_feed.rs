//! `supervisor-feed`: publishes `remote/feedback` (j, P_r(j), d_r(j)) at each command start,
//! for the local site's posture estimator and environment supervisor, and a
//! re-synchronising feedback whenever the controller starts a new epoch.

use super::common::{Service, finish};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use ipc_types::*;
use rt_config::ServiceKind;
use std::path::Path;

/// What `health/supervisor-feed`'s counters mean.
pub const COUNTERS: [&str; 4] = ["publish_errors", "", "", ""];

/// The feedback assembler without its ports.
#[derive(Debug, Default)]
pub struct FeedCore {
    ranges: [f64; RANGE_SENSORS],
    ranges_valid: bool,
    last_started: u32,
}

impl FeedCore {
    pub fn on_ranges(&mut self, r: &RobotRangesV1) {
        self.ranges = r.ranges_cm;
        self.ranges_valid = true;
    }

    /// The feedback a wheel command calls for.
    pub fn on_wheel_cmd(&mut self, w: &WheelCmdV1, out: &mut impl FnMut(RemoteFeedbackV1)) {
        let base = RemoteFeedbackV1 {
            pose_ns: w.pose_origin_ns,
            x_cm: w.pose_x_cm,
            y_cm: w.pose_y_cm,
            theta_rad: w.pose_theta_rad,
            // Without a reading, report "nothing seen" so no cell is invented.
            ranges_cm: if self.ranges_valid {
                self.ranges
            } else {
                [40.0; RANGE_SENSORS]
            },
            epoch: w.epoch,
            ..RemoteFeedbackV1::default()
        };
        let mut flags = 0;
        if w.flags & WheelCmdV1::SAFETY_STOP != 0 {
            flags |= RemoteFeedbackV1::SAFETY_STOP;
        }
        for k in 0..w.started_count {
            let j = w.started_first.wrapping_add(k);
            self.last_started = j;
            out(RemoteFeedbackV1 {
                index: j,
                flags,
                ..base
            });
        }
        if w.flags & WheelCmdV1::RESYNC != 0 {
            let mut f = flags | RemoteFeedbackV1::RESYNC;
            if w.resync_reason == 2 {
                f |= RemoteFeedbackV1::BLOCKED;
            }
            out(RemoteFeedbackV1 {
                index: self.last_started,
                flags: f,
                resync_reason: w.resync_reason,
                ..base
            });
        }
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
        let w = WheelCmdV1 {
            started_first: 4,
            started_count: 2,
            pose_x_cm: 3.0,
            epoch: 0,
            ..WheelCmdV1::default()
        };
        f.on_wheel_cmd(&w, &mut |m| out.push(m));
        assert_eq!(out.iter().map(|m| m.index).collect::<Vec<_>>(), vec![4, 5]);
        assert!(out.iter().all(|m| m.x_cm == 3.0 && m.flags == 0));
        let r = WheelCmdV1 {
            flags: WheelCmdV1::RESYNC,
            resync_reason: 2,
            epoch: 1,
            ..WheelCmdV1::default()
        };
        f.on_wheel_cmd(&r, &mut |m| out.push(m));
        let last = out.last().unwrap();
        assert_eq!((last.index, last.epoch, last.resync_reason), (5, 1, 2));
        assert_eq!(
            last.flags & (RemoteFeedbackV1::RESYNC | RemoteFeedbackV1::BLOCKED),
            RemoteFeedbackV1::RESYNC | RemoteFeedbackV1::BLOCKED
        );
    }
}
