//! The console's hub: turns the loop's [`OperatorSnapshot`]s into the page's JSON messages,
//! keeps what the page shows over time (the trails of both robots, the log, the last minute
//! of one-way delays, the run report), and the control state (which tab drives). It runs on
//! the web server's own thread; the T-loop never waits for it.
//!
//! Every figure in a message comes from a snapshot (the operator core) or from the report's
//! trace: the page formats and draws, it computes nothing of the model.
//!
//! Messages (server → page), JSON text:
//! - `hello`: once per connection: the map, the scenario, the limits, the tab's id;
//! - `state`: per snapshot; `full: true` carries whole trails and histories (a tab's first
//!   state, or after it missed one), otherwise only what is new;
//! - `control`: which tab drives, whenever that changes (and who took it);
//! - `refused`: an input from a tab that does not drive;
//! - `report`: the run report and its plots (SVG), when the run (or the scenario) ends.

use super::super::snapshot::{CellView, DelaySample, Event, OperatorSnapshot};
use crate::operator::snapshot::{EventKind, StopState};
use serde_json::{Value, json};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use teleop::Pose;
use teleop::scenario::Scenario;
use teleop::sim::{Architecture, Metrics, Trace};

/// Points of each trail kept (the oldest are dropped beyond it).
pub const TRAIL_MAX: usize = 6000;
/// A new virtual-trail point once the robot moved this far (cm).
const TRAIL_STEP_CM: f64 = 0.5;
/// Log entries kept for a new tab.
const LOG_MAX: usize = 200;
/// Deltas kept for a tab that is a few frames behind (beyond: a whole frame).
pub const DELTAS_KEPT: usize = 16;
/// One-way delay history kept for the plot (ns).
const DELAY_WINDOW_NS: i64 = 70_000_000_000;

/// The server's counters, shown on the page and read by tests and benchmarks.
#[derive(Debug, Default)]
pub struct Counters {
    pub connections: AtomicU64,
    pub open: AtomicU64,
    pub refused_busy: AtomicU64,
    pub http_requests: AtomicU64,
    pub http_bad: AtomicU64,
    pub ws_bad_origin: AtomicU64,
    pub ws_bad_token: AtomicU64,
    pub messages: AtomicU64,
    pub malformed: AtomicU64,
    pub oversized: AtomicU64,
    pub protocol_errors: AtomicU64,
    pub inputs_refused: AtomicU64,
    pub inputs_dropped: AtomicU64,
    pub slow_cut: AtomicU64,
    pub frames_sent: AtomicU64,
    pub full_frames_sent: AtomicU64,
}

impl Counters {
    pub fn add(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }

    pub fn to_json(&self) -> Value {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        json!({
            "connections": g(&self.connections),
            "open": g(&self.open),
            "refused_busy": g(&self.refused_busy),
            "http_requests": g(&self.http_requests),
            "http_bad": g(&self.http_bad),
            "ws_bad_origin": g(&self.ws_bad_origin),
            "ws_bad_token": g(&self.ws_bad_token),
            "messages": g(&self.messages),
            "malformed": g(&self.malformed),
            "oversized": g(&self.oversized),
            "protocol_errors": g(&self.protocol_errors),
            "inputs_refused": g(&self.inputs_refused),
            "inputs_dropped": g(&self.inputs_dropped),
            "slow_cut": g(&self.slow_cut),
            "frames_sent": g(&self.frames_sent),
            "full_frames_sent": g(&self.full_frames_sent),
        })
    }
}

/// Which tab drives, and the last change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Control {
    pub driver: Option<u64>,
    /// Increases with every change.
    pub version: u64,
    pub prev: Option<u64>,
    pub by: Option<u64>,
    pub why: &'static str,
    pub at_ns: i64,
}

impl Control {
    pub fn to_json(&self, t0_ns: i64) -> Value {
        json!({
            "t": "control",
            "driver": self.driver,
            "prev": self.prev,
            "by": self.by,
            "why": self.why,
            "version": self.version,
            "at_ms": ms(self.at_ns - t0_ns),
        })
    }
}

