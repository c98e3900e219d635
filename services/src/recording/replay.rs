//! `yonder replay FILE --config CFG`: publishes a recording's bus topics onto the bus `CFG`
//! names, in recorded order, at the recorded pace (`--speed 1`, or any factor) or as fast as
//! possible (`--speed max`).
//!
//! Before anything is published every message is decoded (a damaged one is an error naming
//! the message and field: nothing reaches the bus from a file that does not read back), and a
//! publisher is created on every topic to be replayed: a topic that already has its publisher
//! (a running stack's service) refuses the second one, and the replay stops with the topic
//! named, having published nothing. Replay onto an isolated bus (another prefix), or replay
//! only the topics the running stack does not publish (`--topics operator/command` into a
//! stack without a gateway).
//!
//! Time: every robot-clock stamp in a message is moved by the same amount as its log time, so
//! ages and timeouts keep their recorded meaning (`codec::BusJson::shift_stamps`). Epochs: a
//! controller numbers its epochs from its own start time, so recorded `operator/command`
//! epochs mean nothing to another controller. With `--epochs live` (the default) each command
//! is sent in the epoch the live controller announces on `robot/wheel_cmd`, as an operator
//! would after its re-synchronisation; `--epochs recorded` sends them unchanged.
//!
//! This module must never create a topic it does not replay, nor subscribe to anything but
//! `robot/wheel_cmd` (for `--epochs live`).

use super::codec::BusJson;
use super::reader::{ReadMessage, read_file};
use crate::bus::{Bus, PortError, Pub, Sub};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::shutdown::Shutdown;
use crate::stack::bus_config;
use anyhow::Context;
use ipc_types::*;
use rt_config::StackConfig;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// How fast to replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// Recorded time divided by this factor (1 = real time).
    Factor(f64),
    /// No waiting between messages.
    Max,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "max" {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && (0.01..=1000.0).contains(&f) => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "--speed {s}: must be max or a factor between 0.01 and 1000"
            )),
        }
    }
}

/// How operator commands get their epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Epochs {
    /// The epoch the live controller announces on `robot/wheel_cmd`.
    Live,
    /// As recorded.
    Recorded,
}

/// `yonder replay` arguments.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording (`yonder record`'s MCAP file).
    pub file: PathBuf,
    /// The stack configuration whose bus to publish on.
    #[arg(long)]
    pub config: PathBuf,
    /// `1` (recorded pace), another factor (`2` = twice as fast), or `max`.
    #[arg(long, default_value = "1")]
    pub speed: Speed,
    /// Replay only these topics, comma-separated (default: every bus topic in the file).
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// Epochs of `operator/command`: `live` (the running controller's) or `recorded`.
    #[arg(long, value_enum, default_value = "live")]
    pub epochs: Epochs,
    /// Time between creating the publishers and the first message (ms), for observers (a
    /// recorder, `yonder stats`, a Foxglove view) to find the topics.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(0..=60_000))]
    pub lead_ms: u64,
    /// Before the lead, wait (at most 60 s) until every replayed topic has this many
    /// subscribers: a recorder or a viewer that must see the first message.
    #[arg(long, default_value_t = 0)]
    pub wait_subscribers: usize,
}

/// One decoded message, ready to publish. A whole recording is decoded before the first
/// publish, so the rare large messages (health, link state) are boxed.
#[derive(Debug, Clone)]
enum Decoded {
    Pose(VisionPoseV1),
    Ranges(RobotRangesV1),
    Wheel(WheelCmdV2),
    Operator(OperatorCommandV2),
    Filter(FilterCommandV2),
    Feedback(RemoteFeedbackV2),
    Health(Box<HealthV1>),
    Link(Box<LinkStateV2>),
}

fn decode_as<T: BusJson>(m: &ReadMessage, wrap: fn(T) -> Decoded) -> anyhow::Result<Decoded> {
    anyhow::ensure!(
        m.schema_name == T::SCHEMA_NAME,
        "topic {}: recorded with schema {:?}, this build replays {} as {}",
        m.topic,
        m.schema_name,
        m.topic,
        T::SCHEMA_NAME
    );
    Ok(wrap(
        T::from_json_bytes(&m.data).map_err(|e| anyhow::anyhow!("topic {}: {e}", m.topic))?,
    ))
}

