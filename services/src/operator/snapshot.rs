//! The operator's state snapshot: what the local site knows at one moment, as a typed value
//! that leaves the T-loop through bounded queues. Everything in it comes from the real
//! operator core (teleop's [`LocalSite`](teleop::local::LocalSite), its supervisor and
//! estimator, the link receiver and clock sync): a consumer formats it, it never recomputes it.
//!
//! One [`SnapshotFanout`] in the loop builds each snapshot once and hands it to up to two
//! consumers, each through its own [`SnapshotQueue`]:
//! - the browser console (`web/`) wants the newest state: when its queue is full the loop
//!   takes the oldest queued snapshot back and counts it as dropped;
//! - the site recording (`recording::operator`: the MCAP file and the Foxglove view) wants
//!   every event: its snapshots carry [`RecordEvents`], every command, stop, feedback,
//!   clock-sync exchange and local step since the previous recorded snapshot, each list
//!   bounded by [`MAX_RECORD_EVENTS`]. When its queue is full the loop skips it (counted) and
//!   the events wait in the core for the next snapshot, so a slow recorder delays them and
//!   loses none; the events of the log ring ([`Event`]) are numbered, so a recorder sees
//!   any it lost.
//!
//! The T-loop must never wait for a consumer, nor allocate per step: each queue keeps a fixed
//! pool of boxed snapshots whose vectors are reserved at start-up and reused, and the second
//! consumer's copy reuses its buffer's storage ([`OperatorSnapshot::copy_from`]). Nothing here
//! reads a clock, locks or does I/O.

use super::{Driver, OperatorCore};
use crate::link::wire::NoticeReason;
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use teleop::local::LocalStep;
use teleop::operator::OperatorView as _;
use teleop::operator::{OperatorAction, WaypointOperator};
use teleop::sim::ScenarioOperator;
use teleop::supervisor::{Decay, SupervisorParams};
use teleop::{Pose, Twist};

/// Most commands of the backlog a snapshot carries (the newest are kept).
pub const MAX_BACKLOG: usize = 512;
/// Most supervisor cells a snapshot carries; [`OperatorSnapshot::cells_total`] counts all.
pub const MAX_CELLS: usize = 8192;
/// Most waypoints of the planner's path, and most remaining goals, a snapshot carries.
pub const MAX_PLAN: usize = 256;
/// The newest events and delay samples each snapshot repeats, so that a consumer that lost
/// a snapshot still sees them (it keeps the ids it has seen).
pub const RING: usize = 16;
/// Snapshots in flight between the loop and its consumer.
pub const QUEUE_DEPTH: usize = 4;
/// Supervisor cells are re-read at most this often (ns); snapshots in between say so with
/// [`OperatorSnapshot::cells_fresh`] = false and keep the consumer's last set.
pub const CELLS_PERIOD_NS: i64 = 100_000_000;
/// Snapshots in flight between the loop and the site recording: about half a second of
/// snapshots, so that a disk hiccup delays the recording's events instead of skipping.
pub const RECORD_QUEUE_DEPTH: usize = 16;
/// Most events of each kind one recorded snapshot carries; the rest go with the next.
pub const MAX_RECORD_EVENTS: usize = 256;
/// The shortest time between two snapshots (ns), 30 a second; a step and a forced snapshot
/// come at once.
pub const SNAPSHOT_PERIOD_NS: i64 = 33_333_333;

/// What the last local step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepKind {
    /// No step yet.
    #[default]
    None,
    /// u_r(i) was sent.
    Command,
    /// An operator stop was sent (it bypasses the robot's command queue).
    Stop,
    /// The operator has finished; nothing more is sent.
    Done,
}

/// Who decides the commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// The scenario's script or sine.
    #[default]
    Script,
    /// The scenario's waypoint operator.
    Waypoint,
    /// A person at the terminal's keyboard.
    Keyboard,
    /// A person in the browser console: keys, joystick, gamepad (held or stepped command).
    ConsoleManual,
    /// A person in the browser console: a clicked goal, driven by the waypoint operator.
    ConsoleGoal,
    /// The console has control and holds the robot still.
    ConsoleIdle,
}

/// Where the operator's last stop stands: the local site's [`teleop::local::StopState`], with
/// the step it was issued at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case", tag = "state")]
pub enum StopState {
    /// No stop outstanding: the operator drives (or never stopped).
    #[default]
    Driving,
    /// Stop `stop_id` was sent at step `index` (`at_ns`, operator clock) and the robot has
    /// not acknowledged it yet: it is resent every ping period. "STOP sent".
    Sent {
        stop_id: u32,
        index: u32,
        at_ns: i64,
    },
    /// The robot executed stop `stop_id` and holds it until the operator drives again:
    /// "STOPPED, acknowledged".
    Acknowledged {
        stop_id: u32,
        index: u32,
        at_ns: i64,
    },
}

/// The run's phase, for the page's banner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// Issuing commands.
    #[default]
    Running,
    /// The scenario's operator has finished; the person may drive from the console.
    ScenarioDone,
    /// Waiting for the robot's last feedback before the run ends.
    Draining,
    /// The run is over.
    Ended,
}

/// Where the link's handshake stands ([`crate::link::Phase`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinkPhase {
    /// No session yet.
    #[default]
    Connecting,
    /// A session is up.
    Established,
    /// The robot refused this operator's key.
    Refused,
}

impl LinkPhase {
    /// The name used in recordings.
    pub fn name(self) -> &'static str {
        match self {
            LinkPhase::Connecting => "connecting",
            LinkPhase::Established => "established",
            LinkPhase::Refused => "refused",
        }
    }
}

