//! A launcher's claim on one stack (one bus: root path and prefix), in the directory
//! `{root-path}/{prefix}_launch/`:
//!
//! - `lock`: held with `flock` for the launcher's life, so a second `yonder launch` of the same
//!   stack is refused at once instead of starting services that fail one by one. It also
//!   records who holds it and what the launcher created (the root path and any parent it had to
//!   make), so that only that is removed at the end.
//! - `config.toml` and `map.toml`: the configuration as the launcher validated it (resolved,
//!   every path absolute) and the plant-sim map it loaded. Every service, restarts included,
//!   runs with this snapshot, so editing the file under a running launcher changes nothing
//!   until the next launch.
//!
//! A launcher that stops releases the claim after its services stopped ([`StackClaim::release`]).
//! A launcher that is killed (SIGKILL) cannot: its services get SIGHUP from the kernel
//! (`PR_SET_PDEATHSIG`), shut down as usual, and each one, after dropping its node, calls
//! [`clean_up_after_launcher`]: the last one out finds no live node and removes the domain and
//! the claim, as the launcher would have. They take turns through the same lock.
//!
//! This module must never remove anything it did not create, nor anything while a node of
//! the stack is alive.

use crate::bus::{BusConfig, BusError, RootPath};
use rt_config::StackConfig;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The claim directory of a launcher's services (set by the launcher for its children).
pub const CLAIM_ENV: &str = "YONDER_LAUNCH_CLAIM";
/// The pid of the launcher that started this service.
pub const LAUNCHER_PID_ENV: &str = "YONDER_LAUNCHER_PID";

/// How long a service that outlived its launcher waits for the others' turn at the lock.
const CLEANUP_LOCK_WAIT: Duration = Duration::from_secs(10);

/// Why a stack cannot be claimed.
#[derive(Debug, thiserror::Error)]
pub enum ClaimError {
    /// Another launcher holds the claim.
    #[error(
        "another `yonder launch` (pid {pid}, config {config}) runs this stack (bus {prefix} at \
         {root}): stop it first (Ctrl-C in its terminal, or `kill -INT {pid}`)"
    )]
    AlreadyLaunched {
        pid: u32,
        config: String,
        prefix: String,
        root: String,
    },
    /// The services of a killed launcher are still shutting down and hold the claim.
    #[error(
        "the services of a launcher that is gone (pid {pid}) are still shutting down on bus \
         {prefix} at {root}: start again in a moment"
    )]
    Orphans {
        pid: u32,
        prefix: String,
        root: String,
    },
    /// Services run on the bus without a launcher (systemd, or `yonder run` by hand).
    #[error(
        "services already run on bus {prefix} at {root}: {running}: stop them first (`systemctl \
         stop 'yonder@*'` or Ctrl-C where they run), or use another [stack] prefix"
    )]
    ServicesRunning {
        prefix: String,
        root: String,
        running: String,
    },
    /// The bus could not be inspected.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A file or directory of the claim could not be made.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn io_at(path: &Path) -> impl FnOnce(std::io::Error) -> ClaimError + '_ {
    move |source| ClaimError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What the lock file records: who holds the claim and what the launcher created.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
struct Record {
    pid: u32,
    prefix: String,
    root: PathBuf,
    /// The top-most directory the launcher created for the root path (the root path itself, or
    /// a parent of it); `None` when the root path existed.
    created: Option<PathBuf>,
    /// The configuration file the launcher was given (for messages).
    config: String,
}

impl Record {
    fn render(&self) -> String {
        let one_line = |s: &str| s.replace(['\n', '\r'], "?");
        format!(
            "pid {}\nprefix {}\nroot {}\ncreated {}\nconfig {}\n",
            self.pid,
            self.prefix,
            one_line(&self.root.to_string_lossy()),
            self.created
                .as_ref()
                .map_or("-".to_owned(), |c| one_line(&c.to_string_lossy())),
            one_line(&self.config)
        )
    }

