//! Every operation at every level this CPU runs, against its plain definition.

use crate::{Level, available};

crate::dispatch! {
    /// Applies each operation lane-wise over `a`, `b` (lengths a multiple of 16) and returns the
    /// results in order, with the level's lane count.
    fn ops / ops_at <S>(s, a: &[f32], b: &[f32], idx: &[u32]) -> (usize, Vec<Vec<f32>>, Vec<Vec<u32>>) {
        let n = a.len();
        let (mut f, mut u) = (vec![vec![0f32; n]; 16], vec![vec![0u32; n]; 8]);
        let mut t = [0f32; 32];
        for (k, v) in t.iter_mut().enumerate() {
            *v = k as f32 * 0.5 - 3.0;
        }
        let lut = s.lut_new(&t);
        let mut k = 0;
        while k + S::LANES <= n {
            // SAFETY: k + LANES ≤ n for every buffer.
            unsafe {
                let (x, y) = (s.load(a.as_ptr().add(k)), s.load(b.as_ptr().add(k)));
                let i = s.load_u(idx.as_ptr().add(k));
                let p = s.mul(x, y);
                let outs = [
                    s.add(x, y),
                    s.sub(x, y),
                    p,
                    s.mul_add(x, y, y),
                    s.mul_sub(x, y, y),
                    s.neg_mul_add(x, y, y),
                    s.prod_err(x, y, p),
                    s.max(x, y),
                    s.min(x, y),
                    s.round(x),
                    s.scale_pow2(y, s.round(s.mul(x, s.splat(40.0)))),
                    s.recip(y),
                    s.lut(&lut, i),
                    s.splat(7.5),
                    s.scale_pow2_normal(y, s.round(s.mul(x, s.splat(12.0)))),
                    s.select_neg(x, x, y),
                ];
                for (o, v) in f.iter_mut().zip(outs) {
                    s.store(o.as_mut_ptr().add(k), v);
                }
                let (xb, yb) = (s.to_bits(x), s.to_bits(y));
                let uo = [
                    s.add_u(xb, s.iota()),
                    s.xor_u(xb, yb),
                    s.or_u(xb, yb),
                    s.sign_smear(xb),
                    s.shr_u(xb, 18),
                    s.splat_u(9),
                ];
                for (o, v) in u.iter_mut().zip(uo) {
                    let mut tmp = vec![0u32; S::LANES];
                    // the compress writes whole vectors; go through a temporary to keep lanes apart
                    std::ptr::copy_nonoverlapping(&v as *const S::U as *const u32, tmp.as_mut_ptr(), S::LANES);
                    o[k..k + S::LANES].copy_from_slice(&tmp);
                }
                // masks as 0/1 per lane, and a compress of the indices by `x < y`
                let (le, lt) = (s.le_u(xb, yb), s.lt(x, y));
                for l in 0..S::LANES {
                    u[6][k + l] = ((le >> l) & 1) as u32;
                    u[7][k + l] = ((lt >> l) & 1) as u32;
                }
                let mut packed = vec![u32::MAX; S::LANES];
                let c = s.compress_store(lt, s.add_u(s.iota(), s.splat_u(k as u32)), packed.as_mut_ptr());
                assert_eq!(c, lt.count_ones() as usize);
                let want: Vec<u32> = (0..S::LANES as u32).filter(|l| (lt >> l) & 1 == 1).map(|l| l + k as u32).collect();
                assert_eq!(&packed[..c], &want[..], "compress at {k}");
            }
            k += S::LANES;
        }
        (S::LANES, f, u)
    }
}

fn inputs() -> (Vec<f32>, Vec<f32>, Vec<u32>) {
    let mut r = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        r ^= r << 13;
        r ^= r >> 7;
        r ^= r << 17;
        r
    };
    let n = 4096;
    let mut a: Vec<f32> = (0..n).map(|_| (next() % 20_000) as f32 / 1000.0 - 10.0).collect();
    let b: Vec<f32> = (0..n).map(|_| (next() % 19_000) as f32 / 1000.0 + 0.5).collect();
    // ties for `round`, negatives for the sign smear, equal pairs for the comparisons
    a[..8].copy_from_slice(&[0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 3.0, -0.0]);
    a[8] = b[8];
    let idx = (0..n).map(|_| (next() % 32) as u32).collect();
    (a, b, idx)
}

