//! The Command Filter of the remote site (spec §7, §8.1): the Command Queue and the Command
//! Generator as DEVS atomic models, coupled into the Command Filter.
//!
//! It turns jittered, bunched command arrivals back into a stream in which consecutive commands
//! are emitted exactly `ta(Busy)` apart while a backlog exists: T = 0.4 s in architecture II,
//! T_p < T in architecture III. Closed form (§7.4): o_k = max(a_k, o_{k−1}) + ta(Busy).

use crate::devs::{Atomic, EventTimes, RootSimulator};
use crate::kinematics::Twist;
use crate::validate::Violations;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// One user command u_r(i) as it reaches the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QueuedCommand {
    /// The operator's command index i.
    pub index: u32,
    /// The link epoch the command was issued in (carried through unchanged).
    pub epoch: u64,
    /// The operator stop it was issued after (carried through unchanged).
    pub after_stop: u32,
    pub twist: Twist,
    /// The operator's issue time on this site's clock (carried through unchanged).
    pub issue_ns: i64,
    /// Arrival time a_k at the filter.
    pub arrival_ns: i64,
}

/// One filter output u_c(k).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilteredCommand {
    pub index: u32,
    pub epoch: u64,
    pub after_stop: u32,
    pub twist: Twist,
    pub issue_ns: i64,
    pub arrival_ns: i64,
    /// o_k: emission time.
    pub emit_ns: i64,
    /// r_k: the time the Generator accepted it.
    pub accept_ns: i64,
    /// Commands still inside the filter after this emission (queued, or about to be held).
    pub backlog: u32,
}

/// Filter parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct FilterParams {
    /// ta(Busy) of the Generator: T (0.4 s, architecture II) or T_p (architecture III; [R-9]
    /// default 0.05 s, OCR-literal, low confidence; sweep 0.05–0.3 s).
    pub generator_period_s: f64,
    /// Queue bound [A-3]: the thesis gives no flush policy. A command arriving to a full queue
    /// is refused and counted; the operator learns of it through the missing feedback.
    pub queue_capacity: usize,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self {
            generator_period_s: 0.4,
            queue_capacity: 4096,
        }
    }
}

impl FilterParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(
            prefix,
            "generator-period-s",
            self.generator_period_s,
            0.001,
            60.0,
        );
        v.range_int(prefix, "queue-capacity", self.queue_capacity, 1, 1 << 20);
    }
}

/// Busy/Free status shared by both atomic models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Busy,
    Free,
}

/// Inputs of the Command Queue: X = {U_in, done}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QueueInput {
    Command(QueuedCommand),
    Done,
}

/// The Command Queue (§7.1): S = {(n, status)} with the FIFO contents made explicit.
#[derive(Debug, Clone)]
pub struct CommandQueue {
    fifo: VecDeque<QueuedCommand>,
    capacity: usize,
    status: Status,
    refused: u64,
}

impl CommandQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            fifo: VecDeque::with_capacity(capacity),
            capacity,
            status: Status::Free,
            refused: 0,
        }
    }

    /// n: the number of queued commands.
    pub fn len(&self) -> usize {
        self.fifo.len()
    }

    pub fn is_empty(&self) -> bool {
        self.fifo.is_empty()
    }

    pub fn status(&self) -> Status {
        self.status
    }

    pub fn refused(&self) -> u64 {
        self.refused
    }
}

impl Atomic for CommandQueue {
    type Input = QueueInput;
    type Output = QueuedCommand;

    /// ta((n ≠ 0, Free)) = 0; ∞ otherwise.
    fn time_advance_ns(&self) -> Option<i64> {
        (!self.fifo.is_empty() && self.status == Status::Free).then_some(0)
    }

    fn external(&mut self, _elapsed_ns: i64, x: QueueInput) {
        match x {
            // δ_ext((n, s), U_in) = (n + 1, s)
            QueueInput::Command(c) => {
                if self.fifo.len() < self.capacity {
                    self.fifo.push_back(c);
                } else {
                    self.refused += 1;
                }
            }
            // δ_ext((n, Busy), done) = (n, Free). (·, Free) + done cannot happen (§7.3 notes).
            QueueInput::Done => {
                debug_assert_eq!(self.status, Status::Busy, "done while Free");
                self.status = Status::Free;
            }
        }
    }

    /// λ((n ≠ 0, Free)) = U_out, the head command.
    fn output(&self) -> Option<QueuedCommand> {
        self.fifo.front().copied()
    }

    /// δ_int((n ≠ 0, Free)) = (n − 1, Busy).
    fn internal(&mut self) {
        self.fifo.pop_front();
        self.status = Status::Busy;
    }
}

