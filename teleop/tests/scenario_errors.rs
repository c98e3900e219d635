//! Bad scenario and map files are refused with a message that names the file, the field and
//! the allowed range.

mod common;

use teleop::scenario::Scenario;

const MAP: &str = "width-cm = 312.0\nheight-cm = 153.0\n";

fn base() -> String {
    std::fs::read_to_string(common::repo_root().join("scenarios/thesis-sim.toml"))
        .expect("thesis-sim.toml is readable")
}

fn load(text: &str, map: &str) -> Result<Scenario, String> {
    let mut loader = |p: &str| {
        if p.ends_with(".toml") {
            Ok(map.to_string())
        } else {
            Err(format!("no such file: {p}"))
        }
    };
    Scenario::from_toml_str("scenarios/broken.toml", text, &mut loader).map_err(|e| e.to_string())
}

#[test]
fn shipped_scenarios_all_load() {
    for name in ["thesis-sim", "thesis-exp", "unknown-obstacle", "sine"] {
        common::load(name);
    }
}

#[test]
fn unknown_key_is_named_with_the_file() {
    let text = base().replace(
        "[local]\nperiod-s = 0.4",
        "[local]\nperiod-s = 0.4\nperoid-s = 0.4",
    );
    let e = load(&text, MAP).unwrap_err();
    assert!(e.starts_with("scenarios/broken.toml"), "{e}");
    assert!(e.contains("peroid-s"), "{e}");
}

#[test]
fn missing_field_is_named() {
    let text = base().replace("duration-s = 40.0\n", "");
    let e = load(&text, MAP).unwrap_err();
    assert!(
        e.contains("scenarios/broken.toml") && e.contains("duration-s"),
        "{e}"
    );
}

#[test]
fn out_of_range_values_name_field_and_range() {
    let text = base()
        .replace("k-e = 0.2", "k-e = 1.5")
        .replace("processing-time-s = 0.05", "processing-time-s = 0.9");
    let e = load(&text, MAP).unwrap_err();
    assert!(e.contains("scenarios/broken.toml"), "{e}");
    assert!(
        e.contains("local.estimator.k-e = 1.5: must be between 0 and 1"),
        "{e}"
    );
    assert!(e.contains("remote.filter.processing-time-s = 0.9"), "{e}");
}

#[test]
fn bad_delay_model_names_the_link_field() {
    let text = base().replacen("peak-ms = 1400.0", "peak-ms = -5.0", 1);
    let e = load(&text, MAP).unwrap_err();
    assert!(
        e.contains("link.local-to-remote.bursts[0].peak-ms = -5"),
        "{e}"
    );
}

#[test]
fn bad_map_names_the_map_file_and_field() {
    let e = load(&base(), "width-cm = -3.0\nheight-cm = 153.0\n").unwrap_err();
    assert!(e.contains("../maps/thesis-sim.toml"), "{e}");
    assert!(e.contains("width-cm = -3"), "{e}");
}

#[test]
fn missing_map_file_is_reported() {
    let text = base().replace("../maps/thesis-sim.toml", "../maps/nowhere.csv");
    let e = load(&text, MAP).unwrap_err();
    assert!(
        e.contains("../maps/nowhere.csv") && e.contains("no such file"),
        "{e}"
    );
}

#[test]
fn start_inside_an_obstacle_is_refused() {
    let map = "width-cm = 312.0\nheight-cm = 153.0\n[[rect]]\nx-cm = 20.0\ny-cm = 30.0\nw-cm = 20.0\nh-cm = 20.0\n";
    let e = load(&base(), map).unwrap_err();
    assert!(e.contains("start") && e.contains("free posture"), "{e}");
}

#[test]
fn trace_file_delay_model_is_loaded_through_the_loader() {
    let text = base().replacen(
        "model = { kind = \"profile\", profile = \"same-domain\" }\nbursts = [{ start-s = 10.0, end-s = 20.0, peak-ms = 1400.0, shape = \"sawtooth\", count = 2 }]",
        "model = { kind = \"trace-file\", path = \"traces/lr.csv\" }",
        1,
    );
    let mut loader = |p: &str| match p {
        "traces/lr.csv" => Ok("t_s,delay_ms\n0.0,100\n10.0,900\n".to_string()),
        _ => Ok(MAP.to_string()),
    };
    let sc = Scenario::from_toml_str("s.toml", &text, &mut loader).unwrap();
    let trace = teleop::sim::run(&sc, teleop::sim::Architecture::II, 1);
    let first = trace.local_to_remote[0];
    assert_eq!(first.arrival_ns.unwrap() - first.send_ns, 100_000_000);
    let mut bad = |p: &str| match p {
        "traces/lr.csv" => Ok("t_s,delay_ms\n0.0,100\n-1.0,900\n".to_string()),
        _ => Ok(MAP.to_string()),
    };
    let e = Scenario::from_toml_str("s.toml", &text, &mut bad)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("traces/lr.csv") && e.contains("line 3"),
        "{e}"
    );
}
