//! `yonder demo`: the whole system on one machine. For each requested architecture it starts
//! the robot PC's stack with the simulated plant and the gateway (`yonder launch`), the link
//! emulator with the scenario's delays in both directions, and the operator driving the
//! scenario through them over real UDP; then it prints the run report beside the deterministic
//! simulation of the same scenario, with the per-topic latency percentiles of the stack.

use crate::experiment::ArchSelection;
use crate::keygen::LocalKeys;
use crate::netem::{Netem, NetemConfig};
use crate::operator::config::{Input, OperatorConfig, OperatorSection};
use crate::operator::{OperatorRun, print_report, write_report};
use crate::scenario_io::load_scenario;
use crate::shutdown::Shutdown;
use anyhow::Context;
use rt_config::StackFile;
use rt_config::config::{PlantSimSection, StackSection};
use serde::Serialize;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop::scenario::Scenario;
use teleop::sim::{self, Architecture, Metrics, fmt_opt};

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// The scenario: its maps, operator, delays and parameters.
    #[arg(default_value = "scenarios/thesis-sim.toml")]
    pub scenario: PathBuf,
    /// Architecture: final (default), all, direct, I, II or III.
    #[arg(long, default_value = "final")]
    pub arch: ArchSelection,
    /// Seed of the link emulator's delays (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Where the run reports, CSV and plots go.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Keep the stack's working directory (configs, logs) after the run.
    #[arg(long)]
    pub keep: bool,
    /// Serve the operator's browser console on this address (e.g. 127.0.0.1:8080): the page
    /// shows the scenario as it runs; afterwards the stack stays up and you drive from the
    /// page until Ctrl-C. One architecture only.
    #[arg(long, value_name = "ADDR")]
    pub web: Option<SocketAddr>,
}

/// Per-topic latency of the running stack, from `yonder stats --once --json`.
#[derive(Debug, Clone, Serialize)]
pub struct TopicLatency {
    pub name: String,
    pub service: String,
    pub rate_hz: f64,
    pub latency_ns_p50: u64,
    pub latency_ns_p99: u64,
    pub latency_ns_max: u64,
}

/// One architecture's demo run.
#[derive(Debug, Serialize)]
pub struct DemoResult {
    #[serde(flatten)]
    pub metrics: Metrics,
    /// The deterministic simulation of the same scenario and seed.
    pub simulated: Metrics,
    pub topics: Vec<TopicLatency>,
    pub notices: usize,
    pub dropped_datagrams: u64,
}

#[derive(Debug, Serialize)]
pub struct DemoReport {
    pub scenario: String,
    pub seed: u64,
    pub results: Vec<DemoResult>,
}

