//! Products of two row-major feature matrices (similarities, dot products) through the fused dense
//! kernel.

/// `c[m×n] = a[m×k] · b[n×k]ᵀ`, split by rows over the rayon pool: `b` is transposed once into a
/// scratch buffer and run as a bias-free layer through the fused dense kernel (0.5 MB at 512 × 128).
pub(crate) fn matmul_abt(a: &[f32], m: usize, b: &[f32], n: usize, k: usize, c: &mut [f32]) {
    if m == 0 || n == 0 {
        return;
    }
    let mut wt = crate::scratch::take(n * k);
    crate::model::transpose(&b[..n * k], k, &mut wt);
    let l = crate::model::Linear { inp: k, out: n, w: Vec::new(), b: vec![0.0; n], wt };
    crate::dense::par_dense(&l, a, m, c, false);
    crate::scratch::give(l.wt);
}
