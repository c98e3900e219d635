//! Device I/O for the robot PC's serial ports: opens a configured port (8N1, no flow control,
//! through `serialport` without libudev), reads with a timeout into a [`FrameDecoder`], and
//! keeps the port usable when the device vanishes: [`ReconnectingPort`] notices EOF, EIO,
//! ENXIO or a hang-up (USB adapter pulled, pseudo-terminal closed), and reopens the same path
//! with exponential backoff while the caller keeps calling `read`. Never panics on an I/O
//! error: every failure is a counted value.
//!
//! This is the imperative shell; the protocols it carries are pure (`frame`, `robot_link`,
//! `vision`).

use super::frame::{Decoded, FrameDecoder, FrameError, WireMessage};
pub use rt_config::serial::PortParams;
use serde::Serialize;
use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits, TTYPort};
use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

/// Bytes read per `read_frames` call at most: 64 ms of traffic at 57 600 bps.
pub const READ_CHUNK: usize = 368;

/// Why the port is down or an operation failed. `Copy`, so a service loop can keep the last
/// one and publish it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PortError {
    /// Opening (or configuring) the device failed: absent, busy, or not a tty.
    #[error("cannot open the device: {0:?}")]
    Open(serialport::ErrorKind),
    /// The device reported end of file: the far end of a pseudo-terminal closed.
    #[error("the device closed (end of file)")]
    Eof,
    /// A read failed: EIO, ENXIO, a hang-up, or another I/O error.
    #[error("read failed: {0:?}")]
    Read(io::ErrorKind),
    /// A write failed for a reason other than its timeout.
    #[error("write failed: {0:?}")]
    Write(io::ErrorKind),
    /// A write could not proceed within `write-timeout-ms`; the port stays open.
    #[error("write timed out")]
    WriteTimeout,
    /// The port is down and waiting for its next reopen attempt.
    #[error("the port is not connected")]
    NotConnected,
}

/// Counters of one port, for the service to publish.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PortStats {
    /// Successful opens, the first one included.
    pub opens: u64,
    /// Successful reopens after the device had vanished.
    pub reconnects: u64,
    /// Times an open port was lost (EOF, EIO, hang-up, write error).
    pub disconnects: u64,
    /// Failed open attempts.
    pub open_failures: u64,
    /// Reads that returned no data within `read-timeout-ms`.
    pub timeouts: u64,
    pub bytes_read: u64,
    pub bytes_written: u64,
    /// Writes that failed (timeouts included).
    pub write_failures: u64,
}

/// What one `read` brought.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadOutcome {
    /// This many bytes arrived.
    Data(usize),
    /// The port is open but nothing arrived within the read timeout.
    Timeout,
    /// The port is down; `read` waited up to the read timeout and will retry opening it.
    Down,
}

/// A serial port that survives its device vanishing and coming back under the same path.
#[derive(Debug)]
pub struct ReconnectingPort {
    params: PortParams,
    port: Option<TTYPort>,
    ever_connected: bool,
    backoff: Duration,
    next_attempt: Instant,
    stats: PortStats,
    last_error: Option<PortError>,
    chunk: [u8; READ_CHUNK],
}

impl ReconnectingPort {
    /// Does not open the device yet: the first `read`, `write_all` or `connect` does.
    pub fn new(params: PortParams) -> Self {
        let backoff = Duration::from_millis(params.reconnect_min_ms.max(1));
        Self {
            params,
            port: None,
            ever_connected: false,
            backoff,
            next_attempt: Instant::now(),
            stats: PortStats::default(),
            last_error: None,
            chunk: [0; READ_CHUNK],
        }
    }

    pub fn params(&self) -> &PortParams {
        &self.params
    }

    pub fn stats(&self) -> PortStats {
        self.stats
    }

    /// The error that last took the port down or failed an operation.
    pub fn last_error(&self) -> Option<PortError> {
        self.last_error
    }

    pub fn is_connected(&self) -> bool {
        self.port.is_some()
    }

    /// Opens the device now if it is down and its backoff has expired; returns whether the port
    /// is open. Never sleeps.
    pub fn connect(&mut self) -> bool {
        if self.port.is_some() {
            return true;
        }
        let now = Instant::now();
        if now < self.next_attempt {
            return false;
        }
        match self.open() {
            Ok(port) => {
                self.port = Some(port);
                self.stats.opens += 1;
                if self.ever_connected {
                    self.stats.reconnects += 1;
                }
                self.ever_connected = true;
                self.backoff = self.min_backoff();
                true
            }
            Err(e) => {
                self.stats.open_failures += 1;
                self.last_error = Some(e);
                self.next_attempt = now + self.backoff;
                self.backoff = (self.backoff * 2).min(self.max_backoff());
                false
            }
        }
    }

    /// Closes the port (as if the device had vanished); the next `read` reopens it.
    pub fn disconnect(&mut self, why: PortError) {
        if self.port.take().is_some() {
            self.stats.disconnects += 1;
            self.last_error = Some(why);
            self.backoff = self.min_backoff();
            self.next_attempt = Instant::now() + self.backoff;
        }
    }

