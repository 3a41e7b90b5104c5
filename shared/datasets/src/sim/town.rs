//! Procedural towns: a road graph, terrain that is not flat, buildings of varied footprints and heights,
//! walls and fences, trees, poles and signs, parked vehicles — in eight styles. Deterministic per seed.

use fastreg_registration::rng::SplitMix;

use super::mesh::{Label, Mesh, Triangle, V3};

/// The eight town styles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TownStyle {
    DenseCentre,
    Suburb,
    RuralRoad,
    Highway,
    Industrial,
    OldTown,
    Campus,
    CommercialStrip,
}

impl TownStyle {
    pub const ALL: [TownStyle; 8] = [
        TownStyle::DenseCentre,
        TownStyle::Suburb,
        TownStyle::RuralRoad,
        TownStyle::Highway,
        TownStyle::Industrial,
        TownStyle::OldTown,
        TownStyle::Campus,
        TownStyle::CommercialStrip,
    ];
    pub fn name(self) -> &'static str {
        match self {
            TownStyle::DenseCentre => "dense-centre",
            TownStyle::Suburb => "suburb",
            TownStyle::RuralRoad => "rural-road",
            TownStyle::Highway => "highway",
            TownStyle::Industrial => "industrial",
            TownStyle::OldTown => "old-town",
            TownStyle::Campus => "campus",
            TownStyle::CommercialStrip => "commercial-strip",
        }
    }
}

/// Parameters of a style (lengths in metres).
#[derive(Clone, Debug)]
struct Style {
    block: f64,
    jitter: f64,
    road_half: f64,
    lane_offset: f64,
    setback: f64,
    footprint: (f64, f64),
    height: (f64, f64),
    fill: f64,
    trees_per_block: usize,
    pole_spacing: f64,
    fence_prob: f64,
    barrier: bool,
    terrain_amp: f64,
    terrain_wl: f64,
    winding: bool,
    parked_per_edge: usize,
    speed: (f64, f64),
}

fn style(s: TownStyle) -> Style {
    let base = Style {
        block: 70.0,
        jitter: 4.0,
        road_half: 5.0,
        lane_offset: 1.8,
        setback: 2.0,
        footprint: (8.0, 20.0),
        height: (6.0, 20.0),
        fill: 0.8,
        trees_per_block: 4,
        pole_spacing: 25.0,
        fence_prob: 0.2,
        barrier: false,
        terrain_amp: 0.6,
        terrain_wl: 120.0,
        winding: false,
        parked_per_edge: 2,
        speed: (6.0, 11.0),
    };
    match s {
        TownStyle::DenseCentre => Style {
            block: 60.0,
            footprint: (12.0, 28.0),
            height: (15.0, 60.0),
            fill: 0.95,
            setback: 1.0,
            trees_per_block: 2,
            fence_prob: 0.05,
            terrain_amp: 0.3,
            ..base
        },
        TownStyle::Suburb => Style {
            block: 80.0,
            footprint: (7.0, 12.0),
            height: (4.0, 8.0),
            fill: 0.7,
            setback: 6.0,
            trees_per_block: 12,
            fence_prob: 0.6,
            terrain_amp: 1.0,
            ..base
        },
        TownStyle::RuralRoad => Style {
            block: 120.0,
            jitter: 25.0,
            road_half: 3.8,
            lane_offset: 1.7,
            footprint: (6.0, 14.0),
            height: (3.0, 8.0),
            fill: 0.15,
            setback: 12.0,
            trees_per_block: 40,
            pole_spacing: 40.0,
            fence_prob: 0.4,
            terrain_amp: 3.0,
            terrain_wl: 90.0,
            winding: true,
            parked_per_edge: 0,
            speed: (8.0, 14.0),
            ..base
        },
        TownStyle::Highway => Style {
            block: 160.0,
            jitter: 2.0,
            road_half: 9.0,
            lane_offset: 5.3,
            setback: 20.0,
            footprint: (15.0, 40.0),
            height: (5.0, 15.0),
            fill: 0.2,
            trees_per_block: 15,
            pole_spacing: 35.0,
            fence_prob: 0.1,
            barrier: true,
            terrain_amp: 1.5,
            terrain_wl: 200.0,
            parked_per_edge: 0,
            speed: (18.0, 27.0),
            ..base
        },
        TownStyle::Industrial => Style {
            block: 110.0,
            footprint: (25.0, 60.0),
            height: (6.0, 14.0),
            fill: 0.7,
            setback: 8.0,
            trees_per_block: 2,
            fence_prob: 0.8,
            terrain_amp: 0.4,
            parked_per_edge: 3,
            ..base
        },
        TownStyle::OldTown => Style {
            block: 45.0,
            jitter: 8.0,
            road_half: 3.5,
            lane_offset: 1.6,
            footprint: (6.0, 14.0),
            height: (6.0, 16.0),
            fill: 0.95,
            setback: 0.5,
            trees_per_block: 1,
            pole_spacing: 18.0,
            fence_prob: 0.1,
            terrain_amp: 1.2,
            terrain_wl: 80.0,
            speed: (4.0, 8.0),
            ..base
        },
        TownStyle::Campus => Style {
            block: 100.0,
            footprint: (15.0, 35.0),
            height: (8.0, 25.0),
            fill: 0.35,
            setback: 15.0,
            trees_per_block: 25,
            fence_prob: 0.05,
            terrain_amp: 0.8,
            ..base
        },
        TownStyle::CommercialStrip => Style {
            block: 90.0,
            road_half: 7.0,
            lane_offset: 3.5,
            footprint: (20.0, 45.0),
            height: (5.0, 10.0),
            fill: 0.6,
            setback: 25.0,
            trees_per_block: 5,
            pole_spacing: 20.0,
            fence_prob: 0.1,
            terrain_amp: 0.5,
            parked_per_edge: 6,
            speed: (8.0, 13.0),
            ..base
        },
    }
}

