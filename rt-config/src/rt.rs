//! Real-time set-up of a service: SCHED_FIFO/RR priority, CPU affinity, `mlockall` and a
//! `/dev/cpu_dma_latency` request, each verified by reading it back.
//!
//! [`apply`] affects the *calling thread* (policy, priority, affinity) and the *process*
//! (locked memory, DMA latency). Call it from the thread that will run the loop, at start-up,
//! before spawning threads that should inherit the settings. Never call it inside a loop.
//!
//! When a setting cannot be applied (no permission, CPU absent), `require = false` turns the
//! failure into a warning in the [`RtReport`]; `require = true` returns it as the error.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use teleop::validate::Violations;
use thread_priority::{
    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy, thread_native_id,
    thread_schedule_policy_param,
};

/// The kernel's PM-QoS device: while a process holds it open with a value written, CPUs do
/// not enter idle states whose exit latency exceeds that value.
pub const CPU_DMA_LATENCY_PATH: &str = "/dev/cpu_dma_latency";

/// Highest CPU index `sched_setaffinity` can express with a `cpu_set_t`.
const MAX_CPUS: usize = libc::CPU_SETSIZE as usize;

/// Scheduling policy of the calling thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SchedPolicy {
    /// SCHED_OTHER, the normal time-sharing policy (priority is not used).
    #[default]
    Other,
    /// SCHED_FIFO: runs until it blocks or a higher priority runs.
    Fifo,
    /// SCHED_RR: like FIFO, with a time slice among equal priorities.
    Rr,
}

impl fmt::Display for SchedPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Other => "other",
            Self::Fifo => "fifo",
            Self::Rr => "rr",
        })
    }
}

