//! The operator PC's configuration file (`config/operator.toml`): where the gateway is, this
//! operator's key and the robot's public key, the scenario that names the maps, the operator
//! and the local site's parameters, and how to drive (the scenario's operator, or the
//! keyboard).
//!
//! [`OperatorConfig::load`] and [`OperatorConfig::load_keys`] are what the operator runs and
//! what `yonder config check` runs: "valid" means the operator will accept it.

use crate::link::keys::{self, Psk, PublicKey, SecretKey};
use anyhow::Context;
use rt_config::link::{ClockSyncParams, LinkParams, Validate as _};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use teleop::sim::Architecture;
use teleop::validate::{Violations, join};

/// Who drives the virtual robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Input {
    /// The scenario's operator (script, sine or waypoint).
    Scenario,
    /// A person at the keyboard: arrow keys and space.
    Keyboard,
}

/// `[operator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OperatorSection {
    /// The robot PC's gateway (`[gateway] listen` there, or the link emulator in front of it).
    pub gateway: String,
    /// Local address to send from (default any address, any port).
    #[serde(default = "default_bind")]
    pub bind: String,
    /// This operator's private key (`yonder keygen --out operator.key`, mode 0600). Its public
    /// key must be on the robot's `[gateway] operators` list.
    pub key_file: PathBuf,
    /// The robot's public key (64 hex digits; `yonder keygen` printed it on the robot PC): the
    /// operator talks to nothing else.
    pub robot_public_key: String,
    /// The optional pre-shared key, the same as the robot's `[gateway] psk-file`.
    #[serde(default)]
    pub psk_file: Option<PathBuf>,
    /// The scenario: maps, operator, local-site parameters, run length.
    pub scenario: PathBuf,
    /// The architecture the robot PC runs (it decides the estimator and the supervisor here).
    #[serde(default = "default_architecture")]
    pub architecture: String,
    #[serde(default = "default_input")]
    pub input: Input,
    /// Stop issuing after this long (s; default: the scenario's duration).
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// After the last command, wait this long for the robot's feedback (s).
    #[serde(default = "default_drain")]
    pub drain_s: f64,
    /// Clock-sync pings to the gateway (ms).
    #[serde(default = "default_ping")]
    pub ping_period_ms: u64,
    /// No datagram from the gateway for this long: the link is shown down, a new handshake
    /// starts, and before the first session the operator says what is wrong (ms).
    #[serde(default = "default_timeout")]
    pub link_timeout_ms: u64,
    /// Print the live status line on stderr.
    #[serde(default = "default_true")]
    pub status: bool,
    /// Write the run report, the time series and the plots here.
    #[serde(default)]
    pub out_dir: Option<PathBuf>,
    /// Serve the browser console on this address:port (`--web` overrides it). Loopback is
    /// the safe choice; any other address needs the token printed at start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub web: Option<String>,
    /// Record the operator's site into this MCAP file (`--record` overrides it; an existing
    /// file is never overwritten: `run.1.mcap`, … instead). `docs/recording.md`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
    /// Serve the recording's channels live to Foxglove on this address:port (`--foxglove`
    /// overrides it). Loopback unless `foxglove-public = true`: the view has no access
    /// control, so anyone who reaches it sees the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foxglove: Option<String>,
    /// Allow `foxglove` on an address other than loopback.
    #[serde(default)]
    pub foxglove_public: bool,
    #[serde(default)]
    pub link: LinkParams,
    #[serde(default)]
    pub clock: ClockSyncParams,
}

fn default_bind() -> String {
    "0.0.0.0:0".into()
}
fn default_architecture() -> String {
    "final".into()
}
fn default_input() -> Input {
    Input::Scenario
}
fn default_drain() -> f64 {
    3.0
}
fn default_ping() -> u64 {
    500
}
fn default_timeout() -> u64 {
    1000
}
fn default_true() -> bool {
    true
}

/// The file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OperatorFile {
    pub operator: OperatorSection,
}

/// A validated operator configuration, paths resolved against the file.
#[derive(Debug, Clone)]
pub struct OperatorConfig {
    pub section: OperatorSection,
    pub gateway: SocketAddr,
    pub bind: SocketAddr,
    pub architecture: Architecture,
    /// Where the browser console listens, if anywhere.
    pub web: Option<SocketAddr>,
    /// Where the live Foxglove view listens, if anywhere (loopback, or allowed elsewhere).
    pub foxglove: Option<SocketAddr>,
    pub robot_key: PublicKey,
    /// The file it was read from.
    pub source: PathBuf,
}

