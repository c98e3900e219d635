//! Architecture III at the remote site (spec §8.2–8.6): the Path Generator turns each command
//! u_c(k) emitted by the Command Filter into the polyline the virtual robot traced with it, and
//! the uni-vector Path-Following Controller steers the real robot along that polyline every T_r.
//!
//! - [`generator`]: [`PathGenerator`], the path store (M = T/T_r vertices per command, §8.2).
//! - [`follower`]: [`PathFollower`], the uni-vector field (4.8), the control law (4.9) and the
//!   algorithm of §8.6, plus rotation in place, reverse travel and the end of the path.
//! - [`PathTracker`] owns one of each: push commands at any time, step every T_r, reset on an
//!   operator stop or a re-synchronisation.
//!
//! This module must never read a clock, do I/O, or allocate after `new`: the path lives in a
//! fixed-capacity buffer whose overflow policy is documented on [`PathParams::capacity_vertices`].

pub mod follower;
pub mod generator;

pub use follower::{
    CommandSpan, FollowMode, FollowerOutput, PathFollower, UniVectorField, heading_feedback,
};
pub use generator::{PathError, PathGenerator, PathVertex, SegmentKind};

use crate::kinematics::{Pose, Twist};
use crate::robot::RobotParams;
use crate::validate::Violations;
use serde::{Deserialize, Serialize};

/// Speed law of the path follower (§8.4, §8.6 step 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SpeedLaw {
    /// v = K_v·Δs, the thesis's law. Each released command appends its M vertices at
    /// once, so Δs is a saw-tooth and v ripples by about ±50 % of v_c at K_v = 1/T.
    Thesis,
    /// v = |v_c| + K_v·(Δs − Δs_ref) with Δs_ref = |v_c|/K_v + L_undue, clamped ≥ 0, where
    /// L_undue is the part of the newest released command that the virtual robot had not yet
    /// driven (its vertices fall due one per T_r after release). The |v_c| terms cancel, so this
    /// is K_v·(Δs − L_undue): the geometry is still released at once, only the speed sees the
    /// saw-tooth removed. A backlog (older commands) still counts fully, so catch-up at v_max is
    /// kept. (With Δs_ref = |v_c|/K_v alone the law would be identical to [`SpeedLaw::Thesis`].)
    FeedForward,
    /// Time scaling within the robot's limits (not in the thesis): v = |v_c| + K_v·(Δs_due −
    /// |v_c|·T_r), Δs_due the length to the point the virtual robot had reached (Δs less the
    /// undue part of the newest command, as [`SpeedLaw::FeedForward`]), so the robot runs one
    /// T_r behind the virtual robot instead of the 1/K_v of the thesis's law, and catches up a
    /// backlog at v_max. It is then capped by what the robot can do: braking at a_max to stop
    /// at the end of the run (√(2·a·Δs)), and a look-ahead over the next braking distance of
    /// the path where |ω_c/v_c| asks for more than ω_max·[`PathParams::turn_margin`]
    /// (v ≤ √(v_κ² + 2·a·d) at distance d). Rotations in place get the same treatment:
    /// ω = min(ω_max, √(2·α·|Θ|)) on the remaining rotation Θ instead of K_w√|Θ|. The default.
    #[default]
    TimeScaled,
}

/// When generated vertices become visible to the follower.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathRelease {
    /// All vertices of a command at the first tick after it is pushed (the thesis).
    #[default]
    AllAtOnce,
    /// One vertex per T_r tick, so the path end advances at the commanded pace and Δs stops
    /// jumping. Whatever exceeds one command's worth (M − 1 vertices) is released at once, so a
    /// backlog is still visible and worked off at v_max instead of at the commanded pace.
    Progressive,
}

/// Motion model of the path generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GeneratorModel {
    /// The ideal H-model: P_d(k,m) = P_d(k,m−1) + J(θ)·H_{T/M}(v_c, ω_c) (§8.2, the fallback).
    #[default]
    Ideal,
    /// The same motion model as the simulator's virtual robot: the robot loop of §2.3 with the
    /// acceleration limits and saturation of [`RobotParams`], run for M sub-steps per command.
    RateLimited,
}

