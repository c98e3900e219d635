//! The final architecture's safety and map-repair parts (spec §9, Fig. 4.41):
//!
//! - [`ObstacleGuard`] runs at the remote site: from the real range readings d_r it gives the
//!   forward-speed cap of eq. (4.14) and a hard stop right in front of an obstacle.
//! - [`EnvironmentSupervisor`] runs at the local site: on each feedback (P_r(j), d_r(j)) it
//!   compares d_r with the virtual readings d_v of the *static* map at P_r(j) (4.15), marks the
//!   cells of unexplained hits (4.16), and answers occupancy queries with the life-time and
//!   3×3 dilation of (4.17)–(4.18).
//!
//! Pure: no clock reads (times are arguments), no I/O, and no allocation after `new`.

use crate::env::{Map, N_SENSORS, RangeSensorParams, Ranges, scan};
use crate::kinematics::Pose;
use crate::time::ns_to_s;
use crate::validate::{Violations, join};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, DefaultHasher};

/// How the speed cap depends on the nearest reading while it is below D_l [A-7].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GuardMode {
    /// U_l fixed (eq. 4.14 as printed).
    #[default]
    Constant,
    /// U_l = v_max·clamp((d_min − D_stop)/(D_l − D_stop), 0, 1): the spec's alternative.
    Scaled,
}

/// The remote obstacle guard: eq. (4.14) activated as in [R-15], values [A-7].
///
/// The hard stop is separate from the speed limit so that an architecture without the
/// supervisor (limit off) still never drives into what its sensors see. Readings are measured
/// from each sensor, which sits R_s = 4.5 cm from the centre, 0.75 cm ahead of the 7.5 cm body
/// on the centre axis. D_stop = 5 cm [A-7]: at U_l = 10 cm/s the robot covers 0.5 cm per 50 ms
/// tick, so a stop triggered below 5 cm halts it more than 4 cm from the obstacle even with
/// one tick of latency. With the limit disabled, full speed (1.5 cm per tick) still stops
/// more than 3.5 cm away in the ideal robot loop, whose saturation is instantaneous; a plant
/// that also limits deceleration needs D_stop ≥ v²/(2a_max) + v·T_r (10.5 cm at 30 cm/s,
/// 50 cm/s²). Reversing is not protected: the sensors cover only the front ±60° (§9.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct ObstacleGuardParams {
    /// Apply the speed limit U_l while min d_r < D_l (4.14) [R-15].
    pub limit_enabled: bool,
    /// Apply the hard stop (forward cap 0) while min d_r < D_stop [A-7].
    pub stop_enabled: bool,
    /// D_l: activation distance of the limit (cm) [A-7].
    pub d_l_cm: f64,
    /// U_l: forward-speed limit while active (cm/s) [A-7]; 10 in simulation, 7 in the
    /// experiment.
    pub u_l_cm_s: f64,
    /// Constant U_l or the distance-scaled alternative [A-7].
    pub mode: GuardMode,
    /// D_stop: below this reading the forward cap is 0 (cm, measured from the sensor) [A-7].
    pub stop_distance_cm: f64,
}

impl Default for ObstacleGuardParams {
    fn default() -> Self {
        Self {
            limit_enabled: true,
            stop_enabled: true,
            d_l_cm: 20.0,
            u_l_cm_s: 10.0,
            mode: GuardMode::Constant,
            stop_distance_cm: 5.0,
        }
    }
}

impl ObstacleGuardParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "d-l-cm", self.d_l_cm, 0.1, 1_000.0);
        v.range(prefix, "u-l-cm-s", self.u_l_cm_s, 0.0, 500.0);
        v.range(
            prefix,
            "stop-distance-cm",
            self.stop_distance_cm,
            0.0,
            1_000.0,
        );
        if self.mode == GuardMode::Scaled && self.stop_distance_cm >= self.d_l_cm {
            v.push(
                join(prefix, "stop-distance-cm"),
                self.stop_distance_cm,
                format!(
                    "must be less than d-l-cm = {} when mode = \"scaled\"",
                    self.d_l_cm
                ),
            );
        }
    }
}

/// The remote speed limit near obstacles (§9.2, eq. 4.14).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleGuard {
    params: ObstacleGuardParams,
}

impl ObstacleGuard {
    /// Validates the parameters (field paths under `guard`).
    pub fn new(params: ObstacleGuardParams) -> Result<Self, Violations> {
        let mut v = Violations::new();
        params.validate("guard", &mut v);
        v.into_result()?;
        Ok(Self { params })
    }

    pub fn params(&self) -> &ObstacleGuardParams {
        &self.params
    }

    /// The nearest reading; a NaN reading (a failed sensor) counts as 0, so it stops the
    /// robot rather than being ignored.
    pub fn min_range_cm(ranges: &Ranges) -> f64 {
        ranges
            .iter()
            .map(|&d| if d.is_nan() { 0.0 } else { d })
            .fold(f64::INFINITY, f64::min)
    }

    /// The forward-speed cap for `RobotLoop::step` (cm/s): `f64::INFINITY` when no limit is
    /// active, U_l (4.14) while min d_r < D_l [R-15], 0 while min d_r < D_stop.
    pub fn forward_cap_cm_s(&self, ranges: &Ranges, v_max_cm_s: f64) -> f64 {
        let p = &self.params;
        let d = Self::min_range_cm(ranges);
        let mut cap = f64::INFINITY;
        if p.stop_enabled && d < p.stop_distance_cm {
            cap = 0.0;
        }
        if p.limit_enabled && d < p.d_l_cm {
            let u_l = match p.mode {
                GuardMode::Constant => p.u_l_cm_s,
                GuardMode::Scaled => {
                    let f = (d - p.stop_distance_cm) / (p.d_l_cm - p.stop_distance_cm);
                    v_max_cm_s * f.clamp(0.0, 1.0)
                }
            };
            cap = cap.min(u_l);
        }
        cap
    }
}

