//! The uniform grid of the ball query, also an exact [`NearestSearch`] for small radii.

use super::*;

/// A uniform grid of cell size `r` for the ball query: the candidates of a centre lie in the cells
/// its `r`-box overlaps, and each cell lists its points in ascending index order. As a
/// [`NearestSearch`] it answers exactly (ties to the lower index) for any radius, and is fastest for
/// radii up to about the cell size (a query scans at most 3 × 3 columns of cells).
#[derive(Debug)]
pub struct BallGrid {
    pts: Vec<[f32; 3]>,
    /// The points' coordinates in cell order (structure of arrays, so a cell run is one contiguous,
    /// vectorisable scan); `order[k]` is the original index of the k-th.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    origin: [f32; 3],
    inv: f32,
    dims: [usize; 3],
    starts: Vec<u32>,
    order: Vec<u32>,
}

/// Dense grids larger than this many cells fall back to the k-d tree.
const MAX_CELLS: usize = 1 << 23;

impl BallGrid {
    /// `None` when the cloud is empty or too sparse for a dense grid of cell `r`.
    pub fn new(points: &[[f32; 3]], r: f32) -> Option<Self> {
        if points.is_empty() || !(r.is_finite() && r > 0.0) {
            return None;
        }
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let inv = 1.0 / r;
        let dims: [usize; 3] = std::array::from_fn(|a| ((hi[a] - lo[a]) * inv).floor() as usize + 1);
        let cells = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if cells > MAX_CELLS {
            return None;
        }
        let cell_of = |p: &[f32; 3]| -> usize {
            let c: [usize; 3] = std::array::from_fn(|a| (((p[a] - lo[a]) * inv) as usize).min(dims[a] - 1));
            (c[0] * dims[1] + c[1]) * dims[2] + c[2]
        };
        // Counting sort by cell keeps each cell's indices ascending.
        let mut starts = vec![0u32; cells + 1];
        let keys: Vec<u32> = points.iter().map(|p| cell_of(p) as u32).collect();
        for &k in &keys {
            starts[k as usize + 1] += 1;
        }
        for i in 0..cells {
            starts[i + 1] += starts[i];
        }
        let mut fill = starts.clone();
        let mut order = vec![0u32; points.len()];
        for (i, &k) in keys.iter().enumerate() {
            order[fill[k as usize] as usize] = i as u32;
            fill[k as usize] += 1;
        }
        let axis = |a: usize| order.iter().map(|&i| points[i as usize][a]).collect();
        Some(Self { pts: points.to_vec(), xs: axis(0), ys: axis(1), zs: axis(2), origin: lo, inv, dims, starts, order })
    }

    /// The contiguous runs `s..e` (in cell order) of the cells that the box of half-width `r` about
    /// `c` overlaps: one run per (x, y) column.
    fn runs(&self, c: [f32; 3], r: f32, mut f: impl FnMut(usize, usize)) {
        // `v.max(0) as usize` is `floor(v).max(0)` (the cast truncates, and both are 0 below zero);
        // `floor` itself is a libm call on the baseline x86-64 target.
        let range = |a: usize| -> (usize, usize) {
            let lo = (((c[a] - r - self.origin[a]) * self.inv).max(0.0) as usize).min(self.dims[a] - 1);
            let hi = (((c[a] + r - self.origin[a]) * self.inv).max(0.0) as usize).min(self.dims[a] - 1);
            (lo, hi)
        };
        let (rx, ry, rz) = (range(0), range(1), range(2));
        for x in rx.0..=rx.1 {
            for y in ry.0..=ry.1 {
                let base = (x * self.dims[1] + y) * self.dims[2];
                f(self.starts[base + rz.0] as usize, self.starts[base + rz.1 + 1] as usize);
            }
        }
    }

    /// Every point with `d² < r²` as (index, d²), unsorted.
    fn within(&self, c: [f32; 3], r: f32, out: &mut Vec<(usize, f32)>) {
        let r2 = r * r;
        self.runs(c, r, |s, e| {
            for k in s..e {
                let d = dist2(c, [self.xs[k], self.ys[k], self.zs[k]]);
                if d < r2 {
                    out.push((self.order[k] as usize, d));
                }
            }
        });
    }

