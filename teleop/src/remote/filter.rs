//! The remote site's Command Filter policy, what the `command-filter` service runs: the DEVS
//! [`CommandFilter`] of the architecture (or none: commands pass through on arrival), the
//! epochs the operator's commands carry, and the requests that bypass the queue.
//!
//! - A command of an epoch older than the newest one seen is refused (counted): its path was
//!   dropped at the robot.
//! - A command of a newer epoch means the operator re-synchronised: whatever still waits from
//!   the old epoch is void and is flushed first.
//! - A stop and a new operator session flush the queue and are forwarded at once.
//! - A command whose twist is not finite never enters the queue (counted).

use super::Uplink;
use super::control::ControlInput;
use crate::control::Available;
use crate::filter::{CommandFilter, FilterParams, FilteredCommand, QueuedCommand};

/// What the filter hands the controller (`filter/command`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FilterOutput {
    /// u_c(k), released at `emit_ns` (on arrival where the architecture has no filter).
    Command(FilteredCommand),
    /// Operator stop `stop_id`, forwarded when it arrived.
    Stop {
        index: u32,
        epoch: u64,
        stop_id: u32,
        at_ns: i64,
    },
    /// A new operator session, forwarded when it began.
    NewSession { epoch: u64, at_ns: i64 },
}

impl FilterOutput {
    /// What the controller takes of it: a released command becomes available at its emission.
    pub fn control_input(&self) -> ControlInput {
        match *self {
            FilterOutput::Command(c) => ControlInput::Command(Available {
                index: c.index,
                epoch: c.epoch,
                after_stop: c.after_stop,
                twist: c.twist,
                issue_ns: c.issue_ns,
                at_ns: c.emit_ns,
            }),
            FilterOutput::Stop { stop_id, .. } => ControlInput::Stop { stop_id },
            FilterOutput::NewSession { .. } => ControlInput::NewSession,
        }
    }
}

/// Commands the filter refused, for health reporting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FilterCounters {
    /// Of an epoch older than the newest seen.
    pub stale_epoch: u64,
    /// With a twist that is not finite.
    pub invalid: u64,
}

/// The filter part of the remote site. See the module documentation.
///
/// ```
/// use teleop::filter::FilterParams;
/// use teleop::remote::{FilterOutput, RemoteFilter, Uplink};
/// use teleop::Twist;
///
/// // Architecture II: T = 0.4 s between releases.
/// let params = FilterParams { generator_period_s: 0.4, queue_capacity: 64 };
/// let mut filter = RemoteFilter::new(Some(params), 0);
/// let mut out = Vec::new();
/// for index in 0..3 {
///     let c = Uplink::Command { index, epoch: 0, after_stop: 0, twist: Twist::new(10.0, 0.0), issue_ns: 0 };
///     filter.on_uplink(&c, 1_000, &mut |o| out.push(o));
/// }
/// filter.advance(2_000_000_000, &mut |o| out.push(o));
/// let released: Vec<i64> = out
///     .iter()
///     .map(|o| match o {
///         FilterOutput::Command(c) => c.emit_ns,
///         _ => unreachable!(),
///     })
///     .collect();
/// assert_eq!(released, [400_001_000, 800_001_000, 1_200_001_000]);
///
/// // The operator re-synchronised: an older epoch is refused from now on.
/// let c = |index, epoch| Uplink::Command { index, epoch, after_stop: 0, twist: Twist::ZERO, issue_ns: 0 };
/// filter.on_uplink(&c(9, 1), 3_000_000_000, &mut |_| {});
/// filter.on_uplink(&c(4, 0), 3_000_000_001, &mut |_| {});
/// assert_eq!(filter.counters().stale_epoch, 1);
/// ```
#[derive(Debug, Clone)]
pub struct RemoteFilter {
    filter: Option<CommandFilter>,
    /// The newest epoch seen.
    epoch: u64,
    counters: FilterCounters,
}

impl RemoteFilter {
    /// `filter: None` passes every command through on arrival (architectures direct and I);
    /// see [`crate::Architecture::filter_period_s`].
    pub fn new(filter: Option<FilterParams>, start_ns: i64) -> Self {
        Self {
            filter: filter.map(|p| CommandFilter::new(p, start_ns)),
            epoch: 0,
            counters: FilterCounters::default(),
        }
    }

    /// Commands inside the filter (queued, or held by the generator).
    pub fn backlog(&self) -> usize {
        self.filter.as_ref().map_or(0, CommandFilter::backlog)
    }

    /// Commands the queue refused because it was full [A-3].
    pub fn refused(&self) -> u64 {
        self.filter.as_ref().map_or(0, CommandFilter::refused)
    }

    /// Time of the filter's next release or internal event.
    pub fn next_event_ns(&self) -> Option<i64> {
        self.filter.as_ref().and_then(CommandFilter::next_event_ns)
    }

    pub fn counters(&self) -> FilterCounters {
        self.counters
    }

    /// The newest epoch the operator's commands carried.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// `u` arrived at `now_ns` (non-decreasing); releases go to `out`, in order.
    pub fn on_uplink(&mut self, u: &Uplink, now_ns: i64, out: &mut impl FnMut(FilterOutput)) {
        match *u {
            Uplink::Stop {
                index,
                epoch,
                stop_id,
            } => {
                self.flush(now_ns);
                out(FilterOutput::Stop {
                    index,
                    epoch,
                    stop_id,
                    at_ns: now_ns,
                });
            }
            Uplink::NewSession { epoch } => {
                // Nothing queued for the old session may run.
                self.flush(now_ns);
                out(FilterOutput::NewSession {
                    epoch,
                    at_ns: now_ns,
                });
            }
            Uplink::Command {
                index,
                epoch,
                after_stop,
                twist,
                issue_ns,
            } => {
                if !twist.is_finite() {
                    self.counters.invalid += 1;
                    return;
                }
                if epoch < self.epoch {
                    self.counters.stale_epoch += 1;
                    return;
                }
                if epoch > self.epoch {
                    // The operator re-synchronised: whatever waits from the old epoch is void.
                    self.epoch = epoch;
                    self.flush(now_ns);
                }
                let q = QueuedCommand {
                    index,
                    epoch,
                    after_stop,
                    twist,
                    issue_ns,
                    arrival_ns: now_ns,
                };
                match self.filter.as_mut() {
                    Some(f) => f.arrive(q, &mut |c| out(FilterOutput::Command(c))),
                    None => out(FilterOutput::Command(FilteredCommand {
                        index,
                        epoch,
                        after_stop,
                        twist,
                        issue_ns,
                        arrival_ns: now_ns,
                        emit_ns: now_ns,
                        accept_ns: now_ns,
                        backlog: 0,
                    })),
                }
            }
        }
    }

    /// Runs the filter to `now_ns`, releasing every command due by then.
    pub fn advance(&mut self, now_ns: i64, out: &mut impl FnMut(FilterOutput)) {
        if let Some(f) = self.filter.as_mut() {
            f.advance_to(now_ns, &mut |c| out(FilterOutput::Command(c)));
        }
    }

    fn flush(&mut self, now_ns: i64) {
        if let Some(f) = self.filter.as_mut() {
            f.flush(now_ns);
        }
    }
}
