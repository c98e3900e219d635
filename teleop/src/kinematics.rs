//! Unicycle kinematics (spec §2.1–2.2): postures, velocity commands, the exact one-period
//! displacement J(θ)·H_τ(v, ω), and wheel speeds.
//!
//! Units throughout: cm, s, rad. θ is counter-clockwise from +x with y up.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Below this |ω·τ| the closed form of H_τ loses precision; the series of spec §2.2 is used.
const SMALL_OMEGA_TAU: f64 = 1e-4;

/// Wraps an angle into (−π, π].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    let mut r = (a + PI).rem_euclid(2.0 * PI);
    if r <= 0.0 {
        r += 2.0 * PI;
    }
    r - PI
}

/// sgn with sgn(0) = 0, as the spec's conventions require (f64::signum gives ±1 at ±0).
#[inline]
pub fn sgn(a: f64) -> f64 {
    if a > 0.0 {
        1.0
    } else if a < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// A robot posture P = [x, y, θ]ᵀ in cm, cm, rad.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose {
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    /// The posture after holding `twist` for `tau_s` seconds: P + J(θ)·H_τ(v, ω), θ wrapped.
    #[inline]
    pub fn advance(self, twist: Twist, tau_s: f64) -> Pose {
        let d = displacement(self.theta, twist, tau_s);
        Pose {
            x: self.x + d.x,
            y: self.y + d.y,
            theta: wrap_angle(self.theta + d.z),
        }
    }

    /// Euclidean distance between the positions of two postures (cm).
    #[inline]
    pub fn distance(self, other: Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }

    /// `self − other` with the heading difference wrapped: the innovation of the estimator.
    #[inline]
    pub fn error_to(self, target: Pose) -> Vector3<f64> {
        Vector3::new(
            target.x - self.x,
            target.y - self.y,
            wrap_angle(target.theta - self.theta),
        )
    }

    pub fn as_vector(self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.theta)
    }

    /// True when every component is finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

/// A velocity command u = [v, ω]ᵀ: v in cm/s (forward positive), ω in rad/s (left positive).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub v: f64,
    pub omega: f64,
}

impl Twist {
    pub const ZERO: Twist = Twist { v: 0.0, omega: 0.0 };

    pub const fn new(v: f64, omega: f64) -> Self {
        Self { v, omega }
    }

    pub fn is_finite(self) -> bool {
        self.v.is_finite() && self.omega.is_finite()
    }
}

/// J(θ): rotation of the body-frame displacement into the world frame (spec §2.2).
#[inline]
pub fn rotation_j(theta: f64) -> Matrix3<f64> {
    let (s, c) = theta.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// H_τ(v, ω): the body-frame displacement after holding (v, ω) for τ (spec §2.2).
///
/// For |ωτ| < 1e-4 the series v τ (1 − (ωτ)²/6) and v τ (ωτ/2)(1 − (ωτ)²/12) replace the
/// closed form, which cancels badly near ω = 0; the two agree to rounding at the switch.
#[inline]
pub fn body_displacement_h(twist: Twist, tau_s: f64) -> Vector3<f64> {
    if (twist.omega * tau_s).abs() < SMALL_OMEGA_TAU {
        h_series(twist, tau_s)
    } else {
        h_closed(twist, tau_s)
    }
}

#[inline]
fn h_series(Twist { v, omega }: Twist, tau_s: f64) -> Vector3<f64> {
    let wt = omega * tau_s;
    let wt2 = wt * wt;
    Vector3::new(
        v * tau_s * (1.0 - wt2 / 6.0),
        v * tau_s * (wt / 2.0) * (1.0 - wt2 / 12.0),
        wt,
    )
}

#[inline]
fn h_closed(Twist { v, omega }: Twist, tau_s: f64) -> Vector3<f64> {
    let wt = omega * tau_s;
    Vector3::new(v / omega * wt.sin(), v / omega * (1.0 - wt.cos()), wt)
}

/// J(θ)·H_τ(v, ω): the world-frame displacement [Δx, Δy, Δθ] (Δθ not wrapped).
#[inline]
pub fn displacement(theta: f64, twist: Twist, tau_s: f64) -> Vector3<f64> {
    rotation_j(theta) * body_displacement_h(twist, tau_s)
}

/// Linear rim speeds of the two wheels (cm/s), spec §2.1.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct WheelSpeeds {
    pub left_cm_s: f64,
    pub right_cm_s: f64,
}

impl WheelSpeeds {
    /// v_R = v + ωL/2, v_L = v − ωL/2.
    #[inline]
    pub fn from_twist(twist: Twist, wheel_separation_cm: f64) -> Self {
        let half = twist.omega * wheel_separation_cm / 2.0;
        Self {
            left_cm_s: twist.v - half,
            right_cm_s: twist.v + half,
        }
    }

