//! Graph attention (semantics §2): CGConv over spatial neighbours (self), then CGConv over cosine-nearest
//! features (cross), with PyG 1.7.2 / torch_cluster 1.5.9 semantics.
//!
//! `[x_i ‖ x_j] W = x_i W_top + x_j W_bot`, so each linear map is two per-node products (512 × 128 ×
//! 128) instead of one per edge (16 384 × 256 × 128); the per-edge work is the gate
//! `σ(a_i + b_j) · softplus(c_i + d_j)` and the max. The gate's exponentials are factored per node
//! (`e^{x_i + x_j} = 2^{n_i + n_j}·m_i m_j`, see `gate_factors`), so an edge costs products and
//! power-of-two scales (`vscalefps` on AVX-512, one exponent product elsewhere) instead of
//! exponentials, at every level.

use fastreg_registration::search::dist2;
use rayon::prelude::*;

use crate::dense::par_dense;
use crate::gemm::matmul_abt;
use crate::model::{AttentionMode, CgConv, Linear, Network};
use crate::weights::FEATURE_DIM;

/// Neighbours per node in both graphs.
pub const K: usize = 32;
const D: usize = FEATURE_DIM;

use crate::fastmath::vector::{exp2_half, ln1p, ln1p_tables, reduce};
use fastreg_simd::Simd;

/// Per-node factors of the gate's exponentials, `ROW = 6·D` values per node: `[s, 2^f, 2^−f, n,
/// m_σ, n_σ]` with `s·log₂e = n + f` (so `e^{±(s_i + s_j)} = 2^{±(n_i + n_j)}·(2^{±f_i} 2^{±f_j})`)
/// and `e^{−a} = 2^{n_σ}·m_σ` for the sigmoid's pre-activation a.
const ROW: usize = 6 * D;

/// Nodes per task of [`gate_factors`].
const FACTOR_NODES: usize = 32;

/// The factors of `n` nodes from their sigmoid (`sig`) and softplus (`sp`) pre-activations, in a
/// scratch buffer (hand it back with `scratch::give`).
fn gate_factors(sig: &[f32], sp: &[f32], n: usize) -> crate::aligned::AlignedF32 {
    let mut out = crate::scratch::take(n * ROW);
    out.par_chunks_mut(FACTOR_NODES * ROW).enumerate().for_each(|(t, rows)| {
        let nodes = t * FACTOR_NODES * D..(t * FACTOR_NODES + rows.len() / ROW) * D;
        factor_rows(&sig[nodes.clone()], &sp[nodes], rows)
    });
    out
}

/// One vector of channels' factors from the sigmoid (`a`) and softplus (`s`) pre-activations, in
/// [`ROW`] order.
#[inline(always)]
fn factor<S: Simd>(s: S, a: S::F, sp: S::F) -> [S::F; 6] {
    let zero = s.splat(0.0);
    let (n, f) = reduce(s, sp);
    let (na, fa) = reduce(s, s.sub(zero, a));
    [sp, exp2_half(s, f), exp2_half(s, s.sub(zero, f)), n, exp2_half(s, fa), na]
}

fastreg_simd::dispatch! {
    /// [`factor`] for every node of `sig` and `sp` (D values each) into `rows` (ROW each).
    fn factor_rows / factor_rows_at <S>(s, sig: &[f32], sp: &[f32], rows: &mut [f32]) {
        assert!(sig.len() == sp.len() && rows.len() == sig.len() / D * ROW, "gate factors: {} nodes", rows.len() / ROW);
        for ((a, t), row) in sig.chunks_exact(D).zip(sp.chunks_exact(D)).zip(rows.chunks_exact_mut(ROW)) {
            for c in (0..D).step_by(S::LANES) {
                // SAFETY: c + LANES ≤ D (D is a multiple of every level's lanes); the row holds 6·D.
                unsafe {
                    let v = factor(s, s.load(a.as_ptr().add(c)), s.load(t.as_ptr().add(c)));
                    for (k, v) in v.into_iter().enumerate() {
                        s.store(row.as_mut_ptr().add(k * D + c), v);
                    }
                }
            }
        }
    }
}

