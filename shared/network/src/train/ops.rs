//! Forward and backward of the network's operations.
//!
//! Rows may carry multiplicities: the ball query repeats a group's first hit, and training-mode
//! BatchNorm counts every copy (semantics §1 "BN in training"). A unique row with multiplicity m stands for
//! m identical rows, and the gradient it receives is the sum over its copies; the BatchNorm statistics
//! and backward below weight rows accordingly, which is exact.

use std::mem::MaybeUninit;

use num_traits::Float;
use rayon::prelude::*;

/// Rows per parallel task in the row-parallel ops; partial sums are reduced in chunk order, so results
/// do not depend on the thread count.
pub const ROW_CHUNK: usize = 4096;

/// The scalar types the ops run on.
pub trait Real: Float + std::iter::Sum + std::ops::AddAssign + std::fmt::Debug + Send + Sync + 'static {
    /// `c[m×n] = a[m×k] · b`, with `b` given by element strides (`rsb`, `csb`).
    fn gemm(
        m: usize,
        k: usize,
        n: usize,
        a: &[Self],
        b: &[Self],
        rsb: isize,
        csb: isize,
        c: &mut [Self],
        accumulate: bool,
    ) {
        Self::gemm_strided(m, k, n, a, k as isize, 1, b, rsb, csb, c, accumulate)
    }
    /// `c[m×n] = a · b` with both operands given by element strides.
    fn gemm_strided(
        m: usize,
        k: usize,
        n: usize,
        a: &[Self],
        rsa: isize,
        csa: isize,
        b: &[Self],
        rsb: isize,
        csb: isize,
        c: &mut [Self],
        accumulate: bool,
    );
    /// `c[m×n] = a[m×k] · b` into memory that need not be initialised; every element of `c` (exactly
    /// m×n long) is written.
    #[allow(clippy::too_many_arguments)]
    fn gemm_uninit(
        m: usize,
        k: usize,
        n: usize,
        a: &[Self],
        b: &[Self],
        rsb: isize,
        csb: isize,
        c: &mut [MaybeUninit<Self>],
    );
    /// `c[m×n] = a[m×k] · bt` with `bt` `[k × n]` row-major (a layer's `Wᵀ` forward, its `W` for dx),
    /// into memory that need not be initialised. f32 uses the inference's register-tiled kernel where
    /// it applies (no packing of `a`, which is most of these products' memory traffic).
    fn gemm_kn_uninit(m: usize, k: usize, n: usize, a: &[Self], bt: &[Self], c: &mut [MaybeUninit<Self>]) {
        Self::gemm_uninit(m, k, n, a, bt, n as isize, 1, c)
    }
    fn cast(v: f64) -> Self;
    /// `self as f64`.
    fn f64(self) -> f64;
    /// The CGConv message `σ(zf) · softplus(zs)`.
    fn gate(zf: Self, zs: Self) -> Self {
        sigmoid(zf) * softplus(zs)
    }
}

macro_rules! real_impl {
    ($t:ty, $f:ident, fast) => {
        real_impl!($t, $f, {
            // the inference kernel's fused gate (`fastmath::gate`, error ≤ 2⁻²⁴ absolute in log1p)
            #[inline(always)]
            fn gate(zf: Self, zs: Self) -> Self {
                crate::fastmath::gate(zf, zs)
            }
            fn gemm_kn_uninit(m: usize, k: usize, n: usize, a: &[Self], bt: &[Self], c: &mut [MaybeUninit<Self>]) {
                assert!(c.len() == m * n, "gemm_kn_uninit: {m}×{n} into {}", c.len());
                crate::dense::product_uninit(a, m, k, bt, n, c)
            }
        });
    };
    ($t:ty, $f:ident, exact) => {
        real_impl!($t, $f, {});
    };
    ($t:ty, $f:ident, { $($extra:tt)* }) => {
        impl Real for $t {
            fn gemm_strided(
                m: usize,
                k: usize,
                n: usize,
                a: &[Self],
                rsa: isize,
                csa: isize,
                b: &[Self],
                rsb: isize,
                csb: isize,
                c: &mut [Self],
                accumulate: bool,
            ) {
                assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
                if m == 0 || n == 0 {
                    return;
                }
                // SAFETY: `c` holds m×n row-major (asserted); the caller passes strides that stay inside
                // `a` for m×k and `b` for k×n elements (both at least that long, asserted).
                unsafe {
                    matrixmultiply::$f(
                        m,
                        k,
                        n,
                        1.0,
                        a.as_ptr(),
                        rsa,
                        csa,
                        b.as_ptr(),
                        rsb,
                        csb,
                        if accumulate { 1.0 } else { 0.0 },
                        c.as_mut_ptr(),
                        n as isize,
                        1,
                    );
                }
            }
            fn gemm_uninit(m: usize, k: usize, n: usize, a: &[Self], b: &[Self], rsb: isize, csb: isize, c: &mut [MaybeUninit<Self>]) {
                assert!(a.len() >= m * k && c.len() == m * n, "gemm_uninit: {m}×{k} · {k}×{n} into {}", c.len());
                if k == 0 {
                    c.iter_mut().for_each(|v| { v.write(0.0); });
                    return;
                }
                if m == 0 || n == 0 {
                    return;
                }
                let last = (k as isize - 1) * rsb + (n as isize - 1) * csb;
                assert!(rsb >= 0 && csb >= 0 && (last as usize) < b.len(), "gemm_uninit: b strides leave b");
                // SAFETY: `a` holds m×k row-major and `b` is read inside its length (asserted); with
                // β = 0 matrixmultiply writes every element of `c` (m×n, asserted) without reading it
                // ("if β is zero, then C does not need to be initialized").
                unsafe {
                    matrixmultiply::$f(
                        m, k, n, 1.0, a.as_ptr(), k as isize, 1, b.as_ptr(), rsb, csb, 0.0,
                        c.as_mut_ptr().cast::<$t>(), n as isize, 1,
                    );
                }
            }
            fn cast(v: f64) -> Self {
                v as $t
            }
            #[inline(always)]
            fn f64(self) -> f64 {
                self as f64
            }
            $($extra)*
        }
    };
}
real_impl!(f32, sgemm, fast);
real_impl!(f64, dgemm, exact);

