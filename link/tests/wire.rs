//! The transport datagram format, version 2, pinned: golden bytes of one datagram of each
//! message kind (checked independently by `docs/wire-protocol-check.py`), the header layout,
//! the order of the structural checks, tampering, out-of-domain values, a round trip of any
//! message, and the fuzz corpus seeds that depend on the format.

#![allow(clippy::unwrap_used)]

use link::fuzz::fuzz_transport_keys;
use link::keys::to_hex;
use link::wire::*;
use link::{Direction, DropReason, Message, MessageType};
use std::path::PathBuf;

const RECEIVER: u32 = 0x1122_3344;
const COUNTER: u64 = 7;
const STAMP: i64 = 123_456_789_012;

fn key(dir: Direction) -> chacha20poly1305::ChaCha20Poly1305 {
    let k = fuzz_transport_keys();
    cipher(match dir {
        Direction::LocalToRemote => &k.local_to_remote,
        Direction::RemoteToLocal => &k.remote_to_local,
    })
}

fn direction_of(m: &Message) -> Direction {
    if m.kind().allowed(Direction::LocalToRemote) {
        Direction::LocalToRemote
    } else {
        Direction::RemoteToLocal
    }
}

/// One message of each kind, with every field distinct.
fn samples() -> [Message; 7] {
    [
        Message::Command(Command {
            index: 42,
            after_stop: 2,
            epoch: 4_294_967_299,
            v_cm_s: 20.0,
            omega_rad_s: -0.5,
            issue_ns: 123_000_000_000,
        }),
        Message::Stop(Stop {
            epoch: 4_294_967_300,
            stop_id: 3,
        }),
        Message::Feedback(Feedback {
            j: 41,
            flags: FLAG_RESYNC | FLAG_PATH_DONE | FLAG_STOP_LATCHED,
            epoch: 4_294_967_299,
            x_cm: 150.25,
            y_cm: 76.5,
            theta_rad: 1.5,
            ranges_cm: [10.0, 20.5, 30.0, 40.0, 80.0],
            pose_ns: 123_400_000_000,
            stop_ack: 3,
        }),
        Message::Ping(Ping { t1_ns: 1_000 }),
        Message::Pong(Pong {
            t1_ns: 1_000,
            t2_ns: 5_000_002_000,
            t3_ns: 5_000_003_000,
        }),
        Message::Health(Health {
            topics: [
                TopicLatency {
                    samples: 30,
                    p50_us: 40,
                    p99_us: 95,
                    max_us: 210,
                },
                TopicLatency::EMPTY,
                TopicLatency {
                    samples: 20,
                    p50_us: 41,
                    p99_us: 90,
                    max_us: 120,
                },
                TopicLatency {
                    samples: 2,
                    p50_us: 38,
                    p99_us: 39,
                    max_us: 39,
                },
                TopicLatency::EMPTY,
                TopicLatency {
                    samples: 3,
                    p50_us: 44,
                    p99_us: 60,
                    max_us: 60,
                },
            ],
            loop_overruns: 1,
            loop_lateness_p99_us: 64,
            service_restarts: 2,
            services_alive: 0b01_1111,
            link_rx_ok: 1234,
            link_rx_dropped: 5,
            link_rtt_us: 21_000,
            link_offset_ns: -4_999_999_000,
            silence_stop_ms: 1500,
            drive: Drive::You,
            stop_ack: 3,
        }),
        Message::Notice(Notice {
            reason: NoticeReason::StopExecuted,
            index: 40,
            epoch: 4_294_967_300,
            detail: 3,
        }),
    ]
}

fn seal_golden(m: &Message) -> Vec<u8> {
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let d = direction_of(m);
    let n = seal(m, &key(d), d, RECEIVER, COUNTER, STAMP, &mut out).unwrap();
    out[..n].to_vec()
}

fn testdata(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("testdata")
        .join(name)
}

fn corpus(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/corpus")
        .join(name)
}

