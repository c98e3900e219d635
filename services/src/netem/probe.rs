//! The link emulator measured against its own model over real loopback UDP, for its tests and
//! for `yonder-bench netem`: a [`Rig`] runs a [`Netem`] in this process in front of a bound
//! "remote" socket; [`run_probe`] sends numbered, stamped datagrams through it at a fixed
//! spacing and, after each, the same datagram straight to the remote socket, so the run also
//! measures what loopback and this process's scheduling cost at that moment (the baseline);
//! [`compare_with_twin`] feeds the same send times to a twin [`Link`] (same spec and seed) and
//! gives each datagram's measured delay beside its model delay.
//!
//! Nothing here judges: the tests assert behaviour with bounds taken from the run itself (the
//! emulator's own lateness, the direct path), the benchmark reports the accuracy.

use super::{Netem, NetemConfig, NetemStats};
use anyhow::Context;
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};
use teleop::Link;
use teleop::delay::{LOCAL_TO_REMOTE_STREAM, LinkSpec, stream_seed};

/// Receive buffer asked for the remote socket, so that a receiver thread the machine stalls
/// for a while loses nothing (8 MiB; as root beyond `net.core.rmem_max`).
const RECV_BUFFER_BYTES: libc::c_int = 8 << 20;

/// Bytes of a probe datagram: `[k u64][send_ns i64]`, plus a marker byte on the direct path.
const PROBE_LEN: usize = 16;

fn loopback() -> SocketAddr {
    SocketAddr::from((Ipv4Addr::LOCALHOST, 0))
}

