//! Iterative closest point (semantics §4 "ICP refinement", Open3D 0.13 `registration_icp`).
//!
//! Each iteration pairs every transformed source point with its nearest target point closer than
//! `max_correspondence_distance`, estimates an update (Kabsch for point-to-point; the linearised
//! point-to-plane least squares `min Σ ((R p + t − q)·n)²` otherwise), and applies it on the left:
//! `T ← ΔT · T`. It stops when both |Δfitness| < `relative_fitness` and |Δrmse| < `relative_rmse`, or
//! after `max_iterations`. "Did not converge" is the `converged` field, not an error.
//!
//! The result carries Open3D's 6×6 information matrix `Σ GᵀG` over the final correspondences, with
//! `G = [[0, z, −y, 1, 0, 0], [−z, 0, x, 0, 1, 0], [y, −x, 0, 0, 0, 1]]` at the target point; the
//! parameter order is (ωx, ωy, ωz, tx, ty, tz), a left perturbation of `target_from_source`.

use nalgebra::{Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use crate::procrustes::kabsch;
use crate::search::NearestSearch;
use crate::{Error, Pose, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IcpMethod {
    PointToPoint,
    PointToPlane,
}

/// ICP settings; the defaults are the official refinement (0.5 m, 10 iterations, rmse 1e-4).
#[derive(Clone, Debug, PartialEq)]
pub struct IcpConfig {
    pub method: IcpMethod,
    /// Correspondences farther than this (m) are ignored.
    pub max_correspondence_distance: f64,
    pub max_iterations: usize,
    pub relative_fitness: f64,
    pub relative_rmse: f64,
    /// Neighbours used to estimate target normals (point-to-plane).
    pub normal_neighbours: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            method: IcpMethod::PointToPoint,
            max_correspondence_distance: 0.5,
            max_iterations: 10,
            relative_fitness: 1e-6,
            relative_rmse: 1e-4,
            normal_neighbours: 20,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct IcpResult {
    pub target_from_source: Pose,
    /// Correspondences / source points.
    pub fitness: f64,
    /// Root mean square correspondence distance (m).
    pub rmse: f64,
    pub correspondences: usize,
    pub iterations: usize,
    pub converged: bool,
    /// Information matrix over (ωx, ωy, ωz, tx, ty, tz), see the module docs.
    pub information: Matrix6<f64>,
}

/// Unit normals by PCA over each point's `k` nearest neighbours (sign arbitrary). A point with fewer
/// than three neighbours, or a degenerate neighbourhood, gets the zero vector and is then ignored by
/// point-to-plane ICP.
pub fn estimate_normals(index: &impl NearestSearch, k: usize) -> Vec<[f32; 3]> {
    let pts = index.points();
    pts.par_iter()
        .map(|p| {
            let nb = index.knn(*p, k.max(3));
            if nb.len() < 3 {
                return [0.0; 3];
            }
            let c = nb.iter().map(|(i, _)| v64(pts[*i])).sum::<Vector3<f64>>() / nb.len() as f64;
            let mut cov = nalgebra::Matrix3::zeros();
            for (i, _) in &nb {
                let d = v64(pts[*i]) - c;
                cov += d * d.transpose();
            }
            let e = cov.symmetric_eigen();
            let (imin, _) = e.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).unwrap_or((0, &0.0));
            let n = e.eigenvectors.column(imin);
            if !n.iter().all(|x| x.is_finite()) || e.eigenvalues.max() <= 0.0 {
                return [0.0; 3];
            }
            [n[0] as f32, n[1] as f32, n[2] as f32]
        })
        .collect()
}

#[inline]
fn v64(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn apply(pose: &Pose, p: [f32; 3]) -> [f32; 3] {
    let q = pose * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    [q.x as f32, q.y as f32, q.z as f32]
}

/// (source index, target index, d²) for the current pose.
fn correspondences(source: &[[f32; 3]], target: &impl NearestSearch, pose: &Pose, max_d2: f32) -> Vec<(u32, u32, f32)> {
    source
        .par_iter()
        .enumerate()
        .filter_map(|(i, s)| target.nearest_within(apply(pose, *s), max_d2).map(|(j, d)| (i as u32, j as u32, d)))
        .collect()
}

fn stats(c: &[(u32, u32, f32)], n: usize) -> (f64, f64) {
    if c.is_empty() {
        return (0.0, 0.0);
    }
    let s: f64 = c.iter().map(|x| f64::from(x.2)).sum();
    (c.len() as f64 / n as f64, (s / c.len() as f64).sqrt())
}

/// Registers `source` to the points of `target`, starting from `init` (`target_from_source`).
pub fn icp(source: &[[f32; 3]], target: &impl NearestSearch, init: &Pose, cfg: &IcpConfig) -> Result<IcpResult> {
    if source.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::Invalid("icp: source has a non-finite coordinate".into()));
    }
    let d = cfg.max_correspondence_distance;
    if !(d.is_finite() && d > 0.0) {
        return Err(Error::Invalid(format!("icp: max correspondence distance must be > 0, got {d}")));
    }
    let max_d2 = (d * d) as f32;
    let normals = match cfg.method {
        IcpMethod::PointToPlane => estimate_normals(target, cfg.normal_neighbours),
        IcpMethod::PointToPoint => Vec::new(),
    };
    let tpts = target.points();
    let mut pose = *init;
    let mut corr = correspondences(source, target, &pose, max_d2);
    let (mut fitness, mut rmse) = stats(&corr, source.len().max(1));
    let mut converged = false;
    let mut iterations = 0;
    for _ in 0..cfg.max_iterations {
        iterations += 1;
        let update = match cfg.method {
            IcpMethod::PointToPoint => {
                let s: Vec<[f32; 3]> = corr.iter().map(|c| apply(&pose, source[c.0 as usize])).collect();
                let t: Vec<[f32; 3]> = corr.iter().map(|c| tpts[c.1 as usize]).collect();
                kabsch(&s, &t)
            }
            IcpMethod::PointToPlane => point_to_plane_step(source, tpts, &normals, &corr, &pose),
        };
        let Some(update) = update else { break };
        pose = update * pose;
        corr = correspondences(source, target, &pose, max_d2);
        let (f, r) = stats(&corr, source.len().max(1));
        let done = (f - fitness).abs() < cfg.relative_fitness && (r - rmse).abs() < cfg.relative_rmse;
        fitness = f;
        rmse = r;
        if done {
            converged = true;
            break;
        }
    }
    let mut information = Matrix6::zeros();
    for c in &corr {
        let q = tpts[c.1 as usize].map(f64::from);
        let (x, y, z) = (q[0], q[1], q[2]);
        let g = nalgebra::Matrix3x6::new(
            0.0, z, -y, 1.0, 0.0, 0.0, //
            -z, 0.0, x, 0.0, 1.0, 0.0, //
            y, -x, 0.0, 0.0, 0.0, 1.0,
        );
        information += g.transpose() * g;
    }
    Ok(IcpResult {
        target_from_source: pose,
        fitness,
        rmse,
        correspondences: corr.len(),
        iterations,
        converged,
        information,
    })
}

/// One Gauss-Newton step of point-to-plane: residual `r = (p − q)·n`, Jacobian `[p × n, n]` for a
/// left perturbation (ω, t); solves `JᵀJ x = −Jᵀr`.
fn point_to_plane_step(
    source: &[[f32; 3]],
    target: &[[f32; 3]],
    normals: &[[f32; 3]],
    corr: &[(u32, u32, f32)],
    pose: &Pose,
) -> Option<Pose> {
    let (jtj, jtr) = corr
        .par_iter()
        .fold(
            || (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros()),
            |(mut a, mut b), c| {
                let n = v64(normals[c.1 as usize]);
                if n.norm_squared() > 0.5 {
                    let p = v64(apply(pose, source[c.0 as usize]));
                    let q = v64(target[c.1 as usize]);
                    let r = (p - q).dot(&n);
                    let pn = p.cross(&n);
                    let j = Vector6::new(pn.x, pn.y, pn.z, n.x, n.y, n.z);
                    a += j * j.transpose();
                    b += j * r;
                }
                (a, b)
            },
        )
        .reduce(|| (Matrix6::zeros(), Vector6::zeros()), |x, y| (x.0 + y.0, x.1 + y.1));
    let x = jtj.cholesky()?.solve(&(-jtr));
    if !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    let rot = Rotation3::new(Vector3::new(x[0], x[1], x[2]));
    Some(Pose::from_parts(Translation3::new(x[3], x[4], x[5]), UnitQuaternion::from_rotation_matrix(&rot)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix;
    use crate::search::KdIndex;
    use crate::transform::from_translation_rotvec;

    /// A scene with structure on all axes: ground, two walls, a box, scattered poles.
    fn scene(seed: u64) -> Vec<[f32; 3]> {
        let mut r = SplitMix::new(seed);
        let mut pts = Vec::new();
        for _ in 0..6000 {
            let (x, y) = (r.unit() * 40.0 - 20.0, r.unit() * 40.0 - 20.0);
            pts.push([x, y, 0.05 * (x * 0.2).sin()]);
        }
        for _ in 0..3000 {
            pts.push([r.unit() * 30.0 - 15.0, 8.0, r.unit() * 4.0]);
            pts.push([-12.0, r.unit() * 20.0 - 10.0, r.unit() * 3.0]);
        }
        for _ in 0..2000 {
            let (a, h) = (r.unit() * std::f64::consts::TAU, r.unit() * 3.0);
            let c = [(3.0, 2.0), (-5.0, -6.0), (7.0, -3.0), (0.0, 5.0)][r.below(4)];
            pts.push([c.0 + 0.3 * a.cos(), c.1 + 0.3 * a.sin(), h]);
        }
        pts.into_iter().map(|p| p.map(|v| v as f32)).collect()
    }

    fn err(a: &Pose, b: &Pose) -> (f64, f64) {
        let d = a.inverse() * b;
        (d.translation.vector.norm(), d.rotation.angle().to_degrees())
    }

    #[test]
    fn converges_from_1m_5deg_both_methods_and_swaps_to_inverse() {
        let target = scene(1);
        let gt = from_translation_rotvec([0.4, -0.3, 0.05], [0.0, 0.01, 0.05]);
        let source: Vec<[f32; 3]> = scene(2).iter().map(|p| apply(&gt.inverse(), *p)).collect();
        let perturb = from_translation_rotvec([0.8, 0.6, 0.0], [0.0, 0.0, 5f64.to_radians()]);
        let init = perturb * gt;
        let (te0, re0) = err(&init, &gt);
        assert!(te0 > 0.9 && re0 > 4.9);
        let tk = KdIndex::new(&target);
        let sk = KdIndex::new(&source);
        for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
            let cfg = IcpConfig { method, max_correspondence_distance: 2.0, max_iterations: 60, ..Default::default() };
            let r = icp(&source, &tk, &init, &cfg).expect("valid");
            let (te, re) = err(&r.target_from_source, &gt);
            assert!(te < 0.03 && re < 0.2, "{method:?}: te {te} re {re}");
            assert!(r.fitness > 0.9);
            // swapping source and target gives the inverse
            let back = icp(&target, &sk, &init.inverse(), &cfg).expect("valid");
            let (te, re) = err(&back.target_from_source, &gt.inverse());
            assert!(te < 0.03 && re < 0.2, "{method:?} swapped: te {te} re {re}");
            // information is symmetric positive definite with many correspondences
            assert!(r.information.cholesky().is_some());
        }
    }

    #[test]
    fn no_overlap_is_a_result() {
        let target = scene(1);
        let source: Vec<[f32; 3]> = target.iter().map(|p| [p[0] + 500.0, p[1], p[2]]).collect();
        let r = icp(&source, &KdIndex::new(&target), &Pose::identity(), &IcpConfig::default()).expect("valid");
        assert_eq!(r.correspondences, 0);
        assert!(!r.converged);
        assert_eq!(r.target_from_source, Pose::identity());
    }
}
