//! Siddon's exact radiological path (Jacobs et al. 1998: parametric plane crossings
//! advanced incrementally), as one set-up ([`Walk`]) and two loops over it: a scalar
//! one that hands each voxel to a closure (any per-voxel accumulation, e.g. per
//! label), and an AVX2 one that integrates packets of eight rays, up to [`LANES`] per
//! call (the plain DRR).
//!
//! The loops visit the same voxels with the same parametric lengths (the packet loop
//! in f32, so a crossing within ~1e-7 of the exit may swap with the final, zero-length
//! step); the line integrals agree to ~1e-7 relative.

use super::Ray;
use crate::volume::VolumeView;

/// Dominant-axis voxels ahead of the current one that the loops prefetch. Rays of a
/// large CT cross a new cache line at almost every step (the dominant axis is rarely
/// the contiguous one) and hardware prefetchers stop at page boundaries; 32 steps
/// cover the memory latency at a few ns per step (measured on the 512x512x133 chest
/// CT: 1.5x with the scalar loop; 16-128 all within noise; no change on a 128^3
/// volume, which stays in cache).
const PREFETCH_AHEAD: f64 = 32.0;

/// A ray set up for traversal in flat-index space.
///
/// The loop state lives in scalars per axis (next crossing, crossings left, signed
/// stride) rather than in arrays indexed by the chosen axis: indexing by a runtime
/// axis serialises through memory (measured 3-4x slower in the scalar loop).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Walk {
    /// Flat index of the entry voxel.
    off: isize,
    /// Signed flat-index step per crossing, per axis.
    stride: [isize; 3],
    /// Parameter of the next plane crossing per axis (+inf: none left).
    next: [f64; 3],
    /// Parameter between consecutive crossings per axis.
    delta: [f64; 3],
    /// Crossings left per axis strictly before the exit (one exactly at the exit
    /// closes nothing), capped by the planes left inside the grid.
    left: [usize; 3],
    a_min: f64,
    a_max: f64,
    /// Flat-index offset of the voxel [`PREFETCH_AHEAD`] dominant-axis steps ahead.
    ahead: isize,
}

impl Walk {
    #[inline(always)]
    pub(super) fn new(vol: &VolumeView, ray: &Ray) -> Walk {
        let n = vol.shape;
        let strides = [(n[1] * n[2]) as isize, n[2] as isize, 1isize];
        let mut w = Walk {
            off: 0,
            stride: [0; 3],
            next: [f64::INFINITY; 3],
            delta: [f64::INFINITY; 3],
            left: [0; 3],
            a_min: ray.a_min,
            a_max: ray.a_max,
            ahead: 0,
        };
        // Locate the entry voxel a tiny step inside the box, robust to the entry point
        // sitting exactly on a boundary plane.
        let a_probe = ray.a_min + 1e-9 * (ray.a_max - ray.a_min);
        for a in 0..3 {
            let x = ray.p0[a] + a_probe * ray.dir[a];
            // `as` truncates: floor for x >= 0, and the clamp covers x < 0 (libm's
            // floor/ceil/round are calls without SSE4.1: ~6% of a bone DRR, with perf).
            let i = (x as i64).clamp(0, n[a] as i64 - 1);
            w.off += i as isize * strides[a];
            let inv = ray.inv[a];
            let planes = if ray.dir[a] > 0.0 && inv.is_finite() {
                w.stride[a] = strides[a];
                w.delta[a] = inv;
                w.next[a] = (i as f64 + 1.0 - ray.p0[a]) * inv;
                n[a] - 1 - i as usize
            } else if ray.dir[a] < 0.0 && inv.is_finite() {
                w.stride[a] = -strides[a];
                w.delta[a] = -inv;
                w.next[a] = (i as f64 - ray.p0[a]) * inv;
                i as usize
            } else {
                0
            };
            if w.next[a] < ray.a_max {
                let before_exit = super::ceil_nonneg((ray.a_max - w.next[a]) * ray.dir[a].abs());
                w.left[a] = planes.min(before_exit.max(1));
            }
            if w.left[a] == 0 {
                w.next[a] = f64::INFINITY;
            }
        }
        let scale = PREFETCH_AHEAD / ray.dir.abs().max();
        w.ahead = (0..3)
            .map(|a| (scale * ray.dir[a]) as isize * strides[a])
            .sum();
        w
    }

    /// Voxels the ray visits.
    pub(super) fn steps(&self) -> usize {
        1 + self.left.iter().sum::<usize>()
    }

