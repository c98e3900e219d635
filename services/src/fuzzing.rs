//! The checks behind the fuzz targets (`fuzz/fuzz_targets/*.rs`, cargo-fuzz) and the
//! hostile-input test (`tests/hostile_input.rs`), kept here so that both run the same code.
//!
//! Each target takes arbitrary bytes, feeds them to one parser of input that an attacker, a
//! noisy line or a careless edit controls, and asserts what that parser promises beyond "no
//! panic": a datagram that decodes is canonical and is accepted once, a serial frame that
//! decodes is exactly the bytes of a valid frame, a configuration or scenario that validates
//! survives its own re-serialisation and builds what the services build from it, and a
//! rejected one says where it is wrong. A violated property panics, like any other bug, so
//! the fuzzer and the test see one kind of failure.
//!
//! No I/O: the files a configuration or scenario names (maps, delay traces) are served from
//! memory. The repository's maps are built in, and an input may carry its own files after its
//! main document, each started by a line `#@file NAME` (a TOML comment, so the seed files stay
//! valid TOML); a name is looked up by its last path component. Never used by a service.

use crate::run::command_filter::FilterCore;
use crate::run::control::ControlCore;
use crate::run::gateway::GatewayCore;
use rt_config::{ConfigFiles, StackConfig};
use std::fmt::Debug;
use std::path::Path;
use teleop::control::{Controller, ExecutionMode};
use teleop::delay::Link;
use teleop::local::LocalSite;
use teleop::remote::{RemoteParams, RemoteSite};
use teleop::scenario::{Scenario, ScenarioError};
use teleop::sim::{Architecture, ScenarioOperator};

/// What a target did with one input, for the callers' counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The parser accepted (part of) the input; every property of accepted input held.
    Accepted,
    /// The parser refused the input, the way its documentation says it must.
    Rejected,
}

impl Verdict {
    fn of(accepted: bool) -> Verdict {
        if accepted {
            Verdict::Accepted
        } else {
            Verdict::Rejected
        }
    }
}

// ------------------------------------------------------------------------- the link

/// The link's transport datagrams: `link::fuzz::transport` (the target `decode`).
pub fn wire_datagram(data: &[u8]) -> Verdict {
    Verdict::of(crate::link::fuzz::transport(data))
}

/// The link's handshake datagrams at both ends: `link::fuzz::handshake` (the target
/// `handshake`).
pub fn handshake_datagram(data: &[u8]) -> Verdict {
    Verdict::of(crate::link::fuzz::handshake(data))
}

// ------------------------------------------------------------------------ the serial links

/// The serial frame layer and all three protocols on `data` as a received byte stream: the
/// check of the `serial` crate ([`serial::fuzzing::frames`], which the `serial_frames` fuzz
/// target runs on its own). `Accepted` when any decoder accepted a frame.
pub fn serial_frames(data: &[u8]) -> Verdict {
    Verdict::of(serial::fuzzing::frames(data) > 0)
}

// --------------------------------------------------------------- files named by the input

/// The repository's maps, served by file name to configurations and scenarios.
const BUILT_IN_FILES: [(&str, &str); 4] = [
    (
        "thesis-sim.toml",
        include_str!("../../maps/thesis-sim.toml"),
    ),
    (
        "thesis-exp.toml",
        include_str!("../../maps/thesis-exp.toml"),
    ),
    ("room.toml", include_str!("../../maps/room.toml")),
    (
        "room-with-box.toml",
        include_str!("../../maps/room-with-box.toml"),
    ),
];

/// The line that starts a file appended to an input.
const FILE_MARKER: &str = "#@file ";

/// An input split into its main document and the files appended to it.
#[derive(Debug)]
struct Bundle<'a> {
    main: &'a str,
    files: Vec<(&'a str, &'a str)>,
}

impl<'a> Bundle<'a> {
    fn split(text: &'a str) -> Self {
        let mut starts = Vec::new();
        let mut at = 0;
        for line in text.split_inclusive('\n') {
            if line.starts_with(FILE_MARKER) {
                starts.push(at);
            }
            at += line.len();
        }
        let main = &text[..starts.first().copied().unwrap_or(text.len())];
        let mut files = Vec::with_capacity(starts.len());
        for (k, &s) in starts.iter().enumerate() {
            let end = starts.get(k + 1).copied().unwrap_or(text.len());
            let section = &text[s..end];
            let (marker, body) = section.split_once('\n').unwrap_or((section, ""));
            files.push((marker[FILE_MARKER.len()..].trim(), body));
        }
        Self { main, files }
    }

