//! Issue 15's goals on the hard classes shipped in scenarios/ (fast figure eight, tight
//! U-turns, spins in place, straight laps at v_max, constant delay, a corridor with unknown
//! obstacles), as assertions on the deterministic simulation with the scenarios' seeds.

mod common;

use teleop::path::{PathParams, SpeedLaw};
use teleop::sim::{Architecture, Metrics, run};

fn metrics(sc: &teleop::scenario::Scenario, arch: Architecture, seed: u64) -> Metrics {
    Metrics::from_trace(arch.name(), &run(sc, arch, seed))
}

fn named(name: &str, arch: Architecture) -> Metrics {
    let sc = common::load(name);
    metrics(&sc, arch, sc.file.seed)
}

/// The final architecture keeps the geometry: path error RMS ≤ 1/5 of architecture I's on
/// every manoeuvre class, where the thesis's law missed it on the figure eight (5.5 cm against
/// I's 19.2 cm).
#[test]
fn final_path_error_is_at_most_a_fifth_of_architecture_i() {
    for name in ["fast-eight", "u-turns", "spins", "straight-laps"] {
        let i = named(name, Architecture::I).path_error_rms_cm.unwrap();
        let fin = named(name, Architecture::Final);
        let e = fin.path_error_rms_cm.unwrap();
        assert!(e * 5.0 <= i, "{name}: final {e:.2} cm against I {i:.2} cm");
        assert_eq!(fin.collisions, 0, "{name}");
    }
}

/// Where the robot's limits allow a catch-up (commands below v_max, curves it can take
/// faster), the final architecture is less far behind than II at the last moving command. On
/// the figure eight (every command at v_max) and the spins (2π in 1.6 s needs α_max) they do
/// not: there the assertion is only that time scaling is far ahead of the thesis's law.
#[test]
fn final_time_difference_at_the_last_moving_command_is_below_ii() {
    for name in ["u-turns", "straight-laps", "constant-delay", "thesis-sim"] {
        let ii = named(name, Architecture::II)
            .time_diff_last_moving_s
            .unwrap();
        let fin = named(name, Architecture::Final)
            .time_diff_last_moving_s
            .unwrap();
        assert!(fin < ii, "{name}: final {fin:.2} s against II {ii:.2} s");
    }
    for name in ["fast-eight", "spins"] {
        let sc = common::load(name);
        let mut thesis = sc.clone();
        thesis.file.remote.path = PathParams::thesis();
        let best = metrics(&sc, Architecture::Final, sc.file.seed);
        let old = metrics(&thesis, Architecture::Final, sc.file.seed);
        let (b, o) = (
            best.time_diff_last_moving_s.unwrap(),
            old.time_diff_last_moving_s.unwrap(),
        );
        assert!(
            b * 1.5 < o,
            "{name}: time scaling {b:.2} s, thesis law {o:.2} s"
        );
    }
}

/// At constant delay III's steady time difference is the uplink delay, T_p and what braking at
/// the end of the released path costs (v_c/2a at the planned deceleration, 0.29 s at 20 cm/s):
/// at most delay + T_p + 0.2 s on every moving command after the first second (the trailing
/// stop commands have no segment to enter), where the thesis's law adds its 1/K_v = 0.4 s.
#[test]
fn constant_delay_steady_time_difference_is_bounded() {
    let sc = common::load("constant-delay");
    let trace = run(&sc, Architecture::III, sc.file.seed);
    let bound = 0.3 + sc.file.remote.filter.processing_time_s + 0.2;
    let mut n = 0;
    for c in trace
        .commands
        .iter()
        .skip(3)
        .filter(|c| c.twist != teleop::Twist::ZERO)
    {
        let start = c.start_ns.expect("every command runs at constant delay");
        let dt = (start - c.issue_ns) as f64 * 1e-9;
        assert!(
            dt <= bound + 1e-9,
            "command {}: {dt:.3} s > {bound:.3} s",
            c.k
        );
        n += 1;
    }
    assert!(n > 90, "{n} commands");
    assert_eq!(sc.file.remote.path.speed_law, SpeedLaw::TimeScaled);
}

/// The corridor with two boxes the operator's map lacks: over 12 seeds the final architecture
/// reaches the goal in at least 11, never touches a box, and resynchronises a bounded number of
/// times (the thesis-law follower with an operator that stopped at every step: 3 of 12 failed
/// with over 220 resyncs each).
#[test]
fn corridor_final_reaches_the_goal_over_seeds_without_collision() {
    let sc = common::load("corridor");
    let mut reached = 0;
    for seed in 1..=12 {
        let m = metrics(&sc, Architecture::Final, seed);
        assert_eq!(m.collisions, 0, "seed {seed}");
        assert!(m.resyncs <= 5, "seed {seed}: {} resyncs", m.resyncs);
        assert!(m.cells_hit > 0, "seed {seed}: the boxes were detected");
        reached += u32::from(m.goal_reached == Some(true));
    }
    assert!(reached >= 11, "{reached} of 12 seeds reached the goal");
}

/// A link cut is one line of a scenario: `[link] outages` both ways from 12 s for 6 s. Dropped,
/// nothing sent in the window arrives, in either direction; held and delivered, everything
/// arrives, none before the cut ends, and every command still runs.
#[test]
fn link_cut_drops_or_holds_what_is_sent_during_it() {
    use teleop::delay::{OutageDirection, OutageMode};
    let sc = common::load("link-cut");
    for dir in [
        OutageDirection::LocalToRemote,
        OutageDirection::RemoteToLocal,
    ] {
        assert_eq!(sc.file.link.direction(dir).outages.len(), 1, "{dir:?}");
    }
    let (start, end) = (12_000_000_000i64, 18_000_000_000i64);
    let inside = |t: i64| (start..end).contains(&t);
    let trace = run(&sc, Architecture::Final, sc.file.seed);
    for p in trace.local_to_remote.iter().chain(&trace.remote_to_local) {
        assert_eq!(p.arrival_ns.is_none(), inside(p.send_ns), "{p:?}");
    }
    assert!(trace.local_to_remote.iter().any(|p| inside(p.send_ns)));

    let mut held = sc.clone();
    held.file.link.outages[0].mode = OutageMode::HoldAndDeliver;
    let trace = run(&held, Architecture::Final, held.file.seed);
    for p in trace.local_to_remote.iter().chain(&trace.remote_to_local) {
        let a = p.arrival_ns.expect("nothing is lost");
        assert!(!inside(p.send_ns) || a >= end, "{p:?}");
    }
    let m = Metrics::from_trace("final", &trace);
    assert_eq!(m.commands_executed, m.commands_issued);
    assert_eq!(m.collisions, 0);
}
