//! An SA level's shared MLP in training: (conv + training-mode BN + ReLU)* over many grouped rows,
//! then the max over each group, fused chunk by chunk so that the big intermediates go to memory as
//! seldom as possible (these passes, not the products, were the step's bulk; RESULTS, issue 5).
//!
//! Only each layer's pre-BN output `h` is stored; `x̂ = (h − μ)·inv_std` and `relu(γ x̂ + β)` are
//! formed again wherever a chunk needs them. Forward, per chunk: the layer's input from the previous
//! `h`, the product, and the chunk's BN sums while its output is in cache; the group max reads the
//! last `h` through the same map. Backward: the last layer's upstream gradient is nonzero only at the
//! max's winners, so its BN sums come from the winners alone and each chunk scatters its own; each chunk
//! then forms `dh`, the input again, its part of dW, dx, and the next layer's BN sums while dx is in
//! cache. The expressions and each channel's summation order are those of the unfused ops in
//! [`ops`] (`plinear`, `batchnorm_train_act`, `segment_max` and their backward passes);
//! only the chunking of the partial sums differs, and the [`Gathered`] first layer regroups its
//! product. `tests::fused_stack_equals_the_plain_ops` checks the stack against the plain ops.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::ops::{self, BnStats, Real};

/// Rows per chunk: a backward chunk's working set (the upstream gradient, `h`, `dh`, the input, dx
/// and the previous `h`) stays within the 2 MB L2 at up to 64 channels. Partial sums are reduced in
/// chunk order, so results do not depend on the thread count.
pub const ROW_CHUNK: usize = 1024;

/// One conv + BN + ReLU layer: `W` `[out × inp]`, BN's γ and β `[out]`.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a, T> {
    pub w: &'a [T],
    pub gamma: &'a [T],
    pub beta: &'a [T],
    pub inp: usize,
    pub out: usize,
}

/// One layer's forward state: the pre-BN output and the batch statistics.
#[derive(Clone, Debug)]
pub struct LayerState<T> {
    pub h: Vec<T>,
    pub stats: BnStats<T>,
}

/// The forward result: per-layer states, the group maxima `[groups × out]` and their winning rows.
#[derive(Clone, Debug)]
pub struct Forward<T> {
    pub layers: Vec<LayerState<T>>,
    pub out: Vec<T>,
    pub arg: Vec<u32>,
    /// The winners' x̂ (for the backward's BN sums without revisiting `h`).
    pub win_xhat: Vec<T>,
    /// Whether the first layer ran in [`Gathered`] mode (the backward follows it).
    pub gathered: bool,
}

/// One layer's parameter gradients.
#[derive(Clone, Debug)]
pub struct LayerGrads<T> {
    pub dw: Vec<T>,
    pub dgamma: Vec<T>,
    pub dbeta: Vec<T>,
}

/// The map `relu(γ (h − μ)·inv_std + β)` of one layer.
#[derive(Clone, Copy)]
struct Norm<'a, T> {
    mean: &'a [T],
    inv_std: &'a [T],
    gamma: &'a [T],
    beta: &'a [T],
}

impl<'a, T: Real> Norm<'a, T> {
    fn new(l: &Layer<'a, T>, s: &'a LayerState<T>) -> Self {
        Self { mean: &s.stats.mean, inv_std: &s.stats.inv_std, gamma: l.gamma, beta: l.beta }
    }
}

fn rows_of(chunk: usize, width: usize) -> usize {
    chunk / width.max(1)
}

/// # Safety
/// Every element of `v` must have been written.
unsafe fn assume_init<T>(v: &mut [MaybeUninit<T>]) -> &mut [T] {
    // SAFETY: the caller guarantees initialisation; `MaybeUninit<T>` has `T`'s layout.
    unsafe { &mut *(std::ptr::from_mut::<[MaybeUninit<T>]>(v) as *mut [T]) }
}

/// A fresh vector of `n` elements written by `fill` chunk by chunk (`fill` must write every element of
/// the chunk it is given); no zeroing pass first.
fn filled<T: Send, R: Send>(
    n: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<T>]) -> R + Sync + Send,
) -> (Vec<T>, Vec<R>) {
    let mut v = Vec::with_capacity(n);
    let parts = v.spare_capacity_mut()[..n].par_chunks_mut(chunk.max(1)).enumerate().map(|(b, c)| fill(b, c)).collect();
    // SAFETY: `fill` writes every element of each chunk (its contract), and the chunks cover 0..n.
    unsafe { v.set_len(n) };
    (v, parts)
}

