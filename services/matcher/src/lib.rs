//! Cross-agent matching and tracking. For each pair the policy selects, a pair with a track is
//! refined from the track's prediction on the agents' voxelised clouds (`fastreg_tracking`, a few
//! milliseconds); a pair without one, or one due for a check, is registered globally by the pair
//! half of FastReg (cross attention, matching, RANSAC; semantics §2-4) on the agents' cached
//! features, which the matcher asks the encoder for on `fastreg/demand`. Every estimate is verified
//! and published on `fastreg/pairs` with its status and calibrated confidence; one below the
//! threshold goes out as "no registration" with its reason. Work older than its deadline is dropped
//! and counted.

use fastreg_messages::ipc::OrIpc;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fastreg_messages::OrConfig;
use fastreg_messages::ipc::{self, EV_DATA, Svc};
use fastreg_messages::{DemandMsg, FEATURE_DIM, Header, MAX_DEMAND, PairMsg, Policy, Reason, Stage, Status, now_ns};
use fastreg_network::{EncodedCloud, FastReg, Network, pipeline::FastRegConfig};
use fastreg_registration::{Point, PointCloud};
use fastreg_tracking::cloud::CloudConfig;
use fastreg_tracking::{
    Apart, ConfidenceModel, Outcome, PairConfig, PairFrame, PairTracker, Schedule, TrackCloud, Want, confirm_start,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

mod ports;
mod publish;
mod worker;

use ports::{CloudPorts, FeaturePorts, open_clouds, open_features};
use publish::{carry_forward, pair_msg};
use worker::{Done, Job, spawn_worker};

/// The shipped calibration (`models/confidence.json`), built into the matcher.
pub const SHIPPED_CONFIDENCE: &str = include_str!("../../../models/confidence.json");

/// The shipped confidence model.
pub fn shipped_confidence() -> ConfidenceModel {
    #[allow(clippy::expect_used)]
    ConfidenceModel::from_json(SHIPPED_CONFIDENCE).expect("models/confidence.json is checked by a test")
}

#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Registers and tracks agent pairs and publishes the estimates with their confidence")]
pub struct Args {
    #[arg(long)]
    pub weights: Option<std::path::PathBuf>,
    /// `ego` (every agent against the ego) or `all` (every pair).
    #[arg(long, default_value_t = Policy::Ego)]
    pub policy: Policy,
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
    /// Exit after this many seconds without any cloud or features (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0.0)]
    pub idle_exit_s: f64,
    /// A tracked pair whose newer cloud is older than this when its turn comes is dropped (ms).
    #[arg(long, default_value_t = 150)]
    pub deadline_ms: u64,
    /// A global registration whose features are older than this is dropped (ms; 0: never, for
    /// sources replayed faster than real time).
    #[arg(long, default_value_t = 600)]
    pub global_deadline_ms: u64,
    /// Scheduling niceness of the global registrations' threads (tracking keeps the default).
    #[arg(long, default_value_t = 10)]
    pub global_nice: i32,
    /// Global registrations started per ego frame at most.
    #[arg(long, default_value_t = 1)]
    pub globals_per_frame: usize,
    /// A healthy track is checked by a global registration after this long (s).
    #[arg(long, default_value_t = 5.0)]
    pub recheck_s: f64,
    /// A pair whose acquisitions failed waits out its whole backoff, even with the global slot
    /// idle (by default it takes a slot that no other pair wants).
    #[arg(long)]
    pub no_idle_retries: bool,
    /// A pair without a track is not registered while the agents' GNSS positions put it more than
    /// this many σ of their distance error beyond the 30 m pair range (clouds without GNSS are
    /// scheduled from lidar alone; a negative value ignores GNSS).
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    pub gnss_sigmas: f64,
    /// Register every pair globally at every frame (no tracking): the fleet before tracking.
    #[arg(long)]
    pub no_tracking: bool,
    /// Pair matching of global registrations: `c2f:COARSE:RADIUS:ATTENTION` (coarse to fine, the
    /// default) or `dense` (the official).
    #[arg(long, default_value_t = fastreg_network::pipeline::DEFAULT_MATCHING, value_parser = fastreg_network::pipeline::PairMatching::parse)]
    pub matching: fastreg_network::pipeline::PairMatching,
    /// A confidence model (default: the shipped `models/confidence.json`).
    #[arg(long)]
    pub confidence: Option<std::path::PathBuf>,
}

/// (source, target) agents.
pub(crate) type Pair = (u32, u32);
/// (source seq, target seq).
type Frames = (u64, u64);

/// Clouds kept per agent: a global registration finishes a few frames after its clouds were taken,
/// verifies on them, and tracks forward through the newer ones.
pub(crate) const RECENT: usize = 8;

/// A global registration of a trackable pair may pair features this far apart in sensor time (s):
/// the agents' odometry bridges the gap.
const MAX_ODOMETRY_SKEW_S: f64 = 1.0;

pub(crate) fn sensor_s(h: &Header) -> f64 {
    h.stamps_ns[Stage::Sensor as usize] as f64 * 1e-9
}

/// Per pair: the tracker, the frames already handled, and a pending global request.
pub(crate) struct PairState {
    pub(crate) tracker: PairTracker,
    /// (source seq, target seq) of the last tracked or announced frame, and of the last global.
    pub(crate) tracked: Option<(u64, u64)>,
    pub(crate) globaled: Option<(u64, u64)>,
    /// A global registration asked for at this instant, and what for (the queue's value order).
    pub(crate) wanted: Option<(Want, Instant)>,
}

/// Counters the matcher logs.
#[derive(Debug, Default)]
struct Counts {
    malformed: u64,
    published: u64,
    tracked: u64,
    globals: u64,
    stale: u64,
    expired: u64,
    /// Frames tracked right after a global registration, from its frame up to the newest.
    caught_up: u64,
    /// Frames carried forward after their deadline (they advance the track, are not published).
    late: u64,
    /// Global registrations on features of two instants (they seed the track, are not published).
    two_instants: u64,
}

pub fn run(a: &Args) -> Result<()> {
    let simd = fastreg_network::simd::check_env().context(fastreg_network::simd::ENV).or_config()?;
    tracing::info!(%simd, "kernels run at this SIMD level");
    let weights = fastreg_network::weights::resolve(a.weights.as_deref()).or_config()?;
    let net = Network::load(&weights).with_context(|| format!("loading {}", weights.display())).or_config()?;
    let cfg = FastRegConfig { matching: a.matching, ..Default::default() };
    let (jobs, done) = spawn_worker(FastReg::new(net, cfg), a.global_nice)?;
    let model = match &a.confidence {
        Some(p) => std::fs::read_to_string(p)
            .with_context(|| format!("reading {}", p.display()))
            .and_then(|t| Ok(ConfidenceModel::from_json(&t)?))
            .or_config()?,
        None => shipped_confidence(),
    };
    // Tracking's parallel loops are short (a few thousand nearest queries, well under a
    // millisecond): they run inline on the matcher's own thread, a pool of one, where a hop into a
    // shared pool and back would cost more than the loop.
    let serial = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "matcher".into())
        .build()
        .context("building the matcher's thread")?;
    serial.install(move || serve(a, &jobs, &done, &model))
}

