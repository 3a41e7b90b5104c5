//! Voxel downsampling to voxel means (semantics §4, Open3D 0.13 `voxel_down_sample`).
//!
//! Voxel index `floor((p − (min − s/2)) / s)` in f64; each voxel's mean is the f64 sum in input order
//! divided by the count, cast to f32; intensity is averaged the same way. The output order is a fixed
//! pseudo-random spatial order, ascending `splitmix64((ix << 42) | (iy << 21) | iz)`: the ball query
//! takes the *first* k points in array order, so a sorted (spatially biased) order would change what the
//! encoder sees (semantics §1 "Grouping"). This is the order of the golden tensors.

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
/// dropped (the readers do; one left is an error naming its index); an empty cloud gives an empty
/// cloud. `voxel` is in metres, f64 as Open3D takes it.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f64) -> Result<PointCloud> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(Error::Invalid(format!("voxel size must be a positive number, got {voxel}")));
    }
    if cloud.is_empty() {
        return Ok(PointCloud::default());
    }
    let Some((lo, hi)) = finite_bounds(&cloud.points) else {
        let i = cloud.points.iter().position(|p| !p.is_finite()).unwrap_or(0);
        return Err(Error::Invalid(format!("voxel_downsample: point {i} is not finite")));
    };
    // f64 as Open3D takes it: 0.3 must not pass through f32 (0.30000001), or boundary points move.
    let s = voxel;
    let vmin: [f64; 3] = std::array::from_fn(|a| f64::from(lo[a]) - s * 0.5);
    let extent = (0..3).map(|a| ((f64::from(hi[a]) - vmin[a]) / s).floor()).fold(0.0f64, f64::max);
    if extent >= f64::from(1u32 << AXIS_BITS) {
        return Err(Error::Invalid(format!(
            "voxel_downsample: cloud spans {extent} voxels of {voxel} m on one axis (limit {})",
            1u32 << AXIS_BITS
        )));
    }
    let mut keys = vec![0u64; cloud.len()];
    voxel_keys(&cloud.points, vmin, s, &mut keys);
    // key → slot; sums in f64, in input order (Open3D's AddPoint order). A scan visits a voxel in runs
    // of consecutive points, so the last slot is tried before the table.
    let mut slots: HashMap<u64, u32, BuildHasherDefault<KeyHasher>> =
        HashMap::with_capacity_and_hasher(cloud.len() / 4 + 16, Default::default());
    let mut hashes: Vec<u64> = Vec::new();
    let mut sums: Vec<[f64; 5]> = Vec::new();
    let mut last = (u64::MAX, 0usize);
    for (p, &key) in cloud.points.iter().zip(&keys) {
        let slot = if key == last.0 {
            last.1
        } else {
            let h = splitmix64(key);
            let slot = *slots.entry(h).or_insert_with(|| {
                hashes.push(h);
                sums.push([0.0; 5]);
                (sums.len() - 1) as u32
            }) as usize;
            last = (key, slot);
            slot
        };
        let a = &mut sums[slot];
        a[0] += f64::from(p.x);
        a[1] += f64::from(p.y);
        a[2] += f64::from(p.z);
        a[3] += f64::from(p.intensity);
        a[4] += 1.0;
    }
    let points = sorted_by_hash(&hashes)
        .into_iter()
        .map(|i| {
            let a = &sums[i as usize];
            Point::new((a[0] / a[4]) as f32, (a[1] / a[4]) as f32, (a[2] / a[4]) as f32, (a[3] / a[4]) as f32)
        })
        .collect();
    Ok(PointCloud::new(points))
}

