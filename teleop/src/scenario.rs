//! Scenario files: one TOML document names the maps, the operator, the delay model of each
//! link direction, every architecture parameter and the run length (format: docs/scenarios.md).
//!
//! This module parses and validates; it reads no file itself. Files the scenario refers to
//! (maps, delay traces) are fetched through a loader the caller passes in, so the services can
//! resolve them relative to the scenario file and tests can serve them from memory.

use crate::control::ControlParams;
use crate::delay::{LinkSpec, parse_trace_csv};
use crate::env::{Map, MapError, RangeSensorParams};
use crate::estimator::EstimatorParams;
use crate::kinematics::Pose;
use crate::operator::{Goal, ScriptSegment, WaypointParams, goal_sequence, validate_script};
use crate::path::PathParams;
use crate::planner;
use crate::robot::RobotParams;
use crate::supervisor::{ObstacleGuardParams, SupervisorParams};
use crate::validate::{Violations, number};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The starting posture of both robots, P0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct StartPose {
    pub x_cm: f64,
    pub y_cm: f64,
    pub theta_deg: f64,
}

impl Default for StartPose {
    fn default() -> Self {
        Self {
            x_cm: 20.0,
            y_cm: 20.0,
            theta_deg: 0.0,
        }
    }
}

impl StartPose {
    pub fn pose(&self) -> Pose {
        Pose::new(
            self.x_cm,
            self.y_cm,
            crate::wrap_angle(self.theta_deg.to_radians()),
        )
    }
}

/// Paths of the two maps, relative to the scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct MapRefs {
    /// The local site's map of the house, shown to the operator.
    #[serde(rename = "virtual")]
    pub virtual_map: String,
    /// The remote site's real environment (defaults to the virtual map).
    pub real: Option<String>,
}

/// The sine experiment of spec §4: v(k) = A sin(2π f k T) + offset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SineSpec {
    pub amplitude_cm_s: f64,
    pub offset_cm_s: f64,
    /// f = 0.1 Hz: the OCR's 10 Hz sampled at 2 Hz would be constant.
    pub frequency_hz: f64,
    /// Number of commands.
    pub periods: u32,
    /// A constant turn rate, so that the path shows the distortion too.
    pub omega_rad_s: f64,
}

impl Default for SineSpec {
    fn default() -> Self {
        Self {
            amplitude_cm_s: 5.0,
            offset_cm_s: 5.0,
            frequency_hz: 0.1,
            periods: 80,
            omega_rad_s: 0.0,
        }
    }
}

/// Who drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum OperatorSpec {
    /// A fixed command script: `[[operator.segments]]` of (v, ω) for n periods.
    Script { segments: Vec<ScriptSegment> },
    /// A person driving to goals on the virtual map, re-planning around what they see.
    Waypoint {
        goals: Vec<Goal>,
        #[serde(default)]
        params: WaypointParams,
    },
    /// The sine experiment of spec §4.
    Sine(SineSpec),
}

impl OperatorSpec {
    /// The waypoint goals (cm) in the order they are driven, every lap; empty for the other
    /// operators.
    pub fn goal_points(&self) -> Vec<(f64, f64)> {
        match self {
            OperatorSpec::Waypoint { goals, params } => goal_sequence(goals, params.laps)
                .map(|g| (g.x_cm, g.y_cm))
                .collect(),
            _ => Vec::new(),
        }
    }
}

/// The local site.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct LocalSection {
    /// Simulator sampling time T (s), Table 4.4: 0.4 s (the sine experiment uses 0.5 s).
    pub period_s: f64,
    pub estimator: EstimatorParams,
    pub supervisor: SupervisorParams,
}

impl Default for LocalSection {
    fn default() -> Self {
        Self {
            period_s: 0.4,
            estimator: EstimatorParams::default(),
            supervisor: SupervisorParams::default(),
        }
    }
}

/// The Command Filter settings that do not depend on the architecture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct FilterSection {
    /// T_p, the generator time advance of architectures III and final. Architecture II
    /// uses T.
    pub processing_time_s: f64,
    /// Queue bound.
    pub queue_capacity: usize,
}

