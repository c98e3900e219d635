//! The serial protocols of the robot PC (`docs/serial-protocols.md`): the frame layer they
//! share ([`frame`]: COBS frames with a type byte, a sequence number and a CRC-16), the RF link
//! to the robot ([`robot_link`]: wheel setpoints down, encoder counts and IR ranges up, in the
//! LM629's units of [`lm629`]) and the vision PC's pose frames ([`vision`]); the line budget
//! of each link (rates, frame lengths, load).
//!
//! Pure protocol code: it must never open a port, read a clock, spawn a thread or allocate on a
//! decode or encode path (every decoder owns one fixed buffer), and it never panics on any
//! received byte: a malformed frame is a counted error value. The ports, reconnection and the
//! simulated devices are the services' (`services::serial`). [`fuzzing`] holds the check that
//! the `serial_frames` fuzz target (`serial/fuzz/`) and the services' hostile-input test run on
//! arbitrary bytes.
#![forbid(unsafe_code)]

pub mod frame;
pub mod fuzzing;
pub mod lm629;
pub mod robot_link;
pub mod vision;

use frame::encoded_len;

/// Line rate of the robot's RF modules (§12).
pub const RF_LINK_BAUD: u32 = 19_200;
/// Line rate of the vision PC's serial port (§12).
pub const VISION_BAUD: u32 = 57_600;
/// 8N1: start bit, 8 data bits, stop bit.
pub const BITS_PER_BYTE_8N1: u32 = 10;
/// Robot control rate, 1 / T_r (Table 5.2, T_r = 50 ms).
pub const CONTROL_RATE_HZ: u32 = 20;
/// Camera frame rate (§12).
pub const VISION_RATE_HZ: u32 = 30;

/// Wire length of a Setpoint frame, delimiters included: what the configuration checks the RF
/// link's budget with.
pub const SETPOINT_FRAME_LEN: usize = encoded_len(robot_link::SETPOINT_PAYLOAD_LEN);
/// Wire length of a Telemetry frame.
pub const TELEMETRY_FRAME_LEN: usize = encoded_len(robot_link::TELEMETRY_PAYLOAD_LEN);
/// Wire length of a vision Pose frame.
pub const POSE_FRAME_LEN: usize = encoded_len(vision::POSE_PAYLOAD_LEN);

/// Fraction of a line's capacity that `bytes_per_s` uses at `baud` with 8N1 framing.
pub fn line_load(bytes_per_s: f64, baud: u32) -> f64 {
    bytes_per_s * f64::from(BITS_PER_BYTE_8N1) / f64::from(baud)
}

/// Seconds one byte occupies a line at `baud` (8N1).
pub fn byte_time_s(baud: u32) -> f64 {
    f64::from(BITS_PER_BYTE_8N1) / f64::from(baud)
}

#[cfg(test)]
mod tests {
    use super::frame::WireMessage;
    use super::robot_link::{HostToRobot, RobotTelemetry, RobotToHost, WheelSetpoint};
    use super::vision::VisionPose;
    use super::*;

    /// One control cycle (setpoint down, telemetry up) at 20 Hz: 16 + 29 = 45 bytes, 900 B/s,
    /// 9 000 bit/s = 46.9 % of 19 200 bps even if both directions share one half-duplex
    /// channel (16.7 % down, 30.2 % up on separate 418/433 MHz channels).
    #[test]
    fn budget_rf_link_cycle_fits_19200_with_margin() {
        let down = HostToRobot::Setpoint(WheelSetpoint::ZERO).encoded_len();
        let up = RobotToHost::Telemetry(RobotTelemetry::default()).encoded_len();
        assert_eq!((down, up), (16, 29));
        let rate = f64::from(CONTROL_RATE_HZ);
        let load_down = line_load(down as f64 * rate, RF_LINK_BAUD);
        let load_up = line_load(up as f64 * rate, RF_LINK_BAUD);
        let shared = load_down + load_up;
        assert!((shared - 0.46875).abs() < 1e-12, "{shared}");
        assert!(
            shared <= 0.5,
            "RF cycle uses {:.1} % of the link",
            shared * 100.0
        );
        // KeepAlive and Stop replace a setpoint, never add to it, and are shorter.
        assert!(HostToRobot::KeepAlive.encoded_len() < down);
        assert!(HostToRobot::Stop.encoded_len() < down);
    }

    /// 30 pose frames per second: 25 bytes each, 750 B/s, 7 500 bit/s = 13.0 % of 57 600 bps.
    #[test]
    fn budget_vision_30hz_fits_57600_with_margin() {
        let len = VisionPose::default().encoded_len();
        assert_eq!(len, 25);
        let load = line_load(len as f64 * f64::from(VISION_RATE_HZ), VISION_BAUD);
        assert!((load - 0.130_208).abs() < 1e-5, "{load}");
        assert!(
            load <= 0.25,
            "vision uses {:.1} % of the link",
            load * 100.0
        );
    }

    /// The frame lengths the configuration checks link budgets with are the encoder's, and
    /// those of `docs/serial-protocols.md`.
    #[test]
    fn frame_lengths_match_the_encoder() {
        assert_eq!(
            HostToRobot::Setpoint(WheelSetpoint::ZERO).encoded_len(),
            SETPOINT_FRAME_LEN
        );
        assert_eq!(
            RobotToHost::Telemetry(RobotTelemetry::default()).encoded_len(),
            TELEMETRY_FRAME_LEN
        );
        assert_eq!(VisionPose::default().encoded_len(), POSE_FRAME_LEN);
        assert_eq!(
            (SETPOINT_FRAME_LEN, TELEMETRY_FRAME_LEN, POSE_FRAME_LEN),
            (16, 29, 25)
        );
    }

    #[test]
    fn byte_time_at_19200_is_520_us() {
        assert!((byte_time_s(RF_LINK_BAUD) - 520.833e-6).abs() < 1e-9);
    }
}
