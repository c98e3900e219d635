//! [`Link`]: the runtime state of one direction of the internet link. For each packet it
//! answers "sent at `send_ns`: when does it arrive, or is it lost?" from a [`LinkSpec`] and a
//! seed, deterministically.
//!
//! Pure: no clock, no I/O. [`Link::new`] allocates (a copy of the bursts and of a trace);
//! [`Link::send`] does not allocate and runs in O(#bursts + log #trace samples).

use super::spec::{
    BurstSpec, DelayModelSpec, Delivery, LinkSpec, LogNormalSpec, MAX_DELAY_MS, OutageMode,
    TraceIndex,
};
use crate::time::{ns_to_s, s_to_ns};
use crate::validate::Violations;
use rand::Rng;
use rand_distr::{Exp1, StandardNormal};
use rand_pcg::Pcg64Mcg;

/// Counters of one direction since [`Link::new`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// Packets passed to `send`.
    pub sent: u64,
    /// Packets sent during a link cut (dropped, or held to its end).
    pub cut: u64,
    /// Packets lost (Bernoulli loss).
    pub lost: u64,
    /// In-order delivery: delivered packets whose arrival was pushed later by an earlier
    /// packet's arrival (the bunching).
    pub held: u64,
    /// Reorder delivery: delivered packets that arrive before an earlier-sent packet.
    pub reordered: u64,
    /// Two-state model: packets sent while the link was congested.
    pub congested: u64,
    /// Largest raw model delay of any packet, lost ones included (ns).
    pub max_delay_ns: i64,
    /// Largest arrival − send of a delivered packet, in-order holding included (ns).
    pub max_lag_ns: i64,
}

/// Everything `send` decided about one packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SendOutcome {
    pub send_ns: i64,
    /// The raw one-way delay the model drew (base + bursts), before in-order holding (ns).
    /// Drawn for lost packets too, so the k-th packet's delay does not depend on loss.
    pub delay_ns: i64,
    /// Arrival time, `None` if lost. In order: ≥ `send_ns + delay_ns` and ≥ every earlier
    /// arrival; reorder: exactly `send_ns + delay_ns`.
    pub arrival_ns: Option<i64>,
    /// Whether the two-state model was congested at `send_ns` (false for other models).
    pub congested: bool,
}

impl SendOutcome {
    /// arrival − send of a delivered packet (ns).
    pub fn lag_ns(&self) -> Option<i64> {
        self.arrival_ns.map(|a| a - self.send_ns)
    }
}

/// Runtime state of one direction. Pure and seeded: the same spec, seed and send times give
/// the same arrivals bit for bit.
///
/// Three independent random streams, all from a SplitMix64 expansion of the seed: delay draws,
/// loss draws and two-state transitions. So enabling loss does not change the delays, and
/// changing a state's distribution does not change when the link is congested.
///
/// Model time (bursts, traces, the two-state chain) is `send_ns − epoch_ns` with epoch 0 by
/// default; an emulator that stamps packets with `CLOCK_MONOTONIC` sets the epoch to its start
/// ([`Link::with_epoch_ns`]) so that a burst at 10 s happens 10 s after start.
#[derive(Debug, Clone)]
pub struct Link {
    model: Model,
    bursts: Vec<BurstSpec>,
    /// Link cuts: model-time window [start, end) and what they do.
    outages: Vec<(i64, i64, OutageMode)>,
    loss: f64,
    delivery: Delivery,
    epoch_ns: i64,
    delay_rng: Pcg64Mcg,
    loss_rng: Pcg64Mcg,
    state_rng: Pcg64Mcg,
    last_send_ns: i64,
    /// Latest arrival of any delivered packet so far (`i64::MIN` before the first).
    last_arrival_ns: i64,
    /// Index of the next packet (lost ones count), for trace replay by index.
    next_index: u64,
    counters: LinkCounters,
}

#[derive(Debug, Clone)]
enum Model {
    Zero,
    Constant { delay_ms: f64 },
    LogNormal(LogNormalSpec),
    TwoState(TwoState),
    Trace(Trace),
}

impl Link {
    /// A link for `spec`. Panics if `spec` does not validate (call [`LinkSpec::validate`] when
    /// loading configuration, or use [`Link::try_new`]).
    pub fn new(spec: &LinkSpec, seed: u64) -> Link {
        match Self::try_new(spec, seed) {
            Ok(link) => link,
            Err(v) => panic!("Link::new: invalid link spec:\n{v}"),
        }
    }

