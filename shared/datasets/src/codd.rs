//! CODD (Arnold et al., cooperative driving data set; semantics §9): HDF5 snippets of simultaneous lidar
//! sweeps from every vehicle, read and written in CODD's layout, and the paper's pair protocol.
//!
//! Layout (all gzip 9, h5py's automatic chunking): `point_cloud` float16 `[frames, vehicles, N, 4]`, N = 50000
//! (wider when a denser simulated lidar needs it),
//! (x, y, z, intensity in the lidar frame, zero-padded), `lidar_pose` float32 `[frames, vehicles, 6]`
//! (x, y, z, pitch, yaw, roll in degrees, lidar in the world), `vehicle_boundingbox` float32
//! `[frames, vehicles, 8]`, `pedestrian_boundingbox` float32 `[frames, pedestrians, 8]`.

use std::path::{Path, PathBuf};

use hdf5_pure::{Datatype, DatatypeByteOrder, FileBuilder, FloatingPointLayout};
use nalgebra::{Matrix3, Matrix4};

use fastreg_registration::{Point, PointCloud, Pose, transform};

use crate::{Error, Result};

/// Points per cloud slot in CODD.
pub const CODD_POINTS: usize = 50_000;
/// The frames FastReg pairs within a 125-frame snippet (every 25th).
pub const PAIR_FRAMES: [usize; 5] = [0, 25, 50, 75, 100];
/// Vehicles farther apart than this (m, 3-D lidar distance) are not paired.
pub const MAX_PAIR_DISTANCE: f64 = 30.0;

/// `getTransform(x, y, z, pitch, yaw, roll)` of the official code (angles in degrees): CODD's
/// `world_from_lidar`.
pub fn get_transform(p: &[f32; 6]) -> Result<Pose> {
    let [x, y, z, pitch, yaw, roll] = p.map(f64::from);
    let (sp, cp) = pitch.to_radians().sin_cos();
    let (sy, cy) = yaw.to_radians().sin_cos();
    let (sr, cr) = roll.to_radians().sin_cos();
    let r = Matrix3::new(
        cp * cy,
        cy * sp * sr - sy * cr,
        -cy * sp * cr - sy * sr,
        cp * sy,
        sy * sp * sr + cy * cr,
        -sy * sp * cr + cy * sr,
        sp,
        -cp * sr,
        cp * cr,
    );
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m[(0, 3)] = x;
    m[(1, 3)] = y;
    m[(2, 3)] = z;
    transform::from_matrix(&m).map_err(|e| Error::Invalid(format!("lidar pose {p:?}: {e}")))
}

/// One snippet in memory, as the simulator produces it.
#[derive(Clone, Debug, Default)]
pub struct Snippet {
    /// `clouds[frame][vehicle]`, lidar frame; the slots are [`CODD_POINTS`] wide, or as wide as the
    /// largest cloud.
    pub clouds: Vec<Vec<Vec<Point>>>,
    /// `[frame][vehicle]`: x, y, z, pitch, yaw, roll (degrees).
    pub lidar_pose: Vec<Vec<[f32; 6]>>,
    /// `[frame][vehicle]`: x, y, z_centre, yaw, pitch, 2·ext.x, 2·ext.y, 2·ext.z.
    pub vehicle_bbox: Vec<Vec<[f32; 8]>>,
    pub pedestrian_bbox: Vec<Vec<[f32; 8]>>,
}

