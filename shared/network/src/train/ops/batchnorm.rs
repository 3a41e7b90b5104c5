//! Training-mode BatchNorm over rows with multiplicities (semantics §1 "BN in training"), fused
//! with the ReLU that follows it where the network has one.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::*;

/// One BN layer's batch statistics over the virtual batch (rows with multiplicities).
#[derive(Clone, Debug)]
pub struct BnStats<T> {
    pub mean: Vec<T>,
    /// Biased batch variance (used to normalise).
    pub var: Vec<T>,
    /// `1/√(σ² + ε)`.
    pub inv_std: Vec<T>,
    /// Effective row count Σ m.
    pub count: T,
}

/// What training-mode BatchNorm keeps for its backward pass and the running statistics.
#[derive(Clone, Debug)]
pub struct BnCache<T> {
    pub xhat: Vec<T>,
    pub stats: BnStats<T>,
}

/// Training-mode BatchNorm over rows with multiplicities `mult` (`None`: all 1): statistics over the
/// virtual batch, biased variance, `y = γ x̂ + β`.
pub fn batchnorm_train<T: Real>(
    x: &[T],
    c: usize,
    mult: Option<&[T]>,
    gamma: &[T],
    beta: &[T],
    eps: T,
) -> (Vec<T>, BnCache<T>) {
    batchnorm_train_act(x, c, mult, gamma, beta, eps, false)
}

/// [`batchnorm_train`] with the following ReLU fused in when `relu` (one pass over the data for the
/// statistics, with f64 sums, and one for the output).
pub fn batchnorm_train_act<T: Real>(
    x: &[T],
    c: usize,
    mult: Option<&[T]>,
    gamma: &[T],
    beta: &[T],
    eps: T,
    relu: bool,
) -> (Vec<T>, BnCache<T>) {
    let parts: Vec<(Vec<f64>, Vec<f64>, f64)> = x
        .par_chunks(ROW_CHUNK * c)
        .enumerate()
        .map(|(b, block)| bn_stats_block(block, c, b * ROW_CHUNK, mult))
        .collect();
    let stats = bn_finish(parts, c, eps);
    let affine = BnAffine { mean: &stats.mean, inv_std: &stats.inv_std, gamma, beta, relu };
    let n = x.len();
    assert!(n.is_multiple_of(c), "batchnorm: {n} values are not rows of {c}");
    // written without a zeroing pass first (recycled heap memory would be zeroed, then overwritten)
    let (mut xhat, mut y) = (Vec::with_capacity(n), Vec::with_capacity(n));
    xhat.spare_capacity_mut()[..n]
        .par_chunks_mut(ROW_CHUNK * c)
        .zip(y.spare_capacity_mut()[..n].par_chunks_mut(ROW_CHUNK * c))
        .zip(x.par_chunks(ROW_CHUNK * c))
        .for_each(|((h, y), x)| bn_apply_block(x, c, &affine, h, y));
    // SAFETY: the three chunkings are equal, and `bn_apply_block` writes every element of `h` and `y`
    // (whole rows of `c`, `n` a multiple of `c`, lengths asserted there).
    unsafe {
        xhat.set_len(n);
        y.set_len(n);
    }
    (y, BnCache { xhat, stats })
}

/// The batch statistics from per-chunk sums ([`bn_stats_block`], reduced in chunk order).
pub(crate) fn bn_finish<T: Real>(parts: Vec<(Vec<f64>, Vec<f64>, f64)>, c: usize, eps: T) -> BnStats<T> {
    let (mut s1, mut s2, mut count) = (vec![0f64; c], vec![0f64; c], 0f64);
    for (a, b, n) in parts {
        count += n;
        for k in 0..c {
            s1[k] += a[k];
            s2[k] += b[k];
        }
    }
    let mean64: Vec<f64> = s1.iter().map(|v| v / count).collect();
    let var64: Vec<f64> = s2.iter().zip(&mean64).map(|(q, mu)| (q / count - mu * mu).max(0.0)).collect();
    let mean: Vec<T> = mean64.iter().map(|v| T::cast(*v)).collect();
    let var: Vec<T> = var64.iter().map(|v| T::cast(*v)).collect();
    let inv_std: Vec<T> = var64.iter().map(|v| T::cast(1.0 / (v + eps.to_f64().unwrap_or(1e-5)).sqrt())).collect();
    BnStats { mean, var, inv_std, count: T::cast(count) }
}

