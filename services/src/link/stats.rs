//! Why a received datagram was dropped ([`DropReason`]), and the receive counters by reason.
//!
//! Every datagram that reaches the gateway or the operator ends as exactly one of: accepted,
//! or dropped for one reason. Nothing here allocates or reads a clock.

use std::fmt;

/// Why a datagram was dropped. `Copy`, so that the receive path can return and count it
/// without allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DropReason {
    /// Shorter than a header and a tag (48 bytes).
    TooShort = 0,
    /// Longer than [`super::wire::MAX_DATAGRAM_LEN`].
    TooLong,
    /// The first two bytes are not the magic `YL`.
    BadMagic,
    /// A protocol version this build does not speak.
    BadVersion,
    /// Invalid direction code or non-zero reserved header bytes.
    BadHeader,
    /// A message type code this version does not define.
    UnknownType,
    /// Sent in the other direction (a reflected datagram), or a type that does not travel in
    /// this direction (e.g. a Command sent to the operator).
    WrongDirection,
    /// Not the exact length of its message type.
    BadLength,
    /// The tag does not verify: forged, tampered with, or sealed with another key.
    AuthFailed,
    /// Authentic, but a field is out of its domain (a non-finite number, an undefined flag
    /// bit or reason code): a peer bug, never passed on.
    BadValue,
    /// A sequence number already accepted in this session.
    Replayed,
    /// A sequence number below the replay window: cannot be told apart from a replay.
    TooOld,
    /// A session older than the current one (or below the persisted floor, or older than
    /// `max-session-age-s`): a capture of a previous session.
    OldSession,
    /// A session that claims to start further in the future than `max-session-lead-s`.
    FutureSession,
    /// The sender's address (or all senders together) exceeded its token bucket.
    RateLimited,
}

impl DropReason {
    /// Number of reasons.
    pub const COUNT: usize = 15;

    /// Every reason, in code order.
    pub const ALL: [DropReason; DropReason::COUNT] = [
        DropReason::TooShort,
        DropReason::TooLong,
        DropReason::BadMagic,
        DropReason::BadVersion,
        DropReason::BadHeader,
        DropReason::UnknownType,
        DropReason::WrongDirection,
        DropReason::BadLength,
        DropReason::AuthFailed,
        DropReason::BadValue,
        DropReason::Replayed,
        DropReason::TooOld,
        DropReason::OldSession,
        DropReason::FutureSession,
        DropReason::RateLimited,
    ];

    /// Stable kebab-case name (for counters in `health/*`, logs and JSON).
    pub const fn name(self) -> &'static str {
        match self {
            DropReason::TooShort => "too-short",
            DropReason::TooLong => "too-long",
            DropReason::BadMagic => "bad-magic",
            DropReason::BadVersion => "bad-version",
            DropReason::BadHeader => "bad-header",
            DropReason::UnknownType => "unknown-type",
            DropReason::WrongDirection => "wrong-direction",
            DropReason::BadLength => "bad-length",
            DropReason::AuthFailed => "auth-failed",
            DropReason::BadValue => "bad-value",
            DropReason::Replayed => "replayed",
            DropReason::TooOld => "too-old",
            DropReason::OldSession => "old-session",
            DropReason::FutureSession => "future-session",
            DropReason::RateLimited => "rate-limited",
        }
    }

    /// Index into [`RxCounters`] (the discriminant).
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
    /// Datagrams accepted and passed on.
    pub accepted: u64,
    /// Accepted datagrams that started a new session (included in `accepted`).
    pub new_sessions: u64,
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
        }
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
