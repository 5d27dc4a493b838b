//! The slab stack: three copies of a volume, copy `a` averaged along axis `a` over the
//! `k_a` voxel planes a slice-march sample stands for. Averaged exactly: the value on
//! plane `p` is the mean of the trilinear interpolant (piecewise linear along `a`,
//! clamped at the box faces like [`VolumeView::trilinear`]) over `[p - k/2, p + k/2]`
//! within the box `[-0.5, n - 0.5]`: an end sample at a face stands for just that part.
//! A slice march on the copy of its ray's dominant axis is then exact for rays
//! parallel to an axis, and its error is second order in the ray's tilt within a
//! slab, where the plain slice march's is first order in `k`: the same accuracy from
//! far fewer samples.
//!
//! [`VolumeView::trilinear`]: crate::volume::VolumeView::trilinear

use crate::error::{Error, Result};
use crate::volume::VolumeView;
use rayon::prelude::*;

/// Planes per sample along each axis for a sample spacing of `step_mm`, as the slice
/// march rounds it: `max(1, round(step_mm / spacing[a]))`.
pub fn planes_per_sample(step_mm: f64, spacing: &[f64; 3]) -> [usize; 3] {
    std::array::from_fn(|a| ((step_mm / spacing[a] + 0.5) as usize).max(1))
}

/// The weights `w[j + r]` (`j = -r..=r`, `r = k/2 + 1`) of the plane `p + j` in the
/// mean of a piecewise linear function (nodes at the integers) over
/// `[p - k/2, p + k/2]` cut to the box `[-0.5, n - 0.5]` of `n` planes; they sum to 1.
fn weights(p: usize, k: usize, n: usize) -> Vec<f32> {
    // integral of the hat function max(0, 1 - |t|) from -inf to x
    let ramp = |x: f64| {
        if x <= -1.0 {
            0.0
        } else if x <= 0.0 {
            0.5 * (x + 1.0) * (x + 1.0)
        } else if x <= 1.0 {
            1.0 - 0.5 * (1.0 - x) * (1.0 - x)
        } else {
            1.0
        }
    };
    let (pf, h) = (p as f64, 0.5 * k as f64);
    let lo = (pf - h).max(-0.5);
    let hi = (pf + h).min(n as f64 - 0.5);
    let r = k / 2 + 1;
    (0..=2 * r)
        .map(|i| {
            let j = pf + i as f64 - r as f64;
            ((ramp(hi - j) - ramp(lo - j)) / (hi - lo)) as f32
        })
        .collect()
}

/// The plane whose slab the stack holds at plane `p` of an axis of `n` planes. The
/// march samples only multiples of `k` (its lattice is global), and a ray that leaves
/// through the high face may end on the multiple `L` just past the last plane; the
/// march clamps that to plane `n - 1`, which is never sampled as itself when it is no
/// multiple of `k`, so plane `n - 1` holds `L`'s slab (cut to the box) there.
fn centre(p: usize, k: usize, n: usize) -> usize {
    let past = p.div_ceil(k) * k;
    // (when L's slab misses the box, no ray ends on L)
    if p + 1 == n && p % k != 0 && 2 * past < 2 * n + k - 1 {
        past
    } else {
        p
    }
}

/// Clamped index `p + j - r` on an axis of `n` planes.
#[inline]
fn at(p: usize, i: usize, r: usize, n: usize) -> usize {
    (p + i).saturating_sub(r).min(n - 1)
}

