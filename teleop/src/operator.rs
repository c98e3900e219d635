//! Operator command sources: what the person at the local site does every local step i
//! (period T = 0.4 s, spec §0.3, §1.2). Each call yields one user command u_r(i) = (v, ω),
//! meaning "drive with (v, ω) for one period T", an operator stop, or "finished".
//!
//! Two sources:
//! - [`ScriptOperator`]: a fixed command script, segment by segment (the scripted user
//!   sequence of spec §15).
//! - [`WaypointOperator`]: a stand-in for a person who drives the virtual robot to goals on the
//!   virtual map, seeing the static map and the obstacle cells shown by the Environment
//!   Supervisor (spec §9), and re-planning around them with the [`GridPlanner`].
//!
//! Obstacle knowledge comes through [`OperatorView`], so this module depends on no map or
//! supervisor type. Neither source allocates after construction, reads a clock, does I/O or
//! logs; both are deterministic functions of their inputs.

use crate::kinematics::{Pose, Twist};
use crate::planner::{GridPlanner, PlanError, PlannerCreateError, PlannerParams};
use crate::validate::{Violations, join};
use serde::{Deserialize, Serialize};

/// What the operator can see at the moment of a step.
pub trait OperatorView {
    /// True when (x, y) (cm) is blocked in the static virtual map (or outside it).
    fn blocked(&self, x_cm: f64, y_cm: f64) -> bool;
    /// Calls `f` with the centre (cm) of every obstacle cell the supervisor shows (C = 1,
    /// eq. 4.18).
    fn for_each_reported_cell(&self, f: &mut dyn FnMut(f64, f64));
    /// Changes whenever the set of reported cells changes.
    fn reported_cells_version(&self) -> u64;
    /// Size of the virtual map (cm): x in [0, width], y in [0, height].
    fn map_size_cm(&self) -> (f64, f64);
}

/// One operator decision for step i.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OperatorAction {
    /// Send u_r(i) = this twist, to be driven for one period T.
    Drive(Twist),
    /// Operator stop: halts the robot (bypasses the command queue).
    Stop,
    /// The script or the goal list is finished; nothing more will be sent.
    Done,
}

/// A source of user commands, called once per local step i.
pub trait Operator {
    /// The command for step i, given the virtual robot's current posture P_e(i) and what the
    /// operator can see at that moment.
    fn next_command(&mut self, i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction;
}

// ---------------------------------------------------------------------------------------------
// Script

/// One segment of a command script: drive (v, ω) for `periods` periods T.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ScriptSegment {
    /// Forward speed (cm/s).
    pub v_cm_s: f64,
    /// Turn rate (rad/s, positive left).
    pub omega_rad_s: f64,
    /// Number of commands (periods T) with these values.
    pub periods: u32,
}

impl Default for ScriptSegment {
    /// A one-period pause.
    fn default() -> Self {
        Self {
            v_cm_s: 0.0,
            omega_rad_s: 0.0,
            periods: 1,
        }
    }
}

impl ScriptSegment {
    /// Checks the values are finite and of a sane size; the robot saturates anything above
    /// its limits (spec §2.3), so a script may ask for more on purpose.
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "v-cm-s", self.v_cm_s, -1000.0, 1000.0);
        v.range(prefix, "omega-rad-s", self.omega_rad_s, -100.0, 100.0);
        v.range_int(prefix, "periods", i64::from(self.periods), 0, 1_000_000);
    }
}

/// Validates every segment of a script, reporting `prefix[n].field`.
pub fn validate_script(segments: &[ScriptSegment], prefix: &str, v: &mut Violations) {
    for (n, s) in segments.iter().enumerate() {
        s.validate(&format!("{prefix}[{n}]"), v);
    }
}

/// Plays a command script: each segment's command `periods` times, then [`OperatorAction::Done`]
/// for ever. Segments with 0 periods are skipped. Ignores the posture and the view.
#[derive(Debug, Clone)]
pub struct ScriptOperator {
    segments: Vec<ScriptSegment>,
    segment: usize,
    used_in_segment: u32,
    issued: u64,
}

impl ScriptOperator {
    pub fn new(segments: Vec<ScriptSegment>) -> Self {
        Self {
            segments,
            segment: 0,
            used_in_segment: 0,
            issued: 0,
        }
    }

    /// Sum of the segments' periods: the number of Drive commands the script yields.
    pub fn total_periods(&self) -> u64 {
        self.segments.iter().map(|s| u64::from(s.periods)).sum()
    }

    /// Drive commands issued so far.
    pub fn issued(&self) -> u64 {
        self.issued
    }

    pub fn segments(&self) -> &[ScriptSegment] {
        &self.segments
    }
}

impl Operator for ScriptOperator {
    fn next_command(&mut self, _i: u32, _pe: Pose, _view: &dyn OperatorView) -> OperatorAction {
        while let Some(s) = self.segments.get(self.segment) {
            if self.used_in_segment < s.periods {
                self.used_in_segment += 1;
                self.issued += 1;
                return OperatorAction::Drive(Twist::new(s.v_cm_s, s.omega_rad_s));
            }
            self.segment += 1;
            self.used_in_segment = 0;
        }
        OperatorAction::Done
    }
}

// ---------------------------------------------------------------------------------------------
// Waypoint operator

/// A goal of the waypoint operator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Goal {
    pub x_cm: f64,
    pub y_cm: f64,
    /// Accepted for scenario files but ignored: the operator only drives to the position.
    #[serde(default)]
    pub heading_rad: Option<f64>,
}

impl Goal {
    pub const fn new(x_cm: f64, y_cm: f64) -> Self {
        Self {
            x_cm,
            y_cm,
            heading_rad: None,
        }
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "x-cm", self.x_cm, 0.0, 100_000.0);
        v.range(prefix, "y-cm", self.y_cm, 0.0, 100_000.0);
        if let Some(h) = self.heading_rad {
            v.range(prefix, "heading-rad", h, -10.0, 10.0);
        }
    }
}

/// Largest [`WaypointParams::laps`]: bounds the goal sequence a trace lists.
pub const MAX_LAPS: i64 = 10_000;

/// The goals in the order the operator drives them: the list `laps` times.
pub fn goal_sequence(goals: &[Goal], laps: u32) -> impl Iterator<Item = &Goal> + '_ {
    goals
        .iter()
        .cycle()
        .take(goals.len().saturating_mul(laps as usize))
}