/// The first layer's product split per point (encoder docs: `W·[x − c, f] = W_x (x − c) + W_f f`):
/// `x0` then holds only the relative xyz (`layers[0]` is `W_x`, 3 inputs), and row `r` adds the
/// precomputed `pf[src[r]] = W_f f_{src[r]}`.
#[derive(Clone, Copy, Debug)]
pub struct Gathered<'a, T> {
    pub src: &'a [u32],
    pub pf: &'a [T],
}

/// Forward over `rows` grouped rows `x0` (`[rows × layers[0].inp]`, multiplicities `mult`), groups
/// `seg[g]..seg[g + 1]`.
pub fn forward<T: Real>(
    x0: &[T],
    gathered: Option<Gathered<T>>,
    mult: &[T],
    layers: &[Layer<T>],
    seg: &[usize],
    eps: T,
) -> Forward<T> {
    let rows = mult.len();
    assert!(!layers.is_empty() && x0.len() == rows * layers[0].inp, "stack: input is not {rows} rows");
    let mut states: Vec<LayerState<T>> = Vec::with_capacity(layers.len());
    for (k, l) in layers.iter().enumerate() {
        let prev = k.checked_sub(1).map(|p| (&states[p].h[..], Norm::new(&layers[p], &states[p])));
        // `Wᵀ` (`[inp × out]`), once per layer, for the row-major product kernel
        let wt: Vec<T> = (0..l.inp * l.out).map(|q| l.w[(q % l.out) * l.inp + q / l.out]).collect();
        let (h, parts) = filled(rows * l.out, ROW_CHUNK * l.out, |b, hc| {
            let (r0, n) = (b * ROW_CHUNK, rows_of(hc.len(), l.out));
            let input = input_rows(x0, l.inp, prev, r0, n);
            T::gemm_kn_uninit(n, l.inp, l.out, &input, &wt, hc);
            // SAFETY: `gemm_kn_uninit` wrote every element of `hc`.
            let hc = unsafe { assume_init(hc) };
            if let (0, Some(gt)) = (k, gathered) {
                add_rows(hc, gt.pf, &gt.src[r0..r0 + n]);
            }
            ops::bn_stats_block(hc, l.out, r0, Some(mult))
        });
        let stats = ops::bn_finish(parts, l.out, eps);
        states.push(LayerState { h, stats });
    }
    let (last, s) = (layers[layers.len() - 1], &states[layers.len() - 1]);
    let (out, arg, win_xhat) = group_max(&s.h, last.out, seg, Norm::new(&last, s));
    Forward { layers: states, out, arg, win_xhat, gathered: gathered.is_some() }
}

/// A layer's input rows `r0..r0 + n`: the stored input (first layer) or the previous layer's map.
fn input_rows<'a, T: Real>(
    x0: &'a [T],
    inp: usize,
    prev: Option<(&[T], Norm<T>)>,
    r0: usize,
    n: usize,
) -> std::borrow::Cow<'a, [T]> {
    match prev {
        None => std::borrow::Cow::Borrowed(&x0[r0 * inp..(r0 + n) * inp]),
        Some((h, nm)) => {
            let src = &h[r0 * inp..(r0 + n) * inp];
            let (v, ()) = filled_serial(src.len(), |o| bn_relu_h(src, &nm, o));
            std::borrow::Cow::Owned(v)
        }
    }
}

