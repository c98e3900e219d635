//! Deployment: `deploy/install.sh` (syntax, dry run, staged install, idempotence, the kept
//! configuration), the systemd units it renders (checked by `systemd-analyze verify` with
//! ExecStart pointing at the binary under test), and a real service process under a fake
//! systemd: a unix datagram socket standing in for `NOTIFY_SOCKET` receives `READY=1`,
//! `WATCHDOG=1` keep-alives and `STOPPING=1`.
//!
//! Nothing here touches the live system: installs go below a temporary `--root`, the dry
//! run writes nothing (checked), and the service runs on an isolated bus.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use services::bus::BusConfig;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn install_sh() -> PathBuf {
    repo("deploy/install.sh")
}

/// Runs `deploy/install.sh args…` with its temporary files in `tmp`.
fn install(args: &[&str], tmp: &Path) -> Output {
    let out = Command::new("bash")
        .arg(install_sh())
        .args(args)
        .env("TMPDIR", tmp)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    println!(
        "install.sh {args:?}: {}\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Every file below `dir`, relative, sorted.
fn files_below(dir: &Path) -> Vec<String> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.push(p.strip_prefix(base).unwrap().display().to_string());
            }
        }
    }
    let mut out = vec![];
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Every service a unit instance is rendered for: those `yonder run` knows, and the two
/// being added (their ordering drop-ins ship already).
fn instances() -> Vec<String> {
    let mut names: Vec<String> = rt_config::ServiceKind::ALL
        .iter()
        .map(|k| k.name().to_owned())
        .collect();
    for extra in ["acquisition", "gateway"] {
        if !names.iter().any(|n| n == extra) {
            names.push(extra.to_owned());
        }
    }
    names
}

#[test]
fn install_script_has_valid_bash_syntax() {
    let out = Command::new("bash")
        .arg("-n")
        .arg(install_sh())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "bash -n deploy/install.sh: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn install_dry_run_lists_every_step_and_writes_nothing() {
    let tmp = TempDir::new("deploy-dry");
    let prefix = tmp.0.join("prefix");
    std::fs::create_dir_all(&prefix).unwrap();
    let scratch = tmp.0.join("scratch");
    std::fs::create_dir_all(&scratch).unwrap();
    let prefix_s = prefix.display().to_string();
    let out = install(
        &["--dry-run", "--prefix", &prefix_s, "--binary", YONDER],
        &scratch,
    );
    assert!(out.status.success());
    let text = stdout(&out);
    let planned = |path: &str| {
        text.lines().any(|l| {
            (l.starts_with("would install ")
                || l.starts_with("unchanged ")
                || l.starts_with("kept "))
                && l.contains(path)
        })
    };
    for path in [
        format!("{prefix_s}/bin/yonder"),
        "/etc/yonder/robot.toml".to_owned(),
        "/etc/systemd/system/yonder@.service".to_owned(),
        "/etc/systemd/system/yonder.target".to_owned(),
        "/etc/systemd/system/yonder@control.service.d/10-order.conf".to_owned(),
        "/etc/sysusers.d/yonder.conf".to_owned(),
        "/etc/udev/rules.d/60-yonder-cpu-dma-latency.rules".to_owned(),
        "/etc/sysctl.d/90-yonder.conf".to_owned(),
    ] {
        assert!(planned(&path), "the dry run does not plan {path}:\n{text}");
    }
    assert!(
        text.contains(&format!(
            "ExecStart={prefix_s}/bin/yonder run %i --config /etc/yonder/robot.toml"
        )),
        "{text}"
    );
    // config/robot.toml's [stack] services.
    assert!(
        text.contains(
            "Wants=yonder@acquisition.service yonder@command-filter.service \
             yonder@control.service yonder@supervisor-feed.service"
        ),
        "{text}"
    );
    assert!(
        text.contains("checked ") && text.contains("valid"),
        "{text}"
    );
    assert!(
        text.contains("would run: systemd-sysusers")
            || text.contains("would run: useradd")
            || text.contains("unchanged   user yonder"),
        "no user creation planned:\n{text}"
    );
    assert!(
        text.contains("systemctl enable --now yonder.target"),
        "{text}"
    );
    assert!(text.contains("journalctl -u yonder@control -f"), "{text}");
    assert!(
        !text
            .lines()
            .any(|l| l.starts_with("installed ") || l.starts_with("run: ")),
        "the dry run changed something:\n{text}"
    );
    assert_eq!(files_below(&prefix), Vec::<String>::new());
}