/// What the hub keeps between snapshots (behind the server's lock).
#[derive(Debug)]
pub struct Hub {
    pub t0_ns: i64,
    /// Frames made so far; a frame is one snapshot turned into messages.
    pub frame: u64,
    /// The newest frames as deltas against their previous frame, shared by every tab:
    /// (frame, message), oldest first, at most [`DELTAS_KEPT`].
    pub deltas: VecDeque<(u64, Arc<str>)>,
    last: Option<Value>,
    virtual_trail: VecDeque<[f64; 2]>,
    real_trail: VecDeque<[f64; 2]>,
    new_virtual: Vec<[f64; 2]>,
    new_real: Vec<[f64; 2]>,
    last_j: Option<u32>,
    log: VecDeque<Event>,
    delays: VecDeque<DelaySample>,
    last_event: u64,
    last_delay: u64,
    cells: Value,
    pub report: Option<Arc<str>>,
    pub control: Control,
    pub hello: Value,
}

fn ms(ns: i64) -> f64 {
    (ns as f64 / 1e4).round() / 100.0
}

fn r2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

fn pose(p: Pose) -> [f64; 3] {
    [r2(p.x), r2(p.y), (p.theta * 1e4).round() / 1e4]
}

fn opt_ms(ns: Option<i64>) -> Option<f64> {
    ns.map(ms)
}

fn cells_json(cells: &[CellView]) -> Value {
    // Flat [p, q, life·1000, remaining in 0.01 s, …]: a few thousand cells stay small.
    let mut v = Vec::with_capacity(cells.len() * 4);
    for c in cells {
        v.push(json!(c.p));
        v.push(json!(c.q));
        v.push(json!((c.life * 1000.0).round() as i64));
        v.push(json!((c.remaining_s * 100.0).round() as i64));
    }
    Value::Array(v)
}

fn event_json(e: &Event, t0: i64) -> Value {
    let mut v = serde_json::to_value(e.kind).unwrap_or(Value::Null);
    if let Value::Object(m) = &mut v {
        m.insert("id".into(), json!(e.id));
        m.insert("t_ms".into(), json!(ms(e.t_ns - t0)));
        if let EventKind::Resync { pose: p, .. } = e.kind {
            m.insert("pose".into(), json!(pose(p)));
        }
    }
    v
}

fn delay_json(d: &DelaySample, t0: i64) -> Value {
    json!({
        "id": d.id,
        "t_ms": ms(d.t_ns - t0),
        "rtt_ms": ms(d.rtt_ns),
        "up_ms": opt_ms(d.up_ns),
        "down_ms": opt_ms(d.down_ns),
    })
}

impl Hub {
    /// `hello` is the static part of every tab's first message.
    pub fn new(t0_ns: i64, hello: Value) -> Self {
        Self {
            t0_ns,
            frame: 0,
            deltas: VecDeque::with_capacity(DELTAS_KEPT),
            last: None,
            virtual_trail: VecDeque::with_capacity(TRAIL_MAX),
            real_trail: VecDeque::with_capacity(TRAIL_MAX),
            new_virtual: Vec::new(),
            new_real: Vec::new(),
            last_j: None,
            log: VecDeque::with_capacity(LOG_MAX),
            delays: VecDeque::new(),
            last_event: 0,
            last_delay: 0,
            cells: Value::Array(Vec::new()),
            report: None,
            control: Control {
                at_ns: t0_ns,
                ..Control::default()
            },
            hello,
        }
    }

    /// The static description of the run: map, scenario, limits.
    pub fn hello_json(
        scenario: &Scenario,
        arch: Architecture,
        hold: (f64, f64),
        supervisor: bool,
    ) -> Value {
        let m = &scenario.virtual_map;
        let f = &scenario.file;
        let sup = &f.local.supervisor;
        json!({
            "t": "hello",
            "version": 1,
            "scenario": f.name,
            "description": f.description,
            "arch": arch.name(),
            "period_s": f.local.period_s,
            "map": {
                "name": m.name(),
                "w": m.width_cm(),
                "h": m.height_cm(),
                "rects": m.rects().iter().map(|r| [r.x_cm, r.y_cm, r.w_cm, r.h_cm]).collect::<Vec<_>>(),
                "circles": m.circles().iter().map(|c| [c.x_cm, c.y_cm, c.r_cm]).collect::<Vec<_>>(),
                "segments": m.segments().iter().map(|s| [s.x1_cm, s.y1_cm, s.x2_cm, s.y2_cm]).collect::<Vec<_>>(),
            },
            "start": pose(scenario.start()),
            "supervisor": supervisor,
            "cell_cm": sup.cell_cm,
            "t_life_s": sup.t_life_s(),
            "l_th": sup.l_th,
            "robot": {
                "body_cm": f.remote.robot.body_cm,
                "v_max_cm_s": f.remote.robot.v_max_cm_s,
                "omega_max_rad_s": f.remote.robot.omega_max_rad_s,
            },
            "hold": { "v_cm_s": hold.0, "omega_rad_s": hold.1 },
            "keys": { "v_step_cm_s": 5.0, "omega_step_rad_s": 0.5 },
        })
    }

