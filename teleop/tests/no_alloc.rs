//! Proves the crate's promise that no `step` allocates: after a warm-up, every call of every
//! component's step, and of both sites, allocates nothing, counted call by call with the
//! counting global allocator (`testkit`, per thread).
//!
//! The components are driven directly (estimator, filter, path generator and follower,
//! supervisor, controller); then both sites run closed-loop in every architecture over a
//! seeded lossy, delayed link with operator stops, so that epochs, announcements, StaleEpoch
//! refusals and resyncs all happen inside the counted calls. The harness (the link, the plant,
//! the scans) is outside the counted closures and may allocate.

// Test code: clippy only treats #[test] functions as tests, not their helpers.
#![allow(clippy::unwrap_used)]

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use teleop::control::{Available, ControlParams, Controller};
use teleop::delay::{DelayModelSpec, Delivery, LogNormalSpec};
use teleop::env::{Map, RangeSensorParams, scan};
use teleop::estimator::{EstimatorParams, Feedback, PostureEstimator};
use teleop::filter::{CommandFilter, FilterParams, QueuedCommand};
use teleop::local::{FeedbackIn, LocalSite, Outgoing};
use teleop::operator::{Operator, OperatorAction, OperatorView};
use teleop::path::{PathParams, follower::PathFollower, generator::PathGenerator};
use teleop::remote::{PoseSample, RangeSample, RemoteEvent, RemoteParams, RemoteSite, Uplink};
use teleop::supervisor::{EnvironmentSupervisor, SupervisorParams};
use teleop::{Architecture, Link, LinkSpec, Pose, RobotLoop, RobotParams, Twist};

#[global_allocator]
static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;

/// Runs one call and asserts, once `checked`, that it allocated nothing.
fn zero<R>(checked: bool, what: &str, at: &dyn std::fmt::Display, f: impl FnOnce() -> R) -> R {
    let (r, n) = testkit::counted(f);
    assert!(!checked || n == 0, "{what} allocated {n} times at {at}");
    r
}

/// Where a site's call happened.
struct Tick(Architecture, u64);

impl std::fmt::Display for Tick {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}, tick {}", self.0, self.1)
    }
}

const WARM_UP: u64 = 200;
const STEPS: u64 = 3_000;

/// The room both sites see: walls, a box, a pillar; the real one has a box more, 25 cm
/// beside the circle the robot drives (centre (100, 150), radius 50 cm).
fn maps() -> (Map, Map) {
    let room =
        |b: teleop::env::MapBuilder| b.rect(300.0, 120.0, 40.0, 40.0).circle(150.0, 260.0, 15.0);
    let virtual_map = room(Map::builder(500.0, 400.0)).build().unwrap();
    let real_map = room(Map::builder(500.0, 400.0))
        .rect(175.0, 140.0, 20.0, 20.0)
        .build()
        .unwrap();
    (virtual_map, real_map)
}

/// The circle of [`maps`] from (100, 100) heading +x: 12 cm/s at 0.24 rad/s.
const CIRCLE: Twist = Twist {
    v: 12.0,
    omega: 0.24,
};

/// Drives the circle, and stops twice every 30 s.
struct Driver;

impl Operator for Driver {
    fn next_command(&mut self, i: u32, _pe: Pose, _view: &dyn OperatorView) -> OperatorAction {
        match i % 75 {
            37 | 74 => OperatorAction::Stop,
            _ => OperatorAction::Drive(CIRCLE),
        }
    }
}

