//! The link's wire format, version 2 (byte by byte in `docs/wire-protocol.md`).
//!
//! Every datagram starts with the magic `YL`, the version and a datagram type: the three
//! handshake datagrams (initiation, response, cookie reply; [`crate::handshake`] builds and
//! reads them) and the transport datagram, which carries one message of a session:
//!
//! ```text
//! 0   "YL", version 2, type 4        4 bytes
//! 4   receiver index (LE u32)        the receiving side's index of the session
//! 8   counter (LE u64)               0, 1, 2, … per session and direction: the nonce
//! 16  message kind (u8), 7 zero bytes
//! 24  send stamp (LE i64, ns)        the sender's CLOCK_MONOTONIC
//! 32  body (fixed length per kind), encrypted
//! ..  tag (16 bytes)
//! ```
//!
//! ChaCha20-Poly1305 (RFC 8439) under the session's key for this direction seals it: the
//! 32-byte header is the associated data, the nonce is four zero bytes and the counter (LE),
//! as WireGuard's. Each direction has its own key, so a datagram reflected to its sender never
//! verifies.
//!
//! [`open`] checks structure before cryptography and values after it, returns a `Copy`
//! [`DropReason`] for every bad datagram, and must never panic or allocate, whatever the bytes:
//! it is fed straight from the socket. It is stateless; the replay window is in
//! [`crate::session`].

use crate::stats::DropReason;
use chacha20poly1305::{AeadInOut, ChaCha20Poly1305, Nonce, Tag};
use thiserror::Error;

/// The first two bytes of every datagram: `YL` (Yonder Link).
pub const MAGIC: [u8; 2] = *b"YL";
/// The protocol version this build speaks.
pub const VERSION: u8 = 2;
/// Poly1305 tag length (bytes).
pub const TAG_LEN: usize = 16;
/// The transport datagram's cleartext header (bytes).
pub const TRANSPORT_HEADER_LEN: usize = 32;
/// The longest datagram accepted (bytes). Far below every path MTU, so a datagram is never
/// fragmented; every version-2 datagram fits with room to grow.
pub const MAX_DATAGRAM_LEN: usize = 512;
/// The largest body that fits in [`MAX_DATAGRAM_LEN`].
pub const MAX_BODY_LEN: usize = MAX_DATAGRAM_LEN - TRANSPORT_HEADER_LEN - TAG_LEN;
/// The shortest datagram of any type: a transport datagram carrying a ping.
pub const MIN_DATAGRAM_LEN: usize = TRANSPORT_HEADER_LEN + Ping::LEN + TAG_LEN;
const _: () = assert!(MIN_DATAGRAM_LEN <= COOKIE_REPLY_LEN);

/// Length of a handshake initiation (bytes).
pub const INIT_LEN: usize = 152;
/// Length of a handshake response (bytes).
pub const RESPONSE_LEN: usize = 100;
/// Length of a cookie reply (bytes).
pub const COOKIE_REPLY_LEN: usize = 64;

/// The datagram types of version 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DatagramType {
    /// Operator → robot: the first Noise message (`e, es, s, ss`), with the MACs.
    HandshakeInit = 1,
    /// Robot → operator: the second Noise message (`e, ee, se, psk`), with the MACs.
    HandshakeResponse = 2,
    /// Robot → operator: a cookie instead of a response, when the robot is under load.
    CookieReply = 3,
    /// Either way: one message of a session.
    Transport = 4,
}

impl DatagramType {
    pub const fn from_code(code: u8) -> Option<DatagramType> {
        match code {
            1 => Some(DatagramType::HandshakeInit),
            2 => Some(DatagramType::HandshakeResponse),
            3 => Some(DatagramType::CookieReply),
            4 => Some(DatagramType::Transport),
            _ => None,
        }
    }

    pub const fn code(self) -> u8 {
        self as u8
    }

    /// Whether this type travels in `direction`.
    pub const fn allowed(self, direction: Direction) -> bool {
        match self {
            DatagramType::HandshakeInit => matches!(direction, Direction::LocalToRemote),
            DatagramType::HandshakeResponse | DatagramType::CookieReply => {
                matches!(direction, Direction::RemoteToLocal)
            }
            DatagramType::Transport => true,
        }
    }
}

