//! KITTI odometry (semantics §9, the FCGF/DGR protocol the official loader follows): scans
//! `sequences/XX/velodyne/NNNNNN.bin`, camera poses `poses/XX.txt`, calibration
//! `sequences/XX/calib.txt`; pairs at most 10 m apart; train 0-5, validation 6-7, test 8-10.
//!
//! Ground truth for a pair (t0 → t1): `target_from_source = Tr⁻¹ · P(t1)⁻¹ · P(t0) · Tr`, with `P` the
//! camera-0 poses and `Tr` velodyne → camera 0. The official loader then refines it with ICP (0.05 m
//! voxels, 0.2 m, 200 iterations) and composes `M · ΔT` (the FCGF/DGR order, kept so ground truths match
//! their caches); `ΔT · M` is the mathematically consistent order. Both are offered ([`Composition`]).
//! The official code hard-codes one `Tr`; this reader takes each sequence's `calib.txt`.

use std::path::{Path, PathBuf};

use fastreg_registration::icp::{IcpConfig, icp};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{KdIndex, PointCloud, Pose, io, transform};

use crate::{Error, Result};

pub const TRAIN: std::ops::RangeInclusive<u32> = 0..=5;
pub const VAL: std::ops::RangeInclusive<u32> = 6..=7;
pub const TEST: std::ops::RangeInclusive<u32> = 8..=10;
/// Pairs are at most this far apart (m), semantics §9.
pub const MIN_DIST: f64 = 10.0;

/// How the ICP refinement is composed with the pose-derived transform.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Composition {
    /// `M · ΔT`, as the official loader (and FCGF/DGR) do.
    Official,
    /// `ΔT · M`: ΔT was estimated on `M`-moved points, so it applies after `M`.
    Consistent,
}

fn numbers(path: &Path, line_no: usize, text: &str, want: usize) -> Result<Vec<f64>> {
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| Error::File { path: path.into(), what: format!("line {line_no}: `{t}` is not a number") })
        })
        .collect::<Result<_>>()?;
    if v.len() != want {
        return Err(Error::File {
            path: path.into(),
            what: format!("line {line_no}: {} numbers, expected {want}", v.len()),
        });
    }
    Ok(v)
}

fn pose12(path: &Path, line_no: usize, v: &[f64]) -> Result<Pose> {
    let text: Vec<String> = v.iter().map(|x| x.to_string()).collect();
    transform::parse(&text.join(" "))
        .map_err(|e| Error::File { path: path.into(), what: format!("line {line_no}: {e}") })
}

/// `poses/XX.txt`: one 3×4 row-major camera pose per line.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::File { path: path.into(), what: e.to_string() })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| pose12(path, i + 1, &numbers(path, i + 1, l, 12)?))
        .collect()
}

/// `calib.txt`: the `Tr:` line (velodyne → camera 0).
pub fn read_calib(path: &Path) -> Result<Pose> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::File { path: path.into(), what: e.to_string() })?;
    for (i, l) in text.lines().enumerate() {
        if let Some(rest) = l.trim().strip_prefix("Tr:") {
            return pose12(path, i + 1, &numbers(path, i + 1, rest, 12)?);
        }
    }
    Err(Error::File { path: path.into(), what: "no `Tr:` line".into() })
}

/// One sequence of the odometry benchmark.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub id: u32,
    pub dir: PathBuf,
    pub poses: Vec<Pose>,
    pub velo_to_cam: Pose,
}

impl Sequence {
    /// Opens sequence `id` under the data set root (`root/sequences/XX`, `root/poses/XX.txt`).
    pub fn open(root: &Path, id: u32) -> Result<Self> {
        let dir = root.join("sequences").join(format!("{id:02}"));
        let poses = read_poses(&root.join("poses").join(format!("{id:02}.txt")))?;
        let velo_to_cam = read_calib(&dir.join("calib.txt"))?;
        Ok(Self { id, dir, poses, velo_to_cam })
    }

    pub fn scan_path(&self, frame: usize) -> PathBuf {
        self.dir.join("velodyne").join(format!("{frame:06}.bin"))
    }

    pub fn scan(&self, frame: usize) -> Result<PointCloud> {
        Ok(io::read(self.scan_path(frame))?.0)
    }

    /// `Tr⁻¹ · P(t1)⁻¹ · P(t0) · Tr`: source t0, target t1.
    pub fn target_from_source(&self, t0: usize, t1: usize) -> Result<Pose> {
        let (p0, p1) = (self.poses.get(t0), self.poses.get(t1));
        let (Some(p0), Some(p1)) = (p0, p1) else {
            return Err(Error::Invalid(format!(
                "sequence {:02} has {} poses, asked for {t0} and {t1}",
                self.id,
                self.poses.len()
            )));
        };
        Ok(self.velo_to_cam.inverse() * p1.inverse() * p0 * self.velo_to_cam)
    }

