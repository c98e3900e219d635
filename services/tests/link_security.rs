//! Hostile datagrams at a running gateway: each kind is dropped and counted by reason, nothing
//! of them reaches `operator/command`, and the robot does not move; a datagram of the session
//! replayed later is rejected.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use ipc_types::{CommandKind, OPERATOR_COMMAND_TOPIC};
use services::link::Message;
use services::link::fuzz::fuzz_key;
use services::link::keys::write_secret_file;
use services::link::wire::{self, Command};
use std::net::UdpSocket;
use std::time::Duration;

#[test]
fn bad_datagrams_are_dropped_by_reason_and_the_robot_never_moves() {
    let (stack, keys, gateway) = Stack::start_with_gateway("sec", "");
    let truth = TruthRecorder::start(&stack.bus);
    let commands = Recorder::start(&stack.bus, OPERATOR_COMMAND_TOPIC);
    let robot = stack.robot_public_key();
    // A genuine session, and in it a genuine motion command, full speed ahead, of an epoch
    // the robot does not run: the gateway must not publish it.
    let mut op = LinkClient::new(&keys.operator_key, robot, gateway);
    op.connect();
    // The robot's announcement of its epoch for the session: from here on the gateway knows
    // that epoch 0 is stale.
    op.await_resync();
    let cmd = Message::Command(Command {
        index: 0,
        after_stop: 0,
        epoch: 0,
        v_cm_s: 30.0,
        omega_rad_s: 0.0,
        issue_ns: 0,
    });
    let genuine = op.seal(&cmd);
    let copy = op.seal(&cmd);
    let mut tampered = op.seal(&cmd);
    tampered[40] ^= 1;
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let send = |b: &[u8]| {
        op.send(b);
        std::thread::sleep(Duration::from_millis(5));
    };
    send(&genuine);
    // Replayed: the same datagram again.
    send(&genuine);
    // Truncated and oversized.
    send(&genuine[..20]);
    send(&[0x59u8; 600]);
    // Tampered ciphertext (of a datagram not yet seen: one already accepted is a replay
    // whatever else changed), and the header's session index changed.
    send(&tampered);
    let mut h = genuine.clone();
    h[5] ^= 1;
    send(&h);
    // Garbage, and a version-1 datagram.
    send(b"this is not a yonder datagram at all, just text, long enough to look like one");
    let mut v1 = genuine.clone();
    v1[2] = 1;
    send(&v1);
    // The genuine command from another address (a copy raced by someone else).
    sock.send_to(&copy, gateway).unwrap();
    // A handshake made for another robot's key, and one by an operator not on the list.
    let dir = stack.dir();
    write_secret_file(&dir.join("stranger.key"), &fuzz_key(0x99), false).unwrap();
    let mut other_robot =
        LinkClient::new(&dir.join("stranger.key"), fuzz_key(0x55).public(), gateway);
    let mut init = [0u8; wire::INIT_LEN];
    other_robot.link.poll(0, 1, &mut init).unwrap();
    other_robot.send(&init);
    let mut stranger = LinkClient::new(&dir.join("stranger.key"), robot, gateway);
    stranger.link.poll(0, 1, &mut init).unwrap();
    stranger.send(&init);
    let answers = stranger.drain(Duration::from_millis(500));
    assert!(
        answers.contains(&services::link::OperatorEvent::Refused),
        "{answers:?}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    let stats = stack.stats();
    let link = &stats["link"];
    let d = &link["dropped_by_reason"];
    let n = |r: &str| d[r].as_u64().unwrap_or_else(|| panic!("no {r} in {link}"));
    assert_eq!(n("replayed"), 1, "{link}");
    assert_eq!(n("too-short"), 1, "{link}");
    assert_eq!(n("too-long"), 1, "{link}");
    assert_eq!(n("auth-failed"), 1, "tampered: {link}");
    assert_eq!(n("unknown-session"), 1, "index changed: {link}");
    assert_eq!(n("bad-magic"), 1, "garbage: {link}");
    assert_eq!(n("bad-version"), 1, "{link}");
    assert_eq!(n("wrong-address"), 1, "{link}");
    assert_eq!(n("bad-mac1"), 1, "another robot's key: {link}");
    assert_eq!(n("unknown-peer"), 1, "a key not on the list: {link}");
    // Nothing of them reached the command topic: only the session's start (a resync).
    let published = commands.finish();
    assert!(
        published
            .iter()
            .all(|(_, c)| c.kind() == Some(CommandKind::Resync)),
        "{published:?}"
    );
    let samples = truth.finish();
    let first = samples.first().unwrap().1;
    let moved = samples
        .iter()
        .map(|(_, p)| p.distance(first))
        .fold(0.0, f64::max);
    assert!(moved < 1e-6, "the robot moved {moved} cm");
    stack.stop();
}
