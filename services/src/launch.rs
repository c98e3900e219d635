//! `yonder launch`: the development supervisor. Claims the stack (`crate::stack_claim`: a
//! second launcher of the same stack, or services already on its bus, are refused at once),
//! starts every configured service as a child process (`yonder run <service> --config
//! SNAPSHOT`, the configuration as the launcher validated it, so editing the file under a
//! running launcher changes nothing), prefixes each output line with `[service] `, restarts a
//! child that exits without being asked to (exponential backoff, restart count in
//! `YONDER_RESTARTS`), gives a service up after `[launch] restart-limit` quick failures in a
//! row, and on SIGINT/SIGTERM stops them all (SIGTERM, then SIGKILL after the stop timeout) and
//! removes the stack's iceoryx2 domain and what the launcher created.
//!
//! The supervisor itself ([`Supervisor`]) takes the command builder, the output sink and the
//! [`Shutdown`] handle as arguments, so tests drive it with `sh -c` scripts instead of the
//! real services.
//!
//! Children run in their own process group, so a Ctrl-C in the terminal reaches only the
//! launcher, which then stops them in order; each child also gets SIGHUP if the launcher dies
//! (`PR_SET_PDEATHSIG`), so no service outlives a killed launcher, and the last of them to stop
//! cleans up the domain (`stack_claim::clean_up_after_launcher`).
//!
//! This module must never open the bus while children run (only after they all stopped, to
//! remove the domain), and never blocks on a child: it polls.

use crate::health::RESTARTS_ENV;
use crate::shutdown::Shutdown;
use crate::stack_claim::StackClaim;
use anyhow::Context;
use rt_config::config::LaunchSection;
use rt_config::{ServiceKind, StackConfig};
use std::fmt;
use std::io::{BufRead, BufReader, Read};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, ExitStatus, Stdio};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Longest output line passed on whole; longer lines are split (bounded reader memory).
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// How long [`Supervisor::run`] waits for the output readers after the children stopped
/// (a grandchild may still hold a pipe open).
const READER_JOIN_TIMEOUT: Duration = Duration::from_secs(1);

/// `yonder launch` arguments.
#[derive(Debug, clap::Args)]
pub struct LaunchArgs {
    /// The stack configuration file.
    #[arg(long)]
    pub config: PathBuf,
    /// Start only these services (comma-separated), in this order, instead of
    /// `[stack] services`.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
}

/// Timing of a [`Supervisor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SupervisorSettings {
    /// Delay before the first restart of a service that died.
    pub restart_initial: Duration,
    /// Cap of the doubling restart delay; a child that ran at least this long before dying
    /// counts as healthy, and its next restart waits `restart_initial` again.
    pub restart_max: Duration,
    /// Time between SIGTERM and SIGKILL at shutdown.
    pub stop_timeout: Duration,
    /// How often children are polled.
    pub poll: Duration,
    /// Quick failures in a row (each within `restart_max` of the start, or a failed spawn)
    /// after which a service is given up.
    pub restart_limit: u32,
}

impl From<&LaunchSection> for SupervisorSettings {
    fn from(s: &LaunchSection) -> Self {
        Self {
            restart_initial: Duration::from_millis(s.restart_initial_ms),
            restart_max: Duration::from_millis(s.restart_max_ms),
            stop_timeout: Duration::from_millis(s.stop_timeout_ms),
            poll: Duration::from_millis(20),
            restart_limit: s.restart_limit,
        }
    }
}

impl SupervisorSettings {
    /// The delay before restart number `consecutive + 1` of a run of quick failures:
    /// `restart_initial · 2^consecutive`, at most `restart_max`.
    pub fn backoff(&self, consecutive: u32) -> Duration {
        let factor = 1u32.checked_shl(consecutive.min(31)).unwrap_or(u32::MAX);
        self.restart_initial
            .checked_mul(factor)
            .unwrap_or(self.restart_max)
            .min(self.restart_max)
    }
}

/// Which of a child's streams a line came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Standard output.
    Stdout,
    /// Standard error.
    Stderr,
}

/// Something the supervisor did or saw.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LaunchEvent {
    /// A child was started.
    Started {
        /// Service name.
        service: String,
        /// Its process id.
        pid: u32,
        /// `YONDER_RESTARTS` it was given.
        restarts: u32,
    },
    /// The child process could not be started.
    SpawnFailed {
        /// Service name.
        service: String,
        /// The OS error.
        error: String,
    },
    /// A child exited without being asked to.
    Exited {
        /// Service name.
        service: String,
        /// Its process id.
        pid: u32,
        /// How it ended.
        status: ExitStatus,
        /// How long it ran.
        ran: Duration,
    },
    /// A service failed `failures` times in a row, each soon after its start: it is not
    /// restarted again.
    GaveUp {
        /// Service name.
        service: String,
        /// Quick failures in a row.
        failures: u32,
        /// How the last one ended.
        last: String,
        /// What counts as soon: `restart_max`.
        within: Duration,
    },
    /// A restart is due after `delay`.
    RestartScheduled {
        /// Service name.
        service: String,
        /// `YONDER_RESTARTS` the new child will get.
        restarts: u32,
        /// Wait before starting it.
        delay: Duration,
    },
    /// Shutdown requested: SIGTERM sent to `running` children.
    Stopping {
        /// Children still running.
        running: usize,
    },
    /// A child ended after SIGTERM.
    Stopped {
        /// Service name.
        service: String,
        /// Its process id.
        pid: u32,
        /// How it ended.
        status: ExitStatus,
    },
    /// A child ignored SIGTERM for the stop timeout and was killed.
    Killed {
        /// Service name.
        service: String,
        /// Its process id.
        pid: u32,
    },
}

