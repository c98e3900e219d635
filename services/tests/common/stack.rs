//! The whole robot-PC stack as real processes on an isolated bus, for the integration tests:
//! [`Stack`] (`yonder launch` with a generated config, `yonder stats`, `yonder inject`),
//! [`TruthRecorder`] on `sim/truth`, the zero-delay prediction of the scripted path from the
//! deterministic simulation, and the geometry to compare them.

use super::*;
use ipc_types::*;
use services::bus::{Bus, BusConfig, files_under, shm_entries};
use services::keygen::LocalKeys;
use services::link::PublicKey;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use teleop::Pose;
use teleop::delay::LinkSpec;
use teleop::sim::{self, Architecture};

/// The services `[stack]` launches when the config lists none.
pub const DEFAULT_SERVICES: [&str; 4] =
    ["plant-sim", "command-filter", "control", "supervisor-feed"];

/// The simulated stack with the gateway.
pub const GATEWAY_SERVICES: [&str; 5] = [
    "plant-sim",
    "command-filter",
    "control",
    "supervisor-feed",
    "gateway",
];

/// One running stack: its directory (removed on drop), bus, config and launcher.
pub struct Stack {
    pub dir: TempDir,
    pub bus: BusConfig,
    pub config: PathBuf,
    pub services: Vec<String>,
    /// A command the stack's processes run under (e.g. `unshare -T --monotonic=… --fork`),
    /// `yonder stats` too; empty: none.
    wrap: Vec<String>,
    launcher: Option<Watched>,
}

/// `yonder` under `wrap` (see [`Stack::start_wrapped`]).
fn yonder_command(wrap: &[String]) -> Command {
    match wrap.split_first() {
        Some((first, rest)) => {
            let mut c = Command::new(first);
            c.args(rest).arg(YONDER);
            c
        }
        None => Command::new(YONDER),
    }
}

impl Stack {
    /// The default four services; `extra` is appended to the `[plant-sim]` section (and may
    /// open further sections).
    pub fn start(tag: &str, extra: &str) -> Stack {
        Self::start_services(tag, &DEFAULT_SERVICES, extra)
    }

    /// `services`, in this start order; waits until every one reports `running`.
    pub fn start_services(tag: &str, services: &[&str], extra: &str) -> Stack {
        Self::start_with(tag, Some(services), extra, |_| String::new())
    }

    /// [`Stack::start_with`] with every process of the stack (and `yonder stats`) run under
    /// `wrap`, e.g. `["unshare", "-T", "--monotonic=N", "--fork"]` for a time namespace.
    pub fn start_wrapped(
        tag: &str,
        services: Option<&[&str]>,
        extra: &str,
        prepare: impl FnOnce(&std::path::Path) -> String,
        wrap: &[String],
    ) -> Stack {
        Self::start_inner(tag, services, extra, prepare, wrap)
    }

    /// `services` (default: the four of the simulated stack) with `extra` appended to the
    /// config; `prepare` runs in the stack's directory before the launch (e.g. to write key
    /// files) and its text replaces `@PREPARED@` in `extra`. A restarted plant-sim resumes where the robot stood. As on a robot PC, control runs SCHED_FIFO 80 with locked memory and the plant
    /// FIFO 70, so that a busy build machine cannot make the 50 ms loop overrun; where real
    /// time is not permitted they warn and run as normal processes.
    pub fn start_with(
        tag: &str,
        services: Option<&[&str]>,
        extra: &str,
        prepare: impl FnOnce(&std::path::Path) -> String,
    ) -> Stack {
        Self::start_inner(tag, services, extra, prepare, &[])
    }