impl Default for FilterSection {
    fn default() -> Self {
        Self {
            processing_time_s: 0.05,
            queue_capacity: 4096,
        }
    }
}

/// Measurement noise of the simulated plant (uniform, ± the given half-width).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct NoiseSpec {
    /// Vision position noise (cm): the overhead camera resolves ±1 cm (spec §12).
    pub pose_cm: f64,
    /// Vision heading noise (rad).
    pub heading_rad: f64,
    /// Range sensor noise (cm).
    pub range_cm: f64,
}

/// The remote site.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RemoteSection {
    pub robot: RobotParams,
    pub filter: FilterSection,
    pub path: PathParams,
    pub guard: ObstacleGuardParams,
    pub control: ControlParams,
    pub sensors: RangeSensorParams,
    pub noise: NoiseSpec,
}

/// The link, one delay model per direction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct LinkSection {
    pub local_to_remote: LinkSpec,
    pub remote_to_local: LinkSpec,
}

/// A scenario file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Seed of every random draw (delays, loss, noise); `--seed` overrides it.
    #[serde(default)]
    pub seed: u64,
    /// How long the operator issues commands (s); a script may end earlier.
    pub duration_s: f64,
    /// Time allowed after the last command for the robot to finish (s).
    #[serde(default = "default_drain_s")]
    pub drain_s: f64,
    #[serde(default)]
    pub start: StartPose,
    pub maps: MapRefs,
    pub operator: OperatorSpec,
    #[serde(default)]
    pub local: LocalSection,
    #[serde(default)]
    pub remote: RemoteSection,
    pub link: LinkSection,
}

fn default_drain_s() -> f64 {
    30.0
}

/// A scenario with its maps loaded: everything a run needs.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub file: ScenarioFile,
    pub virtual_map: Map,
    pub real_map: Map,
}

/// Why a scenario could not be loaded. Every message starts with the file it is about.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// A referenced file could not be read.
    #[error("{file}: {message}")]
    Load { file: String, message: String },
    /// Not valid TOML, an unknown key, a missing field or a value of the wrong type.
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    /// Values out of range: every violation, with its field path and the allowed range.
    #[error("{file}:\n{violations}")]
    Invalid {
        file: String,
        violations: Violations,
    },
    /// A map file is invalid.
    #[error("{file}: {source}")]
    Map { file: String, source: MapError },
    /// A delay trace is invalid.
    #[error("{file}: {message}")]
    Trace { file: String, message: String },
}