    fn parse(text: &str) -> Option<Self> {
        let mut r = Record::default();
        for line in text.lines() {
            let (key, value) = line.split_once(' ')?;
            match key {
                "pid" => r.pid = value.parse().ok()?,
                "prefix" => r.prefix = value.to_owned(),
                "root" => r.root = PathBuf::from(value),
                "created" if value != "-" => r.created = Some(PathBuf::from(value)),
                "created" => r.created = None,
                "config" => r.config = value.to_owned(),
                _ => {}
            }
        }
        (r.pid != 0 && !r.prefix.is_empty() && r.root.is_absolute()).then_some(r)
    }
}

/// A launcher's claim; see the module documentation. Dropping it without
/// [`StackClaim::release`] leaves the claim for the services to clean up.
#[derive(Debug)]
pub struct StackClaim {
    dir: PathBuf,
    lock: File,
    record: Record,
}

/// `{root-path}/{prefix}_launch`.
pub fn claim_dir(bus: &BusConfig) -> PathBuf {
    bus.root_path.join(format!("{}_launch", bus.prefix))
}

/// Takes `flock(LOCK_EX | LOCK_NB)` on `file`: false when another process holds it.
fn try_lock(file: &File) -> std::io::Result<bool> {
    // SAFETY: flock on a descriptor we own; no memory is involved.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

fn read_record(file: &mut File) -> Option<Record> {
    let mut text = String::new();
    file.rewind().ok()?;
    // The record is a few lines; never read more than a page of a file someone replaced.
    file.take(4096).read_to_string(&mut text).ok()?;
    Record::parse(&text)
}

fn process_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0 && unsafe { libc::kill(pid, 0) } == 0
}

/// The top-most directory that does not exist on the way to `dir`, or `None` if `dir` exists.
fn first_missing(dir: &Path) -> Option<PathBuf> {
    let mut missing = None;
    let mut d = Some(dir);
    while let Some(p) = d {
        if p.exists() {
            break;
        }
        missing = Some(p.to_path_buf());
        d = p.parent();
    }
    missing
}

