//! The cross-sensor matrix: the same scenes rendered once per lidar (`ROOT/<sensor>/<split>/`, each
//! folder what `fastreg simulate --sensors <sensor>` writes for the same towns and seeds), and every
//! pair registered with its source from one sensor's rendering and its target from another's.
//!
//! A vehicle's mount height depends on the snippet's seed only, so the renderings share every lidar
//! pose and therefore every pair and its ground truth; [`SensorSets::load`] checks that they do.
//! Each cloud is encoded once per sensor and reused for every combination.

use std::path::{Path, PathBuf};

use fastreg_datasets::split::{Reader, Split};
use fastreg_network::{EncodedCloud, FastReg};
use fastreg_registration::metrics::{
    OVERLAP_GAMMA, is_success, overlap_ratio_indexed, rotation_error_deg, translation_error,
};
use fastreg_registration::{KdIndex, PointCloud};
use serde::Serialize;

use crate::{Error, PairId, Result};

/// One rendering of the scenes per sensor, in the order given.
#[derive(Debug)]
pub struct SensorSets {
    pub names: Vec<String>,
    pub splits: Vec<Split>,
}

impl SensorSets {
    /// `root/<name>/<split>` for every name; the renderings must hold the same snippets and pairs
    /// with the same ground truth (within 1 mm and 0.01°: they are float32 poses of one drive).
    pub fn load(root: &Path, names: &[String], split: &str) -> Result<Self> {
        if names.is_empty() {
            return Err(Error::Invalid("the cross-sensor matrix needs at least one sensor".into()));
        }
        let mut splits = Vec::new();
        for n in names {
            splits.push(Split::load(&root.join(n).join(split))?);
        }
        let file_names = |s: &Split| -> Vec<String> {
            s.files.iter().map(|f| f.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string()).collect()
        };
        let (first, first_files) = (&splits[0], file_names(&splits[0]));
        for (n, s) in names.iter().zip(&splits).skip(1) {
            let dir: PathBuf = root.join(n).join(split);
            if file_names(s) != first_files {
                return Err(Error::Invalid(format!(
                    "{}: its snippets are not {}'s ({} against {} files): render the same towns and seeds",
                    dir.display(),
                    names[0],
                    s.files.len(),
                    first.files.len()
                )));
            }
            if s.pairs.len() != first.pairs.len() {
                return Err(Error::Invalid(format!(
                    "{}: {} pairs, {} has {}: the lidar poses differ",
                    dir.display(),
                    s.pairs.len(),
                    names[0],
                    first.pairs.len()
                )));
            }
            for ((fa, a), (fb, b)) in first.pairs.iter().zip(&s.pairs) {
                let te = translation_error(&a.target_from_source, &b.target_from_source);
                // not RE, whose clamp floors it at 0.081°
                let re = a.target_from_source.rotation.angle_to(&b.target_from_source.rotation).to_degrees();
                if fa != fb || (a.frame, a.source, a.target) != (b.frame, b.source, b.target) || te > 1e-3 || re > 1e-2
                {
                    return Err(Error::Invalid(format!(
                        "{}: pair {}→{} of frame {} in {} differs from {}'s ({te:.4} m, {re:.4}°)",
                        dir.display(),
                        b.source,
                        b.target,
                        b.frame,
                        first_files[*fb],
                        names[0]
                    )));
                }
            }
        }
        Ok(Self { names: names.to_vec(), splits })
    }

    pub fn pairs(&self) -> usize {
        self.splits[0].pairs.len()
    }
}

/// One (source sensor, target sensor) registration of one pair.
#[derive(Clone, Debug, Serialize)]
pub struct CrossRecord {
    #[serde(flatten)]
    pub id: PairId,
    pub source_sensor: String,
    pub target_sensor: String,
    /// The scene's overlap (semantics §6) in the rendering with the most target points: the same
    /// for every combination of a pair, so that buckets hold the same pairs in every cell.
    pub overlap: f64,
    /// The overlap of these two clouds (a sparse target leaves few source points within γ).
    pub cloud_overlap: f64,
    pub te_m: f64,
    pub re_deg: f64,
    pub success: bool,
    pub inliers: usize,
}

