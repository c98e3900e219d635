//! `plant-sim`: the simulated robot and overhead camera. The robot integrates the wheel
//! commands exactly (J(θ)·H) in the real map, stops its wheels like real motor firmware when no
//! command arrives for `watchdog-periods` control periods, and never passes through an
//! obstacle. The camera publishes `vision/pose` at 30 Hz with ±1 cm noise and frame numbers,
//! the IR sensors `robot/ranges` at 20 Hz; `sim/truth` carries the exact posture for tests.

use super::common::{Service, finish};
use crate::clock::{PeriodicTimer, monotonic_ns};
use crate::health::LoopStats;
use anyhow::Context;
use ipc_types::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rt_config::ServiceKind;
use std::path::Path;
use teleop::env::{Map, RangeSensorParams, scan};
use teleop::scenario::NoiseSpec;
use teleop::time::ns_to_s;
use teleop::{Pose, Twist, WheelSpeeds};

/// The simulated plant without its ports.
#[derive(Debug)]
pub struct PlantCore {
    map: Map,
    sensors: RangeSensorParams,
    noise: NoiseSpec,
    body_cm: f64,
    wheel_separation_cm: f64,
    watchdog_ns: i64,
    pose: Pose,
    twist: Twist,
    last_cmd_ns: Option<i64>,
    last_step_ns: Option<i64>,
    frame: u64,
    rng: Pcg64Mcg,
    /// Wheel-command timeouts that stopped the wheels.
    pub watchdog_stops: u64,
    /// Steps in which the body would have entered an obstacle.
    pub collisions: u64,
}

impl PlantCore {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        map: Map,
        sensors: RangeSensorParams,
        noise: NoiseSpec,
        body_cm: f64,
        wheel_separation_cm: f64,
        watchdog_ns: i64,
        start: Pose,
        seed: u64,
    ) -> Self {
        Self {
            map,
            sensors,
            noise,
            body_cm,
            wheel_separation_cm,
            watchdog_ns,
            pose: start,
            twist: Twist::ZERO,
            last_cmd_ns: None,
            last_step_ns: None,
            frame: 0,
            rng: Pcg64Mcg::seed_from_u64(seed),
            watchdog_stops: 0,
            collisions: 0,
        }
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    pub fn twist(&self) -> Twist {
        self.twist
    }

    /// A wheel command arrived: the motors follow the wheel speeds from now on.
    pub fn on_wheel_cmd(&mut self, c: &WheelCmdV1, now_ns: i64) {
        let wheels = WheelSpeeds {
            left_cm_s: c.left_cm_s,
            right_cm_s: c.right_cm_s,
        };
        let t = wheels.to_twist(self.wheel_separation_cm);
        self.twist = if t.is_finite() { t } else { Twist::ZERO };
        self.last_cmd_ns = Some(now_ns);
    }

    /// Moves the robot to `now_ns`.
    pub fn step(&mut self, now_ns: i64) {
        let Some(last) = self.last_step_ns.replace(now_ns) else {
            return;
        };
        if self.twist != Twist::ZERO
            && self
                .last_cmd_ns
                .is_none_or(|t| now_ns - t > self.watchdog_ns)
        {
            // Motor firmware: no fresh setpoint, wheels off.
            self.twist = Twist::ZERO;
            self.watchdog_stops += 1;
        }
        let dt = ns_to_s(now_ns - last);
        if dt <= 0.0 || self.twist == Twist::ZERO {
            return;
        }
        let next = self.pose.advance(self.twist, dt);
        if self.map.collides(next, self.body_cm) {
            self.collisions += 1;
            self.twist = Twist::ZERO;
        } else {
            self.pose = next;
        }
    }

    fn uniform(&mut self, half_width: f64) -> f64 {
        if half_width > 0.0 {
            self.rng.random_range(-half_width..=half_width)
        } else {
            0.0
        }
    }

    /// The camera's measurement now.
    pub fn vision(&mut self, now_ns: i64) -> VisionPoseV1 {
        self.frame += 1;
        let (dx, dy, dth) = (
            self.uniform(self.noise.pose_cm),
            self.uniform(self.noise.pose_cm),
            self.uniform(self.noise.heading_rad),
        );
        VisionPoseV1 {
            x_cm: self.pose.x + dx,
            y_cm: self.pose.y + dy,
            theta_rad: teleop::wrap_angle(self.pose.theta + dth),
            frame: self.frame,
            capture_ns: stamp_u64(now_ns),
            quality: 100,
            ..VisionPoseV1::default()
        }
    }

    /// The exact posture (for `sim/truth`).
    pub fn truth(&self, now_ns: i64) -> VisionPoseV1 {
        VisionPoseV1 {
            x_cm: self.pose.x,
            y_cm: self.pose.y,
            theta_rad: self.pose.theta,
            frame: self.frame,
            capture_ns: stamp_u64(now_ns),
            quality: 100,
            ..VisionPoseV1::default()
        }
    }

    /// The five IR readings now.
    pub fn ranges(&mut self) -> RobotRangesV1 {
        let mut r = scan(&self.map, self.pose, &self.sensors);
        for x in r.iter_mut() {
            if *x < self.sensors.max_range_cm {
                let n = self.uniform(self.noise.range_cm);
                *x = (*x + n).clamp(self.sensors.min_range_cm, self.sensors.max_range_cm);
            }
        }
        RobotRangesV1 {
            ranges_cm: r,
            ..RobotRangesV1::default()
        }
    }
}

