//! `yonder run operator`: the local site on the operator's PC (spec §5, §9, §10). Every T it
//! places the virtual robot at the posture estimator's P_e(i), asks the operator (the
//! scenario's, or the keyboard) for u_r(i) and sends it to the robot's gateway; it applies the
//! delayed feedback as it arrives, builds the supervisor's obstacle cells, keeps the clocks in
//! sync with four-stamp pings, shows a live status line, and at the end writes a run report with
//! the same metrics as `yonder experiment`. With `--web ADDR` it also serves the browser
//! console (`web/`), fed by [`snapshot`]s through a bounded queue.
//!
//! The link: it hand-shakes with the robot (the operator's end of `link`: the robot's public
//! key from the config, this operator's key pair) before it issues anything, and says what is
//! wrong within `link-timeout-ms` if no session comes up: no answer, refused (unknown key),
//! answers that do not authenticate, a send error. With no session ever established it exits
//! with an error. An operator stop (the scenario's, or the space bar at once) is resent every
//! ping period until the robot acknowledges it; the status line shows it.

pub mod config;
pub mod keyboard;
pub mod snapshot;
pub mod web;

use crate::clock::MonotonicClock;
use crate::link::clocksync::ClockSample;
use crate::link::keys::{Psk, SecretKey};
use crate::link::wire::{self, Drive, INIT_LEN, Message, NoticeReason};
use crate::link::{ClockSync, ClockSyncCounters, OperatorEvent, OperatorLink, Phase, RxCounters};
use crate::scenario_io::load_scenario;
use crate::shutdown::Shutdown;
use anyhow::Context;
use config::{Input, OperatorConfig};
use hdrhistogram::Histogram;
use keyboard::{KeyParser, KeyboardOperator, RawTerminal};
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use teleop::local::{FeedbackIn, LocalSite, LocalStep, Outgoing, StopState};
use teleop::operator::{Operator, OperatorAction, OperatorView};
use teleop::scenario::Scenario;
use teleop::sim::{
    Architecture, CommandRecord, LocalRecord, Metrics, PacketRecord, ScenarioOperator, TickRecord,
    Trace, fmt_opt,
};
use teleop::time::Clock;
use teleop::time::s_to_ns;
use teleop::{Pose, Twist};

#[derive(Debug, clap::Args)]
pub struct OperatorArgs {
    /// Drive with the arrow keys instead of the scenario's operator.
    #[arg(long)]
    pub keyboard: bool,
    /// Serve the browser console on this address (e.g. 127.0.0.1:8080; overrides
    /// `[operator] web`). Any address but loopback needs the token printed at start.
    #[arg(long, value_name = "ADDR")]
    pub web: Option<SocketAddr>,
    /// Record the operator's site into this MCAP file (overrides `[operator] record`; an
    /// existing file is never overwritten).
    #[arg(long, value_name = "FILE")]
    pub record: Option<std::path::PathBuf>,
    /// Serve the recording's channels live to Foxglove on this address (e.g.
    /// 127.0.0.1:8765; overrides `[operator] foxglove`). Loopback unless --foxglove-public.
    #[arg(long, value_name = "ADDR")]
    pub foxglove: Option<SocketAddr>,
    /// Allow --foxglove on an address other than loopback (the view has no access control).
    #[arg(long)]
    pub foxglove_public: bool,
}

/// The operator's decision source.
pub enum Driver {
    Scenario(ScenarioOperator),
    Keyboard(KeyboardOperator),
    /// The browser console, in front of the scenario's operator or the keyboard.
    Console(Box<web::ConsoleOperator>),
    /// Any other operator (tests, tools).
    Other(Box<dyn Operator + Send>),
}

impl Driver {
    /// A key typed in the terminal.
    pub fn terminal_key(&mut self, key: keyboard::Key) {
        match self {
            Driver::Keyboard(k) => k.press(key),
            Driver::Console(c) => c.terminal_key(key),
            Driver::Scenario(_) | Driver::Other(_) => {}
        }
    }
}

impl std::fmt::Debug for Driver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Driver::Scenario(_) => "Driver::Scenario",
            Driver::Keyboard(_) => "Driver::Keyboard",
            Driver::Console(_) => "Driver::Console",
            Driver::Other(_) => "Driver::Other",
        })
    }
}

impl Operator for Driver {
    fn next_command(&mut self, i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction {
        match self {
            Driver::Scenario(o) => o.next_command(i, pe, view),
            Driver::Keyboard(k) => k.next_command(i, pe, view),
            Driver::Console(c) => c.next_command(i, pe, view),
            Driver::Other(o) => o.next_command(i, pe, view),
        }
    }
}

/// One received feedback, kept for the report and the recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackRecord {
    pub j: u32,
    pub epoch: u64,
    pub pose: Pose,
    /// The five IR ranges d_r(j) (cm).
    pub ranges_cm: [f64; 5],
    /// When the robot measured the posture, on this PC's clock (None before clock sync).
    pub measured_local_ns: Option<i64>,
    pub received_ns: i64,
    pub flags: u32,
}

/// One clock-sync exchange with the gateway: the four stamps of a pong (t1, t4 this PC's
/// clock; t2, t3 the robot's), its round trip, and the offset estimated after it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockExchange {
    pub t_ns: [i64; 4],
    pub rtt_ns: i64,
    /// Robot clock − operator clock, as estimated after this exchange (None before one).
    pub offset_ns: Option<i64>,
}

/// One clock-sync ping to the gateway, and the round trip of its pong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PingRecord {
    /// When it was sent (t1, this PC's clock).
    pub sent_ns: i64,
    /// (t4 − t1) − (t3 − t2) of its pong; `None` if no usable pong came.
    pub rtt_ns: Option<i64>,
}

/// The live state the status line shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Status {
    pub link_up: bool,
    /// Where the link's handshake stands.
    pub phase: Phase,
    /// Where the operator's last stop stands: driving, pending (resent until acknowledged),
    /// acknowledged by the robot.
    pub stop: StopState,
    /// Who drives the robot, from its health summary (`None` before the first).
    pub drive: Option<Drive>,
    /// The robot's `[control] on-link-silence` (ms after which it stops; 0: it finishes its
    /// path), from its health summary.
    pub silence_stop_ms: Option<u32>,
    pub rtt_ns: Option<i64>,
    pub offset_ns: Option<i64>,
    pub last_issued: Option<u32>,
    pub last_feedback: Option<u32>,
    pub path_error_cm: Option<f64>,
    pub epoch: u64,
    pub resyncs: u64,
    pub notices: u64,
    pub last_notice: Option<NoticeReason>,
    pub robot_rtt_us: Option<u32>,
    pub loop_overruns: u32,
}

impl Default for Status {
    fn default() -> Self {
        Status {
            link_up: false,
            phase: Phase::Connecting,
            stop: StopState::Driving,
            drive: None,
            silence_stop_ms: None,
            rtt_ns: None,
            offset_ns: None,
            last_issued: None,
            last_feedback: None,
            path_error_cm: None,
            epoch: 0,
            resyncs: 0,
            notices: 0,
            last_notice: None,
            robot_rtt_us: None,
            loop_overruns: 0,
        }
    }
}

/// What is wrong with a link that never came up, as the operator tells the person.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkProblem {
    /// Sending to the gateway failed (the OS error, e.g. connection refused: nothing listens).
    SendFailed(String),
    /// The robot refused this operator's key.
    Refused,
    /// Answers came that did not authenticate as the robot's key with this pre-shared key.
    BadAnswers(u64),
    /// No answer at all to this many handshakes.
    NoAnswer(u64),
}

/// One datagram that carried an operator stop (a first send or a resend).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StopRecord {
    pub stop_id: u32,
    pub sent_ns: i64,
}

