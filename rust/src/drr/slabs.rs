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
//! A copy may also be *sheared* ([`Shear`]): each of its planes averaged along a line
//! tilted like the view's rays rather than along the axis (the shear-warp idea). A ray
//! whose tilt matches then sees its slab's mean along its own path, so an oblique view
//! keeps the accuracy an axis-parallel one has; what is left is the rays' spread about
//! the shear (the cone's few degrees).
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

/// Per copy `a`, the slopes of the line its planes are averaged along: index units of
/// its two other axes (in axis order) per plane along `a`. Plane `c` of the copy holds,
/// at in-plane position `p`, the mean over `s` in `[-k/2, k/2]` of the interpolant on
/// the line `(plane c + s, position p + s * shear[a])`, taken on the voxel planes and
/// linear between them (exact for no shear). All zero: the axis-aligned stack.
pub type Shear = [[f64; 2]; 3];

/// The axis-aligned stack's shear.
pub const NO_SHEAR: Shear = [[0.0; 2]; 3];

/// `shear`, checked: finite slopes within +-1 (a ray is dominant on its copy's axis,
/// so its own slopes never exceed 1).
pub fn check_shear(shear: &Shear) -> Result<()> {
    match shear
        .iter()
        .flatten()
        .find(|t| !(t.is_finite() && t.abs() <= 1.0))
    {
        Some(bad) => Err(Error::Invalid {
            name: "shear",
            expected: "finite slopes within -1 to 1".into(),
            actual: format!("{bad}"),
        }),
        None => Ok(()),
    }
}

/// Clamped index `c + i - r` on an axis of `n` planes.
#[inline]
fn at(c: usize, i: usize, r: usize, n: usize) -> usize {
    (c + i).saturating_sub(r).min(n - 1)
}

/// Copy `a` of the stack sheared by `slopes` into `dst` (its [`Layout::copy_shape`],
/// C-order): each value the `w[q]`-weighted sum, over the planes `qk + j` of its slab,
/// of the bilinear interpolant of plane `qk + j` at the in-plane position moved by
/// `j * slopes` (clamped to the grid like the interpolant). With no shear it is the
/// axis-aligned copy.
fn sheared_copy(
    vol: &VolumeView,
    a: usize,
    lay: &Layout,
    slopes: [f64; 2],
    w: &[Vec<f32>],
    dst: &mut [f32],
) {
    let n = vol.shape;
    let d = vol.data;
    let (k, r) = (lay.k[a], lay.k[a] / 2 + 1);
    let [b, c] = match a {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    };
    let stride = [n[1] * n[2], n[2], 1];
    let s = lay.copy_shape(a);
    // per plane offset j = i - r: the whole and fractional shift on each in-plane axis
    let taps: Vec<[(i64, f32); 2]> = (0..=2 * r)
        .map(|i| {
            slopes.map(|t| {
                let x = t * (i as f64 - r as f64);
                let f = x.floor();
                (f as i64, (x - f) as f32)
            })
        })
        .collect();
    let clamp = |x: i64, len: usize| x.clamp(0, len as i64 - 1) as usize;
    let lerp = |p: f32, q: f32, t: f32| p + t * (q - p);
    if a < 2 {
        // axis 2 (contiguous) is in-plane: whole output rows, the taps' interior
        // stretches as plain slices the compiler vectorises, the clamped ends apart
        let nc = n[2];
        dst.par_chunks_mut(s[1] * s[2])
            .enumerate()
            .for_each(|(e0, chunk)| {
                for (e1, row) in chunk.chunks_mut(nc).enumerate() {
                    let (q, pb) = if a == 0 { (e0, e1) } else { (e1, e0) };
                    row.iter_mut().for_each(|x| *x = 0.0);
                    for (i, &wi) in w[q].iter().enumerate() {
                        if wi == 0.0 {
                            continue;
                        }
                        let base = at(q * k, i, r, n[a]) * stride[a];
                        let [(sb, fb), (sc, fc)] = taps[i];
                        let [r0, r1] =
                            [clamp(pb as i64 + sb, n[b]), clamp(pb as i64 + sb + 1, n[b])]
                                .map(|x| &d[base + x * stride[b]..][..nc]);
                        let value = |x0: usize, x1: usize| {
                            lerp(lerp(r0[x0], r0[x1], fc), lerp(r1[x0], r1[x1], fc), fb)
                        };
                        // pc + sc and pc + sc + 1 both in the row for pc in lo..hi
                        let lo = (-sc).clamp(0, nc as i64) as usize;
                        let hi = ((nc as i64 - 1 - sc).clamp(0, nc as i64) as usize).max(lo);
                        for pc in (0..lo).chain(hi..nc) {
                            let x = pc as i64 + sc;
                            row[pc] += wi * value(clamp(x, nc), clamp(x + 1, nc));
                        }
                        if hi > lo {
                            let o = (lo as i64 + sc) as usize;
                            let len = hi - lo;
                            let (a0, a1) = (&r0[o..o + len], &r0[o + 1..o + 1 + len]);
                            let (b0, b1) = (&r1[o..o + len], &r1[o + 1..o + 1 + len]);
                            for ((((x, &p0), &p1), &q0), &q1) in
                                row[lo..hi].iter_mut().zip(a0).zip(a1).zip(b0).zip(b1)
                            {
                                *x += wi * lerp(lerp(p0, p1, fc), lerp(q0, q1, fc), fb);
                            }
                        }
                    }
                }
            });
        return;
    }
    dst.par_chunks_mut(s[1] * s[2])
        .enumerate()
        .for_each(|(e0, chunk)| {
            for (e12, x) in chunk.iter_mut().enumerate() {
                let e = [e0, e12 / s[2], e12 % s[2]];
                let q = e[a];
                let (pb, pc) = (e[b] as i64, e[c] as i64);
                let mut acc = 0f32;
                for (i, &wi) in w[q].iter().enumerate() {
                    if wi == 0.0 {
                        continue;
                    }
                    let base = at(q * k, i, r, n[a]) * stride[a];
                    let [(sb, fb), (sc, fc)] = taps[i];
                    let rows = [clamp(pb + sb, n[b]), clamp(pb + sb + 1, n[b])]
                        .map(|x| base + x * stride[b]);
                    let cols =
                        [clamp(pc + sc, n[c]), clamp(pc + sc + 1, n[c])].map(|x| x * stride[c]);
                    let lo = lerp(d[rows[0] + cols[0]], d[rows[0] + cols[1]], fc);
                    let hi = lerp(d[rows[1] + cols[0]], d[rows[1] + cols[1]], fc);
                    acc += wi * lerp(lo, hi, fb);
                }
                *x = acc;
            }
        });
}