    /// Visit every voxel the ray crosses with its *parametric* length (multiply by
    /// `ray.length` for mm; callers do it once per ray).
    ///
    /// Branchy on purpose: the choice of the next plane is well predicted along a
    /// ray, and a predicted branch keeps the loop-carried chain to one add, where a
    /// select-based body chains compare, select and add (measured 2x slower for one
    /// ray; the packet loop pays that chain once for eight rays).
    #[inline]
    pub(super) fn visit(&self, data: &[f32], mut visit: impl FnMut(usize, f64)) {
        let [mut n0, mut n1, mut n2] = self.next;
        let [mut l0, mut l1, mut l2] = self.left;
        let (a_max, stride, delta) = (self.a_max, self.stride, self.delta);
        let mut off = self.off;
        let mut a_cur = self.a_min;
        // One arm per axis: close the segment at that axis' crossing, then step across
        // (the last segment ends at the exit, once no crossing is left).
        macro_rules! cross {
            ($na:ident, $la:ident, $a:expr) => {{
                if $la == 0 {
                    visit(off as usize, a_max - a_cur);
                    break;
                }
                let e = $na.min(a_max);
                visit(off as usize, e - a_cur);
                prefetch(data, off + self.ahead);
                a_cur = e;
                $la -= 1;
                off += stride[$a];
                $na = if $la == 0 {
                    f64::INFINITY
                } else {
                    $na + delta[$a]
                };
            }};
        }
        loop {
            if n0 <= n1 && n0 <= n2 {
                cross!(n0, l0, 0)
            } else if n1 <= n2 {
                cross!(n1, l1, 1)
            } else {
                cross!(n2, l2, 2)
            }
        }
    }
}

#[inline(always)]
fn prefetch(data: &[f32], at: isize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is only a hint: it never faults, whatever the address
    // (wrapping_offset keeps the pointer arithmetic itself defined).
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().wrapping_offset(at) as *const i8)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (data, at);
}

/// Rays per call of [`integrate`]: eight packets of eight. More packets in flight
/// hide more memory latency (chest CT at 128^2, 1 thread, 10th percentile of 60
/// renders: 2 packets 15-18 ms, 4 packets 14-15 ms, 8 packets 13-14 ms).
pub(super) const LANES: usize = 64;

