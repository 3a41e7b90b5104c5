//! Snippets as CODD makes them (semantics §9): 125 frames at 5 Hz; Binomial(20, 0.444) + 1 vehicles spawned
//! on lanes within 50 m of one random waypoint, driving along the roads; Binomial(8, 0.5) + 1
//! pedestrians on the sidewalks; every vehicle carries CODD's lidar at CODD's mount height.

use std::borrow::Borrow;

use nalgebra::Isometry3;

use fastreg_registration::rng::SplitMix;

use super::bvh::Bvh;
use super::lidar::{LidarModel, Obb, Sensor, SensorMix};
use super::mesh::{Label, V3};
use super::town::Town;
use crate::codd::{Snippet, get_transform};

#[derive(Clone, Debug, PartialEq)]
pub struct SnippetConfig {
    pub frames: usize,
    /// Frame rate (Hz); CODD: 5.
    pub fps: f64,
    /// Vehicle count; `None` draws Binomial(20, 0.444) + 1.
    pub vehicles: Option<usize>,
    /// Pedestrian count; `None` draws Binomial(8, 0.5) + 1.
    pub pedestrians: Option<usize>,
    /// Spawn points lie within this distance of one random waypoint (m); CODD: range / 2 = 50.
    pub spawn_radius: f64,
    pub lidar: LidarModel,
    /// Each vehicle's own lidar, drawn from this mix (`lidar` then gives only noise and dropout);
    /// `None`: every vehicle carries `lidar` (CODD, the default data set).
    pub sensors: Option<SensorMix>,
    pub seed: u64,
    /// Frames whose sweeps are cast; `None` casts every frame (CODD). FastReg pairs only frames
    /// 0, 25, 50, 75, 100, so casting just those gives the same pairs ~25× faster; the other frames
    /// then hold empty clouds (poses and boxes are still recorded).
    pub scan_frames: Option<Vec<usize>>,
    /// Vehicles follow the road graph's polylines and would snap their heading at every node (70-90°
    /// within one frame at a junction), and their position with it: the lane's offset from the
    /// centre line turns with the road, so a vehicle jumps 3-11 m sideways between two frames at a
    /// turn or a U-turn (an acceleration of 2.5 g and more at 5 Hz). `Some(τ)` drives them through
    /// smoothly instead: each vehicle's heading and position are averaged over ±τ seconds of its
    /// trajectory (the drive is simulated τ longer at both ends), which leaves straight driving at
    /// constant speed as it is. `None` (the data sets, as generated so far) keeps the snap.
    pub turn_smoothing_s: Option<f64>,
}

impl Default for SnippetConfig {
    fn default() -> Self {
        Self {
            frames: 125,
            fps: 5.0,
            vehicles: None,
            pedestrians: None,
            spawn_radius: 50.0,
            lidar: LidarModel::default(),
            sensors: None,
            seed: 0,
            scan_frames: None,
            turn_smoothing_s: None,
        }
    }
}

/// Each vehicle's heading averaged over ±`w` frames of its trajectory (unwrapped, so a turn through
/// ±180° averages correctly), and its position over ±min(`w`, frames to either end).
fn smooth_turns(traj: &mut [Vec<(f64, f64, f64)>], w: usize) {
    let (n, m) = (traj.len(), traj.first().map_or(0, Vec::len));
    if w == 0 || n < 2 {
        return;
    }
    for i in 0..m {
        let mut y = Vec::with_capacity(n);
        for f in 0..n {
            let raw = traj[f][i].2;
            let prev: f64 = y.last().copied().unwrap_or(raw);
            let d = (raw - prev + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            y.push(prev + d);
        }
        // positions over a symmetric window: exact for motion at constant velocity
        let xy: Vec<(f64, f64)> = (0..n).map(|f| (traj[f][i].0, traj[f][i].1)).collect();
        for f in 0..n {
            let (a, b) = (f.saturating_sub(w), (f + w).min(n - 1));
            traj[f][i].2 = y[a..=b].iter().sum::<f64>() / (b - a + 1) as f64;
            let h = w.min(f).min(n - 1 - f);
            let k = (2 * h + 1) as f64;
            let window = &xy[f - h..=f + h];
            traj[f][i].0 = window.iter().map(|p| p.0).sum::<f64>() / k;
            traj[f][i].1 = window.iter().map(|p| p.1).sum::<f64>() / k;
        }
    }
}

fn binomial(r: &mut SplitMix, n: usize, p: f64) -> usize {
    (0..n).filter(|_| r.unit() < p).count()
}

/// An agent moving along the road graph.
#[derive(Clone, Debug)]
struct Agent {
    edge: usize,
    forward: bool,
    s: f64,
    speed: f64,
    half: V3,
    offset: f64,
}

struct Graph<'a> {
    town: &'a Town,
    adj: Vec<Vec<usize>>,
}

