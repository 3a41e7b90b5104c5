//! Spatial search: nearest, k nearest, radius, and the official PointNet++ ball query.
//!
//! Every distance that decides membership or order is recomputed here as
//! `d² = ((dx·dx) + (dy·dy)) + (dz·dz)` in f32 without FMA (the golden convention), so results do not
//! depend on how the tree computes distances. The tree ([kiddo]) only proposes candidates.

mod grid;

pub use grid::{BallGrid, ball_query_points};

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

/// A k-d tree over a fixed point set. The tree holds each distinct position once, with the
/// indices of the points there in ascending order, so that a cloud with many identical points (a
/// sensor's zero returns, a cluster at one location) costs no more to search than distinct points
/// do: a query visits positions, and takes from a position only the members it needs.
pub struct KdIndex {
    pts: Vec<[f32; 3]>,
    /// Distinct positions; position `u` holds the points `members[starts[u]..starts[u + 1]]`.
    uniq: Vec<[f32; 3]>,
    starts: Vec<u32>,
    members: Vec<u32>,
    tree: Option<ImmutableKdTree<f32, u32, 3, 32>>,
    /// Positions and members looked at by queries (tests count work with it, not time).
    #[cfg(test)]
    visited: std::sync::atomic::AtomicUsize,
}

impl std::fmt::Debug for KdIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdIndex").field("points", &self.pts.len()).field("positions", &self.uniq.len()).finish()
    }
}

/// Candidate radius inflation so that the tree's own rounding never drops a true member.
#[inline]
fn inflate(d2: f32) -> f32 {
    d2 * (1.0 + 1e-4) + 1e-12
}

impl KdIndex {
    pub fn new(points: &[[f32; 3]]) -> Self {
        // group identical positions (bitwise), members in ascending index order
        let key = |p: &[f32; 3]| p.map(f32::to_bits);
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        order.sort_unstable_by_key(|&i| (key(&points[i as usize]), i));
        let (mut uniq, mut starts) = (Vec::new(), Vec::new());
        for (k, &i) in order.iter().enumerate() {
            if k == 0 || key(&points[order[k - 1] as usize]) != key(&points[i as usize]) {
                uniq.push(points[i as usize]);
                starts.push(k as u32);
            }
        }
        starts.push(order.len() as u32);
        let tree = (!uniq.is_empty()).then(|| ImmutableKdTree::new_from_slice(&uniq));
        Self {
            pts: points.to_vec(),
            uniq,
            starts,
            members: order,
            tree,
            #[cfg(test)]
            visited: std::sync::atomic::AtomicUsize::new(0),
        }
    }

    /// The points at position `u`, in ascending index order.
    fn at(&self, u: u32) -> &[u32] {
        &self.members[self.starts[u as usize] as usize..self.starts[u as usize + 1] as usize]
    }

    /// The positions within `d2` (inflated) of `q`, with their golden distances.
    fn positions_within(&self, t: &ImmutableKdTree<f32, u32, 3, 32>, q: [f32; 3], d2: f32) -> Vec<(u32, f32)> {
        let found: Vec<(u32, f32)> = t
            .within_unsorted::<SquaredEuclidean>(&q, inflate(d2))
            .into_iter()
            .map(|c| (c.item, dist2(q, self.uniq[c.item as usize])))
            .collect();
        self.count(found.len());
        found
    }

    #[inline]
    fn count(&self, _n: usize) {
        #[cfg(test)]
        self.visited.fetch_add(_n, std::sync::atomic::Ordering::Relaxed);
    }
}

