//! Point clouds: x, y, z, intensity as `f32`, one 16-byte aligned record per point.
//!
//! The record is `#[repr(C)]` and `bytemuck::Pod`, so a cloud is one contiguous `&[Point]` that can be
//! viewed as bytes, written to shared memory or read from a KITTI `.bin` without conversion.

use bytemuck::{Pod, Zeroable};

use crate::{Error, Result};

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

/// Coordinates beyond this (m) are refused: f32 resolves them to 8 mm, and the voxel keys and
/// search grids index them exactly. A georeferenced cloud (UTM, ECEF) belongs in a local frame.
pub const MAX_COORD_M: f32 = 1.0e5;
/// A cloud whose second principal spread (standard deviation, m) is below this lies on a line or
/// in a point: a rigid transform is not determined by it.
pub const MIN_SPREAD_M: f64 = 0.1;

impl PointCloud {
    /// Whether the cloud can determine a rigid transform: at least `min_points` points, every
    /// coordinate within [`MAX_COORD_M`], and a spread in two directions of at least
    /// [`MIN_SPREAD_M`]. The error says which limit failed, with the cloud's figure.
    pub fn check_registrable(&self, min_points: usize) -> Result<()> {
        if self.len() < min_points {
            return Err(Error::Invalid(format!(
                "{} distinct points; registration needs at least {min_points}",
                self.len()
            )));
        }
        if let Some(p) = self.points.iter().find(|p| p.xyz().iter().any(|v| !v.is_finite() || v.abs() > MAX_COORD_M)) {
            return Err(Error::Invalid(format!(
                "a point at ({}, {}, {}) is beyond the ±{MAX_COORD_M} m the search resolves; move the cloud into a local frame",
                p.x, p.y, p.z
            )));
        }
        let n = self.len() as f64;
        let mean = self.points.iter().fold(nalgebra::Vector3::zeros(), |m, p| {
            m + nalgebra::Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))
        }) / n;
        let cov = self.points.iter().fold(nalgebra::Matrix3::zeros(), |c, p| {
            let d = nalgebra::Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z)) - mean;
            c + d * d.transpose()
        }) / n;
        let mut spread: Vec<f64> = cov.symmetric_eigenvalues().iter().map(|l| l.max(0.0).sqrt()).collect();
        spread.sort_by(|a, b| b.total_cmp(a));
        if spread[1] < MIN_SPREAD_M {
            return Err(Error::Invalid(format!(
                "degenerate cloud: its spread along its principal axes is {:.3} × {:.3} × {:.3} m (a line or a point); registration needs at least {MIN_SPREAD_M} m in two directions",
                spread[0], spread[1], spread[2]
            )));
        }
        Ok(())
    }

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

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(nx: usize, ny: usize, step: f32) -> PointCloud {
        PointCloud::new(
            (0..nx * ny).map(|i| Point::new((i % nx) as f32 * step, (i / nx) as f32 * step, 0.0, 0.0)).collect(),
        )
    }

    /// One point, identical points, a line and far-away coordinates are refused with the limit
    /// named; a plane of enough points is accepted.
    #[test]
    fn degenerate_clouds_are_refused_with_the_reason() {
        assert!(grid(20, 20, 0.3).check_registrable(100).is_ok());
        let one = PointCloud::new(vec![Point::new(1.0, 2.0, 3.0, 0.0)]);
        assert!(one.check_registrable(100).is_err_and(|e| e.to_string().contains("at least 100")));
        let same = PointCloud::new(vec![Point::new(1.0, 2.0, 3.0, 0.0); 500]);
        assert!(same.check_registrable(100).is_err_and(|e| e.to_string().contains("degenerate")));
        let line = grid(500, 1, 0.3);
        assert!(line.check_registrable(100).is_err_and(|e| e.to_string().contains("a line or a point")));
        let mut far = grid(20, 20, 0.3);
        far.points[7].x = 1e30;
        assert!(far.check_registrable(100).is_err_and(|e| e.to_string().contains("local frame")));
        let mut nan = grid(20, 20, 0.3);
        nan.points[3].y = f32::NAN;
        assert!(nan.check_registrable(100).is_err());
    }
}
