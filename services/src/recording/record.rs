//! `yonder record` and the `record` service: a passive process on the robot PC's bus that
//! writes every topic (or the `[record] topics`) into MCAP files, and optionally serves the
//! same channels live to Foxglove.
//!
//! Two threads: the bus thread holds one subscriber per topic (its own buffers, the topics'
//! QoS) and drains them every `poll-us` into a bounded queue; the file thread encodes JSON,
//! writes the file and feeds the live view. A stalled disk therefore never stalls the bus
//! reader, and the reader never stalls a publisher: iceoryx2 overwrites the oldest sample of a
//! full subscriber buffer, which the recorder sees as a sequence gap. Every sample is
//! accounted for per topic: `received`, `missed` (sequence gaps: overwritten before it was
//! read), `queue_full` (read, but dropped because the file thread was behind) and `written`.
//! The counts go into the file itself every second and at the end (`/recorder/stats`), and
//! into `health/record` (`written`, `missed`, `queue_full`, `write_errors`).
//!
//! The recorder never creates a topic: it subscribes to a topic once some other process has
//! created it (looking again every second), so it changes nothing a bus observer sees.
//!
//! This module must never publish on a recorded topic.

use super::Outputs;
use super::codec::BusJson;
use super::foxglove::{Broadcaster, ServerSettings};
use super::views;
use super::writer::{ChannelId, RecordingWriter, WriterSettings};
use crate::bus::{Bus, Sub};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::{LoopStats, PortStats};
use crate::run::common::{Service, finish};
use anyhow::Context;
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use iceoryx2::prelude::*;
use ipc_types::*;
use rt_config::{ServiceKind, StackConfig, StackFile};
use serde_json::json;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use teleop::Pose;

/// What `health/record`'s counters mean.
pub const COUNTERS: [&str; 4] = ["written", "missed", "queue_full", "write_errors"];

/// The channel the recorder reports itself on, in the file and live.
pub const STATS_TOPIC: &str = "/recorder/stats";
/// Its schema.
pub const STATS_SCHEMA: &str = "yonder.v1.RecorderStats";

/// How often missing topics are looked for.
const DISCOVER_EVERY_NS: i64 = 250_000_000;
/// How often `/recorder/stats` is written.
const STATS_EVERY_NS: u64 = 1_000_000_000;

/// `yonder record` arguments.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The stack configuration (its bus, and the `[record]` section).
    #[arg(long)]
    pub config: PathBuf,
    /// The recording (overrides `[record] out`). An existing file is never overwritten.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Record only these topics, comma-separated (overrides `[record] topics`).
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// Serve the live Foxglove view on this address (overrides `[record] foxglove`).
    #[arg(long)]
    pub foxglove: Option<String>,
    /// Only the live view: write no file.
    #[arg(long)]
    pub live_only: bool,
    /// Start a new file at this size, MiB (overrides `[record] rotate-mb`).
    #[arg(long)]
    pub rotate_mb: Option<u64>,
    /// Start a new file after this long, s (overrides `[record] rotate-s`).
    #[arg(long)]
    pub rotate_s: Option<u64>,
}

/// One sample of a recorded topic, by value: the bus loop never allocates per sample, so the
/// queue holds the largest message (`HealthV1`, 1480 bytes) in every slot.
#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)]
pub enum Sample {
    Pose(VisionPoseV1),
    Ranges(RobotRangesV1),
    Wheel(WheelCmdV2),
    Operator(OperatorCommandV2),
    Filter(FilterCommandV2),
    Feedback(RemoteFeedbackV2),
    Health(HealthV1),
    Link(LinkStateV2),
}

impl Sample {
    fn header(&self) -> &Header {
        match self {
            Sample::Pose(m) => m.header(),
            Sample::Ranges(m) => m.header(),
            Sample::Wheel(m) => m.header(),
            Sample::Operator(m) => m.header(),
            Sample::Filter(m) => m.header(),
            Sample::Feedback(m) => m.header(),
            Sample::Health(m) => m.header(),
            Sample::Link(m) => m.header(),
        }
    }