impl fmt::Display for LaunchEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Started {
                service,
                pid,
                restarts,
            } => write!(f, "started {service} (pid {pid}, restarts {restarts})"),
            Self::SpawnFailed { service, error } => {
                write!(f, "cannot start {service}: {error}")
            }
            Self::Exited {
                service,
                pid,
                status,
                ran,
            } => write!(
                f,
                "{service} (pid {pid}) {} after {:.1} s",
                describe(*status),
                ran.as_secs_f64()
            ),
            Self::GaveUp {
                service,
                failures,
                last,
                within,
            } => write!(
                f,
                "{service} failed {failures} times in a row, each within {:.1} s of its start \
                 (last: {last}): not restarting it. Its own messages above say why; fix that \
                 and launch again",
                within.as_secs_f64()
            ),
            Self::RestartScheduled {
                service,
                restarts,
                delay,
            } => write!(
                f,
                "restarting {service} in {} ms (restart {restarts})",
                delay.as_millis()
            ),
            Self::Stopping { running } => {
                write!(f, "stopping: SIGTERM to {running} service(s)")
            }
            Self::Stopped {
                service,
                pid,
                status,
            } => write!(f, "{service} (pid {pid}) stopped: {}", describe(*status)),
            Self::Killed { service, pid } => write!(
                f,
                "{service} (pid {pid}) ignored SIGTERM for the stop timeout: killed"
            ),
        }
    }
}

/// `exited with status 1` / `killed by signal 9 (SIGKILL)`.
fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with status {code}"),
        (None, Some(sig)) => format!("killed by signal {sig}{}", signal_name(sig)),
        (None, None) => "ended".to_owned(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGINT => " (SIGINT)",
        libc::SIGTERM => " (SIGTERM)",
        libc::SIGKILL => " (SIGKILL)",
        libc::SIGSEGV => " (SIGSEGV)",
        libc::SIGABRT => " (SIGABRT)",
        libc::SIGPIPE => " (SIGPIPE)",
        _ => "",
    }
}

/// Where children's lines and the supervisor's events go. Called from reader threads: each
/// call must write its line whole.
pub trait LaunchOutput: Send + Sync {
    /// One line of a child, already prefixed with `[service] `, without the newline.
    fn line(&self, stream: Stream, line: &str);
    /// A supervisor event; by default a `[launch] …` line on stderr.
    fn event(&self, event: &LaunchEvent) {
        self.line(Stream::Stderr, &format!("[launch] {event}"));
    }
}

/// The launcher's own stdout and stderr.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConsoleOutput;

impl LaunchOutput for ConsoleOutput {
    fn line(&self, stream: Stream, line: &str) {
        // Whole lines; a closed terminal or pipe (`| head`) drops them: not the children's
        // problem, and the launcher keeps supervising.
        let stream = match stream {
            Stream::Stdout => crate::output::Stream::Stdout,
            Stream::Stderr => crate::output::Stream::Stderr,
        };
        crate::output::write(stream, format_args!("{line}\n"));
    }
}

/// What happened to one service during a [`Supervisor::run`].
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ServiceReport {
    /// Service name.
    pub name: String,
    /// Processes started.
    pub starts: u32,
    /// Restarts scheduled (= the last `YONDER_RESTARTS` handed out, or the next one).
    pub restarts: u32,
    /// Every restart delay, in order.
    pub delays: Vec<Duration>,
    /// It had to be SIGKILLed at shutdown.
    pub killed: bool,
    /// It failed `restart_limit` times in a row and was given up.
    pub gave_up: bool,
}

/// What a [`Supervisor::run`] did, per service in start order.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LaunchReport {
    /// One entry per supervised service.
    pub services: Vec<ServiceReport>,
}

enum SlotState {
    Running { child: Child, started: Instant },
    Waiting { until: Instant },
    Done,
}

struct Slot {
    state: SlotState,
    /// Quick failures in a row (the backoff exponent is one less).
    consecutive: u32,
    readers: Vec<JoinHandle<()>>,
    report: ServiceReport,
}

