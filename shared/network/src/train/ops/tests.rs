use super::*;
use fastreg_registration::rng::SplitMix;

fn rand(n: usize, r: &mut SplitMix) -> Vec<f64> {
    (0..n).map(|_| r.unit() * 2.0 - 1.0).collect()
}

/// Central differences of a scalar function against an analytic gradient.
fn check(name: &str, x: &[f64], grad: &[f64], f: &dyn Fn(&[f64]) -> f64) {
    let h = 1e-6;
    let mut worst = 0f64;
    for i in 0..x.len() {
        let mut a = x.to_vec();
        let mut b = x.to_vec();
        a[i] += h;
        b[i] -= h;
        let num = (f(&a) - f(&b)) / (2.0 * h);
        let err = (num - grad[i]).abs() / (1e-6 + num.abs().max(grad[i].abs()));
        worst = worst.max(if num.abs().max(grad[i].abs()) < 1e-7 { 0.0 } else { err });
    }
    assert!(worst < 1e-4, "{name}: worst relative gradient error {worst:e}");
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[test]
fn gemm_uninit_equals_gemm() {
    let mut r = SplitMix::new(5);
    for (m, k, n) in [(7, 5, 3), (1, 1, 1), (4, 0, 3), (0, 3, 2)] {
        let a: Vec<f32> = (0..m * k).map(|_| r.unit() as f32 - 0.5).collect();
        let b: Vec<f32> = (0..k * n).map(|_| r.unit() as f32 - 0.5).collect();
        // b read transposed (n×k stored), as the linear layers do
        let mut want = vec![f32::NAN; m * n];
        f32::gemm(m, k, n, &a, &b, 1, k as isize, &mut want, false);
        let mut got = vec![MaybeUninit::new(f32::NAN); m * n];
        f32::gemm_uninit(m, k, n, &a, &b, 1, k as isize, &mut got);
        // SAFETY: every element was initialised (to NaN) before the call.
        let got: Vec<f32> = got.iter().map(|v| unsafe { v.assume_init() }).collect();
        if k == 0 {
            assert!(got.iter().all(|&v| v == 0.0));
        } else {
            assert_eq!(got, want, "{m}×{k}×{n}");
        }
    }
}

#[test]
fn gemm_kn_uninit_equals_gemm() {
    let mut r = SplitMix::new(6);
    for (m, k, n) in [(7, 5, 16), (1, 3, 64), (13, 32, 48), (1030, 16, 32), (9, 64, 20), (4, 0, 16), (0, 3, 32)] {
        let a: Vec<f32> = (0..m * k).map(|_| r.unit() as f32 - 0.5).collect();
        let bt: Vec<f32> = (0..k * n).map(|_| r.unit() as f32 - 0.5).collect();
        let mut want = vec![f32::NAN; m * n];
        f32::gemm(m, k, n, &a, &bt, n as isize, 1, &mut want, false);
        let mut got = vec![MaybeUninit::new(f32::NAN); m * n];
        f32::gemm_kn_uninit(m, k, n, &a, &bt, &mut got);
        // SAFETY: every element was initialised (to NaN) before the call.
        let got: Vec<f32> = got.iter().map(|v| unsafe { v.assume_init() }).collect();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let w = if k == 0 { 0.0 } else { *w };
            assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{m}×{k}×{n} [{i}]: {g} vs {w}");
        }
    }
}

#[test]
fn linear_gradients() {
    let mut r = SplitMix::new(1);
    let (rows, inp, out) = (7, 5, 4);
    let (x, w, b, up) =
        (rand(rows * inp, &mut r), rand(out * inp, &mut r), rand(out, &mut r), rand(rows * out, &mut r));
    let (dx, dw, db) = linear_backward(&x, &up, rows, &w, inp, out);
    check("linear dx", &x, &dx, &|x| dot(&linear(x, rows, &w, Some(&b), inp, out), &up));
    check("linear dW", &w, &dw, &|w| dot(&linear(&x, rows, w, Some(&b), inp, out), &up));
    check("linear db", &b, &db, &|b| dot(&linear(&x, rows, &w, Some(b), inp, out), &up));
}