#[test]
fn every_operation_matches_its_definition_at_every_level() {
    let (a, b, idx) = inputs();
    let levels = available();
    assert!(levels.contains(&Level::Scalar));
    for &level in &levels {
        let (lanes, f, u) = ops_at(level, &a, &b, &idx);
        assert_eq!(lanes, level.lanes(), "{level}");
        for i in 0..a.len() {
            let (x, y) = (a[i], b[i]);
            let p = x * y;
            let exact = |v: f64| v as f32;
            let want = [
                x + y,
                x - y,
                p,
                exact(f64::from(x) * f64::from(y) + f64::from(y)),
                exact(f64::from(x) * f64::from(y) - f64::from(y)),
                exact(f64::from(y) - f64::from(x) * f64::from(y)),
                exact(f64::from(x) * f64::from(y) - f64::from(p)),
                x.max(y),
                x.min(y),
                x.round_ties_even(),
                exact(f64::from(y) * 2f64.powi((x * 40.0).round_ties_even() as i32)),
                1.0 / y,
                (idx[i] as f32) * 0.5 - 3.0,
                7.5,
                exact(f64::from(y) * 2f64.powi((x * 12.0).round_ties_even() as i32)),
                if x.is_sign_negative() { x } else { y },
            ];
            for (o, w) in want.iter().enumerate() {
                let g = f[o][i];
                // the scalar level rounds the fused forms twice: one ulp of the larger term
                let tol = match o {
                    3..=5 if level == Level::Scalar => 2.0 * f32::EPSILON * (x * y).abs().max(y.abs()),
                    11 => 2.0 * f32::EPSILON * w.abs(),
                    _ => 0.0,
                };
                assert!(g == *w || (g - w).abs() <= tol, "{level}: op {o} lane {i} ({x}, {y}): {g} vs {w}");
            }
            let (xb, yb) = (x.to_bits(), y.to_bits());
            let uw = [
                xb.wrapping_add((i % lanes) as u32),
                xb ^ yb,
                xb | yb,
                ((xb as i32) >> 31) as u32,
                xb >> 18,
                9,
                u32::from(xb <= yb),
                u32::from(x < y),
            ];
            for (o, w) in uw.iter().enumerate() {
                assert_eq!(u[o][i], *w, "{level}: integer op {o} lane {i}");
            }
        }
    }
}

#[test]
fn scale_pow2_saturates_like_the_exact_value() {
    for level in available() {
        let x: Vec<f32> = (0..64).map(|i| 0.75 + i as f32 / 128.0).collect();
        let n: Vec<f32> =
            (0..64).map(|i| [-5000.0, -300.0, -150.0, -126.0, 0.0, 127.0, 129.0, 6000.0][i % 8]).collect();
        let got = scale_at(level, &x, &n, false);
        for i in 0..64 {
            let want = (f64::from(x[i]) * 2f64.powf(f64::from(n[i]))) as f32;
            let ok =
                got[i] == want || (want != 0.0 && want.is_finite() && want.abs() < f32::MIN_POSITIVE && got[i] == 0.0);
            assert!(ok, "{level}: {} · 2^{} = {} vs {want}", x[i], n[i], got[i]);
        }
    }
}

/// The one-product scale: exact wherever the result is normal, 0 at 2⁻¹²⁷ and below, the exponent
/// capped at 127.
#[test]
fn scale_pow2_normal_is_exact_where_the_result_is_normal() {
    for level in available() {
        let x: Vec<f32> = (0..64).map(|i| 0.75 + i as f32 / 128.0).collect();
        let n: Vec<f32> = (0..64).map(|i| [-5000.0, -127.0, -126.0, -125.0, -1.0, 0.0, 126.0, 300.0][i % 8]).collect();
        let got = scale_at(level, &x, &n, true);
        for i in 0..64 {
            let e = n[i].clamp(-127.0, 127.0);
            let want = if e <= -127.0 { 0.0 } else { (f64::from(x[i]) * 2f64.powf(f64::from(e))) as f32 };
            let ok = got[i] == want || (want.abs() < f32::MIN_POSITIVE && got[i].abs() < f32::MIN_POSITIVE);
            assert!(ok, "{level}: {} · 2^{} = {} vs {want}", x[i], n[i], got[i]);
        }
    }
}

crate::dispatch! {
    /// `x · 2ⁿ` lane-wise by `scale_pow2`, or by `scale_pow2_normal` when `normal`.
    fn scale / scale_at <S>(s, x: &[f32], n: &[f32], normal: bool) -> Vec<f32> {
        let mut out = vec![0f32; x.len()];
        for k in (0..x.len()).step_by(S::LANES) {
            // SAFETY: the lengths are multiples of 16.
            unsafe {
                let (x, n) = (s.load(x.as_ptr().add(k)), s.load(n.as_ptr().add(k)));
                let v = if normal { s.scale_pow2_normal(x, n) } else { s.scale_pow2(x, n) };
                s.store(out.as_mut_ptr().add(k), v);
            }
        }
        out
    }
}

#[test]
fn an_unsupported_request_runs_a_supported_level() {
    // every level may be asked for; the dispatch caps it
    let (a, b, idx) = inputs();
    for level in Level::ALL {
        let (lanes, _, _) = ops_at(level, &a[..64], &b[..64], &idx[..64]);
        assert_eq!(lanes, level.capped().lanes());
    }
}