/// The local site and its link, without the socket.
#[derive(Debug)]
pub struct OperatorCore {
    pub local: LocalSite,
    pub driver: Driver,
    link: OperatorLink,
    clock: ClockSync,
    gateway: SocketAddr,
    /// Datagrams from any other address, ignored.
    pub foreign: u64,
    last_rx_ns: Option<i64>,
    link_timeout_ns: i64,
    ping_period_ns: i64,
    next_ping_ns: i64,
    /// Datagrams that could not be sent for want of a session.
    pub unsent: u64,
    /// The robot announced its epoch for this run (a re-synchronising feedback came).
    pub announced: bool,
    /// The first send error, if sending failed.
    pub send_error: Option<String>,
    /// Every datagram that carried a stop, and when each stop was acknowledged.
    pub stop_sends: Vec<StopRecord>,
    pub stop_acks: Vec<(u32, i64)>,
    /// What the report needs.
    pub commands: Vec<CommandRecord>,
    /// The epoch each of `commands` was issued in (the record itself has none).
    pub command_epochs: Vec<u64>,
    pub feedback: Vec<FeedbackRecord>,
    /// Every usable pong, in arrival order.
    pub exchanges: Vec<ClockExchange>,
    pub local_steps: Vec<LocalRecord>,
    pub notices: Vec<(i64, wire::Notice)>,
    /// Every ping sent, in send order, with its round trip.
    pub pings: Vec<PingRecord>,
    pub health: Option<wire::Health>,
    pub status: Status,
    /// Round-trip time of every clock-sync exchange with the gateway (ns): the histogram has
    /// a fixed size, so a long run costs no memory.
    pub clock_rtt: Histogram<u64>,
    /// Virtual posture at issue, by command index, for the path error of the status line.
    issued: std::collections::BTreeMap<u32, Pose>,
    /// One-way delays and downlink loss, for the console.
    pub figures: snapshot::LinkFigures,
}

impl OperatorCore {
    pub fn new(
        cfg: &OperatorConfig,
        scenario: &Scenario,
        (secret, psk): (SecretKey, Option<Psk>),
        driver: Option<Driver>,
    ) -> anyhow::Result<Self> {
        let f = &scenario.file;
        let mut est = f.local.estimator;
        est.period_s = f.local.period_s;
        let arch = cfg.architecture;
        let supervisor =
            (arch == Architecture::Final).then_some((f.local.supervisor, f.remote.sensors));
        let local = LocalSite::new(
            est,
            arch != Architecture::Direct,
            supervisor,
            scenario.virtual_map.clone(),
            scenario.start(),
        )
        .map_err(|v| anyhow::anyhow!("{}:\n{v}", cfg.section.scenario.display()))?;
        let driver = match driver {
            Some(d) => d,
            None => Driver::Scenario(ScenarioOperator::new(scenario, &local.view(0))),
        };
        let s = &cfg.section;
        let link_timeout_ns = i64::try_from(s.link_timeout_ms).unwrap_or(1000) * 1_000_000;
        let ping_period_ns = i64::try_from(s.ping_period_ms).unwrap_or(500) * 1_000_000;
        let mut local = local;
        local.set_stop_resend_ns(ping_period_ns);
        let link = OperatorLink::new(secret, cfg.robot_key, psk, s.link, link_timeout_ns)
            .ok_or_else(|| {
                anyhow::anyhow!("operator: the operating system's random source failed")
            })?;
        Ok(Self {
            local,
            driver,
            link,
            clock: ClockSync::new(s.clock),
            gateway: cfg.gateway,
            foreign: 0,
            last_rx_ns: None,
            link_timeout_ns,
            ping_period_ns,
            next_ping_ns: 0,
            unsent: 0,
            announced: false,
            send_error: None,
            stop_sends: Vec::with_capacity(64),
            stop_acks: Vec::with_capacity(64),
            commands: Vec::with_capacity(4096),
            command_epochs: Vec::with_capacity(4096),
            feedback: Vec::with_capacity(4096),
            exchanges: Vec::with_capacity(4096),
            local_steps: Vec::with_capacity(4096),
            notices: Vec::new(),
            pings: Vec::with_capacity(4096),
            health: None,
            status: Status::default(),
            clock_rtt: crate::health::new_histogram(),
            issued: Default::default(),
            figures: Default::default(),
        })
    }

    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// The operator's end of the link.
    pub fn link(&self) -> &OperatorLink {
        &self.link
    }

    fn seal(&mut self, msg: &Message, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        match self.link.seal(msg, now_ns, out) {
            Ok(n) => Some(n),
            Err(_) => {
                self.unsent += 1;
                None
            }
        }
    }

    /// A handshake initiation to send now, if one is due (first, retry, rekey, after silence);
    /// `unix_ns` is the wall clock.
    pub fn handshake(
        &mut self,
        now_ns: i64,
        unix_ns: u64,
        out: &mut [u8; INIT_LEN],
    ) -> anyhow::Result<bool> {
        Ok(self.link.poll(now_ns, unix_ns, out)?)
    }

    /// A send to the gateway failed with `e`: remembered for the diagnosis.
    pub fn send_failed(&mut self, e: &std::io::Error) {
        if self.send_error.is_none() {
            self.send_error = Some(e.to_string());
        }
    }

    /// What is wrong, if no session was ever established `since_ns` ago and the link timeout
    /// has passed: the first thing the operator tells the person.
    pub fn problem(&self, since_ns: i64, now_ns: i64) -> Option<LinkProblem> {
        if self.link.ever_established() {
            return None;
        }
        if self.link.phase() == Phase::Refused {
            return Some(LinkProblem::Refused);
        }
        if now_ns - since_ns < self.link_timeout_ns {
            return None;
        }
        if let Some(e) = &self.send_error {
            return Some(LinkProblem::SendFailed(e.clone()));
        }
        if self.link.bad_answers > 0 {
            return Some(LinkProblem::BadAnswers(self.link.bad_answers));
        }
        Some(LinkProblem::NoAnswer(self.link.initiations))
    }

    /// The message for `p`, with what to do.
    pub fn explain(&self, p: &LinkProblem, timeout_ms: u64) -> String {
        let robot = self.link.robot_key();
        let fp = robot.fingerprint();
        match p {
            LinkProblem::SendFailed(e) => format!(
                "cannot reach the gateway at {}: {e}. Is the robot's gateway running there \
                 ([gateway] listen), and is this address right?",
                self.gateway
            ),
            LinkProblem::Refused => format!(
                "the robot at {} refused this operator's key: add it to the robot's \
                 [gateway] operators (`yonder keygen --check` on this PC prints the line)",
                self.gateway
            ),
            LinkProblem::BadAnswers(n) => format!(
                "{n} answer(s) from {} did not authenticate as the robot with public key \
                 fingerprint {fp}: psk-file must be the robot's pre-shared key (or absent if \
                 the robot has none), and robot-public-key the robot's key",
                self.gateway
            ),
            LinkProblem::NoAnswer(n) => format!(
                "no answer from the gateway at {} within {timeout_ms} ms ({n} handshake(s) \
                 sent). Check that the robot's gateway runs and listens there ([gateway] \
                 listen), that UDP reaches it, and that robot-public-key is the robot's: the \
                 gateway answers only handshakes made for its key, and this operator expects \
                 the robot key with fingerprint {fp}",
                self.gateway
            ),
        }
    }

    /// An operator stop now (a key, a button): the datagram to send, if a stop was not
    /// already outstanding.
    pub fn stop_now(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        let o = self.local.stop(now_ns)?;
        self.send_outgoing(o, now_ns, out)
    }

    /// The outstanding stop again, when its resend is due (every ping period, until the
    /// robot acknowledges it).
    pub fn stop_due(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        let o = self.local.stop_due(now_ns)?;
        self.send_outgoing(o, now_ns, out)
    }

