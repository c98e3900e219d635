//! Helpers for the services' unit tests: a lock for CPU-heavy tests and a counting global
//! allocator.

/// Held by tests that load the CPU for a while, and by the link-emulator tests that measure
/// timing, so that the two never run at the same time on the 2-core build machine.
pub(crate) static CPU_HEAVY_TEST: std::sync::Mutex<()> = std::sync::Mutex::new(());

// The counting global allocator, so a unit test can prove that a code path allocates nothing
// (`testkit::counted`).
#[global_allocator]
static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;
