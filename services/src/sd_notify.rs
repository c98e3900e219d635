//! systemd's service notification protocol (`sd_notify(3)`), as much of it as a `Type=notify`
//! unit with `WatchdogSec=` needs: `READY=1` once the loop is about to start, `WATCHDOG=1` from
//! the loop at half the watchdog timeout, `STOPPING=1` on shutdown.
//!
//! A [`Watchdog`] is built once at start-up from the environment systemd sets (`NOTIFY_SOCKET`,
//! `WATCHDOG_USEC`, `WATCHDOG_PID`). Outside systemd (no `NOTIFY_SOCKET`) every call is a
//! no-op, so the same binary runs by hand, under `yonder launch` and under systemd.
//!
//! [`Watchdog::tick`] is called once per loop iteration, including the sub-millisecond polling
//! loops: it compares two integers and returns unless a keep-alive is due, so it makes no
//! system call and never allocates; when one is due it makes one non-blocking `sendto` of a
//! constant message to an address resolved at start-up. Sending to the address every time,
//! instead of connecting once, is what libsystemd does too: it survives `systemctl
//! daemon-reexec`, which re-creates the socket.
//!
//! This module must never block the loop, read the clock (the caller passes `now_ns`, which
//! lets tests drive the cadence), or read the environment after start-up.

use std::ffi::OsStr;
use std::fmt;
use std::io;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};

/// The environment variable naming systemd's notification socket.
pub const NOTIFY_SOCKET_ENV: &str = "NOTIFY_SOCKET";
/// The environment variable with the watchdog timeout, µs.
pub const WATCHDOG_USEC_ENV: &str = "WATCHDOG_USEC";
/// The environment variable with the PID the watchdog applies to.
pub const WATCHDOG_PID_ENV: &str = "WATCHDOG_PID";

const WATCHDOG_MESSAGE: &[u8] = b"WATCHDOG=1";
const STOPPING_MESSAGE: &[u8] = b"STOPPING=1";

/// Why the notification environment could not be used. Start-up only: a service that is
/// under systemd but cannot talk to it would be killed by the watchdog, so this is an error,
/// not a warning.
#[derive(Debug, thiserror::Error)]
pub enum WatchdogFromEnvError {
    /// `NOTIFY_SOCKET` is not a path or an abstract (`@…`) unix socket name we can send to.
    #[error(
        "{NOTIFY_SOCKET_ENV}={value:?}: {reason}: only unix datagram sockets (a path or @name) \
         are supported; run the service with Type=notify from a systemd unit, or unset it"
    )]
    Socket {
        /// The variable's value, lossily decoded.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `WATCHDOG_USEC` is not a positive integer.
    #[error("{WATCHDOG_USEC_ENV}={value:?}: must be a positive number of microseconds")]
    WatchdogUsec {
        /// The variable's value.
        value: String,
    },
    /// `WATCHDOG_PID` is not a process id.
    #[error("{WATCHDOG_PID_ENV}={value:?}: must be a process id")]
    WatchdogPid {
        /// The variable's value.
        value: String,
    },
}

/// A `READY=1`, `STATUS=` or `STOPPING=1` message could not be sent.
#[derive(Debug, thiserror::Error)]
#[error("telling systemd {what} on {socket}: {source}")]
pub struct NotifyError {
    /// The message's first assignment (`READY=1`, `STOPPING=1`).
    pub what: &'static str,
    /// The notification socket, as given in `NOTIFY_SOCKET`.
    pub socket: String,
    /// The OS error.
    pub source: io::Error,
}

/// A `WATCHDOG=1` keep-alive could not be sent. `Copy`: it can occur inside the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("systemd watchdog keep-alive failed: {}", io::Error::from_raw_os_error(*.errno))]
pub struct KeepAliveError {
    /// OS error number of the failed `sendto`.
    pub errno: i32,
}

/// The connection to systemd's notification socket, resolved once.
struct Notifier {
    socket: UnixDatagram,
    addr: SocketAddr,
    /// `NOTIFY_SOCKET` as given, for messages.
    name: String,
}

impl fmt::Debug for Notifier {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Notifier")
            .field("name", &self.name)
            .finish()
    }
}

/// How long `READY=1` and `STOPPING=1` wait for room in a full notification socket: they
/// are sent outside the loop, where waiting is harmless and giving up would cost a restart.
const NOTIFY_WAIT_MS: u32 = 1000;

impl Notifier {
    fn send(&self, message: &[u8]) -> io::Result<()> {
        let n = self.socket.send_to_addr(message, &self.addr)?;
        // A datagram is sent whole or not at all; a short count would be a kernel bug.
        assert_eq!(n, message.len(), "short datagram to the notify socket");
        Ok(())
    }

