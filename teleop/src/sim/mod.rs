//! Deterministic simulation of the whole architecture (spec §10, §15): the operator and the
//! local simulator, the link in each direction, and the remote site (Command Filter, Path
//! Generator, Path Follower, obstacle guard and plant at T_r) on one virtual clock.
//!
//! The components are the same structs the services run. Every random draw comes from the
//! scenario's seed, so the same scenario, architecture and seed give a bit-identical
//! [`Trace`] (its [`Trace::hash`] is the determinism contract).
//!
//! Order of events that fall on the same nanosecond: the local tick (which sends), arrivals at
//! the remote site, Command Filter emissions, the remote tick (which sends feedback), arrivals
//! at the local site. With zero delay, command i therefore starts at the remote tick at iT and
//! its feedback is applied at local step i + 1.

pub mod metrics;
pub mod trace;

pub use metrics::Metrics;
pub use trace::{CommandRecord, LocalRecord, PacketRecord, TickRecord, Trace};

use crate::control::{Available, Controller, ExecutionMode};
use crate::delay::{LOCAL_TO_REMOTE_STREAM, Link, REMOTE_TO_LOCAL_STREAM, stream_seed};
use crate::env::{Ranges, scan};
use crate::filter::{CommandFilter, FilterParams, FilteredCommand, QueuedCommand};
use crate::kinematics::{Pose, Twist};
use crate::local::{FeedbackIn, LocalSite, Outgoing};
use crate::operator::{Operator, OperatorAction, OperatorView, ScriptOperator, WaypointOperator};
use crate::robot::RobotLoop;
use crate::scenario::{OperatorSpec, Scenario, ScenarioFile, SineSpec};
use crate::time::s_to_ns;
use crate::validate::{Violations, number};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fmt;
use std::str::FromStr;

/// The architectures of spec §1.3 / §10, plus `direct` as the baseline without estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Architecture {
    /// No estimator: the virtual robot dead-reckons the commands; the robot applies each command
    /// on arrival and holds it.
    Direct,
    /// Posture Estimator at the local site; commands applied on arrival (§10.1).
    I,
    /// Plus the Command Filter with ta = T; each command runs for exactly T (§10.2, [R-8]).
    II,
    /// Filter with ta = T_p, Path Generator and uni-vector Path Follower (§10.3).
    III,
    /// Plus the Virtual Environment Supervisor, range feedback and the obstacle guard (§10.4).
    Final,
}

impl Architecture {
    pub const ALL: [Architecture; 5] = [
        Architecture::Direct,
        Architecture::I,
        Architecture::II,
        Architecture::III,
        Architecture::Final,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Architecture::Direct => "direct",
            Architecture::I => "I",
            Architecture::II => "II",
            Architecture::III => "III",
            Architecture::Final => "final",
        }
    }

    fn uses_estimator(self) -> bool {
        self != Architecture::Direct
    }

    fn uses_filter(self) -> bool {
        matches!(
            self,
            Architecture::II | Architecture::III | Architecture::Final
        )
    }

    fn uses_path_follower(self) -> bool {
        matches!(self, Architecture::III | Architecture::Final)
    }

    /// The Command Filter releases the backlog every T_p (III and final), so T_r ≤ T_p < T must
    /// hold; the other architectures never use T_p.
    pub fn uses_processing_time(self) -> bool {
        matches!(self, Architecture::III | Architecture::Final)
    }

    /// The rules `file` must satisfy for this architecture on top of
    /// [`ScenarioFile::validate`]: T_r ≤ T_p < T where T_p is used. A scenario whose T equals
    /// T_r is valid, and runs in direct, I and II only.
    pub fn violations(self, file: &ScenarioFile) -> Violations {
        let mut v = Violations::new();
        let (t, tr) = (file.local.period_s, file.remote.robot.period_s);
        let tp = file.remote.filter.processing_time_s;
        if self.uses_processing_time() && tp.is_finite() && (tp < tr - 1e-12 || tp >= t) {
            v.push(
                "remote.filter.processing-time-s",
                number(tp),
                format!(
                    "architecture {self} needs T_r <= T_p < T, i.e. at least \
                     remote.robot.period-s = {} and less than local.period-s = {}{}",
                    number(tr),
                    number(t),
                    if t <= tr {
                        ": no T_p fits when T = T_r; run direct, I or II, or make local.period-s \
                         a larger multiple of remote.robot.period-s"
                    } else {
                        ""
                    }
                ),
            );
        }
        v
    }
}

