//! Scoring a fleet run against ground truth: the best pose published per agent frame, the direct
//! estimates as poses, per-frame records in the replay's terms, and per-stage latency from the
//! stamps every message carries.

use std::collections::BTreeMap;

use fastreg_messages::{PairMsg, PoseMsg, Rows, STAGES, Stage, Status};
use fastreg_registration::Pose;
use fastreg_registration::metrics::{rotation_error_deg, translation_error};
use fastreg_tracking::replay::{PairRecord, Summary, summarise};

/// Wire rows as a pose (identity for rows that are not a rigid transform; printed as a failure).
pub fn pose_of(r: &Rows) -> Pose {
    fastreg_messages::pose_of(r).unwrap_or_else(Pose::identity)
}

/// The `q` quantile (nearest rank) of `v`, sorted in place; NaN for none.
pub fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

/// Per-stage latency rows (ms) from messages' stage stamps: `(name, from, to)`.
const SPANS: [(&str, Stage, Stage); 9] = [
    ("ingest (voxelise + publish)", Stage::Sensor, Stage::Ingest),
    ("ingest → encoder", Stage::Ingest, Stage::EncoderIn),
    ("encode + self attention", Stage::EncoderIn, Stage::EncoderOut),
    ("encoder → matcher", Stage::EncoderOut, Stage::MatcherIn),
    ("match (cross att. + RANSAC)", Stage::MatcherIn, Stage::MatcherOut),
    ("matcher → fusion", Stage::MatcherOut, Stage::FusionIn),
    ("fuse", Stage::FusionIn, Stage::FusionOut),
    ("sensor → pair estimate", Stage::Sensor, Stage::MatcherOut),
    ("sensor → fused pose", Stage::Sensor, Stage::FusionOut),
];

pub fn latency_table(stamps: &[[u64; STAGES]]) -> String {
    let mut s = format!("{:<30} {:>6} {:>8} {:>8} {:>8} {:>8}\n", "stage", "n", "p50 ms", "p95 ms", "p99 ms", "max ms");
    for (name, a, b) in SPANS {
        let mut v: Vec<f64> = stamps
            .iter()
            .filter(|st| st[a as usize] > 0 && st[b as usize] >= st[a as usize])
            .map(|st| (st[b as usize] - st[a as usize]) as f64 * 1e-6)
            .collect();
        let n = v.len();
        let (p50, p95, p99) = (pct(&mut v, 0.5), pct(&mut v, 0.95), pct(&mut v, 0.99));
        let max = v.last().copied().unwrap_or(f64::NAN);
        s += &format!("{name:<30} {n:>6} {p50:>8.1} {p95:>8.1} {p99:>8.1} {max:>8.1}\n");
    }
    s
}

/// Sensor → fused pose of the tracked and of the registered poses, one row each in the columns of
/// [`latency_table`].
pub fn latency_by_status<'a>(poses: impl Iterator<Item = &'a PoseMsg> + Clone) -> String {
    let mut s = String::new();
    for status in [Status::Tracked, Status::Registered] {
        let mut v: Vec<f64> = poses
            .clone()
            .filter(|p| p.status == status as u32)
            .filter_map(|p| {
                let (a, b) = (p.stamps_ns[Stage::Sensor as usize], p.stamps_ns[Stage::FusionOut as usize]);
                (a > 0 && b >= a).then(|| (b - a) as f64 * 1e-6)
            })
            .collect();
        let n = v.len();
        let (p50, p95, p99) = (pct(&mut v, 0.5), pct(&mut v, 0.95), pct(&mut v, 0.99));
        let max = v.last().copied().unwrap_or(f64::NAN);
        let name = format!("sensor → fused pose, {}", status.name());
        s += &format!("{name:<30} {n:>6} {p50:>8.1} {p95:>8.1} {p99:>8.1} {max:>8.1}\n");
    }
    s
}

/// Ground truth `ego_from_agent` per (agent, frame) for every frame that the agent and agent 0 both
/// published, from the clouds' true `world_from_sensor` (so a frame the fleet dropped counts too).
pub fn ground_truth(world: &BTreeMap<(u32, u64), Pose>) -> BTreeMap<(u32, u64), Pose> {
    world
        .iter()
        .filter(|((agent, _), _)| *agent != 0)
        .filter_map(|(&(agent, seq), w)| world.get(&(0, seq)).map(|ego| ((agent, seq), ego.inverse() * w)))
        .collect()
}

fn rank(code: u32) -> u8 {
    match Status::try_from(code) {
        Ok(Status::Registered) => 3,
        Ok(Status::Tracked) => 2,
        Ok(Status::Predicted) => 1,
        _ => 0,
    }
}

/// The best pose published per (agent, frame) (fusion upgrades a frame's pose as estimates arrive).
pub fn latest_poses(poses: &[PoseMsg]) -> BTreeMap<(u32, u64), PoseMsg> {
    let mut out: BTreeMap<(u32, u64), PoseMsg> = BTreeMap::new();
    for p in poses.iter().filter(|p| p.agent != 0) {
        let e = out.entry((p.agent, p.seq)).or_insert(*p);
        if rank(p.status) >= rank(e.status) {
            *e = *p;
        }
    }
    out
}

/// The direct agent → ego estimates as poses (the best per agent and frame).
pub fn direct_poses(pairs: &[PairMsg]) -> Vec<PoseMsg> {
    pairs
        .iter()
        .filter(|p| p.target == 0 && p.source_seq == p.target_seq)
        .map(|p| PoseMsg {
            agent: p.source,
            status: p.status,
            reason: p.reason,
            seq: p.target_seq,
            ego_from_agent: p.target_from_source,
            confidence: p.confidence,
            stamps_ns: p.stamps_ns,
            ..Default::default()
        })
        .collect()
}

/// Fused (or direct) poses against ground truth, in the replay's terms.
pub fn summary_of(poses: &[PoseMsg], gt: &BTreeMap<(u32, u64), Pose>) -> Summary {
    summarise(&records_of(poses, gt))
}

/// One record per agent frame with ground truth: the best pose published for it, and its error.
pub fn records_of(poses: &[PoseMsg], gt: &BTreeMap<(u32, u64), Pose>) -> Vec<PairRecord> {
    let best = latest_poses(poses);
    gt.iter()
        .map(|(&(agent, seq), g)| {
            let p = best.get(&(agent, seq));
            let status = p.and_then(|p| Status::try_from(p.status).ok()).unwrap_or(Status::Unknown);
            let error = p.filter(|_| status != Status::Unknown).map(|p| {
                let e = pose_of(&p.ego_from_agent);
                (translation_error(&e, g), rotation_error_deg(&e, g))
            });
            PairRecord {
                frame: seq as usize,
                source: agent as usize,
                target: 0,
                gt_distance_m: g.translation.vector.norm(),
                status,
                confidence: p.map_or(0.0, |p| p.confidence),
                reason: None,
                kind: None,
                error,
                cost_ms: 0.0,
            }
        })
        .collect()
}
