//! Helpers shared by the integration tests that run the real `yonder` binary: temporary
//! directories, stack configs on isolated buses, and children with watchdogs that are killed
//! if they overrun or outlive the test; [`stack`] runs the whole robot-PC stack.

// Each test binary uses a different subset of these helpers.
#![allow(dead_code, clippy::unwrap_used)]

pub mod stack;

use services::bus::BusConfig;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub const YONDER: &str = env!("CARGO_BIN_EXE_yonder");

pub fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// A temporary directory removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!(
            "yonder-{tag}-{}-{}",
            std::process::id(),
            services::clock::monotonic_ns()
        ));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes a stack config for `bus` listing `services` and returns its path.
pub fn write_config(dir: &TempDir, bus: &BusConfig, services: &[&str], extra: &str) -> PathBuf {
    let list: Vec<String> = services.iter().map(|s| format!("{s:?}")).collect();
    let text = format!(
        "[stack]\nname = \"e2e\"\nroot-path = \"{}\"\nprefix = \"{}\"\nservices = [{}]\n{extra}",
        bus.root_path.display(),
        bus.prefix,
        list.join(", ")
    );
    let path = dir.0.join("stack.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs `yonder args…` to completion (watchdog `timeout`); returns status, stdout, stderr.
pub fn run_yonder(args: &[&str], timeout: Duration) -> (ExitStatus, String, String) {
    let child = Command::new(YONDER)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut w = Watched::new(child);
    let status = w.wait(timeout);
    (status, w.stdout(), w.stderr())
}

/// A child whose output is collected by threads (so a full pipe never blocks it) and which
/// is killed if it outlives its watchdog or the test.
pub struct Watched {
    child: Child,
    out: Arc<Mutex<Vec<u8>>>,
    err: Arc<Mutex<Vec<u8>>>,
    readers: Vec<std::thread::JoinHandle<()>>,
}

impl Watched {
    pub fn new(mut child: Child) -> Self {
        let out = Arc::new(Mutex::new(Vec::new()));
        let err = Arc::new(Mutex::new(Vec::new()));
        let mut readers = Vec::new();
        let pump = |mut r: Box<dyn Read + Send>, sink: Arc<Mutex<Vec<u8>>>| {
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = r.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    sink.lock().unwrap().extend_from_slice(&buf[..n]);
                }
            })
        };
        readers.push(pump(Box::new(child.stdout.take().unwrap()), out.clone()));
        readers.push(pump(Box::new(child.stderr.take().unwrap()), err.clone()));
        Self {
            child,
            out,
            err,
            readers,
        }
    }

    /// A child whose output goes elsewhere (a terminal): nothing to collect, the same
    /// watchdog.
    pub fn without_pipes(child: Child) -> Self {
        Self {
            child,
            out: Arc::new(Mutex::new(Vec::new())),
            err: Arc::new(Mutex::new(Vec::new())),
            readers: Vec::new(),
        }
    }

    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.out.lock().unwrap()).into_owned()
    }

    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.err.lock().unwrap()).into_owned()
    }

    pub fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill on our own, not yet reaped, child.
        unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
    }

    /// The child's process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status if it has exited, without waiting.
    pub fn try_status(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().unwrap()
    }

    /// Waits for `cond(stderr)` (watchdog `timeout`).
    pub fn wait_for_stderr(&self, timeout: Duration, cond: impl Fn(&str) -> bool) {
        let t0 = Instant::now();
        while !cond(&self.stderr()) {
            assert!(
                t0.elapsed() < timeout,
                "condition not met in {timeout:?}; stderr:\n{}",
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                for r in self.readers.drain(..) {
                    let _ = r.join();
                }
                return s;
            }
            if t0.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "yonder overran {timeout:?}; stdout:\n{}\nstderr:\n{}",
                    self.stdout(),
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
