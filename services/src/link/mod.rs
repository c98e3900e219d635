//! The internet link between the operator PC and the robot PC: UDP datagrams in a versioned,
//! authenticated and encrypted format, replay protection, rate limits and clock
//! synchronisation (format and rationale: `docs/wire-protocol.md`).
//!
//! * [`wire`]: the datagram format; stateless `encode` / `decode`.
//! * [`keys`]: the pre-shared key file (`yonder keygen`) and [`Keys`].
//! * [`replay`]: session ids, the session policy and the replay window.
//! * [`ratelimit`]: token buckets per sender address and overall.
//! * [`stats`]: [`DropReason`] and the receive counters.
//! * [`endpoint`]: [`LinkSender`] and [`LinkReceiver`], which put the above together.
//! * [`clocksync`]: the four-stamp offset and RTT estimator.
//!
//! Everything but the key file and [`new_session_id`] is pure: no sockets, no clock reads, no
//! allocation on the per-datagram path. The gateway and the operator own the sockets and the
//! clocks and pass times in. Nothing here may ever print or log key material.

pub mod clocksync;
pub mod endpoint;
pub mod keys;
pub mod ratelimit;
pub mod replay;
pub mod stats;
pub mod wire;

pub use clocksync::{ClockSync, ClockSyncCounters, ClockSyncParams, SampleOutcome};
pub use endpoint::{LinkReceiver, LinkSender, Received, ReceiverParams};
pub use keys::{KeyFileError, Keys, generate_key, load_key_file, write_key_file};
pub use replay::{ReplayWindow, SessionGuard, SessionParams, session_id};
pub use stats::{DropReason, RxCounters};
pub use wire::{Decoded, Direction, Message, MessageType, decode, encode};

use std::time::{SystemTime, UNIX_EPOCH};

/// The wall clock in Unix milliseconds (0 if the clock is before 1970).
pub fn unix_ms_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// A fresh session id for a sender starting now: the wall clock and 16 bits from the
/// operating system's CSPRNG ([`session_id`]).
pub fn new_session_id() -> Result<u64, getrandom::Error> {
    let mut r = [0u8; 2];
    getrandom::fill(&mut r)?;
    Ok(session_id(
        unix_ms_now().min((1 << 48) - 1),
        u16::from_le_bytes(r),
    ))
}

/// Held by tests that load the CPU for a while, and by the link-emulator tests that measure
/// timing, so that the two never run at the same time on the 2-core build machine.
#[cfg(test)]
pub(crate) static CPU_HEAVY_TEST: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A global allocator that counts allocations per thread, so a test can prove that a code
/// path allocates nothing.
#[cfg(test)]
pub(crate) mod alloc_count {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    struct Counting;

    thread_local! {
        static ALLOCS: Cell<u64> = const { Cell::new(0) };
    }

    fn bump() {
        // `try_with`: allocations during thread teardown must not panic.
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    }

    // SAFETY: every method forwards to the system allocator with the caller's arguments; the
    // counter is a const-initialised thread-local Cell, which itself never allocates.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            bump();
            // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract; forwarded unchanged.
            unsafe { System.alloc(layout) }
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            bump();
            // SAFETY: as for `alloc`.
            unsafe { System.alloc_zeroed(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: `ptr` came from `System` through this allocator with this layout.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            bump();
            // SAFETY: as for `dealloc`; the caller upholds `realloc`'s contract.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    #[global_allocator]
    static GLOBAL: Counting = Counting;

    /// Allocations made by this thread so far.
    pub(crate) fn allocations() -> u64 {
        ALLOCS.with(|c| c.get())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_session_ids_follow_the_wall_clock() {
        let before = unix_ms_now();
        let s = new_session_id().unwrap();
        let after = unix_ms_now();
        let start = replay::session_start_unix_ms(s);
        assert!(
            (before..=after).contains(&start),
            "{before} {start} {after}"
        );
    }

    #[test]
    fn alloc_counter_sees_allocations() {
        let before = alloc_count::allocations();
        let v: Vec<u8> = Vec::with_capacity(10);
        assert!(alloc_count::allocations() > before);
        drop(v);
    }
}
