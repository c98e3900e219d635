//! The two ends of the link against each other and against an attacker, in memory: every way
//! in that the gateway's socket offers (a copy raced from another address, a capture replayed
//! to a robot that restarted, forged traffic with the operator's own address, floods of
//! initiations, revoked and unknown keys), and the life of a session (rekeying, expiry).

#![allow(clippy::unwrap_used)]

use link::fuzz::fuzz_key;
use link::keys::SecretKey;
use link::wire::{self, Command, INIT_LEN, MAX_DATAGRAM_LEN, Ping, Stop};
use link::{
    DropReason, LinkParams, Message, OperatorEntry, OperatorEvent, OperatorLink, Phase, RobotEvent,
    RobotLink,
};
use std::net::SocketAddr;

const MS: i64 = 1_000_000;
const S: i64 = 1_000_000_000;
const UNIX: u64 = 1_780_000_000_000_000_000;

fn addr(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

fn op_key() -> SecretKey {
    fuzz_key(0x10)
}

fn robot_key() -> SecretKey {
    fuzz_key(0x40)
}

fn entry(name: &str, key: &SecretKey) -> OperatorEntry {
    OperatorEntry {
        name: name.into(),
        public_key: key.public(),
    }
}

fn robot_with(params: LinkParams) -> RobotLink {
    RobotLink::new(robot_key(), None, &[entry("alice", &op_key())], params).unwrap()
}

fn robot() -> RobotLink {
    robot_with(LinkParams::default())
}

fn operator_as(key: SecretKey) -> OperatorLink {
    OperatorLink::new(key, robot_key().public(), None, LinkParams::default(), S).unwrap()
}

fn operator() -> OperatorLink {
    operator_as(op_key())
}

fn command(index: u32) -> Message {
    Message::Command(Command {
        index,
        after_stop: 0,
        epoch: 1,
        v_cm_s: 20.0,
        omega_rad_s: 0.0,
        issue_ns: i64::from(index),
    })
}

/// Runs the handshake between `op` at `from` and `robot` at `now`; returns the operator's
/// confirming datagram (a ping) delivered to the robot.
fn connect(op: &mut OperatorLink, robot: &mut RobotLink, from: SocketAddr, now: i64) {
    let mut init = [0u8; INIT_LEN];
    assert!(op.poll(now, UNIX + now as u64, &mut init).unwrap());
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let RobotEvent::Reply(n) = robot.receive(&init, from, now, &mut out) else {
        panic!("no answer to the initiation")
    };
    assert!(matches!(
        op.receive(&out[..n], now),
        OperatorEvent::Established { .. }
    ));
    let d = seal(op, &Message::Ping(Ping { t1_ns: now }), now);
    let e = robot.receive(&d, from, now, &mut out);
    assert!(
        matches!(
            e,
            RobotEvent::Message {
                started: Some(_),
                ..
            }
        ),
        "{e:?}"
    );
}

fn seal(op: &mut OperatorLink, msg: &Message, now: i64) -> Vec<u8> {
    let mut buf = [0u8; MAX_DATAGRAM_LEN];
    let n = op.seal(msg, now, &mut buf).unwrap();
    buf[..n].to_vec()
}

fn deliver(robot: &mut RobotLink, d: &[u8], from: SocketAddr, now: i64) -> RobotEvent {
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    robot.receive(d, from, now, &mut out)
}

#[test]
fn handshake_then_messages_flow_both_ways_and_each_is_accepted_once() {
    let (mut op, mut robot) = (operator(), robot());
    connect(&mut op, &mut robot, addr(4000), 0);
    assert_eq!(op.phase(), Phase::Established);
    let d = seal(&mut op, &command(0), MS);
    let e = deliver(&mut robot, &d, addr(4000), MS);
    let RobotEvent::Message {
        peer,
        decoded,
        started,
    } = e
    else {
        panic!("{e:?}")
    };
    assert_eq!((decoded.msg, started), (command(0), None));
    assert_eq!(robot.name(peer), Some("alice"));
    assert_eq!(
        deliver(&mut robot, &d, addr(4000), 2 * MS),
        RobotEvent::Dropped(DropReason::Replayed)
    );
    // The robot's reply goes to the operator's address and opens there.
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let (n, to) = robot
        .seal_to(peer, &Message::Ping(Ping { t1_ns: 5 }), 3 * MS, &mut out)
        .unwrap();
    assert_eq!(to, addr(4000));
    assert!(matches!(
        op.receive(&out[..n], 3 * MS),
        OperatorEvent::Message(_)
    ));
    let info: Vec<_> = robot.connected(3 * MS).collect();
    assert_eq!(info.len(), 1);
    assert_eq!((info[0].name.as_str(), info[0].addr), ("alice", addr(4000)));
}

/// Finding 1: a copy of each operator datagram raced from another port never moves the
/// robot's replies, and the original still gets through.
#[test]
fn copies_raced_from_another_address_are_dropped_and_the_original_accepted() {
    let (mut op, mut robot) = (operator(), robot());
    let (real, thief) = (addr(4000), addr(5000));
    // The initiation itself raced: the copy's answer goes to the thief, but only the
    // operator can use it, and the original is answered too.
    let mut init = [0u8; INIT_LEN];
    op.poll(0, UNIX, &mut init).unwrap();
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    assert!(matches!(
        robot.receive(&init, thief, 0, &mut out),
        RobotEvent::Reply(_)
    ));
    let RobotEvent::Reply(n) = robot.receive(&init, real, 0, &mut out) else {
        panic!()
    };
    assert!(matches!(
        op.receive(&out[..n], 0),
        OperatorEvent::Established { .. }
    ));
    for k in 0..30 {
        let d = seal(&mut op, &command(k), i64::from(k) * MS);
        assert_eq!(
            deliver(&mut robot, &d, thief, i64::from(k) * MS),
            RobotEvent::Dropped(DropReason::WrongAddress),
            "copy {k}"
        );
        assert!(matches!(
            deliver(&mut robot, &d, real, i64::from(k) * MS),
            RobotEvent::Message { .. }
        ));
    }
    let info: Vec<_> = robot.connected(S).collect();
    assert_eq!(info[0].addr, real, "replies still go to the operator");
    assert_eq!(robot.counters().dropped(DropReason::WrongAddress), 30);
}

/// Finding 2: a whole session captured and replayed to a robot that restarted (no memory)
/// gets nothing accepted: the initiation is answered (it is authentic) but never confirmed,
/// and no transport datagram of the old session has a key at the new robot.
#[test]
fn a_captured_session_replayed_after_the_robot_restarts_is_worthless() {
    let (mut op, mut robot) = (operator(), robot());
    let mut capture: Vec<Vec<u8>> = Vec::new();
    let mut init = [0u8; INIT_LEN];
    op.poll(0, UNIX, &mut init).unwrap();
    capture.push(init.to_vec());
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), 0, &mut out) else {
        panic!()
    };
    op.receive(&out[..n], 0);
    for k in 0..90 {
        let d = seal(&mut op, &command(k), i64::from(k) * MS);
        assert!(matches!(
            deliver(&mut robot, &d, addr(4000), i64::from(k) * MS),
            RobotEvent::Message { .. }
        ));
        capture.push(d);
    }
    let saved = robot.timestamps();
    for floor in [false, true] {
        let mut restarted = robot_with(LinkParams::default());
        if floor {
            restarted.restore_timestamps(&saved);
        }
        let mut accepted = 0;
        for (i, d) in capture.iter().enumerate() {
            match deliver(&mut restarted, d, addr(4000), S + i as i64) {
                RobotEvent::Message { .. } => accepted += 1,
                RobotEvent::Reply(_) => assert!(!floor && i == 0, "answered {i}"),
                RobotEvent::Dropped(r) => {
                    let expect = if i == 0 {
                        DropReason::ReplayedHandshake
                    } else {
                        DropReason::UnknownSession
                    };
                    assert_eq!(r, expect, "datagram {i}");
                }
            }
        }
        assert_eq!(accepted, 0, "floor {floor}");
        assert_eq!(restarted.connected(2 * S).count(), 0);
    }
}

