//! Refinement from a prior: point-to-point ICP (semantics §4) of a cloud's sample against the other
//! cloud's voxels, coarse to fine (a wide correspondence radius pulls a prediction that is off by a
//! metre or two into range, a narrow one then fits), and the agreement of the result.

use fastreg_registration::metrics::overlap_ratio_indexed;
use fastreg_registration::{IcpConfig, IcpMethod, Pose, icp};

use crate::Result;
use crate::cloud::TrackCloud;

/// Which of the source cloud's points ICP aligns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourcePoints {
    /// The whole sample, ground included: the ground pins height, roll and pitch.
    Sample,
    /// The structure above the ground only. Between two scans of one lidar, the rings it draws
    /// on the ground move with the sensor. In town 24, among the fleet's vehicles, ICP on the
    /// whole sample came out 0.3-2.3 m off 2 m steps, and on the structure within 0.2 m on most
    /// (`odometry_is_not_held_back_by_the_lidars_ground_rings`).
    Structure,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RefineConfig {
    /// Correspondence radii of the stages (m), widest first, and iterations per stage.
    pub stages: Vec<(f64, usize)>,
    /// The points of the source that are aligned.
    pub source: SourcePoints,
    /// A structure point agrees when a target point is this close (m).
    pub agree_distance: f32,
    /// Stages wider than `coarse_above_m` align every `coarse_every`-th sample point: they only
    /// have to bring the estimate into the fine stages' basin.
    pub coarse_every: usize,
    pub coarse_above_m: f64,
}

impl RefineConfig {
    /// Stages `(radius m, iterations)`, widest first, with the default agreement and coarse rule.
    pub fn stages(stages: &[(f64, usize)]) -> Self {
        Self { stages: stages.to_vec(), ..Self::default() }
    }

    /// These stages on the source's structure points only ([`SourcePoints::Structure`]).
    pub fn structure(stages: &[(f64, usize)]) -> Self {
        Self { source: SourcePoints::Structure, ..Self::stages(stages) }
    }
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            stages: vec![(3.0, 10), (1.0, 8), (0.5, 8)],
            source: SourcePoints::Sample,
            agree_distance: 0.4,
            coarse_every: 3,
            coarse_above_m: 1.0,
        }
    }
}

/// A refined estimate and how well the clouds agree under it.
#[derive(Clone, Debug, PartialEq)]
pub struct Refined {
    pub target_from_source: Pose,
    /// Fraction of the source's structure points with a target point within `agree_distance`.
    pub agreement: f64,
    /// The last stage's ICP fitness and rmse (m) over the aligned source points.
    pub fitness: f64,
    pub rmse: f64,
    pub iterations: usize,
    /// How far refinement moved the prior (m, degrees).
    pub moved_m: f64,
    pub moved_deg: f64,
}

/// Refines `init` (`target_from_source`).
pub fn refine(source: &TrackCloud, target: &TrackCloud, init: &Pose, cfg: &RefineConfig) -> Result<Refined> {
    let mut pose = *init;
    let (mut fitness, mut rmse, mut iterations) = (0.0, 0.0, 0);
    let all = match cfg.source {
        SourcePoints::Sample => &source.sample,
        SourcePoints::Structure => &source.structure,
    };
    let coarse: Vec<[f32; 3]> = if cfg.stages.iter().any(|s| s.0 > cfg.coarse_above_m) {
        all.iter().step_by(cfg.coarse_every.max(1)).copied().collect()
    } else {
        Vec::new()
    };
    for &(radius, max_iterations) in &cfg.stages {
        let points = if radius > cfg.coarse_above_m && coarse.len() >= 3 { &coarse } else { all };
        let r = icp(
            points,
            &target.search(radius),
            &pose,
            &IcpConfig {
                method: IcpMethod::PointToPoint,
                max_correspondence_distance: radius,
                max_iterations,
                // a stage has converged when a step changes the fit by less than 0.01 % / 1 mm
                relative_fitness: 1e-4,
                relative_rmse: 1e-3,
                normal_neighbours: 0,
            },
        )?;
        pose = r.target_from_source;
        (fitness, rmse) = (r.fitness, r.rmse);
        iterations += r.iterations;
    }
    let agreement = agreement(source, target, &pose, cfg.agree_distance);
    let d = init.inverse() * pose;
    Ok(Refined {
        target_from_source: pose,
        agreement,
        fitness,
        rmse,
        iterations,
        moved_m: d.translation.vector.norm(),
        moved_deg: d.rotation.angle().to_degrees(),
    })
}

/// The fraction of the source's structure points with a target point within `agree_distance` (m)
/// under `target_from_source`.
pub fn agreement(source: &TrackCloud, target: &TrackCloud, target_from_source: &Pose, agree_distance: f32) -> f64 {
    overlap_ratio_indexed(
        &source.structure,
        &target.search(f64::from(agree_distance)),
        target_from_source,
        agree_distance,
    )
}