#[test]
fn batchnorm_gradients_with_multiplicities_equal_the_expanded_batch() {
    let mut r = SplitMix::new(2);
    let (rows, c) = (6, 3);
    let x = rand(rows * c, &mut r);
    let mult = vec![1.0, 3.0, 1.0, 2.0, 1.0, 4.0];
    let (g, b, up) = (rand(c, &mut r), rand(c, &mut r), rand(rows * c, &mut r));
    let f = |x: &[f64], g: &[f64], b: &[f64]| {
        // Σ_u up_u·y_u is the virtual batch's loss when the copies of row u share the upstream
        // gradient up_u between them (all copies have the same output)
        let (y, _) = batchnorm_train(x, c, Some(&mult), g, b, 1e-5);
        dot(&y, &up)
    };
    let (_, cache) = batchnorm_train(&x, c, Some(&mult), &g, &b, 1e-5);
    let (dx, dg, db) = batchnorm_train_backward(&up, c, Some(&mult), &g, &cache);
    check("bn dγ", &g, &dg, &|g| f(&x, g, &b));
    check("bn dβ", &b, &db, &|b| f(&x, &g, b));
    check("bn dx", &x, &dx, &|x| f(x, &g, &b));
    // multiplicities equal the explicit duplicated batch
    let mut xe = Vec::new();
    for (k, m) in mult.iter().enumerate() {
        for _ in 0..*m as usize {
            xe.extend_from_slice(&x[k * c..(k + 1) * c]);
        }
    }
    let (ye, ce) = batchnorm_train(&xe, c, None, &g, &b, 1e-5);
    let (y, cm) = batchnorm_train(&x, c, Some(&mult), &g, &b, 1e-5);
    assert!((ce.stats.mean[1] - cm.stats.mean[1]).abs() < 1e-12 && (ce.stats.var[2] - cm.stats.var[2]).abs() < 1e-12);
    assert!((ye[3 * c] - y[c]).abs() < 1e-12);
}

#[test]
fn relu_max_and_normalise_gradients() {
    let mut r = SplitMix::new(3);
    let c = 4;
    let seg = vec![0, 3, 3, 7, 8];
    let x = rand(8 * c, &mut r);
    let up = rand(4 * c, &mut r);
    let (_, arg) = segment_max(&x, c, &seg);
    let dx = segment_max_backward(&up, c, &arg, &seg, 8);
    check("segment max", &x, &dx, &|x| dot(&segment_max(x, c, &seg).0, &up));
    let x = rand(5 * c, &mut r);
    let up = rand(5 * c, &mut r);
    let dx = l2_normalise_backward(&x, &up, c);
    check("l2 normalise", &x, &dx, &|x| dot(&l2_normalise(x, c), &up));
    let mut y = x.clone();
    let mask = relu(&mut y);
    let mut d = up.clone();
    relu_backward(&mut d, &mask);
    check("relu", &x, &d, &|x| {
        let mut y = x.to_vec();
        relu(&mut y);
        dot(&y, &up)
    });
}

#[test]
fn gate_gradients() {
    let mut r = SplitMix::new(4);
    let (d, nt, ns) = (3, 4, 5);
    let edges: Vec<Vec<u32>> = vec![vec![0, 2, 4], vec![1], vec![], vec![3, 0]];
    let (af, as_, bf, bs) = (rand(nt * d, &mut r), rand(nt * d, &mut r), rand(ns * d, &mut r), rand(ns * d, &mut r));
    let up = rand(nt * d, &mut r);
    let (_, arg) = gate_max(&af, &as_, &bf, &bs, &edges, d);
    let [daf, das, dbf, dbs] = gate_max_backward(&af, &as_, &bf, &bs, &arg, &up, d, ns);
    let f = |a: &[f64], s: &[f64], b: &[f64], t: &[f64]| dot(&gate_max(a, s, b, t, &edges, d).0, &up);
    check("gate d af", &af, &daf, &|v| f(v, &as_, &bf, &bs));
    check("gate d as", &as_, &das, &|v| f(&af, v, &bf, &bs));
    check("gate d bf", &bf, &dbf, &|v| f(&af, &as_, v, &bs));
    check("gate d bs", &bs, &dbs, &|v| f(&af, &as_, &bf, v));
}

#[test]
fn match_loss_gradients_and_identity() {
    let mut r = SplitMix::new(5);
    let (d, n0, n1) = (4, 6, 7);
    let f0 = l2_normalise(&rand(n0 * d, &mut r), d);
    let f1 = l2_normalise(&rand(n1 * d, &mut r), d);
    let gt = vec![Some(2), None, Some(0), Some(6), None, Some(2)];
    let t = 0.5; // a soft temperature keeps finite differences well conditioned
    let (loss, grad, npos) = match_loss(&f0, &f1, d, &gt, t, 10.0, true).expect("has positives");
    let (df0, df1) = grad.expect("asked for");
    assert_eq!(npos, 4);
    check("match dF0", &f0, &df0, &|v| match_loss(v, &f1, d, &gt, t, 10.0, true).map_or(0.0, |x| x.0));
    check("match dF1", &f1, &df1, &|v| match_loss(&f0, v, d, &gt, t, 10.0, true).map_or(0.0, |x| x.0));
    // semantics §3: the negative term is (1 + loss_pos)/(N − 1) exactly
    let lpos = match_loss(&f0, &f1, d, &gt, t, 0.0, true).expect("pos").0;
    assert!((loss - (lpos + 10.0 * (1.0 + lpos) / (n1 as f64 - 1.0))).abs() < 1e-12);
    assert!(match_loss(&f0, &f1, d, &[None; 6], t, 10.0, true).is_none(), "no correspondence: skipped, not NaN");
    assert_eq!(match_loss(&f0, &f1, d, &gt, t, 10.0, false), Some((loss, None, npos)), "the loss alone, bit for bit");
    assert!(match_loss(&f0, &f1, d, &[None; 6], t, 10.0, false).is_none());
}
