//! The serial stack over real pseudo-terminals: simulated devices on one side, the reading side
//! opened by its configured path through `ReconnectingPort`, exactly as `acquisition` will.
//! Every loop has a deadline and every thread a shutdown flag, so nothing hangs; assertions
//! are on counts and contents, never on timing.

// The helpers below are test code too; clippy's allow-unwrap-in-tests only sees #[test] fns.
#![allow(clippy::unwrap_used)]

use services::serial::frame::{Decoded, FrameDecoder, FrameStats, MAX_ENCODED_LEN, WireMessage};
use services::serial::port::{PortParams, ReadOutcome, ReconnectingPort};
use services::serial::robot_link::{
    HostToRobot, Lm629Velocity, RobotStatus, RobotToHost, WheelSetpoint,
};
use services::serial::sim_devices::{
    NoiseParams, PoseSample, RobotBody, RobotSense, SimRobot, SimRobotParams, SimVision,
    SimVisionParams,
};
use services::serial::vision::VisionPose;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};
use teleop::kinematics::{Pose, wrap_angle};

const TEST_DEADLINE: Duration = Duration::from_secs(20);

fn temp_link(name: &str) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir()
        .join(format!("yonder-pty-{}-{n}", std::process::id()))
        .join(name)
}

/// Sets the shutdown flag when the test leaves, even by a failed assertion, so device threads
/// end and the test process does not hang.
struct StopOnDrop(Arc<AtomicBool>);
impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// The scripted robot the simulated camera sees in frame `k`.
fn script_pose(k: u32) -> PoseSample {
    let k = f64::from(k);
    PoseSample {
        pose: Pose {
            x: 10.0 + 0.25 * k,
            y: 50.0 - 0.1 * k,
            theta: wrap_angle(0.05 * k),
        },
        quality: (k as u32 % 101) as u8,
    }
}

fn expected_frame(frame: u32) -> VisionPose {
    let s = script_pose(frame);
    VisionPose::from_pose(s.pose, frame, s.quality, 0.0).unwrap()
}

fn vision_reader(link: &PathBuf) -> ReconnectingPort {
    ReconnectingPort::new(PortParams {
        read_timeout_ms: 20,
        reconnect_min_ms: 10,
        reconnect_max_ms: 100,
        ..PortParams::vision(link)
    })
}

/// Reads pose frames until `want` arrived or the deadline passed.
fn read_poses(
    port: &mut ReconnectingPort,
    dec: &mut FrameDecoder<VisionPose>,
    got: &mut Vec<Decoded<VisionPose>>,
    want: usize,
    deadline: Instant,
) {
    while got.len() < want && Instant::now() < deadline {
        port.read_frames(dec, |r| {
            if let Ok(d) = r {
                got.push(d);
            }
        });
    }
}

/// Reads until the line has been quiet for one read timeout.
fn drain_poses(
    port: &mut ReconnectingPort,
    dec: &mut FrameDecoder<VisionPose>,
    got: &mut Vec<Decoded<VisionPose>>,
) {
    for _ in 0..1000 {
        let outcome = port.read_frames(dec, |r| {
            if let Ok(d) = r {
                got.push(d);
            }
        });
        if !matches!(outcome, ReadOutcome::Data(_)) {
            break;
        }
    }
}

fn assert_contents_intact(got: &[Decoded<VisionPose>]) {
    for w in got.windows(2) {
        assert!(
            w[1].seq > w[0].seq,
            "in order: {} then {}",
            w[0].seq,
            w[1].seq
        );
    }
    for d in got {
        assert_eq!(
            d.msg,
            expected_frame(d.msg.frame),
            "frame {} intact",
            d.msg.frame
        );
    }
}

/// Frames the sequence numbers say are missing, including before the first and after the last
/// received frame (which a decoder cannot see as gaps).
fn lost_by_sequence(got: &[Decoded<VisionPose>], sent: u64, stats: &FrameStats) -> u64 {
    let (Some(first), Some(last)) = (got.first(), got.last()) else {
        return sent;
    };
    u64::from(first.seq) + stats.seq_lost + (sent - 1 - u64::from(last.seq))
}

/// The simulated vision PC on a pty, read by path: every frame arrives, in order, intact, and
/// the decoder counts no error.
#[test]
fn vision_pty_frames_arrive_intact_at_camera_rate() {
    let link = temp_link("vision");
    let stop = Arc::new(AtomicBool::new(false));
    let _guard = StopOnDrop(stop.clone());
    let mut sim = SimVision::new(&link, SimVisionParams::default(), |k, _| {
        Some(script_pose(k))
    })
    .unwrap();
    let mut reader = vision_reader(&link);
    assert!(reader.connect(), "open {}", link.display());
    let flag = stop.clone();
    let handle = thread::spawn(move || {
        let r = sim.run(&flag);
        (sim, r)
    });

    let mut dec = FrameDecoder::new();
    let mut got = Vec::new();
    read_poses(
        &mut reader,
        &mut dec,
        &mut got,
        45,
        Instant::now() + TEST_DEADLINE,
    );
    stop.store(true, Ordering::Release);
    let (sim, result) = handle.join().unwrap();
    result.unwrap();
    drain_poses(&mut reader, &mut dec, &mut got);

    let sent = sim.stats().frames_sent;
    assert!(got.len() >= 45, "received {} frames", got.len());
    assert_eq!(got.len() as u64, sent, "every frame sent was received");
    assert_contents_intact(&got);
    let seqs: Vec<u16> = got.iter().map(|d| d.seq).collect();
    assert_eq!(seqs, (0..sent as u16).collect::<Vec<_>>());
    let s = dec.stats();
    assert_eq!((s.errors(), s.seq_gaps), (0, 0), "{s:?}");
    assert_eq!(sim.stats().tx_overruns, 0);
    let p = reader.stats();
    assert_eq!((p.opens, p.reconnects, p.disconnects), (1, 0, 0), "{p:?}");
    assert_eq!(p.bytes_read, sent * 25);
}

