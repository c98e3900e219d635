//! The serial link from the vision PC (57 600 bps, 8N1): one pose frame per camera frame
//! (30 frames/s), in fixed point. Byte layout: `docs/serial-protocols.md`.
//!
//! Pure code: no I/O, no clock, no allocation.

use crate::frame::{
    FrameError, MAX_PAYLOAD_LEN, PayloadReader, PayloadWriter, WireMessage, type_byte,
};
use teleop::kinematics::{Pose, wrap_angle};

/// Vision → host: the robot's posture in one camera frame.
pub const TYPE_POSE: u8 = type_byte(0xA);
pub const POSE_PAYLOAD_LEN: usize = 17;
/// θ limit in 1e-4 rad: round(π · 10⁴). Larger magnitudes are rejected as `BadValue`.
pub const THETA_MAX_0P1MRAD: i16 = 31_416;
/// Quality is a percentage.
pub const QUALITY_MAX: u8 = 100;

/// Why a posture cannot be put on the wire.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PoseEncodeError {
    /// A coordinate or the latency is NaN or infinite.
    #[error("pose field `{0}` is not finite")]
    NotFinite(&'static str),
    /// A coordinate does not fit 32 bits of 0.1 mm (±214 km), or the latency 16 bits of 0.1 ms.
    #[error("pose field `{0}` out of range")]
    OutOfRange(&'static str),
    /// Quality above 100.
    #[error("quality {0} exceeds 100")]
    Quality(u8),
}

/// One pose frame, in wire units. The camera's resolution is ±1 cm (§12); 0.1 mm and 1e-4 rad
/// keep quantisation far below it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct VisionPose {
    /// Camera frame number; consecutive camera frames differ by one even when the robot was not
    /// found (then no pose frame is sent, and the receiver sees the jump).
    pub frame: u32,
    /// x in the world frame (§0.3: right-handed, x right, y up), 0.1 mm units.
    pub x_0p1mm: i32,
    /// y in the world frame, 0.1 mm units.
    pub y_0p1mm: i32,
    /// θ counter-clockwise from +x, wrapped to (−π, π], 1e-4 rad units.
    pub theta_0p1mrad: i16,
    /// Detection quality 0..=100 (0: a guess, 100: a clean detection).
    pub quality: u8,
    /// Time from the exposure to the first byte of this frame on the wire, 0.1 ms units, so the
    /// host can date the capture.
    pub latency_0p1ms: u16,
}

impl VisionPose {
    /// Quantises a posture (cm, rad) and a capture latency (s). θ is wrapped first.
    pub fn from_pose(
        pose: Pose,
        frame: u32,
        quality: u8,
        latency_s: f64,
    ) -> Result<Self, PoseEncodeError> {
        if quality > QUALITY_MAX {
            return Err(PoseEncodeError::Quality(quality));
        }
        let coord = |v: f64, name: &'static str| -> Result<i32, PoseEncodeError> {
            if !v.is_finite() {
                return Err(PoseEncodeError::NotFinite(name));
            }
            let q = (v * 100.0).round();
            if q.abs() > f64::from(i32::MAX) {
                return Err(PoseEncodeError::OutOfRange(name));
            }
            Ok(q as i32)
        };
        if !pose.theta.is_finite() {
            return Err(PoseEncodeError::NotFinite("theta"));
        }
        if !latency_s.is_finite() {
            return Err(PoseEncodeError::NotFinite("latency"));
        }
        let latency = (latency_s * 1e4).round();
        if !(0.0..=f64::from(u16::MAX)).contains(&latency) {
            return Err(PoseEncodeError::OutOfRange("latency"));
        }
        // wrap_angle gives (−π, π], so the rounded value is within ±31 416.
        let theta = (wrap_angle(pose.theta) * 1e4).round() as i16;
        Ok(Self {
            frame,
            x_0p1mm: coord(pose.x, "x")?,
            y_0p1mm: coord(pose.y, "y")?,
            theta_0p1mrad: theta,
            quality,
            latency_0p1ms: latency as u16,
        })
    }

    /// The posture in cm and rad.
    pub fn pose(&self) -> Pose {
        Pose {
            x: f64::from(self.x_0p1mm) / 100.0,
            y: f64::from(self.y_0p1mm) / 100.0,
            theta: wrap_angle(f64::from(self.theta_0p1mrad) / 1e4),
        }
    }

    pub fn latency_s(&self) -> f64 {
        f64::from(self.latency_0p1ms) / 1e4
    }
}

