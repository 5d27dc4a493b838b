//! The slice-aligned march: the line integral of the same trilinear interpolant as
//! [`super::trilinear`], sampled only where the ray crosses the voxel-centre planes of
//! its dominant axis (every `k`-th plane). On such a plane the trilinear interpolant
//! is bilinear in the two other axes, so a sample needs four gathers instead of
//! eight. Each sample stands for the `k` planes around it (the midpoint rule on a
//! lattice aligned to the planes); the first and last stand for the part of theirs
//! inside the ray's clipped segment, so a uniform box integrates to its exact chord.
//! A scalar loop and an AVX2 loop over eight rays per packet, as in the trilinear march.
//! On a slab stack ([`super::slabs`]) a ray samples the copy of its dominant axis:
//! [`Slices::on_stack`] moves its gathers into that copy's grid.

use super::slabs::Layout;
use super::Ray;
use crate::volume::VolumeView;
use nalgebra::Vector3;

/// `floor(x)` for a finite `x` without libm (see [`super::ceil_nonneg`]).
fn floor_i(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x {
        t - 1
    } else {
        t
    }
}

/// `[m, a, b]`: the axis a ray along `d` moves fastest on (ties to the lower axis) and
/// the two others, in order -- the planes the slice march samples and their in-plane axes.
pub(super) fn dominant_axes(d: &Vector3<f64>) -> [usize; 3] {
    if d.x.abs() >= d.y.abs() && d.x.abs() >= d.z.abs() {
        [0, 1, 2]
    } else if d.y.abs() >= d.z.abs() {
        [1, 0, 2]
    } else {
        [2, 0, 1]
    }
}

/// A ray set up for the slice march (unshifted index space: voxel centres at integers).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Slices {
    /// The dominant axis `m` and the two in-plane axes `a`, `b`.
    axes: [usize; 3],
    /// The first sample's plane index along `m` (it may lie just outside the grid; it
    /// is clamped like the interpolant) and the plane step between samples (+-k).
    m0: i64,
    dm: i64,
    /// The first sample's in-plane position (index units) and its step per sample.
    pa: [f64; 2],
    da: [f64; 2],
    count: usize,
    /// Planes the first, interior and last samples stand for.
    w_first: f64,
    w_mid: f64,
    w_last: f64,
    /// Ray parameter per plane (times the ray's mm per unit parameter by the caller).
    per_plane: f64,
    /// The grid the gathers index, and its offset in the data: the volume (at 0), or
    /// the slab copy of axis `m`.
    grid: [usize; 3],
    slab: usize,
}

/// Planes per sample on each axis, and their reciprocals, for one render (so a ray's
/// set-up needs no division).
#[derive(Clone, Copy, Debug)]
pub(super) struct Plan {
    k: [f64; 3],
    inv_k: [f64; 3],
}

impl Plan {
    /// `step_mm`: the wanted sample spacing; samples fall on every
    /// `k = max(1, round(step_mm / spacing[m]))`-th plane of a ray's dominant axis `m`.
    pub(super) fn new(step_mm: f64, spacing: &[f64; 3]) -> Plan {
        let k = std::array::from_fn(|a| ((step_mm / spacing[a] + 0.5) as i64).max(1) as f64);
        Plan {
            k,
            inv_k: k.map(|x| 1.0 / x),
        }
    }
}

