//! Simulated serial devices for `plant-sim --serial` and the tests: the robot's RF modem and
//! the vision PC, each on a pseudo-terminal whose slave side is reachable through a stable
//! symlink (e.g. `/tmp/yonder-xyz/robot -> /dev/pts/7`), so that `acquisition` opens it by its
//! configured path and runs its real serial code. They speak exactly the protocols of
//! `robot_link` and `vision`, pace their output at the configured baud rate (a pty does not),
//! and can inject seeded noise: bit flips, dropped bytes and garbage bursts.
//!
//! Each device is a struct with a `poll(now)` step (for a caller that owns the loop) and a
//! `run(shutdown)` loop (for a thread of its own). Buffers are allocated in `new`; the pty's
//! backlog, the line queue and every read are bounded.

use super::frame::{Decoded, FrameDecoder, FrameError, FrameStats, MAX_ENCODED_LEN, WireMessage};
use super::robot_link::{
    HostToRobot, RANGE_COUNT, RobotStatus, RobotTelemetry, RobotToHost, WheelSetpoint,
};
use super::vision::VisionPose;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use serialport::{ClearBuffer, SerialPort, TTYPort};
use std::collections::VecDeque;
use std::fs;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop::kinematics::Pose;
use teleop::validate::Violations;

/// Unread bytes in the pty above which the device discards them: nobody is reading, and a real
/// UART transmits into the void instead of blocking. Well below the kernel's ~16 KiB, so a
/// write of one frame never blocks.
pub const STALE_BACKLOG_BYTES: u32 = 2048;
/// Largest piece the paced line queues at once (a frame, or a garbage burst).
pub const CHUNK_MAX: usize = 128;
/// Pieces the paced line holds at most; more is an overrun (the device sends faster than its
/// baud rate allows), counted and dropped.
pub const LINE_QUEUE_CHUNKS: usize = 32;
/// Bytes read from the pty per read call.
pub const RX_CHUNK: usize = 256;
/// Read calls per `poll` at most, so a flooding host cannot starve the device's own schedule.
pub const MAX_READS_PER_POLL: usize = 8;
/// Longest sleep of a `run` loop between polls, so the shutdown flag is seen promptly.
pub const RUN_MAX_WAIT: Duration = Duration::from_millis(10);
const PTY_WRITE_TIMEOUT: Duration = Duration::from_millis(100);

/// Why a simulated device could not be created or stopped working.
#[derive(Debug, thiserror::Error)]
pub enum SimDeviceError {
    /// The pseudo-terminal pair could not be created or configured.
    #[error("cannot create a pseudo-terminal pair: {0}")]
    Pty(#[from] serialport::Error),
    /// The kernel gave the slave side no device path.
    #[error("the pseudo-terminal has no slave device path")]
    NoSlavePath,
    /// The stable symlink to the slave could not be created.
    #[error("cannot link {link} -> {target}: {source}")]
    Link {
        link: PathBuf,
        target: PathBuf,
        source: io::Error,
    },
    /// Reading or writing the master side failed.
    #[error("pseudo-terminal I/O failed: {0:?}")]
    Io(io::ErrorKind),
}

/// One pseudo-terminal pair: the device's end (the master) and a symlink to the end a separate
/// process opens (the slave). The slave is also held open here, so the pty survives the reader
/// closing and reopening it; dropping the device closes the master, and a reader sees a
/// hang-up exactly as when a USB adapter is pulled.
#[derive(Debug)]
pub struct PtyDevice {
    master: TTYPort,
    slave: TTYPort,
    slave_path: PathBuf,
    link_path: PathBuf,
    stale_flushes: u64,
}

impl PtyDevice {
    /// Creates the pair and points `link_path` at the slave (atomically replacing an old link;
    /// the parent directory is created if needed).
    pub fn create(link_path: impl Into<PathBuf>) -> Result<Self, SimDeviceError> {
        let link_path = link_path.into();
        let (mut master, slave) = TTYPort::pair()?;
        let slave_path = PathBuf::from(slave.name().ok_or(SimDeviceError::NoSlavePath)?);
        master.set_timeout(Duration::ZERO)?;
        replace_symlink(&slave_path, &link_path)?;
        Ok(Self {
            master,
            slave,
            slave_path,
            link_path,
            stale_flushes: 0,
        })
    }

    /// The stable path a reader opens.
    pub fn link_path(&self) -> &Path {
        &self.link_path
    }

    /// The kernel's device path (`/dev/pts/N`), which changes with every new pty.
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// Times unread output was discarded because nobody read it.
    pub fn stale_flushes(&self) -> u64 {
        self.stale_flushes
    }

    /// Reads what the other side wrote, waiting up to `wait`; `Ok(0)` when nothing came.
    pub fn read(&mut self, buf: &mut [u8], wait: Duration) -> Result<usize, SimDeviceError> {
        let _ = self.master.set_timeout(wait);
        match self.master.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if is_transient(e.kind()) => Ok(0),
            Err(e) => Err(SimDeviceError::Io(e.kind())),
        }
    }

    /// Writes `bytes` to the other side without pacing (see [`PacedLine`]). Never blocks for
    /// long: output nobody reads is discarded beyond [`STALE_BACKLOG_BYTES`].
    pub fn write(&mut self, bytes: &[u8]) -> Result<(), SimDeviceError> {
        if self.slave.bytes_to_read().unwrap_or(0) >= STALE_BACKLOG_BYTES {
            let _ = self.slave.clear(ClearBuffer::Input);
            self.stale_flushes += 1;
        }
        let _ = self.master.set_timeout(PTY_WRITE_TIMEOUT);
        let result = self.master.write_all(bytes);
        let _ = self.master.set_timeout(Duration::ZERO);
        result.map_err(|e| SimDeviceError::Io(e.kind()))
    }
}

impl Drop for PtyDevice {
    fn drop(&mut self) {
        // Remove the link only if it still names this pty: a replacement may already own it.
        if fs::read_link(&self.link_path).ok().as_deref() == Some(self.slave_path.as_path()) {
            let _ = fs::remove_file(&self.link_path);
        }
    }
}

fn is_transient(kind: io::ErrorKind) -> bool {
    matches!(
        kind,
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

fn replace_symlink(target: &Path, link: &Path) -> Result<(), SimDeviceError> {
    let err = |source| SimDeviceError::Link {
        link: link.to_path_buf(),
        target: target.to_path_buf(),
        source,
    };
    if let Some(dir) = link.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).map_err(err)?;
    }
    let name = link
        .file_name()
        .map_or_else(|| "device".into(), |n| n.to_string_lossy());
    let tmp = link.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let _ = fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).map_err(err)?;
    fs::rename(&tmp, link).map_err(err)
}

