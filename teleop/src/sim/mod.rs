//! Deterministic simulation of the whole architecture (spec §10, §15): the operator and the
//! local site ([`LocalSite`]), the link in each direction, and the remote site
//! ([`RemoteSite`]: epoch gate, Command Filter, Path Generator, Path Follower, obstacle guard,
//! feed) with the plant at T_r, on one virtual clock.
//!
//! The two sites are the structs the operator and the robot PC's services run, so the
//! simulation has the stack's epoch policy too: a lost epoch announcement is repeated when the
//! operator's next stale command reaches the robot, as the gateway does. Every random draw
//! comes from the scenario's seed, so the same scenario, architecture and seed give a
//! bit-identical [`Trace`] (its [`Trace::hash`] is the determinism contract).
//!
//! Order of events that fall on the same nanosecond: the local tick (which sends), arrivals at
//! the remote site, Command Filter emissions, the remote tick (which sends feedback), repeated
//! epoch announcements, arrivals at the local site. With zero delay, command i therefore starts
//! at the remote tick at iT and its feedback is applied at local step i + 1.

pub mod metrics;
pub mod trace;

/// The architectures live in [`crate::arch`]; the simulation runs each of them.
pub use crate::arch::{Architecture, UnknownArchitecture};
pub use metrics::Metrics;
pub use trace::{
    AnnouncementRecord, CommandRecord, LocalRecord, PacketRecord, StaleRecord, TickRecord, Trace,
};

