//! The handshake: Noise `IKpsk2` over X25519, ChaCha20-Poly1305 and BLAKE2s (the `snow`
//! crate), framed as WireGuard frames it, with its two MACs and its cookie reply
//! (`docs/wire-protocol.md`, "Handshake").
//!
//! The operator (initiator) knows the robot's static public key; the robot (responder) knows
//! the public keys of the operators it allows. Message 1 carries the operator's ephemeral key,
//! its static key (encrypted) and a payload (its wall clock, against replays of old
//! initiations, and its run id, which tells a rekey from a restarted operator); message 2
//! carries the robot's ephemeral key and a status (accepted, or refused: unknown key). Both
//! sides then split the chaining key into one transport key per direction: new keys every
//! handshake, forward secrecy, and nothing of an earlier session ever verifies again. The
//! optional pre-shared key is mixed in at the end of message 2 (`psk2`); without one it is all
//! zeros, as in WireGuard.
//!
//! Around the Noise messages:
//! * `mac1` = MAC(HASH("mac1----" ‖ receiver's public key), datagram up to mac1): only someone
//!   who knows the receiver's public key can make a datagram the receiver does any work for.
//! * `mac2` = MAC(cookie, datagram up to mac2), where cookie = MAC(secret changed every two
//!   minutes, sender's address and port): proves the sender receives at its address. Checked
//!   only when the robot is under load.
//! * The cookie reply carries that cookie, encrypted with XChaCha20-Poly1305 under
//!   HASH("cookie--" ‖ robot's public key) with the initiation's mac1 as associated data, so
//!   only the sender of that initiation can use it.
//!
//! Everything here is a pure function of its inputs (keys, bytes, random values passed in);
//! it allocates (snow's handshake state), which is fine: handshakes are rare and bounded by the
//! handshake budget.

use crate::keys::{KEY_LEN, PublicKey, SecretKey};
use crate::stats::DropReason;
use crate::wire::{COOKIE_REPLY_LEN, DatagramType, INIT_LEN, MAGIC, RESPONSE_LEN, VERSION};
use blake2::digest::{KeyInit, Mac};
use chacha20poly1305::{AeadInOut, Tag, XChaCha20Poly1305, XNonce};
use snow::{Builder, HandshakeState};
use std::net::SocketAddr;
use thiserror::Error;

/// The Noise protocol name (WireGuard's).
pub const NOISE_PARAMS: &str = "Noise_IKpsk2_25519_ChaChaPoly_BLAKE2s";
/// The Noise prologue: binds the handshake to this protocol and version.
pub const PROLOGUE: &[u8] = b"yonder-link v2";
const LABEL_MAC1: &[u8] = b"mac1----";
const LABEL_COOKIE: &[u8] = b"cookie--";

/// Length of a MAC (bytes).
pub const MAC_LEN: usize = 16;
/// Length of a cookie (bytes).
pub const COOKIE_LEN: usize = 16;
/// How long a cookie secret lives (and how long an operator keeps a cookie): two minutes.
pub const COOKIE_SECRET_LIFETIME_NS: i64 = 120_000_000_000;

/// Plaintext of message 1: timestamp (LE u64) and run id (LE u64).
pub const INIT_PAYLOAD_LEN: usize = 16;
/// Plaintext of message 2: status (LE u32) and four zero bytes.
pub const RESPONSE_PAYLOAD_LEN: usize = 8;
/// Noise message 1: e (32), s (32 + tag), payload (16 + tag).
pub const NOISE1_LEN: usize = 32 + KEY_LEN + 16 + INIT_PAYLOAD_LEN + 16;
/// Noise message 2: e (32), payload (8 + tag).
pub const NOISE2_LEN: usize = 32 + RESPONSE_PAYLOAD_LEN + 16;

// Offsets in the initiation.
const INIT_SENDER: usize = 4;
const INIT_NOISE: usize = 8;
const INIT_MAC1: usize = INIT_NOISE + NOISE1_LEN;
const INIT_MAC2: usize = INIT_MAC1 + MAC_LEN;
// Offsets in the response.
const RESP_SENDER: usize = 4;
const RESP_RECEIVER: usize = 8;
const RESP_NOISE: usize = 12;
const RESP_MAC1: usize = RESP_NOISE + NOISE2_LEN;
const RESP_MAC2: usize = RESP_MAC1 + MAC_LEN;
// Offsets in the cookie reply.
const COOKIE_RECEIVER: usize = 4;
const COOKIE_NONCE: usize = 8;
const COOKIE_SEALED: usize = 32;

