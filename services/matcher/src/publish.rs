//! What the matcher publishes of an outcome, and the frames a new track is carried through.

use std::time::Instant;

use fastreg_messages::{Header, PairMsg, Stage, pose_of, rows_of};
use fastreg_tracking::{Abstain, ConfidenceModel, Outcome, PairFrame};

use crate::ports::CloudPorts;
use crate::{Pair, PairState, sensor_s};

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
pub(crate) fn carry_forward(
    st: &mut PairState,
    (s, t): Pair,
    (hs, ht): (&Header, &Header),
    (ps, pt): (&CloudPorts, &CloudPorts),
    model: &ConfidenceModel,
    max_skew_ms: f64,
) -> Vec<PairMsg> {
    let mut out = Vec::new();
    for (hs2, cs2) in ps.recent.iter().filter(|(h, _)| h.seq > hs.seq) {
        let gap = |h: &Header| (sensor_s(h) - sensor_s(hs2)).abs();
        let Some((ht2, ct2)) = pt
            .recent
            .iter()
            .filter(|(h, _)| h.seq >= ht.seq && gap(h) * 1e3 <= max_skew_ms)
            .min_by(|x, y| gap(&x.0).total_cmp(&gap(&y.0)))
        else {
            continue;
        };
        let t0 = Instant::now();
        let f = PairFrame {
            t: sensor_s(hs2).max(sensor_s(ht2)),
            frames: (hs2.seq, ht2.seq),
            source: cs2,
            target: ct2,
            motion: Some((&ps.odometry, &pt.odometry)),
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