    fn json(&self) -> Vec<u8> {
        match self {
            Sample::Pose(m) => m.to_json_bytes(),
            Sample::Ranges(m) => m.to_json_bytes(),
            Sample::Wheel(m) => m.to_json_bytes(),
            Sample::Operator(m) => m.to_json_bytes(),
            Sample::Filter(m) => m.to_json_bytes(),
            Sample::Feedback(m) => m.to_json_bytes(),
            Sample::Health(m) => m.to_json_bytes(),
            Sample::Link(m) => m.to_json_bytes(),
        }
    }
}

/// A sample with its topic (index into the recorder's topic list) and receive time.
#[derive(Debug, Clone, Copy)]
struct Item {
    topic: usize,
    recv_ns: u64,
    sample: Sample,
}

/// Counters of one topic, shared by both threads.
#[derive(Debug, Default)]
struct TopicCounters {
    received: AtomicU64,
    missed: AtomicU64,
    queue_full: AtomicU64,
    written: AtomicU64,
}

/// A recorded topic: its name, schema and (once the topic exists) its subscriber.
trait Tap {
    fn topic(&self) -> &str;
    fn schema_name(&self) -> &'static str;
    fn schema(&self) -> serde_json::Value;
    /// Subscribes if the topic exists now; `Ok(false)` if it does not yet.
    fn try_open(&mut self, bus: &Bus) -> anyhow::Result<bool>;
    fn is_open(&self) -> bool;
    fn drain(&mut self, now_ns: i64, out: &mut dyn FnMut(Sample)) -> usize;
    fn lost(&self) -> u64;
    fn ports(&mut self) -> Option<&mut dyn PortStats>;
}

struct TypedTap<T: BusJson> {
    topic: String,
    qos: Qos,
    sub: Option<Sub<T>>,
    wrap: fn(T) -> Sample,
}

impl<T: BusJson> Tap for TypedTap<T> {
    fn topic(&self) -> &str {
        &self.topic
    }
    fn schema_name(&self) -> &'static str {
        T::SCHEMA_NAME
    }
    fn schema(&self) -> serde_json::Value {
        T::json_schema()
    }
    fn try_open(&mut self, bus: &Bus) -> anyhow::Result<bool> {
        if self.sub.is_some() {
            return Ok(true);
        }
        let full = bus.config().service_name(&self.topic);
        let name = ServiceName::new(&full).map_err(|e| {
            anyhow::anyhow!(
                "topic {}: {full:?} is not a service name: {e:?}",
                self.topic
            )
        })?;
        let exists = <ipc::Service as iceoryx2::service::Service>::does_exist(
            &name,
            bus.iceoryx_config(),
            MessagingPattern::PublishSubscribe,
        )
        .unwrap_or(false);
        if !exists {
            return Ok(false);
        }
        self.sub = Some(
            bus.subscriber::<T>(&self.topic, self.qos)
                .with_context(|| format!("record: subscribing to {}", self.topic))?,
        );
        Ok(true)
    }
    fn is_open(&self) -> bool {
        self.sub.is_some()
    }
    fn drain(&mut self, now_ns: i64, out: &mut dyn FnMut(Sample)) -> usize {
        let wrap = self.wrap;
        self.sub
            .as_mut()
            .map_or(0, |s| s.drain(now_ns, |m| out(wrap(*m))))
    }
    fn lost(&self) -> u64 {
        self.sub.as_ref().map_or(0, Sub::lost)
    }
    fn ports(&mut self) -> Option<&mut dyn PortStats> {
        self.sub.as_mut().map(|s| s as &mut dyn PortStats)
    }
}

fn tap<T: BusJson>(topic: &str, qos: Qos, wrap: fn(T) -> Sample) -> Box<dyn Tap> {
    Box::new(TypedTap {
        topic: topic.to_owned(),
        qos,
        sub: None,
        wrap,
    })
}

