//! Graph attention (spec §2): CGConv over spatial neighbours (self), then CGConv over cosine-nearest
//! features (cross), with PyG 1.7.2 / torch_cluster 1.5.9 semantics.
//!
//! `[x_i ‖ x_j] W = x_i W_top + x_j W_bot`, so each linear map is two per-node products (512 × 128 ×
//! 128) instead of one per edge (16 384 × 256 × 128); the per-edge work is the gate
//! `σ(a_i + b_j) · softplus(c_i + d_j)` and the max. With AVX-512 the gate's exponentials are
//! factored per node (`e^{x_i + x_j} = 2^{n_i + n_j}·m_i m_j`, see `gate_factors`), so an edge costs
//! products and `vscalefps` instead of exponentials; elsewhere the portable `gate_max` runs.

use fastreg_registration::search::dist2;
use rayon::prelude::*;

use crate::dense::par_dense;
use crate::gemm::matmul_abt;
use crate::model::{AttentionMode, CgConv, Linear, Network};
use crate::weights::FEATURE_DIM;

/// Neighbours per node in both graphs.
pub const K: usize = 32;
const D: usize = FEATURE_DIM;

use crate::fastmath::gate;

fastreg_registration::simd_dispatch! {
    fn gate_max(ai: &[f32], si: &[f32], bf: &[f32], bs: &[f32], edges: &[u32], aggr: &mut [f32; D]) {
        let (ai, si) = (&ai[..D], &si[..D]);
        for &j in edges {
            let j = j as usize;
            let (bj, tj) = (&bf[j * D..(j + 1) * D], &bs[j * D..(j + 1) * D]);
            for c in 0..D {
                let m = gate(ai[c] + bj[c], si[c] + tj[c]);
                aggr[c] = aggr[c].max(m);
            }
        }
    }
}

/// Per-node factors of the gate's exponentials, `ROW = 6·D` values per node (see
/// [`fastmath::avx512`](crate::fastmath::avx512)): `[s, 2^f, 2^−f, n, m_σ, n_σ]` with `s·log₂e = n + f`
/// (so `e^{±(s_i + s_j)} = 2^{±(n_i + n_j)}·(2^{±f_i} 2^{±f_j})`) and `e^{−a} = 2^{n_σ}·m_σ` for the
/// sigmoid's pre-activation a.
#[cfg(target_arch = "x86_64")]
const ROW: usize = 6 * D;

/// The factors of `n` nodes from their sigmoid (`sig`) and softplus (`sp`) pre-activations, in a
/// scratch buffer (hand it back with `scratch::give`).
#[cfg(target_arch = "x86_64")]
fn gate_factors(sig: &[f32], sp: &[f32], n: usize) -> crate::aligned::AlignedF32 {
    let mut out = crate::scratch::take(n * ROW);
    out.par_chunks_mut(ROW).enumerate().for_each(|(i, row)| {
        // SAFETY: callers take this path only with AVX-512F; node i's rows of `sig` and `sp` exist.
        unsafe { factor_row(&sig[i * D..(i + 1) * D], &sp[i * D..(i + 1) * D], row) }
    });
    out
}

/// One node's factors for 16 channels from its sigmoid (`a`) and softplus (`s`) pre-activations, in
/// [`ROW`] order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn factor16(a: std::arch::x86_64::__m512, s: std::arch::x86_64::__m512) -> [std::arch::x86_64::__m512; 6] {
    use crate::fastmath::avx512::{exp2_half16, reduce16};
    use std::arch::x86_64::*;
    let (n, f) = reduce16(s);
    let (na, fa) = reduce16(_mm512_sub_ps(_mm512_setzero_ps(), a));
    [s, exp2_half16(f), exp2_half16(_mm512_sub_ps(_mm512_setzero_ps(), f)), n, exp2_half16(fa), na]
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn factor_row(sig: &[f32], sp: &[f32], row: &mut [f32]) {
    use std::arch::x86_64::*;
    // SAFETY: `sig` and `sp` hold D values, `row` 6·D.
    unsafe {
        for c in (0..D).step_by(16) {
            let v = factor16(_mm512_loadu_ps(sig.as_ptr().add(c)), _mm512_loadu_ps(sp.as_ptr().add(c)));
            for (k, v) in v.into_iter().enumerate() {
                _mm512_storeu_ps(row.as_mut_ptr().add(k * D + c), v);
            }
        }
    }
}

