//! `yonder run operator --record FILE` and `--foxglove ADDR`: the operator's site as an MCAP
//! file and as a live Foxglove view, in the site schema of [`super::site`] (the simulation's,
//! plus what only a real run has). `docs/recording.md` lists the channels.
//!
//! Where the data comes from: the T-loop has one snapshot source
//! ([`SnapshotFanout`](crate::operator::snapshot::SnapshotFanout)); this recorder is its second
//! consumer beside the console, through a queue of its own. Each recorded snapshot carries
//! every command, stop, feedback, clock-sync exchange and local step since the one before
//! ([`RecordEvents`](crate::operator::snapshot::RecordEvents)), so nothing here taps the loop
//! and a slow recorder delays events rather than losing them; what it could not have is
//! counted in `/recorder/stats` (snapshots the loop skipped, log events that left the ring
//! before a snapshot carried them).
//!
//! One thread, at nice 10, owns the file and the live server: it formats, compresses and
//! writes off the loop. It must never block the loop: it only takes queued snapshots and gives
//! their buffers back.

use super::Outputs;
use super::foxglove::{Broadcaster, ServerSettings};
use super::site::SiteRecorder;
use super::views::{FeedbackFields, LinkFigures};
use super::writer::{FileSummary, RecordingWriter, WriterSettings};
use crate::operator::snapshot::{Event, OperatorSnapshot, SnapshotReceiver};
use anyhow::Context;
use crossbeam_channel::RecvTimeoutError;
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::Duration;
use teleop::scenario::Scenario;
use teleop::sim::Architecture;

/// How often `/recorder/stats` is written (ns of the operator's clock).
const STATS_EVERY_NS: i64 = 1_000_000_000;
/// Supervisor cells that did not change are written again after this long (ns), so a viewer
/// that seeks lands near a full set.
const CELLS_REPEAT_NS: i64 = 1_000_000_000;

/// Where the operator's site goes.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The MCAP file (an existing one is never overwritten).
    pub file: Option<PathBuf>,
    /// The live Foxglove view's address (already checked against the loopback rule).
    pub foxglove: Option<SocketAddr>,
    /// The operator's config file, for the metadata.
    pub config: PathBuf,
}

/// What a finished recording wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Summary {
    pub files: Vec<FileSummary>,
    pub written: Written,
    /// Snapshots the loop skipped because this recorder was behind (their events came later).
    pub snapshots_skipped: u64,
    /// Log events that left the ring before a recorded snapshot carried them.
    pub events_lost: u64,
    pub write_errors: u64,
}

/// Messages written per kind of event.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Written {
    pub steps: u64,
    pub commands: u64,
    pub stops_sent: u64,
    pub stops_acknowledged: u64,
    pub feedback: u64,
    pub clock_exchanges: u64,
    pub events: u64,
}

/// The running recorder: see the module documentation.
#[derive(Debug)]
pub struct OperatorRecording {
    thread: JoinHandle<Summary>,
    path: Option<PathBuf>,
    live: Option<SocketAddr>,
}

