//! Latency-by-percentile plots as SVG: x is the percentile on a "nines" axis (0, 90, 99, 99.9,
//! 99.99), y the value on a log scale, one curve per case, so a tail is as visible as a median.

use crate::report::{CURVE_MAX_NINES, Case, PlotSpec};
use plotters::prelude::*;

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("plot: {e:?}")
}

/// Distinct colours, in legend order.
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The label of a position on the nines axis: "0", "90", "99", "99.9", "99.99" at whole
/// nines, nothing between.
pub fn nines_label(x: f64) -> String {
    let k = x.round();
    if (x - k).abs() > 1e-6 || k < 0.0 {
        return String::new();
    }
    match k as u32 {
        0 => "0".to_string(),
        n => {
            let p = 100.0 * (1.0 - 10f64.powi(-(n as i32)));
            format!("{p:.*}", (n as usize).saturating_sub(2))
        }
    }
}

/// Renders `spec` from the curves of `cases`; series whose case is absent or empty are
/// skipped (and left out of the legend). `None` when nothing is left to draw.
pub fn percentile_svg(spec: &PlotSpec, cases: &[Case]) -> anyhow::Result<Option<String>> {
    let curves: Vec<(&str, bool, &Case)> = spec
        .series
        .iter()
        .filter_map(|s| {
            cases
                .iter()
                .find(|c| c.name == s.case && !c.curve.is_empty())
                .map(|c| (s.label.as_str(), s.dashed, c))
        })
        .collect();
    if curves.is_empty() {
        return Ok(None);
    }
    let values = || {
        curves
            .iter()
            .flat_map(|(_, _, c)| c.curve.iter().map(|p| p[1]))
    };
    // Log axis: zero cannot be drawn, so the floor is a small positive value.
    let lo = values().filter(|v| *v > 0.0).fold(f64::INFINITY, f64::min);
    let lo = if lo.is_finite() { lo * 0.7 } else { 0.01 };
    let hi = values().fold(lo * 10.0, f64::max) * 1.4;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (900, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(&spec.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..CURVE_MAX_NINES, (lo..hi).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("percentile (%)")
            .y_desc(spec.y_label.as_str())
            .x_labels(CURVE_MAX_NINES as usize + 1)
            .x_label_formatter(&|x| nines_label(*x))
            .y_label_formatter(&|y| crate::report::num(*y))
            .draw()
            .map_err(err)?;
        let mut colour_index = 0usize;
        for (i, (label, dashed, case)) in curves.iter().enumerate() {
            if i > 0 && !dashed {
                colour_index += 1;
            }
            let color = PALETTE[colour_index % PALETTE.len()];
            let pts: Vec<(f64, f64)> = case.curve.iter().map(|p| (p[0], p[1].max(lo))).collect();
            let legend = format!(
                "{label} (p99 {} {})",
                crate::report::num(case.p99),
                case.unit
            );
            let style = color.stroke_width(2);
            if *dashed {
                chart
                    .draw_series(DashedLineSeries::new(pts, 6, 4, style))
                    .map_err(err)?
                    .label(legend)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 6, y)], style));
            } else {
                chart
                    .draw_series(LineSeries::new(pts, style))
                    .map_err(err)?
                    .label(legend)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::Series;
    use hdrhistogram::Histogram;

    #[test]
    fn nines_labels_name_whole_nines_only() {
        assert_eq!(nines_label(0.0), "0");
        assert_eq!(nines_label(1.0), "90");
        assert_eq!(nines_label(2.0), "99");
        assert_eq!(nines_label(3.0), "99.9");
        assert_eq!(nines_label(4.0), "99.99");
        assert_eq!(nines_label(1.5), "");
    }

    #[test]
    fn svg_has_a_curve_per_present_case() {
        let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).unwrap();
        for k in 1..=2000u64 {
            h.record(k * 100).unwrap();
        }
        let a = Case::from_histogram("a", "a", "µs", &h, 1000.0);
        let spec = PlotSpec {
            file: "x.svg".into(),
            title: "t".into(),
            y_label: "latency (µs)".into(),
            series: vec![
                Series {
                    case: "a".into(),
                    label: "alpha".into(),
                    dashed: false,
                },
                Series {
                    case: "missing".into(),
                    label: "beta".into(),
                    dashed: true,
                },
            ],
        };
        let svg = percentile_svg(&spec, &[a]).unwrap().unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("alpha") && !svg.contains("beta"));
        assert!(svg.contains("99.9"));
        let none = PlotSpec {
            series: vec![],
            ..spec
        };
        assert!(percentile_svg(&none, &[]).unwrap().is_none());
    }
}