impl fmt::Display for Architecture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An architecture name that is not one of `direct`, `I`, `II`, `III`, `final`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown architecture `{0}`: expected one of direct, I, II, III, final")]
pub struct UnknownArchitecture(pub String);

impl FromStr for Architecture {
    type Err = UnknownArchitecture;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "direct" | "0" => Ok(Architecture::Direct),
            "i" | "1" => Ok(Architecture::I),
            "ii" | "2" => Ok(Architecture::II),
            "iii" | "3" => Ok(Architecture::III),
            "final" | "iv" | "4" => Ok(Architecture::Final),
            _ => Err(UnknownArchitecture(s.to_string())),
        }
    }
}

/// The path follower's options of spec §8.6 as scenario variants, thesis law first, so that an
/// experiment can show the effect of each on the same delays.
pub fn path_follower_variants(base: &Scenario) -> Vec<(&'static str, Scenario)> {
    use crate::path::{PathRelease, SpeedLaw};
    let with = |f: &dyn Fn(&mut crate::path::PathParams)| {
        let mut s = base.clone();
        f(&mut s.file.remote.path);
        s
    };
    vec![
        ("thesis law", base.clone()),
        (
            "progressive release",
            with(&|p| p.release = PathRelease::Progressive),
        ),
        (
            "speed feed-forward",
            with(&|p| p.speed_law = SpeedLaw::FeedForward),
        ),
        (
            "curvature feed-forward",
            with(&|p| p.curvature_feed_forward = true),
        ),
        (
            "all three",
            with(&|p| {
                p.release = PathRelease::Progressive;
                p.speed_law = SpeedLaw::FeedForward;
                p.curvature_feed_forward = true;
            }),
        ),
    ]
}

/// What travels from the local site to the remote site.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Uplink {
    Command {
        k: u32,
        epoch: u32,
        twist: Twist,
        issue_ns: i64,
    },
    Stop,
}

/// What travels back: the feedback of spec §1.2 (j, P_r(j), d_r(j)), with the link epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Downlink {
    j: u32,
    epoch: u32,
    pose: Pose,
    ranges: Ranges,
    measured_ns: i64,
    /// The remote site started a new epoch at this posture: re-synchronise.
    resync: bool,
}

/// Packets in flight, ordered by arrival time then by send order (deterministic ties).
#[derive(Debug)]
struct InFlight<T> {
    heap: BinaryHeap<Reverse<(i64, u64, usize)>>,
    payloads: Vec<T>,
    seq: u64,
}

impl<T: Copy> InFlight<T> {
    fn new() -> Self {
        Self {
            heap: BinaryHeap::new(),
            payloads: Vec::new(),
            seq: 0,
        }
    }
    fn push(&mut self, arrival_ns: i64, payload: T) {
        self.payloads.push(payload);
        self.heap
            .push(Reverse((arrival_ns, self.seq, self.payloads.len() - 1)));
        self.seq += 1;
    }
    fn next_ns(&self) -> Option<i64> {
        self.heap.peek().map(|Reverse((t, _, _))| *t)
    }
    fn pop_due(&mut self, now_ns: i64) -> Option<T> {
        match self.heap.peek() {
            Some(Reverse((t, _, _))) if *t <= now_ns => {
                let Reverse((_, _, idx)) = self.heap.pop()?;
                Some(self.payloads[idx])
            }
            _ => None,
        }
    }
}

/// The operator a scenario names: its script, its waypoint operator, or its sine.
#[derive(Debug)]
pub enum ScenarioOperator {
    Script(ScriptOperator),
    Waypoint(Box<WaypointOperator>),
    Sine { spec: SineSpec, period_s: f64 },
}