    /// [`Notifier::send`], waiting up to [`NOTIFY_WAIT_MS`] while the socket is full.
    fn send_waiting(&self, message: &[u8]) -> io::Result<()> {
        let mut waited_ms = 0;
        loop {
            match self.send(message) {
                Err(e) if e.kind() == io::ErrorKind::WouldBlock && waited_ms < NOTIFY_WAIT_MS => {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                    waited_ms += 10;
                }
                other => return other,
            }
        }
    }
}

/// systemd readiness and watchdog for one service process. See the module documentation.
#[derive(Debug)]
pub struct Watchdog {
    notifier: Option<Notifier>,
    /// Keep-alive period = `WATCHDOG_USEC` / 2, ns; `None` when the watchdog is not enabled
    /// for this process.
    interval_ns: Option<i64>,
    /// The earliest `now_ns` at which the next keep-alive is sent.
    next_ns: i64,
    sent: u64,
    failures: u64,
    last_errno: Option<i32>,
}

impl Watchdog {
    /// A watchdog that never sends anything (not under systemd).
    pub fn disabled() -> Self {
        Self {
            notifier: None,
            interval_ns: None,
            next_ns: i64::MAX,
            sent: 0,
            failures: 0,
            last_errno: None,
        }
    }

    /// Reads `NOTIFY_SOCKET`, `WATCHDOG_USEC` and `WATCHDOG_PID` of this process.
    pub fn from_env() -> Result<Self, WatchdogFromEnvError> {
        let socket = std::env::var_os(NOTIFY_SOCKET_ENV);
        let usec = std::env::var_os(WATCHDOG_USEC_ENV);
        let pid = std::env::var_os(WATCHDOG_PID_ENV);
        Self::from_vars(
            socket.as_deref(),
            usec.as_deref(),
            pid.as_deref(),
            std::process::id(),
        )
    }

    /// The same as [`Watchdog::from_env`] with the variables' values given, for process `pid`.
    ///
    /// No `NOTIFY_SOCKET` (or an empty one): disabled. A `WATCHDOG_PID` naming another process
    /// means this process only inherited the environment of the one systemd supervises (a
    /// child of it): it is disabled too, because `NotifyAccess=main` refuses its messages.
    /// Without `WATCHDOG_USEC` readiness and stopping are still reported, keep-alives not.
    pub fn from_vars(
        notify_socket: Option<&OsStr>,
        watchdog_usec: Option<&OsStr>,
        watchdog_pid: Option<&OsStr>,
        pid: u32,
    ) -> Result<Self, WatchdogFromEnvError> {
        let Some(socket) = notify_socket.filter(|s| !s.is_empty()) else {
            return Ok(Self::disabled());
        };
        if let Some(p) = watchdog_pid {
            let owner: u32 = p
                .to_str()
                .and_then(|s| s.trim().parse().ok())
                .ok_or_else(|| WatchdogFromEnvError::WatchdogPid {
                    value: p.to_string_lossy().into_owned(),
                })?;
            if owner != pid {
                return Ok(Self::disabled());
            }
        }
        let interval_ns = match watchdog_usec {
            None => None,
            Some(u) => {
                let usec: u64 = u
                    .to_str()
                    .and_then(|s| s.trim().parse().ok())
                    .filter(|&us| us > 0)
                    .ok_or_else(|| WatchdogFromEnvError::WatchdogUsec {
                        value: u.to_string_lossy().into_owned(),
                    })?;
                // Half the timeout, as sd_watchdog_enabled(3) recommends: one lost or late
                // keep-alive still leaves a second one before systemd gives up.
                Some(i64::try_from(usec.saturating_mul(500)).unwrap_or(i64::MAX))
            }
        };
        let socket_error = |reason: String| WatchdogFromEnvError::Socket {
            value: socket.to_string_lossy().into_owned(),
            reason,
        };
        let bytes = socket.as_bytes();
        let addr = match bytes.first() {
            Some(b'@') => {
                use std::os::linux::net::SocketAddrExt;
                SocketAddr::from_abstract_name(&bytes[1..])
            }
            Some(b'/') => SocketAddr::from_pathname(socket),
            _ => return Err(socket_error("not an absolute path or @name".to_owned())),
        }
        .map_err(|e| socket_error(e.to_string()))?;
        let sock = UnixDatagram::unbound().map_err(|e| socket_error(e.to_string()))?;
        // The loop must never wait for systemd: a full socket buffer is a failed keep-alive,
        // retried shortly, not a stall.
        sock.set_nonblocking(true)
            .map_err(|e| socket_error(e.to_string()))?;
        Ok(Self {
            notifier: Some(Notifier {
                socket: sock,
                addr,
                name: socket.to_string_lossy().into_owned(),
            }),
            interval_ns,
            // The first tick sends at once.
            next_ns: i64::MIN,
            sent: 0,
            failures: 0,
            last_errno: None,
        })
    }

