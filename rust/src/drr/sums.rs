//! Lane sums shared by the AVX2 packet loops: eight f32 partial sums, flushed into
//! f64 every few steps (f64 precision over hundreds of steps for the cost of one f32
//! add per step).

use std::arch::x86_64::*;

/// Steps between flushes of the f32 partial sums.
pub(super) const FLUSH: usize = 32;

#[derive(Clone, Copy)]
pub(super) struct Sums {
    part: __m256,
    acc: [__m256d; 2],
}

impl Sums {
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn new() -> Sums {
        Sums {
            part: _mm256_setzero_ps(),
            acc: [_mm256_setzero_pd(); 2],
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn add(&mut self, v: __m256) {
        self.part = _mm256_add_ps(self.part, v);
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn flush(&mut self) {
        let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(self.part));
        let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(self.part));
        self.acc = [
            _mm256_add_pd(self.acc[0], lo),
            _mm256_add_pd(self.acc[1], hi),
        ];
        self.part = _mm256_setzero_ps();
    }

    /// Flush, then write the eight lane sums to `dst[..8]`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn store(&mut self, dst: &mut [f64]) {
        self.flush();
        assert!(dst.len() >= 8, "lane sums need eight slots");
        // SAFETY: `dst` holds at least eight f64 (checked): two unaligned 4-lane stores.
        unsafe {
            _mm256_storeu_pd(dst.as_mut_ptr(), self.acc[0]);
            _mm256_storeu_pd(dst.as_mut_ptr().add(4), self.acc[1]);
        }
    }
}
