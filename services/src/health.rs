//! Health reporting: loop and port statistics in HdrHistograms, a `health/<service>` sample
//! every second, and the full histograms in HdrHistogram's interval-log format on shutdown.
//!
//! Every histogram is allocated when its owner is created; recording and snapshots do not
//! allocate, the 1 Hz publish only iceoryx2's per-loan block (see [`crate::bus::Pub::publish`]),
//! and [`HealthReporter::finish`] allocates freely, after the loop.
//!
//! Each metric keeps two histograms: the current interval (reset at every health report, so
//! the published percentiles describe the last second) and the total since start (what the
//! shutdown log holds).

use crate::bus::{Bus, PortError, Pub, PublishError};
use crate::clock::Tick;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use ipc_types::{
    HEALTH_MAX_LOOPS, HEALTH_MAX_TOPICS, HEALTH_QOS, HealthV1, LoopStatV1, ServiceState,
    TopicStatV1, health_topic,
};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};
use teleop::time::NS_PER_S;

/// Lowest value a histogram distinguishes, ns.
pub const HIST_LOW_NS: u64 = 1;
/// Highest value a histogram records, ns (60 s); larger values saturate.
pub const HIST_HIGH_NS: u64 = 60_000_000_000;
/// Significant decimal digits kept.
pub const HIST_SIGFIG: u8 = 3;

/// Environment variable through which a launcher tells a service how often it was restarted.
pub const RESTARTS_ENV: &str = "YONDER_RESTARTS";

/// A new empty histogram with the project's bounds. Allocates (about 220 KiB).
pub fn new_histogram() -> Histogram<u64> {
    // The bounds are constants that satisfy hdrhistogram's rules, so this cannot fail.
    Histogram::new_with_bounds(HIST_LOW_NS, HIST_HIGH_NS, HIST_SIGFIG)
        .expect("constant histogram bounds are valid")
}

/// `count` events over `dt_ns` as millihertz (0 when `dt_ns` ≤ 0).
pub fn rate_mhz(count: u64, dt_ns: i64) -> u64 {
    match u128::try_from(dt_ns) {
        Ok(dt) if dt > 0 => {
            let r = u128::from(count) * 1000 * NS_PER_S as u128 / dt;
            u64::try_from(r).unwrap_or(u64::MAX)
        }
        _ => 0,
    }
}

/// A metric's current-interval and since-start histograms.
#[derive(Debug, Clone)]
pub struct WindowedHistogram {
    window: Histogram<u64>,
    total: Histogram<u64>,
}

impl Default for WindowedHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl WindowedHistogram {
    /// Both histograms, empty. Allocates.
    pub fn new() -> Self {
        Self {
            window: new_histogram(),
            total: new_histogram(),
        }
    }

    /// Records `value_ns`; negative values count as 0, values above 60 s as 60 s.
    #[inline]
    pub fn record(&mut self, value_ns: i64) {
        self.window
            .saturating_record(u64::try_from(value_ns).unwrap_or(0));
    }

    /// The current interval.
    pub fn window(&self) -> &Histogram<u64> {
        &self.window
    }

    /// Everything up to the last [`WindowedHistogram::end_window`].
    pub fn total(&self) -> &Histogram<u64> {
        &self.total
    }

    /// Folds the current interval into the total and starts a new interval.
    pub fn end_window(&mut self) {
        // Same bounds on both sides, so `add` never needs to resize (allocate) or fail.
        let added = self.total.add(&self.window);
        debug_assert!(added.is_ok());
        self.window.reset();
    }
}

/// Statistics of one periodic loop: ticks, overruns, wake-up lateness and compute time.
#[derive(Debug, Clone)]
pub struct LoopStats {
    name: String,
    ticks: u64,
    overruns: u64,
    lateness: WindowedHistogram,
    compute: WindowedHistogram,
}

