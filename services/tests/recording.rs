//! Recording, replay and the live view over real processes and shared memory: `yonder record`
//! (as a service of the stack and on its own), `yonder replay`, the Foxglove WebSocket server,
//! `yonder config iox2` and `yonder experiment --record`. Every recording is read back with the
//! `mcap` crate and with an independent reader (Python's `mcap` package,
//! `tests/py/mcap_read.py`; installed by `.ci/run`, and a loud skip where it is missing
//! outside CI). Every child has a watchdog; every stack runs on its own bus.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::*;
use ipc_types::*;
use services::operator::config::OperatorConfig;
use services::recording::codec::BusJson;
use services::recording::reader::{ReadOutcome, read_file};
use services::shutdown::Shutdown;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use teleop::Pose;

/// The tests that run stacks take turns: two stacks on two cores already compete with the
/// machine's other work, and the replayed path is compared with a tolerance.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// The reader of `tests/py/mcap_read.py`, or `None` (after saying so) where Python's `mcap` is
/// missing outside CI. In CI (`CI` set) a missing package fails the test.
fn python_read(path: &Path) -> Option<serde_json::Value> {
    let have = Command::new("python3")
        .args(["-c", "import mcap"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !have {
        assert!(
            std::env::var_os("CI").is_none(),
            "Python's mcap package is missing: .ci/run installs it (pip install mcap)"
        );
        println!(
            "SKIP the independent reader: Python's mcap package is not installed (pip install mcap)"
        );
        return None;
    }
    let out = Command::new("python3")
        .arg(repo("services/tests/py/mcap_read.py"))
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "mcap_read.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

/// The final `/recorder/stats` of a recording: topic → (received, missed, queue_full, written).
fn final_stats(r: &ReadOutcome) -> BTreeMap<String, [u64; 4]> {
    let last = r
        .messages
        .iter()
        .rev()
        .find(|m| m.topic == "/recorder/stats")
        .expect("no /recorder/stats in the recording");
    let v: serde_json::Value = serde_json::from_slice(&last.data).unwrap();
    assert_eq!(v["final"], true, "the last stats are the final ones");
    v["topics"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(t, c)| {
            let n = |k: &str| c[k].as_u64().unwrap();
            (
                t.clone(),
                [n("received"), n("missed"), n("queue_full"), n("written")],
            )
        })
        .collect()
}

/// Header sequence numbers of `topic`'s messages, in file order.
fn seqs(r: &ReadOutcome, topic: &str) -> Vec<u64> {
    r.messages
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            v["header"]["seq"].as_u64().unwrap()
        })
        .collect()
}

/// Log times never go back on any channel.
fn assert_monotonic_per_channel(r: &ReadOutcome) {
    let mut last: BTreeMap<&str, u64> = BTreeMap::new();
    for m in &r.messages {
        let l = last.entry(m.topic.as_str()).or_default();
        assert!(m.log_ns >= *l, "{}: log time went back", m.topic);
        *l = m.log_ns;
    }
}

/// What the Rust reading and the independent reading must agree on.
fn assert_readers_agree(r: &ReadOutcome, py: &serde_json::Value) {
    let counts = r.counts();
    let py_counts: BTreeMap<String, u64> = py["messages"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
        .collect();
    assert_eq!(
        counts
            .iter()
            .map(|(k, v)| ((*k).to_owned(), *v))
            .collect::<BTreeMap<_, _>>(),
        py_counts,
        "the two readers count different messages"
    );
    for (t, ok) in py["monotonic"].as_object().unwrap() {
        assert_eq!(ok, true, "{t}: not monotonic for the Python reader");
    }
}

/// The simulated stack with the gateway and the recorder on a free loopback port with a fresh
/// key; `record` is the `[record]` section.
fn gateway_stack_with_recorder(tag: &str, record: &str) -> (Stack, SocketAddr) {
    let mut services = GATEWAY_SERVICES.to_vec();
    services.push("record");
    let (stack, _keys, gateway) =
        Stack::start_with_gateway_services(tag, &services, record, &[], &[]);
    (stack, gateway)
}

/// The stack with gateway and recorder, driven by the real operator over UDP.
#[test]
fn recorded_operator_run_reads_back_complete_with_both_readers() {
    let _turn = one_at_a_time();
    let keep = TempDir::new("recop-files");
    let path = keep.0.join("run.mcap");
    let (stack, gateway) = gateway_stack_with_recorder(
        "recop",
        &format!("[record]\nout = \"{}\"\nchunk-ms = 500\n", path.display()),
    );
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        8.0,
        "",
    );
    let run =
        services::operator::run_with(&OperatorConfig::load(&op).unwrap(), false, &Shutdown::new())
            .unwrap();
    assert!(run.metrics.commands_executed > 10, "{:?}", run.metrics);
    let out = stack.stop();
    assert!(path.is_file(), "no recording; launcher said:\n{out}");
    let r = read_file(&path).unwrap();
    assert_eq!(
        r.torn, None,
        "a recorder stopped by SIGTERM finishes its file"
    );
    assert_eq!(r.metadata.get("site").map(String::as_str), Some("robot"));
    let counts = r.counts();
    println!("recorded: {counts:?}");
    // Every topic of the stack, and the views.
    for t in [
        "vision/pose",
        "robot/ranges",
        "robot/wheel_cmd",
        "operator/command",
        "filter/command",
        "remote/feedback",
        "link/state",
        "sim/truth",
        "health/plant-sim",
        "health/command-filter",
        "health/control",
        "health/supervisor-feed",
        "health/gateway",
        "/robot/pose",
        "/tf",
        "/map",
        "/link",
        "/timing/control/control",
        "/recorder/stats",
    ] {
        assert!(
            counts.get(t).copied().unwrap_or(0) > 0,
            "no {t} in {counts:?}"
        );
    }
    assert_monotonic_per_channel(&r);
    // Counts: every sequence number between the first and the last recorded is there, except
    // the ones the recorder reports missed; everything read was written.
    let stats = final_stats(&r);
    for (topic, [received, missed, queue_full, written]) in &stats {
        let s = seqs(&r, topic);
        assert_eq!(s.len() as u64, *written, "{topic}: file and stats disagree");
        assert_eq!(*received, written + queue_full, "{topic}");
        if s.is_empty() {
            continue;
        }
        assert!(
            s.windows(2).all(|w| w[1] > w[0]),
            "{topic}: sequence out of order"
        );
        let span = s.last().unwrap() - s[0] + 1;
        assert_eq!(
            span - s.len() as u64,
            *missed + queue_full,
            "{topic}: gaps other than the reported misses"
        );
    }
    // Against what the stack published: the last health report of each publisher in the
    // file counts its samples sent; the recording holds all of them up to that report.
    let mut checked = 0;
    for m in r.messages.iter().filter(|m| m.topic.starts_with("health/")) {
        let h = HealthV1::from_json_bytes(&m.data).unwrap();
        for t in h
            .topics()
            .iter()
            .filter(|t| t.role == ROLE_PUBLISHER && t.count > 0)
        {
            if let Some(s) = stats
                .get(t.topic())
                .filter(|_| !t.topic().starts_with("health/"))
            {
                let got = seqs(&r, t.topic());
                assert!(
                    got.last().copied().unwrap_or(0) + 1 >= t.count,
                    "{}: the publisher had sent {} by its report, the file ends at seq {:?}",
                    t.topic(),
                    t.count,
                    got.last()
                );
                let _ = s;
                checked += 1;
            }
        }
    }
    assert!(
        checked > 10,
        "publisher counts were checked only {checked} times"
    );
    if let Some(py) = python_read(&path) {
        assert_eq!(py["error"], serde_json::Value::Null, "{py}");
        assert_eq!(
            py["summary_message_count"].as_u64(),
            Some(r.messages.len() as u64)
        );
        assert_eq!(
            py["schemas"]["vision/pose"],
            serde_json::json!(["yonder.v1.VisionPose", "jsonschema", "json"])
        );
        assert_eq!(py["schemas"]["/robot/pose"][0], "foxglove.PoseInFrame");
        assert_readers_agree(&r, &py);
    }
}

fn record_child(stack: &Stack, out: &Path, extra: &[&str]) -> Watched {
    let mut args = vec![
        "record".to_owned(),
        "--config".to_owned(),
        stack.config.display().to_string(),
        "--out".to_owned(),
        out.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    Watched::new(
        Command::new(YONDER)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

#[test]
fn sigkilled_recorder_leaves_a_file_readable_to_its_last_chunk() {
    let _turn = one_at_a_time();
    let stack = Stack::start("reckill", "[record]\nchunk-ms = 200\n");
    let keep = TempDir::new("reckill-files");
    let path = keep.0.join("killed.mcap");
    let rec = record_child(&stack, &path, &[]);
    rec.wait_for_stderr(Duration::from_secs(20), |e| e.contains("record: writing"));
    let mut inject = stack.inject(6.0);
    std::thread::sleep(Duration::from_secs(4));
    rec.signal(libc::SIGKILL);
    let _ = inject.wait(Duration::from_secs(60));
    let r = read_file(&path).unwrap();
    assert!(r.torn.is_some(), "a killed recorder leaves no footer");
    let poses = r.counts().get("vision/pose").copied().unwrap_or(0);
    // About 4 s at 30 Hz were recorded; at most the last open chunk (200 ms) and the
    // unwritten queue are lost. The bound is loose: the machine may be busy.
    assert!(poses >= 30, "only {poses} poses survived: {:?}", r.counts());
    assert_monotonic_per_channel(&r);
    if let Some(py) = python_read(&path) {
        assert_readers_agree(&r, &py);
    }
    stack.stop();
}

/// The payload of a bus message without what a replay changes: the header and the stamps.
fn comparable(topic: &str, data: &[u8]) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_slice(data).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("header");
    for k in [
        "capture_ns",
        "pose_origin_ns",
        "operator_send_ns",
        "arrival_ns",
        "issue_ns",
        "emit_ns",
        "pose_ns",
        "last_rx_ns",
    ] {
        o.remove(k);
    }
    if topic.starts_with("health/") {
        // Health reports carry the replaying process's own state only in the header.
        o.remove("uptime_ns");
    }
    v
}

#[test]
fn replay_onto_an_empty_bus_reproduces_the_topic_sequence() {
    let _turn = one_at_a_time();
    let stack = Stack::start("recrep", "[record]\nchunk-ms = 200\n");
    let keep = TempDir::new("recrep-files");
    let original = keep.0.join("original.mcap");
    let mut rec = record_child(&stack, &original, &[]);
    rec.wait_for_stderr(Duration::from_secs(20), |e| e.contains("record: writing"));
    let mut inject = stack.inject(5.0);
    assert!(inject.wait(Duration::from_secs(60)).success());
    rec.signal(libc::SIGINT);
    assert!(
        rec.wait(Duration::from_secs(20)).success(),
        "{}",
        rec.stderr()
    );
    stack.stop();
    let a = read_file(&original).unwrap();
    assert_eq!(a.torn, None);
    let topics: Vec<String> = a
        .counts()
        .keys()
        .filter(|t| !t.starts_with('/'))
        .map(|t| (*t).to_owned())
        .collect();

    // An empty bus with a recorder of the same topics on it.
    let dir = TempDir::new("recrep2");
    let bus = services::bus::BusConfig {
        root_path: dir.0.join("iox"),
        prefix: format!("yr{}", std::process::id()),
    };
    let list: Vec<String> = topics.iter().map(|t| format!("{t:?}")).collect();
    let config = write_config(
        &dir,
        &bus,
        &["command-filter"],
        &format!("[record]\ntopics = [{}]\n", list.join(", ")),
    );
    let replayed = dir.0.join("replayed.mcap");
    let mut rec2 = Watched::new(
        Command::new(YONDER)
            .args([
                "record",
                "--config",
                config.to_str().unwrap(),
                "--out",
                replayed.to_str().unwrap(),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    rec2.wait_for_stderr(Duration::from_secs(20), |e| e.contains("record: writing"));
    let (status, out, err) = run_yonder(
        &[
            "replay",
            original.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--speed",
            "1",
            "--wait-subscribers",
            "1",
        ],
        Duration::from_secs(60),
    );
    assert!(status.success(), "replay failed: {err}");
    assert!(out.contains("replayed"), "{out}");
    rec2.signal(libc::SIGINT);
    assert!(
        rec2.wait(Duration::from_secs(20)).success(),
        "{}",
        rec2.stderr()
    );
    let b = read_file(&replayed).unwrap();
    let stats = final_stats(&b);

    // Per topic: the replayed k-th message (seq k of the replaying publisher) is the k-th
    // recorded one, apart from what a replay changes.
    for t in &topics {
        let orig: Vec<&[u8]> = a
            .messages
            .iter()
            .filter(|m| &m.topic == t)
            .map(|m| m.data.as_slice())
            .collect();
        let got: Vec<(u64, &[u8])> = b
            .messages
            .iter()
            .filter(|m| &m.topic == t)
            .map(|m| {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                (v["header"]["seq"].as_u64().unwrap(), m.data.as_slice())
            })
            .collect();
        let lost = stats[t][1];
        assert_eq!(
            got.len() as u64 + lost,
            orig.len() as u64,
            "{t}: replayed {} of {}",
            got.len(),
            orig.len()
        );
        for (k, data) in got {
            assert_eq!(
                comparable(t, data),
                comparable(t, orig[k as usize]),
                "{t}: message {k} differs"
            );
        }
    }
    // Across topics: the replay publishes in recorded order, and its publisher stamps each
    // message when it sends it (the MCAP publish time), so ordered by publish time the replayed
    // messages are the recorded ones in recorded order. (Receive times cannot show this: a
    // recorder reads its topics one after the other, so two topics read in one poll can swap.)
    let mut order_a: Vec<(String, u64, u64)> = Vec::new();
    let mut seen: BTreeMap<&str, u64> = BTreeMap::new();
    for m in a.messages.iter().filter(|m| !m.topic.starts_with('/')) {
        let k = seen.entry(m.topic.as_str()).or_default();
        order_a.push((m.topic.clone(), *k, m.log_ns));
        *k += 1;
    }
    order_a.sort_by_key(|(_, _, log)| *log);
    let rank: BTreeMap<(String, u64), usize> = order_a
        .iter()
        .enumerate()
        .map(|(i, (t, k, _))| ((t.clone(), *k), i))
        .collect();
    let mut replayed_by_seq: Vec<(u64, usize)> = Vec::new();
    for m in b.messages.iter().filter(|m| !m.topic.starts_with('/')) {
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let k = v["header"]["seq"].as_u64().unwrap();
        assert_eq!(m.publish_ns, v["header"]["publish_ns"].as_u64().unwrap());
        replayed_by_seq.push((m.publish_ns, rank[&(m.topic.clone(), k)]));
    }
    replayed_by_seq.sort_unstable();
    let out_of_order = replayed_by_seq
        .windows(2)
        .filter(|w| w[1].1 <= w[0].1)
        .count();
    assert_eq!(
        out_of_order, 0,
        "the replay changed the recorded order {out_of_order} times"
    );
    assert!(
        replayed_by_seq.len() > 200,
        "only {} messages replayed",
        replayed_by_seq.len()
    );
}

/// Makes the controller announce a new epoch now, as a new operator session would: `yonder
/// inject` learns the epoch from that announcement (`remote/feedback` keeps the last one),
/// and the controller's start-up announcement may have come before supervisor-feed
/// subscribed. Waits until the announcement is on `robot/wheel_cmd`.
fn announce_a_new_epoch(stack: &Stack) {
    let bus = services::bus::Bus::open("test-session", &stack.bus).unwrap();
    let mut wheel = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
    let mut commands = bus.publisher_on(OPERATOR_COMMAND_TOPIC).unwrap();
    let resync = OperatorCommandV2 {
        kind: CommandKind::Resync as u8,
        ..Default::default()
    };
    commands
        .publish(resync, services::clock::monotonic_ns())
        .unwrap();
    let t0 = Instant::now();
    loop {
        let mut seen = false;
        wheel.drain(services::clock::monotonic_ns(), |w| {
            seen |= w.flags & WheelCmdV2::RESYNC != 0 && w.resync_reason == 6;
        });
        if seen {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no new epoch announced"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits until the simulated robot has not moved for a second (at most 30 s): a loaded
/// machine may still be executing the last commands when their sender is done.
fn wait_until_still(truth: &TruthRecorder) {
    let t0 = Instant::now();
    loop {
        let s = truth.samples();
        if let Some((last_t, last)) = s.last() {
            let still_since = s
                .iter()
                .rev()
                .take_while(|(_, p)| p.distance(*last) < 0.01)
                .last()
                .map_or(*last_t, |(t, _)| *t);
            if last_t.duration_since(still_since) >= Duration::from_secs(1) {
                return;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the robot never came to rest"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The tolerance of the replayed path: twice the stack's own path bound (`tests/stack.rs` holds
/// the robot within 3 cm of the zero-delay prediction; each of the two runs may be that far
/// off, on opposite sides). Both plants run without measurement noise, so what differs between
/// the runs is when each command arrived relative to the 50 ms ticks and how promptly the
/// plant and the controller ran: measured here 0.6 to 2.3 cm with the machine's load below
/// 10, 4.1 and 5.3 cm at a load of 20 with other stacks' real-time processes competing.
const REPLAY_PATH_TOLERANCE_CM: f64 = 6.0;

/// A plant-sim without measurement noise.
const NOISELESS: &str = "noise = { pose-cm = 0.0, heading-rad = 0.0, range-cm = 0.0 }\n";

#[test]
fn replayed_commands_drive_a_fresh_stack_along_the_recorded_path() {
    let _turn = one_at_a_time();
    let seconds = 12.0;
    // The recorded run: `yonder inject` on a noiseless plant.
    let a = Stack::start("recpa", NOISELESS);
    announce_a_new_epoch(&a);
    let keep = TempDir::new("recpa-files");
    let path = keep.0.join("drive.mcap");
    let mut rec = record_child(&a, &path, &["--topics", "operator/command,sim/truth"]);
    rec.wait_for_stderr(Duration::from_secs(20), |e| e.contains("record: writing"));
    let truth_a = TruthRecorder::start(&a.bus);
    let mut inject = a.inject(seconds);
    assert!(
        inject.wait(Duration::from_secs(90)).success(),
        "{}",
        inject.stderr()
    );
    wait_until_still(&truth_a);
    drop(truth_a);
    rec.signal(libc::SIGINT);
    assert!(
        rec.wait(Duration::from_secs(20)).success(),
        "{}",
        rec.stderr()
    );
    a.stop();
    let recorded = read_file(&path).unwrap();
    let recorded_path: Vec<Pose> = recorded
        .messages
        .iter()
        .filter(|m| m.topic == "sim/truth")
        .map(|m| {
            let p = VisionPoseV1::from_json_bytes(&m.data).unwrap();
            Pose::new(p.x_cm, p.y_cm, p.theta_rad)
        })
        .collect();
    assert!(
        recorded.counts()["operator/command"] > 20,
        "{:?}",
        recorded.counts()
    );

    let b = Stack::start("recpb", NOISELESS);
    let truth = TruthRecorder::start(&b.bus);
    let (status, out, err) = run_yonder(
        &[
            "replay",
            path.to_str().unwrap(),
            "--config",
            b.config.to_str().unwrap(),
            "--topics",
            "operator/command",
        ],
        Duration::from_secs(90),
    );
    assert!(status.success(), "replay failed: {err}");
    assert!(
        out.contains("rebased"),
        "commands must be sent in the live controller's epoch: {out}"
    );
    wait_until_still(&truth);
    let replayed: Vec<Pose> = truth.finish().iter().map(|(_, p)| *p).collect();
    b.stop();
    let (off, covered) = path_deviation(&recorded_path, &replayed);
    let worst = recorded_path
        .iter()
        .enumerate()
        .map(|(i, p)| (i, distance_to_polyline(&replayed, p.x, p.y)))
        .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
    println!(
        "worst recorded point {} of {} at {:?}; replayed {} poses, ends at {:?}",
        worst.0,
        recorded_path.len(),
        recorded_path[worst.0],
        replayed.len(),
        replayed.last()
    );
    println!(
        "replayed path: max {off:.2} cm off the recorded one, recorded covered within {covered:.2} cm"
    );
    let travelled = recorded_path
        .first()
        .unwrap()
        .distance(*recorded_path.last().unwrap());
    assert!(
        travelled > 30.0,
        "the recorded robot barely moved ({travelled:.1} cm): the recorded run itself failed"
    );
    assert!(
        off < REPLAY_PATH_TOLERANCE_CM,
        "the replayed robot left the recorded path by {off:.2} cm"
    );
    assert!(
        covered < REPLAY_PATH_TOLERANCE_CM,
        "the replayed robot missed the recorded path by {covered:.2} cm"
    );
}

#[test]
fn replay_refuses_a_bus_with_live_publishers_and_a_damaged_file() {
    let _turn = one_at_a_time();
    let stack = Stack::start("recref", "");
    // A recording of vision/pose, written here with the library.
    let file = stack.dir().join("poses.mcap");
    {
        let mut w = services::recording::writer::RecordingWriter::new(
            &file,
            Default::default(),
            Default::default(),
        );
        let ch = w.channel(
            VISION_POSE,
            VisionPoseV1::SCHEMA_NAME,
            &VisionPoseV1::json_schema(),
        );
        for k in 0..10u64 {
            let p = VisionPoseV1 {
                frame: k,
                quality: 90,
                ..Default::default()
            };
            w.write(
                ch,
                k as u32,
                k * 1_000_000,
                k * 1_000_000,
                &p.to_json_bytes(),
            )
            .unwrap();
        }
        w.finish().unwrap();
    }
    let (status, _, err) = run_yonder(
        &[
            "replay",
            file.to_str().unwrap(),
            "--config",
            stack.config.to_str().unwrap(),
            "--lead-ms",
            "0",
        ],
        Duration::from_secs(30),
    );
    assert!(!status.success());
    assert!(
        err.contains("topic vision/pose already has its publisher")
            && err.contains("Nothing was published"),
        "{err}"
    );

    // A damaged message: refused before anything is published, naming message and field.
    let bad = stack.dir().join("bad.mcap");
    {
        let mut w = services::recording::writer::RecordingWriter::new(
            &bad,
            Default::default(),
            Default::default(),
        );
        let ch = w.channel(
            OPERATOR_COMMAND,
            OperatorCommandV2::SCHEMA_NAME,
            &OperatorCommandV2::json_schema(),
        );
        let good = OperatorCommandV2 {
            kind: CommandKind::Command as u8,
            ..Default::default()
        };
        w.write(ch, 0, 1, 1, &good.to_json_bytes()).unwrap();
        let mut v = good.to_json();
        v["v_cm_s"] = serde_json::json!("fast");
        w.write(ch, 1, 2, 2, v.to_string().as_bytes()).unwrap();
        w.finish().unwrap();
    }
    let (status, _, err) = run_yonder(
        &[
            "replay",
            bad.to_str().unwrap(),
            "--config",
            stack.config.to_str().unwrap(),
            "--lead-ms",
            "0",
        ],
        Duration::from_secs(30),
    );
    assert!(!status.success());
    assert!(
        err.contains("message 1") && err.contains("field `v_cm_s` = \"fast\""),
        "{err}"
    );
    // Nothing reached the bus: the command filter saw no command.
    let s = stack.stats();
    assert_eq!(
        topic(&s, "operator/command", "command-filter")["rate_hz"],
        0.0,
        "{s}"
    );
    stack.stop();
}

fn ws_connect(addr: SocketAddr) -> tungstenite::WebSocket<std::net::TcpStream> {
    use tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let stream = std::net::TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let (ws, resp) = tungstenite::client(req, stream).unwrap();
    assert_eq!(
        resp.headers()["Sec-WebSocket-Protocol"],
        "foxglove.websocket.v1"
    );
    ws
}

fn read_json(ws: &mut tungstenite::WebSocket<std::net::TcpStream>) -> serde_json::Value {
    loop {
        match ws.read().unwrap() {
            tungstenite::Message::Text(t) => return serde_json::from_str(t.as_str()).unwrap(),
            tungstenite::Message::Binary(_) => {}
            _ => {}
        }
    }
}

#[test]
fn live_foxglove_view_serves_decodable_poses_and_shrugs_off_bad_clients() {
    let _turn = one_at_a_time();
    let stack = Stack::start("recfox", "");
    let rec = record_child(
        &stack,
        &stack.dir().join("unused.mcap"),
        &["--live-only", "--foxglove", "127.0.0.1:0"],
    );
    rec.wait_for_stderr(Duration::from_secs(20), |e| {
        e.contains("Foxglove view on ws://")
    });
    let err = rec.stderr();
    let addr: SocketAddr = err
        .split("Foxglove view on ws://")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();

    // Hostile clients first: none of them may take the server down.
    {
        use std::io::Write;
        let mut raw = std::net::TcpStream::connect(addr).unwrap();
        raw.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut junk = std::net::TcpStream::connect(addr).unwrap();
        junk.write_all(&[0xffu8; 4096]).unwrap();
        // A WebSocket without the subprotocol is refused in the handshake.
        let plain = std::net::TcpStream::connect(addr).unwrap();
        assert!(tungstenite::client(format!("ws://{addr}"), plain).is_err());
    }
    let mut ws = ws_connect(addr);
    let info = read_json(&mut ws);
    assert_eq!(info["op"], "serverInfo");
    assert_eq!(
        info["capabilities"],
        serde_json::json!([]),
        "read-only: no capabilities"
    );
    let mut channels: BTreeMap<String, u64> = BTreeMap::new();
    let t0 = Instant::now();
    while !(channels.contains_key("/robot/pose") && channels.contains_key("vision/pose")) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "not advertised: {channels:?}"
        );
        let adv = read_json(&mut ws);
        if adv["op"] == "advertise" {
            for c in adv["channels"].as_array().unwrap() {
                channels.insert(
                    c["topic"].as_str().unwrap().to_owned(),
                    c["id"].as_u64().unwrap(),
                );
            }
        }
    }
    // A client trying to publish is told off and ignored.
    ws.send(tungstenite::Message::binary(vec![1u8, 2, 3]))
        .unwrap();
    ws.send(tungstenite::Message::text(
        r#"{"op":"advertise","channels":[]}"#,
    ))
    .unwrap();
    ws.send(tungstenite::Message::text(format!(
        r#"{{"op":"subscribe","subscriptions":[{{"id":1,"channelId":{}}},{{"id":2,"channelId":{}}}]}}"#,
        channels["/robot/pose"], channels["vision/pose"]
    )))
    .unwrap();
    let mut statuses = 0;
    let (mut foxglove_poses, mut bus_poses) = (0, 0);
    while foxglove_poses < 5 || bus_poses < 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "poses: {foxglove_poses} / {bus_poses}"
        );
        match ws.read().unwrap() {
            tungstenite::Message::Binary(b) => {
                assert_eq!(b[0], 1, "messageData opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let payload = &b[13..];
                match sub {
                    1 => {
                        let v: serde_json::Value = serde_json::from_slice(payload).unwrap();
                        let x = v["pose"]["position"]["x"].as_f64().unwrap();
                        // The robot starts at (30, 40) cm in a 312 × 153 cm room.
                        assert!((0.0..=3.12).contains(&x), "{v}");
                        foxglove_poses += 1;
                    }
                    2 => {
                        let p = VisionPoseV1::from_json_bytes(payload).unwrap();
                        assert!(p.quality > 0 && (p.x_cm - 30.0).abs() < 5.0, "{p:?}");
                        bus_poses += 1;
                    }
                    other => panic!("unsubscribed id {other}"),
                }
            }
            tungstenite::Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "status" {
                    statuses += 1;
                }
            }
            _ => {}
        }
    }
    assert!(statuses >= 2, "the publish attempts were not answered");
    // Oversized client message: that client is dropped, the server stays up.
    let mut big = ws_connect(addr);
    let _ = big.send(tungstenite::Message::text("x".repeat(200_000)));
    let mut dropped = false;
    for _ in 0..100 {
        match big.read() {
            Ok(_) => {}
            Err(_) => {
                dropped = true;
                break;
            }
        }
    }
    assert!(dropped, "a 200 kB client message must end that connection");
    let mut again = ws_connect(addr);
    assert_eq!(read_json(&mut again)["op"], "serverInfo");
    drop(rec);
    stack.stop();
}

#[test]
fn config_iox2_describes_the_stacks_bus_for_the_stock_tools() {
    let _turn = one_at_a_time();
    let stack = Stack::start("reciox", "");
    let dir = stack.dir().join("iox2cwd");
    let file = dir.join("config/iceoryx2.toml");
    let (status, _, err) = run_yonder(
        &[
            "config",
            "iox2",
            "--config",
            stack.config.to_str().unwrap(),
            "--out",
            file.to_str().unwrap(),
        ],
        Duration::from_secs(20),
    );
    assert!(status.success(), "{err}");
    let text = std::fs::read_to_string(&file).unwrap();
    let parsed: toml::Value = toml::from_str(&text).unwrap();
    assert_eq!(
        parsed["global"]["root-path"].as_str().map(PathBuf::from),
        Some(stack.bus.root_path.clone()),
        "{text}"
    );
    assert_eq!(
        parsed["global"]["prefix"].as_str(),
        Some(stack.bus.file_prefix().as_str()),
        "{text}"
    );
    // The stock tool, where installed (cargo install iceoryx2-cli --version 0.10.0 --locked):
    // it lists the stack's services with their payload types.
    match Command::new("iox2").arg("--version").output() {
        Ok(o) if o.status.success() => {
            let out = Command::new("iox2")
                .args(["service", "list"])
                .current_dir(&dir)
                .output()
                .unwrap();
            let list = String::from_utf8_lossy(&out.stdout);
            for t in ["vision/pose", "robot/wheel_cmd", "health/control"] {
                assert!(
                    list.contains(&stack.bus.service_name(t)),
                    "iox2 service list:\n{list}"
                );
            }
            let pose = stack.bus.service_name("vision/pose");
            let iox2 = |args: &[&str]| {
                let o = Command::new("iox2")
                    .args(args)
                    .current_dir(&dir)
                    .output()
                    .unwrap();
                assert!(
                    o.status.success(),
                    "iox2 {args:?}: {}",
                    String::from_utf8_lossy(&o.stderr)
                );
                String::from_utf8_lossy(&o.stdout).into_owned()
            };
            let details = iox2(&["service", "details", &pose]);
            assert!(details.contains("yonder::v1::VisionPose"), "{details}");
            let hz = iox2(&["service", "hz", "--timeout", "3", "--format", "JSON", &pose]);
            // One JSON object per second; the last one covers the longest window.
            let rate = serde_json::Deserializer::from_str(&hz)
                .into_iter::<serde_json::Value>()
                .filter_map(Result::ok)
                .last()
                .and_then(|v| v["rate_hz"].as_f64())
                .unwrap_or_else(|| panic!("iox2 service hz printed {hz}"));
            println!("iox2 service hz {pose}: {rate:.1} Hz");
            assert!(rate > 0.0, "{hz}");
        }
        _ => println!(
            "SKIP the iox2 part: iceoryx2-cli is not installed \
             (cargo install iceoryx2-cli --version 0.10.0 --locked)"
        ),
    }
    stack.stop();
}

#[test]
fn experiment_records_each_architecture_in_the_site_schema() {
    let dir = TempDir::new("recexp");
    let (status, _, err) = run_yonder(
        &[
            "experiment",
            repo("scenarios/thesis-sim.toml").to_str().unwrap(),
            "--arch",
            "I,final",
            "--record",
            dir.0.to_str().unwrap(),
        ],
        Duration::from_secs(120),
    );
    assert!(status.success(), "{err}");
    for arch in ["I", "final"] {
        let path = dir.0.join(format!("{arch}.mcap"));
        let r = read_file(&path).unwrap();
        assert_eq!(r.torn, None);
        assert_eq!(
            r.metadata.get("architecture").map(String::as_str),
            Some(arch)
        );
        let c = r.counts();
        assert_eq!(
            c.get("/operator/command").copied(),
            Some(100),
            "{arch}: {c:?}"
        );
        for t in [
            "/virtual/pose",
            "/robot/pose",
            "/tf",
            "/operator/feedback",
            "/link/delay",
            "/map",
            "/map/real",
        ] {
            assert!(
                c.get(t).copied().unwrap_or(0) > 0,
                "{arch}: no {t} in {c:?}"
            );
        }
        assert_monotonic_per_channel(&r);
        if let Some(py) = python_read(&path) {
            assert_eq!(py["error"], serde_json::Value::Null, "{py}");
            assert_readers_agree(&r, &py);
        }
    }
}

/// `yonder run operator` as a child process with `args`, driving `stack` through `gateway`
/// for `seconds` of thesis-sim.
fn operator_child(stack: &Stack, gateway: SocketAddr, seconds: f64, args: &[&str]) -> Watched {
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        seconds,
        "",
    );
    let mut all = vec!["run", "operator", "--config", op.to_str().unwrap()];
    all.extend_from_slice(args);
    Watched::new(
        Command::new(YONDER)
            .args(&all)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

/// The numbers of the operator's `link:` report line: commands, stop datagrams, feedback,
/// clock-sync exchanges.
fn operator_counts(stdout: &str) -> [u64; 4] {
    let line = stdout
        .lines()
        .find(|l| l.starts_with("link: "))
        .unwrap_or_else(|| panic!("no link: line in\n{stdout}"));
    let n: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    [n[0], n[1], n[2], n[3]]
}

/// Messages of `topic` as JSON, in file order.
fn json_of(r: &ReadOutcome, topic: &str) -> Vec<serde_json::Value> {
    r.messages
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

/// The real operator, a child process with `--record` and `--foxglove`, drives the stack with
/// the gateway: its file holds every channel of the site schema, as many commands, feedback,
/// stop datagrams and clock-sync exchanges as its own report counts, monotonic clock-sync
/// stamps and log times, for both readers; a Foxglove client decodes the virtual pose and the
/// feedback poses live.
#[test]
fn operator_records_its_site_and_serves_it_live() {
    let _turn = one_at_a_time();
    let (stack, _keys, gateway) = Stack::start_with_gateway("oprec", "");
    let keep = TempDir::new("oprec-files");
    let path = keep.0.join("operator.mcap");
    let mut op = operator_child(
        &stack,
        gateway,
        8.0,
        &[
            "--record",
            path.to_str().unwrap(),
            "--foxglove",
            "127.0.0.1:0",
        ],
    );
    op.wait_for_stderr(Duration::from_secs(30), |e| {
        e.contains("Foxglove view on ws://")
    });
    let addr: SocketAddr = op
        .stderr()
        .split("Foxglove view on ws://")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let mut ws = ws_connect(addr);
    assert_eq!(read_json(&mut ws)["op"], "serverInfo");
    let adv = read_json(&mut ws);
    assert_eq!(adv["op"], "advertise");
    let id = |topic: &str| {
        adv["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("{topic} not advertised: {adv}"))["id"]
            .as_u64()
            .unwrap()
    };
    ws.send(tungstenite::Message::text(format!(
        r#"{{"op":"subscribe","subscriptions":[{{"id":1,"channelId":{}}},{{"id":2,"channelId":{}}}]}}"#,
        id("/virtual/pose"),
        id("/operator/feedback")
    )))
    .unwrap();
    let (mut virtual_poses, mut feedback) = (0, 0);
    let t0 = Instant::now();
    while virtual_poses < 3 || feedback < 3 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "live: {virtual_poses} virtual poses, {feedback} feedback"
        );
        if let tungstenite::Message::Binary(b) = ws.read().unwrap() {
            assert_eq!(b[0], 1, "messageData opcode");
            let v: serde_json::Value = serde_json::from_slice(&b[13..]).unwrap();
            match u32::from_le_bytes(b[1..5].try_into().unwrap()) {
                1 => {
                    assert_eq!(v["frame_id"], "map");
                    let x = v["pose"]["position"]["x"].as_f64().unwrap();
                    // thesis-sim: a 312 × 153 cm room.
                    assert!((0.0..=3.12).contains(&x), "{v}");
                    virtual_poses += 1;
                }
                2 => {
                    let (x, y) = (v["x_cm"].as_f64().unwrap(), v["y_cm"].as_f64().unwrap());
                    assert!(
                        (0.0..=312.0).contains(&x) && (0.0..=153.0).contains(&y),
                        "{v}"
                    );
                    assert_eq!(v["ranges_cm"].as_array().unwrap().len(), 5, "{v}");
                    assert!(v["j"].as_u64().is_some(), "{v}");
                    feedback += 1;
                }
                other => panic!("unsubscribed id {other}"),
            }
        }
    }
    drop(ws);
    assert!(
        op.wait(Duration::from_secs(60)).success(),
        "{}",
        op.stderr()
    );
    let stdout = op.stdout();
    let [commands, stops, feedback_count, exchanges] = operator_counts(&stdout);
    assert!(
        commands > 10 && feedback_count > 5 && exchanges > 3,
        "{stdout}"
    );
    stack.stop();

    let r = read_file(&path).unwrap();
    assert_eq!(r.torn, None, "a finished operator finishes its file");
    assert_eq!(r.metadata.get("site").map(String::as_str), Some("operator"));
    assert_eq!(
        r.metadata.get("architecture").map(String::as_str),
        Some("final")
    );
    let counts = r.counts();
    println!("operator recording: {counts:?}");
    for t in [
        "/map",
        "/virtual/pose",
        "/virtual/robot",
        "/robot/pose",
        "/tf",
        "/operator/command",
        "/operator/feedback",
        "/supervisor/cells",
        "/link/clock",
        "/link/delay",
        "/link",
        "/operator/events",
        "/recorder/stats",
    ] {
        assert!(
            counts.get(t).copied().unwrap_or(0) > 0,
            "no {t} in {counts:?}"
        );
    }
    let n = |t: &str| counts.get(t).copied().unwrap_or(0);
    assert_eq!(n("/operator/command"), commands, "commands: file vs report");
    assert_eq!(
        n("/operator/feedback"),
        feedback_count,
        "feedback: file vs report"
    );
    assert_eq!(n("/operator/stop"), stops, "stop datagrams: file vs report");
    assert_eq!(
        n("/link/clock"),
        exchanges,
        "clock-sync exchanges: file vs report"
    );
    assert_eq!(n("/robot/pose"), feedback_count);
    assert_eq!(n("/tf"), n("/virtual/pose") + n("/robot/pose"));
    assert_monotonic_per_channel(&r);
    // Command indices are consecutive from the first; clock-sync stamps move forward.
    let idx: Vec<u64> = json_of(&r, "/operator/command")
        .iter()
        .map(|c| c["index"].as_u64().unwrap())
        .collect();
    assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "{idx:?}");
    let clock = json_of(&r, "/link/clock");
    for w in clock.windows(2) {
        for k in ["t1_ns", "t4_ns"] {
            assert!(
                w[1][k].as_i64() > w[0][k].as_i64(),
                "{k}: {} then {}",
                w[0],
                w[1]
            );
        }
    }
    for c in &clock {
        let t: Vec<i64> = ["t1_ns", "t2_ns", "t3_ns", "t4_ns"]
            .iter()
            .map(|k| c[k].as_i64().unwrap())
            .collect();
        assert!(t[3] > t[0] && t[2] >= t[1], "{c}");
        assert!(c["rtt_ms"].as_f64().unwrap() >= 0.0, "{c}");
    }
    assert!(
        clock.iter().any(|c| c["offset_ms"].is_number()),
        "no offset estimate"
    );
    let stats = json_of(&r, "/recorder/stats");
    let last = stats.last().unwrap();
    assert_eq!(last["final"], true, "{last}");
    assert_eq!(
        last["written"]["commands"].as_u64(),
        Some(commands),
        "{last}"
    );
    assert_eq!(
        last["written"]["feedback"].as_u64(),
        Some(feedback_count),
        "{last}"
    );
    assert_eq!(last["waiting"].as_u64(), Some(0), "{last}");
    assert_eq!(last["write_errors"].as_u64(), Some(0), "{last}");
    assert!(last["live"]["clients_served"].as_u64() >= Some(1), "{last}");
    let recorded_line = format!(
        "recorded the operator's site to {} ({} messages)",
        path.display(),
        r.messages.len()
    );
    assert!(stdout.contains(&recorded_line), "{stdout}");
    if let Some(py) = python_read(&path) {
        assert_eq!(py["error"], serde_json::Value::Null, "{py}");
        assert_eq!(
            py["summary_message_count"].as_u64(),
            Some(r.messages.len() as u64)
        );
        assert_eq!(py["schemas"]["/virtual/pose"][0], "foxglove.PoseInFrame");
        assert_eq!(py["schemas"]["/tf"][0], "foxglove.FrameTransform");
        assert_eq!(
            py["schemas"]["/supervisor/cells"][0],
            "foxglove.SceneUpdate"
        );
        assert_eq!(py["schemas"]["/link/clock"][0], "yonder.v1.ClockExchange");
        assert_readers_agree(&r, &py);
    }
}

/// A SIGKILLed operator leaves its recording readable up to the last closed chunk (chunks
/// close every second).
#[test]
fn sigkilled_operator_leaves_its_recording_readable_to_its_last_chunk() {
    let _turn = one_at_a_time();
    let (stack, _keys, gateway) = Stack::start_with_gateway("opkill", "");
    let keep = TempDir::new("opkill-files");
    let path = keep.0.join("killed.mcap");
    let mut op = operator_child(&stack, gateway, 20.0, &["--record", path.to_str().unwrap()]);
    op.wait_for_stderr(Duration::from_secs(30), |e| {
        e.contains("session with the robot")
    });
    // Wait until a few chunks are closed (at least 1 s each), then kill.
    let t0 = Instant::now();
    while std::fs::metadata(&path).map_or(0, |m| m.len()) < 8192 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the file does not grow"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(2));
    op.signal(libc::SIGKILL);
    let _ = op.wait(Duration::from_secs(20));
    stack.stop();
    let r = read_file(&path).unwrap();
    assert!(r.torn.is_some(), "a killed operator leaves no footer");
    assert_eq!(r.metadata.get("site").map(String::as_str), Some("operator"));
    let counts = r.counts();
    println!("killed operator's recording: {counts:?} ({:?})", r.torn);
    assert!(
        counts.get("/operator/command").copied().unwrap_or(0) > 0,
        "{counts:?}"
    );
    assert_monotonic_per_channel(&r);
    let idx: Vec<u64> = json_of(&r, "/operator/command")
        .iter()
        .map(|c| c["index"].as_u64().unwrap())
        .collect();
    assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "{idx:?}");
    if let Some(py) = python_read(&path) {
        assert!(
            py["error"].is_string(),
            "the torn chunk ends the reading: {py}"
        );
        assert_readers_agree(&r, &py);
    }
}

/// The live view has no access control: anywhere but loopback is refused, on the command line
/// and in the config, unless explicitly allowed; the message says what to do.
#[test]
fn operator_foxglove_off_loopback_needs_an_explicit_allowance() {
    let dir = TempDir::new("opfox-public");
    let cfg = dir.0.join("operator.toml");
    let body = format!(
        "[operator]\ngateway = \"127.0.0.1:9\"\nkey-file = \"missing.key\"\n\
         robot-public-key = \"{}\"\nscenario = \"{}\"\nstatus = false\n",
        "8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a",
        repo("scenarios/thesis-sim.toml").display()
    );
    std::fs::write(&cfg, &body).unwrap();
    let c = cfg.to_str().unwrap();
    let (status, _, err) = run_yonder(
        &[
            "run",
            "operator",
            "--config",
            c,
            "--foxglove",
            "0.0.0.0:8765",
        ],
        Duration::from_secs(30),
    );
    assert!(!status.success());
    assert!(
        err.contains("--foxglove 0.0.0.0:8765 is not a loopback address")
            && err.contains("--foxglove-public"),
        "{err}"
    );
    std::fs::write(&cfg, format!("{body}foxglove = \"192.0.2.1:8765\"\n")).unwrap();
    let (status, _, err) = run_yonder(&["run", "operator", "--config", c], Duration::from_secs(30));
    assert!(!status.success());
    assert!(
        err.contains(
            "operator.foxglove = 192.0.2.1:8765: 192.0.2.1:8765 is not a loopback address"
        ),
        "{err}"
    );
    // Allowed explicitly: the config is accepted, and the run gets as far as the key file.
    std::fs::write(
        &cfg,
        format!("{body}foxglove = \"192.0.2.1:8765\"\nfoxglove-public = true\n"),
    )
    .unwrap();
    let (status, _, err) = run_yonder(&["run", "operator", "--config", c], Duration::from_secs(30));
    assert!(!status.success());
    assert!(err.contains("missing.key"), "{err}");
    assert!(!err.contains("loopback"), "{err}");
}
