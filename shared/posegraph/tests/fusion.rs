//! Pose fusion on synthetic graphs and tracks.

use fastreg_posegraph::filter::{AgentFilter, FilterConfig, TrackStatus, Update};
use fastreg_posegraph::graph::{Edge, EdgeVerdict, PoseGraph, SolveConfig};
use fastreg_posegraph::lie::{Pose, distance, exp};
use fastreg_registration::rng::SplitMix;
use nalgebra::{Matrix6, Vector6};

fn truth(n: usize, r: &mut SplitMix) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            if i == 0 {
                Pose::identity()
            } else {
                exp(&Vector6::new(0.0, 0.0, r.unit() * 6.0 - 3.0, r.unit() * 60.0 - 30.0, r.unit() * 60.0 - 30.0, 0.0))
            }
        })
        .collect()
}

fn noisy(e: &Pose, r: &mut SplitMix, st: f64, sr_deg: f64) -> Pose {
    let sr = sr_deg.to_radians();
    exp(&Vector6::new(
        r.normal() * sr,
        r.normal() * sr,
        r.normal() * sr,
        r.normal() * st,
        r.normal() * st,
        r.normal() * st,
    )) * e
}

#[test]
fn exact_recovery_with_perfect_edges() {
    let mut r = SplitMix::new(1);
    let x = truth(6, &mut r);
    let mut g = PoseGraph::new(6, 0);
    for (s, t) in [(1, 0), (2, 1), (3, 2), (4, 0), (5, 4), (3, 5), (2, 0)] {
        g.edges.push(Edge::isotropic(s, t, x[t].inverse() * x[s], 0.1, 0.5));
    }
    let sol = g.solve(&SolveConfig::default());
    for (a, p) in sol.poses.iter().enumerate() {
        let (dt, dr) = distance(&p.as_ref().expect("connected").ego_from_agent, &x[a]);
        assert!(dt < 1e-6 && dr < 1e-6, "agent {a}: {dt} m {dr}°");
    }
    assert!(sol.verdicts.iter().all(|v| matches!(v, EdgeVerdict::Accepted { .. })));
}

#[test]
fn twenty_percent_gross_outliers_are_flagged_and_do_not_move_the_others() {
    for seed in 0..5 {
        let mut r = SplitMix::new(100 + seed);
        let n = 8;
        let x = truth(n, &mut r);
        let mut g = PoseGraph::new(n, 0);
        let mut is_outlier = Vec::new();
        for s in 0..n {
            for t in 0..n {
                if s < t {
                    let gt = x[t].inverse() * x[s];
                    g.edges.push(Edge::isotropic(s, t, noisy(&gt, &mut r, 0.03, 0.1), 0.03, 0.1));
                    is_outlier.push(false);
                }
            }
        }
        // replace 20 % of the edges with gross errors (metres, tens of degrees)
        let m = g.edges.len() / 5;
        let mut k = 0;
        while is_outlier.iter().filter(|&&o| o).count() < m {
            k = (k + 7 + r.below(5)) % g.edges.len();
            if is_outlier[k] {
                continue;
            }
            let e = &mut g.edges[k];
            e.target_from_source =
                exp(&Vector6::new(0.0, 0.0, 0.5 + r.unit(), 3.0 + r.unit() * 10.0, r.unit() * 8.0 - 4.0, 0.0))
                    * e.target_from_source;
            is_outlier[k] = true;
        }
        let sol = g.solve(&SolveConfig::default());
        for (a, p) in sol.poses.iter().enumerate() {
            let (dt, dr) = distance(&p.as_ref().expect("connected").ego_from_agent, &x[a]);
            assert!(dt < 0.1 && dr < 0.5, "seed {seed} agent {a}: {dt} m {dr}°");
        }
        for (k, v) in sol.verdicts.iter().enumerate() {
            if is_outlier[k] {
                assert!(!matches!(v, EdgeVerdict::Accepted { .. }), "seed {seed}: outlier edge {k} accepted: {v:?}");
            }
        }
        let false_rejections = sol
            .verdicts
            .iter()
            .zip(&is_outlier)
            .filter(|(v, o)| !**o && !matches!(v, EdgeVerdict::Accepted { .. }))
            .count();
        assert!(false_rejections <= 2, "seed {seed}: {false_rejections} good edges rejected");
    }
}

