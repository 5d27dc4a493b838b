//! LO-RANSAC over P3P hypotheses, scored in parallel, then a robust LM.
//!
//! * **Sampling** is serial from `seed`: a minimal sample is drawn from one view (the
//!   view picked with probability proportional to its correspondence count, then 3
//!   distinct points of it); P3P gives up to four poses of that view's camera, mapped
//!   to the reference camera through `T_view_ref^-1`. Hypotheses from any view are
//!   scored on the correspondences of all views.
//! * **Scoring** (MSAC, `sum w_i min(r_i^2, thr^2)`) runs in parallel over a batch of
//!   [`BATCH`] samples with rayon; every hypothesis is scored serially against the
//!   best model known *before* its batch, and the batch is merged in sample order, so
//!   a seeded result does not depend on the number of threads. Two early exits cut
//!   the cost of bad models: the partial score passing the best score (exact), and
//!   Wald's SPRT (Chum & Matas 2008) on inlier/outlier evidence with decision
//!   threshold [`SPRT_A`] (a good model is rejected with probability < 1/A).
//! * **Local optimisation**: each new best model is re-fitted on its inliers by a few
//!   LM iterations, re-scored on all points, and repeated while the score improves.
//! * **Termination** is adaptive: stop after `max(min_iterations, k)` samples where
//!   `k = log(1 - confidence) / log(1 - P(all-inlier sample))` from the best model's
//!   per-view inlier ratios, or at `max_iterations`.
//! * **Refinement**: LM with the robust loss on the inliers of the best model, the
//!   inlier set recomputed and refined once more if it changed; the covariance comes
//!   from the final normal equations (see [`crate::pnp`]).

use super::lm::{self, Loss};
use super::p3p;
use super::problem::{Gate, Problem, Score};
use super::{PnpResult, View};
use crate::error::{Error, Result};
use crate::geometry::Pose;
use crate::rng::Rng;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::time::Instant;

/// Samples per parallel batch: [`BATCH`] until a model fixes the number of samples
/// still needed, then an eighth of that, up to [`BATCH_MAX`]. The size depends only
/// on the data and the seed (never on the thread count), so results are
/// reproducible; long runs (many outliers) get batches big enough to amortise a
/// rayon fork-join over both cores, while the overshoot past the adaptive stopping
/// point stays within 1/8 of the remaining work.
pub const BATCH: usize = 16;
pub const BATCH_MAX: usize = 128;

/// SPRT decision threshold `A`: a model as good as the one sought is rejected with
/// probability at most `1/A`.
pub const SPRT_A: f64 = 1000.0;

/// LM iterations per local-optimisation round, and rounds per new best model.
const LO_ITERATIONS: usize = 8;
const LO_ROUNDS: usize = 4;
/// Inliers used by one local-optimisation fit (an even stride over the random
/// evaluation order): 256 points fix a pose to far below the noise of the final
/// all-inlier LM, at a fraction of its cost for large N.
const LO_MAX_POINTS: usize = 256;
/// Widest threshold multiple of the multi-view LO's shrinking-threshold fits.
const LO_WIDEN: usize = 4;

/// Options of the robust solve. Defaults in brackets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold on the reprojection error, px [2.0].
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample at termination [0.999].
    pub confidence: f64,
    /// Minimum number of minimal samples [50].
    pub min_iterations: usize,
    /// Maximum number of minimal samples [10_000].
    pub max_iterations: usize,
    /// Seed of the sampler [0].
    pub seed: u64,
    /// Local optimisation of each new best model [true].
    pub local_optimization: bool,
    /// Final robust LM on all inliers [true].
    pub refine: bool,
    /// Loss of the refinement [Huber with scale = threshold].
    pub loss: Loss,
    /// Maximum LM iterations of the final refinement [50].
    pub refine_iterations: usize,
    /// Fewest inliers for `success` (capped at N, at least 4) [6].
    pub min_inliers: usize,
    /// SPRT early rejection of bad hypotheses [true].
    pub sprt: bool,
    /// Score batches on the current rayon pool when it has more than one thread
    /// [true]; `false` keeps all work on the calling thread. The result is the same.
    pub parallel: bool,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            threshold: 2.0,
            confidence: 0.999,
            min_iterations: 50,
            max_iterations: 10_000,
            seed: 0,
            local_optimization: true,
            refine: true,
            loss: Loss::Huber(2.0),
            refine_iterations: 50,
            min_inliers: 6,
            sprt: true,
            parallel: true,
        }
    }
}

