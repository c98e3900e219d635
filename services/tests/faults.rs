//! Fault injection over real processes: services SIGKILLed mid-run (each in turn, and 50
//! kill/restart cycles), the gateway and the operator killed, the link flapping for a minute,
//! the operator's clock jumping both ways, and a CPU hog on both cores. Throughout, the robot
//! must stay within its speed limits, stop when it should, never execute a command it should
//! not trust, and the stack must recover by itself.
//!
//! The tests run one at a time (the CPU hog would disturb the others' timing). With
//! `FAULTS_DEBUG=1` each prints the robot's wheel commands and posture every 0.25 s and
//! everything its stack printed.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::{Watched, repo};
use ipc_types::*;
use services::bus::{files_under, shm_entries};
use services::link::wire::NoticeReason;
use services::netem::{Netem, NetemConfig, Outage, OutageDirection};
use services::operator::OperatorRun;
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use teleop::Pose;
use teleop::delay::LinkSpec;
use teleop::time::Clock;

/// Table 4.4, which the fixture's plant and controller run.
const V_MAX_CM_S: f64 = 30.0;
const OMEGA_MAX_RAD_S: f64 = 6.0;
const NS: f64 = 1e-9;

fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// The pid of `name` once it reports `running`: after the previous kill a service may still
/// be degraded (control without a pose until plant-sim is back), for as long as the machine
/// takes. The bound is a watchdog, not a margin.
fn stamp_s(p: &VisionPoseV1) -> f64 {
    p.header.origin_ns as f64 * NS
}

/// Fastest linear and angular speed between truth samples about 100 ms apart (by their
/// capture stamps); pairs across a plant restart (a gap of more than 0.5 s) are skipped.
fn peak_speeds(truth: &[(Instant, VisionPoseV1)]) -> (f64, f64) {
    let (mut v, mut w) = (0.0f64, 0.0f64);
    let mut i = 0;
    for j in 1..truth.len() {
        let (a, b) = (&truth[i].1, &truth[j].1);
        let dt = stamp_s(b) - stamp_s(a);
        if !(0.0..=0.5).contains(&dt) {
            i = j;
            continue;
        }
        if dt >= 0.1 {
            let d = (b.x_cm - a.x_cm).hypot(b.y_cm - a.y_cm);
            let dth = teleop::wrap_angle(b.theta_rad - a.theta_rad).abs();
            v = v.max(d / dt);
            w = w.max(dth / dt);
            i = j;
        }
    }
    (v, w)
}

fn pose(p: &VisionPoseV1) -> Pose {
    Pose::new(p.x_cm, p.y_cm, p.theta_rad)
}

fn truth_at(truth: &[(Instant, VisionPoseV1)], t: Instant) -> Pose {
    truth
        .iter()
        .rev()
        .find(|(s, _)| *s <= t)
        .map(|(_, p)| pose(p))
        .unwrap_or_else(|| panic!("no truth sample before {t:?}"))
}

/// Every wheel command within the speed limits, and every measured speed too.
fn assert_within_limits(
    wheels: &[(Instant, WheelCmdV2)],
    truth: &[(Instant, VisionPoseV1)],
) -> (f64, f64) {
    for (_, w) in wheels {
        assert!(
            w.v_cm_s.abs() <= V_MAX_CM_S + 1e-9 && w.omega_rad_s.abs() <= OMEGA_MAX_RAD_S + 1e-9,
            "wheel command beyond the limits: {w:?}"
        );
    }
    let (v, w) = peak_speeds(truth);
    assert!(
        v <= V_MAX_CM_S * 1.05,
        "the robot drove {v:.1} cm/s (limit {V_MAX_CM_S})"
    );
    assert!(
        w <= OMEGA_MAX_RAD_S * 1.05,
        "the robot turned {w:.2} rad/s (limit {OMEGA_MAX_RAD_S})"
    );
    (v, w)
}