/// The Command Generator (§7.2, §8.1): holds one command for ta(Busy), then emits it.
#[derive(Debug, Clone)]
pub struct CommandGenerator {
    period_ns: i64,
    held: Option<(QueuedCommand, i64)>,
}

impl CommandGenerator {
    pub fn new(period_ns: i64) -> Self {
        assert!(period_ns > 0);
        Self {
            period_ns,
            held: None,
        }
    }

    pub fn status(&self) -> Status {
        if self.held.is_some() {
            Status::Busy
        } else {
            Status::Free
        }
    }
}

impl Atomic for CommandGenerator {
    /// X = {U_in} [R-7]; the acceptance time travels with the command.
    type Input = (QueuedCommand, i64);
    type Output = (QueuedCommand, i64);

    /// ta(Busy) = T or T_p; ta(Free) = ∞.
    fn time_advance_ns(&self) -> Option<i64> {
        self.held.map(|_| self.period_ns)
    }

    /// δ_ext(Free, U_in) = Busy. (Busy, U_in) cannot happen under the handshake.
    fn external(&mut self, _elapsed_ns: i64, x: (QueuedCommand, i64)) {
        assert!(
            self.held.is_none(),
            "generator received a command while Busy"
        );
        self.held = Some(x);
    }

    /// λ(Busy) = U_out.
    fn output(&self) -> Option<(QueuedCommand, i64)> {
        self.held
    }

    /// δ_int(Busy) = Free.
    fn internal(&mut self) {
        self.held = None;
    }
}

/// Which component the coupled model's next internal event belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Component {
    Queue,
    Generator,
}

/// The Command Filter (§7.3): M = {Queue, Generator}, EIC = {(U_in, Queue.U_in)},
/// EOC = {(Generator.U_out, U_out)}, IC = {(Queue.U_out, Generator.U_in),
/// (Generator.U_out, Queue.done)} [R-7], Select({Queue, Generator}) = Queue.
#[derive(Debug, Clone)]
pub struct CommandFilterModel {
    queue: CommandQueue,
    queue_t: EventTimes,
    generator: CommandGenerator,
    generator_t: EventTimes,
    /// The coupled model's own clock: the time of its last transition.
    now_ns: i64,
    emitted: u64,
}

impl CommandFilterModel {
    pub fn new(params: &FilterParams, start_ns: i64) -> Self {
        let queue = CommandQueue::new(params.queue_capacity);
        let generator = CommandGenerator::new(crate::time::s_to_ns(params.generator_period_s));
        Self {
            queue_t: EventTimes::new(&queue, start_ns),
            generator_t: EventTimes::new(&generator, start_ns),
            queue,
            generator,
            now_ns: start_ns,
            emitted: 0,
        }
    }

    pub fn queue(&self) -> &CommandQueue {
        &self.queue
    }

    pub fn generator(&self) -> &CommandGenerator {
        &self.generator
    }

    /// Commands inside the filter: queued plus the one the Generator holds.
    pub fn backlog(&self) -> usize {
        self.queue.len() + usize::from(self.generator.held.is_some())
    }

    /// The imminent component, with Select = Queue on ties.
    fn imminent(&self) -> Option<(Component, i64)> {
        match (self.queue_t.next_ns, self.generator_t.next_ns) {
            (Some(q), Some(g)) if q <= g => Some((Component::Queue, q)),
            (_, Some(g)) => Some((Component::Generator, g)),
            (Some(q), None) => Some((Component::Queue, q)),
            (None, None) => None,
        }
    }
}

impl Atomic for CommandFilterModel {
    type Input = QueuedCommand;
    type Output = FilteredCommand;

    fn time_advance_ns(&self) -> Option<i64> {
        self.imminent().map(|(_, t)| t - self.now_ns)
    }

    /// EIC: Filter.U_in → Queue.U_in.
    fn external(&mut self, elapsed_ns: i64, x: QueuedCommand) {
        let t = self.now_ns + elapsed_ns;
        self.queue
            .external(t - self.queue_t.last_ns, QueueInput::Command(x));
        self.queue_t.update(&self.queue, t);
        self.now_ns = t;
    }

    /// λ of the selected imminent component through EOC: only the Generator's U_out leaves.
    fn output(&self) -> Option<FilteredCommand> {
        match self.imminent() {
            Some((Component::Generator, t)) => {
                self.generator
                    .output()
                    .map(|(c, accept_ns)| FilteredCommand {
                        index: c.index,
                        epoch: c.epoch,
                        after_stop: c.after_stop,
                        twist: c.twist,
                        issue_ns: c.issue_ns,
                        arrival_ns: c.arrival_ns,
                        emit_ns: t,
                        accept_ns,
                        backlog: self.queue.len() as u32,
                    })
            }
            _ => None,
        }
    }

