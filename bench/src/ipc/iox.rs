//! The two iceoryx2 transports: Yonder's typed `Pub`/`Sub` (a real `services::bus::Bus`) and
//! iceoryx2's API used directly, with the same payload, the same QoS (buffer 2, history 0,
//! one publisher, one subscriber, safe overflow, two loans) and, in wait mode, the same
//! event services and WaitSet. The only difference is Yonder's layer.

use super::{
    BenchPayload, CaseOutput, CaseSpec, EchoArgs, EchoChild, Mode, Patience, STOP_TAG,
    announce_ready, check_tag, measure,
};
use anyhow::{Context, anyhow, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::waitset::{WaitSetGuard, WaitSetRunResult};
use ipc_types::{Qos, stamp_i64};
use services::PortStats;
use services::bus::{Bus, BusConfig};
use services::clock::monotonic_ns;
use std::time::{Duration, Instant};

const PING: &str = "bench/ping";
const PONG: &str = "bench/pong";
const PING_EVENT: &str = "bench/ping-event";
const PONG_EVENT: &str = "bench/pong-event";

/// One sample in flight at a time; 2 leaves room for nothing else to matter.
const QOS: Qos = Qos {
    buffer: 2,
    history: 0,
    max_publishers: 1,
    max_subscribers: 1,
};

fn ix<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e:?}")
}

/// A notifier on the service this side sends on and a listener on the one it receives on.
struct Events {
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
    _factories: [EventFactory<ipc::Service>; 2],
}

impl Events {
    fn open(node: &Node<ipc::Service>, notify_on: &str, listen_on: &str) -> anyhow::Result<Self> {
        let open = |name: &str| -> anyhow::Result<EventFactory<ipc::Service>> {
            let name = ServiceName::new(name).map_err(ix("event service name"))?;
            node.service_builder(&name)
                .event()
                .open_or_create()
                .map_err(ix("opening the event service"))
        };
        let out = open(notify_on)?;
        let inn = open(listen_on)?;
        let notifier = out
            .notifier_builder()
            .create()
            .map_err(ix("creating the notifier"))?;
        let listener = inn
            .listener_builder()
            .create()
            .map_err(ix("creating the listener"))?;
        Ok(Self {
            notifier,
            listener,
            _factories: [out, inn],
        })
    }
}

/// Waits until `take()` returns true: by spinning (no events), or by sleeping in the WaitSet
/// until the peer's notification (events). Fails after `timeout`.
fn await_sample(
    waitset: &WaitSet<ipc::Service>,
    wake: Option<(&WaitSetGuard<'_, '_, ipc::Service>, &Listener<ipc::Service>)>,
    timeout: Duration,
    mut take: impl FnMut() -> bool,
) -> anyhow::Result<()> {
    let Some((guard, listener)) = wake else {
        let mut patience = Patience::new(timeout);
        while !take() {
            if patience.expired() {
                bail!("nothing received within {timeout:?}");
            }
        }
        return Ok(());
    };
    let deadline = Instant::now() + timeout;
    loop {
        // A wake-up can come without a sample, and a sample can be there before its event.
        if take() {
            return Ok(());
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            bail!("nothing received within {timeout:?}");
        }
        let r = waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(guard) {
                        let _ = listener.try_wait(|_| {});
                    }
                    CallbackProgression::Continue
                },
                left,
            )
            .map_err(ix("waiting in the WaitSet"))?;
        match r {
            WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt => {
                bail!("interrupted by a signal")
            }
            WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {}
        }
    }
}

fn notify(events: &Option<Events>) -> anyhow::Result<()> {
    if let Some(e) = events {
        e.notifier.notify().map_err(ix("notifying"))?;
    }
    Ok(())
}

/// Removes an isolated bus domain when the case ends, however it ends.
struct Domain(BusConfig);

impl Drop for Domain {
    fn drop(&mut self) {
        let _ = self.0.remove_domain();
    }
}

fn domain_args(cfg: &BusConfig) -> Vec<String> {
    vec![
        "--root".into(),
        cfg.root_path.display().to_string(),
        "--prefix".into(),
        cfg.prefix.clone(),
    ]
}

fn echo_domain(a: &EchoArgs) -> anyhow::Result<BusConfig> {
    Ok(BusConfig {
        root_path: a.root.clone().context("--root is required")?.into(),
        prefix: a.prefix.clone().context("--prefix is required")?,
    })
}

// ------------------------------------------------------------------------------- Yonder