/// Parametric line integrals (sum of voxel value x parametric length) of up to
/// [`LANES`] walks, into `out[..walks.len()]`: the AVX2 packet loop where the CPU has
/// it (and flat indices fit in i32), else the scalar loop per walk. A lone walk takes
/// the packet loop too, so a pixel's value does not depend on which rays share its
/// packet (a masked render equals the full one on its pixels).
pub(super) fn integrate(data: &[f32], walks: &[Walk], out: &mut [f64]) {
    debug_assert!(walks.len() <= LANES && out.len() >= walks.len());
    #[cfg(target_arch = "x86_64")]
    if !walks.is_empty() && data.len() <= i32::MAX as usize && super::has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked above).
        unsafe { avx2::integrate(data, walks, out) };
        return;
    }
    for (w, o) in walks.iter().zip(out.iter_mut()) {
        let mut acc = 0.0;
        w.visit(data, |i, len| acc += data[i] as f64 * len);
        *o = acc;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! Rays as packets of eight f32 lanes, several packets stepped in turn. Each
    //! iteration every lane takes one Siddon step: the nearest crossing is chosen with
    //! compare masks, the voxel is gathered, and the chosen axis advances. No branch
    //! depends on the data, and the other packets give the core independent work
    //! while one waits on its compare-select chain or a gather.
    //!
    //! Precision: parameters are f32 measured from the ray's entry, and each axis'
    //! next crossing is recomputed as `first + count x delta` (one rounding, no drift
    //! over hundreds of steps); products are summed in f32 over FLUSH steps, then in
    //! f64. Against the f64 scalar loop the line integrals agree to ~1e-6 relative
    //! (tested).

    use super::super::sums::{Sums, FLUSH};
    use super::{prefetch, Walk, LANES};
    use std::arch::x86_64::*;

    /// One packet's state, lane `j` = walk `j`.
    struct Packet {
        /// Next crossing per axis (+inf on an axis with none).
        n: [__m256; 3],
        first: [__m256; 3],
        delta: [__m256; 3],
        /// Crossings taken per axis.
        done: [__m256i; 3],
        stride: [__m256i; 3],
        off: __m256i,
        /// Steps still to take (the voxel at `off` included); <= 0: lane done.
        steps: __m256i,
        a_cur: __m256,
        a_end: __m256,
        sums: Sums,
        ahead: i32,
    }

    #[target_feature(enable = "avx2,fma")]
    fn pack(walks: &[Walk]) -> Packet {
        // Idle lanes (fewer than eight walks) take no step; their results are dropped.
        // An axis without crossings keeps next = +inf through `inf + count x 0`.
        let mut fl = [[f32::INFINITY; 8]; 7]; // first[3], delta[3], a_end
        fl[3..6].iter_mut().for_each(|r| *r = [0.0; 8]);
        let mut il = [[0i32; 8]; 5]; // stride[3], off, steps
        for (j, w) in walks.iter().enumerate() {
            for a in 0..3 {
                fl[a][j] = (w.next[a] - w.a_min) as f32;
                fl[3 + a][j] = if w.left[a] > 0 {
                    w.delta[a] as f32
                } else {
                    0.0
                };
                il[a][j] = w.stride[a] as i32;
            }
            fl[6][j] = (w.a_max - w.a_min) as f32;
            il[3][j] = w.off as i32;
            il[4][j] = w.steps() as i32;
        }
        // SAFETY: each row holds eight values.
        let f = |r: &[f32; 8]| unsafe { _mm256_loadu_ps(r.as_ptr()) };
        let i = |r: &[i32; 8]| unsafe { _mm256_loadu_si256(r.as_ptr() as *const __m256i) };
        let first = [f(&fl[0]), f(&fl[1]), f(&fl[2])];
        Packet {
            n: first,
            first,
            delta: [f(&fl[3]), f(&fl[4]), f(&fl[5])],
            done: [_mm256_setzero_si256(); 3],
            stride: [i(&il[0]), i(&il[1]), i(&il[2])],
            off: i(&il[3]),
            steps: i(&il[4]),
            a_cur: _mm256_setzero_ps(),
            a_end: f(&fl[6]),
            sums: Sums::new(),
            ahead: walks.first().map_or(0, |w| w.ahead as i32),
        }
    }

    /// One Siddon step for every lane; lanes without steps left add nothing.
    ///
    /// A lane's state advances after its last step too (to no effect): the offsets
    /// are clamped into the volume before the gather, which is what keeps every read
    /// in bounds. A lane has exactly `steps` crossings before its exit, so while it
    /// has steps left the nearest crossing is a real one (an axis past its last
    /// crossing has moved beyond the exit); only f32 rounding within ~1e-7 of the
    /// exit can reorder the final, zero-length step.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn step(p: &mut Packet, data: &[f32], last: __m256i) {
        let zero = _mm256_setzero_si256();
        let active = _mm256_castsi256_ps(_mm256_cmpgt_epi32(p.steps, zero));
        let [n0, n1, n2] = p.n;
        let e = _mm256_min_ps(_mm256_min_ps(n0, n1), _mm256_min_ps(n2, p.a_end));
        let at = _mm256_min_epi32(_mm256_max_epi32(p.off, zero), last);
        // SAFETY: `at` is clamped to 0..=last, last = data.len() - 1 < i32::MAX.
        let v = unsafe { _mm256_i32gather_ps::<4>(data.as_ptr(), at) };
        // masking the product (not the length) keeps a NaN no lane visits out
        let prod = _mm256_and_ps(_mm256_mul_ps(v, _mm256_sub_ps(e, p.a_cur)), active);
        p.sums.add(prod);
        p.a_cur = e;
        // The first and last lanes' lines ahead: eight neighbouring rays span one or
        // two cache lines (measured 1.2x over the first lane alone on the chest CT).
        prefetch(
            data,
            _mm256_extract_epi32::<0>(p.off).wrapping_add(p.ahead) as isize,
        );
        prefetch(
            data,
            _mm256_extract_epi32::<7>(p.off).wrapping_add(p.ahead) as isize,
        );
        p.steps = _mm256_sub_epi32(p.steps, _mm256_set1_epi32(1));
        // Nearest crossing: axis 0 wins ties, then axis 1 (as in the scalar loop).
        let m0 = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_LE_OQ>(n0, n1),
            _mm256_cmp_ps::<_CMP_LE_OQ>(n0, n2),
        );
        let m1 = _mm256_andnot_ps(m0, _mm256_cmp_ps::<_CMP_LE_OQ>(n1, n2));
        let m2 = _mm256_andnot_ps(
            _mm256_or_ps(m0, m1),
            _mm256_castsi256_ps(_mm256_cmpeq_epi32(zero, zero)),
        );
        for (a, m) in [m0, m1, m2].into_iter().enumerate() {
            let mi = _mm256_castps_si256(m);
            p.off = _mm256_add_epi32(p.off, _mm256_and_si256(mi, p.stride[a]));
            p.done[a] = _mm256_sub_epi32(p.done[a], mi); // mi = -1 where taken
            p.n[a] = _mm256_fmadd_ps(_mm256_cvtepi32_ps(p.done[a]), p.delta[a], p.first[a]);
        }
    }

    /// See [`super::integrate`]; the caller checked AVX2, FMA and i32 indices.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn integrate(data: &[f32], walks: &[Walk], out: &mut [f64]) {
        const P: usize = LANES / 8;
        let steps = walks.iter().map(Walk::steps).max().unwrap_or(0);
        let last = _mm256_set1_epi32(data.len() as i32 - 1);
        let used = walks.len().div_ceil(8);
        let mut packets: [Packet; P] = std::array::from_fn(|q| {
            pack(&walks[(q * 8).min(walks.len())..((q + 1) * 8).min(walks.len())])
        });
        let packets = &mut packets[..used];
        // All packets step together up to the longest ray (neighbours: nearly equal).
        for s in 0..steps {
            for p in packets.iter_mut() {
                step(p, data, last);
            }
            if s % FLUSH == FLUSH - 1 {
                packets.iter_mut().for_each(|p| p.sums.flush());
            }
        }
        let mut lanes = [0f64; LANES];
        for (p, dst) in packets.iter_mut().zip(lanes.chunks_mut(8)) {
            p.sums.store(dst);
        }
        out[..walks.len()].copy_from_slice(&lanes[..walks.len()]);
    }
}