impl Graph<'_> {
    fn ends(&self, a: &Agent) -> ((f64, f64), (f64, f64)) {
        let (u, v) = self.town.edges[a.edge];
        let (pu, pv) = (self.town.nodes[u], self.town.nodes[v]);
        if a.forward { (pu, pv) } else { (pv, pu) }
    }
    fn len(&self, e: usize) -> f64 {
        let (u, v) = self.town.edges[e];
        let (a, b) = (self.town.nodes[u], self.town.nodes[v]);
        ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt()
    }
    /// (x, y, heading yaw) of an agent, offset to the right of the axis.
    fn place(&self, a: &Agent) -> (f64, f64, f64) {
        let (p, q) = self.ends(a);
        let l = self.len(a.edge).max(1e-9);
        let (ux, uy) = ((q.0 - p.0) / l, (q.1 - p.1) / l);
        (p.0 + ux * a.s + uy * a.offset, p.1 + uy * a.s - ux * a.offset, uy.atan2(ux))
    }
    fn advance(&self, a: &mut Agent, dist: f64, r: &mut SplitMix) {
        a.s += dist;
        while a.s > self.len(a.edge) {
            a.s -= self.len(a.edge);
            let (u, v) = self.town.edges[a.edge];
            let node = if a.forward { v } else { u };
            let options: Vec<usize> = self.adj[node].iter().copied().filter(|&e| e != a.edge).collect();
            let next = if options.is_empty() { a.edge } else { options[r.below(options.len())] };
            a.forward = self.town.edges[next].0 == node;
            a.edge = next;
        }
    }
}

/// Ground pose of an agent: origin on the terrain, pitch (nose up positive) and roll from the slope.
fn ground_pose(town: &Town, x: f64, y: f64, yaw: f64) -> [f64; 6] {
    let (s, c) = yaw.sin_cos();
    let z = town.height(x, y);
    let along = (town.height(x + c, y + s) - town.height(x - c, y - s)) / 2.0;
    let left = (town.height(x - s, y + c) - town.height(x + s, y - c)) / 2.0;
    [x, y, z, along.atan().to_degrees(), yaw.to_degrees(), (-left).atan().to_degrees()]
}

/// A planned drive: every agent's trajectory through the town, with each vehicle's sweep cast on
/// demand ([`Drive::sweep`]), so a long drive can be streamed frame by frame in bounded memory.
pub struct Drive<T: Borrow<Town> = Town> {
    town: T,
    bvh: Bvh,
    cfg: SnippetConfig,
    vehicles: Vec<Agent>,
    peds: Vec<Agent>,
    /// `[frame][vehicle]`: (x, y, heading yaw).
    vtraj: Vec<Vec<(f64, f64, f64)>>,
    ptraj: Vec<Vec<(f64, f64, f64)>>,
}

/// One vehicle's sweep of one frame.
#[derive(Clone, Debug)]
pub struct Sweep {
    /// Points in the lidar frame.
    pub points: Vec<fastreg_registration::Point>,
    /// The lidar's pose, CODD's `[x, y, z, pitch, yaw, roll]` (degrees).
    pub lidar_pose: [f32; 6],
    /// The vehicle's box: centre, yaw, pitch, size (CODD's `vehicle_bbox` row).
    pub bbox: [f32; 8],
}