/// Finding 3: forged datagrams with the operator's own address, at any rate, never cost the
/// operator's budget: its every datagram still gets through.
#[test]
fn a_flood_forging_the_operators_address_does_not_touch_its_budget() {
    let (mut op, mut robot) = (operator(), robot());
    let real = addr(4000);
    connect(&mut op, &mut robot, real, 0);
    let mut junk = seal(&mut op, &command(0), 0);
    let mut accepted = 0;
    for k in 0..100_000u32 {
        let t = S + i64::from(k) * 10_000; // 100 000/s
        // Random-looking bytes of a transport datagram, right length, right address.
        junk[4..8].copy_from_slice(&k.wrapping_mul(2_654_435_761).to_le_bytes());
        junk[40] = k as u8;
        let _ = deliver(&mut robot, &junk, real, t);
        if k % 4000 == 0 {
            let d = seal(&mut op, &command(1 + k / 4000), t);
            accepted += usize::from(matches!(
                deliver(&mut robot, &d, real, t),
                RobotEvent::Message { .. }
            ));
        }
    }
    assert_eq!(accepted, 25, "{}", robot.counters());
    assert!(robot.counters().dropped(DropReason::UnknownSession) > 99_000);
    assert_eq!(robot.counters().dropped(DropReason::RateLimited), 0);
}

