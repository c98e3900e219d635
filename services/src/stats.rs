//! `yonder stats`: the live view of a running stack, from the `health/<service>` reports
//! every service publishes (and `link/state` when a gateway runs): per topic and port the
//! rate, latency and data-age percentiles and losses; per loop the wake-up lateness, compute
//! time and overruns; per service pid, state, uptime, restarts, resident memory, errors,
//! warnings and the service's own named counters (acquisition's bad frames, timeouts,
//! reconnects and bytes, for example). Like
//! `ros2 topic hz` or `iox2 service hz`, for every topic at once.
//!
//! `--once --json` prints one JSON object (the field names are a contract for scripts and
//! tests) after every configured service reported, or after a bounded wait, listing the
//! missing ones.
//!
//! The report is built by pure functions ([`build_report`], [`render_json`],
//! [`render_table`]) from `HealthV1` values, so it is tested without a bus.
//!
//! This module must never publish anything: it is a pure observer of the bus.

use crate::bus::{Bus, Sub};
use crate::clock::monotonic_ns;
use crate::shutdown::Shutdown;
use anyhow::Context;
use iceoryx2::prelude::*;
use ipc_types::{
    HEALTH_QOS, HealthV1, LINK_STATE_TOPIC, LinkStateV2, ROLE_PUBLISHER, ROLE_SUBSCRIBER,
    ServiceState, health_topic, stamp_i64,
};
use rt_config::{ServiceKind, StackConfig};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Shortest wait of `--once` for every service's report (see [`once_timeout_ns`]).
pub const ONCE_MIN_WAIT_MS: u64 = 3000;

/// How often the bus is drained between two refreshes.
const DRAIN_EVERY: Duration = Duration::from_millis(20);

/// `yonder stats` arguments.
#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    /// The stack configuration file.
    #[arg(long)]
    pub config: PathBuf,
    /// Print one report and exit (after every service reported, or a bounded wait).
    #[arg(long)]
    pub once: bool,
    /// JSON instead of a table (one object per refresh).
    #[arg(long)]
    pub json: bool,
    /// Refresh period of the live view (ms).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(50..=60_000))]
    pub interval_ms: u64,
}

/// One topic port of one service.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopicRow {
    /// Topic name without the bus prefix.
    pub name: String,
    /// The service that owns the port.
    pub service: String,
    /// `subscriber` or `publisher`.
    pub role: &'static str,
    /// Samples per second over the service's last health interval.
    pub rate_hz: f64,
    /// Publish → receive latency p50 (subscribers; 0 for publishers), ns.
    pub latency_ns_p50: u64,
    /// Latency p99, ns.
    pub latency_ns_p99: u64,
    /// Latency p99.9, ns.
    pub latency_ns_p999: u64,
    /// Latency maximum, ns.
    pub latency_ns_max: u64,
    /// Data age (receive − origin) p50, ns.
    pub age_ns_p50: u64,
    /// Data age p99, ns.
    pub age_ns_p99: u64,
    /// Samples lost since the service started.
    pub lost: u64,
    /// Sequence gaps since the service started.
    pub gaps: u64,
}

/// One periodic loop of one service.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopRow {
    /// Loop name.
    pub name: String,
    /// The service that runs it.
    pub service: String,
    /// Wake-up lateness p50 over the last interval, ns.
    pub lateness_ns_p50: u64,
    /// Lateness p99, ns.
    pub lateness_ns_p99: u64,
    /// Lateness maximum, ns.
    pub lateness_ns_max: u64,
    /// Compute time p99, ns.
    pub compute_ns_p99: u64,
    /// Compute time maximum, ns.
    pub compute_ns_max: u64,
    /// Missed deadlines since start.
    pub overruns: u64,
    /// Ticks since start.
    pub ticks: u64,
}

/// One service's liveness.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ServiceRow {
    /// Service name.
    pub name: String,
    /// Process id.
    pub pid: u32,
    /// `starting`, `running`, `degraded`, `stopping`, `stale` (no report for three health
    /// periods) or `unknown`.
    pub state: &'static str,
    /// Time since the service started, s.
    pub uptime_s: f64,
    /// Restarts counted by the launcher.
    pub restarts: u32,
    /// Resident set size, KiB.
    pub rss_kb: u64,
    /// Errors the service counted since start.
    pub errors: u64,
    /// Warnings the service counted since start.
    pub warnings: u64,
    /// The service's own counters by name (`crate::run::counter_names`), e.g. acquisition's
    /// `bad_frames`, `timeouts`, `reconnects`, `bytes_read`.
    pub counters: BTreeMap<&'static str, u64>,
}