/// [`filled`] in one piece on the calling thread.
fn filled_serial<T, R>(n: usize, fill: impl FnOnce(&mut [MaybeUninit<T>]) -> R) -> (Vec<T>, R) {
    let mut v = Vec::with_capacity(n);
    let r = fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: `fill` writes all `n` elements (the contract of every caller's fill).
    unsafe { v.set_len(n) };
    (v, r)
}

/// Group maxima of the last layer's map, the first winning row on ties (as PyTorch's max), and the
/// winners' x̂.
fn group_max<T: Real>(h: &[T], c: usize, seg: &[usize], nm: Norm<T>) -> (Vec<T>, Vec<u32>, Vec<T>) {
    let s = seg.len().saturating_sub(1);
    let (mut out, mut arg, mut xw) = (vec![T::zero(); s * c], vec![0u32; s * c], vec![T::zero(); s * c]);
    out.par_chunks_mut(c)
        .zip(arg.par_chunks_mut(c))
        .zip(xw.par_chunks_mut(c))
        .enumerate()
        .for_each(|(g, ((o, a), x))| group_max_one(&h[seg[g] * c..seg[g + 1] * c], seg[g], &nm, o, a, x));
    (out, arg, xw)
}

/// Backward: `dout` is d(group maxima). Returns each layer's gradients and, when `need_dx0`, d`x0`;
/// after a [`Gathered`] forward that is the first layer's d`h` (`[rows × layers[0].out]`),
/// which the caller scatters to the points for `W_f` and d`f`.
#[allow(clippy::too_many_arguments)]
pub fn backward<T: Real>(
    x0: &[T],
    mult: &[T],
    layers: &[Layer<T>],
    seg: &[usize],
    fwd: &Forward<T>,
    dout: &[T],
    need_dx0: bool,
) -> (Vec<LayerGrads<T>>, Option<Vec<T>>) {
    let rows = mult.len();
    let top = layers.len() - 1;
    let c_top = layers[top].out;
    assert!(dout.len() == fwd.arg.len() && dout.len() == seg.len().saturating_sub(1) * c_top, "stack: bad d(max)");
    let nchunks = rows.div_ceil(ROW_CHUNK);
    // the last layer's masked sums Σ g x̂, Σ g from the winners, chunk by chunk in row order
    let top_norm = Norm::new(&layers[top], &fwd.layers[top]);
    let mut sums: Vec<(Vec<T>, Vec<T>)> =
        (0..nchunks).into_par_iter().map(|b| winner_sums(rows, fwd, seg, dout, top_norm, b)).collect();
    let mut grads: Vec<LayerGrads<T>> = Vec::with_capacity(layers.len());
    let mut dy: Vec<T> = Vec::new();
    for k in (0..=top).rev() {
        let (l, st) = (&layers[k], &fwd.layers[k]);
        let (dgamma, dbeta) = reduce_pairs(std::mem::take(&mut sums), l.out);
        let n = st.stats.count;
        let a: Vec<T> = (0..l.out).map(|j| l.gamma[j] * st.stats.inv_std[j] / n).collect();
        let nm = Norm::new(l, st);
        let dx_sums = DxSums { a: &a, dgamma: &dgamma, dbeta: &dbeta, n };
        let prev = k.checked_sub(1).map(|p| Norm::new(&layers[p], &fwd.layers[p]));
        let need_dx = k > 0 || need_dx0;
        let direct = k == 0 && fwd.gathered;
        let dx_w = if direct { l.out } else { l.inp };
        let dy_in = std::mem::take(&mut dy);
        // one chunk: (its part of dW, the previous layer's BN sums over its dx)
        let chunk = |b: usize, dxc: Option<&mut [MaybeUninit<T>]>| -> ChunkGrads<T> {
            let r0 = b * ROW_CHUNK;
            let nr = ROW_CHUNK.min(rows - r0);
            let hk = &st.h[r0 * l.out..(r0 + nr) * l.out];
            let scattered;
            let g: &[T] = if k == top {
                scattered = winner_rows(c_top, seg, &fwd.arg, dout, r0, nr);
                &scattered
            } else {
                &dy_in[r0 * l.out..(r0 + nr) * l.out]
            };
            let input = input_rows(x0, l.inp, prev.map(|p| (&fwd.layers[k - 1].h[..], p)), r0, nr);
            let dw_of = |dh: &[T]| {
                let mut dw = vec![T::zero(); l.out * l.inp];
                T::gemm_strided(l.out, nr, l.inp, dh, 1, l.out as isize, &input, l.inp as isize, 1, &mut dw, false);
                dw
            };
            let dxc = match (direct, dxc) {
                (true, Some(dxc)) => {
                    // the first layer in gathered mode: its d`h` is the output
                    bn_dx_h(g, hk, &mult[r0..r0 + nr], &nm, &dx_sums, dxc);
                    // SAFETY: `bn_dx_h` wrote every element of `dxc`.
                    return (dw_of(unsafe { assume_init(dxc) }), None);
                }
                (_, d) => d,
            };
            let (dh, ()) = filled_serial(nr * l.out, |o| bn_dx_h(g, hk, &mult[r0..r0 + nr], &nm, &dx_sums, o));
            let dw = dw_of(&dh);
            let next = dxc.and_then(|dxc| {
                T::gemm_kn_uninit(nr, l.out, l.inp, &dh, l.w, dxc);
                // SAFETY: `gemm_kn_uninit` wrote every element of `dxc`.
                let dxc = unsafe { assume_init(dxc) };
                prev.map(|p| {
                    let hp = &fwd.layers[k - 1].h[r0 * l.inp..(r0 + nr) * l.inp];
                    bn_grad_sums_h(dxc, hp, &p)
                })
            });
            (dw, next)
        };
        let parts: Vec<ChunkGrads<T>> = if need_dx {
            let (dx, parts) = filled(rows * dx_w, ROW_CHUNK * dx_w, |b, dxc| chunk(b, Some(dxc)));
            dy = dx;
            parts
        } else {
            (0..nchunks).into_par_iter().map(|b| chunk(b, None)).collect()
        };
        let mut dw = vec![T::zero(); l.out * l.inp];
        for (p, next) in parts {
            for (s, v) in dw.iter_mut().zip(p) {
                *s += v;
            }
            sums.extend(next);
        }
        grads.push(LayerGrads { dw, dgamma, dbeta });
    }
    grads.reverse();
    (grads, need_dx0.then_some(dy))
}

/// A chunk's part of dW and the previous layer's masked BN sums over its dx.
type ChunkGrads<T> = (Vec<T>, Option<(Vec<T>, Vec<T>)>);

/// Sums of per-chunk `(a, b)` vectors in chunk order.
fn reduce_pairs<T: Real>(parts: Vec<(Vec<T>, Vec<T>)>, c: usize) -> (Vec<T>, Vec<T>) {
    let (mut a, mut b) = (vec![T::zero(); c], vec![T::zero(); c]);
    for (x, y) in parts {
        for k in 0..c {
            a[k] += x[k];
            b[k] += y[k];
        }
    }
    (a, b)
}

/// Calls `f(group, channel, row)` for each winner in rows `r0..r1`, groups in order (so each
/// channel sees its rows in order).
fn for_winners(seg: &[usize], arg: &[u32], c: usize, r0: usize, r1: usize, mut f: impl FnMut(usize, usize, usize)) {
    let groups = seg.len().saturating_sub(1);
    let mut g = seg.partition_point(|&s| s <= r0).saturating_sub(1);
    while g < groups && seg[g] < r1 {
        let (a, b) = (seg[g], seg[g + 1]);
        let win = &arg[g * c..(g + 1) * c];
        if a >= r0 && b <= r1 {
            // the whole group lies in the chunk (an empty one has no rows and no winner)
            if b > a {
                for (j, &r) in win.iter().enumerate() {
                    f(g, j, r as usize);
                }
            }
        } else {
            for (j, &r) in win.iter().enumerate() {
                if (r0..r1).contains(&(r as usize)) {
                    f(g, j, r as usize);
                }
            }
        }
        g += 1;
    }
}

/// Chunk `b`'s masked sums `Σ g x̂`, `Σ g` of the last layer, where `g` is nonzero only at the winners
/// (`xw`: each winner's x̂, kept by the forward pass).
fn winner_sums<T: Real>(
    rows: usize,
    fwd: &Forward<T>,
    seg: &[usize],
    dout: &[T],
    nm: Norm<T>,
    b: usize,
) -> (Vec<T>, Vec<T>) {
    let c = nm.gamma.len();
    let (mut sg, mut sb) = (vec![T::zero(); c], vec![T::zero(); c]);
    let r0 = b * ROW_CHUNK;
    let r1 = (r0 + ROW_CHUNK).min(rows);
    for_winners(seg, &fwd.arg, c, r0, r1, |g, j, _| {
        let xh = fwd.win_xhat[g * c + j];
        if nm.gamma[j] * xh + nm.beta[j] > T::zero() {
            let d = dout[g * c + j];
            sg[j] += d * xh;
            sb[j] += d;
        }
    });
    (sg, sb)
}

/// The last layer's upstream gradient for rows `r0..r0 + n` (zero but at the winners).
fn winner_rows<T: Real>(c: usize, seg: &[usize], arg: &[u32], dout: &[T], r0: usize, n: usize) -> Vec<T> {
    let mut g = vec![T::zero(); n * c];
    for_winners(seg, arg, c, r0, r0 + n, |grp, j, r| g[(r - r0) * c + j] = dout[grp * c + j]);
    g
}

fastreg_simd::dispatch! {
    /// `h[i] += pf[src[i]]` row by row (rows of `pf`'s width, `h.len() / src.len()`).
    fn add_rows / add_rows_at <S, T: Real>(_s, h: &mut [T], pf: &[T], src: &[u32]) {
        let c = h.len() / src.len().max(1);
        for (row, &s) in h.chunks_exact_mut(c.max(1)).zip(src) {
            let p = &pf[s as usize * c..(s as usize + 1) * c];
            for (v, q) in row.iter_mut().zip(p) {
                *v += *q;
            }
        }
    }
}

fastreg_simd::dispatch! {
    /// `relu(γ (h − μ)·inv_std + β)` row by row into `o` (every element written).
    fn bn_relu_h / bn_relu_h_at <S, T: Real>(_s, h: &[T], nm: &Norm<T>, o: &mut [MaybeUninit<T>]) {
        let c = nm.gamma.len();
        assert!(o.len() == h.len() && h.len().is_multiple_of(c), "bn_relu_h: ragged rows");
        let (mean, inv_std, gamma, beta) = (&nm.mean[..c], &nm.inv_std[..c], &nm.gamma[..c], &nm.beta[..c]);
        for (o, h) in o.chunks_exact_mut(c).zip(h.chunks_exact(c)) {
            for ((o, h), k) in o.iter_mut().zip(h).zip(0..c) {
                let v = (*h - mean[k]) * inv_std[k];
                o.write((gamma[k] * v + beta[k]).max(T::zero()));
            }
        }
    }
}

/// Channels per register block in the reductions below: the per-channel accumulators live in
/// fixed-size arrays (registers) instead of memory, which a slice loop across rows would reload and
/// store every row (and LLVM left scalar). Each channel still takes its rows in order.
const LANES: usize = 16;

/// The channel blocks `(c0, width)` of `c` channels.
fn blocks(c: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..c).step_by(LANES).map(move |c0| (c0, LANES.min(c - c0)))
}

