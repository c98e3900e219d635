//! Finding 4 of issue 12: epochs never wrap. The robot-PC stack runs in a time namespace whose
//! CLOCK_MONOTONIC sits just below 2³² ms (49.7 days of uptime; `unshare -T --monotonic`,
//! root). An operator drives before the old 32-bit boundary, so the gateway and the Command
//! Filter learn an epoch just below it; after the clock passed it, `control` is killed and the
//! launcher restarts it. Its first epoch is taken from the clock again: with 32 bits it was
//! smaller than the one the others knew, they refused every command of it, and the robot could
//! not be driven (0/30). With 64 bits it is larger, and a second operator's commands all run.

#![allow(clippy::unwrap_used)]

mod common;

use common::repo;
use common::stack::*;
use ipc_types::ROBOT_WHEEL_CMD_TOPIC;
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::time::Duration;

/// 2³² ms, the old epoch's wrap, in ns.
const WRAP_NS: i64 = (1i64 << 32) * 1_000_000;
/// The namespace's clock starts this far below the wrap (s): room to start the stack and drive.
const BEFORE_WRAP_S: i64 = 45;

fn executed(run: &services::operator::OperatorRun) -> (usize, usize) {
    let c = &run.trace.commands;
    let missing: Vec<u32> = c
        .iter()
        .filter(|c| c.start_ns.is_none())
        .map(|c| c.k)
        .collect();
    if !missing.is_empty() {
        println!(
            "commands that did not start: {missing:?} of 0..{}; notices {:?}",
            c.len(),
            run.notices
        );
    }
    (c.iter().filter(|c| c.start_ns.is_some()).count(), c.len())
}

/// The command filter's count of commands refused as of an older epoch.
fn stale_epochs(stack: &Stack) -> u64 {
    service(&stack.stats(), "command-filter")["counters"]["stale_epoch"]
        .as_u64()
        .unwrap()
}

fn drive(stack: &Stack, gateway: std::net::SocketAddr, name: &str, seconds: f64) -> (usize, usize) {
    let op = stack.operator_config(
        name,
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        seconds,
        "",
    );
    let run =
        services::operator::run_with(&OperatorConfig::load(&op).unwrap(), false, &Shutdown::new())
            .unwrap();
    executed(&run)
}

#[test]
fn a_control_restarted_after_the_old_32_bit_wrap_announces_a_newer_epoch_and_drives() {
    // The namespace's clock = this clock + offset (whole seconds).
    let here_s = services::clock::monotonic_ns() / 1_000_000_000;
    let offset_s = WRAP_NS / 1_000_000_000 - BEFORE_WRAP_S - here_s;
    let offset = |host_ns: i64| host_ns + offset_s * 1_000_000_000;
    let wrap: Vec<String> = [
        "unshare",
        "-T",
        &format!("--monotonic={offset_s}"),
        "--fork",
    ]
    .map(String::from)
    .to_vec();
    let (stack, _, gateway) = Stack::start_with_gateway_wrapped("wrap", "", &[], &wrap);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    // Before the wrap: the gateway and the filter learn an epoch just below it.
    let (ran, issued) = drive(&stack, gateway, "before.toml", 6.0);
    let now_ns = offset(services::clock::monotonic_ns());
    assert!(
        now_ns < WRAP_NS,
        "the first run ended after the wrap ({} s past it): the machine is too slow for this test's \
         {BEFORE_WRAP_S} s",
        (now_ns - WRAP_NS) / 1_000_000_000
    );
    assert!(
        ran + 1 >= issued && issued >= 10,
        "before the wrap {ran}/{issued} ran"
    );
    let epoch_before = wheels.samples().last().unwrap().1.epoch;
    assert!(
        epoch_before < 1 << 32,
        "epoch {epoch_before} is the clock's ms, below the wrap"
    );
    // Past the wrap, control dies and the launcher starts it again.
    let past = Duration::from_nanos((WRAP_NS - now_ns) as u64) + Duration::from_secs(1);
    std::thread::sleep(past);
    kill_and_await_restart(&stack, "control", Duration::from_secs(30));
    let stale_before = stale_epochs(&stack);
    let (ran, issued) = drive(&stack, gateway, "after.toml", 6.0);
    let stale = stale_epochs(&stack) - stale_before;
    let samples = wheels.finish();
    let epoch_after = samples.last().unwrap().1.epoch;
    println!(
        "epoch {epoch_before} before the wrap, {epoch_after} after; {ran}/{issued} commands ran after"
    );
    assert!(
        epoch_after > epoch_before,
        "epoch {epoch_after} after {epoch_before}"
    );
    assert!(
        epoch_after > 1 << 32,
        "the restarted control's epoch {epoch_after} is past the old wrap"
    );
    // Driving again works: the filter refused no command for its epoch (before, it refused
    // them all), and the commands ran (the robot may meet an obstacle of the map on the way,
    // which ends the path: a reason of its own, reported).
    assert_eq!(
        stale, 0,
        "the command filter refused {stale} commands as of an older epoch"
    );
    assert!(
        ran >= 8 && issued >= 12,
        "after the wrap {ran} of {issued} commands ran"
    );
    stack.stop();
}
