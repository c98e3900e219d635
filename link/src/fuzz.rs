//! The checks behind the fuzz targets (`fuzz/fuzz_targets/`), which depend on this crate
//! alone, and behind `services/tests/hostile_input.rs`, which runs them on the same corpora in
//! every `cargo test`. Each takes any bytes, must never panic, and asserts the properties in
//! its documentation; it returns whether the input got past the cryptography somewhere (so a
//! corpus can be checked for reaching the deep paths).

use crate::handshake::{InitPayload, Initiator};
use crate::keys::{PublicKey, SecretKey};
use crate::params::LinkParams;
use crate::robot::{OperatorEntry, RobotEvent, RobotLink};
use crate::session::Session;
use crate::stats::DropReason;
use crate::wire::{
    self, Direction, INIT_LEN, MAX_DATAGRAM_LEN, MessageType, TAG_LEN, TRANSPORT_HEADER_LEN,
};
use crate::{OperatorEvent, OperatorLink};
use std::net::SocketAddr;

/// The fuzz targets' keys: bytes `seed`, `seed + 1`, … (the golden keys of the tests).
pub fn fuzz_key(seed: u8) -> SecretKey {
    let mut k = [0u8; 32];
    for (i, b) in k.iter_mut().enumerate() {
        *b = seed.wrapping_add(i as u8);
    }
    SecretKey::from_bytes(k)
}

/// The session keys of the transport target: the golden transport keys.
pub fn fuzz_transport_keys() -> crate::handshake::TransportKeys {
    let mut a = [0u8; 32];
    let mut b = [0u8; 32];
    for i in 0..32 {
        a[i] = i as u8;
        b[i] = 0x80 + i as u8;
    }
    crate::handshake::TransportKeys {
        local_to_remote: a,
        remote_to_local: b,
    }
}

fn sessions(direction: Direction) -> Session {
    Session::new(&fuzz_transport_keys(), direction, 7, 7, 0, i64::MAX)
}

/// Transport datagrams, twice:
///
/// 1. `data` as a datagram off the socket, to both ends. Without the key nothing gets past the
///    tag, so this mostly exercises the structural checks.
/// 2. `data` as the plaintext of a datagram (header, then body, cut or zero-padded to its
///    kind's length), sealed with the fuzz keys: this reaches the body decoder with any
///    content, as a buggy or compromised peer would.
///
/// Properties in both directions: `peek_transport` and `open` never panic and agree on the
/// header; a datagram that opens re-seals to exactly its bytes (canonical: no two byte strings
/// carry the same message); a session accepts exactly what `open` accepts, and never the same
/// bytes twice.
pub fn transport(data: &[u8]) -> bool {
    let raw = transport_checks(data);
    let mut sealed = [0u8; MAX_DATAGRAM_LEN];
    let sealed_ok = [Direction::LocalToRemote, Direction::RemoteToLocal]
        .into_iter()
        .any(|dir| {
            seal_plaintext(data, dir, &mut sealed).is_some_and(|n| transport_checks(&sealed[..n]))
        });
    raw || sealed_ok
}

/// Seals `plain` (header, body) into `out` with the fuzz key of `dir`; `None` if the header is
/// too short.
fn seal_plaintext(plain: &[u8], dir: Direction, out: &mut [u8; MAX_DATAGRAM_LEN]) -> Option<usize> {
    use chacha20poly1305::AeadInOut;
    let header = plain.get(..TRANSPORT_HEADER_LEN)?;
    let body_len = MessageType::from_code(header[16])
        .map_or(plain.len() - TRANSPORT_HEADER_LEN, |k| k.body_len())
        .min(wire::MAX_BODY_LEN);
    let given = &plain[TRANSPORT_HEADER_LEN..];
    let (head, rest) = out.split_at_mut(TRANSPORT_HEADER_LEN);
    head.copy_from_slice(header);
    let (body, rest) = rest.split_at_mut(body_len);
    let n = given.len().min(body_len);
    body[..n].copy_from_slice(&given[..n]);
    body[n..].fill(0);
    let counter = u64::from_le_bytes(header[8..16].try_into().ok()?);
    let keys = fuzz_transport_keys();
    let key = match dir {
        Direction::LocalToRemote => &keys.local_to_remote,
        Direction::RemoteToLocal => &keys.remote_to_local,
    };
    let tag = wire::cipher(key)
        .encrypt_inout_detached(
            &chacha20poly1305::Nonce::from(wire::nonce(counter)),
            head,
            body.into(),
        )
        .ok()?;
    rest[..TAG_LEN].copy_from_slice(&tag);
    Some(TRANSPORT_HEADER_LEN + body_len + TAG_LEN)
}

