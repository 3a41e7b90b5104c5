//! CODD's lidar (semantics §9, CARLA `sensor.lidar.ray_cast`): 64 channels from −25° to +10°, 100 m range,
//! 50 000 rays per 360° sweep at 5 Hz, intensity `exp(−0.004 · range)`, no noise and no dropout by
//! default. Rays are cast against the static town (a BVH) and the moving objects (oriented boxes).

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use fastreg_registration::Point;
use fastreg_registration::rng::SplitMix;

use super::bvh::Bvh;
use super::mesh::{Label, V3, slab};

#[derive(Clone, Debug, PartialEq)]
pub struct LidarModel {
    pub channels: usize,
    pub lower_fov_deg: f64,
    pub upper_fov_deg: f64,
    pub range: f64,
    /// Rays per sweep (CARLA `points_per_second / rotation_frequency`); clouds hold at most this many.
    pub rays_per_sweep: usize,
    /// Per-point Gaussian range noise (m); 0 as in CODD.
    pub noise_std: f64,
    /// Fraction of returns dropped at random; 0 as in CODD.
    pub dropout: f64,
    pub attenuation: f64,
}

impl Default for LidarModel {
    fn default() -> Self {
        Self {
            channels: 64,
            lower_fov_deg: -25.0,
            upper_fov_deg: 10.0,
            range: 100.0,
            rays_per_sweep: 50_000,
            noise_std: 0.0,
            dropout: 0.0,
            attenuation: 0.004,
        }
    }
}

/// A moving object: an oriented box (yaw only), bottom centre `c`, half extents `h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub id: usize,
    pub c: V3,
    pub h: V3,
    pub yaw: f64,
    pub label: Label,
}

impl Obb {
    /// Ray-box slab test in the box frame.
    fn hit(&self, o: &V3, d: &V3, tmax: f64) -> Option<f64> {
        let (s, c) = self.yaw.sin_cos();
        let rel = o - self.c;
        let lo = V3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z - self.h.z);
        let ld = V3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z);
        let inv = V3::new(1.0 / ld.x, 1.0 / ld.y, 1.0 / ld.z);
        slab(&(-self.h), &self.h, &lo, &inv, 1e-6, tmax)
    }
}

impl LidarModel {
    pub fn elevation_deg(&self, channel: usize) -> f64 {
        if self.channels < 2 {
            return self.lower_fov_deg;
        }
        self.lower_fov_deg + (self.upper_fov_deg - self.lower_fov_deg) * channel as f64 / (self.channels - 1) as f64
    }

    /// One sweep from `world_from_lidar`; points in the lidar frame. Objects with `skip_id` (the ego
    /// vehicle) are not seen. Deterministic for a seed (noise and dropout only).
    pub fn scan(
        &self,
        world: &Bvh,
        movers: &[Obb],
        world_from_lidar: &Isometry3<f64>,
        skip_id: Option<usize>,
        seed: u64,
    ) -> Vec<Point> {
        let steps = self.rays_per_sweep / self.channels.max(1);
        let o = world_from_lidar.translation.vector;
        let near: Vec<Obb> = movers
            .iter()
            .filter(|m| Some(m.id) != skip_id && (m.c - o).norm() < self.range + m.h.norm())
            .copied()
            .collect();
        let rot = world_from_lidar.rotation;
        let lidar_from_world = world_from_lidar.inverse();
        (0..self.channels)
            .into_par_iter()
            .flat_map_iter(|ch| {
                let el = self.elevation_deg(ch).to_radians();
                let mut rng = SplitMix::for_index(seed, ch as u64);
                let mut out = Vec::with_capacity(steps);
                for k in 0..steps {
                    let az = std::f64::consts::TAU * k as f64 / steps as f64;
                    let dl = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                    let d = rot * dl;
                    let mut best = world.cast(&o, &d, self.range).map(|h| h.distance);
                    for m in &near {
                        if let Some(t) = m.hit(&o, &d, best.unwrap_or(self.range)) {
                            best = Some(t);
                        }
                    }
                    let Some(mut r) = best else { continue };
                    if self.dropout > 0.0 && rng.unit() < self.dropout {
                        continue;
                    }
                    if self.noise_std > 0.0 {
                        r += rng.normal() * self.noise_std;
                    }
                    let pw = o + d * r;
                    let pl = lidar_from_world * Point3::from(pw);
                    let i = (-self.attenuation * r).exp();
                    out.push(Point::new(pl.x as f32, pl.y as f32, pl.z as f32, i as f32));
                }
                out
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::mesh::Mesh;

    fn ground_and_wall() -> Bvh {
        let mut m = Mesh::default();
        m.add_box(V3::new(0.0, 0.0, -0.5), V3::new(200.0, 200.0, 0.5), 0.0, Label::Ground);
        m.add_box(V3::new(20.0, 0.0, 0.0), V3::new(0.2, 10.0, 5.0), 0.0, Label::Wall);
        Bvh::new(&m)
    }

    #[test]
    fn geometry_of_a_sweep() {
        let l = LidarModel::default();
        assert!((l.elevation_deg(0) + 25.0).abs() < 1e-12 && (l.elevation_deg(63) - 10.0).abs() < 1e-12);
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let pts = l.scan(&ground_and_wall(), &[], &pose, None, 0);
        assert!(pts.len() <= 50_000 && pts.len() > 20_000, "{}", pts.len());
        for p in &pts {
            let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
            assert!(r <= 100.0 + 1e-3);
            assert!((p.intensity - (-0.004 * r).exp()).abs() < 1e-5);
            let el = (p.z / r).asin().to_degrees();
            assert!((-25.01..=10.01).contains(&el), "elevation {el}");
        }
    }

    #[test]
    fn a_wall_hides_what_is_behind_it() {
        let l = LidarModel::default();
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let pts = l.scan(&ground_and_wall(), &[], &pose, None, 0);
        // behind the wall (x > 20.2, |y| < 8, below the wall's top as seen from the sensor): no points
        let behind = pts.iter().filter(|p| p.x > 20.3 && p.y.abs() < 8.0 && p.z < 0.5).count();
        assert_eq!(behind, 0);
        let on_wall = pts.iter().filter(|p| (p.x - 19.8).abs() < 0.05 && p.y.abs() < 10.0).count();
        assert!(on_wall > 100, "{on_wall}");
        // a moving box in front of the wall shadows it too, except for its own id when skipped
        let car = Obb { id: 7, c: V3::new(10.0, 0.0, 0.0), h: V3::new(2.0, 1.0, 0.8), yaw: 0.3, label: Label::Vehicle };
        let with = l.scan(&ground_and_wall(), &[car], &pose, None, 0);
        let skipped = l.scan(&ground_and_wall(), &[car], &pose, Some(7), 0);
        let near_car =
            |v: &Vec<Point>| v.iter().filter(|p| (p.x - 10.0).abs() < 2.5 && p.y.abs() < 2.5 && p.z > -1.9).count();
        assert!(near_car(&with) > 50);
        assert_eq!(near_car(&skipped), 0);
    }
}
