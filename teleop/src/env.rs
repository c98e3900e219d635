//! The environment: the map of the house (spec §1.1, §11.1), exact collision tests for the
//! W × W robot body, clearances, ray casting and the five IR range sensors of §9.1.
//!
//! The same [`Map`] is the real environment of the remote simulator and the static virtual
//! environment of the local site; a scenario makes them differ by loading two files. The map
//! is parsed from a `&str` (the caller reads the file: this module must never do I/O) and is
//! immutable after loading. Every query is allocation-free; loops run over the map's
//! obstacles, whose count is bounded by [`MAX_OBSTACLES_PER_KIND`].
//!
//! Coordinates: origin at the lower-left corner, x right, y up, cm (spec §0.3). Obstacles are
//! closed sets and the map boundary is a wall, so touching counts as a collision.
//! The file format is documented in `docs/map-format.md`.

use crate::kinematics::{Pose, Twist};
use crate::validate::{Violations, join};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Smallest accepted map side E_x, E_y (cm).
pub const MIN_MAP_SIZE_CM: f64 = 1.0;
/// Largest accepted map side (cm): 1 km, far beyond a house, and small enough that 0.1 cm
/// supervisor cells still index with `i32`.
pub const MAX_MAP_SIZE_CM: f64 = 100_000.0;
/// Smallest accepted obstacle size (rectangle side, circle radius): 0.1 mm, below any sensor
/// or vision resolution; it only rules out zero and negative sizes.
pub const MIN_OBSTACLE_CM: f64 = 0.01;
/// Bound on the samples of one [`Map::sweep`]: a tick at 500 cm/s samples 14 poses; only a
/// motion longer than 4096 quarter bodies (77 m for the 7.5 cm body) samples more sparsely.
pub const MAX_SWEEP_SAMPLES: u32 = 4096;
/// Largest accepted number of obstacles of each kind. Bounds the cost of every query
/// (a range scan casts 25 rays over all obstacles).
pub const MAX_OBSTACLES_PER_KIND: usize = 10_000;

/// An axis-aligned rectangular obstacle: lower-left corner (x, y) and size (w, h), cm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Rect {
    pub x_cm: f64,
    pub y_cm: f64,
    pub w_cm: f64,
    pub h_cm: f64,
}

/// A circular obstacle: centre (x, y) and radius r, cm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Circle {
    pub x_cm: f64,
    pub y_cm: f64,
    pub r_cm: f64,
}

/// A thin wall from (x1, y1) to (x2, y2), cm. It has no thickness: it blocks rays and bodies
/// that cross it, and a point only when it lies exactly on it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Segment {
    pub x1_cm: f64,
    pub y1_cm: f64,
    pub x2_cm: f64,
    pub y2_cm: f64,
}

/// The map file schema (see `docs/map-format.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
struct MapFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    width_cm: f64,
    height_cm: f64,
    #[serde(default)]
    rect: Vec<Rect>,
    #[serde(default)]
    circle: Vec<Circle>,
    #[serde(default)]
    segment: Vec<Segment>,
}

/// Why a map could not be loaded.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MapError {
    /// Not TOML of the map schema: a syntax error, a missing key, an unknown key or a wrong
    /// type. The message names the key and its line.
    #[error("{0}")]
    Syntax(#[from] toml::de::Error),
    /// Well-formed but out of range; lists every violation with its field path.
    #[error("{0}")]
    Invalid(Violations),
}

/// A validated, immutable 2-D map: a walled E_x × E_y area with obstacles.
#[derive(Debug, Clone, PartialEq)]
pub struct Map {
    name: Option<String>,
    width_cm: f64,
    height_cm: f64,
    rects: Vec<Rect>,
    circles: Vec<Circle>,
    segments: Vec<Segment>,
    index: PointIndex,
}

/// Builds a [`Map`] from code (tests, scenarios); [`MapBuilder::build`] validates like a file.
#[derive(Debug, Clone)]
pub struct MapBuilder {
    file: MapFile,
}

impl MapBuilder {
    pub fn name(mut self, name: &str) -> Self {
        self.file.name = Some(name.to_string());
        self
    }

    /// Adds an axis-aligned rectangle with lower-left corner (x, y) and size (w, h).
    pub fn rect(mut self, x_cm: f64, y_cm: f64, w_cm: f64, h_cm: f64) -> Self {
        self.file.rect.push(Rect {
            x_cm,
            y_cm,
            w_cm,
            h_cm,
        });
        self
    }

    pub fn circle(mut self, x_cm: f64, y_cm: f64, r_cm: f64) -> Self {
        self.file.circle.push(Circle { x_cm, y_cm, r_cm });
        self
    }

    pub fn segment(mut self, x1_cm: f64, y1_cm: f64, x2_cm: f64, y2_cm: f64) -> Self {
        self.file.segment.push(Segment {
            x1_cm,
            y1_cm,
            x2_cm,
            y2_cm,
        });
        self
    }

    pub fn build(self) -> Result<Map, MapError> {
        Map::from_file(self.file)
    }
}

impl Map {
    /// Parses and validates a map file (format: `docs/map-format.md`).
    pub fn from_toml_str(text: &str) -> Result<Map, MapError> {
        let file: MapFile = toml::from_str(text)?;
        Map::from_file(file)
    }

    /// A walled map without obstacles.
    pub fn empty(width_cm: f64, height_cm: f64) -> Result<Map, MapError> {
        Map::builder(width_cm, height_cm).build()
    }

    pub fn builder(width_cm: f64, height_cm: f64) -> MapBuilder {
        MapBuilder {
            file: MapFile {
                name: None,
                width_cm,
                height_cm,
                rect: Vec::new(),
                circle: Vec::new(),
                segment: Vec::new(),
            },
        }
    }

    fn from_file(f: MapFile) -> Result<Map, MapError> {
        let v = validate_file(&f);
        v.into_result().map_err(MapError::Invalid)?;
        let index = PointIndex::new(f.width_cm, f.height_cm, &f.rect, &f.circle, &f.segment);
        Ok(Map {
            name: f.name,
            width_cm: f.width_cm,
            height_cm: f.height_cm,
            rects: f.rect,
            circles: f.circle,
            segments: f.segment,
            index,
        })
    }

    pub fn name(&self) -> Option<&str> {
        self.name.as_deref()
    }

