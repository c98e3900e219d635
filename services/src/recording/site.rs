//! The operator's site in one schema, for the simulation and for real runs alike: the
//! virtual robot, the real robot as the operator learns of it, the commands sent, the feedback
//! received, the supervisor's cells and one-way delays. `yonder experiment
//! --record DIR` writes each architecture's simulated run with it, and `yonder run operator
//! --record FILE` a real run (`recording::operator`), so that a simulated and a real run open
//! side by side with the same topics (`docs/recording.md`). A real run adds what only it has:
//! stops, clock-sync exchanges, the link's figures, the log of events, the moving virtual
//! robot and the recorder's own accounting; a channel with no message is not in the file.
//!
//! Log times never go back on a channel: an event older than the channel's last message
//! (a step that ran late, after a feedback that arrived first) is logged at that message's
//! time, and its payload keeps its own.
//!
//! This module must never read a clock: every message carries the time it is given.

use super::Outputs;
use super::views;
use super::writer::{ChannelId, FileSummary, RecordingWriter, WriteError, WriterSettings};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use teleop::Pose;
use teleop::env::Map;
use teleop::sim::Trace;

/// The site channels of one recording.
#[derive(Debug)]
pub struct SiteRecorder {
    out: Outputs,
    virtual_pose: ChannelId,
    robot_pose: ChannelId,
    tf: ChannelId,
    command: ChannelId,
    feedback: ChannelId,
    cells: ChannelId,
    delay: ChannelId,
    map: ChannelId,
    real_map: ChannelId,
    virtual_robot: ChannelId,
    stop: ChannelId,
    clock: ChannelId,
    link: ChannelId,
    events: ChannelId,
    stats: ChannelId,
    seq: u32,
    /// The last log time of each channel, by index.
    last_ns: Vec<u64>,
}

impl SiteRecorder {
    /// Registers the site channels on `out`.
    pub fn new(mut out: Outputs) -> Self {
        Self {
            virtual_pose: out.view_channel("/virtual/pose", views::POSE_IN_FRAME),
            robot_pose: out.view_channel("/robot/pose", views::POSE_IN_FRAME),
            tf: out.view_channel("/tf", views::FRAME_TRANSFORM),
            command: out.view_channel("/operator/command", views::COMMAND_SENT),
            feedback: out.view_channel("/operator/feedback", views::FEEDBACK_RECEIVED),
            cells: out.view_channel("/supervisor/cells", views::SCENE_UPDATE),
            delay: out.view_channel("/link/delay", views::ONE_WAY_DELAY),
            map: out.view_channel("/map", views::SCENE_UPDATE),
            real_map: out.view_channel("/map/real", views::SCENE_UPDATE),
            virtual_robot: out.view_channel("/virtual/robot", views::POSE_IN_FRAME),
            stop: out.view_channel("/operator/stop", views::STOP_EVENT),
            clock: out.view_channel("/link/clock", views::CLOCK_EXCHANGE),
            link: out.view_channel("/link", views::LINK_DELAYS),
            events: out.view_channel("/operator/events", views::OPERATOR_EVENT),
            stats: out.view_channel("/recorder/stats", views::SITE_RECORDER_STATS),
            out,
            seq: 0,
            last_ns: Vec::new(),
        }
    }

    fn put(&mut self, ch: ChannelId, ns: i64, v: &Value) -> Result<(), WriteError> {
        self.seq = self.seq.wrapping_add(1);
        if self.last_ns.len() <= ch.index() {
            self.last_ns.resize(ch.index() + 1, 0);
        }
        let log = ipc_types::stamp_u64(ns).max(self.last_ns[ch.index()]);
        self.last_ns[ch.index()] = log;
        self.out.write_json(ch, self.seq, log, v)
    }

    /// The outputs (for the live view's counters, and closing chunks on a quiet run).
    pub fn outputs(&mut self) -> &mut Outputs {
        &mut self.out
    }