/// The bus message in `m`, or `None` for a channel that is not a bus topic (a view).
fn decode(m: &ReadMessage) -> anyhow::Result<Option<Decoded>> {
    let t = m.topic.as_str();
    Ok(Some(match t {
        VISION_POSE | SIM_TRUTH => decode_as(m, Decoded::Pose)?,
        ROBOT_RANGES => decode_as(m, Decoded::Ranges)?,
        ROBOT_WHEEL_CMD => decode_as(m, Decoded::Wheel)?,
        OPERATOR_COMMAND => decode_as(m, Decoded::Operator)?,
        FILTER_COMMAND => decode_as(m, Decoded::Filter)?,
        REMOTE_FEEDBACK => decode_as(m, Decoded::Feedback)?,
        LINK_STATE => decode_as(m, |l: LinkStateV2| Decoded::Link(Box::new(l)))?,
        h if h.starts_with(HEALTH_PREFIX) && !h.starts_with('/') => {
            decode_as(m, |h: HealthV1| Decoded::Health(Box::new(h)))?
        }
        _ => return Ok(None),
    }))
}

/// A publisher of one replayed topic.
enum AnyPub {
    Pose(Pub<VisionPoseV1>),
    Ranges(Pub<RobotRangesV1>),
    Wheel(Pub<WheelCmdV2>),
    Operator(Pub<OperatorCommandV2>),
    Filter(Pub<FilterCommandV2>),
    Feedback(Pub<RemoteFeedbackV2>),
    Health(Pub<HealthV1>),
    Link(Pub<LinkStateV2>),
}

fn refuse(topic: &str, bus: &Bus, e: PortError) -> anyhow::Error {
    match e {
        PortError::CreatePublisher { .. } => anyhow::anyhow!(
            "replay: topic {topic} already has its publisher on bus {} at {}: a running stack \
             publishes it. Nothing was published. Replay onto an isolated bus (a config with \
             another prefix), or leave the topic out (--topics)",
            bus.config().prefix,
            bus.config().root_path.display()
        ),
        other => anyhow::Error::new(other).context(format!("replay: topic {topic}")),
    }
}

fn publisher_for(bus: &Bus, topic: &str, sample: &Decoded) -> anyhow::Result<AnyPub> {
    let e = |err| refuse(topic, bus, err);
    Ok(match sample {
        Decoded::Pose(_) => AnyPub::Pose(bus.publisher(topic, VISION_POSE_QOS).map_err(e)?),
        Decoded::Ranges(_) => AnyPub::Ranges(bus.publisher(topic, ROBOT_RANGES_QOS).map_err(e)?),
        Decoded::Wheel(_) => AnyPub::Wheel(bus.publisher(topic, ROBOT_WHEEL_CMD_QOS).map_err(e)?),
        Decoded::Operator(_) => {
            AnyPub::Operator(bus.publisher(topic, OPERATOR_COMMAND_QOS).map_err(e)?)
        }
        Decoded::Filter(_) => AnyPub::Filter(bus.publisher(topic, FILTER_COMMAND_QOS).map_err(e)?),
        Decoded::Feedback(_) => {
            AnyPub::Feedback(bus.publisher(topic, REMOTE_FEEDBACK_QOS).map_err(e)?)
        }
        Decoded::Health(_) => AnyPub::Health(bus.publisher(topic, HEALTH_QOS).map_err(e)?),
        Decoded::Link(_) => AnyPub::Link(bus.publisher(topic, LINK_STATE_QOS).map_err(e)?),
    })
}

fn send<T: BusJson>(p: &mut Pub<T>, mut m: T, delta_ns: i64) -> bool {
    m.shift_stamps(delta_ns);
    let origin = stamp_i64(m.header().origin_ns);
    p.publish(m, origin).is_ok()
}

impl AnyPub {
    fn subscribers(&self) -> usize {
        match self {
            AnyPub::Pose(p) => p.subscriber_count(),
            AnyPub::Ranges(p) => p.subscriber_count(),
            AnyPub::Wheel(p) => p.subscriber_count(),
            AnyPub::Operator(p) => p.subscriber_count(),
            AnyPub::Filter(p) => p.subscriber_count(),
            AnyPub::Feedback(p) => p.subscriber_count(),
            AnyPub::Health(p) => p.subscriber_count(),
            AnyPub::Link(p) => p.subscriber_count(),
        }
    }
}