#[test]
fn unconnected_agent_is_unknown_and_covariance_shrinks_with_edges() {
    let mut r = SplitMix::new(3);
    let x = truth(4, &mut r);
    let mut g = PoseGraph::new(4, 0);
    g.edges.push(Edge::isotropic(1, 0, x[0].inverse() * x[1], 0.1, 0.5));
    g.edges.push(Edge::isotropic(2, 1, x[1].inverse() * x[2], 0.1, 0.5));
    let sol = g.solve(&SolveConfig::default());
    assert!(sol.poses[3].is_none(), "agent 3 has no edge: unknown, not the origin");
    let c1 = sol.poses[1].as_ref().expect("1").covariance.trace();
    let c2 = sol.poses[2].as_ref().expect("2").covariance.trace();
    assert!(c1 > 0.0 && c2 > c1, "uncertainty grows along the chain: {c1} {c2}");
}

#[test]
fn filter_coasts_through_three_missing_frames() {
    let dt = 0.2;
    let twist = Vector6::new(0.0, 0.0, 0.1, 5.0, 0.0, 0.0); // 5 m/s, 0.1 rad/s
    let start = exp(&Vector6::new(0.0, 0.0, 0.3, 10.0, -4.0, 0.0));
    let mut r = SplitMix::new(7);
    // one smooth arc: process noise far below the fleet default (which allows both vehicles to turn)
    let mut f = AgentFilter::new(FilterConfig { accel_rot: 0.02, accel_trans: 1.0, ..FilterConfig::default() });
    assert_eq!(f.status(), TrackStatus::Unknown);
    assert!(f.pose().is_none());
    let rcov = Matrix6::from_diagonal(&Vector6::new(1e-5, 1e-5, 1e-5, 0.0025, 0.0025, 0.0025));
    for k in 0..40 {
        let gt = start * exp(&(twist * (k as f64 * dt))); // a constant body twist: an arc
        if k > 0 {
            f.predict(dt);
        }
        let missing = (20..23).contains(&k);
        if missing {
            assert_eq!(f.status(), TrackStatus::Predicted);
            let (et, er) = distance(&f.pose().expect("pose"), &gt);
            assert!(et < 0.3 && er < 1.0, "frame {k} coasting: {et} m {er}°");
            continue;
        }
        let z = noisy(&gt, &mut r, 0.05, 0.1);
        let u = f.update(&z, &rcov);
        if k > 0 {
            assert!(matches!(u, Update::Accepted { .. }), "frame {k}: {u:?}");
        }
        if k > 10 {
            let (et, _) = distance(&f.pose().expect("pose"), &gt);
            assert!(et < 0.15, "frame {k}: {et} m (measurement σ 0.05 m per axis)");
        }
    }
    // a jump is rejected, not followed
    let before = f.pose().expect("pose");
    f.predict(dt);
    let jump = exp(&Vector6::new(0.0, 0.0, 0.0, 8.0, 0.0, 0.0)) * before;
    assert!(matches!(f.update(&jump, &rcov), Update::Rejected { .. }));
    assert_eq!(f.status(), TrackStatus::Predicted);
    // coasting long enough loses the track
    for _ in 0..15 {
        f.predict(dt);
    }
    assert_eq!(f.status(), TrackStatus::Lost);
}

