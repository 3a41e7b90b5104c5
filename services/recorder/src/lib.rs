//! The fleet's recorder: subscribes to what the other processes publish (every agent's cloud and
//! keypoints, the global registrations' inliers, the pair estimates and the fused poses) and writes
//! it as a ROS 2 MCAP that Foxglove and rerun open (`fastreg_bag::record`), with the ground-truth
//! tree when the clouds carry one. It only listens: a slow disk loses the oldest messages (the
//! services overflow safely), and a publisher never waits for it. On SIGINT/SIGTERM, or after `--idle-exit-s`, it
//! writes the summary and index and exits.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_bag::Recorder;
use fastreg_bag::ros::{FusedPose, Header as RosHeader, PairEstimate};
use fastreg_messages::ipc::{self, CloudService, EventService, FeatureService, OrIpc, Svc};
use fastreg_messages::{
    FeatureRow, Header, OrConfig, PairMsg, PoseMsg, Reason, Stage, Status, WirePoint, now_ns, pose_of, realtime_ns,
};
use fastreg_registration::{Point, PointCloud, Pose};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Records the fleet's clouds, estimates and poses as a ROS 2 MCAP")]
pub struct Args {
    /// The recording (`.mcap`); a Foxglove layout is written beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// The ego agent (frame `ego` of the TF tree).
    #[arg(long, default_value_t = 0)]
    pub ego: u32,
    /// Record every n-th cloud of each agent (1: all).
    #[arg(long, default_value_t = 1)]
    pub cloud_every: u64,
    /// Exit after this many seconds without a message (0: run until stopped).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
    /// Milliseconds between scans for new agents.
    #[arg(long, default_value_t = 500)]
    pub discovery_ms: u64,
}

struct AgentPorts {
    _clouds: CloudService,
    cloud_sub: Subscriber<Svc, [WirePoint], Header>,
    _features: FeatureService,
    feature_sub: Subscriber<Svc, [FeatureRow], Header>,
    _events: EventService,
    listener: Listener<Svc>,
    last_seen: Instant,
}

impl ipc::Member for AgentPorts {
    fn last_seen(&self) -> Instant {
        self.last_seen
    }
}

fn open_agent(node: &Node<Svc>, agent: u32) -> Result<AgentPorts> {
    let clouds = ipc::cloud_service(node, agent)?;
    let cloud_sub = clouds.subscriber_builder().create().or_ipc(format!("agent {agent}: cloud subscriber"))?;
    let features = ipc::features_service(node, agent)?;
    let feature_sub = features.subscriber_builder().create().or_ipc(format!("agent {agent}: features subscriber"))?;
    let events = ipc::event_service(node, &fastreg_messages::cloud_service(agent))?;
    let listener = events.listener_builder().create().or_ipc(format!("agent {agent}: listener"))?;
    Ok(AgentPorts {
        _clouds: clouds,
        cloud_sub,
        _features: features,
        feature_sub,
        _events: events,
        listener,
        last_seen: Instant::now(),
    })
}

/// What the recorder remembers between messages: each (agent, frame)'s true `world_from_sensor`,
/// and the newest pair estimate of each (source, target, source frame, target frame).
#[derive(Default)]
struct Memory {
    world: BTreeMap<(u32, u64), Pose>,
    pairs: BTreeMap<(u32, u32, u64, u64), PairMsg>,
    ego_frames: BTreeSet<u64>,
}

impl Memory {
    /// Keeps the newest 64 frames.
    fn trim(&mut self) {
        let newest = self.world.keys().map(|k| k.1).max().unwrap_or(0);
        self.world.retain(|k, _| k.1 + 64 > newest);
        self.pairs.retain(|k, _| k.2.max(k.3) + 64 > newest);
        self.ego_frames.retain(|f| f + 64 > newest);
    }

    fn truth(&self, target: u32, target_seq: u64, source: u32, source_seq: u64) -> Option<Pose> {
        Some(self.world.get(&(target, target_seq))?.inverse() * self.world.get(&(source, source_seq))?)
    }
}

fn status_name(code: u32) -> String {
    Status::try_from(code).map_or_else(|_| format!("code {code}"), |s| s.name().to_string())
}

fn reason_name(code: u32) -> String {
    match Reason::try_from(code) {
        Ok(Reason::None) => String::new(),
        Ok(r) => r.name().to_string(),
        Err(_) => format!("code {code}"),
    }
}

