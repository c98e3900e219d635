//! `gateway`: the robot PC's only network socket. Every datagram goes through the robot's end
//! of the link (`link::RobotLink`: handshakes with the operators on `[gateway] operators`,
//! their sessions, floods; `docs/wire-protocol.md`); what authenticates is converted here:
//! commands and stops onto `operator/command`, `remote/feedback` and a health summary back,
//! clock-sync pings both ways, and `link/state`. Forged, malformed, replayed or rate-limited
//! datagrams are counted by reason and dropped: nothing of them reaches a topic.
//!
//! One operator drives at a time: the first to connect when nobody drives (or whose driver's
//! link has been down for `link-timeout-ms`). Any connected operator may stop the robot; only
//! the driver's commands run, the others get a notice. Replies go only to the address that
//! completed each operator's handshake.
//!
//! The allow list is re-read when the configuration file changes: an operator removed from it
//! loses its session at once and is refused at its next handshake.
//!
//! Under a flood it reads the socket in batches and, while datagrams keep coming faster than one
//! pass reads, goes round again without sleeping, servicing the topics between passes; the
//! socket's receive buffer is deep enough to ride out a scheduling gap
//! ([`super::gateway_socket`]), and what the kernel still drops is counted as `queue_full`.

use super::common::{Service, finish};
use super::gateway_socket::{BatchReceiver, set_recv_buffer};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::health::LoopStats;
use crate::link::keys::{self, Psk, PublicKey, SecretKey, read_regular_file};
use crate::link::wire::{self, Drive, Message, NoticeReason};
use crate::link::{ClockSync, ClockSyncParams, DropReason, PeerId, RobotEvent, RobotLink};
use anyhow::Context;
use ipc_types::*;
use rt_config::{GatewaySection, ServiceKind, StackConfig};
use std::net::{IpAddr, SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use teleop::remote::EpochGate;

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
/// `link/state` goes out when the driver was heard again, at most this often: the control
/// service's `on-link-silence` rule reads it.
const LINK_STATE_MIN_PERIOD_NS: i64 = 100_000_000;
/// A refused operator hears why at most this often.
const NOTICE_PERIOD_NS: i64 = 1_000_000_000;
/// The largest session-floor file read (bytes): 64 operators of 82 bytes a line fit.
const FLOOR_FILE_MAX_LEN: u64 = 64 * 1024;

/// What to do with one received datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Inbound {
    /// Publish on `operator/command`.
    Publish(OperatorCommandV2),
    /// Send the first `len` bytes of the output buffer to `to`.
    Reply { len: usize, to: SocketAddr },
    /// Accepted, nothing to do (e.g. a pong).
    Accepted,
    /// Dropped for this reason.
    Dropped(DropReason),
}

/// A datagram to send: its length in the output buffer, and where to.
pub type Outgoing = (usize, SocketAddr);

/// Per connected operator: its clock relation and ping schedule.
#[derive(Debug)]
struct PeerState {
    id: PeerId,
    clock: ClockSync,
    next_ping_ns: i64,
    /// The newest stop of this operator forwarded while it did not drive (such stops go
    /// unnumbered and always execute: the gateway acknowledges them itself).
    stops_forwarded: u32,
    last_notice_ns: i64,
}

/// The gateway without its socket and ports: every decision is testable.
#[derive(Debug)]
pub struct GatewayCore {
    link: RobotLink,
    peers: Vec<PeerState>,
    clock_params: ClockSyncParams,
    /// Who drives, and the token of its run on `operator/command` (`session`).
    driver: Option<PeerId>,
    runs: u32,
    /// The remote site's epoch gate ([`EpochGate`]) over the controller's announcements (the
    /// re-synchronising feedback as published). A new driver, a stale command, or a repeated
    /// stop gets the announcement again: an operator that missed it (it started later, or the
    /// datagram was lost) would otherwise send commands the robot must refuse, or resend a
    /// stop forever.
    gate: EpochGate<RemoteFeedbackV2>,
    /// A new driver run began and `operator/command` has not been told yet.
    session_started: Option<u32>,
    link_timeout_ns: i64,
    ping_period_ns: i64,
    /// `[control] on-link-silence` as the operator is shown it: 0 = finish the path.
    silence_stop_ms: u32,
    /// The driver's stops the robot executed, from the feedback.
    stop_ack: u32,
    /// Datagrams the kernel dropped at the socket because its receive buffer was full.
    kernel_dropped: u64,
    /// Datagrams this side could not send (no session, or encoding refused).
    pub send_failures: u64,
    /// Authentic datagrams of a kind the operator never sends (a peer bug).
    pub unexpected: u64,
}

impl GatewayCore {
    /// The gateway with the robot's key, the optional pre-shared key, and the configuration's
    /// allow list and timers; `silence_stop_ms` is `[control] on-link-silence` (0: finish the
    /// path).
    pub fn new(
        secret: SecretKey,
        psk: Option<Psk>,
        cfg: &GatewaySection,
        silence_stop_ms: u32,
    ) -> anyhow::Result<Self> {
        let link = RobotLink::new(secret, psk, &cfg.allowed_operators(), cfg.link)
            .context("gateway: setting up the link")?;
        Ok(Self {
            link,
            peers: Vec::with_capacity(crate::link::robot::MAX_OPERATORS),
            clock_params: cfg.clock,
            driver: None,
            runs: 0,
            gate: EpochGate::new(),
            session_started: None,
            link_timeout_ns: i64::try_from(cfg.link_timeout_ms).unwrap_or(i64::MAX / 2) * 1_000_000,
            ping_period_ns: i64::try_from(cfg.ping_period_ms).unwrap_or(1000) * 1_000_000,
            silence_stop_ms,
            stop_ack: 0,
            kernel_dropped: 0,
            send_failures: 0,
            unexpected: 0,
        })
    }

