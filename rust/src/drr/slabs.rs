//! The slab stack: three copies of a volume, copy `a` averaged along axis `a` over the
//! `k_a` voxel planes a slice-march sample stands for. Averaged exactly: the value on
//! plane `c` is the mean of the trilinear interpolant (piecewise linear along `a`,
//! clamped at the box faces like [`VolumeView::trilinear`]) over `[c - k/2, c + k/2]`
//! within the box `[-0.5, n - 0.5]`: an end sample at a face stands for just that part.
//! A slice march on the copy of its ray's dominant axis is then exact for rays
//! parallel to an axis, and its error is second order in the ray's tilt within a
//! slab, where the plain slice march's is first order in `k`: the same accuracy from
//! far fewer samples.
//!
//! The march's lattice is global (the multiples of `k` along each axis), so copy `a`
//! keeps only those planes, up to the first at or past the last voxel plane ([`Layout`]):
//! the three copies together hold about `3 / k` of the volume.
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

/// Where each copy lies in a stack: copy `a` is the grid with axis `a` cut to the
/// `planes[a]` multiples of `k[a]` from 0 to the first at or past the last plane
/// (`c = q k[a]` on its plane `q`), laid out C-order at `offset[a]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    pub shape: [usize; 3],
    pub k: [usize; 3],
    pub planes: [usize; 3],
    pub offset: [usize; 3],
    pub len: usize,
}

impl Layout {
    pub fn new(shape: [usize; 3], k: [usize; 3]) -> Result<Layout> {
        if let Some(bad) = k.iter().find(|&&ka| ka == 0 || ka > 1 << 16) {
            return Err(Error::Invalid {
                name: "planes per sample",
                expected: "1 to 65536 per axis".into(),
                actual: format!("{bad}"),
            });
        }
        if shape.contains(&0) {
            return Err(Error::Invalid {
                name: "volume",
                expected: "a non-empty grid".into(),
                actual: format!("shape {shape:?}"),
            });
        }
        let planes: [usize; 3] = std::array::from_fn(|a| (shape[a] - 1).div_ceil(k[a]) + 1);
        let mut offset = [0usize; 3];
        let mut len = 0;
        for a in 0..3 {
            offset[a] = len;
            let mut s = shape;
            s[a] = planes[a];
            len += s[0] * s[1] * s[2];
        }
        Ok(Layout {
            shape,
            k,
            planes,
            offset,
            len,
        })
    }

    /// The grid shape of copy `a`.
    pub fn copy_shape(&self, a: usize) -> [usize; 3] {
        let mut s = self.shape;
        s[a] = self.planes[a];
        s
    }
}

/// The weights `w[j + r]` (`j = -r..=r`, `r = k/2 + 1`) of the plane `c + j` in the
/// mean of a piecewise linear function (nodes at the integers) over
/// `[c - k/2, c + k/2]` cut to the box `[-0.5, n - 0.5]` of `n` planes (they sum to 1);
/// all zero where that cut is empty (a plane no ray samples).
fn weights(c: usize, k: usize, n: usize) -> Vec<f32> {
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
    let (cf, h) = (c as f64, 0.5 * k as f64);
    let lo = (cf - h).max(-0.5);
    let hi = (cf + h).min(n as f64 - 0.5);
    let r = k / 2 + 1;
    (0..=2 * r)
        .map(|i| {
            if hi <= lo {
                return 0.0;
            }
            let j = cf + i as f64 - r as f64;
            ((ramp(hi - j) - ramp(lo - j)) / (hi - lo)) as f32
        })
        .collect()
}

/// Clamped index `c + i - r` on an axis of `n` planes.
#[inline]
fn at(c: usize, i: usize, r: usize, n: usize) -> usize {
    (c + i).saturating_sub(r).min(n - 1)
}

