//! x86-64: AVX2 + FMA (8 lanes) and AVX-512 (16 lanes).
//!
//! SAFETY (whole file): a token is only created by `new_unchecked`, whose caller (the dispatch)
//! has checked the CPU's features, so every intrinsic below runs on a CPU that has it. Loads and
//! stores are unaligned and cover the `LANES` elements their callers promise.

use std::arch::x86_64::*;

use crate::{Level, Simd};

/// The AVX2 + FMA token.
#[derive(Clone, Copy, Debug)]
pub struct Avx2(());

/// The AVX-512 (F, DQ, VL, BW) token.
#[derive(Clone, Copy, Debug)]
pub struct Avx512(());

impl Avx2 {
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[inline(always)]
    pub unsafe fn new_unchecked() -> Self {
        Self(())
    }
}

impl Avx512 {
    /// # Safety
    /// The CPU has AVX-512 F, DQ, VL and BW (and AVX2, FMA).
    #[inline(always)]
    pub unsafe fn new_unchecked() -> Self {
        Self(())
    }
}

static COMPRESS: [[u32; 8]; 256] = crate::compress_table();

const NEAREST: i32 = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;

/// `2^e` per lane for integral `e` in [−127, 127], from its exponent bits (`e = −127` has the bits
/// of 0).
#[inline(always)]
fn pow2i_256(e: __m256i) -> __m256 {
    unsafe { _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(e, _mm256_set1_epi32(127)))) }
}

impl Simd for Avx2 {
    const LEVEL: Level = Level::Avx2;
    const LANES: usize = 8;
    type F = __m256;
    type U = __m256i;
    type Lut = [__m256; 4];

    #[inline(always)]
    fn splat(self, v: f32) -> __m256 {
        unsafe { _mm256_set1_ps(v) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m256 {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m256) {
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn mul_sub(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fmsub_ps(a, b, c) }
    }
    #[inline(always)]
    fn neg_mul_add(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        unsafe { _mm256_fnmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn prod_err(self, a: __m256, b: __m256, p: __m256) -> __m256 {
        unsafe { _mm256_fmsub_ps(a, b, p) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn round(self, a: __m256) -> __m256 {
        unsafe { _mm256_round_ps::<NEAREST>(a) }
    }
    #[inline(always)]
    fn scale_pow2(self, x: __m256, n: __m256) -> __m256 {
        // two exact power-of-two products, as `scalar::scale_pow2`
        unsafe {
            let n = _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(n, _mm256_set1_ps(-252.0)), _mm256_set1_ps(252.0)));
            let h = _mm256_srai_epi32::<1>(n);
            _mm256_mul_ps(_mm256_mul_ps(x, pow2i_256(h)), pow2i_256(_mm256_sub_epi32(n, h)))
        }
    }
    #[inline(always)]
    fn scale_pow2_normal(self, x: __m256, n: __m256) -> __m256 {
        unsafe {
            let n = _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(n, _mm256_set1_ps(-127.0)), _mm256_set1_ps(127.0)));
            _mm256_mul_ps(x, pow2i_256(n))
        }
    }
    #[inline(always)]
    fn select_neg(self, a: __m256, neg: __m256, pos: __m256) -> __m256 {
        // blendv reads each lane's sign bit
        unsafe { _mm256_blendv_ps(pos, neg, a) }
    }
    #[inline(always)]
    fn recip(self, d: __m256) -> __m256 {
        // 12-bit estimate, two Newton steps
        unsafe {
            let two = _mm256_set1_ps(2.0);
            let r = _mm256_rcp_ps(d);
            let r = _mm256_mul_ps(r, _mm256_fnmadd_ps(d, r, two));
            _mm256_mul_ps(r, _mm256_fnmadd_ps(d, r, two))
        }
    }
    #[inline(always)]
    fn lut_new(self, t: &[f32; 32]) -> [__m256; 4] {
        unsafe { std::array::from_fn(|q| _mm256_loadu_ps(t.as_ptr().add(8 * q))) }
    }
    #[inline(always)]
    fn lut(self, t: &[__m256; 4], idx: __m256i) -> __m256 {
        // permute within each quarter by the low 3 bits, then select by bits 3 and 4 (moved to the
        // sign bit, which `blendv` reads)
        unsafe {
            let q: [__m256; 4] = std::array::from_fn(|k| _mm256_permutevar8x32_ps(t[k], idx));
            let b3 = _mm256_castsi256_ps(_mm256_slli_epi32::<28>(idx));
            let b4 = _mm256_castsi256_ps(_mm256_slli_epi32::<27>(idx));
            let lo = _mm256_blendv_ps(q[0], q[1], b3);
            let hi = _mm256_blendv_ps(q[2], q[3], b3);
            _mm256_blendv_ps(lo, hi, b4)
        }
    }
    #[inline(always)]
    fn to_bits(self, a: __m256) -> __m256i {
        unsafe { _mm256_castps_si256(a) }
    }
    #[inline(always)]
    fn splat_u(self, v: u32) -> __m256i {
        unsafe { _mm256_set1_epi32(v as i32) }
    }
    #[inline(always)]
    unsafe fn load_u(self, p: *const u32) -> __m256i {
        unsafe { _mm256_loadu_si256(p.cast()) }
    }
    #[inline(always)]
    fn iota(self) -> __m256i {
        unsafe { _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7) }
    }
    #[inline(always)]
    fn add_u(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_add_epi32(a, b) }
    }
    #[inline(always)]
    fn xor_u(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_xor_si256(a, b) }
    }
    #[inline(always)]
    fn or_u(self, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_or_si256(a, b) }
    }
    #[inline(always)]
    fn sign_smear(self, a: __m256i) -> __m256i {
        unsafe { _mm256_srai_epi32::<31>(a) }
    }
    #[inline(always)]
    fn shr_u(self, a: __m256i, n: u32) -> __m256i {
        unsafe { _mm256_srl_epi32(a, _mm_cvtsi32_si128(n as i32)) }
    }
    #[inline(always)]
    fn le_u(self, a: __m256i, b: __m256i) -> u64 {
        // a ≤ b ⇔ max(a, b) = b
        unsafe { _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_max_epu32(a, b), b))) as u32 as u64 }
    }
    #[inline(always)]
    fn lt(self, a: __m256, b: __m256) -> u64 {
        unsafe { _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(a, b)) as u32 as u64 }
    }
    #[inline(always)]
    unsafe fn compress_store(self, mask: u64, v: __m256i, dst: *mut u32) -> usize {
        let m = (mask & 0xff) as usize;
        unsafe {
            let perm = _mm256_loadu_si256(COMPRESS[m].as_ptr().cast());
            _mm256_storeu_si256(dst.cast(), _mm256_permutevar8x32_epi32(v, perm));
        }
        m.count_ones() as usize
    }
}

