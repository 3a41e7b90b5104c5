//! `relu(x · Wᵀ + b)` for the encoder's conv + BN + ReLU layers, fused: weights are transposed once at
//! load (`Linear::wt`, `[in × out]`), so a call packs nothing, and bias + ReLU are applied in registers
//! before the single store. No GEMM crate offers prepacked weights with a fused epilogue, and at these
//! shapes (k = 16…384, n = 32…256, a few thousand rows) packing and the separate bias pass cost as much
//! as the products (RESULTS, issue 3). AVX-512 runs a register-blocked kernel (rows × 16·J columns of
//! accumulators, one broadcast per row and k); other CPUs use `matrixmultiply` and a bias pass.

use crate::gemm::matmul_wt;
use crate::model::Linear;

/// `dst[rows × out] = relu(src[rows × inp] · Wᵀ + b)`, both row-major with strides `inp` and `out`.
pub(crate) fn dense_relu(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32]) {
    dense(l, src, rows, dst, true)
}

/// `dst = src · Wᵀ + b`, ReLU applied when `relu`.
pub(crate) fn dense(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32], relu: bool) {
    debug_assert!(src.len() >= rows * l.inp && dst.len() >= rows * l.out);
    #[cfg(target_arch = "x86_64")]
    if l.out.is_multiple_of(16) && l.wt.len() == l.inp * l.out && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F; the slices hold `rows` rows of `inp` / `out` values (asserted
        // in debug builds, sized by every caller from the same `rows`).
        unsafe {
            if relu { avx512::dense::<true>(l, src, rows, dst) } else { avx512::dense::<false>(l, src, rows, dst) }
        };
        return;
    }
    matmul_wt(src, rows, l.inp, &l.w, l.out, dst);
    for row in dst[..rows * l.out].chunks_mut(l.out) {
        for (v, b) in row.iter_mut().zip(&l.b) {
            *v += b;
            if relu {
                *v = v.max(0.0);
            }
        }
    }
}

