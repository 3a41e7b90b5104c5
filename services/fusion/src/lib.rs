//! Pose fusion: every agent's pose in the ego frame, published as the pair estimates of a frame
//! arrive (incremental, no settle wait). Each arrival re-solves the frame's robust pose graph
//! (`fastreg_posegraph::graph`: Cauchy kernel, triangle-cycle checks) over the estimates the matcher
//! vouches for (registered or tracked) and publishes every agent the graph places that was not yet
//! published as well for this frame: directly, or through a third agent. An agent the graph cannot
//! place gets its pair's own status (a track's prediction, or unknown) with the reason.

use fastreg_messages::ipc::OrIpc;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Result;
use fastreg_messages::OrConfig;
use fastreg_messages::ipc::{self, EV_DATA, Svc};
use fastreg_messages::{LAYOUT_VERSION, PairMsg, PoseMsg, Reason, Stage, Status, now_ns, pose_of, rows_of};
use fastreg_posegraph::graph::{Edge, EdgeVerdict, PoseGraph, SolveConfig};
use fastreg_registration::Pose;
use iceoryx2::prelude::*;
use nalgebra::Matrix6;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Fuses pairwise registrations into every agent's pose in the ego frame")]
pub struct Args {
    /// The ego agent: poses are reported in its frame.
    #[arg(long, default_value_t = 0)]
    pub ego: u32,
    /// Exit after this many seconds without any pair (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
}

/// Information of a verified estimate over (ω, t): σ_rot 0.3°, σ_t 0.08 m per axis (what verified
/// refinements of the simulated validation towns show, docs/RESULTS.md), scaled by its confidence.
pub fn information(confidence: f64) -> Matrix6<f64> {
    let (r, t) = (0.3f64.to_radians(), 0.08);
    let k = confidence.clamp(0.05, 1.0);
    Matrix6::from_diagonal(&nalgebra::Vector6::new(
        k / (r * r),
        k / (r * r),
        k / (r * r),
        k / (t * t),
        k / (t * t),
        k / (t * t),
    ))
}

/// A pair estimate as fusion takes it.
#[derive(Clone, Debug)]
pub struct Estimate {
    pub source: u32,
    pub target: u32,
    pub status: Status,
    pub reason: Reason,
    pub confidence: f64,
    /// Present for every status but unknown.
    pub target_from_source: Option<Pose>,
}

/// Why a pair message was refused.
pub fn estimate_of(m: &PairMsg) -> std::result::Result<Estimate, String> {
    if m.layout != LAYOUT_VERSION {
        return Err(format!("layout {} (expected {LAYOUT_VERSION})", m.layout));
    }
    let status = Status::try_from(m.status).map_err(|c| format!("status code {c}"))?;
    let reason = Reason::try_from(m.reason).map_err(|c| format!("reason code {c}"))?;
    if !(0.0..=1.0).contains(&m.confidence) {
        return Err(format!("confidence {}", m.confidence));
    }
    let target_from_source = match status {
        Status::Unknown => None,
        _ => Some(pose_of(&m.target_from_source).ok_or("pose rows are not a rigid transform")?),
    };
    Ok(Estimate { source: m.source, target: m.target, status, reason, confidence: m.confidence, target_from_source })
}

/// One agent's pose of the frame being fused.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentPose {
    pub agent: u32,
    pub status: Status,
    pub reason: Reason,
    pub confidence: f64,
    pub ego_from_agent: Option<Pose>,
    pub covariance_diag: [f64; 6],
}

/// The frame being fused: its estimates and what was published for it.
#[derive(Debug, Default)]
pub struct Frame {
    pub estimates: Vec<Estimate>,
    pub published: BTreeMap<u32, Status>,
}

fn rank(s: Status) -> u8 {
    match s {
        Status::Unknown => 0,
        Status::Predicted => 1,
        Status::Tracked => 2,
        Status::Registered => 3,
    }
}

