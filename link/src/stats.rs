//! Why a received datagram was dropped ([`DropReason`]), and the receive counters by reason.
//!
//! Every datagram that reaches the gateway or the operator ends as exactly one of: accepted,
//! or dropped for one reason. The codes are stable: `link/state` carries one counter per code
//! and `yonder stats` shows them by name. Nothing here allocates or reads a clock.

use std::fmt;

/// Why a datagram was dropped. `Copy`, so that the receive path can return and count it
/// without allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DropReason {
    /// Shorter than the smallest datagram of its type.
    TooShort = 0,
    /// Longer than [`crate::wire::MAX_DATAGRAM_LEN`].
    TooLong,
    /// The first two bytes are not the magic `YL`.
    BadMagic,
    /// A protocol version this build does not speak.
    BadVersion,
    /// A datagram type or message kind this version does not define.
    UnknownType,
    /// A datagram type or message kind this side never receives (a handshake sent to the
    /// operator, a command sent to the operator, a datagram reflected back to its sender).
    WrongDirection,
    /// Not the exact length of its type.
    BadLength,
    /// Non-zero reserved bytes.
    BadHeader,
    /// A handshake datagram whose first MAC is wrong: not sealed for this side's public key
    /// (or corrupted). Dropped before any public-key work, never answered.
    BadMac1,
    /// A handshake answered with a cookie reply instead of being processed: the gateway is
    /// under load and the sender has not proven its address.
    UnderLoad,
    /// A rate limit refused it (handshake budget, a proven address's bucket, the cookie-reply
    /// budget, or an authenticated session over its own rate).
    RateLimited,
    /// The handshake message does not decrypt: a different pre-shared key, a different
    /// responder key, or forged.
    HandshakeFailed,
    /// A handshake from a static key that is not on the robot's allow list (answered with an
    /// authenticated refusal).
    UnknownPeer,
    /// A handshake not newer than the last one accepted from that peer: a replay.
    ReplayedHandshake,
    /// A transport datagram for no session this side holds (an old capture, or the peer's
    /// session ended here).
    UnknownSession,
    /// A transport datagram for a session, from another address than the one that completed
    /// its handshake. Dropped before decryption; the peer must hand-shake again from a new
    /// address.
    WrongAddress,
    /// The tag does not verify: forged or tampered with.
    AuthFailed,
    /// Authentic, but a field is out of its domain (a non-finite number, an undefined flag
    /// bit or reason code): a peer bug, never passed on.
    BadValue,
    /// A counter already accepted in this session.
    Replayed,
    /// A counter below the replay window: cannot be told apart from a replay.
    TooOld,
    /// A datagram of a session older than `reject-after-s`.
    Expired,
    /// An authentic command from an operator that does not drive the robot now.
    NotDriver,
}

impl DropReason {
    /// Number of reasons.
    pub const COUNT: usize = 22;

    /// Every reason, in code order.
    pub const ALL: [DropReason; DropReason::COUNT] = [
        DropReason::TooShort,
        DropReason::TooLong,
        DropReason::BadMagic,
        DropReason::BadVersion,
        DropReason::UnknownType,
        DropReason::WrongDirection,
        DropReason::BadLength,
        DropReason::BadHeader,
        DropReason::BadMac1,
        DropReason::UnderLoad,
        DropReason::RateLimited,
        DropReason::HandshakeFailed,
        DropReason::UnknownPeer,
        DropReason::ReplayedHandshake,
        DropReason::UnknownSession,
        DropReason::WrongAddress,
        DropReason::AuthFailed,
        DropReason::BadValue,
        DropReason::Replayed,
        DropReason::TooOld,
        DropReason::Expired,
        DropReason::NotDriver,
    ];