/// The checks every datagram goes through first, in order: length bounds, magic, version,
/// type, and whether the type travels to this side (`expected`). Cheap, no key. Never panics,
/// never allocates.
pub fn datagram_type(bytes: &[u8], expected: Direction) -> Result<DatagramType, DropReason> {
    if bytes.len() < MIN_DATAGRAM_LEN {
        return Err(DropReason::TooShort);
    }
    if bytes.len() > MAX_DATAGRAM_LEN {
        return Err(DropReason::TooLong);
    }
    if bytes[0..2] != MAGIC {
        return Err(DropReason::BadMagic);
    }
    if bytes[2] != VERSION {
        return Err(DropReason::BadVersion);
    }
    let t = DatagramType::from_code(bytes[3]).ok_or(DropReason::UnknownType)?;
    if !t.allowed(expected) {
        return Err(DropReason::WrongDirection);
    }
    Ok(t)
}

/// Which way a datagram travels: which key seals it, and which message kinds it may carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Direction {
    /// Operator PC (local site) to robot PC (remote site): commands, stops.
    LocalToRemote = 1,
    /// Robot PC to operator PC: feedback, health, notices.
    RemoteToLocal = 2,
}

impl Direction {
    /// The other direction (what this side receives when it sends `self`).
    pub const fn reverse(self) -> Direction {
        match self {
            Direction::LocalToRemote => Direction::RemoteToLocal,
            Direction::RemoteToLocal => Direction::LocalToRemote,
        }
    }
}

/// The message kinds of version 2.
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

    /// The exact body length of this kind (bytes, before encryption; the ciphertext has the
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

    /// The exact transport datagram length of this kind: header + body + tag.
    pub const fn datagram_len(self) -> usize {
        TRANSPORT_HEADER_LEN + self.body_len() + TAG_LEN
    }

    /// Whether this kind may travel in `direction`. Clock-sync pings and pongs go both ways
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

/// The cleartext header of a transport datagram, as decoded. Authenticated (it is the AEAD's
/// associated data), not encrypted: the receiver needs the index to find the session and the
/// counter for the nonce.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransportHeader {
    /// The receiving side's index of the session.
    pub receiver: u32,
    /// The sender's counter in this session and direction (0, 1, 2, …).
    pub counter: u64,
    pub kind: MessageType,
    /// The sender's clock when it sealed the datagram (ns, its `CLOCK_MONOTONIC`).
    pub stamp_ns: i64,
}

/// u_r(i) (spec §1.2): drive with (v, ω) for one period T.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Command index i.
    pub index: u32,
    /// The operator stop this command is issued after ([`Stop::stop_id`]; 0: none in this
    /// run): the robot holds a stop until a command issued after it arrives.
    pub after_stop: u32,
    /// The link epoch the operator believes current (the robot owns epochs, `teleop::control`).
    pub epoch: u64,
    pub v_cm_s: f64,
    pub omega_rad_s: f64,
    /// When the operator issued it (ns, operator's clock): the robot's stale-command rule.
    pub issue_ns: i64,
}

/// An operator stop: bypasses the command queue, is latched at the robot, and is resent until
/// the robot acknowledges it ([`Feedback::stop_ack`], [`Health::stop_ack`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stop {
    pub epoch: u64,
    /// 1, 2, 3, … per operator run; a resend carries the same id.
    pub stop_id: u32,
}

