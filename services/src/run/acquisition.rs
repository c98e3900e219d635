//! `acquisition`: the robot PC's serial devices on the bus (spec §12, `docs/serial-protocols.md`,
//! `docs/real-robot.md`). Pose frames from the vision PC become `vision/pose`, dated at their
//! capture (the frame's own latency field and its time on the wire subtracted from its arrival);
//! telemetry from the robot becomes `robot/ranges`; `robot/wheel_cmd` goes to the robot as LM629
//! velocity setpoints, a Stop when the command says STOP, a KeepAlive when nothing new arrived
//! for `keepalive-ms`, and a Stop when the last moving command is older than
//! `command-timeout-ms` (a silent controller stops the robot through acquisition as fast as the
//! firmware watchdog would).
//!
//! Threads: one per port (a blocking reader, [`run_vision_port`] and [`run_robot_port`]) and the
//! bus thread, which owns every iceoryx2 port (they are `!Send`). They talk through bounded
//! crossbeam channels of `Copy` events, so no frame allocates. A device that vanishes (USB
//! adapter pulled, pty closed) is reopened by its [`ReconnectingPort`] while everything else
//! keeps running. No byte stream can panic the service: every malformed frame is a counted
//! [`FrameError`](crate::serial::frame::FrameError).
//!
//! Health counters (`health/acquisition`, `yonder stats`): [`COUNTERS`], both ports summed;
//! `warnings` counts lost devices and robot status alarms, `errors` failed writes, publishes
//! and unsendable commands. The per-port, per-reason breakdown is logged once per health period
//! in which something went wrong, and at shutdown.

use super::common::{Service, finish};
use crate::clock::monotonic_ns;
use crate::health::LoopStats;
use crate::serial::frame::WireMessage;
use crate::serial::frame::{Decoded, FrameDecoder, FrameStats, MAX_ENCODED_LEN};
use crate::serial::port::PortStats as SerialPortStats;
use crate::serial::port::{PortError, READ_CHUNK, ReadOutcome, ReconnectingPort};
use crate::serial::robot_link::{
    HostToRobot, RobotStatus, RobotTelemetry, RobotToHost, WheelSetpoint,
};
use crate::serial::vision::VisionPose;
use anyhow::Context;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError, TrySendError};
use ipc_types::*;
use rt_config::serial::{Lm629Scale, POSE_FRAME_LEN, PortParams, TELEMETRY_FRAME_LEN};
use rt_config::{AcquisitionSection, ServiceKind};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use teleop::WheelSpeeds;

/// What `health/acquisition`'s four counters mean (both ports summed).
pub const COUNTERS: [&str; 4] = ["bad_frames", "timeouts", "reconnects", "bytes_read"];
/// Events the port threads may queue for the bus thread: about 2.5 s of both links' traffic
/// (30 poses, 20 telemetry frames and up to 40 status reports per second). When full, a port
/// thread drops the event and counts it.
pub const EVENT_QUEUE: usize = 256;
/// Commands queued for the robot thread; it sends only the newest (setpoints are state).
pub const COMMAND_QUEUE: usize = 16;
/// Events the bus thread handles per poll at most, so a flood cannot starve the downlink.
pub const MAX_EVENTS_PER_POLL: usize = 64;
/// A port thread reports its counters at least this often (and at once on a connection change).
pub const STATUS_PERIOD_NS: i64 = 50_000_000;

/// Which serial link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Link {
    Vision,
    Robot,
}

impl Link {
    pub fn name(self) -> &'static str {
        match self {
            Link::Vision => "vision",
            Link::Robot => "robot",
        }
    }
}

/// One port's counters as its thread sees them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStatus {
    /// Opens, reconnects, disconnects, bytes and write failures of the port.
    pub port: SerialPortStats,
    /// The decoder's counters: frames accepted, rejected by reason, sequence gaps.
    pub frames: FrameStats,
    /// `read-timeout-ms` intervals in which the connected device sent no byte.
    pub timeouts: u64,
    /// Events this thread could not queue (the bus thread fell behind).
    pub events_dropped: u64,
    /// Frames the robot thread could not send (port down or write failed).
    pub commands_unsent: u64,
    pub connected: bool,
    /// Why the port last went down or an operation failed.
    pub last_error: Option<PortError>,
}

/// From a port thread to the bus thread.
#[derive(Debug, Clone, Copy)]
pub enum PortEvent {
    /// A valid pose frame whose last byte arrived at `end_ns`.
    Pose {
        frame: Decoded<VisionPose>,
        end_ns: i64,
    },
    /// A valid telemetry frame whose last byte arrived at `end_ns`.
    Telemetry {
        frame: Decoded<RobotToHost>,
        end_ns: i64,
    },
    /// The port's counters.
    Status(Link, LinkStatus),
}