impl Phase {
    /// The name used in recordings.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Running => "running",
            Phase::ScenarioDone => "scenario-done",
            Phase::Draining => "draining",
            Phase::Ended => "ended",
        }
    }
}

/// A command as it was sent: u_r(i) with its index, epoch and issue time, and P_e(i).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandEvent {
    pub index: u32,
    pub epoch: u64,
    pub twist: Twist,
    pub issue_ns: i64,
    pub virtual_pose: Pose,
}

/// What happened since the previous snapshot that reached the site recording, each list in
/// the order it happened; see the module documentation. Empty in the console's snapshots.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordEvents {
    /// Local steps i: P_e(i) and when.
    pub steps: Vec<teleop::sim::LocalRecord>,
    pub commands: Vec<CommandEvent>,
    /// Every datagram that carried a stop (first sends and resends).
    pub stop_sends: Vec<super::StopRecord>,
    /// Stops the robot acknowledged: (stop id, when the acknowledgement arrived).
    pub stop_acks: Vec<(u32, i64)>,
    /// Feedback (j, P_r(j), d_r(j)) as it arrived.
    pub feedback: Vec<super::FeedbackRecord>,
    pub exchanges: Vec<super::ClockExchange>,
    /// Events still waiting in the core after this snapshot (a list was full).
    pub waiting: u64,
}

impl RecordEvents {
    fn with_capacity() -> Self {
        Self {
            steps: Vec::with_capacity(MAX_RECORD_EVENTS),
            commands: Vec::with_capacity(MAX_RECORD_EVENTS),
            stop_sends: Vec::with_capacity(MAX_RECORD_EVENTS),
            stop_acks: Vec::with_capacity(MAX_RECORD_EVENTS),
            feedback: Vec::with_capacity(MAX_RECORD_EVENTS),
            exchanges: Vec::with_capacity(MAX_RECORD_EVENTS),
            waiting: 0,
        }
    }

    fn clear(&mut self) {
        self.steps.clear();
        self.commands.clear();
        self.stop_sends.clear();
        self.stop_acks.clear();
        self.feedback.clear();
        self.exchanges.clear();
        self.waiting = 0;
    }
}

/// What the loop counted for the site recording's queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordCounts {
    /// Snapshots due that the loop skipped because every buffer was queued or held.
    pub skipped: u64,
}

/// The last feedback P_r(j) applied by the local site: where the real robot was.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FeedbackView {
    pub j: u32,
    pub pose: Pose,
    /// When the robot measured it, on this PC's clock (None before clock sync).
    pub measured_ns: Option<i64>,
    pub received_ns: i64,
}

/// One command sent but not yet started by the robot: where the virtual robot was when it
/// was issued (a vertex of the path still ahead of the real robot).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BacklogCommand {
    pub k: u32,
    pub pose: Pose,
    pub twist: Twist,
}

/// One supervisor cell with C = 1 (eq. 4.18) and the largest life-time in its 3×3
/// neighbourhood (eq. 4.17).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CellView {
    pub p: i32,
    pub q: i32,
    /// L in (L_th, 1].
    pub life: f32,
    /// Seconds until L falls to L_th unless the cell is hit again.
    pub remaining_s: f32,
}

/// A notice from the robot, a resync of the virtual robot, or a change of the link.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum EventKind {
    /// The robot told the operator what it did with a command.
    Notice {
        #[serde(serialize_with = "reason_name")]
        reason: NoticeReason,
        index: u32,
        epoch: u64,
        detail: i64,
    },
    /// The virtual robot was re-synchronised to the real one (a new epoch at the robot).
    Resync { epoch: u64, pose: Pose },
    /// The link came up (a datagram after silence) or went down (`link-timeout-ms`).
    Link { up: bool },
    /// The operator sent stop `stop_id` at step `index`.
    StopSent { stop_id: u32, index: u32 },
    /// The robot acknowledged stop `stop_id`: it holds the robot.
    StopAcknowledged { stop_id: u32 },
}

fn reason_name<S: serde::Serializer>(r: &NoticeReason, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&format!("{r:?}"))
}

/// One entry of the log.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Event {
    /// Increasing from 1, so consumers can drop repeats.
    pub id: u64,
    pub t_ns: i64,
    #[serde(flatten)]
    pub kind: EventKind,
}

/// One clock-sync exchange: one-way delays estimated with the offset at that moment.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DelaySample {
    /// Increasing from 1.
    pub id: u64,
    /// When the ping was sent (operator clock).
    pub t_ns: i64,
    pub rtt_ns: i64,
    /// Operator → robot (t2 − t1 on the common clock).
    pub up_ns: Option<i64>,
    /// Robot → operator (t4 − t3 on the common clock).
    pub down_ns: Option<i64>,
}

/// A fixed-capacity ring of the newest `RING` values (no allocation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ring<T: Copy> {
    items: [Option<T>; RING],
    next: usize,
}

impl<T: Copy> Default for Ring<T> {
    fn default() -> Self {
        Self {
            items: [None; RING],
            next: 0,
        }
    }
}

impl<T: Copy> Ring<T> {
    pub fn push(&mut self, v: T) {
        self.items[self.next] = Some(v);
        self.next = (self.next + 1) % RING;
    }

    /// Oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &T> + '_ {
        (0..RING).filter_map(move |k| self.items[(self.next + k) % RING].as_ref())
    }
}

impl<T: Copy + serde::Serialize> serde::Serialize for Ring<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.iter())
    }
}

