//! The operator's console in the browser (`--web ADDR`, `[operator] web`): the running local
//! site served as a live page (map, virtual robot, the real robot's delayed feedback, the
//! supervisor's cells, the backlog, the plan, the link, the log, the report), and driving from
//! the page (keys, joystick, gamepad, a click for a goal, a STOP button).
//!
//! Two halves, joined only by bounded queues:
//! - [`Console`], owned by the T-loop: once per loop iteration it drains at most
//!   [`INPUTS_PER_ITERATION`] inputs into the [`ConsoleOperator`]; the loop's
//!   [`SnapshotFanout`](super::snapshot::SnapshotFanout) queues it an
//!   [`OperatorSnapshot`](super::snapshot::OperatorSnapshot) at most every
//!   [`SNAPSHOT_PERIOD_NS`] (and after each step). It never blocks and allocates nothing per
//!   step (`tests/no_alloc.rs`); what
//!   allocates happens once per person's action or per run: a clicked goal builds its
//!   planner when it arrives, and the report copies the run's trace when the run (or the
//!   demo's scenario) ends.
//! - [`server`], on threads of its own: HTTP for the page, a WebSocket per tab.
//!
//! Crates: the server uses `tungstenite` (synchronous WebSocket framing, with its size limits)
//! and `httparse` (request heads) on threads it owns, with a bounded connection count. An
//! async runtime would add a large build and a scheduler the operator does not need for a
//! handful of tabs; `tiny_http` would add a thread pool beside ours and still need tungstenite.
//! The T-loop depends on neither: it sees only `crossbeam-channel` queues and plain types.

pub mod assets;
pub mod input;
pub mod server;
pub mod state;

use super::keyboard::Key;
use super::snapshot::{ConsoleCounts, SnapshotReceiver};
use super::{Driver, OperatorCore};
use crossbeam_channel::{Receiver, Sender, bounded};
pub use input::{ConsoleInput, ConsoleLimits, ConsoleOperator};
use server::{ReportJob, Server, ServerParts};
use std::net::SocketAddr;
use std::time::Duration;
use teleop::scenario::Scenario;
use teleop::sim::{Architecture, Trace};

/// Snapshots per second the page gets, at most (plus one after each step).
pub use super::snapshot::SNAPSHOT_PERIOD_NS;
/// Inputs the loop applies per iteration, at most; the rest wait for the next one.
pub const INPUTS_PER_ITERATION: usize = 16;
/// Inputs waiting for the loop, at most; more are dropped and counted by the server.
pub const INPUT_QUEUE: usize = 64;

/// The loop's side of the console. See the module documentation.
#[derive(Debug)]
pub struct Console {
    inputs: Receiver<ConsoleInput>,
    reports: Sender<ReportJob>,
    server: Server,
    inputs_applied: u64,
    report_sent: bool,
}

impl Console {
    /// Starts the server on `addr` for the run of `scenario` under `arch`, fed by
    /// `snapshots`; `t0_ns` is the operator clock now. `hold` is the held-driving limits
    /// (v cm/s, ω rad/s).
    pub fn start(
        addr: SocketAddr,
        scenario: &Scenario,
        arch: Architecture,
        t0_ns: i64,
        snapshots: SnapshotReceiver,
        hold: ConsoleLimits,
    ) -> anyhow::Result<Self> {
        let (input_tx, inputs) = bounded(INPUT_QUEUE);
        let (reports, report_rx) = bounded(2);
        let supervisor = arch == Architecture::Final;
        let hello =
            state::Hub::hello_json(scenario, arch, (hold.v_cm_s, hold.omega_rad_s), supervisor);
        let server = Server::start(ServerParts {
            addr,
            snapshots,
            reports: report_rx,
            inputs: input_tx,
            hub: state::Hub::new(t0_ns, hello),
            scenario: scenario.clone(),
            arch,
        })
        .map_err(|e| anyhow::anyhow!("operator: console: {e}"))?;
        Ok(Self {
            inputs,
            reports,
            server,
            inputs_applied: 0,
            report_sent: false,
        })
    }

    /// The address to open (with the token when the bind is not loopback).
    pub fn url(&self) -> String {
        self.server.url()
    }

    /// Once per loop iteration, before the step: expire a stale held command and apply the
    /// inputs that arrived.
    /// Returns whether one of them was a stop (the STOP button or the page's space bar), which
    /// the loop sends at once, as it does the terminal's space.
    pub fn drain_inputs(&mut self, core: &mut OperatorCore, now_ns: i64) -> bool {
        let view = core.local.view(now_ns);
        let mut stop = false;
        if let Driver::Console(c) = &mut core.driver {
            c.tick(now_ns);
            for input in self.inputs.try_iter().take(INPUTS_PER_ITERATION) {
                stop |= input == ConsoleInput::Key(Key::Space);
                c.apply(input, now_ns, &view);
                self.inputs_applied += 1;
            }
        }
        stop
    }

    /// Inputs applied and dropped so far, for the snapshots.
    pub fn counts(&self) -> ConsoleCounts {
        ConsoleCounts {
            inputs_applied: self.inputs_applied,
            inputs_dropped: self
                .server
                .shared
                .counters
                .inputs_dropped
                .load(std::sync::atomic::Ordering::Relaxed),
        }
    }

    /// Whether the run report was published.
    pub fn report_sent(&self) -> bool {
        self.report_sent
    }

    /// Publishes the run report (computed on the server's thread from `trace`).
    pub fn report(&mut self, trace: Trace, label: String) {
        self.report_sent = true;
        let _ = self.reports.try_send(ReportJob { trace, label });
    }

    /// At the end of the run: lets open tabs take the last state and the report (up to
    /// `timeout`), then stops the server.
    pub fn finish(self, timeout: Duration) {
        self.server.settle(timeout);
    }
}
