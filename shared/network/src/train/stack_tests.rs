use super::*;
use crate::train::ops::{
    batchnorm_train_act, batchnorm_train_act_backward, linear, linear_backward, segment_max, segment_max_backward,
};
use fastreg_registration::rng::SplitMix;

fn close(name: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= 1e-10 * scale, "{name}[{i}]: {g} vs {w}");
    }
}

/// The fused stack gives what the unfused ops give, over several chunks, with groups straddling
/// chunk boundaries, multiplicities, an empty group, and with and without d`x0`.
#[test]
fn fused_stack_equals_the_plain_ops() {
    let mut r = SplitMix::new(11);
    let mut u = |n: usize| -> Vec<f64> { (0..n).map(|_| r.unit() * 2.0 - 1.0).collect() };
    let ch = [5usize, 7, 6, 9];
    let w: Vec<Vec<f64>> = (0..3).map(|k| u(ch[k + 1] * ch[k])).collect();
    let gamma: Vec<Vec<f64>> = (0..3).map(|k| u(ch[k + 1]).iter().map(|v| 0.2 + v.abs()).collect()).collect();
    let beta: Vec<Vec<f64>> = (0..3).map(|k| u(ch[k + 1])).collect();
    let layers: Vec<Layer<f64>> =
        (0..3).map(|k| Layer { w: &w[k], gamma: &gamma[k], beta: &beta[k], inp: ch[k], out: ch[k + 1] }).collect();
    // groups of 1..=13 rows, one empty, about 2.5 chunks in all
    let mut seg = vec![0usize];
    let mut g = 0;
    while *seg.last().unwrap_or(&0) < 2 * ROW_CHUNK + ROW_CHUNK / 2 {
        let len = if g == 40 { 0 } else { 1 + (g * 7) % 13 };
        seg.push(seg[seg.len() - 1] + len);
        g += 1;
    }
    let rows = seg[seg.len() - 1];
    let groups = seg.len() - 1;
    let x0 = u(rows * ch[0]);
    let mult: Vec<f64> = (0..rows).map(|i| if i % 5 == 0 { 3.0 } else { 1.0 }).collect();
    let dout = u(groups * ch[3]);
    let eps = 1e-5;

    let fwd = forward(&x0, None, &mult, &layers, &seg, eps);
    // the plain chain
    let (mut x, mut caches, mut ys) = (x0.clone(), Vec::new(), vec![x0.clone()]);
    for (k, l) in layers.iter().enumerate() {
        let h = linear(&x, rows, l.w, None, l.inp, l.out);
        close(&format!("h{k}"), &fwd.layers[k].h, &h);
        let (y, cache) = batchnorm_train_act(&h, l.out, Some(&mult), l.gamma, l.beta, eps, true);
        let (a, b) = (&fwd.layers[k].stats, &cache.stats);
        close(&format!("mean{k}"), &a.mean, &b.mean);
        close(&format!("var{k}"), &a.var, &b.var);
        assert_eq!(a.count, b.count);
        caches.push(cache);
        ys.push(y.clone());
        x = y;
    }
    let (out, arg) = segment_max(&x, ch[3], &seg);
    close("max", &fwd.out, &out);
    assert_eq!(fwd.arg, arg, "winning rows");

    for need_dx0 in [false, true] {
        let (grads, dx0) = backward(&x0, &mult, &layers, &seg, &fwd, &dout, need_dx0);
        let mut dy = segment_max_backward(&dout, ch[3], &arg, &seg, rows);
        for k in (0..3).rev() {
            let l = &layers[k];
            let (dh, dg, db) = batchnorm_train_act_backward(&dy, l.out, Some(&mult), l.gamma, Some(l.beta), &caches[k]);
            close(&format!("dgamma{k}"), &grads[k].dgamma, &dg);
            close(&format!("dbeta{k}"), &grads[k].dbeta, &db);
            let (dx, dw, _) = linear_backward(&ys[k], &dh, rows, l.w, l.inp, l.out);
            close(&format!("dw{k}"), &grads[k].dw, &dw);
            dy = dx;
        }
        match dx0 {
            Some(d) => close("dx0", &d, &dy),
            None => assert!(!need_dx0, "dx0 asked for but not returned"),
        }
    }

    // gathered mode: rows `[rel | f_src]` with the first layer's feature part computed per point
    let (npts, (c0, c1)) = (50, (ch[0], ch[1]));
    let fpts = u(npts * 2);
    let rel = u(rows * 3);
    let src: Vec<u32> = (0..rows).map(|r| ((r * 7) % npts) as u32).collect();
    let full: Vec<f64> = (0..rows)
        .flat_map(|r| {
            let s = src[r] as usize;
            rel[r * 3..r * 3 + 3].iter().chain(&fpts[s * 2..s * 2 + 2]).copied().collect::<Vec<_>>()
        })
        .collect();
    let wx: Vec<f64> = w[0].chunks(c0).flat_map(|row| row[..3].to_vec()).collect();
    let wf: Vec<f64> = w[0].chunks(c0).flat_map(|row| row[3..].to_vec()).collect();
    let pf = linear(&fpts, npts, &wf, None, 2, c1);
    let mut lg = layers.clone();
    lg[0] = Layer { w: &wx, inp: 3, ..layers[0] };
    let fg = forward(&rel, Some(Gathered { src: &src, pf: &pf }), &mult, &lg, &seg, eps);
    let fp = forward(&full, None, &mult, &layers, &seg, eps);
    close("gathered h0", &fg.layers[0].h, &fp.layers[0].h);
    close("gathered max", &fg.out, &fp.out);
    let (gg, dh0) = backward(&rel, &mult, &lg, &seg, &fg, &dout, true);
    let (gp, dfull) = backward(&full, &mult, &layers, &seg, &fp, &dout, true);
    let dwx_plain: Vec<f64> = gp[0].dw.chunks(c0).flat_map(|row| row[..3].to_vec()).collect();
    close("gathered dW_x", &gg[0].dw, &dwx_plain);
    for k in 1..3 {
        close(&format!("gathered dw{k}"), &gg[k].dw, &gp[k].dw);
    }
    // the returned dh of the first layer times W is the plain d(rows)
    let (dh0, dfull) = (dh0.unwrap_or_default(), dfull.unwrap_or_default());
    let w0t: Vec<f64> = (0..c0 * c1).map(|i| w[0][(i % c1) * c0 + i / c1]).collect();
    close("gathered d(rows)", &linear(&dh0, rows, &w0t, None, c1, c0), &dfull);
}