/// Gradients of [`batchnorm_train`]: `(dx, dγ, dβ)`; `dy` of a unique row is the sum over its copies,
/// and so is the returned `dx`.
pub fn batchnorm_train_backward<T: Real>(
    dy: &[T],
    c: usize,
    mult: Option<&[T]>,
    gamma: &[T],
    cache: &BnCache<T>,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    batchnorm_train_act_backward(dy, c, mult, gamma, None, cache)
}

/// Gradients of [`batchnorm_train_act`]: with `relu_beta = Some(β)` the upstream gradient is first
/// masked where `γ x̂ + β ≤ 0` (the fused ReLU), without writing the mask.
pub fn batchnorm_train_act_backward<T: Real>(
    dy: &[T],
    c: usize,
    mult: Option<&[T]>,
    gamma: &[T],
    relu_beta: Option<&[T]>,
    cache: &BnCache<T>,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    // the ReLU passes where γ x̂ + β > 0; without one, a threshold of +∞ passes everything
    let thr: Vec<T> = relu_beta.map_or_else(|| vec![T::infinity(); c], |b| b[..c].to_vec());
    let (thr, gamma) = (&thr[..c], &gamma[..c]);
    let parts: Vec<(Vec<T>, Vec<T>)> = dy
        .par_chunks(ROW_CHUNK * c)
        .enumerate()
        .map(|(b, block)| {
            let r0 = b * ROW_CHUNK;
            bn_grad_sums_block(block, &cache.xhat[r0 * c..r0 * c + block.len()], c, gamma, thr)
        })
        .collect();
    let (mut dgamma, mut dbeta) = (vec![T::zero(); c], vec![T::zero(); c]);
    for (a, b) in parts {
        for k in 0..c {
            dgamma[k] += a[k];
            dbeta[k] += b[k];
        }
    }
    // dx_u = γ·inv_std/N · (N·G_u − m_u·Σ G − m_u·x̂_u·Σ G x̂)
    let n = cache.stats.count;
    let a: Vec<T> = (0..c).map(|k| gamma[k] * cache.stats.inv_std[k] / n).collect();
    let sums = BnGradSums { a: &a, dgamma: &dgamma, dbeta: &dbeta, gamma, thr, n };
    let len = dy.len();
    assert!(len.is_multiple_of(c) && cache.xhat.len() == len, "batchnorm backward: {len} gradients for rows of {c}");
    let mut dx = Vec::with_capacity(len);
    dx.spare_capacity_mut()[..len].par_chunks_mut(ROW_CHUNK * c).enumerate().for_each(|(b, out)| {
        let (r0, r1) = (b * ROW_CHUNK * c, b * ROW_CHUNK * c + out.len());
        let w = mult.map(|m| &m[b * ROW_CHUNK..b * ROW_CHUNK + out.len() / c]);
        bn_dx_block(&dy[r0..r1], &cache.xhat[r0..r1], w, c, &sums, out);
    });
    // SAFETY: `bn_dx_block` writes every element of each chunk (whole rows, lengths asserted there).
    unsafe { dx.set_len(len) };
    (dx, dgamma, dbeta)
}

/// The per-channel affine map of a BatchNorm forward, optionally followed by ReLU.
struct BnAffine<'a, T> {
    mean: &'a [T],
    inv_std: &'a [T],
    gamma: &'a [T],
    beta: &'a [T],
    relu: bool,
}

/// The reduced sums a BatchNorm backward needs per channel.
struct BnGradSums<'a, T> {
    /// `γ·inv_std/N`
    a: &'a [T],
    dgamma: &'a [T],
    dbeta: &'a [T],
    gamma: &'a [T],
    thr: &'a [T],
    n: T,
}

