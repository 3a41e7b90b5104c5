//! Reading the pairs of a CODD-layout split (training, validation and evaluation share it).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastreg_datasets::codd::{CoddFile, Pair, pairs};
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{PointCloud, Pose};

/// Every pair of a split: (file index, pair).
pub struct Split {
    pub files: Vec<PathBuf>,
    pub pairs: Vec<(usize, Pair)>,
}

impl Split {
    pub fn load(dir: &Path) -> Result<Self> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "hdf5" || e == "h5"))
            .collect();
        files.sort();
        let mut out = Vec::new();
        for (i, f) in files.iter().enumerate() {
            let c = CoddFile::open(f).with_context(|| format!("opening {}", f.display()))?;
            out.extend(pairs(&c)?.into_iter().map(|p| (i, p)));
        }
        if out.is_empty() {
            bail!("{}: no pairs (expected CODD-layout .hdf5 snippets)", dir.display());
        }
        Ok(Self { files, pairs: out })
    }
}

/// Reads one pair's two voxelised clouds.
pub struct Reader<'a> {
    split: &'a Split,
    open: HashMap<usize, CoddFile>,
    voxel: f64,
}

impl<'a> Reader<'a> {
    pub fn new(split: &'a Split, voxel: f64) -> Self {
        Self { split, open: HashMap::new(), voxel }
    }

    pub fn clouds(&mut self, k: usize) -> Result<(PointCloud, PointCloud, Pose)> {
        let (fi, p) = &self.split.pairs[k];
        let path = &self.split.files[*fi];
        if !self.open.contains_key(fi) {
            if self.open.len() > 16 {
                self.open.clear();
            }
            self.open.insert(*fi, CoddFile::open(path)?);
        }
        let f = &self.open[fi];
        let frame = f.read_frame(p.frame).with_context(|| format!("{} frame {}", path.display(), p.frame))?;
        let s = voxel_downsample(&frame[p.source], self.voxel)?;
        let t = voxel_downsample(&frame[p.target], self.voxel)?;
        if s.is_empty() || t.is_empty() {
            bail!("{} frame {} pair {}→{}: empty cloud", path.display(), p.frame, p.source, p.target);
        }
        Ok((s, t, p.target_from_source))
    }
}
