//! Replay protection for one receiving direction: the session policy ([`SessionGuard`]) and a
//! sliding window of [`WINDOW_BITS`] sequence numbers ([`ReplayWindow`]).
//!
//! Session ids: each sender picks one when it starts, from its wall clock
//! ([`session_id`]: Unix milliseconds in the high 48 bits, 16 random bits below), and numbers
//! its datagrams 0, 1, 2, … within it. A receiver follows the highest authentic session it has
//! seen and refuses every older one, so datagrams captured in an earlier session are useless
//! once a newer one has been seen; within the session each sequence number is accepted once.
//! `max-session-age-s` bounds how old a session may be when a receiver first adopts it (after
//! its own restart it has no memory), and a persisted floor ([`SessionGuard::new`]) can close
//! that gap entirely. See `docs/wire-protocol.md`, "Sessions and replay".
//!
//! Pure: no clock reads (the caller passes its wall clock), no allocation, no I/O. Only
//! authenticated headers may be fed in: a forged datagram must never move the window.

use super::stats::DropReason;
pub use rt_config::link::SessionParams;

/// Width of the replay window (sequence numbers). Datagrams may arrive up to this many
/// sequence numbers out of order; the link emulator's same-domain profile reorders a few
/// datagrams at the rates the link carries (≤ 100/s), so 1024 is ample and costs 128 bytes.
pub const WINDOW_BITS: u64 = 1024;
const WORDS: usize = (WINDOW_BITS / 64) as usize;

/// The session id for a sender that starts at `unix_ms` (its wall clock, ms since 1970) with
/// 16 bits from a CSPRNG: `unix_ms << 16 | random`. Later starts give larger ids (to the
/// millisecond); the random bits make two starts in the same millisecond, or after the wall
/// clock was set back, pick different ids, so they do not reuse nonces. Valid until the year
/// 10889 (`unix_ms` < 2⁴⁸; asserted).
pub fn session_id(unix_ms: u64, random: u16) -> u64 {
    assert!(unix_ms < 1 << 48, "unix_ms {unix_ms} out of range");
    (unix_ms << 16) | u64::from(random)
}

/// When a session started (Unix ms), from its id.
pub const fn session_start_unix_ms(session: u64) -> u64 {
    session >> 16
}

/// Sliding window over the sequence numbers of one session: each number is accepted once;
/// numbers more than [`WINDOW_BITS`] − 1 below the highest accepted are refused as too old
/// (they cannot be told apart from replays).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayWindow {
    /// Highest accepted sequence number, `None` before the first.
    top: Option<u64>,
    /// Bit `s % WINDOW_BITS` is set iff `s` in (top − WINDOW_BITS, top] was accepted.
    bits: [u64; WORDS],
}

impl Default for ReplayWindow {
    fn default() -> Self {
        Self::new()
    }
}

impl ReplayWindow {
    pub const fn new() -> Self {
        Self {
            top: None,
            bits: [0; WORDS],
        }
    }

    /// Highest accepted sequence number.
    pub fn top(&self) -> Option<u64> {
        self.top
    }

    fn bit(seq: u64) -> (usize, u64) {
        let i = seq % WINDOW_BITS;
        ((i / 64) as usize, 1u64 << (i % 64))
    }

    /// Whether `seq` would be accepted, without recording it.
    pub fn check(&self, seq: u64) -> Result<(), DropReason> {
        let Some(top) = self.top else {
            return Ok(());
        };
        if seq > top {
            return Ok(());
        }
        if top - seq >= WINDOW_BITS {
            return Err(DropReason::TooOld);
        }
        let (w, m) = Self::bit(seq);
        if self.bits[w] & m != 0 {
            Err(DropReason::Replayed)
        } else {
            Ok(())
        }
    }

    /// Accepts `seq` once: records it, sliding the window forward if it is the highest yet.
    /// At most [`WINDOW_BITS`] bit clears per call.
    pub fn accept(&mut self, seq: u64) -> Result<(), DropReason> {
        self.check(seq)?;
        match self.top {
            Some(top) if seq <= top => {}
            Some(top) if seq - top < WINDOW_BITS => {
                // Forget the numbers that fall out of the window (they share bits with the
                // numbers now entering it).
                for s in top + 1..seq {
                    let (w, m) = Self::bit(s);
                    self.bits[w] &= !m;
                }
                self.top = Some(seq);
            }
            _ => {
                self.bits = [0; WORDS];
                self.top = Some(seq);
            }
        }
        let (w, m) = Self::bit(seq);
        self.bits[w] |= m;
        Ok(())
    }
}