/// [`gate_max`] from the factors: per edge and 16 channels, `y = e^{−|s|}` as the smaller of the two
/// factored `e^{±s}`, `softplus(s) = max(s, 0) + ln(1 + y)`, `e^{−a}` factored (its exponent capped at
/// 126 so `1 + e^{−a}` stays finite; the quotient then flushes to 0 as the exact one underflows), and
/// the quotient by a refined reciprocal (≤ 1 ulp from the division). Subnormals are flushed.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gate_max_factored(ai: &[f32], si: &[f32], src: &[f32], edges: &[u32], ln1p: &Ln1p, aggr: &mut [f32; D]) {
    use std::arch::x86_64::*;
    let _ftz = FlushSubnormals::new();
    let (one, zero, cap) = (_mm512_set1_ps(1.0), _mm512_setzero_ps(), _mm512_set1_ps(126.0));
    // SAFETY: `ai` and `si` hold D values, every edge's ROW lies inside `src` (checked by the
    // caller), and `aggr` D values.
    unsafe {
        for c in (0..D).step_by(16) {
            // the target node's own factors, in registers (only this row uses them)
            let [s_i, mp_i, mn_i, n_i, ms_i, ns_i] =
                factor16(_mm512_loadu_ps(ai.as_ptr().add(c)), _mm512_loadu_ps(si.as_ptr().add(c)));
            let mut m = _mm512_loadu_ps(aggr.as_ptr().add(c));
            for &j in edges {
                let r = src.as_ptr().add(j as usize * ROW + c);
                let l = |k: usize| _mm512_loadu_ps(r.add(k * D));
                let s = _mm512_add_ps(s_i, l(0));
                let n = _mm512_add_ps(n_i, l(3));
                let yp = _mm512_scalef_ps(_mm512_mul_ps(mp_i, l(1)), n);
                let yn = _mm512_scalef_ps(_mm512_mul_ps(mn_i, l(2)), _mm512_sub_ps(zero, n));
                let sp = _mm512_add_ps(_mm512_max_ps(s, zero), ln1p.ln1p(_mm512_min_ps(yp, yn)));
                let ns = _mm512_min_ps(_mm512_add_ps(ns_i, l(5)), cap);
                let den = _mm512_add_ps(one, _mm512_scalef_ps(_mm512_mul_ps(ms_i, l(4)), ns));
                let rc = _mm512_rcp14_ps(den);
                let rc = _mm512_mul_ps(rc, _mm512_fnmadd_ps(den, rc, _mm512_set1_ps(2.0)));
                let q = _mm512_mul_ps(sp, rc);
                m = _mm512_max_ps(m, _mm512_fmadd_ps(_mm512_fnmadd_ps(den, q, sp), rc, q));
            }
            _mm512_storeu_ps(aggr.as_mut_ptr().add(c), m);
        }
    }
}

#[cfg(target_arch = "x86_64")]
use crate::fastmath::avx512::Ln1p;

/// Flush-to-zero and denormals-are-zero on this thread until dropped. Messages below f32's smallest
/// normal (1.2·10⁻³⁸) then become 0 instead of taking a microcode assist per vector; a max over
/// messages next to BN's shift cannot see the difference.
#[cfg(target_arch = "x86_64")]
struct FlushSubnormals(u32);

#[cfg(target_arch = "x86_64")]
impl FlushSubnormals {
    fn new() -> Self {
        Self(crate::fastmath::flush_subnormals())
    }
}

#[cfg(target_arch = "x86_64")]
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
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present.
            unsafe { filter_avx512(keys, t, cand) };
        }
        if cand.is_empty() {
            filter_portable(keys, t, cand);
        }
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

/// The packed `(image, index)` of every key whose monotone image is at most `t`, in index order,
/// branch-free.
fn filter_portable(keys: &[f32], t: u32, cand: &mut Vec<u64>) {
    cand.clear();
    cand.resize(keys.len() + 1, 0);
    let mut c = 0;
    for (i, &v) in keys.iter().enumerate() {
        let m = mono(v);
        cand[c] = (u64::from(m) << 32) | i as u64;
        c += usize::from(m <= t);
    }
    cand.truncate(c);
}