/// Write the stack of `vol` for `k` planes per sample per axis into `out`
/// (`Layout::new(vol.shape, k).len` values).
pub fn stack(vol: &VolumeView, k: [usize; 3], out: &mut [f32]) -> Result<()> {
    let n = vol.shape;
    let lay = Layout::new(n, k)?;
    if out.len() != lay.len {
        return Err(Error::Shape {
            name: "out",
            expected: format!("{} values (the stack's layout)", lay.len),
            actual: format!("{} values", out.len()),
        });
    }
    let d = vol.data;
    let plane = n[1] * n[2];
    let r = k.map(|ka| ka / 2 + 1);
    // per copy, the weights of each kept plane q (centre q k)
    let w: [Vec<Vec<f32>>; 3] = std::array::from_fn(|a| {
        (0..lay.planes[a])
            .map(|q| weights(q * k[a], k[a], n[a]))
            .collect()
    });
    let (s0, rest) = out.split_at_mut(lay.offset[1]);
    let (s1, s2) = rest.split_at_mut(lay.offset[2] - lay.offset[1]);
    // copy 0: plane q is a weighted sum of whole planes
    s0.par_chunks_mut(plane).enumerate().for_each(|(q, dst)| {
        dst.iter_mut().for_each(|x| *x = 0.0);
        for (i, &wi) in w[0][q].iter().enumerate() {
            let src = &d[at(q * k[0], i, r[0], n[0]) * plane..][..plane];
            dst.iter_mut().zip(src).for_each(|(x, &v)| *x += wi * v);
        }
    });
    // copy 1: within each plane of axis 0, row q is a weighted sum of rows
    s1.par_chunks_mut(lay.planes[1] * n[2])
        .enumerate()
        .for_each(|(p, dst)| {
            let src = &d[p * plane..][..plane];
            for (q, row) in dst.chunks_mut(n[2]).enumerate() {
                row.iter_mut().for_each(|x| *x = 0.0);
                for (i, &wi) in w[1][q].iter().enumerate() {
                    let s = &src[at(q * k[1], i, r[1], n[1]) * n[2]..][..n[2]];
                    row.iter_mut().zip(s).for_each(|(x, &v)| *x += wi * v);
                }
            }
        });
    // copy 2: each contiguous row reduced to its kept planes
    s2.par_chunks_mut(n[1] * lay.planes[2])
        .enumerate()
        .for_each(|(p, dst)| {
            let src = &d[p * plane..][..plane];
            for (row, s) in dst.chunks_mut(lay.planes[2]).zip(src.chunks(n[2])) {
                for (q, x) in row.iter_mut().enumerate() {
                    *x = w[2][q]
                        .iter()
                        .enumerate()
                        .map(|(i, &wi)| wi * s[at(q * k[2], i, r[2], n[2])])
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
        // a plane whose slab misses the box: no weights
        assert!(weights(12, 4, 9).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn the_copies_keep_the_lattice_planes_averaged_over_their_slabs() {
        let n = [5, 6, 7];
        let data: Vec<f32> = (0..n[0] * n[1] * n[2]).map(|i| (i % n[2]) as f32).collect();
        let vol = VolumeView::new(&data, n, [1.0; 3], [0.0; 3]).unwrap();
        let k = [2, 3, 2];
        let lay = Layout::new(n, k).unwrap();
        // planes 0, 2, 4 (axis 0), 0, 3, 6 (axis 1: 6 is past the last plane 5), 0, 2, 4, 6
        assert_eq!(lay.planes, [3, 3, 4]);
        assert_eq!(lay.len, 3 * 6 * 7 + 5 * 3 * 7 + 5 * 6 * 4);
        let mut out = vec![0f32; lay.len];
        stack(&vol, k, &mut out).unwrap();
        // copies 0 and 1 average along axes where the data is constant: the value is
        // the position along axis 2 (also on copy 1's plane past the grid, cut to it)
        for (a, copy) in [
            (0, &out[..lay.offset[1]]),
            (1, &out[lay.offset[1]..lay.offset[2]]),
        ] {
            let s = lay.copy_shape(a);
            for (i, &x) in copy.iter().enumerate() {
                assert!((x - (i % s[2]) as f32).abs() < 1e-5, "copy {a} [{i}] = {x}");
            }
        }
        // copy 2: on planes 2 and 4 the mean of the ramp t over [c - 1, c + 1] is c; at
        // the low face the slab is cut to [-0.5, 1] (0 on [-0.5, 0], t on [0, 1]): 1/3;
        // at the high face to [5, 6.5] (t on [5, 6], then 6): 8.5 / 1.5
        let row = &out[lay.offset[2]..][..4];
        let want = [1.0 / 3.0, 2.0, 4.0, 8.5 / 1.5];
        for (x, w) in row.iter().zip(want) {
            assert!((x - w).abs() < 1e-5, "{row:?}");
        }
        assert!(stack(&vol, k, &mut out[1..]).is_err());
        assert!(Layout::new(n, [0, 1, 1]).is_err());
    }
}
