//! `yonder-bench console`: what the browser console costs the operator's T-loop. One stack
//! (plant-sim, command-filter, control, supervisor-feed, gateway) and, in one run, the real
//! operator (`run_operator`, the waypoint laps of `scenarios/soak.toml`) driving it in turn:
//!
//! * without the console (the baseline);
//! * with the console and no tab;
//! * with five WebSocket clients that read every message (as a tab does);
//! * with five headless Chromium tabs on the page (when Chromium is installed), which also
//!   give the page's frame rate (`requestAnimationFrame` calls over the window);
//! * the same with the browser at nice 10, as an operator PC short of cores would run it;
//! * without the console but recording the operator's site (`--record`, an MCAP file), and
//!   recording with a Foxglove client subscribed to every channel (`--foxglove`).
//!
//! The cases alternate, round after round, so that a change of the machine's load during the
//! run spreads over all of them. Each run records the loop's own histograms: how late each step issued after iT (the
//! issue-time jitter, one sample per T = 0.4 s) and how late each loop iteration woke (one
//! sample per ≤ 2 ms sleep). The goal: the page moves the issue-time p99 by ≤ 1 ms.

use crate::e2e::{Placement, PlantSpec, stack_sections_for};
use crate::ipc::PolicyArg;
use crate::report::{Case, Goal, Report, Table};
use crate::stack::{BenchStack, StackSpec, free_udp_port, repo_path, yonder_binary};
use anyhow::Context;
use services::browser::{Browser, find_chromium};
use services::clock::MonotonicClock;
use services::operator::config::OperatorConfig;
use services::operator::{ConsoleOptions, OperatorRun, run_operator};
use services::shutdown::Shutdown;
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The goal: the page moves the operator's issue-time p99 by at most this (ms).
pub const GOAL_P99_DELTA_MS: f64 = 1.0;
/// Tabs of the loaded cases.
pub const TABS: usize = 5;
/// Shortest run with browser tabs (s).
pub const MIN_BROWSER_S: f64 = 10.0;

#[derive(Debug, clap::Args)]
pub struct ConsoleArgs {
    /// Seconds the operator drives in each case and round (default 30, or 15 with --quick).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Rounds of all cases (default 2, or 1 with --quick).
    #[arg(long)]
    pub rounds: Option<u32>,
    #[arg(long)]
    pub quick: bool,
    /// The yonder binary for the stack (default: beside this one).
    #[arg(long)]
    pub yonder: Option<PathBuf>,
    /// Only these cases, comma-separated (off, 0-tabs, 5-clients, 5-chromium,
    /// 5-chromium-nice, record, record-foxglove); the baseline `off` always runs.
    #[arg(long, value_delimiter = ',')]
    pub cases: Vec<String>,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl ConsoleArgs {
    pub fn seconds(&self) -> f64 {
        self.seconds.unwrap_or(if self.quick { 15.0 } else { 30.0 })
    }

    pub fn rounds(&self) -> u32 {
        self.rounds.unwrap_or(if self.quick { 1 } else { 2 }).max(1)
    }
}

/// The load on the console in one case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Load {
    Off,
    NoTab,
    Clients,
    Chromium,
    ChromiumNice,
    Record,
    RecordFoxglove,
}

impl Load {
    fn name(self) -> &'static str {
        match self {
            Load::Off => "no console",
            Load::NoTab => "console, 0 tabs",
            Load::Clients => "console, 5 WebSocket clients",
            Load::Chromium => "console, 5 Chromium tabs",
            Load::ChromiumNice => "console, 5 Chromium tabs at nice 10",
            Load::Record => "no console, --record",
            Load::RecordFoxglove => "no console, --record and --foxglove with 1 client",
        }
    }

    fn slug(self) -> &'static str {
        match self {
            Load::Off => "off",
            Load::NoTab => "0-tabs",
            Load::Clients => "5-clients",
            Load::Chromium => "5-chromium",
            Load::ChromiumNice => "5-chromium-nice",
            Load::Record => "record",
            Load::RecordFoxglove => "record-foxglove",
        }
    }
}

