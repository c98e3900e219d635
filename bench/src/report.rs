//! One result line and its JSON form, shared by every benchmark.

use hdrhistogram::Histogram;
use serde::Serialize;

/// Percentiles of one benchmark case, in the unit the case names.
#[derive(Debug, Clone, Serialize)]
pub struct Case {
    pub name: String,
    pub unit: String,
    pub samples: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    /// The case this one is compared with, measured in the same run.
    pub baseline: Option<String>,
    /// p99 / baseline p99.
    pub ratio_p99: Option<f64>,
}

impl Case {
    /// Reads the percentiles of `h` (recorded in `scale` units per `unit`, e.g. ns per µs).
    pub fn from_histogram(name: &str, unit: &str, h: &Histogram<u64>, scale: f64) -> Self {
        let q = |p: f64| h.value_at_quantile(p) as f64 / scale;
        Self {
            name: name.to_string(),
            unit: unit.to_string(),
            samples: h.len(),
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p999: q(0.999),
            max: h.max() as f64 / scale,
            baseline: None,
            ratio_p99: None,
        }
    }

    pub fn line(&self) -> String {
        let ratio = match (&self.baseline, self.ratio_p99) {
            (Some(b), Some(r)) => format!("  p99 {r:.2}× {b}"),
            _ => String::new(),
        };
        format!(
            "{:<44} n={:<7} p50 {:>9.3} p90 {:>9.3} p99 {:>9.3} p99.9 {:>9.3} max {:>9.3} {}{}",
            self.name,
            self.samples,
            self.p50,
            self.p90,
            self.p99,
            self.p999,
            self.max,
            self.unit,
            ratio
        )
    }
}
