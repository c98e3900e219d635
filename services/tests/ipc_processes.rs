//! End-to-end: real processes exchange typed messages over iceoryx2, on an isolated bus (own
//! root path under /tmp, own prefix), and leave nothing behind.
//!
//! The test binary re-executes itself as the child processes: `child_entry` does nothing
//! unless `YONDER_E2E_ROLE` names a role. Every wait has a watchdog; a child that overruns is
//! killed and the test fails.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use ipc_types::*;
use services::bus::{Bus, BusConfig, BusError, files_under, shm_entries};
use services::clock::{PeriodicTimer, monotonic_ns};
use services::health::{HealthConfig, HealthReporter, LoopStats};
use services::shutdown::Shutdown;
use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const ROLE_ENV: &str = "YONDER_E2E_ROLE";
const ROOT_ENV: &str = "YONDER_E2E_ROOT";
const PREFIX_ENV: &str = "YONDER_E2E_PREFIX";
const LOG_DIR_ENV: &str = "YONDER_E2E_LOG_DIR";

/// Echoes the plant waits for.
const ECHOES: usize = 200;

// ---------------------------------------------------------------- child side

/// Entry point of the child processes; a no-op in the parent.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(ROLE_ENV) else {
        return;
    };
    let cfg = BusConfig {
        root_path: std::env::var(ROOT_ENV).expect(ROOT_ENV).into(),
        prefix: std::env::var(PREFIX_ENV).expect(PREFIX_ENV),
    };
    let code = match role.as_str() {
        "plant" => plant(&cfg),
        "control" => control(&cfg),
        "early-handler" => early_handler(&cfg),
        "installed-handler" => installed_handler(&cfg),
        other => {
            eprintln!("unknown role {other}");
            2
        }
    };
    // Everything that held iceoryx2 resources was dropped inside the role function.
    std::process::exit(code);
}

/// Publishes poses (1 kHz) and waits for the control process to echo 200 of them as wheel
/// commands carrying the pose's frame and origin stamp.
fn plant(cfg: &BusConfig) -> i32 {
    let bus = Bus::open("plant", cfg).unwrap();
    let mut pose_pub = bus.publisher_on(VISION_POSE_TOPIC).unwrap();
    let mut cmd_sub = bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
    let mut origins: Vec<u64> = Vec::with_capacity(20_000);
    let mut echoed = vec![false; 20_000];
    let mut echoes = 0usize;
    let mut mismatches = 0usize;
    let deadline = monotonic_ns() + 15_000_000_000;
    let mut timer = PeriodicTimer::new(1_000_000, monotonic_ns());
    while echoes < ECHOES && monotonic_ns() < deadline && origins.len() < origins.capacity() {
        let tick = timer.wait();
        let frame = origins.len() as u64;
        let pose = VisionPoseV1 {
            x_cm: frame as f64 * 0.5,
            frame,
            capture_ns: stamp_u64(tick.woke_ns),
            quality: 100,
            ..VisionPoseV1::default()
        };
        pose_pub.publish(pose, tick.woke_ns).unwrap();
        origins.push(stamp_u64(tick.woke_ns));
        cmd_sub.drain(monotonic_ns(), |c| {
            let k = c.tick as usize;
            let ok =
                k < origins.len() && c.pose_origin_ns == origins[k] && c.v_cm_s == k as f64 * 0.5;
            if !ok {
                mismatches += 1;
            } else if !echoed[k] {
                echoed[k] = true;
                echoes += 1;
            }
        });
    }
    let lat = cmd_sub.latency().window();
    println!(
        "E2E plant echoes={echoes} mismatches={mismatches} received={} latency_count={} \
         latency_p50_ns={} latency_max_ns={}",
        cmd_sub.received(),
        lat.len(),
        lat.value_at_quantile(0.5),
        lat.max()
    );
    drop((pose_pub, cmd_sub, bus));
    if echoes == ECHOES && mismatches == 0 {
        0
    } else {
        1
    }
}

