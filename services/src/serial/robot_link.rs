//! The RF link between the robot PC and the robot (19 200 bps, 8N1): wheel velocity setpoints
//! for the robot's two LM629 motion controllers, Stop and KeepAlive down; encoder counts, IR
//! ranges and status up. Also the exact conversion between cm/s and the LM629's native velocity
//! unit. Byte layouts: `docs/serial-protocols.md`.
//!
//! Pure code: no I/O, no clock, no allocation.

use super::frame::{
    FrameError, MAX_PAYLOAD_LEN, PayloadReader, PayloadWriter, WireMessage, type_byte,
};
use serde::{Deserialize, Serialize};
use teleop::kinematics::WheelSpeeds;
use teleop::validate::Violations;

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

/// The largest velocity magnitude an LM629 accepts: 0x3FFF_FFFF in 16.16 counts per sample
/// (LM629 datasheet, "velocity" register range).
pub const LM629_VELOCITY_MAX: i32 = 0x3FFF_FFFF;

/// A wheel velocity in the LM629's native unit: encoder counts (×4 quadrature) per controller
/// sample, as 16.16 fixed point. Negative means reverse: the firmware loads the magnitude and
/// sets the LM629's forward-direction bit from the sign.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct Lm629Velocity(pub i32);

/// Why a physical velocity cannot be sent to the LM629.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ConversionError {
    /// The value is NaN or infinite.
    #[error("velocity {0} cm/s is not finite")]
    NotFinite(f64),
    /// The magnitude exceeds what the LM629 velocity register holds.
    #[error("velocity {value_cm_s} cm/s exceeds the LM629 limit of ±{max_cm_s} cm/s")]
    OutOfRange { value_cm_s: f64, max_cm_s: f64 },
}

/// The drive train between the LM629 and the floor, from §12: 125-line encoders decoded ×4,
/// 130:1 gear, 2 cm wheel radius (Table 5.2 R). The LM629 clock is not in the thesis: 8 MHz
/// (the LM629M-8 part) is an own choice, and sets the sample time 2048 / f_clk = 256 µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct Lm629Scale {
    /// Encoder pulses per motor revolution (§12: 125).
    pub encoder_lines_per_rev: u32,
    /// Quadrature decoding factor of the LM629 (4).
    pub quadrature: u32,
    /// Motor revolutions per wheel revolution (§12: 130).
    pub gear_ratio: f64,
    /// Wheel radius R (cm, Table 5.2: 2).
    pub wheel_radius_cm: f64,
    /// LM629 clock f_clk (Hz); the sample time is 2048 / f_clk. Own choice: 8 MHz.
    pub clock_hz: f64,
}

impl Default for Lm629Scale {
    fn default() -> Self {
        Self {
            encoder_lines_per_rev: 125,
            quadrature: 4,
            gear_ratio: 130.0,
            wheel_radius_cm: 2.0,
            clock_hz: 8.0e6,
        }
    }
}

impl Lm629Scale {
    /// Encoder counts per wheel revolution: 125 × 4 × 130 = 65 000.
    pub fn counts_per_wheel_rev(&self) -> f64 {
        f64::from(self.encoder_lines_per_rev) * f64::from(self.quadrature) * self.gear_ratio
    }

    /// Counts per cm of floor travel: 65 000 / (2π · 2 cm) ≈ 5 172.54.
    pub fn counts_per_cm(&self) -> f64 {
        self.counts_per_wheel_rev() / (2.0 * std::f64::consts::PI * self.wheel_radius_cm)
    }

    /// LM629 sample time: 2048 clock cycles (256 µs at 8 MHz).
    pub fn sample_time_s(&self) -> f64 {
        2048.0 / self.clock_hz
    }

    /// Velocity register LSBs per cm/s: counts/cm × sample time × 2^16 ≈ 86 780.75.
    pub fn lsb_per_cm_s(&self) -> f64 {
        self.counts_per_cm() * self.sample_time_s() * 65536.0
    }

    /// The largest speed the LM629 register holds (≈ 12 373 cm/s with the defaults).
    pub fn max_cm_s(&self) -> f64 {
        f64::from(LM629_VELOCITY_MAX) / self.lsb_per_cm_s()
    }

    /// cm/s → LM629 velocity, rounded to the nearest LSB (error ≤ 0.5 LSB ≈ 5.8e-6 cm/s).
    pub fn velocity_from_cm_s(&self, v_cm_s: f64) -> Result<Lm629Velocity, ConversionError> {
        if !v_cm_s.is_finite() {
            return Err(ConversionError::NotFinite(v_cm_s));
        }
        let raw = (v_cm_s * self.lsb_per_cm_s()).round();
        if raw.abs() > f64::from(LM629_VELOCITY_MAX) {
            return Err(ConversionError::OutOfRange {
                value_cm_s: v_cm_s,
                max_cm_s: self.max_cm_s(),
            });
        }
        // In range by the check above, so the cast is exact.
        Ok(Lm629Velocity(raw as i32))
    }

