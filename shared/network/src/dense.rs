//! `relu(x · Wᵀ + b)` for the encoder's conv + BN + ReLU layers, fused: weights are transposed once at
//! load (`Linear::wt`, `[in × out]`), so a call packs nothing, and bias + ReLU are applied in registers
//! before the single store. No GEMM crate offers prepacked weights with a fused epilogue, and at these
//! shapes (k = 16…384, n = 32…256, a few thousand rows) packing and the separate bias pass cost as much
//! as the products (`docs/RESULTS.md`, the encoder). One register-blocked kernel over
//! [`fastreg_simd::Simd`]: R rows × J vectors of accumulators, one broadcast per row and k; the tile
//! shapes fit each level's register file (AVX-512 and NEON 32 vector registers, AVX2 16).

use fastreg_simd::{Scalar, Simd};

use crate::model::Linear;

/// `dst[rows × out] = relu(src[rows × inp] · Wᵀ + b)`, both row-major with strides `inp` and `out`.
pub(crate) fn dense_relu(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32]) {
    dense(l, src, rows, dst, true)
}

/// `dst = src · Wᵀ + b`, ReLU applied when `relu`.
pub(crate) fn dense(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32], relu: bool) {
    dense_at(fastreg_simd::active(), l, src, rows, dst, relu)
}

/// [`dense`] at a given SIMD level (the equivalence tests).
pub(crate) fn dense_at(level: fastreg_simd::Level, l: &Linear, src: &[f32], rows: usize, dst: &mut [f32], relu: bool) {
    assert!(
        src.len() >= rows * l.inp && dst.len() >= rows * l.out && l.wt.len() == l.inp * l.out && l.b.len() == l.out,
        "dense: {rows} rows of {} → {} from {} values into {}",
        l.inp,
        l.out,
        src.len(),
        dst.len()
    );
    // SAFETY: f32 → MaybeUninit<f32> is a valid view; the kernel writes only initialised values.
    let dst = unsafe { &mut *(dst as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]) };
    product_at(level, src, rows, l.inp, &l.wt, l.out, Some(&l.b), relu, dst, l.out)
}

/// `c[rows × n] = a[rows × k] · bt[k × n]` (row-major, no bias) into memory that need not be
/// initialised (the trainer's products with a layer's `Wᵀ` or `W`).
pub(crate) fn product_uninit(
    a: &[f32],
    rows: usize,
    k: usize,
    bt: &[f32],
    n: usize,
    c: &mut [std::mem::MaybeUninit<f32>],
) {
    product(a, rows, k, bt, n, None, false, c, n)
}

fastreg_simd::dispatch! {
    /// `c[rows × n] = a[rows × k] · wt[k × n]` (+ b, then ReLU, as asked), all row-major: column
    /// panels of J vectors, the last narrower, and the columns past the last whole vector one at a
    /// time. `c` has row stride `ldc` ≥ n and is only written, so it need not be initialised.
    pub(crate) fn product / product_at <S>(s, a: &[f32], rows: usize, k: usize, wt: &[f32], n: usize, b: Option<&[f32]>, relu: bool, c: &mut [std::mem::MaybeUninit<f32>], ldc: usize) {
        assert!(
            a.len() >= rows * k
                && wt.len() >= k * n
                && ldc >= n
                && (rows == 0 || c.len() >= (rows - 1) * ldc + n)
                && b.is_none_or(|b| b.len() >= n),
            "product: {rows}×{k} · {k}×{n} into {}",
            c.len()
        );
        let (a, wt, b, c) = (a.as_ptr(), wt.as_ptr(), b.map(<[f32]>::as_ptr), c.as_mut_ptr().cast::<f32>());
        let l = S::LANES;
        let mut c0 = 0;
        while c0 + l <= n {
            let j = ((n - c0) / l).min(4);
            // SAFETY: c0 + j·LANES ≤ n, so every weight, bias and output access stays in its row.
            let step = unsafe {
                let (w, b, c) = (wt.add(c0), b.map(|b| b.add(c0)), c.add(c0));
                match (l, j) {
                    (8, 1) | (1, 1..=3) => {
                        panel::<S, 12, 1>(s, a, k, rows, w, n, b, relu, c, ldc);
                        1
                    }
                    (8, _) => {
                        panel::<S, 6, 2>(s, a, k, rows, w, n, b, relu, c, ldc);
                        2
                    }
                    (1, _) => {
                        panel::<S, 4, 4>(s, a, k, rows, w, n, b, relu, c, ldc);
                        4
                    }
                    (_, 4) => {
                        panel::<S, 6, 4>(s, a, k, rows, w, n, b, relu, c, ldc);
                        4
                    }
                    (_, 3) => {
                        panel::<S, 8, 3>(s, a, k, rows, w, n, b, relu, c, ldc);
                        3
                    }
                    (_, 2) => {
                        panel::<S, 12, 2>(s, a, k, rows, w, n, b, relu, c, ldc);
                        2
                    }
                    _ => {
                        panel::<S, 24, 1>(s, a, k, rows, w, n, b, relu, c, ldc);
                        1
                    }
                }
            };
            c0 += l * step;
        }
        // the remaining columns, one at a time
        while c0 < n {
            // SAFETY: column c0 < n of every row.
            unsafe { panel::<Scalar, 4, 1>(Scalar, a, k, rows, wt.add(c0), n, b.map(|b| b.add(c0)), relu, c.add(c0), ldc) };
            c0 += 1;
        }
    }
}