    /// Takes one snapshot in: updates trails and histories and makes the frame's delta.
    pub fn on_snapshot(&mut self, s: &OperatorSnapshot, counters: &Counters) {
        let t0 = self.t0_ns;
        self.frame += 1;
        self.new_virtual.clear();
        self.new_real.clear();
        let vp = [r2(s.virtual_pose.x), r2(s.virtual_pose.y)];
        let moved = self
            .virtual_trail
            .back()
            .is_none_or(|b| (b[0] - vp[0]).hypot(b[1] - vp[1]) >= TRAIL_STEP_CM);
        if moved && s.step.is_some() {
            push_capped(&mut self.virtual_trail, vp);
            self.new_virtual.push(vp);
        }
        if let Some(f) = &s.feedback
            && self.last_j != Some(f.j)
        {
            self.last_j = Some(f.j);
            let p = [r2(f.pose.x), r2(f.pose.y)];
            push_capped(&mut self.real_trail, p);
            self.new_real.push(p);
        }
        let mut new_events = Vec::new();
        let seen = self.last_event;
        for e in s.events.iter().filter(|e| e.id > seen) {
            self.last_event = e.id;
            if self.log.len() == LOG_MAX {
                self.log.pop_front();
            }
            self.log.push_back(*e);
            new_events.push(event_json(e, t0));
        }
        let mut new_delays = Vec::new();
        let seen = self.last_delay;
        for d in s.delays.iter().filter(|d| d.id > seen) {
            self.last_delay = d.id;
            self.delays.push_back(*d);
            new_delays.push(delay_json(d, t0));
        }
        while self
            .delays
            .front()
            .is_some_and(|d| s.t_ns - d.t_ns > DELAY_WINDOW_NS)
        {
            self.delays.pop_front();
        }
        if s.cells_fresh {
            self.cells = cells_json(&s.cells);
        }
        let base = self.state_json(s, counters);
        let mut delta = base.clone();
        if let Value::Object(m) = &mut delta {
            m.insert("full".into(), json!(false));
            m.insert(
                "trail".into(),
                json!({ "v": self.new_virtual, "r": self.new_real }),
            );
            m.insert("events".into(), Value::Array(new_events));
            m.insert("delays".into(), Value::Array(new_delays));
            if s.cells_fresh {
                m.insert("cells".into(), self.cells.clone());
            }
        }
        if self.deltas.len() == DELTAS_KEPT {
            self.deltas.pop_front();
        }
        self.deltas
            .push_back((self.frame, Arc::from(delta.to_string())));
        self.last = Some(base);
    }

    /// What a tab that has taken frame `seen` gets next: the deltas after it, in order, or
    /// one whole frame when it is further behind (or new). Empty when it is up to date.
    pub fn since(&self, seen: u64) -> (Vec<Arc<str>>, bool) {
        if seen >= self.frame {
            return (Vec::new(), false);
        }
        match self.deltas.front() {
            Some((oldest, _)) if seen > 0 && *oldest <= seen + 1 => (
                self.deltas
                    .iter()
                    .filter(|(f, _)| *f > seen)
                    .map(|(_, m)| m.clone())
                    .collect(),
                false,
            ),
            _ => (self.full().map(Arc::from).into_iter().collect(), true),
        }
    }

