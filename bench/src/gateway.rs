//! `yonder-bench gateway`: what the gateway's authentication costs, and how many datagrams it
//! takes without loss.
//!
//! * Round trip over loopback UDP to (a) a raw UDP echo and (b) an echo that is the gateway's
//!   own core (`services::run::gateway::GatewayCore::on_datagram`: rate limit, decode,
//!   XChaCha20-Poly1305 open, session and replay checks; a `Ping` answered with a sealed
//!   `Pong`), each a separate process pinned to its own CPU, interleaved in rounds, busy-poll
//!   and blocking. The ping side seals every datagram before the clock starts and verifies
//!   the echo after it stops, so (b) − (a) is the gateway's work for one datagram in and one
//!   reply out.
//! * The core alone in this process, per datagram (a command; a ping answered with a pong):
//!   the ceiling of its rate on one CPU.
//! * The highest sustained rate with no loss: authenticated commands at increasing rates from
//!   one sender to a real `yonder` gateway process (a stack running only the gateway), counted
//!   by the gateway's own counters on `health/gateway`. Its per-peer rate limit (100/s by
//!   default) would cap one sender, so the stack raises every limit; the configured default is
//!   reported beside the result.

use crate::ipc::{EchoChild, Mode, Patience, PolicyArg, announce_ready};
use crate::report::{Case, PlotSpec, Report, Series, Table, num};
use crate::stack::{BenchStack, StackSpec, applied_rt, free_udp_port, yonder_binary};
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use ipc_types::{HEALTH_QOS, HealthV1, health_topic};
use rt_config::GatewaySection;
use rt_config::RtSettings;
use rt_config::link::{RateLimitParams, ReceiverParams};
use services::bus::Bus;
use services::clock::{monotonic_ns, sleep_until_ns};
use services::health::new_histogram;
use services::link::keys::{Keys, generate_key, load_key_file, write_key_file};
use services::link::wire::{self, Direction, Message};
use services::link::{LinkReceiver, LinkSender, new_session_id, unix_ms_now};
use services::run::gateway::{GatewayCore, Inbound};
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The datagram that ends an echo peer (shorter than any authentic datagram, so the gateway
/// core could never accept it).
const STOP: &[u8; 8] = b"YB-STOP!";
/// How long an echo peer waits for a datagram before it gives up.
const ECHO_IDLE_TIMEOUT: Duration = Duration::from_secs(10);
/// The rate limits of every measurement here: high enough never to refuse a datagram.
const UNLIMITED: f64 = 1e9;

/// The echo a latency case talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EchoKind {
    /// Sends every datagram back unchanged.
    Udp,
    /// The gateway's core: authenticates the ping, answers with a sealed pong.
    Gateway,
}

impl EchoKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Udp => "udp-echo",
            Self::Gateway => "gateway-echo",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Udp => "raw UDP echo",
            Self::Gateway => "gateway core (authenticated)",
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct GatewayArgs {
    /// Measured round trips per latency case, and datagrams per in-process core case
    /// (default 100000, or 10000 with --quick).
    #[arg(long)]
    pub iterations: Option<u64>,
    #[arg(long)]
    pub quick: bool,
    /// Unrecorded round trips at the start of each round (default iterations / 10 / rounds,
    /// at least 100).
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Each latency case runs in this many rounds (a fresh echo each), alternating the two
    /// echoes.
    #[arg(long, default_value_t = 4)]
    pub rounds: u64,
    /// Receive modes of both sides.
    #[arg(long, value_delimiter = ',', default_values = ["poll", "wait"])]
    pub modes: Vec<Mode>,
    /// Offered rates of the sweep, datagrams/s, in order.
    #[arg(long, value_delimiter = ',', default_values_t = [1000, 5000, 20000, 50000, 100000])]
    pub rates: Vec<u64>,
    /// Seconds per rate (default 1, or 0.5 with --quick).
    #[arg(long)]
    pub step_s: Option<f64>,
    /// CPU of the ping side (and the sweep's sender), CPU of the echo (and the gateway).
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [0, 1])]
    pub cpus: Vec<usize>,
    /// Scheduling policy of the ping side and the echo.
    #[arg(long, value_enum, default_value = "fifo")]
    pub policy: PolicyArg,
    #[arg(long, default_value_t = 80)]
    pub priority: u8,
    /// A round trip that takes longer than this fails its case, ms.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    /// The yonder binary for the rate sweep (default: the one beside yonder-bench).
    #[arg(long)]
    pub yonder: Option<PathBuf>,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl GatewayArgs {
    pub fn iterations(&self) -> u64 {
        self.iterations
            .unwrap_or(if self.quick { 10_000 } else { 100_000 })
    }

    pub fn rounds(&self) -> u64 {
        self.rounds.clamp(1, self.iterations().max(1))
    }

    pub fn warmup(&self) -> u64 {
        self.warmup
            .unwrap_or((self.iterations() / 10 / self.rounds()).max(100))
    }

    pub fn step_s(&self) -> f64 {
        self.step_s.unwrap_or(if self.quick { 0.5 } else { 1.0 })
    }

    fn rt(&self, cpu: usize) -> RtSettings {
        RtSettings {
            policy: self.policy.into(),
            priority: self.priority,
            cpu_affinity: vec![cpu],
            lock_memory: true,
            cpu_dma_latency_us: None,
            require: false,
        }
    }
}