impl<T: Borrow<Town>> std::fmt::Debug for Drive<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Drive").field("frames", &self.frames()).field("vehicles", &self.vehicles()).finish()
    }
}

impl<T: Borrow<Town>> Drive<T> {
    /// Plans `cfg.frames` frames of traffic in `town` (the random draws of [`simulate`]).
    pub fn plan(owner: T, cfg: &SnippetConfig) -> Self {
        let town: &Town = owner.borrow();
        let mut r = SplitMix::new(cfg.seed ^ 0x5111_u64);
        let mut adj = vec![Vec::new(); town.nodes.len()];
        for (e, &(u, v)) in town.edges.iter().enumerate() {
            adj[u].push(e);
            adj[v].push(e);
        }
        let g = Graph { town, adj };
        // Spawn points every 5 m on every lane, within the spawn radius of one random waypoint.
        let mut lanes = Vec::new();
        for e in 0..town.edges.len() {
            for forward in [true, false] {
                let mut s = 2.5;
                while s < g.len(e) - 2.5 {
                    lanes.push(Agent { edge: e, forward, s, speed: 0.0, half: V3::zeros(), offset: town.lane_offset });
                    s += 5.0;
                }
            }
        }
        let anchor = g.place(&lanes[r.below(lanes.len())]);
        let mut cands: Vec<Agent> = lanes
            .into_iter()
            .filter(|a| {
                let p = g.place(a);
                ((p.0 - anchor.0).powi(2) + (p.1 - anchor.1).powi(2)).sqrt() <= cfg.spawn_radius
            })
            .collect();
        let want = cfg.vehicles.unwrap_or_else(|| binomial(&mut r, 20, 0.444) + 1);
        let mut vehicles: Vec<Agent> = Vec::new();
        while vehicles.len() < want && !cands.is_empty() {
            let mut a = cands.swap_remove(r.below(cands.len()));
            let p = g.place(&a);
            // CODD spawns on waypoints 5 m apart: keep bodies from overlapping (same lane: 6 m bumper
            // room; other lanes, side by side, are fine).
            if vehicles.iter().any(|v| {
                let q = g.place(v);
                let (dx, dy) = (p.0 - q.0, p.1 - q.1);
                let d = (dx * dx + dy * dy).sqrt();
                let lateral = (-dx * q.2.sin() + dy * q.2.cos()).abs();
                d < 3.0 || (d < 6.0 && lateral < 2.5)
            }) {
                continue;
            }
            // car, SUV, van, truck (half extents)
            let kinds =
                [V3::new(2.2, 0.95, 0.75), V3::new(2.4, 1.0, 0.9), V3::new(2.6, 1.05, 1.1), V3::new(3.6, 1.25, 1.6)];
            a.half = kinds[[0, 0, 0, 1, 1, 2, 3][r.below(7)]];
            a.speed = town.speed.0 + r.unit() * (town.speed.1 - town.speed.0);
            vehicles.push(a);
        }
        let npeds = cfg.pedestrians.unwrap_or_else(|| binomial(&mut r, 8, 0.5) + 1);
        let mut peds: Vec<Agent> = (0..npeds)
            .map(|_| {
                let e = r.below(town.edges.len());
                Agent {
                    edge: e,
                    forward: r.unit() < 0.5,
                    s: r.unit() * g.len(e),
                    speed: 1.1 + r.unit() * 0.5,
                    half: V3::new(0.25, 0.25, 0.9),
                    offset: town.road_half + 1.5,
                }
            })
            .collect();
        let dt = 1.0 / cfg.fps;
        // smoothing averages ±w frames: the drive runs w frames longer at each end, so that every
        // kept frame has its whole window
        let w = cfg.turn_smoothing_s.map_or(0, |tau| (tau * cfg.fps).round() as usize);
        let mut vtraj: Vec<Vec<(f64, f64, f64)>> = Vec::with_capacity(cfg.frames + 2 * w);
        let mut ptraj: Vec<Vec<(f64, f64, f64)>> = Vec::with_capacity(cfg.frames + 2 * w);
        for _ in 0..cfg.frames + 2 * w {
            let vplace: Vec<(f64, f64, f64)> = vehicles.iter().map(|a| g.place(a)).collect();
            ptraj.push(peds.iter().map(|a| g.place(a)).collect());
            // Move: keep a gap to the vehicle ahead on the same lane, else drive at the desired speed.
            let steps: Vec<f64> = (0..vehicles.len())
                .map(|i| {
                    let (x, y, yaw) = vplace[i];
                    let (s, c) = yaw.sin_cos();
                    let gap = vplace
                        .iter()
                        .enumerate()
                        .filter(|&(j, _)| j != i)
                        .filter_map(|(_, q)| {
                            let (dx, dy) = (q.0 - x, q.1 - y);
                            let ahead = dx * c + dy * s;
                            let side = (-dx * s + dy * c).abs();
                            (ahead > 0.0 && side < 2.0).then_some(ahead)
                        })
                        .fold(f64::INFINITY, f64::min);
                    vehicles[i].speed * dt * ((gap - 6.0) / 10.0).clamp(0.0, 1.0)
                })
                .collect();
            vtraj.push(vplace);
            for (a, d) in vehicles.iter_mut().zip(steps) {
                g.advance(a, d, &mut r);
            }
            for a in &mut peds {
                let d = a.speed * dt;
                g.advance(a, d, &mut r);
            }
        }
        if w > 0 {
            smooth_turns(&mut vtraj, w);
            for t in [&mut vtraj, &mut ptraj] {
                t.drain(..w);
                t.truncate(cfg.frames);
            }
        }
        let bvh = Bvh::new(&town.mesh);
        Self { town: owner, bvh, cfg: cfg.clone(), vehicles, peds, vtraj, ptraj }
    }