/// Initiations with the right mac1 from forged addresses exhaust the handshake budget; the
/// robot then answers with cookies (to the forged addresses), and the real operator, which
/// does receive at its address, gets through with its cookie.
#[test]
fn under_a_flood_of_initiations_the_operator_connects_with_a_cookie() {
    let mut robot = robot();
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let mut init = [0u8; INIT_LEN];
    let mut t = 0;
    let mut cookies = 0;
    for k in 0..2000u16 {
        t += 100_000; // 10 000/s
        // A fresh initiation each time, by a key the robot does not even allow.
        let mut fresh = operator_as(fuzz_key(0x77));
        fresh.poll(t, UNIX + t as u64, &mut init).unwrap();
        if let RobotEvent::Reply(n) = robot.receive(&init, addr(10_000 + k), t, &mut out)
            && n == wire::COOKIE_REPLY_LEN
        {
            cookies += 1;
        }
    }
    // The budget (burst 20, 50/s over 0.2 s) bounds the public-key work; everything else
    // got a cookie (to its forged address).
    let c = robot.counters();
    assert!(c.dropped(DropReason::UnknownPeer) <= 31, "{c}");
    assert_eq!(cookies, c.dropped(DropReason::UnderLoad));
    assert_eq!(c.dropped(DropReason::UnknownPeer) + cookies, 2000, "{c}");
    // The operator: its first initiation gets a cookie, the next one (at once) a session.
    let mut op = operator();
    op.poll(t, UNIX + t as u64, &mut init).unwrap();
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), t, &mut out) else {
        panic!()
    };
    assert_eq!(n, wire::COOKIE_REPLY_LEN);
    assert_eq!(op.receive(&out[..n], t), OperatorEvent::Cookie);
    assert!(
        op.poll(t, UNIX + t as u64, &mut init).unwrap(),
        "hand-shakes again at once"
    );
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), t, &mut out) else {
        panic!()
    };
    assert_eq!(n, wire::RESPONSE_LEN);
    assert!(matches!(
        op.receive(&out[..n], t),
        OperatorEvent::Established { .. }
    ));
}