/// Feedback flag: the robot started a new epoch; re-synchronise the virtual robot here.
pub const FLAG_RESYNC: u32 = 1 << 0;
/// Feedback flag: the obstacle guard holds the robot while path remains.
pub const FLAG_BLOCKED: u32 = 1 << 1;
/// Feedback flag: the guard's hard stop is active.
pub const FLAG_SAFETY_STOP: u32 = 1 << 2;
/// Feedback flag: the robot finished the path it received and is idle.
pub const FLAG_PATH_DONE: u32 = 1 << 3;
/// Feedback flag: the guard's speed limit U_l (eq. 4.14) is active.
pub const FLAG_SPEED_LIMITED: u32 = 1 << 4;
/// Feedback flag: the robot's side considers the link down.
pub const FLAG_LINK_DOWN: u32 = 1 << 5;
/// Feedback flag: the robot holds an operator stop (until a command issued after it).
pub const FLAG_STOP_LATCHED: u32 = 1 << 6;
/// Every flag version 2 defines; any other bit is [`DropReason::BadValue`].
pub const FEEDBACK_FLAGS_KNOWN: u32 = FLAG_RESYNC
    | FLAG_BLOCKED
    | FLAG_SAFETY_STOP
    | FLAG_PATH_DONE
    | FLAG_SPEED_LIMITED
    | FLAG_LINK_DOWN
    | FLAG_STOP_LATCHED;

/// (j, P_r(j), d_r(j)) of spec §1.2, with the epoch, status flags and the stop acknowledgement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    /// Index of the command at whose start the posture was sampled [R-1].
    pub j: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    pub epoch: u64,
    pub x_cm: f64,
    pub y_cm: f64,
    pub theta_rad: f64,
    /// The five IR ranges d_r(j) (cm).
    pub ranges_cm: [f64; 5],
    /// When the posture was measured (ns, robot's clock).
    pub pose_ns: i64,
    /// The newest operator stop (id) the robot has executed in this operator run; 0: none.
    pub stop_ack: u32,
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

/// Who drives the robot, as [`Health::drive`] tells one operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Drive {
    /// Nobody drives: the next operator to send a command will.
    Nobody = 0,
    /// The operator this health summary goes to drives.
    You = 1,
    /// Another operator drives; this one's commands are refused (its stops are not).
    Other = 2,
}

impl Drive {
    pub const fn from_code(code: u32) -> Option<Drive> {
        match code {
            0 => Some(Drive::Nobody),
            1 => Some(Drive::You),
            2 => Some(Drive::Other),
            _ => None,
        }
    }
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
    /// Datagrams the gateway accepted from this operator.
    pub link_rx_ok: u32,
    /// Datagrams the gateway dropped (every reason, every sender).
    pub link_rx_dropped: u32,
    /// Round trip of the gateway's clock-sync pings (µs), or [`NO_DATA_US`].
    pub link_rtt_us: u32,
    /// The gateway's estimate of operator clock − robot clock (ns).
    pub link_offset_ns: i64,
    /// The robot's `[control] on-link-silence` policy: 0 = finish the path it has and stop
    /// (the thesis's), otherwise stop after this many ms without the operator.
    pub silence_stop_ms: u32,
    /// Who drives.
    pub drive: Drive,
    /// As [`Feedback::stop_ack`].
    pub stop_ack: u32,
}

/// Why the robot sent a [`Notice`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum NoticeReason {
    /// The command was older than `max-command-age-s` when the robot got to it; detail = its
    /// age in ns. The robot starts a new epoch.
    StaleCommand = 1,
    /// The command carried an epoch older than the robot's; detail = the robot's epoch.
    StaleEpoch = 2,
    /// A command index was skipped; the robot restarted its path. detail = the missing index.
    MissingCommand = 3,
    /// The path was blocked by an obstacle for `blocked-after-s`; the robot dropped it.
    Blocked = 4,
    /// An operator stop was executed; detail = its stop id.
    StopExecuted = 5,
    /// The robot's path buffer was full; the command was dropped.
    PathFull = 6,
    /// The command's index was not above the last one accepted (duplicate or out of order).
    OutOfOrder = 7,
    /// Another operator drives the robot; this operator's commands are refused.
    NotDriver = 8,
    /// The link was silent for `[control] on-link-silence` `stop-after-ms`: the robot stopped.
    /// detail = the silence in ms.
    LinkSilence = 9,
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
            8 => Some(NoticeReason::NotDriver),
            9 => Some(NoticeReason::LinkSilence),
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
    pub epoch: u64,
    /// Reason-specific value (see [`NoticeReason`]).
    pub detail: i64,
}