/// The matcher loop: clouds and features in, odometry and tracking every frame, globals on the
/// worker, estimates out.
fn serve(a: &Args, jobs: &mpsc::Sender<Job>, done: &mpsc::Receiver<Done>, model: &ConfidenceModel) -> Result<()> {
    let mut in_flight: Option<(u32, u32)> = None;
    let schedule = Schedule {
        globals_per_frame: a.globals_per_frame,
        recheck_s: a.recheck_s,
        idle_retries: !a.no_idle_retries,
        gnss_sigmas: a.gnss_sigmas,
        ..Default::default()
    };
    let cloud_cfg = CloudConfig::default();
    let config = ipc::config().or_config()?;
    let node = ipc::node("matcher", &config)?;
    let pairs_svc = ipc::pairs_service(&node)?;
    let publisher = pairs_svc.publisher_builder().create().or_ipc("pairs publisher")?;
    let pair_events = ipc::event_service(&node, fastreg_messages::PAIRS_SERVICE)?;
    let notifier = pair_events.notifier_builder().create().or_ipc("notifier")?;
    let demand_svc = ipc::demand_service(&node)?;
    let demand_pub = demand_svc.publisher_builder().create().or_ipc("demand publisher")?;
    // a global registration's inliers (recorders and viewers; nobody needs to listen)
    let inliers_svc = ipc::inliers_service(&node)?;
    let inliers_pub = inliers_svc
        .publisher_builder()
        .initial_max_slice_len(fastreg_messages::MAX_KEYPOINTS)
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .or_ipc("inliers publisher")?;
    let send_inliers = |h: fastreg_messages::InlierHeader, rows: &[([f32; 3], [f32; 3])]| {
        let rows = &rows[..rows.len().min(fastreg_messages::MAX_KEYPOINTS)];
        let sent = inliers_pub.loan_slice_uninit(rows.len()).map_err(|e| format!("{e:?}")).and_then(|mut s| {
            *s.user_header_mut() = h;
            let s = s.write_from_fn(|i| fastreg_messages::InlierRow { source: rows[i].0, target: rows[i].1 });
            s.send().map_err(|e| format!("{e:?}"))
        });
        if let Err(e) = sent {
            tracing::debug!("sending inliers failed: {e}");
        }
    };
    let waitset = WaitSetBuilder::new().create::<Svc>().or_ipc("waitset")?;
    let mut clouds: BTreeMap<u32, CloudPorts> = BTreeMap::new();
    let mut features: BTreeMap<u32, FeaturePorts> = BTreeMap::new();
    let mut pairs: BTreeMap<(u32, u32), PairState> = BTreeMap::new();
    let mut discovery = ipc::Discovery::new(
        &config,
        Duration::from_millis(a.discovery_ms),
        Duration::try_from_secs_f64(a.stale_s.max(0.0)).unwrap_or(Duration::MAX),
    );
    // A carried frame past the tracking deadline is neither refined nor sent (with
    // `--global-deadline-ms 0`, for sources replayed faster than real time, every one goes out).
    let carry_deadline_ns = (a.global_deadline_ms > 0).then(|| a.deadline_ms * 1_000_000);
    let mut last_input = Instant::now();
    let mut unseen_features = false;
    let mut last_demand: (Vec<u32>, Option<Instant>) = (Vec::new(), None);
    let mut ego_seq: Option<u64> = None;
    let mut n = Counts::default();
    let send = |m: PairMsg, n: &mut Counts| {
        let mut m = m;
        m.stamps_ns[Stage::MatcherOut as usize] = now_ns();
        match publisher.send_copy(m) {
            Ok(_) => {
                n.published += 1;
                let _ = notifier.notify_with_custom_event_id(EventId::new(EV_DATA));
            }
            Err(e) => tracing::warn!("sending a pair failed: {e:?}"),
        }
    };
    tracing::info!(policy = ?a.policy, tracking = !a.no_tracking, "matcher up");
    loop {
        if discovery.due() {
            discovery.scan("cloud", &mut clouds, |id| open_clouds(&node, id))?;
            discovery.scan("features", &mut features, |id| open_features(&node, id))?;
        }
        let listeners: Vec<&Listener<Svc>> =
            clouds.values().map(|p| &p.listener).chain(features.values().map(|p| &p.listener)).collect();
        // with a global in flight, wake often enough to pick its result up promptly
        let wait = Duration::from_millis(if in_flight.is_some() { 5 } else { 50 });
        if !ipc::wait_any(&waitset, &listeners, wait)? {
            tracing::info!(?n, "termination requested");
            return Ok(());
        }
        // newest clouds: prepared once per agent and frame for every pair it is in
        for (&id, p) in clouds.iter_mut() {
            while let Ok(Some(s)) = p.subscriber.receive() {
                p.last_seen = Instant::now();
                last_input = Instant::now();
                let mut h = *s.user_header();
                if let Err(why) = fastreg_messages::check_cloud(&h, s.payload(), id) {
                    n.malformed += 1;
                    tracing::warn!(agent = id, malformed = n.malformed, "dropped a malformed cloud: {why}");
                    continue;
                }
                h.stamps_ns[Stage::MatcherIn as usize] = now_ns();
                let pc = PointCloud::new(s.payload().iter().map(|w| Point::new(w.x, w.y, w.z, w.intensity)).collect());
                drop(s);
                p.pending.push((h, pc));
                // a backlog is settled at once (only the newest cloud is worth waiting for)
                if p.pending.len() > 1 {
                    let newest = p.pending.pop();
                    p.settle(id, &cloud_cfg);
                    p.pending.extend(newest);
                }
            }
        }
        if receive_features(&mut features, &mut n) {
            last_input = Instant::now();
            unseen_features = true;
        }
        let mut present: Vec<u32> = clouds
            .iter()
            .filter(|(_, p)| !p.recent.is_empty() || !p.pending.is_empty())
            .map(|(id, _)| *id)
            .chain(features.iter().filter(|(_, p)| p.latest.is_some()).map(|(id, _)| *id))
            .collect();
        present.sort_unstable();
        present.dedup();
        let Some(ego) = a.ego.or_else(|| present.first().copied()) else { continue };
        let wanted_pairs = a.policy.pairs(ego, &present);
        pairs.retain(|k, _| wanted_pairs.contains(k));
        let mut joined = false;
        for k in &wanted_pairs {
            pairs.entry(*k).or_insert_with(|| {
                joined = true;
                PairState {
                    tracker: PairTracker::new(PairConfig::default()),
                    tracked: None,
                    globaled: None,
                    wanted: None,
                }
            });
        }
        // 1. tracking: every pair whose clouds are new since its last frame; the tracked pairs first,
        // preparing only their agents' clouds (and stepping their odometry), then every other
        // agent's, then the other pairs
        let mut order: Vec<(bool, (u32, u32))> =
            pairs.iter().map(|(k, st)| (!st.tracker.is_tracking() || a.no_tracking, *k)).collect();
        order.sort_unstable();
        let mut settled_all = false;
        for (untracked, (s, t)) in order {
            if untracked && !settled_all {
                for (&id, p) in clouds.iter_mut() {
                    p.settle(id, &cloud_cfg);
                }
                settled_all = true;
            }
            // a pair being acquired (its global registration asked for or running) has its agents'
            // odometry stepped while it waits, so that the registration's next frames are carried
            // at once, with a velocity, instead of stepping from its frame when it returns
            let acquiring = !a.no_tracking
                && (in_flight == Some((s, t)) || pairs.get(&(s, t)).is_some_and(|st| st.wanted.is_some()));
            for id in [s, t] {
                if let Some(p) = clouds.get_mut(&id) {
                    // an agent of a tracked pair has its odometry stepped to its newest cloud
                    if untracked && !acquiring {
                        p.settle(id, &cloud_cfg);
                    } else {
                        p.catch_up(id, &cloud_cfg, None);
                    }
                }
            }
            let newest_cloud = |id: u32| clouds.get(&id).and_then(|p| p.recent.last().cloned());
            let Some(st) = pairs.get_mut(&(s, t)) else { continue };
            let (Some((hs, cs)), Some((ht, ct))) = (newest_cloud(s), newest_cloud(t)) else { continue };
            let key = (hs.seq, ht.seq);
            if st.tracked.is_some_and(|k| k.0 >= key.0 && k.1 >= key.1)
                || (sensor_s(&hs) - sensor_s(&ht)).abs() * 1e3 > a.max_skew_ms
            {
                continue;
            }
            st.tracked = Some(key);
            let newer = sensor_s(&hs).max(sensor_s(&ht));
            if now_ns() as f64 * 1e-9 - newer > a.deadline_ms as f64 * 1e-3 {
                n.stale += 1;
                tracing::debug!(source = s, target = t, stale = n.stale, "dropped a stale pair frame");
                continue;
            }
            if a.no_tracking || !st.tracker.is_tracking() {
                // announce the frame: no track, a global registration is pending or scheduled
                let o = Outcome::unknown();
                let mut m = pair_msg(s, t, &hs, &ht, &o, 0, 0.0);
                let gnss = hs.gnss().zip(ht.gnss()).map(|(a, b)| Apart::between(a, b));
                m.reason = if schedule.beyond_range(gnss) { Reason::GnssOutOfRange } else { Reason::NoTrack } as u32;
                send(m, &mut n);
                continue;
            }
            let _span = tracing::debug_span!("track", source = s, target = t, seq = ht.seq).entered();
            let t0 = Instant::now();
            let motion = clouds.get(&s).zip(clouds.get(&t)).map(|(a, b)| (&a.odometry, &b.odometry));
            let f = PairFrame { t: newer, frames: key, source: &cs, target: &ct, motion };
            match st.tracker.track(&f, model) {
                Ok(o) => {
                    n.tracked += 1;
                    let mut m = pair_msg(s, t, &hs, &ht, &o, 0, 0.0);
                    m.match_ms = t0.elapsed().as_secs_f64() * 1e3;
                    send(m, &mut n);
                }
                Err(e) => tracing::warn!(source = s, target = t, "tracking failed: {e}"),
            }
        }
        for (&id, p) in clouds.iter_mut() {
            p.settle(id, &cloud_cfg);
        }
        let newest_cloud = |id: u32| clouds.get(&id).and_then(|p| p.recent.last().cloned());
        // an agent known only by its features (a remote vehicle over the link) cannot be tracked on
        // clouds: its pairs are registered globally at every frame
        let has_cloud = |id: u32| clouds.get(&id).is_some_and(|p| !p.recent.is_empty());
        let untrackable = |&(s, t): &(u32, u32)| a.no_tracking || !has_cloud(s) || !has_cloud(t);
        // 2. the schedule: at each new ego frame, and when a pair appears, which pairs get a global
        // registration
        let ego_now = newest_cloud(ego)
            .map(|(h, _)| h)
            .or_else(|| features.get(&ego).and_then(|p| p.latest.as_ref().map(|l| l.0)));
        if let Some(h) = ego_now
            && (ego_seq != Some(h.seq) || joined)
        {
            ego_seq = Some(h.seq);
            let t_now = sensor_s(&h);
            // (asked for at every frame, they rank as the schedule would rank them; a pending one
            // keeps the instant it was first asked for, so that it ages like any other request)
            // (a pair that GNSS puts clearly beyond range is not asked for)
            let mut picked: Vec<((u32, u32), Want, Instant)> = pairs
                .iter()
                .filter(|(k, _)| untrackable(k) && !schedule.beyond_range(apart(**k, &clouds, &features)))
                .map(|(k, st)| {
                    let want = schedule.want(t_now, &st.tracker, None).unwrap_or(Want::Recheck);
                    (*k, want, st.wanted.map_or_else(Instant::now, |w| w.1))
                })
                .collect();
            let ready = pairs
                .iter()
                .filter(|(k, st)| st.wanted.is_none() && in_flight != Some(**k) && !untrackable(k))
                .map(|(k, st)| (*k, &st.tracker, apart(*k, &clouds, &features)));
            picked.extend(schedule.pick(t_now, ready).into_iter().map(|(k, w)| (k, w, Instant::now())));
            for (k, want, at) in picked {
                if let Some(st) = pairs.get_mut(&k) {
                    st.wanted = Some((want, at));
                }
            }
        }
        // the pending globals whose features will do, most valuable first
        let ready = ready_globals(a, &pairs, &features, &clouds);
        // expire requests that found no features in time (not one whose features are here and that
        // waits its turn, nor those of pairs known only by their features, which are asked for at
        // every frame)
        for (k, st) in pairs.iter_mut() {
            if a.global_deadline_ms > 0
                && !untrackable(k)
                && st.wanted.is_some_and(|(_, w)| w.elapsed() > Duration::from_millis(a.global_deadline_ms * 2))
                && !ready.iter().any(|r| r.1 == *k)
            {
                st.wanted = None;
                n.expired += 1;
            }
        }
        // 3. the demand: the agents of pending globals whose features will not do, ego first. An
        // agent whose features are fresh for every pending pair of it is not named, so the encoder
        // encodes each needed cloud once rather than at every frame until the global runs.
        let mut demand: Vec<u32> = Vec::new();
        for (&(s, t), st) in &pairs {
            if st.wanted.is_none() || ready.iter().any(|r| r.1 == (s, t)) {
                continue;
            }
            let stale = |x: u32, used: Option<u64>| !fresh_features(x, used, &features, &clouds);
            let mut want: Vec<u32> = [(t, st.globaled.map(|k| k.1)), (s, st.globaled.map(|k| k.0))]
                .into_iter()
                .filter(|&(x, used)| stale(x, used))
                .map(|(x, _)| x)
                .collect();
            if want.is_empty() {
                // both fresh yet not ready (too far apart in time): both again
                want = vec![t, s];
            }
            for x in want {
                if !demand.contains(&x) {
                    demand.push(x);
                }
            }
        }
        demand.sort_by_key(|&x| (x != ego, x));
        demand.truncate(MAX_DEMAND);
        // (also whenever features came since the last one: the encoder does not encode an agent
        // again for a demand issued before its newest features went out)
        if demand != last_demand.0
            || unseen_features
            || last_demand.1.is_none_or(|t| t.elapsed() > Duration::from_millis(500))
        {
            unseen_features = false;
            let mut d = DemandMsg { agents_len: demand.len() as u32, issued_ns: now_ns(), ..Default::default() };
            d.agents[..demand.len()].copy_from_slice(&demand);
            if let Err(e) = demand_pub.send_copy(d) {
                tracing::warn!("sending the demand failed: {e:?}");
            }
            last_demand = (demand, Some(Instant::now()));
        }
        // 4. the next global registration whose features have arrived, the most valuable first
        if in_flight.is_none() {
            in_flight = start_next(&ready, &mut pairs, &features, jobs)?;
        }
        // 5. a finished global registration: verify it on the clouds of its frames, then track
        // forward through the newer clouds, so the track is current (and has a velocity) at once.
        // The next one starts first, so that its cross attention runs while this one is verified
        // and carried forward.
        while let Ok(d) = done.try_recv() {
            // (with the features that came while this round tracked)
            if receive_features(&mut features, &mut n) {
                last_input = Instant::now();
                unseen_features = true;
            }
            in_flight = start_next(&ready_globals(a, &pairs, &features, &clouds), &mut pairs, &features, jobs)?;
            let Job { pair: (s, t), hs, ht, es, et } = d.job;
            let Some(st) = pairs.get_mut(&(s, t)) else { continue };
            let ransac = match d.ransac {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!(source = s, target = t, "registration failed: {e}");
                    continue;
                }
            };
            // an agent known only by its features (over the link) is verified on its keypoints
            let cloud_at = |id: u32, h: &Header, e: &EncodedCloud| -> Option<Arc<TrackCloud>> {
                if let Some(c) = clouds.get(&id).and_then(|p| p.recent.iter().find(|(x, _)| x.seq == h.seq)) {
                    return Some(c.1.clone());
                }
                let pc = PointCloud::new(e.keypoints.iter().map(|p| Point::new(p[0], p[1], p[2], 0.0)).collect());
                TrackCloud::new(&pc, &CloudConfig { sample_voxel: 0.3, ..cloud_cfg.clone() }).ok().map(Arc::new)
            };
            let (Some(cs), Some(ct)) = (cloud_at(s, &hs, &es), cloud_at(t, &ht, &et)) else {
                tracing::warn!(source = s, target = t, "no cloud to verify a global registration on");
                continue;
            };
            let has_cloud = |id: u32| clouds.get(&id).is_some_and(|p| !p.recent.is_empty());
            let untrackable = a.no_tracking || !has_cloud(s) || !has_cloud(t);
            let was_tracking = st.tracker.is_tracking() && !untrackable;
            if untrackable {
                st.tracker = PairTracker::new(PairConfig::default());
            }
            let newer = sensor_s(&hs).max(sensor_s(&ht));
            let t0 = Instant::now();
            let motion =
                clouds.get(&s).zip(clouds.get(&t)).filter(|_| !untrackable).map(|(a, b)| (&a.odometry, &b.odometry));
            let f = PairFrame { t: newer, frames: (hs.seq, ht.seq), source: &cs, target: &ct, motion };
            let o = match st.tracker.global(&f, &ransac, model) {
                Ok(o) => o,
                Err(e) => {
                    tracing::warn!(source = s, target = t, "verification failed: {e}");
                    continue;
                }
            };
            n.globals += 1;
            let verify_ms = t0.elapsed().as_secs_f64() * 1e3;
            tracing::debug!(
                source = s,
                target = t,
                frames = ?(hs.seq, ht.seq),
                inliers = ransac.inliers,
                status = o.status.name(),
                reason = ?o.reason,
                confidence = o.confidence,
                evidence = ?o.evidence,
                "global registration"
            );
            // a check that did not change a healthy track's frame says nothing new downstream
            if was_tracking && o.status != Status::Registered {
                tracing::debug!(source = s, target = t, reason = ?o.reason, "global check did not confirm the track");
                continue;
            }
            let registered = o.status == Status::Registered;
            // a registration tracks forward at once through the newer clouds, predicting from both
            // agents' odometry from its frames on; a new track's first carried frame confirms it
            let mut carried = Vec::new();
            if registered && !untrackable {
                for (id, seq) in [(s, hs.seq), (t, ht.seq)] {
                    if let Some(p) = clouds.get_mut(&id) {
                        p.catch_up(id, &cloud_cfg, Some(seq));
                    }
                }
                if let (Some(ps), Some(pt)) = (clouds.get(&s), clouds.get(&t)) {
                    let held = ((&ps.recent[..], &ps.odometry), (&pt.recent[..], &pt.odometry));
                    carried = carry_forward(st, (s, t), (&hs, &ht), held, model, a.max_skew_ms, carry_deadline_ns);
                }
            }
            let mut o = o;
            if registered && !was_tracking && !untrackable {
                confirm_start(&mut o, carried.first().map(|m| m.status == Status::Tracked as u32));
            }
            // The global's own frame goes out (late, by its stamps), unless it pairs two instants:
            // that estimate is no pose of one instant (fusion would take it for one), so it only
            // seeds the track. Of the frames it is carried through, only those still within the
            // tracking deadline go out (0: all, for sources replayed faster than real time).
            if (sensor_s(&hs) - sensor_s(&ht)).abs() * 1e3 > a.max_skew_ms {
                n.two_instants += 1;
            } else {
                let mut m = pair_msg(s, t, &hs, &ht, &o, ransac.inliers as u32, ransac.fitness);
                m.match_ms = d.ms + verify_ms;
                send(m, &mut n);
                let h = fastreg_messages::InlierHeader {
                    layout: fastreg_messages::LAYOUT_VERSION,
                    source: s,
                    target: t,
                    source_seq: hs.seq,
                    target_seq: ht.seq,
                    ..Default::default()
                };
                send_inliers(h, &d.inliers);
            }
            for m in carried {
                n.tracked += 1;
                n.caught_up += 1;
                if carry_deadline_ns.is_some_and(|d| now_ns().saturating_sub(m.stamps_ns[Stage::Sensor as usize]) > d) {
                    n.late += 1;
                } else {
                    send(m, &mut n);
                }
            }
        }
        if a.idle_exit_s > 0.0 && last_input.elapsed().as_secs_f64() > a.idle_exit_s {
            tracing::info!(?n, "idle; exiting");
            return Ok(());
        }
    }
}