    pub fn link(&self) -> &RobotLink {
        &self.link
    }

    /// The operator who drives.
    pub fn driver(&self) -> Option<PeerId> {
        self.driver
    }

    /// The driver's clock relation, if anyone drives.
    pub fn clock(&self) -> Option<&ClockSync> {
        let d = self.driver?;
        self.peers.iter().find(|p| p.id == d).map(|p| &p.clock)
    }

    /// The kernel's count of datagrams it dropped at the socket (a full receive buffer): they
    /// never reached [`Self::on_datagram`], so only the socket knows. Shown as `queue_full`.
    pub fn set_kernel_dropped(&mut self, total: u64) {
        self.kernel_dropped = total;
    }

    /// A new allow list (the configuration changed): see `RobotLink::set_operators`.
    pub fn set_operators(&mut self, cfg: &GatewaySection) -> anyhow::Result<()> {
        self.link
            .set_operators(&cfg.allowed_operators())
            .context("gateway: the new [gateway] operators")?;
        if let Some(d) = self.driver
            && self.link.name(d).is_none()
        {
            self.driver = None;
        }
        let link = &self.link;
        self.peers.retain(|p| link.name(p.id).is_some());
        Ok(())
    }

    fn live(&self, peer: PeerId, now_ns: i64) -> bool {
        self.link.is_connected(peer, now_ns)
            && self
                .link
                .last_rx_ns(peer)
                .is_some_and(|t| now_ns - t <= self.link_timeout_ns)
    }

    /// Up: the driver sent an authentic datagram within the link timeout.
    pub fn link_up(&self, now_ns: i64) -> bool {
        self.driver.is_some_and(|d| self.live(d, now_ns))
    }

    /// `peer` drives from now on, in a new run: the robot starts a new epoch for it, and
    /// announces it (the epoch announced before is void: a command of it would be refused).
    fn take_drive(&mut self, peer: PeerId, now_ns: i64) {
        self.driver = Some(peer);
        self.runs = self.runs.wrapping_add(1).max(1);
        self.session_started = Some(self.runs);
        self.stop_ack = 0;
        self.gate.restart(now_ns);
        tracing::info!(
            "{} drives the robot",
            self.link.name(peer).unwrap_or("an operator")
        );
    }

    fn peer_state(&mut self, id: PeerId) -> &mut PeerState {
        if let Some(i) = self.peers.iter().position(|p| p.id == id) {
            return &mut self.peers[i];
        }
        self.peers.push(PeerState {
            id,
            clock: ClockSync::new(self.clock_params),
            next_ping_ns: 0,
            stops_forwarded: 0,
            last_notice_ns: i64::MIN / 2,
        });
        self.peers.last_mut().expect("just pushed")
    }

