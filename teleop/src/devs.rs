//! A small classic-DEVS simulator (spec §6): atomic models, a coupled model's coordinator
//! semantics, and a root simulator that interleaves external inputs with internal events.
//!
//! Time is integer nanoseconds so that event arithmetic is exact. `None` stands for an
//! infinite time advance.

/// An atomic model AM = ⟨X, Y, S, δ_ext, δ_int, λ, ta⟩ (the state S is `self`).
///
/// A coupled model whose components are atomic is itself an atomic model under closure of
/// coupling, so [`crate::filter::CommandFilter`] implements this trait too: its λ is the output
/// of the selected imminent component routed through the external output coupling.
pub trait Atomic {
    /// An element of the input event set X.
    type Input: Copy;
    /// An element of the output event set Y.
    type Output: Copy;

    /// ta(s): time until the next internal event, `None` for ∞.
    fn time_advance_ns(&self) -> Option<i64>;

    /// δ_ext((s, e), x): external transition after `elapsed_ns` in the current state.
    fn external(&mut self, elapsed_ns: i64, x: Self::Input);

    /// λ(s): the output emitted just before the internal transition (`None`: no output
    /// leaves the model, e.g. an event routed only through internal couplings).
    fn output(&self) -> Option<Self::Output>;

    /// δ_int(s): internal transition.
    fn internal(&mut self);
}

/// Bookkeeping of one component inside a coordinator: last and next event times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventTimes {
    /// t_L: time of the last transition.
    pub last_ns: i64,
    /// t_N = t_L + ta(s): time of the next internal event, `None` for ∞.
    pub next_ns: Option<i64>,
}

impl EventTimes {
    pub fn new<M: Atomic>(model: &M, now_ns: i64) -> Self {
        Self {
            last_ns: now_ns,
            next_ns: model.time_advance_ns().map(|ta| now_ns + ta),
        }
    }

    /// Records a transition at `now_ns` and schedules the next internal event.
    pub fn update<M: Atomic>(&mut self, model: &M, now_ns: i64) {
        debug_assert!(
            self.next_ns.is_none_or(|n| now_ns <= n),
            "event time went past t_N"
        );
        self.last_ns = now_ns;
        self.next_ns = model.time_advance_ns().map(|ta| {
            assert!(ta >= 0, "negative time advance");
            now_ns + ta
        });
    }
}

/// The root simulator of one model: feeds it external inputs at their times and runs its
/// internal events in between, handing every output to a sink.
///
/// Inputs must be given in non-decreasing time. When an input coincides with an internal
/// event, the internal event runs first (the confluent rule of Parallel DEVS, spec §7.3).
#[derive(Debug, Clone)]
pub struct RootSimulator<M: Atomic> {
    model: M,
    times: EventTimes,
    /// Bound on consecutive zero-time events, a guard against an illegitimate model.
    max_zero_time_events: u32,
}

impl<M: Atomic> RootSimulator<M> {
    pub fn new(model: M, start_ns: i64) -> Self {
        let times = EventTimes::new(&model, start_ns);
        Self {
            model,
            times,
            max_zero_time_events: 1_000_000,
        }
    }

    pub fn model(&self) -> &M {
        &self.model
    }

    pub fn model_mut(&mut self) -> &mut M {
        &mut self.model
    }

    /// Time of the next internal event, `None` for ∞.
    pub fn next_event_ns(&self) -> Option<i64> {
        self.times.next_ns
    }

    /// Time of the last transition.
    pub fn last_event_ns(&self) -> i64 {
        self.times.last_ns
    }

    /// Runs every internal event with t_N ≤ `until_ns`; outputs go to `sink(time, y)`.
    pub fn advance_to(&mut self, until_ns: i64, sink: &mut impl FnMut(i64, M::Output)) {
        let mut zero_time_run = 0u32;
        while let Some(t) = self.times.next_ns.filter(|&t| t <= until_ns) {
            if let Some(y) = self.model.output() {
                sink(t, y);
            }
            self.model.internal();
            zero_time_run = if t == self.times.last_ns {
                zero_time_run + 1
            } else {
                0
            };
            assert!(
                zero_time_run < self.max_zero_time_events,
                "DEVS model is not legitimate: endless zero-time events"
            );
            self.times.update(&self.model, t);
        }
        debug_assert!(self.times.next_ns.is_none_or(|t| t > until_ns));
    }

    /// Delivers an external input at `at_ns`, after running the internal events due by then.
    pub fn inject(&mut self, at_ns: i64, x: M::Input, sink: &mut impl FnMut(i64, M::Output)) {
        assert!(
            at_ns >= self.times.last_ns,
            "input in the past: {at_ns} < {}",
            self.times.last_ns
        );
        self.advance_to(at_ns, sink);
        self.model.external(at_ns - self.times.last_ns, x);
        self.times.update(&self.model, at_ns);
        // Zero-time reactions (e.g. the Queue passing the command on) happen at once.
        self.advance_to(at_ns, sink);
    }

    /// Replaces the model's state (a flush) and reschedules it at `now_ns`.
    pub fn reset_with(&mut self, now_ns: i64, f: impl FnOnce(&mut M)) {
        f(&mut self.model);
        self.times.last_ns = now_ns;
        self.times.next_ns = self.model.time_advance_ns().map(|ta| now_ns + ta);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A processor that holds each job for 3 ns and drops jobs arriving while busy.
    #[derive(Debug, Default)]
    struct Processor {
        job: Option<u32>,
        remaining: i64,
    }

    impl Atomic for Processor {
        type Input = u32;
        type Output = u32;
        fn time_advance_ns(&self) -> Option<i64> {
            self.job.map(|_| self.remaining)
        }
        fn external(&mut self, elapsed_ns: i64, x: u32) {
            match self.job {
                None => {
                    self.job = Some(x);
                    self.remaining = 3;
                }
                Some(_) => self.remaining -= elapsed_ns,
            }
        }
        fn output(&self) -> Option<u32> {
            self.job
        }
        fn internal(&mut self) {
            self.job = None;
        }
    }

    #[test]
    fn root_simulator_interleaves_inputs_and_internal_events() {
        let mut sim = RootSimulator::new(Processor::default(), 0);
        let mut out = vec![];
        let mut sink = |t, y| out.push((t, y));
        sim.inject(1, 10, &mut sink);
        sim.inject(2, 11, &mut sink); // busy: dropped, remaining time shrinks by elapsed
        sim.inject(4, 12, &mut sink); // the job finishes at 4 first (confluent: internal first)
        sim.advance_to(100, &mut sink);
        assert_eq!(out, vec![(4, 10), (7, 12)]);
        assert_eq!(sim.next_event_ns(), None);
    }
}
