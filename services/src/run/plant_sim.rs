//! `plant-sim`: the simulated robot and overhead camera. The robot integrates the wheel
//! commands exactly (J(θ)·H) in the real map, stops its wheels like real motor firmware when no
//! command arrives for `watchdog-periods` control periods, and never passes through an
//! obstacle. The camera publishes `vision/pose` at 30 Hz with ±1 cm noise and frame numbers,
//! the IR sensors `robot/ranges` at 20 Hz; `sim/truth` carries the exact posture for tests.
//!
//! Serial mode (`[plant-sim] serial = true`, or `yonder run plant-sim --serial`): the same
//! physics, but the plant is reached like the real one, over serial devices that `acquisition`
//! opens. A [`SimRobot`] (the robot's RF modem and firmware, watchdog included) and a
//! [`SimVision`] (the vision PC) run on pseudo-terminals behind `robot-link` and `vision-link`,
//! paced at `acquisition`'s baud rates, with the configured line noise. Only `sim/truth` is on
//! the bus. While a file `<link>.unplug` exists, that device is unplugged (its pty closed, the
//! symlink gone); removing the file plugs it back in.

use super::common::{Service, finish};
use crate::clock::{PeriodicTimer, monotonic_ns};
use crate::health::LoopStats;
use crate::serial::robot_link::{RANGE_COUNT, RobotTelemetry, WheelSetpoint};
use crate::serial::sim_devices::{
    PoseSample, RobotBody, RobotSense, SimDeviceError, SimRobot, SimRobotParams, SimVision,
    SimVisionParams,
};
use anyhow::Context;
use ipc_types::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rt_config::ServiceKind;
use rt_config::serial::Lm629Scale;
use std::cell::RefCell;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Instant;
use teleop::env::{Map, RangeSensorParams, scan};
use teleop::scenario::NoiseSpec;
use teleop::time::ns_to_s;
use teleop::{Pose, Twist, WheelSpeeds};

