//! Grid path planner for the waypoint operator (spec §9 context; not a thesis algorithm): an
//! inflated occupancy grid with a clearance field, A* (8-connected, octile heuristic, costs that
//! favour clearance) and line-of-sight smoothing into a short polyline of waypoints.
//!
//! The planner stands in for the judgement of a person at the local site who drives the virtual
//! robot around what they can see: the static virtual map plus the obstacle cells shown by the
//! Environment Supervisor. Obstacle knowledge comes in through a point predicate and a point
//! list, so this module depends on no map type.
//!
//! Everything is allocated in [`GridPlanner::new`] for one map size. [`GridPlanner::plan`],
//! [`GridPlanner::add_blocked_point`] and [`GridPlanner::clear_extra`] never allocate; every
//! loop has a bound (cells, kernel size, `max-expansions`). This module must never read a clock,
//! do I/O or log.
//!
//! Geometry: cell (ix, iy) is the square [ix·r, (ix+1)·r) × [iy·r, (iy+1)·r), r the resolution.
//! An *obstacle cell* is one in which any sample of the predicate (at `obstacle-sample-cm`
//! spacing) or any added point is blocked. The *clearance* of a cell is the exact smallest
//! distance between any point of that cell and any point of any obstacle cell or of the outside of
//! the map (square-to-square distance). A cell is *free* when its clearance is at least
//! `inflation-cm`. Since every point of a free cell is then at least `inflation-cm` from every
//! obstacle cell, a polyline that only crosses free cells keeps that distance from the obstacles
//! too, provided the true obstacles lie inside obstacle cells (true when the obstacle map is made
//! of cells at least as fine as `obstacle-sample-cm` and aligned with it, e.g. the 1 cm map of
//! spec §9.4 with the default 2 cm resolution).

use crate::validate::Violations;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fmt;

/// Fixed-point scale of A* costs: 1 cm of path costs 1000 units, so the open list orders on
/// integers and ties break the same way on every machine.
const COST_PER_CM: f64 = 1000.0;

/// Upper bound on the number of grid cells, so indices fit in `u32` and memory stays bounded
/// (4 Mi cells at 2 cm is a 40 m × 40 m map).
pub const MAX_CELLS: usize = 1 << 22;

/// Cell flag: blocked by the static map (sampled in [`GridPlanner::set_obstacles`]).
const FLAG_STATIC: u8 = 1;
/// Cell flag: blocked by an added point (supervisor cell) since the last [`GridPlanner::clear_extra`].
const FLAG_EXTRA: u8 = 2;

/// 8-connected neighbour offsets, orthogonal first; the order fixes tie-breaking.
const NEIGHBOURS: [(i32, i32); 8] = [
    (1, 0),
    (0, 1),
    (-1, 0),
    (0, -1),
    (1, 1),
    (-1, 1),
    (-1, -1),
    (1, -1),
];

/// Parameters of the [`GridPlanner`]. None of them is in the thesis: they are the planner's own
/// choices, documented with their reasons.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct PlannerParams {
    /// Side of a planning cell (cm). 2 cm: twice the 1 cm supervisor cell (spec §9.4 ), so
    /// 312 × 153 cm is 156 × 77 cells and a plan takes well under a millisecond.
    pub resolution_cm: f64,
    /// Clearance every free cell keeps from every obstacle cell (cm). Default 9.5: the body's
    /// half-diagonal 7.5/√2 = 5.3 cm (Table 4.4) plus 4.2 cm for the pure-pursuit corner cut and
    /// the estimator's posture corrections.
    pub inflation_cm: f64,
    /// Spacing of the samples of the blocked predicate inside each cell (cm). 1 cm puts one
    /// sample in every 1 cm map cell, so no obstacle cell of the virtual map is missed.
    pub obstacle_sample_cm: f64,
    /// Width of the band beyond the inflation in which steps cost more, so that A* prefers the
    /// middle of wide corridors over hugging the inflation edge (cm).
    pub clearance_cm: f64,
    /// Extra cost factor of a step at the inflation edge, falling linearly to 0 at
    /// `inflation-cm + clearance-cm`: a step there costs (1 + weight) times its length.
    pub clearance_weight: f64,
    /// Extra cost factor of a step into an inflated (non-free) cell while escaping from a start
    /// inside the inflation, scaled by how deep the cell lies: (1 + clearance-weight +
    /// escape-weight·(1 − clearance/inflation)). Large, so the escape takes the shortest way out
    /// through the cells farthest from the obstacles.
    pub escape_weight: f64,
    /// How far from the start (cm) a plan that starts inside the inflation may run through
    /// inflated cells. Bounds the escape, so a start next to a wall cannot slide along the wall's
    /// inflation into places that are closed to a free start.
    pub escape_radius_cm: f64,
    /// Bound on A* expansions per plan; each cell is expanded at most once, so the effective
    /// bound is min(this, number of cells).
    pub max_expansions: u32,
}

impl Default for PlannerParams {
    fn default() -> Self {
        Self {
            resolution_cm: 2.0,
            inflation_cm: 9.5,
            obstacle_sample_cm: 1.0,
            clearance_cm: 10.0,
            clearance_weight: 1.0,
            escape_weight: 10.0,
            escape_radius_cm: 20.0,
            max_expansions: 100_000,
        }
    }
}

impl PlannerParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "resolution-cm", self.resolution_cm, 0.25, 50.0);
        v.range(prefix, "inflation-cm", self.inflation_cm, 0.0, 200.0);
        // Coarser sampling than the cell is allowed but cannot be finer than 1/64 of a cell.
        v.range(
            prefix,
            "obstacle-sample-cm",
            self.obstacle_sample_cm,
            self.resolution_cm / 64.0,
            self.resolution_cm.max(0.25),
        );
        v.range(prefix, "clearance-cm", self.clearance_cm, 0.0, 200.0);
        v.range(
            prefix,
            "clearance-weight",
            self.clearance_weight,
            0.0,
            100.0,
        );
        v.range(prefix, "escape-weight", self.escape_weight, 0.0, 1000.0);
        v.range(
            prefix,
            "escape-radius-cm",
            self.escape_radius_cm,
            0.0,
            1000.0,
        );
        v.range_int(
            prefix,
            "max-expansions",
            i64::from(self.max_expansions),
            1,
            MAX_CELLS as i64,
        );
    }
}

