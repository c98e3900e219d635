//! What one simulated run records: every command's life across both sites, every remote tick,
//! every packet in each direction, and the supervisor's cells. Metrics, CSV files and plots are
//! all derived from this record, and its hash is the determinism contract.

use crate::kinematics::{Pose, Twist};
use serde::Serialize;

/// One user command u_r(k), from issue at the local site to its start at the robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CommandRecord {
    pub k: u32,
    pub twist: Twist,
    /// Local issue time kT.
    pub issue_ns: i64,
    /// P_e(k): the virtual robot's posture when the command was issued.
    pub virtual_pose: Pose,
    /// Arrival at the remote site (None: lost, or never arrived before the run ended).
    pub arrival_ns: Option<i64>,
    /// Emission by the Command Filter, o_k (architectures II, III, final).
    pub emit_ns: Option<i64>,
    /// When the robot started executing the command (segment entry, interpolated between
    /// ticks for the path follower, spec §15).
    pub start_ns: Option<i64>,
    /// The robot's posture at that moment.
    pub start_pose: Option<Pose>,
}

/// One remote control tick (every T_r).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TickRecord {
    pub t_ns: i64,
    /// True posture after the tick.
    pub pose: Pose,
    /// What the controller asked for.
    pub target: Twist,
    /// What the robot executed after rate limits, saturation and the obstacle guard.
    pub executed: Twist,
    /// The command being executed (or whose path segment is active).
    pub active: Option<u32>,
    /// Commands inside the Command Filter.
    pub backlog: u32,
    /// Smallest real range reading (cm).
    pub min_range_cm: f64,
    /// Forward speed cap from the obstacle guard (∞ when inactive).
    pub forward_cap_cm_s: f64,
    /// Lateral error of the path follower (0 when not following a path).
    pub lateral_error_cm: f64,
    /// The body touches an obstacle of the real map.
    pub colliding: bool,
}

/// One local step i of the operator's simulator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LocalRecord {
    pub i: u32,
    pub t_ns: i64,
    /// P_e(i), where the virtual robot is placed.
    pub virtual_pose: Pose,
    /// Feedback packets applied at this step.
    pub feedback_applied: u32,
    /// Supervisor cells with C = 1 at this step.
    pub occupied_cells: u32,
}

/// One packet on the link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PacketRecord {
    /// Command index (local→remote) or feedback index j (remote→local).
    pub index: u32,
    pub send_ns: i64,
    /// None: lost.
    pub arrival_ns: Option<i64>,
}

/// One epoch announcement of the remote site (a re-synchronising feedback) on the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct AnnouncementRecord {
    /// The epoch the robot started.
    pub epoch: u64,
    /// Sent again for an operator still in an older epoch (not when the epoch started).
    pub repeat: bool,
    pub send_ns: i64,
    /// None: lost.
    pub arrival_ns: Option<i64>,
}

/// A command the robot refused because its epoch was older than the one it had announced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct StaleRecord {
    /// The command index and the epoch it was issued in.
    pub index: u32,
    pub epoch: u64,
    /// The epoch the robot had announced.
    pub announced_epoch: u64,
    /// When it arrived at the robot.
    pub at_ns: i64,
}

/// Everything one run produced.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Trace {
    pub commands: Vec<CommandRecord>,
    pub ticks: Vec<TickRecord>,
    pub local: Vec<LocalRecord>,
    pub local_to_remote: Vec<PacketRecord>,
    pub remote_to_local: Vec<PacketRecord>,
    /// Every cell the supervisor ever marked as hit (p, q), in order of first hit.
    pub cells_hit: Vec<(i32, i32)>,
    /// Cells with C = 1 at the end of the run.
    pub cells_final: Vec<(i32, i32)>,
    /// Waypoint goals (cm), if the operator had any.
    pub goals: Vec<(f64, f64)>,
    /// Goals the real robot reached, in order (within the operator's tolerance + 5 cm).
    pub goals_reached: u32,
    /// Goals the operator's virtual robot reached.
    pub goals_reached_virtual: u32,
    /// Re-synchronisations of the virtual robot to the real one (new link epochs).
    pub resyncs: u32,
    /// Transitions of the real body from free to touching an obstacle.
    pub collisions: u32,
    /// Smallest distance between the real body and any obstacle of the real map (cm).
    pub min_clearance_cm: f64,
    /// Commands the Command Filter refused (full queue).
    pub refused: u64,
    /// Every epoch announcement the robot sent, in order (also in `remote_to_local`).
    pub announcements: Vec<AnnouncementRecord>,
    /// Commands the robot refused because their epoch was older than the one it announced.
    pub stale_refused: Vec<StaleRecord>,
    /// The operator's epoch and the robot's at the end of the run.
    pub epoch_local: u64,
    pub epoch_remote: u64,
    /// Remote period T_r and local period T, for consumers of the record.
    pub remote_period_ns: i64,
    pub local_period_ns: i64,
}

