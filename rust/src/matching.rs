//! Nearest neighbours in feature space: each pixel's best point (and, for the
//! mutual check, each point's best pixel) by dot product, fused with the argmax.
//!
//! Registration compares P ~ 3000 pixel embeddings with N ~ 4096 point embeddings
//! (d = 16). A BLAS matmul followed by an argmax writes and re-reads the whole
//! P x N similarity matrix (48 MB); here each 4-pixel x 16-point tile of it lives
//! in registers and only the running maxima leave them. Points are packed in
//! blocks of [`LANES`] (`[block][k][lane]`) so the inner loop is a plain
//! multiply-add over 16 lanes that the compiler vectorises; on x86-64 the same code
//! is also compiled for AVX2 and picked at run time. Both paths do the same
//! operations in the same order (no FMA contraction), so results are identical.
//! Ties keep the lowest index, like `numpy.argmax`.

use crate::error::{Error, Result};
use rayon::prelude::*;

/// Points per packed block (the vector width of the inner loop).
pub const LANES: usize = 16;
/// Pixels per register tile.
const TILE: usize = 4;
/// Pixels per parallel task.
const CHUNK: usize = 128;

/// Result of [`match_features`].
#[derive(Clone, Debug, PartialEq)]
pub struct Matches {
    /// `(P,)` each pixel's best point.
    pub best: Vec<u32>,
    /// `(P,)` that point's similarity.
    pub score: Vec<f32>,
    /// `(N,)` each point's best pixel (only when requested).
    pub back: Option<Vec<u32>>,
}

/// Points packed as `[block][k][lane]`, padded with zeros; `n` real points.
struct Packed {
    data: Vec<f32>,
    n: usize,
    d: usize,
}

impl Packed {
    fn new(points: &[f32], n: usize, d: usize) -> Packed {
        let blocks = n.div_ceil(LANES);
        let mut data = vec![0.0f32; blocks * d * LANES];
        for i in 0..n {
            let (b, j) = (i / LANES, i % LANES);
            for k in 0..d {
                data[(b * d + k) * LANES + j] = points[i * d + k];
            }
        }
        Packed { data, n, d }
    }

    fn blocks(&self) -> usize {
        self.n.div_ceil(LANES)
    }
}

/// Running per-point maxima over pixels (for the mutual check).
struct Back {
    val: Vec<f32>,
    idx: Vec<u32>,
}

impl Back {
    fn new(len: usize) -> Back {
        Back {
            val: vec![f32::NEG_INFINITY; len],
            idx: vec![u32::MAX; len],
        }
    }

    /// Merge a chunk's maxima (chunks arrive in pixel order; ties keep the earlier).
    fn merge(mut self, other: Back) -> Back {
        for i in 0..self.val.len() {
            let better = other.val[i] > self.val[i]
                || (other.val[i] == self.val[i] && other.idx[i] < self.idx[i]);
            if better {
                self.val[i] = other.val[i];
                self.idx[i] = other.idx[i];
            }
        }
        self
    }
}

/// Dot products of one feature row with the [`LANES`] points of a packed block.
#[inline(always)]
fn dot_block(f: &[f32], blk: &[f32]) -> [f32; LANES] {
    let mut acc = [0.0f32; LANES];
    for (&fk, row) in f.iter().zip(blk.chunks_exact(LANES)) {
        for (a, w) in acc.iter_mut().zip(row) {
            *a += fk * w;
        }
    }
    acc
}

/// Lane-wise running maximum: where `a > val`, take `a` and index `i` (branch-free
/// so it vectorises).
#[inline(always)]
fn keep_max(val: &mut [f32; LANES], idx: &mut [u32; LANES], a: &[f32; LANES], i: u32) {
    for j in 0..LANES {
        let better = a[j] > val[j];
        val[j] = if better { a[j] } else { val[j] };
        idx[j] = if better { i } else { idx[j] };
    }
}

