//! Proves what the per-tick IPC calls allocate once the ports exist: receiving, draining,
//! loop statistics and the health tick allocate nothing; each publish allocates exactly one
//! small block inside iceoryx2 0.10 (`Publisher::loan_uninit` boxes a 48-byte `Rc` for the
//! sample's shared state, freed at send; `send_copy` does the same). Our code adds nothing.
//! If iceoryx2 stops doing that, this test fails and the count below should become 0.
//!
//! It also proves that a control tick (`ControlCore::tick` with its inputs) and the systemd
//! keep-alive (`Watchdog::tick`) allocate nothing.
//!
//! Its own test binary, because it replaces the global allocator with a counting one. The
//! counters are per thread, so the tests can run in parallel.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use ipc_types::*;
use services::bus::{Bus, BusConfig};
use services::clock::monotonic_ns;
use services::health::{HealthConfig, HealthReporter, LoopStats};
use testkit::counted;

#[global_allocator]
static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;

/// Removes the test's bus domain even when an assertion fails.
struct DomainGuard(BusConfig);

impl Drop for DomainGuard {
    fn drop(&mut self) {
        let _ = self.0.remove_domain();
    }
}

#[test]
fn tick_path_allocates_only_iceoryx2s_per_loan_block() {
    let guard = DomainGuard(BusConfig::isolated("noalloc"));
    let cfg = guard.0.clone();
    {
        let bus = Bus::open("noalloc", &cfg).unwrap();
        let mut pose_pub = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
        let mut pose_sub = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
        let mut cmd_pub = bus.publisher_on(OPERATOR_COMMAND_TOPIC).unwrap();
        let mut cmd_sub = bus.subscriber_on(OPERATOR_COMMAND_TOPIC).unwrap();
        let mut lp = LoopStats::new("main");
        let t0 = monotonic_ns();
        let mut health = HealthReporter::new(&bus, HealthConfig::default(), t0).unwrap();

        // Receive side alone, after a warm-up publish: nothing at all.
        pose_pub.publish(VisionPoseV1::default(), t0).unwrap();
        pose_sub.latest(monotonic_ns()).unwrap();
        let (_, allocs) = counted(|| {
            for _ in 0..1000 {
                assert!(pose_sub.latest(monotonic_ns()).is_none());
                cmd_sub.drain(monotonic_ns(), |_| {});
                lp.record_values(1_000, 2_000, 0);
                health
                    .tick(t0 - 1, &mut [&mut lp], &mut [&mut pose_sub])
                    .unwrap();
            }
        });
        assert_eq!(allocs, 0, "the receive path allocated {allocs} times");

        let mut tick = |k: u64, now: i64, health: &mut HealthReporter| {
            let pose = VisionPoseV1 {
                frame: k,
                ..VisionPoseV1::default()
            };
            pose_pub.publish(pose, now).unwrap();
            cmd_pub.publish(OperatorCommandV2::default(), now).unwrap();
            let got = pose_sub.latest(monotonic_ns()).unwrap();
            assert_eq!(got.frame, k);
            assert_eq!(cmd_sub.drain(monotonic_ns(), |_| {}), 1);
            lp.record_values(1_000, 2_000, 0);
            health
                .tick(
                    now,
                    &mut [&mut lp],
                    &mut [&mut pose_sub, &mut cmd_sub, &mut pose_pub, &mut cmd_pub],
                )
                .unwrap()
        };

        // Warm-up: connections are established on the first sends; the first report is due.
        for k in 0..5 {
            tick(k, t0, &mut health);
        }
        let (reports, allocs) = testkit::measure(|| {
            let mut reports = 0;
            for k in 5..2005 {
                // The last iterations are past t0 + 1 s: one report is due among them.
                let now = if k < 2000 { t0 + 1 } else { t0 + 1_000_000_000 };
                reports += usize::from(tick(k, now, &mut health));
            }
            reports
        });
        assert_eq!(reports, 1);
        // 2000 iterations × 2 publishes + 1 health report.
        let publishes = 2000 * 2 + 1;
        assert_eq!(
            allocs.count, publishes,
            "expected exactly one iceoryx2 loan block per publish"
        );
        assert!(
            allocs.largest_bytes <= 64,
            "an allocation larger than 64 bytes"
        );
    }
    cfg.remove_domain().unwrap();
    assert!(services::bus::shm_entries(&cfg.file_prefix()).is_empty());
}

