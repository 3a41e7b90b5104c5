//! A folder of cast sweeps, so that a long simulated drive is cast once (slower than real time on a
//! small machine) and then streamed from disk at sensor rate.
//!
//! One file per (frame, vehicle): the magic `FRS2`, the header's length (u32 LE), the header
//! ([`SweepHeader`], bincode 2 over serde: the drive's key, frame, vehicle, point count and step),
//! then per point x, y, z as i16 in steps of [`STEP_M`] in the lidar frame (a reach of ±163 m per
//! axis, beyond the lidar's 100 m) and the intensity as u16 over [0, 1]: 8 bytes a point, half of
//! f32 KITTI `.bin`. The rounding (at most 2.5 mm per axis) is far below the 0.3 m voxel the fleet
//! registers at. A file whose header names another drive, frame or vehicle is refused.

use std::path::{Path, PathBuf};

use fastreg_registration::Point;

use crate::{Error, Result};

const MAGIC: &[u8; 4] = b"FRS2";
/// The largest header read (a key is a short name).
const MAX_HEADER: usize = 1024;

/// What a sweep file says it holds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepHeader {
    /// The drive's cache key (its town, seed, vehicles, rate and length).
    pub key: String,
    pub frame: u64,
    pub vehicle: u32,
    pub points: u32,
    /// The coordinate step (m).
    pub step_m: f32,
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_little_endian().with_fixed_int_encoding().with_limit::<MAX_HEADER>()
}
/// Coordinate step (m).
pub const STEP_M: f32 = 0.005;
/// The reach of an i16 coordinate (m).
const REACH_M: f32 = STEP_M * i16::MAX as f32;

/// The sweeps of one drive (`key` names its town, seed, vehicles, rate and length).
#[derive(Clone, Debug)]
pub struct SweepCache {
    dir: PathBuf,
    key: String,
}

impl SweepCache {
    pub fn new(root: &Path, key: &str) -> Self {
        Self { dir: root.join(key), key: key.to_string() }
    }

    fn header(&self, frame: usize, vehicle: usize, points: usize) -> SweepHeader {
        SweepHeader {
            key: self.key.clone(),
            frame: frame as u64,
            vehicle: vehicle as u32,
            points: points as u32,
            step_m: STEP_M,
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, frame: usize, vehicle: usize) -> PathBuf {
        self.dir.join(format!("{frame:06}_{vehicle:02}.frs"))
    }

    /// The sweep, or `None` when it is not cached; a damaged file is an error naming it.
    pub fn read(&self, frame: usize, vehicle: usize) -> Result<Option<Vec<Point>>> {
        let path = self.path(frame, vehicle);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::File { path, what: e.to_string() }),
        };
        let (h, points) = decode(&bytes).map_err(|what| Error::File { path: path.clone(), what })?;
        let want = self.header(frame, vehicle, points.len());
        if h != want {
            let what = format!("holds {h:?}, expected {want:?}");
            return Err(Error::File { path, what });
        }
        Ok(Some(points))
    }

    /// Writes the sweep (atomically: a reader sees the whole file or none).
    pub fn write(&self, frame: usize, vehicle: usize, points: &[Point]) -> Result<()> {
        let io = |e: std::io::Error| Error::File { path: self.dir.clone(), what: e.to_string() };
        std::fs::create_dir_all(&self.dir).map_err(io)?;
        let path = self.path(frame, vehicle);
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        let bytes = encode(&self.header(frame, vehicle, 0), points);
        std::fs::write(&tmp, bytes).map_err(io)?;
        std::fs::rename(&tmp, &path).map_err(io)
    }
}

fn quantise(v: f32) -> Option<i16> {
    (v.is_finite() && v.abs() < REACH_M).then(|| (v / STEP_M).round() as i16)
}

/// Points beyond the codec's reach (±163 m per axis) or not finite are left out; the header's point
/// count is set to those kept.
pub fn encode(header: &SweepHeader, points: &[Point]) -> Vec<u8> {
    let kept: Vec<([i16; 3], u16)> = points
        .iter()
        .filter_map(|p| {
            let i = (p.intensity.clamp(0.0, 1.0) * f32::from(u16::MAX)).round() as u16;
            Some(([quantise(p.x)?, quantise(p.y)?, quantise(p.z)?], i))
        })
        .collect();
    let h = SweepHeader { points: kept.len() as u32, ..header.clone() };
    // a header of a short key fits the limit; an encoding error leaves an empty header, refused on read
    let hb = bincode::serde::encode_to_vec(&h, config()).unwrap_or_default();
    let mut out = Vec::with_capacity(8 + hb.len() + 8 * kept.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(hb.len() as u32).to_le_bytes());
    out.extend_from_slice(&hb);
    for (q, i) in kept {
        for c in q {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&i.to_le_bytes());
    }
    out
}

