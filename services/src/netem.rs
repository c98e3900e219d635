//! `yonder netem`: the link emulator. A user-space UDP proxy that delays, drops and reorders
//! datagrams with the delay models of `teleop::delay` (this kernel has no netem qdisc).
//!
//! ```text
//!  local peer ──▶ --listen ──[local→remote model]──▶ --forward (remote peer)
//!  local peer ◀── --listen ◀─[remote→local model]── --forward
//! ```
//! The first address that sends to `--listen` is the local side; datagrams from any other
//! address are dropped and counted. Replies from `--forward` go back to the local side. The
//! proxy never looks inside a datagram, so it works with any UDP program.
//!
//! Each direction has a receive thread and a send thread. The receive thread stamps each
//! datagram on arrival (`Instant`, ns since the emulator started, which is also model time 0
//! for bursts, traces and the two-state chain), asks the direction's [`Link`] for its
//! arrival time or loss, and queues it in a bounded timer heap (full: dropped and counted).
//! The send thread sleeps on a condition variable until the earliest arrival is due and sends
//! it. In-order links never overtake (the model's arrival times never decrease, and ties
//! leave in arrival order); reorder links deliver by due time alone.
//!
//! Seeds: the directions draw from `teleop::delay::stream_seed` with the local→remote and
//! remote→local streams, as the deterministic simulation's uplink and downlink do, so the same
//! scenario and seed give the same per-datagram delays in both.
//!
//! [`Netem`] is a library struct with an injectable stop flag, so tests run it in-process.
//! It must never parse payloads, and never hold the queue lock across a socket call.

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fmt;
use std::io::{self, ErrorKind};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::thread;
use std::time::{Duration, Instant};
use teleop::Link;
use teleop::delay::{
    DelayModelSpec, Delivery, LOCAL_TO_REMOTE_STREAM, LinkSpec, REMOTE_TO_LOCAL_STREAM, stream_seed,
};
use teleop::validate::Violations;
use thiserror::Error;

pub mod probe;

/// How often blocked threads look at the stop flag.
const POLL: Duration = Duration::from_millis(20);
/// Largest UDP payload (IPv4): the receive buffer size, so nothing is silently truncated.
const MAX_UDP_PAYLOAD: usize = 65_507;

/// Everything the emulator needs.
#[derive(Debug, Clone, PartialEq)]
pub struct NetemConfig {
    /// Where the local side sends (the emulator's front socket).
    pub listen: SocketAddr,
    /// The remote side's address.
    pub forward: SocketAddr,
    pub local_to_remote: LinkSpec,
    pub remote_to_local: LinkSpec,
    pub seed: u64,
    /// Datagrams each direction may hold at once; more are dropped and counted.
    pub queue_capacity: usize,
    /// Longer datagrams are dropped and counted (bytes). Each queue reserves
    /// `queue_capacity × max_datagram_len` bytes up front.
    pub max_datagram_len: usize,
    /// Windows of emulator time in which a direction drops everything (a cut cable, a dead
    /// access point).
    pub outages: Vec<Outage>,
    /// Targeted losses: the first few datagrams of one exact length in a direction (the link's
    /// message kinds each have one length, so this drops, say, the first stop).
    pub drop_lengths: Vec<DropLength>,
}

/// Drop the first `count` datagrams of exactly `len` bytes travelling `direction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct DropLength {
    pub len: usize,
    pub count: u64,
    pub direction: OutageDirection,
}

impl std::str::FromStr for DropLength {
    type Err = String;
    /// `LEN:COUNT[:both|lr|rl]`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let parts: Vec<&str> = s.split(':').collect();
        if !(2..=3).contains(&parts.len()) {
            return Err(format!(
                "drop-length {s:?}: expected LEN:COUNT[:both|lr|rl]"
            ));
        }
        let int = |t: &str, what: &str| {
            t.parse::<u64>()
                .map_err(|_| format!("drop-length {s:?}: {what} {t:?} must be a whole number"))
        };
        let direction = match parts.get(2).copied().unwrap_or("both") {
            "both" => OutageDirection::Both,
            "lr" => OutageDirection::LocalToRemote,
            "rl" => OutageDirection::RemoteToLocal,
            d => {
                return Err(format!(
                    "drop-length {s:?}: direction {d:?} must be both, lr or rl"
                ));
            }
        };
        Ok(DropLength {
            len: usize::try_from(int(parts[0], "length")?).map_err(|e| e.to_string())?,
            count: int(parts[1], "count")?,
            direction,
        })
    }
}

impl DropLength {
    fn applies(&self, side: Side, len: usize) -> bool {
        let dir = match self.direction {
            OutageDirection::Both => true,
            OutageDirection::LocalToRemote => side == Side::LocalToRemote,
            OutageDirection::RemoteToLocal => side == Side::RemoteToLocal,
        };
        dir && len == self.len
    }
}

/// Which way an [`Outage`] cuts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutageDirection {
    Both,
    LocalToRemote,
    RemoteToLocal,
}

/// A window `[start, start + duration)` of emulator time (s since it started) in which
/// datagrams of `direction` are dropped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Outage {
    pub start_s: f64,
    pub duration_s: f64,
    pub direction: OutageDirection,
}

impl std::str::FromStr for Outage {
    type Err = String;
    /// `START:DURATION[:both|lr|rl]`, seconds.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let parts: Vec<&str> = s.split(':').collect();
        let num = |t: &str, what: &str| -> Result<f64, String> {
            t.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0)
                .ok_or_else(|| {
                    format!("outage {s:?}: {what} {t:?} must be a number of seconds ≥ 0")
                })
        };
        if !(2..=3).contains(&parts.len()) {
            return Err(format!(
                "outage {s:?}: expected START:DURATION[:both|lr|rl] in seconds"
            ));
        }
        let direction = match parts.get(2).copied().unwrap_or("both") {
            "both" => OutageDirection::Both,
            "lr" => OutageDirection::LocalToRemote,
            "rl" => OutageDirection::RemoteToLocal,
            d => {
                return Err(format!(
                    "outage {s:?}: direction {d:?} must be both, lr or rl"
                ));
            }
        };
        Ok(Outage {
            start_s: num(parts[0], "start")?,
            duration_s: num(parts[1], "duration")?,
            direction,
        })
    }
}