/// Loads a map file, naming it in every error.
pub fn load_map(path: &Path) -> anyhow::Result<Map> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the map", path.display()))?;
    Map::from_toml_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

pub fn run(config: &Path) -> anyhow::Result<()> {
    let mut svc = Service::start(ServiceKind::PlantSim, config)?;
    let cfg = &svc.cfg;
    let p = cfg.plant_sim();
    let robot = cfg.thesis().robot;
    let map = cfg.plant_sim_map().cloned().ok_or_else(|| {
        anyhow::anyhow!(
            "{}: [plant-sim] map = \"<map file>\" is required to simulate the plant",
            config.display()
        )
    })?;
    let mut core = PlantCore::new(
        map,
        cfg.thesis().sensors,
        p.noise,
        robot.body_cm,
        robot.wheel_separation_cm,
        cfg.plant_watchdog_ns(),
        p.start.pose(),
        p.seed,
    );
    let mut wheel = svc.bus.subscriber_on(ROBOT_WHEEL_CMD_TOPIC)?;
    let mut vision = svc.bus.publisher_on(VISION_POSE_TOPIC)?;
    let mut ranges = svc.bus.publisher_on(ROBOT_RANGES_TOPIC)?;
    let mut truth = svc.bus.publisher_on(SIM_TRUTH_TOPIC)?;
    let mut stats = LoopStats::new("plant-sim");
    let mut health = svc.health(monotonic_ns())?;
    let step_ns = i64::try_from(p.step_ms)? * 1_000_000;
    let vision_ns = (1e9 / p.vision_hz).round() as i64;
    let ranges_ns = (1e9 / p.ranges_hz).round() as i64;
    let start = monotonic_ns();
    let mut timer = PeriodicTimer::new(step_ns, start + step_ns);
    let (mut next_vision, mut next_ranges) = (start + step_ns, start + step_ns);
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        let tick = timer.wait();
        let now = tick.woke_ns;
        if svc.watchdog.tick(now).is_err() {
            health.count_error();
        }
        if let Some(c) = wheel.latest(now) {
            core.on_wheel_cmd(&c, now);
        }
        core.step(now);
        if now >= next_vision {
            next_vision += vision_ns * ((now - next_vision) / vision_ns + 1);
            let v = core.vision(now);
            let _ = vision.publish(v, now).inspect_err(|_| health.count_error());
            let _ = truth
                .publish(core.truth(now), now)
                .inspect_err(|_| health.count_error());
        }
        if now >= next_ranges {
            next_ranges += ranges_ns * ((now - next_ranges) / ranges_ns + 1);
            let r = core.ranges();
            let _ = ranges.publish(r, now).inspect_err(|_| health.count_error());
        }
        health.counters_mut()[0] = core.watchdog_stops;
        health.counters_mut()[1] = core.collisions;
        stats.record(&tick, monotonic_ns() - now);
        let _ = health.tick(
            monotonic_ns(),
            &mut [&mut stats],
            &mut [&mut wheel, &mut vision, &mut ranges],
        );
    }
    svc.stopping();
    finish(
        "plant-sim",
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut wheel, &mut vision, &mut ranges, &mut truth],
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plant() -> PlantCore {
        PlantCore::new(
            Map::empty(300.0, 150.0).unwrap(),
            RangeSensorParams::default(),
            NoiseSpec::default(),
            7.5,
            7.0,
            150_000_000,
            Pose::new(50.0, 75.0, 0.0),
            1,
        )
    }

    fn forward(v: f64) -> WheelCmdV1 {
        WheelCmdV1 {
            left_cm_s: v,
            right_cm_s: v,
            v_cm_s: v,
            ..WheelCmdV1::default()
        }
    }

    #[test]
    fn plant_integrates_the_wheel_command() {
        let mut p = plant();
        p.step(0);
        p.on_wheel_cmd(&forward(20.0), 0);
        for k in 1..=10 {
            p.step(k * 10_000_000);
        }
        assert!((p.pose().x - 52.0).abs() < 1e-9, "{:?}", p.pose());
    }

    #[test]
    fn plant_stops_after_three_silent_control_periods() {
        let mut p = plant();
        p.step(0);
        p.on_wheel_cmd(&forward(20.0), 0);
        p.step(140_000_000);
        assert_eq!(p.twist().v, 20.0);
        p.step(160_000_000);
        assert_eq!(p.twist(), Twist::ZERO);
        assert_eq!(p.watchdog_stops, 1);
        let x = p.pose().x;
        p.step(500_000_000);
        assert_eq!(p.pose().x, x);
    }

    #[test]
    fn plant_never_enters_a_wall() {
        let mut p = plant();
        p.step(0);
        for k in 1..2000 {
            p.on_wheel_cmd(&forward(30.0), k * 10_000_000);
            p.step(k * 10_000_000);
        }
        assert!(p.pose().x < 300.0 - 3.75);
        assert!(p.collisions > 0);
    }
}
