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
        .replace("processing-time-s = 0.05", "processing-time-s = 90.0");
    let e = load(&text, MAP).unwrap_err();
    assert!(e.contains("scenarios/broken.toml"), "{e}");
    assert!(
        e.contains("local.estimator.k-e = 1.5: must be between 0 and 1"),
        "{e}"
    );
    assert!(
        e.contains("remote.filter.processing-time-s = 90: must be between 0.001 and 60"),
        "{e}"
    );
}

/// T_r <= T_p < T is a rule of architectures III and final only: a T_p that breaks it is
/// refused for them by name, and harmless to the others.
#[test]
fn processing_time_rule_belongs_to_the_architectures_that_use_it() {
    use teleop::sim::Architecture;
    let text = base().replace("processing-time-s = 0.05", "processing-time-s = 0.9");
    let sc = load(&text, MAP).unwrap();
    for arch in [Architecture::Direct, Architecture::I, Architecture::II] {
        assert!(arch.violations(&sc.file).is_empty(), "{arch}");
    }
    for arch in [Architecture::III, Architecture::Final] {
        assert_eq!(
            arch.violations(&sc.file).to_string(),
            format!(
                "remote.filter.processing-time-s = 0.9: architecture {arch} needs T_r <= T_p < T, \
                 i.e. at least remote.robot.period-s = 0.05 and less than local.period-s = 0.4"
            )
        );
    }
}

/// Issue 14, finding 13: a scenario whose T equals T_r was refused for every T_p, although
/// direct, I and II never use T_p. It loads now, runs under those three, and III and final
/// say why no T_p fits.
#[test]
fn local_period_equal_to_the_robot_period_is_accepted_where_t_p_is_unused() {
    use teleop::sim::Architecture;
    let text = base()
        .replace("[local]\nperiod-s = 0.4", "[local]\nperiod-s = 0.05")
        .replace("k-e = 0.2\nperiod-s = 0.4", "k-e = 0.2\nperiod-s = 0.05");
    let sc = load(&text, MAP).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(sc.file.local.period_s, sc.file.remote.robot.period_s);
    for arch in [Architecture::Direct, Architecture::I, Architecture::II] {
        assert!(arch.violations(&sc.file).is_empty(), "{arch}");
        let trace = teleop::sim::run(&sc, arch, 1);
        assert!(
            trace.commands.iter().all(|c| c.start_ns.is_some()),
            "{arch}"
        );
    }
    let e = Architecture::III.violations(&sc.file).to_string();
    assert!(e.ends_with("no T_p fits when T = T_r; run direct, I or II, or make local.period-s a larger multiple of remote.robot.period-s"), "{e}");
}

/// Issue 14, finding 13: a waypoint goal outside the virtual map was accepted silently (the
/// operator could never reach it); it is refused with the map's size.
#[test]
fn goal_outside_the_map_is_refused() {
    let text = std::fs::read_to_string(common::repo_root().join("scenarios/soak.toml")).unwrap();
    let sc_ok = load(&text, MAP);
    assert!(sc_ok.is_ok(), "{sc_ok:?}");
    let goals = match &sc_ok.unwrap().file.operator {
        teleop::scenario::OperatorSpec::Waypoint { goals, .. } => goals.len(),
        other => panic!("soak drives to waypoints: {other:?}"),
    };
    assert!(goals >= 2);
    // Move the first goal beyond the east wall.
    let bad = text.replacen("{ x-cm = 280.0", "{ x-cm = 480.0", 1);
    let e = load(&bad, MAP).unwrap_err();
    assert!(e.contains("operator.goals[0]"), "{e}");
    assert!(
        e.contains(
            "operator.goals[0] = (480, 45): must lie inside the virtual map (0 < x < 312, \
             0 < y < 153 cm)"
        ),
        "{e}"
    );
}

/// Issue 14, finding 12: a map too large for the waypoint operator's planner at its resolution
/// is a validation error with the way out, not a panic when the run starts.
#[test]
fn map_too_large_for_the_planner_is_refused_with_the_resolution_to_use() {
    let text = std::fs::read_to_string(common::repo_root().join("scenarios/soak.toml")).unwrap();
    let big = "width-cm = 4200.0\nheight-cm = 4200.0\n";
    let e = load(&text, big).unwrap_err();
    assert!(
        e.contains(
            "operator.params.planner.resolution-cm = 2: a 4200 × 4200 cm map needs 4410000 \
             planner cells at this resolution, more than 4194304: use resolution-cm = 2.06 or \
             more, or a smaller map"
        ),
        "{e}"
    );
    // The script operator plans nothing: the same map is fine for it.
    assert!(load(&base(), big).is_ok());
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