/// Cells of the planner's grid for a `width_cm × height_cm` map at `resolution_cm` (saturating).
pub fn cells_for(resolution_cm: f64, width_cm: f64, height_cm: f64) -> usize {
    let n = |side: f64| (side / resolution_cm).ceil() as usize;
    n(width_cm).saturating_mul(n(height_cm))
}

/// The finest resolution, in steps of 0.01 cm, at which a `width_cm × height_cm` map fits in
/// [`MAX_CELLS`]: what to tell a person whose map is too large.
pub fn finest_resolution_cm(width_cm: f64, height_cm: f64) -> f64 {
    let mut r = ((width_cm * height_cm / MAX_CELLS as f64).sqrt() * 100.0).ceil() / 100.0;
    // At most a few steps: the square-root estimate is below the answer by under 0.01 cm per
    // cell row of rounding; the bound keeps the loop finite for any input.
    for _ in 0..1000 {
        if cells_for(r, width_cm, height_cm) <= MAX_CELLS {
            break;
        }
        r = ((r + 0.01) * 100.0).round() / 100.0;
    }
    r
}

/// Why [`GridPlanner::try_new`] refused a map size.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PlannerCreateError {
    /// The parameters broke a range rule of [`PlannerParams::validate`].
    #[error("planner parameters out of range (see PlannerParams::validate)")]
    InvalidParams,
    /// Width or height is not a positive finite number of centimetres.
    #[error("map size {width_cm} × {height_cm} cm: both must be positive and finite")]
    InvalidSize { width_cm: f64, height_cm: f64 },
    /// The map has more cells than [`MAX_CELLS`] at this resolution.
    #[error("map needs {cells} cells, more than the bound {MAX_CELLS}; raise resolution-cm")]
    TooManyCells { cells: usize },
}

/// Why a plan failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    /// The start is not a finite point inside the map.
    #[error("start is outside the map")]
    StartOutsideMap,
    /// The goal is not a finite point inside the map.
    #[error("goal is outside the map")]
    GoalOutsideMap,
    /// The goal lies in an obstacle or its inflation.
    #[error("goal is inside an obstacle or its inflation")]
    GoalBlocked,
    /// Every cell reachable from the start was searched without reaching the goal.
    #[error("no path from start to goal")]
    NoPath,
    /// The search stopped at `max-expansions` before reaching the goal.
    #[error("search stopped after max-expansions cells")]
    ExpansionLimit,
}

/// What the last plan did, for tests and statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PlanStats {
    /// Cells expanded (closed) by A*.
    pub expansions: u32,
    /// Cells on the A* path, start and goal cells included (0 when the plan failed).
    pub path_cells: u32,
    /// Waypoints after smoothing, start and goal included (0 when the plan failed).
    pub waypoints: u32,
}

/// One entry of the A* open list: (f, h, cell), smallest first.
type OpenEntry = Reverse<(u64, u64, u32)>;

/// The grid planner: occupancy, clearance field and all A* buffers for one map size.
pub struct GridPlanner {
    params: PlannerParams,
    width_cm: f64,
    height_cm: f64,
    nx: usize,
    ny: usize,
    /// `inflation-cm + clearance-cm`: clearance values are capped here (no cost beyond it).
    cap_cm: f32,
    /// FLAG_STATIC / FLAG_EXTRA per cell.
    flags: Vec<u8>,
    /// Clearance of each cell from the static obstacles and the map border (cm, capped).
    static_clearance: Vec<f32>,
    /// Clearance from static and added obstacles (cm, capped): what planning uses.
    clearance: Vec<f32>,
    /// Offsets (dx, dy) with their square-to-square distance below the cap.
    kernel: Vec<(i32, i32, f32)>,
    g: Vec<u64>,
    parent: Vec<u32>,
    closed: Vec<bool>,
    open: BinaryHeap<OpenEntry>,
    path_cells: Vec<u32>,
    waypoints: Vec<(f64, f64)>,
    extra_cells: u32,
    stats: PlanStats,
}

impl fmt::Debug for GridPlanner {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The buffers are large; show the shape and the last result only.
        f.debug_struct("GridPlanner")
            .field("params", &self.params)
            .field("cells", &(self.nx, self.ny))
            .field("extra_cells", &self.extra_cells)
            .field("waypoints", &self.waypoints)
            .field("stats", &self.stats)
            .finish()
    }
}

/// Where one A* search or segment check may go.
#[derive(Debug, Clone, Copy)]
struct Mode {
    /// The start cell is not free: inflated cells near the start are allowed (escape).
    escape: bool,
    start: (f64, f64),
    start_cell: usize,
}

impl GridPlanner {
    /// Allocates the planner for a `width_cm × height_cm` map with no obstacles.
    ///
    /// # Panics
    /// When [`GridPlanner::try_new`] fails: the map size and parameters come from validated
    /// configuration, so a failure here is a bug.
    pub fn new(params: &PlannerParams, width_cm: f64, height_cm: f64) -> Self {
        match Self::try_new(params, width_cm, height_cm) {
            Ok(p) => p,
            Err(e) => panic!("GridPlanner::new: {e}"),
        }
    }