impl RansacOptions {
    fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, expected: &str, actual: String| {
            Err(Error::Invalid {
                name,
                expected: expected.into(),
                actual,
            })
        };
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return bad(
                "threshold",
                "a finite value > 0 (px)",
                format!("{}", self.threshold),
            );
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad(
                "confidence",
                "a value in (0, 1)",
                format!("{}", self.confidence),
            );
        }
        if self.max_iterations == 0 || self.min_iterations > self.max_iterations {
            return bad(
                "max_iterations",
                "max_iterations >= max(1, min_iterations)",
                format!("min {} max {}", self.min_iterations, self.max_iterations),
            );
        }
        match self.loss {
            Loss::Huber(c) | Loss::Cauchy(c) if !(c.is_finite() && c > 0.0) => {
                return bad("loss_scale", "a finite value > 0 (px)", format!("{c}"))
            }
            _ => {}
        }
        Ok(())
    }
}

/// Counters of a solve.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RansacStats {
    /// Minimal samples drawn.
    pub iterations: usize,
    /// P3P poses scored.
    pub hypotheses: usize,
    /// Local optimisations run.
    pub local_optimizations: usize,
    /// LM iterations of the final refinement.
    pub refine_iterations: usize,
    pub num_inliers: usize,
    pub inlier_ratio: f64,
    /// MSAC score of the returned pose (px^2, lower is better).
    pub score: f64,
    /// Wall time of the solve, s.
    pub time_s: f64,
}

struct Sampler {
    /// Views with >= 3 correspondences and the cumulative counts for view choice.
    views: Vec<usize>,
    cum: Vec<usize>,
    idx: Vec<usize>,
}

impl Sampler {
    fn new(p: &Problem) -> Sampler {
        let mut views = Vec::new();
        let mut cum = Vec::new();
        let mut acc = 0;
        for (v, s) in p.view_points.iter().enumerate() {
            if s.len() >= 3 {
                acc += s.len();
                views.push(v);
                cum.push(acc);
            }
        }
        Sampler {
            views,
            cum,
            idx: Vec::with_capacity(3),
        }
    }

    fn draw(&mut self, p: &Problem, rng: &mut Rng) -> (usize, [usize; 3]) {
        let total = *self.cum.last().unwrap_or(&0);
        let g = rng.below(total);
        let k = self.cum.partition_point(|&c| c <= g);
        let v = self.views[k.min(self.views.len() - 1)];
        let slots = &p.view_points[v];
        rng.distinct(slots.len(), 3, &mut self.idx);
        (
            v,
            [slots[self.idx[0]], slots[self.idx[1]], slots[self.idx[2]]],
        )
    }
}

/// Best-scoring P3P pose of one sample (in the reference camera), and the number of
/// poses scored.
fn hypothesis(
    p: &Problem,
    sample: &(usize, [usize; 3]),
    gate: &Gate,
) -> (Option<(Score, Pose)>, usize) {
    let (v, s) = *sample;
    let f = [p.bearing(s[0]), p.bearing(s[1]), p.bearing(s[2])];
    let x = [p.point(s[0]), p.point(s[1]), p.point(s[2])];
    let mut sols = [Pose::identity(); 4];
    let n = p3p::solve(&f, &x, &mut sols);
    let cam = &p.views[v];
    let mut best: Option<(Score, Pose)> = None;
    let mut g = *gate;
    for sol in sols.iter().take(n) {
        let pose = if cam.identity {
            *sol
        } else {
            cam.rel.inverse().compose(sol)
        };
        if let Some(sc) = p.score(&pose, &g) {
            g.best_score = sc.score;
            best = Some((sc, pose));
        }
    }
    (best, n)
}

