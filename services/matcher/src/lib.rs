//! Cross-agent matching: keeps the newest encoded features of every agent and, for each pair the
//! policy selects, runs the pair half of FastReg (cross attention, matching, RANSAC; semantics §2-4) on
//! the cached features, publishing `target_from_source` on `fastreg/pairs`. A new frame of one agent
//! re-matches only the pairs it is in; nothing is re-encoded.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_messages::ipc::{self, EV_DATA, EventService, FeatureService, Svc};
use fastreg_messages::{
    FEATURE_DIM, FeatureRow, Header, LAYOUT_VERSION, MAX_KEYPOINTS, MIN_KEYPOINTS, PairMsg, Stage, keypoints_in_range,
    now_ns, pose_of, rows_of,
};
use fastreg_network::{EncodedCloud, FastReg, Network, pipeline::FastRegConfig};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Registers agent pairs from cached features and publishes the estimates")]
pub struct Args {
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// `ego`: every agent against the ego; `all`: every pair.
    #[arg(long, default_value = "ego")]
    pub policy: String,
    /// The ego agent (default: the lowest id seen).
    #[arg(long)]
    pub ego: Option<u32>,
    /// Clouds further apart in sensor time than this are not paired (ms).
    #[arg(long, default_value_t = 60.0)]
    pub max_skew_ms: f64,
    #[arg(long, default_value_t = 300)]
    pub discovery_ms: u64,
    #[arg(long, default_value_t = 3.0)]
    pub stale_s: f64,
    /// Exit after this many seconds without any features (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
}

struct AgentPorts {
    _features: FeatureService,
    subscriber: Subscriber<Svc, [FeatureRow], Header>,
    _events: EventService,
    listener: Listener<Svc>,
    last_seen: Instant,
    /// The newest features and their header.
    latest: Option<(Header, EncodedCloud)>,
}

fn open_agent(node: &Node<Svc>, agent: u32) -> Result<AgentPorts> {
    let features = ipc::features_service(node, agent)?;
    let subscriber = features
        .subscriber_builder()
        .history_request(1)
        .create()
        .map_err(|e| anyhow::anyhow!("agent {agent}: features subscriber: {e:?}"))?;
    let events = ipc::event_service(node, &fastreg_messages::features_service(agent))?;
    let listener = events.listener_builder().create().map_err(|e| anyhow::anyhow!("agent {agent}: listener: {e:?}"))?;
    Ok(AgentPorts {
        _features: features,
        subscriber,
        _events: events,
        listener,
        last_seen: Instant::now(),
        latest: None,
    })
}

/// The pairs (source, target) to match when `changed` has new features.
pub fn pairs_for(policy: &str, ego: u32, changed: u32, present: &[u32]) -> Vec<(u32, u32)> {
    match policy {
        "all" => present
            .iter()
            .filter(|&&x| x != changed)
            .map(|&x| if x < changed { (changed, x) } else { (x, changed) })
            .collect(),
        _ if changed == ego => present.iter().filter(|&&x| x != ego).map(|&x| (x, ego)).collect(),
        _ => {
            if present.contains(&ego) {
                vec![(changed, ego)]
            } else {
                Vec::new()
            }
        }
    }
}

