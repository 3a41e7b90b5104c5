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
/// split by rows over the rayon pool. With AVX-512, `b` is transposed once into a scratch buffer and
/// run as a bias-free layer through the fused dense kernel (0.5 MB at 512 × 128, against a packing
/// pass per task in `matrixmultiply`).
pub(crate) fn matmul_abt(a: &[f32], m: usize, b: &[f32], n: usize, k: usize, c: &mut [f32]) {
    use rayon::prelude::*;
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if n.is_multiple_of(16) && k > 0 && std::arch::is_x86_feature_detected!("avx512f") {
        let mut wt = crate::scratch::take(n * k);
        crate::model::transpose(&b[..n * k], k, &mut wt);
        let l = crate::model::Linear { inp: k, out: n, w: Vec::new(), b: vec![0.0; n], wt };
        crate::dense::par_dense(&l, a, m, c, false);
        crate::scratch::give(l.wt);
        return;
    }
    const ROWS: usize = 64;
    c[..m * n].par_chunks_mut(ROWS * n).zip(a[..m * k].par_chunks(ROWS * k)).for_each(|(cc, aa)| {
        matmul_wt(aa, aa.len() / k.max(1), k, b, n, cc);
    });
}
