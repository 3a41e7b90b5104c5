//! Feature encoding: every agent's cloud is encoded once (encoder + self attention, both per cloud,
//! semantics §1-2) and its keypoints (`--keypoints`, 2048 by default) with their features are published
//! on `fastreg/agent/<id>/features`, so the matcher reuses them for every pair the agent is in.
//!
//! Agents are discovered by scanning for `fastreg/agent/*/cloud` services and join at run time; an
//! agent that sent nothing for `--stale-s` leaves. Each wake-up encodes only
//! the newest cloud per agent (older ones are dropped: latency over completeness). A malformed
//! message is counted and dropped.

use fastreg_messages::ipc::OrIpc;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_messages::OrConfig;
use fastreg_messages::ipc::{self, CloudService, EV_DATA, EventService, FeatureService, Svc};
use fastreg_messages::{FEATURE_DIM, FeatureRow, Header, MAX_KEYPOINTS, Stage, now_ns};
use fastreg_network::{FastReg, Network, pipeline::FastRegConfig};
use fastreg_registration::{Point, PointCloud};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Encodes every agent's cloud once and publishes its features")]
pub struct Args {
    /// Weights (default: `FASTREG_WEIGHTS`, else the shipped model).
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// Density: keypoints per cloud `K` (the paper's 512 up to 2048, SA2/SA4 by the preset rule) or
    /// the centres of SA2,SA3,SA4 (SA3 = keypoints). The default is 2048 keypoints with SA2 and SA4 as
    /// in the official network.
    #[arg(long, default_value_t = fastreg_network::DEFAULT_CENTRES, value_parser = fastreg_network::parse_density)]
    pub keypoints: fastreg_network::Centres,
    /// Milliseconds between discovery scans.
    #[arg(long, default_value_t = 300)]
    pub discovery_ms: u64,
    /// An agent that sent nothing for this long leaves (s).
    #[arg(long, default_value_t = 3.0)]
    pub stale_s: f64,
    /// Exit after this many seconds without any cloud (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
    /// `demand`: encode only the agents the matcher asks for while its demand is fresh (tracked
    /// pairs need no features), every agent otherwise; `all`: every agent's every cloud.
    #[arg(long, value_enum, default_value_t = Encode::Demand)]
    pub encode: Encode,
    /// A demand older than this is stale (ms): the encoder then encodes every agent.
    #[arg(long, default_value_t = 1500)]
    pub demand_fresh_ms: u64,
    /// Scheduling niceness added at start (the matcher's tracking must not wait behind encodings).
    #[arg(long, default_value_t = 0)]
    pub nice: i32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Encode {
    Demand,
    All,
}

struct AgentPorts {
    _clouds: CloudService,
    subscriber: Subscriber<Svc, [fastreg_messages::WirePoint], Header>,
    _cloud_events: EventService,
    listener: Listener<Svc>,
    _features: FeatureService,
    publisher: Publisher<Svc, [FeatureRow], Header>,
    _feature_events: EventService,
    notifier: Notifier<Svc>,
    last_seen: Instant,
    encoded: u64,
}

impl ipc::Member for AgentPorts {
    fn last_seen(&self) -> Instant {
        self.last_seen
    }
}

fn open_agent(node: &Node<Svc>, agent: u32) -> Result<AgentPorts> {
    let e = |what: &str| format!("agent {agent}: {what}");
    let clouds = ipc::cloud_service(node, agent)?;
    let subscriber = clouds.subscriber_builder().history_request(1).create().or_ipc(e("subscriber"))?;
    let cloud_events = ipc::event_service(node, &fastreg_messages::cloud_service(agent))?;
    let listener = cloud_events.listener_builder().create().or_ipc(e("listener"))?;
    let features = ipc::features_service(node, agent)?;
    let publisher = features
        .publisher_builder()
        .initial_max_slice_len(MAX_KEYPOINTS)
        .max_loaned_samples(1)
        .create()
        .or_ipc(e("features publisher"))?;
    let feature_events = ipc::event_service(node, &fastreg_messages::features_service(agent))?;
    let notifier = feature_events.notifier_builder().create().or_ipc(e("notifier"))?;
    Ok(AgentPorts {
        _clouds: clouds,
        subscriber,
        _cloud_events: cloud_events,
        listener,
        _features: features,
        publisher,
        _feature_events: feature_events,
        notifier,
        last_seen: Instant::now(),
        encoded: 0,
    })
}

pub fn run(a: &Args) -> Result<()> {
    let simd = fastreg_network::simd::check_env().context(fastreg_network::simd::ENV).or_config()?;
    tracing::info!(%simd, "kernels run at this SIMD level");
    let weights = fastreg_network::weights::resolve(a.weights.as_deref()).or_config()?;
    let net = Network::load(&weights)
        .and_then(|n| n.with_density(a.keypoints))
        .with_context(|| format!("loading {}", weights.display()))
        .or_config()?;
    let fr = FastReg::new(net, FastRegConfig::default());
    if a.nice != 0 {
        // SAFETY: nice(2) only changes this process's scheduling priority.
        let r = unsafe { libc::nice(a.nice) };
        tracing::info!(nice = r, "scheduling priority lowered");
    }
    let config = ipc::config().or_config()?;
    let node = ipc::node("encoder", &config)?;
    let demand_svc = ipc::demand_service(&node)?;
    let demand_sub = demand_svc.subscriber_builder().create().or_ipc("demand subscriber")?;
    // the newest demand: agents, most valuable first, when it arrived, and when the matcher issued
    // it; and when each agent's newest features went out (the same monotonic clock)
    let mut demand: Option<(Vec<u32>, Instant, u64)> = None;
    let mut published_ns: BTreeMap<u32, u64> = BTreeMap::new();
    let (mut skipped, mut encoded_total) = (0u64, 0u64);
    let waitset = WaitSetBuilder::new().create::<Svc>().or_ipc("waitset")?;
    let mut agents: BTreeMap<u32, AgentPorts> = BTreeMap::new();
    let mut discovery = ipc::Discovery::new(
        &config,
        Duration::from_millis(a.discovery_ms),
        Duration::try_from_secs_f64(a.stale_s.max(0.0)).unwrap_or(Duration::MAX),
    );
    let mut last_cloud = Instant::now();
    let mut dropped = 0u64;
    tracing::info!(weights = %weights.display(), density = %a.keypoints, "encoder up");
    loop {
        if discovery.due() {
            discovery.scan("cloud", &mut agents, |id| open_agent(&node, id))?;
        }
        let listeners: Vec<&Listener<Svc>> = agents.values().map(|p| &p.listener).collect();
        if !ipc::wait_any(&waitset, &listeners, Duration::from_millis(100))? {
            tracing::info!(dropped, skipped, encoded = encoded_total, "termination requested");
            return Ok(());
        }
        while let Ok(Some(d)) = demand_sub.receive() {
            match d.agents() {
                Ok(ag) => demand = Some((ag.to_vec(), Instant::now(), d.issued_ns)),
                Err(why) => {
                    dropped += 1;
                    tracing::warn!(dropped, "dropped a malformed demand: {why}");
                }
            }
        }
        let wanted: Option<(&[u32], u64)> = match (&demand, a.encode) {
            (Some((ag, at, issued)), Encode::Demand) if at.elapsed() < Duration::from_millis(a.demand_fresh_ms) => {
                Some((ag, *issued))
            }
            _ => None,
        };
        let order = encode_order(wanted, &agents.keys().copied().collect::<Vec<_>>(), &published_ns);
        for (&id, p) in agents.iter_mut() {
            // not needed now: the newest clouds stay queued (safe overflow keeps the newest) for
            // when a demand names the agent; the agent is still alive
            if !order.contains(&id) && p.subscriber.has_samples().unwrap_or(false) {
                skipped += 1;
                p.last_seen = Instant::now();
                last_cloud = Instant::now();
            }
        }
        // Take every agent's newest cloud first, then encode them: the clouds of one round are of
        // one moment, so a pair's two features come from the same frame however long each encoding
        // takes (taking each after the one before had been encoded paired frames 200 ms apart).
        let mut batch: Vec<(u32, Header, u64, PointCloud)> = Vec::new();
        for id in order {
            let Some(p) = agents.get_mut(&id) else { continue };
            // the newest cloud only
            let mut newest = None;
            loop {
                match p.subscriber.receive() {
                    Ok(Some(s)) => newest = Some(s),
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(agent = id, "receive failed: {e:?}");
                        break;
                    }
                }
            }
            let Some(sample) = newest else { continue };
            p.last_seen = Instant::now();
            last_cloud = Instant::now();
            let received = now_ns();
            let h = *sample.user_header();
            if let Err(why) = fastreg_messages::check_cloud(&h, sample.payload(), id) {
                dropped += 1;
                tracing::warn!(agent = id, dropped, "dropped a malformed cloud: {why}");
                continue;
            }
            let cloud =
                PointCloud::new(sample.payload().iter().map(|w| Point::new(w.x, w.y, w.z, w.intensity)).collect());
            drop(sample);
            // too few voxels, a line, or coordinates beyond the search's range: not registrable
            if let Err(why) = fastreg_network::pipeline::check_encodable(&cloud) {
                dropped += 1;
                tracing::warn!(agent = id, seq = h.seq, dropped, "dropped a cloud: {why}");
                continue;
            }
            batch.push((id, h, received, cloud));
        }
        for (id, h, received, cloud) in batch {
            let Some(p) = agents.get_mut(&id) else { continue };
            let _span = tracing::debug_span!("encode", agent = id, seq = h.seq, points = cloud.len()).entered();
            let enc = match fr.encode(&cloud) {
                Ok(e) => e,
                Err(e) => {
                    dropped += 1;
                    tracing::warn!(agent = id, dropped, "encoding failed: {e}");
                    continue;
                }
            };
            let mut out = match p.publisher.loan_slice_uninit(enc.keypoints.len()) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(agent = id, "cannot loan a features sample: {e:?}");
                    continue;
                }
            };
            let mut hh = h;
            hh.stamps_ns[Stage::EncoderIn as usize] = received;
            *out.user_header_mut() = hh;
            let mut out = out.write_from_fn(|i| {
                let mut r = FeatureRow { xyz: enc.keypoints[i], ..Default::default() };
                r.f.copy_from_slice(&enc.features[i * FEATURE_DIM..(i + 1) * FEATURE_DIM]);
                r
            });
            out.user_header_mut().stamps_ns[Stage::EncoderOut as usize] = now_ns();
            if let Err(e) = out.send() {
                tracing::warn!(agent = id, "sending features failed: {e:?}");
                continue;
            }
            let _ = p.notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
            published_ns.insert(id, now_ns());
            p.encoded += 1;
            encoded_total += 1;
            tracing::debug!(agent = id, seq = h.seq, ms = enc.encode_ms + enc.self_attention_ms, "encoded");
        }
        if a.idle_exit_s > 0.0 && last_cloud.elapsed().as_secs_f64() > a.idle_exit_s {
            tracing::info!(agents = agents.len(), dropped, skipped, encoded = encoded_total, "idle; exiting");
            return Ok(());
        }
    }
}

