//! The one TOML file that configures a whole Yonder stack: bus, shared thesis parameters, one
//! section per service, and the launcher.
//!
//! [`StackFile`] is the file as written (serde, `kebab-case`, unknown keys refused, defaults
//! from the thesis's Table 4.4). [`StackConfig::load`] reads it, resolves relative paths
//! against the file's directory, loads the plant-sim map, range-checks every field and applies
//! the cross-service rules of [`cross_checks`]; a [`StackConfig`] can be built no other way, so
//! a service holding one knows every rule holds. Every violation is reported, each with its
//! field path and what it must satisfy.
//!
//! This module must never touch the operating system beyond reading the config and map files
//! and looking whether the key file exists ([`ConfigFiles`], which tests replace):
//! turning settings into OS state is [`crate::rt`], running loops is the services' job.

use crate::files::{MAX_CONFIG_BYTES, MAX_DATA_BYTES, ReadFileError};
use crate::link::Validate as _;
use crate::rt::{RtSettings, SchedPolicy};
use crate::serial::{Lm629Scale, NoiseParams, PortParams};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Component, Path, PathBuf};
use std::str::FromStr;
use teleop::control::ControlParams;
use teleop::env::{Map, RangeSensorParams};
use teleop::path::PathParams;
use teleop::robot::RobotParams;
use teleop::scenario::{NoiseSpec, StartPose};
use teleop::sim::Architecture;
use teleop::supervisor::ObstacleGuardParams;
use teleop::validate::{Violations, join, number};

/// Longest bus prefix: it is part of every file name iceoryx2 creates (same rule as the
/// services' `BusConfig`, which this crate cannot import).
pub const MAX_PREFIX_LEN: usize = 32;

/// Longest bus root path, resolved, in bytes: iceoryx2 0.10 keeps a path in 255 bytes.
pub const MAX_ROOT_PATH_LEN: usize = 255;

/// Whether iceoryx2 0.10 takes `p` as its root path: printable ASCII except `< > " | ? *`
/// (its portable path rules), at most [`MAX_ROOT_PATH_LEN`] bytes. The services' bus hands
/// the path to iceoryx2 as it is, so a path outside these rules would pass `yonder config
/// check` and then stop every service at start-up.
pub fn is_bus_root_path(p: &str) -> bool {
    p.len() <= MAX_ROOT_PATH_LEN
        && p.bytes()
            .all(|b| (b' '..=b'~').contains(&b) && !b"<>\"|?*".contains(&b))
}

/// Why `dir` (absolute, normalised) cannot be a stack's own root path: the file-system root, a
/// top-level directory, the temporary directory, a home directory or another directory that
/// other programs share; `None` when it can be.
pub fn shared_directory(dir: &Path) -> Option<&'static str> {
    let depth = dir
        .components()
        .filter(|c| matches!(c, Component::Normal(_)))
        .count();
    if depth == 0 {
        return Some("the file-system root");
    }
    let same = |other: &Path| other.is_absolute() && resolve(Path::new("/"), other) == dir;
    if same(&std::env::temp_dir()) {
        return Some("the system's temporary directory");
    }
    for (var, what) in [
        ("HOME", "the home directory"),
        ("XDG_RUNTIME_DIR", "the user's runtime directory"),
    ] {
        if let Some(v) = std::env::var_os(var)
            && !v.is_empty()
            && same(Path::new(&v))
        {
            return Some(what);
        }
    }
    if depth == 1 {
        return Some("a top-level system directory");
    }
    const SHARED: [&str; 16] = [
        "/var/tmp",
        "/var/lib",
        "/var/log",
        "/var/cache",
        "/var/run",
        "/var/lock",
        "/var/spool",
        "/run/user",
        "/run/lock",
        "/run/shm",
        "/dev/shm",
        "/dev/mqueue",
        "/usr/local",
        "/usr/share",
        "/usr/lib",
        "/usr/bin",
    ];
    if SHARED.iter().any(|s| Path::new(s) == dir) {
        return Some("a directory that other programs share");
    }
    if depth == 2 && dir.starts_with("/home") {
        return Some("a home directory");
    }
    None
}

const NS_PER_MS: i64 = 1_000_000;
const NS_PER_US: i64 = 1_000;

/// A service that the `yonder` binary can run (`yonder run <name>`) and the launcher start.
///
/// Only services with a section in [`StackFile`] are known.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ServiceKind {
    /// The simulated plant: robot, camera and range sensors on the bus, or (serial mode) the
    /// robot's RF modem and the vision PC emulated on pseudo-terminals.
    PlantSim,
    /// The serial devices: vision PC and robot RF link ↔ `vision/pose`, `robot/ranges`,
    /// `robot/wheel_cmd`.
    Acquisition,
    /// The DEVS Command Filter: `operator/command` → `filter/command`.
    CommandFilter,
    /// The control loop at T_r: path generator and follower → `robot/wheel_cmd`.
    Control,
    /// Range and posture feedback to the operator: `remote/feedback`.
    SupervisorFeed,
    /// The only process with a network socket: the authenticated UDP link to the operator.
    Gateway,
    /// The passive recorder: every topic into MCAP files, and the read-only live Foxglove
    /// view (`[record]`).
    Record,
}

impl ServiceKind {
    /// Every known service, in the default start order.
    pub const ALL: [ServiceKind; 7] = [
        ServiceKind::PlantSim,
        ServiceKind::Acquisition,
        ServiceKind::CommandFilter,
        ServiceKind::Control,
        ServiceKind::SupervisorFeed,
        ServiceKind::Gateway,
        ServiceKind::Record,
    ];

    /// The name used in the config, on the command line and as the bus node name.
    pub const fn name(self) -> &'static str {
        match self {
            ServiceKind::PlantSim => "plant-sim",
            ServiceKind::Acquisition => "acquisition",
            ServiceKind::CommandFilter => "command-filter",
            ServiceKind::Control => "control",
            ServiceKind::SupervisorFeed => "supervisor-feed",
            ServiceKind::Gateway => "gateway",
            ServiceKind::Record => "record",
        }
    }

    /// `plant-sim, command-filter, …` for messages.
    pub fn known_list() -> String {
        Self::ALL.map(Self::name).join(", ")
    }
}