/// `y = x Wᵀ + b` for `x` `[rows × inp]`, `W` `[out × inp]`.
pub fn linear<T: Real>(x: &[T], rows: usize, w: &[T], b: Option<&[T]>, inp: usize, out: usize) -> Vec<T> {
    let mut y = vec![T::zero(); rows * out];
    T::gemm(rows, inp, out, x, w, 1, inp as isize, &mut y, false);
    if let Some(b) = b {
        for r in y.chunks_mut(out) {
            for (v, bb) in r.iter_mut().zip(b) {
                *v += *bb;
            }
        }
    }
    y
}

/// Gradients of [`linear`]: `(dx, dW, db)`.
pub fn linear_backward<T: Real>(
    x: &[T],
    dy: &[T],
    rows: usize,
    w: &[T],
    inp: usize,
    out: usize,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let mut dx = vec![T::zero(); rows * inp];
    T::gemm(rows, out, inp, dy, w, inp as isize, 1, &mut dx, false); // dy · W
    // dW[out×inp] = dyᵀ · x, dyᵀ read through strides
    let mut dw = vec![T::zero(); out * inp];
    T::gemm_strided(out, rows, inp, dy, 1, out as isize, x, inp as isize, 1, &mut dw, false);
    let mut db = vec![T::zero(); out];
    for r in dy.chunks(out) {
        for (d, v) in db.iter_mut().zip(r) {
            *d += *v;
        }
    }
    (dx, dw, db)
}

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

/// ReLU in place; returns the mask of positive entries for the backward pass.
pub fn relu<T: Real>(x: &mut [T]) -> Vec<bool> {
    x.iter_mut()
        .map(|v| {
            let on = *v > T::zero();
            if !on {
                *v = T::zero();
            }
            on
        })
        .collect()
}

pub fn relu_backward<T: Real>(dy: &mut [T], mask: &[bool]) {
    for (d, &on) in dy.iter_mut().zip(mask) {
        if !on {
            *d = T::zero();
        }
    }
}

/// Max over row segments `seg[s]..seg[s+1]`; returns the maxima and the winning row per (segment,
/// channel), the first one on ties (as PyTorch's max).
pub fn segment_max<T: Real>(x: &[T], c: usize, seg: &[usize]) -> (Vec<T>, Vec<u32>) {
    let s = seg.len().saturating_sub(1);
    let mut out = vec![T::zero(); s * c];
    let mut arg = vec![0u32; s * c];
    out.par_chunks_mut(c).zip(arg.par_chunks_mut(c)).enumerate().for_each(|(g, (o, a))| {
        segment_max_one(&x[seg[g] * c..seg[g + 1] * c], seg[g], o, a);
    });
    (out, arg)
}

fastreg_simd::dispatch! {
    /// One segment of [`segment_max`] (`rows` start at row `first`; none: zeros, the first row's index).
    fn segment_max_one / segment_max_one_at <S, T: Real>(_s, rows: &[T], first: usize, o: &mut [T], a: &mut [u32]) {
        let c = o.len();
        a.iter_mut().for_each(|v| *v = first as u32);
        if rows.is_empty() {
            return;
        }
        o.copy_from_slice(&rows[..c]);
        for (r, row) in rows.chunks_exact(c).enumerate().skip(1) {
            for ((v, om), am) in row.iter().zip(o.iter_mut()).zip(a.iter_mut()) {
                if *v > *om {
                    *om = *v;
                    *am = (first + r) as u32;
                }
            }
        }
    }
}

