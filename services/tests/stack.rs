//! The robot PC stack over real processes and shared memory: `yonder launch` with the
//! simulated plant on an isolated bus, a scripted operator (`yonder inject`), `yonder stats`.
//! Every child has a watchdog; every test checks that no iceoryx2 file of its stack remains.

#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use ipc_types::*;
use services::bus::{Bus, BusConfig, files_under, shm_entries};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use teleop::Pose;
use teleop::delay::LinkSpec;
use teleop::sim::{self, Architecture};

/// One running stack: its directory (removed on drop), bus, config and launcher.
struct Stack {
    _dir: TempDir,
    bus: BusConfig,
    config: PathBuf,
    launcher: Option<Watched>,
}

impl Stack {
    fn start(tag: &str, extra: &str) -> Stack {
        let dir = TempDir::new(tag);
        let bus = BusConfig {
            root_path: dir.0.join("iox"),
            prefix: format!("yt{}{tag}", std::process::id()),
        };
        let text = format!(
            "[stack]\nname = \"{tag}\"\nroot-path = \"{}\"\nprefix = \"{}\"\narchitecture = \"final\"\nlog-dir = \"{}\"\n\
             [plant-sim]\nmap = \"{}\"\nstart = {{ x-cm = 30.0, y-cm = 40.0, theta-deg = 0.0 }}\n{extra}",
            bus.root_path.display(),
            bus.prefix,
            dir.0.join("logs").display(),
            repo("maps/thesis-sim.toml").display()
        );
        let config = dir.0.join("stack.toml");
        std::fs::write(&config, text).unwrap();
        let child = Command::new(YONDER)
            .args(["launch", "--config", config.to_str().unwrap()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stack = Stack {
            _dir: dir,
            bus,
            config,
            launcher: Some(Watched::new(child)),
        };
        // Every service reports health once it is in its loop.
        let t0 = Instant::now();
        loop {
            let s = stack.stats();
            let running = s["services"]
                .as_array()
                .map_or(0, |v| v.iter().filter(|x| x["state"] == "running").count());
            if running == 4 {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "stack did not start: {s}\n{}",
                stack.output()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        stack
    }

    fn output(&self) -> String {
        self.launcher
            .as_ref()
            .map_or(String::new(), |l| format!("{}{}", l.stdout(), l.stderr()))
    }

    fn stats(&self) -> serde_json::Value {
        let (status, out, err) = run_yonder(
            &[
                "stats",
                "--config",
                self.config.to_str().unwrap(),
                "--once",
                "--json",
            ],
            Duration::from_secs(20),
        );
        assert!(status.success(), "stats failed: {err}");
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("stats printed no JSON ({e}): {out}"))
    }

    fn inject(&self, seconds: f64) -> Watched {
        let child = Command::new(YONDER)
            .args([
                "inject",
                repo("scenarios/thesis-sim.toml").to_str().unwrap(),
                "--config",
                self.config.to_str().unwrap(),
                "--duration-s",
                &seconds.to_string(),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Watched::new(child)
    }

    /// Ctrl-C to the launcher; checks it exits 0 and that no iceoryx2 file remains.
    fn stop(mut self) -> String {
        let mut l = self.launcher.take().unwrap();
        l.signal(libc::SIGINT);
        let status = l.wait(Duration::from_secs(20));
        let out = format!("{}{}", l.stdout(), l.stderr());
        assert!(status.success(), "launcher exit {status:?}:\n{out}");
        let left: Vec<_> = ["nodes", "services"]
            .iter()
            .flat_map(|d| files_under(&self.bus.root_path.join(d)))
            .collect();
        assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
        assert!(
            shm_entries(&self.bus.file_prefix()).is_empty(),
            "shared memory left: {:?}",
            shm_entries(&self.bus.file_prefix())
        );
        out
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        if let Some(l) = self.launcher.as_mut() {
            l.signal(libc::SIGINT);
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                l.wait(Duration::from_secs(20))
            }));
        }
    }
}

/// Records `sim/truth` in a thread of its own (iceoryx2 ports stay on the thread that made them).
struct TruthRecorder {
    stop: Arc<AtomicBool>,
    samples: Arc<Mutex<Vec<(Instant, Pose)>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl TruthRecorder {
    fn start(bus: &BusConfig) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let samples = Arc::new(Mutex::new(Vec::with_capacity(4096)));
        let (s, v, cfg) = (stop.clone(), samples.clone(), bus.clone());
        let thread = std::thread::spawn(move || {
            let bus = Bus::open(&format!("truth-{}", std::process::id()), &cfg).unwrap();
            let mut sub = bus.subscriber_on(SIM_TRUTH_TOPIC).unwrap();
            while !s.load(Ordering::Relaxed) {
                sub.drain(services::clock::monotonic_ns(), |p| {
                    v.lock()
                        .unwrap()
                        .push((Instant::now(), Pose::new(p.x_cm, p.y_cm, p.theta_rad)));
                });
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        Self {
            stop,
            samples,
            thread: Some(thread),
        }
    }

    fn samples(&self) -> Vec<(Instant, Pose)> {
        self.samples.lock().unwrap().clone()
    }

    fn finish(mut self) -> Vec<(Instant, Pose)> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        self.samples()
    }
}

/// Distance from `p` to the polyline through `path`.
fn distance_to_polyline(path: &[Pose], x: f64, y: f64) -> f64 {
    path.windows(2)
        .map(|w| {
            let (ax, ay, bx, by) = (w[0].x, w[0].y, w[1].x, w[1].y);
            let (dx, dy) = (bx - ax, by - ay);
            let len2 = dx * dx + dy * dy;
            let t = if len2 > 0.0 {
                (((x - ax) * dx + (y - ay) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (x - (ax + t * dx)).hypot(y - (ay + t * dy))
        })
        .fold(f64::INFINITY, f64::min)
}

fn topic<'a>(stats: &'a serde_json::Value, name: &str, service: &str) -> &'a serde_json::Value {
    stats["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == name && t["service"] == service)
        .unwrap_or_else(|| panic!("no {name} at {service} in {stats}"))
}

fn rss_kb(stats: &serde_json::Value) -> Vec<(String, u64)> {
    stats["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["name"].as_str().unwrap().to_string(),
                s["rss_kb"].as_u64().unwrap(),
            )
        })
        .collect()
}

/// The deterministic simulation of the same script with zero delay: the path the real stack
/// should drive.
fn predicted_path(seconds: f64) -> Vec<Pose> {
    let mut sc = services::scenario_io::load_scenario(&repo("scenarios/thesis-sim.toml")).unwrap();
    sc.file.link.local_to_remote = LinkSpec::ideal();
    sc.file.link.remote_to_local = LinkSpec::ideal();
    sc.file.duration_s = seconds;
    sim::run(&sc, Architecture::Final, 1)
        .ticks
        .iter()
        .map(|t| t.pose)
        .collect()
}

#[test]
fn stack_drives_the_scripted_path_at_configured_rates_and_leaves_nothing() {
    let stack = Stack::start("run", "");
    let truth = TruthRecorder::start(&stack.bus);
    let seconds = 15.0;
    let mut inject = stack.inject(seconds);
    std::thread::sleep(Duration::from_secs(5));
    let early = stack.stats();
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let late = stack.stats();
    let samples = truth.finish();

    // Rates match the configuration (30 / 20 / 20 Hz within 5 %).
    for (name, service, hz) in [
        ("vision/pose", "control", 30.0),
        ("robot/ranges", "control", 20.0),
        ("robot/wheel_cmd", "plant-sim", 20.0),
    ] {
        let rate = topic(&late, name, service)["rate_hz"].as_f64().unwrap();
        assert!(
            (rate - hz).abs() <= 0.05 * hz,
            "{name} at {service}: {rate} Hz, expected {hz}"
        );
    }
    // The 50 ms loop never overran.
    let control = late["loops"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == "control")
        .unwrap();
    assert_eq!(control["overruns"], 0, "{control}");
    // Resident memory is flat between 5 s and the end.
    for ((name, before), (_, after)) in rss_kb(&early).into_iter().zip(rss_kb(&late)) {
        assert!(
            after <= before + 512,
            "{name}: resident memory grew from {before} to {after} KiB"
        );
    }
    // The real path follows the path the zero-delay simulation predicts.
    let predicted = predicted_path(seconds);
    let real: Vec<Pose> = samples.iter().map(|(_, p)| *p).collect();
    assert!(real.len() > 300, "only {} truth samples", real.len());
    let off: Vec<f64> = real
        .iter()
        .map(|p| distance_to_polyline(&predicted, p.x, p.y))
        .collect();
    let max_off = off.iter().copied().fold(0.0, f64::max);
    let covered = predicted
        .iter()
        .map(|p| distance_to_polyline(&real, p.x, p.y))
        .fold(0.0, f64::max);
    println!(
        "real vs predicted path: max {max_off:.2} cm off the prediction, prediction covered within {covered:.2} cm"
    );
    assert!(
        max_off < 3.0,
        "the real robot left the predicted path by {max_off:.2} cm"
    );
    assert!(
        covered < 3.0,
        "the real robot missed part of the predicted path by {covered:.2} cm"
    );
    let out = stack.stop();
    assert!(out.contains("domain"), "{out}");
}

#[test]
fn control_killed_plant_stops_launcher_restarts_robot_resumes() {
    // A slow first restart, so the standstill between the kill and the restart is visible.
    let stack = Stack::start(
        "kill",
        "[launch]\nrestart-initial-ms = 1500\nrestart-max-ms = 5000\n",
    );
    let truth = TruthRecorder::start(&stack.bus);
    let mut inject = stack.inject(14.0);
    std::thread::sleep(Duration::from_secs(5));
    let pid = stack.stats()["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "control")
        .unwrap()["pid"]
        .as_u64()
        .unwrap();
    // SAFETY: kill on a pid the stack reported, a child of our launcher.
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
    let killed = Instant::now();
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let stats = stack.stats();
    let samples = truth.finish();
    let at = |t: Instant| {
        samples
            .iter()
            .rev()
            .find(|(s, _)| *s <= t)
            .map(|(_, p)| *p)
            .unwrap()
    };
    // Moving before the kill.
    assert!(at(killed).distance(at(killed - Duration::from_secs(1))) > 5.0);
    // Stopped within 3 control periods (150 ms; plus one camera frame and scheduling).
    let still_from = at(killed + Duration::from_millis(250));
    let still_to = at(killed + Duration::from_millis(1300));
    assert!(
        still_from.distance(still_to) < 0.05,
        "the robot moved {:.2} cm without control",
        still_from.distance(still_to)
    );
    // Restarted by the launcher, and the robot resumed.
    let control = stats["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "control")
        .unwrap();
    assert_eq!(control["restarts"], 1, "{control}");
    let last = samples.last().unwrap().1;
    assert!(
        last.distance(still_to) > 10.0,
        "the robot did not resume after the restart"
    );
    let plant = stack.stop();
    assert!(plant.contains("control"), "{plant}");
}

#[test]
fn a_service_started_twice_refuses_clearly() {
    let stack = Stack::start("twice", "");
    let (status, _, err) = run_yonder(
        &["run", "control", "--config", stack.config.to_str().unwrap()],
        Duration::from_secs(20),
    );
    assert!(!status.success());
    assert!(err.contains("already running"), "{err}");
    stack.stop();
}