/// Link figures the operator core keeps beside the status line: one-way delays from each
/// clock-sync exchange and loss from the gateway's sequence numbers. Fed by
/// [`OperatorCore::on_datagram`]; reads no clock.
#[derive(Debug, Clone, Copy, Default)]
pub struct LinkFigures {
    first_seq: Option<u64>,
    highest_seq: u64,
    accepted: u64,
    next_id: u64,
    /// The newest exchanges.
    pub delays: Ring<DelaySample>,
}

impl LinkFigures {
    /// An authenticated datagram from the gateway with sequence number `seq`.
    pub fn on_accepted(&mut self, seq: u64) {
        if self.first_seq.is_none_or(|f| seq < f) {
            self.first_seq = Some(seq);
        }
        self.highest_seq = self.highest_seq.max(seq);
        self.accepted += 1;
    }

    /// The sequence was restarted (a new session of the gateway).
    pub fn on_new_session(&mut self, seq: u64) {
        self.first_seq = Some(seq);
        self.highest_seq = seq;
        self.accepted = 0;
    }

    /// A pong's four stamps, with the clock offset (robot − operator) estimated after it.
    pub fn on_exchange(&mut self, t: [i64; 4], offset_ns: Option<i64>) {
        let [t1, t2, t3, t4] = t;
        self.next_id += 1;
        self.delays.push(DelaySample {
            id: self.next_id,
            t_ns: t1,
            rtt_ns: (t4 - t1) - (t3 - t2),
            up_ns: offset_ns.map(|o| t2 - (t1 + o)),
            down_ns: offset_ns.map(|o| t4 - (t3 - o)),
        });
    }

    /// Datagrams of this session the gateway numbered but that never arrived, and those
    /// numbered in all: (lost, expected). Reordered ones count once they arrive.
    pub fn downlink_loss(&self) -> (u64, u64) {
        match self.first_seq {
            Some(f) => {
                let expected = self.highest_seq - f + 1;
                (expected.saturating_sub(self.accepted), expected)
            }
            None => (0, 0),
        }
    }
}

/// The link panel.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct LinkView {
    pub up: bool,
    /// Best round trip of the clock sync's window.
    pub rtt_ns: Option<i64>,
    /// Median round trip of every exchange so far.
    pub rtt_p50_ns: Option<i64>,
    /// Robot clock − operator clock.
    pub offset_ns: Option<i64>,
    /// The newest exchange's one-way delays.
    pub up_ns: Option<i64>,
    pub down_ns: Option<i64>,
    /// Robot → operator datagrams lost (sequence gaps) and expected, this session.
    pub down_lost: u64,
    pub down_expected: u64,
    /// Of the pings sent in the last minute: those with no pong after `link-timeout-ms`, and
    /// all of them.
    pub pings_unanswered: u64,
    pub pings_sent: u64,
    /// Datagrams from the gateway's address that failed a check.
    pub rx_dropped: u64,
    /// Round trip the robot's gateway measured, and the robot's control-loop overruns.
    pub robot_rtt_us: Option<u32>,
    pub robot_overruns: u32,
}

/// The planner's view: goals still ahead and the current plan.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct PlanView {
    /// The goal being driven to, then the rest in order (at most [`MAX_PLAN`]).
    pub goals: Vec<(f64, f64)>,
    /// The current plan's polyline (cm), start and goal included; empty without a plan.
    pub waypoints: Vec<(f64, f64)>,
    pub goals_reached: u32,
    pub plans_failed: u32,
}

/// One snapshot of the operator. See the module documentation.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct OperatorSnapshot {
    /// Increasing from 1 (gaps: snapshots dropped on the way).
    pub seq: u64,
    /// Operator clock (monotonic ns) when it was taken.
    pub t_ns: i64,
    pub phase: Phase,
    pub driver: DriverKind,
    /// Index of the last local step i, when it ran, and what it did.
    pub step: Option<u32>,
    pub step_ns: i64,
    pub step_kind: StepKind,
    /// P_e(i): where the virtual robot was placed at the last step.
    pub estimate: Pose,
    /// u_r(i), the command the virtual robot is driving.
    pub command: Twist,
    /// The virtual robot now: P_e(i) driven with u_r(i) for the time since the step.
    pub virtual_pose: Pose,
    /// The last real feedback P_r(j).
    pub feedback: Option<FeedbackView>,
    pub epoch: u64,
    pub resyncs: u64,
    /// ‖P_e(j) − P_r(j)‖ of the last feedback: the path error as the operator can know it.
    pub path_error_cm: Option<f64>,
    /// Commands issued after the last feedback: still ahead of the real robot.
    pub backlog: Vec<BacklogCommand>,
    /// Commands in the backlog (may exceed `backlog.len()`).
    pub backlog_len: u32,
    /// Whether `cells` was re-read for this snapshot (otherwise keep the previous set).
    pub cells_fresh: bool,
    pub cells: Vec<CellView>,
    /// Cells with C = 1 (may exceed `cells.len()`).
    pub cells_total: u32,
    pub plan: PlanView,
    pub link: LinkView,
    pub stop: StopState,
    pub events: Ring<Event>,
    pub delays: Ring<DelaySample>,
    /// Snapshots the loop dropped because its consumer was behind (cumulative).
    pub dropped: u64,
    /// Console inputs the loop dropped because its input queue was full (cumulative).
    pub inputs_dropped: u64,
    /// Console inputs applied (cumulative).
    pub inputs_applied: u64,
    /// Where the link's handshake stands.
    pub link_phase: LinkPhase,
    /// Events for the site recording (empty in the console's snapshots).
    #[serde(skip)]
    pub record: RecordEvents,
    /// The site recording's queue, as the loop counted it when it took this snapshot.
    #[serde(skip)]
    pub record_counts: RecordCounts,
}