/// Any version-2 message.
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

/// A transport datagram that passed every check of [`open`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    pub header: TransportHeader,
    pub msg: Message,
}

/// Why a message could not be sealed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// The output buffer is shorter than the datagram.
    #[error("output buffer of {have} bytes is shorter than the {need}-byte datagram")]
    BufferTooSmall { have: usize, need: usize },
    /// The message kind does not travel in this direction.
    #[error("a {kind:?} message cannot be sent {direction:?}")]
    WrongDirection {
        kind: MessageType,
        direction: Direction,
    },
    /// A field the receiver would reject (a non-finite number, an undefined flag bit).
    #[error("{kind:?} has a field out of its domain (non-finite number or undefined flag)")]
    BadValue { kind: MessageType },
    /// The session has no counter left, or is older than `reject-after-s`: hand-shake again.
    #[error("the session is exhausted or expired; a new handshake is needed")]
    SessionExpired,
    /// There is no session to send in (no handshake completed yet).
    #[error("no session with the peer yet")]
    NoSession,
    /// The AEAD refused (cannot happen for datagrams this short).
    #[error("the cipher refused to seal the datagram")]
    Seal,
}

/// The 12-byte ChaCha20-Poly1305 nonce of `counter`: four zero bytes, then the counter (LE).
pub fn nonce(counter: u64) -> [u8; 12] {
    let mut n = [0u8; 12];
    n[4..12].copy_from_slice(&counter.to_le_bytes());
    n
}

/// Seals `msg` into `out` as a transport datagram for the peer's session `receiver` with
/// `counter`, under `key` (this side's sending key); returns the datagram's length.
///
/// `counter` must never repeat for `key`: that is the nonce rule.
/// [`crate::session::Session`] keeps it; call this directly only in tests or with the same
/// discipline.
#[allow(clippy::too_many_arguments)]
pub fn seal(
    msg: &Message,
    key: &ChaCha20Poly1305,
    direction: Direction,
    receiver: u32,
    counter: u64,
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
    let (header, rest) = out.split_at_mut(TRANSPORT_HEADER_LEN);
    let (body, rest) = rest.split_at_mut(body_len);
    let tag_out = &mut rest[..TAG_LEN];

    header[0..2].copy_from_slice(&MAGIC);
    header[2] = VERSION;
    header[3] = DatagramType::Transport.code();
    header[4..8].copy_from_slice(&receiver.to_le_bytes());
    header[8..16].copy_from_slice(&counter.to_le_bytes());
    header[16] = kind.code();
    header[17..24].fill(0);
    header[24..32].copy_from_slice(&stamp_ns.to_le_bytes());

    let mut w = Writer { buf: body, pos: 0 };
    if !encode_body(msg, &mut w) {
        return Err(EncodeError::BadValue { kind });
    }
    assert_eq!(w.pos, body_len, "body codec length for {kind:?}");

    let tag = key
        .encrypt_inout_detached(&Nonce::from(nonce(counter)), header, body.into())
        .map_err(|_| EncodeError::Seal)?;
    tag_out.copy_from_slice(&tag);
    Ok(len)
}

/// The structural checks of a transport datagram that need no key, in order: those of
/// [`datagram_type`], the reserved bytes, the message kind, its direction against `expected`,
/// and the exact length of the kind. Never panics, never allocates.
pub fn peek_transport(bytes: &[u8], expected: Direction) -> Result<TransportHeader, DropReason> {
    if datagram_type(bytes, expected)? != DatagramType::Transport {
        return Err(DropReason::UnknownType);
    }
    let mut r = Reader { buf: bytes, pos: 4 };
    let receiver = r.u32()?;
    let counter = r.u64()?;
    let kind_code = r.u8()?;
    if r.take::<7>()? != [0; 7] {
        return Err(DropReason::BadHeader);
    }
    let stamp_ns = r.i64()?;
    let kind = MessageType::from_code(kind_code).ok_or(DropReason::UnknownType)?;
    if !kind.allowed(expected) {
        return Err(DropReason::WrongDirection);
    }
    if bytes.len() != kind.datagram_len() {
        return Err(DropReason::BadLength);
    }
    Ok(TransportHeader {
        receiver,
        counter,
        kind,
        stamp_ns,
    })
}