/// Shape of the life-time decay of eq. (4.17) [R-19].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decay {
    /// L = exp(−λ(t − t0)), the reading of Fig. 4.43.
    #[default]
    Exponential,
    /// L = max(0, 1 − (t − t0)/T_L) with T_L = t_life/(1 − L_th), so that a cell expires at
    /// the same t_life = ln(1/L_th)/λ as with exponential decay.
    Linear,
}

/// Radius of the hit point in eq. (4.16) [R-18].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HitRadius {
    /// R_s + d: the reading is measured from the sensor, mounted R_s from the centre.
    #[default]
    MountPlusRange,
    /// d alone: eq. (4.16) as printed (R_s = 0).
    RangeOnly,
}

/// Which time a hit's t0 is stamped with [A-10].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LifeClock {
    /// The local processing time (late packets still show up fresh).
    #[default]
    Local,
    /// The remote measurement time, mapped onto the local clock by the caller (late packets
    /// may arrive already expired).
    Remote,
}

/// Largest accepted `max-cells`: 2²² cells (each entry is reserved twice over, see
/// [`EnvironmentSupervisor::new`]).
pub const MAX_CELLS_LIMIT: usize = 1 << 22;

/// Parameters of the Virtual Environment Supervisor (§9.3–9.5, §11.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct SupervisorParams {
    /// δ of eq. (4.15): mismatch threshold |d_v − d_r| (cm) [A-8].
    pub delta_cm: f64,
    /// L_th of eq. (4.18) [A-9].
    pub l_th: f64,
    /// λ of eq. (4.17) (1/s) [A-9]; with L_th = 0.2, ln 5/3 gives t_life = 3 s.
    pub lambda_per_s: f64,
    /// Decay shape of eq. (4.17) [R-19].
    pub decay: Decay,
    /// Δc: cell side (cm) [R-18].
    pub cell_cm: f64,
    /// Radius of the hit point in eq. (4.16) [R-18].
    pub hit_radius: HitRadius,
    /// Capacity bound on stored hit cells. When full, the cell with the oldest hit is evicted
    /// (it has the lowest life, so expired cells go first) and counted in
    /// [`EnvironmentSupervisor::evicted_count`]. Finding the oldest costs one pass over the
    /// store, paid only by hits that arrive while it is full.
    pub max_cells: usize,
    /// Which time stamps t0 [A-10].
    pub life_clock: LifeClock,
}

impl Default for SupervisorParams {
    fn default() -> Self {
        Self {
            delta_cm: 5.0,
            l_th: 0.2,
            lambda_per_s: 5f64.ln() / 3.0,
            decay: Decay::Exponential,
            cell_cm: 1.0,
            hit_radius: HitRadius::MountPlusRange,
            max_cells: 65_536,
            life_clock: LifeClock::Local,
        }
    }
}

impl SupervisorParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "delta-cm", self.delta_cm, 0.0, 1_000.0);
        v.range(prefix, "l-th", self.l_th, 0.001, 0.999);
        v.range(prefix, "lambda-per-s", self.lambda_per_s, 0.001, 1_000.0);
        v.range(prefix, "cell-cm", self.cell_cm, 0.1, 100.0);
        v.range_int(
            prefix,
            "max-cells",
            i64::try_from(self.max_cells).unwrap_or(i64::MAX),
            1,
            MAX_CELLS_LIMIT as i64,
        );
    }

    /// t_life = ln(1/L_th)/λ: how long an unrefreshed hit keeps its cells occupied (s).
    pub fn t_life_s(&self) -> f64 {
        (1.0 / self.l_th).ln() / self.lambda_per_s
    }
}

/// A fixed hasher: iteration order, and so eviction and drawing order, depends only on the
/// inputs (the determinism contract), not on a per-process random seed.
type CellMap = HashMap<(i32, i32), i64, BuildHasherDefault<DefaultHasher>>;

/// The Virtual Environment Supervisor (§9.3–9.5): marks obstacles that the real sensors see
/// but the static virtual map lacks.
///
/// Postures and readings that are not finite are operating conditions: they mark nothing. The
/// local time may step (the operator's clock can jump); a cell's t0 never moves back.
///
/// ```
/// use teleop::env::{Map, RangeSensorParams};
/// use teleop::supervisor::{EnvironmentSupervisor, SupervisorParams};
/// use teleop::Pose;
///
/// let virtual_map = Map::empty(300.0, 150.0).unwrap();
/// let mut sup = EnvironmentSupervisor::new(virtual_map, RangeSensorParams::default(), SupervisorParams::default()).unwrap();
/// // The centre sensor sees something 20 cm ahead that the operator's map lacks (40 cm: nothing).
/// let pr = Pose::new(50.0, 75.0, 0.0);
/// assert_eq!(sup.on_feedback(pr, &[40.0, 40.0, 20.0, 40.0, 40.0], 0), 1);
/// // Its cell, at R_s + d = 4.5 + 20 cm ahead of the robot's centre, is shown as occupied...
/// assert!(sup.is_blocked_point(74.5, 75.0, 0));
/// // ...for the cell life-time t_life after the last hit (4.17).
/// let t_life_ns = (sup.t_life_s() * 1e9) as i64;
/// assert!(!sup.is_blocked_point(74.5, 75.0, t_life_ns + 1_000_000));
/// ```
#[derive(Debug, Clone)]
pub struct EnvironmentSupervisor {
    map: Map,
    sensors: RangeSensorParams,
    params: SupervisorParams,
    /// Hit cells (p, q) → t0 of their last hit (ns).
    cells: CellMap,
    life: LifeModel,
    last_virtual: Ranges,
    evicted: u64,
}