impl OperatorSnapshot {
    /// A snapshot with every vector reserved to its bound.
    pub fn with_capacity() -> Self {
        Self {
            seq: 0,
            t_ns: 0,
            phase: Phase::Running,
            driver: DriverKind::Script,
            step: None,
            step_ns: 0,
            step_kind: StepKind::None,
            estimate: Pose::default(),
            command: Twist::ZERO,
            virtual_pose: Pose::default(),
            feedback: None,
            epoch: 0,
            resyncs: 0,
            path_error_cm: None,
            backlog: Vec::with_capacity(MAX_BACKLOG),
            backlog_len: 0,
            cells_fresh: false,
            cells: Vec::with_capacity(MAX_CELLS),
            cells_total: 0,
            plan: PlanView {
                goals: Vec::with_capacity(MAX_PLAN),
                waypoints: Vec::with_capacity(MAX_PLAN),
                goals_reached: 0,
                plans_failed: 0,
            },
            link: LinkView::default(),
            stop: StopState::Driving,
            events: Ring::default(),
            delays: Ring::default(),
            dropped: 0,
            inputs_dropped: 0,
            inputs_applied: 0,
            link_phase: LinkPhase::Connecting,
            record: RecordEvents::with_capacity(),
            record_counts: RecordCounts::default(),
        }
    }

    /// Makes `self` a copy of `o` without the recording's events, reusing `self`'s storage:
    /// no allocation while `o`'s vectors are within the bounds every snapshot reserves.
    pub fn copy_from(&mut self, o: &OperatorSnapshot) {
        // Every field named, so that a new one cannot be forgotten here.
        let OperatorSnapshot {
            seq,
            t_ns,
            phase,
            driver,
            step,
            step_ns,
            step_kind,
            estimate,
            command,
            virtual_pose,
            feedback,
            epoch,
            resyncs,
            path_error_cm,
            backlog,
            backlog_len,
            cells_fresh,
            cells,
            cells_total,
            plan,
            link,
            stop,
            events,
            delays,
            dropped,
            inputs_dropped,
            inputs_applied,
            link_phase,
            record: _,
            record_counts,
        } = o;
        self.seq = *seq;
        self.t_ns = *t_ns;
        self.phase = *phase;
        self.driver = *driver;
        self.step = *step;
        self.step_ns = *step_ns;
        self.step_kind = *step_kind;
        self.estimate = *estimate;
        self.command = *command;
        self.virtual_pose = *virtual_pose;
        self.feedback = *feedback;
        self.epoch = *epoch;
        self.resyncs = *resyncs;
        self.path_error_cm = *path_error_cm;
        self.backlog.clear();
        self.backlog.extend_from_slice(backlog);
        self.backlog_len = *backlog_len;
        self.cells_fresh = *cells_fresh;
        self.cells.clear();
        self.cells.extend_from_slice(cells);
        self.cells_total = *cells_total;
        self.plan.goals.clear();
        self.plan.goals.extend_from_slice(&plan.goals);
        self.plan.waypoints.clear();
        self.plan.waypoints.extend_from_slice(&plan.waypoints);
        self.plan.goals_reached = plan.goals_reached;
        self.plan.plans_failed = plan.plans_failed;
        self.link = *link;
        self.stop = *stop;
        self.events = *events;
        self.delays = *delays;
        self.dropped = *dropped;
        self.inputs_dropped = *inputs_dropped;
        self.inputs_applied = *inputs_applied;
        self.link_phase = *link_phase;
        self.record.clear();
        self.record_counts = *record_counts;
    }
}

/// The loop's side of the snapshot queue.
#[derive(Debug)]
pub struct SnapshotQueue {
    full_tx: Sender<Box<OperatorSnapshot>>,
    /// The producer may take back the oldest queued snapshot (the queue is MPMC).
    full_rx: Receiver<Box<OperatorSnapshot>>,
    free_rx: Receiver<Box<OperatorSnapshot>>,
    dropped: u64,
}

/// The consumer's side: receive a snapshot, then give the buffer back.
#[derive(Debug, Clone)]
pub struct SnapshotReceiver {
    pub full: Receiver<Box<OperatorSnapshot>>,
    free: Sender<Box<OperatorSnapshot>>,
}

impl SnapshotReceiver {
    /// Returns a buffer to the pool (never blocks; a surplus buffer is freed).
    pub fn recycle(&self, s: Box<OperatorSnapshot>) {
        let _ = self.free.try_send(s);
    }
}

impl SnapshotQueue {
    /// A queue of [`QUEUE_DEPTH`] snapshots, allocated now.
    pub fn new() -> (Self, SnapshotReceiver) {
        Self::with_depth(QUEUE_DEPTH)
    }

    /// A queue of `depth` snapshots (and one more buffer for the consumer), allocated now.
    pub fn with_depth(depth: usize) -> (Self, SnapshotReceiver) {
        assert!(depth > 0, "a snapshot queue holds at least one snapshot");
        let (full_tx, full_rx) = bounded(depth);
        let (free_tx, free_rx) = bounded(depth + 1);
        for _ in 0..depth + 1 {
            let _ = free_tx.try_send(Box::new(OperatorSnapshot::with_capacity()));
        }
        (
            Self {
                full_tx,
                full_rx: full_rx.clone(),
                free_rx,
                dropped: 0,
            },
            SnapshotReceiver {
                full: full_rx,
                free: free_tx,
            },
        )
    }