/// Counts one timeout per `timeout_ns` of silence from a connected device. Silence while the
/// device is down is not a timeout (the reconnect counters tell that story).
#[derive(Debug, Clone, Copy)]
pub struct SilenceCounter {
    timeout_ns: i64,
    last_ns: Option<i64>,
    /// Timeouts since start.
    pub count: u64,
}

impl SilenceCounter {
    pub fn new(timeout_ns: i64) -> Self {
        Self {
            timeout_ns: timeout_ns.max(1),
            last_ns: None,
            count: 0,
        }
    }

    /// Bytes arrived at `now_ns`.
    pub fn data(&mut self, now_ns: i64) {
        self.last_ns = Some(now_ns);
    }

    /// A read on a connected port returned nothing by `now_ns`.
    pub fn quiet(&mut self, now_ns: i64) {
        let last = *self.last_ns.get_or_insert(now_ns);
        if now_ns - last >= self.timeout_ns {
            self.count += 1;
            self.last_ns = Some(now_ns);
        }
    }

    /// The port is down.
    pub fn down(&mut self) {
        self.last_ns = None;
    }
}

/// The frame layer of one reading port: decodes a chunk and dates every completed frame by the
/// bytes that followed it in the chunk (each took one byte time on the wire).
fn push_chunk<M: WireMessage>(
    decoder: &mut FrameDecoder<M>,
    chunk: &[u8],
    rx_ns: i64,
    params: &PortParams,
    mut on_frame: impl FnMut(Decoded<M>, i64),
) {
    let n = chunk.len();
    for (i, &b) in chunk.iter().enumerate() {
        if let Some(Ok(frame)) = decoder.push_byte(b) {
            // Rejected frames are counted by the decoder.
            on_frame(frame, rx_ns - params.wire_time_ns(n - 1 - i));
        }
    }
}

/// Reports `status` when it changed connection state or `STATUS_PERIOD_NS` passed.
struct StatusSender {
    link: Link,
    last_ns: i64,
    last_connected: bool,
}

