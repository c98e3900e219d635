//! The check behind the `serial_frames` fuzz target (`serial/fuzz/`, cargo-fuzz) and the
//! services' hostile-input test (`services/tests/hostile_input.rs`), kept here so that both
//! run the same code on arbitrary bytes from a noisy line or a hostile device.
//!
//! A violated property panics, like any other bug, so the fuzzer and the test see one kind of
//! failure. This module allocates (it records what it saw to compare two decodings); no
//! device code calls it.

use crate::frame::{
    DELIMITER, Decoded, FrameDecoder, FrameError, MAX_BODY_LEN, MAX_ENCODED_LEN, WireMessage,
};
use crate::robot_link::{
    HostToRobot, Lm629Scale, Lm629Velocity, RANGE_COUNT, RobotStatus, RobotTelemetry, RobotToHost,
    WheelSetpoint,
};
use crate::vision::VisionPose;
use std::fmt::Debug;

/// The frame layer and all three protocols on `data` as a received byte stream: the host's
/// decoders of the robot's telemetry and the vision PC's poses, and the robot's decoder of the
/// host's setpoints. Returns how many frames the three decoders accepted in all.
///
/// Properties, for each protocol: the decoder never panics; fed byte by byte or in chunks it
/// reports the same frames; every accepted frame re-encodes to exactly the bytes between the
/// two delimiters it was read from (so it passed its CRC and is canonical), and the one-frame
/// `decode` agrees with the stream on every segment, accepted or not; the counters add up;
/// after any garbage, one valid frame is received intact (resynchronisation); an accepted
/// frame converts to finite physical values (a posture with |θ| ≤ π, ranges ≥ 0 cm, wheel
/// speeds), so whatever a service builds from them is finite too.
pub fn frames(data: &[u8]) -> usize {
    let scale = Lm629Scale::default();
    let robot = frame_stream(
        data,
        RobotToHost::Telemetry(RobotTelemetry {
            status: RobotStatus(RobotStatus::MOTORS_ENABLED),
            ack_seq: 7,
            encoder_left_counts: -5,
            encoder_right_counts: 1 << 20,
            ranges_0p1mm: [4000, 0, 1234, u16::MAX, 1],
        }),
        |RobotToHost::Telemetry(t)| {
            for i in 0..RANGE_COUNT {
                if let Some(cm) = t.range_cm(i) {
                    assert!(cm.is_finite() && cm >= 0.0, "range {i}: {cm} cm");
                }
            }
            let travel = scale.travel_cm(t.encoder_left_counts, t.encoder_right_counts);
            assert!(travel.is_finite(), "encoder travel {travel} cm");
        },
    );
    let vision = frame_stream(
        data,
        VisionPose {
            frame: 9,
            x_0p1mm: -1,
            y_0p1mm: 15_300,
            theta_0p1mrad: -31_416,
            quality: 100,
            latency_0p1ms: 125,
        },
        |p| {
            let pose = p.pose();
            assert!(
                pose.x.is_finite()
                    && pose.y.is_finite()
                    && pose.theta.abs() <= std::f64::consts::PI,
                "pose {pose:?} from {p:?}"
            );
            assert!(p.latency_s().is_finite(), "latency of {p:?}");
        },
    );
    let host = frame_stream(
        data,
        HostToRobot::Setpoint(WheelSetpoint {
            left: Lm629Velocity(-1),
            right: Lm629Velocity(0x3FFF_FFFF),
        }),
        |m| {
            if let HostToRobot::Setpoint(s) = m {
                let w = s.to_wheel_speeds(&scale);
                assert!(
                    w.left_cm_s.is_finite() && w.right_cm_s.is_finite(),
                    "speeds {w:?}"
                );
            }
        },
    );
    robot + vision + host
}

type FrameResult<M> = Result<Decoded<M>, FrameError>;

/// The properties of [`frames`] for one protocol; returns the frames accepted.
fn frame_stream<M: WireMessage + PartialEq + Debug + Copy>(
    data: &[u8],
    resync_probe: M,
    mut convert: impl FnMut(&M),
) -> usize {
    let mut dec = FrameDecoder::<M>::new();
    let mut events: Vec<FrameResult<M>> = Vec::new();
    let mut segment_start = 0;
    for (i, &b) in data.iter().enumerate() {
        let Some(r) = dec.push_byte(b) else {
            if b == DELIMITER {
                segment_start = i + 1;
            }
            continue;
        };
        if b != DELIMITER {
            assert_eq!(
                r,
                Err(FrameError::Oversize),
                "a frame ended without delimiter"
            );
            assert_eq!(i - segment_start, MAX_BODY_LEN, "oversize too early");
        } else {
            let segment = &data[segment_start..i];
            assert_eq!(M::decode(segment), r, "one-frame decode disagrees");
            if let Ok(f) = &r {
                let mut out = [0u8; MAX_ENCODED_LEN];
                let n = f.msg.encode(f.seq, &mut out);
                assert_eq!(&out[1..n - 1], segment, "accepted frame is not canonical");
                convert(&f.msg);
            }
            segment_start = i + 1;
        }
        events.push(r);
    }
    let ok = events.iter().filter(|r| r.is_ok()).count();
    let s = *dec.stats();
    assert_eq!(s.bytes, data.len() as u64);
    assert_eq!(s.frames_ok, ok as u64);
    assert_eq!(s.frames_ok + s.errors(), events.len() as u64);

    // The same stream in chunks of 1..=16 bytes gives the same frames and counters.
    let chunk = 1 + usize::from(data.first().copied().unwrap_or(0) % 16);
    let mut chunked = FrameDecoder::<M>::new();
    let mut again = Vec::with_capacity(events.len());
    for c in data.chunks(chunk) {
        chunked.push(c, |r| again.push(r));
    }
    assert_eq!(again, events, "chunking of {chunk} changed the frames");
    assert_eq!(chunked.stats(), dec.stats());

    // Resynchronisation: whatever came before, the next whole frame is received.
    let mut frame = [0u8; MAX_ENCODED_LEN];
    let n = resync_probe.encode(0x5A5A, &mut frame);
    let mut last = None;
    dec.push(&frame[..n], |r| last = Some(r));
    assert_eq!(
        last,
        Some(Ok(Decoded {
            seq: 0x5A5A,
            msg: resync_probe
        })),
        "no resync after the input"
    );
    ok
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Valid frames of every protocol, back to back and after garbage, are counted; garbage
    /// alone is not.
    #[test]
    fn frames_counts_what_the_decoders_accept() {
        let mut stream = vec![0x13, 0x37, 0xFF];
        let mut buf = [0u8; MAX_ENCODED_LEN];
        let n = VisionPose::default().encode(1, &mut buf);
        stream.extend_from_slice(&buf[..n]);
        let n = HostToRobot::Stop.encode(2, &mut buf);
        stream.extend_from_slice(&buf[..n]);
        assert_eq!(frames(&stream), 2);
        assert_eq!(frames(&[0x42; 300]), 0);
        assert_eq!(frames(&[]), 0);
    }
}