/// h5py's `guess_chunk` (h5py/_hl/filters.py), so written files chunk as CODD's do.
pub fn guess_chunk(shape: &[u64], type_size: u64) -> Vec<u64> {
    const BASE: f64 = 16.0 * 1024.0;
    const MIN: f64 = 8.0 * 1024.0;
    const MAX: f64 = 1024.0 * 1024.0;
    let mut chunks: Vec<f64> = shape.iter().map(|&x| if x == 0 { 1024.0 } else { x as f64 }).collect();
    let prod = |c: &[f64]| c.iter().product::<f64>();
    let dset = prod(&chunks) * type_size as f64;
    let target = (BASE * 2f64.powf((dset / (1024.0 * 1024.0)).log10())).clamp(MIN, MAX);
    let mut idx = 0;
    loop {
        let bytes = prod(&chunks) * type_size as f64;
        if (bytes < target || (bytes - target).abs() / target < 0.5) && bytes < MAX {
            break;
        }
        if prod(&chunks) == 1.0 {
            break;
        }
        let k = idx % chunks.len();
        chunks[k] = (chunks[k] / 2.0).ceil();
        idx += 1;
    }
    chunks.into_iter().map(|c| c as u64).collect()
}

fn f16_type() -> Datatype {
    Datatype::FloatingPoint {
        size: 2,
        byte_order: DatatypeByteOrder::LittleEndian,
        layout: FloatingPointLayout {
            bit_offset: 0,
            bit_precision: 16,
            exponent_location: 10,
            exponent_size: 5,
            mantissa_location: 0,
            mantissa_size: 10,
            exponent_bias: 15,
        },
    }
}

fn f32_type() -> Datatype {
    Datatype::FloatingPoint {
        size: 4,
        byte_order: DatatypeByteOrder::LittleEndian,
        layout: FloatingPointLayout::IEEE754_BINARY32,
    }
}

/// Writes a snippet in CODD's layout.
pub fn write_snippet(path: &Path, s: &Snippet) -> Result<()> {
    let frames = s.clouds.len();
    let vehicles = s.clouds.first().map_or(0, Vec::len);
    let peds = s.pedestrian_bbox.first().map_or(0, Vec::len);
    // CODD's 50 000 points per cloud, or more for a denser lidar's snippet (readers take N from the shape)
    let width = s.clouds.iter().flatten().map(Vec::len).fold(CODD_POINTS, usize::max);
    if (vehicles * width * 8) as u64 > MAX_FRAME_BYTES {
        return Err(Error::Invalid(format!(
            "frames of {vehicles} clouds of up to {width} points exceed the {MAX_FRAME_BYTES}-byte frame limit"
        )));
    }
    let mut pc = Vec::with_capacity(frames * vehicles * width * 8);
    for f in &s.clouds {
        for c in f {
            for p in c {
                for v in [p.x, p.y, p.z, p.intensity] {
                    pc.extend_from_slice(&half::f16::from_f32(v).to_le_bytes());
                }
            }
            pc.resize(pc.len() + (width - c.len()) * 8, 0);
        }
    }
    let flat =
        |rows: &[Vec<[f32; 8]>]| -> Vec<u8> { rows.iter().flatten().flatten().flat_map(|v| v.to_le_bytes()).collect() };
    let poses: Vec<u8> = s.lidar_pose.iter().flatten().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let mut b = FileBuilder::new();
    let mut add = |name: &str, dt: Datatype, bytes: Vec<u8>, shape: Vec<u64>, ts: u64| {
        let n: u64 = shape.iter().product();
        let chunks = guess_chunk(&shape, ts);
        b.create_dataset(name).with_raw_data(dt, bytes, n).with_shape(&shape).with_chunks(&chunks).with_deflate(9);
    };
    add("point_cloud", f16_type(), pc, vec![frames as u64, vehicles as u64, width as u64, 4], 2);
    add("lidar_pose", f32_type(), poses, vec![frames as u64, vehicles as u64, 6], 4);
    add("vehicle_boundingbox", f32_type(), flat(&s.vehicle_bbox), vec![frames as u64, vehicles as u64, 8], 4);
    add("pedestrian_boundingbox", f32_type(), flat(&s.pedestrian_bbox), vec![frames as u64, peds as u64, 8], 4);
    b.write(path).map_err(|e| Error::File { path: path.into(), what: format!("writing HDF5: {e}") })
}