/// Samples needed so that an all-inlier sample was drawn with `confidence`.
fn required_iterations(
    p: &Problem,
    sampler: &Sampler,
    per_view: &[usize],
    confidence: f64,
) -> usize {
    let total = *sampler.cum.last().unwrap_or(&1) as f64;
    let mut pgood = 0.0;
    for &v in &sampler.views {
        let nv = p.view_points[v].len() as f64;
        let w = per_view[v] as f64 / nv;
        pgood += nv / total * w * w * w;
    }
    if pgood >= 1.0 {
        return 0;
    }
    if pgood <= 0.0 {
        return usize::MAX;
    }
    let k = (1.0 - confidence).ln() / (1.0 - pgood).ln();
    if k.is_finite() && k < 1e15 {
        k.ceil() as usize
    } else {
        usize::MAX
    }
}

/// LM fit on `slots` (an even subsample of at most [`LO_MAX_POINTS`]).
fn lo_fit(p: &Problem, slots: &[usize], pose: Pose, loss: Loss) -> Pose {
    if slots.len() > LO_MAX_POINTS {
        let stride = slots.len().div_ceil(LO_MAX_POINTS);
        let sub: Vec<usize> = slots.iter().step_by(stride).copied().collect();
        lm::refine(p, &sub, pose, loss, LO_ITERATIONS).pose
    } else {
        lm::refine(p, slots, pose, loss, LO_ITERATIONS).pose
    }
}

/// Largest depth correction (mm) the multi-view depth completion considers.
const COMPLETION_MAX_MM: f64 = 80.0;

/// Multi-view depth completion: slide `pose` along the viewing ray of the view that
/// holds most of its inliers (`slots`) to where the other views' correspondences
/// agree, by a 1-D Hough vote, and return the shifted pose (`None` without a vote).
///
/// A pose from one view's sample is loose mostly along that view's ray; in another
/// view the slide moves each projection along a line, so every correspondence of that
/// view within the threshold of its line votes for one slide `d` (linearised
/// projection). The densest window of votes (width: twice the threshold in mm) wins.
fn depth_completion(p: &Problem, pose: &Pose, slots: &[usize]) -> Option<Pose> {
    let counts = p.per_view_counts(slots);
    let (src, &n_src) = counts.iter().enumerate().max_by_key(|(_, c)| **c)?;
    if n_src < 4 {
        return None;
    }
    let vs = p.view_pose(src, pose);
    let mut c = Vector3::zeros();
    for &i in slots.iter().filter(|&&i| p.view_of[i] == src) {
        c += vs.apply(&p.point(i));
    }
    // The slide direction in the reference camera frame (rel.r maps reference -> view).
    let u_ref = p.views[src].rel.r.transpose() * c.normalize();
    let thr = p.thr2.sqrt();
    let mut votes: Vec<f64> = Vec::new();
    let mut gains: Vec<f64> = Vec::new();
    for (o, view_slots) in p.view_points.iter().enumerate() {
        if o == src {
            continue;
        }
        let vo = p.view_pose(o, pose);
        let cam = &p.views[o];
        let a = cam.rel.r * u_ref;
        for &i in view_slots {
            let x = vo.apply(&p.point(i));
            if x.z <= 0.0 {
                continue;
            }
            let iz = 1.0 / x.z;
            let e = [cam.fx * (p.xn[i] - x.x * iz), cam.fy * (p.yn[i] - x.y * iz)];
            let g = [
                cam.fx * (a.x - x.x * iz * a.z) * iz,
                cam.fy * (a.y - x.y * iz * a.z) * iz,
            ];
            let gg = g[0] * g[0] + g[1] * g[1];
            if gg < 1e-12 {
                continue;
            }
            let ge = g[0] * e[0] + g[1] * e[1];
            let d = ge / gg;
            let perp2 = e[0] * e[0] + e[1] * e[1] - ge * d;
            if perp2 < p.thr2 && d.abs() < COMPLETION_MAX_MM {
                votes.push(d);
                gains.push(gg.sqrt());
            }
        }
    }
    if votes.len() < 4 {
        return None;
    }
    gains.sort_by(f64::total_cmp);
    let width = 2.0 * thr / gains[gains.len() / 2];
    votes.sort_by(f64::total_cmp);
    let (mut best, mut lo) = ((0usize, 0usize), 0usize);
    for hi in 0..votes.len() {
        while votes[hi] - votes[lo] > width {
            lo += 1;
        }
        if hi + 1 - lo > best.1 - best.0 {
            best = (lo, hi + 1);
        }
    }
    if best.1 - best.0 < 4 {
        return None;
    }
    let d = votes[(best.0 + best.1) / 2];
    Some(Pose {
        r: pose.r,
        t: pose.t + d * u_ref,
    })
}

