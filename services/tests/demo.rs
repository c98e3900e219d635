//! `yonder demo` over real processes and sockets reproduces the deterministic simulation of the
//! same scenario: the same ordering of architectures, and metrics within the tolerance the
//! README states (path error RMS within 1.5 cm + 10 %, time differences within 0.25 s).

#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use std::time::Duration;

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
        assert!(
            (demo - sim).abs() <= 1.5 + 0.1 * sim,
            "{arch}: path error RMS {demo:.2} cm, simulated {sim:.2} cm"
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
