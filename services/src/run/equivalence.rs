//! The claim of issue 13: the robot PC's services run the simulation's remote site. The same
//! input sequence goes, in process, through
//!
//! - A: [`RemoteSite`], the four parts wired together as the simulation runs them, fed with
//!   `teleop` types;
//! - B: the services' cores (the gateway's, `command-filter`'s, `control`'s and
//!   `supervisor-feed`'s), each fed with the `ipc-types` message the previous one published,
//!   the operator's datagrams sealed and the gateway's opened as on the link;
//!
//! and every output must be the same, exactly: each wheel command, each feedback datagram (in
//! order, field by field, announcements and their repeats included), each notice and each
//! refusal of a stale command. The inputs are seeded and hostile enough to reach every rule:
//! index gaps and duplicates, commands of old epochs, stops, new operator sessions, commands
//! older than the age limit, postures that are missing, stale, without detection or not
//! finite, and range readings marked invalid or stale.

use super::command_filter::FilterCore;
use super::control::ControlCore;
use super::gateway::{GatewayCore, Inbound};
use super::supervisor_feed::FeedCore;
use crate::link::fuzz::fuzz_key;
use crate::link::keys::SecretKey;
use crate::link::wire::{self, INIT_LEN, Message, NoticeReason};
use crate::link::{LinkParams, OperatorEvent, OperatorLink};
use ipc_types::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rt_config::GatewaySection;
use rt_config::config::AllowedOperator;
use std::net::SocketAddr;
use teleop::control::ResyncReason;
use teleop::remote::{
    ControlTick, FeedbackKind, PoseSample, RangeSample, RemoteEvent, RemoteFeedback, RemoteParams,
    RemoteSite, Uplink,
};
use teleop::{Architecture, Pose, Twist};

const TR: i64 = 50_000_000;
/// Far from zero, so that a stale stamp is still a valid monotonic time on both sides.
const START_NS: i64 = 10_000_000_000;
const TICKS: i64 = 600;

/// One operator message, as the operator's program decides it.
#[derive(Debug, Clone, Copy)]
enum OperatorMsg {
    Command {
        index: u32,
        epoch: u64,
        after_stop: u32,
        twist: Twist,
    },
    Stop {
        epoch: u64,
        stop_id: u32,
    },
    /// The operator restarts: a new session.
    Restart,
}

/// What arrives at the robot in one control period.
#[derive(Debug, Clone)]
struct Period {
    /// Operator messages with their arrival times, and filter polls, in time order.
    events: Vec<(i64, Option<OperatorMsg>)>,
    pose: Option<(f64, f64, f64, u8, i64)>,
    ranges: Option<([f64; RANGE_SENSORS], u32, i64)>,
}

/// Side B: the services' cores and the link between the operator and the gateway.
struct Services {
    gateway: GatewayCore,
    filter: FilterCore,
    control: ControlCore,
    feed: FeedCore,
    /// The operator's key, and its end of the link in the current run.
    key: SecretKey,
    operator: OperatorLink,
    from: SocketAddr,
}

/// What either side sent to the operator, in order.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Sent {
    Feedback(wire::Feedback),
    Notice(wire::Notice),
}

const FLAGS_OF_THE_SITE: u32 =
    wire::FLAG_RESYNC | wire::FLAG_BLOCKED | wire::FLAG_SAFETY_STOP | wire::FLAG_STOP_LATCHED;

fn gateway_section(operator: &SecretKey) -> GatewaySection {
    let mut g = GatewaySection {
        operators: vec![AllowedOperator {
            name: "operator".into(),
            public_key: operator.public().to_hex(),
        }],
        ..GatewaySection::default()
    };
    // The link's own rules are not under test: nothing is rate-limited or times out.
    g.link.rate_limit.rate_per_s = 1e6;
    g.link.rate_limit.burst = 1e6;
    g.link.rate_limit.handshake_rate_per_s = 1e6;
    g.link.rate_limit.handshake_burst = 1e6;
    g.link_timeout_ms = 3_600_000;
    g
}