/// The taps for `topics` (already validated against [`rt_config::config::known_topics`]).
fn taps_for(topics: &[String]) -> anyhow::Result<Vec<Box<dyn Tap>>> {
    topics
        .iter()
        .map(|t| {
            Ok(match t.as_str() {
                VISION_POSE => tap(t, VISION_POSE_QOS, Sample::Pose),
                SIM_TRUTH => tap(t, VISION_POSE_QOS, Sample::Pose),
                ROBOT_RANGES => tap(t, ROBOT_RANGES_QOS, Sample::Ranges),
                ROBOT_WHEEL_CMD => tap(t, ROBOT_WHEEL_CMD_QOS, Sample::Wheel),
                OPERATOR_COMMAND => tap(t, OPERATOR_COMMAND_QOS, Sample::Operator),
                FILTER_COMMAND => tap(t, FILTER_COMMAND_QOS, Sample::Filter),
                REMOTE_FEEDBACK => tap(t, REMOTE_FEEDBACK_QOS, Sample::Feedback),
                LINK_STATE => tap(t, LINK_STATE_QOS, Sample::Link),
                h if h.starts_with(HEALTH_PREFIX) => tap(t, HEALTH_QOS, Sample::Health),
                other => anyhow::bail!("record: no recorder for topic {other}"),
            })
        })
        .collect()
}

/// The topics to record: `[record] topics`, or every topic of the stack (the fixed ones,
/// `sim/truth` when a plant-sim runs, and the health of every configured service except the
/// recorder's own).
pub fn topics_of(cfg: &StackConfig) -> Vec<String> {
    if !cfg.record().topics.is_empty() {
        return cfg.record().topics.clone();
    }
    let mut t: Vec<String> = FIXED_TOPICS.iter().map(|(n, _)| (*n).to_owned()).collect();
    if cfg.services().contains(&ServiceKind::PlantSim) {
        t.push(SIM_TRUTH.to_owned());
    }
    t.extend(
        cfg.services()
            .iter()
            .filter(|k| **k != ServiceKind::Record)
            .map(|k| health_topic(k.name())),
    );
    t
}

/// The first of `out`, `<stem>.1.mcap`, `<stem>.2.mcap`, … that no earlier file (or rotated
/// series) occupies.
pub fn free_path(out: &Path, rotating: bool) -> PathBuf {
    let taken = |p: &Path| {
        p.exists()
            || (rotating && {
                let stem = p
                    .file_stem()
                    .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
                p.with_file_name(format!("{stem}-0001.mcap")).exists()
            })
    };
    if !taken(out) {
        return out.to_path_buf();
    }
    let stem = out.file_stem().map_or_else(
        || "recording".to_owned(),
        |s| s.to_string_lossy().into_owned(),
    );
    (1u32..)
        .map(|n| out.with_file_name(format!("{stem}.{n}.mcap")))
        .find(|p| !taken(p))
        .unwrap_or_else(|| out.to_path_buf())
}

/// `yonder record`.
pub fn run(args: &RecordArgs) -> anyhow::Result<()> {
    let edit = |f: &mut StackFile| {
        let r = &mut f.record;
        if let Some(o) = &args.out {
            // Relative to the working directory, like any command-line path: made absolute
            // before the file's own paths are resolved against its directory.
            r.out = std::path::absolute(o).unwrap_or_else(|_| o.clone());
        }
        if !args.topics.is_empty() {
            r.topics = args.topics.clone();
        }
        if let Some(a) = &args.foxglove {
            r.foxglove = Some(a.clone());
        }
        if let Some(mb) = args.rotate_mb {
            r.rotate_mb = mb;
        }
        if let Some(s) = args.rotate_s {
            r.rotate_s = s;
        }
    };
    let svc = Service::start_with(ServiceKind::Record, &args.config, edit)?;
    run_service(svc, !args.live_only)
}