/// The gateway's view of the internet link.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinkRow {
    /// The link is up.
    pub up: bool,
    /// Round-trip time p50, ns.
    pub rtt_ns_p50: u64,
    /// Last round-trip time, ns.
    pub rtt_ns_last: u64,
    /// Operator clock − robot clock, ns.
    pub clock_offset_ns: i64,
    /// Loss over the recent window, parts per million.
    pub loss_ppm: u32,
    /// Datagrams out of order since start.
    pub reordered: u64,
    /// Datagrams dropped since start (all reasons, the kernel's included).
    pub dropped: u64,
    /// The same by reason: every `link::DropReason` by its name (`auth-failed`,
    /// `unknown-session`, `wrong-address`, `bad-mac1`, `under-load`, …, zeros included), and
    /// `queue-full` for what the kernel dropped at the socket. A flood shows here.
    pub dropped_by_reason: std::collections::BTreeMap<String, u64>,
    /// Handshakes completed (rekeys included).
    pub handshakes: u64,
    /// Cookie replies sent (the gateway was under load).
    pub cookie_replies: u64,
    /// The operators connected: who, from where, since when, and who drives.
    pub operators: Vec<OperatorRow>,
}

/// One connected operator.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OperatorRow {
    /// Its name on `[gateway] operators`.
    pub name: String,
    /// The address its session is bound to.
    pub address: String,
    /// Its public key's fingerprint.
    pub fingerprint: String,
    /// How long its run has been connected (s).
    pub connected_s: f64,
    /// Since its last authentic datagram (s).
    pub last_heard_s: f64,
    /// It drives the robot.
    pub driving: bool,
    /// Authentic datagrams accepted from it.
    pub accepted: u64,
    /// Best clock-sync round trip (ns; 0: none yet).
    pub rtt_ns: u64,
}

fn link_row(l: &LinkStateV2, now_ns: i64) -> LinkRow {
    let mut by_reason = std::collections::BTreeMap::new();
    for (i, n) in l.dropped.iter().enumerate() {
        if let Some(r) = crate::link::DropReason::from_index(i) {
            by_reason.insert(r.name().to_owned(), *n);
        }
    }
    by_reason.insert("queue-full".to_owned(), l.queue_full);
    let since = |t: u64| (now_ns.saturating_sub(stamp_i64(t))).max(0) as f64 / 1e9;
    let operators = l.peers[..usize::from(l.peer_count).min(ipc_types::LINK_MAX_PEERS)]
        .iter()
        .map(|p| {
            let ip = std::net::Ipv6Addr::from(p.addr_ip);
            let ip = match ip.to_ipv4_mapped() {
                Some(v4) => std::net::IpAddr::V4(v4),
                None => std::net::IpAddr::V6(ip),
            };
            OperatorRow {
                name: p.name().to_owned(),
                address: std::net::SocketAddr::new(ip, p.addr_port).to_string(),
                fingerprint: crate::link::keys::to_hex(&p.fingerprint),
                connected_s: since(p.connected_since_ns),
                last_heard_s: since(p.last_rx_ns),
                driving: p.driving != 0,
                accepted: p.accepted,
                rtt_ns: p.rtt_ns,
            }
        })
        .collect();
    LinkRow {
        up: l.up != 0,
        rtt_ns_p50: l.rtt_p50_ns,
        rtt_ns_last: l.rtt_last_ns,
        clock_offset_ns: l.clock_offset_ns,
        loss_ppm: l.loss_ppm,
        reordered: l.reordered,
        dropped: l.dropped.iter().sum::<u64>() + l.queue_full,
        dropped_by_reason: by_reason,
        handshakes: l.handshakes,
        cookie_replies: l.cookie_replies,
        operators,
    }
}

/// Everything `yonder stats` shows.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatsReport {
    /// Every topic port of every reporting service, services in config order.
    pub topics: Vec<TopicRow>,
    /// Every loop of every reporting service.
    pub loops: Vec<LoopRow>,
    /// Every reporting service, in config order.
    pub services: Vec<ServiceRow>,
    /// Configured services without a report.
    pub missing: Vec<String>,
    /// `link/state`, when a gateway publishes it.
    pub link: Option<LinkRow>,
}

