//! The robot's end of the link: every datagram from the network through the checks in order,
//! the handshakes of the operators on the allow list, their sessions, and the floods.
//!
//! Receive order, cheapest first (`docs/wire-protocol.md`, "Receiving"):
//! 1. Structure: length, magic, version, type ([`crate::wire::datagram_type`]).
//! 2. A transport datagram: the session its receiver index names (unknown: dropped), the
//!    address that completed that session's handshake (any other: dropped before decryption),
//!    the replay window, the tag, the fields; only then the session's own rate limit. A
//!    datagram that has not authenticated never charges an authenticated session's budget.
//! 3. An initiation: its mac1 (made for this robot's key, or dropped unanswered); a repeat of
//!    an initiation already answered at the same address gets the same answer, at no cost;
//!    otherwise (a new one, or a copy from another address, at most [`MAX_PENDING_ADDRS`]
//!    addresses) it needs a token of the handshake budget, or, when the
//!    budget is empty (under load), a mac2 that proves its sender's address with a cookie, or
//!    it is answered with a cookie reply instead. Then the Noise message, the allow list
//!    (unknown key: an authenticated refusal), the operator's timestamp (not newer than its
//!    last: a replay, unanswered).
//!
//! A handshake is only confirmed, and its session only used to reply, once the operator's
//! first transport datagram under the new keys authenticates, from the address that the
//! initiation came from and the response went to: that address is the session's, and replies
//! go nowhere else. A copy of the initiation from another address gets a response of its own
//! (other keys, another index), which only the holder of the operator's ephemeral key could
//! use, and only from that other address; so a copy of the confirming datagram raced from
//! there is refused, and the operator's own confirms its own response. A change of address
//! needs a new handshake. A replayed initiation can never displace a live session, and a
//! captured session is worthless: its keys died with it. (An attacker on the path that races
//! copies from more than [`MAX_PENDING_ADDRS`] addresses at every handshake can keep the
//! operator out, as one that drops its datagrams can; it can never drive or read anything.)
//!
//! Pure: times and randomness come from the caller or `snow`'s generator; nothing reads a
//! clock; the transport path allocates nothing.

use crate::handshake::{HandshakeError, InitPayload, MAC_LEN, ReadInit, Responder, ResponseStatus};
use crate::keys::{Psk, PublicKey, SecretKey};
use crate::params::LinkParams;
use crate::ratelimit::{AddressBuckets, TokenBucket};
use crate::session::Session;
use crate::stats::{DropReason, RxCounters};
use crate::wire::{
    self, COOKIE_REPLY_LEN, DatagramType, Decoded, Direction, EncodeError, INIT_LEN, Message,
    RESPONSE_LEN,
};
use snow::resolvers::{CryptoResolver, DefaultResolver};
use std::net::SocketAddr;

/// Operators an allow list may name.
pub const MAX_OPERATORS: usize = 64;
/// Answered, unconfirmed handshakes kept per operator.
pub const MAX_PENDING: usize = 8;
/// Addresses one initiation is answered at, each with a response (keys, index) of its own:
/// a copy raced from another address must not keep the real one from being answered, and the
/// copy's answer is of no use to anyone but the operator at that other address.
pub const MAX_PENDING_ADDRS: usize = 4;
/// How long an answered handshake waits for the operator's first datagram.
pub const PENDING_LIFETIME_NS: i64 = 10_000_000_000;

/// An operator the robot allows: a name for people, and its public key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OperatorEntry {
    pub name: String,
    pub public_key: PublicKey,
}

/// A stable handle of an operator on the allow list (survives changes of the list).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PeerId(pub u32);

#[derive(Debug)]
struct Live {
    session: Session,
    addr: SocketAddr,
    run_id: u64,
}

#[derive(Debug)]
struct Pending {
    session: Session,
    /// The initiation's mac1: identifies its exact bytes.
    init_id: [u8; MAC_LEN],
    payload: InitPayload,
    /// Where the initiation came from and the response went: the only address that may
    /// confirm it.
    addr: SocketAddr,
    response: [u8; RESPONSE_LEN],
}