/// The agents to encode this round: the demanded ones in the demand's order (a demand is the
/// agents and when it was issued), or without a fresh demand every agent present. An agent whose
/// features went out after the demand was issued is not encoded again for it: the matcher had not
/// seen them yet, and issues a new demand when they come.
fn encode_order(wanted: Option<(&[u32], u64)>, present: &[u32], published_ns: &BTreeMap<u32, u64>) -> Vec<u32> {
    let mut order: Vec<u32> = match wanted {
        Some((w, issued)) => w
            .iter()
            .copied()
            .filter(|id| present.contains(id) && published_ns.get(id).is_none_or(|&p| p < issued))
            .collect(),
        None => present.to_vec(),
    };
    order.dedup();
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A demand names agents in its order; one whose features went out after the demand was issued
    /// waits for the next demand; without a demand every agent present is encoded.
    #[test]
    fn a_demand_issued_before_an_agents_features_does_not_encode_it_again() {
        let published = BTreeMap::from([(4, 1_000), (7, 3_000)]);
        let present = [0, 1, 4, 7];
        assert_eq!(encode_order(Some((&[7, 4, 9, 0], 2_000)), &present, &published), vec![4, 0]);
        assert_eq!(encode_order(Some((&[7, 4, 0], 3_500)), &present, &published), vec![7, 4, 0]);
        assert_eq!(encode_order(None, &present, &published), vec![0, 1, 4, 7]);
        assert_eq!(encode_order(Some((&[], 9_000)), &present, &published), Vec::<u32>::new());
    }
}
