//! Augmentation for sensor traits (semantics §5, "Sensor traits"): what makes one lidar's cloud of
//! a scene differ from another's, applied to a raw cloud in its sensor frame. In order: a vertical
//! field-of-view crop, ring thinning, random dropout, range noise along each ray, and a mount-height
//! change (the cloud moves down by it; the caller moves the ground truth).

use fastreg_network::train::config::SensorAugment;
use fastreg_registration::rng::SplitMix;
use fastreg_registration::{Point, PointCloud};

/// Two elevations further apart than this (degrees) lie on different lasers. The simulated
/// sensors' lasers are at least 0.33° apart, and a simulated point's elevation is its laser's
/// exactly (range noise moves it along its ray).
pub const RING_GAP_DEG: f32 = 0.1;

fn elevation_deg(p: &Point) -> f32 {
    let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
    if r > 0.0 { (p.z / r).asin().to_degrees() } else { 0.0 }
}

/// Each point's ring, 0 at the lowest elevation, and the number of rings: points sorted by
/// elevation, a new ring at every gap wider than `gap_deg`.
pub fn rings_by_elevation(cloud: &PointCloud, gap_deg: f32) -> (Vec<u32>, usize) {
    let el: Vec<f32> = cloud.points.iter().map(elevation_deg).collect();
    let mut order: Vec<usize> = (0..el.len()).collect();
    order.sort_by(|&a, &b| el[a].total_cmp(&el[b]));
    let mut ring = vec![0u32; el.len()];
    let mut current = 0u32;
    for w in 0..order.len() {
        if w > 0 && el[order[w]] - el[order[w - 1]] > gap_deg {
            current += 1;
        }
        ring[order[w]] = current;
    }
    let count = if el.is_empty() { 0 } else { current as usize + 1 };
    (ring, count)
}

/// What one cloud went through (for tests and logs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Applied {
    /// Rings before, and the step of the rings kept (1: not thinned).
    pub rings: usize,
    pub ring_step: usize,
    /// The elevation window kept (degrees), when cropped.
    pub fov_deg: Option<(f32, f32)>,
    pub dropout: f64,
    pub noise_m: f64,
    /// How much higher the sensor now sits (m): the cloud moved down by it.
    pub mount_dz_m: f64,
}

