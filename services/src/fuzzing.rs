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

use crate::link::wire::{self, Direction, HEADER_LEN, MAX_BODY_LEN, MAX_DATAGRAM_LEN, TAG_LEN};
use crate::link::{Keys, LinkReceiver, ReceiverParams};
use crate::run::acquisition::{pose_message, ranges_message};
use crate::run::command_filter::FilterCore;
use crate::run::control::ControlCore;
use crate::run::gateway::GatewayCore;
use crate::serial::frame::{
    DELIMITER, Decoded, FrameDecoder, FrameError, MAX_BODY_LEN as SERIAL_MAX_BODY_LEN,
    MAX_ENCODED_LEN, WireMessage,
};
use crate::serial::robot_link::{
    HostToRobot, Lm629Scale, Lm629Velocity, RobotStatus, RobotTelemetry, RobotToHost, WheelSetpoint,
};
use crate::serial::vision::VisionPose;
use chacha20poly1305::XNonce;
use chacha20poly1305::aead::AeadInPlace;
use rt_config::{ConfigFiles, StackConfig};
use std::fmt::Debug;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::Path;
use std::sync::OnceLock;
use teleop::control::{Controller, ExecutionMode};
use teleop::delay::Link;
use teleop::filter::{CommandFilter, FilterParams};
use teleop::local::LocalSite;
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

/// The key of the fuzz targets: the golden key of the wire tests (bytes 0x00..=0x1f), so the
/// golden datagrams in `fuzz/corpus/decode/` are authentic.
pub fn fuzz_keys() -> &'static Keys {
    static KEYS: OnceLock<Keys> = OnceLock::new();
    KEYS.get_or_init(|| {
        let mut k = [0u8; 32];
        for (i, b) in k.iter_mut().enumerate() {
            *b = i as u8;
        }
        Keys::from_bytes(&k)
    })
}

/// The link's receive path on `data`, twice:
///
/// 1. `data` as a datagram off the socket. An attacker without the key cannot get past the
///    tag, so this mostly exercises the structural checks.
/// 2. `data` as the plaintext of a datagram (header, then body, cut or zero-padded to its
///    type's length), sealed with [`fuzz_keys`]: this reaches the body decoder with any
///    content, as a buggy or compromised peer would.
///
/// Properties, in both directions: `peek_header` and `decode` never panic and agree on the
/// header; a datagram that decodes re-encodes to exactly its bytes (canonical: no two byte
/// strings carry the same message); a fresh [`LinkReceiver`] accepts exactly what `decode`
/// accepts, for the same reason otherwise, and never accepts the same bytes twice.
/// `Accepted` when either form decoded.
pub fn wire_datagram(data: &[u8]) -> Verdict {
    let raw = datagram_checks(data);
    let mut sealed = [0u8; MAX_DATAGRAM_LEN];
    let sealed_ok =
        seal_plaintext(data, &mut sealed).is_some_and(|n| datagram_checks(&sealed[..n]));
    Verdict::of(raw || sealed_ok)
}

/// Seals `plain` (header, body) into `out` with [`fuzz_keys`]; `None` if the header is too
/// short or names no direction (such a datagram is refused before the tag anyway).
fn seal_plaintext(plain: &[u8], out: &mut [u8; MAX_DATAGRAM_LEN]) -> Option<usize> {
    let header = plain.get(..HEADER_LEN)?;
    let direction = Direction::from_code(header[4])?;
    let body_len = wire::MessageType::from_code(header[3])
        .map_or(plain.len() - HEADER_LEN, |k| k.body_len())
        .min(MAX_BODY_LEN);
    let given = &plain[HEADER_LEN..];
    let (head, rest) = out.split_at_mut(HEADER_LEN);
    head.copy_from_slice(header);
    let (body, rest) = rest.split_at_mut(body_len);
    let n = given.len().min(body_len);
    body[..n].copy_from_slice(&given[..n]);
    body[n..].fill(0);
    let session = u64::from_le_bytes(header[8..16].try_into().ok()?);
    let seq = u64::from_le_bytes(header[16..24].try_into().ok()?);
    let nonce = wire::nonce(direction, session, seq);
    let tag = fuzz_keys()
        .cipher
        .encrypt_in_place_detached(XNonce::from_slice(&nonce), head, body)
        .ok()?;
    rest[..TAG_LEN].copy_from_slice(&tag);
    Some(HEADER_LEN + body_len + TAG_LEN)
}