// The BatchNorm passes are the training step's memory-bound bulk: compiled for the CPU's vector unit
// (the loops vectorise across channels, each channel's sums keep their row order, so every path
// gives the same bits).
fastreg_simd::dispatch! {
    /// Weighted sums `Σ m x`, `Σ m x²` (f64) and `Σ m` over one block of rows starting at row `r0`.
    pub(crate) fn bn_stats_block / bn_stats_block_at <S, T: Real>(_s, block: &[T], c: usize, r0: usize, mult: Option<&[T]>) -> (Vec<f64>, Vec<f64>, f64) {
        let (mut s1, mut s2, mut n) = (vec![0f64; c], vec![0f64; c], 0f64);
        let (a1, a2) = (&mut s1[..c], &mut s2[..c]);
        for (i, row) in block.chunks_exact(c).enumerate() {
            let w = mult.map_or(T::one(), |m| m[r0 + i]).f64();
            n += w;
            for ((p, q), v) in a1.iter_mut().zip(a2.iter_mut()).zip(row) {
                let v = v.f64();
                *p += w * v;
                *q += w * v * v;
            }
        }
        (s1, s2, n)
    }
}

fastreg_simd::dispatch! {
    /// `x̂ = (x − μ)·inv_std` and `y = γ x̂ + β` (then ReLU) over one block.
    fn bn_apply_block / bn_apply_block_at <S, T: Real>(_s, x: &[T], c: usize, f: &BnAffine<T>, h: &mut [MaybeUninit<T>], y: &mut [MaybeUninit<T>]) {
        // every element of `h` and `y` is written (the callers rely on it)
        assert!(h.len() == x.len() && y.len() == x.len() && x.len().is_multiple_of(c), "bn_apply_block: ragged block");
        let floor = if f.relu { T::zero() } else { T::neg_infinity() };
        let (mean, inv_std, gamma, beta) = (&f.mean[..c], &f.inv_std[..c], &f.gamma[..c], &f.beta[..c]);
        for ((h, y), x) in h.chunks_exact_mut(c).zip(y.chunks_exact_mut(c)).zip(x.chunks_exact(c)) {
            for (((hk, yk), xk), k) in h.iter_mut().zip(y.iter_mut()).zip(x).zip(0..c) {
                let v = (*xk - mean[k]) * inv_std[k];
                hk.write(v);
                yk.write((gamma[k] * v + beta[k]).max(floor));
            }
        }
    }
}

fastreg_simd::dispatch! {
    /// `Σ g x̂` and `Σ g` per channel over one block, `g` masked by the fused ReLU (`γ x̂ + thr > 0`).
    fn bn_grad_sums_block / bn_grad_sums_block_at <S, T: Real>(_s, dy: &[T], xhat: &[T], c: usize, gamma: &[T], thr: &[T]) -> (Vec<T>, Vec<T>) {
        let (mut sg, mut sb) = (vec![T::zero(); c], vec![T::zero(); c]);
        let (sg_, sb_, gamma, thr) = (&mut sg[..c], &mut sb[..c], &gamma[..c], &thr[..c]);
        for (g, h) in dy.chunks_exact(c).zip(xhat.chunks_exact(c)) {
            for ((((a, s), g), h), k) in sg_.iter_mut().zip(sb_.iter_mut()).zip(g).zip(h).zip(0..c) {
                let g = if gamma[k] * *h + thr[k] > T::zero() { *g } else { T::zero() };
                *a += g * *h;
                *s += g;
            }
        }
        (sg, sb)
    }
}

fastreg_simd::dispatch! {
    /// `dx = a·(N·g − m·Σg − m·x̂·Σg x̂)` over one block (`mult`: this block's multiplicities).
    fn bn_dx_block / bn_dx_block_at <S, T: Real>(_s, dy: &[T], xhat: &[T], mult: Option<&[T]>, c: usize, s: &BnGradSums<T>, out: &mut [MaybeUninit<T>]) {
        // every element of `out` is written (the caller relies on it)
        assert!(dy.len() == out.len() && xhat.len() == out.len() && out.len().is_multiple_of(c), "bn_dx_block: ragged block");
        let (a, dg, db, gamma, thr, n) = (&s.a[..c], &s.dgamma[..c], &s.dbeta[..c], &s.gamma[..c], &s.thr[..c], s.n);
        for (i, ((o, g), h)) in out.chunks_exact_mut(c).zip(dy.chunks_exact(c)).zip(xhat.chunks_exact(c)).enumerate() {
            let w = mult.map_or(T::one(), |m| m[i]);
            for (((o, g), h), k) in o.iter_mut().zip(g).zip(h).zip(0..c) {
                let gk = if gamma[k] * *h + thr[k] > T::zero() { *g } else { T::zero() };
                o.write(a[k] * (n * gk - w * db[k] - w * *h * dg[k]));
            }
        }
    }
}