const _: () = assert!(INIT_MAC2 + MAC_LEN == INIT_LEN);
const _: () = assert!(RESP_MAC2 + MAC_LEN == RESPONSE_LEN);
const _: () = assert!(COOKIE_SEALED + COOKIE_LEN + 16 == COOKIE_REPLY_LEN);

static ZERO_PSK: [u8; KEY_LEN] = [0; KEY_LEN];

/// A handshake could not be built: a local problem (never caused by received bytes).
#[derive(Debug, Clone, Error)]
#[error("the Noise handshake could not be set up: {0}")]
pub struct HandshakeError(String);

impl From<snow::Error> for HandshakeError {
    fn from(e: snow::Error) -> Self {
        HandshakeError(e.to_string())
    }
}

/// BLAKE2s-256 of the concatenation of `parts`.
fn hash(parts: &[&[u8]]) -> [u8; 32] {
    use blake2::Digest;
    let mut h = blake2::Blake2s256::new();
    for p in parts {
        h.update(p);
    }
    h.finalize().into()
}

/// Keyed BLAKE2s with a 16-byte output (WireGuard's MAC).
fn mac(key: &[u8], data: &[u8]) -> [u8; MAC_LEN] {
    let mut m = <blake2::Blake2sMac<blake2::digest::consts::U16> as KeyInit>::new_from_slice(key)
        .expect("keys of 16 and 32 bytes are valid BLAKE2s keys");
    m.update(data);
    m.finalize().into_bytes().into()
}

/// Equality that takes the same time wherever the first difference is.
fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// The MAC and cookie keys of datagrams sent to the holder of one public key.
#[derive(Clone)]
pub struct MacKeys {
    mac1: [u8; 32],
    cookie: [u8; 32],
}

impl std::fmt::Debug for MacKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MacKeys(..)")
    }
}

impl MacKeys {
    pub fn for_receiver(receiver: &PublicKey) -> MacKeys {
        MacKeys {
            mac1: hash(&[LABEL_MAC1, &receiver.0]),
            cookie: hash(&[LABEL_COOKIE, &receiver.0]),
        }
    }

    /// Whether `datagram`'s mac1 (the `MAC_LEN` bytes at `at`) is right.
    fn check_mac1(&self, datagram: &[u8], at: usize) -> bool {
        let expect = mac(&self.mac1, &datagram[..at]);
        ct_eq(&expect, &datagram[at..at + MAC_LEN])
    }
}

/// The plaintext of message 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InitPayload {
    /// The operator's wall clock (Unix ns) when it started this handshake: each initiation of
    /// one operator must carry a larger one than the last the robot accepted.
    pub timestamp_ns: u64,
    /// Random per operator process: the same across its rekeys, new when it restarts.
    pub run_id: u64,
}

/// The status message 2 carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ResponseStatus {
    /// The robot accepted the operator: the session's keys are valid.
    Accepted = 0,
    /// The operator's static key is not on the robot's allow list.
    UnknownKey = 1,
}

impl ResponseStatus {
    fn from_code(c: u32) -> Option<ResponseStatus> {
        match c {
            0 => Some(ResponseStatus::Accepted),
            1 => Some(ResponseStatus::UnknownKey),
            _ => None,
        }
    }
}

/// The two transport keys of a completed handshake. Zeroed when dropped.
#[derive(Clone, PartialEq, Eq)]
pub struct TransportKeys {
    /// The operator's sending key, the robot's receiving key.
    pub local_to_remote: [u8; 32],
    /// The robot's sending key, the operator's receiving key.
    pub remote_to_local: [u8; 32],
}

impl Drop for TransportKeys {
    fn drop(&mut self) {
        self.local_to_remote.fill(0);
        self.remote_to_local.fill(0);
        std::hint::black_box(&self.local_to_remote);
    }
}

impl std::fmt::Debug for TransportKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TransportKeys(..)")
    }
}

fn builder<'a>(
    me: &'a SecretKey,
    psk: Option<&'a [u8; KEY_LEN]>,
    fixed_ephemeral: Option<&'a [u8; KEY_LEN]>,
) -> Result<Builder<'a>, HandshakeError> {
    let params = NOISE_PARAMS
        .parse()
        .map_err(|e: snow::Error| HandshakeError(e.to_string()))?;
    let mut b = Builder::new(params)
        .local_private_key(me.bytes())?
        .prologue(PROLOGUE)?
        .psk(2, psk.unwrap_or(&ZERO_PSK))?;
    if let Some(e) = fixed_ephemeral {
        b = b.fixed_ephemeral_key_for_testing_only(e);
    }
    Ok(b)
}