/// The operator's end of a new run.
fn operator_link(key: &SecretKey) -> OperatorLink {
    OperatorLink::new(
        key.clone(),
        fuzz_key(0x40).public(),
        None,
        LinkParams::default(),
        3_600_000_000_000,
    )
    .expect("the operator's link")
}

impl Services {
    fn new(params: &RemoteParams) -> Self {
        let key = fuzz_key(0x10);
        let g = gateway_section(&key);
        Self {
            gateway: GatewayCore::new(fuzz_key(0x40), None, &g, 0).unwrap(),
            filter: FilterCore::new(params, START_NS),
            control: ControlCore::new(params, Pose::default()).unwrap(),
            feed: FeedCore::default(),
            operator: operator_link(&key),
            key,
            from: "127.0.0.1:4000".parse().unwrap(),
        }
    }

    /// A new operator run at `t`: the handshake, and the ping that confirms it, through the
    /// gateway; the run's resync request goes to the filter as the gateway's loop publishes it.
    fn connect(&mut self, t: i64) {
        self.operator = operator_link(&self.key);
        let mut init = [0u8; INIT_LEN];
        let mut out = [0u8; 2048];
        // The wall clock of the handshake only has to grow.
        let unix_ns = 1_800_000_000_000_000_000 + t as u64;
        assert!(self.operator.poll(t, unix_ns, &mut init).unwrap());
        let Inbound::Reply { len, .. } = self.gateway.on_datagram(&init, self.from, t, &mut out)
        else {
            panic!("the gateway did not answer the handshake")
        };
        assert!(matches!(
            self.operator.receive(&out[..len], t),
            OperatorEvent::Established { .. }
        ));
        let mut buf = [0u8; 2048];
        let n = self
            .operator
            .seal(&Message::Ping(wire::Ping { t1_ns: t }), t, &mut buf)
            .unwrap();
        // Its pong is not under test.
        let _ = self.gateway.on_datagram(&buf[..n], self.from, t, &mut out);
        let r = self
            .gateway
            .take_session_start(t)
            .expect("a new run asks for a new epoch");
        let mut msgs = Vec::new();
        self.filter.on_command(&r, t, &mut |m| msgs.push(m));
        Self::route(&mut self.control, msgs);
    }

    /// The filter's outputs reach the controller (`filter/command`).
    fn route(control: &mut ControlCore, msgs: Vec<FilterCommandV2>) {
        for m in &msgs {
            control.on_filter_command(m);
        }
    }

    fn advance(&mut self, t: i64) {
        let mut msgs = Vec::new();
        self.filter.advance(t, &mut |m| msgs.push(m));
        Self::route(&mut self.control, msgs);
    }

    /// An operator message through the link and the gateway; returns whether the gateway
    /// refused it as stale.
    fn receive(&mut self, t: i64, m: OperatorMsg) -> bool {
        let msg = match m {
            OperatorMsg::Command {
                index,
                epoch,
                after_stop,
                twist,
            } => Message::Command(wire::Command {
                index,
                after_stop,
                epoch,
                v_cm_s: twist.v,
                omega_rad_s: twist.omega,
                issue_ns: t,
            }),
            OperatorMsg::Stop { epoch, stop_id } => Message::Stop(wire::Stop { epoch, stop_id }),
            OperatorMsg::Restart => {
                self.connect(t);
                return false;
            }
        };
        let mut buf = [0u8; 2048];
        let mut out = [0u8; 2048];
        let n = self.operator.seal(&msg, t, &mut buf).unwrap();
        let inbound = self.gateway.on_datagram(&buf[..n], self.from, t, &mut out);
        let mut published = Vec::new();
        assert_eq!(
            self.gateway.take_session_start(t),
            None,
            "a run starts once"
        );
        let refused = match inbound {
            Inbound::Publish(c) => {
                published.push(c);
                false
            }
            Inbound::Accepted => matches!(msg, Message::Command(_)),
            other => panic!("the gateway dropped a datagram: {other:?}"),
        };
        for c in &published {
            let mut msgs = Vec::new();
            self.filter.on_command(c, t, &mut |m| msgs.push(m));
            Self::route(&mut self.control, msgs);
        }
        refused
    }