    /// The newest frame with whole trails, log, delay history and cells.
    pub fn full(&self) -> Option<String> {
        let mut v = self.last.clone()?;
        let t0 = self.t0_ns;
        if let Value::Object(m) = &mut v {
            m.insert("full".into(), json!(true));
            m.insert(
                "trail".into(),
                json!({ "v": self.virtual_trail, "r": self.real_trail }),
            );
            m.insert(
                "events".into(),
                Value::Array(self.log.iter().map(|e| event_json(e, t0)).collect()),
            );
            m.insert(
                "delays".into(),
                Value::Array(self.delays.iter().map(|d| delay_json(d, t0)).collect()),
            );
            m.insert("cells".into(), self.cells.clone());
        }
        Some(v.to_string())
    }

    fn state_json(&self, s: &OperatorSnapshot, counters: &Counters) -> Value {
        let t0 = self.t0_ns;
        let now = s.t_ns;
        let l = &s.link;
        json!({
            "t": "state",
            "frame": self.frame,
            "seq": s.seq,
            "now_ms": ms(now - t0),
            "phase": s.phase,
            "driver_kind": s.driver,
            "step": s.step,
            "step_ms": ms(s.step_ns - t0),
            "step_kind": s.step_kind,
            "pe": pose(s.estimate),
            "vp": pose(s.virtual_pose),
            "cmd": [r2(s.command.v), r2(s.command.omega)],
            "fb": s.feedback.map(|f| json!({
                "j": f.j,
                "pose": pose(f.pose),
                // The age of what the operator sees of the real robot: since it was measured
                // (before clock sync: since it arrived).
                "age_ms": ms(now - f.measured_ns.unwrap_or(f.received_ns)),
                "synced": f.measured_ns.is_some(),
            })),
            "epoch": s.epoch,
            "resyncs": s.resyncs,
            "err_cm": s.path_error_cm.map(r2),
            "backlog": s.backlog.iter().map(|b| [f64::from(b.k), r2(b.pose.x), r2(b.pose.y)]).collect::<Vec<_>>(),
            "backlog_len": s.backlog_len,
            "cells_total": s.cells_total,
            "plan": {
                "goals": s.plan.goals.iter().map(|g| [r2(g.0), r2(g.1)]).collect::<Vec<_>>(),
                "path": s.plan.waypoints.iter().map(|g| [r2(g.0), r2(g.1)]).collect::<Vec<_>>(),
                "reached": s.plan.goals_reached,
                "failed": s.plan.plans_failed,
            },
            "link": {
                "up": l.up,
                "rtt_ms": opt_ms(l.rtt_ns),
                "offset_ms": opt_ms(l.offset_ns),
                "up_ms": opt_ms(l.up_ns),
                "down_ms": opt_ms(l.down_ns),
                "down_lost": l.down_lost,
                "down_expected": l.down_expected,
                "pings_unanswered": l.pings_unanswered,
                "pings_sent": l.pings_sent,
                "rx_dropped": l.rx_dropped,
                "robot_rtt_ms": l.robot_rtt_us.map(|u| f64::from(u) / 1000.0),
                "robot_overruns": l.robot_overruns,
            },
            "stop": match s.stop {
                StopState::Driving => json!({ "state": "driving" }),
                StopState::Sent { stop_id, index, at_ns } => json!({
                    "state": "sent", "id": stop_id, "index": index, "age_ms": ms(now - at_ns)
                }),
                StopState::Acknowledged { stop_id, index, at_ns } => json!({
                    "state": "acknowledged", "id": stop_id, "index": index, "age_ms": ms(now - at_ns)
                }),
            },
            "loop": {
                "dropped": s.dropped,
                "inputs_applied": s.inputs_applied,
                "inputs_dropped": s.inputs_dropped,
            },
            "server": counters.to_json(),
            "control": { "driver": self.control.driver, "version": self.control.version },
        })
    }

    /// The run report: metrics from the trace (as `yonder experiment` computes them) and the
    /// paths and time-difference plots as SVG. (The console's own plot shows the link's
    /// delays.)
    pub fn set_report(
        &mut self,
        scenario: &Scenario,
        arch: Architecture,
        trace: &Trace,
        label: &str,
    ) {
        let metrics = Metrics::from_trace(arch.name(), trace);
        let plot = |r: anyhow::Result<String>| r.unwrap_or_default();
        let traces = [(arch, from_first_issue(trace))];
        let v = json!({
            "t": "report",
            "label": label,
            "metrics": metrics,
            "plots": {
                "paths": plot(crate::plot::paths(scenario, &[(arch, trace)])),
                "time_difference": plot(crate::plot::time_difference(&traces)),
            },
        });
        self.report = Some(Arc::from(v.to_string()));
    }
}