/// Takes every features message queued, oldest first (a pair may need an older frame's features,
/// one instant both agents were encoded at, than the newest); whether any came.
fn receive_features(features: &mut BTreeMap<u32, FeaturePorts>, n: &mut Counts) -> bool {
    let mut any = false;
    for (&id, p) in features.iter_mut() {
        while let Ok(Some(s)) = p.subscriber.receive() {
            p.last_seen = Instant::now();
            any = true;
            let mut h = *s.user_header();
            let rows = s.payload();
            if let Err(why) = fastreg_messages::check_features(&h, rows, id) {
                n.malformed += 1;
                tracing::warn!(agent = id, malformed = n.malformed, "dropped malformed features: {why}");
                continue;
            }
            if h.stamps_ns[Stage::MatcherIn as usize] == 0 {
                h.stamps_ns[Stage::MatcherIn as usize] = now_ns();
            }
            let enc = EncodedCloud {
                keypoints: rows.iter().map(|r| r.xyz).collect(),
                features: rows.iter().flat_map(|r| r.f.iter().copied()).collect(),
                encode_ms: 0.0,
                self_attention_ms: 0.0,
                encoder_macs: 0,
                encoder_times: Default::default(),
            };
            debug_assert_eq!(enc.features.len(), rows.len() * FEATURE_DIM);
            p.push((h, Arc::new(enc)));
        }
    }
    any
}