impl fmt::Display for ServiceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not one of [`ServiceKind::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown service `{0}`: expected one of {known}", known = ServiceKind::known_list())]
pub struct UnknownService(pub String);

impl FromStr for ServiceKind {
    type Err = UnknownService;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownService(s.to_owned()))
    }
}

// ------------------------------------------------------------------------------ the file

/// A stack configuration file as written. Only `[stack]` with `name`, `root-path` and
/// `prefix` is required; everything else has the thesis's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StackFile {
    /// Bus, architecture, what to launch.
    pub stack: StackSection,
    /// Parameters shared by several services.
    #[serde(default)]
    pub thesis: ThesisSection,
    /// `[plant-sim]`.
    #[serde(default)]
    pub plant_sim: PlantSimSection,
    /// `[acquisition]`.
    #[serde(default)]
    pub acquisition: AcquisitionSection,
    /// `[command-filter]`.
    #[serde(default)]
    pub command_filter: CommandFilterSection,
    /// `[control]`.
    #[serde(default)]
    pub control: ControlSection,
    /// `[supervisor-feed]`.
    #[serde(default)]
    pub supervisor_feed: SupervisorFeedSection,
    /// `[gateway]`.
    #[serde(default)]
    pub gateway: GatewaySection,
    /// `[record]`.
    #[serde(default)]
    pub record: RecordSection,
    /// `[launch]`.
    #[serde(default)]
    pub launch: LaunchSection,
}

impl StackFile {
    /// A file with the given `[stack]` section and every other section at its default.
    pub fn new(stack: StackSection) -> Self {
        Self {
            stack,
            thesis: ThesisSection::default(),
            plant_sim: PlantSimSection::default(),
            acquisition: AcquisitionSection::default(),
            command_filter: CommandFilterSection::default(),
            control: ControlSection::default(),
            supervisor_feed: SupervisorFeedSection::default(),
            gateway: GatewaySection::default(),
            record: RecordSection::default(),
            launch: LaunchSection::default(),
        }
    }
}

/// `[stack]`: what makes one stack distinct from another on the same machine.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StackSection {
    /// A name for people (logs, `yonder stats`).
    pub name: String,
    /// iceoryx2 root path for node and service files; relative to the config file's
    /// directory unless absolute.
    pub root_path: PathBuf,
    /// Prefix of every iceoryx2 service and file name of this stack: 1 to 32 ASCII letters,
    /// digits, `_` or `-`.
    pub prefix: String,
    /// `direct`, `I`, `II`, `III` or `final` (spec §1.3). Default `final`.
    #[serde(default = "default_architecture")]
    pub architecture: String,
    /// Where services write their histogram logs at shutdown; none = no logs. Relative to
    /// the config file's directory unless absolute.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_dir: Option<PathBuf>,
    /// Period of every service's `health/<service>` report (ms). Default 1000.
    #[serde(default = "default_health_period_ms")]
    pub health_period_ms: u64,
    /// What `yonder launch` starts, in this order. Default: the simulated stack, `plant-sim`,
    /// `command-filter`, `control`, `supervisor-feed` (`gateway` needs a key file and
    /// `acquisition` serial devices, so both are listed explicitly).
    #[serde(default = "default_services")]
    pub services: Vec<String>,
}

impl StackSection {
    /// A section with the given identity and the defaults for the rest.
    pub fn new(name: &str, root_path: impl Into<PathBuf>, prefix: &str) -> Self {
        Self {
            name: name.to_owned(),
            root_path: root_path.into(),
            prefix: prefix.to_owned(),
            architecture: default_architecture(),
            log_dir: None,
            health_period_ms: default_health_period_ms(),
            services: default_services(),
        }
    }

    fn validate(&self, prefix: &str, v: &mut Violations) {
        if self.name.trim().is_empty() {
            v.push(join(prefix, "name"), "\"\"", "must not be empty");
        }
        let p = &self.prefix;
        if p.is_empty()
            || p.len() > MAX_PREFIX_LEN
            || !p
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            v.push(
                join(prefix, "prefix"),
                format!("{p:?}"),
                "must be 1 to 32 ASCII letters, digits, '_' or '-'",
            );
        }
        match self.root_path.to_str() {
            None | Some("") => v.push(
                join(prefix, "root-path"),
                format!("{:?}", self.root_path),
                "must be a non-empty UTF-8 path",
            ),
            Some(p) if !is_bus_root_path(p) => v.push(
                join(prefix, "root-path"),
                format!("{p:?}"),
                format!(
                    "must resolve to at most {MAX_ROOT_PATH_LEN} printable ASCII characters \
                     without any of < > \" | ? * (iceoryx2's path rules)"
                ),
            ),
            Some(p) => {
                if let Some(what) = shared_directory(Path::new(p)) {
                    v.push(
                        join(prefix, "root-path"),
                        format!("{p:?}"),
                        format!(
                            "is {what}: the stack needs a directory of its own (yonder launch \
                             removes what the stack creates there), e.g. \"/tmp/yonder/{}\"",
                            if self.name.trim().is_empty() {
                                "sim"
                            } else {
                                self.name.trim()
                            }
                        ),
                    );
                }
            }
        }
        v.range_int(
            prefix,
            "health-period-ms",
            self.health_period_ms,
            10,
            60_000,
        );
    }
}

fn default_architecture() -> String {
    Architecture::Final.name().to_owned()
}

fn default_health_period_ms() -> u64 {
    1000
}

/// The services of the simulated stack, in start order: [`StackSection::services`]'s default.
pub const DEFAULT_SERVICES: [ServiceKind; 4] = [
    ServiceKind::PlantSim,
    ServiceKind::CommandFilter,
    ServiceKind::Control,
    ServiceKind::SupervisorFeed,
];

fn default_services() -> Vec<String> {
    DEFAULT_SERVICES.map(|k| k.name().to_owned()).to_vec()
}

/// `[thesis]`: the architecture's parameters that more than one service needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ThesisSection {
    /// T, the operator's command period (s). Table 4.4: 0.4.
    pub command_period_s: f64,
    /// T_p, the Command Filter's time advance in architectures III and final (s) [R-9].
    /// Default 0.05 = T_r.
    pub processing_time_s: f64,
    /// Bound of the Command Queue [A-3]. Default 4096.
    pub queue_capacity: usize,
    /// `[thesis.robot]`: limits and geometry, `period-s` = T_r (Table 4.4).
    pub robot: RobotParams,
    /// `[thesis.path]`: path generator and follower.
    pub path: PathParams,
    /// `[thesis.guard]`: the obstacle guard near obstacles.
    pub guard: ObstacleGuardParams,
    /// `[thesis.control]`: the remote controller.
    pub control: ControlParams,
    /// `[thesis.sensors]`: the IR range sensors (Table 4.4).
    pub sensors: RangeSensorParams,
}

impl Default for ThesisSection {
    fn default() -> Self {
        Self {
            command_period_s: 0.4,
            processing_time_s: 0.05,
            queue_capacity: 4096,
            robot: RobotParams::table_4_4(),
            path: PathParams::default(),
            guard: ObstacleGuardParams::default(),
            control: ControlParams::default(),
            sensors: RangeSensorParams::default(),
        }
    }
}

impl ThesisSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(
            prefix,
            "command-period-s",
            self.command_period_s,
            0.01,
            10.0,
        );
        v.range(
            prefix,
            "processing-time-s",
            self.processing_time_s,
            0.001,
            60.0,
        );
        v.range_int(prefix, "queue-capacity", self.queue_capacity, 1, 1 << 20);
        self.robot.validate(&join(prefix, "robot"), v);
        self.path.validate(&join(prefix, "path"), v);
        self.guard.validate(&join(prefix, "guard"), v);
        self.control.validate(&join(prefix, "control"), v);
        self.sensors.validate(&join(prefix, "sensors"), v);
    }
}

/// `[plant-sim]`: the simulated robot, camera and range sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct PlantSimSection {
    /// Integration step of the plant (ms). Default 5.
    pub step_ms: u64,
    /// `vision/pose` rate (Hz). Default 30, the overhead camera.
    pub vision_hz: f64,
    /// `robot/ranges` rate (Hz). Default 20.
    pub ranges_hz: f64,
    /// The real environment's map; relative to the config file's directory unless
    /// absolute. Required when plant-sim is in `stack.services`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map: Option<PathBuf>,
    /// Where the robot starts; must be free in the map.
    pub start: StartPose,
    /// Measurement noise (uniform ± half-width). Default: vision ±1 cm (spec §12), ±0.01
    /// rad, ranges ±0.5 cm.
    pub noise: NoiseSpec,
    /// Seed of the noise.
    pub seed: u64,
    /// Where plant-sim keeps the robot's posture (rewritten every 100 ms), so that after a
    /// crash the restarted plant continues from where the robot stood instead of putting it
    /// back at `start`: a real robot does not move when a process restarts. Read only by a
    /// restarted plant-sim (`yonder launch` tells it with `YONDER_RESTARTS`); relative to this
    /// file unless absolute. Default: none (every start is at `start`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resume_file: Option<PathBuf>,
    /// The wheels stop after this many control periods without a wheel command. Default 3.
    /// In serial mode the simulated robot firmware's watchdog, counted in setpoints or
    /// keep-alives.
    pub watchdog_periods: u32,
    /// Serial mode: instead of publishing `vision/pose` and `robot/ranges` and reading
    /// `robot/wheel_cmd`, emulate the robot's RF modem and the vision PC on pseudo-terminals
    /// (paced at `acquisition`'s baud rates) for `acquisition` to open. `sim/truth` is still
    /// published. `yonder run plant-sim --serial` sets it from the command line. Default false.
    pub serial: bool,
    /// Serial mode: the symlink to the simulated robot's pty (it must equal
    /// `acquisition.robot-port.path`); relative to the config file's directory unless absolute.
    /// While a file `<robot-link>.unplug` exists the device is unplugged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot_link: Option<PathBuf>,
    /// Serial mode: the symlink to the simulated vision PC's pty (it must equal
    /// `acquisition.vision-port.path`); relative to the config file's directory unless
    /// absolute. While a file `<vision-link>.unplug` exists the device is unplugged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vision_link: Option<PathBuf>,
    /// `[plant-sim.robot-link-noise]`: damage on the simulated RF link, both directions (the
    /// robot → host direction uses `seed`, host → robot `seed + 1`). Default: none.
    pub robot_link_noise: NoiseParams,
    /// `[plant-sim.vision-link-noise]`: damage on the simulated vision link. Default: none.
    pub vision_link_noise: NoiseParams,
    /// `[plant-sim.rt]`.
    pub rt: RtSettings,
}

impl Default for PlantSimSection {
    fn default() -> Self {
        Self {
            step_ms: 5,
            vision_hz: 30.0,
            ranges_hz: 20.0,
            map: None,
            start: StartPose::default(),
            noise: NoiseSpec {
                pose_cm: 1.0,
                heading_rad: 0.01,
                range_cm: 0.5,
            },
            seed: 1,
            resume_file: None,
            watchdog_periods: 3,
            serial: false,
            robot_link: None,
            vision_link: None,
            robot_link_noise: NoiseParams {
                seed: 2,
                ..NoiseParams::default()
            },
            vision_link_noise: NoiseParams {
                seed: 3,
                ..NoiseParams::default()
            },
            rt: RtSettings::default(),
        }
    }
}

impl PlantSimSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "step-ms", self.step_ms, 1, 100);
        v.range(prefix, "vision-hz", self.vision_hz, 0.1, 1000.0);
        v.range(prefix, "ranges-hz", self.ranges_hz, 0.1, 1000.0);
        let start = join(prefix, "start");
        v.range(&start, "x-cm", self.start.x_cm, 0.0, 100_000.0);
        v.range(&start, "y-cm", self.start.y_cm, 0.0, 100_000.0);
        v.range(&start, "theta-deg", self.start.theta_deg, -360.0, 360.0);
        let noise = join(prefix, "noise");
        v.range(&noise, "pose-cm", self.noise.pose_cm, 0.0, 50.0);
        v.range(&noise, "heading-rad", self.noise.heading_rad, 0.0, 1.0);
        v.range(&noise, "range-cm", self.noise.range_cm, 0.0, 50.0);
        v.range_int(
            prefix,
            "watchdog-periods",
            i64::from(self.watchdog_periods),
            1,
            1000,
        );
        if self
            .resume_file
            .as_ref()
            .is_some_and(|p| p.as_os_str().is_empty())
        {
            v.push(
                join(prefix, "resume-file"),
                "\"\"",
                "must name a file, e.g. \"plant.pose\", or be left out",
            );
        }
        if self.serial {
            for (key, link) in [
                ("robot-link", &self.robot_link),
                ("vision-link", &self.vision_link),
            ] {
                if link.as_ref().is_none_or(|p| p.as_os_str().is_empty()) {
                    v.push(
                        join(prefix, key),
                        "(none)",
                        "must name the symlink the simulated device creates when \
                         plant-sim.serial = true, e.g. \"dev/robot\" (relative to this file)",
                    );
                }
            }
        }
        self.robot_link_noise
            .validate(&join(prefix, "robot-link-noise"), v);
        self.vision_link_noise
            .validate(&join(prefix, "vision-link-noise"), v);
        self.rt.validate(&join(prefix, "rt"), v);
    }
}

/// `[acquisition]`: the robot PC's serial devices (`docs/serial-protocols.md`,
/// `docs/real-robot.md`): pose frames from the vision PC → `vision/pose`, telemetry from the
/// robot → `robot/ranges`, `robot/wheel_cmd` → LM629 setpoints to the robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct AcquisitionSection {
    /// `[acquisition.robot-port]`: the RF modem. Default `/dev/ttyUSB0` at 19 200 bps (§12).
    pub robot_port: PortParams,
    /// `[acquisition.vision-port]`: the vision PC. Default `/dev/ttyS1` at 57 600 bps (§12);
    /// keys left out keep these defaults.
    #[serde(deserialize_with = "crate::serial::deserialize_vision_port")]
    pub vision_port: PortParams,
    /// `[acquisition.scale]`: encoder, gear, wheel and LM629 clock, for the velocity unit.
    pub scale: Lm629Scale,
    /// When no new wheel command arrived for this long since the last frame sent to the
    /// robot, a KeepAlive holds the robot's watchdog off (ms). Default 100: two control
    /// periods, an own choice.
    pub keepalive_ms: u64,
    /// A wheel command older than this is not kept alive: the robot gets a Stop (ms).
    /// Default 150: the firmware watchdog's three control periods, so a silent controller
    /// stops the robot as fast through acquisition as without it.
    pub command_timeout_ms: u64,
    /// Longest wait of the bus thread between two looks at `robot/wheel_cmd` and of the robot
    /// thread between two looks for a frame to send (µs; the robot port waits whole
    /// milliseconds, at least one). Default 1000.
    pub poll_us: u64,
    /// `[acquisition.rt]`: applied to the bus thread; the two port threads inherit it.
    pub rt: RtSettings,
}

impl Default for AcquisitionSection {
    fn default() -> Self {
        Self {
            robot_port: PortParams::rf_link("/dev/ttyUSB0"),
            vision_port: PortParams::vision(crate::serial::DEFAULT_VISION_PATH),
            scale: Lm629Scale::default(),
            keepalive_ms: 100,
            command_timeout_ms: 150,
            poll_us: 1000,
            rt: RtSettings::default(),
        }
    }
}

impl AcquisitionSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        self.robot_port.validate(&join(prefix, "robot-port"), v);
        self.vision_port.validate(&join(prefix, "vision-port"), v);
        self.scale.validate(&join(prefix, "scale"), v);
        v.range_int(prefix, "keepalive-ms", self.keepalive_ms, 1, 10_000);
        v.range_int(
            prefix,
            "command-timeout-ms",
            self.command_timeout_ms,
            1,
            60_000,
        );
        v.range_int(prefix, "poll-us", self.poll_us, 100, 100_000);
        self.rt.validate(&join(prefix, "rt"), v);
    }
}

/// `[command-filter]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct CommandFilterSection {
    /// How often the filter polls `operator/command` and its generator (µs). Default 500.
    pub poll_us: u64,
    /// `[command-filter.rt]`.
    pub rt: RtSettings,
}

impl Default for CommandFilterSection {
    fn default() -> Self {
        Self {
            poll_us: 500,
            rt: RtSettings::default(),
        }
    }
}

impl CommandFilterSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "poll-us", self.poll_us, 10, 1_000_000);
        self.rt.validate(&join(prefix, "rt"), v);
    }
}

/// `[control]`: the loop at T_r.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ControlSection {
    /// Loop period (ms); must equal `thesis.robot.period-s` × 1000. Default 50.
    pub period_ms: u64,
    /// No fresh `vision/pose` for this long: hold the robot (ms). Default 200, an own choice:
    /// six camera frames.
    pub pose_timeout_ms: u64,
    /// What the robot does when nothing comes from the operator: `"finish-path"` (default,
    /// the thesis's behaviour: it finishes the path it has and stops) or
    /// `{ stop-after-ms = N }` (it stops after N ms of silence). Shown to the operator.
    pub on_link_silence: OnLinkSilence,
    /// `[control.rt]`.
    pub rt: RtSettings,
}

/// `[control] on-link-silence`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnLinkSilence {
    /// Finish the path received, then stop (Δs → 0).
    #[default]
    FinishPath,
    /// Stop after this many ms without a datagram from the operator.
    StopAfterMs(u64),
}

impl OnLinkSilence {
    /// The controller's policy.
    pub fn policy(self) -> teleop::control::LinkSilence {
        match self {
            OnLinkSilence::FinishPath => teleop::control::LinkSilence::FinishPath,
            OnLinkSilence::StopAfterMs(ms) => teleop::control::LinkSilence::StopAfter {
                after_ns: int(ms).saturating_mul(NS_PER_MS),
            },
        }
    }
}

impl Default for ControlSection {
    fn default() -> Self {
        Self {
            period_ms: 50,
            pose_timeout_ms: 200,
            on_link_silence: OnLinkSilence::FinishPath,
            rt: RtSettings::default(),
        }
    }
}

impl ControlSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "period-ms", self.period_ms, 1, 1000);
        v.range_int(prefix, "pose-timeout-ms", self.pose_timeout_ms, 1, 60_000);
        if let OnLinkSilence::StopAfterMs(ms) = self.on_link_silence {
            // The gateway reports the link at most every 100 ms: a shorter silence cannot be
            // told from the reporting delay.
            v.range_int(
                &join(prefix, "on-link-silence"),
                "stop-after-ms",
                ms,
                200,
                600_000,
            );
        }
        self.rt.validate(&join(prefix, "rt"), v);
    }
}

/// `[supervisor-feed]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SupervisorFeedSection {
    /// How often it polls its inputs (µs). Default 1000.
    pub poll_us: u64,
    /// `[supervisor-feed.rt]`.
    pub rt: RtSettings,
}

impl Default for SupervisorFeedSection {
    fn default() -> Self {
        Self {
            poll_us: 1000,
            rt: RtSettings::default(),
        }
    }
}

impl SupervisorFeedSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(prefix, "poll-us", self.poll_us, 10, 1_000_000);
        self.rt.validate(&join(prefix, "rt"), v);
    }
}