/// A serial line's timing: every queued piece occupies the line for `len × 10 / baud` seconds
/// (8N1) after the previous one, and is handed on when its last byte would have arrived. Models
/// both the throughput limit and the transmission delay that a pty does not have.
#[derive(Debug)]
pub struct PacedLine {
    baud: u32,
    busy_until: Option<Instant>,
    queue: VecDeque<Chunk>,
    overruns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Chunk {
    due: Instant,
    len: usize,
    bytes: [u8; CHUNK_MAX],
}

impl PacedLine {
    pub fn new(baud: u32) -> Self {
        assert!(baud > 0, "baud rate must be positive");
        Self {
            baud,
            busy_until: None,
            queue: VecDeque::with_capacity(LINE_QUEUE_CHUNKS),
            overruns: 0,
        }
    }

    /// Time `len` bytes occupy the line.
    pub fn duration(&self, len: usize) -> Duration {
        let bits = len as u64 * u64::from(super::BITS_PER_BYTE_8N1);
        Duration::from_nanos(bits * 1_000_000_000 / u64::from(self.baud))
    }

    /// Queues `bytes` behind what is already on the line. All or nothing: when the queue cannot
    /// take them, nothing is queued, the overrun is counted and `false` returned.
    pub fn submit(&mut self, bytes: &[u8], now: Instant) -> bool {
        if self.queue.len() + bytes.len().div_ceil(CHUNK_MAX) > LINE_QUEUE_CHUNKS {
            self.overruns += 1;
            return false;
        }
        for piece in bytes.chunks(CHUNK_MAX) {
            let start = self.busy_until.map_or(now, |b| b.max(now));
            let due = start + self.duration(piece.len());
            self.busy_until = Some(due);
            let mut chunk = Chunk {
                due,
                len: piece.len(),
                bytes: [0; CHUNK_MAX],
            };
            chunk.bytes[..piece.len()].copy_from_slice(piece);
            self.queue.push_back(chunk);
        }
        true
    }

    /// When the oldest queued piece is due.
    pub fn next_due(&self) -> Option<Instant> {
        self.queue.front().map(|c| c.due)
    }

    /// Hands every piece due by `now` to `sink`, oldest first; returns how many.
    pub fn release_due<E>(
        &mut self,
        now: Instant,
        mut sink: impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<usize, E> {
        let mut released = 0;
        while let Some(c) = self.queue.front().copied() {
            if c.due > now {
                break;
            }
            self.queue.pop_front();
            sink(&c.bytes[..c.len])?;
            released += 1;
        }
        Ok(released)
    }

    /// Takes the oldest piece if it is due by `now`: copies it into `out` and returns its
    /// length and when its last byte arrived.
    pub fn pop_due(&mut self, now: Instant, out: &mut [u8; CHUNK_MAX]) -> Option<(usize, Instant)> {
        let c = self.queue.front().copied().filter(|c| c.due <= now)?;
        self.queue.pop_front();
        out[..c.len].copy_from_slice(&c.bytes[..c.len]);
        Some((c.len, c.due))
    }

    /// Forgets everything in flight (the cable was pulled).
    pub fn clear(&mut self) {
        self.queue.clear();
        self.busy_until = None;
    }

    /// Pieces dropped because the queue was full.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    pub fn queued(&self) -> usize {
        self.queue.len()
    }
}

/// Noise parameters are configuration (`[plant-sim.vision-link-noise]`, ...).
pub use rt_config::serial::NoiseParams;

// A burst as long as the configuration allows must fit one queued piece.
const _: () = assert!(rt_config::serial::NOISE_BURST_LEN_MAX as usize <= CHUNK_MAX);

/// What the noise did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct NoiseStats {
    /// Pieces passed through `corrupt` (frames on transmit, read chunks on receive).
    pub frames: u64,
    /// Pieces with at least one flipped bit or dropped byte (delimiters included).
    pub frames_touched: u64,
    pub bits_flipped: u64,
    pub bytes_dropped: u64,
    pub bursts: u64,
    pub burst_bytes: u64,
}

/// Applies [`NoiseParams`] to a byte stream with its own seeded generator.
#[derive(Debug)]
pub struct NoiseInjector {
    bit_flip_prob: f64,
    byte_drop_prob: f64,
    burst_rate_hz: f64,
    burst_len_max: usize,
    rng: Pcg64,
    stats: NoiseStats,
}

