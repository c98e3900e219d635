//! The frame layer shared by every serial protocol of the robot PC (RF link to the robot,
//! vision PC): COBS-encoded frames between 0x00 delimiters, each carrying a type byte, a 16-bit
//! sequence number, a payload and a CRC-16/GENIBUS. `docs/serial-protocols.md` gives the
//! byte layout.
//!
//! Pure code: no I/O, no clock, no threads, no allocation. The streaming [`FrameDecoder`] owns
//! one fixed buffer of [`MAX_BODY_LEN`] bytes and never panics on any input: every malformed
//! frame is a counted [`FrameError`], and the decoder is back in sync at the next delimiter.

use crc::{CRC_16_GENIBUS, Crc};
use serde::Serialize;
use std::marker::PhantomData;

/// Protocol version, the high nibble of every type byte. A peer speaking another version sends
/// type bytes this side does not know, so its frames are counted as `unknown_type`.
pub const PROTOCOL_VERSION: u8 = 1;
/// Frame delimiter. COBS guarantees it never occurs inside a frame.
pub const DELIMITER: u8 = 0x00;
/// Type byte plus big-endian sequence number.
pub const HEADER_LEN: usize = 3;
/// Big-endian CRC-16 at the end of the decoded frame.
pub const CRC_LEN: usize = 2;
/// Bound on any message's payload; the decoder's buffer is sized from it.
pub const MAX_PAYLOAD_LEN: usize = 32;
/// Shortest decoded frame: header and CRC, empty payload.
pub const MIN_FRAME_LEN: usize = HEADER_LEN + CRC_LEN;
/// Longest decoded frame (type + seq + payload + CRC).
pub const MAX_FRAME_LEN: usize = HEADER_LEN + MAX_PAYLOAD_LEN + CRC_LEN;
/// Longest COBS body (the bytes between two delimiters) of a valid frame.
pub const MAX_BODY_LEN: usize = cobs::max_encoding_length(MAX_FRAME_LEN);
/// Longest encoded frame on the wire, both delimiters included: the size of an `out` buffer that
/// fits any message.
pub const MAX_ENCODED_LEN: usize = MAX_BODY_LEN + 2;
/// A forward sequence jump at least this large is read as the sender restarting (or the far
/// side of a reordering), not as that many lost frames.
pub const SEQ_RESET_THRESHOLD: u16 = 0x8000;

// COBS adds exactly one byte to any frame shorter than 254 bytes, which makes every encoded
// length a constant of its message type (the link budget relies on it).
const _: () = assert!(MAX_FRAME_LEN < 254);
const _: () = assert!(MAX_BODY_LEN == MAX_FRAME_LEN + 1);

/// CRC-16/GENIBUS (aliases CRC-16/EPC, /DARC, /I-CODE): poly 0x1021, init 0xFFFF, no
/// reflection, xorout 0xFFFF, check value 0xD64E. That is CRC-16/CCITT-FALSE with the result
/// inverted, one `CPL` per byte more on an 8051. The inversion matters with COBS: a trailing
/// delimiter hit by a single bit flip (0x00 → 0x01) decodes as one appended 0x00 byte, and
/// without a final XOR that longer frame carries a valid CRC for every message (see
/// `crc_without_xorout_accepts_appended_zero`). With xorout 0xFFFF it never does.
pub const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_GENIBUS);

/// The type byte of message `kind` (0..=15) in this protocol version.
pub const fn type_byte(kind: u8) -> u8 {
    (PROTOCOL_VERSION << 4) | (kind & 0x0F)
}

/// Wire length of a frame with a `payload_len`-byte payload, both delimiters included.
pub const fn encoded_len(payload_len: usize) -> usize {
    // leading delimiter + COBS overhead byte + frame + trailing delimiter
    1 + 1 + HEADER_LEN + payload_len + CRC_LEN + 1
}