/// `kind hex` per line: the golden datagrams. Written with `YONDER_WRITE_GOLDEN=1` (then
/// re-check them with `docs/wire-protocol-check.py`), compared otherwise. A change here is a
/// wire-format change: bump VERSION.
#[test]
fn golden_bytes_pin_the_format() {
    let mut text = String::new();
    for m in samples() {
        let bytes = seal_golden(&m);
        assert_eq!(bytes.len(), m.kind().datagram_len());
        let d = open(&bytes, &key(direction_of(&m)), direction_of(&m)).unwrap();
        assert_eq!(d.msg, m);
        assert_eq!(
            d.header,
            TransportHeader {
                receiver: RECEIVER,
                counter: COUNTER,
                kind: m.kind(),
                stamp_ns: STAMP,
            }
        );
        text.push_str(&format!("{:?} {}\n", m.kind(), to_hex(&bytes)));
    }
    let path = testdata("golden-transport.txt");
    if std::env::var_os("YONDER_WRITE_GOLDEN").is_some() {
        std::fs::write(&path, &text).unwrap();
        return;
    }
    assert_eq!(text, std::fs::read_to_string(&path).unwrap());
}

/// The fuzz corpus's seeds for the `decode` target are these golden datagrams, and their
/// plaintexts (header and body, which the target seals with the same keys).
#[test]
fn the_decode_corpus_seeds_are_the_golden_datagrams() {
    for m in samples() {
        let bytes = seal_golden(&m);
        let name = format!("{:?}", m.kind()).to_lowercase();
        let mut plain = bytes[..TRANSPORT_HEADER_LEN].to_vec();
        plain.extend_from_slice(&body_bytes(&m));
        for (file, want) in [
            (format!("golden-{name}"), bytes.clone()),
            (format!("valid-plain-{name}"), plain),
        ] {
            let path = corpus(&format!("decode/{file}"));
            if std::env::var_os("YONDER_WRITE_GOLDEN").is_some() {
                std::fs::write(&path, &want).unwrap();
            } else {
                assert_eq!(std::fs::read(&path).unwrap(), want, "{}", path.display());
            }
        }
    }
}

/// The plaintext body of `m` (what `seal` encrypts): recovered by decrypting a sealed copy
/// with the ChaCha20 key stream of the same nonce.
fn body_bytes(m: &Message) -> Vec<u8> {
    use chacha20poly1305::AeadInOut;
    let bytes = seal_golden(m);
    let len = m.kind().body_len();
    let mut body = bytes[TRANSPORT_HEADER_LEN..TRANSPORT_HEADER_LEN + len].to_vec();
    let tag: [u8; TAG_LEN] = bytes[TRANSPORT_HEADER_LEN + len..].try_into().unwrap();
    key(direction_of(m))
        .decrypt_inout_detached(
            &chacha20poly1305::Nonce::from(nonce(COUNTER)),
            &bytes[..TRANSPORT_HEADER_LEN],
            (&mut body[..]).into(),
            &chacha20poly1305::Tag::from(tag),
        )
        .unwrap();
    body
}

#[test]
fn header_layout_is_cleartext_little_endian() {
    let b = seal_golden(&samples()[0]);
    assert_eq!(&b[0..2], b"YL");
    assert_eq!(b[2], VERSION);
    assert_eq!(b[3], DatagramType::Transport.code());
    assert_eq!(b[4..8], RECEIVER.to_le_bytes());
    assert_eq!(b[8..16], COUNTER.to_le_bytes());
    assert_eq!(b[16], MessageType::Command.code());
    assert_eq!(&b[17..24], &[0; 7]);
    assert_eq!(b[24..32], STAMP.to_le_bytes());
    assert_eq!(nonce(COUNTER), [0, 0, 0, 0, 7, 0, 0, 0, 0, 0, 0, 0]);
}

#[test]
fn exact_lengths_per_kind_fit_max_datagram() {
    let lens: Vec<usize> = MessageType::ALL.iter().map(|k| k.datagram_len()).collect();
    assert_eq!(lens, [88, 64, 144, 56, 72, 196, 72]);
    assert!(
        lens.iter()
            .all(|l| *l <= MAX_DATAGRAM_LEN && *l >= MIN_DATAGRAM_LEN)
    );
    assert_eq!((INIT_LEN, RESPONSE_LEN, COOKIE_REPLY_LEN), (152, 100, 64));
    // Only the stop is 64 bytes towards the robot (the link emulator drops it by length in
    // the tests).
    let to_robot: Vec<usize> = MessageType::ALL
        .iter()
        .filter(|k| k.allowed(Direction::LocalToRemote))
        .map(|k| k.datagram_len())
        .chain([INIT_LEN])
        .collect();
    assert_eq!(
        to_robot.iter().filter(|l| **l == 64).count(),
        1,
        "{to_robot:?}"
    );
}