pub fn yonder_ping<P: BenchPayload>(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let domain = Domain(BusConfig::isolated("bipc"));
    let cfg = &domain.0;
    let bus = Bus::open("bench-ping", cfg)?;
    let mut tx = bus.publisher::<P>(PING, QOS)?;
    let mut rx = bus.subscriber::<P>(PONG, QOS)?;
    let events = match spec.mode {
        Mode::Wait => Some(Events::open(
            bus.node(),
            &cfg.service_name(PING_EVENT),
            &cfg.service_name(PONG_EVENT),
        )?),
        Mode::Poll => None,
    };
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ix("creating the WaitSet"))?;
    let guard = match &events {
        Some(e) => Some(
            waitset
                .attach_notification(&e.listener)
                .map_err(ix("attaching the listener"))?,
        ),
        None => None,
    };
    let wake = guard.as_ref().zip(events.as_ref().map(|e| &e.listener));
    let child = EchoChild::spawn(spec, &domain_args(cfg))?;
    let warmup = spec.warmup;
    let h = measure(spec.warmup, spec.iterations, |tag, t0| {
        if tag == warmup {
            // Start the subscriber's own histogram with the measured round trips.
            let _ = rx.snapshot(t0);
        }
        tx.publish(P::with_tag(tag), t0)
            .map_err(|e| anyhow!("publishing: {e}"))?;
        notify(&events)?;
        let mut got = None;
        await_sample(&waitset, wake, spec.timeout, || {
            rx.drain(monotonic_ns(), |m| got = Some(m.tag())) > 0
        })?;
        check_tag(tag, got)
    })?;
    tx.publish(P::with_tag(STOP_TAG), monotonic_ns())
        .map_err(|e| anyhow!("publishing the stop: {e}"))?;
    notify(&events)?;
    let rt_echo = child.rt.clone();
    child.finish()?;
    Ok(CaseOutput {
        round_trip_ns: h,
        header_ns: Some(rx.latency().window().clone()),
        rt: [String::new(), rt_echo],
    })
}

pub fn yonder_echo<P: BenchPayload>(a: &EchoArgs, idle: Duration, rt: &str) -> anyhow::Result<()> {
    let cfg = echo_domain(a)?;
    let bus = Bus::open("bench-echo", &cfg)?;
    let mut rx = bus.subscriber::<P>(PING, QOS)?;
    let mut tx = bus.publisher::<P>(PONG, QOS)?;
    let events = match a.mode {
        Mode::Wait => Some(Events::open(
            bus.node(),
            &cfg.service_name(PONG_EVENT),
            &cfg.service_name(PING_EVENT),
        )?),
        Mode::Poll => None,
    };
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ix("creating the WaitSet"))?;
    let guard = match &events {
        Some(e) => Some(
            waitset
                .attach_notification(&e.listener)
                .map_err(ix("attaching the listener"))?,
        ),
        None => None,
    };
    let wake = guard.as_ref().zip(events.as_ref().map(|e| &e.listener));
    announce_ready("", rt);
    loop {
        let mut got = None;
        await_sample(&waitset, wake, idle, || {
            rx.drain(monotonic_ns(), |m| got = Some(*m)) > 0
        })?;
        let Some(msg) = got else { continue };
        if msg.tag() == STOP_TAG {
            return Ok(());
        }
        let origin = stamp_i64(msg.header().origin_ns);
        tx.publish(msg, origin)
            .map_err(|e| anyhow!("publishing the echo: {e}"))?;
        notify(&events)?;
    }
}

// ------------------------------------------------------------------------------- raw

/// iceoryx2's own configuration for an isolated domain: the root path and file prefix of
/// `cfg`, everything else iceoryx2's defaults.
fn raw_config(cfg: &BusConfig) -> anyhow::Result<Config> {
    let mut c = Config::default();
    let root = cfg.root_path.to_str().context("root path is not UTF-8")?;
    c.global
        .set_root_path(&Path::new(root.as_bytes()).map_err(ix("root path"))?);
    c.global.prefix = FileName::new(cfg.file_prefix().as_bytes()).map_err(ix("prefix"))?;
    Ok(c)
}

struct RawPorts<P: BenchPayload> {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, P, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, P, ()>,
    _services:
        [iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, ()>; 2],
}