impl Simd for Avx512 {
    const LEVEL: Level = Level::Avx512;
    const LANES: usize = 16;
    type F = __m512;
    type U = __m512i;
    type Lut = [__m512; 2];

    #[inline(always)]
    fn splat(self, v: f32) -> __m512 {
        unsafe { _mm512_set1_ps(v) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m512 {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m512) {
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn mul_add(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn mul_sub(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fmsub_ps(a, b, c) }
    }
    #[inline(always)]
    fn neg_mul_add(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        unsafe { _mm512_fnmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn prod_err(self, a: __m512, b: __m512, p: __m512) -> __m512 {
        unsafe { _mm512_fmsub_ps(a, b, p) }
    }
    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    fn round(self, a: __m512) -> __m512 {
        unsafe { _mm512_roundscale_ps::<NEAREST>(a) }
    }
    #[inline(always)]
    fn scale_pow2(self, x: __m512, n: __m512) -> __m512 {
        unsafe { _mm512_scalef_ps(x, n) }
    }
    #[inline(always)]
    fn scale_pow2_normal(self, x: __m512, n: __m512) -> __m512 {
        // the native scale is exact everywhere; the clamp keeps the definition's 2⁻¹²⁷ = 0
        unsafe {
            let n = _mm512_min_ps(n, _mm512_set1_ps(127.0));
            let zero = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(n, _mm512_set1_ps(-127.0));
            _mm512_maskz_scalef_ps(!zero, x, n)
        }
    }
    #[inline(always)]
    fn select_neg(self, a: __m512, neg: __m512, pos: __m512) -> __m512 {
        unsafe {
            let m = _mm512_cmplt_epi32_mask(_mm512_castps_si512(a), _mm512_setzero_si512());
            _mm512_mask_blend_ps(m, pos, neg)
        }
    }
    #[inline(always)]
    fn recip(self, d: __m512) -> __m512 {
        // 14-bit estimate, one Newton step
        unsafe {
            let r = _mm512_rcp14_ps(d);
            _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)))
        }
    }
    #[inline(always)]
    fn lut_new(self, t: &[f32; 32]) -> [__m512; 2] {
        unsafe { [_mm512_loadu_ps(t.as_ptr()), _mm512_loadu_ps(t.as_ptr().add(16))] }
    }
    #[inline(always)]
    fn lut(self, t: &[__m512; 2], idx: __m512i) -> __m512 {
        unsafe { _mm512_permutex2var_ps(t[0], idx, t[1]) }
    }
    #[inline(always)]
    fn to_bits(self, a: __m512) -> __m512i {
        unsafe { _mm512_castps_si512(a) }
    }
    #[inline(always)]
    fn splat_u(self, v: u32) -> __m512i {
        unsafe { _mm512_set1_epi32(v as i32) }
    }
    #[inline(always)]
    unsafe fn load_u(self, p: *const u32) -> __m512i {
        unsafe { _mm512_loadu_si512(p.cast()) }
    }
    #[inline(always)]
    fn iota(self) -> __m512i {
        unsafe { _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15) }
    }
    #[inline(always)]
    fn add_u(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_add_epi32(a, b) }
    }
    #[inline(always)]
    fn xor_u(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_xor_si512(a, b) }
    }
    #[inline(always)]
    fn or_u(self, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_or_si512(a, b) }
    }
    #[inline(always)]
    fn sign_smear(self, a: __m512i) -> __m512i {
        unsafe { _mm512_srai_epi32::<31>(a) }
    }
    #[inline(always)]
    fn shr_u(self, a: __m512i, n: u32) -> __m512i {
        unsafe { _mm512_srl_epi32(a, _mm_cvtsi32_si128(n as i32)) }
    }
    #[inline(always)]
    fn le_u(self, a: __m512i, b: __m512i) -> u64 {
        unsafe { u64::from(_mm512_cmple_epu32_mask(a, b)) }
    }
    #[inline(always)]
    fn lt(self, a: __m512, b: __m512) -> u64 {
        unsafe { u64::from(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b)) }
    }
    #[inline(always)]
    unsafe fn compress_store(self, mask: u64, v: __m512i, dst: *mut u32) -> usize {
        let m = mask as __mmask16;
        unsafe { _mm512_mask_compressstoreu_epi32(dst.cast(), m, v) };
        m.count_ones() as usize
    }
}