/// The properties of [`wire_datagram`] on one datagram; whether it decoded in a direction.
fn datagram_checks(data: &[u8]) -> bool {
    let keys = fuzz_keys();
    let mut decoded = false;
    for dir in [Direction::LocalToRemote, Direction::RemoteToLocal] {
        let peeked = wire::peek_header(data, dir);
        let result = wire::decode(data, keys, dir);
        if let Ok(d) = &result {
            decoded = true;
            assert_eq!(peeked, Ok(d.header), "peek_header disagrees with decode");
            let mut out = [0u8; MAX_DATAGRAM_LEN];
            let n = wire::encode(
                &d.msg,
                keys,
                d.header.direction,
                d.header.session,
                d.header.seq,
                d.header.stamp_ns,
                &mut out,
            )
            .expect("a decoded message re-encodes");
            assert_eq!(&out[..n], data, "decoded datagram is not canonical");
        } else if let Err(reason) = peeked {
            assert_eq!(
                result.as_ref().err(),
                Some(&reason),
                "decode skipped a check"
            );
        }
        // The stateful path, at the wall-clock time the session id claims, so that the
        // session-age rules let an authentic first datagram through.
        let mut rx = LinkReceiver::new(keys.clone(), dir, ReceiverParams::default(), 0);
        let from = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let session = data
            .get(8..16)
            .and_then(|s| s.try_into().ok())
            .map_or(0, u64::from_le_bytes);
        let now_ms = crate::link::replay::session_start_unix_ms(session);
        let first = rx.receive(data, from, 0, now_ms);
        match (&result, &first) {
            (Ok(d), Ok(r)) => {
                assert_eq!((d.header, d.msg), (r.header, r.msg), "receiver changed it")
            }
            (Err(a), Err(b)) => assert_eq!(a, b, "receiver dropped for another reason"),
            _ => panic!("decode gave {result:?}, the receiver {first:?}"),
        }
        let second = rx.receive(data, from, 1, now_ms);
        assert!(
            second.is_err(),
            "the same datagram was accepted twice: {second:?}"
        );
        let c = rx.counters();
        assert_eq!(c.accepted, u64::from(first.is_ok()), "counted {c:?}");
    }
    decoded
}

// ------------------------------------------------------------------------ the serial links

/// The serial frame layer and all three protocols on `data` as a received byte stream: the
/// host's decoders of the robot's telemetry and the vision PC's poses, and the robot's
/// decoder of the host's setpoints.
///
/// Properties, for each protocol: the decoder never panics; fed byte by byte or in chunks it
/// reports the same frames; every accepted frame re-encodes to exactly the bytes between the
/// two delimiters it was read from (so it passed its CRC and is canonical), and the one-frame
/// `decode` agrees with the stream on every segment, accepted or not; the counters add up;
/// after any garbage, one valid frame is received intact (resynchronisation); an accepted
/// frame converts to finite physical values the way the services convert it. `Accepted`
/// when any decoder accepted a frame.
pub fn serial_frames(data: &[u8]) -> Verdict {
    let scale = Lm629Scale::default();
    let robot = frame_stream(
        data,
        RobotToHost::Telemetry(RobotTelemetry {
            status: RobotStatus(RobotStatus::MOTORS_ENABLED),
            ack_seq: 7,
            encoder_left_counts: -5,
            encoder_right_counts: 1 << 20,
            ranges_0p1mm: [4000, 0, 1234, u16::MAX, 1],
        }),
        |RobotToHost::Telemetry(t)| {
            let r = ranges_message(t, 40.0);
            assert!(
                r.ranges_cm.iter().all(|x| (0.0..=40.0).contains(x)),
                "ranges out of 0..=40 cm: {:?}",
                r.ranges_cm
            );
        },
    );
    let vision = frame_stream(
        data,
        VisionPose {
            frame: 9,
            x_0p1mm: -1,
            y_0p1mm: 15_300,
            theta_0p1mrad: -31_416,
            quality: 100,
            latency_0p1ms: 125,
        },
        |p| {
            let m = pose_message(p, 1_000_000_000_000, 4_340_000);
            let theta_ok = m.theta_rad.abs() <= std::f64::consts::PI;
            assert!(
                m.x_cm.is_finite() && m.y_cm.is_finite() && theta_ok,
                "pose {m:?}"
            );
        },
    );
    let host = frame_stream(
        data,
        HostToRobot::Setpoint(WheelSetpoint {
            left: Lm629Velocity(-1),
            right: Lm629Velocity(0x3FFF_FFFF),
        }),
        |m| {
            if let HostToRobot::Setpoint(s) = m {
                let w = s.to_wheel_speeds(&scale);
                assert!(
                    w.left_cm_s.is_finite() && w.right_cm_s.is_finite(),
                    "speeds {w:?}"
                );
            }
        },
    );
    Verdict::of(robot + vision + host > 0)
}