/// A Foxglove client subscribed to every channel of `addr`, reading until `stop`; returns
/// the messages it decoded.
fn foxglove_client(addr: SocketAddr, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        use tungstenite::client::IntoClientRequest;
        let Ok(mut req) = format!("ws://{addr}").into_client_request() else {
            return 0;
        };
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            tungstenite::http::HeaderValue::from_static("foxglove.websocket.v1"),
        );
        let Ok(stream) = TcpStream::connect(addr) else {
            return 0;
        };
        let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
        let Ok((mut ws, _)) = tungstenite::client(req, stream) else {
            return 0;
        };
        let mut messages = 0u64;
        let mut next_sub = 1u64;
        while !stop.load(Ordering::Relaxed) {
            match ws.read() {
                Ok(tungstenite::Message::Text(t)) => {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap_or_default();
                    if v["op"] == "advertise" {
                        let subs: Vec<_> = v["channels"]
                            .as_array()
                            .into_iter()
                            .flatten()
                            .map(|c| {
                                next_sub += 1;
                                serde_json::json!({"id": next_sub, "channelId": c["id"]})
                            })
                            .collect();
                        let msg = serde_json::json!({"op": "subscribe", "subscriptions": subs});
                        let _ = ws.send(tungstenite::Message::text(msg.to_string()));
                    }
                }
                Ok(tungstenite::Message::Binary(b)) => {
                    if b.len() > 13 && serde_json::from_slice::<serde_json::Value>(&b[13..]).is_ok()
                    {
                        messages += 1;
                    }
                }
                Ok(_) => {}
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => break,
            }
        }
        messages
    })
}

/// What the tabs of one case saw.
#[derive(Debug, Default, Clone, Copy)]
struct Seen {
    states_per_s: f64,
    bytes_per_s: f64,
    /// Animation frames the browser gave the page, and the frames it redrew (on new state).
    fps: Option<f64>,
    redraws_per_s: Option<f64>,
    /// The operator's recording: messages, snapshots skipped, bytes.
    recorded: Option<(u64, u64, u64)>,
}

/// Five WebSocket clients reading every message until `stop`; returns (states, bytes) read.
fn clients(addr: SocketAddr, stop: Arc<AtomicBool>) -> Vec<std::thread::JoinHandle<(u64, u64)>> {
    (0..TABS)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let t0 = Instant::now();
                let stream = loop {
                    match TcpStream::connect(addr) {
                        Ok(s) => break s,
                        Err(_) if t0.elapsed() < Duration::from_secs(10) => {
                            std::thread::sleep(Duration::from_millis(50))
                        }
                        Err(_) => return (0, 0),
                    }
                };
                let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
                let req = tungstenite::http::Request::builder()
                    .uri(format!("ws://{addr}/ws"))
                    .header("Host", addr.to_string())
                    .header("Origin", format!("http://{addr}"))
                    .header("Connection", "Upgrade")
                    .header("Upgrade", "websocket")
                    .header("Sec-WebSocket-Version", "13")
                    .header(
                        "Sec-WebSocket-Key",
                        tungstenite::handshake::client::generate_key(),
                    )
                    .body(());
                let Ok(req) = req else { return (0, 0) };
                let Ok((mut ws, _)) = tungstenite::client::client(req, stream) else {
                    return (0, 0);
                };
                let (mut states, mut bytes) = (0u64, 0u64);
                while !stop.load(Ordering::Relaxed) {
                    match ws.read() {
                        Ok(tungstenite::Message::Text(t)) => {
                            bytes += t.len() as u64;
                            if t.as_str().contains("\"t\":\"state\"") {
                                states += 1;
                            }
                        }
                        Ok(_) => {}
                        Err(tungstenite::Error::Io(e))
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(_) => break,
                    }
                }
                (states, bytes)
            })
        })
        .collect()
}

