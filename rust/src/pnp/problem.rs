//! The correspondences of a (multi-view) solve in the layout the hot loops want.
//!
//! Points are stored structure-of-arrays in *evaluation order*: each view's points
//! are shuffled once from the seed (input order may be sorted, e.g. by pixel, and the
//! SPRT early exit assumes a random order), cut into chunks of [`CHUNK`] points,
//! and the views' chunks interleaved, so a prefix of the arrays is a random sample of
//! every view. The last chunk of a view is padded with points that can never be
//! inliers and carry zero weight. 3D points are centred on their centroid (better
//! conditioned LM; converted back when the pose is returned); 2D points are stored
//! as normalised image coordinates `((u - cx) / fx, (v - cy) / fy)`.

use super::{intrinsics, validate_view, View};
use crate::error::{Error, Result};
use crate::geometry::Pose;
use crate::rng::Rng;
use nalgebra::{Matrix3, Vector3};

/// Points per chunk: the granularity of the early-exit test. 32 keeps the test's
/// overhead (a few flops per chunk) far below the chunk's ~32 projections while a
/// bad model is still rejected after one or two chunks.
pub(crate) const CHUNK: usize = 32;

#[derive(Clone, Copy, Debug)]
pub(crate) struct ViewCam {
    pub fx: f64,
    pub fy: f64,
    /// Reference camera -> view camera.
    pub rel: Pose,
    pub identity: bool,
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct Chunk {
    pub view: usize,
    pub start: usize,
    /// Real (non-padding) points in the chunk; the chunk always spans `CHUNK` slots.
    pub len: usize,
}

pub(crate) struct Problem {
    /// Real correspondences over all views.
    pub n: usize,
    pub xn: Vec<f64>,
    pub yn: Vec<f64>,
    pub px: Vec<f64>,
    pub py: Vec<f64>,
    pub pz: Vec<f64>,
    pub w: Vec<f64>,
    pub view_of: Vec<usize>,
    /// Evaluation slot -> concatenated input index (`usize::MAX` for padding).
    pub orig: Vec<usize>,
    pub chunks: Vec<Chunk>,
    pub views: Vec<ViewCam>,
    /// Evaluation slots of each view's real points.
    pub view_points: Vec<Vec<usize>>,
    pub centroid: Vector3<f64>,
    pub thr2: f64,
    /// Prior probability that a point is an inlier to a wrong model (SPRT `delta`).
    pub delta: f64,
    /// Per view: chance that a random point falls within the threshold of a random
    /// pixel of the view's bounding box (`pi thr^2 / area`).
    pub chance: Vec<f64>,
}

/// The result of scoring one model.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Score {
    /// MSAC: sum of `w_i min(r_i^2, thr^2)` (px^2); lower is better.
    pub score: f64,
    pub inliers: usize,
}

/// Early-exit rules while scoring a hypothesis against the best so far.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Gate {
    /// Stop once the partial score reaches this (it can only grow).
    pub best_score: f64,
    /// SPRT: log-likelihood-ratio increments per inlier / outlier and the log
    /// decision threshold; `None` disables the test.
    pub sprt: Option<(f64, f64, f64)>,
    /// Bail-out (Capel 2005): the best model's inlier ratio; a model whose partial
    /// inlier count falls [`BAIL_Z`] standard deviations below it cannot win.
    /// 0 disables the test.
    pub best_ratio: f64,
}

/// z-score of the bail-out test (a model as good as the best is dropped with
/// probability ~3e-5 per check).
pub(crate) const BAIL_Z: f64 = 4.0;