impl NearestSearch for KdIndex {
    fn points(&self) -> &[[f32; 3]] {
        &self.pts
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        let t = self.tree.as_ref()?;
        // The two nearest positions: when the second is clearly farther, the first's lowest index
        // is the answer whatever the tree's rounding; otherwise (a tie or a near tie) resolve among
        // every position at that distance.
        let two = t.nearest_n::<SquaredEuclidean>(&q, NonZeroUsize::MIN.saturating_add(1));
        self.count(two.len());
        let n = two.first()?;
        if n.distance > inflate(max_d2) {
            return None;
        }
        let d = dist2(q, self.uniq[n.item as usize]);
        let lowest = |u: u32| self.at(u)[0] as usize;
        if two.get(1).is_none_or(|m| m.distance > inflate(n.distance.max(d))) {
            return (d < max_d2).then_some((lowest(n.item), d));
        }
        let best = self
            .positions_within(t, q, d)
            .into_iter()
            .map(|(u, d)| (lowest(u), d))
            .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            .unwrap_or((lowest(n.item), d));
        (best.1 < max_d2).then_some(best)
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        let (Some(t), Some(kk)) = (self.tree.as_ref(), NonZeroUsize::new(k.min(self.uniq.len()))) else {
            return Vec::new();
        };
        // the k nearest positions hold at least k points, so the k-th point is no farther than the
        // k-th position; everything up to there, so that ties resolve to the lower index
        let cand = t.nearest_n::<SquaredEuclidean>(&q, kk);
        self.count(cand.len());
        let kth = cand.last().map(|c| c.distance).unwrap_or(0.0);
        let mut all: Vec<(usize, f32)> = Vec::new();
        for (u, d) in self.positions_within(t, q, kth) {
            let take = &self.at(u)[..self.at(u).len().min(k)];
            self.count(take.len());
            all.extend(take.iter().map(|&i| (i as usize, d)));
        }
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        let Some(t) = self.tree.as_ref() else {
            return Vec::new();
        };
        let r2 = r * r;
        let mut out: Vec<(usize, f32)> = self
            .positions_within(t, q, r2)
            .into_iter()
            .filter(|&(_, d)| d < r2)
            .flat_map(|(u, d)| self.at(u).iter().map(move |&i| (i as usize, d)))
            .collect();
        out.sort_unstable_by_key(|c| c.0);
        out
    }
}

/// Nearest-neighbour search over a [`KdIndex`] that returns any one of equally near points: one tree
/// descent per query, without the exact index-order tie resolution of [`KdIndex`]. For ICP on
/// voxelised clouds, where which of two equidistant points answers carries no meaning.
#[derive(Clone, Copy, Debug)]
pub struct AnyNearest<'a>(pub &'a KdIndex);

impl NearestSearch for AnyNearest<'_> {
    fn points(&self) -> &[[f32; 3]] {
        &self.0.pts
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        let n = self.0.tree.as_ref()?.nearest_one::<SquaredEuclidean>(&q);
        let d = dist2(q, *self.0.uniq.get(n.item as usize)?);
        (d < max_d2).then_some((self.0.at(n.item)[0] as usize, d))
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        self.0.knn(q, k)
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        self.0.radius(q, r)
    }
}

/// The PointNet++ ball query (semantics §1, `ball_query_gpu.cu`): for each centre, the **first** `nsample`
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
    out.par_chunks_mut(nsample).zip(centres.par_iter()).for_each(|(row, c)| tree_row(index, *c, r, row));
    out
}

/// One centre's row of [`ball_query`].
fn tree_row(index: &impl NearestSearch, c: [f32; 3], r: f32, row: &mut [u32]) {
    let hits = index.radius(c, r);
    let n = hits.len().min(row.len());
    for (slot, h) in row.iter_mut().zip(hits.iter().take(n)) {
        *slot = h.0 as u32;
    }
    let first = hits.first().map(|h| h.0 as u32).unwrap_or(0);
    for slot in &mut row[n..] {
        *slot = first;
    }
}

/// A ball query built once over a cloud and asked centre by centre (for callers that learn their
/// centres over time): the grid when the cloud allows one, else the k-d tree. Same rows as
/// [`ball_query`].
#[allow(missing_debug_implementations)] // the k-d tree has none
pub enum BallQuery {
    Grid(BallGrid),
    Tree(KdIndex),
}

impl BallQuery {
    pub fn new(points: &[[f32; 3]], r: f32) -> Self {
        match BallGrid::new(points, r) {
            Some(g) => Self::Grid(g),
            None => Self::Tree(KdIndex::new(points)),
        }
    }

