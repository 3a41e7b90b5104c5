//! One agent's cloud as tracking uses it: the voxelised points (the ICP target, indexed on first
//! use), a sparser sample (the ICP source) and the sample's structure points (above the ground),
//! over which agreement is scored — the ground plane agrees with almost any yaw, so it says little.
//!
//! The target is searched on a uniform grid of [`GRID_CELL`] cells for radii up to
//! [`GRID_MAX_RADIUS`] and on a k-d tree beyond: the grid is several times faster within half a
//! metre and the tree wins beyond a cell, where the grid scans many full cells
//! (`cargo bench -p fastreg-benches --bench tracking`, figures in `docs/RESULTS.md`).

use std::sync::OnceLock;

use fastreg_registration::search::BallGrid;
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{AnyNearest, KdIndex, NearestSearch, PointCloud};

use crate::{Error, Result};

/// How a cloud is prepared for tracking.
#[derive(Clone, Debug, PartialEq)]
pub struct CloudConfig {
    /// Voxel of the ICP source sample (m).
    pub sample_voxel: f64,
    /// Points this far above the ground estimate are structure (m).
    pub structure_height: f32,
    /// The ground estimate: this quantile of the sample's heights.
    pub ground_quantile: f64,
}

impl Default for CloudConfig {
    fn default() -> Self {
        Self { sample_voxel: 1.5, structure_height: 0.5, ground_quantile: 0.1 }
    }
}

#[derive(Debug)]
pub struct TrackCloud {
    points: Vec<[f32; 3]>,
    /// The ICP source: voxel means at `sample_voxel`.
    pub sample: Vec<[f32; 3]>,
    /// The sample's points above the ground.
    pub structure: Vec<[f32; 3]>,
    index: OnceLock<KdIndex>,
    grid: OnceLock<Option<BallGrid>>,
}

/// The grid's cell (m).
pub const GRID_CELL: f32 = 1.5;
/// Radii up to this are searched on the grid (m).
pub const GRID_MAX_RADIUS: f64 = 1.5;

/// The search of a tracking target: the grid or the tree (any of equally near points answers).
#[derive(Clone, Copy, Debug)]
pub enum Search<'a> {
    Grid(&'a BallGrid),
    Tree(AnyNearest<'a>),
}

impl NearestSearch for Search<'_> {
    fn points(&self) -> &[[f32; 3]] {
        match self {
            Search::Grid(g) => g.points(),
            Search::Tree(t) => t.points(),
        }
    }
    fn nearest_within(&self, q: [f32; 3], max_d2: f32) -> Option<(usize, f32)> {
        match self {
            Search::Grid(g) => g.nearest_within(q, max_d2),
            Search::Tree(t) => t.nearest_within(q, max_d2),
        }
    }
    fn knn(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        match self {
            Search::Grid(g) => g.knn(q, k),
            Search::Tree(t) => t.knn(q, k),
        }
    }
    fn radius(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        match self {
            Search::Grid(g) => g.radius(q, r),
            Search::Tree(t) => t.radius(q, r),
        }
    }
}

impl TrackCloud {
    /// Prepares a voxelised cloud (the fleet's 0.3 m voxels). An empty cloud, or one without
    /// structure above the ground, is refused: nothing can be verified against it.
    pub fn new(cloud: &PointCloud, cfg: &CloudConfig) -> Result<Self> {
        if cloud.is_empty() {
            return Err(Error::Invalid("tracking: the cloud is empty".into()));
        }
        let sample: Vec<[f32; 3]> = voxel_downsample(cloud, cfg.sample_voxel)?.points.iter().map(|p| p.xyz()).collect();
        let mut z: Vec<f32> = sample.iter().map(|p| p[2]).collect();
        z.sort_by(f32::total_cmp);
        let ground = z[((z.len() - 1) as f64 * cfg.ground_quantile) as usize];
        let structure: Vec<[f32; 3]> =
            sample.iter().copied().filter(|p| p[2] > ground + cfg.structure_height).collect();
        if structure.len() < 3 {
            return Err(Error::Invalid(format!(
                "tracking: {} of {} sample points lie above the ground; the cloud has no structure to verify against",
                structure.len(),
                sample.len()
            )));
        }
        Ok(Self {
            points: cloud.points.iter().map(|p| p.xyz()).collect(),
            sample,
            structure,
            index: OnceLock::new(),
            grid: OnceLock::new(),
        })
    }

    /// The voxelised points.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The k-d index over the voxelised points (built once, on first use as a target).
    pub fn index(&self) -> &KdIndex {
        self.index.get_or_init(|| KdIndex::new(&self.points))
    }

    /// The fastest search for nearest queries within `radius` (m); each structure is built once, on
    /// first use.
    pub fn search(&self, radius: f64) -> Search<'_> {
        if radius <= GRID_MAX_RADIUS
            && let Some(g) = self.grid.get_or_init(|| BallGrid::new(&self.points, GRID_CELL))
        {
            return Search::Grid(g);
        }
        Search::Tree(AnyNearest(self.index()))
    }
}