/// [`filter_portable`] 16 keys at a time: the monotone images compared with `t` in
/// registers, the indices of the keys at or below it compress-stored (into a per-thread buffer), then
/// packed with their images. The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
unsafe fn filter_avx512(keys: &[f32], t: u32, cand: &mut Vec<u64>) {
    thread_local! {
        static IDX: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    IDX.with_borrow_mut(|idx| {
        // SAFETY: the caller's AVX-512F check carries over.
        unsafe { filter_into(keys, t, idx, cand) }
    });
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn filter_into(keys: &[f32], t: u32, idx: &mut Vec<u32>, cand: &mut Vec<u64>) {
    use std::arch::x86_64::*;
    let n = keys.len();
    idx.resize(n + 16, 0);
    let mut c = 0usize;
    let (sign, tv) = (_mm512_set1_epi32(i32::MIN), _mm512_set1_epi32(t as i32));
    let lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let mut k = 0;
    // SAFETY: loads are masked to 0..n; each compress-store writes at most 16 values at c ≤ k, inside
    // `idx` (n + 16 long).
    unsafe {
        while k < n {
            let valid: __mmask16 = if n - k >= 16 { 0xffff } else { (1u16 << (n - k)) - 1 };
            let b = _mm512_castps_si512(_mm512_maskz_loadu_ps(valid, keys.as_ptr().add(k)));
            // flip every bit of negatives, the sign bit of positives (as `mono`)
            let m = _mm512_xor_si512(b, _mm512_or_si512(_mm512_srai_epi32::<31>(b), sign));
            let le = _mm512_mask_cmple_epu32_mask(valid, m, tv);
            let i = _mm512_add_epi32(lanes, _mm512_set1_epi32(k as i32));
            _mm512_mask_compressstoreu_epi32(idx.as_mut_ptr().add(c).cast(), le, i);
            c += le.count_ones() as usize;
            k += 16;
        }
    }
    cand.clear();
    cand.extend(idx[..c].iter().map(|&i| (u64::from(mono(keys[i as usize])) << 32) | u64::from(i)));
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
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") && edges.iter().flatten().all(|&j| (j as usize) < ns) {
            let fs = gate_factors(&bf, &bs, ns);
            // SAFETY: AVX-512F is present.
            let ln1p = unsafe { Ln1p::new() };
            out.par_chunks_mut(D).enumerate().for_each(|(i, o)| {
                let mut aggr = [0f32; D];
                if !edges[i].is_empty() {
                    aggr = [f32::NEG_INFINITY; D];
                    // SAFETY: AVX-512F is present; every source index is below `ns` (checked above).
                    let row = i * D..(i + 1) * D;
                    unsafe { gate_max_factored(&af[row.clone()], &as_[row], &fs, &edges[i], &ln1p, &mut aggr) };
                }
                finish(i, o, &aggr);
            });
            for v in [fs, af, bf, as_, bs] {
                crate::scratch::give(v);
            }
            return out;
        }
        out.par_chunks_mut(D).enumerate().for_each(|(i, o)| {
            let mut aggr = [0f32; D];
            if !edges[i].is_empty() {
                aggr = [f32::NEG_INFINITY; D];
                #[cfg(target_arch = "x86_64")]
                let _ftz = FlushSubnormals::new();
                gate_max(&af[i * D..(i + 1) * D], &as_[i * D..(i + 1) * D], &bf, &bs, &edges[i], &mut aggr);
            }
            finish(i, o, &aggr);
        });
        for v in [af, bf, as_, bs] {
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

    /// Cross attention (conv2): messages flow from source nodes to target nodes only (spec §2); a source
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
                src.chunks(D).flat_map(|r| (0..D).map(move |c| r[c] + self.conv2.bn.shift[c])).collect()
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
    fn both_gate_paths_match_f64() {
        // every regime, the pre-activations at ±5000 included: the factored AVX-512 path (where the
        // CPU has it) against exact sums, the portable one against f32-rounded sums
        let mut r = SplitMix::new(8);
        let n = 64;
        let avx512 = cfg!(target_arch = "x86_64") && std::arch::is_x86_feature_detected!("avx512f");
        let close = |x: f32, y: f64| f64::from(x) == y || (f64::from(x) - y).abs() <= 1e-30 + 2e-6 * y.abs();
        for scale in [1.0f32, 30.0, 3000.0] {
            let [ai, si, bf, bs] = gate_inputs(&mut r, n, scale);
            #[cfg(target_arch = "x86_64")]
            let factors = avx512.then(|| {
                // SAFETY: AVX-512F is present.
                (gate_factors(&bf, &bs, n), unsafe { Ln1p::new() })
            });
            for i in 0..n {
                let edges: Vec<u32> = (0..(i % 33) as u32).map(|k| (k * 5 + i as u32) % n as u32).collect();
                let row = i * D..(i + 1) * D;
                let mut portable = [f32::NEG_INFINITY; D];
                gate_max(&ai[row.clone()], &si[row.clone()], &bf, &bs, &edges, &mut portable);
                let want = gate_max_f64(&ai[row.clone()], &si[row.clone()], &bf, &bs, &edges, true);
                for c in 0..D {
                    // the portable gate's log1p(y) is ln(1 + y): 2⁻²⁴ absolute
                    let (x, y) = (portable[c], want[c]);
                    assert!(
                        close(x, y) || (f64::from(x) - y).abs() <= 6e-8,
                        "portable: scale {scale}, node {i}, channel {c}: {x} vs {y}"
                    );
                }
                #[cfg(target_arch = "x86_64")]
                if let Some((fs, ln1p)) = &factors {
                    let mut fast = [f32::NEG_INFINITY; D];
                    // SAFETY: AVX-512F is present; the edges index rows of `fs`.
                    unsafe { gate_max_factored(&ai[row.clone()], &si[row.clone()], fs, &edges, ln1p, &mut fast) };
                    let want = gate_max_f64(&ai[row.clone()], &si[row.clone()], &bf, &bs, &edges, false);
                    for c in 0..D {
                        assert!(
                            close(fast[c], want[c]),
                            "factored: scale {scale}, node {i}, channel {c}: {} vs {}",
                            fast[c],
                            want[c]
                        );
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
            // the vector filter against the portable one, at a threshold from the keys
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") && n > 0 {
                let t = mono(keys[n / 2]);
                let (mut a, mut b) = (Vec::new(), Vec::new());
                filter_portable(&keys, t, &mut a);
                // SAFETY: AVX-512F is present.
                unsafe { filter_avx512(&keys, t, &mut b) };
                assert_eq!(a, b, "n {n}: vector filter");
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
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Ln1p::new` runs only where AVX-512F is present (the `then` condition).
            let factored = std::arch::is_x86_feature_detected!("avx512f")
                .then(|| (gate_factors(&bf, &bs, n), unsafe { Ln1p::new() }));
            // one target row through the factored path (a no-op without AVX-512)
            let fast_row = |i: usize, aggr: &mut [f32; D]| {
                #[cfg(target_arch = "x86_64")]
                if let Some((fs, ln1p)) = &factored {
                    let row = i * D..(i + 1) * D;
                    // SAFETY: AVX-512F is present; the edges index rows of `fs`.
                    unsafe { gate_max_factored(&ai[row.clone()], &si[row], fs, &edges[i], ln1p, aggr) };
                }
                #[cfg(not(target_arch = "x86_64"))]
                let _ = (i, &aggr);
            };
            let per_layer = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3 / 20.0;
            if cfg!(target_arch = "x86_64") && std::arch::is_x86_feature_detected!("avx512f") {
                let t = std::time::Instant::now();
                for _ in 0..20 {
                    crate::scratch::give(gate_factors(&ai, &si, n));
                }
                eprintln!("scale {scale} factors of {n} nodes: {:.3} ms", per_layer(t));
            }
            for name in ["portable", "factored", "portable", "factored"] {
                let t = std::time::Instant::now();
                let mut acc = 0f32;
                for _ in 0..20 {
                    for i in 0..n {
                        let mut aggr = [f32::NEG_INFINITY; D];
                        let row = i * D..(i + 1) * D;
                        if name == "portable" {
                            gate_max(&ai[row.clone()], &si[row], &bf, &bs, &edges[i], &mut aggr);
                        } else {
                            fast_row(i, &mut aggr);
                        }
                        acc += aggr[0];
                    }
                }
                eprintln!("scale {scale} {name}: {:.2} ms per layer on one thread ({acc})", per_layer(t));
                if name == "factored" {
                    let t = std::time::Instant::now();
                    for _ in 0..20 {
                        fastreg_registration::pool::in_pool(|| {
                            let mut out = vec![0f32; n * D];
                            out.par_chunks_mut(D).enumerate().for_each(|(i, o)| {
                                let mut aggr = [f32::NEG_INFINITY; D];
                                fast_row(i, &mut aggr);
                                o.copy_from_slice(&aggr);
                            });
                        });
                    }
                    eprintln!("scale {scale} factored, the pool: {:.2} ms per layer", per_layer(t));
                }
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
        time("matmul_wt (1 thread)", &mut || crate::gemm::matmul_wt(&f, n, D, &g, n, &mut dots));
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
