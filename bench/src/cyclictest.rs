//! `cyclictest` (rt-tests) as the reference for wake-up lateness: run as a subprocess with the
//! same period, priority, CPU and power-management setting as the measured loop, and its
//! histogram output (`-h US -q`, the same format from rt-tests 1.x to 2.x) parsed into an
//! HdrHistogram so it is reported exactly like Yonder's own loop.
//!
//! cyclictest's values are whole microseconds; overflows (samples above the histogram's range)
//! are counted at its reported maximum, which is an upper bound for each of them.

use anyhow::{Context, bail};
use hdrhistogram::Histogram;
use rt_config::SchedPolicy;
use std::process::Command;

/// One cyclictest run's settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Options {
    /// The executable (`cyclictest`, found on `PATH`).
    pub program: String,
    pub period_us: u64,
    pub loops: u64,
    pub policy: SchedPolicy,
    pub priority: u8,
    pub cpu: usize,
    /// Hold `/dev/cpu_dma_latency` at 0 (cyclictest's default); false = `--default-system`.
    pub dma_latency_zero: bool,
    /// Histogram range, µs; later samples count as overflows.
    pub hist_max_us: u64,
}

impl Options {
    /// The command-line arguments: memory locked (`-m`), one thread pinned to `cpu`, absolute
    /// clock_nanosleep timer (cyclictest's default, as `PeriodicTimer`), quiet, histogram.
    pub fn args(&self) -> Vec<String> {
        let mut a = vec![
            "-m".to_string(),
            "-q".to_string(),
            format!("-i{}", self.period_us),
            format!("-l{}", self.loops),
            format!("-a{}", self.cpu),
            format!("-h{}", self.hist_max_us),
        ];
        match self.policy {
            SchedPolicy::Other => a.push("--policy=other".to_string()),
            SchedPolicy::Fifo => {
                a.push("--policy=fifo".to_string());
                a.push(format!("-p{}", self.priority));
            }
            SchedPolicy::Rr => {
                a.push("--policy=rr".to_string());
                a.push(format!("-p{}", self.priority));
            }
        }
        if !self.dma_latency_zero {
            a.push("--default-system".to_string());
        }
        a
    }
}

/// What one run printed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Output {
    /// `(lateness µs, count)` of the first thread, non-zero buckets only.
    pub buckets: Vec<(u64, u64)>,
    /// Samples inside the histogram (`# Total:`).
    pub total: u64,
    pub min_us: Option<u64>,
    pub avg_us: Option<u64>,
    pub max_us: Option<u64>,
    /// Samples beyond the histogram's range.
    pub overflows: u64,
    /// The `/dev/cpu_dma_latency` value cyclictest reported setting, µs.
    pub dma_latency_us: Option<u64>,
}

fn first_number(s: &str) -> Option<u64> {
    s.split_whitespace().next()?.parse().ok()
}

/// Parses cyclictest's `-q -h` output (first thread's column).
pub fn parse(text: &str) -> anyhow::Result<Output> {
    let mut out = Output::default();
    let mut seen_histogram = false;
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim();
            if rest == "Histogram" {
                seen_histogram = true;
            } else if let Some(v) = rest.strip_prefix("Total:") {
                out.total = first_number(v).context("cyclictest: unreadable '# Total:' line")?;
            } else if let Some(v) = rest.strip_prefix("Min Latencies:") {
                out.min_us = first_number(v);
            } else if let Some(v) = rest.strip_prefix("Avg Latencies:") {
                out.avg_us = first_number(v);
            } else if let Some(v) = rest.strip_prefix("Max Latencies:") {
                out.max_us = first_number(v);
            } else if let Some(v) = rest.strip_prefix("Histogram Overflows:") {
                out.overflows = first_number(v).unwrap_or(0);
            } else if let Some(v) = rest.strip_prefix("/dev/cpu_dma_latency set to ") {
                out.dma_latency_us = v.trim_end_matches("us").trim().parse().ok();
            }
            continue;
        }
        if !seen_histogram || line.is_empty() {
            continue;
        }
        let mut cols = line.split_whitespace();
        let (Some(bucket), Some(count)) = (cols.next(), cols.next()) else {
            continue;
        };
        let (Ok(bucket), Ok(count)) = (bucket.parse::<u64>(), count.parse::<u64>()) else {
            bail!("cyclictest: unreadable histogram line {line:?}");
        };
        if count > 0 {
            out.buckets.push((bucket, count));
        }
    }
    if !seen_histogram {
        bail!("cyclictest printed no histogram (was it run with -h?)");
    }
    let counted: u64 = out.buckets.iter().map(|b| b.1).sum();
    if counted != out.total {
        bail!(
            "cyclictest: histogram holds {counted} samples but '# Total:' says {}",
            out.total
        );
    }
    if out.total + out.overflows == 0 {
        bail!("cyclictest recorded no samples");
    }
    Ok(out)
}

impl Output {
    /// All samples, histogram plus overflows.
    pub fn samples(&self) -> u64 {
        self.total + self.overflows
    }

    /// The samples as an HdrHistogram in ns; overflows count at the reported maximum.
    pub fn histogram_ns(&self) -> Histogram<u64> {
        let mut h = services::health::new_histogram();
        for &(us, n) in &self.buckets {
            h.saturating_record_n(us * 1000, n);
        }
        if self.overflows > 0 {
            let top = self
                .max_us
                .or_else(|| self.buckets.last().map(|b| b.0))
                .unwrap_or(0);
            h.saturating_record_n(top * 1000, self.overflows);
        }
        h
    }
}