    /// The inverse of [`WheelSpeeds::from_twist`].
    #[inline]
    pub fn to_twist(self, wheel_separation_cm: f64) -> Twist {
        Twist {
            v: (self.right_cm_s + self.left_cm_s) / 2.0,
            omega: (self.right_cm_s - self.left_cm_s) / wheel_separation_cm,
        }
    }

    /// Wheel angular rates φ̇ = v / R (rad/s), left then right.
    #[inline]
    pub fn angular_rates_rad_s(self, wheel_radius_cm: f64) -> (f64, f64) {
        (
            self.left_cm_s / wheel_radius_cm,
            self.right_cm_s / wheel_radius_cm,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn integrate_fine(p: Pose, twist: Twist, tau: f64, n: usize) -> Pose {
        // Midpoint integration converges far faster than Euler; 20k steps reach ~1e-9 cm.
        let dt = tau / n as f64;
        let (mut x, mut y, mut th) = (p.x, p.y, p.theta);
        for _ in 0..n {
            let mid = th + twist.omega * dt / 2.0;
            x += twist.v * mid.cos() * dt;
            y += twist.v * mid.sin() * dt;
            th += twist.omega * dt;
        }
        Pose::new(x, y, wrap_angle(th))
    }

    #[test]
    fn displacement_matches_fine_integration_spec_case() {
        // Spec §2.2: v = 20 cm/s, ω = 1.3 rad/s, τ = 0.4 s, error < 1e-5 cm.
        let p = Pose::new(1.0, 2.0, 0.7);
        let exact = p.advance(Twist::new(20.0, 1.3), 0.4);
        let fine = integrate_fine(p, Twist::new(20.0, 1.3), 0.4, 20_000);
        assert!(exact.distance(fine) < 1e-5, "{exact:?} vs {fine:?}");
        assert!((exact.theta - fine.theta).abs() < 1e-9);
    }

    #[test]
    fn zero_omega_is_a_straight_line() {
        let p = Pose::new(0.0, 0.0, 0.0).advance(Twist::new(10.0, 0.0), 0.4);
        assert_eq!(p, Pose::new(4.0, 0.0, 0.0));
    }

    #[test]
    fn wrap_angle_maps_into_half_open_interval() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(0.1 + 4.0 * PI) - 0.1).abs() < 1e-12);
        assert_eq!(wrap_angle(0.0), 0.0);
    }

    #[test]
    fn sgn_of_zero_is_zero() {
        assert_eq!(sgn(0.0), 0.0);
        assert_eq!(sgn(-0.0), 0.0);
        assert_eq!(sgn(-2.0), -1.0);
    }

    #[test]
    fn wheel_speeds_round_trip() {
        let t = Twist::new(12.0, -1.5);
        let w = WheelSpeeds::from_twist(t, 7.0);
        assert_eq!(w.left_cm_s, 12.0 + 5.25);
        assert_eq!(w.to_twist(7.0), t);
    }

    proptest! {
        /// P1: J(θ)H_τ equals the exact integral of the unicycle over τ.
        #[test]
        fn p1_exact_displacement_matches_integration(
            th in -PI..PI, v in -30.0..30.0f64, w in -6.0..6.0f64, tau in 0.01..0.5f64
        ) {
            let p = Pose::new(3.0, -2.0, th);
            let exact = p.advance(Twist::new(v, w), tau);
            let fine = integrate_fine(p, Twist::new(v, w), tau, 4_000);
            prop_assert!(exact.distance(fine) < 1e-6);
            prop_assert!(wrap_angle(exact.theta - fine.theta).abs() < 1e-9);
        }

        /// P1: the ω → 0 limit is continuous and equals [vτ, 0, 0].
        #[test]
        fn p1_small_omega_limit_is_continuous(v in -30.0..30.0f64, tau in 0.01..0.5f64, k in 1..12i32) {
            let w = 10f64.powi(-k);
            let near = body_displacement_h(Twist::new(v, w), tau);
            // At the switch point the series and the closed form agree to rounding.
            let at_switch = Twist::new(v, SMALL_OMEGA_TAU / tau);
            let gap = (h_series(at_switch, tau) - h_closed(at_switch, tau)).norm();
            prop_assert!((near.x - v * tau).abs() <= 1e-9 * (1.0 + (v * tau).abs()) + (v * tau).abs() * (w * tau).powi(2));
            prop_assert!(near.y.abs() <= (v * tau).abs() * (w * tau).abs());
            prop_assert!(gap < 1e-9 * (1.0 + (v * tau).abs()), "gap {gap}");
            let zero = body_displacement_h(Twist::new(v, 0.0), tau);
            prop_assert_eq!(zero, Vector3::new(v * tau, 0.0, 0.0));
        }

        #[test]
        fn wrap_angle_is_in_range_and_congruent(a in -100.0..100.0f64) {
            let r = wrap_angle(a);
            prop_assert!(r > -PI && r <= PI);
            let k = ((a - r) / (2.0 * PI)).round();
            prop_assert!((a - r - k * 2.0 * PI).abs() < 1e-9);
        }
    }
}
