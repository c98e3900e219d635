//! A flood of junk at the gateway while the operator drives `thesis-sim` through it: about
//! 100 000 datagrams per second for 15 s, from 256 sockets on 16 loopback addresses (random
//! bytes of every length, well-formed transport datagrams sealed with keys of no session, and
//! handshakes made for another robot's key). The operator's commands still run, its
//! clock-sync round trips stay within their range before the flood, every junk datagram the
//! gateway read is counted as dropped (by reason) without any of them reaching the
//! cryptography, the kernel's own drops are counted too, and the gateway's memory stays flat.

#![allow(clippy::unwrap_used)]

mod common;

use common::repo;
use common::stack::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use services::clock::monotonic_ns;
use services::link::fuzz::fuzz_key;
use services::link::handshake::TransportKeys;
use services::link::handshake::{InitPayload, Initiator};
use services::link::session::Session;
use services::link::wire::{self, Direction, Message};
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::net::UdpSocket;
use std::time::{Duration, Instant};
use teleop::stats::quantile;

/// The operator issues for this long (s).
const RUN_S: f64 = 28.0;
/// The flood starts this long after the operator (s): the time before it is the baseline.
const FLOOD_FROM_S: f64 = 9.0;
/// And lasts this long (s).
const FLOOD_S: f64 = 15.0;
/// Junk datagrams per second, all sender threads together.
const FLOOD_RATE: f64 = 100_000.0;
/// Sender threads, so that the rate does not hang on one thread being scheduled.
const SENDERS: usize = 2;
/// Source sockets (four times the gateway's table of 64 addresses, so that every source is
/// forgotten before it comes back), on 127.0.0.2 … 127.0.0.17.
const SOURCES: usize = 256;
/// The operator's clock-sync pings (ms): the round-trip samples.
const PING_MS: u64 = 100;
/// The gateway's SCHED_FIFO priority here, below control's 80 and the plant's 70 (which the
/// stack fixture sets for the same reason). The gateway needs about a quarter of a core for
/// this flood in a debug build; as SCHED_OTHER on a 2-core machine with other builds running it
/// was often given less, and the operator's datagrams then waited behind tens to hundreds of ms
/// of junk (none lost: the receive buffer holds them). The flood threads and the operator stay
/// SCHED_OTHER.
const GATEWAY_PRIORITY: u8 = 60;
/// The seed of the junk.
const SEED: u64 = 0xF100D;

/// Allowed growth of the round trip's median and 90th percentile during the flood over the
/// baseline's (ms). Loopback round trips take about 2 ms here (the operator polls every 2 ms).
/// A starved operator loses its datagrams, and a gateway that cannot keep up keeps them behind
/// a deep socket queue for tens of ms: both far above this. The tail (p99, max) is printed,
/// not asserted: on a loaded 2-core VM the host stalls every process for up to a few hundred
/// ms now and then, flood or not (the baseline's p99 reached 90 ms in some runs).
const RTT_MARGIN_MS: f64 = 5.0;
/// Allowed growth of the gateway's resident memory from just before the flood to its end.
const RSS_GROWTH_KB: u64 = 256;

