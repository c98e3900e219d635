//! Start-up and shutdown shared by every service: configuration, signals, the iceoryx2 node
//! (which cleans up dead nodes and refuses a second instance), real-time settings, health and
//! systemd readiness and watchdog.
//!
//! Every service loop follows the same shape: `Service::start`, create its ports,
//! `svc.ready()`, then per iteration one `svc.watchdog.tick(now)`, and `svc.stopping()` once
//! the loop ends, before `finish`.

use crate::bus::Bus;
use crate::health::{HealthReporter, LoopStats, PortStats};
use crate::sd_notify::Watchdog;
use crate::shutdown::Shutdown;
use crate::stack::{bus_config, health_config};
use anyhow::Context;
use ipc_types::ServiceState;
use rt_config::{RtReport, ServiceKind, StackConfig, StackFile};
use std::path::Path;

/// A started service: everything a loop needs besides its own ports.
#[derive(Debug)]
pub struct Service {
    pub name: &'static str,
    pub cfg: StackConfig,
    pub bus: Bus,
    pub shutdown: Shutdown,
    /// Keeps the `/dev/cpu_dma_latency` request alive for the life of the process.
    pub rt: RtReport,
    /// systemd readiness and keep-alives; a no-op when not started by systemd. The loop calls
    /// `watchdog.tick(now)` once per iteration.
    pub watchdog: Watchdog,
}

impl Service {
    /// Loads the configuration, installs the signal handlers, opens the node and applies the
    /// service's real-time settings (a warning when not permitted, an error when required).
    pub fn start(kind: ServiceKind, config: &Path) -> anyhow::Result<Self> {
        Self::start_with(kind, config, |_| {})
    }

    /// [`Service::start`] with command-line overrides applied to the file before it is
    /// validated (see [`StackConfig::load_with`]). Prints the configuration's warnings that
    /// concern this service.
    pub fn start_with(
        kind: ServiceKind,
        config: &Path,
        edit: impl FnOnce(&mut StackFile),
    ) -> anyhow::Result<Self> {
        let name = kind.name();
        let cfg = StackConfig::load_with(config, edit)?;
        for w in cfg.warnings_for(kind) {
            tracing::warn!("{w}");
        }
        let watchdog = Watchdog::from_env()
            .with_context(|| format!("{name}: reading systemd's notification environment"))?;
        let shutdown = Shutdown::install_signal_handlers()
            .with_context(|| format!("{name}: installing signal handlers"))?;
        let bus = Bus::open(name, &bus_config(&cfg))
            .with_context(|| format!("{name}: opening the bus"))?;
        let report = bus.open_report();
        if report.dead_nodes_cleaned > 0 {
            tracing::info!(
                "cleaned up {} dead node(s) of an earlier run",
                report.dead_nodes_cleaned
            );
        }
        let rt = rt_config::apply(cfg.rt(kind))
            .with_context(|| format!("{name}: applying [{name}.rt]"))?;
        tracing::info!(
            "stack {} architecture {} on {} (prefix {}); {rt}",
            cfg.name(),
            cfg.architecture(),
            cfg.bus_root_path().display(),
            cfg.bus_prefix()
        );
        if let Some(interval_ns) = watchdog.interval_ns() {
            tracing::info!(
                "systemd watchdog: keep-alive every {} ms",
                interval_ns / 1_000_000
            );
        }
        Ok(Self {
            name,
            cfg,
            bus,
            shutdown,
            rt,
            watchdog,
        })
    }

    /// Tells systemd the service is up (`READY=1`, with the real-time settings obtained as
    /// `STATUS=`): call after the ports exist, right before the loop. Units ordered after this
    /// one start only then. A failure is an error: systemd would kill a service it never
    /// heard from.
    pub fn ready(&mut self) -> anyhow::Result<()> {
        let status = format!("{}: running; {}", self.name, self.rt);
        self.watchdog
            .ready(&status)
            .with_context(|| format!("{}: reporting readiness", self.name))
    }

    /// Tells systemd the service is stopping on purpose (`STOPPING=1`) and reports failed
    /// keep-alives, if any. Call once when the loop ends.
    pub fn stopping(&mut self) {
        if let Err(e) = self.watchdog.stopping() {
            tracing::warn!("{e}");
        }
        if let (n @ 1.., Some(errno)) = self.watchdog.failures() {
            tracing::warn!(
                "{n} systemd watchdog keep-alive(s) failed, the last with: {}",
                std::io::Error::from_raw_os_error(errno)
            );
        }
    }

    /// The health reporter, with the stack's period and histogram log directory.
    pub fn health(&self, now_ns: i64) -> anyhow::Result<HealthReporter> {
        let config = health_config(&self.cfg);
        if let Some(dir) = &config.log_dir {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: creating log dir {}", self.name, dir.display()))?;
        }
        let mut health = HealthReporter::new(&self.bus, config, now_ns)
            .with_context(|| format!("{}: health publisher", self.name))?;
        // Created right before the loop: from here on the service is running.
        health.set_state(ServiceState::Running);
        Ok(health)
    }
}

/// Publishes the last health report and writes the histogram log.
pub fn finish(
    health: HealthReporter,
    now_ns: i64,
    loops: &mut [&mut LoopStats],
    ports: &mut [&mut dyn PortStats],
) {
    match health.finish(now_ns, loops, ports) {
        Ok(Some(path)) => tracing::info!("histograms written to {}", path.display()),
        Ok(None) => {}
        Err(e) => tracing::error!("{e}"),
    }
}