/// Asks for a large receive buffer (`SO_RCVBUFFORCE` where permitted, else `SO_RCVBUF`, which
/// the kernel caps); best effort.
fn enlarge_receive_buffer(socket: &UdpSocket) {
    let size = RECV_BUFFER_BYTES;
    for opt in [libc::SO_RCVBUFFORCE, libc::SO_RCVBUF] {
        // SAFETY: setsockopt on a socket we own, with a pointer to a live c_int of the size
        // given.
        let r = unsafe {
            libc::setsockopt(
                socket.as_raw_fd(),
                libc::SOL_SOCKET,
                opt,
                std::ptr::from_ref(&size).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if r == 0 {
            return;
        }
    }
}

/// A running emulator in front of a bound "remote" socket.
#[derive(Debug)]
pub struct Rig {
    stop: Arc<AtomicBool>,
    handle: Option<thread::JoinHandle<Result<NetemStats, super::NetemError>>>,
    /// The emulator's front address (where the local side sends).
    pub listen: SocketAddr,
    /// The remote side's socket.
    pub remote: UdpSocket,
}

impl Rig {
    /// Starts an emulator with `lr` towards the remote socket and `rl` back, `tweak` applied
    /// to its config (queue 4096 datagrams of ≤ 512 bytes before it).
    pub fn start(
        lr: LinkSpec,
        rl: LinkSpec,
        seed: u64,
        tweak: impl FnOnce(&mut NetemConfig),
    ) -> anyhow::Result<Rig> {
        let remote = UdpSocket::bind(loopback()).context("probe: binding the remote socket")?;
        remote.set_read_timeout(Some(Duration::from_millis(50)))?;
        enlarge_receive_buffer(&remote);
        let mut config = NetemConfig::new(loopback(), remote.local_addr()?, lr, rl, seed);
        config.queue_capacity = 4096;
        config.max_datagram_len = 512;
        tweak(&mut config);
        let netem = Netem::bind(config)?;
        let listen = netem.listen_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let handle = Some(thread::spawn(move || netem.run(&flag)));
        Ok(Rig {
            stop,
            handle,
            listen,
            remote,
        })
    }

    /// Stops the emulator and returns its statistics.
    pub fn finish(mut self) -> anyhow::Result<NetemStats> {
        self.stop.store(true, Ordering::Relaxed);
        let handle = self
            .handle
            .take()
            .context("probe: emulator already finished")?;
        let stats = handle
            .join()
            .map_err(|_| anyhow::anyhow!("probe: the emulator thread panicked"))??;
        Ok(stats)
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// What one [`run_probe`] saw, every time on one clock (ns since the probe started).
#[derive(Debug, Clone, Default)]
pub struct ProbeRun {
    /// Send time of datagram k through the emulator.
    pub sends: Vec<i64>,
    /// `(k, receive time)` of each datagram that came through the emulator, in arrival order.
    pub got: Vec<(u64, i64)>,
    /// One-way delay of each datagram sent straight to the remote socket (ms): loopback and
    /// scheduling at the time, the baseline of the emulator's lateness.
    pub direct_ms: Vec<f64>,
}

/// Sends `n` datagrams through the emulator every `spacing_ns` (each followed by its twin
/// straight to the remote socket), while the remote socket records what arrives; stops
/// `settle` after the last send once nothing arrives any more.
pub fn run_probe(
    rig: &Rig,
    n: usize,
    spacing_ns: i64,
    settle: Duration,
) -> anyhow::Result<ProbeRun> {
    let epoch = Instant::now();
    let now = move || epoch.elapsed().as_nanos() as i64;
    let remote = rig.remote.try_clone()?;
    let done = Arc::new(AtomicBool::new(false));
    let done_rx = Arc::clone(&done);
    let receiver = thread::spawn(move || {
        let mut got = Vec::with_capacity(n);
        let mut direct = Vec::with_capacity(n);
        let mut buf = [0u8; 64];
        let mut quiet_since: Option<Instant> = None;
        while got.len() < n || direct.len() < n {
            match remote.recv_from(&mut buf) {
                Ok((len, _)) if len == PROBE_LEN || len == PROBE_LEN + 1 => {
                    let t = now();
                    let mut word = [0u8; 8];
                    word.copy_from_slice(&buf[..8]);
                    let k = u64::from_le_bytes(word);
                    word.copy_from_slice(&buf[8..16]);
                    let sent = i64::from_le_bytes(word);
                    if len == PROBE_LEN {
                        got.push((k, t));
                    } else {
                        direct.push((t - sent) as f64 / 1e6);
                    }
                    quiet_since = None;
                }
                Ok(_) => {}
                Err(_) => {
                    if done_rx.load(Ordering::Relaxed) {
                        let q = *quiet_since.get_or_insert_with(Instant::now);
                        if q.elapsed() > settle {
                            break;
                        }
                    }
                }
            }
        }
        (got, direct)
    });
    let local = UdpSocket::bind(loopback())?;
    let target = rig.remote.local_addr()?;
    let mut sends = Vec::with_capacity(n);
    for k in 0..n {
        let due = k as i64 * spacing_ns;
        loop {
            let t = now();
            if t >= due {
                break;
            }
            thread::sleep(Duration::from_nanos((due - t) as u64));
        }
        let mut d = [0u8; PROBE_LEN + 1];
        d[..8].copy_from_slice(&(k as u64).to_le_bytes());
        let t = now();
        d[8..16].copy_from_slice(&t.to_le_bytes());
        local.send_to(&d[..PROBE_LEN], rig.listen)?;
        sends.push(t);
        let t = now();
        d[8..16].copy_from_slice(&t.to_le_bytes());
        d[PROBE_LEN] = 1;
        local.send_to(&d, target)?;
    }
    done.store(true, Ordering::Relaxed);
    let (got, direct_ms) = receiver
        .join()
        .map_err(|_| anyhow::anyhow!("probe: the receiver thread panicked"))?;
    Ok(ProbeRun {
        sends,
        got,
        direct_ms,
    })
}

/// Each datagram's measured delay beside its model's.
#[derive(Debug, Clone, Default)]
pub struct Accuracy {
    /// Measured − model per datagram (ms), sorted.
    pub diff_ms: Vec<f64>,
    /// Measured one-way delay per datagram (ms), in arrival order.
    pub measured_ms: Vec<f64>,
    /// The twin model's delay per datagram (ms), same order.
    pub model_ms: Vec<f64>,
}

/// Compares each datagram's measured one-way delay with its twin's: a `Link` with the same
/// spec and seed fed the same send times. A datagram that arrived although its twin lost it
/// is an error.
pub fn compare_with_twin(
    spec: &LinkSpec,
    seed: u64,
    sends: &[i64],
    got: &[(u64, i64)],
) -> anyhow::Result<Accuracy> {
    let mut twin = Link::new(spec, stream_seed(seed, LOCAL_TO_REMOTE_STREAM));
    let model: Vec<Option<i64>> = sends.iter().map(|s| twin.send(*s)).collect();
    let mut a = Accuracy::default();
    for (k, recv) in got {
        let k = usize::try_from(*k)?;
        let (Some(Some(expected)), Some(sent)) = (model.get(k), sends.get(k)) else {
            anyhow::bail!("probe: datagram {k} arrived, the twin lost it (or never sent it)");
        };
        let measured = (recv - sent) as f64 / 1e6;
        let modelled = (expected - sent) as f64 / 1e6;
        a.measured_ms.push(measured);
        a.model_ms.push(modelled);
        a.diff_ms.push(measured - modelled);
    }
    a.diff_ms.sort_by(f64::total_cmp);
    Ok(a)
}
