//! `yonder-bench gateway`: what the gateway's authentication costs, and how many datagrams it
//! takes without loss.
//!
//! * Round trip over loopback UDP to (a) a raw UDP echo and (b) an echo that is the gateway's
//!   own core (`services::run::gateway::GatewayCore::on_datagram`: session lookup, address
//!   check, replay window, ChaCha20-Poly1305 open, decode; a `Ping` answered with a sealed
//!   `Pong`), each a separate process pinned to its own CPU, interleaved in rounds, busy-poll
//!   and blocking. The ping side hand-shakes with the echo first (Noise IKpsk2), seals every
//!   datagram before the clock starts and verifies the echo after it stops, so (b) − (a) is
//!   the gateway's work for one datagram in and one reply out.
//! * The core alone in this process, per datagram (a command; a ping answered with a pong):
//!   the ceiling of its rate on one CPU.
//! * The handshake in this process: the robot's side of one (mac1, Noise message 1 read,
//!   message 2 written), and a whole one (both sides); their rate ceilings.
//! * The per-datagram path this version replaced, beside the new one in the same run: the
//!   version-1 receive path (its structural checks, XChaCha20-Poly1305 open under the
//!   pre-shared key, the replay window) against the version-2 session's (structural checks,
//!   replay window, ChaCha20-Poly1305 open, body decode). The version-1 code itself is gone;
//!   this re-creates its AEAD and checks from the same crates.
//! * The highest sustained rate with no loss: authenticated commands at increasing rates from
//!   one sender to a real `yonder` gateway process (a stack running only the gateway), counted
//!   by the gateway's own counters on `health/gateway`. Its per-session rate limit (100/s by
//!   default) would cap one sender, so the stack raises it; the configured default is
//!   reported beside the result.

use crate::ipc::{EchoChild, Mode, Patience, PolicyArg, announce_ready};
use crate::report::{Case, PlotSpec, Report, Series, Table, num};
use crate::stack::{BenchStack, StackSpec, applied_rt, free_udp_port, yonder_binary};
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use ipc_types::{HEALTH_QOS, HealthV1, health_topic};
use rt_config::GatewaySection;
use rt_config::RtSettings;
use rt_config::link::{LinkParams, RateLimitParams};
use services::bus::Bus;
use services::clock::{monotonic_ns, sleep_until_ns};
use services::health::new_histogram;
use services::keygen::LocalKeys;
use services::link::keys::{PublicKey, SecretKey, load_secret_key};
use services::link::wire::{self, Message};
use services::link::{OperatorEvent, OperatorLink};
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

/// The gateway's configuration allowing `operator`, with every rate limit out of the way.
pub fn unlimited_section(operator: &PublicKey) -> GatewaySection {
    GatewaySection {
        link: LinkParams {
            rate_limit: RateLimitParams {
                rate_per_s: UNLIMITED,
                burst: UNLIMITED,
                handshake_rate_per_s: UNLIMITED,
                handshake_burst: UNLIMITED,
                ..RateLimitParams::default()
            },
            ..LinkParams::default()
        },
        operators: vec![rt_config::config::AllowedOperator {
            name: "bench".into(),
            public_key: operator.to_hex(),
        }],
        ..GatewaySection::default()
    }
}

/// The operator's end for `keys`, talking to the robot of `keys`.
fn operator_link(keys: &LocalKeys) -> anyhow::Result<OperatorLink> {
    OperatorLink::new(
        load_secret_key(&keys.operator_key)?,
        keys.robot_public,
        None,
        LinkParams::default(),
        1_000_000_000,
    )
    .context("the operating system's random source")
}

/// Hand-shakes `op` with `core` in this process (as if over a link of no delay).
fn handshake_in_process(op: &mut OperatorLink, core: &mut GatewayCore) -> anyhow::Result<()> {
    let from: SocketAddr = ([127, 0, 0, 1], 40_000).into();
    let mut init = [0u8; wire::INIT_LEN];
    let mut out = [0u8; 2048];
    let now = monotonic_ns();
    op.poll(now, 1, &mut init)?;
    let Inbound::Reply { len, .. } = core.on_datagram(&init, from, now, &mut out) else {
        bail!("the gateway core did not answer the handshake");
    };
    match op.receive(&out[..len], now) {
        OperatorEvent::Established { .. } => Ok(()),
        e => bail!("the handshake failed: {e:?}"),
    }
}

