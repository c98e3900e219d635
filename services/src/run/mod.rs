//! `yonder run <service> --config FILE`: the robot PC's processes. Each is a thin shell: read
//! inputs from iceoryx2, call a `teleop` step, publish outputs, record latency and loop timing,
//! publish health, and shut down cleanly on SIGINT/SIGTERM.

pub mod command_filter;
pub mod common;
pub mod control;
pub mod plant_sim;
pub mod supervisor_feed;

use std::path::PathBuf;

/// The services `yonder run` starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ServiceName {
    /// The simulated robot and overhead camera.
    PlantSim,
    /// The DEVS Command Filter.
    CommandFilter,
    /// The 50 ms control loop: path generator, path follower, obstacle guard.
    Control,
    /// Publishes (j, P_r(j), d_r(j)) for the operator's estimator and supervisor.
    SupervisorFeed,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The service to run.
    #[arg(value_enum)]
    pub service: ServiceName,
    /// The stack's configuration file (the same one `yonder launch` was given).
    #[arg(long)]
    pub config: PathBuf,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    match args.service {
        ServiceName::PlantSim => plant_sim::run(&args.config),
        ServiceName::CommandFilter => command_filter::run(&args.config),
        ServiceName::Control => control::run(&args.config),
        ServiceName::SupervisorFeed => supervisor_feed::run(&args.config),
    }
}
