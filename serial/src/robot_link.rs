//! The RF link between the robot PC and the robot (19 200 bps, 8N1): wheel velocity setpoints
//! for the robot's two LM629 motion controllers, Stop and KeepAlive down; encoder counts, IR
//! ranges and status up. Also the exact conversion between cm/s and the LM629's native velocity
//! unit. Byte layouts: `docs/serial-protocols.md`.
//!
//! Pure code: no I/O, no clock, no allocation.

use crate::frame::{
    FrameError, MAX_PAYLOAD_LEN, PayloadReader, PayloadWriter, WireMessage, type_byte,
};
/// The LM629 velocity unit and its exact conversion from cm/s (`[acquisition.scale]` in the
/// configuration).
pub use crate::lm629::{ConversionError, LM629_VELOCITY_MAX, Lm629Scale, Lm629Velocity};
use serde::Serialize;
use teleop::kinematics::WheelSpeeds;

/// Host → robot: set both wheel velocities.
pub const TYPE_SETPOINT: u8 = type_byte(0x1);
/// Host → robot: stop both wheels now and hold until the next setpoint.
pub const TYPE_STOP: u8 = type_byte(0x2);
/// Host → robot: keep the current setpoints, reset the robot's watchdog.
pub const TYPE_KEEPALIVE: u8 = type_byte(0x3);
/// Robot → host: encoder counts, IR ranges, status.
pub const TYPE_TELEMETRY: u8 = type_byte(0x8);

pub const SETPOINT_PAYLOAD_LEN: usize = 8;
pub const TELEMETRY_PAYLOAD_LEN: usize = 21;
/// Number of IR range sensors (spec §9.1, N_s = 5).
pub const RANGE_COUNT: usize = 5;
/// A range reading meaning "no reading" (sensor fault or not fitted).
pub const RANGE_NONE: u16 = 0xFFFF;

/// Both wheel setpoints.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct WheelSetpoint {
    pub left: Lm629Velocity,
    pub right: Lm629Velocity,
}

impl WheelSetpoint {
    pub const ZERO: WheelSetpoint = WheelSetpoint {
        left: Lm629Velocity(0),
        right: Lm629Velocity(0),
    };

    pub fn from_wheel_speeds(
        scale: &Lm629Scale,
        speeds: WheelSpeeds,
    ) -> Result<Self, ConversionError> {
        Ok(Self {
            left: scale.velocity_from_cm_s(speeds.left_cm_s)?,
            right: scale.velocity_from_cm_s(speeds.right_cm_s)?,
        })
    }

    pub fn to_wheel_speeds(&self, scale: &Lm629Scale) -> WheelSpeeds {
        WheelSpeeds {
            left_cm_s: scale.cm_s_from_velocity(self.left),
            right_cm_s: scale.cm_s_from_velocity(self.right),
        }
    }
}

/// Messages the robot PC sends to the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostToRobot {
    /// Run both wheels at these velocities until the next message; resets the watchdog.
    Setpoint(WheelSetpoint),
    /// Stop both wheels and hold them stopped until the next `Setpoint`; resets the watchdog.
    Stop,
    /// Keep running the current setpoints; resets the watchdog.
    KeepAlive,
}

impl WireMessage for HostToRobot {
    fn type_byte(&self) -> u8 {
        match self {
            HostToRobot::Setpoint(_) => TYPE_SETPOINT,
            HostToRobot::Stop => TYPE_STOP,
            HostToRobot::KeepAlive => TYPE_KEEPALIVE,
        }
    }

    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD_LEN]) -> usize {
        let mut w = PayloadWriter::new(out);
        if let HostToRobot::Setpoint(s) = self {
            w.i32(s.left.0).i32(s.right.0);
        }
        w.len()
    }

    fn parse(type_byte: u8, payload: &[u8]) -> Result<Self, FrameError> {
        match type_byte {
            TYPE_SETPOINT => {
                let mut r = PayloadReader::exact(type_byte, payload, SETPOINT_PAYLOAD_LEN)?;
                let left = r.i32();
                let right = r.i32();
                for (field, v) in [("left", left), ("right", right)] {
                    if v.unsigned_abs() > LM629_VELOCITY_MAX.unsigned_abs() {
                        return Err(FrameError::BadValue { type_byte, field });
                    }
                }
                Ok(HostToRobot::Setpoint(WheelSetpoint {
                    left: Lm629Velocity(left),
                    right: Lm629Velocity(right),
                }))
            }
            TYPE_STOP => {
                PayloadReader::exact(type_byte, payload, 0)?;
                Ok(HostToRobot::Stop)
            }
            TYPE_KEEPALIVE => {
                PayloadReader::exact(type_byte, payload, 0)?;
                Ok(HostToRobot::KeepAlive)
            }
            _ => Err(FrameError::UnknownType { type_byte }),
        }
    }
}

/// The robot's status byte. Bits 5–7 are reserved: sent as 0, ignored on receipt.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RobotStatus(pub u8);

