//! The Posture Estimator of the local site (spec §5): an observer on the exact unicycle model
//! that predicts the real robot's posture at the start of each user command from the stored
//! commands and the delayed feedback P_r(j).
//!
//! The recursion is the thesis's observer
//! `P_e(j+1) = P_e(j) + J(θ_e(j))·H(u(j)) + K_e·(P_r(j) − P_e(j))` applied exactly (§5.2): every
//! feedback packet is applied in ascending j on a chain that is re-propagated to the present
//! through the stored commands [R-6], so late, bunched, duplicate, out-of-order and missing
//! feedback all give the answer of the recursion.

use crate::kinematics::{Pose, Twist, wrap_angle};
use crate::validate::Violations;
use serde::{Deserialize, Serialize};

/// Estimator parameters. Defaults: Table 4.4.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// Observer gain K_e (Table 4.4: 0.2). K_e = 0 is dead reckoning, K_e = 1 jumps to the feedback.
    pub k_e: f64,
    /// Optional diagonal gain diag(k_x, k_y, k_θ), the compatible generalisation of §5.1.
    /// When set it replaces `k-e`.
    pub k_e_diag: Option<[f64; 3]>,
    /// Local command period T (s).
    pub period_s: f64,
    /// Commands kept for re-propagation; spec §5.2 asks for ≥ ceil(max delay / T) + 1
    /// (the measured 343 s maximum needs ~860). Feedback older than this is dropped and counted.
    pub command_history: usize,
    /// Estimated postures kept. A feedback whose P_e(j) has left this window (but whose command
    /// is still stored) re-initialises the chain: P_e(j+1) = P_r(j) + J(θ_r(j))·H(u(j)) (§5.2).
    pub posture_history: usize,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            k_e: 0.2,
            k_e_diag: None,
            period_s: 0.4,
            command_history: 1024,
            posture_history: 1024,
        }
    }
}

impl EstimatorParams {
    pub fn gain(&self) -> [f64; 3] {
        self.k_e_diag.unwrap_or([self.k_e; 3])
    }

    pub fn validate(&self, prefix: &str, v: &mut Violations) {
        v.range(prefix, "k-e", self.k_e, 0.0, 1.0);
        if let Some(d) = self.k_e_diag {
            for (n, k) in d.iter().enumerate() {
                v.range(prefix, &format!("k-e-diag[{n}]"), *k, 0.0, 1.0);
            }
        }
        v.range(prefix, "period-s", self.period_s, 0.001, 60.0);
        v.range_int(prefix, "command-history", self.command_history, 2, 1 << 20);
        v.range_int(prefix, "posture-history", self.posture_history, 2, 1 << 20);
    }
}

/// One feedback packet: the real posture P_r(j) sampled at the start of command j [R-1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    pub j: u32,
    pub pose: Pose,
}

/// What happened to the feedback handed to the estimator so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EstimatorCounters {
    /// Packets applied as corrections.
    pub applied: u64,
    /// Discarded because j ≤ j* (stale or duplicate).
    pub stale: u64,
    /// Discarded because j ≥ i: feedback for a command not yet issued.
    pub impossible: u64,
    /// Discarded because command j has left the command history.
    pub too_old: u64,
    /// Corrections that re-initialised the chain from P_r(j) (posture history overflow).
    pub reinitialised: u64,
    /// Corrections whose posture was not finite, ignored.
    pub invalid: u64,
}

/// A fixed-capacity ring indexed by absolute step number.
#[derive(Debug, Clone)]
struct Ring<T: Copy> {
    slots: Vec<(u32, T)>,
}

impl<T: Copy + Default> Ring<T> {
    fn new(capacity: usize) -> Self {
        Self {
            slots: vec![(u32::MAX, T::default()); capacity],
        }
    }

    fn put(&mut self, n: u32, value: T) {
        let len = self.slots.len();
        self.slots[n as usize % len] = (n, value);
    }

    fn get(&self, n: u32) -> Option<T> {
        let (tag, value) = self.slots[n as usize % self.slots.len()];
        (tag == n).then_some(value)
    }

    fn clear(&mut self) {
        self.slots.iter_mut().for_each(|s| s.0 = u32::MAX);
    }
}