/// Parameters of the [`WaypointOperator`]. The operator is not part of the thesis; the
/// defaults describe a careful person driving a Table 4.4 robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct WaypointParams {
    /// The local step T (s), Table 4.4: every command is driven for this long.
    pub period_s: f64,
    /// Cruise speed on straight stretches (cm/s); half of v_max = 30 cm/s (Table 4.4).
    pub cruise_v_cm_s: f64,
    /// Least forward speed while driving an arc, so slowing down never stalls (cm/s).
    pub min_v_cm_s: f64,
    /// Largest |ω| commanded (rad/s); well below ω_max = 6 rad/s so the robot's
    /// α_max = 10 rad/s² reaches it within a fraction of T.
    pub max_omega_rad_s: f64,
    /// Pure-pursuit lookahead along the planned polyline (cm).
    pub lookahead_cm: f64,
    /// A goal counts as reached within this distance (cm).
    pub goal_tolerance_cm: f64,
    /// Turn in place when the bearing of the lookahead point exceeds this (rad).
    pub turn_in_place_above_rad: f64,
    /// Once turning in place, keep turning until the bearing is below this (rad): hysteresis
    /// against alternating between turning and driving.
    pub turn_in_place_until_rad: f64,
    /// Within this remaining path length the speed falls linearly towards the goal (cm).
    pub slow_down_radius_cm: f64,
    /// The robot's a_max (cm/s²), Table 4.4.
    pub a_max_cm_s2: f64,
    /// Fraction of a_max·T by which v may change between consecutive commands, so the delayed
    /// robot can follow each command within its period.
    pub accel_fraction: f64,
    /// Re-plan from the current posture when it is farther than this from the plan (cm).
    pub off_path_cm: f64,
    /// Re-plan at least this often (s); 0 disables periodic re-planning.
    pub replan_period_s: f64,
    /// When no plan exists for this long (s), give up the goal and go on to the next.
    pub give_up_after_s: f64,
    /// Send Stop instead of a command whose 0.4 s arc brings the centre closer than this to an
    /// obstacle cell (planner clearance) while getting closer than it is now (cm); 0 disables.
    /// Default: the body half-diagonal 5.3 cm plus 0.7 cm. It only acts when an obstacle is
    /// reported inside the inflation, e.g. right in front of the robot.
    pub stop_clearance_cm: f64,
    /// Re-plans for one goal after which the operator gives it up
    /// ([`GiveUpReason::TooManyReplans`]) and goes on to the next: in a narrow room, cells the
    /// supervisor keeps marking can make every new plan run into the next one. 0: no bound.
    pub give_up_after_replans: u32,
    /// How many times the goal list is driven, in order: after the last goal the operator
    /// drives to the first again (a long run that loops around the map). 1: once.
    pub laps: u32,
    pub planner: PlannerParams,
}

impl Default for WaypointParams {
    fn default() -> Self {
        Self {
            period_s: 0.4,
            cruise_v_cm_s: 15.0,
            min_v_cm_s: 2.0,
            max_omega_rad_s: 2.5,
            lookahead_cm: 12.0,
            goal_tolerance_cm: 5.0,
            turn_in_place_above_rad: 1.2,
            turn_in_place_until_rad: 0.3,
            slow_down_radius_cm: 20.0,
            a_max_cm_s2: 50.0,
            accel_fraction: 0.5,
            off_path_cm: 10.0,
            replan_period_s: 4.0,
            give_up_after_s: 20.0,
            stop_clearance_cm: 6.0,
            give_up_after_replans: 60,
            laps: 1,
            planner: PlannerParams::default(),
        }
    }
}

impl WaypointParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "period-s", self.period_s, 0.01, 10.0);
        v.range_open_low(prefix, "cruise-v-cm-s", self.cruise_v_cm_s, 0.0, 500.0);
        v.range(
            prefix,
            "min-v-cm-s",
            self.min_v_cm_s,
            0.0,
            self.cruise_v_cm_s,
        );
        v.range_open_low(prefix, "max-omega-rad-s", self.max_omega_rad_s, 0.0, 100.0);
        v.range(prefix, "lookahead-cm", self.lookahead_cm, 0.5, 500.0);
        v.range_open_low(
            prefix,
            "goal-tolerance-cm",
            self.goal_tolerance_cm,
            0.0,
            500.0,
        );
        // Arcs are only driven for bearings below π/2, where the pursuit arc is well defined.
        v.range(
            prefix,
            "turn-in-place-above-rad",
            self.turn_in_place_above_rad,
            0.05,
            1.5,
        );
        v.range(
            prefix,
            "turn-in-place-until-rad",
            self.turn_in_place_until_rad,
            0.0,
            self.turn_in_place_above_rad,
        );
        v.range_open_low(
            prefix,
            "slow-down-radius-cm",
            self.slow_down_radius_cm,
            0.0,
            1000.0,
        );
        v.range_open_low(prefix, "a-max-cm-s2", self.a_max_cm_s2, 0.0, 10_000.0);
        v.range_open_low(prefix, "accel-fraction", self.accel_fraction, 0.0, 1.0);
        v.range_open_low(prefix, "off-path-cm", self.off_path_cm, 0.0, 1000.0);
        v.range(prefix, "replan-period-s", self.replan_period_s, 0.0, 3600.0);
        v.range(prefix, "give-up-after-s", self.give_up_after_s, 0.0, 3600.0);
        v.range(
            prefix,
            "stop-clearance-cm",
            self.stop_clearance_cm,
            0.0,
            100.0,
        );
        v.range_int(
            prefix,
            "give-up-after-replans",
            i64::from(self.give_up_after_replans),
            0,
            100_000,
        );
        v.range_int(prefix, "laps", i64::from(self.laps), 1, MAX_LAPS);
        self.planner.validate(&join(prefix, "planner"), v);
    }

    /// Largest change of v between two commands (cm/s): a_max·T·accel-fraction.
    pub fn dv_max_cm_s(&self) -> f64 {
        self.a_max_cm_s2 * self.period_s * self.accel_fraction
    }

    fn steps(&self, seconds: f64) -> u32 {
        (seconds / self.period_s)
            .round()
            .clamp(0.0, f64::from(u32::MAX)) as u32
    }
}

/// Why the operator last re-planned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplanReason {
    /// No plan for the current goal yet (first plan, new goal, or the last plan failed).
    NoPlan,
    /// The reported cells changed and the rest of the plan now crosses them.
    PathBlocked,
    /// The posture is farther than `off-path-cm` from the plan.
    OffPath,
    /// `replan-period-s` elapsed.
    Periodic,
}

/// Why the operator gave up a goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GiveUpReason {
    /// No plan existed for `give-up-after-s`.
    NoPlan,
    /// `give-up-after-replans` re-plans did not get there.
    TooManyReplans,
}

impl std::fmt::Display for GiveUpReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            GiveUpReason::NoPlan => "no plan to the goal for give-up-after-s",
            GiveUpReason::TooManyReplans => "give-up-after-replans re-plans did not reach the goal",
        })
    }
}

/// Counters of what the operator did, for tests and reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OperatorStats {
    /// Calls of `next_command` before Done.
    pub steps: u32,
    /// Plans attempted, for any [`ReplanReason`].
    pub plans: u32,
    /// Plans that found no path (each answered with Stop).
    pub plans_failed: u32,
    /// Re-plans because changed reported cells blocked the rest of the plan.
    pub replans_blocked: u32,
    /// Re-plans because the posture was farther than `off-path-cm` from the plan.
    pub replans_off_path: u32,
    /// Re-plans because `replan-period-s` elapsed.
    pub replans_periodic: u32,
    /// Stop actions sent (failed plans and safety stops).
    pub stops: u32,
    /// Stops sent because the pursuit arc would have closed in on an obstacle.
    pub safety_stops: u32,
    /// Steps held in place (turning towards a new plan, no Stop) because the pursuit arc
    /// would have closed in on an obstacle.
    pub safety_holds: u32,
    /// Commands that turned in place.
    pub turn_in_place_steps: u32,
}