/// The header and the points of a sweep file; what is wrong with it otherwise.
pub fn decode(bytes: &[u8]) -> std::result::Result<(SweepHeader, Vec<Point>), String> {
    if bytes.len() < 8 || &bytes[..4] != MAGIC {
        return Err("not a sweep file (magic FRS2)".into());
    }
    let hl = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    if hl > MAX_HEADER || 8 + hl > bytes.len() {
        return Err(format!("a header of {hl} bytes in a file of {}", bytes.len()));
    }
    let (h, used): (SweepHeader, usize) =
        bincode::serde::decode_from_slice(&bytes[8..8 + hl], config()).map_err(|e| format!("header: {e}"))?;
    if used != hl || h.step_m != STEP_M {
        return Err(format!("header: {used} of {hl} bytes read, step {} m (this build reads {STEP_M} m)", h.step_m));
    }
    let n = h.points as usize;
    let body = &bytes[8 + hl..];
    if n.checked_mul(8) != Some(body.len()) {
        return Err(format!("{n} points need {} bytes, the file has {}", n.saturating_mul(8), body.len()));
    }
    let v = |c: &[u8]| f32::from(i16::from_le_bytes([c[0], c[1]])) * STEP_M;
    let points = body
        .chunks_exact(8)
        .map(|c| {
            Point::new(
                v(&c[0..2]),
                v(&c[2..4]),
                v(&c[4..6]),
                f32::from(u16::from_le_bytes([c[6], c[7]])) / f32::from(u16::MAX),
            )
        })
        .collect();
    Ok((h, points))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_within_half_a_step_and_damage_is_named() {
        let pts = vec![Point::new(1.2345, -60.0, 3.0, 0.5), Point::new(-0.001, 0.0, 99.9, 1.0)];
        let h = SweepHeader { key: "k".into(), frame: 3, vehicle: 1, points: 0, step_m: STEP_M };
        let (hb, back) = decode(&encode(&h, &pts)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(hb, SweepHeader { points: 2, ..h.clone() });
        assert_eq!(back.len(), 2);
        for (a, b) in pts.iter().zip(&back) {
            for (x, y) in [(a.x, b.x), (a.y, b.y), (a.z, b.z)] {
                assert!((x - y).abs() <= STEP_M / 2.0 + 1e-6, "{x} vs {y}");
            }
            assert!((a.intensity - b.intensity).abs() < 1e-4);
        }
        // out of reach and NaN points are left out, not wrapped
        let odd = vec![Point::new(170.0, 0.0, 0.0, 0.1), Point::new(f32::NAN, 0.0, 0.0, 0.1), pts[0]];
        assert_eq!(decode(&encode(&h, &odd)).map(|d| d.1.len()), Ok(1));
        let mut bad = encode(&h, &pts);
        bad.pop();
        assert!(decode(&bad).is_err_and(|e| e.contains("need")));
        assert!(decode(b"FRS").is_err());
        let dir = std::env::temp_dir().join(format!("fastreg-sweeps-{}", std::process::id()));
        let cache = SweepCache::new(&dir, "k");
        assert!(cache.read(0, 0).is_ok_and(|s| s.is_none()));
        assert!(cache.write(3, 1, &pts).is_ok());
        assert_eq!(cache.read(3, 1).ok().flatten().map(|s| s.len()), Some(2));
        // a file of another frame or drive in this one's place is refused, naming what it holds
        assert!(std::fs::copy(cache.dir().join("000003_01.frs"), cache.dir().join("000005_01.frs")).is_ok());
        assert!(cache.read(5, 1).is_err_and(|e| e.to_string().contains("frame: 3")));
        let other = SweepCache::new(&dir, "other");
        assert!(other.write(3, 1, &pts).is_ok());
        assert!(std::fs::copy(other.dir().join("000003_01.frs"), cache.dir().join("000006_01.frs")).is_ok());
        assert!(cache.read(6, 1).is_err_and(|e| e.to_string().contains("\"other\"")));
        assert!(std::fs::write(cache.dir().join("000004_01.frs"), b"junk").is_ok());
        assert!(cache.read(4, 1).is_err_and(|e| e.to_string().contains("000004_01.frs")));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