/// Re-fit on the inliers while the MSAC score improves.
///
/// With several views a minimal sample comes from one view, so its pose is loose
/// along that view's depth, which the other views see in-plane: their inliers can sit
/// a few px beyond the threshold and the model never collects them. So multi-view LO
/// first fits on the points within a shrinking wider threshold ([`LO_WIDEN`] x down
/// to 2 x, as in Lebeda et al. 2012), keeping each fit only if the MSAC score at the
/// true threshold improves. One view needs no widening: its own inliers already fix
/// what the view can see.
fn local_optimization(
    p: &Problem,
    pose: Pose,
    loss: Loss,
    slots: &mut Vec<usize>,
) -> (Score, Pose) {
    let mut cur_pose = pose;
    let mut cur = p.inlier_slots(&cur_pose, slots);
    let mut next = Vec::with_capacity(slots.len());
    if p.views.len() > 1 {
        let mut wide = Vec::with_capacity(p.n);
        let starts = [Some(cur_pose), depth_completion(p, &cur_pose, slots)];
        for start in starts.into_iter().flatten() {
            let mut pose2 = start;
            for k in (2..=LO_WIDEN).rev() {
                p.slots_within(&pose2, (k * k) as f64 * p.thr2, &mut wide);
                if wide.len() >= 4 {
                    pose2 = lo_fit(p, &wide, pose2, loss);
                }
            }
            let s = p.inlier_slots(&pose2, &mut next);
            if s.score < cur.score {
                cur_pose = pose2;
                cur = s;
                std::mem::swap(slots, &mut next);
            }
        }
    }
    for _ in 0..LO_ROUNDS {
        if slots.len() < 4 {
            break;
        }
        let r_pose = lo_fit(p, slots, cur_pose, loss);
        let s = p.inlier_slots(&r_pose, &mut next);
        if s.score < cur.score {
            let same = next == *slots;
            cur_pose = r_pose;
            cur = s;
            std::mem::swap(slots, &mut next);
            if same {
                break;
            }
        } else {
            break;
        }
    }
    (cur, cur_pose)
}