type FrameResult<M> = Result<Decoded<M>, FrameError>;

/// The properties of [`serial_frames`] for one protocol; returns the frames accepted.
fn frame_stream<M: WireMessage + PartialEq + Debug + Copy>(
    data: &[u8],
    resync_probe: M,
    mut convert: impl FnMut(&M),
) -> usize {
    let mut dec = FrameDecoder::<M>::new();
    let mut events: Vec<FrameResult<M>> = Vec::new();
    let mut segment_start = 0;
    for (i, &b) in data.iter().enumerate() {
        let Some(r) = dec.push_byte(b) else {
            if b == DELIMITER {
                segment_start = i + 1;
            }
            continue;
        };
        if b != DELIMITER {
            assert_eq!(
                r,
                Err(FrameError::Oversize),
                "a frame ended without delimiter"
            );
            assert_eq!(i - segment_start, SERIAL_MAX_BODY_LEN, "oversize too early");
        } else {
            let segment = &data[segment_start..i];
            assert_eq!(M::decode(segment), r, "one-frame decode disagrees");
            if let Ok(f) = &r {
                let mut out = [0u8; MAX_ENCODED_LEN];
                let n = f.msg.encode(f.seq, &mut out);
                assert_eq!(&out[1..n - 1], segment, "accepted frame is not canonical");
                convert(&f.msg);
            }
            segment_start = i + 1;
        }
        events.push(r);
    }
    let ok = events.iter().filter(|r| r.is_ok()).count();
    let s = *dec.stats();
    assert_eq!(s.bytes, data.len() as u64);
    assert_eq!(s.frames_ok, ok as u64);
    assert_eq!(s.frames_ok + s.errors(), events.len() as u64);

    // The same stream in chunks of 1..=16 bytes gives the same frames and counters.
    let chunk = 1 + usize::from(data.first().copied().unwrap_or(0) % 16);
    let mut chunked = FrameDecoder::<M>::new();
    let mut again = Vec::with_capacity(events.len());
    for c in data.chunks(chunk) {
        chunked.push(c, |r| again.push(r));
    }
    assert_eq!(again, events, "chunking of {chunk} changed the frames");
    assert_eq!(chunked.stats(), dec.stats());

    // Resynchronisation: whatever came before, the next whole frame is received.
    let mut frame = [0u8; MAX_ENCODED_LEN];
    let n = resync_probe.encode(0x5A5A, &mut frame);
    let mut last = None;
    dec.push(&frame[..n], |r| last = Some(r));
    assert_eq!(
        last,
        Some(Ok(Decoded {
            seq: 0x5A5A,
            msg: resync_probe
        })),
        "no resync after the input"
    );
    ok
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
/// there, the gateway is built with [`fuzz_keys`]).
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
    let t = cfg.thesis();
    if let Err(e) = ControlCore::from_config(&cfg) {
        panic!("a valid configuration's controller is refused: {e}");
    }
    let _ = FilterCore::new(
        cfg.architecture(),
        t.command_period_s,
        t.processing_time_s,
        t.queue_capacity,
        0,
    );
    let _ = GatewayCore::new(fuzz_keys().clone(), cfg.gateway(), 0, 1);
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
/// Command Filter and the operator), and a short simulation runs. A rejected one says so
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
    for arch in [Architecture::II, Architecture::Final] {
        let generator_period_s = match arch {
            Architecture::II => f.local.period_s,
            _ => f.remote.filter.processing_time_s,
        };
        let params = FilterParams {
            generator_period_s,
            queue_capacity: f.remote.filter.queue_capacity,
        };
        let _ = CommandFilter::new(params, 0);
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
