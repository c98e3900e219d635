//! `yonder-bench ipc`: the latency of one IPC hop, as ping-pong between two processes pinned
//! to different CPUs (one-way = round trip / 2). Yonder's typed ports (`services::bus`, which
//! stamp the header and record latency into HdrHistograms) against raw iceoryx2 with the same
//! payload, QoS and process layout, against Unix datagram and UDP loopback sockets, and
//! against crossbeam-channel between two threads of one process; each busy-polling and
//! event-driven (iceoryx2 WaitSet + notifier; blocking receive for sockets and channels).
//!
//! The bench binary re-executes itself as the echo peer (`yonder-bench ipc-echo`, hidden);
//! both sides set their real-time settings with `rt_config::apply`, the code production uses.
//! Every wait has a timeout, so a lost peer fails its case instead of hanging the run.

mod chan;
mod iox;
mod payload;
mod sockets;

use crate::report::{Case, Goal, PlotSpec, Report, Series};
use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use rt_config::{RtSettings, SchedPolicy};
use services::clock::monotonic_ns;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub use payload::{BenchPayload, Payload4K, Payload64, STOP_TAG};

/// The goal: Yonder's p99 at most this many times raw iceoryx2's, same run and mode.
pub const GOAL_RATIO_P99: f64 = 1.25;

/// How an echo peer waits before it gives up on a silent parent.
const ECHO_IDLE_TIMEOUT_MS: u64 = 10_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// Yonder's typed `Pub`/`Sub` over iceoryx2 (header stamping, histogram recording).
    Yonder,
    /// iceoryx2's publish-subscribe API used directly.
    Iceoryx2,
    /// Unix datagram sockets.
    Unix,
    /// UDP sockets on 127.0.0.1.
    Udp,
    /// crossbeam-channel between two threads of one process.
    Crossbeam,
}