impl Trace {
    /// FNV-1a over every recorded number: equal hashes mean bit-identical traces.
    pub fn hash(&self) -> u64 {
        let mut h = Fnv::default();
        for c in &self.commands {
            h.u64(c.k as u64);
            h.twist(c.twist);
            h.i64(c.issue_ns);
            h.pose(c.virtual_pose);
            h.opt_i64(c.arrival_ns);
            h.opt_i64(c.emit_ns);
            h.opt_i64(c.start_ns);
            if let Some(p) = c.start_pose {
                h.pose(p);
            }
        }
        for t in &self.ticks {
            h.i64(t.t_ns);
            h.pose(t.pose);
            h.twist(t.target);
            h.twist(t.executed);
            h.opt_i64(t.active.map(i64::from));
            h.u64(t.backlog as u64);
            h.f64(t.min_range_cm);
            h.f64(t.forward_cap_cm_s);
            h.f64(t.lateral_error_cm);
            h.u64(t.colliding as u64);
        }
        for l in &self.local {
            h.u64(l.i as u64);
            h.i64(l.t_ns);
            h.pose(l.virtual_pose);
            h.u64(l.feedback_applied as u64);
            h.u64(l.occupied_cells as u64);
        }
        for p in self.local_to_remote.iter().chain(&self.remote_to_local) {
            h.u64(p.index as u64);
            h.i64(p.send_ns);
            h.opt_i64(p.arrival_ns);
        }
        for &(p, q) in self.cells_hit.iter().chain(&self.cells_final) {
            h.i64(p as i64);
            h.i64(q as i64);
        }
        h.u64(self.goals_reached as u64);
        h.u64(self.goals_reached_virtual as u64);
        h.u64(self.resyncs as u64);
        h.u64(self.collisions as u64);
        for a in &self.announcements {
            h.u64(a.epoch);
            h.u64(u64::from(a.repeat));
            h.i64(a.send_ns);
            h.opt_i64(a.arrival_ns);
        }
        for s in &self.stale_refused {
            h.u64(u64::from(s.index));
            h.u64(s.epoch);
            h.u64(s.announced_epoch);
            h.i64(s.at_ns);
        }
        h.u64(self.epoch_local);
        h.u64(self.epoch_remote);
        h.0
    }
}

/// 64-bit FNV-1a: stable across Rust versions and platforms, unlike `DefaultHasher`.
#[derive(Debug)]
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn i64(&mut self, v: i64) {
        self.bytes(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn opt_i64(&mut self, v: Option<i64>) {
        match v {
            Some(x) => {
                self.u64(1);
                self.i64(x);
            }
            None => self.u64(0),
        }
    }
    fn pose(&mut self, p: Pose) {
        self.f64(p.x);
        self.f64(p.y);
        self.f64(p.theta);
    }
    fn twist(&mut self, t: Twist) {
        self.f64(t.v);
        self.f64(t.omega);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_matches_reference_vector() {
        let mut h = Fnv::default();
        h.bytes(b"a");
        assert_eq!(h.0, 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn hash_changes_with_any_bit() {
        let mut t = Trace::default();
        t.ticks.push(TickRecord {
            t_ns: 0,
            pose: Pose::new(1.0, 2.0, 0.0),
            target: Twist::ZERO,
            executed: Twist::ZERO,
            active: None,
            backlog: 0,
            min_range_cm: 40.0,
            forward_cap_cm_s: f64::INFINITY,
            lateral_error_cm: 0.0,
            colliding: false,
        });
        let a = t.hash();
        t.ticks[0].pose.x = f64::from_bits(1.0f64.to_bits() + 1);
        assert_ne!(a, t.hash());
    }
}