/// Robust PnP over `views` (see the module docs).
pub fn solve(views: &[View<'_>], opts: &RansacOptions) -> Result<PnpResult> {
    let t0 = Instant::now();
    opts.validate()?;
    let p = Problem::new(views, opts.threshold, opts.seed)?;
    let sampler = Sampler::new(&p);
    if sampler.views.is_empty() {
        return Err(Error::Invalid {
            name: "views",
            expected: "at least one view with >= 3 correspondences".into(),
            actual: format!(
                "{:?} correspondences per view",
                p.view_points.iter().map(|v| v.len()).collect::<Vec<_>>()
            ),
        });
    }
    let mut result = if opts.parallel && rayon::current_num_threads() > 1 {
        // Run the loop on a pool worker so every batch is a cheap fork-join.
        rayon::scope(|_| run(&p, sampler, opts, true))
    } else {
        run(&p, sampler, opts, false)
    };
    result.stats.time_s = t0.elapsed().as_secs_f64();
    Ok(result)
}

fn run(p: &Problem, mut sampler: Sampler, opts: &RansacOptions, parallel: bool) -> PnpResult {
    let mut rng = Rng::new(opts.seed);
    let mut stats = RansacStats::default();
    let loss = opts.loss;
    // Inlier ratio below which `max_iterations` cannot reach `confidence` anyway:
    // the SPRT's floor for the inlier ratio of the model sought.
    let w_min = (1.0 - (1.0 - opts.confidence).powf(1.0 / opts.max_iterations as f64)).cbrt();
    let eps_floor = 0.5 * w_min;

    let mut best: Option<(Score, Pose)> = None;
    let mut best_per_view = vec![0usize; p.views.len()];
    let mut slots = Vec::with_capacity(p.n);
    let mut required = usize::MAX;
    let mut samples: Vec<(usize, [usize; 3])> = Vec::with_capacity(BATCH);
    let mut results: Vec<(Option<(Score, Pose)>, usize)> = Vec::with_capacity(BATCH);
    while stats.iterations < opts.max_iterations
        && stats.iterations < required.max(opts.min_iterations)
    {
        let todo = required.max(opts.min_iterations).min(opts.max_iterations) - stats.iterations;
        let nb = (todo / 8)
            .clamp(BATCH, BATCH_MAX)
            .min(opts.max_iterations - stats.iterations);
        samples.clear();
        for _ in 0..nb {
            samples.push(sampler.draw(p, &mut rng));
        }
        let gate = match &best {
            None => Gate {
                best_score: f64::INFINITY,
                sprt: sprt(opts, p.delta, eps_floor),
                best_ratio: 0.0,
            },
            Some((s, _)) => Gate {
                best_score: s.score,
                sprt: sprt(
                    opts,
                    p.delta,
                    (s.inliers as f64 / p.n as f64).max(eps_floor),
                ),
                best_ratio: if opts.sprt {
                    s.inliers as f64 / p.n as f64
                } else {
                    0.0
                },
            },
        };
        if parallel {
            samples
                .par_iter()
                .map(|s| hypothesis(p, s, &gate))
                .collect_into_vec(&mut results);
        } else {
            results.clear();
            results.extend(samples.iter().map(|s| hypothesis(p, s, &gate)));
        }
        stats.iterations += nb;
        let mut improved = false;
        for (r, n) in results.drain(..) {
            stats.hypotheses += n;
            if let Some((s, pose)) = r {
                if best.as_ref().is_none_or(|b| s.score < b.0.score) {
                    best = Some((s, pose));
                    improved = true;
                }
            }
        }
        if improved {
            if let Some((s, pose)) = best {
                let (s2, pose2) = if opts.local_optimization {
                    stats.local_optimizations += 1;
                    local_optimization(p, pose, loss, &mut slots)
                } else {
                    (p.inlier_slots(&pose, &mut slots), pose)
                };
                best = Some(if s2.score <= s.score {
                    (s2, pose2)
                } else {
                    (s, pose)
                });
                if let Some((_, bp)) = &best {
                    p.inlier_slots(bp, &mut slots);
                }
                best_per_view = p.per_view_counts(&slots);
                required = required_iterations(p, &sampler, &best_per_view, opts.confidence);
            }
        }
    }
    let _ = &best_per_view;
    finish(p, best, opts, stats)
}

fn sprt(opts: &RansacOptions, delta: f64, eps: f64) -> Option<(f64, f64, f64)> {
    if !opts.sprt || eps <= 1.5 * delta || eps >= 1.0 {
        return None;
    }
    Some((
        (delta / eps).ln(),
        ((1.0 - delta) / (1.0 - eps)).ln(),
        SPRT_A.ln(),
    ))
}

fn failure(p: &Problem, reason: &str, mut stats: RansacStats, pose: Pose) -> PnpResult {
    stats.num_inliers = 0;
    stats.inlier_ratio = 0.0;
    PnpResult {
        success: false,
        reason: reason.into(),
        pose,
        inliers: vec![false; p.n],
        stats,
        covariance: None,
    }
}

fn finish(
    p: &Problem,
    best: Option<(Score, Pose)>,
    opts: &RansacOptions,
    mut stats: RansacStats,
) -> PnpResult {
    let Some((_, mut pose)) = best else {
        return failure(
            p,
            "no pose hypothesis: every minimal sample was degenerate (collinear points?)",
            stats,
            Pose::identity(),
        );
    };
    let mut slots = Vec::with_capacity(p.n);
    p.inlier_slots(&pose, &mut slots);
    if opts.refine && slots.len() >= 4 {
        let mut next = Vec::with_capacity(p.n);
        for _ in 0..2 {
            let r = lm::refine(p, &slots, pose, opts.loss, opts.refine_iterations);
            stats.refine_iterations += r.iterations;
            let s = p.inlier_slots(&r.pose, &mut next);
            // Keep the refined pose unless it lost a tenth of the inliers.
            if 10 * s.inliers < 9 * slots.len() {
                break;
            }
            let same = next == slots;
            pose = r.pose;
            let _ = s;
            std::mem::swap(&mut slots, &mut next);
            if same {
                break;
            }
        }
    }
    let score = p.inlier_slots(&pose, &mut slots);
    stats.num_inliers = score.inliers;
    stats.inlier_ratio = score.inliers as f64 / p.n as f64;
    stats.score = score.score;
    let mut inliers = vec![false; p.n];
    for &i in &slots {
        inliers[p.orig[i]] = true;
    }
    let out_pose = p.uncentre(&pose);
    let min_inl = opts
        .min_inliers
        .max(3 + chance_inliers(p, stats.hypotheses))
        .min(p.n)
        .max(4);
    let mut reason = String::new();
    let mut covariance = None;
    if score.inliers < min_inl {
        reason = format!(
            "too few inliers: {} < {} (all outliers, or threshold too small?)",
            score.inliers, min_inl
        );
    } else if collinear(p, &slots) {
        reason = "degenerate: the inlier 3D points are collinear (pose not observable)".into();
    } else {
        let (cov, min_eig) = lm::covariance(p, &slots, &pose, opts.loss);
        if cov.is_none() {
            reason = format!(
                "degenerate: pose not observable from the inliers (min normalised eigenvalue {min_eig:.2e})"
            );
        }
        covariance = cov;
    }
    PnpResult {
        success: reason.is_empty(),
        reason,
        pose: out_pose,
        inliers,
        stats,
        covariance,
    }
}

/// Extra inliers (beyond a minimal sample's 3) that the best of `hypotheses` random
/// models would reach with probability >= 1%: `H * P(Poisson(lambda) >= k) < 0.01`,
/// `lambda = sum_v (n_v - 3) * chance_v`. An inlier count below `3 + k` is not
/// evidence of a pose (e.g. pure outliers).
fn chance_inliers(p: &Problem, hypotheses: usize) -> usize {
    let lambda: f64 = p
        .view_points
        .iter()
        .zip(&p.chance)
        .map(|(s, c)| s.len().saturating_sub(3) as f64 * c)
        .sum();
    let h = hypotheses.max(1) as f64;
    // Tail sums P(X >= k) from the top, in logs to stay accurate for tiny lambda.
    let kmax = 200usize;
    let lt: Vec<f64> = (0..=kmax)
        .map(|j| -lambda + j as f64 * lambda.max(1e-300).ln() - ln_factorial(j))
        .collect();
    let mut tail = vec![0.0; kmax + 2];
    for j in (0..=kmax).rev() {
        tail[j] = tail[j + 1] + lt[j].exp();
    }
    (0..=kmax).find(|&k| h * tail[k] < 0.01).unwrap_or(kmax)
}

fn ln_factorial(n: usize) -> f64 {
    (2..=n).map(|i| (i as f64).ln()).sum()
}

/// Whether the inlier points lie on a line (relative second principal spread).
fn collinear(p: &Problem, slots: &[usize]) -> bool {
    let n = slots.len() as f64;
    let mean = slots.iter().map(|&i| p.point(i)).sum::<Vector3<f64>>() / n;
    let mut c = Matrix3::zeros();
    for &i in slots {
        let d = p.point(i) - mean;
        c += d * d.transpose();
    }
    let mut e = c.symmetric_eigenvalues();
    e.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    e[0].is_nan() || e[0] <= 0.0 || e[1] <= 1e-10 * e[0]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pnp::{solve_pnp, solve_pnp_multiview, testutil};

    fn err(a: &Pose, b: &Pose) -> (f64, f64) {
        (a.rotation_distance(b), (a.t - b.t).norm())
    }

    #[test]
    fn exact_recovery_noise_free_with_outliers() {
        let mut r = Rng::new(5);
        for trial in 0..10 {
            let pose = testutil::pose(&mut r);
            let (p2, p3) = testutil::scene(&mut r, &pose, 300, 150, 0.0);
            let res = solve_pnp(&p2, &p3, &testutil::k(), None, &RansacOptions::default()).unwrap();
            assert!(res.success, "{}", res.reason);
            let (rot, tr) = err(&res.pose, &pose);
            assert!(rot < 1e-6 && tr < 1e-6, "trial {trial}: rot {rot} t {tr}");
            let true_inl = (0..300).filter(|&i| res.inliers[i] == (i >= 150)).count();
            assert!(true_inl >= 298, "inlier mask {true_inl}");
        }
    }

    #[test]
    fn recovers_at_80_percent_outliers() {
        let mut r = Rng::new(9);
        let mut ok = 0;
        for _ in 0..10 {
            let pose = testutil::pose(&mut r);
            let (p2, p3) = testutil::scene(&mut r, &pose, 1000, 800, 0.5);
            let res = solve_pnp(&p2, &p3, &testutil::k(), None, &RansacOptions::default()).unwrap();
            let (rot, tr) = err(&res.pose, &pose);
            if res.success && rot.to_degrees() < 2.0 && tr < 5.0 {
                ok += 1;
            }
            let cov = res.covariance.unwrap();
            // Depth is the least constrained translation direction of a narrow cone.
            assert!(cov[(5, 5)] > cov[(3, 3)] && cov[(5, 5)] > cov[(4, 4)]);
        }
        assert_eq!(ok, 10);
    }

    #[test]
    fn seeded_result_is_reproducible_and_thread_independent() {
        let mut r = Rng::new(21);
        let pose = testutil::pose(&mut r);
        let (p2, p3) = testutil::scene(&mut r, &pose, 500, 300, 0.5);
        let opts = RansacOptions {
            seed: 7,
            ..Default::default()
        };
        let k = testutil::k();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let a = one.install(|| solve_pnp(&p2, &p3, &k, None, &opts).unwrap());
        let b = two.install(|| solve_pnp(&p2, &p3, &k, None, &opts).unwrap());
        assert_eq!(a.pose, b.pose);
        assert_eq!(a.inliers, b.inliers);
        assert_eq!(a.stats.iterations, b.stats.iterations);
    }

    #[test]
    fn all_outliers_and_collinear_fail_cleanly() {
        let mut r = Rng::new(1);
        let pose = testutil::pose(&mut r);
        let (p2, p3) = testutil::scene(&mut r, &pose, 200, 200, 0.0);
        let res = solve_pnp(&p2, &p3, &testutil::k(), None, &RansacOptions::default()).unwrap();
        assert!(!res.success, "all outliers gave success");
        // Collinear 3D points: rotation about the line is unobservable.
        let mut p3 = Vec::new();
        let mut p2 = Vec::new();
        for i in 0..50 {
            let x = Vector3::new(0.0, 0.0, i as f64 * 2.0 - 50.0);
            let c = testutil::k() * pose.apply(&x);
            p2.extend_from_slice(&[c.x / c.z, c.y / c.z]);
            p3.extend_from_slice(&[x.x, x.y, x.z]);
        }
        let res = solve_pnp(&p2, &p3, &testutil::k(), None, &RansacOptions::default()).unwrap();
        assert!(!res.success);
        assert!(solve_pnp(
            &p2[..6],
            &p3[..9],
            &testutil::k(),
            None,
            &RansacOptions::default()
        )
        .is_err());
        let mut bad = p2.clone();
        bad[3] = f64::NAN;
        assert!(solve_pnp(&bad, &p3, &testutil::k(), None, &RansacOptions::default()).is_err());
        let singular = Matrix3::new(625.0, 0.0, 63.5, 0.0, 0.0, 63.5, 0.0, 0.0, 1.0);
        assert!(solve_pnp(&p2, &p3, &singular, None, &RansacOptions::default()).is_err());
    }

    #[test]
    fn two_views_constrain_depth() {
        let mut r = Rng::new(33);
        let (mut d1, mut d2) = (0.0, 0.0);
        for _ in 0..8 {
            let pose = testutil::pose(&mut r);
            let rel = testutil::lateral(&pose);
            let pose2 = rel.compose(&pose);
            let (a2, a3) = testutil::scene(&mut r, &pose, 400, 200, 0.5);
            let (b2, b3) = testutil::scene(&mut r, &pose2, 400, 200, 0.5);
            let k = testutil::k();
            let opts = RansacOptions::default();
            let one = solve_pnp(&a2, &a3, &k, None, &opts).unwrap();
            let views = [
                View {
                    points_2d: &a2,
                    points_3d: &a3,
                    k,
                    weights: None,
                    t_view_ref: Pose::identity(),
                },
                View {
                    points_2d: &b2,
                    points_3d: &b3,
                    k,
                    weights: None,
                    t_view_ref: rel,
                },
            ];
            let two = solve_pnp_multiview(&views, &opts).unwrap();
            assert!(one.success && two.success);
            d1 += (one.pose.t.z - pose.t.z).abs();
            d2 += (two.pose.t.z - pose.t.z).abs();
            let cov = two.covariance.unwrap();
            assert!(cov[(5, 5)] < one.covariance.unwrap()[(5, 5)]);
        }
        assert!(d2 < 0.5 * d1, "two-view depth error {d2} vs one-view {d1}");
    }

    #[test]
    fn depth_completion_recovers_a_one_view_pose() {
        // A pose that explains the AP view but sits 15 mm deep along its ray misses
        // every lateral inlier by ~10 px; the vote slides it back.
        let mut r = Rng::new(8);
        let pose = testutil::pose(&mut r);
        let rel = testutil::lateral(&pose);
        let (a2, a3) = testutil::scene(&mut r, &pose, 200, 160, 0.5);
        let (b2, b3) = testutil::scene(&mut r, &rel.compose(&pose), 200, 160, 0.5);
        let k = testutil::k();
        let view = |p2, p3, t| View {
            points_2d: p2,
            points_3d: p3,
            k,
            weights: None,
            t_view_ref: t,
        };
        let views = [view(&a2, &a3, Pose::identity()), view(&b2, &b3, rel)];
        let p = Problem::new(&views, 2.0, 0).unwrap();
        // The problem works in the centred bone frame: x_cam = R (X - centroid) + t'.
        let centred = |q: &Pose| Pose {
            r: q.r,
            t: q.t + q.r * p.centroid,
        };
        let truth = centred(&pose);
        let ray = truth.t.normalize();
        let off = Pose {
            r: truth.r,
            t: truth.t + 15.0 * ray,
        };
        let mut slots = Vec::new();
        p.inlier_slots(&off, &mut slots);
        let counts = p.per_view_counts(&slots);
        assert!(
            counts[1] < 10,
            "the shifted pose should miss the lateral view: {counts:?}"
        );
        let fixed = depth_completion(&p, &off, &slots).expect("a vote");
        assert!(
            (fixed.t - truth.t).norm() < 2.0,
            "{:?} vs {:?}",
            fixed.t,
            truth.t
        );
        let (s, lo) = local_optimization(&p, off, Loss::Huber(2.0), &mut slots);
        assert!(s.inliers >= 70, "LO inliers {}", s.inliers);
        assert!((lo.t - truth.t).norm() < 0.5);
    }

    #[test]
    fn zero_weight_equals_removal() {
        let mut r = Rng::new(4);
        let pose = testutil::pose(&mut r);
        let (p2, p3) = testutil::scene(&mut r, &pose, 200, 0, 0.3);
        // Corrupt a group modestly (inside the threshold) and give it zero weight.
        let mut p2b = p2.clone();
        for i in 0..40 {
            p2b[2 * i] += 1.5;
        }
        let mut w = vec![1.0; 200];
        for x in w.iter_mut().take(40) {
            *x = 0.0;
        }
        let k = testutil::k();
        let opts = RansacOptions::default();
        let we = solve_pnp(&p2b, &p3, &k, Some(&w), &opts).unwrap();
        let sub = solve_pnp(&p2[80..], &p3[120..], &k, None, &opts).unwrap();
        let un = solve_pnp(&p2b, &p3, &k, None, &opts).unwrap();
        // Matrix difference, not an angle: acos loses precision near identity.
        let (rot, tr) = (
            (we.pose.r - sub.pose.r).amax(),
            (we.pose.t - sub.pose.t).norm(),
        );
        assert!(rot < 1e-9 && tr < 1e-7, "weighted vs subset: {rot} {tr}");
        let (rot_u, tr_u) = err(&un.pose, &sub.pose);
        assert!(rot_u > 1e-6 || tr_u > 1e-4, "corruption had no effect");
    }
}