impl Frame {
    /// Adds an estimate and returns the agents whose pose is new or better for this frame.
    pub fn add(&mut self, ego: u32, e: Estimate, solve: &SolveConfig) -> Vec<AgentPose> {
        self.estimates.push(e);
        let mut out = Vec::new();
        // the graph over the vouched-for estimates
        let reported: Vec<&Estimate> = self.estimates.iter().filter(|e| e.status.is_reported()).collect();
        let mut ids: Vec<u32> = vec![ego];
        for e in &reported {
            for a in [e.source, e.target] {
                if !ids.contains(&a) {
                    ids.push(a);
                }
            }
        }
        let index = |a: u32| ids.iter().position(|&x| x == a).unwrap_or(0);
        let mut g = PoseGraph::new(ids.len(), 0);
        for e in &reported {
            if let Some(p) = e.target_from_source {
                g.edges.push(Edge {
                    source: index(e.source),
                    target: index(e.target),
                    target_from_source: p,
                    information: information(e.confidence),
                });
            }
        }
        let sol = g.solve(solve);
        for (k, &id) in ids.iter().enumerate().skip(1) {
            let Some(p) = &sol.poses[k] else { continue };
            if !(p.covariance.iter().all(|v| v.is_finite()) && p.covariance.trace() > 0.0) {
                continue;
            }
            // the strongest accepted estimate at this agent names its status and confidence
            let best = reported
                .iter()
                .zip(&sol.verdicts)
                .filter(|(e, v)| (e.source == id || e.target == id) && matches!(v, EdgeVerdict::Accepted { .. }))
                .map(|(e, _)| *e)
                .max_by(|a, b| a.confidence.total_cmp(&b.confidence));
            let Some(best) = best else { continue };
            if self.published.get(&id).is_some_and(|s| rank(*s) >= rank(best.status)) {
                continue;
            }
            self.published.insert(id, best.status);
            out.push(AgentPose {
                agent: id,
                status: best.status,
                reason: Reason::None,
                confidence: best.confidence,
                ego_from_agent: Some(p.ego_from_agent),
                covariance_diag: std::array::from_fn(|i| p.covariance[(i, i)]),
            });
        }
        // an estimate the graph cannot vouch for: its agent gets the pair's own status once
        let Some(e) = self.estimates.last() else { return out };
        let other = if e.target == ego {
            Some(e.source)
        } else if e.source == ego {
            Some(e.target)
        } else {
            None
        };
        if let Some(id) = other
            && !self.published.contains_key(&id)
            && !e.status.is_reported()
        {
            let ego_from_agent = e.target_from_source.map(|p| if e.target == ego { p } else { p.inverse() });
            self.published.insert(id, e.status);
            out.push(AgentPose {
                agent: id,
                status: e.status,
                reason: e.reason,
                confidence: e.confidence,
                ego_from_agent,
                covariance_diag: [0.0; 6],
            });
        }
        out
    }
}