fastreg_simd::dispatch! {
    /// Per-axis minimum and maximum of the coordinates (of a non-empty cloud); `None` if any
    /// coordinate or intensity is not finite. Branch-free, so it vectorises (`f32::min`'s NaN rule does not).
    fn finite_bounds / finite_bounds_at <S>(_s, points: &[Point]) -> Option<([f32; 3], [f32; 3])> {
        // lanes x y z i x y z i …: 16 points per step in independent accumulators, so the loop is
        // neither NaN-rule nor latency bound
        const W: usize = 64;
        let flat: &[f32] = bytemuck::cast_slice(points);
        let (mut lo, mut hi, mut bad) = ([f32::INFINITY; W], [f32::NEG_INFINITY; W], [0u32; W]);
        let mut step = |chunk: &[f32]| {
            for (l, &v) in chunk.iter().enumerate() {
                lo[l] = if v < lo[l] { v } else { lo[l] };
                hi[l] = if v > hi[l] { v } else { hi[l] };
                // exponent all ones: NaN or infinite
                bad[l] |= u32::from(v.to_bits() & 0x7f80_0000 == 0x7f80_0000);
            }
        };
        let chunks = flat.chunks_exact(W);
        let rest = chunks.remainder();
        chunks.for_each(&mut step);
        step(rest);
        let (mut l3, mut h3) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for l in 0..W {
            if l % 4 < 3 {
                l3[l % 4] = l3[l % 4].min(lo[l]);
                h3[l % 4] = h3[l % 4].max(hi[l]);
            }
        }
        bad.iter().all(|&b| b == 0).then_some((l3, h3))
    }
}

fastreg_simd::dispatch! {
    /// `key = ix << 42 | iy << 21 | iz` with `i = floor((p − vmin) / s)` in f64. `p − vmin ≥ s/2 > 0`,
    /// so the truncating cast is the floor (`floor` itself is a libm call on the baseline x86-64
    /// target), and i < 2²¹ (checked by the caller), so the cast through i32 is exact. A
    /// compiler-vectorised body (f64 lanes, which the `Simd` layer does not carry), compiled per level.
    fn voxel_keys / voxel_keys_at <S>(_s, points: &[Point], vmin: [f64; 3], s: f64, keys: &mut [u64]) {
        for (k, p) in keys.iter_mut().zip(points) {
            let q = [p.x, p.y, p.z];
            *k = voxel_key(std::array::from_fn(|a| ((f64::from(q[a]) - vmin[a]) / s) as i32 as u64));
        }
    }
}

#[inline(always)]
fn voxel_key(q: [u64; 3]) -> u64 {
    (q[0] << (2 * AXIS_BITS)) | (q[1] << AXIS_BITS) | q[2]
}