impl Slices {
    /// The ray's samples on every `plan.k[m]`-th plane of its dominant axis `m` of a
    /// volume of `shape`.
    #[inline(always)]
    pub(super) fn new(ray: &Ray, plan: &Plan, shape: [usize; 3]) -> Slices {
        let d = ray.dir;
        let [m, a, b] = dominant_axes(&d);
        let (kf, inv_k) = (plan.k[m], plan.inv_k[m]);
        let s = if d[m] >= 0.0 { 1.0 } else { -1.0 };
        // the clipped segment along m, unshifted, as u = s * m (increasing along the ray)
        let m_at = |t: f64| ray.p0[m] + t * d[m] - 0.5;
        let (u_in, u_out) = (s * m_at(ray.a_min), s * m_at(ray.a_max));
        let u0 = kf * floor_i(u_in * inv_k + 0.5) as f64;
        let ul = kf * floor_i(u_out * inv_k + 0.5) as f64;
        let count = (((ul - u0) * inv_k + 0.5) as usize) + 1;
        let (w_first, w_last) = if count == 1 {
            (u_out - u_in, 0.0)
        } else {
            ((u0 + 0.5 * kf).min(u_out) - u_in, u_out - (ul - 0.5 * kf))
        };
        // the ray parameter at the first sample's plane, and per sample
        let t0 = (s * u0 + 0.5 - ray.p0[m]) * ray.inv[m];
        let dt = s * kf * ray.inv[m];
        let at = |ax: usize| ray.p0[ax] + t0 * d[ax] - 0.5;
        Slices {
            axes: [m, a, b],
            m0: (s * u0) as i64,
            dm: (s * kf) as i64,
            pa: [at(a), at(b)],
            da: [dt * d[a], dt * d[b]],
            count,
            w_first,
            w_mid: kf,
            w_last,
            per_plane: ray.inv[m].abs(),
            grid: shape,
            slab: 0,
        }
    }

    /// The same ray sampling the slab stack laid out as `layout` (built for the same
    /// planes per sample): its copy of axis `m` keeps only the multiples of `k`, the
    /// planes this ray samples, so its plane index and step divide by `k`.
    #[inline(always)]
    pub(super) fn on_stack(mut self, layout: &Layout) -> Slices {
        let m = self.axes[0];
        let k = layout.k[m] as i64;
        debug_assert!(
            self.m0 % k == 0 && self.dm.abs() == k,
            "a lattice of another k"
        );
        self.m0 /= k;
        self.dm /= k;
        self.grid = layout.copy_shape(m);
        self.slab = layout.offset[m];
        self
    }

    /// The interpolant at sample `j` (clamped to the grid like [`VolumeView::trilinear`]).
    fn sample(&self, vol: &VolumeView, j: usize) -> f32 {
        let n = self.grid;
        let [m, a, b] = self.axes;
        let stride = [n[1] * n[2], n[2], 1];
        let mi = (self.m0 + j as i64 * self.dm).clamp(0, n[m] as i64 - 1) as usize;
        let mut base = self.slab + mi * stride[m];
        let mut fr = [0f32; 2];
        let mut step = [0usize; 2];
        for (q, ax) in [a, b].into_iter().enumerate() {
            let x = (self.pa[q] + j as f64 * self.da[q]).clamp(0.0, (n[ax] - 1) as f64);
            let i0 = (x as usize).min(n[ax] - 1);
            fr[q] = (x - i0 as f64) as f32;
            base += i0 * stride[ax];
            step[q] = if i0 + 1 < n[ax] { stride[ax] } else { 0 };
        }
        let d = vol.data;
        let lerp = |p: f32, q: f32, t: f32| p + t * (q - p);
        let c0 = lerp(d[base], d[base + step[1]], fr[1]);
        let c1 = lerp(d[base + step[0]], d[base + step[0] + step[1]], fr[1]);
        lerp(c0, c1, fr[0])
    }

    /// The end samples' weights applied to a sum that weighed every sample `w_mid`.
    fn end_correction(&self, vol: &VolumeView) -> f64 {
        let first = (self.w_first - self.w_mid) * self.sample(vol, 0) as f64;
        if self.count == 1 {
            return first;
        }
        first + (self.w_last - self.w_mid) * self.sample(vol, self.count - 1) as f64
    }

    /// Parametric line integral (multiply by the ray's length in mm).
    pub(super) fn scalar(&self, vol: &VolumeView) -> f64 {
        let acc: f64 = (0..self.count).map(|j| self.sample(vol, j) as f64).sum();
        (acc * self.w_mid + self.end_correction(vol)) * self.per_plane
    }
}

/// Rays per call of [`integrate`]: two packets of eight.
pub(super) const LANES: usize = 16;