    fn send_outgoing(&mut self, o: Outgoing, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        let Outgoing::Stop { epoch, stop_id, .. } = o else {
            return None;
        };
        self.stop_sends.push(StopRecord {
            stop_id,
            sent_ns: now_ns,
        });
        self.status.stop = self.local.stop_state();
        self.seal(&Message::Stop(wire::Stop { epoch, stop_id }), now_ns, out)
    }

    fn note_stop_ack(&mut self, ack: u32, now_ns: i64) {
        let before = self.local.stop_state();
        self.local.on_stop_ack(ack);
        let after = self.local.stop_state();
        if before != after
            && let StopState::Acknowledged { stop_id } = after
        {
            self.stop_acks.push((stop_id, now_ns));
        }
        self.status.stop = after;
    }

    /// One local step at `now_ns`: the datagram to send, if any.
    pub fn step(&mut self, now_ns: i64, out: &mut [u8]) -> (LocalStep, Option<usize>) {
        let step = self.local.step(now_ns, &mut self.driver);
        self.local_steps.push(LocalRecord {
            i: step.i,
            t_ns: now_ns,
            virtual_pose: step.virtual_pose,
            feedback_applied: step.feedback_applied,
            occupied_cells: step.occupied_cells,
        });
        if step.resynced {
            self.status.resyncs += 1;
        }
        let msg = match step.outgoing {
            Outgoing::Command {
                index,
                epoch,
                after_stop,
                twist,
                issue_ns,
            } => {
                self.commands.push(CommandRecord {
                    k: index,
                    twist,
                    issue_ns,
                    virtual_pose: step.virtual_pose,
                    arrival_ns: None,
                    emit_ns: None,
                    start_ns: None,
                    start_pose: None,
                });
                self.command_epochs.push(epoch);
                self.issued.insert(index, step.virtual_pose);
                self.status.last_issued = Some(index);
                Some(Message::Command(wire::Command {
                    index,
                    after_stop,
                    epoch,
                    v_cm_s: twist.v,
                    omega_rad_s: twist.omega,
                    issue_ns,
                }))
            }
            o @ Outgoing::Stop { .. } => {
                let n = self.send_outgoing(o, now_ns, out);
                self.status.epoch = self.local.epoch();
                return (step, n);
            }
            Outgoing::Hold | Outgoing::Nothing => None,
        };
        self.status.epoch = self.local.epoch();
        self.status.stop = self.local.stop_state();
        let n = msg.and_then(|m| self.seal(&m, now_ns, out));
        (step, n)
    }

    /// A ping, when due (and a session is up).
    pub fn ping(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        if !self.link.can_send(now_ns) {
            return None;
        }
        // Further away than a period: the clock jumped back; ping now rather than after the
        // jump's length.
        if now_ns < self.next_ping_ns && self.next_ping_ns - now_ns <= self.ping_period_ns {
            return None;
        }
        self.next_ping_ns = now_ns + self.ping_period_ns;
        let n = self.seal(&Message::Ping(wire::Ping { t1_ns: now_ns }), now_ns, out)?;
        self.pings.push(PingRecord {
            sent_ns: now_ns,
            rtt_ns: None,
        });
        Some(n)
    }

    /// One datagram from the network. Returns the length of a reply to send, if any.
    pub fn on_datagram(
        &mut self,
        bytes: &[u8],
        from: SocketAddr,
        now_ns: i64,
        out: &mut [u8],
    ) -> Option<usize> {
        if from != self.gateway {
            // Only the configured gateway speaks for the robot.
            self.foreign += 1;
            return None;
        }
        let decoded = match self.link.receive(bytes, now_ns) {
            OperatorEvent::Message(d) => d,
            OperatorEvent::Established { first } => {
                if first {
                    tracing::info!(
                        "session with the robot at {} established (robot key fingerprint {})",
                        self.gateway,
                        self.link.robot_key().fingerprint()
                    );
                }
                self.status.phase = Phase::Established;
                // A session's counters start at 0: the console's loss figures restart.
                self.figures.on_new_session(0);
                // The first datagram of the session confirms it at the robot: a ping, which
                // also starts the clock sync at once.
                self.next_ping_ns = now_ns;
                return self.ping(now_ns, out);
            }
            OperatorEvent::Refused => {
                self.status.phase = Phase::Refused;
                tracing::error!(
                    "the robot at {} refused this operator's key: it is not on its [gateway] \
                     operators",
                    self.gateway
                );
                return None;
            }
            OperatorEvent::Cookie => {
                tracing::debug!("the gateway is under load: hand-shaking again with its cookie");
                return None;
            }
            OperatorEvent::Dropped(_) => return None,
        };
        self.figures.on_accepted(decoded.header.counter);
        self.last_rx_ns = Some(now_ns);
        match decoded.msg {
            Message::Feedback(f) => {
                let pose = Pose::new(f.x_cm, f.y_cm, f.theta_rad);
                let measured_local = self.clock.remote_to_local_ns(f.pose_ns);
                self.note_stop_ack(f.stop_ack, now_ns);
                self.announced |= f.flags & wire::FLAG_RESYNC != 0;
                self.local.on_feedback(
                    &FeedbackIn {
                        j: f.j,
                        epoch: f.epoch,
                        stop_ack: f.stop_ack,
                        pose,
                        ranges: f.ranges_cm,
                        measured_ns: measured_local.unwrap_or(now_ns),
                        resync: f.flags & wire::FLAG_RESYNC != 0,
                    },
                    now_ns,
                );
                if f.flags & wire::FLAG_RESYNC == 0 {
                    self.feedback.push(FeedbackRecord {
                        j: f.j,
                        epoch: f.epoch,
                        pose,
                        ranges_cm: f.ranges_cm,
                        measured_local_ns: measured_local,
                        received_ns: now_ns,
                        flags: f.flags,
                    });
                    self.status.last_feedback = Some(f.j);
                    self.status.path_error_cm = self.issued.get(&f.j).map(|pe| pe.distance(pose));
                }
                None
            }
            Message::Ping(p) => {
                // Sent right away: the hold time t3 − t2 is the microseconds of this call.
                let pong = Message::Pong(wire::Pong {
                    t1_ns: p.t1_ns,
                    t2_ns: now_ns,
                    t3_ns: now_ns,
                });
                self.seal(&pong, now_ns, out)
            }
            Message::Pong(p) => {
                let sample = ClockSample::from_stamps(p.t1_ns, p.t2_ns, p.t3_ns, now_ns);
                if let Ok(s) = &sample {
                    self.clock_rtt
                        .saturating_record(u64::try_from(s.rtt_ns).unwrap_or(0));
                }
                self.clock.on_exchange(p.t1_ns, p.t2_ns, p.t3_ns, now_ns);
                if let Ok(s) = &sample {
                    self.exchanges.push(ClockExchange {
                        t_ns: [p.t1_ns, p.t2_ns, p.t3_ns, now_ns],
                        rtt_ns: s.rtt_ns,
                        offset_ns: self.clock.offset_ns(),
                    });
                }
                self.figures
                    .on_exchange([p.t1_ns, p.t2_ns, p.t3_ns, now_ns], self.clock.offset_ns());
                if let Ok(s) = ClockSample::from_stamps(p.t1_ns, p.t2_ns, p.t3_ns, now_ns)
                    && let Some(r) = self.pings.iter_mut().rev().find(|r| r.sent_ns == p.t1_ns)
                {
                    r.rtt_ns = r.rtt_ns.or(Some(s.rtt_ns));
                }
                None
            }
            Message::Health(h) => {
                self.status.robot_rtt_us =
                    (h.link_rtt_us != wire::NO_DATA_US).then_some(h.link_rtt_us);
                self.status.loop_overruns = h.loop_overruns;
                self.status.drive = Some(h.drive);
                self.status.silence_stop_ms = Some(h.silence_stop_ms);
                self.note_stop_ack(h.stop_ack, now_ns);
                self.health = Some(h);
                None
            }
            Message::Notice(n) => {
                self.status.notices += 1;
                self.status.last_notice = Some(n.reason);
                self.notices.push((now_ns, n));
                None
            }
            Message::Command(_) | Message::Stop(_) => None,
        }
    }

