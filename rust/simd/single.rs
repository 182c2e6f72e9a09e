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
/// inlined into the level's `#[target_feature]` kernel (then it is a call per vector).
#[inline(always)]
fn narrow_all<const M: usize>(mut f: impl FnMut(usize) -> f64) -> [f32; M] {
    let mut a = [0.0f32; M];
    for (k, x) in a.iter_mut().enumerate() {
        *x = narrow(f(k));
    }
    a
}

/// The arithmetic operator traits of a lane type from its four binary intrinsics (or
/// closures over arrays); `-x` is `0 − x` as for the f64 lanes.
macro_rules! ops {
    ($t:ident, $add:expr, $sub:expr, $mul:expr, $div:expr) => {
        impl Add for $t {
            type Output = Self;
            #[inline(always)]
            fn add(self, o: Self) -> Self {
                #[allow(unused_unsafe)]
                unsafe {
                    $t($add(self.0, o.0))
                }
            }
        }
        impl Sub for $t {
            type Output = Self;
            #[inline(always)]
            fn sub(self, o: Self) -> Self {
                #[allow(unused_unsafe)]
                unsafe {
                    $t($sub(self.0, o.0))
                }
            }
        }
        impl Mul for $t {
            type Output = Self;
            #[inline(always)]
            fn mul(self, o: Self) -> Self {
                #[allow(unused_unsafe)]
                unsafe {
                    $t($mul(self.0, o.0))
                }
            }
        }
        impl Div for $t {
            type Output = Self;
            #[inline(always)]
            fn div(self, o: Self) -> Self {
                #[allow(unused_unsafe)]
                unsafe {
                    $t($div(self.0, o.0))
                }
            }
        }
        impl Neg for $t {
            type Output = Self;
            #[inline(always)]
            fn neg(self) -> Self {
                <$t as Lanes>::ZERO - self
            }
        }
        impl AddAssign for $t {
            #[inline(always)]
            fn add_assign(&mut self, o: Self) {
                *self = *self + o;
            }
        }
        impl SubAssign for $t {
            #[inline(always)]
            fn sub_assign(&mut self, o: Self) {
                *self = *self - o;
            }
        }
        impl MulAssign for $t {
            #[inline(always)]
            fn mul_assign(&mut self, o: Self) {
                *self = *self * o;
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{narrow, narrow_all, Lanes};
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
    ops!(F4, _mm_add_ps, _mm_sub_ps, _mm_mul_ps, _mm_div_ps);
    ops!(
        F8,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_mul_ps,
        _mm256_div_ps
    );
    ops!(
        F16,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_mul_ps,
        _mm512_div_ps
    );

    impl Lanes for F4 {
        const N: usize = 4;
        const NARROW: bool = true;
        #[inline(always)]
        fn round(x: f64) -> f64 {
            f64::from(narrow(x))
        }
        type Mask = __m128;
        const ZERO: Self = F4(unsafe { std::mem::transmute::<[f32; 4], __m128>([0.0; 4]) });
        const ONE: Self = F4(unsafe { std::mem::transmute::<[f32; 4], __m128>([1.0; 4]) });
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { F4(_mm_set1_ps(narrow(x))) }
        }
        #[inline(always)]
        fn from_fn(f: impl FnMut(usize) -> f64) -> Self {
            let a: [f32; 4] = narrow_all(f);
            unsafe { F4(_mm_loadu_ps(a.as_ptr())) }
        }
        #[inline(always)]
        fn lane(self, k: usize) -> f64 {
            let mut a = [0.0f32; 4];
            unsafe { _mm_storeu_ps(a.as_mut_ptr(), self.0) };
            f64::from(a[k])
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { F4(_mm_sqrt_ps(self.0)) }
        }
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe {
                let nan = _mm_cmpunord_ps(o.0, o.0);
                Self::blend(nan, self, F4(_mm_max_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe {
                let nan = _mm_cmpunord_ps(o.0, o.0);
                Self::blend(nan, self, F4(_mm_min_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> __m128 {
            unsafe { _mm_cmpgt_ps(self.0, o.0) }
        }
        #[inline(always)]
        fn lt(self, o: Self) -> __m128 {
            unsafe { _mm_cmplt_ps(self.0, o.0) }
        }
        #[inline(always)]
        fn le(self, o: Self) -> __m128 {
            unsafe { _mm_cmple_ps(self.0, o.0) }
        }
        #[inline(always)]
        fn blend(m: __m128, t: Self, f: Self) -> Self {
            // SSE has no blendv: (m ∧ t) ∨ (¬m ∧ f), per lane for a 0/all-ones mask.
            unsafe { F4(_mm_or_ps(_mm_and_ps(m, t.0), _mm_andnot_ps(m, f.0))) }
        }
        #[inline(always)]
        fn any(m: __m128) -> bool {
            unsafe { _mm_movemask_ps(m) != 0 }
        }
        #[inline(always)]
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> __m128 {
            let b = |x: bool| if x { f32::from_bits(u32::MAX) } else { 0.0 };
            let a = [b(f(0)), b(f(1)), b(f(2)), b(f(3))];
            unsafe { _mm_loadu_ps(a.as_ptr()) }
        }
    }

    impl Lanes for F8 {
        const N: usize = 8;
        const NARROW: bool = true;
        #[inline(always)]
        fn round(x: f64) -> f64 {
            f64::from(narrow(x))
        }
        type Mask = __m256;
        const ZERO: Self = F8(unsafe { std::mem::transmute::<[f32; 8], __m256>([0.0; 8]) });
        const ONE: Self = F8(unsafe { std::mem::transmute::<[f32; 8], __m256>([1.0; 8]) });
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { F8(_mm256_set1_ps(narrow(x))) }
        }
        #[inline(always)]
        fn from_fn(f: impl FnMut(usize) -> f64) -> Self {
            let a: [f32; 8] = narrow_all(f);
            unsafe { F8(_mm256_loadu_ps(a.as_ptr())) }
        }
        #[inline(always)]
        fn lane(self, k: usize) -> f64 {
            let mut a = [0.0f32; 8];
            unsafe { _mm256_storeu_ps(a.as_mut_ptr(), self.0) };
            f64::from(a[k])
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { F8(_mm256_sqrt_ps(self.0)) }
        }
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe {
                let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, F8(_mm256_max_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe {
                let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, F8(_mm256_min_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_GT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn lt(self, o: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_LT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn le(self, o: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_LE_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn blend(m: __m256, t: Self, f: Self) -> Self {
            unsafe { F8(_mm256_blendv_ps(f.0, t.0, m)) }
        }
        #[inline(always)]
        fn any(m: __m256) -> bool {
            unsafe { _mm256_movemask_ps(m) != 0 }
        }
        #[inline(always)]
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> __m256 {
            let b = |x: bool| if x { f32::from_bits(u32::MAX) } else { 0.0 };
            let mut a = [0.0f32; 8];
            for (k, x) in a.iter_mut().enumerate() {
                *x = b(f(k));
            }
            unsafe { _mm256_loadu_ps(a.as_ptr()) }
        }
    }

    impl Lanes for F16 {
        const N: usize = 16;
        const NARROW: bool = true;
        #[inline(always)]
        fn round(x: f64) -> f64 {
            f64::from(narrow(x))
        }
        type Mask = __mmask16;
        const ZERO: Self = F16(unsafe { std::mem::transmute::<[f32; 16], __m512>([0.0; 16]) });
        const ONE: Self = F16(unsafe { std::mem::transmute::<[f32; 16], __m512>([1.0; 16]) });
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { F16(_mm512_set1_ps(narrow(x))) }
        }
        #[inline(always)]
        fn from_fn(f: impl FnMut(usize) -> f64) -> Self {
            let a: [f32; 16] = narrow_all(f);
            unsafe { F16(_mm512_loadu_ps(a.as_ptr())) }
        }
        #[inline(always)]
        fn lane(self, k: usize) -> f64 {
            let mut a = [0.0f32; 16];
            unsafe { _mm512_storeu_ps(a.as_mut_ptr(), self.0) };
            f64::from(a[k])
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { F16(_mm512_sqrt_ps(self.0)) }
        }
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe {
                let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, F16(_mm512_max_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe {
                let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, F16(_mm512_min_ps(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> __mmask16 {
            unsafe { _mm512_cmp_ps_mask::<_CMP_GT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn lt(self, o: Self) -> __mmask16 {
            unsafe { _mm512_cmp_ps_mask::<_CMP_LT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn le(self, o: Self) -> __mmask16 {
            unsafe { _mm512_cmp_ps_mask::<_CMP_LE_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn blend(m: __mmask16, t: Self, f: Self) -> Self {
            // mask_blend(k, a, b) takes b where k is set.
            unsafe { F16(_mm512_mask_blend_ps(m, f.0, t.0)) }
        }
        #[inline(always)]
        fn any(m: __mmask16) -> bool {
            m != 0
        }
        #[inline(always)]
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> __mmask16 {
            (0..16).fold(0, |m, k| m | (u16::from(f(k)) << k))
        }
    }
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
    ops!(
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