impl Operator for ScenarioOperator {
    fn next_command(&mut self, i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction {
        match self {
            ScenarioOperator::Script(s) => s.next_command(i, pe, view),
            ScenarioOperator::Waypoint(w) => w.next_command(i, pe, view),
            ScenarioOperator::Sine { spec, period_s } => {
                if i >= spec.periods {
                    return OperatorAction::Done;
                }
                let t = i as f64 * *period_s;
                let v = spec.amplitude_cm_s
                    * (2.0 * std::f64::consts::PI * spec.frequency_hz * t).sin()
                    + spec.offset_cm_s;
                OperatorAction::Drive(Twist::new(v, spec.omega_rad_s))
            }
        }
    }
}

impl ScenarioOperator {
    /// The operator of `sc`, seeing `view` (the waypoint operator plans on it at start).
    pub fn new(sc: &Scenario, view: &dyn OperatorView) -> Self {
        let f = &sc.file;
        match &f.operator {
            OperatorSpec::Script { segments } => {
                ScenarioOperator::Script(ScriptOperator::new(segments.clone()))
            }
            OperatorSpec::Waypoint { goals, params } => {
                let mut p = *params;
                p.period_s = f.local.period_s;
                ScenarioOperator::Waypoint(Box::new(WaypointOperator::new(&p, goals, view)))
            }
            OperatorSpec::Sine(spec) => ScenarioOperator::Sine {
                spec: *spec,
                period_s: f.local.period_s,
            },
        }
    }

    /// Goals reached by the operator's virtual robot (waypoint operators).
    pub fn goals_reached(&self) -> u32 {
        match self {
            ScenarioOperator::Waypoint(w) => w.goals_reached(),
            _ => 0,
        }
    }
}

/// A command whose start at the robot is still to be detected.
#[derive(Debug, Clone, Copy)]
struct PendingEntry {
    k: u32,
    /// The start vertex A_k of the command's path.
    vertex: Pose,
    /// Unit vector normal to the crossing line through A_k (the direction of travel into it);
    /// None when the path has no length there (rotation in place, zero command).
    direction: Option<(f64, f64)>,
    /// Emission time: the command cannot start before it exists.
    emit_ns: i64,
}

/// Runs `scenario` under `arch` with `seed`.
///
/// # Panics
/// When `arch.violations(&scenario.file)` is not empty: the caller checks it first.
pub fn run(scenario: &Scenario, arch: Architecture, seed: u64) -> Trace {
    Simulation::new(scenario, arch, seed).run()
}

struct Simulation<'a> {
    sc: &'a Scenario,
    arch: Architecture,
    t_ns: i64,
    local_period_ns: i64,
    remote_period_ns: i64,
    end_issue_ns: i64,
    hard_end_ns: i64,
    // Local site.
    local: LocalSite,
    operator: ScenarioOperator,
    next_local_ns: i64,
    operator_done: bool,
    // Link.
    uplink: Link,
    downlink: Link,
    to_remote: InFlight<Uplink>,
    to_local: InFlight<Downlink>,
    // Remote site.
    robot: RobotLoop,
    filter: CommandFilter,
    controller: Controller,
    next_remote_ns: i64,
    pending_entries: Vec<PendingEntry>,
    last_true: Option<(i64, Pose)>,
    colliding: bool,
    noise: Pcg64Mcg,
    /// Every cell ever hit, to record each once.
    cells_seen: std::collections::BTreeSet<(i32, i32)>,
    next_goal_real: usize,
    goal_tolerance_cm: f64,
    trace: Trace,
}