#[test]
fn structural_checks_in_order() {
    let l2r = Direction::LocalToRemote;
    let k = key(l2r);
    let good = seal_golden(&samples()[0]);
    let with = |i: usize, v: u8| {
        let mut b = good.clone();
        b[i] = v;
        b
    };
    let dec = |b: &[u8]| open(b, &k, l2r);
    assert_eq!(
        dec(&good[..MIN_DATAGRAM_LEN - 1]),
        Err(DropReason::TooShort)
    );
    assert_eq!(dec(&[]), Err(DropReason::TooShort));
    assert_eq!(dec(&[0u8; MAX_DATAGRAM_LEN + 1]), Err(DropReason::TooLong));
    assert_eq!(dec(&with(0, b'X')), Err(DropReason::BadMagic));
    assert_eq!(dec(&with(1, b'X')), Err(DropReason::BadMagic));
    assert_eq!(dec(&with(2, 1)), Err(DropReason::BadVersion));
    assert_eq!(dec(&with(2, 3)), Err(DropReason::BadVersion));
    assert_eq!(dec(&with(3, 0)), Err(DropReason::UnknownType));
    assert_eq!(dec(&with(3, 9)), Err(DropReason::UnknownType));
    // A handshake type in a transport-sized datagram is not opened as transport.
    assert_eq!(dec(&with(3, 1)), Err(DropReason::UnknownType));
    assert_eq!(dec(&with(3, 2)), Err(DropReason::WrongDirection));
    assert_eq!(dec(&with(17, 1)), Err(DropReason::BadHeader));
    assert_eq!(dec(&with(23, 1)), Err(DropReason::BadHeader));
    assert_eq!(dec(&with(16, 0)), Err(DropReason::UnknownType));
    assert_eq!(dec(&with(16, 8)), Err(DropReason::UnknownType));
    // A Command reflected back to the operator.
    assert_eq!(
        open(
            &good,
            &key(Direction::RemoteToLocal),
            Direction::RemoteToLocal
        ),
        Err(DropReason::WrongDirection)
    );
    // Feedback kind in a datagram towards the robot.
    assert_eq!(dec(&with(16, 3)), Err(DropReason::WrongDirection));
    // Stop kind on a Command-length datagram.
    assert_eq!(dec(&with(16, 2)), Err(DropReason::BadLength));
    let mut long = good.clone();
    long.push(0);
    assert_eq!(dec(&long), Err(DropReason::BadLength));
    assert_eq!(dec(&good[..good.len() - 1]), Err(DropReason::BadLength));
}

#[test]
fn tampering_or_another_key_fails_authentication() {
    for m in samples() {
        let dir = direction_of(&m);
        let good = seal_golden(&m);
        // Every bit of the index, the counter, the stamp, the body and the tag.
        let bits = (4 * 8..16 * 8).chain(24 * 8..good.len() * 8);
        for bit in bits {
            let mut b = good.clone();
            b[bit / 8] ^= 1 << (bit % 8);
            assert_eq!(
                open(&b, &key(dir), dir),
                Err(DropReason::AuthFailed),
                "{:?} bit {bit}",
                m.kind()
            );
        }
        // The other direction's key (a datagram reflected and re-labelled cannot verify).
        assert_eq!(
            open(&good, &key(dir.reverse()), dir),
            Err(DropReason::AuthFailed)
        );
    }
}

/// Seals arbitrary kind codes and body bytes, to craft datagrams that are authentic but
/// malformed (only a buggy or hostile session peer could send them).
fn seal_raw(kind_code: u8, dir: Direction, body: &[u8]) -> Vec<u8> {
    use chacha20poly1305::AeadInOut;
    let mut out = vec![0u8; TRANSPORT_HEADER_LEN + body.len() + TAG_LEN];
    out[0..4].copy_from_slice(&[b'Y', b'L', VERSION, 4]);
    out[4..8].copy_from_slice(&RECEIVER.to_le_bytes());
    out[16] = kind_code;
    let (header, rest) = out.split_at_mut(TRANSPORT_HEADER_LEN);
    let (b, t) = rest.split_at_mut(body.len());
    b.copy_from_slice(body);
    let tag = key(dir)
        .encrypt_inout_detached(&chacha20poly1305::Nonce::from(nonce(0)), header, b.into())
        .unwrap();
    t.copy_from_slice(&tag);
    out
}

