//! `yonder config check FILE`: loads and validates a stack configuration and prints either
//! the resolved configuration (every default filled in, every path absolute; warnings on
//! stderr) or every violation, one per line, exiting with status 1. With the gateway among the
//! services it also loads the robot's key files exactly as the gateway does. An operator's
//! configuration (a file with an `[operator]` table) is checked the way the operator loads
//! it: the file, its keys and its scenario. `yonder config iox2 --config FILE` prints (or
//! writes) the `iceoryx2.toml` of the stack's bus, so that the stock `iox2` tools see the
//! stack's services.
//!
//! This module must never start a service or touch the bus.

use clap::Subcommand;
use rt_config::StackConfig;
use std::path::PathBuf;
use std::process::ExitCode;

/// `yonder config …`.
#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Validate a stack or operator configuration as the services load it; print it
    /// resolved, or every error (exit status 1).
    Check {
        /// The stack configuration file (e.g. config/sim.toml) or an operator's
        /// (config/operator.toml).
        file: PathBuf,
    },
    /// Print the iceoryx2 configuration of the stack's bus (root path, prefix) for the stock
    /// `iox2` tools: write it to `config/iceoryx2.toml` (where `iox2` looks first, relative to
    /// the working directory) and run `iox2 service list` there.
    Iox2 {
        /// The stack configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Write it to this file instead of printing it.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// Runs a `yonder config` subcommand.
pub fn run(cmd: &ConfigCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        ConfigCommand::Check { file } => check(file),
        ConfigCommand::Iox2 { config, out } => iox2(config, out.as_deref()),
    }
}

/// The `iceoryx2.toml` of `cfg`'s bus: every iceoryx2 setting as the stack's processes use it.
pub fn iox2_toml(cfg: &StackConfig) -> anyhow::Result<String> {
    let iceoryx = crate::stack::bus_config(cfg)
        .iceoryx_config()
        .map_err(|e| anyhow::anyhow!("{}: {e}", cfg.source().display()))?;
    let body = toml::to_string_pretty(&iceoryx).map_err(|e| {
        anyhow::anyhow!(
            "{}: cannot render iceoryx2's config: {e}",
            cfg.source().display()
        )
    })?;
    Ok(format!(
        "# iceoryx2 configuration of Yonder stack {} (from {}): root path {}, prefix {}.\n\
         # Put it at config/iceoryx2.toml below the directory you run `iox2` in.\n{body}",
        cfg.name(),
        cfg.source().display(),
        cfg.bus_root_path().display(),
        cfg.bus_prefix()
    ))
}

fn iox2(config: &std::path::Path, out: Option<&std::path::Path>) -> anyhow::Result<ExitCode> {
    let cfg = StackConfig::load(config)?;
    let text = iox2_toml(&cfg)?;
    match out {
        None => print!("{text}"),
        Some(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| anyhow::anyhow!("{}: cannot create it: {e}", dir.display()))?;
            }
            std::fs::write(path, &text)
                .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
            tracing::info!("wrote {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Whether `file` is an operator's configuration (its top-level table is `[operator]`).
fn is_operator_config(file: &std::path::Path) -> bool {
    crate::link::keys::read_regular_file(file, crate::operator::config::CONFIG_MAX_LEN)
        .ok()
        .and_then(|(bytes, _)| String::from_utf8(bytes).ok())
        .and_then(|text| text.parse::<toml::Table>().ok())
        .is_some_and(|t| t.contains_key("operator") && !t.contains_key("stack"))
}

fn check_operator(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    use crate::operator::config::OperatorConfig;
    let checked = OperatorConfig::load(file).and_then(|cfg| {
        let (secret, _) = cfg.load_keys()?;
        crate::scenario_io::load_scenario(&cfg.section.scenario)?;
        Ok((cfg, secret.public()))
    });
    match checked {
        Ok((cfg, public)) => {
            println!(
                "# {}: valid operator configuration. This operator's public key is {public} \
                 (fingerprint {}); it expects the robot key with fingerprint {}.",
                file.display(),
                public.fingerprint(),
                cfg.robot_key.fingerprint()
            );
            print!(
                "{}",
                toml::to_string_pretty(&crate::operator::config::OperatorFile {
                    operator: cfg.section
                })?
            );
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => {
            eprintln!("{e:#}");
            Ok(ExitCode::FAILURE)
        }
    }
}

fn check(file: &std::path::Path) -> anyhow::Result<ExitCode> {
    if is_operator_config(file) {
        return check_operator(file);
    }
    let loaded = StackConfig::load(file)
        .map_err(anyhow::Error::from)
        .and_then(|cfg| {
            // The gateway's own loader: readable, private, well-formed key files.
            if cfg.services().contains(&rt_config::ServiceKind::Gateway) {
                crate::run::gateway::load_keys(cfg.gateway())
                    .map_err(|e| anyhow::anyhow!("{}: {e:#}", file.display()))?;
            }
            Ok(cfg)
        });
    match loaded {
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
