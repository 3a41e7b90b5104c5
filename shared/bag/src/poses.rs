//! A pose topic's samples over time, and the pose at a cloud's stamp.

use fastreg_registration::Pose;

/// Two samples further apart than this are not interpolated between.
pub const MAX_GAP_NS: i64 = 1_000_000_000;
/// Before the first sample or after the last, the nearest one stands for a stamp this close.
pub const MAX_EXTRAPOLATION_NS: i64 = 50_000_000;

/// Stamped poses of one frame, `parent_from_child`, in stamp order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseTrack {
    pub parent: String,
    samples: Vec<(i64, Pose)>,
}

impl PoseTrack {
    pub fn new(parent: String, mut samples: Vec<(i64, Pose)>) -> Self {
        samples.sort_by_key(|s| s.0);
        samples.dedup_by_key(|s| s.0);
        Self { parent, samples }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The pose at `stamp_ns`: interpolated (linear in translation, slerp in rotation) between the
    /// samples on either side when they are at most [`MAX_GAP_NS`] apart; the nearest sample within
    /// [`MAX_EXTRAPOLATION_NS`] outside them; else none.
    pub fn at(&self, stamp_ns: i64) -> Option<Pose> {
        let i = self.samples.partition_point(|s| s.0 < stamp_ns);
        let after = self.samples.get(i);
        let before = i.checked_sub(1).and_then(|j| self.samples.get(j));
        match (before, after) {
            (_, Some(&(t, p))) if t == stamp_ns => Some(p),
            (Some(&(t0, p0)), Some(&(t1, p1))) if t1 - t0 <= MAX_GAP_NS => {
                let s = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
                Some(p0.lerp_slerp(&p1, s))
            }
            (Some(&(t, p)), _) | (_, Some(&(t, p))) if (t - stamp_ns).abs() <= MAX_EXTRAPOLATION_NS => Some(p),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn interpolates_between_samples_and_refuses_far_stamps() {
        let p = |x: f64, yaw: f64| {
            Pose::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
        };
        let t = PoseTrack::new("map".into(), vec![(200, p(2.0, 0.2)), (100, p(1.0, 0.1))]);
        let mid = t.at(150).expect("between");
        assert!((mid.translation.x - 1.5).abs() < 1e-12);
        assert!((mid.rotation.euler_angles().2 - 0.15).abs() < 1e-9);
        assert_eq!(t.at(100), Some(p(1.0, 0.1)));
        assert_eq!(t.at(200 + MAX_EXTRAPOLATION_NS), Some(p(2.0, 0.2)));
        assert_eq!(t.at(201 + MAX_EXTRAPOLATION_NS), None);
        let gap = PoseTrack::new("map".into(), vec![(0, p(0.0, 0.0)), (3 * MAX_GAP_NS, p(1.0, 0.0))]);
        assert_eq!(gap.at(MAX_GAP_NS), None);
    }
}