#[derive(Debug)]
struct Peer {
    id: PeerId,
    entry: OperatorEntry,
    /// The newest initiation timestamp confirmed (or restored from a previous run).
    last_timestamp_ns: u64,
    current: Option<Live>,
    previous: Option<Live>,
    pending: [Option<Pending>; MAX_PENDING],
    /// Since when this operator run has been connected (robot clock).
    connected_since_ns: Option<i64>,
    last_rx_ns: Option<i64>,
    bucket: TokenBucket,
    accepted: u64,
}

/// What one received datagram led to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobotEvent {
    /// Send the first `len` bytes of the output buffer back to the sender (a handshake
    /// response, a refusal or a cookie reply).
    Reply(usize),
    /// An authentic message of `peer`'s session.
    Message {
        peer: PeerId,
        decoded: Decoded,
        /// Set on the first datagram of a newly confirmed session.
        started: Option<SessionStart>,
    },
    /// Dropped for this reason.
    Dropped(DropReason),
}

/// A session just confirmed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionStart {
    /// A new operator run (it restarted, or connects for the first time), not a rekey of the
    /// run already connected.
    pub new_run: bool,
}

/// An operator as `yonder stats` shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerInfo {
    pub id: PeerId,
    pub name: String,
    pub public_key: PublicKey,
    /// The address of its current session.
    pub addr: SocketAddr,
    /// Since when its run has been connected (robot clock, ns).
    pub connected_since_ns: i64,
    /// Its last authentic datagram (robot clock, ns).
    pub last_rx_ns: i64,
    /// Authentic datagrams accepted from it.
    pub accepted: u64,
}

/// The robot's end. See the module documentation.
pub struct RobotLink {
    responder: Responder,
    params: LinkParams,
    peers: Vec<Peer>,
    next_peer_id: u32,
    handshake_budget: TokenBucket,
    proven: AddressBuckets,
    cookie_budget: TokenBucket,
    rng: Box<dyn snow::types::Random>,
    counters: RxCounters,
    /// Cookie replies sent.
    pub cookie_replies: u64,
    /// Handshake responses sent (refusals included).
    pub responses: u64,
}

impl std::fmt::Debug for RobotLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobotLink")
            .field("public", self.responder.public())
            .field("peers", &self.peers.len())
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

/// Why a [`RobotLink`] could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RobotLinkError {
    #[error("the operating system's random source is not available")]
    Random,
    #[error("the allow list names {0} operators; at most {MAX_OPERATORS} are supported")]
    TooManyOperators(usize),
    #[error("operators {0:?} and {1:?} have the same public key")]
    DuplicateKey(String, String),
}

impl RobotLink {
    /// The robot's end with its static key, the optional pre-shared key and the operators it
    /// allows.
    pub fn new(
        secret: SecretKey,
        psk: Option<Psk>,
        operators: &[OperatorEntry],
        params: LinkParams,
    ) -> Result<RobotLink, RobotLinkError> {
        let r = &params.rate_limit;
        let rng = DefaultResolver
            .resolve_rng()
            .ok_or(RobotLinkError::Random)?;
        let mut link = RobotLink {
            responder: Responder::new(secret, psk),
            params,
            peers: Vec::with_capacity(MAX_OPERATORS),
            next_peer_id: 1,
            handshake_budget: TokenBucket::new(r.handshake_rate_per_s, r.handshake_burst),
            proven: AddressBuckets::new(
                r.cookie_handshake_rate_per_s,
                r.cookie_handshake_rate_per_s.max(1.0),
                r.max_peers,
            ),
            cookie_budget: TokenBucket::new(r.cookie_reply_rate_per_s, r.cookie_reply_rate_per_s),
            rng,
            counters: RxCounters::default(),
            cookie_replies: 0,
            responses: 0,
        };
        link.set_operators(operators)?;
        Ok(link)
    }

    /// This robot's public key.
    pub fn public_key(&self) -> &PublicKey {
        self.responder.public()
    }

    pub fn counters(&self) -> RxCounters {
        self.counters
    }