impl<'a> Simulation<'a> {
    fn new(sc: &'a Scenario, arch: Architecture, seed: u64) -> Self {
        let f = &sc.file;
        let v = arch.violations(f);
        assert!(
            v.is_empty(),
            "architecture {arch} cannot run this scenario (check Architecture::violations first):\n{v}"
        );
        let start = sc.start();
        let local_period_ns = s_to_ns(f.local.period_s);
        let remote_period_ns = s_to_ns(f.remote.robot.period_s);
        let mut est_params = f.local.estimator;
        est_params.period_s = f.local.period_s;
        let supervisor =
            (arch == Architecture::Final).then_some((f.local.supervisor, f.remote.sensors));
        let local = LocalSite::new(
            est_params,
            arch.uses_estimator(),
            supervisor,
            sc.virtual_map.clone(),
            start,
        )
        .expect("scenario validated the local parameters");
        let view = local.view(0);
        let operator = ScenarioOperator::new(sc, &view);
        let generator_period_s = match arch {
            Architecture::III | Architecture::Final => f.remote.filter.processing_time_s,
            _ => f.local.period_s,
        };
        let filter_params = FilterParams {
            generator_period_s,
            queue_capacity: f.remote.filter.queue_capacity,
        };
        let mode = match arch {
            Architecture::Direct | Architecture::I => ExecutionMode::HoldOnArrival,
            Architecture::II => ExecutionMode::FixedWindow,
            Architecture::III | Architecture::Final => ExecutionMode::PathFollowing,
        };
        let guard = (arch == Architecture::Final).then_some(f.remote.guard);
        let controller = Controller::new(
            mode,
            f.remote.control,
            &f.remote.robot,
            &f.remote.path,
            guard,
            f.local.period_s,
            start,
        )
        .expect("scenario validated the remote parameters");
        let goals = f.operator.goal_points();
        let end_issue_ns = s_to_ns(f.duration_s);
        Simulation {
            sc,
            arch,
            t_ns: 0,
            local_period_ns,
            remote_period_ns,
            end_issue_ns,
            hard_end_ns: end_issue_ns + s_to_ns(f.drain_s),
            local,
            operator,
            next_local_ns: 0,
            operator_done: false,
            uplink: Link::new(
                &f.link.local_to_remote,
                stream_seed(seed, LOCAL_TO_REMOTE_STREAM),
            ),
            downlink: Link::new(
                &f.link.remote_to_local,
                stream_seed(seed, REMOTE_TO_LOCAL_STREAM),
            ),
            to_remote: InFlight::new(),
            to_local: InFlight::new(),
            robot: RobotLoop::new(f.remote.robot, start),
            filter: CommandFilter::new(filter_params, 0),
            controller,
            next_remote_ns: 0,
            pending_entries: Vec::with_capacity(64),
            last_true: None,
            colliding: false,
            noise: Pcg64Mcg::seed_from_u64(stream_seed(seed, 3)),
            cells_seen: Default::default(),
            next_goal_real: 0,
            goal_tolerance_cm: match &f.operator {
                OperatorSpec::Waypoint { params, .. } => params.goal_tolerance_cm + 5.0,
                _ => 0.0,
            },
            trace: Trace {
                goals,
                min_clearance_cm: f64::INFINITY,
                remote_period_ns,
                local_period_ns,
                ..Trace::default()
            },
        }
    }

    fn run(mut self) -> Trace {
        loop {
            let next = [
                (!self.operator_done).then_some(self.next_local_ns),
                Some(self.next_remote_ns),
                self.to_remote.next_ns(),
                self.to_local.next_ns(),
                self.filter.next_event_ns(),
            ]
            .into_iter()
            .flatten()
            .min()
            .expect("the remote tick is always scheduled");
            if next > self.hard_end_ns || (self.operator_done && self.finished()) {
                break;
            }
            self.t_ns = next;
            if !self.operator_done && self.next_local_ns == next {
                self.local_tick();
                self.next_local_ns += self.local_period_ns;
            }
            while let Some(p) = self.to_remote.pop_due(next) {
                self.remote_receive(p);
            }
            let mut out = Vec::new();
            self.filter.advance_to(next, &mut |c| out.push(c));
            for c in out {
                self.remote_emit(c);
            }
            if self.next_remote_ns == next {
                self.remote_tick();
                self.next_remote_ns += self.remote_period_ns;
            }
            while let Some(fb) = self.to_local.pop_due(next) {
                self.local_receive(fb);
            }
        }
        self.finish()
    }

    /// Everything issued has been resolved and the robot stands still.
    fn finished(&self) -> bool {
        let resolved = self
            .trace
            .commands
            .iter()
            .all(|c| c.start_ns.is_some() || c.arrival_ns.is_none());
        let in_flight = self.to_remote.next_ns().is_some() || self.to_local.next_ns().is_some();
        let twist = self.robot.twist();
        let still = twist.v.abs() < 1e-6 && twist.omega.abs() < 1e-6;
        resolved && !in_flight && still && self.filter.backlog() == 0 && self.controller.idle()
    }