/// `yonder run record`: the recorder as a service of the stack.
pub fn run_stack_service(config: &Path) -> anyhow::Result<()> {
    run_service(Service::start(ServiceKind::Record, config)?, true)
}

fn writer_settings(cfg: &StackConfig) -> WriterSettings {
    let r = cfg.record();
    WriterSettings {
        chunk_bytes: r.chunk_kb * 1024,
        chunk_ns: i64::try_from(r.chunk_ms).unwrap_or(1000) * 1_000_000,
        rotate_bytes: (r.rotate_mb > 0).then_some(r.rotate_mb * 1024 * 1024),
        rotate_ns: (r.rotate_s > 0).then(|| {
            i64::try_from(r.rotate_s)
                .unwrap_or(i64::MAX)
                .saturating_mul(1_000_000_000)
        }),
    }
}

/// Wall-clock and monotonic time now, and who wrote the file: the metadata every file gets.
pub fn metadata(site: &str, cfg_name: &str, source: &Path) -> BTreeMap<String, String> {
    let unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    BTreeMap::from([
        ("site".to_owned(), site.to_owned()),
        ("stack".to_owned(), cfg_name.to_owned()),
        ("config".to_owned(), source.display().to_string()),
        ("log_time_clock".to_owned(), "CLOCK_MONOTONIC".to_owned()),
        (
            "monotonic_ns_at_start".to_owned(),
            monotonic_ns().to_string(),
        ),
        ("unix_ns_at_start".to_owned(), unix_ns.to_string()),
        (
            "yonder_version".to_owned(),
            env!("CARGO_PKG_VERSION").to_owned(),
        ),
    ])
}

fn run_service(mut svc: Service, with_file: bool) -> anyhow::Result<()> {
    let cfg = svc.cfg.clone();
    let r = cfg.record();
    let topics = topics_of(&cfg);
    let mut taps = taps_for(&topics)?;
    let counters: Arc<Vec<TopicCounters>> =
        Arc::new(topics.iter().map(|_| TopicCounters::default()).collect());
    let write_errors = Arc::new(AtomicU64::new(0));

    let file = if with_file {
        let path = free_path(&r.out, r.rotate_mb > 0 || r.rotate_s > 0);
        tracing::info!("writing {} ({} topics)", path.display(), topics.len());
        Some(RecordingWriter::new(
            &path,
            writer_settings(&cfg),
            metadata("robot", cfg.name(), cfg.source()),
        ))
    } else {
        None
    };
    let live = match r.foxglove_addr() {
        Some(addr) => Some(bind_live(
            addr,
            r.foxglove_clients,
            &format!("yonder {} robot PC", cfg.name()),
        )?),
        None => None,
    };
    let mut outputs = Outputs::new(file, live);
    let plan = FilePlan::new(&mut outputs, taps.as_slice(), cfg.plant_sim_map());

    let (tx, rx) = bounded::<Item>(r.queue);
    let writer = {
        let (counters, write_errors) = (counters.clone(), write_errors.clone());
        let topics = topics.clone();
        std::thread::Builder::new()
            .name("record-file".into())
            .spawn(move || file_thread(outputs, plan, &rx, &topics, &counters, &write_errors))
            .context("record: starting the file thread")?
    };

    let mut stats = LoopStats::new("record");
    let mut health = svc.health(monotonic_ns())?;
    let poll_ns = i64::try_from(r.poll_us)? * 1_000;
    let mut next_discover = monotonic_ns();
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        let now = monotonic_ns();
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        if now >= next_discover {
            next_discover = now + DISCOVER_EVERY_NS;
            for t in taps.iter_mut().filter(|t| !t.is_open()) {
                if let Err(e) = t.try_open(&svc.bus) {
                    // A topic of another type or QoS: named once, counted, and left out.
                    tracing::error!("{e:#}");
                    health.count_error();
                }
            }
        }
        drain_all(&mut taps, &tx, &counters);
        let (written, missed, full) = totals(&counters);
        *health.counters_mut() = [written, missed, full, write_errors.load(Ordering::Relaxed)];
        health.set_state(if full > 0 || write_errors.load(Ordering::Relaxed) > 0 {
            ServiceState::Degraded
        } else {
            ServiceState::Running
        });
        stats.record_values(0, monotonic_ns() - now, 0);
        let mut ports: Vec<&mut dyn PortStats> = taps
            .iter_mut()
            .filter_map(|t| t.ports())
            .take(HEALTH_MAX_TOPICS)
            .collect();
        let _ = health.tick(monotonic_ns(), &mut [&mut stats], &mut ports);
        drop(ports);
        sleep_until_ns(now + poll_ns);
    }
    svc.stopping();
    // What arrived before the stop is still recorded.
    drain_all(&mut taps, &tx, &counters);
    drop(tx);
    let files = match writer.join() {
        Ok(r) => r,
        Err(_) => anyhow::bail!("record: the file thread panicked"),
    };
    let (written, missed, full) = totals(&counters);
    *health.counters_mut() = [written, missed, full, write_errors.load(Ordering::Relaxed)];
    let mut ports: Vec<&mut dyn PortStats> = taps
        .iter_mut()
        .filter_map(|t| t.ports())
        .take(HEALTH_MAX_TOPICS)
        .collect();
    finish(health, monotonic_ns(), &mut [&mut stats], &mut ports);
    drop(ports);
    print_summary(&topics, &counters, &files);
    match files {
        Ok(_) => Ok(()),
        Err(e) => Err(e).context("record: finishing the recording"),
    }
}

