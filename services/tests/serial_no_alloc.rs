//! Proves that the serial hot paths allocate nothing once constructed: the streaming decoder
//! (valid frames, garbage, oversize runs), message encoding, the paced line and the noise
//! injector. A counting global allocator counts allocations made by this test's thread only.

#![allow(clippy::unwrap_used)]

use services::serial::frame::{FrameDecoder, MAX_ENCODED_LEN, WireMessage};
use services::serial::robot_link::{HostToRobot, RobotTelemetry, RobotToHost, WheelSetpoint};
use services::serial::sim_devices::{NoiseInjector, NoiseParams, PacedLine};
use services::serial::vision::VisionPose;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards every call unchanged to the system allocator; it only adds a counter.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: the caller upholds `alloc`'s contract, which we pass on as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout, via `alloc` above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn counted<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (r, ALLOCATIONS.load(Ordering::Relaxed) - before)
}

#[test]
fn serial_hot_paths_allocate_nothing() {
    // The counter itself works (otherwise a zero below would prove nothing).
    let (v, n) = counted(|| Vec::<u8>::with_capacity(8));
    assert!(n >= 1 && v.capacity() >= 8);

    // Set-up may allocate: the stream, the decoder, the line's queue, the noise generator.
    let mut stream = Vec::with_capacity(200_000);
    let mut out = [0u8; MAX_ENCODED_LEN];
    for k in 0..2_000u16 {
        let n = VisionPose {
            frame: u32::from(k),
            x_0p1mm: i32::from(k) * 7,
            ..VisionPose::default()
        }
        .encode(k, &mut out);
        stream.extend_from_slice(&out[..n]);
        stream.extend_from_slice(&[0x13, 0x37, 0x00, 0x42]);
        if k % 100 == 0 {
            stream.extend_from_slice(&[0x55; 100]); // oversize run
        }
    }
    let mut dec = FrameDecoder::<VisionPose>::new();
    let mut line = PacedLine::new(57_600);
    let mut noise = NoiseInjector::new(&NoiseParams {
        bit_flip_prob: 1e-3,
        byte_drop_prob: 1e-3,
        burst_rate_hz: 10.0,
        ..NoiseParams::default()
    });
    let t0 = Instant::now();

    let ((ok, bad, written), allocations) = counted(|| {
        let (mut ok, mut bad) = (0u32, 0u32);
        for chunk in stream.chunks(61) {
            dec.push(chunk, |r| match r {
                Ok(_) => ok += 1,
                Err(_) => bad += 1,
            });
        }
        let mut written = 0usize;
        for k in 0..1_000u16 {
            let now = t0 + Duration::from_millis(u64::from(k) * 50);
            let frames = [
                HostToRobot::Setpoint(WheelSetpoint::ZERO).encode(k, &mut out),
                RobotToHost::Telemetry(RobotTelemetry::default()).encode(k, &mut out),
            ];
            let mut noisy = [0u8; MAX_ENCODED_LEN];
            let n = noise.corrupt(&out[..frames[1]], &mut noisy);
            let mut garbage = [0u8; 128];
            let g = noise.burst(0.05, &mut garbage);
            line.submit(&garbage[..g], now);
            line.submit(&noisy[..n], now);
            line.release_due(now + Duration::from_millis(40), |b| {
                written += b.len();
                Ok::<(), ()>(())
            })
            .unwrap();
        }
        (ok, bad, written)
    });

    assert_eq!(allocations, 0, "the hot paths allocated");
    assert_eq!(ok, 2_000);
    assert!(bad >= 2_000, "garbage between frames was rejected: {bad}");
    assert!(written > 25_000);
}