fn prob(p: f64) -> f64 {
    if p.is_finite() {
        p.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

impl NoiseInjector {
    /// Out-of-range values (unvalidated parameters) are clamped, never a panic.
    pub fn new(params: &NoiseParams) -> Self {
        Self {
            bit_flip_prob: prob(params.bit_flip_prob),
            byte_drop_prob: prob(params.byte_drop_prob),
            burst_rate_hz: if params.burst_rate_hz.is_finite() {
                params.burst_rate_hz.max(0.0)
            } else {
                0.0
            },
            burst_len_max: (params.burst_len_max as usize).clamp(1, CHUNK_MAX),
            rng: Pcg64::seed_from_u64(params.seed),
            stats: NoiseStats::default(),
        }
    }

    pub fn stats(&self) -> NoiseStats {
        self.stats
    }

    /// Copies `input` into `out` with bits flipped and bytes dropped; returns the length
    /// written. `out` must be at least as long as `input` (a caller bug otherwise).
    pub fn corrupt(&mut self, input: &[u8], out: &mut [u8]) -> usize {
        assert!(out.len() >= input.len(), "noise output buffer too short");
        let mut n = 0;
        let mut touched = false;
        for &byte in input {
            if self.byte_drop_prob > 0.0 && self.rng.random_bool(self.byte_drop_prob) {
                self.stats.bytes_dropped += 1;
                touched = true;
                continue;
            }
            let mut b = byte;
            if self.bit_flip_prob > 0.0 {
                for bit in 0..8 {
                    if self.rng.random_bool(self.bit_flip_prob) {
                        b ^= 1 << bit;
                        self.stats.bits_flipped += 1;
                        touched = true;
                    }
                }
            }
            out[n] = b;
            n += 1;
        }
        self.stats.frames += 1;
        if touched {
            self.stats.frames_touched += 1;
        }
        n
    }

    /// With probability 1 − exp(−rate · `interval_s`), writes a burst of random bytes into
    /// `out` and returns its length; otherwise 0.
    pub fn burst(&mut self, interval_s: f64, out: &mut [u8; CHUNK_MAX]) -> usize {
        if self.burst_rate_hz <= 0.0 || !interval_s.is_finite() || interval_s <= 0.0 {
            return 0;
        }
        let p = prob(1.0 - (-self.burst_rate_hz * interval_s).exp());
        if !self.rng.random_bool(p) {
            return 0;
        }
        let len = self.rng.random_range(1..=self.burst_len_max);
        for b in &mut out[..len] {
            *b = self.rng.random();
        }
        self.stats.bursts += 1;
        self.stats.burst_bytes += len as u64;
        len
    }
}

/// A device's transmit path: noise, then the paced line, then the pty.
#[derive(Debug)]
pub struct PacedTransmitter {
    line: PacedLine,
    noise: NoiseInjector,
}

impl PacedTransmitter {
    pub fn new(baud: u32, noise: &NoiseParams) -> Self {
        Self {
            line: PacedLine::new(baud),
            noise: NoiseInjector::new(noise),
        }
    }

    /// Queues one encoded frame, after a garbage burst if the noise draws one for the
    /// `interval_s` since the previous frame. Returns `false` on a line overrun.
    pub fn send(&mut self, frame: &[u8], interval_s: f64, now: Instant) -> bool {
        let mut garbage = [0u8; CHUNK_MAX];
        let g = self.noise.burst(interval_s, &mut garbage);
        if g > 0 {
            let _ = self.line.submit(&garbage[..g], now);
        }
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = self
            .noise
            .corrupt(&frame[..frame.len().min(MAX_ENCODED_LEN)], &mut out);
        self.line.submit(&out[..n], now)
    }

    /// Writes every piece that is due to `dev`.
    pub fn release(&mut self, dev: &mut PtyDevice, now: Instant) -> Result<(), SimDeviceError> {
        self.line.release_due(now, |b| dev.write(b)).map(|_| ())
    }

    pub fn next_due(&self) -> Option<Instant> {
        self.line.next_due()
    }

    pub fn line(&self) -> &PacedLine {
        &self.line
    }

    pub fn noise_stats(&self) -> NoiseStats {
        self.noise.stats()
    }

    fn clear(&mut self) {
        self.line.clear();
    }
}

/// The simulated robot's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SimRobotParams {
    /// RF link rate (§12: 19 200 bps).
    pub baud: u32,
    /// Firmware control period; telemetry goes out once per period (T_r = 50 ms).
    pub control_period_ms: u64,
    /// The motor watchdog stops the wheels after this many control periods without a valid
    /// setpoint or keep-alive (3).
    pub watchdog_periods: u32,
    /// Noise on the robot → host direction.
    pub tx_noise: NoiseParams,
    /// Noise on the host → robot direction (flips and drops only; bursts are a transmit thing).
    pub rx_noise: NoiseParams,
    /// Deliver the host's bytes to the firmware when their last bit would have arrived at
    /// `baud` (the host's pty write is instant), so a setpoint takes its time on the wire.
    /// Off: each byte is handled by the poll that reads it (synthetic-time tests).
    pub pace_rx: bool,
}

impl Default for SimRobotParams {
    fn default() -> Self {
        Self {
            baud: super::RF_LINK_BAUD,
            control_period_ms: 50,
            watchdog_periods: 3,
            tx_noise: NoiseParams::default(),
            rx_noise: NoiseParams {
                seed: 2,
                ..NoiseParams::default()
            },
            pace_rx: true,
        }
    }
}

impl SimRobotParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "baud", i64::from(self.baud), 300, 4_000_000);
        v.range_int(
            prefix,
            "control-period-ms",
            i64::try_from(self.control_period_ms).unwrap_or(i64::MAX),
            1,
            1000,
        );
        v.range_int(
            prefix,
            "watchdog-periods",
            i64::from(self.watchdog_periods),
            1,
            100,
        );
        self.tx_noise.validate(&format!("{prefix}.tx-noise"), v);
        self.rx_noise.validate(&format!("{prefix}.rx-noise"), v);
    }

    pub fn control_period(&self) -> Duration {
        Duration::from_millis(self.control_period_ms.max(1))
    }

    pub fn watchdog_timeout(&self) -> Duration {
        self.control_period() * self.watchdog_periods.max(1)
    }
}

/// The robot's sensors at one instant, for a telemetry frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RobotSense {
    pub encoder_left_counts: i32,
    pub encoder_right_counts: i32,
    /// IR ranges, 0.1 mm units (see [`RobotTelemetry::ranges_0p1mm`]).
    pub ranges_0p1mm: [u16; RANGE_COUNT],
    pub low_battery: bool,
    pub motion_error: bool,
}

/// What the simulated firmware drives: the plant-sim's robot model.
pub trait RobotBody {
    /// The firmware loads new setpoints into both LM629s; zero on Stop and on a watchdog stop.
    fn apply(&mut self, setpoint: WheelSetpoint, now: Instant);
    /// The sensors at `now`, for the telemetry frame about to be sent.
    fn sense(&mut self, now: Instant) -> RobotSense;
}

/// Counters of the simulated robot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SimRobotStats {
    pub setpoints: u64,
    pub stops: u64,
    pub keepalives: u64,
    pub watchdog_trips: u64,
    pub telemetry_sent: u64,
    /// Telemetry frames dropped because the line was still busy (never at the defaults).
    pub tx_overruns: u64,
    pub replugs: u64,
    /// Times the device was unplugged (by `unplug` or `replug`).
    pub unplugs: u64,
    /// Telemetry frames the firmware produced while unplugged (lost on the floor).
    pub telemetry_unplugged: u64,
    /// Host bytes dropped because more arrived than the line could have carried.
    pub rx_overruns: u64,
}

/// The robot end of the RF link: decodes host frames, applies them to its [`RobotBody`],
/// enforces the motor watchdog, and sends telemetry every control period.
#[derive(Debug)]
pub struct SimRobot<B: RobotBody> {
    /// `None` while unplugged.
    dev: Option<PtyDevice>,
    link_path: PathBuf,
    params: SimRobotParams,
    body: B,
    decoder: FrameDecoder<HostToRobot>,
    tx: PacedTransmitter,
    rx_noise: NoiseInjector,
    /// The host → robot line's timing (see [`SimRobotParams::pace_rx`]).
    rx_line: PacedLine,
    seq: u16,
    ack_seq: u16,
    last_valid: Option<Instant>,
    status: RobotStatus,
    next_tick: Instant,
    stats: SimRobotStats,
    pending: [u8; RX_CHUNK],
    pending_len: usize,
}