/// Why a frame was rejected. `Copy`, so the decoder can hand it out inside a control loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The bytes between two delimiters are not a valid COBS encoding.
    #[error("invalid COBS encoding")]
    Cobs,
    /// The decoded frame cannot even hold the header and the CRC.
    #[error("frame of {len} bytes is shorter than header and CRC ({MIN_FRAME_LEN} bytes)")]
    TooShort { len: usize },
    /// More than [`MAX_BODY_LEN`] bytes arrived without a delimiter; the rest is discarded up to
    /// the next delimiter.
    #[error("more than {MAX_BODY_LEN} bytes without a delimiter")]
    Oversize,
    /// The CRC in the frame does not match the frame's contents.
    #[error("CRC mismatch: frame carries {received:#06x}, contents give {computed:#06x}")]
    Crc { received: u16, computed: u16 },
    /// CRC-valid, but the type byte (version and kind) is not one this protocol knows.
    #[error("unknown type byte {type_byte:#04x}")]
    UnknownType { type_byte: u8 },
    /// CRC-valid and a known type, but the payload length is wrong for that type.
    #[error("type {type_byte:#04x}: payload of {len} bytes, expected {expected}")]
    BadLength {
        type_byte: u8,
        len: usize,
        expected: usize,
    },
    /// CRC-valid, right length, but a field holds a value the protocol forbids.
    #[error("type {type_byte:#04x}: field `{field}` out of range")]
    BadValue { type_byte: u8, field: &'static str },
}

/// A message that was received intact, with the sender's sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decoded<M> {
    pub seq: u16,
    pub msg: M,
}

/// One protocol's set of messages: how a message becomes a payload and back. The frame around
/// it (header, CRC, COBS, delimiters) is the same for every protocol.
pub trait WireMessage: Sized {
    /// The type byte ([`type_byte`]) this message is sent with.
    fn type_byte(&self) -> u8;

    /// Writes the payload (big-endian fields) into `out` and returns its length, at most
    /// [`MAX_PAYLOAD_LEN`].
    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD_LEN]) -> usize;

    /// Parses the payload of a CRC-checked frame.
    fn parse(type_byte: u8, payload: &[u8]) -> Result<Self, FrameError>;

    /// Encodes the whole frame, delimiters included, into `out` and returns the number of bytes
    /// written ([`WireMessage::encoded_len`]). `out` must hold at least that many bytes
    /// ([`MAX_ENCODED_LEN`] always does); a shorter buffer is a caller bug and panics.
    fn encode(&self, seq: u16, out: &mut [u8]) -> usize {
        let mut payload = [0u8; MAX_PAYLOAD_LEN];
        let n = self.write_payload(&mut payload);
        encode_frame(self.type_byte(), seq, &payload[..n], out)
    }

    /// Wire length of this message's frame, both delimiters included.
    fn encoded_len(&self) -> usize {
        let mut payload = [0u8; MAX_PAYLOAD_LEN];
        encoded_len(self.write_payload(&mut payload))
    }

    /// Decodes exactly one encoded frame, with or without its delimiters.
    fn decode(encoded: &[u8]) -> Result<Decoded<Self>, FrameError> {
        let start = encoded
            .iter()
            .position(|&b| b != DELIMITER)
            .unwrap_or(encoded.len());
        let end = encoded
            .iter()
            .rposition(|&b| b != DELIMITER)
            .map_or(start, |i| i + 1);
        let body = &encoded[start..end];
        if body.contains(&DELIMITER) {
            return Err(FrameError::Cobs);
        }
        if body.len() > MAX_BODY_LEN {
            return Err(FrameError::Oversize);
        }
        let mut buf = [0u8; MAX_BODY_LEN];
        buf[..body.len()].copy_from_slice(body);
        let (type_byte, seq, payload) = check_body(&mut buf[..body.len()])?;
        Ok(Decoded {
            seq,
            msg: Self::parse(type_byte, payload)?,
        })
    }
}

/// Encodes one frame `00 COBS(type, seq, payload, crc) 00` into `out` and returns its length.
/// Panics (a caller bug) if the payload exceeds [`MAX_PAYLOAD_LEN`] or `out` is shorter than
/// [`encoded_len`]`(payload.len())`.
pub fn encode_frame(type_byte: u8, seq: u16, payload: &[u8], out: &mut [u8]) -> usize {
    assert!(
        payload.len() <= MAX_PAYLOAD_LEN,
        "payload of {} bytes exceeds MAX_PAYLOAD_LEN",
        payload.len()
    );
    let total = encoded_len(payload.len());
    assert!(
        out.len() >= total,
        "output buffer of {} bytes, frame needs {total}",
        out.len()
    );
    let frame_len = HEADER_LEN + payload.len() + CRC_LEN;
    let mut raw = [0u8; MAX_FRAME_LEN];
    raw[0] = type_byte;
    raw[1..3].copy_from_slice(&seq.to_be_bytes());
    raw[HEADER_LEN..HEADER_LEN + payload.len()].copy_from_slice(payload);
    let crc = CRC16.checksum(&raw[..HEADER_LEN + payload.len()]);
    raw[frame_len - CRC_LEN..frame_len].copy_from_slice(&crc.to_be_bytes());

    out[0] = DELIMITER;
    let Ok(body_len) = cobs::try_encode(&raw[..frame_len], &mut out[1..total - 1]) else {
        panic!("COBS body of a {frame_len}-byte frame exceeds its bound");
    };
    assert_eq!(
        body_len,
        frame_len + 1,
        "COBS overhead is one byte below 254"
    );
    out[total - 1] = DELIMITER;
    total
}