fastreg_simd::dispatch! {
    /// `aggr = max(aggr, max_{j ∈ edges} σ(a_i + b_j)·softplus(s_i + t_j))` from the target node's
    /// pre-activations (`ai`, `si`) and the sources' factors (`src`, [`ROW`] per node): per edge and
    /// vector, `y = e^{−|s|}` as the factored `e^{±s}` chosen by the sign of s, `softplus(s) = max(s, 0) +
    /// ln(1 + y)`, `e^{−a}` factored (its exponent capped at 126 so `1 + e^{−a}` stays finite; the
    /// quotient then flushes to 0 as the exact one underflows), and the quotient by a refined
    /// reciprocal and one residual step. Every edge must index a row of `src`.
    fn gate_max / gate_max_at <S>(s, ai: &[f32], si: &[f32], src: &[f32], edges: &[u32], aggr: &mut [f32; D]) {
        assert!(ai.len() == D && si.len() == D && edges.iter().all(|&j| (j as usize + 1) * ROW <= src.len()), "gate: edge out of range");
        let t = ln1p_tables();
        let t = (s.lut_new(&t.0), s.lut_new(&t.1));
        let (one, zero, cap) = (s.splat(1.0), s.splat(0.0), s.splat(126.0));
        for c in (0..D).step_by(S::LANES) {
            // SAFETY: c + LANES ≤ D; every edge's ROW lies inside `src` (asserted above).
            unsafe {
                // the target node's own factors, in registers (only this row uses them)
                let [s_i, mp_i, mn_i, n_i, ms_i, ns_i] = factor(s, s.load(ai.as_ptr().add(c)), s.load(si.as_ptr().add(c)));
                let mut m = s.load(aggr.as_ptr().add(c));
                for &j in edges {
                    let r = src.as_ptr().add(j as usize * ROW + c);
                    let l = |k: usize| s.load(r.add(k * D));
                    let sum = s.add(s_i, l(0));
                    let n = s.add(n_i, l(3));
                    // y = e^{−|s|}: the factored e^{s} where s < 0, e^{−s} where s ≥ 0; its exponent
                    // is at most 1, and one below −126 leaves y below f32's normals (flushed)
                    let (mi, e) = (s.select_neg(sum, mp_i, mn_i), s.select_neg(sum, n, s.sub(zero, n)));
                    let y = s.scale_pow2_normal(s.mul(mi, s.select_neg(sum, l(1), l(2))), e);
                    let sp = s.add(s.max(sum, zero), ln1p(s, &t, y));
                    let ns = s.min(s.add(ns_i, l(5)), cap);
                    let den = s.add(one, s.scale_pow2_normal(s.mul(ms_i, l(4)), ns));
                    let rc = s.recip(den);
                    let q = s.mul(sp, rc);
                    m = s.max(m, s.mul_add(s.neg_mul_add(den, q, sp), rc, q));
                }
                s.store(aggr.as_mut_ptr().add(c), m);
            }
        }
    }
}

/// Flush-to-zero and denormals-are-zero on this thread until dropped (x86-64; elsewhere nothing).
/// Messages below f32's smallest normal (1.2·10⁻³⁸) then become 0 instead of taking a microcode
/// assist per vector; a max over messages next to BN's shift cannot see the difference.
struct FlushSubnormals(u32);

impl FlushSubnormals {
    fn new() -> Self {
        Self(crate::fastmath::flush_subnormals())
    }
}

impl Drop for FlushSubnormals {
    fn drop(&mut self) {
        crate::fastmath::restore_mxcsr(self.0);
    }
}

/// Incoming edges per target node (source indices).
pub type Edges = Vec<Vec<u32>>;

/// Self graph: each keypoint's 32 nearest keypoints by f32 d² (a stable sort of the 33 nearest, ties
/// to the lower index, self removed), as torch_cluster `knn_graph(k=32)`.
pub fn spatial_knn_graph(xyz: &[[f32; 3]]) -> Edges {
    spatial_knn_graph_k(xyz, K)
}