impl LoopStats {
    /// Statistics for the loop `name` (at most 24 bytes are published). Allocates.
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_owned(),
            ticks: 0,
            overruns: 0,
            lateness: WindowedHistogram::new(),
            compute: WindowedHistogram::new(),
        }
    }

    /// Records one tick of a [`crate::clock::PeriodicTimer`] and the time its work took.
    /// Deadlines the timer skipped count as overruns.
    #[inline]
    pub fn record(&mut self, tick: &Tick, compute_ns: i64) {
        self.record_values(tick.lateness_ns, compute_ns, tick.missed);
    }

    /// Records one tick from raw values; `missed_deadlines` adds to the overruns.
    #[inline]
    pub fn record_values(&mut self, lateness_ns: i64, compute_ns: i64, missed_deadlines: u64) {
        self.ticks += 1;
        self.overruns += missed_deadlines;
        self.lateness.record(lateness_ns);
        self.compute.record(compute_ns);
    }

    /// Loop name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Ticks since start.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Missed deadlines since start.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Wake-up lateness, ns.
    pub fn lateness(&self) -> &WindowedHistogram {
        &self.lateness
    }

    /// Compute time per tick, ns.
    pub fn compute(&self) -> &WindowedHistogram {
        &self.compute
    }

    /// The interval's statistics as published; starts a new interval.
    pub fn snapshot(&mut self) -> LoopStatV1 {
        let l = self.lateness.window();
        let c = self.compute.window();
        let mut s = LoopStatV1 {
            ticks: self.ticks,
            overruns: self.overruns,
            lateness_p50_ns: l.value_at_quantile(0.5),
            lateness_p99_ns: l.value_at_quantile(0.99),
            lateness_p999_ns: l.value_at_quantile(0.999),
            lateness_max_ns: l.max(),
            compute_p50_ns: c.value_at_quantile(0.5),
            compute_p99_ns: c.value_at_quantile(0.99),
            compute_max_ns: c.max(),
            ..LoopStatV1::default()
        };
        s.set_name(&self.name);
        self.lateness.end_window();
        self.compute.end_window();
        s
    }
}

/// A port ([`Pub`] or [`crate::bus::Sub`]) whose statistics go into the health report.
pub trait PortStats {
    /// Topic name without the bus prefix.
    fn topic(&self) -> &str;
    /// The statistics of the interval ending at `now_ns`; starts a new interval.
    fn snapshot(&mut self, now_ns: i64) -> TopicStatV1;
    /// Calls `f(metric, histogram)` for every since-start histogram (after folding in the
    /// current interval).
    fn for_each_histogram(&mut self, f: &mut dyn FnMut(&str, &Histogram<u64>));
}

/// Settings of a [`HealthReporter`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HealthConfig {
    /// Report period, ns (1 s in the architecture).
    pub period_ns: i64,
    /// Directory for the shutdown histogram log; `None` = write none.
    pub log_dir: Option<PathBuf>,
}

impl Default for HealthConfig {
    fn default() -> Self {
        Self {
            period_ns: NS_PER_S,
            log_dir: None,
        }
    }
}

/// Failures of [`HealthReporter::finish`] writing the histogram log.
#[derive(Debug, thiserror::Error)]
pub enum HealthLogError {
    /// Creating or writing the file failed.
    #[error("histogram log {}: {source}", path.display())]
    Io {
        /// The log file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Encoding a histogram failed.
    #[error("histogram log {}: encoding {tag} failed: {detail}", path.display())]
    Encode {
        /// The log file.
        path: PathBuf,
        /// The histogram's tag.
        tag: String,
        /// The encoder's message.
        detail: String,
    },
}

/// Publishes `health/<service>` once per period and writes the histogram log on shutdown.
/// Call [`HealthReporter::tick`] every loop iteration.
#[derive(Debug)]
pub struct HealthReporter {
    service: String,
    publisher: Pub<HealthV1>,
    config: HealthConfig,
    start_ns: i64,
    start_wall: SystemTime,
    next_report_ns: i64,
    state: ServiceState,
    errors: u64,
    warnings: u64,
    counters: [u64; 4],
    restarts: u32,
    pid: u32,
    statm: Option<File>,
    page_kb: u64,
    publish_errors: u64,
}

impl HealthReporter {
    /// A reporter for the bus's service; the first report is due at `now_ns`. Reads the
    /// restart count from [`RESTARTS_ENV`] (0 if unset).
    pub fn new(bus: &Bus, config: HealthConfig, now_ns: i64) -> Result<Self, PortError> {
        assert!(config.period_ns > 0, "health period must be positive");
        let service = bus.service().to_owned();
        let publisher = bus.publisher::<HealthV1>(&health_topic(&service), HEALTH_QOS)?;
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        Ok(Self {
            service,
            publisher,
            config,
            start_ns: now_ns,
            start_wall: SystemTime::now(),
            next_report_ns: now_ns,
            state: ServiceState::Starting,
            errors: 0,
            warnings: 0,
            counters: [0; 4],
            restarts: std::env::var(RESTARTS_ENV)
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0),
            pid: std::process::id(),
            statm: File::open("/proc/self/statm").ok(),
            page_kb: u64::try_from(page).unwrap_or(4096) / 1024,
            publish_errors: 0,
        })
    }