impl Outage {
    fn cuts(&self, side: Side, now_ns: i64) -> bool {
        let applies = match self.direction {
            OutageDirection::Both => true,
            OutageDirection::LocalToRemote => side == Side::LocalToRemote,
            OutageDirection::RemoteToLocal => side == Side::RemoteToLocal,
        };
        let t = now_ns as f64 / 1e9;
        applies && t >= self.start_s && t < self.start_s + self.duration_s
    }
}

impl NetemConfig {
    /// Defaults for the sizes: 4096 datagrams of up to 2048 bytes per direction (8 MiB each).
    pub fn new(
        listen: SocketAddr,
        forward: SocketAddr,
        local_to_remote: LinkSpec,
        remote_to_local: LinkSpec,
        seed: u64,
    ) -> Self {
        Self {
            listen,
            forward,
            local_to_remote,
            remote_to_local,
            seed,
            queue_capacity: 4096,
            max_datagram_len: 2048,
            outages: Vec::new(),
            drop_lengths: Vec::new(),
        }
    }
}

/// Why the emulator could not start or stopped with an error.
#[derive(Debug, Error)]
pub enum NetemError {
    /// A link model does not validate.
    #[error("invalid {direction} link model:\n{violations}")]
    Spec {
        direction: &'static str,
        violations: Violations,
    },
    /// Queue capacity or datagram size out of range.
    #[error("{0}")]
    Size(String),
    /// The front socket could not be bound.
    #[error("cannot bind --listen {addr}: {source}")]
    Bind { addr: SocketAddr, source: io::Error },
    /// The socket towards the remote side could not be opened.
    #[error("cannot open a socket to --forward {addr}: {source}")]
    Forward { addr: SocketAddr, source: io::Error },
    /// A socket failed while running.
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        source: io::Error,
    },
    /// A worker thread panicked (a bug).
    #[error("a link-emulator thread panicked")]
    Panicked,
}

/// Counters of one direction.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub struct DirectionStats {
    /// Datagrams taken in from the expected sender.
    pub received: u64,
    /// Datagrams sent on.
    pub forwarded: u64,
    /// Dropped by the model's loss.
    pub lost: u64,
    /// Dropped inside an outage window.
    pub outage: u64,
    /// Dropped by a `drop-length` fault.
    pub dropped_by_length: u64,
    /// Dropped because the queue was full.
    pub queue_full: u64,
    /// Dropped because longer than `max-datagram-len`.
    pub oversize: u64,
    /// Dropped because from an unexpected address.
    pub foreign: u64,
    /// Remote→local datagrams dropped because no local peer had sent anything yet.
    pub no_peer: u64,
    /// Sends that failed (e.g. nobody listening at `--forward`).
    pub send_errors: u64,
    /// Still queued when the emulator stopped.
    pub undelivered_at_exit: u64,
    /// In-order links: datagrams held back behind an earlier, slower one.
    pub held: u64,
    /// Reorder links: datagrams that overtook an earlier one.
    pub reordered: u64,
    /// Most datagrams queued at once.
    pub max_queue_depth: u64,
    /// Largest raw model delay drawn (ms).
    pub max_model_delay_ms: f64,
    /// How late datagrams left relative to their model arrival time (µs): the emulator's
    /// own error, from scheduling.
    pub lateness_us_p50: f64,
    pub lateness_us_p99: f64,
    pub lateness_us_max: f64,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub struct NetemStats {
    pub elapsed_s: f64,
    pub listen: String,
    pub forward: String,
    /// The local side's address, once it sent something.
    pub local_peer: Option<String>,
    pub seed: u64,
    pub local_to_remote: DirectionStats,
    pub remote_to_local: DirectionStats,
}

impl fmt::Display for NetemStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "netem: {:.1} s, listen {} forward {} local peer {} seed {}",
            self.elapsed_s,
            self.listen,
            self.forward,
            self.local_peer.as_deref().unwrap_or("(none)"),
            self.seed
        )?;
        for (name, d) in [
            ("local->remote", &self.local_to_remote),
            ("remote->local", &self.remote_to_local),
        ] {
            writeln!(
                f,
                "  {name}: received {} forwarded {} lost {} queue-full {} oversize {} foreign {} \
                 no-peer {} send-errors {} undelivered {} held {} reordered {} max-queue {} \
                 max-delay {:.1} ms lateness p50 {:.0} us p99 {:.0} us max {:.0} us",
                d.received,
                d.forwarded,
                d.lost,
                d.queue_full,
                d.oversize,
                d.foreign,
                d.no_peer,
                d.send_errors,
                d.undelivered_at_exit,
                d.held,
                d.reordered,
                d.max_queue_depth,
                d.max_model_delay_ms,
                d.lateness_us_p50,
                d.lateness_us_p99,
                d.lateness_us_max
            )?;
        }
        Ok(())
    }
}

/// The emulator: two bound sockets and the models, ready to [`Netem::run`].
#[derive(Debug)]
pub struct Netem {
    config: NetemConfig,
    front: UdpSocket,
    back: UdpSocket,
}