    /// [`NearestSearch::nearest_within`] with the cell scan at the given SIMD level.
    fn nearest_with(&self, q: [f32; 3], max_d2: f32, level: fastreg_simd::Level) -> Option<(usize, f32)> {
        // no ball (also NaN)
        if max_d2.is_nan() || max_d2 <= 0.0 {
            return None;
        }
        let mut best: Option<(usize, f32)> = None;
        self.runs(q, max_d2.sqrt(), |s, e| {
            nearest_scan_at(level, q, max_d2, &self.xs, &self.ys, &self.zs, &self.order, s..e, &mut best);
        });
        best
    }

    /// The first `out.len()` indices in array order with `d² < r²`, padded with the first hit.
    pub(super) fn query(&self, c: [f32; 3], r: f32, out: &mut [u32], hits: &mut Vec<u32>) {
        self.query_with(c, r, out, hits, fastreg_simd::active())
    }

    /// [`query`](Self::query) with the cell scan at the given SIMD level.
    fn query_with(&self, c: [f32; 3], r: f32, out: &mut [u32], hits: &mut Vec<u32>, level: fastreg_simd::Level) {
        let r2 = r * r;
        hits.clear();
        self.runs(c, r, |s, e| {
            scan_at(level, c, r2, &self.xs[s..e], &self.ys[s..e], &self.zs[s..e], &self.order[s..e], hits);
        });
        let ns = out.len();
        if hits.len() > ns {
            hits.select_nth_unstable(ns - 1);
            hits.truncate(ns);
        }
        hits.sort_unstable();
        let first = hits.first().copied().unwrap_or(0);
        out[..hits.len()].copy_from_slice(hits);
        for slot in &mut out[hits.len()..] {
            *slot = first;
        }
    }
}

impl NearestSearch for BallGrid {
    fn points(&self) -> &[[f32; 3]] {
        &self.pts
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        self.nearest_with(q, max_d2, fastreg_simd::active())
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        let k = k.min(self.pts.len());
        if k == 0 {
            return Vec::new();
        }
        // widen the ball until it holds k points: then it holds the k nearest
        let mut r = 1.0 / self.inv;
        let mut all = Vec::new();
        loop {
            all.clear();
            self.within(q, r, &mut all);
            if all.len() >= k || self.covers(q, r) {
                break;
            }
            r *= 2.0;
        }
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        let mut out = Vec::new();
        if r > 0.0 {
            self.within(q, r, &mut out);
        }
        out.sort_unstable_by_key(|c| c.0);
        out
    }
}

impl BallGrid {
    /// Whether the ball of radius `r` about `q` contains the whole grid.
    fn covers(&self, q: [f32; 3], r: f32) -> bool {
        (0..3).all(|a| {
            let lo = self.origin[a];
            let hi = lo + self.dims[a] as f32 / self.inv;
            let far = (q[a] - lo).abs().max((q[a] - hi).abs());
            far * 3f32.sqrt() < r
        })
    }
}

/// `dist2(c, p)` of the `LANES` points from `k` on (its operation order, no FMA), `c` splatted.
///
/// # Safety
/// `k + LANES` ≤ the length of `xs`, `ys` and `zs`.
#[inline(always)]
unsafe fn d2_at<S: fastreg_simd::Simd>(
    s: S,
    c: (S::F, S::F, S::F),
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    k: usize,
) -> S::F {
    // SAFETY: the caller's promise.
    let (dx, dy, dz) = unsafe {
        (
            s.sub(c.0, s.load(xs.as_ptr().add(k))),
            s.sub(c.1, s.load(ys.as_ptr().add(k))),
            s.sub(c.2, s.load(zs.as_ptr().add(k))),
        )
    };
    s.add(s.add(s.mul(dx, dx), s.mul(dy, dy)), s.mul(dz, dz))
}

