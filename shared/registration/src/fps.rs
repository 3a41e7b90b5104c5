//! Farthest point sampling with the official CUDA semantics (semantics §1 "Sampling", `sampling_gpu.cu`):
//! start at index 0, a running minimum of squared distances initialised to 1e10, the next point is the
//! argmax with ties to the **lower index**. When `m` exceeds the number of distinct points, the
//! remaining picks are index 0 (every running minimum is 0 and the lowest index wins), as the kernel does.
//!
//! [`farthest_point_sampling`] is exact and fast: points live in k-d leaves with bounding boxes, and a
//! leaf (or a group of leaves) whose box is farther from the new sample than its largest running
//! minimum cannot change, so it is skipped. The updates it does perform are the same f32 operations in
//! the same order as the brute-force kernel, so the output is identical ([`farthest_point_sampling_brute`]).

use crate::search::dist2;
use fastreg_simd::Simd;

const INIT: f32 = 1e10;
const LEAF: usize = 32;
const GROUP: usize = 16;

/// Reference implementation: O(n·m), the CUDA kernel's loop on one thread.
pub fn farthest_point_sampling_brute(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    if points.is_empty() || m == 0 {
        return Vec::new();
    }
    let mut temp = vec![INIT; points.len()];
    let mut out = Vec::with_capacity(m);
    let mut cur = 0usize;
    out.push(0);
    for _ in 1..m {
        let c = points[cur];
        let (mut best, mut besti) = (-1.0f32, 0usize);
        for (k, p) in points.iter().enumerate() {
            let d = dist2(*p, c);
            let t = d.min(temp[k]);
            temp[k] = t;
            if t > best {
                best = t;
                besti = k;
            }
        }
        cur = besti;
        out.push(cur as u32);
    }
    out
}

#[derive(Clone, Copy)]
struct Node {
    start: usize,
    end: usize,
    lo: [f32; 3],
    hi: [f32; 3],
    /// Largest running minimum inside, and the original index holding it (lowest on ties).
    max: f32,
    arg: u32,
}

impl Node {
    /// A lower bound of the squared distance from `c` to any point in the box, shrunk by a relative
    /// 1e-5 so that f32 rounding of the exact per-point distances can never fall below it.
    #[inline]
    fn lower_bound(&self, c: [f32; 3]) -> f32 {
        let mut s = 0.0f32;
        for a in 0..3 {
            let (below, above) = (self.lo[a] - c[a], c[a] - self.hi[a]);
            let d = if below > above { below } else { above };
            let d = if d > 0.0 { d } else { 0.0 };
            s += d * d;
        }
        s * (1.0 - 1e-5)
    }
}

#[inline]
fn better(v: f32, i: u32, best: f32, besti: u32) -> bool {
    v > best || (v == best && i < besti)
}

fn split(idx: &mut [u32], pts: &[[f32; 3]], leaves: &mut Vec<(usize, usize)>, offset: usize) {
    if idx.len() <= LEAF {
        leaves.push((offset, offset + idx.len()));
        return;
    }
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for &i in idx.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(pts[i as usize][a]);
            hi[a] = hi[a].max(pts[i as usize][a]);
        }
    }
    let axis = (0..3).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
    // Split at a multiple of LEAF so that leaves are full.
    let half = (idx.len() / 2).div_ceil(LEAF) * LEAF;
    let half = half.min(idx.len() - 1);
    idx.select_nth_unstable_by(half, |&a, &b| pts[a as usize][axis].total_cmp(&pts[b as usize][axis]));
    let (l, r) = idx.split_at_mut(half);
    split(l, pts, leaves, offset);
    split(r, pts, leaves, offset + half);
}

/// Exact FPS (see the module docs). Returns `m` indices into `points` (none if `points` is empty).
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    farthest_point_sampling_streaming(points, m, &mut |_| {})
}