/// The posture estimator of spec §5.2.
///
/// ```
/// use teleop::estimator::{EstimatorParams, Feedback, PostureEstimator};
/// use teleop::{Pose, Twist};
///
/// let start = Pose::new(0.0, 0.0, 0.0);
/// let mut est = PostureEstimator::new(EstimatorParams::default(), start);
/// let forward = Twist::new(10.0, 0.0); // 4 cm per T = 0.4 s
/// for _ in 0..3 {
///     est.estimate(&mut []);
///     est.push_command(forward);
/// }
/// // No feedback yet: dead reckoning, P_e(3) = 12 cm ahead.
/// assert!((est.estimate(&mut []).x - 12.0).abs() < 1e-9);
/// est.push_command(forward);
/// // The robot reports it started command 1 at x = 2 cm instead of 4 cm: the correction
/// // K_e·(P_r(1) − P_e(1)) = 0.2 · (−2 cm) is re-propagated to the present.
/// let mut fb = [Feedback { j: 1, pose: Pose::new(2.0, 0.0, 0.0) }];
/// let pe = est.estimate(&mut fb);
/// assert!((pe.x - (16.0 - 0.4)).abs() < 1e-9, "{pe:?}");
/// assert_eq!(est.last_applied(), Some(1));
/// ```
#[derive(Debug, Clone)]
pub struct PostureEstimator {
    params: EstimatorParams,
    gain: [f64; 3],
    /// U[n] = u_r(n).
    commands: Ring<Twist>,
    /// Pe[n]: best estimate of the posture at the start of command n.
    postures: Ring<Pose>,
    /// The current local step i: `estimate` produces Pe[i], `push_command` stores U[i].
    i: u32,
    /// Whether Pe[i] has been produced and U[i] is awaited.
    estimated: bool,
    /// j*: the last feedback applied.
    j_star: Option<u32>,
    counters: EstimatorCounters,
}

impl PostureEstimator {
    /// Starts at step 0 with Pe\[0\] = P0, the common initial posture of both robots.
    pub fn new(params: EstimatorParams, p0: Pose) -> Self {
        let mut postures = Ring::new(params.posture_history.max(2));
        postures.put(0, p0);
        Self {
            gain: params.gain(),
            commands: Ring::new(params.command_history.max(2)),
            postures,
            params,
            i: 0,
            estimated: false,
            j_star: None,
            counters: EstimatorCounters::default(),
        }
    }

    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// The step whose estimate `estimate` produces next (or produced last).
    pub fn step_index(&self) -> u32 {
        self.i
    }

    pub fn last_applied(&self) -> Option<u32> {
        self.j_star
    }

    pub fn counters(&self) -> EstimatorCounters {
        self.counters
    }

    /// The current best estimate of P_e(n), if still in the posture history.
    pub fn posture(&self, n: u32) -> Option<Pose> {
        if n > self.i {
            return None;
        }
        self.postures.get(n)
    }

    fn predict(&self, p: Pose, u: Twist) -> Pose {
        p.advance(u, self.params.period_s)
    }

    fn correct(&self, p: Pose, u: Twist, pr: Pose) -> Pose {
        let moved = p.advance(u, self.params.period_s);
        let d = p.error_to(pr);
        Pose {
            x: moved.x + self.gain[0] * d.x,
            y: moved.y + self.gain[1] * d.y,
            theta: wrap_angle(moved.theta + self.gain[2] * d.z),
        }
    }

    /// Step 1–4 of §5.2 at the start of local step i: applies the feedback received since the
    /// previous step and returns P_e(i), where the virtual robot is placed.
    ///
    /// `feedback` is sorted in place; it is not kept. Call once per step, then
    /// [`PostureEstimator::push_command`].
    pub fn estimate(&mut self, feedback: &mut [Feedback]) -> Pose {
        assert!(!self.estimated, "estimate called twice for step {}", self.i);
        let i = self.i;
        feedback.sort_unstable_by_key(|f| f.j);
        // Dead-reckoned Pe[i] first: a correction's re-propagation overwrites it.
        if i > 0 {
            let base = self.postures.get(i - 1);
            let u = self.commands.get(i - 1);
            if let (Some(p), Some(u)) = (base, u) {
                self.postures.put(i, self.predict(p, u));
            }
        }
        for f in feedback.iter() {
            let j = f.j;
            if self.j_star.is_some_and(|js| j <= js) {
                self.counters.stale += 1;
                continue;
            }
            if j >= i {
                self.counters.impossible += 1;
                continue;
            }
            if !f.pose.is_finite() {
                self.counters.invalid += 1;
                continue;
            }
            let Some(u) = self.commands.get(j) else {
                self.counters.too_old += 1;
                continue;
            };
            let next = match self.postures.get(j) {
                Some(pe) => self.correct(pe, u, f.pose),
                None => {
                    self.counters.reinitialised += 1;
                    self.predict(f.pose, u)
                }
            };
            self.postures.put(j + 1, next);
            self.j_star = Some(j);
            self.counters.applied += 1;
            // Re-propagate to the present: every later Pe carries this correction.
            let mut p = next;
            for n in (j + 1)..i {
                let Some(u) = self.commands.get(n) else { break };
                p = self.predict(p, u);
                self.postures.put(n + 1, p);
            }
        }
        self.estimated = true;
        self.postures.get(i).unwrap_or_default()
    }

