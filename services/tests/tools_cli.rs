//! End-to-end tests of the tools in the real `yonder` binary: `config check`, `stats --once
//! --json` against health reports published on an isolated bus, and `launch` stopping on
//! SIGTERM without leaving files. Every child has a watchdog: one that overruns is killed and
//! the test fails.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use ipc_types::*;
use services::bus::{Bus, BusConfig, files_under, shm_entries};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

mod common;
use common::*;

// ------------------------------------------------------------------------ config check

#[test]
fn config_check_prints_resolved_config_of_shipped_files() {
    for file in ["config/sim.toml", "config/robot.toml"] {
        let path = repo(file);
        let (status, out, err) = run_yonder(
            &["config", "check", path.to_str().unwrap()],
            Duration::from_secs(20),
        );
        assert!(status.success(), "{file}: {err}");
        assert!(out.contains("valid"), "{out}");
        // Defaults appear in the resolved output.
        assert!(out.contains("[thesis.sensors]") && out.contains("max-range-cm = 40.0"));
    }
    let (_, out, _) = run_yonder(
        &["config", "check", repo("config/sim.toml").to_str().unwrap()],
        Duration::from_secs(20),
    );
    let map = repo("maps/thesis-sim.toml");
    assert!(out.contains("map = \"/"), "{out}");
    assert!(
        out.contains("maps/thesis-sim.toml"),
        "{} {out}",
        map.display()
    );
}

#[test]
fn config_check_lists_every_error_and_exits_1() {
    let dir = TempDir::new("cfgcheck");
    let path = dir.0.join("bad.toml");
    std::fs::write(
        &path,
        "[stack]\nname = \"x\"\nroot-path = \"/tmp/x\"\nprefix = \"x\"\n\
         services = [\"control\"]\n[control]\nperiod-ms = 0\n[control.rt]\npriority = 0\n",
    )
    .unwrap();
    let (status, out, err) = run_yonder(
        &["config", "check", path.to_str().unwrap()],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(1), "{out}{err}");
    assert!(out.is_empty(), "{out}");
    let shown = path.display().to_string();
    assert!(
        err.contains(&format!(
            "{shown}: [control] period-ms = 0: must be between 1 and 1000"
        )),
        "{err}"
    );
    assert!(
        err.contains(&format!(
            "{shown}: [control.rt] priority = 0: must be between 1 and 99"
        )),
        "{err}"
    );

    std::fs::write(
        &path,
        "[stack]\nname = \"x\"\nroot-path = \"/tmp/x\"\nprefix = \"x\"\nbogus = 1\n",
    )
    .unwrap();
    let (status, _, err) = run_yonder(
        &["config", "check", path.to_str().unwrap()],
        Duration::from_secs(20),
    );
    assert_eq!(status.code(), Some(1));
    assert!(
        err.contains("line 5, column 1") && err.contains("unknown field `bogus`"),
        "{err}"
    );
}

// ------------------------------------------------------------------------------- stats

/// A health report with recognisable values for `service` (`k` makes them differ).
fn health(service: &str, k: u64) -> HealthV1 {
    let mut h = HealthV1 {
        uptime_ns: 7_000_000_000 + k,
        rss_kb: 1000 + k,
        pid: 10_000 + k as u32,
        restarts: k as u32,
        state: ServiceState::Running as u8,
        loop_count: 1,
        topic_count: 1,
        ..HealthV1::default()
    };
    h.set_service(service);
    h.loops[0] = LoopStatV1 {
        ticks: 100 + k,
        overruns: k,
        lateness_p50_ns: 1_000 + k,
        lateness_p99_ns: 2_000 + k,
        lateness_max_ns: 3_000 + k,
        compute_p99_ns: 4_000 + k,
        compute_max_ns: 5_000 + k,
        ..LoopStatV1::default()
    };
    h.loops[0].set_name("main");
    h.topics[0] = TopicStatV1 {
        count: 50,
        rate_mhz: 20_000 + k,
        latency_p50_ns: 600 + k,
        latency_p99_ns: 700 + k,
        latency_p999_ns: 800 + k,
        latency_max_ns: 900 + k,
        age_p50_ns: 1_600 + k,
        age_p99_ns: 1_700 + k,
        lost: k,
        gaps: k,
        role: ROLE_SUBSCRIBER,
        ..TopicStatV1::default()
    };
    h.topics[0].set_topic(VISION_POSE);
    h
}