/// Write the stack of `vol` for `k` planes per sample per axis, its copies sheared by
/// `shear`, into `out` (`Layout::new(vol.shape, k).len` values).
pub fn stack(vol: &VolumeView, k: [usize; 3], shear: &Shear, out: &mut [f32]) -> Result<()> {
    let n = vol.shape;
    let lay = Layout::new(n, k)?;
    check_shear(shear)?;
    if out.len() != lay.len {
        return Err(Error::Shape {
            name: "out",
            expected: format!("{} values (the stack's layout)", lay.len),
            actual: format!("{} values", out.len()),
        });
    }
    // per copy, the weights of each kept plane q (centre q k)
    let w: [Vec<Vec<f32>>; 3] = std::array::from_fn(|a| {
        (0..lay.planes[a])
            .map(|q| weights(q * k[a], k[a], n[a]))
            .collect()
    });
    let (s0, rest) = out.split_at_mut(lay.offset[1]);
    let (s1, s2) = rest.split_at_mut(lay.offset[2] - lay.offset[1]);
    for (a, dst) in [s0, s1, s2].into_iter().enumerate() {
        if shear[a] == [0.0; 2] {
            aligned_copy(vol, a, &lay, &w[a], dst);
        } else {
            sheared_copy(vol, a, &lay, shear[a], &w[a], dst);
        }
    }
    Ok(())
}

