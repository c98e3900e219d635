//! A real Yonder stack for the end-to-end benchmarks: `yonder launch --config` with a generated
//! configuration on an iceoryx2 root path and prefix of its own, started, watched through the
//! services' `health/<service>` topics and stopped with Ctrl-C (SIGINT) like an operator would;
//! plus the reader of what the stack leaves behind, the services' HdrHistogram interval logs.
//!
//! Every wait has a timeout. A stack that is dropped without [`BenchStack::stop`] is stopped
//! (SIGINT, then SIGKILL) and its directory and bus domain are removed. This module measures
//! nothing itself.

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use hdrhistogram::serialization::Deserializer;
use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
use ipc_types::{HEALTH_QOS, HealthV1, ServiceState, health_topic};
use services::bus::{Bus, BusConfig};
use services::clock::monotonic_ns;
use services::keygen::LocalKeys;
use services::link::PublicKey;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// How long the services get to report `running` after the launch.
const START_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the launcher gets to stop every service after SIGINT.
const STOP_TIMEOUT: Duration = Duration::from_secs(20);

/// A repository file as an absolute path (configurations written elsewhere name it):
/// relative to the working directory when run from the repository root (as `bench/run-all`
/// does), else relative to this crate's source.
pub fn repo_path(rel: &str) -> PathBuf {
    let here = PathBuf::from(rel);
    let p = if here.exists() {
        here
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
    };
    std::fs::canonicalize(&p).unwrap_or(p)
}

/// The `yonder` binary: `explicit`, or the one beside this `yonder-bench` (same target
/// directory and profile, which `bench/run-all` builds together).
pub fn yonder_binary(explicit: Option<&Path>) -> anyhow::Result<PathBuf> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe()
            .context("locating the yonder-bench binary")?
            .with_file_name("yonder"),
    };
    if !path.is_file() {
        bail!(
            "{}: no yonder binary; build it with the bench (`cargo build --release -p yonder \
             -p yonder-bench`, which bench/run-all does) or pass --yonder PATH",
            path.display()
        );
    }
    Ok(path)
}

/// A free UDP port on 127.0.0.1 (free when this returns; the stack binds it right after).
pub fn free_udp_port() -> anyhow::Result<u16> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").context("binding UDP 127.0.0.1:0")?;
    Ok(s.local_addr()?.port())
}

/// What to start.
#[derive(Debug, Clone)]
pub struct StackSpec {
    /// Short ASCII tag for the directory and the bus prefix.
    pub tag: String,
    /// `[stack] services`, in launch order.
    pub services: Vec<String>,
    /// `[stack] architecture`.
    pub architecture: String,
    /// `[stack] health-period-ms`.
    pub health_period_ms: u64,
    /// Make key pairs for the robot and one operator in the stack's directory (`robot.key`,
    /// `operator.key`); `@OPERATORS@` in `sections` becomes `[gateway] operators` allowing it.
    pub keys: bool,
    /// TOML appended after `[stack]` (the services' sections).
    pub sections: String,
}

/// The `stack.toml` for `spec` in `dir` on `bus`.
pub fn config_text(spec: &StackSpec, dir: &Path, bus: &BusConfig) -> String {
    let services: Vec<String> = spec.services.iter().map(|s| format!("{s:?}")).collect();
    format!(
        "[stack]\nname = \"{}\"\nroot-path = \"{}\"\nprefix = \"{}\"\narchitecture = \"{}\"\n\
         log-dir = \"{}\"\nhealth-period-ms = {}\nservices = [{}]\n\n{}",
        spec.tag,
        bus.root_path.display(),
        bus.prefix,
        spec.architecture,
        dir.join("logs").display(),
        spec.health_period_ms,
        services.join(", "),
        spec.sections
    )
}

/// `text` with `@OPERATORS@` replaced by `[gateway] operators` allowing the operator of
/// `keys` (as `bench`).
pub fn with_operator(text: &str, keys: &LocalKeys) -> String {
    text.replace(
        "@OPERATORS@",
        &format!(
            "operators = [{{ name = \"bench\", public-key = \"{}\" }}]",
            keys.operator_public
        ),
    )
}

/// One running stack. Its directory (config, key, logs, iceoryx2 root) is removed on drop.
#[derive(Debug)]
pub struct BenchStack {
    pub dir: PathBuf,
    pub bus: BusConfig,
    /// The robot's public key, when the spec asked for keys.
    pub robot_public: Option<PublicKey>,
    services: Vec<String>,
    launcher: Option<Child>,
    launcher_log: PathBuf,
}

