//! The two ends of one direction of the link: [`LinkSender`] numbers and seals datagrams;
//! [`LinkReceiver`] runs every check on a received datagram in a fixed order and counts each
//! drop by reason.
//!
//! Receive order: rate limit (cheap, before any cryptography), structure, tag, field domains,
//! then session and replay rules. A datagram that passes them all makes its address the
//! established peer's, which the rate limiter then keeps apart from the global limit on
//! unknown senders. Replay state moves only for authentic datagrams, so forged
//! traffic can never push genuine sequence numbers out of the window. Neither end reads a clock
//! or allocates after `new`: the socket owner passes the times in.

use super::keys::Keys;
use super::ratelimit::{RateLimitCounters, RateLimiter};
use super::replay::{Accepted, SessionGuard};
use super::stats::{DropReason, RxCounters};
use super::wire::{self, Decoded, Direction, EncodeError, Header, Message};
pub use rt_config::link::ReceiverParams;

use std::net::SocketAddr;

/// The sending end of one direction: one session, sequence numbers 0, 1, 2, … Each
/// (session, seq) is sealed at most once, which is the nonce rule.
#[derive(Debug, Clone)]
pub struct LinkSender {
    keys: Keys,
    direction: Direction,
    session: u64,
    next_seq: u64,
}

impl LinkSender {
    /// A sender for `direction` in `session` (a fresh [`super::new_session_id`] per process
    /// start: a restarted sender must never reuse its previous session id).
    pub fn new(keys: Keys, direction: Direction, session: u64) -> Self {
        Self {
            keys,
            direction,
            session,
            next_seq: 0,
        }
    }

    pub fn session(&self) -> u64 {
        self.session
    }

    pub fn direction(&self) -> Direction {
        self.direction
    }

    /// The sequence number the next datagram will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Seals `msg` with the next sequence number and `stamp_ns` (this side's clock) into
    /// `out`; returns the datagram length. The sequence number is consumed only on success.
    pub fn seal(
        &mut self,
        msg: &Message,
        stamp_ns: i64,
        out: &mut [u8],
    ) -> Result<usize, EncodeError> {
        // 2⁶⁴ datagrams cannot be sent; the assert documents that the counter never wraps.
        assert!(self.next_seq < u64::MAX, "sequence numbers exhausted");
        let n = wire::encode(
            msg,
            &self.keys,
            self.direction,
            self.session,
            self.next_seq,
            stamp_ns,
            out,
        )?;
        self.next_seq += 1;
        Ok(n)
    }
}

/// An accepted datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    pub header: Header,
    pub msg: Message,
    /// The first datagram of a newer session of the peer (it restarted): reset per-peer state
    /// such as clock sync, and persist [`LinkReceiver::session_floor`] if kept.
    pub new_session: bool,
}

/// The receiving end of one direction.
#[derive(Debug, Clone)]
pub struct LinkReceiver {
    keys: Keys,
    expected: Direction,
    limiter: RateLimiter,
    guard: SessionGuard,
    counters: RxCounters,
}

impl LinkReceiver {
    /// A receiver of `expected` traffic that refuses sessions below `session_floor` (0, or the
    /// floor persisted by a previous run).
    pub fn new(
        keys: Keys,
        expected: Direction,
        params: ReceiverParams,
        session_floor: u64,
    ) -> Self {
        Self {
            keys,
            expected,
            limiter: RateLimiter::new(params.rate_limit),
            guard: SessionGuard::new(params.session, session_floor),
            counters: RxCounters::default(),
        }
    }

    /// Runs every check on one datagram from `from`, received at `now_ns` (monotonic) and
    /// `now_unix_ms` (wall clock, for the session-age rule). Counts the outcome.
    pub fn receive(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        now_unix_ms: u64,
    ) -> Result<Received, DropReason> {
        let r = self.check(bytes, from, now_ns, now_unix_ms);
        match &r {
            Ok(rx) => {
                self.counters.accepted += 1;
                if rx.new_session {
                    self.counters.new_sessions += 1;
                }
            }
            Err(reason) => self.counters.record_drop(*reason),
        }
        r
    }