    // ----- local site ---------------------------------------------------------------------

    fn local_tick(&mut self) {
        let now = self.t_ns;
        if now >= self.end_issue_ns {
            self.operator_done = true;
            return;
        }
        let step = self.local.step(now, &mut self.operator);
        self.trace.resyncs += u32::from(step.resynced);
        self.trace.local.push(LocalRecord {
            i: step.i,
            t_ns: now,
            virtual_pose: step.virtual_pose,
            feedback_applied: step.feedback_applied,
            occupied_cells: step.occupied_cells,
        });
        match step.outgoing {
            Outgoing::Command {
                index,
                epoch,
                twist,
                issue_ns,
            } => {
                let arrival = self.uplink.send(now);
                self.trace.local_to_remote.push(PacketRecord {
                    index,
                    send_ns: now,
                    arrival_ns: arrival,
                });
                self.trace.commands.push(CommandRecord {
                    k: index,
                    twist,
                    issue_ns,
                    virtual_pose: step.virtual_pose,
                    arrival_ns: arrival,
                    emit_ns: None,
                    start_ns: None,
                    start_pose: None,
                });
                if let Some(a) = arrival {
                    self.to_remote.push(
                        a,
                        Uplink::Command {
                            k: index,
                            epoch,
                            twist,
                            issue_ns,
                        },
                    );
                }
            }
            Outgoing::Stop { .. } => {
                if let Some(a) = self.uplink.send(now) {
                    self.to_remote.push(a, Uplink::Stop);
                }
            }
            Outgoing::Nothing => self.operator_done = true,
        }
    }

    fn local_receive(&mut self, fb: Downlink) {
        let input = FeedbackIn {
            j: fb.j,
            epoch: fb.epoch,
            pose: fb.pose,
            ranges: fb.ranges,
            measured_ns: fb.measured_ns,
            resync: fb.resync,
        };
        if self.local.on_feedback(&input, self.t_ns) > 0
            && let Some(s) = self.local.supervisor()
        {
            let (now, measured) = (self.t_ns, fb.measured_ns);
            let seen = &mut self.cells_seen;
            let hit = &mut self.trace.cells_hit;
            s.for_each_cell(|p, q, t0| {
                if (t0 == now || t0 == measured) && seen.insert((p, q)) {
                    hit.push((p, q));
                }
            });
        }
    }

    /// The record of command `k` (indices increase, but a stop uses one without a record).
    fn command_mut(&mut self, k: u32) -> Option<&mut CommandRecord> {
        let pos = self.trace.commands.binary_search_by_key(&k, |c| c.k).ok()?;
        self.trace.commands.get_mut(pos)
    }

    // ----- remote site --------------------------------------------------------------------

    fn remote_receive(&mut self, p: Uplink) {
        let now = self.t_ns;
        match p {
            Uplink::Command {
                k,
                epoch,
                twist,
                issue_ns,
            } => {
                if let Some(rec) = self.command_mut(k) {
                    rec.arrival_ns = Some(now);
                }
                if self.arch.uses_filter() {
                    let mut out = Vec::new();
                    let q = QueuedCommand {
                        index: k,
                        epoch,
                        twist,
                        issue_ns,
                        arrival_ns: now,
                    };
                    self.filter.arrive(q, &mut |c| out.push(c));
                    for c in out {
                        self.remote_emit(c);
                    }
                } else {
                    self.controller.command(Available {
                        index: k,
                        epoch,
                        twist,
                        issue_ns,
                        at_ns: now,
                    });
                }
            }
            Uplink::Stop => {
                self.filter.flush(now);
                self.controller.stop();
            }
        }
    }

