//! `command-filter`: the DEVS Command Filter of spec §7–8.1 between `operator/command` and
//! `filter/command`. Architecture II emits commands T apart, III and final T_p apart; direct
//! and I pass every command through on arrival. An operator stop bypasses the queue: it flushes
//! everything and is forwarded at once.

use super::common::{Service, finish};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use ipc_types::*;
use rt_config::ServiceKind;
use std::path::Path;
use teleop::Twist;
use teleop::filter::{CommandFilter, FilterParams, FilteredCommand, QueuedCommand};
use teleop::sim::Architecture;

/// What `health/command-filter`'s counters mean.
pub const COUNTERS: [&str; 4] = ["backlog", "stale_epoch", "publish_errors", ""];

/// The filter without its ports.
#[derive(Debug)]
pub struct FilterCore {
    filter: Option<CommandFilter>,
    /// The newest epoch seen: commands of older epochs still queued are dropped when it changes.
    epoch: u32,
    /// Commands refused because their epoch was older than the newest seen.
    pub stale: u64,
}

impl FilterCore {
    /// `generator_period_s`: T for architecture II, T_p for III and final.
    pub fn new(
        arch: Architecture,
        command_period_s: f64,
        processing_time_s: f64,
        queue_capacity: usize,
        now_ns: i64,
    ) -> Self {
        let period = match arch {
            Architecture::Direct | Architecture::I => None,
            Architecture::II => Some(command_period_s),
            Architecture::III | Architecture::Final => Some(processing_time_s),
        };
        let filter = period.map(|p| {
            CommandFilter::new(
                FilterParams {
                    generator_period_s: p,
                    queue_capacity,
                },
                now_ns,
            )
        });
        Self {
            filter,
            epoch: 0,
            stale: 0,
        }
    }

    pub fn backlog(&self) -> usize {
        self.filter.as_ref().map_or(0, CommandFilter::backlog)
    }

    /// Time of the filter's next internal event.
    pub fn next_event_ns(&self) -> Option<i64> {
        self.filter.as_ref().and_then(CommandFilter::next_event_ns)
    }

    /// An operator command arrived at `now_ns`; emissions go to `out`.
    pub fn on_command(
        &mut self,
        c: &OperatorCommandV1,
        now_ns: i64,
        out: &mut impl FnMut(FilterCommandV1),
    ) {
        match c.kind() {
            Some(CommandKind::Stop) => {
                if let Some(f) = self.filter.as_mut() {
                    f.flush(now_ns);
                }
                out(FilterCommandV1 {
                    kind: CommandKind::Stop as u8,
                    epoch: c.epoch,
                    index: c.index,
                    emit_ns: stamp_u64(now_ns),
                    ..FilterCommandV1::default()
                });
            }
            Some(CommandKind::Command) => {
                if c.epoch < self.epoch {
                    self.stale += 1;
                    return;
                }
                if c.epoch > self.epoch {
                    // The operator re-synchronised: whatever waits from the old epoch is void.
                    self.epoch = c.epoch;
                    if let Some(f) = self.filter.as_mut() {
                        f.flush(now_ns);
                    }
                }
                let q = QueuedCommand {
                    index: c.index,
                    epoch: c.epoch,
                    twist: Twist::new(c.v_cm_s, c.omega_rad_s),
                    issue_ns: c.issue_ns,
                    arrival_ns: now_ns,
                };
                match self.filter.as_mut() {
                    Some(f) => f.arrive(q, &mut |e| out(to_message(&e))),
                    None => out(to_message(&FilteredCommand {
                        index: q.index,
                        epoch: q.epoch,
                        twist: q.twist,
                        issue_ns: q.issue_ns,
                        arrival_ns: now_ns,
                        emit_ns: now_ns,
                        accept_ns: now_ns,
                        backlog: 0,
                    })),
                }
            }
            Some(CommandKind::Resync) => {
                // A new operator session: nothing queued for the old one may run.
                if let Some(f) = self.filter.as_mut() {
                    f.flush(now_ns);
                }
                out(FilterCommandV1 {
                    kind: CommandKind::Resync as u8,
                    epoch: c.epoch,
                    emit_ns: stamp_u64(now_ns),
                    ..FilterCommandV1::default()
                });
            }
            // Unknown kinds never reach the robot.
            None => {}
        }
    }

    /// Runs the filter to `now_ns`.
    pub fn advance(&mut self, now_ns: i64, out: &mut impl FnMut(FilterCommandV1)) {
        if let Some(f) = self.filter.as_mut() {
            f.advance_to(now_ns, &mut |e| out(to_message(&e)));
        }
    }
}

