//! The thesis's claims on the shipped scenarios, as assertions on the simulation's metrics
//! (spec §7.4, §8.1, §15; the foundation issue's acceptance list).

mod common;

use teleop::sim::{Architecture, Metrics, Trace, run};
use teleop::time::ns_to_s;

fn metrics(name: &str, arch: Architecture) -> (Metrics, Trace) {
    let sc = common::load(name);
    let trace = run(&sc, arch, sc.file.seed);
    (Metrics::from_trace(arch.name(), &trace), trace)
}

/// §7.4 / P10 on the simulated link: architecture II emits command k at
/// kT + T + max_{m≤k} d_m exactly, and the robot starts it at the next control tick.
#[test]
fn thesis_sim_architecture_ii_time_difference_is_running_max_delay_plus_t() {
    let (m, trace) = metrics("thesis-sim", Architecture::II);
    let t = trace.local_period_ns;
    let mut running = i64::MIN;
    let mut max_delay = 0i64;
    for c in &trace.commands {
        let a = c.arrival_ns.expect("lossless link");
        running = running.max(a - c.issue_ns);
        max_delay = max_delay.max(a - c.issue_ns);
        assert_eq!(
            c.emit_ns.unwrap() - c.issue_ns,
            running + t,
            "command {}",
            c.k
        );
        let start = c.start_ns.unwrap();
        assert!(
            (0..trace.remote_period_ns).contains(&(start - c.emit_ns.unwrap())),
            "command {} starts at the next tick",
            c.k
        );
    }
    // The burst's peak stays as a permanent time difference.
    assert!(
        max_delay > 1_000_000_000,
        "the burst delays commands by more than 1 s"
    );
    assert!((m.time_diff_final_s - ns_to_s(max_delay + t)).abs() < ns_to_s(trace.remote_period_ns));
}

/// Architecture III releases the backlog faster (T_p < T) and recovers the time difference.
#[test]
fn thesis_sim_architecture_iii_recovers_the_time_difference() {
    let (ii, _) = metrics("thesis-sim", Architecture::II);
    let (iii, _) = metrics("thesis-sim", Architecture::III);
    assert!(
        iii.time_diff_final_s < ii.time_diff_final_s - 0.5,
        "III {} vs II {}",
        iii.time_diff_final_s,
        ii.time_diff_final_s
    );
    assert!(iii.time_diff_max_s > 1.0, "III still felt the burst");
    assert!(iii.time_diff_final_s < 0.6);
}

/// The final architecture's path error RMS is at most 1/5 of architecture I's.
#[test]
fn thesis_sim_final_path_error_is_at_most_a_fifth_of_architecture_i() {
    let (i, _) = metrics("thesis-sim", Architecture::I);
    let (fin, _) = metrics("thesis-sim", Architecture::Final);
    assert!(
        fin.path_error_rms_cm * 5.0 <= i.path_error_rms_cm,
        "final {} vs I {}",
        fin.path_error_rms_cm,
        i.path_error_rms_cm
    );
    assert_eq!(fin.collisions, 0);
    assert_eq!(fin.commands_executed, fin.commands_issued);
}

/// The ordering the thesis reports: each architecture improves the geometry of the previous.
#[test]
fn thesis_sim_architectures_order_by_path_error() {
    let rms: Vec<f64> = Architecture::ALL
        .iter()
        .map(|&a| metrics("thesis-sim", a).0.path_error_rms_cm)
        .collect();
    for w in rms.windows(2) {
        assert!(
            w[1] < w[0],
            "path error RMS should fall direct > I > II > III > final: {rms:?}"
        );
    }
}

/// The map has no unmodelled obstacle, so the supervisor creates no cell (P18 at scale).
#[test]
fn thesis_sim_final_supervisor_creates_no_cell_without_unmodelled_obstacles() {
    let (m, _) = metrics("thesis-sim", Architecture::Final);
    assert_eq!(m.cells_hit, 0);
}