    /// The map in its file format (`docs/map-format.md`): [`Map::from_toml_str`] reads it back
    /// to an equal map.
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(&MapFile {
            name: self.name.clone(),
            width_cm: self.width_cm,
            height_cm: self.height_cm,
            rect: self.rects.clone(),
            circle: self.circles.clone(),
            segment: self.segments.clone(),
        })
    }

    /// E_x (cm).
    pub fn width_cm(&self) -> f64 {
        self.width_cm
    }

    /// E_y (cm).
    pub fn height_cm(&self) -> f64 {
        self.height_cm
    }

    pub fn rects(&self) -> &[Rect] {
        &self.rects
    }

    pub fn circles(&self) -> &[Circle] {
        &self.circles
    }

    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// True when the body square of side `body_cm`, centred at (x, y) and rotated by θ,
    /// touches or overlaps a wall or an obstacle. Exact: separating axes against rectangles
    /// and segments, closest point of the rotated square for circles. A non-finite posture
    /// counts as a collision (the safe answer).
    pub fn collides(&self, pose: Pose, body_cm: f64) -> bool {
        if !(pose.is_finite() && body_cm.is_finite()) {
            return true;
        }
        let b = Body::new(pose, body_cm);
        if b.walls_gap(self.width_cm, self.height_cm) <= 0.0 {
            return true;
        }
        self.rects.iter().any(|r| b.overlaps_rect(r))
            || self
                .circles
                .iter()
                .any(|c| b.distance_to_point(c.x_cm, c.y_cm) <= c.r_cm)
            || self.segments.iter().any(|s| b.overlaps_segment(s))
    }

    /// The minimum distance from the body square to any wall or obstacle (cm); 0 when it
    /// collides. The `min_clearance_cm` metric of experiment X6.
    pub fn clearance_cm(&self, pose: Pose, body_cm: f64) -> f64 {
        if !(pose.is_finite() && body_cm.is_finite()) {
            return 0.0;
        }
        let b = Body::new(pose, body_cm);
        let mut d = b.walls_gap(self.width_cm, self.height_cm).max(0.0);
        for r in &self.rects {
            d = d.min(b.clearance_rect(r));
        }
        for c in &self.circles {
            d = d.min((b.distance_to_point(c.x_cm, c.y_cm) - c.r_cm).max(0.0));
        }
        for s in &self.segments {
            d = d.min(b.clearance_segment(s));
        }
        d
    }

    /// True when the point is on or outside the boundary, inside a rectangle or circle, or
    /// exactly on a segment. Non-finite points are blocked. Looks only at the obstacles whose
    /// bounding box touches the point's bucket (a grid built with the map), so a grid planner
    /// can sample millions of points of a map with thousands of obstacles.
    pub fn point_blocked(&self, x_cm: f64, y_cm: f64) -> bool {
        if !(x_cm > 0.0 && x_cm < self.width_cm && y_cm > 0.0 && y_cm < self.height_cm) {
            return true;
        }
        let blocked_by = |item: u32| {
            let i = (item & ITEM_INDEX) as usize;
            match item & ITEM_KIND {
                ITEM_RECT => rect_distance(&self.rects[i], x_cm, y_cm) <= 0.0,
                ITEM_CIRCLE => {
                    let c = &self.circles[i];
                    (x_cm - c.x_cm).hypot(y_cm - c.y_cm) <= c.r_cm
                }
                _ => point_segment_distance(x_cm, y_cm, &self.segments[i]) <= 0.0,
            }
        };
        self.index
            .candidates(x_cm, y_cm)
            .iter()
            .any(|&it| blocked_by(it))
            || self.index.everywhere.iter().any(|&it| blocked_by(it))
    }

    /// Distance from the point to the nearest wall or obstacle (cm); 0 when blocked. For a
    /// grid planner's obstacle inflation.
    pub fn distance_to_obstacle(&self, x_cm: f64, y_cm: f64) -> f64 {
        if !(x_cm.is_finite() && y_cm.is_finite()) {
            return 0.0;
        }
        let mut d = x_cm
            .min(self.width_cm - x_cm)
            .min(y_cm)
            .min(self.height_cm - y_cm)
            .max(0.0);
        for r in &self.rects {
            d = d.min(rect_distance(r, x_cm, y_cm));
        }
        for c in &self.circles {
            d = d.min(((x_cm - c.x_cm).hypot(y_cm - c.y_cm) - c.r_cm).max(0.0));
        }
        for s in &self.segments {
            d = d.min(point_segment_distance(x_cm, y_cm, s));
        }
        d
    }

    /// Distance along the ray from (x, y) at `angle_rad` to the first wall or obstacle,
    /// clipped to `max_range_cm` (slab test for rectangles, quadratic for circles). 0 when the
    /// origin itself is blocked.
    pub fn ray_cm(&self, x_cm: f64, y_cm: f64, angle_rad: f64, max_range_cm: f64) -> f64 {
        // `max` with NaN would give the other operand; a NaN range means "see nothing".
        let max_range = if max_range_cm >= 0.0 {
            max_range_cm
        } else {
            0.0
        };
        if !angle_rad.is_finite() || self.point_blocked(x_cm, y_cm) {
            return 0.0;
        }
        let (dy, dx) = angle_rad.sin_cos();
        let mut t = ray_walls(x_cm, y_cm, dx, dy, self.width_cm, self.height_cm);
        for r in &self.rects {
            if let Some(h) = ray_rect(x_cm, y_cm, dx, dy, r) {
                t = t.min(h);
            }
        }
        for c in &self.circles {
            if let Some(h) = ray_circle(x_cm, y_cm, dx, dy, c) {
                t = t.min(h);
            }
        }
        for s in &self.segments {
            if let Some(h) = ray_segment(x_cm, y_cm, dx, dy, s) {
                t = t.min(h);
            }
        }
        t.min(max_range)
    }
}

/// What [`Map::sweep`] found along one motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sweep {
    /// The last posture of the motion at which the body touches nothing: the end of the motion
    /// when nothing was hit, else the last free sample before the hit (the start itself when
    /// the very first sample collides).
    pub end: Pose,
    /// Some sample of the motion touches or overlaps a wall or an obstacle.
    pub collided: bool,
    /// Smallest clearance over the samples up to `end` (cm, see [`Map::clearance_cm`]); 0 when
    /// the motion collided. Only computed when asked for (`f64::INFINITY` otherwise).
    pub min_clearance_cm: f64,
    /// Poses tested, the end of the motion included.
    pub samples: u32,
}

impl Map {
    /// Tests the whole motion of the body from `start` with the constant `twist` for `dt_s`,
    /// not only its end: the exact arc is sampled so that no point of the body moves more than a
    /// quarter of the body side between two samples (at most [`MAX_SWEEP_SAMPLES`]). A square
    /// contains the disc of half its side, so consecutive samples overlap and together cover the
    /// centre line and all but a sliver of the swept band (1.6 % of the side deep at each
    /// edge): a thin wall in the way is hit however fast the robot moves, where testing the
    /// tick poses alone lets a body faster than one body length per tick pass through it.
    ///
    /// `measure_clearance` also computes the smallest clearance along the motion.
    pub fn sweep(
        &self,
        start: Pose,
        twist: Twist,
        dt_s: f64,
        body_cm: f64,
        measure_clearance: bool,
    ) -> Sweep {
        let travel = twist.v.abs() * dt_s.abs();
        let corner_travel =
            twist.omega.abs() * dt_s.abs() * body_cm * std::f64::consts::FRAC_1_SQRT_2;
        let step = 0.25 * body_cm;
        let needed = (travel.max(corner_travel) / step).ceil();
        let samples = if needed.is_finite() && step > 0.0 {
            (needed as u32).clamp(1, MAX_SWEEP_SAMPLES)
        } else {
            1
        };
        let mut out = Sweep {
            end: start,
            collided: false,
            min_clearance_cm: f64::INFINITY,
            samples: 0,
        };
        for i in 1..=samples {
            let tau_s = if i == samples {
                dt_s
            } else {
                dt_s * f64::from(i) / f64::from(samples)
            };
            let pose = start.advance(twist, tau_s);
            out.samples = i;
            if self.collides(pose, body_cm) {
                out.collided = true;
                out.min_clearance_cm = 0.0;
                return out;
            }
            if measure_clearance {
                out.min_clearance_cm = out.min_clearance_cm.min(self.clearance_cm(pose, body_cm));
            }
            out.end = pose;
        }
        out
    }
}

/// Kind bits of a [`PointIndex`] item; the low 30 bits are the obstacle's index in its list.
const ITEM_KIND: u32 = 0b11 << 30;
const ITEM_INDEX: u32 = !ITEM_KIND;
const ITEM_RECT: u32 = 0;
const ITEM_CIRCLE: u32 = 1 << 30;
const ITEM_SEGMENT: u32 = 2 << 30;
/// Buckets of a [`PointIndex`]: about four per obstacle, at most this many.
const MAX_BUCKETS: usize = 1 << 16;
/// Bound on a [`PointIndex`]'s bucket entries (2 MiB of `u32`).
const MAX_INDEX_ENTRIES: usize = 8 * MAX_BUCKETS;

/// A uniform grid of buckets over the map, each listing the obstacles whose bounding box
/// (padded by a rounding margin) touches it, for [`Map::point_blocked`]. A point inside an
/// obstacle lies in its bounding box, hence in a bucket that lists it, so looking only at the
/// point's bucket gives exactly the answer of looking at every obstacle. Obstacles are listed
/// smallest first while the entries fit in [`MAX_INDEX_ENTRIES`]; the larger rest (and any that
/// covers more than an eighth of the map) is kept in one list that every query checks, so the
/// index stays small whatever the map, and a query is never slower than testing every obstacle.
#[derive(Clone, PartialEq)]
struct PointIndex {
    side_cm: f64,
    nx: usize,
    ny: usize,
    /// Bucket b lists `items[starts[b]..starts[b + 1]]`.
    starts: Vec<u32>,
    items: Vec<u32>,
    /// Obstacles that cover too many buckets to list in each.
    everywhere: Vec<u32>,
}

impl std::fmt::Debug for PointIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The lists are derived from the obstacles; show the shape only.
        f.debug_struct("PointIndex")
            .field("side_cm", &self.side_cm)
            .field("buckets", &(self.nx, self.ny))
            .field("entries", &self.items.len())
            .field("everywhere", &self.everywhere.len())
            .finish()
    }
}

