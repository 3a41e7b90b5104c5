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
    /// Per-laser elevations (degrees, one per channel, bottom to top) for a sensor whose table is
    /// published; `None`: `channels` spread evenly from `lower_fov_deg` to `upper_fov_deg` (CARLA's
    /// ray-cast lidar, CODD).
    pub elevations_deg: Option<Vec<f64>>,
    /// The sensor's height above the vehicle's ground point (m): a car roof 1.7–2.0, a roadside
    /// pole 4–6; `None`: CODD's mount on the roof, by the vehicle's size.
    pub mount_height_m: Option<f64>,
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
            elevations_deg: None,
            mount_height_m: None,
        }
    }
}

/// Lidars named after real sensors: channel count and vertical angles (the per-laser table where
/// the datasheet gives one), range, rate and points per sweep (points per second / rate), range
/// noise (the datasheet's accuracy as one σ); intensity falls off with range as in CODD.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Sensor {
    /// Velodyne VLP-16: 16 lasers, −15° to +15° in 2° steps, 100 m, 300 000 points/s at 10 Hz.
    Vlp16,
    /// Velodyne HDL-32E: 32 lasers, −30.67° to +10.67° in 1.33° steps, 100 m, 695 000 points/s.
    Hdl32e,
    /// Velodyne HDL-64E (KITTI): 64 lasers in two blocks, +2° to −8.33° (32 lasers, about 1/3°
    /// apart) and −8.83° to −24.9° (32, about 1/2° apart), 120 m, 1.3 M points/s.
    Hdl64e,
    /// CODD's 64-beam CARLA lidar: −25° to +10° evenly, 100 m, 50 000 rays per sweep at 5 Hz.
    Codd64,
    /// An Ouster OS1-128-like unit: 128 channels evenly over ±22.5°, 120 m, 2048 × 128 per sweep
    /// at 10 Hz.
    Os1_128,
}

impl Sensor {
    pub const ALL: [Sensor; 5] = [Sensor::Vlp16, Sensor::Hdl32e, Sensor::Hdl64e, Sensor::Codd64, Sensor::Os1_128];

    pub fn name(self) -> &'static str {
        match self {
            Sensor::Vlp16 => "vlp16",
            Sensor::Hdl32e => "hdl32e",
            Sensor::Hdl64e => "hdl64e",
            Sensor::Codd64 => "codd64",
            Sensor::Os1_128 => "os1-128",
        }
    }

    /// Rotation rate (Hz).
    pub fn rate_hz(self) -> f64 {
        match self {
            Sensor::Codd64 => 5.0,
            _ => 10.0,
        }
    }

    /// The sensor as a ray-cast model.
    pub fn model(self) -> LidarModel {
        let even = |n: usize, lo: f64, hi: f64| -> Vec<f64> {
            (0..n).map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64).collect()
        };
        let of = |channels: usize, lo: f64, hi: f64, range: f64, rays: usize, noise: f64, table: Option<Vec<f64>>| {
            LidarModel {
                channels,
                lower_fov_deg: lo,
                upper_fov_deg: hi,
                range,
                rays_per_sweep: rays,
                noise_std: noise,
                elevations_deg: table,
                ..LidarModel::default()
            }
        };
        match self {
            Sensor::Vlp16 => of(16, -15.0, 15.0, 100.0, 30_000, 0.03, None),
            Sensor::Hdl32e => of(32, -30.67, 10.67, 100.0, 69_500, 0.02, None),
            Sensor::Hdl64e => {
                let mut t = even(32, -24.9, -8.83);
                t.extend(even(32, -8.33, 2.0));
                of(64, -24.9, 2.0, 120.0, 130_000, 0.02, Some(t))
            }
            Sensor::Codd64 => LidarModel::default(),
            Sensor::Os1_128 => of(128, -22.5, 22.5, 120.0, 262_144, 0.03, None),
        }
    }
}

/// Where a mixed fleet's lidars sit: on a car roof (1.7–2.0 m) or on a roadside pole (4–6 m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mounts {
    /// The share of vehicles whose lidar sits at pole height.
    pub pole_share: f64,
}

/// Each vehicle's lidar in a mixed fleet: a sensor drawn by weight and a mount height, per vehicle,
/// from the snippet's seed (so a snippet's assignment is fixed), with the fleet's noise and dropout.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorMix {
    pub sensors: Vec<(Sensor, f64)>,
    pub mounts: Mounts,
}

