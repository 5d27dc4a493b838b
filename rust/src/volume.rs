//! A borrowed dense float32 grid in the bone frame (see [`crate::geometry`]).

use crate::error::{check_finite, check_positive, Error, Result};
use nalgebra::Vector3;

/// A C-contiguous `data[i, j, k]` volume borrowed from the caller (no copy).
#[derive(Clone, Copy, Debug)]
pub struct VolumeView<'a> {
    pub data: &'a [f32],
    pub shape: [usize; 3],
    /// Voxel spacing (mm) along axes 0, 1, 2.
    pub spacing: [f64; 3],
    /// Bone-frame position (mm) of the centre of voxel (0, 0, 0).
    pub origin: [f64; 3],
}

impl<'a> VolumeView<'a> {
    /// A validated view; `data.len()` must equal the product of `shape`.
    /// Values are not scanned here (renderers accept any finite f32; see
    /// [`VolumeView::check_values`]).
    pub fn new(
        data: &'a [f32],
        shape: [usize; 3],
        spacing: [f64; 3],
        origin: [f64; 3],
    ) -> Result<Self> {
        if shape.contains(&0) {
            return Err(Error::Invalid {
                name: "volume",
                expected: "a non-empty 3-D array".into(),
                actual: format!("shape {shape:?}"),
            });
        }
        if data.len() != shape[0] * shape[1] * shape[2] {
            return Err(Error::Shape {
                name: "volume",
                expected: format!("{shape:?} = {} values", shape[0] * shape[1] * shape[2]),
                actual: format!("{} values", data.len()),
            });
        }
        for (name, s) in ["spacing[0]", "spacing[1]", "spacing[2]"]
            .into_iter()
            .zip(spacing)
        {
            check_positive(name, s)?;
        }
        check_finite("origin", origin)?;
        Ok(VolumeView {
            data,
            shape,
            spacing,
            origin,
        })
    }

    /// Fail unless every voxel is finite (one pass; callers do it once per volume).
    pub fn check_values(&self) -> Result<()> {
        // Branch-free over chunks so it vectorises (~0.1 ns/voxel): an all-ones
        // exponent marks NaN or inf.
        const EXP: u32 = 0x7f80_0000;
        let bad = self.data.chunks(4096).any(|c| {
            c.iter()
                .fold(false, |acc, v| acc | (v.to_bits() & EXP == EXP))
        });
        if !bad {
            Ok(())
        } else {
            Err(Error::NonFinite { name: "volume" })
        }
    }

    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.shape[1] + j) * self.shape[2] + k
    }

    /// Continuous voxel-index coordinates of a bone-frame point (voxel centres are
    /// integers; the volume box is `[-0.5, n - 0.5]` along each axis).
    #[inline]
    pub fn to_index(&self, x: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            (x.x - self.origin[0]) / self.spacing[0],
            (x.y - self.origin[1]) / self.spacing[1],
            (x.z - self.origin[2]) / self.spacing[2],
        )
    }

    /// Bone-frame centre of voxel `(i, j, k)`.
    #[inline]
    pub fn voxel_centre(&self, i: usize, j: usize, k: usize) -> Vector3<f64> {
        Vector3::new(
            self.origin[0] + i as f64 * self.spacing[0],
            self.origin[1] + j as f64 * self.spacing[1],
            self.origin[2] + k as f64 * self.spacing[2],
        )
    }

    /// Trilinear interpolation at continuous index `p`. Inside the box the value
    /// is interpolated between voxel centres, clamped to the edge voxels in the
    /// outer half-voxel, so a uniform volume is uniform up to its box faces; outside
    /// the box the value is 0.
    #[inline]
    pub fn trilinear(&self, p: &Vector3<f64>) -> f32 {
        let n = self.shape;
        let mut base = [0usize; 3];
        let mut frac = [0f32; 3];
        let mut next = [0usize; 3];
        for a in 0..3 {
            let x = p[a];
            let hi = n[a] as f64 - 0.5;
            if !(-0.5..=hi).contains(&x) {
                return 0.0;
            }
            let c = x.clamp(0.0, (n[a] - 1) as f64);
            // c >= 0, so truncation is floor (f64::floor is a libm call without SSE4.1)
            let i0 = (c as usize).min(n[a] - 1);
            base[a] = i0;
            next[a] = (i0 + 1).min(n[a] - 1);
            frac[a] = (c - i0 as f64) as f32;
        }
        let d = self.data;
        let (s1, s2) = (n[1] * n[2], n[2]);
        let at = |i: usize, j: usize, k: usize| d[i * s1 + j * s2 + k];
        let (i0, j0, k0) = (base[0], base[1], base[2]);
        let (i1, j1, k1) = (next[0], next[1], next[2]);
        let (fx, fy, fz) = (frac[0], frac[1], frac[2]);
        let c00 = at(i0, j0, k0) * (1.0 - fz) + at(i0, j0, k1) * fz;
        let c01 = at(i0, j1, k0) * (1.0 - fz) + at(i0, j1, k1) * fz;
        let c10 = at(i1, j0, k0) * (1.0 - fz) + at(i1, j0, k1) * fz;
        let c11 = at(i1, j1, k0) * (1.0 - fz) + at(i1, j1, k1) * fz;
        let c0 = c00 * (1.0 - fy) + c01 * fy;
        let c1 = c10 * (1.0 - fy) + c11 * fy;
        c0 * (1.0 - fx) + c1 * fx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trilinear_reproduces_linear_function() {
        let shape = [4, 5, 6];
        let mut data = vec![0f32; 120];
        for i in 0..4 {
            for j in 0..5 {
                for k in 0..6 {
                    data[(i * 5 + j) * 6 + k] = (i as f32) + 2.0 * j as f32 - 0.5 * k as f32;
                }
            }
        }
        let v = VolumeView::new(&data, shape, [1.0, 2.0, 3.0], [0.0; 3]).unwrap();
        let p = Vector3::new(1.3, 2.7, 4.1);
        let want = 1.3 + 2.0 * 2.7 - 0.5 * 4.1;
        assert!((v.trilinear(&p) - want as f32).abs() < 1e-5);
        assert_eq!(v.trilinear(&Vector3::new(-0.6, 0.0, 0.0)), 0.0);
        assert_eq!(v.trilinear(&Vector3::new(-0.4, 0.0, 0.0)), v.data[0]);
    }

    #[test]
    fn rejects_bad_volumes() {
        let d = vec![0f32; 8];
        assert!(VolumeView::new(&d, [2, 2, 3], [1.0; 3], [0.0; 3]).is_err());
        assert!(VolumeView::new(&d, [0, 2, 2], [1.0; 3], [0.0; 3]).is_err());
        assert!(VolumeView::new(&d, [2, 2, 2], [1.0, 0.0, 1.0], [0.0; 3]).is_err());
        assert!(VolumeView::new(&d, [2, 2, 2], [1.0; 3], [f64::NAN, 0.0, 0.0]).is_err());
        let bad = vec![f32::NAN; 8];
        let v = VolumeView::new(&bad, [2, 2, 2], [1.0; 3], [0.0; 3]).unwrap();
        assert!(v.check_values().is_err());
    }
}