impl Netem {
    /// Validates the models and sizes, binds `listen`, and opens a socket connected to
    /// `forward` (on the loopback address when `forward` is a loopback address).
    pub fn bind(config: NetemConfig) -> Result<Netem, NetemError> {
        for (direction, spec) in [
            ("local-to-remote", &config.local_to_remote),
            ("remote-to-local", &config.remote_to_local),
        ] {
            let mut v = Violations::new();
            spec.validate(direction, &mut v);
            v.into_result().map_err(|violations| NetemError::Spec {
                direction,
                violations,
            })?;
        }
        if !(1..=1 << 20).contains(&config.queue_capacity) {
            return Err(NetemError::Size(format!(
                "queue capacity {} must be between 1 and 1048576 datagrams",
                config.queue_capacity
            )));
        }
        if !(1..=MAX_UDP_PAYLOAD).contains(&config.max_datagram_len) {
            return Err(NetemError::Size(format!(
                "max datagram length {} must be between 1 and {MAX_UDP_PAYLOAD} bytes",
                config.max_datagram_len
            )));
        }
        if config
            .queue_capacity
            .saturating_mul(config.max_datagram_len)
            > 1 << 30
        {
            return Err(NetemError::Size(format!(
                "queue capacity × max datagram length = {} × {} exceeds 1 GiB per direction",
                config.queue_capacity, config.max_datagram_len
            )));
        }
        let front = UdpSocket::bind(config.listen).map_err(|source| NetemError::Bind {
            addr: config.listen,
            source,
        })?;
        let local_ip = match config.forward.ip() {
            IpAddr::V4(ip) if ip.is_loopback() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(ip) if ip.is_loopback() => IpAddr::V6(Ipv6Addr::LOCALHOST),
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::UNSPECIFIED),
        };
        let forward_err = |source| NetemError::Forward {
            addr: config.forward,
            source,
        };
        let back = UdpSocket::bind(SocketAddr::new(local_ip, 0)).map_err(forward_err)?;
        back.connect(config.forward).map_err(forward_err)?;
        for s in [&front, &back] {
            s.set_read_timeout(Some(POLL))
                .map_err(|source| NetemError::Io {
                    what: "cannot set a socket timeout",
                    source,
                })?;
        }
        Ok(Netem {
            config,
            front,
            back,
        })
    }

    /// The address the local side should send to (useful with `--listen …:0`).
    pub fn listen_addr(&self) -> io::Result<SocketAddr> {
        self.front.local_addr()
    }

    /// The address datagrams to the remote side come from.
    pub fn back_addr(&self) -> io::Result<SocketAddr> {
        self.back.local_addr()
    }

    /// Runs until `stop` becomes true (or a socket fails), then returns the counters.
    /// Datagrams still queued at that point are dropped and counted.
    pub fn run(&self, stop: &AtomicBool) -> Result<NetemStats, NetemError> {
        let c = &self.config;
        let start = Instant::now();
        let clock = move || i64::try_from(start.elapsed().as_nanos()).unwrap_or(i64::MAX);
        let halt = AtomicBool::new(false);
        let should_stop = || stop.load(Ordering::Relaxed) || halt.load(Ordering::Relaxed);
        let peer: OnceLock<SocketAddr> = OnceLock::new();
        let lr = Pipe::new(c.queue_capacity, c.max_datagram_len);
        let rl = Pipe::new(c.queue_capacity, c.max_datagram_len);
        let lr_link = Link::new(
            &c.local_to_remote,
            stream_seed(c.seed, LOCAL_TO_REMOTE_STREAM),
        );
        let rl_link = Link::new(
            &c.remote_to_local,
            stream_seed(c.seed, REMOTE_TO_LOCAL_STREAM),
        );

        // A failing thread stops the others.
        let fail = |r: Result<DirectionStats, NetemError>| {
            if r.is_err() {
                halt.store(true, Ordering::Relaxed);
            }
            r
        };
        let results = thread::scope(|s| {
            let rx_lr = s.spawn(|| {
                fail(receive_loop(
                    Side::LocalToRemote,
                    &self.front,
                    &lr,
                    lr_link,
                    &peer,
                    c,
                    &clock,
                    &should_stop,
                ))
            });
            let tx_lr = s.spawn(|| {
                fail(send_loop(
                    Side::LocalToRemote,
                    &self.back,
                    &lr,
                    &peer,
                    c,
                    &clock,
                    &should_stop,
                ))
            });
            let rx_rl = s.spawn(|| {
                fail(receive_loop(
                    Side::RemoteToLocal,
                    &self.back,
                    &rl,
                    rl_link,
                    &peer,
                    c,
                    &clock,
                    &should_stop,
                ))
            });
            let tx_rl = s.spawn(|| {
                fail(send_loop(
                    Side::RemoteToLocal,
                    &self.front,
                    &rl,
                    &peer,
                    c,
                    &clock,
                    &should_stop,
                ))
            });
            [rx_lr.join(), tx_lr.join(), rx_rl.join(), tx_rl.join()]
        });
        let mut parts = Vec::with_capacity(4);
        for r in results {
            parts.push(r.map_err(|_| NetemError::Panicked)??);
        }
        let merge = |rx: &DirectionStats, tx: &DirectionStats, pipe: &Pipe| {
            let q = pipe.lock();
            DirectionStats {
                forwarded: tx.forwarded,
                send_errors: tx.send_errors,
                undelivered_at_exit: q.heap.len() as u64,
                queue_full: q.full_drops,
                max_queue_depth: q.max_depth as u64,
                lateness_us_p50: tx.lateness_us_p50,
                lateness_us_p99: tx.lateness_us_p99,
                lateness_us_max: tx.lateness_us_max,
                ..rx.clone()
            }
        };
        Ok(NetemStats {
            elapsed_s: start.elapsed().as_secs_f64(),
            listen: self
                .listen_addr()
                .map_or_else(|_| c.listen.to_string(), |a| a.to_string()),
            forward: c.forward.to_string(),
            local_peer: peer.get().map(|p| p.to_string()),
            seed: c.seed,
            local_to_remote: merge(&parts[0], &parts[1], &lr),
            remote_to_local: merge(&parts[2], &parts[3], &rl),
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    LocalToRemote,
    RemoteToLocal,
}

/// Datagrams waiting for their arrival time: a min-heap of (due, order, slot) over a slab of
/// fixed slots allocated up front. `order` breaks ties in arrival order.
#[derive(Debug)]
struct Queue {
    heap: BinaryHeap<Reverse<(i64, u64, u32)>>,
    free: Vec<u32>,
    lens: Vec<usize>,
    data: Vec<u8>,
    slot_len: usize,
    order: u64,
    full_drops: u64,
    max_depth: usize,
}

impl Queue {
    fn new(capacity: usize, slot_len: usize) -> Self {
        Self {
            heap: BinaryHeap::with_capacity(capacity),
            free: (0..capacity as u32).rev().collect(),
            lens: vec![0; capacity],
            data: vec![0; capacity * slot_len],
            slot_len,
            order: 0,
            full_drops: 0,
            max_depth: 0,
        }
    }

    /// Queues a copy of `bytes` (≤ slot length) due at `due_ns`; false if full.
    fn push(&mut self, due_ns: i64, bytes: &[u8]) -> bool {
        let Some(slot) = self.free.pop() else {
            self.full_drops += 1;
            return false;
        };
        let at = slot as usize * self.slot_len;
        self.data[at..at + bytes.len()].copy_from_slice(bytes);
        self.lens[slot as usize] = bytes.len();
        self.heap.push(Reverse((due_ns, self.order, slot)));
        self.order += 1;
        self.max_depth = self.max_depth.max(self.heap.len());
        true
    }

    fn next_due(&self) -> Option<i64> {
        self.heap.peek().map(|Reverse((due, _, _))| *due)
    }

    /// Moves the earliest datagram into `out`; returns its length.
    fn pop_into(&mut self, out: &mut [u8]) -> Option<usize> {
        let Reverse((_, _, slot)) = self.heap.pop()?;
        let n = self.lens[slot as usize];
        let at = slot as usize * self.slot_len;
        out[..n].copy_from_slice(&self.data[at..at + n]);
        self.free.push(slot);
        Some(n)
    }
}

/// One direction's queue and the send thread's wake-up.
#[derive(Debug)]
struct Pipe {
    queue: Mutex<Queue>,
    wake: Condvar,
}

impl Pipe {
    fn new(capacity: usize, slot_len: usize) -> Self {
        Self {
            queue: Mutex::new(Queue::new(capacity, slot_len)),
            wake: Condvar::new(),
        }
    }

    /// The queue, even if another thread panicked while holding it (the data stays valid:
    /// every update leaves it consistent).
    fn lock(&self) -> MutexGuard<'_, Queue> {
        self.queue.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn transient(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
    )
}

#[allow(clippy::too_many_arguments)]
fn receive_loop(
    side: Side,
    socket: &UdpSocket,
    pipe: &Pipe,
    mut link: Link,
    peer: &OnceLock<SocketAddr>,
    config: &NetemConfig,
    clock: &dyn Fn() -> i64,
    should_stop: &dyn Fn() -> bool,
) -> Result<DirectionStats, NetemError> {
    let mut stats = DirectionStats::default();
    let mut buf = vec![0u8; MAX_UDP_PAYLOAD + 1];
    let mut max_delay_ns = 0i64;
    // What is left of each targeted loss in this direction.
    let mut drops_left: Vec<u64> = config.drop_lengths.iter().map(|d| d.count).collect();
    while !should_stop() {
        let (n, from) = match socket.recv_from(&mut buf) {
            Ok(r) => r,
            Err(e) if transient(&e) => continue,
            // The remote side's port is closed (an ICMP error from an earlier send): it may
            // come up later.
            Err(e) if e.kind() == ErrorKind::ConnectionRefused => continue,
            Err(source) => {
                return Err(NetemError::Io {
                    what: match side {
                        Side::LocalToRemote => "receiving on --listen",
                        Side::RemoteToLocal => "receiving from --forward",
                    },
                    source,
                });
            }
        };
        let now_ns = clock();
        match side {
            Side::LocalToRemote => {
                if *peer.get_or_init(|| from) != from {
                    stats.foreign += 1;
                    continue;
                }
            }
            Side::RemoteToLocal => {
                if from != config.forward {
                    stats.foreign += 1;
                    continue;
                }
                if peer.get().is_none() {
                    stats.no_peer += 1;
                    continue;
                }
            }
        }
        stats.received += 1;
        if config.outages.iter().any(|o| o.cuts(side, now_ns)) {
            stats.outage += 1;
            continue;
        }
        if let Some(left) = config
            .drop_lengths
            .iter()
            .zip(drops_left.iter_mut())
            .find(|(d, left)| **left > 0 && d.applies(side, n))
            .map(|(_, left)| left)
        {
            *left -= 1;
            stats.dropped_by_length += 1;
            continue;
        }
        if n > config.max_datagram_len {
            stats.oversize += 1;
            continue;
        }
        let outcome = link.send_detailed(now_ns);
        max_delay_ns = max_delay_ns.max(outcome.delay_ns);
        let Some(due_ns) = outcome.arrival_ns else {
            stats.lost += 1;
            continue;
        };
        let queued = pipe.lock().push(due_ns, &buf[..n]);
        if queued {
            pipe.wake.notify_one();
        }
    }
    let l = link.stats();
    stats.held = l.held;
    stats.reordered = l.reordered;
    stats.max_model_delay_ms = max_delay_ns as f64 / 1e6;
    Ok(stats)
}

fn send_loop(
    side: Side,
    socket: &UdpSocket,
    pipe: &Pipe,
    peer: &OnceLock<SocketAddr>,
    config: &NetemConfig,
    clock: &dyn Fn() -> i64,
    should_stop: &dyn Fn() -> bool,
) -> Result<DirectionStats, NetemError> {
    let mut stats = DirectionStats::default();
    let mut buf = vec![0u8; config.max_datagram_len];
    // Lateness in ns, 1 ns … 60 s, 3 significant digits; allocated before the loop.
    let mut lateness = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)
        .map_err(|e| NetemError::Size(format!("lateness histogram: {e}")))?;
    'run: loop {
        let (n, due_ns) = {
            let mut q = pipe.lock();
            loop {
                if should_stop() {
                    break 'run;
                }
                let now_ns = clock();
                match q.next_due() {
                    Some(due) if due <= now_ns => match q.pop_into(&mut buf) {
                        Some(n) => break (n, due),
                        None => continue,
                    },
                    next => {
                        let wait = next.map_or(POLL, |due| {
                            Duration::from_nanos(u64::try_from(due - now_ns).unwrap_or(0)).min(POLL)
                        });
                        q = pipe
                            .wake
                            .wait_timeout(q, wait)
                            .unwrap_or_else(|e| e.into_inner())
                            .0;
                    }
                }
            }
        };
        let sent = match side {
            Side::LocalToRemote => socket.send(&buf[..n]),
            Side::RemoteToLocal => match peer.get() {
                Some(p) => socket.send_to(&buf[..n], p),
                None => Err(io::Error::new(ErrorKind::NotConnected, "no local peer")),
            },
        };
        lateness.saturating_record(u64::try_from(clock() - due_ns).unwrap_or(0).max(1));
        match sent {
            Ok(_) => stats.forwarded += 1,
            Err(_) => stats.send_errors += 1,
        }
    }
    if !lateness.is_empty() {
        stats.lateness_us_p50 = lateness.value_at_quantile(0.5) as f64 / 1e3;
        stats.lateness_us_p99 = lateness.value_at_quantile(0.99) as f64 / 1e3;
        stats.lateness_us_max = lateness.max() as f64 / 1e3;
    }
    Ok(stats)
}

