//! Parameters of the robot PC's serial links (`[acquisition.robot-port]`,
//! `[acquisition.vision-port]`, `[acquisition.scale]` and the simulated devices' noise in
//! `[plant-sim]`). They live here, with the rest of the configuration, so that `yonder config
//! check` validates them; the serial code (`services::serial`) uses them and re-exports them.
//!
//! Besides the parameters, [`Lm629Scale`] holds the exact conversion between cm/s and the
//! LM629's native velocity unit: it is derived from nothing but these parameters. Pure code: no
//! I/O, no clock, no allocation.

use serde::{Deserialize, Deserializer, Serialize};
use std::path::PathBuf;
use teleop::validate::Violations;

/// Line rate of the robot's RF modules (§12).
pub const RF_LINK_BAUD: u32 = 19_200;
/// Line rate of the vision PC's serial port (§12).
pub const VISION_BAUD: u32 = 57_600;
/// Longest garbage burst the simulated devices can inject (bytes): the largest piece their
/// paced line queues at once.
pub const NOISE_BURST_LEN_MAX: u32 = 128;
/// Wire length of a Setpoint frame, delimiters included (`docs/serial-protocols.md`; the
/// services' codec pins it to its own encoder).
pub const SETPOINT_FRAME_LEN: usize = 16;
/// Wire length of a Telemetry frame.
pub const TELEMETRY_FRAME_LEN: usize = 29;
/// Wire length of a vision Pose frame.
pub const POSE_FRAME_LEN: usize = 25;

// ------------------------------------------------------------------------------ ports

/// One serial port's configuration (a `[...port]` table in the stack's TOML).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct PortParams {
    /// Device path, e.g. `/dev/ttyUSB0`, a udev symlink such as
    /// `/dev/serial/by-id/usb-FTDI_…-if00-port0`, or a simulated device's symlink.
    pub path: PathBuf,
    /// Line rate (bps); 8N1 framing.
    pub baud: u32,
    /// A read returns after this long without data; also bounds how long `read` sleeps while
    /// the device is down. `acquisition` counts one timeout per interval this long in which a
    /// connected device sent no byte.
    pub read_timeout_ms: u64,
    /// A write that cannot proceed for this long fails (and is counted).
    pub write_timeout_ms: u64,
    /// First delay before reopening a vanished device; doubled after each failed attempt.
    pub reconnect_min_ms: u64,
    /// Largest delay between reopen attempts.
    pub reconnect_max_ms: u64,
}

impl Default for PortParams {
    /// The robot's RF link (§12: 19 200 bps) on a USB serial adapter.
    fn default() -> Self {
        Self {
            path: PathBuf::from("/dev/ttyUSB0"),
            baud: RF_LINK_BAUD,
            read_timeout_ms: 100,
            write_timeout_ms: 100,
            reconnect_min_ms: 50,
            reconnect_max_ms: 2_000,
        }
    }
}

impl PortParams {
    /// The RF link to the robot at `path` (19 200 bps).
    pub fn rf_link(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            ..Self::default()
        }
    }

    /// The vision PC's link at `path` (57 600 bps).
    pub fn vision(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            baud: VISION_BAUD,
            ..Self::default()
        }
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        if self.path.as_os_str().is_empty() {
            v.push(
                format!("{prefix}.path"),
                "\"\"",
                "must name a device, e.g. /dev/ttyUSB0",
            );
        }
        v.range_int(prefix, "baud", i64::from(self.baud), 300, 4_000_000);
        v.range_int(
            prefix,
            "read-timeout-ms",
            to_i64(self.read_timeout_ms),
            1,
            10_000,
        );
        v.range_int(
            prefix,
            "write-timeout-ms",
            to_i64(self.write_timeout_ms),
            1,
            10_000,
        );
        v.range_int(
            prefix,
            "reconnect-min-ms",
            to_i64(self.reconnect_min_ms),
            1,
            60_000,
        );
        v.range_int(
            prefix,
            "reconnect-max-ms",
            to_i64(self.reconnect_max_ms),
            to_i64(self.reconnect_min_ms).max(1),
            600_000,
        );
    }

    /// Time `bytes` bytes occupy the line (8N1: 10 bits each), ns.
    pub fn wire_time_ns(&self, bytes: usize) -> i64 {
        let bits = (bytes as u64).saturating_mul(10);
        i64::try_from(bits.saturating_mul(1_000_000_000) / u64::from(self.baud.max(1)))
            .unwrap_or(i64::MAX)
    }
}

