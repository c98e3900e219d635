//! The metrics of spec §15, computed from a [`Trace`]: path error matched by command index,
//! time difference, command durations at the robot, delays, collisions and clearance.

use super::trace::Trace;
use crate::kinematics::Twist;
use crate::time::ns_to_s;
use serde::Serialize;

/// One row of the experiment table. Field names are the JSON names of `yonder experiment`.
///
/// A metric over something that never happened (no command executed, no tick on a path) is
/// `None`: `null` in JSON and "-" in the text table ([`fmt_opt`]), never a 0 that reads as a
/// perfect result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub arch: String,
    /// RMS over executed commands of ‖p_e(k) − p_r(k)‖: virtual posture at issue vs real
    /// posture at the start of the same command (cm).
    pub path_error_rms_cm: Option<f64>,
    pub path_error_max_cm: Option<f64>,
    /// t_remote_start(k) − kT of the last executed command (s). When a script ends with stop
    /// commands this is taken at the last of them, so it depends on how many there are; see
    /// [`Metrics::time_diff_last_moving_s`].
    pub time_diff_final_s: Option<f64>,
    /// t_remote_start(k) − kT of the last executed command with a non-zero twist (s): how far
    /// behind the robot was when it last did what the operator asked.
    pub time_diff_last_moving_s: Option<f64>,
    pub time_diff_max_s: Option<f64>,
    pub commands_issued: u32,
    pub commands_executed: u32,
    /// RMS of (d_k − T) over the executed commands, d_k the time between the robot starting
    /// command k and command k + 1: the input distortion of the sine experiment (s). `None`
    /// without two consecutive executed commands.
    pub duration_error_rms_s: Option<f64>,
    pub collisions: u32,
    pub min_clearance_cm: f64,
    /// Waypoint operators: whether every goal was reached. None for scripts.
    pub goal_reached: Option<bool>,
    /// RMS lateral error of the path follower over ticks that follow a path (cm).
    pub lateral_error_rms_cm: Option<f64>,
    /// RMS of (executed v − commanded v of the active command) over ticks with an active
    /// command: the speed ripple of §8.6 (cm/s).
    pub speed_ripple_cm_s: Option<f64>,
    /// Mean and max one-way delay of delivered packets, local→remote and remote→local (s).
    pub delay_lr_mean_s: f64,
    pub delay_lr_max_s: f64,
    pub delay_rl_mean_s: f64,
    pub delay_rl_max_s: f64,
    pub packets_lost: u32,
    /// Supervisor cells ever hit.
    pub cells_hit: u32,
    /// Time the robot spent with its forward speed capped by the obstacle guard (s).
    pub time_speed_limited_s: f64,
    /// Re-synchronisations of the virtual robot to the real one.
    pub resyncs: u32,
    /// Simulated run length (s).
    pub run_s: f64,
}

/// A metric for a table cell: `prec` decimals, or "-" when it is undefined.
pub fn fmt_opt(x: Option<f64>, prec: usize) -> String {
    x.map_or_else(|| "-".to_string(), |x| format!("{x:.prec$}"))
}

/// RMS, `None` over nothing.
fn rms(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut n, mut sum) = (0usize, 0.0);
    for x in xs {
        n += 1;
        sum += x * x;
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
}

/// Maximum, `None` over nothing.
fn max(xs: impl Iterator<Item = f64>) -> Option<f64> {
    xs.reduce(f64::max)
}

fn delay_stats(packets: &[super::trace::PacketRecord]) -> (f64, f64, u32) {
    let mut n = 0usize;
    let (mut sum, mut max, mut lost) = (0.0, 0.0f64, 0u32);
    for p in packets {
        match p.arrival_ns {
            Some(a) => {
                let d = ns_to_s(a - p.send_ns);
                n += 1;
                sum += d;
                max = max.max(d);
            }
            None => lost += 1,
        }
    }
    (if n == 0 { 0.0 } else { sum / n as f64 }, max, lost)
}