fn bind_live(addr: SocketAddr, clients: usize, name: &str) -> anyhow::Result<Broadcaster> {
    if !addr.ip().is_loopback() {
        tracing::warn!(
            "the Foxglove view listens on {addr}, not loopback: anyone who can reach it sees \
             the robot's telemetry"
        );
    }
    let b = Broadcaster::bind(
        addr,
        ServerSettings {
            max_clients: clients,
            ..ServerSettings::default()
        },
        name,
    )
    .with_context(|| format!("record: foxglove = {addr}: cannot listen"))?;
    tracing::info!("Foxglove view on ws://{}", b.local_addr());
    Ok(b)
}

/// Drains every tap; each sample's receive time is read right before its tap is drained.
fn drain_all(taps: &mut [Box<dyn Tap>], tx: &Sender<Item>, counters: &[TopicCounters]) {
    for (i, t) in taps.iter_mut().enumerate() {
        let now = monotonic_ns();
        let recv_ns = stamp_u64(now);
        let c = &counters[i];
        let n = t.drain(now, &mut |sample| match tx.try_send(Item {
            topic: i,
            recv_ns,
            sample,
        }) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                c.queue_full.fetch_add(1, Ordering::Relaxed);
            }
        });
        c.received.fetch_add(n as u64, Ordering::Relaxed);
        c.missed.store(t.lost(), Ordering::Relaxed);
    }
}

fn totals(c: &[TopicCounters]) -> (u64, u64, u64) {
    c.iter().fold((0, 0, 0), |(w, m, f), t| {
        (
            w + t.written.load(Ordering::Relaxed),
            m + t.missed.load(Ordering::Relaxed),
            f + t.queue_full.load(Ordering::Relaxed),
        )
    })
}

/// The channels of one recording, registered before the first message.
struct FilePlan {
    raw: Vec<ChannelId>,
    robot_pose: ChannelId,
    tf: ChannelId,
    link: ChannelId,
    stats: ChannelId,
    map: Option<(ChannelId, serde_json::Value)>,
    /// `/timing/<service>/<loop>`, registered as they appear.
    timing: BTreeMap<String, ChannelId>,
    sequence: u32,
}