/// The final architecture finds the unknown box, never touches it, and reaches every goal;
/// without the supervisor and the obstacle guard the robot runs into it.
#[test]
fn unknown_obstacle_final_has_no_collision_and_reaches_the_goal() {
    let (fin, trace) = metrics("unknown-obstacle", Architecture::Final);
    assert_eq!(fin.collisions, 0);
    assert_eq!(fin.goal_reached, Some(true));
    assert!(fin.cells_hit > 0, "the box was detected");
    // Hit points lie on the beam axis (4.16) while the echo may come from anywhere in the 25°
    // beam, so cells smear sideways by up to d·sin(12.5°): all within 10 cm of the box
    // (x 145–167, y 55–95), most within 3 cm.
    let distance_to_box = |p: i32, q: i32| {
        let (x, y) = (p as f64 + 0.5, q as f64 + 0.5);
        let dx = (145.0 - x).max(x - 167.0).max(0.0);
        let dy = (55.0 - y).max(y - 95.0).max(0.0);
        dx.hypot(dy)
    };
    let near = trace
        .cells_hit
        .iter()
        .filter(|&&(p, q)| distance_to_box(p, q) <= 3.0)
        .count();
    for &(p, q) in &trace.cells_hit {
        assert!(
            distance_to_box(p, q) <= 10.0,
            "cell ({p}, {q}) is not near the box: {:?}",
            trace.cells_hit
        );
    }
    assert!(
        near * 10 >= trace.cells_hit.len() * 7,
        "{near} of {} cells within 3 cm of the box",
        trace.cells_hit.len()
    );
    for arch in [Architecture::I, Architecture::II, Architecture::III] {
        let (m, _) = metrics("unknown-obstacle", arch);
        assert!(m.collisions > 0, "{arch} should hit the box it cannot see");
    }
}

/// Sine experiment: the Command Filter restores the sample durations that the bursty link
/// distorts (spec §4).
#[test]
fn sine_command_filter_removes_duration_distortion() {
    let (i, _) = metrics("sine", Architecture::I);
    let (ii, _) = metrics("sine", Architecture::II);
    assert!(
        ii.duration_error_rms_s * 2.0 < i.duration_error_rms_s,
        "II {} vs I {}",
        ii.duration_error_rms_s,
        i.duration_error_rms_s
    );
}

/// Determinism: the same scenario and seed give the same trace bit for bit; another seed does
/// not.
#[test]
fn same_seed_same_trace_hash() {
    for name in ["thesis-sim", "unknown-obstacle", "thesis-exp"] {
        let sc = common::load(name);
        for arch in Architecture::ALL {
            let a = run(&sc, arch, 11).hash();
            let b = run(&sc, arch, 11).hash();
            assert_eq!(a, b, "{name} {arch}: seed 11 must reproduce");
            let c = run(&sc, arch, 12).hash();
            assert_ne!(a, c, "{name} {arch}: another seed must change the delays");
        }
    }
}

/// The §8.6 options act on the same delays (architecture III): progressive release and the
/// speed feed-forward reduce the speed ripple, curvature feed-forward reduces the lateral error.
#[test]
fn thesis_sim_path_follower_options_show_their_effect() {
    let sc = common::load("thesis-sim");
    let rows: Vec<(&str, Metrics)> = teleop::sim::path_follower_variants(&sc)
        .into_iter()
        .map(|(name, s)| {
            (
                name,
                Metrics::from_trace(name, &run(&s, Architecture::III, s.file.seed)),
            )
        })
        .collect();
    let get = |n: &str| &rows.iter().find(|(name, _)| *name == n).unwrap().1;
    let thesis = get("thesis law");
    assert!(get("progressive release").speed_ripple_cm_s < thesis.speed_ripple_cm_s);
    assert!(get("speed feed-forward").speed_ripple_cm_s < thesis.speed_ripple_cm_s);
    assert!(get("curvature feed-forward").lateral_error_rms_cm < thesis.lateral_error_rms_cm);
    for (name, m) in &rows {
        assert_eq!(m.collisions, 0, "{name}");
    }
}

/// The soak scenario's waypoint operator laps the map for as long as the issue window lasts:
/// in two minutes the final architecture drives well over one lap of its five goals on the
/// lossy link without touching anything, and the supervisor creates no cell (the maps agree).
#[test]
fn soak_waypoint_laps_keep_the_robot_driving_without_collision() {
    let mut sc = common::load("soak");
    sc.file.duration_s = 120.0;
    sc.file.drain_s = 5.0;
    let trace = run(&sc, Architecture::Final, sc.file.seed);
    let m = Metrics::from_trace("final", &trace);
    // The goal list is driven `laps` = 100 times.
    assert_eq!(trace.goals.len(), 500);
    assert_eq!(trace.goals[5], trace.goals[0]);
    assert!(
        trace.goals_reached >= 7,
        "{} goals reached in 120 s",
        trace.goals_reached
    );
    assert_eq!(m.goal_reached, Some(false), "the laps outlast the window");
    assert_eq!(m.collisions, 0);
    assert!(trace.cells_hit.is_empty(), "{:?}", trace.cells_hit);
    assert!(m.commands_issued >= 290, "{} commands", m.commands_issued);
}

