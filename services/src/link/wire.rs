//! The link's wire format, version 1 (byte by byte in `docs/wire-protocol.md`): a 32-byte
//! cleartext header (magic, version, type, direction, session, sequence number, send stamp),
//! a fixed-size little-endian body per message type, encrypted, and a 16-byte tag.
//! XChaCha20-Poly1305 under the pre-shared key seals it: the header is the associated data,
//! the nonce is (direction, session, sequence number).
//!
//! [`decode`] checks structure before cryptography and values after it, returns a `Copy`
//! [`DropReason`] for every bad datagram, and must never panic or allocate, whatever the bytes:
//! it is fed straight from the socket. It is stateless; replay and session checks are in
//! [`super::replay`], and [`super::endpoint`] puts them together.

use super::keys::Keys;
use super::stats::DropReason;
use chacha20poly1305::aead::AeadInPlace;
use chacha20poly1305::{Tag, XNonce};
use thiserror::Error;

/// The first two bytes of every datagram: `YL` (Yonder Link).
pub const MAGIC: [u8; 2] = *b"YL";
/// The protocol version this build speaks.
pub const VERSION: u8 = 1;
/// Cleartext header length (bytes).
pub const HEADER_LEN: usize = 32;
/// Poly1305 tag length (bytes).
pub const TAG_LEN: usize = 16;
/// The shortest datagram that can be valid: a header and a tag.
pub const MIN_DATAGRAM_LEN: usize = HEADER_LEN + TAG_LEN;
/// The longest datagram accepted (bytes). Far below every path MTU, so a datagram is never
/// fragmented; every version-1 message fits with room to grow.
pub const MAX_DATAGRAM_LEN: usize = 512;
/// The largest body that fits in [`MAX_DATAGRAM_LEN`].
pub const MAX_BODY_LEN: usize = MAX_DATAGRAM_LEN - HEADER_LEN - TAG_LEN;

/// Which way a datagram travels. Part of the nonce and of the associated data, so a datagram
/// reflected back to its sender never verifies as the other direction's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Direction {
    /// Operator PC (local site) to robot PC (remote site): commands, stops.
    LocalToRemote = 1,
    /// Robot PC to operator PC: feedback, health, notices.
    RemoteToLocal = 2,
}

impl Direction {
    /// The direction for a wire code; `None` for anything but 1 and 2.
    pub const fn from_code(code: u8) -> Option<Direction> {
        match code {
            1 => Some(Direction::LocalToRemote),
            2 => Some(Direction::RemoteToLocal),
            _ => None,
        }
    }

    pub const fn code(self) -> u8 {
        self as u8
    }

    /// The other direction (what this side receives when it sends `self`).
    pub const fn reverse(self) -> Direction {
        match self {
            Direction::LocalToRemote => Direction::RemoteToLocal,
            Direction::RemoteToLocal => Direction::LocalToRemote,
        }
    }
}

/// The message type codes of version 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageType {
    Command = 1,
    Stop = 2,
    Feedback = 3,
    Ping = 4,
    Pong = 5,
    Health = 6,
    Notice = 7,
}

impl MessageType {
    pub const ALL: [MessageType; 7] = [
        MessageType::Command,
        MessageType::Stop,
        MessageType::Feedback,
        MessageType::Ping,
        MessageType::Pong,
        MessageType::Health,
        MessageType::Notice,
    ];

    pub const fn from_code(code: u8) -> Option<MessageType> {
        match code {
            1 => Some(MessageType::Command),
            2 => Some(MessageType::Stop),
            3 => Some(MessageType::Feedback),
            4 => Some(MessageType::Ping),
            5 => Some(MessageType::Pong),
            6 => Some(MessageType::Health),
            7 => Some(MessageType::Notice),
            _ => None,
        }
    }

    pub const fn code(self) -> u8 {
        self as u8
    }

    /// The exact body length of this type (bytes, before encryption; the ciphertext has the
    /// same length).
    pub const fn body_len(self) -> usize {
        match self {
            MessageType::Command => Command::LEN,
            MessageType::Stop => Stop::LEN,
            MessageType::Feedback => Feedback::LEN,
            MessageType::Ping => Ping::LEN,
            MessageType::Pong => Pong::LEN,
            MessageType::Health => Health::LEN,
            MessageType::Notice => Notice::LEN,
        }
    }

    /// The exact datagram length of this type: header + body + tag.
    pub const fn datagram_len(self) -> usize {
        HEADER_LEN + self.body_len() + TAG_LEN
    }

    /// Whether this type may travel in `direction`. Clock-sync pings and pongs go both ways
    /// (each side measures the offset it needs); the rest go one way only.
    pub const fn allowed(self, direction: Direction) -> bool {
        match self {
            MessageType::Command | MessageType::Stop => {
                matches!(direction, Direction::LocalToRemote)
            }
            MessageType::Feedback | MessageType::Health | MessageType::Notice => {
                matches!(direction, Direction::RemoteToLocal)
            }
            MessageType::Ping | MessageType::Pong => true,
        }
    }
}

