//! The robot PC stack with its serial hop, as real processes: `plant-sim --serial` emulates the
//! robot's RF modem and the vision PC on pseudo-terminals (paced at 19 200 and 57 600 bps),
//! `acquisition` opens them by path and bridges them to the bus, exactly as on the robot PC.
//! The stack scenario of `stack.rs` through that hop; line noise on the vision link; the vision
//! device unplugged and plugged back in mid-run. Every child has a watchdog; every test checks
//! that no iceoryx2 file of its stack remains.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::{TempDir, Watched, YONDER, repo, run_yonder, write_config};
use ipc_types::*;
use services::bus::{Bus, BusConfig};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use teleop::Pose;

const SERVICES: [&str; 5] = [
    "plant-sim",
    "acquisition",
    "command-filter",
    "control",
    "supervisor-feed",
];

/// How far the real path may stray from the zero-delay prediction through the serial hop.
/// `stack.rs` allows 3 cm without the hop (1.0–2.1 cm seen). The hop delays every pose by its
/// 4.3 ms on the wire and every setpoint by 8.3 ms, and in the script's turns (9.7 s in near
/// (145, 101), 12.7 s near (195, 108), 5.7 s near (128, 37)) the robot cuts the predicted curve
/// by 1.4–3.0 cm over fifteen runs on the build machine, depending on the phase between the
/// operator's commands and the control ticks.
const PATH_TOLERANCE_CM: f64 = 4.0;

/// `[plant-sim]` keys for serial mode (links relative to the config file), the matching ports,
/// then `extra`. A short reconnect cap, so a replugged device is reopened within 0.2 s.
fn serial_config(extra: &str) -> String {
    format!(
        "serial = true\nrobot-link = \"dev/robot\"\nvision-link = \"dev/vision\"\n\
         [acquisition.robot-port]\npath = \"dev/robot\"\nreconnect-max-ms = 200\n\
         [acquisition.vision-port]\npath = \"dev/vision\"\nreconnect-max-ms = 200\n{extra}"
    )
}

/// Records, on a thread of its own, every `vision/pose` (its pose, and publish − capture: the
/// serial hop) and every `robot/ranges` (publish − origin).
struct HopRecorder {
    stop: Arc<AtomicBool>,
    data: Arc<Mutex<Hops>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Debug, Default, Clone)]
struct Hops {
    poses: Vec<(Instant, Pose)>,
    vision_ns: Vec<i64>,
    ranges_ns: Vec<i64>,
}

impl HopRecorder {
    fn start(bus: &BusConfig) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let data = Arc::new(Mutex::new(Hops::default()));
        let (s, d, cfg) = (stop.clone(), data.clone(), bus.clone());
        let thread = std::thread::spawn(move || {
            let bus = Bus::open(&format!("hops-{}", std::process::id()), &cfg).unwrap();
            let mut poses = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
            let mut ranges = bus.subscriber_on(ROBOT_RANGES_TOPIC).unwrap();
            while !s.load(Ordering::Relaxed) {
                let now = services::clock::monotonic_ns();
                poses.drain(now, |p| {
                    let mut d = d.lock().unwrap();
                    d.poses
                        .push((Instant::now(), Pose::new(p.x_cm, p.y_cm, p.theta_rad)));
                    d.vision_ns
                        .push(stamp_i64(p.header.publish_ns) - stamp_i64(p.capture_ns));
                });
                ranges.drain(now, |r| {
                    d.lock()
                        .unwrap()
                        .ranges_ns
                        .push(stamp_i64(r.header.publish_ns) - stamp_i64(r.header.origin_ns));
                });
                std::thread::sleep(Duration::from_millis(2));
            }
        });
        Self {
            stop,
            data,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> Hops {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        self.data.lock().unwrap().clone()
    }
}

/// (p50, p99, max) of `v`, ms.
fn percentiles_ms(v: &[i64]) -> (f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_unstable();
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize] as f64 / 1e6;
    (at(0.5), at(0.99), at(1.0))
}

/// The topics whose latency the stack tests print, with their readers.
const LATENCY_ROWS: [(&str, &str); 5] = [
    ("vision/pose", "control"),
    ("robot/ranges", "control"),
    ("robot/ranges", "supervisor-feed"),
    ("robot/wheel_cmd", "acquisition"),
    ("filter/command", "control"),
];

/// The number right before `label` in the last line containing both `anchor` and `label`
/// (a service's summary at shutdown is its last such line).
fn number_before(text: &str, anchor: &str, label: &str) -> u64 {
    let line = text
        .lines()
        .rev()
        .find(|l| l.contains(anchor) && l.contains(label))
        .unwrap_or_else(|| panic!("no line with {anchor:?} and {label:?} in:\n{text}"));
    let head = &line[..line.find(label).unwrap()];
    let digits: String = head
        .trim_end()
        .chars()
        .rev()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.chars().rev().collect::<String>().parse().unwrap()
}