    /// A link for `spec`, or every validation failure (field paths relative to the spec).
    pub fn try_new(spec: &LinkSpec, seed: u64) -> Result<Link, Violations> {
        let mut v = Violations::new();
        spec.validate("", &mut v);
        v.into_result()?;

        let mut sm = seed;
        let mut stream = || {
            let hi = u128::from(splitmix64(&mut sm));
            let lo = u128::from(splitmix64(&mut sm));
            Pcg64Mcg::new((hi << 64) | lo)
        };
        let delay_rng = stream();
        let loss_rng = stream();
        let mut state_rng = stream();

        let model = match &spec.model {
            DelayModelSpec::None => Model::Zero,
            DelayModelSpec::Constant { delay_ms } => Model::Constant {
                delay_ms: *delay_ms,
            },
            DelayModelSpec::Profile {
                profile,
                clip_to_max,
            } => Model::LogNormal(profile.lognormal(*clip_to_max)),
            DelayModelSpec::LogNormal {
                min_ms,
                mu,
                sigma,
                max_ms,
            } => Model::LogNormal(LogNormalSpec {
                min_ms: *min_ms,
                mu: *mu,
                sigma: *sigma,
                max_ms: *max_ms,
            }),
            DelayModelSpec::TwoState {
                normal,
                congested,
                mean_normal_s,
                mean_congested_s,
            } => Model::TwoState(TwoState::new(
                *normal,
                *congested,
                *mean_normal_s,
                *mean_congested_s,
                &mut state_rng,
            )),
            DelayModelSpec::Trace {
                samples,
                by,
                repeat,
            } => Model::Trace(Trace::new(samples, *by, *repeat)),
        };
        Ok(Link {
            model,
            bursts: spec.bursts.clone(),
            outages: spec
                .outages
                .iter()
                .map(|o| {
                    let (a, b) = o.window_ns();
                    (a, b, o.mode)
                })
                .collect(),
            loss: spec.loss,
            delivery: spec.delivery,
            epoch_ns: 0,
            delay_rng,
            loss_rng,
            state_rng,
            last_send_ns: i64::MIN,
            last_arrival_ns: i64::MIN,
            next_index: 0,
            counters: LinkCounters::default(),
        })
    }

    /// Sets the time that model time 0 corresponds to (bursts, traces and the two-state chain
    /// are evaluated at `send_ns − epoch_ns`). Call before the first `send`.
    pub fn with_epoch_ns(mut self, epoch_ns: i64) -> Link {
        assert!(
            self.counters.sent == 0,
            "Link::with_epoch_ns after packets were sent"
        );
        self.epoch_ns = epoch_ns;
        self
    }

    /// Packet sent at `send_ns` (non-decreasing across calls; asserted). Returns its arrival
    /// time, or `None` if it is lost.
    pub fn send(&mut self, send_ns: i64) -> Option<i64> {
        self.send_detailed(send_ns).arrival_ns
    }

    /// The raw model delay for a packet sent at `send_ns`, before in-order holding (ns). This
    /// is a full `send` (it advances every stream and counts the packet) that reports the delay.
    pub fn raw_delay_ns(&mut self, send_ns: i64) -> i64 {
        self.send_detailed(send_ns).delay_ns
    }