/// Command indices that started on the robot, with the tick that started them.
fn started(wheels: &[(Instant, WheelCmdV2)]) -> Vec<(u32, Instant, u64)> {
    let mut out = Vec::new();
    for (t, w) in wheels {
        for k in w.started_first..w.started_first + w.started_count {
            out.push((k, *t, w.epoch));
        }
    }
    out
}

/// No command started twice, none skipped silently: within an epoch the started indices run
/// on without a gap; a new epoch (a new session's indices may start over) only for a reason
/// the robot recorded. Returns how many epochs began with commands skipped or restarted.
fn assert_exactly_once_or_reported(wheels: &[(Instant, WheelCmdV2)]) -> usize {
    let s = started(wheels);
    let mut seen = std::collections::BTreeSet::new();
    for (k, _, e) in &s {
        assert!(
            seen.insert((*e, *k)),
            "command {k} started twice in epoch {e}"
        );
    }
    let mut epochs = 0;
    for pair in s.windows(2) {
        let ((a, _, ea), (b, _, eb)) = (pair[0], pair[1]);
        if eb == ea {
            assert_eq!(b, a + 1, "epoch {ea}: command {b} started right after {a}");
            continue;
        }
        assert!(eb > ea, "epoch {eb} after {ea}");
        epochs += 1;
        let reasons: Vec<ResyncReason> = wheels
            .iter()
            .filter(|(_, w)| w.epoch > ea && w.epoch <= eb)
            .filter_map(|(_, w)| w.resync())
            .collect();
        assert!(
            !reasons.is_empty(),
            "epoch {ea} → {eb} without a reason (commands {a} → {b})"
        );
    }
    epochs
}

/// With `FAULTS_DEBUG` set: the robot's wheel commands and posture every 0.25 s, and
/// everything the stack printed.
fn debug_dump(stack: &Stack, wheels: &[(Instant, WheelCmdV2)], truth: &[(Instant, VisionPoseV1)]) {
    if std::env::var_os("FAULTS_DEBUG").is_none() || wheels.is_empty() {
        return;
    }
    let t0 = wheels[0].0;
    for (t, w) in wheels.iter().step_by(5) {
        let p = truth
            .iter()
            .rev()
            .find(|(s, _)| s <= t)
            .map(|(_, p)| pose(p));
        eprintln!(
            "{:6.2} flags {:#04x} epoch {} reason {} active {} started {}+{} v {:5.1} w {:5.2} at {:?}",
            t.duration_since(t0).as_secs_f64(),
            w.flags,
            w.epoch,
            w.resync_reason,
            w.active_index,
            w.started_first,
            w.started_count,
            w.v_cm_s,
            w.omega_rad_s,
            p.map(|p| (p.x.round(), p.y.round()))
        );
    }
    eprintln!("{}", stack.output());
}

/// A scenario for long runs: the thesis map and parameters; from the fixture's start pose
/// (30, 40) the robot drives 80 cm east (unless `on_the_circle`), then circles (radius 25 cm)
/// in the open middle of the room until `seconds`.
fn circling_scenario(dir: &Path, seconds: f64, on_the_circle: bool) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo("scenarios/thesis-sim.toml")).unwrap();
    let head = &text[..text.find("[start]").unwrap()];
    let tail = &text[text.find("[local]").unwrap()..];
    let straight = if on_the_circle { 0 } else { 10 };
    let circling = (seconds / 0.4).ceil() as u32 - straight;
    let map = repo("maps/thesis-sim.toml");
    let body = format!(
        "[start]\nx-cm = 30.0\ny-cm = 40.0\ntheta-deg = 0.0\n\n[maps]\nvirtual = \"{m}\"\nreal = \"{m}\"\n\n\
         [operator]\nkind = \"script\"\nsegments = [\n  {{ v-cm-s = 20.0, omega-rad-s = 0.0, periods = {straight} }},\n  \
         {{ v-cm-s = 10.0, omega-rad-s = 0.4, periods = {circling} }},\n]\n\n",
        m = map.display()
    );
    let head = head
        .replace("duration-s = 40.0", &format!("duration-s = {seconds}"))
        .replace("name = \"thesis-sim\"", "name = \"circling\"");
    let path = dir.join(if on_the_circle {
        "circle.toml"
    } else {
        "circling.toml"
    });
    std::fs::write(&path, format!("{head}{body}{tail}")).unwrap();
    path
}

