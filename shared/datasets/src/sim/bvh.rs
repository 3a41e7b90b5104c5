//! A bounding-volume hierarchy over triangles (binned surface-area heuristic), so a ray tests a few
//! dozen triangles instead of every object in the town.

use super::mesh::{Label, Mesh, Triangle, V3, intersect, slab};

#[derive(Clone, Copy, Debug)]
struct Aabb {
    lo: V3,
    hi: V3,
}

impl Aabb {
    fn empty() -> Self {
        Self { lo: V3::repeat(f64::INFINITY), hi: V3::repeat(f64::NEG_INFINITY) }
    }
    fn grow(&mut self, p: &V3) {
        self.lo = self.lo.inf(p);
        self.hi = self.hi.sup(p);
    }
    fn merge(&mut self, o: &Aabb) {
        self.lo = self.lo.inf(&o.lo);
        self.hi = self.hi.sup(&o.hi);
    }
    fn area(&self) -> f64 {
        let d = self.hi - self.lo;
        if d.x < 0.0 { 0.0 } else { 2.0 * (d.x * d.y + d.y * d.z + d.z * d.x) }
    }
    /// Slab test: entry distance if the ray meets the box before `tmax`.
    #[inline]
    fn hit(&self, o: &V3, inv: &V3, tmax: f64) -> Option<f64> {
        slab(&self.lo, &self.hi, o, inv, 0.0, tmax)
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    bb: Aabb,
    /// Leaf: first triangle and count; inner: left child index (right = left + 1) and count 0.
    start: u32,
    count: u32,
}

/// The hierarchy; triangles are reordered into leaf order.
#[derive(Clone, Debug)]
pub struct Bvh {
    nodes: Vec<Node>,
    tris: Vec<Triangle>,
    labels: Vec<Label>,
}

/// The nearest hit of a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub distance: f64,
    pub label: Label,
}

const LEAF: usize = 4;
const BINS: usize = 12;

impl Bvh {
    pub fn new(mesh: &Mesh) -> Self {
        let n = mesh.tris.len();
        let bbs: Vec<Aabb> = mesh
            .tris
            .iter()
            .map(|t| {
                let mut b = Aabb::empty();
                for p in [t.a, t.b, t.c] {
                    b.grow(&p);
                }
                b
            })
            .collect();
        let cents: Vec<V3> = bbs.iter().map(|b| (b.lo + b.hi) * 0.5).collect();
        let mut idx: Vec<u32> = (0..n as u32).collect();
        let mut nodes = vec![Node { bb: Aabb::empty(), start: 0, count: n as u32 }];
        let mut stack = vec![(0usize, 0usize, n)];
        while let Some((ni, s, e)) = stack.pop() {
            let mut bb = Aabb::empty();
            let mut cb = Aabb::empty();
            for &i in &idx[s..e] {
                bb.merge(&bbs[i as usize]);
                cb.grow(&cents[i as usize]);
            }
            nodes[ni].bb = bb;
            nodes[ni].start = s as u32;
            nodes[ni].count = (e - s) as u32;
            if e - s <= LEAF {
                continue;
            }
            // binned SAH along the widest centroid axis
            let ext = cb.hi - cb.lo;
            let axis = if ext.x >= ext.y && ext.x >= ext.z {
                0
            } else if ext.y >= ext.z {
                1
            } else {
                2
            };
            if ext[axis] <= 0.0 {
                continue;
            }
            let bin_of =
                |i: u32| (((cents[i as usize][axis] - cb.lo[axis]) / ext[axis] * BINS as f64) as usize).min(BINS - 1);
            let mut bins = [(Aabb::empty(), 0usize); BINS];
            for &i in &idx[s..e] {
                let b = bin_of(i);
                bins[b].0.merge(&bbs[i as usize]);
                bins[b].1 += 1;
            }
            let (mut best, mut split) = (f64::INFINITY, 0);
            for k in 1..BINS {
                let (mut l, mut r) = (Aabb::empty(), Aabb::empty());
                let (mut nl, mut nr) = (0, 0);
                for b in &bins[..k] {
                    l.merge(&b.0);
                    nl += b.1;
                }
                for b in &bins[k..] {
                    r.merge(&b.0);
                    nr += b.1;
                }
                if nl == 0 || nr == 0 {
                    continue;
                }
                let cost = l.area() * nl as f64 + r.area() * nr as f64;
                if cost < best {
                    best = cost;
                    split = k;
                }
            }
            if split == 0 {
                continue;
            }
            let (mut i, mut j) = (s, e);
            while i < j {
                if bin_of(idx[i]) < split {
                    i += 1;
                } else {
                    j -= 1;
                    idx.swap(i, j);
                }
            }
            if i == s || i == e {
                continue;
            }
            let left = nodes.len();
            nodes.push(Node { bb: Aabb::empty(), start: 0, count: 0 });
            nodes.push(Node { bb: Aabb::empty(), start: 0, count: 0 });
            nodes[ni].start = left as u32;
            nodes[ni].count = 0;
            stack.push((left, s, i));
            stack.push((left + 1, i, e));
        }
        let tris = idx.iter().map(|&i| mesh.tris[i as usize]).collect();
        let labels = idx.iter().map(|&i| mesh.labels[i as usize]).collect();
        Self { nodes, tris, labels }
    }