/// The cleartext header, as decoded. Authenticated (it is the AEAD's associated data), not
/// encrypted: the receiver needs session and sequence number to build the nonce.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: MessageType,
    pub direction: Direction,
    /// The sender's session id (see [`super::replay::session_id`]).
    pub session: u64,
    /// The sender's sequence number in this session (0, 1, 2, …).
    pub seq: u64,
    /// The sender's clock when it sealed the datagram (ns, its `CLOCK_MONOTONIC`).
    pub stamp_ns: i64,
}

/// u_r(i) (spec §1.2): drive with (v, ω) for one period T.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Command index i.
    pub index: u32,
    /// The link epoch the operator believes current (the robot owns epochs, `teleop::control`).
    pub epoch: u32,
    pub v_cm_s: f64,
    pub omega_rad_s: f64,
    /// When the operator issued it (ns, operator's clock): the robot's stale-command rule.
    pub issue_ns: i64,
}

/// An operator stop: bypasses the command queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stop {
    pub epoch: u32,
}

/// Feedback flag: the robot started a new epoch; re-synchronise the virtual robot here.
pub const FLAG_RESYNC: u32 = 1 << 0;
/// Feedback flag: the obstacle guard holds the robot while path remains.
pub const FLAG_BLOCKED: u32 = 1 << 1;
/// Feedback flag: the guard's hard stop (or an operator stop) is active.
pub const FLAG_SAFETY_STOP: u32 = 1 << 2;
/// Feedback flag: the robot finished the path it received and is idle.
pub const FLAG_PATH_DONE: u32 = 1 << 3;
/// Feedback flag: the guard's speed limit U_l (eq. 4.14) is active.
pub const FLAG_SPEED_LIMITED: u32 = 1 << 4;
/// Feedback flag: the robot's side considers the link down (it finishes its path and stops).
pub const FLAG_LINK_DOWN: u32 = 1 << 5;
/// Every flag version 1 defines; any other bit is [`DropReason::BadValue`].
pub const FEEDBACK_FLAGS_KNOWN: u32 = FLAG_RESYNC
    | FLAG_BLOCKED
    | FLAG_SAFETY_STOP
    | FLAG_PATH_DONE
    | FLAG_SPEED_LIMITED
    | FLAG_LINK_DOWN;

/// (j, P_r(j), d_r(j)) of spec §1.2, with the epoch and status flags.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    /// Index of the command at whose start the posture was sampled.
    pub j: u32,
    pub epoch: u32,
    pub x_cm: f64,
    pub y_cm: f64,
    pub theta_rad: f64,
    /// The five IR ranges d_r(j) (cm).
    pub ranges_cm: [f64; 5],
    /// When the posture was measured (ns, robot's clock).
    pub pose_ns: i64,
    /// `FLAG_*` bits.
    pub flags: u32,
}

/// Clock-sync request: t1 = the sender's clock at send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ping {
    pub t1_ns: i64,
}

/// Clock-sync reply: the ping's t1, the replier's receive time t2 and send time t3 (its clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pong {
    pub t1_ns: i64,
    pub t2_ns: i64,
    pub t3_ns: i64,
}

/// Number of topics in [`Health::topics`].
pub const HEALTH_TOPICS: usize = 6;
/// The topics of [`Health::topics`], in wire order.
pub const HEALTH_TOPIC_NAMES: [&str; HEALTH_TOPICS] = [
    "vision/pose",
    "robot/ranges",
    "robot/wheel_cmd",
    "operator/command",
    "filter/command",
    "remote/feedback",
];
/// The services of [`Health::services_alive`], bit 0 first.
pub const HEALTH_SERVICE_NAMES: [&str; 6] = [
    "acquisition",
    "control",
    "command-filter",
    "supervisor-feed",
    "gateway",
    "plant-sim",
];
/// A latency field with no data (no samples yet, or the value does not fit).
pub const NO_DATA_US: u32 = u32::MAX;

/// Publish→receive latency of one topic over the last health period (µs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicLatency {
    /// Samples received in the period.
    pub samples: u32,
    pub p50_us: u32,
    pub p99_us: u32,
    pub max_us: u32,
}

impl TopicLatency {
    /// No samples.
    pub const EMPTY: TopicLatency = TopicLatency {
        samples: 0,
        p50_us: NO_DATA_US,
        p99_us: NO_DATA_US,
        max_us: NO_DATA_US,
    };
}

/// The robot PC's health and link state, once a second: the `health/*` and `link/state`
/// topics folded into one fixed struct for the operator's display.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Health {
    /// Per topic, in [`HEALTH_TOPIC_NAMES`] order.
    pub topics: [TopicLatency; HEALTH_TOPICS],
    /// Control-loop deadline overruns since the control service started.
    pub loop_overruns: u32,
    /// Control-loop wake-up lateness, p99 over the period (µs).
    pub loop_lateness_p99_us: u32,
    /// Service restarts by the launcher since it started.
    pub service_restarts: u32,
    /// Bit i set: service [`HEALTH_SERVICE_NAMES`]`[i]` published health within the period.
    pub services_alive: u32,
    /// Datagrams the gateway accepted from the operator in this session.
    pub link_rx_ok: u32,
    /// Datagrams the gateway dropped (every reason).
    pub link_rx_dropped: u32,
    /// The gateway's RTT estimate (µs; [`NO_DATA_US`] before the first pong).
    pub link_rtt_us: u32,
    /// The gateway's clock-offset estimate, operator clock − robot clock (ns; 0 if unknown).
    pub link_offset_ns: i64,
}

