//! The socket transports: Unix datagram sockets and UDP on 127.0.0.1, each side bound and
//! connected to the other. Busy-poll uses non-blocking receive in a loop; wait mode a blocking
//! receive with a timeout. The message is the payload's bytes with the tag in the first eight.

use super::{CaseOutput, CaseSpec, EchoArgs, EchoChild, Mode, Patience, STOP_TAG};
use super::{announce_ready, check_tag, measure};
use anyhow::{Context, bail};
use std::io::ErrorKind;
use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// What both socket kinds offer here.
trait Datagram {
    fn send_bytes(&self, buf: &[u8]) -> std::io::Result<usize>;
    fn recv_bytes(&self, buf: &mut [u8]) -> std::io::Result<usize>;
    fn set_mode(&self, mode: Mode, timeout: Duration) -> std::io::Result<()>;
}

impl Datagram for UnixDatagram {
    fn send_bytes(&self, buf: &[u8]) -> std::io::Result<usize> {
        self.send(buf)
    }
    fn recv_bytes(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.recv(buf)
    }
    fn set_mode(&self, mode: Mode, timeout: Duration) -> std::io::Result<()> {
        self.set_nonblocking(mode == Mode::Poll)?;
        self.set_read_timeout(Some(timeout))
    }
}

impl Datagram for UdpSocket {
    fn send_bytes(&self, buf: &[u8]) -> std::io::Result<usize> {
        self.send(buf)
    }
    fn recv_bytes(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.recv(buf)
    }
    fn set_mode(&self, mode: Mode, timeout: Duration) -> std::io::Result<()> {
        self.set_nonblocking(mode == Mode::Poll)?;
        self.set_read_timeout(Some(timeout))
    }
}

/// Receives one datagram: spinning on `WouldBlock` (poll) or blocking (wait), `timeout` at most.
fn receive(
    s: &impl Datagram,
    mode: Mode,
    buf: &mut [u8],
    timeout: Duration,
) -> anyhow::Result<usize> {
    let mut patience = Patience::new(timeout);
    loop {
        match s.recv_bytes(buf) {
            Ok(n) => return Ok(n),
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

fn tag_of(buf: &[u8]) -> Option<u64> {
    buf.get(..8)
        .and_then(|b| b.try_into().ok())
        .map(u64::from_ne_bytes)
}

fn ping(s: &impl Datagram, spec: &CaseSpec, child: EchoChild) -> anyhow::Result<CaseOutput> {
    let size = spec.payload.bytes();
    let mut out = vec![0u8; size];
    let mut inn = vec![0u8; size];
    let h = measure(spec.warmup, spec.iterations, |tag, _| {
        out[..8].copy_from_slice(&tag.to_ne_bytes());
        let n = s.send_bytes(&out).context("sending")?;
        if n != size {
            bail!("sent {n} of {size} bytes");
        }
        let n = receive(s, spec.mode, &mut inn, spec.timeout)?;
        if n != size {
            bail!("received {n} of {size} bytes");
        }
        check_tag(tag, tag_of(&inn))
    })?;
    out[..8].copy_from_slice(&STOP_TAG.to_ne_bytes());
    s.send_bytes(&out).context("sending the stop")?;
    let rt_echo = child.rt.clone();
    child.finish()?;
    Ok(CaseOutput {
        round_trip_ns: h,
        header_ns: None,
        rt: [String::new(), rt_echo],
    })
}

fn echo(s: &impl Datagram, a: &EchoArgs, size: usize, idle: Duration) -> anyhow::Result<()> {
    let mut buf = vec![0u8; size];
    loop {
        let n = receive(s, a.mode, &mut buf, idle)?;
        if tag_of(&buf[..n]) == Some(STOP_TAG) {
            return Ok(());
        }
        s.send_bytes(&buf[..n]).context("sending the echo")?;
    }
}

/// A socket path no other case uses.
fn socket_path(side: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir().join(format!(
        "yonder-bench-{}-{n}-{side}.sock",
        std::process::id()
    ))
}

/// Removes socket files when the case ends.
struct Unlink(Vec<PathBuf>);

impl Drop for Unlink {
    fn drop(&mut self) {
        for p in &self.0 {
            let _ = std::fs::remove_file(p);
        }
    }
}

pub fn unix_ping(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let (mine, theirs) = (socket_path("ping"), socket_path("echo"));
    let _unlink = Unlink(vec![mine.clone(), theirs.clone()]);
    let s = UnixDatagram::bind(&mine).with_context(|| format!("binding {}", mine.display()))?;
    let child = EchoChild::spawn(
        spec,
        &[
            "--peer".into(),
            mine.display().to_string(),
            "--bind".into(),
            theirs.display().to_string(),
        ],
    )?;
    s.connect(&theirs)
        .with_context(|| format!("connecting to {}", theirs.display()))?;
    s.set_mode(spec.mode, spec.timeout)?;
    ping(&s, spec, child)
}

pub fn unix_echo(a: &EchoArgs, size: usize, idle: Duration, rt: &str) -> anyhow::Result<()> {
    let bind = a.bind.clone().context("--bind is required")?;
    let peer = a.peer.clone().context("--peer is required")?;
    let _unlink = Unlink(vec![bind.clone().into()]);
    let s = UnixDatagram::bind(&bind).with_context(|| format!("binding {bind}"))?;
    s.connect(&peer)
        .with_context(|| format!("connecting to {peer}"))?;
    s.set_mode(a.mode, idle)?;
    announce_ready(&bind, rt);
    echo(&s, a, size, idle)
}

pub fn udp_ping(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let s = UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
    let mine = s.local_addr()?;
    let child = EchoChild::spawn(spec, &["--peer".into(), mine.to_string()])?;
    let theirs = child.info.clone();
    s.connect(&theirs)
        .with_context(|| format!("connecting to the echo peer at {theirs:?}"))?;
    s.set_mode(spec.mode, spec.timeout)?;
    ping(&s, spec, child)
}

pub fn udp_echo(a: &EchoArgs, size: usize, idle: Duration, rt: &str) -> anyhow::Result<()> {
    let peer = a.peer.clone().context("--peer is required")?;
    let s = UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
    s.connect(&peer)
        .with_context(|| format!("connecting to {peer}"))?;
    s.set_mode(a.mode, idle)?;
    announce_ready(&s.local_addr()?.to_string(), rt);
    echo(&s, a, size, idle)
}