    /// δ_int of the selected component, with its output routed through IC.
    fn internal(&mut self) {
        let Some((which, t)) = self.imminent() else {
            return;
        };
        match which {
            Component::Queue => {
                // IC: Queue.U_out → Generator.U_in.
                if let Some(c) = self.queue.output() {
                    self.generator
                        .external(t - self.generator_t.last_ns, (c, t));
                    self.generator_t.update(&self.generator, t);
                }
                self.queue.internal();
                self.queue_t.update(&self.queue, t);
            }
            Component::Generator => {
                // IC: Generator.U_out → Queue.done.
                self.generator.internal();
                self.generator_t.update(&self.generator, t);
                self.queue
                    .external(t - self.queue_t.last_ns, QueueInput::Done);
                self.queue_t.update(&self.queue, t);
                self.emitted += 1;
            }
        }
        self.now_ns = t;
    }
}

/// The Command Filter as the remote site uses it: the coupled model under a root simulator.
///
/// Contract of every call (asserted, in release builds too): time never goes back, and an
/// arriving command's twist is finite (the remote site refuses one that is not).
///
/// ```
/// use teleop::filter::{CommandFilter, FilterParams, QueuedCommand};
/// use teleop::Twist;
///
/// const T: i64 = 400_000_000;
/// let params = FilterParams { generator_period_s: 0.4, queue_capacity: 64 };
/// let mut filter = CommandFilter::new(params, 0);
/// let mut out = Vec::new();
/// // Three commands bunched by the link arrive within 10 ms...
/// for (index, arrival_ns) in [(0, 1_000_000), (1, 5_000_000), (2, 11_000_000)] {
///     let c = QueuedCommand { index, epoch: 0, after_stop: 0, twist: Twist::new(10.0, 0.0), issue_ns: 0, arrival_ns };
///     filter.arrive(c, &mut |e| out.push(e));
/// }
/// filter.advance_to(5 * T, &mut |e| out.push(e));
/// // ...and leave exactly T apart again: o_k = max(a_k, o_{k-1}) + T (§7.4).
/// let emitted: Vec<i64> = out.iter().map(|e| e.emit_ns).collect();
/// assert_eq!(emitted, [T + 1_000_000, 2 * T + 1_000_000, 3 * T + 1_000_000]);
/// assert_eq!(filter.backlog(), 0);
/// ```
#[derive(Debug, Clone)]
pub struct CommandFilter {
    sim: RootSimulator<CommandFilterModel>,
    params: FilterParams,
    /// The latest time handed in.
    now_ns: i64,
}

impl CommandFilter {
    pub fn new(params: FilterParams, start_ns: i64) -> Self {
        Self {
            sim: RootSimulator::new(CommandFilterModel::new(&params, start_ns), start_ns),
            params,
            now_ns: start_ns,
        }
    }

    pub fn params(&self) -> &FilterParams {
        &self.params
    }

    fn time_moves_forward(&mut self, now_ns: i64) {
        assert!(
            now_ns >= self.now_ns,
            "command filter at {now_ns} ns after {} ns",
            self.now_ns
        );
        self.now_ns = now_ns;
    }

    /// A command arrives at `arrival_ns` (non-decreasing). Emissions due up to then go to `out`.
    pub fn arrive(&mut self, cmd: QueuedCommand, out: &mut impl FnMut(FilteredCommand)) {
        self.time_moves_forward(cmd.arrival_ns);
        assert!(
            cmd.twist.is_finite(),
            "command {} with twist {:?}",
            cmd.index,
            cmd.twist
        );
        self.sim.inject(cmd.arrival_ns, cmd, &mut |_, y| out(y));
    }

    /// Runs the filter up to `now_ns`, emitting every command due by then.
    pub fn advance_to(&mut self, now_ns: i64, out: &mut impl FnMut(FilteredCommand)) {
        self.time_moves_forward(now_ns);
        self.sim.advance_to(now_ns, &mut |_, y| out(y));
    }

    /// Time of the next emission or internal event, if any.
    pub fn next_event_ns(&self) -> Option<i64> {
        self.sim.next_event_ns()
    }

    pub fn backlog(&self) -> usize {
        self.sim.model().backlog()
    }

    /// Commands refused because the queue was full [A-3].
    pub fn refused(&self) -> u64 {
        self.sim.model().queue.refused()
    }