/// COBS-decodes one body in place and checks its length and CRC. Returns the type byte, the
/// sequence number and the payload.
fn check_body(body: &mut [u8]) -> Result<(u8, u16, &[u8]), FrameError> {
    let Ok(report) = cobs::decode_in_place_report(body) else {
        return Err(FrameError::Cobs);
    };
    let len = report.frame_size();
    if len < MIN_FRAME_LEN {
        return Err(FrameError::TooShort { len });
    }
    let raw = &body[..len];
    let (covered, crc) = raw.split_at(len - CRC_LEN);
    let received = u16::from_be_bytes([crc[0], crc[1]]);
    let computed = CRC16.checksum(covered);
    if received != computed {
        return Err(FrameError::Crc { received, computed });
    }
    let seq = u16::from_be_bytes([covered[1], covered[2]]);
    Ok((covered[0], seq, &covered[HEADER_LEN..]))
}

/// Counters of one decoder: what arrived and why anything was rejected. A service publishes
/// them as they are.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FrameStats {
    /// Every byte pushed in, delimiters and garbage included.
    pub bytes: u64,
    /// Frames accepted and parsed.
    pub frames_ok: u64,
    /// Bodies that are not valid COBS.
    pub cobs_errors: u64,
    /// Frames shorter than header + CRC.
    pub too_short: u64,
    /// Runs longer than [`MAX_BODY_LEN`] without a delimiter.
    pub oversize: u64,
    /// CRC mismatches.
    pub crc_errors: u64,
    /// CRC-valid frames with a type byte this protocol does not know.
    pub unknown_type: u64,
    /// CRC-valid frames with a payload length wrong for their type.
    pub bad_length: u64,
    /// CRC-valid frames with a field out of range.
    pub bad_value: u64,
    /// Discontinuities in the sender's sequence (counted on CRC-valid frames).
    pub seq_gaps: u64,
    /// Frames missing according to the sequence numbers (forward jumps below
    /// [`SEQ_RESET_THRESHOLD`]).
    pub seq_lost: u64,
    /// Jumps of [`SEQ_RESET_THRESHOLD`] or more: the sender restarted its sequence.
    pub seq_resets: u64,
}

impl FrameStats {
    /// Every rejected frame, whatever the reason.
    pub fn errors(&self) -> u64 {
        self.cobs_errors
            + self.too_short
            + self.oversize
            + self.crc_errors
            + self.unknown_type
            + self.bad_length
            + self.bad_value
    }
}

/// Streaming decoder for one receiving port: takes byte chunks of any size and split, yields
/// every intact frame in order, counts every rejected one by reason, and resynchronises at the
/// next delimiter after garbage. It allocates nothing: one fixed [`MAX_BODY_LEN`]-byte buffer.
#[derive(Debug)]
pub struct FrameDecoder<M> {
    buf: [u8; MAX_BODY_LEN],
    len: usize,
    /// Set after an oversize run: drop bytes until the next delimiter.
    discarding: bool,
    last_seq: Option<u16>,
    stats: FrameStats,
    _msg: PhantomData<fn() -> M>,
}

impl<M: WireMessage> Default for FrameDecoder<M> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M: WireMessage> FrameDecoder<M> {
    pub fn new() -> Self {
        Self {
            buf: [0; MAX_BODY_LEN],
            len: 0,
            discarding: false,
            last_seq: None,
            stats: FrameStats::default(),
            _msg: PhantomData,
        }
    }

    pub fn stats(&self) -> &FrameStats {
        &self.stats
    }

    /// Forgets a partly received frame, e.g. after the port was reopened, so that its bytes do
    /// not merge with the next connection's. The sequence history is kept: frames missed while
    /// the port was down show as a gap.
    pub fn resync(&mut self) {
        self.len = 0;
        self.discarding = false;
    }