fastreg_simd::dispatch! {
    /// The scan of one run of cell-ordered points, a vector at a time: the same d² as `dist2` (its
    /// operation order, no FMA) and strict `< r²`, the hits' indices appended by a compress-store; the
    /// tail lane by lane, branch-free.
    fn scan / scan_at <S>(s, c: [f32; 3], r2: f32, xs: &[f32], ys: &[f32], zs: &[f32], order: &[u32], hits: &mut Vec<u32>) {
        let len = xs.len().min(ys.len()).min(zs.len()).min(order.len());
        hits.reserve(len + S::LANES);
        let mut n = hits.len();
        let out = hits.as_mut_ptr();
        let (cx, cy, cz, rr) = (s.splat(c[0]), s.splat(c[1]), s.splat(c[2]), s.splat(r2));
        let mut k = 0;
        // SAFETY: loads read k..k + LANES ≤ len; each store writes at most LANES values at
        // n ≤ len₀ + k, inside the reserved capacity, and every value below the final n is written
        // (kept lanes by the compress, tail hits by the store that precedes the count) before set_len.
        unsafe {
            while k + S::LANES <= len {
                let d2 = d2_at(s, (cx, cy, cz), xs, ys, zs, k);
                let m = s.lt(d2, rr);
                n += s.compress_store(m, s.load_u(order.as_ptr().add(k)), out.add(n));
                k += S::LANES;
            }
            for k in k..len {
                let (dx, dy, dz) = (c[0] - xs[k], c[1] - ys[k], c[2] - zs[k]);
                out.add(n).write(order[k]);
                n += usize::from((dx * dx + dy * dy) + dz * dz < r2);
            }
            hits.set_len(n);
        }
    }
}

fastreg_simd::dispatch! {
    /// The nearest point of the run `span` of cell-ordered points within `d² < max_d2`, folded into
    /// `best` (ties to the lower index): `dist2`'s d² a vector at a time, and the exact rule lane by
    /// lane for the lanes at or below the bound so far (rare once a near point is found). A run's
    /// last vector reads on into the next cells' points, whose lanes are masked off, so short runs
    /// are scanned as vectors too.
    fn nearest_scan / nearest_scan_at <S>(s, c: [f32; 3], max_d2: f32, xs: &[f32], ys: &[f32], zs: &[f32], order: &[u32], span: std::ops::Range<usize>, best: &mut Option<(usize, f32)>) {
        let len = xs.len().min(ys.len()).min(zs.len()).min(order.len());
        let end = span.end.min(len);
        let take = |best: &mut Option<(usize, f32)>, d: f32, i: usize| {
            if d < max_d2 && best.is_none_or(|(bi, bd)| d < bd || (d == bd && i < bi)) {
                *best = Some((i, d));
            }
        };
        // lanes with d² below this may win: under max_d2, or at most the best d² (its tie included;
        // d² ≥ 0, so the next float above it bounds it)
        let bound = |b: &Option<(usize, f32)>| b.map_or(max_d2, |(_, bd)| f32::from_bits(bd.to_bits() + 1).min(max_d2));
        let (cx, cy, cz) = (s.splat(c[0]), s.splat(c[1]), s.splat(c[2]));
        let mut lim = s.splat(bound(best));
        let mut lanes = [0f32; 16];
        let mut k = span.start;
        while k < end && k + S::LANES <= len {
            // SAFETY: k + LANES ≤ len, the length of every slice.
            let d2 = unsafe { d2_at(s, (cx, cy, cz), xs, ys, zs, k) };
            let inside = (end - k).min(S::LANES);
            let mut m = s.lt(d2, lim) & (u64::MAX >> (64 - inside));
            if m != 0 {
                // SAFETY: LANES ≤ 16.
                unsafe { s.store(lanes.as_mut_ptr(), d2) };
                while m != 0 {
                    let l = m.trailing_zeros() as usize;
                    m &= m - 1;
                    take(best, lanes[l], order[k + l] as usize);
                }
                lim = s.splat(bound(best));
            }
            k += S::LANES;
        }
        for k in k..end {
            take(best, dist2(c, [xs[k], ys[k], zs[k]]), order[k] as usize);
        }
    }
}