/// The `k` smallest `(key, index)` pairs of `keys`, ascending by key then index (what a stable sort
/// by key and a cut at `k` give). Keys compare by `f32::total_cmp`, through their monotone u32
/// images packed above the index in one u64, so one integer order carries the tie rule. A threshold
/// T from a strided sample (its rank chosen so about 2k keys lie at or below it) filters the keys
/// branch-free; if at least k pass, the k smallest are all among them (every other key exceeds T), and
/// only those are selected and sorted. Otherwise all keys are. `cand` is scratch.
fn k_smallest(keys: &[f32], k: usize, cand: &mut Vec<u64>, out: &mut Vec<(f32, u32)>) {
    out.clear();
    let n = keys.len();
    let k = k.min(n);
    if k == 0 {
        return;
    }
    let pack = |i: usize| (u64::from(mono(keys[i])) << 32) | i as u64;
    cand.clear();
    const STRIDE: usize = 8;
    if n >= 4 * k && n >= 16 * STRIDE {
        let mut sample: Vec<u32> = keys.iter().step_by(STRIDE).map(|&v| mono(v)).collect();
        let rank = (2 * k * sample.len()).div_ceil(n).min(sample.len()) - 1;
        let (_, &mut t, _) = sample.select_nth_unstable(rank);
        filter(keys, t, cand);
    }
    if cand.len() < k {
        cand.clear();
        cand.extend((0..n).map(pack));
    }
    if cand.len() > k {
        cand.select_nth_unstable(k - 1);
        cand.truncate(k);
    }
    cand.sort_unstable();
    out.extend(cand.iter().map(|&e| {
        let i = (e & 0xffff_ffff) as u32;
        (keys[i as usize], i)
    }));
}

/// `f32::total_cmp` order as unsigned order: every bit of a negative flipped, the sign bit of a
/// positive.
#[inline]
fn mono(v: f32) -> u32 {
    let b = v.to_bits();
    b ^ ((((b as i32) >> 31) as u32) | 0x8000_0000)
}

/// The packed `(image, index)` of every key whose monotone image is at most `t`, in index order.
fn filter(keys: &[f32], t: u32, cand: &mut Vec<u64>) {
    thread_local! {
        static IDX: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    IDX.with_borrow_mut(|idx| filter_into(keys, t, idx, cand));
}

fastreg_simd::dispatch! {
    /// [`filter`] a vector of keys at a time: the monotone images compared with `t` in registers,
    /// the indices of the keys at or below it compress-stored into `idx`, then packed with their
    /// images; the tail lane by lane, branch-free.
    fn filter_into / filter_into_at <S>(s, keys: &[f32], t: u32, idx: &mut Vec<u32>, cand: &mut Vec<u64>) {
        let n = keys.len();
        let l = S::LANES;
        idx.clear();
        idx.resize(n + l, 0);
        let mut c = 0usize;
        let (sign, tv) = (s.splat_u(0x8000_0000), s.splat_u(t));
        let mut k = 0;
        // SAFETY: loads read k..k + LANES ≤ n; each compress writes at most LANES values at c ≤ k,
        // inside `idx` (n + LANES long).
        unsafe {
            while k + l <= n {
                let b = s.to_bits(s.load(keys.as_ptr().add(k)));
                // flip every bit of negatives, the sign bit of positives (as `mono`)
                let m = s.xor_u(b, s.or_u(s.sign_smear(b), sign));
                let le = s.le_u(m, tv);
                c += s.compress_store(le, s.add_u(s.iota(), s.splat_u(k as u32)), idx.as_mut_ptr().add(c));
                k += l;
            }
        }
        for (i, &v) in keys.iter().enumerate().skip(k) {
            idx[c] = i as u32;
            c += usize::from(mono(v) <= t);
        }
        cand.clear();
        cand.extend(idx[..c].iter().map(|&i| (u64::from(mono(keys[i as usize])) << 32) | u64::from(i)));
    }
}

/// [`spatial_knn_graph`] with `k` neighbours.
pub fn spatial_knn_graph_k(xyz: &[[f32; 3]], k: usize) -> Edges {
    xyz.par_iter()
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(keys, best, near), (i, q)| {
                keys.clear();
                keys.extend(xyz.iter().map(|p| dist2(*q, *p)));
                k_smallest(keys, k + 1, best, near);
                near.iter().map(|&(_, j)| j).filter(|&j| j as usize != i).collect()
            },
        )
        .collect()
}

/// Cross edges: for each source node j, its 32 nearest target nodes by cosine distance
/// `1 − x·y/(‖x‖‖y‖)` on the un-normalised features (torch_cluster `knn(f1, f0, cosine=True)`),
/// nearest first, ties to the lower index. Returns the `n_src × 32` table.
pub fn cosine_knn(src: &[f32], tgt: &[f32]) -> Vec<Vec<u32>> {
    cosine_knn_k(src, tgt, D, K)
}