fn state_name(h: &HealthV1) -> &'static str {
    match h.state() {
        Some(ServiceState::Starting) => "starting",
        Some(ServiceState::Running) => "running",
        Some(ServiceState::Degraded) => "degraded",
        Some(ServiceState::Stopping) => "stopping",
        None => "unknown",
    }
}

/// The report for the `configured` services, from the latest health sample of each
/// (`latest[i]` belongs to `configured[i]`; `None` = missing). A sample published more than
/// `stale_after_ns` before `now_ns` shows state `stale`.
pub fn build_report(
    configured: &[&str],
    latest: &[Option<HealthV1>],
    link: Option<&LinkStateV2>,
    now_ns: i64,
    stale_after_ns: i64,
) -> StatsReport {
    assert_eq!(configured.len(), latest.len(), "one slot per service");
    let mut r = StatsReport {
        topics: Vec::new(),
        loops: Vec::new(),
        services: Vec::new(),
        missing: Vec::new(),
        link: link.map(|l| link_row(l, now_ns)),
    };
    for (name, h) in configured.iter().zip(latest) {
        let Some(h) = h else {
            r.missing.push((*name).to_owned());
            continue;
        };
        let age_ns = now_ns.saturating_sub(stamp_i64(h.header.publish_ns));
        r.services.push(ServiceRow {
            name: (*name).to_owned(),
            pid: h.pid,
            state: if age_ns > stale_after_ns {
                "stale"
            } else {
                state_name(h)
            },
            uptime_s: h.uptime_ns as f64 / 1e9,
            restarts: h.restarts,
            rss_kb: h.rss_kb,
            errors: h.errors,
            warnings: h.warnings,
            counters: named_counters(name, &h.counters),
        });
        for t in h.topics() {
            let role = match t.role {
                ROLE_SUBSCRIBER => "subscriber",
                ROLE_PUBLISHER => "publisher",
                _ => continue,
            };
            r.topics.push(TopicRow {
                name: t.topic().to_owned(),
                service: (*name).to_owned(),
                role,
                rate_hz: t.rate_mhz as f64 / 1000.0,
                latency_ns_p50: t.latency_p50_ns,
                latency_ns_p99: t.latency_p99_ns,
                latency_ns_p999: t.latency_p999_ns,
                latency_ns_max: t.latency_max_ns,
                age_ns_p50: t.age_p50_ns,
                age_ns_p99: t.age_p99_ns,
                lost: t.lost,
                gaps: t.gaps,
            });
        }
        for l in h.loops() {
            r.loops.push(LoopRow {
                name: l.name().to_owned(),
                service: (*name).to_owned(),
                lateness_ns_p50: l.lateness_p50_ns,
                lateness_ns_p99: l.lateness_p99_ns,
                lateness_ns_max: l.lateness_max_ns,
                compute_ns_p99: l.compute_p99_ns,
                compute_ns_max: l.compute_max_ns,
                overruns: l.overruns,
                ticks: l.ticks,
            });
        }
    }
    r
}

/// `counters` under the names `service` gives them; unnamed slots are left out, and a service
/// this build does not know shows `counter0` … `counter3`.
fn named_counters(service: &str, counters: &[u64; 4]) -> BTreeMap<&'static str, u64> {
    const ANON: [&str; 4] = ["counter0", "counter1", "counter2", "counter3"];
    let names = service
        .parse::<ServiceKind>()
        .map_or(ANON, crate::run::counter_names);
    names
        .iter()
        .zip(counters)
        .filter(|(n, _)| !n.is_empty())
        .map(|(n, v)| (*n, *v))
        .collect()
}

/// The report as one line of JSON.
pub fn render_json(r: &StatsReport) -> String {
    // Only strings, numbers and booleans: serialisation cannot fail.
    serde_json::to_string(r).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}

/// A duration in ns, human-readable (`850 ns`, `12.3 µs`, `4.56 ms`, `1.23 s`).
pub fn human_ns(ns: u64) -> String {
    let f = ns as f64;
    if ns < 1_000 {
        format!("{ns} ns")
    } else if ns < 1_000_000 {
        format!("{:.1} µs", f / 1e3)
    } else if ns < 1_000_000_000 {
        format!("{:.2} ms", f / 1e6)
    } else {
        format!("{:.2} s", f / 1e9)
    }
}