    /// Whether a datagram came from the gateway within `link-timeout-ms`.
    pub fn link_up(&self, now_ns: i64) -> bool {
        self.last_rx_ns
            .is_some_and(|t| now_ns - t <= self.link_timeout_ns)
    }

    /// Of the pings sent in the last minute: (unanswered after `timeout_ns`, sent).
    pub fn pings_unanswered(&self, now_ns: i64, timeout_ns: i64) -> (u64, u64) {
        let (mut lost, mut sent) = (0, 0);
        for p in self.pings.iter().rev() {
            if now_ns - p.sent_ns > 60_000_000_000 {
                break;
            }
            sent += 1;
            if p.rtt_ns.is_none() && now_ns - p.sent_ns > timeout_ns {
                lost += 1;
            }
        }
        (lost, sent)
    }

    /// Refreshes the link part of the status.
    pub fn update_status(&mut self, now_ns: i64) {
        self.status.phase = self.link.phase();
        self.status.stop = self.local.stop_state();
        self.status.link_up = self.link_up(now_ns);
        self.status.rtt_ns = self.clock.rtt_ns();
        self.status.offset_ns = self.clock.offset_ns();
    }

    /// The run as a simulation trace, so that the report has `yonder experiment`'s metrics.
    pub fn trace(&self, scenario: &Scenario) -> Trace {
        let mut commands = self.commands.clone();
        let mut ticks = Vec::with_capacity(self.feedback.len());
        let mut rl = Vec::with_capacity(self.feedback.len());
        for f in &self.feedback {
            if let Ok(pos) = commands.binary_search_by_key(&f.j, |c| c.k) {
                let c = &mut commands[pos];
                if c.start_ns.is_none() {
                    c.start_ns = Some(f.measured_local_ns.unwrap_or(f.received_ns));
                    c.start_pose = Some(f.pose);
                }
            }
            ticks.push(TickRecord {
                t_ns: f.measured_local_ns.unwrap_or(f.received_ns),
                pose: f.pose,
                target: Twist::ZERO,
                executed: Twist::ZERO,
                active: Some(f.j),
                backlog: 0,
                min_range_cm: 40.0,
                forward_cap_cm_s: f64::INFINITY,
                lateral_error_cm: 0.0,
                colliding: false,
            });
            rl.push(PacketRecord {
                index: f.j,
                send_ns: f.measured_local_ns.unwrap_or(f.received_ns),
                arrival_ns: Some(f.received_ns),
            });
        }
        let lr = self
            .commands
            .iter()
            .map(|c| PacketRecord {
                index: c.k,
                send_ns: c.issue_ns,
                arrival_ns: None,
            })
            .collect();
        let mut cells = Vec::new();
        if let Some(s) = self.local.supervisor() {
            s.for_each_cell(|p, q, _| cells.push((p, q)));
            cells.sort_unstable();
        }
        let goals = scenario.file.operator.goal_points();
        Trace {
            commands,
            ticks,
            local: self.local_steps.clone(),
            local_to_remote: lr,
            remote_to_local: rl,
            cells_hit: cells,
            goals,
            resyncs: self.status.resyncs as u32,
            remote_period_ns: s_to_ns(scenario.file.remote.robot.period_s),
            local_period_ns: s_to_ns(scenario.file.local.period_s),
            ..Trace::default()
        }
    }
}

/// The status line.
pub fn status_line(s: &Status) -> String {
    let ms = |ns: Option<i64>| ns.map_or("-".to_string(), |n| format!("{:.1}", n as f64 / 1e6));
    let backlog = match (s.last_issued, s.last_feedback) {
        (Some(i), Some(j)) => i.saturating_sub(j).to_string(),
        (Some(i), None) => (i + 1).to_string(),
        _ => "0".into(),
    };
    let stop = match s.stop {
        StopState::Driving => String::new(),
        StopState::Pending { .. } => " | STOPPING, not yet acknowledged".into(),
        StopState::Acknowledged { .. } => " | STOPPED, acknowledged".into(),
    };
    let drive = match s.drive {
        Some(Drive::Other) => " | another operator drives",
        Some(Drive::Nobody) => " | nobody drives",
        _ => "",
    };
    let silence = match s.silence_stop_ms {
        Some(0) => " | on silence: finish path".to_string(),
        Some(ms) => format!(" | on silence: stop after {ms} ms"),
        None => String::new(),
    };
    let link = match (s.phase, s.link_up) {
        (Phase::Refused, _) => "REFUSED",
        (Phase::Connecting, _) => "CONNECTING",
        (Phase::Established, true) => "up  ",
        (Phase::Established, false) => "DOWN",
    };
    format!(
        "link {} rtt {} ms offset {} ms | cmd {} backlog {} | err {} cm | epoch {} resyncs {} | notices {}{}{stop}{drive}{silence}",
        link,
        ms(s.rtt_ns),
        ms(s.offset_ns),
        s.last_issued.map_or("-".into(), |i| i.to_string()),
        backlog,
        s.path_error_cm.map_or("-".into(), |e| format!("{e:.1}")),
        s.epoch,
        s.resyncs,
        s.notices,
        s.last_notice
            .map_or(String::new(), |r| format!(" (last: {r:?})")),
    )
}

/// Everything one operator run produced.
#[derive(Debug)]
pub struct OperatorRun {
    pub metrics: Metrics,
    pub trace: Trace,
    pub notices: Vec<wire::Notice>,
    /// Every clock-sync ping with its round trip: the link's latency as the operator saw it.
    pub pings: Vec<PingRecord>,
    pub dropped_datagrams: u64,
    /// Every datagram that carried a stop (first sends and resends), and when each stop was
    /// acknowledged by the robot.
    pub stop_sends: Vec<StopRecord>,
    pub stop_acks: Vec<(u32, i64)>,
    /// Handshakes sent and sessions established (rekeys included).
    pub initiations: u64,
    pub sessions: u64,
    /// The clock synchronisation's counters at the end (steps = clock jumps detected).
    pub clock: ClockSyncCounters,
    /// Times the issue schedule was re-anchored because the operator's clock jumped.
    pub schedule_jumps: u32,
    /// What the receiver did with every datagram from the gateway's address: accepted, and
    /// dropped by reason (`dropped_datagrams` is their total).
    pub rx: RxCounters,
    /// Datagrams from any other address, ignored.
    pub foreign: u64,
    /// The epoch each command of `trace.commands` was issued in, in the same order.
    pub command_epochs: Vec<u64>,
    /// Round-trip time of every clock-sync exchange (ns).
    pub clock_rtt: Histogram<u64>,
    /// The clock-sync estimate at the end: best round trip of its window and offset (ns).
    pub clock_rtt_best_ns: Option<i64>,
    pub clock_offset_ns: Option<i64>,
    /// How late each local step ran after its scheduled time iT (ns): the issue-time jitter.
    pub issue_lateness: Histogram<u64>,
    /// How late the loop woke after each sleep (ns).
    pub wake_lateness: Histogram<u64>,
    /// Feedback received (resynchronising ones aside) and clock-sync exchanges completed.
    pub feedback_received: usize,
    pub clock_exchanges: usize,
    /// What the site recording wrote, when `record` or `foxglove` was set.
    pub recorded: Option<crate::recording::operator::Summary>,
}

/// How far the clock may run past the next step before the schedule counts as broken by a
/// clock jump rather than by a late wake-up (in periods).
const SCHEDULE_JUMP_PERIODS: i64 = 10;

/// Runs the operator until the scenario (or the keyboard) is done, `shutdown` is requested,
/// or the issue window closes. `report` prints the table at the end.
pub fn run_with(
    cfg: &OperatorConfig,
    keyboard: bool,
    shutdown: &Shutdown,
) -> anyhow::Result<OperatorRun> {
    run_with_clock(cfg, keyboard, shutdown, &MonotonicClock)
}

