//! Matching (semantics §3): L2-normalised features, similarity `S = F_src F_tgtᵀ`, one argmax match per
//! source keypoint (no mutual check, no threshold); `softmax(S / T)` with T = 0.01 is what training
//! scores, and its argmax is the argmax of S.

use rayon::prelude::*;

use crate::gemm::matmul_abt;
use crate::weights::FEATURE_DIM;

/// The softmax temperature of the similarity (semantics §3).
pub const TEMPERATURE: f32 = 0.01;

/// `f / (‖f‖₂ + 1e-6)` per row (the sum of squares in channel order; rows in parallel).
pub fn l2_normalise(f: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; f.len()];
    out.par_chunks_mut(FEATURE_DIM).zip(f.par_chunks(FEATURE_DIM)).for_each(|(o, r)| {
        let n = r.iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-6;
        for (o, v) in o.iter_mut().zip(r) {
            *o = v / n;
        }
    });
    out
}

/// `argmax_j src_i · tgt_j` per source row, ties to the lower j; also returns the best similarity.
pub fn argmax_matches(src: &[f32], tgt: &[f32]) -> (Vec<u32>, Vec<f32>) {
    let (ns, nt) = (src.len() / FEATURE_DIM, tgt.len() / FEATURE_DIM);
    let mut s = crate::scratch::take(ns * nt);
    matmul_abt(src, ns, tgt, nt, FEATURE_DIM, &mut s);
    let best = s
        .par_chunks(nt.max(1))
        .map(|row| {
            let mut best = (0u32, f32::NEG_INFINITY);
            for (j, &v) in row.iter().enumerate() {
                if v > best.1 {
                    best = (j as u32, v);
                }
            }
            best
        })
        .unzip();
    crate::scratch::give(s);
    best
}

/// Row-wise `softmax(S / T)` of the similarity matrix, `n_src × n_tgt`.
pub fn soft_similarity(src: &[f32], tgt: &[f32]) -> Vec<f32> {
    let (ns, nt) = (src.len() / FEATURE_DIM, tgt.len() / FEATURE_DIM);
    let mut s = vec![0f32; ns * nt];
    matmul_abt(src, ns, tgt, nt, FEATURE_DIM, &mut s);
    s.par_chunks_mut(nt.max(1)).for_each(|row| {
        let m = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut z = 0.0;
        for v in row.iter_mut() {
            *v = ((*v - m) / TEMPERATURE).exp();
            z += *v;
        }
        for v in row.iter_mut() {
            *v /= z;
        }
    });
    s
}