fn run_operator(config: &Path) -> OperatorRun {
    services::operator::run_with(
        &OperatorConfig::load(config).unwrap(),
        false,
        &Shutdown::new(),
    )
    .unwrap()
}

/// Seconds from the operator's first command.
fn issue_s(run: &OperatorRun, c: &teleop::sim::CommandRecord) -> f64 {
    (c.issue_ns - run.trace.commands[0].issue_ns) as f64 * NS
}

/// How far, at worst, the gap between two consecutive commands of the operator was from a
/// whole number of periods T: its issue-time jitter in this run, s.
fn issue_lateness_max_s(run: &OperatorRun) -> f64 {
    let period = run.trace.local_period_ns;
    run.trace
        .commands
        .windows(2)
        .map(|w| {
            let gap = w[1].issue_ns - w[0].issue_ns;
            let whole = (gap as f64 / period as f64).round() as i64 * period;
            (gap - whole).abs() as f64 * NS
        })
        .fold(0.0, f64::max)
}

/// (started, issued) among the operator's commands issued in `[from, to)` s.
fn executed_share(run: &OperatorRun, from: f64, to: f64) -> (usize, usize) {
    run.trace
        .commands
        .iter()
        .filter(|c| (from..to).contains(&issue_s(run, c)))
        .fold((0, 0), |(e, n), c| {
            (e + usize::from(c.start_ns.is_some()), n + 1)
        })
}