    fn seal_to(
        &mut self,
        peer: PeerId,
        msg: &Message,
        now_ns: i64,
        out: &mut [u8],
    ) -> Option<(usize, SocketAddr)> {
        match self.link.seal_to(peer, msg, now_ns, out) {
            Ok(r) => Some(r),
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
        out: &mut [u8],
    ) -> Inbound {
        let (peer, decoded, started) = match self.link.receive(bytes, from, now_ns, out) {
            RobotEvent::Dropped(r) => return Inbound::Dropped(r),
            RobotEvent::Reply(len) => return Inbound::Reply { len, to: from },
            RobotEvent::Message {
                peer,
                decoded,
                started,
            } => (peer, decoded, started),
        };
        if let Some(s) = started {
            let name = self.link.name(peer).unwrap_or("?").to_owned();
            if s.new_run {
                tracing::info!("{name} connected from {from}");
                self.peer_state(peer).clock.reset();
                self.peer_state(peer).stops_forwarded = 0;
                // A restarted driver, or the first operator while nobody drives: a new run.
                if self.driver == Some(peer) || self.driver.is_none_or(|d| !self.live(d, now_ns)) {
                    self.take_drive(peer, now_ns);
                }
            } else {
                tracing::debug!("{name} rekeyed");
            }
        }
        self.peer_state(peer);
        let driving = self.driver == Some(peer);
        let stamp = decoded.header.stamp_ns;
        match decoded.msg {
            Message::Command(c) => {
                if !driving {
                    if self.driver.is_some_and(|d| self.live(d, now_ns)) {
                        return self.not_driver(peer, c.index, now_ns, out);
                    }
                    // The driver is gone: this operator takes over.
                    self.take_drive(peer, now_ns);
                }
                if !self.gate.admit(c.epoch, now_ns) {
                    // The robot refuses commands of an older epoch; the gate tells the
                    // operator the current one.
                    return Inbound::Accepted;
                }
                // The operator's issue time on this clock: remote = local − offset, offset
                // being operator − robot. Unsynchronised clocks leave the arrival time.
                let offset = self.peer_state(peer).clock.offset_ns();
                let (issue_ns, flags) = match offset {
                    Some(offset) => (c.issue_ns - offset, 0),
                    None => (now_ns, OperatorCommandV2::CLOCK_UNSYNCED),
                };
                Inbound::Publish(OperatorCommandV2 {
                    kind: CommandKind::Command as u8,
                    index: c.index,
                    epoch: c.epoch,
                    after_stop: c.after_stop,
                    session: self.runs,
                    v_cm_s: c.v_cm_s,
                    omega_rad_s: c.omega_rad_s,
                    operator_send_ns: stamp as u64,
                    arrival_ns: stamp_u64(now_ns),
                    issue_ns,
                    flags,
                    ..OperatorCommandV2::default()
                })
            }
            Message::Stop(s) => {
                // Any connected operator may stop the robot. The driver's stops are numbered
                // (a resend of one executed changes nothing, and it is acknowledged again);
                // another operator's always execute, unnumbered.
                let stop_id = if driving {
                    if s.stop_id <= self.stop_ack {
                        self.gate.request(now_ns);
                    }
                    s.stop_id
                } else {
                    let p = self.peer_state(peer);
                    p.stops_forwarded = p.stops_forwarded.max(s.stop_id);
                    0
                };
                tracing::info!(
                    "stop {} from {}",
                    s.stop_id,
                    self.link.name(peer).unwrap_or("?")
                );
                Inbound::Publish(OperatorCommandV2 {
                    kind: CommandKind::Stop as u8,
                    epoch: s.epoch,
                    stop_id,
                    session: self.runs,
                    operator_send_ns: stamp as u64,
                    arrival_ns: stamp_u64(now_ns),
                    issue_ns: now_ns,
                    ..OperatorCommandV2::default()
                })
            }
            Message::Ping(p) => {
                let pong = Message::Pong(wire::Pong {
                    t1_ns: p.t1_ns,
                    t2_ns: now_ns,
                    t3_ns: monotonic_ns(),
                });
                match self.seal_to(peer, &pong, now_ns, out) {
                    Some((len, to)) => Inbound::Reply { len, to },
                    None => Inbound::Accepted,
                }
            }
            Message::Pong(p) => {
                self.peer_state(peer)
                    .clock
                    .on_exchange(p.t1_ns, p.t2_ns, p.t3_ns, now_ns);
                Inbound::Accepted
            }
            _ => {
                self.unexpected += 1;
                Inbound::Accepted
            }
        }
    }

    /// A command from an operator who does not drive: dropped, and a notice (at most one a
    /// second).
    fn not_driver(&mut self, peer: PeerId, index: u32, now_ns: i64, out: &mut [u8]) -> Inbound {
        self.link.record_drop(DropReason::NotDriver);
        let p = self.peer_state(peer);
        if now_ns - p.last_notice_ns < NOTICE_PERIOD_NS {
            return Inbound::Dropped(DropReason::NotDriver);
        }
        p.last_notice_ns = now_ns;
        let epoch = self.gate.epoch().unwrap_or(0);
        let notice = Message::Notice(wire::Notice {
            reason: NoticeReason::NotDriver,
            index,
            epoch,
            detail: 0,
        });
        match self.seal_to(peer, &notice, now_ns, out) {
            Some((len, to)) => Inbound::Reply { len, to },
            None => Inbound::Dropped(DropReason::NotDriver),
        }
    }

    /// The resync request of a new driver run, once: publish it on `operator/command` before
    /// anything the run sent.
    pub fn take_session_start(&mut self, now_ns: i64) -> Option<OperatorCommandV2> {
        let session = self.session_started.take()?;
        Some(OperatorCommandV2 {
            kind: CommandKind::Resync as u8,
            epoch: self.gate.epoch().unwrap_or(0),
            session,
            arrival_ns: stamp_u64(now_ns),
            issue_ns: now_ns,
            ..OperatorCommandV2::default()
        })
    }

    /// A feedback for the driver, and a notice when it started a new epoch. Returns the
    /// lengths in `out` and `notice` and where to send them.
    pub fn feedback(
        &mut self,
        f: &RemoteFeedbackV2,
        now_ns: i64,
        out: &mut [u8],
        notice: &mut [u8],
    ) -> (Option<Outgoing>, Option<Outgoing>) {
        if f.flags & RemoteFeedbackV2::RESYNC != 0 {
            self.gate.on_announcement(f.epoch, *f);
        }
        self.stop_ack = f.stop_ack;
        self.send_feedback(f, now_ns, out, notice, true)
    }

    /// The epoch announcement again, when the driver needs it.
    pub fn announce(&mut self, now_ns: i64, out: &mut [u8]) -> Option<(usize, SocketAddr)> {
        self.driver?;
        let a = self.gate.take_due(now_ns)?;
        let mut no_notice = [0u8; 0];
        let a = RemoteFeedbackV2 {
            stop_ack: self.stop_ack,
            ..a
        };
        self.send_feedback(&a, now_ns, out, &mut no_notice, false).0
    }

    fn send_feedback(
        &mut self,
        f: &RemoteFeedbackV2,
        now_ns: i64,
        out: &mut [u8],
        notice: &mut [u8],
        with_notice: bool,
    ) -> (Option<Outgoing>, Option<Outgoing>) {
        let Some(driver) = self.driver else {
            return (None, None);
        };
        let mut flags = 0;
        for (ours, theirs) in [
            (RemoteFeedbackV2::RESYNC, wire::FLAG_RESYNC),
            (RemoteFeedbackV2::BLOCKED, wire::FLAG_BLOCKED),
            (RemoteFeedbackV2::SAFETY_STOP, wire::FLAG_SAFETY_STOP),
            (RemoteFeedbackV2::PATH_DONE, wire::FLAG_PATH_DONE),
            (RemoteFeedbackV2::STOP_LATCHED, wire::FLAG_STOP_LATCHED),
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
            flags,
            epoch: f.epoch,
            x_cm: f.x_cm,
            y_cm: f.y_cm,
            theta_rad: f.theta_rad,
            ranges_cm: f.ranges_cm,
            pose_ns: stamp_i64(f.pose_ns),
            stop_ack: f.stop_ack,
        });
        let fb = self.seal_to(driver, &msg, now_ns, out);
        let reason = match (
            with_notice && f.flags & RemoteFeedbackV2::RESYNC != 0,
            f.resync_reason,
        ) {
            (true, 1) => Some((NoticeReason::StopExecuted, i64::from(f.stop_ack))),
            (true, 2) => Some((NoticeReason::Blocked, 0)),
            (true, 3) => Some((NoticeReason::MissingCommand, 0)),
            (true, 4) => Some((NoticeReason::StaleCommand, 0)),
            (true, 7) => Some((NoticeReason::LinkSilence, i64::from(self.silence_stop_ms))),
            _ => None,
        };
        let n = reason.and_then(|(reason, detail)| {
            let msg = Message::Notice(wire::Notice {
                reason,
                index: f.index,
                epoch: f.epoch,
                detail,
            });
            self.seal_to(driver, &msg, now_ns, notice)
        });
        (fb, n)
    }