impl SensorMix {
    /// Every preset, equally likely; one lidar in five on a pole.
    pub fn all() -> Self {
        Self { sensors: Sensor::ALL.iter().map(|&s| (s, 1.0)).collect(), mounts: Mounts { pole_share: 0.2 } }
    }

    /// `mix` (every preset), one name (`vlp16`) or a weighted list (`vlp16:2,hdl64e:1`).
    pub fn parse(s: &str) -> Result<Self, String> {
        if s == "mix" {
            return Ok(Self::all());
        }
        let sensors = s
            .split(',')
            .map(|part| {
                let (name, w) = part.split_once(':').unwrap_or((part, "1"));
                let w = w.parse::<f64>().ok().filter(|w| w.is_finite() && *w > 0.0);
                let w = w.ok_or_else(|| format!("`{part}`: the weight must be a number > 0"))?;
                Ok((name.trim().parse::<Sensor>()?, w))
            })
            .collect::<Result<Vec<_>, String>>()?;
        if sensors.is_empty() {
            return Err("no sensor given".into());
        }
        Ok(Self { sensors, mounts: Mounts { pole_share: 0.2 } })
    }

    /// Vehicle `v`'s sensor and its model (mount height and the `base` model's noise and dropout).
    pub fn pick(&self, seed: u64, v: usize, base: &LidarModel) -> (Sensor, LidarModel) {
        let mut r = SplitMix::for_index(seed ^ 0x5e45_0a5e, v as u64);
        let total: f64 = self.sensors.iter().map(|s| s.1).sum();
        let mut x = r.unit() * total;
        let mut sensor = self.sensors[self.sensors.len() - 1].0;
        for &(s, w) in &self.sensors {
            if x < w {
                sensor = s;
                break;
            }
            x -= w;
        }
        let height = if r.unit() < self.mounts.pole_share { 4.0 + 2.0 * r.unit() } else { 1.7 + 0.3 * r.unit() };
        let mut m = sensor.model();
        m.mount_height_m = Some(height);
        if base.noise_std > 0.0 {
            m.noise_std = base.noise_std;
        }
        m.dropout = base.dropout;
        (sensor, m)
    }
}