    /// The file `path` names: an appended file first, then a built-in map.
    fn get(&self, path: &str) -> Option<&'a str> {
        let base = |p: &'a str| p.rsplit('/').next().unwrap_or(p);
        let name = path.rsplit('/').next().unwrap_or(path);
        self.files
            .iter()
            .find(|(n, _)| base(n) == name)
            .map(|(_, body)| *body)
            .or_else(|| {
                BUILT_IN_FILES
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|(_, body)| *body)
            })
    }
}

/// A configuration's files (its map, the gateway's key file) from the bundle.
impl ConfigFiles for &Bundle<'_> {
    fn read_text(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<String, rt_config::ReadFileError> {
        self.check_regular(path, what, limit)?;
        Ok(self
            .get(&path.to_string_lossy())
            .unwrap_or_default()
            .to_owned())
    }
    fn check_regular(
        &mut self,
        path: &Path,
        what: &'static str,
        limit: u64,
    ) -> Result<(), rt_config::ReadFileError> {
        match self.get(&path.to_string_lossy()) {
            None => Err(rt_config::ReadFileError::NotFound {
                path: path.to_path_buf(),
                what,
            }),
            Some(body) if body.len() as u64 > limit => Err(rt_config::ReadFileError::TooLarge {
                path: path.to_path_buf(),
                what,
                size: Some(body.len() as u64),
                limit,
            }),
            Some(_) => Ok(()),
        }
    }
}

/// Whether an error message points at where the input is wrong: a line (toml's "line N,
/// column M", a delay trace's "line N"), a key in backticks (serde's missing and unknown
/// fields) or a dotted field path such as `link.local-to-remote.model`. Violations are
/// checked field by field instead.
fn locates(message: &str) -> bool {
    let field_path = |word: &str| {
        let word = word.trim_end_matches([':', ',']);
        word.contains('.')
            && word.split('.').all(|part| {
                part.starts_with(|c: char| c.is_ascii_lowercase())
                    && part
                        .chars()
                        .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
            })
    };
    message.contains("line ") || message.contains('`') || message.split_whitespace().any(field_path)
}

// --------------------------------------------------------------------- the stack config

/// Where a fuzzed configuration pretends to live: relative paths resolve under `/yonder`.
const CONFIG_PATH: &str = "/yonder/config/fuzz.toml";

/// `yonder config check` on `data` (lossy UTF-8) as the file `/yonder/config/fuzz.toml`, its
/// map and key file served from memory (see the module header; a key file only needs to be
/// there, the gateway is built with the fuzz robot's key).
///
/// Properties: never panics. A configuration that validates prints (`to_toml`) and that text
/// validates again to the same values and warnings; what the services build from it at
/// start-up succeeds: the bus's iceoryx2 settings, the control loop's controller, the Command
/// Filter and the gateway's receiver; every configured service has a loop period. A rejected
/// one says so with a message that starts with the file and names a line, a key or, for every
/// violation, its field.
pub fn stack_config(data: &[u8]) -> Verdict {
    let text = String::from_utf8_lossy(data);
    let bundle = Bundle::split(&text);
    let mut files = &bundle;
    let path = Path::new(CONFIG_PATH);
    let cfg = match StackConfig::parse_with_files(path, bundle.main, |_| {}, &mut files) {
        Ok(cfg) => cfg,
        Err(e) => {
            config_error_checks(&e);
            return Verdict::Rejected;
        }
    };
    let printed = cfg.to_toml().expect("a valid configuration prints");
    let again = match StackConfig::parse_with_files(path, &printed, |_| {}, &mut files) {
        Ok(c) => c,
        Err(e) => panic!("the printed configuration is refused: {e}\n{printed}"),
    };
    assert_eq!(
        again.file(),
        cfg.file(),
        "printing changed values:\n{printed}"
    );
    assert_eq!(
        again.warnings(),
        cfg.warnings(),
        "printing changed warnings"
    );

    let bus = crate::stack::bus_config(&cfg);
    if let Err(e) = bus.iceoryx_config() {
        panic!("a valid configuration gives a bus iceoryx2 refuses: {e}");
    }
    assert!(crate::stack::health_config(&cfg).period_ns > 0);
    for &s in cfg.services() {
        assert!(cfg.loop_period_ns(s) > 0, "{s} has no loop period");
        let _ = (cfg.rt(s), cfg.warnings_for(s));
    }
    for w in cfg.rendered_warnings() {
        assert!(
            w.starts_with(CONFIG_PATH),
            "warning does not name the file: {w}"
        );
    }
    if let Err(e) = ControlCore::from_config(&cfg) {
        panic!("a valid configuration's controller is refused: {e}");
    }
    let _ = FilterCore::new(&crate::stack::remote_params(&cfg), 0);
    if let Err(e) = GatewayCore::new(crate::link::fuzz::fuzz_key(0x40), None, cfg.gateway(), 0) {
        panic!("a valid configuration's gateway is refused: {e:#}");
    }
    Verdict::Accepted
}

