//! Results shared by every benchmark: one [`Case`] per measured configuration (HdrHistogram
//! percentiles, its baseline and the p99 ratio to it), [`Goal`]s evaluated from the cases,
//! [`Table`]s for results that are not distributions (a rate sweep), and the [`Report`] a
//! benchmark prints as lines, writes as JSON and renders as Markdown.
//!
//! Nothing here measures: this module only reads histograms and formats numbers.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// The percentile curve stops at 99.99 % (four nines), or earlier where the samples end.
pub const CURVE_MAX_NINES: f64 = 4.0;
/// Curve points per nine.
const CURVE_STEPS_PER_NINE: u32 = 10;

/// The quantile at `nines` on the "nines" axis, where x = −log10(1 − p): 0 → 0, 1 → 0.9,
/// 2 → 0.99, 3 → 0.999.
pub fn quantile_at_nines(nines: f64) -> f64 {
    1.0 - 10f64.powf(-nines)
}

/// `p99 / baseline_p99`; `None` when the baseline's p99 is not positive (no ratio exists).
pub fn ratio(p99: f64, baseline_p99: f64) -> Option<f64> {
    (baseline_p99 > 0.0 && baseline_p99.is_finite() && p99.is_finite()).then(|| p99 / baseline_p99)
}

/// Percentiles of one benchmark case, in the unit the case names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Case {
    /// Unique within its report; baselines refer to it.
    pub name: String,
    /// Legend label in plots (the transport or tool).
    pub label: String,
    pub unit: String,
    pub samples: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    /// The case this one is compared with, measured in the same run.
    pub baseline: Option<String>,
    /// p99 / baseline p99 (set by [`Report::link_baselines`]).
    pub ratio_p99: Option<f64>,
    /// Value by percentile: `[nines, value]` pairs from 0 up to [`CURVE_MAX_NINES`] or the
    /// last percentile the sample count resolves (log10 of the count).
    pub curve: Vec<[f64; 2]>,
}

impl Case {
    /// Reads the percentiles of `h` (recorded in `scale` units per `unit`, e.g. 1000 for ns
    /// recorded and µs reported).
    pub fn from_histogram(
        name: &str,
        label: &str,
        unit: &str,
        h: &Histogram<u64>,
        scale: f64,
    ) -> Self {
        let q = |p: f64| h.value_at_quantile(p) as f64 / scale;
        let n = h.len();
        let last = if n == 0 {
            0.0
        } else {
            (n as f64).log10().min(CURVE_MAX_NINES)
        };
        let steps = (last * f64::from(CURVE_STEPS_PER_NINE)).floor() as u32;
        let mut curve: Vec<[f64; 2]> = (0..=steps)
            .map(|k| {
                let x = f64::from(k) / f64::from(CURVE_STEPS_PER_NINE);
                [x, q(quantile_at_nines(x))]
            })
            .collect();
        if n > 0 && curve.last().is_some_and(|p| p[0] < last) {
            curve.push([last, q(quantile_at_nines(last))]);
        }
        if n == 0 {
            curve.clear();
        }
        Self {
            name: name.to_string(),
            label: label.to_string(),
            unit: unit.to_string(),
            samples: n,
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p999: q(0.999),
            max: h.max() as f64 / scale,
            baseline: None,
            ratio_p99: None,
            curve,
        }
    }

    /// Names `baseline` as this case's reference.
    pub fn against(mut self, baseline: impl Into<String>) -> Self {
        self.baseline = Some(baseline.into());
        self
    }