/// A town: its static geometry, its road graph and the terrain height function.
#[derive(Clone, Debug)]
pub struct Town {
    pub style: TownStyle,
    pub seed: u64,
    /// Road graph nodes (x, y) and undirected edges.
    pub nodes: Vec<(f64, f64)>,
    pub edges: Vec<(usize, usize)>,
    /// Lane centre offset from the road axis (right-hand traffic) and road half width.
    pub lane_offset: f64,
    pub road_half: f64,
    pub speed: (f64, f64),
    pub mesh: Mesh,
    phase: [f64; 4],
    amp: f64,
    wl: f64,
}

fn seg_dist(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 { (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
    ((p.0 - a.0 - t * dx).powi(2) + (p.1 - a.1 - t * dy).powi(2)).sqrt()
}

impl Town {
    /// Terrain height at (x, y): smooth hills whose amplitude and wavelength depend on the style.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let w = std::f64::consts::TAU / self.wl;
        self.amp
            * (0.6 * (w * x + self.phase[0]).sin() * (0.8 * w * y + self.phase[1]).cos()
                + 0.4 * (1.7 * w * (x + y) + self.phase[2]).sin() * (1.3 * w * (x - y) + self.phase[3]).cos())
    }

    /// Distance from (x, y) to the nearest road axis.
    pub fn road_distance(&self, p: (f64, f64)) -> f64 {
        self.edges.iter().map(|&(a, b)| seg_dist(p, self.nodes[a], self.nodes[b])).fold(f64::INFINITY, f64::min)
    }

    /// Generates a town of `half` metres half-size around the origin.
    pub fn generate(kind: TownStyle, seed: u64, half: f64) -> Self {
        let st = style(kind);
        let mut r = SplitMix::new(seed ^ 0x7057_u64);
        let phase = std::array::from_fn(|_| r.unit() * std::f64::consts::TAU);
        let mut town = Town {
            style: kind,
            seed,
            nodes: Vec::new(),
            edges: Vec::new(),
            lane_offset: st.lane_offset,
            road_half: st.road_half,
            speed: st.speed,
            mesh: Mesh::default(),
            phase,
            amp: st.terrain_amp,
            wl: st.terrain_wl,
        };
        // Road graph: a jittered grid; winding styles drop most cross streets, the highway keeps one axis.
        let n = ((2.0 * half) / st.block).floor().max(2.0) as usize;
        let id = |i: usize, j: usize| i * (n + 1) + j;
        for i in 0..=n {
            for j in 0..=n {
                let x = -half + i as f64 * st.block + (r.unit() - 0.5) * 2.0 * st.jitter;
                let y = -half + j as f64 * st.block + (r.unit() - 0.5) * 2.0 * st.jitter;
                town.nodes.push((x, y));
            }
        }
        for i in 0..=n {
            for j in 0..=n {
                let keep = |r: &mut SplitMix, p: f64| r.unit() < p;
                if i < n {
                    let p = match kind {
                        TownStyle::Highway => {
                            if j == n / 2 {
                                1.0
                            } else {
                                0.15
                            }
                        }
                        _ if st.winding => 0.35,
                        _ => 0.97,
                    };
                    if keep(&mut r, p) {
                        town.edges.push((id(i, j), id(i + 1, j)));
                    }
                }
                if j < n {
                    let p = match kind {
                        TownStyle::Highway => 0.12,
                        _ if st.winding => {
                            if i == n / 2 {
                                1.0
                            } else {
                                0.3
                            }
                        }
                        _ => 0.97,
                    };
                    if keep(&mut r, p) {
                        town.edges.push((id(i, j), id(i, j + 1)));
                    }
                }
            }
        }
        town.build_geometry(&st, &mut r, half);
        town
    }

    fn build_geometry(&mut self, st: &Style, r: &mut SplitMix, half: f64) {
        let mut m = Mesh::default();
        // Terrain heightfield (4 m cells) reaching 110 m past the town so the lidar always sees ground.
        let ext = half + 110.0;
        let cell = 4.0;
        let k = (2.0 * ext / cell).ceil() as usize;
        let h = |x: f64, y: f64| self.height(x, y);
        for i in 0..k {
            for j in 0..k {
                let (x0, y0) = (-ext + i as f64 * cell, -ext + j as f64 * cell);
                let (x1, y1) = (x0 + cell, y0 + cell);
                let c = (x0 + cell / 2.0, y0 + cell / 2.0);
                let label = if self.road_distance(c) < st.road_half { Label::Road } else { Label::Ground };
                let (a, b, cc, d) = (
                    V3::new(x0, y0, h(x0, y0)),
                    V3::new(x1, y0, h(x1, y0)),
                    V3::new(x1, y1, h(x1, y1)),
                    V3::new(x0, y1, h(x0, y1)),
                );
                m.push(Triangle { a, b, c: cc }, label);
                m.push(Triangle { a, b: cc, c: d }, label);
            }
        }
        let clear = st.road_half + st.setback;
        // Buildings: rejection sampling of footprints inside the blocks, away from roads and each other.
        let mut placed: Vec<(f64, f64, f64)> = Vec::new();
        let area = (2.0 * half) * (2.0 * half);
        let tries = (area / (st.footprint.1 * st.footprint.1) * 3.0 * st.fill) as usize + 10;
        for _ in 0..tries {
            let (x, y) = ((r.unit() * 2.0 - 1.0) * half, (r.unit() * 2.0 - 1.0) * half);
            let (sx, sy) = (
                st.footprint.0 + r.unit() * (st.footprint.1 - st.footprint.0),
                st.footprint.0 + r.unit() * (st.footprint.1 - st.footprint.0),
            );
            let rad = 0.5 * (sx * sx + sy * sy).sqrt();
            if self.road_distance((x, y)) < clear + rad
                || placed.iter().any(|&(px, py, pr)| ((px - x).powi(2) + (py - y).powi(2)).sqrt() < pr + rad + 1.0)
            {
                continue;
            }
            if r.unit() > st.fill {
                continue;
            }
            placed.push((x, y, rad));
            let hgt = st.height.0 + r.unit().powi(2) * (st.height.1 - st.height.0);
            let z = h(x, y) - 1.0; // sunk a little so slopes leave no gap
            let yaw = self.nearest_road_yaw((x, y)) + (r.unit() - 0.5) * 0.2;
            m.add_box(
                V3::new(x, y, z + (hgt + 1.0) / 2.0),
                V3::new(sx / 2.0, sy / 2.0, (hgt + 1.0) / 2.0),
                yaw,
                Label::Building,
            );
            if r.unit() < 0.3 {
                // a second, smaller volume on the roof or beside it: varied silhouettes
                m.add_box(V3::new(x, y, z + hgt + 1.0 + 1.5), V3::new(sx / 4.0, sy / 4.0, 1.5), yaw, Label::Building);
            }
        }
        // Along every road: poles and signs, fences or barriers, trees, parked vehicles.
        for &(a, b) in &self.edges.clone() {
            let (pa, pb) = (self.nodes[a], self.nodes[b]);
            let (dx, dy) = (pb.0 - pa.0, pb.1 - pa.1);
            let len = (dx * dx + dy * dy).sqrt();
            let (ux, uy) = (dx / len, dy / len);
            let (nx, ny) = (-uy, ux);
            let yaw = uy.atan2(ux);
            let mut s = r.unit() * st.pole_spacing;
            while s < len {
                for side in [-1.0, 1.0] {
                    let (x, y) = (
                        pa.0 + ux * s + side * nx * (st.road_half + 0.8),
                        pa.1 + uy * s + side * ny * (st.road_half + 0.8),
                    );
                    let z = h(x, y);
                    let tall = if r.unit() < 0.7 { 7.0 } else { 3.0 };
                    m.add_prism((x, y), 0.12, (z - 0.5, z + tall), 6, Label::Pole);
                    if tall < 5.0 {
                        m.add_box(V3::new(x, y, z + tall + 0.4), V3::new(0.05, 0.4, 0.4), yaw, Label::Pole);
                    }
                }
                s += st.pole_spacing * (0.7 + 0.6 * r.unit());
            }
            for side in [-1.0, 1.0] {
                let off = st.road_half + if st.barrier { 0.5 } else { 2.5 + st.setback * 0.5 };
                if st.barrier || r.unit() < st.fence_prob {
                    let (cx, cy) = (pa.0 + dx / 2.0 + side * nx * off, pa.1 + dy / 2.0 + side * ny * off);
                    let hh = if st.barrier { 0.45 } else { 0.6 + r.unit() * 0.9 };
                    let z = h(cx, cy);
                    m.add_box(V3::new(cx, cy, z - 0.3 + hh), V3::new(len * 0.4, 0.1, hh + 0.3), yaw, Label::Wall);
                }
            }
            for _ in 0..st.trees_per_block {
                let s = r.unit() * len;
                let side = if r.unit() < 0.5 { -1.0 } else { 1.0 };
                let off = st.road_half + 2.0 + r.unit() * (st.setback + 10.0);
                let (x, y) = (pa.0 + ux * s + side * nx * off, pa.1 + uy * s + side * ny * off);
                if self.road_distance((x, y)) < st.road_half + 1.0
                    || placed.iter().any(|&(px, py, pr)| ((px - x).powi(2) + (py - y).powi(2)).sqrt() < pr + 1.5)
                {
                    continue;
                }
                let z = h(x, y);
                let trunk = 2.0 + r.unit() * 3.0;
                let crown = 1.5 + r.unit() * 2.5;
                m.add_prism((x, y), 0.2 + r.unit() * 0.2, (z - 0.5, z + trunk + crown * 0.5), 6, Label::Vegetation);
                m.add_ellipsoid(
                    V3::new(x, y, z + trunk + crown),
                    V3::new(crown, crown, crown * (0.8 + r.unit() * 0.6)),
                    4,
                    Label::Vegetation,
                );
            }
            for _ in 0..st.parked_per_edge {
                let s = 8.0 + r.unit() * (len - 16.0).max(1.0);
                let side = if r.unit() < 0.5 { -1.0 } else { 1.0 };
                let off = st.road_half - 1.1;
                let (x, y) = (pa.0 + ux * s + side * nx * off, pa.1 + uy * s + side * ny * off);
                let (hx, hy, hz) = (2.0 + r.unit() * 0.6, 0.9 + r.unit() * 0.15, 0.7 + r.unit() * 0.3);
                let z = h(x, y);
                m.add_box(V3::new(x, y, z + 0.3 + hz / 2.0), V3::new(hx, hy, hz / 2.0 + 0.3), yaw, Label::Vehicle);
                m.add_box(
                    V3::new(x - ux * 0.3, y - uy * 0.3, z + 0.6 + hz + 0.35),
                    V3::new(hx * 0.55, hy * 0.9, 0.35),
                    yaw,
                    Label::Vehicle,
                );
            }
        }
        self.mesh = m;
    }

    fn nearest_road_yaw(&self, p: (f64, f64)) -> f64 {
        self.edges
            .iter()
            .min_by(|x, y| {
                seg_dist(p, self.nodes[x.0], self.nodes[x.1]).total_cmp(&seg_dist(p, self.nodes[y.0], self.nodes[y.1]))
            })
            .map(|&(a, b)| (self.nodes[b].1 - self.nodes[a].1).atan2(self.nodes[b].0 - self.nodes[a].0))
            .unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_style_builds_a_connected_looking_town() {
        for s in TownStyle::ALL {
            let t = Town::generate(s, 3, 200.0);
            assert!(t.edges.len() >= 4, "{}: {} roads", s.name(), t.edges.len());
            let labels: std::collections::BTreeSet<Label> = t.mesh.labels.iter().copied().collect();
            for l in [Label::Ground, Label::Road, Label::Pole] {
                assert!(labels.contains(&l), "{}: no {l:?}", s.name());
            }
            assert!(labels.contains(&Label::Building) || labels.contains(&Label::Vegetation));
            // not flat
            let hs: Vec<f64> = (0..50).map(|i| t.height(i as f64 * 7.0 - 175.0, i as f64 * 3.0 - 75.0)).collect();
            let span =
                hs.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - hs.iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(span > 0.1, "{}: terrain span {span}", s.name());
        }
        // deterministic per seed, different across seeds
        let a = Town::generate(TownStyle::Suburb, 5, 150.0);
        let b = Town::generate(TownStyle::Suburb, 5, 150.0);
        let c = Town::generate(TownStyle::Suburb, 6, 150.0);
        assert_eq!(a.mesh.tris, b.mesh.tris);
        assert_ne!(a.mesh.tris.len(), 0);
        assert_ne!(a.nodes, c.nodes);
    }
}
