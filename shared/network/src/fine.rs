//! The fine half of coarse-to-fine matching (semantics §11): given a coarse `target_from_source`,
//! each source keypoint only looks at the target keypoints near where the estimate maps it. Cross
//! attention takes its edges among those (the cosine-nearest, as the dense layer takes its 32 among
//! all K), and the match is the most similar of them. The work per keypoint is the size of its
//! neighbourhood, not K.

use fastreg_registration::NearestSearch;
use fastreg_registration::Pose;
use fastreg_registration::transform::{apply_f32, to_f32_rows};
use rayon::prelude::*;

use crate::weights::FEATURE_DIM as D;

/// `a · b` over one feature row, in eight independent sums so the compiler vectorises it.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f32 = a.chunks_exact(8).remainder().iter().zip(b.chunks_exact(8).remainder()).map(|(x, y)| x * y).sum();
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Per source keypoint, the target keypoints within `radius` of `target_from_source · p`, as
/// `(index, d²)` ascending by index.
pub fn neighbourhoods(
    targets: &impl NearestSearch,
    sources: &[[f32; 3]],
    target_from_source: &Pose,
    radius: f32,
) -> Vec<Vec<(usize, f32)>> {
    let m = to_f32_rows(target_from_source);
    sources.par_iter().map(|p| targets.radius(apply_f32(&m, *p), radius)).collect()
}

/// Cross-attention edges gated by position: row j holds up to `k` of source j's neighbours within
/// `radius` (d² < radius²), the cosine-nearest on the un-normalised features, ties to the lower index.
pub fn gated_knn(src: &[f32], tgt: &[f32], near: &[Vec<(usize, f32)>], radius: f32, k: usize) -> Vec<Vec<u32>> {
    let norms = |f: &[f32]| -> Vec<f32> { f.chunks_exact(D).map(|r| dot(r, r).sqrt()).collect() };
    let (n0, n1) = (norms(src), norms(tgt));
    let r2 = radius * radius;
    near.par_iter()
        .enumerate()
        .map(|(j, row)| {
            let a = &src[j * D..(j + 1) * D];
            let mut c: Vec<(f32, u32)> = row
                .iter()
                .filter(|(_, d2)| *d2 < r2)
                .map(|&(i, _)| (1.0 - dot(a, &tgt[i * D..(i + 1) * D]) / (n0[j] * n1[i]), i as u32))
                .collect();
            c.sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            c.truncate(k);
            c.into_iter().map(|(_, i)| i).collect()
        })
        .collect()
}

/// Each source keypoint's most similar neighbour (`src`, `tgt` L2-normalised; ties to the lower
/// index), as `(source, target)`; keypoints with no neighbour have no pair.
pub fn gated_matches(src: &[f32], tgt: &[f32], near: &[Vec<(usize, f32)>]) -> Vec<(u32, u32)> {
    near.par_iter()
        .enumerate()
        .filter_map(|(j, row)| {
            let a = &src[j * D..(j + 1) * D];
            let mut best: Option<(usize, f32)> = None;
            for &(i, _) in row {
                let s = dot(a, &tgt[i * D..(i + 1) * D]);
                if best.is_none_or(|(_, b)| s > b) {
                    best = Some((i, s));
                }
            }
            best.map(|(i, _)| (j as u32, i as u32))
        })
        .collect()
}