/// Publishes `health(name, k)` for each (name, k) every 50 ms on `bus` until dropped.
struct FakeServices {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FakeServices {
    fn start(bus: &BusConfig, services: &[(&'static str, u64)]) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let ready = Arc::new(AtomicBool::new(false));
        let thread = {
            let (bus, services, stop, ready) =
                (bus.clone(), services.to_vec(), stop.clone(), ready.clone());
            std::thread::spawn(move || {
                // Ports are !Send: everything lives on this thread.
                let nodes: Vec<Bus> = services
                    .iter()
                    .map(|(n, _)| Bus::open(n, &bus).unwrap())
                    .collect();
                let mut pubs: Vec<_> = nodes
                    .iter()
                    .zip(&services)
                    .map(|(b, (n, _))| {
                        b.publisher::<HealthV1>(&health_topic(n), HEALTH_QOS)
                            .unwrap()
                    })
                    .collect();
                ready.store(true, Ordering::SeqCst);
                let t0 = Instant::now();
                while !stop.load(Ordering::SeqCst) && t0.elapsed() < Duration::from_secs(60) {
                    for (p, (n, k)) in pubs.iter_mut().zip(&services) {
                        let now = services::clock::monotonic_ns();
                        p.publish(health(n, *k), now).unwrap();
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
            })
        };
        let t0 = Instant::now();
        while !ready.load(Ordering::SeqCst) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "fake services never ready"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        Self {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for FakeServices {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn assert_bus_gone(bus: &BusConfig) {
    bus.remove_domain().unwrap();
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());
}

fn stats_once_json(config: &Path) -> serde_json::Value {
    let (status, out, err) = run_yonder(
        &[
            "stats",
            "--config",
            config.to_str().unwrap(),
            "--once",
            "--json",
        ],
        Duration::from_secs(20),
    );
    assert!(status.success(), "{err}");
    assert_eq!(out.lines().count(), 1, "one JSON object expected:\n{out}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

#[test]
fn stats_once_json_reports_every_published_health() {
    let dir = TempDir::new("stats");
    let bus = BusConfig::isolated("st");
    let config = write_config(&dir, &bus, &["command-filter", "control"], "");
    let fakes = FakeServices::start(&bus, &[("control", 1), ("command-filter", 2)]);
    let t0 = Instant::now();
    let v = stats_once_json(&config);
    // It returned as soon as both had reported, not after the 3 s bound.
    let waited = t0.elapsed();
    drop(fakes);

    assert_eq!(v["missing"], serde_json::json!([]));
    let services = v["services"].as_array().unwrap();
    // Config order: command-filter first.
    assert_eq!(services.len(), 2);
    assert_eq!(
        services[0],
        serde_json::json!({"name": "command-filter", "pid": 10002, "state": "running",
                           "uptime_s": 7.000000002, "restarts": 2, "rss_kb": 1002,
                           "errors": 0, "warnings": 0,
                           "counters": {"backlog": 0, "stale_epoch": 0, "publish_errors": 0}})
    );
    assert_eq!(services[1]["name"], "control");
    assert_eq!(services[1]["pid"], 10001);
    let topics = v["topics"].as_array().unwrap();
    assert_eq!(
        topics[1],
        serde_json::json!({"name": "vision/pose", "service": "control", "role": "subscriber",
                           "rate_hz": 20.001, "latency_ns_p50": 601, "latency_ns_p99": 701,
                           "latency_ns_p999": 801, "latency_ns_max": 901, "age_ns_p50": 1601,
                           "age_ns_p99": 1701, "lost": 1, "gaps": 1})
    );
    assert_eq!(topics[0]["service"], "command-filter");
    let loops = v["loops"].as_array().unwrap();
    assert_eq!(
        loops[0],
        serde_json::json!({"name": "main", "service": "command-filter",
                           "lateness_ns_p50": 1002, "lateness_ns_p99": 2002,
                           "lateness_ns_max": 3002, "compute_ns_p99": 4002,
                           "compute_ns_max": 5002, "overruns": 2, "ticks": 102})
    );
    assert_eq!(v["link"], serde_json::Value::Null);
    assert!(waited < Duration::from_secs(3), "waited {waited:?}");
    assert_bus_gone(&bus);
}

#[test]
fn stats_once_json_lists_services_that_never_reported() {
    let dir = TempDir::new("stats-missing");
    let bus = BusConfig::isolated("sm");
    let config = write_config(
        &dir,
        &bus,
        &["command-filter", "control", "supervisor-feed"],
        "",
    );
    let fakes = FakeServices::start(&bus, &[("control", 1)]);
    let v = stats_once_json(&config);
    drop(fakes);
    assert_eq!(
        v["missing"],
        serde_json::json!(["command-filter", "supervisor-feed"])
    );
    let names: Vec<&str> = v["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, vec!["control"]);
    assert_eq!(v["topics"].as_array().unwrap().len(), 1);
    assert_bus_gone(&bus);
}

#[test]
fn stats_once_table_shows_services_and_topics() {
    let dir = TempDir::new("stats-table");
    let bus = BusConfig::isolated("sx");
    let config = write_config(&dir, &bus, &["control"], "");
    let fakes = FakeServices::start(&bus, &[("control", 1)]);
    let (status, out, err) = run_yonder(
        &["stats", "--config", config.to_str().unwrap(), "--once"],
        Duration::from_secs(20),
    );
    drop(fakes);
    assert!(status.success(), "{err}");
    assert!(out.lines().next().unwrap().starts_with("SERVICE"), "{out}");
    assert!(out.contains("control  10001  running"), "{out}");
    assert!(out.contains("vision/pose  control  sub"), "{out}");
    assert_bus_gone(&bus);
}

// ------------------------------------------------------------------------------ launch

#[test]
fn launch_starts_only_selected_services_and_stops_cleanly_on_sigterm() {
    let dir = TempDir::new("launch");
    let bus = BusConfig::isolated("lt");
    let config = write_config(
        &dir,
        &bus,
        &["command-filter", "control"],
        "[launch]\nrestart-initial-ms = 50\nrestart-max-ms = 200\nstop-timeout-ms = 1000\n",
    );
    let child = Command::new(YONDER)
        .args([
            "launch",
            "--config",
            config.to_str().unwrap(),
            "--only",
            "control",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut launcher = Watched::new(child);
    launcher.wait_for_stderr(Duration::from_secs(20), |e| {
        e.contains("[launch] started control (pid ")
    });
    // Whether `yonder run control` runs or fails here, the launcher keeps supervising it.
    std::thread::sleep(Duration::from_millis(300));
    launcher.signal(libc::SIGTERM);
    let status = launcher.wait(Duration::from_secs(20));
    let err = launcher.stderr();
    assert!(status.success(), "{status:?}\n{err}");
    assert!(err.contains("[launch] stopping: SIGTERM to "), "{err}");
    assert!(!err.contains("started command-filter"), "{err}");
    assert!(err.contains("[launch] stopped; bus domain"), "{err}");
    // Nothing of the stack is left behind.
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&bus.root_path);
}

#[test]
fn launch_refuses_an_unknown_only_service() {
    let dir = TempDir::new("launch-only");
    let bus = BusConfig::isolated("lo");
    let config = write_config(&dir, &bus, &["control"], "");
    let (status, _, err) = run_yonder(
        &[
            "launch",
            "--config",
            config.to_str().unwrap(),
            "--only",
            "teleporter",
        ],
        Duration::from_secs(20),
    );
    assert!(!status.success());
    assert!(err.contains("unknown service `teleporter`"), "{err}");
}