/// Write the stack `(3, I, J, K)` of `vol` into `out` for `k` planes per sample per axis
/// (exact on the planes the march samples, the multiples of `k`; see [`centre`]).
pub fn stack(vol: &VolumeView, k: [usize; 3], out: &mut [f32]) -> Result<()> {
    let n = vol.shape;
    let voxels = n[0] * n[1] * n[2];
    if out.len() != 3 * voxels {
        return Err(Error::Shape {
            name: "out",
            expected: format!("3 x {voxels} values"),
            actual: format!("{} values", out.len()),
        });
    }
    if let Some(bad) = k.iter().find(|&&ka| ka == 0 || ka > 1 << 16) {
        return Err(Error::Invalid {
            name: "planes per sample",
            expected: "1 to 65536 per axis".into(),
            actual: format!("{bad}"),
        });
    }
    let d = vol.data;
    let plane = n[1] * n[2];
    let (s0, rest) = out.split_at_mut(voxels);
    let (s1, s2) = rest.split_at_mut(voxels);
    // the weights of every plane of each axis (they differ only near the faces)
    let per_plane = |a: usize| -> Vec<(usize, Vec<f32>)> {
        (0..n[a])
            .map(|p| {
                let c = centre(p, k[a], n[a]);
                (c, weights(c, k[a], n[a]))
            })
            .collect()
    };
    let (w0, w1, w2) = (per_plane(0), per_plane(1), per_plane(2));
    let (r0, r1, r2) = (k[0] / 2 + 1, k[1] / 2 + 1, k[2] / 2 + 1);
    // axis 0: plane p of the copy is a weighted sum of whole planes
    s0.par_chunks_mut(plane).enumerate().for_each(|(p, dst)| {
        dst.iter_mut().for_each(|x| *x = 0.0);
        let (c0, w) = &w0[p];
        for (i, &w) in w.iter().enumerate() {
            let src = &d[at(*c0, i, r0, n[0]) * plane..][..plane];
            dst.iter_mut().zip(src).for_each(|(x, &v)| *x += w * v);
        }
    });
    // axis 1: within each plane of axis 0, row q is a weighted sum of rows
    s1.par_chunks_mut(plane).enumerate().for_each(|(p, dst)| {
        let src = &d[p * plane..][..plane];
        for (q, row) in dst.chunks_mut(n[2]).enumerate() {
            row.iter_mut().for_each(|x| *x = 0.0);
            let (c1, w) = &w1[q];
            for (i, &w) in w.iter().enumerate() {
                let s = &src[at(*c1, i, r1, n[1]) * n[2]..][..n[2]];
                row.iter_mut().zip(s).for_each(|(x, &v)| *x += w * v);
            }
        }
    });
    // axis 2: each contiguous row convolved on its own
    s2.par_chunks_mut(plane).enumerate().for_each(|(p, dst)| {
        let src = &d[p * plane..][..plane];
        for (row, s) in dst.chunks_mut(n[2]).zip(src.chunks(n[2])) {
            for (c, x) in row.iter_mut().enumerate() {
                let (c2, w) = &w2[c];
                *x = w
                    .iter()
                    .enumerate()
                    .map(|(i, &w)| w * s[at(*c2, i, r2, n[2])])
                    .sum();
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_the_exact_mean_of_the_linear_interpolant() {
        for k in 1..9 {
            // an interior plane: the whole slab
            let w = weights(k + 5, k, 2 * k + 11);
            let total: f32 = w.iter().sum();
            assert!((total - 1.0).abs() < 1e-6, "k={k}: sum {total}");
            assert!(w
                .iter()
                .zip(w.iter().rev())
                .all(|(a, b)| (a - b).abs() < 1e-7));
            // the mean of f(t) = t^2 sampled at the nodes and linearly interpolated,
            // over [-k/2, k/2], against a fine midpoint sum of the same interpolant
            let r = (w.len() / 2) as i64;
            let got: f64 = (0..w.len())
                .map(|i| w[i] as f64 * ((i as i64 - r) as f64).powi(2))
                .sum();
            let m = 200_000;
            let h = k as f64 / m as f64;
            let want: f64 = (0..m)
                .map(|s| {
                    let t = -0.5 * k as f64 + (s as f64 + 0.5) * h;
                    let (f, c) = (t.floor(), t.ceil());
                    let fr = t - f;
                    (1.0 - fr) * f * f + fr * c * c
                })
                .sum::<f64>()
                / m as f64;
            assert!((got - want).abs() < 1e-5, "k={k}: {got} vs {want}");
        }
    }

    #[test]
    fn a_constant_volume_stays_constant_and_a_line_is_averaged() {
        let n = [5, 6, 7];
        let data: Vec<f32> = (0..n[0] * n[1] * n[2]).map(|i| (i % n[2]) as f32).collect();
        let vol = VolumeView::new(&data, n, [1.0; 3], [0.0; 3]).unwrap();
        let mut out = vec![0f32; 3 * data.len()];
        stack(&vol, [2, 3, 2], &mut out).unwrap();
        let v = data.len();
        // copies 0 and 1 average along axes where the data is constant
        for i in 0..v {
            assert!((out[i] - data[i]).abs() < 1e-5);
            assert!((out[v + i] - data[v + i - v]).abs() < 1e-5);
        }
        // copy 2, interior: the mean of the linear ramp t over [c - 1, c + 1] is c
        for c in 2..n[2] - 2 {
            assert!(
                (out[2 * v + c] - c as f32).abs() < 1e-5,
                "{}",
                out[2 * v + c]
            );
        }
        // and at the low face the slab is cut to the box: the mean over [-0.5, 1] of
        // the ramp clamped below 0 (0 on [-0.5, 0], t on [0, 1]) = 0.5 / 1.5
        assert!((out[2 * v] - 1.0 / 3.0).abs() < 1e-5, "{}", out[2 * v]);
        // at the high face (c = 6, slab cut to [5, 6.5]): (the integral of t over
        // [5, 6] + 6 x 0.5) / 1.5 = 8.5 / 1.5
        let top = out[2 * v + n[2] - 1];
        assert!((top - 8.5 / 1.5).abs() < 1e-5, "{top}");
    }
}