/// `c[rows × n] = a[rows × k] · bt[k × n]` (row-major, no bias) into memory that need not be
/// initialised, through the register-tiled kernel; `false` (nothing written) where it does not apply
/// (no AVX-512, or `n` not a multiple of 16). The trainer's products with a layer's `Wᵀ` or `W`.
pub(crate) fn product_uninit(
    a: &[f32],
    rows: usize,
    k: usize,
    bt: &[f32],
    n: usize,
    c: &mut [std::mem::MaybeUninit<f32>],
) -> bool {
    assert!(a.len() >= rows * k && bt.len() >= k * n && c.len() >= rows * n, "product: {rows}×{k} · {k}×{n}");
    #[cfg(target_arch = "x86_64")]
    if n.is_multiple_of(16) && n > 0 && std::arch::is_x86_feature_detected!("avx512f") {
        if k == 0 {
            c[..rows * n].iter_mut().for_each(|v| {
                v.write(0.0);
            });
            return true;
        }
        // SAFETY: AVX-512F is present, n is a multiple of 16 and the lengths are asserted above; the
        // kernel only writes `c` (never reads it), so uninitialised memory is fine.
        unsafe {
            avx512::product::<false, false>(
                bt.as_ptr(),
                bt.as_ptr(),
                k,
                n,
                a.as_ptr(),
                rows,
                c.as_mut_ptr().cast::<f32>(),
            )
        };
        return true;
    }
    false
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

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use crate::model::Linear;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dense<const RELU: bool>(l: &Linear, src: &[f32], rows: usize, dst: &mut [f32]) {
        // SAFETY: `wt` is inp × out and `b` out long (checked by the caller); `src` and `dst` hold
        // `rows` rows (the caller's contract).
        unsafe {
            product::<true, RELU>(l.wt.as_ptr(), l.b.as_ptr(), l.inp, l.out, src.as_ptr(), rows, dst.as_mut_ptr())
        }
    }

    /// `c[rows × n] = a[rows × k] · wt[k × n]` (+ b, then ReLU, as asked), all row-major.
    ///
    /// # Safety
    /// AVX-512F; `wt` holds k·n values, `b` n (when BIAS), `a` rows·k and `c` rows·n; n is a multiple
    /// of 16.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn product<const BIAS: bool, const RELU: bool>(
        wt: *const f32,
        b: *const f32,
        k: usize,
        n: usize,
        a: *const f32,
        rows: usize,
        c: *mut f32,
    ) {
        let mut c0 = 0;
        // column panels of 64 (4 vectors), the last one narrower
        while c0 < n {
            let j = ((n - c0) / 16).min(4);
            // SAFETY: c0 + 16·j ≤ n, so every weight, bias and output access stays in its row.
            unsafe {
                let (w, b) = (wt.add(c0), if BIAS { b.add(c0) } else { b });
                match j {
                    4 => panel::<6, 4, BIAS, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    3 => panel::<8, 3, BIAS, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    2 => panel::<12, 2, BIAS, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    _ => panel::<24, 1, BIAS, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                }
            }
            c0 += 16 * j;
        }
    }

    /// All rows of one column panel: full tiles of R rows, then single rows.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel<const R: usize, const J: usize, const BIAS: bool, const RELU: bool>(
        a: *const f32,
        k: usize,
        rows: usize,
        w: *const f32,
        ldw: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut r0 = 0;
        // SAFETY (both loops): rows r0..r0 + R (or r0) exist in `a` and `c`.
        while r0 + R <= rows {
            unsafe { tile::<R, J, BIAS, RELU>(a.add(r0 * k), k, w, ldw, b, c.add(r0 * ldc), ldc) };
            r0 += R;
        }
        while r0 < rows {
            unsafe { tile::<1, J, BIAS, RELU>(a.add(r0 * k), k, w, ldw, b, c.add(r0 * ldc), ldc) };
            r0 += 1;
        }
    }

    /// R rows × 16·J columns: `c = a · w + b` (then `max(·, 0)` if RELU) with R·J accumulators in
    /// registers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile<const R: usize, const J: usize, const BIAS: bool, const RELU: bool>(
        a: *const f32,
        k: usize,
        w: *const f32,
        ldw: usize,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); J]; R];
        for kk in 0..k {
            // SAFETY: kk < k rows of the transposed weights, 16·J columns of the panel; row r < R of a.
            unsafe {
                let wv: [__m512; J] = std::array::from_fn(|j| _mm512_loadu_ps(w.add(kk * ldw + 16 * j)));
                for (r, accr) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*a.add(r * k + kk));
                    for (x, wj) in accr.iter_mut().zip(&wv) {
                        *x = _mm512_fmadd_ps(av, *wj, *x);
                    }
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, accr) in acc.iter().enumerate() {
            for (j, x) in accr.iter().enumerate() {
                // SAFETY: column 16·j of row r of the tile lies inside the output panel.
                unsafe {
                    let v = if BIAS { _mm512_add_ps(*x, _mm512_loadu_ps(b.add(16 * j))) } else { *x };
                    let v = if RELU { _mm512_max_ps(v, zero) } else { v };
                    _mm512_storeu_ps(c.add(r * ldc + 16 * j), v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    #[test]
    fn fused_layer_equals_the_plain_product_for_every_panel_width_row_tail_and_split() {
        let mut r = SplitMix::new(4);
        for (k, n) in [(16, 32), (32, 64), (67, 64), (128, 256), (384, 256), (3, 48), (5, 20)] {
            let w: Vec<f32> = (0..n * k).map(|_| r.normal() as f32).collect();
            let b: Vec<f32> = (0..n).map(|_| r.normal() as f32).collect();
            let l = Linear::new(k, n, w.clone(), b.clone());
            for rows in [1, 5, 6, 13, 25, 97, 300] {
                let x: Vec<f32> = (0..rows * k).map(|_| r.normal() as f32).collect();
                for relu in [true, false] {
                    let mut got = vec![f32::NAN; rows * n];
                    dense(&l, &x, rows, &mut got, relu);
                    let mut par = vec![f32::NAN; rows * n];
                    par_dense(&l, &x, rows, &mut par, relu);
                    assert_eq!(got, par, "{k}×{n}, {rows} rows: the split changed the result");
                    for i in 0..rows {
                        for o in 0..n {
                            let want = (0..k).map(|q| f64::from(x[i * k + q]) * f64::from(w[o * k + q])).sum::<f64>()
                                + f64::from(b[o]);
                            let want = if relu { want.max(0.0) } else { want };
                            let g = f64::from(got[i * n + o]);
                            assert!((g - want).abs() < 1e-4 * (1.0 + want.abs()), "{k}×{n}, row {i}: {g} vs {want}");
                        }
                    }
                }
            }
        }
    }
}