/// A block's per-channel map constants, padded to [`LANES`] (the padding is never read back).
struct BlockNorm<T> {
    mean: [T; LANES],
    inv_std: [T; LANES],
    gamma: [T; LANES],
    beta: [T; LANES],
}

impl<T: Real> BlockNorm<T> {
    fn new(nm: &Norm<T>, c0: usize, w: usize) -> Self {
        let pad = |v: &[T]| std::array::from_fn(|k| if k < w { v[c0 + k] } else { T::zero() });
        Self { mean: pad(nm.mean), inv_std: pad(nm.inv_std), gamma: pad(nm.gamma), beta: pad(nm.beta) }
    }
}

fastreg_simd::dispatch! {
    /// One group of [`group_max`]: the max over its rows of the layer's map, the winning rows and
    /// their x̂ (none: zeros and the first row's index; ties: the first).
    fn group_max_one / group_max_one_at <S, T: Real>(_s, h: &[T], first: usize, nm: &Norm<T>, o: &mut [T], a: &mut [u32], xw: &mut [T]) {
        let c = o.len();
        a.iter_mut().for_each(|v| *v = first as u32);
        if h.is_empty() {
            return;
        }
        for (c0, w) in blocks(c) {
            let b = BlockNorm::new(nm, c0, w);
            let xh = |x: T, k: usize| (x - b.mean[k]) * b.inv_std[k];
            let y = |xh: T, k: usize| (b.gamma[k] * xh + b.beta[k]).max(T::zero());
            let mut bx: [T; LANES] = std::array::from_fn(|k| if k < w { xh(h[c0 + k], k) } else { T::zero() });
            let mut best: [T; LANES] = std::array::from_fn(|k| y(bx[k], k));
            let mut arg = [first as u32; LANES];
            let mut visit = |r: usize, k: usize, x: T| {
                let e = xh(x, k);
                let v = y(e, k);
                if v > best[k] {
                    best[k] = v;
                    bx[k] = e;
                    arg[k] = (first + r) as u32;
                }
            };
            for (r, row) in h.chunks_exact(c).enumerate().skip(1) {
                let row = &row[c0..c0 + w];
                if let Ok(row) = <&[T; LANES]>::try_from(row) {
                    for k in 0..LANES {
                        visit(r, k, row[k]);
                    }
                } else {
                    for (k, x) in row.iter().enumerate() {
                        visit(r, k, *x);
                    }
                }
            }
            o[c0..c0 + w].copy_from_slice(&best[..w]);
            a[c0..c0 + w].copy_from_slice(&arg[..w]);
            xw[c0..c0 + w].copy_from_slice(&bx[..w]);
        }
    }
}