/// [`cosine_knn`] for width-`d` features and `k` neighbours.
pub fn cosine_knn_k(src: &[f32], tgt: &[f32], dim: usize, k: usize) -> Vec<Vec<u32>> {
    let (ns, nt) = (src.len() / dim, tgt.len() / dim);
    let mut dots = crate::scratch::take(ns * nt);
    matmul_abt(src, ns, tgt, nt, dim, &mut dots);
    let norm = |f: &[f32]| -> Vec<f32> { f.chunks(dim).map(|r| r.iter().map(|v| v * v).sum::<f32>().sqrt()).collect() };
    let (n0, n1) = (norm(src), norm(tgt));
    let table = dots
        .par_chunks(nt.max(1))
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(keys, best, near), (j, row)| {
                keys.clear();
                keys.extend(row.iter().zip(&n1).map(|(dot, m1)| 1.0 - dot / (n0[j] * m1)));
                k_smallest(keys, k, best, near);
                near.iter().map(|&(_, i)| i).collect()
            },
        )
        .collect();
    crate::scratch::give(dots);
    table
}

/// Inverts a source → targets table into incoming edges per target.
pub fn incoming(table: &[Vec<u32>], n_targets: usize) -> Edges {
    let mut e = vec![Vec::new(); n_targets];
    for (j, row) in table.iter().enumerate() {
        for &i in row {
            e[i as usize].push(j as u32);
        }
    }
    e
}

impl CgConv {
    /// The output of nodes that receive no message: `x + BN(0)`, each row plus the BN shift.
    pub fn unreached(&self, x: &[f32]) -> Vec<f32> {
        x.chunks(D).flat_map(|r| (0..D).map(move |c| r[c] + self.bn.shift[c])).collect()
    }

    /// `out_i = BN(max_{j→i} σ(lin_f z)·softplus(lin_s z)) + x_i`, `z = [x_i ‖ x_j]`; nodes with no
    /// incoming edge aggregate 0.
    pub fn forward(&self, x_tgt: &[f32], x_src: &[f32], edges: &Edges) -> Vec<f32> {
        let (nt, ns) = (x_tgt.len() / D, x_src.len() / D);
        let prod = |x: &[f32], n: usize, l: &Linear| {
            let mut o = crate::scratch::take(n * D);
            par_dense(l, x, n, &mut o, false);
            o
        };
        let [ft, fb, st, sb] = &self.split;
        let (af, bf, as_, bs) = (prod(x_tgt, nt, ft), prod(x_src, ns, fb), prod(x_tgt, nt, st), prod(x_src, ns, sb));
        let mut out = vec![0f32; nt * D];
        let finish = |i: usize, o: &mut [f32], aggr: &[f32; D]| {
            for c in 0..D {
                o[c] = aggr[c] * self.bn.scale[c] + self.bn.shift[c] + x_tgt[i * D + c];
            }
        };
        assert!(
            edges.len() == nt && edges.iter().flatten().all(|&j| (j as usize) < ns),
            "CGConv: an edge leaves the graph"
        );
        let fs = gate_factors(&bf, &bs, ns);
        out.par_chunks_mut(D).enumerate().for_each(|(i, o)| {
            let mut aggr = [0f32; D];
            if !edges[i].is_empty() {
                aggr = [f32::NEG_INFINITY; D];
                let _ftz = FlushSubnormals::new();
                let row = i * D..(i + 1) * D;
                gate_max(&af[row.clone()], &as_[row], &fs, &edges[i], &mut aggr);
            }
            finish(i, o, &aggr);
        });
        for v in [fs, af, bf, as_, bs] {
            crate::scratch::give(v);
        }
        out
    }
}

/// Cross attention's outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct CrossOutput {
    pub src: Vec<f32>,
    pub tgt: Vec<f32>,
    /// Row j: the 32 cosine-nearest target nodes of source node j (the conv2 edges j → i).
    pub knn: Vec<Vec<u32>>,
}

impl Network {
    /// Self attention (conv1) over one cloud's keypoints and encoder features.
    pub fn self_attention(&self, keypoints: &[[f32; 3]], features: &[f32]) -> Vec<f32> {
        fastreg_registration::pool::in_pool(|| {
            if self.attention == AttentionMode::None {
                return features.to_vec();
            }
            let edges = spatial_knn_graph(keypoints);
            self.conv1.forward(features, features, &edges)
        })
    }