    /// One line: name, samples, p50/p90/p99/p99.9/max and the ratio to the baseline.
    pub fn line(&self) -> String {
        let ratio = match (&self.baseline, self.ratio_p99) {
            (Some(b), Some(r)) => format!("  ratio_p99 {r:.2} vs {b}"),
            (Some(b), None) => format!("  ratio_p99 - vs {b}"),
            (None, _) => "  (no baseline)".to_string(),
        };
        format!(
            "{:<40} n={:<7} p50 {:>9.3} p90 {:>9.3} p99 {:>9.3} p99.9 {:>9.3} max {:>10.3} {}{}",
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

/// A target the run is judged by, evaluated from its cases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// What is required, in words (`yonder p99 ≤ 1.25 × raw iceoryx2 p99`).
    pub rule: String,
    /// The case judged.
    pub case: String,
    /// The measured value compared with `limit`.
    pub value: Option<f64>,
    /// The largest value that meets the goal.
    pub limit: Option<f64>,
    pub unit: String,
    /// `None`: not evaluated (see `detail`).
    pub met: Option<bool>,
    /// The numbers behind the verdict, or why it was not evaluated.
    pub detail: String,
}

impl Goal {
    /// Met when `value ≤ limit`.
    pub fn at_most(
        rule: &str,
        case: &str,
        value: f64,
        limit: f64,
        unit: &str,
        detail: String,
    ) -> Self {
        Self {
            rule: rule.to_string(),
            case: case.to_string(),
            value: Some(value),
            limit: Some(limit),
            unit: unit.to_string(),
            met: Some(value <= limit),
            detail,
        }
    }

    /// Not evaluated, for `reason`.
    pub fn skipped(rule: &str, case: &str, reason: String) -> Self {
        Self {
            rule: rule.to_string(),
            case: case.to_string(),
            value: None,
            limit: None,
            unit: String::new(),
            met: None,
            detail: reason,
        }
    }

    /// `met`, `NOT met` or `not evaluated`.
    pub fn verdict(&self) -> &'static str {
        match self.met {
            Some(true) => "met",
            Some(false) => "NOT met",
            None => "not evaluated",
        }
    }

    pub fn line(&self) -> String {
        format!(
            "goal {}: {} [{}]: {}",
            self.verdict(),
            self.rule,
            self.case,
            self.detail
        )
    }
}

/// One curve of a percentile plot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Series {
    /// The case whose curve is drawn.
    pub case: String,
    /// Legend text.
    pub label: String,
    /// Drawn dashed in the colour of the series before it (a baseline beside its case).
    #[serde(default)]
    pub dashed: bool,
}

/// A latency-by-percentile picture the report asks for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlotSpec {
    /// File name inside the output directory (`ipc-poll-64B.svg`).
    pub file: String,
    pub title: String,
    /// Y axis text (`one-way latency (µs)`).
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Numbers that are not a latency distribution (one row per step of a rate sweep, or one
/// named row per process).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table {
    pub title: String,
    /// Column headings, with their unit (`sent /s`).
    pub columns: Vec<String>,
    /// One value per column in each row.
    pub rows: Vec<Vec<f64>>,
    /// Heading of the name column, when the rows are named.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub row_heading: String,
    /// One name per row (a process, a direction), shown first; empty: unnamed rows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub row_names: Vec<String>,
}

impl Table {
    /// A table of unnamed rows.
    pub fn new(title: impl Into<String>, columns: &[&str]) -> Self {
        Self {
            title: title.into(),
            columns: columns.iter().map(|c| c.to_string()).collect(),
            rows: Vec::new(),
            row_heading: String::new(),
            row_names: Vec::new(),
        }
    }

    /// A table whose rows are named under `row_heading`.
    pub fn named(title: impl Into<String>, row_heading: &str, columns: &[&str]) -> Self {
        Self {
            row_heading: row_heading.to_string(),
            ..Self::new(title, columns)
        }
    }

    /// Appends a named row.
    pub fn push_named(&mut self, name: impl Into<String>, row: Vec<f64>) {
        assert_eq!(row.len(), self.columns.len(), "one value per column");
        self.row_names.push(name.into());
        self.rows.push(row);
    }

    fn row_name(&self, i: usize) -> Option<&str> {
        self.row_names.get(i).map(String::as_str)
    }

