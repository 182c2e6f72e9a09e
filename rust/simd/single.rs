//! Single-precision lanes: the `sim.precision = "f32"` kernels (twice the drones per register).
//!
//! The same [`Lanes`] interface as the f64 vectors, so the one generic kernel runs on either:
//! values enter as f64 and are rounded to the nearest f32 (`splat`, `from_fn`), every
//! operation is an IEEE single-precision add, sub, mul, div, sqrt, compare or select, and a
//! lane reads back as the exact f64 of its f32. Correctly rounded at every width and never
//! fused, so the f32 results, too, are bit for bit the same at every level: [`F4`] (SSE2,
//! baseline x86-64), [`F8`] (AVX2, `__m256`), [`F16`] (AVX-512F, `__m512`); elsewhere a plain
//! four-element array.

use super::Lanes;

/// `f64 → f32`, rounding to nearest (the `as` cast; a value beyond f32's range becomes ±∞,
/// which the kernel's quarantine catches like any other overflow).
#[inline(always)]
#[allow(clippy::cast_possible_truncation)]
fn narrow(x: f64) -> f32 {
    x as f32
}

/// `[f(0), …, f(M − 1)]` as f32: a plain loop, because `std::array::from_fn` is not always
/// inlined into the kernel (the x86 lanes have the same loop in `x86_lanes!`).
#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn narrow_all<const M: usize>(mut f: impl FnMut(usize) -> f64) -> [f32; M] {
    let mut a = [0.0f32; M];
    for (k, x) in a.iter_mut().enumerate() {
        *x = narrow(f(k));
    }
    a
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{narrow, Lanes};
    use std::arch::x86_64::*;
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

    /// Four f32 lanes in one SSE register (baseline x86-64).
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct F4(__m128);
    /// Eight f32 lanes in one AVX register; only built inside AVX2 code.
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct F8(__m256);
    /// Sixteen f32 lanes in one AVX-512 register; only built inside AVX-512F code.
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct F16(__m512);

    // SAFETY (every `unsafe` below): as for the f64 lanes (`crate::simd`): F4 needs SSE, part
    // of every x86-64 CPU; F8 and F16 values are only made inside kernels that `dispatch!`
    // entered through a function compiled for AVX2 or AVX-512F after the CPU was found to
    // have it.
    lane_ops!(F4, _mm_add_ps, _mm_sub_ps, _mm_mul_ps, _mm_div_ps);
    lane_ops!(
        F8,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps,
        _mm256_div_ps
    );
    lane_ops!(
        F16,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps,
        _mm512_div_ps
    );
    #[rustfmt::skip]
    x86_lanes!(sse F4, __m128, f32, 4, true, narrow, f32::from_bits(u32::MAX),
        _mm_set1_ps, _mm_loadu_ps, _mm_storeu_ps, _mm_sqrt_ps, _mm_max_ps, _mm_min_ps,
        _mm_cmpunord_ps, _mm_cmpgt_ps, _mm_cmplt_ps, _mm_cmple_ps, _mm_and_ps, _mm_andnot_ps,
        _mm_or_ps, _mm_movemask_ps);
    #[rustfmt::skip]
    x86_lanes!(avx F8, __m256, f32, 8, true, narrow, f32::from_bits(u32::MAX),
        _mm256_set1_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_sqrt_ps, _mm256_max_ps,
        _mm256_min_ps, _mm256_cmp_ps, _mm256_blendv_ps, _mm256_movemask_ps);
    #[rustfmt::skip]
    x86_lanes!(avx512 F16, __m512, f32, 16, true, narrow, __mmask16, u16,
        _mm512_set1_ps, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_sqrt_ps, _mm512_max_ps,
        _mm512_min_ps, _mm512_cmp_ps_mask, _mm512_mask_blend_ps);
}
#[cfg(target_arch = "x86_64")]
pub use x86::{F16, F4, F8};

#[cfg(not(target_arch = "x86_64"))]
mod portable {
    use super::{narrow, Lanes};
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

    /// Four f32 lanes as a plain array (the compiler's own vectoriser; NEON on aarch64).
    #[derive(Debug, Clone, Copy)]
    pub struct F4([f32; 4]);

    #[inline(always)]
    fn zip(a: [f32; 4], b: [f32; 4], f: impl Fn(f32, f32) -> f32) -> [f32; 4] {
        std::array::from_fn(|k| f(a[k], b[k]))
    }
    lane_ops!(
        F4,
        |a, b| zip(a, b, |x, y| x + y),
        |a, b| zip(a, b, |x, y| x - y),
        |a, b| zip(a, b, |x, y| x * y),
        |a, b| zip(a, b, |x, y| x / y)
    );

    impl Lanes for F4 {
        const N: usize = 4;
        const NARROW: bool = true;
        #[inline(always)]
        fn round(x: f64) -> f64 {
            f64::from(narrow(x))
        }
        type Mask = [bool; 4];
        const ZERO: Self = F4([0.0; 4]);
        const ONE: Self = F4([1.0; 4]);
        fn splat(x: f64) -> Self {
            F4([narrow(x); 4])
        }
        fn from_fn(f: impl FnMut(usize) -> f64) -> Self {
            F4(super::narrow_all(f))
        }
        fn lane(self, k: usize) -> f64 {
            f64::from(self.0[k])
        }
        fn sqrt(self) -> Self {
            F4(self.0.map(f32::sqrt))
        }
        fn max(self, o: Self) -> Self {
            F4(zip(
                self.0,
                o.0,
                |a, b| if b.is_nan() || a > b { a } else { b },
            ))
        }
        fn min(self, o: Self) -> Self {
            F4(zip(
                self.0,
                o.0,
                |a, b| if b.is_nan() || a < b { a } else { b },
            ))
        }
        fn gt(self, o: Self) -> [bool; 4] {
            std::array::from_fn(|k| self.0[k] > o.0[k])
        }
        fn lt(self, o: Self) -> [bool; 4] {
            std::array::from_fn(|k| self.0[k] < o.0[k])
        }
        fn le(self, o: Self) -> [bool; 4] {
            std::array::from_fn(|k| self.0[k] <= o.0[k])
        }
        fn blend(m: [bool; 4], t: Self, f: Self) -> Self {
            F4(std::array::from_fn(|k| if m[k] { t.0[k] } else { f.0[k] }))
        }
        fn any(m: [bool; 4]) -> bool {
            m.iter().any(|&x| x)
        }
        fn mask_from(f: impl FnMut(usize) -> bool) -> [bool; 4] {
            std::array::from_fn(f)
        }
    }
}
#[cfg(not(target_arch = "x86_64"))]
pub use portable::F4;
