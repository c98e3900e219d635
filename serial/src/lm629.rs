//! The LM629 motion controllers' velocity unit and its exact conversion from and to cm/s
//! (spec §12): 125-line encoders decoded ×4, a 130:1 gear and 2 cm wheels under a 16.16
//! fixed-point velocity register. The scale is configuration (`[acquisition.scale]`, which
//! `rt-config` reads and validates into an [`Lm629Scale`]) but the arithmetic is protocol: the
//! setpoints on the RF link are in this unit.
//!
//! Pure code: no I/O, no clock, no allocation.

use serde::{Deserialize, Serialize};
use teleop::validate::Violations;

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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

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