    fn start_inner(
        tag: &str,
        services: Option<&[&str]>,
        extra: &str,
        prepare: impl FnOnce(&std::path::Path) -> String,
        wrap: &[String],
    ) -> Stack {
        let services = services.unwrap_or(&DEFAULT_SERVICES);
        let dir = TempDir::new(tag);
        let extra = extra.replace("@PREPARED@", &prepare(&dir.0));
        let extra = extra.as_str();
        let bus = BusConfig {
            root_path: dir.0.join("iox"),
            prefix: format!("yt{}{tag}", std::process::id()),
        };
        let list: Vec<String> = services.iter().map(|s| format!("{s:?}")).collect();
        let text = format!(
            "[stack]\nname = \"{tag}\"\nroot-path = \"{}\"\nprefix = \"{}\"\narchitecture = \"final\"\nlog-dir = \"{}\"\n\
             services = [{}]\n\
             [plant-sim]\nmap = \"{}\"\nstart = {{ x-cm = 30.0, y-cm = 40.0, theta-deg = 0.0 }}\nresume-file = \"plant.pose\"\n{extra}\n\
             [plant-sim.rt]\npolicy = \"fifo\"\npriority = 70\n\
             [control.rt]\npolicy = \"fifo\"\npriority = 80\nlock-memory = true\n",
            bus.root_path.display(),
            bus.prefix,
            dir.0.join("logs").display(),
            list.join(", "),
            repo("maps/thesis-sim.toml").display()
        );
        let config = dir.0.join("stack.toml");
        std::fs::write(&config, text).unwrap();
        let child = yonder_command(wrap)
            .args(["launch", "--config", config.to_str().unwrap()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stack = Stack {
            dir,
            bus,
            config,
            services: services.iter().map(|s| s.to_string()).collect(),
            wrap: wrap.to_vec(),
            launcher: Some(Watched::new(child)),
        };
        // Every service is on the bus (`yonder stats` refuses a bus nobody is on), then
        // reports health once it is in its loop. The bound is a watchdog, not a margin.
        let t0 = Instant::now();
        let watchdog = Duration::from_secs(120);
        while !services.iter().all(|n| {
            stack
                .bus
                .live_nodes()
                .unwrap_or_default()
                .iter()
                .any(|(m, _)| m == n)
        }) {
            assert!(
                t0.elapsed() < watchdog,
                "stack did not start:\n{}",
                stack.output()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        loop {
            let s = stack.stats();
            let running = s["services"]
                .as_array()
                .map_or(0, |v| v.iter().filter(|x| x["state"] == "running").count());
            if running == services.len() {
                break;
            }
            assert!(
                t0.elapsed() < watchdog,
                "stack did not start: {s}\n{}",
                stack.output()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        stack
    }

    /// The simulated stack with the gateway, on a free 127.0.0.1 port, with fresh key pairs
    /// for the robot (`robot.key`) and for one operator (`operator.key`, allowed as `op`);
    /// `extra` follows the `[gateway]` section and may open further sections. Returns the
    /// stack, the keys and the gateway's address.
    pub fn start_with_gateway(tag: &str, extra: &str) -> (Stack, LocalKeys, SocketAddr) {
        Self::start_with_gateway_allowing(tag, extra, &[])
    }

    /// [`Stack::start_with_gateway`] allowing `others` too (name, public key).
    pub fn start_with_gateway_allowing(
        tag: &str,
        extra: &str,
        others: &[(&str, PublicKey)],
    ) -> (Stack, LocalKeys, SocketAddr) {
        Self::start_with_gateway_wrapped(tag, extra, others, &[])
    }

    /// [`Stack::start_with_gateway_allowing`] under `wrap` (see [`Stack::start_wrapped`]).
    pub fn start_with_gateway_wrapped(
        tag: &str,
        extra: &str,
        others: &[(&str, PublicKey)],
        wrap: &[String],
    ) -> (Stack, LocalKeys, SocketAddr) {
        Self::start_with_gateway_services(tag, &GATEWAY_SERVICES, extra, others, wrap)
    }

    /// [`Stack::start_with_gateway_wrapped`] running `services`.
    pub fn start_with_gateway_services(
        tag: &str,
        services: &[&str],
        extra: &str,
        others: &[(&str, PublicKey)],
        wrap: &[String],
    ) -> (Stack, LocalKeys, SocketAddr) {
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let gateway: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
        let mut keys = None;
        let stack = Self::start_inner(
            tag,
            Some(services),
            &format!(
                "[gateway]\nlisten = \"{gateway}\"\nkey-file = \"robot.key\"\n@PREPARED@\n{extra}"
            ),
            |dir| {
                // The keys are made in the stack's directory; the allow list names them.
                let k = LocalKeys::create(dir).unwrap();
                let mut allowed = vec![format!(
                    "{{ name = \"op\", public-key = \"{}\" }}",
                    k.operator_public
                )];
                for (name, key) in others {
                    allowed.push(format!("{{ name = \"{name}\", public-key = \"{key}\" }}"));
                }
                keys = Some(k);
                format!("operators = [{}]", allowed.join(", "))
            },
            wrap,
        );
        (stack, keys.unwrap(), gateway)
    }

    /// The `[gateway] operators` line of the stack's config, as written.
    pub fn operators_line(&self) -> String {
        std::fs::read_to_string(&self.config)
            .unwrap()
            .lines()
            .find(|l| l.starts_with("operators = "))
            .unwrap()
            .to_owned()
    }

    /// Rewrites the stack's config with `line` for `[gateway] operators` (the gateway re-reads
    /// its allow list when the file changes).
    pub fn set_operators_line(&self, line: &str) {
        let text = std::fs::read_to_string(&self.config).unwrap();
        let old = self.operators_line();
        let tmp = self.config.with_extension("tmp");
        std::fs::write(&tmp, text.replace(&old, line)).unwrap();
        std::fs::rename(&tmp, &self.config).unwrap();
    }

    /// Writes the operator config `name` into the stack's directory: `scenario` in the final
    /// architecture for `seconds` through `gateway` with the stack's `operator.key` and the
    /// robot's public key; `extra` lines go into `[operator]`.
    pub fn operator_config(
        &self,
        name: &str,
        gateway: SocketAddr,
        scenario: &std::path::Path,
        seconds: f64,
        extra: &str,
    ) -> PathBuf {
        let path = self.dir().join(name);
        std::fs::write(
            &path,
            format!(
                "[operator]\ngateway = \"{gateway}\"\nbind = \"127.0.0.1:0\"\nkey-file = \"operator.key\"\n\
                 robot-public-key = \"{}\"\nscenario = \"{}\"\n\
                 architecture = \"final\"\nduration-s = {seconds}\ndrain-s = 2.0\nstatus = false\n{extra}",
                self.robot_public_key(),
                scenario.display()
            ),
        )
        .unwrap();
        path
    }

    /// The stack's working directory.
    pub fn dir(&self) -> &std::path::Path {
        &self.dir.0
    }

    /// The robot's public key (`robot.key.pub` in the stack's directory).
    pub fn robot_public_key(&self) -> PublicKey {
        services::link::keys::load_public_key(&self.dir().join("robot.key.pub")).unwrap()
    }

    /// Everything the launcher printed so far (its services' lines are prefixed `[name]`).
    pub fn output(&self) -> String {
        self.launcher
            .as_ref()
            .map_or(String::new(), |l| format!("{}{}", l.stdout(), l.stderr()))
    }

    pub fn stats(&self) -> serde_json::Value {
        let child = yonder_command(&self.wrap)
            .args([
                "stats",
                "--config",
                self.config.to_str().unwrap(),
                "--once",
                "--json",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut w = Watched::new(child);
        let status = w.wait(Duration::from_secs(20));
        let (out, err) = (w.stdout(), w.stderr());
        assert!(status.success(), "stats failed: {err}");
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("stats printed no JSON ({e}): {out}"))
    }

    /// `yonder inject` of the thesis-sim script for `seconds`.
    pub fn inject(&self, seconds: f64) -> Watched {
        self.inject_scenario(&repo("scenarios/thesis-sim.toml"), seconds)
    }

    /// `yonder inject` of `scenario` for `seconds`.
    pub fn inject_scenario(&self, scenario: &std::path::Path, seconds: f64) -> Watched {
        let child = Command::new(YONDER)
            .args([
                "inject",
                scenario.to_str().unwrap(),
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

    /// Ctrl-C to the launcher; checks it exits 0 and that no iceoryx2 file remains. Returns
    /// everything it printed.
    /// Ctrl-C to `yonder launch` itself (under a wrapper such as `unshare --fork`, to the
    /// wrapper's child: the wrapper ignores it).
    fn interrupt_launcher(&self) {
        let Some(l) = self.launcher.as_ref() else {
            return;
        };
        if self.wrap.is_empty() {
            l.signal(libc::SIGINT);
            return;
        }
        let children = std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", l.id()))
            .unwrap_or_default();
        for pid in children
            .split_whitespace()
            .filter_map(|p| p.parse::<libc::pid_t>().ok())
        {
            // SAFETY: kill on the child of our own child process (the launcher).
            unsafe { libc::kill(pid, libc::SIGINT) };
        }
    }

    pub fn stop(mut self) -> String {
        self.interrupt_launcher();
        let mut l = self.launcher.take().unwrap();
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
        self.interrupt_launcher();
        if let Some(l) = self.launcher.as_mut() {
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                l.wait(Duration::from_secs(20))
            }));
        }
    }
}

/// Records every message of one topic, with its receive time, in a thread of its own
/// (iceoryx2 ports stay on the thread that made them).
pub struct Recorder<T: HasHeader + Copy + Send + 'static> {
    stop: Arc<AtomicBool>,
    samples: Arc<Mutex<Vec<(Instant, T)>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl<T: HasHeader + Copy + Send + 'static> Recorder<T> {
    /// Subscribes before returning, so nothing published afterwards is missed.
    pub fn start(bus: &BusConfig, topic: TopicSpec<T>) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let samples = Arc::new(Mutex::new(Vec::with_capacity(4096)));
        let (s, v, cfg) = (stop.clone(), samples.clone(), bus.clone());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let name = format!(
                "rec-{}-{}",
                std::process::id(),
                services::clock::monotonic_ns()
            );
            let bus = Bus::open(&name, &cfg).unwrap();
            let mut sub = bus.subscriber_on(topic).unwrap();
            ready_tx.send(()).unwrap();
            while !s.load(Ordering::Relaxed) {
                sub.drain(services::clock::monotonic_ns(), |m| {
                    v.lock().unwrap().push((Instant::now(), *m));
                });
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        ready_rx.recv().unwrap();
        Self {
            stop,
            samples,
            thread: Some(thread),
        }
    }

    pub fn samples(&self) -> Vec<(Instant, T)> {
        self.samples.lock().unwrap().clone()
    }

    pub fn finish(mut self) -> Vec<(Instant, T)> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
        self.samples()
    }
}

impl<T: HasHeader + Copy + Send + 'static> Drop for Recorder<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The simulated plant's true posture on `sim/truth`.
pub struct TruthRecorder(Recorder<VisionPoseV1>);

impl TruthRecorder {
    pub fn start(bus: &BusConfig) -> Self {
        Self(Recorder::start(bus, SIM_TRUTH_TOPIC))
    }

    fn poses(v: Vec<(Instant, VisionPoseV1)>) -> Vec<(Instant, Pose)> {
        v.into_iter()
            .map(|(t, p)| (t, Pose::new(p.x_cm, p.y_cm, p.theta_rad)))
            .collect()
    }

    pub fn samples(&self) -> Vec<(Instant, Pose)> {
        Self::poses(self.0.samples())
    }

    pub fn finish(self) -> Vec<(Instant, Pose)> {
        Self::poses(self.0.finish())
    }
}

/// The last recorded pose at or before `t`.
pub fn pose_at(samples: &[(Instant, Pose)], t: Instant) -> Pose {
    samples
        .iter()
        .rev()
        .find(|(s, _)| *s <= t)
        .map(|(_, p)| *p)
        .unwrap_or_else(|| panic!("no sample before {t:?}"))
}

/// Distance from `p` to the polyline through `path`.
pub fn distance_to_polyline(path: &[Pose], x: f64, y: f64) -> f64 {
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

/// (how far the real path strays from the prediction at most, how far the prediction is from
/// being covered by the real path at most), cm.
pub fn path_deviation(predicted: &[Pose], real: &[Pose]) -> (f64, f64) {
    let off = real
        .iter()
        .map(|p| distance_to_polyline(predicted, p.x, p.y))
        .fold(0.0, f64::max);
    let covered = predicted
        .iter()
        .map(|p| distance_to_polyline(real, p.x, p.y))
        .fold(0.0, f64::max);
    (off, covered)
}

/// The `name` topic row of `service` in a stats report.
pub fn topic<'a>(stats: &'a serde_json::Value, name: &str, service: &str) -> &'a serde_json::Value {
    stats["topics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == name && t["service"] == service)
        .unwrap_or_else(|| panic!("no {name} at {service} in {stats}"))
}

/// The `name` service row of a stats report.
pub fn service<'a>(stats: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    stats["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no service {name} in {stats}"))
}

pub fn rss_kb(stats: &serde_json::Value) -> Vec<(String, u64)> {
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

/// Prints publish → receive latency and origin → receive data age (p50 / p99, ms) of each
/// `(topic, reader)` in a stats report.
pub fn print_latency(label: &str, stats: &serde_json::Value, rows: &[(&str, &str)]) {
    let ms = |v: &serde_json::Value| v.as_u64().unwrap_or(0) as f64 / 1e6;
    println!("{label}: per-topic latency and data age at the reader (ms), p50 / p99:");
    for (name, svc) in rows {
        let t = topic(stats, name, svc);
        println!(
            "  {name:16} at {svc:15}: latency {:7.3} / {:7.3}, age {:7.3} / {:7.3}",
            ms(&t["latency_ns_p50"]),
            ms(&t["latency_ns_p99"]),
            ms(&t["age_ns_p50"]),
            ms(&t["age_ns_p99"])
        );
    }
}

/// The deterministic simulation of the same script with zero delay: the path the real stack
/// should drive.
pub fn predicted_path(seconds: f64) -> Vec<Pose> {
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

/// An operator's end of the link over a UDP socket of its own, for the tests that talk to a
/// gateway directly: as the operator would (with its key), or as an attacker would see it.
pub struct LinkClient {
    pub socket: UdpSocket,
    pub link: services::link::OperatorLink,
    pub gateway: SocketAddr,
    /// When the client was made (the times passed to the link count from here).
    t0: Instant,
}

impl LinkClient {
    /// A client with the private key in `key_file`, for the robot `robot` at `gateway`, bound
    /// to 127.0.0.1 on a free port.
    pub fn new(key_file: &std::path::Path, robot: PublicKey, gateway: SocketAddr) -> LinkClient {
        let secret = services::link::keys::load_secret_key(key_file).unwrap();
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        LinkClient {
            socket,
            link: services::link::OperatorLink::new(
                secret,
                robot,
                None,
                services::link::LinkParams::default(),
                1_000_000_000,
            )
            .unwrap(),
            gateway,
            t0: Instant::now(),
        }
    }

    /// The link's clock (ns since the client was made).
    pub fn now_ns(&self) -> i64 {
        self.t0.elapsed().as_nanos() as i64
    }

    /// Hand-shakes until a session is up (watchdog 10 s), then confirms it with a ping.
    /// Returns every datagram it sent, in order (a capture of the session's start).
    pub fn connect(&mut self) -> Vec<Vec<u8>> {
        let mut sent = Vec::new();
        let t0 = Instant::now();
        loop {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "no session: {:?}",
                self.link
            );
            let mut init = [0u8; services::link::wire::INIT_LEN];
            let now = self.now_ns();
            if self
                .link
                .poll(now, services::operator::unix_ns_now(), &mut init)
                .unwrap()
            {
                self.socket.send_to(&init, self.gateway).unwrap();
                sent.push(init.to_vec());
            }
            let mut buf = [0u8; 2048];
            if let Ok((n, _)) = self.socket.recv_from(&mut buf)
                && let services::link::OperatorEvent::Established { .. } =
                    self.link.receive(&buf[..n], self.now_ns())
            {
                let ping = self.seal(&services::link::Message::Ping(services::link::wire::Ping {
                    t1_ns: 1,
                }));
                self.send(&ping);
                sent.push(ping);
                return sent;
            }
        }
    }

    /// `msg` sealed in the current session.
    pub fn seal(&mut self, msg: &services::link::Message) -> Vec<u8> {
        let mut buf = [0u8; 512];
        let n = self.link.seal(msg, self.now_ns(), &mut buf).unwrap();
        buf[..n].to_vec()
    }

    pub fn send(&self, bytes: &[u8]) {
        self.socket.send_to(bytes, self.gateway).unwrap();
    }

    /// Waits (watchdog 10 s) for the robot's re-synchronising feedback: its epoch for this
    /// session. Returns that epoch.
    pub fn await_resync(&mut self) -> u64 {
        let t0 = Instant::now();
        let mut buf = [0u8; 2048];
        loop {
            assert!(t0.elapsed() < Duration::from_secs(10), "no resync feedback");
            if let Ok((n, _)) = self.socket.recv_from(&mut buf)
                && let services::link::OperatorEvent::Message(d) =
                    self.link.receive(&buf[..n], self.now_ns())
                && let services::link::Message::Feedback(f) = d.msg
                && f.flags & services::link::wire::FLAG_RESYNC != 0
            {
                return f.epoch;
            }
        }
    }

    /// Every datagram waiting (for up to `wait`), through the link.
    pub fn drain(&mut self, wait: Duration) -> Vec<services::link::OperatorEvent> {
        let mut out = Vec::new();
        let t0 = Instant::now();
        let mut buf = [0u8; 2048];
        while t0.elapsed() < wait {
            if let Ok((n, _)) = self.socket.recv_from(&mut buf) {
                out.push(self.link.receive(&buf[..n], self.now_ns()));
            }
        }
        out
    }
}

/// Control ticks (`robot/wheel_cmd`, by their tick stamp) from the stop's arrival until the
/// one that carried it out (a re-synchronisation for an operator stop, standing still),
/// counting that one; and whether the robot then stood still until `until` (stamp, ns).
pub fn ticks_to_stop(
    wheels: &[(Instant, WheelCmdV2)],
    arrival_ns: u64,
    until_ns: u64,
) -> (usize, bool) {
    let after: Vec<&WheelCmdV2> = wheels
        .iter()
        .map(|(_, w)| w)
        .filter(|w| w.header.origin_ns >= arrival_ns && w.tick != u64::MAX)
        .collect();
    let at = after
        .iter()
        .position(|w| w.flags & WheelCmdV2::RESYNC != 0 && w.resync_reason == 1)
        .unwrap_or_else(|| panic!("no stop executed after {arrival_ns}: {after:?}"));
    assert_eq!((after[at].v_cm_s, after[at].omega_rad_s), (0.0, 0.0));
    let still = after[at..]
        .iter()
        .filter(|w| w.header.origin_ns < until_ns)
        .all(|w| {
            w.v_cm_s == 0.0 && w.omega_rad_s == 0.0 && w.flags & WheelCmdV2::STOP_LATCHED != 0
        });
    (at + 1, still)
}

/// The pid of `name` once the stack reports it running (a restart may be under way).
pub fn pid_of(stack: &Stack, name: &str) -> i32 {
    let t0 = Instant::now();
    loop {
        let s = stack.stats();
        let row = service(&s, name);
        if row["state"] == "running" {
            return i32::try_from(row["pid"].as_u64().unwrap()).unwrap();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{name} never ran again: {row}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

pub fn sigkill(pid: i32) {
    // SAFETY: kill on a pid the stack reported, a child of our launcher.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {pid}");
}

/// Kills `name` and waits until the launcher has it running again under a new pid.
pub fn kill_and_await_restart(stack: &Stack, name: &str, timeout: Duration) -> Instant {
    let old = pid_of(stack, name);
    sigkill(old);
    let killed = Instant::now();
    loop {
        let s = stack.stats();
        // A service that has not reported since its restart is missing from the report.
        let row = s["services"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["name"] == name)
            .cloned()
            .unwrap_or_default();
        if row["state"] == "running" && row["pid"].as_u64() != Some(old as u64) {
            return killed;
        }
        assert!(
            killed.elapsed() < timeout,
            "{name} not restarted in {timeout:?}: {row}\n{}",
            stack.output()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}