#[test]
fn every_component_step_allocates_nothing() {
    let robot = RobotParams::table_4_4();
    let path = PathParams::default();
    let start = Pose::new(100.0, 100.0, 0.0);
    let period_s = 0.4;
    let period_ns = 400_000_000i64;
    let mut rng = Pcg64Mcg::seed_from_u64(13);

    // PostureEstimator: estimate with feedback 2..6 steps old, then push_command; a resync
    // now and then.
    let mut est = PostureEstimator::new(
        EstimatorParams {
            period_s,
            ..EstimatorParams::default()
        },
        start,
    );
    let mut plant = RobotLoop::new(robot, start);
    let mut feedback = [Feedback { j: 0, pose: start }; 4];
    for i in 0..STEPS {
        let on = i >= WARM_UP;
        let n = usize::from(i > 8) * rng.random_range(0..=feedback.len());
        for f in &mut feedback[..n] {
            f.j = i as u32 - rng.random_range(2..=6);
            f.pose = plant.pose();
        }
        let pe = zero(
            on,
            "PostureEstimator::estimate",
            &format_args!("step {}", i),
            || est.estimate(&mut feedback[..n]),
        );
        assert!(pe.is_finite());
        let u = Twist::new(10.0, if i % 7 < 3 { 0.3 } else { 0.0 });
        zero(
            on,
            "PostureEstimator::push_command",
            &format_args!("step {}", i),
            || est.push_command(u),
        );
        for _ in 0..8 {
            plant.step(u, f64::INFINITY);
        }
        if i % 500 == 250 {
            zero(
                on,
                "PostureEstimator::resync",
                &format_args!("step {}", i),
                || est.resync(plant.pose()),
            );
        }
    }
    assert!(est.counters().applied > 1000, "{:?}", est.counters());

    // CommandFilter: jittered, bunched arrivals; releases as time advances.
    let mut filter = CommandFilter::new(FilterParams::default(), 0);
    let mut released = 0u64;
    let mut t = 0i64;
    for k in 0..STEPS as u32 {
        let on = u64::from(k) >= WARM_UP;
        let issue = i64::from(k) * period_ns;
        let arrival = issue + rng.random_range(10_000_000..900_000_000);
        t = t.max(arrival - 300_000_000);
        zero(
            on,
            "CommandFilter::advance_to",
            &format_args!("step {}", u64::from(k)),
            || filter.advance_to(t, &mut |_| released += 1),
        );
        t = t.max(arrival);
        let cmd = QueuedCommand {
            index: k,
            epoch: 0,
            after_stop: 0,
            twist: Twist::new(15.0, 0.1),
            issue_ns: issue,
            arrival_ns: t,
        };
        zero(
            on,
            "CommandFilter::arrive",
            &format_args!("step {}", u64::from(k)),
            || filter.arrive(cmd, &mut |_| released += 1),
        );
    }
    assert!(
        released > u64::from(STEPS as u32) / 2,
        "released {released}"
    );

    // PathGenerator and PathFollower: M vertices per command, the plant on the path.
    let mut generator = PathGenerator::new(&path, &robot, period_s, start);
    let mut follower = PathFollower::new(&path, &robot);
    let mut plant = RobotLoop::new(robot, start);
    let mut started = 0u64;
    for k in 0..STEPS as u32 {
        let on = u64::from(k) >= WARM_UP;
        let u = Twist::new(15.0, if k % 9 < 4 { 0.25 } else { -0.1 });
        zero(
            on,
            "PathGenerator::push",
            &format_args!("step {}", u64::from(k)),
            || generator.push(k, u).unwrap(),
        );
        for s in 0..8u64 {
            let out = zero(
                on,
                "PathFollower::step",
                &format_args!("step {}", u64::from(k) * 8 + s),
                || follower.step(&mut generator, plant.pose(), f64::INFINITY),
            );
            started += out
                .started_commands
                .map_or(0, |c| u64::from(c.last - c.first + 1));
            plant.step(out.target, f64::INFINITY);
        }
    }
    assert!(started > u64::from(STEPS as u32) / 2, "started {started}");

    // EnvironmentSupervisor: readings of the real room's extra box along a drive.
    let (virtual_map, real_map) = maps();
    let sensors = RangeSensorParams::default();
    let mut supervisor =
        EnvironmentSupervisor::new(virtual_map, sensors, SupervisorParams::default()).unwrap();
    let mut hits = 0usize;
    for i in 0..STEPS {
        let on = i >= WARM_UP;
        let a = i as f64 * 0.01;
        let pose = Pose::new(230.0 + 60.0 * a.cos(), 180.0 + 60.0 * a.sin(), a + 1.4);
        let ranges = scan(&real_map, pose, &sensors);
        let now = i as i64 * period_ns;
        hits += zero(
            on,
            "EnvironmentSupervisor::on_feedback",
            &format_args!("step {}", i),
            || supervisor.on_feedback(pose, &ranges, now),
        );
    }
    assert!(hits > 0 && supervisor.cell_count() > 0, "no cells hit");

    // Controller: commands as the filter would emit them, ticks at T_r with a guard.
    let arch = Architecture::Final;
    let mut controller = Controller::new(
        arch.execution_mode(),
        ControlParams::default(),
        &robot,
        &path,
        arch.guard(Default::default()),
        period_s,
        start,
    )
    .unwrap();
    let mut plant = RobotLoop::new(robot, start);
    let mut moving = 0u64;
    for i in 0..STEPS * 8 {
        let on = i >= WARM_UP * 8;
        let now = i as i64 * 50_000_000;
        if i % 8 == 0 {
            let c = Available {
                index: (i / 8) as u32,
                epoch: controller.epoch(),
                after_stop: 0,
                twist: CIRCLE,
                issue_ns: now,
                at_ns: now,
            };
            zero(
                on,
                "Controller::command",
                &format_args!("step {}", i),
                || controller.command(c),
            );
        }
        let ranges = scan(&real_map, plant.pose(), &sensors);
        let out = zero(on, "Controller::tick", &format_args!("step {i}"), || {
            controller.tick(now, plant.pose(), &ranges, robot.v_max_cm_s)
        });
        moving += u64::from(out.target.v > 0.0);
        plant.step(out.target, out.forward_cap_cm_s);
    }
    assert!(moving > STEPS * 4, "moving on {moving} ticks");
}