    /// Fills `out` (one row of `out.len()` = nsample indices) for centre `c`; `hits` is scratch.
    pub fn row(&self, c: [f32; 3], r: f32, out: &mut [u32], hits: &mut Vec<u32>) {
        match self {
            Self::Grid(g) => g.query(c, r, out, hits),
            Self::Tree(t) => tree_row(t, c, r, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;

    /// 30 000 identical points beside 2 000 distinct ones: every query visits a bounded number of
    /// positions and members (counted, not timed), where a search that collects every tie visits
    /// all 30 000 per query; and the answers are still the brute-force ones, ties to the lowest index.
    #[test]
    fn duplicates_cost_no_more_than_distinct_points() {
        use std::sync::atomic::Ordering;
        let mut pts = cloud(2_000, 11);
        pts.splice(500..500, std::iter::repeat_n([0.25f32, 0.5, -0.75], 30_000));
        let kd = KdIndex::new(&pts);
        let bf = BruteForce::new(&pts);
        let queries: Vec<[f32; 3]> =
            cloud(200, 12).into_iter().chain(std::iter::repeat_n([0.25, 0.5, -0.75], 50)).collect();
        kd.visited.store(0, Ordering::Relaxed);
        for q in &queries {
            assert_eq!(kd.nearest_within(*q, 4.0), bf.nearest_within(*q, 4.0), "{q:?}");
        }
        let per_query = kd.visited.load(Ordering::Relaxed) as f64 / queries.len() as f64;
        assert!(per_query < 50.0, "nearest visits {per_query} positions per query");
        kd.visited.store(0, Ordering::Relaxed);
        for q in &queries {
            assert_eq!(kd.knn(*q, 8), bf.knn(*q, 8), "{q:?}");
        }
        let per_query = kd.visited.load(Ordering::Relaxed) as f64 / queries.len() as f64;
        assert!(per_query < 200.0, "knn visits {per_query} positions and members per query");
        // a radius query returns every member: its work is its output
        let hits = kd.radius([0.25, 0.5, -0.75], 0.1);
        assert_eq!(hits.len(), 30_000);
        assert_eq!(hits.first().map(|h| h.0), Some(500));
    }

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

    /// The grid as a nearest search: the same answers as brute force, ties included, for queries
    /// inside and far outside the cloud and radii below and above the cell size.
    #[test]
    fn grid_matches_brute_force() {
        let pts = cloud(3000, 5);
        let grid = BallGrid::new(&pts, 1.0).expect("grid");
        let bf = BruteForce::new(&pts);
        let mut queries = cloud(200, 6);
        queries.extend([[40.0, 0.0, 0.0], [-30.0, -30.0, 5.0], [9.9, 9.9, 9.9]]);
        for q in queries {
            for r2 in [0.05, 0.7, 4.0, 1e9] {
                assert_eq!(grid.nearest_within(q, r2), bf.nearest_within(q, r2), "{q:?} within {r2}");
            }
            assert_eq!(grid.knn(q, 17), bf.knn(q, 17), "{q:?}");
            assert_eq!(grid.radius(q, 1.5), bf.radius(q, 1.5));
        }
        assert_eq!(grid.knn([0.0; 3], 5000).len(), 3000);
    }

    /// Any nearest point: the distance is the exact nearest distance (the index may be another of
    /// equally near points), and nothing is returned beyond the radius.
    #[test]
    fn any_nearest_finds_the_nearest_distance() {
        let pts = cloud(3000, 3);
        let kd = KdIndex::new(&pts);
        let any = AnyNearest(&kd);
        let bf = BruteForce::new(&pts);
        for q in cloud(300, 4) {
            for r2 in [0.05, 0.7, 1e9] {
                let (a, b) = (any.nearest_within(q, r2), bf.nearest_within(q, r2));
                assert_eq!(a.map(|x| x.1), b.map(|x| x.1), "{q:?} within {r2}");
                assert!(a.is_none_or(|(i, d)| dist2(q, pts[i]) == d));
            }
        }
        assert!(AnyNearest(&KdIndex::new(&[])).nearest_within([0.0; 3], 1.0).is_none());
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
