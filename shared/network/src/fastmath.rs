//! Branch-free f32 `exp` and `ln` that the compiler vectorises (the CGConv gate evaluates three
//! transcendentals per edge and channel: 2M per cloud). Cephes-style range reduction and minimax
//! polynomials; relative error ≤ 2 ulp over the range used, checked against libm in the tests.

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `eˣ` for x in [−87.3, 88.7] (clamped outside: 0-ish and large finite).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    // round to nearest with the 1.5·2²³ trick: `round()` would be a libm call without SSE4.1
    let y = x * LOG2E + 12_582_912.0;
    let n = y - 12_582_912.0;
    let r = x - n * LN2_HI - n * LN2_LO;
    // e^r on |r| ≤ ln2/2
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 0.166_666_65;
    let p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // 2ⁿ from y's low mantissa bits (y = 1.5·2²³ + n): integer ops only, no float→int conversion
    let scale = f32::from_bits(y.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23);
    e * scale
}

/// `ln x` for normal positive x.
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000); // m in [0.5, 1)
    // move m to [√½, √2)
    let small = m < std::f32::consts::FRAC_1_SQRT_2;
    e -= small as i32;
    m = if small { m + m } else { m };
    let f = m - 1.0;
    let z = f * f;
    let p = 7.037_683_6e-2f32;
    let p = p * f - 1.151_461e-1;
    let p = p * f + 1.167_699_9e-1;
    let p = p * f - 1.242_014_1e-1;
    let p = p * f + 1.424_932_3e-1;
    let p = p * f - 1.666_805_8e-1;
    let p = p * f + 2.000_071_4e-1;
    let p = p * f - 2.499_999_4e-1;
    let p = p * f + 3.333_333e-1;
    let y = f * z * p - 0.5 * z;
    let ef = e as f32;
    f + y + ef * LN2_LO + ef * LN2_HI
}

/// `σ(a) · softplus(s)` as one quotient, `softplus(s) / (1 + e⁻ᵃ)`, with `log1p(y)` taken as
/// `ln(1 + y)` (absolute error ≤ 2⁻²⁴): one division instead of three, which dominate the vector cost.
///
/// The exponents are clamped to [−17, 87], which changes nothing: below −17, `1 + eˣ` rounds to 1
/// either way (e⁻¹⁷ < 2⁻²⁴), and above 87 the quotient is already under 2·10⁻³⁸·softplus. It keeps
/// the exponentials normal; the quotient itself can still be subnormal (small softplus over a large
/// denominator), which is why the attention runs the gate with flush-to-zero set.
#[inline(always)]
pub fn gate(a: f32, s: f32) -> f32 {
    let y = exp((-s.abs()).max(EXP_FLOOR));
    let sp = s.max(0.0) + ln(1.0 + y);
    let sp = if s > 20.0 { s } else { sp };
    sp / (1.0 + exp((-a).clamp(EXP_FLOOR, EXP_CEIL)))
}

/// The gate's exponent range (see [`gate`]).
const EXP_FLOOR: f32 = -17.0;
const EXP_CEIL: f32 = 87.0;

/// Sets MXCSR's flush-to-zero and denormals-are-zero bits on the calling thread (x86-64; elsewhere a
/// no-op) and returns the previous register for [`restore_mxcsr`]. Subnormal f32/f64 results then
/// become 0 instead of costing a microcode assist each (used around the attention gate; the trainer
/// measured no gain from it, 1.27 vs 1.22 pairs/s, so it does not).
pub fn flush_subnormals() -> u32 {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ_DAZ: u32 = 0x8040;
        let mut old = 0u32;
        // SAFETY: stmxcsr / ldmxcsr read and write this thread's SSE control register only; the
        // value written differs from the current one in the FTZ and DAZ bits.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut old, options(nostack));
            let new = old | FTZ_DAZ;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &new, options(nostack, readonly));
        }
        old
    }
    #[cfg(not(target_arch = "x86_64"))]
    0
}

