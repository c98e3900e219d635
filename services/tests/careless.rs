//! The tools used as a careless person uses them (issue 14), with the real `yonder` binary:
//! a launcher stopped, killed, started twice or given a config that is edited under it; a
//! service that fails at every start; output piped into `head`; `stats` and `inject` with no
//! stack; files that are devices, FIFOs or directories. Each test states the claim it checks;
//! every child has a watchdog, so nothing hangs, and no bound below is a timing margin.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use services::bus::{BusConfig, files_under, shm_entries};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::*;

/// Watchdog of every wait below: far longer than anything takes on a loaded machine.
const WATCHDOG: Duration = Duration::from_secs(120);

fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < WATCHDOG, "never happened: {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `(service, pid)` of every `[launch] started SERVICE (pid N, …)` line.
fn started(launcher_stderr: &str) -> Vec<(String, u32)> {
    launcher_stderr
        .lines()
        .filter_map(|l| {
            let rest = l.strip_prefix("[launch] started ")?;
            let (name, rest) = rest.split_once(" (pid ")?;
            let pid = rest.split([',', ')']).next()?.parse().ok()?;
            Some((name.to_owned(), pid))
        })
        .collect()
}

fn launch(config: &Path, only: &str) -> Watched {
    let mut c = Command::new(YONDER);
    c.args(["launch", "--config", config.to_str().unwrap()]);
    if !only.is_empty() {
        c.args(["--only", only]);
    }
    let child = c
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Watched::new(child)
}

/// Waits until every service in `names` runs on `bus` (its node is alive).
fn wait_for_nodes(bus: &BusConfig, names: &[&str]) {
    wait_until(&format!("{names:?} alive on {}", bus.prefix), || {
        let live = bus.live_nodes().unwrap();
        names.iter().all(|n| live.iter().any(|(m, _)| m == n))
    });
}

const FAST_LAUNCH: &str =
    "[launch]\nrestart-initial-ms = 50\nrestart-max-ms = 2000\nstop-timeout-ms = 5000\n";

/// The simulated plant's section: the shipped map, a start inside it.
fn plant_section() -> String {
    format!(
        "[plant-sim]\nmap = \"{}\"\nstart = {{ x-cm = 30.0, y-cm = 40.0, theta-deg = 0.0 }}\n",
        repo("maps/thesis-sim.toml").display()
    )
}

// ------------------------------------------------------------------- finding 1: root path

/// The launcher removes only what the stack created: a root path the person made, with their
/// empty directories in it, stays as it was; a root path the launcher had to create goes,
/// with the parent it created.
#[test]
fn launch_removes_only_what_the_stack_created() {
    let dir = TempDir::new("careless-root");
    let mut bus = BusConfig::isolated("cr");
    bus.root_path = dir.0.join("mine");
    for d in ["keep-empty", "p/build/cache"] {
        std::fs::create_dir_all(bus.root_path.join(d)).unwrap();
    }
    let config = write_config(&dir, &bus, &["command-filter"], FAST_LAUNCH);
    let mut l = launch(&config, "");
    wait_for_nodes(&bus, &["command-filter"]);
    assert!(
        bus.root_path
            .join(format!("{}_launch/config.toml", bus.prefix))
            .is_file()
    );
    l.signal(libc::SIGTERM);
    let status = l.wait(WATCHDOG);
    assert!(status.success(), "{}", l.stderr());
    for d in ["keep-empty", "p/build/cache"] {
        assert!(
            bus.root_path.join(d).is_dir(),
            "{d} removed:\n{}",
            l.stderr()
        );
    }
    let mut left: Vec<String> = std::fs::read_dir(&bus.root_path)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        vec!["keep-empty", "p"],
        "only the person's directories stay"
    );
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());

    // A root path that did not exist, two levels below an existing directory.
    bus.root_path = dir.0.join("made/by/launch");
    let config = write_config(&dir, &bus, &["command-filter"], FAST_LAUNCH);
    let mut l = launch(&config, "");
    wait_for_nodes(&bus, &["command-filter"]);
    l.signal(libc::SIGINT);
    assert!(l.wait(WATCHDOG).success(), "{}", l.stderr());
    assert!(!dir.0.join("made").exists(), "{}", l.stderr());
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());
}

// --------------------------------------------------------- finding 6: second launcher, give-up

