//! Small statistics helpers for delay measurements (spec §15 X1: mean, std, min, max, sample
//! count) and for checking that a link emulator reproduces the delay model: quantiles, sample
//! autocorrelation, one- and two-sample Kolmogorov–Smirnov statistics with their asymptotic
//! critical values, and the standard normal CDF.
//!
//! Pure arithmetic on slices. Nothing here allocates: the functions that need sorted data sort
//! the caller's slice in place. Samples must be finite (asserted): a NaN delay is a bug upstream.

/// Summary of a set of delays (one row of Tables 4.2/4.3), in ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayStats {
    /// Number of samples; 0 when unknown (the thesis's tables give no sample counts).
    pub count: usize,
    pub mean_ms: f64,
    /// Sample standard deviation (n − 1 denominator; 0 for a single sample).
    pub std_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
}

impl DelayStats {
    /// Summary of `samples_ms`. An empty slice gives `count = 0` and NaN for every statistic.
    ///
    /// Mean and variance use Welford's update, which stays accurate for heavy-tailed delays
    /// whose squares span many orders of magnitude.
    pub fn from_samples(samples_ms: &[f64]) -> Self {
        let mut mean = 0.0;
        let mut m2 = 0.0;
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        for (n, &x) in samples_ms.iter().enumerate() {
            assert!(x.is_finite(), "DelayStats: sample {n} is not finite ({x})");
            let delta = x - mean;
            mean += delta / (n + 1) as f64;
            m2 += delta * (x - mean);
            min = min.min(x);
            max = max.max(x);
        }
        let count = samples_ms.len();
        match count {
            0 => Self {
                count: 0,
                mean_ms: f64::NAN,
                std_ms: f64::NAN,
                min_ms: f64::NAN,
                max_ms: f64::NAN,
            },
            1 => Self {
                count,
                mean_ms: mean,
                std_ms: 0.0,
                min_ms: min,
                max_ms: max,
            },
            _ => Self {
                count,
                mean_ms: mean,
                std_ms: (m2 / (count - 1) as f64).sqrt(),
                min_ms: min,
                max_ms: max,
            },
        }
    }
}

/// Sorts ascending in place. Panics on NaN (samples must be finite).
pub fn sort_samples(samples: &mut [f64]) {
    assert!(
        samples.iter().all(|x| !x.is_nan()),
        "sort_samples: NaN in samples"
    );
    samples.sort_unstable_by(f64::total_cmp);
}

/// The q-quantile (0 ≤ q ≤ 1) of already sorted samples, interpolating linearly between order
/// statistics (Hyndman–Fan type 7, the default of R and NumPy). Panics on an empty slice.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    assert!(!sorted.is_empty(), "quantile of an empty sample");
    assert!((0.0..=1.0).contains(&q), "quantile q = {q} outside 0..=1");
    let h = q * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The q-quantile of `samples` (sorted in place first). See [`quantile_sorted`].
pub fn quantile(samples: &mut [f64], q: f64) -> f64 {
    sort_samples(samples);
    quantile_sorted(samples, q)
}

/// Sample autocorrelation at `lag`: Σ (x_i − x̄)(x_{i+lag} − x̄) / Σ (x_i − x̄)².
///
/// Near 0 for independent draws (standard error ≈ 1/√n), clearly positive for a delay process
/// that stays congested over several packets. Returns NaN when fewer than `lag + 2` samples or
/// when all samples are equal.
pub fn autocorrelation(samples: &[f64], lag: usize) -> f64 {
    let n = samples.len();
    if n < lag + 2 {
        return f64::NAN;
    }
    let mean = samples.iter().sum::<f64>() / n as f64;
    let den: f64 = samples.iter().map(|x| (x - mean) * (x - mean)).sum();
    if den == 0.0 {
        return f64::NAN;
    }
    let num: f64 = samples
        .iter()
        .zip(&samples[lag..])
        .map(|(a, b)| (a - mean) * (b - mean))
        .sum();
    num / den
}

/// Two-sample Kolmogorov–Smirnov statistic D = sup_x |F_a(x) − F_b(x)| of the empirical CDFs.
///
/// Sorts both slices in place. Ties (within and across the samples, common for constant or
/// trace-driven delays) are handled by stepping past every copy of a value in both samples
/// before comparing, so D of two identical samples is exactly 0. Panics on an empty slice.
pub fn ks_two_sample(a: &mut [f64], b: &mut [f64]) -> f64 {
    assert!(
        !a.is_empty() && !b.is_empty(),
        "ks_two_sample: empty sample"
    );
    sort_samples(a);
    sort_samples(b);
    let (n, m) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j) = (0, 0);
    let mut d: f64 = 0.0;
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / n - j as f64 / m).abs());
    }
    // Once one sample is exhausted its CDF is 1 and the other's only rises towards 1, so the
    // supremum has already been seen.
    d
}

