//! Hostile datagrams at a running gateway: each kind is dropped and counted by reason, nothing
//! reaches `operator/command`, and the robot does not move; a captured datagram replayed later
//! is rejected.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use services::link::keys::Keys;
use services::link::wire::{self, Direction, Message};
use services::link::{LinkSender, session_id, unix_ms_now};
use std::net::UdpSocket;
use std::time::Duration;

#[test]
fn bad_datagrams_are_dropped_by_reason_and_the_robot_never_moves() {
    let (stack, keys, gateway) = Stack::start_with_gateway("sec", "");
    let truth = TruthRecorder::start(&stack.bus);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let now_session = session_id(unix_ms_now(), 7);
    let mut sender = LinkSender::new(keys.clone(), Direction::LocalToRemote, now_session);
    let mut buf = [0u8; 512];
    // A genuine motion command, full speed ahead, of an epoch the robot does not run: the
    // gateway must not publish it.
    let cmd = Message::Command(wire::Command {
        index: 0,
        epoch: 0,
        v_cm_s: 30.0,
        omega_rad_s: 0.0,
        issue_ns: 0,
    });
    let n = sender.seal(&cmd, 1, &mut buf).unwrap();
    let genuine = buf[..n].to_vec();
    let send = |b: &[u8]| {
        sock.send_to(b, gateway).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    };
    send(&genuine);
    // Replayed: the same datagram again.
    send(&genuine);
    // Truncated and oversized.
    send(&genuine[..20]);
    send(&[0x59u8; 600]);
    // Tampered ciphertext and tampered header.
    let mut t = genuine.clone();
    t[40] ^= 1;
    send(&t);
    let mut h = genuine.clone();
    h[20] ^= 1;
    send(&h);
    // Sealed with another key.
    let mut other = LinkSender::new(
        Keys::from_bytes(&[9u8; 32]),
        Direction::LocalToRemote,
        now_session + 1,
    );
    let n = other.seal(&cmd, 2, &mut buf).unwrap();
    send(&buf[..n]);
    // Garbage.
    send(b"this is not a yonder datagram at all, just text");
    // An old session: a newer one is followed first, then the older one is refused.
    let mut newer = LinkSender::new(keys.clone(), Direction::LocalToRemote, now_session + 1000);
    let n = newer
        .seal(&Message::Ping(wire::Ping { t1_ns: 5 }), 3, &mut buf)
        .unwrap();
    send(&buf[..n]);
    let n = sender
        .seal(&Message::Ping(wire::Ping { t1_ns: 6 }), 4, &mut buf)
        .unwrap();
    send(&buf[..n]);
    std::thread::sleep(Duration::from_millis(1500));
    let stats = stack.stats();
    let link = &stats["link"];
    let d = &link["dropped_by_reason"];
    assert_eq!(
        d["replayed"].as_u64().unwrap(),
        2,
        "replay and old session: {link}"
    );
    assert!(
        d["malformed"].as_u64().unwrap() >= 2,
        "truncated, garbage: {link}"
    );
    assert_eq!(d["oversized"].as_u64().unwrap(), 1, "{link}");
    assert_eq!(
        d["unauthenticated"].as_u64().unwrap(),
        3,
        "tampered ×2 and wrong key: {link}"
    );
    // Nothing reached the command topic.
    let filter = stats["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "operator/command" && t["service"] == "command-filter")
        .unwrap();
    assert_eq!(filter["rate_hz"].as_f64().unwrap(), 0.0, "{filter}");
    let samples = truth.finish();
    let first = samples.first().unwrap().1;
    let moved = samples
        .iter()
        .map(|(_, p)| p.distance(first))
        .fold(0.0, f64::max);
    assert!(moved < 1e-6, "the robot moved {moved} cm");
    stack.stop();
}