/// One chunk of pixels `[p0, p0 + rows)`: best point per pixel, and the chunk's
/// per-point maxima when `back` is given.
#[inline(always)]
fn chunk_kernel(job: Job<'_>, pk: &Packed) {
    let Job {
        pixels,
        p0,
        best,
        score,
        mut back,
    } = job;
    let d = pk.d;
    let rows = best.len();
    let nb = pk.blocks();
    let last_valid = pk.n - (nb - 1) * LANES;
    let mut t = 0;
    while t < rows {
        let m = TILE.min(rows - t);
        // Feature rows of this tile (a missing row repeats the first: never read out).
        let mut f = [[0.0f32; 64]; TILE];
        for (r, fr) in f.iter_mut().enumerate() {
            let row = t + r.min(m - 1);
            fr[..d].copy_from_slice(&pixels[row * d..row * d + d]);
        }
        let mut bv = [[f32::NEG_INFINITY; LANES]; TILE];
        let mut bi = [[0u32; LANES]; TILE];
        for b in 0..nb {
            let blk = &pk.data[b * d * LANES..(b + 1) * d * LANES];
            let mut acc = [[0.0f32; LANES]; TILE];
            for (a, fr) in acc.iter_mut().zip(&f) {
                *a = dot_block(&fr[..d], blk);
            }
            if b + 1 == nb && last_valid < LANES {
                for a in acc.iter_mut() {
                    for v in a[last_valid..].iter_mut() {
                        *v = f32::NEG_INFINITY;
                    }
                }
            }
            for r in 0..TILE {
                keep_max(&mut bv[r], &mut bi[r], &acc[r], b as u32);
            }
            if let Some(bk) = back.as_deref_mut() {
                let (val, idx) = (
                    &mut bk.val[b * LANES..(b + 1) * LANES],
                    &mut bk.idx[b * LANES..(b + 1) * LANES],
                );
                let val: &mut [f32; LANES] = val.try_into().unwrap();
                let idx: &mut [u32; LANES] = idx.try_into().unwrap();
                for (r, a) in acc.iter().enumerate().take(m) {
                    keep_max(val, idx, a, (p0 + t + r) as u32);
                }
            }
        }
        for r in 0..m {
            // Reduce the lanes: the highest score, then the lowest point index.
            let (mut v, mut i) = (f32::NEG_INFINITY, u32::MAX);
            for j in 0..LANES {
                let cand = bi[r][j] * LANES as u32 + j as u32;
                if bv[r][j] > v || (bv[r][j] == v && cand < i) {
                    v = bv[r][j];
                    i = cand;
                }
            }
            best[t + r] = i;
            score[t + r] = v;
        }
        t += m;
    }
}

/// One parallel task: a chunk of pixel rows starting at pixel `p0`, and its outputs.
struct Job<'a> {
    pixels: &'a [f32],
    p0: usize,
    best: &'a mut [u32],
    score: &'a mut [f32],
    back: Option<&'a mut Back>,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn chunk_kernel_avx2(job: Job<'_>, pk: &Packed) {
    chunk_kernel(job, pk)
}

fn run_chunk(job: Job<'_>, pk: &Packed) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        unsafe { chunk_kernel_avx2(job, pk) };
        return;
    }
    chunk_kernel(job, pk)
}