    fn check(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        now_unix_ms: u64,
    ) -> Result<Received, DropReason> {
        if !self.limiter.allow(from, now_ns) {
            return Err(DropReason::RateLimited);
        }
        let Decoded { header, msg } = wire::decode(bytes, &self.keys, self.expected)?;
        let accepted = self.guard.accept(header.session, header.seq, now_unix_ms)?;
        // Authentic and of the current session: its address is the established peer's.
        self.limiter.trust(from, now_ns);
        Ok(Received {
            header,
            msg,
            new_session: accepted == Accepted::NewSession,
        })
    }

    pub fn counters(&self) -> RxCounters {
        self.counters
    }

    pub fn rate_limit_counters(&self) -> RateLimitCounters {
        self.limiter.counters()
    }

    /// The address the current session's authentic traffic last came from: the rate limiter
    /// gives it a bucket of its own, outside the global limit on unknown senders.
    pub fn trusted_peer(&self) -> Option<SocketAddr> {
        self.limiter.trusted()
    }

    /// The peer session currently followed.
    pub fn session(&self) -> Option<u64> {
        self.guard.current()
    }

    /// The lowest session still accepted: persist it to refuse old captures after a restart.
    pub fn session_floor(&self) -> u64 {
        self.guard.floor()
    }
}

#[cfg(test)]
mod tests {
    use super::super::replay::session_id;
    use super::super::wire::*;
    use super::*;
    use crate::link::ratelimit::RateLimitParams;
    use crate::link::replay::SessionParams;
    use std::net::{IpAddr, Ipv4Addr};
    use teleop::validate::Violations;

    const NOW_MS: u64 = 1_780_000_000_000;
    const KEY: [u8; 32] = [0x42; 32];