#[test]
fn each_service_killed_in_turn_the_stack_recovers_and_the_robot_stays_safe() {
    let _one = one_at_a_time();
    // A one-second restart delay, so that the standstill without control is visible.
    let stack = Stack::start(
        "killeach",
        "[launch]\nrestart-initial-ms = 1000\nrestart-max-ms = 5000\n",
    );
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    // Circling in the open: whatever the faults do to the path, no wall blocks the robot. The
    // operator drives for longer than the four kills can take on a busy machine; it is
    // interrupted once the robot has shown that it drives again after the last restart.
    let mut inject = stack.inject_scenario(&circling_scenario(stack.dir(), 120.0, false), 120.0);
    std::thread::sleep(Duration::from_secs(4));
    let mut kills = Vec::new();
    for name in ["command-filter", "supervisor-feed", "plant-sim", "control"] {
        let killed = kill_and_await_restart(&stack, name, Duration::from_secs(15));
        println!(
            "{name}: restarted {:.2} s after SIGKILL",
            killed.elapsed().as_secs_f64()
        );
        kills.push((name, killed));
        std::thread::sleep(Duration::from_secs(3));
    }
    let control_back = Instant::now();
    let since_back = |truth: &Recorder<VisionPoseV1>| {
        let s = truth.samples();
        let back = truth_at(&s, control_back);
        s.last().map_or(0.0, |(_, p)| back.distance(pose(p)))
    };
    let resumed = Instant::now();
    while since_back(&truth) <= 10.0 && resumed.elapsed() < Duration::from_secs(30) {
        assert_eq!(
            inject.try_status(),
            None,
            "the operator finished before the last restart"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // Ctrl-C: the operator stops issuing and exits as a finished run does.
    inject.signal(libc::SIGINT);
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let stats = stack.stats();
    let truth = truth.finish();
    let wheels = wheels.finish();
    debug_dump(&stack, &wheels, &truth);

    for (name, _) in &kills {
        let row = service(&stats, name);
        assert_eq!(row["restarts"], 1, "{row}");
        assert_eq!(row["state"], "running", "{row}");
    }
    let (v, w) = assert_within_limits(&wheels, &truth);
    println!("peak speeds over the run: {v:.1} cm/s, {w:.2} rad/s");
    // Without control the plant stops the wheels within 3 periods (plus a camera frame and
    // scheduling), and stays stopped until control is back (1 s restart delay).
    let control_killed = kills[3].1;
    let from = truth_at(&truth, control_killed + Duration::from_millis(250));
    let to = truth_at(&truth, control_killed + Duration::from_millis(950));
    assert!(
        from.distance(to) < 0.05,
        "the robot moved {:.2} cm without control",
        from.distance(to)
    );
    // Recovered: the robot drives again after the last restart.
    let end = truth.last().map(|(_, p)| pose(p)).unwrap();
    let back = truth_at(&truth, control_back);
    assert!(
        back.distance(end) > 10.0,
        "the robot did not resume after control's restart ({:.1} cm)",
        back.distance(end)
    );
    stack.stop();
}

#[test]
fn fifty_kill_restart_cycles_leave_no_growth_in_shared_memory_or_the_root_path() {
    let _one = one_at_a_time();
    let stack = Stack::start(
        "cycles",
        "[launch]\nrestart-initial-ms = 50\nrestart-max-ms = 300\n",
    );
    let count = |stack: &Stack| {
        let shm = shm_entries(&stack.bus.file_prefix()).len();
        let files: usize = ["nodes", "services"]
            .iter()
            .map(|d| files_under(&stack.bus.root_path.join(d)).len())
            .sum();
        (shm, files)
    };
    let before = count(&stack);
    let names = DEFAULT_SERVICES;
    for cycle in 0..50 {
        kill_and_await_restart(&stack, names[cycle % names.len()], Duration::from_secs(15));
    }
    // Let the last restarted service finish opening its ports.
    std::thread::sleep(Duration::from_millis(1500));
    let after = count(&stack);
    println!("shared-memory entries, iceoryx2 files: before {before:?}, after 50 cycles {after:?}");
    assert!(
        after.0 <= before.0 && after.1 <= before.1,
        "50 kill/restart cycles grew the shared memory or the root path: {before:?} → {after:?}\n{:?}",
        shm_entries(&stack.bus.file_prefix())
    );
    let stats = stack.stats();
    let restarts: u64 = names
        .iter()
        .map(|n| service(&stats, n)["restarts"].as_u64().unwrap())
        .sum();
    assert_eq!(restarts, 50, "{stats}");
    stack.stop();
}

#[test]
fn gateway_killed_the_robot_finishes_its_path_stops_and_resumes_with_the_session() {
    let _one = one_at_a_time();
    // The gateway stays down for 6 s.
    let (stack, _, gateway) = Stack::start_with_gateway(
        "gwkill",
        "[launch]\nrestart-initial-ms = 6000\nrestart-max-ms = 10000\n",
    );
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &circling_scenario(stack.dir(), 22.0, false),
        22.0,
        "",
    );
    let started_at = Instant::now();
    let operator = std::thread::spawn(move || run_operator(&op));
    std::thread::sleep(Duration::from_secs(6));
    let killed = kill_and_await_restart(&stack, "gateway", Duration::from_secs(20));
    let back = Instant::now();
    let run = operator.join().unwrap();
    let truth = truth.finish();
    let wheels = wheels.finish();
    debug_dump(&stack, &wheels, &truth);
    let at = |t: Instant| truth_at(&truth, t);

    assert!(
        at(killed).distance(at(killed - Duration::from_secs(2))) > 10.0,
        "the robot should drive before the kill"
    );
    let still =
        at(killed + Duration::from_millis(2500)).distance(at(killed + Duration::from_millis(5800)));
    assert!(
        still < 0.1,
        "the robot moved {still:.2} cm without its gateway"
    );
    assert!(
        at(back).distance(at(back + Duration::from_secs(5))) > 10.0,
        "the robot should resume once the gateway is back"
    );
    assert_within_limits(&wheels, &truth);
    assert_exactly_once_or_reported(&wheels);
    // The session resumed: commands issued after the gateway's return ran (every other one is
    // a reported skip, checked above). Liveness, not a share: how many run depends on how the
    // machine schedules the new session's handshake.
    let back_s = back.duration_since(started_at).as_secs_f64();
    let (executed, total) = executed_share(&run, back_s + 2.0, f64::INFINITY);
    println!("{executed} of {total} commands after the gateway's return ran");
    assert!(
        total > 5 && executed > 0,
        "none of the {total} commands after the gateway's return ran"
    );
    let stats = stack.stats();
    assert_eq!(service(&stats, "gateway")["restarts"], 1);
    stack.stop();
}

#[test]
fn operator_killed_and_restarted_a_new_session_resumes_and_the_virtual_robot_resyncs() {
    let _one = one_at_a_time();
    let (stack, _, gateway) = Stack::start_with_gateway("opkill", "");
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let first = stack.operator_config(
        "first.toml",
        gateway,
        &circling_scenario(stack.dir(), 30.0, false),
        30.0,
        "",
    );
    let mut child = Watched::new(
        std::process::Command::new(common::YONDER)
            .args(["run", "operator", "--config", first.to_str().unwrap()])
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_secs(6));
    child.signal(libc::SIGKILL);
    let killed = Instant::now();
    child.wait(Duration::from_secs(5));
    if std::env::var_os("FAULTS_DEBUG").is_some() {
        eprintln!("first operator:\n{}{}", child.stdout(), child.stderr());
    }
    let epoch_before = wheels.samples().last().unwrap().1.epoch;
    std::thread::sleep(Duration::from_secs(3));
    // The second operator continues on the same circle.
    let second = stack.operator_config(
        "second.toml",
        gateway,
        &circling_scenario(stack.dir(), 14.0, true),
        14.0,
        "",
    );
    let restarted = Instant::now();
    let run = run_operator(&second);
    let truth = truth.finish();
    let wheels = wheels.finish();
    debug_dump(&stack, &wheels, &truth);
    let at = |t: Instant| truth_at(&truth, t);

    let still = at(killed + Duration::from_millis(2500)).distance(at(restarted));
    assert!(
        still < 0.1,
        "the robot moved {still:.2} cm without an operator"
    );
    assert!(
        at(restarted + Duration::from_secs(2)).distance(at(restarted + Duration::from_secs(12)))
            > 20.0,
        "the robot should drive for the second operator"
    );
    // The second session runs in an epoch of its own, and its virtual robot starts from the
    // real robot's posture.
    let epoch_after = wheels.last().unwrap().1.epoch;
    assert!(
        epoch_after > epoch_before,
        "a new operator session must start a new epoch at the robot ({epoch_before} → {epoch_after})"
    );
    assert!(run.metrics.resyncs >= 1, "{} resyncs", run.metrics.resyncs);
    let (executed, total) = executed_share(&run, 2.0, f64::INFINITY);
    assert!(
        executed * 10 >= total * 8,
        "only {executed} of {total} commands of the second session ran"
    );
    let worst = run
        .trace
        .commands
        .iter()
        .filter(|c| issue_s(&run, c) > 2.0)
        .filter_map(|c| Some(c.virtual_pose.distance(c.start_pose?)))
        .fold(0.0, f64::max);
    // 5 cm, plus how far the robot drives in the worst lateness of the operator's own issue
    // schedule in this run (the estimator assumes commands exactly T apart).
    let late_s = issue_lateness_max_s(&run);
    let allowed = 5.0 + V_MAX_CM_S * late_s;
    println!("virtual vs real: worst {worst:.2} cm; issue lateness max {late_s:.3} s");
    assert!(
        worst < allowed,
        "virtual and real robot {worst:.2} cm apart (allowed {allowed:.2} cm)"
    );
    assert_within_limits(&wheels, &truth);
    assert_exactly_once_or_reported(&wheels);
    stack.stop();
}

#[test]
fn link_flapping_for_a_minute_executes_no_stale_command_and_crashes_nothing() {
    let _one = one_at_a_time();
    let (stack, _, gateway) = Stack::start_with_gateway("flap", "");
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let filtered = Recorder::start(&stack.bus, FILTER_COMMAND_TOPIC);
    let seconds = 60.0;
    // The same-domain delay both ways, and every 4 s the link drops for 1.5 s, alternating
    // towards the robot, back from it, and both ways.
    let profile = LinkSpec::profile(teleop::delay::Profile::SameDomain);
    let mut cfg = NetemConfig::new(
        "127.0.0.1:0".parse().unwrap(),
        gateway,
        profile.clone(),
        profile,
        7,
    );
    let directions = [
        OutageDirection::LocalToRemote,
        OutageDirection::RemoteToLocal,
        OutageDirection::Both,
    ];
    cfg.outages = (0..14u32)
        .map(|i| Outage {
            start_s: 4.0 + 4.0 * f64::from(i),
            duration_s: 1.5,
            direction: directions[i as usize % directions.len()],
        })
        .collect();
    let netem = Netem::bind(cfg).unwrap();
    let front = netem.listen_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let netem_thread = std::thread::spawn(move || netem.run(&s2));
    let scenario = circling_scenario(stack.dir(), seconds, false);
    let op = stack.operator_config("operator.toml", front, &scenario, seconds, "");
    let run = run_operator(&op);
    stop.store(true, Ordering::Relaxed);
    netem_thread.join().unwrap().unwrap();
    let wheels = wheels.finish();
    let truth = truth.finish();
    let filtered = filtered.finish();
    debug_dump(&stack, &wheels, &truth);
    let stats = stack.stats();

    // Nothing crashed or restarted.
    for name in &stack.services {
        let row = service(&stats, name);
        assert_eq!(row["restarts"], 0, "{row}");
        assert_eq!(row["state"], "running", "{row}");
    }
    // No command older than max-command-age-s (3 s) when it became available to the robot
    // (left the Command Filter), where the rule applies; exact, whatever the machine's load.
    // Both sites' stamps are this machine's CLOCK_MONOTONIC.
    let availability: BTreeMap<(u64, u32), (u64, i64)> = filtered
        .iter()
        .filter(|(_, f)| f.kind == CommandKind::Command as u8)
        .map(|(_, f)| ((f.epoch, f.index), (f.emit_ns, f.issue_ns)))
        .collect();
    let mut oldest_available = 0.0f64;
    let mut oldest_started = 0.0f64;
    for (_, w) in &wheels {
        for k in w.started_first..w.started_first + w.started_count {
            let Some(&(emit_ns, issue_ns)) = availability.get(&(w.epoch, k)) else {
                panic!(
                    "command {k} of epoch {} started without leaving the filter",
                    w.epoch
                );
            };
            oldest_available = oldest_available.max((emit_ns as i64 - issue_ns) as f64 * NS);
            oldest_started = oldest_started.max((w.header.origin_ns as i64 - issue_ns) as f64 * NS);
        }
    }
    println!(
        "oldest command: {oldest_available:.2} s when available, {oldest_started:.2} s when started"
    );
    assert!(
        oldest_available <= 3.0,
        "a command {oldest_available:.2} s old was accepted"
    );
    let gaps = assert_exactly_once_or_reported(&wheels);
    assert_within_limits(&wheels, &truth);
    // The robot kept being driven: after every cut some command issued before the next-but-one
    // cut ran, and after the last cuts too. Liveness, not a share: how many run depends on how
    // the machine schedules the resyncs.
    let (executed, total) = executed_share(&run, 0.0, seconds);
    println!(
        "{executed} of {total} commands ran, {gaps} epochs with skips, {} resyncs, {} notices",
        run.metrics.resyncs,
        run.notices.len()
    );
    for i in 0..14 {
        // From 0.5 s after cut i ends to the start of cut i + 2 (the end of the run for the
        // last two): recovering from a cut may take the machine until the next one.
        let from = 4.0 * f64::from(i) + 6.0;
        let to = (4.0 * f64::from(i) + 12.0).min(seconds);
        let (ran, issued) = executed_share(&run, from, to);
        assert!(
            ran > 0,
            "none of the {issued} commands issued between {from} and {to} s ran"
        );
    }
    stack.stop();
}

/// The operator PC's clock as the robot sees it: this machine's monotonic clock plus an offset
/// the test moves.
struct JumpingClock(Arc<AtomicI64>);

impl Clock for JumpingClock {
    fn now_ns(&self) -> i64 {
        services::clock::monotonic_ns() + self.0.load(Ordering::Relaxed)
    }
}

#[test]
fn operator_clock_jumps_forward_and_backward_estimates_recover_no_command_twice_or_lost_silently() {
    let _one = one_at_a_time();
    let (stack, _, gateway) = Stack::start_with_gateway("jump", "");
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let link = Recorder::start(&stack.bus, LINK_STATE_TOPIC);
    let seconds = 36.0;
    let scenario = circling_scenario(stack.dir(), seconds, false);
    let op = stack.operator_config("operator.toml", gateway, &scenario, seconds, "");
    let offset = Arc::new(AtomicI64::new(0));
    let (forward, backward) = (15_000_000_000i64, -40_000_000_000i64);
    let o2 = offset.clone();
    let jumper = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_secs(8));
        o2.fetch_add(forward, Ordering::Relaxed);
        std::thread::sleep(Duration::from_secs(10));
        o2.fetch_add(backward, Ordering::Relaxed);
    });
    let clock = JumpingClock(offset);
    let run = services::operator::run_with_clock(
        &OperatorConfig::load(&op).unwrap(),
        false,
        &Shutdown::new(),
        &clock,
    )
    .unwrap();
    jumper.join().unwrap();
    let wheels = wheels.finish();
    let link = link.finish();
    let truth = truth.finish();
    debug_dump(&stack, &wheels, &truth);

    let total_jump = forward + backward;
    assert_eq!(
        run.schedule_jumps, 2,
        "the issue schedule follows both jumps"
    );
    // Both ends detected both steps and converged on the new offset (robot − operator here;
    // the gateway's is operator − robot).
    assert!(run.clock.steps >= 2, "{:?}", run.clock);
    let op_err = run.clock_offset_ns.unwrap() + total_jump;
    let gw_err = link.last().unwrap().1.clock_offset_ns - total_jump;
    println!(
        "offset error after the jumps: operator {:.3} ms, gateway {:.3} ms; clock sync {:?}",
        op_err as f64 * 1e-6,
        gw_err as f64 * 1e-6,
        run.clock
    );
    assert!(
        op_err.abs() < 10_000_000,
        "operator offset off by {op_err} ns"
    );
    assert!(
        gw_err.abs() < 10_000_000,
        "gateway offset off by {gw_err} ns"
    );
    // Exactly once, or reported: every gap is a new epoch with a reason, and the operator
    // heard of every epoch the robot started for a reason other than its own start.
    let gaps = assert_exactly_once_or_reported(&wheels);
    let robot_resyncs = wheels
        .iter()
        // Not the controller's own start, nor the operator's session start (it knows).
        .filter(|(_, w)| {
            w.resync()
                .is_some_and(|r| !matches!(r, ResyncReason::Startup | ResyncReason::NewSession))
        })
        .map(|(_, w)| w.epoch)
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let told = run
        .notices
        .iter()
        .filter(|n| n.reason != NoticeReason::StopExecuted)
        .count();
    println!(
        "{gaps} gaps, {robot_resyncs} robot resyncs, {told} notices: {:?}",
        run.notices
    );
    assert!(
        told >= robot_resyncs,
        "{robot_resyncs} robot resyncs but {told} notices"
    );
    // Driving again at the end.
    let (late, late_total) = executed_share(&run, seconds - 8.0, seconds);
    assert!(
        late * 10 >= late_total * 8,
        "only {late} of {late_total} of the last commands ran"
    );
    stack.stop();
}

