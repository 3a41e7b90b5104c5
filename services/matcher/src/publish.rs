//! What the matcher publishes of an outcome, and the frames a new track is carried through.

use std::sync::Arc;
use std::time::Instant;

use fastreg_messages::{Header, PairMsg, Stage, now_ns, pose_of, rows_of};
use fastreg_tracking::{Abstain, ConfidenceModel, Odometry, Outcome, PairFrame, TrackCloud};

use crate::{Pair, PairState, sensor_s};

/// An agent's held clouds (oldest first) and its odometry over them.
pub(crate) type Held<'a> = (&'a [(Header, Arc<TrackCloud>)], &'a Odometry);

/// The pair message of an outcome (stamps of the newer cloud, ground truth when both carried it).
pub(crate) fn pair_msg(s: u32, t: u32, hs: &Header, ht: &Header, o: &Outcome, inliers: u32, fitness: f64) -> PairMsg {
    let newer = if hs.stamps_ns[Stage::Sensor as usize] >= ht.stamps_ns[Stage::Sensor as usize] { hs } else { ht };
    let mut m = PairMsg {
        source: s,
        target: t,
        inliers,
        status: o.status as u32,
        reason: Abstain::reason(o.reason) as u32,
        source_seq: hs.seq,
        target_seq: ht.seq,
        target_from_source: o.target_from_source.as_ref().map_or(fastreg_messages::IDENTITY, rows_of),
        fitness,
        confidence: o.confidence,
        stamps_ns: newer.stamps_ns,
        ..Default::default()
    };
    if hs.has_gt == 1
        && ht.has_gt == 1
        && let (Some(wt), Some(ws)) = (pose_of(&ht.gt_world_from_sensor), pose_of(&hs.gt_world_from_sensor))
    {
        m.gt_target_from_source = rows_of(&(wt.inverse() * ws));
        m.has_gt = 1;
    }
    m
}

/// Tracks a freshly registered pair forward from its frames `(hs, ht)` through the newer clouds both
/// agents hold, each source cloud with the target cloud nearest in time, so that the track is
/// current (and has its motion) at once. Returns the carried frames' messages, oldest first; it
/// stops where the track is lost.
///
/// A frame whose newer cloud is already older than `deadline_ns` (when given) is not tracked: it
/// could not go out, and the frames after it would wait behind its refinement. The track predicts
/// across it from the agents' odometry, which has stepped through every held cloud.
pub(crate) fn carry_forward(
    st: &mut PairState,
    (s, t): Pair,
    (hs, ht): (&Header, &Header),
    (ps, pt): (Held, Held),
    model: &ConfidenceModel,
    max_skew_ms: f64,
    deadline_ns: Option<u64>,
) -> Vec<PairMsg> {
    let mut out = Vec::new();
    for (hs2, cs2) in ps.0.iter().filter(|(h, _)| h.seq > hs.seq) {
        let gap = |h: &Header| (sensor_s(h) - sensor_s(hs2)).abs();
        let Some((ht2, ct2)) =
            pt.0.iter()
                .filter(|(h, _)| h.seq >= ht.seq && gap(h) * 1e3 <= max_skew_ms)
                .min_by(|x, y| gap(&x.0).total_cmp(&gap(&y.0)))
        else {
            continue;
        };
        let sensor_ns = hs2.stamps_ns[Stage::Sensor as usize].max(ht2.stamps_ns[Stage::Sensor as usize]);
        if deadline_ns.is_some_and(|d| now_ns().saturating_sub(sensor_ns) > d) {
            continue;
        }
        let t0 = Instant::now();
        let f = PairFrame {
            t: sensor_s(hs2).max(sensor_s(ht2)),
            frames: (hs2.seq, ht2.seq),
            source: cs2,
            target: ct2,
            motion: Some((ps.1, pt.1)),
        };
        match st.tracker.track(&f, model) {
            Ok(o) => {
                let mut m = pair_msg(s, t, hs2, ht2, &o, 0, 0.0);
                m.match_ms = t0.elapsed().as_secs_f64() * 1e3;
                out.push(m);
                st.tracked = st.tracked.max(Some((hs2.seq, ht2.seq)));
                if !st.tracker.is_tracking() {
                    break;
                }
            }
            Err(e) => {
                tracing::warn!(source = s, target = t, "tracking failed: {e}");
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use fastreg_registration::RegistrationResult;
    use fastreg_tracking::cloud::CloudConfig;
    use fastreg_tracking::replay::scene;
    use fastreg_tracking::{OdometryConfig, PairConfig, PairTracker, Status};

    use super::*;

    /// A registration of frame 0 carried through frames 1 and 2: a frame past the deadline is not
    /// tracked (it could not go out), and the track still follows the fresh frame after it.
    #[test]
    fn frames_past_the_deadline_are_not_carried() {
        let sc = scene(17, 1, 2, 3, 5.0, 0.3).expect("scene");
        let now = now_ns();
        // frame 1 was taken a second ago, frame 2 just now
        let header = |seq: u64| {
            let mut h = Header { seq, ..Default::default() };
            h.stamps_ns[Stage::Sensor as usize] = if seq == 2 { now } else { now - 1_000_000_000 };
            h
        };
        let mut held: [Vec<(Header, Arc<TrackCloud>)>; 2] = [Vec::new(), Vec::new()];
        let mut odometry = [0, 1].map(|_| Odometry::new(OdometryConfig::default()));
        for f in 0..3 {
            for a in 0..2 {
                let c = Arc::new(TrackCloud::new(&sc.clouds[f][a], &CloudConfig::default()).expect("cloud"));
                odometry[a].update(f as u64, f as f64 / 5.0, c.clone()).expect("odometry");
                held[a].push((header(f as u64), c));
            }
        }
        let model = crate::shipped_confidence();
        let carried = |deadline_ns: Option<u64>| {
            let mut st = PairState {
                tracker: PairTracker::new(PairConfig::default()),
                tracked: None,
                globaled: None,
                wanted: None,
            };
            let (c1, c0) = (&held[1][0].1, &held[0][0].1);
            let f = PairFrame {
                t: 0.0,
                frames: (0, 0),
                source: c1,
                target: c0,
                motion: Some((&odometry[1], &odometry[0])),
            };
            let ransac = RegistrationResult {
                target_from_source: sc.gt(0, 1, 0),
                inliers: 40,
                fitness: 0.5,
                rmse: 0.1,
                iterations: 1,
                converged: true,
            };
            let o = st.tracker.global(&f, &ransac, &model).expect("global");
            assert_eq!(o.status, Status::Registered, "{o:?}");
            let h0 = header(0);
            carry_forward(
                &mut st,
                (1, 0),
                (&h0, &h0),
                ((&held[1], &odometry[1]), (&held[0], &odometry[0])),
                &model,
                60.0,
                deadline_ns,
            )
        };
        let frames = |m: &[PairMsg]| m.iter().map(|m| (m.source_seq, m.status)).collect::<Vec<_>>();
        let tracked = Status::Tracked as u32;
        assert_eq!(frames(&carried(None)), vec![(1, tracked), (2, tracked)]);
        assert_eq!(frames(&carried(Some(150_000_000))), vec![(2, tracked)]);
    }
}