/// Why the Foxglove view may not listen on `addr`, if it may not: anywhere but loopback
/// needs `public` (the view has no access control).
pub fn foxglove_refusal(addr: SocketAddr, public: bool) -> Option<String> {
    (!addr.ip().is_loopback() && !public).then(|| {
        format!(
            "{addr} is not a loopback address and the Foxglove view has no access control: \
             anyone who reaches it sees the run. Listen on 127.0.0.1 and reach it through \
             `ssh -L`, or allow it with foxglove-public = true (--foxglove-public)"
        )
    })
}

/// The largest operator config read (bytes).
pub const CONFIG_MAX_LEN: u64 = 1 << 20;

impl OperatorConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = rt_config::files::read_text(
            path,
            "operator configuration",
            rt_config::files::MAX_CONFIG_BYTES,
        )?;
        Self::parse(path, &text)
    }

    /// This operator's private key and the pre-shared key, with the checks of the key files
    /// (regular file, size, mode 0600, 64 hex digits).
    pub fn load_keys(&self) -> anyhow::Result<(SecretKey, Option<Psk>)> {
        let s = &self.section;
        let secret = keys::load_secret_key(&s.key_file)
            .with_context(|| format!("[operator] key-file = {}", s.key_file.display()))?;
        let psk = s
            .psk_file
            .as_deref()
            .map(|p| {
                keys::load_psk(p).with_context(|| format!("[operator] psk-file = {}", p.display()))
            })
            .transpose()?;
        Ok((secret, psk))
    }

    pub fn parse(path: &Path, text: &str) -> anyhow::Result<Self> {
        let file: OperatorFile = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        let mut s = file.operator;
        let base = path.parent().unwrap_or(Path::new("."));
        s.key_file = base.join(&s.key_file);
        s.psk_file = s.psk_file.map(|p| base.join(p));
        s.scenario = base.join(&s.scenario);
        s.out_dir = s.out_dir.map(|d| base.join(d));
        s.record = s.record.map(|d| base.join(d));
        let mut v = Violations::new();
        let p = "operator";
        let gateway = s.gateway.parse::<SocketAddr>();
        match &gateway {
            Err(_) => v.push(
                join(p, "gateway"),
                format!("{:?}", s.gateway),
                "must be an address:port such as 192.0.2.10:7700",
            ),
            Ok(g) if g.port() == 0 || g.ip().is_unspecified() => v.push(
                join(p, "gateway"),
                format!("{:?}", s.gateway),
                "must name the robot's gateway: a real address and the port of its \
                 [gateway] listen (0 is no port, 0.0.0.0 and :: are no address)",
            ),
            Ok(_) => {}
        }
        let bind = s.bind.parse::<SocketAddr>();
        if bind.is_err() {
            v.push(
                join(p, "bind"),
                format!("{:?}", s.bind),
                "must be an address:port such as 0.0.0.0:0",
            );
        }
        let web = match &s.web {
            None => Ok(None),
            Some(w) => w.parse::<SocketAddr>().map(Some),
        };
        if web.is_err() {
            v.push(
                join(p, "web"),
                format!("{:?}", s.web.as_deref().unwrap_or_default()),
                "must be an address:port such as 127.0.0.1:8080",
            );
        }
        let foxglove = match &s.foxglove {
            None => Ok(None),
            Some(w) => w.parse::<SocketAddr>().map(Some),
        };
        match &foxglove {
            Err(_) => v.push(
                join(p, "foxglove"),
                format!("{:?}", s.foxglove.as_deref().unwrap_or_default()),
                "must be an address:port such as 127.0.0.1:8765",
            ),
            Ok(Some(a)) => {
                if let Some(why) = foxglove_refusal(*a, s.foxglove_public) {
                    v.push(join(p, "foxglove"), format!("{a:?}"), why);
                }
            }
            Ok(None) => {}
        }
        if let Some(r) = s.record.as_ref().filter(|r| r.is_dir()) {
            v.push(
                join(p, "record"),
                format!("{:?}", r.display().to_string()),
                "is a directory: name a file such as \"operator.mcap\"",
            );
        }
        if let (Ok(g), Ok(b)) = (&gateway, &bind)
            && g.is_ipv4() != b.is_ipv4()
        {
            v.push(
                join(p, "bind"),
                format!("{:?}", s.bind),
                format!(
                    "is an IPv{} address but the gateway {} is IPv{}: a socket of one family \
                     cannot reach the other; use bind = {:?}",
                    if b.is_ipv4() { 4 } else { 6 },
                    g,
                    if g.is_ipv4() { 4 } else { 6 },
                    if g.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }
                ),
            );
        }
        let robot_key = PublicKey::parse(&s.robot_public_key);
        if let Err(e) = &robot_key {
            v.push(
                join(p, "robot-public-key"),
                format!("{:?}", s.robot_public_key),
                format!("{e}: paste the public key `yonder keygen` printed on the robot PC"),
            );
        }
        let architecture = s.architecture.parse::<Architecture>();
        if let Err(e) = &architecture {
            v.push(
                join(p, "architecture"),
                format!("{:?}", s.architecture),
                e.to_string(),
            );
        }
        if let Some(d) = s.duration_s {
            v.range(p, "duration-s", d, 0.1, 86_400.0);
        }
        v.range(p, "drain-s", s.drain_s, 0.0, 600.0);
        v.range_int(
            p,
            "ping-period-ms",
            i64::try_from(s.ping_period_ms).unwrap_or(i64::MAX),
            10,
            60_000,
        );
        v.range_int(
            p,
            "link-timeout-ms",
            i64::try_from(s.link_timeout_ms).unwrap_or(i64::MAX),
            50,
            600_000,
        );
        s.link.validate(&join(p, "link"), &mut v);
        s.clock.validate(&join(p, "clock"), &mut v);
        match (gateway, bind, architecture, web, foxglove, robot_key) {
            (Ok(gateway), Ok(bind), Ok(architecture), Ok(web), Ok(foxglove), Ok(robot_key))
                if v.is_empty() =>
            {
                Ok(Self {
                    section: s,
                    gateway,
                    bind,
                    architecture,
                    web,
                    foxglove,
                    robot_key,
                    source: path.to_path_buf(),
                })
            }
            _ => Err(anyhow::anyhow!("{}:\n{v}", path.display())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_operator_config_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/operator.toml");
        let c = OperatorConfig::load(&path).unwrap();
        assert_eq!(c.architecture, Architecture::Final);
        assert!(c.section.scenario.ends_with("scenarios/thesis-sim.toml"));
    }

    #[test]
    fn bad_values_name_the_field_and_the_rule() {
        let e = OperatorConfig::parse(
            Path::new("op.toml"),
            "[operator]\ngateway = \"nowhere\"\nkey-file = \"k\"\nrobot-public-key = \"00\"\nscenario = \"s.toml\"\narchitecture = \"IV+\"\ndrain-s = -1.0\nweb = \"localhost\"\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("op.toml"), "{e}");
        assert!(
            e.contains("operator.gateway = \"nowhere\": must be an address:port"),
            "{e}"
        );
        assert!(e.contains("operator.architecture"), "{e}");
        assert!(
            e.contains("operator.web = \"localhost\": must be an address:port"),
            "{e}"
        );
        assert!(
            e.contains("operator.drain-s = -1: must be between 0 and 600"),
            "{e}"
        );
        assert!(
            e.contains("operator.robot-public-key = \"00\": holds 2 characters"),
            "{e}"
        );
        let e = OperatorConfig::parse(Path::new("op.toml"), "[operator]\ngatway = \"x\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gatway"), "{e}");
    }

    const KEY: &str = "8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a";

    fn with(gateway: &str, bind: &str) -> String {
        match OperatorConfig::parse(
            Path::new("op.toml"),
            &format!(
                "[operator]\ngateway = \"{gateway}\"\nbind = \"{bind}\"\nkey-file = \"k\"\n\
                 robot-public-key = \"{KEY}\"\nscenario = \"s.toml\"\n"
            ),
        ) {
            Ok(_) => String::new(),
            Err(e) => e.to_string(),
        }
    }

    /// Finding 5 of issue 12, the part a config can say before anything is sent: port 0, no
    /// address, and an IPv6 gateway with an IPv4 bind are refused with what to do.
    #[test]
    fn a_gateway_the_operator_cannot_reach_is_refused_at_load() {
        assert_eq!(with("192.0.2.10:7700", "0.0.0.0:0"), "");
        assert_eq!(with("[2001:db8::1]:7700", "[::]:0"), "");
        let e = with("127.0.0.1:0", "0.0.0.0:0");
        assert!(
            e.contains("operator.gateway = \"127.0.0.1:0\": must name the robot's gateway"),
            "{e}"
        );
        let e = with("0.0.0.0:7700", "0.0.0.0:0");
        assert!(e.contains("operator.gateway"), "{e}");
        let e = with("[::1]:7700", "0.0.0.0:0");
        assert!(
            e.contains("operator.bind = \"0.0.0.0:0\": is an IPv4 address but the gateway [::1]:7700 is IPv6"),
            "{e}"
        );
        assert!(e.contains("bind = \"[::]:0\""), "{e}");
    }

    #[test]
    fn the_config_file_itself_must_be_a_regular_file() {
        let e = OperatorConfig::load(Path::new("/dev/zero")).unwrap_err();
        assert!(format!("{e:#}").contains("character device"), "{e:#}");
        let e = OperatorConfig::load(Path::new("/")).unwrap_err();
        assert!(format!("{e:#}").contains("is a directory"), "{e:#}");
    }
}