/// Waits until every topic has `n` subscribers; an error naming those without, after 60 s.
fn wait_for_subscribers(
    pubs: &[AnyPub],
    topics: &[String],
    n: usize,
    shutdown: &Shutdown,
) -> anyhow::Result<()> {
    let deadline = monotonic_ns() + 60_000_000_000;
    loop {
        let short: Vec<&str> = pubs
            .iter()
            .zip(topics)
            .filter(|(p, _)| p.subscribers() < n)
            .map(|(_, t)| t.as_str())
            .collect();
        if short.is_empty() || shutdown.is_requested() {
            return Ok(());
        }
        anyhow::ensure!(
            monotonic_ns() < deadline,
            "replay: --wait-subscribers {n}: after 60 s these topics have fewer: {}",
            short.join(", ")
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// What a replay did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReplaySummary {
    /// Messages published per topic.
    pub published: BTreeMap<String, u64>,
    /// Publishes that failed.
    pub errors: u64,
    /// Operator commands whose epoch was replaced by the live controller's.
    pub epochs_rebased: u64,
    /// The file ended in a torn chunk (a killed recorder): why reading stopped.
    pub torn: Option<String>,
}

/// `yonder replay`.
pub fn run(args: &ReplayArgs) -> anyhow::Result<ReplaySummary> {
    let cfg = StackConfig::load(&args.config)?;
    let read = read_file(&args.file)?;
    if let Some(why) = &read.torn {
        tracing::warn!(
            "{}: the recording ends early ({why}); replaying the {} messages before it",
            args.file.display(),
            read.messages.len()
        );
    }
    let known = rt_config::config::known_topics();
    for t in &args.topics {
        anyhow::ensure!(
            known.contains(t),
            "replay: --topics {t}: not a bus topic; expected one of {}",
            known.join(", ")
        );
    }
    // Decode everything first: nothing reaches the bus from a file that does not read back.
    let mut plan: Vec<(usize, u64, Decoded)> = Vec::new();
    let mut topic_names: Vec<String> = Vec::new();
    for (k, m) in read.messages.iter().enumerate() {
        if !args.topics.is_empty() && !args.topics.contains(&m.topic) {
            continue;
        }
        let Some(d) = decode(m).with_context(|| {
            format!(
                "replay: {}: message {k} (log time {} ns)",
                args.file.display(),
                m.log_ns
            )
        })?
        else {
            continue;
        };
        let idx = match topic_names.iter().position(|t| *t == m.topic) {
            Some(i) => i,
            None => {
                topic_names.push(m.topic.clone());
                topic_names.len() - 1
            }
        };
        plan.push((idx, m.log_ns, d));
    }
    anyhow::ensure!(
        !plan.is_empty(),
        "replay: {}: no bus topic to replay{}",
        args.file.display(),
        if args.topics.is_empty() {
            String::new()
        } else {
            format!(" among {}", args.topics.join(", "))
        }
    );
    // The file is in log order per chunk; make it one order.
    plan.sort_by_key(|(_, log, _)| *log);

    let shutdown =
        Shutdown::install_signal_handlers().context("replay: installing signal handlers")?;
    let bus = Bus::open(&format!("replay-{}", std::process::id()), &bus_config(&cfg))
        .context("replay: opening the bus")?;
    let mut pubs: Vec<AnyPub> = Vec::with_capacity(topic_names.len());
    for (i, t) in topic_names.iter().enumerate() {
        let first = plan
            .iter()
            .find(|(idx, _, _)| *idx == i)
            .map(|(_, _, d)| d.clone());
        if let Some(d) = first {
            pubs.push(publisher_for(&bus, t, &d)?);
        }
    }
    let replays_commands = topic_names.iter().any(|t| t == OPERATOR_COMMAND);
    let mut wheel: Option<Sub<WheelCmdV2>> = None;
    if args.epochs == Epochs::Live
        && replays_commands
        && !topic_names.iter().any(|t| t == ROBOT_WHEEL_CMD)
    {
        wheel = Some(bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?);
    }
    let mut live_epoch: Option<u64> = None;
    tracing::info!(
        "{} messages on {} topic(s) onto bus {} at {}",
        plan.len(),
        topic_names.len(),
        cfg.bus_prefix(),
        cfg.bus_root_path().display()
    );

    if args.wait_subscribers > 0 {
        wait_for_subscribers(&pubs, &topic_names, args.wait_subscribers, &shutdown)?;
    }
    let lead_ns = i64::try_from(args.lead_ms).unwrap_or(0) * 1_000_000;
    let start = monotonic_ns() + lead_ns;
    let t0 = plan[0].1;
    let mut summary = ReplaySummary {
        torn: read.torn.clone(),
        ..ReplaySummary::default()
    };
    let mut counts = vec![0u64; topic_names.len()];
    for (idx, log, d) in &plan {
        if shutdown.is_requested() {
            break;
        }
        let rel = stamp_i64(log - t0);
        let due = match args.speed {
            Speed::Factor(f) => start + (rel as f64 / f) as i64,
            Speed::Max => start.max(monotonic_ns()),
        };
        // Wait in slices, watching the live epoch and the shutdown.
        loop {
            let now = monotonic_ns();
            if let Some(w) = wheel.as_mut()
                && let Some(c) = w.latest(now)
            {
                live_epoch = Some(c.epoch);
            }
            if now >= due || shutdown.is_requested() {
                break;
            }
            sleep_until_ns(due.min(now + 5_000_000));
        }
        let delta = due - stamp_i64(*log);
        let ok = match (&mut pubs[*idx], d.clone()) {
            (AnyPub::Pose(p), Decoded::Pose(m)) => send(p, m, delta),
            (AnyPub::Ranges(p), Decoded::Ranges(m)) => send(p, m, delta),
            (AnyPub::Wheel(p), Decoded::Wheel(m)) => send(p, m, delta),
            (AnyPub::Operator(p), Decoded::Operator(mut m)) => {
                if let Some(e) = live_epoch
                    && m.kind() == Some(CommandKind::Command)
                    && args.epochs == Epochs::Live
                {
                    if m.epoch != e {
                        summary.epochs_rebased += 1;
                    }
                    m.epoch = e;
                }
                send(p, m, delta)
            }
            (AnyPub::Filter(p), Decoded::Filter(m)) => send(p, m, delta),
            (AnyPub::Feedback(p), Decoded::Feedback(m)) => send(p, m, delta),
            (AnyPub::Health(p), Decoded::Health(m)) => send(p, *m, delta),
            (AnyPub::Link(p), Decoded::Link(m)) => send(p, *m, delta),
            _ => anyhow::bail!(
                "replay: topic {} changed its type within the file",
                topic_names[*idx]
            ),
        };
        if ok {
            counts[*idx] += 1;
        } else {
            summary.errors += 1;
        }
    }
    summary.published = topic_names.into_iter().zip(counts).collect();
    for (t, n) in &summary.published {
        crate::outln!("replayed {n:>8} {t}");
    }
    if summary.epochs_rebased > 0 {
        crate::outln!(
            "replayed operator/command in the live controller's epoch ({} rebased)",
            summary.epochs_rebased
        );
    }
    anyhow::ensure!(
        summary.errors == 0,
        "replay: {} publishes failed",
        summary.errors
    );
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_parses_factors_and_max_and_refuses_the_rest() {
        assert_eq!("1".parse::<Speed>(), Ok(Speed::Factor(1.0)));
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Max));
        assert_eq!("2.5".parse::<Speed>(), Ok(Speed::Factor(2.5)));
        for bad in ["0", "-1", "inf", "fast", "1e9"] {
            assert!(bad.parse::<Speed>().is_err(), "{bad}");
        }
    }

    #[test]
    fn a_view_is_not_replayed_and_a_foreign_schema_is_refused() {
        let m = ReadMessage {
            topic: "/robot/pose".into(),
            schema_name: "foxglove.PoseInFrame".into(),
            encoding: "json".into(),
            sequence: 0,
            log_ns: 0,
            publish_ns: 0,
            data: b"{}".to_vec(),
        };
        assert!(decode(&m).unwrap().is_none());
        let wrong = ReadMessage {
            topic: VISION_POSE.into(),
            schema_name: "yonder.v2.VisionPose".into(),
            ..m.clone()
        };
        let e = decode(&wrong).unwrap_err().to_string();
        assert!(
            e.contains("recorded with schema \"yonder.v2.VisionPose\""),
            "{e}"
        );
        let damaged = ReadMessage {
            topic: VISION_POSE.into(),
            schema_name: "yonder.v1.VisionPose".into(),
            ..m
        };
        let e = decode(&damaged).unwrap_err().to_string();
        assert!(e.contains("field `header` is missing"), "{e}");
    }
}
