//! Graph attention (spec §2): CGConv over spatial neighbours (self), then CGConv over cosine-nearest
//! features (cross), with PyG 1.7.2 / torch_cluster 1.5.9 semantics.
//!
//! `[x_i ‖ x_j] W = x_i W_top + x_j W_bot`, so each linear map is two per-node products (512 × 128 ×
//! 128) instead of one per edge (16 384 × 256 × 128); the per-edge work is the gate
//! `σ(a_i + b_j) · softplus(c_i + d_j)` and the max.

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

/// [`gate_max`] through the AVX-512 gate where the CPU has it, subnormals flushed to zero.
fn gate_max_any(ai: &[f32], si: &[f32], bf: &[f32], bs: &[f32], edges: &[u32], aggr: &mut [f32; D]) {
    #[cfg(target_arch = "x86_64")]
    let _ftz = FlushSubnormals::new();
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f")
        && edges.iter().all(|&j| (j as usize + 1) * D <= bf.len().min(bs.len()))
    {
        // SAFETY: AVX-512F is present; every edge's rows lie inside `bf` and `bs` (checked), and `ai`,
        // `si` hold a row each (callers slice them so).
        unsafe { gate_max_avx512(&ai[..D], &si[..D], bf, bs, edges, aggr) };
        return;
    }
    gate_max(ai, si, bf, bs, edges, aggr)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gate_max_avx512(ai: &[f32], si: &[f32], bf: &[f32], bs: &[f32], edges: &[u32], aggr: &mut [f32; D]) {
    use std::arch::x86_64::*;
    const V: usize = D / 16;
    // SAFETY (all loads): `ai`, `si` and `aggr` hold D values, and each edge's rows D values.
    unsafe {
        let a: [__m512; V] = std::array::from_fn(|c| _mm512_loadu_ps(ai.as_ptr().add(16 * c)));
        let s: [__m512; V] = std::array::from_fn(|c| _mm512_loadu_ps(si.as_ptr().add(16 * c)));
        let mut m: [__m512; V] = std::array::from_fn(|c| _mm512_loadu_ps(aggr.as_ptr().add(16 * c)));
        for &j in edges {
            let (b, t) = (bf.as_ptr().add(j as usize * D), bs.as_ptr().add(j as usize * D));
            for c in 0..V {
                let g = crate::fastmath::avx512::gate16(
                    _mm512_add_ps(a[c], _mm512_loadu_ps(b.add(16 * c))),
                    _mm512_add_ps(s[c], _mm512_loadu_ps(t.add(16 * c))),
                );
                m[c] = _mm512_max_ps(m[c], g);
            }
        }
        for (c, v) in m.iter().enumerate() {
            _mm512_storeu_ps(aggr.as_mut_ptr().add(16 * c), *v);
        }
    }
}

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
/// by key and a cut at `k` give), without sorting them all: the k-th smallest key is selected on a
/// copy, then the keys below it and the lowest-index ties at it are kept and sorted. `tmp` is scratch.
fn k_smallest(keys: &[f32], k: usize, tmp: &mut Vec<f32>, out: &mut Vec<(f32, u32)>) {
    out.clear();
    let k = k.min(keys.len());
    if k == 0 {
        return;
    }
    tmp.clear();
    tmp.extend_from_slice(keys);
    let (_, &mut kth, _) = tmp.select_nth_unstable_by(k - 1, f32::total_cmp);
    let below = keys.iter().filter(|v| v.total_cmp(&kth).is_lt()).count();
    let mut ties = k - below;
    for (i, &v) in keys.iter().enumerate() {
        match v.total_cmp(&kth) {
            std::cmp::Ordering::Less => out.push((v, i as u32)),
            std::cmp::Ordering::Equal if ties > 0 => {
                ties -= 1;
                out.push((v, i as u32));
            }
            _ => {}
        }
    }
    out.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
}

/// [`spatial_knn_graph`] with `k` neighbours.
pub fn spatial_knn_graph_k(xyz: &[[f32; 3]], k: usize) -> Edges {
    xyz.par_iter()
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(keys, tmp, near), (i, q)| {
                keys.clear();
                keys.extend(xyz.iter().map(|p| dist2(*q, *p)));
                k_smallest(keys, k + 1, tmp, near);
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
    let mut dots = vec![0f32; ns * nt];
    matmul_abt(src, ns, tgt, nt, dim, &mut dots);
    let norm = |f: &[f32]| -> Vec<f32> { f.chunks(dim).map(|r| r.iter().map(|v| v * v).sum::<f32>().sqrt()).collect() };
    let (n0, n1) = (norm(src), norm(tgt));
    dots.par_chunks(nt.max(1))
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(keys, tmp, near), (j, row)| {
                keys.clear();
                keys.extend(row.iter().zip(&n1).map(|(dot, m1)| 1.0 - dot / (n0[j] * m1)));
                k_smallest(keys, k, tmp, near);
                near.iter().map(|&(_, i)| i).collect()
            },
        )
        .collect()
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
            let mut o = vec![0f32; n * D];
            par_dense(l, x, n, &mut o, false);
            o
        };
        let [ft, fb, st, sb] = &self.split;
        let (af, bf, as_, bs) = (prod(x_tgt, nt, ft), prod(x_src, ns, fb), prod(x_tgt, nt, st), prod(x_src, ns, sb));
        let mut out = vec![0f32; nt * D];
        out.par_chunks_mut(D).enumerate().for_each(|(i, o)| {
            let mut aggr = [0f32; D];
            if !edges[i].is_empty() {
                aggr = [f32::NEG_INFINITY; D];
                gate_max_any(&af[i * D..(i + 1) * D], &as_[i * D..(i + 1) * D], &bf, &bs, &edges[i], &mut aggr);
            }
            for c in 0..D {
                o[c] = aggr[c] * self.bn.scale[c] + self.bn.shift[c] + x_tgt[i * D + c];
            }
        });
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
        if self.attention == AttentionMode::None {
            return features.to_vec();
        }
        let edges = spatial_knn_graph(keypoints);
        self.conv1.forward(features, features, &edges)
    }

    /// Cross attention (conv2): messages flow from source nodes to target nodes only (spec §2); a source
    /// node receives none, so its output is `x + BN2(0)`.
    pub fn cross_attention(&self, src: &[f32], tgt: &[f32]) -> CrossOutput {
        if self.attention == AttentionMode::None {
            return CrossOutput { src: src.to_vec(), tgt: tgt.to_vec(), knn: Vec::new() };
        }
        let knn = cosine_knn(src, tgt);
        self.cross_attention_with(src, tgt, knn)
    }

    /// Cross attention with given edges (for stage tests against golden edges).
    pub fn cross_attention_with(&self, src: &[f32], tgt: &[f32], knn: Vec<Vec<u32>>) -> CrossOutput {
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

    #[test]
    fn vector_gate_path_equals_the_portable_path() {
        // the AVX-512 path (where the CPU has it) against the portable one, in every regime
        let mut r = SplitMix::new(8);
        let n = 64;
        for scale in [1.0f32, 30.0, 3000.0] {
            let [ai, si, bf, bs] = gate_inputs(&mut r, n, scale);
            for i in 0..n {
                let edges: Vec<u32> = (0..(i % 33) as u32).map(|k| (k * 5 + i as u32) % n as u32).collect();
                let (mut fast, mut portable) = ([f32::NEG_INFINITY; D], [f32::NEG_INFINITY; D]);
                let row = i * D..(i + 1) * D;
                gate_max_any(&ai[row.clone()], &si[row.clone()], &bf, &bs, &edges, &mut fast);
                gate_max(&ai[row.clone()], &si[row], &bf, &bs, &edges, &mut portable);
                for c in 0..D {
                    let (x, y) = (fast[c], portable[c]);
                    assert!(
                        x == y || (x - y).abs() <= 1e-30 + 2e-6 * y.abs(),
                        "scale {scale}, node {i}, channel {c}: {x} vs {y}"
                    );
                }
            }
        }
    }

    #[test]
    fn k_smallest_is_a_stable_sort_cut_at_k() {
        let mut r = SplitMix::new(2);
        let (mut tmp, mut out) = (Vec::new(), Vec::new());
        for (n, k, levels) in [(512, 32, 0), (512, 33, 7), (40, 40, 3), (10, 32, 2), (1, 1, 0), (100, 0, 0)] {
            let keys: Vec<f32> =
                (0..n).map(|_| if levels > 0 { r.below(levels) as f32 } else { r.normal() as f32 }).collect();
            let mut want: Vec<(f32, u32)> = keys.iter().enumerate().map(|(i, &v)| (v, i as u32)).collect();
            want.sort_by(|a, b| a.0.total_cmp(&b.0));
            want.truncate(k);
            k_smallest(&keys, k, &mut tmp, &mut out);
            assert_eq!(out, want, "n {n} k {k} levels {levels}");
        }
    }
}

