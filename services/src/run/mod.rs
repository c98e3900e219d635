//! `yonder run <service> --config FILE`: the robot PC's processes. Each is a thin shell: read
//! inputs from iceoryx2, call a `teleop` step, publish outputs, record latency and loop timing,
//! publish health, and shut down cleanly on SIGINT/SIGTERM.

pub mod acquisition;
pub mod command_filter;
pub mod common;
pub mod control;
pub mod gateway;
pub mod plant_sim;
pub mod supervisor_feed;

use rt_config::ServiceKind;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The service to run: plant-sim, acquisition, command-filter, control, supervisor-feed or
    /// gateway.
    pub service: ServiceKind,
    /// The stack's configuration file (the same one `yonder launch` was given).
    #[arg(long)]
    pub config: PathBuf,
    /// plant-sim only: emulate the robot and the vision PC on pseudo-terminals for
    /// `acquisition` (overrides `[plant-sim] serial = false`).
    #[arg(long)]
    pub serial: bool,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    if args.serial && args.service != ServiceKind::PlantSim {
        anyhow::bail!(
            "--serial is a plant-sim option; `yonder run {}` has none",
            args.service
        );
    }
    match args.service {
        ServiceKind::PlantSim => plant_sim::run(&args.config, args.serial),
        ServiceKind::Acquisition => acquisition::run(&args.config),
        ServiceKind::CommandFilter => command_filter::run(&args.config),
        ServiceKind::Control => control::run(&args.config),
        ServiceKind::SupervisorFeed => supervisor_feed::run(&args.config),
        ServiceKind::Gateway => gateway::run(&args.config),
    }
}

/// What each service's four health counters (`HealthV1::counters`) mean, for `yonder stats`;
/// an empty name is an unused slot.
pub fn counter_names(service: ServiceKind) -> [&'static str; 4] {
    match service {
        ServiceKind::PlantSim => plant_sim::COUNTERS,
        ServiceKind::Acquisition => acquisition::COUNTERS,
        ServiceKind::CommandFilter => command_filter::COUNTERS,
        ServiceKind::Control => ["", "", "", ""],
        ServiceKind::SupervisorFeed => supervisor_feed::COUNTERS,
        ServiceKind::Gateway => gateway::COUNTERS,
    }
}