/// Why the robot did not execute something, or stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum NoticeReason {
    /// The command was older than `max-command-age-s` when it became available; detail = its
    /// age (ns). The robot starts a new epoch: re-synchronise.
    StaleCommand = 1,
    /// The command carried an epoch older than the robot's; detail = the robot's epoch.
    StaleEpoch = 2,
    /// A command index was skipped; the robot restarted its path. detail = the missing index.
    MissingCommand = 3,
    /// The path was blocked by an obstacle for `blocked-after-s`; the robot dropped it.
    Blocked = 4,
    /// An operator stop was executed; detail = 0.
    StopExecuted = 5,
    /// The robot's path buffer was full; the command was dropped.
    PathFull = 6,
    /// The command's index was not above the last one accepted (duplicate or out of order).
    OutOfOrder = 7,
}

impl NoticeReason {
    pub const fn from_code(code: u32) -> Option<NoticeReason> {
        match code {
            1 => Some(NoticeReason::StaleCommand),
            2 => Some(NoticeReason::StaleEpoch),
            3 => Some(NoticeReason::MissingCommand),
            4 => Some(NoticeReason::Blocked),
            5 => Some(NoticeReason::StopExecuted),
            6 => Some(NoticeReason::PathFull),
            7 => Some(NoticeReason::OutOfOrder),
            _ => None,
        }
    }

    pub const fn code(self) -> u32 {
        self as u32
    }
}

/// A notice to the operator: what the robot did with command `index`, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Notice {
    pub reason: NoticeReason,
    pub index: u32,
    /// The robot's epoch after the event.
    pub epoch: u32,
    /// Reason-specific value (see [`NoticeReason`]).
    pub detail: i64,
}

/// Any version-1 message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    Command(Command),
    Stop(Stop),
    Feedback(Feedback),
    Ping(Ping),
    Pong(Pong),
    Health(Health),
    Notice(Notice),
}

impl Message {
    pub const fn kind(&self) -> MessageType {
        match self {
            Message::Command(_) => MessageType::Command,
            Message::Stop(_) => MessageType::Stop,
            Message::Feedback(_) => MessageType::Feedback,
            Message::Ping(_) => MessageType::Ping,
            Message::Pong(_) => MessageType::Pong,
            Message::Health(_) => MessageType::Health,
            Message::Notice(_) => MessageType::Notice,
        }
    }
}

/// A datagram that passed every check of [`decode`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    pub header: Header,
    pub msg: Message,
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// The output buffer is shorter than the datagram.
    #[error("output buffer of {have} bytes is shorter than the {need}-byte datagram")]
    BufferTooSmall { have: usize, need: usize },
    /// The message type does not travel in this direction.
    #[error("a {kind:?} message cannot be sent {direction:?}")]
    WrongDirection {
        kind: MessageType,
        direction: Direction,
    },
    /// A field the receiver would reject (a non-finite number, an undefined flag bit).
    #[error("{kind:?} has a field out of its domain (non-finite number or undefined flag)")]
    BadValue { kind: MessageType },
    /// The AEAD refused (cannot happen for datagrams this short).
    #[error("the cipher refused to seal the datagram")]
    Seal,
}

/// The 24-byte XChaCha20-Poly1305 nonce: direction code, seven zero bytes, session (LE),
/// sequence number (LE). Injective in (direction, session, seq), so a nonce repeats for the
/// key only if a sender reuses a (session, seq) pair, which [`super::endpoint::LinkSender`]
/// rules out (see `docs/wire-protocol.md`, "Nonces").
pub fn nonce(direction: Direction, session: u64, seq: u64) -> [u8; 24] {
    let mut n = [0u8; 24];
    n[0] = direction.code();
    n[8..16].copy_from_slice(&session.to_le_bytes());
    n[16..24].copy_from_slice(&seq.to_le_bytes());
    n
}

/// Seals `msg` into `out` and returns the datagram's length.
///
/// `seq` must never repeat within (`direction`, `session`) for this key: that is the nonce
/// rule. [`super::endpoint::LinkSender`] keeps it; call this directly only in tests or with
/// the same discipline.
pub fn encode(
    msg: &Message,
    keys: &Keys,
    direction: Direction,
    session: u64,
    seq: u64,
    stamp_ns: i64,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    let kind = msg.kind();
    if !kind.allowed(direction) {
        return Err(EncodeError::WrongDirection { kind, direction });
    }
    let len = kind.datagram_len();
    if out.len() < len {
        return Err(EncodeError::BufferTooSmall {
            have: out.len(),
            need: len,
        });
    }
    let body_len = kind.body_len();
    let (header, rest) = out.split_at_mut(HEADER_LEN);
    let (body, rest) = rest.split_at_mut(body_len);
    let tag_out = &mut rest[..TAG_LEN];

    header[0..2].copy_from_slice(&MAGIC);
    header[2] = VERSION;
    header[3] = kind.code();
    header[4] = direction.code();
    header[5..8].fill(0);
    header[8..16].copy_from_slice(&session.to_le_bytes());
    header[16..24].copy_from_slice(&seq.to_le_bytes());
    header[24..32].copy_from_slice(&stamp_ns.to_le_bytes());

    let mut w = Writer { buf: body, pos: 0 };
    if !encode_body(msg, &mut w) {
        return Err(EncodeError::BadValue { kind });
    }
    assert_eq!(w.pos, body_len, "body codec length for {kind:?}");

    let n = nonce(direction, session, seq);
    let tag = keys
        .cipher
        .encrypt_in_place_detached(XNonce::from_slice(&n), header, body)
        .map_err(|_| EncodeError::Seal)?;
    tag_out.copy_from_slice(&tag);
    Ok(len)
}