/// All rows of one column panel: full tiles of R rows, then single rows.
#[inline(always)]
unsafe fn panel<S: Simd, const R: usize, const J: usize>(
    s: S,
    a: *const f32,
    k: usize,
    rows: usize,
    w: *const f32,
    ldw: usize,
    b: Option<*const f32>,
    relu: bool,
    c: *mut f32,
    ldc: usize,
) {
    let mut r0 = 0;
    // SAFETY (both loops): rows r0..r0 + R (or r0) exist in `a` and `c`.
    while r0 + R <= rows {
        unsafe { tile::<S, R, J>(s, a.add(r0 * k), k, w, ldw, b, relu, c.add(r0 * ldc), ldc) };
        r0 += R;
    }
    while r0 < rows {
        unsafe { tile::<S, 1, J>(s, a.add(r0 * k), k, w, ldw, b, relu, c.add(r0 * ldc), ldc) };
        r0 += 1;
    }
}

/// R rows × J·LANES columns: `c = a · w + b` (then `max(·, 0)` if `relu`) with R·J accumulators in
/// registers.
#[inline(always)]
unsafe fn tile<S: Simd, const R: usize, const J: usize>(
    s: S,
    a: *const f32,
    k: usize,
    w: *const f32,
    ldw: usize,
    b: Option<*const f32>,
    relu: bool,
    c: *mut f32,
    ldc: usize,
) {
    let mut acc = [[s.splat(0.0); J]; R];
    for kk in 0..k {
        // SAFETY: kk < k rows of the transposed weights, J vectors of the panel; row r < R of a.
        unsafe {
            let wv: [S::F; J] = std::array::from_fn(|j| s.load(w.add(kk * ldw + S::LANES * j)));
            for (r, accr) in acc.iter_mut().enumerate() {
                let av = s.splat(*a.add(r * k + kk));
                for (x, wj) in accr.iter_mut().zip(&wv) {
                    *x = s.mul_add(av, *wj, *x);
                }
            }
        }
    }
    let zero = s.splat(0.0);
    for (r, accr) in acc.iter().enumerate() {
        for (j, x) in accr.iter().enumerate() {
            // SAFETY: vector j of row r of the tile lies inside the output panel.
            unsafe {
                let v = match b {
                    Some(b) => s.add(*x, s.load(b.add(S::LANES * j))),
                    None => *x,
                };
                let v = if relu { s.max(v, zero) } else { v };
                s.store(c.add(r * ldc + S::LANES * j), v);
            }
        }
    }
}

/// Rows per task of [`par_dense`].
const PAR_ROWS: usize = 64;