/// Drives the virtual robot to a list of goals, re-planning around what it can see.
///
/// Every step: refresh the planner's obstacle cells when the reported set changed; mark goals
/// within `goal-tolerance-cm` as reached (Done after the last); re-plan when there is no plan,
/// when the changed cells block the rest of the plan, when off the plan, or periodically; then
/// follow the plan with pure pursuit: the command is the one 0.4 s arc (v, ω = κ·v) of the
/// circle that leaves the robot tangent to its heading and passes through the lookahead point,
/// κ = 2·sin α / D (bearing α, distance D). Above `turn-in-place-above-rad` it turns in place
/// (v → 0, ω = α/T, capped). v is at most cruise·cos α, falls linearly within
/// `slow-down-radius-cm` of the goal (path length), keeps |κ|·v ≤ max-omega, and never passes
/// the lookahead point (arc length ≤ v·T); it then changes by at most a_max·T·accel-fraction
/// per command. A command whose arc would close in on an obstacle within `stop-clearance-cm`
/// becomes a Stop followed by a fresh plan. When planning fails it sends Stop, retries every
/// step, and after `give-up-after-s` skips the goal.
#[derive(Debug)]
pub struct WaypointOperator {
    params: WaypointParams,
    goals: Vec<Goal>,
    next_goal: usize,
    reached: u32,
    skipped: u32,
    planner: GridPlanner,
    has_plan: bool,
    /// Progress along the plan: segment index and parameter in [0, 1].
    seg: usize,
    seg_t: f64,
    seen_version: Option<u64>,
    steps_since_plan: u32,
    failing_steps: u32,
    prev_v: f64,
    turning: bool,
    done: bool,
    last_reason: Option<ReplanReason>,
    last_plan_error: Option<PlanError>,
    last_give_up: Option<GiveUpReason>,
    /// Plans made for the current goal.
    goal_plans: u32,
    /// A Stop was sent and the operator has not driven forward since: a further unsafe arc or
    /// failed plan is held in place instead of stopped again (each Stop starts a new epoch).
    stopped: bool,
    stats: OperatorStats,
}

impl WaypointOperator {
    /// Allocates the planner for the view's map and samples its static obstacles.
    ///
    /// # Panics
    /// When the map size or the planner parameters are invalid (see [`WaypointOperator::try_new`]).
    pub fn new(params: &WaypointParams, goals: &[Goal], view: &dyn OperatorView) -> Self {
        match Self::try_new(params, goals, view) {
            Ok(o) => o,
            Err(e) => panic!("WaypointOperator::new: {e}"),
        }
    }

    pub fn try_new(
        params: &WaypointParams,
        goals: &[Goal],
        view: &dyn OperatorView,
    ) -> Result<Self, PlannerCreateError> {
        let (w, h) = view.map_size_cm();
        let mut planner = GridPlanner::try_new(&params.planner, w, h)?;
        planner.set_obstacles(|x, y| view.blocked(x, y));
        Ok(Self {
            params: *params,
            goals: goals.to_vec(),
            next_goal: 0,
            reached: 0,
            skipped: 0,
            planner,
            has_plan: false,
            seg: 0,
            seg_t: 0.0,
            seen_version: None,
            steps_since_plan: 0,
            failing_steps: 0,
            prev_v: 0.0,
            turning: false,
            done: false,
            last_reason: None,
            last_plan_error: None,
            last_give_up: None,
            goal_plans: 0,
            stopped: false,
            stats: OperatorStats::default(),
        })
    }

    pub fn params(&self) -> &WaypointParams {
        &self.params
    }

    /// Goals reached so far, every lap counted.
    pub fn goals_reached(&self) -> u32 {
        self.reached
    }

    /// Goals given up because no plan existed for `give-up-after-s`.
    pub fn goals_skipped(&self) -> u32 {
        self.skipped
    }

    /// The goal being driven to, or `None` when all are done (every lap).
    pub fn current_goal(&self) -> Option<(f64, f64)> {
        let total = self.goals.len().saturating_mul(self.params.laps as usize);
        (self.next_goal < total)
            .then(|| &self.goals[self.next_goal % self.goals.len()])
            .map(|g| (g.x_cm, g.y_cm))
    }

    /// The goals still to drive to, the current one first, in order (every lap).
    pub fn remaining_goals(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        let total = self.goals.len().saturating_mul(self.params.laps as usize);
        (self.next_goal..total).map(|k| {
            let g = &self.goals[k % self.goals.len()];
            (g.x_cm, g.y_cm)
        })
    }

    /// The current plan's waypoints (cm), start and goal included; empty without a plan.
    pub fn plan_waypoints(&self) -> &[(f64, f64)] {
        if self.has_plan {
            self.planner.waypoints()
        } else {
            &[]
        }
    }

    /// The planner, for plotting its occupancy or checking a posture against it.
    pub fn planner(&self) -> &GridPlanner {
        &self.planner
    }

    pub fn stats(&self) -> OperatorStats {
        self.stats
    }

    pub fn last_replan_reason(&self) -> Option<ReplanReason> {
        self.last_reason
    }

    pub fn last_plan_error(&self) -> Option<PlanError> {
        self.last_plan_error
    }

    /// Why the operator last gave a goal up.
    pub fn last_give_up(&self) -> Option<GiveUpReason> {
        self.last_give_up
    }

    /// Skips the current goal for `reason`.
    fn give_up(&mut self, reason: GiveUpReason) {
        self.skipped += 1;
        self.next_goal += 1;
        self.failing_steps = 0;
        self.goal_plans = 0;
        self.has_plan = false;
        self.last_give_up = Some(reason);
    }

    /// True while the last command was a turn in place.
    pub fn turning_in_place(&self) -> bool {
        self.turning
    }

    fn refresh_cells(&mut self, view: &dyn OperatorView) -> bool {
        let version = view.reported_cells_version();
        if self.seen_version == Some(version) {
            return false;
        }
        self.seen_version = Some(version);
        self.planner.clear_extra();
        let planner = &mut self.planner;
        view.for_each_reported_cell(&mut |x, y| planner.add_blocked_point(x, y));
        true
    }

    /// True when the plan from the current progress point to its end crosses only free cells.
    fn rest_of_plan_is_free(&self) -> bool {
        let wps = self.planner.waypoints();
        let mut from = lerp(wps[self.seg], wps[self.seg + 1], self.seg_t);
        for &to in &wps[self.seg + 1..] {
            if !self.planner.segment_is_free(from, to) {
                return false;
            }
            from = to;
        }
        true
    }

    fn stop(&mut self) -> OperatorAction {
        self.prev_v = 0.0;
        self.turning = false;
        self.stopped = true;
        self.stats.stops += 1;
        OperatorAction::Stop
    }

    /// Stop, unless already stopped since the last forward drive: then stand still without
    /// a new epoch.
    fn stop_or_hold(&mut self) -> OperatorAction {
        if !self.stopped {
            return self.stop();
        }
        self.prev_v = 0.0;
        self.turning = false;
        OperatorAction::Drive(Twist::ZERO)
    }

    /// False when driving `twist` for T would bring the centre within `stop-clearance-cm` of
    /// an obstacle cell while closing in on it (sampled every 1 cm of the arc).
    fn arc_is_safe(&self, pe: Pose, twist: Twist) -> bool {
        let min_cm = self.params.stop_clearance_cm;
        if min_cm <= 0.0 {
            return true;
        }
        let here = self.planner.clearance_cm(pe.x, pe.y).unwrap_or(0.0);
        let t = self.params.period_s;
        let n = (twist.v.abs() * t).ceil().clamp(1.0, 1000.0) as u32;
        (1..=n).all(|k| {
            let q = pe.advance(twist, t * f64::from(k) / f64::from(n));
            self.planner
                .clearance_cm(q.x, q.y)
                .is_some_and(|c| c >= min_cm || c >= here)
        })
    }