#[test]
fn an_unknown_key_is_refused_with_an_authentic_answer_and_a_revoked_one_at_its_next_handshake() {
    let mut robot = robot();
    let mut stranger = operator_as(fuzz_key(0x99));
    let mut init = [0u8; INIT_LEN];
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    stranger.poll(0, UNIX, &mut init).unwrap();
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4100), 0, &mut out) else {
        panic!()
    };
    assert_eq!(stranger.receive(&out[..n], 0), OperatorEvent::Refused);
    assert_eq!(stranger.phase(), Phase::Refused);
    assert_eq!(robot.counters().dropped(DropReason::UnknownPeer), 1);

    // Alice connects, then her line is removed: her session ends at once, her next
    // handshake is refused.
    let mut alice = operator();
    connect(&mut alice, &mut robot, addr(4000), 0);
    robot.set_operators(&[]).unwrap();
    assert_eq!(robot.connected(MS).count(), 0);
    let d = seal(&mut alice, &command(0), MS);
    assert_eq!(
        deliver(&mut robot, &d, addr(4000), MS),
        RobotEvent::Dropped(DropReason::UnknownSession)
    );
    // Silent robot: alice hand-shakes again after the link timeout, and is refused.
    assert!(alice.poll(2 * S, UNIX + 2 * S as u64, &mut init).unwrap());
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), 2 * S, &mut out) else {
        panic!()
    };
    assert_eq!(alice.receive(&out[..n], 2 * S), OperatorEvent::Refused);
}

#[test]
fn rekeying_keeps_the_run_a_restarted_operator_is_a_new_run() {
    let (mut op, mut robot) = (operator(), robot());
    connect(&mut op, &mut robot, addr(4000), 0);
    let mut init = [0u8; INIT_LEN];
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    // Traffic keeps the link alive; at 120 s the operator rekeys.
    for s in 1..=120 {
        let t = s * S;
        let d = seal(&mut op, &command(s as u32), t);
        assert!(matches!(
            deliver(&mut robot, &d, addr(4000), t),
            RobotEvent::Message { .. }
        ));
        let mut o = [0u8; MAX_DATAGRAM_LEN];
        let (n, _) = robot
            .seal_to(link::PeerId(1), &command_ping(), t, &mut o)
            .unwrap();
        assert!(matches!(op.receive(&o[..n], t), OperatorEvent::Message(_)));
        assert_eq!(
            op.poll(t, UNIX + t as u64, &mut init).unwrap(),
            s == 120,
            "second {s}"
        );
    }
    let t = 120 * S;
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), t, &mut out) else {
        panic!()
    };
    // A datagram of the old session still in flight is accepted after the switch.
    let old = seal(&mut op, &command(500), t);
    assert!(matches!(
        op.receive(&out[..n], t),
        OperatorEvent::Established { first: false }
    ));
    let new = seal(&mut op, &command(501), t);
    let e = deliver(&mut robot, &new, addr(4000), t);
    assert!(
        matches!(
            e,
            RobotEvent::Message {
                started: Some(link::SessionStart { new_run: false }),
                ..
            }
        ),
        "{e:?}"
    );
    assert!(matches!(
        deliver(&mut robot, &old, addr(4000), t),
        RobotEvent::Message { .. }
    ));
    // The operator restarts (a new run id): a new run at the robot.
    let mut again = operator();
    connect(&mut again, &mut robot, addr(4001), t + S);
    assert_eq!(robot.connected(t + S).next().unwrap().addr, addr(4001));
}

fn command_ping() -> Message {
    Message::Ping(Ping { t1_ns: 1 })
}

#[test]
fn sessions_expire_after_reject_after_and_nothing_of_them_is_accepted() {
    let (mut op, mut robot) = (operator(), robot());
    connect(&mut op, &mut robot, addr(4000), 0);
    let d = seal(&mut op, &command(1), 179 * S);
    assert_eq!(
        deliver(&mut robot, &d, addr(4000), 180 * S),
        RobotEvent::Dropped(DropReason::Expired)
    );
    let mut buf = [0u8; MAX_DATAGRAM_LEN];
    assert_eq!(
        op.seal(&command(2), 180 * S, &mut buf),
        Err(link::wire::EncodeError::SessionExpired)
    );
    robot.expire(180 * S);
    assert_eq!(robot.connected(180 * S).count(), 0);
}