    /// One line per row: `title: [name:] column value, column value, …`.
    pub fn lines(&self) -> Vec<String> {
        self.rows
            .iter()
            .enumerate()
            .map(|(i, row)| {
                let cells: Vec<String> = self
                    .columns
                    .iter()
                    .zip(row)
                    .map(|(c, v)| format!("{c} {}", cell(*v)))
                    .collect();
                match self.row_name(i) {
                    Some(n) => format!("{}: {n}: {}", self.title, cells.join(", ")),
                    None => format!("{}: {}", self.title, cells.join(", ")),
                }
            })
            .collect()
    }

    /// The table in Markdown, its title in bold above it.
    pub fn markdown(&self) -> String {
        let named = !self.row_names.is_empty();
        let (head, rule) = if named {
            (format!("{} | ", self.row_heading), "---|")
        } else {
            (String::new(), "")
        };
        let mut s = format!(
            "**{}**\n\n| {head}{} |\n|{rule}{}\n",
            self.title,
            self.columns.join(" | "),
            "---:|".repeat(self.columns.len())
        );
        for (i, row) in self.rows.iter().enumerate() {
            let cells: Vec<String> = row.iter().map(|v| cell(*v)).collect();
            let name = match (named, self.row_name(i)) {
                (true, Some(n)) => format!("{n} | "),
                (true, None) => "- | ".to_string(),
                (false, _) => String::new(),
            };
            let _ = writeln!(s, "| {name}{} |", cells.join(" | "));
        }
        s
    }
}

/// Everything one benchmark measured in one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Short name (`ipc`, `loop`, `sim`): the JSON file is `{benchmark}.json`.
    pub benchmark: String,
    /// A sentence on what was measured.
    pub title: String,
    /// The settings the run used, as `[key, value]` pairs.
    pub settings: Vec<[String; 2]>,
    pub cases: Vec<Case>,
    pub goals: Vec<Goal>,
    pub plots: Vec<PlotSpec>,
    /// Results that are not distributions (absent in reports written before tables existed).
    #[serde(default)]
    pub tables: Vec<Table>,
    /// Warnings and facts a reader needs (a permission that was missing, a tool not found).
    pub notes: Vec<String>,
    /// Wall time of the benchmark, s.
    pub elapsed_s: f64,
}

impl Report {
    pub fn new(benchmark: &str, title: &str) -> Self {
        Self {
            benchmark: benchmark.to_string(),
            title: title.to_string(),
            settings: Vec::new(),
            cases: Vec::new(),
            goals: Vec::new(),
            plots: Vec::new(),
            tables: Vec::new(),
            notes: Vec::new(),
            elapsed_s: 0.0,
        }
    }

    pub fn setting(&mut self, key: &str, value: impl ToString) {
        self.settings.push([key.to_string(), value.to_string()]);
    }

    pub fn case(&self, name: &str) -> Option<&Case> {
        self.cases.iter().find(|c| c.name == name)
    }

    /// Sets every case's `ratio_p99` from its baseline in this report; a named baseline that
    /// is absent (its case failed) leaves the ratio empty and adds a note.
    pub fn link_baselines(&mut self) {
        let p99s: Vec<(String, f64)> = self.cases.iter().map(|c| (c.name.clone(), c.p99)).collect();
        let mut missing = Vec::new();
        for c in &mut self.cases {
            c.ratio_p99 = None;
            if let Some(b) = &c.baseline {
                match p99s.iter().find(|(n, _)| n == b) {
                    Some((_, base)) => c.ratio_p99 = ratio(c.p99, *base),
                    None => missing.push(format!("{}: baseline {b} was not measured", c.name)),
                }
            }
        }
        self.notes.extend(missing);
    }

    /// The goal-line and case-line text printed after a benchmark.
    pub fn lines(&self) -> Vec<String> {
        let mut out: Vec<String> = self.cases.iter().map(Case::line).collect();
        out.extend(self.tables.iter().flat_map(Table::lines));
        out.extend(self.goals.iter().map(Goal::line));
        out.extend(self.notes.iter().map(|n| format!("note: {n}")));
        out
    }