    fn open(&mut self, t: i64, bytes: &[u8], sent: &mut Vec<Sent>) {
        let OperatorEvent::Message(rx) = self.operator.receive(bytes, t) else {
            panic!("the operator refused the gateway's datagram")
        };
        match rx.msg {
            Message::Feedback(f) => sent.push(Sent::Feedback(f)),
            Message::Notice(n) => sent.push(Sent::Notice(n)),
            other => panic!("unexpected {other:?}"),
        }
    }

    fn tick(&mut self, t: i64, period: &Period, sent: &mut Vec<Sent>) -> WheelCmdV2 {
        if let Some((x_cm, y_cm, theta_rad, quality, stamp)) = period.pose {
            self.control.on_pose(&VisionPoseV1 {
                x_cm,
                y_cm,
                theta_rad,
                quality,
                capture_ns: stamp_u64(stamp),
                ..VisionPoseV1::default()
            });
        }
        if let Some((ranges_cm, status, stamp)) = period.ranges {
            let mut r = RobotRangesV1 {
                ranges_cm,
                status,
                ..RobotRangesV1::default()
            };
            r.header.origin_ns = stamp_u64(stamp);
            self.control.on_ranges(&r);
            self.feed.on_ranges(&r);
        }
        let w = self.control.tick(t);
        let mut feedback = Vec::new();
        self.feed.on_wheel_cmd(&w, &mut |f| feedback.push(f));
        let (mut out, mut notice) = ([0u8; 2048], [0u8; 2048]);
        for f in &feedback {
            let (fb, n) = self.gateway.feedback(f, t, &mut out, &mut notice);
            let (len, _) = fb.expect("the gateway sends every feedback to its peer");
            self.open(t, &out[..len], sent);
            if let Some((len, _)) = n {
                self.open(t, &notice[..len], sent);
            }
        }
        w
    }

    fn announce(&mut self, t: i64, sent: &mut Vec<Sent>) {
        let mut out = [0u8; 2048];
        if let Some((len, _)) = self.gateway.announce(t, &mut out) {
            self.open(t, &out[..len], sent);
        }
    }
}

/// What the gateway sends for side A's feedback: the datagram, and the notice that follows a
/// new epoch the operator did not ask for.
fn as_sent(f: &RemoteFeedback, kind: FeedbackKind, sent: &mut Vec<Sent>) {
    let mut flags = 0;
    if f.resync.is_some() {
        flags |= wire::FLAG_RESYNC;
    }
    if f.blocked() {
        flags |= wire::FLAG_BLOCKED;
    }
    if f.safety_stop {
        flags |= wire::FLAG_SAFETY_STOP;
    }
    if f.stop_latched {
        flags |= wire::FLAG_STOP_LATCHED;
    }
    sent.push(Sent::Feedback(wire::Feedback {
        j: f.j,
        epoch: f.epoch,
        x_cm: f.pose.x,
        y_cm: f.pose.y,
        theta_rad: f.pose.theta,
        ranges_cm: f.ranges,
        pose_ns: f.pose_ns,
        flags,
        stop_ack: f.stop_ack,
    }));
    let reason = match f.resync {
        Some(ResyncReason::OperatorStop) => Some((NoticeReason::StopExecuted, f.stop_ack.into())),
        Some(ResyncReason::Blocked) => Some((NoticeReason::Blocked, 0)),
        Some(ResyncReason::MissingCommand) => Some((NoticeReason::MissingCommand, 0)),
        Some(ResyncReason::StaleCommand) => Some((NoticeReason::StaleCommand, 0)),
        _ => None,
    };
    if let (FeedbackKind::Announcement, Some((reason, detail))) = (kind, reason) {
        sent.push(Sent::Notice(wire::Notice {
            reason,
            index: f.j,
            epoch: f.epoch,
            detail,
        }));
    }
}