/// Lays out rows under a header: the first `left` columns left-aligned, the rest right.
fn table(out: &mut String, header: &[&str], rows: &[Vec<String>], left: usize) {
    let mut width: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in rows {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let mut line = |cells: &mut dyn Iterator<Item = &str>| {
        let mut s = String::new();
        for (i, (cell, w)) in cells.zip(&width).enumerate() {
            if i > 0 {
                s.push_str("  ");
            }
            let pad = w.saturating_sub(cell.chars().count());
            if i < left {
                s.push_str(cell);
                s.extend(std::iter::repeat_n(' ', pad));
            } else {
                s.extend(std::iter::repeat_n(' ', pad));
                s.push_str(cell);
            }
        }
        out.push_str(s.trim_end());
        out.push('\n');
    };
    line(&mut header.iter().copied());
    for row in rows {
        line(&mut row.iter().map(String::as_str));
    }
}

/// The report as aligned tables: services, topics, loops, link.
pub fn render_table(r: &StatsReport) -> String {
    let mut out = String::new();
    let rows: Vec<Vec<String>> = r
        .services
        .iter()
        .map(|s| {
            vec![
                s.name.clone(),
                s.pid.to_string(),
                s.state.to_owned(),
                format!("{:.1} s", s.uptime_s),
                s.restarts.to_string(),
                format!("{:.1} MiB", s.rss_kb as f64 / 1024.0),
            ]
        })
        .collect();
    table(
        &mut out,
        &["SERVICE", "PID", "STATE", "UPTIME", "RESTARTS", "RSS"],
        &rows,
        3,
    );
    for s in &r.services {
        let mut line = format!("  {}: errors {}, warnings {}", s.name, s.errors, s.warnings);
        for (k, v) in &s.counters {
            line.push_str(&format!(", {k} {v}"));
        }
        out.push_str(&line);
        out.push('\n');
    }
    if !r.missing.is_empty() {
        out.push_str(&format!("missing: {}\n", r.missing.join(", ")));
    }

    out.push('\n');
    let rows: Vec<Vec<String>> = r
        .topics
        .iter()
        .map(|t| {
            let sub = t.role == "subscriber";
            let ns = |v: u64| if sub { human_ns(v) } else { "-".to_owned() };
            vec![
                t.name.clone(),
                t.service.clone(),
                if sub { "sub" } else { "pub" }.to_owned(),
                format!("{:.1} Hz", t.rate_hz),
                ns(t.latency_ns_p50),
                ns(t.latency_ns_p99),
                ns(t.latency_ns_p999),
                ns(t.latency_ns_max),
                ns(t.age_ns_p50),
                ns(t.age_ns_p99),
                t.lost.to_string(),
                t.gaps.to_string(),
            ]
        })
        .collect();
    table(
        &mut out,
        &[
            "TOPIC", "SERVICE", "ROLE", "RATE", "LAT p50", "p99", "p99.9", "max", "AGE p50", "p99",
            "LOST", "GAPS",
        ],
        &rows,
        3,
    );

    out.push('\n');
    let rows: Vec<Vec<String>> = r
        .loops
        .iter()
        .map(|l| {
            vec![
                l.name.clone(),
                l.service.clone(),
                human_ns(l.lateness_ns_p50),
                human_ns(l.lateness_ns_p99),
                human_ns(l.lateness_ns_max),
                human_ns(l.compute_ns_p99),
                human_ns(l.compute_ns_max),
                l.overruns.to_string(),
                l.ticks.to_string(),
            ]
        })
        .collect();
    table(
        &mut out,
        &[
            "LOOP",
            "SERVICE",
            "LATE p50",
            "p99",
            "max",
            "COMPUTE p99",
            "max",
            "OVERRUNS",
            "TICKS",
        ],
        &rows,
        2,
    );

    if let Some(l) = &r.link {
        out.push_str(&format!(
            "\nlink {}: rtt p50 {}, last {}, clock offset {} ns, loss {} ppm, reordered {}, \
             dropped {}, handshakes {}, cookie replies {}\n",
            if l.up { "up" } else { "DOWN" },
            human_ns(l.rtt_ns_p50),
            human_ns(l.rtt_ns_last),
            l.clock_offset_ns,
            l.loss_ppm,
            l.reordered,
            l.dropped,
            l.handshakes,
            l.cookie_replies
        ));
        let flood: Vec<String> = l
            .dropped_by_reason
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(r, n)| format!("{r} {n}"))
            .collect();
        if !flood.is_empty() {
            out.push_str(&format!("dropped by reason: {}\n", flood.join(", ")));
        }
        if l.operators.is_empty() {
            out.push_str("no operator connected\n");
        } else {
            let rows: Vec<Vec<String>> = l
                .operators
                .iter()
                .map(|o| {
                    vec![
                        o.name.clone(),
                        if o.driving { "drives" } else { "-" }.to_owned(),
                        o.address.clone(),
                        format!("{:.1} s", o.connected_s),
                        format!("{:.1} s ago", o.last_heard_s),
                        if o.rtt_ns > 0 {
                            human_ns(o.rtt_ns)
                        } else {
                            "-".into()
                        },
                        o.fingerprint.clone(),
                    ]
                })
                .collect();
            table(
                &mut out,
                &[
                    "OPERATOR",
                    "DRIVES",
                    "ADDRESS",
                    "CONNECTED",
                    "HEARD",
                    "RTT",
                    "FINGERPRINT",
                ],
                &rows,
                3,
            );
        }
    }
    out
}

