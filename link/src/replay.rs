//! Replay protection for one receiving direction of a session: a sliding window of
//! [`WINDOW_BITS`] counters ([`ReplayWindow`]).
//!
//! Each session has fresh keys (a new handshake), so a datagram of any other session, earlier
//! or later, never authenticates in this one; within the session each counter is accepted once.
//! See `docs/wire-protocol.md`, "Sessions and replay".
//!
//! Pure: no clock reads, no allocation, no I/O. Only authenticated counters may be fed in: a
//! forged datagram must never move the window.

use crate::stats::DropReason;

/// Width of the replay window (counters). Datagrams may arrive up to this many
/// counters out of order; the link emulator's same-domain profile reorders a few
/// datagrams at the rates the link carries (≤ 100/s), so 1024 is ample and costs 128 bytes.
pub const WINDOW_BITS: u64 = 1024;
const WORDS: usize = (WINDOW_BITS / 64) as usize;

/// Sliding window over the counters of one session: each number is accepted once;
/// numbers more than [`WINDOW_BITS`] − 1 below the highest accepted are refused as too old
/// (they cannot be told apart from replays).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayWindow {
    /// Highest accepted counter, `None` before the first.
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

    /// Highest accepted counter.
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashSet;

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
}
