//! KITTI velodyne scans: a packed array of little-endian `f32` (x, y, z, reflectance).

use std::path::Path;

use super::{Format, ReadInfo};
use crate::{Error, Point, PointCloud, Result};

pub(super) fn parse(path: &Path, bytes: &[u8]) -> Result<(PointCloud, ReadInfo)> {
    const REC: usize = std::mem::size_of::<Point>();
    if !bytes.len().is_multiple_of(REC) {
        return Err(Error::format(
            path,
            format!("truncated or not a KITTI scan: {} bytes is not a whole number of 16-byte records", bytes.len()),
        ));
    }
    // One copy from the file buffer into aligned records; no per-field decoding on little-endian.
    let mut points = vec![Point::default(); bytes.len() / REC];
    bytemuck::cast_slice_mut::<Point, u8>(&mut points).copy_from_slice(bytes);
    if cfg!(target_endian = "big") {
        for p in &mut points {
            for v in [&mut p.x, &mut p.y, &mut p.z, &mut p.intensity] {
                *v = f32::from_bits(v.to_bits().swap_bytes());
            }
        }
    }
    let info = ReadInfo {
        format: Format::KittiBin,
        points_in_file: points.len(),
        dropped_non_finite: 0,
        has_intensity: true,
        fields: ["x", "y", "z", "reflectance"].map(String::from).to_vec(),
    };
    Ok((PointCloud::new(points), info))
}