    pub fn to_json(&self) -> serde_json::Result<String> {
        serde_json::to_string_pretty(self)
    }

    /// The report's section of `report.md`: settings, the case table, the goals (unless the
    /// caller shows them elsewhere), plots, notes.
    pub fn markdown(&self, with_goals: bool) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "## {}\n\n{} ({:.1} s)\n",
            self.benchmark, self.title, self.elapsed_s
        );
        if !self.settings.is_empty() {
            let list: Vec<String> = self
                .settings
                .iter()
                .map(|[k, v]| format!("{k} `{v}`"))
                .collect();
            let _ = writeln!(s, "Settings: {}.\n", list.join(", "));
        }
        let _ = writeln!(
            s,
            "| case | n | p50 | p90 | p99 | p99.9 | max | unit | baseline | ratio_p99 |\n\
             |---|---:|---:|---:|---:|---:|---:|---|---|---:|"
        );
        for c in &self.cases {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                c.name,
                c.samples,
                num(c.p50),
                num(c.p90),
                num(c.p99),
                num(c.p999),
                num(c.max),
                c.unit,
                c.baseline.as_deref().unwrap_or("-"),
                c.ratio_p99.map_or("-".to_string(), |r| format!("{r:.2}"))
            );
        }
        for t in &self.tables {
            let _ = writeln!(s, "\n{}", t.markdown());
        }
        if with_goals && !self.goals.is_empty() {
            let _ = writeln!(s, "\n{}", goals_table(&self.goals));
        }
        for p in &self.plots {
            let _ = writeln!(s, "\n![{}]({})", p.title, p.file);
        }
        if !self.notes.is_empty() {
            let _ = writeln!(s, "\nNotes:\n");
            for n in &self.notes {
                let _ = writeln!(s, "- {n}");
            }
        }
        s
    }
}

/// A Markdown table of goals with their verdicts.
pub fn goals_table(goals: &[Goal]) -> String {
    let mut s = String::from(
        "| goal | case | value | limit | result | detail |\n|---|---|---:|---:|---|---|\n",
    );
    for g in goals {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | **{}** | {} |",
            g.rule,
            g.case,
            g.value
                .map_or("-".to_string(), |v| format!("{} {}", num(v), g.unit)),
            g.limit
                .map_or("-".to_string(), |v| format!("{} {}", num(v), g.unit)),
            g.verdict(),
            g.detail
        );
    }
    s
}

/// A table value: whole numbers (counts) in full, others as [`num`], a missing value (NaN)
/// as `-`.
pub fn cell(v: f64) -> String {
    if v.is_nan() {
        "-".to_string()
    } else if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        num(v)
    }
}

