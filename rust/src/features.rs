//! The intensity refinement's similarity features, fused: blur, image gradient, local
//! standardisation and masked z-score of a batch of images in one pass per image.
//!
//! Mirrors `kneereg.similarity._Features` (the Python reference, which stays the
//! definition): optionally the detector blur first (`x = -ln gauss(exp(-image), psf)`
//! or `gauss(image, psf)`), then `x = gauss(x, blur)`; per kind `m = x` (intensity) or the central
//! difference along x / y (`numpy.gradient`: one-sided at the edges); with a local
//! window `m = (m - g(m)) / sqrt(max(g(m^2) - g(m)^2, 0) + floor^2 var_mask(m) + tiny)`,
//! `g` a Gaussian of `local_sigma` px; then `weight * (m - mean) / ||m - mean||` over the
//! mask's pixels (row-major), kinds concatenated. Gaussians are truncated at
//! `round(4 sigma)` px with edges replicated (`cv2.GaussianBlur(BORDER_REPLICATE)`).
//! The filters run in f32 and the z-scores in f64. Why fused: the numpy/OpenCV version
//! makes several passes over memory per filter (measurements: docs/registration.md).

use crate::error::{Error, Result};
use rayon::prelude::*;

/// What one feature part is computed from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// The (blurred) intensity.
    Intensity,
    /// Its derivative along the row (x, axis 2 of the batch).
    GradX,
    /// Its derivative along the column (y, axis 1).
    GradY,
}

/// The feature definition: a blur, the parts with their weights, and the local window.
#[derive(Clone, Debug)]
pub struct FeatureSpec {
    /// The detector blur applied to each image first (Gaussian sigma, px; 0: none):
    /// the refinement's DRR model of the radiograph's point-spread function.
    pub psf: f64,
    /// Blur the photon counts `exp(-x)` (the detector's physics), else `x` itself.
    pub psf_counts: bool,
    /// Gaussian sigma (px) of the feature's own smoothing, after the PSF; 0: none.
    pub blur: f64,
    /// Gaussian window (px) of the local standardisation; 0: none (global z-score only).
    pub local_sigma: f64,
    /// A window's variance floor, as a share of the part's spread over the mask.
    pub local_floor: f64,
    /// The parts, in output order, each with its weight.
    pub parts: Vec<(Kind, f64)>,
}

/// A part whose spread over the mask is below this (relative) is flat: no signal.
const EPS_STD: f64 = 1e-9;

/// Normalised Gaussian taps of `sigma` px truncated at `r = floor(4 sigma + 0.5)`;
/// `None` when `r < 1` (the filter is the identity, as in the Python reference).
pub fn gaussian_taps(sigma: f64) -> Option<Vec<f32>> {
    let r = (4.0 * sigma + 0.5).floor() as i64;
    if sigma.is_nan() || sigma <= 0.0 || r < 1 {
        return None;
    }
    let s = -0.5 / (sigma * sigma);
    let w: Vec<f64> = (-r..=r).map(|i| (s * (i * i) as f64).exp()).collect();
    let sum: f64 = w.iter().sum();
    Some(w.iter().map(|v| (v / sum) as f32).collect())
}

/// Scratch buffers of one image's filters.
struct Scratch {
    pad: Vec<f32>,
    rows: Vec<f32>,
}

/// Outputs accumulated in registers at a time (two AVX2 vectors of f32).
const BLOCK: usize = 16;