/// A control tick, with the filter output, the pose and the ranges it consumes, allocates
/// nothing in any architecture: the loop's only per-tick allocation is iceoryx2's loan block.
#[test]
fn control_tick_allocates_nothing() {
    use services::run::control::ControlCore;
    use teleop::Pose;
    use teleop::remote::RemoteParams;
    use teleop::sim::Architecture;

    for arch in Architecture::ALL {
        let mut core =
            ControlCore::new(&RemoteParams::thesis(arch), Pose::new(50.0, 50.0, 0.0)).unwrap();
        let period = 50_000_000i64;
        let run = |from: u64, to: u64, core: &mut ControlCore| {
            let mut moving = 0;
            for s in from..to {
                let now = s as i64 * period;
                if s.is_multiple_of(8) {
                    let k = (s / 8) as u32;
                    let c = FilterCommandV2 {
                        index: k,
                        v_cm_s: 15.0,
                        omega_rad_s: if k.is_multiple_of(3) { 0.5 } else { 0.0 },
                        emit_ns: stamp_u64(now),
                        issue_ns: now,
                        kind: CommandKind::Command as u8,
                        ..FilterCommandV2::default()
                    };
                    core.on_filter_command(&c);
                }
                let p = VisionPoseV1 {
                    x_cm: 50.0 + s as f64 * 0.5,
                    y_cm: 50.0,
                    quality: 100,
                    capture_ns: stamp_u64(now),
                    ..VisionPoseV1::default()
                };
                core.on_pose(&p);
                core.on_ranges(&RobotRangesV1 {
                    ranges_cm: [40.0; 5],
                    header: Header {
                        origin_ns: stamp_u64(now),
                        ..Header::default()
                    },
                    ..RobotRangesV1::default()
                });
                moving += usize::from(core.tick(now).v_cm_s > 0.0);
            }
            moving
        };
        run(0, 40, &mut core);
        let (moving, allocs) = counted(|| run(40, 2040, &mut core));
        assert_eq!(
            allocs, 0,
            "{arch}: {allocs} allocations in 2000 control ticks"
        );
        assert!(
            moving > 1000,
            "{arch}: the robot should be driving, moved on {moving} ticks"
        );
    }
}