    /// Sets the state reported from now on.
    pub fn set_state(&mut self, state: ServiceState) {
        self.state = state;
    }

    /// Counts one error.
    pub fn count_error(&mut self) {
        self.errors += 1;
    }

    /// Counts one warning.
    pub fn count_warning(&mut self) {
        self.warnings += 1;
    }

    /// The four service-specific counters.
    pub fn counters_mut(&mut self) -> &mut [u64; 4] {
        &mut self.counters
    }

    /// Overrides the restart count.
    pub fn set_restarts(&mut self, restarts: u32) {
        self.restarts = restarts;
    }

    /// Health samples that could not be published.
    pub fn publish_errors(&self) -> u64 {
        self.publish_errors
    }

    /// Call every loop iteration: publishes a report when one is due (returns `true` then),
    /// and otherwise only connects new health subscribers. Allocates nothing but the publish's
    /// iceoryx2 loan block.
    pub fn tick(
        &mut self,
        now_ns: i64,
        loops: &mut [&mut LoopStats],
        ports: &mut [&mut dyn PortStats],
    ) -> Result<bool, PublishError> {
        if now_ns < self.next_report_ns {
            self.publisher.update_connections()?;
            return Ok(false);
        }
        // Skip reports that are long overdue instead of publishing a burst.
        let periods = (now_ns - self.next_report_ns) / self.config.period_ns + 1;
        self.next_report_ns += periods * self.config.period_ns;
        self.publish_now(now_ns, loops, ports)?;
        Ok(true)
    }

    /// Publishes a report now, ending the current statistics interval.
    pub fn publish_now(
        &mut self,
        now_ns: i64,
        loops: &mut [&mut LoopStats],
        ports: &mut [&mut dyn PortStats],
    ) -> Result<(), PublishError> {
        let mut h = HealthV1 {
            uptime_ns: u64::try_from(now_ns - self.start_ns).unwrap_or(0),
            rss_kb: self.rss_kb(),
            errors: self.errors,
            warnings: self.warnings,
            counters: self.counters,
            pid: self.pid,
            restarts: self.restarts,
            state: self.state as u8,
            ..HealthV1::default()
        };
        h.set_service(&self.service);
        for (slot, l) in h.loops.iter_mut().zip(loops.iter_mut()) {
            *slot = l.snapshot();
        }
        h.loop_count = u8::try_from(loops.len().min(HEALTH_MAX_LOOPS)).unwrap_or(0);
        for (slot, p) in h.topics.iter_mut().zip(ports.iter_mut()) {
            *slot = p.snapshot(now_ns);
        }
        h.topic_count = u8::try_from(ports.len().min(HEALTH_MAX_TOPICS)).unwrap_or(0);
        self.publisher
            .publish(h, now_ns)
            .map(|_| ())
            .inspect_err(|_| {
                self.publish_errors += 1;
            })
    }

    /// Resident set size from `/proc/self/statm`, KiB (0 if unreadable). No allocation: the
    /// file stays open and is read into a stack buffer.
    fn rss_kb(&self) -> u64 {
        let Some(f) = &self.statm else { return 0 };
        let mut buf = [0u8; 128];
        let Ok(n) = f.read_at(&mut buf, 0) else {
            return 0;
        };
        // "size resident shared ..." in pages.
        let mut fields = buf[..n].split(|&b| b == b' ');
        let resident = fields.nth(1).unwrap_or_default();
        let pages = resident
            .iter()
            .take_while(|b| b.is_ascii_digit())
            .fold(0u64, |acc, &b| acc * 10 + u64::from(b - b'0'));
        pages * self.page_kb
    }

    /// Ends the service's health: publishes a last report with state `Stopping` and, if a
    /// log directory is configured, writes every histogram since start to
    /// `{log_dir}/{service}-{pid}.hlog`, returning its path.
    pub fn finish(
        mut self,
        now_ns: i64,
        loops: &mut [&mut LoopStats],
        ports: &mut [&mut dyn PortStats],
    ) -> Result<Option<PathBuf>, HealthLogError> {
        self.state = ServiceState::Stopping;
        // The last report is best effort: the log below is what must not be lost.
        let _ = self.publish_now(now_ns, loops, ports);
        let Some(dir) = self.config.log_dir.clone() else {
            return Ok(None);
        };
        let path = dir.join(format!("{}-{}.hlog", self.service, self.pid));
        self.write_log(&path, now_ns, loops, ports)?;
        Ok(Some(path))
    }