/// `out[j] = sum_t taps[t] * src(j, t)` for `j < n`, where `src(j, t) = row(t)[j]`:
/// each block of [`BLOCK`] outputs stays in registers over all taps.
#[inline(always)]
fn taps_sum<'a>(out: &mut [f32], taps: &[f32], row: impl Fn(usize) -> &'a [f32]) {
    let n = out.len();
    let mut j = 0;
    while j + BLOCK <= n {
        let mut acc = [0.0f32; BLOCK];
        for (t, &k) in taps.iter().enumerate() {
            let src = &row(t)[j..j + BLOCK];
            for l in 0..BLOCK {
                acc[l] += k * src[l];
            }
        }
        out[j..j + BLOCK].copy_from_slice(&acc);
        j += BLOCK;
    }
    for (jj, o) in out.iter_mut().enumerate().skip(j) {
        *o = taps.iter().enumerate().map(|(t, &k)| k * row(t)[jj]).sum();
    }
}

/// `dst = gauss(src)` for one `(h, w)` image, separable, edges replicated.
#[inline(always)]
fn gauss_into(src: &[f32], dst: &mut [f32], h: usize, w: usize, taps: &[f32], s: &mut Scratch) {
    let r = taps.len() / 2;
    s.pad.resize(w + 2 * r, 0.0);
    s.rows.resize(h * w, 0.0);
    // along rows: tap t of output j reads pad[j + t]
    for (row, out) in src.chunks_exact(w).zip(s.rows.chunks_exact_mut(w)) {
        s.pad[..r].fill(row[0]);
        s.pad[r..r + w].copy_from_slice(row);
        s.pad[r + w..].fill(row[w - 1]);
        let pad = &s.pad;
        taps_sum(out, taps, |t| &pad[t..]);
    }
    // along columns: tap t of output row i reads row clamp(i + t - r)
    let rows = &s.rows;
    for (i, out) in dst.chunks_exact_mut(w).enumerate() {
        taps_sum(out, taps, |t| {
            let y = (i + t).saturating_sub(r).min(h - 1);
            &rows[y * w..(y + 1) * w]
        });
    }
}

/// `numpy.gradient` of one `(h, w)` image along x (`along_x`) or y, into `dst`.
#[inline(always)]
fn gradient_into(x: &[f32], dst: &mut [f32], h: usize, w: usize, along_x: bool) {
    if along_x {
        for (row, out) in x.chunks_exact(w).zip(dst.chunks_exact_mut(w)) {
            if w == 1 {
                out[0] = 0.0;
                continue;
            }
            out[0] = row[1] - row[0];
            for j in 1..w - 1 {
                out[j] = (row[j + 1] - row[j - 1]) * 0.5;
            }
            out[w - 1] = row[w - 1] - row[w - 2];
        }
    } else if h == 1 {
        dst.fill(0.0);
    } else {
        for i in 0..h {
            let (a, b, f) = if i == 0 {
                (1, 0, 1.0)
            } else if i == h - 1 {
                (h - 1, h - 2, 1.0)
            } else {
                (i + 1, i - 1, 0.5)
            };
            let out = &mut dst[i * w..(i + 1) * w];
            for ((o, &p), &q) in out
                .iter_mut()
                .zip(&x[a * w..(a + 1) * w])
                .zip(&x[b * w..(b + 1) * w])
            {
                *o = (p - q) * f;
            }
        }
    }
}

/// Per-image buffers.
struct Work {
    x: Vec<f32>,
    m: Vec<f32>,
    mu: Vec<f32>,
    sq: Vec<f32>,
    var: Vec<f32>,
    gathered: Vec<f64>,
    scratch: Scratch,
}

impl Work {
    fn new(n: usize) -> Work {
        Work {
            x: vec![0.0; n],
            m: vec![0.0; n],
            mu: vec![0.0; n],
            sq: vec![0.0; n],
            var: vec![0.0; n],
            gathered: Vec::new(),
            scratch: Scratch {
                pad: Vec::new(),
                rows: Vec::new(),
            },
        }
    }
}

/// Taps of the blur and the local window, prepared once per call.
struct Plan<'a> {
    spec: &'a FeatureSpec,
    psf: Option<Vec<f32>>,
    blur: Option<Vec<f32>>,
    local: Option<Vec<f32>>,
    mask_idx: Vec<usize>,
    h: usize,
    w: usize,
}