    /// Replaces the allow list. Operators that are no longer on it lose their sessions at
    /// once and are refused at their next handshake; those still on it (by public key) keep
    /// everything.
    pub fn set_operators(&mut self, operators: &[OperatorEntry]) -> Result<(), RobotLinkError> {
        if operators.len() > MAX_OPERATORS {
            return Err(RobotLinkError::TooManyOperators(operators.len()));
        }
        for (i, a) in operators.iter().enumerate() {
            if let Some(b) = operators[..i].iter().find(|b| b.public_key == a.public_key) {
                return Err(RobotLinkError::DuplicateKey(b.name.clone(), a.name.clone()));
            }
        }
        self.peers
            .retain(|p| operators.iter().any(|o| o.public_key == p.entry.public_key));
        for o in operators {
            match self
                .peers
                .iter_mut()
                .find(|p| p.entry.public_key == o.public_key)
            {
                Some(p) => p.entry.name = o.name.clone(),
                None => {
                    let r = &self.params.rate_limit;
                    self.peers.push(Peer {
                        id: PeerId(self.next_peer_id),
                        entry: o.clone(),
                        last_timestamp_ns: 0,
                        current: None,
                        previous: None,
                        pending: Default::default(),
                        connected_since_ns: None,
                        last_rx_ns: None,
                        bucket: TokenBucket::new(r.rate_per_s, r.burst),
                        accepted: 0,
                    });
                    self.next_peer_id += 1;
                }
            }
        }
        Ok(())
    }

    /// The newest handshake timestamp accepted from each operator: persist it, and give it to
    /// [`Self::restore_timestamps`] after a restart, so a restarted robot refuses replays of
    /// initiations it answered before (they could never complete a session anyway).
    pub fn timestamps(&self) -> Vec<(PublicKey, u64)> {
        self.peers
            .iter()
            .map(|p| (p.entry.public_key, p.last_timestamp_ns))
            .collect()
    }

    /// See [`Self::timestamps`].
    pub fn restore_timestamps(&mut self, saved: &[(PublicKey, u64)]) {
        for (key, ts) in saved {
            if let Some(p) = self.peers.iter_mut().find(|p| p.entry.public_key == *key) {
                p.last_timestamp_ns = p.last_timestamp_ns.max(*ts);
            }
        }
    }