impl Problem {
    pub fn new(views: &[View<'_>], threshold: f64, seed: u64) -> Result<Problem> {
        if views.is_empty() {
            return Err(Error::Invalid {
                name: "views",
                expected: "at least one view".into(),
                actual: "none".into(),
            });
        }
        let mut counts = Vec::with_capacity(views.len());
        for v in views {
            counts.push(validate_view(v)?);
        }
        let n: usize = counts.iter().sum();
        if n < 4 {
            return Err(Error::InsufficientCorrespondences {
                required: 4,
                actual: n,
            });
        }
        // Centroid of all 3D points.
        let mut centroid = Vector3::zeros();
        for v in views {
            for p in v.points_3d.chunks_exact(3) {
                centroid += Vector3::new(p[0], p[1], p[2]);
            }
        }
        centroid /= n as f64;

        let mut cams = Vec::with_capacity(views.len());
        let mut delta_sum = 0.0;
        let mut chance = Vec::with_capacity(views.len());
        for v in views {
            let [fx, fy, _, _] = intrinsics("K", &v.k)?;
            let rel = v.t_view_ref;
            let identity = (rel.r - Matrix3::identity()).amax() == 0.0 && rel.t.amax() == 0.0;
            cams.push(ViewCam {
                fx,
                fy,
                rel,
                identity,
            });
            // Chance that a random point lands within the threshold: disc area over
            // the bounding box of the view's pixels.
            let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for p in v.points_2d.chunks_exact(2) {
                for a in 0..2 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
            let area = ((hi[0] - lo[0]) * (hi[1] - lo[1])).max(1.0);
            let c = (std::f64::consts::PI * threshold * threshold / area).min(1.0);
            chance.push(c);
            delta_sum += c;
        }
        let delta = (2.0 * delta_sum / views.len() as f64).clamp(1e-3, 0.1);

        // Shuffled order per view (Fisher-Yates from a stream separate from sampling).
        let mut rng = Rng::new(seed ^ 0x005e_ed0f_0dd5_u64);
        let mut orders: Vec<Vec<usize>> = counts
            .iter()
            .map(|&c| {
                let mut o: Vec<usize> = (0..c).collect();
                for i in (1..c).rev() {
                    let j = rng.below(i + 1);
                    o.swap(i, j);
                }
                o
            })
            .collect();
        let mut base = Vec::with_capacity(views.len());
        let mut acc = 0;
        for &c in &counts {
            base.push(acc);
            acc += c;
        }

        let nchunks: Vec<usize> = counts.iter().map(|c| c.div_ceil(CHUNK)).collect();
        let slots: usize = nchunks.iter().sum::<usize>() * CHUNK;
        let mut p = Problem {
            n,
            xn: Vec::with_capacity(slots),
            yn: Vec::with_capacity(slots),
            px: Vec::with_capacity(slots),
            py: Vec::with_capacity(slots),
            pz: Vec::with_capacity(slots),
            w: Vec::with_capacity(slots),
            view_of: Vec::with_capacity(slots),
            orig: Vec::with_capacity(slots),
            chunks: Vec::new(),
            views: cams,
            view_points: vec![Vec::new(); views.len()],
            centroid,
            thr2: threshold * threshold,
            delta,
            chance,
        };
        let max_chunks = nchunks.iter().copied().max().unwrap_or(0);
        for c in 0..max_chunks {
            for (vi, v) in views.iter().enumerate() {
                if c >= nchunks[vi] {
                    continue;
                }
                let [fx, fy, cx, cy] = intrinsics("K", &v.k)?;
                let order = &mut orders[vi];
                let lo = c * CHUNK;
                let hi = ((c + 1) * CHUNK).min(counts[vi]);
                let start = p.xn.len();
                for &i in &order[lo..hi] {
                    p.view_points[vi].push(p.xn.len());
                    p.xn.push((v.points_2d[2 * i] - cx) / fx);
                    p.yn.push((v.points_2d[2 * i + 1] - cy) / fy);
                    p.px.push(v.points_3d[3 * i] - centroid.x);
                    p.py.push(v.points_3d[3 * i + 1] - centroid.y);
                    p.pz.push(v.points_3d[3 * i + 2] - centroid.z);
                    p.w.push(v.weights.map_or(1.0, |w| w[i]));
                    p.view_of.push(vi);
                    p.orig.push(base[vi] + i);
                }
                for _ in hi..lo + CHUNK {
                    // Padding: at the centroid, observed far away, weightless.
                    p.xn.push(1e12);
                    p.yn.push(1e12);
                    p.px.push(0.0);
                    p.py.push(0.0);
                    p.pz.push(0.0);
                    p.w.push(0.0);
                    p.view_of.push(vi);
                    p.orig.push(usize::MAX);
                }
                p.chunks.push(Chunk {
                    view: vi,
                    start,
                    len: hi - lo,
                });
            }
            let _ = &mut orders;
        }
        Ok(p)
    }

    /// Unit bearing of slot `i` in its view's camera.
    #[inline]
    pub fn bearing(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.xn[i], self.yn[i], 1.0).normalize()
    }

    /// Centred bone-frame point of slot `i`.
    #[inline]
    pub fn point(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.px[i], self.py[i], self.pz[i])
    }

    /// The pose of view `v` for a reference pose.
    #[inline]
    pub fn view_pose(&self, v: usize, pose: &Pose) -> Pose {
        let c = &self.views[v];
        if c.identity {
            *pose
        } else {
            c.rel.compose(pose)
        }
    }

    /// Squared reprojection error (px^2) of slot `i`, `inf` behind the camera.
    #[inline]
    pub fn residual2(&self, i: usize, vp: &Pose) -> f64 {
        let x = vp.apply(&self.point(i));
        if x.z <= 0.0 {
            return f64::INFINITY;
        }
        let c = &self.views[self.view_of[i]];
        let ex = c.fx * (x.x / x.z - self.xn[i]);
        let ey = c.fy * (x.y / x.z - self.yn[i]);
        ex * ex + ey * ey
    }