    /// A clock-sync ping to every connected operator whose ping is due; `send` sends each
    /// (false: it could not).
    pub fn pings(
        &mut self,
        now_ns: i64,
        out: &mut [u8],
        mut send: impl FnMut(&[u8], SocketAddr) -> bool,
    ) {
        for i in 0..self.peers.len() {
            let p = &self.peers[i];
            if now_ns < p.next_ping_ns || !self.link.is_connected(p.id, now_ns) {
                continue;
            }
            let id = p.id;
            self.peers[i].next_ping_ns = now_ns + self.ping_period_ns;
            let ping = Message::Ping(wire::Ping { t1_ns: now_ns });
            if let Some((len, to)) = self.seal_to(id, &ping, now_ns, out)
                && !send(&out[..len], to)
            {
                self.send_failures += 1;
            }
        }
    }

    /// The health summary to every connected operator; `send` sends each (false: it could
    /// not).
    pub fn summaries(
        &mut self,
        health: &[Option<HealthV1>],
        now_ns: i64,
        out: &mut [u8],
        mut send: impl FnMut(&[u8], SocketAddr) -> bool,
    ) {
        let base = self.health_summary(health);
        for i in 0..self.peers.len() {
            let id = self.peers[i].id;
            if !self.link.is_connected(id, now_ns) {
                continue;
            }
            let (drive, stop_ack) = match self.driver {
                Some(d) if d == id => (Drive::You, self.stop_ack),
                Some(_) => (Drive::Other, self.peers[i].stops_forwarded),
                None => (Drive::Nobody, self.peers[i].stops_forwarded),
            };
            let accepted = self
                .link
                .connected(now_ns)
                .find(|p| p.id == id)
                .map_or(0, |p| p.accepted);
            let clock = &self.peers[i].clock;
            let msg = Message::Health(wire::Health {
                drive,
                stop_ack,
                link_rx_ok: u32::try_from(accepted).unwrap_or(u32::MAX),
                link_rtt_us: clock
                    .rtt_ns()
                    .map_or(wire::NO_DATA_US, |r| us(r.max(0) as u64)),
                link_offset_ns: clock.offset_ns().unwrap_or(0),
                ..base
            });
            if let Some((len, to)) = self.seal_to(id, &msg, now_ns, out)
                && !send(&out[..len], to)
            {
                self.send_failures += 1;
            }
        }
    }

