//! Branch-free f32 `exp` and `ln` that the compiler vectorises (the portable CGConv gate evaluates
//! three transcendentals per edge and channel: 2M per cloud), and the AVX-512 pieces of the factored
//! gate. Cephes-style range reduction and minimax polynomials; relative error ≤ 2 ulp over the range
//! used, checked against libm and f64 in the tests.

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
        #[cfg(not(target_arch = "x86_64"))]
        let _ = flushed;
        assert!(kept > 0.0, "the register was not restored");
    }
}

/// The vector pieces of the factored gate (`attention`), over [`fastreg_simd::Simd`]:
/// `e^{x_i + x_j} = 2^{n_i + n_j} · m_i m_j` with `x·log₂e = n + f` and `m = 2^f` precomputed per node,
/// so an edge costs a product and a power-of-two scale instead of an exponential, for any range of the
/// pre-activations (they reach ±5000); and `ln(1 + y)` by a 32-entry table and a short series, with
/// the rounding of `1 + y` restored.
pub(crate) mod vector {
    use fastreg_simd::Simd;

    use super::LOG2E;

    /// `log₂e − LOG2E`.
    const LOG2E_LO: f32 = 1.925_963e-8;

    /// `x·log₂e = n + f` with n integral and |f| ≤ ½ + 2⁻²³; the product's rounding error is recovered
    /// exactly ([`Simd::prod_err`]), so f is exact to its own rounding for |x| up to 2²⁰.
    #[inline(always)]
    pub(crate) fn reduce<S: Simd>(s: S, x: S::F) -> (S::F, S::F) {
        let l2e = s.splat(LOG2E);
        let hi = s.mul(x, l2e);
        let lo = s.mul_add(x, s.splat(LOG2E_LO), s.prod_err(x, l2e, hi));
        let n = s.round(hi);
        // hi − n is exact (Sterbenz, or n = 0)
        (n, s.add(s.sub(hi, n), lo))
    }