/// The gateway's configuration with every rate limit out of the way.
pub fn unlimited_section() -> GatewaySection {
    GatewaySection {
        link: ReceiverParams {
            rate_limit: RateLimitParams {
                rate_per_s: UNLIMITED,
                burst: UNLIMITED,
                global_rate_per_s: UNLIMITED,
                global_burst: UNLIMITED,
                ..RateLimitParams::default()
            },
            ..ReceiverParams::default()
        },
        ..GatewaySection::default()
    }
}

/// Arguments of the hidden `gateway-echo` subcommand.
#[derive(Debug, clap::Args)]
pub struct EchoArgs {
    #[arg(long, value_enum)]
    pub kind: EchoKind,
    #[arg(long, value_enum)]
    pub mode: Mode,
    /// The link key file (the gateway echo's key).
    #[arg(long)]
    pub key: PathBuf,
    #[arg(long)]
    pub cpu: Option<usize>,
    #[arg(long, value_enum, default_value = "other")]
    pub policy: PolicyArg,
    #[arg(long, default_value_t = 50)]
    pub priority: u8,
}

/// Receives one datagram: spinning (poll) or blocking (wait), `timeout` at most.
fn recv(
    s: &UdpSocket,
    mode: Mode,
    buf: &mut [u8],
    timeout: Duration,
) -> anyhow::Result<(usize, SocketAddr)> {
    let mut patience = Patience::new(timeout);
    loop {
        match s.recv_from(buf) {
            Ok(x) => return Ok(x),
            Err(e) if e.kind() == ErrorKind::WouldBlock && mode == Mode::Poll => {
                if patience.expired() {
                    bail!("nothing received within {timeout:?}");
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                bail!("nothing received within {timeout:?}")
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e).context("receiving"),
        }
    }
}

fn set_mode(s: &UdpSocket, mode: Mode, timeout: Duration) -> std::io::Result<()> {
    s.set_nonblocking(mode == Mode::Poll)?;
    s.set_read_timeout(Some(timeout))
}

/// The `gateway-echo` process.
pub fn run_echo(a: &EchoArgs) -> anyhow::Result<()> {
    let settings = RtSettings {
        policy: a.policy.into(),
        priority: a.priority,
        cpu_affinity: a.cpu.into_iter().collect(),
        lock_memory: true,
        cpu_dma_latency_us: None,
        require: false,
    };
    let rt = rt_config::apply(&settings).context("gateway echo: real-time settings")?;
    let keys = load_key_file(&a.key)?;
    let session = new_session_id().map_err(|e| anyhow::anyhow!("drawing a session id: {e}"))?;
    let mut core = GatewayCore::new(keys, &unlimited_section(), 0, session);
    let s = UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
    set_mode(&s, a.mode, ECHO_IDLE_TIMEOUT)?;
    announce_ready(&s.local_addr()?.to_string(), &rt.to_string());
    let mut buf = [0u8; 2048];
    let mut out = [0u8; 2048];
    let mut not_answered = 0u64;
    loop {
        let (n, from) = recv(&s, a.mode, &mut buf, ECHO_IDLE_TIMEOUT)?;
        let bytes = &buf[..n];
        if bytes == STOP {
            break;
        }
        match a.kind {
            EchoKind::Udp => {
                s.send_to(bytes, from).context("sending the echo")?;
            }
            EchoKind::Gateway => {
                match core.on_datagram(bytes, from, monotonic_ns(), unix_ms_now(), &mut out) {
                    Inbound::Reply(len) => {
                        s.send_to(&out[..len], from).context("sending the pong")?;
                    }
                    _ => not_answered += 1,
                }
            }
        }
    }
    if not_answered > 0 {
        bail!(
            "gateway echo: {not_answered} datagrams were not answered ({})",
            core.receiver().counters()
        );
    }
    Ok(())
}

/// `count` datagrams sealed by one sender in a new session, each `len` bytes, back to back.
fn seal_all(
    keys: &Keys,
    count: u64,
    msg: impl Fn(u64) -> Message,
) -> anyhow::Result<(Vec<u8>, usize)> {
    let session = new_session_id().map_err(|e| anyhow::anyhow!("drawing a session id: {e}"))?;
    let mut tx = LinkSender::new(keys.clone(), Direction::LocalToRemote, session);
    let mut one = [0u8; wire::MAX_DATAGRAM_LEN];
    let len = tx
        .seal(&msg(0), monotonic_ns(), &mut one)
        .map_err(|e| anyhow::anyhow!("sealing: {e}"))?;
    let mut all = Vec::with_capacity(len * usize::try_from(count)?);
    all.extend_from_slice(&one[..len]);
    for k in 1..count {
        let n = tx
            .seal(&msg(k), monotonic_ns(), &mut one)
            .map_err(|e| anyhow::anyhow!("sealing: {e}"))?;
        if n != len {
            bail!("sealed datagrams differ in length ({n} vs {len})");
        }
        all.extend_from_slice(&one[..n]);
    }
    Ok((all, len))
}

fn ping(k: u64) -> Message {
    Message::Ping(wire::Ping {
        t1_ns: i64::try_from(k).unwrap_or(i64::MAX),
    })
}

fn command(k: u64) -> Message {
    Message::Command(wire::Command {
        index: (k % u64::from(u32::MAX)) as u32,
        epoch: 0,
        v_cm_s: 10.0,
        omega_rad_s: 0.1,
        issue_ns: 1,
    })
}

/// One round of one latency case: round-trip times, ns, and the two sides' settings.
fn ping_round(
    args: &GatewayArgs,
    kind: EchoKind,
    mode: Mode,
    key_file: &Path,
    keys: &Keys,
    warmup: u64,
    n: u64,
) -> anyhow::Result<(Histogram<u64>, [String; 2])> {
    let ping_rt = rt_config::apply(&args.rt(args.cpus[0])).context("ping side: real-time")?;
    let echo_rt = args.rt(args.cpus[1]);
    let mut echo_args: Vec<String> = vec![
        "gateway-echo".into(),
        "--kind".into(),
        format!("{kind:?}").to_ascii_lowercase(),
        "--mode".into(),
        mode.name().into(),
        "--key".into(),
        key_file.display().to_string(),
        "--policy".into(),
        echo_rt.policy.to_string(),
        "--priority".into(),
        echo_rt.priority.to_string(),
    ];
    if let Some(cpu) = echo_rt.cpu_affinity.first() {
        echo_args.extend(["--cpu".into(), cpu.to_string()]);
    }
    let child = EchoChild::spawn_args(&echo_args)?;
    let timeout = Duration::from_millis(args.timeout_ms);
    let s = UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
    let peer: SocketAddr = child
        .info
        .parse()
        .with_context(|| format!("the echo's address {:?}", child.info))?;
    s.connect(peer)?;
    set_mode(&s, mode, timeout)?;
    let (datagrams, len) = seal_all(keys, warmup + n, ping)?;
    let mut pongs = LinkReceiver::new(
        keys.clone(),
        Direction::RemoteToLocal,
        unlimited_section().link,
        0,
    );
    let mut h = new_histogram();
    let mut buf = [0u8; 2048];
    for (k, d) in datagrams.chunks_exact(len).enumerate() {
        let t0 = monotonic_ns();
        s.send(d).context("sending")?;
        let (m, _) =
            recv(&s, mode, &mut buf, timeout).with_context(|| format!("round trip {k}"))?;
        let t1 = monotonic_ns();
        if k as u64 >= warmup {
            h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        }
        // Verified after the clock stopped: the ping side's own work is not measured.
        let reply = &buf[..m];
        match kind {
            EchoKind::Udp if reply != d => bail!("round trip {k}: the echo changed the datagram"),
            EchoKind::Udp => {}
            EchoKind::Gateway => match pongs.receive(reply, peer, t1, unix_ms_now()) {
                Ok(rx) => match rx.msg {
                    Message::Pong(p) if p.t1_ns == k as i64 => {}
                    other => bail!("round trip {k}: expected the pong of ping {k}, got {other:?}"),
                },
                Err(reason) => bail!("round trip {k}: the pong was dropped: {reason}"),
            },
        }
    }
    s.send(STOP).context("sending the stop")?;
    let echo_report = child.rt.clone();
    child.finish()?;
    Ok((h, [ping_rt.to_string(), echo_report]))
}

/// The core alone, per datagram: `count` datagrams of `msg`, each timed around
/// `on_datagram`, ns.
fn core_case(keys: &Keys, count: u64, msg: fn(u64) -> Message) -> anyhow::Result<Histogram<u64>> {
    let session = new_session_id().map_err(|e| anyhow::anyhow!("drawing a session id: {e}"))?;
    let mut core = GatewayCore::new(keys.clone(), &unlimited_section(), 0, session);
    let (datagrams, len) = seal_all(keys, count, msg)?;
    let from: SocketAddr = ([127, 0, 0, 1], 40_000).into();
    let unix_ms = unix_ms_now();
    let mut out = [0u8; 2048];
    let mut h = new_histogram();
    for (k, d) in datagrams.chunks_exact(len).enumerate() {
        let t0 = monotonic_ns();
        let r = core.on_datagram(d, from, t0, unix_ms, &mut out);
        let t1 = monotonic_ns();
        h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        if !matches!(r, Inbound::Publish(_) | Inbound::Reply(_)) {
            bail!("datagram {k}: the core answered {r:?}");
        }
    }
    Ok(h)
}

/// `v` with its sign, three significant figures: `+3.55`, `-0.120`.
pub fn signed(v: f64) -> String {
    if v >= 0.0 {
        format!("+{}", num(v))
    } else {
        num(v)
    }
}

/// `UdpRcvbufErrors` (datagrams the kernel dropped because a socket's receive buffer was
/// full, all sockets of this network namespace) from the text of `/proc/net/snmp`.
pub fn udp_rcvbuf_errors(snmp: &str) -> Option<u64> {
    let mut udp = snmp.lines().filter(|l| l.starts_with("Udp: "));
    let names = udp.next()?;
    let values = udp.next()?;
    let at = names.split_whitespace().position(|n| n == "RcvbufErrors")?;
    values.split_whitespace().nth(at)?.parse().ok()
}

fn rcvbuf_errors_now() -> Option<u64> {
    udp_rcvbuf_errors(&std::fs::read_to_string("/proc/net/snmp").ok()?)
}

/// One step of the rate sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateStep {
    pub target_per_s: f64,
    pub sent: u64,
    pub achieved_per_s: f64,
    pub accepted: u64,
    pub dropped: u64,
    /// Sent, but neither accepted nor dropped by the gateway: lost before it read them.
    pub lost: u64,
    /// Change of the kernel's UDP receive-buffer drops during the step (system-wide).
    pub rcvbuf_errors: Option<u64>,
}

