//! `gateway`: the robot PC's only network socket. It authenticates every datagram from the
//! operator (`docs/wire-protocol.md`), publishes commands and stops on `operator/command`,
//! sends `remote/feedback` and a health summary back, answers and sends clock-sync pings, and
//! publishes `link/state`. Forged, malformed, replayed or rate-limited datagrams are counted by
//! reason and dropped: nothing of them reaches a topic.
//!
//! Under a flood it reads the socket in batches and, while datagrams keep coming faster than one
//! pass reads, goes round again without sleeping, servicing the topics between passes; the
//! socket's receive buffer is deep enough to ride out a scheduling gap
//! ([`super::gateway_socket`]), and what the kernel still drops is counted as `queue_full`.

use super::common::{Service, finish};
use super::gateway_socket::{BatchReceiver, set_recv_buffer};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use crate::link::wire::{self, Direction, Message, NoticeReason};
use crate::link::{
    ClockSync, DropReason, Keys, LinkReceiver, LinkSender, load_key_file, new_session_id,
    unix_ms_now,
};
use anyhow::Context;
use ipc_types::*;
use rt_config::{GatewaySection, ServiceKind};
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;

/// What `health/gateway`'s counters mean.
pub const COUNTERS: [&str; 4] = ["rx_accepted", "rx_dropped", "send_failures", "unexpected"];

/// Largest datagram the gateway sends.
const SEND_BUF: usize = 2048;
/// Datagrams handled per pass before the topics are serviced, so a flood cannot starve them
/// (about 1 ms of work in a release build, 2.5 ms in a debug build). When a pass reads this
/// many, the next one starts after [`BACKLOG_PAUSE_NS`] instead of a whole poll period.
const MAX_DATAGRAMS_PER_PASS: usize = 1024;
/// The pause between passes while a backlog lasts: short, so the gateway drains a flood as
/// fast as it comes, but a pause, so that a gateway running SCHED_FIFO cannot keep the other
/// services on its CPU waiting for longer than one pass however long the flood lasts.
const BACKLOG_PAUSE_NS: i64 = 50_000;

/// What to do with one received datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Inbound {
    /// Publish on `operator/command`.
    Publish(OperatorCommandV1),
    /// Send the first `n` bytes of the output buffer back to the operator.
    Reply(usize),
    /// Accepted, nothing to do (e.g. a pong).
    Accepted,
    /// Dropped for this reason.
    Dropped(DropReason),
}

/// The gateway without its socket and ports: every decision is testable.
#[derive(Debug)]
pub struct GatewayCore {
    receiver: LinkReceiver,
    sender: LinkSender,
    clock: ClockSync,
    peer: Option<SocketAddr>,
    last_rx_ns: Option<i64>,
    /// The controller's latest epoch announcement (a re-synchronising feedback). A new operator
    /// session, or a command of an older epoch, gets it again: an operator that missed it (it
    /// started later, or the datagram was lost) would otherwise send commands the robot must
    /// refuse.
    announcement: Option<RemoteFeedbackV1>,
    /// A new operator session began (its low 32 bits) and `operator/command` has not been
    /// told yet.
    session_started: Option<u32>,
    /// When the announcement is due again (`i64::MAX`: not requested).
    next_announcement_ns: i64,
    last_announced_ns: i64,
    link_timeout_ns: i64,
    ping_period_ns: i64,
    next_ping_ns: i64,
    /// Datagrams the kernel dropped at the socket because its receive buffer was full.
    kernel_dropped: u64,
    /// Datagrams this side could not send (no peer yet, or encoding refused).
    pub send_failures: u64,
    /// Authentic datagrams of a type the operator never sends (a peer bug).
    pub unexpected: u64,
}