    /// A digest of every vehicle's and pedestrian's trajectory (FNV-1a over the coordinates' bits):
    /// two drives with the same digest move alike, so a cache of cast sweeps can tell a drive
    /// planned by another version of the traffic from its own.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for p in self.vtraj.iter().chain(&self.ptraj).flatten() {
            for v in [p.0, p.1, p.2] {
                for b in v.to_bits().to_le_bytes() {
                    h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
                }
            }
        }
        h
    }

    pub fn frames(&self) -> usize {
        self.vtraj.len()
    }

    pub fn vehicles(&self) -> usize {
        self.vehicles.len()
    }

    /// Every vehicle and pedestrian of `frame` as a box the lidar sees.
    fn movers(&self, frame: usize) -> Vec<Obb> {
        let town = self.town.borrow();
        let mut movers: Vec<Obb> = self
            .vehicles
            .iter()
            .zip(&self.vtraj[frame])
            .enumerate()
            .map(|(i, (a, p))| Obb {
                id: i,
                c: V3::new(p.0, p.1, town.height(p.0, p.1)),
                h: a.half,
                yaw: p.2,
                label: Label::Vehicle,
            })
            .collect();
        for (k, (a, p)) in self.peds.iter().zip(&self.ptraj[frame]).enumerate() {
            let z = town.height(p.0, p.1);
            movers.push(Obb { id: 10_000 + k, c: V3::new(p.0, p.1, z), h: a.half, yaw: p.2, label: Label::Pedestrian });
        }
        movers
    }

    /// The pedestrians' boxes of `frame` (CODD's `pedestrian_bbox` rows).
    pub fn pedestrian_boxes(&self, frame: usize) -> Vec<[f32; 8]> {
        self.ptraj[frame]
            .iter()
            .map(|p| {
                let z = self.town.borrow().height(p.0, p.1);
                [p.0 as f32, p.1 as f32, z as f32, p.2.to_degrees() as f32, 0.0, 0.5, 0.5, 1.8]
            })
            .collect()
    }

    /// Vehicle `vehicle`'s sensor (`None`: the one model every vehicle carries).
    pub fn sensor(&self, vehicle: usize) -> Option<Sensor> {
        self.cfg.sensors.as_ref().map(|m| m.pick(self.cfg.seed, vehicle, &self.cfg.lidar).0)
    }

    /// Vehicle `vehicle`'s lidar.
    pub fn lidar(&self, vehicle: usize) -> std::borrow::Cow<'_, LidarModel> {
        match &self.cfg.sensors {
            Some(m) => std::borrow::Cow::Owned(m.pick(self.cfg.seed, vehicle, &self.cfg.lidar).1),
            None => std::borrow::Cow::Borrowed(&self.cfg.lidar),
        }
    }

    /// Vehicle `vehicle`'s sweep at `frame`; `cast: false` gives the pose and box with no points.
    pub fn sweep(&self, frame: usize, vehicle: usize, cast: bool) -> Sweep {
        let (a, p) = (&self.vehicles[vehicle], self.vtraj[frame][vehicle]);
        let gp = ground_pose(self.town.borrow(), p.0, p.1, p.2);
        let body = get_transform(&gp.map(|v| v as f32)).unwrap_or_else(|_| Isometry3::identity());
        let lidar = self.lidar(vehicle);
        // CODD mount: z = 2·ext.z + max(ext.x, ext.y)·tan 25° above the vehicle origin, unless the
        // lidar names its own height
        let mount = lidar.mount_height_m.unwrap_or(2.0 * a.half.z + a.half.x.max(a.half.y) * 25f64.to_radians().tan());
        let lp = body * nalgebra::Point3::new(0.0, 0.0, mount);
        let lidar_pose = [lp.x as f32, lp.y as f32, lp.z as f32, gp[3] as f32, gp[4] as f32, gp[5] as f32];
        let world_from_lidar = get_transform(&lidar_pose).unwrap_or_else(|_| Isometry3::identity());
        let seed = self.cfg.seed.wrapping_mul(1_000_003).wrapping_add((frame * 64 + vehicle) as u64);
        let points = if cast {
            lidar.scan(&self.bvh, &self.movers(frame), &world_from_lidar, Some(vehicle), seed)
        } else {
            Vec::new()
        };
        let bbox = [
            gp[0] as f32,
            gp[1] as f32,
            (gp[2] + a.half.z) as f32,
            gp[4] as f32,
            gp[3] as f32,
            (2.0 * a.half.x) as f32,
            (2.0 * a.half.y) as f32,
            (2.0 * a.half.z) as f32,
        ];
        Sweep { points, lidar_pose, bbox }
    }
}

