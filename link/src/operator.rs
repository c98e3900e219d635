//! The operator's end of the link: when to hand-shake (first, on a lost answer, to rekey, when
//! the robot falls silent), what the robot answered, and the sessions to send and receive in.
//!
//! The operator holds at most one handshake in flight, its current session and the one before
//! it (datagrams the robot sealed just before the rekey are still accepted). It sends its first
//! datagram of a new session at once: that confirms the handshake at the robot, which replies
//! only on a confirmed session. What it knows about the robot's answers ([`OperatorLink::phase`])
//! is what the operator program tells the person: no answer, refused, under load, connected.
//!
//! Pure: times come from the caller, randomness from `snow`'s generator; the transport path
//! allocates nothing.

use crate::handshake::COOKIE_SECRET_LIFETIME_NS;
use crate::handshake::{COOKIE_LEN, HandshakeError, InitPayload, Initiator, ResponseStatus};
use crate::keys::{Psk, PublicKey, SecretKey};
use crate::params::LinkParams;
use crate::session::Session;
use crate::stats::{DropReason, RxCounters};
use crate::wire::{self, DatagramType, Decoded, Direction, EncodeError, INIT_LEN, Message};
use snow::resolvers::{CryptoResolver, DefaultResolver};

/// What one received datagram led to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OperatorEvent {
    /// A handshake completed: send a datagram in the new session now (it confirms it).
    Established {
        /// The first session of this run.
        first: bool,
    },
    /// The robot refused this operator's key: it is not on the robot's allow list.
    Refused,
    /// The robot is under load and sent a cookie: hand-shake again with it (at once).
    Cookie,
    /// An authentic message from the robot.
    Message(Decoded),
    /// Dropped for this reason.
    Dropped(DropReason),
}

/// Where the link stands, for the person at the operator PC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No session yet: handshakes sent, no answer (or none that authenticated).
    Connecting,
    /// A session is up.
    Established,
    /// The robot answered with a refusal: this operator's key is not on its allow list.
    Refused,
}

/// The operator's end. See the module documentation.
pub struct OperatorLink {
    me: SecretKey,
    robot: PublicKey,
    psk: Option<Psk>,
    params: LinkParams,
    link_timeout_ns: i64,
    run_id: u64,
    rng: Box<dyn snow::types::Random>,
    pending: Option<(Initiator, i64)>,
    cookie: Option<([u8; COOKIE_LEN], i64)>,
    current: Option<Session>,
    previous: Option<Session>,
    last_rx_ns: Option<i64>,
    last_init_ns: Option<i64>,
    last_timestamp_ns: u64,
    phase: Phase,
    /// Set when the next handshake may go out at once (a cookie just arrived).
    hurry: bool,
    counters: RxCounters,
    /// Handshake initiations sent.
    pub initiations: u64,
    /// Cookie replies received (the robot was under load).
    pub cookies: u64,
    /// Answers to a handshake that did not authenticate (another robot key, another
    /// pre-shared key, or forged).
    pub bad_answers: u64,
    /// Sessions established (rekeys included).
    pub sessions: u64,
}

