//! FastReg's SIMD layer. Each hot kernel is written once, generic over [`Simd`], and compiled for
//! every instruction set by [`dispatch!`]; the level it runs on is decided once per process
//! ([`active`]: the CPU's widest, or `FASTREG_SIMD` capped at it).
//!
//! | level | type | lanes | where |
//! |---|---|---|---|
//! | [`Level::Avx512`] | [`Avx512`] | 16 | x86-64 with AVX-512 F/DQ/VL/BW |
//! | [`Level::Avx2`] | [`Avx2`] | 8 | x86-64 with AVX2 + FMA |
//! | [`Level::Neon`] | `Neon` | 4 | aarch64 |
//! | [`Level::Scalar`] | [`Scalar`] | 1 | everywhere |
//!
//! A token (`Avx2`, …) exists only where its instructions may run: the level is checked when
//! [`dispatch!`] creates it, so the kernels themselves are safe code over the trait's operations.
//! Every operation is `#[inline(always)]`, so it is compiled inside the `#[target_feature]` function
//! that the dispatch generates. The unsafe code of the crate is the intrinsics in `x86.rs` and
//! `neon.rs`, and the pointer loads and stores, whose callers promise `LANES` valid elements.

mod level;
#[cfg(target_arch = "aarch64")]
mod neon;
mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use level::{ENV, Level, Selection, UnknownLevel, active, available, check_env, detected, selection};
#[cfg(target_arch = "aarch64")]
pub use neon::Neon;
pub use scalar::Scalar;
#[cfg(target_arch = "x86_64")]
pub use x86::{Avx2, Avx512};

/// The vector operations the kernels use, on `LANES` f32 (`F`) or u32 (`U`) lanes. Comparisons
/// return a bit mask, lane l in bit l.
///
/// Rounding: `mul_add`, `mul_sub` and `neg_mul_add` are fused where the ISA has FMA (AVX2, AVX-512,
/// NEON) and round twice on [`Scalar`]; [`Simd::prod_err`] is exact everywhere.
pub trait Simd: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// The level this type implements.
    const LEVEL: Level;
    /// Lanes per vector.
    const LANES: usize;
    /// `LANES` f32.
    type F: Copy;
    /// `LANES` u32.
    type U: Copy;
    /// A 32-entry f32 table held in registers ([`Simd::lut`]).
    type Lut: Copy;

    fn splat(self, v: f32) -> Self::F;
    /// # Safety
    /// `p` is valid for `LANES` reads (any alignment).
    unsafe fn load(self, p: *const f32) -> Self::F;
    /// # Safety
    /// `p` is valid for `LANES` writes (any alignment).
    unsafe fn store(self, p: *mut f32, v: Self::F);
    fn add(self, a: Self::F, b: Self::F) -> Self::F;
    fn sub(self, a: Self::F, b: Self::F) -> Self::F;
    fn mul(self, a: Self::F, b: Self::F) -> Self::F;
    /// `a·b + c`.
    fn mul_add(self, a: Self::F, b: Self::F, c: Self::F) -> Self::F;
    /// `a·b − c`.
    fn mul_sub(self, a: Self::F, b: Self::F, c: Self::F) -> Self::F;
    /// `c − a·b`.
    fn neg_mul_add(self, a: Self::F, b: Self::F, c: Self::F) -> Self::F;
    /// `a·b − p` exactly rounded, for `p` the rounded product `a·b` (the product's rounding error).
    fn prod_err(self, a: Self::F, b: Self::F, p: Self::F) -> Self::F;
    /// IEEE maximum of two non-NaN values (x86 semantics: the second operand if either is NaN).
    fn max(self, a: Self::F, b: Self::F) -> Self::F;
    fn min(self, a: Self::F, b: Self::F) -> Self::F;
    /// To the nearest integer, ties to even.
    fn round(self, a: Self::F) -> Self::F;
    /// `x · 2ⁿ` for integral `n` of any size (saturating to 0 or ∞ as the exact value does; the
    /// exponent is clamped to ±252, beyond which every `x` in [2⁻¹²⁵, 2¹²⁵] is already 0 or ∞).
    fn scale_pow2(self, x: Self::F, n: Self::F) -> Self::F;
    /// `x · 2ⁿ` for integral `n`, clamped to [−127, 127], by one power-of-two product: exact where
    /// the result is normal; `n = −127` gives 0 (cheaper than [`scale_pow2`](Self::scale_pow2) where
    /// the exponent stays small).
    fn scale_pow2_normal(self, x: Self::F, n: Self::F) -> Self::F;
    /// Per lane, `neg` where `a`'s sign bit is set (−0 and negative NaNs included), else `pos`.
    fn select_neg(self, a: Self::F, neg: Self::F, pos: Self::F) -> Self::F;
    /// `1/d` to within 2 ulp (a hardware estimate refined by Newton steps; exact on [`Scalar`]).
    fn recip(self, d: Self::F) -> Self::F;
    fn lut_new(self, table: &[f32; 32]) -> Self::Lut;
    /// `table[idx]` per lane, for `idx < 32`.
    fn lut(self, table: &Self::Lut, idx: Self::U) -> Self::F;

    fn to_bits(self, a: Self::F) -> Self::U;
    fn splat_u(self, v: u32) -> Self::U;
    /// # Safety
    /// `p` is valid for `LANES` reads.
    unsafe fn load_u(self, p: *const u32) -> Self::U;
    /// `0, 1, …, LANES − 1`.
    fn iota(self) -> Self::U;
    fn add_u(self, a: Self::U, b: Self::U) -> Self::U;
    fn xor_u(self, a: Self::U, b: Self::U) -> Self::U;
    fn or_u(self, a: Self::U, b: Self::U) -> Self::U;
    /// Every bit set in lanes whose top bit is set, else 0 (arithmetic shift by 31).
    fn sign_smear(self, a: Self::U) -> Self::U;
    /// Logical shift right by `n` < 32 (a constant after inlining).
    fn shr_u(self, a: Self::U, n: u32) -> Self::U;
    /// Unsigned `a ≤ b` per lane.
    fn le_u(self, a: Self::U, b: Self::U) -> u64;
    /// Ordered `a < b` per lane (false on NaN).
    fn lt(self, a: Self::F, b: Self::F) -> u64;
    /// Writes the lanes of `v` whose bit is set in `mask`, in lane order, from `dst` on, and returns
    /// how many; it may write up to `LANES` values.
    ///
    /// # Safety
    /// `dst` is valid for `LANES` writes.
    unsafe fn compress_store(self, mask: u64, v: Self::U, dst: *mut u32) -> usize;

    /// The largest lane, by `>` from lane 0 on (the first of equal lanes; a NaN lane is skipped
    /// unless it is lane 0).
    #[inline(always)]
    fn reduce_max(self, a: Self::F) -> f32 {
        let mut buf = [0f32; 16];
        // SAFETY: LANES ≤ 16.
        unsafe { self.store(buf.as_mut_ptr(), a) };
        buf[1..Self::LANES].iter().fold(buf[0], |m, &v| if v > m { v } else { m })
    }
}

