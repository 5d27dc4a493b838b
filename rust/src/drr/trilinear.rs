//! The trilinear ray-march: the line integral of the trilinear interpolant by the
//! midpoint rule with `ceil(L / step)` equal sub-segments (exact for values that are
//! piecewise constant along the ray). A scalar loop over [`VolumeView::trilinear`]
//! and an AVX2 loop that marches eight rays per packet (eight gathers per sample,
//! positions `start + i x step` recomputed per sample, f32 partial sums flushed to
//! f64); they agree to ~1e-5 relative (tested).

use super::Ray;
use crate::volume::VolumeView;
use nalgebra::Vector3;

/// A ray set up for marching, in unshifted index space (voxel centres at integers).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct March {
    /// First sample position and the step between samples (index units).
    start: [f64; 3],
    step: [f64; 3],
    count: usize,
    /// Parametric width of a sub-segment (times the ray's mm per unit parameter by
    /// the caller, once).
    da: f64,
}

impl March {
    pub(super) fn new(ray: &Ray, step_mm: f64) -> March {
        let seg = (ray.a_max - ray.a_min) * ray.length;
        let count = super::ceil_nonneg(seg / step_mm).max(1);
        let da = (ray.a_max - ray.a_min) / count as f64;
        let a0 = ray.a_min + 0.5 * da;
        let off = Vector3::new(0.5, 0.5, 0.5);
        let start = ray.p0 + ray.dir * a0 - off;
        let step = ray.dir * da;
        March {
            start: [start.x, start.y, start.z],
            step: [step.x, step.y, step.z],
            count,
            da,
        }
    }

    /// Parametric line integral (multiply by the ray's length in mm).
    pub(super) fn scalar(&self, vol: &VolumeView) -> f64 {
        let mut acc = 0.0f64;
        for s in 0..self.count {
            let t = s as f64;
            let p = Vector3::new(
                self.start[0] + t * self.step[0],
                self.start[1] + t * self.step[1],
                self.start[2] + t * self.step[2],
            );
            acc += vol.trilinear(&p) as f64;
        }
        acc * self.da
    }
}

/// Rays per call of [`integrate`]: two packets of eight.
pub(super) const LANES: usize = 16;