use crate::delay::{LOCAL_TO_REMOTE_STREAM, Link, REMOTE_TO_LOCAL_STREAM, stream_seed};
use crate::env::{Ranges, scan};
use crate::filter::FilteredCommand;
use crate::kinematics::{Pose, Twist};
use crate::local::{FeedbackIn, LocalSite, Outgoing};
use crate::operator::{Operator, OperatorAction, OperatorView, ScriptOperator, WaypointOperator};
use crate::remote::{
    FeedbackKind, PoseSample, RangeSample, RemoteEvent, RemoteFeedback, RemoteParams, RemoteSite,
    Uplink,
};
use crate::robot::RobotLoop;
use crate::scenario::{OperatorSpec, Scenario, SineSpec};
use crate::time::s_to_ns;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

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
/// ```
/// use teleop::scenario::Scenario;
/// use teleop::sim::{self, Architecture, Metrics};
///
/// let scenario = r#"
///     name = "doc"
///     duration-s = 8.0
///     drain-s = 4.0
///     start = { x-cm = 20.0, y-cm = 50.0, theta-deg = 0.0 }
///     maps = { virtual = "hall.toml" }
///     operator = { kind = "script", segments = [{ v-cm-s = 10.0, omega-rad-s = 0.0, periods = 20 }] }
///     [link]
///     local-to-remote = { model = { kind = "constant", delay-ms = 300.0 } }
///     remote-to-local = { model = { kind = "constant", delay-ms = 300.0 } }
/// "#;
/// let hall = "width-cm = 300.0\nheight-cm = 100.0\n";
/// let sc = Scenario::from_toml_str("doc.toml", scenario, &mut |_| Ok(hall.to_string())).unwrap();
/// let trace = sim::run(&sc, Architecture::III, 1);
/// let m = Metrics::from_trace("III", &trace);
/// assert_eq!(m.commands_executed, 20);
/// // The determinism contract: the same scenario, architecture and seed, the same trace.
/// assert_eq!(trace.hash(), sim::run(&sc, Architecture::III, 1).hash());
/// ```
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
    to_local: InFlight<RemoteFeedback>,
    // Remote site.
    robot: RobotLoop,
    remote: RemoteSite,
    /// What the remote site did in the current call, handled in order right after it.
    events: Vec<RemoteEvent>,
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
        let supervisor = arch
            .uses_supervisor()
            .then_some((f.local.supervisor, f.remote.sensors));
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
        let remote = RemoteSite::new(&RemoteParams::from_scenario(sc, arch), start, 0)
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
            remote,
            events: Vec::with_capacity(64),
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
                self.remote.next_event_ns(),
            ]
            .into_iter()
            .flatten()
            .min()
            .expect("the remote tick is always scheduled");
            assert!(
                next >= self.t_ns,
                "the virtual clock went back to {next} ns"
            );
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
            let events = &mut self.events;
            self.remote.advance(next, &mut |e| events.push(e));
            self.handle_remote_events();
            if self.next_remote_ns == next {
                self.remote_tick();
                self.next_remote_ns += self.remote_period_ns;
            }
            let events = &mut self.events;
            self.remote.announce(next, &mut |e| events.push(e));
            self.handle_remote_events();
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
        resolved && !in_flight && still && self.remote.idle()
    }

    // ----- local site ---------------------------------------------------------------------

    fn local_tick(&mut self) {
        let now = self.t_ns;
        if now >= self.end_issue_ns {
            self.operator_done = true;
            return;
        }
        // An unacknowledged stop is resent first (it may have been lost).
        if let Some(Outgoing::Stop {
            index,
            epoch,
            stop_id,
        }) = self.local.stop_due(now)
            && let Some(a) = self.uplink.send(now)
        {
            self.to_remote.push(
                a,
                Uplink::Stop {
                    index,
                    epoch,
                    stop_id,
                },
            );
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
                after_stop,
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
                            index,
                            epoch,
                            after_stop,
                            twist,
                            issue_ns,
                        },
                    );
                }
            }
            Outgoing::Stop {
                index,
                epoch,
                stop_id,
            } => {
                if let Some(a) = self.uplink.send(now) {
                    self.to_remote.push(
                        a,
                        Uplink::Stop {
                            index,
                            epoch,
                            stop_id,
                        },
                    );
                }
            }
            Outgoing::Hold => {}
            Outgoing::Nothing => self.operator_done = true,
        }
    }

    fn local_receive(&mut self, fb: RemoteFeedback) {
        // One clock for both sites: the capture stamp is local time as it is.
        let input = FeedbackIn {
            j: fb.j,
            epoch: fb.epoch,
            stop_ack: fb.stop_ack,
            pose: fb.pose,
            ranges: fb.ranges,
            measured_ns: fb.pose_ns,
            resync: fb.resync.is_some(),
        };
        if self.local.on_feedback(&input, self.t_ns) > 0
            && let Some(s) = self.local.supervisor()
        {
            let (now, measured) = (self.t_ns, fb.pose_ns);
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
        if let Uplink::Command { index, .. } = p
            && let Some(rec) = self.command_mut(index)
        {
            rec.arrival_ns = Some(now);
        }
        let events = &mut self.events;
        self.remote.receive(&p, now, &mut |e| events.push(e));
        self.handle_remote_events();
    }

    /// What the remote site did, in order: releases to record, feedback to send.
    fn handle_remote_events(&mut self) {
        // Taken out so that handling can borrow the simulation; put back to keep its capacity.
        let mut events = std::mem::take(&mut self.events);
        for e in events.drain(..) {
            match e {
                RemoteEvent::Released {
                    command,
                    accepted,
                    path_start,
                } => self.remote_released(&command, accepted, path_start),
                RemoteEvent::Feedback(f, kind) => self.send_feedback(&f, kind),
                RemoteEvent::StaleRefused {
                    index,
                    epoch,
                    announced_epoch,
                } => self.trace.stale_refused.push(StaleRecord {
                    index,
                    epoch,
                    announced_epoch,
                    at_ns: self.t_ns,
                }),
            }
        }
        self.events = events;
    }

    fn remote_released(&mut self, c: &FilteredCommand, accepted: bool, vertex: Pose) {
        if let Some(rec) = self.command_mut(c.index) {
            rec.emit_ns = Some(c.emit_ns);
        }
        if accepted && self.arch.uses_path_follower() {
            let tr = self.remote_period_ns as f64 * 1e-9;
            let direction = self.entry_direction(vertex, c.twist, tr);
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

    fn send_feedback(&mut self, f: &RemoteFeedback, kind: FeedbackKind) {
        let now = self.t_ns;
        let arrival = self.downlink.send(now);
        self.trace.remote_to_local.push(PacketRecord {
            index: f.j,
            send_ns: now,
            arrival_ns: arrival,
        });
        if kind != FeedbackKind::Started {
            self.trace.announcements.push(AnnouncementRecord {
                epoch: f.epoch,
                repeat: kind == FeedbackKind::Repeat,
                send_ns: now,
                arrival_ns: arrival,
            });
        }
        if let Some(a) = arrival {
            self.to_local.push(a, *f);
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
        // Every tick measures both, stamped now: the remote site's freshness rules never hold
        // the robot here.
        self.remote.on_pose(&PoseSample {
            pose: measured,
            quality: 100,
            stamp_ns: now,
        });
        self.remote.on_ranges(&RangeSample {
            ranges,
            invalid: 0,
            stamp_ns: now,
        });
        let events = &mut self.events;
        let tick = self.remote.tick(now, &mut |e| events.push(e));
        let out = tick.output.expect("a fresh posture at every tick");
        if !self.arch.uses_path_follower() {
            for k in out.started.iter() {
                self.record_start(k, now, truth);
            }
        }
        if self.arch.uses_path_follower() {
            self.detect_entries(now, truth, out.started.last());
        }
        if out.resync.is_some() {
            self.pending_entries.clear();
        }
        self.handle_remote_events();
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
            backlog: self.remote.backlog() as u32,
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
        self.trace.refused = self.remote.filter.refused();
        self.trace.epoch_local = self.local.epoch();
        self.trace.epoch_remote = self.remote.control.controller().epoch();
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