    /// The virtual robot now: P_e(i) driven with u_r(i) for the time since step i.
    pub fn virtual_robot(&mut self, ns: i64, p: Pose) -> Result<(), WriteError> {
        self.put(self.virtual_robot, ns, &views::pose_in_frame(ns, p))
    }

    /// An operator stop `event` (`sent`, `resent`, `acknowledged`) at `ns`.
    pub fn stop(&mut self, ns: i64, event: &str, stop_id: u32) -> Result<(), WriteError> {
        self.put(self.stop, ns, &views::stop_event(event, stop_id, ns))
    }

    /// A clock-sync exchange, logged at its pong's arrival (t4).
    pub fn clock_exchange(
        &mut self,
        t: [i64; 4],
        rtt_ns: i64,
        offset_ns: Option<i64>,
    ) -> Result<(), WriteError> {
        self.put(
            self.clock,
            t[3],
            &views::clock_exchange(t, rtt_ns, offset_ns),
        )
    }

    /// The link's figures as the operator knows them now.
    pub fn link(&mut self, ns: i64, l: &views::LinkFigures) -> Result<(), WriteError> {
        self.put(self.link, ns, &l.json())
    }

    /// One entry of the operator's log (`yonder.v1.OperatorEvent`).
    pub fn event(&mut self, ns: i64, v: &Value) -> Result<(), WriteError> {
        self.put(self.events, ns, v)
    }

    /// The recorder's accounting (`yonder.v1.SiteRecorderStats`).
    pub fn stats(&mut self, ns: i64, v: &Value) -> Result<(), WriteError> {
        self.put(self.stats, ns, v)
    }

    /// The operator's map (`/map`) or, in a simulation, the real room's (`/map/real`).
    pub fn map(&mut self, ns: i64, map: &Map, real: bool) -> Result<(), WriteError> {
        let (ch, id) = if real {
            (self.real_map, "real-map")
        } else {
            (self.map, "map")
        };
        self.put(ch, ns, &views::map_scene(ns, id, map))
    }

    /// P_e(i): where the virtual robot is placed.
    pub fn virtual_pose(&mut self, ns: i64, p: Pose) -> Result<(), WriteError> {
        self.put(self.virtual_pose, ns, &views::pose_in_frame(ns, p))?;
        self.put(
            self.tf,
            ns,
            &views::frame_transform(ns, views::FRAME_VIRTUAL, p),
        )
    }

    /// The real robot's posture.
    pub fn robot_pose(&mut self, ns: i64, p: Pose) -> Result<(), WriteError> {
        self.put(self.robot_pose, ns, &views::pose_in_frame(ns, p))?;
        self.put(
            self.tf,
            ns,
            &views::frame_transform(ns, views::FRAME_ROBOT, p),
        )
    }

    /// A command sent.
    pub fn command(
        &mut self,
        ns: i64,
        index: u32,
        epoch: u64,
        v: f64,
        omega: f64,
    ) -> Result<(), WriteError> {
        self.put(
            self.command,
            ns,
            &views::command_sent(index, epoch, v, omega, ns),
        )
    }

    /// A feedback received at `ns`.
    pub fn feedback(
        &mut self,
        ns: i64,
        f: &views::FeedbackFields,
        measured_ns: Option<i64>,
    ) -> Result<(), WriteError> {
        self.put(
            self.feedback,
            ns,
            &views::feedback_received(f, measured_ns, ns),
        )
    }

    /// The supervisor's occupied cells now.
    pub fn cells(&mut self, ns: i64, cells: &[(i32, i32)], cell_cm: f64) -> Result<(), WriteError> {
        self.put(self.cells, ns, &views::cells_scene(ns, cells, cell_cm))
    }

    /// A packet's one-way delay, logged at its arrival.
    pub fn delay(
        &mut self,
        ns: i64,
        local_to_remote: bool,
        index: u32,
        delay_ns: i64,
    ) -> Result<(), WriteError> {
        let dir = if local_to_remote {
            "local_to_remote"
        } else {
            "remote_to_local"
        };
        self.put(self.delay, ns, &views::one_way_delay(dir, index, delay_ns))
    }