/// Parametric line integrals of up to [`LANES`] marches into `out[..marches.len()]`.
pub(super) fn integrate(vol: &VolumeView, marches: &[March], out: &mut [f64]) {
    debug_assert!(marches.len() <= LANES && out.len() >= marches.len());
    #[cfg(target_arch = "x86_64")]
    if !marches.is_empty() && vol.data.len() <= i32::MAX as usize && super::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked above).
        unsafe { avx2::integrate(vol, marches, out) };
        return;
    }
    for (m, o) in marches.iter().zip(out.iter_mut()) {
        *o = m.scalar(vol);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::super::sums::{Sums, FLUSH};
    use super::{March, LANES};
    use crate::volume::VolumeView;
    use std::arch::x86_64::*;

    struct Packet {
        start: [__m256; 3],
        step: [__m256; 3],
        count: __m256i,
        sums: Sums,
    }

    #[target_feature(enable = "avx2,fma")]
    fn pack(ms: &[March]) -> Packet {
        let mut fl = [[0f32; 8]; 6];
        let mut count = [0i32; 8];
        for (j, m) in ms.iter().enumerate() {
            for a in 0..3 {
                fl[a][j] = m.start[a] as f32;
                fl[3 + a][j] = m.step[a] as f32;
            }
            count[j] = m.count as i32;
        }
        // SAFETY: each row holds eight values.
        let f = |r: &[f32; 8]| unsafe { _mm256_loadu_ps(r.as_ptr()) };
        Packet {
            start: [f(&fl[0]), f(&fl[1]), f(&fl[2])],
            step: [f(&fl[3]), f(&fl[4]), f(&fl[5])],
            count: unsafe { _mm256_loadu_si256(count.as_ptr() as *const __m256i) },
            sums: Sums::new(),
        }
    }

    /// Grid constants: the largest index per axis (f32 and i32) and the strides.
    struct Grid {
        top_f: [__m256; 3],
        top_i: [__m256i; 3],
        s0: __m256i,
        s1: __m256i,
    }

    /// Sample `i` of every lane (lanes past their count add nothing). Positions are
    /// clamped to the grid as in [`VolumeView::trilinear`] (a clipped ray's samples
    /// lie inside it anyway), which also keeps every gather in bounds.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sample(p: &mut Packet, data: &[f32], g: &Grid, i: i32) {
        let fi = _mm256_set1_ps(i as f32);
        let active = _mm256_castsi256_ps(_mm256_cmpgt_epi32(p.count, _mm256_set1_epi32(i)));
        let one = _mm256_set1_epi32(1);
        let mut i0 = [_mm256_setzero_si256(); 3];
        let mut d = [_mm256_setzero_si256(); 3];
        let mut fr = [_mm256_setzero_ps(); 3];
        for a in 0..3 {
            let x = _mm256_fmadd_ps(fi, p.step[a], p.start[a]);
            let c = _mm256_min_ps(_mm256_max_ps(x, _mm256_setzero_ps()), g.top_f[a]);
            let ia = _mm256_min_epi32(_mm256_cvttps_epi32(c), g.top_i[a]);
            fr[a] = _mm256_sub_ps(c, _mm256_cvtepi32_ps(ia));
            i0[a] = ia;
            d[a] = _mm256_sub_epi32(_mm256_min_epi32(_mm256_add_epi32(ia, one), g.top_i[a]), ia);
            // 0 or 1
        }
        let base = _mm256_add_epi32(
            _mm256_add_epi32(
                _mm256_mullo_epi32(i0[0], g.s0),
                _mm256_mullo_epi32(i0[1], g.s1),
            ),
            i0[2],
        );
        let (di, dj, dk) = (
            _mm256_mullo_epi32(d[0], g.s0),
            _mm256_mullo_epi32(d[1], g.s1),
            d[2],
        );
        // SAFETY: every offset is a clamped in-grid voxel (< data.len() <= i32::MAX).
        let at = |o: __m256i| unsafe { _mm256_i32gather_ps::<4>(data.as_ptr(), o) };
        let lerp = |a: __m256, b: __m256, t: __m256| _mm256_fmadd_ps(t, _mm256_sub_ps(b, a), a);
        let row = |o: __m256i| lerp(at(o), at(_mm256_add_epi32(o, dk)), fr[2]);
        let b01 = _mm256_add_epi32(base, dj);
        let b10 = _mm256_add_epi32(base, di);
        let b11 = _mm256_add_epi32(b10, dj);
        let c0 = lerp(row(base), row(b01), fr[1]);
        let c1 = lerp(row(b10), row(b11), fr[1]);
        let v = _mm256_and_ps(lerp(c0, c1, fr[0]), active);
        p.sums.add(v);
    }

    /// See [`super::integrate`]; the caller checked AVX2, FMA and i32 indices.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn integrate(vol: &VolumeView, ms: &[March], out: &mut [f64]) {
        const P: usize = LANES / 8;
        let n = vol.shape;
        let g = Grid {
            top_f: std::array::from_fn(|a| _mm256_set1_ps((n[a] - 1) as f32)),
            top_i: std::array::from_fn(|a| _mm256_set1_epi32((n[a] - 1) as i32)),
            s0: _mm256_set1_epi32((n[1] * n[2]) as i32),
            s1: _mm256_set1_epi32(n[2] as i32),
        };
        let used = ms.len().div_ceil(8);
        let mut packets: [Packet; P] =
            std::array::from_fn(|q| pack(&ms[(q * 8).min(ms.len())..((q + 1) * 8).min(ms.len())]));
        let packets = &mut packets[..used];
        let samples = ms.iter().map(|m| m.count).max().unwrap_or(0);
        for s in 0..samples {
            for p in packets.iter_mut() {
                sample(p, vol.data, &g, s as i32);
            }
            if s % FLUSH == FLUSH - 1 {
                packets.iter_mut().for_each(|p| p.sums.flush());
            }
        }
        let mut lanes = [0f64; LANES];
        for (p, dst) in packets.iter_mut().zip(lanes.chunks_mut(8)) {
            p.sums.store(dst);
        }
        for (j, (o, m)) in out.iter_mut().zip(ms).enumerate() {
            *o = lanes[j] * m.da;
        }
    }
}