/// Issue 14, finding 10: a queue build-up on the uplink (a sawtooth to 20 s between 2 and 12 s,
/// delivered in order) holds every command sent in the 20 s after the drop behind the peak
/// packet, so about 50 commands arrive at the remote site in one tick. Every one of them is
/// started and fed back, in every architecture, including the last one, which the robot drives.
#[test]
fn a_long_cut_delivering_dozens_of_commands_at_once_starts_and_reports_each() {
    use teleop::delay::{BurstShape, BurstSpec, LinkSpec};
    let mut sc = common::load("thesis-sim");
    sc.file.duration_s = 40.0;
    sc.file.link.local_to_remote = LinkSpec {
        bursts: vec![BurstSpec {
            start_s: 2.0,
            end_s: 12.0,
            peak_ms: 20_000.0,
            shape: BurstShape::Sawtooth,
            count: 1,
        }],
        ..LinkSpec::ideal()
    };
    sc.file.link.remote_to_local = LinkSpec::ideal();
    for arch in [Architecture::Direct, Architecture::I] {
        let trace = run(&sc, arch, sc.file.seed);
        // Arrivals per control tick: the largest bunch is far above the old bound of 32.
        let mut per_tick = std::collections::BTreeMap::<i64, u32>::new();
        for c in &trace.commands {
            let a = c.arrival_ns.expect("lossless link");
            *per_tick.entry(a / trace.remote_period_ns).or_default() += 1;
        }
        let bunch = per_tick.values().copied().max().unwrap();
        assert!(bunch > 40, "{arch:?}: largest bunch {bunch}");
        for c in &trace.commands {
            assert!(
                c.start_ns.is_some(),
                "{arch:?}: command {} never started",
                c.k
            );
        }
        // One feedback per started command, each index once (no resync in this run).
        assert_eq!(trace.resyncs, 0, "{arch:?}");
        let mut fed_back: Vec<u32> = trace.remote_to_local.iter().map(|p| p.index).collect();
        fed_back.sort_unstable();
        let issued: Vec<u32> = trace.commands.iter().map(|c| c.k).collect();
        assert_eq!(fed_back, issued, "{arch:?}");
    }
}

/// thesis-sim with one command script, an ideal link and `real` as the real environment.
fn scripted(v_cm_s: f64, periods: u32, real: teleop::env::Map) -> teleop::scenario::Scenario {
    use teleop::delay::LinkSpec;
    use teleop::operator::ScriptSegment;
    use teleop::scenario::OperatorSpec;
    let mut sc = common::load("thesis-sim");
    sc.file.operator = OperatorSpec::Script {
        segments: vec![
            ScriptSegment {
                v_cm_s,
                omega_rad_s: 0.0,
                periods,
            },
            ScriptSegment {
                v_cm_s: 0.0,
                omega_rad_s: 0.0,
                periods: 3,
            },
        ],
    };
    sc.file.link.local_to_remote = LinkSpec::ideal();
    sc.file.link.remote_to_local = LinkSpec::ideal();
    assert!(sc.file.validate().is_empty(), "{}", sc.file.validate());
    sc.virtual_map = real.clone();
    sc.real_map = real;
    sc
}

/// Issue 14, finding 11: at 400 cm/s the robot moves 20 cm per 50 ms tick, more than twice its
/// 7.5 cm body. A thin wall across the map between two tick poses stops it: the collision is
/// counted, the robot never gets past the wall, and the clearance reported is 0.
#[test]
fn a_fast_robot_never_passes_through_a_thin_wall() {
    use teleop::env::Map;
    let wall_x = 161.0;
    let real = Map::builder(312.0, 153.0)
        .segment(wall_x, 1.0, wall_x, 152.0)
        .build()
        .unwrap();
    let mut sc = scripted(400.0, 5, real);
    sc.file.remote.robot.v_max_cm_s = 400.0;
    sc.file.remote.robot.a_max_cm_s2 = 10_000.0;
    assert!(sc.file.validate().is_empty(), "{}", sc.file.validate());
    for arch in [Architecture::Direct, Architecture::I, Architecture::II] {
        let trace = run(&sc, arch, sc.file.seed);
        let body = sc.file.remote.robot.body_cm;
        let furthest = trace
            .ticks
            .iter()
            .map(|t| t.pose.x)
            .fold(f64::MIN, f64::max);
        assert!(
            furthest + body / 2.0 < wall_x,
            "{arch:?}: got to x = {furthest}"
        );
        assert!(trace.collisions >= 1, "{arch:?}");
        assert_eq!(trace.min_clearance_cm, 0.0, "{arch:?}");
    }
}

/// Issue 14, finding 11: a collision at an ordinary speed puts the robot back to where it was,
/// and the clearance must be measured before that: a run with a collision has clearance 0.
#[test]
fn a_run_with_a_collision_reports_zero_clearance() {
    use teleop::env::Map;
    let mut sc = scripted(20.0, 60, Map::empty(312.0, 153.0).unwrap());
    sc.file.duration_s = 30.0;
    let trace = run(&sc, Architecture::Direct, sc.file.seed);
    assert!(
        trace.collisions >= 1,
        "drove 20 cm/s × 24 s into the east wall"
    );
    assert_eq!(trace.min_clearance_cm, 0.0);
}