/// `[gateway]`: the robot PC's end of the internet link (`docs/wire-protocol.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct GatewaySection {
    /// UDP address to listen on. Default `0.0.0.0:7700`.
    pub listen: String,
    /// The robot's private key (`yonder keygen --out robot.key`, mode 0600), relative to this
    /// file. Default `robot.key`. Its public key goes into each operator's config.
    pub key_file: PathBuf,
    /// An optional pre-shared key (`yonder keygen --psk --out link.psk`), a second secret every
    /// operator must hold too; relative to this file.
    pub psk_file: Option<PathBuf>,
    /// The operators allowed to connect, by name and public key (`yonder keygen` prints the
    /// line to paste). Removing one revokes it: its session ends and its next handshake is
    /// refused (the gateway re-reads this list when the file changes).
    pub operators: Vec<AllowedOperator>,
    /// No authenticated datagram from the operator for this long: the link is down (ms).
    /// Default 1000. The robot then finishes the path it has and stops.
    pub link_timeout_ms: u64,
    /// How often the gateway pings the operator for RTT and clock offset (ms). Default 500.
    pub ping_period_ms: u64,
    /// How often it sends the health summary (ms). Default 1000.
    pub summary_period_ms: u64,
    /// How often it polls its socket and topics (µs). Default 500. While datagrams keep
    /// arriving faster than one poll reads, it reads on without sleeping.
    pub poll_us: u64,
    /// The socket's receive buffer (KiB, `SO_RCVBUF`; Linux doubles it for its bookkeeping).
    /// Default 4096: at 100 000 datagrams/s of junk a few tens of ms pass before it
    /// overflows, instead of the kernel default's 2 ms. Above `net.core.rmem_max` it needs
    /// CAP_NET_ADMIN; without, the gateway warns and runs with what it got.
    pub recv_buffer_kb: u64,
    /// Where the newest handshake time of each operator is kept across restarts, so that a
    /// restarted gateway refuses replays of handshakes it answered before (they can never
    /// complete a session: new keys every handshake; this only saves the work). Optional,
    /// relative to this file.
    pub session_floor_file: Option<PathBuf>,
    /// `[gateway.link]`: session lifetimes and rate limits.
    pub link: crate::link::LinkParams,
    /// `[gateway.clock]`: the four-stamp clock filter.
    pub clock: crate::link::ClockSyncParams,
    /// `[gateway.rt]`.
    pub rt: RtSettings,
}

impl Default for GatewaySection {
    fn default() -> Self {
        Self {
            listen: "0.0.0.0:7700".to_owned(),
            key_file: PathBuf::from("robot.key"),
            psk_file: None,
            operators: Vec::new(),
            link_timeout_ms: 1000,
            ping_period_ms: 500,
            summary_period_ms: 1000,
            poll_us: 500,
            recv_buffer_kb: 16384,
            session_floor_file: None,
            link: crate::link::LinkParams::default(),
            clock: crate::link::ClockSyncParams::default(),
            rt: RtSettings::default(),
        }
    }
}

/// One line of `[gateway] operators`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct AllowedOperator {
    /// Shown in `yonder stats` and the gateway's log: 1 to 32 letters, digits, `.`, `_`, `-`.
    pub name: String,
    /// Its public key: 64 hex digits (`yonder keygen` prints it).
    pub public_key: String,
}

impl GatewaySection {
    /// The allow list, parsed (the config is valid, so every key parses).
    pub fn allowed_operators(&self) -> Vec<link::OperatorEntry> {
        self.operators
            .iter()
            .filter_map(|o| {
                Some(link::OperatorEntry {
                    name: o.name.clone(),
                    public_key: link::PublicKey::parse(&o.public_key).ok()?,
                })
            })
            .collect()
    }

    fn validate_operators(&self, prefix: &str, v: &mut Violations) {
        if self.operators.len() > link::robot::MAX_OPERATORS {
            v.push(
                join(prefix, "operators"),
                format!("{} entries", self.operators.len()),
                format!("at most {} operators", link::robot::MAX_OPERATORS),
            );
        }
        let mut keys = Vec::new();
        for (i, o) in self.operators.iter().enumerate() {
            let at = format!("{prefix}.operators[{i}]");
            let name_ok = !o.name.is_empty()
                && o.name.len() <= 32
                && o.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
            if !name_ok {
                v.push(
                    join(&at, "name"),
                    format!("{:?}", o.name),
                    "must be 1 to 32 letters, digits, '.', '_' or '-'",
                );
            } else if self.operators[..i].iter().any(|p| p.name == o.name) {
                v.push(
                    join(&at, "name"),
                    format!("{:?}", o.name),
                    "is used twice; every operator needs a name of its own",
                );
            }
            match link::PublicKey::parse(&o.public_key) {
                Ok(k) if keys.contains(&k) => v.push(
                    join(&at, "public-key"),
                    format!("{:?}", o.public_key),
                    "is listed twice; every operator needs a key pair of its own",
                ),
                Ok(k) => keys.push(k),
                // The key is public: echoing it is fine.
                Err(e) => v.push(
                    join(&at, "public-key"),
                    format!("{:?}", o.public_key),
                    format!(
                        "{e}: paste the public key `yonder keygen` printed on that operator's PC"
                    ),
                ),
            }
        }
    }

    fn validate(&self, prefix: &str, v: &mut Violations) {
        self.validate_operators(prefix, v);
        if self.listen.parse::<std::net::SocketAddr>().is_err() {
            v.push(
                join(prefix, "listen"),
                format!("{:?}", self.listen),
                "must be an address:port such as 0.0.0.0:7700",
            );
        }
        v.range_int(prefix, "link-timeout-ms", self.link_timeout_ms, 50, 600_000);
        v.range_int(prefix, "ping-period-ms", self.ping_period_ms, 10, 60_000);
        v.range_int(
            prefix,
            "summary-period-ms",
            self.summary_period_ms,
            100,
            60_000,
        );
        v.range_int(prefix, "poll-us", self.poll_us, 10, 1_000_000);
        v.range_int(prefix, "recv-buffer-kb", self.recv_buffer_kb, 16, 1_048_576);
        self.link.validate(&join(prefix, "link"), v);
        self.clock.validate(&join(prefix, "clock"), v);
        self.rt.validate(&join(prefix, "rt"), v);
    }

    /// The listen address (validated).
    pub fn listen_addr(&self) -> std::net::SocketAddr {
        self.listen
            .parse()
            .unwrap_or_else(|_| std::net::SocketAddr::from(([0, 0, 0, 0], 7700)))
    }
}

/// `[record]`: the recorder (`yonder record`, or `record` in `stack.services`): every topic of
/// the bus into MCAP files (`docs/recording.md`), and optionally the live, read-only Foxglove
/// WebSocket view of the same channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RecordSection {
    /// The recording; relative to this file unless absolute. An existing file is never
    /// overwritten: the recorder picks `<stem>.1.mcap`, `<stem>.2.mcap`, … instead. Default
    /// `recordings/stack.mcap`.
    pub out: PathBuf,
    /// The topics to record (without the bus prefix: `vision/pose`, `health/control`, …);
    /// empty = every topic of the stack. Default empty.
    pub topics: Vec<String>,
    /// A chunk is closed (compressed, indexed, safe on disk) at this size, KiB. Default 256.
    pub chunk_kb: u64,
    /// … or this long after its first message (ms): what a crash can lose at most. Default
    /// 1000.
    pub chunk_ms: u64,
    /// Start a new file when the current one reaches this size (MiB); 0 = never. Default 0.
    pub rotate_mb: u64,
    /// Start a new file when the current one spans this long (s); 0 = never. Default 0.
    pub rotate_s: u64,
    /// How often the bus is drained (µs). Every topic's subscriber buffer must hold what
    /// arrives in one period; the default 2000 is far inside the tightest (vision/pose, 4
    /// samples at 30 Hz). Default 2000.
    pub poll_us: u64,
    /// Samples the bus thread can hand to the file thread before it must drop (and count)
    /// them, when the disk stalls. Default 8192.
    pub queue: usize,
    /// Serve the live Foxglove WebSocket view on this address (read-only: it never publishes).
    /// Keep it on loopback (`127.0.0.1:8765`) and reach it through an SSH tunnel; another
    /// address exposes the robot's telemetry to that network. Default: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub foxglove: Option<String>,
    /// Most simultaneous Foxglove clients. Default 4.
    pub foxglove_clients: usize,
    /// `[record.rt]`.
    pub rt: RtSettings,
}

impl Default for RecordSection {
    fn default() -> Self {
        Self {
            out: PathBuf::from("recordings/stack.mcap"),
            topics: Vec::new(),
            chunk_kb: 256,
            chunk_ms: 1000,
            rotate_mb: 0,
            rotate_s: 0,
            poll_us: 2000,
            queue: 8192,
            foxglove: None,
            foxglove_clients: 4,
            rt: RtSettings::default(),
        }
    }
}

/// Every topic a stack can carry: the fixed ones, `sim/truth` and a health topic per service.
pub fn known_topics() -> Vec<String> {
    let mut t: Vec<String> = ipc_types::FIXED_TOPICS
        .iter()
        .map(|(n, _)| (*n).to_owned())
        .collect();
    t.push(ipc_types::SIM_TRUTH.to_owned());
    t.extend(
        ServiceKind::ALL
            .iter()
            .map(|k| ipc_types::health_topic(k.name())),
    );
    t
}

impl RecordSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        if self.out.as_os_str().is_empty() {
            v.push(
                join(prefix, "out"),
                "\"\"",
                "must name the recording, e.g. \"run.mcap\"",
            );
        }
        let known = known_topics();
        for (i, t) in self.topics.iter().enumerate() {
            if !known.contains(t) {
                v.push(
                    join(prefix, "topics"),
                    format!("{t:?}"),
                    format!("unknown topic: expected one of {}", known.join(", ")),
                );
            } else if self.topics[..i].contains(t) {
                v.push(
                    join(prefix, "topics"),
                    format!("{t:?}"),
                    "listed twice: list each topic once",
                );
            }
        }
        v.range_int(prefix, "chunk-kb", int(self.chunk_kb), 16, 65_536);
        v.range_int(prefix, "chunk-ms", int(self.chunk_ms), 10, 60_000);
        v.range_int(prefix, "rotate-mb", int(self.rotate_mb), 0, 1_000_000);
        v.range_int(prefix, "rotate-s", int(self.rotate_s), 0, 604_800);
        v.range_int(prefix, "poll-us", int(self.poll_us), 100, 50_000);
        v.range_int(prefix, "queue", int(self.queue), 64, 1 << 20);
        v.range_int(
            prefix,
            "foxglove-clients",
            int(self.foxglove_clients),
            1,
            64,
        );
        if let Some(a) = &self.foxglove
            && a.parse::<std::net::SocketAddr>().is_err()
        {
            v.push(
                join(prefix, "foxglove"),
                format!("{a:?}"),
                "must be an address:port such as 127.0.0.1:8765",
            );
        }
        self.rt.validate(&join(prefix, "rt"), v);
    }

    /// The Foxglove address (validated), if configured.
    pub fn foxglove_addr(&self) -> Option<std::net::SocketAddr> {
        self.foxglove.as_deref().and_then(|a| a.parse().ok())
    }
}

/// `[launch]`: how `yonder launch` supervises the services.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct LaunchSection {
    /// First restart delay after a service died (ms); doubles per consecutive failure.
    /// Default 200.
    pub restart_initial_ms: u64,
    /// Cap of the restart delay (ms). A service that ran at least this long before dying
    /// starts again from `restart-initial-ms`. Default 5000.
    pub restart_max_ms: u64,
    /// After SIGTERM, how long to wait before SIGKILL (ms). Default 3000.
    pub stop_timeout_ms: u64,
    /// Failures in a row, each within `restart-max-ms` of the start, after which the launcher
    /// gives a service up instead of restarting it again. Default 10 (about 30 s of
    /// restarts with the default delays).
    pub restart_limit: u32,
}

impl Default for LaunchSection {
    fn default() -> Self {
        Self {
            restart_initial_ms: 200,
            restart_max_ms: 5000,
            stop_timeout_ms: 3000,
            restart_limit: 10,
        }
    }
}

impl LaunchSection {
    fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range_int(
            prefix,
            "restart-initial-ms",
            self.restart_initial_ms,
            1,
            60_000,
        );
        v.range_int(prefix, "restart-max-ms", self.restart_max_ms, 1, 600_000);
        v.range_int(prefix, "stop-timeout-ms", self.stop_timeout_ms, 1, 600_000);
        v.range_int(prefix, "restart-limit", self.restart_limit, 1, 1000);
    }
}

