//! The local site (spec §5, §9.3–9.5, §10): the operator's simulator that places the virtual
//! robot at P_e(i) every T, builds the obstacle cells from the delayed feedback, and turns the
//! operator's decisions into the commands sent to the robot.
//!
//! The same [`LocalSite`] runs in the deterministic simulation, behind `yonder inject` and in
//! the `operator` process. It reads no clock and does no I/O: feedback is handed in as it
//! arrives, and each step returns what to send.
//!
//! The stop that always arrives ([`StopState`]): an operator stop gets the next stop id and is
//! resent every resend period ([`LocalSite::stop_due`]) until the robot acknowledges it; the
//! robot holds it until the operator drives again explicitly, which the first non-zero
//! command after the stop does (it carries the stop's id, `after_stop`). Until then the local
//! site sends nothing for a standing operator ([`Outgoing::Hold`]).

use crate::delay::stream_seed;
use crate::env::{Map, RangeSensorParams, Ranges};
use crate::estimator::{EstimatorParams, Feedback, PostureEstimator};
use crate::kinematics::{Pose, Twist};
use crate::operator::{Operator, OperatorAction, OperatorView};
use crate::supervisor::{EnvironmentSupervisor, SupervisorParams};
use crate::validate::Violations;

/// Feedback as it arrives from the robot: (j, P_r(j), d_r(j)) with the link epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackIn {
    pub j: u32,
    pub epoch: u64,
    /// The newest stop the robot has executed in this session (0: none).
    pub stop_ack: u32,
    pub pose: Pose,
    pub ranges: Ranges,
    /// When the robot measured it, on this site's clock (for [`crate::supervisor::LifeClock::Remote`]).
    pub measured_ns: i64,
    /// The robot started a new epoch at this posture: re-synchronise the virtual robot.
    pub resync: bool,
}

/// What one local step sends to the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outgoing {
    /// u_r(i), to be driven for one period T.
    Command {
        index: u32,
        epoch: u64,
        /// The newest stop issued before it (0: none): the robot's latch releases for it.
        after_stop: u32,
        twist: Twist,
        issue_ns: i64,
    },
    /// An operator stop (bypasses the robot's command queue), new or resent.
    Stop {
        index: u32,
        epoch: u64,
        stop_id: u32,
    },
    /// Nothing this period: the operator stands still after a stop (the robot holds it).
    Hold,
    /// Nothing: the operator has finished.
    Nothing,
}

/// Where the operator's last stop stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StopState {
    /// No stop outstanding: the operator drives (or never stopped).
    #[default]
    Driving,
    /// Stop `stop_id` was first sent at `since_ns` and the robot has not acknowledged it yet:
    /// it is resent every resend period.
    Pending { stop_id: u32, since_ns: i64 },
    /// The robot acknowledged stop `stop_id`: it holds the robot until the operator drives.
    Acknowledged { stop_id: u32 },
}

/// How often an unacknowledged stop is resent by default (ns): the operator's default ping
/// period.
pub const STOP_RESEND_NS: i64 = 500_000_000;

/// One local step's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalStep {
    pub i: u32,
    /// P_e(i): where the virtual robot is placed.
    pub virtual_pose: Pose,
    pub action: OperatorAction,
    pub outgoing: Outgoing,
    /// Feedback packets the estimator applied at this step.
    pub feedback_applied: u32,
    /// Supervisor cells with C = 1 now.
    pub occupied_cells: u32,
    /// The virtual robot was re-synchronised to the real one before this step.
    pub resynced: bool,
    /// The link epoch after this step (the one it issued in, if it issued anything).
    pub epoch: u64,
}

/// Counters of feedback the local site refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LocalCounters {
    pub feedback: u64,
    pub stale_epoch: u64,
    pub resyncs: u64,
    pub inbox_full: u64,
}

