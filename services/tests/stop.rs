//! The stop that always arrives, end to end, against a real stack with the gateway:
//!
//! * A person drives with the arrow keys (`yonder run operator --keyboard` in a pseudo
//!   terminal) and presses space: the robot stops within 3 control periods of the stop's
//!   arrival at the gateway (counted in `robot/wheel_cmd` ticks after the stop's arrival stamp
//!   on `operator/command`), holds still, and the status line in the terminal says
//!   "STOPPED, acknowledged".
//! * The stop datagram is dropped by `yonder netem` (its exact length, once): the operator
//!   resends it a ping period later, the robot executes and acknowledges it, stays stopped
//!   while the operator stands still, and drives again only when the operator does.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::{YONDER, repo};
use ipc_types::{CommandKind, OPERATOR_COMMAND_TOPIC, OperatorCommandV2, ROBOT_WHEEL_CMD_TOPIC};
use services::netem::{DropLength, Netem, NetemConfig, OutageDirection};
use services::operator::Driver;
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::io::{Read, Write};
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use teleop::operator::{Operator, OperatorAction, OperatorView};
use teleop::{Pose, Twist};

/// The control period of the test stack (ns).
const PERIOD_NS: u64 = 50_000_000;

fn first_stop(commands: &[(Instant, OperatorCommandV2)]) -> &OperatorCommandV2 {
    &commands
        .iter()
        .find(|(_, c)| c.kind() == Some(CommandKind::Stop))
        .expect("a stop reached operator/command")
        .1
}

/// A pseudo terminal: (master, slave).
fn openpty() -> (std::fs::File, OwnedFd) {
    let (mut master, mut slave) = (0, 0);
    // SAFETY: openpty fills the two descriptors; null name, termios and winsize are allowed.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: both descriptors were just opened and are owned here.
    unsafe {
        (
            std::fs::File::from_raw_fd(master),
            OwnedFd::from_raw_fd(slave),
        )
    }
}