fastreg_simd::dispatch! {
    /// [`farthest_point_sampling`], handing each index to `on_pick` as soon as it is chosen (so a
    /// consumer can work on the first centres while later ones are still being sampled).
    pub fn farthest_point_sampling_streaming / farthest_point_sampling_streaming_at <S>(s, points: &[[f32; 3]], m: usize, on_pick: &mut dyn FnMut(u32)) -> Vec<u32> {
        fps_bucketed(s, points, m, on_pick)
    }
}

/// One leaf's pass: `temp = min(temp, d²(p, c))` over its points (the golden d², no FMA), returning
/// the new maximum of `temp`. Compare-and-select rather than `f32::min`/`max`, whose NaN rule costs
/// more vector operations (the coordinates are finite, so the values are the same).
#[inline(always)]
fn leaf_pass<S: Simd>(s: S, c: [f32; 3], xs: &[f32], ys: &[f32], zs: &[f32], temp: &mut [f32]) -> f32 {
    let n = temp.len().min(xs.len()).min(ys.len()).min(zs.len());
    let (cx, cy, cz) = (s.splat(c[0]), s.splat(c[1]), s.splat(c[2]));
    let mut best = s.splat(-1.0);
    let mut k = 0;
    // SAFETY: every access reads or writes k..k + LANES ≤ n.
    unsafe {
        while k + S::LANES <= n {
            let dx = s.sub(s.load(xs.as_ptr().add(k)), cx);
            let dy = s.sub(s.load(ys.as_ptr().add(k)), cy);
            let dz = s.sub(s.load(zs.as_ptr().add(k)), cz);
            let d = s.add(s.add(s.mul(dx, dx), s.mul(dy, dy)), s.mul(dz, dz));
            let v = s.min(d, s.load(temp.as_ptr().add(k)));
            s.store(temp.as_mut_ptr().add(k), v);
            best = s.max(v, best);
            k += S::LANES;
        }
    }
    let mut best = s.reduce_max(best);
    for k in k..n {
        let (dx, dy, dz) = (xs[k] - c[0], ys[k] - c[1], zs[k] - c[2]);
        let d = (dx * dx + dy * dy) + dz * dz;
        let v = if d < temp[k] { d } else { temp[k] };
        temp[k] = v;
        best = if v > best { v } else { best };
    }
    best
}