/// `yonder netem` command-line arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct NetemArgs {
    /// Address the local side sends to (e.g. 127.0.0.1:7000).
    #[arg(long)]
    pub listen: SocketAddr,
    /// Address of the remote side (e.g. 127.0.0.1:7001).
    #[arg(long)]
    pub forward: SocketAddr,
    /// Scenario file: the delay models of its [link.local-to-remote] and
    /// [link.remote-to-local] tables, and its seed.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Local→remote model as inline TOML: a delay model such as
    /// '{ kind = "constant", delay-ms = 50 }', or a whole link table such as
    /// '{ model = { kind = "profile", profile = "same-domain" }, loss = 0.1, delivery = "reorder" }'.
    /// Overrides the scenario's.
    #[arg(long, value_name = "TOML")]
    pub lr_model: Option<String>,
    /// Remote→local model, as for --lr-model.
    #[arg(long, value_name = "TOML")]
    pub rl_model: Option<String>,
    /// Seed of the delay and loss draws (default: the scenario's, else 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Datagrams each direction may hold at once.
    #[arg(long, default_value_t = 4096)]
    pub queue: usize,
    /// Longest datagram passed on (bytes).
    #[arg(long, default_value_t = 2048)]
    pub max_datagram: usize,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Write the final counters here as JSON.
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Drop everything in a window of emulator time: START:DURATION[:both|lr|rl] (s).
    /// Repeat for several (a flapping link).
    #[arg(long, value_name = "START:DURATION[:DIR]")]
    pub outage: Vec<Outage>,
    /// Drop the first COUNT datagrams of exactly LEN bytes (one kind of message of the link:
    /// a stop is 64 bytes): LEN:COUNT[:both|lr|rl]. Repeat for several.
    #[arg(long, value_name = "LEN:COUNT[:DIR]")]
    pub drop_length: Vec<DropLength>,
}

