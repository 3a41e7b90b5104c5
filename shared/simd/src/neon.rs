//! aarch64 Advanced SIMD (4 lanes).
//!
//! SAFETY (whole file): a token is only created by `new_unchecked`, whose caller (the dispatch)
//! has checked the CPU's features; loads and stores cover the 4 elements their callers promise.

use std::arch::aarch64::*;

use crate::{Level, Simd};

/// The NEON token.
#[derive(Clone, Copy, Debug)]
pub struct Neon(());

impl Neon {
    /// # Safety
    /// The CPU has NEON (every aarch64 Linux CPU does).
    #[inline(always)]
    pub unsafe fn new_unchecked() -> Self {
        Self(())
    }
}

const BIT: [u32; 4] = [1, 2, 4, 8];

/// `2^e` per lane for integral `e` in [−127, 127], from its exponent bits (`e = −127` has the bits
/// of 0).
#[inline(always)]
fn pow2i(e: int32x4_t) -> float32x4_t {
    unsafe { vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(e, vdupq_n_s32(127)))) }
}

impl Simd for Neon {
    const LEVEL: Level = Level::Neon;
    const LANES: usize = 4;
    type F = float32x4_t;
    type U = uint32x4_t;
    type Lut = [f32; 32];

    #[inline(always)]
    fn splat(self, v: f32) -> float32x4_t {
        unsafe { vdupq_n_f32(v) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> float32x4_t {
        unsafe { vld1q_f32(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: float32x4_t) {
        unsafe { vst1q_f32(p, v) }
    }
    #[inline(always)]
    fn add(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vaddq_f32(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vsubq_f32(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vmulq_f32(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        unsafe { vfmaq_f32(c, a, b) }
    }
    #[inline(always)]
    fn mul_sub(self, a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        unsafe { vnegq_f32(vfmsq_f32(c, a, b)) }
    }
    #[inline(always)]
    fn neg_mul_add(self, a: float32x4_t, b: float32x4_t, c: float32x4_t) -> float32x4_t {
        unsafe { vfmsq_f32(c, a, b) }
    }
    #[inline(always)]
    fn prod_err(self, a: float32x4_t, b: float32x4_t, p: float32x4_t) -> float32x4_t {
        self.mul_sub(a, b, p)
    }
    #[inline(always)]
    fn max(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        // x86's rule (b unless a > b) rather than vmaxq's NaN propagation
        unsafe { vbslq_f32(vcgtq_f32(a, b), a, b) }
    }
    #[inline(always)]
    fn min(self, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        unsafe { vbslq_f32(vcltq_f32(a, b), a, b) }
    }
    #[inline(always)]
    fn round(self, a: float32x4_t) -> float32x4_t {
        unsafe { vrndnq_f32(a) }
    }
    #[inline(always)]
    fn scale_pow2(self, x: float32x4_t, n: float32x4_t) -> float32x4_t {
        // two exact power-of-two products, as `scalar::scale_pow2`
        unsafe {
            let n = vcvtnq_s32_f32(vminq_f32(vmaxq_f32(n, vdupq_n_f32(-252.0)), vdupq_n_f32(252.0)));
            let h = vshrq_n_s32::<1>(n);
            vmulq_f32(vmulq_f32(x, pow2i(h)), pow2i(vsubq_s32(n, h)))
        }
    }
    #[inline(always)]
    fn scale_pow2_normal(self, x: float32x4_t, n: float32x4_t) -> float32x4_t {
        unsafe {
            let n = vcvtnq_s32_f32(vminq_f32(vmaxq_f32(n, vdupq_n_f32(-127.0)), vdupq_n_f32(127.0)));
            vmulq_f32(x, pow2i(n))
        }
    }
    #[inline(always)]
    fn select_neg(self, a: float32x4_t, neg: float32x4_t, pos: float32x4_t) -> float32x4_t {
        unsafe { vbslq_f32(vcltq_s32(vreinterpretq_s32_f32(a), vdupq_n_s32(0)), neg, pos) }
    }
    #[inline(always)]
    fn recip(self, d: float32x4_t) -> float32x4_t {
        // 8-bit estimate, three Newton steps (vrecps gives 2 − d·r)
        unsafe {
            let mut r = vrecpeq_f32(d);
            for _ in 0..3 {
                r = vmulq_f32(r, vrecpsq_f32(d, r));
            }
            r
        }
    }
    #[inline(always)]
    fn lut_new(self, t: &[f32; 32]) -> [f32; 32] {
        *t
    }
    #[inline(always)]
    fn lut(self, t: &[f32; 32], idx: uint32x4_t) -> float32x4_t {
        let mut i = [0u32; 4];
        unsafe {
            vst1q_u32(i.as_mut_ptr(), idx);
            let v = i.map(|k| t[k as usize & 31]);
            vld1q_f32(v.as_ptr())
        }
    }
    #[inline(always)]
    fn to_bits(self, a: float32x4_t) -> uint32x4_t {
        unsafe { vreinterpretq_u32_f32(a) }
    }
    #[inline(always)]
    fn splat_u(self, v: u32) -> uint32x4_t {
        unsafe { vdupq_n_u32(v) }
    }
    #[inline(always)]
    unsafe fn load_u(self, p: *const u32) -> uint32x4_t {
        unsafe { vld1q_u32(p) }
    }
    #[inline(always)]
    fn iota(self) -> uint32x4_t {
        let i = [0u32, 1, 2, 3];
        unsafe { vld1q_u32(i.as_ptr()) }
    }
    #[inline(always)]
    fn add_u(self, a: uint32x4_t, b: uint32x4_t) -> uint32x4_t {
        unsafe { vaddq_u32(a, b) }
    }
    #[inline(always)]
    fn xor_u(self, a: uint32x4_t, b: uint32x4_t) -> uint32x4_t {
        unsafe { veorq_u32(a, b) }
    }
    #[inline(always)]
    fn or_u(self, a: uint32x4_t, b: uint32x4_t) -> uint32x4_t {
        unsafe { vorrq_u32(a, b) }
    }
    #[inline(always)]
    fn sign_smear(self, a: uint32x4_t) -> uint32x4_t {
        unsafe { vreinterpretq_u32_s32(vshrq_n_s32::<31>(vreinterpretq_s32_u32(a))) }
    }
    #[inline(always)]
    fn shr_u(self, a: uint32x4_t, n: u32) -> uint32x4_t {
        unsafe { vshlq_u32(a, vdupq_n_s32(-(n as i32))) }
    }
    #[inline(always)]
    fn le_u(self, a: uint32x4_t, b: uint32x4_t) -> u64 {
        unsafe { u64::from(vaddvq_u32(vandq_u32(vcleq_u32(a, b), vld1q_u32(BIT.as_ptr())))) }
    }
    #[inline(always)]
    fn lt(self, a: float32x4_t, b: float32x4_t) -> u64 {
        unsafe { u64::from(vaddvq_u32(vandq_u32(vcltq_f32(a, b), vld1q_u32(BIT.as_ptr())))) }
    }
    #[inline(always)]
    unsafe fn compress_store(self, mask: u64, v: uint32x4_t, dst: *mut u32) -> usize {
        let mut lanes = [0u32; 4];
        unsafe { vst1q_u32(lanes.as_mut_ptr(), v) };
        let mut n = 0;
        for (l, &x) in lanes.iter().enumerate() {
            // branch-free: every lane is written, the count moves past the kept ones
            unsafe { dst.add(n).write_unaligned(x) };
            n += ((mask >> l) & 1) as usize;
        }
        n
    }
}