/// [`run_with`] on `clock`: every stamp the operator sends or compares comes from it, and the
/// issue schedule follows it. `CLOCK_MONOTONIC` never jumps, but the operator PC's clock as the
/// robot sees it does (suspend and resume, a migrated VM); tests pass a clock that jumps. A
/// jump is absorbed, not replayed: forward, the schedule restarts at the new time instead of
/// issuing the missed periods in a burst; backward, it restarts at once instead of falling
/// silent for the jump's length. The index sequence continues either way, so no command is
/// sent twice or skipped.
pub fn run_with_clock(
    cfg: &OperatorConfig,
    keyboard: bool,
    shutdown: &Shutdown,
    clock: &dyn Clock,
) -> anyhow::Result<OperatorRun> {
    let console = ConsoleOptions {
        addr: cfg.web,
        keep_open: false,
    };
    run_operator(cfg, keyboard, shutdown, clock, console)
}

/// The browser console beside the loop.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConsoleOptions {
    /// Serve it on this address; None: no console.
    pub addr: Option<SocketAddr>,
    /// When the scenario's operator finishes, publish the report and keep issuing (the console
    /// holds the robot still until a person drives from the page) until shutdown.
    pub keep_open: bool,
}

/// The console's operator in front of `core`'s driver, with the scenario's waypoint
/// parameters (or the defaults) for clicked goals.
fn console_driver(
    core: &mut OperatorCore,
    scenario: &Scenario,
    keep_open: bool,
) -> web::ConsoleLimits {
    let robot = scenario.file.remote.robot;
    let limits = web::ConsoleLimits {
        v_cm_s: robot.v_max_cm_s,
        omega_rad_s: robot.omega_max_rad_s.min(CONSOLE_OMEGA_RAD_S),
    };
    let mut waypoint = match &scenario.file.operator {
        teleop::scenario::OperatorSpec::Waypoint { params, .. } => *params,
        _ => teleop::operator::WaypointParams::default(),
    };
    waypoint.period_s = scenario.file.local.period_s;
    waypoint.cruise_v_cm_s = waypoint.cruise_v_cm_s.min(robot.v_max_cm_s);
    let base = std::mem::replace(
        &mut core.driver,
        Driver::Keyboard(KeyboardOperator::new(0.0, 0.0)),
    );
    core.driver = Driver::Console(Box::new(web::ConsoleOperator::new(
        base,
        keep_open,
        robot.v_max_cm_s,
        robot.omega_max_rad_s,
        limits,
        waypoint,
    )));
    limits
}

/// Largest turn rate of held driving in the console (rad/s): a full stick turns at most this
/// fast, however fast the robot could (Table 4.4's 6 rad/s is hard to steer by hand).
const CONSOLE_OMEGA_RAD_S: f64 = 2.5;

/// [`run_with_clock`] with the browser console as `console` says.
pub fn run_operator(
    cfg: &OperatorConfig,
    keyboard: bool,
    shutdown: &Shutdown,
    clock: &dyn Clock,
    console: ConsoleOptions,
) -> anyhow::Result<OperatorRun> {
    let scenario = load_scenario(&cfg.section.scenario)?;
    let keyboard = keyboard || cfg.section.input == Input::Keyboard;
    let robot = scenario.file.remote.robot;
    let driver = keyboard.then(|| {
        Driver::Keyboard(KeyboardOperator::new(
            robot.v_max_cm_s,
            robot.omega_max_rad_s,
        ))
    });
    run_driven(cfg, &scenario, driver, shutdown, clock, console)
}

/// [`run_with_clock`] with `driver` deciding instead of the scenario's operator.
pub fn run_with_driver(
    cfg: &OperatorConfig,
    driver: Driver,
    shutdown: &Shutdown,
    clock: &dyn Clock,
) -> anyhow::Result<OperatorRun> {
    let scenario = load_scenario(&cfg.section.scenario)?;
    let console = ConsoleOptions {
        addr: cfg.web,
        keep_open: false,
    };
    run_driven(cfg, &scenario, Some(driver), shutdown, clock, console)
}