    /// The operators with a live session, in allow-list order.
    pub fn connected(&self, now_ns: i64) -> impl Iterator<Item = PeerInfo> + '_ {
        self.peers.iter().filter_map(move |p| {
            let live = p.current.as_ref().filter(|l| !l.session.expired(now_ns))?;
            Some(PeerInfo {
                id: p.id,
                name: p.entry.name.clone(),
                public_key: p.entry.public_key,
                addr: live.addr,
                connected_since_ns: p.connected_since_ns.unwrap_or(now_ns),
                last_rx_ns: p.last_rx_ns.unwrap_or(now_ns),
                accepted: p.accepted,
            })
        })
    }

    /// The name of `peer`, if it is on the allow list.
    pub fn name(&self, peer: PeerId) -> Option<&str> {
        self.peer(peer).map(|p| p.entry.name.as_str())
    }

    /// When `peer` last sent an authentic datagram.
    pub fn last_rx_ns(&self, peer: PeerId) -> Option<i64> {
        self.peer(peer)?.last_rx_ns
    }

    /// Whether `peer` has a live session at `now_ns`.
    pub fn is_connected(&self, peer: PeerId, now_ns: i64) -> bool {
        self.peer(peer)
            .and_then(|p| p.current.as_ref())
            .is_some_and(|l| !l.session.expired(now_ns))
    }

    fn peer(&self, id: PeerId) -> Option<&Peer> {
        self.peers.iter().find(|p| p.id == id)
    }

    /// Seals `msg` for `peer`'s current session; returns its length and the address to send
    /// it to (the one that completed the handshake).
    pub fn seal_to(
        &mut self,
        peer: PeerId,
        msg: &Message,
        now_ns: i64,
        out: &mut [u8],
    ) -> Result<(usize, SocketAddr), EncodeError> {
        let live = self
            .peers
            .iter_mut()
            .find(|p| p.id == peer)
            .and_then(|p| p.current.as_mut())
            .ok_or(EncodeError::NoSession)?;
        let n = live.session.seal(msg, now_ns, now_ns, out)?;
        Ok((n, live.addr))
    }

    /// Forgets what has expired: sessions older than `reject-after-s`, answered handshakes
    /// never confirmed.
    pub fn expire(&mut self, now_ns: i64) {
        for p in &mut self.peers {
            if p.current
                .as_ref()
                .is_some_and(|l| l.session.expired(now_ns))
            {
                p.current = None;
                p.connected_since_ns = None;
            }
            if p.previous
                .as_ref()
                .is_some_and(|l| l.session.expired(now_ns))
            {
                p.previous = None;
            }
            for slot in &mut p.pending {
                if slot
                    .as_ref()
                    .is_some_and(|q| q.session.age_ns(now_ns) >= PENDING_LIFETIME_NS)
                {
                    *slot = None;
                }
            }
        }
    }

    /// Runs every check on one datagram from `from`, received at `now_ns`; `out` (at least
    /// [`RESPONSE_LEN`] bytes) receives a reply to send back, if any. Counts the outcome.
    pub fn receive(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        out: &mut [u8],
    ) -> RobotEvent {
        let event = match wire::datagram_type(bytes, Direction::LocalToRemote) {
            Err(r) => RobotEvent::Dropped(r),
            Ok(DatagramType::Transport) => self.transport(bytes, from, now_ns),
            Ok(_) => match self.initiation(bytes, from, now_ns, out) {
                Ok(e) => e,
                Err(r) => RobotEvent::Dropped(r),
            },
        };
        match event {
            RobotEvent::Dropped(r) => self.counters.record_drop(r),
            RobotEvent::Message { .. } => self.counters.accepted += 1,
            RobotEvent::Reply(_) => {}
        }
        event
    }

    /// Counts a drop decided above the link (e.g. a command from an operator who does not
    /// drive), so that every reason shows in one place.
    pub fn record_drop(&mut self, reason: DropReason) {
        self.counters.record_drop(reason);
    }

    fn transport(&mut self, bytes: &[u8], from: SocketAddr, now_ns: i64) -> RobotEvent {
        let header = match wire::peek_transport(bytes, Direction::LocalToRemote) {
            Ok(h) => h,
            Err(r) => return RobotEvent::Dropped(r),
        };
        let index = header.receiver;
        // At most MAX_OPERATORS × (2 + MAX_PENDING) integer compares.
        let Some(pi) = self.peers.iter().position(|p| {
            p.current
                .as_ref()
                .is_some_and(|l| l.session.local_index == index)
                || p.previous
                    .as_ref()
                    .is_some_and(|l| l.session.local_index == index)
                || p.pending
                    .iter()
                    .flatten()
                    .any(|q| q.session.local_index == index)
        }) else {
            return RobotEvent::Dropped(DropReason::UnknownSession);
        };
        let p = &mut self.peers[pi];
        let mut started = None;
        let decoded = if let Some(live) = [p.current.as_mut(), p.previous.as_mut()]
            .into_iter()
            .flatten()
            .find(|l| l.session.local_index == index)
        {
            if live.addr != from {
                return RobotEvent::Dropped(DropReason::WrongAddress);
            }
            match live.session.open(bytes, header, now_ns) {
                Ok(d) => d,
                Err(r) => return RobotEvent::Dropped(r),
            }
        } else {
            let Some(slot) = p
                .pending
                .iter()
                .position(|q| q.as_ref().is_some_and(|q| q.session.local_index == index))
            else {
                return RobotEvent::Dropped(DropReason::UnknownSession);
            };
            let q = p.pending[slot].as_mut().expect("found above");
            if q.addr != from {
                return RobotEvent::Dropped(DropReason::WrongAddress);
            }
            let d = match q.session.open(bytes, header, now_ns) {
                Ok(d) => d,
                Err(r) => return RobotEvent::Dropped(r),
            };
            // Confirmed: the operator holds the keys, at `from`.
            let q = p.pending[slot].take().expect("found above");
            let new_run = p
                .current
                .as_ref()
                .is_none_or(|l| l.run_id != q.payload.run_id || l.session.expired(now_ns));
            p.last_timestamp_ns = p.last_timestamp_ns.max(q.payload.timestamp_ns);
            for other in &mut p.pending {
                if other
                    .as_ref()
                    .is_some_and(|o| o.payload.timestamp_ns <= q.payload.timestamp_ns)
                {
                    *other = None;
                }
            }
            p.previous = p.current.take();
            p.current = Some(Live {
                session: q.session,
                addr: from,
                run_id: q.payload.run_id,
            });
            if new_run {
                p.connected_since_ns = Some(now_ns);
            }
            self.counters.handshakes += 1;
            started = Some(SessionStart { new_run });
            d
        };
        // Authentic: only now may it cost this operator's own budget.
        if !p.bucket.take(now_ns) {
            return RobotEvent::Dropped(DropReason::RateLimited);
        }
        p.last_rx_ns = Some(p.last_rx_ns.map_or(now_ns, |t| t.max(now_ns)));
        p.accepted += 1;
        RobotEvent::Message {
            peer: p.id,
            decoded,
            started,
        }
    }

    fn random<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        // The OS generator does not fail once it has been opened; if it ever did, the zero
        // bytes would make an index, a cookie nonce or the cookie secret predictable: that
        // weakens only the flood protection, never a session (snow draws its own keys).
        let _ = self.rng.try_fill_bytes(&mut b);
        b
    }

    /// Whether `i` is zero or the index of a live, previous or pending session of this robot.
    fn index_taken(&self, i: u32) -> bool {
        i == 0
            || self.peers.iter().any(|p| {
                [p.current.as_ref(), p.previous.as_ref()]
                    .into_iter()
                    .flatten()
                    .any(|l| l.session.local_index == i)
                    || p.pending
                        .iter()
                        .flatten()
                        .any(|q| q.session.local_index == i)
            })
    }

    /// A receiver index no live, previous or pending session uses. At most
    /// `MAX_OPERATORS × (2 + MAX_PENDING)` of the 2^32 indices are taken, so a random draw
    /// almost always succeeds; the scan after 16 unlucky draws bounds the work anyway.
    fn fresh_index(&mut self) -> u32 {
        for _ in 0..16 {
            let i = u32::from_le_bytes(self.random());
            if !self.index_taken(i) {
                return i;
            }
        }
        (1..=u32::MAX)
            .find(|&i| !self.index_taken(i))
            .expect("fewer sessions than receiver indices")
    }

    fn initiation(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        out: &mut [u8],
    ) -> Result<RobotEvent, DropReason> {
        if bytes.len() != INIT_LEN {
            return Err(DropReason::BadLength);
        }
        if out.len() < RESPONSE_LEN.max(COOKIE_REPLY_LEN) {
            // A caller's mistake, not the sender's: refuse rather than panic on the robot.
            debug_assert!(false, "reply buffer shorter than RESPONSE_LEN");
            return Err(DropReason::TooLong);
        }
        if !self.responder.check_mac1(bytes) {
            return Err(DropReason::BadMac1);
        }
        let init_id: [u8; MAC_LEN] = bytes[INIT_LEN - 2 * MAC_LEN..INIT_LEN - MAC_LEN]
            .try_into()
            .map_err(|_| DropReason::BadLength)?;
        // A repeat of an initiation already answered at this address: the same answer, no
        // public-key work. A copy from another address is answered on its own (below).
        let mut copies = 0;
        for q in self.peers.iter().flat_map(|p| p.pending.iter().flatten()) {
            if q.init_id == init_id {
                if q.addr == from {
                    out[..RESPONSE_LEN].copy_from_slice(&q.response);
                    self.responses += 1;
                    return Ok(RobotEvent::Reply(RESPONSE_LEN));
                }
                copies += 1;
            }
        }
        if copies >= MAX_PENDING_ADDRS {
            return Err(DropReason::RateLimited);
        }
        if self.responder.cookie_secret_due(now_ns) {
            let secret = self.random();
            self.responder.set_cookie_secret(secret, now_ns);
        }
        let proven = self.responder.check_mac2(bytes, from);
        let admitted = if proven {
            self.proven.take(from, now_ns)
        } else {
            self.handshake_budget.take(now_ns)
        };
        if !admitted {
            if proven || !self.cookie_budget.take(now_ns) {
                return Err(DropReason::RateLimited);
            }
            let nonce = self.random();
            let reply: &mut [u8; COOKIE_REPLY_LEN] = (&mut out[..COOKIE_REPLY_LEN])
                .try_into()
                .map_err(|_| DropReason::TooLong)?;
            self.responder.cookie_reply(bytes, from, nonce, reply);
            self.cookie_replies += 1;
            // Counted as dropped (not processed); the reply still goes out.
            self.counters.record_drop(DropReason::UnderLoad);
            return Ok(RobotEvent::Reply(COOKIE_REPLY_LEN));
        }
        let read = self.responder.read_init(bytes)?;
        let local_index = self.fresh_index();
        let response: &mut [u8; RESPONSE_LEN] = (&mut out[..RESPONSE_LEN])
            .try_into()
            .map_err(|_| DropReason::TooLong)?;
        let Some(pi) = self
            .peers
            .iter()
            .position(|p| p.entry.public_key == read.remote_static)
        else {
            self.respond(read, ResponseStatus::UnknownKey, local_index, response)
                .map_err(|_| DropReason::HandshakeFailed)?;
            self.responses += 1;
            self.counters.record_drop(DropReason::UnknownPeer);
            return Ok(RobotEvent::Reply(RESPONSE_LEN));
        };
        let ts = read.payload.timestamp_ns;
        let p = &self.peers[pi];
        // Newer than the last confirmed; and than every other answered initiation, unless it is
        // a copy of one of them (same bytes, same timestamp).
        let newest_pending = p
            .pending
            .iter()
            .flatten()
            .map(|q| q.payload.timestamp_ns)
            .max();
        if ts <= p.last_timestamp_ns || (copies == 0 && newest_pending.is_some_and(|n| ts <= n)) {
            return Err(DropReason::ReplayedHandshake);
        }
        let payload = read.payload;
        let remote_index = read.remote_index;
        let keys = self
            .respond(read, ResponseStatus::Accepted, local_index, response)
            .map_err(|_| DropReason::HandshakeFailed)?
            .ok_or(DropReason::HandshakeFailed)?;
        let session = Session::new(
            &keys,
            Direction::RemoteToLocal,
            local_index,
            remote_index,
            now_ns,
            self.params.session.reject_after_ns(),
        );
        let pending = Pending {
            session,
            init_id,
            payload,
            addr: from,
            response: *response,
        };
        let p = &mut self.peers[pi];
        // Room for it: a free slot, else the oldest initiation's answers go (never this one's:
        // it has fewer than MAX_PENDING answers).
        let slot = p
            .pending
            .iter()
            .position(Option::is_none)
            .unwrap_or_else(|| {
                p.pending
                    .iter()
                    .enumerate()
                    .filter(|(_, q)| q.as_ref().is_some_and(|q| q.init_id != init_id))
                    .min_by_key(|(_, q)| q.as_ref().map_or(0, |q| q.payload.timestamp_ns))
                    .map_or(0, |(i, _)| i)
            });
        p.pending[slot] = Some(pending);
        self.responses += 1;
        Ok(RobotEvent::Reply(RESPONSE_LEN))
    }

    fn respond(
        &self,
        read: ReadInit,
        status: ResponseStatus,
        local_index: u32,
        out: &mut [u8; RESPONSE_LEN],
    ) -> Result<Option<crate::handshake::TransportKeys>, HandshakeError> {
        self.responder.respond(read, status, local_index, out)
    }
}