/// Echoes every pose as a wheel command until SIGINT/SIGTERM, with health reporting.
fn control(cfg: &BusConfig) -> i32 {
    let shutdown = Shutdown::install_signal_handlers().unwrap();
    let bus = Bus::open("control", cfg).unwrap();
    let mut pose_sub = bus.subscriber_on(VISION_POSE_TOPIC).unwrap();
    let mut cmd_pub = bus.publisher_on(ROBOT_WHEEL_CMD_TOPIC).unwrap();
    let mut lp = LoopStats::new("echo");
    let t0 = monotonic_ns();
    let mut health = HealthReporter::new(
        &bus,
        HealthConfig {
            period_ns: 200_000_000,
            log_dir: std::env::var(LOG_DIR_ENV).ok().map(PathBuf::from),
        },
        t0,
    )
    .unwrap();
    health.set_state(ServiceState::Running);
    let mut timer = PeriodicTimer::new(1_000_000, t0);
    let give_up = t0 + 30_000_000_000;
    let mut echoed = 0u64;
    while !shutdown.is_requested() && monotonic_ns() < give_up {
        let tick = timer.wait();
        pose_sub.drain(tick.woke_ns, |p| {
            let cmd = WheelCmdV2 {
                v_cm_s: p.x_cm,
                pose_origin_ns: p.header.origin_ns,
                tick: p.frame,
                ..WheelCmdV2::default()
            };
            if cmd_pub.publish(cmd, monotonic_ns()).is_ok() {
                echoed += 1;
            }
        });
        let now = monotonic_ns();
        lp.record(&tick, now - tick.woke_ns);
        health
            .tick(now, &mut [&mut lp], &mut [&mut pose_sub, &mut cmd_pub])
            .unwrap();
    }
    let by_signal = shutdown.is_requested();
    let log = health
        .finish(
            monotonic_ns(),
            &mut [&mut lp],
            &mut [&mut pose_sub, &mut cmd_pub],
        )
        .unwrap();
    println!(
        "E2E control shutdown={} echoed={echoed} received={} log={}",
        if by_signal { "signal" } else { "timeout" },
        pose_sub.received(),
        log.map(|p| p.display().to_string()).unwrap_or_default()
    );
    drop((pose_sub, cmd_pub, bus));
    if by_signal { 0 } else { 3 }
}

/// Pins the iceoryx2 pitfall: a handler registered before iceoryx2's signal singleton
/// exists is silently replaced once a node (or WaitSet) waits, so SIGINT never reaches it.
fn early_handler(cfg: &BusConfig) -> i32 {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&flag)).unwrap();
    let bus = Bus::open("early", cfg).unwrap();
    let p = bus.publisher_on(LINK_STATE_TOPIC).unwrap();
    // Creating ports alone does not install iceoryx2's handler; the first wait does.
    raise_sigint_and_settle();
    let before_wait = flag.swap(false, Ordering::SeqCst);
    let _ = bus.node().wait(Duration::ZERO);
    raise_sigint_and_settle();
    let node_saw = bus.node().wait(Duration::ZERO).is_err();
    println!(
        "E2E early-handler before_wait={before_wait} after_wait={} node_saw={node_saw}",
        flag.load(Ordering::SeqCst)
    );
    drop((p, bus));
    0
}

/// The same with [`Shutdown::install_signal_handlers`]: both our flag and iceoryx2's own
/// record (seen by `Node::wait`) get the signal.
fn installed_handler(cfg: &BusConfig) -> i32 {
    let shutdown = Shutdown::install_signal_handlers().unwrap();
    let bus = Bus::open("installed", cfg).unwrap();
    let p = bus.publisher_on(LINK_STATE_TOPIC).unwrap();
    let _ = bus.node().wait(Duration::ZERO);
    raise_sigint_and_settle();
    let node_saw = bus.node().wait(Duration::ZERO).is_err();
    println!(
        "E2E installed-handler flag={} node_saw={node_saw}",
        shutdown.is_requested()
    );
    drop((p, bus));
    0
}

fn raise_sigint_and_settle() {
    // SAFETY: raise has no preconditions; the handlers under test are installed.
    unsafe { libc::raise(libc::SIGINT) };
    std::thread::sleep(Duration::from_millis(50));
}

// ---------------------------------------------------------------- parent side

/// An isolated bus whose leftovers are removed even when the test fails.
struct Domain {
    cfg: BusConfig,
    log_dir: PathBuf,
}

impl Domain {
    fn new(tag: &str) -> Self {
        let cfg = BusConfig::isolated(tag);
        let log_dir = cfg.root_path.with_extension("logs");
        Self { cfg, log_dir }
    }