fn config_error_checks(e: &rt_config::ConfigError) {
    let message = e.to_string();
    assert!(
        message.starts_with(CONFIG_PATH),
        "error does not name the file: {message}"
    );
    match e {
        rt_config::ConfigError::Read { .. } => panic!("read from disk: {message}"),
        rt_config::ConfigError::Parse { message: m, .. } => {
            assert!(locates(m), "parse error names no line or key: {message}");
        }
        rt_config::ConfigError::Invalid { violations, .. } => {
            assert!(!violations.is_empty(), "invalid without a violation");
            for v in &violations.list {
                let key = v.field.rsplit('.').next().unwrap_or_default();
                assert!(!key.is_empty(), "violation without a field: {v:?}");
                assert!(message.contains(key), "{key} missing from {message}");
            }
        }
    }
}

// ----------------------------------------------------------------------- the scenarios

/// The name a fuzzed scenario is loaded under.
const SCENARIO_FILE: &str = "scenarios/fuzz.toml";

/// A scenario file on `data` (lossy UTF-8), as `yonder experiment`, `demo` and the operator
/// load it, its maps and delay traces served from memory (see the module header).
///
/// Properties: never panics. A scenario that loads re-serialises to TOML that loads to the
/// same scenario; everything the simulation and the operator build from it succeeds (the
/// local site with and without the supervisor, the controller in every execution mode with
/// and without the guard, both links, which deliver no datagram before it was sent, the
/// remote site of every architecture and the operator), and a short simulation runs. A rejected one says so
/// with a message that starts with a file and names a line, a key or, for every violation,
/// its field.
pub fn scenario(data: &[u8]) -> Verdict {
    let text = String::from_utf8_lossy(data);
    let bundle = Bundle::split(&text);
    let mut load = |p: &str| {
        bundle
            .get(p)
            .map(str::to_owned)
            .ok_or_else(|| format!("no file {p:?} in the input"))
    };
    let sc = match Scenario::from_toml_str(SCENARIO_FILE, bundle.main, &mut load) {
        Ok(sc) => sc,
        Err(e) => {
            scenario_error_checks(&e);
            return Verdict::Rejected;
        }
    };
    let printed = toml::to_string(&sc.file).expect("a valid scenario prints");
    let again = match Scenario::from_toml_str(SCENARIO_FILE, &printed, &mut load) {
        Ok(s) => s,
        Err(e) => panic!("the printed scenario is refused: {e}\n{printed}"),
    };
    assert_eq!(again.file, sc.file, "printing changed values:\n{printed}");
    assert_eq!(again.virtual_map, sc.virtual_map);
    assert_eq!(again.real_map, sc.real_map);
    scenario_builds(&sc, data.len());
    Verdict::Accepted
}

