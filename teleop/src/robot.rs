//! The remote robot (spec §2.3, §11): parameters from Tables 4.4 and 5.2 and the robot loop at
//! T_r with acceleration rate limits and saturation.

use crate::kinematics::{Pose, Twist, WheelSpeeds};
use crate::validate::Violations;
use serde::{Deserialize, Serialize};

/// Physical limits and geometry of the robot. Defaults are Table 4.4 (simulation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RobotParams {
    /// Robot control period T_r (s).
    pub period_s: f64,
    /// Maximum forward speed v_max (cm/s).
    pub v_max_cm_s: f64,
    /// Maximum turn rate ω_max (rad/s).
    pub omega_max_rad_s: f64,
    /// Maximum linear acceleration a_max (cm/s²).
    pub a_max_cm_s2: f64,
    /// Maximum angular acceleration α_max (rad/s²).
    pub alpha_max_rad_s2: f64,
    /// Body size W: the robot is a W × W square (cm).
    pub body_cm: f64,
    /// Wheel separation L (cm).
    pub wheel_separation_cm: f64,
    /// Wheel radius R (cm).
    pub wheel_radius_cm: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        Self::table_4_4()
    }
}

impl RobotParams {
    /// Table 4.4: the simulation parameters.
    pub const fn table_4_4() -> Self {
        Self {
            period_s: 0.05,
            v_max_cm_s: 30.0,
            omega_max_rad_s: 6.0,
            a_max_cm_s2: 50.0,
            alpha_max_rad_s2: 10.0,
            body_cm: 7.5,
            wheel_separation_cm: 7.0,
            wheel_radius_cm: 2.0,
        }
    }

    /// Table 5.2: the hardware experiment, accelerations as printed (4 cm/s², 0.3 rad/s²).
    ///
    /// These are implausibly low next to Table 4.4 and may be 40 cm/s² and 3 rad/s²;
    /// they are kept as printed and every scenario may override them.
    pub const fn table_5_2() -> Self {
        Self {
            period_s: 0.05,
            v_max_cm_s: 20.0,
            omega_max_rad_s: 2.0,
            a_max_cm_s2: 4.0,
            alpha_max_rad_s2: 0.3,
            body_cm: 7.5,
            wheel_separation_cm: 7.0,
            wheel_radius_cm: 2.0,
        }
    }

    /// Half the body diagonal: the radius of the circle that contains the body (cm).
    pub fn body_circumradius_cm(&self) -> f64 {
        self.body_cm * std::f64::consts::FRAC_1_SQRT_2
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "period-s", self.period_s, 0.001, 1.0);
        v.range(prefix, "v-max-cm-s", self.v_max_cm_s, 0.1, 500.0);
        v.range(prefix, "omega-max-rad-s", self.omega_max_rad_s, 0.01, 100.0);
        v.range(prefix, "a-max-cm-s2", self.a_max_cm_s2, 0.01, 10_000.0);
        v.range(
            prefix,
            "alpha-max-rad-s2",
            self.alpha_max_rad_s2,
            0.01,
            1_000.0,
        );
        v.range(prefix, "body-cm", self.body_cm, 0.5, 100.0);
        v.range(
            prefix,
            "wheel-separation-cm",
            self.wheel_separation_cm,
            0.5,
            100.0,
        );
        v.range(prefix, "wheel-radius-cm", self.wheel_radius_cm, 0.1, 50.0);
    }
}

/// The robot loop of spec §2.3: every T_r, rate-limit the target, saturate, integrate.
#[derive(Debug, Clone)]
pub struct RobotLoop {
    params: RobotParams,
    pose: Pose,
    twist: Twist,
}

impl RobotLoop {
    pub fn new(params: RobotParams, pose: Pose) -> Self {
        Self {
            params,
            pose,
            twist: Twist::ZERO,
        }
    }

