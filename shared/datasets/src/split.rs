//! Reading the pairs of a CODD-layout split (training, validation and evaluation share it).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{PointCloud, Pose};

use crate::codd::{CoddFile, Pair, pairs};
use crate::{Error, Result};

fn file_error(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::File { path: path.to_path_buf(), what: what.to_string() }
}

/// Every pair of a split: (file index, pair).
#[derive(Debug)]
pub struct Split {
    pub files: Vec<PathBuf>,
    pub pairs: Vec<(usize, Pair)>,
}

impl Split {
    /// The `.hdf5` / `.h5` snippets of `dir`, in name order, and every pair of each.
    pub fn load(dir: &Path) -> Result<Self> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| file_error(dir, format!("reading the folder: {e}")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "hdf5" || e == "h5"))
            .collect();
        files.sort();
        let mut out = Vec::new();
        for (i, f) in files.iter().enumerate() {
            let c = CoddFile::open(f)?;
            out.extend(pairs(&c)?.into_iter().map(|p| (i, p)));
        }
        if out.is_empty() {
            return Err(file_error(dir, "no pairs (expected CODD-layout .hdf5 snippets)"));
        }
        Ok(Self { files, pairs: out })
    }
}

/// Reads one pair's two voxelised clouds, keeping voxelised clouds in memory up to a byte budget so
/// that later epochs skip the HDF5 decoding (a cloud is the same bits either way: the yaw is applied
/// after voxelisation).
#[derive(Debug)]
pub struct Reader<'a> {
    split: &'a Split,
    open: HashMap<usize, CoddFile>,
    voxel: f64,
    /// (file, frame, vehicle) → voxelised cloud.
    cache: HashMap<(usize, usize, usize), PointCloud>,
    /// The same for [`Reader::raw_clouds`] (one budget for both).
    raw: HashMap<(usize, usize, usize), PointCloud>,
    budget: usize,
    used: usize,
}

impl<'a> Reader<'a> {
    /// A reader without a cache.
    pub fn new(split: &'a Split, voxel: f64) -> Self {
        Self::with_cache(split, voxel, 0)
    }

    /// A reader that keeps up to `budget` bytes of voxelised clouds.
    pub fn with_cache(split: &'a Split, voxel: f64, budget: usize) -> Self {
        Self { split, open: HashMap::new(), voxel, cache: HashMap::new(), raw: HashMap::new(), budget, used: 0 }
    }

    /// Pairs in the split.
    pub fn len(&self) -> usize {
        self.split.pairs.len()
    }

    /// Bytes of clouds held.
    pub fn cached_bytes(&self) -> usize {
        self.used
    }

    /// Whether the split has no pairs (never, for a loaded split).
    pub fn is_empty(&self) -> bool {
        self.split.pairs.is_empty()
    }

    /// The voxel size (m) of [`Reader::clouds`].
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    fn frame(&mut self, fi: usize, frame: usize) -> Result<Vec<PointCloud>> {
        if !self.open.contains_key(&fi) {
            if self.open.len() > 16 {
                self.open.clear();
            }
            self.open.insert(fi, CoddFile::open(&self.split.files[fi])?);
        }
        self.open[&fi].read_frame(frame)
    }

    /// Pair `k`'s clouds as recorded, each in its sensor's frame (not voxelised; kept within the budget),
    /// and `target_from_source`: what augmentation for sensor traits starts from.
    pub fn raw_clouds(&mut self, k: usize) -> Result<(PointCloud, PointCloud, Pose)> {
        let Some(&(fi, ref p)) = self.split.pairs.get(k) else {
            return Err(Error::Invalid(format!("pair {k} of a split of {}", self.split.pairs.len())));
        };
        let (frame, source, target, gt) = (p.frame, p.source, p.target, p.target_from_source);
        if let (Some(s), Some(t)) = (self.raw.get(&(fi, frame, source)), self.raw.get(&(fi, frame, target))) {
            return Ok((s.clone(), t.clone(), gt));
        }
        let mut clouds = self.frame(fi, frame)?;
        if source >= clouds.len() || target >= clouds.len() {
            let path = &self.split.files[fi];
            return Err(file_error(path, format!("frame {frame} has {} clouds, pair {source}→{target}", clouds.len())));
        }
        // the frame's other clouds serve its other pairs: keep what the budget allows
        for (v, c) in clouds.iter().enumerate() {
            let bytes = c.points.len() * std::mem::size_of::<fastreg_registration::Point>();
            if self.used + bytes <= self.budget && !self.raw.contains_key(&(fi, frame, v)) {
                self.raw.insert((fi, frame, v), c.clone());
                self.used += bytes;
            }
        }
        let t = std::mem::take(&mut clouds[target]);
        let s = std::mem::take(&mut clouds[source]);
        if s.is_empty() || t.is_empty() {
            let path = &self.split.files[fi];
            return Err(file_error(path, format!("frame {frame} pair {source}→{target}: empty cloud")));
        }
        Ok((s, t, gt))
    }

