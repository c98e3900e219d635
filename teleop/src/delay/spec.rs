//! The description of one direction of the internet link (a TOML table in scenario files), the
//! measured statistics of Tables 4.2/4.3 (spec §3.2) and their shifted log-normal fits (§3.3),
//! and range validation that names every offending field.
//!
//! Everything here is data and closed-form arithmetic; the runtime is [`super::link::Link`].

use super::trace::TraceSample;
use crate::stats::{DelayStats, normal_cdf};
use crate::validate::{Violations, join};
use serde::{Deserialize, Serialize};

/// Largest delay any model may produce, and the upper end of every delay range (ms): 10 min.
/// Every draw is capped here so that nanosecond arithmetic can never overflow.
pub const MAX_DELAY_MS: f64 = 600_000.0;

/// Largest time a burst window or trace sample may name (s): about 3 years, far below the
/// ≈ 292 years an `i64` of nanoseconds holds.
pub const MAX_TIME_S: f64 = 1.0e8;

/// Description of one direction of the link.
///
/// The per-packet delay is d(k) = base(k) + Σ bursts(t_send), capped at [`MAX_DELAY_MS`]; this
/// is d_N + d_L(k) of eq. (4.6) with d_N the minimum of the base model [A-2].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct LinkSpec {
    /// Base per-packet delay.
    pub model: DelayModelSpec,
    /// Deterministic delay shapes added on top of the base (Fig. 4.31) [A-2].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bursts: Vec<BurstSpec>,
    /// Bernoulli loss probability per packet, 0..=1 [A-3]. TCP-like transport has no loss; this
    /// models UDP. A lost packet holds nothing back in in-order delivery.
    #[serde(default)]
    pub loss: f64,
    /// How arrivals are ordered.
    #[serde(default)]
    pub delivery: Delivery,
    /// Link cuts of this direction, from the scenario's `[link] outages`
    /// ([`crate::scenario::LinkSection::direction`] fills them in).
    #[serde(skip)]
    pub outages: Vec<OutageSpec>,
}

/// Which way a link cut acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutageDirection {
    Both,
    LocalToRemote,
    RemoteToLocal,
}

/// What a link cut does to the packets sent during it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutageMode {
    /// They are lost.
    #[default]
    Drop,
    /// They are held and delivered when the cut ends (a TCP-like or buffering link), in order.
    HoldAndDeliver,
}

/// One link cut: `[link] outages = [{ start-s = 20, duration-s = 30, direction = "both",
/// mode = "drop" }]`. Times are model time, from the link's start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OutageSpec {
    pub start_s: f64,
    pub duration_s: f64,
    #[serde(default = "OutageSpec::both")]
    pub direction: OutageDirection,
    #[serde(default)]
    pub mode: OutageMode,
}

impl OutageSpec {
    fn both() -> OutageDirection {
        OutageDirection::Both
    }

    /// Range-checks the cut; `prefix` names it, e.g. `link.outages[0]`.
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "start-s", self.start_s, 0.0, MAX_TIME_S);
        v.range_open_low(prefix, "duration-s", self.duration_s, 0.0, MAX_TIME_S);
    }

    /// Whether the cut acts on `direction` (one of the two directed values).
    pub fn cuts(&self, direction: OutageDirection) -> bool {
        self.direction == OutageDirection::Both || self.direction == direction
    }

    /// Model-time window [start, end) (ns).
    pub fn window_ns(&self) -> (i64, i64) {
        let start = (self.start_s * 1e9).round() as i64;
        (start, start + (self.duration_s * 1e9).round() as i64)
    }
}

impl Default for LinkSpec {
    /// The thesis-simulation default: [`LinkSpec::same_domain_with_thesis_burst`].
    fn default() -> Self {
        Self::same_domain_with_thesis_burst()
    }
}

impl LinkSpec {
    /// The delay of the thesis's Chapter 4 runs (spec §3.3, Fig. 4.31) [A-2]: the same-domain
    /// profile (clipped at its 0.89 s maximum), plus two sawtooth peaks of 1.4 s that split
    /// t = 10…20 s, delivered in order, no loss.
    ///
    /// Why a sawtooth: the delay rises linearly (a queue building up, 0.28 s per s, slower than
    /// real time, so packets keep their spacing) and drops at once (the queue flushing). The
    /// packets sent in the ≈ 1.4 s after each drop would overtake the peak packet, so in-order
    /// delivery holds them and they arrive together with it: the bunching of §3.1 and §4. A
    /// triangle or raised cosine of the same peak falls at ≤ 0.56 s per s and bunches nothing.
    /// Two peaks give two bunching events in the window; the largest delay stays ≈ 1.4 s
    /// (peak + the same-domain base, median 10 ms).
    pub fn same_domain_with_thesis_burst() -> Self {
        Self {
            model: DelayModelSpec::Profile {
                profile: Profile::SameDomain,
                clip_to_max: true,
            },
            bursts: vec![BurstSpec {
                start_s: 10.0,
                end_s: 20.0,
                peak_ms: 1400.0,
                shape: BurstShape::Sawtooth,
                count: 2,
            }],
            loss: 0.0,
            delivery: Delivery::InOrder,
            outages: Vec::new(),
        }
    }

