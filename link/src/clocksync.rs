//! NTP-style clock synchronisation from four-stamp ping/pong exchanges: round-trip time, the
//! offset between this side's clock and the peer's, and one-way delay estimates.
//!
//! For one exchange, t1 (ping sent) and t4 (pong received) are on this side's clock, t2 (ping
//! received) and t3 (pong sent) on the peer's (RFC 5905 §8):
//! ```text
//! rtt    = (t4 − t1) − (t3 − t2)
//! offset = ((t2 − t1) + (t3 − t4)) / 2          (peer clock − this clock)
//! ```
//! Whatever the split of the round trip between the two directions, the true offset lies in
//! [offset − rtt/2, offset + rtt/2]. Queueing only ever adds delay, so the sample with the
//! smallest rtt of the last N is the most trustworthy (the NTP clock filter); the estimate
//! follows it through an exponential smoother.
//!
//! Clock jumps: both sides stamp with `CLOCK_MONOTONIC`, which never jumps on one machine, but
//! the difference of two machines' clocks does when the peer reboots or resumes from suspend.
//! A sample whose interval [offset ± rtt/2] misses the estimate's own interval by more than
//! `step-threshold-ms` cannot be explained by delay; `step-confirm` such samples in a row that
//! agree with each other are a step: the filter restarts from them. A single such sample is a
//! spike and is ignored.
//!
//! Pure: stamps come from the caller, nothing reads a clock, nothing allocates after `new`.

pub use crate::params::{ClockSyncParams, MAX_STEP_CONFIRM, MAX_WINDOW};

/// One exchange, reduced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockSample {
    pub rtt_ns: i64,
    /// Peer clock − this clock (ns).
    pub offset_ns: i64,
    /// t4, when this side received the pong (this side's clock).
    pub at_ns: i64,
}

impl ClockSample {
    /// The sample of one exchange, or why it is unusable.
    pub fn from_stamps(
        t1_ns: i64,
        t2_ns: i64,
        t3_ns: i64,
        t4_ns: i64,
    ) -> Result<ClockSample, SampleRejected> {
        let local = t4_ns.checked_sub(t1_ns).ok_or(SampleRejected::Overflow)?;
        let remote = t3_ns.checked_sub(t2_ns).ok_or(SampleRejected::Overflow)?;
        if local < 0 || remote < 0 {
            return Err(SampleRejected::StampsOutOfOrder);
        }
        let rtt_ns = local - remote;
        if rtt_ns < 0 {
            return Err(SampleRejected::NegativeRtt);
        }
        let a = i128::from(t2_ns) - i128::from(t1_ns);
        let b = i128::from(t3_ns) - i128::from(t4_ns);
        let offset_ns =
            i64::try_from((a + b).div_euclid(2)).map_err(|_| SampleRejected::Overflow)?;
        Ok(ClockSample {
            rtt_ns,
            offset_ns,
            at_ns: t4_ns,
        })
    }

    /// Whether the true offset may be `offset_ns` given this sample (within rtt/2 + slack).
    fn admits(&self, offset_ns: i64, slack_ns: i64) -> bool {
        let miss = (i128::from(self.offset_ns) - i128::from(offset_ns)).abs();
        miss <= i128::from(self.rtt_ns / 2) + i128::from(slack_ns)
    }
}

/// Why an exchange was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleRejected {
    /// t4 < t1 or t3 < t2: a clock went backwards during the exchange (or a bogus pong).
    StampsOutOfOrder,
    /// The peer's hold time exceeds the round trip: the stamps are inconsistent.
    NegativeRtt,
    /// rtt above `max-rtt-ms`.
    TooSlow,
    /// Stamps so far apart that the arithmetic overflows.
    Overflow,
}

/// What one exchange did to the estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleOutcome {
    /// Used; the estimate was updated.
    Accepted,
    /// Inconsistent with the estimate; held back as a possible step (`pending` in a row so far).
    Suspect { pending: usize },
    /// A confirmed clock step: the filter restarted; `by_ns` = new offset − old offset.
    Stepped { by_ns: i64 },
    /// Not used.
    Rejected(SampleRejected),
}