/// Arguments of the hidden `gateway-echo` subcommand.
#[derive(Debug, clap::Args)]
pub struct EchoArgs {
    #[arg(long, value_enum)]
    pub kind: EchoKind,
    #[arg(long, value_enum)]
    pub mode: Mode,
    /// The robot's private key file (the gateway echo's key).
    #[arg(long)]
    pub key: PathBuf,
    /// The public key of the operator the gateway echo allows.
    #[arg(long)]
    pub operator: String,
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
    let operator = PublicKey::parse(&a.operator).context("--operator")?;
    let mut core = GatewayCore::new(
        load_secret_key(&a.key)?,
        None,
        &unlimited_section(&operator),
        0,
    )?;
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
            EchoKind::Gateway => match core.on_datagram(bytes, from, monotonic_ns(), &mut out) {
                Inbound::Reply { len, to } => {
                    s.send_to(&out[..len], to).context("sending the reply")?;
                }
                // The handshake's confirming ping is answered too; nothing else is sent.
                _ => not_answered += 1,
            },
        }
    }
    if not_answered > 0 {
        bail!(
            "gateway echo: {not_answered} datagrams were not answered ({})",
            core.link().counters()
        );
    }
    Ok(())
}

/// `count` datagrams sealed by `tx` in its session, each `len` bytes, back to back.
fn seal_all(
    tx: &mut OperatorLink,
    count: u64,
    msg: impl Fn(u64) -> Message,
) -> anyhow::Result<(Vec<u8>, usize)> {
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
        after_stop: 0,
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
    keys: &LocalKeys,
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
        keys.robot_key.display().to_string(),
        "--operator".into(),
        keys.operator_public.to_hex(),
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
    let mut buf = [0u8; 2048];
    // The raw echo needs no session; the gateway echo hand-shakes first, untimed.
    let mut op = operator_link(keys)?;
    if kind == EchoKind::Gateway {
        let mut init = [0u8; wire::INIT_LEN];
        op.poll(monotonic_ns(), 1, &mut init)?;
        s.send(&init).context("sending the handshake")?;
        let (m, _) = recv(&s, mode, &mut buf, timeout).context("the handshake's answer")?;
        if !matches!(
            op.receive(&buf[..m], monotonic_ns()),
            OperatorEvent::Established { .. }
        ) {
            bail!("the gateway echo did not complete the handshake");
        }
    } else {
        // A session with a core in this process, only to seal the raw echo's datagrams.
        let mut local = GatewayCore::new(
            load_secret_key(&keys.robot_key)?,
            None,
            &unlimited_section(&keys.operator_public),
            0,
        )?;
        handshake_in_process(&mut op, &mut local)?;
    }
    let (datagrams, len) = seal_all(&mut op, warmup + n, ping)?;
    let mut h = new_histogram();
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
            EchoKind::Gateway => match op.receive(reply, t1) {
                OperatorEvent::Message(d) => match d.msg {
                    Message::Pong(p) if p.t1_ns == k as i64 => {}
                    other => bail!("round trip {k}: expected the pong of ping {k}, got {other:?}"),
                },
                e => bail!("round trip {k}: the pong was not accepted: {e:?}"),
            },
        }
    }
    s.send(STOP).context("sending the stop")?;
    let echo_report = child.rt.clone();
    child.finish()?;
    Ok((h, [ping_rt.to_string(), echo_report]))
}

/// The core alone, per datagram: `count` datagrams of `msg` in a session hand-shaken in
/// this process, each timed around `on_datagram`, ns.
fn core_case(
    keys: &LocalKeys,
    count: u64,
    msg: fn(u64) -> Message,
) -> anyhow::Result<Histogram<u64>> {
    let mut core = GatewayCore::new(
        load_secret_key(&keys.robot_key)?,
        None,
        &unlimited_section(&keys.operator_public),
        0,
    )?;
    let mut op = operator_link(keys)?;
    handshake_in_process(&mut op, &mut core)?;
    let (datagrams, len) = seal_all(&mut op, count, msg)?;
    let from: SocketAddr = ([127, 0, 0, 1], 40_000).into();
    let mut out = [0u8; 2048];
    let mut h = new_histogram();
    for (k, d) in datagrams.chunks_exact(len).enumerate() {
        let t0 = monotonic_ns();
        let r = core.on_datagram(d, from, t0, &mut out);
        let t1 = monotonic_ns();
        h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        // The first datagram confirms the session (and the gateway asks for a new epoch).
        if !matches!(
            r,
            Inbound::Publish(_) | Inbound::Reply { .. } | Inbound::Accepted
        ) {
            bail!("datagram {k}: the core answered {r:?}");
        }
        let _ = core.take_session_start(t1);
    }
    Ok(h)
}