/// The asymptotic coefficient c(α) = √(−ln(α/2) / 2) of the Kolmogorov distribution
/// (1.358 at α = 0.05, 1.949 at α = 0.001).
pub fn ks_coefficient(alpha: f64) -> f64 {
    assert!(
        alpha > 0.0 && alpha < 1.0,
        "KS significance alpha = {alpha} outside (0, 1)"
    );
    (-(alpha / 2.0).ln() / 2.0).sqrt()
}

/// Critical value of the two-sample KS test: reject "same distribution" at level α when
/// D > c(α)·√((n + m)/(n·m)). Asymptotic: meant for n, m ≳ 50.
pub fn ks_critical_value(n: usize, m: usize, alpha: f64) -> f64 {
    assert!(n > 0 && m > 0, "KS critical value of an empty sample");
    let (n, m) = (n as f64, m as f64);
    ks_coefficient(alpha) * ((n + m) / (n * m)).sqrt()
}

/// One-sample KS statistic D = sup_x |F_n(x) − F(x)| against a continuous CDF `cdf`.
/// Sorts `samples` in place. Panics on an empty slice.
pub fn ks_one_sample(samples: &mut [f64], cdf: impl Fn(f64) -> f64) -> f64 {
    assert!(!samples.is_empty(), "ks_one_sample: empty sample");
    sort_samples(samples);
    let n = samples.len() as f64;
    let mut d: f64 = 0.0;
    for (i, &x) in samples.iter().enumerate() {
        let f = cdf(x);
        d = d.max((i + 1) as f64 / n - f).max(f - i as f64 / n);
    }
    d
}

/// Critical value of the one-sample KS test: c(α)/√n (asymptotic).
pub fn ks_critical_value_one_sample(n: usize, alpha: f64) -> f64 {
    assert!(n > 0, "KS critical value of an empty sample");
    ks_coefficient(alpha) / (n as f64).sqrt()
}