impl ScenarioFile {
    /// Every range rule of the scenario and the cross-section rules, with field paths.
    pub fn validate(&self) -> Violations {
        let mut v = Violations::new();
        if self.name.trim().is_empty() {
            v.push("name", "\"\"", "must not be empty");
        }
        v.range("", "duration-s", self.duration_s, 0.1, 86_400.0);
        v.range("", "drain-s", self.drain_s, 0.0, 3_600.0);
        v.range("start", "theta-deg", self.start.theta_deg, -360.0, 360.0);
        self.local.estimator.validate("local.estimator", &mut v);
        v.range("local", "period-s", self.local.period_s, 0.01, 10.0);
        self.local.supervisor.validate("local.supervisor", &mut v);
        self.remote.robot.validate("remote.robot", &mut v);
        v.range(
            "remote.filter",
            "processing-time-s",
            self.remote.filter.processing_time_s,
            0.001,
            60.0,
        );
        v.range_int(
            "remote.filter",
            "queue-capacity",
            self.remote.filter.queue_capacity,
            1,
            1 << 20,
        );
        self.remote.path.validate("remote.path", &mut v);
        self.remote.guard.validate("remote.guard", &mut v);
        self.remote.control.validate("remote.control", &mut v);
        self.remote.sensors.validate("remote.sensors", &mut v);
        v.range(
            "remote.noise",
            "pose-cm",
            self.remote.noise.pose_cm,
            0.0,
            50.0,
        );
        v.range(
            "remote.noise",
            "heading-rad",
            self.remote.noise.heading_rad,
            0.0,
            1.0,
        );
        v.range(
            "remote.noise",
            "range-cm",
            self.remote.noise.range_cm,
            0.0,
            50.0,
        );
        self.link
            .local_to_remote
            .validate("link.local-to-remote", &mut v);
        self.link
            .remote_to_local
            .validate("link.remote-to-local", &mut v);
        match &self.operator {
            OperatorSpec::Script { segments } => {
                if segments.is_empty() {
                    v.push("operator.segments", "[]", "must list at least one segment");
                }
                validate_script(segments, "operator.segments", &mut v);
            }
            OperatorSpec::Waypoint { goals, params } => {
                if goals.is_empty() {
                    v.push("operator.goals", "[]", "must list at least one goal");
                }
                for (n, g) in goals.iter().enumerate() {
                    g.validate(&format!("operator.goals[{n}]"), &mut v);
                }
                params.validate("operator.params", &mut v);
            }
            OperatorSpec::Sine(s) => {
                v.range("operator", "amplitude-cm-s", s.amplitude_cm_s, 0.0, 500.0);
                v.range("operator", "offset-cm-s", s.offset_cm_s, -500.0, 500.0);
                v.range("operator", "frequency-hz", s.frequency_hz, 0.0, 100.0);
                v.range_int("operator", "periods", s.periods, 1, 1_000_000);
                v.range("operator", "omega-rad-s", s.omega_rad_s, -100.0, 100.0);
            }
        }
        // Cross-section rules. T_r <= T_p < T matters only to the architectures that use T_p:
        // `teleop::sim::Architecture::violations`.
        let t = self.local.period_s;
        let tr = self.remote.robot.period_s;
        if t.is_finite() && tr.is_finite() && tr > 0.0 {
            let ratio = t / tr;
            if (ratio - ratio.round()).abs() > 1e-9 || ratio.round() < 1.0 {
                v.push(
                    "local.period-s",
                    number(t),
                    format!(
                        "must be a whole multiple of remote.robot.period-s = {}",
                        number(tr)
                    ),
                );
            }
        }
        if (self.local.estimator.period_s - t).abs() > 1e-12 {
            // The estimator's H uses T; keep one source of truth.
            v.push(
                "local.estimator.period-s",
                number(self.local.estimator.period_s),
                format!("must equal local.period-s = {}", number(t)),
            );
        }
        v
    }
}

impl Scenario {
    /// Parses `text` (the contents of `file`), loads the maps and traces it names through
    /// `load` (called with the path as written in the scenario) and validates everything.
    pub fn from_toml_str(
        file: &str,
        text: &str,
        load: &mut dyn FnMut(&str) -> Result<String, String>,
    ) -> Result<Scenario, ScenarioError> {
        let parse_error = |e: toml::de::Error| ScenarioError::Parse {
            file: file.to_string(),
            message: e.to_string(),
        };
        // Parse the text directly first: its errors carry line and column. Only a scenario that
        // names trace files goes through the table, where those are inlined.
        let parsed: ScenarioFile = match toml::from_str(text) {
            Ok(p) => p,
            Err(e) if !text.contains("trace-file") => return Err(parse_error(e)),
            Err(_) => {
                let mut value: toml::Table = toml::from_str(text).map_err(parse_error)?;
                resolve_trace_files(file, &mut value, load)?;
                value.try_into().map_err(parse_error)?
            }
        };
        let violations = parsed.validate();
        if !violations.is_empty() {
            return Err(ScenarioError::Invalid {
                file: file.to_string(),
                violations,
            });
        }
        let mut load_map = |path: &str| -> Result<Map, ScenarioError> {
            let text = load(path).map_err(|message| ScenarioError::Load {
                file: path.to_string(),
                message,
            })?;
            Map::from_toml_str(&text).map_err(|source| ScenarioError::Map {
                file: path.to_string(),
                source,
            })
        };
        let virtual_map = load_map(&parsed.maps.virtual_map)?;
        let real_map = match &parsed.maps.real {
            Some(p) => load_map(p)?,
            None => virtual_map.clone(),
        };
        let start = parsed.start.pose();
        for (which, map) in [("virtual", &virtual_map), ("real", &real_map)] {
            if map.collides(start, parsed.remote.robot.body_cm) {
                let mut v = Violations::new();
                v.push(
                    "start",
                    format!("({}, {})", start.x, start.y),
                    format!("must be a free posture in the {which} map"),
                );
                return Err(ScenarioError::Invalid {
                    file: file.to_string(),
                    violations: v,
                });
            }
        }
        let v = map_violations(&parsed, &virtual_map);
        if !v.is_empty() {
            return Err(ScenarioError::Invalid {
                file: file.to_string(),
                violations: v,
            });
        }
        Ok(Scenario {
            file: parsed,
            virtual_map,
            real_map,
        })
    }