impl PointIndex {
    fn new(
        width_cm: f64,
        height_cm: f64,
        rects: &[Rect],
        circles: &[Circle],
        segments: &[Segment],
    ) -> Self {
        let n = rects.len() + circles.len() + segments.len();
        let target = (4 * n).clamp(1, MAX_BUCKETS) as f64;
        // Square buckets, about `target` of them over the map.
        let side_cm = (width_cm * height_cm / target)
            .sqrt()
            .max(f64::MIN_POSITIVE);
        let nx = ((width_cm / side_cm).ceil() as usize).clamp(1, MAX_BUCKETS);
        let ny = ((height_cm / side_cm).ceil() as usize).clamp(1, MAX_BUCKETS / nx);
        let mut boxes: Vec<(u32, [f64; 4])> = Vec::with_capacity(n);
        for (i, r) in rects.iter().enumerate() {
            boxes.push((
                ITEM_RECT | i as u32,
                [r.x_cm, r.y_cm, r.x_cm + r.w_cm, r.y_cm + r.h_cm],
            ));
        }
        for (i, c) in circles.iter().enumerate() {
            let b = [
                c.x_cm - c.r_cm,
                c.y_cm - c.r_cm,
                c.x_cm + c.r_cm,
                c.y_cm + c.r_cm,
            ];
            boxes.push((ITEM_CIRCLE | i as u32, b));
        }
        for (i, s) in segments.iter().enumerate() {
            let b = [
                s.x1_cm.min(s.x2_cm),
                s.y1_cm.min(s.y2_cm),
                s.x1_cm.max(s.x2_cm),
                s.y1_cm.max(s.y2_cm),
            ];
            boxes.push((ITEM_SEGMENT | i as u32, b));
        }
        let mut index = Self {
            side_cm,
            nx,
            ny,
            starts: vec![0; nx * ny + 1],
            items: Vec::new(),
            everywhere: Vec::new(),
        };
        let mut ranges: Vec<(usize, u32, [usize; 4])> = boxes
            .iter()
            .map(|&(item, b)| {
                let [x0, y0] = index.bucket(pad_down(b[0]), pad_down(b[1]));
                let [x1, y1] = index.bucket(pad_up(b[2]), pad_up(b[3]));
                ((x1 - x0 + 1) * (y1 - y0 + 1), item, [x0, y0, x1, y1])
            })
            .collect();
        ranges.sort_unstable();
        let mut budget = MAX_INDEX_ENTRIES;
        let listed = ranges
            .iter()
            .take_while(|(covered, _, _)| {
                let fits = *covered * 8 <= nx * ny && *covered <= budget;
                budget = budget.saturating_sub(*covered);
                fits
            })
            .count();
        index.everywhere = ranges[listed..].iter().map(|&(_, item, _)| item).collect();
        index.everywhere.sort_unstable();
        let ranges = &ranges[..listed];
        // Counting pass, prefix sums, filling pass: one allocation of the exact size.
        let mut counts = vec![0u32; nx * ny];
        for (_, _, [x0, y0, x1, y1]) in ranges {
            for by in *y0..=*y1 {
                for bx in *x0..=*x1 {
                    counts[by * nx + bx] += 1;
                }
            }
        }
        let mut total = 0u32;
        for (b, c) in counts.iter().enumerate() {
            index.starts[b] = total;
            total += c;
        }
        index.starts[nx * ny] = total;
        index.items = vec![0; total as usize];
        let mut fill: Vec<u32> = index.starts[..nx * ny].to_vec();
        for (_, item, [x0, y0, x1, y1]) in ranges {
            for by in *y0..=*y1 {
                for bx in *x0..=*x1 {
                    let b = by * nx + bx;
                    index.items[fill[b] as usize] = *item;
                    fill[b] += 1;
                }
            }
        }
        index
    }

    /// The bucket (column, row) holding (x, y), clamped to the grid; monotone in x and y.
    fn bucket(&self, x_cm: f64, y_cm: f64) -> [usize; 2] {
        let cell = |v: f64, n: usize| {
            let k = (v / self.side_cm).floor();
            if k >= 0.0 { (k as usize).min(n - 1) } else { 0 }
        };
        [cell(x_cm, self.nx), cell(y_cm, self.ny)]
    }

    /// The obstacles listed in the bucket of (x, y) (finite).
    fn candidates(&self, x_cm: f64, y_cm: f64) -> &[u32] {
        let [bx, by] = self.bucket(x_cm, y_cm);
        let b = by * self.nx + bx;
        &self.items[self.starts[b] as usize..self.starts[b + 1] as usize]
    }
}

/// A bounding-box coordinate moved outwards by more than any rounding of the exact tests.
fn pad_down(v: f64) -> f64 {
    v - (1e-9 * v.abs() + 1e-9)
}

fn pad_up(v: f64) -> f64 {
    v + (1e-9 * v.abs() + 1e-9)
}

fn validate_file(f: &MapFile) -> Violations {
    let mut v = Violations::new();
    v.range("", "width-cm", f.width_cm, MIN_MAP_SIZE_CM, MAX_MAP_SIZE_CM);
    v.range(
        "",
        "height-cm",
        f.height_cm,
        MIN_MAP_SIZE_CM,
        MAX_MAP_SIZE_CM,
    );
    let size_ok = v.is_empty();
    let (w, h) = (f.width_cm, f.height_cm);
    let lim = MAX_MAP_SIZE_CM;
    let count = |v: &mut Violations, key: &str, n: usize| {
        if n > MAX_OBSTACLES_PER_KIND {
            v.push(
                key,
                n,
                format!("at most {MAX_OBSTACLES_PER_KIND} entries are allowed"),
            );
        }
    };
    count(&mut v, "rect", f.rect.len());
    count(&mut v, "circle", f.circle.len());
    count(&mut v, "segment", f.segment.len());

    for (i, r) in f.rect.iter().enumerate() {
        let p = format!("rect[{i}]");
        let before = v.list.len();
        v.range(&p, "x-cm", r.x_cm, -lim, lim);
        v.range(&p, "y-cm", r.y_cm, -lim, lim);
        v.range(&p, "w-cm", r.w_cm, MIN_OBSTACLE_CM, lim);
        v.range(&p, "h-cm", r.h_cm, MIN_OBSTACLE_CM, lim);
        let overlaps = r.x_cm < w && r.x_cm + r.w_cm > 0.0 && r.y_cm < h && r.y_cm + r.h_cm > 0.0;
        if size_ok && v.list.len() == before && !overlaps {
            v.push(
                p,
                format!(
                    "{{ x-cm = {}, y-cm = {}, w-cm = {}, h-cm = {} }}",
                    r.x_cm, r.y_cm, r.w_cm, r.h_cm
                ),
                format!("must overlap the map 0..{w} × 0..{h} cm"),
            );
        }
    }
    for (i, c) in f.circle.iter().enumerate() {
        let p = format!("circle[{i}]");
        let before = v.list.len();
        v.range(&p, "x-cm", c.x_cm, -lim, lim);
        v.range(&p, "y-cm", c.y_cm, -lim, lim);
        v.range(&p, "r-cm", c.r_cm, MIN_OBSTACLE_CM, lim);
        let outside = Rect {
            x_cm: 0.0,
            y_cm: 0.0,
            w_cm: w,
            h_cm: h,
        };
        let overlaps = rect_distance(&outside, c.x_cm, c.y_cm) < c.r_cm;
        if size_ok && v.list.len() == before && !overlaps {
            v.push(
                p,
                format!(
                    "{{ x-cm = {}, y-cm = {}, r-cm = {} }}",
                    c.x_cm, c.y_cm, c.r_cm
                ),
                format!("must overlap the map 0..{w} × 0..{h} cm"),
            );
        }
    }
    for (i, s) in f.segment.iter().enumerate() {
        let p = format!("segment[{i}]");
        let before = v.list.len();
        v.range(&p, "x1-cm", s.x1_cm, -lim, lim);
        v.range(&p, "y1-cm", s.y1_cm, -lim, lim);
        v.range(&p, "x2-cm", s.x2_cm, -lim, lim);
        v.range(&p, "y2-cm", s.y2_cm, -lim, lim);
        if v.list.len() != before {
            continue;
        }
        let shown = format!(
            "{{ x1-cm = {}, y1-cm = {}, x2-cm = {}, y2-cm = {} }}",
            s.x1_cm, s.y1_cm, s.x2_cm, s.y2_cm
        );
        if s.x1_cm == s.x2_cm && s.y1_cm == s.y2_cm {
            v.push(p, shown, "the two end points must differ");
        } else if size_ok && !segment_crosses_box(s, w, h) {
            v.push(p, shown, format!("must cross the map 0..{w} × 0..{h} cm"));
        }
    }
    v
}