/// Parametric line integrals of up to [`LANES`] rays into `out[..rays.len()]`.
pub(super) fn integrate(vol: &VolumeView, rays: &[Slices], out: &mut [f64]) {
    debug_assert!(rays.len() <= LANES && out.len() >= rays.len());
    #[cfg(target_arch = "x86_64")]
    if !rays.is_empty() && vol.data.len() <= i32::MAX as usize && super::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked above).
        unsafe { avx2::integrate(vol, rays, out) };
        for (o, r) in out.iter_mut().zip(rays) {
            *o *= r.w_mid * r.per_plane;
        }
        return;
    }
    for (r, o) in rays.iter().zip(out.iter_mut()) {
        *o = r.scalar(vol);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::super::sums::{Sums, FLUSH};
    use super::{Slices, LANES};
    use crate::volume::VolumeView;
    use std::arch::x86_64::*;

    /// Eight rays: per lane its plane index and step, in-plane positions and steps,
    /// the strides and largest indices of its three axes (lanes may differ in axes).
    struct Packet {
        m0: __m256i,
        dm: __m256i,
        pa: [__m256; 2],
        da: [__m256; 2],
        stride: [__m256i; 3],
        top_i: [__m256i; 3],
        top_f: [__m256; 2],
        count: __m256i,
        slab: __m256i,
        /// The end samples' weights relative to an interior one's, less one, and the
        /// last sample's index (`count - 1`).
        first: __m256,
        last: __m256,
        last_at: __m256i,
        sums: Sums,
    }

    #[target_feature(enable = "avx2,fma")]
    fn pack(rs: &[Slices]) -> Packet {
        let mut fl = [[0f32; 8]; 8];
        let mut it = [[0i32; 8]; 10];
        for (j, r) in rs.iter().enumerate() {
            let n = r.grid;
            let stride_of = [n[1] * n[2], n[2], 1];
            for q in 0..2 {
                fl[q][j] = r.pa[q] as f32;
                fl[2 + q][j] = r.da[q] as f32;
                fl[4 + q][j] = (n[r.axes[1 + q]] - 1) as f32;
            }
            fl[6][j] = (r.w_first / r.w_mid - 1.0) as f32;
            fl[7][j] = if r.count == 1 {
                0.0
            } else {
                (r.w_last / r.w_mid - 1.0) as f32
            };
            it[0][j] = r.m0 as i32;
            it[1][j] = r.dm as i32;
            for q in 0..3 {
                it[2 + q][j] = stride_of[r.axes[q]] as i32;
                it[5 + q][j] = (n[r.axes[q]] - 1) as i32;
            }
            it[8][j] = r.count as i32;
            it[9][j] = r.slab as i32;
        }
        // SAFETY: each row holds eight values.
        let f = |r: &[f32; 8]| unsafe { _mm256_loadu_ps(r.as_ptr()) };
        let i = |r: &[i32; 8]| unsafe { _mm256_loadu_si256(r.as_ptr() as *const __m256i) };
        Packet {
            m0: i(&it[0]),
            dm: i(&it[1]),
            pa: [f(&fl[0]), f(&fl[1])],
            da: [f(&fl[2]), f(&fl[3])],
            stride: [i(&it[2]), i(&it[3]), i(&it[4])],
            top_i: [i(&it[5]), i(&it[6]), i(&it[7])],
            top_f: [f(&fl[4]), f(&fl[5])],
            count: i(&it[8]),
            slab: i(&it[9]),
            first: f(&fl[6]),
            last: f(&fl[7]),
            last_at: _mm256_sub_epi32(i(&it[8]), _mm256_set1_epi32(1)),
            sums: Sums::new(),
        }
    }

    /// The interpolant at sample `s[lane]` of every lane; every index is clamped into
    /// the grid, which keeps each gather in bounds (lanes past their count included).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn value(p: &Packet, data: &[f32], si: __m256i) -> __m256 {
        let zero = _mm256_setzero_si256();
        let one = _mm256_set1_epi32(1);
        let m = _mm256_min_epi32(
            _mm256_max_epi32(_mm256_add_epi32(p.m0, _mm256_mullo_epi32(si, p.dm)), zero),
            p.top_i[0],
        );
        let mut base = _mm256_add_epi32(p.slab, _mm256_mullo_epi32(m, p.stride[0]));
        let fs = _mm256_cvtepi32_ps(si);
        let mut fr = [_mm256_setzero_ps(); 2];
        let mut step = [zero; 2];
        for q in 0..2 {
            let x = _mm256_fmadd_ps(fs, p.da[q], p.pa[q]);
            let c = _mm256_min_ps(_mm256_max_ps(x, _mm256_setzero_ps()), p.top_f[q]);
            let ia = _mm256_min_epi32(_mm256_cvttps_epi32(c), p.top_i[1 + q]);
            fr[q] = _mm256_sub_ps(c, _mm256_cvtepi32_ps(ia));
            base = _mm256_add_epi32(base, _mm256_mullo_epi32(ia, p.stride[1 + q]));
            let next = _mm256_sub_epi32(
                _mm256_min_epi32(_mm256_add_epi32(ia, one), p.top_i[1 + q]),
                ia,
            ); // 0 or 1
            step[q] = _mm256_mullo_epi32(next, p.stride[1 + q]);
        }
        // SAFETY: every offset is a clamped in-grid voxel (< data.len() <= i32::MAX).
        let at = |o: __m256i| unsafe { _mm256_i32gather_ps::<4>(data.as_ptr(), o) };
        let lerp = |a: __m256, b: __m256, t: __m256| _mm256_fmadd_ps(t, _mm256_sub_ps(b, a), a);
        let ba = _mm256_add_epi32(base, step[0]);
        let c0 = lerp(at(base), at(_mm256_add_epi32(base, step[1])), fr[1]);
        let c1 = lerp(at(ba), at(_mm256_add_epi32(ba, step[1])), fr[1]);
        lerp(c0, c1, fr[0])
    }

    /// Add sample `s` of every lane (lanes past their count add nothing), the first and
    /// the last weighted as the part of their planes they stand for: folded into the
    /// march, so the end samples cost no second gather (a short ray -- a slab march
    /// takes ~10 samples -- spent a sixth of its gathers on them).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sample(p: &mut Packet, data: &[f32], s: i32) {
        let si = _mm256_set1_epi32(s);
        let active = _mm256_castsi256_ps(_mm256_cmpgt_epi32(p.count, si));
        let v = value(p, data, si);
        let at_last = _mm256_castsi256_ps(_mm256_cmpeq_epi32(p.last_at, si));
        let mut w = _mm256_add_ps(_mm256_set1_ps(1.0), _mm256_and_ps(at_last, p.last));
        if s == 0 {
            w = _mm256_add_ps(w, p.first);
        }
        p.sums.add(_mm256_and_ps(_mm256_mul_ps(v, w), active));
    }

    /// Every lane's sum of samples in units of an interior one's weight into `out` (the
    /// caller multiplies by that weight).
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn integrate(vol: &VolumeView, rs: &[Slices], out: &mut [f64]) {
        const P: usize = LANES / 8;
        let used = rs.len().div_ceil(8);
        let mut packets: [Packet; P] =
            std::array::from_fn(|q| pack(&rs[(q * 8).min(rs.len())..((q + 1) * 8).min(rs.len())]));
        let packets = &mut packets[..used];
        let samples = rs.iter().map(|r| r.count).max().unwrap_or(0);
        for s in 0..samples {
            for p in packets.iter_mut() {
                sample(p, vol.data, s as i32);
            }
            if s % FLUSH == FLUSH - 1 {
                packets.iter_mut().for_each(|p| p.sums.flush());
            }
        }
        let mut lanes = [0f64; LANES];
        for (p, dst) in packets.iter_mut().zip(lanes.chunks_mut(8)) {
            p.sums.store(dst);
        }
        out[..rs.len()].copy_from_slice(&lanes[..rs.len()]);
    }
}
