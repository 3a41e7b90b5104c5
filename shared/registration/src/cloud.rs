//! Point clouds: x, y, z, intensity as `f32`, one 16-byte aligned record per point.
//!
//! The record is `#[repr(C)]` and `bytemuck::Pod`, so a cloud is one contiguous `&[Point]` that can be
//! viewed as bytes, written to shared memory or read from a KITTI `.bin` without conversion.

use bytemuck::{Pod, Zeroable};

/// One lidar return: position in the sensor frame (metres) and intensity.
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Point {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub intensity: f32,
}

impl Point {
    pub const fn new(x: f32, y: f32, z: f32, intensity: f32) -> Self {
        Self { x, y, z, intensity }
    }
    #[inline]
    pub fn xyz(&self) -> [f32; 3] {
        [self.x, self.y, self.z]
    }
    #[inline]
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.intensity.is_finite()
    }
}

/// A point cloud in one sensor frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<Point>,
}

/// Axis-aligned bounds of a cloud.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl PointCloud {
    pub fn new(points: Vec<Point>) -> Self {
        Self { points }
    }
    pub fn from_xyz(xyz: &[[f32; 3]]) -> Self {
        Self::new(xyz.iter().map(|p| Point::new(p[0], p[1], p[2], 0.0)).collect())
    }
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    /// Positions only, in the same order.
    pub fn xyz(&self) -> Vec<[f32; 3]> {
        self.points.iter().map(Point::xyz).collect()
    }
    /// The raw bytes of the cloud (16 bytes per point, little-endian on every supported target).
    pub fn as_bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.points)
    }
    pub fn bounds(&self) -> Option<Bounds> {
        let first = self.points.first()?;
        let mut b = Bounds { min: first.xyz(), max: first.xyz() };
        for p in &self.points {
            for (a, v) in p.xyz().into_iter().enumerate() {
                b.min[a] = b.min[a].min(v);
                b.max[a] = b.max[a].max(v);
            }
        }
        Some(b)
    }
    /// Drops points with a NaN or infinite coordinate or intensity; returns how many were dropped.
    pub fn retain_finite(&mut self) -> usize {
        let before = self.points.len();
        self.points.retain(Point::is_finite);
        before - self.points.len()
    }
    /// Drops the all-zero `(0, 0, 0, 0)` rows that padded data sets (CODD, the official KITTI loader)
    /// carry (semantics §6, §10.5); returns how many were dropped.
    pub fn strip_zero_padding(&mut self) -> usize {
        let before = self.points.len();
        self.points.retain(|p| *p != Point::default());
        before - self.points.len()
    }
    /// Applies `target_from_source` to every point (intensity unchanged).
    pub fn transformed(&self, target_from_source: &crate::Pose) -> Self {
        let m = crate::transform::to_f32_rows(target_from_source);
        Self::new(
            self.points
                .iter()
                .map(|p| {
                    let q = crate::transform::apply_f32(&m, p.xyz());
                    Point::new(q[0], q[1], q[2], p.intensity)
                })
                .collect(),
        )
    }
}

impl From<Vec<Point>> for PointCloud {
    fn from(points: Vec<Point>) -> Self {
        Self::new(points)
    }
}
