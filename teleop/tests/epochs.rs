//! Epochs on a lossy link (issue 13): the simulation runs the stack's epoch policy, so a lost
//! epoch announcement recovers as it does on the robot PC.
//!
//! With `resync-on-gap`, every lost command makes the robot drop its path and start a new
//! epoch, announced once. When that announcement is lost too, the operator keeps issuing
//! commands in the old epoch. Before, the simulation refused each of them as stale for the rest
//! of the run (the issue's own scenario at 5 % loss: 2 of 20 seeds of a 123-command script
//! executed 10 commands). Now
//! each stale command is the StaleEpoch notice: the remote site's epoch gate refuses it and
//! sends the announcement again (at most every 250 ms), and the operator adopts the epoch from
//! the first copy that arrives.

mod common;

use teleop::remote::EpochGate;
use teleop::remote::RemoteFeedback;
use teleop::sim::{Architecture, Trace, run};

const SEEDS: u64 = 20;

/// thesis-sim (100 commands over 40 s, the Fig. 4.31 burst) with Bernoulli `loss` on both
/// directions of the link.
fn lossy(loss: f64) -> teleop::scenario::Scenario {
    let mut sc = common::load("thesis-sim");
    sc.file.link.local_to_remote.loss = loss;
    sc.file.link.remote_to_local.loss = loss;
    sc
}

/// When an announcement of `epoch` or of a newer one first reached the operator.
fn first_arrival_of_epoch_at_least(trace: &Trace, epoch: u64) -> Option<i64> {
    trace
        .announcements
        .iter()
        .filter(|a| a.epoch >= epoch)
        .filter_map(|a| a.arrival_ns)
        .min()
}

/// The properties of one run that make a lost announcement recoverable:
/// 1. every stale command is answered: a copy of the announcement goes out within the gate's
///    repeat interval after it arrived at the robot;
/// 2. the operator never issues a command in an older epoch once an announcement of a newer
///    one has reached it (the local site adopts the epoch);
/// 3. once a repeat of a lost announcement reached the operator, the robot takes its commands
///    again: of those issued afterwards that reach the robot in that epoch, the filter
///    releases some (before, the gate or the controller refused every one of them).
///
/// Returns the number of epochs whose first announcement was lost and that the operator
/// adopted anyway, from a repeat.
fn check_run(trace: &Trace, what: &str) -> usize {
    let repeat_ns = EpochGate::<RemoteFeedback>::REPEAT_INTERVAL_NS;
    for s in &trace.stale_refused {
        assert!(
            trace.announcements.iter().any(|a| a.repeat
                && a.epoch == s.announced_epoch
                && (s.at_ns..=s.at_ns + repeat_ns).contains(&a.send_ns)),
            "{what}: command {} of epoch {} refused at {} ns, and epoch {} was not announced \
             again within {repeat_ns} ns",
            s.index,
            s.epoch,
            s.at_ns,
            s.announced_epoch
        );
        let issued = trace
            .commands
            .iter()
            .find(|c| c.k == s.index)
            .expect("a refused command was issued")
            .issue_ns;
        if let Some(t) = first_arrival_of_epoch_at_least(trace, s.epoch + 1) {
            assert!(
                t >= issued,
                "{what}: command {} issued at {issued} ns in epoch {} after epoch {} reached \
                 the operator at {t} ns",
                s.index,
                s.epoch,
                s.epoch + 1
            );
        }
    }
    let mut recovered = 0;
    let firsts: Vec<_> = trace.announcements.iter().filter(|a| !a.repeat).collect();
    for (n, first) in firsts.iter().enumerate() {
        if first.arrival_ns.is_some() {
            continue;
        }
        let Some(adopted_ns) = trace
            .announcements
            .iter()
            .filter(|a| a.repeat && a.epoch == first.epoch)
            .filter_map(|a| a.arrival_ns)
            .min()
        else {
            continue;
        };
        recovered += 1;
        let next_epoch_ns = firsts.get(n + 1).map_or(i64::MAX, |a| a.send_ns);
        let mut later = trace
            .commands
            .iter()
            .filter(|c| c.issue_ns > adopted_ns && c.arrival_ns.is_some_and(|t| t < next_epoch_ns));
        let offered = later.clone().count();
        assert!(
            offered == 0 || later.any(|c| c.emit_ns.is_some()),
            "{what}: epoch {} reached the operator at {adopted_ns} ns, yet none of the {offered} \
             commands issued after it was released",
            first.epoch
        );
    }
    recovered
}

/// At 5 % loss some runs lose the first announcement of an epoch; each recovers it from a
/// repeat, and the robot takes the operator's commands again.
#[test]
fn a_lost_epoch_announcement_is_repeated_and_the_run_recovers_at_5_percent_loss() {
    let sc = lossy(0.05);
    let mut recovered = 0;
    for arch in [Architecture::III, Architecture::Final] {
        for seed in 0..SEEDS {
            recovered += check_run(&run(&sc, arch, seed), &format!("{arch} seed {seed}"));
        }
    }
    assert!(
        recovered > 0,
        "no seed lost an epoch's first announcement: the test no longer exercises the repeat"
    );
}

/// At 30 % loss many announcements are lost at least once. Each stale command is still
/// answered, and a run ends with the operator in an older epoch than the robot only when every
/// copy of the robot's last announcement was lost.
#[test]
fn heavy_loss_leaves_the_operator_behind_only_when_every_copy_was_lost() {
    let sc = lossy(0.3);
    let mut recovered = 0;
    for arch in [Architecture::III, Architecture::Final] {
        for seed in 0..SEEDS {
            let what = format!("{arch} seed {seed}");
            let trace = run(&sc, arch, seed);
            recovered += check_run(&trace, &what);
            // Each stale command the operator sent after the last new epoch was answered with
            // a repeat; the operator is behind at the end only if every copy sent after it was
            // lost as well.
            let end_ns = trace.ticks.last().map_or(0, |t| t.t_ns);
            let last_epoch_ns = trace
                .announcements
                .iter()
                .filter(|a| a.epoch == trace.epoch_remote)
                .map(|a| a.send_ns)
                .min();
            if trace.epoch_local != trace.epoch_remote {
                let delivered = trace
                    .announcements
                    .iter()
                    .filter(|a| a.epoch == trace.epoch_remote)
                    .any(|a| a.arrival_ns.is_some_and(|t| t <= end_ns));
                assert!(
                    !delivered,
                    "{what}: a copy of epoch {} arrived but the operator ended in epoch {} \
                     (announced from {last_epoch_ns:?} ns)",
                    trace.epoch_remote, trace.epoch_local
                );
            }
        }
    }
    assert!(recovered > 0, "no epoch was recovered from a repeat");
}