/// How long `--once` waits for every service: [`ONCE_MIN_WAIT_MS`], or two health periods
/// if that is longer (a service reports at least once per period).
pub fn once_timeout_ns(health_period_ns: i64) -> i64 {
    (ONCE_MIN_WAIT_MS as i64 * 1_000_000).max(health_period_ns.saturating_mul(2))
}

/// The bus side of `yonder stats`: one health subscriber per configured service and, once
/// the topic exists, a `link/state` subscriber; keeps the latest sample of each.
struct Observer {
    bus: Bus,
    names: Vec<String>,
    health: Vec<Option<Sub<HealthV1>>>,
    latest: Vec<Option<HealthV1>>,
    link_sub: Option<Sub<LinkStateV2>>,
    link: Option<LinkStateV2>,
}

impl Observer {
    fn open(cfg: &StackConfig) -> anyhow::Result<Self> {
        let bus_cfg = crate::stack::bus_config(cfg);
        let bus = Bus::open(&format!("stats-{}", std::process::id()), &bus_cfg)
            .with_context(|| format!("{}: opening the bus", cfg.source().display()))?;
        let names: Vec<String> = cfg.services().iter().map(|s| s.name().to_owned()).collect();
        let mut health = Vec::with_capacity(names.len());
        for name in &names {
            // open_or_create: a service that is not running yet is simply silent.
            match bus.subscriber::<HealthV1>(&health_topic(name), HEALTH_QOS) {
                Ok(s) => health.push(Some(s)),
                Err(e) => {
                    tracing::warn!("{name}: not observed: {e}");
                    health.push(None);
                }
            }
        }
        Ok(Self {
            bus,
            latest: vec![None; names.len()],
            names,
            health,
            link_sub: None,
            link: None,
        })
    }

    /// Subscribes to `link/state` if a gateway created it; never creates it.
    fn discover_link(&mut self) {
        if self.link_sub.is_some() {
            return;
        }
        let full = self.bus.config().service_name(LINK_STATE_TOPIC.name);
        let Ok(name) = ServiceName::new(&full) else {
            return;
        };
        let exists = <ipc::Service as iceoryx2::service::Service>::does_exist(
            &name,
            self.bus.iceoryx_config(),
            MessagingPattern::PublishSubscribe,
        )
        .unwrap_or(false);
        if exists {
            self.link_sub = self.bus.subscriber_on(LINK_STATE_TOPIC).ok();
        }
    }

    fn drain(&mut self) {
        let now = monotonic_ns();
        for (sub, slot) in self.health.iter_mut().zip(self.latest.iter_mut()) {
            if let Some(h) = sub.as_mut().and_then(|s| s.latest(now)) {
                *slot = Some(h);
            }
        }
        if let Some(l) = self.link_sub.as_mut().and_then(|s| s.latest(now)) {
            self.link = Some(l);
        }
    }

    fn all_reported(&self) -> bool {
        self.latest.iter().all(Option::is_some)
    }

