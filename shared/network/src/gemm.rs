//! Dense products through `matrixmultiply` (runtime-dispatched AVX2/FMA kernels, no
//! `target-cpu=native` needed).

/// `c[rows×n] = a[rows×k] · wᵀ` for `w` stored `[n×k]` row-major (a PyTorch Linear / 1×1 conv).
pub(crate) fn matmul_wt(a: &[f32], rows: usize, k: usize, w: &[f32], n: usize, c: &mut [f32]) {
    debug_assert!(a.len() >= rows * k && w.len() == n * k && c.len() >= rows * n);
    if rows == 0 || n == 0 {
        return;
    }
    // SAFETY: the slices cover rows×k, n×k and rows×n elements with the given strides (asserted above
    // in debug builds; every caller sizes them from the same `rows`, `k`, `n`).
    unsafe {
        matrixmultiply::sgemm(
            rows,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            w.as_ptr(),
            1,
            k as isize,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `c[m×n] = a[m×k] · b[n×k]ᵀ` for two row-major feature matrices (similarities, dot products),
/// split by rows over the rayon pool.
pub(crate) fn matmul_abt(a: &[f32], m: usize, b: &[f32], n: usize, k: usize, c: &mut [f32]) {
    par_matmul_wt(a, m, k, b, n, c)
}

/// Rows per task of [`par_matmul_wt`].
const PAR_ROWS: usize = 64;

/// [`matmul_wt`] with the rows split over the rayon pool (identical results: each output row is
/// computed the same way whichever task takes it).
pub(crate) fn par_matmul_wt(a: &[f32], rows: usize, k: usize, w: &[f32], n: usize, c: &mut [f32]) {
    use rayon::prelude::*;
    if rows <= PAR_ROWS || n == 0 || k == 0 {
        return matmul_wt(a, rows, k, w, n, c);
    }
    c[..rows * n].par_chunks_mut(PAR_ROWS * n).zip(a[..rows * k].par_chunks(PAR_ROWS * k)).for_each(|(cc, aa)| {
        matmul_wt(aa, aa.len() / k, k, w, n, cc);
    });
}
