//! Spatial search: nearest, k nearest, radius, and the official PointNet++ ball query.
//!
//! Every distance that decides membership or order is recomputed here as
//! `d² = ((dx·dx) + (dy·dy)) + (dz·dz)` in f32 without FMA (the golden convention), so results do not
//! depend on how the tree computes distances. The tree ([kiddo]) only proposes candidates.

use std::num::NonZeroUsize;

use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;

/// The golden squared distance.
#[inline(always)]
pub fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    (dx * dx + dy * dy) + dz * dz
}

/// A searchable point set. `(index, d²)` pairs; ties in distance go to the lower index.
pub trait NearestSearch: Sync {
    fn points(&self) -> &[[f32; 3]];
    /// The nearest point with `d² < max_d2`, if any.
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)>;
    /// The `k` nearest points, sorted by `(d², index)`.
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)>;
    /// All points with `d² < r²`, sorted by index.
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)>;
    fn len(&self) -> usize {
        self.points().len()
    }
    fn is_empty(&self) -> bool {
        self.points().is_empty()
    }
}

/// Exhaustive search: the reference for tests, and the fastest choice below a few hundred points.
#[derive(Clone, Debug)]
pub struct BruteForce {
    pts: Vec<[f32; 3]>,
}

impl BruteForce {
    pub fn new(points: &[[f32; 3]]) -> Self {
        Self { pts: points.to_vec() }
    }
}

impl NearestSearch for BruteForce {
    fn points(&self) -> &[[f32; 3]] {
        &self.pts
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        let mut best: Option<(usize, f32)> = None;
        for (i, p) in self.pts.iter().enumerate() {
            let d = dist2(q, *p);
            if d < max_d2 && best.is_none_or(|(_, b)| d < b) {
                best = Some((i, d));
            }
        }
        best
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        let mut all: Vec<(usize, f32)> = self.pts.iter().enumerate().map(|(i, p)| (i, dist2(q, *p))).collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        let r2 = r * r;
        self.pts
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let d = dist2(q, *p);
                (d < r2).then_some((i, d))
            })
            .collect()
    }
}

/// A k-d tree over a fixed point set.
pub struct KdIndex {
    pts: Vec<[f32; 3]>,
    tree: Option<ImmutableKdTree<f32, u32, 3, 32>>,
}

impl std::fmt::Debug for KdIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdIndex").field("points", &self.pts.len()).finish()
    }
}

/// Candidate radius inflation so that the tree's own rounding never drops a true member.
#[inline]
fn inflate(d2: f32) -> f32 {
    d2 * (1.0 + 1e-4) + 1e-12
}

impl KdIndex {
    pub fn new(points: &[[f32; 3]]) -> Self {
        let tree = (!points.is_empty()).then(|| ImmutableKdTree::new_from_slice(points));
        Self { pts: points.to_vec(), tree }
    }
}

impl NearestSearch for KdIndex {
    fn points(&self) -> &[[f32; 3]] {
        &self.pts
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        let t = self.tree.as_ref()?;
        let n = t.nearest_one::<SquaredEuclidean>(&q);
        let i = n.item as usize;
        let d = dist2(q, self.pts[i]);
        if n.distance > inflate(max_d2) {
            return None;
        }
        // Exact ties or tree rounding: resolve among everything at that distance.
        let best = t
            .within_unsorted::<SquaredEuclidean>(&q, inflate(d))
            .into_iter()
            .map(|c| (c.item as usize, dist2(q, self.pts[c.item as usize])))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .unwrap_or((i, d));
        (best.1 < max_d2).then_some(best)
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        let (Some(t), Some(kk)) = (self.tree.as_ref(), NonZeroUsize::new(k.min(self.pts.len()))) else {
            return Vec::new();
        };
        let cand = t.nearest_n::<SquaredEuclidean>(&q, kk);
        let kth = cand.last().map(|c| c.distance).unwrap_or(0.0);
        // Everything up to the k-th distance, so that ties at the boundary resolve to the lower index.
        let mut all: Vec<(usize, f32)> = t
            .within_unsorted::<SquaredEuclidean>(&q, inflate(kth))
            .into_iter()
            .map(|c| (c.item as usize, dist2(q, self.pts[c.item as usize])))
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        let Some(t) = self.tree.as_ref() else {
            return Vec::new();
        };
        let r2 = r * r;
        let mut out: Vec<(usize, f32)> = t
            .within_unsorted::<SquaredEuclidean>(&q, inflate(r2))
            .into_iter()
            .filter_map(|c| {
                let d = dist2(q, self.pts[c.item as usize]);
                (d < r2).then_some((c.item as usize, d))
            })
            .collect();
        out.sort_unstable_by_key(|c| c.0);
        out
    }
}