impl OperatorRecording {
    /// Opens the live server (if any) and starts the thread that takes `snapshots`; `t0_ns`
    /// is the operator's clock now. The file is created with the first message.
    pub fn start(
        settings: &Settings,
        scenario: &Scenario,
        arch: Architecture,
        t0_ns: i64,
        snapshots: SnapshotReceiver,
    ) -> anyhow::Result<Self> {
        let path = settings
            .file
            .as_deref()
            .map(|f| super::record::free_path(f, false));
        let file = path.as_deref().map(|p| {
            let mut meta =
                super::record::metadata("operator", &scenario.file.name, &settings.config);
            meta.insert("scenario".into(), scenario.file.name.clone());
            meta.insert("architecture".into(), arch.name().to_owned());
            meta.insert("seed".into(), scenario.file.seed.to_string());
            RecordingWriter::new(p, WriterSettings::default(), meta)
        });
        let live = match settings.foxglove {
            Some(addr) => Some(
                Broadcaster::bind(
                    addr,
                    ServerSettings::default(),
                    &format!("yonder operator ({})", scenario.file.name),
                )
                .with_context(|| format!("operator: foxglove = {addr}: cannot listen"))?,
            ),
            None => None,
        };
        let live_addr = live.as_ref().map(Broadcaster::local_addr);
        if let Some(a) = live_addr
            && !a.ip().is_loopback()
        {
            tracing::warn!(
                "the Foxglove view listens on {a}, not loopback (foxglove-public): anyone who \
                 can reach it sees the run"
            );
        }
        let mut site = SiteRecorder::new(Outputs::new(file, live));
        let map = scenario.virtual_map.clone();
        let cell_cm = scenario.file.local.supervisor.cell_cm;
        let thread = std::thread::Builder::new()
            .name("operator-record".into())
            .spawn(move || {
                crate::operator::web::server::lower_priority();
                let mut r = Recorder::new(cell_cm);
                r.count(site.map(t0_ns, &map, false));
                r.run(&mut site, &snapshots);
                r.finish(site)
            })
            .context("operator: starting the recording thread")?;
        if let Some(p) = &path {
            tracing::info!("recording the operator's site to {}", p.display());
        }
        if let Some(a) = live_addr {
            tracing::info!("Foxglove view on ws://{a}");
        }
        Ok(Self {
            thread,
            path,
            live: live_addr,
        })
    }

    /// The file being written, if any.
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Where the live view listens, if it does.
    pub fn live_addr(&self) -> Option<SocketAddr> {
        self.live
    }

    /// Waits for the thread: it ends once the loop's side of its queue is gone and every
    /// queued snapshot is written.
    pub fn finish(self) -> anyhow::Result<Summary> {
        self.thread
            .join()
            .map_err(|_| anyhow::anyhow!("operator: the recording thread panicked"))
    }
}

/// The recording thread's state.
struct Recorder {
    cell_cm: f64,
    written: Written,
    snapshots: u64,
    skipped: u64,
    waiting: u64,
    last_event_id: u64,
    events_lost: u64,
    write_errors: u64,
    last_stop_id: Option<u32>,
    /// (link phase, run phase, driver) last logged.
    phase: Option<(Value, Value, Value)>,
    cells: Vec<(i32, i32)>,
    cells_at_ns: Option<i64>,
    next_stats_ns: i64,
    last_ns: i64,
}