fn collect(events: Vec<RemoteEvent>, sent: &mut Vec<Sent>, refused: &mut u32) {
    for e in events {
        match e {
            RemoteEvent::Feedback(f, kind) => as_sent(&f, kind, sent),
            RemoteEvent::StaleRefused { .. } => *refused += 1,
            RemoteEvent::Released { .. } => {}
        }
    }
}

/// The wheel command B published against the tick A computed.
fn assert_same_tick(a: &ControlTick, b: &WheelCmdV2, what: &str) {
    assert_eq!(b.tick, a.tick, "{what}: tick");
    assert_eq!(b.epoch, a.epoch, "{what}: epoch");
    assert_eq!(
        (b.v_cm_s.to_bits(), b.omega_rad_s.to_bits()),
        (a.twist.v.to_bits(), a.twist.omega.to_bits()),
        "{what}: twist {:?} vs ({}, {})",
        a.twist,
        b.v_cm_s,
        b.omega_rad_s
    );
    assert_eq!(
        (b.left_cm_s.to_bits(), b.right_cm_s.to_bits()),
        (a.wheels.left_cm_s.to_bits(), a.wheels.right_cm_s.to_bits()),
        "{what}: wheels"
    );
    assert_eq!(
        b.flags & WheelCmdV2::NO_POSE != 0,
        a.pose.is_none(),
        "{what}: no pose"
    );
    assert_eq!(super::convert::tick_report(b), a.report(), "{what}: report");
    if let Some(out) = a.output {
        assert_eq!(
            b.flags & WheelCmdV2::ACTIVE != 0,
            out.active.is_some(),
            "{what}"
        );
        assert_eq!(b.active_index, out.active.unwrap_or(0), "{what}: active");
        assert_eq!(
            b.flags & WheelCmdV2::SPEED_LIMITED != 0,
            out.speed_limited,
            "{what}: speed limited"
        );
        assert_eq!(
            b.forward_cap_cm_s.to_bits(),
            out.forward_cap_cm_s.to_bits(),
            "{what}: cap"
        );
    }
}

/// What one run reached: datagrams sent, stale commands refused, and each reason a new epoch
/// started for.
#[derive(Debug, Default)]
struct Reached {
    sent: usize,
    refused: u32,
    reasons: Vec<ResyncReason>,
}

