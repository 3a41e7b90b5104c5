//! Inputs for the benchmarks: real scans from the reference folder when `FASTREG_REFERENCE` is set,
//! otherwise a deterministic synthetic 64-beam scan of a street of the same size.

use fastreg_registration::rng::SplitMix;
use fastreg_registration::{Point, PointCloud, io};
use fastreg_testkit::reference_dir;

/// A KITTI scan (000000.bin), or a synthetic one of ~124k points.
pub fn scan(index: usize) -> PointCloud {
    if let Some(dir) = reference_dir() {
        let p = dir.join(format!("data/real/kitti-ppp/{index:06}.bin"));
        if let Ok((c, _)) = io::read(&p) {
            return c;
        }
    }
    synthetic_scan(index as u64, 124_000)
}

/// Rays from a sensor 1.7 m up hitting a ground plane, two building facades and poles.
pub fn synthetic_scan(seed: u64, n: usize) -> PointCloud {
    let mut r = SplitMix::new(seed);
    let mut pts = Vec::with_capacity(n);
    while pts.len() < n {
        let az = r.unit() * std::f64::consts::TAU;
        let el = (-24.8 + r.below(64) as f64 * (26.8 / 63.0)).to_radians();
        let d = [az.cos() * el.cos(), az.sin() * el.cos(), el.sin()];
        let mut t = f64::INFINITY;
        if d[2] < 0.0 {
            t = t.min(1.73 / -d[2]);
        }
        for wall in [-9.0f64, 11.0] {
            let tw = wall / d[1];
            if tw > 0.0 {
                t = t.min(tw);
            }
        }
        if !(t.is_finite() && t < 100.0) {
            continue;
        }
        let p = [d[0] * t, d[1] * t, d[2] * t + 1.73 - 1.73];
        pts.push(Point::new(p[0] as f32, p[1] as f32, p[2] as f32, (-0.004 * t).exp() as f32));
    }
    PointCloud::new(pts)
}
