//! `yonder`: every remote-site process as one multi-call binary (`yonder <service>`), so the
//! iceoryx2 generics are compiled once. Each subcommand is a thin shell over the `services`
//! library and the pure `teleop` crate.
//!
//! `main` must stay a table of contents: parse, dispatch, report errors with context.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Yonder: internet teleoperation of a mobile robot over zero-copy shared memory.
#[derive(Debug, Parser)]
#[command(name = "yonder", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The whole system on one machine: stack, gateway, link emulator and operator.
    Demo(services::demo::DemoArgs),
    /// Run a scenario in the deterministic simulation under each architecture.
    Experiment(services::experiment::ExperimentArgs),
    /// Run one service of the robot PC stack.
    Run(services::run::RunArgs),
    /// Publish a scenario's operator commands on a running stack (no gateway needed).
    Inject(services::inject::InjectArgs),
    /// Work with a stack configuration file.
    #[command(subcommand)]
    Config(services::config_cmd::ConfigCommand),
    /// Start the configured services, restart those that die, stop all on Ctrl-C.
    Launch(services::launch::LaunchArgs),
    /// Live rates, latencies, loop timing and liveness of a running stack.
    Stats(services::stats::StatsArgs),
    /// Make a key pair for the robot or an operator (or the optional pre-shared key).
    Keygen(services::keygen::KeygenArgs),
    /// The link emulator: a UDP proxy that applies the delay models in each direction.
    Netem(services::netem::NetemArgs),
    /// Record every topic of a running stack into MCAP files (and serve a live Foxglove view).
    Record(services::recording::record::RecordArgs),
    /// Publish a recording's topics onto a bus, in recorded order.
    Replay(services::recording::replay::ReplayArgs),
    /// Print the version and the message versions this build speaks.
    Version,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    services::logging::init(process_name(&cli.command));
    match dispatch(cli.command) {
        Ok(code) => code,
        Err(e) => {
            // Every cause on one line, for a person (no backtrace), and no panic when stderr is
            // closed.
            services::errln!("Error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Demo(a) => services::demo::run(&a)?,
        Command::Experiment(a) => services::experiment::run(&a)?,
        Command::Run(a) => services::run::run(&a)?,
        Command::Inject(a) => {
            services::inject::run(&a)?;
        }
        Command::Config(c) => return services::config_cmd::run(&c),
        Command::Launch(a) => return services::launch::run(&a),
        Command::Stats(a) => return services::stats::run(&a),
        Command::Keygen(a) => services::keygen::run(&a)?,
        Command::Netem(a) => services::netem::run(&a)?,
        Command::Record(a) => services::recording::record::run(&a)?,
        Command::Replay(a) => {
            services::recording::replay::run(&a)?;
        }
        Command::Version => {
            services::outln!("yonder {}", env!("CARGO_PKG_VERSION"));
            for name in message_versions() {
                services::outln!("  {name}");
            }
            println!("  link wire version {}", services::link::wire::VERSION);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The name this process's log lines carry: the service for `yonder run`, else the tool.
fn process_name(command: &Command) -> &'static str {
    use services::run::RunTarget;
    match command {
        Command::Demo(_) => "demo",
        Command::Experiment(_) => "experiment",
        Command::Run(a) => match a.service {
            RunTarget::Operator => "operator",
            RunTarget::Stack(kind) => kind.name(),
        },
        Command::Inject(_) => "inject",
        Command::Config(_) => "config",
        Command::Launch(_) => "launch",
        Command::Stats(_) => "stats",
        Command::Keygen(_) => "keygen",
        Command::Netem(_) => "netem",
        Command::Record(_) => "record",
        Command::Replay(_) => "replay",
        Command::Version => "yonder",
    }
}

/// The iceoryx2 type names of every topic's message, i.e. the wire contract of this build.
fn message_versions() -> [&'static str; 8] {
    use ipc_types::*;
    [
        VisionPoseV1::TYPE_NAME,
        RobotRangesV1::TYPE_NAME,
        WheelCmdV2::TYPE_NAME,
        OperatorCommandV2::TYPE_NAME,
        FilterCommandV2::TYPE_NAME,
        RemoteFeedbackV2::TYPE_NAME,
        HealthV1::TYPE_NAME,
        LinkStateV2::TYPE_NAME,
    ]
}