/// Parses an inline TOML link description given to `flag`: either a whole link table (it has a
/// `model` key) or just a delay model (then no loss, no bursts, in order). Errors name the flag
/// and the field.
pub fn parse_inline_link(flag: &str, text: &str) -> anyhow::Result<LinkSpec> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Wrap<T> {
        v: T,
    }
    let doc = format!("v = {text}");
    let value: toml::Table = toml::from_str(&doc).map_err(|e| {
        anyhow::anyhow!("{flag}: not an inline TOML table ({e}); e.g. '{{ kind = \"constant\", delay-ms = 50 }}'")
    })?;
    let is_link = matches!(value.get("v"), Some(toml::Value::Table(t)) if t.contains_key("model"));
    let spec = if is_link {
        toml::from_str::<Wrap<LinkSpec>>(&doc)
            .map(|w| w.v)
            .map_err(|e| anyhow::anyhow!("{flag}: {}", e.message()))?
    } else {
        let model = toml::from_str::<Wrap<DelayModelSpec>>(&doc)
            .map(|w| w.v)
            .map_err(|e| anyhow::anyhow!("{flag}: {}", e.message()))?;
        LinkSpec {
            model,
            bursts: Vec::new(),
            loss: 0.0,
            delivery: Delivery::InOrder,
        }
    };
    let mut v = Violations::new();
    spec.validate(flag, &mut v);
    v.into_result()
        .map_err(|v| anyhow::anyhow!("invalid link model:\n{v}"))?;
    Ok(spec)
}

/// The configuration `args` describe: models from the scenario, overridden by the inline ones;
/// a direction named by neither is an ideal link.
pub fn config_from_args(args: &NetemArgs) -> anyhow::Result<NetemConfig> {
    let (mut lr, mut rl, mut seed) = (LinkSpec::ideal(), LinkSpec::ideal(), 0);
    if let Some(path) = &args.scenario {
        let s = crate::scenario_io::load_scenario(path)?;
        lr = s.file.link.local_to_remote.clone();
        rl = s.file.link.remote_to_local.clone();
        seed = s.file.seed;
    } else if args.lr_model.is_none() && args.rl_model.is_none() {
        bail!(
            "give --scenario FILE, or --lr-model and/or --rl-model (e.g. '{{ kind = \"constant\", delay-ms = 50 }}')"
        );
    }
    if let Some(t) = &args.lr_model {
        lr = parse_inline_link("--lr-model", t)?;
    }
    if let Some(t) = &args.rl_model {
        rl = parse_inline_link("--rl-model", t)?;
    }
    let mut c = NetemConfig::new(args.listen, args.forward, lr, rl, args.seed.unwrap_or(seed));
    c.queue_capacity = args.queue;
    c.max_datagram_len = args.max_datagram;
    c.outages = args.outage.clone();
    c.drop_lengths = args.drop_length.clone();
    Ok(c)
}