/// Counters since `new` (for `link/state`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClockSyncCounters {
    pub accepted: u64,
    /// Inconsistent samples that did not (yet) make a step.
    pub suspects: u64,
    pub steps: u64,
    pub rejected: u64,
}

/// The estimator. One per peer; the "local" side is whoever owns it.
#[derive(Debug, Clone)]
pub struct ClockSync {
    params: ClockSyncParams,
    /// Ring of the last `params.window` accepted samples.
    window: [Option<ClockSample>; MAX_WINDOW],
    next: usize,
    /// Suspect samples in a row (at most `step_confirm`).
    pending: [Option<ClockSample>; MAX_STEP_CONFIRM],
    pending_len: usize,
    offset_ns: Option<f64>,
    counters: ClockSyncCounters,
}

impl ClockSync {
    /// An estimator with no samples. Out-of-range `window`/`step_confirm` are clamped (validate
    /// the params to report them).
    pub fn new(params: ClockSyncParams) -> Self {
        let params = ClockSyncParams {
            window: params.window.clamp(1, MAX_WINDOW),
            step_confirm: params.step_confirm.clamp(1, MAX_STEP_CONFIRM),
            gain: if params.gain > 0.0 && params.gain <= 1.0 {
                params.gain
            } else {
                1.0
            },
            ..params
        };
        Self {
            params,
            window: [None; MAX_WINDOW],
            next: 0,
            pending: [None; MAX_STEP_CONFIRM],
            pending_len: 0,
            offset_ns: None,
            counters: ClockSyncCounters::default(),
        }
    }

    /// Forgets every sample (e.g. when the peer starts a new session).
    pub fn reset(&mut self) {
        let counters = self.counters;
        *self = Self::new(self.params);
        self.counters = counters;
    }

    pub fn counters(&self) -> ClockSyncCounters {
        self.counters
    }

    /// Feeds one exchange: t1 ping sent, t4 pong received (this clock); t2 ping received, t3
    /// pong sent (the peer's clock, from the pong).
    pub fn on_exchange(&mut self, t1_ns: i64, t2_ns: i64, t3_ns: i64, t4_ns: i64) -> SampleOutcome {
        let sample = match ClockSample::from_stamps(t1_ns, t2_ns, t3_ns, t4_ns) {
            Ok(s) if (s.rtt_ns as f64) > self.params.max_rtt_ms * 1e6 => {
                Err(SampleRejected::TooSlow)
            }
            r => r,
        };
        match sample {
            Ok(s) => self.on_sample(s),
            Err(e) => {
                self.counters.rejected += 1;
                SampleOutcome::Rejected(e)
            }
        }
    }

    /// Feeds one reduced sample (see [`ClockSync::on_exchange`]).
    pub fn on_sample(&mut self, s: ClockSample) -> SampleOutcome {
        let slack_ns = (self.params.step_threshold_ms * 1e6) as i64;
        let Some(est) = self.offset_ns() else {
            self.push(s);
            self.offset_ns = Some(s.offset_ns as f64);
            self.counters.accepted += 1;
            return SampleOutcome::Accepted;
        };
        // The estimate is itself uncertain: by its best sample's rtt/2, and by how far the
        // smoother still lags behind that sample.
        let est_slack_ns = self
            .best()
            .map_or(0, |b| b.rtt_ns / 2 + (b.offset_ns - est).abs());
        if s.admits(est, slack_ns.saturating_add(est_slack_ns)) {
            // Consistent: any pending suspects were a spike.
            self.pending_len = 0;
            self.push(s);
            if let Some(best) = self.best() {
                let e = self.offset_ns.unwrap_or(best.offset_ns as f64);
                self.offset_ns = Some(e + self.params.gain * (best.offset_ns as f64 - e));
            }
            self.counters.accepted += 1;
            return SampleOutcome::Accepted;
        }
        // Inconsistent with the estimate: a spike, or the start of a step.
        let agrees = self.pending[..self.pending_len]
            .iter()
            .flatten()
            .all(|p| p.admits(s.offset_ns, slack_ns + s.rtt_ns / 2));
        if !agrees {
            self.pending_len = 0;
        }
        self.pending[self.pending_len] = Some(s);
        self.pending_len += 1;
        if self.pending_len < self.params.step_confirm {
            self.counters.suspects += 1;
            return SampleOutcome::Suspect {
                pending: self.pending_len,
            };
        }
        // Confirmed: restart the filter from the agreeing samples.
        let pending = self.pending;
        let n = self.pending_len;
        self.window = [None; MAX_WINDOW];
        self.next = 0;
        self.pending_len = 0;
        for p in pending[..n].iter().flatten() {
            self.push(*p);
        }
        let new = self.best().map_or(s.offset_ns, |b| b.offset_ns);
        self.offset_ns = Some(new as f64);
        self.counters.steps += 1;
        SampleOutcome::Stepped { by_ns: new - est }
    }