    /// The pairs of this sequence (see [`pairs`]).
    pub fn pairs(&self) -> Vec<(usize, usize)> {
        let mut p = pairs(&self.poses, MIN_DIST);
        if self.id == 8 {
            p.retain(|&x| x != (15, 58));
        }
        p
    }

    /// The pose-derived transform refined by ICP as the official loader does.
    pub fn refined(&self, t0: usize, t1: usize, composition: Composition) -> Result<Pose> {
        let m = self.target_from_source(t0, t1)?;
        let s = voxel_downsample(&self.scan(t0)?.transformed(&m), 0.05)?.xyz();
        let t = voxel_downsample(&self.scan(t1)?, 0.05)?.xyz();
        let cfg = IcpConfig { max_correspondence_distance: 0.2, max_iterations: 200, ..Default::default() };
        let d = icp(&s, &KdIndex::new(&t), &Pose::identity(), &cfg)?.target_from_source;
        Ok(match composition {
            Composition::Official => m * d,
            Composition::Consistent => d * m,
        })
    }
}

/// The 3DFeatNet/FCGF pairing rule on camera positions: from frame t, find the first frame in
/// `[t, t+100)` farther than `min_dist`; pair t with the frame just before it (so the pair is at most
/// `min_dist` apart) and continue after that frame; if none is farther, move on to t + 1.
pub fn pairs(poses: &[Pose], min_dist: f64) -> Vec<(usize, usize)> {
    let pos: Vec<_> = poses.iter().map(|p| p.translation.vector).collect();
    let mut out = Vec::new();
    let mut t = 0;
    while t < pos.len() {
        let end = (t + 100).min(pos.len());
        match (t..end).find(|&j| (pos[j] - pos[t]).norm() > min_dist) {
            None => t += 1,
            Some(first) => {
                let next = first - 1;
                out.push((t, next));
                t = next + 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::transform::from_translation_rotvec;

    #[test]
    fn pairing_rule_on_a_straight_drive() {
        // 1 m per frame along z (camera forward): frame 11 is the first beyond 10 m from frame 0.
        let poses: Vec<Pose> = (0..40).map(|i| from_translation_rotvec([0.0, 0.0, i as f64], [0.0; 3])).collect();
        assert_eq!(pairs(&poses, 10.0), vec![(0, 10), (11, 21), (22, 32)]);
        // standing still, then moving: no pair until the window reaches motion
        let mut still: Vec<Pose> = (0..5).map(|_| Pose::identity()).collect();
        still.extend((1..30).map(|i| from_translation_rotvec([0.0, 0.0, 2.0 * i as f64], [0.0; 3])));
        assert_eq!(pairs(&still, 10.0)[0], (0, 9));
    }

    #[test]
    fn sequence_files_and_ground_truth() {
        let root = std::env::temp_dir().join(format!("fastreg-kitti-{}", std::process::id()));
        let seq = root.join("sequences/03");
        std::fs::create_dir_all(seq.join("velodyne")).expect("dirs");
        std::fs::create_dir_all(root.join("poses")).expect("dirs");
        let mut text = String::new();
        for i in 0..30 {
            let p = from_translation_rotvec([0.1 * i as f64, 0.0, 0.8 * i as f64], [0.0, 0.01 * i as f64, 0.0]);
            let r = transform::to_rows(&p);
            text += &r[..3].iter().flatten().map(|v| format!("{v:e}")).collect::<Vec<_>>().join(" ");
            text += "\n";
        }
        std::fs::write(root.join("poses/03.txt"), text).expect("poses");
        std::fs::write(seq.join("calib.txt"), "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n")
            .expect("calib");
        let s = Sequence::open(&root, 3).expect("sequence");
        assert_eq!(s.poses.len(), 30);
        let ps = s.pairs();
        assert_eq!(ps[0], (0, 12));
        let t = s.target_from_source(0, 12).expect("gt");
        // a velodyne point of frame 0, through the world, into frame 12
        let x = nalgebra::Point3::new(5.0, 1.0, -1.0);
        let world = s.poses[0] * (s.velo_to_cam * x);
        let back = s.velo_to_cam.inverse() * (s.poses[12].inverse() * world);
        assert!((t * x - back).norm() < 1e-9);
        // bad files are named errors
        std::fs::write(root.join("poses/04.txt"), "1 2 3\n").expect("write");
        std::fs::create_dir_all(root.join("sequences/04")).expect("dir");
        let e = Sequence::open(&root, 4).expect_err("bad poses");
        assert!(e.to_string().contains("04.txt") && e.to_string().contains("line 1"), "{e}");
    }
}