    /// Snapshots dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// A buffer to fill: a free one, or else the oldest queued one (counted as dropped).
    /// `None` only while the consumer holds every buffer.
    pub fn take(&mut self) -> Option<Box<OperatorSnapshot>> {
        if let Ok(b) = self.free_rx.try_recv() {
            return Some(b);
        }
        self.dropped += 1;
        self.full_rx.try_recv().ok()
    }

    /// A free buffer, never a queued one: `None` when every buffer is queued or held by the
    /// consumer (the caller skips this snapshot).
    pub fn take_free(&mut self) -> Option<Box<OperatorSnapshot>> {
        // With the queue full, a free buffer would push out the oldest queued snapshot.
        if self.full_tx.is_full() {
            return None;
        }
        self.free_rx.try_recv().ok()
    }

    /// Queues a filled snapshot; never blocks (a full queue loses its oldest).
    pub fn push(&mut self, s: Box<OperatorSnapshot>) {
        match self.full_tx.try_send(s) {
            Ok(()) => {}
            Err(TrySendError::Full(s)) => {
                self.dropped += 1;
                let _ = self.full_rx.try_recv();
                let _ = self.full_tx.try_send(s);
            }
            Err(TrySendError::Disconnected(_)) => self.dropped += 1,
        }
    }
}

/// Builds snapshots from the operator core in the T-loop. Holds what a snapshot needs that
/// the core does not keep: the last step's command, the log and the cell timer.
#[derive(Debug)]
pub struct SnapshotBuilder {
    seq: u64,
    step: Option<LocalStep>,
    step_ns: i64,
    period_s: f64,
    stop: StopState,
    events: Ring<Event>,
    next_event: u64,
    notices_seen: usize,
    link_up: bool,
    next_cells_ns: i64,
    cells_version: Option<u64>,
    cells_total: u32,
    link_timeout_ns: i64,
    /// How far into the core's records the site recording has been given events.
    cursors: Cursors,
}

/// Positions in the core's append-only records.
#[derive(Debug, Clone, Copy, Default)]
struct Cursors {
    steps: usize,
    commands: usize,
    stop_sends: usize,
    stop_acks: usize,
    feedback: usize,
    exchanges: usize,
}

/// Copies `src[*at..]` into `dst` up to its reserved capacity, advancing `at`; returns how
/// many are left.
fn take_events<T: Copy, U>(
    src: &[T],
    at: &mut usize,
    dst: &mut Vec<U>,
    f: impl Fn(usize, &T) -> U,
) -> u64 {
    let start = (*at).min(src.len());
    let room = MAX_RECORD_EVENTS.saturating_sub(dst.len());
    let end = src.len().min(start + room);
    dst.extend(
        src[start..end]
            .iter()
            .enumerate()
            .map(|(k, x)| f(start + k, x)),
    );
    *at = end;
    (src.len() - end) as u64
}

impl SnapshotBuilder {
    pub fn new(period_s: f64, link_timeout_ns: i64) -> Self {
        Self {
            seq: 0,
            step: None,
            step_ns: 0,
            period_s,
            stop: StopState::Driving,
            events: Ring::default(),
            next_event: 0,
            notices_seen: 0,
            link_up: false,
            next_cells_ns: i64::MIN,
            cells_version: None,
            cells_total: 0,
            link_timeout_ns,
            cursors: Cursors::default(),
        }
    }

    /// Whether the core holds events not yet given to the site recording.
    pub fn record_behind(&self, core: &OperatorCore) -> bool {
        let c = &self.cursors;
        c.steps < core.local_steps.len()
            || c.commands < core.commands.len()
            || c.stop_sends < core.stop_sends.len()
            || c.stop_acks < core.stop_acks.len()
            || c.feedback < core.feedback.len()
            || c.exchanges < core.exchanges.len()
    }

    /// Moves every event the core holds since the last call into `r` (at most
    /// [`MAX_RECORD_EVENTS`] of each kind; the rest stay for the next call).
    pub fn fill_record(&mut self, r: &mut RecordEvents, core: &OperatorCore) {
        r.clear();
        let c = &mut self.cursors;
        let mut waiting = 0;
        waiting += take_events(&core.local_steps, &mut c.steps, &mut r.steps, |_, x| *x);
        waiting += take_events(&core.commands, &mut c.commands, &mut r.commands, |k, x| {
            CommandEvent {
                index: x.k,
                epoch: core.command_epochs.get(k).copied().unwrap_or(0),
                twist: x.twist,
                issue_ns: x.issue_ns,
                virtual_pose: x.virtual_pose,
            }
        });
        waiting += take_events(
            &core.stop_sends,
            &mut c.stop_sends,
            &mut r.stop_sends,
            |_, x| *x,
        );
        waiting += take_events(
            &core.stop_acks,
            &mut c.stop_acks,
            &mut r.stop_acks,
            |_, x| *x,
        );
        waiting += take_events(&core.feedback, &mut c.feedback, &mut r.feedback, |_, x| *x);
        waiting += take_events(
            &core.exchanges,
            &mut c.exchanges,
            &mut r.exchanges,
            |_, x| *x,
        );
        r.waiting = waiting;
    }

    fn event(&mut self, t_ns: i64, kind: EventKind) {
        self.next_event += 1;
        self.events.push(Event {
            id: self.next_event,
            t_ns,
            kind,
        });
    }