/// `cloud` as a lidar with other traits would have seen the scene, drawn from `rng`.
pub fn sensor_traits(cloud: &PointCloud, aug: &SensorAugment, rng: &mut SplitMix) -> (PointCloud, Applied) {
    let mut applied = Applied { ring_step: 1, ..Default::default() };
    // draw every variable first, so that each trait's draw does not depend on the others' outcome
    let crop = rng.unit() < aug.fov_crop_p;
    let (cut, top_share) = (rng.unit() * aug.fov_crop_max, rng.unit());
    let thin = rng.unit() < aug.thin_p;
    let (pick_step, offset_u) = (rng.unit(), rng.unit());
    let dropout = rng.unit() * aug.dropout_max;
    let noise = rng.unit() * aug.noise_max_m;
    let dz = aug.mount_min_m + rng.unit() * (aug.mount_max_m - aug.mount_min_m);
    let mut pts: Vec<Point> = cloud.points.clone();
    if crop && cut > 0.0 && !pts.is_empty() {
        let el: Vec<f32> = pts.iter().map(elevation_deg).collect();
        let (lo, hi) = el.iter().fold((f32::MAX, f32::MIN), |(a, b), &e| (a.min(e), b.max(e)));
        let span = f64::from(hi - lo) * cut;
        let (new_lo, new_hi) = (lo + (span * (1.0 - top_share)) as f32, hi - (span * top_share) as f32);
        pts = pts.into_iter().zip(el).filter(|(_, e)| (new_lo..=new_hi).contains(e)).map(|(p, _)| p).collect();
        applied.fov_deg = Some((new_lo, new_hi));
    }
    if thin && !pts.is_empty() {
        let c = PointCloud::new(pts);
        let (ring, count) = rings_by_elevation(&c, RING_GAP_DEG);
        applied.rings = count;
        let steps: Vec<usize> = [2usize, 4].into_iter().filter(|s| count / s >= aug.min_rings).collect();
        pts = c.points;
        if !steps.is_empty() {
            let step = steps[((pick_step * steps.len() as f64) as usize).min(steps.len() - 1)];
            let offset = ((offset_u * step as f64) as u32).min(step as u32 - 1);
            pts = pts.into_iter().zip(ring).filter(|(_, r)| r % step as u32 == offset).map(|(p, _)| p).collect();
            applied.ring_step = step;
        }
    }
    if dropout > 0.0 {
        pts.retain(|_| rng.unit() >= dropout);
        applied.dropout = dropout;
    }
    if noise > 0.0 {
        for p in &mut pts {
            let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
            if r > 0.0 {
                let s = 1.0 + (noise * rng.normal()) as f32 / r;
                (p.x, p.y, p.z) = (p.x * s, p.y * s, p.z * s);
            }
        }
        applied.noise_m = noise;
    }
    if dz != 0.0 {
        pts.iter_mut().for_each(|p| p.z -= dz as f32);
        applied.mount_dz_m = dz;
    }
    (PointCloud::new(pts), applied)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sweep of `rings` lasers evenly from −24° to +8°, 360 points each at 20 m.
    fn sweep(rings: usize) -> PointCloud {
        let mut pts = Vec::new();
        for l in 0..rings {
            let el = (-24.0 + 32.0 * l as f32 / (rings - 1) as f32).to_radians();
            for a in 0..360 {
                let az = (a as f32).to_radians();
                let r = 20.0;
                pts.push(Point::new(r * el.cos() * az.cos(), r * el.cos() * az.sin(), r * el.sin(), 0.5));
            }
        }
        PointCloud::new(pts)
    }

    #[test]
    fn rings_are_found_by_elevation() {
        for n in [16, 32, 64, 128] {
            let (ring, count) = rings_by_elevation(&sweep(n), RING_GAP_DEG);
            assert_eq!(count, n);
            assert_eq!(ring[0], 0);
            assert_eq!(ring[ring.len() - 1], n as u32 - 1);
        }
        assert_eq!(rings_by_elevation(&PointCloud::default(), RING_GAP_DEG).1, 0);
    }

    #[test]
    fn thinning_keeps_every_second_or_fourth_ring_and_never_fewer_than_the_floor() {
        let aug = SensorAugment { thin_p: 1.0, ..Default::default() };
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..40 {
            let mut r = SplitMix::new(seed);
            let (c, a) = sensor_traits(&sweep(64), &aug, &mut r);
            assert_eq!(a.rings, 64);
            let (_, kept) = rings_by_elevation(&c, RING_GAP_DEG);
            assert_eq!(kept * a.ring_step, 64, "step {}", a.ring_step);
            assert_eq!(c.len(), kept * 360);
            seen.insert(a.ring_step);
            // a 16-ring cloud is left as it is (min_rings 16)
            let (c16, a16) = sensor_traits(&sweep(16), &aug, &mut r);
            assert_eq!((c16.len(), a16.ring_step), (16 * 360, 1));
        }
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![2, 4]);
    }

    #[test]
    fn crop_dropout_noise_and_mount_do_what_they_say() {
        let c = sweep(64);
        let mut r = SplitMix::new(7);
        let aug = SensorAugment { fov_crop_p: 1.0, fov_crop_max: 0.5, ..Default::default() };
        let (out, a) = sensor_traits(&c, &aug, &mut r);
        let (lo, hi) = a.fov_deg.expect("cropped");
        assert!(hi - lo >= 32.0 * 0.5 - 1e-3 && hi - lo <= 32.0, "{lo}..{hi}");
        assert!(out.points.iter().all(|p| (lo - 1e-3..=hi + 1e-3).contains(&elevation_deg(p))));
        let aug = SensorAugment { dropout_max: 0.6, ..Default::default() };
        let (out, a) = sensor_traits(&c, &aug, &mut r);
        let kept = out.len() as f64 / c.len() as f64;
        assert!((kept - (1.0 - a.dropout)).abs() < 0.03, "kept {kept}, dropout {}", a.dropout);
        let aug = SensorAugment { noise_max_m: 0.1, ..Default::default() };
        let (out, a) = sensor_traits(&c, &aug, &mut r);
        let ranges: Vec<f32> = out.points.iter().map(|p| (p.x * p.x + p.y * p.y + p.z * p.z).sqrt() - 20.0).collect();
        let sd = (ranges.iter().map(|d| d * d).sum::<f32>() / ranges.len() as f32).sqrt();
        assert!((f64::from(sd) - a.noise_m).abs() < 0.1 * a.noise_m + 1e-3, "σ {sd} against {}", a.noise_m);
        // the ring structure survives range noise: elevations are kept
        assert_eq!(rings_by_elevation(&out, RING_GAP_DEG).1, 64);
        let aug = SensorAugment { mount_min_m: 2.0, mount_max_m: 4.0, ..Default::default() };
        let (out, a) = sensor_traits(&c, &aug, &mut r);
        assert!((2.0..=4.0).contains(&a.mount_dz_m));
        assert!((out.points[0].z - (c.points[0].z - a.mount_dz_m as f32)).abs() < 1e-5);
        // off: the cloud is unchanged
        let (same, _) = sensor_traits(&c, &SensorAugment::default(), &mut r);
        assert_eq!(same, c);
    }
}