impl GatewayCore {
    pub fn new(keys: Keys, cfg: &GatewaySection, session_floor: u64, session: u64) -> Self {
        Self {
            receiver: LinkReceiver::new(
                keys.clone(),
                Direction::LocalToRemote,
                cfg.link,
                session_floor,
            ),
            sender: LinkSender::new(keys, Direction::RemoteToLocal, session),
            clock: ClockSync::new(cfg.clock),
            peer: None,
            last_rx_ns: None,
            announcement: None,
            session_started: None,
            next_announcement_ns: i64::MAX,
            last_announced_ns: i64::MIN / 2,
            link_timeout_ns: i64::try_from(cfg.link_timeout_ms).unwrap_or(i64::MAX / 2) * 1_000_000,
            ping_period_ns: i64::try_from(cfg.ping_period_ms).unwrap_or(1000) * 1_000_000,
            next_ping_ns: 0,
            kernel_dropped: 0,
            send_failures: 0,
            unexpected: 0,
        }
    }

    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer
    }

    pub fn receiver(&self) -> &LinkReceiver {
        &self.receiver
    }

    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// The kernel's count of datagrams it dropped at the socket (a full receive buffer): they
    /// never reached [`Self::on_datagram`], so only the socket knows. Shown as `queue_full`.
    pub fn set_kernel_dropped(&mut self, total: u64) {
        self.kernel_dropped = total;
    }

    /// Up: an authenticated datagram arrived within the link timeout.
    pub fn link_up(&self, now_ns: i64) -> bool {
        self.last_rx_ns
            .is_some_and(|t| now_ns - t <= self.link_timeout_ns)
    }

    fn seal(&mut self, msg: &Message, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        match self.sender.seal(msg, now_ns, out) {
            Ok(n) => Some(n),
            Err(_) => {
                self.send_failures += 1;
                None
            }
        }
    }

    /// Runs every check on one datagram from `from`.
    pub fn on_datagram(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        now_unix_ms: u64,
        out: &mut [u8],
    ) -> Inbound {
        let rx = match self.receiver.receive(bytes, from, now_ns, now_unix_ms) {
            Ok(rx) => rx,
            Err(reason) => return Inbound::Dropped(reason),
        };
        if rx.new_session {
            // A restarted operator: its clock relation is new, it must learn the epoch, and
            // the robot starts a fresh one if the old session drove it.
            self.clock.reset();
            self.request_announcement(now_ns);
            self.session_started = Some((rx.header.session & 0xffff_ffff) as u32);
        }
        // Replies go where authentic traffic comes from (the operator may change address).
        self.peer = Some(from);
        self.last_rx_ns = Some(now_ns);
        let session = (rx.header.session & 0xffff_ffff) as u32;
        match rx.msg {
            Message::Command(c) if self.announcement.is_some_and(|a| c.epoch < a.epoch) => {
                // The robot refuses commands of an older epoch; tell the operator the current one.
                self.request_announcement(now_ns);
                Inbound::Accepted
            }
            Message::Command(c) => {
                // The operator's issue time on this clock: remote = local − offset, offset being
                // operator − robot. Unsynchronised clocks leave the arrival time.
                let (issue_ns, flags) = match self.clock.offset_ns() {
                    Some(offset) => (c.issue_ns - offset, 0),
                    None => (now_ns, OperatorCommandV1::CLOCK_UNSYNCED),
                };
                Inbound::Publish(OperatorCommandV1 {
                    kind: CommandKind::Command as u8,
                    index: c.index,
                    epoch: c.epoch,
                    session,
                    v_cm_s: c.v_cm_s,
                    omega_rad_s: c.omega_rad_s,
                    operator_send_ns: rx.header.stamp_ns as u64,
                    arrival_ns: stamp_u64(now_ns),
                    issue_ns,
                    flags,
                    ..OperatorCommandV1::default()
                })
            }
            Message::Stop(s) => Inbound::Publish(OperatorCommandV1 {
                kind: CommandKind::Stop as u8,
                epoch: s.epoch,
                session,
                operator_send_ns: rx.header.stamp_ns as u64,
                arrival_ns: stamp_u64(now_ns),
                issue_ns: now_ns,
                ..OperatorCommandV1::default()
            }),
            Message::Ping(p) => {
                let pong = Message::Pong(wire::Pong {
                    t1_ns: p.t1_ns,
                    t2_ns: now_ns,
                    t3_ns: monotonic_ns(),
                });
                match self.seal(&pong, now_ns, out) {
                    Some(n) => Inbound::Reply(n),
                    None => Inbound::Accepted,
                }
            }
            Message::Pong(p) => {
                self.clock.on_exchange(p.t1_ns, p.t2_ns, p.t3_ns, now_ns);
                Inbound::Accepted
            }
            _ => {
                self.unexpected += 1;
                Inbound::Accepted
            }
        }
    }

    /// The resync request of a new operator session, once: publish it on `operator/command`
    /// before anything the session sent.
    pub fn take_session_start(&mut self, now_ns: i64) -> Option<OperatorCommandV1> {
        let session = self.session_started.take()?;
        Some(OperatorCommandV1 {
            kind: CommandKind::Resync as u8,
            epoch: self.announcement.map_or(0, |a| a.epoch),
            session,
            arrival_ns: stamp_u64(now_ns),
            issue_ns: now_ns,
            ..OperatorCommandV1::default()
        })
    }

    /// A feedback for the operator, and a notice when it started a new epoch.
    pub fn feedback(
        &mut self,
        f: &RemoteFeedbackV1,
        now_ns: i64,
        out: &mut [u8],
        notice: &mut [u8],
    ) -> (Option<usize>, Option<usize>) {
        if f.flags & RemoteFeedbackV1::RESYNC != 0
            && self.announcement.is_none_or(|a| f.epoch >= a.epoch)
        {
            self.announcement = Some(*f);
        }
        self.send_feedback(f, now_ns, out, notice, true)
    }

    fn request_announcement(&mut self, now_ns: i64) {
        if self.next_announcement_ns == i64::MAX {
            // At most every 250 ms, however many stale commands arrive.
            self.next_announcement_ns = now_ns.max(self.last_announced_ns + 250_000_000);
        }
    }

    /// The epoch announcement again, when an operator needs it.
    pub fn announce(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        let a = self.announcement?;
        if self.peer.is_none() || now_ns < self.next_announcement_ns {
            return None;
        }
        self.next_announcement_ns = i64::MAX;
        self.last_announced_ns = now_ns;
        let mut no_notice = [0u8; 0];
        self.send_feedback(&a, now_ns, out, &mut no_notice, false).0
    }

    fn send_feedback(
        &mut self,
        f: &RemoteFeedbackV1,
        now_ns: i64,
        out: &mut [u8],
        notice: &mut [u8],
        with_notice: bool,
    ) -> (Option<usize>, Option<usize>) {
        if self.peer.is_none() {
            return (None, None);
        }
        let mut flags = 0;
        for (ours, theirs) in [
            (RemoteFeedbackV1::RESYNC, wire::FLAG_RESYNC),
            (RemoteFeedbackV1::BLOCKED, wire::FLAG_BLOCKED),
            (RemoteFeedbackV1::SAFETY_STOP, wire::FLAG_SAFETY_STOP),
            (RemoteFeedbackV1::PATH_DONE, wire::FLAG_PATH_DONE),
        ] {
            if f.flags & ours != 0 {
                flags |= theirs;
            }
        }
        if !self.link_up(now_ns) {
            flags |= wire::FLAG_LINK_DOWN;
        }
        let msg = Message::Feedback(wire::Feedback {
            j: f.index,
            epoch: f.epoch,
            x_cm: f.x_cm,
            y_cm: f.y_cm,
            theta_rad: f.theta_rad,
            ranges_cm: f.ranges_cm,
            pose_ns: stamp_i64(f.pose_ns),
            flags,
        });
        let fb = self.seal(&msg, now_ns, out);
        let reason = match (
            with_notice && f.flags & RemoteFeedbackV1::RESYNC != 0,
            f.resync_reason,
        ) {
            (true, 1) => Some(NoticeReason::StopExecuted),
            (true, 2) => Some(NoticeReason::Blocked),
            (true, 3) => Some(NoticeReason::MissingCommand),
            (true, 4) => Some(NoticeReason::StaleCommand),
            _ => None,
        };
        let n = reason.and_then(|reason| {
            let msg = Message::Notice(wire::Notice {
                reason,
                index: f.index,
                epoch: f.epoch,
                detail: 0,
            });
            self.seal(&msg, now_ns, notice)
        });
        (fb, n)
    }

    /// A clock-sync ping, when one is due and there is a peer.
    pub fn ping(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        if self.peer.is_none() || now_ns < self.next_ping_ns {
            return None;
        }
        self.next_ping_ns = now_ns + self.ping_period_ns;
        self.seal(&Message::Ping(wire::Ping { t1_ns: now_ns }), now_ns, out)
    }

    /// The health summary datagram.
    pub fn summary(
        &mut self,
        health: &[Option<HealthV1>],
        now_ns: i64,
        out: &mut [u8],
    ) -> Option<usize> {
        self.peer?;
        let msg = Message::Health(self.health_summary(health));
        self.seal(&msg, now_ns, out)
    }

    fn health_summary(&self, health: &[Option<HealthV1>]) -> wire::Health {
        let us = |ns: u64| u32::try_from(ns / 1_000).unwrap_or(wire::NO_DATA_US - 1);
        let mut h = wire::Health {
            topics: [wire::TopicLatency::EMPTY; wire::HEALTH_TOPICS],
            loop_overruns: 0,
            loop_lateness_p99_us: wire::NO_DATA_US,
            service_restarts: 0,
            services_alive: 0,
            link_rx_ok: u32::try_from(self.receiver.counters().accepted).unwrap_or(u32::MAX),
            link_rx_dropped: u32::try_from(
                self.receiver
                    .counters()
                    .dropped_total()
                    .saturating_add(self.kernel_dropped),
            )
            .unwrap_or(u32::MAX),
            link_rtt_us: self
                .clock
                .rtt_ns()
                .map_or(wire::NO_DATA_US, |r| us(r.max(0) as u64)),
            link_offset_ns: self.clock.offset_ns().unwrap_or(0),
        };
        for report in health.iter().flatten() {
            if let Some(bit) = wire::HEALTH_SERVICE_NAMES
                .iter()
                .position(|n| *n == report.service())
            {
                h.services_alive |= 1 << bit;
            }
            h.service_restarts = h.service_restarts.saturating_add(report.restarts);
            for l in report.loops() {
                if read_fixed_str(&l.name) == "control" {
                    h.loop_overruns = u32::try_from(l.overruns).unwrap_or(u32::MAX);
                    h.loop_lateness_p99_us = us(l.lateness_p99_ns);
                }
            }
            for t in report.topics() {
                // The subscriber's view is the hop's latency.
                if t.role != ROLE_SUBSCRIBER {
                    continue;
                }
                if let Some(i) = wire::HEALTH_TOPIC_NAMES
                    .iter()
                    .position(|n| *n == t.topic())
                {
                    let slot = &mut h.topics[i];
                    if slot.samples == 0 || t.count > u64::from(slot.samples) {
                        *slot = wire::TopicLatency {
                            samples: u32::try_from(t.count).unwrap_or(u32::MAX),
                            p50_us: us(t.latency_p50_ns),
                            p99_us: us(t.latency_p99_ns),
                            max_us: us(t.latency_max_ns),
                        };
                    }
                }
            }
        }
        h
    }

    /// `link/state` now.
    pub fn link_state(&self, now_ns: i64) -> LinkStateV1 {
        let c = self.receiver.counters();
        let mut dropped = [0u64; drop_reason::COUNT];
        for (reason, n) in c.iter() {
            let slot = match reason {
                DropReason::AuthFailed => drop_reason::UNAUTHENTICATED,
                DropReason::TooShort
                | DropReason::BadMagic
                | DropReason::BadHeader
                | DropReason::UnknownType
                | DropReason::BadLength
                | DropReason::BadValue
                | DropReason::WrongDirection => drop_reason::MALFORMED,
                DropReason::Replayed | DropReason::OldSession | DropReason::FutureSession => {
                    drop_reason::REPLAYED
                }
                DropReason::TooLong => drop_reason::OVERSIZED,
                DropReason::TooOld => drop_reason::TOO_OLD,
                DropReason::BadVersion => drop_reason::WRONG_VERSION,
                DropReason::RateLimited => drop_reason::OTHER,
            };
            dropped[slot] += n;
        }
        dropped[drop_reason::QUEUE_FULL] += self.kernel_dropped;
        LinkStateV1 {
            up: u8::from(self.link_up(now_ns)),
            rtt_last_ns: self.clock.rtt_ns().map_or(0, |r| r.max(0) as u64),
            clock_offset_ns: self.clock.offset_ns().unwrap_or(0),
            one_way_local_to_remote_ns: self.clock.rtt_ns().map_or(0, |r| r / 2),
            one_way_remote_to_local_ns: self.clock.rtt_ns().map_or(0, |r| r / 2),
            last_rx_ns: self.last_rx_ns.map_or(0, stamp_u64),
            dropped,
            ..LinkStateV1::default()
        }
    }
}