    /// The local step that ran at `now_ns`.
    pub fn on_step(&mut self, step: &LocalStep, now_ns: i64) {
        self.step = Some(*step);
        self.step_ns = now_ns;
        if step.resynced {
            self.event(
                now_ns,
                EventKind::Resync {
                    epoch: step.epoch,
                    pose: step.virtual_pose,
                },
            );
        }
    }

    /// Follows the local site's stop: the first send of a stop and its acknowledgement are
    /// logged once each.
    fn follow_stop(&mut self, core: &OperatorCore, now_ns: i64) {
        use teleop::local::StopState as Local;
        self.stop = match (core.local.stop_state(), self.stop) {
            (Local::Driving, _) => StopState::Driving,
            (Local::Pending { stop_id, since_ns }, old) => match old {
                StopState::Sent { stop_id: s, .. } if s == stop_id => old,
                _ => {
                    let index = core.local.next_index();
                    self.event(now_ns, EventKind::StopSent { stop_id, index });
                    StopState::Sent {
                        stop_id,
                        index,
                        at_ns: since_ns,
                    }
                }
            },
            (Local::Acknowledged { stop_id }, old) => match old {
                StopState::Acknowledged { stop_id: s, .. } if s == stop_id => old,
                _ => {
                    self.event(now_ns, EventKind::StopAcknowledged { stop_id });
                    let (index, at_ns) = match old {
                        StopState::Sent { index, at_ns, .. } => (index, at_ns),
                        _ => (core.local.next_index(), now_ns),
                    };
                    StopState::Acknowledged {
                        stop_id,
                        index,
                        at_ns,
                    }
                }
            },
        };
    }

    /// Fills `s` from the core at `now_ns`. Allocates nothing while the bounds hold.
    pub fn fill(
        &mut self,
        s: &mut OperatorSnapshot,
        core: &OperatorCore,
        now_ns: i64,
        phase: Phase,
    ) {
        self.seq += 1;
        for (t, n) in &core.notices[self.notices_seen.min(core.notices.len())..] {
            self.next_event += 1;
            self.events.push(Event {
                id: self.next_event,
                t_ns: *t,
                kind: EventKind::Notice {
                    reason: n.reason,
                    index: n.index,
                    epoch: n.epoch,
                    detail: n.detail,
                },
            });
        }
        self.notices_seen = core.notices.len();
        let up = core.link_up(now_ns);
        if up != self.link_up {
            self.link_up = up;
            self.event(now_ns, EventKind::Link { up });
        }

        s.seq = self.seq;
        s.t_ns = now_ns;
        s.phase = phase;
        s.driver = driver_kind(&core.driver);
        match &self.step {
            Some(st) => {
                s.step = Some(st.i);
                s.step_ns = self.step_ns;
                s.estimate = st.virtual_pose;
                let (kind, twist) = match st.action {
                    OperatorAction::Drive(t) => (StepKind::Command, t),
                    OperatorAction::Stop => (StepKind::Stop, Twist::ZERO),
                    OperatorAction::Done => (StepKind::Done, Twist::ZERO),
                };
                s.step_kind = kind;
                s.command = twist;
                let tau = ((now_ns - self.step_ns) as f64 * 1e-9).clamp(0.0, self.period_s);
                s.virtual_pose = st.virtual_pose.advance(twist, tau);
            }
            None => {
                let p = core.local.estimator().posture(0).unwrap_or_default();
                s.step = None;
                s.step_ns = 0;
                s.estimate = p;
                s.step_kind = StepKind::None;
                s.command = Twist::ZERO;
                s.virtual_pose = p;
            }
        }
        s.feedback = core.feedback.last().map(|f| FeedbackView {
            j: f.j,
            pose: f.pose,
            measured_ns: f.measured_local_ns,
            received_ns: f.received_ns,
        });
        s.epoch = core.local.epoch();
        s.resyncs = core.status.resyncs;
        s.path_error_cm = core.status.path_error_cm;

        // The backlog: commands after the last feedback, newest MAX_BACKLOG of them.
        s.backlog.clear();
        let after = core.status.last_feedback;
        let first = match after {
            Some(j) => core.commands.partition_point(|c| c.k <= j),
            None => 0,
        };
        let pending = &core.commands[first..];
        s.backlog_len = pending.len() as u32;
        for c in &pending[pending.len().saturating_sub(MAX_BACKLOG)..] {
            s.backlog.push(BacklogCommand {
                k: c.k,
                pose: c.virtual_pose,
                twist: c.twist,
            });
        }

        // Supervisor cells, at most every CELLS_PERIOD_NS or when the set changed.
        s.cells_fresh = false;
        if let Some(sup) = core.local.supervisor() {
            let version = core.local.view(now_ns).reported_cells_version();
            if now_ns >= self.next_cells_ns || self.cells_version != Some(version) {
                self.next_cells_ns = now_ns + CELLS_PERIOD_NS;
                self.cells_version = Some(version);
                s.cells_fresh = true;
                s.cells.clear();
                let params = *sup.params();
                let mut total = 0u32;
                sup.for_each_occupied(now_ns, |p, q| {
                    total += 1;
                    if s.cells.len() >= MAX_CELLS {
                        return;
                    }
                    let mut life = 0.0f64;
                    for a in -1..=1 {
                        for b in -1..=1 {
                            life = life.max(sup.life(
                                p.saturating_add(a),
                                q.saturating_add(b),
                                now_ns,
                            ));
                        }
                    }
                    s.cells.push(CellView {
                        p,
                        q,
                        life: life as f32,
                        remaining_s: remaining_life_s(life, &params) as f32,
                    });
                });
                self.cells_total = total;
            }
        } else {
            s.cells.clear();
        }
        // A recycled buffer holds an older snapshot's count: always the newest.
        s.cells_total = self.cells_total;

        s.plan.goals.clear();
        s.plan.waypoints.clear();
        match waypoint_operator(&core.driver) {
            Some(w) => {
                s.plan.goals.extend(w.remaining_goals().take(MAX_PLAN));
                s.plan
                    .waypoints
                    .extend(w.plan_waypoints().iter().take(MAX_PLAN).copied());
                s.plan.goals_reached = w.goals_reached();
                s.plan.plans_failed = w.stats().plans_failed;
            }
            None => {
                s.plan.goals_reached = 0;
                s.plan.plans_failed = 0;
            }
        }

        let f = &core.figures;
        let newest = f.delays.iter().last().copied();
        let (down_lost, down_expected) = f.downlink_loss();
        let (unanswered, sent) = core.pings_unanswered(now_ns, self.link_timeout_ns);
        s.link = LinkView {
            up,
            rtt_ns: core.clock().rtt_ns(),
            rtt_p50_ns: (!core.clock_rtt.is_empty())
                .then(|| i64::try_from(core.clock_rtt.value_at_quantile(0.5)).unwrap_or(i64::MAX)),
            offset_ns: core.clock().offset_ns(),
            up_ns: newest.and_then(|d| d.up_ns),
            down_ns: newest.and_then(|d| d.down_ns),
            down_lost,
            down_expected,
            pings_unanswered: unanswered,
            pings_sent: sent,
            rx_dropped: core.link().counters().dropped_total(),
            robot_rtt_us: core.status.robot_rtt_us,
            robot_overruns: core.status.loop_overruns,
        };
        self.follow_stop(core, now_ns);
        s.stop = self.stop;
        s.events = self.events;
        s.delays = f.delays;
        s.link_phase = match core.link().phase() {
            crate::link::Phase::Connecting => LinkPhase::Connecting,
            crate::link::Phase::Established => LinkPhase::Established,
            crate::link::Phase::Refused => LinkPhase::Refused,
        };
        s.record.clear();
    }
}