/// The stack scenario through the serial hop: the robot drives the zero-delay prediction of the
/// script within [`PATH_TOLERANCE_CM`], at the configured rates, with no bad frame on clean
/// lines; prints the per-topic latency and data age and the measured serial hop.
#[test]
fn serial_stack_drives_the_scripted_path_through_the_serial_hop() {
    let stack = Stack::start_services("ser", &SERVICES, &serial_config(""));
    let truth = TruthRecorder::start(&stack.bus);
    let hops = HopRecorder::start(&stack.bus);
    let seconds = 12.0;
    let mut inject = stack.inject(seconds);
    std::thread::sleep(Duration::from_secs(8));
    let mid = stack.stats();
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let late = stack.stats();
    let samples = truth.finish();
    let hops = hops.finish();

    for (name, svc, hz) in [
        ("vision/pose", "control", 30.0),
        ("robot/ranges", "control", 20.0),
        ("robot/wheel_cmd", "acquisition", 20.0),
        ("vision/pose", "acquisition", 30.0),
        ("robot/ranges", "acquisition", 20.0),
    ] {
        // Never faster than configured; slower only as far as a busy machine makes it (the
        // rates' accuracy is `yonder-bench`'s), so at least half.
        let rate = topic(&mid, name, svc)["rate_hz"].as_f64().unwrap();
        assert!(
            rate <= 1.05 * hz && rate >= 0.5 * hz,
            "{name} at {svc}: {rate} Hz, expected {hz}"
        );
    }
    // The control loop's own timing is `stack.rs`'s business (and a benchmark's); shown here.
    let control = late["loops"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == "control")
        .unwrap();
    println!(
        "serial stack: control loop overruns {}, lateness p99 {:.3} ms",
        control["overruns"],
        control["lateness_ns_p99"].as_u64().unwrap_or(0) as f64 / 1e6
    );
    let acq = service(&late, "acquisition");
    assert_eq!(acq["state"], "running", "{acq}");
    let c = &acq["counters"];
    println!("serial stack: acquisition counters {c}");
    // Clean lines: nothing rejected, nothing lost. (A timeout only says the plant was not
    // scheduled for 100 ms, which a shared VM does now and then.)
    assert_eq!(
        (&c["bad_frames"], &c["reconnects"]),
        (&0.into(), &0.into()),
        "clean lines: {acq}"
    );
    assert!(
        c["bytes_read"].as_u64().unwrap() > 12 * (30 * 25 + 20 * 29) / 2,
        "{acq}"
    );

    // The real path follows the zero-delay prediction as closely as without the hop.
    let predicted = predicted_path(seconds);
    let real: Vec<Pose> = samples.iter().map(|(_, p)| *p).collect();
    assert!(real.len() > 300, "only {} truth samples", real.len());
    let (max_off, covered) = path_deviation(&predicted, &real);
    let t0 = samples[0].0;
    let (worst_off, worst_t, worst) = samples
        .iter()
        .map(|(t, p)| (distance_to_polyline(&predicted, p.x, p.y), *t - t0, *p))
        .fold((0.0, Duration::ZERO, Pose::default()), |a, b| {
            if b.0 > a.0 { b } else { a }
        });
    println!(
        "serial stack: real vs predicted path: max {max_off:.2} cm off the prediction \
         ({worst_off:.2} cm at {:.2} s, ({:.1}, {:.1})), prediction covered within {covered:.2} \
         cm (tolerance {PATH_TOLERANCE_CM} cm)",
        worst_t.as_secs_f64(),
        worst.x,
        worst.y
    );
    assert!(
        max_off < PATH_TOLERANCE_CM,
        "left the predicted path by {max_off:.2} cm"
    );
    assert!(
        covered < PATH_TOLERANCE_CM,
        "missed part of the predicted path by {covered:.2} cm"
    );

    // Per-topic latency (publish → receive) and data age (origin → receive) at each reader,
    // mid-run; the origin of vision/pose is the camera capture, of robot/ranges the sensor
    // read, so their age includes the serial hop.
    print_latency("serial stack", &mid, &LATENCY_ROWS);
    let (v50, v99, vmax) = percentiles_ms(&hops.vision_ns);
    let (r50, r99, rmax) = percentiles_ms(&hops.ranges_ns);
    println!(
        "serial stack: serial hop, capture → published on vision/pose: p50 {v50:.3}, p99 \
         {v99:.3}, max {vmax:.3} ms over {} frames (4.340 ms of it on the wire at 57 600 bps)",
        hops.vision_ns.len()
    );
    println!(
        "serial stack: serial hop, sensor read → published on robot/ranges: p50 {r50:.3}, p99 \
         {r99:.3}, max {rmax:.3} ms over {} frames (15.104 ms on the wire at 19 200 bps)",
        hops.ranges_ns.len()
    );
    // The capture stamp lies before the frame's arrival by at least its time on the wire.
    assert!((4.34..50.0).contains(&v50), "vision hop p50 {v50} ms");
    assert!((15.1..80.0).contains(&r50), "ranges hop p50 {r50} ms");
    let out = stack.stop();
    assert!(out.contains("[acquisition] acquisition: vision"), "{out}");
}