    /// One measured row as i.i.d. draws (clipped to the row's max), in order, no loss, no
    /// bursts: the literal statistic of §3.2, for delay tables and stress tests.
    pub fn profile(profile: Profile) -> Self {
        Self {
            model: DelayModelSpec::Profile {
                profile,
                clip_to_max: true,
            },
            bursts: Vec::new(),
            loss: 0.0,
            delivery: Delivery::InOrder,
            outages: Vec::new(),
        }
    }

    /// A link without delay or loss.
    pub fn ideal() -> Self {
        Self {
            model: DelayModelSpec::None,
            bursts: Vec::new(),
            loss: 0.0,
            delivery: Delivery::InOrder,
            outages: Vec::new(),
        }
    }

    /// Range-checks every field; `prefix` is the table's path, e.g. `link.local-to-remote`.
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        self.model.validate(&join(prefix, "model"), v);
        for (i, b) in self.bursts.iter().enumerate() {
            b.validate(&join(prefix, &format!("bursts[{i}]")), v);
        }
        v.range(prefix, "loss", self.loss, 0.0, 1.0);
    }
}

/// Base per-packet delay model, selected by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(
    tag = "kind",
    rename_all = "kebab-case",
    rename_all_fields = "kebab-case",
    deny_unknown_fields
)]
pub enum DelayModelSpec {
    /// Zero delay.
    None,
    /// The same delay for every packet.
    Constant { delay_ms: f64 },
    /// i.i.d. draws from the shifted log-normal fit of a measured row (§3.3).
    Profile {
        profile: Profile,
        /// [A-2] Clip each draw to the row's measured max (default true). The unclipped fit
        /// is the literal statistic (its mean and std equal the table); clipping keeps draws
        /// within what was measured and changes the mean by well under 1 %.
        #[serde(default = "default_true")]
        clip_to_max: bool,
    },
    /// i.i.d. shifted log-normal: d = min + exp(N(μ, σ²)), optionally clipped at `max-ms`.
    LogNormal {
        min_ms: f64,
        /// Mean of ln(d − min), d in ms.
        mu: f64,
        /// Standard deviation of ln(d − min).
        sigma: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        max_ms: Option<f64>,
    },
    /// Correlated two-state (normal / congested) continuous-time Markov chain, a shifted
    /// log-normal in each state (§3.3) [A-2]. Sojourn times are exponential with the given
    /// means, in send time. The chain starts in the normal state at t = 0. Every field has
    /// a default (see [`DelayModelSpec::two_state_default`]), so `{ kind = "two-state" }` works.
    TwoState {
        #[serde(default = "LogNormalSpec::normal_default")]
        normal: LogNormalSpec,
        #[serde(default = "LogNormalSpec::congested_default")]
        congested: LogNormalSpec,
        #[serde(default = "default_mean_normal_s")]
        mean_normal_s: f64,
        #[serde(default = "default_mean_congested_s")]
        mean_congested_s: f64,
    },
    /// Replay of a measured delay trace.
    Trace {
        samples: Vec<TraceSample>,
        #[serde(default)]
        by: TraceIndex,
        /// After the last sample, start again from the first (default: hold the last).
        #[serde(default)]
        repeat: bool,
    },
}

fn default_true() -> bool {
    true
}
fn default_mean_normal_s() -> f64 {
    20.0
}
fn default_mean_congested_s() -> f64 {
    3.0
}

impl DelayModelSpec {
    /// The default two-state model [A-2]: normal = the same-domain fit (clipped at 0.89 s),
    /// congested = [`LogNormalSpec::congested_default`], mean sojourns 20 s normal and 3 s
    /// congested, so the link is congested 3/23 ≈ 13 % of the time.
    pub fn two_state_default() -> Self {
        Self::TwoState {
            normal: LogNormalSpec::normal_default(),
            congested: LogNormalSpec::congested_default(),
            mean_normal_s: default_mean_normal_s(),
            mean_congested_s: default_mean_congested_s(),
        }
    }