/// Verifies and opens one transport datagram received on the side that expects `expected`
/// traffic, under `key` (this side's receiving key of the session the header names).
/// Structural checks first (cheap, no key), then the tag, then field domains. Stateless: the
/// caller applies the replay window to the returned header. Never panics, never allocates
/// (the body is decrypted in a stack buffer).
pub fn open(
    bytes: &[u8],
    key: &ChaCha20Poly1305,
    expected: Direction,
) -> Result<Decoded, DropReason> {
    let header = peek_transport(bytes, expected)?;
    open_peeked(bytes, header, key)
}

/// [`open`] after [`peek_transport`] returned `header` for `bytes`.
pub fn open_peeked(
    bytes: &[u8],
    header: TransportHeader,
    key: &ChaCha20Poly1305,
) -> Result<Decoded, DropReason> {
    let body_len = header.kind.body_len();
    let aad = bytes
        .get(..TRANSPORT_HEADER_LEN)
        .ok_or(DropReason::TooShort)?;
    let ciphertext = bytes
        .get(TRANSPORT_HEADER_LEN..TRANSPORT_HEADER_LEN + body_len)
        .ok_or(DropReason::BadLength)?;
    let tag: [u8; TAG_LEN] = bytes
        .get(TRANSPORT_HEADER_LEN + body_len..)
        .and_then(|t| t.try_into().ok())
        .ok_or(DropReason::BadLength)?;

    let mut plain = [0u8; MAX_BODY_LEN];
    let body = plain.get_mut(..body_len).ok_or(DropReason::BadLength)?;
    body.copy_from_slice(ciphertext);
    key.decrypt_inout_detached(
        &Nonce::from(nonce(header.counter)),
        aad,
        body.into(),
        &Tag::from(tag),
    )
    .map_err(|_| DropReason::AuthFailed)?;

    let mut r = Reader { buf: body, pos: 0 };
    let msg = decode_body(header.kind, &mut r)?;
    Ok(Decoded { header, msg })
}

