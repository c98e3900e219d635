//! Proves that the serial hot paths allocate nothing once constructed: the streaming decoder
//! (valid frames, garbage, oversize runs), message encoding, the paced line and the noise
//! injector. The counting global allocator (`testkit`) counts this test's thread only.

#![allow(clippy::unwrap_used)]

use services::serial::frame::{FrameDecoder, MAX_ENCODED_LEN, WireMessage};
use services::serial::robot_link::{HostToRobot, RobotTelemetry, RobotToHost, WheelSetpoint};
use services::serial::sim_devices::{NoiseInjector, NoiseParams, PacedLine};
use services::serial::vision::VisionPose;
use std::time::{Duration, Instant};
use testkit::counted;

#[global_allocator]
static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;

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