/// Each vehicle's lidar of a mixed snippet as `(vehicle, sensor, mount height)`, the record
/// written beside the snippet (`*.sensors.tsv`) so that evaluation knows which sensor saw which
/// cloud; empty without a mix.
pub fn sensor_table(cfg: &SnippetConfig, vehicles: usize) -> Vec<(usize, Sensor, f64)> {
    let Some(mix) = &cfg.sensors else { return Vec::new() };
    (0..vehicles)
        .map(|v| {
            let (s, m) = mix.pick(cfg.seed, v, &cfg.lidar);
            (v, s, m.mount_height_m.unwrap_or(f64::NAN))
        })
        .collect()
}

/// The sensor table as text: a header line, then `vehicle<TAB>sensor<TAB>mount_m` per vehicle.
pub fn sensor_table_text(table: &[(usize, Sensor, f64)]) -> String {
    let mut s = String::from("vehicle\tsensor\tmount_m\n");
    for (v, sensor, h) in table {
        s.push_str(&format!("{v}\t{sensor}\t{h:.3}\n"));
    }
    s
}

/// Simulates one snippet in `town`: the whole [`Drive`], every frame's sweeps cast (or those of
/// `cfg.scan_frames`).
pub fn simulate(town: &Town, cfg: &SnippetConfig, progress: &(dyn Fn(usize) + Sync)) -> Snippet {
    let drive = Drive::plan(town, cfg);
    let mut snip = Snippet::default();
    for frame in 0..drive.frames() {
        let cast = cfg.scan_frames.as_ref().is_none_or(|f| f.contains(&frame));
        let sweeps: Vec<Sweep> = (0..drive.vehicles()).map(|i| drive.sweep(frame, i, cast)).collect();
        snip.lidar_pose.push(sweeps.iter().map(|s| s.lidar_pose).collect());
        snip.vehicle_bbox.push(sweeps.iter().map(|s| s.bbox).collect());
        snip.clouds.push(sweeps.into_iter().map(|s| s.points).collect());
        snip.pedestrian_bbox.push(drive.pedestrian_boxes(frame));
        progress(frame);
    }
    snip
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::lidar::Sensor;
    use crate::sim::{TOWN_HALF, map_style};

    /// A lidar that names its mount height sits that high above the vehicle's ground point, along
    /// the vehicle's up axis: on the same vehicle at the same instant, a 5 m mount is 3 m above a
    /// 2 m one.
    #[test]
    fn a_named_mount_height_places_the_lidar() {
        let town = Town::generate(map_style(21), 21, TOWN_HALF);
        let cfg = |h: f64| SnippetConfig {
            frames: 2,
            vehicles: Some(2),
            pedestrians: Some(0),
            lidar: LidarModel { mount_height_m: Some(h), ..Sensor::Vlp16.model() },
            ..Default::default()
        };
        let (roof, pole) = (Drive::plan(&town, &cfg(2.0)), Drive::plan(&town, &cfg(5.0)));
        assert_eq!(roof.sensor(0), None);
        for v in 0..2 {
            let (a, b) = (roof.sweep(1, v, false).lidar_pose, pole.sweep(1, v, false).lidar_pose);
            // 3 m apart along the vehicle's up axis (tilted on a slope), the same orientation
            let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
            assert!((d - 3.0).abs() < 1e-3 && b[2] - a[2] > 2.9, "vehicle {v}: {a:?} {b:?}");
            assert_eq!(a[3..], b[3..]);
        }
    }
}