#[test]
fn space_in_the_terminal_stops_the_robot_within_three_control_periods_and_says_so() {
    let (stack, _, gateway) = Stack::start_with_gateway("stopkey", "");
    let commands = Recorder::start(&stack.bus, OPERATOR_COMMAND_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        60.0,
        "",
    );
    let text = std::fs::read_to_string(&op)
        .unwrap()
        .replace("status = false", "status = true");
    std::fs::write(&op, text).unwrap();
    let (mut master, slave) = openpty();
    let child = Command::new(YONDER)
        .args([
            "run",
            "operator",
            "--keyboard",
            "--config",
            op.to_str().unwrap(),
        ])
        .stdin(Stdio::from(slave.try_clone().unwrap()))
        .stdout(Stdio::from(slave.try_clone().unwrap()))
        .stderr(Stdio::from(slave))
        .spawn()
        .unwrap();
    let mut operator = common::Watched::without_pipes(child);
    // What the person sees, collected from the terminal.
    let screen = Arc::new(Mutex::new(String::new()));
    let (s2, mut reader) = (screen.clone(), master.try_clone().unwrap());
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = reader.read(&mut buf) {
            if n == 0 {
                break;
            }
            s2.lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
    let wait_for = |what: &str, timeout: Duration| {
        let t0 = Instant::now();
        while !screen.lock().unwrap().contains(what) {
            assert!(
                t0.elapsed() < timeout,
                "the terminal never showed {what:?}:\n{}",
                screen.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    wait_for("arrow keys change speed", Duration::from_secs(20));
    // Drive: three presses of the up arrow, for a few seconds.
    for _ in 0..3 {
        master.write_all(b"\x1b[A").unwrap();
    }
    std::thread::sleep(Duration::from_secs(4));
    let pressed = Instant::now();
    master.write_all(b" ").unwrap();
    wait_for("STOPPED, acknowledged", Duration::from_secs(10));
    let acknowledged = pressed.elapsed();
    std::thread::sleep(Duration::from_secs(2));
    let held_until = services::clock::monotonic_ns() as u64;
    master.write_all(b"q").unwrap();
    let status = operator.wait(Duration::from_secs(30));
    assert!(
        status.success(),
        "operator exit {status:?}:\n{}",
        screen.lock().unwrap()
    );
    let commands = commands.finish();
    let wheels = wheels.finish();
    let stop = first_stop(&commands);
    let moving_before = wheels
        .iter()
        .filter(|(_, w)| w.header.origin_ns < stop.arrival_ns)
        .any(|(_, w)| w.v_cm_s > 0.0);
    assert!(moving_before, "the robot never drove before the stop");
    let (ticks, still) = ticks_to_stop(&wheels, stop.arrival_ns, held_until);
    println!(
        "keyboard stop: executed {ticks} control tick(s) after its arrival (≤ 3 × {} ms); the \
         status line said \"STOPPED, acknowledged\" {:.0} ms after the key press",
        PERIOD_NS / 1_000_000,
        acknowledged.as_secs_f64() * 1e3
    );
    assert!(
        ticks <= 3,
        "the stop took {ticks} control periods after its arrival"
    );
    assert!(still, "the robot moved while the stop held");
    assert_eq!(stop.stop_id, 1);
    stack.stop();
}

/// Drives for 10 periods, stops, stands still for 10, drives 5, done.
struct StopAndGo;

impl Operator for StopAndGo {
    fn next_command(&mut self, i: u32, _: Pose, _: &dyn OperatorView) -> OperatorAction {
        match i {
            0..10 => OperatorAction::Drive(Twist::new(15.0, 0.0)),
            10 => OperatorAction::Stop,
            11..21 => OperatorAction::Drive(Twist::ZERO),
            21..26 => OperatorAction::Drive(Twist::new(15.0, 0.0)),
            _ => OperatorAction::Done,
        }
    }
}

#[test]
fn a_stop_dropped_by_the_link_emulator_is_resent_acknowledged_and_held() {
    let (stack, _, gateway) = Stack::start_with_gateway("stopdrop", "");
    let commands = Recorder::start(&stack.bus, OPERATOR_COMMAND_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let mut cfg = NetemConfig::new(
        "127.0.0.1:0".parse().unwrap(),
        gateway,
        teleop::delay::LinkSpec::ideal(),
        teleop::delay::LinkSpec::ideal(),
        1,
    );
    // The first stop datagram (64 bytes: no other datagram towards the robot has that
    // length) never arrives.
    cfg.drop_lengths = vec![DropLength {
        len: services::link::wire::MessageType::Stop.datagram_len(),
        count: 1,
        direction: OutageDirection::LocalToRemote,
    }];
    let netem = Netem::bind(cfg).unwrap();
    let front = netem.listen_addr().unwrap();
    let stop_flag = Arc::new(AtomicBool::new(false));
    let s2 = stop_flag.clone();
    let netem_thread = std::thread::spawn(move || netem.run(&s2));
    let op = stack.operator_config(
        "operator.toml",
        front,
        &repo("scenarios/thesis-sim.toml"),
        60.0,
        "",
    );
    let run = services::operator::run_with_driver(
        &OperatorConfig::load(&op).unwrap(),
        Driver::Other(Box::new(StopAndGo)),
        &Shutdown::new(),
        &services::clock::MonotonicClock,
    )
    .unwrap();
    stop_flag.store(true, Ordering::Relaxed);
    let netem_stats = netem_thread.join().unwrap().unwrap();
    let commands = commands.finish();
    let wheels = wheels.finish();
    println!(
        "stop sends {:?}; acknowledged {:?}; netem dropped {} by length",
        run.stop_sends, run.stop_acks, netem_stats.local_to_remote.dropped_by_length
    );
    assert_eq!(
        netem_stats.local_to_remote.dropped_by_length, 1,
        "the first stop was dropped"
    );
    let sends: Vec<_> = run.stop_sends.iter().filter(|s| s.stop_id == 1).collect();
    assert!(sends.len() >= 2, "stop 1 was not resent: {sends:?}");
    // Resent a ping period (500 ms) after the first send.
    assert!(
        sends[1].sent_ns - sends[0].sent_ns >= 500_000_000,
        "{sends:?}"
    );
    assert_eq!(
        run.stop_acks.len(),
        1,
        "acks {:?}; notices {:?}; rx {}; stop commands at the robot {:?}; stack:\n{}",
        run.stop_acks,
        run.notices,
        run.rx,
        commands
            .iter()
            .filter(|(_, c)| c.kind() == Some(CommandKind::Stop))
            .map(|(_, c)| (c.stop_id, c.arrival_ns))
            .collect::<Vec<_>>(),
        stack.output()
    );
    assert_eq!(run.stop_acks[0].0, 1);
    let stop = first_stop(&commands);
    assert_eq!(stop.stop_id, 1);
    // The first command of the operator's driving again (after_stop 1) is where the hold ends.
    let again = commands
        .iter()
        .find(|(_, c)| c.kind() == Some(CommandKind::Command) && c.after_stop == 1)
        .expect("the operator drove again after the stop")
        .1;
    let (ticks, still) = ticks_to_stop(&wheels, stop.arrival_ns, again.arrival_ns);
    assert!(
        ticks <= 3,
        "the stop took {ticks} control periods after its arrival"
    );
    assert!(
        still,
        "the robot moved while the operator stood still after the stop"
    );
    let moved_after = wheels
        .iter()
        .filter(|(_, w)| w.header.origin_ns > again.arrival_ns)
        .any(|(_, w)| w.v_cm_s > 0.0);
    assert!(
        moved_after,
        "the robot did not drive again when the operator did"
    );
    // Every command issued before the stop or after it ran; none while the operator stood.
    let missing: Vec<u32> = run
        .trace
        .commands
        .iter()
        .filter(|c| c.start_ns.is_none())
        .map(|c| c.k)
        .collect();
    assert_eq!(run.trace.commands.len(), 15);
    assert!(
        missing.is_empty(),
        "commands that did not start: {missing:?}; notices {:?}",
        run.notices
    );
    stack.stop();
}
