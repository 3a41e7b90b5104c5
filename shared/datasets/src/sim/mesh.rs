//! Scene geometry as triangles: oriented boxes (buildings, vehicles, walls), vertical prisms (poles,
//! trunks), spheres (tree crowns) and a terrain heightfield. One representation keeps ray casting to a
//! single, well-tested intersection routine (Möller-Trumbore).

use nalgebra::{Point3, Vector3};

pub type V3 = Vector3<f64>;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Triangle {
    pub a: V3,
    pub b: V3,
    pub c: V3,
}

/// What a ray hit: the label tells tests and statistics which object class a point came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Label {
    Ground = 0,
    Road = 1,
    Building = 2,
    Wall = 3,
    Vegetation = 4,
    Pole = 5,
    Vehicle = 6,
    Pedestrian = 7,
}

/// Triangles with one label each.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub tris: Vec<Triangle>,
    pub labels: Vec<Label>,
}

impl Mesh {
    pub fn push(&mut self, t: Triangle, l: Label) {
        self.tris.push(t);
        self.labels.push(l);
    }
    pub fn append(&mut self, other: &Mesh) {
        self.tris.extend_from_slice(&other.tris);
        self.labels.extend_from_slice(&other.labels);
    }
    fn quad(&mut self, a: V3, b: V3, c: V3, d: V3, l: Label) {
        self.push(Triangle { a, b, c }, l);
        self.push(Triangle { a, b: c, c: d }, l);
    }

    /// A box of half extents `h` centred at `c` (bottom at `c.z − h.z`), rotated by `yaw` about z.
    pub fn add_box(&mut self, c: V3, h: V3, yaw: f64, l: Label) {
        let (s, co) = yaw.sin_cos();
        let p = |x: f64, y: f64, z: f64| V3::new(c.x + co * x - s * y, c.y + s * x + co * y, c.z + z);
        let v: [V3; 8] = [
            p(-h.x, -h.y, -h.z),
            p(h.x, -h.y, -h.z),
            p(h.x, h.y, -h.z),
            p(-h.x, h.y, -h.z),
            p(-h.x, -h.y, h.z),
            p(h.x, -h.y, h.z),
            p(h.x, h.y, h.z),
            p(-h.x, h.y, h.z),
        ];
        for f in [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]] {
            self.quad(v[f[0]], v[f[1]], v[f[2]], v[f[3]], l);
        }
    }

    /// A vertical `sides`-gon prism of radius `r` at `(x, y)`, spanning heights `(z0, z1)`.
    pub fn add_prism(&mut self, (x, y): (f64, f64), r: f64, (z0, z1): (f64, f64), sides: usize, l: Label) {
        let ring = |k: usize, z: f64| {
            let a = std::f64::consts::TAU * k as f64 / sides as f64;
            V3::new(x + r * a.cos(), y + r * a.sin(), z)
        };
        for k in 0..sides {
            self.quad(ring(k, z0), ring(k + 1, z0), ring(k + 1, z1), ring(k, z1), l);
            self.push(Triangle { a: V3::new(x, y, z1), b: ring(k, z1), c: ring(k + 1, z1) }, l);
        }
    }

    /// A sphere-like crown: a UV sphere with `n` bands, radii (rx, ry, rz).
    pub fn add_ellipsoid(&mut self, c: V3, r: V3, n: usize, l: Label) {
        let pt = |i: usize, j: usize| {
            let th = std::f64::consts::PI * i as f64 / n as f64;
            let ph = std::f64::consts::TAU * j as f64 / (2 * n) as f64;
            V3::new(c.x + r.x * th.sin() * ph.cos(), c.y + r.y * th.sin() * ph.sin(), c.z + r.z * th.cos())
        };
        for i in 0..n {
            for j in 0..2 * n {
                self.quad(pt(i, j), pt(i + 1, j), pt(i + 1, j + 1), pt(i, j + 1), l);
            }
        }
    }
}

/// Ray-triangle intersection (Möller-Trumbore); the distance along a unit `dir`, if hit in (eps, tmax).
#[inline]
pub fn intersect(o: &V3, dir: &V3, t: &Triangle, tmax: f64) -> Option<f64> {
    let e1 = t.b - t.a;
    let e2 = t.c - t.a;
    let p = dir.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - t.a;
    let u = s.dot(&p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = dir.dot(&q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let d = e2.dot(&q) * inv;
    (d > 1e-6 && d < tmax).then_some(d)
}

/// Slab test of a ray `o + t·d` (`inv` = 1/d per axis) against the box `[lo, hi]`: the entry distance
/// within `[tmin, tmax]`, if the ray meets the box there.
#[inline]
pub fn slab(lo: &V3, hi: &V3, o: &V3, inv: &V3, tmin: f64, tmax: f64) -> Option<f64> {
    let (mut t0, mut t1) = (tmin, tmax);
    for a in 0..3 {
        let (mut n, mut f) = ((lo[a] - o[a]) * inv[a], (hi[a] - o[a]) * inv[a]);
        if n > f {
            std::mem::swap(&mut n, &mut f);
        }
        t0 = t0.max(n);
        t1 = t1.min(f);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

pub fn point(v: &V3) -> Point3<f64> {
    Point3::from(*v)
}