fastreg_simd::dispatch! {
    /// `Σ g x̂` and `Σ g` per channel over one chunk, `g` masked by the ReLU (`γ x̂ + β > 0`), `x̂` from `h`.
    fn bn_grad_sums_h / bn_grad_sums_h_at <S, T: Real>(_s, dy: &[T], h: &[T], nm: &Norm<T>) -> (Vec<T>, Vec<T>) {
        let c = nm.gamma.len();
        let (mut sg, mut sb) = (vec![T::zero(); c], vec![T::zero(); c]);
        for (c0, w) in blocks(c) {
            let b = BlockNorm::new(nm, c0, w);
            let (mut ag, mut ab) = ([T::zero(); LANES], [T::zero(); LANES]);
            let mut add = |k: usize, g: T, x: T| {
                let xh = (x - b.mean[k]) * b.inv_std[k];
                let g = if b.gamma[k] * xh + b.beta[k] > T::zero() { g } else { T::zero() };
                ag[k] += g * xh;
                ab[k] += g;
            };
            for (g, x) in dy.chunks_exact(c).zip(h.chunks_exact(c)) {
                let (g, x) = (&g[c0..c0 + w], &x[c0..c0 + w]);
                if let (Ok(g), Ok(x)) = (<&[T; LANES]>::try_from(g), <&[T; LANES]>::try_from(x)) {
                    for k in 0..LANES {
                        add(k, g[k], x[k]);
                    }
                } else {
                    for k in 0..w {
                        add(k, g[k], x[k]);
                    }
                }
            }
            sg[c0..c0 + w].copy_from_slice(&ag[..w]);
            sb[c0..c0 + w].copy_from_slice(&ab[..w]);
        }
        (sg, sb)
    }
}