    /// Like [`Link::send`], reporting the raw delay and the model state as well.
    pub fn send_detailed(&mut self, send_ns: i64) -> SendOutcome {
        assert!(
            send_ns >= self.last_send_ns,
            "Link::send: send times must not decrease ({send_ns} after {})",
            self.last_send_ns
        );
        self.last_send_ns = send_ns;
        let index = self.next_index;
        self.next_index += 1;
        let rel_ns = send_ns.saturating_sub(self.epoch_ns);
        let rel_s = ns_to_s(rel_ns);

        let mut congested = false;
        let base_ms = match &mut self.model {
            Model::Zero => 0.0,
            Model::Constant { delay_ms } => *delay_ms,
            Model::LogNormal(ln) => ln.draw_ms(self.delay_rng.sample(StandardNormal)),
            Model::TwoState(ts) => {
                ts.advance(rel_ns, &mut self.state_rng);
                congested = ts.congested;
                let ln = if ts.congested {
                    &ts.congested_delay
                } else {
                    &ts.normal_delay
                };
                ln.draw_ms(self.delay_rng.sample(StandardNormal))
            }
            Model::Trace(tr) => match tr.by {
                TraceIndex::Time => tr.at_time(rel_ns),
                TraceIndex::Index => tr.at_index(index),
            },
        };
        let burst_ms: f64 = self.bursts.iter().map(|b| b.value_ms(rel_s)).sum();
        let delay_ms = (base_ms + burst_ms).clamp(0.0, MAX_DELAY_MS);
        let delay_ns = (delay_ms * 1.0e6).round() as i64;

        // Drawn for every packet so that the loss stream stays aligned with the packet index.
        let lost = self.loss_rng.random::<f64>() < self.loss;

        let c = &mut self.counters;
        c.sent += 1;
        c.max_delay_ns = c.max_delay_ns.max(delay_ns);
        if congested {
            c.congested += 1;
        }
        let cut = self
            .outages
            .iter()
            .find(|(a, b, _)| (*a..*b).contains(&rel_ns))
            .map(|&(_, b, mode)| (b, mode));
        let arrival_ns = if lost {
            c.lost += 1;
            None
        } else if let Some((_, OutageMode::Drop)) = cut {
            c.cut += 1;
            None
        } else {
            let mut direct = send_ns.saturating_add(delay_ns);
            if let Some((end, OutageMode::HoldAndDeliver)) = cut {
                c.cut += 1;
                direct = direct.max(end.saturating_add(self.epoch_ns));
            }
            let arrival = match self.delivery {
                Delivery::InOrder => {
                    if self.last_arrival_ns > direct {
                        c.held += 1;
                    }
                    direct.max(self.last_arrival_ns)
                }
                Delivery::Reorder => {
                    if self.last_arrival_ns > direct {
                        c.reordered += 1;
                    }
                    direct
                }
            };
            self.last_arrival_ns = self.last_arrival_ns.max(arrival);
            c.max_lag_ns = c.max_lag_ns.max(arrival - send_ns);
            Some(arrival)
        };
        SendOutcome {
            send_ns,
            delay_ns,
            arrival_ns,
            congested,
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> LinkCounters {
        self.counters
    }

    /// Whether the two-state model is congested as of the last send (false for other models).
    pub fn congested(&self) -> bool {
        matches!(&self.model, Model::TwoState(ts) if ts.congested)
    }

    pub fn delivery(&self) -> Delivery {
        self.delivery
    }
}

/// SplitMix64 (Steele, Lea, Flood 2014): turns any seed, 0 included, into well-mixed words.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The two-state continuous-time Markov chain (§3.3), advanced lazily to each send time.
#[derive(Debug, Clone)]
struct TwoState {
    normal_delay: LogNormalSpec,
    congested_delay: LogNormalSpec,
    mean_normal_s: f64,
    mean_congested_s: f64,
    congested: bool,
    /// Model time of the next state change (ns).
    next_switch_ns: i64,
}

impl TwoState {
    fn new(
        normal_delay: LogNormalSpec,
        congested_delay: LogNormalSpec,
        mean_normal_s: f64,
        mean_congested_s: f64,
        rng: &mut Pcg64Mcg,
    ) -> Self {
        let mut ts = Self {
            normal_delay,
            congested_delay,
            mean_normal_s,
            mean_congested_s,
            congested: false,
            next_switch_ns: 0,
        };
        ts.next_switch_ns = ts.sojourn_ns(rng);
        ts
    }

    /// An exponential sojourn in the current state, at least 1 ns so time always advances.
    fn sojourn_ns(&self, rng: &mut Pcg64Mcg) -> i64 {
        let mean_s = if self.congested {
            self.mean_congested_s
        } else {
            self.mean_normal_s
        };
        let e: f64 = rng.sample(Exp1);
        s_to_ns((e * mean_s).min(1.0e9)).max(1)
    }

    /// Moves the chain to model time `t_ns` in O(1), however long the gap since the last send.
    ///
    /// At the pending switch the chain enters the other state s₀. Its state after a further
    /// Δ is drawn from the exact transition probability of a two-state chain,
    /// P(congested) = π_c + (1{s₀ = c} − π_c)·e^{−(λ+μ)Δ} with λ = 1/mean_n, μ = 1/mean_c,
    /// π_c = mean_c/(mean_n + mean_c); by memorylessness the time to the next switch is then a
    /// fresh exponential sojourn. This avoids a loop over every switch in a long gap.
    fn advance(&mut self, t_ns: i64, rng: &mut Pcg64Mcg) {
        if t_ns < self.next_switch_ns {
            return;
        }
        let entered_congested = !self.congested;
        let elapsed_s = ns_to_s(t_ns - self.next_switch_ns);
        let rate = 1.0 / self.mean_normal_s + 1.0 / self.mean_congested_s;
        let pi_c = self.mean_congested_s / (self.mean_normal_s + self.mean_congested_s);
        let start = if entered_congested { 1.0 } else { 0.0 };
        let p_c = pi_c + (start - pi_c) * (-rate * elapsed_s).exp();
        self.congested = rng.random::<f64>() < p_c;
        self.next_switch_ns = t_ns.saturating_add(self.sojourn_ns(rng));
    }
}

/// A delay trace prepared for lookup: times in model ns, delays in ms.
#[derive(Debug, Clone)]
struct Trace {
    t_ns: Vec<i64>,
    delay_ms: Vec<f64>,
    by: TraceIndex,
    repeat: bool,
    /// Length of one repetition: from the first sample to the last plus one mean sample
    /// spacing, so that a trace of n probes taken every Δ repeats every n·Δ and each sample,
    /// the last included, holds for Δ. 0 for a single sample (constant).
    period_ns: i64,
}

impl Trace {
    fn new(samples: &[super::trace::TraceSample], by: TraceIndex, repeat: bool) -> Self {
        let t_ns: Vec<i64> = samples.iter().map(|s| s_to_ns(s.t_s)).collect();
        let delay_ms = samples.iter().map(|s| s.delay_ms).collect();
        let n = t_ns.len();
        let period_ns = if n >= 2 {
            let span = t_ns[n - 1] - t_ns[0];
            span + span / (n as i64 - 1)
        } else {
            0
        };
        Self {
            t_ns,
            delay_ms,
            by,
            repeat,
            period_ns,
        }
    }

    /// Step-hold: the last sample with t ≤ `t_ns`; the first before the first sample; after the
    /// last, the trace again from the start if `repeat`, else the last sample.
    fn at_time(&self, t_ns: i64) -> f64 {
        let t0 = self.t_ns[0];
        let mut t = t_ns;
        if self.repeat && self.period_ns > 0 && t >= t0 + self.period_ns {
            t = t0 + (t - t0).rem_euclid(self.period_ns);
        }
        let i = self.t_ns.partition_point(|&x| x <= t);
        self.delay_ms[i.saturating_sub(1)]
    }

    /// The k-th sample; after the end, wrap if `repeat`, else the last sample.
    fn at_index(&self, k: u64) -> f64 {
        let n = self.delay_ms.len() as u64;
        let i = if k < n {
            k
        } else if self.repeat {
            k % n
        } else {
            n - 1
        };
        self.delay_ms[i as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::delay::spec::{BurstShape, Profile};
    use crate::delay::trace::{TraceSample, parse_trace_csv};
    use crate::stats::{
        DelayStats, autocorrelation, ks_critical_value_one_sample, ks_one_sample, quantile,
    };
    use crate::time::NS_PER_S;
    use proptest::prelude::*;

    const PERIOD_NS: i64 = 400_000_000; // T = 0.4 s

    fn run(link: &mut Link, period_ns: i64, n: usize) -> Vec<SendOutcome> {
        (0..n)
            .map(|k| link.send_detailed(k as i64 * period_ns))
            .collect()
    }

    fn with_model(model: DelayModelSpec) -> LinkSpec {
        LinkSpec {
            model,
            ..LinkSpec::ideal()
        }
    }

    fn all_kinds() -> Vec<LinkSpec> {
        vec![
            LinkSpec::ideal(),
            with_model(DelayModelSpec::Constant { delay_ms: 25.0 }),
            LinkSpec::default(),
            LinkSpec {
                loss: 0.1,
                delivery: Delivery::Reorder,
                ..LinkSpec::profile(Profile::Mon)
            },
            with_model(DelayModelSpec::LogNormal {
                min_ms: 1.0,
                mu: 3.0,
                sigma: 1.0,
                max_ms: None,
            }),
            with_model(DelayModelSpec::two_state_default()),
            with_model(DelayModelSpec::Trace {
                samples: vec![
                    TraceSample {
                        t_s: 0.0,
                        delay_ms: 5.0,
                    },
                    TraceSample {
                        t_s: 3.0,
                        delay_ms: 50.0,
                    },
                ],
                by: TraceIndex::Time,
                repeat: true,
            }),
        ]
    }

    #[test]
    fn link_same_seed_same_outcomes_bit_for_bit() {
        for spec in all_kinds() {
            let a = run(&mut Link::new(&spec, 42), PERIOD_NS, 500);
            let b = run(&mut Link::new(&spec, 42), PERIOD_NS, 500);
            assert_eq!(a, b, "{spec:?}");
        }
    }

    #[test]
    fn link_different_seeds_give_different_delays() {
        let spec = LinkSpec::profile(Profile::SameDomain);
        let a = run(&mut Link::new(&spec, 1), PERIOD_NS, 100);
        let b = run(&mut Link::new(&spec, 2), PERIOD_NS, 100);
        let same = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x.delay_ns == y.delay_ns)
            .count();
        assert!(same < 5, "{same} of 100 delays equal across seeds");
        // Seed 0 is a valid seed (SplitMix64 mixes it).
        let z = run(&mut Link::new(&spec, 0), PERIOD_NS, 100);
        assert!(
            z.iter()
                .map(|o| o.delay_ns)
                .collect::<std::collections::HashSet<_>>()
                .len()
                > 90
        );
    }

    #[test]
    fn outages_drop_or_hold_what_is_sent_during_them() {
        use crate::delay::{OutageDirection, OutageMode, OutageSpec};
        let cut = |mode| LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: 100.0 },
            outages: vec![OutageSpec {
                start_s: 1.0,
                duration_s: 2.0,
                direction: OutageDirection::Both,
                mode,
            }],
            ..LinkSpec::ideal()
        };
        let sends: Vec<i64> = (0..40).map(|k| k * 100_000_000).collect();
        let mut drop = Link::new(&cut(OutageMode::Drop), 1);
        let mut hold = Link::new(&cut(OutageMode::HoldAndDeliver), 1);
        for &t in &sends {
            let (d, h) = (drop.send(t), hold.send(t));
            if (1_000_000_000..3_000_000_000).contains(&t) {
                assert_eq!(d, None, "sent at {t} ns");
                assert_eq!(h, Some(3_000_000_000), "sent at {t} ns");
            } else {
                assert_eq!(d, Some(t + 100_000_000));
                assert_eq!(h, Some(t + 100_000_000));
            }
        }
        assert_eq!(drop.stats().cut, 20);
        assert_eq!(hold.stats().cut, 20);
        assert_eq!(drop.stats().lost, 0);
    }

    #[test]
    fn link_loss_does_not_change_delay_draws() {
        for base in all_kinds() {
            let lossy = LinkSpec {
                loss: 0.5,
                ..base.clone()
            };
            let lossless = LinkSpec { loss: 0.0, ..base };
            let a = run(&mut Link::new(&lossless, 9), PERIOD_NS, 400);
            let b = run(&mut Link::new(&lossy, 9), PERIOD_NS, 400);
            assert!(b.iter().any(|o| o.arrival_ns.is_none()));
            assert!(
                a.iter()
                    .zip(&b)
                    .all(|(x, y)| x.delay_ns == y.delay_ns && x.congested == y.congested)
            );
        }
    }

    /// Bernoulli loss: the loss fraction is close to p.
    #[test]
    fn link_loss_fraction_close_to_p() {
        for p in [0.01, 0.2, 0.5] {
            let n = 100_000;
            let mut link = Link::new(
                &LinkSpec {
                    loss: p,
                    ..LinkSpec::profile(Profile::SameDomain)
                },
                5,
            );
            let lost = (0..n)
                .filter(|&k| link.send(k as i64 * 1_000_000).is_none())
                .count();
            let se = (p * (1.0 - p) / n as f64).sqrt();
            let frac = lost as f64 / n as f64;
            assert!((frac - p).abs() < 5.0 * se, "p = {p}: lost {frac}");
            assert_eq!(link.stats().lost, lost as u64);
            assert_eq!(link.stats().sent, n as u64);
        }
    }

    #[test]
    fn link_zero_loss_never_loses_full_loss_always_loses() {
        let mut link = Link::new(&LinkSpec::default(), 3);
        assert!((0..100_000).all(|k| link.send(k * 1_000_000).is_some()));
        let mut dead = Link::new(
            &LinkSpec {
                loss: 1.0,
                ..LinkSpec::default()
            },
            3,
        );
        assert!((0..10_000).all(|k| dead.send(k * 1_000_000).is_none()));
    }

    #[test]
    fn link_none_and_constant_are_exact() {
        let mut ideal = Link::new(&LinkSpec::ideal(), 1);
        assert_eq!(ideal.send(123), Some(123));
        let mut c = Link::new(&with_model(DelayModelSpec::Constant { delay_ms: 12.5 }), 1);
        assert_eq!(c.send(1_000), Some(1_000 + 12_500_000));
        assert_eq!(c.send(1_000), Some(1_000 + 12_500_000));
    }

    /// §3.3 "keep order, TCP-like": arrival(k) = max(arrival(k−1), send(k) + d(k)).
    #[test]
    fn link_in_order_follows_tcp_recursion() {
        let mut link = Link::new(&LinkSpec::profile(Profile::Mon), 17);
        let out = run(&mut link, PERIOD_NS, 2000);
        let mut prev = i64::MIN;
        for o in &out {
            let expect = prev.max(o.send_ns + o.delay_ns);
            assert_eq!(o.arrival_ns, Some(expect));
            prev = expect;
        }
        let held = out
            .iter()
            .filter(|o| o.arrival_ns != Some(o.send_ns + o.delay_ns))
            .count();
        assert!(held > 0);
        assert_eq!(link.stats().held, held as u64);
    }

    #[test]
    fn link_reorder_arrivals_can_be_out_of_order() {
        let spec = LinkSpec {
            delivery: Delivery::Reorder,
            ..LinkSpec::profile(Profile::SameDomain)
        };
        let mut link = Link::new(&spec, 4);
        let out = run(&mut link, 10_000_000, 2000); // 10 ms apart: a big draw is overtaken
        let mut latest = i64::MIN;
        let mut overtaken = 0;
        for o in &out {
            let a = o.arrival_ns.unwrap();
            assert_eq!(a, o.send_ns + o.delay_ns);
            if a < latest {
                overtaken += 1;
            }
            latest = latest.max(a);
        }
        assert!(overtaken > 10, "only {overtaken} reordered");
        assert_eq!(link.stats().reordered, overtaken);
        assert_eq!(link.stats().held, 0);
    }

    /// §3.3 caution: i.i.d. same-country draws delivered in order pile up lag; in a 40 s run
    /// at T = 0.4 s the lag exceeds 10 s (the spec says "tens of seconds").
    #[test]
    fn iid_same_country_in_order_lag_exceeds_10_s() {
        for seed in 0..10 {
            let mut link = Link::new(&LinkSpec::profile(Profile::SameCountry), seed);
            let out = run(&mut link, PERIOD_NS, 100);
            let max_lag = out.iter().filter_map(SendOutcome::lag_ns).max().unwrap();
            assert!(
                max_lag > 10 * NS_PER_S,
                "seed {seed}: max lag {} s",
                ns_to_s(max_lag)
            );
            assert_eq!(link.stats().max_lag_ns, max_lag);
        }
    }

    /// §3.3: the same-domain profile plus the Fig. 4.31 burst keeps the lag near the thesis's
    /// ~1.4 s. The lag is bounded by peak + the profile's max (2.29 s) by construction; a base
    /// draw above ~0.15 s right at a peak is rare (≈ 3 % of runs), so the 1.5 s check allows
    /// one run in ten to exceed it.
    #[test]
    fn thesis_burst_in_order_lag_stays_below_1_5_s() {
        let seeds = 0..20;
        let mut below = 0;
        for seed in seeds.clone() {
            let mut link = Link::new(&LinkSpec::same_domain_with_thesis_burst(), seed);
            let out = run(&mut link, PERIOD_NS, 100);
            let max_lag = out.iter().filter_map(SendOutcome::lag_ns).max().unwrap();
            assert!(max_lag <= 2_290_000_000, "seed {seed}: {max_lag}");
            assert!(
                max_lag >= 1_280_000_000,
                "seed {seed}: the burst must show: {max_lag}"
            );
            if max_lag <= 1_500_000_000 {
                below += 1;
            }
        }
        assert!(below >= 18, "only {below} of 20 runs kept the lag ≤ 1.5 s");
    }

    fn bunched(out: &[SendOutcome]) -> usize {
        // Inter-arrival gaps below 0.1·T (§4: "fraction below 0.1·T").
        out.windows(2)
            .filter(|w| w[1].arrival_ns.unwrap() - w[0].arrival_ns.unwrap() < PERIOD_NS / 10)
            .count()
    }

    /// The sawtooth's instant drop makes in-order delivery bunch the packets sent after each
    /// peak (arriving together with the peak packet); a triangle of the same peak does not.
    #[test]
    fn thesis_burst_sawtooth_bunches_triangle_does_not() {
        let mut saw_total = 0;
        let mut tri_total = 0;
        for seed in 0..10 {
            let saw = run(
                &mut Link::new(&LinkSpec::same_domain_with_thesis_burst(), seed),
                PERIOD_NS,
                100,
            );
            let mut tri_spec = LinkSpec::same_domain_with_thesis_burst();
            tri_spec.bursts[0].shape = BurstShape::Triangle;
            tri_spec.bursts[0].count = 1;
            let tri = run(&mut Link::new(&tri_spec, seed), PERIOD_NS, 100);
            // After each of the two drops (15 s and 20 s) the next packets wait for the peak one.
            for drop_s in [15.0, 20.0] {
                let held: Vec<&SendOutcome> = saw
                    .iter()
                    .filter(|o| {
                        let t = ns_to_s(o.send_ns);
                        t > drop_s
                            && t < drop_s + 1.0
                            && o.arrival_ns != Some(o.send_ns + o.delay_ns)
                    })
                    .collect();
                assert!(
                    held.len() >= 2,
                    "seed {seed}: {} held after {drop_s} s",
                    held.len()
                );
            }
            saw_total += bunched(&saw);
            tri_total += bunched(&tri);
        }
        assert!(saw_total >= 40, "sawtooth bunched gaps: {saw_total}");
        assert!(
            tri_total * 4 < saw_total,
            "triangle {tri_total} vs sawtooth {saw_total}"
        );
        // The peak stays about 1.4 s.
        let mut link = Link::new(&LinkSpec::same_domain_with_thesis_burst(), 0);
        run(&mut link, PERIOD_NS, 100);
        let max_s = ns_to_s(link.stats().max_delay_ns);
        assert!((1.3..1.6).contains(&max_s), "max delay {max_s} s");
    }

    #[test]
    fn burst_time_follows_epoch() {
        let spec = LinkSpec {
            bursts: vec![BurstSpec {
                start_s: 10.0,
                end_s: 20.0,
                peak_ms: 1000.0,
                shape: BurstShape::Triangle,
                count: 1,
            }],
            ..LinkSpec::ideal()
        };
        let epoch = 5 * NS_PER_S;
        let mut link = Link::new(&spec, 0).with_epoch_ns(epoch);
        assert_eq!(
            link.send(14 * NS_PER_S),
            Some(14 * NS_PER_S),
            "model time 9 s: no burst"
        );
        assert_eq!(
            link.send(20 * NS_PER_S),
            Some(21 * NS_PER_S),
            "model time 15 s: the peak"
        );
    }

    /// §3.2 / X1: sampling a profile reproduces its fit: KS against the analytic CDF, median,
    /// and the mean within 5 standard errors.
    #[test]
    fn profile_samples_match_fit_and_table_mean() {
        for p in Profile::ALL {
            let spec = with_model(DelayModelSpec::Profile {
                profile: p,
                clip_to_max: false,
            });
            let spec = LinkSpec {
                delivery: Delivery::Reorder,
                ..spec
            };
            let mut link = Link::new(&spec, 21);
            let n = 200_000;
            let mut d: Vec<f64> = (0..n).map(|k| link.raw_delay_ns(k) as f64 / 1e6).collect();
            let row = p.stats();
            let s = DelayStats::from_samples(&d);
            let se = row.std_ms / (n as f64).sqrt();
            assert!(
                (s.mean_ms - row.mean_ms).abs() < 5.0 * se,
                "{p:?}: mean {} vs {}",
                s.mean_ms,
                row.mean_ms
            );
            assert!(s.min_ms >= row.min_ms);
            let f = p.lognormal(false);
            let median = quantile(&mut d, 0.5);
            assert!(
                (median / f.median_ms() - 1.0).abs() < 0.02,
                "{p:?}: median {median}"
            );
            let ks = ks_one_sample(&mut d, |x| f.cdf_ms(x));
            // 1 ns rounding of the draws is far below the resolution of D.
            assert!(
                ks < ks_critical_value_one_sample(d.len(), 0.001),
                "{p:?}: D = {ks}"
            );
        }
    }

    /// Clipping keeps every draw within the row's measured max; the unclipped fit does
    /// exceed it (P ≈ 6.5·10⁻⁴ per draw for same country).
    #[test]
    fn profile_clip_to_max_keeps_draws_within_max() {
        let max_ns = (Profile::SameCountry.stats().max_ms * 1e6) as i64;
        let mut clipped = Link::new(&LinkSpec::profile(Profile::SameCountry), 8);
        let mut free = Link::new(
            &with_model(DelayModelSpec::Profile {
                profile: Profile::SameCountry,
                clip_to_max: false,
            }),
            8,
        );
        let mut over = 0;
        for k in 0..100_000 {
            assert!(clipped.raw_delay_ns(k) <= max_ns);
            if free.raw_delay_ns(k) > max_ns {
                over += 1;
            }
        }
        assert!(
            (20..150).contains(&over),
            "{over} unclipped draws above max"
        );
        assert_eq!(clipped.stats().max_delay_ns, max_ns);
    }

    #[test]
    fn huge_lognormal_draws_are_capped_at_max_delay() {
        let spec = with_model(DelayModelSpec::LogNormal {
            min_ms: 0.0,
            mu: 13.0,
            sigma: 10.0,
            max_ms: None,
        });
        let mut link = Link::new(&spec, 1);
        let cap = (MAX_DELAY_MS * 1e6) as i64;
        let out = run(&mut link, 1, 1000);
        assert!(out.iter().all(|o| o.delay_ns <= cap));
        assert!(out.iter().any(|o| o.delay_ns == cap));
    }

    /// §3.3: the long-run fraction of time congested is mean_c/(mean_n + mean_c).
    #[test]
    fn two_state_congested_fraction_matches_stationary() {
        for (mn, mc) in [(20.0, 3.0), (2.0, 2.0)] {
            let spec = with_model(DelayModelSpec::TwoState {
                normal: LogNormalSpec::normal_default(),
                congested: LogNormalSpec::congested_default(),
                mean_normal_s: mn,
                mean_congested_s: mc,
            });
            let mut link = Link::new(&spec, 77);
            let n = 500_000; // 200 000 s at 0.4 s: ≈ 8700 cycles of (20 + 3) s
            for k in 0..n {
                link.send(k as i64 * PERIOD_NS);
            }
            let frac = link.stats().congested as f64 / n as f64;
            let expect = mc / (mn + mc);
            assert!(
                (frac - expect).abs() < 0.01,
                "({mn}, {mc}): {frac} vs {expect}"
            );
        }
    }

    /// Long gaps between sends use the exact transition law, not a walk over every switch:
    /// sampling every 100 s gives the same stationary fraction.
    #[test]
    fn two_state_sparse_sends_still_stationary() {
        let mut link = Link::new(&with_model(DelayModelSpec::two_state_default()), 5);
        let n = 100_000;
        for k in 0..n {
            link.send(k as i64 * 100 * NS_PER_S);
        }
        let frac = link.stats().congested as f64 / n as f64;
        assert!((frac - 3.0 / 23.0).abs() < 0.01, "{frac}");
    }

    /// §3.3: the two-state model's delays are correlated in time; i.i.d. draws are not.
    #[test]
    fn two_state_delays_are_autocorrelated() {
        let n = 100_000;
        let delays = |spec: &LinkSpec| -> Vec<f64> {
            let mut link = Link::new(spec, 13);
            (0..n)
                .map(|k| link.raw_delay_ns(k as i64 * PERIOD_NS) as f64)
                .collect()
        };
        let two = delays(&with_model(DelayModelSpec::two_state_default()));
        let iid = delays(&LinkSpec::profile(Profile::SameDomain));
        let r_two = autocorrelation(&two, 1);
        let r_iid = autocorrelation(&iid, 1);
        assert!(r_two > 0.2, "two-state lag-1 autocorrelation {r_two}");
        assert!(r_iid.abs() < 0.02, "iid lag-1 autocorrelation {r_iid}");
        // Congested delays are an order of magnitude above normal ones.
        let mut link = Link::new(&with_model(DelayModelSpec::two_state_default()), 13);
        let out = run(&mut link, PERIOD_NS, n);
        let mut cong: Vec<f64> = out
            .iter()
            .filter(|o| o.congested)
            .map(|o| o.delay_ns as f64 / 1e6)
            .collect();
        let mut norm: Vec<f64> = out
            .iter()
            .filter(|o| !o.congested)
            .map(|o| o.delay_ns as f64 / 1e6)
            .collect();
        let (mc, mn) = (quantile(&mut cong, 0.5), quantile(&mut norm, 0.5));
        assert!(
            (mc / LogNormalSpec::congested_default().median_ms() - 1.0).abs() < 0.05,
            "{mc}"
        );
        assert!(
            (mn / LogNormalSpec::normal_default().median_ms() - 1.0).abs() < 0.05,
            "{mn}"
        );
    }

    /// The state chain has its own stream: changing a state's delay law leaves the congestion
    /// periods unchanged.
    #[test]
    fn two_state_chain_independent_of_delay_laws() {
        let a = with_model(DelayModelSpec::two_state_default());
        let b = with_model(DelayModelSpec::TwoState {
            normal: LogNormalSpec {
                min_ms: 1.0,
                mu: 0.0,
                sigma: 0.1,
                max_ms: None,
            },
            congested: LogNormalSpec {
                min_ms: 100.0,
                mu: 2.0,
                sigma: 0.1,
                max_ms: None,
            },
            mean_normal_s: 20.0,
            mean_congested_s: 3.0,
        });
        let ca: Vec<bool> = run(&mut Link::new(&a, 6), PERIOD_NS, 5000)
            .iter()
            .map(|o| o.congested)
            .collect();
        let cb: Vec<bool> = run(&mut Link::new(&b, 6), PERIOD_NS, 5000)
            .iter()
            .map(|o| o.congested)
            .collect();
        assert_eq!(ca, cb);
        assert!(ca.iter().any(|&c| c) && ca.iter().any(|&c| !c));
    }

    const SMALL_TRACE: &str = "t_s,delay_ms\n# three probes, 1 s apart\n1.0,10\n2.0,20\n3.0,30\n";

    fn trace_link(by: TraceIndex, repeat: bool) -> Link {
        let samples = parse_trace_csv(SMALL_TRACE).unwrap();
        Link::new(
            &with_model(DelayModelSpec::Trace {
                samples,
                by,
                repeat,
            }),
            0,
        )
    }

    fn delays_ms_at(link: &mut Link, times_s: &[f64]) -> Vec<f64> {
        times_s
            .iter()
            .map(|&t| link.raw_delay_ns(s_to_ns(t)) as f64 / 1e6)
            .collect()
    }

    #[test]
    fn trace_by_time_step_hold_from_csv() {
        let times = [
            0.0, 0.999, 1.0, 1.5, 2.0, 2.999, 3.0, 3.5, 4.0, 4.5, 5.5, 100.0,
        ];
        let hold = delays_ms_at(&mut trace_link(TraceIndex::Time, false), &times);
        assert_eq!(
            hold,
            [
                10.0, 10.0, 10.0, 10.0, 20.0, 20.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0
            ]
        );
        // Repeat: period = span 2 s + spacing 1 s = 3 s; t = 4.0 is t = 1.0 again.
        let rep = delays_ms_at(&mut trace_link(TraceIndex::Time, true), &times);
        assert_eq!(
            rep,
            [
                10.0, 10.0, 10.0, 10.0, 20.0, 20.0, 30.0, 30.0, 10.0, 10.0, 20.0, 10.0
            ]
        );
    }

    #[test]
    fn trace_by_index_from_csv() {
        let t = [0.0; 7];
        assert_eq!(
            delays_ms_at(&mut trace_link(TraceIndex::Index, false), &t),
            [10.0, 20.0, 30.0, 30.0, 30.0, 30.0, 30.0]
        );
        assert_eq!(
            delays_ms_at(&mut trace_link(TraceIndex::Index, true), &t),
            [10.0, 20.0, 30.0, 10.0, 20.0, 30.0, 10.0]
        );
    }

    #[test]
    fn trace_single_sample_is_constant() {
        let spec = with_model(DelayModelSpec::Trace {
            samples: vec![TraceSample {
                t_s: 5.0,
                delay_ms: 7.0,
            }],
            by: TraceIndex::Time,
            repeat: true,
        });
        let mut link = Link::new(&spec, 0);
        assert_eq!(delays_ms_at(&mut link, &[0.0, 5.0, 1e4]), [7.0, 7.0, 7.0]);
    }

    #[test]
    #[should_panic(expected = "send times must not decrease")]
    fn link_decreasing_send_time_panics() {
        let mut link = Link::new(&LinkSpec::ideal(), 0);
        link.send(10);
        link.send(9);
    }

    #[test]
    fn link_try_new_rejects_invalid_spec() {
        let bad = LinkSpec {
            loss: 2.0,
            ..LinkSpec::ideal()
        };
        let e = Link::try_new(&bad, 0).unwrap_err();
        assert_eq!(e.list[0].field, "loss");
    }

    fn arb_spec() -> impl Strategy<Value = LinkSpec> {
        let model = prop_oneof![
            Just(DelayModelSpec::None),
            (0.0f64..2000.0).prop_map(|delay_ms| DelayModelSpec::Constant { delay_ms }),
            (0usize..7, any::<bool>()).prop_map(|(i, clip_to_max)| DelayModelSpec::Profile {
                profile: Profile::ALL[i],
                clip_to_max
            }),
            Just(DelayModelSpec::two_state_default()),
            prop::collection::vec((0.01f64..2.0, 0.0f64..3000.0), 1..20).prop_map(|steps| {
                let mut t = 0.0;
                let samples = steps
                    .into_iter()
                    .map(|(dt, delay_ms)| {
                        t += dt;
                        TraceSample { t_s: t, delay_ms }
                    })
                    .collect();
                DelayModelSpec::Trace {
                    samples,
                    by: TraceIndex::Time,
                    repeat: true,
                }
            }),
        ];
        let burst = (
            0.0f64..30.0,
            0.1f64..20.0,
            0.0f64..3000.0,
            0usize..3,
            1u32..4,
        )
            .prop_map(|(start_s, len, peak_ms, shape, count)| BurstSpec {
                start_s,
                end_s: start_s + len,
                peak_ms,
                shape: [
                    BurstShape::Triangle,
                    BurstShape::RaisedCosine,
                    BurstShape::Sawtooth,
                ][shape],
                count,
            });
        (
            model,
            prop::collection::vec(burst, 0..3),
            0.0f64..=1.0,
            any::<bool>(),
        )
            .prop_map(|(model, bursts, loss, reorder)| LinkSpec {
                model,
                bursts,
                loss,
                delivery: if reorder {
                    Delivery::Reorder
                } else {
                    Delivery::InOrder
                },
                outages: Vec::new(),
            })
    }

    proptest! {
        /// For any valid spec and non-decreasing send times: delays lie in [0, MAX_DELAY_MS];
        /// in order, arrivals are non-decreasing and never before send + delay; reorder,
        /// arrival = send + delay exactly; counters agree with the outcomes; same seed, same run.
        #[test]
        fn link_outcomes_obey_delivery_rules(
            spec in arb_spec(),
            seed in any::<u64>(),
            gaps in prop::collection::vec(0i64..2_000_000_000, 1..200),
        ) {
            let mut link = Link::new(&spec, seed);
            let mut twin = Link::new(&spec, seed);
            let mut t = 0i64;
            let mut prev_arrival = i64::MIN;
            let mut lost = 0;
            for g in gaps {
                t += g;
                let o = link.send_detailed(t);
                prop_assert_eq!(o, twin.send_detailed(t));
                prop_assert!(o.delay_ns >= 0 && o.delay_ns <= (MAX_DELAY_MS * 1e6) as i64);
                match (o.arrival_ns, spec.delivery) {
                    (None, _) => lost += 1,
                    (Some(a), Delivery::InOrder) => {
                        prop_assert!(a >= prev_arrival);
                        prop_assert!(a >= t + o.delay_ns);
                        prev_arrival = a;
                    }
                    (Some(a), Delivery::Reorder) => prop_assert_eq!(a, t + o.delay_ns),
                }
            }
            prop_assert_eq!(link.stats().lost, lost);
        }
    }
}
