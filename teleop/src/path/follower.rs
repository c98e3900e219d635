//! The uni-vector Path-Following Controller (spec §8.3–8.6): every T_r it takes the measured
//! posture P_r, finds the active segment of the released path, and returns the twist target
//! that then goes through the robot loop's rate limits (§2.3).
//!
//! Implements the field (4.8), the control law (4.9) and the algorithm of §8.6, with the
//! assumptions [A-5]:
//! - The path is cut into runs of like segments: forward, reverse, rotation left, rotation
//!   right (zero commands belong to no run and are skipped). Δs of v = K_v·Δs is measured to
//!   the end of the current run, so the robot comes to a smooth stop wherever the virtual robot
//!   stopped to turn on the spot or change direction, as at the end of the path, instead of
//!   arriving there at speed.
//! - A run of rotation segments is followed as one rotation, ω = K_w sgn(Θ)√|Θ| on the
//!   remaining rotation Θ, advancing past each sub-vertex once its heading is reached (|θ_e| <
//!   ε_θ) or passed, so a sequence of zero-length segments never stalls.
//! - Reverse segments are followed with the heading θ_c + π and v negated.
//! - At the end of the path (Δs < end tolerance, or the final rotation done) the follower
//!   latches Finished and stands still until new vertices are released.
//!
//! It must never read a clock, do I/O or allocate; its per-tick work is bounded by the
//! released path (amortised O(1) plus the segments passed in the tick).

use super::generator::{Node, PathGenerator, SegmentKind};
use super::{PathParams, PathRelease, SpeedLaw};
use crate::kinematics::{Pose, Twist, sgn, wrap_angle};
use crate::robot::RobotParams;
use std::f64::consts::PI;

/// The uni-vector field of a straight path (eq. 4.8) and its rate of turn along the motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UniVectorField {
    /// g > 0 (cm^−1/c) [A-4].
    pub g: f64,
    /// c ≥ 1 [R-11].
    pub c: f64,
    /// ε_e (cm): |e| is replaced by max(|e|, ε_e) in the derivative (§8.6 step 6).
    pub eps_e_cm: f64,
}

impl UniVectorField {
    /// θ_f = θ_d − sgn(e)·tan⁻¹(g|e|^{1/c}) (4.8); e is the signed lateral error, positive to
    /// the left of travel.
    #[inline]
    pub fn heading(&self, e_cm: f64, theta_d: f64) -> f64 {
        theta_d - sgn(e_cm) * (self.g * e_cm.abs().powf(1.0 / self.c)).atan()
    }

    /// dθ_f/de = −(g/c)|e|^{1/c−1} / (1 + g²|e|^{2/c}) with |e| → max(|e|, ε_e) (§8.3).
    #[inline]
    pub fn slope(&self, e_cm: f64) -> f64 {
        let a = e_cm.abs().max(self.eps_e_cm);
        -(self.g / self.c) * a.powf(1.0 / self.c - 1.0)
            / (1.0 + self.g * self.g * a.powf(2.0 / self.c))
    }

    /// The feed-forward of (4.9): (cos θ_c ∂θ_f/∂x + sin θ_c ∂θ_f/∂y)·v
    /// = dθ_f/de · v·sin(θ_c − θ_d), the field's rate of turn along the motion.
    #[inline]
    pub fn turn_rate(&self, e_cm: f64, v_cm_s: f64, heading_minus_path_rad: f64) -> f64 {
        self.slope(e_cm) * v_cm_s * heading_minus_path_rad.sin()
    }
}

/// The heading feedback of (4.9): ω_fb = K_w·sgn(θ_e)·√|θ_e|, which makes V = θ_e²/2 decrease
/// to 0 in finite time t_c = 2√|θ_e(0)|/K_w (4.10–4.12). With `anti_chatter` (not in the
/// thesis) it is sgn(θ_e)·min(K_w√|θ_e|, |θ_e|/T_r), so one discrete step never overshoots.
/// θ_e must already be wrapped.
#[inline]
pub fn heading_feedback(theta_e: f64, k_w: f64, anti_chatter: bool, period_s: f64) -> f64 {
    let a = theta_e.abs();
    let mut w = k_w * a.sqrt();
    if anti_chatter {
        w = w.min(a / period_s);
    }
    sgn(theta_e) * w
}

/// What the follower is doing this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FollowMode {
    /// No segment released yet: stand still.
    #[default]
    Idle,
    /// Following a forward segment with the uni-vector law.
    Line,
    /// Rotating in place on zero-length segments [A-5].
    RotateInPlace,
    /// Following a reverse segment: heading θ_c + π, v negated [A-5].
    Reverse,
    /// At the end of the released path: stand still until new vertices arrive.
    Finished,
    /// The measured posture was not finite: stand still, path state untouched.
    InvalidPosture,
}

/// A run of consecutive commands, in path order: every command pushed with
/// `first <= k <= last`. Usually `first == last`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandSpan {
    pub first: u32,
    pub last: u32,
}

/// The follower's result for one T_r tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FollowerOutput {
    /// The twist target for `RobotLoop::step` (|ω| ≤ ω_max, |v| ≤ v_max, forward v ≤ cap).
    pub target: Twist,
    /// Commands whose first segment became active this tick, in order: send feedback
    /// (k, P_r) for each [R-1]. More than one when short or zero segments were passed.
    pub started_commands: Option<CommandSpan>,
    /// Where the first of `started_commands` started: the crossing of the line through its
    /// start vertex (normal to the segment before it), interpolated between the previous
    /// tick's posture and this one, as the metric of spec §15 interpolates segment entry. The
    /// posture of this tick when there is nothing to interpolate (the robot was already past
    /// the line when the command was released, a rotation in place, the first tick).
    pub entry_pose: Option<Pose>,
    /// Signed lateral error e of (4.8) on the active segment, left of travel positive (cm).
    pub lateral_error_cm: f64,
    /// θ_e = wrap(θ_f − θ_c) on a line; the remaining rotation when rotating in place (rad).
    pub heading_error_rad: f64,
    /// Δs: generated length still to go up to the next stop (path end, rotation in place or
    /// change of direction), from the projection on the active segment (cm).
    pub remaining_cm: f64,
    /// The command that generated the active segment.
    pub active_command: Option<u32>,
    pub mode: FollowMode,
    /// |ω| of the law exceeded ω_max and was saturated.
    pub omega_saturated: bool,
}

/// Cached end of the run of like segments that starts at or before the active one.
#[derive(Debug, Clone, Copy)]
struct StopCache {
    epoch: u64,
    from: u64,
    kind: SegmentKind,
    /// Next segment to examine.
    next: u64,
    /// Vertex at which a segment of another kind starts, once found.
    stop: Option<u64>,
}

/// The Path-Following Controller (§8.6). Holds only bookkeeping; the path and the active
/// segment live in the [`PathGenerator`].
///
/// ```
/// use teleop::path::{PathFollower, PathGenerator, PathParams};
/// use teleop::{Pose, RobotLoop, RobotParams, Twist};
///
/// let robot = RobotParams::table_4_4();
/// let params = PathParams::default();
/// let mut path = PathGenerator::new(&params, &robot, 0.4, Pose::default());
/// let mut follower = PathFollower::new(&params, &robot);
/// for k in 0..5 {
///     path.push(k, Twist::new(20.0, 0.0)).unwrap(); // 5 × 8 cm straight ahead
/// }
/// // The real robot starts 2 cm to the left of the path.
/// let mut plant = RobotLoop::new(robot, Pose::new(0.0, 2.0, 0.0));
/// let mut started = Vec::new();
/// for _ in 0..80 {
///     let out = follower.step(&mut path, plant.pose(), f64::INFINITY);
///     if let Some(s) = out.started_commands {
///         started.extend(s.first..=s.last);
///     }
///     plant.step(out.target, f64::INFINITY);
/// }
/// // Each command started once, in order; the robot came onto the path and stopped at its end.
/// assert_eq!(started, [0, 1, 2, 3, 4]);
/// let end = plant.pose();
/// assert!(end.y.abs() < 0.5 && (end.x - 40.0).abs() < 1.0, "{end:?}");
/// assert_eq!(plant.twist(), Twist::ZERO);
/// ```
#[derive(Debug, Clone)]
pub struct PathFollower {
    params: PathParams,
    field: UniVectorField,
    period_s: f64,
    v_max_cm_s: f64,
    omega_max_rad_s: f64,
    a_max_cm_s2: f64,
    alpha_max_rad_s2: f64,
    epoch: u64,
    tick: u64,
    last_started: Option<u32>,
    /// `released_end` of the path when the robot finished it.
    finished_at: Option<u64>,
    stop: StopCache,
    /// The previous tick's posture and the released end then, for the entry crossing.
    previous: Option<(Pose, u64)>,
}