    /// Whether this process talks to systemd at all.
    pub fn is_enabled(&self) -> bool {
        self.notifier.is_some()
    }

    /// The keep-alive period (half of `WatchdogSec=`), ns, when the watchdog is enabled.
    pub fn interval_ns(&self) -> Option<i64> {
        self.notifier.as_ref().and(self.interval_ns)
    }

    /// Keep-alives sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Keep-alives that failed so far, and the OS error of the last failure.
    pub fn failures(&self) -> (u64, Option<i32>) {
        (self.failures, self.last_errno)
    }

    /// `READY=1` with `STATUS=status` (newlines become spaces: a newline would start another
    /// assignment). Call when the loop is about to start: systemd then starts the units
    /// ordered after this one.
    pub fn ready(&mut self, status: &str) -> Result<(), NotifyError> {
        let Some(n) = &self.notifier else {
            return Ok(());
        };
        let message = format!("READY=1\nSTATUS={}", status.replace('\n', " "));
        n.send_waiting(message.as_bytes())
            .map_err(|source| NotifyError {
                what: "READY=1",
                socket: n.name.clone(),
                source,
            })
    }

    /// `STOPPING=1`: the service is shutting down on purpose, so systemd neither waits for
    /// keep-alives nor reports a watchdog failure while it finishes.
    pub fn stopping(&mut self) -> Result<(), NotifyError> {
        let Some(n) = &self.notifier else {
            return Ok(());
        };
        self.next_ns = i64::MAX;
        n.send_waiting(STOPPING_MESSAGE)
            .map_err(|source| NotifyError {
                what: "STOPPING=1",
                socket: n.name.clone(),
                source,
            })
    }

    /// Call once per loop iteration: sends `WATCHDOG=1` when at least one keep-alive period
    /// has passed since the last one (at once on the first call). `Ok(true)` when one was
    /// sent. A failed send is retried after a tenth of the period, so a transient error
    /// (a full socket buffer) costs no more than a few system calls per period.
    #[inline]
    pub fn tick(&mut self, now_ns: i64) -> Result<bool, KeepAliveError> {
        if now_ns < self.next_ns {
            return Ok(false);
        }
        self.keep_alive(now_ns)
    }