    /// Cross attention (conv2): messages flow from source nodes to target nodes only (semantics §2); a source
    /// node receives none, so its output is `x + BN2(0)`.
    pub fn cross_attention(&self, src: &[f32], tgt: &[f32]) -> CrossOutput {
        fastreg_registration::pool::in_pool(|| {
            if self.attention == AttentionMode::None {
                return CrossOutput { src: src.to_vec(), tgt: tgt.to_vec(), knn: Vec::new() };
            }
            let knn = cosine_knn(src, tgt);
            self.cross_attention_with(src, tgt, knn)
        })
    }

    /// Cross attention with given edges (for stage tests against golden edges).
    pub fn cross_attention_with(&self, src: &[f32], tgt: &[f32], knn: Vec<Vec<u32>>) -> CrossOutput {
        fastreg_registration::pool::in_pool(|| {
            let edges = incoming(&knn, tgt.len() / D);
            let tgt_out = self.conv2.forward(tgt, src, &edges);
            let src_out = if self.attention == AttentionMode::Symmetric {
                // both clouds receive messages: source node j from the target nodes that have j among
                // their k cosine-nearest source nodes
                self.conv2.forward(src, tgt, &incoming(&cosine_knn(tgt, src), src.len() / D))
            } else {
                self.conv2.unreached(src)
            };
            CrossOutput { src: src_out, tgt: tgt_out, knn }
        })
    }
}