/// What `health/plant-sim`'s counters mean (the last two in serial mode only).
pub const COUNTERS: [&str; 4] = ["watchdog_stops", "collisions", "unplugs", "rx_bad_frames"];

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
    /// Cumulative travel of the left and right wheel, cm (the simulated encoders).
    wheel_travel_cm: (f64, f64),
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
            wheel_travel_cm: (0.0, 0.0),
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
    pub fn on_wheel_cmd(&mut self, c: &WheelCmdV2, now_ns: i64) {
        self.set_wheels(
            WheelSpeeds {
                left_cm_s: c.left_cm_s,
                right_cm_s: c.right_cm_s,
            },
            now_ns,
        );
    }

    /// The motors follow `wheels` from `now_ns` on (a setpoint reached the motion controllers).
    pub fn set_wheels(&mut self, wheels: WheelSpeeds, now_ns: i64) {
        let t = wheels.to_twist(self.wheel_separation_cm);
        self.twist = if t.is_finite() { t } else { Twist::ZERO };
        self.last_cmd_ns = Some(now_ns);
    }

    /// Cumulative wheel travel (left, right), cm.
    pub fn wheel_travel_cm(&self) -> (f64, f64) {
        self.wheel_travel_cm
    }

    /// Moves the robot to `now_ns`; a time not after the last step changes nothing.
    pub fn step(&mut self, now_ns: i64) {
        let Some(last) = self.last_step_ns else {
            self.last_step_ns = Some(now_ns);
            return;
        };
        if now_ns <= last {
            return;
        }
        self.last_step_ns = Some(now_ns);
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
        // The whole motion since the last step (a stalled process makes it long), so that a
        // fast robot cannot pass through a thin wall between two steps.
        let sweep = self
            .map
            .sweep(self.pose, self.twist, dt, self.body_cm, false);
        if sweep.collided {
            // The wheels stop where the robot stood, as before the step.
            self.collisions += 1;
            self.twist = Twist::ZERO;
        } else {
            self.pose = sweep.end;
            let w = WheelSpeeds::from_twist(self.twist, self.wheel_separation_cm);
            self.wheel_travel_cm.0 += w.left_cm_s * dt;
            self.wheel_travel_cm.1 += w.right_cm_s * dt;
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
    let text = rt_config::files::read_text(path, "map", rt_config::files::MAX_DATA_BYTES)?;
    Map::from_toml_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// `yonder run plant-sim`; `serial` is the `--serial` flag.
pub fn run(config: &Path, serial: bool) -> anyhow::Result<()> {
    let mut svc = Service::start_with(ServiceKind::PlantSim, config, |f| {
        if serial {
            f.plant_sim.serial = true;
        }
    })?;
    let cfg = &svc.cfg;
    let p = cfg.plant_sim();
    let robot = cfg.thesis().robot;
    let map = cfg.plant_sim_map().cloned().ok_or_else(|| {
        anyhow::anyhow!(
            "{}: [plant-sim] map = \"<map file>\" is required to simulate the plant",
            config.display()
        )
    })?;
    let restarts: u32 = std::env::var(crate::health::RESTARTS_ENV)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let start = match (&p.resume_file, restarts) {
        (Some(file), 1..) => match read_resume_file(file, &map, robot.body_cm) {
            Ok(pose) => {
                tracing::info!(
                    "restarted: the robot stands where it stood, ({:.1}, {:.1}) cm {:.1}° ({})",
                    pose.x,
                    pose.y,
                    pose.theta.to_degrees(),
                    file.display()
                );
                pose
            }
            Err(e) => {
                tracing::warn!(
                    "restarted, but {}: {e}; the robot starts at [plant-sim] start",
                    file.display()
                );
                p.start.pose()
            }
        },
        _ => p.start.pose(),
    };
    let keeper = p.resume_file.clone().map(PoseKeeper::new);
    let core = PlantCore::new(
        map,
        cfg.thesis().sensors,
        p.noise,
        robot.body_cm,
        robot.wheel_separation_cm,
        // In serial mode the simulated firmware's watchdog stops the wheels (and keep-alives
        // hold it off, which the plant never sees).
        if p.serial {
            i64::MAX
        } else {
            cfg.plant_watchdog_ns()
        },
        start,
        p.seed,
    );
    if p.serial {
        run_serial(&mut svc, core, keeper)
    } else {
        run_bus(&mut svc, core, keeper)
    }
}

/// The posture in a resume file (`x-cm y-cm theta-rad`), if it is sound and free in `map`.
pub fn read_resume_file(path: &Path, map: &Map, body_cm: f64) -> anyhow::Result<Pose> {
    let text = rt_config::files::read_text(path, "resume", rt_config::files::MAX_CONFIG_BYTES)
        .map_err(|e| anyhow::anyhow!(e.reason()))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .with_context(|| format!("{:?} is not \"x-cm y-cm theta-rad\"", text.trim()))?;
    let [x, y, theta] = v[..] else {
        anyhow::bail!("{:?} is not \"x-cm y-cm theta-rad\"", text.trim());
    };
    let pose = Pose::new(x, y, theta);
    anyhow::ensure!(pose.is_finite(), "{pose:?} is not finite");
    anyhow::ensure!(
        !map.collides(pose, body_cm),
        "({x:.1}, {y:.1}) cm is not free in the map"
    );
    Ok(pose)
}

/// Rewrites the resume file every 100 ms: written beside it, then renamed over it, so a crash
/// never leaves half a file. No allocation per write.
#[derive(Debug)]
pub struct PoseKeeper {
    path: PathBuf,
    tmp: PathBuf,
    next_ns: i64,
    failed: bool,
}

impl PoseKeeper {
    const PERIOD_NS: i64 = 100_000_000;

    pub fn new(path: PathBuf) -> Self {
        let mut tmp = path.clone().into_os_string();
        tmp.push(".tmp");
        Self {
            path,
            tmp: tmp.into(),
            next_ns: 0,
            failed: false,
        }
    }

    /// Writes `pose` when due; the first failure is reported, later ones counted by the caller.
    pub fn keep(&mut self, pose: Pose, now_ns: i64) -> bool {
        if now_ns < self.next_ns {
            return true;
        }
        self.next_ns = now_ns + Self::PERIOD_NS;
        let mut buf = [0u8; 96];
        let mut cur = std::io::Cursor::new(&mut buf[..]);
        let ok = writeln!(cur, "{:.4} {:.4} {:.6}", pose.x, pose.y, pose.theta).is_ok() && {
            let n = usize::try_from(cur.position()).unwrap_or(0);
            std::fs::write(&self.tmp, &buf[..n])
                .and_then(|()| std::fs::rename(&self.tmp, &self.path))
                .inspect_err(|e| {
                    if !self.failed {
                        tracing::warn!("cannot keep the posture in {}: {e}", self.path.display());
                    }
                })
                .is_ok()
        };
        self.failed |= !ok;
        ok
    }
}

/// The plant on the bus: `robot/wheel_cmd` in, `vision/pose`, `robot/ranges`, `sim/truth` out.
fn run_bus(
    svc: &mut Service,
    mut core: PlantCore,
    mut keeper: Option<PoseKeeper>,
) -> anyhow::Result<()> {
    let p = svc.cfg.plant_sim();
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
        if let Some(k) = keeper.as_mut()
            && !k.keep(core.pose(), now)
        {
            health.count_error();
        }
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
        health,
        monotonic_ns(),
        &mut [&mut stats],
        &mut [&mut wheel, &mut vision, &mut ranges, &mut truth],
    );
    Ok(())
}

/// Maps the serial devices' `Instant`s onto the bus's monotonic nanoseconds (both are
/// `CLOCK_MONOTONIC` on Linux; the offset is fixed once).
#[derive(Debug, Clone, Copy)]
struct InstantClock {
    base: Instant,
    base_ns: i64,
}

impl InstantClock {
    fn now() -> Self {
        Self {
            base: Instant::now(),
            base_ns: monotonic_ns(),
        }
    }

    fn ns(&self, t: Instant) -> i64 {
        let d = |a: Instant, b: Instant| i64::try_from(a.duration_since(b).as_nanos()).unwrap_or(0);
        if t >= self.base {
            self.base_ns + d(t, self.base)
        } else {
            self.base_ns - d(self.base, t)
        }
    }
}

/// The simulated robot's body: LM629 setpoints drive the plant, the plant's IR readings and
/// wheel travel go back in the telemetry. Shares the plant with the simulated camera (one
/// thread; the two never borrow it at the same time).
#[derive(Debug)]
struct PlantBody {
    core: Rc<RefCell<PlantCore>>,
    scale: Lm629Scale,
    clock: InstantClock,
}

impl RobotBody for PlantBody {
    fn apply(&mut self, setpoint: WheelSetpoint, now: Instant) {
        let ns = self.clock.ns(now);
        let mut core = self.core.borrow_mut();
        core.step(ns);
        core.set_wheels(setpoint.to_wheel_speeds(&self.scale), ns);
    }

    fn sense(&mut self, now: Instant) -> RobotSense {
        let mut core = self.core.borrow_mut();
        core.step(self.clock.ns(now));
        let r = core.ranges();
        let mut ranges_0p1mm = [0u16; RANGE_COUNT];
        for (out, cm) in ranges_0p1mm.iter_mut().zip(r.ranges_cm) {
            *out = RobotTelemetry::range_0p1mm_from_cm(cm);
        }
        let (left, right) = core.wheel_travel_cm();
        // The LM629 position register is 32 bits and wraps; truncation is that wrap.
        RobotSense {
            encoder_left_counts: self.scale.counts_from_cm(left) as i32,
            encoder_right_counts: self.scale.counts_from_cm(right) as i32,
            ranges_0p1mm,
            low_battery: false,
            motion_error: false,
        }
    }
}

/// `<link>.unplug`: while it exists, the device behind `link` is unplugged.
pub fn unplug_marker(link: &Path) -> PathBuf {
    let mut s = link.as_os_str().to_owned();
    s.push(".unplug");
    PathBuf::from(s)
}

/// How often the unplug markers are looked at (ns).
const UNPLUG_CHECK_NS: i64 = 50_000_000;

/// One serial device's cable: follows its unplug marker, and replugs the device after a pty
/// I/O error (counted), so the plant never stops for one.
trait Cable {
    fn plugged(&self) -> bool;
    fn unplug(&mut self);
    fn plug(&mut self) -> Result<(), SimDeviceError>;
}

impl<B: RobotBody> Cable for SimRobot<B> {
    fn plugged(&self) -> bool {
        self.is_plugged()
    }
    fn unplug(&mut self) {
        SimRobot::unplug(self);
    }
    fn plug(&mut self) -> Result<(), SimDeviceError> {
        SimRobot::plug(self)
    }
}

impl<F: FnMut(u32, Instant) -> Option<PoseSample>> Cable for SimVision<F> {
    fn plugged(&self) -> bool {
        self.is_plugged()
    }
    fn unplug(&mut self) {
        SimVision::unplug(self);
    }
    fn plug(&mut self) -> Result<(), SimDeviceError> {
        SimVision::plug(self)
    }
}

fn follow_marker(name: &str, dev: &mut dyn Cable, marker: &Path) -> anyhow::Result<()> {
    let want_unplugged = marker.exists();
    if want_unplugged && dev.plugged() {
        dev.unplug();
        tracing::info!("{name} device unplugged ({} exists)", marker.display());
    } else if !want_unplugged && !dev.plugged() {
        dev.plug()
            .with_context(|| format!("plant-sim: plugging the {name} device back in"))?;
        tracing::info!("{name} device plugged back in");
    }
    Ok(())
}

/// What a device's poll did: its next wake-up, or (after an I/O error on its pty, counted)
/// a replug now.
fn polled(
    name: &str,
    result: Result<Instant, SimDeviceError>,
    dev: &mut dyn Cable,
    health: &mut crate::health::HealthReporter,
    now: Instant,
) -> anyhow::Result<Instant> {
    match result {
        Ok(next) => Ok(next),
        Err(e) => {
            health.count_error();
            tracing::warn!("{name} device: {e}; replugging it");
            dev.unplug();
            dev.plug()
                .with_context(|| format!("plant-sim: replugging the {name} device"))?;
            Ok(now)
        }
    }
}

/// The plant behind serial devices on ptys; only `sim/truth` on the bus.
fn run_serial(
    svc: &mut Service,
    core: PlantCore,
    mut keeper: Option<PoseKeeper>,
) -> anyhow::Result<()> {
    let cfg = &svc.cfg;
    let p = cfg.plant_sim();
    let a = cfg.acquisition();
    let (Some(robot_link), Some(vision_link)) = (p.robot_link.clone(), p.vision_link.clone())
    else {
        // The configuration guarantees both in serial mode.
        anyhow::bail!("plant-sim: serial mode needs [plant-sim] robot-link and vision-link");
    };
    let clock = InstantClock::now();
    let core = Rc::new(RefCell::new(core));
    let robot_params = SimRobotParams {
        baud: a.robot_port.baud,
        control_period_ms: cfg.control().period_ms,
        watchdog_periods: p.watchdog_periods,
        tx_noise: p.robot_link_noise,
        rx_noise: rt_config::serial::NoiseParams {
            seed: p.robot_link_noise.seed.wrapping_add(1),
            ..p.robot_link_noise
        },
        pace_rx: true,
    };
    let body = PlantBody {
        core: core.clone(),
        scale: a.scale,
        clock,
    };
    let mut robot = SimRobot::new(&robot_link, robot_params, body)
        .with_context(|| format!("plant-sim: robot device at {}", robot_link.display()))?;
    let camera = core.clone();
    let vision_params = SimVisionParams {
        baud: a.vision_port.baud,
        frame_rate_hz: p.vision_hz,
        latency_ms: 0.0,
        noise: p.vision_link_noise,
    };
    let mut vision = SimVision::new(&vision_link, vision_params, move |_frame, now| {
        let ns = clock.ns(now);
        let mut c = camera.borrow_mut();
        c.step(ns);
        let v = c.vision(ns);
        Some(PoseSample {
            pose: Pose::new(v.x_cm, v.y_cm, v.theta_rad),
            quality: v.quality,
        })
    })
    .with_context(|| format!("plant-sim: vision device at {}", vision_link.display()))?;
    let pty = |d: Option<&crate::serial::sim_devices::PtyDevice>| {
        d.map_or("-".to_owned(), |d| d.slave_path().display().to_string())
    };
    tracing::info!(
        "serial mode: robot at {} ({}, {} bps), vision at {} ({}, {} bps); \
         `touch {}` unplugs the camera",
        robot_link.display(),
        pty(robot.device()),
        robot_params.baud,
        vision_link.display(),
        pty(vision.device()),
        vision_params.baud,
        unplug_marker(&vision_link).display()
    );
    let markers = (unplug_marker(&robot_link), unplug_marker(&vision_link));
    let mut truth = svc.bus.publisher_on(SIM_TRUTH_TOPIC)?;
    let mut stats = LoopStats::new("plant-sim");
    let mut health = svc.health(monotonic_ns())?;
    let step_ns = i64::try_from(p.step_ms)? * 1_000_000;
    let truth_ns = (1e9 / p.vision_hz).round() as i64;
    let start = clock.ns(Instant::now());
    let (mut next_step, mut next_truth, mut next_check) = (start + step_ns, start, start);
    svc.ready()?;
    while !svc.shutdown.is_requested() {
        if svc.watchdog.tick(monotonic_ns()).is_err() {
            health.count_error();
        }
        let now_i = Instant::now();
        let now = clock.ns(now_i);
        let stepped = (now >= next_step).then(|| {
            let lateness = now - next_step;
            next_step += step_ns * (lateness / step_ns + 1);
            core.borrow_mut().step(now);
            if let Some(k) = keeper.as_mut()
                && !k.keep(core.borrow().pose(), now)
            {
                health.count_error();
            }
            lateness
        });
        let r = robot.poll(now_i);
        let robot_next = polled("robot", r, &mut robot, &mut health, now_i)?;
        let r = vision.poll(now_i);
        let vision_next = polled("vision", r, &mut vision, &mut health, now_i)?;
        if now >= next_truth {
            next_truth += truth_ns * ((now - next_truth) / truth_ns + 1);
            let t = core.borrow().truth(now);
            let _ = truth.publish(t, now).inspect_err(|_| health.count_error());
        }
        if now >= next_check {
            next_check = now + UNPLUG_CHECK_NS;
            follow_marker("robot", &mut robot, &markers.0)?;
            follow_marker("vision", &mut vision, &markers.1)?;
        }
        {
            let c = core.borrow();
            let counters = health.counters_mut();
            counters[0] = robot.stats().watchdog_trips;
            counters[1] = c.collisions;
            counters[2] = robot.stats().unplugs + vision.stats().unplugs;
            counters[3] = robot.frame_stats().errors();
        }
        if let Some(lateness) = stepped {
            let missed = u64::try_from(lateness / step_ns).unwrap_or(0);
            stats.record_values(lateness, clock.ns(Instant::now()) - now, missed);
        }
        let _ = health.tick(monotonic_ns(), &mut [&mut stats], &mut [&mut truth]);
        let wake = clock
            .ns(robot_next.min(vision_next))
            .min(next_step)
            .min(next_truth)
            .min(next_check);
        // Wait in the robot's pty, so a host frame is taken the moment it arrives (and then
        // spends its time on the simulated wire, like the real RF link's).
        let wait_ns = wake.min(now + step_ns) - clock.ns(Instant::now());
        if wait_ns > 0 {
            let wait = std::time::Duration::from_nanos(u64::try_from(wait_ns).unwrap_or(0));
            let r = robot.wait_for_input(wait).map(|()| Instant::now());
            polled("robot", r, &mut robot, &mut health, Instant::now())?;
        }
    }
    let (rs, vs, vn) = (robot.stats(), vision.stats(), vision.noise_stats());
    tracing::info!(
        "robot: {} setpoints, {} stops, {} keep-alives, {} watchdog stops, {} \
         telemetry frames, host frames rejected {} (of {}); vision: {} frames sent, {} while \
         unplugged, {} vision frames touched by the noise ({} bits flipped, {} bytes dropped), \
         {} garbage bursts",
        rs.setpoints,
        rs.stops,
        rs.keepalives,
        rs.watchdog_trips,
        rs.telemetry_sent,
        robot.frame_stats().errors(),
        robot.frame_stats().frames_ok + robot.frame_stats().errors(),
        vs.frames_sent,
        vs.frames_unplugged,
        vn.frames_touched,
        vn.bits_flipped,
        vn.bytes_dropped,
        vn.bursts
    );
    svc.stopping();
    finish(health, monotonic_ns(), &mut [&mut stats], &mut [&mut truth]);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resume_file_round_trips_and_refuses_what_it_cannot_trust() {
        let dir = std::env::temp_dir().join(format!("yonder-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("plant.pose");
        let map = Map::empty(300.0, 150.0).unwrap();
        let mut k = PoseKeeper::new(file.clone());
        assert!(k.keep(Pose::new(123.4567, 45.6, -2.5), 0));
        assert!(k.keep(Pose::new(1.0, 1.0, 0.0), 50_000_000), "not due yet");
        let back = read_resume_file(&file, &map, 7.5).unwrap();
        assert!((back.x - 123.4567).abs() < 1e-4 && (back.theta + 2.5).abs() < 1e-6);
        for (text, why) in [
            ("12 x 0\n", "is not"),
            ("12 30\n", "is not"),
            ("NaN 30 0\n", "not finite"),
            ("2 30 0\n", "not free"),
        ] {
            std::fs::write(&file, text).unwrap();
            let e = read_resume_file(&file, &map, 7.5).unwrap_err().to_string();
            assert!(e.contains(why), "{text:?}: {e}");
        }
        std::fs::remove_file(&file).unwrap();
        let e = read_resume_file(&file, &map, 7.5).unwrap_err().to_string();
        assert!(e.contains("no such file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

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

    fn forward(v: f64) -> WheelCmdV2 {
        WheelCmdV2 {
            left_cm_s: v,
            right_cm_s: v,
            v_cm_s: v,
            ..WheelCmdV2::default()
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

    /// Issue 14, finding 11: a stalled plant-sim (100 ms between two steps) at 200 cm/s moves
    /// 20 cm in one step, past a thin wall 8 cm ahead; the step tests the whole motion.
    #[test]
    fn plant_never_passes_through_a_thin_wall_in_one_long_step() {
        let map = Map::builder(300.0, 150.0)
            .segment(62.0, 10.0, 62.0, 140.0)
            .build()
            .unwrap();
        let mut p = PlantCore::new(
            map,
            RangeSensorParams::default(),
            NoiseSpec::default(),
            7.5,
            7.0,
            150_000_000,
            Pose::new(50.0, 75.0, 0.0),
            1,
        );
        p.step(0);
        p.on_wheel_cmd(&forward(200.0), 0);
        p.step(100_000_000);
        assert_eq!(p.collisions, 1);
        assert_eq!(p.twist(), Twist::ZERO);
        assert!(p.pose().x + 3.75 < 62.0, "{:?}", p.pose());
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