impl RateStep {
    pub fn lossless(&self) -> bool {
        self.sent > 0 && self.accepted == self.sent && self.dropped == 0 && self.lost == 0
    }

    pub const COLUMNS: [&'static str; 7] = [
        "offered /s",
        "sent",
        "achieved /s",
        "accepted",
        "dropped",
        "lost",
        "kernel UDP RcvbufErrors",
    ];

    pub fn row(&self) -> Vec<f64> {
        vec![
            self.target_per_s,
            self.sent as f64,
            self.achieved_per_s,
            self.accepted as f64,
            self.dropped as f64,
            self.lost as f64,
            self.rcvbuf_errors.map_or(f64::NAN, |e| e as f64),
        ]
    }
}

/// The highest achieved rate of a step that lost nothing (and whose lower steps lost nothing
/// either: a rate is sustained only if every lower one was).
pub fn highest_lossless(steps: &[RateStep]) -> Option<RateStep> {
    steps
        .iter()
        .take_while(|s| s.lossless())
        .copied()
        .max_by(|a, b| a.achieved_per_s.total_cmp(&b.achieved_per_s))
}

/// The gateway's `accepted` and `dropped` counters from a health report published after
/// `after_ns`.
fn gateway_counters(
    sub: &mut services::bus::Sub<HealthV1>,
    after_ns: i64,
) -> anyhow::Result<(u64, u64)> {
    let t0 = Instant::now();
    loop {
        if let Some(h) = sub.latest(monotonic_ns())
            && ipc_types::stamp_i64(h.header.publish_ns) >= after_ns
        {
            return Ok((h.counters[0], h.counters[1]));
        }
        if t0.elapsed() > Duration::from_secs(5) {
            bail!("no health/gateway report within 5 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Offers each rate for `step_s` from one sender on CPU `cpus[0]` to a gateway process on
/// `cpus[1]`.
fn rate_sweep(args: &GatewayArgs, yonder: &Path) -> anyhow::Result<Sweep> {
    let key = generate_key()?;
    let keys = Keys::from_bytes(&key);
    let port = free_udp_port()?;
    let spec = StackSpec {
        tag: "gw".into(),
        services: vec!["gateway".into()],
        architecture: "final".into(),
        health_period_ms: 100,
        key: Some(key),
        sections: format!(
            "[gateway]\nlisten = \"127.0.0.1:{port}\"\nkey-file = \"link.key\"\n\n\
             [gateway.link.rate-limit]\nrate-per-s = {UNLIMITED:.1}\nburst = {UNLIMITED:.1}\n\
             global-rate-per-s = {UNLIMITED:.1}\nglobal-burst = {UNLIMITED:.1}\n\n\
             [gateway.rt]\ncpu-affinity = [{}]\n",
            args.cpus[1]
        ),
    };
    tracing::info!("gateway: starting a gateway process for the rate sweep");
    let mut stack = BenchStack::start(yonder, &spec)?;
    let bus_cfg = stack.bus.clone();
    let rates = args.rates.clone();
    let step_s = args.step_s();
    let sender_rt = RtSettings {
        cpu_affinity: vec![args.cpus[0]],
        ..RtSettings::default()
    };
    // A thread of its own: its affinity dies with it, and the bus ports stay on it.
    let steps = std::thread::spawn(move || -> anyhow::Result<(Vec<RateStep>, String)> {
        let rt = rt_config::apply(&sender_rt).context("sender: CPU affinity")?;
        let bus = Bus::open(&format!("bench-gw-{}", std::process::id()), &bus_cfg)?;
        let mut health = bus.subscriber::<HealthV1>(&health_topic("gateway"), HEALTH_QOS)?;
        let s = UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
        s.connect(("127.0.0.1", port))?;
        let mut steps = Vec::new();
        let mut before = gateway_counters(&mut health, monotonic_ns())?;
        let session = new_session_id().map_err(|e| anyhow::anyhow!("session id: {e}"))?;
        let mut tx = LinkSender::new(keys, Direction::LocalToRemote, session);
        let mut next_index = 0u64;
        for rate in rates {
            let count = ((rate as f64) * step_s).round().max(1.0) as u64;
            let mut one = [0u8; wire::MAX_DATAGRAM_LEN];
            let mut datagrams = Vec::with_capacity(usize::try_from(count)? * 80);
            let mut len = 0;
            for _ in 0..count {
                len = tx
                    .seal(&command(next_index), monotonic_ns(), &mut one)
                    .map_err(|e| anyhow::anyhow!("sealing: {e}"))?;
                next_index += 1;
                datagrams.extend_from_slice(&one[..len]);
            }
            let rcvbuf0 = rcvbuf_errors_now();
            let interval_ns = 1e9 / rate.max(1) as f64;
            let (mut sent, mut last) = (0u64, 0i64);
            let t_first = monotonic_ns();
            for (k, d) in datagrams.chunks_exact(len).enumerate() {
                let due = t_first + (k as f64 * interval_ns) as i64;
                if due - monotonic_ns() > 200_000 {
                    sleep_until_ns(due - 100_000);
                }
                while monotonic_ns() < due {
                    std::hint::spin_loop();
                }
                if s.send(d).is_ok() {
                    sent += 1;
                }
                last = monotonic_ns();
            }
            // The gateway polls every 500 µs: let it read what is queued before counting.
            std::thread::sleep(Duration::from_millis(150));
            let after = gateway_counters(&mut health, monotonic_ns())?;
            let rcvbuf1 = rcvbuf_errors_now();
            let accepted = after.0 - before.0;
            let dropped = after.1 - before.1;
            let span_s = (last - t_first).max(1) as f64 / 1e9;
            let step = RateStep {
                target_per_s: rate as f64,
                sent,
                achieved_per_s: if sent > 1 {
                    (sent - 1) as f64 / span_s
                } else {
                    0.0
                },
                accepted,
                dropped,
                lost: sent.saturating_sub(accepted + dropped),
                rcvbuf_errors: rcvbuf0.zip(rcvbuf1).map(|(a, b)| b.saturating_sub(a)),
            };
            tracing::info!(
                "gateway sweep: offered {rate}/s: sent {sent} at {:.0}/s, accepted {accepted}, \
                 dropped {dropped}, lost {}",
                step.achieved_per_s,
                step.lost
            );
            steps.push(step);
            before = after;
        }
        Ok((steps, rt.to_string()))
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the sender thread panicked"))??;
    let log = stack.stop()?;
    let gateway_rt = applied_rt(&log, "gateway").unwrap_or_else(|| "not reported".into());
    Ok(Sweep {
        steps: steps.0,
        sender_rt: steps.1,
        gateway_rt,
    })
}

/// What the rate sweep measured, and the settings its two sides ran with.
#[derive(Debug, Clone)]
pub struct Sweep {
    pub steps: Vec<RateStep>,
    pub sender_rt: String,
    pub gateway_rt: String,
}

pub fn run(args: &GatewayArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    if args.cpus.len() != 2 {
        bail!(
            "--cpus takes two CPUs (ping side, echo side), got {:?}",
            args.cpus
        );
    }
    let iterations = args.iterations();
    let rounds = args.rounds();
    let warmup = args.warmup();
    let mut report = Report::new(
        "gateway",
        "Gateway: authenticated datagrams against a raw UDP echo, and the highest rate with no loss",
    );
    report.setting("round trips per case", iterations);
    report.setting("rounds", rounds);
    report.setting("warm-up per round", warmup);
    report.setting("cpus (ping, echo)", format!("{:?}", args.cpus));
    report.setting("policy", format!("{:?}/{}", args.policy, args.priority));
    report.setting("sweep seconds per rate", args.step_s());
    let dir = std::env::temp_dir().join(format!(
        "yonder-bench-gateway-{}-{}",
        std::process::id(),
        monotonic_ns()
    ));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let result = measure_all(args, &dir, &mut report, iterations, rounds, warmup);
    let _ = std::fs::remove_dir_all(&dir);
    result?;
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

fn case_name(kind: EchoKind, mode: Mode) -> String {
    format!("{} {} round trip", kind.name(), mode.name())
}

fn measure_all(
    args: &GatewayArgs,
    dir: &Path,
    report: &mut Report,
    iterations: u64,
    rounds: u64,
    warmup: u64,
) -> anyhow::Result<()> {
    let key = generate_key()?;
    let key_file = dir.join("link.key");
    write_key_file(&key_file, &key, false)?;
    let keys = Keys::from_bytes(&key);
    let mut rt_noted = false;
    for &mode in &args.modes {
        let kinds = [EchoKind::Udp, EchoKind::Gateway];
        let mut acc: Vec<Option<Histogram<u64>>> =
            vec![Some(new_histogram()), Some(new_histogram())];
        for round in 0..rounds {
            let n = iterations / rounds
                + if round + 1 == rounds {
                    iterations % rounds
                } else {
                    0
                };
            for (kind, slot) in kinds.iter().zip(acc.iter_mut()) {
                let Some(h) = slot.as_mut() else { continue };
                let name = case_name(*kind, mode);
                let kind = *kind;
                // A thread per round: its policy and affinity die with it.
                let r = std::thread::scope(|sc| {
                    sc.spawn(|| ping_round(args, kind, mode, &key_file, &keys, warmup, n))
                        .join()
                });
                match r {
                    Ok(Ok((round_h, rt))) => {
                        let added = h.add(&round_h);
                        debug_assert!(added.is_ok());
                        if !rt_noted || rt.iter().any(|r| r.contains("warning")) {
                            report
                                .notes
                                .push(format!("{name}: ping side {}; echo side {}", rt[0], rt[1]));
                            rt_noted = true;
                        }
                    }
                    Ok(Err(e)) => {
                        tracing::error!("gateway {name}: round {round} failed: {e:#}");
                        report
                            .notes
                            .push(format!("{name}: failed in round {round}: {e:#}"));
                        *slot = None;
                    }
                    Err(_) => {
                        report
                            .notes
                            .push(format!("{name}: the ping thread panicked"));
                        *slot = None;
                    }
                }
            }
        }
        let mut series = Vec::new();
        for (kind, slot) in kinds.iter().zip(&acc) {
            let Some(h) = slot else { continue };
            let name = case_name(*kind, mode);
            let mut case = Case::from_histogram(&name, kind.label(), "µs", h, 1000.0);
            if *kind == EchoKind::Gateway {
                case = case.against(case_name(EchoKind::Udp, mode));
            }
            tracing::info!("{}", case.line());
            series.push(Series {
                case: name,
                label: kind.label().into(),
                dashed: false,
            });
            report.cases.push(case);
        }
        if let (Some(a), Some(b)) = (
            report.case(&case_name(EchoKind::Udp, mode)),
            report.case(&case_name(EchoKind::Gateway, mode)),
        ) {
            report.notes.push(format!(
                "added by authentication ({} mode, gateway − raw echo): p50 {} µs, p99 {} µs",
                mode.name(),
                signed(b.p50 - a.p50),
                signed(b.p99 - a.p99)
            ));
        }
        report.plots.push(PlotSpec {
            file: format!("gateway-{}.svg", mode.name()),
            title: format!("loopback UDP round trip, {} mode", mode.name()),
            y_label: "round trip (µs)".into(),
            series,
        });
    }
    // The core alone, on the ping side's CPU and policy.
    let core = std::thread::scope(|sc| {
        sc.spawn(|| -> anyhow::Result<[Histogram<u64>; 2]> {
            let _rt = rt_config::apply(&args.rt(args.cpus[0]))?;
            Ok([
                core_case(&keys, iterations, command)?,
                core_case(&keys, iterations, ping)?,
            ])
        })
        .join()
    })
    .map_err(|_| anyhow::anyhow!("the core thread panicked"))?;
    match core {
        Ok([c, p]) => {
            let mut series = Vec::new();
            for (name, label, h) in [
                (
                    "core on_datagram command",
                    "command (authenticate, decode)",
                    &c,
                ),
                (
                    "core on_datagram ping → pong",
                    "ping answered with a sealed pong",
                    &p,
                ),
            ] {
                let case = Case::from_histogram(name, label, "µs", h, 1000.0);
                tracing::info!("{}", case.line());
                report.notes.push(format!(
                    "{name}: mean {:.2} µs, i.e. at most {:.0} datagrams/s on one CPU",
                    h.mean() / 1000.0,
                    1e9 / h.mean().max(1.0)
                ));
                series.push(Series {
                    case: name.into(),
                    label: label.into(),
                    dashed: false,
                });
                report.cases.push(case);
            }
            report.plots.push(PlotSpec {
                file: "gateway-core.svg".into(),
                title: "GatewayCore::on_datagram per datagram, in process".into(),
                y_label: "time per datagram (µs)".into(),
                series,
            });
        }
        Err(e) => report.notes.push(format!("core cases failed: {e:#}")),
    }
    report.link_baselines();
    // The sweep, against a real gateway process.
    let limits = RateLimitParams::default();
    match yonder_binary(args.yonder.as_deref()).and_then(|y| rate_sweep(args, &y)) {
        Ok(Sweep {
            steps,
            sender_rt,
            gateway_rt,
        }) => {
            let mut table = Table::new(
                "rate sweep (one sender, authenticated commands, to a gateway process with its \
                 rate limits raised)",
                &RateStep::COLUMNS,
            );
            table.rows = steps.iter().map(RateStep::row).collect();
            report.tables.push(table);
            report.notes.push(match highest_lossless(&steps) {
                Some(s) => format!(
                    "highest sustained rate with no loss: {} datagrams/s offered, {} /s \
                     achieved ({} sent, all accepted)",
                    num(s.target_per_s),
                    num(s.achieved_per_s),
                    s.sent
                ),
                None => "highest sustained rate with no loss: none (the lowest rate lost \
                         datagrams)"
                    .into(),
            });
            report.notes.push(format!(
                "sweep: gateway process {gateway_rt}; sender {sender_rt}; socket receive \
                 buffer net.core.rmem_default = {} bytes",
                std::fs::read_to_string("/proc/sys/net/core/rmem_default")
                    .map_or("?".into(), |s| s.trim().to_string())
            ));
        }
        Err(e) => {
            tracing::error!("gateway sweep failed: {e:#}");
            report.notes.push(format!("rate sweep failed: {e:#}"));
        }
    }
    report.notes.extend([
        format!(
            "configured rate limit (rt_config::link::RateLimitParams default, [gateway.link.\
             rate-limit]): {} datagrams/s per sender address (burst {}), {} /s from all senders \
             (burst {}), {} addresses tracked; a single operator is cut above {} /s, far above \
             its real traffic (a command every 0.4 s, pings and pongs a few per second); every \
             measurement here raises all four to 1e9 to measure the gateway itself",
            num(limits.rate_per_s),
            num(limits.burst),
            num(limits.global_rate_per_s),
            num(limits.global_burst),
            limits.max_peers,
            num(limits.rate_per_s)
        ),
        "round trip: the ping side sends a datagram sealed before the clock started and stops \
         the clock when the reply is in; the raw echo returns the 56-byte ping unchanged, the \
         gateway core answers a 72-byte sealed pong; (b) − (a) = open + checks + seal on the \
         echo side"
            .into(),
        "the gateway process of the sweep reads its socket every [gateway] poll-us = 500 µs, \
         at most 256 datagrams per poll, and publishes each command on operator/command (no \
         subscriber); lost = sent − accepted − dropped, i.e. datagrams the kernel dropped at a \
         full socket buffer"
            .into(),
    ]);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SNMP: &str = "Ip: Forwarding DefaultTTL\nIp: 1 64\n\
        Udp: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors InCsumErrors\n\
        Udp: 1000 3 17 990 12 0 0\n\
        UdpLite: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors\n\
        UdpLite: 0 0 0 0 99 0\n";

    #[test]
    fn signed_shows_the_sign_once() {
        assert_eq!(signed(3.554), "+3.55");
        assert_eq!(signed(-0.12), "-0.120");
        assert_eq!(signed(0.0), "+0.000");
    }

    #[test]
    fn rcvbuf_errors_read_from_the_udp_lines_only() {
        assert_eq!(udp_rcvbuf_errors(SNMP), Some(12));
        assert_eq!(udp_rcvbuf_errors("Ip: a\nIp: 1\n"), None);
        assert_eq!(udp_rcvbuf_errors("Udp: InDatagrams\nUdp: 5\n"), None);
    }

    fn step(target: f64, sent: u64, accepted: u64, dropped: u64) -> RateStep {
        RateStep {
            target_per_s: target,
            sent,
            achieved_per_s: target * 0.99,
            accepted,
            dropped,
            lost: sent - accepted - dropped,
            rcvbuf_errors: Some(0),
        }
    }

    #[test]
    fn highest_lossless_stops_at_the_first_lossy_step() {
        let steps = [
            step(1000.0, 500, 500, 0),
            step(5000.0, 2500, 2500, 0),
            step(20000.0, 10000, 9990, 0),
            // Lossless again, but above a lossy rate: not sustained.
            step(50000.0, 25000, 25000, 0),
        ];
        let h = highest_lossless(&steps).unwrap();
        assert_eq!(h.target_per_s, 5000.0);
        assert!(!steps[2].lossless());
        // A drop counts as a loss for this question, as does an empty step.
        assert!(highest_lossless(&[step(1000.0, 500, 499, 1)]).is_none());
        assert!(!step(1000.0, 0, 0, 0).lossless());
        assert_eq!(steps[0].row().len(), RateStep::COLUMNS.len());
    }

    #[test]
    fn core_accepts_sealed_commands_and_answers_pings_with_unlimited_rates() {
        let keys = Keys::from_bytes(&[7u8; 32]);
        // 300 datagrams from one address at one instant: the default limiter (burst 100)
        // would refuse most of them.
        let c = core_case(&keys, 300, command).unwrap();
        assert_eq!(c.len(), 300);
        let p = core_case(&keys, 300, ping).unwrap();
        assert_eq!(p.len(), 300);
        let (d, len) = seal_all(&keys, 3, ping).unwrap();
        assert_eq!(len, wire::MessageType::Ping.datagram_len());
        assert_eq!(d.len(), 3 * len);
    }
}