#[test]
fn fleet_fusion_tracks_agents_over_frames_and_bridges_a_gap() {
    use fastreg_posegraph::{FleetFusion, PairEstimate, merge_clouds};
    let mut r = SplitMix::new(11);
    let mut fusion = FleetFusion::new(0, SolveConfig::default(), FilterConfig::default());
    fusion.add_agent(3); // joins, never registered
    // agents 1 and 2 drive ahead of the ego at constant body twists
    let start = [
        Pose::identity(),
        exp(&Vector6::new(0.0, 0.0, 0.1, 12.0, 3.0, 0.0)),
        exp(&Vector6::new(0.0, 0.0, -0.2, -8.0, 10.0, 0.0)),
    ];
    let twist = [
        Vector6::new(0.0, 0.0, 0.0, 6.0, 0.0, 0.0),
        Vector6::new(0.0, 0.0, 0.05, 7.0, 0.0, 0.0),
        Vector6::new(0.0, 0.0, -0.05, 5.0, 0.0, 0.0),
    ];
    let pose_at = |a: usize, t: f64| start[a] * exp(&(twist[a] * t));
    for k in 0..30 {
        let t = k as f64 * 0.2;
        let x: Vec<Pose> = (0..3).map(|a| pose_at(a, t)).collect();
        let ego = x[0];
        let rel: Vec<Pose> = x.iter().map(|p| ego.inverse() * p).collect(); // ego_from_agent
        let mut est = Vec::new();
        let gap = (12..15).contains(&k); // agent 2's registrations fail for three frames
        for (s, tg) in [(1usize, 0usize), (2, 0), (2, 1)] {
            if gap && s == 2 {
                continue;
            }
            let z = noisy(&(rel[tg].inverse() * rel[s]), &mut r, 0.03, 0.1);
            let info = Matrix6::from_diagonal(&Vector6::new(3e5, 3e5, 3e5, 1100.0, 1100.0, 1100.0));
            est.push(PairEstimate { source: s as u32, target: tg as u32, target_from_source: z, information: info });
        }
        let rep = fusion.step(t, &est);
        let a3 = rep.agents.iter().find(|a| a.agent == 3).expect("agent 3 listed");
        assert_eq!(a3.status, TrackStatus::Unknown);
        assert!(a3.ego_from_agent.is_none());
        let a2 = rep.agents.iter().find(|a| a.agent == 2).expect("agent 2");
        assert_eq!(a2.status, if gap { TrackStatus::Predicted } else { TrackStatus::Registered }, "frame {k}");
        if k > 3 {
            let (et, er) = distance(&a2.ego_from_agent.expect("pose"), &rel[2]);
            assert!(et < 0.3 && er < 1.0, "frame {k}: agent 2 off by {et} m {er}°");
        }
    }
    let rep = fusion.step(6.0, &[]);
    let cloud = vec![(1u32, vec![[1.0f32, 0.0, 0.0, 0.5]]), (3, vec![[0.0; 4]])];
    let merged = merge_clouds(&cloud, &rep.agents);
    assert_eq!(merged.len(), 1, "the unknown agent's cloud is left out");
}

/// A manoeuvre the motion model cannot predict (a 72° heading change within one 0.5 s frame, as the
/// simulator's vehicles make at junctions) is followed after two agreeing measurements; a single
/// gross outlier among good measurements is rejected and does not restart the track.
#[test]
fn filter_follows_a_sudden_manoeuvre_but_not_a_single_outlier() {
    let dt = 0.5;
    let mut r = SplitMix::new(3);
    let rcov = Matrix6::from_diagonal(&Vector6::new(3e-4, 3e-4, 3e-4, 0.04, 0.04, 0.04));
    let mut f = AgentFilter::new(FilterConfig::default());
    let mut gt = exp(&Vector6::new(0.0, 0.0, 0.2, 12.0, 3.0, 0.0));
    let step = exp(&Vector6::new(0.0, 0.0, 0.0, 2.0, 0.0, 0.0)); // 4 m/s straight on
    for k in 0..8 {
        if k > 0 {
            f.predict(dt);
            gt *= step;
        }
        let u = f.update(&noisy(&gt, &mut r, 0.05, 0.2), &rcov);
        assert!(k == 0 || matches!(u, Update::Accepted { .. }), "frame {k}: {u:?}");
    }
    // one gross outlier: rejected, the track keeps its course
    f.predict(dt);
    gt *= step;
    let outlier = exp(&Vector6::new(0.0, 0.0, 2.5, 30.0, -20.0, 0.0)) * gt;
    assert!(matches!(f.update(&outlier, &rcov), Update::Rejected { .. }));
    f.predict(dt);
    gt *= step;
    assert!(matches!(f.update(&noisy(&gt, &mut r, 0.05, 0.2), &rcov), Update::Accepted { .. }));
    // the snap: from now on the agent's relative heading is 72° off the prediction
    let turn = exp(&Vector6::new(0.0, 0.0, 72f64.to_radians(), 0.0, 0.0, 0.0));
    let mut followed = None;
    for k in 0..4 {
        f.predict(dt);
        gt = gt * step * if k == 0 { turn } else { Pose::identity() };
        let u = f.update(&noisy(&gt, &mut r, 0.05, 0.2), &rcov);
        if followed.is_none() && !matches!(u, Update::Rejected { .. }) {
            followed = Some(k);
        }
    }
    assert!(followed.is_some_and(|k| k <= 1), "the manoeuvre is followed within two frames: {followed:?}");
    let (et, er) = distance(&f.pose().expect("pose"), &gt);
    assert!(et < 0.3 && er < 1.0, "on track after the manoeuvre: {et} m, {er}°");
}