    /// Step 5: stores u_r(i) and moves to step i + 1. The command must be finite (asserted):
    /// it is what the virtual robot drives.
    pub fn push_command(&mut self, u: Twist) {
        assert!(
            self.estimated,
            "push_command before estimate at step {}",
            self.i
        );
        assert!(u.is_finite(), "command {u:?} at step {}", self.i);
        self.commands.put(self.i, u);
        self.i += 1;
        self.estimated = false;
    }

    /// Re-synchronises to a known real posture: the next step's estimate is `pose` exactly and
    /// all feedback for earlier commands is discarded as stale. Used after a link outage or an
    /// operator stop, when the remote path has been dropped.
    pub fn resync(&mut self, pose: Pose) {
        if self.estimated {
            // Pe[i] is already out; the resync takes effect at i + 1 with a zero command.
            self.push_command(Twist::ZERO);
        }
        self.commands.clear();
        self.postures.clear();
        self.postures.put(self.i, pose);
        // Sentinel: the command slot before i holds a zero twist so dead reckoning is a no-op.
        if self.i > 0 {
            self.commands.put(self.i - 1, Twist::ZERO);
            self.postures.put(self.i - 1, pose);
            self.j_star = Some(self.i - 1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    const T: f64 = 0.4;

    fn params(k_e: f64) -> EstimatorParams {
        EstimatorParams {
            k_e,
            ..EstimatorParams::default()
        }
    }

    fn plant_chain(p0: Pose, cmds: &[Twist]) -> Vec<Pose> {
        let mut v = vec![p0];
        for u in cmds {
            let last = *v.last().unwrap();
            v.push(last.advance(*u, T));
        }
        v
    }

    /// Runs the estimator with feedback of step j delivered at step `deliver(j)`.
    fn run(
        p: EstimatorParams,
        p0: Pose,
        cmds: &[Twist],
        truth: &[Pose],
        deliveries: &[(u32, Vec<u32>)],
    ) -> (Vec<Pose>, PostureEstimator) {
        let mut est = PostureEstimator::new(p, p0);
        let mut out = vec![];
        for (i, u) in cmds.iter().enumerate() {
            let mut fb: Vec<Feedback> = deliveries
                .iter()
                .filter(|(at, _)| *at == i as u32)
                .flat_map(|(_, js)| {
                    js.iter().map(|&j| Feedback {
                        j,
                        pose: truth[j as usize],
                    })
                })
                .collect();
            out.push(est.estimate(&mut fb));
            est.push_command(*u);
        }
        (out, est)
    }

    fn random_cmds(seed: u64, n: usize) -> Vec<Twist> {
        use rand::{Rng, SeedableRng};
        let mut r = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        (0..n)
            .map(|_| Twist::new(r.random_range(0.0..30.0), r.random_range(-3.0..3.0)))
            .collect()
    }

    proptest! {
        /// P2: zero delay and an ideal plant: P_e(j) = P_r(j) for every j and any K_e.
        #[test]
        fn p2_zero_delay_ideal_plant_estimate_equals_plant(k_e in 0.0..=1.0f64, seed in 0u64..1000) {
            let cmds = random_cmds(seed, 30);
            let p0 = Pose::new(10.0, 20.0, 0.3);
            let truth = plant_chain(p0, &cmds);
            // Feedback j arrives at the start of step j + 1 (zero delay).
            let del: Vec<_> = (0..30u32).map(|j| (j + 1, vec![j])).collect();
            let (est, _) = run(params(k_e), p0, &cmds, &truth, &del);
            for (i, pe) in est.iter().enumerate() {
                prop_assert!(pe.distance(truth[i]) < 1e-9);
                prop_assert!(wrap_angle(pe.theta - truth[i].theta).abs() < 1e-12);
            }
        }

        /// P3: an initial position offset with equal headings decays as (1 − K_e)^j, any ω.
        #[test]
        fn p3_position_offset_decays_geometrically(k_e in 0.0..=1.0f64, seed in 0u64..1000) {
            let cmds = random_cmds(seed, 20);
            let truth = plant_chain(Pose::new(0.0, 0.0, 0.5), &cmds);
            let mut est = PostureEstimator::new(params(k_e), Pose::new(3.0, -4.0, 0.5));
            for (i, u) in cmds.iter().enumerate() {
                let mut fb = if i == 0 { vec![] } else { vec![Feedback { j: i as u32 - 1, pose: truth[i - 1] }] };
                let pe = est.estimate(&mut fb);
                let expected = 5.0 * (1.0 - k_e).powi(i as i32);
                prop_assert!((pe.distance(truth[i]) - expected).abs() < 1e-9, "i {} {} vs {}", i, pe.distance(truth[i]), expected);
                est.push_command(*u);
            }
        }

        /// P4: with K_e = 0 the estimate does not depend on the feedback.
        #[test]
        fn p4_zero_gain_ignores_feedback(seed in 0u64..1000, dx in -50.0..50.0f64) {
            let cmds = random_cmds(seed, 20);
            let p0 = Pose::default();
            let truth: Vec<Pose> = plant_chain(p0, &cmds).into_iter().map(|p| Pose::new(p.x + dx, p.y, p.theta + 1.0)).collect();
            let del: Vec<_> = (0..18u32).map(|j| (j + 2, vec![j])).collect();
            let (with_fb, _) = run(params(0.0), p0, &cmds, &truth, &del);
            let (without, _) = run(params(0.0), p0, &cmds, &truth, &[]);
            prop_assert_eq!(with_fb, without);
        }

        /// P6: feedback arriving in index order gives the same final estimate however it is
        /// split into arrival batches.
        #[test]
        fn p6_batching_invariance(seed in 0u64..1000, cut1 in 1u32..10, cut2 in 10u32..20) {
            let cmds = random_cmds(seed, 30);
            let p0 = Pose::default();
            // A real plant with model mismatch, so corrections matter.
            let truth: Vec<Pose> = {
                let mut v = vec![p0];
                for u in &cmds { let l = *v.last().unwrap(); v.push(l.advance(Twist::new(0.9 * u.v, 1.05 * u.omega), T)); }
                v
            };
            let one_by_one: Vec<_> = (0..26u32).map(|j| (j + 3, vec![j])).collect();
            let batched = vec![(cut1 + 1, (0..=cut1).collect::<Vec<_>>()), (cut2 + 1, ((cut1 + 1)..=cut2).collect()), (29, ((cut2 + 1)..26).collect())];
            let all_at_once = vec![(29u32, (0..26).collect::<Vec<_>>())];
            let (a, _) = run(params(0.2), p0, &cmds, &truth, &one_by_one);
            let (b, _) = run(params(0.2), p0, &cmds, &truth, &batched);
            let (c, _) = run(params(0.2), p0, &cmds, &truth, &all_at_once);
            prop_assert_eq!(a[29], b[29]);
            prop_assert_eq!(a[29], c[29]);
        }

        /// Duplicates and out-of-order packets inside one batch change nothing.
        #[test]
        fn duplicates_and_reordering_within_a_batch_change_nothing(seed in 0u64..1000) {
            let cmds = random_cmds(seed, 20);
            let truth: Vec<Pose> = plant_chain(Pose::default(), &cmds).iter().map(|p| Pose::new(p.x + 1.0, p.y, p.theta)).collect();
            let clean = vec![(15u32, (0..10).collect::<Vec<_>>())];
            let messy = vec![(15u32, vec![9, 3, 3, 0, 1, 2, 8, 4, 5, 6, 7, 9, 0])];
            let (a, _) = run(params(0.2), Pose::default(), &cmds, &truth, &clean);
            let (b, e) = run(params(0.2), Pose::default(), &cmds, &truth, &messy);
            prop_assert_eq!(a[19], b[19]);
            prop_assert_eq!(e.counters().stale, 3);
        }
    }

    /// P5: the re-propagated recursion equals the thesis's closed form with θ_e(n) from the
    /// re-propagated chain, and differs from it with the stored headings.
    #[test]
    fn p5_recursion_equals_closed_form_with_repropagated_headings() {
        let cmds = random_cmds(42, 12);
        let p0 = Pose::default();
        let open = plant_chain(p0, &cmds);
        let j = 4usize;
        let pr = Pose::new(
            open[j].x + 1.5,
            open[j].y - 0.7,
            wrap_angle(open[j].theta + 0.1),
        );
        let mut est = PostureEstimator::new(params(0.2), p0);
        let i = 9usize;
        for (n, u) in cmds.iter().enumerate().take(i) {
            let mut fb = if n == i - 1 {
                vec![Feedback {
                    j: j as u32,
                    pose: pr,
                }]
            } else {
                vec![]
            };
            est.estimate(&mut fb);
            est.push_command(*u);
        }
        let pe_i = est.estimate(&mut []);
        // Closed form: (I − K_e)P_e(j) + J(θ_e(j))H(u(j)) + K_e P_r(j) + Σ J(θ_e(n))H(u(n)).
        let k = 0.2;
        let d = crate::kinematics::displacement(open[j].theta, cmds[j], T);
        let mut cf = [
            (1.0 - k) * open[j].x + d.x + k * pr.x,
            (1.0 - k) * open[j].y + d.y + k * pr.y,
        ];
        let mut chain = est.posture(j as u32 + 1).unwrap();
        let mut stale = cf;
        for n in (j + 1)..i {
            let dn = crate::kinematics::displacement(chain.theta, cmds[n], T);
            cf[0] += dn.x;
            cf[1] += dn.y;
            let ds = crate::kinematics::displacement(open[n].theta, cmds[n], T);
            stale[0] += ds.x;
            stale[1] += ds.y;
            chain = chain.advance(cmds[n], T);
        }
        assert!((pe_i.x - cf[0]).abs() < 1e-9 && (pe_i.y - cf[1]).abs() < 1e-9);
        let stale_gap = (pe_i.x - stale[0]).hypot(pe_i.y - stale[1]);
        assert!(
            stale_gap > 0.01,
            "stale headings should differ, gap {stale_gap}"
        );
    }

    /// P7: a heading innovation across ±π moves θ_e the short way.
    #[test]
    fn p7_heading_innovation_wraps_the_short_way() {
        let p0 = Pose::new(0.0, 0.0, 179f64.to_radians());
        let mut est = PostureEstimator::new(params(0.2), p0);
        est.estimate(&mut []);
        est.push_command(Twist::ZERO);
        let pr = Pose::new(0.0, 0.0, (-179f64).to_radians());
        let pe = est.estimate(&mut [Feedback { j: 0, pose: pr }]);
        let moved = wrap_angle(pe.theta - p0.theta);
        assert!(
            (moved - 0.2 * 2f64.to_radians()).abs() < 1e-12,
            "moved {moved}"
        );
    }

    #[test]
    fn gain_one_jumps_to_feedback_but_rotates_with_the_estimated_heading() {
        let p0 = Pose::new(0.0, 0.0, 0.0);
        let mut est = PostureEstimator::new(params(1.0), p0);
        est.estimate(&mut []);
        let u = Twist::new(10.0, 0.0);
        est.push_command(u);
        let pr = Pose::new(5.0, 5.0, PI / 2.0);
        let pe = est.estimate(&mut [Feedback { j: 0, pose: pr }]);
        // P_e(1) = P_r(0) + J(θ_e(0))H(u(0)): the displacement is along θ_e = 0, not θ_r.
        assert!((pe.x - 9.0).abs() < 1e-12 && (pe.y - 5.0).abs() < 1e-12);
        assert!((pe.theta - PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn impossible_and_stale_feedback_are_counted_and_ignored() {
        let mut est = PostureEstimator::new(params(0.2), Pose::default());
        for _ in 0..5 {
            est.estimate(&mut []);
            est.push_command(Twist::new(10.0, 0.0));
        }
        let before = est.clone().estimate(&mut []);
        let pe = est.estimate(&mut [
            Feedback {
                j: 5,
                pose: Pose::new(100.0, 0.0, 0.0),
            },
            Feedback {
                j: 9,
                pose: Pose::new(100.0, 0.0, 0.0),
            },
            Feedback {
                j: 2,
                pose: Pose::new(f64::NAN, 0.0, 0.0),
            },
        ]);
        assert_eq!(pe, before);
        assert_eq!(est.counters().impossible, 2);
        assert_eq!(est.counters().invalid, 1);
    }

    /// Gaps: j*+1 missing, j*+2 received: the correction at j*+2 uses the open-loop prediction.
    #[test]
    fn gap_in_feedback_corrects_from_open_loop_prediction() {
        let cmds = vec![Twist::new(10.0, 0.2); 10];
        let truth: Vec<Pose> = plant_chain(Pose::default(), &cmds)
            .iter()
            .map(|p| Pose::new(p.x, p.y + 2.0, p.theta))
            .collect();
        let del = vec![(3u32, vec![0]), (5u32, vec![2])];
        let (est, e) = run(params(0.5), Pose::default(), &cmds, &truth, &del);
        assert_eq!(e.counters().applied, 2);
        // Equal headings: dead reckoning keeps the 2 cm offset, each correction halves it (P3).
        let err = |i: usize| est[i].distance(truth[i]);
        assert!(
            (err(2) - 2.0).abs() < 1e-9,
            "before any feedback: {}",
            err(2)
        );
        assert!((err(4) - 1.0).abs() < 1e-9, "after j = 0: {}", err(4));
        assert!(
            (err(9) - 0.5).abs() < 1e-9,
            "after j = 2 across the gap: {}",
            err(9)
        );
    }

    #[test]
    fn feedback_older_than_command_history_is_dropped() {
        let p = EstimatorParams {
            command_history: 4,
            posture_history: 4,
            ..params(0.2)
        };
        let mut est = PostureEstimator::new(p, Pose::default());
        for _ in 0..10 {
            est.estimate(&mut []);
            est.push_command(Twist::new(10.0, 0.0));
        }
        est.estimate(&mut [Feedback {
            j: 2,
            pose: Pose::new(0.0, 50.0, 0.0),
        }]);
        assert_eq!(est.counters().too_old, 1);
        assert_eq!(est.counters().applied, 0);
    }

    #[test]
    fn posture_history_overflow_reinitialises_from_feedback() {
        let p = EstimatorParams {
            command_history: 64,
            posture_history: 4,
            ..params(0.2)
        };
        let mut est = PostureEstimator::new(p, Pose::default());
        for _ in 0..10 {
            est.estimate(&mut []);
            est.push_command(Twist::new(10.0, 0.0));
        }
        // P_e(2) has left the posture window; P_r(2) re-initialises the chain.
        let pr = Pose::new(0.0, 50.0, 0.0);
        let pe = est.estimate(&mut [Feedback { j: 2, pose: pr }]);
        assert_eq!(est.counters().reinitialised, 1);
        // From P_r(2), commands 2..9 at 10 cm/s for 0.4 s each: 8 × 4 cm along x.
        assert!(
            (pe.x - 32.0).abs() < 1e-9 && (pe.y - 50.0).abs() < 1e-9,
            "{pe:?}"
        );
    }

    #[test]
    fn resync_places_the_estimate_and_discards_older_feedback() {
        let mut est = PostureEstimator::new(params(0.2), Pose::default());
        for _ in 0..6 {
            est.estimate(&mut []);
            est.push_command(Twist::new(10.0, 0.0));
        }
        let real = Pose::new(7.0, 3.0, 1.0);
        est.resync(real);
        let pe = est.estimate(&mut [Feedback {
            j: 4,
            pose: Pose::new(99.0, 0.0, 0.0),
        }]);
        assert_eq!(pe, real);
        assert_eq!(est.counters().stale, 1);
        est.push_command(Twist::new(10.0, 0.0));
        let next = est.estimate(&mut []);
        assert!((next.distance(real.advance(Twist::new(10.0, 0.0), T))) < 1e-12);
    }

    #[test]
    #[should_panic(expected = "command")]
    fn non_finite_command_is_a_bug() {
        let mut e = PostureEstimator::new(params(0.2), Pose::default());
        e.estimate(&mut []);
        e.push_command(Twist::new(0.0, f64::INFINITY));
    }
}
