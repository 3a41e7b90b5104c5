//! The training protocol (semantics §5): the official recipe's epoch loop over CODD-layout snippets,
//! checkpoints that resume exactly, validation through the inference pipeline, BN re-estimation
//! for averaged weights, and CSV logs. What a caller shows (progress, curves) comes through
//! [`Observer`].
//!
//! Determinism: epoch e visits the pairs in the order of a seeded shuffle of (seed, e), and every
//! cloud's yaw is drawn from (seed, e, pair, side); so a checkpoint needs only the weights, Adam's
//! state and the position (epoch, batch) to continue exactly.

use std::path::{Path, PathBuf};

use fastreg_datasets::split::{Reader, Split};
use fastreg_network::train::config::TrainConfig;
use fastreg_network::train::model::{Arch, AttentionMode, LossConfig, PreparedPair, TrainModel, ground_truth};
use fastreg_network::train::ops::match_loss;
use fastreg_network::weights::Weights;
use fastreg_network::{FastReg, Network, pipeline::FastRegConfig};
use fastreg_registration::metrics::{is_success, rotation_error_deg, translation_error};
use fastreg_registration::rng::{SplitMix, splitmix64 as mix};
use fastreg_registration::transform::yaw;
use fastreg_registration::voxel::voxel_downsample;
use fastreg_registration::{PointCloud, Pose};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Network(#[from] fastreg_network::Error),
    #[error(transparent)]
    Dataset(#[from] fastreg_datasets::Error),
    #[error(transparent)]
    Registration(#[from] fastreg_registration::Error),
    #[error("{path}: {what}")]
    File { path: PathBuf, what: String },
    #[error("checkpoint {path}: {what}")]
    Checkpoint { path: PathBuf, what: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

fn file_error(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::File { path: path.to_path_buf(), what: e.to_string() }
}

fn config_text(cfg: &TrainConfig) -> Result<String> {
    toml::to_string(cfg).map_err(|e| Error::Invalid(format!("training settings: {e}")))
}

fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut r = SplitMix::new(mix(seed ^ mix(epoch as u64 + 1)));
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, r.below(i + 1));
    }
    v
}

/// A training pair with its random yaws applied: `p' = Rz(y)·p`, `T' = R1 · T · R0⁻¹` (semantics §5).
fn augmented(reader: &mut Reader<'_>, arch: &Arch, cfg: &TrainConfig, epoch: usize, k: usize) -> Result<PreparedPair> {
    let (s, t, gt) = augmented_clouds(reader, cfg, epoch, k)?;
    let is: Vec<f32> = s.points.iter().map(|p| p.intensity).collect();
    let it: Vec<f32> = t.points.iter().map(|p| p.intensity).collect();
    Ok(PreparedPair::new(arch, (&s.xyz(), &is), (&t.xyz(), &it), &gt, cfg.gt_radius)?)
}

/// `target_from_source` once the source's sensor sits `dz_s` higher and the target's `dz_t`: each
/// cloud moves by `d = (0, 0, −dz)`, so `T ← Tr(d_t) · T · Tr(−d_s)`.
fn raised(gt: &Pose, dz_s: f64, dz_t: f64) -> Pose {
    let lift = |dz: f64| Pose::translation(0.0, 0.0, -dz);
    lift(dz_t) * gt * lift(dz_s).inverse()
}

/// Pair `k`'s voxelised clouds as epoch `epoch` trains on them, and their `target_from_source`.
///
/// With sensor-trait augmentation on, each raw cloud first goes through [`augment::sensor_traits`]
/// (its own draw of (seed, epoch, pair, side)), then voxelisation, and the truth follows a raised
/// sensor ([`raised`]). Then the yaws.
fn augmented_clouds(
    reader: &mut Reader<'_>,
    cfg: &TrainConfig,
    epoch: usize,
    k: usize,
) -> Result<(PointCloud, PointCloud, Pose)> {
    let (s, t, gt) = if cfg.augment.enabled() {
        let (s, t, gt) = reader.raw_clouds(k)?;
        let draw = |side: u64| SplitMix::new(mix(cfg.seed ^ mix((epoch as u64) << 32 ^ k as u64) ^ 0xa06e ^ side));
        let (s, a_s) = augment::sensor_traits(&s, &cfg.augment, &mut draw(1));
        let (t, a_t) = augment::sensor_traits(&t, &cfg.augment, &mut draw(2));
        let gt = raised(&gt, a_s.mount_dz_m, a_t.mount_dz_m);
        let v = |c: &PointCloud| -> Result<PointCloud> {
            let c = voxel_downsample(c, reader.voxel())?;
            if c.is_empty() {
                return Err(Error::Invalid(format!("pair {k}: a cloud is empty after augmentation")));
            }
            Ok(c)
        };
        (v(&s)?, v(&t)?, gt)
    } else {
        reader.clouds(k)?
    };
    let mut r = SplitMix::new(mix(cfg.seed ^ mix((epoch as u64) << 32 ^ k as u64) ^ 0x5eed));
    let sigma = cfg.yaw_sigma_deg.to_radians();
    let (r0, r1) = (yaw(r.normal() * sigma), yaw(r.normal() * sigma));
    Ok((s.transformed(&r0), t.transformed(&r1), r1 * gt * r0.inverse()))
}

/// Re-estimates BatchNorm running statistics of `w` from `batches` training batches of `DATA/train`,
/// as the cumulative mean of the batch statistics (SWA's `update_bn`: the running statistics of
/// averaged weights are not the average of the running statistics). Batches follow epoch 0's order
/// with its augmentation; the weights are not changed. Returns the weights with the new statistics.
pub fn recalibrate_bn(
    w: &Weights,
    data: &Path,
    batches: usize,
    cfg: &TrainConfig,
    warn: &mut dyn FnMut(String),
) -> Result<Weights> {
    let arch = Arch::official(AttentionMode::of_weights(w)?);
    let mut model = TrainModel::<f32>::from_weights(arch.clone(), w)?;
    let train = Split::load(&data.join("train"))?;
    let order = epoch_order(train.pairs.len(), cfg.seed, 0);
    if order.len() < cfg.batch || batches == 0 {
        return Err(Error::Invalid(format!(
            "BN recalibration: {} training pairs, {batches} batches of {}: nothing to run",
            order.len(),
            cfg.batch
        )));
    }
    let mut reader = Reader::with_cache(&train, cfg.voxel, 0);
    let loss_cfg = LossConfig { temperature: cfg.temperature, lambda: cfg.lambda, ..Default::default() };
    let mut done = 0usize;
    for chunk in order.chunks_exact(cfg.batch).take(batches) {
        let batch: Vec<PreparedPair> = chunk
            .iter()
            .filter_map(|&k| match augmented(&mut reader, &arch, cfg, 0, k) {
                Ok(p) => Some(p),
                Err(e) => {
                    warn(format!("skipping training pair {k}: {e}"));
                    None
                }
            })
            .collect();
        // the forward pass in training mode gives the batch statistics
        if let Some(out) = model.forward_stats(&batch, &loss_cfg) {
            model.apply_stats(&out.stats, 1.0 / (done + 1) as f64);
            done += 1;
        }
    }
    if done == 0 {
        return Err(Error::Invalid("BN recalibration: no batch had a ground-truth correspondence".into()));
    }
    let mut out = model.to_weights();
    out.metadata = w.metadata.clone();
    out.metadata.insert("fastreg.bn_recalibrated".into(), format!("{done} batches of {}", cfg.batch));
    Ok(out)
}

pub mod augment;
mod run;
mod state;

pub use run::{BatchEvent, Observer, Outcome, RunInfo, Trainer};
pub use state::{LogRow, State};

/// Validation on eval-mode weights through the inference pipeline: the official loss, match accuracy
/// and recall (TE < 0.6 m, RE < 5°) over an evenly spread subset.
pub fn validate(model: &TrainModel<f32>, reader: &mut Reader<'_>, cfg: &TrainConfig) -> Result<(f64, f64, f64)> {
    let net = Network::from_weights(&model.to_weights())?;
    let fr = FastReg::new(net, FastRegConfig { voxel: cfg.voxel, ..Default::default() });
    let n = reader.len();
    let take = if cfg.val_pairs == 0 { n } else { cfg.val_pairs.min(n) };
    let (mut loss, mut w, mut correct, mut pos, mut ok) = (0.0, 0.0, 0usize, 0usize, 0usize);
    for i in 0..take {
        let k = i * n / take;
        let (s, t, gt) = reader.clouds(k)?;
        let (es, et) = rayon::join(|| fr.encode(&s), || fr.encode(&t));
        let (es, et) = (es?, et?);
        let cross = fr.net.cross_attention(&es.features, &et.features);
        let (f0, f1) =
            (fastreg_network::matching::l2_normalise(&cross.src), fastreg_network::matching::l2_normalise(&cross.tgt));
        let g = ground_truth(&es.keypoints, &et.keypoints, &gt, cfg.gt_radius);
        if let Some((l, _, np)) = match_loss(&f0, &f1, 128, &g, cfg.temperature as f32, cfg.lambda as f32, false) {
            loss += f64::from(l) * np as f64;
            w += np as f64;
            let (m, _) = fastreg_network::matching::argmax_matches(&f0, &f1);
            correct += g.iter().zip(&m).filter(|(g, m)| **g == Some(**m)).count();
            pos += np;
        }
        let r = fr.register_encoded(&es, &et)?;
        ok += usize::from(is_success(
            translation_error(&r.target_from_source, &gt),
            rotation_error_deg(&r.target_from_source, &gt),
        ));
    }
    Ok((loss / w.max(1.0), correct as f64 / pos.max(1) as f64, ok as f64 / take.max(1) as f64))
}

/// Keeps freed memory in the process: training allocates and frees the same gigabyte-sized buffers
/// every batch, and glibc's default (mmap above 32 MB, returned on free) makes the kernel zero fresh
/// pages each time (a fifth of the run time, measured with perf).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before the training threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_datasets::sim::snippet::{SnippetConfig, simulate};
    use fastreg_datasets::sim::town::Town;
    use fastreg_datasets::sim::{TOWN_HALF, map_style};
    use fastreg_network::train::config::SensorAugment;
    use fastreg_registration::KdIndex;
    use fastreg_registration::metrics::overlap_ratio_indexed;

    /// The share of `s` within 0.3 m of `t` once moved by `t_from_s`.
    fn overlap(s: &PointCloud, t: &PointCloud, t_from_s: &Pose) -> f64 {
        overlap_ratio_indexed(&s.xyz(), &KdIndex::new(&t.xyz()), t_from_s, 0.3)
    }

    /// Augmented pairs keep their ground truth: raised sensors, thinned rings, a cropped field of
    /// view, dropout and noise leave the pair overlapping under the moved `target_from_source`
    /// about as much as the plain pair (and not at all under the plain one, for a 1–2 m mount).
    #[test]
    fn augmented_pairs_keep_their_ground_truth() {
        let dir = std::env::temp_dir().join(format!("fastreg-train-aug-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let town = Town::generate(map_style(3), 3, TOWN_HALF);
        let scfg = SnippetConfig {
            frames: 1,
            vehicles: Some(4),
            pedestrians: Some(0),
            spawn_radius: 12.0,
            ..Default::default()
        };
        let snip = simulate(&town, &scfg, &|_| {});
        fastreg_datasets::codd::write_snippet(&dir.join("m3v4p0s0.hdf5"), &snip).expect("write");
        let split = Split::load(&dir).expect("split");
        let mut reader = Reader::new(&split, 0.3);
        let plain = TrainConfig::default();
        let aug = SensorAugment {
            thin_p: 1.0,
            fov_crop_p: 1.0,
            fov_crop_max: 0.3,
            dropout_max: 0.3,
            noise_max_m: 0.02,
            mount_min_m: 1.0,
            mount_max_m: 2.0,
            ..Default::default()
        };
        let cfg = TrainConfig { augment: aug, ..TrainConfig::default() };
        for k in 0..reader.len().min(3) {
            let (s0, t0, g0) = augmented_clouds(&mut reader, &plain, 0, k).expect("plain pair");
            let (s1, t1, g1) = augmented_clouds(&mut reader, &cfg, 0, k).expect("augmented pair");
            assert!(s1.len() < s0.len() && t1.len() < t0.len(), "augmentation thinned nothing");
            let (o0, o1) = (overlap(&s0, &t0, &g0), overlap(&s1, &t1, &g1));
            assert!(o0 > 0.2, "pair {k}: plain overlap {o0}");
            assert!(o1 > 0.5 * o0, "pair {k}: augmented overlap {o1} against {o0}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Raising the source's sensor by 1.5 m and the target's by 0.25 m: the moved truth maps the
    /// lowered source points onto the lowered target points.
    #[test]
    fn raised_sensors_move_the_truth() {
        let gt = fastreg_registration::transform::from_translation_rotvec([4.0, -2.0, 0.3], [0.02, -0.01, 0.7]);
        let (dz_s, dz_t) = (1.5, 0.25);
        let moved = raised(&gt, dz_s, dz_t);
        for p in [[1.0, 2.0, 3.0], [-10.0, 4.0, -1.5], [20.0, 0.0, 0.0]] {
            let ps = nalgebra::Point3::new(p[0], p[1], p[2]);
            let pt = gt * ps;
            let (ps2, pt2) = (ps - nalgebra::Vector3::z() * dz_s, pt - nalgebra::Vector3::z() * dz_t);
            assert!((moved * ps2 - pt2).norm() < 1e-9);
            assert!((gt * ps2 - pt2).norm() > 0.5, "the plain truth would still fit");
        }
    }
}