    fn spawn(&self, role: &str) -> Running {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "child_entry",
                "--exact",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env(ROLE_ENV, role)
            .env(ROOT_ENV, &self.cfg.root_path)
            .env(PREFIX_ENV, &self.cfg.prefix)
            .env(LOG_DIR_ENV, &self.log_dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let mut out = child.stdout.take().unwrap();
        let reader = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = out.read_to_string(&mut s);
            s
        });
        Running {
            child,
            reader: Some(reader),
            role: role.to_owned(),
        }
    }

    /// Asserts that the stopped stack left no file in the root path and, in /dev/shm, only
    /// iceoryx2's per-domain node-id segment; then removes the domain and asserts that
    /// nothing with the prefix is left at all.
    fn assert_clean_then_remove(&self) {
        assert_eq!(files_under(&self.cfg.root_path), Vec::<PathBuf>::new());
        let shm = shm_entries(&self.cfg.file_prefix());
        assert!(
            shm.iter()
                .all(|p| p.to_string_lossy().ends_with(".global_mgmt"))
                && shm.len() <= 1,
            "unexpected /dev/shm leftovers: {shm:?}"
        );
        self.cfg.remove_domain().unwrap();
        assert_eq!(shm_entries(&self.cfg.file_prefix()), Vec::<PathBuf>::new());
        assert!(!self.cfg.root_path.exists());
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.log_dir);
        let _ = self.cfg.remove_domain();
    }
}

struct Running {
    child: Child,
    reader: Option<std::thread::JoinHandle<String>>,
    role: String,
}

impl Running {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: the pid is our own child, which has not been reaped yet.
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
        assert_eq!(rc, 0);
    }

    /// Waits for exit with a watchdog; on timeout kills the child and fails.
    fn wait(mut self, timeout: Duration) -> (ExitStatus, String) {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                let out = self.reader.take().unwrap().join().unwrap();
                return (status, out);
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                let out = self.reader.take().unwrap().join().unwrap();
                panic!(
                    "watchdog: {} did not exit within {timeout:?}; output:\n{out}",
                    self.role
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        // Only reached with the child still running when a test fails half-way.
        if self.reader.is_some() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn field<'a>(out: &'a str, line_tag: &str, key: &str) -> &'a str {
    // The child's test harness may print "test child_entry ... " before the line.
    let line = out
        .lines()
        .find_map(|l| l.find(line_tag).map(|i| &l[i..]))
        .unwrap_or_else(|| panic!("no {line_tag} line in:\n{out}"));
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(key).and_then(|v| v.strip_prefix('=')))
        .unwrap_or_else(|| panic!("no {key} in {line}"))
}