/// [`ball_query`] over the points themselves, on a grid when the cloud allows one (same result).
pub fn ball_query_points(points: &[[f32; 3]], centres: &[[f32; 3]], r: f32, nsample: usize) -> Vec<u32> {
    use rayon::prelude::*;
    if nsample == 0 {
        return Vec::new();
    }
    let Some(grid) = BallGrid::new(points, r) else {
        return ball_query(&KdIndex::new(points), centres, r, nsample);
    };
    let mut out = vec![0u32; centres.len() * nsample];
    out.par_chunks_mut(nsample * 64).enumerate().for_each_init(Vec::new, |hits, (k, chunk)| {
        for (j, row) in chunk.chunks_mut(nsample).enumerate() {
            grid.query(centres[k * 64 + j], r, row, hits);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;

    #[test]
    fn grid_ball_query_equals_tree_ball_query() {
        let mut r = SplitMix::new(9);
        let pts: Vec<[f32; 3]> = (0..6000)
            .map(|_| [r.unit() * 30.0, r.unit() * 30.0, r.unit() * 3.0].map(|v| ((v as f32) * 8.0).round() / 8.0))
            .collect();
        let centres: Vec<[f32; 3]> = pts.iter().step_by(7).copied().chain([[100.0, 100.0, 100.0]]).collect();
        for (rad, ns) in [(1.6f32, 48usize), (3.2, 32), (0.5, 4)] {
            let a = ball_query_points(&pts, &centres, rad, ns);
            let b = ball_query(&KdIndex::new(&pts), &centres, rad, ns);
            assert_eq!(a, b, "r = {rad}");
            let (q, mut hits) = (BallQuery::new(&pts, rad), Vec::new());
            let mut c = vec![0u32; centres.len() * ns];
            for (row, ctr) in c.chunks_mut(ns).zip(&centres) {
                q.row(*ctr, rad, row, &mut hits);
            }
            assert_eq!(c, b, "r = {rad}, centre by centre");
            // the cell scan at every SIMD level this CPU runs
            let grid = BallGrid::new(&pts, rad).expect("a dense grid for this cloud");
            for level in fastreg_simd::available() {
                c.fill(u32::MAX);
                for (row, ctr) in c.chunks_mut(ns).zip(&centres) {
                    grid.query_with(*ctr, rad, row, &mut hits, level);
                }
                assert_eq!(c, b, "r = {rad}, {level} scan");
            }
        }
    }

    /// The nearest search at every SIMD level this CPU runs: brute force's answer, ties to the lower
    /// index included (points on a 0.5 m lattice, duplicates among them, and queries at the centres
    /// of its cubes, each with up to eight equally near points).
    #[test]
    fn grid_nearest_equals_brute_force_at_every_level() {
        let mut r = SplitMix::new(11);
        let on_lattice = |v: f64| ((v as f32) * 2.0).floor() / 2.0;
        let pts: Vec<[f32; 3]> =
            (0..4000).map(|_| [r.unit() * 20.0, r.unit() * 20.0, r.unit() * 2.0].map(on_lattice)).collect();
        let bf = crate::search::BruteForce::new(&pts);
        let grid = BallGrid::new(&pts, 1.5).expect("a dense grid for this cloud");
        let mut queries: Vec<[f32; 3]> = (0..300)
            .map(|_| [r.unit() * 20.0, r.unit() * 20.0, r.unit() * 2.0].map(|v| on_lattice(v) + 0.25))
            .collect();
        queries.extend((0..100).map(|_| [r.unit() * 20.0, r.unit() * 20.0, r.unit() * 2.0].map(|v| v as f32)));
        queries.extend([[100.0, 0.0, 0.0], [10.0, 10.0, 1.0]]);
        for level in fastreg_simd::available() {
            for q in &queries {
                for r2 in [0.01, 0.3, 2.25, 9.0, 1e9, 0.0, f32::NAN] {
                    assert_eq!(
                        grid.nearest_with(*q, r2, level),
                        bf.nearest_within(*q, r2),
                        "{level}: {q:?} within {r2}"
                    );
                }
            }
        }
    }
}