/// Random pre-activations `(a, s, b, d)` for `n` nodes at `scale` (the gate tests and the probe).
#[cfg(test)]
fn gate_inputs(r: &mut fastreg_registration::rng::SplitMix, n: usize, scale: f32) -> [Vec<f32>; 4] {
    std::array::from_fn(|_| (0..n * D).map(|_| scale * r.normal() as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    /// `max_j σ(a_i + b_j)·softplus(s_i + t_j)` in f64 (torch's softplus threshold 20), with the sums
    /// taken exactly or rounded to f32 first (what the portable path does).
    fn gate_max_f64(ai: &[f32], si: &[f32], bf: &[f32], bs: &[f32], edges: &[u32], round: bool) -> Vec<f64> {
        let sum = |x: f32, y: f32| if round { f64::from(x + y) } else { f64::from(x) + f64::from(y) };
        (0..D)
            .map(|c| {
                let mut m = f64::NEG_INFINITY;
                for &j in edges {
                    let j = j as usize * D + c;
                    let (a, s) = (sum(ai[c], bf[j]), sum(si[c], bs[j]));
                    let sp = if s > 20.0 { s } else { s.exp().ln_1p() };
                    m = m.max(sp / (1.0 + (-a).exp()));
                }
                m
            })
            .collect()
    }

    #[test]
    fn the_gate_matches_f64_at_every_level() {
        // every regime, the pre-activations at ±5000 included, against exact sums in f64
        let mut r = SplitMix::new(8);
        let n = 64;
        let close = |x: f32, y: f64| f64::from(x) == y || (f64::from(x) - y).abs() <= 1e-30 + 2e-6 * y.abs();
        for scale in [1.0f32, 30.0, 3000.0] {
            let [ai, si, bf, bs] = gate_inputs(&mut r, n, scale);
            for level in fastreg_simd::available() {
                let mut fs = vec![0f32; n * ROW];
                factor_rows_at(level, &bf, &bs, &mut fs);
                let _ftz = FlushSubnormals::new();
                for i in 0..n {
                    let edges: Vec<u32> = (0..(i % 33) as u32).map(|k| (k * 5 + i as u32) % n as u32).collect();
                    let row = i * D..(i + 1) * D;
                    let mut fast = [f32::NEG_INFINITY; D];
                    gate_max_at(level, &ai[row.clone()], &si[row.clone()], &fs, &edges, &mut fast);
                    let want = gate_max_f64(&ai[row.clone()], &si[row.clone()], &bf, &bs, &edges, false);
                    for c in 0..D {
                        // the scalar level has no FMA: the bin's `u·inv − 1` rounds twice (≤ 2·10⁻⁶)
                        let ok = close(fast[c], want[c])
                            || (level == fastreg_simd::Level::Scalar
                                && (f64::from(fast[c]) - want[c]).abs() <= 1e-30 + 4e-6 * want[c].abs());
                        assert!(ok, "{level}: scale {scale}, node {i}, channel {c}: {} vs {}", fast[c], want[c]);
                    }
                }
            }
        }
    }

    #[test]
    fn k_smallest_is_a_stable_sort_cut_at_k() {
        let mut r = SplitMix::new(2);
        let (mut best, mut out) = (Vec::new(), Vec::new());
        for (n, k, levels) in [(512, 32, 0), (512, 33, 7), (40, 40, 3), (10, 32, 2), (1, 1, 0), (100, 0, 0)] {
            let keys: Vec<f32> =
                (0..n).map(|_| if levels > 0 { r.below(levels) as f32 } else { r.normal() as f32 }).collect();
            let mut want: Vec<(f32, u32)> = keys.iter().enumerate().map(|(i, &v)| (v, i as u32)).collect();
            want.sort_by(|a, b| a.0.total_cmp(&b.0));
            want.truncate(k);
            k_smallest(&keys, k, &mut best, &mut out);
            assert_eq!(out, want, "n {n} k {k} levels {levels}");
            // the filter at every level against its definition, at a threshold from the keys
            if n > 0 {
                let t = mono(keys[n / 2]);
                let want: Vec<u64> = (0..n)
                    .filter(|&i| mono(keys[i]) <= t)
                    .map(|i| (u64::from(mono(keys[i])) << 32) | i as u64)
                    .collect();
                for level in fastreg_simd::available() {
                    let (mut idx, mut got) = (Vec::new(), Vec::new());
                    filter_into_at(level, &keys, t, &mut idx, &mut got);
                    assert_eq!(got, want, "{level}: n {n}: filter");
                }
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    #[test]
    #[ignore = "timing probe: cargo test --release -p fastreg-network timing::gate_paths -- --ignored --nocapture"]
    fn gate_paths() {
        let mut r = SplitMix::new(1);
        let n = 512;
        for scale in [3.0f32, 300.0, 3000.0] {
            let [ai, si, bf, bs] = gate_inputs(&mut r, n, scale);
            let edges: Vec<Vec<u32>> =
                (0..n).map(|i| (0..K as u32).map(|k| (k * 13 + i as u32 * 7) % n as u32).collect()).collect();
            let per_layer = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3 / 20.0;
            for level in fastreg_simd::available().into_iter().chain(fastreg_simd::available()) {
                let mut fs = vec![0f32; n * ROW];
                let t = std::time::Instant::now();
                for _ in 0..20 {
                    factor_rows_at(level, &bf, &bs, &mut fs);
                }
                let factors = per_layer(t);
                let _ftz = FlushSubnormals::new();
                let t = std::time::Instant::now();
                let mut acc = 0f32;
                for _ in 0..20 {
                    for i in 0..n {
                        let mut aggr = [f32::NEG_INFINITY; D];
                        let row = i * D..(i + 1) * D;
                        gate_max_at(level, &ai[row.clone()], &si[row], &fs, &edges[i], &mut aggr);
                        acc += aggr[0];
                    }
                }
                eprintln!(
                    "scale {scale} {level}: factors {factors:.3} ms, gate {:.2} ms per layer on one thread ({acc})",
                    per_layer(t)
                );
            }
        }
    }

    #[test]
    #[ignore = "timing probe: cargo test --release -p fastreg-network timing::knn_parts -- --ignored --nocapture"]
    fn knn_parts() {
        let mut r = SplitMix::new(1);
        let n = 512;
        let f: Vec<f32> = (0..n * D).map(|_| r.normal() as f32).collect();
        let g: Vec<f32> = (0..n * D).map(|_| r.normal() as f32).collect();
        let time = |name: &str, f: &mut dyn FnMut()| {
            let t = std::time::Instant::now();
            for _ in 0..50 {
                f();
            }
            eprintln!("{name}: {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / 50.0);
        };
        let mut dots = vec![0f32; n * n];
        time("matmul_abt", &mut || fastreg_registration::pool::in_pool(|| matmul_abt(&f, n, &g, n, D, &mut dots)));
        let (mut best, mut out) = (Vec::new(), Vec::new());
        time("k_smallest x512 (1 thread)", &mut || {
            for row in dots.chunks(n) {
                k_smallest(row, K, &mut best, &mut out);
            }
        });
        time("cosine_knn", &mut || {
            std::hint::black_box(fastreg_registration::pool::in_pool(|| cosine_knn(&f, &g)));
        });
    }
}
