//! SIMD lanes and the run-time choice of kernel.
//!
//! The hot path (the integrate stage: controller + RK4 over the substeps) is written once,
//! generic over [`Lanes`], a vector of `N` numbers with the operators eq. 19–22 need, read and
//! written as f64. Each implementation is one register of explicit `std::arch` intrinsics:
//! [`X2`] (SSE2, part of baseline x86-64), [`X4`] (AVX2, `__m256d`) and [`X8`] (AVX-512F,
//! `__m512d`) of f64, and their f32 counterparts with twice the lanes, [`F4`], [`F8`], [`F16`]
//! ([`single`], `sim.precision = "f32"`, the default). The library is built for baseline
//! x86-64; [`level`] picks the widest level the CPU has (or the one `UAV_ENV_SIMD` names) once
//! per process, and [`dispatch!`] enters the kernel of the env's [`Precision`] through a
//! `#[target_feature]` function of that level, into which every lane operation is inlined.
//!
//! Results do not depend on the level: every operation is an IEEE add, sub, mul, div, sqrt,
//! compare or select, correctly rounded at every width; nothing here fuses a multiply and an
//! add (no `fma` target feature is enabled, and Rust never contracts `a * b + c` by itself).
//! Lanes never mix, so a drone's result does not depend on its pack-mates either.
//! `tests/test_simd.py` compares the digests of every level.
//!
//! On aarch64 `X2` is one NEON register (`float64x2_t`) and the only level; on other
//! architectures a plain two-element array. `F4` is a plain four-element array on both.

use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};
use std::sync::OnceLock;

/// A vector of [`Lanes::N`] f64, one drone per lane. The semantics follow the `wide` crate
/// the core used before (so the results stayed bit for bit): `-x` is `0 − x`, `max`/`min`
/// return `self` where `o` is NaN, and a mask selects per lane.
pub trait Lanes:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
{
    /// Lanes per vector.
    const N: usize;
    /// Whether the lanes are narrower than the f64 state they integrate (the f32 lanes): the
    /// kernel then carries each state component as a compensated pair (`dynamics::Pack`).
    const NARROW: bool = false;
    /// `x` rounded to the lanes' precision and back: what `splat(x).lane(0)` reads.
    #[inline(always)]
    fn round(x: f64) -> f64 {
        x
    }
    /// A per-lane boolean.
    type Mask: Copy;
    const ZERO: Self;
    const ONE: Self;
    fn splat(x: f64) -> Self;
    /// Lane k holds `f(k)`.
    fn from_fn(f: impl FnMut(usize) -> f64) -> Self;
    /// The value of lane k (k < N).
    fn lane(self, k: usize) -> f64;
    /// Every lane's value (the first N; the rest zero): one store for a whole pack's lanes,
    /// where N calls of [`Lanes::lane`] may store the vector N times.
    #[inline(always)]
    fn lanes(self) -> [f64; MAX_LANES] {
        let mut a = [0.0; MAX_LANES];
        for (k, x) in a.iter_mut().enumerate().take(Self::N) {
            *x = self.lane(k);
        }
        a
    }
    /// Lane k holds `row[k]` (k < N): [`Lanes::from_fn`] on a contiguous row, which converts in
    /// a few vector instructions.
    #[inline(always)]
    fn from_row(row: &[f64; MAX_LANES]) -> Self {
        Self::from_fn(|k| row[k])
    }
    #[must_use]
    fn sqrt(self) -> Self;
    /// Lane-wise maximum; where `o` is NaN, `self`; where `self` is NaN, `o`; of two equal
    /// values (±0), `o`.
    #[must_use]
    fn max(self, o: Self) -> Self;
    /// Lane-wise minimum with the NaN rule of [`Lanes::max`].
    #[must_use]
    fn min(self, o: Self) -> Self;
    fn gt(self, o: Self) -> Self::Mask;
    fn lt(self, o: Self) -> Self::Mask;
    fn le(self, o: Self) -> Self::Mask;
    /// `t` where `m` is set, `f` elsewhere.
    fn blend(m: Self::Mask, t: Self, f: Self) -> Self;
    fn any(m: Self::Mask) -> bool;
    fn mask_from(f: impl FnMut(usize) -> bool) -> Self::Mask;
}

/// The most lanes of any level and precision (16 f32 on AVX-512): the size of the kernel's
/// per-lane scratch arrays.
pub const MAX_LANES: usize = 16;

