//! The Path Generator (spec §8.2, [R-10]): every command u_c(k) becomes the M = T/T_r vertices
//! the virtual robot passed through while it drove (v_c, ω_c) for T, appended to a bounded
//! polyline that starts at P0.
//!
//! The generator owns the path store: generated vertices, how many of them are released to the
//! follower, and the follower's active segment (so that dropping traversed vertices can never
//! pull a vertex out from under the follower). It must never allocate after `new`.

use super::{GeneratorModel, PathParams};
use crate::kinematics::{Pose, Twist, wrap_angle};
use crate::robot::{RobotLoop, RobotParams};
use std::collections::VecDeque;

/// Below this heading change (rad) a zero-length segment belongs to a zero command.
const NULL_TURN_RAD: f64 = 1e-9;

/// One vertex of the desired path P_d.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathVertex {
    /// Posture of the virtual robot at this vertex.
    pub pose: Pose,
    /// Index k of the command that generated the segment ending here. The start vertex of the
    /// path (P0, or the pose given to `reset`) ends no segment and carries 0.
    pub command: u32,
    /// The twist the virtual robot drove on the segment ending here: u_c(k) for the ideal model,
    /// the rate-limited twist of that sub-step for [`GeneratorModel::RateLimited`].
    pub twist: Twist,
}

/// What the follower does on a segment [A-5].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentKind {
    /// Travel forward along the chord.
    Forward,
    /// Travel backwards along the chord (v_c < 0): heading θ_c + π, v negated.
    Reverse,
    /// Zero length, heading increases: rotate in place to the end heading.
    RotateLeft,
    /// Zero length, heading decreases.
    RotateRight,
    /// Zero length, no heading change (a zero command): skipped.
    Null,
}

impl SegmentKind {
    pub fn is_rotation(self) -> bool {
        matches!(self, SegmentKind::RotateLeft | SegmentKind::RotateRight)
    }
}

/// Geometry of the segment that ends at a vertex, computed once at push.
#[derive(Debug, Clone, Copy)]
pub(super) struct Segment {
    pub kind: SegmentKind,
    pub length_cm: f64,
    /// Direction of travel along the chord (rad); the start heading for zero-length segments.
    pub direction_rad: f64,
    /// Wrapped heading change over the segment (rad).
    pub turn_rad: f64,
}

/// A stored vertex with the data the follower needs in O(1).
#[derive(Debug, Clone, Copy)]
pub(super) struct Node {
    pub vertex: PathVertex,
    /// The segment ending at this vertex (meaningless for the start vertex).
    pub segment: Segment,
    /// Generated length from the path start to this vertex (cm).
    pub s_cm: f64,
    /// Sum of the heading changes of rotation-in-place segments up to this vertex (rad).
    pub turn_cum_rad: f64,
}

/// Error of [`PathGenerator::push`], the only fallible path operation. The command is refused
/// whole and the path is left unchanged.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PathError {
    /// Even after dropping every vertex behind the active segment the buffer cannot take the
    /// command's vertices: the robot is too far behind the generated path.
    #[error(
        "path buffer full ({capacity} vertices, {needed} more needed): command {k} refused; \
         the robot is too far behind the path (raise path.capacity-vertices or stop and resync)"
    )]
    Full {
        k: u32,
        capacity: usize,
        needed: usize,
    },
    /// v or ω of the command is NaN or infinite.
    #[error("command {k} has a non-finite twist (v = {v}, ω = {omega}): refused")]
    NonFiniteCommand { k: u32, v: f64, omega: f64 },
    /// Commands must be pushed in strictly increasing k since the last reset.
    #[error("command {k} pushed after command {last}: the path needs increasing indices")]
    OutOfOrder { k: u32, last: u32 },
}