fn split(hs: &mut HandshakeState) -> TransportKeys {
    let (a, b) = hs.dangerously_get_raw_split();
    TransportKeys {
        local_to_remote: a,
        remote_to_local: b,
    }
}

fn put_preamble(out: &mut [u8], t: DatagramType) {
    out[0..2].copy_from_slice(&MAGIC);
    out[2] = VERSION;
    out[3] = t.code();
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// The sender index of an initiation, or the receiver index of a response or cookie reply
/// (the initiator's index), without any check. `bytes` must have that datagram's length.
pub fn initiator_index(bytes: &[u8]) -> u32 {
    match DatagramType::from_code(bytes[3]) {
        Some(DatagramType::HandshakeInit) => le_u32(bytes, INIT_SENDER),
        Some(DatagramType::HandshakeResponse) => le_u32(bytes, RESP_RECEIVER),
        _ => le_u32(bytes, COOKIE_RECEIVER),
    }
}

/// The operator's half of one handshake, from its initiation to the robot's answer.
pub struct Initiator {
    hs: HandshakeState,
    local_index: u32,
    /// The initiation's mac1: the cookie reply's associated data.
    mac1: [u8; MAC_LEN],
    own_macs: MacKeys,
    robot_macs: MacKeys,
}

impl std::fmt::Debug for Initiator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Initiator")
            .field("local_index", &self.local_index)
            .finish_non_exhaustive()
    }
}

/// What the robot answered to an initiation.
#[derive(Debug)]
pub struct Response {
    pub status: ResponseStatus,
    /// The robot's index of the session (the receiver index of what the operator sends).
    pub remote_index: u32,
    /// The session's keys (only when accepted).
    pub keys: Option<TransportKeys>,
}

impl Initiator {
    /// Writes an initiation into `out` for the robot `robot`, with the operator's key `me`,
    /// the pre-shared key if any, the `payload`, the operator's index `local_index` for the
    /// session, and `mac2` from `cookie` if the robot handed one out.
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        me: &SecretKey,
        robot: &PublicKey,
        psk: Option<&crate::keys::Psk>,
        payload: InitPayload,
        local_index: u32,
        cookie: Option<&[u8; COOKIE_LEN]>,
        fixed_ephemeral: Option<&[u8; KEY_LEN]>,
        out: &mut [u8; INIT_LEN],
    ) -> Result<Initiator, HandshakeError> {
        let mut hs = builder(me, psk.map(|p| p.bytes()), fixed_ephemeral)?
            .remote_public_key(&robot.0)?
            .build_initiator()?;
        let mut plain = [0u8; INIT_PAYLOAD_LEN];
        plain[0..8].copy_from_slice(&payload.timestamp_ns.to_le_bytes());
        plain[8..16].copy_from_slice(&payload.run_id.to_le_bytes());
        put_preamble(out, DatagramType::HandshakeInit);
        out[INIT_SENDER..INIT_NOISE].copy_from_slice(&local_index.to_le_bytes());
        let n = hs.write_message(&plain, &mut out[INIT_NOISE..INIT_MAC1])?;
        assert_eq!(n, NOISE1_LEN, "Noise message 1 length");
        let robot_macs = MacKeys::for_receiver(robot);
        let mac1 = mac(&robot_macs.mac1, &out[..INIT_MAC1]);
        out[INIT_MAC1..INIT_MAC2].copy_from_slice(&mac1);
        let mac2 = cookie.map_or([0; MAC_LEN], |c| mac(c, &out[..INIT_MAC2]));
        out[INIT_MAC2..].copy_from_slice(&mac2);
        Ok(Initiator {
            hs,
            local_index,
            mac1,
            own_macs: MacKeys::for_receiver(&me.public()),
            robot_macs,
        })
    }

    pub fn local_index(&self) -> u32 {
        self.local_index
    }

    /// Reads the robot's response (a datagram of [`RESPONSE_LEN`] bytes addressed to this
    /// initiation's index). On an error the initiation stays usable for another response.
    pub fn read_response(&mut self, bytes: &[u8]) -> Result<Response, DropReason> {
        if bytes.len() != RESPONSE_LEN {
            return Err(DropReason::BadLength);
        }
        if le_u32(bytes, RESP_RECEIVER) != self.local_index {
            return Err(DropReason::UnknownSession);
        }
        if !self.own_macs.check_mac1(bytes, RESP_MAC1) {
            return Err(DropReason::BadMac1);
        }
        let mut plain = [0u8; RESPONSE_PAYLOAD_LEN];
        let n = self
            .hs
            .read_message(&bytes[RESP_NOISE..RESP_MAC1], &mut plain)
            .map_err(|_| DropReason::HandshakeFailed)?;
        if n != RESPONSE_PAYLOAD_LEN || plain[4..8] != [0; 4] {
            return Err(DropReason::BadValue);
        }
        let status = ResponseStatus::from_code(le_u32(&plain, 0)).ok_or(DropReason::BadValue)?;
        let keys = (status == ResponseStatus::Accepted).then(|| split(&mut self.hs));
        Ok(Response {
            status,
            remote_index: le_u32(bytes, RESP_SENDER),
            keys,
        })
    }

    /// Reads a cookie reply to this initiation: the cookie for the next one's mac2.
    pub fn read_cookie(&self, bytes: &[u8]) -> Result<[u8; COOKIE_LEN], DropReason> {
        if bytes.len() != COOKIE_REPLY_LEN {
            return Err(DropReason::BadLength);
        }
        if le_u32(bytes, COOKIE_RECEIVER) != self.local_index {
            return Err(DropReason::UnknownSession);
        }
        open_cookie(&self.robot_macs.cookie, &self.mac1, bytes)
    }
}