/// An open CODD snippet.
pub struct CoddFile {
    path: PathBuf,
    file: hdf5_pure::File,
    pub frames: usize,
    pub vehicles: usize,
    points: usize,
    poses: Vec<[f32; 6]>,
}

impl std::fmt::Debug for CoddFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CoddFile")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .field("vehicles", &self.vehicles)
            .finish()
    }
}

/// The largest frame (every vehicle's cloud) a snippet may declare: 256 MiB, 32 M points (the
/// simulated frames are a few MiB).
pub const MAX_FRAME_BYTES: u64 = 256 << 20;
/// The largest chunk a snippet may declare (decompressed).
const MAX_CHUNK_BYTES: u64 = 64 << 20;

/// Whether a dataset's storage lies inside a file of `len` bytes and its chunks are of a readable
/// size (the reader allocates a chunk's declared size before it reads it).
fn check_storage(ds: &hdf5_pure::Dataset, len: u64) -> std::result::Result<(), String> {
    let inside = |at: u64, n: u64| at.checked_add(n).is_some_and(|end| end <= len);
    match ds.layout().map_err(|e| e.to_string())? {
        hdf5_pure::Layout::Contiguous { address: Some(at), size } if !inside(at, size) => {
            Err(format!("{size} bytes at {at}, beyond the file's {len}"))
        }
        hdf5_pure::Layout::Chunked { chunk_shape, .. } => {
            let raw = chunk_shape.iter().try_fold(2u64, |a, &d| a.checked_mul(d));
            if raw.is_none_or(|b| b > MAX_CHUNK_BYTES) {
                return Err(format!("chunks of {chunk_shape:?} exceed the {MAX_CHUNK_BYTES}-byte limit"));
            }
            for c in ds.chunks().map_err(|e| e.to_string())? {
                if !inside(c.address, c.storage_size) {
                    return Err(format!(
                        "a chunk of {} bytes at {}, beyond the file's {len}",
                        c.storage_size, c.address
                    ));
                }
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

impl CoddFile {
    pub fn open(path: &Path) -> Result<Self> {
        let len = std::fs::metadata(path).map_err(|e| Error::File { path: path.into(), what: e.to_string() })?.len();
        let file = hdf5_pure::File::open_streaming(path)
            .map_err(|e| Error::File { path: path.into(), what: format!("not a readable HDF5 file: {e}") })?;
        Self::from_file(path, file, len)
    }

    /// A snippet's bytes in memory (`path` names it in errors).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self> {
        let len = bytes.len() as u64;
        let file = hdf5_pure::File::from_bytes(bytes)
            .map_err(|e| Error::File { path: path.into(), what: format!("not a readable HDF5 file: {e}") })?;
        Self::from_file(path, file, len)
    }

    /// `len`: the file's size in bytes; the point clouds' storage must lie inside it.
    fn from_file(path: &Path, file: hdf5_pure::File, len: u64) -> Result<Self> {
        let bad = |what: String| Error::File { path: path.into(), what };
        let pc = file.dataset("point_cloud").map_err(|e| bad(format!("no `point_cloud` dataset: {e}")))?;
        let shape = pc.shape().map_err(|e| bad(format!("point_cloud: {e}")))?;
        let es = pc.element_size().map_err(|e| bad(format!("point_cloud: {e}")))?;
        if shape.len() != 4 || shape[3] != 4 || es != 2 {
            return Err(bad(format!(
                "point_cloud has shape {shape:?} and {es}-byte elements; CODD's is [F, V, N, 4] float16"
            )));
        }
        let (frames, vehicles, points) = (shape[0] as usize, shape[1] as usize, shape[2] as usize);
        // a frame is read whole: its declared size is bounded before any read allocates it
        let frame_bytes = shape[1].checked_mul(shape[2]).and_then(|n| n.checked_mul(8));
        if frame_bytes.is_none_or(|b| b > MAX_FRAME_BYTES) {
            return Err(bad(format!(
                "point_cloud frames of {vehicles} × {points} points exceed the {MAX_FRAME_BYTES}-byte limit"
            )));
        }
        check_storage(&pc, len).map_err(|what| bad(format!("point_cloud: {what}")))?;
        let lp = file.dataset("lidar_pose").map_err(|e| bad(format!("no `lidar_pose` dataset: {e}")))?;
        let lshape = lp.shape().map_err(|e| bad(format!("lidar_pose: {e}")))?;
        if lshape != [frames as u64, vehicles as u64, 6] || lp.element_size().ok() != Some(4) {
            return Err(bad(format!("lidar_pose has shape {lshape:?}, expected [{frames}, {vehicles}, 6] float32")));
        }
        let raw = lp.read_raw().map_err(|e| bad(format!("lidar_pose: {e}")))?;
        let poses = raw
            .chunks_exact(24)
            .map(|c| std::array::from_fn(|k| f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])))
            .collect();
        Ok(Self { path: path.into(), file, frames, vehicles, points, poses })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `[x, y, z, pitch, yaw, roll]` of a vehicle's lidar at a frame.
    pub fn lidar_pose(&self, frame: usize, vehicle: usize) -> [f32; 6] {
        self.poses[frame * self.vehicles + vehicle]
    }

    /// Every vehicle's cloud at `frame`, float16 decoded, zero padding stripped.
    pub fn read_frame(&self, frame: usize) -> Result<Vec<PointCloud>> {
        if frame >= self.frames {
            return Err(Error::Invalid(format!("{}: frame {frame} of {}", self.path.display(), self.frames)));
        }
        let ds = self
            .file
            .dataset("point_cloud")
            .map_err(|e| Error::File { path: self.path.clone(), what: e.to_string() })?;
        let raw = ds
            .read_raw_rows(frame as u64, 1)
            .map_err(|e| Error::File { path: self.path.clone(), what: format!("point_cloud frame {frame}: {e}") })?;
        let per = self.points * 8;
        if raw.len() != self.vehicles * per {
            return Err(Error::File {
                path: self.path.clone(),
                what: format!("point_cloud frame {frame}: {} bytes", raw.len()),
            });
        }
        Ok(raw
            .chunks_exact(per)
            .map(|v| {
                let mut c = PointCloud::new(
                    v.chunks_exact(8)
                        .map(|p| {
                            let h = |k: usize| half::f16::from_le_bytes([p[2 * k], p[2 * k + 1]]).to_f32();
                            Point::new(h(0), h(1), h(2), h(3))
                        })
                        .collect(),
                );
                c.strip_zero_padding();
                c.retain_finite();
                c
            })
            .collect())
    }
}

/// One registration pair: source vehicle `c0`, target vehicle `c1` at `frame`.
#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    pub frame: usize,
    pub source: usize,
    pub target: usize,
    /// `inv(T_c1) · T_c0` (semantics §9).
    pub target_from_source: Pose,
    pub distance: f64,
}

/// The paper's pairs of a snippet: frames 0, 25, …, 100; every `c0 < c1` within 30 m.
pub fn pairs(f: &CoddFile) -> Result<Vec<Pair>> {
    let mut out = Vec::new();
    for &frame in PAIR_FRAMES.iter().filter(|&&fr| fr < f.frames) {
        for c0 in 0..f.vehicles {
            for c1 in c0 + 1..f.vehicles {
                let (p0, p1) = (f.lidar_pose(frame, c0), f.lidar_pose(frame, c1));
                let d = ((p0[0] - p1[0]).powi(2) + (p0[1] - p1[1]).powi(2) + (p0[2] - p1[2]).powi(2)).sqrt() as f64;
                if d > MAX_PAIR_DISTANCE {
                    continue;
                }
                let t = get_transform(&p1)?.inverse() * get_transform(&p0)?;
                out.push(Pair { frame, source: c0, target: c1, target_from_source: t, distance: d });
            }
        }
    }
    Ok(out)
}

/// The map number in a CODD file name `m{map}v{vehicles}p{pedestrians}s{seed}.hdf5`.
pub fn map_of(path: &Path) -> Option<u32> {
    let name = path.file_name()?.to_str()?;
    let rest = name.strip_prefix('m')?;
    let end = rest.find('v')?;
    rest[..end].parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guess_chunk_matches_h5py() {
        // values from h5py's guess_chunk (spec notes)
        assert_eq!(guess_chunk(&[125, 10, 50000, 4], 2), vec![8, 1, 6250, 1]);
        assert_eq!(guess_chunk(&[5, 3, 50000, 4], 2), vec![1, 1, 12500, 1]);
        assert_eq!(guess_chunk(&[125, 10, 6], 4), vec![63, 5, 6]);
        assert_eq!(guess_chunk(&[125, 20, 8], 4), vec![63, 10, 4]);
        assert_eq!(guess_chunk(&[125, 0, 8], 4), vec![16, 256, 2]);
        assert_eq!(guess_chunk(&[2, 0, 8], 4), vec![1, 512, 4]);
    }

    #[test]
    fn get_transform_is_a_rotation_with_yaw_about_z() {
        let t = get_transform(&[1.0, 2.0, 3.0, 0.0, 90.0, 0.0]).expect("pose");
        let p = t * nalgebra::Point3::new(1.0, 0.0, 0.0);
        assert!((p - nalgebra::Point3::new(1.0, 3.0, 3.0)).norm() < 1e-9);
        let t = get_transform(&[0.0, 0.0, 0.0, 10.0, -30.0, 5.0]).expect("pose");
        assert!((t.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn map_numbers() {
        assert_eq!(map_of(Path::new("/x/m10v11p5s3.hdf5")), Some(10));
        assert_eq!(map_of(Path::new("m2v3p1s0.hdf5")), Some(2));
        assert_eq!(map_of(Path::new("other.hdf5")), None);
    }

    /// A denser lidar's cloud (60 000 points) widens the slots; every cloud reads back whole, the
    /// raw pair through the split reader as well.
    #[test]
    fn wide_clouds_widen_the_slots_and_read_back() {
        let dir = std::env::temp_dir().join(format!("fastreg-codd-wide-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let cloud = |n: usize, z: f32| -> Vec<Point> {
            (0..n).map(|i| Point::new(1.0 + (i % 300) as f32 * 0.1, 1.0 + (i / 300) as f32 * 0.1, z, 0.5)).collect()
        };
        let s = Snippet {
            clouds: vec![vec![cloud(60_000, 1.0), cloud(1_000, 2.0)]],
            lidar_pose: vec![vec![[0.0; 6], [5.0, 0.0, 0.0, 0.0, 0.0, 0.0]]],
            vehicle_bbox: vec![vec![[0.0; 8]; 2]],
            pedestrian_bbox: vec![vec![]],
        };
        let path = dir.join("m1v2p0s0.hdf5");
        write_snippet(&path, &s).expect("write");
        let f = CoddFile::open(&path).expect("open");
        let frame = f.read_frame(0).expect("frame");
        assert_eq!((frame[0].len(), frame[1].len()), (60_000, 1_000));
        let split = crate::split::Split::load(&dir).expect("split");
        let mut r = crate::split::Reader::with_cache(&split, 0.3, usize::MAX);
        let (src, tgt, gt) = r.raw_clouds(0).expect("raw pair");
        assert_eq!((src.len(), tgt.len()), (60_000, 1_000));
        assert!((gt.translation.vector.x + 5.0).abs() < 1e-4, "{gt}");
        // the second read comes from memory, the same clouds
        assert_eq!(r.raw_clouds(0).expect("again").0, src);
        assert!(r.cached_bytes() > 0);
        std::fs::remove_dir_all(&dir).ok();
    }
}