    /// Pushes every byte of `bytes`, calling `on_frame` for each frame that completes (accepted
    /// or rejected), in order.
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<Decoded<M>, FrameError>)) {
        for &b in bytes {
            if let Some(r) = self.push_byte(b) {
                on_frame(r);
            }
        }
    }

    /// Pushes one byte; returns the outcome when it completes a frame.
    pub fn push_byte(&mut self, byte: u8) -> Option<Result<Decoded<M>, FrameError>> {
        self.stats.bytes += 1;
        if byte != DELIMITER {
            if self.discarding {
                return None;
            }
            if self.len == MAX_BODY_LEN {
                self.discarding = true;
                self.len = 0;
                self.stats.oversize += 1;
                return Some(Err(FrameError::Oversize));
            }
            self.buf[self.len] = byte;
            self.len += 1;
            return None;
        }
        if self.discarding {
            self.discarding = false;
            return None;
        }
        if self.len == 0 {
            // Back-to-back delimiters (trailing + leading) or idle fill.
            return None;
        }
        let len = std::mem::take(&mut self.len);
        Some(self.finish(len))
    }

    fn finish(&mut self, len: usize) -> Result<Decoded<M>, FrameError> {
        let checked =
            check_body(&mut self.buf[..len]).map(|(t, seq, payload)| (seq, M::parse(t, payload)));
        let result = match checked {
            Ok((seq, parsed)) => {
                self.track_seq(seq);
                parsed.map(|msg| Decoded { seq, msg })
            }
            Err(e) => Err(e),
        };
        let s = &mut self.stats;
        match result {
            Ok(_) => s.frames_ok += 1,
            Err(FrameError::Cobs) => s.cobs_errors += 1,
            Err(FrameError::TooShort { .. }) => s.too_short += 1,
            Err(FrameError::Oversize) => s.oversize += 1,
            Err(FrameError::Crc { .. }) => s.crc_errors += 1,
            Err(FrameError::UnknownType { .. }) => s.unknown_type += 1,
            Err(FrameError::BadLength { .. }) => s.bad_length += 1,
            Err(FrameError::BadValue { .. }) => s.bad_value += 1,
        }
        result
    }

    fn track_seq(&mut self, seq: u16) {
        if let Some(last) = self.last_seq {
            let expected = last.wrapping_add(1);
            if seq != expected {
                self.stats.seq_gaps += 1;
                let jump = seq.wrapping_sub(expected);
                if jump < SEQ_RESET_THRESHOLD {
                    self.stats.seq_lost += u64::from(jump);
                } else {
                    self.stats.seq_resets += 1;
                }
            }
        }
        self.last_seq = Some(seq);
    }
}

/// Big-endian field writer over a payload buffer. Overrunning it is a bug in a message's
/// `write_payload` and panics.
#[derive(Debug)]
pub(crate) struct PayloadWriter<'a> {
    buf: &'a mut [u8; MAX_PAYLOAD_LEN],
    pos: usize,
}

impl<'a> PayloadWriter<'a> {
    pub(crate) fn new(buf: &'a mut [u8; MAX_PAYLOAD_LEN]) -> Self {
        Self { buf, pos: 0 }
    }
    pub(crate) fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.buf[self.pos..self.pos + b.len()].copy_from_slice(b);
        self.pos += b.len();
        self
    }
    pub(crate) fn u8(&mut self, v: u8) -> &mut Self {
        self.bytes(&[v])
    }
    pub(crate) fn u16(&mut self, v: u16) -> &mut Self {
        self.bytes(&v.to_be_bytes())
    }
    pub(crate) fn i16(&mut self, v: i16) -> &mut Self {
        self.bytes(&v.to_be_bytes())
    }
    pub(crate) fn u32(&mut self, v: u32) -> &mut Self {
        self.bytes(&v.to_be_bytes())
    }
    pub(crate) fn i32(&mut self, v: i32) -> &mut Self {
        self.bytes(&v.to_be_bytes())
    }
    pub(crate) fn len(&self) -> usize {
        self.pos
    }
}