    /// Allocates the planner, or says why the size or the parameters cannot work.
    pub fn try_new(
        params: &PlannerParams,
        width_cm: f64,
        height_cm: f64,
    ) -> Result<Self, PlannerCreateError> {
        let mut v = Violations::new();
        params.validate("", &mut v);
        if !v.is_empty() {
            return Err(PlannerCreateError::InvalidParams);
        }
        if !(width_cm.is_finite() && height_cm.is_finite() && width_cm > 0.0 && height_cm > 0.0) {
            return Err(PlannerCreateError::InvalidSize {
                width_cm,
                height_cm,
            });
        }
        let res = params.resolution_cm;
        let nx = (width_cm / res).ceil() as usize;
        let ny = (height_cm / res).ceil() as usize;
        let cells = cells_for(res, width_cm, height_cm);
        if cells > MAX_CELLS {
            return Err(PlannerCreateError::TooManyCells { cells });
        }
        let cap = params.inflation_cm + params.clearance_cm;
        let reach = (cap / res).ceil() as i32 + 1;
        let mut kernel = Vec::with_capacity(((2 * reach + 1) * (2 * reach + 1)) as usize);
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                let d = square_gap_cm(dx, dy, res);
                if d < cap {
                    kernel.push((dx, dy, d as f32));
                }
            }
        }
        // Every cell is pushed at most once per expanded neighbour, and at most
        // `max-expansions` cells expand: this is an exact bound on the open list.
        let expandable = cells.min(params.max_expansions as usize);
        let mut planner = Self {
            params: *params,
            width_cm,
            height_cm,
            nx,
            ny,
            cap_cm: cap as f32,
            flags: vec![0; cells],
            static_clearance: vec![0.0; cells],
            clearance: vec![0.0; cells],
            kernel,
            g: vec![u64::MAX; cells],
            parent: vec![u32::MAX; cells],
            closed: vec![false; cells],
            open: BinaryHeap::with_capacity(8 * expandable + 1),
            path_cells: Vec::with_capacity(cells),
            waypoints: Vec::with_capacity(cells + 2),
            extra_cells: 0,
            stats: PlanStats::default(),
        };
        planner.set_obstacles(|_, _| false);
        Ok(planner)
    }

    pub fn params(&self) -> &PlannerParams {
        &self.params
    }

    /// Map size (cm).
    pub fn map_size_cm(&self) -> (f64, f64) {
        (self.width_cm, self.height_cm)
    }

    /// Grid size in cells (x, y).
    pub fn grid_size(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Rebuilds the static occupancy from a point predicate (true = blocked), sampled at
    /// `obstacle-sample-cm` inside every cell, then inflated. Drops the added points too.
    pub fn set_obstacles(&mut self, mut blocked: impl FnMut(f64, f64) -> bool) {
        let res = self.params.resolution_cm;
        let n = (res / self.params.obstacle_sample_cm).ceil().max(1.0) as usize;
        let step = res / n as f64;
        for iy in 0..self.ny {
            for ix in 0..self.nx {
                let (x0, y0) = (ix as f64 * res, iy as f64 * res);
                let mut hit = false;
                'cell: for sy in 0..n {
                    for sx in 0..n {
                        let x = x0 + (sx as f64 + 0.5) * step;
                        let y = y0 + (sy as f64 + 0.5) * step;
                        if blocked(x, y) {
                            hit = true;
                            break 'cell;
                        }
                    }
                }
                let c = iy * self.nx + ix;
                self.flags[c] = if hit { FLAG_STATIC } else { 0 };
                self.static_clearance[c] = if hit {
                    0.0
                } else {
                    self.border_gap_cm(ix, iy).min(self.cap_cm)
                };
            }
        }
        for iy in 0..self.ny {
            for ix in 0..self.nx {
                let c = iy * self.nx + ix;
                // Interior obstacle cells need no stamp: for any cell, some boundary obstacle
                // cell between it and an interior one is at least as close (the square gap does
                // not grow when one end steps towards the other).
                if self.flags[c] & FLAG_STATIC != 0 && self.is_boundary_obstacle(ix, iy) {
                    stamp(
                        &mut self.static_clearance,
                        &self.kernel,
                        self.nx,
                        self.ny,
                        ix,
                        iy,
                    );
                }
            }
        }
        self.clear_extra();
    }

    /// Adds one blocked point (e.g. the centre of a 1 cm supervisor cell, spec §9.4) on top of
    /// the static obstacles, inflated the same way. Points outside the map are ignored.
    pub fn add_blocked_point(&mut self, x: f64, y: f64) {
        let Some(c) = self.cell_of(x, y) else {
            return;
        };
        if self.flags[c] != 0 {
            return;
        }
        self.flags[c] |= FLAG_EXTRA;
        self.extra_cells += 1;
        let (ix, iy) = (c % self.nx, c / self.nx);
        stamp(&mut self.clearance, &self.kernel, self.nx, self.ny, ix, iy);
    }

    /// [`GridPlanner::add_blocked_point`] for every point of `pts`.
    pub fn add_blocked_points(&mut self, pts: impl Iterator<Item = (f64, f64)>) {
        for (x, y) in pts {
            self.add_blocked_point(x, y);
        }
    }

    /// Drops every added point: back to the static obstacles.
    pub fn clear_extra(&mut self) {
        self.clearance.copy_from_slice(&self.static_clearance);
        for f in &mut self.flags {
            *f &= FLAG_STATIC;
        }
        self.extra_cells = 0;
    }

    /// Number of cells blocked by added points (not already blocked statically).
    pub fn extra_cells(&self) -> u32 {
        self.extra_cells
    }

    /// True when (x, y) is inside the map and in a free cell (outside every inflated obstacle).
    pub fn is_free(&self, x: f64, y: f64) -> bool {
        self.cell_of(x, y)
            .is_some_and(|c| self.clearance[c] >= self.params.inflation_cm as f32)
    }

    /// Clearance of the cell holding (x, y) from the nearest obstacle cell or the map border
    /// (cm, a lower bound for the point itself, capped at inflation + clearance-cm); `None`
    /// outside the map.
    pub fn clearance_cm(&self, x: f64, y: f64) -> Option<f64> {
        self.cell_of(x, y).map(|c| f64::from(self.clearance[c]))
    }

    /// True when every cell the segment a→b touches is free (corner touches included).
    pub fn segment_is_free(&self, a: (f64, f64), b: (f64, f64)) -> bool {
        let Some(start_cell) = self.cell_of(a.0, a.1) else {
            return false;
        };
        let mode = Mode {
            escape: false,
            start: a,
            start_cell,
        };
        // The start cell is exempt in `segment_ok`; here it must be free as well.
        self.cell_is_free(start_cell) && self.segment_ok(a, b, &mode)
    }

    /// Plans from `start` to `goal`: the waypoints, start and goal included, or `None`.
    /// See [`GridPlanner::try_plan`].
    pub fn plan(&mut self, start: (f64, f64), goal: (f64, f64)) -> Option<&[(f64, f64)]> {
        self.try_plan(start, goal).ok()
    }

    /// A* over the 8-connected grid (octile heuristic; step cost = length × a factor that
    /// favours clearance), then line-of-sight smoothing into a short polyline.
    ///
    /// Free starts move only through free cells, and diagonal steps need both side cells
    /// passable, so the smoothed polyline crosses only free cells. A start inside the inflation
    /// may also cross inflated cells that are not obstacle cells within `escape-radius-cm` of the
    /// start, at a cost that grows with depth, so the plan leaves the inflation the cheapest way.
    /// The goal must be in a free cell.
    ///
    /// Does not allocate: all buffers come from [`GridPlanner::new`].
    pub fn try_plan(
        &mut self,
        start: (f64, f64),
        goal: (f64, f64),
    ) -> Result<&[(f64, f64)], PlanError> {
        self.waypoints.clear();
        self.path_cells.clear();
        self.stats = PlanStats::default();
        let start_cell = self
            .cell_of(start.0, start.1)
            .ok_or(PlanError::StartOutsideMap)?;
        let goal_cell = self
            .cell_of(goal.0, goal.1)
            .ok_or(PlanError::GoalOutsideMap)?;
        if !self.cell_is_free(goal_cell) {
            return Err(PlanError::GoalBlocked);
        }
        let mode = Mode {
            escape: !self.cell_is_free(start_cell),
            start,
            start_cell,
        };
        self.search(&mode, goal_cell)?;
        self.smooth(&mode, start, goal);
        self.stats.path_cells = self.path_cells.len() as u32;
        self.stats.waypoints = self.waypoints.len() as u32;
        Ok(&self.waypoints)
    }

    /// The waypoints of the last successful plan (empty after a failed one).
    pub fn waypoints(&self) -> &[(f64, f64)] {
        &self.waypoints
    }

    /// What the last plan did.
    pub fn last_stats(&self) -> PlanStats {
        self.stats
    }

    /// Capacities of the internal buffers, so tests can show that planning never grows them.
    pub fn buffer_capacities(&self) -> [usize; 3] {
        [
            self.open.capacity(),
            self.path_cells.capacity(),
            self.waypoints.capacity(),
        ]
    }

    fn search(&mut self, mode: &Mode, goal_cell: usize) -> Result<(), PlanError> {
        self.g.fill(u64::MAX);
        self.closed.fill(false);
        self.open.clear();
        let (gx, gy) = (goal_cell % self.nx, goal_cell / self.nx);
        let s = mode.start_cell;
        self.g[s] = 0;
        self.parent[s] = s as u32;
        let h0 = self.heuristic(s % self.nx, s / self.nx, gx, gy);
        self.open.push(Reverse((h0, h0, s as u32)));
        let max_exp = self.params.max_expansions;
        let res = self.params.resolution_cm;
        let mut found = false;
        while let Some(Reverse((_, _, c))) = self.open.pop() {
            let c = c as usize;
            if self.closed[c] {
                continue;
            }
            self.closed[c] = true;
            self.stats.expansions += 1;
            if c == goal_cell {
                found = true;
                break;
            }
            if self.stats.expansions >= max_exp {
                return Err(PlanError::ExpansionLimit);
            }
            let (cx, cy) = ((c % self.nx) as i32, (c / self.nx) as i32);
            for (dx, dy) in NEIGHBOURS {
                let (nx_, ny_) = (cx + dx, cy + dy);
                let Some(n) = self.index(nx_, ny_) else {
                    continue;
                };
                if self.closed[n] || !self.passable(n, mode) {
                    continue;
                }
                let diagonal = dx != 0 && dy != 0;
                if diagonal {
                    let side_a = self
                        .index(cx + dx, cy)
                        .is_some_and(|a| self.passable(a, mode));
                    let side_b = self
                        .index(cx, cy + dy)
                        .is_some_and(|b| self.passable(b, mode));
                    if !(side_a && side_b) {
                        continue;
                    }
                }
                let len_cm = if diagonal {
                    res * std::f64::consts::SQRT_2
                } else {
                    res
                };
                let step = ((len_cm * self.cost_factor(n) * COST_PER_CM).round() as u64).max(1);
                let ng = self.g[c].saturating_add(step);
                if ng < self.g[n] {
                    self.g[n] = ng;
                    self.parent[n] = c as u32;
                    let h = self.heuristic(nx_ as usize, ny_ as usize, gx, gy);
                    // Cannot fail: the capacity bounds every push (see `try_new`).
                    assert!(self.open.len() < self.open.capacity(), "A* open list bound");
                    self.open.push(Reverse((ng.saturating_add(h), h, n as u32)));
                }
            }
        }
        if !found {
            return Err(PlanError::NoPath);
        }
        let mut c = goal_cell;
        // A path visits each cell once, so `cells` bounds this walk.
        for _ in 0..self.flags.len() {
            self.path_cells.push(c as u32);
            if c == s {
                break;
            }
            c = self.parent[c] as usize;
        }
        assert_eq!(
            self.path_cells.last().copied(),
            Some(s as u32),
            "A* parent chain"
        );
        self.path_cells.reverse();
        Ok(())
    }

    /// Greedy line-of-sight smoothing: from each anchor, keep the farthest node along the path
    /// that can still be reached in a straight line.
    fn smooth(&mut self, mode: &Mode, start: (f64, f64), goal: (f64, f64)) {
        let n = self.path_cells.len();
        self.waypoints.push(start);
        if n <= 1 {
            if goal != start {
                self.waypoints.push(goal);
            }
            return;
        }
        let mut anchor = start;
        let mut k = 0;
        while k + 1 < n {
            let next = self.node(k + 1, start, goal);
            if self.segment_ok(anchor, next, mode) {
                k += 1;
                continue;
            }
            // Consecutive nodes are mutually visible (adjacent passable cells with passable
            // diagonal sides), so the node before the failure is normally a step forward. If
            // rounding ever says otherwise, keep the next node as it is rather than loop.
            let keep = self.node(k, start, goal);
            if keep == anchor {
                self.waypoints.push(next);
                anchor = next;
                k += 1;
            } else {
                self.waypoints.push(keep);
                anchor = keep;
            }
        }
        if self.waypoints.last() == Some(&goal) {
            return;
        }
        self.waypoints.push(goal);
    }

    /// Node k of the A* path as a point: the exact start and goal at the ends, cell centres
    /// in between.
    fn node(&self, k: usize, start: (f64, f64), goal: (f64, f64)) -> (f64, f64) {
        if k == 0 {
            start
        } else if k + 1 == self.path_cells.len() {
            goal
        } else {
            self.centre(self.path_cells[k] as usize)
        }
    }

    /// True when every cell touched by a→b is passable in `mode` (the start cell exempt).
    /// Walks the cells in order (Amanatides–Woo); at a corner crossing, both side cells count.
    fn segment_ok(&self, a: (f64, f64), b: (f64, f64), mode: &Mode) -> bool {
        let res = self.params.resolution_cm;
        let (Some(ca), Some(cb)) = (self.cell_of(a.0, a.1), self.cell_of(b.0, b.1)) else {
            return false;
        };
        let (mut ix, mut iy) = ((ca % self.nx) as i32, (ca / self.nx) as i32);
        let (jx, jy) = ((cb % self.nx) as i32, (cb / self.nx) as i32);
        let (ax, ay) = (a.0 / res, a.1 / res);
        let (dx, dy) = (b.0 / res - ax, b.1 / res - ay);
        let sx = if jx > ix { 1 } else { -1 };
        let sy = if jy > iy { 1 } else { -1 };
        let t_delta_x = if dx != 0.0 {
            1.0 / dx.abs()
        } else {
            f64::INFINITY
        };
        let t_delta_y = if dy != 0.0 {
            1.0 / dy.abs()
        } else {
            f64::INFINITY
        };
        let mut t_max_x = if jx == ix {
            f64::INFINITY
        } else if sx > 0 {
            (f64::from(ix + 1) - ax) * t_delta_x
        } else {
            (ax - f64::from(ix)) * t_delta_x
        };
        let mut t_max_y = if jy == iy {
            f64::INFINITY
        } else if sy > 0 {
            (f64::from(iy + 1) - ay) * t_delta_y
        } else {
            (ay - f64::from(iy)) * t_delta_y
        };
        let ok = |x: i32, y: i32| {
            self.index(x, y)
                .is_some_and(|c| c == mode.start_cell || self.passable(c, mode))
        };
        let steps = (jx - ix).unsigned_abs() + (jy - iy).unsigned_abs();
        for _ in 0..=steps {
            if !ok(ix, iy) {
                return false;
            }
            if ix == jx && iy == jy {
                return true;
            }
            // Never step past the end cell on an axis, whatever the rounding says.
            let can_x = ix != jx;
            let can_y = iy != jy;
            const TIE: f64 = 1e-9;
            if can_x && can_y && (t_max_x - t_max_y).abs() <= TIE {
                if !(ok(ix + sx, iy) && ok(ix, iy + sy)) {
                    return false;
                }
                ix += sx;
                iy += sy;
                t_max_x += t_delta_x;
                t_max_y += t_delta_y;
            } else if can_x && (!can_y || t_max_x < t_max_y) {
                ix += sx;
                t_max_x += t_delta_x;
            } else {
                iy += sy;
                t_max_y += t_delta_y;
            }
        }
        ix == jx && iy == jy && ok(ix, iy)
    }

    fn cell_is_free(&self, c: usize) -> bool {
        self.clearance[c] >= self.params.inflation_cm as f32
    }

    /// A cell A* may enter: free, or (escaping) a non-obstacle cell within
    /// `escape-radius-cm` of the start.
    fn passable(&self, c: usize, mode: &Mode) -> bool {
        if self.cell_is_free(c) {
            return true;
        }
        // Escaping may cross any inflated cell near the start but never an obstacle cell
        // (the start cell itself is exempt in the callers); the cost keeps it off the walls.
        if !mode.escape || self.flags[c] != 0 {
            return false;
        }
        let (x, y) = self.centre(c);
        (x - mode.start.0).hypot(y - mode.start.1) <= self.params.escape_radius_cm
    }

    /// Step cost per cm of entering cell c (≥ 1, so the octile heuristic stays admissible).
    fn cost_factor(&self, c: usize) -> f64 {
        let p = &self.params;
        let d = f64::from(self.clearance[c]);
        if d >= p.inflation_cm {
            if p.clearance_cm > 0.0 {
                1.0 + p.clearance_weight * (1.0 - (d - p.inflation_cm) / p.clearance_cm).max(0.0)
            } else {
                1.0
            }
        } else {
            let depth = if p.inflation_cm > 0.0 {
                1.0 - d / p.inflation_cm
            } else {
                1.0
            };
            1.0 + p.clearance_weight + p.escape_weight * depth
        }
    }

    fn heuristic(&self, x: usize, y: usize, gx: usize, gy: usize) -> u64 {
        let dx = x.abs_diff(gx) as f64;
        let dy = y.abs_diff(gy) as f64;
        let octile = dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy);
        (octile * self.params.resolution_cm * COST_PER_CM).floor() as u64
    }

    fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        if x < 0.0 || y < 0.0 || x > self.width_cm || y > self.height_cm {
            return None;
        }
        let res = self.params.resolution_cm;
        // A point on the far edge of the map belongs to the last cell.
        let ix = ((x / res).floor() as usize).min(self.nx - 1);
        let iy = ((y / res).floor() as usize).min(self.ny - 1);
        Some(iy * self.nx + ix)
    }

    fn index(&self, x: i32, y: i32) -> Option<usize> {
        if x < 0 || y < 0 || x as usize >= self.nx || y as usize >= self.ny {
            None
        } else {
            Some(y as usize * self.nx + x as usize)
        }
    }

    fn centre(&self, c: usize) -> (f64, f64) {
        let res = self.params.resolution_cm;
        (
            ((c % self.nx) as f64 + 0.5) * res,
            ((c / self.nx) as f64 + 0.5) * res,
        )
    }

    /// Distance from cell (ix, iy) to the outside of the map (cm, 0 when it sticks out).
    fn border_gap_cm(&self, ix: usize, iy: usize) -> f32 {
        let res = self.params.resolution_cm;
        let lo_x = ix as f64 * res;
        let lo_y = iy as f64 * res;
        let g = lo_x
            .min(lo_y)
            .min(self.width_cm - (lo_x + res))
            .min(self.height_cm - (lo_y + res));
        g.max(0.0) as f32
    }

    fn is_boundary_obstacle(&self, ix: usize, iy: usize) -> bool {
        NEIGHBOURS.iter().any(|&(dx, dy)| {
            self.index(ix as i32 + dx, iy as i32 + dy)
                .is_some_and(|n| self.flags[n] & FLAG_STATIC == 0)
        })
    }
}