impl StatusSender {
    fn maybe_send(&mut self, tx: &Sender<PortEvent>, status: &mut LinkStatus, now_ns: i64) {
        if status.connected == self.last_connected && now_ns - self.last_ns < STATUS_PERIOD_NS {
            return;
        }
        match tx.try_send(PortEvent::Status(self.link, *status)) {
            Ok(()) => {
                self.last_ns = now_ns;
                self.last_connected = status.connected;
            }
            Err(TrySendError::Full(_)) => status.events_dropped += 1,
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
}

fn send_event(tx: &Sender<PortEvent>, ev: PortEvent, status: &mut LinkStatus) {
    if let Err(TrySendError::Full(_)) = tx.try_send(ev) {
        status.events_dropped += 1;
    }
}

/// The vision port's thread: reads pose frames until `stop` is set. Blocks at most
/// `read-timeout-ms` per read, so `stop` is seen within that.
pub fn run_vision_port(params: PortParams, tx: Sender<PortEvent>, stop: Arc<AtomicBool>) {
    let mut port = ReconnectingPort::new(params.clone());
    let mut decoder = FrameDecoder::<VisionPose>::new();
    let mut silence = SilenceCounter::new(ms_to_ns(params.read_timeout_ms));
    let mut status = LinkStatus::default();
    let mut reporter = StatusSender {
        link: Link::Vision,
        last_ns: i64::MIN / 2,
        last_connected: false,
    };
    let mut chunk = [0u8; READ_CHUNK];
    while !stop.load(Ordering::Acquire) {
        let outcome = port.read(&mut chunk);
        let now = monotonic_ns();
        match outcome {
            ReadOutcome::Data(n) => {
                silence.data(now);
                push_chunk(&mut decoder, &chunk[..n], now, &params, |frame, end_ns| {
                    send_event(&tx, PortEvent::Pose { frame, end_ns }, &mut status);
                });
            }
            ReadOutcome::Timeout => silence.quiet(now),
            ReadOutcome::Down => {
                // A partial frame must not merge with the next connection's bytes.
                decoder.resync();
                silence.down();
            }
        }
        status.port = port.stats();
        status.frames = *decoder.stats();
        status.timeouts = silence.count;
        status.connected = port.is_connected();
        status.last_error = port.last_error();
        reporter.maybe_send(&tx, &mut status, now);
    }
    status.port = port.stats();
    let _ = tx.try_send(PortEvent::Status(Link::Vision, status));
}

/// The robot port's thread: sends the newest command from `commands` and reads telemetry
/// until `stop` is set; then sends the newest queued command (the bus thread's final Stop).
/// Reads wait at most `poll` so a command never waits longer for the port; timeouts are still
/// counted per `read-timeout-ms` of silence.
pub fn run_robot_port(
    params: PortParams,
    poll: Duration,
    commands: Receiver<HostToRobot>,
    tx: Sender<PortEvent>,
    stop: Arc<AtomicBool>,
) {
    let poll_ms = u64::try_from(poll.as_millis()).unwrap_or(1).max(1);
    let mut port = ReconnectingPort::new(PortParams {
        read_timeout_ms: poll_ms,
        ..params.clone()
    });
    let mut decoder = FrameDecoder::<RobotToHost>::new();
    let mut silence = SilenceCounter::new(ms_to_ns(params.read_timeout_ms));
    let mut status = LinkStatus::default();
    let mut reporter = StatusSender {
        link: Link::Robot,
        last_ns: i64::MIN / 2,
        last_connected: false,
    };
    let mut seq: u16 = 0;
    let mut chunk = [0u8; READ_CHUNK];
    let mut send_newest = |port: &mut ReconnectingPort, status: &mut LinkStatus| {
        // Bounded by the queue: everything queued now, the newest wins.
        let mut newest = None;
        for _ in 0..COMMAND_QUEUE {
            match commands.try_recv() {
                Ok(m) => newest = Some(m),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        if let Some(m) = newest {
            let mut out = [0u8; MAX_ENCODED_LEN];
            let n = m.encode(seq, &mut out);
            seq = seq.wrapping_add(1);
            if port.write_all(&out[..n]).is_err() {
                status.commands_unsent += 1;
            }
        }
    };
    while !stop.load(Ordering::Acquire) {
        send_newest(&mut port, &mut status);
        let outcome = port.read(&mut chunk);
        let now = monotonic_ns();
        match outcome {
            ReadOutcome::Data(n) => {
                silence.data(now);
                push_chunk(&mut decoder, &chunk[..n], now, &params, |frame, end_ns| {
                    send_event(&tx, PortEvent::Telemetry { frame, end_ns }, &mut status);
                });
            }
            ReadOutcome::Timeout => silence.quiet(now),
            ReadOutcome::Down => {
                decoder.resync();
                silence.down();
            }
        }
        status.port = port.stats();
        status.frames = *decoder.stats();
        status.timeouts = silence.count;
        status.connected = port.is_connected();
        status.last_error = port.last_error();
        reporter.maybe_send(&tx, &mut status, now);
    }
    send_newest(&mut port, &mut status);
    status.port = port.stats();
    let _ = tx.try_send(PortEvent::Status(Link::Robot, status));
}

fn ms_to_ns(ms: u64) -> i64 {
    i64::try_from(ms).unwrap_or(i64::MAX / 1_000_000) * 1_000_000
}

/// `vision/pose` for a pose frame whose last byte arrived at `end_ns`: the capture is the
/// frame's first byte on the wire (`end_ns` minus the frame's wire time) minus the latency the
/// vision PC reports.
pub fn pose_message(p: &VisionPose, end_ns: i64, wire_ns: i64) -> VisionPoseV1 {
    let pose = p.pose();
    let latency_ns = i64::from(p.latency_0p1ms) * 100_000;
    VisionPoseV1 {
        x_cm: pose.x,
        y_cm: pose.y,
        theta_rad: pose.theta,
        frame: u64::from(p.frame),
        capture_ns: stamp_u64(end_ns - wire_ns - latency_ns),
        quality: p.quality,
        ..VisionPoseV1::default()
    }
}

/// `robot/ranges` from a telemetry frame: readings above `max_range_cm` mean nothing
/// detected; a sensor without a reading is marked invalid (control then treats it as an
/// obstacle) and carries `max_range_cm` (the operator's map gets no invented cell).
pub fn ranges_message(t: &RobotTelemetry, max_range_cm: f64) -> RobotRangesV1 {
    let mut r = RobotRangesV1::default();
    for i in 0..RANGE_SENSORS {
        match t.range_cm(i) {
            Some(cm) => r.ranges_cm[i] = cm.clamp(0.0, max_range_cm),
            None => {
                r.ranges_cm[i] = max_range_cm;
                r.status |= RobotRangesV1::invalid_bit(i);
            }
        }
    }
    r
}

/// What goes down the RF link, decided from `robot/wheel_cmd` and the clock: pure, so every
/// rule is testable without a port.
#[derive(Debug, Clone)]
pub struct Downlink {
    scale: Lm629Scale,
    keepalive_ns: i64,
    command_timeout_ns: i64,
    last_cmd_ns: Option<i64>,
    last_sent_ns: Option<i64>,
    moving: bool,
    /// Wheel commands whose speeds the LM629 cannot take (not finite, out of range): sent as Stop.
    pub conversion_errors: u64,
    /// Stops sent because the last moving command went stale.
    pub stale_stops: u64,
    pub setpoints: u64,
    pub stops: u64,
    pub keepalives: u64,
}

impl Downlink {
    pub fn new(scale: Lm629Scale, keepalive_ns: i64, command_timeout_ns: i64) -> Self {
        Self {
            scale,
            keepalive_ns,
            command_timeout_ns,
            last_cmd_ns: None,
            last_sent_ns: None,
            moving: false,
            conversion_errors: 0,
            stale_stops: 0,
            setpoints: 0,
            stops: 0,
            keepalives: 0,
        }
    }

    /// A new wheel command at `now_ns`: its setpoint, or Stop.
    pub fn on_wheel_cmd(&mut self, c: &WheelCmdV2, now_ns: i64) -> HostToRobot {
        self.last_cmd_ns = Some(now_ns);
        let speeds = WheelSpeeds {
            left_cm_s: c.left_cm_s,
            right_cm_s: c.right_cm_s,
        };
        let msg = if c.flags & WheelCmdV2::STOP != 0 {
            HostToRobot::Stop
        } else {
            match WheelSetpoint::from_wheel_speeds(&self.scale, speeds) {
                Ok(sp) => HostToRobot::Setpoint(sp),
                Err(_) => {
                    self.conversion_errors += 1;
                    HostToRobot::Stop
                }
            }
        };
        self.sent(msg, now_ns)
    }

    /// Between commands: a Stop the moment the last moving command is older than the command
    /// timeout, else a KeepAlive once `keepalive-ms` passed since the last frame sent.
    pub fn poll(&mut self, now_ns: i64) -> Option<HostToRobot> {
        let last_sent = self.last_sent_ns?;
        let stale = self
            .last_cmd_ns
            .is_none_or(|t| now_ns - t >= self.command_timeout_ns);
        if self.moving && stale {
            self.stale_stops += 1;
            return Some(self.sent(HostToRobot::Stop, now_ns));
        }
        (now_ns - last_sent >= self.keepalive_ns).then(|| self.sent(HostToRobot::KeepAlive, now_ns))
    }

    fn sent(&mut self, msg: HostToRobot, now_ns: i64) -> HostToRobot {
        self.last_sent_ns = Some(now_ns);
        match msg {
            HostToRobot::Setpoint(sp) => {
                self.setpoints += 1;
                self.moving = sp != WheelSetpoint::ZERO;
            }
            HostToRobot::Stop => {
                self.stops += 1;
                self.moving = false;
            }
            HostToRobot::KeepAlive => self.keepalives += 1,
        }
        msg
    }
}

/// The bus thread's view of both links, for health and the log.
#[derive(Debug, Default, Clone, Copy)]
struct Links {
    vision: LinkStatus,
    robot: LinkStatus,
    /// Last valid frame of each, ns (receive time).
    vision_frame_ns: Option<i64>,
    robot_frame_ns: Option<i64>,
    /// The robot's status byte and encoders in the last telemetry.
    robot_status: RobotStatus,
    encoders: Option<(i32, i32)>,
    /// Wheel travel summed from the encoders since start, cm.
    travel_cm: (f64, f64),
}

impl Links {
    fn get(&self, l: Link) -> &LinkStatus {
        match l {
            Link::Vision => &self.vision,
            Link::Robot => &self.robot,
        }
    }

    fn set(&mut self, l: Link, s: LinkStatus) {
        match l {
            Link::Vision => self.vision = s,
            Link::Robot => self.robot = s,
        }
    }

    fn counters(&self) -> [u64; 4] {
        let (v, r) = (&self.vision, &self.robot);
        [
            v.frames.errors() + r.frames.errors(),
            v.timeouts + r.timeouts,
            v.port.reconnects + r.port.reconnects,
            v.port.bytes_read + r.port.bytes_read,
        ]
    }
}

/// The robot's status bits that are alarms, and what they say (logged when one is raised).
const ALARMS: [(u8, &str); 3] = [
    (
        RobotStatus::WATCHDOG_STOPPED,
        "the firmware watchdog stopped the wheels",
    ),
    (RobotStatus::LOW_BATTERY, "low battery"),
    (RobotStatus::MOTION_ERROR, "LM629 position error"),
];

/// One line of per-reason counters for the log.
fn describe(name: &str, path: &Path, s: &LinkStatus) -> String {
    let f = &s.frames;
    format!(
        "{name} {}: {} frames ok, {} bad (crc {}, cobs {}, too-short {}, oversize {}, \
         unknown-type {}, bad-length {}, bad-value {}), {} lost by sequence; {} timeouts, \
         {} reconnects, {} open failures, {} bytes in, {} out, {} write failures, {} unsent, \
         {} events dropped{}",
        path.display(),
        f.frames_ok,
        f.errors(),
        f.crc_errors,
        f.cobs_errors,
        f.too_short,
        f.oversize,
        f.unknown_type,
        f.bad_length,
        f.bad_value,
        f.seq_lost,
        s.timeouts,
        s.port.reconnects,
        s.port.open_failures,
        s.port.bytes_read,
        s.port.bytes_written,
        s.port.write_failures,
        s.commands_unsent,
        s.events_dropped,
        match (s.connected, s.last_error) {
            (true, _) => String::new(),
            (false, Some(e)) => format!("; DOWN: {e}"),
            (false, None) => "; not connected yet".to_owned(),
        }
    )
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::Acquisition, config)?;
    let cfg = &svc.cfg;
    let a: AcquisitionSection = cfg.acquisition().clone();
    let max_range_cm = cfg.thesis().sensors.max_range_cm;
    let poll_ns = i64::try_from(a.poll_us)? * 1_000;
    let mut downlink = Downlink::new(
        a.scale,
        ms_to_ns(a.keepalive_ms),
        ms_to_ns(a.command_timeout_ms),
    );
    let pose_wire_ns = a.vision_port.wire_time_ns(POSE_FRAME_LEN);
    let telemetry_wire_ns = a.robot_port.wire_time_ns(TELEMETRY_FRAME_LEN);
    let paths = [a.vision_port.path.clone(), a.robot_port.path.clone()];
    let path_of = |l: Link| match l {
        Link::Vision => paths[0].as_path(),
        Link::Robot => paths[1].as_path(),
    };
    tracing::info!(
        "vision {} at {} bps, robot {} at {} bps; keep-alive {} ms, command \
         timeout {} ms",
        a.vision_port.path.display(),
        a.vision_port.baud,
        a.robot_port.path.display(),
        a.robot_port.baud,
        a.keepalive_ms,
        a.command_timeout_ms
    );

    let mut wheel = svc.bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut poses = svc.bus.publisher_on(VISION_POSE_TOPIC)?;
    let mut ranges = svc.bus.publisher_on(ROBOT_RANGES_TOPIC)?;
    let mut stats = LoopStats::new("acquisition");

    let (ev_tx, ev_rx) = crossbeam_channel::bounded::<PortEvent>(EVENT_QUEUE);
    let (cmd_tx, cmd_rx) = crossbeam_channel::bounded::<HostToRobot>(COMMAND_QUEUE);
    let stop = Arc::new(AtomicBool::new(false));
    // The threads inherit the bus thread's scheduling policy and CPU affinity ([acquisition.rt]).
    let vision_thread = {
        let (params, tx, stop) = (a.vision_port.clone(), ev_tx.clone(), stop.clone());
        std::thread::Builder::new()
            .name("acq-vision".into())
            .spawn(move || run_vision_port(params, tx, stop))
            .context("acquisition: starting the vision port thread")?
    };
    let robot_thread = {
        let (params, tx, stop) = (a.robot_port.clone(), ev_tx, stop.clone());
        let poll = Duration::from_micros(a.poll_us);
        std::thread::Builder::new()
            .name("acq-robot".into())
            .spawn(move || run_robot_port(params, poll, cmd_rx, tx, stop))
            .context("acquisition: starting the robot port thread")?
    };

    let mut health = svc.health(monotonic_ns())?;
    let mut links = Links::default();
    let mut reported = Links::default();
    let mut last_counters = [0u64; 4];
    let mut errors_seen = (0u64, 0u64, 0u64);
    let health_ns = cfg.health_period_ns();
    let mut next_log_ns = monotonic_ns() + health_ns;
    let mut threads_alive = true;
    svc.ready()?;
    while !svc.shutdown.is_requested() && threads_alive {
        if svc.watchdog.tick(monotonic_ns()).is_err() {
            health.count_error();
        }
        let mut handle = |ev: PortEvent, health: &mut crate::health::HealthReporter| match ev {
            PortEvent::Pose { frame, end_ns } => {
                let msg = pose_message(&frame.msg, end_ns, pose_wire_ns);
                links.vision_frame_ns = Some(end_ns);
                if poses.publish(msg, stamp_i64(msg.capture_ns)).is_err() {
                    health.count_error();
                }
            }
            PortEvent::Telemetry { frame, end_ns } => {
                let RobotToHost::Telemetry(t) = frame.msg;
                links.robot_frame_ns = Some(end_ns);
                if let Some((l, r)) = links.encoders {
                    links.travel_cm.0 += a.scale.travel_cm(l, t.encoder_left_counts);
                    links.travel_cm.1 += a.scale.travel_cm(r, t.encoder_right_counts);
                }
                links.encoders = Some((t.encoder_left_counts, t.encoder_right_counts));
                let raised =
                    t.status.0 & ALARMS.iter().fold(0, |m, (b, _)| m | b) & !links.robot_status.0;
                if raised != 0 {
                    health.count_warning();
                    let what: Vec<&str> = ALARMS
                        .iter()
                        .filter(|(b, _)| raised & b != 0)
                        .map(|(_, w)| *w)
                        .collect();
                    tracing::warn!("robot status {:#04x}: {}", t.status.0, what.join(", "));
                }
                links.robot_status = t.status;
                let msg = ranges_message(&t, max_range_cm);
                if ranges.publish(msg, end_ns - telemetry_wire_ns).is_err() {
                    health.count_error();
                }
            }
            PortEvent::Status(link, s) => {
                let before = *links.get(link);
                let failing = !s.connected && s.port.open_failures > before.port.open_failures;
                if failing && (before.port.open_failures == 0 || s.last_error != before.last_error)
                {
                    tracing::warn!(
                        "{} {}: {}; retrying (at most every {} ms). Check \
                         [acquisition.{}-port] path and that this user may open it (group \
                         dialout, docs/real-robot.md)",
                        link.name(),
                        path_of(link).display(),
                        s.last_error
                            .map_or("cannot open".to_owned(), |e| e.to_string()),
                        match link {
                            Link::Vision => a.vision_port.reconnect_max_ms,
                            Link::Robot => a.robot_port.reconnect_max_ms,
                        },
                        link.name()
                    );
                }
                if s.connected != before.connected {
                    if s.connected {
                        tracing::info!("{} {} connected", link.name(), path_of(link).display());
                    } else if before.port.opens > 0 {
                        health.count_warning();
                        tracing::warn!(
                            "{} {} lost ({}); reopening it",
                            link.name(),
                            path_of(link).display(),
                            s.last_error
                                .map_or("no error".to_owned(), |e| e.to_string())
                        );
                    }
                }
                links.set(link, s);
            }
        };
        let wait = Duration::from_nanos(u64::try_from(poll_ns).unwrap_or(1_000_000));
        let first = ev_rx.recv_timeout(wait);
        // Compute time: from the wake-up (an event, or the poll period) to the health report.
        let t0 = monotonic_ns();
        match first {
            Ok(ev) => handle(ev, &mut health),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => threads_alive = false,
        }
        for _ in 0..MAX_EVENTS_PER_POLL {
            match ev_rx.try_recv() {
                Ok(ev) => handle(ev, &mut health),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    threads_alive = false;
                    break;
                }
            }
        }

        let now = monotonic_ns();
        let mut to_robot = wheel.latest(now).map(|c| downlink.on_wheel_cmd(&c, now));
        if to_robot.is_none() {
            to_robot = downlink.poll(now);
        }
        if let Some(m) = to_robot
            && cmd_tx.try_send(m).is_err()
        {
            health.count_error();
        }

        // Errors seen by the threads and the downlink, counted once each.
        let unsent = links.robot.commands_unsent;
        let dropped = links.vision.events_dropped + links.robot.events_dropped;
        let conv = downlink.conversion_errors;
        for _ in 0..(unsent - errors_seen.0.min(unsent))
            + (dropped - errors_seen.1.min(dropped))
            + (conv - errors_seen.2.min(conv))
        {
            health.count_error();
        }
        errors_seen = (unsent, dropped, conv);

        let counters = links.counters();
        *health.counters_mut() = counters;
        let fresh = |t: Option<i64>, p: &PortParams| {
            t.is_some_and(|t| now - t <= ms_to_ns(p.read_timeout_ms))
        };
        let up = links.vision.connected
            && links.robot.connected
            && fresh(links.vision_frame_ns, &a.vision_port)
            && fresh(links.robot_frame_ns, &a.robot_port);
        health.set_state(if up {
            ServiceState::Running
        } else {
            ServiceState::Degraded
        });
        if now >= next_log_ns {
            next_log_ns = now + health_ns;
            // Per-reason detail, only for a period in which something went wrong.
            if counters[..3] != last_counters[..3] {
                for l in [Link::Vision, Link::Robot] {
                    let (s, r) = (links.get(l), reported.get(l));
                    if s.frames.errors() != r.frames.errors()
                        || s.timeouts != r.timeouts
                        || s.port.reconnects != r.port.reconnects
                    {
                        tracing::info!("{}", describe(l.name(), path_of(l), s));
                    }
                }
                reported = links;
            }
            last_counters = counters;
        }
        // A port thread never returns early by design; if one does, the service restarts.
        if vision_thread.is_finished() || robot_thread.is_finished() {
            threads_alive = false;
        }
        stats.record_values(0, monotonic_ns() - t0, 0);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [&mut wheel, &mut poses, &mut ranges],
        );
    }

    // Leave the robot stopped, then let the threads finish (the robot thread sends it).
    let _ = cmd_tx.try_send(HostToRobot::Stop);
    stop.store(true, Ordering::Release);
    let _ = vision_thread.join();
    let _ = robot_thread.join();
    while let Ok(ev) = ev_rx.try_recv() {
        if let PortEvent::Status(l, s) = ev {
            links.set(l, s);
        }
    }
    for l in [Link::Vision, Link::Robot] {
        tracing::info!("{}", describe(l.name(), path_of(l), links.get(l)));
    }
    tracing::info!(
        "robot: {} setpoints, {} stops ({} for a stale command), {} keep-alives; \
         wheel travel left {:.1} cm, right {:.1} cm",
        downlink.setpoints,
        downlink.stops,
        downlink.stale_stops,
        downlink.keepalives,
        links.travel_cm.0,
        links.travel_cm.1
    );
    *health.counters_mut() = links.counters();
    svc.stopping();
    finish(
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut wheel, &mut poses, &mut ranges],
    );
    if !threads_alive && !svc.shutdown.is_requested() {
        anyhow::bail!("acquisition: a port thread ended unexpectedly");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serial::robot_link::Lm629Velocity;
    use crate::serial::sim_devices::{NoiseParams, PoseSample, SimVision, SimVisionParams};
    use std::path::PathBuf;
    use std::sync::atomic::AtomicU32;
    use std::time::Instant;
    use teleop::Pose;

    const MS: i64 = 1_000_000;

    fn downlink() -> Downlink {
        Downlink::new(Lm629Scale::default(), 100 * MS, 150 * MS)
    }

    fn wheels(left: f64, right: f64, flags: u32) -> WheelCmdV2 {
        WheelCmdV2 {
            left_cm_s: left,
            right_cm_s: right,
            flags,
            ..WheelCmdV2::default()
        }
    }

    #[test]
    fn downlink_converts_speeds_exactly_and_stop_flag_sends_stop() {
        let mut d = downlink();
        assert_eq!(
            d.on_wheel_cmd(&wheels(20.0, -20.0, 0), 0),
            HostToRobot::Setpoint(WheelSetpoint {
                left: Lm629Velocity(1_735_615),
                right: Lm629Velocity(-1_735_615),
            })
        );
        assert_eq!(
            d.on_wheel_cmd(&wheels(0.0, 0.0, WheelCmdV2::STOP), 50 * MS),
            HostToRobot::Stop
        );
        assert_eq!(
            d.on_wheel_cmd(&wheels(f64::NAN, 1.0, 0), 100 * MS),
            HostToRobot::Stop
        );
        assert_eq!((d.setpoints, d.stops, d.conversion_errors), (1, 2, 1));
    }

    #[test]
    fn downlink_keeps_a_fresh_command_alive_and_stops_a_stale_one_at_the_timeout() {
        let mut d = downlink();
        assert_eq!(d.poll(0), None, "nothing sent yet: nothing to keep alive");
        d.on_wheel_cmd(&wheels(10.0, 10.0, 0), 0);
        assert_eq!(d.poll(99 * MS), None);
        assert_eq!(d.poll(100 * MS), Some(HostToRobot::KeepAlive));
        assert_eq!(d.poll(149 * MS), None);
        assert_eq!(d.poll(150 * MS), Some(HostToRobot::Stop), "stale: stop");
        assert_eq!(d.stale_stops, 1);
        // A stopped robot is only kept alive, every keepalive-ms.
        assert_eq!(d.poll(200 * MS), None);
        assert_eq!(d.poll(250 * MS), Some(HostToRobot::KeepAlive));
        assert_eq!(d.poll(350 * MS), Some(HostToRobot::KeepAlive));
        assert_eq!(d.stale_stops, 1);
        // Commands every 50 ms need no keep-alive.
        let mut d = downlink();
        for k in 0..10 {
            d.on_wheel_cmd(&wheels(10.0, 10.0, 0), k * 50 * MS);
            assert_eq!(d.poll(k * 50 * MS + 49 * MS), None);
        }
        assert_eq!((d.keepalives, d.stops), (0, 0));
    }

    #[test]
    fn downlink_zero_setpoint_is_not_moving_and_is_not_stopped_again() {
        let mut d = downlink();
        d.on_wheel_cmd(&wheels(0.0, 0.0, 0), 0);
        assert_eq!(d.poll(150 * MS), Some(HostToRobot::KeepAlive));
        assert_eq!(d.stale_stops, 0);
    }

    #[test]
    fn pose_capture_stamp_subtracts_wire_time_and_reported_latency() {
        let p = VisionPose::from_pose(Pose::new(65.0, -12.34, 0.5), 7, 90, 0.0125).unwrap();
        let wire = PortParams::vision("x").wire_time_ns(POSE_FRAME_LEN);
        let m = pose_message(&p, 1_000_000_000, wire);
        assert_eq!(m.capture_ns, 1_000_000_000 - 4_340_277 - 12_500_000);
        assert_eq!((m.frame, m.quality), (7, 90));
        assert!((m.x_cm - 65.0).abs() < 1e-9 && (m.y_cm + 12.34).abs() < 1e-9);
        assert!((m.theta_rad - 0.5).abs() < 1e-4);
    }

    #[test]
    fn ranges_clamp_and_mark_missing_readings_invalid() {
        let t = RobotTelemetry {
            ranges_0p1mm: [4000, 1234, 0, 9000, crate::serial::robot_link::RANGE_NONE],
            ..RobotTelemetry::default()
        };
        let r = ranges_message(&t, 40.0);
        assert_eq!(r.ranges_cm, [40.0, 12.34, 0.0, 40.0, 40.0]);
        assert_eq!(r.status, RobotRangesV1::invalid_bit(4));
    }

    #[test]
    fn silence_counts_one_timeout_per_interval_and_none_while_down() {
        let mut s = SilenceCounter::new(100);
        s.data(0);
        for t in (10..=350).step_by(10) {
            s.quiet(t);
        }
        assert_eq!(s.count, 3);
        s.down();
        s.quiet(1000);
        s.quiet(1050);
        assert_eq!(s.count, 3);
        s.quiet(1100);
        assert_eq!(s.count, 4);
    }

    fn temp_link(name: &str) -> PathBuf {
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir()
            .join(format!("yonder-acq-{}-{n}", std::process::id()))
            .join(name)
    }

    /// The vision port thread against a simulated vision PC on a pty, with noise: every event
    /// is a valid frame dated before its arrival, bad frames are counted, and the status
    /// reports them.
    #[test]
    fn vision_port_thread_dates_frames_and_counts_noise() {
        let link = temp_link("vision");
        let params = SimVisionParams {
            noise: NoiseParams {
                seed: 11,
                bit_flip_prob: 1e-3,
                byte_drop_prob: 0.0,
                burst_rate_hz: 5.0,
                burst_len_max: 20,
            },
            ..SimVisionParams::default()
        };
        let mut sim = SimVision::new(&link, params, |k, _| {
            Some(PoseSample {
                pose: Pose::new(f64::from(k), 0.0, 0.0),
                quality: 100,
            })
        })
        .unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = crossbeam_channel::bounded(EVENT_QUEUE);
        let port = PortParams {
            read_timeout_ms: 20,
            ..PortParams::vision(&link)
        };
        let reader = {
            let stop = stop.clone();
            std::thread::spawn(move || run_vision_port(port, tx, stop))
        };
        let t0 = Instant::now();
        let mut poses = Vec::new();
        let mut last_status = None;
        while poses.len() < 40 && t0.elapsed() < Duration::from_secs(10) {
            let next = sim.poll(Instant::now()).unwrap();
            while let Ok(ev) = rx.try_recv() {
                match ev {
                    PortEvent::Pose { frame, end_ns } => poses.push((frame, end_ns)),
                    PortEvent::Status(Link::Vision, s) => last_status = Some(s),
                    other => panic!("{other:?}"),
                }
            }
            std::thread::sleep(
                next.saturating_duration_since(Instant::now())
                    .min(Duration::from_millis(2)),
            );
        }
        stop.store(true, Ordering::Release);
        reader.join().unwrap();
        while let Ok(ev) = rx.try_recv() {
            if let PortEvent::Status(_, s) = ev {
                last_status = Some(s);
            }
        }
        assert!(poses.len() >= 40, "{} poses", poses.len());
        for (f, end_ns) in &poses {
            assert_eq!(f.msg.pose().x, f64::from(f.msg.frame), "intact");
            assert!(*end_ns <= monotonic_ns());
        }
        let s = last_status.unwrap();
        assert!(sim.noise_stats().frames_touched > 0);
        assert!(s.frames.errors() > 0, "{s:?}");
        assert_eq!(s.frames.frames_ok, poses.len() as u64);
        assert_eq!(s.port.opens, 1);
    }
}