    fn write_log(
        &self,
        path: &Path,
        now_ns: i64,
        loops: &mut [&mut LoopStats],
        ports: &mut [&mut dyn PortStats],
    ) -> Result<(), HealthLogError> {
        let io = |source| HealthLogError::Io {
            path: path.to_path_buf(),
            source,
        };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let mut out = BufWriter::new(File::create(path).map_err(io)?);
        let mut serializer = V2DeflateSerializer::new();
        let duration = Duration::from_nanos(u64::try_from(now_ns - self.start_ns).unwrap_or(0));

        // Collect (tag, histogram) first: the visitor API lends each histogram only briefly.
        let mut entries: Vec<(String, Histogram<u64>)> = Vec::new();
        for l in loops.iter_mut() {
            l.lateness.end_window();
            l.compute.end_window();
            entries.push((
                format!("loop:{}:lateness", l.name),
                l.lateness.total().clone(),
            ));
            entries.push((
                format!("loop:{}:compute", l.name),
                l.compute.total().clone(),
            ));
        }
        for p in ports.iter_mut() {
            let topic = p.topic().to_owned();
            p.for_each_histogram(&mut |metric, h| {
                entries.push((format!("{topic}:{metric}"), h.clone()));
            });
        }

        {
            let mut log = IntervalLogWriterBuilder::new()
                .add_comment(&format!(
                    "yonder service={} pid={} unit=ns monotonic_start_ns={}",
                    self.service, self.pid, self.start_ns
                ))
                .with_start_time(self.start_wall)
                .begin_log_with(&mut out, &mut serializer)
                .map_err(io)?;
            for (tag, h) in &entries {
                // Tags may not contain spaces or commas; names here never do, but a service
                // name from a config file might.
                let clean: String = tag
                    .chars()
                    .map(|c| if c == ' ' || c == ',' { '_' } else { c })
                    .collect();
                log.write_histogram(h, Duration::ZERO, duration, Tag::new(&clean))
                    .map_err(|e| HealthLogError::Encode {
                        path: path.to_path_buf(),
                        tag: clean.clone(),
                        detail: e.to_string(),
                    })?;
            }
        }
        out.flush().map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::BusConfig;
    use crate::clock::monotonic_ns;
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    use ipc_types::{ROLE_PUBLISHER, ROLE_SUBSCRIBER, VISION_POSE_TOPIC, VisionPoseV1};

    #[test]
    fn rate_mhz_is_events_per_second_times_1000() {
        assert_eq!(rate_mhz(30, NS_PER_S), 30_000);
        assert_eq!(rate_mhz(1, 2 * NS_PER_S), 500);
        assert_eq!(rate_mhz(5, 0), 0);
        assert_eq!(rate_mhz(5, -1), 0);
    }

    #[test]
    fn windowed_histogram_window_resets_total_accumulates() {
        let mut w = WindowedHistogram::new();
        w.record(100);
        w.record(-5);
        w.record(i64::MAX);
        assert_eq!(w.window().len(), 3);
        assert_eq!(w.window().min(), 0);
        assert!(w.window().max() >= HIST_HIGH_NS);
        w.end_window();
        assert_eq!(w.window().len(), 0);
        assert_eq!(w.total().len(), 3);
        w.record(7);
        w.end_window();
        assert_eq!(w.total().len(), 4);
    }

    #[test]
    fn loop_stats_snapshot_reports_interval_percentiles() {
        let mut l = LoopStats::new("control");
        for k in 1..=100 {
            l.record_values(k * 1000, 50_000, 0);
        }
        l.record_values(0, 0, 2);
        let s = l.snapshot();
        assert_eq!(s.name(), "control");
        assert_eq!((s.ticks, s.overruns), (101, 2));
        assert!(
            (49_000..=51_000).contains(&s.lateness_p50_ns),
            "{}",
            s.lateness_p50_ns
        );
        assert!((99_000..=100_100).contains(&s.lateness_max_ns));
        assert!((49_900..=50_100).contains(&s.compute_p50_ns));
        // The next interval starts empty.
        let s2 = l.snapshot();
        assert_eq!(s2.lateness_max_ns, 0);
        assert_eq!(s2.ticks, 101);
    }

    #[test]
    fn reporter_publishes_once_per_period_and_logs_on_finish() {
        let cfg = BusConfig::isolated("hr");
        let dir = cfg.root_path.with_extension("logs");
        {
            let bus = Bus::open("reporter", &cfg).unwrap();
            let mut pose_pub = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
            let mut pose_sub = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
            let mut health_sub = bus
                .subscriber::<HealthV1>(&health_topic("reporter"), HEALTH_QOS)
                .unwrap();
            let mut lp = LoopStats::new("main");
            let t0 = monotonic_ns();
            let mut r = HealthReporter::new(
                &bus,
                HealthConfig {
                    period_ns: 1_000_000_000,
                    log_dir: Some(dir.clone()),
                },
                t0,
            )
            .unwrap();
            r.set_state(ServiceState::Running);
            r.count_error();
            r.counters_mut()[2] = 9;
            for k in 0..10 {
                pose_pub.publish(VisionPoseV1::default(), t0).unwrap();
                pose_sub.latest(monotonic_ns());
                lp.record_values(1000 + k, 2000, 0);
            }
            // Due at t0: publishes; not again before t0 + 1 s; again at t0 + 1 s.
            assert!(
                r.tick(t0, &mut [&mut lp], &mut [&mut pose_sub, &mut pose_pub])
                    .unwrap()
            );
            assert!(
                !r.tick(t0 + 999_999_999, &mut [&mut lp], &mut [&mut pose_sub])
                    .unwrap()
            );
            let h = health_sub.latest(monotonic_ns()).unwrap();
            assert_eq!(h.service(), "reporter");
            assert_eq!(h.state(), Some(ServiceState::Running));
            assert_eq!(h.pid, std::process::id());
            assert_eq!((h.errors, h.counters[2]), (1, 9));
            assert!(h.rss_kb > 1000, "rss {} KiB", h.rss_kb);
            assert_eq!(h.loops().len(), 1);
            assert_eq!(h.loops()[0].name(), "main");
            assert_eq!(h.loops()[0].ticks, 10);
            let topics = h.topics();
            assert_eq!(topics.len(), 2);
            assert_eq!(topics[0].topic(), "vision/pose");
            assert_eq!(topics[0].role, ROLE_SUBSCRIBER);
            assert_eq!(topics[0].count, 10);
            assert!(topics[0].latency_max_ns > 0);
            assert_eq!(topics[1].role, ROLE_PUBLISHER);
            assert_eq!(topics[1].count, 10);
            assert!(r.tick(t0 + 1_000_000_000, &mut [&mut lp], &mut []).unwrap());
            // Three periods late: one report, not three.
            assert!(r.tick(t0 + 4_500_000_000, &mut [&mut lp], &mut []).unwrap());
            assert!(!r.tick(t0 + 4_900_000_000, &mut [&mut lp], &mut []).unwrap());
            let mut reports = 0;
            health_sub.drain(monotonic_ns(), |_| reports += 1);
            assert_eq!(reports, 2);

            let path = r
                .finish(t0 + 5_000_000_000, &mut [&mut lp], &mut [&mut pose_sub])
                .unwrap()
                .unwrap();
            let last = health_sub.latest(monotonic_ns()).unwrap();
            assert_eq!(last.state(), Some(ServiceState::Stopping));

            let text = std::fs::read(&path).unwrap();
            let mut tags = Vec::new();
            for entry in IntervalLogIterator::new(&text) {
                if let Ok(LogEntry::Interval(ih)) = entry {
                    let tag = ih.tag().map(|t| t.as_str().to_owned()).unwrap();
                    let bytes = base64_decode(ih.encoded_histogram());
                    let h: Histogram<u64> =
                        Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                    tags.push((tag, h.len()));
                    assert_eq!(ih.duration(), Duration::from_secs(5));
                }
            }
            assert_eq!(
                tags,
                vec![
                    ("loop:main:lateness".to_owned(), 10),
                    ("loop:main:compute".to_owned(), 10),
                    ("vision/pose:latency".to_owned(), 10),
                    ("vision/pose:age".to_owned(), 10),
                ]
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
        cfg.remove_domain().unwrap();
        assert!(crate::bus::shm_entries(&cfg.file_prefix()).is_empty());
    }

    /// Minimal standard base64 decoder, so the test needs no extra crate.
    fn base64_decode(s: &str) -> Vec<u8> {
        let val = |c: u8| match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("bad base64 {c}"),
        };
        let bytes: Vec<u8> = s.bytes().filter(|&c| c != b'=').collect();
        let mut out = Vec::new();
        for chunk in bytes.chunks(4) {
            let mut acc = 0u32;
            for (i, &c) in chunk.iter().enumerate() {
                acc |= u32::from(val(c)) << (18 - 6 * i);
            }
            let n = chunk.len() * 6 / 8;
            out.extend_from_slice(&acc.to_be_bytes()[1..1 + n]);
        }
        out
    }
}
