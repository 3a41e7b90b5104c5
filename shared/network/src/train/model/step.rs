//! The training step: the forward pass in training mode and its backward pass over a batch, layer
//! by layer (SA, FP, self and cross CGConv, the official loss).

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::*;

/// Row-parallel `y = x Wᵀ` (no bias).
fn plinear<T: Real>(x: &[T], rows: usize, w: &[T], inp: usize, out: usize) -> Vec<T> {
    assert_eq!(x.len(), rows * inp, "plinear: input is not {rows}×{inp}");
    // written without a zeroing pass (recycled heap memory would be zeroed, then overwritten)
    let mut y = Vec::with_capacity(rows * out);
    y.spare_capacity_mut()[..rows * out].par_chunks_mut(ROW_CHUNK * out).zip(x.par_chunks(ROW_CHUNK * inp)).for_each(
        |(yc, xc)| {
            T::gemm_uninit(xc.len() / inp, inp, out, xc, w, 1, inp as isize, yc);
        },
    );
    // SAFETY: the chunkings of `x` (rows×inp, asserted) and `y` pair up block for block, and
    // `gemm_uninit` writes every element of its block.
    unsafe { y.set_len(rows * out) };
    y
}

/// A linear layer's input in its backward pass: stored rows, or `relu(γ x̂ + β)` recomputed from the
/// previous BatchNorm's cache block by block (never materialised whole).
#[derive(Clone, Copy)]
enum Input<'a, T> {
    Rows(&'a [T]),
    BnRelu(&'a BnCache<T>, &'a [T], &'a [T]),
}

/// Row-parallel gradients of [`plinear`]: `(dx, dW)` (dx empty unless `need_dx`); dW summed over
/// blocks in order.
fn plinear_backward<T: Real>(
    x: Input<T>,
    dy: &[T],
    w: &[T],
    inp: usize,
    out: usize,
    need_dx: bool,
) -> (Vec<T>, Vec<T>) {
    let rows = dy.len() / out;
    let mut dx = Vec::new();
    let block = |b: usize, dxc: Option<&mut [MaybeUninit<T>]>| -> Vec<T> {
        let (r0, r1) = (b * ROW_CHUNK, ((b + 1) * ROW_CHUNK).min(rows));
        let dc = &dy[r0 * out..r1 * out];
        let xc: std::borrow::Cow<[T]> = match x {
            Input::Rows(v) => std::borrow::Cow::Borrowed(&v[r0 * inp..r1 * inp]),
            Input::BnRelu(bn, g, be) => {
                std::borrow::Cow::Owned(bn_relu_rows(&bn.xhat[r0 * inp..r1 * inp], &g[..inp], &be[..inp]))
            }
        };
        let n = r1 - r0;
        let mut dw = vec![T::zero(); out * inp];
        T::gemm_strided(out, n, inp, dc, 1, out as isize, &xc, inp as isize, 1, &mut dw, false);
        if let Some(dxc) = dxc {
            T::gemm_uninit(n, out, inp, dc, w, inp as isize, 1, dxc);
        }
        dw
    };
    let parts: Vec<Vec<T>> = if need_dx {
        dx.reserve_exact(rows * inp);
        let parts = dx.spare_capacity_mut()[..rows * inp]
            .par_chunks_mut(ROW_CHUNK * inp)
            .enumerate()
            .map(|(b, dxc)| block(b, Some(dxc)))
            .collect();
        // SAFETY: block b writes all of its chunk, rows b·ROW_CHUNK.. of `dx` (`gemm_uninit` writes
        // every element of the n×inp block it is given).
        unsafe { dx.set_len(rows * inp) };
        parts
    } else {
        (0..rows.div_ceil(ROW_CHUNK)).into_par_iter().map(|b| block(b, None)).collect()
    };
    let mut dw = vec![T::zero(); out * inp];
    for p in parts {
        for (s, v) in dw.iter_mut().zip(p) {
            *s += v;
        }
    }
    (dx, dw)
}

fastreg_simd::dispatch! {
    /// `relu(γ x̂ + β)` row by row (the recomputed input of a linear layer's backward).
    fn bn_relu_rows / bn_relu_rows_at <S, T: Real>(_s, xhat: &[T], g: &[T], be: &[T]) -> Vec<T> {
        let c = g.len();
        let mut out = vec![T::zero(); xhat.len()];
        for (o, h) in out.chunks_exact_mut(c).zip(xhat.chunks_exact(c)) {
            for (((o, h), g), b) in o.iter_mut().zip(h).zip(g).zip(&be[..c]) {
                *o = (*g * *h + *b).max(T::zero());
            }
        }
        out
    }
}

fn record<T: Real>(stats: &mut Vec<BatchStats>, prefix: String, s: &BnStats<T>) {
    let f = |v: &[T]| v.iter().map(|x| x.to_f64().unwrap_or(f64::NAN)).collect();
    stats.push(BatchStats { prefix, mean: f(&s.mean), var: f(&s.var), count: s.count.to_f64().unwrap_or(0.0) });
}

/// `[W_top | W_bot]` (`d × 2d`) split into two contiguous `d × d` halves.
fn halves<T: Real>(w: &[T], d: usize) -> (Vec<T>, Vec<T>) {
    let top = (0..d).flat_map(|o| w[o * 2 * d..o * 2 * d + d].iter().copied()).collect();
    let bot = (0..d).flat_map(|o| w[o * 2 * d + d..(o + 1) * 2 * d].iter().copied()).collect();
    (top, bot)
}

fn join_halves<T: Real>(top: &[T], bot: &[T], d: usize) -> Vec<T> {
    (0..d).flat_map(|o| top[o * d..(o + 1) * d].iter().chain(&bot[o * d..(o + 1) * d]).copied()).collect()
}

fn to_t<T: Real>(v: &[f32]) -> Vec<T> {
    v.iter().map(|x| T::cast(f64::from(*x))).collect()
}

impl<T: Real> TrainModel<T> {
    /// SA layer `l` over every cloud: gather `[x_nbr − centre, f_nbr]` for each group's distinct rows
    /// (multiplicity = copies), (conv + BN + ReLU)*, max over the group. Beyond SA1 the first layer's
    /// feature part `W_f f` is computed once per point and gathered (`stack::Gathered`).
    fn sa_forward(
        &self,
        l: usize,
        geo: &[&CloudGeometry],
        prev_xyz: &[&[[f32; 3]]],
        feat: &[T],
        cin: usize,
        stats: &mut Vec<BatchStats>,
    ) -> (Vec<T>, SaCache<T>) {
        let spec = &self.arch.sa[l];
        let ns = spec.nsample;
        // SA1's single input channel rides in the rows; deeper levels gather `W_f f`
        let gather = cin > 1;
        let (mut x0, mut src, mut mult, mut seg) = (Vec::new(), Vec::new(), Vec::new(), vec![0usize]);
        let mut clouds = vec![(0usize, 0usize)];
        let mut offset = 0;
        for (c, g) in geo.iter().enumerate() {
            let pts = prev_xyz[c];
            for (k, ctr) in g.centres[l].iter().enumerate() {
                let grp = &g.groups[l][k * ns..(k + 1) * ns];
                let uniq = 1 + grp[1..].iter().take_while(|&&x| x != grp[0]).count();
                for (u, &n) in grp[..uniq].iter().enumerate() {
                    let p = pts[n as usize];
                    x0.extend((0..3).map(|a| T::cast(f64::from(p[a] - ctr[a]))));
                    let row = offset + n as usize;
                    if !gather {
                        x0.extend_from_slice(&feat[row * cin..(row + 1) * cin]);
                    }
                    src.push(row as u32);
                    mult.push(T::cast(if u == 0 { (ns - uniq + 1) as f64 } else { 1.0 }));
                }
                seg.push(src.len());
            }
            offset += pts.len();
            clouds.push((src.len(), offset));
        }
        let eps = T::cast(LossConfig::default().bn_eps);
        let (wx, wf) = self.first_layer_split(l, cin);
        let c1 = spec.channels[1];
        let pf = if gather { plinear(feat, offset, &wf, cin, c1) } else { Vec::new() };
        let layers = self.sa_stack(l, gather.then_some(&wx[..]));
        let gathered = gather.then_some(stack::Gathered { src: &src, pf: &pf });
        let mut fwd = stack::forward(&x0, gathered, &mult, &layers, &seg, eps);
        for (k, st) in fwd.layers.iter().enumerate() {
            let prefix = Arch::sa_prefix(l, k);
            record(stats, names::conv_bn(&prefix), &st.stats);
        }
        let out = std::mem::take(&mut fwd.out);
        (out, SaCache { x0, src, mult, seg, fwd, clouds })
    }

    /// SA level `l`'s layers as a fused stack; with `wx`, the first layer is its relative-xyz part.
    fn sa_stack<'a>(&'a self, l: usize, wx: Option<&'a [T]>) -> Vec<stack::Layer<'a, T>> {
        let ch = &self.arch.sa[l].channels;
        (0..ch.len() - 1)
            .map(|k| {
                let prefix = Arch::sa_prefix(l, k);
                let (w, inp) = match (k, wx) {
                    (0, Some(wx)) => (wx, 3),
                    _ => (self.p(&names::conv_weight(&prefix)), ch[k]),
                };
                stack::Layer {
                    w,
                    gamma: self.p(&names::weight(&names::conv_bn(&prefix))),
                    beta: self.p(&names::bias(&names::conv_bn(&prefix))),
                    inp,
                    out: ch[k + 1],
                }
            })
            .collect()
    }

    /// The first layer's `W = [W_x | W_f]` (`c1 × (3 + cin)`) as `W_x` (`c1 × 3`) and `W_f` (`c1 × cin`).
    fn first_layer_split(&self, l: usize, cin: usize) -> (Vec<T>, Vec<T>) {
        let w = self.p(&names::conv_weight(&Arch::sa_prefix(l, 0)));
        let width = 3 + cin;
        let wx = w.chunks_exact(width).flat_map(|r| r[..3].iter().copied()).collect();
        let wf = w.chunks_exact(width).flat_map(|r| r[3..].iter().copied()).collect();
        (wx, wf)
    }

    /// Backward of [`sa_forward`](Self::sa_forward) (`feat`: the same input features); returns
    /// d(previous level's features) when `need_input` (the input intensities need none).
    #[allow(clippy::too_many_arguments)]
    fn sa_backward(
        &self,
        l: usize,
        cache: &SaCache<T>,
        feat: &[T],
        dout: &[T],
        cin: usize,
        n_prev: usize,
        need_input: bool,
        grads: &mut [T],
    ) -> Option<Vec<T>> {
        let gather = cin > 1;
        let (wx, wf) = self.first_layer_split(l, cin);
        let layers = self.sa_stack(l, gather.then_some(&wx[..]));
        let (grads_l, d0) =
            stack::backward(&cache.x0, &cache.mult, &layers, &cache.seg, &cache.fwd, dout, need_input || gather);
        for (k, g) in grads_l.iter().enumerate() {
            let prefix = Arch::sa_prefix(l, k);
            self.add_grad(grads, &names::weight(&names::conv_bn(&prefix)), &g.dgamma);
            self.add_grad(grads, &names::bias(&names::conv_bn(&prefix)), &g.dbeta);
            if k > 0 || !gather {
                self.add_grad(grads, &names::conv_weight(&prefix), &g.dw);
            }
        }
        let d0 = d0?;
        let prefix0 = names::conv_weight(&Arch::sa_prefix(l, 0));
        if !gather {
            // d x0: scatter the feature columns to the source rows (a unique row's gradient already sums
            // its copies)
            let width = 3 + cin;
            let mut df = vec![T::zero(); n_prev * cin];
            for (r, &s) in cache.src.iter().enumerate() {
                let s = s as usize;
                for c in 0..cin {
                    df[s * cin + c] += d0[r * width + 3 + c];
                }
            }
            return need_input.then_some(df);
        }
        // d0 is the first layer's d h: d(W_f f) per point is the sum over the rows gathered from it
        // (each cloud's rows read only its own points, so the clouds scatter in parallel)
        let c1 = self.arch.sa[l].channels[1];
        let mut dpf = vec![T::zero(); n_prev * c1];
        let mut parts = Vec::with_capacity(cache.clouds.len());
        let mut rest = &mut dpf[..];
        for w in cache.clouds.windows(2) {
            let (mine, tail) = rest.split_at_mut((w[1].1 - w[0].1) * c1);
            parts.push((w[0], w[1].0, mine));
            rest = tail;
        }
        parts.into_par_iter().for_each(|((r0, p0), r1, d)| {
            for r in r0..r1 {
                let s = cache.src[r] as usize - p0;
                for (a, b) in d[s * c1..(s + 1) * c1].iter_mut().zip(&d0[r * c1..(r + 1) * c1]) {
                    *a += *b;
                }
            }
        });
        let (df, dwf) = plinear_backward(Input::Rows(feat), &dpf, &wf, cin, c1, need_input);
        let dwx = &grads_l[0].dw;
        let dw0: Vec<T> =
            (0..c1).flat_map(|o| dwx[o * 3..o * 3 + 3].iter().chain(&dwf[o * cin..(o + 1) * cin]).copied()).collect();
        self.add_grad(grads, &prefix0, &dw0);
        need_input.then_some(df)
    }

    /// FP over every cloud: three-NN interpolation of SA4 onto the keypoints, `[interp, f3]` →
    /// 2 × (conv + BN + ReLU), plus `f3`.
    fn fp_forward(
        &self,
        geo: &[&CloudGeometry],
        f3: &[T],
        f4: &[T],
        stats: &mut Vec<BatchStats>,
    ) -> (Vec<T>, FpCache<T>) {
        let [cin, hid, d] = self.arch.fp;
        let c4 = cin - d;
        let (n3, n4) = (self.arch.sa[2].npoint, self.arch.sa[3].npoint);
        let rows = geo.len() * n3;
        let mut x = vec![T::zero(); rows * cin];
        for (c, g) in geo.iter().enumerate() {
            for (i, (ii, w)) in g.fp_nn.iter().enumerate() {
                let r = c * n3 + i;
                let row = &mut x[r * cin..(r + 1) * cin];
                for k in 0..3 {
                    let wk = T::cast(f64::from(w[k]));
                    let src = &f4[(c * n4 + ii[k]) * c4..(c * n4 + ii[k] + 1) * c4];
                    for ch in 0..c4 {
                        row[ch] += wk * src[ch];
                    }
                }
                row[c4..].copy_from_slice(&f3[r * d..(r + 1) * d]);
            }
        }
        let eps = T::cast(LossConfig::default().bn_eps);
        let (p0, p1) = (Arch::fp_prefix(0), Arch::fp_prefix(1));
        let h0 = plinear(&x, rows, self.p(&names::conv_weight(&p0)), cin, hid);
        let (g0, b0) = (self.p(&names::weight(&names::conv_bn(&p0))), self.p(&names::bias(&names::conv_bn(&p0))));
        let (a1, bn0) = batchnorm_train_act(&h0, hid, None, g0, b0, eps, true);
        let h1 = plinear(&a1, rows, self.p(&names::conv_weight(&p1)), hid, d);
        let (mut out, bn1) = batchnorm_train(
            &h1,
            d,
            None,
            self.p(&names::weight(&names::conv_bn(&p1))),
            self.p(&names::bias(&names::conv_bn(&p1))),
            eps,
        );
        for (o, f) in out.iter_mut().zip(f3) {
            *o = o.max(T::zero()) + *f;
        }
        record(stats, names::conv_bn(&p0), &bn0.stats);
        record(stats, names::conv_bn(&p1), &bn1.stats);
        (out, FpCache { x, bn: [bn0, bn1] })
    }

    /// Backward of [`fp_forward`](Self::fp_forward): `(d f3, d f4)`.
    fn fp_backward(&self, geo: &[&CloudGeometry], cache: &FpCache<T>, dout: &[T], grads: &mut [T]) -> (Vec<T>, Vec<T>) {
        let [cin, hid, d] = self.arch.fp;
        let c4 = cin - d;
        let (n3, n4) = (self.arch.sa[2].npoint, self.arch.sa[3].npoint);
        let (p0, p1) = (Arch::fp_prefix(0), Arch::fp_prefix(1));
        let (g0, b0) = (self.p(&names::weight(&names::conv_bn(&p0))), self.p(&names::bias(&names::conv_bn(&p0))));
        let (g1, b1) = (self.p(&names::weight(&names::conv_bn(&p1))), self.p(&names::bias(&names::conv_bn(&p1))));
        let mut df3 = dout.to_vec();
        let (dh1, dg1, db1) = batchnorm_train_act_backward(dout, d, None, g1, Some(b1), &cache.bn[1]);
        self.add_grad(grads, &names::weight(&names::conv_bn(&p1)), &dg1);
        self.add_grad(grads, &names::bias(&names::conv_bn(&p1)), &db1);
        let w1 = self.p(&names::conv_weight(&p1));
        let (da1, dw1) = plinear_backward(Input::BnRelu(&cache.bn[0], g0, b0), &dh1, w1, hid, d, true);
        self.add_grad(grads, &names::conv_weight(&p1), &dw1);
        let (dh0, dg0, db0) = batchnorm_train_act_backward(&da1, hid, None, g0, Some(b0), &cache.bn[0]);
        self.add_grad(grads, &names::weight(&names::conv_bn(&p0)), &dg0);
        self.add_grad(grads, &names::bias(&names::conv_bn(&p0)), &db0);
        let (dx, dw0) = plinear_backward(Input::Rows(&cache.x), &dh0, self.p(&names::conv_weight(&p0)), cin, hid, true);
        self.add_grad(grads, &names::conv_weight(&p0), &dw0);
        let mut df4 = vec![T::zero(); geo.len() * n4 * c4];
        for (c, g) in geo.iter().enumerate() {
            for (i, (ii, w)) in g.fp_nn.iter().enumerate() {
                let r = c * n3 + i;
                for k in 0..3 {
                    let wk = T::cast(f64::from(w[k]));
                    let dst = (c * n4 + ii[k]) * c4;
                    for ch in 0..c4 {
                        df4[dst + ch] += wk * dx[r * cin + ch];
                    }
                }
                for ch in 0..d {
                    df3[r * d + ch] += dx[r * cin + c4 + ch];
                }
            }
        }
        (df3, df4)
    }

    /// CGConv (semantics §2) with sources = targets = the rows of `x`: `out_i = BN(max_{j→i} σ(lin_f
    /// [x_i‖x_j]) softplus(lin_s [x_i‖x_j])) + x_i`, 0 aggregated by nodes without edges.
    fn cg_forward(&self, conv: usize, x: &[T], edges: &Edges, stats: &mut Vec<BatchStats>) -> (Vec<T>, CgCache<T>) {
        let d = self.arch.dim();
        let n = x.len() / d;
        let pre = names::cgconv(conv);
        let (ft, fb) = halves(self.p(&names::weight(&names::part(&pre, names::CGCONV_LINEARS[0]))), d);
        let (st, sb) = halves(self.p(&names::weight(&names::part(&pre, names::CGCONV_LINEARS[1]))), d);
        let af = linear(x, n, &ft, Some(self.p(&names::bias(&names::part(&pre, names::CGCONV_LINEARS[0])))), d, d);
        let as_ = linear(x, n, &st, Some(self.p(&names::bias(&names::part(&pre, names::CGCONV_LINEARS[1])))), d, d);
        let bf = linear(x, n, &fb, None, d, d);
        let bs = linear(x, n, &sb, None, d, d);
        let (aggr, arg) = gate_max(&af, &as_, &bf, &bs, edges, d);
        let eps = T::cast(LossConfig::default().bn_eps);
        let (mut y, bn) = batchnorm_train(
            &aggr,
            d,
            None,
            self.p(&names::weight(&names::cgconv_bn(&pre))),
            self.p(&names::bias(&names::cgconv_bn(&pre))),
            eps,
        );
        for (o, v) in y.iter_mut().zip(x) {
            *o += *v;
        }
        record(stats, names::cgconv_bn(&pre), &bn.stats);
        (y, CgCache { x: x.to_vec(), af, as_, bf, bs, arg, bn })
    }

    fn cg_backward(&self, conv: usize, cache: &CgCache<T>, dout: &[T], grads: &mut [T]) -> Vec<T> {
        let d = self.arch.dim();
        let n = cache.x.len() / d;
        let pre = names::cgconv(conv);
        let (daggr, dg, db) =
            batchnorm_train_backward(dout, d, None, self.p(&names::weight(&names::cgconv_bn(&pre))), &cache.bn);
        self.add_grad(grads, &names::weight(&names::cgconv_bn(&pre)), &dg);
        self.add_grad(grads, &names::bias(&names::cgconv_bn(&pre)), &db);
        let [daf, das, dbf, dbs] =
            gate_max_backward(&cache.af, &cache.as_, &cache.bf, &cache.bs, &cache.arg, &daggr, d, n);
        let mut dx = dout.to_vec();
        for (lin, da, dbb) in [("lin_f", &daf, &dbf), ("lin_s", &das, &dbs)] {
            let (top, bot) = halves(self.p(&names::weight(&names::part(&pre, lin))), d);
            let (dx1, dwt, dbias) = linear_backward(&cache.x, da, n, &top, d, d);
            let (dx2, dwb, _) = linear_backward(&cache.x, dbb, n, &bot, d, d);
            self.add_grad(grads, &names::weight(&names::part(&pre, lin)), &join_halves(&dwt, &dwb, d));
            self.add_grad(grads, &names::bias(&names::part(&pre, lin)), &dbias);
            for ((o, a), b) in dx.iter_mut().zip(dx1).zip(dx2) {
                *o += a + b;
            }
        }
        dx
    }

    /// Forward and backward over a batch; `None` when no pair has a ground-truth correspondence (the
    /// official code would divide by zero, semantics §3).
    pub fn step(&self, batch: &[PreparedPair], loss_cfg: &LossConfig) -> Option<StepOutput<T>> {
        self.run(batch, loss_cfg, true)
    }

    /// The forward pass of [`Self::step`] alone, in training mode: loss, accuracy and the BN batch
    /// statistics, `grads` left empty (BN re-estimation needs no gradient).
    pub fn forward_stats(&self, batch: &[PreparedPair], loss_cfg: &LossConfig) -> Option<StepOutput<T>> {
        self.run(batch, loss_cfg, false)
    }

    fn run(&self, batch: &[PreparedPair], loss_cfg: &LossConfig, backward: bool) -> Option<StepOutput<T>> {
        let npos_total: usize = batch.iter().map(PreparedPair::positives).sum();
        if npos_total == 0 || batch.is_empty() {
            return None;
        }
        let geo: Vec<&CloudGeometry> = batch.iter().flat_map(|p| p.clouds.iter().map(|c| &c.0)).collect();
        let nc = geo.len();
        let (n3, d) = (self.arch.keypoints(), self.arch.dim());
        let mut stats = Vec::new();
        let mut clock = std::time::Instant::now();
        let mut times = [0f64; 4];
        let mut lap = |slot: usize| {
            times[slot] = clock.elapsed().as_secs_f64();
            clock = std::time::Instant::now();
        };

        // encoder
        let inten: Vec<T> = batch.iter().flat_map(|p| p.clouds.iter().flat_map(|c| to_t::<T>(&c.1))).collect();
        let mut levels: Vec<Vec<T>> = Vec::new();
        let mut caches = Vec::new();
        let mut cin = 1;
        let inputs: Vec<&[[f32; 3]]> =
            batch.iter().flat_map(|p| p.clouds.iter().map(|c| c.0.input.as_slice())).collect();
        for l in 0..4 {
            let prev_xyz: Vec<&[[f32; 3]]> =
                if l == 0 { inputs.clone() } else { geo.iter().map(|g| g.centres[l - 1].as_slice()).collect() };
            let feat = if l == 0 { &inten } else { &levels[l - 1] };
            let (out, cache) = self.sa_forward(l, &geo, &prev_xyz, feat, cin, &mut stats);
            cin = *self.arch.sa[l].channels.last().unwrap_or(&cin);
            levels.push(out);
            caches.push(cache);
        }
        let (fenc, fp_cache) = self.fp_forward(&geo, &levels[2], &levels[3], &mut stats);
        lap(0);

        // attention
        let attention = self.arch.attention;
        let mut f = fenc.clone();
        let mut self_caches = Vec::new();
        let mut cross_cache = None;
        if attention != AttentionMode::None {
            for side in 0..2 {
                let rows: Vec<usize> = (0..nc).filter(|c| c % 2 == side).collect();
                let x: Vec<T> = rows.iter().flat_map(|&c| f[c * n3 * d..(c + 1) * n3 * d].iter().copied()).collect();
                let mut edges: Edges = Vec::with_capacity(rows.len() * n3);
                for (k, &c) in rows.iter().enumerate() {
                    edges.extend(geo[c].self_edges.iter().map(|e| e.iter().map(|j| j + (k * n3) as u32).collect()));
                }
                let (y, cache) = self.cg_forward(1, &x, &edges, &mut stats);
                for (k, &c) in rows.iter().enumerate() {
                    f[c * n3 * d..(c + 1) * n3 * d].copy_from_slice(&y[k * n3 * d..(k + 1) * n3 * d]);
                }
                self_caches.push((rows, cache));
            }
            let ff32: Vec<f32> = f.iter().map(|v| v.to_f32().unwrap_or(f32::NAN)).collect();
            let mut edges: Edges = vec![Vec::new(); nc * n3];
            for b in 0..batch.len() {
                let (s, t) = (2 * b, 2 * b + 1);
                let fs = &ff32[s * n3 * d..(s + 1) * n3 * d];
                let ft = &ff32[t * n3 * d..(t + 1) * n3 * d];
                let mut link = |from: usize, to: usize, table: Vec<Vec<u32>>| {
                    for (j, row) in table.iter().enumerate() {
                        for &i in row {
                            edges[to * n3 + i as usize].push((from * n3 + j) as u32);
                        }
                    }
                };
                link(s, t, cosine_knn_k(fs, ft, d, self.arch.k));
                if attention == AttentionMode::Symmetric {
                    link(t, s, cosine_knn_k(ft, fs, d, self.arch.k));
                }
            }
            let (y, cache) = self.cg_forward(2, &f, &edges, &mut stats);
            f = y;
            cross_cache = Some(cache);
        }

        // loss (semantics §3), batch-normalised: pair b's loss weighs npos_b / N_pos
        let norm = l2_normalise(&f, d);
        let mut dnorm = if backward { vec![T::zero(); f.len()] } else { Vec::new() };
        let (mut loss, mut correct) = (0f64, 0usize);
        let (temp, lambda) = (T::cast(loss_cfg.temperature), T::cast(loss_cfg.lambda));
        for (b, pair) in batch.iter().enumerate() {
            let (s, t) = (2 * b, 2 * b + 1);
            let fs = &norm[s * n3 * d..(s + 1) * n3 * d];
            let ft = &norm[t * n3 * d..(t + 1) * n3 * d];
            let Some((lb, grad, npos)) = match_loss(fs, ft, d, &pair.gt, temp, lambda, backward) else {
                continue;
            };
            let w = npos as f64 / npos_total as f64;
            loss += w * lb.to_f64().unwrap_or(f64::NAN);
            if let Some((d0, d1)) = grad {
                let wt = T::cast(w);
                for (o, v) in dnorm[s * n3 * d..(s + 1) * n3 * d].iter_mut().zip(d0) {
                    *o = v * wt;
                }
                for (o, v) in dnorm[t * n3 * d..(t + 1) * n3 * d].iter_mut().zip(d1) {
                    *o = v * wt;
                }
            }
            correct += count_correct(fs, ft, d, &pair.gt);
        }

        lap(1);
        if !backward {
            return Some(StepOutput { loss, grads: Vec::new(), positives: npos_total, correct, stats, times });
        }

        // backward
        let mut grads = vec![T::zero(); self.params.len()];
        let mut df = l2_normalise_backward(&f, &dnorm, d);
        if let Some(cache) = &cross_cache {
            df = self.cg_backward(2, cache, &df, &mut grads);
        }
        for (rows, cache) in self_caches.iter().rev() {
            let dy: Vec<T> = rows.iter().flat_map(|&c| df[c * n3 * d..(c + 1) * n3 * d].iter().copied()).collect();
            let dx = self.cg_backward(1, cache, &dy, &mut grads);
            for (k, &c) in rows.iter().enumerate() {
                df[c * n3 * d..(c + 1) * n3 * d].copy_from_slice(&dx[k * n3 * d..(k + 1) * n3 * d]);
            }
        }
        lap(2);
        let (df3, df4) = self.fp_backward(&geo, &fp_cache, &df, &mut grads);
        let mut dlevel = [None, None, Some(df3), Some(df4)];
        for l in (0..4).rev() {
            let Some(dout) = dlevel[l].take() else { continue };
            let cin_l = if l == 0 { 1 } else { *self.arch.sa[l - 1].channels.last().unwrap_or(&1) };
            let n_prev: usize =
                if l == 0 { inputs.iter().map(|x| x.len()).sum() } else { nc * self.arch.sa[l - 1].npoint };
            let feat = if l == 0 { &inten } else { &levels[l - 1] };
            let dprev = self.sa_backward(l, &caches[l], feat, &dout, cin_l, n_prev, l > 0, &mut grads);
            if l > 0 {
                let dprev = dprev.unwrap_or_default();
                dlevel[l - 1] = Some(match dlevel[l - 1].take() {
                    Some(mut acc) => {
                        for (a, v) in acc.iter_mut().zip(dprev) {
                            *a += v;
                        }
                        acc
                    }
                    None => dprev,
                });
            }
        }
        lap(3);
        Some(StepOutput { loss, grads, positives: npos_total, correct, stats, times })
    }
}

/// Rows whose argmax similarity is the ground-truth match.
fn count_correct<T: Real>(f0: &[T], f1: &[T], d: usize, gt: &[Option<u32>]) -> usize {
    let n1 = f1.len() / d;
    gt.iter()
        .enumerate()
        .filter(|(i, g)| {
            let Some(j) = g else { return false };
            let row = &f0[i * d..(i + 1) * d];
            let mut best = (T::neg_infinity(), 0usize);
            for k in 0..n1 {
                let s: T = row.iter().zip(&f1[k * d..(k + 1) * d]).map(|(a, b)| *a * *b).sum();
                if s > best.0 {
                    best = (s, k);
                }
            }
            best.1 == *j as usize
        })
        .count()
}
