//! The operator's traffic is cut for 10 s mid-run (the link emulator drops everything towards
//! the robot): the robot finishes the path it has and stops, none of the commands issued during
//! the outage runs afterwards, and the virtual robot re-synchronises to the real one.

#![allow(clippy::unwrap_used)]

mod common;

use common::repo;
use common::stack::*;
use services::netem::{Netem, NetemConfig, Outage, OutageDirection};
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop::delay::LinkSpec;

#[test]
fn link_cut_for_ten_seconds_robot_stops_no_stale_command_virtual_robot_resyncs() {
    let (stack, _, gateway) = Stack::start_with_gateway("loss", "");
    let truth = TruthRecorder::start(&stack.bus);
    // The emulator's clock starts when it runs: cut local→remote from 6 s to 16 s.
    let (cut_from, cut_len) = (6.0, 10.0);
    let mut cfg = NetemConfig::new(
        "127.0.0.1:0".parse().unwrap(),
        gateway,
        LinkSpec::ideal(),
        LinkSpec::ideal(),
        1,
    );
    cfg.outages = vec![Outage {
        start_s: cut_from,
        duration_s: cut_len,
        direction: OutageDirection::LocalToRemote,
    }];
    let netem = Netem::bind(cfg).unwrap();
    let front = netem.listen_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let netem_thread = std::thread::spawn(move || netem.run(&s2));
    let started = Instant::now();
    let op = stack.operator_config(
        "operator.toml",
        front,
        &repo("scenarios/thesis-sim.toml"),
        24.0,
        "",
    );
    let run =
        services::operator::run_with(&OperatorConfig::load(&op).unwrap(), false, &Shutdown::new())
            .unwrap();
    stop.store(true, Ordering::Relaxed);
    netem_thread.join().unwrap().unwrap();
    let samples = truth.finish();
    let at = |s: f64| {
        let t = started + Duration::from_secs_f64(s);
        samples
            .iter()
            .rev()
            .find(|(when, _)| *when <= t)
            .map(|(_, p)| *p)
            .unwrap()
    };
    // Moving before the cut; standing still once the received path is done (≤ 2 s into the cut).
    assert!(
        at(cut_from).distance(at(cut_from - 2.0)) > 10.0,
        "the robot should drive before the cut"
    );
    let still = at(cut_from + 2.5).distance(at(cut_from + cut_len - 0.2));
    assert!(
        still < 0.1,
        "the robot moved {still:.2} cm while the link was cut"
    );
    // Driving again after the link returned.
    assert!(
        at(cut_from + cut_len + 6.0).distance(at(cut_from + cut_len)) > 10.0,
        "the robot should resume"
    );
    // No command issued during the cut ever ran; later ones did.
    let t0 = run.trace.commands.first().unwrap().issue_ns;
    let in_cut = |c: &teleop::sim::CommandRecord| {
        let s = (c.issue_ns - t0) as f64 / 1e9;
        s > cut_from + 0.5 && s < cut_from + cut_len - 0.5
    };
    let stale: Vec<u32> = run
        .trace
        .commands
        .iter()
        .filter(|c| in_cut(c) && c.start_ns.is_some())
        .map(|c| c.k)
        .collect();
    assert!(
        stale.is_empty(),
        "commands issued during the cut were executed: {stale:?}"
    );
    let late = run
        .trace
        .commands
        .iter()
        .filter(|c| (c.issue_ns - t0) as f64 / 1e9 > cut_from + cut_len + 2.0);
    let (executed, total) = late.fold((0, 0), |(e, n), c| {
        (e + usize::from(c.start_ns.is_some()), n + 1)
    });
    assert!(
        executed * 10 >= total * 8,
        "only {executed} of {total} commands after the cut ran"
    );
    // The robot reported the gap; the virtual robot re-synchronised and matches the real one.
    assert!(
        run.metrics.resyncs >= 2,
        "startup and after the cut: {} resyncs",
        run.metrics.resyncs
    );
    assert!(
        run.notices
            .iter()
            .any(|n| n.reason == services::link::wire::NoticeReason::MissingCommand),
        "{:?}",
        run.notices
    );
    let after: Vec<f64> = run
        .trace
        .commands
        .iter()
        .filter(|c| (c.issue_ns - t0) as f64 / 1e9 > cut_from + cut_len + 2.0)
        .filter_map(|c| Some(c.virtual_pose.distance(c.start_pose?)))
        .collect();
    let worst = after.iter().copied().fold(0.0, f64::max);
    assert!(
        worst < 5.0,
        "virtual and real robot {worst:.2} cm apart after the resync"
    );
    stack.stop();
}