/// A seeded, hostile input sequence, and an operator that adopts the epochs A announces (it
/// reads them one period late and sometimes not at all, so stale commands keep coming).
fn run_both(arch: Architecture, seed: u64) -> Reached {
    let mut params = RemoteParams::thesis(arch);
    // Short limits, so that the sequence reaches them between its many other new epochs.
    params.control.max_command_age_s = 0.2;
    params.control.blocked_after_s = 0.2;
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut a = RemoteSite::new(&params, Pose::default(), START_NS).unwrap();
    let mut b = Services::new(&params);
    let (mut sent_a, mut sent_b) = (Vec::new(), Vec::new());
    let (mut refused_a, mut refused_b) = (0u32, 0u32);
    let mut events = Vec::new();
    let (mut index, mut epoch, mut announced) = (0u32, 0u64, 0u64);
    // The operator's stops in its run: numbered from 1, sometimes resent.
    let mut stops = 0u32;
    let mut pose = Pose::new(50.0, 50.0, 0.0);
    let mut reasons = Vec::new();
    // The first run: the gateway asks for a new epoch when it is confirmed.
    b.connect(START_NS);
    a.receive(&Uplink::NewSession { epoch: 0 }, START_NS, &mut |e| {
        events.push(e)
    });
    // Ticks left with an obstacle right in front of the robot (the guard stops it).
    let mut obstacle = 0u32;
    for k in 1..=TICKS {
        let t = START_NS + k * TR;
        let what = format!("{arch} seed {seed} tick {k}");
        // The operator learns the newest announced epoch, mostly.
        if rng.random_bool(0.8) {
            epoch = epoch.max(announced);
        }
        let mut period = Period {
            events: Vec::new(),
            pose: None,
            ranges: None,
        };
        // Now and then the link delivers a bunch at once, and the filter's queue ages them.
        let arrivals = if rng.random_bool(0.03) {
            rng.random_range(8..16)
        } else {
            rng.random_range(0..4)
        };
        for _ in 0..arrivals {
            let at = t - TR + rng.random_range(1..TR);
            let msg = match rng.random_range(0..1000) {
                0..8 => Some(OperatorMsg::Stop { epoch, stop_id: 0 }),
                8..11 => Some(OperatorMsg::Restart),
                11..500 => {
                    index += match rng.random_range(0..100) {
                        0..5 => 0,
                        5..10 => 2,
                        _ => 1,
                    };
                    let e = if epoch > 0 && rng.random_bool(0.05) {
                        epoch - 1
                    } else {
                        epoch
                    };
                    Some(OperatorMsg::Command {
                        index,
                        epoch: e,
                        after_stop: 0,
                        twist: Twist::new(
                            rng.random_range(-10.0..30.0),
                            rng.random_range(-3.0..3.0),
                        ),
                    })
                }
                _ => None,
            };
            period.events.push((at, msg));
        }
        period.events.sort_by_key(|(at, _)| *at);
        // Stop ids in send order: mostly a new stop, sometimes a resend of the last; a command
        // is issued after the newest stop, now and then (hostile) after an older one.
        for (_, m) in &mut period.events {
            match m {
                Some(OperatorMsg::Stop { stop_id, .. }) => {
                    if stops == 0 || !rng.random_bool(0.3) {
                        stops += 1;
                    }
                    *stop_id = stops;
                }
                Some(OperatorMsg::Command { after_stop, .. }) => {
                    *after_stop = if stops > 0 && rng.random_bool(0.05) {
                        stops - 1
                    } else {
                        stops
                    };
                }
                Some(OperatorMsg::Restart) => stops = 0,
                None => {}
            }
        }
        if rng.random_bool(0.93) {
            let stamp = if rng.random_bool(0.05) {
                t - 400_000_000
            } else {
                t - rng.random_range(0..TR)
            };
            let (quality, x) = match rng.random_range(0..100) {
                0..3 => (0, pose.x),
                3..5 => (100, f64::NAN),
                _ => (100, pose.x),
            };
            period.pose = Some((x, pose.y, pose.theta, quality, stamp));
        }
        if obstacle == 0 && rng.random_bool(0.01) {
            obstacle = rng.random_range(10..40);
        }
        obstacle = obstacle.saturating_sub(1);
        if rng.random_bool(0.9) {
            let mut r = [NOTHING_SEEN; RANGE_SENSORS];
            let mut status = 0;
            for (i, x) in r.iter_mut().enumerate() {
                if rng.random_bool(0.1) {
                    *x = rng.random_range(2.0..40.0);
                }
                if obstacle > 0 && i == 2 {
                    *x = 3.0;
                }
                if rng.random_bool(0.03) {
                    // As acquisition reports an invalid reading: flagged, at the maximum.
                    *x = NOTHING_SEEN;
                    status |= RobotRangesV1::invalid_bit(i);
                }
            }
            let stamp = if rng.random_bool(0.05) {
                t - 400_000_000
            } else {
                t
            };
            period.ranges = Some((r, status, stamp));
        }

        for &(at, msg) in &period.events {
            a.advance(at, &mut |e| events.push(e));
            b.advance(at);
            let u = match msg {
                Some(OperatorMsg::Command {
                    index,
                    epoch,
                    after_stop,
                    twist,
                }) => Some(Uplink::Command {
                    index,
                    epoch,
                    after_stop,
                    twist,
                    // Without clock sync the gateway dates a command at its arrival.
                    issue_ns: at,
                }),
                Some(OperatorMsg::Stop { epoch, stop_id }) => Some(Uplink::Stop {
                    index: 0,
                    epoch,
                    stop_id,
                }),
                Some(OperatorMsg::Restart) => {
                    b.receive(at, OperatorMsg::Restart);
                    // A new run's resync request carries no epoch (the gateway forgot the
                    // last announcement for it).
                    a.receive(&Uplink::NewSession { epoch: 0 }, at, &mut |e| {
                        events.push(e)
                    });
                    None
                }
                None => None,
            };
            if let (Some(u), Some(m)) = (u, msg) {
                refused_b += u32::from(b.receive(at, m));
                a.receive(&u, at, &mut |e| events.push(e));
            }
            a.announce(at, &mut |e| events.push(e));
            b.announce(at, &mut sent_b);
            collect(std::mem::take(&mut events), &mut sent_a, &mut refused_a);
        }
        a.advance(t, &mut |e| events.push(e));
        b.advance(t);
        if let Some((x, y, theta, quality, stamp_ns)) = period.pose {
            a.on_pose(&PoseSample {
                pose: Pose::new(x, y, theta),
                quality,
                stamp_ns,
            });
        }
        if let Some((ranges, status, stamp_ns)) = period.ranges {
            a.on_ranges(&RangeSample {
                ranges,
                invalid: (status & 0x1F) as u8,
                stamp_ns,
            });
        }
        let tick_a = a.tick(t, &mut |e| events.push(e));
        let tick_b = b.tick(t, &period, &mut sent_b);
        a.announce(t, &mut |e| events.push(e));
        b.announce(t, &mut sent_b);
        for e in &events {
            if let RemoteEvent::Feedback(f, FeedbackKind::Announcement) = e {
                announced = announced.max(f.epoch);
                reasons.extend(f.resync);
            }
        }
        collect(std::mem::take(&mut events), &mut sent_a, &mut refused_a);
        assert_same_tick(&tick_a, &tick_b, &what);
        assert_eq!(refused_a, refused_b, "{what}: stale commands refused");
        let n = sent_a.len().min(sent_b.len());
        for (i, (x, y)) in sent_a.iter().zip(&sent_b).enumerate().take(n) {
            let same = match (x, y) {
                (Sent::Feedback(x), Sent::Feedback(y)) => {
                    x.j == y.j
                        && x.epoch == y.epoch
                        && x.stop_ack == y.stop_ack
                        && x.pose_ns == y.pose_ns
                        && x.x_cm.to_bits() == y.x_cm.to_bits()
                        && x.y_cm.to_bits() == y.y_cm.to_bits()
                        && x.theta_rad.to_bits() == y.theta_rad.to_bits()
                        && x.ranges_cm.map(f64::to_bits) == y.ranges_cm.map(f64::to_bits)
                        && x.flags == y.flags & FLAGS_OF_THE_SITE
                }
                (Sent::Notice(x), Sent::Notice(y)) => x == y,
                _ => false,
            };
            assert!(
                same,
                "{what}: datagram {i} differs:\nsite     {x:?}\nservices {y:?}"
            );
        }
        assert_eq!(sent_a.len(), sent_b.len(), "{what}: datagrams sent");
        // A stand-in for the plant: the robot moves as commanded.
        pose = pose.advance(tick_a.twist, 0.05);
    }
    Reached {
        sent: sent_a.len(),
        refused: refused_a,
        reasons,
    }
}

const NOTHING_SEEN: f64 = teleop::remote::NOTHING_SEEN_CM;

#[test]
fn the_services_run_the_simulations_remote_site_exactly() {
    for arch in Architecture::ALL {
        let mut reasons = Vec::new();
        for seed in [1, 2] {
            let r = run_both(arch, seed);
            assert!(r.sent > 100, "{arch} seed {seed}: {} datagrams", r.sent);
            assert!(r.refused > 0, "{arch} seed {seed}: no stale command");
            reasons.extend(r.reasons);
        }
        // The sequence reached every rule the architecture has: each reason for a new epoch.
        let mut expected = vec![ResyncReason::OperatorStop, ResyncReason::NewSession];
        // Without clock sync a command is dated at its arrival: only a queue ages it.
        if arch.uses_filter() {
            expected.push(ResyncReason::StaleCommand);
        }
        if arch.uses_path_follower() {
            expected.push(ResyncReason::MissingCommand);
        }
        if arch.uses_guard() {
            expected.push(ResyncReason::Blocked);
        }
        for reason in expected {
            assert!(
                reasons.contains(&reason),
                "{arch}: no new epoch for {reason:?} in {reasons:?}"
            );
        }
    }
}