impl PathFollower {
    pub fn new(params: &PathParams, robot: &RobotParams) -> Self {
        Self {
            params: *params,
            field: UniVectorField {
                g: params.g,
                c: params.c,
                eps_e_cm: params.eps_e_cm,
            },
            period_s: robot.period_s,
            v_max_cm_s: robot.v_max_cm_s,
            omega_max_rad_s: robot.omega_max_rad_s,
            a_max_cm_s2: robot.a_max_cm_s2,
            alpha_max_rad_s2: robot.alpha_max_rad_s2,
            epoch: 0,
            tick: 0,
            last_started: None,
            finished_at: None,
            stop: StopCache {
                epoch: u64::MAX,
                from: 0,
                kind: SegmentKind::Null,
                next: 0,
                stop: None,
            },
            previous: None,
        }
    }

    /// Forgets what was reported and the stop latch. A reset of the generator is noticed by
    /// itself; after a reset of the follower alone the active command is reported again.
    pub fn reset(&mut self) {
        self.last_started = None;
        self.finished_at = None;
        self.stop.epoch = u64::MAX;
        self.previous = None;
    }

    pub fn params(&self) -> &PathParams {
        &self.params
    }

    /// One T_r tick: release pending vertices per [`PathParams::release`], then §8.6 steps
    /// 1–6 and 8 (step 7, the rate limits, is the robot loop's). `forward_cap_cm_s` is U_l of
    /// (4.14) when the obstacle limit is active, `f64::INFINITY` otherwise.
    ///
    /// Contract (asserted, in release builds too): the target is finite, |v| ≤ v_max and
    /// |ω| ≤ ω_max. A posture that is not finite is an operating condition
    /// ([`FollowMode::InvalidPosture`]).
    pub fn step(
        &mut self,
        path: &mut PathGenerator,
        pr: Pose,
        forward_cap_cm_s: f64,
    ) -> FollowerOutput {
        let out = self.follow(path, pr, forward_cap_cm_s);
        let t = out.target;
        assert!(
            t.is_finite() && t.v.abs() <= self.v_max_cm_s && t.omega.abs() <= self.omega_max_rad_s,
            "path follower target {t:?} beyond v_max {} cm/s, ω_max {} rad/s",
            self.v_max_cm_s,
            self.omega_max_rad_s
        );
        out
    }

    fn follow(
        &mut self,
        path: &mut PathGenerator,
        pr: Pose,
        forward_cap_cm_s: f64,
    ) -> FollowerOutput {
        self.tick += 1;
        if path.epoch() != self.epoch {
            self.epoch = path.epoch();
            self.reset();
        }
        let pending = path.pending_len();
        let count = match self.params.release {
            PathRelease::AllAtOnce => pending,
            PathRelease::Progressive => {
                let keep = path.sub_steps().saturating_sub(1);
                pending.min(pending.saturating_sub(keep).max(1))
            }
        };
        path.release(count, self.tick);

        if !pr.is_finite() {
            return FollowerOutput {
                mode: FollowMode::InvalidPosture,
                ..FollowerOutput::default()
            };
        }
        let previous = self.previous.replace((pr, path.released_end()));
        let first = path.active();
        if path.released(first + 1).is_none() {
            return FollowerOutput::default();
        }
        // Step 2: advance the active segment, never backwards, reporting each command entered.
        let mut started = None;
        let mut entry_pose = None;
        let mut n = first;
        self.enter(path, n, &mut started);
        if started.is_some() {
            entry_pose = Some(pr);
        }
        while path.released(n + 2).is_some() && self.should_advance(path, n, pr) {
            n += 1;
            let before = started;
            self.enter(path, n, &mut started);
            if entry_pose.is_none() && started != before {
                entry_pose = Some(Self::crossing(path, n, pr, previous));
            }
        }
        path.set_active(n);

        let mut out = self.control(path, n, pr, forward_cap_cm_s);
        out.started_commands = started;
        out.entry_pose = entry_pose;
        out
    }

    /// Where the robot crossed into segment n: the line through its start vertex normal to
    /// segment n − 1, between the previous posture and `pr`, if segment n − 1 has a length,
    /// segment n existed at the previous tick and the crossing happened in between.
    fn crossing(path: &PathGenerator, n: u64, pr: Pose, previous: Option<(Pose, u64)>) -> Pose {
        let (Some((prev, released_then)), Some(a)) = (previous, path.released(n)) else {
            return pr;
        };
        let seg = a.segment;
        let travels = matches!(seg.kind, SegmentKind::Forward | SegmentKind::Reverse);
        if !travels || n + 2 > released_then || !prev.is_finite() {
            return pr;
        }
        let (tau1, _) = project(pr, a.vertex.pose, seg.direction_rad);
        let (tau0, _) = project(prev, a.vertex.pose, seg.direction_rad);
        if !(tau0 < 0.0 && tau1 >= 0.0) {
            return pr;
        }
        let f = -tau0 / (tau1 - tau0);
        Pose::new(
            prev.x + (pr.x - prev.x) * f,
            prev.y + (pr.y - prev.y) * f,
            wrap_angle(prev.theta + wrap_angle(pr.theta - prev.theta) * f),
        )
    }

    fn enter(&mut self, path: &PathGenerator, n: u64, started: &mut Option<CommandSpan>) {
        let Some(end) = path.released(n + 1) else {
            return;
        };
        let k = end.vertex.command;
        if self.last_started != Some(k) {
            self.last_started = Some(k);
            *started = Some(match *started {
                Some(s) => CommandSpan {
                    first: s.first,
                    last: k,
                },
                None => CommandSpan { first: k, last: k },
            });
        }
    }

    /// The two ends of segment n (both released).
    fn segment(path: &PathGenerator, n: u64) -> Option<(&Node, &Node)> {
        Some((path.released(n)?, path.released(n + 1)?))
    }

    fn should_advance(&mut self, path: &PathGenerator, n: u64, pr: Pose) -> bool {
        let Some((a, b)) = Self::segment(path, n) else {
            return false;
        };
        let seg = b.segment;
        match seg.kind {
            SegmentKind::Null => true,
            SegmentKind::Forward | SegmentKind::Reverse => {
                let (tau, _) = project(pr, a.vertex.pose, seg.direction_rad);
                let rest = seg.length_cm - tau;
                // Δs ≥ rest, so the run's end is looked up only near the segment's end.
                rest <= 0.0
                    || (rest < self.params.end_tolerance_cm
                        && self.delta_s(path, n, tau, seg.kind) < self.params.end_tolerance_cm)
            }
            SegmentKind::RotateLeft | SegmentKind::RotateRight => {
                let th_e = wrap_angle(b.vertex.pose.theta - pr.theta);
                th_e.abs() < self.params.eps_theta_rad || th_e * seg.turn_rad < 0.0
            }
        }
    }

    /// The vertex where the run of `kind` segments containing segment n ends: the start of the
    /// next segment of another kind (zero commands do not end a run), or the path's last
    /// released vertex. Amortised O(1): the scan resumes where it stopped.
    fn run_end(&mut self, path: &PathGenerator, n: u64, kind: SegmentKind) -> u64 {
        let c = &mut self.stop;
        // Segments [from, stop) (or [from, next) while no stop is known) are of `kind` or Null.
        let reusable = c.epoch == path.epoch()
            && c.kind == kind
            && c.from <= n
            && n < c.stop.unwrap_or(c.next);
        if !reusable {
            *c = StopCache {
                epoch: path.epoch(),
                from: n,
                kind,
                next: n + 1,
                stop: None,
            };
        }
        if c.stop.is_none() {
            while let Some(node) = path.released(c.next + 1) {
                let k = node.segment.kind;
                if k != kind && k != SegmentKind::Null {
                    c.stop = Some(c.next);
                    break;
                }
                c.next += 1;
            }
        }
        c.stop.unwrap_or(path.released_end() - 1)
    }