    /// Stable kebab-case name (for counters, logs and JSON).
    pub const fn name(self) -> &'static str {
        match self {
            DropReason::TooShort => "too-short",
            DropReason::TooLong => "too-long",
            DropReason::BadMagic => "bad-magic",
            DropReason::BadVersion => "bad-version",
            DropReason::UnknownType => "unknown-type",
            DropReason::WrongDirection => "wrong-direction",
            DropReason::BadLength => "bad-length",
            DropReason::BadHeader => "bad-header",
            DropReason::BadMac1 => "bad-mac1",
            DropReason::UnderLoad => "under-load",
            DropReason::RateLimited => "rate-limited",
            DropReason::HandshakeFailed => "handshake-failed",
            DropReason::UnknownPeer => "unknown-peer",
            DropReason::ReplayedHandshake => "replayed-handshake",
            DropReason::UnknownSession => "unknown-session",
            DropReason::WrongAddress => "wrong-address",
            DropReason::AuthFailed => "auth-failed",
            DropReason::BadValue => "bad-value",
            DropReason::Replayed => "replayed",
            DropReason::TooOld => "too-old",
            DropReason::Expired => "expired",
            DropReason::NotDriver => "not-driver",
        }
    }

    /// The reason of a code, `None` for an undefined one.
    pub fn from_index(i: usize) -> Option<DropReason> {
        DropReason::ALL.get(i).copied()
    }

    /// Index into [`RxCounters`] and `link/state` (the discriminant).
    pub const fn index(self) -> usize {
        self as usize
    }
}

impl fmt::Display for DropReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Receive counters: accepted datagrams, and dropped ones by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCounters {
    /// Datagrams accepted (transport messages passed on, handshakes answered).
    pub accepted: u64,
    /// Handshakes completed (sessions confirmed; rekeys included).
    pub handshakes: u64,
    dropped: [u64; DropReason::COUNT],
}

impl RxCounters {
    /// Counts one dropped datagram.
    pub fn record_drop(&mut self, reason: DropReason) {
        let c = &mut self.dropped[reason.index()];
        *c = c.saturating_add(1);
    }

    /// Datagrams dropped for `reason`.
    pub fn dropped(&self, reason: DropReason) -> u64 {
        self.dropped[reason.index()]
    }

    /// Datagrams dropped for any reason.
    pub fn dropped_total(&self) -> u64 {
        self.dropped.iter().fold(0u64, |a, b| a.saturating_add(*b))
    }

    /// Every (reason, count) pair, zeros included, in code order.
    pub fn iter(&self) -> impl Iterator<Item = (DropReason, u64)> + '_ {
        DropReason::ALL.iter().map(|r| (*r, self.dropped(*r)))
    }

    /// The counts by code, as `link/state` carries them.
    pub fn by_code(&self) -> [u64; DropReason::COUNT] {
        self.dropped
    }
}

impl fmt::Display for RxCounters {
    /// `accepted 12, dropped 3 (auth-failed 2, replayed 1)`: only non-zero reasons.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "accepted {}, dropped {}",
            self.accepted,
            self.dropped_total()
        )?;
        let mut first = true;
        for (r, n) in self.iter().filter(|(_, n)| *n > 0) {
            f.write_str(if first { " (" } else { ", " })?;
            write!(f, "{r} {n}")?;
            first = false;
        }
        if !first {
            f.write_str(")")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_reason_all_is_in_code_order_with_unique_names() {
        for (i, r) in DropReason::ALL.iter().enumerate() {
            assert_eq!(r.index(), i);
            assert_eq!(DropReason::from_index(i), Some(*r));
        }
        assert_eq!(DropReason::from_index(DropReason::COUNT), None);
        let mut names: Vec<_> = DropReason::ALL.iter().map(|r| r.name()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), DropReason::COUNT);
    }

    #[test]
    fn rx_counters_count_by_reason_and_display_non_zero_only() {
        let mut c = RxCounters {
            accepted: 12,
            ..RxCounters::default()
        };
        c.record_drop(DropReason::AuthFailed);
        c.record_drop(DropReason::AuthFailed);
        c.record_drop(DropReason::Replayed);
        assert_eq!(c.dropped(DropReason::AuthFailed), 2);
        assert_eq!(c.dropped(DropReason::TooShort), 0);
        assert_eq!(c.dropped_total(), 3);
        assert_eq!(
            c.to_string(),
            "accepted 12, dropped 3 (auth-failed 2, replayed 1)"
        );
        assert_eq!(RxCounters::default().to_string(), "accepted 0, dropped 0");
    }
}