/// Waits up to `timeout` for a health report of `service` that satisfies `ok`.
fn wait_for_health(
    observer: &Bus,
    service: &str,
    timeout: Duration,
    ok: impl Fn(&HealthV1) -> bool,
) -> HealthV1 {
    let mut sub = observer
        .subscriber::<HealthV1>(&health_topic(service), HEALTH_QOS)
        .unwrap();
    let start = Instant::now();
    loop {
        if let Some(h) = sub.latest(monotonic_ns())
            && ok(&h)
        {
            return h;
        }
        assert!(
            start.elapsed() < timeout,
            "watchdog: no health from {service}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn two_processes_exchange_typed_messages_and_leave_nothing_behind() {
    let d = Domain::new("e2e");
    let control = d.spawn("control");
    let observer = Bus::open("observer", &d.cfg).unwrap();
    // Control is in its loop once it reports; the plant starts only then, so no echo is lost
    // to a subscriber that does not exist yet.
    let first = wait_for_health(&observer, "control", Duration::from_secs(10), |h| {
        h.state() == Some(ServiceState::Running)
    });
    assert_eq!(first.pid, control.pid());
    assert_eq!(first.service(), "control");

    // A second instance of a running service is refused, naming the running one's pid.
    match Bus::open("control", &d.cfg) {
        Err(BusError::AlreadyRunning { pid, .. }) => assert_eq!(pid, control.pid()),
        other => panic!("expected AlreadyRunning, got {other:?}"),
    }

    let plant = d.spawn("plant");
    let (status, out) = plant.wait(Duration::from_secs(30));
    assert!(status.success(), "plant failed: {status}\n{out}");
    assert_eq!(field(&out, "E2E plant", "echoes"), ECHOES.to_string());
    assert_eq!(field(&out, "E2E plant", "mismatches"), "0");
    let lat_count: u64 = field(&out, "E2E plant", "latency_count").parse().unwrap();
    let received: u64 = field(&out, "E2E plant", "received").parse().unwrap();
    assert_eq!(lat_count, received);
    assert!(received >= ECHOES as u64);
    let p50: u64 = field(&out, "E2E plant", "latency_p50_ns").parse().unwrap();
    assert!(p50 > 0 && p50 < 1_000_000_000, "latency p50 {p50} ns");

    // The control's health now shows traffic on both of its ports.
    let h = wait_for_health(&observer, "control", Duration::from_secs(5), |h| {
        h.topics().len() == 2 && h.topics()[0].count >= ECHOES as u64
    });
    assert_eq!(h.topics()[0].topic(), VISION_POSE);
    assert_eq!(h.topics()[1].topic(), ROBOT_WHEEL_CMD);
    assert!(h.topics()[0].latency_max_ns > 0 || h.topics()[0].rate_mhz == 0);
    assert_eq!(h.loops()[0].name(), "echo");
    drop(observer);

    // SIGINT: the loop sees it, drops its ports and node, and exits 0.
    control.signal(libc::SIGINT);
    let (status, out) = control_wait(control);
    assert!(status.success(), "control failed: {status}\n{out}");
    assert_eq!(field(&out, "E2E control", "shutdown"), "signal");
    let log = PathBuf::from(field(&out, "E2E control", "log"));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("vision/pose:latency"), "{text}");
    assert!(text.contains("loop:echo:lateness"), "{text}");

    d.assert_clean_then_remove();
}

fn control_wait(control: Running) -> (ExitStatus, String) {
    control.wait(Duration::from_secs(10))
}

#[test]
fn service_loop_exits_cleanly_on_sigterm() {
    let d = Domain::new("term");
    let control = d.spawn("control");
    let observer = Bus::open("observer", &d.cfg).unwrap();
    wait_for_health(&observer, "control", Duration::from_secs(10), |_| true);
    drop(observer);
    control.signal(libc::SIGTERM);
    let (status, out) = control.wait(Duration::from_secs(10));
    assert!(status.success(), "control failed: {status}\n{out}");
    assert_eq!(field(&out, "E2E control", "shutdown"), "signal");
    d.assert_clean_then_remove();
}

#[test]
fn iceoryx2_replaces_early_signal_handlers_but_not_shutdowns() {
    let d = Domain::new("sig");
    let (status, out) = d.spawn("early-handler").wait(Duration::from_secs(10));
    assert!(status.success(), "{status}\n{out}");
    assert_eq!(field(&out, "E2E early-handler", "before_wait"), "true");
    assert_eq!(
        field(&out, "E2E early-handler", "after_wait"),
        "false",
        "iceoryx2 no longer replaces earlier SIGINT handlers: revisit shutdown.rs"
    );
    assert_eq!(field(&out, "E2E early-handler", "node_saw"), "true");
    let (status, out) = d.spawn("installed-handler").wait(Duration::from_secs(10));
    assert!(status.success(), "{status}\n{out}");
    assert_eq!(field(&out, "E2E installed-handler", "flag"), "true");
    assert_eq!(field(&out, "E2E installed-handler", "node_saw"), "true");
    d.assert_clean_then_remove();
}

#[test]
fn killed_service_is_cleaned_up_by_its_restart() {
    let d = Domain::new("kill");
    let control = d.spawn("control");
    let observer = Bus::open("observer", &d.cfg).unwrap();
    wait_for_health(&observer, "control", Duration::from_secs(10), |_| true);
    drop(observer);
    control.signal(libc::SIGKILL);
    let (status, _) = control.wait(Duration::from_secs(10));
    assert!(!status.success());
    // SIGKILL leaves the node's files and shared memory behind...
    assert!(!files_under(&d.cfg.root_path).is_empty());
    assert!(shm_entries(&d.cfg.file_prefix()).len() > 1);
    // ...the dead instance does not block a restart, which removes its leftovers.
    let restarted = Bus::open("control", &d.cfg).unwrap();
    assert_eq!(restarted.open_report().dead_nodes_cleaned, 1);
    assert_eq!(restarted.open_report().dead_nodes_failed, 0);
    drop(restarted);
    d.assert_clean_then_remove();
}