fn to_message(e: &FilteredCommand) -> FilterCommandV1 {
    FilterCommandV1 {
        emit_ns: stamp_u64(e.emit_ns),
        issue_ns: e.issue_ns,
        v_cm_s: e.twist.v,
        omega_rad_s: e.twist.omega,
        index: e.index,
        epoch: e.epoch,
        backlog: e.backlog,
        catch_up: u8::from(e.backlog > 0),
        kind: CommandKind::Command as u8,
        ..FilterCommandV1::default()
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::CommandFilter, config)?;
    let cfg = &svc.cfg;
    let t = cfg.thesis();
    let mut core = FilterCore::new(
        cfg.architecture(),
        t.command_period_s,
        t.processing_time_s,
        t.queue_capacity,
        monotonic_ns(),
    );
    let mut input = svc.bus.subscriber_on(OPERATOR_COMMAND_TOPIC)?;
    let mut output = svc.bus.publisher_on(FILTER_COMMAND_TOPIC)?;
    let mut stats = LoopStats::new("command-filter");
    let mut health = svc.health(monotonic_ns())?;
    let poll_ns = i64::try_from(cfg.command_filter().poll_us)? * 1_000;
    let mut errors = 0u64;
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        let now = monotonic_ns();
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        let mut publish = |m: FilterCommandV1| {
            if output.publish(m, stamp_i64(m.emit_ns)).is_err() {
                errors += 1;
            }
        };
        core.advance(now, &mut publish);
        input.drain(now, |c| core.on_command(c, now, &mut publish));
        health.counters_mut()[0] = core.backlog() as u64;
        health.counters_mut()[1] = core.stale;
        health.counters_mut()[2] = errors;
        stats.record_values(0, monotonic_ns() - now, 0);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [&mut input, &mut output],
        );
        let wake = core
            .next_event_ns()
            .map_or(now + poll_ns, |t| t.min(now + poll_ns));
        sleep_until_ns(wake.max(now));
    }
    svc.stopping();
    finish(
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut input, &mut output],
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(index: u32, epoch: u32) -> OperatorCommandV1 {
        OperatorCommandV1 {
            index,
            epoch,
            v_cm_s: 10.0,
            kind: CommandKind::Command as u8,
            ..OperatorCommandV1::default()
        }
    }

    #[test]
    fn architecture_ii_spaces_outputs_t_apart() {
        let mut f = FilterCore::new(Architecture::II, 0.4, 0.05, 64, 0);
        let mut out = vec![];
        for k in 0..3 {
            f.on_command(&cmd(k, 0), 1_000, &mut |m| out.push(m));
        }
        f.advance(2_000_000_000, &mut |m| out.push(m));
        let emits: Vec<u64> = out.iter().map(|m| m.emit_ns).collect();
        assert_eq!(emits, vec![400_001_000, 800_001_000, 1_200_001_000]);
    }

    #[test]
    fn architecture_i_passes_through_on_arrival() {
        let mut f = FilterCore::new(Architecture::I, 0.4, 0.05, 64, 0);
        let mut out = vec![];
        f.on_command(&cmd(0, 0), 5, &mut |m| out.push(m));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].emit_ns, 5);
    }

    #[test]
    fn stop_flushes_and_is_forwarded_at_once() {
        let mut f = FilterCore::new(Architecture::II, 0.4, 0.05, 64, 0);
        let mut out = vec![];
        for k in 0..3 {
            f.on_command(&cmd(k, 0), 0, &mut |m| out.push(m));
        }
        let stop = OperatorCommandV1 {
            kind: CommandKind::Stop as u8,
            ..OperatorCommandV1::default()
        };
        f.on_command(&stop, 10, &mut |m| out.push(m));
        f.advance(5_000_000_000, &mut |m| out.push(m));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].kind, CommandKind::Stop as u8);
    }

    #[test]
    fn a_new_session_flushes_and_is_forwarded_at_once() {
        for stop in [CommandKind::Stop, CommandKind::Resync] {
            let mut f = FilterCore::new(Architecture::III, 0.4, 0.05, 64, 0);
            let mut out = vec![];
            for k in 0..3 {
                f.on_command(&cmd(k, 0), 0, &mut |m| out.push(m));
            }
            let before = out.len();
            let request = OperatorCommandV1 {
                kind: stop as u8,
                ..OperatorCommandV1::default()
            };
            f.on_command(&request, 10, &mut |m| out.push(m));
            f.advance(5_000_000_000, &mut |m| out.push(m));
            assert_eq!(
                out.len(),
                before + 1,
                "{stop:?}: the backlog was not flushed"
            );
            assert_eq!(out[before].kind, stop as u8);
            assert_eq!(out[before].emit_ns, 10);
        }
    }

    #[test]
    fn newer_epoch_flushes_older_backlog_and_older_epoch_is_refused() {
        let mut f = FilterCore::new(Architecture::II, 0.4, 0.05, 64, 0);
        let mut out = vec![];
        for k in 0..3 {
            f.on_command(&cmd(k, 0), 0, &mut |m| out.push(m));
        }
        f.on_command(&cmd(10, 1), 100, &mut |m| out.push(m));
        f.on_command(&cmd(4, 0), 200, &mut |m| out.push(m));
        f.advance(5_000_000_000, &mut |m| out.push(m));
        assert_eq!(
            out.iter().map(|m| (m.index, m.epoch)).collect::<Vec<_>>(),
            vec![(10, 1)]
        );
        assert_eq!(f.stale, 1);
    }
}