/// The local site. See the module documentation.
///
/// ```
/// use teleop::estimator::EstimatorParams;
/// use teleop::env::Map;
/// use teleop::local::{FeedbackIn, LocalSite, Outgoing};
/// use teleop::operator::{ScriptOperator, ScriptSegment};
/// use teleop::{Pose, Twist};
///
/// const T: i64 = 400_000_000;
/// let map = Map::empty(300.0, 150.0).unwrap();
/// let start = Pose::new(10.0, 75.0, 0.0);
/// let mut site = LocalSite::new(EstimatorParams::default(), true, None, map, start).unwrap();
/// let mut operator = ScriptOperator::new(vec![ScriptSegment { v_cm_s: 10.0, omega_rad_s: 0.0, periods: 5 }]);
/// let first = site.step(0, &mut operator);
/// assert_eq!(first.outgoing, Outgoing::Command { index: 0, epoch: 0, after_stop: 0, twist: Twist::new(10.0, 0.0), issue_ns: 0 });
///
/// // The robot dropped its path (say, an operator stop) and announces epoch 1 where it stands.
/// let here = Pose::new(11.0, 75.0, 0.0);
/// let announcement = FeedbackIn { j: 0, epoch: 1, stop_ack: 0, pose: here, ranges: [40.0; 5], measured_ns: T, resync: true };
/// site.on_feedback(&announcement, T);
/// let next = site.step(T, &mut operator);
/// assert!(next.resynced);
/// assert_eq!(next.virtual_pose, here);
/// assert!(matches!(next.outgoing, Outgoing::Command { index: 1, epoch: 1, .. }));
/// ```
#[derive(Debug)]
pub struct LocalSite {
    estimator: PostureEstimator,
    use_estimator: bool,
    supervisor: Option<EnvironmentSupervisor>,
    virtual_map: Map,
    epoch: u64,
    stop: StopState,
    /// The last stop id issued (stops are numbered 1, 2, …).
    last_stop_id: u32,
    stop_sent_ns: i64,
    stop_resend_ns: i64,
    pending_resync: Option<Pose>,
    inbox: Vec<Feedback>,
    i: u32,
    cells_version: u64,
    cells_sig: u64,
    done: bool,
    counters: LocalCounters,
}

/// Bound on feedback packets held between two local steps.
const INBOX_CAPACITY: usize = 1024;

impl LocalSite {
    /// `use_estimator: false` is the `direct` baseline (the virtual robot dead-reckons);
    /// `supervisor: Some(..)` enables the Virtual Environment Supervisor (final architecture).
    pub fn new(
        estimator: EstimatorParams,
        use_estimator: bool,
        supervisor: Option<(SupervisorParams, RangeSensorParams)>,
        virtual_map: Map,
        start: Pose,
    ) -> Result<Self, Violations> {
        let mut v = Violations::new();
        estimator.validate("estimator", &mut v);
        v.into_result()?;
        let supervisor = supervisor
            .map(|(p, sensors)| EnvironmentSupervisor::new(virtual_map.clone(), sensors, p))
            .transpose()?;
        Ok(Self {
            estimator: PostureEstimator::new(estimator, start),
            use_estimator,
            supervisor,
            virtual_map,
            epoch: 0,
            stop: StopState::Driving,
            last_stop_id: 0,
            stop_sent_ns: 0,
            stop_resend_ns: STOP_RESEND_NS,
            pending_resync: None,
            inbox: Vec::with_capacity(INBOX_CAPACITY),
            i: 0,
            cells_version: 0,
            cells_sig: 0,
            done: false,
            counters: LocalCounters::default(),
        })
    }

    pub fn estimator(&self) -> &PostureEstimator {
        &self.estimator
    }

    pub fn supervisor(&self) -> Option<&EnvironmentSupervisor> {
        self.supervisor.as_ref()
    }

    pub fn virtual_map(&self) -> &Map {
        &self.virtual_map
    }

    /// The link epoch commands are issued in.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Resend an unacknowledged stop this often (ns; default [`STOP_RESEND_NS`]).
    pub fn set_stop_resend_ns(&mut self, ns: i64) {
        assert!(ns > 0, "stop resend period {ns} ns");
        self.stop_resend_ns = ns;
    }

    /// Where the operator's last stop stands.
    pub fn stop_state(&self) -> StopState {
        self.stop
    }

    /// The robot says it has executed stops up to `stop_ack` (in feedback or its health
    /// summary).
    pub fn on_stop_ack(&mut self, stop_ack: u32) {
        if let StopState::Pending { stop_id, .. } = self.stop
            && stop_ack >= stop_id
        {
            self.stop = StopState::Acknowledged { stop_id };
        }
    }

    /// An operator stop now, between steps (a key or a button pressed): the stop to send, or
    /// `None` when a stop is already outstanding (it stands, and is resent until
    /// acknowledged).
    pub fn stop(&mut self, now_ns: i64) -> Option<Outgoing> {
        if self.stop != StopState::Driving {
            return None;
        }
        Some(self.new_stop(self.i, now_ns))
    }