/// `conv.forward(tgt, src, incoming(knn))` computed on the nodes that take part only: the targets
/// with an incoming edge and the sources with an outgoing one. Every other target aggregates 0, so
/// its output is `x + BN(0)` (semantics §2), the value the full layer gives it; the per-node
/// products, factors and gates are those of the full layer row for row.
pub fn gated_cross_attention(conv: &crate::model::CgConv, tgt: &[f32], src: &[f32], knn: &[Vec<u32>]) -> Vec<f32> {
    let nt = tgt.len() / D;
    let mut src_slot = vec![u32::MAX; knn.len()];
    let mut src_rows = Vec::new();
    for (j, row) in knn.iter().enumerate() {
        if !row.is_empty() {
            src_slot[j] = (src_rows.len() / D) as u32;
            src_rows.extend_from_slice(&src[j * D..(j + 1) * D]);
        }
    }
    let edges = crate::attention::incoming(knn, nt);
    let active: Vec<usize> = (0..nt).filter(|&i| !edges[i].is_empty()).collect();
    let tgt_rows: Vec<f32> = active.iter().flat_map(|&i| tgt[i * D..(i + 1) * D].iter().copied()).collect();
    let compact: Vec<Vec<u32>> =
        active.iter().map(|&i| edges[i].iter().map(|&j| src_slot[j as usize]).collect()).collect();
    let got = conv.forward(&tgt_rows, &src_rows, &compact);
    let mut out = conv.unreached(tgt);
    for (k, &i) in active.iter().enumerate() {
        out[i * D..(i + 1) * D].copy_from_slice(&got[k * D..(k + 1) * D]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::rng::SplitMix;
    use fastreg_registration::{BruteForce, transform};

    fn rows(r: &mut SplitMix, n: usize) -> Vec<f32> {
        (0..n * D).map(|_| r.normal() as f32).collect()
    }

    #[test]
    fn dot_is_the_sum_of_products() {
        let mut r = SplitMix::new(1);
        let (a, b) = (rows(&mut r, 1), rows(&mut r, 1));
        let want: f64 = a.iter().zip(&b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
        assert!((f64::from(dot(&a, &b)) - want).abs() < 1e-4, "{} vs {want}", dot(&a, &b));
        assert_eq!(dot(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0]), 32.0);
    }

    #[test]
    fn neighbourhoods_follow_the_estimate() {
        // targets on a 1 m grid; sources are the targets moved by the inverse of a known pose
        let tgt: Vec<[f32; 3]> = (0..400).map(|i| [(i % 20) as f32, (i / 20) as f32, 0.0]).collect();
        let pose = transform::from_translation_rotvec([3.0, -2.0, 0.0], [0.0, 0.0, 0.3]);
        let inv = pose.inverse();
        let m = to_f32_rows(&inv);
        let src: Vec<[f32; 3]> = tgt.iter().map(|p| apply_f32(&m, *p)).collect();
        let near = neighbourhoods(&BruteForce::new(&tgt), &src, &pose, 0.5);
        for (j, row) in near.iter().enumerate() {
            assert_eq!(row.iter().map(|x| x.0).collect::<Vec<_>>(), vec![j], "source {j}");
        }
        // under the identity the same sources land elsewhere
        let off = neighbourhoods(&BruteForce::new(&tgt), &src, &Pose::identity(), 0.5);
        assert!(off.iter().enumerate().filter(|(j, row)| row.iter().any(|x| x.0 == *j)).count() < 40);
    }

    #[test]
    fn gated_knn_keeps_the_cosine_nearest_within_the_radius() {
        let mut r = SplitMix::new(2);
        let (src, tgt) = (rows(&mut r, 3), rows(&mut r, 50));
        let near: Vec<Vec<(usize, f32)>> =
            (0..3).map(|j| (0..50).filter(|i| (i + j) % 3 != 0).map(|i| (i, (i % 7) as f32)).collect()).collect();
        let knn = gated_knn(&src, &tgt, &near, 2.5, 4); // d² < 6.25: i % 7 ≤ 2
        for (j, row) in knn.iter().enumerate() {
            let a = &src[j * D..(j + 1) * D];
            let cos = |i: usize| {
                let b = &tgt[i * D..(i + 1) * D];
                1.0 - dot(a, b) / (dot(a, a).sqrt() * dot(b, b).sqrt())
            };
            let mut want: Vec<usize> = near[j].iter().filter(|x| x.1 < 6.25).map(|x| x.0).collect();
            want.sort_by(|x, y| cos(*x).total_cmp(&cos(*y)));
            want.truncate(4);
            assert_eq!(row.iter().map(|&i| i as usize).collect::<Vec<_>>(), want, "row {j}");
        }
    }

    #[test]
    fn gated_cross_attention_equals_the_full_layer() {
        let net = crate::Network::from_weights(&crate::weights::init_official(4)).expect("weights");
        let mut r = SplitMix::new(4);
        let (src, tgt) = (rows(&mut r, 40), rows(&mut r, 60));
        // sources 0..30 send edges to a few targets each, the rest none; targets ≥ 45 receive none
        let knn: Vec<Vec<u32>> = (0..40u32)
            .map(|j| if j < 30 { (0..j % 5).map(|k| (j + 7 * k) % 45).collect() } else { Vec::new() })
            .collect();
        let full = net.conv2.forward(&tgt, &src, &crate::attention::incoming(&knn, 60));
        let fast = gated_cross_attention(&net.conv2, &tgt, &src, &knn);
        assert_eq!(fast.len(), full.len());
        for (k, (a, b)) in fast.iter().zip(&full).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "element {k}: {a} vs {b}");
        }
    }

    #[test]
    fn gated_matches_take_the_most_similar_neighbour() {
        let mut r = SplitMix::new(3);
        let norm = |v: Vec<f32>| crate::matching::l2_normalise(&v);
        let tgt = norm(rows(&mut r, 20));
        // source j is a noisy copy of target 2j, among neighbours {2j, 2j + 1, 19}
        let src = norm(
            (0..5).flat_map(|j| tgt[2 * j * D..(2 * j + 1) * D].iter().map(|v| v + 0.01).collect::<Vec<_>>()).collect(),
        );
        let mut near: Vec<Vec<(usize, f32)>> =
            (0..5).map(|j| vec![(2 * j, 0.0), (2 * j + 1, 0.0), (19, 0.0)]).collect();
        near[4].clear();
        let m = gated_matches(&src, &tgt, &near);
        assert_eq!(m, vec![(0, 0), (1, 2), (2, 4), (3, 6)]);
    }
}