#[inline(always)]
fn fps_bucketed<S: Simd>(s: S, points: &[[f32; 3]], m: usize, on_pick: &mut dyn FnMut(u32)) -> Vec<u32> {
    let n = points.len();
    if n == 0 || m == 0 {
        return Vec::new();
    }
    if n <= 2 * LEAF {
        let out = farthest_point_sampling_brute(points, m);
        out.iter().for_each(|&i| on_pick(i));
        return out;
    }
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut ranges = Vec::with_capacity(n / LEAF + 1);
    split(&mut order, points, &mut ranges, 0);
    let xyz: Vec<[f32; 3]> = order.iter().map(|&i| points[i as usize]).collect();
    let (xs, ys, zs): (Vec<f32>, Vec<f32>, Vec<f32>) =
        (xyz.iter().map(|p| p[0]).collect(), xyz.iter().map(|p| p[1]).collect(), xyz.iter().map(|p| p[2]).collect());
    let mut temp = vec![INIT; n];
    let bbox = |s: usize, e: usize| {
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &xyz[s..e] {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        (lo, hi)
    };
    let mut leaves: Vec<Node> = ranges
        .iter()
        .map(|&(s, e)| {
            let (lo, hi) = bbox(s, e);
            let arg = order[s..e].iter().copied().min().unwrap_or(0);
            Node { start: s, end: e, lo, hi, max: INIT, arg }
        })
        .collect();
    let mut groups: Vec<Node> = (0..leaves.len())
        .step_by(GROUP)
        .map(|g| {
            let ge = (g + GROUP).min(leaves.len());
            let mut lo = leaves[g].lo;
            let mut hi = leaves[g].hi;
            for l in &leaves[g..ge] {
                for a in 0..3 {
                    lo[a] = lo[a].min(l.lo[a]);
                    hi[a] = hi[a].max(l.hi[a]);
                }
            }
            let arg = leaves[g..ge].iter().map(|l| l.arg).min().unwrap_or(0);
            Node { start: g, end: ge, lo, hi, max: INIT, arg }
        })
        .collect();

    let mut out = Vec::with_capacity(m);
    let mut cur = 0usize;
    out.push(0u32);
    on_pick(0);
    for _ in 1..m {
        let c = points[cur];
        for g in groups.iter_mut() {
            if g.lower_bound(c) >= g.max {
                continue;
            }
            let mut changed = false;
            for l in &mut leaves[g.start..g.end] {
                if l.lower_bound(c) >= l.max {
                    continue;
                }
                changed = true;
                // pass 1: the golden d² and the running minimum, and the leaf's maximum
                let (s0, e) = (l.start, l.end);
                let best = leaf_pass(s, c, &xs[s0..e], &ys[s0..e], &zs[s0..e], &mut temp[s0..e]);
                // pass 2: the lowest original index holding the maximum
                let mut besti = u32::MAX;
                for k in s0..e {
                    if temp[k] == best && order[k] < besti {
                        besti = order[k];
                    }
                }
                l.max = best;
                l.arg = besti;
            }
            // the group's maximum moves only with one of its leaves
            if !changed {
                continue;
            }
            let (mut best, mut besti) = (-1.0f32, 0u32);
            for l in &leaves[g.start..g.end] {
                if better(l.max, l.arg, best, besti) {
                    best = l.max;
                    besti = l.arg;
                }
            }
            g.max = best;
            g.arg = besti;
        }
        let (mut best, mut besti) = (-1.0f32, 0u32);
        for g in &groups {
            if better(g.max, g.arg, best, besti) {
                best = g.max;
                besti = g.arg;
            }
        }
        cur = besti as usize;
        out.push(besti);
        on_pick(besti);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;

    fn cloud(n: usize, seed: u64, quant: f32) -> Vec<[f32; 3]> {
        let mut r = SplitMix::new(seed);
        (0..n)
            .map(|_| {
                let p = [r.unit() * 40.0 - 20.0, r.unit() * 40.0 - 20.0, r.unit() * 3.0];
                p.map(|v| ((v as f32) / quant).round() * quant)
            })
            .collect()
    }

    #[test]
    fn matches_brute_force() {
        for (n, m, q, seed) in [(5000, 1200, 0.01, 1), (3000, 3000, 0.5, 2), (700, 900, 1.0, 3), (40, 10, 0.1, 4)] {
            let pts = cloud(n, seed, q);
            let want = farthest_point_sampling_brute(&pts, m);
            assert_eq!(farthest_point_sampling(&pts, m), want, "n={n} m={m}");
            for level in fastreg_simd::available() {
                let mut streamed = Vec::new();
                let got = farthest_point_sampling_streaming_at(level, &pts, m, &mut |i| streamed.push(i));
                assert_eq!(got, want, "{level}: n={n} m={m}");
                assert_eq!(streamed, want, "{level}: n={n} m={m}, streamed");
            }
        }
    }

    #[test]
    fn semantics() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        // 0 first, then the farthest (3); then 1 and 2 tie at d² = 1: the lower index wins
        assert_eq!(farthest_point_sampling_brute(&pts, 3), vec![0, 3, 1]);
        // exact tie between 1 and 2 after picking 0: lower index wins
        let tie = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]];
        assert_eq!(farthest_point_sampling_brute(&tie, 2), vec![0, 1]);
        // more picks than points: padding with 0
        assert_eq!(farthest_point_sampling_brute(&tie, 5), vec![0, 1, 2, 0, 0]);
        assert!(farthest_point_sampling(&[], 5).is_empty());
    }
}