impl WireMessage for VisionPose {
    fn type_byte(&self) -> u8 {
        TYPE_POSE
    }

    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD_LEN]) -> usize {
        let mut w = PayloadWriter::new(out);
        w.u32(self.frame)
            .i32(self.x_0p1mm)
            .i32(self.y_0p1mm)
            .i16(self.theta_0p1mrad)
            .u8(self.quality)
            .u16(self.latency_0p1ms);
        w.len()
    }

    fn parse(type_byte: u8, payload: &[u8]) -> Result<Self, FrameError> {
        if type_byte != TYPE_POSE {
            return Err(FrameError::UnknownType { type_byte });
        }
        let mut r = PayloadReader::exact(type_byte, payload, POSE_PAYLOAD_LEN)?;
        let p = VisionPose {
            frame: r.u32(),
            x_0p1mm: r.i32(),
            y_0p1mm: r.i32(),
            theta_0p1mrad: r.i16(),
            quality: r.u8(),
            latency_0p1ms: r.u16(),
        };
        if p.theta_0p1mrad.unsigned_abs() > THETA_MAX_0P1MRAD.unsigned_abs() {
            return Err(FrameError::BadValue {
                type_byte,
                field: "theta",
            });
        }
        if p.quality > QUALITY_MAX {
            return Err(FrameError::BadValue {
                type_byte,
                field: "quality",
            });
        }
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{MAX_ENCODED_LEN, encode_frame, hex};
    use proptest::prelude::*;

    fn sample() -> VisionPose {
        VisionPose::from_pose(
            Pose {
                x: 65.0,
                y: -12.34,
                theta: -std::f64::consts::FRAC_PI_2,
            },
            0x0102_0304,
            87,
            0.0125,
        )
        .unwrap()
    }

    #[test]
    fn from_pose_quantises() {
        let p = sample();
        assert_eq!(
            (
                p.x_0p1mm,
                p.y_0p1mm,
                p.theta_0p1mrad,
                p.quality,
                p.latency_0p1ms
            ),
            (6500, -1234, -15708, 87, 125)
        );
        let back = p.pose();
        assert!((back.x - 65.0).abs() < 1e-12 && (back.y + 12.34).abs() < 1e-12);
        assert!((back.theta + std::f64::consts::FRAC_PI_2).abs() < 1e-4);
        assert!((p.latency_s() - 0.0125).abs() < 1e-12);
    }

    #[test]
    fn golden_pose() {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = sample().encode(0x0A0B, &mut out);
        // Computed independently (Python CRC-16/CCITT-FALSE and COBS).
        assert_eq!(
            hex(&out[..n]),
            "00 08 1a 0a 0b 01 02 03 04 01 0a 19 64 ff ff fb 2e c2 a4 57 04 7d 14 92 00"
        );
        assert_eq!(n, sample().encoded_len());
    }

    #[test]
    fn from_pose_wraps_theta_and_rejects_bad_fields() {
        let p = VisionPose::from_pose(
            Pose {
                x: 0.0,
                y: 0.0,
                theta: 3.0 * std::f64::consts::PI,
            },
            0,
            0,
            0.0,
        )
        .unwrap();
        assert_eq!(p.theta_0p1mrad, THETA_MAX_0P1MRAD);
        let nan = Pose {
            x: f64::NAN,
            y: 0.0,
            theta: 0.0,
        };
        assert_eq!(
            VisionPose::from_pose(nan, 0, 0, 0.0),
            Err(PoseEncodeError::NotFinite("x"))
        );
        let far = Pose {
            x: 0.0,
            y: 1e9,
            theta: 0.0,
        };
        assert_eq!(
            VisionPose::from_pose(far, 0, 0, 0.0),
            Err(PoseEncodeError::OutOfRange("y"))
        );
        let ok = Pose {
            x: 0.0,
            y: 0.0,
            theta: 0.0,
        };
        assert_eq!(
            VisionPose::from_pose(ok, 0, 101, 0.0),
            Err(PoseEncodeError::Quality(101))
        );
        assert_eq!(
            VisionPose::from_pose(ok, 0, 0, 7.0),
            Err(PoseEncodeError::OutOfRange("latency"))
        );
    }

    #[test]
    fn quality_over_100_on_wire_is_bad_value() {
        let mut bad = sample();
        bad.quality = 101;
        let mut payload = [0u8; MAX_PAYLOAD_LEN];
        let len = bad.write_payload(&mut payload);
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = encode_frame(TYPE_POSE, 1, &payload[..len], &mut out);
        assert_eq!(
            VisionPose::decode(&out[..n]),
            Err(FrameError::BadValue {
                type_byte: TYPE_POSE,
                field: "quality"
            })
        );
    }

    #[test]
    fn theta_over_pi_on_wire_is_bad_value() {
        let mut bad = sample();
        bad.theta_0p1mrad = -31_417;
        let mut payload = [0u8; MAX_PAYLOAD_LEN];
        let len = bad.write_payload(&mut payload);
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = encode_frame(TYPE_POSE, 1, &payload[..len], &mut out);
        assert_eq!(
            VisionPose::decode(&out[..n]),
            Err(FrameError::BadValue {
                type_byte: TYPE_POSE,
                field: "theta"
            })
        );
    }

    proptest! {
        /// Every valid pose frame round-trips through the wire.
        #[test]
        fn pose_wire_roundtrip(
            frame in any::<u32>(), x in any::<i32>(), y in any::<i32>(),
            theta in -THETA_MAX_0P1MRAD..=THETA_MAX_0P1MRAD, quality in 0u8..=100,
            latency in any::<u16>(), seq in any::<u16>(),
        ) {
            let m = VisionPose { frame, x_0p1mm: x, y_0p1mm: y, theta_0p1mrad: theta, quality, latency_0p1ms: latency };
            let mut out = [0u8; MAX_ENCODED_LEN];
            let n = m.encode(seq, &mut out);
            let d = VisionPose::decode(&out[..n]).unwrap();
            prop_assert_eq!((d.seq, d.msg), (seq, m));
        }

        /// Quantisation error of a posture is at most half a unit (0.05 mm, 0.05 mrad).
        #[test]
        fn from_pose_error_within_half_unit(
            x in -500.0f64..500.0, y in -500.0f64..500.0, theta in -3.1f64..3.1,
        ) {
            let p = VisionPose::from_pose(Pose { x, y, theta }, 0, 100, 0.0).unwrap().pose();
            prop_assert!((p.x - x).abs() <= 0.005 + 1e-9);
            prop_assert!((p.y - y).abs() <= 0.005 + 1e-9);
            prop_assert!((p.theta - theta).abs() <= 0.5e-4 + 1e-9);
        }
    }
}