/// The pending global registrations whose features will do, most valuable first.
fn ready_globals(
    a: &Args,
    pairs: &BTreeMap<Pair, PairState>,
    features: &BTreeMap<u32, FeaturePorts>,
    clouds: &BTreeMap<u32, CloudPorts>,
) -> Vec<Ready> {
    let mut ready: Vec<Ready> =
        pairs.iter().filter_map(|(&k, st)| Some((st.wanted?, k, ready_frames(a, k, st, features, clouds)?))).collect();
    by_value(&mut ready);
    ready
}

/// A pending global registration whose features will do: (what for, asked at), the pair, its frames.
type Ready = ((Want, Instant), Pair, Frames);

/// Starts the most valuable ready global registration still pending (one started earlier in the
/// same round is no longer pending), and returns its pair.
fn start_next(
    ready: &[Ready],
    pairs: &mut BTreeMap<Pair, PairState>,
    features: &BTreeMap<u32, FeaturePorts>,
    jobs: &mpsc::Sender<Job>,
) -> Result<Option<Pair>> {
    for &(_, (s, t), key) in ready {
        let Some(st) = pairs.get_mut(&(s, t)) else { continue };
        let (Some(fs), Some(ft)) = (features.get(&s), features.get(&t)) else { continue };
        if st.wanted.is_none() {
            continue;
        }
        let (Some((hs, es)), Some((ht, et))) = (fs.at(key.0), ft.at(key.1)) else { continue };
        let job = Job { pair: (s, t), hs: *hs, ht: *ht, es: es.clone(), et: et.clone() };
        tracing::debug!(source = s, target = t, frames = ?key, waiting = ready.len(), "global registration starts");
        st.globaled = Some(key);
        st.wanted = None;
        jobs.send(job).map_err(|_| anyhow::anyhow!("the global registration thread stopped"))?;
        return Ok(Some((s, t)));
    }
    Ok(None)
}