/// Handshakes in this process, `count` of each, ns: the robot's side of one (what an
/// initiation costs the gateway), and a whole one (the operator's initiation, the robot's
/// response, the operator reading it).
fn handshake_cases(keys: &LocalKeys, count: u64) -> anyhow::Result<[Histogram<u64>; 2]> {
    let robot = load_secret_key(&keys.robot_key)?;
    let operator: SecretKey = load_secret_key(&keys.operator_key)?;
    let allow = [services::link::OperatorEntry {
        name: "bench".into(),
        public_key: keys.operator_public,
    }];
    let params = unlimited_section(&keys.operator_public).link;
    let mut robot_side = new_histogram();
    let mut whole = new_histogram();
    let from: SocketAddr = ([127, 0, 0, 1], 40_000).into();
    let mut out = [0u8; 2048];
    let mut init = [0u8; wire::INIT_LEN];
    for k in 0..count {
        // A fresh robot end each time: nothing cached from the last handshake.
        let mut link = services::link::RobotLink::new(robot.clone(), None, &allow, params)?;
        let mut op = OperatorLink::new(
            operator.clone(),
            keys.robot_public,
            None,
            LinkParams::default(),
            1_000_000_000,
        )
        .context("random source")?;
        let t0 = monotonic_ns();
        op.poll(t0, 1 + k, &mut init)?;
        let t1 = monotonic_ns();
        let r = link.receive(&init, from, t1, &mut out);
        let t2 = monotonic_ns();
        let services::link::RobotEvent::Reply(len) = r else {
            bail!("handshake {k}: the robot answered {r:?}");
        };
        let e = op.receive(&out[..len], t2);
        let t3 = monotonic_ns();
        if !matches!(e, OperatorEvent::Established { .. }) {
            bail!("handshake {k}: {e:?}");
        }
        robot_side.saturating_record(u64::try_from(t2 - t1).unwrap_or(0));
        whole.saturating_record(u64::try_from(t3 - t0).unwrap_or(0));
    }
    Ok([robot_side, whole])
}

/// The version-1 receive path this version replaced, re-created from the same crates: the
/// 32-byte header's structural checks, XChaCha20-Poly1305 open under the pre-shared key with
/// the header as associated data and the nonce (direction, session, sequence number), the
/// replay window. `count` command datagrams (80 bytes, as version 1's), each timed, ns.
fn v1_path_case(count: u64) -> anyhow::Result<Histogram<u64>> {
    use chacha20poly1305::{AeadInOut, KeyInit, Tag, XChaCha20Poly1305, XNonce};
    const HEADER: usize = 32;
    const BODY: usize = 32;
    let key = chacha20poly1305::Key::from([7u8; 32]);
    let cipher = XChaCha20Poly1305::new(&key);
    let session: u64 = 0x0198_6E1D_D400_BEEF;
    let nonce = |seq: u64| {
        let mut n = [0u8; 24];
        n[0] = 1;
        n[8..16].copy_from_slice(&session.to_le_bytes());
        n[16..24].copy_from_slice(&seq.to_le_bytes());
        n
    };
    let mut datagrams = Vec::with_capacity(usize::try_from(count)? * 80);
    for seq in 0..count {
        let mut d = [0u8; HEADER + BODY + 16];
        d[0..2].copy_from_slice(b"YL");
        d[2] = 1;
        d[3] = 1;
        d[4] = 1;
        d[8..16].copy_from_slice(&session.to_le_bytes());
        d[16..24].copy_from_slice(&seq.to_le_bytes());
        d[HEADER..HEADER + BODY].copy_from_slice(&[0x11; BODY]);
        let (h, rest) = d.split_at_mut(HEADER);
        let tag = cipher
            .encrypt_inout_detached(&XNonce::from(nonce(seq)), h, (&mut rest[..BODY]).into())
            .map_err(|_| anyhow::anyhow!("sealing"))?;
        rest[BODY..].copy_from_slice(&tag);
        datagrams.extend_from_slice(&d);
    }
    let mut window = services::link::replay::ReplayWindow::new();
    let mut h = new_histogram();
    for (k, d) in datagrams.chunks_exact(HEADER + BODY + 16).enumerate() {
        let t0 = monotonic_ns();
        let ok = d[0..2] == *b"YL"
            && d[2] == 1
            && d[3] == 1
            && d[4] == 1
            && d[5..8] == [0, 0, 0]
            && d.len() == HEADER + BODY + 16;
        let seq = u64::from_le_bytes(d[16..24].try_into()?);
        let mut body = [0u8; BODY];
        body.copy_from_slice(&d[HEADER..HEADER + BODY]);
        let tag: [u8; 16] = d[HEADER + BODY..].try_into()?;
        let opened = cipher
            .decrypt_inout_detached(
                &XNonce::from(nonce(seq)),
                &d[..HEADER],
                (&mut body[..]).into(),
                &Tag::from(tag),
            )
            .is_ok();
        let fresh = window.accept(seq).is_ok();
        let t1 = monotonic_ns();
        h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        if !(ok && opened && fresh && body == [0x11; BODY]) {
            bail!("version-1 datagram {k} was refused");
        }
    }
    Ok(h)
}