/// Parameters of the path generator and the path follower (§8, §11.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct PathParams {
    /// K_v of v = K_v·Δs (1/s). The thesis's value is illegible; 2.5 = 1/T gives a
    /// steady lag of one command period (§11.3).
    pub k_v_per_s: f64,
    /// K_w of (4.9) (rad^½/s). [A-*] §11.3: 1.5; 3 settles into a limit cycle against α_max.
    pub k_w: f64,
    /// g of (4.8) (cm^−1/c). The thesis's "g = 1"; e is in cm.
    pub g: f64,
    /// c of (4.8), c ≥ 1. The thesis's "c = 2", the largest c with a bounded turn rate.
    pub c: f64,
    /// ε_e: |e| is replaced by max(|e|, ε_e) in the feed-forward of (4.9) (cm, §8.6 step 6).
    pub eps_e_cm: f64,
    /// ε_θ: a rotation in place is done when |θ_e| < ε_θ (rad).
    pub eps_theta_rad: f64,
    /// Anti-chatter clamp (not in the thesis): ω_fb = sgn(θ_e)·min(K_w√|θ_e|, |θ_e|/T_r), which
    /// removes the discrete ±(K_w T_r/2)² two-cycle of θ_e (P16).
    pub anti_chatter: bool,
    /// Curvature feed-forward (not in the thesis): ω += v·ω_c/v_c of the active segment. Cuts
    /// the corner-cutting of a catch-up at v_max (§8.6). Faded out by cos(θ_c − θ_d) and by
    /// 1 − |κe| (κ = ω_c/|v_c|) so that it acts only near the path; the plain term drives a robot
    /// that has lost a tight curve in circles (see `follower::curvature_turn_rate`). On by
    /// default, off in [`PathParams::thesis`].
    pub curvature_feed_forward: bool,
    /// Speed law, [`SpeedLaw::TimeScaled`] by default; the thesis's is [`SpeedLaw::Thesis`]
    ///
    pub speed_law: SpeedLaw,
    /// Vertex release, [`PathRelease::AllAtOnce`] by default (the thesis).
    pub release: PathRelease,
    /// [`SpeedLaw::TimeScaled`]: the fraction of a_max, α_max and ω_max the time scaling plans
    /// with, the rest kept for the feedback terms and the discrete rate limits.
    pub turn_margin: f64,
    /// Generator motion model, [`GeneratorModel::Ideal`] by default.
    pub generator_model: GeneratorModel,
    /// The robot stops (mode Finished) when Δs to the end of the path falls below this (cm); it
    /// also ends a stretch of travel before a rotation in place or a change of direction.
    pub end_tolerance_cm: f64,
    /// Segments shorter than this (cm) are zero-length: a rotation in place, or, without a
    /// heading change, a zero command that is skipped.
    pub zero_length_cm: f64,
    /// Bound on stored vertices (generated path including the traversed part). When a push does
    /// not fit, the vertices behind the active segment are dropped first; if it still does not
    /// fit the command is refused whole with [`PathError::Full`] and the path is unchanged. The
    /// effective bound is at least M + 2 so that one command always fits behind a caught-up
    /// robot.
    pub capacity_vertices: usize,
}

impl Default for PathParams {
    /// The best follower of the experiment in README.md ("Path follower options"): the
    /// thesis's parameters with [`SpeedLaw::TimeScaled`] and the curvature feed-forward.
    /// [`PathParams::thesis`] is the thesis's law as reconstructed.
    fn default() -> Self {
        Self {
            curvature_feed_forward: true,
            speed_law: SpeedLaw::TimeScaled,
            ..Self::thesis()
        }
    }
}

impl PathParams {
    /// The thesis's follower (§8.4, §8.6, §11.3): v = K_v·Δs, the field (4.8) and the
    /// law (4.9) without feed-forward of the path's curvature, all vertices at once.
    pub const fn thesis() -> Self {
        Self {
            k_v_per_s: 2.5,
            k_w: 1.5,
            g: 1.0,
            c: 2.0,
            eps_e_cm: 0.1,
            eps_theta_rad: 0.02,
            anti_chatter: false,
            curvature_feed_forward: false,
            speed_law: SpeedLaw::Thesis,
            release: PathRelease::AllAtOnce,
            turn_margin: 0.7,
            generator_model: GeneratorModel::Ideal,
            end_tolerance_cm: 0.25,
            zero_length_cm: 1e-3,
            capacity_vertices: 8192,
        }
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_open_low(prefix, "k-v-per-s", self.k_v_per_s, 0.0, 100.0);
        v.range_open_low(prefix, "k-w", self.k_w, 0.0, 100.0);
        v.range_open_low(prefix, "g", self.g, 0.0, 100.0);
        v.range(prefix, "c", self.c, 1.0, 20.0);
        v.range_open_low(prefix, "eps-e-cm", self.eps_e_cm, 0.0, 10.0);
        v.range_open_low(prefix, "eps-theta-rad", self.eps_theta_rad, 0.0, 1.0);
        v.range_open_low(prefix, "turn-margin", self.turn_margin, 0.0, 1.0);
        v.range_open_low(prefix, "end-tolerance-cm", self.end_tolerance_cm, 0.0, 10.0);
        v.range_open_low(prefix, "zero-length-cm", self.zero_length_cm, 0.0, 1.0);
        v.range_int(
            prefix,
            "capacity-vertices",
            i64::try_from(self.capacity_vertices).unwrap_or(i64::MAX),
            64,
            1 << 22,
        );
    }
}