/// What [`bn_dx_h`] needs beyond the layer's map: `a = γ·inv_std/N`, the masked sums, `N`.
struct DxSums<'a, T> {
    a: &'a [T],
    dgamma: &'a [T],
    dbeta: &'a [T],
    n: T,
}

fastreg_simd::dispatch! {
    /// BN backward for one chunk from `h`: `dx = a·(N·g − m·Σg − m·x̂·Σg x̂)`, `g` masked by the ReLU
    /// (`γ x̂ + β > 0`); every element of `o` written.
    fn bn_dx_h / bn_dx_h_at <S, T: Real>(_s, g: &[T], h: &[T], mult: &[T], nm: &Norm<T>, s: &DxSums<T>, o: &mut [MaybeUninit<T>]) {
        let c = s.a.len();
        assert!(g.len() == o.len() && h.len() == o.len() && o.len() == mult.len() * c, "bn_dx_h: ragged chunk");
        let (mean, inv_std, gamma, beta) = (&nm.mean[..c], &nm.inv_std[..c], &nm.gamma[..c], &nm.beta[..c]);
        let (a, dg, db, n) = (&s.a[..c], &s.dgamma[..c], &s.dbeta[..c], s.n);
        for (((o, g), h), &w) in o.chunks_exact_mut(c).zip(g.chunks_exact(c)).zip(h.chunks_exact(c)).zip(mult) {
            for (((o, g), h), k) in o.iter_mut().zip(g).zip(h).zip(0..c) {
                let xh = (*h - mean[k]) * inv_std[k];
                let gk = if gamma[k] * xh + beta[k] > T::zero() { *g } else { T::zero() };
                o.write(a[k] * (n * gk - w * db[k] - w * xh * dg[k]));
            }
        }
    }
}

#[cfg(test)]
#[path = "stack_tests.rs"]
mod tests;