    /// Cost and inlier count of one chunk (vectorisable: 4 independent lanes).
    #[inline]
    fn chunk(&self, ch: &Chunk, vp: &Pose) -> (f64, usize) {
        let c = &self.views[ch.view];
        let (fx, fy, thr2) = (c.fx, c.fy, self.thr2);
        let r = &vp.r;
        let (r00, r01, r02) = (r[(0, 0)], r[(0, 1)], r[(0, 2)]);
        let (r10, r11, r12) = (r[(1, 0)], r[(1, 1)], r[(1, 2)]);
        let (r20, r21, r22) = (r[(2, 0)], r[(2, 1)], r[(2, 2)]);
        let (t0, t1, t2) = (vp.t.x, vp.t.y, vp.t.z);
        let s = ch.start;
        let e = s + CHUNK;
        let (xn, yn) = (&self.xn[s..e], &self.yn[s..e]);
        let (px, py, pz, w) = (
            &self.px[s..e],
            &self.py[s..e],
            &self.pz[s..e],
            &self.w[s..e],
        );
        let mut acc = [0.0f64; 4];
        let mut cnt = [0u32; 4];
        for j in (0..CHUNK).step_by(4) {
            for l in 0..4 {
                let i = j + l;
                let (a, b, cc) = (px[i], py[i], pz[i]);
                let x = r00 * a + r01 * b + r02 * cc + t0;
                let y = r10 * a + r11 * b + r12 * cc + t1;
                let z = r20 * a + r21 * b + r22 * cc + t2;
                let iz = 1.0 / z;
                let ex = fx * (x * iz - xn[i]);
                let ey = fy * (y * iz - yn[i]);
                let r2 = ex * ex + ey * ey;
                let ok = r2 < thr2 && z > 0.0;
                acc[l] += w[i] * if ok { r2 } else { thr2 };
                cnt[l] += ok as u32;
            }
        }
        (
            (acc[0] + acc[1]) + (acc[2] + acc[3]),
            (cnt[0] + cnt[1] + cnt[2] + cnt[3]) as usize,
        )
    }

    /// MSAC score of a reference pose, or `None` once the gate rejects it.
    pub fn score(&self, pose: &Pose, gate: &Gate) -> Option<Score> {
        let mut score = 0.0;
        let mut inliers = 0;
        let mut llr = 0.0;
        let mut seen = 0usize;
        let eb = gate.best_ratio;
        let bail = BAIL_Z * (eb * (1.0 - eb)).sqrt();
        let single = self.views.len() == 1 && self.views[0].identity;
        let mut vp = *pose;
        for ch in &self.chunks {
            if !single {
                vp = self.view_pose(ch.view, pose);
            }
            let (s, k) = self.chunk(ch, &vp);
            score += s;
            inliers += k;
            if score >= gate.best_score {
                return None;
            }
            if let Some((lin, lout, la)) = gate.sprt {
                llr += k as f64 * lin + (ch.len - k) as f64 * lout;
                if llr > la {
                    return None;
                }
            }
            seen += ch.len;
            if eb > 0.0 {
                let m = seen as f64;
                if (inliers as f64) < m * eb - bail * m.sqrt() {
                    return None;
                }
            }
        }
        Some(Score { score, inliers })
    }

    /// Inlier slots (and score) of a pose, in evaluation order.
    /// Slots whose squared reprojection error under `pose` is below `thr2` (px^2).
    pub fn slots_within(&self, pose: &Pose, thr2: f64, out: &mut Vec<usize>) {
        out.clear();
        for (v, slots) in self.view_points.iter().enumerate() {
            let vp = self.view_pose(v, pose);
            out.extend(
                slots
                    .iter()
                    .copied()
                    .filter(|&i| self.residual2(i, &vp) < thr2),
            );
        }
    }

    pub fn inlier_slots(&self, pose: &Pose, out: &mut Vec<usize>) -> Score {
        out.clear();
        let mut score = 0.0;
        for (v, slots) in self.view_points.iter().enumerate() {
            let vp = self.view_pose(v, pose);
            for &i in slots {
                let r2 = self.residual2(i, &vp);
                if r2 < self.thr2 {
                    out.push(i);
                    score += self.w[i] * r2;
                } else {
                    score += self.w[i] * self.thr2;
                }
            }
        }
        Score {
            score,
            inliers: out.len(),
        }
    }

    /// Per-view inlier counts of a slot list.
    pub fn per_view_counts(&self, slots: &[usize]) -> Vec<usize> {
        let mut c = vec![0; self.views.len()];
        for &i in slots {
            c[self.view_of[i]] += 1;
        }
        c
    }

    /// A pose in the centred frame expressed for the caller's bone frame.
    pub fn uncentre(&self, pose: &Pose) -> Pose {
        Pose {
            r: pose.r,
            t: pose.t - pose.r * self.centroid,
        }
    }
}