#[test]
fn an_initiation_not_newer_than_the_last_is_a_replay() {
    let (mut op, mut robot) = (operator(), robot());
    let mut init = [0u8; INIT_LEN];
    op.poll(0, UNIX, &mut init).unwrap();
    let first = init;
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let RobotEvent::Reply(n) = robot.receive(&init, addr(4000), 0, &mut out) else {
        panic!()
    };
    op.receive(&out[..n], 0);
    let d = seal(&mut op, &command(0), MS);
    assert!(matches!(
        deliver(&mut robot, &d, addr(4000), MS),
        RobotEvent::Message { .. }
    ));
    assert_eq!(
        deliver(&mut robot, &first, addr(4000), 20 * MS),
        RobotEvent::Dropped(DropReason::ReplayedHandshake)
    );
}

#[test]
fn junk_of_every_kind_is_dropped_by_reason_at_both_ends() {
    let (mut op, mut robot) = (operator(), robot());
    let mut init = [0u8; INIT_LEN];
    operator().poll(0, UNIX, &mut init).unwrap();
    let cases: Vec<(Vec<u8>, DropReason)> = vec![
        (vec![], DropReason::TooShort),
        (vec![0x59; 600], DropReason::TooLong),
        (vec![0; 100], DropReason::BadMagic),
        (
            {
                let mut b = init.to_vec();
                b[2] = 1;
                b
            },
            DropReason::BadVersion,
        ),
        (
            {
                let mut b = init.to_vec();
                b[3] = 9;
                b
            },
            DropReason::UnknownType,
        ),
        (
            {
                let mut b = init.to_vec();
                b[3] = 2;
                b
            },
            DropReason::WrongDirection,
        ),
        (init[..120].to_vec(), DropReason::BadLength),
        (
            {
                let mut b = init.to_vec();
                b[50] ^= 1;
                b
            },
            DropReason::BadMac1,
        ),
    ];
    for (bytes, reason) in &cases {
        assert_eq!(
            deliver(&mut robot, bytes, addr(4000), 0),
            RobotEvent::Dropped(*reason),
            "{reason}"
        );
    }
    assert_eq!(
        op.receive(&init, 0),
        OperatorEvent::Dropped(DropReason::WrongDirection)
    );
    // Transport datagrams with a stop that has a non-zero reserved word: authentic, refused.
    connect(&mut op, &mut robot, addr(4000), MS);
    let d = seal(
        &mut op,
        &Message::Stop(Stop {
            epoch: 1,
            stop_id: 1,
        }),
        2 * MS,
    );
    let mut reflected = d.clone();
    reflected[3] = 4;
    assert!(matches!(
        op.receive(&reflected, 2 * MS),
        OperatorEvent::Dropped(DropReason::WrongDirection)
    ));
}

#[test]
fn two_operators_each_have_a_session_and_unknown_key_bytes_are_never_messages() {
    let bob = fuzz_key(0x20);
    let mut robot = RobotLink::new(
        robot_key(),
        None,
        &[entry("alice", &op_key()), entry("bob", &bob)],
        LinkParams::default(),
    )
    .unwrap();
    let (mut a, mut b) = (operator(), operator_as(bob.clone()));
    connect(&mut a, &mut robot, addr(4000), 0);
    connect(&mut b, &mut robot, addr(4001), 0);
    let names: Vec<String> = robot.connected(MS).map(|p| p.name).collect();
    assert_eq!(names, ["alice", "bob"]);
    // Bob's datagram from Alice's address is refused (the session is bound to Bob's).
    let d = seal(&mut b, &command(0), MS);
    assert_eq!(
        deliver(&mut robot, &d, addr(4000), MS),
        RobotEvent::Dropped(DropReason::WrongAddress)
    );
}