/// Starts, watches, restarts and stops a set of child processes; see the module
/// documentation. `B` builds the command of a service (program and arguments; the
/// supervisor adds stdio, environment and process group).
pub struct Supervisor<B> {
    services: Vec<String>,
    settings: SupervisorSettings,
    build: B,
    output: Arc<dyn LaunchOutput>,
}

impl<B> fmt::Debug for Supervisor<B> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Supervisor")
            .field("services", &self.services)
            .field("settings", &self.settings)
            .finish_non_exhaustive()
    }
}

impl<B: FnMut(&str) -> Command> Supervisor<B> {
    /// A supervisor of `services` (started in this order).
    pub fn new(
        services: Vec<String>,
        settings: SupervisorSettings,
        build: B,
        output: Arc<dyn LaunchOutput>,
    ) -> Self {
        assert!(
            settings.restart_initial <= settings.restart_max,
            "restart delay above its cap"
        );
        Self {
            services,
            settings,
            build,
            output,
        }
    }

    /// Runs until `shutdown` is requested, then stops every child and returns. A child that
    /// fails soon after its start (or cannot be started) is retried with backoff, up to
    /// `restart_limit` times in a row; returns early only when every service was given up.
    pub fn run(&mut self, shutdown: &Shutdown) -> LaunchReport {
        let mut slots: Vec<Slot> = self
            .services
            .iter()
            .map(|name| Slot {
                state: SlotState::Waiting {
                    until: Instant::now(),
                },
                consecutive: 0,
                readers: Vec::new(),
                report: ServiceReport {
                    name: name.clone(),
                    ..ServiceReport::default()
                },
            })
            .collect();
        while !shutdown.is_requested() {
            for slot in &mut slots {
                self.step(slot, Instant::now());
            }
            if slots.iter().all(|s| s.report.gave_up) {
                break;
            }
            std::thread::sleep(self.settings.poll);
        }
        self.stop_all(&mut slots);
        LaunchReport {
            services: slots.into_iter().map(|s| s.report).collect(),
        }
    }

    /// Reaps an exited child or starts a due one.
    fn step(&mut self, slot: &mut Slot, now: Instant) {
        match &mut slot.state {
            SlotState::Running { child, started } => {
                let ran = started.elapsed();
                let pid = child.id();
                let status = match child.try_wait() {
                    Ok(None) => return,
                    Ok(Some(status)) => status,
                    // ECHILD and the like: the child is gone without a status we can read.
                    Err(_) => ExitStatus::from_raw(0),
                };
                self.output.event(&LaunchEvent::Exited {
                    service: slot.report.name.clone(),
                    pid,
                    status,
                    ran,
                });
                let quick = ran < self.settings.restart_max;
                self.failed(slot, now, quick, describe(status));
            }
            SlotState::Waiting { until } if now >= *until => self.spawn(slot, now),
            SlotState::Waiting { .. } | SlotState::Done => {}
        }
    }

    /// A child ended (or could not start): give it up after `restart_limit` quick failures in
    /// a row, otherwise schedule its restart. A failure after a long run starts a new count.
    fn failed(&mut self, slot: &mut Slot, now: Instant, quick: bool, how: String) {
        slot.consecutive = if quick {
            slot.consecutive.saturating_add(1)
        } else {
            0
        };
        if slot.consecutive >= self.settings.restart_limit {
            slot.report.gave_up = true;
            slot.state = SlotState::Done;
            self.output.event(&LaunchEvent::GaveUp {
                service: slot.report.name.clone(),
                failures: slot.consecutive,
                last: how,
                within: self.settings.restart_max,
            });
            return;
        }
        self.schedule_restart(slot, now);
    }

    fn schedule_restart(&mut self, slot: &mut Slot, now: Instant) {
        let delay = self.settings.backoff(slot.consecutive.saturating_sub(1));
        slot.report.restarts = slot.report.restarts.saturating_add(1);
        slot.report.delays.push(delay);
        self.output.event(&LaunchEvent::RestartScheduled {
            service: slot.report.name.clone(),
            restarts: slot.report.restarts,
            delay,
        });
        slot.state = SlotState::Waiting { until: now + delay };
    }