impl RobotStatus {
    /// The LM629s are driving (a setpoint is active).
    pub const MOTORS_ENABLED: u8 = 0x01;
    /// The firmware watchdog stopped the motors: no valid setpoint or keep-alive for its
    /// timeout. Cleared by the next setpoint.
    pub const WATCHDOG_STOPPED: u8 = 0x02;
    /// Battery below its threshold.
    pub const LOW_BATTERY: u8 = 0x04;
    /// A Stop command holds the motors stopped. Cleared by the next setpoint.
    pub const STOP_LATCHED: u8 = 0x08;
    /// An LM629 reported an excessive position error (its status bit 5) since the last
    /// telemetry.
    pub const MOTION_ERROR: u8 = 0x10;

    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }

    pub fn with(self, bit: u8, on: bool) -> Self {
        if on {
            Self(self.0 | bit)
        } else {
            Self(self.0 & !bit)
        }
    }
}

/// One telemetry frame from the robot, sent every control period.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RobotTelemetry {
    pub status: RobotStatus,
    /// Sequence number of the last valid host frame the robot accepted: lets the host measure
    /// uplink loss and which setpoint is running.
    pub ack_seq: u16,
    /// Cumulative LM629 position register of the left wheel (counts, wraps at 32 bits).
    pub encoder_left_counts: i32,
    /// Cumulative LM629 position register of the right wheel.
    pub encoder_right_counts: i32,
    /// IR ranges in units of 0.1 mm (0.01 cm), sensor m = −2 … 2 (axis at m·30°, index 0 is
    /// the rightmost, −60°). 4000 = D_max = 40 cm means nothing detected; [`RANGE_NONE`] means
    /// no reading.
    pub ranges_0p1mm: [u16; RANGE_COUNT],
}

impl RobotTelemetry {
    /// Range of sensor `i` in cm, `None` for [`RANGE_NONE`].
    pub fn range_cm(&self, i: usize) -> Option<f64> {
        let r = *self.ranges_0p1mm.get(i)?;
        (r != RANGE_NONE).then(|| f64::from(r) / 100.0)
    }

    /// A range in cm as sent: rounded to 0.01 cm, clamped to 0..=655.34 cm, non-finite as
    /// [`RANGE_NONE`].
    pub fn range_0p1mm_from_cm(range_cm: f64) -> u16 {
        if !range_cm.is_finite() {
            return RANGE_NONE;
        }
        // Clamped below RANGE_NONE, so the cast is exact.
        (range_cm * 100.0)
            .round()
            .clamp(0.0, f64::from(RANGE_NONE - 1)) as u16
    }
}

/// Messages the robot sends to the robot PC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RobotToHost {
    Telemetry(RobotTelemetry),
}