/// The wall clock in Unix ns (0 before 1970): the handshake's timestamp.
pub fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn run_driven(
    cfg: &OperatorConfig,
    scenario: &Scenario,
    driver: Option<Driver>,
    shutdown: &Shutdown,
    clock: &dyn Clock,
    console: ConsoleOptions,
) -> anyhow::Result<OperatorRun> {
    let monotonic_ns = || clock.now_ns();
    let s = &cfg.section;
    let keys = cfg.load_keys()?;
    let own_fingerprint = keys.0.public().fingerprint();
    let keyboard = matches!(driver, Some(Driver::Keyboard(_)));
    let mut core = OperatorCore::new(cfg, scenario, keys, driver)?;
    let socket =
        UdpSocket::bind(cfg.bind).with_context(|| format!("operator: binding {}", cfg.bind))?;
    // Connected: the kernel passes only the gateway's datagrams, and reports what ICMP says
    // about the gateway's address (nothing listens there) as send errors.
    socket.connect(cfg.gateway).with_context(|| {
        format!(
            "operator: cannot address the gateway {} from {}",
            cfg.gateway, cfg.bind
        )
    })?;
    socket.set_nonblocking(true)?;
    tracing::info!(
        "hand-shaking with the robot at {}, expecting its key with fingerprint {}; this \
         operator's key has fingerprint {own_fingerprint}",
        cfg.gateway,
        cfg.robot_key.fingerprint()
    );
    let timeout_ns = i64::try_from(s.link_timeout_ms).unwrap_or(1000) * 1_000_000;
    // The one snapshot source of the loop: the console and the recording take from it.
    let mut snapshots = snapshot::SnapshotFanout::new(scenario.file.local.period_s, timeout_ns);
    let mut recording = if s.record.is_some() || cfg.foxglove.is_some() {
        let settings = crate::recording::operator::Settings {
            file: s.record.clone(),
            foxglove: cfg.foxglove,
            config: cfg.source.clone(),
        };
        Some(crate::recording::operator::OperatorRecording::start(
            &settings,
            scenario,
            cfg.architecture,
            monotonic_ns(),
            snapshots.recorder(),
        )?)
    } else {
        None
    };
    let mut web = match console.addr {
        Some(addr) => {
            let limits = console_driver(&mut core, scenario, console.keep_open);
            let c = web::Console::start(
                addr,
                scenario,
                cfg.architecture,
                monotonic_ns(),
                snapshots.console(),
                limits,
            )
            .with_context(|| format!("operator: web = {addr}"))?;
            // The user interface, like the status line: always shown.
            eprintln!("operator: console at {}\r", c.url());
            Some(c)
        }
        None => None,
    };
    let mut terminal = if keyboard {
        Some(RawTerminal::enter().context("operator: keyboard driving needs a terminal on stdin")?)
    } else {
        None
    };
    let mut parser = KeyParser::default();
    let mut buf = [0u8; 2048];
    let mut out = [0u8; 2048];
    let mut init = [0u8; INIT_LEN];
    let send = |core: &mut OperatorCore, bytes: &[u8]| {
        if let Err(e) = socket.send(bytes) {
            core.send_failed(&e);
        }
    };
    // Everything waiting, through the link. An error here is what ICMP said about an
    // earlier send (a connected socket reports it on the next call): nothing listens there.
    let receive = |core: &mut OperatorCore, buf: &mut [u8], out: &mut [u8]| loop {
        match socket.recv(buf) {
            Ok(n) => {
                if let Some(len) = core.on_datagram(&buf[..n], cfg.gateway, monotonic_ns(), out) {
                    send(core, &out[..len]);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                core.send_failed(&e);
                break;
            }
        }
    };
    let run_ns = s_to_ns(s.duration_s.unwrap_or(scenario.file.duration_s));

    // No command is issued before the robot answered and announced the epoch of this run (its
    // first command would be refused as of an older one): the schedule starts with the
    // session. An announcement lost on the way costs a link timeout; the gateway repeats it
    // for a command of an old epoch.
    let connect_start = monotonic_ns();
    let mut established_at: Option<i64> = None;
    let mut told = false;
    loop {
        let now = monotonic_ns();
        if shutdown.is_requested() {
            anyhow::bail!("operator: stopped before a session with the robot was established");
        }
        if let Some(t) = terminal.as_mut() {
            t.poll(&mut parser, |key| core.driver.terminal_key(key));
        }
        if let Some(w) = web.as_mut() {
            w.drain_inputs(&mut core, now);
        }
        let counts = web.as_ref().map(web::Console::counts).unwrap_or_default();
        snapshots.publish(&core, now, snapshot::Phase::Running, false, counts);
        if core.handshake(now, unix_ns_now(), &mut init)? {
            send(&mut core, &init);
        }
        receive(&mut core, &mut buf, &mut out);
        if core.link().ever_established() {
            let at = *established_at.get_or_insert(now);
            if core.announced || now - at >= s_to_ns(s.link_timeout_ms as f64 * 1e-3) {
                break;
            }
        }
        if let Some(p) = core.problem(connect_start, now) {
            let message = core.explain(&p, s.link_timeout_ms);
            if p == LinkProblem::Refused {
                anyhow::bail!("operator: {message}");
            }
            if now - connect_start >= run_ns {
                anyhow::bail!(
                    "operator: no session with the robot was ever established in {:.1} s: {message}",
                    run_ns as f64 * 1e-9
                );
            }
            if !told {
                told = true;
                tracing::error!("{message}; still trying");
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }

    if keyboard {
        crate::errln!("operator: arrow keys change speed and turn rate, space stops, q ends\r");
    }
    let period_ns = s_to_ns(scenario.file.local.period_s);
    let start = monotonic_ns();
    let mut end_issue = if console.keep_open {
        i64::MAX
    } else {
        start + run_ns
    };
    let mut next_step = start;
    let mut done_at: Option<i64> = None;
    let mut next_status = start;
    let mut last_issue = start;
    let mut schedule_jumps = 0u32;
    let mut issue_lateness = crate::health::new_histogram();
    let mut wake_lateness = crate::health::new_histogram();
    let mut wake_at: Option<i64> = None;
    // SAFETY: isatty only inspects the descriptor.
    let tty = unsafe { libc::isatty(2) } == 1;
    loop {
        let now = monotonic_ns();
        if let Some(w) = wake_at {
            wake_lateness.saturating_record(u64::try_from(now - w).unwrap_or(0));
        }
        if shutdown.is_requested() {
            break;
        }
        let mut space = false;
        if let Some(t) = terminal.as_mut() {
            t.poll(&mut parser, |key| {
                space |= key == keyboard::Key::Space;
                core.driver.terminal_key(key);
            });
        }
        if let Some(w) = web.as_mut() {
            // The page's STOP (and its space bar) is the terminal's space: sent at once.
            space |= w.drain_inputs(&mut core, now);
        }
        if space && let Some(len) = core.stop_now(now, &mut out) {
            // At once, not at the next period.
            send(&mut core, &out[..len]);
        }
        receive(&mut core, &mut buf, &mut out);
        if core.handshake(now, unix_ns_now(), &mut init)? {
            send(&mut core, &init);
        }
        if let Some(len) = core.stop_due(now, &mut out) {
            send(&mut core, &out[..len]);
        }
        if let Some(len) = core.ping(now, &mut out) {
            send(&mut core, &out[..len]);
        }
        let off_schedule =
            now < next_step - period_ns || now > next_step + SCHEDULE_JUMP_PERIODS * period_ns;
        if done_at.is_none() && off_schedule {
            // The clock jumped (while issuing, the schedule keeps up with a steady clock): move
            // the schedule, and the windows measured on it, along.
            let jump = now - next_step;
            tracing::warn!(
                "the clock jumped by {:.3} s; the schedule follows it",
                jump as f64 * 1e-9
            );
            schedule_jumps += 1;
            for t in [&mut next_step, &mut next_status, &mut last_issue] {
                *t += jump;
            }
            end_issue = end_issue.saturating_add(jump);
        }
        let issuing = done_at.is_none() && now < end_issue;
        if issuing && now >= next_step {
            issue_lateness.saturating_record(u64::try_from(now - next_step).unwrap_or(0));
            let (step, n) = core.step(next_step, &mut out);
            if let Some(len) = n {
                send(&mut core, &out[..len]);
                last_issue = next_step;
            }
            if step.outgoing == Outgoing::Nothing {
                done_at = Some(now);
            }
            snapshots.on_step(&step, next_step);
            next_step += period_ns;
        }
        if !issuing && done_at.is_none() {
            done_at = Some(now);
        }
        if done_at.is_some() && now > last_issue + s_to_ns(s.drain_s) {
            break;
        }
        let console_active = matches!(&core.driver, Driver::Console(c) if c.active());
        if let Some(w) = web.as_mut()
            && console.keep_open
            && console_active
            && !w.report_sent()
        {
            // The scenario's part of the run is over: its report, while the loop goes on.
            let label = match &core.driver {
                Driver::Console(c) if c.base_done() => "the scenario has finished".to_string(),
                _ => format!(
                    "the scenario was interrupted at command {} when a tab took control",
                    core.local.next_index()
                ),
            };
            w.report(core.trace(scenario), label);
        }
        let phase = if done_at.is_some() {
            snapshot::Phase::Draining
        } else if console_active && console.keep_open {
            snapshot::Phase::ScenarioDone
        } else {
            snapshot::Phase::Running
        };
        let counts = web.as_ref().map(web::Console::counts).unwrap_or_default();
        snapshots.publish(&core, now, phase, false, counts);
        if s.status && now >= next_status {
            core.update_status(now);
            if tty {
                next_status = now + 250_000_000;
                // A closed stderr drops the status line; the operator keeps driving.
                crate::output::write(
                    crate::output::Stream::Stderr,
                    format_args!("\r{}\x1b[K", status_line(&core.status)),
                );
            } else {
                next_status = now + 5_000_000_000;
                crate::errln!("operator: {}", status_line(&core.status));
            }
        }
        let wake = if issuing {
            next_step.min(now + 2_000_000)
        } else {
            now + 2_000_000
        };
        wake_at = Some(wake);
        // Relative: `clock` need not be CLOCK_MONOTONIC.
        std::thread::sleep(std::time::Duration::from_nanos(
            u64::try_from(wake - now).unwrap_or(0),
        ));
    }
    drop(terminal.take());
    core.update_status(monotonic_ns());
    if s.status {
        if tty {
            crate::errln!("\r{}\x1b[K", status_line(&core.status));
        } else {
            crate::errln!("operator: {}", status_line(&core.status));
        }
    }
    let trace = core.trace(scenario);
    let metrics = Metrics::from_trace(cfg.architecture.name(), &trace);
    if let Some(w) = web.as_mut()
        && !w.report_sent()
    {
        w.report(trace.clone(), "the run has ended".into());
    }
    let counts = web.as_ref().map(web::Console::counts).unwrap_or_default();
    snapshots.publish(&core, monotonic_ns(), snapshot::Phase::Ended, true, counts);
    // The run is over and the loop with it: the recording may be waited for, so that it
    // gets every event (the last ones may wait for a free buffer), for at most 5 s.
    let flush_until = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while snapshots.record_behind(&core) && std::time::Instant::now() < flush_until {
        std::thread::sleep(std::time::Duration::from_millis(10));
        snapshots.publish(&core, monotonic_ns(), snapshot::Phase::Ended, true, counts);
    }
    drop(snapshots);
    if let Some(w) = web.take() {
        w.finish(std::time::Duration::from_secs(2));
    }
    let recorded = match recording.take() {
        Some(r) => Some(r.finish()?),
        None => None,
    };
    let rx = core.link().counters();
    Ok(OperatorRun {
        metrics,
        trace,
        notices: core.notices.iter().map(|(_, n)| *n).collect(),
        pings: core.pings.clone(),
        dropped_datagrams: rx.dropped_total(),
        stop_sends: core.stop_sends.clone(),
        stop_acks: core.stop_acks.clone(),
        initiations: core.link().initiations,
        sessions: core.link().sessions,
        clock: core.clock().counters(),
        schedule_jumps,
        rx,
        foreign: core.foreign,
        clock_rtt_best_ns: core.clock().rtt_ns(),
        clock_offset_ns: core.clock().offset_ns(),
        feedback_received: core.feedback.len(),
        clock_exchanges: core.exchanges.len(),
        command_epochs: core.command_epochs,
        clock_rtt: core.clock_rtt,
        issue_lateness,
        wake_lateness,
        recorded,
    })
}

/// `yonder run operator --config FILE [--keyboard]`.
pub fn run(config: &Path, args: &OperatorArgs) -> anyhow::Result<()> {
    let cfg = OperatorConfig::load(config)?;
    let shutdown =
        Shutdown::install_signal_handlers().context("operator: installing signal handlers")?;
    tracing::info!(
        "driving {} through {} ({} architecture)",
        cfg.section.scenario.display(),
        cfg.gateway,
        cfg.architecture
    );
    let mut cfg = cfg;
    if args.web.is_some() {
        cfg.web = args.web;
    }
    if let Some(r) = &args.record {
        cfg.section.record = Some(r.clone());
    }
    cfg.section.foxglove_public |= args.foxglove_public;
    if let Some(a) = args.foxglove {
        if let Some(why) = config::foxglove_refusal(a, cfg.section.foxglove_public) {
            anyhow::bail!("operator: --foxglove {why}");
        }
        cfg.foxglove = Some(a);
    }
    let r = run_with(&cfg, args.keyboard, &shutdown)?;
    print_report(&r);
    print_counts(&r);
    if let Some(dir) = &cfg.section.out_dir {
        write_report(dir, &cfg.section.scenario, cfg.architecture, &r)?;
        crate::outln!("wrote the run report, CSV and plots to {}", dir.display());
    }
    Ok(())
}

/// The run report on stdout.
pub fn print_report(r: &OperatorRun) {
    let m = &r.metrics;
    crate::outln!(
        "run report ({}): path error rms {} cm max {} cm; time difference final {} s max {} s; \
         {}/{} commands executed; {} resyncs; {} notices; {} datagrams dropped",
        m.arch,
        fmt_opt(m.path_error_rms_cm, 2),
        fmt_opt(m.path_error_max_cm, 2),
        fmt_opt(m.time_diff_final_s, 2),
        fmt_opt(m.time_diff_max_s, 2),
        m.commands_executed,
        m.commands_issued,
        m.resyncs,
        r.notices.len(),
        r.dropped_datagrams
    );
    if r.clock.steps > 0 || r.schedule_jumps > 0 {
        crate::outln!(
            "clock: {} step(s) of the robot's clock offset detected; the issue schedule followed {} jump(s) of this PC's clock",
            r.clock.steps,
            r.schedule_jumps
        );
    }
}

/// What the operator sent and received, and what its recording wrote, on stdout.
pub fn print_counts(r: &OperatorRun) {
    println!(
        "link: {} commands sent, {} stop datagram(s) sent, {} feedback received, {} clock-sync \
         exchange(s)",
        r.trace.commands.len(),
        r.stop_sends.len(),
        r.feedback_received,
        r.clock_exchanges
    );
    if let Some(rec) = &r.recorded {
        let w = &rec.written;
        for f in &rec.files {
            println!(
                "recorded the operator's site to {} ({} messages)",
                f.path.display(),
                f.messages
            );
        }
        println!(
            "recording: {} commands, {} feedback, {} clock-sync exchanges, {} stop datagrams, \
             {} acknowledgements, {} steps, {} log events; {} snapshot(s) skipped while it was \
             behind, {} log event(s) lost, {} write error(s)",
            w.commands,
            w.feedback,
            w.clock_exchanges,
            w.stops_sent,
            w.stops_acknowledged,
            w.steps,
            w.events,
            rec.snapshots_skipped,
            rec.events_lost,
            rec.write_errors
        );
    }
}

/// The report's JSON, CSV and plots in `dir`.
pub fn write_report(
    dir: &Path,
    scenario_path: &Path,
    arch: Architecture,
    r: &OperatorRun,
) -> anyhow::Result<()> {
    let scenario = load_scenario(scenario_path)?;
    let report = crate::experiment::Report {
        scenario: scenario.file.name.clone(),
        seed: scenario.file.seed,
        results: vec![r.metrics.clone()],
        path_follower_options: Vec::new(),
    };
    crate::experiment::write_outputs(dir, &scenario, &[(arch, r.trace.clone())], &report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::fuzz::{fuzz_key, fuzz_robot};
    use crate::link::{RobotEvent, RobotLink};

    const MS: i64 = 1_000_000;
    const GATEWAY: &str = "127.0.0.1:7700";

    fn core(robot_key: &crate::link::PublicKey) -> OperatorCore {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let cfg = OperatorConfig::parse(
            &dir.join("config/test-operator.toml"),
            &format!(
                "[operator]\ngateway = \"{GATEWAY}\"\nkey-file = \"k\"\nrobot-public-key = \"{robot_key}\"\n\
                 scenario = \"../scenarios/thesis-sim.toml\"\nlink-timeout-ms = 1000\nping-period-ms = 500\n"
            ),
        )
        .unwrap();
        let scenario = load_scenario(&cfg.section.scenario).unwrap();
        OperatorCore::new(&cfg, &scenario, (fuzz_key(0x10), None), None).unwrap()
    }

    fn gateway() -> SocketAddr {
        GATEWAY.parse().unwrap()
    }

    /// Runs the handshake between `op` and `robot` at `now`; returns the confirming ping.
    fn connect(op: &mut OperatorCore, robot: &mut RobotLink, now: i64) {
        let mut init = [0u8; INIT_LEN];
        let mut out = [0u8; 2048];
        assert!(op.handshake(now, 1, &mut init).unwrap());
        let from: SocketAddr = "127.0.0.1:40000".parse().unwrap();
        let RobotEvent::Reply(n) = robot.receive(&init, from, now, &mut out) else {
            panic!()
        };
        let reply = out[..n].to_vec();
        let ping = op
            .on_datagram(&reply, gateway(), now, &mut out)
            .expect("a ping confirms");
        let confirm = out[..ping].to_vec();
        assert!(matches!(
            robot.receive(&confirm, from, now, &mut out),
            RobotEvent::Message { .. }
        ));
    }

    /// Finding 5 of issue 12: within link-timeout-ms the operator knows what is wrong, on its
    /// own clock.
    #[test]
    fn the_operator_says_what_is_wrong_within_the_link_timeout() {
        // No answer at all.
        let mut op = core(&fuzz_key(0x40).public());
        let mut init = [0u8; INIT_LEN];
        assert!(op.handshake(0, 1, &mut init).unwrap());
        assert_eq!(op.problem(0, 999 * MS), None, "before the timeout");
        let p = op.problem(0, 1_000 * MS).expect("at the timeout");
        assert_eq!(p, LinkProblem::NoAnswer(1));
        let text = op.explain(&p, 1000);
        assert!(
            text.contains("no answer from the gateway at 127.0.0.1:7700 within 1000 ms"),
            "{text}"
        );
        assert!(
            text.contains(&fuzz_key(0x40).public().fingerprint().to_string()),
            "the expected robot fingerprint: {text}"
        );
        // A send error (nothing listening) is named.
        op.send_failed(&std::io::Error::from_raw_os_error(libc::ECONNREFUSED));
        let p = op.problem(0, 1_000 * MS).unwrap();
        assert!(op.explain(&p, 1000).contains("refused"), "{p:?}");

        // Refused: the robot does not know this operator; said at once.
        let mut op = core(&fuzz_key(0x40).public());
        let mut stranger_robot = RobotLink::new(
            fuzz_key(0x40),
            None,
            &[],
            crate::link::LinkParams::default(),
        )
        .unwrap();
        let mut out = [0u8; 2048];
        assert!(op.handshake(0, 1, &mut init).unwrap());
        let from: SocketAddr = "127.0.0.1:40000".parse().unwrap();
        let RobotEvent::Reply(n) = stranger_robot.receive(&init, from, 0, &mut out) else {
            panic!()
        };
        let reply = out[..n].to_vec();
        assert_eq!(op.on_datagram(&reply, gateway(), MS, &mut out), None);
        assert_eq!(op.problem(0, MS), Some(LinkProblem::Refused));
        assert!(
            op.explain(&LinkProblem::Refused, 1000)
                .contains("[gateway] operators")
        );

        // Answers from a robot with another key do not authenticate.
        let mut op = core(&fuzz_key(0x41).public());
        let mut wrong = fuzz_robot();
        assert!(op.handshake(0, 1, &mut init).unwrap());
        // The fuzz robot only answers handshakes made for its key: nothing comes back.
        assert!(matches!(
            wrong.receive(&init, from, 0, &mut out),
            RobotEvent::Dropped(crate::link::DropReason::BadMac1)
        ));
        assert_eq!(op.problem(0, 1_000 * MS), Some(LinkProblem::NoAnswer(1)));
    }

    /// The robot's health summary, acknowledging stop `stop_ack`.
    fn health_ack(stop_ack: u32) -> Message {
        Message::Health(wire::Health {
            topics: [wire::TopicLatency::EMPTY; wire::HEALTH_TOPICS],
            loop_overruns: 0,
            loop_lateness_p99_us: 0,
            service_restarts: 0,
            services_alive: 0,
            link_rx_ok: 0,
            link_rx_dropped: 0,
            link_rtt_us: wire::NO_DATA_US,
            link_offset_ns: 0,
            silence_stop_ms: 1500,
            drive: Drive::You,
            stop_ack,
        })
    }

    /// The site recording gets a stop's first datagram, its resend and its acknowledgement
    /// from the loop's snapshots, in that order, with the commands around them.
    #[test]
    fn the_recording_has_every_stop_datagram_and_the_acknowledgement() {
        let mut robot = fuzz_robot();
        let mut op = core(&fuzz_key(0x40).public());
        connect(&mut op, &mut robot, 0);
        let scenario = load_scenario(Path::new(&format!(
            "{}/../scenarios/thesis-sim.toml",
            env!("CARGO_MANIFEST_DIR")
        )))
        .unwrap();
        let dir = std::env::temp_dir().join(format!(
            "yonder-op-stop-rec-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        let path = dir.join("stop.mcap");
        let mut fanout = snapshot::SnapshotFanout::new(0.4, 1_000 * MS);
        let rec = crate::recording::operator::OperatorRecording::start(
            &crate::recording::operator::Settings {
                file: Some(path.clone()),
                foxglove: None,
                config: std::path::PathBuf::from("operator.toml"),
            },
            &scenario,
            Architecture::Final,
            0,
            fanout.recorder(),
        )
        .unwrap();
        let mut out = [0u8; 2048];
        let counts = snapshot::ConsoleCounts::default();
        let (step, _) = op.step(0, &mut out);
        fanout.on_step(&step, 0);
        fanout.publish(&op, MS, snapshot::Phase::Running, false, counts);
        op.stop_now(10 * MS, &mut out).unwrap();
        fanout.publish(&op, 20 * MS, snapshot::Phase::Running, true, counts);
        op.stop_due(510 * MS, &mut out).unwrap();
        let mut rx = [0u8; 2048];
        let peer = robot.connected(600 * MS).next().unwrap().id;
        let (n, _) = robot
            .seal_to(peer, &health_ack(1), 600 * MS, &mut rx)
            .unwrap();
        let h = rx[..n].to_vec();
        op.on_datagram(&h, gateway(), 600 * MS, &mut out);
        fanout.publish(&op, 700 * MS, snapshot::Phase::Ended, true, counts);
        assert!(!fanout.record_behind(&op));
        drop(fanout);
        let summary = rec.finish().unwrap();
        assert_eq!(summary.written.stops_sent, 2);
        assert_eq!(summary.written.stops_acknowledged, 1);
        let r = crate::recording::reader::read_file(&path).unwrap();
        let stops: Vec<(String, u64)> = r
            .messages
            .iter()
            .filter(|m| m.topic == "/operator/stop")
            .map(|m| {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                (v["event"].as_str().unwrap().to_owned(), m.log_ns)
            })
            .collect();
        let ms = |t: i64| u64::try_from(t * MS).unwrap();
        assert_eq!(
            stops,
            vec![
                ("sent".to_owned(), ms(10)),
                ("resent".to_owned(), ms(510)),
                ("acknowledged".to_owned(), ms(600)),
            ]
        );
        assert_eq!(r.counts().get("/operator/command"), Some(&1));
        let log: Vec<String> = r
            .messages
            .iter()
            .filter(|m| m.topic == "/operator/events")
            .map(|m| {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                v["kind"].as_str().unwrap().to_owned()
            })
            .collect();
        assert!(log.contains(&"stop-sent".to_owned()), "{log:?}");
        assert!(log.contains(&"stop-acknowledged".to_owned()), "{log:?}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_stop_goes_at_once_is_resent_every_ping_period_and_shows_when_acknowledged() {
        let mut robot = fuzz_robot();
        let mut op = core(&fuzz_key(0x40).public());
        connect(&mut op, &mut robot, 0);
        assert_eq!(op.problem(0, 5_000 * MS), None, "established");
        let mut out = [0u8; 2048];
        let from: SocketAddr = "127.0.0.1:40000".parse().unwrap();
        let n = op.stop_now(10 * MS, &mut out).expect("a stop at once");
        let first = out[..n].to_vec();
        let mut rx = [0u8; 2048];
        let RobotEvent::Message { decoded, .. } = robot.receive(&first, from, 10 * MS, &mut rx)
        else {
            panic!()
        };
        assert_eq!(
            decoded.msg,
            Message::Stop(wire::Stop {
                epoch: 0,
                stop_id: 1
            })
        );
        assert_eq!(op.stop_now(11 * MS, &mut out), None, "one stop outstanding");
        assert_eq!(op.stop_due(509 * MS, &mut out), None);
        assert!(
            op.stop_due(510 * MS, &mut out).is_some(),
            "resent after a ping period"
        );
        op.update_status(510 * MS);
        assert!(status_line(&op.status).contains("STOPPING, not yet acknowledged"));
        // The robot's health summary acknowledges it.
        let health = health_ack(1);
        let peer = robot.connected(600 * MS).next().unwrap().id;
        let (n, _) = robot.seal_to(peer, &health, 600 * MS, &mut rx).unwrap();
        let h = rx[..n].to_vec();
        op.on_datagram(&h, gateway(), 600 * MS, &mut out);
        op.update_status(600 * MS);
        let line = status_line(&op.status);
        assert!(line.contains("STOPPED, acknowledged"), "{line}");
        assert!(line.contains("on silence: stop after 1500 ms"), "{line}");
        assert_eq!(op.status.stop, StopState::Acknowledged { stop_id: 1 });
        assert_eq!(
            op.stop_due(5_000 * MS, &mut out),
            None,
            "no resend once acknowledged"
        );
        assert_eq!(op.stop_sends.len(), 2);
        assert_eq!(op.stop_acks, vec![(1, 600 * MS)]);
    }
}