    fn new_stop(&mut self, index: u32, now_ns: i64) -> Outgoing {
        self.last_stop_id += 1;
        self.stop = StopState::Pending {
            stop_id: self.last_stop_id,
            since_ns: now_ns,
        };
        self.stop_sent_ns = now_ns;
        Outgoing::Stop {
            index,
            epoch: self.epoch,
            stop_id: self.last_stop_id,
        }
    }

    /// The pending stop again, when its resend is due at `now_ns` (call it every loop).
    pub fn stop_due(&mut self, now_ns: i64) -> Option<Outgoing> {
        let StopState::Pending { stop_id, .. } = self.stop else {
            return None;
        };
        if now_ns.saturating_sub(self.stop_sent_ns) < self.stop_resend_ns {
            return None;
        }
        self.stop_sent_ns = now_ns;
        Some(Outgoing::Stop {
            index: self.i,
            epoch: self.epoch,
            stop_id,
        })
    }

    pub fn counters(&self) -> LocalCounters {
        self.counters
    }

    /// The index the next step will issue.
    pub fn next_index(&self) -> u32 {
        self.i
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    /// A feedback packet arrived at `now_ns`. Returns the number of new supervisor hits. A
    /// posture or range that is not finite is an operating condition: the estimator and the
    /// supervisor count and skip it.
    pub fn on_feedback(&mut self, fb: &FeedbackIn, now_ns: i64) -> usize {
        self.counters.feedback += 1;
        self.on_stop_ack(fb.stop_ack);
        if fb.resync && fb.epoch > self.epoch {
            // The robot dropped its path and restarted it here; what is in the inbox is void.
            self.epoch = fb.epoch;
            self.pending_resync = Some(fb.pose);
            self.inbox.clear();
        } else if fb.epoch != self.epoch || fb.resync {
            self.counters.stale_epoch += 1;
        } else if self.inbox.len() < INBOX_CAPACITY {
            self.inbox.push(Feedback {
                j: fb.j,
                pose: fb.pose,
            });
        } else {
            self.counters.inbox_full += 1;
        }
        // Range readings are real observations whatever their epoch.
        match self.supervisor.as_mut() {
            Some(s) => s.on_feedback_at(fb.pose, &fb.ranges, now_ns, fb.measured_ns),
            None => 0,
        }
    }

    /// The operator's view at `now_ns` (static virtual map plus supervisor cells).
    pub fn view(&self, now_ns: i64) -> LocalView<'_> {
        LocalView {
            map: &self.virtual_map,
            supervisor: self.supervisor.as_ref(),
            now_ns,
            version: self.cells_version,
        }
    }

    /// One local step at `now_ns` (= iT): applies the feedback received since the last step,
    /// places the virtual robot, asks the operator, and returns what to send.
    ///
    /// Contract (asserted, in release builds too): the operator's command is finite. Time is
    /// the operator PC's and may step: the operator follows jumps of its clock, and a step is
    /// dated at its schedule while feedback is dated when it arrives, so neither is required
    /// to move forward.
    pub fn step(&mut self, now_ns: i64, operator: &mut dyn Operator) -> LocalStep {
        let resynced = match self.pending_resync.take() {
            Some(pose) => {
                self.estimator.resync(pose);
                self.counters.resyncs += 1;
                true
            }
            None => false,
        };
        let applied_before = self.estimator.counters().applied;
        let pe = if self.use_estimator {
            self.estimator.estimate(&mut self.inbox)
        } else {
            self.estimator.estimate(&mut [])
        };
        self.inbox.clear();
        let feedback_applied = (self.estimator.counters().applied - applied_before) as u32;
        let mut occupied = 0u32;
        if let Some(s) = self.supervisor.as_mut() {
            s.expire(now_ns);
            let sig = cells_signature(s, now_ns);
            if sig != self.cells_sig {
                self.cells_sig = sig;
                self.cells_version += 1;
            }
            s.for_each_occupied(now_ns, |_, _| occupied += 1);
        }
        let i = self.i;
        let action = if self.done {
            OperatorAction::Done
        } else {
            operator.next_command(i, pe, &self.view(now_ns))
        };
        let stopped = self.stop != StopState::Driving;
        let outgoing = match action {
            OperatorAction::Drive(twist) if stopped && twist == Twist::ZERO => {
                // Standing still after a stop: the robot holds it; nothing to send.
                self.estimator.push_command(Twist::ZERO);
                Outgoing::Hold
            }
            OperatorAction::Drive(twist) => {
                assert!(twist.is_finite(), "operator drives {twist:?} at step {i}");
                // Driving again after a stop releases it at the robot.
                self.stop = StopState::Driving;
                self.estimator.push_command(twist);
                Outgoing::Command {
                    index: i,
                    epoch: self.epoch,
                    after_stop: self.last_stop_id,
                    twist,
                    issue_ns: now_ns,
                }
            }
            OperatorAction::Stop if stopped => {
                // Already stopped: the outstanding stop stands (and is resent until it is
                // acknowledged); a second one would only start another epoch.
                self.estimator.push_command(Twist::ZERO);
                Outgoing::Hold
            }
            OperatorAction::Stop => {
                self.estimator.push_command(Twist::ZERO);
                self.new_stop(i, now_ns)
            }
            OperatorAction::Done => {
                self.estimator.push_command(Twist::ZERO);
                self.done = true;
                Outgoing::Nothing
            }
        };
        self.i += 1;
        LocalStep {
            i,
            virtual_pose: pe,
            action,
            outgoing,
            feedback_applied,
            occupied_cells: occupied,
            resynced,
            epoch: self.epoch,
        }
    }
}

