//! `command-filter`: the DEVS Command Filter of spec §7–8.1 between `operator/command` and
//! `filter/command`. Architecture II emits commands T apart, III and final T_p apart; direct
//! and I pass every command through on arrival. An operator stop bypasses the queue: it flushes
//! everything and is forwarded at once.

use super::common::{Service, finish};
use super::convert::{filter_message, uplink};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use crate::stack::remote_params;
use ipc_types::*;
use rt_config::ServiceKind;
use std::path::Path;
use teleop::remote::{RemoteFilter, RemoteParams};

/// What `health/command-filter`'s counters mean.
pub const COUNTERS: [&str; 4] = ["backlog", "stale_epoch", "publish_errors", ""];

/// The filter without its ports: [`RemoteFilter`] between `operator/command` and
/// `filter/command`.
#[derive(Debug)]
pub struct FilterCore {
    filter: RemoteFilter,
}

impl FilterCore {
    /// The filter of `params.architecture`, its clock starting at `now_ns`.
    pub fn new(params: &RemoteParams, now_ns: i64) -> Self {
        Self {
            filter: RemoteFilter::new(params.filter(), now_ns),
        }
    }

    pub fn backlog(&self) -> usize {
        self.filter.backlog()
    }

    /// Commands refused because their epoch was older than the newest seen.
    pub fn stale(&self) -> u64 {
        self.filter.counters().stale_epoch
    }

    /// Time of the filter's next internal event.
    pub fn next_event_ns(&self) -> Option<i64> {
        self.filter.next_event_ns()
    }

    /// An operator command arrived at `now_ns`; emissions go to `out`. An unknown kind never
    /// reaches the robot.
    pub fn on_command(
        &mut self,
        c: &OperatorCommandV2,
        now_ns: i64,
        out: &mut impl FnMut(FilterCommandV2),
    ) {
        if let Some(u) = uplink(c) {
            self.filter
                .on_uplink(&u, now_ns, &mut |o| out(filter_message(&o)));
        }
    }

    /// Runs the filter to `now_ns`.
    pub fn advance(&mut self, now_ns: i64, out: &mut impl FnMut(FilterCommandV2)) {
        self.filter
            .advance(now_ns, &mut |o| out(filter_message(&o)));
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::CommandFilter, config)?;
    let cfg = &svc.cfg;
    let mut core = FilterCore::new(&remote_params(cfg), monotonic_ns());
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
        let mut publish = |m: FilterCommandV2| {
            if output.publish(m, stamp_i64(m.emit_ns)).is_err() {
                errors += 1;
            }
        };
        core.advance(now, &mut publish);
        input.drain(now, |c| core.on_command(c, now, &mut publish));
        health.counters_mut()[0] = core.backlog() as u64;
        health.counters_mut()[1] = core.stale();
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
    use teleop::Architecture;

    fn filter(arch: Architecture, queue_capacity: usize) -> FilterCore {
        let params = RemoteParams {
            queue_capacity,
            ..RemoteParams::thesis(arch)
        };
        FilterCore::new(&params, 0)
    }

    fn cmd(index: u32, epoch: u64) -> OperatorCommandV2 {
        OperatorCommandV2 {
            index,
            epoch,
            v_cm_s: 10.0,
            kind: CommandKind::Command as u8,
            ..OperatorCommandV2::default()
        }
    }

    #[test]
    fn architecture_ii_spaces_outputs_t_apart() {
        let mut f = filter(Architecture::II, 64);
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
        let mut f = filter(Architecture::I, 64);
        let mut out = vec![];
        f.on_command(&cmd(0, 0), 5, &mut |m| out.push(m));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].emit_ns, 5);
    }

    #[test]
    fn stop_flushes_and_is_forwarded_at_once() {
        let mut f = filter(Architecture::II, 64);
        let mut out = vec![];
        for k in 0..3 {
            f.on_command(&cmd(k, 0), 0, &mut |m| out.push(m));
        }
        let stop = OperatorCommandV2 {
            kind: CommandKind::Stop as u8,
            ..OperatorCommandV2::default()
        };
        f.on_command(&stop, 10, &mut |m| out.push(m));
        f.advance(5_000_000_000, &mut |m| out.push(m));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].kind, CommandKind::Stop as u8);
    }

    #[test]
    fn a_new_session_flushes_and_is_forwarded_at_once() {
        for stop in [CommandKind::Stop, CommandKind::Resync] {
            let mut f = filter(Architecture::III, 64);
            let mut out = vec![];
            for k in 0..3 {
                f.on_command(&cmd(k, 0), 0, &mut |m| out.push(m));
            }
            let before = out.len();
            let request = OperatorCommandV2 {
                kind: stop as u8,
                ..OperatorCommandV2::default()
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
        let mut f = filter(Architecture::II, 64);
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
        assert_eq!(f.stale(), 1);
    }
}