    /// Δs of §8.6 step 4, measured to the end of the run (a stop point).
    fn delta_s(&mut self, path: &PathGenerator, n: u64, tau: f64, kind: SegmentKind) -> f64 {
        let end = self.run_end(path, n, kind);
        path.s_at(end) - (path.s_at(n) + tau)
    }

    /// The part of the newest command's path the virtual robot had not yet driven (its
    /// vertices fall due one per tick after release), within the robot's run ([`SpeedLaw`]).
    fn undue_length(&self, path: &PathGenerator, s_robot: f64, s_run_end: f64) -> f64 {
        let Some((first, released_tick)) = path.newest_batch() else {
            return 0.0;
        };
        let m = path.sub_steps() as u64;
        let due = first - 1 + m.min(self.tick.saturating_sub(released_tick) + 1);
        let batch_end = (first + m - 1).min(path.released_end() - 1);
        let hi = path.s_at(batch_end).min(s_run_end);
        let lo = path.s_at(due.min(batch_end)).max(s_robot);
        (hi - lo).max(0.0)
    }

    /// The forward speed of [`SpeedLaw::TimeScaled`] on the segment n of a run ending at
    /// vertex `end`, before the caps v_lim ≥ 0.
    fn time_scaled_speed(
        &self,
        path: &PathGenerator,
        n: u64,
        s_robot: f64,
        end: u64,
        v_lim: f64,
    ) -> f64 {
        let s_end = path.s_at(end);
        let ds = s_end - s_robot;
        let lead = ds - self.undue_length(path, s_robot, s_end);
        let v_c = path.released(n + 1).map_or(0.0, |b| b.vertex.twist.v.abs());
        let mut v = v_c + self.params.k_v_per_s * (lead - v_c * self.period_s);
        // Stop at the end of the run: braking within the planned deceleration, and never more
        // than reaches it in one tick.
        let a = self.params.turn_margin * self.a_max_cm_s2;
        let to_stop = (ds - self.params.end_tolerance_cm).max(0.0);
        v = v.min((2.0 * a * to_stop).sqrt()).min(ds / self.period_s);
        // Curvature look-ahead over the braking distance from v_lim.
        let w_plan = self.params.turn_margin * self.omega_max_rad_s;
        let horizon = v_lim * v_lim / (2.0 * a) + v_lim * self.period_s;
        let mut j = n;
        while j < end {
            let Some(node) = path.released(j + 1) else {
                break;
            };
            let d = (path.s_at(j) - s_robot).max(0.0);
            if d > horizon {
                break;
            }
            let u = node.vertex.twist;
            if u.v.abs() > 1e-9 && u.omega.abs() > 1e-9 {
                let radius = u.v.abs() / u.omega.abs();
                // The commanded speed always; faster (a catch-up) only within ω and the
                // centripetal acceleration the plan allows.
                let v_kappa = (w_plan * radius)
                    .min((a * radius).sqrt())
                    .max(u.v.abs().min(w_plan * radius));
                v = v.min((v_kappa * v_kappa + 2.0 * a * d).sqrt());
            }
            j += 1;
        }
        v
    }

    /// The rotation of [`SpeedLaw::TimeScaled`] on the remaining rotation Θ: as fast as ω_max
    /// and braking at α allow, never past Θ in one tick.
    fn rotation_profile(&self, remaining: f64) -> f64 {
        let a = remaining.abs();
        let alpha = self.params.turn_margin * self.alpha_max_rad_s2;
        let w = (2.0 * alpha * a)
            .sqrt()
            .min(a / self.period_s)
            .min(self.omega_max_rad_s);
        sgn(remaining) * w
    }

    fn saturate(&self, w: f64) -> (f64, bool) {
        let w_max = self.omega_max_rad_s;
        (w.max(-w_max).min(w_max), w.abs() > w_max)
    }

    fn finished(&mut self, path: &PathGenerator, mut out: FollowerOutput) -> FollowerOutput {
        self.finished_at = Some(path.released_end());
        out.target = Twist::ZERO;
        out.mode = FollowMode::Finished;
        out.omega_saturated = false;
        out
    }

    fn control(
        &mut self,
        path: &PathGenerator,
        n: u64,
        pr: Pose,
        forward_cap_cm_s: f64,
    ) -> FollowerOutput {
        let Some((a, b)) = Self::segment(path, n) else {
            return FollowerOutput::default();
        };
        let (a, b) = (*a, *b);
        let seg = b.segment;
        let has_next = path.released(n + 2).is_some();
        let mut out = FollowerOutput {
            active_command: Some(b.vertex.command),
            ..FollowerOutput::default()
        };
        if self.finished_at == Some(path.released_end()) {
            return self.finished(path, out);
        }
        self.finished_at = None;
        match seg.kind {
            // Zero commands are skipped; one can only stay active at the very end of the path.
            SegmentKind::Null => self.finished(path, out),
            SegmentKind::RotateLeft | SegmentKind::RotateRight => {
                let th_e = wrap_angle(b.vertex.pose.theta - pr.theta);
                let end = self.run_end(path, n, seg.kind);
                let rest = path
                    .released(end)
                    .map_or(b.turn_cum_rad, |e| e.turn_cum_rad)
                    - b.turn_cum_rad;
                let remaining = th_e + rest;
                out.heading_error_rad = remaining;
                if !has_next && th_e.abs() < self.params.eps_theta_rad {
                    return self.finished(path, out);
                }
                let w = match self.params.speed_law {
                    SpeedLaw::TimeScaled => self.rotation_profile(remaining),
                    SpeedLaw::Thesis | SpeedLaw::FeedForward => heading_feedback(
                        remaining,
                        self.params.k_w,
                        self.params.anti_chatter,
                        self.period_s,
                    ),
                };
                let (w, sat) = self.saturate(w);
                out.target = Twist::new(0.0, w);
                out.omega_saturated = sat;
                out.mode = FollowMode::RotateInPlace;
                out
            }
            SegmentKind::Forward | SegmentKind::Reverse => {
                let reverse = seg.kind == SegmentKind::Reverse;
                let theta_d = seg.direction_rad;
                // Step 3, with the direction of travel as the heading for reverse [A-5].
                let heading = if reverse {
                    wrap_angle(pr.theta + PI)
                } else {
                    pr.theta
                };
                let (tau, e) = project(pr, a.vertex.pose, theta_d);
                let theta_f = self.field.heading(e, theta_d);
                let th_e = wrap_angle(theta_f - heading);
                // Step 4.
                let end = self.run_end(path, n, seg.kind);
                let s_robot = path.s_at(n) + tau;
                let ds = path.s_at(end) - s_robot;
                out.lateral_error_cm = e;
                out.heading_error_rad = th_e;
                out.remaining_cm = ds;
                if !has_next && ds < self.params.end_tolerance_cm {
                    return self.finished(path, out);
                }
                // Step 5.
                let v_lim = if reverse {
                    self.v_max_cm_s
                } else {
                    self.v_max_cm_s.min(forward_cap_cm_s.max(0.0))
                };
                let v_travel = match self.params.speed_law {
                    SpeedLaw::Thesis => self.params.k_v_per_s * ds,
                    SpeedLaw::FeedForward => {
                        self.params.k_v_per_s
                            * (ds - self.undue_length(path, s_robot, path.s_at(end)))
                    }
                    SpeedLaw::TimeScaled => self.time_scaled_speed(path, n, s_robot, end, v_lim),
                }
                .max(0.0)
                .min(v_lim);
                let v = if reverse { -v_travel } else { v_travel };
                // Step 6: (4.9), plus the optional curvature feed-forward.
                let mut w = heading_feedback(
                    th_e,
                    self.params.k_w,
                    self.params.anti_chatter,
                    self.period_s,
                ) + self.field.turn_rate(e, v_travel, heading - theta_d);
                let u_c = b.vertex.twist;
                if self.params.curvature_feed_forward && u_c.v.abs() > 1e-9 {
                    w += curvature_turn_rate(
                        u_c.omega / u_c.v.abs(),
                        e,
                        v_travel,
                        heading - theta_d,
                    );
                }
                let (w, sat) = self.saturate(w);
                out.target = Twist::new(v, w);
                out.omega_saturated = sat;
                out.mode = if reverse {
                    FollowMode::Reverse
                } else {
                    FollowMode::Line
                };
                out
            }
        }
    }
}