impl WireMessage for RobotToHost {
    fn type_byte(&self) -> u8 {
        match self {
            RobotToHost::Telemetry(_) => TYPE_TELEMETRY,
        }
    }

    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD_LEN]) -> usize {
        let mut w = PayloadWriter::new(out);
        let RobotToHost::Telemetry(t) = self;
        w.u8(t.status.0)
            .u16(t.ack_seq)
            .i32(t.encoder_left_counts)
            .i32(t.encoder_right_counts);
        for r in t.ranges_0p1mm {
            w.u16(r);
        }
        w.len()
    }

    fn parse(type_byte: u8, payload: &[u8]) -> Result<Self, FrameError> {
        if type_byte != TYPE_TELEMETRY {
            return Err(FrameError::UnknownType { type_byte });
        }
        let mut r = PayloadReader::exact(type_byte, payload, TELEMETRY_PAYLOAD_LEN)?;
        let status = RobotStatus(r.u8());
        let ack_seq = r.u16();
        let encoder_left_counts = r.i32();
        let encoder_right_counts = r.i32();
        let mut ranges_0p1mm = [0u16; RANGE_COUNT];
        for x in &mut ranges_0p1mm {
            *x = r.u16();
        }
        Ok(RobotToHost::Telemetry(RobotTelemetry {
            status,
            ack_seq,
            encoder_left_counts,
            encoder_right_counts,
            ranges_0p1mm,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameDecoder, MAX_ENCODED_LEN, encode_frame, hex};
    use proptest::prelude::*;

    fn enc<M: WireMessage>(m: &M, seq: u16) -> String {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = m.encode(seq, &mut out);
        assert_eq!(n, m.encoded_len());
        hex(&out[..n])
    }

    fn sample_telemetry() -> RobotTelemetry {
        RobotTelemetry {
            status: RobotStatus(RobotStatus::MOTORS_ENABLED | RobotStatus::LOW_BATTERY),
            ack_seq: 0x1234,
            encoder_left_counts: 100_000,
            encoder_right_counts: -2,
            ranges_0p1mm: [4000, 1234, 0, 250, RANGE_NONE],
        }
    }

    proptest! {
        /// Any setpoint round-trips through the wire.
        #[test]
        fn setpoint_wire_roundtrip(
            l in -LM629_VELOCITY_MAX..=LM629_VELOCITY_MAX,
            r in -LM629_VELOCITY_MAX..=LM629_VELOCITY_MAX,
            seq in any::<u16>(),
        ) {
            let m = HostToRobot::Setpoint(WheelSetpoint { left: Lm629Velocity(l), right: Lm629Velocity(r) });
            let mut out = [0u8; MAX_ENCODED_LEN];
            let n = m.encode(seq, &mut out);
            let d = HostToRobot::decode(&out[..n]).unwrap();
            prop_assert_eq!((d.seq, d.msg), (seq, m));
        }

        /// Any telemetry round-trips through the wire.
        #[test]
        fn telemetry_wire_roundtrip(
            status in any::<u8>(), ack in any::<u16>(), el in any::<i32>(), er in any::<i32>(),
            ranges in any::<[u16; 5]>(), seq in any::<u16>(),
        ) {
            let m = RobotToHost::Telemetry(RobotTelemetry {
                status: RobotStatus(status), ack_seq: ack, encoder_left_counts: el,
                encoder_right_counts: er, ranges_0p1mm: ranges,
            });
            let mut out = [0u8; MAX_ENCODED_LEN];
            let n = m.encode(seq, &mut out);
            let d = RobotToHost::decode(&out[..n]).unwrap();
            prop_assert_eq!((d.seq, d.msg), (seq, m));
        }
    }

    // Golden frames: computed independently of this code (Python CRC-16/CCITT-FALSE and COBS)
    // and pinned here so that a change to the wire format cannot pass unnoticed.

    #[test]
    fn golden_setpoint() {
        let s = Lm629Scale::default();
        let m = HostToRobot::Setpoint(WheelSetpoint {
            left: s.velocity_from_cm_s(20.0).unwrap(),
            right: s.velocity_from_cm_s(-10.0).unwrap(),
        });
        assert_eq!(
            enc(&m, 0x0102),
            "00 04 11 01 02 0a 1a 7b bf ff f2 c2 21 84 8e 00"
        );
    }

    #[test]
    fn golden_stop() {
        assert_eq!(enc(&HostToRobot::Stop, 7), "00 02 12 04 07 6e 87 00");
    }

    #[test]
    fn golden_keepalive() {
        assert_eq!(
            enc(&HostToRobot::KeepAlive, 0xFFFF),
            "00 06 13 ff ff 34 5f 00"
        );
    }

    #[test]
    fn golden_telemetry() {
        assert_eq!(
            enc(&RobotToHost::Telemetry(sample_telemetry()), 0x00FE),
            "00 02 18 05 fe 05 12 34 0c 01 86 a0 ff ff ff fe 0f a0 04 d2 01 01 06 fa ff ff 75 9e 00"
        );
    }

    #[test]
    fn setpoint_over_lm629_limit_is_bad_value() {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let mut payload = [0u8; 8];
        payload[..4].copy_from_slice(&0x4000_0000i32.to_be_bytes());
        let n = encode_frame(TYPE_SETPOINT, 1, &payload, &mut out);
        let mut d = FrameDecoder::<HostToRobot>::new();
        let mut got = Vec::new();
        d.push(&out[..n], |r| got.push(r));
        assert_eq!(
            got,
            vec![Err(FrameError::BadValue {
                type_byte: TYPE_SETPOINT,
                field: "left"
            })]
        );
        assert_eq!(d.stats().bad_value, 1);
    }

    #[test]
    fn stop_with_payload_is_bad_length() {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = encode_frame(TYPE_STOP, 1, &[1], &mut out);
        assert_eq!(
            HostToRobot::decode(&out[..n]),
            Err(FrameError::BadLength {
                type_byte: TYPE_STOP,
                len: 1,
                expected: 0
            })
        );
    }

    #[test]
    fn telemetry_on_host_decoder_is_unknown_type() {
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = RobotToHost::Telemetry(sample_telemetry()).encode(1, &mut out);
        assert_eq!(
            HostToRobot::decode(&out[..n]),
            Err(FrameError::UnknownType {
                type_byte: TYPE_TELEMETRY
            })
        );
    }

    #[test]
    fn range_conversion_rounds_clamps_and_marks_none() {
        assert_eq!(RobotTelemetry::range_0p1mm_from_cm(12.345), 1235);
        assert_eq!(RobotTelemetry::range_0p1mm_from_cm(-1.0), 0);
        assert_eq!(RobotTelemetry::range_0p1mm_from_cm(1e9), RANGE_NONE - 1);
        assert_eq!(RobotTelemetry::range_0p1mm_from_cm(f64::NAN), RANGE_NONE);
        let t = sample_telemetry();
        assert_eq!(t.range_cm(0), Some(40.0));
        assert_eq!(t.range_cm(4), None);
        assert_eq!(t.range_cm(9), None);
    }

    #[test]
    fn status_bits_set_and_clear() {
        let s = RobotStatus::default()
            .with(RobotStatus::WATCHDOG_STOPPED, true)
            .with(RobotStatus::MOTORS_ENABLED, true)
            .with(RobotStatus::MOTORS_ENABLED, false);
        assert_eq!(s, RobotStatus(0x02));
        assert!(s.has(RobotStatus::WATCHDOG_STOPPED));
    }
}
