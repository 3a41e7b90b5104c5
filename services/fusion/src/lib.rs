//! Pose fusion: collects the pair estimates of each frame from `fastreg/pairs`, fuses them
//! (`fastreg_fusion::FleetFusion`: pose graph with outlier rejection, then a per-agent filter) and
//! publishes every agent's pose in the ego frame on `fastreg/poses`.
//!
//! A frame is fused when a pair of a newer frame arrives or when no pair came for `--settle-ms`.

use std::time::{Duration, Instant};

use anyhow::Result;
use fastreg_fusion::filter::{FilterConfig, TrackStatus};
use fastreg_fusion::fleet::{FleetFusion, PairEstimate};
use fastreg_fusion::graph::SolveConfig;
use fastreg_messages::ipc::{self, EV_DATA, Svc};
use fastreg_messages::{LAYOUT_VERSION, PairMsg, PoseMsg, STAGES, Stage, now_ns, pose_of, rows_of};
use iceoryx2::prelude::*;
use nalgebra::Matrix6;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Fuses pairwise registrations into every agent's pose in the ego frame")]
pub struct Args {
    /// The ego agent: poses are reported in its frame.
    #[arg(long, default_value_t = 0)]
    pub ego: u32,
    /// Fuse a frame after this long without a new pair of it (ms).
    #[arg(long, default_value_t = 150)]
    pub settle_ms: u64,
    /// Registrations with fewer RANSAC inliers are not fused.
    #[arg(long, default_value_t = 10)]
    pub min_inliers: u32,
    /// Exit after this many seconds without any pair (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
}

/// Information of one RANSAC estimate over (ω, t): isotropic, growing with the inlier count
/// (σ_rot ≈ 0.5°, σ_t ≈ 0.1 m per axis at 50 inliers; 0.22 m at 10: what correct registrations of
/// the simulated test towns show, docs/RESULTS.md; wrong ones are the gate's and the graph's job).
pub fn information(inliers: u32) -> Matrix6<f64> {
    let k = f64::from(inliers.max(1)) / 50.0;
    let (r, t) = (0.5f64.to_radians(), 0.1);
    Matrix6::from_diagonal(&nalgebra::Vector6::new(
        k / (r * r),
        k / (r * r),
        k / (r * r),
        k / (t * t),
        k / (t * t),
        k / (t * t),
    ))
}

fn status_code(s: TrackStatus) -> u32 {
    match s {
        TrackStatus::Unknown => 0,
        TrackStatus::Registered => 1,
        TrackStatus::Predicted => 2,
        TrackStatus::Lost => 3,
    }
}

pub fn run(a: &Args) -> Result<()> {
    let config = ipc::config()?;
    let node = ipc::node("fusion", &config)?;
    let pairs = ipc::pairs_service(&node)?;
    let subscriber = pairs.subscriber_builder().create().map_err(|e| anyhow::anyhow!("pairs subscriber: {e:?}"))?;
    let pair_events = ipc::event_service(&node, fastreg_messages::PAIRS_SERVICE)?;
    let listener = pair_events.listener_builder().create().map_err(|e| anyhow::anyhow!("listener: {e:?}"))?;
    let poses = ipc::poses_service(&node)?;
    let publisher = poses.publisher_builder().create().map_err(|e| anyhow::anyhow!("poses publisher: {e:?}"))?;
    let pose_events = ipc::event_service(&node, fastreg_messages::POSES_SERVICE)?;
    let notifier = pose_events.notifier_builder().create().map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;
    let waitset = WaitSetBuilder::new().create::<Svc>().map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let mut fusion = FleetFusion::new(a.ego, SolveConfig::default(), FilterConfig::default());
    // the frame being collected: (seq, estimates, newest stamps, last arrival)
    let mut pending: Option<(u64, Vec<PairEstimate>, [u64; STAGES], Instant)> = None;
    let mut last_pair = Instant::now();
    let (mut dropped, mut fused) = (0u64, 0u64);
    tracing::info!(ego = a.ego, "fusion up");
    let mut flush = |pending: &mut Option<(u64, Vec<PairEstimate>, [u64; STAGES], Instant)>| {
        let Some((seq, est, stamps, _)) = pending.take() else { return };
        let _span = tracing::debug_span!("fuse", seq, pairs = est.len()).entered();
        let t = stamps[Stage::Sensor as usize] as f64 * 1e-9;
        let report = fusion.step(t, &est);
        let mut stamps = stamps;
        stamps[Stage::FusionOut as usize] = now_ns();
        for s in &report.agents {
            let mut cov = [0.0; 6];
            for (i, c) in cov.iter_mut().enumerate() {
                *c = s.covariance[(i, i)];
            }
            let m = PoseMsg {
                ego: a.ego,
                agent: s.agent,
                status: status_code(s.status),
                seq,
                ego_from_agent: s.ego_from_agent.as_ref().map_or(fastreg_messages::IDENTITY, rows_of),
                covariance_diag: cov,
                age_s: s.age,
                stamps_ns: stamps,
                ..Default::default()
            };
            if let Err(e) = publisher.send_copy(m) {
                tracing::warn!("sending a pose failed: {e:?}");
            }
        }
        let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
        fused += 1;
        tracing::debug!(seq, pairs = est.len(), fused, verdicts = ?report.verdicts, updates = ?report.updates, "fused a frame");
    };
    loop {
        if !ipc::wait_any(&waitset, &[&listener], Duration::from_millis(a.settle_ms.max(10)))? {
            flush(&mut pending);
            tracing::info!(dropped, "termination requested");
            return Ok(());
        }
        while let Ok(Some(s)) = subscriber.receive() {
            let m: PairMsg = *s;
            last_pair = Instant::now();
            let Some(target_from_source) = pose_of(&m.target_from_source).filter(|_| m.layout == LAYOUT_VERSION) else {
                dropped += 1;
                tracing::warn!(dropped, "dropped a malformed pair message");
                continue;
            };
            if m.inliers < a.min_inliers {
                continue;
            }
            let seq = m.source_seq.max(m.target_seq);
            if pending.as_ref().is_some_and(|p| seq > p.0) {
                flush(&mut pending);
            }
            let mut stamps = m.stamps_ns;
            stamps[Stage::FusionIn as usize] = now_ns();
            let p = pending.get_or_insert_with(|| (seq, Vec::new(), stamps, Instant::now()));
            if seq == p.0 {
                p.1.push(PairEstimate {
                    source: m.source,
                    target: m.target,
                    target_from_source,
                    information: information(m.inliers),
                });
                p.3 = Instant::now();
            }
        }
        if pending.as_ref().is_some_and(|p| p.3.elapsed() >= Duration::from_millis(a.settle_ms)) {
            flush(&mut pending);
        }
        if a.idle_exit_s > 0.0 && last_pair.elapsed().as_secs_f64() > a.idle_exit_s {
            flush(&mut pending);
            tracing::info!(dropped, "idle; exiting");
            return Ok(());
        }
    }
}
