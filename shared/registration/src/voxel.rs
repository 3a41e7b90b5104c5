//! Voxel downsampling to voxel means (spec §4, Open3D 0.13 `voxel_down_sample`).
//!
//! Voxel index `floor((p − (min − s/2)) / s)` in f64; each voxel's mean is the f64 sum in input order
//! divided by the count, cast to f32; intensity is averaged the same way. The output order is a fixed
//! pseudo-random spatial order, ascending `splitmix64((ix << 42) | (iy << 21) | iz)`: the ball query
//! takes the *first* k points in array order, so a sorted (spatially biased) order would change what the
//! encoder sees (spec §1 "Grouping"). This is the order of the golden tensors.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use crate::rng::splitmix64;
use crate::{Error, Point, PointCloud, Result};

/// The paper's voxel size (m).
pub const DEFAULT_VOXEL: f64 = 0.3;

const AXIS_BITS: u32 = 21;

/// Identity hasher for keys that are already well mixed.
#[derive(Default)]
struct KeyHasher(u64);
impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, _: &[u8]) {
        unreachable!("KeyHasher only hashes u64 keys")
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = k;
    }
}

/// Downsamples to one point per occupied voxel of edge `voxel` metres. Non-finite points must have been
/// dropped (the readers do); an empty cloud gives an empty cloud. `voxel` is in metres, f64 as Open3D
/// takes it.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f64) -> Result<PointCloud> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(Error::Invalid(format!("voxel size must be a positive number, got {voxel}")));
    }
    let Some(b) = cloud.bounds() else {
        return Ok(PointCloud::default());
    };
    if b.min.iter().chain(&b.max).any(|v| !v.is_finite()) {
        return Err(Error::Invalid("voxel_downsample: cloud has non-finite points".into()));
    }
    // f64 as Open3D takes it: 0.3 must not pass through f32 (0.30000001), or boundary points move.
    let s = voxel;
    let vmin: [f64; 3] = std::array::from_fn(|a| f64::from(b.min[a]) - s * 0.5);
    let extent = (0..3).map(|a| ((f64::from(b.max[a]) - vmin[a]) / s).floor()).fold(0.0f64, f64::max);
    if extent >= f64::from(1u32 << AXIS_BITS) {
        return Err(Error::Invalid(format!(
            "voxel_downsample: cloud spans {extent} voxels of {voxel} m on one axis (limit {})",
            1u32 << AXIS_BITS
        )));
    }
    // key → slot; sums in f64, in input order (Open3D's AddPoint order).
    let mut slots: HashMap<u64, u32, BuildHasherDefault<KeyHasher>> =
        HashMap::with_capacity_and_hasher(cloud.len() / 4 + 16, Default::default());
    let mut keys: Vec<u64> = Vec::new();
    let mut sums: Vec<[f64; 5]> = Vec::new();
    for p in &cloud.points {
        let ix = ((f64::from(p.x) - vmin[0]) / s).floor() as u64;
        let iy = ((f64::from(p.y) - vmin[1]) / s).floor() as u64;
        let iz = ((f64::from(p.z) - vmin[2]) / s).floor() as u64;
        let key = (ix << (2 * AXIS_BITS)) | (iy << AXIS_BITS) | iz;
        let slot = *slots.entry(splitmix64(key)).or_insert_with(|| {
            keys.push(key);
            sums.push([0.0; 5]);
            (sums.len() - 1) as u32
        }) as usize;
        let a = &mut sums[slot];
        a[0] += f64::from(p.x);
        a[1] += f64::from(p.y);
        a[2] += f64::from(p.z);
        a[3] += f64::from(p.intensity);
        a[4] += 1.0;
    }
    let mut order: Vec<(u64, u32)> = keys.iter().enumerate().map(|(i, &k)| (splitmix64(k), i as u32)).collect();
    order.sort_unstable();
    let points = order
        .iter()
        .map(|&(_, i)| {
            let a = &sums[i as usize];
            Point::new((a[0] / a[4]) as f32, (a[1] / a[4]) as f32, (a[2] / a[4]) as f32, (a[3] / a[4]) as f32)
        })
        .collect();
    Ok(PointCloud::new(points))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_per_voxel() {
        let c = PointCloud::new(vec![
            Point::new(0.0, 0.0, 0.0, 1.0),
            Point::new(0.1, 0.1, 0.1, 0.0),
            Point::new(1.0, 0.0, 0.0, 0.5),
        ]);
        let v = voxel_downsample(&c, 0.3).expect("voxelise");
        assert_eq!(v.len(), 2);
        let mut pts = v.points.clone();
        pts.sort_by(|a, b| a.x.total_cmp(&b.x));
        assert_eq!(pts[0], Point::new(0.05, 0.05, 0.05, 0.5));
        assert_eq!(pts[1], Point::new(1.0, 0.0, 0.0, 0.5));
    }

    #[test]
    fn empty_and_bad_sizes() {
        assert!(voxel_downsample(&PointCloud::default(), 0.3).expect("empty").is_empty());
        let c = PointCloud::new(vec![Point::default()]);
        assert!(voxel_downsample(&c, 0.0).is_err());
        assert!(voxel_downsample(&c, f64::NAN).is_err());
        let far = PointCloud::new(vec![Point::default(), Point::new(1e6, 0.0, 0.0, 0.0)]);
        assert!(voxel_downsample(&far, 0.1).is_err());
    }

    #[test]
    fn order_is_independent_of_input_order() {
        let pts: Vec<Point> = (0..2000)
            .map(|i| Point::new((i % 37) as f32 * 0.31, (i % 91) as f32 * 0.17, (i % 13) as f32 * 0.5, 0.0))
            .collect();
        let mut rev = pts.clone();
        rev.reverse();
        let a = voxel_downsample(&PointCloud::new(pts), 0.3).expect("a");
        let b = voxel_downsample(&PointCloud::new(rev), 0.3).expect("b");
        assert_eq!(a.len(), b.len());
        for (p, q) in a.points.iter().zip(&b.points) {
            assert!((p.x - q.x).abs() < 1e-5 && (p.y - q.y).abs() < 1e-5 && (p.z - q.z).abs() < 1e-5);
        }
    }
}