/// True when the segment has a piece of positive length strictly inside 0..w × 0..h
/// (Liang–Barsky clipping).
fn segment_crosses_box(s: &Segment, w: f64, h: f64) -> bool {
    let (dx, dy) = (s.x2_cm - s.x1_cm, s.y2_cm - s.y1_cm);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [
        (-dx, s.x1_cm),
        (dx, w - s.x1_cm),
        (-dy, s.y1_cm),
        (dy, h - s.y1_cm),
    ] {
        if p == 0.0 {
            if q <= 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    t0 < t1
}

/// Distance from a point to an axis-aligned rectangle (0 inside or on it).
fn rect_distance(r: &Rect, x: f64, y: f64) -> f64 {
    let dx = (r.x_cm - x).max(x - (r.x_cm + r.w_cm)).max(0.0);
    let dy = (r.y_cm - y).max(y - (r.y_cm + r.h_cm)).max(0.0);
    dx.hypot(dy)
}

fn point_segment_distance(x: f64, y: f64, s: &Segment) -> f64 {
    point_to_segment(x, y, s.x1_cm, s.y1_cm, s.x2_cm, s.y2_cm)
}

fn point_to_segment(x: f64, y: f64, ax: f64, ay: f64, bx: f64, by: f64) -> f64 {
    let (ex, ey) = (bx - ax, by - ay);
    let len2 = ex * ex + ey * ey;
    let t = if len2 > 0.0 {
        (((x - ax) * ex + (y - ay) * ey) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (x - (ax + t * ex)).hypot(y - (ay + t * ey))
}

/// The robot body: a square of half-side `h` centred at (cx, cy) with axes u = (c, s) and
/// v = (−s, c).
#[derive(Debug, Clone, Copy)]
struct Body {
    cx: f64,
    cy: f64,
    c: f64,
    s: f64,
    h: f64,
}

impl Body {
    fn new(pose: Pose, body_cm: f64) -> Self {
        let (s, c) = pose.theta.sin_cos();
        Self {
            cx: pose.x,
            cy: pose.y,
            c,
            s,
            h: 0.5 * body_cm.max(0.0),
        }
    }

    /// World point → body frame.
    fn local(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - self.cx, y - self.cy);
        (self.c * dx + self.s * dy, -self.s * dx + self.c * dy)
    }

    fn corners(&self) -> [(f64, f64); 4] {
        let (ux, uy) = (self.h * self.c, self.h * self.s);
        let (vx, vy) = (-self.h * self.s, self.h * self.c);
        [
            (self.cx + ux + vx, self.cy + uy + vy),
            (self.cx - ux + vx, self.cy - uy + vy),
            (self.cx - ux - vx, self.cy - uy - vy),
            (self.cx + ux - vx, self.cy + uy - vy),
        ]
    }

    /// Half of the body's axis-aligned bounding box side (the same along x and y).
    fn half_extent(&self) -> f64 {
        self.h * (self.c.abs() + self.s.abs())
    }

    /// Distance from a world point to the closest point of the square (0 inside).
    fn distance_to_point(&self, x: f64, y: f64) -> f64 {
        let (lx, ly) = self.local(x, y);
        let dx = (lx.abs() - self.h).max(0.0);
        let dy = (ly.abs() - self.h).max(0.0);
        dx.hypot(dy)
    }

    /// Signed gap between the body and the nearest boundary wall (≤ 0: touching or through).
    fn walls_gap(&self, w: f64, h: f64) -> f64 {
        let e = self.half_extent();
        (self.cx - e)
            .min(w - self.cx - e)
            .min(self.cy - e)
            .min(h - self.cy - e)
    }

    /// Separating-axis test against an axis-aligned rectangle (axes x, y, u, v).
    fn overlaps_rect(&self, r: &Rect) -> bool {
        let (hw, hh) = (0.5 * r.w_cm, 0.5 * r.h_cm);
        let dx = r.x_cm + hw - self.cx;
        let dy = r.y_cm + hh - self.cy;
        let (ca, sa) = (self.c.abs(), self.s.abs());
        let e = self.half_extent();
        dx.abs() <= hw + e
            && dy.abs() <= hh + e
            && (dx * self.c + dy * self.s).abs() <= self.h + hw * ca + hh * sa
            && (-dx * self.s + dy * self.c).abs() <= self.h + hw * sa + hh * ca
    }

    /// Separating-axis test against a segment in the body frame (axes x, y and the segment's
    /// normal).
    fn overlaps_segment(&self, s: &Segment) -> bool {
        let (ax, ay) = self.local(s.x1_cm, s.y1_cm);
        let (bx, by) = self.local(s.x2_cm, s.y2_cm);
        let h = self.h;
        if ax.max(bx) < -h || ax.min(bx) > h || ay.max(by) < -h || ay.min(by) > h {
            return false;
        }
        let (nx, ny) = (ay - by, bx - ax);
        (nx * ax + ny * ay).abs() <= h * (nx.abs() + ny.abs())
    }

    /// For disjoint convex polygons the closest pair has a vertex of one of them.
    fn clearance_rect(&self, r: &Rect) -> f64 {
        if self.overlaps_rect(r) {
            return 0.0;
        }
        let mut d = f64::INFINITY;
        for (x, y) in self.corners() {
            d = d.min(rect_distance(r, x, y));
        }
        let (x0, y0, x1, y1) = (r.x_cm, r.y_cm, r.x_cm + r.w_cm, r.y_cm + r.h_cm);
        for (x, y) in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)] {
            d = d.min(self.distance_to_point(x, y));
        }
        d
    }

    fn clearance_segment(&self, s: &Segment) -> f64 {
        if self.overlaps_segment(s) {
            return 0.0;
        }
        let mut d = self
            .distance_to_point(s.x1_cm, s.y1_cm)
            .min(self.distance_to_point(s.x2_cm, s.y2_cm));
        for (x, y) in self.corners() {
            d = d.min(point_segment_distance(x, y, s));
        }
        d
    }
}

/// Exit distance from the map's interior along the ray (origin strictly inside).
fn ray_walls(ox: f64, oy: f64, dx: f64, dy: f64, w: f64, h: f64) -> f64 {
    let axis = |o: f64, d: f64, hi: f64| {
        if d > 0.0 {
            (hi - o) / d
        } else if d < 0.0 {
            -o / d
        } else {
            f64::INFINITY
        }
    };
    axis(ox, dx, w).min(axis(oy, dy, h))
}

/// Slab test; `Some(0)` when the origin is inside.
fn ray_rect(ox: f64, oy: f64, dx: f64, dy: f64, r: &Rect) -> Option<f64> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for (o, d, lo, hi) in [
        (ox, dx, r.x_cm, r.x_cm + r.w_cm),
        (oy, dy, r.y_cm, r.y_cm + r.h_cm),
    ] {
        if d == 0.0 {
            if o < lo || o > hi {
                return None;
            }
        } else {
            let (a, b) = ((lo - o) / d, (hi - o) / d);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
    }
    if t0 > t1 || t1 < 0.0 {
        None
    } else {
        Some(t0.max(0.0))
    }
}

/// |o + t·d − c|² = r² with |d| = 1; `Some(0)` when the origin is inside.
fn ray_circle(ox: f64, oy: f64, dx: f64, dy: f64, c: &Circle) -> Option<f64> {
    let (wx, wy) = (ox - c.x_cm, oy - c.y_cm);
    let b = dx * wx + dy * wy;
    let k = wx * wx + wy * wy - c.r_cm * c.r_cm;
    if k <= 0.0 {
        return Some(0.0);
    }
    let disc = b * b - k;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t >= 0.0).then_some(t)
}

/// o + t·d = a + s·(b − a) with t ≥ 0, s ∈ [0, 1]; a collinear overlap hits at its near end.
fn ray_segment(ox: f64, oy: f64, dx: f64, dy: f64, s: &Segment) -> Option<f64> {
    let (ex, ey) = (s.x2_cm - s.x1_cm, s.y2_cm - s.y1_cm);
    let (wx, wy) = (s.x1_cm - ox, s.y1_cm - oy);
    let cross = |ax: f64, ay: f64, bx: f64, by: f64| ax * by - ay * bx;
    let denom = cross(dx, dy, ex, ey);
    if denom != 0.0 {
        let t = cross(wx, wy, ex, ey) / denom;
        let u = cross(wx, wy, dx, dy) / denom;
        return (t >= 0.0 && (0.0..=1.0).contains(&u)).then_some(t);
    }
    if cross(wx, wy, dx, dy) != 0.0 {
        return None;
    }
    let ta = wx * dx + wy * dy;
    let tb = (s.x2_cm - ox) * dx + (s.y2_cm - oy) * dy;
    if ta.max(tb) < 0.0 {
        None
    } else {
        Some(ta.min(tb).max(0.0))
    }
}