impl StackClaim {
    /// Claims the stack of `cfg` (given as `config` on the command line) for this process:
    /// refuses at once when another launcher holds it or services already run on the bus, then
    /// writes the configuration snapshot.
    pub fn take(cfg: &StackConfig, config: &Path) -> Result<Self, ClaimError> {
        let bus = crate::stack::bus_config(cfg);
        let root = bus.root_path.clone();
        let created = first_missing(&root);
        std::fs::create_dir_all(&root).map_err(io_at(&root))?;
        let dir = claim_dir(&bus);
        match std::fs::create_dir(&dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(io_at(&dir)(e)),
        }
        let lock_path = dir.join("lock");
        let mut lock = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o644)
            .open(&lock_path)
            .map_err(io_at(&lock_path))?;
        let previous = read_record(&mut lock);
        if !try_lock(&lock).map_err(io_at(&lock_path))? {
            let r = previous.unwrap_or_default();
            let (prefix, root) = (bus.prefix.clone(), root.display().to_string());
            return Err(if process_alive(r.pid) {
                ClaimError::AlreadyLaunched {
                    pid: r.pid,
                    config: r.config,
                    prefix,
                    root,
                }
            } else {
                ClaimError::Orphans {
                    pid: r.pid,
                    prefix,
                    root,
                }
            });
        }
        let record = Record {
            pid: std::process::id(),
            prefix: bus.prefix.clone(),
            root: root.clone(),
            // A claim left behind by launcher that was killed along with its services keeps
            // what that launcher created.
            created: created.or_else(|| {
                previous
                    .filter(|p| p.root == root && p.prefix == bus.prefix)
                    .and_then(|p| p.created)
            }),
            config: config.display().to_string(),
        };
        let claim = Self { dir, lock, record };
        let live = bus.live_nodes()?;
        if !live.is_empty() {
            let running: Vec<String> = live
                .iter()
                .map(|(name, pid)| format!("{name} (pid {pid})"))
                .collect();
            claim.remove_own_files();
            return Err(ClaimError::ServicesRunning {
                prefix: bus.prefix,
                root: root.display().to_string(),
                running: running.join(", "),
            });
        }
        claim.write_record()?;
        claim.write_snapshot(cfg)?;
        Ok(claim)
    }

    fn write_record(&self) -> Result<(), ClaimError> {
        let path = self.dir.join("lock");
        let mut f = &self.lock;
        f.set_len(0)
            .and_then(|()| f.rewind())
            .and_then(|()| f.write_all(self.record.render().as_bytes()))
            .map_err(io_at(&path))
    }

    /// Writes `config.toml` (and `map.toml`) in the claim directory: the validated
    /// configuration, with `plant-sim.map` pointing at the map as it was loaded.
    fn write_snapshot(&self, cfg: &StackConfig) -> Result<(), ClaimError> {
        let mut file = cfg.file().clone();
        if let Some(map) = cfg.plant_sim_map() {
            let path = self.dir.join("map.toml");
            let text = map.to_toml_string().map_err(|e| ClaimError::Io {
                path: path.clone(),
                source: std::io::Error::other(e.to_string()),
            })?;
            std::fs::write(&path, text).map_err(io_at(&path))?;
            file.plant_sim.map = Some(path);
        }
        let path = self.config_path();
        let text = toml::to_string_pretty(&file).map_err(|e| ClaimError::Io {
            path: path.clone(),
            source: std::io::Error::other(e.to_string()),
        })?;
        let head = format!(
            "# The configuration `yonder launch` (pid {}) started with, from {}: its services \
             run with this copy until it stops.\n",
            self.record.pid, self.record.config
        );
        std::fs::write(&path, head + &text).map_err(io_at(&path))
    }

    /// The configuration snapshot every service of this launcher runs with.
    pub fn config_path(&self) -> PathBuf {
        self.dir.join("config.toml")
    }

    /// The environment a service of this launcher gets, so that it can clean up after the
    /// launcher if the launcher is killed.
    pub fn child_env(&self) -> [(&'static str, std::ffi::OsString); 2] {
        [
            (CLAIM_ENV, self.dir.clone().into_os_string()),
            (LAUNCHER_PID_ENV, self.record.pid.to_string().into()),
        ]
    }

    /// Removes the stack's domain (kept if another process still uses it), the claim's files
    /// and what the launcher created, after every service stopped.
    pub fn release(self) -> Result<crate::bus::DomainRemoval, BusError> {
        let bus = BusConfig {
            root_path: self.record.root.clone(),
            prefix: self.record.prefix.clone(),
        };
        clean_up(&self.dir, &self.record, &bus)
    }

    /// The claim's own files, on a claim refused because services run without a launcher.
    fn remove_own_files(&self) {
        remove_claim_files(&self.dir, &self.record);
    }
}

/// The domain (`RootPath::Keep`: the root path goes below, and only if the launcher created
/// it), then the claim's files. A domain still in use by another process (`yonder stats`) is
/// kept with its files; the claim goes anyway.
fn clean_up(
    dir: &Path,
    record: &Record,
    bus: &BusConfig,
) -> Result<crate::bus::DomainRemoval, BusError> {
    let removal = bus.remove_domain_with(RootPath::Keep);
    remove_claim_files(dir, record);
    removal
}

