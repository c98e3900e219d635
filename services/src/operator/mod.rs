//! `yonder run operator`: the local site on the operator's PC (spec §5, §9, §10). Every T it
//! places the virtual robot at the posture estimator's P_e(i), asks the operator (the
//! scenario's, or the keyboard) for u_r(i) and sends it to the robot's gateway; it applies the
//! delayed feedback as it arrives, builds the supervisor's obstacle cells, keeps the clocks in
//! sync with four-stamp pings, shows a live status line, and at the end writes a run report with
//! the same metrics as `yonder experiment`. With `--web ADDR` it also serves the browser
//! console (`web/`), fed by [`snapshot`]s through a bounded queue.

pub mod config;
pub mod keyboard;
pub mod snapshot;
pub mod web;

use crate::clock::MonotonicClock;
use crate::link::clocksync::ClockSample;
use crate::link::wire::{self, Direction, Message, NoticeReason};
use crate::link::{
    ClockSync, ClockSyncCounters, Keys, LinkReceiver, LinkSender, RxCounters, load_key_file,
    new_session_id, unix_ms_now,
};
use crate::scenario_io::load_scenario;
use crate::shutdown::Shutdown;
use anyhow::Context;
use config::{Input, OperatorConfig};
use hdrhistogram::Histogram;
use keyboard::{KeyParser, KeyboardOperator, RawTerminal};
use std::io::Write as _;
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use teleop::local::{FeedbackIn, LocalSite, LocalStep, Outgoing};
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
}

/// The operator's decision source.
pub enum Driver {
    Scenario(ScenarioOperator),
    Keyboard(KeyboardOperator),
    /// The browser console, in front of the scenario's operator or the keyboard.
    Console(Box<web::ConsoleOperator>),
}

impl Driver {
    /// A key typed in the terminal.
    pub fn terminal_key(&mut self, key: keyboard::Key) {
        match self {
            Driver::Keyboard(k) => k.press(key),
            Driver::Console(c) => c.terminal_key(key),
            Driver::Scenario(_) => {}
        }
    }
}

impl std::fmt::Debug for Driver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Driver::Scenario(_) => "Driver::Scenario",
            Driver::Keyboard(_) => "Driver::Keyboard",
            Driver::Console(_) => "Driver::Console",
        })
    }
}