/// Big-endian field reader over a payload whose length the caller has already checked, so the
/// reads cannot run past the end.
#[derive(Debug)]
pub(crate) struct PayloadReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> PayloadReader<'a> {
    /// Checks the payload length for `type_byte` and returns a reader over it.
    pub(crate) fn exact(
        type_byte: u8,
        payload: &'a [u8],
        expected: usize,
    ) -> Result<Self, FrameError> {
        if payload.len() != expected {
            return Err(FrameError::BadLength {
                type_byte,
                len: payload.len(),
                expected,
            });
        }
        Ok(Self {
            buf: payload,
            pos: 0,
        })
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.buf[self.pos..self.pos + N]);
        self.pos += N;
        a
    }
    pub(crate) fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    pub(crate) fn u16(&mut self) -> u16 {
        u16::from_be_bytes(self.take())
    }
    pub(crate) fn i16(&mut self) -> i16 {
        i16::from_be_bytes(self.take())
    }
    pub(crate) fn u32(&mut self) -> u32 {
        u32::from_be_bytes(self.take())
    }
    pub(crate) fn i32(&mut self) -> i32 {
        i32::from_be_bytes(self.take())
    }
}

/// Writes `bytes` as lowercase hex pairs separated by spaces, for golden tests and logs.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    let mut s = String::with_capacity(bytes.len() * 3);
    for (i, b) in bytes.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        let _ = write!(s, "{b:02x}");
    }
    s
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;
    use proptest::test_runner::RngSeed;

    /// A test-only message with any payload of 0..=MAX_PAYLOAD_LEN bytes, to exercise the frame
    /// layer with lengths and byte values (zeros, 0xFF) the real messages do not all reach.
    #[derive(Debug, Clone, PartialEq, Eq)]
    pub(crate) struct Probe(pub Vec<u8>);

    pub(crate) const PROBE_TYPE: u8 = type_byte(0xF);

    impl WireMessage for Probe {
        fn type_byte(&self) -> u8 {
            PROBE_TYPE
        }
        fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD_LEN]) -> usize {
            out[..self.0.len()].copy_from_slice(&self.0);
            self.0.len()
        }
        fn parse(type_byte: u8, payload: &[u8]) -> Result<Self, FrameError> {
            if type_byte != PROBE_TYPE {
                return Err(FrameError::UnknownType { type_byte });
            }
            Ok(Probe(payload.to_vec()))
        }
    }

    fn encode_vec<M: WireMessage>(m: &M, seq: u16) -> Vec<u8> {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = m.encode(seq, &mut out);
        out[..n].to_vec()
    }

    fn collect(
        dec: &mut FrameDecoder<Probe>,
        bytes: &[u8],
    ) -> Vec<Result<Decoded<Probe>, FrameError>> {
        let mut v = Vec::new();
        dec.push(bytes, |r| v.push(r));
        v
    }

    #[test]
    fn crc16_check_value_is_genibus() {
        assert_eq!(CRC16.checksum(b"123456789"), 0xD64E);
    }

    /// Why not CRC-16/CCITT-FALSE: with no final XOR, M ‖ crc(M) ‖ 00 read as a frame
    /// (the last two bytes as its CRC) always checks, so a flipped trailing delimiter would
    /// pass as a frame one byte longer. GENIBUS rejects it for every message.
    #[test]
    fn crc_without_xorout_accepts_appended_zero() {
        let ccitt_false = Crc::<u16>::new(&crc::CRC_16_IBM_3740);
        for m in [&b"\x1f\x00\x00"[..], b"hello robot", &[0xA5; 30]] {
            let appended_ok = |c: &Crc<u16>| {
                let crc = c.checksum(m).to_be_bytes();
                let mut longer = m.to_vec();
                longer.push(crc[0]);
                c.checksum(&longer) == u16::from_be_bytes([crc[1], 0])
            };
            assert!(appended_ok(&ccitt_false));
            assert!(!appended_ok(&CRC16));
        }
    }

    #[test]
    fn encode_frame_empty_payload_golden() {
        // type 0x1f, seq 0x0102; CRC-16/GENIBUS(1f 01 02), computed independently.
        let f = encode_vec(&Probe(vec![]), 0x0102);
        assert_eq!(hex(&f), "00 06 1f 01 02 4f 42 00");
    }

    #[test]
    fn encode_frame_zero_payload_golden() {
        let f = encode_vec(&Probe(vec![0, 0]), 0x0000);
        assert_eq!(hex(&f), "00 02 1f 01 01 01 03 8f 50 00");
        assert_eq!(f.len(), encoded_len(2));
    }

    #[test]
    #[should_panic(expected = "output buffer")]
    fn encode_frame_short_buffer_panics() {
        let mut out = [0u8; 4];
        let _ = Probe(vec![1, 2, 3]).encode(0, &mut out);
    }

    #[test]
    fn decode_roundtrip_with_and_without_delimiters() {
        let m = Probe(vec![0, 1, 0xff, 0, 0]);
        let f = encode_vec(&m, 77);
        let d = Probe::decode(&f).unwrap();
        assert_eq!((d.seq, d.msg.clone()), (77, m.clone()));
        let d = Probe::decode(&f[1..f.len() - 1]).unwrap();
        assert_eq!((d.seq, d.msg), (77, m));
    }

    #[test]
    fn decode_two_frames_in_one_slice_is_cobs_error() {
        let mut f = encode_vec(&Probe(vec![1]), 1);
        f.extend(encode_vec(&Probe(vec![2]), 2));
        assert_eq!(Probe::decode(&f), Err(FrameError::Cobs));
    }

    #[test]
    fn decoder_idle_delimiters_yield_nothing() {
        let mut d = FrameDecoder::<Probe>::new();
        assert!(collect(&mut d, &[0; 20]).is_empty());
        assert_eq!(d.stats().errors(), 0);
        assert_eq!(d.stats().bytes, 20);
    }

    #[test]
    fn decoder_garbage_then_frame_recovers_frame() {
        let mut d = FrameDecoder::<Probe>::new();
        let mut s = vec![0x12, 0x34, 0x56];
        s.extend(encode_vec(&Probe(vec![9, 8]), 5));
        let out = collect(&mut d, &s);
        assert_eq!(out.len(), 2);
        assert!(out[0].is_err());
        assert_eq!(out[1].as_ref().unwrap().msg, Probe(vec![9, 8]));
        assert_eq!(d.stats().frames_ok, 1);
        assert_eq!(d.stats().errors(), 1);
    }

    #[test]
    fn decoder_oversize_run_counts_once_and_resyncs() {
        let mut d = FrameDecoder::<Probe>::new();
        let mut s = vec![0x01; 3 * MAX_BODY_LEN];
        s.extend(encode_vec(&Probe(vec![1, 2, 3]), 9));
        let out = collect(&mut d, &s);
        assert_eq!(out[0], Err(FrameError::Oversize));
        assert_eq!(out.len(), 2);
        assert_eq!(out[1].as_ref().unwrap().seq, 9);
        assert_eq!(d.stats().oversize, 1);
    }

    #[test]
    fn decoder_max_payload_fits_exactly() {
        let mut d = FrameDecoder::<Probe>::new();
        let m = Probe(vec![0xAB; MAX_PAYLOAD_LEN]);
        let f = encode_vec(&m, 1);
        assert_eq!(f.len(), MAX_ENCODED_LEN);
        let out = collect(&mut d, &f);
        assert_eq!(out, vec![Ok(Decoded { seq: 1, msg: m })]);
    }

    #[test]
    fn decoder_crc_error_counted() {
        let mut d = FrameDecoder::<Probe>::new();
        let mut f = encode_vec(&Probe(vec![1, 2, 3, 4]), 3);
        f[4] ^= 0x10; // inside the payload, not a COBS code byte
        let out = collect(&mut d, &f);
        assert!(matches!(out[..], [Err(FrameError::Crc { .. })]));
        assert_eq!(d.stats().crc_errors, 1);
    }

    #[test]
    fn decoder_too_short_counted() {
        let mut d = FrameDecoder::<Probe>::new();
        let out = collect(&mut d, &[0, 0x03, 0x11, 0x22, 0]);
        assert_eq!(out, vec![Err(FrameError::TooShort { len: 2 })]);
        assert_eq!(d.stats().too_short, 1);
    }

    #[test]
    fn decoder_cobs_error_counted() {
        let mut d = FrameDecoder::<Probe>::new();
        // code byte 0x09 promises 8 data bytes, only 2 follow.
        let out = collect(&mut d, &[0, 0x09, 0x11, 0x22, 0]);
        assert_eq!(out, vec![Err(FrameError::Cobs)]);
        assert_eq!(d.stats().cobs_errors, 1);
    }

    #[test]
    fn decoder_unknown_type_counted_and_seq_tracked() {
        let mut d = FrameDecoder::<Probe>::new();
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = encode_frame(0x2F, 10, &[1], &mut out); // version 2
        let r = collect(&mut d, &out[..n]);
        assert_eq!(r, vec![Err(FrameError::UnknownType { type_byte: 0x2F })]);
        let r = collect(&mut d, &encode_vec(&Probe(vec![]), 12));
        assert!(r[0].is_ok());
        assert_eq!(d.stats().unknown_type, 1);
        assert_eq!((d.stats().seq_gaps, d.stats().seq_lost), (1, 1));
    }

    #[test]
    fn decoder_seq_gap_and_reset_counted() {
        let mut d = FrameDecoder::<Probe>::new();
        for seq in [65534u16, 65535, 0, 3, 4, 1000, 2] {
            let r = collect(&mut d, &encode_vec(&Probe(vec![]), seq));
            assert!(r[0].is_ok());
        }
        let s = d.stats();
        // 0 → 3 loses 2; 4 → 1000 loses 995; 1000 → 2 is a restart.
        assert_eq!((s.seq_gaps, s.seq_lost, s.seq_resets), (3, 2 + 995, 1));
    }

    #[test]
    fn decoder_resync_drops_partial_frame() {
        let mut d = FrameDecoder::<Probe>::new();
        let f = encode_vec(&Probe(vec![5; 10]), 1);
        assert!(collect(&mut d, &f[..8]).is_empty());
        d.resync();
        let r = collect(&mut d, &f[1..]); // the rest of a new frame only (no leading 0)
        assert_eq!(r.len(), 1);
        assert!(r[0].is_ok(), "a whole frame after resync decodes");
    }

    /// Every single-bit flip of any byte (delimiters included) and every single-byte drop
    /// inside the body of a frame is detected: exhaustive, for payloads of every length with
    /// zeros, 0xFF and plain bytes, through the variable-length `Probe` message (so a fixed
    /// message length cannot hide a CRC weakness).
    #[test]
    fn decoder_every_single_flip_or_drop_detected() {
        let mut payloads = vec![vec![0; 7], vec![0xFF; 20]];
        payloads.extend((0..=MAX_PAYLOAD_LEN).map(|n| (1..=n as u8).collect::<Vec<u8>>()));
        payloads.extend((0..=MAX_PAYLOAD_LEN).map(|n| vec![0; n]));
        for payload in payloads {
            let f = encode_vec(&Probe(payload), 0x1234);
            for i in 0..f.len() {
                for bit in 0..8 {
                    let mut g = f.clone();
                    g[i] ^= 1 << bit;
                    g.push(DELIMITER); // the next frame's leading delimiter
                    let mut d = FrameDecoder::<Probe>::new();
                    let r = collect(&mut d, &g);
                    assert!(r.iter().all(|x| x.is_err()), "flip byte {i} bit {bit}");
                    assert!(d.stats().errors() >= 1);
                }
                if i == 0 || i == f.len() - 1 {
                    continue; // dropping one delimiter leaves the frame intact, by design
                }
                let mut g = f.clone();
                g.remove(i);
                let mut d = FrameDecoder::<Probe>::new();
                let r = collect(&mut d, &g);
                assert!(r.iter().all(|x| x.is_err()), "drop byte {i}");
                assert!(d.stats().errors() >= 1);
            }
        }
    }

    fn payload() -> impl Strategy<Value = Vec<u8>> {
        prop::collection::vec(
            prop_oneof![Just(0u8), Just(0xFFu8), any::<u8>()],
            0..=MAX_PAYLOAD_LEN,
        )
    }

    fn fixed_seed(cases: u32) -> ProptestConfig {
        // Corrupted frames pass CRC-16 with probability ~2^-16; a fixed seed keeps such a rare
        // coincidence from turning into a flaky failure.
        ProptestConfig {
            cases,
            rng_seed: RngSeed::Fixed(0x5e71a1),
            ..ProptestConfig::default()
        }
    }

    proptest! {
        /// Any byte stream, in any chunking, is consumed without panic, and the counters add up.
        #[test]
        fn decoder_any_bytes_never_panics(
            bytes in prop::collection::vec(any::<u8>(), 0..2000),
            split in 1usize..64,
        ) {
            let mut d = FrameDecoder::<Probe>::new();
            let mut events = 0u64;
            for chunk in bytes.chunks(split) {
                d.push(chunk, |_| events += 1);
            }
            let s = *d.stats();
            prop_assert_eq!(s.bytes, bytes.len() as u64);
            prop_assert_eq!(s.frames_ok + s.errors(), events);
        }
    }

    proptest! {
        #![proptest_config(fixed_seed(256))]

        /// Valid frames separated by arbitrary garbage are all recovered, in order.
        #[test]
        fn decoder_frames_in_garbage_all_recovered(
            items in prop::collection::vec(
                (payload(), prop::collection::vec(any::<u8>(), 0..80)), 1..20),
            split in 1usize..50,
            seq0 in any::<u16>(),
        ) {
            let mut stream = Vec::new();
            let mut sent = Vec::new();
            for (i, (p, garbage)) in items.iter().enumerate() {
                stream.extend_from_slice(garbage);
                let seq = seq0.wrapping_add(i as u16);
                stream.extend(encode_vec(&Probe(p.clone()), seq));
                sent.push((seq, p.clone()));
            }
            let mut d = FrameDecoder::<Probe>::new();
            let mut got = Vec::new();
            for chunk in stream.chunks(split) {
                d.push(chunk, |r| if let Ok(f) = r { got.push((f.seq, f.msg.0)) });
            }
            prop_assert_eq!(got, sent);
            prop_assert_eq!(d.stats().seq_gaps, 0);
        }

        /// Corrupting frame bodies (bit flips, dropped bytes): every corrupted frame is rejected
        /// and counted, every intact one is accepted, so the decoder is in sync again at the
        /// next frame; the sequence numbers account for every lost frame.
        #[test]
        fn decoder_corrupted_frames_detected_next_frame_in_sync(
            frames in prop::collection::vec(
                (payload(), prop::option::weighted(0.4, (any::<bool>(), any::<u16>(), 1u8..4))),
                2..30),
        ) {
            let mut stream = Vec::new();
            let mut intact = Vec::new();
            let mut corrupted = 0u64;
            for (i, (p, damage)) in frames.iter().enumerate() {
                let seq = i as u16;
                let mut f = encode_vec(&Probe(p.clone()), seq);
                let body_len = f.len() - 2;
                match damage {
                    None => intact.push(seq),
                    Some((drop, pos, nbits)) => {
                        corrupted += 1;
                        let at = 1 + usize::from(*pos) % body_len;
                        if *drop {
                            f.remove(at);
                        } else {
                            // one to three distinct bits in the body
                            for k in 0..usize::from(*nbits) {
                                let byte = 1 + (at - 1 + k * 3) % body_len;
                                f[byte] ^= 1 << ((usize::from(*pos) + k) % 8);
                            }
                        }
                    }
                }
                stream.extend(f);
            }
            let mut d = FrameDecoder::<Probe>::new();
            let mut got = Vec::new();
            d.push(&stream, |r| if let Ok(f) = r { got.push(f.seq) });
            prop_assert_eq!(&got, &intact);
            prop_assert!(d.stats().errors() >= corrupted);
            if let (Some(first), Some(last)) = (intact.first(), intact.last()) {
                // Losses before the first and after the last intact frame leave no gap.
                let leading_bad = u64::from(*first);
                let trailing_bad = (frames.len() - 1 - usize::from(*last)) as u64;
                prop_assert_eq!(d.stats().seq_lost, corrupted - trailing_bad - leading_bad);
            }
        }

        /// Damage anywhere, delimiters included: a frame whose bytes and both delimiters are
        /// untouched is always recovered, and nothing corrupted is ever accepted.
        #[test]
        fn decoder_damage_anywhere_untouched_frames_recovered(
            frames in prop::collection::vec(
                (payload(), prop::option::weighted(0.3, (any::<bool>(), any::<u16>()))),
                2..30),
        ) {
            let mut stream = Vec::new();
            let mut intact = Vec::new();
            let mut sent = Vec::new();
            for (i, (p, damage)) in frames.iter().enumerate() {
                let seq = i as u16;
                let mut f = encode_vec(&Probe(p.clone()), seq);
                sent.push((seq, p.clone()));
                match damage {
                    None => intact.push(seq),
                    Some((drop, pos)) => {
                        let at = usize::from(*pos) % f.len();
                        if *drop { f.remove(at); } else { f[at] ^= 1 << (pos % 8); }
                    }
                }
                stream.extend(f);
            }
            let mut d = FrameDecoder::<Probe>::new();
            let mut got = Vec::new();
            d.push(&stream, |r| if let Ok(f) = r { got.push((f.seq, f.msg.0)) });
            for s in &intact {
                prop_assert!(got.iter().any(|(g, _)| g == s), "intact frame {} lost", s);
            }
            for g in &got {
                prop_assert!(sent.contains(g), "accepted a frame that was not sent");
            }
        }
    }
}