/// What `teleop::sim` and the operator build from a loaded scenario (they `expect` it).
fn scenario_builds(sc: &Scenario, pick: usize) {
    let f = &sc.file;
    let start = sc.start();
    let mut estimator = f.local.estimator;
    estimator.period_s = f.local.period_s;
    for supervisor in [None, Some((f.local.supervisor, f.remote.sensors))] {
        if let Err(v) = LocalSite::new(estimator, true, supervisor, sc.virtual_map.clone(), start) {
            panic!("a valid scenario's local site is refused:\n{v}");
        }
    }
    let modes = [
        ExecutionMode::HoldOnArrival,
        ExecutionMode::FixedWindow,
        ExecutionMode::PathFollowing,
    ];
    for mode in modes {
        for guard in [None, Some(f.remote.guard)] {
            if let Err(v) = Controller::new(
                mode,
                f.remote.control,
                &f.remote.robot,
                &f.remote.path,
                guard,
                f.local.period_s,
                start,
            ) {
                panic!("a valid scenario's controller ({mode:?}) is refused:\n{v}");
            }
        }
    }
    let period_ns = (f.local.period_s * 1e9) as i64;
    for spec in [&f.link.local_to_remote, &f.link.remote_to_local] {
        let mut link = match Link::try_new(spec, f.seed) {
            Ok(l) => l,
            Err(v) => panic!("a valid scenario's link is refused:\n{v}"),
        };
        for k in 0..16 {
            let send_ns = k * period_ns;
            if let Some(arrival_ns) = link.send(send_ns) {
                assert!(arrival_ns >= send_ns, "delivered before it was sent");
            }
        }
    }
    for arch in Architecture::ALL {
        if let Err(v) = RemoteSite::new(&RemoteParams::from_scenario(sc, arch), start, 0) {
            panic!("a valid scenario's remote site ({arch}) is refused:\n{v}");
        }
    }
    let site = LocalSite::new(estimator, true, None, sc.virtual_map.clone(), start)
        .expect("checked above");
    let _ = ScenarioOperator::new(sc, &site.view(0));

    // The simulation itself, cut to at most 2 s of commands and 2 s to finish, in one
    // architecture (which one depends on the input, so a corpus covers all five), and its
    // report as `yonder experiment` computes it.
    let mut short = sc.clone();
    short.file.duration_s = short.file.duration_s.min(SIM_DURATION_MAX_S);
    short.file.drain_s = short.file.drain_s.min(SIM_DURATION_MAX_S);
    let runnable: Vec<Architecture> = Architecture::ALL
        .into_iter()
        .filter(|a| a.violations(&short.file).is_empty())
        .collect();
    assert!(
        runnable.contains(&Architecture::Direct),
        "direct runs every valid scenario"
    );
    let arch = runnable[pick % runnable.len()];
    let trace = teleop::sim::run(&short, arch, f.seed);
    let _ = teleop::sim::Metrics::from_trace(arch.name(), &trace);
}

/// The longest command phase and drain of the simulation run on a fuzzed scenario (s).
const SIM_DURATION_MAX_S: f64 = 2.0;

fn scenario_error_checks(e: &ScenarioError) {
    let message = e.to_string();
    let file = match e {
        ScenarioError::Load { file, .. }
        | ScenarioError::Parse { file, .. }
        | ScenarioError::Invalid { file, .. }
        | ScenarioError::Map { file, .. }
        | ScenarioError::Trace { file, .. } => file,
    };
    assert!(
        message.starts_with(file.as_str()),
        "error does not start with its file: {message}"
    );
    match e {
        ScenarioError::Load { message: m, .. } => assert!(!m.is_empty(), "empty: {message}"),
        ScenarioError::Parse { message: m, .. } | ScenarioError::Trace { message: m, .. } => {
            assert!(locates(m), "error names no line or key: {message}");
        }
        ScenarioError::Invalid { violations, .. } => {
            assert!(!violations.is_empty(), "invalid without a violation");
            for v in &violations.list {
                assert!(!v.field.is_empty(), "violation without a field: {v:?}");
                assert!(message.contains(&v.field), "{} missing: {message}", v.field);
            }
        }
        ScenarioError::Map { source, .. } => match source {
            teleop::env::MapError::Syntax(s) => {
                assert!(
                    locates(&s.to_string()),
                    "map error names no line: {message}"
                );
            }
            teleop::env::MapError::Invalid(v) => {
                assert!(!v.is_empty(), "invalid map without a violation");
                assert!(v.list.iter().all(|x| !x.field.is_empty()), "{message}");
            }
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundle_splits_main_and_files() {
        let b = Bundle::split("a = 1\n#@file x.csv\n1,2\n#@file ../maps/m.toml\nw = 3\n");
        assert_eq!(b.main, "a = 1\n");
        assert_eq!(
            b.files,
            vec![("x.csv", "1,2\n"), ("../maps/m.toml", "w = 3\n")]
        );
        assert_eq!(b.get("traces/x.csv"), Some("1,2\n"));
        assert_eq!(b.get("../maps/room.toml"), Some(BUILT_IN_FILES[2].1));
        assert_eq!(b.get("nowhere.toml"), None);
        let plain = Bundle::split("only = 1");
        assert_eq!((plain.main, plain.files.len()), ("only = 1", 0));
    }

    #[test]
    fn locates_accepts_lines_keys_and_field_paths() {
        assert!(locates("TOML parse error at line 3, column 1"));
        assert!(locates("missing field `duration-s`"));
        assert!(locates(
            "link.local-to-remote.model: kind = \"trace-file\" needs path"
        ));
        assert!(!locates("scenarios/fuzz.toml: invalid value 0.4"));
    }
}