pub fn run(a: &Args) -> Result<()> {
    let config = ipc::config().or_config()?;
    let node = ipc::node("fusion", &config)?;
    let pairs = ipc::pairs_service(&node)?;
    let subscriber = pairs.subscriber_builder().create().or_ipc("pairs subscriber")?;
    let pair_events = ipc::event_service(&node, fastreg_messages::PAIRS_SERVICE)?;
    let listener = pair_events.listener_builder().create().or_ipc("listener")?;
    let poses = ipc::poses_service(&node)?;
    let publisher = poses.publisher_builder().create().or_ipc("poses publisher")?;
    let pose_events = ipc::event_service(&node, fastreg_messages::POSES_SERVICE)?;
    let notifier = pose_events.notifier_builder().create().or_ipc("notifier")?;
    let waitset = WaitSetBuilder::new().create::<Svc>().or_ipc("waitset")?;
    let solve = SolveConfig::default();
    // frames by their sequence number; the newest few are kept for late estimates
    let mut frames: BTreeMap<u64, Frame> = BTreeMap::new();
    let mut last_pair = Instant::now();
    let (mut dropped, mut published) = (0u64, 0u64);
    tracing::info!(ego = a.ego, "fusion up");
    loop {
        if !ipc::wait_any(&waitset, &[&listener], Duration::from_millis(100))? {
            tracing::info!(dropped, published, "termination requested");
            return Ok(());
        }
        while let Ok(Some(s)) = subscriber.receive() {
            let m: PairMsg = *s;
            last_pair = Instant::now();
            let e = match estimate_of(&m) {
                Ok(e) => e,
                Err(why) => {
                    dropped += 1;
                    tracing::warn!(dropped, "dropped a malformed pair message: {why}");
                    continue;
                }
            };
            let mut stamps = m.stamps_ns;
            stamps[Stage::FusionIn as usize] = now_ns();
            let seq = m.source_seq.max(m.target_seq);
            let _span = tracing::debug_span!("fuse", seq, source = m.source, target = m.target).entered();
            let out = frames.entry(seq).or_default().add(a.ego, e, &solve);
            while frames.len() > 8 {
                frames.pop_first();
            }
            stamps[Stage::FusionOut as usize] = now_ns();
            for p in out {
                let msg = PoseMsg {
                    ego: a.ego,
                    agent: p.agent,
                    status: p.status as u32,
                    reason: p.reason as u32,
                    seq,
                    ego_from_agent: p.ego_from_agent.as_ref().map_or(fastreg_messages::IDENTITY, rows_of),
                    covariance_diag: p.covariance_diag,
                    confidence: p.confidence,
                    stamps_ns: stamps,
                    ..Default::default()
                };
                match publisher.send_copy(msg) {
                    Ok(_) => published += 1,
                    Err(e) => tracing::warn!("sending a pose failed: {e:?}"),
                }
            }
            let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
        }
        if a.idle_exit_s > 0.0 && last_pair.elapsed().as_secs_f64() > a.idle_exit_s {
            tracing::info!(dropped, published, "idle; exiting");
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fastreg_registration::transform::from_translation_rotvec;

    fn est(source: u32, target: u32, status: Status, conf: f64, p: Pose) -> Estimate {
        Estimate { source, target, status, reason: Reason::None, confidence: conf, target_from_source: Some(p) }
    }

    #[test]
    fn poses_go_out_as_estimates_arrive_and_a_third_agent_places_a_missing_one() {
        let solve = SolveConfig::default();
        let e1 = from_translation_rotvec([10.0, 0.0, 0.0], [0.0, 0.0, 0.1]);
        let e2 = from_translation_rotvec([0.0, 12.0, 0.0], [0.0, 0.0, -0.2]);
        let mut f = Frame::default();
        let out = f.add(0, est(1, 0, Status::Tracked, 0.99, e1), &solve);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].agent, out[0].status), (1, Status::Tracked));
        // agent 2 has no estimate of its own against the ego: a prediction first
        let out = f.add(
            0,
            Estimate {
                status: Status::Predicted,
                reason: Reason::LowConfidence,
                ..est(2, 0, Status::Predicted, 0.3, e2)
            },
            &solve,
        );
        assert_eq!((out[0].agent, out[0].status, out[0].reason), (2, Status::Predicted, Reason::LowConfidence));
        // then 2 → 1 arrives: the graph places 2 through 1, and that is better than the prediction
        let one_from_two = e1.inverse() * e2;
        let out = f.add(0, est(2, 1, Status::Registered, 0.97, one_from_two), &solve);
        let two = out.iter().find(|p| p.agent == 2).expect("agent 2 placed through agent 1");
        assert_eq!(two.status, Status::Registered);
        let d = two.ego_from_agent.expect("pose").inverse() * e2;
        assert!(d.translation.vector.norm() < 1e-6, "{d:?}");
        // nothing new for agent 1, already published as well
        assert!(out.iter().all(|p| p.agent != 1 || p.status == Status::Registered));
    }

    #[test]
    fn unknown_estimates_publish_unknown_and_garbage_is_refused() {
        let mut f = Frame::default();
        let u = Estimate {
            source: 3,
            target: 0,
            status: Status::Unknown,
            reason: Reason::NoTrack,
            confidence: 0.0,
            target_from_source: None,
        };
        let out = f.add(0, u, &SolveConfig::default());
        assert_eq!((out[0].agent, out[0].status, out[0].ego_from_agent), (3, Status::Unknown, None));
        let m = PairMsg { status: 9, ..Default::default() };
        assert!(estimate_of(&m).expect_err("refused").contains("status code 9"));
        let m = PairMsg { status: Status::Tracked as u32, target_from_source: [f64::NAN; 12], ..Default::default() };
        assert!(estimate_of(&m).is_err());
    }
}
