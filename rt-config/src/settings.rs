//! The stack configuration resolved once into what each service runs on: every duration in
//! nanoseconds (`i64`, the unit of the services' clock and of `teleop`), every rate as its
//! period, every policy as the type its core takes.
//!
//! [`Settings`] is built by [`crate::StackConfig`] right after validation, from a file whose
//! every field is inside its range, so no conversion here can overflow or fail, and no
//! service converts a unit or picks a fallback of its own. The `Default` of each type is the
//! resolution of the sections' defaults, for tests and benchmarks that run a core without a
//! configuration file.
//!
//! This module must never validate (that is [`crate::config`]) nor read anything.

use crate::config::{
    AcquisitionSection, CommandFilterSection, ControlSection, GatewaySection, OnLinkSilence,
    PlantSimSection, StackFile, SupervisorFeedSection,
};
use crate::serial::PortParams;
use teleop::control::LinkSilence;

const NS_PER_US: i64 = 1_000;
const NS_PER_MS: i64 = 1_000_000;

/// A validated number of ms as ns.
///
/// # Panics
/// Beyond ~292 years, which validation rules out for every field (a bug, not an input).
fn ms(value: u64) -> i64 {
    i64::try_from(value)
        .ok()
        .and_then(|v| v.checked_mul(NS_PER_MS))
        .unwrap_or_else(|| panic!("{value} ms passed validation but does not fit in i64 ns"))
}

/// A validated number of µs as ns (see [`ms`]).
fn us(value: u64) -> i64 {
    i64::try_from(value)
        .ok()
        .and_then(|v| v.checked_mul(NS_PER_US))
        .unwrap_or_else(|| panic!("{value} µs passed validation but does not fit in i64 ns"))
}

/// The period of a validated, positive rate (Hz), ns.
fn hz(hz: f64) -> i64 {
    assert!(hz.is_finite() && hz > 0.0, "rate {hz} Hz passed validation");
    (1e9 / hz).round() as i64
}

/// Every service's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// `[stack]`.
    pub stack: StackSettings,
    pub plant_sim: PlantSimSettings,
    pub acquisition: AcquisitionSettings,
    pub command_filter: CommandFilterSettings,
    pub control: ControlSettings,
    pub supervisor_feed: SupervisorFeedSettings,
    pub gateway: GatewaySettings,
}

impl Settings {
    /// Resolves a validated file (see the module documentation).
    pub(crate) fn resolve(f: &StackFile) -> Self {
        let control = ControlSettings::resolve(&f.control);
        Self {
            stack: StackSettings {
                health_period_ns: ms(f.stack.health_period_ms),
            },
            plant_sim: PlantSimSettings::resolve(&f.plant_sim, control.period_ns),
            acquisition: AcquisitionSettings::resolve(&f.acquisition),
            command_filter: CommandFilterSettings::resolve(&f.command_filter),
            supervisor_feed: SupervisorFeedSettings::resolve(&f.supervisor_feed),
            gateway: GatewaySettings::resolve(&f.gateway, &f.control),
            control,
        }
    }
}

/// `[stack]`: what every service shares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StackSettings {
    /// `health-period-ms`.
    pub health_period_ns: i64,
}

/// `[plant-sim]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlantSimSettings {
    /// `step-ms`: the plant's integration step.
    pub step_ns: i64,
    /// `vision-hz` as a period: `vision/pose` (and, in serial mode, `sim/truth`).
    pub vision_period_ns: i64,
    /// `ranges-hz` as a period.
    pub ranges_period_ns: i64,
    /// The wheels stop after this long without a wheel command: `watchdog-periods` ×
    /// `control.period-ms`.
    pub watchdog_ns: i64,
}

impl PlantSimSettings {
    fn resolve(p: &PlantSimSection, control_period_ns: i64) -> Self {
        Self {
            step_ns: ms(p.step_ms),
            vision_period_ns: hz(p.vision_hz),
            ranges_period_ns: hz(p.ranges_hz),
            // ≤ 1000 periods of ≤ 1 s.
            watchdog_ns: i64::from(p.watchdog_periods) * control_period_ns,
        }
    }
}

impl Default for PlantSimSettings {
    fn default() -> Self {
        Self::resolve(
            &PlantSimSection::default(),
            ControlSettings::default().period_ns,
        )
    }
}

/// `[acquisition]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AcquisitionSettings {
    /// `poll-us`: the longest wait of the bus thread and of the robot port's reads.
    pub poll_ns: i64,
    /// `keepalive-ms`.
    pub keepalive_ns: i64,
    /// `command-timeout-ms`.
    pub command_timeout_ns: i64,
    /// `[acquisition.vision-port]`.
    pub vision_port: PortSettings,
    /// `[acquisition.robot-port]`.
    pub robot_port: PortSettings,
}