/// Indices of `hashes` (distinct) in ascending order: a counting sort on the top bits (the hashes are
/// uniform, so buckets hold about one entry), then each bucket sorted on its own.
fn sorted_by_hash(hashes: &[u64]) -> Vec<u32> {
    let n = hashes.len();
    let bits = (usize::BITS - n.leading_zeros()).clamp(1, 24);
    let shift = 64 - bits;
    let mut start = vec![0u32; (1usize << bits) + 1];
    for &h in hashes {
        start[(h >> shift) as usize + 1] += 1;
    }
    for b in 1..start.len() {
        start[b] += start[b - 1];
    }
    let mut next = start.clone();
    let mut out = vec![(0u64, 0u32); n];
    for (i, &h) in hashes.iter().enumerate() {
        let b = (h >> shift) as usize;
        out[next[b] as usize] = (h, i as u32);
        next[b] += 1;
    }
    for w in start.windows(2) {
        let bucket = &mut out[w[0] as usize..w[1] as usize];
        if bucket.len() > 1 {
            bucket.sort_unstable();
        }
    }
    out.into_iter().map(|(_, i)| i).collect()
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

    /// The definition written out plainly (floor, a map, a full sort) against the fast path, bit for bit,
    /// on scan-like runs, shuffled points and points on voxel boundaries.
    #[test]
    fn equals_the_plain_definition() {
        fn plain(c: &PointCloud, s: f64) -> Vec<Point> {
            let b = c.bounds().expect("bounds");
            let vmin: [f64; 3] = std::array::from_fn(|a| f64::from(b.min[a]) - s * 0.5);
            let mut m: std::collections::BTreeMap<u64, (u64, [f64; 5])> = Default::default();
            for p in &c.points {
                let i: [u64; 3] =
                    std::array::from_fn(|a| ((f64::from([p.x, p.y, p.z][a]) - vmin[a]) / s).floor() as u64);
                let key = (i[0] << 42) | (i[1] << 21) | i[2];
                let e = m.entry(splitmix64(key)).or_insert((key, [0.0; 5]));
                for (acc, v) in e.1.iter_mut().zip([p.x, p.y, p.z, p.intensity, 1.0]) {
                    *acc += f64::from(v);
                }
            }
            m.values()
                .map(|(_, a)| {
                    Point::new((a[0] / a[4]) as f32, (a[1] / a[4]) as f32, (a[2] / a[4]) as f32, (a[3] / a[4]) as f32)
                })
                .collect()
        }
        let mut rng = crate::rng::SplitMix::new(7);
        let mut pts: Vec<Point> = (0..20_000)
            .map(|i| {
                let t = i as f32 * 0.002;
                Point::new(20.0 * t.cos(), 20.0 * t.sin(), rng.unit() as f32 * 2.0 - 1.0, rng.unit() as f32)
            })
            .collect();
        pts.extend((0..300).map(|i| Point::new((i % 10) as f32 * 0.3, (i / 10) as f32 * 0.15, 0.0, 0.0)));
        for cloud in [pts.clone(), {
            let mut p = pts.clone();
            for i in (1..p.len()).rev() {
                p.swap(i, rng.below(i + 1));
            }
            p
        }] {
            let c = PointCloud::new(cloud);
            let got = voxel_downsample(&c, 0.3).expect("voxelise");
            assert_eq!(got.points, plain(&c, 0.3));
        }
    }

    #[test]
    fn keys_at_every_level_equal_the_definition() {
        let mut rng = crate::rng::SplitMix::new(3);
        for n in [0usize, 1, 2, 7, 1001] {
            let pts: Vec<Point> = (0..n)
                .map(|_| {
                    let v = [0, 1, 2].map(|_| (rng.unit() * 90.0 - 45.0) as f32);
                    // some points exactly on voxel boundaries
                    let v = if rng.below(4) == 0 { v.map(|x| (x / 0.3).round() * 0.3) } else { v };
                    Point::new(v[0], v[1], v[2], rng.unit() as f32)
                })
                .collect();
            let vmin = [-45.15, -45.15, -45.15];
            let want: Vec<u64> = pts
                .iter()
                .map(|p| voxel_key([p.x, p.y, p.z].map(|v| ((f64::from(v) + 45.15) / 0.3).floor() as u64)))
                .collect();
            for level in fastreg_simd::available() {
                let mut got = vec![1u64; n];
                voxel_keys_at(level, &pts, vmin, 0.3, &mut got);
                assert_eq!(got, want, "{level}: n = {n}");
            }
        }
    }

    #[test]
    fn hash_order_with_crowded_buckets() {
        // top bits shared by many entries: buckets far from the usual one entry each
        let hashes: Vec<u64> = (0..5000u64).map(|i| (i % 7) << 61 | splitmix64(i) >> 3).collect();
        let got: Vec<u64> = sorted_by_hash(&hashes).into_iter().map(|i| hashes[i as usize]).collect();
        let mut want = hashes.clone();
        want.sort_unstable();
        assert_eq!(got, want);
        assert!(sorted_by_hash(&[]).is_empty());
    }

    #[test]
    fn empty_and_bad_sizes() {
        assert!(voxel_downsample(&PointCloud::default(), 0.3).expect("empty").is_empty());
        let c = PointCloud::new(vec![Point::default()]);
        assert!(voxel_downsample(&c, 0.0).is_err());
        assert!(voxel_downsample(&c, f64::NAN).is_err());
        let far = PointCloud::new(vec![Point::default(), Point::new(1e6, 0.0, 0.0, 0.0)]);
        assert!(voxel_downsample(&far, 0.1).is_err());
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for axis in 0..4 {
                let mut v = [1.0f32; 4];
                v[axis] = bad;
                let c = PointCloud::new(vec![Point::default(), Point::default(), Point::new(v[0], v[1], v[2], v[3])]);
                let e = voxel_downsample(&c, 0.3).expect_err("non-finite").to_string();
                assert!(e.contains("point 2 is not finite"), "{e}");
            }
        }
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