fn int<T: TryInto<i64>>(x: T) -> i64 {
    x.try_into().unwrap_or(i64::MAX)
}

// --------------------------------------------------------------------------- the errors

/// Why a stack configuration could not be loaded. Every message starts with the file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The config file could not be read: missing, not a regular file, too large, not text.
    #[error("{source}")]
    Read {
        /// The file as given.
        file: PathBuf,
        /// What was wrong with it.
        source: ReadFileError,
    },
    /// Not TOML of the stack schema: a syntax error, an unknown key, a missing field or a
    /// wrong type. The message keeps toml's line and column and names the key.
    #[error("{}: {message}", file.display())]
    Parse {
        /// The file as given.
        file: PathBuf,
        /// toml's message.
        message: String,
    },
    /// Well-formed, but values out of range or inconsistent: every violation, one per line.
    #[error("{}", render_violations(file, violations))]
    Invalid {
        /// The file as given.
        file: PathBuf,
        /// Every violation, with its field path and rule.
        violations: Violations,
    },
}

impl ConfigError {
    /// The violations of an [`ConfigError::Invalid`] error; empty otherwise.
    pub fn violations(&self) -> &[teleop::validate::Violation] {
        match self {
            ConfigError::Invalid { violations, .. } => &violations.list,
            _ => &[],
        }
    }
}

/// `file: [section] key = value: rule`, one line per violation.
fn render_violations(file: &Path, v: &Violations) -> String {
    let lines: Vec<String> = v.list.iter().map(|x| render_one(file, x, "")).collect();
    lines.join("\n")
}

/// `file: {tag}[section] key = value: rule`.
fn render_one(file: &Path, x: &teleop::validate::Violation, tag: &str) -> String {
    let located = match x.field.rsplit_once('.') {
        Some((section, key)) => format!("[{section}] {key}"),
        None => x.field.clone(),
    };
    format!(
        "{}: {tag}{located} = {}: {}",
        file.display(),
        x.value,
        x.rule
    )
}

// ------------------------------------------------------------- the files a config names