impl<B: RobotBody> SimRobot<B> {
    /// Creates the pty at `link_path`. The first telemetry frame goes out at the first poll.
    pub fn new(
        link_path: impl Into<PathBuf>,
        params: SimRobotParams,
        body: B,
    ) -> Result<Self, SimDeviceError> {
        let link_path = link_path.into();
        Ok(Self {
            dev: Some(PtyDevice::create(&link_path)?),
            link_path,
            params,
            body,
            decoder: FrameDecoder::new(),
            tx: PacedTransmitter::new(params.baud, &params.tx_noise),
            rx_noise: NoiseInjector::new(&params.rx_noise),
            rx_line: PacedLine::new(params.baud.max(1)),
            seq: 0,
            ack_seq: 0,
            last_valid: None,
            status: RobotStatus::default(),
            next_tick: Instant::now(),
            stats: SimRobotStats::default(),
            pending: [0; RX_CHUNK],
            pending_len: 0,
        })
    }

    /// The pty, `None` while unplugged.
    pub fn device(&self) -> Option<&PtyDevice> {
        self.dev.as_ref()
    }
    /// The stable path a reader opens.
    pub fn link_path(&self) -> &Path {
        &self.link_path
    }
    pub fn is_plugged(&self) -> bool {
        self.dev.is_some()
    }
    pub fn body(&self) -> &B {
        &self.body
    }
    pub fn body_mut(&mut self) -> &mut B {
        &mut self.body
    }
    pub fn status(&self) -> RobotStatus {
        self.status
    }
    pub fn stats(&self) -> SimRobotStats {
        SimRobotStats {
            tx_overruns: self.tx.line().overruns(),
            rx_overruns: self.rx_line.overruns(),
            ..self.stats
        }
    }
    /// The host → robot decoder's counters.
    pub fn frame_stats(&self) -> FrameStats {
        *self.decoder.stats()
    }
    pub fn tx_noise_stats(&self) -> NoiseStats {
        self.tx.noise_stats()
    }

    /// One step: takes the host's bytes, applies valid frames, runs the watchdog, sends
    /// telemetry when a control period has passed, releases paced output. Returns when it next
    /// has something to do.
    pub fn poll(&mut self, now: Instant) -> Result<Instant, SimDeviceError> {
        self.take_input(now)?;
        self.check_watchdog(now);
        if now >= self.next_tick {
            self.send_telemetry(now);
            self.next_tick = next_period(self.next_tick, self.params.control_period(), now);
        }
        if let Some(dev) = self.dev.as_mut() {
            self.tx.release(dev, now)?;
        }
        let mut wake = self.next_tick;
        for d in [self.tx.next_due(), self.rx_line.next_due()]
            .into_iter()
            .flatten()
        {
            wake = wake.min(d);
        }
        if let (true, Some(t)) = (
            self.status.has(RobotStatus::MOTORS_ENABLED),
            self.last_valid,
        ) {
            wake = wake.min(t + self.params.watchdog_timeout() + Duration::from_micros(1));
        }
        Ok(wake)
    }

    /// Polls until `shutdown` is set, sleeping in the pty read between steps.
    pub fn run(&mut self, shutdown: &AtomicBool) -> Result<(), SimDeviceError> {
        while !shutdown.load(Ordering::Acquire) {
            let next = self.poll(Instant::now())?;
            let wait = next
                .saturating_duration_since(Instant::now())
                .min(RUN_MAX_WAIT);
            self.wait_for_input(wait)?;
        }
        Ok(())
    }

    /// Unplugs and replugs the device: closes this pty (the reader sees a hang-up) and makes a
    /// new one behind the same symlink. Bytes in flight are lost; the sequence continues.
    pub fn replug(&mut self) -> Result<(), SimDeviceError> {
        // The new pty first, so it gets another device number than the one it replaces and the
        // link is never missing.
        let new = PtyDevice::create(&self.link_path)?;
        if self.dev.replace(new).is_some() {
            self.stats.unplugs += 1;
        }
        self.tx.clear();
        self.rx_line.clear();
        self.decoder.resync();
        self.pending_len = 0;
        self.stats.replugs += 1;
        Ok(())
    }

    /// Pulls the cable: closes the pty (the reader sees a hang-up) and removes the symlink.
    /// The firmware keeps running (its watchdog stops the wheels); its telemetry is lost.
    pub fn unplug(&mut self) {
        if self.dev.take().is_some() {
            self.tx.clear();
            self.rx_line.clear();
            self.decoder.resync();
            self.pending_len = 0;
            self.stats.unplugs += 1;
        }
    }

    /// Plugs the cable back in: a new pty behind the same symlink. No-op when plugged.
    pub fn plug(&mut self) -> Result<(), SimDeviceError> {
        if self.dev.is_none() {
            self.dev = Some(PtyDevice::create(&self.link_path)?);
        }
        Ok(())
    }

    /// Waits up to `wait` for the host's next bytes (they are taken by the next `poll`), so a
    /// caller that owns the loop reacts to a frame as it arrives; sleeps while unplugged.
    pub fn wait_for_input(&mut self, wait: Duration) -> Result<(), SimDeviceError> {
        match self.dev.as_mut() {
            Some(dev) if self.pending_len == 0 => {
                self.pending_len = dev.read(&mut self.pending, wait)?;
            }
            Some(_) => {}
            None => std::thread::sleep(wait),
        }
        Ok(())
    }

    fn take_input(&mut self, now: Instant) -> Result<(), SimDeviceError> {
        for _ in 0..MAX_READS_PER_POLL {
            let n = if self.pending_len > 0 {
                std::mem::take(&mut self.pending_len)
            } else {
                match self.dev.as_mut() {
                    Some(dev) => dev.read(&mut self.pending, Duration::ZERO)?,
                    None => 0,
                }
            };
            if n == 0 {
                break;
            }
            let mut noisy = [0u8; RX_CHUNK];
            let m = self.rx_noise.corrupt(&self.pending[..n], &mut noisy);
            if self.params.pace_rx {
                // Dropped and counted by the line when the host sends faster than the baud rate.
                let _ = self.rx_line.submit(&noisy[..m], now);
            } else {
                self.decode(&noisy[..m], now);
            }
        }
        let mut piece = [0u8; CHUNK_MAX];
        for _ in 0..LINE_QUEUE_CHUNKS {
            let Some((len, arrived)) = self.rx_line.pop_due(now, &mut piece) else {
                break;
            };
            self.decode(&piece[..len], arrived);
        }
        Ok(())
    }