    fn spawn(&mut self, slot: &mut Slot, now: Instant) {
        let name = slot.report.name.clone();
        let mut cmd = (self.build)(&name);
        // SAFETY: getpid has no preconditions.
        let launcher = unsafe { libc::getpid() };
        cmd.env(RESTARTS_ENV, slot.report.restarts.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Own group: a terminal's Ctrl-C reaches only the launcher, which stops
            // children in order and knows the stop was requested.
            .process_group(0);
        // SAFETY: the closure runs between fork and exec and calls only prctl, getppid and
        // _exit, which are async-signal-safe, and allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                // The launcher's death (even SIGKILL) sends the child SIGHUP, a shutdown
                // request that may come more than once (see `crate::shutdown`).
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGHUP);
                // It may have died before that took effect: then nobody supervises this child.
                if libc::getppid() != launcher {
                    libc::_exit(0);
                }
                Ok(())
            });
        }
        match cmd.spawn() {
            Ok(mut child) => {
                let pid = child.id();
                slot.report.starts += 1;
                slot.readers.retain(|r| !r.is_finished());
                if let Some(out) = child.stdout.take() {
                    self.pump(&mut slot.readers, &name, Stream::Stdout, out);
                }
                if let Some(err) = child.stderr.take() {
                    self.pump(&mut slot.readers, &name, Stream::Stderr, err);
                }
                self.output.event(&LaunchEvent::Started {
                    service: name,
                    pid,
                    restarts: slot.report.restarts,
                });
                slot.state = SlotState::Running {
                    child,
                    started: now,
                };
            }
            Err(e) => {
                let error = e.to_string();
                self.output.event(&LaunchEvent::SpawnFailed {
                    service: name,
                    error: error.clone(),
                });
                self.failed(slot, now, true, format!("cannot start: {error}"));
            }
        }
    }

    /// A thread that forwards `pipe`'s lines to the output with the service prefix.
    fn pump(
        &self,
        readers: &mut Vec<JoinHandle<()>>,
        name: &str,
        stream: Stream,
        pipe: impl Read + Send + 'static,
    ) {
        let output = Arc::clone(&self.output);
        let prefix = format!("[{name}] ");
        let spawned = std::thread::Builder::new()
            .name(format!("{name}-{stream:?}").to_lowercase())
            .spawn(move || forward_lines(pipe, &prefix, stream, output.as_ref()));
        match spawned {
            Ok(handle) => readers.push(handle),
            // Without a reader the pipe closes: the child gets EPIPE and is restarted.
            Err(e) => self.output.line(
                Stream::Stderr,
                &format!("[launch] {name}: cannot start an output reader: {e}"),
            ),
        }
    }

    /// SIGTERM to every running child, SIGKILL to those still running after the stop
    /// timeout, reap all.
    fn stop_all(&mut self, slots: &mut [Slot]) {
        let running = slots
            .iter()
            .filter(|s| matches!(s.state, SlotState::Running { .. }))
            .count();
        self.output.event(&LaunchEvent::Stopping { running });
        for slot in slots.iter_mut() {
            match &slot.state {
                SlotState::Running { child, .. } => signal_group(child.id(), libc::SIGTERM),
                _ => slot.state = SlotState::Done,
            }
        }
        let deadline = Instant::now() + self.settings.stop_timeout;
        loop {
            let mut left = 0;
            for slot in slots.iter_mut() {
                if let SlotState::Running { child, .. } = &mut slot.state {
                    match child.try_wait() {
                        Ok(None) => left += 1,
                        result => {
                            let status = result.ok().flatten().unwrap_or(ExitStatus::from_raw(0));
                            self.output.event(&LaunchEvent::Stopped {
                                service: slot.report.name.clone(),
                                pid: child.id(),
                                status,
                            });
                            slot.state = SlotState::Done;
                        }
                    }
                }
            }
            if left == 0 || Instant::now() >= deadline {
                break;
            }
            std::thread::sleep(self.settings.poll.min(Duration::from_millis(10)));
        }
        for slot in slots.iter_mut() {
            if let SlotState::Running { child, .. } = &mut slot.state {
                let pid = child.id();
                signal_group(pid, libc::SIGKILL);
                // SIGKILL cannot be ignored: this wait ends.
                let _ = child.wait();
                slot.report.killed = true;
                self.output.event(&LaunchEvent::Killed {
                    service: slot.report.name.clone(),
                    pid,
                });
            }
            slot.state = SlotState::Done;
        }
        let deadline = Instant::now() + READER_JOIN_TIMEOUT;
        for slot in slots.iter_mut() {
            for r in slot.readers.drain(..) {
                while !r.is_finished() && Instant::now() < deadline {
                    std::thread::sleep(Duration::from_millis(5));
                }
                if r.is_finished() {
                    let _ = r.join();
                }
                // Otherwise a grandchild holds the pipe; the thread ends with it.
            }
        }
    }
}

/// Sends `sig` to the child's process group (the child and anything it forked), or to the
/// child alone if it left its group.
fn signal_group(pid: u32, sig: libc::c_int) {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return;
    };
    // SAFETY: kill has no memory-safety preconditions; the child is not yet reaped, so its
    // pid (and group id) cannot have been reused.
    unsafe {
        if libc::kill(-pid, sig) != 0 {
            libc::kill(pid, sig);
        }
    }
}

