//! Forward and backward of the network's operations.
//!
//! Rows may carry multiplicities: the ball query repeats a group's first hit, and training-mode
//! BatchNorm counts every copy (semantics §1 "BN in training"). A unique row with multiplicity m stands for
//! m identical rows, and the gradient it receives is the sum over its copies; the BatchNorm statistics
//! and backward below weight rows accordingly, which is exact.

use std::mem::MaybeUninit;

use num_traits::Float;
use rayon::prelude::*;

mod batchnorm;

pub use batchnorm::*;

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
mod tests;