fn open_cookie(
    key: &[u8; 32],
    aad: &[u8; MAC_LEN],
    bytes: &[u8],
) -> Result<[u8; COOKIE_LEN], DropReason> {
    let cipher = XChaCha20Poly1305::new(&chacha20poly1305::Key::from(*key));
    let nonce: [u8; 24] = bytes[COOKIE_NONCE..COOKIE_SEALED]
        .try_into()
        .map_err(|_| DropReason::BadLength)?;
    let mut cookie: [u8; COOKIE_LEN] = bytes[COOKIE_SEALED..COOKIE_SEALED + COOKIE_LEN]
        .try_into()
        .map_err(|_| DropReason::BadLength)?;
    let tag: [u8; 16] = bytes[COOKIE_SEALED + COOKIE_LEN..]
        .try_into()
        .map_err(|_| DropReason::BadLength)?;
    cipher
        .decrypt_inout_detached(
            &XNonce::from(nonce),
            aad,
            (&mut cookie[..]).into(),
            &Tag::from(tag),
        )
        .map_err(|_| DropReason::AuthFailed)?;
    Ok(cookie)
}

/// An initiation the robot has decrypted: who sent it, and the state to answer it with.
pub struct ReadInit {
    hs: HandshakeState,
    /// The operator's static public key.
    pub remote_static: PublicKey,
    pub payload: InitPayload,
    /// The operator's index of the session (the receiver index of what the robot sends).
    pub remote_index: u32,
}

impl std::fmt::Debug for ReadInit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReadInit")
            .field("remote_static", &self.remote_static)
            .field("payload", &self.payload)
            .field("remote_index", &self.remote_index)
            .finish_non_exhaustive()
    }
}

/// The robot's side of handshakes: its static key, the MAC keys of datagrams sent to it, and
/// the cookie secret.
pub struct Responder {
    secret: SecretKey,
    public: PublicKey,
    psk: Option<crate::keys::Psk>,
    macs: MacKeys,
    cookie_secret: [u8; 32],
    cookie_secret_born_ns: Option<i64>,
}

impl std::fmt::Debug for Responder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Responder")
            .field("public", &self.public)
            .field("psk", &self.psk.is_some())
            .finish_non_exhaustive()
    }
}

/// A sender address as cookie input: the IPv6 (or IPv4-mapped) address and the port.
fn address_bytes(a: SocketAddr) -> [u8; 18] {
    let ip = match a.ip() {
        std::net::IpAddr::V4(v4) => v4.to_ipv6_mapped(),
        std::net::IpAddr::V6(v6) => v6,
    };
    let mut b = [0u8; 18];
    b[..16].copy_from_slice(&ip.octets());
    b[16..].copy_from_slice(&a.port().to_be_bytes());
    b
}

impl Responder {
    pub fn new(secret: SecretKey, psk: Option<crate::keys::Psk>) -> Responder {
        let public = secret.public();
        Responder {
            macs: MacKeys::for_receiver(&public),
            secret,
            public,
            psk,
            cookie_secret: [0; 32],
            cookie_secret_born_ns: None,
        }
    }

    pub fn public(&self) -> &PublicKey {
        &self.public
    }

    /// Whether the initiation's mac1 is right (it was made for this robot's key). `init`
    /// must be [`INIT_LEN`] bytes.
    pub fn check_mac1(&self, init: &[u8]) -> bool {
        init.len() == INIT_LEN && self.macs.check_mac1(init, INIT_MAC1)
    }