    /// Pair `k`'s voxelised source and target clouds and `target_from_source`.
    pub fn clouds(&mut self, k: usize) -> Result<(PointCloud, PointCloud, Pose)> {
        let Some((fi, p)) = self.split.pairs.get(k) else {
            return Err(Error::Invalid(format!("pair {k} of a split of {}", self.split.pairs.len())));
        };
        let (ks, kt) = ((*fi, p.frame, p.source), (*fi, p.frame, p.target));
        if let (Some(s), Some(t)) = (self.cache.get(&ks), self.cache.get(&kt)) {
            return Ok((s.clone(), t.clone(), p.target_from_source));
        }
        let path = &self.split.files[*fi];
        let frame = self.frame(*fi, p.frame)?;
        let s = voxel_downsample(&frame[p.source], self.voxel)?;
        let t = voxel_downsample(&frame[p.target], self.voxel)?;
        if s.is_empty() || t.is_empty() {
            return Err(file_error(path, format!("frame {} pair {}→{}: empty cloud", p.frame, p.source, p.target)));
        }
        for (key, c) in [(ks, &s), (kt, &t)] {
            let bytes = c.points.len() * std::mem::size_of::<fastreg_registration::Point>();
            if self.used + bytes <= self.budget && !self.cache.contains_key(&key) {
                self.cache.insert(key, c.clone());
                self.used += bytes;
            }
        }
        Ok((s, t, p.target_from_source))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codd::write_snippet;
    use crate::sim::snippet::{SnippetConfig, simulate};
    use crate::sim::town::{Town, TownStyle};

    /// Cached clouds are the clouds the file gives; once cached, a pair no longer needs the file, and
    /// the budget is respected.
    #[test]
    fn cached_clouds_equal_the_file_and_respect_the_budget() {
        let dir = std::env::temp_dir().join(format!("fastreg-reader-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let town = Town::generate(TownStyle::Suburb, 5, 150.0);
        let cfg = SnippetConfig { frames: 1, vehicles: Some(4), pedestrians: Some(1), seed: 3, ..Default::default() };
        write_snippet(&dir.join("m1v4p1s3.hdf5"), &simulate(&town, &cfg, &|_| {})).expect("snippet");
        let split = Split::load(&dir).expect("split");
        assert!(!split.pairs.is_empty(), "the snippet has pairs");
        let (mut plain, mut cached) = (Reader::new(&split, 0.3), Reader::with_cache(&split, 0.3, usize::MAX));
        let mut tiny = Reader::with_cache(&split, 0.3, 1000);
        let mut first = Vec::new();
        for k in 0..split.pairs.len() {
            let (a, b) = (plain.clouds(k).expect("plain"), cached.clouds(k).expect("cached"));
            assert_eq!((&a.0.points, &a.1.points), (&b.0.points, &b.1.points), "pair {k}");
            tiny.clouds(k).expect("tiny");
            first.push(a);
        }
        assert!(cached.cached_bytes() > 0 && tiny.cached_bytes() <= 1000);
        std::fs::remove_dir_all(&dir).expect("remove");
        for (k, a) in first.iter().enumerate() {
            let again = cached.clouds(k).expect("served from memory");
            assert_eq!((&a.0.points, &a.1.points, a.2), (&again.0.points, &again.1.points, again.2), "pair {k}");
        }
        assert!(Reader::new(&split, 0.3).clouds(0).is_err(), "without a cache the file is needed");
    }
}