/// Real-time settings of one service (a `[<service>.rt]` TOML section).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RtSettings {
    /// Scheduling policy of the loop thread. Default `other`.
    pub policy: SchedPolicy,
    /// Static priority 1..=99 for `fifo`/`rr` (ignored for `other`). Default 50, an own
    /// choice: above kernel threads' default 50 is not needed for a 50 ms loop.
    pub priority: u8,
    /// CPUs the loop thread may run on; empty = leave unchanged. Default empty.
    pub cpu_affinity: Vec<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`, so no page fault stalls the loop. Default false.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at this many µs for the process lifetime (0 = no deep idle
    /// states; cyclictest's setting). Default none.
    pub cpu_dma_latency_us: Option<u32>,
    /// Fail start-up when a setting cannot be applied, instead of warning. Default false.
    pub require: bool,
}

impl Default for RtSettings {
    fn default() -> Self {
        Self {
            policy: SchedPolicy::Other,
            priority: 50,
            cpu_affinity: Vec::new(),
            lock_memory: false,
            cpu_dma_latency_us: None,
            require: false,
        }
    }
}

impl RtSettings {
    /// Range-checks every field; keys are reported as `{prefix}.{kebab-key}`.
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "priority", i64::from(self.priority), 1, 99);
        for (i, &cpu) in self.cpu_affinity.iter().enumerate() {
            v.range_int(
                prefix,
                "cpu-affinity",
                i64::try_from(cpu).unwrap_or(i64::MAX),
                0,
                MAX_CPUS as i64 - 1,
            );
            if self.cpu_affinity[..i].contains(&cpu) {
                v.push(
                    teleop::validate::join(prefix, "cpu-affinity"),
                    cpu,
                    "listed twice: list each CPU once",
                );
            }
        }
        if let Some(us) = self.cpu_dma_latency_us {
            v.range_int(prefix, "cpu-dma-latency-us", i64::from(us), 0, 1_000_000);
        }
    }
}

/// A setting that could not be applied or verified. Each message names the setting, the
/// cause and what to do.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The priority is outside 1..=99 for a real-time policy.
    #[error("rt priority = {priority}: must be between 1 and 99 for policy {policy}")]
    PriorityOutOfRange {
        /// Requested policy.
        policy: SchedPolicy,
        /// Requested priority.
        priority: u8,
    },
    /// `pthread_setschedparam` failed.
    #[error(
        "rt policy = {policy}, priority = {priority}: {}: run as root, or grant CAP_SYS_NICE \
         (systemd: LimitRTPRIO={priority} or AmbientCapabilities=CAP_SYS_NICE)",
        errno_text(*.errno)
    )]
    Scheduling {
        /// Requested policy.
        policy: SchedPolicy,
        /// Requested priority.
        priority: u8,
        /// OS error number.
        errno: i32,
    },
    /// The policy/priority read back differ from the requested ones.
    #[error(
        "rt policy = {policy}, priority = {priority}: set without error but the thread runs \
         {actual_policy}/{actual_priority}: report this as a bug"
    )]
    SchedulingNotApplied {
        /// Requested policy.
        policy: SchedPolicy,
        /// Requested priority.
        priority: u8,
        /// Policy read back (`None`: not one of other/fifo/rr).
        actual_policy: PolicyReadBack,
        /// Priority read back.
        actual_priority: i32,
    },
    /// `pthread_getschedparam` failed.
    #[error("rt policy: reading the thread's policy back failed: {}", errno_text(*.errno))]
    SchedulingReadBack {
        /// OS error number.
        errno: i32,
    },
    /// `sched_setaffinity`/`sched_getaffinity` failed.
    #[error(
        "rt cpu-affinity = {cpus:?}: {}: list only CPUs that exist and are allowed for this \
         process (see /sys/devices/system/cpu/online and the cgroup's cpuset)",
        errno_text(*.errno)
    )]
    Affinity {
        /// Requested CPUs.
        cpus: Vec<usize>,
        /// OS error number.
        errno: i32,
    },
    /// The affinity read back differs from the requested one.
    #[error("rt cpu-affinity = {cpus:?}: set without error but the thread may run on {actual:?}")]
    AffinityNotApplied {
        /// Requested CPUs.
        cpus: Vec<usize>,
        /// CPUs read back.
        actual: Vec<usize>,
    },
    /// `mlockall` failed.
    #[error(
        "rt lock-memory = true: mlockall(MCL_CURRENT | MCL_FUTURE): {}: run as root, or grant \
         CAP_IPC_LOCK (systemd: LimitMEMLOCK=infinity)",
        errno_text(*.errno)
    )]
    LockMemory {
        /// OS error number.
        errno: i32,
    },
    /// `/dev/cpu_dma_latency` could not be opened, written or read back.
    #[error(
        "rt cpu-dma-latency-us = {us}: {}: {source}: run as root (the device is root-only) \
         or remove the setting",
        path.display()
    )]
    CpuDmaLatency {
        /// Requested latency, µs.
        us: u32,
        /// Device path.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
}

/// A scheduling policy as read back from the kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyReadBack {
    /// One of the policies [`RtSettings`] can request.
    Known(SchedPolicy),
    /// SCHED_BATCH, SCHED_IDLE or SCHED_DEADLINE.
    Other,
}

impl fmt::Display for PolicyReadBack {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Known(p) => p.fmt(f),
            Self::Other => f.write_str("batch/idle/deadline"),
        }
    }
}

fn errno_text(errno: i32) -> String {
    io::Error::from_raw_os_error(errno).to_string()
}

/// A `/dev/cpu_dma_latency` request. The kernel honours it while the file stays open, so keep
/// the guard for the process lifetime; dropping it withdraws the request.
#[derive(Debug)]
pub struct CpuDmaLatencyGuard {
    file: File,
    requested_us: u32,
    effective_us: i32,
}

impl CpuDmaLatencyGuard {
    /// Requests `us` µs on [`CPU_DMA_LATENCY_PATH`].
    pub fn open(us: u32) -> Result<Self, RtError> {
        Self::open_path(Path::new(CPU_DMA_LATENCY_PATH), us)
    }

    /// Requests `us` µs on the PM-QoS device at `path` (tests use a plain file).
    pub fn open_path(path: &Path, us: u32) -> Result<Self, RtError> {
        let err = |source| RtError::CpuDmaLatency {
            us,
            path: path.to_path_buf(),
            source,
        };
        let value = i32::try_from(us).map_err(|_| {
            err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "value exceeds i32::MAX",
            ))
        })?;
        let file = File::options()
            .read(true)
            .write(true)
            .open(path)
            .map_err(err)?;
        // The kernel takes a binary s32 when exactly 4 bytes are written.
        file.write_all_at(&value.to_ne_bytes(), 0).map_err(err)?;
        // Reading returns the effective (minimum over all holders) request.
        let mut buf = [0u8; 4];
        file.read_exact_at(&mut buf, 0).map_err(err)?;
        Ok(Self {
            file,
            requested_us: us,
            effective_us: i32::from_ne_bytes(buf),
        })
    }

    /// The value this guard requested, µs.
    pub fn requested_us(&self) -> u32 {
        self.requested_us
    }

    /// The system-wide effective value read back right after the request, µs (≤ requested
    /// when another process holds a lower one).
    pub fn effective_us(&self) -> i32 {
        self.effective_us
    }

    /// The open device.
    pub fn file(&self) -> &File {
        &self.file
    }
}

/// What [`apply`] did, read back from the kernel. Keep it alive for the process lifetime: it
/// owns the `/dev/cpu_dma_latency` guard.
#[derive(Debug)]
pub struct RtReport {
    /// Policy of the calling thread after apply.
    pub policy: PolicyReadBack,
    /// Static priority of the calling thread after apply (0 for SCHED_OTHER).
    pub priority: i32,
    /// CPUs the calling thread may run on after apply.
    pub cpu_affinity: Vec<usize>,
    /// `mlockall` succeeded.
    pub memory_locked: bool,
    /// The held DMA-latency request, if configured and granted.
    pub cpu_dma_latency: Option<CpuDmaLatencyGuard>,
    /// Settings that could not be applied while `require = false`.
    pub warnings: Vec<RtError>,
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "policy {}/{}, cpus {:?}, memory {}, cpu_dma_latency ",
            self.policy,
            self.priority,
            self.cpu_affinity,
            if self.memory_locked {
                "locked"
            } else {
                "not locked"
            }
        )?;
        match &self.cpu_dma_latency {
            Some(g) => write!(
                f,
                "{} µs (effective {} µs)",
                g.requested_us(),
                g.effective_us()
            )?,
            None => f.write_str("not held")?,
        }
        for w in &self.warnings {
            write!(f, "; warning: {w}")?;
        }
        Ok(())
    }
}

/// Applies `s` to the calling thread and process and verifies each setting by reading it
/// back. See the module documentation for what `require` changes.
pub fn apply(s: &RtSettings) -> Result<RtReport, RtError> {
    let mut warnings = Vec::new();
    let mut soft = |r: Result<(), RtError>| -> Result<(), RtError> {
        match r {
            Err(e) if !s.require => {
                warnings.push(e);
                Ok(())
            }
            other => other,
        }
    };

    if !s.cpu_affinity.is_empty() {
        soft(set_affinity(&s.cpu_affinity))?;
    }

    let mut memory_locked = false;
    if s.lock_memory {
        soft(lock_memory().map(|()| memory_locked = true))?;
    }

    let mut cpu_dma_latency = None;
    if let Some(us) = s.cpu_dma_latency_us {
        soft(CpuDmaLatencyGuard::open(us).map(|g| cpu_dma_latency = Some(g)))?;
    }

    soft(set_policy(s.policy, s.priority))?;

    let (policy, priority) = read_policy()?;
    Ok(RtReport {
        policy,
        priority,
        cpu_affinity: read_affinity().map_err(|errno| RtError::Affinity {
            cpus: s.cpu_affinity.clone(),
            errno,
        })?,
        memory_locked,
        cpu_dma_latency,
        warnings,
    })
}

fn set_policy(policy: SchedPolicy, priority: u8) -> Result<(), RtError> {
    let realtime = match policy {
        SchedPolicy::Other => None,
        SchedPolicy::Fifo => Some(RealtimeThreadSchedulePolicy::Fifo),
        SchedPolicy::Rr => Some(RealtimeThreadSchedulePolicy::RoundRobin),
    };
    match realtime {
        Some(rt) => {
            let value = priority
                .try_into()
                .ok()
                .filter(|_| (1..=99).contains(&priority))
                .ok_or(RtError::PriorityOutOfRange { policy, priority })?;
            // `set_current_thread_priority` only changes nice under SCHED_OTHER; the policy
            // must be named explicitly.
            thread_priority::set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(rt),
            )
            .map_err(|e| RtError::Scheduling {
                policy,
                priority,
                errno: match e {
                    thread_priority::Error::OS(errno) => errno,
                    _ => libc::EINVAL,
                },
            })?;
        }
        None => {
            let param = libc::sched_param { sched_priority: 0 };
            // SAFETY: pthread_self() is the calling thread, `param` is a valid sched_param.
            let rc = unsafe {
                libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param)
            };
            if rc != 0 {
                return Err(RtError::Scheduling {
                    policy,
                    priority,
                    errno: rc,
                });
            }
        }
    }
    let (actual_policy, actual_priority) = read_policy()?;
    let expected_priority = match policy {
        SchedPolicy::Other => 0,
        _ => i32::from(priority),
    };
    if actual_policy != PolicyReadBack::Known(policy) || actual_priority != expected_priority {
        return Err(RtError::SchedulingNotApplied {
            policy,
            priority,
            actual_policy,
            actual_priority,
        });
    }
    Ok(())
}

/// The calling thread's policy and static priority.
pub fn read_policy() -> Result<(PolicyReadBack, i32), RtError> {
    let (policy, params) =
        thread_schedule_policy_param(thread_native_id()).map_err(|e| match e {
            thread_priority::Error::OS(errno) => RtError::SchedulingReadBack { errno },
            _ => RtError::SchedulingReadBack {
                errno: libc::EINVAL,
            },
        })?;
    let policy = match policy {
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo) => {
            PolicyReadBack::Known(SchedPolicy::Fifo)
        }
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::RoundRobin) => {
            PolicyReadBack::Known(SchedPolicy::Rr)
        }
        ThreadSchedulePolicy::Normal(thread_priority::NormalThreadSchedulePolicy::Other) => {
            PolicyReadBack::Known(SchedPolicy::Other)
        }
        _ => PolicyReadBack::Other,
    };
    Ok((policy, params.sched_priority))
}

fn set_affinity(cpus: &[usize]) -> Result<(), RtError> {
    let fail = |errno| RtError::Affinity {
        cpus: cpus.to_vec(),
        errno,
    };
    // SAFETY: cpu_set_t is a plain bit array; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &cpu in cpus {
        if cpu >= MAX_CPUS {
            return Err(fail(libc::EINVAL));
        }
        // SAFETY: cpu < CPU_SETSIZE, checked above.
        unsafe { libc::CPU_SET(cpu, &mut set) };
    }
    // SAFETY: pid 0 = the calling thread; `set` is a valid cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of_val(&set), &set) };
    if rc != 0 {
        return Err(fail(io::Error::last_os_error().raw_os_error().unwrap_or(0)));
    }
    let actual = read_affinity().map_err(fail)?;
    let mut wanted = cpus.to_vec();
    wanted.sort_unstable();
    wanted.dedup();
    if actual != wanted {
        return Err(RtError::AffinityNotApplied {
            cpus: cpus.to_vec(),
            actual,
        });
    }
    Ok(())
}

/// The CPUs the calling thread may run on, ascending; `Err(errno)` on failure.
pub fn read_affinity() -> Result<Vec<usize>, i32> {
    // SAFETY: all-zero is a valid empty cpu_set_t.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 = the calling thread; `set` is writable and of the size passed.
    let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of_val(&set), &mut set) };
    if rc != 0 {
        return Err(io::Error::last_os_error().raw_os_error().unwrap_or(0));
    }
    // SAFETY: cpu < CPU_SETSIZE for every index tested.
    Ok((0..MAX_CPUS)
        .filter(|&cpu| unsafe { libc::CPU_ISSET(cpu, &set) })
        .collect())
}

fn lock_memory() -> Result<(), RtError> {
    // SAFETY: mlockall takes only flags and has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc != 0 {
        return Err(RtError::LockMemory {
            errno: io::Error::last_os_error().raw_os_error().unwrap_or(0),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_permission(e: &RtError) -> bool {
        matches!(
            e,
            RtError::Scheduling { errno, .. } | RtError::LockMemory { errno }
                if *errno == libc::EPERM || *errno == libc::EACCES
        )
    }

    /// Runs `f` in a fresh thread so that policy and affinity changes die with it.
    fn in_thread<R: Send + 'static>(f: impl FnOnce() -> R + Send + 'static) -> R {
        std::thread::spawn(f).join().expect("test thread panicked")
    }

    #[test]
    fn apply_fifo_in_thread_reads_back_fifo_and_leaves_caller_alone() {
        let s = RtSettings {
            policy: SchedPolicy::Fifo,
            priority: 10,
            require: true,
            ..RtSettings::default()
        };
        let result = in_thread(move || {
            let r = apply(&s);
            // Independent read-back through libc, not through the crate under test.
            // SAFETY: sched_getscheduler(0) queries the calling thread.
            let raw = unsafe { libc::sched_getscheduler(0) };
            (r, raw)
        });
        match result {
            (Err(e), _) if is_permission(&e) => {
                println!("SKIP: SCHED_FIFO not permitted here: {e}");
            }
            (Err(e), _) => panic!("{e}"),
            (Ok(report), raw) => {
                assert_eq!(report.policy, PolicyReadBack::Known(SchedPolicy::Fifo));
                assert_eq!(report.priority, 10);
                assert_eq!(raw, libc::SCHED_FIFO);
                assert!(report.warnings.is_empty());
            }
        }
        let (caller, _) = read_policy().unwrap();
        assert_eq!(caller, PolicyReadBack::Known(SchedPolicy::Other));
    }

    #[test]
    fn apply_rr_then_other_switches_back() {
        let result = in_thread(|| {
            let rr = apply(&RtSettings {
                policy: SchedPolicy::Rr,
                priority: 5,
                require: true,
                ..RtSettings::default()
            })?;
            let other = apply(&RtSettings {
                require: true,
                ..RtSettings::default()
            })?;
            Ok::<_, RtError>((rr.policy, other.policy, other.priority))
        });
        match result {
            Err(e) if is_permission(&e) => println!("SKIP: SCHED_RR not permitted here: {e}"),
            Err(e) => panic!("{e}"),
            Ok((rr, other, prio)) => {
                assert_eq!(rr, PolicyReadBack::Known(SchedPolicy::Rr));
                assert_eq!(other, PolicyReadBack::Known(SchedPolicy::Other));
                assert_eq!(prio, 0);
            }
        }
    }

    #[test]
    fn apply_affinity_reads_back_the_set() {
        let allowed = read_affinity().unwrap();
        let cpu = *allowed.last().unwrap();
        let report = in_thread(move || {
            let r = apply(&RtSettings {
                cpu_affinity: vec![cpu],
                require: true,
                ..RtSettings::default()
            })
            .unwrap();
            (r.cpu_affinity.clone(), read_affinity().unwrap())
        });
        assert_eq!(report.0, vec![cpu]);
        assert_eq!(report.1, vec![cpu]);
        // The caller's own mask is untouched.
        assert_eq!(read_affinity().unwrap(), allowed);
    }

    #[test]
    fn apply_missing_cpu_warns_when_not_required() {
        let report = in_thread(|| {
            apply(&RtSettings {
                cpu_affinity: vec![1000],
                ..RtSettings::default()
            })
            .unwrap()
        });
        assert_eq!(report.warnings.len(), 1);
        let text = report.warnings[0].to_string();
        assert!(text.contains("cpu-affinity = [1000]"), "{text}");
        assert!(report.to_string().contains("warning: rt cpu-affinity"));
    }

    #[test]
    fn apply_missing_cpu_fails_when_required() {
        let err = in_thread(|| {
            apply(&RtSettings {
                cpu_affinity: vec![1000],
                require: true,
                ..RtSettings::default()
            })
            .unwrap_err()
        });
        assert!(
            matches!(&err, RtError::Affinity { cpus, errno } if cpus == &vec![1000] && *errno == libc::EINVAL),
            "{err:?}"
        );
        assert!(err.to_string().starts_with("rt cpu-affinity = [1000]: "));
    }

    #[test]
    fn priority_zero_for_fifo_is_refused() {
        let err = set_policy(SchedPolicy::Fifo, 0).unwrap_err();
        assert!(matches!(
            err,
            RtError::PriorityOutOfRange {
                policy: SchedPolicy::Fifo,
                priority: 0
            }
        ));
    }

    #[test]
    fn lock_memory_locks_pages() {
        match lock_memory() {
            Err(e) if is_permission(&e) => println!("SKIP: mlockall not permitted here: {e}"),
            Err(e) => panic!("{e}"),
            Ok(()) => {
                let status = std::fs::read_to_string("/proc/self/status").unwrap();
                let vm_lck_kb: u64 = status
                    .lines()
                    .find_map(|l| l.strip_prefix("VmLck:"))
                    .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
                    .unwrap();
                // SAFETY: munlockall has no preconditions; undo for the other tests.
                unsafe { libc::munlockall() };
                assert!(vm_lck_kb > 0, "VmLck = {vm_lck_kb} kB after mlockall");
            }
        }
    }

    #[test]
    fn cpu_dma_latency_guard_writes_binary_s32() {
        let dir = std::env::temp_dir().join(format!("rt-config-dma-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cpu_dma_latency");
        std::fs::write(&path, [0xffu8; 4]).unwrap();
        let g = CpuDmaLatencyGuard::open_path(&path, 7).unwrap();
        assert_eq!(g.requested_us(), 7);
        assert_eq!(g.effective_us(), 7);
        drop(g);
        assert_eq!(std::fs::read(&path).unwrap(), 7i32.to_ne_bytes());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn cpu_dma_latency_device_is_held_while_guard_lives() {
        if !Path::new(CPU_DMA_LATENCY_PATH).exists() {
            println!("SKIP: {CPU_DMA_LATENCY_PATH} does not exist here");
            return;
        }
        match CpuDmaLatencyGuard::open(100) {
            Err(RtError::CpuDmaLatency { source, .. })
                if source.kind() == io::ErrorKind::PermissionDenied =>
            {
                println!("SKIP: {CPU_DMA_LATENCY_PATH} not writable here: {source}");
            }
            Err(e) => panic!("{e}"),
            Ok(g) => {
                // The effective value is the minimum over all holders: at most ours.
                assert!(
                    (0..=100).contains(&g.effective_us()),
                    "{}",
                    g.effective_us()
                );
                let pid = std::process::id();
                let fd_dir = std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap();
                let held = fd_dir.filter_map(|e| e.ok()).any(|e| {
                    std::fs::read_link(e.path())
                        .map(|p| p == Path::new(CPU_DMA_LATENCY_PATH))
                        .unwrap_or(false)
                });
                assert!(held, "guard alive but device not open");
            }
        }
    }

    #[test]
    fn missing_dma_device_is_a_named_error() {
        let err = CpuDmaLatencyGuard::open_path(Path::new("/nonexistent/cpu_dma_latency"), 0)
            .unwrap_err();
        let text = err.to_string();
        assert!(text.starts_with("rt cpu-dma-latency-us = 0: /nonexistent/cpu_dma_latency: "));
    }

    #[test]
    fn settings_parse_from_kebab_case_toml_and_reject_unknown_keys() {
        let s: RtSettings = toml::from_str(
            "policy = \"fifo\"\npriority = 80\ncpu-affinity = [1]\nlock-memory = true\n\
             cpu-dma-latency-us = 0\nrequire = true\n",
        )
        .unwrap();
        assert_eq!(s.policy, SchedPolicy::Fifo);
        assert_eq!(s.priority, 80);
        assert_eq!(s.cpu_affinity, vec![1]);
        assert!(s.lock_memory && s.require);
        assert_eq!(s.cpu_dma_latency_us, Some(0));
        assert!(toml::from_str::<RtSettings>("prio = 3").is_err());
        let d: RtSettings = toml::from_str("").unwrap();
        assert_eq!(d, RtSettings::default());
    }

    #[test]
    fn validate_reports_every_bad_field_with_its_path() {
        let mut v = Violations::new();
        RtSettings {
            priority: 0,
            cpu_affinity: vec![1, 1, 5000],
            cpu_dma_latency_us: Some(2_000_000),
            ..RtSettings::default()
        }
        .validate("control.rt", &mut v);
        let text = v.to_string();
        assert!(text.contains("control.rt.priority"), "{text}");
        assert!(text.contains("control.rt.cpu-affinity"), "{text}");
        assert!(text.contains("listed twice"), "{text}");
        assert!(text.contains("control.rt.cpu-dma-latency-us"), "{text}");
        let mut ok = Violations::new();
        RtSettings::default().validate("control.rt", &mut ok);
        assert!(ok.is_empty());
    }
}