/// One image's features into `out` (`parts x M`); whether every part had spread.
#[inline(always)]
fn image_features(img: &[f64], out: &mut [f64], plan: &Plan<'_>, wk: &mut Work) -> bool {
    let (h, w) = (plan.h, plan.w);
    let n_m = plan.mask_idx.len();
    for (d, &s) in wk.x.iter_mut().zip(img) {
        *d = s as f32;
    }
    if let Some(taps) = &plan.psf {
        let counts = plan.spec.psf_counts;
        for (d, &s) in wk.m.iter_mut().zip(&wk.x) {
            *d = if counts { (-s).exp() } else { s };
        }
        gauss_into(&wk.m, &mut wk.x, h, w, taps, &mut wk.scratch);
        if counts {
            // counts below f32's smallest normal (line integrals > ~87) clamp there
            for d in wk.x.iter_mut() {
                *d = -d.max(f32::MIN_POSITIVE).ln();
            }
        }
    }
    if let Some(taps) = &plan.blur {
        wk.m.copy_from_slice(&wk.x);
        gauss_into(&wk.m, &mut wk.x, h, w, taps, &mut wk.scratch);
    }
    let mut ok = true;
    for (p, &(kind, weight)) in plan.spec.parts.iter().enumerate() {
        match kind {
            Kind::Intensity => wk.m.copy_from_slice(&wk.x),
            Kind::GradX => gradient_into(&wk.x, &mut wk.m, h, w, true),
            Kind::GradY => gradient_into(&wk.x, &mut wk.m, h, w, false),
        }
        wk.gathered.clear();
        if let Some(taps) = &plan.local {
            // floor from the part's population variance over the mask
            let (mut s1, mut s2) = (0.0f64, 0.0f64);
            for &i in &plan.mask_idx {
                let v = wk.m[i] as f64;
                s1 += v;
                s2 += v * v;
            }
            let mean = s1 / n_m as f64;
            let var_mask = (s2 / n_m as f64 - mean * mean).max(0.0);
            let floor = (plan.spec.local_floor * plan.spec.local_floor * var_mask) as f32
                + f32::MIN_POSITIVE;
            for (q, &v) in wk.sq.iter_mut().zip(&wk.m) {
                *q = v * v;
            }
            gauss_into(&wk.m, &mut wk.mu, h, w, taps, &mut wk.scratch);
            gauss_into(&wk.sq, &mut wk.var, h, w, taps, &mut wk.scratch);
            for &i in &plan.mask_idx {
                let mu = wk.mu[i];
                let var = (wk.var[i] - mu * mu).max(0.0);
                wk.gathered
                    .push(((wk.m[i] - mu) / (var + floor).sqrt()) as f64);
            }
        } else {
            wk.gathered
                .extend(plan.mask_idx.iter().map(|&i| wk.m[i] as f64));
        }
        ok &= zscore_into(&wk.gathered, weight, &mut out[p * n_m..(p + 1) * n_m]);
    }
    ok
}

/// `weight * (v - mean) / ||v - mean||` into `out`; a flat `v` gives zeros and `false`.
fn zscore_into(v: &[f64], weight: f64, out: &mut [f64]) -> bool {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let (mut ss, mut amax) = (0.0f64, 0.0f64);
    for &x in v {
        ss += (x - mean) * (x - mean);
        amax = amax.max(x.abs());
    }
    let norm = ss.sqrt();
    let ok = norm > EPS_STD * (amax * n.sqrt() + 1e-30);
    let s = weight / if ok { norm } else { 1.0 };
    for (o, &x) in out.iter_mut().zip(v) {
        *o = (x - mean) * s;
    }
    ok
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn image_features_avx2(img: &[f64], out: &mut [f64], plan: &Plan<'_>, wk: &mut Work) -> bool {
    image_features(img, out, plan, wk)
}

fn run_image(img: &[f64], out: &mut [f64], plan: &Plan<'_>, wk: &mut Work) -> bool {
    #[cfg(target_arch = "x86_64")]
    if crate::drr::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above).
        return unsafe { image_features_avx2(img, out, plan, wk) };
    }
    image_features(img, out, plan, wk)
}