impl AcquisitionSettings {
    fn resolve(a: &AcquisitionSection) -> Self {
        Self {
            poll_ns: us(a.poll_us),
            keepalive_ns: ms(a.keepalive_ms),
            command_timeout_ns: ms(a.command_timeout_ms),
            vision_port: PortSettings::resolve(&a.vision_port),
            robot_port: PortSettings::resolve(&a.robot_port),
        }
    }
}

impl Default for AcquisitionSettings {
    fn default() -> Self {
        Self::resolve(&AcquisitionSection::default())
    }
}

/// A serial port's timings, as the acquisition's loops use them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortSettings {
    /// `read-timeout-ms`: this long without a byte is a timeout, and a frame older than this
    /// is not fresh.
    pub read_timeout_ns: i64,
}

impl PortSettings {
    /// The timings of a validated port table.
    pub fn resolve(p: &PortParams) -> Self {
        Self {
            read_timeout_ns: ms(p.read_timeout_ms),
        }
    }
}

/// `[command-filter]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandFilterSettings {
    /// `poll-us`.
    pub poll_ns: i64,
}

impl CommandFilterSettings {
    fn resolve(c: &CommandFilterSection) -> Self {
        Self {
            poll_ns: us(c.poll_us),
        }
    }
}

impl Default for CommandFilterSettings {
    fn default() -> Self {
        Self::resolve(&CommandFilterSection::default())
    }
}

/// `[control]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlSettings {
    /// `period-ms` (= T_r).
    pub period_ns: i64,
    /// `pose-timeout-ms`: no fresh `vision/pose` for this long holds the robot.
    pub pose_timeout_ns: i64,
    /// `on-link-silence`, as the controller takes it.
    pub link_silence: LinkSilence,
}

impl ControlSettings {
    fn resolve(c: &ControlSection) -> Self {
        Self {
            period_ns: ms(c.period_ms),
            pose_timeout_ns: ms(c.pose_timeout_ms),
            link_silence: match c.on_link_silence {
                OnLinkSilence::FinishPath => LinkSilence::FinishPath,
                OnLinkSilence::StopAfterMs(after) => LinkSilence::StopAfter {
                    after_ns: ms(after),
                },
            },
        }
    }
}

impl Default for ControlSettings {
    fn default() -> Self {
        Self::resolve(&ControlSection::default())
    }
}

/// `[supervisor-feed]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SupervisorFeedSettings {
    /// `poll-us`.
    pub poll_ns: i64,
}

impl SupervisorFeedSettings {
    fn resolve(s: &SupervisorFeedSection) -> Self {
        Self {
            poll_ns: us(s.poll_us),
        }
    }
}

impl Default for SupervisorFeedSettings {
    fn default() -> Self {
        Self::resolve(&SupervisorFeedSection::default())
    }
}

/// `[gateway]`'s timers, and the link-silence policy it shows the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GatewaySettings {
    /// `link-timeout-ms`: no authenticated datagram for this long and the link is down.
    pub link_timeout_ns: i64,
    /// `ping-period-ms`.
    pub ping_period_ns: i64,
    /// `summary-period-ms`.
    pub summary_period_ns: i64,
    /// `poll-us`.
    pub poll_ns: i64,
    /// `[control] on-link-silence` as the LinkSilence notice carries it (ms, 0: finish the
    /// path; validated to at most 600 000).
    pub silence_stop_ms: u32,
}

impl GatewaySettings {
    fn resolve(g: &GatewaySection, c: &ControlSection) -> Self {
        Self {
            link_timeout_ns: ms(g.link_timeout_ms),
            ping_period_ns: ms(g.ping_period_ms),
            summary_period_ns: ms(g.summary_period_ms),
            poll_ns: us(g.poll_us),
            silence_stop_ms: match c.on_link_silence {
                OnLinkSilence::FinishPath => 0,
                OnLinkSilence::StopAfterMs(after) => u32::try_from(after).unwrap_or_else(|_| {
                    panic!("on-link-silence stop-after-ms = {after} passed validation")
                }),
            },
        }
    }
}