    fn remote_emit(&mut self, c: FilteredCommand) {
        if let Some(rec) = self.command_mut(c.index) {
            rec.emit_ns = Some(c.emit_ns);
        }
        let vertex = self.controller.path_end();
        let tr = self.remote_period_ns as f64 * 1e-9;
        let direction = self.entry_direction(vertex, c.twist, tr);
        let available = Available {
            index: c.index,
            epoch: c.epoch,
            twist: c.twist,
            issue_ns: c.issue_ns,
            at_ns: c.emit_ns,
        };
        if self.controller.command(available) && self.arch.uses_path_follower() {
            self.pending_entries.push(PendingEntry {
                k: c.index,
                vertex,
                direction,
                emit_ns: c.emit_ns,
            });
        }
    }

    /// Direction of travel through the start vertex of a new command: along the last sub-step
    /// of the path so far, or along the new command's first sub-step.
    fn entry_direction(&self, vertex: Pose, twist: Twist, tr_s: f64) -> Option<(f64, f64)> {
        let prev = self
            .pending_entries
            .last()
            .map(|e| e.k)
            .and_then(|k| self.trace.commands.get(k as usize))
            .map(|c| c.twist);
        let chord = |heading: f64, v: f64| {
            let h = if v < 0.0 {
                heading + std::f64::consts::PI
            } else {
                heading
            };
            (h.cos(), h.sin())
        };
        match prev {
            Some(p) if p.v.abs() > 1e-9 => Some(chord(vertex.theta - p.omega * tr_s / 2.0, p.v)),
            _ if twist.v.abs() > 1e-9 => {
                Some(chord(vertex.theta + twist.omega * tr_s / 2.0, twist.v))
            }
            _ => None,
        }
    }

    fn measured_pose(&mut self, truth: Pose) -> Pose {
        let n = self.sc.file.remote.noise;
        if n.pose_cm == 0.0 && n.heading_rad == 0.0 {
            return truth;
        }
        let dx = self.noise.random_range(-1.0..=1.0) * n.pose_cm;
        let dy = self.noise.random_range(-1.0..=1.0) * n.pose_cm;
        let dth = self.noise.random_range(-1.0..=1.0) * n.heading_rad;
        Pose::new(
            truth.x + dx,
            truth.y + dy,
            crate::wrap_angle(truth.theta + dth),
        )
    }

    fn measured_ranges(&mut self, truth: Pose) -> Ranges {
        let sensors = &self.sc.file.remote.sensors;
        let mut r = scan(&self.sc.real_map, truth, sensors);
        let noise = self.sc.file.remote.noise.range_cm;
        if noise > 0.0 {
            for x in r.iter_mut() {
                if *x < sensors.max_range_cm {
                    *x = (*x + self.noise.random_range(-1.0..=1.0) * noise)
                        .clamp(sensors.min_range_cm, sensors.max_range_cm);
                }
            }
        }
        r
    }

    fn send_feedback(&mut self, j: u32, epoch: u32, pose: Pose, ranges: Ranges, resync: bool) {
        let now = self.t_ns;
        let arrival = self.downlink.send(now);
        self.trace.remote_to_local.push(PacketRecord {
            index: j,
            send_ns: now,
            arrival_ns: arrival,
        });
        if let Some(a) = arrival {
            self.to_local.push(
                a,
                Downlink {
                    j,
                    epoch,
                    pose,
                    ranges,
                    measured_ns: now,
                    resync,
                },
            );
        }
    }

    fn record_start(&mut self, k: u32, t_ns: i64, pose: Pose) {
        if let Some(rec) = self.command_mut(k)
            && rec.start_ns.is_none()
        {
            rec.start_ns = Some(t_ns);
            rec.start_pose = Some(pose);
        }
    }