/// Copy `a` of the axis-aligned stack into `dst`, by whole planes (axis 0), rows
/// (axis 1) or within rows (axis 2) of the volume.
fn aligned_copy(vol: &VolumeView, a: usize, lay: &Layout, w: &[Vec<f32>], dst: &mut [f32]) {
    let (n, d, k) = (vol.shape, vol.data, lay.k[a]);
    let plane = n[1] * n[2];
    let r = k / 2 + 1;
    match a {
        // plane q is a weighted sum of whole planes
        0 => dst.par_chunks_mut(plane).enumerate().for_each(|(q, dst)| {
            dst.iter_mut().for_each(|x| *x = 0.0);
            for (i, &wi) in w[q].iter().enumerate() {
                let src = &d[at(q * k, i, r, n[0]) * plane..][..plane];
                dst.iter_mut().zip(src).for_each(|(x, &v)| *x += wi * v);
            }
        }),
        // within each plane of axis 0, row q is a weighted sum of rows
        1 => dst
            .par_chunks_mut(lay.planes[1] * n[2])
            .enumerate()
            .for_each(|(p, dst)| {
                let src = &d[p * plane..][..plane];
                for (q, row) in dst.chunks_mut(n[2]).enumerate() {
                    row.iter_mut().for_each(|x| *x = 0.0);
                    for (i, &wi) in w[q].iter().enumerate() {
                        let s = &src[at(q * k, i, r, n[1]) * n[2]..][..n[2]];
                        row.iter_mut().zip(s).for_each(|(x, &v)| *x += wi * v);
                    }
                }
            }),
        // each contiguous row reduced to its kept planes
        _ => dst
            .par_chunks_mut(n[1] * lay.planes[2])
            .enumerate()
            .for_each(|(p, dst)| {
                let src = &d[p * plane..][..plane];
                for (row, s) in dst.chunks_mut(lay.planes[2]).zip(src.chunks(n[2])) {
                    for (q, x) in row.iter_mut().enumerate() {
                        *x = w[q]
                            .iter()
                            .enumerate()
                            .map(|(i, &wi)| wi * s[at(q * k, i, r, n[2])])
                            .sum();
                    }
                }
            }),
    }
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
        stack(&vol, k, &NO_SHEAR, &mut out).unwrap();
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
        assert!(stack(&vol, k, &NO_SHEAR, &mut out[1..]).is_err());
        assert!(Layout::new(n, [0, 1, 1]).is_err());
    }

    #[test]
    fn a_sheared_copy_averages_along_its_tilted_line() {
        // f = position along axis 0 times position along axis 1 (bilinear, so exact on
        // every plane): on copy 1, sheared by (t0, t2), an interior value at (x, c, z) is
        // the weighted sum over its slab's planes c + j of (x + t0 j)(c + j), i.e.
        // x c + t0 * sum_j w_j j^2 (the weights are symmetric), with sum_j w_j j^2 the
        // mean of the interpolated j^2 over the slab: k^2 / 12 + 1 / 6
        let n = [12, 14, 9];
        let data: Vec<f32> = (0..n[0] * n[1] * n[2])
            .map(|i| ((i / (n[1] * n[2])) * ((i / n[2]) % n[1])) as f32)
            .collect();
        let vol = VolumeView::new(&data, n, [1.0; 3], [0.0; 3]).unwrap();
        let k = [2, 4, 3];
        let (t0, t2) = (0.37, -0.8);
        let lay = Layout::new(n, k).unwrap();
        let mut sheared = vec![0f32; lay.len];
        let mut plain = vec![0f32; lay.len];
        let shear = [[0.0; 2], [t0, t2], [0.0; 2]];
        stack(&vol, k, &shear, &mut sheared).unwrap();
        stack(&vol, k, &NO_SHEAR, &mut plain).unwrap();
        let s = lay.copy_shape(1);
        let m2 = (k[1] * k[1]) as f64 / 12.0 + 1.0 / 6.0;
        for x in 3..8 {
            for q in 1..3 {
                for z in 0..n[2] {
                    let i = lay.offset[1] + (x * s[1] + q) * s[2] + z;
                    let c = (q * k[1]) as f64;
                    let want = x as f64 * c + t0 * m2;
                    assert!(
                        (sheared[i] as f64 - want).abs() < 1e-3,
                        "{} vs {want}",
                        sheared[i]
                    );
                    assert!((plain[i] as f64 - x as f64 * c).abs() < 1e-3);
                }
            }
        }
        // the unsheared copies are the axis-aligned ones, bit for bit
        assert_eq!(sheared[..lay.offset[1]], plain[..lay.offset[1]]);
        assert_eq!(sheared[lay.offset[2]..], plain[lay.offset[2]..]);
        // the general rule with no shear is the axis-aligned copy too
        let w: Vec<Vec<f32>> = (0..lay.planes[1])
            .map(|q| weights(q * k[1], k[1], n[1]))
            .collect();
        let mut copy = vec![0f32; lay.offset[2] - lay.offset[1]];
        sheared_copy(&vol, 1, &lay, [0.0; 2], &w, &mut copy);
        for (a, b) in copy.iter().zip(&plain[lay.offset[1]..lay.offset[2]]) {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
        }
        for bad in [1.5, f64::NAN] {
            let shear = [[0.0; 2], [bad, 0.0], [0.0; 2]];
            assert!(stack(&vol, k, &shear, &mut sheared).is_err());
        }
    }
}