/// What the console adds to its snapshots: its inputs, applied and dropped (cumulative).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ConsoleCounts {
    pub inputs_applied: u64,
    pub inputs_dropped: u64,
}

/// The loop's one snapshot source: builds each snapshot once and queues it for the console
/// and the site recording, whichever run. See the module documentation.
#[derive(Debug)]
pub struct SnapshotFanout {
    builder: SnapshotBuilder,
    console: Option<SnapshotQueue>,
    record: Option<SnapshotQueue>,
    record_counts: RecordCounts,
    next_ns: i64,
}

impl SnapshotFanout {
    /// No consumer yet; `period_s` is T, `link_timeout_ns` the operator's link timeout.
    pub fn new(period_s: f64, link_timeout_ns: i64) -> Self {
        Self {
            builder: SnapshotBuilder::new(period_s, link_timeout_ns),
            console: None,
            record: None,
            record_counts: RecordCounts::default(),
            next_ns: i64::MIN,
        }
    }

    /// The console's end: the newest snapshots, the oldest dropped when it is behind.
    pub fn console(&mut self) -> SnapshotReceiver {
        let (q, rx) = SnapshotQueue::new();
        self.console = Some(q);
        rx
    }

    /// The site recording's end: snapshots with [`RecordEvents`], skipped when it is behind.
    pub fn recorder(&mut self) -> SnapshotReceiver {
        let (q, rx) = SnapshotQueue::with_depth(RECORD_QUEUE_DEPTH);
        self.record = Some(q);
        rx
    }

    /// Whether any consumer is attached.
    pub fn active(&self) -> bool {
        self.console.is_some() || self.record.is_some()
    }

    /// The local step that ran at `now_ns`.
    pub fn on_step(&mut self, step: &LocalStep, now_ns: i64) {
        self.builder.on_step(step, now_ns);
        // A consumer sees a step at once, not up to a snapshot period later.
        self.next_ns = i64::MIN;
    }

    /// Whether the site recording runs and has not yet been given every event of `core`.
    pub fn record_behind(&self, core: &OperatorCore) -> bool {
        self.record.is_some() && self.builder.record_behind(core)
    }

    /// What the site recording's queue counted.
    pub fn record_counts(&self) -> RecordCounts {
        self.record_counts
    }

    /// Queues a snapshot when one is due (or `force`). Never blocks; allocates nothing while
    /// the bounds hold.
    pub fn publish(
        &mut self,
        core: &OperatorCore,
        now_ns: i64,
        phase: Phase,
        force: bool,
        console: ConsoleCounts,
    ) {
        if !self.active() || (!force && now_ns < self.next_ns) {
            return;
        }
        self.next_ns = now_ns.saturating_add(SNAPSHOT_PERIOD_NS);
        let rec = match self.record.as_mut() {
            Some(q) => {
                let b = q.take_free();
                if b.is_none() {
                    self.record_counts.skipped += 1;
                }
                b
            }
            None => None,
        };
        let con = self.console.as_mut().and_then(SnapshotQueue::take);
        let console_dropped = self.console.as_ref().map_or(0, SnapshotQueue::dropped);
        let fill = |b: &mut SnapshotBuilder, s: &mut OperatorSnapshot| {
            b.fill(s, core, now_ns, phase);
            s.dropped = console_dropped;
            s.inputs_applied = console.inputs_applied;
            s.inputs_dropped = console.inputs_dropped;
        };
        match (rec, con) {
            (Some(mut r), con) => {
                fill(&mut self.builder, &mut r);
                self.builder.fill_record(&mut r.record, core);
                r.record_counts = self.record_counts;
                if let (Some(mut c), Some(q)) = (con, self.console.as_mut()) {
                    c.copy_from(&r);
                    q.push(c);
                }
                if let Some(q) = self.record.as_mut() {
                    q.push(r);
                }
            }
            (None, Some(mut c)) => {
                fill(&mut self.builder, &mut c);
                if let Some(q) = self.console.as_mut() {
                    q.push(c);
                }
            }
            (None, None) => {}
        }
    }
}