/// What the operator sees: the static virtual map plus the supervisor's cells.
#[derive(Debug, Clone, Copy)]
pub struct LocalView<'a> {
    map: &'a Map,
    supervisor: Option<&'a EnvironmentSupervisor>,
    now_ns: i64,
    version: u64,
}

impl OperatorView for LocalView<'_> {
    fn blocked(&self, x_cm: f64, y_cm: f64) -> bool {
        self.map.point_blocked(x_cm, y_cm)
    }
    fn for_each_reported_cell(&self, f: &mut dyn FnMut(f64, f64)) {
        if let Some(s) = self.supervisor {
            let c = s.params().cell_cm;
            s.for_each_occupied(self.now_ns, |p, q| {
                f((p as f64 + 0.5) * c, (q as f64 + 0.5) * c)
            });
        }
    }
    fn reported_cells_version(&self) -> u64 {
        self.version
    }
    fn map_size_cm(&self) -> (f64, f64) {
        (self.map.width_cm(), self.map.height_cm())
    }
}

/// An order-independent signature of the occupied cell set.
fn cells_signature(s: &EnvironmentSupervisor, now_ns: i64) -> u64 {
    let (mut sig, mut n) = (0u64, 0u64);
    s.for_each_occupied(now_ns, |p, q| {
        sig ^= stream_seed(((p as u32 as u64) << 32) | q as u32 as u64, 0);
        n += 1;
    });
    sig ^ stream_seed(n, 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::N_SENSORS;
    use crate::operator::{ScriptOperator, ScriptSegment};

    fn site() -> LocalSite {
        LocalSite::new(
            EstimatorParams::default(),
            true,
            None,
            Map::empty(300.0, 150.0).unwrap(),
            Pose::new(10.0, 10.0, 0.0),
        )
        .unwrap()
    }

    fn script() -> ScriptOperator {
        ScriptOperator::new(vec![ScriptSegment {
            v_cm_s: 10.0,
            omega_rad_s: 0.0,
            periods: 20,
        }])
    }

    fn fb(j: u32, epoch: u64, pose: Pose, resync: bool) -> FeedbackIn {
        FeedbackIn {
            j,
            epoch,
            stop_ack: 0,
            pose,
            ranges: [40.0; N_SENSORS],
            measured_ns: 0,
            resync,
        }
    }

    #[test]
    fn steps_issue_consecutive_commands_in_the_current_epoch() {
        let mut s = site();
        let mut op = script();
        for i in 0..3 {
            let st = s.step(i as i64 * 400_000_000, &mut op);
            assert_eq!(
                st.outgoing,
                Outgoing::Command {
                    index: i,
                    epoch: 0,
                    after_stop: 0,
                    twist: Twist::new(10.0, 0.0),
                    issue_ns: i as i64 * 400_000_000
                }
            );
        }
    }

    #[test]
    fn resync_feedback_places_the_virtual_robot_and_adopts_the_epoch() {
        let mut s = site();
        let mut op = script();
        for i in 0..5 {
            s.step(i * 400_000_000, &mut op);
        }
        let real = Pose::new(50.0, 20.0, 0.5);
        s.on_feedback(&fb(2, 1, real, true), 2_000_000_000);
        // Old-epoch feedback arriving afterwards is void.
        s.on_feedback(&fb(3, 0, Pose::new(0.0, 0.0, 0.0), false), 2_000_000_001);
        let st = s.step(2_000_000_000, &mut op);
        assert!(st.resynced);
        assert_eq!(st.virtual_pose, real);
        assert!(matches!(st.outgoing, Outgoing::Command { epoch: 1, .. }));
        assert_eq!(s.counters().stale_epoch, 1);
    }

    /// An operator that stops, stands still, then drives: the stop is resent until the robot
    /// acknowledges it, standing still sends nothing, and the first command after it carries
    /// the stop's id.
    #[test]
    fn a_stop_is_resent_until_acknowledged_and_driving_again_releases_it() {
        struct Person(u32);
        impl Operator for Person {
            fn next_command(&mut self, i: u32, _: Pose, _: &dyn OperatorView) -> OperatorAction {
                self.0 = i;
                match i {
                    0 => OperatorAction::Drive(Twist::new(10.0, 0.0)),
                    1 | 3 => OperatorAction::Stop,
                    2 | 4 | 5 => OperatorAction::Drive(Twist::ZERO),
                    _ => OperatorAction::Drive(Twist::new(5.0, 0.0)),
                }
            }
        }
        const T: i64 = 400_000_000;
        let mut s = site();
        let mut op = Person(0);
        assert!(matches!(
            s.step(0, &mut op).outgoing,
            Outgoing::Command { after_stop: 0, .. }
        ));
        assert_eq!(
            s.step(T, &mut op).outgoing,
            Outgoing::Stop {
                index: 1,
                epoch: 0,
                stop_id: 1
            }
        );
        assert_eq!(
            s.stop_state(),
            StopState::Pending {
                stop_id: 1,
                since_ns: T
            }
        );
        assert_eq!(s.stop_due(T + STOP_RESEND_NS - 1), None);
        assert!(matches!(
            s.stop_due(T + STOP_RESEND_NS),
            Some(Outgoing::Stop { stop_id: 1, .. })
        ));
        assert_eq!(s.step(2 * T, &mut op).outgoing, Outgoing::Hold);
        assert_eq!(
            s.step(3 * T, &mut op).outgoing,
            Outgoing::Hold,
            "a second stop stands"
        );
        // The robot's resync feedback acknowledges it.
        let mut ack = fb(1, 1, Pose::new(10.0, 10.0, 0.0), true);
        ack.stop_ack = 1;
        s.on_feedback(&ack, 3 * T);
        assert_eq!(s.stop_state(), StopState::Acknowledged { stop_id: 1 });
        assert_eq!(s.stop_due(10 * T), None, "acknowledged: no more resends");
        assert_eq!(s.step(4 * T, &mut op).outgoing, Outgoing::Hold);
        assert_eq!(s.step(5 * T, &mut op).outgoing, Outgoing::Hold);
        assert!(matches!(
            s.step(6 * T, &mut op).outgoing,
            Outgoing::Command {
                epoch: 1,
                after_stop: 1,
                ..
            }
        ));
        assert_eq!(s.stop_state(), StopState::Driving);
    }

    #[test]
    fn done_operator_sends_nothing_more() {
        let mut s = site();
        let mut op = ScriptOperator::new(vec![ScriptSegment {
            v_cm_s: 10.0,
            omega_rad_s: 0.0,
            periods: 1,
        }]);
        assert!(matches!(
            s.step(0, &mut op).outgoing,
            Outgoing::Command { .. }
        ));
        assert_eq!(s.step(1, &mut op).outgoing, Outgoing::Nothing);
        assert_eq!(s.step(2, &mut op).outgoing, Outgoing::Nothing);
        assert!(s.is_done());
    }

    /// An operator that asks for a twist that is not finite.
    struct Broken;

    impl Operator for Broken {
        fn next_command(&mut self, _: u32, _: Pose, _: &dyn OperatorView) -> OperatorAction {
            OperatorAction::Drive(Twist::new(f64::NAN, 0.0))
        }
    }

    #[test]
    #[should_panic(expected = "operator drives")]
    fn non_finite_operator_command_is_a_bug() {
        site().step(0, &mut Broken);
    }

    #[test]
    fn non_finite_feedback_is_counted_not_applied() {
        let mut s = site();
        let mut op = script();
        s.step(0, &mut op);
        s.step(400_000_000, &mut op);
        s.on_feedback(&fb(0, 0, Pose::new(f64::NAN, 0.0, 0.0), false), 500_000_000);
        let st = s.step(800_000_000, &mut op);
        assert!(st.virtual_pose.is_finite());
        assert_eq!(st.feedback_applied, 0);
        assert_eq!(s.estimator().counters().invalid, 1);
    }
}
