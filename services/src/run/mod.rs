//! `yonder run <service> --config FILE`: the robot PC's processes. Each is a thin shell: read
//! inputs from iceoryx2, call a `teleop` step, publish outputs, record latency and loop timing,
//! publish health, and shut down cleanly on SIGINT/SIGTERM. The remote site's services run
//! the parts of `teleop::remote::RemoteSite` and only convert messages ([`convert`]).

pub mod acquisition;
pub mod command_filter;
pub mod common;
pub mod control;
pub mod convert;
#[cfg(test)]
mod equivalence;
pub mod gateway;
pub mod gateway_socket;
pub mod plant_sim;
pub mod supervisor_feed;

use rt_config::ServiceKind;
use std::path::PathBuf;

/// What `yonder run` starts: a service of the robot PC's stack, or the operator's local site.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunTarget {
    Stack(ServiceKind),
    Operator,
}

impl std::str::FromStr for RunTarget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "operator" {
            return Ok(RunTarget::Operator);
        }
        s.parse::<ServiceKind>()
            .map(RunTarget::Stack)
            .map_err(|e| format!("{e}, or operator"))
    }
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// What to run: a robot PC service (plant-sim, acquisition, command-filter, control,
    /// supervisor-feed, gateway, record) or the operator PC's `operator`.
    pub service: RunTarget,
    /// The configuration file: the stack's (the same one `yonder launch` was given), or for
    /// `operator` the operator PC's (config/operator.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// plant-sim only: emulate the robot and the vision PC on pseudo-terminals for
    /// `acquisition` (overrides `[plant-sim] serial = false`).
    #[arg(long)]
    pub serial: bool,
    #[command(flatten)]
    pub operator: crate::operator::OperatorArgs,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let config = &args.config;
    if args.serial && args.service != RunTarget::Stack(ServiceKind::PlantSim) {
        anyhow::bail!("--serial is a plant-sim option");
    }
    let result = match args.service {
        RunTarget::Operator => return crate::operator::run(config, &args.operator),
        RunTarget::Stack(ServiceKind::PlantSim) => plant_sim::run(config, args.serial),
        RunTarget::Stack(ServiceKind::Acquisition) => acquisition::run(config),
        RunTarget::Stack(ServiceKind::CommandFilter) => command_filter::run(config),
        RunTarget::Stack(ServiceKind::Control) => control::run(config),
        RunTarget::Stack(ServiceKind::SupervisorFeed) => supervisor_feed::run(config),
        RunTarget::Stack(ServiceKind::Gateway) => gateway::run(config),
        RunTarget::Stack(ServiceKind::Record) => {
            crate::recording::record::run_stack_service(config)
        }
    };
    // The service dropped its node: if its launcher was killed, the last one out cleans up.
    crate::stack_claim::clean_up_after_launcher();
    result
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
        ServiceKind::Record => crate::recording::record::COUNTERS,
    }
}