/// The trace's commands with their times counted from the first issue: the operator's clock
/// is the PC's monotonic clock, whose zero means nothing to a reader of the plot.
fn from_first_issue(trace: &Trace) -> Trace {
    let t0 = trace.commands.first().map_or(0, |c| c.issue_ns);
    let mut t = Trace {
        commands: trace.commands.clone(),
        ..Trace::default()
    };
    for c in &mut t.commands {
        c.issue_ns -= t0;
        c.start_ns = c.start_ns.map(|s| s - t0);
        c.arrival_ns = c.arrival_ns.map(|s| s - t0);
        c.emit_ns = c.emit_ns.map(|s| s - t0);
    }
    t
}

fn push_capped(q: &mut VecDeque<[f64; 2]>, p: [f64; 2]) {
    if q.len() == TRAIL_MAX {
        q.pop_front();
    }
    q.push_back(p);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::snapshot::FeedbackView;

    fn hub() -> Hub {
        Hub::new(0, json!({ "t": "hello" }))
    }

    fn snap(seq: u64, x: f64, j: Option<u32>) -> OperatorSnapshot {
        let mut s = OperatorSnapshot::with_capacity();
        s.seq = seq;
        s.t_ns = seq as i64 * 33_000_000;
        s.step = Some(seq as u32);
        s.virtual_pose = Pose::new(x, 10.0, 0.0);
        s.feedback = j.map(|j| FeedbackView {
            j,
            pose: Pose::new(x - 5.0, 10.0, 0.0),
            measured_ns: Some(0),
            received_ns: 0,
        });
        s
    }

    #[test]
    fn deltas_carry_only_new_trail_points_and_the_full_frame_all_of_them() {
        let mut h = hub();
        let c = Counters::default();
        h.on_snapshot(&snap(1, 10.0, None), &c);
        h.on_snapshot(&snap(2, 10.1, Some(0)), &c); // moved less than the step: no point
        h.on_snapshot(&snap(3, 12.0, Some(1)), &c);
        let d: Value = serde_json::from_str(&h.deltas.back().unwrap().1).unwrap();
        assert_eq!(d["full"], false);
        assert_eq!(d["trail"]["v"], json!([[12.0, 10.0]]));
        assert_eq!(d["trail"]["r"], json!([[7.0, 10.0]]));
        let f: Value = serde_json::from_str(&h.full().unwrap()).unwrap();
        assert_eq!(f["full"], true);
        assert_eq!(f["trail"]["v"], json!([[10.0, 10.0], [12.0, 10.0]]));
        assert_eq!(f["trail"]["r"], json!([[5.1, 10.0], [7.0, 10.0]]));
        assert_eq!(f["frame"], 3);
        // A tab one or two frames behind gets the deltas in order; a new tab a whole frame.
        let (m, whole) = h.since(1);
        assert!(!whole && m.len() == 2);
        assert!(h.since(3).0.is_empty());
        assert!(h.since(0).1);
    }

    #[test]
    fn events_are_sent_once_and_kept_for_new_tabs() {
        let mut h = hub();
        let c = Counters::default();
        let mut s = snap(1, 0.0, None);
        s.events.push(Event {
            id: 1,
            t_ns: 5_000_000,
            kind: EventKind::Link { up: true },
        });
        h.on_snapshot(&s, &c);
        let d: Value = serde_json::from_str(&h.deltas.back().unwrap().1).unwrap();
        assert_eq!(d["events"][0]["kind"], "link");
        assert_eq!(d["events"][0]["t_ms"], 5.0);
        // The same ring again (the loop repeats it): nothing new.
        h.on_snapshot(&s, &c);
        let d: Value = serde_json::from_str(&h.deltas.back().unwrap().1).unwrap();
        assert_eq!(d["events"], json!([]));
        let f: Value = serde_json::from_str(&h.full().unwrap()).unwrap();
        assert_eq!(f["events"].as_array().unwrap().len(), 1);
    }
}