fn raw_ports<P: BenchPayload>(
    node: &Node<ipc::Service>,
    cfg: &BusConfig,
    send_on: &str,
    receive_on: &str,
) -> anyhow::Result<RawPorts<P>> {
    let open = |topic: &str| {
        let name = ServiceName::new(&cfg.service_name(topic)).map_err(ix("service name"))?;
        node.service_builder(&name)
            .publish_subscribe::<P>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(QOS.buffer)
            .history_size(QOS.history)
            .max_publishers(QOS.max_publishers)
            .max_subscribers(QOS.max_subscribers)
            .open_or_create()
            .map_err(ix("opening the publish-subscribe service"))
    };
    let out = open(send_on)?;
    let inn = open(receive_on)?;
    let publisher = out
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .map_err(ix("creating the publisher"))?;
    let subscriber = inn
        .subscriber_builder()
        .buffer_size(QOS.buffer)
        .create()
        .map_err(ix("creating the subscriber"))?;
    Ok(RawPorts {
        publisher,
        subscriber,
        _services: [out, inn],
    })
}

fn raw_node(cfg: &BusConfig, name: &str) -> anyhow::Result<Node<ipc::Service>> {
    let config = raw_config(cfg)?;
    NodeBuilder::new()
        .config(&config)
        .name(&NodeName::new(name).map_err(ix("node name"))?)
        .create::<ipc::Service>()
        .map_err(ix("creating the node"))
}

fn raw_send<P: BenchPayload>(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, P, ()>,
    msg: P,
) -> anyhow::Result<()> {
    publisher
        .loan_uninit()
        .map_err(ix("loaning"))?
        .write_payload(msg)
        .send()
        .map_err(ix("sending"))?;
    Ok(())
}

pub fn raw_ping<P: BenchPayload>(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let domain = Domain(BusConfig::isolated("braw"));
    let cfg = &domain.0;
    let node = raw_node(cfg, "bench-ping")?;
    let ports = raw_ports::<P>(&node, cfg, PING, PONG)?;
    let events = match spec.mode {
        Mode::Wait => Some(Events::open(
            &node,
            &cfg.service_name(PING_EVENT),
            &cfg.service_name(PONG_EVENT),
        )?),
        Mode::Poll => None,
    };
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ix("creating the WaitSet"))?;
    let guard = match &events {
        Some(e) => Some(
            waitset
                .attach_notification(&e.listener)
                .map_err(ix("attaching the listener"))?,
        ),
        None => None,
    };
    let wake = guard.as_ref().zip(events.as_ref().map(|e| &e.listener));
    let child = EchoChild::spawn(spec, &domain_args(cfg))?;
    let h = measure(spec.warmup, spec.iterations, |tag, _| {
        raw_send(&ports.publisher, P::with_tag(tag))?;
        notify(&events)?;
        let mut got = None;
        await_sample(&waitset, wake, spec.timeout, || {
            match ports.subscriber.receive() {
                Ok(Some(s)) => {
                    got = Some(s.payload().tag());
                    true
                }
                Ok(None) => false,
                // Leaves `got` empty: check_tag reports it.
                Err(_) => true,
            }
        })?;
        check_tag(tag, got)
    })?;
    raw_send(&ports.publisher, P::with_tag(STOP_TAG))?;
    notify(&events)?;
    let rt_echo = child.rt.clone();
    child.finish()?;
    Ok(CaseOutput {
        round_trip_ns: h,
        header_ns: None,
        rt: [String::new(), rt_echo],
    })
}

pub fn raw_echo<P: BenchPayload>(a: &EchoArgs, idle: Duration, rt: &str) -> anyhow::Result<()> {
    let cfg = echo_domain(a)?;
    let node = raw_node(&cfg, "bench-echo")?;
    let ports = raw_ports::<P>(&node, &cfg, PONG, PING)?;
    let events = match a.mode {
        Mode::Wait => Some(Events::open(
            &node,
            &cfg.service_name(PONG_EVENT),
            &cfg.service_name(PING_EVENT),
        )?),
        Mode::Poll => None,
    };
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ix("creating the WaitSet"))?;
    let guard = match &events {
        Some(e) => Some(
            waitset
                .attach_notification(&e.listener)
                .map_err(ix("attaching the listener"))?,
        ),
        None => None,
    };
    let wake = guard.as_ref().zip(events.as_ref().map(|e| &e.listener));
    announce_ready("", rt);
    loop {
        let mut got = None;
        let mut failed = None;
        await_sample(&waitset, wake, idle, || match ports.subscriber.receive() {
            Ok(Some(s)) => {
                got = Some(*s.payload());
                true
            }
            Ok(None) => false,
            Err(e) => {
                failed = Some(e);
                true
            }
        })?;
        if let Some(e) = failed {
            bail!("receiving: {e:?}");
        }
        let Some(msg) = got else { continue };
        if msg.tag() == STOP_TAG {
            return Ok(());
        }
        raw_send(&ports.publisher, msg)?;
        notify(&events)?;
    }
}