fn free_udp_port() -> anyhow::Result<u16> {
    Ok(UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// The stack configuration that runs `scenario`'s remote site with the simulated plant.
fn stack_file(
    dir: &Path,
    scenario: &Scenario,
    arch: Architecture,
    gateway: SocketAddr,
    tag: &str,
    keys: &LocalKeys,
) -> anyhow::Result<StackFile> {
    let f = &scenario.file;
    let mut stack = StackSection::new(
        &format!("demo-{}", arch.name()),
        dir.join("iox"),
        &format!("yd{}{tag}", std::process::id()),
    );
    stack.architecture = arch.name().to_string();
    stack.log_dir = Some(dir.join("logs"));
    stack.services = [
        "plant-sim",
        "command-filter",
        "control",
        "supervisor-feed",
        "gateway",
    ]
    .map(String::from)
    .to_vec();
    let mut file = StackFile::new(stack);
    let t = &mut file.thesis;
    t.command_period_s = f.local.period_s;
    t.processing_time_s = f.remote.filter.processing_time_s;
    t.queue_capacity = f.remote.filter.queue_capacity;
    t.robot = f.remote.robot;
    t.path = f.remote.path;
    t.guard = f.remote.guard;
    t.control = f.remote.control;
    t.sensors = f.remote.sensors;
    file.control.period_ms = (f.remote.robot.period_s * 1000.0).round() as u64;
    let real_map = dir.join("real-map.toml");
    let text = scenario
        .real_map
        .to_toml_string()
        .context("demo: the real map as TOML")?;
    std::fs::write(&real_map, text).context("demo: writing the real map")?;
    file.plant_sim = PlantSimSection {
        map: Some(real_map),
        start: f.start,
        noise: f.remote.noise,
        seed: f.seed,
        ..PlantSimSection::default()
    };
    file.gateway.listen = gateway.to_string();
    file.gateway.key_file = keys.robot_key.clone();
    file.gateway.operators = vec![keys.allowed("demo")];
    Ok(file)
}

fn yonder(args: &[&str]) -> Command {
    // Resolved once: the binary's path at start-up, even if the file is replaced meanwhile.
    static EXE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    let exe =
        EXE.get_or_init(|| std::env::current_exe().unwrap_or_else(|_| PathBuf::from("yonder")));
    let mut c = Command::new(exe);
    c.args(args);
    c
}

fn stats_json(config: &Path) -> anyhow::Result<serde_json::Value> {
    let out = yonder(&[
        "stats",
        "--config",
        &config.display().to_string(),
        "--once",
        "--json",
    ])
    .stderr(Stdio::null())
    .output()?;
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// Stops the launcher with SIGINT when dropped, waiting for it (and killing it if it hangs).
struct Launcher(Child);

impl Drop for Launcher {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGINT) };
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(15) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the demo of one architecture.
fn run_one(
    args: &DemoArgs,
    scenario: &Scenario,
    arch: Architecture,
    seed: u64,
    work: &Path,
    shutdown: &Shutdown,
) -> anyhow::Result<DemoResult> {
    let dir = work.join(arch.name());
    std::fs::create_dir_all(&dir)?;
    let keys =
        LocalKeys::create(&dir).context("demo: making the robot's and the operator's keys")?;
    let gateway: SocketAddr = format!("127.0.0.1:{}", free_udp_port()?).parse()?;
    let file = stack_file(&dir, scenario, arch, gateway, arch.name(), &keys)?;
    let config = dir.join("stack.toml");
    std::fs::write(&config, toml::to_string_pretty(&file)?)?;
    // Refuse early, with the stack's own message, if the generated config is not valid.
    rt_config::StackConfig::load(&config)?;
    let log = std::fs::File::create(dir.join("launch.log"))?;
    let child = yonder(&["launch", "--config", &config.display().to_string()])
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("demo: starting yonder launch")?;
    let launcher = Launcher(child);
    let t0 = Instant::now();
    loop {
        let s = stats_json(&config).unwrap_or_default();
        let running = s["services"]
            .as_array()
            .map_or(0, |v| v.iter().filter(|x| x["state"] == "running").count());
        if running == 5 {
            break;
        }
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(30),
            "the stack did not start; see {}",
            dir.join("launch.log").display()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // The link emulator between the operator and the gateway.
    let f = &scenario.file;
    let netem = Netem::bind(NetemConfig::new(
        "127.0.0.1:0".parse()?,
        gateway,
        f.link
            .direction(teleop::delay::OutageDirection::LocalToRemote),
        f.link
            .direction(teleop::delay::OutageDirection::RemoteToLocal),
        seed,
    ))?;
    let front = netem.listen_addr()?;
    let stop = Arc::new(AtomicBool::new(false));
    let netem_stop = stop.clone();
    let netem_thread = std::thread::spawn(move || netem.run(&netem_stop));
    let op_file = dir.join("operator.toml");
    let section = OperatorSection {
        gateway: front.to_string(),
        bind: "127.0.0.1:0".into(),
        key_file: keys.operator_key.clone(),
        robot_public_key: keys.robot_public.to_hex(),
        psk_file: None,
        scenario: args.scenario.canonicalize()?,
        architecture: arch.name().into(),
        input: Input::Scenario,
        duration_s: None,
        drain_s: 3.0,
        ping_period_ms: 500,
        link_timeout_ms: 1000,
        status: !args.json,
        out_dir: None,
        web: None,
        record: None,
        foxglove: None,
        foxglove_public: false,
        link: Default::default(),
        clock: Default::default(),
    };
    std::fs::write(
        &op_file,
        toml::to_string_pretty(&crate::operator::config::OperatorFile { operator: section })?,
    )?;
    let op_cfg = OperatorConfig::load(&op_file)?;
    if !args.json {
        tracing::info!(
            "architecture {arch}: stack up, link emulator {front} → gateway {gateway}, operator driving {}",
            f.name
        );
    }
    // The stack's latency table is taken half-way, while every topic carries traffic.
    let half = std::time::Duration::from_secs_f64(f.duration_s / 2.0);
    let snapshot_config = config.clone();
    let snapshot = std::thread::spawn(move || {
        std::thread::sleep(half);
        stats_json(&snapshot_config).unwrap_or_default()
    });
    let console = crate::operator::ConsoleOptions {
        addr: args.web,
        keep_open: args.web.is_some(),
    };
    if args.web.is_some() && !args.json {
        eprintln!(
            "demo: the page shows the scenario as it runs; when it ends (or when you press \"Take control\"), drive from the page; Ctrl-C ends the demo"
        );
    }
    let run: OperatorRun = crate::operator::run_operator(
        &op_cfg,
        false,
        shutdown,
        &crate::clock::MonotonicClock,
        console,
    )?;
    let stats = snapshot.join().unwrap_or_default();
    stop.store(true, Ordering::Relaxed);
    let _ = netem_thread.join();
    drop(launcher);
    let topics = stats["topics"]
        .as_array()
        .map(|v| {
            v.iter()
                .filter(|t| t["role"] == "subscriber")
                .map(|t| TopicLatency {
                    name: t["name"].as_str().unwrap_or_default().into(),
                    service: t["service"].as_str().unwrap_or_default().into(),
                    rate_hz: t["rate_hz"].as_f64().unwrap_or(0.0),
                    latency_ns_p50: t["latency_ns_p50"].as_u64().unwrap_or(0),
                    latency_ns_p99: t["latency_ns_p99"].as_u64().unwrap_or(0),
                    latency_ns_max: t["latency_ns_max"].as_u64().unwrap_or(0),
                })
                .collect()
        })
        .unwrap_or_default();
    let out = args.out.join(arch.name());
    write_report(&out, &args.scenario, arch, &run)?;
    let simulated = Metrics::from_trace(arch.name(), &sim::run(scenario, arch, seed));
    Ok(DemoResult {
        metrics: run.metrics,
        simulated,
        topics,
        notices: run.notices.len(),
        dropped_datagrams: run.dropped_datagrams,
    })
}

pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let scenario = load_scenario(&args.scenario)?;
    let seed = args.seed.unwrap_or(scenario.file.seed);
    anyhow::ensure!(
        args.web.is_none() || args.arch.list().len() == 1,
        "demo: --web drives one architecture; choose it with --arch (e.g. --arch final)"
    );
    let shutdown =
        Shutdown::install_signal_handlers().context("demo: installing signal handlers")?;
    let work = std::env::temp_dir().join(format!("yonder-demo-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let mut results = Vec::new();
    for arch in crate::experiment::runnable(&args.scenario, &scenario, &args.arch)? {
        if shutdown.is_requested() {
            break;
        }
        let r = run_one(args, &scenario, arch, seed, &work, &shutdown);
        match r {
            Ok(r) => {
                if !args.json {
                    print_result(&r);
                }
                results.push(r);
            }
            Err(e) => {
                if !args.keep {
                    let _ = std::fs::remove_dir_all(&work);
                }
                return Err(e.context(format!("demo: architecture {arch}")));
            }
        }
    }
    let report = DemoReport {
        scenario: scenario.file.name.clone(),
        seed,
        results,
    };
    if args.json {
        crate::outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_summary(&report);
        crate::outln!("reports, CSV and plots: {}", args.out.display());
    }
    if args.keep {
        tracing::info!("working directory kept at {}", work.display());
    } else {
        let _ = std::fs::remove_dir_all(&work);
    }
    Ok(())
}

fn print_result(r: &DemoResult) {
    print_report(&OperatorRun {
        metrics: r.metrics.clone(),
        trace: Default::default(),
        notices: Vec::new(),
        pings: Vec::new(),
        dropped_datagrams: r.dropped_datagrams,
        stop_sends: Vec::new(),
        stop_acks: Vec::new(),
        initiations: 0,
        sessions: 0,
        clock: Default::default(),
        schedule_jumps: 0,
        rx: Default::default(),
        foreign: 0,
        clock_rtt: crate::health::new_histogram(),
        clock_rtt_best_ns: None,
        clock_offset_ns: None,
        command_epochs: Vec::new(),
        issue_lateness: crate::health::new_histogram(),
        wake_lateness: crate::health::new_histogram(),
        feedback_received: 0,
        clock_exchanges: 0,
        recorded: None,
    });
    crate::outln!("  per-topic latency on the robot PC (publish → receive at the subscriber):");
    for t in &r.topics {
        crate::outln!(
            "    {:<18} at {:<16} {:>6.1} Hz  p50 {:>9.3} ms  p99 {:>9.3} ms  max {:>9.3} ms",
            t.name,
            t.service,
            t.rate_hz,
            t.latency_ns_p50 as f64 / 1e6,
            t.latency_ns_p99 as f64 / 1e6,
            t.latency_ns_max as f64 / 1e6
        );
    }
}

fn print_summary(report: &DemoReport) {
    crate::outln!(
        "\nscenario {} (seed {}): real processes and sockets beside the deterministic simulation",
        report.scenario,
        report.seed
    );
    crate::outln!(
        "{:<7} {:>15} {:>15} {:>15} {:>15} {:>10}",
        "arch",
        "err rms cm",
        "err max cm",
        "Δt final s",
        "Δt max s",
        "executed"
    );
    crate::outln!(
        "{:<7} {:>15} {:>15} {:>15} {:>15} {:>10}",
        "",
        "demo / sim",
        "demo / sim",
        "demo / sim",
        "demo / sim",
        ""
    );
    for r in &report.results {
        let (m, s) = (&r.metrics, &r.simulated);
        crate::outln!(
            "{:<7} {:>7} / {:<6} {:>7} / {:<6} {:>7} / {:<6} {:>7} / {:<6} {:>10}",
            m.arch,
            fmt_opt(m.path_error_rms_cm, 2),
            fmt_opt(s.path_error_rms_cm, 2),
            fmt_opt(m.path_error_max_cm, 2),
            fmt_opt(s.path_error_max_cm, 2),
            fmt_opt(m.time_diff_final_s, 2),
            fmt_opt(s.time_diff_final_s, 2),
            fmt_opt(m.time_diff_max_s, 2),
            fmt_opt(s.time_diff_max_s, 2),
            format!("{}/{}", m.commands_executed, m.commands_issued)
        );
    }
}