    /// Range-checks the model; `prefix` is the model's own path (`….model`).
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        match self {
            Self::None | Self::Profile { .. } => {}
            Self::Constant { delay_ms } => {
                v.range(prefix, "delay-ms", *delay_ms, 0.0, MAX_DELAY_MS)
            }
            Self::LogNormal {
                min_ms,
                mu,
                sigma,
                max_ms,
            } => LogNormalSpec {
                min_ms: *min_ms,
                mu: *mu,
                sigma: *sigma,
                max_ms: *max_ms,
            }
            .validate(prefix, v),
            Self::TwoState {
                normal,
                congested,
                mean_normal_s,
                mean_congested_s,
            } => {
                normal.validate(&join(prefix, "normal"), v);
                congested.validate(&join(prefix, "congested"), v);
                v.range_open_low(prefix, "mean-normal-s", *mean_normal_s, 0.0, MAX_TIME_S);
                v.range_open_low(
                    prefix,
                    "mean-congested-s",
                    *mean_congested_s,
                    0.0,
                    MAX_TIME_S,
                );
            }
            Self::Trace { samples, .. } => {
                if samples.is_empty() {
                    v.push(
                        join(prefix, "samples"),
                        "[]",
                        "must hold at least one sample",
                    );
                }
                let mut previous = f64::NEG_INFINITY;
                for (i, s) in samples.iter().enumerate() {
                    let p = join(prefix, &format!("samples[{i}]"));
                    v.range(&p, "t-s", s.t_s, 0.0, MAX_TIME_S);
                    if s.t_s.is_finite() && s.t_s <= previous {
                        v.push(
                            join(&p, "t-s"),
                            s.t_s,
                            format!("must be greater than the previous sample's t-s ({previous})"),
                        );
                    }
                    if s.t_s.is_finite() {
                        previous = s.t_s;
                    }
                    v.range(&p, "delay-ms", s.delay_ms, 0.0, MAX_DELAY_MS);
                }
            }
        }
    }
}

/// Shifted log-normal delay: d = min + exp(μ + σ·Z), Z ~ N(0, 1), d in ms, optionally clipped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct LogNormalSpec {
    /// The shift, d_N of eq. (4.6): no draw is below it (ms).
    pub min_ms: f64,
    /// Mean of ln(d − min).
    pub mu: f64,
    /// Standard deviation of ln(d − min).
    pub sigma: f64,
    /// Draws above this are clipped to it (ms); `None` = unclipped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_ms: Option<f64>,
}

impl LogNormalSpec {
    /// The shifted log-normal with the given mean and std and the given shift (§3.3).
    pub fn fit(mean_ms: f64, std_ms: f64, min_ms: f64, max_ms: Option<f64>) -> Self {
        let (mu, sigma) = fit_shifted_lognormal(mean_ms, std_ms, min_ms);
        Self {
            min_ms,
            mu,
            sigma,
            max_ms,
        }
    }

    /// The normal state of the default two-state model: the same-domain fit, clipped at 0.89 s.
    pub fn normal_default() -> Self {
        Profile::SameDomain.lognormal(true)
    }

    /// The congested state of the default two-state model [A-2]: min 6 ms (the same-domain
    /// route's d_N), median 6 + e^5.7 ≈ 305 ms, σ = 0.8 (mean ≈ 0.42 s, std ≈ 0.39 s, 99.9 %
    /// below 3.6 s), unclipped. Chosen so that congestion stays within the ~1.4 s the
    /// thesis's runs show most of the time, yet is an order of magnitude above normal.
    pub fn congested_default() -> Self {
        Self {
            min_ms: 6.0,
            mu: 5.7,
            sigma: 0.8,
            max_ms: None,
        }
    }

    /// Median of the unclipped distribution (ms).
    pub fn median_ms(&self) -> f64 {
        self.min_ms + self.mu.exp()
    }

    /// Mean of the unclipped distribution: min + exp(μ + σ²/2) (ms).
    pub fn mean_ms(&self) -> f64 {
        self.min_ms + (self.mu + 0.5 * self.sigma * self.sigma).exp()
    }

    /// Standard deviation of the unclipped distribution: √((e^{σ²} − 1)·e^{2μ+σ²}) (ms).
    pub fn std_ms(&self) -> f64 {
        let s2 = self.sigma * self.sigma;
        (s2.exp_m1() * (2.0 * self.mu + s2).exp()).sqrt()
    }

    /// CDF P(d ≤ x_ms), including the point mass at `max-ms` when clipped.
    pub fn cdf_ms(&self, x_ms: f64) -> f64 {
        if let Some(max) = self.max_ms
            && x_ms >= max
        {
            return 1.0;
        }
        if x_ms <= self.min_ms {
            return 0.0;
        }
        normal_cdf(((x_ms - self.min_ms).ln() - self.mu) / self.sigma)
    }