impl EnvironmentSupervisor {
    /// `map` is the static virtual map; d_v is always computed against it alone [R-17].
    /// Validates the parameters (field paths under `sensors` and `supervisor`) and reserves
    /// room for 2 × `max_cells` entries: the hash table then never has to grow, even after
    /// removals leave tombstones, because it can always rehash in place.
    pub fn new(
        map: Map,
        sensors: RangeSensorParams,
        params: SupervisorParams,
    ) -> Result<Self, Violations> {
        let mut v = Violations::new();
        sensors.validate("sensors", &mut v);
        params.validate("supervisor", &mut v);
        v.into_result()?;
        Ok(Self {
            map,
            sensors,
            cells: CellMap::with_capacity_and_hasher(2 * params.max_cells, Default::default()),
            last_virtual: [sensors.max_range_cm; N_SENSORS],
            life: LifeModel::new(&params),
            params,
            evicted: 0,
        })
    }

    pub fn map(&self) -> &Map {
        &self.map
    }

    pub fn params(&self) -> &SupervisorParams {
        &self.params
    }

    pub fn sensor_params(&self) -> &RangeSensorParams {
        &self.sensors
    }

    pub fn t_life_s(&self) -> f64 {
        self.params.t_life_s()
    }

    /// d_v of the last processed feedback.
    pub fn last_virtual_ranges(&self) -> &Ranges {
        &self.last_virtual
    }

    /// Cells evicted because the store was full (never silent: services should report it).
    pub fn evicted_count(&self) -> u64 {
        self.evicted
    }

    /// Stored hit cells, live or not yet expired by [`Self::expire`].
    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    /// One feedback (P_r(j), d_r(j)) processed at local time `now_ns`; returns the number
    /// of hits. Same as [`Self::on_feedback_at`] with the measurement time equal to `now_ns`.
    pub fn on_feedback(&mut self, pr: Pose, dr: &Ranges, now_ns: i64) -> usize {
        self.on_feedback_at(pr, dr, now_ns, now_ns)
    }

    /// One feedback: d_v = scan of the static map at P_r(j) [R-16], [R-17]; every sensor with
    /// d_r < D_max and |d_v − d_r| > δ (4.15) marks the cell of its hit point (4.16) with
    /// t0 = `local_now_ns` or `measured_ns` as [`LifeClock`] says [A-10]. A cell's t0 never
    /// moves back. Non-finite postures and readings mark nothing.
    pub fn on_feedback_at(
        &mut self,
        pr: Pose,
        dr: &Ranges,
        local_now_ns: i64,
        measured_ns: i64,
    ) -> usize {
        let t0 = match self.params.life_clock {
            LifeClock::Local => local_now_ns,
            LifeClock::Remote => measured_ns,
        };
        if !pr.is_finite() {
            return 0;
        }
        let dv = scan(&self.map, pr, &self.sensors);
        self.last_virtual = dv;
        let mut hits = 0;
        for (index, (&d_r, &d_v)) in dr.iter().zip(dv.iter()).enumerate() {
            // Written so that NaN fails both tests.
            let sees_something = d_r < self.sensors.max_range_cm;
            let mismatch = (d_v - d_r).abs() > self.params.delta_cm;
            if !(sees_something && mismatch) {
                continue;
            }
            let (x, y) = self.hit_point_cm(pr, index, d_r);
            self.mark(self.cell_of(x, y), t0);
            hits += 1;
        }
        hits
    }

    /// Hit point of eq. (4.16) for the sensor at array index k (m = k − 2) reading `d_cm` at
    /// posture `pr`: radius R_s + d or d [R-18] along θ_c + m·Δθ_s.
    pub fn hit_point_cm(&self, pr: Pose, index: usize, d_cm: f64) -> (f64, f64) {
        let d = d_cm.max(0.0);
        let r = match self.params.hit_radius {
            HitRadius::MountPlusRange => self.sensors.mount_radius_cm + d,
            HitRadius::RangeOnly => d,
        };
        let (s, c) = (pr.theta + self.sensors.axis_rad(index)).sin_cos();
        (pr.x + r * c, pr.y + r * s)
    }

    /// Cell (p, q) = (⌊x/Δc⌋, ⌊y/Δc⌋) of eq. (4.16); saturates far outside the i32 range.
    pub fn cell_of(&self, x_cm: f64, y_cm: f64) -> (i32, i32) {
        let c = self.params.cell_cm;
        ((x_cm / c).floor() as i32, (y_cm / c).floor() as i32)
    }

    fn mark(&mut self, cell: (i32, i32), t0: i64) {
        if let Some(t) = self.cells.get_mut(&cell) {
            *t = (*t).max(t0);
            return;
        }
        if self.cells.len() >= self.params.max_cells {
            // Oldest hit first; ties broken by cell index so the choice is deterministic.
            let oldest = self
                .cells
                .iter()
                .map(|(&k, &t)| (t, k))
                .min()
                .map(|(t, k)| (k, t));
            match oldest {
                // A hit older than everything stored (a late packet on the remote clock) is
                // the one to drop.
                Some((_, t)) if t > t0 => {
                    self.evicted += 1;
                    return;
                }
                Some((k, _)) => {
                    self.cells.remove(&k);
                    self.evicted += 1;
                }
                None => {}
            }
        }
        assert!(self.cells.len() < self.params.max_cells);
        self.cells.insert(cell, t0);
    }