/// Gradient of [`segment_max`]: the winning row of each (segment, channel) receives it.
pub fn segment_max_backward<T: Real>(dy: &[T], c: usize, arg: &[u32], seg: &[usize], rows: usize) -> Vec<T> {
    let mut dx = vec![T::zero(); rows * c];
    for g in 0..seg.len().saturating_sub(1) {
        if seg[g + 1] == seg[g] {
            continue;
        }
        for k in 0..c {
            dx[arg[g * c + k] as usize * c + k] += dy[g * c + k];
        }
    }
    dx
}

/// `y = x / (‖x‖₂ + 1e-6)` per row of width `c`.
pub fn l2_normalise<T: Real>(x: &[T], c: usize) -> Vec<T> {
    x.chunks(c)
        .flat_map(|r| {
            let n = r.iter().map(|v| *v * *v).sum::<T>().sqrt() + T::cast(1e-6);
            r.iter().map(move |v| *v / n)
        })
        .collect()
}

/// Gradient of [`l2_normalise`]: `dx = dy/s − x (xᵀdy)/(s² ‖x‖)`, `s = ‖x‖ + 1e-6`.
pub fn l2_normalise_backward<T: Real>(x: &[T], dy: &[T], c: usize) -> Vec<T> {
    let mut dx = vec![T::zero(); x.len()];
    for ((xr, dyr), dxr) in x.chunks(c).zip(dy.chunks(c)).zip(dx.chunks_mut(c)) {
        let n = xr.iter().map(|v| *v * *v).sum::<T>().sqrt();
        let s = n + T::cast(1e-6);
        let dot: T = xr.iter().zip(dyr).map(|(a, b)| *a * *b).sum();
        for k in 0..c {
            dxr[k] = dyr[k] / s - if n > T::zero() { xr[k] * dot / (s * s * n) } else { T::zero() };
        }
    }
    dx
}

#[inline]
fn sigmoid<T: Real>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}

#[inline]
fn softplus<T: Real>(x: T) -> T {
    if x > T::cast(20.0) { x } else { x.exp().ln_1p() }
}

/// The CGConv gate with max aggregation (semantics §2): `aggr[i] = max_{j ∈ edges[i]} σ(af_i + bf_j) ·
/// softplus(as_i + bs_j)`, 0 for a node without edges. `af`, `as` are the target halves (bias
/// included), `bf`, `bs` the source halves. Returns the aggregate and the winning source per (i, c).
pub fn gate_max<T: Real>(af: &[T], as_: &[T], bf: &[T], bs: &[T], edges: &[Vec<u32>], d: usize) -> (Vec<T>, Vec<u32>) {
    let n = edges.len();
    let mut out = vec![T::zero(); n * d];
    let mut arg = vec![u32::MAX; n * d];
    out.par_chunks_mut(d).zip(arg.par_chunks_mut(d)).enumerate().for_each(|(i, (o, a))| {
        if !edges[i].is_empty() {
            gate_max_node(&af[i * d..(i + 1) * d], &as_[i * d..(i + 1) * d], bf, bs, &edges[i], o, a);
        }
    });
    (out, arg)
}

fastreg_simd::dispatch! {
    /// One target node of [`gate_max`]: the max over its edges and the winning source per channel.
    fn gate_max_node / gate_max_node_at <S, T: Real>(_s, ai: &[T], si: &[T], bf: &[T], bs: &[T], edges: &[u32], o: &mut [T], a: &mut [u32]) {
        let d = o.len();
        o.iter_mut().for_each(|v| *v = T::neg_infinity());
        for &j in edges {
            let j = j as usize;
            let (bj, tj) = (&bf[j * d..(j + 1) * d], &bs[j * d..(j + 1) * d]);
            for (((((om, am), a_), b_), s_), t_) in o.iter_mut().zip(a.iter_mut()).zip(ai).zip(bj).zip(si).zip(tj) {
                let m = T::gate(*a_ + *b_, *s_ + *t_);
                if m > *om {
                    *om = m;
                    *am = j as u32;
                }
            }
        }
    }
}

