//! Rigid transforms. A pose is named by its frames: `target_from_source` maps a point in the source
//! frame into the target frame, `p_target = R p_source + t`.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::{Error, Result};

/// A rigid transform in double precision.
pub type Pose = Isometry3<f64>;

/// Builds a pose from a 4×4 homogeneous matrix. The rotation block must be orthonormal to 1e-3
/// (text files carry 6-9 digits); it is re-orthonormalised so the result is an exact rotation.
pub fn from_matrix(m: &Matrix4<f64>) -> Result<Pose> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::Invalid("transform has a non-finite entry".into()));
    }
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs()) > 1e-9 || (bottom[3] - 1.0).abs() > 1e-9 {
        return Err(Error::Invalid(format!("transform's last row is {bottom:?}, not [0 0 0 1]")));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > 1e-3 || r.determinant() <= 0.0 {
        return Err(Error::Invalid(format!(
            "transform's rotation block is not a rotation (|RᵀR − I| = {err:.2e}, det = {:.4})",
            r.determinant()
        )));
    }
    let rot = nearest_rotation(&r).ok_or_else(|| Error::Invalid("transform: rotation SVD failed".into()))?;
    Ok(Isometry3::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), rot))
}

/// The rotation nearest to `r` in the Frobenius norm (`U Vᵀ` of its SVD, reflection removed).
/// nalgebra's `Rotation3::from_matrix` iterates without bound on some inputs, so it is not used.
pub fn nearest_rotation(r: &Matrix3<f64>) -> Option<UnitQuaternion<f64>> {
    let svd = r.try_svd(true, true, f64::EPSILON, 1000)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let q = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    Some(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(q)))
}

/// Parses a transform written as 16 numbers (4×4, row-major) or 12 numbers (3×4, KITTI style),
/// separated by white space or commas.
pub fn parse(text: &str) -> Result<Pose> {
    let nums: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',' || c == '[' || c == ']' || c == ';')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>().map_err(|_| Error::Invalid(format!("transform: `{s}` is not a number"))))
        .collect::<Result<_>>()?;
    let mut m = Matrix4::identity();
    match nums.len() {
        12 | 16 => {
            for r in 0..nums.len() / 4 {
                for c in 0..4 {
                    m[(r, c)] = nums[r * 4 + c];
                }
            }
        }
        n => {
            return Err(Error::Invalid(format!(
                "transform: expected 12 or 16 numbers (row-major 3×4 or 4×4), found {n}"
            )));
        }
    }
    from_matrix(&m)
}

/// Reads a transform from a text file (see [`parse`]).
pub fn read(path: &std::path::Path) -> Result<Pose> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse(&text).map_err(|e| Error::format(path, e.to_string()))
}

/// The 4×4 row-major matrix of a pose.
pub fn to_rows(p: &Pose) -> [[f64; 4]; 4] {
    let m = p.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Formats a pose as four lines of four numbers.
pub fn format(p: &Pose) -> String {
    to_rows(p)
        .iter()
        .map(|r| format!("{:>13.9} {:>13.9} {:>13.9} {:>13.9}", r[0], r[1], r[2], r[3]))
        .collect::<Vec<_>>()
        .join("\n")
}

/// A pose's upper 3×4 block in f32, for transforming many points.
pub fn to_f32_rows(p: &Pose) -> [[f32; 4]; 3] {
    let m = p.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)] as f32))
}

/// `R p + t` with an f32 3×4 block.
#[inline]
pub fn apply_f32(m: &[[f32; 4]; 3], p: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
}

/// A rotation about z by `yaw` radians (the training augmentation of semantics §5).
pub fn yaw(yaw: f64) -> Pose {
    Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
}

/// Builds a pose from a translation (m) and a rotation vector (axis × angle, rad).
pub fn from_translation_rotvec(t: [f64; 3], rotvec: [f64; 3]) -> Pose {
    Isometry3::new(Vector3::from(t), Vector3::from(rotvec))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_16_and_12_numbers() {
        let p = parse("1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1").expect("16 numbers");
        assert_eq!(p.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        let q = parse("1 0 0 1 0 1 0 2 0 0 1 3").expect("12 numbers");
        assert_eq!(p, q);
    }

    #[test]
    fn rejects_bad_transforms() {
        assert!(parse("1 2 3").is_err());
        assert!(parse("2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1").is_err());
        assert!(parse("1 0 0 0 0 1 0 0 0 0 -1 0 0 0 0 1").is_err());
        assert!(parse("1 0 0 x 0 1 0 0 0 0 1 0 0 0 0 1").is_err());
    }

    #[test]
    fn format_round_trips() {
        let p = from_translation_rotvec([1.0, -2.0, 0.5], [0.1, -0.2, 0.3]);
        let q = parse(&format(&p)).expect("own output parses");
        assert!((p.to_homogeneous() - q.to_homogeneous()).abs().max() < 1e-8);
    }
}