impl std::fmt::Debug for OperatorLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorLink")
            .field("robot", &self.robot)
            .field("phase", &self.phase)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl OperatorLink {
    /// The operator's end with its key `me`, the robot's public key, the optional pre-shared
    /// key; `link_timeout_ns` of silence from a robot that was connected starts a new
    /// handshake. `None` when the operating system's random source is not available.
    pub fn new(
        me: SecretKey,
        robot: PublicKey,
        psk: Option<Psk>,
        params: LinkParams,
        link_timeout_ns: i64,
    ) -> Option<OperatorLink> {
        let mut rng = DefaultResolver.resolve_rng()?;
        let mut r = [0u8; 8];
        rng.try_fill_bytes(&mut r).ok()?;
        Some(OperatorLink {
            me,
            robot,
            psk,
            params,
            link_timeout_ns,
            run_id: u64::from_le_bytes(r),
            rng,
            pending: None,
            cookie: None,
            current: None,
            previous: None,
            last_rx_ns: None,
            last_init_ns: None,
            last_timestamp_ns: 0,
            phase: Phase::Connecting,
            hurry: false,
            counters: RxCounters::default(),
            initiations: 0,
            cookies: 0,
            bad_answers: 0,
            sessions: 0,
        })
    }

    /// The robot's public key this end expects.
    pub fn robot_key(&self) -> &PublicKey {
        &self.robot
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Whether a session was ever established in this run.
    pub fn ever_established(&self) -> bool {
        self.sessions > 0
    }

    pub fn counters(&self) -> RxCounters {
        self.counters
    }

    /// The current session's age, if one is up.
    pub fn session_age_ns(&self, now_ns: i64) -> Option<i64> {
        self.current.as_ref().map(|s| s.age_ns(now_ns))
    }

    /// Whether a session can carry a datagram now.
    pub fn can_send(&self, now_ns: i64) -> bool {
        self.current.as_ref().is_some_and(|s| !s.expired(now_ns))
    }

    /// A handshake initiation to send now, if one is due: none yet; the last one unanswered
    /// for `handshake-retry-ms` (or just answered with a cookie); the session due for rekeying
    /// (by age or count) or expired; or the robot silent for the link timeout. `unix_ns` is
    /// the wall clock, for the initiation's timestamp. Writes it into `out`.
    pub fn poll(
        &mut self,
        now_ns: i64,
        unix_ns: u64,
        out: &mut [u8; INIT_LEN],
    ) -> Result<bool, HandshakeError> {
        let retry_ns = match self.phase {
            // A refusal stands until the robot's list changes: ask again, slowly.
            Phase::Refused => self.params.session.handshake_retry_ns().saturating_mul(10),
            _ => self.params.session.handshake_retry_ns(),
        };
        let since_last = self
            .last_init_ns
            .map_or(i64::MAX, |t| now_ns.saturating_sub(t));
        let due = match (&self.pending, &self.current) {
            (Some(_), _) => self.hurry || since_last >= retry_ns,
            (None, None) => since_last >= retry_ns,
            (None, Some(s)) => {
                s.expired(now_ns)
                    || s.age_ns(now_ns) >= self.params.session.rekey_after_ns()
                    || s.sent() >= self.params.session.rekey_after_messages
                    || self
                        .last_rx_ns
                        .is_some_and(|t| now_ns.saturating_sub(t) > self.link_timeout_ns)
            }
        };
        if !due {
            return Ok(false);
        }
        self.hurry = false;
        if self
            .cookie
            .is_some_and(|(_, t)| now_ns.saturating_sub(t) >= COOKIE_SECRET_LIFETIME_NS)
        {
            self.cookie = None;
        }
        // Strictly increasing, even if the wall clock stands still or steps back.
        let timestamp_ns = unix_ns.max(self.last_timestamp_ns + 1);
        self.last_timestamp_ns = timestamp_ns;
        let mut idx = [0u8; 4];
        let _ = self.rng.try_fill_bytes(&mut idx);
        let index = u32::from_le_bytes(idx).max(1);
        let payload = InitPayload {
            timestamp_ns,
            run_id: self.run_id,
        };
        let cookie = self.cookie.as_ref().map(|(c, _)| c);
        let i = Initiator::start(
            &self.me,
            &self.robot,
            self.psk.as_ref(),
            payload,
            index,
            cookie,
            None,
            out,
        )?;
        self.pending = Some((i, now_ns));
        self.last_init_ns = Some(now_ns);
        self.initiations += 1;
        Ok(true)
    }

    /// Runs every check on one datagram from the robot's address, received at `now_ns`.
    pub fn receive(&mut self, bytes: &[u8], now_ns: i64) -> OperatorEvent {
        let e = match wire::datagram_type(bytes, Direction::RemoteToLocal) {
            Err(r) => OperatorEvent::Dropped(r),
            Ok(DatagramType::Transport) => self.transport(bytes, now_ns),
            Ok(DatagramType::HandshakeResponse) => self.response(bytes, now_ns),
            Ok(DatagramType::CookieReply) => self.cookie_reply(bytes, now_ns),
            Ok(DatagramType::HandshakeInit) => OperatorEvent::Dropped(DropReason::WrongDirection),
        };
        match e {
            OperatorEvent::Dropped(r) => self.counters.record_drop(r),
            OperatorEvent::Message(_) => self.counters.accepted += 1,
            OperatorEvent::Established { .. } => self.counters.handshakes += 1,
            OperatorEvent::Refused | OperatorEvent::Cookie => {}
        }
        e
    }

    fn transport(&mut self, bytes: &[u8], now_ns: i64) -> OperatorEvent {
        let header = match wire::peek_transport(bytes, Direction::RemoteToLocal) {
            Ok(h) => h,
            Err(r) => return OperatorEvent::Dropped(r),
        };
        let Some(s) = [self.current.as_mut(), self.previous.as_mut()]
            .into_iter()
            .flatten()
            .find(|s| s.local_index == header.receiver)
        else {
            return OperatorEvent::Dropped(DropReason::UnknownSession);
        };
        match s.open(bytes, header, now_ns) {
            Ok(d) => {
                self.last_rx_ns = Some(self.last_rx_ns.map_or(now_ns, |t| t.max(now_ns)));
                OperatorEvent::Message(d)
            }
            Err(r) => OperatorEvent::Dropped(r),
        }
    }

    fn response(&mut self, bytes: &[u8], now_ns: i64) -> OperatorEvent {
        let Some((i, _)) = self.pending.as_mut() else {
            return OperatorEvent::Dropped(DropReason::UnknownSession);
        };
        let r = match i.read_response(bytes) {
            Ok(r) => r,
            Err(e) => {
                if matches!(e, DropReason::HandshakeFailed | DropReason::BadMac1) {
                    self.bad_answers += 1;
                }
                return OperatorEvent::Dropped(e);
            }
        };
        let local_index = i.local_index();
        self.pending = None;
        match (r.status, r.keys) {
            (ResponseStatus::Accepted, Some(keys)) => {
                let first = self.sessions == 0;
                let s = Session::new(
                    &keys,
                    Direction::LocalToRemote,
                    local_index,
                    r.remote_index,
                    now_ns,
                    self.params.session.reject_after_ns(),
                );
                self.previous = self.current.replace(s);
                self.sessions += 1;
                self.phase = Phase::Established;
                // A fresh session counts as hearing from the robot: the silence rule starts now.
                self.last_rx_ns = Some(now_ns);
                OperatorEvent::Established { first }
            }
            _ => {
                self.phase = Phase::Refused;
                self.current = None;
                self.previous = None;
                OperatorEvent::Refused
            }
        }
    }

    fn cookie_reply(&mut self, bytes: &[u8], now_ns: i64) -> OperatorEvent {
        let Some((i, _)) = self.pending.as_ref() else {
            return OperatorEvent::Dropped(DropReason::UnknownSession);
        };
        match i.read_cookie(bytes) {
            Ok(c) => {
                self.cookie = Some((c, now_ns));
                self.cookies += 1;
                self.hurry = true;
                OperatorEvent::Cookie
            }
            Err(r) => OperatorEvent::Dropped(r),
        }
    }

    /// Seals `msg` in the current session at `now_ns` into `out`.
    pub fn seal(
        &mut self,
        msg: &Message,
        now_ns: i64,
        out: &mut [u8],
    ) -> Result<usize, EncodeError> {
        let s = self.current.as_mut().ok_or(EncodeError::NoSession)?;
        s.seal(msg, now_ns, now_ns, out)
    }
}

// `INIT_LEN` sized buffers: `poll` writes a whole initiation.
const _: () = assert!(INIT_LEN <= wire::MAX_DATAGRAM_LEN);