/// A second launcher of the same stack is refused at once, naming the first; so is a launcher
/// of a stack whose services already run without one.
#[test]
fn launch_refuses_a_second_launcher_and_services_already_running() {
    let dir = TempDir::new("careless-twice");
    let bus = BusConfig::isolated("ct");
    let config = write_config(&dir, &bus, &["command-filter"], FAST_LAUNCH);
    let mut first = launch(&config, "");
    wait_for_nodes(&bus, &["command-filter"]);
    let (status, _, err) = run_yonder(&["launch", "--config", config.to_str().unwrap()], WATCHDOG);
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "another `yonder launch` (pid {}, config {}) runs this stack (bus {} at {})",
            first.id(),
            config.display(),
            bus.prefix,
            bus.root_path.display()
        )),
        "{err}"
    );
    assert!(!err.contains("started"), "{err}");
    // The first one was not disturbed.
    assert_eq!(started(&first.stderr()).len(), 1, "{}", first.stderr());
    first.signal(libc::SIGTERM);
    assert!(first.wait(WATCHDOG).success());

    // A service started by hand on the same bus.
    let by_hand = Command::new(YONDER)
        .args([
            "run",
            "command-filter",
            "--config",
            config.to_str().unwrap(),
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut by_hand = Watched::new(by_hand);
    wait_for_nodes(&bus, &["command-filter"]);
    let (status, _, err) = run_yonder(&["launch", "--config", config.to_str().unwrap()], WATCHDOG);
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "services already run on bus {} at {}: command-filter (pid {})",
            bus.prefix,
            bus.root_path.display(),
            by_hand.id()
        )),
        "{err}"
    );
    by_hand.signal(libc::SIGTERM);
    assert!(by_hand.wait(WATCHDOG).success());
    bus.remove_domain().unwrap();
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
}

/// A service that fails at every start (here: control pinned to a CPU this machine does not
/// have, with `require = true`) is restarted with growing delays and given up after
/// `restart-limit` failures in a row; the launcher says so, stops and exits 1.
#[test]
fn launch_gives_up_a_service_that_fails_every_start() {
    let dir = TempDir::new("careless-giveup");
    let bus = BusConfig::isolated("cg");
    let config = write_config(
        &dir,
        &bus,
        &["control"],
        "[control.rt]\npolicy = \"other\"\ncpu-affinity = [1023]\nrequire = true\n\
         [launch]\nrestart-initial-ms = 20\nrestart-max-ms = 5000\nrestart-limit = 3\n",
    );
    let mut l = launch(&config, "");
    let status = l.wait(WATCHDOG);
    let err = l.stderr();
    assert_eq!(status.code(), Some(1), "{err}");
    assert_eq!(started(&err).len(), 3, "{err}");
    assert!(
        err.contains("restarting control in 20 ms (restart 1)"),
        "{err}"
    );
    assert!(
        err.contains("restarting control in 40 ms (restart 2)"),
        "{err}"
    );
    assert!(
        err.contains(
            "[launch] control failed 3 times in a row, each within 5.0 s of its start (last: \
             exited with status 1): not restarting it"
        ),
        "{err}"
    );
    assert!(err.contains("[launch] gave up on control"), "{err}");
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
    assert!(!bus.root_path.exists(), "{err}");
}

// ------------------------------------------------- finding 7: the configuration it started with

/// The config file is edited under a running launcher (another bus prefix); a service that
/// stops afterwards is restarted by the launcher on the bus it started with, from its snapshot.
#[test]
fn launch_restarts_services_with_the_configuration_it_started_with() {
    let dir = TempDir::new("careless-edit");
    let bus = BusConfig::isolated("ce");
    let config = write_config(&dir, &bus, &["command-filter"], FAST_LAUNCH);
    let mut l = launch(&config, "");
    wait_for_nodes(&bus, &["command-filter"]);
    let first = started(&l.stderr())[0].1;
    let mut edited = bus.clone();
    edited.prefix = format!("{}edit", bus.prefix);
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace(
            &format!("prefix = \"{}\"", bus.prefix),
            &format!("prefix = \"{}\"", edited.prefix),
        ),
    )
    .unwrap();
    // It stops cleanly (no stale files), unasked by the launcher, which restarts it.
    // SAFETY: the launcher's child, alive (its node is on the bus).
    unsafe { libc::kill(first as libc::pid_t, libc::SIGTERM) };
    wait_until("the restart", || started(&l.stderr()).len() == 2);
    let second = started(&l.stderr())[1].1;
    wait_until("the restarted command-filter on the original bus", || {
        bus.live_nodes()
            .unwrap()
            .contains(&("command-filter".to_owned(), second))
    });
    assert_eq!(edited.live_nodes().unwrap(), Vec::new());
    l.signal(libc::SIGTERM);
    assert!(l.wait(WATCHDOG).success(), "{}", l.stderr());
    assert!(
        !edited
            .root_path
            .join(format!("{}_launch", edited.prefix))
            .exists()
    );
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
    assert_eq!(shm_entries(&edited.file_prefix()), Vec::<PathBuf>::new());
}