/// The Path Generator and the Path-Following Controller of one robot, kept consistent:
/// `push` on every u_c(k), `step` every T_r, `reset` on an operator stop or re-synchronisation.
#[derive(Debug, Clone)]
pub struct PathTracker {
    generator: PathGenerator,
    follower: PathFollower,
}

impl PathTracker {
    /// `command_period_s` is T (the simulator's period, 0.4 s); T_r is `robot.period_s`.
    pub fn new(
        params: &PathParams,
        robot: &RobotParams,
        command_period_s: f64,
        start: Pose,
    ) -> Self {
        Self {
            generator: PathGenerator::new(params, robot, command_period_s, start),
            follower: PathFollower::new(params, robot),
        }
    }

    /// Appends the path of command `k` (§8.2); see [`PathGenerator::push`].
    pub fn push(&mut self, k: u32, u: Twist) -> Result<(), PathError> {
        self.generator.push(k, u)
    }

    /// One T_r tick with the measured posture `pr`; see [`PathFollower::step`].
    pub fn step(&mut self, pr: Pose, forward_cap_cm_s: f64) -> FollowerOutput {
        self.follower
            .step(&mut self.generator, pr, forward_cap_cm_s)
    }

    /// Drops the whole path and restarts it at `start`.
    pub fn reset(&mut self, start: Pose) {
        self.generator.reset(start);
        self.follower.reset();
    }

    pub fn generator(&self) -> &PathGenerator {
        &self.generator
    }

    pub fn follower(&self) -> &PathFollower {
        &self.follower
    }
}

#[cfg(test)]
pub(crate) mod testkit {
    //! A closed loop for the tests: the tracker drives a [`RobotLoop`] at T_r.

    use super::*;
    use crate::robot::RobotLoop;

    pub const T_S: f64 = 0.4;

    /// Everything one closed-loop run produced, one entry per T_r tick.
    pub struct Trace {
        pub poses: Vec<Pose>,
        pub outs: Vec<FollowerOutput>,
        pub executed: Vec<Twist>,
        /// All vertices of the generated path, start included.
        pub path: Vec<Pose>,
        pub push_errors: usize,
    }

    /// Pushes each (push time, twist) when its time has come, as the Command Filter would,
    /// and runs `duration_s` of robot ticks. Command k is the k-th entry.
    pub fn simulate(
        params: &PathParams,
        robot: &RobotParams,
        start: Pose,
        commands: &[(f64, Twist)],
        duration_s: f64,
        forward_cap_cm_s: f64,
    ) -> Trace {
        simulate_from(
            params,
            robot,
            start,
            start,
            commands,
            duration_s,
            forward_cap_cm_s,
        )
    }

    pub fn simulate_from(
        params: &PathParams,
        robot: &RobotParams,
        path_start: Pose,
        robot_start: Pose,
        commands: &[(f64, Twist)],
        duration_s: f64,
        forward_cap_cm_s: f64,
    ) -> Trace {
        let mut tracker = PathTracker::new(params, robot, T_S, path_start);
        let mut plant = RobotLoop::new(*robot, robot_start);
        let ticks = (duration_s / robot.period_s).round() as usize;
        let mut next = 0;
        let mut trace = Trace {
            poses: Vec::with_capacity(ticks),
            outs: Vec::with_capacity(ticks),
            executed: Vec::with_capacity(ticks),
            path: Vec::new(),
            push_errors: 0,
        };
        for s in 0..ticks {
            let t = s as f64 * robot.period_s;
            while next < commands.len() && commands[next].0 <= t + 1e-9 {
                if tracker.push(next as u32, commands[next].1).is_err() {
                    trace.push_errors += 1;
                }
                next += 1;
            }
            let out = tracker.step(plant.pose(), forward_cap_cm_s);
            plant.step(out.target, forward_cap_cm_s);
            trace.poses.push(plant.pose());
            trace.outs.push(out);
            trace.executed.push(plant.twist());
        }
        trace.path = tracker.generator().vertices().map(|v| v.pose).collect();
        trace
    }

    /// Commands issued every `spacing_s` from t = 0.
    pub fn spaced(twists: &[Twist], spacing_s: f64) -> Vec<(f64, Twist)> {
        twists
            .iter()
            .enumerate()
            .map(|(k, &u)| (k as f64 * spacing_s, u))
            .collect()
    }