/// `n` junk datagrams: half random bytes of random length (0–600: too short, bad magic, too
/// long), the rest well-formed transport datagrams of every operator message kind sealed
/// under keys of no session at the gateway (random session indices), and handshakes made for
/// another robot's key. None of them should cost the gateway a decryption or a public-key
/// operation.
fn junk(n: usize, rng: &mut Pcg64Mcg) -> Vec<Vec<u8>> {
    let mut out = Vec::with_capacity(n);
    let mut buf = [0u8; wire::MAX_DATAGRAM_LEN];
    for i in 0..n {
        if i % 2 == 0 {
            let len = rng.random_range(0..=600);
            out.push((0..len).map(|_| rng.random::<u8>()).collect());
        } else if i % 10 == 1 {
            let mut init = [0u8; wire::INIT_LEN];
            let payload = InitPayload {
                timestamp_ns: rng.random(),
                run_id: rng.random(),
            };
            Initiator::start(
                &fuzz_key(rng.random()),
                &fuzz_key(0x55).public(),
                None,
                payload,
                rng.random(),
                None,
                None,
                &mut init,
            )
            .unwrap();
            out.push(init.to_vec());
        } else {
            let keys = TransportKeys {
                local_to_remote: rng.random(),
                remote_to_local: rng.random(),
            };
            let mut tx = Session::new(
                &keys,
                Direction::LocalToRemote,
                1,
                rng.random(),
                0,
                i64::MAX,
            );
            let msg = match i % 6 {
                1 => Message::Command(wire::Command {
                    index: rng.random_range(0..1000),
                    after_stop: 0,
                    epoch: rng.random_range(0..4),
                    v_cm_s: 30.0,
                    omega_rad_s: 0.0,
                    issue_ns: 0,
                }),
                3 => Message::Ping(wire::Ping {
                    t1_ns: rng.random_range(0..i64::MAX),
                }),
                _ => Message::Stop(wire::Stop {
                    epoch: 0,
                    stop_id: 1,
                }),
            };
            let n = tx.seal(&msg, 0, 0, &mut buf).unwrap();
            out.push(buf[..n].to_vec());
        }
    }
    out
}

/// What one sender thread did.
#[derive(Debug, Default, Clone, Copy)]
struct Sent {
    ok: u64,
    failed: u64,
    first_ns: i64,
    last_ns: i64,
    /// The thread's CPU time (user + system, s).
    cpu_s: f64,
}

/// Datagrams per `sendmmsg` call, all from one source socket.
const SEND_BATCH: usize = 16;