/// One operator run of `seconds` under `load`.
fn run_case(
    stack_dir: &std::path::Path,
    robot: &services::link::PublicKey,
    gateway_port: u16,
    seconds: f64,
    load: Load,
    chromium: Option<&std::path::Path>,
) -> anyhow::Result<(OperatorRun, Seen)> {
    let op_path = stack_dir.join("operator.toml");
    std::fs::write(
        &op_path,
        format!(
            "[operator]\ngateway = \"127.0.0.1:{gateway_port}\"\nbind = \"127.0.0.1:0\"\nkey-file = \"operator.key\"\n\
             robot-public-key = \"{robot}\"\nscenario = \"{}\"\narchitecture = \"final\"\nduration-s = {seconds}\n\
             drain-s = 1.0\nstatus = false\n",
            repo_path("scenarios/soak.toml").display()
        ),
    )?;
    let mut cfg = OperatorConfig::load(&op_path)?;
    let recording = stack_dir.join("bench-operator.mcap");
    if matches!(load, Load::Record | Load::RecordFoxglove) {
        let _ = std::fs::remove_file(&recording);
        cfg.section.record = Some(recording.clone());
    }
    let foxglove = match load {
        Load::RecordFoxglove => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port();
            let a: SocketAddr = format!("127.0.0.1:{port}").parse()?;
            cfg.foxglove = Some(a);
            Some(a)
        }
        _ => None,
    };
    let addr: Option<SocketAddr> = match load {
        Load::Off | Load::Record | Load::RecordFoxglove => None,
        _ => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port();
            Some(format!("127.0.0.1:{port}").parse()?)
        }
    };
    let console = ConsoleOptions {
        addr,
        keep_open: false,
    };
    let operator = std::thread::spawn(move || {
        run_operator(&cfg, false, &Shutdown::new(), &MonotonicClock, console)
    });
    let mut seen = Seen::default();
    // Measure over the middle of the run: after the tabs connected, before the end.
    let settle = Duration::from_secs_f64((seconds * 0.15).clamp(2.0, 8.0));
    let window = Duration::from_secs_f64(seconds * 0.6);
    match (load, addr) {
        (Load::Clients, Some(a)) => {
            let stop = Arc::new(AtomicBool::new(false));
            let handles = clients(a, stop.clone());
            // The clients count from their start; the rate is over their whole time.
            std::thread::sleep(settle);
            let t0 = Instant::now();
            std::thread::sleep(window);
            stop.store(true, Ordering::Relaxed);
            let mut total = (0u64, 0u64);
            for h in handles {
                let (s, b) = h.join().unwrap_or((0, 0));
                total.0 += s;
                total.1 += b;
            }
            let span = (t0.elapsed() + settle).as_secs_f64();
            seen.states_per_s = total.0 as f64 / TABS as f64 / span;
            seen.bytes_per_s = total.1 as f64 / TABS as f64 / span;
        }
        (Load::Chromium | Load::ChromiumNice, Some(a)) => {
            let exe = chromium.context("no chromium")?;
            let nice = (load == Load::ChromiumNice).then_some(10);
            let mut b = Browser::launch_with(exe, &std::env::temp_dir(), nice)?;
            let url = format!("http://{a}/");
            std::thread::sleep(Duration::from_millis(500));
            let tabs: Vec<_> = (0..TABS)
                .map(|_| b.open(&url, 1280, 800))
                .collect::<anyhow::Result<_>>()?;
            for t in &tabs {
                b.wait_for(t, "yonder.state !== null", Duration::from_secs(30))?;
            }
            std::thread::sleep(settle);
            let read = |b: &mut Browser| -> anyhow::Result<[f64; 3]> {
                let mut sum = [0.0; 3];
                for t in &tabs {
                    let v = b.eval(t, "[yonder.states, yonder.frames, yonder.redraws]")?;
                    for (k, x) in sum.iter_mut().enumerate() {
                        *x += v[k].as_f64().unwrap_or(0.0) / TABS as f64;
                    }
                }
                Ok(sum)
            };
            let a = read(&mut b)?;
            let t0 = Instant::now();
            std::thread::sleep(window);
            let z = read(&mut b)?;
            let dt = t0.elapsed().as_secs_f64();
            seen.states_per_s = (z[0] - a[0]) / dt;
            seen.fps = Some((z[1] - a[1]) / dt);
            seen.redraws_per_s = Some((z[2] - a[2]) / dt);
        }
        _ => {}
    }
    let mut live = None;
    if let Some(a) = foxglove {
        // The server is up once the operator has started; connect within its first seconds.
        let stop = Arc::new(AtomicBool::new(false));
        let t0 = Instant::now();
        while TcpStream::connect(a).is_err() && t0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(50));
        }
        live = Some((foxglove_client(a, stop.clone()), stop, Instant::now()));
    }
    let run = operator
        .join()
        .map_err(|_| anyhow::anyhow!("the operator thread panicked"))??;
    if let Some((h, stop, t0)) = live {
        stop.store(true, Ordering::Relaxed);
        let messages = h.join().unwrap_or(0);
        seen.states_per_s = messages as f64 / t0.elapsed().as_secs_f64();
    }
    if let Some(rec) = &run.recorded {
        seen.recorded = Some((
            rec.files.iter().map(|f| f.messages).sum(),
            rec.snapshots_skipped,
            std::fs::metadata(&recording).map_or(0, |m| m.len()),
        ));
        let _ = std::fs::remove_file(&recording);
    }
    Ok((run, seen))
}