    /// `2^f` for |f| ≤ ½ + ε: [`super::exp`]'s polynomial on `r = f·ln 2`.
    #[inline(always)]
    pub(crate) fn exp2_half<S: Simd>(s: S, f: S::F) -> S::F {
        let r = s.mul(f, s.splat(std::f32::consts::LN_2));
        let mut p = s.splat(1.987_569_1e-4);
        for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
            p = s.mul_add(p, r, s.splat(c));
        }
        s.add(s.mul_add(s.mul(p, r), r, r), s.splat(1.0))
    }

    /// The bins of [`ln1p`]: `1/c_k` and `−ln c_k` for `c_k = 1 + (k + ½)/32` (bin 0: c = 1).
    pub(crate) fn ln1p_tables() -> &'static ([f32; 32], [f32; 32]) {
        static T: std::sync::OnceLock<([f32; 32], [f32; 32])> = std::sync::OnceLock::new();
        T.get_or_init(|| {
            let (mut inv, mut ln_c) = ([0f32; 32], [0f32; 32]);
            for k in 1..32 {
                inv[k] = (1.0 / (1.0 + (k as f64 + 0.5) / 32.0)) as f32;
                // c_k is 1/inv exactly, so u·inv − 1 is exactly u/c − 1 up to the FMA's rounding
                ln_c[k] = (-f64::from(inv[k]).ln()) as f32;
            }
            inv[0] = 1.0;
            (inv, ln_c)
        })
    }

    /// `ln(1 + y)` for y ∈ [0, 1]. With `u = 1 + y` (rounded; its error `e = y − (u − 1)` is exact)
    /// in bin k = the top 5 mantissa bits, `ln(1 + y) = −ln c_k + log1p(r)`, `r = u·c_k − 1 + e·c_k`,
    /// |r| ≤ 1/64 (bin 0: c = 1 and r ∈ [0, 1/32], so small y keep their relative accuracy), and
    /// `log1p(r)` by its series to r⁵ (error ≤ r⁶/6, 2·10⁻¹⁰ absolute). `t` holds the tables of
    /// [`ln1p_tables`] as `(inv, ln_c)`.
    #[inline(always)]
    pub(crate) fn ln1p<S: Simd>(s: S, t: &(S::Lut, S::Lut), y: S::F) -> S::F {
        let one = s.splat(1.0);
        // 1 + y rounds to 2 only for y > 1 − 2⁻²⁴; keep u in [1, 2) and let e carry the rest
        let u = s.min(s.add(one, y), s.splat(2.0 - f32::EPSILON));
        let e = s.sub(y, s.sub(u, one));
        let idx = s.shr_u(s.to_bits(u), 18);
        let (inv, ln_c) = (s.lut(&t.0, idx), s.lut(&t.1, idx));
        let r = s.mul_add(e, inv, s.mul_sub(u, inv, one));
        let p = s.mul_add(r, s.splat(0.2), s.splat(-0.25));
        let p = s.mul_add(p, r, s.splat(1.0 / 3.0));
        let p = s.mul_add(p, r, s.splat(-0.5));
        s.add(ln_c, s.mul_add(p, s.mul(r, r), r))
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

    fastreg_simd::dispatch! {
        /// `(n ln 2 + ln 2^f − x)` per x, and ln1p per y, through the vector pieces.
        fn pieces / pieces_at <S>(s, xs: &[f32], ys: &[f32]) -> (Vec<f64>, Vec<f32>) {
            let t = vector::ln1p_tables();
            let t = (s.lut_new(&t.0), s.lut_new(&t.1));
            let (mut err, mut out) = (Vec::new(), vec![0f32; ys.len()]);
            let l = S::LANES;
            for c in xs.chunks_exact(l) {
                let (mut nn, mut m) = (vec![0f32; l], vec![0f32; l]);
                // SAFETY: every chunk and buffer holds LANES values.
                unsafe {
                    let (n, f) = vector::reduce(s, s.load(c.as_ptr()));
                    s.store(nn.as_mut_ptr(), n);
                    s.store(m.as_mut_ptr(), vector::exp2_half(s, f));
                }
                for k in 0..l {
                    // compare ln of both sides: n ln 2 + ln m against x
                    let got = f64::from(nn[k]) * std::f64::consts::LN_2 + f64::from(m[k]).ln();
                    err.push((got - f64::from(c[k])).abs());
                }
            }
            for (y, o) in ys.chunks_exact(l).zip(out.chunks_exact_mut(l)) {
                // SAFETY: both chunks hold LANES values.
                unsafe { s.store(o.as_mut_ptr(), vector::ln1p(s, &t, s.load(y.as_ptr()))) };
            }
            (err, out)
        }
    }

    #[test]
    fn vector_pieces_match_f64_at_every_level() {
        // 2^n·2^f against exp in f64, over the whole pre-activation range
        let mut xs: Vec<f32> = Vec::new();
        let mut x = -6000.0f32;
        while x < 6000.0 {
            xs.push(x);
            x += 0.0937;
        }
        xs.truncate(xs.len() / 16 * 16);
        // ln(1 + y) over [0, 1], dense near 0 and near 1
        let mut ys: Vec<f32> = (0..200_000).map(|i| i as f32 / 200_000.0).collect();
        ys.extend((0..2000).map(|i| 1e-30f32 * 1.05f32.powi(i)).filter(|y| *y <= 1.0));
        ys.extend((0..64).map(|i| 1.0 - i as f32 * f32::EPSILON / 2.0));
        ys.truncate(ys.len() / 16 * 16);
        for level in fastreg_simd::available() {
            let (err, out) = pieces_at(level, &xs, &ys);
            let worst_e = err.iter().copied().fold(0f64, f64::max);
            let mut worst_l = 0f64;
            for (y, o) in ys.iter().zip(&out) {
                let want = f64::from(*y).ln_1p();
                if want > 0.0 {
                    worst_l = worst_l.max((f64::from(*o) - want).abs() / want);
                } else {
                    assert_eq!(*o, 0.0);
                }
            }
            // ln of a relative error: 3·10⁻⁷ is about 2.5 ulp; the scalar level rounds `u·inv − 1`
            // before the subtraction (no FMA), 2·10⁻⁶ relative at worst
            let tol_l = if level == fastreg_simd::Level::Scalar { 2.5e-6 } else { 3e-7 };
            assert!(worst_e < 3e-7 && worst_l < tol_l, "{level}: exp factors {worst_e:e}, ln1p {worst_l:e}");
        }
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