impl Transport {
    pub const ALL: [Transport; 5] = [
        Self::Yonder,
        Self::Iceoryx2,
        Self::Unix,
        Self::Udp,
        Self::Crossbeam,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Yonder => "yonder",
            Self::Iceoryx2 => "iceoryx2",
            Self::Unix => "unix",
            Self::Udp => "udp",
            Self::Crossbeam => "crossbeam",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Yonder => "Yonder Pub/Sub (iceoryx2)",
            Self::Iceoryx2 => "raw iceoryx2",
            Self::Unix => "Unix datagram",
            Self::Udp => "UDP loopback",
            Self::Crossbeam => "crossbeam (2 threads)",
        }
    }

    /// The transport each case is compared with: Yonder with raw iceoryx2 (the goal), raw
    /// iceoryx2 with UDP, the others with raw iceoryx2 (informative).
    pub fn baseline(self) -> Transport {
        match self {
            Self::Iceoryx2 => Self::Udp,
            _ => Self::Iceoryx2,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Busy-polling receive.
    Poll,
    /// Event-driven wake-up: iceoryx2 WaitSet + notifier, blocking receive otherwise.
    Wait,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Poll => "poll",
            Self::Wait => "wait",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PayloadSize {
    /// 64 bytes.
    #[value(name = "64")]
    B64,
    /// 4096 bytes.
    #[value(name = "4096")]
    K4,
}

impl PayloadSize {
    pub fn bytes(self) -> usize {
        match self {
            Self::B64 => Payload64::SIZE,
            Self::K4 => Payload4K::SIZE,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::B64 => "64B",
            Self::K4 => "4KiB",
        }
    }
}

/// A scheduling policy on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PolicyArg {
    Other,
    Fifo,
    Rr,
}

impl From<PolicyArg> for SchedPolicy {
    fn from(p: PolicyArg) -> Self {
        match p {
            PolicyArg::Other => SchedPolicy::Other,
            PolicyArg::Fifo => SchedPolicy::Fifo,
            PolicyArg::Rr => SchedPolicy::Rr,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct IpcArgs {
    /// Measured round trips per case (default 100000, or 10000 with --quick).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// 10000 round trips per case unless --iterations says otherwise.
    #[arg(long)]
    pub quick: bool,
    /// Unrecorded round trips at the start of each round (default iterations / 10 / rounds,
    /// at least 100).
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Each case runs in this many rounds (a fresh echo peer each), interleaved with the other
    /// transports of its mode and payload, so that a drift in background load hits every
    /// transport alike; the rounds' histograms are merged.
    #[arg(long, default_value_t = 4)]
    pub rounds: u64,
    /// Transports to measure.
    #[arg(long, value_delimiter = ',', default_values = ["yonder", "iceoryx2", "unix", "udp", "crossbeam"])]
    pub transports: Vec<Transport>,
    /// Receive modes.
    #[arg(long, value_delimiter = ',', default_values = ["poll", "wait"])]
    pub modes: Vec<Mode>,
    /// Payload sizes, bytes.
    #[arg(long, value_delimiter = ',', default_values = ["64", "4096"])]
    pub payloads: Vec<PayloadSize>,
    /// CPU of the ping side, CPU of the echo side.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [0, 1])]
    pub cpus: Vec<usize>,
    /// Scheduling policy of both sides (a warning, not a failure, where not permitted).
    #[arg(long, value_enum, default_value = "fifo")]
    pub policy: PolicyArg,
    /// Real-time priority of both sides (fifo/rr).
    #[arg(long, default_value_t = 80)]
    pub priority: u8,
    /// Hold /dev/cpu_dma_latency at this many µs during each case (system-wide effect).
    #[arg(long)]
    pub cpu_dma_latency_us: Option<u32>,
    /// A round trip that takes longer than this fails its case, ms.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

impl IpcArgs {
    pub fn iterations(&self) -> u64 {
        self.iterations
            .unwrap_or(if self.quick { 10_000 } else { 100_000 })
    }

    pub fn rounds(&self) -> u64 {
        self.rounds.clamp(1, self.iterations().max(1))
    }

    /// Warm-up round trips per round.
    pub fn warmup(&self) -> u64 {
        self.warmup
            .unwrap_or((self.iterations() / 10 / self.rounds()).max(100))
    }
}

/// Everything one case needs.
#[derive(Debug, Clone)]
pub struct CaseSpec {
    pub transport: Transport,
    pub mode: Mode,
    pub payload: PayloadSize,
    pub warmup: u64,
    pub iterations: u64,
    /// The ping side's settings (CPU 0 by default).
    pub ping_rt: RtSettings,
    /// The echo side's settings (CPU 1 by default).
    pub echo_rt: RtSettings,
    pub timeout: Duration,
}

impl CaseSpec {
    pub fn name(&self) -> String {
        case_name(self.transport, self.mode, self.payload)
    }
}

pub fn case_name(t: Transport, m: Mode, p: PayloadSize) -> String {
    format!("{} {} {}", t.name(), m.name(), p.name())
}

/// What one case measured.
#[derive(Debug)]
pub struct CaseOutput {
    /// Round-trip times, ns.
    pub round_trip_ns: Histogram<u64>,
    /// Yonder only: the one-way latency its subscriber recorded from the header, ns.
    pub header_ns: Option<Histogram<u64>>,
    /// The two sides' real-time settings as read back.
    pub rt: [String; 2],
}

/// Runs `warmup + iterations` round trips and records the measured ones' round-trip time, ns.
/// `round_trip(tag, t0_ns)` sends `tag` at `t0_ns` and returns when its echo has arrived.
pub fn measure(
    warmup: u64,
    iterations: u64,
    mut round_trip: impl FnMut(u64, i64) -> anyhow::Result<()>,
) -> anyhow::Result<Histogram<u64>> {
    let mut h = services::health::new_histogram();
    for k in 0..warmup + iterations {
        let t0 = monotonic_ns();
        round_trip(k, t0).with_context(|| format!("round trip {k}"))?;
        let t1 = monotonic_ns();
        if k >= warmup {
            h.saturating_record(u64::try_from(t1 - t0).unwrap_or(0));
        }
    }
    Ok(h)
}

/// Checks that an echo carried the tag that was sent.
pub fn check_tag(sent: u64, got: Option<u64>) -> anyhow::Result<()> {
    match got {
        Some(t) if t == sent => Ok(()),
        Some(t) => bail!("echo carried tag {t}, expected {sent}"),
        None => bail!("no echo for tag {sent}"),
    }
}

/// Busy-wait bookkeeping that reads the clock only every 4096 spins, so a busy-poll loop
/// does not pay a clock read per poll for its timeout.
#[derive(Debug)]
pub struct Patience {
    timeout: Duration,
    spins: u32,
    deadline: Option<Instant>,
}

impl Patience {
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout,
            spins: 0,
            deadline: None,
        }
    }

    /// One more spin; true once the timeout has passed since the first clock read.
    #[inline]
    pub fn expired(&mut self) -> bool {
        self.spins = self.spins.wrapping_add(1);
        if self.spins & 0xfff != 0 {
            return false;
        }
        let now = Instant::now();
        match self.deadline {
            None => {
                self.deadline = Some(now + self.timeout);
                false
            }
            Some(d) => now >= d,
        }
    }
}

/// The echo peer process: started with the case's settings, it prints one `ready` line when
/// its ports exist and exits when it receives [`STOP_TAG`]. Killed if dropped while running.
#[derive(Debug)]
pub struct EchoChild {
    child: Option<Child>,
    /// What the peer reported on its ready line (a socket address, or empty).
    pub info: String,
    /// The peer's real-time settings as read back.
    pub rt: String,
}

impl EchoChild {
    pub fn spawn(spec: &CaseSpec, extra: &[String]) -> anyhow::Result<Self> {
        let rt = &spec.echo_rt;
        let mut args: Vec<String> = [
            "ipc-echo",
            "--transport",
            spec.transport.name(),
            "--mode",
            spec.mode.name(),
            "--payload",
        ]
        .map(String::from)
        .to_vec();
        args.push(spec.payload.bytes().to_string());
        args.extend(["--policy".into(), rt.policy.to_string()]);
        args.extend(["--priority".into(), rt.priority.to_string()]);
        args.extend(["--idle-timeout-ms".into(), ECHO_IDLE_TIMEOUT_MS.to_string()]);
        if let Some(cpu) = rt.cpu_affinity.first() {
            args.extend(["--cpu".into(), cpu.to_string()]);
        }
        args.extend(extra.iter().cloned());
        Self::spawn_args(&args)
    }

    /// Starts this binary with `args` (a hidden echo subcommand and its flags) and waits for
    /// its ready line.
    pub fn spawn_args(args: &[String]) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("locating the yonder-bench binary")?;
        let mut cmd = Command::new(&exe);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting the echo peer {}", exe.display()))?;
        let stdout = child.stdout.take().context("echo peer stdout")?;
        let (tx, rx) = std::sync::mpsc::channel();
        // A thread reads the ready line so that a peer that hangs before it can be killed.
        std::thread::spawn(move || {
            let mut line = String::new();
            let r = BufReader::new(stdout).read_line(&mut line).map(|_| line);
            let _ = tx.send(r);
        });
        let mut me = Self {
            child: Some(child),
            info: String::new(),
            rt: String::new(),
        };
        let line = match rx.recv_timeout(Duration::from_secs(15)) {
            Ok(Ok(line)) => line,
            Ok(Err(e)) => bail!("reading the echo peer's ready line: {e}"),
            Err(_) => bail!("the echo peer did not become ready within 15 s"),
        };
        let mut parts = line.trim_end().split('\t');
        if parts.next() != Some("ready") {
            bail!("the echo peer failed before it was ready (its stderr above says why)");
        }
        me.info = parts.next().unwrap_or_default().to_string();
        me.rt = parts.next().unwrap_or_default().to_string();
        Ok(me)
    }

    /// Waits up to 5 s for the peer to exit after the stop message; kills it otherwise.
    pub fn finish(mut self) -> anyhow::Result<()> {
        let Some(mut child) = self.child.take() else {
            return Ok(());
        };
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(status) = child.try_wait()? {
                if !status.success() {
                    bail!("the echo peer exited with {status}");
                }
                return Ok(());
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                let _ = child.wait();
                bail!("the echo peer did not exit within 5 s of the stop message; killed");
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Drop for EchoChild {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Arguments of the hidden `ipc-echo` subcommand: the peer side of one case.
#[derive(Debug, clap::Args)]
pub struct EchoArgs {
    #[arg(long, value_enum)]
    pub transport: Transport,
    #[arg(long, value_enum)]
    pub mode: Mode,
    #[arg(long, value_enum)]
    pub payload: PayloadSize,
    #[arg(long)]
    pub cpu: Option<usize>,
    #[arg(long, value_enum, default_value = "other")]
    pub policy: PolicyArg,
    #[arg(long, default_value_t = 50)]
    pub priority: u8,
    /// iceoryx2 root path.
    #[arg(long)]
    pub root: Option<String>,
    /// iceoryx2 service-name and file prefix.
    #[arg(long)]
    pub prefix: Option<String>,
    /// The ping side's socket (Unix path or UDP address).
    #[arg(long)]
    pub peer: Option<String>,
    /// Where to bind this side's socket (Unix path).
    #[arg(long)]
    pub bind: Option<String>,
    #[arg(long, default_value_t = ECHO_IDLE_TIMEOUT_MS)]
    pub idle_timeout_ms: u64,
}

/// Prints the ready line the parent waits for.
pub fn announce_ready(info: &str, rt: &str) {
    use std::io::Write;
    services::outln!("ready\t{info}\t{rt}");
    let _ = std::io::stdout().flush();
}

/// The `ipc-echo` process.
pub fn run_echo(a: &EchoArgs) -> anyhow::Result<()> {
    let settings = RtSettings {
        policy: a.policy.into(),
        priority: a.priority,
        cpu_affinity: a.cpu.into_iter().collect(),
        lock_memory: true,
        cpu_dma_latency_us: None,
        require: false,
    };
    let rt = rt_config::apply(&settings).context("echo peer: real-time settings")?;
    let rt = rt.to_string();
    let idle = Duration::from_millis(a.idle_timeout_ms);
    match (a.transport, a.payload) {
        (Transport::Yonder, PayloadSize::B64) => iox::yonder_echo::<Payload64>(a, idle, &rt),
        (Transport::Yonder, PayloadSize::K4) => iox::yonder_echo::<Payload4K>(a, idle, &rt),
        (Transport::Iceoryx2, PayloadSize::B64) => iox::raw_echo::<Payload64>(a, idle, &rt),
        (Transport::Iceoryx2, PayloadSize::K4) => iox::raw_echo::<Payload4K>(a, idle, &rt),
        (Transport::Unix, p) => sockets::unix_echo(a, p.bytes(), idle, &rt),
        (Transport::Udp, p) => sockets::udp_echo(a, p.bytes(), idle, &rt),
        (Transport::Crossbeam, _) => bail!("crossbeam runs in one process: no echo process"),
    }
}

fn run_case(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let spec = spec.clone();
    // A fresh thread per case: its policy and affinity die with it.
    std::thread::spawn(move || -> anyhow::Result<CaseOutput> {
        let report = rt_config::apply(&spec.ping_rt).context("ping side: real-time settings")?;
        let ping_rt = report.to_string();
        let mut out = match (spec.transport, spec.payload) {
            (Transport::Yonder, PayloadSize::B64) => iox::yonder_ping::<Payload64>(&spec),
            (Transport::Yonder, PayloadSize::K4) => iox::yonder_ping::<Payload4K>(&spec),
            (Transport::Iceoryx2, PayloadSize::B64) => iox::raw_ping::<Payload64>(&spec),
            (Transport::Iceoryx2, PayloadSize::K4) => iox::raw_ping::<Payload4K>(&spec),
            (Transport::Unix, _) => sockets::unix_ping(&spec),
            (Transport::Udp, _) => sockets::udp_ping(&spec),
            (Transport::Crossbeam, PayloadSize::B64) => chan::crossbeam::<Payload64>(&spec),
            (Transport::Crossbeam, PayloadSize::K4) => chan::crossbeam::<Payload4K>(&spec),
        }?;
        out.rt[0] = ping_rt;
        drop(report);
        Ok(out)
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the case thread panicked"))?
}

/// Adds `from` into `into` (both have the project's bounds, so this never resizes).
fn merge(into: &mut Histogram<u64>, from: &Histogram<u64>) {
    let added = into.add(from);
    debug_assert!(added.is_ok());
}

/// Runs every selected case and builds the report.
pub fn run(args: &IpcArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    let iterations = args.iterations();
    let rounds = args.rounds();
    let warmup = args.warmup();
    if args.cpus.len() != 2 {
        bail!(
            "--cpus takes two CPUs (ping side, echo side), got {:?}",
            args.cpus
        );
    }
    let rt = |cpu: usize, dma: Option<u32>| RtSettings {
        policy: args.policy.into(),
        priority: args.priority,
        cpu_affinity: vec![cpu],
        lock_memory: true,
        cpu_dma_latency_us: dma,
        require: false,
    };
    let mut report = Report::new(
        "ipc",
        "One IPC hop between two processes (crossbeam: two threads), one-way = round trip / 2",
    );
    report.setting("iterations", iterations);
    report.setting("rounds", rounds);
    report.setting("warm-up per round", warmup);
    report.setting("cpus (ping, echo)", format!("{:?}", args.cpus));
    report.setting("policy", format!("{:?}/{}", args.policy, args.priority));
    report.setting(
        "cpu_dma_latency",
        args.cpu_dma_latency_us
            .map_or("not held".to_string(), |us| format!("{us} µs")),
    );
    let mut rt_noted = false;
    for &payload in &args.payloads {
        for &mode in &args.modes {
            /// One transport's merged rounds.
            struct Acc {
                transport: Transport,
                round_trip_ns: Histogram<u64>,
                header_ns: Option<Histogram<u64>>,
                failed: bool,
            }
            let mut accs: Vec<Acc> = args
                .transports
                .iter()
                .map(|&transport| Acc {
                    transport,
                    round_trip_ns: services::health::new_histogram(),
                    header_ns: None,
                    failed: false,
                })
                .collect();
            for round in 0..rounds {
                // The last round takes the remainder.
                let n = iterations / rounds
                    + if round + 1 == rounds {
                        iterations % rounds
                    } else {
                        0
                    };
                for acc in accs.iter_mut().filter(|a| !a.failed) {
                    let spec = CaseSpec {
                        transport: acc.transport,
                        mode,
                        payload,
                        warmup,
                        iterations: n,
                        ping_rt: rt(args.cpus[0], args.cpu_dma_latency_us),
                        echo_rt: rt(args.cpus[1], None),
                        timeout: Duration::from_millis(args.timeout_ms),
                    };
                    let name = spec.name();
                    match run_case(&spec) {
                        Ok(out) => {
                            merge(&mut acc.round_trip_ns, &out.round_trip_ns);
                            if let Some(h) = &out.header_ns {
                                merge(
                                    acc.header_ns
                                        .get_or_insert_with(services::health::new_histogram),
                                    h,
                                );
                            }
                            if !rt_noted || out.rt.iter().any(|r| r.contains("warning")) {
                                report.notes.push(format!(
                                    "{name}: ping side {}; echo side {}",
                                    out.rt[0], out.rt[1]
                                ));
                                rt_noted = true;
                            }
                        }
                        Err(e) => {
                            tracing::error!("ipc {name}: round {round} failed: {e:#}");
                            report
                                .notes
                                .push(format!("{name}: failed in round {round}: {e:#}"));
                            acc.failed = true;
                        }
                    }
                }
            }
            let mut series = Vec::new();
            for acc in accs.iter().filter(|a| !a.failed) {
                let transport = acc.transport;
                let name = case_name(transport, mode, payload);
                let mut case = Case::from_histogram(
                    &name,
                    transport.label(),
                    "µs",
                    &acc.round_trip_ns,
                    2000.0,
                );
                let base = transport.baseline();
                if args.transports.contains(&base) {
                    case = case.against(case_name(base, mode, payload));
                }
                tracing::info!("{}", case.line());
                series.push(Series {
                    case: name.clone(),
                    label: transport.label().to_string(),
                    dashed: false,
                });
                report.cases.push(case);
                if let Some(h) = &acc.header_ns {
                    report.cases.push(
                        Case::from_histogram(
                            &format!("{name} (header one-way)"),
                            "Yonder header one-way",
                            "µs",
                            h,
                            1000.0,
                        )
                        .against(&name),
                    );
                }
            }
            report.plots.push(PlotSpec {
                file: format!("ipc-{}-{}.svg", mode.name(), payload.name()),
                title: format!(
                    "one IPC hop, {} mode, {} payload (one-way = RTT/2)",
                    mode.name(),
                    payload.name()
                ),
                y_label: "one-way latency (µs)".to_string(),
                series,
            });
        }
    }
    report.link_baselines();
    report.notes.extend(
        [
            "one-way = round trip / 2 on the ping side (CLOCK_MONOTONIC); every case runs \
             warm-up then the measured round trips with one message in flight",
            "poll: Yonder's Sub::drain takes the receive time, so its poll loop reads the clock \
             on every poll; raw iceoryx2 spins on receive() alone (that tighter spin can \
             contend more for the queue's cache lines)",
            "(header one-way): what Yonder's subscriber itself recorded for the echo's hop: the \
             receive time (read before the receive call) minus the publish stamp (taken after \
             the loan), so it excludes the loan, the copy and the receive and stays below RTT/2",
            "crossbeam wait: crossbeam's blocking recv spins briefly before it parks, so an echo \
             that comes back fast never sleeps",
            "iceoryx2 wait: WaitSet + listener on an event service, notifier after each send; \
             the wake-up from idle dominates, which /dev/cpu_dma_latency (--cpu-dma-latency-us 0) \
             shortens",
        ]
        .map(String::from),
    );
    for &payload in &args.payloads {
        for &mode in &args.modes {
            let y = case_name(Transport::Yonder, mode, payload);
            let raw = case_name(Transport::Iceoryx2, mode, payload);
            let rule = format!(
                "Yonder p99 ≤ {GOAL_RATIO_P99} × raw iceoryx2 p99 ({} {})",
                mode.name(),
                payload.name()
            );
            match (report.case(&y), report.case(&raw)) {
                (Some(yc), Some(rc)) => {
                    let goal = match yc.ratio_p99 {
                        Some(r) => Goal::at_most(
                            &rule,
                            &y,
                            r,
                            GOAL_RATIO_P99,
                            "×",
                            format!(
                                "Yonder p99 {} µs, raw iceoryx2 p99 {} µs",
                                crate::report::num(yc.p99),
                                crate::report::num(rc.p99)
                            ),
                        ),
                        None => Goal::skipped(&rule, &y, "no ratio (raw p99 is 0)".into()),
                    };
                    report.goals.push(goal);
                }
                _ if args.transports.contains(&Transport::Yonder)
                    && args.transports.contains(&Transport::Iceoryx2) =>
                {
                    report
                        .goals
                        .push(Goal::skipped(&rule, &y, "a case failed (see notes)".into()));
                }
                _ => {}
            }
        }
    }
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baselines_follow_the_issue() {
        assert_eq!(Transport::Yonder.baseline(), Transport::Iceoryx2);
        assert_eq!(Transport::Iceoryx2.baseline(), Transport::Udp);
        assert_eq!(Transport::Unix.baseline(), Transport::Iceoryx2);
        assert_eq!(Transport::Crossbeam.baseline(), Transport::Iceoryx2);
        assert_eq!(
            case_name(Transport::Yonder, Mode::Wait, PayloadSize::K4),
            "yonder wait 4KiB"
        );
    }

    #[test]
    fn measure_records_only_the_measured_round_trips() {
        let mut tags = Vec::new();
        let h = measure(3, 5, |tag, _| {
            tags.push(tag);
            Ok(())
        })
        .unwrap();
        assert_eq!(h.len(), 5);
        assert_eq!(tags, (0..8).collect::<Vec<_>>());
        let e = measure(0, 5, |tag, _| check_tag(tag, Some(tag + 1))).unwrap_err();
        assert!(
            format!("{e:#}").contains("echo carried tag 1, expected 0"),
            "{e:#}"
        );
    }

    #[test]
    fn patience_expires_only_after_its_timeout() {
        let mut p = Patience::new(Duration::from_millis(20));
        let t0 = Instant::now();
        while !p.expired() {}
        assert!(t0.elapsed() >= Duration::from_millis(20));
    }
}