/// Complementary error function, relative error below 1.2·10⁻⁷ everywhere (the Chebyshev fit
/// of Numerical Recipes, `erfcc`): ample for CDF comparisons and tail probabilities.
pub fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// Standard normal CDF Φ(z).
pub fn normal_cdf(z: f64) -> f64 {
    0.5 * erfc(-z / std::f64::consts::SQRT_2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    #[test]
    fn delay_stats_known_sample_exact_values() {
        let s = DelayStats::from_samples(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert_eq!(s.count, 8);
        assert_eq!(s.mean_ms, 5.0);
        // Population std is 2; the sample std is 2·√(8/7).
        assert!((s.std_ms - 2.0 * (8.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.min_ms, 2.0);
        assert_eq!(s.max_ms, 9.0);
    }

    #[test]
    fn delay_stats_empty_and_single_are_defined() {
        let e = DelayStats::from_samples(&[]);
        assert_eq!(e.count, 0);
        assert!(e.mean_ms.is_nan());
        let one = DelayStats::from_samples(&[3.5]);
        assert_eq!(
            (one.mean_ms, one.std_ms, one.min_ms, one.max_ms),
            (3.5, 0.0, 3.5, 3.5)
        );
    }

    #[test]
    fn quantile_interpolates_type_7() {
        let mut s = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(quantile(&mut s, 0.0), 1.0);
        assert_eq!(quantile_sorted(&s, 1.0), 4.0);
        assert_eq!(quantile_sorted(&s, 0.5), 2.5);
        assert!((quantile_sorted(&s, 0.9) - 3.7).abs() < 1e-12);
    }

    #[test]
    fn autocorrelation_alternating_series_is_minus_one_ish() {
        let s: Vec<f64> = (0..1000)
            .map(|i| if i % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        assert!((autocorrelation(&s, 1) + 1.0).abs() < 0.01);
        assert!((autocorrelation(&s, 2) - 1.0).abs() < 0.01);
        assert!(autocorrelation(&[1.0, 1.0, 1.0], 1).is_nan());
    }

    #[test]
    fn ks_two_sample_disjoint_samples_is_one() {
        assert_eq!(
            ks_two_sample(&mut [1.0, 2.0, 3.0], &mut [4.0, 5.0, 6.0]),
            1.0
        );
    }

    #[test]
    fn ks_two_sample_hand_example() {
        // F_a steps at 1,2,3,4; F_b at 3,4,5,6. At x = 2: 0.5 − 0 = 0.5 (the maximum).
        let d = ks_two_sample(&mut [4.0, 1.0, 3.0, 2.0], &mut [3.0, 6.0, 5.0, 4.0]);
        assert_eq!(d, 0.5);
    }

    #[test]
    fn ks_two_sample_ties_identical_samples_is_zero() {
        let mut a = [1.0, 1.0, 2.0, 2.0, 2.0];
        let mut b = [2.0, 1.0, 2.0, 1.0, 2.0];
        assert_eq!(ks_two_sample(&mut a, &mut b), 0.0);
        // All mass on one value in both: D = 0, not 1 (a naive merge would report 1).
        assert_eq!(ks_two_sample(&mut [5.0; 10], &mut [5.0; 3]), 0.0);
    }

    #[test]
    fn ks_critical_values_match_tables() {
        assert!((ks_coefficient(0.05) - 1.358).abs() < 1e-3);
        assert!((ks_coefficient(0.001) - 1.949).abs() < 1e-3);
        assert!((ks_critical_value(100, 100, 0.05) - 1.358 * 0.02f64.sqrt()).abs() < 1e-3);
        assert!((ks_critical_value_one_sample(400, 0.05) - 1.358 / 20.0).abs() < 1e-4);
    }

    #[test]
    fn ks_two_sample_same_distribution_accepts_shifted_rejects() {
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let mut a: Vec<f64> = (0..5000).map(|_| rng.random::<f64>()).collect();
        let mut b: Vec<f64> = (0..4000).map(|_| rng.random::<f64>()).collect();
        let mut c: Vec<f64> = (0..4000).map(|_| rng.random::<f64>() + 0.1).collect();
        let crit = ks_critical_value(5000, 4000, 0.001);
        assert!(ks_two_sample(&mut a, &mut b) < crit);
        let d = ks_two_sample(&mut a, &mut c);
        assert!(
            d > crit,
            "shift of 0.1 must be detected: D = {d}, crit = {crit}"
        );
        assert!((d - 0.1).abs() < 0.03);
    }

    #[test]
    fn ks_one_sample_uniform_accepts_and_rejects() {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut u: Vec<f64> = (0..5000).map(|_| rng.random::<f64>()).collect();
        let crit = ks_critical_value_one_sample(u.len(), 0.001);
        assert!(ks_one_sample(&mut u, |x| x.clamp(0.0, 1.0)) < crit);
        let d = ks_one_sample(&mut u, |x| (x * x).clamp(0.0, 1.0));
        assert!(d > crit && (d - 0.25).abs() < 0.03, "D = {d}");
    }

    #[test]
    fn normal_cdf_matches_known_values() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.0) - 0.841_344_746).abs() < 1e-7);
        assert!((normal_cdf(-1.959_963_985) - 0.025).abs() < 1e-7);
        assert!((normal_cdf(3.0) - 0.998_650_102).abs() < 1e-7);
        assert!(normal_cdf(-40.0) >= 0.0 && normal_cdf(40.0) <= 1.0);
    }

    proptest! {
        /// D is a distance between CDFs: in [0, 1], symmetric, 0 for a sample against itself.
        #[test]
        fn ks_two_sample_is_symmetric_bounded_and_zero_on_self(
            a in prop::collection::vec(-1e3f64..1e3, 1..60),
            b in prop::collection::vec(-1e3f64..1e3, 1..60),
        ) {
            let d_ab = ks_two_sample(&mut a.clone(), &mut b.clone());
            let d_ba = ks_two_sample(&mut b.clone(), &mut a.clone());
            prop_assert!((0.0..=1.0).contains(&d_ab));
            prop_assert_eq!(d_ab, d_ba);
            prop_assert_eq!(ks_two_sample(&mut a.clone(), &mut a.clone()), 0.0);
        }

        /// Quantiles are monotone in q and stay within [min, max].
        #[test]
        fn quantile_is_monotone_and_bounded(
            mut s in prop::collection::vec(-1e6f64..1e6, 1..80),
            q1 in 0.0f64..=1.0, q2 in 0.0f64..=1.0,
        ) {
            sort_samples(&mut s);
            let (lo, hi) = (q1.min(q2), q1.max(q2));
            let (a, b) = (quantile_sorted(&s, lo), quantile_sorted(&s, hi));
            prop_assert!(a <= b);
            prop_assert!(a >= s[0] && b <= s[s.len() - 1]);
        }
    }
}