/// The systemd keep-alive, called once per loop iteration, allocates nothing: neither the
/// calls that only compare times nor those that send `WATCHDOG=1`.
#[test]
fn watchdog_tick_allocates_nothing() {
    use services::sd_notify::Watchdog;
    use std::ffi::OsStr;
    use std::os::unix::net::UnixDatagram;

    let dir = std::env::temp_dir().join(format!(
        "yonder-noalloc-watchdog-{}-{}",
        std::process::id(),
        monotonic_ns()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("notify");
    let server = UnixDatagram::bind(&path).unwrap();
    // WatchdogSec=20ms: a keep-alive every 10 ms of the injected clock.
    let mut w = Watchdog::from_vars(
        Some(path.as_os_str()),
        Some(OsStr::new("20000")),
        None,
        std::process::id(),
    )
    .unwrap();
    let mut buf = [0u8; 32];
    let (sent, allocs) = counted(|| {
        let mut sent = 0;
        // 1 s of a 1 ms loop.
        for k in 0..1000i64 {
            if w.tick(k * 1_000_000).unwrap() {
                sent += 1;
                // Drained as it goes: the socket's queue holds only a few datagrams.
                assert_eq!(server.recv(&mut buf).unwrap(), b"WATCHDOG=1".len());
            }
        }
        sent
    });
    assert_eq!(sent, 100);
    assert_eq!(allocs, 0, "Watchdog::tick allocated {allocs} times");
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn console_snapshot_allocates_nothing() {
    use services::link::fuzz::fuzz_key;
    use services::operator::OperatorCore;
    use services::operator::config::OperatorConfig;
    use services::operator::snapshot::{ConsoleCounts, Phase, SnapshotFanout};
    use teleop::Pose;
    use teleop::local::FeedbackIn;

    // The waypoint operator on the room whose real twin has a box: plans, a backlog and
    // supervisor cells, everything a snapshot carries.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scenario_path = root.join("scenarios/unknown-obstacle.toml");
    let cfg = OperatorConfig::parse(
        &root.join("config/operator.toml"),
        &format!(
            "[operator]\ngateway = \"127.0.0.1:9\"\nkey-file = \"operator.key\"\nrobot-public-key = \"{}\"\nscenario = \"{}\"\n",
            fuzz_key(0x40).public(),
            scenario_path.display()
        ),
    )
    .unwrap();
    let scenario = services::scenario_io::load_scenario(&scenario_path).unwrap();
    let mut core = OperatorCore::new(&cfg, &scenario, (fuzz_key(0x10), None), None).unwrap();
    // Both consumers: the console's queue (newest wins) and the recording's (skipped when
    // behind, its events kept for later).
    let mut fanout = SnapshotFanout::new(0.4, 1_000_000_000);
    let rx = fanout.console();
    let rec = fanout.recorder();
    let mut recorded_commands = 0usize;
    let mut dropped = 0u64;
    let mut out = [0u8; 2048];
    let period = 400_000_000i64;
    let (mut saw_plan, mut saw_backlog) = (false, false);
    for i in 0..40i64 {
        let now = i * period;
        let (step, _) = core.step(now, &mut out);
        fanout.on_step(&step, now);
        // The real robot sees the box's face ahead of it on every sensor.
        core.local.on_feedback(
            &FeedbackIn {
                j: i as u32,
                epoch: 0,
                stop_ack: 0,
                pose: Pose::new(120.0, 75.0, 0.0),
                ranges: [22.0; 5],
                measured_ns: now,
                resync: false,
            },
            now,
        );
        // Up to the queue's depth the consumer is slow, then it takes every snapshot.
        for k in 0..8 {
            let t = now + k * 33_000_000;
            let ((), n) = counted(|| {
                fanout.publish(&core, t, Phase::Running, true, ConsoleCounts::default());
            });
            if i >= 2 {
                assert_eq!(n, 0, "snapshot {i}/{k} allocated {n} times");
            }
            if i >= 20 {
                while let Ok(s) = rx.full.try_recv() {
                    dropped = dropped.max(s.dropped);
                    assert!(!s.cells_fresh || (s.cells_total > 0 && !s.cells.is_empty()));
                    saw_plan |= !s.plan.waypoints.is_empty();
                    saw_backlog |= !s.backlog.is_empty();
                    rx.recycle(s);
                }
                while let Ok(s) = rec.full.try_recv() {
                    recorded_commands += s.record.commands.len();
                    rec.recycle(s);
                }
            }
        }
    }
    assert!(dropped > 0, "the slow phase dropped the oldest snapshots");
    assert!(
        fanout.record_counts().skipped > 0,
        "the slow phase skipped the recording"
    );
    // Skipped, not lost: every command reaches the recording.
    fanout.publish(
        &core,
        41 * period,
        Phase::Running,
        true,
        ConsoleCounts::default(),
    );
    while let Ok(s) = rec.full.try_recv() {
        recorded_commands += s.record.commands.len();
        rec.recycle(s);
    }
    assert!(!fanout.record_behind(&core));
    assert_eq!(recorded_commands, core.commands.len());
    assert!(
        saw_plan && saw_backlog,
        "plan {saw_plan}, backlog {saw_backlog}"
    );
}