    fn decode(&mut self, bytes: &[u8], at: Instant) {
        for &b in bytes {
            if let Some(r) = self.decoder.push_byte(b) {
                self.handle(r, at);
            }
        }
    }

    fn handle(&mut self, r: Result<Decoded<HostToRobot>, FrameError>, now: Instant) {
        let Ok(Decoded { seq, msg }) = r else {
            return; // counted by the decoder
        };
        self.ack_seq = seq;
        self.last_valid = Some(now);
        match msg {
            HostToRobot::Setpoint(sp) => {
                self.body.apply(sp, now);
                self.status = self
                    .status
                    .with(RobotStatus::MOTORS_ENABLED, true)
                    .with(RobotStatus::WATCHDOG_STOPPED, false)
                    .with(RobotStatus::STOP_LATCHED, false);
                self.stats.setpoints += 1;
            }
            HostToRobot::Stop => {
                self.body.apply(WheelSetpoint::ZERO, now);
                self.status = self
                    .status
                    .with(RobotStatus::MOTORS_ENABLED, false)
                    .with(RobotStatus::STOP_LATCHED, true);
                self.stats.stops += 1;
            }
            HostToRobot::KeepAlive => self.stats.keepalives += 1,
        }
    }

    fn check_watchdog(&mut self, now: Instant) {
        if !self.status.has(RobotStatus::MOTORS_ENABLED) {
            return;
        }
        let Some(t) = self.last_valid else { return };
        if now.saturating_duration_since(t) > self.params.watchdog_timeout() {
            self.body.apply(WheelSetpoint::ZERO, now);
            self.status = self
                .status
                .with(RobotStatus::MOTORS_ENABLED, false)
                .with(RobotStatus::WATCHDOG_STOPPED, true);
            self.stats.watchdog_trips += 1;
        }
    }

    fn send_telemetry(&mut self, now: Instant) {
        let s = self.body.sense(now);
        self.status = self
            .status
            .with(RobotStatus::LOW_BATTERY, s.low_battery)
            .with(RobotStatus::MOTION_ERROR, s.motion_error);
        let msg = RobotToHost::Telemetry(RobotTelemetry {
            status: self.status,
            ack_seq: self.ack_seq,
            encoder_left_counts: s.encoder_left_counts,
            encoder_right_counts: s.encoder_right_counts,
            ranges_0p1mm: s.ranges_0p1mm,
        });
        let mut frame = [0u8; MAX_ENCODED_LEN];
        let n = msg.encode(self.seq, &mut frame);
        self.seq = self.seq.wrapping_add(1);
        if self.dev.is_none() {
            self.stats.telemetry_unplugged += 1;
            return;
        }
        let interval_s = self.params.control_period().as_secs_f64();
        if self.tx.send(&frame[..n], interval_s, now) {
            self.stats.telemetry_sent += 1;
        }
    }
}

/// The next tick of a fixed schedule after `now`: one period on, or, if the caller fell more
/// than a period behind, the first tick after `now` (ticks are skipped, never bunched).
fn next_period(tick: Instant, period: Duration, now: Instant) -> Instant {
    let next = tick + period;
    if next > now {
        return next;
    }
    let behind = now.duration_since(next).as_nanos();
    let p = period.as_nanos().max(1);
    let skip = u32::try_from(behind / p + 1).unwrap_or(u32::MAX);
    next + period * skip
}

/// The simulated vision PC's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SimVisionParams {
    /// Serial rate (§12: 57 600 bps).
    pub baud: u32,
    /// Camera frame rate (§12: 30 frames/s).
    pub frame_rate_hz: f64,
    /// Exposure-to-send latency reported in each frame (ms). The pose source should return the
    /// pose of `now − latency`; 0 makes the pose current.
    pub latency_ms: f64,
    pub noise: NoiseParams,
}

impl Default for SimVisionParams {
    fn default() -> Self {
        Self {
            baud: super::VISION_BAUD,
            frame_rate_hz: f64::from(super::VISION_RATE_HZ),
            latency_ms: 0.0,
            noise: NoiseParams {
                seed: 3,
                ..NoiseParams::default()
            },
        }
    }
}

impl SimVisionParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "baud", i64::from(self.baud), 300, 4_000_000);
        v.range_open_low(prefix, "frame-rate-hz", self.frame_rate_hz, 0.0, 1000.0);
        v.range(prefix, "latency-ms", self.latency_ms, 0.0, 6000.0);
        self.noise.validate(&format!("{prefix}.noise"), v);
    }
}

/// What the camera sees in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// World-frame posture (cm, rad).
    pub pose: Pose,
    /// Detection quality 0..=100.
    pub quality: u8,
}

/// Counters of the simulated vision PC.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SimVisionStats {
    /// Pose frames queued for sending.
    pub frames_sent: u64,
    /// Camera frames in which the source found no robot (nothing sent).
    pub frames_without_pose: u64,
    /// Camera frames skipped because `poll` came more than a frame period late.
    pub frames_late: u64,
    /// Poses that could not be quantised (non-finite or out of range).
    pub encode_errors: u64,
    pub tx_overruns: u64,
    /// Bytes the host wrote to the vision port (it should write none).
    pub bytes_ignored: u64,
    pub replugs: u64,
    /// Times the device was unplugged (by `unplug` or `replug`).
    pub unplugs: u64,
    /// Pose frames the camera produced while unplugged (lost on the floor).
    pub frames_unplugged: u64,
}

/// The vision PC end of its serial link: one pose frame per camera frame from a source
/// callback `(frame number, now) -> Option<PoseSample>`.
#[derive(Debug)]
pub struct SimVision<F: FnMut(u32, Instant) -> Option<PoseSample>> {
    /// `None` while unplugged.
    dev: Option<PtyDevice>,
    link_path: PathBuf,
    params: SimVisionParams,
    source: F,
    tx: PacedTransmitter,
    seq: u16,
    frame: u32,
    /// Time of camera frame 0: the first poll.
    start: Option<Instant>,
    frame_index: u64,
    stats: SimVisionStats,
    scratch: [u8; RX_CHUNK],
}

impl<F: FnMut(u32, Instant) -> Option<PoseSample>> SimVision<F> {
    /// Creates the pty at `link_path`. Camera frame 0 is taken at the first poll.
    pub fn new(
        link_path: impl Into<PathBuf>,
        params: SimVisionParams,
        source: F,
    ) -> Result<Self, SimDeviceError> {
        let link_path = link_path.into();
        Ok(Self {
            dev: Some(PtyDevice::create(&link_path)?),
            link_path,
            params,
            source,
            tx: PacedTransmitter::new(params.baud, &params.noise),
            seq: 0,
            frame: 0,
            start: None,
            frame_index: 0,
            stats: SimVisionStats::default(),
            scratch: [0; RX_CHUNK],
        })
    }