/// The Path Generator: P_end (initially P0), M = round(T/T_r) sub-steps per command, and the
/// bounded path store shared with the [`super::PathFollower`].
///
/// Vertices carry absolute ids counted from the last reset (the start vertex is id 0, command
/// j's vertices follow in blocks of M), so dropping traversed vertices renumbers nothing.
///
/// ```
/// use std::f64::consts::FRAC_PI_2;
/// use teleop::path::{PathGenerator, PathParams};
/// use teleop::{Pose, RobotParams, Twist};
///
/// let robot = RobotParams::table_4_4(); // T_r = 0.05 s
/// let mut path = PathGenerator::new(&PathParams::default(), &robot, 0.4, Pose::default());
/// // u_c(0) = 10 cm/s straight for T = 0.4 s: M = T/T_r = 8 vertices, 0.5 cm apart.
/// path.push(0, Twist::new(10.0, 0.0)).unwrap();
/// assert_eq!(path.pending_len(), 8);
/// assert!((path.end_pose().x - 4.0).abs() < 1e-9);
/// // A quarter turn while driving: the path goes on along the virtual robot's arc.
/// path.push(1, Twist::new(10.0, FRAC_PI_2 / 0.4)).unwrap();
/// assert!((path.end_pose().theta - FRAC_PI_2).abs() < 1e-9);
/// // A command that is not finite is refused whole, the path unchanged.
/// assert!(path.push(2, Twist::new(f64::NAN, 0.0)).is_err());
/// assert_eq!(path.pending_len(), 16);
/// ```
#[derive(Debug, Clone)]
pub struct PathGenerator {
    model: GeneratorModel,
    zero_length_cm: f64,
    sub_steps: usize,
    sub_step_s: f64,
    /// The virtual robot of [`GeneratorModel::RateLimited`]; its pose is P_end.
    virtual_robot: RobotLoop,
    end: Pose,
    last_command: Option<u32>,
    /// Incremented by every reset so that the follower notices it.
    epoch: u64,
    nodes: VecDeque<Node>,
    capacity: usize,
    /// Id of `nodes[0]`.
    base_id: u64,
    /// One past the last vertex released to the follower.
    released_end: u64,
    /// Active segment n: from vertex n to vertex n + 1. Never decreases between resets.
    active: u64,
    /// First vertex id of the newest command with released vertices, and the tick it started.
    newest_batch: Option<(u64, u64)>,
    dropped_vertices: u64,
}

impl PathGenerator {
    /// `command_period_s` is T; the sub-step is T/M with M = round(T/T_r) ≥ 1.
    ///
    /// # Panics
    /// If T or T_r is not positive and finite (configuration validation rules that out).
    pub fn new(
        params: &PathParams,
        robot: &RobotParams,
        command_period_s: f64,
        start: Pose,
    ) -> Self {
        assert!(
            command_period_s.is_finite() && command_period_s > 0.0,
            "command period must be positive"
        );
        assert!(
            robot.period_s.is_finite() && robot.period_s > 0.0,
            "robot period must be positive"
        );
        let sub_steps = ((command_period_s / robot.period_s).round() as usize).max(1);
        let sub_step_s = command_period_s / sub_steps as f64;
        let capacity = params.capacity_vertices.max(sub_steps + 2);
        let virtual_params = RobotParams {
            period_s: sub_step_s,
            ..*robot
        };
        let mut g = Self {
            model: params.generator_model,
            zero_length_cm: params.zero_length_cm,
            sub_steps,
            sub_step_s,
            virtual_robot: RobotLoop::new(virtual_params, start),
            end: start,
            last_command: None,
            epoch: 0,
            nodes: VecDeque::with_capacity(capacity),
            capacity,
            base_id: 0,
            released_end: 0,
            active: 0,
            newest_batch: None,
            dropped_vertices: 0,
        };
        g.restart(start);
        g
    }

    /// Generates the M vertices of command `k` (§8.2 steps 2–4) into the pending part of the
    /// path; the follower releases them. Does not allocate.
    pub fn push(&mut self, k: u32, u: Twist) -> Result<(), PathError> {
        if !u.is_finite() {
            return Err(PathError::NonFiniteCommand {
                k,
                v: u.v,
                omega: u.omega,
            });
        }
        if let Some(last) = self.last_command
            && k <= last
        {
            return Err(PathError::OutOfOrder { k, last });
        }
        let m = self.sub_steps;
        let overflow = (self.nodes.len() + m).saturating_sub(self.capacity);
        if overflow > 0 {
            let droppable = (self.active - self.base_id) as usize;
            if droppable < overflow {
                return Err(PathError::Full {
                    k,
                    capacity: self.capacity,
                    needed: overflow - droppable,
                });
            }
            for _ in 0..overflow {
                self.nodes.pop_front();
            }
            self.base_id += overflow as u64;
            self.dropped_vertices += overflow as u64;
        }
        for _ in 0..m {
            let (pose, twist) = match self.model {
                GeneratorModel::Ideal => (self.end.advance(u, self.sub_step_s), u),
                GeneratorModel::RateLimited => {
                    let pose = self.virtual_robot.step(u, f64::INFINITY);
                    (pose, self.virtual_robot.twist())
                }
            };
            self.append(PathVertex {
                pose,
                command: k,
                twist,
            });
        }
        self.last_command = Some(k);
        Ok(())
    }