/// Defines `fn NAME(args) -> R` and `fn NAME_AT(level, args) -> R` from one body generic over a
/// [`Simd`] token: the body is compiled once per level under that level's `#[target_feature]`s,
/// `NAME` runs it at [`active`], `NAME_AT` at the given level (capped at what the CPU supports, so
/// any caller may ask for any level). One optional type parameter passes through.
///
/// ```
/// fastreg_simd::dispatch! {
///     /// Sum of squares.
///     pub fn sum_sq / sum_sq_at <S>(s, x: &[f32]) -> f32 {
///         let _ = s;
///         x.iter().map(|v| v * v).sum()
///     }
/// }
/// assert_eq!(sum_sq(&[1.0, 2.0]), 5.0);
/// assert_eq!(sum_sq_at(fastreg_simd::Level::Scalar, &[3.0]), 9.0);
/// ```
#[macro_export]
macro_rules! dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident / $at:ident <$S:ident $(, $g:ident : $bound:path)?> ($s:ident $(, $arg:ident : $ty:ty)* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(dead_code)]
        #[inline]
        $vis fn $name $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
            $at $(::<$g>)? ($crate::active(), $($arg),*)
        }

        $(#[$meta])*
        ///
        /// At the given SIMD level (capped at what the CPU supports).
        #[allow(dead_code)]
        $vis fn $at $(<$g: $bound>)? (level: $crate::Level, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(unused_variables)]
            fn generic<$S: $crate::Simd $(, $g: $bound)?>($s: $S, $($arg: $ty),*) $(-> $ret)? $body
            match level.capped() {
                #[cfg(target_arch = "x86_64")]
                $crate::Level::Avx512 => {
                    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,avx2,fma")]
                    unsafe fn run $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: `capped` returned this level, so the CPU has its features.
                        generic(unsafe { $crate::Avx512::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: as above.
                    unsafe { run $(::<$g>)? ($($arg),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::Level::Avx2 => {
                    #[target_feature(enable = "avx2,fma")]
                    unsafe fn run $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: `capped` returned this level, so the CPU has its features.
                        generic(unsafe { $crate::Avx2::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: as above.
                    unsafe { run $(::<$g>)? ($($arg),*) }
                }
                #[cfg(target_arch = "aarch64")]
                $crate::Level::Neon => {
                    #[target_feature(enable = "neon")]
                    unsafe fn run $(<$g: $bound>)? ($($arg: $ty),*) $(-> $ret)? {
                        // SAFETY: `capped` returned this level, so the CPU has its features.
                        generic(unsafe { $crate::Neon::new_unchecked() }, $($arg),*)
                    }
                    // SAFETY: as above.
                    unsafe { run $(::<$g>)? ($($arg),*) }
                }
                _ => generic($crate::Scalar, $($arg),*),
            }
        }
    };
}

/// Indices of the set bits of an 8-bit mask, packed to the front (the AVX2 compress).
#[cfg(target_arch = "x86_64")]
pub(crate) const fn compress_table() -> [[u32; 8]; 256] {
    let mut t = [[0u32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut k, mut l) = (0, 0);
        while l < 8 {
            if m & (1 << l) != 0 {
                t[m][k] = l as u32;
                k += 1;
            }
            l += 1;
        }
        m += 1;
    }
    t
}

#[cfg(test)]
mod tests;