    /// The pty, `None` while unplugged.
    pub fn device(&self) -> Option<&PtyDevice> {
        self.dev.as_ref()
    }
    /// The stable path a reader opens.
    pub fn link_path(&self) -> &Path {
        &self.link_path
    }
    pub fn is_plugged(&self) -> bool {
        self.dev.is_some()
    }
    pub fn stats(&self) -> SimVisionStats {
        SimVisionStats {
            tx_overruns: self.tx.line().overruns(),
            ..self.stats
        }
    }
    pub fn noise_stats(&self) -> NoiseStats {
        self.tx.noise_stats()
    }

    fn frame_period_s(&self) -> f64 {
        let r = self.params.frame_rate_hz;
        if r.is_finite() && r > 0.0 {
            1.0 / r
        } else {
            1.0
        }
    }

    fn frame_time(&self, start: Instant, index: u64) -> Instant {
        start + Duration::from_secs_f64(index as f64 * self.frame_period_s())
    }

    /// One step: sends the camera frame that is due, releases paced output. Returns when it
    /// next has something to do.
    pub fn poll(&mut self, now: Instant) -> Result<Instant, SimDeviceError> {
        let start = *self.start.get_or_insert(now);
        for _ in 0..MAX_READS_PER_POLL {
            let n = match self.dev.as_mut() {
                Some(dev) => dev.read(&mut self.scratch, Duration::ZERO)?,
                None => 0,
            };
            if n == 0 {
                break;
            }
            self.stats.bytes_ignored += n as u64;
        }
        if now >= self.frame_time(start, self.frame_index) {
            self.capture(now);
            self.frame_index += 1;
            while self.frame_time(start, self.frame_index) <= now {
                self.frame_index += 1;
                self.frame = self.frame.wrapping_add(1);
                self.stats.frames_late += 1;
            }
        }
        if let Some(dev) = self.dev.as_mut() {
            self.tx.release(dev, now)?;
        }
        let next = self.frame_time(start, self.frame_index);
        Ok(self.tx.next_due().map_or(next, |d| d.min(next)))
    }

    /// Polls until `shutdown` is set.
    pub fn run(&mut self, shutdown: &AtomicBool) -> Result<(), SimDeviceError> {
        while !shutdown.load(Ordering::Acquire) {
            let next = self.poll(Instant::now())?;
            let wait = next
                .saturating_duration_since(Instant::now())
                .min(RUN_MAX_WAIT);
            std::thread::sleep(wait);
        }
        Ok(())
    }

    /// Unplugs and replugs the device (see [`SimRobot::replug`]).
    pub fn replug(&mut self) -> Result<(), SimDeviceError> {
        let new = PtyDevice::create(&self.link_path)?;
        if self.dev.replace(new).is_some() {
            self.stats.unplugs += 1;
        }
        self.tx.clear();
        self.stats.replugs += 1;
        Ok(())
    }

    /// Pulls the cable: closes the pty (the reader sees a hang-up) and removes the symlink.
    /// The camera keeps counting frames; what it sees meanwhile is lost.
    pub fn unplug(&mut self) {
        if self.dev.take().is_some() {
            self.tx.clear();
            self.stats.unplugs += 1;
        }
    }

    /// Plugs the cable back in: a new pty behind the same symlink. No-op when plugged.
    pub fn plug(&mut self) -> Result<(), SimDeviceError> {
        if self.dev.is_none() {
            self.dev = Some(PtyDevice::create(&self.link_path)?);
        }
        Ok(())
    }