    /// The draw for a standard normal variate `z` (ms).
    pub fn draw_ms(&self, z: f64) -> f64 {
        let d = self.min_ms + (self.mu + self.sigma * z).exp();
        match self.max_ms {
            Some(max) => d.min(max),
            None => d,
        }
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "min-ms", self.min_ms, 0.0, MAX_DELAY_MS);
        // μ is a log of ms: keep the median of (d − min) inside the delay range.
        v.range(prefix, "mu", self.mu, -20.0, MAX_DELAY_MS.ln());
        v.range_open_low(prefix, "sigma", self.sigma, 0.0, 10.0);
        if let Some(max) = self.max_ms {
            let lo = if self.min_ms.is_finite() {
                self.min_ms.max(0.0)
            } else {
                0.0
            };
            v.range(prefix, "max-ms", max, lo, MAX_DELAY_MS);
        }
    }
}

/// (μ, σ) of ln(d − min) for a shifted log-normal with the given mean, std and shift (§3.3):
/// σ² = ln(1 + s²/m²), μ = ln m − σ²/2 with m = mean − min, s = std.
///
/// Panics unless mean > min and std > 0 (a fit of an impossible row is a bug).
pub fn fit_shifted_lognormal(mean_ms: f64, std_ms: f64, min_ms: f64) -> (f64, f64) {
    let m = mean_ms - min_ms;
    assert!(
        m > 0.0 && std_ms > 0.0 && m.is_finite() && std_ms.is_finite(),
        "fit_shifted_lognormal: need mean > min and std > 0 (mean {mean_ms}, std {std_ms}, min {min_ms})"
    );
    let s2 = (std_ms / m).powi(2).ln_1p();
    (m.ln() - 0.5 * s2, s2.sqrt())
}

/// A measured row of Tables 4.2/4.3 (spec §3.2, [R-3], [R-4]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// Table 4.2, same domain.
    SameDomain,
    /// Table 4.2, same country.
    SameCountry,
    /// Table 4.3, by weekday (setting not legible; probably same country [R-3]).
    Mon,
    Tue,
    Wed,
    Thu,
    Fri,
}

impl Profile {
    /// Every row, in table order.
    pub const ALL: [Profile; 7] = [
        Profile::SameDomain,
        Profile::SameCountry,
        Profile::Mon,
        Profile::Tue,
        Profile::Wed,
        Profile::Thu,
        Profile::Fri,
    ];

    /// The row as printed (mean, std, min, max in ms; std exponents per [R-4]). `count` is 0:
    /// the thesis gives no sample counts (§3.2 implies roughly ≥ 100–400 per row).
    pub fn stats(self) -> DelayStats {
        let (mean_ms, std_ms, min_ms, max_ms) = match self {
            Profile::SameDomain => (20.0, 51.7, 6.0, 890.0),
            Profile::SameCountry => (4194.0, 2.95e4, 39.0, 343_000.0),
            Profile::Mon => (531.0, 1.42e3, 48.0, 15_000.0),
            Profile::Tue => (6880.0, 2.89e4, 45.0, 343_000.0),
            Profile::Wed => (1480.0, 7.77e3, 44.0, 154_000.0),
            Profile::Thu => (1030.0, 4.16e3, 45.0, 68_000.0),
            Profile::Fri => (779.0, 2.59e3, 49.0, 35_000.0),
        };
        DelayStats {
            count: 0,
            mean_ms,
            std_ms,
            min_ms,
            max_ms,
        }
    }

    /// (μ, σ) of the shifted log-normal that matches the row's mean and std with shift = min
    /// (§3.3), computed by [`fit_shifted_lognormal`].
    pub fn lognormal_fit(self) -> (f64, f64) {
        let s = self.stats();
        fit_shifted_lognormal(s.mean_ms, s.std_ms, s.min_ms)
    }

    /// The fitted distribution; clipped at the row's max when `clip_to_max` [A-2].
    pub fn lognormal(self, clip_to_max: bool) -> LogNormalSpec {
        let s = self.stats();
        let (mu, sigma) = self.lognormal_fit();
        LogNormalSpec {
            min_ms: s.min_ms,
            mu,
            sigma,
            max_ms: clip_to_max.then_some(s.max_ms),
        }
    }
}

/// How arrivals are ordered.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Delivery {
    /// TCP-like (§3.3): arrival(k) = max(arrival(k−1), send(k) + d(k)). A late packet holds
    /// back every later one, which makes packets arrive in bunches.
    #[default]
    InOrder,
    /// arrival(k) = send(k) + d(k): a later packet may overtake an earlier one (UDP).
    Reorder,
}