/// Three significant figures at most, no exponent for the ranges benchmarks produce.
pub fn num(v: f64) -> String {
    if !v.is_finite() {
        return v.to_string();
    }
    let a = v.abs();
    if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hist(values: impl IntoIterator<Item = u64>) -> Histogram<u64> {
        let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).unwrap();
        for v in values {
            h.record(v).unwrap();
        }
        h
    }

    #[test]
    fn percentiles_of_1_to_1000_us_are_exact_within_precision() {
        // 1..=1000 µs recorded in ns.
        let h = hist((1..=1000).map(|k| k * 1000));
        let c = Case::from_histogram("c", "c", "µs", &h, 1000.0);
        assert_eq!(c.samples, 1000);
        // Three significant digits: values within 0.1 % of the exact percentile.
        for (got, want) in [
            (c.p50, 500.0),
            (c.p90, 900.0),
            (c.p99, 990.0),
            (c.p999, 999.0),
        ] {
            assert!((got - want).abs() <= want * 0.001 + 1e-9, "{got} vs {want}");
        }
        assert!((c.max - 1000.0).abs() <= 1.0);
    }

    #[test]
    fn curve_runs_from_zero_to_the_resolved_nines() {
        let h = hist((1..=1000).map(|k| k * 1000));
        let c = Case::from_histogram("c", "c", "µs", &h, 1000.0);
        // 1000 samples resolve three nines (99.9 %), not four.
        assert_eq!(c.curve.first().unwrap()[0], 0.0);
        assert!((c.curve.last().unwrap()[0] - 3.0).abs() < 1e-9);
        assert_eq!(c.curve.len(), 31);
        // At 2 nines the value is p99.
        let at2 = c.curve.iter().find(|p| (p[0] - 2.0).abs() < 1e-9).unwrap();
        assert_eq!(at2[1], c.p99);
        // Monotonic.
        assert!(c.curve.windows(2).all(|w| w[1][1] >= w[0][1]));
        // A million samples stop at four nines.
        let big = hist((0..1_000_000u64).map(|k| 1000 + k % 5000));
        let b = Case::from_histogram("b", "b", "µs", &big, 1000.0);
        assert!((b.curve.last().unwrap()[0] - CURVE_MAX_NINES).abs() < 1e-9);
        // No samples, no curve.
        let e = Case::from_histogram("e", "e", "µs", &hist([]), 1000.0);
        assert!(e.curve.is_empty());
        assert_eq!(e.samples, 0);
    }

    #[test]
    fn nines_axis_maps_1_2_3_to_90_99_999() {
        assert_eq!(quantile_at_nines(0.0), 0.0);
        assert!((quantile_at_nines(1.0) - 0.9).abs() < 1e-12);
        assert!((quantile_at_nines(2.0) - 0.99).abs() < 1e-12);
        assert!((quantile_at_nines(3.0) - 0.999).abs() < 1e-12);
    }

    #[test]
    fn ratio_is_p99_over_baseline_and_absent_for_zero_baseline() {
        assert_eq!(ratio(5.0, 4.0), Some(1.25));
        assert_eq!(ratio(5.0, 0.0), None);
        assert_eq!(ratio(f64::NAN, 1.0), None);
    }

    #[test]
    fn link_baselines_sets_ratios_and_notes_missing_ones() {
        let mut r = Report::new("t", "test");
        let a = Case::from_histogram("a", "a", "µs", &hist([2000, 2000, 2000]), 1000.0);
        let b =
            Case::from_histogram("b", "b", "µs", &hist([3000, 3000, 3000]), 1000.0).against("a");
        let c = Case::from_histogram("c", "c", "µs", &hist([1000]), 1000.0).against("gone");
        r.cases = vec![a, b, c];
        r.link_baselines();
        assert_eq!(r.case("a").unwrap().ratio_p99, None);
        assert!((r.case("b").unwrap().ratio_p99.unwrap() - 1.5).abs() < 0.01);
        assert_eq!(r.case("c").unwrap().ratio_p99, None);
        assert_eq!(
            r.notes,
            vec!["c: baseline gone was not measured".to_string()]
        );
        let line = r.case("b").unwrap().line();
        assert!(line.contains("ratio_p99 1.50 vs a"), "{line}");
        assert!(r.case("a").unwrap().line().ends_with("(no baseline)"));
    }

    #[test]
    fn goal_at_most_is_met_only_up_to_the_limit() {
        let g = Goal::at_most("x ≤ 2", "c", 2.0, 2.0, "µs", String::new());
        assert_eq!((g.met, g.verdict()), (Some(true), "met"));
        let g = Goal::at_most("x ≤ 2", "c", 2.01, 2.0, "µs", String::new());
        assert_eq!((g.met, g.verdict()), (Some(false), "NOT met"));
        let g = Goal::skipped("x ≤ 2", "c", "cyclictest missing".into());
        assert_eq!((g.met, g.verdict()), (None, "not evaluated"));
    }

    #[test]
    fn json_round_trips_and_names_baseline_and_ratio() {
        let mut r = Report::new("t", "test");
        r.setting("iterations", 10);
        r.cases
            .push(Case::from_histogram("a", "a", "µs", &hist([1000]), 1000.0));
        r.cases
            .push(Case::from_histogram("b", "b", "µs", &hist([2000]), 1000.0).against("a"));
        r.link_baselines();
        let text = r.to_json().unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["benchmark"], "t");
        assert_eq!(v["cases"][1]["baseline"], "a");
        assert!((v["cases"][1]["ratio_p99"].as_f64().unwrap() - 2.0).abs() < 0.01);
        assert!(v["cases"][0]["ratio_p99"].is_null());
        let back: Report = serde_json::from_str(&text).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn markdown_has_one_row_per_case_and_the_goal_verdicts() {
        let mut r = Report::new("t", "test");
        r.cases
            .push(Case::from_histogram("a", "a", "µs", &hist([1000]), 1000.0));
        r.cases
            .push(Case::from_histogram("b", "b", "µs", &hist([1500]), 1000.0).against("a"));
        r.link_baselines();
        r.goals.push(Goal::at_most(
            "b ≤ 1.25 a",
            "b",
            1.5,
            1.25,
            "×",
            "1.50 vs 1.25".into(),
        ));
        let md = r.markdown(true);
        assert!(
            md.contains("| a | 1 | 1.00 | 1.00 | 1.00 | 1.00 | 1.00 | µs | - | - |"),
            "{md}"
        );
        assert!(
            md.contains("| b | 1 |") && md.contains("| a | 1.50 |"),
            "{md}"
        );
        assert!(md.contains("**NOT met**"), "{md}");
        assert!(!r.markdown(false).contains("NOT met"));
    }

    #[test]
    fn table_prints_counts_whole_and_missing_values_as_dash() {
        let mut r = Report::new("t", "test");
        let mut t = Table::new("sweep", &["offered /s", "achieved /s", "lost"]);
        t.rows = vec![vec![1000.0, 999.5, 0.0], vec![5000.0, 4998.25, f64::NAN]];
        r.tables.push(t);
        assert_eq!(
            r.lines(),
            vec![
                "sweep: offered /s 1000, achieved /s 1000, lost 0".to_string(),
                "sweep: offered /s 5000, achieved /s 4998, lost -".to_string(),
            ]
        );
        let md = r.markdown(false);
        assert!(md.contains("**sweep**"), "{md}");
        assert!(
            md.contains("| offered /s | achieved /s | lost |\n|---:|---:|---:|"),
            "{md}"
        );
        assert!(md.contains("| 5000 | 4998 | - |"), "{md}");
        // Older reports without tables still read.
        let mut v: serde_json::Value = serde_json::from_str(&r.to_json().unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("tables");
        let back: Report = serde_json::from_value(v).unwrap();
        assert!(back.tables.is_empty());
    }

    #[test]
    fn named_table_shows_the_names_first_and_round_trips() {
        let mut t = Table::named("memory", "process", &["start KiB", "growth KiB"]);
        t.push_named("control", vec![5120.0, 0.0]);
        t.push_named("gateway", vec![3072.0, 12.5]);
        assert_eq!(
            t.lines(),
            vec![
                "memory: control: start KiB 5120, growth KiB 0".to_string(),
                "memory: gateway: start KiB 3072, growth KiB 12.5".to_string(),
            ]
        );
        let md = t.markdown();
        assert!(
            md.contains("| process | start KiB | growth KiB |\n|---|---:|---:|\n"),
            "{md}"
        );
        assert!(md.contains("| control | 5120 | 0 |"), "{md}");
        let mut r = Report::new("t", "test");
        r.tables.push(t);
        let back: Report = serde_json::from_str(&r.to_json().unwrap()).unwrap();
        assert_eq!(back, r);
        // Unnamed tables keep their JSON without the new keys.
        let plain = serde_json::to_value(Table::new("x", &["a"])).unwrap();
        assert!(plain.get("row_names").is_none() && plain.get("row_heading").is_none());
    }

    #[test]
    fn num_keeps_three_significant_figures() {
        assert_eq!(num(0.7123), "0.712");
        assert_eq!(num(1.234), "1.23");
        assert_eq!(num(12.34), "12.3");
        assert_eq!(num(1234.4), "1234");
    }
}