    fn peer() -> SocketAddr {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 40_000)
    }

    fn command(index: u32) -> Message {
        Message::Command(Command {
            index,
            epoch: 0,
            v_cm_s: 20.0,
            omega_rad_s: 0.5,
            issue_ns: 1_000 + i64::from(index),
        })
    }

    fn pair(session_ms: u64) -> (LinkSender, LinkReceiver) {
        let keys = Keys::from_bytes(&KEY);
        (
            LinkSender::new(
                keys.clone(),
                Direction::LocalToRemote,
                session_id(session_ms, 7),
            ),
            LinkReceiver::new(keys, Direction::LocalToRemote, ReceiverParams::default(), 0),
        )
    }

    fn seal(tx: &mut LinkSender, msg: &Message) -> Vec<u8> {
        let mut buf = [0u8; MAX_DATAGRAM_LEN];
        let n = tx.seal(msg, 5_000, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    #[test]
    fn sender_numbers_datagrams_and_receiver_accepts_each_once() {
        let (mut tx, mut rx) = pair(NOW_MS);
        let d0 = seal(&mut tx, &command(0));
        let d1 = seal(&mut tx, &command(1));
        assert_eq!(tx.next_seq(), 2);
        let r1 = rx.receive(&d1, peer(), 0, NOW_MS).unwrap();
        assert!(r1.new_session);
        assert_eq!(r1.header.seq, 1);
        assert_eq!(r1.msg, command(1));
        let r0 = rx.receive(&d0, peer(), 0, NOW_MS).unwrap();
        assert!(!r0.new_session, "out of order within the window is fine");
        assert_eq!(
            rx.receive(&d0, peer(), 0, NOW_MS),
            Err(DropReason::Replayed)
        );
        let c = rx.counters();
        assert_eq!((c.accepted, c.new_sessions, c.dropped_total()), (2, 1, 1));
    }

    /// A datagram captured and replayed later is rejected: in the same session as a replay,
    /// and after the operator restarted (a new session) as a capture of an old session.
    #[test]
    fn captured_datagram_replayed_later_is_rejected() {
        let (mut tx, mut rx) = pair(NOW_MS);
        let captured = seal(&mut tx, &command(0));
        rx.receive(&captured, peer(), 0, NOW_MS).unwrap();
        for k in 1..50 {
            rx.receive(&seal(&mut tx, &command(k)), peer(), 0, NOW_MS)
                .unwrap();
        }
        assert_eq!(
            rx.receive(&captured, peer(), 10, NOW_MS),
            Err(DropReason::Replayed)
        );
        // Long after, beyond the window.
        for k in 50..1200 {
            rx.receive(
                &seal(&mut tx, &command(k)),
                peer(),
                i64::from(k) * 20_000_000,
                NOW_MS,
            )
            .unwrap();
        }
        assert_eq!(
            rx.receive(&captured, peer(), 30_000_000_000, NOW_MS + 30_000),
            Err(DropReason::TooOld)
        );
        // The operator restarts: new session; the old capture is useless.
        let (mut tx2, _) = pair(NOW_MS + 60_000);
        let fresh = seal(&mut tx2, &command(0));
        assert!(
            rx.receive(&fresh, peer(), 40_000_000_000, NOW_MS + 60_000)
                .unwrap()
                .new_session
        );
        assert_eq!(
            rx.receive(&captured, peer(), 41_000_000_000, NOW_MS + 61_000),
            Err(DropReason::OldSession)
        );
        // A restarted receiver that persisted its floor refuses it too.
        let mut restarted = LinkReceiver::new(
            Keys::from_bytes(&KEY),
            Direction::LocalToRemote,
            ReceiverParams::default(),
            rx.session_floor(),
        );
        assert_eq!(
            restarted.receive(&captured, peer(), 0, NOW_MS + 62_000),
            Err(DropReason::OldSession)
        );
        // One without a floor still refuses it once it is older than max-session-age-s.
        let mut amnesiac = LinkReceiver::new(
            Keys::from_bytes(&KEY),
            Direction::LocalToRemote,
            ReceiverParams::default(),
            0,
        );
        assert_eq!(
            amnesiac.receive(&captured, peer(), 0, NOW_MS + 86_400_001),
            Err(DropReason::OldSession)
        );
    }

    #[test]
    fn forged_datagrams_do_not_move_the_replay_window() {
        let (mut tx, mut rx) = pair(NOW_MS);
        let d0 = seal(&mut tx, &command(0));
        // A forgery with a huge seq (header changed, tag now wrong).
        let mut forged = d0.clone();
        forged[16..24].copy_from_slice(&(1u64 << 40).to_le_bytes());
        assert_eq!(
            rx.receive(&forged, peer(), 0, NOW_MS),
            Err(DropReason::AuthFailed)
        );
        rx.receive(&d0, peer(), 0, NOW_MS).unwrap();
        let d1 = seal(&mut tx, &command(1));
        assert!(rx.receive(&d1, peer(), 0, NOW_MS).is_ok(), "window unmoved");
    }

    #[test]
    fn rate_limited_flood_counted_before_decoding() {
        let keys = Keys::from_bytes(&KEY);
        let params = ReceiverParams {
            rate_limit: RateLimitParams {
                rate_per_s: 10.0,
                burst: 5.0,
                ..RateLimitParams::default()
            },
            ..ReceiverParams::default()
        };
        let mut rx = LinkReceiver::new(keys, Direction::LocalToRemote, params, 0);
        let junk = [0u8; 80];
        for _ in 0..100 {
            let _ = rx.receive(&junk, peer(), 0, NOW_MS);
        }
        let c = rx.counters();
        assert_eq!(c.dropped(DropReason::BadMagic), 5);
        assert_eq!(c.dropped(DropReason::RateLimited), 95);
        assert_eq!(rx.rate_limit_counters().limited_peer, 95);
    }

    /// Junk from thousands of addresses keeps the global bucket empty; the operator, once one
    /// datagram of its session authenticated, still gets every datagram through.
    #[test]
    fn flood_from_many_addresses_does_not_starve_the_authenticated_operator() {
        let (mut tx, mut rx) = pair(NOW_MS);
        let op = peer();
        let junk = |k: u16| SocketAddr::new(IpAddr::V4(Ipv4Addr::new(127, 0, 0, 2)), k);
        rx.receive(&seal(&mut tx, &command(0)), op, 0, NOW_MS)
            .unwrap();
        assert_eq!(rx.trusted_peer(), Some(op));
        let mut accepted = 0;
        for k in 0..100_000u32 {
            let t = i64::from(k) * 10_000; // 100 000/s
            let _ = rx.receive(&[0x59u8; 80], junk(k as u16 % 5000), t, NOW_MS);
            if k % 4_000 == 0 {
                let d = seal(&mut tx, &command(1 + k / 4_000));
                accepted += usize::from(rx.receive(&d, op, t, NOW_MS).is_ok());
            }
        }
        assert_eq!(accepted, 25, "{}", rx.counters());
        let rl = rx.rate_limit_counters();
        assert_eq!(rl.allowed_trusted, 25);
        assert!(rl.limited_global > 95_000, "{rl:?}");
        assert_eq!(rx.trusted_peer(), Some(op));
    }

    /// Trust follows authentic traffic only: forged and replayed datagrams from another
    /// address leave it where it is; the operator's authentic datagram from a new address
    /// moves it there.
    #[test]
    fn trust_follows_authentic_traffic_only() {
        let (mut tx, mut rx) = pair(NOW_MS);
        let (op, other) = (
            peer(),
            SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 40_001),
        );
        let d0 = seal(&mut tx, &command(0));
        rx.receive(&d0, op, 0, NOW_MS).unwrap();
        let mut forged = seal(&mut tx, &command(1));
        forged[40] ^= 1;
        assert_eq!(
            rx.receive(&forged, other, 1, NOW_MS),
            Err(DropReason::AuthFailed)
        );
        assert_eq!(rx.receive(&d0, other, 2, NOW_MS), Err(DropReason::Replayed));
        assert_eq!(rx.trusted_peer(), Some(op));
        rx.receive(&seal(&mut tx, &command(2)), other, 3, NOW_MS)
            .unwrap();
        assert_eq!(rx.trusted_peer(), Some(other));
    }

    #[test]
    fn sender_refuses_nan_and_wrong_direction_without_consuming_seq() {
        let (mut tx, _) = pair(NOW_MS);
        let mut buf = [0u8; MAX_DATAGRAM_LEN];
        let nan = Message::Command(Command {
            index: 0,
            epoch: 0,
            v_cm_s: f64::NAN,
            omega_rad_s: 0.0,
            issue_ns: 0,
        });
        assert_eq!(
            tx.seal(&nan, 0, &mut buf),
            Err(EncodeError::BadValue {
                kind: MessageType::Command
            })
        );
        let fb = Message::Stop(Stop { epoch: 1 });
        assert!(tx.seal(&fb, 0, &mut buf).is_ok());
        let notice = Message::Notice(Notice {
            reason: NoticeReason::StaleCommand,
            index: 3,
            epoch: 1,
            detail: 0,
        });
        assert!(matches!(
            tx.seal(&notice, 0, &mut buf),
            Err(EncodeError::WrongDirection { .. })
        ));
        assert!(matches!(
            tx.seal(&command(0), 0, &mut buf[..79]),
            Err(EncodeError::BufferTooSmall { have: 79, need: 80 })
        ));
        assert_eq!(tx.next_seq(), 1, "only the Stop consumed a number");
    }

    /// The whole receive path (rate limiter with new peers, decode, session switch, replay
    /// window) allocates nothing after `new`.
    #[test]
    fn receive_allocates_nothing() {
        use crate::link::alloc_count::allocations;
        let (mut tx, mut rx) = pair(NOW_MS);
        let datagrams: Vec<Vec<u8>> = (0..20).map(|k| seal(&mut tx, &command(k))).collect();
        let (mut tx2, _) = pair(NOW_MS + 1);
        let newer = seal(&mut tx2, &command(0));
        let peers: Vec<SocketAddr> = (0..100u16)
            .map(|p| SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 1000 + p))
            .collect();
        let before = allocations();
        let mut ok = 0;
        for (k, d) in datagrams.iter().enumerate() {
            ok += usize::from(rx.receive(d, peers[k], 0, NOW_MS).is_ok());
            ok += usize::from(rx.receive(d, peers[k], 0, NOW_MS).is_ok());
        }
        for p in &peers {
            let _ = rx.receive(&[0u8; 60], *p, 1, NOW_MS);
        }
        ok += usize::from(rx.receive(&newer, peers[0], 2, NOW_MS).is_ok());
        let after = allocations();
        assert_eq!(ok, 21);
        assert_eq!(after - before, 0, "the receive path allocated");
    }

    #[test]
    fn receiver_params_validate_prefixes_nested_tables() {
        let mut v = Violations::new();
        let mut p = ReceiverParams::default();
        p.rate_limit.burst = 0.0;
        p.session.max_session_age_s = -1.0;
        p.validate("gateway.link", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "gateway.link.session.max-session-age-s",
                "gateway.link.rate-limit.burst"
            ]
        );
        let parsed: ReceiverParams = toml::from_str("[rate-limit]\nrate-per-s = 5.0\n").unwrap();
        assert_eq!(parsed.rate_limit.rate_per_s, 5.0);
        assert_eq!(parsed.session, SessionParams::default());
    }

    /// Every [`DropReason`] is produced by a crafted datagram, through the receiver.
    #[test]
    fn every_drop_reason_produced_by_a_crafted_datagram() {
        use super::super::wire::tests::seal_raw;
        use std::collections::HashSet;
        let keys = Keys::from_bytes(&KEY);
        let l2r = Direction::LocalToRemote;
        let s1 = session_id(NOW_MS - 1_000, 1);
        let mut tx = LinkSender::new(keys.clone(), l2r, s1);
        let mut rx = LinkReceiver::new(keys.clone(), l2r, ReceiverParams::default(), 0);
        let mut seen = HashSet::new();
        let mut expect = |rx: &mut LinkReceiver, bytes: &[u8], reason: DropReason| {
            assert_eq!(
                rx.receive(bytes, peer(), 0, NOW_MS),
                Err(reason),
                "{reason}"
            );
            seen.insert(reason);
        };
        let good = seal(&mut tx, &command(0));
        let flip = |i: usize| {
            let mut b = good.clone();
            b[i] ^= 0x01;
            b
        };
        expect(&mut rx, &good[..20], DropReason::TooShort);
        expect(&mut rx, &[0u8; 513], DropReason::TooLong);
        expect(&mut rx, &flip(0), DropReason::BadMagic);
        expect(&mut rx, &flip(2), DropReason::BadVersion);
        expect(&mut rx, &flip(5), DropReason::BadHeader);
        let mut unknown = good.clone();
        unknown[3] = 99;
        expect(&mut rx, &unknown, DropReason::UnknownType);
        let mut reflected = good.clone();
        reflected[4] = Direction::RemoteToLocal.code();
        expect(&mut rx, &reflected, DropReason::WrongDirection);
        expect(&mut rx, &good[..60], DropReason::BadLength);
        expect(&mut rx, &flip(12), DropReason::AuthFailed); // header (session) bit
        expect(&mut rx, &flip(40), DropReason::AuthFailed); // ciphertext bit
        expect(&mut rx, &flip(good.len() - 1), DropReason::AuthFailed); // tag bit
        let mut wrong_key = [0u8; 80];
        LinkSender::new(Keys::from_bytes(&[0x43; 32]), l2r, s1)
            .seal(&command(0), 0, &mut wrong_key)
            .unwrap();
        expect(&mut rx, &wrong_key, DropReason::AuthFailed);
        let mut nan = [0u8; Command::LEN];
        nan[8..16].copy_from_slice(&f64::NAN.to_le_bytes());
        expect(
            &mut rx,
            &seal_raw(&keys, 1, l2r, s1, 900, &nan),
            DropReason::BadValue,
        );
        // Replay rules.
        assert!(rx.receive(&good, peer(), 0, NOW_MS).is_ok());
        expect(&mut rx, &good, DropReason::Replayed);
        let mut jump = LinkSender {
            next_seq: 5_000,
            ..tx.clone()
        };
        assert!(
            rx.receive(&seal(&mut jump, &command(1)), peer(), 0, NOW_MS)
                .is_ok()
        );
        let old_seq = seal(&mut tx, &command(2)); // seq 1: now 4999 below the top
        expect(&mut rx, &old_seq, DropReason::TooOld);
        let mut newer = LinkSender::new(keys.clone(), l2r, session_id(NOW_MS, 2));
        assert!(
            rx.receive(&seal(&mut newer, &command(0)), peer(), 0, NOW_MS)
                .unwrap()
                .new_session
        );
        expect(&mut rx, &seal(&mut tx, &command(3)), DropReason::OldSession);
        let mut future = LinkSender::new(keys.clone(), l2r, session_id(NOW_MS + 7_200_000, 0));
        expect(
            &mut rx,
            &seal(&mut future, &command(0)),
            DropReason::FutureSession,
        );
        // Rate limit: a receiver with room for one datagram.
        let mut tight = LinkReceiver::new(
            keys,
            l2r,
            ReceiverParams {
                rate_limit: RateLimitParams {
                    burst: 1.0,
                    rate_per_s: 1.0,
                    ..RateLimitParams::default()
                },
                ..ReceiverParams::default()
            },
            0,
        );
        assert!(tight.receive(&good, peer(), 0, NOW_MS).is_ok());
        expect(&mut tight, &good, DropReason::RateLimited);
        assert_eq!(seen.len(), DropReason::COUNT, "missing: {:?}", {
            let mut m: Vec<_> = DropReason::ALL
                .iter()
                .filter(|r| !seen.contains(r))
                .collect();
            m.sort_by_key(|r| r.index());
            m
        });
        // Each drop was counted under its reason.
        assert_eq!(rx.counters().dropped(DropReason::AuthFailed), 4);
        assert_eq!(rx.counters().dropped(DropReason::OldSession), 1);
    }

    /// 200 000 random and mutated datagrams through `decode` and a receiver: nothing panics,
    /// and nothing is accepted unless it is byte-identical to a datagram the sender sealed
    /// (and then only once by the receiver). Seeded: a failure reproduces.
    #[test]
    fn fuzz_random_and_mutated_datagrams_accepted_only_if_genuine() {
        use rand::{Rng, SeedableRng};
        use rand_pcg::Pcg64Mcg;
        use std::collections::{HashMap, HashSet};
        let _cpu = crate::link::CPU_HEAVY_TEST.lock();
        let seed = 0x5EED_F00D;
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let keys = Keys::from_bytes(&KEY);
        let s = session_id(NOW_MS, 3);
        let mut genuine: HashMap<Vec<u8>, (Direction, Message)> = HashMap::new();
        for dir in [Direction::LocalToRemote, Direction::RemoteToLocal] {
            let mut tx = LinkSender::new(keys.clone(), dir, s);
            for m in super::super::wire::tests::samples() {
                if m.kind().allowed(dir) {
                    for _ in 0..4 {
                        genuine.insert(seal(&mut tx, &m), (dir, m));
                    }
                }
            }
        }
        let corpus: Vec<Vec<u8>> = genuine.keys().cloned().collect();
        let mut rx = LinkReceiver::new(
            keys.clone(),
            Direction::LocalToRemote,
            ReceiverParams {
                rate_limit: RateLimitParams {
                    rate_per_s: 1e9,
                    burst: 1e9,
                    global_rate_per_s: 1e9,
                    global_burst: 1e9,
                    max_peers: 4,
                },
                ..ReceiverParams::default()
            },
            0,
        );
        let mut outcomes: HashMap<Result<(), DropReason>, u64> = HashMap::new();
        let mut accepted_by_rx = HashSet::new();
        let mut buf = Vec::with_capacity(1024);
        for i in 0..200_000u64 {
            buf.clear();
            match rng.random_range(0..8) {
                // Pure noise of any length.
                0 => {
                    let n = rng.random_range(0..600);
                    buf.extend((0..n).map(|_| rng.random::<u8>()));
                }
                // Noise behind a valid-looking header of the right length: reaches the tag check.
                1 => {
                    let src = &corpus[rng.random_range(0..corpus.len())];
                    buf.extend_from_slice(&src[..HEADER_LEN]);
                    buf.extend((HEADER_LEN..src.len()).map(|_| rng.random::<u8>()));
                }
                // Mutations of a genuine datagram.
                _ => {
                    buf.extend_from_slice(&corpus[rng.random_range(0..corpus.len())]);
                    for _ in 0..rng.random_range(1..4) {
                        let len = buf.len();
                        match rng.random_range(0..6) {
                            0 if len > 0 => {
                                let b = rng.random_range(0..len * 8);
                                buf[b / 8] ^= 1 << (b % 8);
                            }
                            1 if len > 0 => {
                                let at = rng.random_range(0..len);
                                buf[at] = rng.random();
                            }
                            2 => buf.truncate(rng.random_range(0..=len)),
                            3 => {
                                buf.extend((0..rng.random_range(1..40)).map(|_| rng.random::<u8>()))
                            }
                            // Splice: header of one datagram, rest of another.
                            4 => {
                                let other = &corpus[rng.random_range(0..corpus.len())];
                                let cut = rng.random_range(0..=len.min(other.len()));
                                buf[..cut].copy_from_slice(&other[..cut]);
                            }
                            _ => {}
                        }
                    }
                }
            }
            {
                let dir = if i % 2 == 0 {
                    Direction::LocalToRemote
                } else {
                    Direction::RemoteToLocal
                };
                let r = decode(&buf, &keys, dir);
                if let Ok(d) = &r {
                    let g = genuine.get(&buf);
                    assert!(
                        g.is_some(),
                        "seed {seed:#x} iteration {i}: accepted a non-genuine datagram {buf:02x?}"
                    );
                    assert_eq!(g.map(|g| (g.0, g.1)), Some((dir, d.msg)));
                }
                *outcomes.entry(r.map(|_| ())).or_default() += 1;
            }
            if let Ok(r) = rx.receive(&buf, peer(), i as i64, NOW_MS) {
                assert!(genuine.contains_key(&buf), "seed {seed:#x} iteration {i}");
                assert!(accepted_by_rx.insert(buf.clone()), "accepted twice");
                assert_eq!(r.header.direction, Direction::LocalToRemote);
            }
        }
        let mut summary: Vec<String> = outcomes
            .iter()
            .map(|(r, n)| match r {
                Ok(()) => format!("accepted {n}"),
                Err(e) => format!("{e} {n}"),
            })
            .collect();
        summary.sort();
        eprintln!(
            "fuzz decode outcomes: {}; receiver: {}",
            summary.join(", "),
            rx.counters()
        );
        let count = |r: DropReason| outcomes.get(&Err(r)).copied().unwrap_or(0);
        // The run exercised the deep paths, not only the cheap rejections.
        assert!(count(DropReason::AuthFailed) > 25_000, "{outcomes:?}");
        assert!(count(DropReason::TooShort) > 1_000, "{outcomes:?}");
        assert!(count(DropReason::BadLength) > 1_000, "{outcomes:?}");
        assert!(
            outcomes.get(&Ok(())).copied().unwrap_or(0) > 0,
            "{outcomes:?}"
        );
        let c = rx.counters();
        assert_eq!(c.accepted + c.dropped_total(), 200_000);
        assert!(c.dropped(DropReason::Replayed) > 0);
    }
}