fn read_floor(path: Option<&Path>) -> u64 {
    path.and_then(|p| {
        rt_config::files::read_text(p, "session floor", rt_config::files::MAX_CONFIG_BYTES).ok()
    })
    .and_then(|t| t.trim().parse().ok())
    .unwrap_or(0)
}

fn write_floor(path: Option<&Path>, floor: u64) {
    if let Some(p) = path {
        let tmp = p.with_extension("tmp");
        if std::fs::write(&tmp, format!("{floor}\n")).is_ok() {
            let _ = std::fs::rename(&tmp, p);
        }
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::Gateway, config)?;
    let cfg = &svc.cfg;
    let g = cfg.gateway().clone();
    let keys = load_key_file(&g.key_file)
        .with_context(|| format!("gateway: [gateway] key-file = {}", g.key_file.display()))?;
    let floor_path = g.session_floor_file.as_deref();
    let session =
        new_session_id().map_err(|e| anyhow::anyhow!("gateway: drawing a session id: {e}"))?;
    let fingerprint = keys.fingerprint_hex();
    let mut core = GatewayCore::new(keys, &g, read_floor(floor_path), session);
    let socket = UdpSocket::bind(g.listen_addr())
        .with_context(|| format!("gateway: binding [gateway] listen = {}", g.listen))?;
    socket
        .set_nonblocking(true)
        .context("gateway: non-blocking socket")?;
    let rcvbuf =
        set_recv_buffer(&socket, usize::try_from(g.recv_buffer_kb)? * 1024).with_context(|| {
            format!(
                "gateway: setting the socket's receive buffer to [gateway] recv-buffer-kb = {}",
                g.recv_buffer_kb
            )
        })?;
    let mut rx = BatchReceiver::new(&socket)
        .context("gateway: asking the kernel to count its drops (SO_RXQ_OVFL)")?;
    tracing::info!(
        "listening on {} (key fingerprint {fingerprint}); receive buffer {} KiB asked, \
         {} KiB granted{}",
        socket.local_addr()?,
        g.recv_buffer_kb,
        rcvbuf.granted / 1024,
        if rcvbuf.forced {
            " (past net.core.rmem_max, CAP_NET_ADMIN)"
        } else {
            " (the kernel doubles it for its bookkeeping)"
        }
    );
    let limited = rcvbuf.limited();
    if limited {
        tracing::warn!(
            "the kernel granted {} KiB of receive buffer for [gateway] \
             recv-buffer-kb = {}: net.core.rmem_max is lower. A flood will overflow it sooner \
             and the kernel will drop the operator's datagrams with the junk; raise it \
             (sysctl -w net.core.rmem_max={}) or lower recv-buffer-kb",
            rcvbuf.granted / 1024,
            g.recv_buffer_kb,
            rcvbuf.requested
        );
    }
    let mut commands = svc.bus.publisher_on(OPERATOR_COMMAND_TOPIC)?;
    let mut link = svc.bus.publisher_on(LINK_STATE_TOPIC)?;
    let mut feedback = svc.bus.subscriber_on(REMOTE_FEEDBACK_TOPIC)?;
    let names: Vec<&str> = cfg
        .services()
        .iter()
        .filter(|s| **s != ServiceKind::Gateway)
        .map(|s| s.name())
        .collect();
    let mut healths = Vec::with_capacity(names.len());
    for n in &names {
        healths.push(
            svc.bus
                .subscriber::<HealthV1>(&health_topic(n), HEALTH_QOS)?,
        );
    }
    let mut latest: Vec<Option<HealthV1>> = vec![None; names.len()];
    let mut stats = LoopStats::new("gateway");
    let mut health = svc.health(monotonic_ns())?;
    if limited {
        health.count_warning();
    }
    let poll_ns = i64::try_from(g.poll_us)? * 1_000;
    let summary_ns = i64::try_from(g.summary_period_ms)? * 1_000_000;
    let mut next_summary = monotonic_ns();
    let mut next_link_state = monotonic_ns();
    let mut was_up = false;
    let mut floor = core.receiver().session_floor();
    let mut out = [0u8; SEND_BUF];
    let mut notice = [0u8; SEND_BUF];
    svc.ready()?;
    let send = |core: &mut GatewayCore, bytes: &[u8]| {
        if let Some(peer) = core.peer()
            && socket.send_to(bytes, peer).is_err()
        {
            core.send_failures += 1;
        }
    };
    while !svc.shutdown.is_requested() {
        let now = monotonic_ns();
        let unix_ms = unix_ms_now();
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        let mut read = 0;
        while read < MAX_DATAGRAMS_PER_PASS {
            let n = rx.recv().unwrap_or_else(|_| {
                health.count_error();
                0
            });
            if n == 0 {
                break;
            }
            // Stamped when read: one call returns the whole batch.
            let t = monotonic_ns();
            for i in 0..n {
                let (bytes, from) = rx.datagram(i);
                let Some(from) = from else {
                    health.count_error();
                    continue;
                };
                let inbound = core.on_datagram(bytes, from, t, unix_ms, &mut out);
                if let Some(r) = core.take_session_start(t)
                    && commands.publish(r, t).is_err()
                {
                    health.count_error();
                }
                match inbound {
                    Inbound::Publish(c) => {
                        if commands.publish(c, t).is_err() {
                            health.count_error();
                        }
                    }
                    Inbound::Reply(len) => send(&mut core, &out[..len]),
                    Inbound::Accepted | Inbound::Dropped(_) => {}
                }
            }
            read += n;
        }
        // More may be waiting: go round again after a short pause (the topics below first).
        let backlog = read >= MAX_DATAGRAMS_PER_PASS;
        core.set_kernel_dropped(rx.kernel_drops());
        feedback.drain(now, |f| {
            let (fb, n) = core.feedback(f, now, &mut out, &mut notice);
            if let Some(len) = fb {
                send(&mut core, &out[..len]);
            }
            if let Some(len) = n {
                send(&mut core, &notice[..len]);
            }
        });
        if let Some(len) = core.announce(now, &mut out) {
            send(&mut core, &out[..len]);
        }
        if let Some(len) = core.ping(now, &mut out) {
            send(&mut core, &out[..len]);
        }
        for (slot, sub) in latest.iter_mut().zip(healths.iter_mut()) {
            if let Some(h) = sub.latest(now) {
                *slot = Some(h);
            }
        }
        if now >= next_summary {
            next_summary = now + summary_ns;
            if let Some(len) = core.summary(&latest, now, &mut out) {
                send(&mut core, &out[..len]);
            }
        }
        let up = core.link_up(now);
        if up != was_up || now >= next_link_state {
            if up != was_up {
                tracing::info!(
                    "link {}",
                    if up {
                        "up"
                    } else {
                        "down: the robot finishes the path it has and stops"
                    }
                );
            }
            was_up = up;
            next_link_state = now + 1_000_000_000;
            let _ = link
                .publish(core.link_state(now), now)
                .inspect_err(|_| health.count_error());
        }
        if core.receiver().session_floor() != floor {
            floor = core.receiver().session_floor();
            write_floor(floor_path, floor);
        }
        let c = core.receiver().counters();
        health.counters_mut()[0] = c.accepted;
        health.counters_mut()[1] = c.dropped_total();
        health.counters_mut()[2] = core.send_failures;
        health.counters_mut()[3] = core.unexpected;
        stats.record_values(0, monotonic_ns() - now, 0);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [&mut commands, &mut link, &mut feedback],
        );
        sleep_until_ns(if backlog {
            monotonic_ns() + BACKLOG_PAUSE_NS
        } else {
            now + poll_ns
        });
    }
    svc.stopping();
    finish(
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut commands, &mut link, &mut feedback],
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::session_id;

    fn keys() -> Keys {
        Keys::from_bytes(&[7u8; 32])
    }

    #[test]
    fn each_new_operator_session_asks_for_a_new_epoch_once_before_its_first_message() {
        let now_unix_ms = unix_ms_now();
        let mut core = GatewayCore::new(keys(), &GatewaySection::default(), 0, 1);
        let from: SocketAddr = "127.0.0.1:4000".parse().unwrap();
        let (mut buf, mut out) = ([0u8; SEND_BUF], [0u8; SEND_BUF]);
        let command = |epoch| {
            Message::Command(wire::Command {
                index: 0,
                epoch,
                v_cm_s: 10.0,
                omega_rad_s: 0.0,
                issue_ns: 0,
            })
        };
        for (session, n) in [
            (session_id(now_unix_ms, 1), 1),
            (session_id(now_unix_ms + 5, 2), 2),
        ] {
            let mut op = LinkSender::new(keys(), Direction::LocalToRemote, session);
            assert_eq!(core.take_session_start(0), None);
            for i in 0..3 {
                let len = op.seal(&command(0), i, &mut buf).unwrap();
                let inbound = core.on_datagram(&buf[..len], from, i, now_unix_ms + 10, &mut out);
                assert!(matches!(inbound, Inbound::Publish(_)), "{inbound:?}");
                let start = core.take_session_start(i);
                if i == 0 {
                    let r = start.unwrap_or_else(|| panic!("session {n}: no resync request"));
                    assert_eq!(r.kind(), Some(CommandKind::Resync));
                    assert_eq!(r.session, (session & 0xffff_ffff) as u32);
                } else {
                    assert_eq!(start, None, "session {n}: asked twice");
                }
            }
        }
    }

    /// What the kernel dropped at the socket is shown as `queue_full`, beside the receiver's
    /// own drops, and counted in the summary the operator gets.
    #[test]
    fn kernel_drops_show_as_queue_full() {
        let mut core =
            GatewayCore::new(Keys::from_bytes(&[1; 32]), &GatewaySection::default(), 0, 1);
        let mut out = [0u8; SEND_BUF];
        let from: SocketAddr = "127.0.0.1:9".parse().unwrap();
        assert_eq!(
            core.on_datagram(&[0u8; 60], from, 0, 0, &mut out),
            Inbound::Dropped(DropReason::BadMagic)
        );
        core.set_kernel_dropped(7);
        let s = core.link_state(0);
        assert_eq!(s.dropped[drop_reason::QUEUE_FULL], 7);
        assert_eq!(s.dropped[drop_reason::MALFORMED], 1);
        assert_eq!(s.dropped.iter().sum::<u64>(), 8);
        assert_eq!(core.health_summary(&[]).link_rx_dropped, 8);
    }
}
