//! SE(3) helpers: tangent vectors ξ = (ω, t) ∈ ℝ⁶ (rotation first), left perturbations `exp(ξ) · T`.

use nalgebra::{Isometry3, Matrix3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

pub type Pose = Isometry3<f64>;

/// `exp(ξ)` with ξ = (ω, ρ): rotation `exp(ω)`, translation `V(ω) ρ`.
pub fn exp(xi: &Vector6<f64>) -> Pose {
    let w = Vector3::new(xi[0], xi[1], xi[2]);
    let rho = Vector3::new(xi[3], xi[4], xi[5]);
    let th = w.norm();
    let k = skew(&w);
    let v = if th < 1e-9 {
        Matrix3::identity() + 0.5 * k
    } else {
        Matrix3::identity() + (1.0 - th.cos()) / (th * th) * k + (th - th.sin()) / (th * th * th) * k * k
    };
    Isometry3::from_parts(Translation3::from(v * rho), UnitQuaternion::from_scaled_axis(w))
}

/// `log(T)`, the inverse of [`exp`].
pub fn log(t: &Pose) -> Vector6<f64> {
    let w = t.rotation.scaled_axis();
    let th = w.norm();
    let k = skew(&w);
    let vinv = if th < 1e-9 {
        Matrix3::identity() - 0.5 * k
    } else {
        Matrix3::identity() - 0.5 * k + (1.0 / (th * th)) * (1.0 - (th * th.sin()) / (2.0 * (1.0 - th.cos()))) * k * k
    };
    let rho = vinv * t.translation.vector;
    Vector6::new(w.x, w.y, w.z, rho.x, rho.y, rho.z)
}

pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The adjoint of T for left perturbations: `T · exp(ξ) = exp(Ad_T ξ) · T`.
pub fn adjoint(t: &Pose) -> Matrix6<f64> {
    let r = *t.rotation.to_rotation_matrix().matrix();
    let p = skew(&t.translation.vector);
    let mut a = Matrix6::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    a.fixed_view_mut::<3, 3>(3, 0).copy_from(&(p * r));
    a
}

/// Translation (m) and rotation (degrees) between two poses.
pub fn distance(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle().to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_and_adjoint() {
        for xi in [
            Vector6::new(0.1, -0.2, 0.3, 1.0, 2.0, -3.0),
            Vector6::new(1e-12, 0.0, 0.0, 0.5, 0.0, 0.0),
            Vector6::new(0.0, 0.0, 2.5, 4.0, -1.0, 0.2),
        ] {
            let t = exp(&xi);
            assert!((log(&t) - xi).norm() < 1e-9, "{xi:?}");
        }
        let t = exp(&Vector6::new(0.3, 0.1, -0.4, 2.0, -1.0, 0.5));
        let xi = Vector6::new(0.01, -0.02, 0.03, 0.1, 0.2, -0.1);
        let lhs = t * exp(&xi);
        let rhs = exp(&(adjoint(&t) * xi)) * t;
        assert!((lhs.to_homogeneous() - rhs.to_homogeneous()).abs().max() < 1e-9);
    }
}
