//! The experiment plots as SVG: paths over the map, time difference, command number over time
//! at both sites (Fig. 4.39), the delay in each direction (Fig. 4.40) and the command signal as
//! sent, received and filtered (Fig. 4.15).
//!
//! Time axes count from the run's start ([`run_start_ns`]): a simulation starts at 0, a demo
//! run at whatever its monotonic clock read then. A legend names only curves that have points.

use plotters::coord::Shift;
use plotters::prelude::*;
use teleop::scenario::Scenario;
use teleop::sim::{Architecture, Trace};
use teleop::time::ns_to_s;

type Result<T> = std::result::Result<T, anyhow::Error>;

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("plot: {e:?}")
}

pub fn arch_color(a: Architecture) -> RGBColor {
    match a {
        Architecture::Direct => RGBColor(120, 120, 120),
        Architecture::I => RGBColor(214, 39, 40),
        Architecture::II => RGBColor(31, 119, 180),
        Architecture::III => RGBColor(44, 160, 44),
        Architecture::Final => RGBColor(148, 103, 189),
    }
}

fn with_svg(
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<()>,
) -> Result<String> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(&root)?;
        root.present().map_err(err)?;
    }
    Ok(out)
}

fn max_or(v: impl Iterator<Item = f64>, floor: f64) -> f64 {
    v.fold(floor, f64::max)
}

fn min_or(v: impl Iterator<Item = f64>, ceiling: f64) -> f64 {
    v.fold(ceiling, f64::min)
}

/// The run's start on the trace's clock: the earliest command issue, control tick or packet.
/// 0 for a simulation; a demo run's trace carries its monotonic clock, which started long
/// before.
pub fn run_start_ns(t: &Trace) -> i64 {
    let commands = t.commands.iter().map(|c| c.issue_ns);
    let ticks = t.ticks.iter().map(|k| k.t_ns);
    let packets = t
        .local_to_remote
        .iter()
        .chain(&t.remote_to_local)
        .map(|p| p.send_ns);
    commands.chain(ticks).chain(packets).min().unwrap_or(0)
}

/// Seconds since the run's start of `t`.
fn since_start(t: &Trace) -> impl Fn(i64) -> f64 + use<> {
    let t0 = run_start_ns(t);
    move |ns| ns_to_s(ns - t0)
}