impl Operator for Driver {
    fn next_command(&mut self, i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction {
        match self {
            Driver::Scenario(o) => o.next_command(i, pe, view),
            Driver::Keyboard(k) => k.next_command(i, pe, view),
            Driver::Console(c) => c.next_command(i, pe, view),
        }
    }
}

/// One received feedback, kept for the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackRecord {
    pub j: u32,
    pub pose: Pose,
    /// When the robot measured the posture, on this PC's clock (None before clock sync).
    pub measured_local_ns: Option<i64>,
    pub received_ns: i64,
    pub flags: u32,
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
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Status {
    pub link_up: bool,
    pub rtt_ns: Option<i64>,
    pub offset_ns: Option<i64>,
    pub last_issued: Option<u32>,
    pub last_feedback: Option<u32>,
    pub path_error_cm: Option<f64>,
    pub epoch: u32,
    pub resyncs: u64,
    pub notices: u64,
    pub last_notice: Option<NoticeReason>,
    pub robot_rtt_us: Option<u32>,
    pub loop_overruns: u32,
}

/// The local site and its link, without the socket.
#[derive(Debug)]
pub struct OperatorCore {
    pub local: LocalSite,
    pub driver: Driver,
    sender: LinkSender,
    receiver: LinkReceiver,
    clock: ClockSync,
    gateway: SocketAddr,
    /// Datagrams from any other address, ignored.
    pub foreign: u64,
    last_rx_ns: Option<i64>,
    link_timeout_ns: i64,
    ping_period_ns: i64,
    next_ping_ns: i64,
    /// What the report needs.
    pub commands: Vec<CommandRecord>,
    /// The epoch each of `commands` was issued in (the record itself has none).
    pub command_epochs: Vec<u32>,
    pub feedback: Vec<FeedbackRecord>,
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
        keys: Keys,
        session: u64,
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
        Ok(Self {
            local,
            driver,
            sender: LinkSender::new(keys.clone(), Direction::LocalToRemote, session),
            receiver: LinkReceiver::new(keys, Direction::RemoteToLocal, s.link, 0),
            clock: ClockSync::new(s.clock),
            gateway: cfg.gateway,
            foreign: 0,
            last_rx_ns: None,
            link_timeout_ns: i64::try_from(s.link_timeout_ms).unwrap_or(1000) * 1_000_000,
            ping_period_ns: i64::try_from(s.ping_period_ms).unwrap_or(500) * 1_000_000,
            next_ping_ns: 0,
            commands: Vec::with_capacity(4096),
            command_epochs: Vec::with_capacity(4096),
            feedback: Vec::with_capacity(4096),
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

    pub fn receiver(&self) -> &LinkReceiver {
        &self.receiver
    }

    fn seal(&mut self, msg: &Message, now_ns: i64, out: &mut [u8]) -> Option<usize> {
        self.sender.seal(msg, now_ns, out).ok()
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
                    epoch,
                    v_cm_s: twist.v,
                    omega_rad_s: twist.omega,
                    issue_ns,
                }))
            }
            Outgoing::Stop { epoch, .. } => Some(Message::Stop(wire::Stop { epoch })),
            Outgoing::Nothing => None,
        };
        self.status.epoch = self.local.epoch();
        let n = msg.and_then(|m| self.seal(&m, now_ns, out));
        (step, n)
    }

    /// A ping, when due.
    pub fn ping(&mut self, now_ns: i64, out: &mut [u8]) -> Option<usize> {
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
        let rx = self
            .receiver
            .receive(bytes, from, now_ns, unix_ms_now())
            .ok()?;
        if rx.new_session {
            self.clock.reset();
            self.figures.on_new_session(rx.header.seq);
        }
        self.figures.on_accepted(rx.header.seq);
        self.last_rx_ns = Some(now_ns);
        match rx.msg {
            Message::Feedback(f) => {
                let pose = Pose::new(f.x_cm, f.y_cm, f.theta_rad);
                let measured_local = self.clock.remote_to_local_ns(f.pose_ns);
                self.local.on_feedback(
                    &FeedbackIn {
                        j: f.j,
                        epoch: f.epoch,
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
                        pose,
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
                if let Ok(s) = ClockSample::from_stamps(p.t1_ns, p.t2_ns, p.t3_ns, now_ns) {
                    self.clock_rtt
                        .saturating_record(u64::try_from(s.rtt_ns).unwrap_or(0));
                }
                self.clock.on_exchange(p.t1_ns, p.t2_ns, p.t3_ns, now_ns);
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
    format!(
        "link {} rtt {} ms offset {} ms | cmd {} backlog {} | err {} cm | epoch {} resyncs {} | notices {}{}",
        if s.link_up { "up  " } else { "DOWN" },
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
    pub command_epochs: Vec<u32>,
    /// Round-trip time of every clock-sync exchange (ns).
    pub clock_rtt: Histogram<u64>,
    /// The clock-sync estimate at the end: best round trip of its window and offset (ns).
    pub clock_rtt_best_ns: Option<i64>,
    pub clock_offset_ns: Option<i64>,
    /// How late each local step ran after its scheduled time iT (ns): the issue-time jitter.
    pub issue_lateness: Histogram<u64>,
    /// How late the loop woke after each sleep (ns).
    pub wake_lateness: Histogram<u64>,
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
    let monotonic_ns = || clock.now_ns();
    let s = &cfg.section;
    let scenario = load_scenario(&s.scenario)?;
    let keys = load_key_file(&s.key_file)
        .with_context(|| format!("operator: key-file = {}", s.key_file.display()))?;
    let session =
        new_session_id().map_err(|e| anyhow::anyhow!("operator: drawing a session id: {e}"))?;
    let keyboard = keyboard || s.input == Input::Keyboard;
    let robot = scenario.file.remote.robot;
    let driver = keyboard.then(|| {
        Driver::Keyboard(KeyboardOperator::new(
            robot.v_max_cm_s,
            robot.omega_max_rad_s,
        ))
    });
    let mut core = OperatorCore::new(cfg, &scenario, keys, session, driver)?;
    let socket =
        UdpSocket::bind(cfg.bind).with_context(|| format!("operator: binding {}", cfg.bind))?;
    socket.set_nonblocking(true)?;
    let period_ns = s_to_ns(scenario.file.local.period_s);
    let start = monotonic_ns();
    let mut web = match console.addr {
        Some(addr) => {
            let limits = console_driver(&mut core, &scenario, console.keep_open);
            let timeout_ns = i64::try_from(s.link_timeout_ms).unwrap_or(1000) * 1_000_000;
            let c =
                web::Console::start(addr, &scenario, cfg.architecture, start, timeout_ns, limits)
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
    if keyboard {
        eprintln!("operator: arrow keys change speed and turn rate, space stops, q ends\r");
    }
    let mut end_issue = if console.keep_open {
        i64::MAX
    } else {
        start + s_to_ns(s.duration_s.unwrap_or(scenario.file.duration_s))
    };
    let mut next_step = start;
    let mut done_at: Option<i64> = None;
    let mut next_status = start;
    let mut buf = [0u8; 2048];
    let mut out = [0u8; 2048];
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
        if let Some(t) = terminal.as_mut() {
            t.poll(&mut parser, |key| core.driver.terminal_key(key));
        }
        if let Some(w) = web.as_mut() {
            w.drain_inputs(&mut core, now);
        }
        while let Ok((n, from)) = socket.recv_from(&mut buf) {
            if let Some(len) = core.on_datagram(&buf[..n], from, monotonic_ns(), &mut out) {
                let _ = socket.send_to(&out[..len], cfg.gateway);
            }
        }
        if let Some(len) = core.ping(now, &mut out) {
            let _ = socket.send_to(&out[..len], cfg.gateway);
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
                let _ = socket.send_to(&out[..len], cfg.gateway);
                last_issue = next_step;
            }
            if step.outgoing == Outgoing::Nothing {
                done_at = Some(now);
            }
            if let Some(w) = web.as_mut() {
                w.on_step(&step, next_step);
            }
            next_step += period_ns;
        }
        if !issuing && done_at.is_none() {
            done_at = Some(now);
        }
        if done_at.is_some() && now > last_issue + s_to_ns(s.drain_s) {
            break;
        }
        if let Some(w) = web.as_mut() {
            let console_active = matches!(&core.driver, Driver::Console(c) if c.active());
            if console.keep_open && console_active && !w.report_sent() {
                // The scenario's part of the run is over: its report, while the loop goes on.
                let label = match &core.driver {
                    Driver::Console(c) if c.base_done() => "the scenario has finished".to_string(),
                    _ => format!(
                        "the scenario was interrupted at command {} when a tab took control",
                        core.local.next_index()
                    ),
                };
                w.report(core.trace(&scenario), label);
            }
            let phase = if done_at.is_some() {
                snapshot::Phase::Draining
            } else if console_active && console.keep_open {
                snapshot::Phase::ScenarioDone
            } else {
                snapshot::Phase::Running
            };
            w.publish(&core, now, phase, false);
        }
        if s.status && now >= next_status {
            core.update_status(now);
            if tty {
                next_status = now + 250_000_000;
                eprint!("\r{}\x1b[K", status_line(&core.status));
                let _ = std::io::stderr().flush();
            } else {
                next_status = now + 5_000_000_000;
                eprintln!("operator: {}", status_line(&core.status));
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
            eprintln!("\r{}\x1b[K", status_line(&core.status));
        } else {
            eprintln!("operator: {}", status_line(&core.status));
        }
    }
    let trace = core.trace(&scenario);
    let metrics = Metrics::from_trace(cfg.architecture.name(), &trace);
    if let Some(mut w) = web.take() {
        if !w.report_sent() {
            w.report(trace.clone(), "the run has ended".into());
        }
        w.publish(&core, monotonic_ns(), snapshot::Phase::Ended, true);
        w.finish(std::time::Duration::from_secs(2));
    }
    Ok(OperatorRun {
        metrics,
        trace,
        notices: core.notices.iter().map(|(_, n)| *n).collect(),
        pings: core.pings.clone(),
        dropped_datagrams: core.receiver().counters().dropped_total(),
        clock: core.clock().counters(),
        schedule_jumps,
        rx: core.receiver().counters(),
        foreign: core.foreign,
        clock_rtt_best_ns: core.clock().rtt_ns(),
        clock_offset_ns: core.clock().offset_ns(),
        command_epochs: core.command_epochs,
        clock_rtt: core.clock_rtt,
        issue_lateness,
        wake_lateness,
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
    let r = run_with(&cfg, args.keyboard, &shutdown)?;
    print_report(&r);
    if let Some(dir) = &cfg.section.out_dir {
        write_report(dir, &cfg.section.scenario, cfg.architecture, &r)?;
        println!("wrote the run report, CSV and plots to {}", dir.display());
    }
    Ok(())
}

/// The run report on stdout.
pub fn print_report(r: &OperatorRun) {
    let m = &r.metrics;
    println!(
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
        println!(
            "clock: {} step(s) of the robot's clock offset detected; the issue schedule followed {} jump(s) of this PC's clock",
            r.clock.steps, r.schedule_jumps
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