/// How a trace is indexed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TraceIndex {
    /// The delay of the last sample with t ≤ the send time (step-hold); before the first
    /// sample, the first sample's delay.
    #[default]
    Time,
    /// The k-th packet sent (counting lost ones) gets the k-th sample.
    Index,
}

/// A deterministic delay shape over a time window, added to the base delay (Fig. 4.31) [A-2].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct BurstSpec {
    /// Start of the window (s since the start of the run), inclusive.
    pub start_s: f64,
    /// End of the window (s), exclusive.
    pub end_s: f64,
    /// Height of each peak (ms).
    pub peak_ms: f64,
    pub shape: BurstShape,
    /// Number of equal peaks that split the window evenly (default 1).
    #[serde(default = "default_count")]
    pub count: u32,
}

fn default_count() -> u32 {
    1
}

/// The shape of each peak of a burst; x ∈ [0, 1) is the phase within one peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BurstShape {
    /// peak·(1 − |2x − 1|): linear rise and fall.
    Triangle,
    /// peak·(1 − cos 2πx)/2: smooth rise and fall.
    RaisedCosine,
    /// peak·x: linear rise to the peak, then an instant drop (queue build-up, then flush).
    /// Packets sent just after the drop would overtake the peak packet, so in-order delivery
    /// bunches them.
    Sawtooth,
}

impl BurstSpec {
    /// The burst's added delay at `t_s` (ms); 0 outside [start, end).
    pub fn value_ms(&self, t_s: f64) -> f64 {
        if !(t_s >= self.start_s && t_s < self.end_s) {
            return 0.0;
        }
        let width = (self.end_s - self.start_s) / f64::from(self.count.max(1));
        let x = ((t_s - self.start_s) / width).fract();
        let shape = match self.shape {
            BurstShape::Triangle => 1.0 - (2.0 * x - 1.0).abs(),
            BurstShape::RaisedCosine => 0.5 * (1.0 - (std::f64::consts::TAU * x).cos()),
            BurstShape::Sawtooth => x,
        };
        self.peak_ms * shape
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "start-s", self.start_s, 0.0, MAX_TIME_S);
        v.range(prefix, "end-s", self.end_s, 0.0, MAX_TIME_S);
        if self.start_s.is_finite() && self.end_s.is_finite() && self.end_s <= self.start_s {
            v.push(
                join(prefix, "end-s"),
                self.end_s,
                format!("must be greater than start-s ({})", self.start_s),
            );
        }
        v.range(prefix, "peak-ms", self.peak_ms, 0.0, MAX_DELAY_MS);
        v.range_int(prefix, "count", i64::from(self.count), 1, 10_000);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::{ks_critical_value_one_sample, ks_one_sample};
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;
    use rand_pcg::Pcg64Mcg;

    /// §3.3: the (μ, σ) printed in the spec, to ±0.01.
    #[test]
    fn profile_lognormal_fit_matches_spec_values() {
        let expected = [
            (Profile::SameDomain, 1.30, 1.64),
            (Profile::SameCountry, 6.36, 1.99),
            (Profile::Mon, 5.05, 1.51),
            (Profile::Tue, 7.36, 1.71),
            (Profile::Wed, 5.56, 1.85),
            (Profile::Thu, 5.43, 1.71),
            (Profile::Fri, 5.29, 1.62),
        ];
        for (p, mu, sigma) in expected {
            let (m, s) = p.lognormal_fit();
            assert!((m - mu).abs() <= 0.01, "{p:?}: mu {m} vs {mu}");
            assert!((s - sigma).abs() <= 0.01, "{p:?}: sigma {s} vs {sigma}");
        }
    }

    /// §3.2: the analytic mean and std of every fitted (unclipped) distribution equal the row.
    #[test]
    fn profile_fit_analytic_moments_equal_table() {
        for p in Profile::ALL {
            let row = p.stats();
            let f = p.lognormal(false);
            assert!(
                (f.mean_ms() / row.mean_ms - 1.0).abs() < 1e-12,
                "{p:?} mean"
            );
            assert!((f.std_ms() / row.std_ms - 1.0).abs() < 1e-12, "{p:?} std");
            assert_eq!(f.min_ms, row.min_ms);
            assert_eq!(p.lognormal(true).max_ms, Some(row.max_ms));
        }
    }