    pub fn params(&self) -> &RobotParams {
        &self.params
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// The twist the robot is executing after the last step.
    pub fn twist(&self) -> Twist {
        self.twist
    }

    /// Forces the posture (a collision pushes the robot back, a reset re-places it).
    pub fn set_pose(&mut self, pose: Pose) {
        self.pose = pose;
    }

    /// Stops the wheels at once (a collision, or motor firmware cutting out).
    pub fn halt(&mut self) {
        self.twist = Twist::ZERO;
    }

    /// The twist that the next step will execute for `target`: rate limits (step 2) then
    /// saturation (step 3), with the forward speed also capped at `forward_cap_cm_s`
    /// (U_l of eq. 4.14 when the obstacle limit is active; `f64::INFINITY` otherwise).
    pub fn limited(&self, target: Twist, forward_cap_cm_s: f64) -> Twist {
        let p = &self.params;
        let dv_max = p.a_max_cm_s2 * p.period_s;
        let dw_max = p.alpha_max_rad_s2 * p.period_s;
        let target = if target.is_finite() {
            target
        } else {
            Twist::ZERO
        };
        let mut v = self.twist.v + (target.v - self.twist.v).clamp(-dv_max, dv_max);
        let mut w = self.twist.omega + (target.omega - self.twist.omega).clamp(-dw_max, dw_max);
        v = v.clamp(-p.v_max_cm_s, p.v_max_cm_s.min(forward_cap_cm_s.max(0.0)));
        w = w.clamp(-p.omega_max_rad_s, p.omega_max_rad_s);
        Twist::new(v, w)
    }

    /// One T_r step towards `target`; returns the new posture. A target that is not finite
    /// means stop.
    ///
    /// Contract (asserted, in release builds too): the executed twist is finite, |v| ≤ v_max
    /// and |ω| ≤ ω_max.
    pub fn step(&mut self, target: Twist, forward_cap_cm_s: f64) -> Pose {
        self.twist = self.limited(target, forward_cap_cm_s);
        let (t, p) = (self.twist, &self.params);
        assert!(
            t.is_finite() && t.v.abs() <= p.v_max_cm_s && t.omega.abs() <= p.omega_max_rad_s,
            "robot loop executes {t:?} beyond v_max {} cm/s, ω_max {} rad/s",
            p.v_max_cm_s,
            p.omega_max_rad_s
        );
        self.pose = self.pose.advance(self.twist, self.params.period_s);
        self.pose
    }

    /// Wheel rim speeds of the executed twist.
    pub fn wheel_speeds(&self) -> WheelSpeeds {
        WheelSpeeds::from_twist(self.twist, self.params.wheel_separation_cm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn acceleration_is_rate_limited() {
        let mut r = RobotLoop::new(RobotParams::table_4_4(), Pose::default());
        r.step(Twist::new(30.0, 6.0), f64::INFINITY);
        assert_eq!(r.twist(), Twist::new(2.5, 0.5));
        for _ in 0..100 {
            r.step(Twist::new(30.0, 6.0), f64::INFINITY);
        }
        assert_eq!(r.twist(), Twist::new(30.0, 6.0));
    }

    #[test]
    fn saturation_applies_forward_cap_but_not_to_reverse() {
        let mut r = RobotLoop::new(RobotParams::table_4_4(), Pose::default());
        for _ in 0..40 {
            r.step(Twist::new(100.0, 0.0), 10.0);
        }
        assert_eq!(r.twist().v, 10.0);
        for _ in 0..40 {
            r.step(Twist::new(-100.0, 0.0), 10.0);
        }
        assert_eq!(r.twist().v, -30.0);
    }

    #[test]
    fn non_finite_target_means_stop() {
        let mut r = RobotLoop::new(RobotParams::table_4_4(), Pose::default());
        for _ in 0..40 {
            r.step(Twist::new(20.0, 0.0), f64::INFINITY);
        }
        for _ in 0..40 {
            r.step(Twist::new(f64::NAN, 0.0), f64::INFINITY);
        }
        assert_eq!(r.twist(), Twist::ZERO);
        assert!(r.pose().is_finite());
    }

    #[test]
    fn table_defaults_validate() {
        let mut v = Violations::new();
        RobotParams::table_4_4().validate("robot", &mut v);
        RobotParams::table_5_2().validate("robot", &mut v);
        assert!(v.is_empty(), "{v}");
    }

    proptest! {
        #[test]
        fn limits_hold_for_any_target(v in -1e3..1e3f64, w in -1e2..1e2f64, n in 1..50usize) {
            let p = RobotParams::table_4_4();
            let mut r = RobotLoop::new(p, Pose::default());
            let mut prev = Twist::ZERO;
            for _ in 0..n {
                r.step(Twist::new(v, w), f64::INFINITY);
                let t = r.twist();
                prop_assert!(t.v.abs() <= p.v_max_cm_s + 1e-12);
                prop_assert!(t.omega.abs() <= p.omega_max_rad_s + 1e-12);
                prop_assert!((t.v - prev.v).abs() <= p.a_max_cm_s2 * p.period_s + 1e-9);
                prop_assert!((t.omega - prev.omega).abs() <= p.alpha_max_rad_s2 * p.period_s + 1e-9);
                prev = t;
            }
        }
    }
}