#[cfg(test)]
mod gate_timing {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    #[test]
    #[ignore = "timing probe: cargo test --release -p fastreg-network gate_timing -- --ignored --nocapture"]
    fn gate_paths() {
        let mut r = SplitMix::new(1);
        let n = 512;
        for scale in [3.0f32, 300.0, 3000.0] {
            let [ai, si, bf, bs] = gate_inputs(&mut r, n, scale);
            let edges: Vec<Vec<u32>> =
                (0..n).map(|i| (0..K as u32).map(|k| (k * 13 + i as u32 * 7) % n as u32).collect()).collect();
            for name in ["portable", "avx512", "portable", "avx512"] {
                let t = std::time::Instant::now();
                let mut acc = 0f32;
                for _ in 0..20 {
                    for i in 0..n {
                        let mut aggr = [f32::NEG_INFINITY; D];
                        let row = i * D..(i + 1) * D;
                        if name == "portable" {
                            gate_max(&ai[row.clone()], &si[row], &bf, &bs, &edges[i], &mut aggr);
                        } else {
                            gate_max_any(&ai[row.clone()], &si[row], &bf, &bs, &edges[i], &mut aggr);
                        }
                        acc += aggr[0];
                    }
                }
                eprintln!(
                    "scale {scale} {name}: {:.2} ms per layer on one thread ({acc})",
                    t.elapsed().as_secs_f64() * 1e3 / 20.0
                );
            }
        }
    }
}