    pub fn start(&self) -> Pose {
        self.file.start.pose()
    }
}

/// The rules that need the virtual map: every waypoint goal inside it, and the map small enough
/// for the waypoint operator's planner at its resolution.
fn map_violations(f: &ScenarioFile, map: &Map) -> Violations {
    let mut v = Violations::new();
    let OperatorSpec::Waypoint { goals, params } = &f.operator else {
        return v;
    };
    let (w, h) = (map.width_cm(), map.height_cm());
    for (n, g) in goals.iter().enumerate() {
        if !(g.x_cm > 0.0 && g.x_cm < w && g.y_cm > 0.0 && g.y_cm < h) {
            v.push(
                format!("operator.goals[{n}]"),
                format!("({}, {})", number(g.x_cm), number(g.y_cm)),
                format!(
                    "must lie inside the virtual map (0 < x < {}, 0 < y < {} cm)",
                    number(w),
                    number(h)
                ),
            );
        }
    }
    let res = params.planner.resolution_cm;
    let cells = planner::cells_for(res, w, h);
    if cells > planner::MAX_CELLS {
        v.push(
            "operator.params.planner.resolution-cm",
            number(res),
            format!(
                "a {} × {} cm map needs {cells} planner cells at this resolution, more than {}: \
                 use resolution-cm = {} or more, or a smaller map",
                number(w),
                number(h),
                planner::MAX_CELLS,
                number(planner::finest_resolution_cm(w, h))
            ),
        );
    }
    v
}

/// Replaces `model = { kind = "trace-file", path = "..", by = .., repeat = .. }` in either link
/// direction with the inline trace it names.
fn resolve_trace_files(
    file: &str,
    doc: &mut toml::Table,
    load: &mut dyn FnMut(&str) -> Result<String, String>,
) -> Result<(), ScenarioError> {
    let Some(toml::Value::Table(link)) = doc.get_mut("link") else {
        return Ok(());
    };
    for dir in ["local-to-remote", "remote-to-local"] {
        let Some(toml::Value::Table(spec)) = link.get_mut(dir) else {
            continue;
        };
        let Some(toml::Value::Table(model)) = spec.get_mut("model") else {
            continue;
        };
        if model.get("kind").and_then(|k| k.as_str()) != Some("trace-file") {
            continue;
        }
        let path = match model.get("path").and_then(|p| p.as_str()) {
            Some(p) => p.to_string(),
            None => {
                return Err(ScenarioError::Parse {
                    file: file.to_string(),
                    message: format!(
                        "link.{dir}.model: kind = \"trace-file\" needs path = \"<csv file>\""
                    ),
                });
            }
        };
        let text = load(&path).map_err(|message| ScenarioError::Load {
            file: path.clone(),
            message,
        })?;
        let samples = parse_trace_csv(&text).map_err(|e| ScenarioError::Trace {
            file: path.clone(),
            message: e.to_string(),
        })?;
        let samples: Vec<toml::Value> = samples
            .iter()
            .map(|s| {
                let mut t = toml::Table::new();
                t.insert("t-s".into(), toml::Value::Float(s.t_s));
                t.insert("delay-ms".into(), toml::Value::Float(s.delay_ms));
                toml::Value::Table(t)
            })
            .collect();
        model.insert("kind".into(), toml::Value::String("trace".into()));
        model.remove("path");
        model.insert("samples".into(), toml::Value::Array(samples));
    }
    Ok(())
}
