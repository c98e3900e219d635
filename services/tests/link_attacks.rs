//! Findings 1–3 of issue 12 and revocation, against a real stack with the gateway, as an
//! attacker would try them (loopback, real processes):
//!
//! 1. A copy of every operator datagram, sent from another port just before the original:
//!    the robot's replies stay with the operator, and every command runs.
//! 2. A captured session replayed after SIGKILL of the gateway (restarted by the launcher),
//!    with and without `session-floor-file`: nothing is accepted, nothing reaches a topic, the
//!    link is not up.
//! 3. A flood of random bytes with the operator's own address and port forged (a raw socket,
//!    IP_HDRINCL; root): the operator's every command still runs.
//! 4. An operator removed from `[gateway] operators` loses its session and is refused at its
//!    next handshake.
//!
//! Each was verified to fail on the code before the handshake (the first three as
//! described in the issue; the last had no allow list to remove anyone from).

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::{TempDir, YONDER, repo};
use ipc_types::{CommandKind, OPERATOR_COMMAND_TOPIC};
use services::operator::config::OperatorConfig;
use services::shutdown::Shutdown;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A UDP proxy in front of the gateway: the operator talks to `front`; each of its datagrams
/// can be copied from `thief` first (finding 1) and is recorded (finding 2); the gateway's
/// replies go back to the operator.
struct Proxy {
    front: SocketAddr,
    stop: Arc<AtomicBool>,
    captured: Arc<Mutex<Vec<Vec<u8>>>>,
    /// The operator-side address the proxy forwards from (what the gateway sees).
    pub relay: SocketAddr,
    thief: SocketAddr,
    replies_to_thief: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Proxy {
    fn start(gateway: SocketAddr, race_copies: bool) -> Proxy {
        let front = UdpSocket::bind("127.0.0.1:0").unwrap();
        let relay = UdpSocket::bind("127.0.0.1:0").unwrap();
        let thief = UdpSocket::bind("127.0.0.1:0").unwrap();
        for s in [&front, &relay, &thief] {
            s.set_nonblocking(true).unwrap();
        }
        let stop = Arc::new(AtomicBool::new(false));
        let captured = Arc::new(Mutex::new(Vec::new()));
        let replies_to_thief = Arc::new(AtomicU64::new(0));
        let me = Proxy {
            front: front.local_addr().unwrap(),
            relay: relay.local_addr().unwrap(),
            thief: thief.local_addr().unwrap(),
            stop: stop.clone(),
            captured: captured.clone(),
            replies_to_thief: replies_to_thief.clone(),
            thread: None,
        };
        let thread = std::thread::spawn(move || {
            let mut operator: Option<SocketAddr> = None;
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                let mut idle = true;
                while let Ok((n, from)) = front.recv_from(&mut buf) {
                    idle = false;
                    operator = Some(from);
                    captured.lock().unwrap().push(buf[..n].to_vec());
                    if race_copies {
                        let _ = thief.send_to(&buf[..n], gateway);
                    }
                    let _ = relay.send_to(&buf[..n], gateway);
                }
                while let Ok((n, _)) = relay.recv_from(&mut buf) {
                    idle = false;
                    if let Some(op) = operator {
                        let _ = front.send_to(&buf[..n], op);
                    }
                }
                while thief.recv_from(&mut buf).is_ok() {
                    idle = false;
                    replies_to_thief.fetch_add(1, Ordering::Relaxed);
                }
                if idle {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
        });
        Proxy {
            thread: Some(thread),
            ..me
        }
    }

    fn finish(mut self) -> Vec<Vec<u8>> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap();
        std::mem::take(&mut *self.captured.lock().unwrap())
    }
}

/// (started, issued) of the run's commands.
fn executed(run: &services::operator::OperatorRun) -> (usize, usize) {
    let c = &run.trace.commands;
    let missing: Vec<u32> = c
        .iter()
        .filter(|c| c.start_ns.is_none())
        .map(|c| c.k)
        .collect();
    if !missing.is_empty() {
        println!("commands that did not start: {missing:?} of 0..{}", c.len());
    }
    (c.iter().filter(|c| c.start_ns.is_some()).count(), c.len())
}

#[test]
fn finding_1_copies_raced_from_another_port_do_not_take_the_replies() {
    let (stack, _, gateway) = Stack::start_with_gateway("race", "");
    let proxy = Proxy::start(gateway, true);
    let op = stack.operator_config(
        "operator.toml",
        proxy.front,
        &repo("scenarios/thesis-sim.toml"),
        12.0,
        "",
    );
    let run =
        services::operator::run_with(&OperatorConfig::load(&op).unwrap(), false, &Shutdown::new())
            .unwrap();
    let thief_replies = proxy.replies_to_thief.load(Ordering::Relaxed);
    let thief = proxy.thief;
    let relay = proxy.relay;
    proxy.finish();
    let (ran, issued) = executed(&run);
    let stats = stack.stats();
    let link = &stats["link"];
    println!(
        "raced copies: {ran}/{issued} commands ran; {thief_replies} datagrams went to the thief; \
         {link}"
    );
    // Every copy of a transport datagram was refused before decryption; the initiation's copy
    // got an answer of its own that nobody can use.
    assert!(
        link["dropped_by_reason"]["wrong-address"].as_u64().unwrap() as usize >= issued,
        "{link}"
    );
    let ops = link["operators"].as_array().unwrap();
    assert_eq!(ops.len(), 1, "{link}");
    assert_eq!(
        ops[0]["address"],
        relay.to_string(),
        "replies go to the operator, not {thief}"
    );
    assert!(thief_replies <= 1, "the thief got {thief_replies} replies");
    // Every command ran.
    assert!(
        ran == issued && issued >= 25,
        "{ran} of {issued} commands ran; notices {:?}",
        run.notices
    );
    stack.stop();
}

/// Replays `capture` from `from` to the gateway, paced, and waits for the gateway to read
/// them.
fn replay(capture: &[Vec<u8>], from: &UdpSocket, gateway: SocketAddr) {
    for d in capture {
        from.send_to(d, gateway).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(1500));
}

/// Kills the gateway (SIGKILL) and waits for the launcher to start a new one.
fn kill_gateway(stack: &Stack) {
    kill_and_await_restart(stack, "gateway", Duration::from_secs(30));
}

fn replay_after_restart(tag: &str, extra: &str, floor: bool) {
    let (stack, _, gateway) = Stack::start_with_gateway(tag, extra);
    let proxy = Proxy::start(gateway, false);
    let op = stack.operator_config(
        "operator.toml",
        proxy.front,
        &repo("scenarios/thesis-sim.toml"),
        6.0,
        "",
    );
    let run =
        services::operator::run_with(&OperatorConfig::load(&op).unwrap(), false, &Shutdown::new())
            .unwrap();
    let relay = proxy.relay;
    let capture = proxy.finish();
    assert!(executed(&run).0 > 5, "the captured session drove the robot");
    assert!(capture.len() > 30, "{} datagrams captured", capture.len());
    kill_gateway(&stack);
    let commands = Recorder::start(&stack.bus, OPERATOR_COMMAND_TOPIC);
    let truth = TruthRecorder::start(&stack.bus);
    // From the operator's own address (the relay's), as the capture was sent.
    let from = UdpSocket::bind(relay).unwrap();
    replay(&capture, &from, gateway);
    let stats = stack.stats();
    let g = service(&stats, "gateway");
    let link = &stats["link"];
    println!(
        "{tag}: {} captured datagrams replayed; gateway {g}; link {link}",
        capture.len()
    );
    assert_eq!(g["counters"]["rx_accepted"], 0, "{g}");
    assert_eq!(link["up"], false, "{link}");
    assert_eq!(link["operators"].as_array().unwrap().len(), 0, "{link}");
    let d = &link["dropped_by_reason"];
    assert_eq!(
        d["unknown-session"].as_u64().unwrap() as usize,
        capture.len() - 1,
        "every transport datagram of the old session: {link}"
    );
    // The initiation is authentic: without the floor it is answered (never confirmed: only
    // the operator's ephemeral key could), with the floor it is refused as a replay.
    assert_eq!(link["handshakes"], 0, "{link}");
    assert_eq!(d["replayed-handshake"], u64::from(floor), "{link}");
    let published = commands.finish();
    assert!(
        published
            .iter()
            .all(|(_, c)| c.kind() != Some(CommandKind::Command)
                && c.kind() != Some(CommandKind::Stop)),
        "the replay reached operator/command: {published:?}"
    );
    let samples = truth.finish();
    let first = samples.first().unwrap().1;
    let moved = samples
        .iter()
        .map(|(_, p)| p.distance(first))
        .fold(0.0, f64::max);
    assert!(moved < 1e-6, "the robot moved {moved} cm during the replay");
    stack.stop();
}

#[test]
fn finding_2_a_session_replayed_after_the_gateway_restarts_is_refused() {
    replay_after_restart("replay", "", false);
}

#[test]
fn finding_2_with_the_session_floor_file_the_replayed_handshake_is_not_even_answered() {
    replay_after_restart("replayfl", "session-floor-file = \"session.floor\"\n", true);
}

/// An IPv4 + UDP datagram from `src` to `dst` with `payload`, for a raw socket with
/// IP_HDRINCL (the kernel fills in the IP checksum and total length; the UDP checksum is 0:
/// none, allowed over IPv4).
fn forged(src: SocketAddr, dst: SocketAddr, payload: &[u8]) -> Vec<u8> {
    let (SocketAddr::V4(s), SocketAddr::V4(d)) = (src, dst) else {
        panic!("IPv4 only")
    };
    let total = 20 + 8 + payload.len();
    let mut p = Vec::with_capacity(total);
    p.extend_from_slice(&[
        0x45,
        0,
        (total >> 8) as u8,
        total as u8,
        0,
        0,
        0x40,
        0,
        64,
        17,
        0,
        0,
    ]);
    p.extend_from_slice(&s.ip().octets());
    p.extend_from_slice(&d.ip().octets());
    p.extend_from_slice(&s.port().to_be_bytes());
    p.extend_from_slice(&d.port().to_be_bytes());
    p.extend_from_slice(&((8 + payload.len()) as u16).to_be_bytes());
    p.extend_from_slice(&[0, 0]);
    p.extend_from_slice(payload);
    p
}

/// A raw IPv4 socket that sends whole IP datagrams (IP_HDRINCL): needs root (CAP_NET_RAW).
fn raw_socket() -> libc::c_int {
    // SAFETY: plain socket(2) call.
    let fd = unsafe { libc::socket(libc::AF_INET, libc::SOCK_RAW, libc::IPPROTO_RAW) };
    assert!(
        fd >= 0,
        "a raw socket needs root (CAP_NET_RAW): {}",
        std::io::Error::last_os_error()
    );
    fd
}

fn send_raw(fd: libc::c_int, packet: &[u8], dst: SocketAddr) -> bool {
    let SocketAddr::V4(d) = dst else { panic!() };
    let sa = libc::sockaddr_in {
        sin_family: libc::AF_INET as libc::sa_family_t,
        sin_port: 0,
        sin_addr: libc::in_addr {
            s_addr: u32::from(*d.ip()).to_be(),
        },
        sin_zero: [0; 8],
    };
    // SAFETY: `packet` and `sa` outlive the call and their lengths are passed.
    let n = unsafe {
        libc::sendto(
            fd,
            packet.as_ptr().cast(),
            packet.len(),
            0,
            (&sa as *const libc::sockaddr_in).cast(),
            std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t,
        )
    };
    n == packet.len() as isize
}

#[test]
fn finding_3_a_flood_forging_the_operators_address_does_not_silence_it() {
    let (stack, _, gateway) = Stack::start_with_gateway("spoof", "");
    // The operator on a port known before it starts, so the flood can forge it.
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let op_addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let op = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        12.0,
        &format!("bind = \"{op_addr}\"\n"),
    );
    let op = std::fs::read_to_string(&op)
        .unwrap()
        .replace("bind = \"127.0.0.1:0\"\n", "");
    let op_path = stack.dir().join("spoofed-operator.toml");
    std::fs::write(&op_path, op).unwrap();
    let fd = raw_socket();
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let (s2, n2) = (stop.clone(), sent.clone());
    // 400 datagrams/s of random bytes (some shaped like transport datagrams) "from" the
    // operator, as in the issue, and 20 times that: neither may cost the operator anything.
    let flood = std::thread::spawn(move || {
        let mut x: u64 = 0x5EED;
        let t0 = Instant::now();
        let rate = 8000.0;
        while !s2.load(Ordering::Relaxed) {
            let due = (t0.elapsed().as_secs_f64() * rate) as u64;
            if n2.load(Ordering::Relaxed) >= due {
                std::thread::sleep(Duration::from_micros(500));
                continue;
            }
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let len = 40 + (x % 200) as usize;
            let mut payload: Vec<u8> = (0..len).map(|i| (x >> (i % 56)) as u8).collect();
            if x.is_multiple_of(2) {
                payload[..4].copy_from_slice(&[b'Y', b'L', 2, 4]);
            }
            if send_raw(fd, &forged(op_addr, gateway, &payload), gateway) {
                n2.fetch_add(1, Ordering::Relaxed);
            }
        }
    });
    let run = services::operator::run_with(
        &OperatorConfig::load(&op_path).unwrap(),
        false,
        &Shutdown::new(),
    )
    .unwrap();
    stop.store(true, Ordering::Relaxed);
    flood.join().unwrap();
    // SAFETY: closing the raw socket this test opened.
    unsafe { libc::close(fd) };
    let (ran, issued) = executed(&run);
    let stats = stack.stats();
    let link = &stats["link"];
    let forged_n = sent.load(Ordering::Relaxed);
    println!("spoofed flood: {forged_n} forged datagrams; {ran}/{issued} commands ran; {link}");
    let d = &link["dropped_by_reason"];
    let junk: u64 = [
        "unknown-session",
        "bad-magic",
        "too-short",
        "bad-length",
        "unknown-type",
        "bad-version",
        "bad-header",
        "wrong-direction",
    ]
    .iter()
    .map(|r| d[*r].as_u64().unwrap())
    .sum();
    assert!(
        junk as f64 >= forged_n as f64 * 0.9,
        "{junk} of {forged_n} forged datagrams dropped: {link}"
    );
    assert_eq!(
        d["rate-limited"], 0,
        "the operator's budget was touched: {link}"
    );
    assert_eq!(d["auth-failed"], 0, "{link}");
    assert!(
        ran == issued && issued >= 25,
        "{ran} of {issued} commands ran under the spoofed flood; notices {:?}",
        run.notices
    );
    stack.stop();
}