/// Where the agents' newest GNSS positions (of their newest cloud, else their newest features) put
/// a pair, when both have one.
fn apart((s, t): Pair, clouds: &BTreeMap<u32, CloudPorts>, features: &BTreeMap<u32, FeaturePorts>) -> Option<Apart> {
    let fix = |id: u32| {
        clouds
            .get(&id)
            .and_then(|p| p.recent.last().map(|r| r.0))
            .or_else(|| features.get(&id).and_then(|p| p.latest.as_ref().map(|l| l.0)))
            .and_then(|h| h.gnss())
    };
    Some(Apart::between(fix(s)?, fix(t)?))
}

/// The order pending global registrations run in: the schedule's value order (no track, then a
/// failing track, then routine checks, then retries in backoff), the longest-waiting first within a
/// class.
fn by_value(ready: &mut [Ready]) {
    ready.sort_by_key(|r| r.0);
}

/// Whether agent `x`'s features can serve a pending global registration of a pair whose last one
/// used `x`'s frame `used`: newer than that, and of one of the agent's two newest clouds (so that
/// the pair's two features are at most about a frame apart, and the estimate is of one instant).
fn fresh_features(
    x: u32,
    used: Option<u64>,
    features: &BTreeMap<u32, FeaturePorts>,
    clouds: &BTreeMap<u32, CloudPorts>,
) -> bool {
    let Some((h, _)) = features.get(&x).and_then(|p| p.latest.as_ref()) else { return false };
    used.is_none_or(|u| h.seq > u)
        && clouds.get(&x).is_some_and(|p| p.recent.iter().rev().take(2).any(|c| c.0.seq == h.seq))
}