/// What [`SessionGuard::accept`] did with an authentic datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// A datagram of the current session.
    Current,
    /// The first datagram of a newer session: the window was reset, older sessions are refused
    /// from now on. The caller should persist [`SessionGuard::floor`] if it keeps one.
    NewSession,
}

/// The session policy and replay window of one receiving direction.
#[derive(Debug, Clone)]
pub struct SessionGuard {
    params: SessionParams,
    /// Sessions below this are refused; it rises to each adopted session.
    floor: u64,
    current: Option<u64>,
    window: ReplayWindow,
}

impl SessionGuard {
    /// A guard that refuses sessions below `floor` (0, or the highest session persisted by a
    /// previous run, so a restarted receiver still refuses captures of earlier sessions).
    pub fn new(params: SessionParams, floor: u64) -> Self {
        Self {
            params,
            floor,
            current: None,
            window: ReplayWindow::new(),
        }
    }

    /// The session currently followed.
    pub fn current(&self) -> Option<u64> {
        self.current
    }

    /// The lowest session still accepted (persist it to survive restarts).
    pub fn floor(&self) -> u64 {
        self.floor
    }

    /// The current session's window.
    pub fn window(&self) -> &ReplayWindow {
        &self.window
    }

    /// Applies the policy to an AUTHENTICATED header (`session`, `seq`); `now_unix_ms` is the
    /// receiver's wall clock. Records the datagram if accepted.
    pub fn accept(
        &mut self,
        session: u64,
        seq: u64,
        now_unix_ms: u64,
    ) -> Result<Accepted, DropReason> {
        if session < self.floor {
            return Err(DropReason::OldSession);
        }
        match self.current {
            Some(cur) if session == cur => {
                self.window.accept(seq)?;
                Ok(Accepted::Current)
            }
            Some(cur) if session < cur => Err(DropReason::OldSession),
            _ => {
                let start_ms = session_start_unix_ms(session);
                let age_ms = (self.params.max_session_age_s * 1e3) as u64;
                if age_ms > 0 && start_ms.saturating_add(age_ms) < now_unix_ms {
                    return Err(DropReason::OldSession);
                }
                let lead_ms = (self.params.max_session_lead_s * 1e3) as u64;
                if lead_ms > 0 && start_ms > now_unix_ms.saturating_add(lead_ms) {
                    return Err(DropReason::FutureSession);
                }
                self.current = Some(session);
                self.floor = session;
                self.window = ReplayWindow::new();
                self.window.accept(seq)?;
                Ok(Accepted::NewSession)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashSet;
    use teleop::validate::Violations;

    const NOW_MS: u64 = 1_780_000_000_000; // mid 2026

    #[test]
    fn window_accepts_each_seq_once_in_any_order_within_window() {
        let mut w = ReplayWindow::new();
        for s in [5, 3, 4, 10, 0, 1023, 6] {
            assert_eq!(w.accept(s), Ok(()), "seq {s}");
        }
        for s in [5, 3, 4, 10, 0, 1023, 6] {
            assert_eq!(w.accept(s), Err(DropReason::Replayed), "seq {s}");
        }
        assert_eq!(w.top(), Some(1023));
        assert_eq!(w.accept(1), Ok(()), "1023 − 1 is inside the window");
        assert_eq!(w.accept(1024), Ok(()));
        assert_eq!(
            w.accept(0),
            Err(DropReason::TooOld),
            "1024 − 0 = window width"
        );
        assert_eq!(w.accept(1), Err(DropReason::Replayed), "still inside, seen");
        assert_eq!(w.accept(2), Ok(()), "1024 − 2 < width, never seen");
    }

    #[test]
    fn window_jump_beyond_width_forgets_everything_below() {
        let mut w = ReplayWindow::new();
        w.accept(7).unwrap();
        w.accept(7 + 5 * WINDOW_BITS).unwrap();
        assert_eq!(w.accept(7 + 4 * WINDOW_BITS), Err(DropReason::TooOld));
        // The bit of 7 (same residue) must not make the new top's neighbours look replayed.
        assert_eq!(w.accept(7 + 5 * WINDOW_BITS - WINDOW_BITS + 1), Ok(()));
        assert_eq!(w.accept(u64::MAX), Ok(()));
        assert_eq!(w.accept(u64::MAX), Err(DropReason::Replayed));
    }

    proptest! {
        /// Against a reference model (a set of every accepted number): the window accepts
        /// exactly the numbers never accepted before and within WINDOW_BITS of the top.
        #[test]
        fn window_matches_reference_model(
            steps in prop::collection::vec((0u64..3000, any::<bool>()), 1..600)
        ) {
            let mut w = ReplayWindow::new();
            let mut seen = HashSet::new();
            let mut top: Option<u64> = None;
            let mut base = 0u64;
            for (delta, forward) in steps {
                // Mostly near the top, sometimes jumps.
                let s = if forward { base + delta } else { base.saturating_sub(delta / 2) };
                let expect = match top {
                    Some(t) if s <= t && t - s >= WINDOW_BITS => Err(DropReason::TooOld),
                    _ if seen.contains(&s) => Err(DropReason::Replayed),
                    _ => Ok(()),
                };
                prop_assert_eq!(w.check(s), expect);
                prop_assert_eq!(w.accept(s), expect);
                if expect.is_ok() {
                    seen.insert(s);
                    top = Some(top.map_or(s, |t| t.max(s)));
                }
                base = top.unwrap_or(0);
            }
        }
    }

    fn guard() -> SessionGuard {
        SessionGuard::new(SessionParams::default(), 0)
    }

    #[test]
    fn session_id_orders_by_start_time_and_keeps_random_bits() {
        let a = session_id(NOW_MS, 0xFFFF);
        let b = session_id(NOW_MS + 1, 0);
        assert!(b > a);
        assert_eq!(session_start_unix_ms(a), NOW_MS);
        assert_eq!(a & 0xFFFF, 0xFFFF);
    }

    #[test]
    fn session_newer_replaces_older_and_older_is_refused() {
        let mut g = guard();
        let s1 = session_id(NOW_MS - 60_000, 1);
        let s2 = session_id(NOW_MS, 2);
        assert_eq!(g.accept(s1, 0, NOW_MS), Ok(Accepted::NewSession));
        assert_eq!(g.accept(s1, 1, NOW_MS), Ok(Accepted::Current));
        assert_eq!(g.accept(s2, 0, NOW_MS), Ok(Accepted::NewSession));
        assert_eq!(g.current(), Some(s2));
        assert_eq!(g.floor(), s2);
        // Datagrams of s1 still in flight, or captured and replayed: refused.
        assert_eq!(g.accept(s1, 2, NOW_MS), Err(DropReason::OldSession));
        assert_eq!(g.accept(s1, 0, NOW_MS), Err(DropReason::OldSession));
        // The new session has its own window: seq 1 of s2 is fine.
        assert_eq!(g.accept(s2, 1, NOW_MS), Ok(Accepted::Current));
        assert_eq!(g.accept(s2, 1, NOW_MS), Err(DropReason::Replayed));
    }

    #[test]
    fn session_below_persisted_floor_refused_after_restart() {
        let old = session_id(NOW_MS - 10_000, 9);
        let newer = session_id(NOW_MS - 5_000, 0);
        let mut g = SessionGuard::new(SessionParams::default(), newer);
        assert_eq!(g.accept(old, 0, NOW_MS), Err(DropReason::OldSession));
        assert_eq!(g.accept(newer, 0, NOW_MS), Ok(Accepted::NewSession));
    }

    #[test]
    fn session_too_old_or_too_far_ahead_refused_at_adoption() {
        let mut g = guard();
        let day_ms = 86_400_000;
        let stale = session_id(NOW_MS - day_ms - 1, 0);
        assert_eq!(g.accept(stale, 0, NOW_MS), Err(DropReason::OldSession));
        let ok = session_id(NOW_MS - day_ms + 1, 0);
        assert_eq!(g.accept(ok, 0, NOW_MS), Ok(Accepted::NewSession));
        // Once adopted, the session stays valid however long it runs.
        assert_eq!(g.accept(ok, 1, NOW_MS + 10 * day_ms), Ok(Accepted::Current));
        let future = session_id(NOW_MS + 3_600_001, 0);
        assert_eq!(g.accept(future, 0, NOW_MS), Err(DropReason::FutureSession));
        assert_eq!(g.current(), Some(ok), "a refused session changes nothing");
        let mut off = SessionGuard::new(
            SessionParams {
                max_session_age_s: 0.0,
                max_session_lead_s: 0.0,
            },
            0,
        );
        assert_eq!(off.accept(stale, 0, NOW_MS), Ok(Accepted::NewSession));
        assert_eq!(off.accept(future, 0, NOW_MS), Ok(Accepted::NewSession));
    }

    #[test]
    fn session_params_validate_names_fields() {
        let mut v = Violations::new();
        SessionParams {
            max_session_age_s: -1.0,
            max_session_lead_s: f64::NAN,
        }
        .validate("link.session", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "link.session.max-session-age-s",
                "link.session.max-session-lead-s"
            ]
        );
    }
}