/// How a run ended.
#[derive(Debug)]
pub enum Outcome {
    /// It ran and printed a histogram.
    Ran(Output),
    /// The program is not installed: the comparison is skipped.
    Missing(String),
    /// It ran and failed (permissions, bad arguments).
    Failed(String),
}

/// Runs cyclictest to completion (`loops × period`).
pub fn run(o: &Options) -> Outcome {
    let out = match Command::new(&o.program).args(o.args()).output() {
        Ok(out) => out,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Outcome::Missing(format!(
                "{} not found: install it (Debian: apt-get install rt-tests) for the comparison",
                o.program
            ));
        }
        Err(e) => return Outcome::Failed(format!("starting {}: {e}", o.program)),
    };
    if !out.status.success() {
        return Outcome::Failed(format!(
            "{} {} exited with {}: {}",
            o.program,
            o.args().join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    match parse(&String::from_utf8_lossy(&out.stdout)) {
        Ok(p) => Outcome::Ran(p),
        Err(e) => Outcome::Failed(format!("{e:#}")),
    }
}

/// The version line cyclictest prints (`cyclictest V 2.40`), if it runs.
pub fn version(program: &str) -> Option<String> {
    let out = Command::new(program).arg("--help").output().ok()?;
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    text.lines()
        .find(|l| l.starts_with("cyclictest V"))
        .map(|l| l.trim().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Captured from rt-tests 2.40 on the build VM: `cyclictest -m -p 80 -i 1000 -l 200 -q
    /// -h 60 -a 1` (40 of 200 samples above the 60 µs range).
    const SAMPLE: &str = include_str!("../testdata/cyclictest-2.40-h60-q.txt");

    #[test]
    fn parses_the_captured_histogram_with_overflows() {
        let o = parse(SAMPLE).unwrap();
        assert_eq!(o.total, 160);
        assert_eq!(o.overflows, 40);
        assert_eq!(o.samples(), 200);
        assert_eq!(
            (o.min_us, o.avg_us, o.max_us),
            (Some(18), Some(44), Some(70))
        );
        assert_eq!(o.dma_latency_us, Some(0));
        assert_eq!(o.buckets.first(), Some(&(18, 2)));
        assert_eq!(o.buckets.last(), Some(&(59, 5)));
        assert_eq!(o.buckets.iter().map(|b| b.1).sum::<u64>(), 160);
    }

    #[test]
    fn histogram_counts_overflows_at_the_maximum() {
        let h = parse(SAMPLE).unwrap().histogram_ns();
        assert_eq!(h.len(), 200);
        assert_eq!(h.min(), 18_000);
        // 40 of 200 (20 %) overflowed: p90 and above are the 70 µs maximum.
        assert!(h.equivalent(h.value_at_quantile(0.9), 70_000));
        assert!(h.equivalent(h.max(), 70_000));
        // The median is inside the histogram.
        let p50 = h.value_at_quantile(0.5);
        assert!((30_000..=50_000).contains(&p50), "{p50}");
    }

    #[test]
    fn rejects_output_without_histogram_or_with_wrong_total() {
        assert!(parse("# Total: 000000010\n").is_err());
        let bad = "# Histogram\n000001 000003\n# Total: 000000004\n";
        let e = parse(bad).unwrap_err().to_string();
        assert!(e.contains("holds 3 samples but '# Total:' says 4"), "{e}");
        let empty = "# Histogram\n000001 000000\n# Total: 000000000\n";
        assert!(parse(empty).is_err());
    }

    #[test]
    fn multi_thread_output_uses_the_first_column() {
        let two = "# Histogram\n000010 000002 000005\n000011 000001 000000\n# Total: 000000003 000000005\n# Max Latencies: 00011 00010\n";
        let o = parse(two).unwrap();
        assert_eq!(o.buckets, vec![(10, 2), (11, 1)]);
        assert_eq!((o.total, o.max_us), (3, Some(11)));
    }

    #[test]
    fn args_match_policy_priority_and_power_management() {
        let mut o = Options {
            program: "cyclictest".into(),
            period_us: 50_000,
            loops: 200,
            policy: SchedPolicy::Fifo,
            priority: 80,
            cpu: 1,
            dma_latency_zero: true,
            hist_max_us: 100_000,
        };
        assert_eq!(
            o.args().join(" "),
            "-m -q -i50000 -l200 -a1 -h100000 --policy=fifo -p80"
        );
        o.policy = SchedPolicy::Other;
        o.dma_latency_zero = false;
        assert_eq!(
            o.args().join(" "),
            "-m -q -i50000 -l200 -a1 -h100000 --policy=other --default-system"
        );
    }

    #[test]
    fn missing_program_is_reported_not_fatal() {
        let o = Options {
            program: "/nonexistent/cyclictest".into(),
            period_us: 1000,
            loops: 1,
            policy: SchedPolicy::Other,
            priority: 1,
            cpu: 0,
            dma_latency_zero: false,
            hist_max_us: 100,
        };
        match run(&o) {
            Outcome::Missing(m) => assert!(m.contains("rt-tests"), "{m}"),
            other => panic!("unexpected {other:?}"),
        }
    }
}