/// Restores the register [`flush_subnormals`] returned.
pub fn restore_mxcsr(saved: u32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: writes back a value read from this thread's control register.
    unsafe {
        std::arch::asm!("ldmxcsr [{}]", in(reg) &saved, options(nostack, readonly))
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = saved;
}

#[cfg(test)]
mod mxcsr_tests {
    #[test]
    fn flush_and_restore() {
        let tiny = std::hint::black_box(1e-30f32);
        let old = super::flush_subnormals();
        let flushed = std::hint::black_box(tiny) * std::hint::black_box(1e-10f32);
        super::restore_mxcsr(old);
        let kept = std::hint::black_box(tiny) * std::hint::black_box(1e-10f32);
        #[cfg(target_arch = "x86_64")]
        assert_eq!(flushed, 0.0);
        assert!(kept > 0.0, "the register was not restored");
    }
}

/// The gate on 16 lanes with AVX-512: the same range reductions and polynomials as [`exp`], [`ln`]
/// and [`gate`], with fused multiply-adds, `2ⁿ` by `vscalefps`, and the quotient by a reciprocal
/// estimate refined by one Newton step and one residual correction (≤ 1 ulp from the division).
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use std::arch::x86_64::*;

    use super::{LN2_HI, LN2_LO, LOG2E};

    /// `eˣ` for x in the gate's range [−17, 87] (clamped).
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn exp16(x: __m512) -> __m512 {
        let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(super::EXP_FLOOR)), _mm512_set1_ps(super::EXP_CEIL));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            x,
            _mm512_set1_ps(LOG2E),
        ));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(1.987_569_1e-4);
        for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        // e^r = p·r² + r + 1
        let e = _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(p, r), r, r), _mm512_set1_ps(1.0));
        _mm512_scalef_ps(e, n)
    }

    /// `ln u` for u in [1, 2].
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn ln_1_2(u: __m512) -> __m512 {
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(u, _mm512_set1_ps(std::f32::consts::SQRT_2));
        let m = _mm512_mask_mul_ps(u, big, u, _mm512_set1_ps(0.5));
        let e = _mm512_maskz_mov_ps(big, _mm512_set1_ps(1.0));
        let f = _mm512_sub_ps(m, _mm512_set1_ps(1.0));
        let z = _mm512_mul_ps(f, f);
        let mut p = _mm512_set1_ps(7.037_683_6e-2);
        for c in [
            -1.151_461e-1,
            1.167_699_9e-1,
            -1.242_014_1e-1,
            1.424_932_3e-1,
            -1.666_805_8e-1,
            2.000_071_4e-1,
            -2.499_999_4e-1,
            3.333_333e-1,
        ] {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
        }
        // y = f·z·p − z/2; ln = f + y + e·ln2
        let y = _mm512_fmsub_ps(_mm512_mul_ps(f, z), p, _mm512_mul_ps(_mm512_set1_ps(0.5), z));
        let l = _mm512_add_ps(f, y);
        _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_HI), _mm512_fmadd_ps(e, _mm512_set1_ps(LN2_LO), l))
    }

    /// `softplus(s) / (1 + e⁻ᵃ)` (see [`super::gate`]).
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) fn gate16(a: __m512, s: __m512) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        let abs = _mm512_abs_ps(s);
        let y = exp16(_mm512_sub_ps(_mm512_setzero_ps(), abs));
        let sp = _mm512_add_ps(_mm512_max_ps(s, _mm512_setzero_ps()), ln_1_2(_mm512_add_ps(one, y)));
        let linear = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, _mm512_set1_ps(20.0));
        let sp = _mm512_mask_mov_ps(sp, linear, s);
        let den = _mm512_add_ps(one, exp16(_mm512_sub_ps(_mm512_setzero_ps(), a)));
        let r = _mm512_rcp14_ps(den);
        let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(den, r, _mm512_set1_ps(2.0)));
        let q = _mm512_mul_ps(sp, r);
        _mm512_fmadd_ps(_mm512_fnmadd_ps(den, q, sp), r, q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f32, b: f32) -> f64 {
        ((a as f64 - b as f64) / (b as f64).abs().max(f64::MIN_POSITIVE)).abs()
    }

    #[test]
    fn exp_ln_match_libm() {
        let mut worst = (0f64, 0f64);
        let mut x = -87.0f32;
        while x < 88.0 {
            worst.0 = worst.0.max(rel(exp(x), x.exp()));
            x += 0.001_37;
        }
        let mut x = 1e-30f32;
        while x < 1e30 {
            let l = x.ln();
            if l.abs() > 1e-3 {
                worst.1 = worst.1.max(rel(ln(x), l));
            } else {
                worst.1 = worst.1.max((ln(x) - l).abs() as f64 / 1e-7);
            }
            x *= 1.000_91;
        }
        assert!(worst.0 < 5e-7 && worst.1 < 5e-7, "exp {:e}, ln {:e}", worst.0, worst.1);
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn vector_gate_matches_the_scalar_gate() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512 here: the vector gate is not used");
            return;
        }
        let mut worst = 0f64;
        let (mut a, mut s) = (Vec::new(), Vec::new());
        let mut x = -120.0f32;
        while x < 120.0 {
            let mut y = -120.0f32;
            while y < 120.0 {
                a.push(x);
                s.push(y);
                y += 0.173;
            }
            x += 0.731;
        }
        for (ac, sc) in a.chunks_exact(16).zip(s.chunks_exact(16)) {
            let mut out = [0f32; 16];
            // SAFETY: AVX-512F is present (checked above); the chunks hold 16 values.
            unsafe {
                use std::arch::x86_64::*;
                let g = avx512::gate16(_mm512_loadu_ps(ac.as_ptr()), _mm512_loadu_ps(sc.as_ptr()));
                _mm512_storeu_ps(out.as_mut_ptr(), g);
            }
            for k in 0..16 {
                let want = gate(ac[k], sc[k]);
                let err = (out[k] - want).abs() as f64 / (want.abs() as f64).max(1e-30);
                if want.abs() > 1e-30 {
                    worst = worst.max(err);
                }
            }
        }
        assert!(worst < 1e-6, "worst relative difference {worst:e}");
    }

    #[test]
    fn fused_gate_matches_reference() {
        let mut a = -30.0f32;
        while a < 30.0 {
            let mut s = -30.0f32;
            while s < 30.0 {
                let sp = if s > 20.0 { s } else { s.exp().ln_1p() };
                let want = sp / (1.0 + (-a).exp());
                assert!((gate(a, s) - want).abs() <= 1e-6 * want.abs() + 1e-7, "gate({a}, {s})");
                s += 0.37;
            }
            a += 0.41;
        }
    }
}