/// The frames a pending global registration of `(s, t)` would run on, when both agents' features
/// will do. A pair that can be tracked is registered while the clouds of its features' frames are
/// still held, whatever the frames: the result is verified on those clouds and carried forward
/// through the newer ones by each agent's odometry, however long the encoder took (a loaded encoder
/// finishes the two agents' features at different frames). One known only by its features needs
/// one instant and the global deadline: the newest such pair among the features held of each agent.
fn ready_frames(
    a: &Args,
    (s, t): Pair,
    st: &PairState,
    features: &BTreeMap<u32, FeaturePorts>,
    clouds: &BTreeMap<u32, CloudPorts>,
) -> Option<Frames> {
    let (fs, ft) = (features.get(&s)?, features.get(&t)?);
    let (hs, ht) = (fs.latest.as_ref()?.0, ft.latest.as_ref()?.0);
    let done = |key: Frames| st.globaled.is_some_and(|k| k.0 >= key.0 && k.1 >= key.1);
    let held = |id: u32, seq: u64| clouds.get(&id).is_some_and(|p| p.recent.iter().any(|c| c.0.seq == seq));
    if held(s, hs.seq) && held(t, ht.seq) && !a.no_tracking {
        let of =
            |f: &FeaturePorts, id: u32| -> Vec<Header> { f.all().map(|x| x.0).filter(|h| held(id, h.seq)).collect() };
        return trackable_frames(&of(fs, s), &of(ft, t), a.max_skew_ms, done);
    }
    let deadline_s = (a.global_deadline_ms > 0).then_some(a.global_deadline_ms as f64 * 1e-3);
    let (hs, ht): (Vec<Header>, Vec<Header>) = (fs.all().map(|f| f.0).collect(), ft.all().map(|f| f.0).collect());
    shared_instant(&hs, &ht, a.max_skew_ms, deadline_s, now_ns() as f64 * 1e-9, done)
}