#[test]
fn install_refuses_a_missing_binary_and_an_invalid_config() {
    let tmp = TempDir::new("deploy-refuse");
    let root = tmp.0.join("root");
    let root_s = root.display().to_string();
    let missing = tmp.0.join("no-such-yonder").display().to_string();
    let out = install(&["--root", &root_s, "--binary", &missing], &tmp.0);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cargo build --release -p yonder"), "{err}");

    let bad = tmp.0.join("bad.toml");
    std::fs::write(&bad, "[stack]\nname = \"x\"\n").unwrap();
    let bad_s = bad.display().to_string();
    let out = install(
        &["--root", &root_s, "--binary", YONDER, "--config", &bad_s],
        &tmp.0,
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("invalid configuration"), "{err}");
    assert!(
        !root.exists(),
        "something was installed: {:?}",
        files_below(&root)
    );
}

#[test]
fn install_into_a_root_is_idempotent_and_keeps_an_edited_config() {
    let tmp = TempDir::new("deploy-idem");
    let root = tmp.0.join("root");
    let root_s = root.display().to_string();
    let args = ["--root", &root_s, "--binary", YONDER];
    let first = install(&args, &tmp.0);
    assert!(first.status.success());
    let expected = [
        "etc/sysctl.d/90-yonder.conf",
        "etc/systemd/system/yonder.target",
        "etc/systemd/system/yonder@.service",
        "etc/systemd/system/yonder@command-filter.service.d/10-order.conf",
        "etc/systemd/system/yonder@control.service.d/10-order.conf",
        "etc/systemd/system/yonder@gateway.service.d/10-order.conf",
        "etc/systemd/system/yonder@supervisor-feed.service.d/10-order.conf",
        "etc/sysusers.d/yonder.conf",
        "etc/udev/rules.d/60-yonder-cpu-dma-latency.rules",
        "etc/yonder/robot.toml",
        "usr/local/bin/yonder",
    ];
    assert_eq!(files_below(&root), expected);
    let unit = std::fs::read_to_string(root.join("etc/systemd/system/yonder@.service")).unwrap();
    assert!(
        unit.contains("\nExecStart=/usr/local/bin/yonder run %i --config /etc/yonder/robot.toml\n"),
        "{unit}"
    );
    assert_eq!(
        std::fs::read(root.join("etc/yonder/robot.toml")).unwrap(),
        std::fs::read(repo("config/robot.toml")).unwrap()
    );

    // A second run changes nothing.
    let second = stdout(&install(&args, &tmp.0));
    let changed: Vec<&str> = second
        .lines()
        .filter(|l| l.starts_with("installed ") || l.starts_with("run: "))
        .collect();
    assert!(changed.is_empty(), "second run changed {changed:?}");
    assert_eq!(second.matches("unchanged ").count(), expected.len());

    // An edited configuration is kept, and the target is rendered from it ...
    let cfg = root.join("etc/yonder/robot.toml");
    let edited = std::fs::read_to_string(&cfg).unwrap().replace(
        "services = [\"acquisition\", \"command-filter\", \"control\", \"supervisor-feed\"]",
        "services = [\"acquisition\", \"command-filter\", \"control\"]",
    );
    assert!(edited.contains("services = [\"acquisition\", \"command-filter\", \"control\"]"));
    std::fs::write(&cfg, &edited).unwrap();
    let third = stdout(&install(&args, &tmp.0));
    assert!(third.contains("kept "), "{third}");
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), edited);
    let target = std::fs::read_to_string(root.join("etc/systemd/system/yonder.target")).unwrap();
    assert!(
        target.contains(
            "\nWants=yonder@acquisition.service yonder@command-filter.service yonder@control.service\n"
        ),
        "{target}"
    );

    // ... until --force replaces it, saving the edited one.
    let mut forced = args.to_vec();
    forced.push("--force");
    assert!(install(&forced, &tmp.0).status.success());
    assert_eq!(
        std::fs::read(&cfg).unwrap(),
        std::fs::read(repo("config/robot.toml")).unwrap()
    );
    assert_eq!(
        std::fs::read_to_string(root.join("etc/yonder/robot.toml.bak")).unwrap(),
        edited
    );
}

/// `systemd-analyze verify` on `units`; its messages (it exits 0 on most warnings).
fn verify(units: &[PathBuf]) -> (bool, Vec<String>) {
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg("--man=no")
        .args(units)
        .output()
        .unwrap();
    let messages = String::from_utf8_lossy(&out.stderr)
        .lines()
        .chain(String::from_utf8_lossy(&out.stdout).lines())
        .map(str::to_owned)
        .filter(|l| !l.trim().is_empty())
        .collect();
    (out.status.success(), messages)
}

