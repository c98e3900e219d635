//! `yonder demo` over real processes and sockets reproduces the deterministic simulation of the
//! same scenario: the same ordering of architectures, and metrics within the tolerance the
//! README states (path error RMS within 1.5 cm + 10 %, time differences within 0.25 s). The
//! machine's scheduling moves each command's start a little from the simulation's; how much is
//! measured per command (the demo's and the simulation's CSV), and a command that starts Δ
//! earlier or later than the others puts the robot at most v_max · Δ elsewhere on its path, so
//! the path error tolerance grows by v_max times the RMS of those shifts (around their median):
//! a busy machine widens the bound by what it did to this run, not by a guess.

#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// Table 4.4's speed limit, which thesis-sim's robot runs (cm/s).
const V_MAX_CM_S: f64 = 30.0;

/// `k → time_diff_s` (start at the robot − issue) of every started command in a
/// `{arch}-commands.csv`.
fn time_diffs(csv: &Path) -> BTreeMap<u64, f64> {
    let text = std::fs::read_to_string(csv).unwrap_or_else(|e| panic!("{}: {e}", csv.display()));
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let (k, diff) = (col("k"), col("time_diff_s"));
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f[k].parse().ok()?, f[diff].parse().ok()?))
        })
        .collect()
}

#[test]
fn demo_reproduces_the_simulation_ordering_and_metrics() {
    let out = TempDir::new("demo");
    let (status, stdout, stderr) = run_yonder(
        &[
            "demo",
            repo("scenarios/thesis-sim.toml").to_str().unwrap(),
            "--arch",
            "I,II,final",
            "--json",
            "--out",
            out.0.to_str().unwrap(),
        ],
        Duration::from_secs(300),
    );
    assert!(status.success(), "demo failed:\n{stderr}");
    let sim_out = TempDir::new("demo-sim");
    let (status, _, stderr_sim) = run_yonder(
        &[
            "experiment",
            repo("scenarios/thesis-sim.toml").to_str().unwrap(),
            "--arch",
            "I,II,final",
            "--out",
            sim_out.0.to_str().unwrap(),
        ],
        Duration::from_secs(300),
    );
    assert!(status.success(), "experiment failed:\n{stderr_sim}");
    let report: serde_json::Value =
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    let results = report["results"].as_array().unwrap();
    let get = |arch: &str, key: &str, sim: bool| {
        let r = results.iter().find(|r| r["arch"] == arch).unwrap();
        let m = if sim { &r["simulated"] } else { r };
        m[key].as_f64().unwrap()
    };
    for arch in ["I", "II", "final"] {
        let (demo, sim) = (
            get(arch, "path_error_rms_cm", false),
            get(arch, "path_error_rms_cm", true),
        );
        let demo_starts = time_diffs(&out.0.join(arch).join(format!("{arch}-commands.csv")));
        let sim_starts = time_diffs(&sim_out.0.join(format!("{arch}-commands.csv")));
        let shifts: Vec<f64> = demo_starts
            .iter()
            .filter_map(|(k, d)| Some(d - sim_starts.get(k)?))
            .collect();
        assert!(
            shifts.len() * 10 >= demo_starts.len() * 9,
            "{arch}: commands do not match"
        );
        // A shift common to all commands (the phase of the 50 ms tick) moves the whole path in
        // time, not in space: only the deviations from the median shift count.
        let mut sorted = shifts.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let shift_rms_s =
            (shifts.iter().map(|d| (d - median).powi(2)).sum::<f64>() / shifts.len() as f64).sqrt();
        let allowed = 1.5 + 0.1 * sim + V_MAX_CM_S * shift_rms_s;
        println!(
            "{arch}: path error RMS {demo:.2} cm, simulated {sim:.2} cm; start shifts RMS \
             {:.1} ms: allowed ± {allowed:.2} cm",
            shift_rms_s * 1e3
        );
        assert!(
            (demo - sim).abs() <= allowed,
            "{arch}: path error RMS {demo:.2} cm, simulated {sim:.2} cm (allowed ± {allowed:.2})"
        );
        for key in ["time_diff_final_s", "time_diff_max_s"] {
            let (demo, sim) = (get(arch, key, false), get(arch, key, true));
            assert!(
                (demo - sim).abs() <= 0.25,
                "{arch}: {key} {demo:.2} s, simulated {sim:.2} s"
            );
        }
        let (done, issued) = (
            get(arch, "commands_executed", false),
            get(arch, "commands_issued", false),
        );
        assert!(
            done >= 0.95 * issued,
            "{arch}: {done} of {issued} commands executed"
        );
        assert!(
            out.0.join(arch).join("paths.svg").is_file(),
            "{arch}: no plots"
        );
    }
    // The thesis's ordering, over real processes.
    assert!(get("I", "path_error_rms_cm", false) > get("II", "path_error_rms_cm", false));
    assert!(get("II", "path_error_rms_cm", false) > get("final", "path_error_rms_cm", false));
    assert!(get("II", "time_diff_final_s", false) > get("final", "time_diff_final_s", false));
    assert!(get("final", "time_diff_final_s", false) > get("I", "time_diff_final_s", false));
    // Per-topic latency of the stack is part of the report.
    let topics = results[0]["topics"].as_array().unwrap();
    assert!(
        topics
            .iter()
            .any(|t| t["name"] == "vision/pose" && t["latency_ns_p99"].as_u64().unwrap() > 0),
        "{topics:?}"
    );
}
