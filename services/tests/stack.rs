//! The robot PC stack over real processes and shared memory: `yonder launch` with the
//! simulated plant on an isolated bus, a scripted operator (`yonder inject`), `yonder stats`.
//! Every child has a watchdog; every test checks that no iceoryx2 file of its stack remains.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::*;
use ipc_types::{HasHeader, Header, ROBOT_RANGES_TOPIC, ROBOT_WHEEL_CMD_TOPIC, VISION_POSE_TOPIC};
use std::time::{Duration, Instant};
use teleop::Pose;

/// The headers of what a recorder received.
fn headers<T: HasHeader + Copy + Send>(v: Vec<(Instant, T)>) -> Vec<Header> {
    v.iter().map(|(_, m)| *m.header()).collect()
}

#[test]
fn stack_drives_the_scripted_path_at_configured_rates_and_leaves_nothing() {
    let stack = Stack::start("run", "");
    let truth = TruthRecorder::start(&stack.bus);
    let poses = Recorder::start(&stack.bus, VISION_POSE_TOPIC);
    let ranges = Recorder::start(&stack.bus, ROBOT_RANGES_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let seconds = 15.0;
    let mut inject = stack.inject(seconds);
    std::thread::sleep(Duration::from_secs(5));
    let early = stack.stats();
    std::thread::sleep(Duration::from_secs(3));
    print_latency(
        "stack",
        &stack.stats(),
        &[
            ("vision/pose", "control"),
            ("robot/ranges", "control"),
            ("robot/ranges", "supervisor-feed"),
            ("robot/wheel_cmd", "plant-sim"),
            ("filter/command", "control"),
        ],
    );
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let late = stack.stats();
    let samples = truth.finish();

    // Each topic at its configured rate, counted by the publishers' sequence numbers over what
    // the test recorded: never faster than the schedule, and slower only by the deadlines the
    // publisher's own loop counted as missed (`overruns`), not by a fixed margin that a busy
    // machine breaks.
    let overruns = |service: &str| {
        late["loops"]
            .as_array()
            .unwrap()
            .iter()
            .find(|l| l["service"] == service)
            .unwrap()["overruns"]
            .as_u64()
            .unwrap()
    };
    let check = |name: &str, headers: Vec<Header>, hz: f64, publisher: &str| {
        let (first, last) = (headers[0], *headers.last().unwrap());
        let published = last.seq - first.seq + 1;
        let window_s = (last.publish_ns - first.publish_ns) as f64 * 1e-9;
        let slots = (window_s * hz).round() as u64 + 1;
        let missed = overruns(publisher);
        println!(
            "{name}: {published} published in {window_s:.2} s ({slots} slots at {hz} Hz), \
             {publisher} missed {missed} deadlines"
        );
        assert!(
            published <= slots + 1,
            "{name}: {published} in {slots} slots of {hz} Hz"
        );
        assert!(
            published + missed + 1 >= slots,
            "{name}: {published} in {slots} slots of {hz} Hz, only {missed} deadlines missed"
        );
    };
    check("vision/pose", headers(poses.finish()), 30.0, "plant-sim");
    check("robot/ranges", headers(ranges.finish()), 20.0, "plant-sim");
    check("robot/wheel_cmd", headers(wheels.finish()), 20.0, "control");
    // Every control tick is accounted for: executed or counted as missed, since its start.
    let control = late["loops"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == "control")
        .unwrap();
    let row = service(&late, "control");
    let slots = row["uptime_s"].as_f64().unwrap() * 20.0;
    let accounted =
        (control["ticks"].as_u64().unwrap() + control["overruns"].as_u64().unwrap()) as f64;
    assert!(
        accounted <= slots + 1.0 && accounted > 0.0,
        "{control}: {accounted} ticks executed or missed in {slots:.1} periods"
    );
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
    let (max_off, covered) = path_deviation(&predicted, &real);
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
    // Killed once the robot drives (> 5 cm in its last second), however long the inject's
    // start takes on a busy machine; the bound is a watchdog.
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs(3));
    loop {
        let s = truth.samples();
        let driving = s.last().is_some_and(|&(t, p)| {
            t.duration_since(s[0].0) > Duration::from_secs(1)
                && pose_at(&s, t - Duration::from_secs(1)).distance(p) > 5.0
        });
        if driving {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the robot never drove"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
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
    let at = |t: Instant| pose_at(&samples, t);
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