fn have_systemd_analyze() -> bool {
    Command::new("systemd-analyze")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn rendered_units_pass_systemd_analyze_verify_with_the_built_binary() {
    if !have_systemd_analyze() {
        println!(
            "SKIP: systemd-analyze is not installed here (apt-get install systemd; .ci/run does)"
        );
        return;
    }
    let tmp = TempDir::new("deploy-verify");
    let root = tmp.0.join("root");
    let root_s = root.display().to_string();
    let bindir = Path::new(YONDER).parent().unwrap().display().to_string();
    // ExecStart points at the binary under test, which exists, so verify checks it too.
    let out = install(
        &["--root", &root_s, "--bindir", &bindir, "--binary", YONDER],
        &tmp.0,
    );
    assert!(out.status.success());
    let dir = root.join("etc/systemd/system");
    let unit = std::fs::read_to_string(dir.join("yonder@.service")).unwrap();
    assert!(
        unit.contains(&format!("\nExecStart={YONDER} run %i --config ")),
        "{unit}"
    );
    let mut units = vec![dir.join("yonder.target")];
    units.extend(
        instances()
            .iter()
            .map(|s| dir.join(format!("yonder@{s}.service"))),
    );
    let (ok, messages) = verify(&units);
    // Every message about our units is a defect, warnings included.
    let ours: Vec<&String> = messages.iter().filter(|m| m.contains("yonder")).collect();
    for m in &messages {
        println!("systemd-analyze: {m}");
    }
    assert!(ok && ours.is_empty(), "systemd-analyze verify: {ours:#?}");
}

/// The check above can fail: a defect in the template or a drop-in is reported.
#[test]
fn systemd_analyze_verify_reports_a_broken_unit() {
    if !have_systemd_analyze() {
        println!("SKIP: systemd-analyze is not installed here");
        return;
    }
    let tmp = TempDir::new("deploy-broken");
    let unit = std::fs::read_to_string(repo("deploy/systemd/yonder@.service"))
        .unwrap()
        .replace(
            "@BINDIR@",
            Path::new(YONDER).parent().unwrap().to_str().unwrap(),
        )
        .replace("WatchdogSec=2s", "WatchdogSec=soon");
    std::fs::write(tmp.0.join("yonder@.service"), unit).unwrap();
    let dropin = tmp.0.join("yonder@control.service.d");
    std::fs::create_dir_all(&dropin).unwrap();
    std::fs::write(
        dropin.join("10-order.conf"),
        "[Unit]\nAftr=yonder@x.service\n",
    )
    .unwrap();
    let (_, messages) = verify(&[tmp.0.join("yonder@control.service")]);
    let all = messages.join("\n");
    // Both defects are reported, on lines the filter of the test above catches.
    for defect in ["soon", "Aftr"] {
        assert!(
            messages
                .iter()
                .any(|m| m.contains(defect) && m.contains("yonder")),
            "{defect} not reported:\n{all}"
        );
    }
}

// ---------------------------------------------------------------- under a fake systemd

/// A datagram socket standing in for systemd's notification socket.
struct FakeNotifySocket {
    path: PathBuf,
    socket: UnixDatagram,
}

impl FakeNotifySocket {
    fn bind(dir: &TempDir) -> Self {
        let path = dir.0.join("notify");
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        Self { path, socket }
    }

    /// The datagrams received until `done(all so far)` or `timeout`.
    fn collect(&self, timeout: Duration, done: impl Fn(&[String]) -> bool) -> Vec<String> {
        let t0 = Instant::now();
        let mut got = vec![];
        let mut buf = [0u8; 4096];
        while !done(&got) && t0.elapsed() < timeout {
            if let Ok(n) = self.socket.recv(&mut buf) {
                got.push(String::from_utf8_lossy(&buf[..n]).into_owned());
            }
        }
        got
    }
}

/// `yonder run command-filter` on an isolated bus with `env`, `WATCHDOG_PID` set to its own
/// pid when `own_pid`, as systemd sets it for the main process.
fn start_service(dir: &TempDir, bus: &BusConfig, env: &[(&str, &str)], own_pid: bool) -> Watched {
    let config = write_config(dir, bus, &["command-filter"], "");
    let script = if own_pid {
        // `exec` keeps the pid: the shell's $$ becomes the service's.
        "export WATCHDOG_PID=$$; exec \"$0\" \"$@\""
    } else {
        "exec \"$0\" \"$@\""
    };
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(script)
        .arg(YONDER)
        .args(["run", "command-filter", "--config"])
        .arg(&config)
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    Watched::new(cmd.spawn().unwrap())
}

/// Removes the test's bus domain even when an assertion fails.
struct DomainGuard(BusConfig);

impl Drop for DomainGuard {
    fn drop(&mut self) {
        let _ = self.0.remove_domain();
    }
}

#[test]
fn service_under_fake_systemd_sends_ready_keepalives_and_stopping() {
    let dir = TempDir::new("deploy-notify");
    let bus = DomainGuard(BusConfig::isolated("deploy-notify"));
    let notify = FakeNotifySocket::bind(&dir);
    let socket = notify.path.display().to_string();
    // WatchdogSec=100ms: a keep-alive every 50 ms.
    let mut svc = start_service(
        &dir,
        &bus.0,
        &[("NOTIFY_SOCKET", &socket), ("WATCHDOG_USEC", "100000")],
        true,
    );
    let first = notify.collect(Duration::from_secs(30), |m| !m.is_empty());
    assert_eq!(first.len(), 1, "no READY=1; stderr:\n{}", svc.stderr());
    assert!(
        first[0].starts_with("READY=1\nSTATUS=command-filter: running; policy "),
        "{first:?}"
    );
    assert!(
        svc.stderr()
            .contains("systemd watchdog: keep-alive every 50 ms")
    );

    let keepalives = notify.collect(Duration::from_secs(10), |m| m.len() >= 5);
    assert_eq!(keepalives, vec!["WATCHDOG=1".to_owned(); 5]);

    svc.signal(libc::SIGTERM);
    let rest = notify.collect(Duration::from_secs(10), |m| {
        m.iter().any(|s| s == "STOPPING=1")
    });
    assert_eq!(
        rest.last().map(String::as_str),
        Some("STOPPING=1"),
        "{rest:?}"
    );
    assert!(rest[..rest.len() - 1].iter().all(|m| m == "WATCHDOG=1"));
    let status = svc.wait(Duration::from_secs(10));
    assert!(status.success(), "{status}; stderr:\n{}", svc.stderr());
    // Nothing after STOPPING=1.
    assert!(
        notify
            .collect(Duration::from_millis(200), |_| false)
            .is_empty()
    );
}

#[test]
fn service_that_inherited_another_processs_watchdog_stays_silent() {
    let dir = TempDir::new("deploy-child");
    let bus = DomainGuard(BusConfig::isolated("deploy-child"));
    let notify = FakeNotifySocket::bind(&dir);
    let socket = notify.path.display().to_string();
    // WATCHDOG_PID = 1: the environment of a process systemd supervises, inherited by a child.
    let mut svc = start_service(
        &dir,
        &bus.0,
        &[
            ("NOTIFY_SOCKET", &socket),
            ("WATCHDOG_USEC", "100000"),
            ("WATCHDOG_PID", "1"),
        ],
        false,
    );
    // Its loop runs (it says so), yet it sends nothing.
    svc.wait_for_stderr(Duration::from_secs(30), |e| {
        e.contains("command-filter: stack")
    });
    let got = notify.collect(Duration::from_millis(500), |_| false);
    svc.signal(libc::SIGTERM);
    let status = svc.wait(Duration::from_secs(10));
    assert!(status.success(), "{status}; stderr:\n{}", svc.stderr());
    assert!(got.is_empty(), "{got:?}");
    assert!(
        notify
            .collect(Duration::from_millis(100), |_| false)
            .is_empty()
    );
}

// ---------------------------------------------------------------- the unit's credentials

/// The value of `key=` in the shipped template unit.
fn unit_setting(key: &str) -> String {
    let unit = std::fs::read_to_string(repo("deploy/systemd/yonder@.service")).unwrap();
    unit.lines()
        .find_map(|l| l.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("yonder@.service has no {key}="))
        .to_owned()
}

/// `CAP_SYS_NICE CAP_IPC_LOCK` → `+sys_nice,+ipc_lock` for setpriv.
fn setpriv_caps(caps: &str) -> String {
    caps.split_whitespace()
        .map(|c| format!("+{}", c.trim_start_matches("CAP_").to_lowercase()))
        .collect::<Vec<_>>()
        .join(",")
}

/// Runs `yonder run control` with a real-time `[control.rt]` through `wrapper` (a command
/// line that ends by exec'ing the rest) and returns its start-up report or its error.
fn control_rt_start(dir: &TempDir, bus: &BusConfig, wrapper: &[String]) -> (bool, String) {
    let cpu = *rt_config::read_affinity().unwrap().last().unwrap();
    let rt = format!(
        "[control.rt]\npolicy = \"fifo\"\npriority = 20\ncpu-affinity = [{cpu}]\n\
         lock-memory = true\nrequire = true\n"
    );
    let config = write_config(dir, bus, &["control"], &rt);
    let mut cmd = Command::new(&wrapper[0]);
    cmd.args(&wrapper[1..])
        .arg(YONDER)
        .args(["run", "control", "--config"])
        .arg(&config)
        .env_remove("NOTIFY_SOCKET")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut svc = Watched::new(cmd.spawn().unwrap());
    let t0 = Instant::now();
    loop {
        let err = svc.stderr();
        if err.contains("control: stack ") {
            svc.signal(libc::SIGTERM);
            let status = svc.wait(Duration::from_secs(10));
            return (status.success(), svc.stderr());
        }
        if err.contains("Error:") || t0.elapsed() > Duration::from_secs(30) {
            svc.signal(libc::SIGTERM);
            let _ = svc.wait(Duration::from_secs(10));
            return (false, svc.stderr());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The unit's credentials are enough for real time: an unprivileged user holding only the
/// template's AmbientCapabilities, within its CapabilityBoundingSet and with
/// NoNewPrivileges, gets SCHED_FIFO, its CPU and locked memory with `require = true`, even
/// with RLIMIT_RTPRIO 0 and a 64 KiB RLIMIT_MEMLOCK (the unit raises both as well). Without
/// the capabilities the same start fails, with a message naming the fix.
#[test]
fn unit_capabilities_alone_grant_the_services_real_time() {
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let have = |tool: &str| {
        Command::new(tool)
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !root || !have("setpriv") || !have("prlimit") {
        println!(
            "SKIP: needs root, setpriv and prlimit (util-linux) to drop to the unit's credentials"
        );
        return;
    }
    let dir = TempDir::new("deploy-caps");
    let bus = DomainGuard(BusConfig::isolated("deploy-caps"));
    // As root, unrestricted: is real time available on this machine at all?
    let (ok, err) = control_rt_start(&dir, &bus.0, &["env".to_owned()]);
    if !ok {
        println!("SKIP: real time is refused here even to root:\n{err}");
        return;
    }
    // Root's files go; the bus directory then belongs to the unprivileged user, as
    // RuntimeDirectory= makes it.
    bus.0.remove_domain().unwrap();
    let _ = std::fs::remove_dir_all(&bus.0.root_path);
    std::fs::create_dir_all(&bus.0.root_path).unwrap();
    std::os::unix::fs::chown(&bus.0.root_path, Some(65534), Some(65534)).unwrap();

    let ambient = setpriv_caps(&unit_setting("AmbientCapabilities"));
    let bounding = setpriv_caps(&unit_setting("CapabilityBoundingSet"));
    assert_eq!(unit_setting("NoNewPrivileges"), "yes");
    let drop_to = |caps: Option<(&str, &str)>| -> Vec<String> {
        let mut w: Vec<String> = [
            "prlimit",
            "--rtprio=0",
            "--memlock=65536",
            "setpriv",
            "--reuid=65534",
            "--regid=65534",
            "--clear-groups",
            "--no-new-privs",
        ]
        .map(str::to_owned)
        .to_vec();
        match caps {
            Some((ambient, bounding)) => {
                w.push(format!("--inh-caps={ambient}"));
                w.push(format!("--ambient-caps={ambient}"));
                w.push(format!("--bounding-set=-all,{bounding}"));
            }
            None => w.push("--bounding-set=-all".to_owned()),
        }
        w
    };
    let (ok, err) = control_rt_start(&dir, &bus.0, &drop_to(Some((&ambient, &bounding))));
    println!("as uid 65534 with {ambient}:\n{err}");
    assert!(ok, "with {ambient}:\n{err}");
    assert!(
        err.contains("policy fifo/20") && err.contains("memory locked"),
        "{err}"
    );

    let (ok, err) = control_rt_start(&dir, &bus.0, &drop_to(None));
    assert!(!ok, "real time without capabilities or limits:\n{err}");
    assert!(
        err.contains("grant CAP_IPC_LOCK") || err.contains("grant CAP_SYS_NICE"),
        "{err}"
    );
}