fn transport_checks(data: &[u8]) -> bool {
    let keys = fuzz_transport_keys();
    let mut opened = false;
    for (dir, key) in [
        (Direction::LocalToRemote, &keys.local_to_remote),
        (Direction::RemoteToLocal, &keys.remote_to_local),
    ] {
        let cipher = wire::cipher(key);
        let peeked = wire::peek_transport(data, dir);
        let result = wire::open(data, &cipher, dir);
        if let Ok(d) = &result {
            opened = true;
            assert_eq!(peeked, Ok(d.header), "peek_transport disagrees with open");
            let mut out = [0u8; MAX_DATAGRAM_LEN];
            let n = wire::seal(
                &d.msg,
                &cipher,
                dir,
                d.header.receiver,
                d.header.counter,
                d.header.stamp_ns,
                &mut out,
            )
            .expect("an opened message re-seals");
            assert_eq!(&out[..n], data, "opened datagram is not canonical");
        } else if let Err(reason) = peeked {
            assert_eq!(result.as_ref().err(), Some(&reason), "open skipped a check");
        }
        // The stateful path: the receiving session of this direction.
        let mut s = sessions(dir.reverse());
        let first = match peeked {
            Ok(h) if h.receiver == 7 => s.open(data, h, 0),
            Ok(_) => Err(DropReason::UnknownSession),
            Err(r) => Err(r),
        };
        match (&result, &first) {
            (Ok(d), Ok(r)) => assert_eq!(d, r, "the session changed it"),
            (Ok(_), Err(DropReason::UnknownSession)) | (Err(_), Err(_)) => {}
            _ => panic!("open gave {result:?}, the session {first:?}"),
        }
        if let Ok(h) = peeked
            && first.is_ok()
        {
            assert!(
                s.open(data, h, 1).is_err(),
                "the same datagram was accepted twice"
            );
        }
    }
    opened
}

fn from() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 9))
}

/// The fuzz robot (key 0x40..), which allows the fuzz operator (key 0x10..).
pub fn fuzz_robot() -> RobotLink {
    let op = OperatorEntry {
        name: "fuzz".into(),
        public_key: fuzz_key(0x10).public(),
    };
    RobotLink::new(fuzz_key(0x40), None, &[op], LinkParams::default())
        .expect("the fuzz robot builds")
}

/// Handshake datagrams at both ends:
///
/// 1. `data` as a datagram to a fresh robot and to an operator whose initiation is in flight.
/// 2. A genuine initiation of the fuzz operator with `data` folded into its payload (the
///    timestamp and run id) and, from byte 16 on, XORed over the datagram past its type: the
///    robot answers the genuine one, and a mutated one only if it still verifies.
///
/// Properties: nothing panics; nothing but an authentic transport datagram is ever a message;
/// a robot never answers a datagram whose mac1 is wrong; an answered initiation gets the same
/// answer when repeated, and a repeat never creates a second session; an operator never
/// establishes a session from bytes the fuzz robot did not produce for it. Returns whether the
/// robot answered `data` itself or its mutant.
pub fn handshake(data: &[u8]) -> bool {
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let mut robot = fuzz_robot();
    let mut answered = false;
    match robot.receive(data, from(), 0, &mut out) {
        RobotEvent::Message { .. } => panic!("a fresh robot accepted a message"),
        RobotEvent::Reply(n) => {
            answered = true;
            assert!(n <= MAX_DATAGRAM_LEN);
            assert!(
                data.len() == INIT_LEN
                    && crate::handshake::Responder::new(fuzz_key(0x40), None).check_mac1(data),
                "answered a datagram whose mac1 is wrong"
            );
        }
        RobotEvent::Dropped(_) => {}
    }
    let mut op = OperatorLink::new(
        fuzz_key(0x10),
        fuzz_key(0x40).public(),
        None,
        LinkParams::default(),
        1_000_000_000,
    )
    .expect("random source");
    let mut init = [0u8; INIT_LEN];
    let _ = op.poll(0, 1, &mut init);
    match op.receive(data, 0) {
        OperatorEvent::Established { .. } | OperatorEvent::Message(_) => {
            panic!("the operator accepted bytes no robot made for it")
        }
        _ => {}
    }

    // A genuine initiation with fuzzed payload, then mutated.
    let mut p = [0u8; 16];
    let n = data.len().min(16);
    p[..n].copy_from_slice(&data[..n]);
    let payload = InitPayload {
        timestamp_ns: u64::from_le_bytes(p[0..8].try_into().unwrap_or_default()).max(1),
        run_id: u64::from_le_bytes(p[8..16].try_into().unwrap_or_default()),
    };
    let mut genuine = [0u8; INIT_LEN];
    let robot_pub: PublicKey = fuzz_key(0x40).public();
    let Ok(_) = Initiator::start(
        &fuzz_key(0x10),
        &robot_pub,
        None,
        payload,
        3,
        None,
        None,
        &mut genuine,
    ) else {
        return false;
    };
    let mut robot = fuzz_robot();
    let first = robot.receive(&genuine, from(), 0, &mut out);
    assert!(
        matches!(first, RobotEvent::Reply(wire::RESPONSE_LEN)),
        "{first:?}"
    );
    let answer = out;
    let again = robot.receive(&genuine, from(), 1, &mut out);
    assert_eq!(again, first, "a repeat got another answer");
    assert_eq!(out[..wire::RESPONSE_LEN], answer[..wire::RESPONSE_LEN]);
    let mut mutated = genuine;
    let mut changed = false;
    for (b, d) in mutated[4..].iter_mut().zip(data.iter().skip(16)) {
        *b ^= d;
        changed |= *d != 0;
    }
    let mut robot = fuzz_robot();
    let r = robot.receive(&mutated, from(), 0, &mut out);
    if changed {
        assert!(
            !matches!(r, RobotEvent::Reply(_))
                || crate::handshake::Responder::new(fuzz_key(0x40), None).check_mac1(&mutated),
            "a mutated initiation was answered"
        );
    }
    answered || matches!(r, RobotEvent::Reply(_))
}