/// Virtual (dashed) and real (solid) paths over the real map, with the supervisor's cells.
pub fn paths(scenario: &Scenario, traces: &[(Architecture, &Trace)]) -> Result<String> {
    let map = &scenario.real_map;
    let (w, h) = (map.width_cm(), map.height_cm());
    let px_w = 1000u32;
    let px_h = ((px_w as f64 - 70.0) * h / w + 110.0) as u32;
    with_svg(px_w, px_h, |root| {
        let title = if traces.len() == 1 {
            format!(
                "{}: architecture {} (solid real, dashed virtual)",
                scenario.file.name, traces[0].0
            )
        } else {
            format!(
                "{}: real robot paths (solid) and virtual robot (dashed)",
                scenario.file.name
            )
        };
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..w, 0.0..h)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("x (cm)")
            .y_desc("y (cm)")
            .light_line_style(WHITE)
            .draw()
            .map_err(err)?;
        let grey = RGBColor(200, 200, 200);
        for r in map.rects() {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(r.x_cm, r.y_cm), (r.x_cm + r.w_cm, r.y_cm + r.h_cm)],
                    grey.filled(),
                )))
                .map_err(err)?;
        }
        for c in map.circles() {
            let pts: Vec<(f64, f64)> = (0..=48)
                .map(|n| {
                    let a = n as f64 / 48.0 * std::f64::consts::TAU;
                    (c.x_cm + c.r_cm * a.cos(), c.y_cm + c.r_cm * a.sin())
                })
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(pts, grey.filled())))
                .map_err(err)?;
        }
        for s in map.segments() {
            chart
                .draw_series(LineSeries::new(
                    [(s.x1_cm, s.y1_cm), (s.x2_cm, s.y2_cm)],
                    BLACK.stroke_width(2),
                ))
                .map_err(err)?;
        }
        // Obstacles the operator's map knows: outlined.
        for r in scenario.virtual_map.rects() {
            let pts = [
                (r.x_cm, r.y_cm),
                (r.x_cm + r.w_cm, r.y_cm),
                (r.x_cm + r.w_cm, r.y_cm + r.h_cm),
                (r.x_cm, r.y_cm + r.h_cm),
                (r.x_cm, r.y_cm),
            ];
            chart
                .draw_series(LineSeries::new(pts, BLACK.stroke_width(1)))
                .map_err(err)?;
        }
        let orange = RGBColor(255, 127, 14);
        for (_, t) in traces {
            chart
                .draw_series(t.cells_hit.iter().map(|&(p, q)| {
                    Rectangle::new(
                        [(p as f64, q as f64), (p as f64 + 1.0, q as f64 + 1.0)],
                        orange.filled(),
                    )
                }))
                .map_err(err)?;
        }
        for (arch, t) in traces {
            let color = arch_color(*arch);
            chart
                .draw_series(LineSeries::new(
                    t.ticks.iter().map(|k| (k.pose.x, k.pose.y)),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(format!("{arch} real"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
            let virt: Vec<(f64, f64)> = t
                .commands
                .iter()
                .map(|c| (c.virtual_pose.x, c.virtual_pose.y))
                .collect();
            chart
                .draw_series(DashedLineSeries::new(virt, 4, 3, color.stroke_width(1)))
                .map_err(err)?;
        }
        if let Some((_, t)) = traces.first() {
            chart
                .draw_series(
                    t.goals
                        .iter()
                        .map(|&(x, y)| Cross::new((x, y), 6, BLACK.stroke_width(2))),
                )
                .map_err(err)?;
        }
        if traces.iter().any(|(_, t)| !t.cells_hit.is_empty()) {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(-10.0, -10.0), (-9.0, -9.0)],
                    orange.filled(),
                )))
                .map_err(err)?
                .label("supervisor cells")
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 4), (x + 8, y + 4)], orange.filled())
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// Time difference t_remote_start(k) − kT over the issue time.
pub fn time_difference(traces: &[(Architecture, Trace)]) -> Result<String> {
    let series: Vec<(Architecture, Vec<(f64, f64)>)> = traces
        .iter()
        .map(|(a, t)| {
            let s = since_start(t);
            let pts = t
                .commands
                .iter()
                .filter_map(|c| Some((s(c.issue_ns), ns_to_s(c.start_ns? - c.issue_ns))))
                .collect();
            (*a, pts)
        })
        .collect();
    let x_max = max_or(series.iter().flat_map(|(_, p)| p.iter().map(|q| q.0)), 1.0);
    let y_max = max_or(series.iter().flat_map(|(_, p)| p.iter().map(|q| q.1)), 0.5) * 1.1;
    let y_min = min_or(series.iter().flat_map(|(_, p)| p.iter().map(|q| q.1)), 0.0) * 1.1;
    with_svg(900, 450, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "time difference between the virtual and the real robot",
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..x_max, y_min..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("command issue time kT since the run's start (s)")
            .y_desc("start at robot − kT (s)")
            .draw()
            .map_err(err)?;
        for (a, pts) in series.into_iter().filter(|(_, p)| !p.is_empty()) {
            let c = arch_color(a);
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(err)?
                .label(a.name())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// Command number over time at the local site (issue) and at the robot (start), Fig. 4.39.
pub fn command_number(traces: &[(Architecture, Trace)]) -> Result<String> {
    let issued: Vec<(f64, f64)> = traces.first().map_or_else(Vec::new, |(_, t)| {
        let s = since_start(t);
        t.commands
            .iter()
            .map(|c| (s(c.issue_ns), c.k as f64))
            .collect()
    });
    let started: Vec<(Architecture, Vec<(f64, f64)>)> = traces
        .iter()
        .map(|(a, t)| {
            let s = since_start(t);
            let pts = t
                .commands
                .iter()
                .filter_map(|r| Some((s(r.start_ns?), r.k as f64)))
                .collect();
            (*a, pts)
        })
        .collect();
    let all = || {
        issued
            .iter()
            .chain(started.iter().flat_map(|(_, p)| p.iter()))
    };
    let x_max = max_or(all().map(|p| p.0), 1.0);
    let y_max = max_or(all().map(|p| p.1), 1.0) + 1.0;
    with_svg(900, 500, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "command number at the local site and at the robot (Fig. 4.39)",
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..x_max, 0.0..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("time since the run's start (s)")
            .y_desc("command number")
            .draw()
            .map_err(err)?;
        if !issued.is_empty() {
            chart
                .draw_series(LineSeries::new(
                    issued.iter().copied(),
                    BLACK.stroke_width(2),
                ))
                .map_err(err)?
                .label("local site (issued)")
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(2))
                });
        }
        for (a, pts) in started.iter().filter(|(_, p)| !p.is_empty()) {
            let c = arch_color(*a);
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(1)))
                .map_err(err)?
                .label(format!("robot, {a}"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// One-way delay of every packet in each direction over its send time, Fig. 4.40.
///
/// A direction whose arrivals the trace does not know (a demo run's operator sees when the
/// robot started a command, not when it arrived) has no curve and no legend entry.
pub fn delays(t: &Trace) -> Result<String> {
    let s = since_start(t);
    let pts = |list: &[teleop::sim::PacketRecord]| -> Vec<(f64, f64)> {
        list.iter()
            .filter_map(|p| Some((s(p.send_ns), ns_to_s(p.arrival_ns? - p.send_ns) * 1e3)))
            .collect()
    };
    let lr = pts(&t.local_to_remote);
    let rl = pts(&t.remote_to_local);
    let x_max = max_or(lr.iter().chain(&rl).map(|p| p.0), 1.0);
    let y_max = max_or(lr.iter().chain(&rl).map(|p| p.1), 10.0) * 1.1;
    with_svg(900, 450, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("one-way delay per packet (Fig. 4.40)", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..x_max, 0.0..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("send time since the run's start (s)")
            .y_desc("delay (ms)")
            .draw()
            .map_err(err)?;
        let red = RGBColor(214, 39, 40);
        let blue = RGBColor(31, 119, 180);
        for (pts, name, color) in [(lr, "local → remote", red), (rl, "remote → local", blue)] {
            if pts.is_empty() {
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(1)))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// The speed command as sent (steps at kT) and as each architecture's robot executed it
/// (the command active at each tick), Fig. 4.15.
pub fn signal(traces: &[(Architecture, Trace)]) -> Result<String> {
    let Some((_, first)) = traces.first() else {
        return with_svg(10, 10, |_| Ok(()));
    };
    let s0 = since_start(first);
    let sent: Vec<(f64, f64)> = first
        .commands
        .iter()
        .flat_map(|c| {
            let t = s0(c.issue_ns);
            [
                (t, c.twist.v),
                (t + ns_to_s(first.local_period_ns), c.twist.v),
            ]
        })
        .collect();
    let x_max = max_or(
        traces
            .iter()
            .flat_map(|(_, t)| t.ticks.last().map(|k| since_start(t)(k.t_ns))),
        1.0,
    );
    let y_max = max_or(first.commands.iter().map(|c| c.twist.v), 1.0) * 1.15;
    let y_min = first.commands.iter().map(|c| c.twist.v).fold(0.0, f64::min) * 1.15;
    with_svg(900, 450, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "speed command: sent, and as executed at the robot (Fig. 4.15)",
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..x_max, y_min..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("time since the run's start (s)")
            .y_desc("v command (cm/s)")
            .draw()
            .map_err(err)?;
        if !sent.is_empty() {
            chart
                .draw_series(LineSeries::new(sent, BLACK.stroke_width(2)))
                .map_err(err)?
                .label("sent by the operator")
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(2))
                });
        }
        for (a, t) in traces.iter().filter(|(_, t)| !t.ticks.is_empty()) {
            let c = arch_color(*a);
            let s = since_start(t);
            let pts: Vec<(f64, f64)> = t
                .ticks
                .iter()
                .map(|k| {
                    (
                        s(k.t_ns),
                        k.active
                            .and_then(|i| t.commands.get(i as usize))
                            .map_or(0.0, |r| r.twist.v),
                    )
                })
                .collect();
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(1)))
                .map_err(err)?
                .label(format!("executed, {a}"))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario_io::load_scenario;
    use std::path::Path;

    fn thesis_sim_trace(arch: Architecture) -> Trace {
        let sc = load_scenario(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/thesis-sim.toml"),
        )
        .unwrap();
        teleop::sim::run(&sc, arch, sc.file.seed)
    }

    /// The trace as a demo run records it: every stamp on a monotonic clock that read 213 s at
    /// the start.
    fn on_a_clock_at(t: &Trace, offset_ns: i64) -> Trace {
        let mut t = t.clone();
        for c in &mut t.commands {
            c.issue_ns += offset_ns;
            c.arrival_ns = c.arrival_ns.map(|a| a + offset_ns);
            c.emit_ns = c.emit_ns.map(|a| a + offset_ns);
            c.start_ns = c.start_ns.map(|a| a + offset_ns);
        }
        for k in &mut t.ticks {
            k.t_ns += offset_ns;
        }
        for p in t.local_to_remote.iter_mut().chain(&mut t.remote_to_local) {
            p.send_ns += offset_ns;
            p.arrival_ns = p.arrival_ns.map(|a| a + offset_ns);
        }
        t
    }

    /// The x coordinates (pixels) of every polyline in an SVG: where the curves are drawn.
    fn polyline_xs(svg: &str) -> Vec<f64> {
        svg.split("<polyline")
            .skip(1)
            .filter_map(|el| el.split("points=\"").nth(1)?.split('"').next())
            .flat_map(|pts| {
                pts.split_whitespace()
                    .filter_map(|p| p.split(',').next()?.parse().ok())
            })
            .collect()
    }

    /// Issue 14, finding 14: a demo run's stamps start at ~213 s of its clock; the time axes
    /// start at the run's start, so the plots of that run equal those of the same run on a
    /// clock that started at 0, and the curves use the plot's width.
    #[test]
    fn time_axes_start_at_the_run_start_whatever_the_clock() {
        let sim = thesis_sim_trace(Architecture::III);
        let demo = on_a_clock_at(&sim, 213_000_000_000);
        assert_eq!(run_start_ns(&sim), 0);
        assert_eq!(run_start_ns(&demo), 213_000_000_000);
        let one = |t: &Trace| vec![(Architecture::III, t.clone())];
        assert_eq!(
            time_difference(&one(&demo)).unwrap(),
            time_difference(&one(&sim)).unwrap()
        );
        assert_eq!(
            command_number(&one(&demo)).unwrap(),
            command_number(&one(&sim)).unwrap()
        );
        assert_eq!(signal(&one(&demo)).unwrap(), signal(&one(&sim)).unwrap());
        let svg = delays(&demo).unwrap();
        assert_eq!(svg, delays(&sim).unwrap());
        // The curves span the plot (900 px wide, axes from about 60 px): not the right eighth.
        let xs = polyline_xs(&svg);
        let (lo, hi) = (
            min_or(xs.iter().copied(), f64::MAX),
            max_or(xs.iter().copied(), 0.0),
        );
        assert!(lo < 120.0 && hi > 800.0, "curves span {lo}..{hi} px");
    }

    /// Issue 14, finding 14: the legend names only curves that are drawn. A demo run's trace
    /// has no uplink arrivals (the operator cannot see them), so `delays.svg` shows and names
    /// the downlink only.
    #[test]
    fn delays_legend_names_only_the_directions_drawn() {
        // A curve and its legend mark are each a polyline in the direction's colour.
        let lines_in = |svg: &str, rgb: &str| {
            let stroke = format!("stroke=\"{rgb}\"");
            svg.split("<polyline")
                .skip(1)
                .filter(|el| el.split('>').next().unwrap_or("").contains(&stroke))
                .count()
        };
        let (red, blue) = ("#D62728", "#1F77B4");
        let mut t = thesis_sim_trace(Architecture::II);
        let both = delays(&t).unwrap();
        assert!(both.contains("local → remote") && both.contains("remote → local"));
        assert_eq!((lines_in(&both, red), lines_in(&both, blue)), (2, 2));
        for p in &mut t.local_to_remote {
            p.arrival_ns = None;
        }
        let down = delays(&t).unwrap();
        assert!(
            !down.contains("local → remote"),
            "names a curve it does not draw"
        );
        assert!(down.contains("remote → local"));
        assert_eq!((lines_in(&down, red), lines_in(&down, blue)), (0, 2));
    }
}