    /// An operator stop: drops every queued and held command at once (it bypasses the queue).
    pub fn flush(&mut self, now_ns: i64) {
        self.time_moves_forward(now_ns);
        let params = self.params;
        self.sim
            .reset_with(now_ns, |m| *m = CommandFilterModel::new(&params, now_ns));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::time::s_to_ns;
    use proptest::prelude::*;

    const T_NS: i64 = 400_000_000;

    fn run_filter(arrivals: &[i64], period_ns: i64) -> Vec<FilteredCommand> {
        let params = FilterParams {
            generator_period_s: period_ns as f64 / 1e9,
            queue_capacity: 4096,
        };
        let mut f = CommandFilter::new(params, 0);
        let mut out = vec![];
        for (k, &a) in arrivals.iter().enumerate() {
            f.arrive(
                QueuedCommand {
                    index: k as u32,
                    epoch: 0,
                    after_stop: 0,
                    twist: Twist::new(k as f64, 0.0),
                    issue_ns: 0,
                    arrival_ns: a,
                },
                &mut |c| out.push(c),
            );
        }
        f.advance_to(i64::MAX / 2, &mut |c| out.push(c));
        out
    }

    /// In-order arrivals a_k = kT + d_k with d_k ≥ 0.
    fn in_order(delays_ns: &[i64]) -> Vec<i64> {
        let mut last = i64::MIN;
        delays_ns
            .iter()
            .enumerate()
            .map(|(k, d)| {
                last = last.max(k as i64 * T_NS + d);
                last
            })
            .collect()
    }

    fn delays() -> impl Strategy<Value = Vec<i64>> {
        prop::collection::vec(
            prop_oneof![3 => 5_000_000i64..60_000_000, 1 => 0i64..2_000_000_000],
            1..120,
        )
    }

    proptest! {
        /// P8: the literal DEVS simulation gives o_k = max(a_k, o_{k−1}) + T exactly.
        #[test]
        fn p8_devs_matches_closed_form_exactly(d in delays(), tp in prop::sample::select(vec![T_NS, 50_000_000, 100_000_000, 300_000_000])) {
            let a = in_order(&d);
            let out = run_filter(&a, tp);
            prop_assert_eq!(out.len(), a.len());
            let mut prev = i64::MIN;
            for (k, o) in out.iter().enumerate() {
                let expected = a[k].max(prev) + tp;
                prop_assert_eq!(o.emit_ns, expected);
                prop_assert_eq!(o.accept_ns, a[k].max(prev));
                prev = expected;
            }
        }

        /// P9: intervals are ≥ T, and = T whenever the next command was queued before the
        /// previous output.
        #[test]
        fn p9_intervals_at_least_t_and_exactly_t_under_backlog(d in delays()) {
            let a = in_order(&d);
            let out = run_filter(&a, T_NS);
            for k in 1..out.len() {
                let gap = out[k].emit_ns - out[k - 1].emit_ns;
                prop_assert!(gap >= T_NS);
                if a[k] <= out[k - 1].emit_ns {
                    prop_assert_eq!(gap, T_NS);
                } else {
                    prop_assert!(gap > T_NS);
                }
            }
        }

        /// P10: o_k − kT − T = max_{m≤k} d_m, a non-decreasing time difference.
        #[test]
        fn p10_time_difference_is_running_max_of_delay(d in delays()) {
            let a = in_order(&d);
            let out = run_filter(&a, T_NS);
            let mut running = i64::MIN;
            for (k, o) in out.iter().enumerate() {
                running = running.max(a[k] - k as i64 * T_NS);
                prop_assert_eq!(o.emit_ns - k as i64 * T_NS - T_NS, running);
            }
        }

        /// P11: every input is emitted exactly once, in FIFO order; the backlog never goes
        /// negative and is n(t) = arrived − accepted.
        #[test]
        fn p11_conservation_and_fifo_order(d in delays()) {
            let a = in_order(&d);
            let out = run_filter(&a, T_NS);
            let idx: Vec<u32> = out.iter().map(|o| o.index).collect();
            prop_assert_eq!(idx, (0..a.len() as u32).collect::<Vec<_>>());
            for o in &out {
                let arrived = a.iter().filter(|&&t| t <= o.emit_ns).count();
                let accepted = out.iter().filter(|p| p.accept_ns <= o.emit_ns).count();
                prop_assert!(arrived >= accepted);
            }
        }

        /// P12: with ta = T_p, Λ_k = r_k − kT obeys Λ_k = max(d_k, Λ_{k−1} − (T − T_p)).
        #[test]
        fn p12_processing_time_lag_recursion(d in delays(), tp in prop::sample::select(vec![50_000_000i64, 100_000_000, 200_000_000, 300_000_000])) {
            let a = in_order(&d);
            let out = run_filter(&a, tp);
            let mut lag = i64::MIN;
            for (k, o) in out.iter().enumerate() {
                let dk = a[k] - k as i64 * T_NS;
                lag = if k == 0 { dk } else { dk.max(lag - (T_NS - tp)) };
                prop_assert_eq!(o.accept_ns - k as i64 * T_NS, lag);
            }
        }
    }

    /// P12: N consecutive backlogged releases recover N (T − T_p).
    #[test]
    fn p12_backlog_of_n_recovers_n_times_t_minus_tp() {
        // Ten commands issued every T all arrive at once after a 2 s stall.
        let a: Vec<i64> = (0..10).map(|_| s_to_ns(2.0) + 9 * T_NS).collect();
        let tp = 100_000_000;
        let out = run_filter(&a, tp);
        let lag_first = out[0].accept_ns;
        let lag_last = out[9].accept_ns - 9 * T_NS;
        assert_eq!(lag_first - lag_last, 9 * (T_NS - tp));
    }

    #[test]
    fn filter_backlogged_outputs_are_exactly_t_apart() {
        let a = vec![0, 1, 2, 3, 4];
        let out = run_filter(&a, T_NS);
        let emits: Vec<i64> = out.iter().map(|o| o.emit_ns).collect();
        assert_eq!(emits, vec![T_NS, 2 * T_NS, 3 * T_NS, 4 * T_NS, 5 * T_NS]);
        assert_eq!(out[0].backlog, 4);
        assert_eq!(out[4].backlog, 0);
    }

    #[test]
    fn empty_filter_emits_nothing_and_stays_passive() {
        let mut f = CommandFilter::new(FilterParams::default(), 0);
        let mut n = 0;
        f.advance_to(s_to_ns(100.0), &mut |_| n += 1);
        assert_eq!(n, 0);
        assert_eq!(f.next_event_ns(), None);
    }

    #[test]
    fn full_queue_refuses_and_counts() {
        let mut f = CommandFilter::new(
            FilterParams {
                queue_capacity: 2,
                ..FilterParams::default()
            },
            0,
        );
        let mut out = vec![];
        for k in 0..5 {
            f.arrive(
                QueuedCommand {
                    index: k,
                    epoch: 0,
                    after_stop: 0,
                    twist: Twist::ZERO,
                    issue_ns: 0,
                    arrival_ns: 0,
                },
                &mut |c| out.push(c),
            );
        }
        // One accepted by the Generator at once, two queued, two refused.
        assert_eq!(f.refused(), 2);
        f.advance_to(s_to_ns(10.0), &mut |c| out.push(c));
        assert_eq!(
            out.iter().map(|c| c.index).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
    }

    #[test]
    fn flush_drops_queued_and_held_commands() {
        let mut f = CommandFilter::new(FilterParams::default(), 0);
        let mut out = vec![];
        for k in 0..4 {
            f.arrive(
                QueuedCommand {
                    index: k,
                    epoch: 0,
                    after_stop: 0,
                    twist: Twist::ZERO,
                    issue_ns: 0,
                    arrival_ns: 10,
                },
                &mut |c| out.push(c),
            );
        }
        f.flush(20);
        assert_eq!(f.backlog(), 0);
        f.advance_to(s_to_ns(10.0), &mut |c| out.push(c));
        assert!(out.is_empty());
        f.arrive(
            QueuedCommand {
                index: 9,
                epoch: 0,
                after_stop: 0,
                twist: Twist::ZERO,
                issue_ns: 0,
                arrival_ns: s_to_ns(11.0),
            },
            &mut |c| out.push(c),
        );
        f.advance_to(s_to_ns(20.0), &mut |c| out.push(c));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].emit_ns, s_to_ns(11.0) + T_NS);
    }

    #[test]
    #[should_panic(expected = "command filter at")]
    fn advancing_back_in_time_is_a_bug() {
        let mut f = CommandFilter::new(FilterParams::default(), 0);
        f.advance_to(s_to_ns(2.0), &mut |_| {});
        f.advance_to(s_to_ns(1.0), &mut |_| {});
    }

    #[test]
    #[should_panic(expected = "with twist")]
    fn non_finite_command_is_a_bug_of_the_caller() {
        let mut f = CommandFilter::new(FilterParams::default(), 0);
        let c = QueuedCommand {
            index: 0,
            epoch: 0,
            after_stop: 0,
            twist: Twist::new(f64::NAN, 0.0),
            issue_ns: 0,
            arrival_ns: 0,
        };
        f.arrive(c, &mut |_| {});
    }
}