pub fn run(args: &ConsoleArgs) -> anyhow::Result<Report> {
    let t0 = Instant::now();
    let seconds = args.seconds();
    let yonder = yonder_binary(args.yonder.as_deref())?;
    let chromium = find_chromium();
    let port = free_udp_port()?;
    let placement = Placement {
        policy: PolicyArg::Fifo,
        priority: 80,
        control_cpu: 1,
        other_cpu: 0,
    };
    let spec = StackSpec {
        tag: "console".into(),
        services: [
            "plant-sim",
            "command-filter",
            "control",
            "supervisor-feed",
            "gateway",
        ]
        .map(String::from)
        .to_vec(),
        architecture: "final".into(),
        health_period_ms: 1000,
        keys: true,
        sections: stack_sections_for(&placement, &PlantSpec::thesis_sim(), port),
    };
    eprintln!("console: starting the stack");
    let mut stack = BenchStack::start(&yonder, &spec)?;
    let mut report = Report::new(
        "console",
        "The operator's T-loop with and without the browser console: issue-time jitter and wake-up lateness",
    );
    report.setting("seconds per case and round", seconds);
    report.setting("rounds", args.rounds());
    report.setting("scenario", "scenarios/soak.toml (waypoint laps)");
    report.setting("tabs", TABS);
    let mut loads = vec![
        Load::Off,
        Load::NoTab,
        Load::Clients,
        Load::Record,
        Load::RecordFoxglove,
    ];
    match &chromium {
        // Five tabs take a few seconds to start and load before anything is measured.
        Some(_) if seconds >= MIN_BROWSER_S => {
            loads.extend([Load::Chromium, Load::ChromiumNice])
        }
        Some(_) => report.notes.push(format!(
            "runs shorter than {MIN_BROWSER_S} s: the Chromium cases and the page's frame rate were not measured"
        )),
        None => report.notes.push(
            "no chromium: the Chromium cases and the page's frame rate were not measured".into(),
        ),
    }
    if !args.cases.is_empty() {
        for c in &args.cases {
            anyhow::ensure!(
                [
                    Load::Off,
                    Load::NoTab,
                    Load::Clients,
                    Load::Chromium,
                    Load::ChromiumNice,
                    Load::Record,
                    Load::RecordFoxglove
                ]
                .iter()
                .any(|l| l.slug() == c),
                "--cases: unknown case {c:?}"
            );
        }
        loads.retain(|l| *l == Load::Off || args.cases.iter().any(|c| c == l.slug()));
    }
    let mut recorded = Table::named(
        "The operator's recording (last round)",
        "case",
        &["messages", "snapshots skipped", "MiB", "live messages/s"],
    );
    let mut rates = Table::named(
        "What the tabs received (last round)",
        "case",
        &[
            "states/s per tab",
            "KiB/s per tab",
            "animation frames/s per tab",
            "redraws/s per tab",
        ],
    );
    let slug = Load::slug;
    let mut issue: Vec<_> = loads
        .iter()
        .map(|_| services::health::new_histogram())
        .collect();
    let mut wake: Vec<_> = loads
        .iter()
        .map(|_| services::health::new_histogram())
        .collect();
    let mut seen_last = vec![Seen::default(); loads.len()];
    for round in 1..=args.rounds() {
        for (k, &load) in loads.iter().enumerate() {
            eprintln!("console: round {round}: {} for {seconds} s", load.name());
            let (run, seen) = run_case(
                &stack.dir,
                stack
                    .robot_public
                    .as_ref()
                    .context("the console stack has keys")?,
                port,
                seconds,
                load,
                chromium.as_deref(),
            )?;
            issue[k].add(&run.issue_lateness)?;
            wake[k].add(&run.wake_lateness)?;
            seen_last[k] = seen;
        }
    }
    for (k, &load) in loads.iter().enumerate() {
        let s = slug(load);
        let mut i = Case::from_histogram(
            &format!("issue lateness, {s}"),
            load.name(),
            "ms",
            &issue[k],
            1e6,
        );
        let mut w = Case::from_histogram(
            &format!("wake-up lateness, {s}"),
            load.name(),
            "ms",
            &wake[k],
            1e6,
        );
        if let Some((messages, skipped, bytes)) = seen_last[k].recorded {
            recorded.push_named(
                load.name(),
                vec![
                    messages as f64,
                    skipped as f64,
                    bytes as f64 / (1024.0 * 1024.0),
                    if load == Load::RecordFoxglove {
                        seen_last[k].states_per_s
                    } else {
                        f64::NAN
                    },
                ],
            );
        }
        if load != Load::Off {
            i = i.against("issue lateness, off");
            w = w.against("wake-up lateness, off");
        }
        if !matches!(load, Load::Off | Load::Record | Load::RecordFoxglove) {
            let seen = seen_last[k];
            rates.push_named(
                load.name(),
                vec![
                    seen.states_per_s,
                    // The page's bytes are not counted (a browser does not say).
                    if seen.bytes_per_s > 0.0 {
                        seen.bytes_per_s / 1024.0
                    } else {
                        f64::NAN
                    },
                    seen.fps.unwrap_or(f64::NAN),
                    seen.redraws_per_s.unwrap_or(f64::NAN),
                ],
            );
        }
        report.cases.push(i);
        report.cases.push(w);
    }
    report.tables.push(rates);
    report.tables.push(recorded);
    report.link_baselines();
    let base = report.case("issue lateness, off").map(|c| c.p99);
    for slug in [
        "0-tabs",
        "5-clients",
        "5-chromium",
        "5-chromium-nice",
        "record",
        "record-foxglove",
    ] {
        let name = format!("issue lateness, {slug}");
        if let (Some(b), Some(c)) = (base, report.case(&name)) {
            let delta = c.p99 - b;
            report.goals.push(Goal::at_most(
                &format!(
                    "the {} moves the issue-time p99 by ≤ {GOAL_P99_DELTA_MS} ms",
                    if slug.starts_with("record") {
                        "recording"
                    } else {
                        "console"
                    }
                ),
                &name,
                delta,
                GOAL_P99_DELTA_MS,
                "ms",
                format!(
                    "p99 {:.3} ms vs {:.3} ms without the console ({} steps each)",
                    c.p99, b, c.samples
                ),
            ));
        }
    }
    stack.stop()?;
    report.elapsed_s = t0.elapsed().as_secs_f64();
    Ok(report)
}