/// Seeded noise on the vision link (bit flips, dropped bytes, garbage bursts): bad frames are
/// counted in `health/acquisition`, frames keep flowing at almost the camera rate, no damaged
/// frame reaches `vision/pose`, and no frame the noise left alone is lost (the parser is back
/// in sync by the next frame).
#[test]
fn serial_stack_noise_on_vision_link_is_counted_and_frames_keep_flowing() {
    let noise = "[plant-sim.vision-link-noise]\nseed = 5\nbit-flip-prob = 3e-4\n\
                 byte-drop-prob = 3e-4\nburst-rate-hz = 2.0\nburst-len-max = 24\n";
    let stack = Stack::start_services("sern", &SERVICES, &serial_config(noise));
    let hops = HopRecorder::start(&stack.bus);
    std::thread::sleep(Duration::from_secs(6));
    let stats = stack.stats();
    let hops = hops.finish();
    let acq = service(&stats, "acquisition");
    let bad = acq["counters"]["bad_frames"].as_u64().unwrap();
    assert!(bad >= 1, "no bad frame counted: {acq}");
    let rate = topic(&stats, "vision/pose", "control")["rate_hz"]
        .as_f64()
        .unwrap();
    // The good frames keep flowing around the damaged ones (at a rate a busy machine lowers).
    assert!(rate >= 10.0, "vision/pose at control: {rate} Hz");
    // The robot stands at its start: every accepted pose is the start pose within the camera's
    // ±1 cm (and 0.01 rad); a damaged frame that passed would be far off.
    assert!(hops.poses.len() > 100, "{} poses", hops.poses.len());
    for (_, p) in &hops.poses {
        assert!(
            (p.x - 30.0).abs() <= 1.01 && (p.y - 40.0).abs() <= 1.01 && p.theta.abs() <= 0.0101,
            "a damaged pose reached vision/pose: {p:?}"
        );
    }
    let out = stack.stop();
    // Accounting from the final logs: frames the sequence numbers say are missing were all
    // touched by the noise, and each left at least one rejected piece.
    let touched = number_before(
        &out,
        "[plant-sim] plant-sim: robot:",
        "vision frames touched",
    );
    let ok = number_before(&out, "[acquisition] acquisition: vision", "frames ok");
    let lost = number_before(
        &out,
        "[acquisition] acquisition: vision",
        "lost by sequence",
    );
    let bad_vision = number_before(&out, "[acquisition] acquisition: vision", "bad (");
    println!(
        "serial noise: {ok} frames ok, {bad_vision} bad frames counted, {lost} lost by \
         sequence, {touched} frames touched by the noise"
    );
    assert!(lost <= touched, "{lost} lost but only {touched} touched");
    assert!(2 * bad_vision >= lost, "{lost} lost, {bad_vision} bad");
    assert!(bad_vision >= bad.min(1));
}