/// The structural checks that need no key, in order: length bounds, magic, version, reserved
/// bytes and direction code, type code, the direction against `expected`, and the exact length
/// of the type. Never panics, never allocates.
pub fn peek_header(bytes: &[u8], expected: Direction) -> Result<Header, DropReason> {
    if bytes.len() < MIN_DATAGRAM_LEN {
        return Err(DropReason::TooShort);
    }
    if bytes.len() > MAX_DATAGRAM_LEN {
        return Err(DropReason::TooLong);
    }
    let mut r = Reader { buf: bytes, pos: 0 };
    let magic = [r.u8()?, r.u8()?];
    if magic != MAGIC {
        return Err(DropReason::BadMagic);
    }
    if r.u8()? != VERSION {
        return Err(DropReason::BadVersion);
    }
    let type_code = r.u8()?;
    let direction = Direction::from_code(r.u8()?).ok_or(DropReason::BadHeader)?;
    if [r.u8()?, r.u8()?, r.u8()?] != [0, 0, 0] {
        return Err(DropReason::BadHeader);
    }
    let kind = MessageType::from_code(type_code).ok_or(DropReason::UnknownType)?;
    if direction != expected || !kind.allowed(direction) {
        return Err(DropReason::WrongDirection);
    }
    if bytes.len() != kind.datagram_len() {
        return Err(DropReason::BadLength);
    }
    Ok(Header {
        kind,
        direction,
        session: r.u64()?,
        seq: r.u64()?,
        stamp_ns: r.i64()?,
    })
}

/// Verifies and opens one datagram received on the side that expects `expected` traffic.
/// Structural checks first (cheap, no key), then the tag, then field domains. Stateless: the
/// caller applies replay and session rules to the returned header. Never panics, never
/// allocates (the body is decrypted in a stack buffer).
pub fn decode(bytes: &[u8], keys: &Keys, expected: Direction) -> Result<Decoded, DropReason> {
    let header = peek_header(bytes, expected)?;
    let body_len = header.kind.body_len();
    let aad = bytes.get(..HEADER_LEN).ok_or(DropReason::TooShort)?;
    let ciphertext = bytes
        .get(HEADER_LEN..HEADER_LEN + body_len)
        .ok_or(DropReason::BadLength)?;
    let tag: [u8; TAG_LEN] = bytes
        .get(HEADER_LEN + body_len..)
        .and_then(|t| t.try_into().ok())
        .ok_or(DropReason::BadLength)?;

    let mut plain = [0u8; MAX_BODY_LEN];
    let body = plain.get_mut(..body_len).ok_or(DropReason::BadLength)?;
    body.copy_from_slice(ciphertext);
    let n = nonce(header.direction, header.session, header.seq);
    keys.cipher
        .decrypt_in_place_detached(XNonce::from_slice(&n), aad, body, &Tag::from(tag))
        .map_err(|_| DropReason::AuthFailed)?;

    let mut r = Reader { buf: body, pos: 0 };
    let msg = decode_body(header.kind, &mut r)?;
    Ok(Decoded { header, msg })
}

fn encode_body(msg: &Message, w: &mut Writer<'_>) -> bool {
    match msg {
        Message::Command(c) => {
            w.u32(c.index);
            w.u32(c.epoch);
            w.f64(c.v_cm_s);
            w.f64(c.omega_rad_s);
            w.i64(c.issue_ns);
            c.v_cm_s.is_finite() && c.omega_rad_s.is_finite()
        }
        Message::Stop(s) => {
            w.u32(s.epoch);
            true
        }
        Message::Feedback(f) => {
            w.u32(f.j);
            w.u32(f.epoch);
            w.f64(f.x_cm);
            w.f64(f.y_cm);
            w.f64(f.theta_rad);
            for r in f.ranges_cm {
                w.f64(r);
            }
            w.i64(f.pose_ns);
            w.u32(f.flags);
            f.x_cm.is_finite()
                && f.y_cm.is_finite()
                && f.theta_rad.is_finite()
                && f.ranges_cm.iter().all(|r| r.is_finite())
                && f.flags & !FEEDBACK_FLAGS_KNOWN == 0
        }
        Message::Ping(p) => {
            w.i64(p.t1_ns);
            true
        }
        Message::Pong(p) => {
            w.i64(p.t1_ns);
            w.i64(p.t2_ns);
            w.i64(p.t3_ns);
            true
        }
        Message::Health(h) => {
            for t in &h.topics {
                w.u32(t.samples);
                w.u32(t.p50_us);
                w.u32(t.p99_us);
                w.u32(t.max_us);
            }
            w.u32(h.loop_overruns);
            w.u32(h.loop_lateness_p99_us);
            w.u32(h.service_restarts);
            w.u32(h.services_alive);
            w.u32(h.link_rx_ok);
            w.u32(h.link_rx_dropped);
            w.u32(h.link_rtt_us);
            w.i64(h.link_offset_ns);
            true
        }
        Message::Notice(n) => {
            w.u32(n.reason.code());
            w.u32(n.index);
            w.u32(n.epoch);
            w.i64(n.detail);
            true
        }
    }
}