/// `[f(0), …, f(M − 1)]`: `std::array::from_fn` for lane vectors in kernel code, where
/// everything must inline into the level's `#[target_feature]` function (the standard one is
/// not always inlined, and a lane operation outside that function is a call per operation).
#[inline(always)]
pub fn array<V: Lanes, const M: usize>(mut f: impl FnMut(usize) -> V) -> [V; M] {
    let mut a = [V::ZERO; M];
    for (i, x) in a.iter_mut().enumerate() {
        *x = f(i);
    }
    a
}

/// The kernel levels, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// SSE2 on x86-64 (every x86-64 CPU), NEON on aarch64; the portable array elsewhere.
    Baseline,
    /// AVX2: four lanes per `__m256d`.
    Avx2,
    /// AVX-512F: eight lanes per `__m512d`.
    Avx512,
}

impl Level {
    pub const ALL: [Level; 3] = [Level::Baseline, Level::Avx2, Level::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }

    /// Lanes per vector at this level.
    pub fn lanes(self) -> usize {
        match self {
            Level::Baseline => 2,
            Level::Avx2 => 4,
            Level::Avx512 => 8,
        }
    }

    /// Whether this CPU can run the level.
    pub fn available(self) -> bool {
        match self {
            Level::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => std::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest level this CPU runs.
    pub fn detect() -> Level {
        Level::ALL
            .into_iter()
            .rev()
            .find(|l| l.available())
            .unwrap_or(Level::Baseline)
    }

    /// The level `UAV_ENV_SIMD` names (`baseline`, `avx2`, `avx512`), else the widest; an
    /// unknown name or a level this CPU lacks is an error that says so.
    pub fn from_env() -> Result<Level, String> {
        match std::env::var("UAV_ENV_SIMD") {
            Ok(v) if !v.trim().is_empty() => {
                let name = v.trim().to_ascii_lowercase();
                let l = Level::ALL
                    .into_iter()
                    .find(|l| l.name() == name)
                    .ok_or_else(|| {
                        format!(
                            "UAV_ENV_SIMD={v:?} is not a SIMD level; use one of baseline, avx2, \
                             avx512"
                        )
                    })?;
                if l.available() {
                    Ok(l)
                } else {
                    Err(format!(
                        "UAV_ENV_SIMD={v:?}: this CPU cannot run the {} kernel (it runs: {})",
                        l.name(),
                        Level::ALL
                            .into_iter()
                            .filter(|l| l.available())
                            .map(Level::name)
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                }
            }
            _ => Ok(Level::detect()),
        }
    }
}

/// The level the hot path runs at, fixed at the first call of the process: `UAV_ENV_SIMD`'s if
/// set and valid, else the widest the CPU has. (The Python module checks the variable at
/// import and fails there on a bad value; here a bad value falls back to the widest level.)
pub fn level() -> Level {
    static LEVEL: OnceLock<Level> = OnceLock::new();
    *LEVEL.get_or_init(|| Level::from_env().unwrap_or_else(|_| Level::detect()))
}

/// The arithmetic of the integrate kernel (`sim.precision`): f32 lanes (the default, with
/// twice the drones per register, [`single`]) or f64 lanes. Either is bit for bit the same at
/// every level. The state between steps, the planners, observations' inputs and metrics stay
/// f64 whatever the precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    F64,
    #[default]
    F32,
}

impl Precision {
    /// The precision of a stored configuration that names none: it was written before the
    /// field existed, when the kernel was f64 only (so old snapshots and replays stay exact).
    pub fn legacy() -> Self {
        Precision::F64
    }

    /// Lanes per vector of this precision at `level`.
    pub fn lanes(self, level: Level) -> usize {
        match self {
            Precision::F64 => level.lanes(),
            Precision::F32 => 2 * level.lanes(),
        }
    }
}

/// Call the generic kernel `$f::<V>($args)` with the lane type of the [`level`] and the
/// [`Precision`] `$p`, inside a function compiled for that level's instruction set (so that
/// every `#[inline(always)]` lane operation becomes one instruction). `$f` must be
/// `#[inline(always)]` down to the lane operations.
#[macro_export]
macro_rules! dispatch {
    ($p:expr; $f:ident ( $($a:ident : $t:ty),* $(,)? ) $(-> $r:ty)?) => {{
        use $crate::simd::Precision;
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2")]
            fn avx2($($a: $t),*) $(-> $r)? {
                $f::<$crate::simd::X4>($($a),*)
            }
            #[target_feature(enable = "avx512f")]
            fn avx512($($a: $t),*) $(-> $r)? {
                $f::<$crate::simd::X8>($($a),*)
            }
            #[target_feature(enable = "avx2")]
            fn avx2_f32($($a: $t),*) $(-> $r)? {
                $f::<$crate::simd::F8>($($a),*)
            }
            #[target_feature(enable = "avx512f")]
            fn avx512_f32($($a: $t),*) $(-> $r)? {
                $f::<$crate::simd::F16>($($a),*)
            }
            match ($crate::simd::level(), $p) {
                // SAFETY: `level()` returns a level only where the CPU has its features.
                ($crate::simd::Level::Avx512, Precision::F64) => unsafe { avx512($($a),*) },
                ($crate::simd::Level::Avx2, Precision::F64) => unsafe { avx2($($a),*) },
                ($crate::simd::Level::Baseline, Precision::F64) => $f::<$crate::simd::X2>($($a),*),
                ($crate::simd::Level::Avx512, Precision::F32) => unsafe { avx512_f32($($a),*) },
                ($crate::simd::Level::Avx2, Precision::F32) => unsafe { avx2_f32($($a),*) },
                ($crate::simd::Level::Baseline, Precision::F32) => $f::<$crate::simd::F4>($($a),*),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            match $p {
                Precision::F64 => $f::<$crate::simd::X2>($($a),*),
                Precision::F32 => $f::<$crate::simd::F4>($($a),*),
            }
        }
    }};
}
pub use dispatch;

/// The arithmetic operator traits of a lane type from its four binary operations (intrinsics,
/// or closures over arrays); `-x` is `0 − x`. Shared by every lane type of both precisions.
macro_rules! lane_ops {
    ($t:ident, $add:expr, $sub:expr, $mul:expr, $div:expr) => {
        lane_ops!(@op $t, Add, add, AddAssign, add_assign, $add);
        lane_ops!(@op $t, Sub, sub, SubAssign, sub_assign, $sub);
        lane_ops!(@op $t, Mul, mul, MulAssign, mul_assign, $mul);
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
    };
    // One binary operator and its assigning form.
    (@op $t:ident, $tr:ident, $m:ident, $tra:ident, $ma:ident, $f:expr) => {
        impl $tr for $t {
            type Output = Self;
            #[inline(always)]
            fn $m(self, o: Self) -> Self {
                #[allow(unused_unsafe)]
                unsafe {
                    $t($f(self.0, o.0))
                }
            }
        }
        impl $tra for $t {
            #[inline(always)]
            fn $ma(&mut self, o: Self) {
                *self = $tr::$m(*self, o);
            }
        }
    };
}

/// [`Lanes`] for one x86 register type, f64 or f32, from its intrinsics. The three families
/// differ only in how they compare and select: SSE2 (`sse`: compare intrinsics, and/andnot/or
/// select), AVX (`avx`: `cmp::<IMM>`, `blendv`) and AVX-512 (`avx512`: compares into a
/// k-mask, `mask_blend`). `$to` converts an f64 to the element (the identity or rounding to
/// f32), `$ones` is an all-ones element (a set mask lane). Every operation is one IEEE
/// instruction; `max`/`min` return `self` where `o` is NaN (x86's maxpd/minpd rule with the
/// operands swapped).
#[cfg(target_arch = "x86_64")]
macro_rules! x86_lanes {
    (@common $t:ident, $reg:ty, $e:ty, $n:literal, $narrow:literal, $to:path,
     $set1:ident, $loadu:ident, $storeu:ident, $sqrt:ident) => {
        const N: usize = $n;
        const NARROW: bool = $narrow;
        const ZERO: Self = $t(unsafe { std::mem::transmute::<[$e; $n], $reg>([0.0; $n]) });
        const ONE: Self = $t(unsafe { std::mem::transmute::<[$e; $n], $reg>([1.0; $n]) });
        #[inline(always)]
        #[allow(clippy::useless_conversion)]
        fn round(x: f64) -> f64 {
            f64::from($to(x))
        }
        #[inline(always)]
        fn splat(x: f64) -> Self {
            unsafe { $t($set1($to(x))) }
        }
        #[inline(always)]
        fn from_fn(mut f: impl FnMut(usize) -> f64) -> Self {
            // A plain loop: `std::array::from_fn` is not always inlined into the kernel.
            let mut a = [<$e>::default(); $n];
            for (k, x) in a.iter_mut().enumerate() {
                *x = $to(f(k));
            }
            unsafe { $t($loadu(a.as_ptr())) }
        }
        #[inline(always)]
        #[allow(clippy::useless_conversion)]
        fn lane(self, k: usize) -> f64 {
            let mut a = [<$e>::default(); $n];
            unsafe { $storeu(a.as_mut_ptr(), self.0) };
            f64::from(a[k])
        }
        #[inline(always)]
        #[allow(clippy::useless_conversion)]
        fn lanes(self) -> [f64; $crate::simd::MAX_LANES] {
            let mut a = [<$e>::default(); $n];
            unsafe { $storeu(a.as_mut_ptr(), self.0) };
            let mut out = [0.0; $crate::simd::MAX_LANES];
            for (o, x) in out.iter_mut().zip(a) {
                *o = f64::from(x);
            }
            out
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            unsafe { $t($sqrt(self.0)) }
        }
    };
    (@vector_mask_from $e:ty, $n:literal, $ones:expr, $loadu:ident) => {
        #[inline(always)]
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> Self::Mask {
            let mut a = [<$e>::default(); $n];
            for (k, x) in a.iter_mut().enumerate() {
                if f(k) {
                    *x = $ones;
                }
            }
            unsafe { $loadu(a.as_ptr()) }
        }
    };
    // AVX and AVX-512 compare with one intrinsic and a predicate immediate, into a vector mask
    // (AVX) or a k-mask (AVX-512): `$m` is the mask type.
    (@cmp $t:ident, $m:ty, $max:ident, $min:ident, $cmp:ident) => {
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe {
                let nan = $cmp::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, $t($max(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe {
                let nan = $cmp::<_CMP_UNORD_Q>(o.0, o.0);
                Self::blend(nan, self, $t($min(self.0, o.0)))
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> $m {
            unsafe { $cmp::<_CMP_GT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn lt(self, o: Self) -> $m {
            unsafe { $cmp::<_CMP_LT_OQ>(self.0, o.0) }
        }
        #[inline(always)]
        fn le(self, o: Self) -> $m {
            unsafe { $cmp::<_CMP_LE_OQ>(self.0, o.0) }
        }
    };
    (sse $t:ident, $reg:ty, $e:ty, $n:literal, $narrow:literal, $to:path, $ones:expr,
     $set1:ident, $loadu:ident, $storeu:ident, $sqrt:ident, $max:ident, $min:ident,
     $unord:ident, $gt:ident, $lt:ident, $le:ident, $and:ident, $andnot:ident, $or:ident,
     $movemask:ident) => {
        impl Lanes for $t {
            type Mask = $reg;
            x86_lanes!(@common $t, $reg, $e, $n, $narrow, $to, $set1, $loadu, $storeu, $sqrt);
            x86_lanes!(@vector_mask_from $e, $n, $ones, $loadu);
            #[inline(always)]
            fn max(self, o: Self) -> Self {
                unsafe { Self::blend($unord(o.0, o.0), self, $t($max(self.0, o.0))) }
            }
            #[inline(always)]
            fn min(self, o: Self) -> Self {
                unsafe { Self::blend($unord(o.0, o.0), self, $t($min(self.0, o.0))) }
            }
            #[inline(always)]
            fn gt(self, o: Self) -> $reg {
                unsafe { $gt(self.0, o.0) }
            }
            #[inline(always)]
            fn lt(self, o: Self) -> $reg {
                unsafe { $lt(self.0, o.0) }
            }
            #[inline(always)]
            fn le(self, o: Self) -> $reg {
                unsafe { $le(self.0, o.0) }
            }
            #[inline(always)]
            fn blend(m: $reg, t: Self, f: Self) -> Self {
                // SSE has no blendv: (m ∧ t) ∨ (¬m ∧ f), per lane for a 0/all-ones mask.
                unsafe { $t($or($and(m, t.0), $andnot(m, f.0))) }
            }
            #[inline(always)]
            fn any(m: $reg) -> bool {
                unsafe { $movemask(m) != 0 }
            }
        }
    };
    (avx $t:ident, $reg:ty, $e:ty, $n:literal, $narrow:literal, $to:path, $ones:expr,
     $set1:ident, $loadu:ident, $storeu:ident, $sqrt:ident, $max:ident, $min:ident,
     $cmp:ident, $blendv:ident, $movemask:ident) => {
        impl Lanes for $t {
            type Mask = $reg;
            x86_lanes!(@common $t, $reg, $e, $n, $narrow, $to, $set1, $loadu, $storeu, $sqrt);
            x86_lanes!(@vector_mask_from $e, $n, $ones, $loadu);
            x86_lanes!(@cmp $t, $reg, $max, $min, $cmp);
            #[inline(always)]
            fn blend(m: $reg, t: Self, f: Self) -> Self {
                unsafe { $t($blendv(f.0, t.0, m)) }
            }
            #[inline(always)]
            fn any(m: $reg) -> bool {
                unsafe { $movemask(m) != 0 }
            }
        }
    };
    (avx512 $t:ident, $reg:ty, $e:ty, $n:literal, $narrow:literal, $to:path, $mask:ty,
     $bits:ty, $set1:ident, $loadu:ident, $storeu:ident, $sqrt:ident, $max:ident,
     $min:ident, $cmp:ident, $mblend:ident) => {
        impl Lanes for $t {
            type Mask = $mask;
            x86_lanes!(@common $t, $reg, $e, $n, $narrow, $to, $set1, $loadu, $storeu, $sqrt);
            x86_lanes!(@cmp $t, $mask, $max, $min, $cmp);
            #[inline(always)]
            fn blend(m: $mask, t: Self, f: Self) -> Self {
                // mask_blend(k, a, b) takes b where k is set.
                unsafe { $t($mblend(m, f.0, t.0)) }
            }
            #[inline(always)]
            fn any(m: $mask) -> bool {
                m != 0
            }
            #[inline(always)]
            fn mask_from(mut f: impl FnMut(usize) -> bool) -> $mask {
                (0..$n).fold(0, |m, k| m | (<$bits>::from(f(k)) << k))
            }
        }
    };
}

pub mod single;
pub use single::*;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Lanes;
    use std::arch::x86_64::*;
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

    /// Two lanes in one SSE2 register (baseline x86-64).
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct X2(__m128d);
    /// Four lanes in one AVX register; only built inside AVX2 code (see [`crate::dispatch`]).
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct X4(__m256d);
    /// Eight lanes in one AVX-512 register; only built inside AVX-512F code.
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct X8(__m512d);

    // SAFETY (every `unsafe` below): X2 needs SSE2, which every x86-64 CPU has; X4 and X8
    // values are only made by kernels that `dispatch!` entered through a function compiled
    // for AVX2 or AVX-512F after the CPU was found to have it, and the operations are
    // `#[inline(always)]` into those functions.
    /// f64 lanes take f64 as they are.
    #[inline(always)]
    fn wide(x: f64) -> f64 {
        x
    }

    lane_ops!(X2, _mm_add_pd, _mm_sub_pd, _mm_mul_pd, _mm_div_pd);
    lane_ops!(
        X4,
        _mm256_add_pd,
        _mm256_sub_pd,
        _mm256_mul_pd,
        _mm256_div_pd
    );
    lane_ops!(
        X8,
        _mm512_add_pd,
        _mm512_sub_pd,
        _mm512_mul_pd,
        _mm512_div_pd
    );
    #[rustfmt::skip]
    x86_lanes!(sse X2, __m128d, f64, 2, false, wide, f64::from_bits(u64::MAX),
        _mm_set1_pd, _mm_loadu_pd, _mm_storeu_pd, _mm_sqrt_pd, _mm_max_pd, _mm_min_pd,
        _mm_cmpunord_pd, _mm_cmpgt_pd, _mm_cmplt_pd, _mm_cmple_pd, _mm_and_pd, _mm_andnot_pd,
        _mm_or_pd, _mm_movemask_pd);
    #[rustfmt::skip]
    x86_lanes!(avx X4, __m256d, f64, 4, false, wide, f64::from_bits(u64::MAX),
        _mm256_set1_pd, _mm256_loadu_pd, _mm256_storeu_pd, _mm256_sqrt_pd, _mm256_max_pd,
        _mm256_min_pd, _mm256_cmp_pd, _mm256_blendv_pd, _mm256_movemask_pd);
    #[rustfmt::skip]
    x86_lanes!(avx512 X8, __m512d, f64, 8, false, wide, __mmask8, u8,
        _mm512_set1_pd, _mm512_loadu_pd, _mm512_storeu_pd, _mm512_sqrt_pd, _mm512_max_pd,
        _mm512_min_pd, _mm512_cmp_pd_mask, _mm512_mask_blend_pd);
}
#[cfg(target_arch = "x86_64")]
pub use x86::{X2, X4, X8};

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::Lanes;
    use std::arch::aarch64::*;
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

    // SAFETY (every `unsafe` below but the loads and stores, which say why): NEON is part of
    // every aarch64 CPU and enabled for the target by default.

    /// Two lanes in one NEON register (NEON is part of every aarch64 CPU, so no run-time
    /// choice is needed). The operations are IEEE adds, multiplies, divisions and square
    /// roots per lane, as on x86-64: the results are bit for bit those of every x86 level.
    #[derive(Debug, Clone, Copy)]
    #[repr(transparent)]
    pub struct X2(float64x2_t);

    macro_rules! op {
        ($tr:ident, $f:ident, $tra:ident, $fa:ident, $intr:ident) => {
            impl $tr for X2 {
                type Output = Self;
                #[inline(always)]
                fn $f(self, o: Self) -> Self {
                    X2(unsafe { $intr(self.0, o.0) })
                }
            }
            impl $tra for X2 {
                #[inline(always)]
                fn $fa(&mut self, o: Self) {
                    *self = X2(unsafe { $intr(self.0, o.0) });
                }
            }
        };
    }
    op!(Add, add, AddAssign, add_assign, vaddq_f64);
    op!(Sub, sub, SubAssign, sub_assign, vsubq_f64);
    op!(Mul, mul, MulAssign, mul_assign, vmulq_f64);
    impl Div for X2 {
        type Output = Self;
        #[inline(always)]
        fn div(self, o: Self) -> Self {
            X2(unsafe { vdivq_f64(self.0, o.0) })
        }
    }
    impl Neg for X2 {
        type Output = Self;
        #[inline(always)]
        fn neg(self) -> Self {
            X2::ZERO - self
        }
    }

    impl Lanes for X2 {
        const N: usize = 2;
        type Mask = uint64x2_t;
        // SAFETY: float64x2_t is two f64 in lane order.
        const ZERO: Self = X2(unsafe { std::mem::transmute::<[f64; 2], float64x2_t>([0.0; 2]) });
        const ONE: Self = X2(unsafe { std::mem::transmute::<[f64; 2], float64x2_t>([1.0; 2]) });
        #[inline(always)]
        fn splat(x: f64) -> Self {
            X2(unsafe { vdupq_n_f64(x) })
        }
        #[inline(always)]
        fn from_fn(mut f: impl FnMut(usize) -> f64) -> Self {
            let a = [f(0), f(1)];
            // SAFETY: two in-bounds f64.
            X2(unsafe { vld1q_f64(a.as_ptr()) })
        }
        #[inline(always)]
        fn lane(self, k: usize) -> f64 {
            let mut a = [0.0; 2];
            // SAFETY: two in-bounds f64.
            unsafe { vst1q_f64(a.as_mut_ptr(), self.0) };
            a[k]
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            X2(unsafe { vsqrtq_f64(self.0) })
        }
        // x86's maxpd/minpd rule, which the other levels keep: `self` where `o` is NaN,
        // else `self` if it is strictly greater (smaller), else `o` (NEON's fmax would
        // propagate a NaN and order ±0).
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe {
                let pick = vbslq_f64(vcgtq_f64(self.0, o.0), self.0, o.0);
                X2(vbslq_f64(vceqq_f64(o.0, o.0), pick, self.0))
            }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe {
                let pick = vbslq_f64(vcltq_f64(self.0, o.0), self.0, o.0);
                X2(vbslq_f64(vceqq_f64(o.0, o.0), pick, self.0))
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> uint64x2_t {
            unsafe { vcgtq_f64(self.0, o.0) }
        }
        #[inline(always)]
        fn lt(self, o: Self) -> uint64x2_t {
            unsafe { vcltq_f64(self.0, o.0) }
        }
        #[inline(always)]
        fn le(self, o: Self) -> uint64x2_t {
            unsafe { vcleq_f64(self.0, o.0) }
        }
        #[inline(always)]
        fn blend(m: uint64x2_t, t: Self, f: Self) -> Self {
            X2(unsafe { vbslq_f64(m, t.0, f.0) })
        }
        #[inline(always)]
        fn any(m: uint64x2_t) -> bool {
            unsafe { vmaxvq_u32(vreinterpretq_u32_u64(m)) != 0 }
        }
        #[inline(always)]
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> uint64x2_t {
            let b = |x: bool| if x { u64::MAX } else { 0 };
            let a = [b(f(0)), b(f(1))];
            // SAFETY: two in-bounds u64.
            unsafe { vld1q_u64(a.as_ptr()) }
        }
    }
}
#[cfg(target_arch = "aarch64")]
pub use neon::X2;

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
mod portable {
    use super::Lanes;
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

    /// Two lanes as a plain array (the compiler's own vectoriser).
    #[derive(Debug, Clone, Copy)]
    pub struct X2([f64; 2]);

    macro_rules! op {
        ($tr:ident, $f:ident, $tra:ident, $fa:ident, $op:tt) => {
            impl $tr for X2 {
                type Output = Self;
                #[inline(always)]
                fn $f(self, o: Self) -> Self {
                    X2([self.0[0] $op o.0[0], self.0[1] $op o.0[1]])
                }
            }
            impl $tra for X2 {
                #[inline(always)]
                fn $fa(&mut self, o: Self) {
                    *self = *self $op o;
                }
            }
        };
    }
    op!(Add, add, AddAssign, add_assign, +);
    op!(Sub, sub, SubAssign, sub_assign, -);
    op!(Mul, mul, MulAssign, mul_assign, *);
    impl Div for X2 {
        type Output = Self;
        #[inline(always)]
        fn div(self, o: Self) -> Self {
            X2([self.0[0] / o.0[0], self.0[1] / o.0[1]])
        }
    }
    impl Neg for X2 {
        type Output = Self;
        #[inline(always)]
        fn neg(self) -> Self {
            X2::ZERO - self
        }
    }

    #[inline(always)]
    fn zip(a: X2, b: X2, f: impl Fn(f64, f64) -> f64) -> X2 {
        X2([f(a.0[0], b.0[0]), f(a.0[1], b.0[1])])
    }

    impl Lanes for X2 {
        const N: usize = 2;
        type Mask = [bool; 2];
        const ZERO: Self = X2([0.0; 2]);
        const ONE: Self = X2([1.0; 2]);
        fn splat(x: f64) -> Self {
            X2([x; 2])
        }
        fn from_fn(mut f: impl FnMut(usize) -> f64) -> Self {
            X2([f(0), f(1)])
        }
        fn lane(self, k: usize) -> f64 {
            self.0[k]
        }
        fn sqrt(self) -> Self {
            X2([self.0[0].sqrt(), self.0[1].sqrt()])
        }
        fn max(self, o: Self) -> Self {
            zip(self, o, |a, b| if b.is_nan() || a > b { a } else { b })
        }
        fn min(self, o: Self) -> Self {
            zip(self, o, |a, b| if b.is_nan() || a < b { a } else { b })
        }
        fn gt(self, o: Self) -> [bool; 2] {
            [self.0[0] > o.0[0], self.0[1] > o.0[1]]
        }
        fn lt(self, o: Self) -> [bool; 2] {
            [self.0[0] < o.0[0], self.0[1] < o.0[1]]
        }
        fn le(self, o: Self) -> [bool; 2] {
            [self.0[0] <= o.0[0], self.0[1] <= o.0[1]]
        }
        fn blend(m: [bool; 2], t: Self, f: Self) -> Self {
            X2([
                if m[0] { t.0[0] } else { f.0[0] },
                if m[1] { t.0[1] } else { f.0[1] },
            ])
        }
        fn any(m: [bool; 2]) -> bool {
            m[0] || m[1]
        }
        fn mask_from(mut f: impl FnMut(usize) -> bool) -> [bool; 2] {
            [f(0), f(1)]
        }
    }
}
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
pub use portable::X2;

#[cfg(test)]
mod tests {
    use super::*;

    /// The lane operations of one level against f64 arithmetic, the NaN and ±0 rules
    /// included.
    #[inline(always)]
    fn check<V: Lanes>() {
        // Lanes of the lane type's precision: `V::round` is the identity for f64 lanes and
        // rounds to f32 for the narrow ones. f64 has more than 2·24 + 2 bits, so an f64
        // operation on two f32 values rounded to f32 is the f32 operation (double rounding is
        // innocuous for + − × ÷ √): `want` is exact at either precision.
        let a = [
            1.5,
            -0.0,
            f64::NAN,
            3.0,
            0.0,
            -2.0,
            7.0,
            1e-300,
            0.1,
            1e30,
            -3.3,
            1e-40,
            2.0,
            5.5,
            -1e-3,
            1.0 / 3.0,
        ]
        .map(V::round);
        let b = [
            0.5,
            0.0,
            1.0,
            f64::NAN,
            -0.0,
            -2.0,
            -7.0,
            1e300,
            0.2,
            1e10,
            3.3,
            1e-40,
            -2.0,
            0.7,
            7e-4,
            3.0,
        ]
        .map(V::round);
        let n = V::N;
        let va = V::from_fn(|k| a[k]);
        let vb = V::from_fn(|k| b[k]);
        // Bits, but any NaN as one value (a NaN's payload is not part of the result).
        let key = |x: f64| if x.is_nan() { u64::MAX } else { x.to_bits() };
        let bits = |v: V| -> Vec<u64> { (0..n).map(|k| key(v.lane(k))).collect() };
        let want = |f: &dyn Fn(f64, f64) -> f64| -> Vec<u64> {
            (0..n).map(|k| key(V::round(f(a[k], b[k])))).collect()
        };
        assert_eq!(bits(va + vb), want(&|x, y| x + y));
        assert_eq!(bits(va - vb), want(&|x, y| x - y));
        assert_eq!(bits(va * vb), want(&|x, y| x * y));
        assert_eq!(bits(va / vb), want(&|x, y| x / y));
        assert_eq!(bits(-va), want(&|x, _| 0.0 - x));
        assert_eq!(bits(va.sqrt()), want(&|x, _| x.sqrt()));
        let max = |x: f64, y: f64| if y.is_nan() || x > y { x } else { y };
        let min = |x: f64, y: f64| if y.is_nan() || x < y { x } else { y };
        assert_eq!(bits(va.max(vb)), want(&max));
        assert_eq!(bits(va.min(vb)), want(&min));
        let sel = |m: V::Mask| bits(V::blend(m, V::ONE, V::ZERO));
        let as_bits = |f: &dyn Fn(f64, f64) -> bool| -> Vec<u64> {
            (0..n)
                .map(|k| if f(a[k], b[k]) { 1.0f64 } else { 0.0 }.to_bits())
                .collect()
        };
        assert_eq!(sel(va.gt(vb)), as_bits(&|x, y| x > y));
        assert_eq!(sel(va.lt(vb)), as_bits(&|x, y| x < y));
        assert_eq!(sel(va.le(vb)), as_bits(&|x, y| x <= y));
        assert_eq!(sel(V::mask_from(|k| k % 3 == 1)), as_bits_k(n));
        assert!(V::any(V::mask_from(|k| k == n - 1)));
        assert!(!V::any(V::mask_from(|_| false)));
        fn as_bits_k(n: usize) -> Vec<u64> {
            (0..n)
                .map(|k| if k % 3 == 1 { 1.0f64 } else { 0.0 }.to_bits())
                .collect()
        }
    }

    fn run_check<V: Lanes>() {
        check::<V>();
    }

    #[test]
    fn every_available_level_computes_like_scalar_arithmetic() {
        for l in Level::ALL.into_iter().filter(|l| l.available()) {
            match l {
                Level::Baseline => {
                    run_check::<X2>();
                    run_check::<F4>();
                }
                #[cfg(target_arch = "x86_64")]
                Level::Avx2 => {
                    #[target_feature(enable = "avx2")]
                    fn go() {
                        check::<X4>();
                        check::<F8>();
                    }
                    // SAFETY: the level is available.
                    unsafe { go() }
                }
                #[cfg(target_arch = "x86_64")]
                Level::Avx512 => {
                    #[target_feature(enable = "avx512f")]
                    fn go() {
                        check::<X8>();
                        check::<F16>();
                    }
                    // SAFETY: the level is available.
                    unsafe { go() }
                }
                #[cfg(not(target_arch = "x86_64"))]
                _ => {}
            }
        }
    }

    #[test]
    fn the_widest_level_is_detected() {
        let l = Level::detect();
        assert!(l.available());
        assert!(Level::ALL.iter().all(|m| *m <= l || !m.available()));
        assert_eq!(l.lanes(), [2, 4, 8][l as usize]);
        assert_eq!(Precision::F32.lanes(l), 2 * l.lanes());
        assert_eq!(Precision::F32.lanes(Level::Avx512), MAX_LANES);
    }
}