    /// Distance from a point to the polyline (cm).
    pub fn distance_to_path(path: &[Pose], x: f64, y: f64) -> f64 {
        let mut best = f64::INFINITY;
        for w in path.windows(2) {
            let (ax, ay, bx, by) = (w[0].x, w[0].y, w[1].x, w[1].y);
            let (dx, dy) = (bx - ax, by - ay);
            let l2 = dx * dx + dy * dy;
            let t = if l2 > 0.0 {
                (((x - ax) * dx + (y - ay) * dy) / l2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            best = best.min((x - ax - t * dx).hypot(y - ay - t * dy));
        }
        if path.len() == 1 {
            best = (x - path[0].x).hypot(y - path[0].y);
        }
        best
    }

    pub fn rms(xs: impl Iterator<Item = f64>) -> f64 {
        let (mut s, mut n) = (0.0, 0usize);
        for x in xs {
            s += x * x;
            n += 1;
        }
        if n == 0 { 0.0 } else { (s / n as f64).sqrt() }
    }

    pub fn std_dev(xs: &[f64]) -> f64 {
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
    }

    /// Every command reported as started, in report order.
    pub fn started(outs: &[FollowerOutput]) -> Vec<u32> {
        outs.iter()
            .filter_map(|o| o.started_commands)
            .flat_map(|s| s.first..=s.last)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn params_defaults_validate_and_match_spec() {
        let best = PathParams::default();
        let mut v = Violations::new();
        best.validate("path", &mut v);
        assert!(v.is_empty(), "{v}");
        assert_eq!(best.speed_law, SpeedLaw::TimeScaled);
        assert!(best.curvature_feed_forward);
        assert_eq!(
            PathParams {
                speed_law: SpeedLaw::Thesis,
                curvature_feed_forward: false,
                ..best
            },
            PathParams::thesis()
        );
        let p = PathParams::thesis();
        p.validate("path", &mut v);
        assert!(v.is_empty(), "{v}");
        assert_eq!((p.k_v_per_s, p.k_w, p.g, p.c), (2.5, 1.5, 1.0, 2.0));
        assert_eq!((p.eps_e_cm, p.eps_theta_rad), (0.1, 0.02));
        assert_eq!(p.speed_law, SpeedLaw::Thesis);
        assert_eq!(p.release, PathRelease::AllAtOnce);
        assert_eq!(p.generator_model, GeneratorModel::Ideal);
        assert!(!p.anti_chatter && !p.curvature_feed_forward);
    }

    #[test]
    fn params_toml_uses_kebab_case_and_rejects_unknown_keys() {
        let p: PathParams = toml::from_str(
            "k-w = 1.0\nspeed-law = \"feed-forward\"\nrelease = \"progressive\"\n\
             generator-model = \"rate-limited\"\ncurvature-feed-forward = true\n",
        )
        .unwrap();
        assert_eq!(p.k_w, 1.0);
        assert_eq!(p.speed_law, SpeedLaw::FeedForward);
        assert_eq!(p.release, PathRelease::Progressive);
        assert_eq!(p.generator_model, GeneratorModel::RateLimited);
        assert!(p.curvature_feed_forward);
        assert_eq!(p.k_v_per_s, 2.5);
        assert!(toml::from_str::<PathParams>("kw = 1.0").is_err());
        let back: PathParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }

    #[test]
    fn params_out_of_range_are_reported_by_key() {
        let p = PathParams {
            c: 0.5,
            k_w: 0.0,
            capacity_vertices: 3,
            eps_e_cm: f64::NAN,
            ..PathParams::thesis()
        };
        let mut v = Violations::new();
        p.validate("path", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "path.k-w",
                "path.c",
                "path.eps-e-cm",
                "path.capacity-vertices"
            ]
        );
    }

    #[test]
    fn tracker_reset_restarts_path_and_reporting() {
        let robot = RobotParams::table_4_4();
        let mut tr = PathTracker::new(&PathParams::thesis(), &robot, 0.4, Pose::default());
        tr.push(0, Twist::new(20.0, 0.0)).unwrap();
        let out = tr.step(Pose::default(), f64::INFINITY);
        assert_eq!(
            out.started_commands,
            Some(CommandSpan { first: 0, last: 0 })
        );
        let start = Pose::new(10.0, 5.0, 1.0);
        tr.reset(start);
        assert_eq!(tr.generator().end_pose(), start);
        let out = tr.step(start, f64::INFINITY);
        assert_eq!(out.mode, FollowMode::Idle);
        assert_eq!(out.target, Twist::ZERO);
        // Indices restart after a reset: the same k is accepted and reported again.
        tr.push(0, Twist::new(20.0, 0.0)).unwrap();
        let out = tr.step(start, f64::INFINITY);
        assert_eq!(
            out.started_commands,
            Some(CommandSpan { first: 0, last: 0 })
        );
        assert_eq!(out.mode, FollowMode::Line);
    }
}
