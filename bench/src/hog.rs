//! CPU load for the lateness benchmark: one busy-looping SCHED_OTHER process per CPU
//! (`yonder-bench hog`, hidden), pinned with rt-config. A hog exits by itself when its parent
//! is gone or its time is up, so a killed benchmark leaves no load behind.

use anyhow::Context;
use rt_config::RtSettings;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct HogArgs {
    /// The CPU to load.
    #[arg(long)]
    pub cpu: usize,
    /// Exit after this many seconds at the latest.
    #[arg(long, default_value_t = 900)]
    pub max_seconds: u64,
}

/// The hog process: spins on `cpu` until its parent exits or `max_seconds` pass.
pub fn run(a: &HogArgs) -> anyhow::Result<()> {
    let rt = rt_config::apply(&RtSettings {
        cpu_affinity: vec![a.cpu],
        ..RtSettings::default()
    })?;
    if !rt.warnings.is_empty() {
        tracing::info!("hog on cpu {}: {rt}", a.cpu);
    }
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    let end = Instant::now() + Duration::from_secs(a.max_seconds);
    let mut x = 0u64;
    loop {
        for _ in 0..1_000_000 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        // SAFETY: as above.
        if unsafe { libc::getppid() } != parent || Instant::now() >= end {
            return Ok(());
        }
    }
}

/// Running hogs; dropping them kills them.
#[derive(Debug)]
pub struct Hogs(Vec<Child>);

impl Hogs {
    /// One hog per CPU in `cpus`. Call from a SCHED_OTHER thread: children inherit the policy.
    pub fn start(cpus: &[usize]) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("locating the yonder-bench binary")?;
        let mut hogs = Self(Vec::new());
        for &cpu in cpus {
            let child = Command::new(&exe)
                .args(["hog", "--cpu", &cpu.to_string()])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .with_context(|| format!("starting a CPU hog on cpu {cpu}"))?;
            hogs.0.push(child);
        }
        // Let them reach full speed (and the scheduler notice them) before measuring.
        std::thread::sleep(Duration::from_millis(200));
        Ok(hogs)
    }
}

impl Drop for Hogs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The online CPUs of this process (its affinity mask).
pub fn online_cpus() -> Vec<usize> {
    rt_config::read_affinity().unwrap_or_else(|_| vec![0])
}
