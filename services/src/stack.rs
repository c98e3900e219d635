//! The validated stack configuration ([`rt_config::StackConfig`]) turned into the services'
//! own settings: the bus every process of the stack shares, the health reporter's period and
//! log directory, and the remote site's policy parameters that `command-filter`, `control`
//! and `supervisor-feed` each build their part of [`teleop::remote`] from. `rt-config` cannot
//! name the bus and health types (services depend on it, not the other way round), so the
//! bridge lives here, once.
//!
//! This module must never read files or validate: that is `StackConfig::load`'s job.

use crate::bus::BusConfig;
use crate::health::HealthConfig;
use rt_config::StackConfig;
use teleop::remote::RemoteParams;

/// The stack's bus: `[stack] root-path` and `prefix`.
pub fn bus_config(cfg: &StackConfig) -> BusConfig {
    BusConfig {
        root_path: cfg.bus_root_path().to_path_buf(),
        prefix: cfg.bus_prefix().to_owned(),
    }
}

/// The health reporter's settings: `[stack] health-period-ms` and `log-dir`.
pub fn health_config(cfg: &StackConfig) -> HealthConfig {
    HealthConfig {
        period_ns: cfg.health_period_ns(),
        log_dir: cfg.log_dir().map(|p| p.to_path_buf()),
    }
}

/// The remote site's parameters: `[thesis]`, the architecture and `[control] pose-timeout-ms`.
pub fn remote_params(cfg: &StackConfig) -> RemoteParams {
    let t = cfg.thesis();
    RemoteParams {
        architecture: cfg.architecture(),
        command_period_s: t.command_period_s,
        processing_time_s: t.processing_time_s,
        queue_capacity: t.queue_capacity,
        control: t.control,
        robot: t.robot,
        path: t.path,
        guard: t.guard,
        pose_timeout_ns: cfg.settings().control.pose_timeout_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn stack_config_maps_to_a_valid_bus_and_health_config() {
        let cfg =
            StackConfig::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim.toml"))
                .unwrap();
        let bus = bus_config(&cfg);
        assert_eq!(bus.root_path, Path::new("/tmp/yonder/sim"));
        assert_eq!(bus.prefix, "yonder-sim");
        bus.validate().unwrap();
        let h = health_config(&cfg);
        assert_eq!(h.period_ns, 1_000_000_000);
        assert_eq!(
            h.log_dir.as_deref(),
            Some(Path::new("/tmp/yonder/sim/logs"))
        );
    }

    /// rt-config cannot ask iceoryx2, so it carries iceoryx2's path rules itself: on every
    /// ASCII character and a few others, a root path that `yonder config check` accepts is one
    /// iceoryx2 accepts too (the stack_config fuzz target found a Unicode one that was not).
    #[test]
    fn validated_root_path_is_one_iceoryx2_accepts() {
        let mut accepted = Vec::new();
        for c in (1u8..=127)
            .map(char::from)
            .chain(['\u{e9}', '\u{fffd}', '\u{20ac}'])
        {
            let root = toml::Value::String(format!("/tmp/yonder-{c}-bus"));
            let text = format!(
                "[stack]\nname = \"t\"\nroot-path = {root}\nprefix = \"p\"\n\
                 services = [\"control\"]\n"
            );
            match StackConfig::parse(Path::new("/etc/yonder/t.toml"), &text) {
                Ok(cfg) => {
                    if let Err(e) = bus_config(&cfg).iceoryx_config() {
                        panic!("{root} passes the config check, iceoryx2 refuses it: {e}");
                    }
                    accepted.push(c);
                }
                Err(e) => assert!(e.to_string().contains("[stack] root-path"), "{e}"),
            }
        }
        for c in ['a', 'Z', '0', '-', '_', '.', ' ', '~', '@'] {
            assert!(accepted.contains(&c), "{c:?} refused");
        }
        for c in ['|', '?', '*', '<', '>', '"', '\t', '\u{e9}'] {
            assert!(!accepted.contains(&c), "{c:?} accepted");
        }
    }
}