/// One direction of the link: seeded delay and loss, arrivals in any order.
struct Wire<T> {
    link: Link,
    in_flight: Vec<(i64, T)>,
}

impl<T: Copy> Wire<T> {
    fn new(loss: f64, seed: u64) -> Self {
        let spec = LinkSpec {
            // Mean 250 ms, std 150 ms, at least 30 ms, at most 1.5 s.
            model: {
                let f = LogNormalSpec::fit(250.0, 150.0, 30.0, Some(1500.0));
                DelayModelSpec::LogNormal {
                    min_ms: f.min_ms,
                    mu: f.mu,
                    sigma: f.sigma,
                    max_ms: f.max_ms,
                }
            },
            loss,
            delivery: Delivery::Reorder,
            ..LinkSpec::ideal()
        };
        Self {
            link: Link::new(&spec, seed),
            in_flight: Vec::with_capacity(256),
        }
    }

    fn send(&mut self, now_ns: i64, msg: T) {
        if let Some(at) = self.link.send(now_ns) {
            self.in_flight.push((at, msg));
        }
    }

    /// What has arrived by `now_ns`, in arrival order.
    fn due(&mut self, now_ns: i64) -> Vec<T> {
        self.in_flight.sort_by_key(|(at, _)| *at);
        let n = self.in_flight.partition_point(|(at, _)| *at <= now_ns);
        self.in_flight.drain(..n).map(|(_, m)| m).collect()
    }
}