/// Features of a batch `images` (`(B, h, w)` row-major) on `mask` (`(h, w)`): a
/// `(B, parts x M)` row-major array (M = the mask's pixel count) and, per image,
/// whether every part had spread on the mask. Parallel over images.
pub fn features(
    images: &[f64],
    h: usize,
    w: usize,
    mask: &[bool],
    spec: &FeatureSpec,
) -> Result<(Vec<f64>, Vec<bool>)> {
    let n = h * w;
    if n == 0 || !images.len().is_multiple_of(n) {
        return Err(Error::Shape {
            name: "images",
            expected: format!("(B, {h}, {w}) with h, w >= 1"),
            actual: format!("{} values", images.len()),
        });
    }
    if mask.len() != n {
        return Err(Error::Shape {
            name: "mask",
            expected: format!("({h}, {w}) like the images"),
            actual: format!("{} values", mask.len()),
        });
    }
    if spec.parts.is_empty() {
        return Err(Error::Invalid {
            name: "kinds",
            expected: "at least one part".into(),
            actual: "none".into(),
        });
    }
    for (name, v) in [
        ("psf", spec.psf),
        ("blur", spec.blur),
        ("local_sigma", spec.local_sigma),
        ("local_floor", spec.local_floor),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::Invalid {
                name,
                expected: "a finite value >= 0".into(),
                actual: format!("{v}"),
            });
        }
    }
    if spec.parts.iter().any(|(_, w)| !w.is_finite()) {
        return Err(Error::NonFinite { name: "weights" });
    }
    let mask_idx: Vec<usize> = (0..n).filter(|&i| mask[i]).collect();
    if mask_idx.is_empty() {
        return Err(Error::Invalid {
            name: "mask",
            expected: "at least one pixel set".into(),
            actual: "none".into(),
        });
    }
    let plan = Plan {
        spec,
        psf: gaussian_taps(spec.psf),
        blur: gaussian_taps(spec.blur),
        local: if spec.local_sigma > 0.0 {
            gaussian_taps(spec.local_sigma)
        } else {
            None
        },
        mask_idx,
        h,
        w,
    };
    let row = spec.parts.len() * plan.mask_idx.len();
    let b = images.len() / n;
    let mut out = vec![0.0f64; b * row];
    let mut ok = vec![false; b];
    out.par_chunks_mut(row)
        .zip(ok.par_iter_mut())
        .zip(images.par_chunks(n))
        .for_each_init(
            || Work::new(n),
            |wk, ((o, flag), img)| *flag = run_image(img, o, &plan, wk),
        );
    Ok((out, ok))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spec without PSF and with the registrar's variance floor.
    fn spec(blur: f64, local_sigma: f64, parts: Vec<(Kind, f64)>) -> FeatureSpec {
        FeatureSpec {
            psf: 0.0,
            psf_counts: true,
            blur,
            local_sigma,
            local_floor: 0.1,
            parts,
        }
    }

    /// Direct (unseparated, unpadded) Gaussian with clamped indices, in f64.
    fn gauss_ref(x: &[f64], h: usize, w: usize, sigma: f64) -> Vec<f64> {
        let taps: Vec<f64> = gaussian_taps(sigma)
            .unwrap()
            .iter()
            .map(|&t| t as f64)
            .collect();
        let r = (taps.len() / 2) as i64;
        let mut out = vec![0.0; h * w];
        for i in 0..h as i64 {
            for j in 0..w as i64 {
                let mut s = 0.0;
                for a in -r..=r {
                    for b in -r..=r {
                        let y = (i + a).clamp(0, h as i64 - 1) as usize;
                        let xx = (j + b).clamp(0, w as i64 - 1) as usize;
                        s += taps[(a + r) as usize] * taps[(b + r) as usize] * x[y * w + xx];
                    }
                }
                out[i as usize * w + j as usize] = s;
            }
        }
        out
    }

    fn image(h: usize, w: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..h * w)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let (y, x) = ((i / w) as f64, (i % w) as f64);
                (0.1 * x + 0.05 * y).sin() * 3.0 + ((s >> 33) as f64 / (1u64 << 31) as f64)
            })
            .collect()
    }

    #[test]
    fn taps_are_normalised_and_truncated_at_four_sigma() {
        assert!(gaussian_taps(0.1).is_none()); // r = floor(0.9) = 0
        let t = gaussian_taps(1.5).unwrap();
        assert_eq!(t.len(), 2 * 6 + 1);
        let s: f32 = t.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!((t[6] / t[7] - (0.5f32 / (1.5 * 1.5)).exp()).abs() < 1e-5);
    }

    #[test]
    fn separable_gauss_matches_the_direct_sum() {
        let (h, w) = (13, 21);
        let x = image(h, w, 3);
        let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let taps = gaussian_taps(2.0).unwrap();
        let mut out = vec![0.0f32; h * w];
        let mut s = Scratch {
            pad: Vec::new(),
            rows: Vec::new(),
        };
        gauss_into(&xf, &mut out, h, w, &taps, &mut s);
        let r = gauss_ref(&x, h, w, 2.0);
        for (a, b) in out.iter().zip(&r) {
            assert!((*a as f64 - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn global_gradient_features_are_unit_and_weighted() {
        let (h, w) = (16, 20);
        let x = image(h, w, 7);
        let mask = vec![true; h * w];
        let spec = spec(0.0, 0.0, vec![(Kind::GradX, 0.5), (Kind::GradY, 2.0)]);
        let (f, ok) = features(&x, h, w, &mask, &spec).unwrap();
        assert!(ok[0]);
        let n = h * w;
        let norm = |v: &[f64]| v.iter().map(|a| a * a).sum::<f64>().sqrt();
        assert!((norm(&f[..n]) - 0.5).abs() < 1e-12);
        assert!((norm(&f[n..]) - 2.0).abs() < 1e-12);
        // gx at an interior pixel: the central difference, up to the z-score's affine map
        let gx = |i: usize, j: usize| 0.5 * (x[i * w + j + 1] - x[i * w + j - 1]);
        let (a, b) = ((3, 4), (9, 11));
        let ratio = (f[a.0 * w + a.1] - f[b.0 * w + b.1]) / (gx(a.0, a.1) - gx(b.0, b.1));
        let edge = (f[5 * w] - f[b.0 * w + b.1]) / ((x[5 * w + 1] - x[5 * w]) - gx(b.0, b.1));
        assert!(
            (ratio - edge).abs() < 1e-5 * ratio.abs(),
            "one-sided edge difference"
        );
    }

    #[test]
    fn flat_images_are_flagged_not_divided() {
        let (h, w) = (8, 8);
        let x = vec![2.5; 2 * h * w];
        let mask = vec![true; h * w];
        let spec = spec(1.0, 1.5, vec![(Kind::GradX, 1.0), (Kind::GradY, 1.0)]);
        let (f, ok) = features(&x, h, w, &mask, &spec).unwrap();
        assert_eq!(ok, vec![false, false]);
        assert!(f.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn bad_shapes_are_errors() {
        let spec = spec(0.0, 0.0, vec![(Kind::Intensity, 1.0)]);
        assert!(features(&[0.0; 10], 3, 3, &[true; 9], &spec).is_err());
        assert!(features(&[0.0; 9], 3, 3, &[false; 9], &spec).is_err());
        assert!(features(&[0.0; 9], 3, 3, &[true; 8], &spec).is_err());
    }
}