impl BenchStack {
    /// Writes the configuration, launches the stack and waits until every service reports
    /// `running` on its health topic.
    pub fn start(yonder: &Path, spec: &StackSpec) -> anyhow::Result<Self> {
        static N: AtomicU64 = AtomicU64::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let dir = std::env::temp_dir().join(format!(
            "yonder-bench-{}-{pid}-{n}-{}",
            spec.tag,
            monotonic_ns()
        ));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let bus = BusConfig {
            root_path: dir.join("iox"),
            prefix: format!("yb{pid}x{n}{}", spec.tag),
        };
        bus.validate()
            .with_context(|| format!("stack tag {:?}", spec.tag))?;
        let config = dir.join("stack.toml");
        let launcher_log = dir.join("launch.log");
        let mut me = Self {
            dir: dir.clone(),
            bus: bus.clone(),
            services: spec.services.clone(),
            robot_public: None,
            launcher: None,
            launcher_log: launcher_log.clone(),
        };
        let mut text = config_text(spec, &dir, &bus);
        if spec.keys {
            let keys = LocalKeys::create(&dir)?;
            text = with_operator(&text, &keys);
            me.robot_public = Some(keys.robot_public);
        }
        std::fs::write(&config, text).with_context(|| format!("writing {}", config.display()))?;
        let log = std::fs::File::create(&launcher_log)
            .with_context(|| format!("creating {}", launcher_log.display()))?;
        let child = Command::new(yonder)
            .args(["launch", "--config"])
            .arg(&config)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {} launch", yonder.display()))?;
        me.launcher = Some(child);
        me.wait_running()?;
        Ok(me)
    }

    /// The stack's configuration file (for `yonder stats --config`).
    pub fn config_path(&self) -> PathBuf {
        self.dir.join("stack.toml")
    }

    /// The process id of `yonder launch`, while it runs.
    pub fn launcher_pid(&self) -> Option<u32> {
        self.launcher.as_ref().map(Child::id)
    }