/// A port table as written, every key optional: laid over a default, so that a
/// `[acquisition.vision-port]` that names only its path keeps the vision link's 57 600 bps.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
struct PortPatch {
    path: Option<PathBuf>,
    baud: Option<u32>,
    read_timeout_ms: Option<u64>,
    write_timeout_ms: Option<u64>,
    reconnect_min_ms: Option<u64>,
    reconnect_max_ms: Option<u64>,
}

impl PortPatch {
    fn over(self, base: PortParams) -> PortParams {
        PortParams {
            path: self.path.unwrap_or(base.path),
            baud: self.baud.unwrap_or(base.baud),
            read_timeout_ms: self.read_timeout_ms.unwrap_or(base.read_timeout_ms),
            write_timeout_ms: self.write_timeout_ms.unwrap_or(base.write_timeout_ms),
            reconnect_min_ms: self.reconnect_min_ms.unwrap_or(base.reconnect_min_ms),
            reconnect_max_ms: self.reconnect_max_ms.unwrap_or(base.reconnect_max_ms),
        }
    }
}

/// Default device path of the vision PC's link: the PC's second on-board UART.
pub const DEFAULT_VISION_PATH: &str = "/dev/ttyS1";

/// Deserializes a port table over [`PortParams::vision`]`(`[`DEFAULT_VISION_PATH`]`)`.
pub fn deserialize_vision_port<'de, D: Deserializer<'de>>(d: D) -> Result<PortParams, D::Error> {
    Ok(PortPatch::deserialize(d)?.over(PortParams::vision(DEFAULT_VISION_PATH)))
}

fn to_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

// ------------------------------------------------------------------------- LM629 scale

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

    /// cm of wheel travel → encoder counts (rounded), for a simulated encoder.
    pub fn counts_from_cm(&self, cm: f64) -> i64 {
        let c = (cm * self.counts_per_cm()).round();
        if c.is_finite() { c as i64 } else { 0 }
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

// ------------------------------------------------------------------------------ noise

/// Seeded noise on a simulated serial line. All probabilities are per event; zero turns that
/// kind of noise off. The same seed and the same traffic give the same damage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct NoiseParams {
    pub seed: u64,
    /// Probability that any one bit is inverted (bit error rate).
    pub bit_flip_prob: f64,
    /// Probability that any one byte is lost.
    pub byte_drop_prob: f64,
    /// Mean rate of garbage bursts (random bytes, zeros included) between frames, per second.
    pub burst_rate_hz: f64,
    /// Longest garbage burst in bytes (lengths are uniform in 1..=this).
    pub burst_len_max: u32,
}

impl Default for NoiseParams {
    /// No noise.
    fn default() -> Self {
        Self {
            seed: 1,
            bit_flip_prob: 0.0,
            byte_drop_prob: 0.0,
            burst_rate_hz: 0.0,
            burst_len_max: 16,
        }
    }
}