#[test]
fn a_revoked_operator_loses_its_session_and_is_refused_at_its_next_handshake() {
    let dir = TempDir::new("revoke-keys");
    let bob_key = dir.0.join("bob.key");
    let bob_public = services::keygen::write_keypair(&bob_key, false).unwrap();
    let (stack, keys, gateway) =
        Stack::start_with_gateway_allowing("revoke", "", &[("bob", bob_public)]);
    let robot = stack.robot_public_key();
    let mut alice = LinkClient::new(&keys.operator_key, robot, gateway);
    let mut bob = LinkClient::new(&bob_key, robot, gateway);
    alice.connect();
    bob.connect();
    let names = |s: &serde_json::Value| -> Vec<String> {
        s["link"]["operators"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o["name"].as_str().unwrap().to_owned())
            .collect()
    };
    assert_eq!(names(&stack.stats()), ["op", "bob"]);
    // Bob's line goes.
    let line = stack.operators_line();
    let without_bob = line
        .split("}, {")
        .next()
        .unwrap()
        .trim_end_matches(']')
        .trim_end_matches('}')
        .to_owned()
        + "}]";
    stack.set_operators_line(&without_bob);
    let t0 = Instant::now();
    while names(&stack.stats()) != ["op"] {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "bob is still connected"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // Bob's datagrams find no session; his next handshake is refused.
    let ping = bob.seal(&services::link::Message::Ping(services::link::wire::Ping {
        t1_ns: 1,
    }));
    bob.send(&ping);
    let mut again = LinkClient::new(&bob_key, robot, gateway);
    let mut init = [0u8; services::link::wire::INIT_LEN];
    again
        .link
        .poll(0, services::operator::unix_ns_now(), &mut init)
        .unwrap();
    again.send(&init);
    let answers = again.drain(Duration::from_millis(1000));
    assert!(
        answers.contains(&services::link::OperatorEvent::Refused),
        "{answers:?}"
    );
    let out = std::process::Command::new(YONDER)
        .args([
            "stats",
            "--config",
            stack.config.to_str().unwrap(),
            "--once",
        ])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    println!("{table}");
    assert!(
        table
            .lines()
            .any(|l| l.starts_with("op ") && l.contains("drives")),
        "{table}"
    );
    assert!(!table.contains("bob"), "{table}");
    // Alice was never disturbed.
    let ping = alice.seal(&services::link::Message::Ping(services::link::wire::Ping {
        t1_ns: 2,
    }));
    alice.send(&ping);
    let answers = alice.drain(Duration::from_millis(500));
    assert!(
        answers
            .iter()
            .any(|e| matches!(e, services::link::OperatorEvent::Message(_))),
        "{answers:?}"
    );
    let s = stack.stats();
    assert!(
        s["link"]["dropped_by_reason"]["unknown-peer"]
            .as_u64()
            .unwrap()
            >= 1,
        "{s}"
    );
    stack.stop();
}