    fn live(&self, cell: (i32, i32), now_ns: i64) -> bool {
        self.cells
            .get(&cell)
            .is_some_and(|&t0| self.life.live(t0, now_ns))
    }

    /// L_pq(t − t0_pq) of eq. (4.17) [R-19]; 0 for a cell never hit.
    pub fn life(&self, p: i32, q: i32, now_ns: i64) -> f64 {
        self.cells
            .get(&(p, q))
            .map_or(0.0, |&t0| self.life.at(t0, now_ns))
    }

    /// C_pq(t) of eq. (4.18) [R-20]: the largest life in the 3×3 neighbourhood exceeds L_th.
    pub fn occupied(&self, p: i32, q: i32, now_ns: i64) -> bool {
        NEIGHBOURHOOD
            .iter()
            .any(|&(a, b)| self.live((p.saturating_add(a), q.saturating_add(b)), now_ns))
    }

    /// C at the cell containing the point.
    pub fn is_blocked_point(&self, x_cm: f64, y_cm: f64, now_ns: i64) -> bool {
        let (p, q) = self.cell_of(x_cm, y_cm);
        self.occupied(p, q, now_ns)
    }

    /// Drops the cells whose life is ≤ L_th. Their own t0 no longer matters: decay is
    /// monotone, so a dead cell can only come back through a new hit, which re-inserts it.
    pub fn expire(&mut self, now_ns: i64) {
        let life = self.life;
        self.cells.retain(|_, &mut t0| life.live(t0, now_ns));
    }

    /// Calls `f(p, q)` once for every cell with C = 1 (the dilated set of eq. 4.18), for
    /// drawing and planning. Order depends only on the inputs. Cost: 81 lookups per live cell.
    pub fn for_each_occupied(&self, now_ns: i64, mut f: impl FnMut(i32, i32)) {
        for (&c, &t0) in &self.cells {
            if !self.life.live(t0, now_ns) {
                continue;
            }
            for &(a, b) in &NEIGHBOURHOOD {
                let n = (c.0.saturating_add(a), c.1.saturating_add(b));
                // Report n only from the smallest live cell around it, so once.
                let reported_before = NEIGHBOURHOOD.iter().any(|&(a2, b2)| {
                    let o = (n.0.saturating_add(a2), n.1.saturating_add(b2));
                    o < c && self.live(o, now_ns)
                });
                if !reported_before {
                    f(n.0, n.1);
                }
            }
        }
    }

    /// Calls `f(p, q, t0_ns)` for every stored hit cell (for logs and life-time plots).
    pub fn for_each_cell(&self, mut f: impl FnMut(i32, i32, i64)) {
        for (&(p, q), &t0) in &self.cells {
            f(p, q, t0);
        }
    }

    /// Forgets every cell (a new run on the same map).
    pub fn clear(&mut self) {
        self.cells.clear();
    }
}

/// The decay law of eq. (4.17) [R-19] with its threshold, apart from the cell store so that
/// `retain` can evaluate it while the store is borrowed mutably.
#[derive(Debug, Clone, Copy)]
struct LifeModel {
    decay: Decay,
    lambda_per_s: f64,
    /// T_L of the linear decay, t_life/(1 − L_th).
    linear_span_s: f64,
    l_th: f64,
}

impl LifeModel {
    fn new(p: &SupervisorParams) -> Self {
        Self {
            decay: p.decay,
            lambda_per_s: p.lambda_per_s,
            linear_span_s: p.t_life_s() / (1.0 - p.l_th),
            l_th: p.l_th,
        }
    }

    fn at(&self, t0_ns: i64, now_ns: i64) -> f64 {
        // A query before the hit (out-of-order stamps) sees the full life.
        let dt_s = ns_to_s(now_ns.saturating_sub(t0_ns)).max(0.0);
        match self.decay {
            Decay::Exponential => (-self.lambda_per_s * dt_s).exp(),
            Decay::Linear => (1.0 - dt_s / self.linear_span_s).max(0.0),
        }
    }

    fn live(&self, t0_ns: i64, now_ns: i64) -> bool {
        self.at(t0_ns, now_ns) > self.l_th
    }
}