pub fn run(a: &Args) -> Result<()> {
    let simd = fastreg_network::simd::check_env().context(fastreg_network::simd::ENV)?;
    tracing::info!(%simd, "kernels run at this SIMD level");
    anyhow::ensure!(a.policy == "ego" || a.policy == "all", "--policy {}: expected ego or all", a.policy);
    let weights = fastreg_network::weights::resolve(a.weights.as_deref())?;
    let net = Network::load(&weights).with_context(|| format!("loading {}", weights.display()))?;
    let fr = FastReg::new(net, FastRegConfig::default());
    let config = ipc::config()?;
    let node = ipc::node("matcher", &config)?;
    let pairs_svc = ipc::pairs_service(&node)?;
    let publisher = pairs_svc.publisher_builder().create().map_err(|e| anyhow::anyhow!("pairs publisher: {e:?}"))?;
    let pair_events = ipc::event_service(&node, fastreg_messages::PAIRS_SERVICE)?;
    let notifier = pair_events.notifier_builder().create().map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;
    let waitset = WaitSetBuilder::new().create::<Svc>().map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let mut agents: BTreeMap<u32, AgentPorts> = BTreeMap::new();
    let mut last_scan: Option<Instant> = None;
    let mut last_features = Instant::now();
    let (mut dropped, mut matched) = (0u64, 0u64);
    tracing::info!(policy = %a.policy, "matcher up");
    loop {
        if last_scan.is_none_or(|t| t.elapsed() >= Duration::from_millis(a.discovery_ms)) {
            last_scan = Some(Instant::now());
            ipc::rediscover(
                &config,
                "features",
                &mut agents,
                |id| open_agent(&node, id).map_err(|e| Box::new(format!("{e:#}")) as _),
                |p| p.last_seen.elapsed().as_secs_f64() > a.stale_s,
            )?;
        }
        let listeners: Vec<&Listener<Svc>> = agents.values().map(|p| &p.listener).collect();
        if !ipc::wait_any(&waitset, &listeners, Duration::from_millis(100))? {
            tracing::info!(matched, dropped, "termination requested");
            return Ok(());
        }
        let mut changed = Vec::new();
        for (&id, p) in agents.iter_mut() {
            let mut newest = None;
            while let Ok(Some(s)) = p.subscriber.receive() {
                newest = Some(s);
            }
            let Some(s) = newest else { continue };
            p.last_seen = Instant::now();
            last_features = Instant::now();
            let received = now_ns();
            let mut h = *s.user_header();
            let rows = s.payload();
            let bad = if h.layout != LAYOUT_VERSION {
                Some(format!("layout {}", h.layout))
            } else if h.agent != id || !keypoints_in_range(rows.len()) {
                Some(format!("agent {} with {} rows ({MIN_KEYPOINTS}..={MAX_KEYPOINTS} accepted)", h.agent, rows.len()))
            } else if rows.iter().any(|r| !r.f.iter().chain(&r.xyz).all(|v| v.is_finite())) {
                Some("non-finite features".into())
            } else {
                None
            };
            if let Some(why) = bad {
                dropped += 1;
                tracing::warn!(agent = id, dropped, "dropped malformed features: {why}");
                continue;
            }
            h.stamps_ns[Stage::MatcherIn as usize] = received;
            let enc = EncodedCloud {
                keypoints: rows.iter().map(|r| r.xyz).collect(),
                features: rows.iter().flat_map(|r| r.f.iter().copied()).collect(),
                encode_ms: 0.0,
                self_attention_ms: 0.0,
                encoder_macs: 0,
                encoder_times: Default::default(),
            };
            debug_assert_eq!(enc.features.len(), rows.len() * FEATURE_DIM);
            p.latest = Some((h, enc));
            changed.push(id);
        }
        let present: Vec<u32> = agents.iter().filter(|(_, p)| p.latest.is_some()).map(|(id, _)| *id).collect();
        let Some(ego) = a.ego.or_else(|| present.first().copied()) else { continue };
        let mut todo: Vec<(u32, u32)> = changed.iter().flat_map(|&c| pairs_for(&a.policy, ego, c, &present)).collect();
        todo.sort_unstable();
        todo.dedup();
        for (s, t) in todo {
            let (Some((hs, es)), Some((ht, et))) = (&agents[&s].latest, &agents[&t].latest) else { continue };
            let skew =
                (hs.stamps_ns[Stage::Sensor as usize] as f64 - ht.stamps_ns[Stage::Sensor as usize] as f64).abs();
            if skew > a.max_skew_ms * 1e6 {
                continue;
            }
            let _span = tracing::debug_span!("match", source = s, target = t, seq = ht.seq).entered();
            let t0 = Instant::now();
            let r = match fr.register_encoded(es, et) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!(source = s, target = t, "registration failed: {e}");
                    continue;
                }
            };
            let newer = if hs.stamps_ns[Stage::MatcherIn as usize] >= ht.stamps_ns[Stage::MatcherIn as usize] {
                hs
            } else {
                ht
            };
            let mut m = PairMsg {
                source: s,
                target: t,
                inliers: r.ransac.inliers as u32,
                source_seq: hs.seq,
                target_seq: ht.seq,
                target_from_source: rows_of(&r.target_from_source),
                fitness: r.ransac.fitness,
                stamps_ns: newer.stamps_ns,
                match_ms: t0.elapsed().as_secs_f64() * 1e3,
                ..Default::default()
            };
            if hs.has_gt == 1
                && ht.has_gt == 1
                && let (Some(wt), Some(ws)) = (pose_of(&ht.gt_world_from_sensor), pose_of(&hs.gt_world_from_sensor))
            {
                let gt = wt.inverse() * ws;
                m.gt_target_from_source = rows_of(&gt);
                m.has_gt = 1;
            }
            m.stamps_ns[Stage::MatcherOut as usize] = now_ns();
            match publisher.send_copy(m) {
                Ok(_) => {
                    matched += 1;
                    let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
                }
                Err(e) => tracing::warn!("sending a pair failed: {e:?}"),
            }
        }
        if a.idle_exit_s > 0.0 && last_features.elapsed().as_secs_f64() > a.idle_exit_s {
            tracing::info!(matched, dropped, "idle; exiting");
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::pairs_for;

    #[test]
    fn policies_rematch_only_the_changed_agents_pairs() {
        let present = [0, 1, 2, 3];
        assert_eq!(pairs_for("ego", 0, 2, &present), vec![(2, 0)]);
        assert_eq!(pairs_for("ego", 0, 0, &present), vec![(1, 0), (2, 0), (3, 0)]);
        assert_eq!(pairs_for("ego", 0, 2, &[1, 2]), Vec::<(u32, u32)>::new());
        assert_eq!(pairs_for("all", 0, 2, &present), vec![(2, 0), (2, 1), (3, 2)]);
    }
}