    /// LM629 velocity → cm/s. For every in-range value, `velocity_from_cm_s` of the result
    /// gives the same value back.
    pub fn cm_s_from_velocity(&self, v: Lm629Velocity) -> f64 {
        f64::from(v.0) / self.lsb_per_cm_s()
    }

    /// Encoder counts → cm of wheel travel.
    pub fn cm_from_counts(&self, counts: i64) -> f64 {
        counts as f64 / self.counts_per_cm()
    }

    /// Travel between two readings of a cumulative 32-bit encoder register, correct across
    /// its wrap-around.
    pub fn travel_cm(&self, previous_counts: i32, current_counts: i32) -> f64 {
        self.cm_from_counts(i64::from(current_counts.wrapping_sub(previous_counts)))
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(
            prefix,
            "encoder-lines-per-rev",
            i64::from(self.encoder_lines_per_rev),
            1,
            100_000,
        );
        v.range_int(prefix, "quadrature", i64::from(self.quadrature), 1, 4);
        v.range_open_low(prefix, "gear-ratio", self.gear_ratio, 0.0, 10_000.0);
        v.range_open_low(prefix, "wheel-radius-cm", self.wheel_radius_cm, 0.0, 100.0);
        v.range(prefix, "clock-hz", self.clock_hz, 1.0e6, 8.0e6);
    }
}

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
    use super::super::frame::{FrameDecoder, MAX_ENCODED_LEN, encode_frame, hex};
    use super::*;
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

    #[test]
    fn scale_default_numbers_match_section_12() {
        let s = Lm629Scale::default();
        assert_eq!(s.counts_per_wheel_rev(), 65_000.0);
        assert!(
            (s.counts_per_cm() - 5_172.535_65).abs() < 1e-4,
            "{}",
            s.counts_per_cm()
        );
        assert_eq!(s.sample_time_s(), 256e-6);
        assert!(
            (s.lsb_per_cm_s() - 86_780.748).abs() < 1e-2,
            "{}",
            s.lsb_per_cm_s()
        );
        // §12: about 7.7 µm of travel per pulse (×1 decoding).
        let um_per_pulse = 1e4 / (s.counts_per_cm() / 4.0);
        assert!((um_per_pulse - 7.733).abs() < 1e-3, "{um_per_pulse}");
        assert!((s.max_cm_s() - 12_373.04).abs() < 0.01, "{}", s.max_cm_s());
    }

    #[test]
    fn velocity_20_cm_s_is_pinned() {
        let s = Lm629Scale::default();
        assert_eq!(s.velocity_from_cm_s(20.0), Ok(Lm629Velocity(1_735_615)));
        assert_eq!(s.velocity_from_cm_s(-20.0), Ok(Lm629Velocity(-1_735_615)));
        assert_eq!(s.velocity_from_cm_s(0.0), Ok(Lm629Velocity(0)));
    }

    #[test]
    fn velocity_out_of_range_or_nan_rejected() {
        let s = Lm629Scale::default();
        assert!(matches!(
            s.velocity_from_cm_s(1e5),
            Err(ConversionError::OutOfRange { .. })
        ));
        assert!(matches!(
            s.velocity_from_cm_s(f64::NAN),
            Err(ConversionError::NotFinite(_))
        ));
        let max = s.velocity_from_cm_s(s.max_cm_s()).unwrap();
        assert_eq!(max, Lm629Velocity(LM629_VELOCITY_MAX));
    }

    #[test]
    fn travel_cm_across_encoder_wrap() {
        let s = Lm629Scale::default();
        let d = s.travel_cm(i32::MAX - 99, i32::MIN + 100);
        assert!((d - 200.0 / s.counts_per_cm()).abs() < 1e-12);
    }

    #[test]
    fn scale_validate_flags_bad_clock() {
        let mut v = Violations::new();
        Lm629Scale::default().validate("robot-link.scale", &mut v);
        assert!(v.is_empty());
        let bad = Lm629Scale {
            clock_hz: 0.0,
            ..Lm629Scale::default()
        };
        bad.validate("robot-link.scale", &mut v);
        assert_eq!(v.list.len(), 1);
        assert_eq!(v.list[0].field, "robot-link.scale.clock-hz");
    }

    proptest! {
        /// Every in-range register value survives register → cm/s → register exactly.
        #[test]
        fn velocity_register_roundtrip_exact(raw in -LM629_VELOCITY_MAX..=LM629_VELOCITY_MAX) {
            let s = Lm629Scale::default();
            let v = s.cm_s_from_velocity(Lm629Velocity(raw));
            prop_assert_eq!(s.velocity_from_cm_s(v), Ok(Lm629Velocity(raw)));
        }

        /// cm/s → register → cm/s is within half an LSB.
        #[test]
        fn velocity_cm_s_roundtrip_within_half_lsb(v in -12_000.0f64..12_000.0) {
            let s = Lm629Scale::default();
            let back = s.cm_s_from_velocity(s.velocity_from_cm_s(v).unwrap());
            prop_assert!((back - v).abs() <= 0.5 / s.lsb_per_cm_s() * (1.0 + 1e-9));
        }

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