    /// Finishes the file.
    pub fn finish(self) -> Result<Vec<FileSummary>, WriteError> {
        self.out.finish()
    }
}

/// One event of a simulated run, for time ordering.
enum Event<'a> {
    Virtual(Pose),
    Robot(Pose),
    Command(&'a teleop::sim::CommandRecord),
    Feedback(u32, Pose, i64),
    Delay(bool, u32, i64),
    Cells,
}

/// Writes one architecture's simulated run to `path` in the site schema.
pub fn write_trace(
    path: &Path,
    scenario: &teleop::scenario::Scenario,
    arch: teleop::sim::Architecture,
    seed: u64,
    trace: &Trace,
) -> Result<Vec<FileSummary>, WriteError> {
    let meta = BTreeMap::from([
        ("site".to_owned(), "simulation".to_owned()),
        ("scenario".to_owned(), scenario.file.name.clone()),
        ("architecture".to_owned(), arch.name().to_owned()),
        ("seed".to_owned(), seed.to_string()),
        (
            "log_time_clock".to_owned(),
            "simulation time from 0".to_owned(),
        ),
        (
            "yonder_version".to_owned(),
            env!("CARGO_PKG_VERSION").to_owned(),
        ),
    ]);
    let writer = RecordingWriter::new(path, WriterSettings::default(), meta);
    let mut site = SiteRecorder::new(Outputs::new(Some(writer), None));
    site.map(0, &scenario.virtual_map, false)?;
    site.map(0, &scenario.real_map, true)?;
    let mut events: Vec<(i64, Event<'_>)> = Vec::with_capacity(trace.ticks.len() * 2);
    events.extend(
        trace
            .local
            .iter()
            .map(|l| (l.t_ns, Event::Virtual(l.virtual_pose))),
    );
    events.extend(trace.ticks.iter().map(|t| (t.t_ns, Event::Robot(t.pose))));
    events.extend(
        trace
            .commands
            .iter()
            .map(|c| (c.issue_ns, Event::Command(c))),
    );
    // The pose a feedback carries is the robot's at the tick that sent it.
    let pose_at = |ns: i64| {
        let k = trace.ticks.partition_point(|t| t.t_ns <= ns);
        trace
            .ticks
            .get(k.saturating_sub(1))
            .map_or(scenario.start(), |t| t.pose)
    };
    for p in &trace.remote_to_local {
        if let Some(a) = p.arrival_ns {
            events.push((a, Event::Feedback(p.index, pose_at(p.send_ns), p.send_ns)));
            events.push((a, Event::Delay(false, p.index, a - p.send_ns)));
        }
    }
    for p in &trace.local_to_remote {
        if let Some(a) = p.arrival_ns {
            events.push((a, Event::Delay(true, p.index, a - p.send_ns)));
        }
    }
    let end = events.iter().map(|(t, _)| *t).max().unwrap_or(0);
    if !trace.cells_final.is_empty() {
        events.push((end, Event::Cells));
    }
    events.sort_by_key(|(t, _)| *t);
    let cell_cm = scenario.file.local.supervisor.cell_cm;
    for (t, e) in events {
        match e {
            Event::Virtual(p) => site.virtual_pose(t, p)?,
            Event::Robot(p) => site.robot_pose(t, p)?,
            Event::Command(c) => site.command(t, c.k, 0, c.twist.v, c.twist.omega)?,
            Event::Feedback(j, pose, sent) => {
                let f = views::FeedbackFields {
                    j,
                    epoch: 0,
                    pose,
                    ranges_cm: None,
                    flags: 0,
                };
                site.feedback(t, &f, Some(sent))?
            }
            Event::Delay(up, i, d) => site.delay(t, up, i, d)?,
            Event::Cells => site.cells(t, &trace.cells_final, cell_cm)?,
        }
    }
    site.finish()
}