    fn health_summary(&self, health: &[Option<HealthV1>]) -> wire::Health {
        let c = self.link.counters();
        let mut h = wire::Health {
            topics: [wire::TopicLatency::EMPTY; wire::HEALTH_TOPICS],
            loop_overruns: 0,
            loop_lateness_p99_us: wire::NO_DATA_US,
            service_restarts: 0,
            services_alive: 0,
            link_rx_ok: 0,
            link_rx_dropped: u32::try_from(c.dropped_total().saturating_add(self.kernel_dropped))
                .unwrap_or(u32::MAX),
            link_rtt_us: wire::NO_DATA_US,
            link_offset_ns: 0,
            silence_stop_ms: self.silence_stop_ms,
            drive: Drive::Nobody,
            stop_ack: 0,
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
    pub fn link_state(&self, now_ns: i64) -> LinkStateV2 {
        let c = self.link.counters();
        let mut dropped = [0u64; LINK_DROP_REASONS];
        for (reason, n) in c.iter() {
            if let Some(slot) = dropped.get_mut(reason.index()) {
                *slot = n;
            }
        }
        let clock = self.clock();
        let mut peers = [LinkPeerV2::default(); LINK_MAX_PEERS];
        let mut peer_count = 0;
        for (slot, p) in peers.iter_mut().zip(self.link.connected(now_ns)) {
            slot.set_name(&p.name);
            let ip = match p.addr.ip() {
                IpAddr::V4(v4) => v4.to_ipv6_mapped(),
                IpAddr::V6(v6) => v6,
            };
            slot.addr_ip = ip.octets();
            slot.addr_port = p.addr.port();
            slot.connected_since_ns = stamp_u64(p.connected_since_ns);
            slot.last_rx_ns = stamp_u64(p.last_rx_ns);
            slot.accepted = p.accepted;
            slot.fingerprint = p.public_key.fingerprint().0;
            slot.driving = u8::from(self.driver == Some(p.id));
            slot.rtt_ns = self
                .peers
                .iter()
                .find(|s| s.id == p.id)
                .and_then(|s| s.clock.rtt_ns())
                .map_or(0, |r| r.max(0) as u64);
            peer_count += 1;
        }
        LinkStateV2 {
            up: u8::from(self.link_up(now_ns)),
            rtt_last_ns: clock
                .and_then(|c| c.rtt_ns())
                .map_or(0, |r| r.max(0) as u64),
            clock_offset_ns: clock.and_then(|c| c.offset_ns()).unwrap_or(0),
            one_way_local_to_remote_ns: clock.and_then(|c| c.rtt_ns()).map_or(0, |r| r / 2),
            one_way_remote_to_local_ns: clock.and_then(|c| c.rtt_ns()).map_or(0, |r| r / 2),
            last_rx_ns: self
                .driver
                .and_then(|d| self.link.last_rx_ns(d))
                .map_or(0, stamp_u64),
            dropped,
            queue_full: self.kernel_dropped,
            handshakes: c.handshakes,
            cookie_replies: self.link.cookie_replies,
            peers,
            peer_count,
            ..LinkStateV2::default()
        }
    }

    /// Forgets expired sessions (see `RobotLink::expire`).
    pub fn expire(&mut self, now_ns: i64) {
        self.link.expire(now_ns);
    }
}

fn us(ns: u64) -> u32 {
    u32::try_from(ns / 1_000).unwrap_or(wire::NO_DATA_US - 1)
}

/// The robot's keys as the gateway loads them, `[gateway] key-file` and `psk-file`: the checks
/// `yonder config check` runs too.
pub fn load_keys(g: &GatewaySection) -> anyhow::Result<(SecretKey, Option<Psk>)> {
    let secret = keys::load_secret_key(&g.key_file)
        .with_context(|| format!("[gateway] key-file = {}", g.key_file.display()))?;
    let psk = g
        .psk_file
        .as_deref()
        .map(|p| keys::load_psk(p).with_context(|| format!("[gateway] psk-file = {}", p.display())))
        .transpose()?;
    Ok((secret, psk))
}

/// The session-floor file: one `PUBLIC-KEY TIMESTAMP-NS` line per operator. A missing file is
/// an empty floor; a malformed line is skipped with a warning (the floor only saves work).
pub fn read_floor(path: &Path) -> Vec<(PublicKey, u64)> {
    let text = match read_regular_file(path, FLOOR_FILE_MAX_LEN) {
        Ok((bytes, _)) => String::from_utf8_lossy(&bytes).into_owned(),
        Err(keys::FileError::Read { source, .. })
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            return Vec::new();
        }
        Err(e) => {
            tracing::warn!("{e}; starting without a session floor");
            return Vec::new();
        }
    };
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut f = line.split_whitespace();
        match (
            f.next().map(PublicKey::parse),
            f.next().map(str::parse::<u64>),
        ) {
            (Some(Ok(k)), Some(Ok(t))) => out.push((k, t)),
            _ if line.trim().is_empty() => {}
            _ => tracing::warn!(
                "{}:{}: not `PUBLIC-KEY TIMESTAMP-NS`; line skipped",
                path.display(),
                n + 1
            ),
        }
    }
    out
}