impl Metrics {
    pub fn from_trace(arch: &str, trace: &Trace) -> Metrics {
        let executed: Vec<_> = trace
            .commands
            .iter()
            .filter_map(|c| Some((c, c.start_ns?, c.start_pose?)))
            .collect();
        let errors = || executed.iter().map(|(c, _, p)| c.virtual_pose.distance(*p));
        let diffs = || executed.iter().map(|(c, s, _)| ns_to_s(s - c.issue_ns));
        let t_local = ns_to_s(trace.local_period_ns);
        let durations = executed
            .windows(2)
            .filter(|w| w[1].0.k == w[0].0.k + 1)
            .map(|w| ns_to_s(w[1].1 - w[0].1) - t_local);
        let (lr_mean, lr_max, lr_lost) = delay_stats(&trace.local_to_remote);
        let (rl_mean, rl_max, rl_lost) = delay_stats(&trace.remote_to_local);
        let following = trace.ticks.iter().filter(|t| t.active.is_some());
        let period_s = ns_to_s(trace.remote_period_ns);
        Metrics {
            arch: arch.to_string(),
            path_error_rms_cm: rms(errors()),
            path_error_max_cm: max(errors()),
            time_diff_final_s: diffs().next_back(),
            time_diff_last_moving_s: executed
                .iter()
                .rev()
                .find(|(c, _, _)| c.twist != Twist::ZERO)
                .map(|(c, s, _)| ns_to_s(s - c.issue_ns)),
            time_diff_max_s: max(diffs()),
            commands_issued: trace.commands.len() as u32,
            commands_executed: executed.len() as u32,
            duration_error_rms_s: rms(durations),
            collisions: trace.collisions,
            min_clearance_cm: trace.min_clearance_cm,
            goal_reached: (!trace.goals.is_empty())
                .then_some(trace.goals_reached as usize >= trace.goals.len()),
            lateral_error_rms_cm: rms(following.map(|t| t.lateral_error_cm)),
            speed_ripple_cm_s: rms(trace.ticks.iter().filter_map(|t| {
                let k = t.active?;
                let c = trace.commands.get(k as usize)?;
                Some(t.executed.v - c.twist.v)
            })),
            delay_lr_mean_s: lr_mean,
            delay_lr_max_s: lr_max,
            delay_rl_mean_s: rl_mean,
            delay_rl_max_s: rl_max,
            packets_lost: lr_lost + rl_lost,
            cells_hit: trace.cells_hit.len() as u32,
            time_speed_limited_s: trace
                .ticks
                .iter()
                .filter(|t| t.forward_cap_cm_s.is_finite())
                .count() as f64
                * period_s,
            resyncs: trace.resyncs,
            run_s: trace.ticks.last().map_or(0.0, |t| ns_to_s(t.t_ns)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Pose;
    use crate::sim::trace::CommandRecord;

    fn cmd(k: u32, issue_s: f64, start_s: Option<f64>, vx: f64, rx: f64) -> CommandRecord {
        CommandRecord {
            k,
            twist: Twist::new(10.0, 0.0),
            issue_ns: crate::time::s_to_ns(issue_s),
            virtual_pose: Pose::new(vx, 0.0, 0.0),
            arrival_ns: None,
            emit_ns: None,
            start_ns: start_s.map(crate::time::s_to_ns),
            start_pose: start_s.map(|_| Pose::new(rx, 0.0, 0.0)),
        }
    }

    #[test]
    fn path_error_and_time_difference_are_matched_by_command_index() {
        let trace = Trace {
            commands: vec![
                cmd(0, 0.0, Some(0.5), 0.0, 3.0),
                cmd(1, 0.4, Some(1.0), 4.0, 0.0),
                cmd(2, 0.8, None, 8.0, 0.0),
            ],
            local_period_ns: 400_000_000,
            remote_period_ns: 50_000_000,
            ..Trace::default()
        };
        let m = Metrics::from_trace("II", &trace);
        assert_eq!(m.commands_executed, 2);
        assert!((m.path_error_rms_cm.unwrap() - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(m.path_error_max_cm, Some(4.0));
        assert!((m.time_diff_final_s.unwrap() - 0.6).abs() < 1e-12);
        assert!((m.time_diff_max_s.unwrap() - 0.6).abs() < 1e-12);
        // One duration, 0.5 s against T = 0.4 s.
        assert!((m.duration_error_rms_s.unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(m.goal_reached, None);
    }

    #[test]
    fn time_difference_at_the_last_moving_command_ignores_trailing_stops() {
        let stop = |k, issue_s, start_s| CommandRecord {
            twist: Twist::ZERO,
            ..cmd(k, issue_s, Some(start_s), 0.0, 0.0)
        };
        let trace = Trace {
            commands: vec![
                cmd(0, 0.0, Some(0.3), 0.0, 0.0),
                cmd(1, 0.4, Some(0.73), 0.0, 0.0),
                stop(2, 0.8, 1.9),
                stop(3, 1.2, 2.35),
            ],
            local_period_ns: 400_000_000,
            remote_period_ns: 50_000_000,
            ..Trace::default()
        };
        let m = Metrics::from_trace("III", &trace);
        assert!((m.time_diff_last_moving_s.unwrap() - 0.33).abs() < 1e-9);
        assert!((m.time_diff_final_s.unwrap() - 1.15).abs() < 1e-9);
        assert!((m.time_diff_max_s.unwrap() - 1.15).abs() < 1e-9);
    }

    #[test]
    fn nothing_executed_gives_no_number_not_zero() {
        let trace = Trace {
            commands: vec![cmd(0, 0.0, None, 0.0, 0.0)],
            local_period_ns: 400_000_000,
            remote_period_ns: 50_000_000,
            ..Trace::default()
        };
        let m = Metrics::from_trace("III", &trace);
        assert_eq!(m.commands_executed, 0);
        for (name, x) in [
            ("path_error_rms_cm", m.path_error_rms_cm),
            ("path_error_max_cm", m.path_error_max_cm),
            ("time_diff_final_s", m.time_diff_final_s),
            ("time_diff_last_moving_s", m.time_diff_last_moving_s),
            ("time_diff_max_s", m.time_diff_max_s),
            ("duration_error_rms_s", m.duration_error_rms_s),
            ("lateral_error_rms_cm", m.lateral_error_rms_cm),
            ("speed_ripple_cm_s", m.speed_ripple_cm_s),
        ] {
            assert_eq!(x, None, "{name}");
        }
        let json = serde_json::to_value(&m).unwrap();
        assert!(json["path_error_rms_cm"].is_null(), "{json}");
        assert!(json["time_diff_final_s"].is_null(), "{json}");
        assert_eq!(fmt_opt(m.path_error_rms_cm, 2), "-");
        assert_eq!(fmt_opt(Some(0.0), 2), "0.00");
    }
}