/// `yonder netem`: runs until Ctrl-C / SIGTERM (or `--duration-s`), then prints the counters.
pub fn run(args: &NetemArgs) -> anyhow::Result<()> {
    let config = config_from_args(args)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("cannot install the Ctrl-C handler")?;
    }
    let describe = |s: &LinkSpec| serde_json::to_string(s).unwrap_or_else(|_| format!("{s:?}"));
    crate::outln!(
        "netem: {} -> {} seed {}\n  local->remote: {}\n  remote->local: {}",
        config.listen,
        config.forward,
        config.seed,
        describe(&config.local_to_remote),
        describe(&config.remote_to_local)
    );
    let netem = Netem::bind(config)?;
    if let Some(d) = args.duration_s {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration-s {d}: must be a positive number of seconds");
        }
        let stop = Arc::clone(&stop);
        thread::spawn(move || {
            thread::sleep(Duration::from_secs_f64(d));
            stop.store(true, Ordering::Relaxed);
        });
    }
    let stats = netem.run(&stop)?;
    crate::output::write(crate::output::Stream::Stdout, format_args!("{stats}"));
    if let Some(path) = &args.stats_json {
        let json = serde_json::to_string_pretty(&stats)?;
        std::fs::write(path, json + "\n")
            .with_context(|| format!("{}: cannot write the stats", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop::delay::Profile;
    use teleop::stats::quantile;

    const MS: i64 = 1_000_000;

    fn loopback() -> SocketAddr {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 0)
    }

    /// The probe's rig, unwrapped for tests.
    struct Rig;
    impl Rig {
        fn start(
            lr: LinkSpec,
            rl: LinkSpec,
            seed: u64,
            tweak: impl FnOnce(&mut NetemConfig),
        ) -> probe::Rig {
            probe::Rig::start(lr, rl, seed, tweak).unwrap()
        }
    }

    fn local_socket() -> UdpSocket {
        let s = UdpSocket::bind(loopback()).unwrap();
        s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        s
    }

    /// True when nothing waits in the kernel's receive queue of the UDP socket bound to
    /// `port` on loopback: the emulator has read every datagram sent to it so far.
    fn receive_queue_empty(port: u16) -> bool {
        let table = std::fs::read_to_string("/proc/net/udp").unwrap();
        let local = format!("0100007F:{port:04X}");
        table.lines().skip(1).any(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            f.get(1) == Some(&local.as_str())
                && f.get(4).and_then(|q| q.split(':').nth(1)) == Some("00000000")
        })
    }

    fn same_domain(delivery: Delivery) -> LinkSpec {
        LinkSpec {
            delivery,
            ..LinkSpec::profile(Profile::SameDomain)
        }
    }

    /// The emulator reproduces its model over real loopback UDP: each datagram's one-way delay
    /// equals its twin's (a `Link` with the same spec and seed fed the same send times), never
    /// less, plus what the machine's scheduling adds. That addition is bounded from this run's
    /// own measurements, not by a fixed margin: the emulator's own lateness (its histogram's
    /// maximum) plus twice the slowest direct hop (the same datagram sent straight to the
    /// receiver right after it, for the hop into the emulator and the hop out). A datagram
    /// beyond that waited for a hop slower than any seen on the direct path (the emulator's
    /// receive thread is not the test's); at most 1 % may. The accuracy itself, and the shape
    /// of the distribution, are `yonder-bench netem`'s.
    fn distribution_case(spec: LinkSpec, spacing_ns: i64, seed: u64) {
        let _cpu = crate::test_support::CPU_HEAVY_TEST.lock();
        let delivery = spec.delivery;
        let rig = Rig::start(spec.clone(), LinkSpec::ideal(), seed, |_| {});
        let n = 2000;
        let run = probe::run_probe(&rig, n, spacing_ns, Duration::from_millis(1200)).unwrap();
        let stats = rig.finish().unwrap();
        let got = &run.got;
        assert_eq!(got.len(), n, "loopback lost datagrams: {stats}");
        assert_eq!(run.direct_ms.len(), n, "loopback lost direct datagrams");
        let a = probe::compare_with_twin(&spec, seed, &run.sends, got).unwrap();
        let lateness_max_ms = stats.local_to_remote.lateness_us_max / 1e3;
        let direct_max_ms = run.direct_ms.iter().copied().fold(0.0, f64::max);
        let bound_ms = lateness_max_ms + 2.0 * direct_max_ms;
        let beyond = a.diff_ms.iter().filter(|d| **d > bound_ms).count();
        eprintln!(
            "netem {delivery:?} over {n} datagrams: measured − model p50 {:.3} ms, p99 {:.3} ms, \
             max {:.3} ms, min {:.3} ms; emulator lateness max {lateness_max_ms:.3} ms, direct \
             path max {direct_max_ms:.3} ms: {beyond} beyond {bound_ms:.3} ms",
            quantile(&mut a.diff_ms.clone(), 0.5),
            quantile(&mut a.diff_ms.clone(), 0.99),
            a.diff_ms[n - 1],
            a.diff_ms[0],
        );
        // Never early: the emulator stamps a datagram when it receives it, after it was sent.
        assert!(
            a.diff_ms[0] > -0.05,
            "a datagram left early: {} ms",
            a.diff_ms[0]
        );
        assert!(
            beyond * 100 <= n,
            "{beyond} of {n} datagrams later than the emulator's lateness max \
             {lateness_max_ms:.3} ms + 2 × the direct path's max {direct_max_ms:.3} ms"
        );
        assert_eq!(stats.local_to_remote.forwarded, n as u64);
        let order_breaks = got.windows(2).filter(|w| w[1].0 < w[0].0).count();
        match delivery {
            Delivery::InOrder => {
                assert_eq!(order_breaks, 0, "in-order link overtook");
                assert!(stats.local_to_remote.held > 100, "no bunching: {stats}");
            }
            Delivery::Reorder => {
                assert!(
                    order_breaks > 10,
                    "reorder link delivered {order_breaks} out of order"
                );
                assert!(stats.local_to_remote.reordered > 10);
            }
        }
    }

    /// The same-domain profile (clipped at its 0.89 s max), reordering so that every raw draw
    /// is observable, at 2000 datagrams/s.
    #[test]
    fn netem_reorder_same_domain_matches_twin_model_per_datagram() {
        distribution_case(same_domain(Delivery::Reorder), MS / 2, 17);
    }

    /// In order, the same-domain fit clipped at 20 ms, at 500 datagrams/s. The clip keeps
    /// bunches to ≤ 10 datagrams: the emulator sends a bunch back to back (≈ 30 µs per
    /// datagram here, debug build), and with the full 0.89 s tail at this rate a bunch of
    /// ~450 would take >10 ms to leave and overflow the receiver's socket buffer, which
    /// measures the VM's UDP throughput, not the model.
    #[test]
    fn netem_in_order_same_domain_matches_twin_model_and_never_overtakes() {
        let mut fit = Profile::SameDomain.lognormal(false);
        fit.max_ms = Some(20.0);
        let spec = LinkSpec {
            model: DelayModelSpec::LogNormal {
                min_ms: fit.min_ms,
                mu: fit.mu,
                sigma: fit.sigma,
                max_ms: fit.max_ms,
            },
            ..LinkSpec::ideal()
        };
        distribution_case(spec, 2 * MS, 18);
    }

    /// Loss 0.2: about a fifth of the datagrams are missing, exactly the ones the twin loses.
    #[test]
    fn netem_loss_drops_the_twin_models_datagrams() {
        let _cpu = crate::test_support::CPU_HEAVY_TEST.lock();
        let spec = LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: 2.0 },
            loss: 0.2,
            ..LinkSpec::ideal()
        };
        let seed = 5;
        let rig = Rig::start(spec.clone(), LinkSpec::ideal(), seed, |_| {});
        let n = 2000;
        let probe::ProbeRun { sends, got, .. } =
            probe::run_probe(&rig, n, MS / 4, Duration::from_millis(300)).unwrap();
        let stats = rig.finish().unwrap();
        let missing = n - got.len();
        eprintln!("netem loss 0.2: {missing} of {n} missing ({stats})");
        assert!((320..=480).contains(&missing), "{missing} missing");
        let mut twin = Link::new(&spec, stream_seed(seed, LOCAL_TO_REMOTE_STREAM));
        let mut expected: Vec<u64> = (0..n as u64)
            .filter(|k| twin.send(sends[*k as usize]).is_some())
            .collect();
        let mut received: Vec<u64> = got.iter().map(|(k, _)| *k).collect();
        expected.sort_unstable();
        received.sort_unstable();
        assert_eq!(received, expected);
        assert_eq!(stats.local_to_remote.lost, missing as u64);
        assert_eq!(stats.local_to_remote.received, n as u64);
    }

    /// Replies go back to the first sender with the remote→local model; other senders to
    /// --listen are dropped and counted.
    #[test]
    fn netem_replies_return_to_first_peer_with_their_own_model() {
        let lr = LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: 10.0 },
            ..LinkSpec::ideal()
        };
        let rl = LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: 30.0 },
            ..LinkSpec::ideal()
        };
        let rig = Rig::start(lr, rl, 1, |_| {});
        let remote = rig.remote.try_clone().unwrap();
        let echo = thread::spawn(move || {
            let mut buf = [0u8; 64];
            let mut n = 0;
            let deadline = Instant::now() + Duration::from_secs(10);
            while n < 20 && Instant::now() < deadline {
                if let Ok((len, from)) = remote.recv_from(&mut buf) {
                    remote.send_to(&buf[..len], from).unwrap();
                    n += 1;
                }
            }
        });
        let local = local_socket();
        local
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        let intruder = local_socket();
        let mut rtts = Vec::new();
        for k in 0..20u8 {
            let t = Instant::now();
            local.send_to(&[k; 8], rig.listen).unwrap();
            if k == 0 {
                intruder.send_to(b"not the peer", rig.listen).unwrap();
            }
            let mut buf = [0u8; 64];
            let (len, from) = local.recv_from(&mut buf).unwrap();
            rtts.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!((len, &buf[..len], from), (8, &[k; 8][..], rig.listen));
        }
        echo.join().unwrap();
        let mut buf = [0u8; 64];
        assert!(
            intruder.recv_from(&mut buf).is_err(),
            "the intruder got nothing"
        );
        let stats = rig.finish().unwrap();
        rtts.sort_by(f64::total_cmp);
        // Each way has its own model: never faster than 10 + 30 ms (how much slower is the
        // machine's scheduling, a benchmark's matter).
        assert!(rtts[0] >= 40.0, "rtt {} ms < 10 + 30", rtts[0]);
        assert_eq!(stats.local_to_remote.foreign, 1);
        assert_eq!(stats.local_to_remote.forwarded, 20);
        assert_eq!(stats.remote_to_local.forwarded, 20);
        assert_eq!(
            stats.local_peer,
            Some(local.local_addr().unwrap().to_string())
        );
    }

    #[test]
    fn netem_full_queue_and_oversize_datagrams_dropped_and_counted() {
        // A minute of delay: nothing is due before the test ends, however slow the machine.
        let lr = LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: 60_000.0 },
            ..LinkSpec::ideal()
        };
        let rig = Rig::start(lr, LinkSpec::ideal(), 1, |c| {
            c.queue_capacity = 10;
            c.max_datagram_len = 100;
        });
        let local = local_socket();
        for _ in 0..50 {
            local.send_to(&[1u8; 20], rig.listen).unwrap();
        }
        local.send_to(&[2u8; 101], rig.listen).unwrap();
        // The emulator has read them all when its socket's receive queue is empty.
        let t0 = Instant::now();
        while !receive_queue_empty(rig.listen.port()) {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the emulator never read its socket"
            );
            thread::sleep(Duration::from_millis(5));
        }
        let stats = rig.finish().unwrap();
        let d = &stats.local_to_remote;
        assert_eq!((d.received, d.oversize, d.queue_full), (51, 1, 40));
        assert_eq!(d.max_queue_depth, 10);
        assert_eq!(
            d.undelivered_at_exit, 10,
            "stopped before their minute was up"
        );
        assert_eq!(d.forwarded, 0);
    }

    #[test]
    fn netem_stop_flag_ends_run_promptly() {
        let rig = Rig::start(LinkSpec::ideal(), LinkSpec::ideal(), 0, |_| {});
        thread::sleep(Duration::from_millis(30));
        let t = Instant::now();
        let stats = rig.finish().unwrap();
        assert!(
            t.elapsed() < Duration::from_millis(500),
            "{:?}",
            t.elapsed()
        );
        assert_eq!(stats.local_peer, None);
        assert_eq!(stats.local_to_remote.received, 0);
    }

    #[test]
    fn netem_bind_rejects_invalid_model_and_sizes() {
        let bad = LinkSpec {
            loss: 1.5,
            ..LinkSpec::ideal()
        };
        let e = Netem::bind(NetemConfig::new(
            loopback(),
            loopback(),
            bad,
            LinkSpec::ideal(),
            0,
        ))
        .unwrap_err();
        assert!(e.to_string().contains("local-to-remote.loss = 1.5"), "{e}");
        let mut c = NetemConfig::new(
            loopback(),
            loopback(),
            LinkSpec::ideal(),
            LinkSpec::ideal(),
            0,
        );
        c.queue_capacity = 0;
        assert!(matches!(Netem::bind(c), Err(NetemError::Size(_))));
    }

    #[test]
    fn inline_model_parses_delay_model_or_whole_link() {
        let s = parse_inline_link("--lr-model", r#"{ kind = "constant", delay-ms = 50 }"#).unwrap();
        assert_eq!(s.model, DelayModelSpec::Constant { delay_ms: 50.0 });
        assert_eq!((s.loss, s.delivery), (0.0, Delivery::InOrder));
        let s = parse_inline_link(
            "--rl-model",
            r#"{ model = { kind = "profile", profile = "same-domain" }, loss = 0.1, delivery = "reorder" }"#,
        )
        .unwrap();
        assert_eq!(s.loss, 0.1);
        assert_eq!(s.delivery, Delivery::Reorder);
        let e = parse_inline_link("--lr-model", r#"{ model = { kind = "none" }, loss = 2.0 }"#)
            .unwrap_err();
        assert!(e.to_string().contains("--lr-model.loss = 2"), "{e}");
        let e =
            parse_inline_link("--lr-model", r#"{ kind = "constant", delay-ms = -1 }"#).unwrap_err();
        assert!(
            e.to_string().contains("--lr-model.model.delay-ms = -1"),
            "{e}"
        );
        let e = parse_inline_link("--lr-model", r#"{ kind = "warp" }"#).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("--lr-model: unknown variant `warp`"),
            "{e}"
        );
        let e = parse_inline_link("--lr-model", "50ms").unwrap_err();
        assert!(e.to_string().contains("not an inline TOML table"), "{e}");
    }

    fn args(scenario: Option<&str>, lr: Option<&str>) -> NetemArgs {
        NetemArgs {
            listen: "127.0.0.1:7000".parse().unwrap(),
            forward: "127.0.0.1:7001".parse().unwrap(),
            scenario: scenario
                .map(|s| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(s)),
            lr_model: lr.map(String::from),
            rl_model: None,
            seed: None,
            queue: 64,
            max_datagram: 512,
            duration_s: None,
            stats_json: None,
            outage: Vec::new(),
            drop_length: Vec::new(),
        }
    }

    #[test]
    fn drop_length_parses_and_names_what_is_wrong() {
        let d: DropLength = "64:1:lr".parse().unwrap();
        assert_eq!(
            (d.len, d.count, d.direction),
            (64, 1, OutageDirection::LocalToRemote)
        );
        assert_eq!(
            "64:2".parse::<DropLength>().unwrap().direction,
            OutageDirection::Both
        );
        assert!(
            "64".parse::<DropLength>()
                .unwrap_err()
                .contains("LEN:COUNT")
        );
        assert!("x:1".parse::<DropLength>().unwrap_err().contains("length"));
        assert!(
            "64:1:up"
                .parse::<DropLength>()
                .unwrap_err()
                .contains("direction")
        );
        assert!(d.applies(Side::LocalToRemote, 64));
        assert!(!d.applies(Side::RemoteToLocal, 64));
        assert!(!d.applies(Side::LocalToRemote, 65));
    }

    #[test]
    fn config_from_scenario_takes_its_links_and_seed_inline_overrides() {
        let c = config_from_args(&args(Some("scenarios/sine.toml"), None)).unwrap();
        assert_eq!(c.seed, 3);
        assert_eq!(c.local_to_remote.bursts.len(), 1);
        assert_eq!(c.remote_to_local.bursts.len(), 0);
        assert_eq!(c.queue_capacity, 64);
        let c = config_from_args(&args(
            Some("scenarios/sine.toml"),
            Some(r#"{ kind = "constant", delay-ms = 5 }"#),
        ))
        .unwrap();
        assert_eq!(
            c.local_to_remote.model,
            DelayModelSpec::Constant { delay_ms: 5.0 }
        );
        assert_eq!(
            c.remote_to_local.model,
            DelayModelSpec::Profile {
                profile: Profile::SameDomain,
                clip_to_max: true
            }
        );
        let e = config_from_args(&args(None, None)).unwrap_err();
        assert!(e.to_string().contains("--scenario FILE"), "{e}");
        let e = config_from_args(&args(Some("scenarios/none.toml"), None)).unwrap_err();
        assert!(e.to_string().contains("none.toml"), "{e}");
        let c = config_from_args(&args(None, Some(r#"{ kind = "none" }"#))).unwrap();
        assert_eq!(c.remote_to_local, LinkSpec::ideal());
    }

    #[test]
    fn stats_json_uses_kebab_case_keys() {
        let j = serde_json::to_value(NetemStats::default()).unwrap();
        assert!(j["local-to-remote"]["queue-full"].is_u64());
        assert!(j["remote-to-local"]["lateness-us-p99"].is_f64());
    }
}