    /// Reads whatever arrives within the read timeout. While the device is down, tries to
    /// reopen it (respecting the backoff) and otherwise sleeps until the next attempt, at most
    /// the read timeout, so a caller's loop never spins.
    pub fn read(&mut self, buf: &mut [u8]) -> ReadOutcome {
        if !self.connect() {
            let now = Instant::now();
            let wait = self
                .next_attempt
                .saturating_duration_since(now)
                .min(self.read_timeout());
            std::thread::sleep(wait);
            if !self.connect() {
                return ReadOutcome::Down;
            }
        }
        let Some(port) = self.port.as_mut() else {
            return ReadOutcome::Down;
        };
        match port.read(buf) {
            Ok(0) if !buf.is_empty() => {
                self.disconnect(PortError::Eof);
                ReadOutcome::Down
            }
            Ok(n) => {
                self.stats.bytes_read += n as u64;
                ReadOutcome::Data(n)
            }
            Err(e) => match e.kind() {
                io::ErrorKind::TimedOut
                | io::ErrorKind::WouldBlock
                | io::ErrorKind::Interrupted => {
                    self.stats.timeouts += 1;
                    ReadOutcome::Timeout
                }
                kind => {
                    self.disconnect(PortError::Read(kind));
                    ReadOutcome::Down
                }
            },
        }
    }

    /// Reads one chunk into `decoder` and calls `on_frame` for every frame it completes. After
    /// the port was lost, the decoder's partial frame is dropped so that it cannot merge with
    /// the next connection's bytes.
    pub fn read_frames<M: WireMessage>(
        &mut self,
        decoder: &mut FrameDecoder<M>,
        on_frame: impl FnMut(Result<Decoded<M>, FrameError>),
    ) -> ReadOutcome {
        let mut chunk = std::mem::replace(&mut self.chunk, [0; READ_CHUNK]);
        let outcome = self.read(&mut chunk);
        match outcome {
            ReadOutcome::Data(n) => decoder.push(&chunk[..n], on_frame),
            ReadOutcome::Down => decoder.resync(),
            ReadOutcome::Timeout => {}
        }
        self.chunk = chunk;
        outcome
    }

    /// Writes all of `bytes`, opening the port first if it is down and its backoff allows.
    pub fn write_all(&mut self, bytes: &[u8]) -> Result<(), PortError> {
        if !self.connect() {
            return Err(PortError::NotConnected);
        }
        let write_timeout = Duration::from_millis(self.params.write_timeout_ms.max(1));
        let read_timeout = self.read_timeout();
        let Some(port) = self.port.as_mut() else {
            return Err(PortError::NotConnected);
        };
        // TTYPort has one timeout for both directions; setting it only stores the value.
        let _ = port.set_timeout(write_timeout);
        let result = port.write_all(bytes);
        let _ = port.set_timeout(read_timeout);
        match result {
            Ok(()) => {
                self.stats.bytes_written += bytes.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                self.stats.write_failures += 1;
                self.last_error = Some(PortError::WriteTimeout);
                Err(PortError::WriteTimeout)
            }
            Err(e) => {
                self.stats.write_failures += 1;
                let err = PortError::Write(e.kind());
                self.disconnect(err);
                Err(err)
            }
        }
    }

    fn open(&self) -> Result<TTYPort, PortError> {
        let path = self.params.path.to_string_lossy();
        let port = serialport::new(path, self.params.baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(self.read_timeout())
            .open_native()
            .map_err(|e| PortError::Open(e.kind))?;
        // Bytes that queued up before this open (a pseudo-terminal keeps them) are stale.
        port.clear(ClearBuffer::Input)
            .map_err(|e| PortError::Open(e.kind))?;
        Ok(port)
    }

    fn read_timeout(&self) -> Duration {
        Duration::from_millis(self.params.read_timeout_ms.max(1))
    }

    fn min_backoff(&self) -> Duration {
        Duration::from_millis(self.params.reconnect_min_ms.max(1))
    }

    fn max_backoff(&self) -> Duration {
        Duration::from_millis(
            self.params
                .reconnect_max_ms
                .max(self.params.reconnect_min_ms)
                .max(1),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_device_counts_open_failures_with_backoff_and_never_panics() {
        let dir = std::env::temp_dir().join(format!("yonder-port-missing-{}", std::process::id()));
        let mut port = ReconnectingPort::new(PortParams {
            path: dir.join("nothing"),
            read_timeout_ms: 5,
            reconnect_min_ms: 1,
            reconnect_max_ms: 4,
            ..PortParams::default()
        });
        let mut buf = [0u8; 16];
        for _ in 0..10 {
            assert_eq!(port.read(&mut buf), ReadOutcome::Down);
        }
        assert!(port.write_all(&[1, 2, 3]).is_err());
        let s = port.stats();
        assert!(s.open_failures >= 3, "{s:?}");
        assert_eq!((s.opens, s.reconnects, s.bytes_read), (0, 0, 0));
        assert!(matches!(port.last_error(), Some(PortError::Open(_))));
        assert!(!port.is_connected());
    }
}