    fn push(&mut self, s: ClockSample) {
        self.window[self.next] = Some(s);
        self.next = (self.next + 1) % self.params.window;
    }

    /// The minimum-rtt sample of the window (the latest among equals).
    pub fn best(&self) -> Option<ClockSample> {
        self.window[..self.params.window]
            .iter()
            .flatten()
            .min_by_key(|s| (s.rtt_ns, std::cmp::Reverse(s.at_ns)))
            .copied()
    }

    /// Smoothed estimate of peer clock − this clock (ns).
    pub fn offset_ns(&self) -> Option<i64> {
        self.offset_ns.map(|o| o.round() as i64)
    }

    /// The round-trip time of the best sample (ns): the path's round trip without queueing.
    pub fn rtt_ns(&self) -> Option<i64> {
        self.best().map(|s| s.rtt_ns)
    }

    /// Bound on the offset error from delay asymmetry: half the best sample's rtt (ns).
    pub fn uncertainty_ns(&self) -> Option<i64> {
        self.best().map(|s| s.rtt_ns / 2)
    }

    /// A time on this clock expressed on the peer's clock.
    pub fn local_to_remote_ns(&self, local_ns: i64) -> Option<i64> {
        Some(local_ns.saturating_add(self.offset_ns()?))
    }

    /// A time on the peer's clock expressed on this clock.
    pub fn remote_to_local_ns(&self, remote_ns: i64) -> Option<i64> {
        Some(remote_ns.saturating_sub(self.offset_ns()?))
    }

    /// One-way delay of a datagram sent here at `local_send_ns` (this clock) and received by
    /// the peer at `remote_recv_ns` (its clock).
    pub fn one_way_local_to_remote_ns(
        &self,
        local_send_ns: i64,
        remote_recv_ns: i64,
    ) -> Option<i64> {
        Some(remote_recv_ns.saturating_sub(self.local_to_remote_ns(local_send_ns)?))
    }