/// The files a configuration names, as [`StackConfig::parse_with_files`] sees them: always
/// by their resolved, absolute path.
pub trait ConfigFiles {
    /// The contents of a text file (the plant-sim map), read as [`crate::files::read_text`]
    /// does: a regular file of at most `limit` bytes.
    fn read_text(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<String, ReadFileError>;
    /// Whether a regular file of at most `limit` bytes is there (the gateway's key file).
    fn check_regular(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<(), ReadFileError>;
}

/// The real file system: what [`StackConfig::load`] and [`StackConfig::parse`] use.
#[derive(Debug, Clone, Copy, Default)]
pub struct DiskFiles;

impl ConfigFiles for DiskFiles {
    fn read_text(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<String, ReadFileError> {
        crate::files::read_text(path, what, limit)
    }
    fn check_regular(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<(), ReadFileError> {
        crate::files::check_regular(path, what, limit)
    }
}

// ------------------------------------------------------------------- the validated config

/// A stack configuration whose every rule holds, with paths resolved and the plant-sim map
/// loaded. Built only by [`StackConfig::load`] / [`StackConfig::parse`]; read-only.
#[derive(Debug, Clone)]
pub struct StackConfig {
    source: PathBuf,
    file: StackFile,
    architecture: Architecture,
    services: Vec<ServiceKind>,
    map: Option<Map>,
    warnings: Violations,
}

impl StackConfig {
    /// Reads, parses, resolves and validates the config file at `path`.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        Self::load_with(path, |_| {})
    }

    /// [`StackConfig::load`] with command-line overrides: `edit` changes the file as parsed,
    /// before paths are resolved and anything is validated (e.g. `yonder run plant-sim
    /// --serial` sets `plant-sim.serial`), so every rule holds for the values in effect.
    pub fn load_with(
        path: impl AsRef<Path>,
        edit: impl FnOnce(&mut StackFile),
    ) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = crate::files::read_text(path, "stack configuration", MAX_CONFIG_BYTES).map_err(
            |source| ConfigError::Read {
                file: path.to_path_buf(),
                source,
            },
        )?;
        Self::parse_with(path, &text, edit)
    }

    /// Parses `text` as the contents of `path` (used for messages and as the base of
    /// relative paths), then resolves and validates it; reads the map file it names.
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        Self::parse_with(path, text, |_| {})
    }

    /// [`StackConfig::parse`] with overrides (see [`StackConfig::load_with`]).
    pub fn parse_with(
        path: &Path,
        text: &str,
        edit: impl FnOnce(&mut StackFile),
    ) -> Result<Self, ConfigError> {
        Self::parse_with_files(path, text, edit, &mut DiskFiles)
    }

    /// [`StackConfig::parse_with`] looking at the files the configuration names (the plant-sim
    /// map, the gateway's key file) through `files` instead of the disk: tests and the fuzz
    /// targets serve them from memory, so that nothing but `text` decides the outcome.
    pub fn parse_with_files(
        path: &Path,
        text: &str,
        edit: impl FnOnce(&mut StackFile),
        files: &mut dyn ConfigFiles,
    ) -> Result<Self, ConfigError> {
        let mut file: StackFile = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: path.to_path_buf(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        edit(&mut file);
        let base = base_dir(path);
        file.stack.root_path = resolve(&base, &file.stack.root_path);
        file.stack.log_dir = file.stack.log_dir.as_deref().map(|p| resolve(&base, p));
        file.plant_sim.map = file.plant_sim.map.as_deref().map(|p| resolve(&base, p));
        let p = &mut file.plant_sim;
        p.robot_link = p.robot_link.as_deref().map(|l| resolve(&base, l));
        p.resume_file = p.resume_file.as_deref().map(|l| resolve(&base, l));
        p.vision_link = p.vision_link.as_deref().map(|l| resolve(&base, l));
        let a = &mut file.acquisition;
        a.robot_port.path = resolve(&base, &a.robot_port.path);
        a.vision_port.path = resolve(&base, &a.vision_port.path);
        file.gateway.key_file = resolve(&base, &file.gateway.key_file);
        file.record.out = resolve(&base, &file.record.out);
        file.gateway.psk_file = file.gateway.psk_file.as_deref().map(|p| resolve(&base, p));
        file.gateway.session_floor_file = file
            .gateway
            .session_floor_file
            .as_deref()
            .map(|p| resolve(&base, p));

        let mut v = Violations::new();
        file.stack.validate("stack", &mut v);
        file.thesis.validate("thesis", &mut v);
        file.plant_sim.validate("plant-sim", &mut v);
        file.acquisition.validate("acquisition", &mut v);
        file.command_filter.validate("command-filter", &mut v);
        file.control.validate("control", &mut v);
        file.supervisor_feed.validate("supervisor-feed", &mut v);
        file.gateway.validate("gateway", &mut v);
        file.record.validate("record", &mut v);
        file.launch.validate("launch", &mut v);
        let (architecture, services) = cross_checks(&file, &mut v);
        // The gateway needs its key and someone to let in before it starts. (Whether the key
        // files are private and well-formed is the gateway's own loader's check, which `yonder
        // config check` runs too.)
        if services.contains(&ServiceKind::Gateway) {
            let g = &file.gateway;
            // `create`: what makes the file, e.g. "the robot's key pair with `yonder keygen`".
            let mut check = |path: &std::path::Path, what: &'static str, create: &str| match files
                .check_regular(path, what, MAX_CONFIG_BYTES)
            {
                Ok(()) => None,
                Err(ReadFileError::NotFound { .. }) => Some(format!(
                    "does not exist: create {create} --out {}`",
                    path.display()
                )),
                Err(e) => Some(e.reason()),
            };
            if let Some(rule) = check(
                &g.key_file,
                "key",
                "the robot's key pair with `yonder keygen",
            ) {
                let key = g.key_file.display();
                v.push("gateway.key-file", format!("{:?}", key.to_string()), rule);
            }
            if let Some(psk) = &g.psk_file
                && let Some(rule) = check(psk, "pre-shared key", "it with `yonder keygen --psk")
            {
                v.push(
                    "gateway.psk-file",
                    format!("{:?}", psk.display().to_string()),
                    rule,
                );
            }
            if g.operators.is_empty() {
                v.push(
                    "gateway.operators",
                    "[]",
                    "lists no operator, so nobody could drive: run `yonder keygen --out \
                     operator.key` on the operator's PC and add the line it prints",
                );
            }
        }
        let map = load_map(&file, &services, &mut v, files);
        let warnings = cross_warnings(&file, &services);
        match architecture {
            // cross_checks pushes a violation whenever it returns no architecture.
            Some(architecture) if v.is_empty() => Ok(Self {
                source: path.to_path_buf(),
                file,
                architecture,
                services,
                map,
                warnings,
            }),
            _ => Err(ConfigError::Invalid {
                file: path.to_path_buf(),
                violations: v,
            }),
        }
    }

    /// The config file as given to [`StackConfig::load`].
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Combinations that are allowed but probably not meant, each with its field path and
    /// what to do (see [`cross_warnings`]).
    pub fn warnings(&self) -> &[teleop::validate::Violation] {
        &self.warnings.list
    }

    /// The warnings that concern `service` (field paths in its section), rendered like
    /// violations: `file: warning: [section] key = value: what to do`.
    pub fn warnings_for(&self, service: ServiceKind) -> Vec<String> {
        let prefix = format!("{}.", service.name());
        self.warnings
            .list
            .iter()
            .filter(|w| w.field.starts_with(&prefix))
            .map(|w| render_one(&self.source, w, "warning: "))
            .collect()
    }

    /// Every warning, rendered as [`StackConfig::warnings_for`] does.
    pub fn rendered_warnings(&self) -> Vec<String> {
        self.warnings
            .list
            .iter()
            .map(|w| render_one(&self.source, w, "warning: "))
            .collect()
    }

    /// Every value, paths resolved (what `yonder config check` prints).
    pub fn file(&self) -> &StackFile {
        &self.file
    }

    /// The resolved configuration as TOML, for the start-up log.
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        toml::to_string_pretty(&self.file)
    }

    /// `stack.name`.
    pub fn name(&self) -> &str {
        &self.file.stack.name
    }

    /// The iceoryx2 root path (absolute): `BusConfig::root_path`.
    pub fn bus_root_path(&self) -> &Path {
        &self.file.stack.root_path
    }

    /// The bus prefix (valid): `BusConfig::prefix`.
    pub fn bus_prefix(&self) -> &str {
        &self.file.stack.prefix
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.architecture
    }

    /// Where histogram logs go at shutdown (absolute), if anywhere.
    pub fn log_dir(&self) -> Option<&Path> {
        self.file.stack.log_dir.as_deref()
    }

    /// The health report period, ns.
    pub fn health_period_ns(&self) -> i64 {
        int(self.file.stack.health_period_ms).saturating_mul(NS_PER_MS)
    }

    /// What `yonder launch` starts, in order; known and distinct.
    pub fn services(&self) -> &[ServiceKind] {
        &self.services
    }

    /// `[thesis]`.
    pub fn thesis(&self) -> &ThesisSection {
        &self.file.thesis
    }

    /// T, ns.
    pub fn command_period_ns(&self) -> i64 {
        teleop::time::s_to_ns(self.file.thesis.command_period_s)
    }

    /// T_p, ns.
    pub fn processing_time_ns(&self) -> i64 {
        teleop::time::s_to_ns(self.file.thesis.processing_time_s)
    }

    /// `[plant-sim]`.
    pub fn plant_sim(&self) -> &PlantSimSection {
        &self.file.plant_sim
    }

    /// The map `plant-sim.map` names, loaded and validated (present whenever plant-sim is in
    /// [`StackConfig::services`]).
    pub fn plant_sim_map(&self) -> Option<&Map> {
        self.map.as_ref()
    }

    /// The plant's wheel watchdog: `watchdog-periods` × the control period, ns.
    pub fn plant_watchdog_ns(&self) -> i64 {
        i64::from(self.file.plant_sim.watchdog_periods).saturating_mul(self.control_period_ns())
    }

    /// `[acquisition]`.
    pub fn acquisition(&self) -> &AcquisitionSection {
        &self.file.acquisition
    }

    /// `[command-filter]`.
    pub fn command_filter(&self) -> &CommandFilterSection {
        &self.file.command_filter
    }

    /// `[control]`.
    pub fn control(&self) -> &ControlSection {
        &self.file.control
    }

    /// The control period (= T_r), ns.
    pub fn control_period_ns(&self) -> i64 {
        int(self.file.control.period_ms).saturating_mul(NS_PER_MS)
    }

    /// `[gateway]`.
    pub fn gateway(&self) -> &GatewaySection {
        &self.file.gateway
    }

    /// `[supervisor-feed]`.
    pub fn supervisor_feed(&self) -> &SupervisorFeedSection {
        &self.file.supervisor_feed
    }

    /// `[record]`.
    pub fn record(&self) -> &RecordSection {
        &self.file.record
    }

    /// `[launch]`.
    pub fn launch(&self) -> &LaunchSection {
        &self.file.launch
    }

    /// The `[<service>.rt]` settings of `service`.
    pub fn rt(&self, service: ServiceKind) -> &RtSettings {
        service_rt(&self.file, service)
    }

    /// The period of `service`'s main loop, ns.
    pub fn loop_period_ns(&self, service: ServiceKind) -> i64 {
        service_loops(&self.file, service)
            .first()
            .map_or(0, |(_, ns)| *ns)
    }
}

fn service_rt(f: &StackFile, service: ServiceKind) -> &RtSettings {
    match service {
        ServiceKind::PlantSim => &f.plant_sim.rt,
        ServiceKind::Acquisition => &f.acquisition.rt,
        ServiceKind::CommandFilter => &f.command_filter.rt,
        ServiceKind::Control => &f.control.rt,
        ServiceKind::SupervisorFeed => &f.supervisor_feed.rt,
        ServiceKind::Gateway => &f.gateway.rt,
        ServiceKind::Record => &f.record.rt,
    }
}

/// Every periodic activity of `service` as (field path, period ns), main loop first.
fn service_loops(f: &StackFile, service: ServiceKind) -> Vec<(&'static str, i64)> {
    let hz_ns = |hz: f64| {
        if hz.is_finite() && hz > 0.0 {
            (1e9 / hz).round() as i64
        } else {
            0
        }
    };
    match service {
        ServiceKind::PlantSim => vec![
            (
                "plant-sim.step-ms",
                int(f.plant_sim.step_ms).saturating_mul(NS_PER_MS),
            ),
            ("plant-sim.vision-hz", hz_ns(f.plant_sim.vision_hz)),
            ("plant-sim.ranges-hz", hz_ns(f.plant_sim.ranges_hz)),
        ],
        ServiceKind::Acquisition => vec![(
            "acquisition.poll-us",
            int(f.acquisition.poll_us).saturating_mul(NS_PER_US),
        )],
        ServiceKind::CommandFilter => vec![(
            "command-filter.poll-us",
            int(f.command_filter.poll_us).saturating_mul(NS_PER_US),
        )],
        ServiceKind::Control => vec![(
            "control.period-ms",
            int(f.control.period_ms).saturating_mul(NS_PER_MS),
        )],
        ServiceKind::SupervisorFeed => vec![(
            "supervisor-feed.poll-us",
            int(f.supervisor_feed.poll_us).saturating_mul(NS_PER_US),
        )],
        ServiceKind::Gateway => vec![(
            "gateway.poll-us",
            int(f.gateway.poll_us).saturating_mul(NS_PER_US),
        )],
        ServiceKind::Record => vec![(
            "record.poll-us",
            int(f.record.poll_us).saturating_mul(NS_PER_US),
        )],
    }
}

/// Every rule that involves more than one field or section, in one place. Returns the parsed
/// architecture (`None` after pushing a violation) and the known, distinct services listed.
pub fn cross_checks(f: &StackFile, v: &mut Violations) -> (Option<Architecture>, Vec<ServiceKind>) {
    let architecture = match f.stack.architecture.parse::<Architecture>() {
        Ok(a) => Some(a),
        Err(_) => {
            v.push(
                "stack.architecture",
                format!("{:?}", f.stack.architecture),
                "must be one of direct, I, II, III, final",
            );
            None
        }
    };

    // The services list: known names, each once, at least one.
    let mut services = Vec::with_capacity(f.stack.services.len());
    if f.stack.services.is_empty() {
        v.push("stack.services", "[]", "must list at least one service");
    }
    for name in &f.stack.services {
        match name.parse::<ServiceKind>() {
            Ok(k) if services.contains(&k) => v.push(
                "stack.services",
                format!("{name:?}"),
                "listed twice: list each service once",
            ),
            Ok(k) => services.push(k),
            Err(_) => v.push(
                "stack.services",
                format!("{name:?}"),
                format!(
                    "unknown service: expected one of {}",
                    ServiceKind::known_list()
                ),
            ),
        }
    }

    // Periods: the control loop runs at T_r; T is a whole number of T_r; T_r <= T_p < T.
    let t = f.thesis.command_period_s;
    let tr = f.thesis.robot.period_s;
    let tp = f.thesis.processing_time_s;
    let tr_ms = tr * 1000.0;
    if tr.is_finite() && (f.control.period_ms as f64 - tr_ms).abs() > 1e-6 {
        v.push(
            "control.period-ms",
            f.control.period_ms,
            format!("must equal thesis.robot.period-s × 1000 = {tr_ms} (the loop runs at T_r)"),
        );
    }
    if t.is_finite() && tr.is_finite() && tr > 0.0 {
        let ratio = t / tr;
        if ratio.round() < 1.0 || (ratio - ratio.round()).abs() > 1e-6 {
            v.push(
                "thesis.command-period-s",
                number(t),
                format!(
                    "must be a whole multiple of thesis.robot.period-s = {}",
                    number(tr)
                ),
            );
        }
        // Only III and final release the backlog every T_p; the others never use it.
        if architecture.is_some_and(Architecture::uses_processing_time)
            && tp.is_finite()
            && (tp < tr - 1e-12 || tp >= t)
        {
            v.push(
                "thesis.processing-time-s",
                number(tp),
                format!(
                    "must satisfy T_r <= T_p < T: at least thesis.robot.period-s = {} and \
                     less than thesis.command-period-s = {} (architecture {})",
                    number(tr),
                    number(t),
                    f.stack.architecture
                ),
            );
        }
    }

    // The plant's wheel watchdog must outlast one control period, or every jitter stops it.
    let n = f.plant_sim.watchdog_periods;
    if n < 2 {
        v.push(
            "plant-sim.watchdog-periods",
            n,
            format!(
                "the wheel watchdog ({n} × control.period-ms {} = {} ms) must be longer than \
                 one control period: at least 2",
                f.control.period_ms,
                u64::from(n) * f.control.period_ms
            ),
        );
    }

    // Real-time services pinned to a common CPU at the same priority starve each other.
    for (i, &a) in services.iter().enumerate() {
        for &b in &services[i + 1..] {
            let (ra, rb) = (service_rt(f, a), service_rt(f, b));
            let realtime = |p| matches!(p, SchedPolicy::Fifo | SchedPolicy::Rr);
            if !(realtime(ra.policy) && realtime(rb.policy) && ra.priority == rb.priority) {
                continue;
            }
            let shared: Vec<usize> = ra
                .cpu_affinity
                .iter()
                .copied()
                .filter(|c| rb.cpu_affinity.contains(c))
                .collect();
            if !shared.is_empty() {
                v.push(
                    format!("{b}.rt.priority"),
                    rb.priority,
                    format!(
                        "same real-time priority as {a}.rt on CPU {shared:?}: one runs only \
                         when the other blocks; give each a distinct priority or CPU"
                    ),
                );
            }
        }
    }

    // Health must summarise at least one period of every loop it reports on.
    let health_ns = int(f.stack.health_period_ms).saturating_mul(NS_PER_MS);
    for &s in &services {
        for (field, period_ns) in service_loops(f, s) {
            if period_ns >= health_ns {
                v.push(
                    "stack.health-period-ms",
                    f.stack.health_period_ms,
                    format!(
                        "must be longer than every loop period, but {field} gives {} ms",
                        period_ns as f64 / 1e6
                    ),
                );
            }
        }
    }

    if services.contains(&ServiceKind::PlantSim) {
        let p = &f.plant_sim;
        if p.map.is_none() {
            v.push(
                "plant-sim.map",
                "(none)",
                "must name the map file when plant-sim is in stack.services",
            );
        }
        // The plant publishes from its integration loop: at most once per step.
        let max_hz = 1000.0 / p.step_ms.max(1) as f64;
        for (key, hz) in [("vision-hz", p.vision_hz), ("ranges-hz", p.ranges_hz)] {
            if hz > max_hz {
                v.push(
                    format!("plant-sim.{key}"),
                    hz,
                    format!("must be at most 1000 / plant-sim.step-ms = {max_hz} Hz"),
                );
            }
        }
        // A normal gap between two camera frames must not hold the robot.
        if p.vision_hz.is_finite() && p.vision_hz > 0.0 {
            let frame_ms = 1000.0 / p.vision_hz;
            if (f.control.pose_timeout_ms as f64) <= frame_ms {
                v.push(
                    "control.pose-timeout-ms",
                    f.control.pose_timeout_ms,
                    format!(
                        "must be longer than one camera frame (1000 / plant-sim.vision-hz = \
                         {frame_ms:.1} ms)"
                    ),
                );
            }
        }
    }

    serial_checks(f, &services, v);

    let l = &f.launch;
    if l.restart_max_ms < l.restart_initial_ms {
        v.push(
            "launch.restart-max-ms",
            l.restart_max_ms,
            format!(
                "must be at least launch.restart-initial-ms = {}",
                l.restart_initial_ms
            ),
        );
    }
    (architecture, services)
}

/// The serial devices: `acquisition` and a plant-sim on the bus would both publish
/// `vision/pose` and `robot/ranges` (every topic has one publisher); a serial plant-sim's links
/// must be the ports `acquisition` opens; the links must carry their traffic; the keep-alive
/// must fit the command timeout and the command timeout the control period.
fn serial_checks(f: &StackFile, services: &[ServiceKind], v: &mut Violations) {
    let plant = services.contains(&ServiceKind::PlantSim);
    let acquisition = services.contains(&ServiceKind::Acquisition);
    let (p, a) = (&f.plant_sim, &f.acquisition);
    if plant && acquisition {
        if !p.serial {
            v.push(
                "plant-sim.serial",
                "false",
                "acquisition and a plant-sim on the bus would both publish vision/pose and \
                 robot/ranges: set plant-sim.serial = true (the plant emulates the serial \
                 devices acquisition reads) or remove one of them from stack.services",
            );
        } else {
            for (key, port_key, link, port) in link_pairs(f) {
                if let Some(link) = link
                    && *link != port.path
                {
                    v.push(
                        format!("plant-sim.{key}"),
                        quoted(link),
                        format!(
                            "must equal acquisition.{port_key}.path = {}: acquisition opens the \
                             simulated device there",
                            quoted(&port.path)
                        ),
                    );
                }
            }
        }
    }
    if !acquisition {
        return;
    }
    if a.keepalive_ms >= a.command_timeout_ms {
        v.push(
            "acquisition.keepalive-ms",
            a.keepalive_ms,
            format!(
                "must be shorter than acquisition.command-timeout-ms = {}: only a command that \
                 is still valid is kept alive",
                a.command_timeout_ms
            ),
        );
    }
    if a.command_timeout_ms <= f.control.period_ms {
        v.push(
            "acquisition.command-timeout-ms",
            a.command_timeout_ms,
            format!(
                "must be longer than one control period (control.period-ms = {}), or every \
                 wheel command goes stale before the next one",
                f.control.period_ms
            ),
        );
    }
    // 8N1: ten bits per byte. The RF link carries a setpoint down and a telemetry frame up
    // every control period (one channel in the worst case), the vision link a pose per frame.
    let capacity = |baud: u32, period_s: f64| f64::from(baud) / 10.0 * period_s;
    let period_s = f.control.period_ms as f64 / 1000.0;
    let cycle = (crate::serial::SETPOINT_FRAME_LEN + crate::serial::TELEMETRY_FRAME_LEN) as f64;
    if capacity(a.robot_port.baud, period_s) < cycle {
        v.push(
            "acquisition.robot-port.baud",
            a.robot_port.baud,
            format!(
                "cannot carry a setpoint and a telemetry frame ({cycle} bytes, 8N1) per control \
                 period of {} ms",
                f.control.period_ms
            ),
        );
    }
    let frame_hz = if plant { p.vision_hz } else { 30.0 };
    let pose = crate::serial::POSE_FRAME_LEN as f64;
    if frame_hz > 0.0 && capacity(a.vision_port.baud, 1.0 / frame_hz) < pose {
        v.push(
            "acquisition.vision-port.baud",
            a.vision_port.baud,
            format!(
                "cannot carry one pose frame ({pose} bytes, 8N1) per camera frame at {frame_hz} Hz"
            ),
        );
    }
}

/// (plant-sim key, acquisition key, link, port) for the robot and the vision link.
fn link_pairs(f: &StackFile) -> [(&'static str, &'static str, &Option<PathBuf>, &PortParams); 2] {
    let (p, a) = (&f.plant_sim, &f.acquisition);
    [
        ("robot-link", "robot-port", &p.robot_link, &a.robot_port),
        ("vision-link", "vision-port", &p.vision_link, &a.vision_port),
    ]
}

fn quoted(p: &Path) -> String {
    format!("{:?}", p.display().to_string())
}

/// Allowed, but probably not meant: a serial plant-sim whose devices nobody in the stack
/// reads, or whose links are not where the stack's acquisition would look.
pub fn cross_warnings(f: &StackFile, services: &[ServiceKind]) -> Violations {
    let mut w = Violations::new();
    if !f.plant_sim.serial || services.contains(&ServiceKind::Acquisition) {
        return w;
    }
    w.push(
        "plant-sim.serial",
        "true",
        "acquisition is not in stack.services: nothing reads the simulated devices unless \
         `yonder run acquisition` runs with this config",
    );
    for (key, port_key, link, port) in link_pairs(f) {
        if let Some(link) = link
            && *link != port.path
        {
            w.push(
                format!("plant-sim.{key}"),
                quoted(link),
                format!(
                    "differs from acquisition.{port_key}.path = {}: an acquisition run with this \
                     config will not find the simulated device",
                    quoted(&port.path)
                ),
            );
        }
    }
    w
}

/// Loads `plant-sim.map` if set, and checks the start pose is free in it.
fn load_map(
    f: &StackFile,
    services: &[ServiceKind],
    v: &mut Violations,
    files: &mut dyn ConfigFiles,
) -> Option<Map> {
    let path = f.plant_sim.map.as_ref()?;
    let shown = format!("{:?}", path.display().to_string());
    let text = match files.read_text(path, "map", MAX_DATA_BYTES) {
        Ok(t) => t,
        Err(e) => {
            // Only an error where the map will be used; elsewhere a stale path is harmless.
            if services.contains(&ServiceKind::PlantSim) {
                let rule = match e {
                    ReadFileError::NotFound { .. } => {
                        "no such file: give the map's path relative to this file".to_owned()
                    }
                    e => e.reason(),
                };
                v.push("plant-sim.map", shown, rule);
            }
            return None;
        }
    };
    let map = match Map::from_toml_str(&text) {
        Ok(m) => m,
        Err(e) => {
            v.push(
                "plant-sim.map",
                shown,
                format!(
                    "not a valid map (docs/map-format.md):\n    {}",
                    e.to_string().trim_end().replace('\n', "\n    ")
                ),
            );
            return None;
        }
    };
    let start = f.plant_sim.start;
    if start.x_cm.is_finite()
        && start.y_cm.is_finite()
        && map.collides(start.pose(), f.thesis.robot.body_cm)
    {
        v.push(
            "plant-sim.start",
            format!(
                "{{ x-cm = {}, y-cm = {}, theta-deg = {} }}",
                start.x_cm, start.y_cm, start.theta_deg
            ),
            format!(
                "must be a free posture in the map (robot body {} cm)",
                f.thesis.robot.body_cm
            ),
        );
    }
    Some(map)
}

/// The absolute directory of the config file.
fn base_dir(path: &Path) -> PathBuf {
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    abs.parent().map(Path::to_path_buf).unwrap_or_default()
}

/// `p` against `base` unless absolute, with `.` and `..` removed lexically.
fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.as_os_str().is_empty() {
        return PathBuf::new();
    }
    let joined = if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    };
    let mut out = PathBuf::new();
    for c in joined.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    out.push(c);
                }
            }
            other => out.push(other),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo_file(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
    }

    const MINIMAL: &str = "[stack]\nname = \"t\"\nroot-path = \"/tmp/yonder-cfg-test\"\n\
                           prefix = \"cfgtest\"\nservices = [\"command-filter\", \"control\"]\n";

    fn parse(text: &str) -> Result<StackConfig, ConfigError> {
        StackConfig::parse(Path::new("/etc/yonder/test.toml"), text)
    }

    /// Parses MINIMAL plus `extra` and returns the error text (panics if it is valid).
    fn error_of(extra: &str) -> String {
        match parse(&format!("{MINIMAL}{extra}")) {
            Ok(_) => panic!("accepted:\n{extra}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn shipped_sim_config_loads_and_validates() {
        let c = StackConfig::load(repo_file("config/sim.toml")).unwrap();
        assert_eq!(c.name(), "sim");
        assert_eq!(c.bus_root_path(), Path::new("/tmp/yonder/sim"));
        assert_eq!(c.bus_prefix(), "yonder-sim");
        assert_eq!(c.architecture(), Architecture::Final);
        assert_eq!(c.services(), &DEFAULT_SERVICES);
        assert!(c.warnings().is_empty(), "{:?}", c.warnings());
        assert_eq!(c.health_period_ns(), 1_000_000_000);
        assert_eq!(c.control_period_ns(), 50_000_000);
        assert_eq!(c.command_period_ns(), 400_000_000);
        assert_eq!(c.plant_watchdog_ns(), 150_000_000);
        // The map path is resolved against config/ and the map is loaded.
        let map = c.plant_sim().map.as_ref().unwrap();
        assert!(
            map.is_absolute() && map.ends_with("maps/thesis-sim.toml"),
            "{map:?}"
        );
        assert!(!map.to_string_lossy().contains(".."), "{map:?}");
        assert!(c.plant_sim_map().is_some());
        for s in ServiceKind::ALL {
            assert_eq!(c.rt(s).policy, SchedPolicy::Other, "{s}");
        }
    }

    #[test]
    fn shipped_robot_config_loads_with_real_time_control() {
        let c = StackConfig::load(repo_file("config/robot.toml")).unwrap();
        assert!(!c.services().contains(&ServiceKind::PlantSim));
        assert!(c.services().contains(&ServiceKind::Control));
        assert!(c.services().contains(&ServiceKind::Acquisition));
        let rt = c.rt(ServiceKind::Control);
        assert_eq!(rt.policy, SchedPolicy::Fifo);
        assert_eq!(rt.priority, 80);
        assert_eq!(rt.cpu_affinity, vec![1]);
        assert!(rt.lock_memory && rt.require);
        assert_eq!(rt.cpu_dma_latency_us, Some(0));
        assert!(c.plant_sim_map().is_none());
    }

    #[test]
    fn defaults_round_trip_through_toml() {
        let f = StackFile::new(StackSection::new("t", "/tmp/x", "px"));
        let text = toml::to_string_pretty(&f).unwrap();
        let back: StackFile = toml::from_str(&text).unwrap();
        assert_eq!(back, f);
        // And a file with only the required keys gets exactly those defaults.
        let minimal: StackFile =
            toml::from_str("[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"px\"\n")
                .unwrap();
        assert_eq!(minimal, f);
        assert_eq!(f.thesis.robot, RobotParams::table_4_4());
        assert_eq!(f.thesis.command_period_s, 0.4);
        assert_eq!(f.control.period_ms, 50);
    }

    #[test]
    fn resolved_config_round_trips_through_to_toml() {
        let c = StackConfig::load(repo_file("config/sim.toml")).unwrap();
        let text = c.to_toml().unwrap();
        let again = StackConfig::parse(Path::new("/elsewhere/x.toml"), &text).unwrap();
        // Paths were absolute after resolution, so they survive a move of the file.
        assert_eq!(again.file(), c.file());
    }

    #[test]
    fn unknown_key_is_named_with_line_and_column() {
        let e = error_of("[control]\nperiod-ms = 50\nperoid-ms = 50\n");
        assert!(e.starts_with("/etc/yonder/test.toml: "), "{e}");
        assert!(e.contains("line 8, column 1"), "{e}");
        assert!(e.contains("unknown field `peroid-ms`"), "{e}");
    }

    #[test]
    fn unknown_section_is_refused() {
        let e = error_of("[gatway]\nport = 1\n");
        assert!(e.contains("unknown field `gatway`"), "{e}");
    }

    #[test]
    fn missing_required_field_is_named() {
        let e = match parse("[stack]\nname = \"t\"\nprefix = \"p\"\n") {
            Err(e @ ConfigError::Parse { .. }) => e.to_string(),
            other => panic!("{other:?}"),
        };
        assert!(e.contains("missing field `root-path`"), "{e}");
        let e = parse("[control]\nperiod-ms = 50\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing field `stack`"), "{e}");
    }

    #[test]
    fn wrong_type_keeps_line_and_column() {
        let e = error_of("[control]\nperiod-ms = \"fifty\"\n");
        assert!(e.contains("line 7"), "{e}");
        assert!(e.contains("period-ms") || e.contains("integer"), "{e}");
    }

    #[test]
    fn out_of_range_reports_section_key_value_and_range() {
        let e = error_of("[control]\nperiod-ms = 0\n");
        assert!(
            e.lines().any(|l| l
                == "/etc/yonder/test.toml: [control] period-ms = 0: must be between 1 and 1000"),
            "{e}"
        );
    }

    const KEY_A: &str = "8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a";
    const KEY_B: &str = "de9edb7d7b7dc1b4d35b61c2ece435373f8343c85b78674dadfc7e146f882b4f";

    #[test]
    fn gateway_operators_are_checked_line_by_line() {
        let e = error_of(&format!(
            "[gateway]\noperators = [\n  {{ name = \"alice\", public-key = \"{KEY_A}\" }},\n  \
             {{ name = \"alice\", public-key = \"{KEY_B}\" }},\n  \
             {{ name = \"bob smith\", public-key = \"{KEY_A}\" }},\n  \
             {{ name = \"carol\", public-key = \"abc\" }},\n]\n"
        ));
        for expect in [
            "[gateway.operators[1]] name = \"alice\": is used twice",
            "[gateway.operators[2]] name = \"bob smith\": must be 1 to 32 letters",
            "[gateway.operators[2]] public-key",
            "is listed twice",
            "[gateway.operators[3]] public-key = \"abc\": holds 3 characters",
        ] {
            assert!(e.contains(expect), "{expect}\n{e}");
        }
        let ok = parse(&format!(
            "{MINIMAL}[gateway]\noperators = [{{ name = \"alice\", public-key = \"{KEY_A}\" }}]\n"
        ))
        .unwrap();
        let list = ok.gateway().allowed_operators();
        assert_eq!(list.len(), 1);
        assert_eq!(list[0].public_key.to_hex(), KEY_A);
    }

    #[test]
    fn a_gateway_in_the_stack_needs_its_key_and_an_operator() {
        // MINIMAL has no gateway: the section alone passes there.
        assert!(
            parse(&format!(
                "{MINIMAL}[gateway]\nkey-file = \"/nonexistent/robot.key\"\npsk-file = \"/nonexistent/link.psk\"\n"
            ))
            .is_ok()
        );
        let with = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/yonder-cfg-test\"\nprefix = \"cfgtest\"\n\
             services = [\"command-filter\", \"control\", \"gateway\"]\n\
             [gateway]\nkey-file = \"/nonexistent/robot.key\"\npsk-file = \"/nonexistent/link.psk\"\n"
        )
        .unwrap_err()
        .to_string();
        for expect in [
            "[gateway] key-file = \"/nonexistent/robot.key\": does not exist: create the robot's key pair with `yonder keygen --out /nonexistent/robot.key`",
            "[gateway] psk-file = \"/nonexistent/link.psk\": does not exist",
            "[gateway] operators = []: lists no operator",
        ] {
            assert!(with.contains(expect), "{expect}\n{with}");
        }
    }

    #[test]
    fn on_link_silence_is_finish_path_or_stop_after_ms() {
        let c = parse(MINIMAL).unwrap();
        assert_eq!(c.control().on_link_silence, OnLinkSilence::FinishPath);
        let c = parse(&format!(
            "{MINIMAL}[control]\non-link-silence = {{ stop-after-ms = 1500 }}\n"
        ))
        .unwrap();
        assert_eq!(
            c.control().on_link_silence,
            OnLinkSilence::StopAfterMs(1500)
        );
        assert_eq!(
            c.control().on_link_silence.policy(),
            teleop::control::LinkSilence::StopAfter {
                after_ns: 1_500_000_000
            }
        );
        let c = parse(&format!(
            "{MINIMAL}[control]\non-link-silence = \"finish-path\"\n"
        ))
        .unwrap();
        assert_eq!(c.control().on_link_silence, OnLinkSilence::FinishPath);
        let e = error_of("[control]\non-link-silence = { stop-after-ms = 50 }\n");
        assert!(
            e.contains(
                "[control.on-link-silence] stop-after-ms = 50: must be between 200 and 600000"
            ),
            "{e}"
        );
        let e = error_of("[control]\non-link-silence = \"stop\"\n");
        assert!(e.contains("on-link-silence"), "{e}");
        // The resolved config prints and parses back.
        let c = parse(&format!(
            "{MINIMAL}[control]\non-link-silence = {{ stop-after-ms = 1500 }}\n"
        ))
        .unwrap();
        let again = parse(&c.to_toml().unwrap()).unwrap();
        assert_eq!(
            again.control().on_link_silence,
            OnLinkSilence::StopAfterMs(1500)
        );
    }

    #[test]
    fn record_section_is_validated_field_by_field() {
        let e = error_of(
            "[record]\nout = \"\"\ntopics = [\"vision/pose\", \"vision/pose\", \"camera/raw\"]\n\
             chunk-ms = 5\npoll-us = 60000\nqueue = 1\nfoxglove = \"localhost\"\n\
             foxglove-clients = 0\n",
        );
        for want in [
            "[record] out = \"\": must name the recording",
            "[record] topics = \"vision/pose\": listed twice",
            "[record] topics = \"camera/raw\": unknown topic: expected one of vision/pose, ",
            "[record] chunk-ms = 5: must be between 10 and 60000",
            "[record] poll-us = 60000: must be between 100 and 50000",
            "[record] queue = 1: must be between 64 and 1048576",
            "[record] foxglove = \"localhost\": must be an address:port",
            "[record] foxglove-clients = 0: must be between 1 and 64",
        ] {
            assert!(e.contains(want), "missing {want:?} in:\n{e}");
        }
    }

    #[test]
    fn record_out_resolves_against_the_file_and_record_is_a_service() {
        let c = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/yonder-cfg-test\"\nprefix = \"p\"\n\
             services = [\"control\", \"record\"]\n[record]\nout = \"rec/run.mcap\"\n\
             topics = [\"health/record\", \"sim/truth\"]\nfoxglove = \"127.0.0.1:8765\"\n",
        )
        .unwrap();
        assert_eq!(c.record().out, Path::new("/etc/yonder/rec/run.mcap"));
        assert!(c.services().contains(&ServiceKind::Record));
        assert_eq!(c.loop_period_ns(ServiceKind::Record), 2_000_000);
        assert_eq!(
            c.record().foxglove_addr(),
            Some("127.0.0.1:8765".parse().unwrap())
        );
    }

    #[test]
    fn gateway_recv_buffer_out_of_range_is_named() {
        let e = error_of("[gateway]\nrecv-buffer-kb = 8\n");
        assert!(
            e.lines().any(|l| l
                == "/etc/yonder/test.toml: [gateway] recv-buffer-kb = 8: must be between 16 and 1048576"),
            "{e}"
        );
    }

    #[test]
    fn every_violation_is_reported_one_per_line() {
        let err = parse(&format!(
            "{MINIMAL}[control]\npose-timeout-ms = 0\n[control.rt]\npriority = 0\n\
             [thesis.robot]\nv-max-cm-s = -1.0\n[launch]\nstop-timeout-ms = 0\n"
        ))
        .unwrap_err();
        let fields: Vec<&str> = err.violations().iter().map(|v| v.field.as_str()).collect();
        for f in [
            "control.pose-timeout-ms",
            "control.rt.priority",
            "thesis.robot.v-max-cm-s",
            "launch.stop-timeout-ms",
        ] {
            assert!(fields.contains(&f), "{f} missing in {fields:?}");
        }
        let text = err.to_string();
        assert_eq!(text.lines().count(), err.violations().len());
        assert!(text.contains("[control.rt] priority = 0: must be between 1 and 99"));
        assert!(text.contains("[thesis.robot] v-max-cm-s = -1: must be between 0.1 and 500"));
    }

    #[test]
    fn bad_prefix_and_health_period_are_reported() {
        let e = parse(
            "[stack]\nname = \"\"\nroot-path = \"/tmp/x\"\nprefix = \"has/slash\"\n\
             health-period-ms = 1\nservices = [\"control\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("[stack] name = \"\": must not be empty"), "{e}");
        assert!(
            e.contains("[stack] prefix = \"has/slash\": must be 1 to 32"),
            "{e}"
        );
        assert!(
            e.contains("[stack] health-period-ms = 1: must be between 10 and 60000"),
            "{e}"
        );
    }

    /// Found by the stack_config fuzz target: a root path iceoryx2 refuses passed the check,
    /// and every service then failed at start-up.
    #[test]
    fn root_path_outside_iceoryx2_rules_is_reported() {
        for bad in [
            "/tmp/yonder/s\u{e9}",
            "/tmp/a|b",
            "/tmp/tab\there",
            "/tmp/q?",
        ] {
            let text = MINIMAL.replace("/tmp/yonder-cfg-test", bad);
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.contains("[stack] root-path = "), "{e}");
            assert!(e.contains("iceoryx2's path rules"), "{e}");
        }
        let long = format!("/tmp/{}", "a".repeat(MAX_ROOT_PATH_LEN));
        let text = MINIMAL.replace("/tmp/yonder-cfg-test", &long);
        assert!(parse(&text).unwrap_err().to_string().contains("root-path"));
        let fits = MINIMAL.replace("/tmp/yonder-cfg-test", &long[..MAX_ROOT_PATH_LEN]);
        parse(&fits).unwrap();
    }

    /// Issue 14, finding 1: `yonder launch` cleans up under the root path, so `/`, a top-level
    /// directory, the temporary directory itself or a home directory are refused with a
    /// suggestion; a directory of the stack's own below them is fine.
    #[test]
    fn root_path_that_is_a_shared_directory_is_refused() {
        let tmp = std::env::temp_dir().display().to_string();
        for (bad, what) in [
            ("/", "the file-system root"),
            ("/tmp/..", "the file-system root"),
            ("/var", "a top-level system directory"),
            ("/home/", "a top-level system directory"),
            (tmp.as_str(), "the system's temporary directory"),
            ("/var/tmp", "a directory that other programs share"),
            ("/dev/shm", "a directory that other programs share"),
            ("/home/someone", "a home directory"),
        ] {
            let text = MINIMAL.replace("/tmp/yonder-cfg-test", bad);
            let e = parse(&text).unwrap_err().to_string();
            assert!(
                e.contains(&format!(
                    "[stack] root-path = {:?}: is {what}: the stack needs a directory of its own \
                     (yonder launch removes what the stack creates there), e.g. \"/tmp/yonder/t\"",
                    resolve(Path::new("/"), Path::new(bad))
                        .display()
                        .to_string()
                )),
                "{bad}: {e}"
            );
        }
        for good in [
            "/tmp/yonder",
            "/var/tmp/yonder-bus",
            "/home/someone/yonder",
            "/srv/robot/ipc",
        ] {
            parse(&MINIMAL.replace("/tmp/yonder-cfg-test", good)).unwrap();
        }
    }

    #[test]
    fn relative_paths_resolve_against_the_file_directory() {
        let c = StackConfig::parse(
            Path::new("/etc/yonder/sub/stack.toml"),
            "[stack]\nname = \"t\"\nroot-path = \"../run/ipc\"\nprefix = \"p\"\n\
             log-dir = \"./logs\"\nservices = [\"control\"]\n",
        )
        .unwrap();
        assert_eq!(c.bus_root_path(), Path::new("/etc/yonder/run/ipc"));
        assert_eq!(c.log_dir(), Some(Path::new("/etc/yonder/sub/logs")));
    }

    #[test]
    fn cross_control_period_must_equal_robot_period() {
        let e = error_of("[control]\nperiod-ms = 40\n");
        assert!(
            e.contains("[control] period-ms = 40: must equal thesis.robot.period-s × 1000 = 50"),
            "{e}"
        );
    }

    #[test]
    fn cross_command_period_must_be_whole_multiple_of_robot_period() {
        let e = error_of("[thesis]\ncommand-period-s = 0.425\n");
        assert!(
            e.contains(
                "[thesis] command-period-s = 0.425: must be a whole multiple of \
                 thesis.robot.period-s = 0.05"
            ),
            "{e}"
        );
    }

    #[test]
    fn cross_processing_time_must_be_between_robot_and_command_period() {
        for tp in ["0.01", "0.4", "0.5"] {
            let e = error_of(&format!("[thesis]\nprocessing-time-s = {tp}\n"));
            assert!(
                e.contains(&format!(
                    "[thesis] processing-time-s = {tp}: must satisfy T_r <= T_p < T"
                )),
                "{tp}: {e}"
            );
        }
        // The bounds themselves: T_p = T_r is allowed.
        parse(&format!("{MINIMAL}[thesis]\nprocessing-time-s = 0.05\n")).unwrap();
        // Architectures that never use T_p do not care (issue 14, finding 13): T = T_r works.
        for arch in ["direct", "I", "II"] {
            let text = MINIMAL.replace(
                "[stack]\n",
                &format!("[stack]\narchitecture = \"{arch}\"\n"),
            );
            parse(&format!("{text}[thesis]\ncommand-period-s = 0.05\n")).unwrap();
        }
        let e = error_of("[thesis]\ncommand-period-s = 0.05\n");
        assert!(
            e.contains("[thesis] processing-time-s = 0.05: must satisfy T_r <= T_p < T"),
            "{e}"
        );
    }

    /// Issue 14, finding 9: values are reported as written, however large.
    #[test]
    fn huge_values_are_reported_as_written() {
        // MINIMAL ends inside [stack].
        let e = error_of("health-period-ms = 18446744073709551615\n");
        assert!(
            e.contains(
                "[stack] health-period-ms = 18446744073709551615: must be between 10 and 60000"
            ),
            "{e}"
        );
        let e = error_of("[thesis]\ncommand-period-s = 1e300\n");
        assert!(
            e.contains("[thesis] command-period-s = 1e300: must be between"),
            "{e}"
        );
        assert!(e.len() < 2000, "{e}");
    }

    #[test]
    fn cross_watchdog_must_outlast_one_control_period() {
        let e = error_of("[plant-sim]\nwatchdog-periods = 1\n");
        assert!(
            e.contains(
                "[plant-sim] watchdog-periods = 1: the wheel watchdog (1 × control.period-ms \
                 50 = 50 ms) must be longer than one control period: at least 2"
            ),
            "{e}"
        );
        parse(&format!("{MINIMAL}[plant-sim]\nwatchdog-periods = 2\n")).unwrap();
    }

    #[test]
    fn cross_fifo_services_on_same_cpu_and_priority_are_flagged() {
        let rt = "policy = \"fifo\"\npriority = 80\ncpu-affinity = [1]\n";
        let e = error_of(&format!("[control.rt]\n{rt}[command-filter.rt]\n{rt}"));
        assert!(
            e.contains(
                "[control.rt] priority = 80: same real-time priority as command-filter.rt on \
                 CPU [1]"
            ),
            "{e}"
        );
        // A different priority or a different CPU is fine.
        parse(&format!(
            "{MINIMAL}[control.rt]\n{rt}[command-filter.rt]\npolicy = \"fifo\"\npriority = 70\n\
             cpu-affinity = [1]\n"
        ))
        .unwrap();
        parse(&format!(
            "{MINIMAL}[control.rt]\n{rt}[command-filter.rt]\npolicy = \"fifo\"\npriority = 80\n\
             cpu-affinity = [0]\n"
        ))
        .unwrap();
    }

    #[test]
    fn cross_fifo_clash_of_a_service_not_launched_is_ignored() {
        let rt = "policy = \"fifo\"\npriority = 80\ncpu-affinity = [1]\n";
        // supervisor-feed is not in MINIMAL's services list.
        parse(&format!(
            "{MINIMAL}[control.rt]\n{rt}[supervisor-feed.rt]\n{rt}"
        ))
        .unwrap();
    }

    #[test]
    fn cross_health_period_must_exceed_every_loop_period() {
        let e = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             health-period-ms = 40\nservices = [\"control\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(
                "[stack] health-period-ms = 40: must be longer than every loop period, but \
                 control.period-ms gives 50 ms"
            ),
            "{e}"
        );
    }

    #[test]
    fn cross_services_must_be_known_and_distinct() {
        let e = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             services = [\"control\", \"gatewy\", \"control\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(
                "[stack] services = \"gatewy\": unknown service: expected one of plant-sim, \
                 acquisition, command-filter, control, supervisor-feed, gateway"
            ),
            "{e}"
        );
        assert!(
            e.contains("[stack] services = \"control\": listed twice"),
            "{e}"
        );
        let e =
            parse("[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\nservices = []\n")
                .unwrap_err()
                .to_string();
        assert!(e.contains("must list at least one service"), "{e}");
    }

    #[test]
    fn cross_architecture_must_parse() {
        let e = parse(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             architecture = \"IV-b\"\nservices = [\"control\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("[stack] architecture = \"IV-b\": must be one of direct, I, II, III, final"),
            "{e}"
        );
        for (name, a) in [("direct", Architecture::Direct), ("II", Architecture::II)] {
            let c = parse(&format!(
                "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
                 architecture = \"{name}\"\nservices = [\"control\"]\n"
            ))
            .unwrap();
            assert_eq!(c.architecture(), a);
        }
    }

    #[test]
    fn cross_plant_sim_needs_a_readable_map_and_a_free_start() {
        let head = "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
                    services = [\"plant-sim\", \"control\"]\n";
        let e = parse(head).unwrap_err().to_string();
        assert!(
            e.contains("[plant-sim] map = (none): must name the map file"),
            "{e}"
        );
        let e = parse(&format!("{head}[plant-sim]\nmap = \"nowhere.toml\"\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(
                "[plant-sim] map = \"/etc/yonder/nowhere.toml\": no such file: give the map's \
                 path relative to this file"
            ),
            "{e}"
        );
        let map = repo_file("maps/thesis-sim.toml");
        let map = map.display();
        // Inside the cabinet at (60..105, 110..153).
        let e = parse(&format!(
            "{head}[plant-sim]\nmap = \"{map}\"\nstart = {{ x-cm = 80.0, y-cm = 130.0 }}\n"
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(
                "[plant-sim] start = { x-cm = 80, y-cm = 130, theta-deg = 0 }: must be a free \
                 posture in the map"
            ),
            "{e}"
        );
        let ok = parse(&format!("{head}[plant-sim]\nmap = \"{map}\"\n")).unwrap();
        assert!(ok.plant_sim_map().is_some());
    }

    #[test]
    fn cross_plant_rates_and_pose_timeout_fit_the_step_and_frame() {
        let map = repo_file("maps/thesis-sim.toml");
        let head = format!(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             services = [\"plant-sim\", \"control\"]\n[plant-sim]\nmap = \"{}\"\n",
            map.display()
        );
        let e = parse(&format!(
            "{head}step-ms = 50\n[control]\npose-timeout-ms = 30\n"
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(
                "[plant-sim] vision-hz = 30: must be at most 1000 / plant-sim.step-ms = 20 Hz"
            ),
            "{e}"
        );
        assert!(
            e.contains("[control] pose-timeout-ms = 30: must be longer than one camera frame"),
            "{e}"
        );
    }

    #[test]
    fn cross_restart_cap_must_not_be_below_initial_delay() {
        let e = error_of("[launch]\nrestart-initial-ms = 500\nrestart-max-ms = 100\n");
        assert!(
            e.contains(
                "[launch] restart-max-ms = 100: must be at least launch.restart-initial-ms = 500"
            ),
            "{e}"
        );
    }

    #[test]
    fn unreadable_file_names_the_file() {
        let e = StackConfig::load("/nonexistent/stack.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "/nonexistent/stack.toml: no such file: give the path of the stack configuration file"
        );
    }

    /// Issue 14, finding 2: a map that is a device, a FIFO or a directory is refused at once,
    /// with what it is; `config check` used to read `/dev/zero` until the kernel killed it.
    #[test]
    fn map_that_is_not_a_regular_file_is_refused_at_once() {
        let dir = std::env::temp_dir().join(format!("rt-config-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("map.fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        let _ = std::fs::remove_file(&fifo);
        // SAFETY: a valid NUL-terminated path; mkfifo has no other preconditions.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let head = "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
                    services = [\"plant-sim\", \"control\"]\n";
        for (map, what) in [
            ("/dev/zero".to_owned(), "is a character device"),
            (fifo.display().to_string(), "is a named pipe (FIFO)"),
            (dir.display().to_string(), "is a directory"),
        ] {
            let e = parse(&format!("{head}[plant-sim]\nmap = \"{map}\"\n"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!(
                    "[plant-sim] map = \"{map}\": {what}, not a regular file: give the path of \
                     the map file itself"
                )),
                "{e}"
            );
        }
        let e = StackConfig::load(&fifo).unwrap_err().to_string();
        assert!(
            e.ends_with("not a regular file: give the path of the stack configuration file itself"),
            "{e}"
        );
        let e = StackConfig::load("/dev/zero").unwrap_err().to_string();
        assert!(e.starts_with("/dev/zero: is a character device"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A gateway key path that is a directory gets the generic message, not the advice to
    /// create a missing key (which `yonder keygen` would refuse).
    #[test]
    fn gateway_key_path_that_is_a_directory_is_not_reported_missing() {
        let dir = std::env::temp_dir().join(format!("rt-config-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = format!(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             services = [\"gateway\"]\n[gateway]\nkey-file = \"{}\"\n",
            dir.display()
        );
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains(&format!(
                "[gateway] key-file = \"{}\": is a directory, not a regular file: give the \
                 path of the key file itself",
                dir.display()
            )),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn service_names_parse_and_print() {
        for k in ServiceKind::ALL {
            assert_eq!(k.name().parse::<ServiceKind>().unwrap(), k);
            assert_eq!(k.to_string(), k.name());
        }
        let e = "gatway".parse::<ServiceKind>().unwrap_err();
        assert!(
            e.to_string()
                .starts_with("unknown service `gatway`: expected one of")
        );
    }

    #[test]
    fn loop_period_of_each_service() {
        let c = parse(MINIMAL).unwrap();
        assert_eq!(c.loop_period_ns(ServiceKind::Control), 50_000_000);
        assert_eq!(c.loop_period_ns(ServiceKind::CommandFilter), 500_000);
        assert_eq!(c.loop_period_ns(ServiceKind::SupervisorFeed), 1_000_000);
        assert_eq!(c.loop_period_ns(ServiceKind::PlantSim), 5_000_000);
        assert_eq!(c.loop_period_ns(ServiceKind::Acquisition), 1_000_000);
    }

    /// The services list, a map and `extra`, on the thesis-sim map.
    fn serial_stack(services: &str, extra: &str) -> String {
        format!(
            "[stack]\nname = \"t\"\nroot-path = \"/tmp/x\"\nprefix = \"p\"\n\
             services = [{services}]\n[plant-sim]\nmap = \"{}\"\n{extra}",
            repo_file("maps/thesis-sim.toml").display()
        )
    }

    const LINKS: &str = "robot-link = \"dev/robot\"\nvision-link = \"dev/vision\"\n";
    const PORTS: &str = "[acquisition.robot-port]\npath = \"dev/robot\"\n\
                         [acquisition.vision-port]\npath = \"dev/vision\"\n";

    #[test]
    fn acquisition_defaults_are_the_thesis_links() {
        let c = parse(MINIMAL).unwrap();
        let a = c.acquisition();
        assert_eq!(a.robot_port.path, Path::new("/dev/ttyUSB0"));
        assert_eq!(a.robot_port.baud, 19_200);
        assert_eq!(a.vision_port.path, Path::new("/dev/ttyS1"));
        assert_eq!(a.vision_port.baud, 57_600);
        assert_eq!((a.keepalive_ms, a.command_timeout_ms), (100, 150));
        assert_eq!(a.scale, Lm629Scale::default());
        assert!(!c.plant_sim().serial);
        // A vision-port table naming only its path keeps the vision link's rate; relative
        // device paths resolve against the file's directory, absolute ones stay.
        let c = parse(&format!(
            "{MINIMAL}[acquisition.vision-port]\npath = \"dev/vision\"\n\
             [acquisition.robot-port]\npath = \"/dev/serial/by-id/usb-FTDI-if00\"\n"
        ))
        .unwrap();
        let a = c.acquisition();
        assert_eq!(a.vision_port.path, Path::new("/etc/yonder/dev/vision"));
        assert_eq!(a.vision_port.baud, 57_600);
        assert_eq!(
            a.robot_port.path,
            Path::new("/dev/serial/by-id/usb-FTDI-if00")
        );
        let e = error_of("[acquisition.vision-port]\nbuad = 9600\n");
        assert!(e.contains("unknown field `buad`"), "{e}");
        let e = error_of("[acquisition.robot-port]\nbaud = 0\n");
        assert!(
            e.contains("[acquisition.robot-port] baud = 0: must be between 300 and 4000000"),
            "{e}"
        );
    }

    #[test]
    fn cross_acquisition_and_a_bus_plant_sim_are_an_error() {
        let e = parse(&serial_stack(
            "\"plant-sim\", \"acquisition\", \"control\"",
            "",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(
                "[plant-sim] serial = false: acquisition and a plant-sim on the bus would both \
                 publish vision/pose and robot/ranges"
            ),
            "{e}"
        );
        // Either one alone is fine.
        parse(&serial_stack("\"plant-sim\", \"control\"", "")).unwrap();
        parse(&serial_stack("\"acquisition\", \"control\"", "")).unwrap();
    }

    #[test]
    fn cross_serial_plant_needs_links_equal_to_the_acquisition_ports() {
        let both = "\"plant-sim\", \"acquisition\", \"control\"";
        let e = parse(&serial_stack(both, "serial = true\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[plant-sim] robot-link = (none): must name the symlink"),
            "{e}"
        );
        assert!(e.contains("[plant-sim] vision-link = (none)"), "{e}");
        let e = parse(&serial_stack(both, &format!("serial = true\n{LINKS}")))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(
                "[plant-sim] robot-link = \"/etc/yonder/dev/robot\": must equal \
                 acquisition.robot-port.path = \"/dev/ttyUSB0\""
            ),
            "{e}"
        );
        let c = parse(&serial_stack(
            both,
            &format!("serial = true\n{LINKS}{PORTS}"),
        ))
        .unwrap();
        assert_eq!(
            c.plant_sim().vision_link.as_deref(),
            Some(Path::new("/etc/yonder/dev/vision"))
        );
        assert!(c.warnings().is_empty(), "{:?}", c.warnings());
    }

    #[test]
    fn serial_override_applies_before_the_rules() {
        let both = "\"plant-sim\", \"acquisition\", \"control\"";
        let text = serial_stack(both, &format!("{LINKS}{PORTS}"));
        assert!(parse(&text).is_err(), "serial = false with acquisition");
        let c = StackConfig::parse_with(Path::new("/etc/yonder/test.toml"), &text, |f| {
            f.plant_sim.serial = true
        })
        .unwrap();
        assert!(c.plant_sim().serial);
    }

    #[test]
    fn serial_plant_without_acquisition_is_a_warning_naming_the_fix() {
        let c = parse(&serial_stack(
            "\"plant-sim\", \"control\"",
            &format!("serial = true\n{LINKS}"),
        ))
        .unwrap();
        let w = c.warnings_for(ServiceKind::PlantSim);
        assert_eq!(w.len(), 3, "{w:?}");
        assert!(
            w[0].starts_with(
                "/etc/yonder/test.toml: warning: [plant-sim] serial = true: acquisition is not \
                 in stack.services"
            ),
            "{w:?}"
        );
        assert!(
            w[1].contains("robot-link") && w[1].contains("/dev/ttyUSB0"),
            "{w:?}"
        );
        assert!(c.warnings_for(ServiceKind::Control).is_empty());
        assert_eq!(c.rendered_warnings(), w);
    }

    #[test]
    fn cross_keepalive_timeout_and_baud_fit_the_control_period() {
        let acq = "\"acquisition\", \"control\"";
        let e = parse(&serial_stack(
            acq,
            "[acquisition]\nkeepalive-ms = 150\ncommand-timeout-ms = 50\n\
             [acquisition.robot-port]\nbaud = 4800\n[acquisition.vision-port]\nbaud = 4800\n",
        ))
        .unwrap_err()
        .to_string();
        for want in [
            "[acquisition] keepalive-ms = 150: must be shorter than acquisition.command-timeout-ms = 50",
            "[acquisition] command-timeout-ms = 50: must be longer than one control period",
            "[acquisition.robot-port] baud = 4800: cannot carry a setpoint and a telemetry frame (45 bytes",
            "[acquisition.vision-port] baud = 4800: cannot carry one pose frame (25 bytes",
        ] {
            assert!(e.contains(want), "{want}\nin\n{e}");
        }
        // 9600 bps carries both.
        parse(&serial_stack(
            acq,
            "[acquisition.robot-port]\nbaud = 9600\n[acquisition.vision-port]\nbaud = 9600\n",
        ))
        .unwrap();
    }

    #[test]
    fn shipped_serial_sim_config_loads_with_matching_links() {
        let c = StackConfig::load(repo_file("config/sim-serial.toml")).unwrap();
        assert!(c.plant_sim().serial);
        assert!(c.services().contains(&ServiceKind::Acquisition));
        assert_eq!(
            c.plant_sim().vision_link.as_ref(),
            Some(&c.acquisition().vision_port.path)
        );
        assert!(c.warnings().is_empty(), "{:?}", c.warnings());
    }
}