/// The PointNet++ ball query (spec §1, `ball_query_gpu.cu`): for each centre, the **first** `nsample`
/// indices in array order with `d² < r²` (strict), empty slots filled with the first index found.
/// Returns `centres.len() × nsample` indices, row-major. A centre with no point in range (possible
/// only when centres are not drawn from the points) gets index 0 throughout, as the kernel's zeroed
/// output does.
pub fn ball_query(index: &impl NearestSearch, centres: &[[f32; 3]], r: f32, nsample: usize) -> Vec<u32> {
    use rayon::prelude::*;
    let mut out = vec![0u32; centres.len() * nsample];
    if nsample == 0 {
        return out;
    }
    out.par_chunks_mut(nsample).zip(centres.par_iter()).for_each(|(row, c)| {
        let hits = index.radius(*c, r);
        let n = hits.len().min(nsample);
        for (slot, h) in row.iter_mut().zip(hits.iter().take(n)) {
            *slot = h.0 as u32;
        }
        let first = hits.first().map(|h| h.0 as u32).unwrap_or(0);
        for slot in &mut row[n..] {
            *slot = first;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut r = SplitMix::new(seed);
        (0..n)
            .map(|_| {
                let mut p = [0f32; 3];
                for v in &mut p {
                    *v = (r.unit() * 20.0 - 10.0) as f32;
                }
                // quantise so that exact distance ties occur
                p.map(|v| (v * 4.0).round() / 4.0)
            })
            .collect()
    }

    #[test]
    fn kd_matches_brute_force() {
        let pts = cloud(3000, 1);
        let kd = KdIndex::new(&pts);
        let bf = BruteForce::new(&pts);
        for q in cloud(200, 2) {
            assert_eq!(kd.knn(q, 17), bf.knn(q, 17));
            assert_eq!(kd.radius(q, 1.5), bf.radius(q, 1.5));
            assert_eq!(kd.nearest_within(q, 0.7), bf.nearest_within(q, 0.7));
            assert_eq!(kd.nearest_within(q, 1e9), bf.nearest_within(q, 1e9));
        }
    }

    #[test]
    fn ball_query_is_first_in_array_order() {
        let pts = cloud(4000, 3);
        let centres: Vec<[f32; 3]> = pts.iter().step_by(13).copied().collect();
        let kd = KdIndex::new(&pts);
        let got = ball_query(&kd, &centres, 1.6, 48);
        for (ci, c) in centres.iter().enumerate() {
            // brute-force reference of the CUDA kernel
            let mut want = Vec::new();
            for (i, p) in pts.iter().enumerate() {
                if dist2(*c, *p) < 1.6f32 * 1.6f32 {
                    want.push(i as u32);
                    if want.len() == 48 {
                        break;
                    }
                }
            }
            let first = want[0];
            want.resize(48, first);
            assert_eq!(&got[ci * 48..(ci + 1) * 48], &want[..]);
        }
    }

    #[test]
    fn empty_index() {
        let kd = KdIndex::new(&[]);
        assert!(kd.knn([0.0; 3], 3).is_empty());
        assert!(kd.nearest_within([0.0; 3], 1.0).is_none());
        assert!(kd.radius([0.0; 3], 1.0).is_empty());
    }
}
