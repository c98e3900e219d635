//! Proves what the per-tick IPC calls allocate once the ports exist: receiving, draining,
//! loop statistics and the health tick allocate nothing; each publish allocates exactly one
//! small block inside iceoryx2 0.10 (`Publisher::loan_uninit` boxes a 48-byte `Rc` for the
//! sample's shared state, freed at send; `send_copy` does the same). Our code adds nothing.
//! If iceoryx2 stops doing that, this test fails and the count below should become 0.
//!
//! Its own test binary, because it replaces the global allocator with a counting one.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use ipc_types::*;
use services::bus::{Bus, BusConfig};
use services::clock::monotonic_ns;
use services::health::{HealthConfig, HealthReporter, LoopStats};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static MAX_SIZE: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards every call to the system allocator; counting touches only atomics.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            MAX_SIZE.fetch_max(layout.size() as u64, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            MAX_SIZE.fetch_max(new_size as u64, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    ALLOCATIONS.store(0, Ordering::SeqCst);
    MAX_SIZE.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    let r = f();
    COUNTING.store(false, Ordering::SeqCst);
    (r, ALLOCATIONS.load(Ordering::SeqCst))
}

/// Removes the test's bus domain even when an assertion fails.
struct DomainGuard(BusConfig);

impl Drop for DomainGuard {
    fn drop(&mut self) {
        let _ = self.0.remove_domain();
    }
}

#[test]
fn tick_path_allocates_only_iceoryx2s_per_loan_block() {
    let guard = DomainGuard(BusConfig::isolated("noalloc"));
    let cfg = guard.0.clone();
    {
        let bus = Bus::open("noalloc", &cfg).unwrap();
        let mut pose_pub = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let mut pose_sub = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
        let mut cmd_pub = bus.publisher_on(OPERATOR_COMMAND_TOPIC).unwrap();
        let mut cmd_sub = bus.subscriber_on(OPERATOR_COMMAND_TOPIC).unwrap();
        let mut lp = LoopStats::new("main");
        let t0 = monotonic_ns();
        let mut health = HealthReporter::new(&bus, HealthConfig::default(), t0).unwrap();

        // Receive side alone, after a warm-up publish: nothing at all.
        pose_pub.publish(VisionPoseV1::default(), t0).unwrap();
        pose_sub.latest(monotonic_ns()).unwrap();
        let (_, allocs) = counted(|| {
            for _ in 0..1000 {
                assert!(pose_sub.latest(monotonic_ns()).is_none());
                cmd_sub.drain(monotonic_ns(), |_| {});
                lp.record_values(1_000, 2_000, 0);
                health
                    .tick(t0 - 1, &mut [&mut lp], &mut [&mut pose_sub])
                    .unwrap();
            }
        });
        assert_eq!(allocs, 0, "the receive path allocated {allocs} times");

        let mut tick = |k: u64, now: i64, health: &mut HealthReporter| {
            let pose = VisionPoseV1 {
                frame: k,
                ..VisionPoseV1::default()
            };
            pose_pub.publish(pose, now).unwrap();
            cmd_pub.publish(OperatorCommandV1::default(), now).unwrap();
            let got = pose_sub.latest(monotonic_ns()).unwrap();
            assert_eq!(got.frame, k);
            assert_eq!(cmd_sub.drain(monotonic_ns(), |_| {}), 1);
            lp.record_values(1_000, 2_000, 0);
            health
                .tick(
                    now,
                    &mut [&mut lp],
                    &mut [&mut pose_sub, &mut cmd_sub, &mut pose_pub, &mut cmd_pub],
                )
                .unwrap()
        };

        // Warm-up: connections are established on the first sends; the first report is due.
        for k in 0..5 {
            tick(k, t0, &mut health);
        }
        let (reports, allocs) = counted(|| {
            let mut reports = 0;
            for k in 5..2005 {
                // The last iterations are past t0 + 1 s: one report is due among them.
                let now = if k < 2000 { t0 + 1 } else { t0 + 1_000_000_000 };
                reports += usize::from(tick(k, now, &mut health));
            }
            reports
        });
        assert_eq!(reports, 1);
        // 2000 iterations × 2 publishes + 1 health report.
        let publishes = 2000 * 2 + 1;
        assert_eq!(
            allocs, publishes,
            "expected exactly one iceoryx2 loan block per publish"
        );
        assert!(
            MAX_SIZE.load(Ordering::SeqCst) <= 64,
            "an allocation larger than 64 bytes"
        );
    }
    cfg.remove_domain().unwrap();
    assert!(services::bus::shm_entries(&cfg.file_prefix()).is_empty());
}