/// Forwards every line of `pipe` as `{prefix}{line}` until end of file. Lines longer than
/// [`MAX_LINE_BYTES`] are passed on in pieces; bytes that are not UTF-8 are replaced.
pub fn forward_lines(pipe: impl Read, prefix: &str, stream: Stream, out: &dyn LaunchOutput) {
    let mut reader = BufReader::new(pipe);
    let mut buf = Vec::with_capacity(256);
    let mut line = String::with_capacity(256);
    loop {
        buf.clear();
        match (&mut reader)
            .take(MAX_LINE_BYTES as u64)
            .read_until(b'\n', &mut buf)
        {
            Ok(0) => return,
            Ok(_) => {
                while matches!(buf.last(), Some(b'\n' | b'\r')) {
                    buf.pop();
                }
                line.clear();
                line.push_str(prefix);
                line.push_str(&String::from_utf8_lossy(&buf));
                out.line(stream, &line);
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return,
        }
    }
}

/// `yonder launch`: supervises the configured services until SIGINT/SIGTERM, then removes
/// the stack's iceoryx2 domain. Exit status 0 after a clean stop.
pub fn run(args: &LaunchArgs) -> anyhow::Result<ExitCode> {
    let cfg = StackConfig::load(&args.config)?;
    let services: Vec<String> = if args.only.is_empty() {
        cfg.services().iter().map(|s| s.name().to_owned()).collect()
    } else {
        let mut v = Vec::with_capacity(args.only.len());
        for name in &args.only {
            let kind: ServiceKind = name.parse().context("--only")?;
            if !v.contains(&kind.name().to_owned()) {
                v.push(kind.name().to_owned());
            }
        }
        v
    };
    let exe = std::env::current_exe().context("cannot locate the yonder binary")?;
    let shutdown =
        Shutdown::install_signal_handlers().context("installing the shutdown handlers")?;
    let claim = StackClaim::take(&cfg, &args.config)
        .with_context(|| format!("{}: cannot launch", args.config.display()))?;
    let output: Arc<dyn LaunchOutput> = Arc::new(ConsoleOutput);
    let snapshot = claim.config_path();
    output.line(
        Stream::Stderr,
        &format!(
            "[launch] stack {}: bus {} at {}, services {}; they run with the configuration as \
             loaded now, copied to {}",
            cfg.name(),
            cfg.bus_prefix(),
            cfg.bus_root_path().display(),
            services.join(", "),
            snapshot.display()
        ),
    );
    let env = claim.child_env();
    let build = move |service: &str| {
        let mut c = Command::new(&exe);
        c.arg("run")
            .arg(service)
            .arg("--config")
            .arg(&snapshot)
            .envs(env.iter().map(|(k, v)| (k, v)));
        c
    };
    let mut supervisor = Supervisor::new(
        services,
        SupervisorSettings::from(cfg.launch()),
        build,
        Arc::clone(&output),
    );
    let report = supervisor.run(&shutdown);

    let prefix = cfg.bus_prefix();
    match claim.release() {
        Ok(r) => output.line(
            Stream::Stderr,
            &format!(
                "[launch] stopped; bus domain {prefix} removed ({} dead node(s) cleaned)",
                r.dead_nodes_cleaned
            ),
        ),
        // Another process (e.g. `yonder stats`) still uses the bus: its files are its own.
        Err(e) => output.line(
            Stream::Stderr,
            &format!("[launch] stopped; bus domain kept: {e}"),
        ),
    }
    let gave_up: Vec<&str> = report
        .services
        .iter()
        .filter(|s| s.gave_up)
        .map(|s| s.name.as_str())
        .collect();
    if gave_up.is_empty() {
        Ok(ExitCode::SUCCESS)
    } else {
        output.line(
            Stream::Stderr,
            &format!(
                "[launch] gave up on {}: see their messages above",
                gave_up.join(", ")
            ),
        );
        Ok(ExitCode::FAILURE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, Ordering};

    /// Collects lines and events for assertions.
    #[derive(Default)]
    struct Collect {
        lines: Mutex<Vec<(Stream, String)>>,
        events: Mutex<Vec<LaunchEvent>>,
    }

    impl LaunchOutput for Collect {
        fn line(&self, stream: Stream, line: &str) {
            self.lines.lock().unwrap().push((stream, line.to_owned()));
        }
        fn event(&self, event: &LaunchEvent) {
            self.events.lock().unwrap().push(event.clone());
        }
    }

    impl Collect {
        fn lines_of(&self, stream: Stream) -> Vec<String> {
            let l = self.lines.lock().unwrap();
            l.iter()
                .filter(|(s, _)| *s == stream)
                .map(|(_, t)| t.clone())
                .collect()
        }
        fn events(&self) -> Vec<LaunchEvent> {
            self.events.lock().unwrap().clone()
        }
    }

    fn settings(initial_ms: u64, max_ms: u64, stop_ms: u64) -> SupervisorSettings {
        SupervisorSettings {
            restart_initial: Duration::from_millis(initial_ms),
            restart_max: Duration::from_millis(max_ms),
            stop_timeout: Duration::from_millis(stop_ms),
            poll: Duration::from_millis(5),
            restart_limit: 1000,
        }
    }

    /// Runs a supervisor of `scripts` (service name, `sh -c` script) on a thread until
    /// `until(output)` holds (watchdog: 20 s), then shuts it down and returns the report.
    fn supervise(
        scripts: &[(&str, &str)],
        s: SupervisorSettings,
        until: impl Fn(&Collect) -> bool,
    ) -> (LaunchReport, Arc<Collect>) {
        let out = Arc::new(Collect::default());
        let shutdown = Shutdown::new();
        let names: Vec<String> = scripts.iter().map(|(n, _)| (*n).to_owned()).collect();
        let table: Vec<(String, String)> = scripts
            .iter()
            .map(|(n, c)| ((*n).to_owned(), (*c).to_owned()))
            .collect();
        let handle = {
            let out: Arc<dyn LaunchOutput> = out.clone();
            let shutdown = shutdown.clone();
            std::thread::spawn(move || {
                let build = move |svc: &str| {
                    let script = &table.iter().find(|(n, _)| n == svc).unwrap().1;
                    let mut c = Command::new("sh");
                    c.arg("-c").arg(script);
                    c
                };
                Supervisor::new(names, s, build, out).run(&shutdown)
            })
        };
        let t0 = Instant::now();
        while !until(&out) {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "condition never met; events {:?}, lines {:?}",
                out.events(),
                out.lines.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        shutdown.trigger();
        (handle.join().unwrap(), out)
    }

    fn alive(pid: u32) -> bool {
        // SAFETY: signal 0 only checks existence.
        unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
    }

    fn started_pids(out: &Collect, service: &str) -> Vec<u32> {
        out.events()
            .iter()
            .filter_map(|e| match e {
                LaunchEvent::Started {
                    service: s, pid, ..
                } if s == service => Some(*pid),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn backoff_doubles_from_initial_to_the_cap() {
        let s = settings(200, 5000, 1);
        let d: Vec<u64> = (0..8).map(|n| s.backoff(n).as_millis() as u64).collect();
        assert_eq!(d, vec![200, 400, 800, 1600, 3200, 5000, 5000, 5000]);
        assert_eq!(s.backoff(u32::MAX), Duration::from_millis(5000));
    }

    #[test]
    fn forward_lines_prefixes_splits_and_replaces_bad_utf8() {
        let out = Collect::default();
        let long = "x".repeat(MAX_LINE_BYTES + 10);
        let input = format!("one\r\ntwo\n\nbad \u{fffd}\n{long}\nlast-without-newline");
        let mut bytes = input.into_bytes();
        bytes.extend_from_slice(b"\xff\n");
        forward_lines(&bytes[..], "[svc] ", Stream::Stdout, &out);
        let lines = out.lines_of(Stream::Stdout);
        assert_eq!(lines[0], "[svc] one");
        assert_eq!(lines[1], "[svc] two");
        assert_eq!(lines[2], "[svc] ");
        assert_eq!(lines[3], "[svc] bad \u{fffd}");
        assert_eq!(lines[4].len(), "[svc] ".len() + MAX_LINE_BYTES);
        assert_eq!(lines[5], format!("[svc] {}", "x".repeat(10)));
        assert_eq!(lines[6], "[svc] last-without-newline\u{fffd}");
        assert_eq!(lines.len(), 7);
    }

    #[test]
    fn supervisor_prefixes_each_child_line_with_its_service() {
        let (report, out) = supervise(
            &[
                ("alpha", "echo hello; echo oops >&2; exec sleep 30"),
                ("beta", "echo from beta; exec sleep 30"),
            ],
            settings(50, 400, 2000),
            |o| {
                let out = o.lines_of(Stream::Stdout);
                out.len() >= 2 && !o.lines_of(Stream::Stderr).is_empty()
            },
        );
        let stdout = out.lines_of(Stream::Stdout);
        assert!(stdout.contains(&"[alpha] hello".to_owned()), "{stdout:?}");
        assert!(
            stdout.contains(&"[beta] from beta".to_owned()),
            "{stdout:?}"
        );
        assert_eq!(
            out.lines_of(Stream::Stderr),
            vec!["[alpha] oops".to_owned()]
        );
        assert_eq!(report.services.len(), 2);
        assert!(
            report
                .services
                .iter()
                .all(|s| s.starts == 1 && s.restarts == 0)
        );
    }

    #[test]
    fn supervisor_restarts_dying_child_with_growing_backoff_and_count() {
        let (report, out) = supervise(
            &[("flaky", "echo run $YONDER_RESTARTS; exit 3")],
            settings(20, 80, 1000),
            |o| o.lines_of(Stream::Stdout).len() >= 5,
        );
        let runs = out.lines_of(Stream::Stdout);
        assert_eq!(
            &runs[..5],
            &[
                "[flaky] run 0",
                "[flaky] run 1",
                "[flaky] run 2",
                "[flaky] run 3",
                "[flaky] run 4"
            ]
        );
        let r = &report.services[0];
        let ms: Vec<u128> = r.delays.iter().map(|d| d.as_millis()).collect();
        assert!(ms.len() >= 4, "{ms:?}");
        assert_eq!(&ms[..4], &[20, 40, 80, 80]);
        assert!(r.starts >= 5 && r.restarts >= 4);
        // Every exit was seen with its status and followed by a scheduled restart.
        let events = out.events();
        assert!(events.iter().any(|e| matches!(
            e,
            LaunchEvent::Exited { status, .. } if status.code() == Some(3)
        )));
        assert_eq!(started_pids(&out, "flaky").len() as u32, r.starts);
    }

    #[test]
    fn supervisor_restart_waits_at_least_the_scheduled_delay() {
        let t0 = Instant::now();
        let (report, out) = supervise(
            &[("once", "echo run $YONDER_RESTARTS; exit 1")],
            settings(300, 300, 1000),
            |o| o.lines_of(Stream::Stdout).len() >= 2,
        );
        // Two starts are separated by the 300 ms delay (a lower bound: never earlier).
        assert!(t0.elapsed() >= Duration::from_millis(300));
        assert_eq!(report.services[0].delays[0], Duration::from_millis(300));
        assert!(
            out.lines_of(Stream::Stdout)
                .contains(&"[once] run 1".to_owned())
        );
    }

    #[test]
    fn supervisor_restarts_child_killed_with_sigkill_from_outside() {
        let killed = AtomicBool::new(false);
        let (report, out) = supervise(
            &[("victim", "echo up $YONDER_RESTARTS; exec sleep 30")],
            settings(20, 200, 2000),
            |o| {
                let pids = started_pids(o, "victim");
                // Kill exactly once: a reaped pid may be reused by another process.
                if o.lines_of(Stream::Stdout).len() == 1 && !killed.swap(true, Ordering::SeqCst) {
                    // SAFETY: the pid is our running child: it printed and sleeps for 30 s.
                    unsafe { libc::kill(pids[0] as libc::pid_t, libc::SIGKILL) };
                }
                o.lines_of(Stream::Stdout).len() >= 2
            },
        );
        assert_eq!(
            out.lines_of(Stream::Stdout),
            vec!["[victim] up 0".to_owned(), "[victim] up 1".to_owned()]
        );
        assert!(out.events().iter().any(|e| matches!(
            e,
            LaunchEvent::Exited { status, .. } if status.signal() == Some(libc::SIGKILL)
        )));
        let r = &report.services[0];
        assert_eq!((r.starts, r.restarts), (2, 1));
        let pids = started_pids(&out, "victim");
        assert!(pids.iter().all(|&p| !alive(p)), "{pids:?} still alive");
    }

    #[test]
    fn supervisor_stops_all_children_and_kills_those_ignoring_sigterm() {
        let (report, out) = supervise(
            &[
                ("polite", "echo ready; exec sleep 30"),
                (
                    "stubborn",
                    "trap '' TERM; echo ready; while true; do sleep 0.05; done",
                ),
            ],
            settings(50, 400, 300),
            |o| o.lines_of(Stream::Stdout).len() >= 2,
        );
        let polite = &report.services[0];
        let stubborn = &report.services[1];
        assert!(!polite.killed);
        assert!(stubborn.killed);
        assert_eq!((polite.restarts, stubborn.restarts), (0, 0));
        let events = out.events();
        assert!(events.contains(&LaunchEvent::Stopping { running: 2 }));
        assert!(events.iter().any(|e| matches!(
            e,
            LaunchEvent::Stopped { service, status, .. }
                if service == "polite" && status.signal() == Some(libc::SIGTERM)
        )));
        assert!(events.iter().any(|e| matches!(
            e,
            LaunchEvent::Killed { service, .. } if service == "stubborn"
        )));
        // No process of either group is left (the shell's `sleep` is reaped by init, so
        // give that a moment), and nothing was restarted by the stop.
        for name in ["polite", "stubborn"] {
            for pid in started_pids(&out, name) {
                assert!(!alive(pid), "{name} pid {pid} alive");
                let t0 = Instant::now();
                // SAFETY: signal 0 to a group only checks existence.
                while unsafe { libc::kill(-(pid as libc::pid_t), 0) } == 0 {
                    assert!(t0.elapsed() < Duration::from_secs(5), "{name} group left");
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
    }

    /// Issue 14, finding 6: a service that fails at every start was restarted for ever. It is
    /// given up after `restart_limit` quick failures in a row, with growing delays between
    /// them, while a healthy service beside it keeps running.
    #[test]
    fn supervisor_gives_up_a_service_that_fails_every_start() {
        let mut s = settings(10, 5000, 500);
        s.restart_limit = 4;
        let (report, out) = supervise(
            &[
                ("broken", "echo try $YONDER_RESTARTS; exit 7"),
                ("healthy", "echo up; exec sleep 30"),
            ],
            s,
            |o| {
                o.events()
                    .iter()
                    .any(|e| matches!(e, LaunchEvent::GaveUp { .. }))
            },
        );
        let broken = &report.services[0];
        assert!(broken.gave_up);
        assert_eq!((broken.starts, broken.restarts), (4, 3));
        let ms: Vec<u128> = broken.delays.iter().map(|d| d.as_millis()).collect();
        assert_eq!(ms, vec![10, 20, 40]);
        let healthy = &report.services[1];
        assert!(!healthy.gave_up);
        assert_eq!(healthy.starts, 1);
        let gave_up = out
            .events()
            .into_iter()
            .find(|e| matches!(e, LaunchEvent::GaveUp { .. }))
            .unwrap();
        assert_eq!(
            gave_up.to_string(),
            "broken failed 4 times in a row, each within 5.0 s of its start (last: exited \
             with status 7): not restarting it. Its own messages above say why; fix that and \
             launch again"
        );
        // No fifth start after giving up.
        assert_eq!(started_pids(&out, "broken").len(), 4);
    }

    /// When every service was given up there is nothing left to supervise: `run` returns
    /// without a shutdown request.
    #[test]
    fn supervisor_returns_when_every_service_was_given_up() {
        let mut s = settings(5, 5000, 100);
        s.restart_limit = 3;
        let out = Arc::new(Collect::default());
        let handle = {
            let out: Arc<dyn LaunchOutput> = out.clone();
            std::thread::spawn(move || {
                Supervisor::new(
                    vec!["a".to_owned(), "b".to_owned()],
                    s,
                    |svc: &str| {
                        let mut c = Command::new("sh");
                        c.arg("-c").arg(format!("echo {svc}; exit 1"));
                        c
                    },
                    out,
                )
                .run(&Shutdown::new())
            })
        };
        let t0 = Instant::now();
        while !handle.is_finished() {
            assert!(t0.elapsed() < Duration::from_secs(60), "{:?}", out.events());
            std::thread::sleep(Duration::from_millis(5));
        }
        let report = handle.join().unwrap();
        assert!(report.services.iter().all(|r| r.gave_up && r.starts == 3));
    }

    /// A failure after a run longer than `restart_max` starts a new count: a service that
    /// crashes now and then, but only after running a while, is never given up.
    #[test]
    fn supervisor_keeps_restarting_a_service_that_runs_a_while_each_time() {
        let mut s = settings(5, 50, 500);
        s.restart_limit = 2;
        let (report, out) = supervise(
            &[("sometimes", "echo run $YONDER_RESTARTS; sleep 0.2; exit 1")],
            s,
            |o| o.lines_of(Stream::Stdout).len() >= 4,
        );
        let r = &report.services[0];
        assert!(!r.gave_up);
        assert!(r.starts >= 4);
        assert!(
            !out.events()
                .iter()
                .any(|e| matches!(e, LaunchEvent::GaveUp { .. }))
        );
        // Each restart waits the initial delay again.
        assert!(
            r.delays.iter().all(|d| *d == Duration::from_millis(5)),
            "{:?}",
            r.delays
        );
    }

    #[test]
    fn supervisor_retries_a_program_that_cannot_start() {
        let out = Arc::new(Collect::default());
        let shutdown = Shutdown::new();
        let handle = {
            let out: Arc<dyn LaunchOutput> = out.clone();
            let shutdown = shutdown.clone();
            std::thread::spawn(move || {
                Supervisor::new(
                    vec!["ghost".to_owned()],
                    settings(10, 20, 100),
                    |_: &str| Command::new("/nonexistent/yonder-ghost"),
                    out,
                )
                .run(&shutdown)
            })
        };
        let t0 = Instant::now();
        while out
            .events()
            .iter()
            .filter(|e| matches!(e, LaunchEvent::SpawnFailed { .. }))
            .count()
            < 3
        {
            assert!(t0.elapsed() < Duration::from_secs(20));
            std::thread::sleep(Duration::from_millis(5));
        }
        shutdown.trigger();
        let r = handle.join().unwrap();
        assert_eq!(r.services[0].starts, 0);
        assert!(r.services[0].restarts >= 3);
        assert!(
            r.services[0]
                .delays
                .iter()
                .all(|d| *d <= Duration::from_millis(20))
        );
    }

    #[test]
    fn event_messages_name_the_service_and_what_happened() {
        let e = LaunchEvent::Exited {
            service: "control".into(),
            pid: 42,
            status: ExitStatus::from_raw(libc::SIGKILL),
            ran: Duration::from_millis(1500),
        };
        assert_eq!(
            e.to_string(),
            "control (pid 42) killed by signal 9 (SIGKILL) after 1.5 s"
        );
        let e = LaunchEvent::RestartScheduled {
            service: "control".into(),
            restarts: 2,
            delay: Duration::from_millis(400),
        };
        assert_eq!(e.to_string(), "restarting control in 400 ms (restart 2)");
    }
}