fn finite(x: f64) -> Result<f64, DropReason> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(DropReason::BadValue)
    }
}

fn decode_body(kind: MessageType, r: &mut Reader<'_>) -> Result<Message, DropReason> {
    Ok(match kind {
        MessageType::Command => Message::Command(Command {
            index: r.u32()?,
            epoch: r.u32()?,
            v_cm_s: finite(r.f64()?)?,
            omega_rad_s: finite(r.f64()?)?,
            issue_ns: r.i64()?,
        }),
        MessageType::Stop => Message::Stop(Stop { epoch: r.u32()? }),
        MessageType::Feedback => {
            let j = r.u32()?;
            let epoch = r.u32()?;
            let x_cm = finite(r.f64()?)?;
            let y_cm = finite(r.f64()?)?;
            let theta_rad = finite(r.f64()?)?;
            let mut ranges_cm = [0.0; 5];
            for d in &mut ranges_cm {
                *d = finite(r.f64()?)?;
            }
            let pose_ns = r.i64()?;
            let flags = r.u32()?;
            if flags & !FEEDBACK_FLAGS_KNOWN != 0 {
                return Err(DropReason::BadValue);
            }
            Message::Feedback(Feedback {
                j,
                epoch,
                x_cm,
                y_cm,
                theta_rad,
                ranges_cm,
                pose_ns,
                flags,
            })
        }
        MessageType::Ping => Message::Ping(Ping { t1_ns: r.i64()? }),
        MessageType::Pong => Message::Pong(Pong {
            t1_ns: r.i64()?,
            t2_ns: r.i64()?,
            t3_ns: r.i64()?,
        }),
        MessageType::Health => {
            let mut topics = [TopicLatency::EMPTY; HEALTH_TOPICS];
            for t in &mut topics {
                *t = TopicLatency {
                    samples: r.u32()?,
                    p50_us: r.u32()?,
                    p99_us: r.u32()?,
                    max_us: r.u32()?,
                };
            }
            Message::Health(Health {
                topics,
                loop_overruns: r.u32()?,
                loop_lateness_p99_us: r.u32()?,
                service_restarts: r.u32()?,
                services_alive: r.u32()?,
                link_rx_ok: r.u32()?,
                link_rx_dropped: r.u32()?,
                link_rtt_us: r.u32()?,
                link_offset_ns: r.i64()?,
            })
        }
        MessageType::Notice => Message::Notice(Notice {
            reason: NoticeReason::from_code(r.u32()?).ok_or(DropReason::BadValue)?,
            index: r.u32()?,
            epoch: r.u32()?,
            detail: r.i64()?,
        }),
    })
}

impl Command {
    pub const LEN: usize = 32;
}
impl Stop {
    pub const LEN: usize = 4;
}
impl Feedback {
    pub const LEN: usize = 84;
}
impl Ping {
    pub const LEN: usize = 8;
}
impl Pong {
    pub const LEN: usize = 24;
}
impl Health {
    pub const LEN: usize = 16 * HEALTH_TOPICS + 7 * 4 + 8;
}
impl Notice {
    pub const LEN: usize = 20;
}

/// Little-endian writer over a body of exactly the right length (checked by `encode`).
struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put<const N: usize>(&mut self, b: [u8; N]) {
        self.buf[self.pos..self.pos + N].copy_from_slice(&b);
        self.pos += N;
    }
    fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes());
    }
    fn i64(&mut self, v: i64) {
        self.put(v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes());
    }
}