/// N_s: the robot carries five range sensors (Table 4.4).
pub const N_SENSORS: usize = 5;

/// Upper bound on rays per beam, so that a scan's cost is bounded whatever the parameters.
pub const MAX_RAYS_PER_BEAM: usize = 64;

/// One scan d_r or d_v: index k holds sensor m = k − 2, so index 0 is the rightmost
/// (axis −60°) and index 4 the leftmost (+60°). A value of D_max means nothing was seen.
pub type Ranges = [f64; N_SENSORS];

/// The sensor index m ∈ {−2, …, 2} of array index k ∈ {0, …, 4}.
pub const fn sensor_m(index: usize) -> i32 {
    index as i32 - (N_SENSORS as i32 - 1) / 2
}

/// The IR range sensors of §9.1 / Table 4.4 and the virtual sensor model [A-6].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct RangeSensorParams {
    /// R_s: the sensors sit on a circle of this radius around the robot centre (cm).
    pub mount_radius_cm: f64,
    /// Δθ_s: angle between neighbouring sensor axes; axes at m·Δθ_s, m = −2..2 [R-14] (deg).
    pub spacing_deg: f64,
    /// θ_s = 25°, read as each sensor's beam width (field of view) [R-14] (deg).
    pub beam_width_deg: f64,
    /// Rays cast evenly across the beam, edges included; the reading is their minimum [A-6].
    pub rays_per_beam: usize,
    /// D_min (cm).
    pub min_range_cm: f64,
    /// D_max (cm); a reading of D_max means nothing detected.
    pub max_range_cm: f64,
}

impl Default for RangeSensorParams {
    fn default() -> Self {
        Self {
            mount_radius_cm: 4.5,
            spacing_deg: 30.0,
            beam_width_deg: 25.0,
            rays_per_beam: 5,
            min_range_cm: 0.0,
            max_range_cm: 40.0,
        }
    }
}

impl RangeSensorParams {
    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "mount-radius-cm", self.mount_radius_cm, 0.0, 100.0);
        v.range(prefix, "spacing-deg", self.spacing_deg, 0.0, 90.0);
        v.range(prefix, "beam-width-deg", self.beam_width_deg, 0.0, 180.0);
        v.range_int(
            prefix,
            "rays-per-beam",
            i64::try_from(self.rays_per_beam).unwrap_or(i64::MAX),
            1,
            MAX_RAYS_PER_BEAM as i64,
        );
        v.range(prefix, "max-range-cm", self.max_range_cm, 0.1, 10_000.0);
        v.range(prefix, "min-range-cm", self.min_range_cm, 0.0, 10_000.0);
        if self.min_range_cm >= self.max_range_cm {
            v.push(
                join(prefix, "min-range-cm"),
                self.min_range_cm,
                format!("must be less than max-range-cm = {}", self.max_range_cm),
            );
        }
    }

    /// Body-frame axis of sensor m: m·Δθ_s (rad) [R-14].
    pub fn sensor_axis_rad(&self, m: i32) -> f64 {
        f64::from(m) * self.spacing_deg.to_radians()
    }

    /// Body-frame axis of the sensor at array index k (rad).
    pub fn axis_rad(&self, index: usize) -> f64 {
        self.sensor_axis_rad(sensor_m(index))
    }

    /// World position of the sensor at array index k: R_s along its axis from the centre.
    pub fn origin_cm(&self, pose: Pose, index: usize) -> (f64, f64) {
        let (s, c) = (pose.theta + self.axis_rad(index)).sin_cos();
        (
            pose.x + self.mount_radius_cm * c,
            pose.y + self.mount_radius_cm * s,
        )
    }

    /// Number of rays actually cast per beam: `rays_per_beam` bounded to 1..=64.
    pub fn ray_count(&self) -> usize {
        self.rays_per_beam.clamp(1, MAX_RAYS_PER_BEAM)
    }

    /// Offset of ray k from the sensor axis: evenly spaced across ±θ_s/2 (rad) [A-6].
    pub fn ray_offset_rad(&self, k: usize) -> f64 {
        let n = self.ray_count();
        if n <= 1 {
            return 0.0;
        }
        let bw = self.beam_width_deg.to_radians();
        -0.5 * bw + bw * k as f64 / (n - 1) as f64
    }
}

