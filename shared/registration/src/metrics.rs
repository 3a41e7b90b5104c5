//! Evaluation metrics (semantics §6): translation error, rotation error, recall thresholds, overlap ratio.

use rayon::prelude::*;

use crate::Pose;
use crate::search::{KdIndex, NearestSearch};
use crate::transform::{apply_f32, to_f32_rows};

/// The paper's success thresholds: TE < 0.6 m and RE < 5°.
pub const RECALL_TE: f64 = 0.6;
pub const RECALL_RE_DEG: f64 = 5.0;
/// Overlap threshold γ (m), the voxel size.
pub const OVERLAP_GAMMA: f32 = 0.3;

/// `TE = ‖t_est − t_gt‖₂` (m).
pub fn translation_error(est: &Pose, gt: &Pose) -> f64 {
    (est.translation.vector - gt.translation.vector).norm()
}

/// `RE = acos(clamp((tr(R_estᵀ R_gt) − 1) / 2, −0.999999, 0.999999))` in degrees. The clamp is the
/// official one; it puts a floor of about 0.081° on RE.
pub fn rotation_error_deg(est: &Pose, gt: &Pose) -> f64 {
    let r = est.rotation.to_rotation_matrix().matrix().transpose() * gt.rotation.to_rotation_matrix().matrix();
    ((r.trace() - 1.0) / 2.0).clamp(-0.999_999, 0.999_999).acos().to_degrees()
}

/// Whether a registration counts as a success for recall.
pub fn is_success(te: f64, re_deg: f64) -> bool {
    te < RECALL_TE && re_deg < RECALL_RE_DEG
}

/// One-sided overlap ratio: the fraction of `source` points that, moved by `target_from_source`, have a
/// target point closer than `gamma` (strict). Pass the voxelised (0.3 m) clouds, padding removed.
pub fn overlap_ratio(source: &[[f32; 3]], target: &[[f32; 3]], target_from_source: &Pose, gamma: f32) -> f64 {
    overlap_ratio_indexed(source, &KdIndex::new(target), target_from_source, gamma)
}

/// [`overlap_ratio`] against a target index the caller already has (evaluation builds one per pair
/// for ICP as well).
pub fn overlap_ratio_indexed(
    source: &[[f32; 3]],
    index: &impl NearestSearch,
    target_from_source: &Pose,
    gamma: f32,
) -> f64 {
    if source.is_empty() {
        return 0.0;
    }
    let m = to_f32_rows(target_from_source);
    let g2 = gamma * gamma;
    let hits = source.par_iter().filter(|p| index.nearest_within(apply_f32(&m, **p), g2).is_some()).count();
    hits as f64 / source.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transform::from_translation_rotvec;

    #[test]
    fn errors_and_success() {
        let a = from_translation_rotvec([1.0, 2.0, 3.0], [0.0, 0.0, 0.1]);
        let b = from_translation_rotvec([1.3, 2.4, 3.0], [0.0, 0.0, 0.1 + 3f64.to_radians()]);
        assert!((translation_error(&a, &b) - 0.5).abs() < 1e-12);
        assert!((rotation_error_deg(&a, &b) - 3.0).abs() < 1e-6);
        assert!(is_success(0.5, 3.0));
        assert!(!is_success(0.6, 3.0) && !is_success(0.1, 5.0));
        // clamp floor
        assert!((rotation_error_deg(&a, &a) - 0.081).abs() < 1e-3);
    }

    #[test]
    fn overlap_counts_source_points() {
        let target: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
        let source: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 + 50.0, 0.0, 0.0]).collect();
        assert!((overlap_ratio(&source, &target, &Pose::identity(), 0.3) - 0.5).abs() < 1e-12);
        let shift = from_translation_rotvec([-50.0, 0.0, 0.0], [0.0; 3]);
        assert!((overlap_ratio(&source, &target, &shift, 0.3) - 1.0).abs() < 1e-12);
        assert_eq!(overlap_ratio(&[], &target, &shift, 0.3), 0.0);
    }
}
