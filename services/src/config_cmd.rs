//! `yonder config check FILE`: loads and validates a stack configuration and prints either
//! the resolved configuration (every default filled in, every path absolute; warnings on
//! stderr) or every violation, one per line, exiting with status 1.
//!
//! This module must never start a service or touch the bus.

use clap::Subcommand;
use rt_config::StackConfig;
use std::path::PathBuf;
use std::process::ExitCode;

/// `yonder config …`.
#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Validate a stack configuration; print it resolved, or every error (exit status 1).
    Check {
        /// The stack configuration file (e.g. config/sim.toml).
        file: PathBuf,
    },
}

/// Runs a `yonder config` subcommand.
pub fn run(cmd: &ConfigCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        ConfigCommand::Check { file } => check(file),
    }
}

fn check(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    match StackConfig::load(file) {
        Ok(cfg) => {
            for w in cfg.rendered_warnings() {
                crate::errln!("{w}");
            }
            let text = cfg.to_toml().map_err(|e| {
                anyhow::anyhow!("{}: valid, but printing it failed: {e}", file.display())
            })?;
            crate::outln!(
                "# {}: valid. Resolved values: defaults filled in, paths absolute.",
                file.display()
            );
            crate::output::write(crate::output::Stream::Stdout, format_args!("{text}"));
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            crate::errln!("{e}");
            Ok(ExitCode::FAILURE)
        }
    }
}