impl Default for GatewaySettings {
    fn default() -> Self {
        Self::resolve(&GatewaySection::default(), &ControlSection::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StackConfig;
    use std::path::Path;

    fn parse(text: &str) -> Settings {
        StackConfig::parse(Path::new("/etc/yonder/t.toml"), text)
            .unwrap_or_else(|e| panic!("{e}"))
            .settings()
            .clone()
    }

    #[test]
    fn every_duration_is_resolved_to_ns_once() {
        let s = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/t\"\nprefix = \"p\"\n\
             services = [\"control\"]\nhealth-period-ms = 250\n\
             [control]\nperiod-ms = 50\npose-timeout-ms = 300\n\
             on-link-silence = { stop-after-ms = 1500 }\n\
             [command-filter]\npoll-us = 700\n[supervisor-feed]\npoll-us = 900\n\
             [gateway]\nlink-timeout-ms = 600000\nping-period-ms = 250\n\
             summary-period-ms = 2000\npoll-us = 300\n\
             [plant-sim]\nstep-ms = 4\nvision-hz = 25\nranges-hz = 8\nwatchdog-periods = 5\n\
             [acquisition]\npoll-us = 2000\nkeepalive-ms = 80\ncommand-timeout-ms = 120\n\
             [acquisition.vision-port]\nread-timeout-ms = 40\n",
        );
        assert_eq!(s.stack.health_period_ns, 250_000_000);
        assert_eq!(
            s.control,
            ControlSettings {
                period_ns: 50_000_000,
                pose_timeout_ns: 300_000_000,
                link_silence: LinkSilence::StopAfter {
                    after_ns: 1_500_000_000
                },
            }
        );
        assert_eq!(s.command_filter.poll_ns, 700_000);
        assert_eq!(s.supervisor_feed.poll_ns, 900_000);
        assert_eq!(
            s.gateway,
            GatewaySettings {
                // The largest link timeout: it must not saturate or fall back (it did to
                // `i64::MAX / 2` ns on overflow before, another value in every service).
                link_timeout_ns: 600_000_000_000,
                ping_period_ns: 250_000_000,
                summary_period_ns: 2_000_000_000,
                poll_ns: 300_000,
                silence_stop_ms: 1500,
            }
        );
        assert_eq!(
            s.plant_sim,
            PlantSimSettings {
                step_ns: 4_000_000,
                vision_period_ns: 40_000_000,
                ranges_period_ns: 125_000_000,
                watchdog_ns: 250_000_000,
            }
        );
        assert_eq!(s.acquisition.poll_ns, 2_000_000);
        assert_eq!(s.acquisition.keepalive_ns, 80_000_000);
        assert_eq!(s.acquisition.command_timeout_ns, 120_000_000);
        assert_eq!(
            s.acquisition.vision_port,
            PortSettings {
                read_timeout_ns: 40_000_000,
            }
        );
        // The robot port keeps its default (100 ms).
        assert_eq!(
            s.acquisition.robot_port,
            PortSettings {
                read_timeout_ns: 100_000_000,
            }
        );
    }

    #[test]
    fn defaults_are_the_sections_defaults_resolved() {
        let s = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/t\"\nprefix = \"p\"\n\
             services = [\"control\"]\n",
        );
        assert_eq!(s.control, ControlSettings::default());
        assert_eq!(s.control.link_silence, LinkSilence::FinishPath);
        assert_eq!(s.gateway, GatewaySettings::default());
        assert_eq!(s.gateway.link_timeout_ns, 1_000_000_000);
        assert_eq!(s.gateway.ping_period_ns, 500_000_000);
        assert_eq!(s.gateway.silence_stop_ms, 0);
        assert_eq!(s.plant_sim, PlantSimSettings::default());
        assert_eq!(s.plant_sim.watchdog_ns, 150_000_000);
        assert_eq!(s.acquisition, AcquisitionSettings::default());
        assert_eq!(s.command_filter, CommandFilterSettings::default());
        assert_eq!(s.supervisor_feed, SupervisorFeedSettings::default());
    }

    /// Every range the validation allows resolves without overflow, at both ends.
    #[test]
    fn the_extremes_of_every_range_resolve() {
        for (lo, hi) in [(true, false), (false, true)] {
            let pick = |a: u64, b: u64| if lo { a } else { b };
            let text = format!(
                "[stack]\nname = \"t\"\nroot-path = \"/tmp/t\"\nprefix = \"p\"\n\
                 services = [\"control\"]\nhealth-period-ms = {}\n\
                 [control]\npose-timeout-ms = {}\non-link-silence = {{ stop-after-ms = {} }}\n\
                 [gateway]\nlink-timeout-ms = {}\nping-period-ms = {}\nsummary-period-ms = {}\n\
                 poll-us = {}\n[acquisition]\nkeepalive-ms = {}\ncommand-timeout-ms = {}\n",
                // The health period must be longer than every loop period (50 ms here).
                pick(100, 60_000),
                pick(1, 60_000),
                pick(200, 600_000),
                pick(50, 600_000),
                pick(10, 60_000),
                pick(100, 60_000),
                pick(10, 1_000_000),
                pick(1, 10_000),
                pick(1, 60_000),
            );
            let s = parse(&text);
            let hi_or = |a: i64, b: i64| if hi { b } else { a };
            assert_eq!(s.gateway.link_timeout_ns, hi_or(50, 600_000) * NS_PER_MS);
            assert_eq!(s.gateway.poll_ns, hi_or(10, 1_000_000) * NS_PER_US);
            assert_eq!(
                s.gateway.silence_stop_ms,
                u32::try_from(hi_or(200, 600_000)).unwrap()
            );
            assert_eq!(s.control.pose_timeout_ns, hi_or(1, 60_000) * NS_PER_MS);
            assert_eq!(s.acquisition.keepalive_ns, hi_or(1, 10_000) * NS_PER_MS);
        }
    }
}