impl FilePlan {
    fn new(out: &mut Outputs, taps: &[Box<dyn Tap>], map: Option<&teleop::env::Map>) -> Self {
        let raw = taps
            .iter()
            .map(|t| out.channel(t.topic(), t.schema_name(), &t.schema()))
            .collect();
        let stats_schema = json!({
            "title": STATS_SCHEMA, "type": "object",
            "properties": {"final": {"type": "boolean"}, "topics": {"type": "object",
                "additionalProperties": {"type": "object", "properties": {
                    "received": {"type": "integer"}, "missed": {"type": "integer"},
                    "queue_full": {"type": "integer"}, "written": {"type": "integer"}}}}},
        });
        Self {
            raw,
            robot_pose: out.view_channel("/robot/pose", views::POSE_IN_FRAME),
            tf: out.view_channel("/tf", views::FRAME_TRANSFORM),
            link: out.view_channel("/link", views::LINK_DELAYS),
            stats: out.channel(STATS_TOPIC, STATS_SCHEMA, &stats_schema),
            map: map.map(|m| {
                (
                    out.view_channel("/map", views::SCENE_UPDATE),
                    views::map_scene(0, "map", m),
                )
            }),
            timing: BTreeMap::new(),
            sequence: 0,
        }
    }

    fn next_seq(&mut self) -> u32 {
        self.sequence = self.sequence.wrapping_add(1);
        self.sequence
    }