    /// The pursuit command towards `look` with `remaining_cm` of path left to the goal.
    fn pursue(&mut self, pe: Pose, look: (f64, f64), remaining_cm: f64) -> Twist {
        let p = &self.params;
        let (s, c) = pe.theta.sin_cos();
        let (dx, dy) = (look.0 - pe.x, look.1 - pe.y);
        // The lookahead point in the body frame.
        let bx = c * dx + s * dy;
        let by = -s * dx + c * dy;
        let d = bx.hypot(by);
        let alpha = if d > 1e-9 { by.atan2(bx) } else { 0.0 };
        if self.turning {
            self.turning = alpha.abs() > p.turn_in_place_until_rad;
        } else {
            self.turning = alpha.abs() > p.turn_in_place_above_rad;
        }
        let dv = p.dv_max_cm_s();
        let (v, omega) = if self.turning {
            self.stats.turn_in_place_steps += 1;
            let v = rate_limit(self.prev_v, 0.0, dv);
            let omega = (alpha / p.period_s).clamp(-p.max_omega_rad_s, p.max_omega_rad_s);
            (v, omega)
        } else {
            let kappa = if d > 1e-9 { 2.0 * by / (d * d) } else { 0.0 };
            // Arc length from the robot to the lookahead point along that circle.
            let arc_cm = if alpha.abs() < 1e-6 {
                d
            } else {
                d * alpha / alpha.sin()
            };
            let mut v_target = p.cruise_v_cm_s * alpha.cos();
            v_target = v_target.min(p.cruise_v_cm_s * remaining_cm / p.slow_down_radius_cm);
            v_target = v_target.max(p.min_v_cm_s);
            v_target = v_target.min(arc_cm / p.period_s);
            if kappa.abs() * v_target > p.max_omega_rad_s {
                v_target = p.max_omega_rad_s / kappa.abs();
            }
            let v = rate_limit(self.prev_v, v_target, dv);
            let omega = (kappa * v).clamp(-p.max_omega_rad_s, p.max_omega_rad_s);
            (v, omega)
        };
        self.prev_v = v;
        Twist::new(v, omega)
    }
}

