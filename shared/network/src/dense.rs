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
        let (k, n) = (l.inp, l.out);
        let (a, c) = (src.as_ptr(), dst.as_mut_ptr());
        let mut c0 = 0;
        // column panels of 64 (4 vectors), the last one narrower
        while c0 < n {
            let j = ((n - c0) / 16).min(4);
            // SAFETY: c0 + 16·j ≤ n, so every weight, bias and output access stays in its row.
            unsafe {
                let (w, b) = (l.wt.as_ptr().add(c0), l.b.as_ptr().add(c0));
                match j {
                    4 => panel::<6, 4, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    3 => panel::<8, 3, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    2 => panel::<12, 2, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                    _ => panel::<24, 1, RELU>(a, k, rows, w, n, b, c.add(c0), n),
                }
            }
            c0 += 16 * j;
        }
    }

    /// All rows of one column panel: full tiles of R rows, then single rows.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel<const R: usize, const J: usize, const RELU: bool>(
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
            unsafe { tile::<R, J, RELU>(a.add(r0 * k), k, w, ldw, b, c.add(r0 * ldc), ldc) };
            r0 += R;
        }
        while r0 < rows {
            unsafe { tile::<1, J, RELU>(a.add(r0 * k), k, w, ldw, b, c.add(r0 * ldc), ldc) };
            r0 += 1;
        }
    }

    /// R rows × 16·J columns: `c = a · w + b` (then `max(·, 0)` if RELU) with R·J accumulators in
    /// registers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile<const R: usize, const J: usize, const RELU: bool>(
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
                    let v = _mm512_add_ps(*x, _mm512_loadu_ps(b.add(16 * j)));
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