    fn report(&self, stale_after_ns: i64) -> StatsReport {
        let names: Vec<&str> = self.names.iter().map(String::as_str).collect();
        build_report(
            &names,
            &self.latest,
            self.link.as_ref(),
            monotonic_ns(),
            stale_after_ns,
        )
    }
}

/// Fails, creating nothing, unless a service of the stack runs on its bus (`service`: that one).
/// For the tools that need a running stack (`yonder stats`, `yonder inject`).
pub fn require_running(
    cfg: &StackConfig,
    config: &std::path::Path,
    service: Option<ServiceKind>,
) -> anyhow::Result<()> {
    let bus = crate::stack::bus_config(cfg);
    let live = bus
        .live_nodes()
        .with_context(|| format!("{}: looking at the bus", config.display()))?;
    let runs = |kind: ServiceKind| live.iter().any(|(name, _)| name == kind.name());
    let found = match service {
        Some(kind) => runs(kind),
        None => live
            .iter()
            .any(|(name, _)| name.parse::<ServiceKind>().is_ok()),
    };
    if !found {
        anyhow::bail!(
            "{}: {} on bus {} at {}: start the stack first (`yonder launch --config {}`)",
            config.display(),
            match service {
                Some(kind) => format!("no {kind} runs"),
                None => "no service of the stack runs".to_owned(),
            },
            bus.prefix,
            bus.root_path.display(),
            config.display()
        );
    }
    Ok(())
}