    #[test]
    fn profile_stats_are_the_printed_rows() {
        let sd = Profile::SameDomain.stats();
        assert_eq!(
            (sd.mean_ms, sd.std_ms, sd.min_ms, sd.max_ms),
            (20.0, 51.7, 6.0, 890.0)
        );
        let tue = Profile::Tue.stats();
        assert_eq!(
            (tue.mean_ms, tue.std_ms, tue.min_ms, tue.max_ms),
            (6880.0, 28_900.0, 45.0, 343_000.0)
        );
        let sc = Profile::SameCountry.stats();
        assert_eq!((sc.mean_ms, sc.std_ms, sc.min_ms), (4194.0, 29_500.0, 39.0));
    }

    /// [R-4]: every row passes the consistency bound the exponents were chosen by,
    /// mean ≥ max·σ²/(max − mean)².
    #[test]
    fn profile_rows_pass_r4_consistency_bound() {
        for p in Profile::ALL {
            let s = p.stats();
            let bound = s.max_ms * s.std_ms.powi(2) / (s.max_ms - s.mean_ms).powi(2);
            assert!(
                s.mean_ms >= bound,
                "{p:?}: mean {} < bound {bound}",
                s.mean_ms
            );
        }
    }

    proptest::proptest! {
        /// The fit inverts the moment formulas for any admissible (mean, std, min).
        #[test]
        fn fit_shifted_lognormal_reproduces_moments(
            min in 0.0f64..1000.0, excess in 0.01f64..1e5, std in 0.01f64..1e5,
        ) {
            let f = LogNormalSpec::fit(min + excess, std, min, None);
            proptest::prop_assert!((f.mean_ms() - (min + excess)).abs() <= 1e-9 * (min + excess));
            proptest::prop_assert!((f.std_ms() / std - 1.0).abs() <= 1e-9);
        }
    }

    #[test]
    fn lognormal_draws_follow_cdf_ks_one_sample() {
        let f = Profile::Wed.lognormal(false);
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        let mut x: Vec<f64> = (0..20_000)
            .map(|_| f.draw_ms(rng.sample(StandardNormal)))
            .collect();
        let crit = ks_critical_value_one_sample(x.len(), 0.001);
        let d = ks_one_sample(&mut x, |v| f.cdf_ms(v));
        assert!(d < crit, "D = {d}");
        // The neighbouring row (median 272 ms instead of 305 ms) is rejected.
        let thu = Profile::Thu.lognormal(false);
        let d_thu = ks_one_sample(&mut x, |v| thu.cdf_ms(v));
        assert!(d_thu > crit, "D = {d_thu}, crit = {crit}");
    }

    #[test]
    fn lognormal_cdf_has_point_mass_at_clip() {
        let f = Profile::SameCountry.lognormal(true);
        assert_eq!(f.cdf_ms(343_000.0), 1.0);
        assert!(f.cdf_ms(342_999.0) < 1.0);
        assert_eq!(f.cdf_ms(39.0), 0.0);
        assert!((f.cdf_ms(f.median_ms()) - 0.5).abs() < 1e-7);
    }

    #[test]
    fn burst_shapes_values_at_known_phases() {
        let b = |shape, count| BurstSpec {
            start_s: 10.0,
            end_s: 20.0,
            peak_ms: 1400.0,
            shape,
            count,
        };
        let saw = b(BurstShape::Sawtooth, 2);
        assert_eq!(saw.value_ms(9.999), 0.0);
        assert_eq!(saw.value_ms(10.0), 0.0);
        assert!((saw.value_ms(12.5) - 700.0).abs() < 1e-9);
        assert!((saw.value_ms(14.99) - 1400.0 * 0.998).abs() < 1e-6);
        assert!(
            saw.value_ms(15.0).abs() < 1e-9,
            "instant drop at the sub-window edge"
        );
        assert!((saw.value_ms(19.9) - 1400.0 * 0.98).abs() < 1e-6);
        assert_eq!(saw.value_ms(20.0), 0.0);
        let tri = b(BurstShape::Triangle, 1);
        assert!((tri.value_ms(15.0) - 1400.0).abs() < 1e-9);
        assert!((tri.value_ms(12.5) - 700.0).abs() < 1e-9);
        let rc = b(BurstShape::RaisedCosine, 1);
        assert!((rc.value_ms(15.0) - 1400.0).abs() < 1e-9);
        assert!((rc.value_ms(12.5) - 700.0).abs() < 1e-9);
        assert!((b(BurstShape::Triangle, 2).value_ms(17.5) - 1400.0).abs() < 1e-9);
    }

    #[test]
    fn default_specs_validate_clean() {
        let mut v = Violations::new();
        LinkSpec::default().validate("link", &mut v);
        LinkSpec::ideal().validate("link", &mut v);
        for p in Profile::ALL {
            LinkSpec::profile(p).validate("link", &mut v);
        }
        let mut two = LinkSpec::ideal();
        two.model = DelayModelSpec::two_state_default();
        two.validate("link", &mut v);
        assert!(v.is_empty(), "{v}");
    }