/// Seconds until a life L decays to L_th (eq. 4.17 in either reading ).
fn remaining_life_s(life: f64, p: &SupervisorParams) -> f64 {
    if life <= p.l_th {
        return 0.0;
    }
    match p.decay {
        // L = exp(−λt): L_th is reached ln(L/L_th)/λ later.
        Decay::Exponential => (life / p.l_th).ln() / p.lambda_per_s,
        // L = 1 − t/T_L with T_L = t_life/(1 − L_th).
        Decay::Linear => (life - p.l_th) * p.t_life_s() / (1.0 - p.l_th),
    }
}

fn waypoint_operator(d: &Driver) -> Option<&WaypointOperator> {
    match d {
        Driver::Scenario(ScenarioOperator::Waypoint(w)) => Some(w),
        Driver::Console(c) => c.waypoint().or_else(|| waypoint_operator(c.base())),
        _ => None,
    }
}

fn driver_kind(d: &Driver) -> DriverKind {
    match d {
        Driver::Scenario(ScenarioOperator::Waypoint(_)) => DriverKind::Waypoint,
        Driver::Scenario(_) => DriverKind::Script,
        Driver::Keyboard(_) => DriverKind::Keyboard,
        // Tests' and tools' operators drive as a script would.
        Driver::Other(_) => DriverKind::Script,
        Driver::Console(c) => c.kind().unwrap_or_else(|| driver_kind(c.base())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queue_never_blocks_and_drops_the_oldest_when_the_consumer_is_behind() {
        let (mut q, rx) = SnapshotQueue::new();
        for seq in 1..=10u64 {
            let mut s = q.take().expect("a buffer");
            s.seq = seq;
            q.push(s);
        }
        // QUEUE_DEPTH are queued, the newest ones, in order.
        let got: Vec<u64> = rx.full.try_iter().map(|s| s.seq).collect();
        assert_eq!(got, (10 - QUEUE_DEPTH as u64 + 1..=10).collect::<Vec<_>>());
        assert_eq!(q.dropped(), 10 - QUEUE_DEPTH as u64);
    }

    #[test]
    fn recycled_buffers_keep_their_capacity() {
        let (mut q, rx) = SnapshotQueue::new();
        let mut s = q.take().unwrap();
        let ptr = s.cells.as_ptr();
        s.cells.push(CellView {
            p: 1,
            q: 2,
            life: 1.0,
            remaining_s: 3.0,
        });
        q.push(s);
        let s = rx.full.try_recv().unwrap();
        rx.recycle(s);
        // Take every buffer: the recycled one comes back with its reserved storage.
        let mut seen = false;
        while let Some(b) = q.take() {
            seen |= b.cells.as_ptr() == ptr && b.cells.capacity() >= MAX_CELLS;
            if q.free_rx.is_empty() {
                break;
            }
        }
        assert!(seen);
    }

    #[test]
    fn ring_keeps_the_newest_in_order() {
        let mut r = Ring::default();
        for k in 0..(RING as u64 + 5) {
            r.push(k);
        }
        let v: Vec<u64> = r.iter().copied().collect();
        assert_eq!(v, (5..RING as u64 + 5).collect::<Vec<_>>());
    }

    #[test]
    fn downlink_loss_counts_sequence_gaps() {
        let mut f = LinkFigures::default();
        for seq in [1, 2, 4, 5, 9] {
            f.on_accepted(seq);
        }
        assert_eq!(f.downlink_loss(), (4, 9));
        f.on_new_session(100);
        f.on_accepted(100);
        f.on_accepted(101);
        assert_eq!(f.downlink_loss(), (0, 2));
    }

    #[test]
    fn one_way_delays_use_the_offset() {
        let mut f = LinkFigures::default();
        // Robot clock 1 s ahead; 30 ms up, 10 ms down, 1 ms held.
        let (t1, o) = (1_000_000_000i64, 1_000_000_000i64);
        let t2 = t1 + o + 30_000_000;
        let t3 = t2 + 1_000_000;
        let t4 = t3 - o + 10_000_000;
        f.on_exchange([t1, t2, t3, t4], Some(o));
        let d = *f.delays.iter().last().unwrap();
        assert_eq!(d.up_ns, Some(30_000_000));
        assert_eq!(d.down_ns, Some(10_000_000));
        assert_eq!(d.rtt_ns, 40_000_000);
    }

    #[test]
    fn remaining_life_is_t_life_at_a_fresh_hit_and_zero_at_the_threshold() {
        let mut p = SupervisorParams::default();
        for decay in [Decay::Exponential, Decay::Linear] {
            p.decay = decay;
            assert!(
                (remaining_life_s(1.0, &p) - p.t_life_s()).abs() < 1e-9,
                "{decay:?}"
            );
            assert_eq!(remaining_life_s(p.l_th, &p), 0.0, "{decay:?}");
        }
        // Half-way in time on the exponential curve.
        p.decay = Decay::Exponential;
        let l = (-p.lambda_per_s * 1.5f64).exp();
        assert!((remaining_life_s(l, &p) - 1.5).abs() < 1e-6);
    }
}