impl NoiseParams {
    /// Whether any kind of damage is switched on.
    pub fn is_active(&self) -> bool {
        self.bit_flip_prob > 0.0 || self.byte_drop_prob > 0.0 || self.burst_rate_hz > 0.0
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "bit-flip-prob", self.bit_flip_prob, 0.0, 1.0);
        v.range(prefix, "byte-drop-prob", self.byte_drop_prob, 0.0, 1.0);
        v.range(prefix, "burst-rate-hz", self.burst_rate_hz, 0.0, 1000.0);
        v.range_int(
            prefix,
            "burst-len-max",
            i64::from(self.burst_len_max),
            1,
            i64::from(NOISE_BURST_LEN_MAX),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn port_defaults_validate_clean() {
        let mut v = Violations::new();
        PortParams::default().validate("acquisition.robot-port", &mut v);
        PortParams::vision("/dev/ttyS1").validate("acquisition.vision-port", &mut v);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(PortParams::vision("x").baud, 57_600);
    }

    #[test]
    fn port_validate_reports_each_field() {
        let p = PortParams {
            path: PathBuf::new(),
            baud: 0,
            read_timeout_ms: 0,
            write_timeout_ms: 5,
            reconnect_min_ms: 100,
            reconnect_max_ms: 10,
        };
        let mut v = Violations::new();
        p.validate("acquisition.robot-port", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "acquisition.robot-port.path",
                "acquisition.robot-port.baud",
                "acquisition.robot-port.read-timeout-ms",
                "acquisition.robot-port.reconnect-max-ms",
            ]
        );
    }

    #[test]
    fn port_toml_kebab_case_roundtrip() {
        let p: PortParams = toml::from_str("path = \"/dev/ttyS3\"\nbaud = 57600\n").unwrap();
        assert_eq!(p.path, PathBuf::from("/dev/ttyS3"));
        assert_eq!(p.read_timeout_ms, 100);
        assert!(toml::from_str::<PortParams>("bad-key = 1").is_err());
    }

    #[derive(Debug, Deserialize)]
    struct VisionOnly {
        #[serde(deserialize_with = "deserialize_vision_port")]
        port: PortParams,
    }

    #[test]
    fn vision_port_table_keeps_vision_defaults_for_missing_keys() {
        let v: VisionOnly = toml::from_str("[port]\npath = \"/dev/ttyUSB1\"\n").unwrap();
        assert_eq!(v.port, PortParams::vision("/dev/ttyUSB1"));
        let v: VisionOnly = toml::from_str("[port]\nbaud = 115200\n").unwrap();
        assert_eq!(v.port.path, PathBuf::from(DEFAULT_VISION_PATH));
        assert_eq!(v.port.baud, 115_200);
        let e = toml::from_str::<VisionOnly>("[port]\nbuad = 1\n").unwrap_err();
        assert!(e.to_string().contains("unknown field `buad`"), "{e}");
    }

    #[test]
    fn wire_time_of_a_pose_frame_at_57600_is_4_34_ms() {
        let p = PortParams::vision("x");
        assert_eq!(p.wire_time_ns(25), 4_340_277);
        assert_eq!(PortParams::default().wire_time_ns(29), 15_104_166);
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
        assert_eq!(s.counts_from_cm(1.0), 5173);
        assert_eq!(s.counts_from_cm(f64::NAN), 0);
    }

    #[test]
    fn scale_validate_flags_bad_clock() {
        let mut v = Violations::new();
        Lm629Scale::default().validate("acquisition.scale", &mut v);
        assert!(v.is_empty());
        let bad = Lm629Scale {
            clock_hz: 0.0,
            ..Lm629Scale::default()
        };
        bad.validate("acquisition.scale", &mut v);
        assert_eq!(v.list.len(), 1);
        assert_eq!(v.list[0].field, "acquisition.scale.clock-hz");
    }

    #[test]
    fn noise_validate_flags_each_bad_field_and_defaults_are_off() {
        assert!(!NoiseParams::default().is_active());
        let bad = NoiseParams {
            bit_flip_prob: 2.0,
            burst_len_max: 0,
            ..NoiseParams::default()
        };
        let mut v = Violations::new();
        bad.validate("plant-sim.vision-link-noise", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "plant-sim.vision-link-noise.bit-flip-prob",
                "plant-sim.vision-link-noise.burst-len-max"
            ]
        );
        assert!(bad.is_active());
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
    }
}