/// The best of a fan of yaw hypotheses about `init` (`init · Rz(δ)`, δ within ±`max_deg` in
/// `step_deg` steps): the one under which most of the source's structure lands within `gamma` of the
/// target. A prior whose yaw is off by more than ICP's basin (a vehicle entering a turn between two
/// frames) is put back within it for [`refine`].
pub fn yaw_search(
    source: &TrackCloud,
    target: &TrackCloud,
    init: &Pose,
    max_deg: f64,
    step_deg: f64,
    gamma: f32,
) -> Pose {
    let z = nalgebra::Vector3::z_axis();
    best_of_fan(source, target, init, max_deg, step_deg, gamma, |v| {
        Pose::from_parts(
            nalgebra::Translation3::identity(),
            nalgebra::UnitQuaternion::from_axis_angle(&z, v.to_radians()),
        )
    })
}

/// The best of a fan of travel hypotheses about `init` along the source sensor's forward axis
/// (`init · Tx(d)`, d within ±`max_m` in `step_m` steps), scored as [`yaw_search`]. A step with no
/// velocity to start from (a chain's first, or after a break) may have travelled several metres,
/// beyond ICP's basin from standing still: a vehicle at 22 m/s covers 4.4 m between frames at 5 Hz.
pub fn travel_search(
    source: &TrackCloud,
    target: &TrackCloud,
    init: &Pose,
    max_m: f64,
    step_m: f64,
    gamma: f32,
) -> Pose {
    best_of_fan(source, target, init, max_m, step_m, gamma, |v| nalgebra::Translation3::new(v, 0.0, 0.0).into())
}

/// `init · delta(v)` for `v = k · step` within ±`max`, the one with the most structure agreement
/// (ties to the smallest |k|). Every third structure point is scored: the fan only has to rank.
fn best_of_fan(
    source: &TrackCloud,
    target: &TrackCloud,
    init: &Pose,
    max: f64,
    step: f64,
    gamma: f32,
    delta: impl Fn(f64) -> Pose,
) -> Pose {
    let index = &target.search(f64::from(gamma));
    let probe: Vec<[f32; 3]> = source.structure.iter().step_by(3).copied().collect();
    let steps = (max / step.max(1e-3)).round() as i32;
    (-steps..=steps)
        .map(|k| {
            let p = init * delta(f64::from(k) * step);
            (overlap_ratio_indexed(&probe, index, &p, gamma), -k.abs(), p)
        })
        .max_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .map_or(*init, |h| h.2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::CloudConfig;
    use crate::replay::scene;

    #[test]
    fn refinement_pulls_a_drifted_prediction_back_and_scores_agreement() {
        let sc = scene(17, 1, 2, 1, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        let (s, t) =
            (TrackCloud::new(&sc.clouds[0][1], &cfg).expect("s"), TrackCloud::new(&sc.clouds[0][0], &cfg).expect("t"));
        let gt = sc.gt(0, 1, 0);
        let prior =
            nalgebra::Isometry3::new(nalgebra::Vector3::new(0.8, -0.6, 0.1), nalgebra::Vector3::new(0.0, 0.0, 0.04))
                * gt;
        let t0 = std::time::Instant::now();
        let _ = t.index();
        eprintln!("index {:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
        let t0 = std::time::Instant::now();
        let r = refine(&s, &t, &prior, &RefineConfig::default()).expect("refine");
        eprintln!(
            "sample {} structure {} target {}: {:.1} ms, {} iterations",
            s.sample.len(),
            s.structure.len(),
            t.points().len(),
            t0.elapsed().as_secs_f64() * 1e3,
            r.iterations
        );
        let d = gt.inverse() * r.target_from_source;
        assert!(d.translation.vector.norm() < 0.2 && d.rotation.angle().to_degrees() < 1.0, "{d:?}");
        // far off, the clouds disagree
        let wrong =
            nalgebra::Isometry3::new(nalgebra::Vector3::new(6.0, 4.0, 0.0), nalgebra::Vector3::new(0.0, 0.0, 0.7)) * gt;
        let w = refine(&s, &t, &wrong, &RefineConfig::default()).expect("refine");
        assert!(w.agreement < 0.5 * r.agreement, "{} vs {}", w.agreement, r.agreement);
    }

    /// An agent at 22 m/s moves 4.3 m between two frames: from standing still, ICP does not reach
    /// the step; the travel fan along the sensor's axis puts it within a fan step (0.5 m) of it.
    #[test]
    fn the_travel_search_finds_a_highway_step() {
        let sc = scene(19, 1, 8, 17, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        let (s, t) = (
            TrackCloud::new(&sc.clouds[16][0], &cfg).expect("s"),
            TrackCloud::new(&sc.clouds[15][0], &cfg).expect("t"),
        );
        let gt = sc.world_from_sensor[15][0].inverse() * sc.world_from_sensor[16][0];
        assert!(gt.translation.vector.norm() > 4.0, "{gt:?}");
        let off = |p: &Pose| (gt.inverse() * p).translation.vector.norm();
        let found = travel_search(&s, &t, &Pose::identity(), 8.0, 0.5, 1.0);
        assert!(off(&found) < 0.5, "travel search {:.2} m off", off(&found));
        let still = refine(&s, &t, &Pose::identity(), &RefineConfig::structure(&[(5.0, 10), (1.5, 6), (0.6, 6)]));
        let still = still.expect("refine");
        assert!(
            off(&still.target_from_source) > 1.0,
            "from standing still: {:.2} m off",
            off(&still.target_from_source)
        );
    }
}