#[test]
fn both_sites_allocate_nothing_in_a_lossy_closed_loop() {
    for arch in Architecture::ALL {
        let (virtual_map, real_map) = maps();
        let params = RemoteParams::thesis(arch);
        let robot = params.robot;
        let sensors = RangeSensorParams::default();
        let start = Pose::new(100.0, 100.0, 0.0);
        let local_period_ns = 400_000_000i64;
        let tick_ns = 50_000_000i64;
        let mut local = LocalSite::new(
            EstimatorParams {
                period_s: 0.4,
                ..EstimatorParams::default()
            },
            arch.uses_estimator(),
            arch.uses_supervisor()
                .then_some((SupervisorParams::default(), sensors)),
            virtual_map,
            start,
        )
        .unwrap();
        let mut remote = RemoteSite::new(&params, start, 0).unwrap();
        let mut plant = RobotLoop::new(robot, start);
        let mut driver = Driver;
        let mut up = Wire::<Uplink>::new(0.1, 1);
        let mut down = Wire::<FeedbackIn>::new(0.1, 2);
        // Fixed capacity, cleared after each call: pushing within it never allocates.
        let mut events: Vec<RemoteEvent> = Vec::with_capacity(256);
        let (mut stale, mut repeats, mut resyncs, mut started, mut moving) = (0, 0, 0, 0, 0);

        for s in 0..STEPS * 2 {
            let on = s >= WARM_UP;
            let now = s as i64 * tick_ns;
            if now % local_period_ns == 0 {
                if let Some(Outgoing::Stop {
                    index,
                    epoch,
                    stop_id,
                }) = zero(on, "LocalSite::stop_due", &Tick(arch, s), || {
                    local.stop_due(now)
                }) {
                    up.send(
                        now,
                        Uplink::Stop {
                            index,
                            epoch,
                            stop_id,
                        },
                    );
                }
                let step = zero(on, "LocalSite::step", &Tick(arch, s), || {
                    local.step(now, &mut driver)
                });
                resyncs += u32::from(step.resynced);
                match step.outgoing {
                    Outgoing::Command {
                        index,
                        epoch,
                        after_stop,
                        twist,
                        issue_ns,
                    } => up.send(
                        now,
                        Uplink::Command {
                            index,
                            epoch,
                            after_stop,
                            twist,
                            issue_ns,
                        },
                    ),
                    Outgoing::Stop {
                        index,
                        epoch,
                        stop_id,
                    } => up.send(
                        now,
                        Uplink::Stop {
                            index,
                            epoch,
                            stop_id,
                        },
                    ),
                    Outgoing::Hold | Outgoing::Nothing => {}
                }
            }
            for u in up.due(now) {
                zero(on, "RemoteSite::receive", &Tick(arch, s), || {
                    remote.receive(&u, now, &mut |e| events.push(e))
                });
            }
            zero(on, "RemoteSite::advance", &Tick(arch, s), || {
                remote.advance(now, &mut |e| events.push(e))
            });
            let truth = plant.pose();
            let ranges = scan(&real_map, truth, &sensors);
            zero(on, "RemoteSite::on_pose/on_ranges", &Tick(arch, s), || {
                remote.on_pose(&PoseSample {
                    pose: truth,
                    quality: 100,
                    stamp_ns: now,
                });
                remote.on_ranges(&RangeSample {
                    ranges,
                    invalid: 0,
                    stamp_ns: now,
                });
            });
            let tick = zero(on, "RemoteSite::tick", &Tick(arch, s), || {
                remote.tick(now, &mut |e| events.push(e))
            });
            moving += u32::from(tick.twist.v.abs() > 0.0);
            plant.step(tick.twist, f64::INFINITY);
            zero(on, "RemoteSite::announce", &Tick(arch, s), || {
                remote.announce(now, &mut |e| events.push(e))
            });
            for e in events.drain(..) {
                match e {
                    RemoteEvent::Feedback(f, kind) => {
                        started += u32::from(kind == teleop::remote::FeedbackKind::Started);
                        repeats += u32::from(kind == teleop::remote::FeedbackKind::Repeat);
                        down.send(
                            now,
                            FeedbackIn {
                                j: f.j,
                                epoch: f.epoch,
                                stop_ack: f.stop_ack,
                                pose: f.pose,
                                ranges: f.ranges,
                                measured_ns: f.pose_ns,
                                resync: f.resync.is_some(),
                            },
                        );
                    }
                    RemoteEvent::StaleRefused { .. } => stale += 1,
                    RemoteEvent::Released { .. } => {}
                }
            }
            for fb in down.due(now) {
                zero(on, "LocalSite::on_feedback", &Tick(arch, s), || {
                    local.on_feedback(&fb, now)
                });
            }
        }
        // The run exercised what it claims to: driving, epochs, announcements again.
        // (Measured with the time-scaled follower: 391-629 started, moving on 2800-5667 of
        // 6000 ticks, 18-107 resyncs, 16-123 stale refusals; final stops most, for its guard.)
        assert!(started > 300, "{arch}: {started} commands started");
        assert!(moving > 2000, "{arch}: moving on {moving} ticks");
        assert!(resyncs > 10, "{arch}: {resyncs} resyncs");
        assert!(
            stale > 0 && repeats > 0,
            "{arch}: {stale} stale refusals, {repeats} repeated announcements"
        );
    }
}
