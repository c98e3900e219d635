//! Parameters of the robot PC's serial links (`[acquisition.robot-port]`,
//! `[acquisition.vision-port]`, `[acquisition.scale]` and the simulated devices' noise in
//! `[plant-sim]`). They live here, with the rest of the configuration, so that `yonder config
//! check` validates them; the ports (`services::serial`) use them.
//!
//! The protocol facts they are checked against (line rates, frame lengths, the LM629 velocity
//! unit of `[acquisition.scale]`) are the `serial` crate's, re-exported here. Pure code: no
//! I/O, no clock, no allocation.

use serde::{Deserialize, Deserializer, Serialize};
use std::path::PathBuf;
use teleop::validate::Violations;

pub use ::serial::lm629::{ConversionError, LM629_VELOCITY_MAX, Lm629Scale, Lm629Velocity};
pub use ::serial::{
    POSE_FRAME_LEN, RF_LINK_BAUD, SETPOINT_FRAME_LEN, TELEMETRY_FRAME_LEN, VISION_BAUD,
};

/// Longest garbage burst the simulated devices can inject (bytes): the largest piece their
/// paced line queues at once.
pub const NOISE_BURST_LEN_MAX: u32 = 128;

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
}