/// The five range readings at `pose` (spec §9.1, [A-6]): for each sensor, the minimum over
/// its rays cast from its origin, clipped to [D_min, D_max]. Noise-free: the plant adds noise
/// with its own generator.
pub fn scan(map: &Map, pose: Pose, params: &RangeSensorParams) -> Ranges {
    let (lo, hi) = (params.min_range_cm, params.max_range_cm);
    let mut out = [hi; N_SENSORS];
    for (index, reading) in out.iter_mut().enumerate() {
        let (ox, oy) = params.origin_cm(pose, index);
        let axis = pose.theta + params.axis_rad(index);
        let mut d = hi;
        for k in 0..params.ray_count() {
            d = d.min(map.ray_cm(ox, oy, axis + params.ray_offset_rad(k), hi));
        }
        // Not f64::clamp: it panics when lo > hi, and parameters may be unvalidated.
        *reading = d.max(lo).min(hi);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::Rng;
    use std::f64::consts::{FRAC_PI_2, PI};

    const W: f64 = 7.5;

    fn thesis_like() -> Map {
        Map::builder(312.0, 153.0)
            .rect(100.0, 40.0, 20.0, 30.0)
            .circle(200.0, 100.0, 10.0)
            .segment(250.0, 20.0, 290.0, 60.0)
            .build()
            .unwrap()
    }

    #[test]
    fn map_parses_documented_example() {
        let text = r#"
            name = "thesis-sim"
            width-cm = 312.0
            height-cm = 153.0
            [[rect]]
            x-cm = 100.0
            y-cm = 40.0
            w-cm = 20.0
            h-cm = 30.0
            [[circle]]
            x-cm = 200.0
            y-cm = 100.0
            r-cm = 10.0
            [[segment]]
            x1-cm = 250.0
            y1-cm = 20.0
            x2-cm = 290.0
            y2-cm = 60.0
        "#;
        let m = Map::from_toml_str(text).unwrap();
        assert_eq!(m.name(), Some("thesis-sim"));
        assert_eq!((m.width_cm(), m.height_cm()), (312.0, 153.0));
        assert_eq!(
            m.rects(),
            &[Rect {
                x_cm: 100.0,
                y_cm: 40.0,
                w_cm: 20.0,
                h_cm: 30.0
            }]
        );
        assert_eq!(m.circles().len(), 1);
        assert_eq!(m.segments().len(), 1);
        let mut m2 = thesis_like();
        m2.name = Some("thesis-sim".into());
        assert_eq!(m, m2);
    }

    #[test]
    fn map_round_trips_through_its_file_format() {
        let m = thesis_like();
        let back = Map::from_toml_str(&m.to_toml_string().unwrap()).unwrap();
        assert_eq!(back, m);
        let odd = Map::builder(100.0, 80.0)
            .name("odd")
            .circle(0.1 + 0.2, 1.0 / 3.0, 1e-2)
            .build()
            .unwrap();
        assert_eq!(
            Map::from_toml_str(&odd.to_toml_string().unwrap()).unwrap(),
            odd
        );
    }

    #[test]
    fn map_file_in_docs_parses() {
        let doc = include_str!("../../docs/map-format.md");
        let start = doc.find("```toml").unwrap() + "```toml".len();
        let end = start + doc[start..].find("```").unwrap();
        let m = Map::from_toml_str(&doc[start..end]).unwrap();
        assert_eq!((m.width_cm(), m.height_cm()), (312.0, 153.0));
        assert!(!m.rects().is_empty());
    }

    #[test]
    fn map_unknown_key_error_names_key() {
        let text = "width-cm = 10.0\nheight-cm = 10.0\n[[rect]]\nx-cm = 1.0\ny-cm = 1.0\nw-cm = 1.0\nh-cm = 1.0\ncolour = 3\n";
        let e = Map::from_toml_str(text).unwrap_err();
        assert!(matches!(e, MapError::Syntax(_)));
        assert!(e.to_string().contains("colour"), "{e}");
        let e = Map::from_toml_str("width-cm = 10.0\nheight-cm = 10.0\nwidht = 1").unwrap_err();
        assert!(e.to_string().contains("widht"), "{e}");
    }

    #[test]
    fn map_missing_key_error_names_key() {
        let e = Map::from_toml_str("width-cm = 10.0").unwrap_err();
        assert!(e.to_string().contains("height-cm"), "{e}");
    }

    #[test]
    fn map_invalid_values_report_every_violation_with_path() {
        let text = r#"
            width-cm = 312.0
            height-cm = 0.5
            [[rect]]
            x-cm = 1.0
            y-cm = 1.0
            w-cm = 1.0
            h-cm = 1.0
            [[rect]]
            x-cm = 1.0
            y-cm = 1.0
            w-cm = 1.0
            h-cm = 1.0
            [[rect]]
            x-cm = 1.0
            y-cm = 1.0
            w-cm = -1.0
            h-cm = 1.0
            [[circle]]
            x-cm = 1.0
            y-cm = nan
            r-cm = 0.0
            [[segment]]
            x1-cm = 3.0
            y1-cm = 3.0
            x2-cm = 3.0
            y2-cm = 3.0
        "#;
        let e = Map::from_toml_str(text).unwrap_err();
        let MapError::Invalid(v) = &e else {
            panic!("{e}")
        };
        let shown = e.to_string();
        assert_eq!(v.list.len(), 5, "{shown}");
        assert!(
            shown.contains("height-cm = 0.5: must be between 1 and 100000"),
            "{shown}"
        );
        assert!(
            shown.contains("rect[2].w-cm = -1: must be between 0.01 and 100000"),
            "{shown}"
        );
        assert!(shown.contains("circle[0].y-cm = NaN"), "{shown}");
        assert!(shown.contains("circle[0].r-cm = 0"), "{shown}");
        assert!(shown.contains("segment[0] = "), "{shown}");
        assert_eq!(shown.lines().count(), 5);
    }

    #[test]
    fn map_obstacles_outside_map_are_rejected() {
        let e = Map::builder(100.0, 50.0)
            .rect(100.0, 10.0, 5.0, 5.0)
            .rect(95.0, 10.0, 10.0, 5.0)
            .circle(-5.0, 25.0, 5.0)
            .circle(-4.0, 25.0, 5.0)
            .segment(-10.0, -1.0, 110.0, -1.0)
            .segment(-10.0, 10.0, 110.0, 10.0)
            .build()
            .unwrap_err();
        let shown = e.to_string();
        assert_eq!(shown.lines().count(), 3, "{shown}");
        assert!(shown.contains("rect[0] = { x-cm = 100"), "{shown}");
        assert!(shown.contains("circle[0] = "), "{shown}");
        assert!(shown.contains("segment[0] = "), "{shown}");
        assert!(
            shown.contains("must overlap the map 0..100 × 0..50 cm"),
            "{shown}"
        );
    }

    #[test]
    fn map_empty_has_only_walls() {
        let m = Map::empty(100.0, 50.0).unwrap();
        assert!(m.rects().is_empty() && m.circles().is_empty() && m.segments().is_empty());
        assert!(!m.collides(Pose::new(50.0, 25.0, 0.3), W));
        assert!(Map::empty(0.0, 50.0).is_err());
    }

    #[test]
    fn collides_walls_account_for_rotation() {
        let m = Map::empty(100.0, 50.0).unwrap();
        // Axis-aligned, 3.75 cm half-side: free at x = 3.8, touching at 3.75.
        assert!(!m.collides(Pose::new(3.8, 25.0, 0.0), W));
        assert!(m.collides(Pose::new(3.75, 25.0, 0.0), W));
        // At 45° the half-extent is 3.75·√2 = 5.303 cm.
        assert!(m.collides(Pose::new(5.0, 25.0, PI / 4.0), W));
        assert!(!m.collides(Pose::new(5.31, 25.0, PI / 4.0), W));
        assert!((m.clearance_cm(Pose::new(10.0, 25.0, 0.0), W) - 6.25).abs() < 1e-12);
        assert!(m.collides(Pose::new(f64::NAN, 25.0, 0.0), W));
    }

    #[test]
    fn collides_rect_corner_case_needs_rotated_axes() {
        // A rotated body whose bounding box overlaps a rect corner but whose body does not:
        // only the body's own axes separate them.
        let m = Map::builder(100.0, 100.0)
            .rect(50.0, 50.0, 10.0, 10.0)
            .build()
            .unwrap();
        let h = W / 2.0;
        let d = h * 2f64.sqrt(); // centre-to-corner of the body
        // Body at 45°, its corner-free flat side facing the rect corner at (50, 50).
        let c = 50.0 - (h + 0.2) / 2f64.sqrt();
        let p = Pose::new(c, c, PI / 4.0);
        assert!(c + d > 50.0, "bounding boxes overlap");
        assert!(!m.collides(p, W));
        let cl = m.clearance_cm(p, W);
        assert!((cl - 0.2).abs() < 1e-9, "{cl}");
        let p = Pose::new(c + 0.15, c + 0.15, PI / 4.0);
        assert!(m.collides(p, W));
    }

    #[test]
    fn collides_circle_uses_closest_point_of_rotated_square() {
        let m = Map::builder(100.0, 100.0)
            .circle(50.0, 50.0, 5.0)
            .build()
            .unwrap();
        // Centre 10 cm left of the circle centre: gap 10 − 5 − 3.75 = 1.25 cm.
        let p = Pose::new(40.0, 50.0, 0.0);
        assert!(!m.collides(p, W));
        assert!((m.clearance_cm(p, W) - 1.25).abs() < 1e-12);
        // Rotated 45°: a corner points at the circle, 10 − 3.75√2 − 5 = −0.303 → collides.
        assert!(m.collides(Pose::new(40.0, 50.0, PI / 4.0), W));
    }

    #[test]
    fn collides_segment_crossing_body() {
        let m = Map::builder(100.0, 100.0)
            .segment(20.0, 10.0, 20.0, 90.0)
            .build()
            .unwrap();
        assert!(m.collides(Pose::new(22.0, 50.0, 0.3), W));
        assert!(!m.collides(Pose::new(25.0, 50.0, 0.0), W));
        assert!((m.clearance_cm(Pose::new(25.0, 50.0, 0.0), W) - 1.25).abs() < 1e-12);
        // Beyond the segment's end the closest feature is its end point.
        let cl = m.clearance_cm(Pose::new(20.0, 94.0, 0.0), W);
        assert!((cl - 0.25).abs() < 1e-12, "{cl}");
    }

    /// Issue 14, finding 11: at 500 cm/s a 50 ms tick moves 25 cm, more than three bodies;
    /// the tick poses are both free of the thin wall in between, the swept motion is not.
    #[test]
    fn sweep_finds_a_thin_wall_between_two_free_tick_poses() {
        let m = Map::builder(200.0, 100.0)
            .segment(60.0, 10.0, 60.0, 90.0)
            .build()
            .unwrap();
        let start = Pose::new(50.0, 50.0, 0.0);
        let twist = Twist::new(500.0, 0.0);
        let end = start.advance(twist, 0.05);
        assert!(
            !m.collides(start, W) && !m.collides(end, W),
            "both tick poses free"
        );
        let s = m.sweep(start, twist, 0.05, W, true);
        assert!(s.collided);
        assert_eq!(s.min_clearance_cm, 0.0);
        assert!(
            s.end.x + W / 2.0 < 60.0,
            "stopped before the wall: {:?}",
            s.end
        );
        assert!(s.end.x > start.x, "moved up to the wall: {:?}", s.end);
        assert!(!m.collides(s.end, W));
        // 25 cm in quarter bodies (1.875 cm): 14 samples 1.79 cm apart; the 4th, at x = 57.1,
        // is the first whose front (x + 3.75) reaches the wall.
        assert_eq!(s.samples, 4);
    }

    #[test]
    fn sweep_of_a_free_motion_ends_at_the_tick_pose_with_its_smallest_clearance() {
        let m = Map::builder(200.0, 100.0)
            .circle(100.0, 62.0, 5.0)
            .build()
            .unwrap();
        let start = Pose::new(50.0, 50.0, 0.0);
        let twist = Twist::new(400.0, 0.0);
        let s = m.sweep(start, twist, 0.25, W, true);
        assert!(!s.collided);
        assert_eq!(s.end, start.advance(twist, 0.25));
        // Passing under the circle: 62 − 5 − 50 − 3.75 = 3.25 cm at x = 100, far below the
        // clearance at either end.
        assert!(s.min_clearance_cm <= 3.25 + 0.1, "{}", s.min_clearance_cm);
        assert!(m.clearance_cm(start, W) > 10.0 && m.clearance_cm(s.end, W) > 10.0);
        // A rotation in place samples by the corners' travel; a standstill tests one pose.
        assert!(m.sweep(start, Twist::new(0.0, 6.0), 1.0, W, false).samples > 1);
        let still = m.sweep(start, Twist::ZERO, 0.05, W, false);
        assert_eq!((still.samples, still.end), (1, start));
        assert_eq!(still.min_clearance_cm, f64::INFINITY);
    }

    #[test]
    fn distance_to_obstacle_examples() {
        let m = thesis_like();
        assert_eq!(m.distance_to_obstacle(110.0, 50.0), 0.0);
        assert!((m.distance_to_obstacle(90.0, 50.0) - 10.0).abs() < 1e-12);
        assert!((m.distance_to_obstacle(200.0, 85.0) - 5.0).abs() < 1e-12);
        assert!((m.distance_to_obstacle(2.0, 80.0) - 2.0).abs() < 1e-12);
        assert!(m.point_blocked(110.0, 50.0));
        assert!(m.point_blocked(270.0, 40.0), "on the segment");
        assert!(m.point_blocked(0.0, 40.0), "on the boundary");
        assert!(!m.point_blocked(90.0, 50.0));
    }

    #[test]
    fn ray_hits_known_obstacles() {
        let m = thesis_like();
        assert!((m.ray_cm(50.0, 50.0, 0.0, 1000.0) - 50.0).abs() < 1e-12);
        assert!((m.ray_cm(50.0, 50.0, PI, 1000.0) - 50.0).abs() < 1e-12);
        assert!((m.ray_cm(50.0, 50.0, 0.0, 30.0) - 30.0).abs() < 1e-12);
        assert!((m.ray_cm(200.0, 60.0, FRAC_PI_2, 1000.0) - 30.0).abs() < 1e-12);
        // The diagonal segment y = x − 230 seen from (270, 10) going up: hits at y = 40.
        assert!((m.ray_cm(270.0, 10.0, FRAC_PI_2, 1000.0) - 30.0).abs() < 1e-9);
        assert_eq!(m.ray_cm(110.0, 50.0, 0.0, 40.0), 0.0, "origin inside");
        assert!((m.ray_cm(50.0, 100.0, FRAC_PI_2, 1000.0) - 53.0).abs() < 1e-12);
    }

    #[test]
    fn ray_collinear_with_segment_hits_near_end() {
        let m = Map::builder(100.0, 100.0)
            .segment(30.0, 50.0, 60.0, 50.0)
            .build()
            .unwrap();
        // Only the exactly collinear case: a ray a rounding error off the line passes beside
        // a zero-thickness wall, which is the right answer for that ray.
        assert!((m.ray_cm(10.0, 50.0, 0.0, 100.0) - 20.0).abs() < 1e-12);
        assert!(
            (m.ray_cm(45.0, 50.0, 0.0, 100.0)).abs() < 1e-12,
            "origin on the wall"
        );
    }

    /// The centre sensor sees a wall straight ahead at the known distance; sensors whose
    /// beams cannot reach anything within D_max read D_max.
    #[test]
    fn scan_wall_ahead_centre_reads_distance_outer_read_max() {
        let m = Map::builder(200.0, 100.0)
            .rect(80.0, 0.0, 10.0, 100.0)
            .build()
            .unwrap();
        let p = RangeSensorParams::default();
        let r = scan(&m, Pose::new(50.0, 50.0, 0.0), &p);
        // Centre sensor origin at x = 54.5; its axial ray is the shortest.
        assert!((r[2] - 25.5).abs() < 1e-12, "{r:?}");
        // ±30° sensors: shortest ray at 30° − 12.5° = 17.5° from +x.
        let ox = 50.0 + 4.5 * 30f64.to_radians().cos();
        let expect = (80.0 - ox) / 17.5f64.to_radians().cos();
        assert!(
            (r[1] - expect).abs() < 1e-9 && (r[3] - expect).abs() < 1e-9,
            "{r:?}"
        );
        // ±60° sensors: (80 − 52.25)/cos 47.5° = 41.1 > 40, and the top/bottom walls are
        // farther still.
        assert_eq!(r[0], 40.0);
        assert_eq!(r[4], 40.0);
    }

    #[test]
    fn scan_index_zero_is_rightmost_sensor() {
        // A wall only on the robot's right (y small when heading +x).
        let m = Map::builder(200.0, 200.0)
            .rect(0.0, 0.0, 200.0, 80.0)
            .build()
            .unwrap();
        let p = RangeSensorParams::default();
        let r = scan(&m, Pose::new(100.0, 100.0, 0.0), &p);
        assert_eq!(sensor_m(0), -2);
        assert_eq!(sensor_m(4), 2);
        assert!(r[0] < 40.0, "{r:?}");
        assert_eq!(r[4], 40.0, "{r:?}");
        assert!((p.axis_rad(0) + 60f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn scan_clips_to_min_range() {
        let m = Map::builder(200.0, 100.0)
            .rect(80.0, 0.0, 10.0, 100.0)
            .build()
            .unwrap();
        let p = RangeSensorParams {
            min_range_cm: 3.0,
            ..Default::default()
        };
        let r = scan(&m, Pose::new(74.0, 50.0, 0.0), &p);
        assert_eq!(r[2], 3.0);
    }

    #[test]
    fn sensor_params_default_validates_and_bad_values_are_named() {
        let mut v = Violations::new();
        RangeSensorParams::default().validate("sensors", &mut v);
        assert!(v.is_empty(), "{v}");
        let bad = RangeSensorParams {
            rays_per_beam: 0,
            min_range_cm: 50.0,
            ..Default::default()
        };
        bad.validate("sensors", &mut v);
        let s = v.to_string();
        assert!(s.contains("sensors.rays-per-beam = 0"), "{s}");
        assert!(
            s.contains("sensors.min-range-cm = 50: must be less than"),
            "{s}"
        );
        let p: RangeSensorParams = toml::from_str("max-range-cm = 30.0").unwrap();
        assert_eq!(p.max_range_cm, 30.0);
        assert_eq!(p.mount_radius_cm, 4.5);
    }

    fn arb_map() -> impl Strategy<Value = Map> {
        (
            prop::collection::vec((0.0..90.0, 0.0..70.0, 0.5..20.0, 0.5..20.0), 0..4),
            prop::collection::vec((0.0..100.0, 0.0..80.0, 0.5..10.0), 0..3),
            prop::collection::vec((5.0..95.0, 5.0..75.0, 5.0..95.0, 5.0..75.0), 0..3),
        )
            .prop_map(|(rs, cs, ss)| {
                let mut b = Map::builder(100.0, 80.0);
                for (x, y, w, h) in rs {
                    b = b.rect(x, y, w, h);
                }
                for (x, y, r) in cs {
                    b = b.circle(x, y, r);
                }
                for (x1, y1, x2, y2) in ss {
                    if (x1, y1) != (x2, y2) {
                        b = b.segment(x1, y1, x2, y2);
                    }
                }
                b.build().unwrap()
            })
    }

    /// Sample points of the body square on an (n+1) × (n+1) grid, edges included.
    fn body_samples(pose: Pose, body: f64, n: usize, mut f: impl FnMut(f64, f64)) {
        let (s, c) = pose.theta.sin_cos();
        for i in 0..=n {
            for j in 0..=n {
                let u = body * (i as f64 / n as f64 - 0.5);
                let v = body * (j as f64 / n as f64 - 0.5);
                f(pose.x + u * c - v * s, pose.y + u * s + v * c);
            }
        }
    }

    /// The sampled-point reference for `collides` and `clearance_cm`: a blocked sample
    /// implies a collision; a collision implies an obstacle within the sampling resolution;
    /// `collides` ⇔ clearance = 0; and the clearance equals the distance of the nearest
    /// sample up to half the sample spacing.
    fn check_against_samples(m: &Map, pose: Pose, body: f64) -> Result<(), TestCaseError> {
        let n = 40;
        let spacing = body / n as f64;
        let mut any_blocked = false;
        let mut min_d = f64::INFINITY;
        body_samples(pose, body, n, |px, py| {
            any_blocked |= m.point_blocked(px, py);
            min_d = min_d.min(m.distance_to_obstacle(px, py));
        });
        let hit = m.collides(pose, body);
        let cl = m.clearance_cm(pose, body);
        prop_assert_eq!(hit, cl == 0.0, "clearance {}", cl);
        if any_blocked {
            prop_assert!(hit);
        }
        if hit {
            prop_assert!(min_d <= spacing / 2f64.sqrt() + 1e-9, "min_d {}", min_d);
        } else {
            prop_assert!(cl <= min_d + 1e-9, "cl {} min_d {}", cl, min_d);
            prop_assert!(
                min_d <= cl + spacing / 2.0 + 1e-9,
                "cl {} min_d {}",
                cl,
                min_d
            );
        }
        Ok(())
    }

    fn ray_march(m: &Map, x: f64, y: f64, a: f64, max: f64, step: f64) -> f64 {
        let (s, c) = a.sin_cos();
        let mut t = 0.0;
        while t < max {
            if m.point_blocked(x + t * c, y + t * s) {
                return t;
            }
            t += step;
        }
        max
    }

    /// `Map::point_blocked` without the index: every obstacle tested.
    fn point_blocked_reference(m: &Map, x: f64, y: f64) -> bool {
        if !(x > 0.0 && x < m.width_cm && y > 0.0 && y < m.height_cm) {
            return true;
        }
        m.rects.iter().any(|r| rect_distance(r, x, y) <= 0.0)
            || m.circles
                .iter()
                .any(|c| (x - c.x_cm).hypot(y - c.y_cm) <= c.r_cm)
            || m.segments
                .iter()
                .any(|s| point_segment_distance(x, y, s) <= 0.0)
    }

    /// Points on and next to every obstacle's boundary, where a bucket error would show.
    fn boundary_points(m: &Map) -> Vec<(f64, f64)> {
        let mut pts = Vec::new();
        let nudge = |v: f64| [v, v.next_up(), v.next_down(), v + 1e-6, v - 1e-6];
        for r in &m.rects {
            for x in nudge(r.x_cm).into_iter().chain(nudge(r.x_cm + r.w_cm)) {
                for y in nudge(r.y_cm).into_iter().chain(nudge(r.y_cm + r.h_cm)) {
                    pts.push((x, y));
                }
            }
        }
        for c in &m.circles {
            for k in 0..16 {
                let a = k as f64 * PI / 8.0;
                for x in nudge(c.x_cm + c.r_cm * a.cos()) {
                    pts.push((x, c.y_cm + c.r_cm * a.sin()));
                }
            }
        }
        for s in &m.segments {
            for t in [0.0, 0.25, 0.5, 1.0] {
                let x = s.x1_cm + t * (s.x2_cm - s.x1_cm);
                let y = s.y1_cm + t * (s.y2_cm - s.y1_cm);
                pts.extend(nudge(x).into_iter().map(|x| (x, y)));
            }
        }
        pts
    }

    /// The index changes nothing: on maps with hundreds of obstacles (several per bucket, and
    /// map-sized ones in the list every query checks), every point on, next to and between the
    /// obstacles' boundaries gets the answer of testing every obstacle.
    #[test]
    fn point_blocked_with_the_index_equals_testing_every_obstacle() {
        let mut rng = rand_pcg::Pcg64Mcg::new(14);
        for n in [0usize, 1, 7, 60, 400] {
            let mut b = Map::builder(1000.0, 600.0);
            for _ in 0..n {
                let (x, y) = (rng.random_range(0.0..990.0), rng.random_range(0.0..590.0));
                b = match rng.random_range(0..3) {
                    0 => b.rect(
                        x,
                        y,
                        rng.random_range(0.01..10.0),
                        rng.random_range(0.01..10.0),
                    ),
                    1 => b.circle(x, y, rng.random_range(0.01..8.0)),
                    _ => b.segment(
                        x,
                        y,
                        (x + rng.random_range(-9.0..9.0)).clamp(0.0, 1000.0),
                        y + 5.0,
                    ),
                };
            }
            // A rectangle over a quarter of the map: kept in the list every query checks.
            if n == 400 {
                b = b.rect(600.0, 200.0, 300.0, 300.0);
            }
            let m = b.build().unwrap();
            if n == 400 {
                assert!(!m.index.everywhere.is_empty(), "{:?}", m.index);
            }
            let mut pts = boundary_points(&m);
            for _ in 0..20_000 {
                pts.push((
                    rng.random_range(-1.0..1001.0),
                    rng.random_range(-1.0..601.0),
                ));
            }
            for (x, y) in pts {
                assert_eq!(
                    m.point_blocked(x, y),
                    point_blocked_reference(&m, x, y),
                    "{n} obstacles, ({x}, {y})"
                );
            }
        }
    }

    /// Issue 14, finding 12: the waypoint planner samples every cell of a 30 × 30 m map (9 M
    /// points) and each sample tested all 1 000 circles of the map (76 s). Through the index a
    /// sample examines only a handful: the work per sample no longer grows with the map's
    /// obstacles (counted, not timed; the time is `yonder-bench sim`'s planner case).
    #[test]
    fn point_queries_on_a_large_map_examine_only_nearby_obstacles() {
        let mut rng = rand_pcg::Pcg64Mcg::new(12);
        let mut b = Map::builder(3000.0, 3000.0);
        for _ in 0..1000 {
            let (x, y) = (
                rng.random_range(30.0..2970.0),
                rng.random_range(30.0..2970.0),
            );
            b = b.circle(x, y, rng.random_range(2.0..20.0));
        }
        let m = b.build().unwrap();
        let mut worst = 0;
        for i in 0..300 {
            for j in 0..300 {
                let (x, y) = (5.0 + 10.0 * f64::from(i), 5.0 + 10.0 * f64::from(j));
                worst = worst.max(m.index.candidates(x, y).len() + m.index.everywhere.len());
            }
        }
        assert!(
            worst <= 16,
            "a point query examines up to {worst} of 1000 obstacles: {:?}",
            m.index
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// The exact collision test and the clearance agree with the sampled-point reference
        /// (`check_against_samples`) for random maps and postures.
        #[test]
        fn collides_and_clearance_match_sampled_reference(
            m in arb_map(),
            x in -5.0..105.0f64, y in -5.0..85.0f64, th in -PI..PI, body in 1.0..20.0f64,
        ) {
            check_against_samples(&m, Pose::new(x, y, th), body)?;
        }

        /// The same reference with the body placed around a rectangle's corner, where only
        /// the body's own axes can separate the two (uniform poses rarely land there).
        #[test]
        fn collides_near_rect_corner_matches_sampled_reference(
            rx in 20.0..60.0f64, ry in 20.0..40.0f64, rw in 1.0..20.0f64, rh in 1.0..20.0f64,
            corner in 0..4usize, r in 0.0..8.0f64, phi in -PI..PI, th in -PI..PI,
        ) {
            let m = Map::builder(100.0, 80.0).rect(rx, ry, rw, rh).build().unwrap();
            let (cx, cy) = [(rx, ry), (rx + rw, ry), (rx + rw, ry + rh), (rx, ry + rh)][corner];
            let pose = Pose::new(cx + r * phi.cos(), cy + r * phi.sin(), th);
            check_against_samples(&m, pose, W)?;
        }

        /// Ray casting agrees with brute-force marching along the ray: it never passes a
        /// blocked point the march found, and every hit it reports lies on an obstacle.
        #[test]
        fn ray_matches_brute_force_marching(
            m in arb_map(),
            x in 0.5..99.5f64, y in 0.5..79.5f64, a in -PI..PI, max in 1.0..60.0f64,
        ) {
            prop_assume!(!m.point_blocked(x, y));
            let step = 0.005;
            let t = m.ray_cm(x, y, a, max);
            prop_assert!((0.0..=max).contains(&t));
            let (s, c) = a.sin_cos();
            if t < max {
                prop_assert!(m.distance_to_obstacle(x + t * c, y + t * s) < 1e-6);
            }
            // Marching sees rectangles, circles and walls; thin segments need the crossing
            // test, so compare against a map without them.
            let solid = {
                let mut b = Map::builder(m.width_cm(), m.height_cm());
                for r in m.rects() { b = b.rect(r.x_cm, r.y_cm, r.w_cm, r.h_cm); }
                for k in m.circles() { b = b.circle(k.x_cm, k.y_cm, k.r_cm); }
                b.build().unwrap()
            };
            let ts = solid.ray_cm(x, y, a, max);
            let tm = ray_march(&solid, x, y, a, max, step);
            prop_assert!(ts <= tm + step + 1e-9, "ray {} march {}", ts, tm);
            prop_assert!(t <= ts + 1e-9);
            if ts < tm - step {
                // Only a grazing hit the march stepped over may come earlier.
                prop_assert!(solid.distance_to_obstacle(x + ts * c, y + ts * s) < 1e-6);
            }
        }
    }
}
