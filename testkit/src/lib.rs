//! Fixtures shared by Yonder's tests (a dev-dependency only; nothing here ships).
//!
//! [`CountingAllocator`] is the one counting global allocator: a test binary installs it and
//! [`counted`] proves that a code path allocates nothing (or exactly what a dependency is
//! pinned to allocate). The counters are per thread, so the tests of one binary can run in
//! parallel without seeing each other's allocations.
//!
//! ```
//! #[global_allocator]
//! static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;
//!
//! let mut v = Vec::<u8>::with_capacity(16);
//! let ((), n) = testkit::counted(|| v.push(1));
//! assert_eq!(n, 0);
//! ```
//!
//! This crate must never be a normal dependency of a shipped crate: installing the allocator
//! is a test binary's decision.
//!
//! The allocator is the one place in the workspace's tests that needs `unsafe` (implementing
//! `GlobalAlloc` is unsafe by definition); every method forwards to the system allocator with
//! the caller's arguments unchanged and only bumps const-initialised thread-local counters,
//! which themselves never allocate.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

/// A global allocator that forwards to [`System`] and counts, per thread, every allocation
/// and reallocation and the largest size requested. Install it in a test binary with
/// `#[global_allocator] static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;`.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static LARGEST_BYTES: Cell<u64> = const { Cell::new(0) };
}

/// Set by the first allocation through [`CountingAllocator`]: without it installed every count
/// would be zero and a test asserting zero could not fail.
static INSTALLED: AtomicBool = AtomicBool::new(false);

fn note(size: usize) {
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
    // `try_with`: allocations during thread teardown must not panic.
    let _ = ALLOCATIONS.try_with(|a| a.set(a.get() + 1));
    let _ = LARGEST_BYTES.try_with(|m| m.set(m.get().max(size as u64)));
}

// SAFETY: every method forwards to the system allocator with the caller's arguments unchanged,
// so `System` upholds `GlobalAlloc`'s contract; `note` touches only an atomic flag and
// const-initialised thread-local Cells, which never allocate (no recursion into the allocator).
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract; forwarded unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` through this allocator with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: as for `dealloc`; the caller upholds `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// What [`measure`] saw the calling thread allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Allocations {
    /// Allocations and reallocations.
    pub count: u64,
    /// The largest size requested by any of them, in bytes (0 if none).
    pub largest_bytes: u64,
}

/// Allocations (and reallocations) made by the calling thread so far.
///
/// # Panics
/// If [`CountingAllocator`] is not the global allocator.
pub fn allocations() -> u64 {
    assert_installed();
    ALLOCATIONS.with(Cell::get)
}

/// Runs `f` and returns its result with the number of allocations the calling thread made
/// meanwhile.
///
/// # Panics
/// If [`CountingAllocator`] is not the global allocator.
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let (r, a) = measure(f);
    (r, a.count)
}

/// Runs `f` and returns its result with what the calling thread allocated meanwhile: how
/// often, and the largest size.
///
/// # Panics
/// If [`CountingAllocator`] is not the global allocator.
pub fn measure<R>(f: impl FnOnce() -> R) -> (R, Allocations) {
    assert_installed();
    let before = ALLOCATIONS.with(Cell::get);
    let outer_largest = LARGEST_BYTES.with(|m| m.replace(0));
    let r = f();
    let count = ALLOCATIONS.with(Cell::get) - before;
    let largest_bytes = LARGEST_BYTES.with(|m| m.replace(m.get().max(outer_largest)));
    (
        r,
        Allocations {
            count,
            largest_bytes,
        },
    )
}

fn assert_installed() {
    assert!(
        INSTALLED.load(Ordering::Relaxed),
        "testkit::CountingAllocator is not the global allocator: add `#[global_allocator] \
         static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;` to the \
         test binary, or every count is zero"
    );
}