/// Writes the session floor atomically (a temporary file renamed over it).
pub fn write_floor(path: &Path, floor: &[(PublicKey, u64)]) -> std::io::Result<()> {
    let mut text = String::new();
    for (k, t) in floor {
        text.push_str(&format!("{k} {t}\n"));
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

/// Tells when the configuration file changed (its size, modification time or inode).
#[derive(Debug)]
struct ConfigWatch {
    path: PathBuf,
    seen: Option<(u64, std::time::SystemTime, u64)>,
}

impl ConfigWatch {
    fn new(path: &Path) -> Self {
        let mut w = Self {
            path: path.to_path_buf(),
            seen: None,
        };
        w.seen = w.stamp();
        w
    }

    fn stamp(&self) -> Option<(u64, std::time::SystemTime, u64)> {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(&self.path).ok()?;
        Some((m.len(), m.modified().ok()?, m.ino()))
    }

    fn changed(&mut self) -> bool {
        let now = self.stamp();
        if now.is_some() && now != self.seen {
            self.seen = now;
            true
        } else {
            false
        }
    }
}

fn silence_stop_ms(cfg: &StackConfig) -> u32 {
    match cfg.control().on_link_silence {
        rt_config::config::OnLinkSilence::FinishPath => 0,
        rt_config::config::OnLinkSilence::StopAfterMs(ms) => u32::try_from(ms).unwrap_or(u32::MAX),
    }
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::Gateway, config)?;
    let cfg = &svc.cfg;
    let g = cfg.gateway().clone();
    let (secret, psk) = load_keys(&g)?;
    let public = secret.public();
    let floor_path = g.session_floor_file.as_deref();
    let mut core = GatewayCore::new(secret, psk, &g, silence_stop_ms(cfg))?;
    if let Some(p) = floor_path {
        core.link.restore_timestamps(&read_floor(p));
    }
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
        "listening on {} as the robot with public key {public} (fingerprint {}), {} operator(s) \
         allowed; receive buffer {} KiB asked, {} KiB granted{}",
        socket.local_addr()?,
        public.fingerprint(),
        g.operators.len(),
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
    let mut last_link_state = i64::MIN / 2;
    let mut published_rx = 0u64;
    let mut next_config_check = monotonic_ns() + 1_000_000_000;
    let mut watch = ConfigWatch::new(config);
    let mut was_up = false;
    let mut floor = core.link.timestamps();
    let mut out = [0u8; SEND_BUF];
    let mut notice = [0u8; SEND_BUF];
    svc.ready()?;
    let send = |core: &mut GatewayCore, bytes: &[u8], to: SocketAddr| {
        if socket.send_to(bytes, to).is_err() {
            core.send_failures += 1;
        }
    };
    while !svc.shutdown.is_requested() {
        let now = monotonic_ns();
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
                let inbound = core.on_datagram(bytes, from, t, &mut out);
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
                    Inbound::Reply { len, to } => send(&mut core, &out[..len], to),
                    Inbound::Accepted | Inbound::Dropped(_) => {}
                }
            }
            read += n;
        }
        // More may be waiting: go round again after a short pause (the topics below first).
        let backlog = read >= MAX_DATAGRAMS_PER_PASS;
        core.set_kernel_dropped(rx.kernel_drops());
        core.expire(now);
        feedback.drain(now, |f| {
            let (fb, n) = core.feedback(f, now, &mut out, &mut notice);
            if let Some((len, to)) = fb {
                send(&mut core, &out[..len], to);
            }
            if let Some((len, to)) = n {
                send(&mut core, &notice[..len], to);
            }
        });
        if let Some((len, to)) = core.announce(now, &mut out) {
            send(&mut core, &out[..len], to);
        }
        core.pings(now, &mut out, |b, to| socket.send_to(b, to).is_ok());
        for (slot, sub) in latest.iter_mut().zip(healths.iter_mut()) {
            if let Some(h) = sub.latest(now) {
                *slot = Some(h);
            }
        }
        if now >= next_summary {
            next_summary = now + summary_ns;
            core.summaries(&latest, now, &mut out, |b, to| {
                socket.send_to(b, to).is_ok()
            });
        }
        let up = core.link_up(now);
        let state = core.link_state(now);
        let heard_again =
            state.last_rx_ns != published_rx && now - last_link_state >= LINK_STATE_MIN_PERIOD_NS;
        if up != was_up || now >= next_link_state || heard_again {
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
            last_link_state = now;
            published_rx = state.last_rx_ns;
            let _ = link
                .publish(state, now)
                .inspect_err(|_| health.count_error());
        }
        if let Some(p) = floor_path {
            let now_floor = core.link.timestamps();
            if now_floor != floor {
                floor = now_floor;
                if let Err(e) = write_floor(p, &floor) {
                    health.count_warning();
                    tracing::warn!(
                        "writing [gateway] session-floor-file = {}: {e}",
                        p.display()
                    );
                }
            }
        }
        if now >= next_config_check {
            next_config_check = now + 1_000_000_000;
            if watch.changed() {
                // Only the allow list changes under a running gateway; everything else needs a
                // restart.
                match StackConfig::load(config) {
                    Ok(new) => match core.set_operators(new.gateway()) {
                        Ok(()) => tracing::info!(
                            "{}: [gateway] operators re-read: {} operator(s) allowed",
                            config.display(),
                            new.gateway().operators.len()
                        ),
                        Err(e) => {
                            health.count_warning();
                            tracing::warn!("{e:#}; keeping the previous allow list");
                        }
                    },
                    Err(e) => {
                        health.count_warning();
                        tracing::warn!(
                            "the configuration changed but does not load, so the allow list \
                             stays as it was until it does:\n{e}"
                        );
                    }
                }
            }
        }
        let c = core.link.counters();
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
    use crate::link::fuzz::fuzz_key;
    use crate::link::{LinkParams, OperatorEvent, OperatorLink};
    use rt_config::config::AllowedOperator;

    const MS: i64 = 1_000_000;

    fn section(operators: &[(&str, &SecretKey)]) -> GatewaySection {
        GatewaySection {
            operators: operators
                .iter()
                .map(|(name, k)| AllowedOperator {
                    name: (*name).into(),
                    public_key: k.public().to_hex(),
                })
                .collect(),
            ..GatewaySection::default()
        }
    }

    fn core(operators: &[(&str, &SecretKey)]) -> GatewayCore {
        GatewayCore::new(fuzz_key(0x40), None, &section(operators), 0).unwrap()
    }

    struct Op {
        link: OperatorLink,
        addr: SocketAddr,
    }

    impl Op {
        fn new(key: &SecretKey, port: u16) -> Op {
            Self::with(key, port, LinkParams::default())
        }

        fn with(key: &SecretKey, port: u16, params: LinkParams) -> Op {
            Op {
                link: OperatorLink::new(
                    key.clone(),
                    fuzz_key(0x40).public(),
                    None,
                    params,
                    1_000 * MS,
                )
                .unwrap(),
                addr: SocketAddr::from(([127, 0, 0, 1], port)),
            }
        }

        /// Hand-shakes with `core` at `now`, and confirms with a ping: what the gateway made
        /// of that ping.
        fn connect(&mut self, core: &mut GatewayCore, now: i64) -> Inbound {
            let mut init = [0u8; crate::link::wire::INIT_LEN];
            let mut out = [0u8; SEND_BUF];
            assert!(self.link.poll(now, 1 + now as u64, &mut init).unwrap());
            let Inbound::Reply { len, to } = core.on_datagram(&init, self.addr, now, &mut out)
            else {
                panic!("no answer")
            };
            assert_eq!(to, self.addr);
            assert!(matches!(
                self.link.receive(&out[..len], now),
                OperatorEvent::Established { .. }
            ));
            self.send(core, &Message::Ping(wire::Ping { t1_ns: now }), now)
        }

        fn send(&mut self, core: &mut GatewayCore, msg: &Message, now: i64) -> Inbound {
            let mut buf = [0u8; SEND_BUF];
            let mut out = [0u8; SEND_BUF];
            let n = self.link.seal(msg, now, &mut buf).unwrap();
            core.on_datagram(&buf[..n], self.addr, now, &mut out)
        }
    }

    fn command(index: u32, epoch: u64) -> Message {
        Message::Command(wire::Command {
            index,
            after_stop: 0,
            epoch,
            v_cm_s: 10.0,
            omega_rad_s: 0.0,
            issue_ns: 0,
        })
    }

    fn stop(stop_id: u32) -> Message {
        Message::Stop(wire::Stop { epoch: 0, stop_id })
    }

    #[test]
    fn each_new_operator_run_asks_for_a_new_epoch_once_and_a_rekey_does_not() {
        let key = fuzz_key(0x10);
        let mut core = core(&[("alice", &key)]);
        assert_eq!(core.take_session_start(0), None);
        // Rekeying after 3 ms.
        let mut params = LinkParams::default();
        params.session.rekey_after_s = 0.003;
        let mut op = Op::with(&key, 4000, params);
        assert!(
            matches!(op.connect(&mut core, 0), Inbound::Reply { .. }),
            "the pong"
        );
        let r = core.take_session_start(MS).expect("a resync request");
        assert_eq!(r.kind(), Some(CommandKind::Resync));
        assert_eq!(core.take_session_start(MS), None, "asked twice");
        for i in 0..3 {
            assert!(matches!(
                op.send(&mut core, &command(i, 0), 2 * MS),
                Inbound::Publish(_)
            ));
            assert_eq!(core.take_session_start(2 * MS), None);
        }
        // The same run rekeys: no new epoch.
        op.connect(&mut core, 3 * MS);
        assert_eq!(core.link().counters().handshakes, 2);
        assert_eq!(
            core.take_session_start(3 * MS),
            None,
            "a rekey started a new epoch"
        );
        // The operator restarts: a new run.
        let mut again = Op::new(&key, 4001);
        again.connect(&mut core, 4 * MS);
        assert!(core.take_session_start(4 * MS).is_some());
        assert_eq!(
            core.driver(),
            core.link().connected(4 * MS).next().map(|p| p.id)
        );
    }

    #[test]
    fn another_operator_cannot_drive_but_can_stop_and_takes_over_when_the_driver_is_gone() {
        let (a, b) = (fuzz_key(0x10), fuzz_key(0x20));
        let mut core = core(&[("alice", &a), ("bob", &b)]);
        let (mut alice, mut bob) = (Op::new(&a, 4000), Op::new(&b, 4001));
        alice.connect(&mut core, 0);
        bob.connect(&mut core, MS);
        let alice_id = core.driver().unwrap();
        // Bob's command: refused, with a notice (once a second).
        let r = bob.send(&mut core, &command(0, 0), 2 * MS);
        assert!(
            matches!(r, Inbound::Reply { to, .. } if to == bob.addr),
            "{r:?}"
        );
        assert_eq!(
            bob.send(&mut core, &command(1, 0), 3 * MS),
            Inbound::Dropped(DropReason::NotDriver)
        );
        assert_eq!(core.link().counters().dropped(DropReason::NotDriver), 2);
        // Bob's stop goes through, unnumbered.
        let Inbound::Publish(s) = bob.send(&mut core, &stop(1), 4 * MS) else {
            panic!()
        };
        assert_eq!((s.kind(), s.stop_id), (Some(CommandKind::Stop), 0));
        // Alice's stop is numbered.
        let Inbound::Publish(s) = alice.send(&mut core, &stop(3), 5 * MS) else {
            panic!()
        };
        assert_eq!(s.stop_id, 3);
        // Alice falls silent past the link timeout: Bob's next command takes over.
        let later = 5 * MS + 1_001 * MS;
        assert!(matches!(
            bob.send(&mut core, &command(2, 0), later),
            Inbound::Publish(_)
        ));
        assert_ne!(core.driver(), Some(alice_id));
        assert!(
            core.take_session_start(later).is_some(),
            "a new run for the new driver"
        );
    }

    #[test]
    fn a_stop_the_robot_already_executed_is_acknowledged_again() {
        let key = fuzz_key(0x10);
        let mut core = core(&[("alice", &key)]);
        let mut op = Op::new(&key, 4000);
        op.connect(&mut core, 0);
        let mut out = [0u8; SEND_BUF];
        let mut notice = [0u8; SEND_BUF];
        let resync = RemoteFeedbackV2 {
            flags: RemoteFeedbackV2::RESYNC | RemoteFeedbackV2::STOP_LATCHED,
            resync_reason: 1,
            stop_ack: 1,
            epoch: 9,
            ..RemoteFeedbackV2::default()
        };
        let (fb, n) = core.feedback(&resync, MS, &mut out, &mut notice);
        assert_eq!(
            fb.map(|f| f.1),
            Some(op.addr),
            "feedback to the driver's address"
        );
        assert!(n.is_some(), "a StopExecuted notice");
        // The new driver asked for the announcement when it connected: it goes out once.
        assert!(core.announce(MS, &mut out).is_some());
        assert_eq!(core.announce(300 * MS, &mut out), None, "nothing asked");
        // The operator resends stop 1 (it missed the feedback): the robot's answer again.
        assert!(matches!(
            op.send(&mut core, &stop(1), 400 * MS),
            Inbound::Publish(_)
        ));
        let (len, to) = core.announce(400 * MS, &mut out).expect("announced again");
        assert_eq!(to, op.addr);
        let OperatorEvent::Message(d) = op.link.receive(&out[..len], 400 * MS) else {
            panic!()
        };
        let Message::Feedback(f) = d.msg else {
            panic!()
        };
        assert_eq!((f.stop_ack, f.epoch), (1, 9));
        assert_ne!(f.flags & wire::FLAG_STOP_LATCHED, 0);
    }

    /// What the kernel dropped at the socket is shown as `queue_full`, beside the link's own
    /// drops, and counted in the summary the operator gets.
    #[test]
    fn kernel_drops_show_as_queue_full() {
        let key = fuzz_key(0x10);
        let mut core = core(&[("alice", &key)]);
        let mut out = [0u8; SEND_BUF];
        let from: SocketAddr = "127.0.0.1:9".parse().unwrap();
        assert_eq!(
            core.on_datagram(&[0u8; 60], from, 0, &mut out),
            Inbound::Dropped(DropReason::BadMagic)
        );
        core.set_kernel_dropped(7);
        let s = core.link_state(0);
        assert_eq!(s.queue_full, 7);
        assert_eq!(s.dropped[DropReason::BadMagic.index()], 1);
        assert_eq!(s.dropped.iter().sum::<u64>(), 1);
        assert_eq!(core.health_summary(&[]).link_rx_dropped, 8);
    }

    #[test]
    fn link_state_lists_who_is_connected_since_when_and_who_drives() {
        let (a, b) = (fuzz_key(0x10), fuzz_key(0x20));
        let mut core = core(&[("alice", &a), ("bob", &b)]);
        Op::new(&a, 4000).connect(&mut core, 10 * MS);
        Op::new(&b, 4001).connect(&mut core, 20 * MS);
        let s = core.link_state(30 * MS);
        assert_eq!(s.peer_count, 2);
        let p = &s.peers[..2];
        assert_eq!(
            (p[0].name(), p[0].driving, p[0].addr_port),
            ("alice", 1, 4000)
        );
        assert_eq!(
            (p[1].name(), p[1].driving, p[1].connected_since_ns),
            ("bob", 0, 20_000_000)
        );
        assert_eq!(p[0].fingerprint, a.public().fingerprint().0);
        assert_eq!(s.handshakes, 2);
        // Bob is removed from the list: gone at once.
        core.set_operators(&section(&[("alice", &a)])).unwrap();
        assert_eq!(core.link_state(31 * MS).peer_count, 1);
    }

    #[test]
    fn the_session_floor_file_round_trips_and_bad_lines_are_skipped() {
        let dir = std::env::temp_dir().join(format!("yonder-floor-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("floor");
        assert!(read_floor(&path).is_empty(), "no file: no floor");
        let floor = vec![(fuzz_key(1).public(), 5), (fuzz_key(2).public(), 7)];
        write_floor(&path, &floor).unwrap();
        assert_eq!(read_floor(&path), floor);
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("not a line\n");
        std::fs::write(&path, text).unwrap();
        assert_eq!(read_floor(&path), floor);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
