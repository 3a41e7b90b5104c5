//! Point-cloud files: KITTI velodyne `.bin`, PCD (ascii, binary, binary_compressed) and PLY (ascii,
//! binary little- and big-endian). Every error names the file and what is wrong with it. Points with
//! a NaN or infinite value are dropped and counted in [`ReadInfo`], not treated as an error.

mod kitti;
mod lzf;
mod pcd;
mod ply;

use std::path::Path;

use crate::{Error, PointCloud, Result};

pub use pcd::PcdEncoding;
pub use ply::PlyEncoding;

/// The file formats the readers understand.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// KITTI velodyne scan: packed little-endian f32 records x, y, z, reflectance.
    KittiBin,
    Pcd(PcdEncoding),
    Ply(PlyEncoding),
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Format::KittiBin => write!(f, "kitti-bin"),
            Format::Pcd(e) => write!(f, "pcd/{e}"),
            Format::Ply(e) => write!(f, "ply/{e}"),
        }
    }
}

/// What a reader found besides the points.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadInfo {
    pub format: Format,
    /// Points stored in the file, before non-finite ones were dropped.
    pub points_in_file: usize,
    /// Points dropped because a coordinate or the intensity was NaN or infinite.
    pub dropped_non_finite: usize,
    /// Whether the file carried an intensity field (otherwise intensity is 0).
    pub has_intensity: bool,
    /// The field (property) names in file order.
    pub fields: Vec<String>,
}

/// Field names accepted as intensity, in order of preference.
pub(crate) const INTENSITY_NAMES: [&str; 6] =
    ["intensity", "scalar_intensity", "reflectance", "remission", "i", "scalar_Intensity"];

/// Reads a point cloud, choosing the format by extension (`.bin`, `.pcd`, `.ply`) or, for other
/// extensions, by the file's first bytes.
pub fn read(path: impl AsRef<Path>) -> Result<(PointCloud, ReadInfo)> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_bytes(path, &bytes)
}

/// [`read`] of a file's bytes already in memory; `path` chooses the format and names the file in
/// errors.
pub fn read_bytes(path: &Path, bytes: &[u8]) -> Result<(PointCloud, ReadInfo)> {
    let ext = path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    let (mut cloud, mut info) = match ext.as_deref() {
        Some("bin") => kitti::parse(path, bytes)?,
        Some("pcd") => pcd::parse(path, bytes)?,
        Some("ply") => ply::parse(path, bytes)?,
        _ if bytes.starts_with(b"ply") => ply::parse(path, bytes)?,
        _ if bytes.starts_with(b"# .PCD") || bytes.starts_with(b"VERSION") => pcd::parse(path, bytes)?,
        _ => {
            return Err(Error::format(path, "unknown point-cloud format: expected a .bin (KITTI), .pcd or .ply file"));
        }
    };
    info.points_in_file = cloud.len();
    info.dropped_non_finite = cloud.retain_finite();
    Ok((cloud, info))
}

/// Encodings the writers produce.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WriteFormat {
    KittiBin,
    Pcd(PcdEncoding),
    Ply(PlyEncoding),
}

/// Writes a cloud with fields x, y, z, intensity (f32).
pub fn write(path: impl AsRef<Path>, cloud: &PointCloud, format: WriteFormat) -> Result<()> {
    let path = path.as_ref();
    let bytes = match format {
        WriteFormat::KittiBin => cloud.as_bytes().to_vec(),
        WriteFormat::Pcd(e) => pcd::encode(cloud, e),
        WriteFormat::Ply(e) => ply::encode(cloud, e),
    };
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Writes a cloud in the format its extension names (`.bin`, `.pcd` binary, `.ply` binary).
pub fn write_by_extension(path: impl AsRef<Path>, cloud: &PointCloud) -> Result<()> {
    let path = path.as_ref();
    let format = match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()) {
        Some(e) if e == "bin" => WriteFormat::KittiBin,
        Some(e) if e == "pcd" => WriteFormat::Pcd(PcdEncoding::Binary),
        Some(e) if e == "ply" => WriteFormat::Ply(PlyEncoding::BinaryLittleEndian),
        _ => {
            return Err(Error::format(path, "cannot tell the output format: use .bin, .pcd or .ply"));
        }
    };
    write(path, cloud, format)
}

/// Scalar types shared by PCD and PLY.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    pub(crate) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }
    /// Decodes one value; `b` holds at least `size()` bytes.
    pub(crate) fn decode(self, b: &[u8], little: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if little { <$t>::from_le_bytes(a) } else { <$t>::from_be_bytes(a) }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::I64 => num!(i64, 8),
            Scalar::U64 => num!(u64, 8),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

/// Where x, y, z and intensity sit in a record of scalar fields.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FieldMap {
    pub xyz: [usize; 3],
    pub intensity: Option<usize>,
}

impl FieldMap {
    pub(crate) fn find(path: &Path, names: &[String]) -> Result<Self> {
        let pos = |n: &str| names.iter().position(|f| f == n);
        let axis = |n: &str| {
            pos(n).ok_or_else(|| Error::format(path, format!("no `{n}` field (fields: {})", names.join(" "))))
        };
        Ok(Self { xyz: [axis("x")?, axis("y")?, axis("z")?], intensity: INTENSITY_NAMES.iter().find_map(|n| pos(n)) })
    }
}

#[cfg(test)]
mod tests;