/// The snapshot, the lock file (while it is held), the claim directory, then the directories
/// the launcher created, each only if empty.
fn remove_claim_files(dir: &Path, record: &Record) {
    for f in ["config.toml", "map.toml", "lock"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let _ = std::fs::remove_dir(dir);
    remove_created(&record.root, record.created.as_deref());
}

/// Removes `root` and its parents up to `created` while they are empty.
fn remove_created(root: &Path, created: Option<&Path>) {
    let Some(top) = created else {
        return;
    };
    let mut d = Some(root);
    while let Some(p) = d {
        if !p.starts_with(top) || std::fs::remove_dir(p).is_err() {
            break;
        }
        d = p.parent();
    }
}

/// Called by a service after it dropped its node. When it was started by a launcher that is
/// gone (killed: its services got SIGHUP through `PR_SET_PDEATHSIG`), the last service out
/// removes the domain and the claim as the launcher would have: each takes the claim's lock in
/// turn, and the one that finds no live node on the bus cleans up. Does nothing for a service
/// whose launcher still runs, or that no launcher started. Returns whether it cleaned up.
pub fn clean_up_after_launcher() -> bool {
    let (Some(dir), Some(launcher)) = (
        std::env::var_os(CLAIM_ENV).map(PathBuf::from),
        std::env::var(LAUNCHER_PID_ENV)
            .ok()
            .and_then(|p| p.parse::<u32>().ok()),
    ) else {
        return false;
    };
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    if u32::try_from(parent).ok() == Some(launcher) {
        return false;
    }
    let lock_path = dir.join("lock");
    // Already cleaned up by another service, or never created: nothing to do.
    let Ok(mut lock) = OpenOptions::new().read(true).write(true).open(&lock_path) else {
        return false;
    };
    let deadline = Instant::now() + CLEANUP_LOCK_WAIT;
    loop {
        match try_lock(&lock) {
            Ok(true) => break,
            Ok(false) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
            _ => return false,
        }
    }
    // The file we locked must still be the claim (not one another service removed meanwhile).
    let same = match (lock.metadata(), std::fs::metadata(&lock_path)) {
        (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
        _ => false,
    };
    let Some(record) = read_record(&mut lock).filter(|r| same && r.pid == launcher) else {
        return false;
    };
    let bus = BusConfig {
        root_path: record.root.clone(),
        prefix: record.prefix.clone(),
    };
    match bus.live_nodes() {
        // Another service of the stack is still up: it cleans up when it leaves.
        Ok(live) if !live.is_empty() => false,
        Ok(_) => match clean_up(&dir, &record, &bus) {
            Ok(r) => {
                tracing::info!(
                    "the launcher (pid {launcher}) is gone: removed bus domain {} and its claim \
                     ({} dead node(s) cleaned)",
                    record.prefix,
                    r.dead_nodes_cleaned
                );
                true
            }
            Err(e) => {
                tracing::warn!("the launcher (pid {launcher}) is gone; bus domain kept: {e}");
                false
            }
        },
        Err(e) => {
            tracing::warn!("the launcher (pid {launcher}) is gone; bus domain kept: {e}");
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_round_trips_and_refuses_garbage() {
        let r = Record {
            pid: 42,
            prefix: "sim".into(),
            root: "/tmp/yonder/sim".into(),
            created: Some("/tmp/yonder".into()),
            config: "config/with\nnewline.toml".into(),
        };
        let back = Record::parse(&r.render()).unwrap();
        assert_eq!(back.config, "config/with?newline.toml");
        assert_eq!(
            Record {
                config: r.config.replace('\n', "?"),
                ..r.clone()
            },
            back
        );
        let none = Record { created: None, ..r };
        assert_eq!(Record::parse(&none.render()).unwrap().created, None);
        for bad in ["", "pid x\n", "pid 1\nroot relative\nprefix p\n", "garbage"] {
            assert_eq!(Record::parse(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn remove_created_stops_at_what_was_created_and_at_anything_not_empty() {
        let base = std::env::temp_dir().join(format!("yonder-claim-{}", std::process::id()));
        let root = base.join("a/b/c");
        std::fs::create_dir_all(&root).unwrap();
        std::fs::write(base.join("a/keep"), "x").unwrap();
        remove_created(&root, Some(&base.join("a")));
        assert!(
            !base.join("a/b").exists(),
            "b and c were created and are empty"
        );
        assert!(base.join("a/keep").exists());
        std::fs::create_dir_all(&root).unwrap();
        remove_created(&root, None);
        assert!(root.exists(), "nothing was created");
        std::fs::remove_dir_all(&base).unwrap();
        assert_eq!(first_missing(&root), Some(base.clone()));
    }
}