    fn capture(&mut self, now: Instant) {
        let frame = self.frame;
        self.frame = self.frame.wrapping_add(1);
        let Some(sample) = (self.source)(frame, now) else {
            self.stats.frames_without_pose += 1;
            return;
        };
        if self.dev.is_none() {
            // The vision PC sends on, into the void: the receiver sees the gap in the sequence.
            self.seq = self.seq.wrapping_add(1);
            self.stats.frames_unplugged += 1;
            return;
        }
        let latency_s = self.params.latency_ms / 1000.0;
        let Ok(pose) = VisionPose::from_pose(sample.pose, frame, sample.quality, latency_s) else {
            self.stats.encode_errors += 1;
            return;
        };
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = pose.encode(self.seq, &mut out);
        self.seq = self.seq.wrapping_add(1);
        if self.tx.send(&out[..n], self.frame_period_s(), now) {
            self.stats.frames_sent += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame::FrameDecoder;
    use super::super::port::{PortParams, ReconnectingPort};
    use super::super::robot_link::Lm629Velocity;
    use super::*;
    use std::sync::atomic::AtomicU32;

    fn temp_link(name: &str) -> PathBuf {
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir()
            .join(format!("yonder-sim-{}-{n}", std::process::id()))
            .join(name)
    }

    #[test]
    fn paced_line_releases_each_piece_when_its_last_byte_arrives() {
        let mut line = PacedLine::new(19_200);
        let t0 = Instant::now();
        assert!(line.submit(&[1; 29], t0));
        assert!(line.submit(&[2; 16], t0));
        // 29 bytes × 10 bits / 19 200 bps = 15.104 ms; then 16 more: 23.4375 ms.
        assert_eq!(line.next_due(), Some(t0 + Duration::from_nanos(15_104_166)));
        let mut got = Vec::new();
        let n = line
            .release_due(t0 + Duration::from_millis(15), |b| {
                got.push(b.len());
                Ok::<(), ()>(())
            })
            .unwrap();
        assert_eq!((n, got.len()), (0, 0));
        line.release_due(t0 + Duration::from_micros(15_105), |b| {
            got.push(b.len());
            Ok::<(), ()>(())
        })
        .unwrap();
        assert_eq!(got, [29]);
        // Each piece's time is rounded down to whole nanoseconds: 15 104 166 + 8 333 333.
        assert_eq!(line.next_due(), Some(t0 + Duration::from_nanos(23_437_499)));
    }

    #[test]
    fn paced_line_idle_gap_does_not_bank_credit() {
        let mut line = PacedLine::new(57_600);
        let t0 = Instant::now();
        line.submit(&[0; 25], t0);
        let later = t0 + Duration::from_secs(1);
        line.release_due(later, |_| Ok::<(), ()>(())).unwrap();
        line.submit(&[0; 25], later);
        assert_eq!(line.next_due(), Some(later + line.duration(25)));
    }

    #[test]
    fn paced_line_overrun_is_counted_and_all_or_nothing() {
        let mut line = PacedLine::new(300);
        let t0 = Instant::now();
        for _ in 0..LINE_QUEUE_CHUNKS {
            assert!(line.submit(&[7; 10], t0));
        }
        assert!(!line.submit(&[7; 10], t0));
        assert_eq!((line.overruns(), line.queued()), (1, LINE_QUEUE_CHUNKS));
    }

    #[test]
    fn noise_off_is_identity_and_same_seed_same_damage() {
        let input: Vec<u8> = (0..=255).collect();
        let mut out = [0u8; 256];
        let mut quiet = NoiseInjector::new(&NoiseParams::default());
        assert_eq!(quiet.corrupt(&input, &mut out), 256);
        assert_eq!(&out[..], &input[..]);
        assert_eq!(quiet.burst(10.0, &mut [0; CHUNK_MAX]), 0);

        let noisy = NoiseParams {
            seed: 42,
            bit_flip_prob: 0.01,
            byte_drop_prob: 0.01,
            burst_rate_hz: 5.0,
            burst_len_max: 20,
        };
        let run = || {
            let mut n = NoiseInjector::new(&noisy);
            let mut all = Vec::new();
            for _ in 0..200 {
                let mut o = [0u8; 256];
                let k = n.corrupt(&input, &mut o);
                all.extend_from_slice(&o[..k]);
                let mut g = [0u8; CHUNK_MAX];
                let b = n.burst(0.1, &mut g);
                all.extend_from_slice(&g[..b]);
            }
            (all, n.stats())
        };
        let (a, sa) = run();
        let (b, sb) = run();
        assert_eq!((a, sa), (b, sb));
        // 200 × 256 × 8 bits at 1 %: ≈ 4 096 flips; 51 200 bytes at 1 %: ≈ 512 drops;
        // 200 draws at p = 1 − e^(−0.5) ≈ 0.39: ≈ 79 bursts.
        assert!((3_700..4_500).contains(&sa.bits_flipped), "{sa:?}");
        assert!((420..610).contains(&sa.bytes_dropped), "{sa:?}");
        assert!((55..105).contains(&sa.bursts), "{sa:?}");
        assert_eq!(sa.frames, 200);
    }

    #[test]
    fn noise_params_validate_and_clamp() {
        let bad = NoiseParams {
            bit_flip_prob: 2.0,
            burst_len_max: 0,
            ..NoiseParams::default()
        };
        let mut v = Violations::new();
        bad.validate("plant-sim.vision.noise", &mut v);
        assert_eq!(v.list.len(), 2);
        // Unvalidated values never panic: p = 2 is clamped to 1 (every bit flips).
        let mut n = NoiseInjector::new(&bad);
        let mut out = [0u8; 1];
        n.corrupt(&[0x0F], &mut out);
        assert_eq!(out[0], 0xF0);
    }

    #[test]
    fn pty_device_link_points_to_slave_and_is_removed_on_drop() {
        let link = temp_link("robot");
        let dev = PtyDevice::create(&link).unwrap();
        assert_eq!(fs::read_link(&link).unwrap(), dev.slave_path());
        assert!(dev.slave_path().starts_with("/dev/pts"));
        drop(dev);
        assert!(fs::symlink_metadata(&link).is_err(), "link removed");
    }

    #[test]
    fn pty_device_replacement_keeps_the_new_link() {
        let link = temp_link("vision");
        let old = PtyDevice::create(&link).unwrap();
        let new = PtyDevice::create(&link).unwrap();
        drop(old);
        assert_eq!(fs::read_link(&link).unwrap(), new.slave_path());
    }

    #[test]
    fn pty_device_write_without_reader_never_blocks() {
        let mut dev = PtyDevice::create(temp_link("nobody")).unwrap();
        let t0 = Instant::now();
        for _ in 0..2_000 {
            dev.write(&[0x55; 40]).unwrap(); // 80 kB, five times what the kernel buffers
        }
        assert!(dev.stale_flushes() > 0);
        assert!(t0.elapsed() < Duration::from_secs(5));
    }

    #[test]
    fn sim_vision_unplug_removes_the_link_and_plug_restores_it() {
        let link = temp_link("vision");
        let mut v = SimVision::new(&link, SimVisionParams::default(), |k, _| {
            Some(PoseSample {
                pose: Pose {
                    x: f64::from(k),
                    y: 0.0,
                    theta: 0.0,
                },
                quality: 100,
            })
        })
        .unwrap();
        let t0 = Instant::now();
        v.poll(t0).unwrap();
        assert_eq!(v.stats().frames_sent, 1);
        v.unplug();
        assert!(!v.is_plugged() && v.device().is_none());
        assert!(fs::symlink_metadata(&link).is_err(), "link removed");
        // The camera keeps counting frames; they go nowhere.
        v.poll(t0 + Duration::from_millis(100)).unwrap();
        assert!(v.stats().frames_unplugged >= 1, "{:?}", v.stats());
        v.plug().unwrap();
        v.plug().unwrap();
        assert_eq!(
            fs::read_link(&link).unwrap(),
            v.device().unwrap().slave_path()
        );
        assert_eq!((v.stats().unplugs, v.stats().replugs), (1, 0));
    }

    #[test]
    fn sim_robot_unplugged_keeps_its_watchdog_and_loses_telemetry() {
        let link = temp_link("robot");
        let mut robot =
            SimRobot::new(&link, SimRobotParams::default(), Recorder::default()).unwrap();
        let t0 = Instant::now();
        robot.poll(t0).unwrap();
        robot.unplug();
        robot.unplug();
        robot.poll(t0 + Duration::from_millis(60)).unwrap();
        assert_eq!(robot.stats().unplugs, 1);
        assert_eq!(robot.stats().telemetry_unplugged, 1);
        assert!(fs::symlink_metadata(&link).is_err());
        robot.plug().unwrap();
        assert_eq!(robot.link_path(), link.as_path());
        assert!(robot.is_plugged());
    }

    /// A setpoint takes its 16 bytes' time on the 19 200 bps line (8.33 ms) before the firmware
    /// applies it.
    #[test]
    fn sim_robot_paced_rx_applies_a_setpoint_after_its_wire_time() {
        let link = temp_link("robot");
        let mut robot =
            SimRobot::new(&link, SimRobotParams::default(), Recorder::default()).unwrap();
        let mut host = ReconnectingPort::new(PortParams::rf_link(&link));
        assert!(host.connect());
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = HostToRobot::Setpoint(WheelSetpoint::ZERO).encode(0, &mut out);
        host.write_all(&out[..n]).unwrap();
        robot.wait_for_input(Duration::from_secs(5)).unwrap();
        let t0 = Instant::now();
        let wake = robot.poll(t0).unwrap();
        assert_eq!(robot.stats().setpoints, 0, "still on the wire");
        assert_eq!(wake, t0 + Duration::from_nanos(8_333_333));
        robot.poll(wake).unwrap();
        assert_eq!(robot.stats().setpoints, 1);
        assert_eq!(robot.stats().rx_overruns, 0);
    }

    #[test]
    fn next_period_skips_missed_ticks() {
        let t0 = Instant::now();
        let p = Duration::from_millis(50);
        assert_eq!(next_period(t0, p, t0), t0 + p);
        assert_eq!(
            next_period(t0, p, t0 + Duration::from_millis(120)),
            t0 + 3 * p
        );
        assert_eq!(
            next_period(t0, p, t0 + Duration::from_millis(100)),
            t0 + 3 * p
        );
    }

    #[derive(Debug, Default)]
    struct Recorder {
        applied: Vec<WheelSetpoint>,
    }

    impl RobotBody for Recorder {
        fn apply(&mut self, setpoint: WheelSetpoint, _now: Instant) {
            self.applied.push(setpoint);
        }
        fn sense(&mut self, _now: Instant) -> RobotSense {
            RobotSense {
                encoder_left_counts: 10 * self.applied.len() as i32,
                ..RobotSense::default()
            }
        }
    }

    /// Host bytes handled by the poll that reads them, so a test's synthetic clock alone decides
    /// when a frame takes effect.
    fn synthetic_time() -> SimRobotParams {
        SimRobotParams {
            pace_rx: false,
            ..SimRobotParams::default()
        }
    }

    /// Polls with a synthetic time until `done` holds, giving the pty time to carry bytes.
    fn poll_until(
        robot: &mut SimRobot<Recorder>,
        now: Instant,
        done: impl Fn(&SimRobot<Recorder>) -> bool,
    ) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !done(robot) {
            assert!(Instant::now() < deadline, "timed out waiting for the robot");
            robot.poll(now).unwrap();
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// The firmware watchdog stops the wheels when no setpoint or keep-alive came for three
    /// control periods, and a keep-alive holds it off.
    #[test]
    fn sim_robot_watchdog_stops_after_three_periods() {
        let link = temp_link("robot");
        let mut robot = SimRobot::new(&link, synthetic_time(), Recorder::default()).unwrap();
        let mut host = ReconnectingPort::new(PortParams::rf_link(&link));
        assert!(host.connect());
        let sp = WheelSetpoint {
            left: Lm629Velocity(1000),
            right: Lm629Velocity(-1000),
        };
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = HostToRobot::Setpoint(sp).encode(0, &mut out);
        host.write_all(&out[..n]).unwrap();
        let t0 = Instant::now();
        poll_until(&mut robot, t0, |r| r.stats().setpoints == 1);
        assert_eq!(robot.body().applied, [sp]);
        assert!(robot.status().has(RobotStatus::MOTORS_ENABLED));

        let ms = Duration::from_millis;
        robot.poll(t0 + ms(140)).unwrap();
        assert!(robot.status().has(RobotStatus::MOTORS_ENABLED));
        let n = HostToRobot::KeepAlive.encode(1, &mut out);
        host.write_all(&out[..n]).unwrap();
        poll_until(&mut robot, t0 + ms(140), |r| r.stats().keepalives == 1);
        robot.poll(t0 + ms(280)).unwrap();
        assert!(
            robot.status().has(RobotStatus::MOTORS_ENABLED),
            "keep-alive held it"
        );
        robot.poll(t0 + ms(291)).unwrap();
        assert!(robot.status().has(RobotStatus::WATCHDOG_STOPPED));
        assert!(!robot.status().has(RobotStatus::MOTORS_ENABLED));
        assert_eq!(robot.body().applied, [sp, WheelSetpoint::ZERO]);
        assert_eq!(robot.stats().watchdog_trips, 1);

        // A new setpoint clears the watchdog flag; Stop latches.
        let n = HostToRobot::Setpoint(sp).encode(2, &mut out);
        host.write_all(&out[..n]).unwrap();
        poll_until(&mut robot, t0 + ms(300), |r| r.stats().setpoints == 2);
        assert!(!robot.status().has(RobotStatus::WATCHDOG_STOPPED));
        let n = HostToRobot::Stop.encode(3, &mut out);
        host.write_all(&out[..n]).unwrap();
        poll_until(&mut robot, t0 + ms(310), |r| r.stats().stops == 1);
        assert!(robot.status().has(RobotStatus::STOP_LATCHED));
        robot.poll(t0 + ms(2000)).unwrap();
        assert_eq!(
            robot.stats().watchdog_trips,
            1,
            "a stopped robot does not trip"
        );
        assert_eq!(robot.frame_stats().frames_ok, 4);
        assert_eq!(robot.frame_stats().seq_gaps, 0);
    }

    #[test]
    fn sim_robot_sends_telemetry_once_per_period_with_ack() {
        let link = temp_link("robot");
        let mut robot = SimRobot::new(&link, synthetic_time(), Recorder::default()).unwrap();
        let mut host = ReconnectingPort::new(PortParams::rf_link(&link));
        assert!(host.connect());
        let mut out = [0u8; MAX_ENCODED_LEN];
        let n = HostToRobot::KeepAlive.encode(41, &mut out);
        host.write_all(&out[..n]).unwrap();
        let t0 = Instant::now();
        poll_until(&mut robot, t0, |r| r.stats().keepalives == 1);
        // Synthetic time: 10 periods → 10 more telemetry frames, each released 15 ms after
        // it was queued.
        for k in 1..=10u64 {
            let t = t0 + Duration::from_millis(50 * k);
            robot.poll(t).unwrap();
            robot.poll(t + Duration::from_millis(16)).unwrap();
        }
        assert_eq!(robot.stats().telemetry_sent, 11);
        let mut dec = FrameDecoder::<RobotToHost>::new();
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while got.len() < 11 && Instant::now() < deadline {
            host.read_frames(&mut dec, |r| got.push(r.unwrap()));
        }
        assert_eq!(got.len(), 11);
        let seqs: Vec<u16> = got.iter().map(|d| d.seq).collect();
        assert_eq!(seqs, (0..11).collect::<Vec<u16>>());
        let RobotToHost::Telemetry(last) = got[10].msg;
        assert_eq!(last.ack_seq, 41);
    }
}