    /// Drops everything and restarts the path at `start` (operator stop, re-synchronisation).
    /// Command indices may start over.
    pub fn reset(&mut self, start: Pose) {
        self.restart(start);
        self.epoch += 1;
    }

    /// P_end: the last generated posture.
    pub fn end_pose(&self) -> Pose {
        self.end
    }

    /// M, the vertices per command.
    pub fn sub_steps(&self) -> usize {
        self.sub_steps
    }

    /// Every stored vertex, oldest first (released, then pending). The first is the start of
    /// the path, or the oldest vertex kept after dropping.
    pub fn vertices(&self) -> impl Iterator<Item = &PathVertex> + '_ {
        self.nodes.iter().map(|n| &n.vertex)
    }

    /// Stored vertices (released and pending).
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// True when the path holds only its start vertex.
    pub fn is_empty(&self) -> bool {
        self.nodes.len() <= 1
    }

    /// The effective vertex bound (see [`PathParams::capacity_vertices`]).
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Vertices generated but not yet released to the follower.
    pub fn pending_len(&self) -> usize {
        (self.end_id() - self.released_end) as usize
    }

    /// Traversed vertices dropped to make room since `new` (a statistic, never reset).
    pub fn dropped_vertices(&self) -> u64 {
        self.dropped_vertices
    }

    /// The heap capacity of the store; it must not change after `new`.
    pub fn allocated_vertices(&self) -> usize {
        self.nodes.capacity()
    }

    fn restart(&mut self, start: Pose) {
        self.nodes.clear();
        self.base_id = 0;
        self.released_end = 1;
        self.active = 0;
        self.newest_batch = None;
        self.last_command = None;
        self.end = start;
        self.virtual_robot.set_pose(start);
        self.virtual_robot.halt();
        self.nodes.push_back(Node {
            vertex: PathVertex {
                pose: start,
                command: 0,
                twist: Twist::ZERO,
            },
            segment: Segment {
                kind: SegmentKind::Null,
                length_cm: 0.0,
                direction_rad: start.theta,
                turn_rad: 0.0,
            },
            s_cm: 0.0,
            turn_cum_rad: 0.0,
        });
    }

    fn append(&mut self, vertex: PathVertex) {
        let Some(prev) = self.nodes.back().copied() else {
            return;
        };
        let a = prev.vertex.pose;
        let b = vertex.pose;
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        let length_cm = dx.hypot(dy);
        let turn_rad = wrap_angle(b.theta - a.theta);
        let (kind, direction_rad) = if length_cm >= self.zero_length_cm {
            let kind = if vertex.twist.v < 0.0 {
                SegmentKind::Reverse
            } else {
                SegmentKind::Forward
            };
            (kind, dy.atan2(dx))
        } else if turn_rad >= NULL_TURN_RAD {
            (SegmentKind::RotateLeft, a.theta)
        } else if turn_rad <= -NULL_TURN_RAD {
            (SegmentKind::RotateRight, a.theta)
        } else {
            (SegmentKind::Null, a.theta)
        };
        let turn_cum_rad = prev.turn_cum_rad + if kind.is_rotation() { turn_rad } else { 0.0 };
        assert!(
            self.nodes.len() < self.capacity,
            "path store over its bound"
        );
        self.nodes.push_back(Node {
            vertex,
            segment: Segment {
                kind,
                length_cm,
                direction_rad,
                turn_rad,
            },
            s_cm: prev.s_cm + length_cm,
            turn_cum_rad,
        });
        self.end = b;
    }

    // --- The follower's view of the store -------------------------------------------------

    pub(super) fn epoch(&self) -> u64 {
        self.epoch
    }

    fn end_id(&self) -> u64 {
        self.base_id + self.nodes.len() as u64
    }

    pub(super) fn released_end(&self) -> u64 {
        self.released_end
    }

    /// A released vertex by id.
    pub(super) fn released(&self, id: u64) -> Option<&Node> {
        if id < self.base_id || id >= self.released_end {
            return None;
        }
        self.nodes.get((id - self.base_id) as usize)
    }

    /// Generated length at vertex `id`, clamped into the stored, released range.
    pub(super) fn s_at(&self, id: u64) -> f64 {
        let id = id.clamp(self.base_id, self.released_end - 1);
        self.nodes
            .get((id - self.base_id) as usize)
            .map_or(0.0, |n| n.s_cm)
    }

    pub(super) fn active(&self) -> u64 {
        self.active
    }

    pub(super) fn set_active(&mut self, n: u64) {
        assert!(n >= self.active, "the active segment never moves backwards");
        assert!(
            n < self.released_end,
            "the active segment starts at a released vertex"
        );
        self.active = n;
    }

    /// Releases up to `count` pending vertices at `tick`.
    pub(super) fn release(&mut self, count: usize, tick: u64) {
        let count = count.min(self.pending_len());
        if count == 0 {
            return;
        }
        self.released_end += count as u64;
        let last = self.released_end - 1;
        let m = self.sub_steps as u64;
        let first = last - (last - 1) % m;
        if self.newest_batch.is_none_or(|(f, _)| f != first) {
            self.newest_batch = Some((first, tick));
        }
    }

    pub(super) fn newest_batch(&self) -> Option<(u64, u64)> {
        self.newest_batch
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::path::PathParams;

    fn gen_with(params: &PathParams) -> PathGenerator {
        PathGenerator::new(params, &RobotParams::table_4_4(), 0.4, Pose::default())
    }

    #[test]
    fn generator_ideal_vertices_follow_h_model() {
        let mut g = gen_with(&PathParams::default());
        assert_eq!(g.sub_steps(), 8);
        let u = Twist::new(20.0, 1.3);
        g.push(0, u).unwrap();
        let vs: Vec<_> = g.vertices().copied().collect();
        assert_eq!(vs.len(), 9);
        let mut p = Pose::default();
        for v in &vs[1..] {
            p = p.advance(u, 0.05);
            assert_eq!(v.pose, p);
            assert_eq!((v.command, v.twist), (0, u));
        }
        // Eight sub-steps of T_r equal one step of T (§2.2).
        let whole = Pose::default().advance(u, 0.4);
        assert!(g.end_pose().distance(whole) < 1e-9);
        assert!((g.end_pose().theta - whole.theta).abs() < 1e-12);
    }

    #[test]
    fn generator_rate_limited_matches_robot_loop() {
        let params = PathParams {
            generator_model: GeneratorModel::RateLimited,
            ..PathParams::default()
        };
        let robot = RobotParams::table_4_4();
        let mut g = PathGenerator::new(&params, &robot, 0.4, Pose::default());
        let mut plant = RobotLoop::new(robot, Pose::default());
        let cmds = [
            Twist::new(20.0, 0.0),
            Twist::new(20.0, 2.0),
            Twist::new(0.0, 0.0),
        ];
        let mut expect = vec![Pose::default()];
        for (k, &u) in cmds.iter().enumerate() {
            g.push(k as u32, u).unwrap();
            for _ in 0..8 {
                expect.push(plant.step(u, f64::INFINITY));
            }
        }
        let got: Vec<_> = g.vertices().map(|v| v.pose).collect();
        assert_eq!(got, expect);
        // The first sub-step starts from rest: 2.5 cm/s after one a_max·T_r.
        assert_eq!(g.vertices().nth(1).unwrap().twist.v, 2.5);
        // Differs from the ideal model, which jumps to 20 cm/s at once.
        assert!(g.end_pose().distance(Pose::new(16.0, 0.0, 0.0)) > 1.0);
    }

    #[test]
    fn generator_classifies_segments() {
        let mut g = gen_with(&PathParams::default());
        g.push(0, Twist::new(10.0, 0.0)).unwrap();
        g.push(1, Twist::new(0.0, 1.0)).unwrap();
        g.push(2, Twist::new(0.0, -1.0)).unwrap();
        g.push(3, Twist::new(-5.0, 0.0)).unwrap();
        g.push(4, Twist::ZERO).unwrap();
        let kinds: Vec<_> = g.nodes.iter().skip(1).map(|n| n.segment.kind).collect();
        let expect = [
            SegmentKind::Forward,
            SegmentKind::RotateLeft,
            SegmentKind::RotateRight,
            SegmentKind::Reverse,
            SegmentKind::Null,
        ];
        for (j, e) in expect.iter().enumerate() {
            assert!(
                kinds[j * 8..(j + 1) * 8].iter().all(|k| k == e),
                "{j}: {kinds:?}"
            );
        }
        // Reverse travel runs against the heading.
        let rev = g.nodes[4 * 8].segment;
        assert!((wrap_angle(rev.direction_rad - std::f64::consts::PI)).abs() < 1e-12);
        // Arc length and in-place rotation accumulate.
        let last = g.nodes.back().unwrap();
        assert!((last.s_cm - (4.0 + 2.0)).abs() < 1e-9);
        assert!(last.turn_cum_rad.abs() < 1e-12);
        assert!((g.nodes[16].turn_cum_rad - 0.4).abs() < 1e-12);
    }

    #[test]
    fn generator_rejects_bad_commands_without_changing_path() {
        let mut g = gen_with(&PathParams::default());
        g.push(3, Twist::new(10.0, 0.0)).unwrap();
        let end = g.end_pose();
        assert_eq!(
            g.push(3, Twist::new(10.0, 0.0)),
            Err(PathError::OutOfOrder { k: 3, last: 3 })
        );
        assert!(matches!(
            g.push(4, Twist::new(f64::NAN, 0.0)),
            Err(PathError::NonFiniteCommand { k: 4, .. })
        ));
        assert_eq!(g.end_pose(), end);
        assert_eq!(g.len(), 9);
        g.push(4, Twist::new(10.0, 0.0)).unwrap();
    }

    #[test]
    fn generator_full_buffer_refuses_whole_command_and_keeps_allocation() {
        let params = PathParams {
            capacity_vertices: 64,
            ..PathParams::default()
        };
        let mut g = gen_with(&params);
        let cap = g.allocated_vertices();
        for k in 0..7 {
            g.push(k, Twist::new(10.0, 0.0)).unwrap();
        }
        assert_eq!(g.len(), 57);
        let err = g.push(7, Twist::new(10.0, 0.0)).unwrap_err();
        assert_eq!(
            err,
            PathError::Full {
                k: 7,
                capacity: 64,
                needed: 1
            }
        );
        assert!(err.to_string().contains("path buffer full"), "{err}");
        assert_eq!(g.len(), 57);
        assert_eq!(g.end_pose(), Pose::new(28.0, 0.0, 0.0));
        // Once the follower has moved on, traversed vertices make room.
        g.release(usize::MAX, 1);
        g.set_active(20);
        g.push(7, Twist::new(10.0, 0.0)).unwrap();
        assert_eq!((g.len(), g.dropped_vertices()), (64, 1));
        assert_eq!(g.vertices().next().unwrap().pose, Pose::new(0.5, 0.0, 0.0));
        assert_eq!(g.allocated_vertices(), cap);
    }

    #[test]
    fn generator_reset_restarts_at_pose() {
        let mut g = gen_with(&PathParams::default());
        g.push(0, Twist::new(10.0, 1.0)).unwrap();
        let start = Pose::new(1.0, 2.0, 3.0);
        g.reset(start);
        assert_eq!(g.end_pose(), start);
        assert_eq!(g.len(), 1);
        assert!(g.is_empty());
        assert_eq!(g.pending_len(), 0);
        g.push(0, Twist::new(10.0, 0.0)).unwrap();
        assert_eq!(g.pending_len(), 8);
    }

    #[test]
    fn generator_release_tracks_newest_batch() {
        let mut g = gen_with(&PathParams::default());
        g.push(0, Twist::new(10.0, 0.0)).unwrap();
        g.push(1, Twist::new(10.0, 0.0)).unwrap();
        g.release(3, 5);
        assert_eq!(g.newest_batch(), Some((1, 5)));
        g.release(5, 6);
        assert_eq!(g.newest_batch(), Some((1, 5)));
        g.release(1, 7);
        assert_eq!(g.newest_batch(), Some((9, 7)));
        assert_eq!(g.pending_len(), 7);
    }
}