/// Gradients of [`gate_max`]: `(d af, d as, d bf, d bs)`.
pub fn gate_max_backward<T: Real>(
    af: &[T],
    as_: &[T],
    bf: &[T],
    bs: &[T],
    arg: &[u32],
    dy: &[T],
    d: usize,
    n_src: usize,
) -> [Vec<T>; 4] {
    let n = af.len() / d;
    let (mut daf, mut das) = (vec![T::zero(); n * d], vec![T::zero(); n * d]);
    let (mut dbf, mut dbs) = (vec![T::zero(); n_src * d], vec![T::zero(); n_src * d]);
    for i in 0..n {
        for c in 0..d {
            let j = arg[i * d + c];
            if j == u32::MAX {
                continue;
            }
            let j = j as usize;
            let (zf, zs) = (af[i * d + c] + bf[j * d + c], as_[i * d + c] + bs[j * d + c]);
            let (sg, sp) = (sigmoid(zf), softplus(zs));
            let g = dy[i * d + c];
            let dzf = g * sg * (T::one() - sg) * sp;
            let dzs = g * sg * if zs > T::cast(20.0) { T::one() } else { sigmoid(zs) };
            daf[i * d + c] += dzf;
            dbf[j * d + c] += dzf;
            das[i * d + c] += dzs;
            dbs[j * d + c] += dzs;
        }
    }
    [daf, das, dbf, dbs]
}

/// `(loss, Some((dF0, dF1)) when asked for, positives)`.
pub type LossGrad<T> = (T, Option<(Vec<T>, Vec<T>)>, usize);

/// The official matching loss (semantics §3) over one pair: `P = softmax_rows(F0 F1ᵀ / T)`;
/// `loss = −mean_{pos} P + λ · mean_{neg} P` where row i's positive is `gt[i]` (rows without one are
/// skipped) and its negatives are the other columns. Returns `(loss, dF0/dF1 when grad, positives)`;
/// `None` when no row has a correspondence (the official code would produce NaN). Without `grad`
/// (validation, BN re-estimation) the two backward products are skipped; the loss is the same bit for bit.
pub fn match_loss<T: Real>(
    f0: &[T],
    f1: &[T],
    d: usize,
    gt: &[Option<u32>],
    temperature: T,
    lambda: T,
    grad: bool,
) -> Option<LossGrad<T>> {
    let (n0, n1) = (f0.len() / d, f1.len() / d);
    let npos = gt.iter().filter(|g| g.is_some()).count();
    if npos == 0 || n1 < 2 {
        return None;
    }
    let mut s = vec![T::zero(); n0 * n1];
    T::gemm(n0, d, n1, f0, f1, 1, d as isize, &mut s, false);
    let nneg = T::cast((npos * (n1 - 1)) as f64);
    let npos_t = T::cast(npos as f64);
    let mut loss = T::zero();
    let mut ds = if grad { vec![T::zero(); n0 * n1] } else { Vec::new() };
    for i in 0..n0 {
        let Some(j) = gt[i] else { continue };
        let row = &s[i * n1..(i + 1) * n1];
        let mx = row.iter().fold(T::neg_infinity(), |a, &b| a.max(b));
        let e: Vec<T> = row.iter().map(|v| ((*v - mx) / temperature).exp()).collect();
        let z: T = e.iter().copied().sum();
        let p: Vec<T> = e.iter().map(|v| *v / z).collect();
        for k in 0..n1 {
            loss += if k == j as usize { -p[k] / npos_t } else { lambda * p[k] / nneg };
        }
        if !grad {
            continue;
        }
        // dL/dP: −1/npos at the positive, λ/nneg elsewhere
        let dp: Vec<T> = (0..n1).map(|k| if k == j as usize { -T::one() / npos_t } else { lambda / nneg }).collect();
        let dot: T = p.iter().zip(&dp).map(|(a, b)| *a * *b).sum();
        for k in 0..n1 {
            ds[i * n1 + k] = p[k] * (dp[k] - dot) / temperature;
        }
    }
    if !grad {
        return Some((loss, None, npos));
    }
    let mut df0 = vec![T::zero(); n0 * d];
    T::gemm(n0, n1, d, &ds, f1, d as isize, 1, &mut df0, false);
    let mut dst = vec![T::zero(); n1 * n0];
    for i in 0..n0 {
        for k in 0..n1 {
            dst[k * n0 + i] = ds[i * n1 + k];
        }
    }
    let mut df1 = vec![T::zero(); n1 * d];
    T::gemm(n1, n0, d, &dst, f0, d as isize, 1, &mut df1, false);
    Some((loss, Some((df0, df1)), npos))
}

#[cfg(test)]
mod tests {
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
        assert!(
            (ce.stats.mean[1] - cm.stats.mean[1]).abs() < 1e-12 && (ce.stats.var[2] - cm.stats.var[2]).abs() < 1e-12
        );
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
        let (af, as_, bf, bs) =
            (rand(nt * d, &mut r), rand(nt * d, &mut r), rand(ns * d, &mut r), rand(ns * d, &mut r));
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
        assert_eq!(
            match_loss(&f0, &f1, d, &gt, t, 10.0, false),
            Some((loss, None, npos)),
            "the loss alone, bit for bit"
        );
        assert!(match_loss(&f0, &f1, d, &[None; 6], t, 10.0, false).is_none());
    }
}