/// [`dense`] with the rows split over the rayon pool (each row is computed the same way whichever
/// task takes it, so the result does not depend on the split).
pub(crate) fn par_dense(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32], relu: bool) {
    use rayon::prelude::*;
    let (k, n) = (l.inp, l.out);
    if rows <= PAR_ROWS || k == 0 || n == 0 {
        return dense(l, src, rows, dst, relu);
    }
    dst[..rows * n]
        .par_chunks_mut(PAR_ROWS * n)
        .zip(src[..rows * k].par_chunks(PAR_ROWS * k))
        .for_each(|(d, s)| dense(l, s, s.len() / k, d, relu));
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    #[test]
    fn fused_layer_equals_the_plain_product_for_every_panel_width_row_tail_and_split() {
        let mut r = SplitMix::new(4);
        for (k, n) in [(16, 32), (32, 64), (67, 64), (128, 256), (384, 256), (3, 48), (5, 20), (7, 3), (9, 41), (0, 24)]
        {
            let w: Vec<f32> = (0..n * k).map(|_| r.normal() as f32).collect();
            let b: Vec<f32> = (0..n).map(|_| r.normal() as f32).collect();
            let l = Linear::new(k, n, w.clone(), b.clone());
            for rows in [1, 5, 6, 13, 25, 97, 300] {
                let x: Vec<f32> = (0..rows * k).map(|_| r.normal() as f32).collect();
                for (relu, level) in
                    [true, false].into_iter().flat_map(|r| fastreg_simd::available().into_iter().map(move |l| (r, l)))
                {
                    let mut got = vec![f32::NAN; rows * n];
                    dense_at(level, &l, &x, rows, &mut got, relu);
                    if level == fastreg_simd::active() {
                        let mut par = vec![f32::NAN; rows * n];
                        par_dense(&l, &x, rows, &mut par, relu);
                        assert_eq!(got, par, "{k}×{n}, {rows} rows: the split changed the result");
                    }
                    for i in 0..rows {
                        for o in 0..n {
                            let want = (0..k).map(|q| f64::from(x[i * k + q]) * f64::from(w[o * k + q])).sum::<f64>()
                                + f64::from(b[o]);
                            let want = if relu { want.max(0.0) } else { want };
                            let g = f64::from(got[i * n + o]);
                            assert!(
                                (g - want).abs() < 1e-4 * (1.0 + want.abs()),
                                "{level}: {k}×{n}, row {i}: {g} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;

    fastreg_simd::dispatch! {
        /// FMA throughput on one thread: 12 independent accumulator vectors, `iters` rounds.
        fn fma_peak / fma_peak_at <S>(s, iters: usize) -> (f32, usize) {
            let (a, b) = (s.splat(0.999_9), s.splat(1e-7));
            let mut acc = [s.splat(1.0); 12];
            for _ in 0..iters {
                for x in acc.iter_mut() {
                    *x = s.mul_add(*x, a, b);
                }
            }
            let mut out = vec![0f32; S::LANES];
            let mut sum = 0.0;
            for x in acc {
                // SAFETY: `out` holds LANES values.
                unsafe { s.store(out.as_mut_ptr(), x) };
                sum += out[0];
            }
            (sum, S::LANES)
        }
    }

    #[test]
    #[ignore = "timing probe: cargo test --release -p fastreg-network dense::timing -- --ignored --nocapture"]
    fn share_of_the_fma_peak() {
        let mut r = fastreg_registration::rng::SplitMix::new(1);
        let (rows, k, n) = (2048, 128, 128);
        let w: Vec<f32> = (0..n * k).map(|_| r.normal() as f32).collect();
        let l = Linear::new(k, n, w, vec![0.0; n]);
        let x: Vec<f32> = (0..rows * k).map(|_| r.normal() as f32).collect();
        let mut y = vec![0f32; rows * n];
        for level in fastreg_simd::available().into_iter().chain(fastreg_simd::available()) {
            let iters = 2_000_000;
            let t = std::time::Instant::now();
            let (sum, lanes) = fma_peak_at(level, iters);
            let peak = 2.0 * 12.0 * lanes as f64 * iters as f64 / t.elapsed().as_secs_f64() / 1e9;
            let reps = 20;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                dense_at(level, &l, &x, rows, &mut y, true);
            }
            let got = 2.0 * (rows * k * n * reps) as f64 / t.elapsed().as_secs_f64() / 1e9;
            eprintln!(
                "{level}: FMA peak {peak:.1} GFLOP/s, dense {rows}×{k}×{n} {got:.1} GFLOP/s = {:.0} % of peak ({sum})",
                100.0 * got / peak
            );
        }
    }
}