    fn remote_tick(&mut self) {
        let now = self.t_ns;
        let truth = self.robot.pose();
        let measured = self.measured_pose(truth);
        let ranges = self.measured_ranges(truth);
        let v_max = self.robot.params().v_max_cm_s;
        let out = self.controller.tick(now, measured, &ranges, v_max);
        for k in out.started.iter() {
            self.send_feedback(k, out.epoch, measured, ranges, false);
            if !self.arch.uses_path_follower() {
                self.record_start(k, now, truth);
            }
        }
        if self.arch.uses_path_follower() {
            self.detect_entries(now, truth, out.started.last());
        }
        if out.resync.is_some() {
            self.filter.flush(now);
            self.pending_entries.clear();
            let j = self.trace.commands.last().map_or(0, |c| c.k);
            self.send_feedback(j, out.epoch, measured, ranges, true);
        }
        let (target, cap, active, lateral) = (
            out.target,
            out.forward_cap_cm_s,
            out.active,
            out.lateral_error_cm,
        );
        let prev = truth;
        self.robot.step(target, cap);
        let body = self.robot.params().body_cm;
        // The whole motion of the tick, not only its end: a fast robot must not pass through a
        // thin wall between two tick poses.
        let sweep = self.sc.real_map.sweep(
            prev,
            self.robot.twist(),
            self.robot.params().period_s,
            body,
            true,
        );
        let hit = sweep.collided;
        if hit {
            self.robot.set_pose(sweep.end);
            self.robot.halt();
            if !self.colliding {
                self.trace.collisions += 1;
            }
        }
        self.colliding = hit;
        let pose = self.robot.pose();
        if let Some(&(gx, gy)) = self.trace.goals.get(self.next_goal_real)
            && (pose.x - gx).hypot(pose.y - gy) <= self.goal_tolerance_cm
        {
            self.next_goal_real += 1;
        }
        // Measured along the motion, before a collision puts the robot back: a tick that
        // touched an obstacle had zero clearance.
        self.trace.min_clearance_cm = self.trace.min_clearance_cm.min(sweep.min_clearance_cm);
        self.last_true = Some((now, truth));
        self.trace.ticks.push(TickRecord {
            t_ns: now,
            pose,
            target,
            executed: self.robot.twist(),
            active,
            backlog: self.filter.backlog() as u32,
            min_range_cm: ranges.iter().copied().fold(f64::INFINITY, f64::min),
            forward_cap_cm_s: cap,
            lateral_error_cm: lateral,
            colliding: hit,
        });
    }

    /// Segment entry of spec §15: the first command still pending starts when the robot
    /// crosses the line through its start vertex, interpolated between this tick and the
    /// previous one; commands without length start at the tick the follower activates them.
    fn detect_entries(&mut self, now: i64, truth: Pose, started_up_to: Option<u32>) {
        let prev = self.last_true;
        let mut n = 0;
        let mut starts = Vec::new();
        for e in self.pending_entries.iter() {
            let start = match e.direction {
                Some((dx, dy)) => {
                    let tau = (truth.x - e.vertex.x) * dx + (truth.y - e.vertex.y) * dy;
                    if tau < 0.0 && started_up_to.is_none_or(|s| s < e.k) {
                        break;
                    }
                    match prev {
                        Some((pt, pp)) if pt >= e.emit_ns => {
                            let tau0 = (pp.x - e.vertex.x) * dx + (pp.y - e.vertex.y) * dy;
                            if tau0 < 0.0 && tau >= 0.0 {
                                let f = -tau0 / (tau - tau0);
                                let t = pt + ((now - pt) as f64 * f).round() as i64;
                                let pose = Pose::new(
                                    pp.x + (truth.x - pp.x) * f,
                                    pp.y + (truth.y - pp.y) * f,
                                    truth.theta,
                                );
                                (t, pose)
                            } else {
                                (now, truth)
                            }
                        }
                        // Already past the line when the command appeared: it starts now.
                        _ => (now, truth),
                    }
                }
                None => {
                    if started_up_to.is_none_or(|s| s < e.k) {
                        break;
                    }
                    (now, truth)
                }
            };
            starts.push((e.k, start));
            n += 1;
        }
        self.pending_entries.drain(..n);
        for (k, (t, pose)) in starts {
            self.record_start(k, t, pose);
        }
    }

    fn finish(mut self) -> Trace {
        self.trace.goals_reached = self.next_goal_real as u32;
        self.trace.goals_reached_virtual = self.operator.goals_reached();
        self.trace.refused = self.filter.refused();
        if let Some(s) = self.local.supervisor() {
            let mut fin = Vec::new();
            s.for_each_occupied(self.t_ns, |p, q| fin.push((p, q)));
            fin.sort_unstable();
            self.trace.cells_final = fin;
        }
        if !self.trace.min_clearance_cm.is_finite() {
            self.trace.min_clearance_cm = 0.0;
        }
        self.trace
    }
}