/// Little-endian reader that reports running out of bytes as [`DropReason::BadLength`]
/// instead of panicking (decode checks lengths first, so this is a second line of defence).
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], DropReason> {
        let end = self.pos.checked_add(N).ok_or(DropReason::BadLength)?;
        let b: [u8; N] = self
            .buf
            .get(self.pos..end)
            .and_then(|s| s.try_into().ok())
            .ok_or(DropReason::BadLength)?;
        self.pos = end;
        Ok(b)
    }
    fn u8(&mut self) -> Result<u8, DropReason> {
        Ok(self.take::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32, DropReason> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64, DropReason> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn i64(&mut self) -> Result<i64, DropReason> {
        Ok(i64::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64, DropReason> {
        Ok(f64::from_le_bytes(self.take()?))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::link::keys::to_hex;

    /// The golden key: bytes 0x00, 0x01, …, 0x1f.
    pub(crate) fn golden_keys() -> Keys {
        let mut k = [0u8; 32];
        for (i, b) in k.iter_mut().enumerate() {
            *b = i as u8;
        }
        Keys::from_bytes(&k)
    }
    pub(crate) const GOLDEN_SESSION: u64 = 0x0198_6E1D_D400_BEEF;
    pub(crate) const GOLDEN_SEQ: u64 = 7;
    pub(crate) const GOLDEN_STAMP: i64 = 123_456_789_012;

    /// One message of each type, with every field distinct.
    pub(crate) fn samples() -> [Message; 7] {
        [
            Message::Command(Command {
                index: 42,
                epoch: 3,
                v_cm_s: 20.0,
                omega_rad_s: -0.5,
                issue_ns: 123_000_000_000,
            }),
            Message::Stop(Stop { epoch: 4 }),
            Message::Feedback(Feedback {
                j: 41,
                epoch: 3,
                x_cm: 150.25,
                y_cm: 76.5,
                theta_rad: 1.5,
                ranges_cm: [10.0, 20.5, 30.0, 40.0, 80.0],
                pose_ns: 123_400_000_000,
                flags: FLAG_RESYNC | FLAG_PATH_DONE,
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
            }),
            Message::Notice(Notice {
                reason: NoticeReason::StaleCommand,
                index: 40,
                epoch: 4,
                detail: 2_500_000_000,
            }),
        ]
    }

    pub(crate) fn direction_of(m: &Message) -> Direction {
        if m.kind().allowed(Direction::LocalToRemote) {
            Direction::LocalToRemote
        } else {
            Direction::RemoteToLocal
        }
    }

    pub(crate) fn seal_golden(m: &Message) -> Vec<u8> {
        let mut out = [0u8; MAX_DATAGRAM_LEN];
        let n = encode(
            m,
            &golden_keys(),
            direction_of(m),
            GOLDEN_SESSION,
            GOLDEN_SEQ,
            GOLDEN_STAMP,
            &mut out,
        )
        .unwrap();
        out[..n].to_vec()
    }

    /// The exact bytes of one datagram of each type under the golden key, session, sequence
    /// number and stamp: header (32 bytes), ciphertext, tag (16 bytes). Checked independently
    /// with `docs/wire-protocol-check.py` (HChaCha20 + RFC 8439 ChaCha20-Poly1305 in Python).
    /// A change here is a wire-format change: bump VERSION.
    const GOLDEN: [(MessageType, &str); 7] = [
        (
            MessageType::Command,
            concat!(
                "594c010101000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "68be4b4f1571ce110d996ac5d1f2f536ea504cb509d389af8cc26400f37fffa6",
                "8d9560f78a276dc5465a051ee11fce2e",
            ),
        ),
        (
            MessageType::Stop,
            concat!(
                "594c010201000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "46be4b4f",
                "1ac4f218babb69547567f43389d2bd3f",
            ),
        ),
        (
            MessageType::Feedback,
            concat!(
                "594c010302000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "c6743cffb7bd22be8c6248f3b2462645020ecd128967732b82b218d80b381e37",
                "bc04275a8f311d7974b8737c2f57ae793184d7c17b951a870f523f26bb425078",
                "04a7abb28b9f5590414ea31f29d18cc5fa0af2c0",
                "4b97f01940b4c3ecb1db0feb3d90dc5d",
            ),
        ),
        (
            MessageType::Ping,
            concat!(
                "594c010401000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "aabd4b4f1671ce11",
                "1916ee1d5767bd1228df847b11e10c6d",
            ),
        ),
        (
            MessageType::Pong,
            concat!(
                "594c010501000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "aabd4b4f1671ce11dd606fefd0f2c17652ad499f08d36910",
                "5bda931a800c0354c9e5b1991cac934d",
            ),
        ),
        (
            MessageType::Health,
            concat!(
                "594c010602000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "f1743cff9cbd22bed36248f3608e4405020ecd1276b8df947d4de727f4c719f7",
                "a804275aa63139392eb8737c57d79a393384d7c15d9524c728523f269c421438",
                "04a7abb27460fe2fbe236a5bca2e733af00af2c01e2c51fa61eb5ab63deb84ad",
                "1c7446616421f37f832d687708a0132a463cd7b1062ac71f1b7bdb9db713352b",
                "6bb13e0b",
                "042b11dbbbe31b879eff7c9cd1e42719",
            ),
        ),
        (
            MessageType::Notice,
            concat!(
                "594c010702000000efbe00d41d6e98010700000000000000141a99be1c000000",
                "ee743cff9cbd22be886248f3b2774690020ecd12",
                "b22dd0b3a4f5756cfa5e79af71cd9561",
            ),
        ),
    ];

    #[test]
    fn golden_bytes_pin_the_format() {
        for (m, (kind, hex)) in samples().iter().zip(GOLDEN) {
            assert_eq!(m.kind(), kind);
            let bytes = seal_golden(m);
            assert_eq!(to_hex(&bytes), hex, "{kind:?}");
            assert_eq!(bytes.len(), kind.datagram_len());
            let d = decode(&bytes, &golden_keys(), direction_of(m)).unwrap();
            assert_eq!(d.msg, *m);
            assert_eq!(
                d.header,
                Header {
                    kind,
                    direction: direction_of(m),
                    session: GOLDEN_SESSION,
                    seq: GOLDEN_SEQ,
                    stamp_ns: GOLDEN_STAMP,
                }
            );
        }
    }

    #[test]
    fn header_layout_is_cleartext_little_endian() {
        let b = seal_golden(&samples()[0]);
        assert_eq!(&b[0..2], b"YL");
        assert_eq!(b[2], VERSION);
        assert_eq!(b[3], MessageType::Command.code());
        assert_eq!(b[4], Direction::LocalToRemote.code());
        assert_eq!(&b[5..8], &[0, 0, 0]);
        assert_eq!(b[8..16], GOLDEN_SESSION.to_le_bytes());
        assert_eq!(b[16..24], GOLDEN_SEQ.to_le_bytes());
        assert_eq!(b[24..32], GOLDEN_STAMP.to_le_bytes());
    }

    #[test]
    fn exact_lengths_per_type_fit_max_datagram() {
        let lens: Vec<usize> = MessageType::ALL.iter().map(|k| k.datagram_len()).collect();
        assert_eq!(lens, [80, 52, 132, 56, 72, 180, 68]);
        assert!(lens.iter().all(|l| *l <= MAX_DATAGRAM_LEN));
        assert_eq!(Health::LEN, 132);
    }

    #[test]
    fn nonce_is_injective_in_direction_session_seq() {
        let a = nonce(Direction::LocalToRemote, 1, 2);
        assert_ne!(a, nonce(Direction::RemoteToLocal, 1, 2));
        assert_ne!(a, nonce(Direction::LocalToRemote, 2, 2));
        assert_ne!(a, nonce(Direction::LocalToRemote, 1, 3));
        assert_ne!(
            a,
            nonce(Direction::LocalToRemote, 2, 1),
            "fields do not overlap"
        );
        assert_eq!(a[0], 1);
        assert_eq!(&a[1..8], &[0; 7]);
    }

    /// Seals arbitrary header codes and body bytes, to craft datagrams that are authentic but
    /// malformed (only a buggy or hostile key holder could send them).
    pub(crate) fn seal_raw(
        keys: &Keys,
        type_code: u8,
        direction: Direction,
        session: u64,
        seq: u64,
        body: &[u8],
    ) -> Vec<u8> {
        let mut out = vec![0u8; HEADER_LEN + body.len() + TAG_LEN];
        out[0..2].copy_from_slice(&MAGIC);
        out[2] = VERSION;
        out[3] = type_code;
        out[4] = direction.code();
        out[8..16].copy_from_slice(&session.to_le_bytes());
        out[16..24].copy_from_slice(&seq.to_le_bytes());
        let (header, rest) = out.split_at_mut(HEADER_LEN);
        let (b, t) = rest.split_at_mut(body.len());
        b.copy_from_slice(body);
        let tag = keys
            .cipher
            .encrypt_in_place_detached(
                XNonce::from_slice(&nonce(direction, session, seq)),
                header,
                b,
            )
            .unwrap();
        t.copy_from_slice(&tag);
        out
    }

    #[test]
    fn authentic_but_out_of_domain_bodies_are_bad_value() {
        let k = golden_keys();
        let l2r = Direction::LocalToRemote;
        let r2l = Direction::RemoteToLocal;
        // Command with v = NaN.
        let mut body = [0u8; Command::LEN];
        body[8..16].copy_from_slice(&f64::NAN.to_le_bytes());
        let d = seal_raw(&k, 1, l2r, 1, 0, &body);
        assert_eq!(decode(&d, &k, l2r), Err(DropReason::BadValue));
        // Command with ω = +∞.
        let mut body = [0u8; Command::LEN];
        body[16..24].copy_from_slice(&f64::INFINITY.to_le_bytes());
        assert_eq!(
            decode(&seal_raw(&k, 1, l2r, 1, 1, &body), &k, l2r),
            Err(DropReason::BadValue)
        );
        // Feedback with an undefined flag bit, and with a NaN range.
        let mut body = [0u8; Feedback::LEN];
        body[80..84].copy_from_slice(&(1u32 << 31).to_le_bytes());
        assert_eq!(
            decode(&seal_raw(&k, 3, r2l, 1, 0, &body), &k, r2l),
            Err(DropReason::BadValue)
        );
        let mut body = [0u8; Feedback::LEN];
        body[40..48].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(
            decode(&seal_raw(&k, 3, r2l, 1, 1, &body), &k, r2l),
            Err(DropReason::BadValue)
        );
        // Notice with an undefined reason code.
        let body = [0u8; Notice::LEN];
        assert_eq!(
            decode(&seal_raw(&k, 7, r2l, 1, 2, &body), &k, r2l),
            Err(DropReason::BadValue)
        );
        // The all-zero Feedback is fine: the checks above are what failed.
        let body = [0u8; Feedback::LEN];
        assert!(decode(&seal_raw(&k, 3, r2l, 1, 3, &body), &k, r2l).is_ok());
    }

    #[test]
    fn structural_checks_in_order() {
        let k = golden_keys();
        let l2r = Direction::LocalToRemote;
        let good = seal_golden(&samples()[0]);
        let with = |i: usize, v: u8| {
            let mut b = good.clone();
            b[i] = v;
            b
        };
        let dec = |b: &[u8]| decode(b, &k, l2r);
        assert_eq!(
            dec(&good[..MIN_DATAGRAM_LEN - 1]),
            Err(DropReason::TooShort)
        );
        assert_eq!(dec(&[]), Err(DropReason::TooShort));
        assert_eq!(dec(&[0u8; MAX_DATAGRAM_LEN + 1]), Err(DropReason::TooLong));
        assert_eq!(dec(&with(0, b'X')), Err(DropReason::BadMagic));
        assert_eq!(dec(&with(1, b'X')), Err(DropReason::BadMagic));
        assert_eq!(dec(&with(2, 2)), Err(DropReason::BadVersion));
        assert_eq!(dec(&with(2, 0)), Err(DropReason::BadVersion));
        assert_eq!(dec(&with(3, 0)), Err(DropReason::UnknownType));
        assert_eq!(dec(&with(3, 8)), Err(DropReason::UnknownType));
        assert_eq!(dec(&with(4, 0)), Err(DropReason::BadHeader));
        assert_eq!(dec(&with(4, 3)), Err(DropReason::BadHeader));
        assert_eq!(dec(&with(6, 1)), Err(DropReason::BadHeader));
        // A Command reflected back to the operator.
        assert_eq!(
            decode(&good, &k, Direction::RemoteToLocal),
            Err(DropReason::WrongDirection)
        );
        // Feedback type code in a local→remote header.
        assert_eq!(dec(&with(3, 3)), Err(DropReason::WrongDirection));
        // Stop type code on a Command-length datagram.
        assert_eq!(dec(&with(3, 2)), Err(DropReason::BadLength));
        let mut long = good.clone();
        long.push(0);
        assert_eq!(dec(&long), Err(DropReason::BadLength));
        assert_eq!(dec(&good[..good.len() - 1]), Err(DropReason::BadLength));
    }

    #[test]
    fn tampering_or_wrong_key_fails_authentication() {
        let k = golden_keys();
        for m in samples() {
            let dir = direction_of(&m);
            let good = seal_golden(&m);
            // Every bit of session, seq and stamp, every bit of the body and of the tag.
            for bit in 8 * 8..good.len() * 8 {
                let mut b = good.clone();
                b[bit / 8] ^= 1 << (bit % 8);
                assert_eq!(
                    decode(&b, &k, dir),
                    Err(DropReason::AuthFailed),
                    "{:?} bit {bit}",
                    m.kind()
                );
            }
            let mut other = [0u8; 32];
            other[31] = 1;
            assert_eq!(
                decode(&good, &Keys::from_bytes(&other), dir),
                Err(DropReason::AuthFailed)
            );
        }
    }

    #[test]
    fn decode_allocates_nothing() {
        use crate::link::alloc_count::allocations;
        let k = golden_keys();
        let datagrams: Vec<(Vec<u8>, Direction)> = samples()
            .iter()
            .map(|m| (seal_golden(m), direction_of(m)))
            .collect();
        let mut bad = datagrams[2].0.clone();
        bad[40] ^= 1;
        let before = allocations();
        let mut ok = 0;
        for (d, dir) in &datagrams {
            ok += usize::from(decode(d, &k, *dir).is_ok());
        }
        let failed = decode(&bad, &k, Direction::RemoteToLocal).is_err();
        let after = allocations();
        assert_eq!((ok, failed), (7, true));
        assert_eq!(after - before, 0, "decode allocated");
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
                (any::<u32>(), any::<u32>(), finite(), finite(), any::<i64>()).prop_map(
                    |(index, epoch, v_cm_s, omega_rad_s, issue_ns)| {
                        Message::Command(Command {
                            index,
                            epoch,
                            v_cm_s,
                            omega_rad_s,
                            issue_ns,
                        })
                    }
                ),
                any::<u32>().prop_map(|epoch| Message::Stop(Stop { epoch })),
                (
                    (any::<u32>(), any::<u32>()),
                    (finite(), finite(), finite()),
                    prop::array::uniform5(finite()),
                    any::<i64>(),
                    0u32..=FEEDBACK_FLAGS_KNOWN
                )
                    .prop_map(
                        |((j, epoch), (x_cm, y_cm, theta_rad), ranges_cm, pose_ns, f)| {
                            Message::Feedback(Feedback {
                                j,
                                epoch,
                                x_cm,
                                y_cm,
                                theta_rad,
                                ranges_cm,
                                pose_ns,
                                flags: f & FEEDBACK_FLAGS_KNOWN,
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
                    any::<i64>()
                )
                    .prop_map(|(topics, u, link_offset_ns)| Message::Health(
                        Health {
                            topics,
                            loop_overruns: u[0],
                            loop_lateness_p99_us: u[1],
                            service_restarts: u[2],
                            services_alive: u[3],
                            link_rx_ok: u[4],
                            link_rx_dropped: u[5],
                            link_rtt_us: u[6],
                            link_offset_ns,
                        }
                    )),
                (1u32..=7, any::<u32>(), any::<u32>(), any::<i64>()).prop_map(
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
            /// Every valid message survives encode → decode exactly, with its header.
            #[test]
            fn encode_decode_round_trip(
                m in arb_message(),
                session in any::<u64>(),
                seq in any::<u64>(),
                stamp in any::<i64>(),
                key in any::<[u8; 32]>(),
            ) {
                let keys = Keys::from_bytes(&key);
                let dir = direction_of(&m);
                let mut out = [0u8; MAX_DATAGRAM_LEN];
                let n = encode(&m, &keys, dir, session, seq, stamp, &mut out).unwrap();
                prop_assert_eq!(n, m.kind().datagram_len());
                let d = decode(&out[..n], &keys, dir).unwrap();
                prop_assert_eq!(d.msg, m);
                prop_assert_eq!((d.header.session, d.header.seq, d.header.stamp_ns), (session, seq, stamp));
                prop_assert_eq!(decode(&out[..n], &keys, dir.reverse()), Err(DropReason::WrongDirection));
            }
        }
    }
}