/// The version-2 session's receive path alone (what replaced [`v1_path_case`]): structural
/// checks, replay window, ChaCha20-Poly1305 open, body decode. `count` commands, ns.
fn v2_path_case(count: u64) -> anyhow::Result<Histogram<u64>> {
    use services::link::session::Session;
    use services::link::wire::Direction;
    let keys = services::link::fuzz::fuzz_transport_keys();
    let mut tx = Session::new(&keys, Direction::LocalToRemote, 1, 2, 0, i64::MAX);
    let mut rx = Session::new(&keys, Direction::RemoteToLocal, 2, 1, 0, i64::MAX);
    let mut one = [0u8; wire::MAX_DATAGRAM_LEN];
    let len = wire::MessageType::Command.datagram_len();
    let mut datagrams = Vec::with_capacity(usize::try_from(count)? * len);
    for k in 0..count {
        let n = tx.seal(&command(k), 0, 0, &mut one)?;
        datagrams.extend_from_slice(&one[..n]);
    }
    let mut h = new_histogram();
    for (k, d) in datagrams.chunks_exact(len).enumerate() {
        let t0 = monotonic_ns();
        let r = wire::peek_transport(d, Direction::LocalToRemote).and_then(|hd| rx.open(d, hd, 0));
        let t1 = monotonic_ns();
        h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        if r.is_err() {
            bail!("version-2 datagram {k} was refused: {r:?}");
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
    let port = free_udp_port()?;
    let spec = StackSpec {
        tag: "gw".into(),
        services: vec!["gateway".into()],
        architecture: "final".into(),
        health_period_ms: 100,
        keys: true,
        sections: format!(
            "[gateway]\nlisten = \"127.0.0.1:{port}\"\nkey-file = \"robot.key\"\n@OPERATORS@\n\n\
             [gateway.link.rate-limit]\nrate-per-s = {UNLIMITED:.1}\nburst = {UNLIMITED:.1}\n\n\
             [gateway.rt]\ncpu-affinity = [{}]\n",
            args.cpus[1]
        ),
    };
    tracing::info!("gateway: starting a gateway process for the rate sweep");
    let mut stack = BenchStack::start(yonder, &spec)?;
    let robot = stack
        .robot_public
        .context("the sweep's stack was made with keys")?;
    let op_secret = load_secret_key(&stack.dir.join("operator.key"))?;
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
        s.set_read_timeout(Some(Duration::from_secs(2)))?;
        let mut tx = OperatorLink::new(
            op_secret,
            robot,
            None,
            LinkParams::default(),
            60_000_000_000,
        )
        .context("random source")?;
        let mut init = [0u8; wire::INIT_LEN];
        tx.poll(monotonic_ns(), 1, &mut init)?;
        s.send(&init).context("sending the handshake")?;
        let mut buf = [0u8; 2048];
        let n = s
            .recv(&mut buf)
            .context("the gateway's answer to the handshake")?;
        if !matches!(
            tx.receive(&buf[..n], monotonic_ns()),
            OperatorEvent::Established { .. }
        ) {
            bail!("the gateway did not complete the handshake");
        }
        let mut steps = Vec::new();
        let mut before = gateway_counters(&mut health, monotonic_ns())?;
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
    let keys = LocalKeys::create(dir)?;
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
                    sc.spawn(|| ping_round(args, kind, mode, &keys, warmup, n))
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
    // The core alone, the handshakes, and the old path beside the new, on the ping side's
    // CPU and policy.
    let handshakes = (iterations / 100).clamp(100, 2000);
    let core = std::thread::scope(|sc| {
        sc.spawn(|| -> anyhow::Result<[Histogram<u64>; 6]> {
            let _rt = rt_config::apply(&args.rt(args.cpus[0]))?;
            let [robot_side, whole] = handshake_cases(&keys, handshakes)?;
            Ok([
                core_case(&keys, iterations, command)?,
                core_case(&keys, iterations, ping)?,
                v1_path_case(iterations)?,
                v2_path_case(iterations)?,
                robot_side,
                whole,
            ])
        })
        .join()
    })
    .map_err(|_| anyhow::anyhow!("the core thread panicked"))?;
    match core {
        Ok([c, p, v1, v2, hs_robot, hs_whole]) => {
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
                (
                    "v1 receive path (replaced)",
                    "version 1: checks, XChaCha20-Poly1305 open, replay window",
                    &v1,
                ),
                (
                    "v2 session receive path",
                    "version 2: checks, replay window, ChaCha20-Poly1305 open, decode",
                    &v2,
                ),
                (
                    "handshake, robot side",
                    "one initiation answered: mac1, Noise message 1 read, message 2 written",
                    &hs_robot,
                ),
                (
                    "handshake, both sides",
                    "initiation written, answered, response read",
                    &hs_whole,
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
            report.notes.push(format!(
                "per-datagram receive path, version 2 − version 1 (same run, same CPU): p50 {} \
                 µs, p99 {} µs; in-process ceilings {:.0} /s (v1) and {:.0} /s (v2)",
                signed(
                    (v2.value_at_quantile(0.5) as f64 - v1.value_at_quantile(0.5) as f64) / 1000.0
                ),
                signed(
                    (v2.value_at_quantile(0.99) as f64 - v1.value_at_quantile(0.99) as f64)
                        / 1000.0
                ),
                1e9 / v1.mean().max(1.0),
                1e9 / v2.mean().max(1.0)
            ));
            report.notes.push(format!(
                "{handshakes} handshakes in process: the robot's side p50 {:.0} µs (at most {:.0} \
                 handshakes/s on one CPU, what the handshake budget of {} /s protects), a whole \
                 handshake p50 {:.0} µs",
                hs_robot.value_at_quantile(0.5) as f64 / 1000.0,
                1e9 / hs_robot.mean().max(1.0),
                num(RateLimitParams::default().handshake_rate_per_s),
                hs_whole.value_at_quantile(0.5) as f64 / 1000.0
            ));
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
            "configured rate limits (rt_config::link::RateLimitParams default, [gateway.link.\
             rate-limit]): {} authenticated datagrams/s per session (burst {}), {} handshakes/s \
             processed before cookies are required (burst {}); a single operator is cut above \
             {} /s, far above its real traffic (a command every 0.4 s, pings and pongs a few \
             per second); every measurement here raises them to 1e9 to measure the gateway \
             itself",
            num(limits.rate_per_s),
            num(limits.burst),
            num(limits.handshake_rate_per_s),
            num(limits.handshake_burst),
            num(limits.rate_per_s)
        ),
        "round trip: the ping side hand-shakes first (untimed), then sends a datagram sealed \
         before the clock started and stops the clock when the reply is in; the raw echo \
         returns the 56-byte ping unchanged, the gateway core answers a 72-byte sealed pong; \
         (b) − (a) = open + checks + seal on the echo side"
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
        let dir = std::env::temp_dir().join(format!("yonder-bench-gw-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let keys = LocalKeys::create(&dir).unwrap();
        // 300 datagrams from one address at one instant: the default limiter (burst 100)
        // would refuse most of them.
        let c = core_case(&keys, 300, command).unwrap();
        assert_eq!(c.len(), 300);
        let p = core_case(&keys, 300, ping).unwrap();
        assert_eq!(p.len(), 300);
        assert_eq!(v1_path_case(50).unwrap().len(), 50);
        assert_eq!(v2_path_case(50).unwrap().len(), 50);
        let [r, w] = handshake_cases(&keys, 3).unwrap();
        assert_eq!((r.len(), w.len()), (3, 3));
        let mut op = operator_link(&keys).unwrap();
        let mut core = GatewayCore::new(
            load_secret_key(&keys.robot_key).unwrap(),
            None,
            &unlimited_section(&keys.operator_public),
            0,
        )
        .unwrap();
        handshake_in_process(&mut op, &mut core).unwrap();
        let (d, len) = seal_all(&mut op, 3, ping).unwrap();
        assert_eq!(len, wire::MessageType::Ping.datagram_len());
        assert_eq!(d.len(), 3 * len);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