/// Spins on `cpu` at SCHED_FIFO `priority` (0: normal scheduling) for `busy` of every
/// `period` until `stop`. Returns whether the policy was applied.
fn hog(
    cpu: usize,
    priority: i32,
    busy: Duration,
    period: Duration,
    start: Instant,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<bool> {
    std::thread::spawn(move || {
        // SAFETY: plain libc calls on this thread with initialised arguments.
        let applied = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            priority == 0 || {
                let p = libc::sched_param {
                    sched_priority: priority,
                };
                libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0
            }
        };
        // Busy in the windows [start + k period, start + k period + busy) of a schedule all
        // hogs share, so that every core is taken at once however late a thread starts (the
        // bursts of hogs started one after the other on a busy machine never overlapped, and
        // control, not pinned, ran on the free core).
        while !stop.load(Ordering::Relaxed) {
            let k = (start.elapsed().as_nanos() / period.as_nanos()) as u32;
            let from = start + period * k;
            while from.elapsed() < busy {
                std::hint::spin_loop();
            }
            std::thread::sleep((from + period).saturating_duration_since(Instant::now()));
        }
        applied
    })
}

fn control_overruns(stack: &Stack) -> u64 {
    stack.stats()["loops"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == "control")
        .unwrap()["overruns"]
        .as_u64()
        .unwrap()
}