#[cfg(test)]
mod mix_tests {
    use super::*;
    use crate::sim::lidar::Sensor;
    use crate::sim::{TOWN_HALF, map_style};

    /// In a mixed fleet each vehicle casts with its own sensor: a VLP-16's cloud holds at most its
    /// 30 000 rays and only its 16 elevations; the same drive without a mix is CODD's.
    #[test]
    fn each_vehicle_of_a_mixed_drive_casts_with_its_own_sensor() {
        let town = Town::generate(map_style(21), 21, TOWN_HALF);
        let cfg = SnippetConfig {
            frames: 1,
            vehicles: Some(3),
            pedestrians: Some(0),
            sensors: Some(SensorMix::parse("vlp16:1,hdl64e:1").expect("mix")),
            ..Default::default()
        };
        let d = Drive::plan(&town, &cfg);
        let plain = Drive::plan(&town, &SnippetConfig { sensors: None, ..cfg.clone() });
        for v in 0..3 {
            let s = d.sensor(v).expect("a sensor");
            let pts = d.sweep(0, v, true).points;
            let l = s.model();
            assert!(!pts.is_empty() && pts.len() <= l.rays_per_sweep, "{s}: {}", pts.len());
            if s == Sensor::Vlp16 {
                // every return lies within 0.1° of one of the 16 lasers
                for p in pts.iter().step_by(97) {
                    let r = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
                    let el = f64::from((p.z / r).asin()).to_degrees();
                    assert!((0..16).any(|c| (l.elevation_deg(c) - el).abs() < 0.1), "{el}");
                }
            }
            assert!(plain.sweep(0, v, true).points.len() <= 50_000);
        }
        let table = sensor_table(&cfg, 3);
        assert_eq!(
            table.iter().map(|t| Some(t.1)).collect::<Vec<_>>(),
            (0..3).map(|v| d.sensor(v)).collect::<Vec<_>>()
        );
        let text = sensor_table_text(&table);
        assert_eq!(text.lines().count(), 4);
        assert!(text.starts_with("vehicle\tsensor\tmount_m\n0\t"), "{text}");
        assert!(sensor_table(&SnippetConfig::default(), 3).is_empty());
    }
}