    /// The raw message and its views.
    fn write(
        &mut self,
        out: &mut Outputs,
        topic: &str,
        item: &Item,
    ) -> Result<(), super::writer::WriteError> {
        let h = item.sample.header();
        let log = item.recv_ns;
        let seq = (h.seq & u64::from(u32::MAX)) as u32;
        out.write(
            self.raw[item.topic],
            seq,
            log,
            h.publish_ns,
            &item.sample.json(),
        )?;
        let t = stamp_i64(log);
        match &item.sample {
            Sample::Pose(p) => {
                let pose = Pose::new(p.x_cm, p.y_cm, p.theta_rad);
                if topic == SIM_TRUTH {
                    let s = self.next_seq();
                    out.write_json(
                        self.tf,
                        s,
                        log,
                        &views::frame_transform(t, views::FRAME_TRUTH, pose),
                    )?;
                } else if p.quality > 0 {
                    let s = self.next_seq();
                    out.write_json(self.robot_pose, s, log, &views::pose_in_frame(t, pose))?;
                    let s = self.next_seq();
                    out.write_json(
                        self.tf,
                        s,
                        log,
                        &views::frame_transform(t, views::FRAME_ROBOT, pose),
                    )?;
                }
            }
            Sample::Link(l) => {
                let s = self.next_seq();
                out.write_json(self.link, s, log, &views::link_delays(l))?;
            }
            Sample::Health(h) => {
                for l in h.loops() {
                    let name = format!("/timing/{}/{}", h.service(), l.name());
                    let ch = match self.timing.get(&name) {
                        Some(c) => *c,
                        None => {
                            let c = out.view_channel(&name, views::LOOP_TIMING);
                            self.timing.insert(name, c);
                            c
                        }
                    };
                    let s = self.next_seq();
                    out.write_json(ch, s, log, &views::loop_timing(h.service(), l))?;
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn write_stats(
        &mut self,
        out: &mut Outputs,
        log: u64,
        topics: &[String],
        c: &[TopicCounters],
        last: bool,
    ) -> Result<(), super::writer::WriteError> {
        let per: serde_json::Map<String, serde_json::Value> = topics
            .iter()
            .zip(c)
            .map(|(t, c)| {
                (
                    t.clone(),
                    json!({
                        "received": c.received.load(Ordering::Relaxed),
                        "missed": c.missed.load(Ordering::Relaxed),
                        "queue_full": c.queue_full.load(Ordering::Relaxed),
                        "written": c.written.load(Ordering::Relaxed),
                    }),
                )
            })
            .collect();
        let s = self.next_seq();
        out.write_json(self.stats, s, log, &json!({"final": last, "topics": per}))
    }
}

type FileResult = Result<Vec<super::writer::FileSummary>, super::writer::WriteError>;

/// The file thread: until the bus thread hangs up, write every item, the stats every second
/// and once more at the end, then finish the file.
fn file_thread(
    mut out: Outputs,
    mut plan: FilePlan,
    rx: &Receiver<Item>,
    topics: &[String],
    counters: &[TopicCounters],
    write_errors: &AtomicU64,
) -> FileResult {
    let count = |r: Result<(), super::writer::WriteError>| {
        if let Err(e) = r {
            if write_errors.fetch_add(1, Ordering::Relaxed) == 0 {
                tracing::error!("{e} (counted in write_errors; later failures are not logged)");
            }
            false
        } else {
            true
        }
    };
    let start = stamp_u64(monotonic_ns());
    if let Some((ch, scene)) = plan.map.clone() {
        let s = plan.next_seq();
        let mut scene = scene;
        scene["entities"][0]["timestamp"] = views::time(stamp_i64(start));
        count(out.write_json(ch, s, start, &scene));
    }
    let mut next_stats = start;
    loop {
        let item = rx.recv_timeout(std::time::Duration::from_millis(100));
        let now = stamp_u64(monotonic_ns());
        match item {
            Ok(item) => {
                let r = plan.write(&mut out, &topics[item.topic], &item);
                if count(r) {
                    counters[item.topic].written.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
        }
        if now >= next_stats {
            next_stats = now + STATS_EVERY_NS;
            count(plan.write_stats(&mut out, now, topics, counters, false));
        }
        count(out.close_chunk_if_due(now));
    }
    if let Some(live) = out.live() {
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
    count(plan.write_stats(&mut out, stamp_u64(monotonic_ns()), topics, counters, true));
    out.finish()
}

fn print_summary(topics: &[String], c: &[TopicCounters], files: &FileResult) {
    crate::outln!(
        "{:<24} {:>10} {:>8} {:>10} {:>10}",
        "TOPIC",
        "RECEIVED",
        "MISSED",
        "QUEUE FULL",
        "WRITTEN"
    );
    for (t, c) in topics.iter().zip(c) {
        crate::outln!(
            "{:<24} {:>10} {:>8} {:>10} {:>10}",
            t,
            c.received.load(Ordering::Relaxed),
            c.missed.load(Ordering::Relaxed),
            c.queue_full.load(Ordering::Relaxed),
            c.written.load(Ordering::Relaxed)
        );
    }
    if let Ok(files) = files {
        for f in files {
            crate::outln!("wrote {} ({} messages)", f.path.display(), f.messages);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_path_never_picks_an_existing_file() {
        let d = std::env::temp_dir().join(format!(
            "yonder-free-{}-{}",
            std::process::id(),
            monotonic_ns()
        ));
        std::fs::create_dir_all(&d).unwrap();
        let out = d.join("run.mcap");
        assert_eq!(free_path(&out, false), out);
        std::fs::write(&out, b"x").unwrap();
        assert_eq!(free_path(&out, false), d.join("run.1.mcap"));
        std::fs::write(d.join("run.1.mcap"), b"x").unwrap();
        assert_eq!(free_path(&out, false), d.join("run.2.mcap"));
        std::fs::write(d.join("other-0001.mcap"), b"x").unwrap();
        assert_eq!(
            free_path(&d.join("other.mcap"), true),
            d.join("other.1.mcap")
        );
        assert_eq!(
            free_path(&d.join("other.mcap"), false),
            d.join("other.mcap")
        );
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn every_known_topic_has_a_tap_and_the_default_list_skips_the_recorder() {
        let taps = taps_for(&rt_config::config::known_topics()).unwrap();
        assert_eq!(taps.len(), rt_config::config::known_topics().len());
        let cfg =
            StackConfig::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim.toml"))
                .unwrap();
        let t = topics_of(&cfg);
        assert!(t.contains(&"sim/truth".to_owned()) && t.contains(&"health/control".to_owned()));
        assert!(!t.iter().any(|x| x == "health/record"));
        assert_eq!(t.len(), 7 + 1 + 4);
    }
}