    /// The launcher's output so far (its own lines and every service's).
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.launcher_log).unwrap_or_default()
    }

    /// The last 30 lines of the launcher's output, without backtrace frames.
    fn log_tail(&self) -> String {
        let log = self.log();
        let lines: Vec<&str> = log.lines().filter(|l| !is_backtrace_frame(l)).collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    }

    fn wait_running(&mut self) -> anyhow::Result<()> {
        let bus = Bus::open(&format!("bench-start-{}", std::process::id()), &self.bus)
            .context("opening the stack's bus")?;
        let mut subs = Vec::new();
        for s in &self.services {
            subs.push(bus.subscriber::<HealthV1>(&health_topic(s), HEALTH_QOS)?);
        }
        let mut states: Vec<Option<ServiceState>> = vec![None; subs.len()];
        let t0 = Instant::now();
        loop {
            for (state, sub) in states.iter_mut().zip(subs.iter_mut()) {
                if let Some(h) = sub.latest(monotonic_ns()) {
                    *state = h.state();
                }
            }
            if states.iter().all(|s| *s == Some(ServiceState::Running)) {
                return Ok(());
            }
            if let Some(c) = self.launcher.as_mut()
                && let Some(status) = c.try_wait()?
            {
                bail!(
                    "the stack's launcher exited with {status} during start-up:\n{}",
                    self.log_tail()
                );
            }
            if t0.elapsed() > START_TIMEOUT {
                let listed: Vec<String> = self
                    .services
                    .iter()
                    .zip(&states)
                    .map(|(n, s)| format!("{n}: {s:?}"))
                    .collect();
                bail!(
                    "the stack did not report running within {START_TIMEOUT:?} ({}):\n{}",
                    listed.join(", "),
                    self.log_tail()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Ctrl-C to the launcher; waits for every service to stop (each writes its histogram
    /// log then: read them with [`BenchStack::histograms`] before the stack is dropped).
    /// Returns the launcher's output.
    pub fn stop(&mut self) -> anyhow::Result<String> {
        let status = self.stop_launcher()?;
        let out = self.log();
        if !status.success() {
            bail!(
                "the stack's launcher exited with {status} after Ctrl-C:\n{}",
                self.log_tail()
            );
        }
        Ok(out)
    }

    fn stop_launcher(&mut self) -> anyhow::Result<std::process::ExitStatus> {
        let Some(mut child) = self.launcher.take() else {
            bail!("the stack was already stopped");
        };
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill on our own child, which has not been reaped (we hold its Child).
            unsafe { libc::kill(pid, libc::SIGINT) };
        }
        let t0 = Instant::now();
        loop {
            if let Some(status) = child.try_wait()? {
                return Ok(status);
            }
            if t0.elapsed() > STOP_TIMEOUT {
                let _ = child.kill();
                let _ = child.wait();
                bail!(
                    "the stack did not stop within {STOP_TIMEOUT:?} of Ctrl-C; killed:\n{}",
                    self.log_tail()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Every histogram that `service` wrote to its logs (one file per process: a restarted
    /// service wrote several), merged by tag. After [`BenchStack::stop`].
    pub fn histograms(&self, service: &str) -> anyhow::Result<Vec<(String, Histogram<u64>)>> {
        histograms_in(&self.dir.join("logs"), service)
    }
}

/// [`BenchStack::histograms`] of the logs in `logs`.
pub fn histograms_in(logs: &Path, service: &str) -> anyhow::Result<Vec<(String, Histogram<u64>)>> {
    let mut merged: Vec<(String, Histogram<u64>)> = Vec::new();
    let entries = std::fs::read_dir(logs).with_context(|| format!("reading {}", logs.display()))?;
    for e in entries {
        let path = e?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let Some(rest) = name.strip_prefix(service).and_then(|r| r.strip_prefix('-')) else {
            continue;
        };
        if !rest.ends_with(".hlog") || !rest[..rest.len() - 5].bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let text = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        for (tag, h) in parse_hlog(&text).with_context(|| path.display().to_string())? {
            match merged.iter_mut().find(|(t, _)| *t == tag) {
                Some((_, m)) => m.add(&h).map_err(|e| anyhow::anyhow!("{tag}: {e:?}"))?,
                None => merged.push((tag, h)),
            }
        }
    }
    Ok(merged)
}

impl Drop for BenchStack {
    fn drop(&mut self) {
        if self.launcher.is_some() {
            let _ = self.stop_launcher();
        }
        // What a clean stop leaves (the node-id segment) or a killed one (stale files).
        let _ = self.bus.remove_domain();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The real-time settings `service` reported applying (its start-up line `{service}: stack …;
/// {settings}`) in the launcher's output.
pub fn applied_rt(log: &str, service: &str) -> Option<String> {
    let marker = format!("{service}: stack ");
    log.lines()
        .rev()
        .filter_map(|l| l.split_once(&marker).map(|(_, rest)| rest))
        .filter_map(|rest| rest.split_once("; ").map(|(_, rt)| rt.trim().to_string()))
        .next()
}

/// A line of a Rust backtrace (`  12: name` or `at file:line`), possibly behind a service's
/// prefix.
pub fn is_backtrace_frame(line: &str) -> bool {
    let t = line
        .rsplit_once("| ")
        .map_or(line, |(_, rest)| rest)
        .trim_start();
    t.starts_with("at ")
        || t.split_once(": ")
            .is_some_and(|(n, _)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}

/// The tagged histograms of an HdrHistogram interval log (as `services::health` writes it).
pub fn parse_hlog(text: &[u8]) -> anyhow::Result<Vec<(String, Histogram<u64>)>> {
    let mut out = Vec::new();
    for entry in IntervalLogIterator::new(text) {
        match entry {
            Ok(LogEntry::Interval(ih)) => {
                let tag = ih.tag().map(|t| t.as_str().to_owned()).unwrap_or_default();
                let bytes = base64_decode(ih.encoded_histogram())
                    .with_context(|| format!("histogram {tag:?}"))?;
                let h: Histogram<u64> = Deserializer::new()
                    .deserialize(&mut &bytes[..])
                    .map_err(|e| anyhow::anyhow!("histogram {tag:?}: {e:?}"))?;
                out.push((tag, h));
            }
            Ok(_) => {}
            Err(e) => bail!("malformed interval log: {e:?}"),
        }
    }
    Ok(out)
}

/// Standard base64 (RFC 4648 alphabet, `=` padding optional), as the interval log encodes
/// histograms.
pub fn base64_decode(s: &str) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3 + 3);
    let (mut acc, mut bits) = (0u32, 0u32);
    let body = s.trim_end_matches('=');
    if s.len() - body.len() > 2 {
        bail!("base64: more than two padding characters");
    }
    for (i, c) in body.bytes().enumerate() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => bail!(
                "base64: character {i} ({:?}) is not in the alphabet",
                c as char
            ),
        };
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    if bits >= 6 {
        bail!("base64: {} characters cannot end a quantum", body.len());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn applied_rt_is_the_last_start_up_line_of_the_service() {
        let log = "[launch] starting control\n\
            [control] control: stack e2e architecture final on /tmp/iox (prefix yb); policy fifo/80, cpus [1]\n\
            [plant-sim] plant-sim: stack e2e architecture final on /tmp/iox (prefix yb); policy other/0\n\
            [control] control: stack e2e architecture final on /tmp/iox (prefix yb); policy other/0; warning: EPERM\n";
        assert_eq!(
            applied_rt(log, "control").as_deref(),
            Some("policy other/0; warning: EPERM")
        );
        assert_eq!(
            applied_rt(log, "plant-sim").as_deref(),
            Some("policy other/0")
        );
        assert_eq!(applied_rt(log, "gateway"), None);
    }

    #[test]
    fn base64_decodes_rfc4648_vectors() {
        for (enc, dec) in [
            ("", ""),
            ("Zg==", "f"),
            ("Zm8=", "fo"),
            ("Zm9v", "foo"),
            ("Zm9vYg==", "foob"),
            ("Zm9vYmE=", "fooba"),
            ("Zm9vYmFy", "foobar"),
            ("Zm9vYmE", "fooba"),
        ] {
            assert_eq!(base64_decode(enc).unwrap(), dec.as_bytes(), "{enc}");
        }
        assert_eq!(base64_decode("+/8=").unwrap(), [0xfb, 0xff]);
        let e = base64_decode("Zm9v!").unwrap_err().to_string();
        assert!(e.contains("character 4"), "{e}");
        assert!(base64_decode("Z").is_err(), "one character is no byte");
        assert!(base64_decode("Zg===").is_err());
    }

    #[test]
    fn hlog_written_like_the_services_reads_back_by_tag() {
        use hdrhistogram::serialization::V2DeflateSerializer;
        use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
        let mut a = services::health::new_histogram();
        let mut b = services::health::new_histogram();
        for v in 1..=1000u64 {
            a.record(v * 1000).unwrap();
        }
        b.record(42).unwrap();
        let mut text = Vec::new();
        {
            let mut ser = V2DeflateSerializer::new();
            let mut log = IntervalLogWriterBuilder::new()
                .add_comment("yonder service=control pid=1 unit=ns")
                .with_start_time(std::time::SystemTime::now())
                .begin_log_with(&mut text, &mut ser)
                .unwrap();
            for (tag, h) in [("loop:control:compute", &a), ("vision/pose:latency", &b)] {
                log.write_histogram(
                    h,
                    Duration::from_secs(0),
                    Duration::from_secs(5),
                    Tag::new(tag),
                )
                .unwrap();
            }
        }
        let got = parse_hlog(&text).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, "loop:control:compute");
        assert_eq!(got[0].1.len(), 1000);
        assert_eq!(got[0].1.value_at_quantile(0.5), a.value_at_quantile(0.5));
        assert_eq!(
            (got[1].0.as_str(), got[1].1.max()),
            ("vision/pose:latency", 42)
        );
    }

    #[test]
    fn histograms_merge_every_process_of_a_service_and_ignore_others() {
        use hdrhistogram::serialization::V2DeflateSerializer;
        use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
        let dir = std::env::temp_dir().join(format!("yonder-bench-hlog-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("logs")).unwrap();
        let write = |name: &str, value: u64| {
            let mut h = services::health::new_histogram();
            h.record(value).unwrap();
            let mut text = Vec::new();
            {
                let mut ser = V2DeflateSerializer::new();
                let mut log = IntervalLogWriterBuilder::new()
                    .with_start_time(std::time::SystemTime::now())
                    .begin_log_with(&mut text, &mut ser)
                    .unwrap();
                log.write_histogram(
                    &h,
                    Duration::ZERO,
                    Duration::from_secs(1),
                    Tag::new("loop:control:compute"),
                )
                .unwrap();
            }
            std::fs::write(dir.join("logs").join(name), text).unwrap();
        };
        write("control-100.hlog", 10);
        write("control-200.hlog", 20);
        write("control-feed-300.hlog", 99);
        write("plant-sim-400.hlog", 99);
        let got = histograms_in(&dir.join("logs"), "control").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].1.len(), 2);
        assert_eq!((got[0].1.min(), got[0].1.max()), (10, 20));
    }

    #[test]
    fn config_text_names_bus_services_and_sections() {
        let spec = StackSpec {
            tag: "e2e".into(),
            services: vec!["plant-sim".into(), "gateway".into()],
            architecture: "final".into(),
            health_period_ms: 100,
            keys: false,
            sections: "[gateway]\nlisten = \"127.0.0.1:1\"\n".into(),
        };
        let bus = BusConfig {
            root_path: PathBuf::from("/tmp/x/iox"),
            prefix: "yb1".into(),
        };
        let text = config_text(&spec, Path::new("/tmp/x"), &bus);
        assert!(text.contains("root-path = \"/tmp/x/iox\""), "{text}");
        assert!(
            text.contains("services = [\"plant-sim\", \"gateway\"]"),
            "{text}"
        );
        assert!(text.contains("health-period-ms = 100"), "{text}");
        assert!(
            text.ends_with("[gateway]\nlisten = \"127.0.0.1:1\"\n"),
            "{text}"
        );
        assert!(text.contains("log-dir = \"/tmp/x/logs\""), "{text}");
    }
}