    #[cold]
    fn keep_alive(&mut self, now_ns: i64) -> Result<bool, KeepAliveError> {
        let (Some(n), Some(interval_ns)) = (&self.notifier, self.interval_ns) else {
            self.next_ns = i64::MAX;
            return Ok(false);
        };
        match n.send(WATCHDOG_MESSAGE) {
            Ok(()) => {
                self.sent += 1;
                self.next_ns = now_ns.saturating_add(interval_ns);
                Ok(true)
            }
            Err(e) => {
                let errno = e.raw_os_error().unwrap_or(0);
                self.failures += 1;
                self.last_errno = Some(errno);
                self.next_ns = now_ns.saturating_add((interval_ns / 10).max(1));
                Err(KeepAliveError { errno })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A unix datagram socket standing in for systemd's, in its own temporary directory.
    struct FakeSystemd {
        dir: PathBuf,
        socket: UnixDatagram,
    }

    impl FakeSystemd {
        fn new(tag: &str) -> Self {
            let dir = std::env::temp_dir().join(format!(
                "yonder-sd-notify-{tag}-{}-{}",
                std::process::id(),
                crate::clock::monotonic_ns()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            let socket = UnixDatagram::bind(dir.join("notify")).unwrap();
            socket.set_nonblocking(true).unwrap();
            Self { dir, socket }
        }

        fn path(&self) -> PathBuf {
            self.dir.join("notify")
        }

        /// Every datagram received so far.
        fn received(&self) -> Vec<String> {
            let mut out = vec![];
            let mut buf = [0u8; 4096];
            loop {
                match self.socket.recv(&mut buf) {
                    Ok(n) => out.push(String::from_utf8(buf[..n].to_vec()).unwrap()),
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => return out,
                    Err(e) => panic!("{e}"),
                }
            }
        }

        fn watchdog(&self, usec: &str, pid: u32) -> Watchdog {
            let pid_text = pid.to_string();
            Watchdog::from_vars(
                Some(self.path().as_os_str()),
                Some(OsStr::new(usec)),
                Some(OsStr::new(&pid_text)),
                pid,
            )
            .unwrap()
        }
    }

    impl Drop for FakeSystemd {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    #[test]
    fn watchdog_ready_sends_ready_and_status_on_the_socket() {
        let sd = FakeSystemd::new("ready");
        let mut w = sd.watchdog("2000000", 42);
        assert!(w.is_enabled());
        assert_eq!(w.interval_ns(), Some(1_000_000_000));
        w.ready("control: running\npolicy fifo/80").unwrap();
        assert_eq!(
            sd.received(),
            vec!["READY=1\nSTATUS=control: running policy fifo/80".to_owned()]
        );
        w.stopping().unwrap();
        assert_eq!(sd.received(), vec!["STOPPING=1".to_owned()]);
        // After STOPPING=1 no keep-alive is sent any more.
        assert_eq!(w.tick(i64::MAX - 1), Ok(false));
        assert!(sd.received().is_empty());
    }

    #[test]
    fn watchdog_ready_waits_for_room_in_a_full_socket() {
        let sd = FakeSystemd::new("full");
        // Fill systemd's queue from another sender until it refuses.
        let filler = UnixDatagram::unbound().unwrap();
        filler.set_nonblocking(true).unwrap();
        let mut queued = 0;
        while filler.send_to(b"X=1", sd.path()).is_ok() {
            queued += 1;
            assert!(queued < 100_000, "the socket never filled");
        }
        let mut w = sd.watchdog("2000000", 4);
        // A keep-alive does not wait: it fails at once, and is retried later.
        assert!(w.tick(0).is_err());
        let path = sd.path();
        let reader = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(50));
            let sock = &sd.socket;
            let mut got = vec![];
            let mut buf = [0u8; 256];
            let t0 = std::time::Instant::now();
            while !got.iter().any(|m: &String| m.starts_with("READY=1")) {
                match sock.recv(&mut buf) {
                    Ok(n) => got.push(String::from_utf8_lossy(&buf[..n]).into_owned()),
                    Err(_) => std::thread::sleep(std::time::Duration::from_millis(1)),
                }
                assert!(t0.elapsed().as_secs() < 5, "READY=1 never arrived");
            }
            (got.len(), sd)
        });
        w.ready("late").unwrap();
        let (n, _sd) = reader.join().unwrap();
        assert_eq!(n, queued + 1, "{path:?}");
    }

    #[test]
    fn watchdog_keep_alives_come_every_half_timeout_of_an_injected_clock() {
        let sd = FakeSystemd::new("cadence");
        // WatchdogSec=2s: keep-alives every 1 s.
        let mut w = sd.watchdog("2000000", 7);
        let t0 = 5_000_000_000i64;
        let mut sent_at = vec![];
        let mut received = vec![];
        // A 50 ms loop for 10 s of the injected clock, drained as systemd would: the
        // kernel queues only a few datagrams (net.unix.max_dgram_qlen, often 10).
        for k in 0..200 {
            let now = t0 + k * 50_000_000;
            if w.tick(now).unwrap() {
                sent_at.push(now - t0);
            }
            received.extend(sd.received());
        }
        let expected: Vec<i64> = (0..10).map(|s| s * 1_000_000_000).collect();
        assert_eq!(sent_at, expected);
        assert_eq!(received, vec!["WATCHDOG=1".to_owned(); 10]);
        assert_eq!(w.sent(), 10);
        // Just before the next period: nothing; at it: one.
        let last = t0 + 9_000_000_000;
        assert_eq!(w.tick(last + 999_999_999), Ok(false));
        assert_eq!(w.tick(last + 1_000_000_000), Ok(true));
        assert_eq!(sd.received().len(), 1);
    }

    #[test]
    fn watchdog_cadence_follows_the_loop_not_a_fixed_grid() {
        let sd = FakeSystemd::new("late");
        let mut w = sd.watchdog("200000", 7);
        assert_eq!(w.tick(0), Ok(true));
        // A loop that stalled 250 ms sends at once when it resumes, then 100 ms later.
        assert_eq!(w.tick(250_000_000), Ok(true));
        assert_eq!(w.tick(349_999_999), Ok(false));
        assert_eq!(w.tick(350_000_000), Ok(true));
        assert_eq!(sd.received().len(), 3);
    }

    #[test]
    fn watchdog_without_notify_socket_sends_nothing() {
        let sd = FakeSystemd::new("absent");
        let mut w = Watchdog::from_vars(None, None, None, 1).unwrap();
        assert!(!w.is_enabled());
        assert_eq!(w.interval_ns(), None);
        w.ready("x").unwrap();
        for k in 0..100 {
            assert_eq!(w.tick(k * 1_000_000_000), Ok(false));
        }
        w.stopping().unwrap();
        // An empty NOTIFY_SOCKET is the same as none; WATCHDOG_USEC alone does nothing.
        let mut w =
            Watchdog::from_vars(Some(OsStr::new("")), Some(OsStr::new("1000")), None, 1).unwrap();
        assert_eq!(w.tick(0), Ok(false));
        assert!(!w.is_enabled());
        assert!(sd.received().is_empty());
    }

    #[test]
    fn watchdog_from_env_outside_systemd_is_disabled() {
        if std::env::var_os(NOTIFY_SOCKET_ENV).is_some() {
            println!("SKIP: this test process runs under systemd ({NOTIFY_SOCKET_ENV} is set)");
            return;
        }
        let w = Watchdog::from_env().unwrap();
        assert!(!w.is_enabled());
    }

    #[test]
    fn watchdog_for_another_pid_is_disabled_entirely() {
        let sd = FakeSystemd::new("pid");
        let mut w = Watchdog::from_vars(
            Some(sd.path().as_os_str()),
            Some(OsStr::new("2000000")),
            Some(OsStr::new("1234")),
            999,
        )
        .unwrap();
        assert!(!w.is_enabled());
        w.ready("child").unwrap();
        assert_eq!(w.tick(0), Ok(false));
        assert!(sd.received().is_empty());
    }

    #[test]
    fn watchdog_without_watchdog_usec_reports_readiness_only() {
        let sd = FakeSystemd::new("nousec");
        let mut w = Watchdog::from_vars(Some(sd.path().as_os_str()), None, None, 5).unwrap();
        assert!(w.is_enabled());
        assert_eq!(w.interval_ns(), None);
        w.ready("up").unwrap();
        assert_eq!(w.tick(0), Ok(false));
        assert_eq!(w.tick(10_000_000_000), Ok(false));
        assert_eq!(sd.received(), vec!["READY=1\nSTATUS=up".to_owned()]);
    }

    #[test]
    fn watchdog_abstract_socket_name_is_reached() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("yonder-sd-notify-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        let var = format!("@{name}");
        let mut w =
            Watchdog::from_vars(Some(OsStr::new(&var)), Some(OsStr::new("1000")), None, 3).unwrap();
        assert_eq!(w.tick(0), Ok(true));
        let mut buf = [0u8; 64];
        let n = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], WATCHDOG_MESSAGE);
    }

    #[test]
    fn watchdog_bad_environment_is_a_named_error() {
        let path = OsStr::new("/run/systemd/notify");
        let err = Watchdog::from_vars(Some(path), Some(OsStr::new("soon")), None, 1).unwrap_err();
        assert!(
            err.to_string().starts_with("WATCHDOG_USEC=\"soon\": "),
            "{err}"
        );
        let err = Watchdog::from_vars(Some(path), Some(OsStr::new("0")), None, 1).unwrap_err();
        assert!(matches!(err, WatchdogFromEnvError::WatchdogUsec { .. }));
        let err = Watchdog::from_vars(Some(path), None, Some(OsStr::new("me")), 1).unwrap_err();
        assert!(
            err.to_string().starts_with("WATCHDOG_PID=\"me\": "),
            "{err}"
        );
        let err = Watchdog::from_vars(Some(OsStr::new("vsock:2:1234")), None, None, 1).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("NOTIFY_SOCKET=\"vsock:2:1234\": "),
            "{err}"
        );
    }

    #[test]
    fn watchdog_send_failure_is_counted_and_retried_after_a_tenth_period() {
        let sd = FakeSystemd::new("gone");
        let mut w = sd.watchdog("2000000", 9);
        assert_eq!(w.tick(0), Ok(true));
        // systemd's socket disappears (daemon-reexec, or a crash).
        let path = sd.path();
        std::fs::remove_file(&path).unwrap();
        let err = w.tick(1_000_000_000).unwrap_err();
        assert_eq!(err.errno, libc::ENOENT);
        assert_eq!(w.failures(), (1, Some(libc::ENOENT)));
        // No retry before a tenth of the period ...
        assert_eq!(w.tick(1_099_999_999), Ok(false));
        // ... and a re-created socket is reached by the retry.
        let back = UnixDatagram::bind(&path).unwrap();
        assert_eq!(w.tick(1_100_000_000), Ok(true));
        let mut buf = [0u8; 64];
        let n = back.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], WATCHDOG_MESSAGE);
        assert_eq!(w.sent(), 2);
    }
}