/// Pair `k` under every combination of the sets' sensors: each cloud read and encoded once per
/// sensor, then the pair half for each (source sensor, target sensor).
pub fn cross_pair(fr: &FastReg, sets: &SensorSets, readers: &mut [Reader<'_>], k: usize) -> Result<Vec<CrossRecord>> {
    let (id, p) = PairId::of(&sets.splits[0], k)?;
    let mut clouds: Vec<(PointCloud, PointCloud)> = Vec::new();
    let mut encoded: Vec<(EncodedCloud, EncodedCloud)> = Vec::new();
    for r in readers.iter_mut() {
        let (s, t, _) = r.clouds(k)?;
        let (es, et) = rayon::join(|| fr.encode(&s), || fr.encode(&t));
        encoded.push((es?, et?));
        clouds.push((s, t));
    }
    let gt = p.target_from_source;
    let sources: Vec<Vec<[f32; 3]>> = clouds.iter().map(|(s, _)| s.xyz()).collect();
    let indices: Vec<KdIndex> = clouds.iter().map(|(_, t)| KdIndex::new(&t.xyz())).collect();
    // overlap[a][b]: source of rendering a on target of rendering b
    let overlap: Vec<Vec<f64>> = sources
        .iter()
        .map(|s| indices.iter().map(|t| overlap_ratio_indexed(s, t, &gt, OVERLAP_GAMMA)).collect())
        .collect();
    // the scene's overlap: the pair's in the rendering with the most target points
    let densest = (0..clouds.len()).max_by_key(|&i| clouds[i].1.len()).unwrap_or(0);
    let scene = overlap[densest][densest];
    let mut out = Vec::new();
    for b in 0..clouds.len() {
        for a in 0..clouds.len() {
            let r = fr.register_encoded(&encoded[a].0, &encoded[b].1)?;
            let est = &r.target_from_source;
            let (te, re) = (translation_error(est, &gt), rotation_error_deg(est, &gt));
            out.push(CrossRecord {
                id: id.clone(),
                source_sensor: sets.names[a].clone(),
                target_sensor: sets.names[b].clone(),
                overlap: scene,
                cloud_overlap: overlap[a][b],
                te_m: te,
                re_deg: re,
                success: is_success(te, re),
                inliers: r.ransac.inliers,
            });
        }
    }
    Ok(out)
}

/// One cell of the matrix.
#[derive(Clone, Debug, Serialize)]
pub struct Cell {
    pub source_sensor: String,
    pub target_sensor: String,
    pub pairs: usize,
    pub recall: f64,
    /// Pairs of scene overlap > 0.4 and the recall over them.
    pub pairs_above_04: usize,
    pub recall_above_04: f64,
}

/// The matrix, row by source sensor, from the records.
pub fn matrix(names: &[String], records: &[CrossRecord]) -> Vec<Cell> {
    let mut out = Vec::new();
    for s in names {
        for t in names {
            let rs: Vec<&CrossRecord> =
                records.iter().filter(|r| &r.source_sensor == s && &r.target_sensor == t).collect();
            let above: Vec<&&CrossRecord> = rs.iter().filter(|r| r.overlap > 0.4).collect();
            let share = |n: usize, of: usize| if of == 0 { f64::NAN } else { n as f64 / of as f64 };
            out.push(Cell {
                source_sensor: s.clone(),
                target_sensor: t.clone(),
                pairs: rs.len(),
                recall: share(rs.iter().filter(|r| r.success).count(), rs.len()),
                pairs_above_04: above.len(),
                recall_above_04: share(above.iter().filter(|r| r.success).count(), above.len()),
            });
        }
    }
    out
}