impl Operator for WaypointOperator {
    fn next_command(&mut self, _i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction {
        if self.done {
            return OperatorAction::Done;
        }
        self.stats.steps += 1;
        let cells_changed = self.refresh_cells(view);
        let here = (pe.x, pe.y);
        // Goals already within tolerance are reached (several at once if they overlap).
        let goal = loop {
            let Some(goal) = self.current_goal() else {
                self.done = true;
                self.has_plan = false;
                self.prev_v = 0.0;
                return OperatorAction::Done;
            };
            if dist(here, goal) <= self.params.goal_tolerance_cm {
                self.reached += 1;
                self.next_goal += 1;
                self.has_plan = false;
                self.failing_steps = 0;
                self.goal_plans = 0;
                continue;
            }
            break goal;
        };

        // Where the robot is along the plan.
        let mut off_path = false;
        if self.has_plan {
            let window = self.params.lookahead_cm + self.params.off_path_cm;
            let (seg, t, d) = project(self.planner.waypoints(), self.seg, self.seg_t, here, window);
            self.seg = seg;
            self.seg_t = t;
            off_path = d > self.params.off_path_cm;
        }
        let replan_steps = self.params.steps(self.params.replan_period_s);
        let reason = if !self.has_plan {
            Some(ReplanReason::NoPlan)
        } else if cells_changed && !self.rest_of_plan_is_free() {
            Some(ReplanReason::PathBlocked)
        } else if off_path {
            Some(ReplanReason::OffPath)
        } else if replan_steps > 0 && self.steps_since_plan >= replan_steps {
            Some(ReplanReason::Periodic)
        } else {
            None
        };
        if let Some(reason) = reason {
            self.last_reason = Some(reason);
            match reason {
                ReplanReason::NoPlan => {}
                ReplanReason::PathBlocked => self.stats.replans_blocked += 1,
                ReplanReason::OffPath => self.stats.replans_off_path += 1,
                ReplanReason::Periodic => self.stats.replans_periodic += 1,
            }
            let bound = self.params.give_up_after_replans;
            if bound > 0 && self.goal_plans >= bound {
                self.give_up(GiveUpReason::TooManyReplans);
                return self.stop_or_hold();
            }
            self.goal_plans += 1;
            self.stats.plans += 1;
            self.steps_since_plan = 0;
            match self.planner.try_plan(here, goal) {
                Ok(wps) if wps.len() >= 2 => {
                    self.has_plan = true;
                    self.seg = 0;
                    self.seg_t = 0.0;
                    self.failing_steps = 0;
                    self.last_plan_error = None;
                }
                other => {
                    self.has_plan = false;
                    self.stats.plans_failed += 1;
                    self.last_plan_error = other.err();
                    self.failing_steps += 1;
                    if self.failing_steps >= self.params.steps(self.params.give_up_after_s) {
                        self.give_up(GiveUpReason::NoPlan);
                    }
                    return self.stop();
                }
            }
        }
        self.steps_since_plan += 1;

        let wps = self.planner.waypoints();
        let look = point_along(wps, self.seg, self.seg_t, self.params.lookahead_cm);
        let remaining = remaining_length(wps, self.seg, self.seg_t);
        let twist = self.pursue(pe, look, remaining);
        if !self.arc_is_safe(pe, twist) {
            self.has_plan = false;
            if !self.stopped {
                // A person who sees an obstacle right ahead stops first, then plans a way out.
                self.stats.safety_stops += 1;
                return self.stop();
            }
            // Already stopped for it (the guard may hold the real robot there too): another
            // Stop would only start another epoch and resync. Turn in place towards the plan
            // and plan again from there.
            self.stats.safety_holds += 1;
            self.prev_v = 0.0;
            self.turning = true;
            let omega = (bearing(pe, look) / self.params.period_s)
                .clamp(-self.params.max_omega_rad_s, self.params.max_omega_rad_s);
            return OperatorAction::Drive(Twist::new(0.0, omega));
        }
        if twist.v > 0.0 {
            self.stopped = false;
        }
        OperatorAction::Drive(twist)
    }
}

/// Bearing of `look` from `pe`, in the body frame (rad).
fn bearing(pe: Pose, look: (f64, f64)) -> f64 {
    let (s, c) = pe.theta.sin_cos();
    let (dx, dy) = (look.0 - pe.x, look.1 - pe.y);
    let (bx, by) = (c * dx + s * dy, -s * dx + c * dy);
    if bx.hypot(by) > 1e-9 {
        by.atan2(bx)
    } else {
        0.0
    }
}

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

fn lerp(a: (f64, f64), b: (f64, f64), t: f64) -> (f64, f64) {
    (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)
}

fn rate_limit(prev: f64, target: f64, step: f64) -> f64 {
    prev + (target - prev).clamp(-step, step)
}

/// The closest point of the polyline to `p`, searching forward from (seg, t) over at most
/// `window_cm` of path, never backwards. Returns (segment, parameter, distance).
fn project(
    wps: &[(f64, f64)],
    seg: usize,
    t: f64,
    p: (f64, f64),
    window_cm: f64,
) -> (usize, f64, f64) {
    let mut best = (seg, t, f64::INFINITY);
    let mut travelled = 0.0;
    for k in seg..wps.len().saturating_sub(1) {
        let (a, b) = (wps[k], wps[k + 1]);
        let len = dist(a, b);
        let lo = if k == seg { t } else { 0.0 };
        if k > seg && travelled > window_cm {
            break;
        }
        let tk = if len > 1e-12 {
            (((p.0 - a.0) * (b.0 - a.0) + (p.1 - a.1) * (b.1 - a.1)) / (len * len)).clamp(lo, 1.0)
        } else {
            1.0
        };
        let d = dist(p, lerp(a, b, tk));
        if d < best.2 {
            best = (k, tk, d);
        }
        travelled += len * (1.0 - lo);
    }
    best
}

/// The point `ahead_cm` along the polyline from (seg, t), or its end.
fn point_along(wps: &[(f64, f64)], seg: usize, t: f64, ahead_cm: f64) -> (f64, f64) {
    let mut left = ahead_cm;
    let mut from_t = t;
    for k in seg..wps.len().saturating_sub(1) {
        let (a, b) = (wps[k], wps[k + 1]);
        let len = dist(a, b);
        let avail = len * (1.0 - from_t);
        if avail >= left && len > 1e-12 {
            return lerp(a, b, from_t + left / len);
        }
        left -= avail;
        from_t = 0.0;
    }
    wps.last().copied().unwrap_or((0.0, 0.0))
}

/// Path length from (seg, t) to the end of the polyline.
fn remaining_length(wps: &[(f64, f64)], seg: usize, t: f64) -> f64 {
    let mut total = 0.0;
    for k in seg..wps.len().saturating_sub(1) {
        let len = dist(wps[k], wps[k + 1]);
        total += if k == seg { len * (1.0 - t) } else { len };
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    /// The body's half-diagonal 7.5/√2 (Table 4.4): the robot as a circle.
    const BODY_R_CM: f64 = 5.3;
    const T: f64 = 0.4;

    #[derive(Debug, Clone, Copy)]
    enum Shape {
        /// [x0, x1) × [y0, y1)
        Rect(f64, f64, f64, f64),
        /// centre, radius
        Circle(f64, f64, f64),
    }

    impl Shape {
        fn contains(&self, x: f64, y: f64) -> bool {
            match *self {
                Shape::Rect(x0, x1, y0, y1) => x >= x0 && x < x1 && y >= y0 && y < y1,
                Shape::Circle(cx, cy, r) => (x - cx).hypot(y - cy) <= r,
            }
        }
        fn distance(&self, x: f64, y: f64) -> f64 {
            match *self {
                Shape::Rect(x0, x1, y0, y1) => {
                    let dx = (x0 - x).max(x - x1).max(0.0);
                    let dy = (y0 - y).max(y - y1).max(0.0);
                    dx.hypot(dy)
                }
                Shape::Circle(cx, cy, r) => ((x - cx).hypot(y - cy) - r).max(0.0),
            }
        }
    }

    /// A static map of shapes plus a list of reported 1 cm cells.
    #[derive(Debug, Clone)]
    struct TestView {
        w: f64,
        h: f64,
        shapes: Vec<Shape>,
        reported: Vec<(f64, f64)>,
        version: u64,
    }

    impl TestView {
        fn new(w: f64, h: f64, shapes: Vec<Shape>) -> Self {
            Self {
                w,
                h,
                shapes,
                reported: Vec::new(),
                version: 0,
            }
        }

        fn room() -> Self {
            // 312 × 153 cm (Table 4.4) with two boxes that force a slalom.
            Self::new(
                312.0,
                153.0,
                vec![
                    Shape::Rect(90.0, 130.0, 0.0, 95.0),
                    Shape::Rect(190.0, 230.0, 58.0, 153.0),
                ],
            )
        }

        /// Distance from (x, y) to the nearest static shape, reported cell (as a 1 cm square)
        /// or the map border.
        fn clearance(&self, x: f64, y: f64) -> f64 {
            let border = x.min(y).min(self.w - x).min(self.h - y);
            let s = self
                .shapes
                .iter()
                .map(|s| s.distance(x, y))
                .fold(border, f64::min);
            self.reported
                .iter()
                .map(|&(cx, cy)| Shape::Rect(cx - 0.5, cx + 0.5, cy - 0.5, cy + 0.5).distance(x, y))
                .fold(s, f64::min)
        }
    }

    impl OperatorView for TestView {
        fn blocked(&self, x: f64, y: f64) -> bool {
            x < 0.0
                || y < 0.0
                || x > self.w
                || y > self.h
                || self.shapes.iter().any(|s| s.contains(x, y))
        }
        fn for_each_reported_cell(&self, f: &mut dyn FnMut(f64, f64)) {
            for &(x, y) in &self.reported {
                f(x, y);
            }
        }
        fn reported_cells_version(&self) -> u64 {
            self.version
        }
        fn map_size_cm(&self) -> (f64, f64) {
            (self.w, self.h)
        }
    }

    #[derive(Debug, Default)]
    struct Run {
        steps: u32,
        done: bool,
        stops: u32,
        min_clearance_cm: f64,
        /// 1 cm samples of the trace whose cell is not free in the planner (inflation entered).
        inflated_samples: u32,
        samples: u32,
        twists: Vec<Twist>,
        end: Pose,
    }

    /// Closed loop with an ideal unicycle: the posture advances by exactly the command.
    /// `event(i, pose, view)` may change the view before step i. Checks command feasibility
    /// on every step and records the clearance of the body along the traced arcs (1 cm samples).
    fn run(
        op: &mut WaypointOperator,
        view: &mut TestView,
        start: Pose,
        max_steps: u32,
        mut event: impl FnMut(u32, Pose, &mut TestView),
    ) -> Run {
        let p = *op.params();
        let mut r = Run {
            min_clearance_cm: f64::INFINITY,
            ..Run::default()
        };
        let mut pose = start;
        let mut prev_v = op.prev_v;
        for i in 0..max_steps {
            event(i, pose, view);
            let action = op.next_command(i, pose, view);
            r.steps = i + 1;
            let twist = match action {
                OperatorAction::Done => {
                    r.done = true;
                    r.steps = i;
                    break;
                }
                OperatorAction::Stop => {
                    r.stops += 1;
                    prev_v = 0.0;
                    continue;
                }
                OperatorAction::Drive(t) => t,
            };
            assert!(twist.is_finite());
            assert!(twist.v >= 0.0, "step {i}: reverse {twist:?}");
            assert!(
                (twist.v - prev_v).abs() <= p.dv_max_cm_s() + 1e-9,
                "step {i}: dv {} -> {}",
                prev_v,
                twist.v
            );
            assert!(
                twist.omega.abs() <= p.max_omega_rad_s + 1e-12,
                "step {i}: {twist:?}"
            );
            prev_v = twist.v;
            r.twists.push(twist);
            let n = (twist.v * T).ceil().max(1.0) as usize;
            for k in 1..=n {
                let q = pose.advance(twist, T * k as f64 / n as f64);
                r.min_clearance_cm = r.min_clearance_cm.min(view.clearance(q.x, q.y));
                r.samples += 1;
                if !op.planner().is_free(q.x, q.y) {
                    r.inflated_samples += 1;
                }
            }
            pose = pose.advance(twist, T);
        }
        r.end = pose;
        r
    }

    fn room_goals() -> [Goal; 3] {
        [
            Goal::new(160.0, 125.0),
            Goal::new(280.0, 30.0),
            Goal {
                heading_rad: Some(FRAC_PI_2),
                ..Goal::new(40.0, 130.0)
            },
        ]
    }

    #[test]
    fn waypoint_operator_reaches_three_goals_in_the_room_without_collision() {
        let mut view = TestView::room();
        let goals = room_goals();
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        assert_eq!(op.current_goal(), Some((160.0, 125.0)));
        let before = op.planner().buffer_capacities();
        let r = run(
            &mut op,
            &mut view,
            Pose::new(25.0, 25.0, 0.0),
            400,
            |_, _, _| {},
        );
        assert!(r.done, "not done after {} steps: {:?}", r.steps, op.stats());
        assert_eq!(op.goals_reached(), 3);
        assert_eq!(op.goals_skipped(), 0);
        assert_eq!(op.current_goal(), None);
        assert!(r.end.distance(Pose::new(40.0, 130.0, 0.0)) <= 5.0);
        assert!(
            r.min_clearance_cm >= BODY_R_CM,
            "collision: {}",
            r.min_clearance_cm
        );
        assert_eq!(r.stops, 0);
        assert!(r.steps <= 220, "{} steps", r.steps);
        assert_eq!(op.planner().buffer_capacities(), before);
        // Measured: 119 steps (47.6 s), body clearance 11.1 cm, no sample inside the inflation.
        assert_eq!(r.inflated_samples, 0);
        // After Done the operator stays done.
        assert_eq!(
            op.next_command(r.steps + 1, r.end, &view),
            OperatorAction::Done
        );
        assert!(op.plan_waypoints().is_empty());
    }

    #[test]
    fn waypoint_operator_drives_the_goal_list_laps_times_then_is_done() {
        let mut view = TestView::room();
        let goals = [Goal::new(160.0, 125.0), Goal::new(280.0, 30.0)];
        let params = WaypointParams {
            laps: 3,
            ..WaypointParams::default()
        };
        let mut op = WaypointOperator::new(&params, &goals, &view);
        // Which goal is current at every step: it must cycle A, B, A, B, A, B.
        let mut order: Vec<(f64, f64)> = Vec::new();
        let mut probe = WaypointOperator::new(&params, &goals, &view);
        let mut pose = Pose::new(25.0, 25.0, 0.0);
        for i in 0..1000 {
            if let Some(g) = probe.current_goal()
                && order.last() != Some(&g)
            {
                order.push(g);
            }
            match probe.next_command(i, pose, &view) {
                OperatorAction::Drive(t) => pose = pose.advance(t, T),
                OperatorAction::Stop => {}
                OperatorAction::Done => break,
            }
        }
        let a = (160.0, 125.0);
        let b = (280.0, 30.0);
        assert_eq!(order, vec![a, b, a, b, a, b]);
        let r = run(
            &mut op,
            &mut view,
            Pose::new(25.0, 25.0, 0.0),
            1000,
            |_, _, _| {},
        );
        assert!(r.done, "not done after {} steps: {:?}", r.steps, op.stats());
        assert_eq!(op.goals_reached(), 6);
        assert_eq!(op.current_goal(), None);
        assert!(r.end.distance(Pose::new(280.0, 30.0, 0.0)) <= 5.0);
        assert!(r.min_clearance_cm >= BODY_R_CM);
        // One lap (the default) stops after the list.
        let mut once = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let r1 = run(
            &mut once,
            &mut view,
            Pose::new(25.0, 25.0, 0.0),
            1000,
            |_, _, _| {},
        );
        assert!(r1.done);
        assert_eq!(once.goals_reached(), 2);
        assert!(r1.steps < r.steps);
        let seq: Vec<(f64, f64)> = goal_sequence(&goals, 3).map(|g| (g.x_cm, g.y_cm)).collect();
        assert_eq!(seq, order);
        assert_eq!(goal_sequence(&goals, 1).count(), 2);
        assert_eq!(goal_sequence(&[], 5).count(), 0);
    }

    /// A wall of reported 1 cm cells across the straight path, shown when the robot gets
    /// within `show_at_cm` of it.
    fn reported_wall_run(show_at_cm: f64) -> (Run, WaypointOperator, TestView) {
        let mut view = TestView::new(312.0, 153.0, vec![]);
        let goals = [Goal::new(280.0, 76.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let wall: Vec<(f64, f64)> = (0..3)
            .flat_map(|dx| (0..76).map(move |dy| (150.5 + f64::from(dx), 40.5 + f64::from(dy))))
            .collect();
        let mut shown = false;
        let r = run(
            &mut op,
            &mut view,
            Pose::new(30.0, 76.0, 0.0),
            300,
            |_, pose, v| {
                if !shown && pose.x >= 150.0 - show_at_cm {
                    v.reported.clone_from(&wall);
                    v.version += 1;
                    shown = true;
                }
            },
        );
        assert!(shown);
        (r, op, view)
    }

    #[test]
    fn waypoint_operator_replans_around_reported_cells_and_reaches_goal() {
        // Measured: 49, 54 and 56 steps; body clearance 11.9, 12.8 and 10.7 cm.
        for show_at in [60.0, 30.0, 15.0] {
            let (r, op, view) = reported_wall_run(show_at);
            assert!(r.done, "{show_at}: not done after {} steps", r.steps);
            assert_eq!(op.goals_reached(), 1);
            assert!(op.stats().replans_blocked >= 1, "{:?}", op.stats());
            assert_eq!(view.reported.len(), 228);
            // The clearance includes the reported cells: the body never entered them.
            assert!(
                r.min_clearance_cm >= BODY_R_CM,
                "{show_at}: clearance {} {:?}",
                r.min_clearance_cm,
                op.stats()
            );
            assert!(r.steps <= 150, "{show_at}: {} steps", r.steps);
            assert_eq!(r.inflated_samples, 0, "{show_at}");
        }
    }

    /// The guard holds the real robot in front of a wall the supervisor reported across the
    /// room: every plan fails, and after give-up-after-replans plans the goal is given up with
    /// that reason (long before give-up-after-s).
    #[test]
    fn waypoint_operator_held_before_an_obstacle_stops_once_then_gives_up_with_a_reason() {
        let mut view = TestView::new(312.0, 153.0, vec![]);
        // A wall across the room 4 cm in front of the robot's centre, with no way around.
        view.reported = (0..153).map(|y| (150.5, f64::from(y) + 0.5)).collect();
        view.version = 1;
        let params = WaypointParams {
            give_up_after_replans: 10,
            ..WaypointParams::default()
        };
        let goals = [Goal::new(280.0, 76.0), Goal::new(40.0, 76.0)];
        let mut op = WaypointOperator::new(&params, &goals, &view);
        let held = Pose::new(146.5, 76.0, 0.0);
        let mut stops = 0;
        let mut actions = 0;
        while op.goals_skipped() == 0 && actions < 200 {
            match op.next_command(actions, held, &view) {
                OperatorAction::Stop => stops += 1,
                OperatorAction::Drive(t) => assert!(t.v <= 0.0, "drove on at {t:?}"),
                OperatorAction::Done => panic!("done before giving up"),
            }
            actions += 1;
        }
        assert_eq!(op.goals_skipped(), 1, "{:?}", op.stats());
        assert_eq!(op.last_give_up(), Some(GiveUpReason::TooManyReplans));
        // Ten failed plans, each answered with Stop as before, then the bound: the goal is
        // given up without another Stop.
        assert_eq!(actions, 11, "{:?}", op.stats());
        assert_eq!(
            stops,
            10,
            "{stops} stops in {actions} steps: {:?}",
            op.stats()
        );
        assert_eq!(op.current_goal(), Some((40.0, 76.0)));
    }

    #[test]
    fn waypoint_operator_stops_when_an_obstacle_appears_right_ahead() {
        let mut view = TestView::new(312.0, 153.0, vec![]);
        let goals = [Goal::new(280.0, 76.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let wall: Vec<(f64, f64)> = (0..76).map(|dy| (150.5, 40.5 + f64::from(dy))).collect();
        let mut revealed_at = None;
        let r = run(
            &mut op,
            &mut view,
            Pose::new(31.0, 76.0, 0.0),
            300,
            |i, pose, v| {
                if revealed_at.is_none() && pose.x >= 143.0 {
                    v.reported.clone_from(&wall);
                    v.version += 1;
                    revealed_at = Some((i, pose));
                }
            },
        );
        // At cruise speed, 7 cm from the wall's face when it appears: the arc of the next
        // command (v ≥ 15 − 10 cm/s) would close in, so the operator stops, then plans out.
        let (_, pose) = revealed_at.unwrap();
        assert_eq!(pose.x, 143.0);
        assert!(r.done, "{:?}", op.stats());
        assert_eq!(op.stats().safety_stops, 1);
        assert_eq!(r.stops, 1);
        assert!(
            r.min_clearance_cm >= 150.0 - 143.0 - 1e-9,
            "{}",
            r.min_clearance_cm
        );
    }

    #[test]
    fn waypoint_operator_handles_a_wall_revealed_cell_by_cell() {
        // Like the supervisor: only wall cells inside the sensor fan (R_s + D_max = 44.5 cm,
        // ±(60° + 12.5°), spec §9.1) become reported, and they accumulate.
        let mut view = TestView::new(312.0, 153.0, vec![]);
        let goals = [Goal::new(280.0, 76.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let wall: Vec<(f64, f64)> = (0..76).map(|dy| (150.5, 40.5 + f64::from(dy))).collect();
        let mut seen = vec![false; wall.len()];
        let r = run(
            &mut op,
            &mut view,
            Pose::new(30.0, 76.0, 0.0),
            300,
            |_, pose, v| {
                let mut changed = false;
                for (k, &(x, y)) in wall.iter().enumerate() {
                    let bearing =
                        crate::kinematics::wrap_angle((y - pose.y).atan2(x - pose.x) - pose.theta);
                    if !seen[k]
                        && (x - pose.x).hypot(y - pose.y) <= 44.5
                        && bearing.abs() <= 72.5_f64.to_radians()
                    {
                        seen[k] = true;
                        v.reported.push((x, y));
                        changed = true;
                    }
                }
                if changed {
                    v.version += 1;
                }
            },
        );
        assert!(r.done, "not done after {} steps: {:?}", r.steps, op.stats());
        assert_eq!(op.goals_reached(), 1);
        assert!(op.stats().replans_blocked >= 1, "{:?}", op.stats());
        assert!(!view.reported.is_empty() && view.reported.len() < wall.len());
        assert!(
            r.min_clearance_cm >= BODY_R_CM,
            "clearance {}",
            r.min_clearance_cm
        );
        assert!(r.steps <= 150, "{} steps", r.steps);
    }

    #[test]
    fn waypoint_operator_drives_around_a_round_table() {
        let mut view = TestView::new(312.0, 153.0, vec![Shape::Circle(156.0, 76.0, 25.0)]);
        let goals = [Goal::new(280.0, 76.0), Goal::new(30.0, 80.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let r = run(
            &mut op,
            &mut view,
            Pose::new(30.0, 76.0, 0.0),
            300,
            |_, _, _| {},
        );
        assert!(r.done, "{:?}", op.stats());
        assert_eq!(op.goals_reached(), 2);
        assert!(r.min_clearance_cm >= BODY_R_CM, "{}", r.min_clearance_cm);
        assert_eq!(r.inflated_samples, 0);
        assert!(r.steps <= 130, "{}", r.steps);
    }

    #[test]
    fn waypoint_operator_turns_in_place_towards_a_goal_behind() {
        let mut view = TestView::new(312.0, 153.0, vec![]);
        let goals = [Goal::new(40.0, 76.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        let pe = Pose::new(150.0, 76.0, 0.0);
        let OperatorAction::Drive(first) = op.next_command(0, pe, &view) else {
            panic!("no drive");
        };
        assert!(op.turning_in_place());
        assert_eq!(first.v, 0.0);
        assert_eq!(first.omega.abs(), 2.5);
        let r = run(&mut op, &mut view, pe, 100, |_, _, _| {});
        assert!(r.done);
        // π rad at 2.5 rad/s is 3.14 steps of 0.4 s: the first commands turn, then it drives.
        let turning = r.twists.iter().take_while(|t| t.v == 0.0).count();
        assert!((2..=4).contains(&turning), "{:?}", &r.twists[..6]);
        assert!(op.stats().turn_in_place_steps >= 3);
    }

    #[test]
    fn waypoint_operator_replans_when_the_posture_jumps_off_the_path() {
        let mut view = TestView::room();
        let goals = [Goal::new(280.0, 30.0)];
        let params = WaypointParams {
            replan_period_s: 0.0,
            ..WaypointParams::default()
        };
        let mut op = WaypointOperator::new(&params, &goals, &view);
        let mut pose = Pose::new(25.0, 25.0, 0.0);
        for i in 0..12 {
            if let OperatorAction::Drive(t) = op.next_command(i, pose, &view) {
                pose = pose.advance(t, T);
            }
        }
        assert_eq!(op.stats().plans, 1);
        // An estimator correction moves the virtual robot 15 cm sideways (to its right).
        pose.x += 15.0 * pose.theta.sin();
        pose.y -= 15.0 * pose.theta.cos();
        let r = run(&mut op, &mut view, pose, 300, |_, _, _| {});
        assert!(r.done, "{:?}", op.stats());
        assert_eq!(op.stats().replans_off_path, 1);
        assert_eq!(op.stats().replans_periodic, 0);
        assert_eq!(op.last_replan_reason(), Some(ReplanReason::OffPath));
        assert!(r.min_clearance_cm >= BODY_R_CM);
    }

    #[test]
    fn waypoint_operator_escapes_from_a_start_inside_the_inflation() {
        let mut view = TestView::room();
        let goals = [Goal::new(60.0, 120.0)];
        let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
        // 3 cm from box A's left face, facing it.
        let start = Pose::new(87.0, 50.0, 0.0);
        assert!(!op.planner().is_free(start.x, start.y));
        let r = run(&mut op, &mut view, start, 200, |_, _, _| {});
        assert!(r.done, "{:?}", op.stats());
        assert_eq!(op.goals_reached(), 1);
        // It starts closer than the body radius allows for; it must never get closer.
        assert!(r.min_clearance_cm >= 3.0 - 1e-9, "{}", r.min_clearance_cm);
    }

    #[test]
    fn waypoint_operator_stops_then_skips_an_enclosed_goal() {
        let mut view = TestView::new(312.0, 153.0, vec![]);
        // Reported cells ring the second goal completely.
        for k in 0..40 {
            let o = f64::from(k);
            view.reported.extend([
                (180.5 + o, 60.5),
                (180.5 + o, 99.5),
                (180.5, 60.5 + o),
                (219.5, 60.5 + o),
            ]);
        }
        view.version = 1;
        let goals = [Goal::new(200.0, 80.0), Goal::new(60.0, 76.0)];
        let params = WaypointParams {
            give_up_after_s: 2.0,
            ..WaypointParams::default()
        };
        let mut op = WaypointOperator::new(&params, &goals, &view);
        let pe = Pose::new(30.0, 76.0, 0.0);
        assert_eq!(op.next_command(0, pe, &view), OperatorAction::Stop);
        assert_eq!(op.last_plan_error(), Some(PlanError::NoPath));
        let r = run(&mut op, &mut view, pe, 100, |_, _, _| {});
        assert!(r.done);
        // 2 s = 5 steps of failing plans (one above), then the second goal.
        assert_eq!(r.stops, 4);
        assert_eq!(op.goals_skipped(), 1);
        assert_eq!(op.goals_reached(), 1);
    }

    #[test]
    fn waypoint_operator_is_deterministic() {
        let trace = || {
            let (r, op, _) = reported_wall_run(40.0);
            (r.twists, op.stats())
        };
        let (a, sa) = trace();
        let (b, sb) = trace();
        assert_eq!(a, b);
        assert_eq!(sa, sb);
    }

    #[test]
    fn script_operator_expands_segments_exactly_then_done() {
        let script = vec![
            ScriptSegment {
                v_cm_s: 10.0,
                omega_rad_s: 0.0,
                periods: 3,
            },
            ScriptSegment {
                v_cm_s: 5.0,
                omega_rad_s: 9.0,
                periods: 0,
            },
            ScriptSegment {
                v_cm_s: -5.0,
                omega_rad_s: 0.5,
                periods: 2,
            },
            ScriptSegment::default(),
        ];
        let mut op = ScriptOperator::new(script);
        assert_eq!(op.total_periods(), 6);
        let view = TestView::new(100.0, 100.0, vec![]);
        let got: Vec<_> = (0..8)
            .map(|i| op.next_command(i, Pose::default(), &view))
            .collect();
        let d = |v, w| OperatorAction::Drive(Twist::new(v, w));
        assert_eq!(
            got,
            vec![
                d(10.0, 0.0),
                d(10.0, 0.0),
                d(10.0, 0.0),
                d(-5.0, 0.5),
                d(-5.0, 0.5),
                d(0.0, 0.0),
                OperatorAction::Done,
                OperatorAction::Done,
            ]
        );
        assert_eq!(op.issued(), 6);
        assert_eq!(
            ScriptOperator::new(vec![]).next_command(0, Pose::default(), &view),
            OperatorAction::Done
        );
    }

    #[test]
    fn script_toml_round_trips_and_validates() {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Doc {
            script: Vec<ScriptSegment>,
        }
        let doc: Doc = toml::from_str(
            "[[script]]\nv-cm-s = 15.0\nperiods = 10\n[[script]]\nomega-rad-s = 1.0\nperiods = 5\n",
        )
        .unwrap();
        assert_eq!(doc.script.len(), 2);
        assert_eq!(doc.script[1].v_cm_s, 0.0);
        assert_eq!(doc.script[1].periods, 5);
        let mut v = Violations::new();
        validate_script(&doc.script, "operator.script", &mut v);
        assert!(v.is_empty(), "{v}");
        let bad = [ScriptSegment {
            v_cm_s: f64::NAN,
            ..ScriptSegment::default()
        }];
        validate_script(&bad, "operator.script", &mut v);
        assert_eq!(v.list[0].field, "operator.script[0].v-cm-s");
        assert!(toml::from_str::<Doc>("[[script]]\nspeed = 1.0\n").is_err());
    }

    #[test]
    fn waypoint_params_validate_and_toml_nests_the_planner() {
        let mut v = Violations::new();
        WaypointParams::default().validate("operator", &mut v);
        assert!(v.is_empty(), "{v}");
        assert_eq!(WaypointParams::default().dv_max_cm_s(), 10.0);
        let p: WaypointParams =
            toml::from_str("cruise-v-cm-s = 12.0\n[planner]\ninflation-cm = 8.0\n").unwrap();
        assert_eq!(p.cruise_v_cm_s, 12.0);
        assert_eq!(p.planner.inflation_cm, 8.0);
        assert_eq!(p.lookahead_cm, 12.0);
        assert_eq!(p.laps, 1);
        let p: WaypointParams = toml::from_str("laps = 20").unwrap();
        assert_eq!(p.laps, 20);
        assert!(toml::from_str::<WaypointParams>("cruise = 1.0").is_err());
        let bad = WaypointParams {
            turn_in_place_until_rad: 1.3,
            laps: 0,
            planner: PlannerParams {
                resolution_cm: 0.0,
                ..PlannerParams::default()
            },
            ..WaypointParams::default()
        };
        bad.validate("operator", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert!(
            fields.contains(&"operator.turn-in-place-until-rad"),
            "{fields:?}"
        );
        assert!(
            fields.contains(&"operator.planner.resolution-cm"),
            "{fields:?}"
        );
        assert!(fields.contains(&"operator.laps"), "{fields:?}");
        let g: Goal = toml::from_str("x-cm = 10.0\ny-cm = 20.0\nheading-rad = 1.0").unwrap();
        assert_eq!(g.heading_rad, Some(1.0));
        let g: Goal = toml::from_str("x-cm = 10.0\ny-cm = 20.0").unwrap();
        assert_eq!(g, Goal::new(10.0, 20.0));
    }

    fn free_room_point() -> impl proptest::strategy::Strategy<Value = (f64, f64)> {
        (15.0..297.0f64, 15.0..138.0f64)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(16))]

        /// For any start and goals in the free part of the room, the operator reaches every
        /// goal, never brings the body into an obstacle, and every command is feasible
        /// (|Δv| ≤ a_max·T/2, |ω| ≤ max-omega; checked inside `run`).
        #[test]
        fn waypoint_operator_reaches_random_goals_without_collision(
            start in free_room_point(),
            heading in -3.1..3.1f64,
            goals in proptest::collection::vec(free_room_point(), 1..4),
        ) {
            let mut view = TestView::room();
            let goals: Vec<Goal> = goals.into_iter().map(|(x, y)| Goal::new(x, y)).collect();
            let mut op = WaypointOperator::new(&WaypointParams::default(), &goals, &view);
            proptest::prop_assume!(op.planner().is_free(start.0, start.1));
            proptest::prop_assume!(goals.iter().all(|g| op.planner().is_free(g.x_cm, g.y_cm)));
            let r = run(&mut op, &mut view, Pose::new(start.0, start.1, heading), 600, |_, _, _| {});
            proptest::prop_assert!(r.done, "not done after {} steps {:?}", r.steps, op.stats());
            proptest::prop_assert_eq!(op.goals_reached() as usize, goals.len());
            proptest::prop_assert!(r.min_clearance_cm >= BODY_R_CM, "clearance {}", r.min_clearance_cm);
        }
    }
}