    /// Whether the cookie secret is due for renewal at `now_ns` ([`Self::set_cookie_secret`]).
    pub fn cookie_secret_due(&self, now_ns: i64) -> bool {
        self.cookie_secret_born_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= COOKIE_SECRET_LIFETIME_NS || now_ns < t)
    }

    /// A new cookie secret (random bytes from the caller) from `now_ns` on: cookies handed
    /// out before no longer verify.
    pub fn set_cookie_secret(&mut self, secret: [u8; 32], now_ns: i64) {
        self.cookie_secret = secret;
        self.cookie_secret_born_ns = Some(now_ns);
    }

    fn cookie_for(&self, from: SocketAddr) -> [u8; COOKIE_LEN] {
        mac(&self.cookie_secret, &address_bytes(from))
    }

    /// Whether the initiation's mac2 proves that its sender received a cookie at `from`
    /// within the cookie secret's lifetime. `init` must be [`INIT_LEN`] bytes.
    pub fn check_mac2(&self, init: &[u8], from: SocketAddr) -> bool {
        if init.len() != INIT_LEN || self.cookie_secret_born_ns.is_none() {
            return false;
        }
        let expect = mac(&self.cookie_for(from), &init[..INIT_MAC2]);
        ct_eq(&expect, &init[INIT_MAC2..])
    }

    /// Writes the cookie reply to the initiation `init` from `from` into `out`, sealed with
    /// the caller's random `nonce`.
    pub fn cookie_reply(
        &self,
        init: &[u8],
        from: SocketAddr,
        nonce: [u8; 24],
        out: &mut [u8; COOKIE_REPLY_LEN],
    ) {
        put_preamble(out, DatagramType::CookieReply);
        out[COOKIE_RECEIVER..COOKIE_NONCE].copy_from_slice(&init[INIT_SENDER..INIT_NOISE]);
        out[COOKIE_NONCE..COOKIE_SEALED].copy_from_slice(&nonce);
        let mut cookie = self.cookie_for(from);
        let cipher = XChaCha20Poly1305::new(&chacha20poly1305::Key::from(self.macs.cookie));
        let tag = cipher
            .encrypt_inout_detached(
                &XNonce::from(nonce),
                &init[INIT_MAC1..INIT_MAC2],
                (&mut cookie[..]).into(),
            )
            .expect("16 bytes always seal");
        out[COOKIE_SEALED..COOKIE_SEALED + COOKIE_LEN].copy_from_slice(&cookie);
        out[COOKIE_SEALED + COOKIE_LEN..].copy_from_slice(&tag);
    }

    /// Decrypts an initiation whose mac1 checked: the operator's static key (to look up in the
    /// allow list) and its payload. Costs two X25519 operations (es, ss).
    pub fn read_init(&self, init: &[u8]) -> Result<ReadInit, DropReason> {
        if init.len() != INIT_LEN {
            return Err(DropReason::BadLength);
        }
        self.read_init_with(init, None)
    }

    fn read_init_with(
        &self,
        init: &[u8],
        fixed_ephemeral: Option<&[u8; KEY_LEN]>,
    ) -> Result<ReadInit, DropReason> {
        let mut hs = builder(
            &self.secret,
            self.psk.as_ref().map(|p| p.bytes()),
            fixed_ephemeral,
        )
        .and_then(|b| Ok(b.build_responder()?))
        .map_err(|_| DropReason::HandshakeFailed)?;
        let mut plain = [0u8; INIT_PAYLOAD_LEN];
        let n = hs
            .read_message(&init[INIT_NOISE..INIT_MAC1], &mut plain)
            .map_err(|_| DropReason::HandshakeFailed)?;
        if n != INIT_PAYLOAD_LEN {
            return Err(DropReason::BadValue);
        }
        let remote: [u8; KEY_LEN] = hs
            .get_remote_static()
            .and_then(|s| s.try_into().ok())
            .ok_or(DropReason::HandshakeFailed)?;
        Ok(ReadInit {
            hs,
            remote_static: PublicKey(remote),
            payload: InitPayload {
                timestamp_ns: u64::from_le_bytes(plain[0..8].try_into().unwrap_or_default()),
                run_id: u64::from_le_bytes(plain[8..16].try_into().unwrap_or_default()),
            },
            remote_index: le_u32(init, INIT_SENDER),
        })
    }

    /// Answers `read` with `status` and the robot's index `local_index` for the session:
    /// writes message 2 into `out` and returns the session's keys when accepted. Costs two
    /// X25519 operations (ee, se) and the ephemeral key.
    pub fn respond(
        &self,
        read: ReadInit,
        status: ResponseStatus,
        local_index: u32,
        out: &mut [u8; RESPONSE_LEN],
    ) -> Result<Option<TransportKeys>, HandshakeError> {
        let mut hs = read.hs;
        put_preamble(out, DatagramType::HandshakeResponse);
        out[RESP_SENDER..RESP_RECEIVER].copy_from_slice(&local_index.to_le_bytes());
        out[RESP_RECEIVER..RESP_NOISE].copy_from_slice(&read.remote_index.to_le_bytes());
        let mut plain = [0u8; RESPONSE_PAYLOAD_LEN];
        plain[0..4].copy_from_slice(&(status as u32).to_le_bytes());
        let n = hs.write_message(&plain, &mut out[RESP_NOISE..RESP_MAC1])?;
        assert_eq!(n, NOISE2_LEN, "Noise message 2 length");
        let op_macs = MacKeys::for_receiver(&read.remote_static);
        let mac1 = mac(&op_macs.mac1, &out[..RESP_MAC1]);
        out[RESP_MAC1..RESP_MAC2].copy_from_slice(&mac1);
        out[RESP_MAC2..].fill(0);
        Ok((status == ResponseStatus::Accepted).then(|| split(&mut hs)))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::keys::{Psk, from_hex, to_hex};

    pub(crate) fn key(b: u8) -> SecretKey {
        let mut k = [0u8; 32];
        for (i, x) in k.iter_mut().enumerate() {
            *x = b.wrapping_add(i as u8);
        }
        SecretKey::from_bytes(k)
    }

    fn op_addr() -> SocketAddr {
        "127.0.0.1:40000".parse().unwrap()
    }

    fn handshake(
        psk_op: Option<Psk>,
        psk_robot: Option<Psk>,
    ) -> (Result<Response, DropReason>, Option<TransportKeys>) {
        let (op, robot) = (key(1), key(100));
        let responder = Responder::new(robot.clone(), psk_robot);
        let mut init = [0u8; INIT_LEN];
        let payload = InitPayload {
            timestamp_ns: 5,
            run_id: 9,
        };
        let mut i = Initiator::start(
            &op,
            &robot.public(),
            psk_op.as_ref(),
            payload,
            77,
            None,
            None,
            &mut init,
        )
        .unwrap();
        assert!(responder.check_mac1(&init));
        let read = responder.read_init(&init).unwrap();
        assert_eq!(read.remote_static, op.public());
        assert_eq!(read.payload, payload);
        assert_eq!(read.remote_index, 77);
        let mut resp = [0u8; RESPONSE_LEN];
        let keys = responder
            .respond(read, ResponseStatus::Accepted, 4242, &mut resp)
            .unwrap();
        (i.read_response(&resp), keys)
    }

    #[test]
    fn both_sides_derive_the_same_keys_one_per_direction() {
        let (r, robot_keys) = handshake(None, None);
        let r = r.unwrap();
        assert_eq!(r.status, ResponseStatus::Accepted);
        assert_eq!(r.remote_index, 4242);
        let (op, robot) = (r.keys.unwrap(), robot_keys.unwrap());
        assert_eq!(op, robot);
        assert_ne!(op.local_to_remote, op.remote_to_local);
        // A second handshake between the same parties: all-new keys.
        let (r2, _) = handshake(None, None);
        let op2 = r2.unwrap().keys.unwrap();
        assert_ne!(op2.local_to_remote, op.local_to_remote);
        assert_ne!(op2.remote_to_local, op.remote_to_local);
    }

    #[test]
    fn pre_shared_key_must_match() {
        let p = || Some(Psk::from_bytes([3; 32]));
        assert!(handshake(p(), p()).0.is_ok());
        assert_eq!(
            handshake(None, p()).0.unwrap_err(),
            DropReason::HandshakeFailed
        );
        assert_eq!(
            handshake(p(), None).0.unwrap_err(),
            DropReason::HandshakeFailed
        );
    }

    #[test]
    fn initiation_for_another_robot_key_fails_mac1_and_decryption() {
        let (op, robot, other) = (key(1), key(100), key(200));
        let mut init = [0u8; INIT_LEN];
        let p = InitPayload {
            timestamp_ns: 1,
            run_id: 1,
        };
        Initiator::start(&op, &other.public(), None, p, 1, None, None, &mut init).unwrap();
        let r = Responder::new(robot, None);
        assert!(!r.check_mac1(&init));
        assert_eq!(r.read_init(&init).unwrap_err(), DropReason::HandshakeFailed);
    }

    #[test]
    fn any_flipped_bit_of_an_initiation_is_caught() {
        let (op, robot) = (key(1), key(100));
        let r = Responder::new(robot.clone(), None);
        let mut init = [0u8; INIT_LEN];
        let p = InitPayload {
            timestamp_ns: 1,
            run_id: 1,
        };
        Initiator::start(&op, &robot.public(), None, p, 1, None, None, &mut init).unwrap();
        for bit in 32..INIT_MAC2 * 8 {
            let mut b = init;
            b[bit / 8] ^= 1 << (bit % 8);
            assert!(!r.check_mac1(&b), "bit {bit}");
        }
        // Past mac1 a forger can recompute it (the robot's key is public): decryption fails.
        for bit in INIT_NOISE * 8..INIT_MAC1 * 8 {
            let mut b = init;
            b[bit / 8] ^= 1 << (bit % 8);
            let m = mac(&r.macs.mac1, &b[..INIT_MAC1]);
            b[INIT_MAC1..INIT_MAC2].copy_from_slice(&m);
            assert!(r.check_mac1(&b));
            assert!(r.read_init(&b).is_err(), "bit {bit}");
        }
    }

    #[test]
    fn refusal_is_authentic_and_carries_no_keys() {
        let (op, robot) = (key(1), key(100));
        let r = Responder::new(robot.clone(), None);
        let mut init = [0u8; INIT_LEN];
        let p = InitPayload {
            timestamp_ns: 1,
            run_id: 1,
        };
        let mut i =
            Initiator::start(&op, &robot.public(), None, p, 8, None, None, &mut init).unwrap();
        let read = r.read_init(&init).unwrap();
        let mut resp = [0u8; RESPONSE_LEN];
        assert!(
            r.respond(read, ResponseStatus::UnknownKey, 3, &mut resp)
                .unwrap()
                .is_none()
        );
        let mut forged = resp;
        forged[RESP_NOISE + 40] ^= 1;
        let m = mac(
            &MacKeys::for_receiver(&op.public()).mac1,
            &forged[..RESP_MAC1],
        );
        forged[RESP_MAC1..RESP_MAC2].copy_from_slice(&m);
        assert_eq!(
            i.read_response(&forged).unwrap_err(),
            DropReason::HandshakeFailed
        );
        let got = i.read_response(&resp).unwrap();
        assert_eq!(got.status, ResponseStatus::UnknownKey);
        assert!(got.keys.is_none());
    }

    #[test]
    fn cookie_proves_the_address_and_only_the_initiator_can_read_it() {
        let (op, robot) = (key(1), key(100));
        let mut r = Responder::new(robot.clone(), None);
        r.set_cookie_secret([5; 32], 0);
        let p = InitPayload {
            timestamp_ns: 1,
            run_id: 1,
        };
        let mut init = [0u8; INIT_LEN];
        let i = Initiator::start(&op, &robot.public(), None, p, 8, None, None, &mut init).unwrap();
        assert!(!r.check_mac2(&init, op_addr()), "no cookie yet");
        let mut reply = [0u8; COOKIE_REPLY_LEN];
        r.cookie_reply(&init, op_addr(), [9; 24], &mut reply);
        let cookie = i.read_cookie(&reply).unwrap();
        // Another initiation's cookie reply (another mac1) does not open for this one.
        let mut other_init = [0u8; INIT_LEN];
        let other = Initiator::start(
            &op,
            &robot.public(),
            None,
            p,
            8,
            None,
            None,
            &mut other_init,
        )
        .unwrap();
        assert_eq!(other.read_cookie(&reply), Err(DropReason::AuthFailed));
        // The next initiation with the cookie's mac2 passes from that address only.
        let mut again = [0u8; INIT_LEN];
        Initiator::start(
            &op,
            &robot.public(),
            None,
            p,
            9,
            Some(&cookie),
            None,
            &mut again,
        )
        .unwrap();
        assert!(r.check_mac1(&again));
        assert!(r.check_mac2(&again, op_addr()));
        assert!(!r.check_mac2(&again, "127.0.0.1:40001".parse().unwrap()));
        // A new secret voids it.
        assert!(!r.cookie_secret_due(COOKIE_SECRET_LIFETIME_NS - 1));
        assert!(r.cookie_secret_due(COOKIE_SECRET_LIFETIME_NS));
        r.set_cookie_secret([6; 32], COOKIE_SECRET_LIFETIME_NS);
        assert!(!r.check_mac2(&again, op_addr()));
    }

    /// Golden handshake: fixed static and ephemeral keys on both sides give exactly these
    /// bytes and keys (checked independently by `docs/wire-protocol-check.py`, which
    /// implements Noise IKpsk2 from the specification with Python's hashlib and its own
    /// X25519 and ChaCha20-Poly1305). A change here is a wire-format change: bump VERSION.
    pub(crate) fn golden_handshake() -> ([u8; INIT_LEN], [u8; RESPONSE_LEN], TransportKeys) {
        let (op, robot) = (key(0x10), key(0x40));
        let (e_op, e_robot) = (key(0x70).bytes().to_owned(), key(0xa0).bytes().to_owned());
        let psk = Psk::from_bytes(*key(0xd0).bytes());
        let payload = InitPayload {
            timestamp_ns: 1_780_000_000_123_456_789,
            run_id: 0x0123_4567_89ab_cdef,
        };
        let mut init = [0u8; INIT_LEN];
        let mut i = Initiator::start(
            &op,
            &robot.public(),
            Some(&psk),
            payload,
            0x1122_3344,
            None,
            Some(&e_op),
            &mut init,
        )
        .unwrap();
        let r = Responder::new(robot, Some(psk));
        assert!(r.check_mac1(&init));
        let read = r.read_init_with(&init, Some(&e_robot)).unwrap();
        let mut resp = [0u8; RESPONSE_LEN];
        let keys = r
            .respond(read, ResponseStatus::Accepted, 0x5566_7788, &mut resp)
            .unwrap()
            .unwrap();
        let got = i.read_response(&resp).unwrap();
        assert_eq!(got.keys.as_ref(), Some(&keys));
        (init, resp, keys)
    }

    pub(crate) const GOLDEN_INIT: &str = include_str!("../testdata/golden-init.hex");
    pub(crate) const GOLDEN_RESPONSE: &str = include_str!("../testdata/golden-response.hex");
    pub(crate) const GOLDEN_KEYS: &str = include_str!("../testdata/golden-keys.hex");

    #[test]
    fn golden_handshake_pins_the_format() {
        let (init, resp, keys) = golden_handshake();
        let keys_hex = format!(
            "{}\n{}\n",
            to_hex(&keys.local_to_remote),
            to_hex(&keys.remote_to_local)
        );
        if std::env::var_os("YONDER_WRITE_GOLDEN").is_some() {
            let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/testdata");
            std::fs::write(format!("{dir}/golden-init.hex"), to_hex(&init) + "\n").unwrap();
            std::fs::write(format!("{dir}/golden-response.hex"), to_hex(&resp) + "\n").unwrap();
            std::fs::write(format!("{dir}/golden-keys.hex"), &keys_hex).unwrap();
            return;
        }
        assert_eq!(to_hex(&init), GOLDEN_INIT.trim());
        assert_eq!(to_hex(&resp), GOLDEN_RESPONSE.trim());
        assert_eq!(keys_hex, GOLDEN_KEYS);
        assert_eq!(from_hex(GOLDEN_INIT.trim()).unwrap().len(), INIT_LEN);
    }

    /// The seeds of the `handshake` fuzz target: the golden initiation (the fuzz operator's,
    /// for the fuzz robot: it must be answered), its response, a cookie reply, and broken
    /// initiations.
    #[test]
    fn the_handshake_corpus_seeds_are_the_golden_datagrams() {
        let (init, resp, _) = golden_handshake();
        let mut r = Responder::new(key(0x40), None);
        r.set_cookie_secret([5; 32], 0);
        let mut cookie = [0u8; COOKIE_REPLY_LEN];
        r.cookie_reply(&init, op_addr(), [9; 24], &mut cookie);
        let mut bad_mac1 = init;
        bad_mac1[INIT_MAC1] ^= 1;
        let seeds: [(&str, &[u8]); 5] = [
            ("golden-init", &init),
            ("response", &resp),
            ("cookie-reply", &cookie),
            ("bad-mac1-init", &bad_mac1),
            ("truncated-init", &init[..INIT_LEN - 1]),
        ];
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../fuzz/corpus/handshake");
        for (name, bytes) in seeds {
            let path = format!("{dir}/{name}");
            if std::env::var_os("YONDER_WRITE_GOLDEN").is_some() {
                std::fs::create_dir_all(dir).unwrap();
                std::fs::write(&path, bytes).unwrap();
            } else {
                assert_eq!(std::fs::read(&path).unwrap(), bytes, "{path}");
            }
        }
        assert!(
            crate::fuzz::handshake(&init),
            "the golden initiation is answered"
        );
    }
}