impl std::fmt::Display for Sensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Sensor {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Sensor::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Sensor::ALL.iter().map(|x| x.name()).collect();
            format!("unknown sensor `{s}` (one of {})", names.join(", "))
        })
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
        if let Some(e) = self.elevations_deg.as_ref().and_then(|t| t.get(channel)) {
            return *e;
        }
        if self.channels < 2 {
            return self.lower_fov_deg;
        }
        self.lower_fov_deg + (self.upper_fov_deg - self.lower_fov_deg) * channel as f64 / (self.channels - 1) as f64
    }

    /// The laser that most likely fired a point of this sensor (in its frame): the one of nearest
    /// elevation.
    pub fn laser_of(&self, p: &Point) -> usize {
        let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
        let el = if r > 0.0 { f64::from((p.z / r).asin()).to_degrees() } else { 0.0 };
        (0..self.channels)
            .min_by(|&a, &b| (self.elevation_deg(a) - el).abs().total_cmp(&(self.elevation_deg(b) - el).abs()))
            .unwrap_or(0)
    }

    /// A cloud of this sensor as a sparser one of the same field of view would see it: the points
    /// of every `channels / rings`-th laser, lasers told apart by elevation (`rings` divides
    /// `channels`).
    pub fn thin_to_rings(
        &self,
        cloud: &fastreg_registration::PointCloud,
        rings: usize,
    ) -> Result<fastreg_registration::PointCloud, String> {
        if rings == 0 || rings > self.channels || !self.channels.is_multiple_of(rings) {
            return Err(format!("{rings} rings: must divide the sensor's {} lasers", self.channels));
        }
        let step = self.channels / rings;
        let kept = cloud.points.iter().filter(|p| self.laser_of(p).is_multiple_of(step)).copied().collect();
        Ok(fastreg_registration::PointCloud::new(kept))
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
    fn every_sensor_casts_its_own_rings() {
        for s in Sensor::ALL {
            let l = s.model();
            assert_eq!(s.name().parse::<Sensor>(), Ok(s));
            if let Some(t) = &l.elevations_deg {
                assert_eq!(t.len(), l.channels, "{s}");
                assert!(t.windows(2).all(|w| w[0] < w[1]), "{s}: the table goes bottom to top");
            }
            let (lo, hi) = (l.elevation_deg(0), l.elevation_deg(l.channels - 1));
            assert!((lo - l.lower_fov_deg).abs() < 1e-9 && (hi - l.upper_fov_deg).abs() < 1e-9, "{s}: {lo} {hi}");
            // on flat ground from 2 m, each downward laser is one ring: as many distinct elevations
            // among the returns as the sensor has lasers below the horizon (that reach the ground)
            let pose = Isometry3::translation(0.0, 0.0, 2.0);
            let pts = l.scan(&ground_and_wall(), &[], &pose, None, 0);
            assert!(pts.len() <= l.rays_per_sweep, "{s}");
            let reach = (0..l.channels)
                .filter(|&c| {
                    let e = l.elevation_deg(c).to_radians();
                    e < -0.02 && 2.0 / -e.sin() < l.range * 0.95
                })
                .count();
            let mut rings: Vec<i64> = pts
                .iter()
                .filter(|p| p.z < -1.9 && p.x.hypot(p.y) < 15.0)
                .map(|p| {
                    let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
                    ((p.z / r).asin().to_degrees() * 20.0).round() as i64
                })
                .collect();
            rings.sort_unstable();
            rings.dedup_by(|a, b| (*a - *b).abs() <= 1);
            let near = (0..l.channels).filter(|&c| {
                let e = l.elevation_deg(c).to_radians();
                e < -0.02 && 2.0 / (-e).tan() < 15.0
            });
            assert!(reach > 0, "{s}");
            assert_eq!(rings.len(), near.count(), "{s}: rings on the ground within 15 m");
        }
        assert!("vlp-32".parse::<Sensor>().is_err_and(|e| e.contains("vlp16")));
    }

    #[test]
    fn a_mix_assigns_each_vehicle_a_sensor_and_a_mount_by_weight() {
        let mix = SensorMix::parse("vlp16:3,os1-128:1").expect("parses");
        let base = LidarModel { dropout: 0.1, ..LidarModel::default() };
        let picks: Vec<(Sensor, LidarModel)> = (0..400).map(|v| mix.pick(7, v, &base)).collect();
        let vlp = picks.iter().filter(|p| p.0 == Sensor::Vlp16).count();
        assert!((260..=340).contains(&vlp), "{vlp} of 400 VLP-16s at weight 3:1");
        assert!(picks.iter().all(|p| matches!(p.0, Sensor::Vlp16 | Sensor::Os1_128)));
        let poles = picks.iter().filter(|p| p.1.mount_height_m.is_some_and(|h| (4.0..=6.0).contains(&h))).count();
        let roofs = picks.iter().filter(|p| p.1.mount_height_m.is_some_and(|h| (1.7..=2.0).contains(&h))).count();
        assert_eq!(poles + roofs, 400);
        assert!((50..=110).contains(&poles), "{poles} poles of 400");
        assert!(picks.iter().all(|p| p.1.dropout == 0.1 && p.1.noise_std > 0.0));
        // fixed by the seed and the vehicle
        assert_eq!(mix.pick(7, 3, &base), picks[3]);
        assert_eq!(SensorMix::parse("mix").expect("mix").sensors.len(), Sensor::ALL.len());
        for bad in ["", "vlp16:0", "vlp16:x", "hdl99"] {
            assert!(SensorMix::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn thinning_keeps_every_other_ring() {
        let l = Sensor::Hdl64e.model();
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let pts = fastreg_registration::PointCloud::new(l.scan(&ground_and_wall(), &[], &pose, None, 0));
        let lasers = |c: &fastreg_registration::PointCloud| {
            let mut v: Vec<usize> = c.points.iter().map(|p| l.laser_of(p)).collect();
            v.sort_unstable();
            v.dedup();
            v
        };
        let all = lasers(&pts);
        let half = l.thin_to_rings(&pts, 32).expect("32 rings");
        let quarter = l.thin_to_rings(&pts, 16).expect("16 rings");
        assert!(lasers(&half).iter().all(|k| k % 2 == 0) && lasers(&quarter).iter().all(|k| k % 4 == 0));
        assert_eq!(lasers(&half).len(), all.iter().filter(|k| *k % 2 == 0).count());
        assert!(quarter.len() < half.len() && half.len() < pts.len());
        assert!(l.thin_to_rings(&pts, 48).is_err() && l.thin_to_rings(&pts, 0).is_err());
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
