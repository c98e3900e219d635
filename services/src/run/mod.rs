//! `yonder run <service> --config FILE`: the robot PC's processes. Each is a thin shell: read
//! inputs from iceoryx2, call a `teleop` step, publish outputs, record latency and loop timing,
//! publish health, and shut down cleanly on SIGINT/SIGTERM.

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
    /// The service to run: plant-sim, command-filter, control, supervisor-feed or gateway.
    pub service: ServiceKind,
    /// The stack's configuration file (the same one `yonder launch` was given).
    #[arg(long)]
    pub config: PathBuf,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    match args.service {
        ServiceKind::PlantSim => plant_sim::run(&args.config),
        ServiceKind::CommandFilter => command_filter::run(&args.config),
        ServiceKind::Control => control::run(&args.config),
        ServiceKind::SupervisorFeed => supervisor_feed::run(&args.config),
        ServiceKind::Gateway => gateway::run(&args.config),
    }
}