/// `yonder stats`.
pub fn run(args: &StatsArgs) -> anyhow::Result<ExitCode> {
    let cfg = StackConfig::load(&args.config)?;
    // Opening the bus creates its root path and a shared-memory segment: look first, and
    // leave nothing behind when there is nothing to observe.
    require_running(&cfg, &args.config, None)?;
    let shutdown =
        Shutdown::install_signal_handlers().context("installing the shutdown handlers")?;
    let mut obs = Observer::open(&cfg)?;
    let stale_after_ns = cfg.health_period_ns().saturating_mul(3);
    let print = |r: &StatsReport, clear: bool| {
        let mut out = std::io::stdout().lock();
        let text = if args.json {
            render_json(r) + "\n"
        } else {
            render_table(r)
        };
        let head = if clear { "\x1b[2J\x1b[H" } else { "" };
        // A closed stdout (a pipe into `head`) ends the view.
        write!(out, "{head}{text}").and_then(|()| out.flush())
    };

    if args.once {
        let deadline = monotonic_ns() + once_timeout_ns(cfg.health_period_ns());
        obs.discover_link();
        // Wait for every service's health and, when a gateway runs, its link state.
        while !(obs.all_reported() && (obs.link_sub.is_none() || obs.link.is_some()))
            && monotonic_ns() < deadline
            && !shutdown.is_requested()
        {
            std::thread::sleep(DRAIN_EVERY);
            obs.discover_link();
            obs.drain();
        }
        obs.discover_link();
        obs.drain();
        let _ = print(&obs.report(stale_after_ns), false);
        return Ok(ExitCode::SUCCESS);
    }

    let clear = !args.json && std::io::stdout().is_terminal();
    let interval_ns = i64::try_from(args.interval_ms)
        .unwrap_or(i64::MAX)
        .saturating_mul(1_000_000);
    let mut next_ns = monotonic_ns();
    while !shutdown.is_requested() {
        obs.drain();
        if monotonic_ns() >= next_ns {
            next_ns += interval_ns;
            obs.discover_link();
            if print(&obs.report(stale_after_ns), clear).is_err() {
                break;
            }
        }
        std::thread::sleep(DRAIN_EVERY);
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{LoopStatV1, TopicStatV1};

    fn health(service: &str, publish_ns: u64) -> HealthV1 {
        let mut h = HealthV1 {
            uptime_ns: 12_500_000_000,
            rss_kb: 4096,
            pid: 4242,
            restarts: 2,
            state: ServiceState::Running as u8,
            loop_count: 1,
            topic_count: 2,
            errors: 1,
            counters: [7, 8, 9, 10],
            ..HealthV1::default()
        };
        h.header.publish_ns = publish_ns;
        h.set_service(service);
        h.loops[0] = LoopStatV1 {
            ticks: 240,
            overruns: 1,
            lateness_p50_ns: 50_000,
            lateness_p99_ns: 120_000,
            lateness_max_ns: 900_000,
            compute_p99_ns: 30_000,
            compute_max_ns: 45_000,
            ..LoopStatV1::default()
        };
        h.loops[0].set_name("main");
        h.topics[0] = TopicStatV1 {
            count: 360,
            rate_mhz: 30_000,
            latency_p50_ns: 4_000,
            latency_p99_ns: 9_000,
            latency_p999_ns: 20_000,
            latency_max_ns: 55_000,
            age_p50_ns: 5_000,
            age_p99_ns: 11_000,
            lost: 3,
            gaps: 1,
            role: ROLE_SUBSCRIBER,
            ..TopicStatV1::default()
        };
        h.topics[0].set_topic("vision/pose");
        h.topics[1] = TopicStatV1 {
            count: 240,
            rate_mhz: 20_000,
            role: ROLE_PUBLISHER,
            ..TopicStatV1::default()
        };
        h.topics[1].set_topic("robot/wheel_cmd");
        // A slot past topic_count must not show up.
        h.topics[2].set_topic("ghost");
        h.topics[2].role = ROLE_SUBSCRIBER;
        h
    }

    #[test]
    fn json_report_has_the_contract_fields_and_values() {
        let now = 10_000_000_000;
        let latest = [Some(health("control", now as u64 - 1_000)), None];
        let r = build_report(
            &["control", "supervisor-feed"],
            &latest,
            None,
            now,
            3_000_000_000,
        );
        let v: serde_json::Value = serde_json::from_str(&render_json(&r)).unwrap();
        assert_eq!(
            v,
            serde_json::json!({
                "topics": [
                    {"name": "vision/pose", "service": "control", "role": "subscriber",
                     "rate_hz": 30.0, "latency_ns_p50": 4000, "latency_ns_p99": 9000,
                     "latency_ns_p999": 20000, "latency_ns_max": 55000, "age_ns_p50": 5000,
                     "age_ns_p99": 11000, "lost": 3, "gaps": 1},
                    {"name": "robot/wheel_cmd", "service": "control", "role": "publisher",
                     "rate_hz": 20.0, "latency_ns_p50": 0, "latency_ns_p99": 0,
                     "latency_ns_p999": 0, "latency_ns_max": 0, "age_ns_p50": 0,
                     "age_ns_p99": 0, "lost": 0, "gaps": 0}
                ],
                "loops": [
                    {"name": "main", "service": "control", "lateness_ns_p50": 50000,
                     "lateness_ns_p99": 120000, "lateness_ns_max": 900000,
                     "compute_ns_p99": 30000, "compute_ns_max": 45000, "overruns": 1,
                     "ticks": 240}
                ],
                "services": [
                    {"name": "control", "pid": 4242, "state": "running", "uptime_s": 12.5,
                     "restarts": 2, "rss_kb": 4096, "errors": 1, "warnings": 0,
                     "counters": {}}
                ],
                "missing": ["supervisor-feed"],
                "link": null
            })
        );
    }

    #[test]
    fn old_health_sample_shows_as_stale() {
        let now = 10_000_000_000;
        let latest = [Some(health("control", 1_000_000_000))];
        let r = build_report(&["control"], &latest, None, now, 3_000_000_000);
        assert_eq!(r.services[0].state, "stale");
    }

    #[test]
    fn link_state_is_summarised() {
        let mut l = LinkStateV2 {
            rtt_p50_ns: 80_000_000,
            rtt_last_ns: 90_000_000,
            clock_offset_ns: -5,
            loss_ppm: 1200,
            reordered: 4,
            up: 1,
            ..LinkStateV2::default()
        };
        l.dropped[crate::link::DropReason::AuthFailed.index()] = 2;
        l.dropped[crate::link::DropReason::UnknownSession.index()] = 5;
        l.queue_full = 1;
        l.peer_count = 1;
        l.peers[0].set_name("alice");
        l.peers[0].addr_ip = std::net::Ipv4Addr::new(192, 0, 2, 7)
            .to_ipv6_mapped()
            .octets();
        l.peers[0].addr_port = 40_000;
        l.peers[0].connected_since_ns = 1_000_000_000;
        l.peers[0].last_rx_ns = 9_500_000_000;
        l.peers[0].driving = 1;
        let r = build_report(&[], &[], Some(&l), 10_000_000_000, 1);
        let link = r.link.clone().unwrap();
        assert!(link.up);
        assert_eq!(
            (link.dropped, link.loss_ppm, link.clock_offset_ns),
            (8, 1200, -5)
        );
        assert_eq!(link.dropped_by_reason["auth-failed"], 2);
        assert_eq!(link.dropped_by_reason["unknown-session"], 5);
        assert_eq!(link.dropped_by_reason["queue-full"], 1);
        assert_eq!(link.dropped_by_reason["replayed"], 0);
        let o = &link.operators[0];
        assert_eq!(
            (o.name.as_str(), o.address.as_str(), o.driving),
            ("alice", "192.0.2.7:40000", true)
        );
        assert_eq!((o.connected_s, o.last_heard_s), (9.0, 0.5));
        let t = render_table(&r);
        assert!(
            t.contains("link up: rtt p50 80.00 ms, last 90.00 ms"),
            "{t}"
        );
        assert!(
            t.contains("dropped by reason: auth-failed 2, queue-full 1, unknown-session 5"),
            "{t}"
        );
        assert!(
            t.lines().any(|l| l.starts_with("alice")
                && l.contains("drives")
                && l.contains("192.0.2.7:40000")),
            "{t}"
        );
    }

    #[test]
    fn table_is_aligned_and_shows_every_row() {
        let now = 10_000_000_000;
        let latest = [Some(health("control", now as u64)), None];
        let r = build_report(&["control", "plant-sim"], &latest, None, now, 3_000_000_000);
        let t = render_table(&r);
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[0].starts_with("SERVICE"), "{t}");
        assert!(lines[1].starts_with("control  4242  running"), "{t}");
        assert!(t.contains("missing: plant-sim"), "{t}");
        let topic_header = lines.iter().position(|l| l.starts_with("TOPIC")).unwrap();
        let sub = lines[topic_header + 1];
        let publ = lines[topic_header + 2];
        assert!(sub.starts_with("vision/pose "), "{t}");
        assert!(sub.contains("30.0 Hz") && sub.contains("4.0 µs") && sub.contains("55.0 µs"));
        assert!(
            publ.starts_with("robot/wheel_cmd") && publ.contains(" pub "),
            "{t}"
        );
        // Right-aligned columns end at the same place in every row.
        assert_eq!(
            lines[topic_header].len() - lines[topic_header].rfind("GAPS").unwrap(),
            4
        );
        assert_eq!(sub.chars().count(), publ.chars().count(), "{t}");
        assert!(t.contains("main"), "{t}");
        assert!(!t.contains("ghost"), "{t}");
    }

    #[test]
    fn counters_are_named_per_service() {
        let now = 10_000_000_000;
        let latest = [
            Some(health("acquisition", now as u64)),
            Some(health("plant-sim", now as u64)),
            Some(health("someday", now as u64)),
        ];
        let r = build_report(
            &["acquisition", "plant-sim", "someday"],
            &latest,
            None,
            now,
            3_000_000_000,
        );
        let v: serde_json::Value = serde_json::from_str(&render_json(&r)).unwrap();
        assert_eq!(
            v["services"][0]["counters"],
            serde_json::json!({"bad_frames": 7, "timeouts": 8, "reconnects": 9,
                               "bytes_read": 10})
        );
        assert_eq!(v["services"][1]["counters"]["collisions"], 8);
        assert_eq!(v["services"][2]["counters"]["counter3"], 10);
        let t = render_table(&r);
        assert!(
            t.contains(
                "  acquisition: errors 1, warnings 0, bad_frames 7, bytes_read 10, reconnects 9, \
                 timeouts 8"
            ),
            "{t}"
        );
    }

    #[test]
    fn human_durations_pick_a_unit() {
        assert_eq!(human_ns(850), "850 ns");
        assert_eq!(human_ns(12_345), "12.3 µs");
        assert_eq!(human_ns(4_560_000), "4.56 ms");
        assert_eq!(human_ns(1_230_000_000), "1.23 s");
    }

    #[test]
    fn once_waits_at_least_three_seconds_or_two_health_periods() {
        assert_eq!(once_timeout_ns(1_000_000_000), 3_000_000_000);
        assert_eq!(once_timeout_ns(5_000_000_000), 10_000_000_000);
    }
}