#[test]
fn cpu_hog_on_both_cores_overruns_are_counted_and_the_robot_stays_safe() {
    let _one = one_at_a_time();
    let stack = Stack::start("hog", "");
    let truth = Recorder::start(&stack.bus, SIM_TRUTH_TOPIC);
    let wheels = Recorder::start(&stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let rt = stack
        .output()
        .lines()
        .any(|l| l.contains("control: stack") && l.contains("policy fifo"));
    let cpus = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(2);
    let mut inject = stack.inject_scenario(&circling_scenario(stack.dir(), 16.0, false), 16.0);
    std::thread::sleep(Duration::from_secs(2));

    // A normal-priority hog on every core: the real-time loop does not notice.
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let hogs: Vec<_> = (0..cpus)
        .map(|c| {
            hog(
                c,
                0,
                Duration::from_secs(1),
                Duration::from_secs(1),
                start,
                stop.clone(),
            )
        })
        .collect();
    std::thread::sleep(Duration::from_secs(5));
    stop.store(true, Ordering::Relaxed);
    hogs.into_iter().for_each(|h| assert!(h.join().unwrap()));
    // Not asserted: on a virtual machine the host may preempt a whole vCPU, which no policy
    // inside the guest prevents (stack.rs checks the loop on a calmer machine).
    let calm = control_overruns(&stack);
    println!(
        "control overruns under a normal-priority hog on every core: {calm} (SCHED_FIFO: {rt})"
    );

    // A real-time hog above control, 150 ms of every 500 ms on every core: ticks are missed,
    // counted and reported, and the robot stays safe.
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let hogs: Vec<_> = (0..cpus)
        .map(|c| {
            hog(
                c,
                90,
                Duration::from_millis(150),
                Duration::from_millis(500),
                start,
                stop.clone(),
            )
        })
        .collect();
    std::thread::sleep(Duration::from_secs(5));
    stop.store(true, Ordering::Relaxed);
    let fifo = hogs.into_iter().all(|h| h.join().unwrap());
    let status = inject.wait(Duration::from_secs(60));
    assert!(status.success(), "inject failed: {}", inject.stderr());
    let overruns = control_overruns(&stack) - calm;
    let truth = truth.finish();
    let wheels = wheels.finish();
    debug_dump(&stack, &wheels, &truth);
    println!("control overruns under the real-time hog: {overruns}");
    if fifo {
        assert!(
            overruns > 0,
            "a real-time hog above control must make it overrun"
        );
    }
    let (v, w) = assert_within_limits(&wheels, &truth);
    println!("peak speeds: {v:.1} cm/s, {w:.2} rad/s");
    let out = stack.stop();
    if fifo {
        // control's own summary when it stops says the same.
        let reported: u64 = out
            .lines()
            .find_map(|l| {
                l.split("control: ")
                    .nth(1)?
                    .split(" overrun(s)")
                    .next()?
                    .rsplit(' ')
                    .next()?
                    .parse()
                    .ok()
            })
            .unwrap_or_else(|| panic!("control printed no overrun summary:\n{out}"));
        assert!(
            reported >= overruns && reported > 0,
            "control reported {reported} overruns, stats {overruns}"
        );
    }
}