/// Unplug: the vision pty is closed (its symlink removed) mid-run and recreated 2.5 s later.
/// Control holds the robot while the pose is missing, the gap shows in `yonder stats`
/// (degraded states, vision/pose rate down), acquisition reopens the device (reconnects ≥ 1)
/// without a restart, and the robot drives on.
#[test]
fn serial_stack_vision_unplugged_robot_held_then_resumes() {
    let stack = Stack::start_services("seru", &SERVICES, &serial_config(""));
    let truth = TruthRecorder::start(&stack.bus);
    let mut inject = stack.inject(14.0);
    std::thread::sleep(Duration::from_secs(5));
    let marker = stack.dir.0.join("dev/vision.unplug");
    std::fs::write(&marker, b"").unwrap();
    let unplugged = Instant::now();
    std::thread::sleep(Duration::from_millis(1800));
    let gap = stack.stats();
    let until = unplugged + Duration::from_millis(2500);
    std::thread::sleep(until.saturating_duration_since(Instant::now()));
    std::fs::remove_file(&marker).unwrap();
    let replugged = Instant::now();
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let late = stack.stats();
    let samples = truth.finish();
    let at = |t: Instant| pose_at(&samples, t);

    // Moving before the unplug.
    assert!(at(unplugged).distance(at(unplugged - Duration::from_secs(1))) > 5.0);
    // Held from one pose timeout (200 ms, plus the unplug check, a control period and the
    // serial hop) after the unplug until the replug.
    let held_from = at(unplugged + Duration::from_millis(450));
    let held_to = at(replugged);
    println!(
        "serial unplug: moved {:.3} cm in the 450 ms after the unplug, {:.3} cm while held",
        at(unplugged).distance(held_from),
        held_from.distance(held_to)
    );
    assert!(
        held_from.distance(held_to) < 0.05,
        "the robot moved {:.2} cm without vision",
        held_from.distance(held_to)
    );
    // The gap in stats: both degraded, the pose rate down.
    for name in ["acquisition", "control"] {
        assert_eq!(service(&gap, name)["state"], "degraded", "{name}: {gap}");
    }
    let gap_rate = topic(&gap, "vision/pose", "control")["rate_hz"]
        .as_f64()
        .unwrap();
    let late_rate = topic(&late, "vision/pose", "control")["rate_hz"]
        .as_f64()
        .unwrap();
    println!(
        "serial unplug: vision/pose at control {gap_rate} Hz during the gap, {late_rate} Hz after"
    );
    assert!(gap_rate < 15.0, "{gap_rate} Hz during the gap");
    // Flowing again after the replug: how close to the camera's 30 Hz depends on how busy the
    // machine is (the rate's accuracy is a benchmark's question), so only well above the gap's.
    assert!(
        late_rate >= 5.0 && late_rate > 2.0 * gap_rate,
        "{late_rate} Hz after, {gap_rate} Hz during the gap"
    );
    // Reopened without a restart; the robot drove on.
    let acq = service(&late, "acquisition");
    assert!(
        acq["counters"]["reconnects"].as_u64().unwrap() >= 1,
        "{acq}"
    );
    assert!(acq["warnings"].as_u64().unwrap() >= 1, "{acq}");
    assert_eq!(
        (&acq["restarts"], &acq["state"]),
        (&0.into(), &"running".into()),
        "{acq}"
    );
    let last = samples.last().unwrap().1;
    assert!(
        last.distance(held_to) > 10.0,
        "the robot did not resume: {:.2} cm after the replug",
        last.distance(held_to)
    );
    let out = stack.stop();
    assert!(out.contains("plant-sim: vision device unplugged"), "{out}");
    assert!(
        out.contains("plant-sim: vision device plugged back in"),
        "{out}"
    );
    assert!(
        out.contains("acquisition: vision") && out.contains("lost ("),
        "{out}"
    );
}

/// `yonder run plant-sim --serial` overrides `serial = false` before the configuration's rules
/// apply: the same file is refused without the flag (acquisition and a plant-sim on the bus),
/// and with it the plant creates its two simulated devices behind the configured links, and
/// removes them when it stops.
#[test]
fn run_plant_sim_serial_flag_overrides_the_config() {
    let dir = TempDir::new("serflag");
    let bus = BusConfig::isolated("sf");
    let extra = format!(
        "[plant-sim]\nmap = \"{}\"\nrobot-link = \"dev/robot\"\nvision-link = \"dev/vision\"\n\
         [acquisition.robot-port]\npath = \"dev/robot\"\n\
         [acquisition.vision-port]\npath = \"dev/vision\"\n",
        repo("maps/thesis-sim.toml").display()
    );
    let config = write_config(&dir, &bus, &["plant-sim", "acquisition", "control"], &extra);
    let config_arg = config.to_str().unwrap();
    let (status, _, err) = run_yonder(
        &["run", "plant-sim", "--config", config_arg],
        Duration::from_secs(20),
    );
    assert!(!status.success());
    assert!(
        err.contains("[plant-sim] serial = false: acquisition and a plant-sim on the bus"),
        "{err}"
    );
    let (status, _, err) = run_yonder(
        &["run", "control", "--serial", "--config", config_arg],
        Duration::from_secs(20),
    );
    assert!(!status.success());
    assert!(err.contains("--serial is a plant-sim option"), "{err}");

    let child = std::process::Command::new(YONDER)
        .args(["run", "plant-sim", "--serial", "--config", config_arg])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut plant = Watched::new(child);
    plant.wait_for_stderr(Duration::from_secs(20), |e| e.contains("serial mode"));
    for name in ["robot", "vision"] {
        let link = dir.0.join("dev").join(name);
        let target = std::fs::read_link(&link).unwrap();
        assert!(
            target.starts_with("/dev/pts"),
            "{name} -> {}",
            target.display()
        );
    }
    plant.signal(libc::SIGINT);
    let status = plant.wait(Duration::from_secs(20));
    assert!(status.success(), "{}", plant.stderr());
    for name in ["robot", "vision"] {
        assert!(
            std::fs::symlink_metadata(dir.0.join("dev").join(name)).is_err(),
            "{name} link left behind"
        );
    }
    bus.remove_domain().unwrap();
}
