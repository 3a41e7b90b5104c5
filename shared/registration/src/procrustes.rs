//! Procrustes / Kabsch (paper eq. 1-5): the rotation and translation minimising
//! `Σ wᵢ ‖R sᵢ + t − tᵢ‖²`, with the reflection fix `D = diag(1, 1, sign det(V Uᵀ))`.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::Pose;

/// Weighted Kabsch in f64. `None` when fewer than three pairs carry weight, the weights are not
/// finite and non-negative, or the SVD fails. Collinear inputs give one of the minimisers.
pub fn kabsch_weighted(source: &[[f32; 3]], target: &[[f32; 3]], weights: Option<&[f64]>) -> Option<Pose> {
    let n = source.len();
    if n != target.len() || weights.is_some_and(|w| w.len() != n) {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let (mut ws, mut cs, mut ct, mut used) = (0.0f64, Vector3::zeros(), Vector3::zeros(), 0usize);
    for i in 0..n {
        let wi = w(i);
        if !(wi.is_finite() && wi >= 0.0) {
            return None;
        }
        if wi > 0.0 {
            used += 1;
        }
        ws += wi;
        cs += wi * v(source[i]);
        ct += wi * v(target[i]);
    }
    if used < 3 || ws <= 0.0 {
        return None;
    }
    cs /= ws;
    ct /= ws;
    // H = Σ w (s − s̄)(t − t̄)ᵀ   (eq. 3)
    let mut h = Matrix3::zeros();
    for i in 0..n {
        h += w(i) * (v(source[i]) - cs) * (v(target[i]) - ct).transpose();
    }
    from_cross_covariance(&h, &cs, &ct)
}

/// Unweighted Kabsch.
pub fn kabsch(source: &[[f32; 3]], target: &[[f32; 3]]) -> Option<Pose> {
    kabsch_weighted(source, target, None)
}

/// Kabsch on the pairs `(source[i], target[i])` for the listed indices.
pub fn kabsch_subset(source: &[[f32; 3]], target: &[[f32; 3]], idx: &[usize]) -> Option<Pose> {
    if idx.len() < 3 {
        return None;
    }
    let k = idx.len() as f64;
    let cs = idx.iter().map(|&i| v(source[i])).sum::<Vector3<f64>>() / k;
    let ct = idx.iter().map(|&i| v(target[i])).sum::<Vector3<f64>>() / k;
    let mut h = Matrix3::zeros();
    for &i in idx {
        h += (v(source[i]) - cs) * (v(target[i]) - ct).transpose();
    }
    from_cross_covariance(&h, &cs, &ct)
}

#[inline]
fn v(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// R = V D Uᵀ from H = U Σ Vᵀ (eq. 4-5), t = t̄ − R s̄.
fn from_cross_covariance(h: &Matrix3<f64>, cs: &Vector3<f64>, ct: &Vector3<f64>) -> Option<Pose> {
    if !h.iter().all(|x| x.is_finite()) {
        return None;
    }
    // nalgebra's plain `svd` iterates without bound and can hang on degenerate H: cap it.
    let svd = h.try_svd(true, true, f64::EPSILON, 1000)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    let vm = vt.transpose();
    let d = (vm * u.transpose()).determinant().signum();
    let r = vm * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    // R is orthonormal by construction; nalgebra's iterative `from_matrix` can spin on such input.
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = ct - rot * cs;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;
    use crate::transform::{apply_f32, from_translation_rotvec, to_f32_rows};

    #[test]
    fn exact_on_noiseless_pairs() {
        let mut r = SplitMix::new(7);
        let src: Vec<[f32; 3]> = (0..100)
            .map(|_| [r.unit() * 20.0 - 10.0, r.unit() * 20.0 - 10.0, r.unit() * 4.0].map(|x| x as f32))
            .collect();
        for (t, w) in [([1.0, -2.0, 0.3], [0.1, 0.2, -1.2]), ([20.0, 3.0, -1.0], [0.0, 0.0, 3.0])] {
            let gt = from_translation_rotvec(t, w);
            let m = to_f32_rows(&gt);
            let tgt: Vec<[f32; 3]> = src.iter().map(|p| apply_f32(&m, *p)).collect();
            let est = kabsch(&src, &tgt).expect("solvable");
            assert!((est.to_homogeneous() - gt.to_homogeneous()).abs().max() < 1e-5);
            let idx: Vec<usize> = (0..100).step_by(3).collect();
            let est = kabsch_subset(&src, &tgt, &idx).expect("solvable");
            assert!((est.to_homogeneous() - gt.to_homogeneous()).abs().max() < 1e-5);
        }
    }

    #[test]
    fn reflection_fixed_and_weights_respected() {
        // Planar points: without the fix, a reflection fits as well as the rotation.
        let src: Vec<[f32; 3]> = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]];
        let gt = from_translation_rotvec([0.5, 0.0, 0.0], [0.0, 0.0, 0.5]);
        let m = to_f32_rows(&gt);
        let mut tgt: Vec<[f32; 3]> = src.iter().map(|p| apply_f32(&m, *p)).collect();
        let est = kabsch(&src, &tgt).expect("solvable");
        assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.99);
        assert!((est.to_homogeneous() - gt.to_homogeneous()).abs().max() < 1e-5);
        // an outlier with zero weight changes nothing
        let mut s2 = src.clone();
        s2.push([9.0, 9.0, 9.0]);
        tgt.push([-9.0, 0.0, 3.0]);
        let est = kabsch_weighted(&s2, &tgt, Some(&[1.0, 1.0, 1.0, 1.0, 0.0])).expect("solvable");
        assert!((est.to_homogeneous() - gt.to_homogeneous()).abs().max() < 1e-5);
        assert!(kabsch(&src[..2], &tgt[..2]).is_none());
        assert!(kabsch_weighted(&src, &tgt[..4], Some(&[1.0, f64::NAN, 1.0, 1.0])).is_none());
    }
}