/// Best point (highest dot product) for every pixel of `pixels` (`(P, d)` row-major)
/// among `points` (`(N, d)` row-major), and with `mutual` each point's best pixel.
/// Parallel over pixel chunks; the result does not depend on the thread count.
pub fn match_features(pixels: &[f32], points: &[f32], d: usize, mutual: bool) -> Result<Matches> {
    if d == 0 || d > 64 {
        return Err(Error::Invalid {
            name: "feature dimension",
            expected: "1 <= d <= 64".into(),
            actual: format!("{d}"),
        });
    }
    if !pixels.len().is_multiple_of(d) || !points.len().is_multiple_of(d) {
        return Err(Error::Shape {
            name: "features",
            expected: format!("(P, {d}) and (N, {d})"),
            actual: format!("{} and {} values", pixels.len(), points.len()),
        });
    }
    let (p, n) = (pixels.len() / d, points.len() / d);
    if n == 0 {
        return Err(Error::Invalid {
            name: "point_features",
            expected: "at least one point".into(),
            actual: "N = 0".into(),
        });
    }
    if p >= u32::MAX as usize || n >= u32::MAX as usize / 2 {
        return Err(Error::Invalid {
            name: "features",
            expected: "fewer than 2^31 rows".into(),
            actual: format!("P = {p}, N = {n}"),
        });
    }
    if !pixels.iter().chain(points).all(|v| v.is_finite()) {
        return Err(Error::NonFinite { name: "features" });
    }
    let pk = Packed::new(points, n, d);
    let padded = pk.blocks() * LANES;
    let mut best = vec![0u32; p];
    let mut score = vec![0.0f32; p];
    let back = best
        .par_chunks_mut(CHUNK)
        .zip(score.par_chunks_mut(CHUNK))
        .enumerate()
        .map(|(c, (b, s))| {
            let p0 = c * CHUNK;
            let px = &pixels[p0 * d..(p0 + b.len()) * d];
            let mut bk = mutual.then(|| Back::new(padded));
            let job = Job {
                pixels: px,
                p0,
                best: b,
                score: s,
                back: bk.as_mut(),
            };
            run_chunk(job, &pk);
            bk
        })
        .reduce(
            || None,
            |a, b| match (a, b) {
                (Some(a), Some(b)) => Some(a.merge(b)),
                (a, None) => a,
                (None, b) => b,
            },
        );
    let back = if mutual {
        let mut idx = back
            .map(|b| b.idx)
            .unwrap_or_else(|| vec![u32::MAX; padded]);
        idx.truncate(n);
        Some(idx)
    } else {
        None
    };
    Ok(Matches { best, score, back })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn brute(px: &[f32], pt: &[f32], d: usize) -> (Vec<u32>, Vec<u32>) {
        let (p, n) = (px.len() / d, pt.len() / d);
        let dot = |i: usize, j: usize| -> f32 {
            let mut a = 0.0f32;
            for k in 0..d {
                a += px[i * d + k] * pt[j * d + k];
            }
            a
        };
        // First index of the maximum, as numpy.argmax.
        let argmax = |len: usize, f: &dyn Fn(usize) -> f32| -> u32 {
            (0..len)
                .fold((0, f32::NEG_INFINITY), |(b, bv), j| {
                    let v = f(j);
                    if v > bv {
                        (j, v)
                    } else {
                        (b, bv)
                    }
                })
                .0 as u32
        };
        let best = (0..p).map(|i| argmax(n, &|j| dot(i, j))).collect();
        let back = (0..n).map(|j| argmax(p, &|i| dot(i, j))).collect();
        (best, back)
    }

    #[test]
    fn agrees_with_brute_force_on_ragged_sizes() {
        let mut r = Rng::new(5);
        for &(p, n, d) in &[(1, 1, 1), (7, 33, 16), (130, 17, 5), (261, 100, 64)] {
            // Integer-valued features: every dot product is exact, so ties are real
            // ties and must resolve to the lowest index, as in the brute force.
            let px: Vec<f32> = (0..p * d).map(|_| (r.below(5) as f32) - 2.0).collect();
            let pt: Vec<f32> = (0..n * d).map(|_| (r.below(5) as f32) - 2.0).collect();
            let m = match_features(&px, &pt, d, true).unwrap();
            let (best, back) = brute(&px, &pt, d);
            assert_eq!(m.best, best, "P={p} N={n} d={d}");
            assert_eq!(m.back.unwrap(), back, "P={p} N={n} d={d}");
            assert!(match_features(&px, &pt, d, false).unwrap().back.is_none());
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(match_features(&[1.0; 4], &[1.0; 3], 2, false).is_err());
        assert!(match_features(&[1.0; 4], &[], 2, false).is_err());
        assert!(match_features(&[f32::NAN, 0.0], &[1.0; 2], 2, false).is_err());
        assert!(match_features(&[], &[1.0; 2], 2, true)
            .unwrap()
            .best
            .is_empty());
        assert!(match_features(&[1.0; 130], &[1.0; 130], 65, false).is_err());
    }
}