/// The frames a trackable pair is registered on, from each agent's held features (newest first):
/// one instant both share, if one is no older than the older of the two newest (its estimate is a
/// pose of one instant, and goes out); else the two newest, when at most [`MAX_ODOMETRY_SKEW_S`]
/// apart (their estimate only seeds the track, which odometry carries across the gap).
fn trackable_frames(hs: &[Header], ht: &[Header], max_skew_ms: f64, done: impl Fn(Frames) -> bool) -> Option<Frames> {
    let (s, t) = (hs.first()?, ht.first()?);
    let older = sensor_s(s).min(sensor_s(t));
    let recent = |v: &[Header]| v.iter().copied().filter(|h| sensor_s(h) >= older - 1e-6).collect::<Vec<_>>();
    if let Some(key) = shared_instant(&recent(hs), &recent(ht), max_skew_ms, None, 0.0, &done) {
        return Some(key);
    }
    let key = (s.seq, t.seq);
    (!done(key) && (sensor_s(s) - sensor_s(t)).abs() <= MAX_ODOMETRY_SKEW_S).then_some(key)
}

/// The newest pair of frames, one from each agent's held features (`hs`, `ht`), at most
/// `max_skew_ms` apart, whose newer frame is at most `deadline_s` old at `now` (s), and not `done`:
/// one agent's features may run a frame or more behind the other's.
fn shared_instant(
    hs: &[Header],
    ht: &[Header],
    max_skew_ms: f64,
    deadline_s: Option<f64>,
    now: f64,
    done: impl Fn(Frames) -> bool,
) -> Option<Frames> {
    let mut best: Option<(f64, Frames)> = None;
    for s in hs {
        for t in ht {
            let key = (s.seq, t.seq);
            let newer = sensor_s(s).max(sensor_s(t));
            if (sensor_s(s) - sensor_s(t)).abs() * 1e3 <= max_skew_ms
                && deadline_s.is_none_or(|d| now - newer <= d)
                && !done(key)
                && best.is_none_or(|b| newer > b.0)
            {
                best = Some((newer, key));
            }
        }
    }
    best.map(|b| b.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trackable pair runs on one instant both agents' features share when one is as new as the
    /// older of the two newest; otherwise on the two newest, bridged by odometry.
    #[test]
    fn a_trackable_pair_prefers_one_instant_both_agents_were_encoded_at() {
        let h = |seq: u64| {
            let mut h = Header { seq, ..Default::default() };
            h.stamps_ns[Stage::Sensor as usize] = 1_000_000_000 + seq * 200_000_000;
            h
        };
        let none = |_: Frames| false;
        // agent 7's frames 1 and 0 against the ego's frame 0: frame 0 of both
        assert_eq!(trackable_frames(&[h(1), h(0)], &[h(0)], 60.0, none), Some((0, 0)));
        // only frame 1 held: the two newest, a frame apart
        assert_eq!(trackable_frames(&[h(1)], &[h(0)], 60.0, none), Some((1, 0)));
        // a shared instant older than the older newest one is not taken
        assert_eq!(trackable_frames(&[h(5), h(2)], &[h(3), h(2)], 60.0, none), Some((5, 3)));
        // a shared instant already registered: the newest two
        assert_eq!(trackable_frames(&[h(1), h(0)], &[h(0)], 60.0, |k| k == (0, 0)), Some((1, 0)));
        // more than a second apart: none
        assert_eq!(trackable_frames(&[h(9)], &[h(0)], 60.0, none), None);
    }

    /// A retry in backoff asked for first waits behind a pair without a track and a failing track
    /// asked for later; within a class, the longest-waiting goes first.
    #[test]
    fn pending_globals_run_by_value_then_age() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut ready: Vec<Ready> = vec![
            ((Want::Retry, at(0)), (1, 0), (1, 1)),
            ((Want::Recheck, at(10)), (2, 0), (1, 1)),
            ((Want::Rescue, at(30)), (3, 0), (1, 1)),
            ((Want::Acquire, at(40)), (4, 0), (1, 1)),
            ((Want::Acquire, at(20)), (5, 0), (1, 1)),
        ];
        by_value(&mut ready);
        let order: Vec<u32> = ready.iter().map(|r| r.1.0).collect();
        assert_eq!(order, vec![5, 4, 3, 2, 1]);
    }

    /// A remote agent's features run two frames behind the ego's: the pair is registered at the
    /// newest frame both hold, not at the latest of each (200 ms apart), and never at a frame past
    /// the deadline or at one already registered.
    #[test]
    fn a_pair_known_by_its_features_meets_at_the_newest_shared_instant() {
        let at = |seq: u64| {
            let mut h = Header { seq, ..Default::default() };
            h.stamps_ns[Stage::Sensor as usize] = seq * 100_000_000;
            h
        };
        // newest first, as the ports hold them: the ego at frames 12..8, the remote at 10..6 (0.1 s apart)
        let ego: Vec<Header> = (8..=12).rev().map(at).collect();
        let remote: Vec<Header> = (6..=10).rev().map(at).collect();
        let none = |_: Frames| false;
        assert_eq!(shared_instant(&remote, &ego, 50.0, None, 1.3, none), Some((10, 10)));
        assert_eq!(shared_instant(&remote, &ego, 50.0, Some(0.6), 1.3, none), Some((10, 10)));
        assert_eq!(shared_instant(&remote, &ego, 50.0, Some(0.25), 1.3, none), None, "frame 10 is 0.3 s old");
        // registered up to (globaled): frames at or before it in both are done
        let done_to = |g: Frames| move |k: Frames| g.0 >= k.0 && g.1 >= k.1;
        assert_eq!(shared_instant(&remote, &ego, 50.0, None, 1.3, done_to((9, 9))), Some((10, 10)));
        assert_eq!(shared_instant(&remote, &ego, 50.0, None, 1.3, done_to((10, 10))), None);
        assert_eq!(shared_instant(&remote[..1], &ego[..1], 50.0, None, 1.3, none), None, "latest only: 0.2 s apart");
    }

    #[test]
    fn the_built_in_confidence_model_loads() {
        let m = super::shipped_confidence();
        assert!(m.threshold > 0.0 && m.threshold < 1.0, "{}", m.threshold);
    }
}