/// Sends `datagrams` on the connected `socket` in one `sendmmsg` call; returns how many the
/// kernel took. One call instead of one per datagram keeps the flood's own CPU cost down on
/// the 2 cores it shares with the stack.
fn send_batch(socket: &UdpSocket, datagrams: &[&[u8]]) -> usize {
    assert!(datagrams.len() <= SEND_BATCH);
    // SAFETY: all-zero is a valid iovec and mmsghdr (null pointers, zero lengths).
    let mut iov: [libc::iovec; SEND_BATCH] = unsafe { std::mem::zeroed() };
    // SAFETY: as above.
    let mut msgs: [libc::mmsghdr; SEND_BATCH] = unsafe { std::mem::zeroed() };
    for (i, d) in datagrams.iter().enumerate() {
        iov[i] = libc::iovec {
            iov_base: d.as_ptr() as *mut libc::c_void,
            iov_len: d.len(),
        };
        msgs[i].msg_hdr.msg_iov = &mut iov[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
    }
    // SAFETY: the headers point at `iov`, which points at `datagrams`; all outlive the call,
    // and the kernel only reads them. The socket is connected, so no address is needed.
    let n = unsafe {
        libc::sendmmsg(
            std::os::fd::AsRawFd::as_raw_fd(socket),
            msgs.as_mut_ptr(),
            datagrams.len() as libc::c_uint,
            0,
        )
    };
    usize::try_from(n).unwrap_or(0)
}

/// The calling thread's CPU time (user + system, s).
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` outlives the call.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Sends `pool` round robin, a batch per socket, from `sockets` (connected to the gateway) at
/// `rate` per second from `from` for `FLOOD_S` seconds.
fn flood(sockets: &[UdpSocket], pool: &[Vec<u8>], rate: f64, from: Instant) -> Sent {
    std::thread::sleep(from.saturating_duration_since(Instant::now()));
    let t0 = Instant::now();
    let cpu0 = thread_cpu_s();
    let mut s = Sent {
        first_ns: monotonic_ns(),
        ..Sent::default()
    };
    let (mut k, mut sock) = (0usize, 0usize);
    let mut batch: Vec<&[u8]> = Vec::with_capacity(SEND_BATCH);
    loop {
        let elapsed = t0.elapsed().as_secs_f64();
        if elapsed >= FLOOD_S {
            break;
        }
        let due = (elapsed * rate) as u64;
        if s.ok + s.failed >= due {
            std::thread::sleep(Duration::from_micros(200));
            continue;
        }
        // At most a millisecond's worth before looking at the clock again.
        let mut left = (due - s.ok - s.failed).min((rate / 1000.0) as u64 + 1) as usize;
        while left > 0 {
            batch.clear();
            for _ in 0..left.min(SEND_BATCH) {
                batch.push(&pool[k % pool.len()]);
                k += 1;
            }
            let n = send_batch(&sockets[sock % sockets.len()], &batch);
            s.ok += n as u64;
            s.failed += (batch.len() - n) as u64;
            left -= batch.len();
            sock += 1;
        }
    }
    s.last_ns = monotonic_ns();
    s.cpu_s = thread_cpu_s() - cpu0;
    s
}

/// The kernel's drop count of the UDP socket bound to 127.0.0.1:`port` (`/proc/net/udp`, last
/// column: datagrams it discarded, e.g. because the receive buffer was full).
fn kernel_drops(port: u16) -> u64 {
    let table = std::fs::read_to_string("/proc/net/udp").unwrap();
    let local = format!("0100007F:{port:04X}");
    table
        .lines()
        .find(|l| l.split_whitespace().nth(1) == Some(local.as_str()))
        .and_then(|l| l.split_whitespace().last())
        .map(|d| d.parse().unwrap())
        .unwrap_or_else(|| panic!("no socket {local} in /proc/net/udp:\n{table}"))
}

/// The gateway's counters, its resident memory and the link's drops by reason.
#[derive(Debug, Clone)]
struct Snapshot {
    accepted: u64,
    dropped: u64,
    rss_kb: u64,
    by_reason: std::collections::BTreeMap<String, u64>,
    /// The gateway's CPU time so far (user + system, s).
    cpu_s: f64,
    at: Instant,
}

fn snapshot(stack: &Stack) -> Snapshot {
    let s = stack.stats();
    let g = service(&s, "gateway");
    let d = &s["link"]["dropped_by_reason"];
    let pid = g["pid"].as_u64().unwrap();
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // After the command name in parentheses: state is field 3, utime and stime 14 and 15.
    let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    // SAFETY: sysconf only reads a constant.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let ticks: u64 = fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap();
    Snapshot {
        cpu_s: ticks as f64 / hz,
        at: Instant::now(),
        accepted: g["counters"]["rx_accepted"].as_u64().unwrap(),
        dropped: g["counters"]["rx_dropped"].as_u64().unwrap(),
        rss_kb: g["rss_kb"].as_u64().unwrap(),
        by_reason: d
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
            .collect(),
    }
}

/// The last `n` bytes of `text` (at a character boundary).
fn tail(text: &str, n: usize) -> &str {
    let mut at = text.len().saturating_sub(n);
    while !text.is_char_boundary(at) {
        at += 1;
    }
    &text[at..]
}

fn ms(ns: i64) -> f64 {
    ns as f64 / 1e6
}

#[test]
fn junk_flood_operator_traffic_gets_through_junk_counted_memory_flat() {
    let (stack, _, gateway) = Stack::start_with_gateway(
        "flood",
        &format!("[gateway.rt]\npolicy = \"fifo\"\npriority = {GATEWAY_PRIORITY}\n"),
    );
    let port = gateway.port();
    let mut rng = Pcg64Mcg::seed_from_u64(SEED);
    let pool = junk(4096, &mut rng);
    let sockets: Vec<UdpSocket> = (0..SOURCES)
        .map(|i| {
            let s = UdpSocket::bind(format!("127.0.0.{}:0", 2 + i % 16)).unwrap();
            s.connect(gateway).unwrap();
            s
        })
        .collect();
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        RUN_S,
        &format!("ping-period-ms = {PING_MS}\n"),
    );
    let cfg = OperatorConfig::load(&op).unwrap();
    let started = Instant::now();
    let start_ns = monotonic_ns();
    let flood_at = started + Duration::from_secs_f64(FLOOD_FROM_S);
    let (run, sent, before, early, after, kdrops) = std::thread::scope(|s| {
        let senders: Vec<_> = sockets
            .chunks(SOURCES / SENDERS)
            .enumerate()
            .map(|(i, socks)| {
                let pool = &pool[i * pool.len() / SENDERS..(i + 1) * pool.len() / SENDERS];
                s.spawn(move || flood(socks, pool, FLOOD_RATE / SENDERS as f64, flood_at))
            })
            .collect();
        let stack = &stack;
        let observer = s.spawn(move || {
            std::thread::sleep(
                (flood_at - Duration::from_millis(1500)).saturating_duration_since(Instant::now()),
            );
            let kd0 = kernel_drops(port);
            let before = snapshot(stack);
            std::thread::sleep(
                (flood_at + Duration::from_secs(2)).saturating_duration_since(Instant::now()),
            );
            let early = snapshot(stack);
            // The flood's end, then two health periods for the counters to reach stats.
            std::thread::sleep(
                (flood_at + Duration::from_secs_f64(FLOOD_S + 2.5))
                    .saturating_duration_since(Instant::now()),
            );
            let after = snapshot(stack);
            (before, early, after, kernel_drops(port) - kd0)
        });
        let run = services::operator::run_with(&cfg, false, &Shutdown::new()).unwrap();
        let sent: Vec<Sent> = senders.into_iter().map(|h| h.join().unwrap()).collect();
        let (before, early, after, kdrops) = observer.join().unwrap();
        (run, sent, before, early, after, kdrops)
    });
    let junk_sent: u64 = sent.iter().map(|s| s.ok).sum();
    let flood_from = sent.iter().map(|s| s.first_ns).min().unwrap();
    let flood_to = sent.iter().map(|s| s.last_ns).max().unwrap();
    let rate = junk_sent as f64 / ((flood_to - flood_from) as f64 / 1e9);
    println!(
        "flood: {junk_sent} junk datagrams in {:.2} s = {rate:.0}/s from {SOURCES} sockets in {SENDERS} threads \
         ({} send errors, {:.2} s of CPU); the kernel dropped {kdrops} at the gateway's socket",
        (flood_to - flood_from) as f64 / 1e9,
        sent.iter().map(|s| s.failed).sum::<u64>(),
        sent.iter().map(|s| s.cpu_s).sum::<f64>()
    );
    let d = |r: &str| after.by_reason[r] - before.by_reason[r];
    println!(
        "gateway: accepted +{}, dropped +{} ({}); rss {} KiB before, {} KiB 2 s in, {} KiB after",
        after.accepted - before.accepted,
        after.dropped - before.dropped,
        after
            .by_reason
            .keys()
            .filter(|r| d(r) > 0)
            .map(|r| format!("{r} +{}", d(r)))
            .collect::<Vec<_>>()
            .join(", "),
        before.rss_kb,
        early.rss_kb,
        after.rss_kb
    );
    let cpu = after.cpu_s - before.cpu_s;
    println!(
        "gateway CPU: {cpu:.2} s in {:.1} s, {:.2} µs per datagram read",
        (after.at - before.at).as_secs_f64(),
        cpu * 1e6 / (after.accepted + after.dropped - before.accepted - before.dropped) as f64
    );

    // Windows: baseline from 1 s after the start (the session's handshake) to the flood; the
    // flood from its first datagram to its last.
    let baseline = |t: i64| t >= start_ns + 1_000_000_000 && t < flood_from;
    let flooded = |t: i64| t >= flood_from && t <= flood_to;
    let rtts = |w: &dyn Fn(i64) -> bool| -> (usize, Vec<f64>) {
        let pings: Vec<_> = run.pings.iter().filter(|p| w(p.sent_ns)).collect();
        let rtt = pings.iter().filter_map(|p| p.rtt_ns).map(ms).collect();
        (pings.len(), rtt)
    };
    let (base_pings, mut base_rtt) = rtts(&baseline);
    let (flood_pings, mut flood_rtt) = rtts(&flooded);
    let executed = |w: &dyn Fn(i64) -> bool| {
        let c: Vec<_> = run
            .trace
            .commands
            .iter()
            .filter(|c| w(c.issue_ns))
            .collect();
        (c.iter().filter(|c| c.start_ns.is_some()).count(), c.len())
    };
    let (base_exec, base_issued) = executed(&baseline);
    let (flood_exec, flood_issued) = executed(&flooded);
    assert!(
        base_rtt.len() >= 40 && flood_rtt.len() >= 2,
        "pings answered: {} of {base_pings} before, {} of {flood_pings} during the flood",
        base_rtt.len(),
        flood_rtt.len()
    );
    let q = |v: &mut Vec<f64>| [0.5, 0.9, 0.99, 1.0].map(|p| quantile(v, p));
    let (b, f) = (q(&mut base_rtt), q(&mut flood_rtt));
    println!(
        "operator: commands started {base_exec}/{base_issued} before, {flood_exec}/{flood_issued} during the flood \
         ({}/{} in the whole run); pings answered {}/{base_pings} before, {}/{flood_pings} during; \
         round trip p50 / p90 / p99 / max {:.2} / {:.2} / {:.2} / {:.2} ms before, {:.2} / {:.2} / {:.2} / {:.2} ms during",
        run.metrics.commands_executed,
        run.metrics.commands_issued,
        base_rtt.len(),
        flood_rtt.len(),
        b[0],
        b[1],
        b[2],
        b[3],
        f[0],
        f[1],
        f[2],
        f[3]
    );

    // The flood was one.
    assert!(
        rate >= 0.5 * FLOOD_RATE,
        "the flood reached only {rate:.0} datagrams/s"
    );
    // The operator's traffic got through: its commands ran, its pings were answered, ...
    assert!(
        flood_exec * 10 >= flood_issued * 9 && flood_issued >= 30,
        "{flood_exec} of {flood_issued} commands issued during the flood started; notices {:?}; stack:\n{}",
        run.notices,
        tail(&stack.output(), 4000)
    );
    assert!(
        flood_rtt.len() * 10 >= flood_pings * 9,
        "{} of {flood_pings} pings answered during the flood",
        flood_rtt.len()
    );
    // ... within its normal latency.
    for (i, name) in ["p50", "p90"].iter().enumerate() {
        assert!(
            f[i] <= b[i] + RTT_MARGIN_MS,
            "round-trip {name} {:.2} ms during the flood, {:.2} ms before (margin {RTT_MARGIN_MS} ms)",
            f[i],
            b[i]
        );
    }
    // Every junk datagram the gateway read was dropped and counted; what it did not read the
    // kernel dropped, and counted.
    let dropped = after.dropped - before.dropped;
    assert!(
        dropped * 10 >= (junk_sent - kdrops) * 9 && dropped <= junk_sent,
        "the gateway dropped {dropped} of {junk_sent} junk datagrams ({kdrops} dropped by the kernel)"
    );
    // The gateway counted the kernel's drops (SO_RXQ_OVFL) as queue_full.
    assert_eq!(
        d("queue-full"),
        kdrops,
        "queue_full against /proc/net/udp's drops"
    );
    // By reason: every kind of junk was refused before any cryptography (no session has its
    // index, no handshake its mac1), so the flood cost no decryption and no public-key work.
    let by_reason: u64 = after
        .by_reason
        .keys()
        .filter(|r| *r != "queue-full")
        .map(|r| d(r))
        .sum();
    assert_eq!(
        by_reason, dropped,
        "link/state's reasons add up to rx_dropped"
    );
    for costly in [
        "auth-failed",
        "handshake-failed",
        "unknown-peer",
        "rate-limited",
    ] {
        assert_eq!(d(costly), 0, "{costly}: {:?}", after.by_reason);
    }
    assert!(
        d("unknown-session") > 0 && d("bad-mac1") > 0,
        "{:?}",
        after.by_reason
    );
    // Memory stays flat.
    assert!(
        after.rss_kb <= before.rss_kb + RSS_GROWTH_KB,
        "gateway rss grew from {} KiB to {} KiB during the flood",
        before.rss_kb,
        after.rss_kb
    );
    stack.stop();
}