/// Smallest distance between two cells whose indices differ by (dx, dy): the gap between the
/// squares (0 when they touch).
fn square_gap_cm(dx: i32, dy: i32, res: f64) -> f64 {
    let gx = f64::from((dx.abs() - 1).max(0));
    let gy = f64::from((dy.abs() - 1).max(0));
    res * gx.hypot(gy)
}

/// Lowers the clearance around obstacle cell (ix, iy) with the precomputed kernel.
fn stamp(
    clearance: &mut [f32],
    kernel: &[(i32, i32, f32)],
    nx: usize,
    ny: usize,
    ix: usize,
    iy: usize,
) {
    for &(dx, dy, d) in kernel {
        let x = ix as i32 + dx;
        let y = iy as i32 + dy;
        if x < 0 || y < 0 || x as usize >= nx || y as usize >= ny {
            continue;
        }
        let c = y as usize * nx + x as usize;
        if d < clearance[c] {
            clearance[c] = d;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Axis-aligned box [x0, x1) × [y0, y1) (cm).
    #[derive(Debug, Clone, Copy)]
    struct Rect(f64, f64, f64, f64);

    impl Rect {
        fn contains(&self, x: f64, y: f64) -> bool {
            x >= self.0 && x < self.1 && y >= self.2 && y < self.3
        }
        fn distance(&self, x: f64, y: f64) -> f64 {
            let dx = (self.0 - x).max(x - self.1).max(0.0);
            let dy = (self.2 - y).max(y - self.3).max(0.0);
            dx.hypot(dy)
        }
    }

    fn planner_with(w: f64, h: f64, rects: &[Rect]) -> GridPlanner {
        let mut p = GridPlanner::new(&PlannerParams::default(), w, h);
        p.set_obstacles(|x, y| rects.iter().any(|r| r.contains(x, y)));
        p
    }

    /// Smallest true distance from the polyline (sampled every 0.25 cm) to the rectangles and
    /// the outside of the map, skipping samples before `skip_cm` of path.
    fn min_clearance(wps: &[(f64, f64)], rects: &[Rect], w: f64, h: f64, skip_cm: f64) -> f64 {
        let mut best = f64::INFINITY;
        let mut along = 0.0;
        for pair in wps.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let len = (b.0 - a.0).hypot(b.1 - a.1);
            let n = (len / 0.25).ceil().max(1.0) as usize;
            for k in 0..=n {
                let t = k as f64 / n as f64;
                if along + t * len < skip_cm {
                    continue;
                }
                let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                let border = x.min(y).min(w - x).min(h - y);
                let d = rects
                    .iter()
                    .map(|r| r.distance(x, y))
                    .fold(border, f64::min);
                best = best.min(d);
            }
            along += len;
        }
        best
    }

    #[test]
    fn plan_free_room_is_one_straight_segment() {
        let mut p = planner_with(200.0, 100.0, &[]);
        let wps = p.plan((20.0, 50.0), (180.0, 50.0)).unwrap().to_vec();
        assert_eq!(wps, vec![(20.0, 50.0), (180.0, 50.0)]);
        let wps = p.plan((20.0, 20.0), (180.0, 80.0)).unwrap().to_vec();
        assert_eq!(wps, vec![(20.0, 20.0), (180.0, 80.0)]);
        assert_eq!(p.last_stats().waypoints, 2);
    }

    #[test]
    fn plan_wall_with_gap_passes_through_the_gap_with_clearance() {
        // Wall at x 95..105 with a gap at y 55..85.
        let rects = [Rect(95.0, 105.0, 0.0, 55.0), Rect(95.0, 105.0, 85.0, 100.0)];
        let mut p = planner_with(200.0, 100.0, &rects);
        let wps = p.plan((30.0, 20.0), (170.0, 20.0)).unwrap().to_vec();
        assert!(wps.len() >= 4, "{wps:?}");
        assert_eq!(wps[0], (30.0, 20.0));
        assert_eq!(*wps.last().unwrap(), (170.0, 20.0));
        // The polyline crosses x = 100 inside the gap, at least the inflation from its sides.
        let crossing = wps
            .windows(2)
            .find(|s| (s[0].0 - 100.0) * (s[1].0 - 100.0) <= 0.0)
            .map(|s| s[0].1 + (s[1].1 - s[0].1) * (100.0 - s[0].0) / (s[1].0 - s[0].0))
            .unwrap();
        assert!((55.0 + 9.5..=85.0 - 9.5).contains(&crossing), "{crossing}");
        let c = min_clearance(&wps, &rects, 200.0, 100.0, 0.0);
        assert!(c >= 9.5, "clearance {c}");
    }

    #[test]
    fn plan_enclosed_goal_has_no_path() {
        // A closed ring around the goal (100, 50).
        let rects = [
            Rect(70.0, 130.0, 20.0, 25.0),
            Rect(70.0, 130.0, 75.0, 80.0),
            Rect(70.0, 75.0, 20.0, 80.0),
            Rect(125.0, 130.0, 20.0, 80.0),
        ];
        let mut p = planner_with(200.0, 100.0, &rects);
        assert_eq!(
            p.try_plan((20.0, 50.0), (100.0, 50.0)),
            Err(PlanError::NoPath)
        );
        assert!(p.plan((20.0, 50.0), (100.0, 50.0)).is_none());
        assert!(p.waypoints().is_empty());
        // The goal in a wall or its inflation is refused before searching.
        assert_eq!(
            p.try_plan((20.0, 50.0), (72.0, 50.0)),
            Err(PlanError::GoalBlocked)
        );
        assert_eq!(
            p.try_plan((20.0, 50.0), (65.0, 50.0)),
            Err(PlanError::GoalBlocked)
        );
        assert_eq!(
            p.try_plan((-1.0, 50.0), (20.0, 50.0)),
            Err(PlanError::StartOutsideMap)
        );
        assert_eq!(
            p.try_plan((20.0, 50.0), (20.0, 100.5)),
            Err(PlanError::GoalOutsideMap)
        );
        // Opening the ring (a 30 cm door in the left side) makes it reachable.
        let open = [
            rects[0],
            rects[1],
            Rect(70.0, 75.0, 20.0, 35.0),
            Rect(70.0, 75.0, 65.0, 80.0),
            rects[3],
        ];
        let mut p = planner_with(200.0, 100.0, &open);
        assert!(p.plan((20.0, 50.0), (100.0, 50.0)).is_some());
    }

    #[test]
    fn plan_start_inside_inflation_escapes_then_keeps_clearance() {
        let rects = [Rect(95.0, 105.0, 0.0, 70.0)];
        let mut p = planner_with(200.0, 100.0, &rects);
        // 4 cm from the wall: deep inside the 9.5 cm inflation.
        let start = (91.0, 30.0);
        assert!(!p.is_free(start.0, start.1));
        let wps = p.plan(start, (30.0, 80.0)).unwrap().to_vec();
        assert_eq!(wps[0], start);
        // The first move is away from the wall.
        assert!(wps[1].0 < start.0, "{wps:?}");
        // After leaving the inflation (≤ escape radius), the plan keeps the full clearance.
        let c = min_clearance(&wps, &rects, 200.0, 100.0, 20.0);
        assert!(c >= 9.5, "clearance {c}");
        // Touching the wall (start cell next to an obstacle cell) still plans.
        let wps = p.plan((94.5, 30.0), (170.0, 80.0)).unwrap().to_vec();
        assert!(wps.len() >= 3);
        assert!(min_clearance(&wps, &rects, 200.0, 100.0, 20.0) >= 9.5);
    }

    #[test]
    fn plan_expansions_are_bounded() {
        let params = PlannerParams {
            max_expansions: 50,
            ..PlannerParams::default()
        };
        let mut p = GridPlanner::new(&params, 312.0, 153.0);
        assert_eq!(
            p.try_plan((20.0, 20.0), (290.0, 130.0)),
            Err(PlanError::ExpansionLimit)
        );
        assert_eq!(p.last_stats().expansions, 50);
        // With the default bound a full search of an enclosed goal expands at most every cell.
        let rects = [
            Rect(200.0, 280.0, 50.0, 55.0),
            Rect(200.0, 280.0, 110.0, 115.0),
            Rect(200.0, 205.0, 50.0, 115.0),
            Rect(275.0, 280.0, 50.0, 115.0),
        ];
        let mut p = planner_with(312.0, 153.0, &rects);
        assert_eq!(
            p.try_plan((20.0, 20.0), (240.0, 80.0)),
            Err(PlanError::NoPath)
        );
        let (nx, ny) = p.grid_size();
        assert_eq!((nx, ny), (156, 77));
        let e = p.last_stats().expansions as usize;
        assert!(e <= nx * ny && e > nx * ny / 2, "{e}");
    }

    #[test]
    fn plan_does_not_grow_its_buffers() {
        let rects = [
            Rect(90.0, 130.0, 0.0, 95.0),
            Rect(190.0, 230.0, 58.0, 153.0),
        ];
        let mut p = planner_with(312.0, 153.0, &rects);
        let before = p.buffer_capacities();
        for (s, g) in [
            ((20.0, 20.0), (290.0, 20.0)),
            ((20.0, 140.0), (290.0, 20.0)),
            ((160.0, 130.0), (40.0, 130.0)),
            ((20.0, 20.0), (110.0, 50.0)),
        ] {
            let _ = p.plan(s, g);
        }
        p.add_blocked_points((0..60).map(|k| (160.5, 40.5 + f64::from(k))));
        let _ = p.plan((20.0, 20.0), (290.0, 20.0));
        p.clear_extra();
        assert_eq!(p.buffer_capacities(), before);
    }

    #[test]
    fn added_points_block_and_clear_extra_restores() {
        let mut p = planner_with(200.0, 100.0, &[]);
        // A line of 1 cm supervisor cells across the room with a gap at y 70..100.
        p.add_blocked_points((0..70).map(|k| (100.5, f64::from(k) + 0.5)));
        assert_eq!(p.extra_cells(), 35);
        assert!(!p.is_free(100.0, 50.0));
        assert!(!p.is_free(100.0 - 9.0, 50.0));
        assert!(p.is_free(100.0 - 12.0, 50.0));
        let wps = p.plan((20.0, 30.0), (180.0, 30.0)).unwrap().to_vec();
        assert!(wps.len() >= 3);
        assert!(wps.iter().any(|w| w.1 >= 70.0 + 9.5), "{wps:?}");
        // Cells on static obstacles or repeated points add nothing.
        p.add_blocked_point(100.5, 0.5);
        p.add_blocked_point(500.0, 0.5);
        assert_eq!(p.extra_cells(), 35);
        p.clear_extra();
        assert_eq!(p.extra_cells(), 0);
        let wps = p.plan((20.0, 30.0), (180.0, 30.0)).unwrap().to_vec();
        assert_eq!(wps.len(), 2);
    }

    #[test]
    fn plan_same_inputs_give_the_same_waypoints() {
        let rects = [
            Rect(90.0, 130.0, 0.0, 95.0),
            Rect(190.0, 230.0, 58.0, 153.0),
        ];
        let mut a = planner_with(312.0, 153.0, &rects);
        let mut b = planner_with(312.0, 153.0, &rects);
        let wa = a.plan((20.0, 20.0), (290.0, 20.0)).unwrap().to_vec();
        let wb = b.plan((20.0, 20.0), (290.0, 20.0)).unwrap().to_vec();
        assert_eq!(wa, wb);
        assert_eq!(a.last_stats(), b.last_stats());
    }

    #[test]
    fn clearance_of_a_free_cell_is_the_square_gap() {
        let rects = [Rect(100.0, 102.0, 40.0, 42.0)];
        let p = planner_with(200.0, 100.0, &rects);
        // Cell x 110..112 is four cells right of the obstacle cell 100..102: gap 8 cm.
        assert_eq!(p.clearance_cm(111.0, 41.0), Some(8.0));
        assert!(!p.is_free(111.0, 41.0));
        assert_eq!(p.clearance_cm(113.0, 41.0), Some(10.0));
        assert!(p.is_free(113.0, 41.0));
        // Deep inside a large obstacle, far beyond the stamped band, is not free either.
        let big = [Rect(40.0, 140.0, 10.0, 90.0)];
        let q = planner_with(200.0, 100.0, &big);
        assert!(!q.is_free(90.0, 50.0));
        assert_eq!(q.clearance_cm(90.0, 50.0), Some(0.0));
        // The map border counts as an obstacle.
        assert_eq!(p.clearance_cm(9.0, 50.0), Some(8.0));
        assert!(!p.is_free(9.0, 50.0));
        assert!(!p.is_free(-1.0, 50.0));
        assert_eq!(p.clearance_cm(-1.0, 50.0), None);
    }

    #[test]
    fn params_default_validates_and_bad_values_are_named() {
        let mut v = Violations::new();
        PlannerParams::default().validate("operator.planner", &mut v);
        assert!(v.is_empty(), "{v}");
        let bad = PlannerParams {
            resolution_cm: 0.0,
            max_expansions: 0,
            ..PlannerParams::default()
        };
        bad.validate("operator.planner", &mut v);
        let fields: Vec<_> = v.list.iter().map(|x| x.field.as_str()).collect();
        assert!(
            fields.contains(&"operator.planner.resolution-cm"),
            "{fields:?}"
        );
        assert!(
            fields.contains(&"operator.planner.max-expansions"),
            "{fields:?}"
        );
        assert!(matches!(
            GridPlanner::try_new(&bad, 10.0, 10.0),
            Err(PlannerCreateError::InvalidParams)
        ));
        assert!(matches!(
            GridPlanner::try_new(&PlannerParams::default(), 0.0, 10.0),
            Err(PlannerCreateError::InvalidSize { .. })
        ));
    }

    #[test]
    fn params_toml_uses_kebab_case_and_rejects_unknown_keys() {
        let p: PlannerParams = toml::from_str("resolution-cm = 1.0\ninflation-cm = 7.0").unwrap();
        assert_eq!(p.resolution_cm, 1.0);
        assert_eq!(p.inflation_cm, 7.0);
        assert_eq!(p.max_expansions, PlannerParams::default().max_expansions);
        assert!(toml::from_str::<PlannerParams>("resolution = 1.0").is_err());
    }

    fn rect_strategy() -> impl Strategy<Value = Rect> {
        (10..180i32, 10..100i32, 2..40i32, 2..40i32).prop_map(|(x, y, w, h)| {
            Rect(
                f64::from(x),
                f64::from(x + w),
                f64::from(y),
                f64::from(y + h),
            )
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Every point of a plan from a free start stays at least the inflation away from every
        /// obstacle and from the map border.
        #[test]
        fn plan_polyline_keeps_the_inflation_from_obstacles(
            rects in proptest::collection::vec(rect_strategy(), 1..5),
            s in (1.0..199.0f64, 1.0..119.0f64),
            g in (1.0..199.0f64, 1.0..119.0f64),
        ) {
            let mut p = planner_with(200.0, 120.0, &rects);
            prop_assume!(p.is_free(s.0, s.1) && p.is_free(g.0, g.1));
            if let Some(wps) = p.plan(s, g) {
                let wps = wps.to_vec();
                prop_assert_eq!(wps[0], s);
                prop_assert_eq!(*wps.last().unwrap(), g);
                let c = min_clearance(&wps, &rects, 200.0, 120.0, 0.0);
                prop_assert!(c >= 9.5, "clearance {} on {:?}", c, wps);
            }
        }

        /// A segment reported free has only free points (checked every 0.1 cm).
        #[test]
        fn segment_is_free_implies_every_point_is_free(
            rects in proptest::collection::vec(rect_strategy(), 1..4),
            a in (0.0..200.0f64, 0.0..120.0f64),
            b in (0.0..200.0f64, 0.0..120.0f64),
        ) {
            let p = planner_with(200.0, 120.0, &rects);
            if p.segment_is_free(a, b) {
                let len = (b.0 - a.0).hypot(b.1 - a.1);
                let n = (len / 0.1).ceil().max(1.0) as usize;
                for k in 0..=n {
                    let t = k as f64 / n as f64;
                    let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                    prop_assert!(p.is_free(x, y), "({}, {}) on {:?}->{:?}", x, y, a, b);
                }
            }
        }
    }
}