/// The optional curvature feed-forward (§8.6, not in the thesis): v·ω_c/v_c of the active
/// segment, written as κ·v with κ = ω_c/|v_c| the path's curvature in the direction of travel,
/// and faded out away from the path: by cos(θ_c − θ_d) (none when heading across or against the
/// path) and by 1 − |κe| (none once the robot is a curve radius off the path). Near the path
/// this is the path's own turn rate; far from it only the line field (4.8) steers. The unfaded
/// term drove a robot that had lost a tight curve into endless circles (property tests), since
/// the polyline's segments are straight and a curve exists only along the path. |ω_curv| ≤ |κ|v.
#[inline]
fn curvature_turn_rate(kappa: f64, e_cm: f64, v_travel: f64, heading_minus_path_rad: f64) -> f64 {
    let along = heading_minus_path_rad.cos().max(0.0);
    let near = (1.0 - (kappa * e_cm).abs()).max(0.0);
    kappa * v_travel * along * near
}

/// Along-track τ and signed lateral error e of `p` on the line through `a` with direction
/// `theta_d` (§8.3, §8.6 step 2).
#[inline]
fn project(p: Pose, a: Pose, theta_d: f64) -> (f64, f64) {
    let (s, c) = theta_d.sin_cos();
    let (dx, dy) = (p.x - a.x, p.y - a.y);
    (dx * c + dy * s, -dx * s + dy * c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::path::testkit::{
        T_S, distance_to_path, rms, simulate, simulate_from, spaced, started, std_dev,
    };
    use crate::path::{GeneratorModel, PathTracker};
    use crate::robot::RobotLoop;
    use proptest::prelude::*;

    const TR: f64 = 0.05;
    const FIELD: UniVectorField = UniVectorField {
        g: 1.0,
        c: 2.0,
        eps_e_cm: 0.1,
    };

    fn table() -> RobotParams {
        RobotParams::table_4_4()
    }

    fn straight(v: f64, n: usize) -> Vec<Twist> {
        vec![Twist::new(v, 0.0); n]
    }

    /// Straights, a left and a right 90° turn and a U-turn, all at `v` (radius ≈ v/1.96 cm).
    fn mixed_path(v: f64) -> Vec<Twist> {
        let w = PI / 2.0 / (2.0 * T_S);
        let mut c = straight(v, 5);
        c.extend([Twist::new(v, w); 2]);
        c.extend(straight(v, 5));
        c.extend([Twist::new(v, -w); 2]);
        c.extend(straight(v, 3));
        c.extend([Twist::new(v, w); 4]);
        c.extend(straight(v, 5));
        c
    }

    fn path_errors(trace: &crate::path::testkit::Trace) -> Vec<f64> {
        trace
            .poses
            .iter()
            .map(|p| distance_to_path(&trace.path, p.x, p.y))
            .collect()
    }

    // --- The field and the law ---------------------------------------------------------------

    /// P13: with c = 2 the on-field turn rate is at most g²v/2, attained as e → 0
    /// (10.0 rad/s at v = 20 cm/s, g = 1).
    #[test]
    fn p13_on_field_turn_rate_peaks_at_g2v_over_2() {
        let field = UniVectorField {
            eps_e_cm: 1e-12,
            ..FIELD
        };
        let v = 20.0;
        // On the field θ_c = θ_f, so (4.9) is the feed-forward alone.
        let rate = |e: f64| {
            let theta_c = field.heading(e, 0.0);
            field.turn_rate(e, v, theta_c).abs()
        };
        assert!((rate(1e-8) - 10.0).abs() < 1e-6, "{}", rate(1e-8));
        let mut prev = rate(1e-8);
        for i in 1..2000 {
            let e = i as f64 * 0.01;
            let r = rate(e);
            assert!(r <= 10.0 && r <= prev + 1e-12, "e = {e}: {r}");
            // Closed form (g²v/2)(1 + g²|e|)^{-3/2}.
            assert!((r - 10.0 * (1.0 + e).powf(-1.5)).abs() < 1e-9);
            prev = r;
        }
    }

    /// The ε_e regularisation keeps the on-field turn rate within g²v/2 as well.
    #[test]
    fn regularised_turn_rate_stays_below_p13_bound() {
        for i in 0..1000 {
            let e = (i as f64 - 500.0) * 1e-3;
            let r = FIELD.turn_rate(e, 20.0, FIELD.heading(e, 0.0)).abs();
            assert!(r <= 10.0 + 1e-12, "e = {e}: {r}");
        }
    }

    /// The feed-forward has the sign that keeps θ_e's derivative −K_w sgn√ (4.9 vs 4.11): moving
    /// left (away from a path on the right) turns the field, and the law, to the right.
    #[test]
    fn feed_forward_sign_matches_field_derivative() {
        let (e, v, dt) = (2.0, 10.0, 1e-7);
        let heading: f64 = 0.3; // moving left: e grows
        let e_next = e + v * heading.sin() * dt;
        let numeric = (FIELD.heading(e_next, 0.0) - FIELD.heading(e, 0.0)) / dt;
        let analytic = FIELD.turn_rate(e, v, heading);
        assert!(analytic < 0.0);
        assert!((numeric - analytic).abs() < 1e-5, "{numeric} vs {analytic}");
    }

    proptest! {
        /// P14: θ_f(0) = θ_d; θ_f − θ_d is odd in e and decreasing, and tends to ∓π/2 as
        /// e → ±∞.
        #[test]
        fn p14_field_is_odd_monotone_and_saturates(
            theta_d in -PI..PI, e in 1e-6..1e3f64, de in 1e-6..10.0f64,
            g in 0.1..5.0f64, c in 1.0..4.0f64,
        ) {
            let f = UniVectorField { g, c, eps_e_cm: 0.1 };
            prop_assert_eq!(f.heading(0.0, theta_d), theta_d);
            let d = |x: f64| f.heading(x, theta_d) - theta_d;
            prop_assert!((d(e) + d(-e)).abs() < 1e-12);
            prop_assert!(d(e + de) < d(e) && d(-e) < d(-e - de));
            prop_assert!(d(e) < 0.0 && d(e) > -PI / 2.0);
            prop_assert!((f.heading(1e30, theta_d) - theta_d + PI / 2.0).abs() < 1e-6);
            prop_assert!((f.heading(-1e30, theta_d) - theta_d - PI / 2.0).abs() < 1e-6);
        }

        /// P15 (continuous time): integrating θ̇_e = −K_w sgn(θ_e)√|θ_e| finely, V = θ_e²/2 never
        /// increases, θ_e follows (4.12) and reaches 0 by t_c = 2√|θ_e(0)|/K_w, not before.
        #[test]
        fn p15_heading_ode_reaches_zero_by_t_c(th0 in -PI..PI, k_w in 0.5..4.0f64) {
            prop_assume!(th0.abs() > 1e-3);
            let dt = 1e-5;
            let t_c = 2.0 * th0.abs().sqrt() / k_w;
            let mut th = th0;
            let mut t = 0.0;
            while t < t_c + 0.01 {
                // Midpoint (RK2) keeps the integration error far below the checked tolerance.
                let mid = th - 0.5 * dt * heading_feedback(th, k_w, false, dt);
                let next = th - dt * heading_feedback(mid, k_w, false, dt);
                // Away from the O(dt²) chatter band at 0, V strictly decreases.
                if th.abs() > (k_w * dt).powi(2) {
                    prop_assert!(next.abs() < th.abs());
                }
                th = next;
                t += dt;
                if t <= t_c {
                    let exact = th0.signum() * (th0.abs().sqrt() - k_w * t / 2.0).powi(2);
                    prop_assert!((th - exact).abs() < 1e-3, "t {t}: {th} vs {exact}");
                }
                if t <= 0.9 * t_c {
                    // Not before t_c: at 0.9 t_c (4.12) still leaves θ_e(0)/100.
                    prop_assert!(th.abs() > 0.5 * (th0.abs().sqrt() - k_w * t / 2.0).powi(2));
                }
            }
            prop_assert!(th.abs() < 1e-6, "θ_e(t_c) = {th}");
        }

        /// P16 (discrete time at T_r): V decreases while |θ_e| > (K_w T_r/2)², then stays within
        /// ±(K_w T_r/2)² and settles in a two-cycle of exactly that amplitude; with the
        /// anti-chatter clamp θ_e reaches 0.
        #[test]
        fn p16_discrete_heading_law_two_cycle(th0 in -PI..PI, k_w in 0.5..6.0f64) {
            prop_assume!(th0.abs() > 1e-3);
            let band = (k_w * TR / 2.0).powi(2);
            let mut th = th0;
            let mut inside = false;
            for _ in 0..4000 {
                let next = th - TR * heading_feedback(th, k_w, false, TR);
                if inside {
                    prop_assert!(next.abs() <= band * (1.0 + 1e-9));
                } else if th.abs() > band {
                    prop_assert!(next.abs() < th.abs());
                }
                inside |= next.abs() <= band;
                th = next;
            }
            prop_assert!(inside);
            // Landing exactly on 0 (|θ| = (K_w T_r)²) is the only way out of the cycle.
            if th != 0.0 {
                let next = th - TR * heading_feedback(th, k_w, false, TR);
                prop_assert!((th.abs() - band).abs() < 1e-9 * band.max(1e-12), "{th} vs {band}");
                prop_assert!((next + th).abs() < 1e-9);
            }
            let mut th = th0;
            for _ in 0..4000 {
                th -= TR * heading_feedback(th, k_w, true, TR);
            }
            prop_assert_eq!(th, 0.0);
        }
    }

    /// P16 with the spec's check_claims.py item 7: K_w = 4 chatters at 0.01 rad.
    #[test]
    fn p16_kw4_two_cycle_is_one_hundredth_rad() {
        let mut th: f64 = 2.0;
        for _ in 0..200 {
            th -= TR * heading_feedback(th, 4.0, false, TR);
        }
        assert!((th.abs() - 0.01).abs() < 1e-12, "{th}");
        let next = th - TR * heading_feedback(th, 4.0, false, TR);
        assert!((next + th).abs() < 1e-12);
    }

    /// P15 on the robot: integrating the unicycle under (4.8)–(4.9) with exact derivatives,
    /// θ_e = θ_f − θ_c follows (4.12) and locks on at t_c.
    #[test]
    fn p15_closed_loop_heading_error_follows_4_12() {
        let field = UniVectorField {
            eps_e_cm: 1e-12,
            ..FIELD
        };
        let (k_w, v, dt) = (1.5, 2.0, 1e-5);
        let (mut x, mut y, mut th) = (0.0f64, 10.0f64, 0.0f64);
        let theta_e = |y: f64, th: f64| wrap_angle(field.heading(y, 0.0) - th);
        let th0 = theta_e(y, th);
        let t_c = 2.0 * th0.abs().sqrt() / k_w;
        let mut t = 0.0;
        let mut v_prev = th0 * th0 / 2.0;
        while t < t_c + 0.2 {
            let te = theta_e(y, th);
            let w = heading_feedback(te, k_w, false, dt) + field.turn_rate(y, v, th);
            let mid = th + 0.5 * w * dt;
            x += v * mid.cos() * dt;
            y += v * mid.sin() * dt;
            th += w * dt;
            t += dt;
            let te = theta_e(y, th);
            if t < t_c - 0.01 {
                let exact = th0.signum() * (th0.abs().sqrt() - k_w * t / 2.0).powi(2);
                assert!((te - exact).abs() < 2e-3, "t {t}: {te} vs {exact}");
                assert!(te * te / 2.0 <= v_prev + 1e-12);
                v_prev = te * te / 2.0;
            }
        }
        assert!(theta_e(y, th).abs() < 1e-4, "{}", theta_e(y, th));
        assert!(x > 0.0 && y > 5.0);
    }

    #[test]
    fn heading_feedback_is_zero_at_zero_and_odd() {
        assert_eq!(heading_feedback(0.0, 1.5, false, TR), 0.0);
        assert_eq!(heading_feedback(0.25, 2.0, false, TR), 1.0);
        assert_eq!(heading_feedback(-0.25, 2.0, false, TR), -1.0);
        // The clamp |θ_e|/T_r binds below (K_w T_r)².
        assert_eq!(heading_feedback(0.001, 2.0, true, TR), 0.001 / TR);
        assert_eq!(heading_feedback(0.25, 2.0, true, TR), 1.0);
    }

    // --- Closed loop with the robot ---------------------------------------------------------

    /// P16 on the follower: rotating in place with an ideal actuator, the remaining rotation
    /// follows the discrete map exactly and settles in the ±(K_w T_r/2)² two-cycle; with the
    /// clamp it converges and the robot finishes.
    #[test]
    fn p16_rotation_in_place_follows_discrete_map() {
        let robot = RobotParams {
            alpha_max_rad_s2: 1e9,
            omega_max_rad_s: 1e3,
            ..table()
        };
        for anti_chatter in [false, true] {
            let params = PathParams {
                k_w: 4.0,
                eps_theta_rad: 1e-7,
                anti_chatter,
                ..PathParams::thesis()
            };
            let trace = simulate(
                &params,
                &robot,
                Pose::default(),
                &[(0.0, Twist::new(0.0, 2.0))],
                5.0,
                f64::INFINITY,
            );
            let mut th = 0.8;
            for out in trace.outs.iter().take(40) {
                if out.mode == FollowMode::Finished {
                    break;
                }
                assert_eq!(out.mode, FollowMode::RotateInPlace);
                assert!(
                    (out.heading_error_rad - th).abs() < 1e-9,
                    "{} vs {th}",
                    out.heading_error_rad
                );
                assert_eq!(out.target.v, 0.0);
                th -= TR * heading_feedback(th, 4.0, anti_chatter, TR);
            }
            let last = trace.outs.last().unwrap();
            if anti_chatter {
                assert_eq!(last.mode, FollowMode::Finished);
                assert!((trace.poses.last().unwrap().theta - 0.8).abs() < 1e-7);
            } else {
                assert_eq!(last.mode, FollowMode::RotateInPlace);
                assert!((last.heading_error_rad.abs() - 0.01).abs() < 1e-9);
            }
        }
    }

    /// P17: on a straight generated path with a 3 cm lateral offset, e → 0 and the trace stays
    /// within a tolerance of P_d whatever the command spacing T_p, with v ≤ 12 cm/s (§8.5(b)).
    #[test]
    fn p17_straight_path_offset_converges_for_every_spacing() {
        let robot = table();
        let params = PathParams::thesis();
        let cmds = straight(10.0, 40);
        for t_p in [0.05, 0.1, 0.2, 0.3] {
            let trace = simulate_from(
                &params,
                &robot,
                Pose::default(),
                Pose::new(0.0, 3.0, 0.0),
                &spaced(&cmds, t_p),
                20.0,
                12.0,
            );
            assert_eq!(trace.push_errors, 0);
            let errs = path_errors(&trace);
            let ys: Vec<f64> = trace.poses.iter().map(|p| p.y).collect();
            // Never further than the start, never more than 0.3 cm past the path.
            assert!(errs.iter().all(|&d| d <= 3.0 + 1e-9), "T_p {t_p}");
            let undershoot = ys.iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(undershoot > -0.3, "T_p {t_p}: overshoot {undershoot}");
            // Locked on within 4 s and staying there (the sampled law keeps a limit cycle of a
            // few hundredths of a centimetre against the angular-acceleration limit).
            let after = (4.0 / TR) as usize;
            let tail_max = errs[after..].iter().cloned().fold(0.0, f64::max);
            assert!(tail_max < 0.1, "T_p {t_p}: {tail_max}");
            assert!(trace.executed.iter().all(|t| t.v <= 12.0 + 1e-9));
            let end = *trace.poses.last().unwrap();
            assert!(end.distance(Pose::new(160.0, 0.0, 0.0)) < 0.5, "{end:?}");
        }
    }

    /// Closed loop on straights, both turns and a U-turn at 20 cm/s with K_w = 1.5, commands at
    /// the simulator's pace: the path error stays small (the thesis's law lags on curves: it has
    /// no curvature term, so the heading feedback needs θ_e ≈ (ω_c/K_w)² to turn); the curvature
    /// feed-forward halves it.
    #[test]
    fn closed_loop_mixed_path_tracks_within_centimetres() {
        let run = |curvature_feed_forward: bool| {
            let params = PathParams {
                curvature_feed_forward,
                ..PathParams::thesis()
            };
            let cmds = spaced(&mixed_path(20.0), T_S);
            let trace = simulate(
                &params,
                &table(),
                Pose::default(),
                &cmds,
                16.0,
                f64::INFINITY,
            );
            assert_eq!(trace.outs.last().unwrap().mode, FollowMode::Finished);
            assert_eq!(started(&trace.outs), (0..26).collect::<Vec<_>>());
            let end = *trace.poses.last().unwrap();
            assert!(end.distance(*trace.path.last().unwrap()) < 0.5, "{end:?}");
            // Path error while driving, against the whole generated polyline.
            let errs: Vec<f64> = path_errors(&trace)
                .into_iter()
                .zip(&trace.outs)
                .filter(|(_, o)| o.mode == FollowMode::Line)
                .map(|(d, _)| d)
                .collect();
            let lateral = rms(trace.outs.iter().map(|o| o.lateral_error_cm));
            (
                rms(errs.iter().copied()),
                errs.iter().cloned().fold(0.0, f64::max),
                lateral,
            )
        };
        let (rms_thesis, max_thesis, lat_thesis) = run(false);
        let (rms_ff, max_ff, lat_ff) = run(true);
        let report = format!(
            "thesis rms {rms_thesis:.3} max {max_thesis:.3} lateral rms {lat_thesis:.3}; \
             curvature ff rms {rms_ff:.3} max {max_ff:.3} lateral rms {lat_ff:.3}"
        );
        assert!(rms_thesis < 1.0 && max_thesis < 3.0, "{report}");
        assert!(rms_ff < 0.6 * rms_thesis && max_ff < max_thesis, "{report}");
    }

    /// During a backlog catch-up (all commands at once, v_max) the thesis's law cuts the U-turn;
    /// the curvature feed-forward makes the error smaller.
    #[test]
    fn curvature_feed_forward_reduces_u_turn_error_in_catch_up() {
        let w = PI / (4.0 * T_S);
        let mut cmds = straight(20.0, 5);
        cmds.extend([Twist::new(20.0, w); 4]);
        cmds.extend(straight(20.0, 5));
        let all_at_once: Vec<_> = cmds.iter().map(|&u| (0.0, u)).collect();
        let run = |ff: bool| {
            let params = PathParams {
                curvature_feed_forward: ff,
                ..PathParams::thesis()
            };
            let trace = simulate(
                &params,
                &table(),
                Pose::default(),
                &all_at_once,
                10.0,
                f64::INFINITY,
            );
            let errs = path_errors(&trace);
            let v_peak = trace.executed.iter().map(|t| t.v).fold(0.0, f64::max);
            (
                rms(errs.iter().copied()),
                errs.iter().cloned().fold(0.0, f64::max),
                v_peak,
            )
        };
        let (rms_thesis, max_thesis, v_peak) = run(false);
        let (rms_ff, max_ff, _) = run(true);
        assert_eq!(v_peak, 30.0);
        assert!(max_thesis > 1.0, "thesis law max {max_thesis}");
        assert!(
            max_ff < 0.6 * max_thesis && rms_ff < rms_thesis,
            "thesis {rms_thesis}/{max_thesis}, ff {rms_ff}/{max_ff}"
        );
    }

    #[test]
    fn rotation_in_place_turns_on_the_spot_then_drives_on() {
        let mut cmds = straight(20.0, 3);
        cmds.extend([Twist::new(0.0, 2.0); 2]);
        cmds.extend(straight(20.0, 3));
        let trace = simulate(
            &PathParams::thesis(),
            &table(),
            Pose::default(),
            &spaced(&cmds, T_S),
            12.0,
            f64::INFINITY,
        );
        let corner = Pose::new(24.0, 0.0, 0.0);
        let rot: Vec<usize> = (0..trace.outs.len())
            .filter(|&i| trace.outs[i].mode == FollowMode::RotateInPlace)
            .collect();
        assert!(rot.len() > 5);
        for &i in &rot {
            assert_eq!(trace.outs[i].target.v, 0.0);
            assert!(
                trace.poses[i].distance(corner) < 0.5,
                "{:?}",
                trace.poses[i]
            );
        }
        let end = *trace.poses.last().unwrap();
        let path_end = *trace.path.last().unwrap();
        assert!(
            end.distance(path_end) < 0.5 && wrap_angle(end.theta - 1.6).abs() < 0.05,
            "{end:?}"
        );
        assert!(path_errors(&trace).iter().all(|&d| d < 1.0));
        assert_eq!(started(&trace.outs), (0..8).collect::<Vec<_>>());
    }

    /// Many zero-length segments in a row, in both directions and mixed with zero commands,
    /// never stall: the robot ends at the final heading.
    #[test]
    fn rotation_sequences_do_not_stall() {
        let cmds = [
            Twist::new(0.0, 3.0),
            Twist::new(0.0, 3.0),
            Twist::ZERO,
            Twist::new(0.0, 3.0),
            Twist::new(0.0, -2.0),
            Twist::new(0.0, 0.01),
            Twist::new(0.0, -6.0),
        ];
        for all_at_once in [false, true] {
            let timed: Vec<_> = if all_at_once {
                cmds.iter().map(|&u| (0.0, u)).collect()
            } else {
                spaced(&cmds, T_S)
            };
            let trace = simulate(
                &PathParams::thesis(),
                &table(),
                Pose::default(),
                &timed,
                15.0,
                f64::INFINITY,
            );
            let heading: f64 = cmds.iter().map(|u| u.omega * T_S).sum();
            let end = *trace.poses.last().unwrap();
            assert_eq!(trace.outs.last().unwrap().mode, FollowMode::Finished);
            assert!(
                wrap_angle(end.theta - heading).abs() < 0.03,
                "{end:?} vs {heading}"
            );
            assert!(end.distance(Pose::default()) < 1e-9);
            assert_eq!(started(&trace.outs), (0..7).collect::<Vec<_>>());
        }
    }

    #[test]
    fn reverse_commands_are_followed_backwards() {
        let mut cmds = straight(15.0, 4);
        cmds.extend(straight(-10.0, 4));
        cmds.extend([Twist::new(-10.0, 1.0); 2]);
        let trace = simulate(
            &PathParams::thesis(),
            &table(),
            Pose::default(),
            &spaced(&cmds, T_S),
            12.0,
            f64::INFINITY,
        );
        let rev: Vec<usize> = (0..trace.outs.len())
            .filter(|&i| trace.outs[i].mode == FollowMode::Reverse)
            .collect();
        assert!(rev.len() > 20);
        for &i in &rev {
            assert!(trace.outs[i].target.v <= 0.0);
        }
        // The robot never turns round: its heading stays the path's.
        let max_heading = trace
            .poses
            .iter()
            .map(|p| p.theta.abs())
            .fold(0.0, f64::max);
        assert!(max_heading < PI / 2.0, "{max_heading}");
        let end = *trace.poses.last().unwrap();
        let path_end = *trace.path.last().unwrap();
        assert!(end.distance(path_end) < 0.5, "{end:?} vs {path_end:?}");
        // Near the path the c = 2 field is steep: 0.3 cm off, it points 29° towards it.
        assert!(wrap_angle(end.theta - 0.8).abs() < 0.5, "{end:?}");
        assert!(path_errors(&trace).iter().all(|&d| d < 1.0));
    }

    /// Δs → 0 gives a smooth stop; new commands raise Δs and the robot resumes.
    #[test]
    fn end_of_path_stops_smoothly_and_resumes() {
        let mut timed = spaced(&straight(20.0, 5), T_S);
        timed.extend((0..3).map(|k| (6.0 + k as f64 * T_S, Twist::new(20.0, 0.0))));
        let trace = simulate(
            &PathParams::thesis(),
            &table(),
            Pose::default(),
            &timed,
            11.0,
            f64::INFINITY,
        );
        let at = |t: f64| (t / TR) as usize;
        // Stopped at the first end (40 cm) before the new commands.
        let stop = trace.poses[at(5.9)];
        assert!(
            (stop.x - 40.0).abs() <= 0.3 && trace.executed[at(5.9)].v == 0.0,
            "{stop:?}"
        );
        assert_eq!(trace.outs[at(5.9)].mode, FollowMode::Finished);
        // The approach is smooth: the target decreases monotonically once the commands end.
        let approach: Vec<f64> = trace.outs[at(2.5)..at(5.5)]
            .iter()
            .map(|o| o.target.v)
            .collect();
        assert!(
            approach.windows(2).all(|w| w[1] <= w[0] + 1e-9),
            "{approach:?}"
        );
        assert!(
            trace
                .executed
                .windows(2)
                .all(|w| (w[1].v - w[0].v).abs() <= 2.5 + 1e-9)
        );
        // Resumed and stopped again at 64 cm.
        assert_eq!(trace.outs[at(6.1)].mode, FollowMode::Line);
        assert!(trace.executed[at(6.5)].v > 5.0);
        let end = *trace.poses.last().unwrap();
        assert!((end.x - 64.0).abs() <= 0.3 && end.y.abs() < 1e-6, "{end:?}");
        assert_eq!(started(&trace.outs), (0..8).collect::<Vec<_>>());
    }

    /// Zero commands make no geometry: they are skipped (a backlog drives through them
    /// without stopping) but still reported for the feedback.
    #[test]
    fn zero_commands_are_skipped_but_reported() {
        let mut cmds = straight(20.0, 3);
        cmds.extend([Twist::ZERO; 3]);
        cmds.extend(straight(20.0, 3));
        let all_at_once: Vec<_> = cmds.iter().map(|&u| (0.0, u)).collect();
        let trace = simulate(
            &PathParams::thesis(),
            &table(),
            Pose::default(),
            &all_at_once,
            8.0,
            f64::INFINITY,
        );
        let spans: Vec<_> = trace
            .outs
            .iter()
            .filter_map(|o| o.started_commands)
            .collect();
        assert!(
            spans.contains(&CommandSpan { first: 3, last: 6 }),
            "{spans:?}"
        );
        assert_eq!(started(&trace.outs), (0..9).collect::<Vec<_>>());
        // Passing 24 cm (the zero commands) at speed.
        let i = trace.poses.iter().position(|p| p.x > 24.0).unwrap();
        assert!(trace.executed[i].v > 20.0);
        assert!(
            trace
                .poses
                .last()
                .unwrap()
                .distance(Pose::new(48.0, 0.0, 0.0))
                < 0.3
        );
    }

    /// started_commands reports every command once, in order, at its first segment's start,
    /// for every release and speed-law option.
    #[test]
    fn entry_pose_is_the_interpolated_crossing_of_the_start_line() {
        // 8 cm per command on the x axis, pushed faster than driven: every start of k ≥ 1 is
        // a crossing of the line x = 8k between two ticks.
        let cmds = straight(20.0, 10);
        let start = Pose::default();
        let trace = simulate(
            &PathParams::thesis(),
            &table(),
            start,
            &spaced(&cmds, 0.2),
            10.0,
            f64::INFINITY,
        );
        let mut checked = 0;
        for (i, o) in trace.outs.iter().enumerate() {
            let Some(s) = o.started_commands else {
                continue;
            };
            let entry = o.entry_pose.expect("a start reports where it happened");
            let pr = if i == 0 { start } else { trace.poses[i - 1] };
            if s.first == 0 {
                assert_eq!(entry, pr);
                continue;
            }
            let prev = if i < 2 { start } else { trace.poses[i - 2] };
            let line = 8.0 * s.first as f64;
            assert!(prev.x < line && pr.x >= line, "tick {i}: {prev:?} {pr:?}");
            assert!((entry.x - line).abs() < 1e-9, "tick {i}: {entry:?}");
            assert!(entry.x < pr.x || pr.x == line);
            checked += 1;
        }
        assert_eq!(checked, 9);
    }

    #[test]
    fn started_commands_are_reported_once_in_order() {
        let cmds = mixed_path(20.0);
        for release in [PathRelease::AllAtOnce, PathRelease::Progressive] {
            for speed_law in [SpeedLaw::Thesis, SpeedLaw::FeedForward] {
                let params = PathParams {
                    release,
                    speed_law,
                    ..PathParams::thesis()
                };
                let trace = simulate(
                    &params,
                    &table(),
                    Pose::default(),
                    &spaced(&cmds, T_S),
                    16.0,
                    f64::INFINITY,
                );
                assert_eq!(
                    started(&trace.outs),
                    (0..cmds.len() as u32).collect::<Vec<_>>()
                );
                for o in &trace.outs {
                    if let (Some(s), Some(a)) = (o.started_commands, o.active_command) {
                        assert_eq!(s.last, a);
                    }
                }
            }
        }
    }

    /// The release/speed-law ripple of §8.6: with all vertices at once the commanded v swings by
    /// a large part of v_c at each new command; progressive release or the feed-forward law
    /// remove most of it. Measured over a steady straight at v_c = 20 cm/s.
    #[test]
    fn speed_ripple_all_at_once_large_progressive_and_feed_forward_small() {
        let timed = spaced(&straight(20.0, 40), T_S);
        let window = |params: PathParams| {
            let trace = simulate(
                &params,
                &table(),
                Pose::default(),
                &timed,
                16.0,
                f64::INFINITY,
            );
            let steady = (6.0 / TR) as usize..(14.0 / TR) as usize;
            let target: Vec<f64> = trace.outs[steady.clone()]
                .iter()
                .map(|o| o.target.v)
                .collect();
            let executed: Vec<f64> = trace.executed[steady].iter().map(|t| t.v).collect();
            let spread = target.iter().cloned().fold(f64::MIN, f64::max)
                - target.iter().cloned().fold(f64::MAX, f64::min);
            let mean = executed.iter().sum::<f64>() / executed.len() as f64;
            (std_dev(&target), std_dev(&executed), spread, mean)
        };
        let all = window(PathParams::thesis());
        let prog = window(PathParams {
            release: PathRelease::Progressive,
            ..PathParams::thesis()
        });
        let ff = window(PathParams {
            speed_law: SpeedLaw::FeedForward,
            ..PathParams::thesis()
        });
        let report = format!(
            "(target std, executed std, target spread, mean) all {all:?}, progressive {prog:?}, ff {ff:?}"
        );
        assert!(all.2 > 0.5 * 20.0 && all.1 > 2.0, "{report}");
        for r in [prog, ff] {
            assert!(r.0 < 0.25 * all.0 && r.1 < 0.25 * all.1, "{report}");
        }
        // The robot drives the commanded 20 cm/s on average whatever the law.
        for r in [all, prog, ff] {
            assert!((r.3 - 20.0).abs() < 0.2, "{report}");
        }
    }

    /// A backlog released at once (all commands pushed together) is worked off at v_max.
    #[test]
    fn backlog_is_caught_up_at_v_max() {
        for release in [PathRelease::AllAtOnce, PathRelease::Progressive] {
            let params = PathParams {
                release,
                ..PathParams::thesis()
            };
            let all: Vec<_> = straight(10.0, 20).into_iter().map(|u| (0.0, u)).collect();
            let trace = simulate(&params, &table(), Pose::default(), &all, 8.0, f64::INFINITY);
            let at_max = trace.executed.iter().filter(|t| t.v == 30.0).count();
            // 80 cm at 30 cm/s: well before the 8 s the virtual robot took.
            let done = trace
                .outs
                .iter()
                .position(|o| o.mode == FollowMode::Finished)
                .unwrap();
            assert!(
                at_max > 30 && (done as f64) * TR < 4.5,
                "{release:?}: {at_max} ticks at v_max, done at {done}"
            );
        }
    }

    #[test]
    fn rate_limited_generator_path_is_the_virtual_robots() {
        let robot = table();
        let cmds = mixed_path(20.0);
        let mut virtual_robot = RobotLoop::new(robot, Pose::default());
        for &u in &cmds {
            for _ in 0..8 {
                virtual_robot.step(u, f64::INFINITY);
            }
        }
        let run = |curvature_feed_forward: bool| {
            let params = PathParams {
                generator_model: GeneratorModel::RateLimited,
                curvature_feed_forward,
                ..PathParams::thesis()
            };
            let trace = simulate(
                &params,
                &robot,
                Pose::default(),
                &spaced(&cmds, T_S),
                16.0,
                f64::INFINITY,
            );
            // [R-10]: P_d is the virtual robot's own path, acceleration limits included.
            assert_eq!(*trace.path.last().unwrap(), virtual_robot.pose());
            assert!(trace.poses.last().unwrap().distance(virtual_robot.pose()) < 0.5);
            let errs = path_errors(&trace);
            (
                rms(errs.iter().copied()),
                errs.iter().cloned().fold(0.0, f64::max),
            )
        };
        let thesis = run(false);
        let ff = run(true);
        // The thesis's law lags this U-turn more than the ideal one (see the report in
        // closed_loop_mixed_path_tracks_within_centimetres); the curvature term removes most.
        assert!(
            thesis.0 < 2.5 && thesis.1 < 8.0,
            "thesis {thesis:?}, ff {ff:?}"
        );
        assert!(
            ff.0 < 0.5 * thesis.0 && ff.1 < 0.6 * thesis.1,
            "thesis {thesis:?}, ff {ff:?}"
        );
    }

    #[test]
    fn full_buffer_refuses_commands_without_panicking() {
        let params = PathParams {
            capacity_vertices: 64,
            ..PathParams::thesis()
        };
        let all: Vec<_> = straight(20.0, 20).into_iter().map(|u| (0.0, u)).collect();
        let trace = simulate(&params, &table(), Pose::default(), &all, 5.0, f64::INFINITY);
        // Start vertex + 7 commands fill 57 of 64; the other 13 are refused.
        assert_eq!(trace.push_errors, 13);
        assert!(trace.outs.iter().all(|o| o.target.is_finite()));
        let mut tr = PathTracker::new(&params, &table(), T_S, Pose::default());
        let mut plant = RobotLoop::new(table(), Pose::default());
        for k in 0..7 {
            tr.push(k, Twist::new(20.0, 0.0)).unwrap();
        }
        assert!(matches!(
            tr.push(7, Twist::new(20.0, 0.0)),
            Err(crate::path::PathError::Full { k: 7, .. })
        ));
        for _ in 0..40 {
            let out = tr.step(plant.pose(), f64::INFINITY);
            plant.step(out.target, f64::INFINITY);
        }
        // Driven on: the traversed vertices make room again.
        tr.push(7, Twist::new(20.0, 0.0)).unwrap();
        assert!(tr.generator().dropped_vertices() > 0);
    }

    #[test]
    fn steps_do_not_grow_the_path_store() {
        let mut tr = PathTracker::new(
            &PathParams {
                capacity_vertices: 200,
                ..PathParams::thesis()
            },
            &table(),
            T_S,
            Pose::default(),
        );
        let mut plant = RobotLoop::new(table(), Pose::default());
        let cap = tr.generator().allocated_vertices();
        for s in 0..2000u32 {
            if s % 8 == 0 {
                let _ = tr.push(
                    s / 8,
                    Twist::new(20.0, if s % 64 < 32 { 1.0 } else { -1.0 }),
                );
            }
            let out = tr.step(plant.pose(), f64::INFINITY);
            plant.step(out.target, f64::INFINITY);
        }
        assert_eq!(tr.generator().allocated_vertices(), cap);
        assert!(tr.generator().len() <= 200);
    }

    /// The cached end of the run must not be reused when the robot has passed segments the
    /// cache never scanned (here: overshooting the path end, then passing a tiny rotation in
    /// the same tick the new commands arrive).
    #[test]
    fn run_end_is_rescanned_after_jumping_past_unscanned_segments() {
        let mut tr = PathTracker::new(&PathParams::thesis(), &table(), T_S, Pose::default());
        tr.push(0, Twist::new(20.0, 0.0)).unwrap();
        assert_eq!(tr.step(Pose::default(), f64::INFINITY).target.v, 20.0);
        tr.push(1, Twist::new(0.0, 0.1)).unwrap();
        tr.push(2, Twist::new(20.0, 0.0)).unwrap();
        let out = tr.step(Pose::new(8.5, 0.0, 0.04), f64::INFINITY);
        assert_eq!(
            out.started_commands,
            Some(CommandSpan { first: 1, last: 2 })
        );
        assert_eq!(out.mode, FollowMode::Line);
        assert!((out.remaining_cm - 7.5).abs() < 1e-3, "{out:?}");
        assert!((out.target.v - 2.5 * out.remaining_cm).abs() < 1e-9);
    }

    #[test]
    fn invalid_posture_stops_without_touching_path() {
        let mut tr = PathTracker::new(&PathParams::thesis(), &table(), T_S, Pose::default());
        tr.push(0, Twist::new(20.0, 0.0)).unwrap();
        let out = tr.step(Pose::new(f64::NAN, 0.0, 0.0), f64::INFINITY);
        assert_eq!(
            (out.mode, out.target, out.started_commands),
            (FollowMode::InvalidPosture, Twist::ZERO, None)
        );
        let out = tr.step(Pose::default(), f64::INFINITY);
        assert_eq!(
            out.started_commands,
            Some(CommandSpan { first: 0, last: 0 })
        );
        assert_eq!(out.target.v, 2.5 * 8.0);
    }

    #[test]
    fn forward_cap_limits_the_target_speed() {
        let mut tr = PathTracker::new(&PathParams::thesis(), &table(), T_S, Pose::default());
        tr.push(0, Twist::new(20.0, 0.0)).unwrap();
        assert_eq!(tr.step(Pose::default(), 10.0).target.v, 10.0);
        assert_eq!(tr.step(Pose::default(), f64::NAN).target.v, 0.0);
        assert_eq!(tr.step(Pose::default(), f64::INFINITY).target.v, 20.0);
    }

    fn twist_strategy(v_lo: f64) -> impl Strategy<Value = (f64, f64, u8)> {
        (v_lo..30.0f64, -6.0..6.0f64, 0u8..12)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Any finite forward command sequence, at any spacing, with any option: finite targets,
        /// |ω| ≤ ω_max and 0 ≤ v ≤ v_max.
        #[test]
        fn any_forward_commands_give_bounded_targets(
            cmds in proptest::collection::vec(twist_strategy(0.0), 1..25),
            opts in 0u8..64,
        ) {
            let params = PathParams {
                anti_chatter: opts & 1 != 0,
                curvature_feed_forward: opts & 2 != 0,
                speed_law: match (opts & 4 != 0, opts & 32 != 0) {
                    (_, true) => SpeedLaw::TimeScaled,
                    (true, false) => SpeedLaw::FeedForward,
                    (false, false) => SpeedLaw::Thesis,
                },
                release: if opts & 8 != 0 { PathRelease::Progressive } else { PathRelease::AllAtOnce },
                generator_model: if opts & 16 != 0 { GeneratorModel::RateLimited } else { GeneratorModel::Ideal },
                ..PathParams::thesis()
            };
            let robot = table();
            let mut t = 0.0;
            let timed: Vec<_> = cmds.iter().map(|&(v, w, gap)| { t += gap as f64 * TR; (t, Twist::new(v, w)) }).collect();
            let trace = simulate(&params, &robot, Pose::new(3.0, -2.0, 0.5), &timed, t + 20.0, f64::INFINITY);
            for o in &trace.outs {
                prop_assert!(o.target.is_finite() && o.lateral_error_cm.is_finite() && o.remaining_cm.is_finite());
                prop_assert!(o.target.omega.abs() <= robot.omega_max_rad_s);
                prop_assert!(o.target.v >= 0.0 && o.target.v <= robot.v_max_cm_s);
            }
            prop_assert!(trace.poses.iter().all(|p| p.is_finite()));
            prop_assert_eq!(started(&trace.outs), (0..cmds.len() as u32).collect::<Vec<_>>());
        }

        /// With reverse commands as well: still finite and |v| ≤ v_max.
        #[test]
        fn any_commands_give_bounded_targets(cmds in proptest::collection::vec(twist_strategy(-30.0), 1..25)) {
            let robot = table();
            let mut t = 0.0;
            let timed: Vec<_> = cmds.iter().map(|&(v, w, gap)| { t += gap as f64 * TR; (t, Twist::new(v, w)) }).collect();
            for params in [PathParams::thesis(), PathParams::default()] {
                let trace = simulate(&params, &robot, Pose::default(), &timed, t + 20.0, f64::INFINITY);
                for o in &trace.outs {
                    prop_assert!(o.target.is_finite());
                    prop_assert!(o.target.omega.abs() <= robot.omega_max_rad_s);
                    prop_assert!(o.target.v.abs() <= robot.v_max_cm_s);
                }
            }
        }
    }
}