/// With seeded noise (bit flips, dropped bytes, garbage bursts): no damaged frame is accepted,
/// every frame the noise left alone arrives, and every missing frame is accounted for by the
/// decoder's counters.
#[test]
fn vision_pty_noise_bad_frames_counted_good_frames_arrive() {
    let link = temp_link("vision");
    let stop = Arc::new(AtomicBool::new(false));
    let _guard = StopOnDrop(stop.clone());
    let params = SimVisionParams {
        noise: NoiseParams {
            seed: 7,
            bit_flip_prob: 5e-4,
            byte_drop_prob: 1e-3,
            burst_rate_hz: 3.0,
            burst_len_max: 24,
        },
        ..SimVisionParams::default()
    };
    let mut sim = SimVision::new(&link, params, |k, _| Some(script_pose(k))).unwrap();
    let mut reader = vision_reader(&link);
    assert!(reader.connect());
    let flag = stop.clone();
    let handle = thread::spawn(move || {
        let r = sim.run(&flag);
        (sim, r)
    });

    let mut dec = FrameDecoder::new();
    let mut got = Vec::new();
    read_poses(
        &mut reader,
        &mut dec,
        &mut got,
        80,
        Instant::now() + TEST_DEADLINE,
    );
    stop.store(true, Ordering::Release);
    let (sim, result) = handle.join().unwrap();
    result.unwrap();
    drain_poses(&mut reader, &mut dec, &mut got);

    let sent = sim.stats().frames_sent;
    let noise = sim.noise_stats();
    let received = got.len() as u64;
    let s = *dec.stats();
    assert!(noise.frames_touched > 0 && noise.bursts > 0, "{noise:?}");
    assert_contents_intact(&got);
    assert!(
        received >= sent - noise.frames_touched,
        "sent {sent}, touched {}, received {received}",
        noise.frames_touched
    );
    assert!(received < sent, "some damage was fatal");
    assert_eq!(lost_by_sequence(&got, sent, &s), sent - received, "{s:?}");
    assert!(s.errors() >= 1, "{s:?}");
    // Each lost frame left at least one rejected piece (two only when merged by a destroyed
    // pair of delimiters).
    assert!(2 * s.errors() >= sent - received, "{s:?}");
}

/// Unplug: the device's pty is closed and a new one made behind the same symlink mid-stream.
/// The reader notices, reopens the path, frames resume, and exactly one reconnect is counted.
#[test]
fn vision_pty_unplug_replug_reader_reconnects_once() {
    let link = temp_link("vision");
    let stop = Arc::new(AtomicBool::new(false));
    let replug = Arc::new(AtomicBool::new(false));
    let _guard = StopOnDrop(stop.clone());
    let mut sim = SimVision::new(&link, SimVisionParams::default(), |k, _| {
        Some(script_pose(k))
    })
    .unwrap();
    let first_pty = sim.device().unwrap().slave_path().to_path_buf();
    let mut reader = vision_reader(&link);
    assert!(reader.connect());
    let (flag, plug) = (stop.clone(), replug.clone());
    // Driven through `poll`, as a plant-sim loop would.
    let handle = thread::spawn(move || {
        while !flag.load(Ordering::Acquire) {
            let now = Instant::now();
            let next = sim.poll(now)?;
            if plug.swap(false, Ordering::AcqRel) {
                sim.replug()?;
            }
            thread::sleep(
                next.saturating_duration_since(now)
                    .min(Duration::from_millis(5)),
            );
        }
        Ok::<_, services::serial::sim_devices::SimDeviceError>(sim)
    });

    let deadline = Instant::now() + TEST_DEADLINE;
    let mut dec = FrameDecoder::new();
    let mut got = Vec::new();
    read_poses(&mut reader, &mut dec, &mut got, 20, deadline);
    assert_eq!(got.len(), 20);
    replug.store(true, Ordering::Release);
    read_poses(&mut reader, &mut dec, &mut got, 45, deadline);
    stop.store(true, Ordering::Release);
    let sim = handle.join().unwrap().unwrap();

    assert!(got.len() >= 45, "frames resumed: {} received", got.len());
    assert_contents_intact(&got);
    assert_ne!(sim.device().unwrap().slave_path(), first_pty, "a new pty");
    assert_eq!(sim.stats().unplugs, 1);
    assert_eq!(sim.stats().replugs, 1);
    let p = reader.stats();
    assert_eq!((p.reconnects, p.disconnects, p.opens), (1, 1, 2), "{p:?}");
    let s = dec.stats();
    assert_eq!(
        s.errors(),
        0,
        "no partial frame merged across the reconnect: {s:?}"
    );
}

