//! The operator's site in one schema, for the simulation and for real runs alike: the
//! virtual robot, the real robot as the operator learns of it, the commands sent, the feedback
//! received, the supervisor's cells and one-way delays. `yonder experiment
//! --record DIR` writes each architecture's simulated run with it, so that a simulated and a
//! real run open side by side with the same topics (`docs/recording.md`).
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
    seq: u32,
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
            out,
            seq: 0,
        }
    }

    fn put(&mut self, ch: ChannelId, ns: i64, v: &Value) -> Result<(), WriteError> {
        self.seq = self.seq.wrapping_add(1);
        self.out
            .write_json(ch, self.seq, ipc_types::stamp_u64(ns), v)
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
        epoch: u32,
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
        j: u32,
        epoch: u32,
        p: Pose,
        measured_ns: Option<i64>,
        flags: u32,
    ) -> Result<(), WriteError> {
        self.put(
            self.feedback,
            ns,
            &views::feedback_received(j, epoch, p, measured_ns, ns, flags),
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
            Event::Feedback(j, p, sent) => site.feedback(t, j, 0, p, Some(sent), 0)?,
            Event::Delay(up, i, d) => site.delay(t, up, i, d)?,
            Event::Cells => site.cells(t, &trace.cells_final, cell_cm)?,
        }
    }
    site.finish()
}
