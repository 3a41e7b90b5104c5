//! The portable level: one lane, plain Rust.

use crate::{Level, Simd};

/// The portable token (always available).
#[derive(Clone, Copy, Debug, Default)]
pub struct Scalar;

/// `x · 2ⁿ` by two exact power-of-two products, `n` clamped to ±252 (shared by the levels without a
/// native scale instruction).
#[inline(always)]
pub(crate) fn scale_pow2(x: f32, n: f32) -> f32 {
    let n = n.clamp(-252.0, 252.0) as i32;
    let h = n >> 1;
    x * pow2i(h) * pow2i(n - h)
}

/// `2^e` for integral `e` in [−127, 127], from its exponent bits (`e = −127` has the bits of 0).
#[inline(always)]
fn pow2i(e: i32) -> f32 {
    f32::from_bits(((e + 127) as u32) << 23)
}

impl Simd for Scalar {
    const LEVEL: Level = Level::Scalar;
    const LANES: usize = 1;
    type F = f32;
    type U = u32;
    type Lut = [f32; 32];

    #[inline(always)]
    fn splat(self, v: f32) -> f32 {
        v
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> f32 {
        // SAFETY: the caller's contract (one readable element).
        unsafe { p.read_unaligned() }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: f32) {
        // SAFETY: the caller's contract (one writable element).
        unsafe { p.write_unaligned(v) }
    }
    #[inline(always)]
    fn add(self, a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(self, a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(self, a: f32, b: f32) -> f32 {
        a * b
    }
    // Unfused: `f32::mul_add` is a software routine on baseline x86-64.
    #[inline(always)]
    fn mul_add(self, a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
    #[inline(always)]
    fn mul_sub(self, a: f32, b: f32, c: f32) -> f32 {
        a * b - c
    }
    #[inline(always)]
    fn neg_mul_add(self, a: f32, b: f32, c: f32) -> f32 {
        c - a * b
    }
    #[inline(always)]
    fn prod_err(self, a: f32, b: f32, p: f32) -> f32 {
        // a·b is exact in f64 (24 + 24 bits), and so is its difference from p
        (f64::from(a) * f64::from(b) - f64::from(p)) as f32
    }
    #[inline(always)]
    fn max(self, a: f32, b: f32) -> f32 {
        if a > b { a } else { b }
    }
    #[inline(always)]
    fn min(self, a: f32, b: f32) -> f32 {
        if a < b { a } else { b }
    }
    #[inline(always)]
    fn round(self, a: f32) -> f32 {
        a.round_ties_even()
    }
    #[inline(always)]
    fn scale_pow2(self, x: f32, n: f32) -> f32 {
        scale_pow2(x, n)
    }
    #[inline(always)]
    fn scale_pow2_normal(self, x: f32, n: f32) -> f32 {
        x * pow2i(n.clamp(-127.0, 127.0) as i32)
    }
    #[inline(always)]
    fn select_neg(self, a: f32, neg: f32, pos: f32) -> f32 {
        if a.is_sign_negative() { neg } else { pos }
    }
    #[inline(always)]
    fn recip(self, d: f32) -> f32 {
        1.0 / d
    }
    #[inline(always)]
    fn lut_new(self, table: &[f32; 32]) -> [f32; 32] {
        *table
    }
    #[inline(always)]
    fn lut(self, table: &[f32; 32], idx: u32) -> f32 {
        table[idx as usize & 31]
    }
    #[inline(always)]
    fn to_bits(self, a: f32) -> u32 {
        a.to_bits()
    }
    #[inline(always)]
    fn splat_u(self, v: u32) -> u32 {
        v
    }
    #[inline(always)]
    unsafe fn load_u(self, p: *const u32) -> u32 {
        // SAFETY: the caller's contract.
        unsafe { p.read_unaligned() }
    }
    #[inline(always)]
    fn iota(self) -> u32 {
        0
    }
    #[inline(always)]
    fn add_u(self, a: u32, b: u32) -> u32 {
        a.wrapping_add(b)
    }
    #[inline(always)]
    fn xor_u(self, a: u32, b: u32) -> u32 {
        a ^ b
    }
    #[inline(always)]
    fn or_u(self, a: u32, b: u32) -> u32 {
        a | b
    }
    #[inline(always)]
    fn sign_smear(self, a: u32) -> u32 {
        ((a as i32) >> 31) as u32
    }
    #[inline(always)]
    fn shr_u(self, a: u32, n: u32) -> u32 {
        a >> n
    }
    #[inline(always)]
    fn le_u(self, a: u32, b: u32) -> u64 {
        u64::from(a <= b)
    }
    #[inline(always)]
    fn lt(self, a: f32, b: f32) -> u64 {
        u64::from(a < b)
    }
    #[inline(always)]
    unsafe fn compress_store(self, mask: u64, v: u32, dst: *mut u32) -> usize {
        // SAFETY: the caller's contract (one writable element).
        unsafe { dst.write_unaligned(v) };
        (mask & 1) as usize
    }
}