#[test]
fn authentic_but_out_of_domain_bodies_are_bad_value() {
    let (l2r, r2l) = (Direction::LocalToRemote, Direction::RemoteToLocal);
    let dec = |b: &[u8], d| open(b, &key(d), d);
    let mut body = [0u8; Command::LEN];
    body[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
    assert_eq!(
        dec(&seal_raw(1, l2r, &body), l2r),
        Err(DropReason::BadValue)
    );
    let mut body = [0u8; Command::LEN];
    body[24..32].copy_from_slice(&f64::INFINITY.to_le_bytes());
    assert_eq!(
        dec(&seal_raw(1, l2r, &body), l2r),
        Err(DropReason::BadValue)
    );
    // A stop's reserved word.
    let mut body = [0u8; Stop::LEN];
    body[12] = 1;
    assert_eq!(
        dec(&seal_raw(2, l2r, &body), l2r),
        Err(DropReason::BadValue)
    );
    // Feedback with an undefined flag bit, a NaN range, a reserved word.
    let mut body = [0u8; Feedback::LEN];
    body[4..8].copy_from_slice(&(1u32 << 31).to_le_bytes());
    assert_eq!(
        dec(&seal_raw(3, r2l, &body), r2l),
        Err(DropReason::BadValue)
    );
    let mut body = [0u8; Feedback::LEN];
    body[40..48].copy_from_slice(&f64::NAN.to_le_bytes());
    assert_eq!(
        dec(&seal_raw(3, r2l, &body), r2l),
        Err(DropReason::BadValue)
    );
    let mut body = [0u8; Feedback::LEN];
    body[92] = 1;
    assert_eq!(
        dec(&seal_raw(3, r2l, &body), r2l),
        Err(DropReason::BadValue)
    );
    // Health with an undefined drive code; Notice with an undefined reason.
    let mut body = [0u8; Health::LEN];
    body[Health::LEN - 12..Health::LEN - 8].copy_from_slice(&3u32.to_le_bytes());
    assert_eq!(
        dec(&seal_raw(6, r2l, &body), r2l),
        Err(DropReason::BadValue)
    );
    let body = [0u8; Notice::LEN];
    assert_eq!(
        dec(&seal_raw(7, r2l, &body), r2l),
        Err(DropReason::BadValue)
    );
    // The all-zero feedback is fine: the checks above are what failed.
    let body = [0u8; Feedback::LEN];
    assert!(dec(&seal_raw(3, r2l, &body), r2l).is_ok());
}

#[test]
fn sealing_refuses_nan_and_the_wrong_direction() {
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let nan = Message::Command(Command {
        index: 0,
        after_stop: 0,
        epoch: 0,
        v_cm_s: f64::NAN,
        omega_rad_s: 0.0,
        issue_ns: 0,
    });
    let l2r = Direction::LocalToRemote;
    assert_eq!(
        seal(&nan, &key(l2r), l2r, 1, 0, 0, &mut out),
        Err(EncodeError::BadValue {
            kind: MessageType::Command
        })
    );
    let notice = samples()[6];
    assert!(matches!(
        seal(&notice, &key(l2r), l2r, 1, 0, 0, &mut out),
        Err(EncodeError::WrongDirection { .. })
    ));
    assert!(matches!(
        seal(
            &samples()[2],
            &key(Direction::RemoteToLocal),
            Direction::RemoteToLocal,
            1,
            0,
            0,
            &mut out[..10]
        ),
        Err(EncodeError::BufferTooSmall {
            have: 10,
            need: 144
        })
    ));
}

mod roundtrip {
    use super::*;
    use proptest::prelude::*;

    fn finite() -> impl Strategy<Value = f64> {
        prop::num::f64::NORMAL | prop::num::f64::ZERO | prop::num::f64::SUBNORMAL
    }

    fn arb_message() -> impl Strategy<Value = Message> {
        let topic = (any::<u32>(), any::<u32>(), any::<u32>(), any::<u32>()).prop_map(
            |(samples, p50_us, p99_us, max_us)| TopicLatency {
                samples,
                p50_us,
                p99_us,
                max_us,
            },
        );
        prop_oneof![
            (
                any::<u32>(),
                any::<u32>(),
                any::<u64>(),
                finite(),
                finite(),
                any::<i64>()
            )
                .prop_map(
                    |(index, after_stop, epoch, v_cm_s, omega_rad_s, issue_ns)| {
                        Message::Command(Command {
                            index,
                            after_stop,
                            epoch,
                            v_cm_s,
                            omega_rad_s,
                            issue_ns,
                        })
                    }
                ),
            (any::<u64>(), any::<u32>())
                .prop_map(|(epoch, stop_id)| Message::Stop(Stop { epoch, stop_id })),
            (
                (any::<u32>(), any::<u64>(), any::<u32>()),
                (finite(), finite(), finite()),
                prop::array::uniform5(finite()),
                any::<i64>(),
                0u32..=FEEDBACK_FLAGS_KNOWN
            )
                .prop_map(
                    |((j, epoch, stop_ack), (x_cm, y_cm, theta_rad), ranges_cm, pose_ns, f)| {
                        Message::Feedback(Feedback {
                            j,
                            flags: f & FEEDBACK_FLAGS_KNOWN,
                            epoch,
                            x_cm,
                            y_cm,
                            theta_rad,
                            ranges_cm,
                            pose_ns,
                            stop_ack,
                        })
                    }
                ),
            any::<i64>().prop_map(|t1_ns| Message::Ping(Ping { t1_ns })),
            (any::<i64>(), any::<i64>(), any::<i64>()).prop_map(|(t1_ns, t2_ns, t3_ns)| {
                Message::Pong(Pong {
                    t1_ns,
                    t2_ns,
                    t3_ns,
                })
            }),
            (
                prop::array::uniform6(topic),
                prop::array::uniform7(any::<u32>()),
                (any::<i64>(), any::<u32>(), 0u32..3, any::<u32>())
            )
                .prop_map(
                    |(topics, u, (link_offset_ns, silence_stop_ms, drive, stop_ack))| {
                        Message::Health(Health {
                            topics,
                            loop_overruns: u[0],
                            loop_lateness_p99_us: u[1],
                            service_restarts: u[2],
                            services_alive: u[3],
                            link_rx_ok: u[4],
                            link_rx_dropped: u[5],
                            link_rtt_us: u[6],
                            link_offset_ns,
                            silence_stop_ms,
                            drive: Drive::from_code(drive).unwrap(),
                            stop_ack,
                        })
                    }
                ),
            (1u32..=9, any::<u32>(), any::<u64>(), any::<i64>()).prop_map(
                |(code, index, epoch, detail)| Message::Notice(Notice {
                    reason: NoticeReason::from_code(code).unwrap(),
                    index,
                    epoch,
                    detail,
                })
            ),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            failure_persistence: Some(Box::new(
                proptest::test_runner::FileFailurePersistence::WithSource("regressions"),
            )),
            ..ProptestConfig::default()
        })]
        /// Every valid message survives seal → open exactly, with its header; a one-way kind
        /// never opens the other way.
        #[test]
        fn seal_open_round_trip(
            m in arb_message(),
            receiver in any::<u32>(),
            counter in any::<u64>(),
            stamp in any::<i64>(),
            k in any::<[u8; 32]>(),
        ) {
            let c = cipher(&k);
            let dir = direction_of(&m);
            let mut out = [0u8; MAX_DATAGRAM_LEN];
            let n = seal(&m, &c, dir, receiver, counter, stamp, &mut out).unwrap();
            prop_assert_eq!(n, m.kind().datagram_len());
            let d = open(&out[..n], &c, dir).unwrap();
            prop_assert_eq!(d.msg, m);
            prop_assert_eq!((d.header.receiver, d.header.counter, d.header.stamp_ns), (receiver, counter, stamp));
            if !m.kind().allowed(dir.reverse()) {
                prop_assert_eq!(open(&out[..n], &c, dir.reverse()), Err(DropReason::WrongDirection));
            }
        }
    }
}