    #[test]
    fn link_spec_validate_names_every_bad_field() {
        let p = "link.local-to-remote";
        let mut v = Violations::new();
        let mut spec = LinkSpec {
            model: DelayModelSpec::Constant { delay_ms: -1.0 },
            bursts: vec![BurstSpec {
                start_s: 20.0,
                end_s: 10.0,
                peak_ms: 700_000.0,
                shape: BurstShape::Triangle,
                count: 0,
            }],
            loss: 1.5,
            delivery: Delivery::InOrder,
            outages: Vec::new(),
        };
        spec.validate(p, &mut v);
        let fields: Vec<&str> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "link.local-to-remote.model.delay-ms",
                "link.local-to-remote.bursts[0].end-s",
                "link.local-to-remote.bursts[0].peak-ms",
                "link.local-to-remote.bursts[0].count",
                "link.local-to-remote.loss",
            ]
        );
        assert_eq!(
            v.list[0].to_string(),
            "link.local-to-remote.model.delay-ms = -1: must be between 0 and 600000"
        );
        assert_eq!(v.list[1].rule, "must be greater than start-s (20)");

        spec.bursts.clear();
        spec.loss = 0.0;
        spec.model = DelayModelSpec::TwoState {
            normal: LogNormalSpec {
                min_ms: 6.0,
                mu: 1.3,
                sigma: 0.0,
                max_ms: Some(1.0),
            },
            congested: LogNormalSpec::congested_default(),
            mean_normal_s: 0.0,
            mean_congested_s: f64::NAN,
        };
        let mut v = Violations::new();
        spec.validate("l", &mut v);
        let fields: Vec<&str> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            [
                "l.model.normal.sigma",
                "l.model.normal.max-ms",
                "l.model.mean-normal-s",
                "l.model.mean-congested-s"
            ]
        );

        spec.model = DelayModelSpec::Trace {
            samples: vec![
                TraceSample {
                    t_s: 1.0,
                    delay_ms: 5.0,
                },
                TraceSample {
                    t_s: 1.0,
                    delay_ms: -5.0,
                },
            ],
            by: TraceIndex::Time,
            repeat: false,
        };
        let mut v = Violations::new();
        spec.validate("l", &mut v);
        let fields: Vec<&str> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(
            fields,
            ["l.model.samples[1].t-s", "l.model.samples[1].delay-ms"]
        );

        spec.model = DelayModelSpec::Trace {
            samples: vec![],
            by: TraceIndex::Index,
            repeat: true,
        };
        let mut v = Violations::new();
        spec.validate("l", &mut v);
        assert_eq!(v.list.len(), 1);
        assert_eq!(v.list[0].field, "l.model.samples");

        spec.model = DelayModelSpec::LogNormal {
            min_ms: 6.0,
            mu: 40.0,
            sigma: -1.0,
            max_ms: None,
        };
        let mut v = Violations::new();
        spec.validate("l", &mut v);
        let fields: Vec<&str> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert_eq!(fields, ["l.model.mu", "l.model.sigma"]);
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case", deny_unknown_fields)]
    struct Links {
        local_to_remote: LinkSpec,
        #[serde(default = "LinkSpec::ideal")]
        remote_to_local: LinkSpec,
    }
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Scenario {
        link: Links,
    }

    /// How a scenario writes a link: the example of the task, parsed into the thesis default.
    #[test]
    fn link_spec_toml_scenario_example_parses() {
        let text = r#"
            [link.local-to-remote]
            model = { kind = "profile", profile = "same-domain" }
            bursts = [{ start-s = 10.0, end-s = 20.0, peak-ms = 1400.0, shape = "sawtooth", count = 2 }]
            delivery = "in-order"

            [link.remote-to-local]
            model = { kind = "constant", delay-ms = 50 }
            loss = 0.01
            delivery = "reorder"
        "#;
        let s: Scenario = toml::from_str(text).unwrap();
        assert_eq!(
            s.link.local_to_remote,
            LinkSpec::same_domain_with_thesis_burst()
        );
        assert_eq!(
            s.link.remote_to_local,
            LinkSpec {
                model: DelayModelSpec::Constant { delay_ms: 50.0 },
                bursts: vec![],
                loss: 0.01,
                delivery: Delivery::Reorder,
                outages: Vec::new(),
            }
        );
    }

    #[test]
    fn link_spec_toml_every_kind_round_trips() {
        let specs = [
            LinkSpec::ideal(),
            LinkSpec::default(),
            LinkSpec {
                model: DelayModelSpec::Constant { delay_ms: 12.5 },
                ..LinkSpec::ideal()
            },
            LinkSpec {
                model: DelayModelSpec::Profile {
                    profile: Profile::Thu,
                    clip_to_max: false,
                },
                ..LinkSpec::ideal()
            },
            LinkSpec {
                model: DelayModelSpec::LogNormal {
                    min_ms: 6.0,
                    mu: 1.3,
                    sigma: 1.64,
                    max_ms: Some(890.0),
                },
                loss: 0.25,
                delivery: Delivery::Reorder,
                ..LinkSpec::ideal()
            },
            LinkSpec {
                model: DelayModelSpec::LogNormal {
                    min_ms: 6.0,
                    mu: 1.3,
                    sigma: 1.64,
                    max_ms: None,
                },
                ..LinkSpec::ideal()
            },
            LinkSpec {
                model: DelayModelSpec::two_state_default(),
                ..LinkSpec::ideal()
            },
            LinkSpec {
                model: DelayModelSpec::Trace {
                    samples: vec![
                        TraceSample {
                            t_s: 0.0,
                            delay_ms: 10.0,
                        },
                        TraceSample {
                            t_s: 0.5,
                            delay_ms: 200.0,
                        },
                    ],
                    by: TraceIndex::Index,
                    repeat: true,
                },
                bursts: vec![
                    BurstSpec {
                        start_s: 1.0,
                        end_s: 2.0,
                        peak_ms: 100.0,
                        shape: BurstShape::RaisedCosine,
                        count: 1,
                    },
                    BurstSpec {
                        start_s: 3.0,
                        end_s: 5.0,
                        peak_ms: 300.0,
                        shape: BurstShape::Triangle,
                        count: 3,
                    },
                ],
                ..LinkSpec::ideal()
            },
        ];
        for spec in specs {
            let s = Scenario {
                link: Links {
                    local_to_remote: spec.clone(),
                    remote_to_local: spec.clone(),
                },
            };
            let text = toml::to_string(&s).unwrap();
            let back: Scenario = toml::from_str(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
            assert_eq!(back, s, "{text}");
        }
    }

    #[test]
    fn link_spec_toml_defaults_fill_in() {
        let s: LinkSpec =
            toml::from_str(r#"model = { kind = "two-state", mean-congested-s = 5 }"#).unwrap();
        assert_eq!(
            s.model,
            DelayModelSpec::TwoState {
                normal: LogNormalSpec::normal_default(),
                congested: LogNormalSpec::congested_default(),
                mean_normal_s: 20.0,
                mean_congested_s: 5.0,
            }
        );
        assert_eq!(
            (s.loss, s.delivery, s.bursts.len()),
            (0.0, Delivery::InOrder, 0)
        );
        let p: LinkSpec =
            toml::from_str(r#"model = { kind = "profile", profile = "fri" }"#).unwrap();
        assert_eq!(
            p.model,
            DelayModelSpec::Profile {
                profile: Profile::Fri,
                clip_to_max: true
            }
        );
        let t: LinkSpec =
            toml::from_str("model = { kind = \"trace\", samples = [{ t-s = 0, delay-ms = 3 }] }")
                .unwrap();
        assert_eq!(
            t.model,
            DelayModelSpec::Trace {
                samples: vec![TraceSample {
                    t_s: 0.0,
                    delay_ms: 3.0
                }],
                by: TraceIndex::Time,
                repeat: false
            }
        );
    }

    #[test]
    fn link_spec_toml_unknown_keys_rejected_naming_the_key() {
        let cases = [
            ("model = { kind = \"none\" }\nlossy = 0.1", "lossy"),
            (
                "model = { kind = \"constant\", delay-ms = 5, jitter-ms = 1 }",
                "jitter-ms",
            ),
            (
                "model = { kind = \"none\" }\nbursts = [{ start-s = 1, end-s = 2, peak-ms = 3, shape = \"triangle\", width = 1 }]",
                "width",
            ),
            (
                "model = { kind = \"two-state\", normal = { min-ms = 1, mu = 1, sigma = 1, median = 3 } }",
                "median",
            ),
            ("model = { kind = \"profile\", profile = \"sat\" }", "sat"),
            ("model = { kind = \"gamma\" }", "gamma"),
        ];
        for (text, key) in cases {
            let e = toml::from_str::<LinkSpec>(text).unwrap_err().to_string();
            assert!(
                e.contains(key),
                "error for `{text}` does not name `{key}`: {e}"
            );
        }
        let e = toml::from_str::<LinkSpec>("loss = 0.1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("model"), "{e}");
    }
}