// ------------------------------------------------------------------ finding 5: SIGKILL

/// `yonder launch` SIGKILLed: its services get SIGHUP from the kernel, stop cleanly (exit 0,
/// each writes its histogram log, control's included) and the last one out removes the domain
/// and what the launcher created: nothing is left in /dev/shm or under the root path.
///
/// This test process becomes a subreaper, so that the orphaned services are handed to it and
/// their exit statuses can be read; no other test of this binary leaves orphans.
#[test]
fn launch_killed_with_sigkill_leaves_nothing_and_its_services_keep_their_logs() {
    // SAFETY: prctl with integer arguments only.
    assert_eq!(
        unsafe { libc::prctl(libc::PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) },
        0
    );
    let dir = TempDir::new("careless-kill");
    let mut bus = BusConfig::isolated("ck");
    bus.root_path = dir.0.join("bus/root");
    let logs = dir.0.join("logs");
    let services = ["plant-sim", "command-filter", "control", "supervisor-feed"];
    let config = write_config(
        &dir,
        &bus,
        &services,
        &format!(
            "log-dir = \"{}\"\n{}{FAST_LAUNCH}",
            logs.display(),
            plant_section()
        ),
    );
    let mut l = launch(&config, "");
    wait_for_nodes(&bus, &services);
    // A node can be up before the launcher's line about it has been read, and before the
    // service is in its loop: the claim is about services that run (each has reported health).
    wait_until("the launcher's started lines", || {
        started(&l.stderr()).len() == services.len()
    });
    wait_until("every service in its loop", || {
        let (status, out, _) = run_yonder(
            &[
                "stats",
                "--config",
                config.to_str().unwrap(),
                "--once",
                "--json",
            ],
            WATCHDOG,
        );
        let Ok(s) = serde_json::from_str::<serde_json::Value>(&out) else {
            return false;
        };
        status.success()
            && services.iter().all(|n| {
                s["services"].as_array().is_some_and(|a| {
                    a.iter().any(|r| {
                        r["name"] == *n
                            && matches!(r["state"].as_str(), Some("running" | "degraded"))
                    })
                })
            })
    });
    let pids = started(&l.stderr());
    assert_eq!(pids.len(), services.len(), "{}", l.stderr());
    l.signal(libc::SIGKILL);
    l.wait(WATCHDOG);
    for (name, pid) in &pids {
        let mut status = 0;
        wait_until(&format!("{name} (pid {pid}) stops"), || {
            // SAFETY: waitpid on a pid that was handed to this subreaper; WNOHANG.
            unsafe { libc::waitpid(*pid as libc::pid_t, &mut status, libc::WNOHANG) != 0 }
        });
        assert!(
            libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
            "{name} ended with wait status {status:#x}:\n{}",
            l.stderr()
        );
    }
    let mut written: Vec<String> = std::fs::read_dir(&logs)
        .map(|d| {
            d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    written.sort();
    let mut expected: Vec<String> = pids
        .iter()
        .map(|(name, pid)| format!("{name}-{pid}.hlog"))
        .collect();
    expected.sort();
    assert_eq!(
        written, expected,
        "every service shut down cleanly and kept its log"
    );
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());
    assert!(
        !dir.0.join("bus").exists(),
        "left under the root path: {:?}",
        files_under(&dir.0.join("bus"))
    );
}

// ------------------------------------------------------------------ finding 4: closed pipes

/// Spawns `yonder args` with stdout and stderr piped; the test reads what it wants and closes
/// the read ends, as `yonder … | head` does.
fn spawn_into_closing_pipe(args: &[&str]) -> Child {
    Command::new(YONDER)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn wait_child(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > WATCHDOG {
            let _ = child.kill();
            panic!("overran the watchdog");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `yonder experiment … | head -1`: the first line reaches the reader, the rest of the table
/// is dropped without an error, the files are still written and the exit status is 0.
#[test]
fn experiment_into_a_pipe_closed_after_one_line_finishes_quietly() {
    let dir = TempDir::new("careless-head");
    let out = dir.0.join("plots");
    let scenario = repo("scenarios/thesis-sim.toml");
    let mut child = spawn_into_closing_pipe(&[
        "experiment",
        scenario.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let mut stdout = child.stdout.take().unwrap();
    let mut first = [0u8; 19];
    stdout.read_exact(&mut first).unwrap();
    drop(stdout);
    let mut stderr = child.stderr.take().unwrap();
    let status = wait_child(&mut child);
    let mut err = String::new();
    stderr.read_to_string(&mut err).unwrap();
    assert!(status.success(), "{status:?}: {err}");
    assert!(
        !err.contains("panicked") && !err.contains("Broken pipe"),
        "{err}"
    );
    assert!(String::from_utf8_lossy(&first).starts_with("scenario thesis-sim"));
    for f in ["report.json", "time-difference.svg", "delays.svg"] {
        assert!(out.join(f).is_file(), "{f} not written");
    }
}

/// A service whose stdout and stderr readers went away (the launcher killed, `2>&1 | head`)
/// keeps running, and still stops cleanly on SIGTERM: exit 0, histogram log written, where it
/// used to panic on its first line (exit 101).
#[test]
fn services_keep_running_and_stop_cleanly_when_their_output_readers_are_gone() {
    let dir = TempDir::new("careless-svc");
    let bus = BusConfig::isolated("cs");
    let logs = dir.0.join("logs");
    let config = write_config(
        &dir,
        &bus,
        &["command-filter", "control", "supervisor-feed"],
        &format!("log-dir = \"{}\"\n", logs.display()),
    );
    for service in ["control", "supervisor-feed", "command-filter"] {
        let mut child =
            spawn_into_closing_pipe(&["run", service, "--config", config.to_str().unwrap()]);
        drop(child.stdout.take());
        drop(child.stderr.take());
        wait_for_nodes(&bus, &[service]);
        assert_eq!(child.try_wait().unwrap(), None, "{service} died");
        // SAFETY: our own child, not yet reaped.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        let status = wait_child(&mut child);
        assert!(status.success(), "{service}: {status:?}");
        let log = logs.join(format!("{service}-{}.hlog", child.id()));
        assert!(log.is_file(), "{service}: no {}", log.display());
    }
    bus.remove_domain().unwrap();
}

/// The operator's messages to a closed stderr: it runs as it would with a terminal and exits
/// with the same status (no panic).
#[test]
fn operator_with_a_closed_stderr_exits_as_with_an_open_one() {
    let dir = TempDir::new("careless-op");
    let keys = services::keygen::LocalKeys::create(&dir.0).unwrap();
    // Nobody listens at the gateway address: no session comes up, the operator says so every
    // time it gives up waiting, and exits with an error.
    let gateway = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = gateway.local_addr().unwrap();
    drop(gateway);
    let config = dir.0.join("operator.toml");
    std::fs::write(
        &config,
        format!(
            "[operator]\ngateway = \"{addr}\"\nbind = \"127.0.0.1:0\"\nkey-file = \"operator.key\"\n\
             robot-public-key = \"{}\"\nscenario = \"{}\"\narchitecture = \"final\"\n\
             duration-s = 1.0\ndrain-s = 0.5\nstatus = true\nlink-timeout-ms = 300\n",
            keys.robot_public,
            repo("scenarios/thesis-sim.toml").display()
        ),
    )
    .unwrap();
    let args = ["run", "operator", "--config", config.to_str().unwrap()];
    let (open, _, open_err) = run_yonder(&args, WATCHDOG);
    assert!(
        open_err.contains("no session with the robot was ever established"),
        "{open_err}"
    );
    assert_eq!(open.code(), Some(1), "{open_err}");
    let mut child = spawn_into_closing_pipe(&args);
    drop(child.stdout.take());
    drop(child.stderr.take());
    let closed = wait_child(&mut child);
    assert_eq!(
        closed.code(),
        open.code(),
        "closed: {closed:?}, open: {open:?}"
    );
    assert_ne!(closed.code(), Some(101));
}

/// `yonder launch … 2>&1 | head -3`, then Ctrl-C: the launcher keeps supervising with its
/// output gone, and stops cleanly (exit 0, nothing left) on SIGINT.
#[test]
fn launch_with_its_output_closed_stops_cleanly_on_ctrl_c() {
    let dir = TempDir::new("careless-lhead");
    let bus = BusConfig::isolated("cl");
    let config = write_config(&dir, &bus, &["command-filter", "control"], FAST_LAUNCH);
    let mut child = spawn_into_closing_pipe(&["launch", "--config", config.to_str().unwrap()]);
    let mut err = child.stderr.take().unwrap();
    let mut head = [0u8; 64];
    err.read_exact(&mut head).unwrap();
    drop(err);
    drop(child.stdout.take());
    wait_for_nodes(&bus, &["command-filter", "control"]);
    // SAFETY: our own child, not yet reaped.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = wait_child(&mut child);
    assert!(status.success(), "{status:?}");
    assert_eq!(bus.live_nodes().unwrap(), Vec::new());
    assert_eq!(files_under(&bus.root_path), Vec::<PathBuf>::new());
    assert_eq!(shm_entries(&bus.file_prefix()), Vec::<PathBuf>::new());
}

// --------------------------------------------------------- finding 8: no stack running

/// `yonder stats --once` and `yonder inject` with no stack: exit 1 with a message saying how
/// to start it, and create nothing (no root path, no shared memory).
#[test]
fn stats_and_inject_without_a_stack_exit_1_and_create_nothing() {
    let dir = TempDir::new("careless-nostack");
    let bus = BusConfig::isolated("cn");
    let config = write_config(&dir, &bus, &["command-filter", "control"], "");
    let c = config.to_str().unwrap();
    let scenario = repo("scenarios/thesis-sim.toml");
    for args in [
        vec!["stats", "--config", c, "--once"],
        vec!["stats", "--config", c, "--once", "--json"],
        vec!["inject", scenario.to_str().unwrap(), "--config", c],
    ] {
        let (status, out, err) = run_yonder(&args, WATCHDOG);
        assert_eq!(status.code(), Some(1), "{args:?}: {out}{err}");
        assert!(
            err.contains(&format!(
                "on bus {} at {}: start the stack first (`yonder launch --config {c}`)",
                bus.prefix,
                bus.root_path.display()
            )),
            "{args:?}: {err}"
        );
        assert!(!bus.root_path.exists(), "{args:?} created the root path");
        assert_eq!(
            shm_entries(&bus.file_prefix()),
            Vec::<PathBuf>::new(),
            "{args:?}"
        );
    }
}

// ------------------------------------------------- finding 2: files that are not files

/// Every file named on the command line or in a config is a regular file of bounded size:
/// `/dev/zero`, a FIFO and a directory are refused at once with what they are (a recording to
/// replay too: a FIFO used to hang `yonder replay` in its open).
#[test]
fn tools_refuse_devices_fifos_and_directories_at_once() {
    let dir = TempDir::new("careless-files");
    let fifo = dir.0.join("scenario.fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let bus = BusConfig::isolated("cf");
    let config = write_config(
        &dir,
        &bus,
        &["plant-sim", "control"],
        "[plant-sim]\nmap = \"/dev/zero\"\n",
    );
    // replay loads its config before the recording: one without the bad map.
    let plain_dir = TempDir::new("careless-files-plain");
    let plain = write_config(&plain_dir, &bus, &["control"], "");
    let cases: [(Vec<&str>, &str); 7] = [
        (
            vec!["config", "check", config.to_str().unwrap()],
            "[plant-sim] map = \"/dev/zero\": is a character device, not a regular file",
        ),
        (
            vec!["config", "check", "/dev/zero"],
            "/dev/zero: is a character device, not a regular file: give the path of the stack \
             configuration file itself",
        ),
        (
            vec!["experiment", fifo.to_str().unwrap()],
            "is a named pipe (FIFO), not a regular file: give the path of the scenario file",
        ),
        (
            vec!["experiment", dir.0.to_str().unwrap()],
            "is a directory, not a regular file: give the path of the scenario file",
        ),
        (
            vec!["inject", "/dev/zero", "--config", config.to_str().unwrap()],
            "/dev/zero: is a character device, not a regular file",
        ),
        (
            vec![
                "replay",
                fifo.to_str().unwrap(),
                "--config",
                plain.to_str().unwrap(),
            ],
            "is a named pipe (FIFO), not a regular file: give the path of the recording file",
        ),
        (
            vec![
                "replay",
                dir.0.to_str().unwrap(),
                "--config",
                plain.to_str().unwrap(),
            ],
            "is a directory, not a regular file: give the path of the recording file",
        ),
    ];
    for (args, message) in cases {
        let (status, _, err) = run_yonder(&args, WATCHDOG);
        assert_eq!(status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(message), "{args:?}: {err}");
    }
}
