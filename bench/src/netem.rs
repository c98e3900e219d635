//! The link emulator's accuracy (`yonder netem`): over real loopback UDP, each datagram's
//! one-way delay minus its twin model's (a `Link` with the same spec and seed fed the same send
//! times), against the direct path measured in the same run (the same datagram sent straight
//! to the receiver right after it: loopback and scheduling, no emulator). Two cases, as the
//! emulator's tests: the same-domain profile reordering at 2000 datagrams/s, and its fit
//! clipped at 20 ms in order at 500/s. Goals: lateness p99 ≤ 2 ms, and the measured delays
//! distributed as the model's (two-sample Kolmogorov–Smirnov at α = 0.001, after removing the
//! median lateness; the in-order case has a point mass at its clip, which any offset turns into
//! a large D, so only the reordering case is judged).
//!
//! The emulator's tests assert behaviour only (never early, bounded by this run's own
//! lateness); the numbers are here.

use crate::report::{Case, Goal, Report};
use hdrhistogram::Histogram;
use services::netem::probe::{self, Rig};
use std::time::{Duration, Instant};
use teleop::delay::{DelayModelSpec, Delivery, LinkSpec, Profile};
use teleop::stats::{ks_critical_value, ks_two_sample, quantile};

#[derive(Debug, clap::Args)]
pub struct NetemArgs {
    /// Datagrams per case (default 5000, or 2000 with --quick).
    #[arg(long)]
    pub datagrams: Option<usize>,
    #[arg(long)]
    pub quick: bool,
    #[command(flatten)]
    pub out: crate::OutArgs,
}

/// Goal on the lateness p99 (ms).
const LATENESS_P99_GOAL_MS: f64 = 2.0;

fn histogram_ns(values_ms: &[f64]) -> anyhow::Result<Histogram<u64>> {
    let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    for v in values_ms {
        // A datagram may show a few µs "early" from clock reads; the histogram starts at 1 ns.
        h.saturating_record(((v * 1e6).max(0.0) as u64).max(1));
    }
    Ok(h)
}

pub fn run(args: &NetemArgs) -> anyhow::Result<Report> {
    let t_start = Instant::now();
    let n = args
        .datagrams
        .unwrap_or(if args.quick { 2000 } else { 5000 });
    let mut fit = Profile::SameDomain.lognormal(false);
    fit.max_ms = Some(20.0);
    let clipped = LinkSpec {
        model: DelayModelSpec::LogNormal {
            min_ms: fit.min_ms,
            mu: fit.mu,
            sigma: fit.sigma,
            max_ms: fit.max_ms,
        },
        ..LinkSpec::ideal()
    };
    let reorder = LinkSpec {
        delivery: Delivery::Reorder,
        ..LinkSpec::profile(Profile::SameDomain)
    };
    let cases = [
        (
            "same-domain, reorder, 2000/s",
            reorder,
            500_000i64,
            17u64,
            true,
        ),
        (
            "same-domain clipped at 20 ms, in order, 500/s",
            clipped,
            2_000_000,
            18,
            false,
        ),
    ];
    let mut report = Report::new(
        "netem",
        "Link emulator: measured − model delay per datagram over loopback UDP, vs the direct path",
    );
    report.setting("datagrams per case", n);
    for (name, spec, spacing_ns, seed, judge_shape) in cases {
        let rig = Rig::start(spec.clone(), LinkSpec::ideal(), seed, |_| {})?;
        let run = probe::run_probe(&rig, n, spacing_ns, Duration::from_millis(1500))?;
        let stats = rig.finish()?;
        if run.got.len() < n {
            report.notes.push(format!(
                "{name}: {} of {n} datagrams arrived ({stats})",
                run.got.len()
            ));
        }
        let a = probe::compare_with_twin(&spec, seed, &run.sends, &run.got)?;
        let lateness = format!("netem lateness, {name}");
        let direct = format!("loopback direct path, {name}");
        report.cases.push(
            Case::from_histogram(&lateness, "netem", "µs", &histogram_ns(&a.diff_ms)?, 1e3)
                .against(&direct),
        );
        report.cases.push(Case::from_histogram(
            &direct,
            "direct",
            "µs",
            &histogram_ns(&run.direct_ms)?,
            1e3,
        ));
        let p99 = quantile(&mut a.diff_ms.clone(), 0.99);
        report.goals.push(Goal::at_most(
            &format!("lateness p99 ≤ {LATENESS_P99_GOAL_MS} ms"),
            &lateness,
            p99,
            LATENESS_P99_GOAL_MS,
            "ms",
            format!(
                "p99 {p99:.3} ms; the emulator's own send lateness p99 {:.3} ms",
                stats.local_to_remote.lateness_us_p99 / 1e3
            ),
        ));
        if judge_shape && !a.diff_ms.is_empty() {
            let p50 = quantile(&mut a.diff_ms.clone(), 0.5);
            let mut shifted: Vec<f64> = a.measured_ms.iter().map(|m| m - p50).collect();
            let mut model = a.model_ms.clone();
            let d = ks_two_sample(&mut shifted, &mut model);
            let crit = ks_critical_value(shifted.len(), model.len(), 0.001);
            report.goals.push(Goal::at_most(
                "delays distributed as the model's (KS D ≤ critical, α = 0.001)",
                &lateness,
                d,
                crit,
                "",
                format!("D = {d:.4}, critical {crit:.4}, after removing the median {p50:.3} ms"),
            ));
        }
    }
    report.link_baselines();
    report.elapsed_s = t_start.elapsed().as_secs_f64();
    Ok(report)
}