const NEIGHBOURHOOD: [(i32, i32); 9] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (0, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Twist;
    use crate::robot::{RobotLoop, RobotParams};
    use crate::time::s_to_ns;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;

    const D_MAX: f64 = 40.0;

    fn sup_with(map: Map, params: SupervisorParams) -> EnvironmentSupervisor {
        EnvironmentSupervisor::new(map, RangeSensorParams::default(), params).unwrap()
    }

    fn sup(map: Map) -> EnvironmentSupervisor {
        sup_with(map, SupervisorParams::default())
    }

    fn room() -> Map {
        Map::empty(312.0, 153.0).unwrap()
    }

    /// The static map plus one box the local map lacks (x 150..160, y 60..90).
    fn room_with_box() -> Map {
        Map::builder(312.0, 153.0)
            .rect(150.0, 60.0, 10.0, 30.0)
            .build()
            .unwrap()
    }

    fn occupied_set(s: &EnvironmentSupervisor, now_ns: i64) -> Vec<(i32, i32)> {
        let mut v = Vec::new();
        s.for_each_occupied(now_ns, |p, q| v.push((p, q)));
        v
    }

    fn ms(t: i64) -> i64 {
        t * 1_000_000
    }

    #[test]
    fn params_defaults_validate_and_parse_kebab_case() {
        let mut v = Violations::new();
        SupervisorParams::default().validate("supervisor", &mut v);
        ObstacleGuardParams::default().validate("guard", &mut v);
        assert!(v.is_empty(), "{v}");
        let p: SupervisorParams = toml::from_str(
            "decay = \"linear\"\nhit-radius = \"range-only\"\nlife-clock = \"remote\"\nmax-cells = 100\n",
        )
        .unwrap();
        assert_eq!(p.decay, Decay::Linear);
        assert_eq!(p.hit_radius, HitRadius::RangeOnly);
        assert_eq!(p.life_clock, LifeClock::Remote);
        assert_eq!(p.max_cells, 100);
        assert_eq!(p.delta_cm, 5.0);
        let e = toml::from_str::<SupervisorParams>("lamda-per-s = 1.0").unwrap_err();
        assert!(e.to_string().contains("lamda-per-s"), "{e}");
        let g: ObstacleGuardParams =
            toml::from_str("mode = \"scaled\"\nstop-enabled = false\n").unwrap();
        assert_eq!(g.mode, GuardMode::Scaled);
        assert!(!g.stop_enabled && g.limit_enabled);
    }

    #[test]
    fn params_out_of_range_are_named() {
        let bad = SupervisorParams {
            l_th: 1.0,
            max_cells: 0,
            ..Default::default()
        };
        let e = EnvironmentSupervisor::new(room(), RangeSensorParams::default(), bad).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("supervisor.l-th = 1: must be between"), "{s}");
        assert!(s.contains("supervisor.max-cells = 0"), "{s}");
        let g = ObstacleGuardParams {
            mode: GuardMode::Scaled,
            stop_distance_cm: 25.0,
            ..Default::default()
        };
        let s = ObstacleGuard::new(g).unwrap_err().to_string();
        assert!(
            s.contains("guard.stop-distance-cm = 25: must be less than d-l-cm"),
            "{s}"
        );
    }

    #[test]
    fn t_life_default_is_three_seconds() {
        assert!((SupervisorParams::default().t_life_s() - 3.0).abs() < 1e-12);
    }

    #[test]
    fn guard_constant_caps_at_u_l_below_d_l_and_stops_below_d_stop() {
        let g = ObstacleGuard::new(ObstacleGuardParams::default()).unwrap();
        let at = |d: f64| g.forward_cap_cm_s(&[D_MAX, d, D_MAX, D_MAX, D_MAX], 30.0);
        assert_eq!(at(25.0), f64::INFINITY);
        assert_eq!(at(20.0), f64::INFINITY, "D_l itself is not below D_l");
        assert_eq!(at(19.9), 10.0);
        assert_eq!(at(5.0), 10.0);
        assert_eq!(at(4.9), 0.0);
        assert_eq!(at(f64::NAN), 0.0, "a failed sensor stops the robot");
    }

    #[test]
    fn guard_stop_works_with_limit_disabled_and_both_can_be_off() {
        let p = ObstacleGuardParams {
            limit_enabled: false,
            ..Default::default()
        };
        let g = ObstacleGuard::new(p).unwrap();
        let r = |d: f64| [d, D_MAX, D_MAX, D_MAX, D_MAX];
        assert_eq!(g.forward_cap_cm_s(&r(15.0), 30.0), f64::INFINITY);
        assert_eq!(g.forward_cap_cm_s(&r(4.0), 30.0), 0.0);
        let g = ObstacleGuard::new(ObstacleGuardParams {
            stop_enabled: false,
            ..p
        })
        .unwrap();
        assert_eq!(g.forward_cap_cm_s(&r(1.0), 30.0), f64::INFINITY);
    }

    #[test]
    fn guard_scaled_interpolates_between_d_stop_and_d_l() {
        let g = ObstacleGuard::new(ObstacleGuardParams {
            mode: GuardMode::Scaled,
            ..Default::default()
        })
        .unwrap();
        let at = |d: f64| g.forward_cap_cm_s(&[D_MAX, D_MAX, d, D_MAX, D_MAX], 30.0);
        assert!((at(12.5) - 15.0).abs() < 1e-12);
        assert!((at(19.0) - 28.0).abs() < 1e-12);
        assert_eq!(at(5.0), 0.0);
        assert_eq!(at(2.0), 0.0);
        assert_eq!(at(30.0), f64::INFINITY);
    }

    /// Drives the robot loop at full speed towards a wall with the guard in the loop; returns
    /// (ticks with min d_r < D_l, whether it ever collided, final centre reading).
    fn drive_at_wall(guard: ObstacleGuardParams, check_p20: bool) -> (usize, bool, f64) {
        let map = Map::builder(312.0, 153.0)
            .rect(200.0, 0.0, 20.0, 153.0)
            .build()
            .unwrap();
        let sensors = RangeSensorParams::default();
        let g = ObstacleGuard::new(guard).unwrap();
        let rp = RobotParams::table_4_4();
        let mut robot = RobotLoop::new(rp, Pose::new(50.0, 76.5, 0.0));
        let (mut limited, mut collided) = (0, false);
        let mut last = [D_MAX; N_SENSORS];
        for _ in 0..600 {
            let r = scan(&map, robot.pose(), &sensors);
            last = r;
            let cap = g.forward_cap_cm_s(&r, rp.v_max_cm_s);
            robot.step(Twist::new(30.0, 0.0), cap);
            if ObstacleGuard::min_range_cm(&r) < guard.d_l_cm {
                limited += 1;
                if check_p20 {
                    assert!(robot.twist().v <= guard.u_l_cm_s, "v = {}", robot.twist().v);
                }
            }
            collided |= map.collides(robot.pose(), rp.body_cm);
        }
        (limited, collided, last[2])
    }

    /// P20 (third part): the velocity never exceeds U_l while min d_r < D_l, in the closed
    /// loop of scan → guard → robot loop; with the hard stop the robot halts without contact.
    #[test]
    fn guard_p20_robot_never_exceeds_u_l_near_obstacle() {
        let (limited, collided, last) = drive_at_wall(ObstacleGuardParams::default(), true);
        assert!(limited > 100, "the limit was active for {limited} ticks");
        assert!(!collided);
        assert!((4.4..5.0).contains(&last), "stopped at reading {last}");
    }

    #[test]
    fn guard_without_stop_robot_reaches_wall() {
        let p = ObstacleGuardParams {
            stop_enabled: false,
            ..Default::default()
        };
        let (_, collided, _) = drive_at_wall(p, true);
        assert!(collided, "the limit alone only slows the robot down");
    }

    #[test]
    fn guard_stop_alone_halts_full_speed_robot_before_wall() {
        let p = ObstacleGuardParams {
            limit_enabled: false,
            ..Default::default()
        };
        let (_, collided, last) = drive_at_wall(p, false);
        assert!(!collided);
        assert!((3.4..5.0).contains(&last), "stopped at reading {last}");
    }

    /// P18: real map = virtual map and exact posture: no cell is ever created (random
    /// postures anywhere in a furnished map).
    #[test]
    fn supervisor_p18_matching_maps_create_no_cells_random_poses() {
        let map = Map::builder(312.0, 153.0)
            .rect(100.0, 40.0, 20.0, 30.0)
            .circle(200.0, 100.0, 10.0)
            .segment(250.0, 20.0, 290.0, 60.0)
            .build()
            .unwrap();
        let mut s = sup(map.clone());
        let mut rng = rand_pcg::Pcg64::seed_from_u64(18);
        let mut fed = 0;
        for k in 0..5_000 {
            let pose = Pose::new(
                rng.random_range(0.0..312.0),
                rng.random_range(0.0..153.0),
                rng.random_range(-PI..PI),
            );
            if map.collides(pose, 7.5) {
                continue;
            }
            let dr = scan(&map, pose, s.sensor_params());
            assert_eq!(s.on_feedback(pose, &dr, ms(400 * k)), 0, "at {pose:?}");
            fed += 1;
        }
        assert!(fed > 3_000);
        assert_eq!(s.cell_count(), 0);
    }

    /// P18 along a driven trajectory: random commands through the robot loop, feedback every
    /// T = 0.4 s, never a cell.
    #[test]
    fn supervisor_p18_matching_maps_create_no_cells_while_driving() {
        let map = Map::builder(312.0, 153.0)
            .rect(100.0, 40.0, 20.0, 30.0)
            .circle(200.0, 100.0, 10.0)
            .build()
            .unwrap();
        let mut s = sup(map.clone());
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1818);
        let mut robot = RobotLoop::new(RobotParams::table_4_4(), Pose::new(50.0, 76.0, 0.0));
        let mut target = Twist::ZERO;
        let mut seen = 0;
        for tick in 0..8_000i64 {
            if tick % 8 == 0 {
                target = Twist::new(rng.random_range(-10.0..30.0), rng.random_range(-3.0..3.0));
                let pose = robot.pose();
                let dr = scan(&map, pose, s.sensor_params());
                seen += dr.iter().filter(|&&d| d < D_MAX).count();
                assert_eq!(s.on_feedback(pose, &dr, ms(50 * tick)), 0);
            }
            let before = robot.pose();
            robot.step(target, f64::INFINITY);
            if map.collides(robot.pose(), 7.5) {
                robot.set_pose(before);
                robot.halt();
            }
        }
        assert!(seen > 100, "the sensors saw obstacles {seen} times");
        assert_eq!(s.cell_count(), 0);
    }

    proptest! {
        /// P18 for any posture and any heading in a map with an obstacle of each kind.
        #[test]
        fn supervisor_p18_no_cells_any_pose(x in 0.0..312.0f64, y in 0.0..153.0f64, th in -PI..PI) {
            let map = Map::builder(312.0, 153.0)
                .rect(100.0, 40.0, 20.0, 30.0)
                .circle(200.0, 100.0, 10.0)
                .segment(250.0, 20.0, 290.0, 60.0)
                .build()
                .unwrap();
            let pose = Pose::new(x, y, th);
            prop_assume!(!map.collides(pose, 7.5));
            let mut s = sup(map.clone());
            let dr = scan(&map, pose, s.sensor_params());
            prop_assert_eq!(s.on_feedback(pose, &dr, 0), 0);
            prop_assert_eq!(s.cell_count(), 0);
        }
    }

    /// Robot at (130, 75) facing the unmodelled box 15.5 cm ahead of its centre sensor.
    fn box_in_view() -> (Pose, Ranges) {
        let pose = Pose::new(130.0, 75.0, 0.0);
        let dr = scan(&room_with_box(), pose, &RangeSensorParams::default());
        (pose, dr)
    }

    fn hit_cells(s: &EnvironmentSupervisor, pose: Pose, dr: &Ranges) -> Vec<(i32, i32)> {
        (0..N_SENSORS)
            .filter(|&k| dr[k] < D_MAX)
            .map(|k| {
                let (x, y) = s.hit_point_cm(pose, k, dr[k]);
                s.cell_of(x, y)
            })
            .collect()
    }

    fn p19(decay: Decay) {
        let mut s = sup_with(
            room(),
            SupervisorParams {
                decay,
                ..Default::default()
            },
        );
        let (pose, dr) = box_in_view();
        assert_eq!(dr[0], D_MAX);
        assert_eq!(dr[4], D_MAX);
        assert!((dr[2] - 15.5).abs() < 1e-9, "{dr:?}");
        let cells = hit_cells(&s, pose, &dr);
        assert_eq!(cells.len(), 3);
        assert!(cells.contains(&(150, 75)), "{cells:?}");
        // Kept in view for 10 s, refreshed every T = 0.4 s: marked throughout.
        let period = s_to_ns(0.4);
        let mut last_hit = 0;
        for k in 0..=25i64 {
            let t = k * period;
            assert_eq!(s.on_feedback(pose, &dr, t), 3);
            last_hit = t;
            for &(p, q) in &cells {
                assert!(s.occupied(p, q, t));
                assert!(
                    s.occupied(p, q, t + period - 1),
                    "just before the next feedback"
                );
            }
            s.expire(t);
        }
        // Turned away: the readings now match the static map.
        let away = Pose::new(130.0, 75.0, PI);
        let dr_away = scan(&room(), away, s.sensor_params());
        let t_life = s_to_ns(s.t_life_s());
        assert_eq!(t_life, s_to_ns(3.0));
        let mut t = last_hit + period;
        while t < last_hit + t_life - ms(1) {
            assert_eq!(s.on_feedback(away, &dr_away, t), 0);
            t += period;
        }
        let eps = ms(1);
        for &(p, q) in &cells {
            assert!(
                s.occupied(p, q, last_hit + t_life - eps),
                "{decay:?} {p},{q}"
            );
            assert!(
                !s.occupied(p, q, last_hit + t_life + eps),
                "{decay:?} {p},{q}"
            );
        }
        s.expire(last_hit + t_life - eps);
        assert_eq!(s.cell_count(), 3);
        s.expire(last_hit + t_life + eps);
        assert_eq!(s.cell_count(), 0);
    }

    /// P19: a static unmodelled obstacle kept in view stays marked; once out of view its cells
    /// clear exactly t_life = ln(1/L_th)/λ after the last hit (exponential decay, 4.17).
    #[test]
    fn supervisor_p19_kept_in_view_stays_then_clears_at_t_life() {
        p19(Decay::Exponential);
    }

    /// P19 with the linear alternative of [R-19]: the same t_life by construction.
    #[test]
    fn supervisor_p19_linear_decay_clears_at_same_t_life() {
        p19(Decay::Linear);
    }

    #[test]
    fn supervisor_life_decays_per_4_17() {
        let mut s = sup(room());
        s.on_feedback(
            Pose::new(100.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            0,
        );
        assert_eq!(s.life(115, 50, 0), 1.0);
        let l = s.life(115, 50, s_to_ns(1.5));
        assert!((l - 5f64.powf(-0.5)).abs() < 1e-12, "{l}");
        assert_eq!(s.life(116, 50, 0), 0.0, "never hit");
    }

    /// P20 (first part): an isolated hit marks exactly its 3×3 neighbourhood, 9 cells.
    #[test]
    fn supervisor_p20_isolated_hit_marks_exactly_3x3() {
        let mut s = sup(room());
        let n = s.on_feedback(
            Pose::new(100.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            0,
        );
        assert_eq!(n, 1);
        assert_eq!(s.cell_count(), 1);
        // x_h = 100.5 + 4.5 + 10.2 = 115.2 → cell (115, 50).
        let mut got = occupied_set(&s, ms(10));
        got.sort_unstable();
        let mut want = Vec::new();
        for p in 114..=116 {
            for q in 49..=51 {
                want.push((p, q));
            }
        }
        assert_eq!(got, want);
        assert!(!s.occupied(113, 50, 0) && !s.occupied(117, 50, 0) && !s.occupied(115, 52, 0));
        assert!(s.is_blocked_point(116.9, 51.9, 0));
        assert!(!s.is_blocked_point(117.0, 50.0, 0));
    }

    #[test]
    fn supervisor_for_each_occupied_reports_overlapping_neighbourhoods_once() {
        let mut s = sup(room());
        s.on_feedback(
            Pose::new(100.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            0,
        );
        s.on_feedback(
            Pose::new(101.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            0,
        );
        let mut got = occupied_set(&s, 0);
        let n = got.len();
        got.sort_unstable();
        got.dedup();
        assert_eq!(n, got.len(), "duplicates");
        assert_eq!(n, 12, "two adjacent 3×3 blocks");
        // A dead cell contributes nothing.
        let mut s2 = sup(room());
        s2.on_feedback(
            Pose::new(100.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            0,
        );
        s2.on_feedback(
            Pose::new(101.5, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            ms(2000),
        );
        assert_eq!(occupied_set(&s2, ms(3500)).len(), 9);
    }

    /// P20 (second part): readings with d_r = D_max, or with |d_v − d_r| ≤ δ, create nothing.
    #[test]
    fn supervisor_p20_no_hit_for_d_max_or_small_mismatch() {
        // The static map has a box the real world lacks: d_v < D_max = d_r (a phantom).
        let mut s = sup(room_with_box());
        let (pose, _) = box_in_view();
        assert_eq!(s.on_feedback(pose, &[D_MAX; N_SENSORS], 0), 0);
        assert!(s.last_virtual_ranges()[2] < 20.0);
        // d_r within δ of d_v.
        let dv = *s.last_virtual_ranges();
        let shifted = |by: f64| dv.map(|d| if d < D_MAX { d + by } else { d });
        assert_eq!(s.on_feedback(pose, &shifted(4.99), 0), 0);
        assert_eq!(s.on_feedback(pose, &shifted(-4.99), 0), 0);
        assert_eq!(s.cell_count(), 0);
        // Just beyond δ: the test can fail.
        assert_eq!(s.on_feedback(pose, &shifted(-5.01), 0), 3);
        // NaN readings are neither "seen" nor a mismatch.
        let mut s = sup(room());
        assert_eq!(s.on_feedback(pose, &[f64::NAN; N_SENSORS], 0), 0);
        assert_eq!(
            s.on_feedback(Pose::new(f64::NAN, 0.0, 0.0), &[1.0; N_SENSORS], 0),
            0
        );
    }

    /// [R-17]: d_v ignores the supervisor's own cells, so an obstacle in view is hit again on
    /// every feedback and its cells outlive the first t_life.
    #[test]
    fn supervisor_r17_refresh_uses_static_map() {
        let mut s = sup(room());
        let (pose, dr) = box_in_view();
        assert_eq!(s.on_feedback(pose, &dr, 0), 3);
        assert_eq!(s.on_feedback(pose, &dr, s_to_ns(2.5)), 3);
        assert!(s.occupied(150, 75, s_to_ns(5.0)));
        assert!(!s.occupied(150, 75, s_to_ns(5.6)));
    }

    /// Eq. (4.16) by hand: P_r = (50, 60, 30°), sensor m = +1 (axis 30°), d = 21 cm, so the
    /// ray points at 60°.
    #[test]
    fn supervisor_hit_point_matches_4_16_by_hand() {
        let pr = Pose::new(50.0, 60.0, PI / 6.0);
        let s = sup(room());
        // R_s + d = 25.5: (50 + 25.5·0.5, 60 + 25.5·√3/2) = (62.75, 82.0836).
        let (x, y) = s.hit_point_cm(pr, 3, 21.0);
        assert!((x - 62.75).abs() < 1e-12 && (y - 82.083_647_796_503_2).abs() < 1e-9);
        assert_eq!(s.cell_of(x, y), (62, 82));
        // Thesis-literal R_s = 0: (60.5, 78.1865).
        let lit = sup_with(
            room(),
            SupervisorParams {
                hit_radius: HitRadius::RangeOnly,
                cell_cm: 2.0,
                ..Default::default()
            },
        );
        let (x, y) = lit.hit_point_cm(pr, 3, 21.0);
        assert!((x - 60.5).abs() < 1e-12 && (y - 78.186_533_479_473_2).abs() < 1e-9);
        assert_eq!(lit.cell_of(x, y), (30, 39), "2 cm cells");
        // And through on_feedback.
        let mut s = s;
        assert_eq!(s.on_feedback(pr, &[D_MAX, D_MAX, D_MAX, 21.0, D_MAX], 7), 1);
        assert_eq!(s.life(62, 82, 7), 1.0);
        assert_eq!(s.cell_of(-0.5, -1.0), (-1, -1), "floor, not truncation");
    }

    /// The store never exceeds max-cells; when full the oldest hit goes and is counted.
    #[test]
    fn supervisor_capacity_bound_evicts_oldest() {
        let mut s = sup_with(
            room(),
            SupervisorParams {
                max_cells: 10,
                ..Default::default()
            },
        );
        for k in 0..20 {
            let pose = Pose::new(50.5 + 3.0 * k as f64, 50.5, 0.0);
            s.on_feedback(pose, &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX], ms(k));
            assert!(s.cell_count() <= 10);
        }
        assert_eq!(s.cell_count(), 10);
        assert_eq!(s.evicted_count(), 10);
        let mut oldest = i64::MAX;
        s.for_each_cell(|_, _, t0| oldest = oldest.min(t0));
        assert_eq!(oldest, ms(10));
        // Refreshing a stored cell evicts nothing.
        s.on_feedback(
            Pose::new(50.5 + 57.0, 50.5, 0.0),
            &[D_MAX, D_MAX, 10.2, D_MAX, D_MAX],
            ms(30),
        );
        assert_eq!(s.evicted_count(), 10);
    }

    #[test]
    fn supervisor_remote_clock_stamps_measurement_time() {
        let hit = [D_MAX, D_MAX, 10.2, D_MAX, D_MAX];
        let pose = Pose::new(100.5, 50.5, 0.0);
        let mut remote = sup_with(
            room(),
            SupervisorParams {
                life_clock: LifeClock::Remote,
                ..Default::default()
            },
        );
        remote.on_feedback_at(pose, &hit, s_to_ns(10.0), s_to_ns(9.0));
        assert!(remote.occupied(115, 50, s_to_ns(11.99)));
        assert!(!remote.occupied(115, 50, s_to_ns(12.01)));
        // A late, older packet does not move t0 back.
        remote.on_feedback_at(pose, &hit, s_to_ns(10.5), s_to_ns(8.0));
        assert!(remote.occupied(115, 50, s_to_ns(11.99)));
        let mut local = sup(room());
        local.on_feedback_at(pose, &hit, s_to_ns(10.0), s_to_ns(9.0));
        assert!(local.occupied(115, 50, s_to_ns(12.99)));
    }

    #[test]
    fn supervisor_same_inputs_same_output_order() {
        let run = || {
            let mut s = sup(room());
            let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
            for k in 0..200 {
                let pose = Pose::new(
                    rng.random_range(20.0..290.0),
                    rng.random_range(20.0..130.0),
                    rng.random_range(-PI..PI),
                );
                let dr = [(); N_SENSORS].map(|_| rng.random_range(0.0..45.0));
                s.on_feedback(pose, &dr, ms(10 * k));
            }
            occupied_set(&s, ms(2000))
        };
        let a = run();
        assert!(a.len() > 100);
        assert_eq!(a, run());
    }
}