/// One event of a snapshot, for time ordering.
enum Item<'a> {
    Step(&'a teleop::sim::LocalRecord),
    Command(&'a crate::operator::snapshot::CommandEvent),
    StopSent(u32),
    StopAck(u32),
    Feedback(&'a crate::operator::FeedbackRecord),
    Exchange(&'a crate::operator::ClockExchange),
    Log(&'a Event),
}

impl Recorder {
    fn new(cell_cm: f64) -> Self {
        Self {
            cell_cm,
            written: Written::default(),
            snapshots: 0,
            skipped: 0,
            waiting: 0,
            last_event_id: 0,
            events_lost: 0,
            write_errors: 0,
            last_stop_id: None,
            phase: None,
            cells: Vec::new(),
            cells_at_ns: None,
            next_stats_ns: i64::MIN,
            last_ns: 0,
        }
    }

    /// Counts a failed write (the first is logged); true if it succeeded.
    fn count(&mut self, r: Result<(), super::writer::WriteError>) -> bool {
        match r {
            Ok(()) => true,
            Err(e) => {
                if self.write_errors == 0 {
                    tracing::error!(
                        "operator recording: {e} (counted in write_errors; later failures are \
                         not logged)"
                    );
                }
                self.write_errors += 1;
                false
            }
        }
    }

    fn run(&mut self, site: &mut SiteRecorder, rx: &SnapshotReceiver) {
        loop {
            match rx.full.recv_timeout(Duration::from_millis(100)) {
                Ok(s) => {
                    self.snapshot(site, &s);
                    rx.recycle(s);
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            let now = ipc_types::stamp_u64(self.last_ns);
            let r = site.outputs().close_chunk_if_due(now);
            self.count(r);
        }
    }

    fn snapshot(&mut self, site: &mut SiteRecorder, s: &OperatorSnapshot) {
        self.snapshots += 1;
        self.skipped = s.record_counts.skipped;
        self.waiting = s.record.waiting;
        self.last_ns = self.last_ns.max(s.t_ns);
        let r = &s.record;
        let mut items: Vec<(i64, Item<'_>)> = Vec::with_capacity(
            r.steps.len()
                + r.commands.len()
                + r.stop_sends.len()
                + r.stop_acks.len()
                + r.feedback.len()
                + r.exchanges.len()
                + crate::operator::snapshot::RING,
        );
        items.extend(r.steps.iter().map(|x| (x.t_ns, Item::Step(x))));
        items.extend(r.commands.iter().map(|x| (x.issue_ns, Item::Command(x))));
        items.extend(
            r.stop_sends
                .iter()
                .map(|x| (x.sent_ns, Item::StopSent(x.stop_id))),
        );
        items.extend(r.stop_acks.iter().map(|&(id, t)| (t, Item::StopAck(id))));
        items.extend(
            r.feedback
                .iter()
                .map(|x| (x.received_ns, Item::Feedback(x))),
        );
        items.extend(r.exchanges.iter().map(|x| (x.t_ns[3], Item::Exchange(x))));
        let seen = self.last_event_id;
        for e in s.events.iter().filter(|e| e.id > seen) {
            // The ring holds the newest RING: ids it skipped left before this snapshot.
            self.events_lost += e.id - self.last_event_id - 1;
            self.last_event_id = e.id;
            items.push((e.t_ns, Item::Log(e)));
        }
        items.sort_by_key(|(t, _)| *t);
        for (t, item) in items {
            let ok = self.item(site, t, &item);
            if !ok {
                continue;
            }
            let w = &mut self.written;
            match item {
                Item::Step(_) => w.steps += 1,
                Item::Command(_) => w.commands += 1,
                Item::StopSent(_) => w.stops_sent += 1,
                Item::StopAck(_) => w.stops_acknowledged += 1,
                Item::Feedback(_) => w.feedback += 1,
                Item::Exchange(_) => w.clock_exchanges += 1,
                Item::Log(_) => w.events += 1,
            }
        }
        self.state(site, s);
        if s.t_ns >= self.next_stats_ns {
            self.next_stats_ns = s.t_ns.saturating_add(STATS_EVERY_NS);
            let v = self.stats_json(site, false);
            let r = site.stats(s.t_ns, &v);
            self.count(r);
        }
    }

    /// Writes one event; false if a write failed.
    fn item(&mut self, site: &mut SiteRecorder, t: i64, item: &Item<'_>) -> bool {
        let r = match item {
            Item::Step(x) => site.virtual_pose(t, x.virtual_pose),
            Item::Command(c) => site.command(t, c.index, c.epoch, c.twist.v, c.twist.omega),
            Item::StopSent(id) => {
                let event = if self.last_stop_id == Some(*id) {
                    "resent"
                } else {
                    "sent"
                };
                self.last_stop_id = Some(*id);
                site.stop(t, event, *id)
            }
            Item::StopAck(id) => site.stop(t, "acknowledged", *id),
            Item::Feedback(f) => {
                let fields = FeedbackFields {
                    j: f.j,
                    epoch: f.epoch,
                    pose: f.pose,
                    ranges_cm: Some(f.ranges_cm),
                    flags: f.flags,
                };
                site.feedback(t, &fields, f.measured_local_ns)
                    .and_then(|()| site.robot_pose(t, f.pose))
                    .and_then(|()| match f.measured_local_ns {
                        Some(m) => site.delay(t, false, f.j, t - m),
                        None => Ok(()),
                    })
            }
            Item::Exchange(x) => site.clock_exchange(x.t_ns, x.rtt_ns, x.offset_ns),
            Item::Log(e) => site.event(t, &serde_json::to_value(e).unwrap_or(Value::Null)),
        };
        self.count(r)
    }

    /// What the snapshot holds at its moment: the moving virtual robot, the link, the run's
    /// phase, the supervisor's cells.
    fn state(&mut self, site: &mut SiteRecorder, s: &OperatorSnapshot) {
        let t = s.t_ns;
        let r = site.virtual_robot(t, s.virtual_pose);
        self.count(r);
        let l = &s.link;
        let ns = |x: Option<i64>| x.map_or(0.0, |v| v as f64);
        let figures = LinkFigures {
            up: l.up,
            rtt_last_ns: ns(s.delays.iter().last().map(|d| d.rtt_ns)),
            rtt_p50_ns: ns(l.rtt_p50_ns),
            local_to_remote_ns: ns(l.up_ns),
            remote_to_local_ns: ns(l.down_ns),
            clock_offset_ns: ns(l.offset_ns),
            loss_ppm: (l.down_lost * 1_000_000)
                .checked_div(l.down_expected)
                .unwrap_or(0),
        };
        let r = site.link(t, &figures);
        self.count(r);
        let phase = (
            Value::from(s.link_phase.name()),
            Value::from(s.phase.name()),
            serde_json::to_value(s.driver).unwrap_or(Value::Null),
        );
        if self.phase.as_ref() != Some(&phase) {
            let v = json!({"kind": "phase", "t_ns": t, "link_phase": phase.0,
                           "run_phase": phase.1, "driver": phase.2});
            if self.count(site.event(t, &v)) {
                self.written.events += 1;
            }
            self.phase = Some(phase);
        }
        if s.cells_fresh {
            let changed = s.cells.len() != self.cells.len()
                || s.cells
                    .iter()
                    .zip(&self.cells)
                    .any(|(c, &(p, q))| (c.p, c.q) != (p, q));
            let stale = self.cells_at_ns.is_none_or(|a| t - a >= CELLS_REPEAT_NS);
            if changed || stale {
                self.cells.clear();
                self.cells.extend(s.cells.iter().map(|c| (c.p, c.q)));
                self.cells_at_ns = Some(t);
                let r = site.cells(t, &self.cells, self.cell_cm);
                self.count(r);
            }
        }
    }

    fn stats_json(&self, site: &mut SiteRecorder, last: bool) -> Value {
        let w = &self.written;
        let live = site.outputs().live().map(|l| {
            let c = l.counters();
            json!({
                "clients_served": c.clients_served.load(Ordering::Relaxed),
                "refused": c.refused.load(Ordering::Relaxed),
                "frames_dropped": c.frames_dropped.load(Ordering::Relaxed),
                "bad_requests": c.bad_requests.load(Ordering::Relaxed),
            })
        });
        json!({
            "final": last, "snapshots": self.snapshots, "snapshots_skipped": self.skipped,
            "events_lost": self.events_lost, "waiting": self.waiting,
            "written": {"steps": w.steps, "commands": w.commands, "stops_sent": w.stops_sent,
                        "stops_acknowledged": w.stops_acknowledged, "feedback": w.feedback,
                        "clock_exchanges": w.clock_exchanges, "events": w.events},
            "write_errors": self.write_errors, "live": live,
        })
    }

    fn finish(mut self, mut site: SiteRecorder) -> Summary {
        let v = self.stats_json(&mut site, true);
        let r = site.stats(self.last_ns, &v);
        self.count(r);
        if let Some(live) = site.outputs().live() {
            let c = live.counters();
            tracing::info!(
                "Foxglove view: {} client(s) served, {} refused, {} frame(s) dropped for slow \
                 clients, {} bad request(s)",
                c.clients_served.load(Ordering::Relaxed),
                c.refused.load(Ordering::Relaxed),
                c.frames_dropped.load(Ordering::Relaxed),
                c.bad_requests.load(Ordering::Relaxed)
            );
        }
        let files = match site.finish() {
            Ok(f) => f,
            Err(e) => {
                self.count(Err(e));
                Vec::new()
            }
        };
        Summary {
            files,
            written: self.written,
            snapshots_skipped: self.skipped,
            events_lost: self.events_lost,
            write_errors: self.write_errors,
        }
    }
}