    /// One-way delay of a datagram sent by the peer at `remote_send_ns` (its clock, e.g. the
    /// header's send stamp) and received here at `local_recv_ns`.
    pub fn one_way_remote_to_local_ns(
        &self,
        remote_send_ns: i64,
        local_recv_ns: i64,
    ) -> Option<i64> {
        Some(local_recv_ns.saturating_sub(self.remote_to_local_ns(remote_send_ns)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;
    use teleop::Link;
    use teleop::delay::{Delivery, LinkSpec, Profile};

    const MS: i64 = 1_000_000;

    /// Two clocks: the peer's reads `local + offset`. One exchange every `period`, with
    /// one-way delays drawn by two independent links.
    struct World {
        offset_ns: i64,
        up: Link,
        down: Link,
        hold_ns: i64,
        t: i64,
        period_ns: i64,
    }

    impl World {
        fn new(offset_ns: i64, spec: &LinkSpec, seed: u64) -> World {
            let spec = LinkSpec {
                delivery: Delivery::Reorder,
                ..spec.clone()
            };
            World {
                offset_ns,
                up: Link::new(&spec, seed),
                down: Link::new(&spec, seed + 1),
                hold_ns: 50_000,
                t: 1_000 * MS,
                period_ns: 200 * MS,
            }
        }

        /// One exchange; returns (t1, t2, t3, t4) and the true one-way delays.
        fn exchange(&mut self) -> ([i64; 4], i64, i64) {
            self.t += self.period_ns;
            let t1 = self.t;
            let a2 = t1 + self.up.raw_delay_ns(t1);
            let a3 = a2 + self.hold_ns;
            // Both links are drawn at t1 so their send times never decrease (the models used
            // here do not depend on time).
            let a4 = a3 + self.down.raw_delay_ns(t1);
            (
                [t1, a2 + self.offset_ns, a3 + self.offset_ns, a4],
                a2 - t1,
                a4 - a3,
            )
        }

        fn feed(&mut self, c: &mut ClockSync, n: usize) -> Vec<SampleOutcome> {
            (0..n)
                .map(|_| {
                    let ([t1, t2, t3, t4], _, _) = self.exchange();
                    c.on_exchange(t1, t2, t3, t4)
                })
                .collect()
        }
    }

    #[test]
    fn exchange_formulas_match_rfc5905() {
        // Peer clock 1 s ahead; 10 ms out, 30 ms back, 5 ms hold.
        let (t1, off) = (100 * MS, 1000 * MS);
        let t2 = t1 + 10 * MS + off;
        let t3 = t2 + 5 * MS;
        let t4 = t3 - off + 30 * MS;
        let s = ClockSample::from_stamps(t1, t2, t3, t4).unwrap();
        assert_eq!(s.rtt_ns, 40 * MS);
        // Asymmetry of 20 ms biases the offset by half of it.
        assert_eq!(s.offset_ns, off - 10 * MS);
        assert!(s.admits(off, 0), "the truth lies within rtt/2");
    }

    #[test]
    fn exchange_inconsistent_stamps_rejected() {
        let mut c = ClockSync::new(ClockSyncParams::default());
        assert_eq!(
            c.on_exchange(10, 0, 0, 5),
            SampleOutcome::Rejected(SampleRejected::StampsOutOfOrder)
        );
        assert_eq!(
            c.on_exchange(0, 100, 50, 10),
            SampleOutcome::Rejected(SampleRejected::StampsOutOfOrder)
        );
        assert_eq!(
            c.on_exchange(0, 0, 100, 10),
            SampleOutcome::Rejected(SampleRejected::NegativeRtt)
        );
        assert_eq!(
            c.on_exchange(0, 0, 0, 11_000 * MS),
            SampleOutcome::Rejected(SampleRejected::TooSlow)
        );
        assert_eq!(
            c.on_exchange(i64::MIN, 0, 0, i64::MAX),
            SampleOutcome::Rejected(SampleRejected::Overflow)
        );
        assert_eq!(c.counters().rejected, 5);
        assert_eq!(c.offset_ns(), None);
    }

    /// Over the bursty same-domain profile, the min-rtt filter keeps the offset within the
    /// best sample's rtt/2 of the truth, and one-way delay estimates follow the true ones.
    #[test]
    fn offset_converges_within_half_best_rtt_on_same_domain_delays() {
        let offset = -3_456_789_012_345;
        let mut w = World::new(offset, &LinkSpec::profile(Profile::SameDomain), 11);
        let mut c = ClockSync::new(ClockSyncParams::default());
        w.feed(&mut c, 50);
        let err = (c.offset_ns().unwrap() - offset).abs();
        let bound = c.uncertainty_ns().unwrap();
        assert!(err <= bound, "error {err} ns > rtt/2 {bound} ns");
        assert!(c.rtt_ns().unwrap() >= 12 * MS, "two 6 ms minimum legs");
        assert!(err < 5 * MS, "{err}");
        // One-way estimates: their error is the offset error.
        for _ in 0..20 {
            let ([t1, t2, t3, t4], up, down) = w.exchange();
            let err = (c.offset_ns().unwrap() - offset).abs();
            assert!(err < 5 * MS, "{err}");
            let est_up = c.one_way_local_to_remote_ns(t1, t2).unwrap();
            let est_down = c.one_way_remote_to_local_ns(t3, t4).unwrap();
            assert!((est_up - up).abs() <= err + 1, "{est_up} vs {up}");
            assert!((est_down - down).abs() <= err + 1, "{est_down} vs {down}");
            c.on_exchange(t1, t2, t3, t4);
        }
        assert_eq!(c.counters().steps, 0, "no false steps on a bursty link");
    }

    /// Constant symmetric delay: the estimate is exact; conversions are inverse.
    #[test]
    fn offset_exact_for_symmetric_constant_delay() {
        let spec = LinkSpec {
            model: teleop::delay::DelayModelSpec::Constant { delay_ms: 25.0 },
            ..LinkSpec::ideal()
        };
        let mut w = World::new(42 * MS + 7, &spec, 1);
        let mut c = ClockSync::new(ClockSyncParams::default());
        w.feed(&mut c, 3);
        assert_eq!(c.offset_ns(), Some(42 * MS + 7));
        assert_eq!(c.rtt_ns(), Some(50 * MS));
        assert_eq!(
            c.remote_to_local_ns(c.local_to_remote_ns(123).unwrap()),
            Some(123)
        );
    }

    fn jump_test(jump_ns: i64) {
        let spec = LinkSpec::profile(Profile::SameDomain);
        let mut w = World::new(5_000 * MS, &spec, 3);
        let mut c = ClockSync::new(ClockSyncParams::default());
        w.feed(&mut c, 30);
        let before = c.offset_ns().unwrap();
        assert!((before - 5_000 * MS).abs() < 5 * MS);
        w.offset_ns += jump_ns;
        let out = w.feed(&mut c, 10);
        let step_at = out
            .iter()
            .position(|o| matches!(o, SampleOutcome::Stepped { .. }))
            .unwrap_or_else(|| panic!("no step detected for a {jump_ns} ns jump: {out:?}"));
        assert!(step_at <= 4, "step confirmed after {} samples", step_at + 1);
        let SampleOutcome::Stepped { by_ns } = out[step_at] else {
            unreachable!()
        };
        assert!((by_ns - jump_ns).abs() < 10 * MS, "{by_ns} vs {jump_ns}");
        w.feed(&mut c, 20);
        let err = (c.offset_ns().unwrap() - w.offset_ns).abs();
        assert!(err < 5 * MS, "after the jump: error {err} ns");
        assert_eq!(c.counters().steps, 1);
    }

    #[test]
    fn clock_jump_forward_detected_and_reconverges() {
        jump_test(2_000 * MS);
    }

    #[test]
    fn clock_jump_backward_detected_and_reconverges() {
        jump_test(-750 * MS);
    }

    /// A single wild sample (a bogus or mis-stamped pong) is ignored, not a step.
    #[test]
    fn single_spike_is_ignored() {
        let spec = LinkSpec {
            model: teleop::delay::DelayModelSpec::Constant { delay_ms: 10.0 },
            ..LinkSpec::ideal()
        };
        let mut w = World::new(0, &spec, 1);
        let mut c = ClockSync::new(ClockSyncParams::default());
        w.feed(&mut c, 5);
        let ([t1, t2, t3, t4], _, _) = w.exchange();
        assert_eq!(
            c.on_exchange(t1, t2 + 900 * MS, t3 + 900 * MS, t4),
            SampleOutcome::Suspect { pending: 1 }
        );
        assert!(
            w.feed(&mut c, 5)
                .iter()
                .all(|o| *o == SampleOutcome::Accepted)
        );
        assert_eq!(c.offset_ns(), Some(0));
        assert_eq!(c.counters().suspects, 1);
        assert_eq!(c.counters().steps, 0);
    }

    /// Random but consistent stamps: the sample's interval always holds the true offset.
    #[test]
    fn sample_interval_always_contains_true_offset() {
        let mut rng = Pcg64Mcg::seed_from_u64(9);
        for _ in 0..10_000 {
            let off: i64 = rng.random_range(-1_000_000 * MS..1_000_000 * MS);
            let t1: i64 = rng.random_range(0..1_000_000 * MS);
            let up: i64 = rng.random_range(0..2_000 * MS);
            let hold: i64 = rng.random_range(0..10 * MS);
            let down: i64 = rng.random_range(0..2_000 * MS);
            let t2 = t1 + up + off;
            let t3 = t2 + hold;
            let t4 = t3 - off + down;
            let s = ClockSample::from_stamps(t1, t2, t3, t4).unwrap();
            assert_eq!(s.rtt_ns, up + down);
            assert!(s.admits(off, 1), "off {off} sample {s:?}");
        }
    }

    #[test]
    fn reset_forgets_samples_keeps_counters() {
        let mut c = ClockSync::new(ClockSyncParams::default());
        c.on_exchange(0, 10, 10, 20);
        c.reset();
        assert_eq!(c.offset_ns(), None);
        assert_eq!(c.counters().accepted, 1);
    }
}
