//! The remote site's feedback to the operator, what the `supervisor-feed` service runs: one
//! (j, P_r(j), d_r(j)) for every command that started [R-1], and a re-synchronising feedback
//! (the epoch announcement) whenever the controller started a new epoch.

use super::TickReport;
use crate::control::ResyncReason;
use crate::env::{N_SENSORS, Ranges};
use crate::kinematics::Pose;

use super::control::NOTHING_SEEN_CM;

/// One feedback for the operator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RemoteFeedback {
    /// The command j that started; for an epoch announcement, the last one that started.
    pub j: u32,
    /// The epoch after the tick.
    pub epoch: u64,
    /// The newest operator stop executed in this operator session (0: none): the
    /// acknowledgement the operator waits for.
    pub stop_ack: u32,
    /// An operator stop holds the robot.
    pub stop_latched: bool,
    /// P_r(j): the measured posture at the tick.
    pub pose: Pose,
    /// When that posture was captured, on the remote site's clock.
    pub pose_ns: i64,
    /// d_r(j): the latest range reading (nothing seen before the first one).
    pub ranges: Ranges,
    /// The obstacle guard's hard stop held the robot at that tick.
    pub safety_stop: bool,
    /// `Some`: the robot started a new epoch at `pose` for this reason (an announcement); the
    /// operator re-synchronises its virtual robot there and issues commands in `epoch`.
    pub resync: Option<ResyncReason>,
}

impl RemoteFeedback {
    /// The robot dropped its path because an obstacle blocked it.
    pub fn blocked(&self) -> bool {
        self.resync == Some(ResyncReason::Blocked)
    }
}

/// The feed part of the remote site. See the module documentation.
///
/// ```
/// use teleop::remote::{RemoteFeed, TickReport};
/// use teleop::control::ResyncReason;
/// use teleop::Pose;
///
/// let mut feed = RemoteFeed::new();
/// feed.on_ranges(&[12.0; 5]);
/// let tick = TickReport {
///     epoch: 0, stop_ack: 0, stop_latched: false, pose: Pose::new(3.0, 0.0, 0.0), pose_ns: 7,
///     started_first: 4, started_count: 2, safety_stop: false, resync: None,
/// };
/// let mut sent = Vec::new();
/// feed.on_tick(&tick, &mut |f| sent.push(f));
/// assert_eq!(sent.iter().map(|f| f.j).collect::<Vec<_>>(), [4, 5]);
/// assert!(sent.iter().all(|f| f.ranges == [12.0; 5] && f.pose.x == 3.0));
///
/// // A new epoch is announced with the last command that started.
/// let resync = TickReport { epoch: 1, started_count: 0, resync: Some(ResyncReason::Blocked), ..tick };
/// feed.on_tick(&resync, &mut |f| sent.push(f));
/// let a = sent.last().unwrap();
/// assert_eq!((a.j, a.epoch, a.blocked()), (5, 1, true));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RemoteFeed {
    ranges: Option<Ranges>,
    last_started: u32,
}

impl Default for RemoteFeed {
    fn default() -> Self {
        Self::new()
    }
}

impl RemoteFeed {
    pub fn new() -> Self {
        Self {
            ranges: None,
            last_started: 0,
        }
    }

    /// The latest range reading, as measured.
    pub fn on_ranges(&mut self, ranges: &Ranges) {
        self.ranges = Some(*ranges);
    }

    /// The feedback a control tick calls for, in order: one per started command, then the
    /// announcement of a new epoch.
    pub fn on_tick(&mut self, t: &TickReport, out: &mut impl FnMut(RemoteFeedback)) {
        let base = RemoteFeedback {
            j: 0,
            epoch: t.epoch,
            stop_ack: t.stop_ack,
            stop_latched: t.stop_latched,
            pose: t.pose,
            pose_ns: t.pose_ns,
            // Without a reading, report "nothing seen" so that no cell is invented.
            ranges: self.ranges.unwrap_or([NOTHING_SEEN_CM; N_SENSORS]),
            safety_stop: t.safety_stop,
            resync: None,
        };
        for k in 0..t.started_count {
            let j = t.started_first.wrapping_add(k);
            self.last_started = j;
            out(RemoteFeedback { j, ..base });
        }
        if let Some(reason) = t.resync {
            out(RemoteFeedback {
                j: self.last_started,
                resync: Some(reason),
                ..base
            });
        }
    }
}