fn encode_body(msg: &Message, w: &mut Writer<'_>) -> bool {
    match msg {
        Message::Command(c) => {
            w.u32(c.index);
            w.u32(c.after_stop);
            w.u64(c.epoch);
            w.f64(c.v_cm_s);
            w.f64(c.omega_rad_s);
            w.i64(c.issue_ns);
            c.v_cm_s.is_finite() && c.omega_rad_s.is_finite()
        }
        Message::Stop(s) => {
            w.u64(s.epoch);
            w.u32(s.stop_id);
            w.u32(0);
            true
        }
        Message::Feedback(f) => {
            w.u32(f.j);
            w.u32(f.flags);
            w.u64(f.epoch);
            w.f64(f.x_cm);
            w.f64(f.y_cm);
            w.f64(f.theta_rad);
            for r in f.ranges_cm {
                w.f64(r);
            }
            w.i64(f.pose_ns);
            w.u32(f.stop_ack);
            w.u32(0);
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
            w.u32(h.silence_stop_ms);
            w.u32(h.drive as u32);
            w.u32(h.stop_ack);
            w.u32(0);
            true
        }
        Message::Notice(n) => {
            w.u32(n.reason.code());
            w.u32(n.index);
            w.u64(n.epoch);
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

fn zero(x: u32) -> Result<(), DropReason> {
    if x == 0 {
        Ok(())
    } else {
        Err(DropReason::BadValue)
    }
}

fn decode_body(kind: MessageType, r: &mut Reader<'_>) -> Result<Message, DropReason> {
    Ok(match kind {
        MessageType::Command => Message::Command(Command {
            index: r.u32()?,
            after_stop: r.u32()?,
            epoch: r.u64()?,
            v_cm_s: finite(r.f64()?)?,
            omega_rad_s: finite(r.f64()?)?,
            issue_ns: r.i64()?,
        }),
        MessageType::Stop => {
            let s = Stop {
                epoch: r.u64()?,
                stop_id: r.u32()?,
            };
            zero(r.u32()?)?;
            Message::Stop(s)
        }
        MessageType::Feedback => {
            let j = r.u32()?;
            let flags = r.u32()?;
            if flags & !FEEDBACK_FLAGS_KNOWN != 0 {
                return Err(DropReason::BadValue);
            }
            let epoch = r.u64()?;
            let x_cm = finite(r.f64()?)?;
            let y_cm = finite(r.f64()?)?;
            let theta_rad = finite(r.f64()?)?;
            let mut ranges_cm = [0.0; 5];
            for d in &mut ranges_cm {
                *d = finite(r.f64()?)?;
            }
            let pose_ns = r.i64()?;
            let stop_ack = r.u32()?;
            zero(r.u32()?)?;
            Message::Feedback(Feedback {
                j,
                flags,
                epoch,
                x_cm,
                y_cm,
                theta_rad,
                ranges_cm,
                pose_ns,
                stop_ack,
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
            let h = Health {
                topics,
                loop_overruns: r.u32()?,
                loop_lateness_p99_us: r.u32()?,
                service_restarts: r.u32()?,
                services_alive: r.u32()?,
                link_rx_ok: r.u32()?,
                link_rx_dropped: r.u32()?,
                link_rtt_us: r.u32()?,
                link_offset_ns: r.i64()?,
                silence_stop_ms: r.u32()?,
                drive: Drive::from_code(r.u32()?).ok_or(DropReason::BadValue)?,
                stop_ack: r.u32()?,
            };
            zero(r.u32()?)?;
            Message::Health(h)
        }
        MessageType::Notice => Message::Notice(Notice {
            reason: NoticeReason::from_code(r.u32()?).ok_or(DropReason::BadValue)?,
            index: r.u32()?,
            epoch: r.u64()?,
            detail: r.i64()?,
        }),
    })
}

impl Command {
    pub const LEN: usize = 40;
}
impl Stop {
    pub const LEN: usize = 16;
}
impl Feedback {
    pub const LEN: usize = 96;
}
impl Ping {
    pub const LEN: usize = 8;
}
impl Pong {
    pub const LEN: usize = 24;
}
impl Health {
    pub const LEN: usize = 16 * HEALTH_TOPICS + 7 * 4 + 8 + 4 * 4;
}
impl Notice {
    pub const LEN: usize = 24;
}

/// Little-endian writer over a body of exactly the right length (checked by `seal`).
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
    fn u64(&mut self, v: u64) {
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
/// instead of panicking (lengths are checked first, so this is a second line of defence).
pub(crate) struct Reader<'a> {
    pub(crate) buf: &'a [u8],
    pub(crate) pos: usize,
}

impl Reader<'_> {
    pub(crate) fn take<const N: usize>(&mut self) -> Result<[u8; N], DropReason> {
        let end = self.pos.checked_add(N).ok_or(DropReason::BadLength)?;
        let b: [u8; N] = self
            .buf
            .get(self.pos..end)
            .and_then(|s| s.try_into().ok())
            .ok_or(DropReason::BadLength)?;
        self.pos = end;
        Ok(b)
    }
    pub(crate) fn u8(&mut self) -> Result<u8, DropReason> {
        Ok(self.take::<1>()?[0])
    }
    pub(crate) fn u32(&mut self) -> Result<u32, DropReason> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    pub(crate) fn u64(&mut self) -> Result<u64, DropReason> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn i64(&mut self) -> Result<i64, DropReason> {
        Ok(i64::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64, DropReason> {
        Ok(f64::from_le_bytes(self.take()?))
    }
}

/// The cipher of a 32-byte key.
pub fn cipher(key: &[u8; 32]) -> ChaCha20Poly1305 {
    use chacha20poly1305::KeyInit;
    ChaCha20Poly1305::new(&chacha20poly1305::Key::from(*key))
}