#[derive(Debug, Default)]
struct SharedBody(Arc<Mutex<Vec<WheelSetpoint>>>);

impl RobotBody for SharedBody {
    fn apply(&mut self, setpoint: WheelSetpoint, _now: Instant) {
        self.0.lock().unwrap().push(setpoint);
    }
    fn sense(&mut self, _now: Instant) -> RobotSense {
        let n = self.0.lock().unwrap().len() as i32;
        RobotSense {
            encoder_left_counts: 100 * n,
            encoder_right_counts: -100 * n,
            ranges_0p1mm: [4000, 3000, 2000, 1000, 500],
            low_battery: false,
            motion_error: false,
        }
    }
}

/// The robot end of the RF link on a pty, in its own thread: the host's setpoints reach the
/// body in order and exactly, telemetry comes back acknowledging them, and when the host falls
/// silent the firmware watchdog stops the wheels and says so in the status byte.
#[test]
fn robot_pty_setpoints_applied_telemetry_returned_watchdog_trips() {
    let link = temp_link("robot");
    let stop = Arc::new(AtomicBool::new(false));
    let _guard = StopOnDrop(stop.clone());
    let applied = Arc::new(Mutex::new(Vec::new()));
    // Six periods (300 ms) instead of three: this test paces its setpoints with sleeps on a
    // shared machine, and a scheduling hiccup must not trip the watchdog mid-sequence. The
    // three-period rule itself is pinned with synthetic time in `sim_devices`.
    let params = SimRobotParams {
        watchdog_periods: 6,
        ..SimRobotParams::default()
    };
    let mut robot = SimRobot::new(&link, params, SharedBody(applied.clone())).unwrap();
    let mut host = ReconnectingPort::new(PortParams {
        read_timeout_ms: 10,
        ..PortParams::rf_link(&link)
    });
    assert!(host.connect());
    let flag = stop.clone();
    let handle = thread::spawn(move || {
        let r = robot.run(&flag);
        (robot, r)
    });

    let deadline = Instant::now() + TEST_DEADLINE;
    let mut dec = FrameDecoder::<RobotToHost>::new();
    let mut telemetry = Vec::new();
    let mut sent = Vec::new();
    let mut out = [0u8; MAX_ENCODED_LEN];
    for k in 0..10u16 {
        let sp = WheelSetpoint {
            left: Lm629Velocity(1000 * i32::from(k)),
            right: Lm629Velocity(-1000 * i32::from(k)),
        };
        let n = HostToRobot::Setpoint(sp).encode(k, &mut out);
        host.write_all(&out[..n]).unwrap();
        sent.push(sp);
        let cycle_end = Instant::now() + Duration::from_millis(50);
        while Instant::now() < cycle_end {
            host.read_frames(&mut dec, |r| telemetry.push(r.unwrap()));
        }
    }
    // Silence: wait for the watchdog to show up in the telemetry.
    let watchdog_seen = loop {
        assert!(Instant::now() < deadline, "no watchdog stop reported");
        host.read_frames(&mut dec, |r| telemetry.push(r.unwrap()));
        let RobotToHost::Telemetry(t) = telemetry
            .last()
            .map(|d| d.msg)
            .unwrap_or(RobotToHost::Telemetry(Default::default()));
        if t.status.has(RobotStatus::WATCHDOG_STOPPED) {
            break t;
        }
    };
    stop.store(true, Ordering::Release);
    let (robot, result) = handle.join().unwrap();
    result.unwrap();

    let mut expected = sent.clone();
    expected.push(WheelSetpoint::ZERO);
    assert_eq!(*applied.lock().unwrap(), expected);
    assert!(!watchdog_seen.status.has(RobotStatus::MOTORS_ENABLED));
    assert_eq!(watchdog_seen.ack_seq, 9);
    assert_eq!(watchdog_seen.encoder_left_counts, 1100);
    assert_eq!(watchdog_seen.ranges_0p1mm, [4000, 3000, 2000, 1000, 500]);
    assert!(telemetry.iter().any(|d| {
        let RobotToHost::Telemetry(t) = d.msg;
        t.status.has(RobotStatus::MOTORS_ENABLED) && t.ack_seq == 9
    }));
    assert_eq!(robot.stats().setpoints, 10);
    assert_eq!(robot.stats().watchdog_trips, 1);
    assert_eq!(robot.frame_stats().errors(), 0);
    assert_eq!(robot.frame_stats().seq_gaps, 0);
    let s = dec.stats();
    assert_eq!((s.errors(), s.seq_gaps), (0, 0), "{s:?}");
    assert!(
        telemetry.len() >= 10,
        "{} telemetry frames",
        telemetry.len()
    );
}