pub fn run(a: &Args) -> Result<()> {
    let mut rec = Recorder::create(&a.out).with_context(|| "creating the recording").or_config()?;
    let config = ipc::config().or_config()?;
    let node = ipc::node("recorder", &config)?;
    let pairs_svc = ipc::pairs_service(&node)?;
    let pairs_sub = pairs_svc.subscriber_builder().create().or_ipc("pairs subscriber")?;
    let pair_events = ipc::event_service(&node, fastreg_messages::PAIRS_SERVICE)?;
    let pair_listener = pair_events.listener_builder().create().or_ipc("pairs listener")?;
    let poses_svc = ipc::poses_service(&node)?;
    let poses_sub = poses_svc.subscriber_builder().create().or_ipc("poses subscriber")?;
    let pose_events = ipc::event_service(&node, fastreg_messages::POSES_SERVICE)?;
    let pose_listener = pose_events.listener_builder().create().or_ipc("poses listener")?;
    let inliers_svc = ipc::inliers_service(&node)?;
    let inliers_sub = inliers_svc.subscriber_builder().create().or_ipc("inliers subscriber")?;
    let waitset = WaitSetBuilder::new().create::<Svc>().or_ipc("waitset")?;
    let mut agents: BTreeMap<u32, AgentPorts> = BTreeMap::new();
    let mut discovery = ipc::Discovery::new(&config, Duration::from_millis(a.discovery_ms), Duration::from_secs(10));
    // stage stamps are CLOCK_MONOTONIC; the recording is logged on the Unix clock
    let unix_offset = realtime_ns() - now_ns() as i64;
    let unix = |mono: u64| mono as i64 + unix_offset;
    let mut mem = Memory::default();
    let mut last_input = Instant::now();
    let mut failed_writes = 0u64;
    tracing::info!(out = %a.out.display(), "recorder up");
    let mut written = |r: std::result::Result<(), fastreg_bag::Error>| {
        if let Err(e) = r {
            failed_writes += 1;
            tracing::warn!(failed_writes, "{e}");
        }
    };
    loop {
        if discovery.due() {
            discovery.scan("cloud", &mut agents, |id| open_agent(&node, id))?;
        }
        let mut listeners: Vec<&Listener<Svc>> = agents.values().map(|p| &p.listener).collect();
        listeners.extend([&pair_listener, &pose_listener]);
        if !ipc::wait_any(&waitset, &listeners, Duration::from_millis(100))? {
            tracing::info!("termination requested");
            break;
        }
        for (&id, p) in agents.iter_mut() {
            while let Ok(Some(s)) = p.cloud_sub.receive() {
                let h = *s.user_header();
                p.last_seen = Instant::now();
                last_input = Instant::now();
                if h.has_gt == 1
                    && let Some(w) = pose_of(&h.gt_world_from_sensor)
                {
                    mem.world.insert((id, h.seq), w);
                }
                if h.seq % a.cloud_every.max(1) == 0 {
                    let c =
                        PointCloud::new(s.payload().iter().map(|q| Point::new(q.x, q.y, q.z, q.intensity)).collect());
                    written(rec.cloud(id, unix(h.stamps_ns[Stage::Sensor as usize]), &c));
                }
            }
            while let Ok(Some(s)) = p.feature_sub.receive() {
                let h = *s.user_header();
                last_input = Instant::now();
                let kp: Vec<[f32; 3]> = s.payload().iter().map(|r| r.xyz).collect();
                written(rec.keypoints(id, unix(h.stamps_ns[Stage::Sensor as usize]), &kp));
            }
        }
        while let Ok(Some(s)) = pairs_sub.receive() {
            let m: PairMsg = *s;
            last_input = Instant::now();
            let (Some(est), gt) = (pose_of(&m.target_from_source), pose_of(&m.gt_target_from_source)) else {
                tracing::warn!(source = m.source, target = m.target, "a pair estimate that is no pose; not recorded");
                continue;
            };
            let stamp = unix(m.stamps_ns[Stage::Sensor as usize]);
            let p = PairEstimate {
                header: RosHeader { stamp_ns: stamp, frame_id: fastreg_bag::record::agent_frame(m.target) },
                frame: m.source_seq.max(m.target_seq),
                source_agent: m.source,
                target_agent: m.target,
                status: status_name(m.status),
                reason: reason_name(m.reason),
                confidence: m.confidence,
                inliers: m.inliers,
                target_from_source: est,
                ground_truth: gt.filter(|_| m.has_gt == 1),
            };
            written(rec.pair(&p));
            mem.pairs.insert((m.source, m.target, m.source_seq, m.target_seq), m);
        }
        while let Ok(Some(s)) = inliers_sub.receive() {
            let h = *s.user_header();
            let key = (h.source, h.target, h.source_seq, h.target_seq);
            let pair = mem.pairs.get(&key);
            // lines under the ground truth when known (a wrong correspondence is then a long line)
            let place = mem
                .truth(h.target, h.target_seq, h.source, h.source_seq)
                .or_else(|| pair.and_then(|m| pose_of(&m.target_from_source)))
                .unwrap_or_else(Pose::identity);
            let stamp = pair.map_or_else(realtime_ns, |m| unix(m.stamps_ns[Stage::Sensor as usize]));
            let rows: Vec<([f32; 3], [f32; 3])> = s.payload().iter().map(|r| (r.source, r.target)).collect();
            written(rec.inliers(h.source, h.target, stamp, &rows, &place));
        }
        while let Ok(Some(s)) = poses_sub.receive() {
            let m: PoseMsg = *s;
            last_input = Instant::now();
            let stamp = unix(m.stamps_ns[Stage::Sensor as usize]);
            let status = Status::try_from(m.status).ok();
            let ego_from_agent = pose_of(&m.ego_from_agent).unwrap_or_else(Pose::identity);
            let p = FusedPose {
                header: RosHeader { stamp_ns: stamp, frame_id: fastreg_bag::record::EGO_FRAME.into() },
                frame: m.seq,
                agent: m.agent,
                status: status_name(m.status),
                reason: reason_name(m.reason),
                confidence: m.confidence,
                ego_from_agent,
                covariance_diagonal: m.covariance_diag,
            };
            if mem.ego_frames.insert(m.seq) {
                written(rec.ego(m.ego, stamp));
            }
            let on_tf = matches!(status, Some(Status::Registered | Status::Tracked));
            written(rec.fused(&p, on_tf));
            if let Some(t) = mem.truth(m.ego, m.seq, m.agent, m.seq) {
                written(rec.ground_truth(stamp, &[(m.agent, t)]));
            }
        }
        mem.trim();
        if a.idle_exit_s > 0.0 && last_input.elapsed().as_secs_f64() > a.idle_exit_s {
            tracing::info!("idle; exiting");
            break;
        }
    }
    let counts = rec.counts.clone();
    let path = rec.finish()?;
    tracing::info!(out = %path.display(), ?counts, failed_writes, "recording written");
    Ok(())
}