    pub fn triangles(&self) -> usize {
        self.tris.len()
    }

    /// The nearest hit along the unit direction `dir` closer than `tmax`.
    pub fn cast(&self, o: &V3, dir: &V3, tmax: f64) -> Option<Hit> {
        if self.tris.is_empty() {
            return None;
        }
        let inv = V3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z);
        let mut best: Option<Hit> = None;
        let mut tbest = tmax;
        let mut stack = [0u32; 64];
        let mut sp = 0usize;
        self.nodes[0].bb.hit(o, &inv, tbest)?;
        stack[sp] = 0;
        sp += 1;
        while sp > 0 {
            sp -= 1;
            let n = &self.nodes[stack[sp] as usize];
            if n.count > 0 {
                for k in n.start as usize..(n.start + n.count) as usize {
                    if let Some(d) = intersect(o, dir, &self.tris[k], tbest) {
                        tbest = d;
                        best = Some(Hit { distance: d, label: self.labels[k] });
                    }
                }
            } else {
                let (l, r) = (n.start as usize, n.start as usize + 1);
                let hl = self.nodes[l].bb.hit(o, &inv, tbest);
                let hr = self.nodes[r].bb.hit(o, &inv, tbest);
                // push the farther child first so the nearer is searched first
                match (hl, hr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (l, r) } else { (r, l) };
                        if sp + 2 <= stack.len() {
                            stack[sp] = far as u32;
                            stack[sp + 1] = near as u32;
                            sp += 2;
                        }
                    }
                    (Some(_), None) => {
                        stack[sp] = l as u32;
                        sp += 1;
                    }
                    (None, Some(_)) => {
                        stack[sp] = r as u32;
                        sp += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::rng::SplitMix;

    #[test]
    fn bvh_equals_brute_force() {
        let mut m = Mesh::default();
        let mut r = SplitMix::new(1);
        for _ in 0..300 {
            let c = V3::new(r.unit() * 100.0 - 50.0, r.unit() * 100.0 - 50.0, r.unit() * 5.0);
            m.add_box(
                c,
                V3::new(1.0 + r.unit() * 3.0, 1.0 + r.unit(), 1.0 + r.unit() * 4.0),
                r.unit() * 3.0,
                Label::Building,
            );
        }
        let bvh = Bvh::new(&m);
        for _ in 0..2000 {
            let o = V3::new(r.unit() * 20.0 - 10.0, r.unit() * 20.0 - 10.0, 1.7);
            let d = V3::new(r.normal(), r.normal(), r.normal() * 0.2).normalize();
            let want = m.tris.iter().filter_map(|t| intersect(&o, &d, t, 100.0)).fold(f64::INFINITY, f64::min);
            let got = bvh.cast(&o, &d, 100.0).map(|h| h.distance).unwrap_or(f64::INFINITY);
            assert!((want - got).abs() < 1e-9 || (want.is_infinite() && got.is_infinite()), "{want} vs {got}");
        }
    }
}
