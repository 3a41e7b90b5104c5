//! The offline fleet protocol: a simulated scene (a town, its traffic, one lidar per vehicle) replayed
//! frame by frame through the same pair trackers and schedule the matcher runs, with global
//! registrations computed in process. It measures what tracking buys against global registration on
//! the same frames, and gathers the calibration samples of the confidence model.

use std::collections::BTreeMap;
use std::time::Instant;

use fastreg_datasets::codd::get_transform;
use fastreg_datasets::sim::gnss::{Gnss, GnssModel};
use fastreg_datasets::sim::snippet::{SnippetConfig, simulate};
use fastreg_datasets::sim::town::Town;
use fastreg_datasets::sim::{TOWN_HALF, map_style};
use fastreg_network::pipeline::check_encodable;
use fastreg_network::{EncodedCloud, FastReg};
use fastreg_registration::metrics::{is_success, rotation_error_deg, translation_error};
use fastreg_registration::{Point, PointCloud, Pose};

use crate::cloud::{CloudConfig, TrackCloud};
use crate::confidence::{ConfidenceModel, Evidence, Kind};
use crate::odometry::{Odometry, OdometryConfig};
use crate::pair::{Abstain, PairConfig, PairFrame, PairTracker, Status};
use crate::refine::refine;
use crate::schedule::{Apart, Schedule, Want};
use crate::{Error, Result};

/// The paper's pair range: agents within it are registrable (m).
pub const PAIR_RANGE_M: f64 = 30.0;

/// One simulated drive: every agent's voxelised cloud and true `world_from_sensor` per frame.
#[derive(Debug)]
pub struct Scene {
    pub rate_hz: f64,
    /// `[frame][agent]`.
    pub clouds: Vec<Vec<PointCloud>>,
    pub world_from_sensor: Vec<Vec<Pose>>,
}

/// Simulates `frames` frames of `agents` vehicles in town `map` as the fleet's ingest does (smooth
/// turns, four pedestrians), voxelised at `voxel`.
pub fn scene(map: u32, seed: u64, agents: usize, frames: usize, rate_hz: f64, voxel: f64) -> Result<Scene> {
    let town = Town::generate(map_style(map), u64::from(map), TOWN_HALF);
    let cfg = SnippetConfig {
        frames,
        fps: rate_hz,
        vehicles: Some(agents.max(2)),
        pedestrians: Some(4),
        seed,
        turn_smoothing_s: Some(1.0),
        ..Default::default()
    };
    let s = simulate(&town, &cfg, &|_| {});
    let mut clouds = Vec::new();
    let mut poses = Vec::new();
    for f in 0..frames {
        let mut cs = Vec::new();
        let mut ps = Vec::new();
        for a in 0..agents {
            let c =
                PointCloud::new(s.clouds[f][a].iter().copied().filter(|p: &Point| *p != Point::default()).collect());
            cs.push(fastreg_registration::voxel::voxel_downsample(&c, voxel)?);
            ps.push(
                get_transform(&s.lidar_pose[f][a]).map_err(|e| Error::Invalid(format!("frame {f} agent {a}: {e}")))?,
            );
        }
        clouds.push(cs);
        poses.push(ps);
    }
    Ok(Scene { rate_hz, clouds, world_from_sensor: poses })
}

impl Scene {
    pub fn gt(&self, frame: usize, source: usize, target: usize) -> Pose {
        self.world_from_sensor[frame][target].inverse() * self.world_from_sensor[frame][source]
    }
}

/// How pairs are chosen (the matcher's policy): every agent against agent 0, or every pair.
pub use fastreg_messages::Policy;

/// The pairs of agents `0..agents` under `policy`, agent 0 the ego.
fn pairs(policy: Policy, agents: usize) -> Vec<(usize, usize)> {
    let present: Vec<u32> = (0..agents as u32).collect();
    policy.pairs(0, &present).into_iter().map(|(s, t)| (s as usize, t as usize)).collect()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Track once registered; globals by the schedule.
    Track,
    /// Register every pair globally at every frame (the fleet without tracking).
    GlobalEveryFrame,
}

#[derive(Clone, Debug)]
pub struct ReplayConfig {
    pub policy: Policy,
    pub mode: Mode,
    pub pair: PairConfig,
    pub schedule: Schedule,
    pub cloud: CloudConfig,
    /// Per-agent lidar odometry for the tracks' predictions (`None`: constant velocity).
    pub odometry: Option<OdometryConfig>,
    /// Each agent's GNSS receiver for the schedule (as ingest's `--gnss-sigma-m` gives the fleet;
    /// `None`: no GNSS), seeded by `gnss_seed` and the agent.
    pub gnss: Option<GnssModel>,
    pub gnss_seed: u64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            policy: Policy::Ego,
            mode: Mode::Track,
            pair: PairConfig::default(),
            schedule: Schedule::default(),
            cloud: CloudConfig::default(),
            odometry: Some(OdometryConfig::default()),
            gnss: None,
            gnss_seed: 0,
        }
    }
}

/// One pair at one frame.
#[derive(Clone, Debug)]
pub struct PairRecord {
    pub frame: usize,
    pub source: usize,
    pub target: usize,
    pub gt_distance_m: f64,
    pub status: Status,
    pub confidence: f64,
    pub reason: Option<Abstain>,
    pub kind: Option<Kind>,
    /// Error of the published pose (registered, tracked or predicted), if any.
    pub error: Option<(f64, f64)>,
    /// Compute for this pair at this frame (ms): refinement, plus encoding and matching when global
    /// (an encoding is charged to the first pair that needs it in its frame).
    pub cost_ms: f64,
}

impl PairRecord {
    /// A pair frame with no estimate and no compute: an agent's cloud was not usable.
    fn unknown(frame: usize, (source, target): (usize, usize), gt: &Pose) -> Self {
        Self {
            frame,
            source,
            target,
            gt_distance_m: gt.translation.vector.norm(),
            status: Status::Unknown,
            confidence: 0.0,
            reason: None,
            kind: None,
            error: None,
            cost_ms: 0.0,
        }
    }

    pub fn registrable(&self) -> bool {
        self.gt_distance_m <= PAIR_RANGE_M
    }
    pub fn reported(&self) -> bool {
        matches!(self.status, Status::Registered | Status::Tracked)
    }
    pub fn right(&self) -> bool {
        self.error.is_some_and(|(te, re)| is_success(te, re))
    }

    /// The columns of [`PairRecord::csv`].
    pub const CSV_HEADER: &'static str =
        "frame,source,target,gt_distance_m,registrable,status,reason,kind,confidence,te_m,re_deg,right,cost_ms";

    /// One CSV row (no newline); an absent reason, kind or error is an empty field.
    pub fn csv(&self) -> String {
        let (te, re) =
            self.error.map_or((String::new(), String::new()), |(t, r)| (format!("{t:.4}"), format!("{r:.4}")));
        format!(
            "{},{},{},{:.2},{},{},{},{},{:.4},{te},{re},{},{:.2}",
            self.frame,
            self.source,
            self.target,
            self.gt_distance_m,
            self.registrable(),
            self.status.name(),
            self.reason.map_or(String::new(), |r| format!("{r:?}")),
            self.kind.map_or(String::new(), |k| format!("{k:?}")),
            self.confidence,
            self.right(),
            self.cost_ms
        )
    }
}

fn err(est: &Pose, gt: &Pose) -> (f64, f64) {
    (translation_error(est, gt), rotation_error_deg(est, gt))
}

/// Replays a scene.
pub fn replay(scene: &Scene, fr: &FastReg, cfg: &ReplayConfig, model: &ConfidenceModel) -> Result<Vec<PairRecord>> {
    let agents = scene.clouds.first().map_or(0, Vec::len);
    let pairs = pairs(cfg.policy, agents);
    let mut trackers: BTreeMap<(usize, usize), PairTracker> =
        pairs.iter().map(|&p| (p, PairTracker::new(cfg.pair.clone()))).collect();
    let mut odometry: Option<Vec<Odometry>> = cfg
        .odometry
        .as_ref()
        .filter(|_| cfg.mode == Mode::Track)
        .map(|o| (0..agents).map(|_| Odometry::new(o.clone())).collect());
    let mut gnss: Vec<Gnss> =
        cfg.gnss.map_or_else(Vec::new, |m| (0..agents).map(|a| Gnss::new(m, cfg.gnss_seed, a as u64)).collect());
    let mut out: Vec<PairRecord> = Vec::new();
    // per pair: a new track's registration (its record and outcome) that its next frame confirms
    let mut unconfirmed: BTreeMap<(usize, usize), (usize, crate::Outcome)> = BTreeMap::new();
    for (f, clouds) in scene.clouds.iter().enumerate() {
        let t = f as f64 / scene.rate_hz;
        // a cloud that tracking cannot use (no structure above the ground) leaves its agent out of
        // this frame, as the matcher skips it
        let tc: Vec<Option<std::sync::Arc<TrackCloud>>> =
            clouds.iter().map(|c| TrackCloud::new(c, &cfg.cloud).ok().map(std::sync::Arc::new)).collect();
        // each agent's odometry step, charged to the first pair of the frame that uses it
        let mut odometry_ms: Vec<f64> = vec![0.0; agents];
        if let Some(odo) = odometry.as_mut() {
            for (a, o) in odo.iter_mut().enumerate() {
                let Some(c) = &tc[a] else { continue };
                let t0 = Instant::now();
                o.update(f as u64, t, c.clone())?;
                odometry_ms[a] = t0.elapsed().as_secs_f64() * 1e3;
            }
        }
        let fixes: Vec<([f64; 3], f64)> = gnss
            .iter_mut()
            .zip(&scene.world_from_sensor[f])
            .map(|(g, w)| {
                let p = w.translation.vector;
                (g.fix(t, [p.x, p.y, p.z]), g.model().total_sigma_m())
            })
            .collect();
        let apart = |(s, g): (usize, usize)| Some(Apart::between(*fixes.get(s)?, *fixes.get(g)?));
        let mut encoded: BTreeMap<usize, EncodedCloud> = BTreeMap::new();
        let picked: Vec<((usize, usize), Want)> = match cfg.mode {
            Mode::Track => cfg.schedule.pick(t, trackers.iter().map(|(k, p)| (*k, p, apart(*k)))),
            Mode::GlobalEveryFrame => pairs.iter().map(|&p| (p, Want::Acquire)).collect(),
        };
        for &(s, g) in &pairs {
            let gt = scene.gt(f, s, g);
            let p = trackers.get_mut(&(s, g)).ok_or_else(|| Error::Invalid("pair without a tracker".into()))?;
            let (Some(source), Some(target)) = (&tc[s], &tc[g]) else {
                out.push(PairRecord::unknown(f, (s, g), &gt));
                continue;
            };
            let t0 = Instant::now();
            let charged: f64 = [s, g].iter().map(|&a| std::mem::take(&mut odometry_ms[a])).sum();
            let pf = PairFrame {
                t,
                frames: (f as u64, f as u64),
                source,
                target,
                motion: odometry.as_ref().map(|o| (&o[s], &o[g])),
            };
            // a cloud the encoder cannot use gives no features (the fleet's encoder drops it): the
            // pair's global registration waits for a later frame
            let encodable = |a: usize| check_encodable(&clouds[a]).is_ok();
            let global = picked.iter().any(|(k, _)| *k == (s, g)) && encodable(s) && encodable(g);
            let was_tracking = p.is_tracking();
            let mut kind = None;
            let o = if global {
                for a in [s, g] {
                    if let std::collections::btree_map::Entry::Vacant(e) = encoded.entry(a) {
                        e.insert(fr.encode(&clouds[a]).map_err(|x| Error::Invalid(format!("encode: {x}")))?);
                    }
                }
                let r = fr
                    .register_encoded(&encoded[&s], &encoded[&g])
                    .map_err(|x| Error::Invalid(format!("register: {x}")))?;
                kind = Some(Kind::Global);
                let mut o = p.global(&pf, &r.ransac, model)?;
                // a global check of a healthy track that agreed is the track's frame as well
                if o.status != Status::Registered && p.is_tracking() && cfg.mode == Mode::Track {
                    o = p.track(&pf, model)?;
                    kind = Some(Kind::Tracked);
                }
                o
            } else if p.is_tracking() {
                kind = Some(Kind::Tracked);
                p.track(&pf, model)?
            } else {
                crate::Outcome::unknown()
            };
            let cost_ms = t0.elapsed().as_secs_f64() * 1e3 + charged;
            if let Some((i, mut start)) = unconfirmed.remove(&(s, g)) {
                crate::confirm_start(&mut start, Some(matches!(o.status, Status::Tracked | Status::Registered)));
                (out[i].status, out[i].reason) = (start.status, start.reason);
            }
            if cfg.mode == Mode::Track && kind == Some(Kind::Global) && o.status == Status::Registered && !was_tracking
            {
                unconfirmed.insert((s, g), (out.len(), o.clone()));
            }
            out.push(PairRecord {
                frame: f,
                source: s,
                target: g,
                gt_distance_m: gt.translation.vector.norm(),
                status: o.status,
                confidence: o.confidence,
                reason: o.reason,
                kind,
                error: o.target_from_source.as_ref().map(|e| err(e, &gt)),
                cost_ms,
            });
        }
    }
    Ok(out)
}

/// One calibration sample: the evidence of an estimate and whether it was right.
pub type Sample = (Evidence, bool);

/// Calibration samples from a scene: a global registration of every pair at every `every`-th frame,
/// and refinements from the true pose perturbed as a track's prediction can be off between frames,
/// so that the tracked model sees failures as well as successes: a constant-velocity prediction
/// (up to 3 m and 6°, uniform per axis at four levels, the full refinement) and an odometry
/// prediction (its drift: up to 0.6 m and 1.2°, three levels, the short refinement).
pub fn calibration_samples(scene: &Scene, fr: &FastReg, cfg: &ReplayConfig, every: usize) -> Result<Vec<Sample>> {
    let agents = scene.clouds.first().map_or(0, Vec::len);
    let pairs = pairs(cfg.policy, agents);
    let mut out = Vec::new();
    let mut rng = fastreg_registration::rng::SplitMix::new(0x00ca_11b7);
    let null = ConfidenceModel::accept_all();
    for (f, clouds) in scene.clouds.iter().enumerate().step_by(every.max(1)) {
        // an agent whose cloud tracking or the encoder cannot use (as the fleet's encoder drops
        // it) gives no samples at this frame; any other failure of the encoder is an error
        let tc: Vec<Option<TrackCloud>> = clouds.iter().map(|c| TrackCloud::new(c, &cfg.cloud).ok()).collect();
        let mut enc: Vec<Option<EncodedCloud>> = Vec::with_capacity(clouds.len());
        for (a, (c, t)) in clouds.iter().zip(&tc).enumerate() {
            let usable = t.is_some() && check_encodable(c).is_ok();
            enc.push(if usable {
                Some(fr.encode(c).map_err(|x| Error::Invalid(format!("frame {f}, agent {a}: encode: {x}")))?)
            } else {
                None
            });
        }
        for &(s, g) in &pairs {
            let gt = scene.gt(f, s, g);
            if gt.translation.vector.norm() > 2.0 * PAIR_RANGE_M {
                continue;
            }
            let (Some(ts), Some(tg), Some(es), Some(eg)) = (&tc[s], &tc[g], &enc[s], &enc[g]) else { continue };
            let r = fr.register_encoded(es, eg).map_err(|x| Error::Invalid(format!("register: {x}")))?;
            let mut p = PairTracker::new(cfg.pair.clone());
            let pf = PairFrame { t: 0.0, frames: (0, 0), source: ts, target: tg, motion: None };
            let o = p.global(&pf, &r.ransac, &null)?;
            if let (Some(e), Some(c)) = (o.evidence, o.candidate) {
                let (te, re) = err(&c, &gt);
                out.push((e, is_success(te, re)));
            }
            let levels = [0.3, 0.8, 1.5, 3.0].map(|l| (l, &cfg.pair.refine));
            let drift = [0.1, 0.3, 0.6].map(|l| (l, &cfg.pair.refine_odometry));
            for (level, refine_cfg) in levels.into_iter().chain(drift) {
                let mut u = || 2.0 * rng.unit() - 1.0;
                let dt = nalgebra::Vector3::new(u(), u(), 0.2 * u()) * level;
                let dr = nalgebra::Vector3::new(0.05 * u(), 0.05 * u(), u()) * (level * 2.0).to_radians();
                let prior = nalgebra::Isometry3::new(dt, dr) * gt;
                let rf = refine(ts, tg, &prior, refine_cfg)?;
                let e = Evidence::of(Kind::Tracked, 0, &rf);
                let (te, re) = err(&rf.target_from_source, &gt);
                out.push((e, is_success(te, re)));
            }
        }
    }
    Ok(out)
}

/// Distance buckets of the summary (m).
pub const BUCKETS: [(f64, f64); 4] = [(0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, f64::INFINITY)];

/// What a replay (or a live fleet run) delivered.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    pub pair_frames: usize,
    pub registrable: usize,
    /// Registrable pair frames with a right pose (registered, tracked or predicted).
    pub registrable_right: usize,
    /// Registrable pair frames with a right registered or tracked pose.
    pub registrable_reported_right: usize,
    pub reported: usize,
    pub reported_right: usize,
    /// Per status: unknown, registered, tracked, predicted.
    pub by_status: [usize; 4],
    /// Per bucket of [`BUCKETS`]: (reported right, reported wrong, pair frames).
    pub by_distance: [(usize, usize, usize); 4],
    /// Mean compute per tracked and per global pair frame (ms), and per frame overall.
    pub tracked_ms: f64,
    pub global_ms: f64,
    pub globals: usize,
    pub ms_per_frame: f64,
}

impl Summary {
    pub fn recall(&self) -> f64 {
        self.registrable_right as f64 / self.registrable.max(1) as f64
    }
    pub fn precision(&self) -> f64 {
        if self.reported == 0 { 1.0 } else { self.reported_right as f64 / self.reported as f64 }
    }
}

pub fn status_index(s: Status) -> usize {
    match s {
        Status::Unknown => 0,
        Status::Registered => 1,
        Status::Tracked => 2,
        Status::Predicted => 3,
    }
}

/// The registrable frames of one drive that are not right, split at each pair's first right pose:
/// `(before, after)`. Those before it wait for the pair's first registration; those after are a
/// track lost, or frames dropped or published late.
pub fn missed(records: &[PairRecord]) -> (usize, usize) {
    let mut first: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for x in records.iter().filter(|x| x.right()) {
        let f = first.entry((x.source, x.target)).or_insert(x.frame);
        *f = (*f).min(x.frame);
    }
    let mut out = (0, 0);
    for x in records.iter().filter(|x| x.registrable() && !x.right()) {
        if first.get(&(x.source, x.target)).is_some_and(|&f| x.frame > f) {
            out.1 += 1;
        } else {
            out.0 += 1;
        }
    }
    out
}

pub fn summarise(records: &[PairRecord]) -> Summary {
    let mut s = Summary { pair_frames: records.len(), ..Default::default() };
    let (mut tracked, mut global) = ((0.0, 0usize), (0.0, 0usize));
    let mut frames = std::collections::BTreeSet::new();
    let mut total = 0.0;
    for r in records {
        frames.insert(r.frame);
        total += r.cost_ms;
        s.by_status[status_index(r.status)] += 1;
        if r.registrable() {
            s.registrable += 1;
            s.registrable_right += usize::from(r.right());
            s.registrable_reported_right += usize::from(r.right() && r.reported());
        }
        if r.reported() {
            s.reported += 1;
            s.reported_right += usize::from(r.right());
        }
        if let Some(b) = BUCKETS.iter().position(|(lo, hi)| r.gt_distance_m >= *lo && r.gt_distance_m < *hi) {
            let e = &mut s.by_distance[b];
            e.2 += 1;
            if r.reported() {
                if r.right() {
                    e.0 += 1;
                } else {
                    e.1 += 1;
                }
            }
        }
        match r.kind {
            Some(Kind::Global) => global = (global.0 + r.cost_ms, global.1 + 1),
            Some(Kind::Tracked) => tracked = (tracked.0 + r.cost_ms, tracked.1 + 1),
            None => {}
        }
    }
    s.tracked_ms = tracked.0 / tracked.1.max(1) as f64;
    s.global_ms = global.0 / global.1.max(1) as f64;
    s.globals = global.1;
    s.ms_per_frame = total / frames.len().max(1) as f64;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(frame: usize, source: usize, gt_distance_m: f64, error: Option<(f64, f64)>) -> PairRecord {
        PairRecord {
            frame,
            source,
            target: 0,
            gt_distance_m,
            status: if error.is_some() { Status::Tracked } else { Status::Unknown },
            confidence: 0.0,
            reason: None,
            kind: None,
            error,
            cost_ms: 0.0,
        }
    }

    /// A cloud that tracking cannot use (one point: no structure, nothing to encode) leaves its
    /// agent out of that frame: the replay and the calibration samples go on, the pair's frame is
    /// unknown, and the frame before it is registered as usual. A cloud that tracking can use but
    /// the encoder cannot (fewer voxels than it needs) gets no global registration.
    #[test]
    fn an_unusable_cloud_leaves_its_agent_out_of_that_frame() {
        let mut sc = scene(21, 3, 2, 3, 5.0, 0.3).expect("scene");
        sc.clouds[1][1] = PointCloud::new(vec![Point::new(1.0, 2.0, 0.5, 0.0)]);
        let net = fastreg_network::Network::load(fastreg_testkit::shipped_weights()).expect("shipped weights");
        let fr = FastReg::new(net, fastreg_network::pipeline::FastRegConfig::default());
        let cfg = ReplayConfig::default();
        let model = crate::confidence::shipped();
        let records = replay(&sc, &fr, &cfg, &model).expect("the replay goes on");
        assert_eq!(records.len(), 3, "{records:?}");
        let frame1 = &records[1];
        assert_eq!((frame1.frame, frame1.status, frame1.error), (1, Status::Unknown, None), "{frame1:?}");
        assert!(records[0].right(), "frame 0 registers: {:?}", records[0]);
        // 60 points 0.5 m apart on a wall: structure for tracking, too few voxels to encode
        let mut sparse = scene(21, 3, 2, 1, 5.0, 0.3).expect("scene");
        sparse.clouds[0][1] = PointCloud::new(
            (0..60).map(|i| Point::new(5.0, (i % 10) as f32 * 0.5, 0.5 + (i / 10) as f32 * 0.5, 0.0)).collect(),
        );
        assert!(check_encodable(&sparse.clouds[0][1]).is_err());
        let r = replay(&sparse, &fr, &cfg, &model).expect("no global, no error");
        assert_eq!((r.len(), r[0].kind, r[0].status), (1, None, Status::Unknown), "{r:?}");
        let every = calibration_samples(&sc, &fr, &cfg, 1).expect("the samples go on");
        let one = calibration_samples(&sc, &fr, &cfg, 2).expect("frames 0 and 2");
        assert!(
            !one.is_empty() && every.len() == one.len(),
            "frame 1 gives none: {} against {}",
            every.len(),
            one.len()
        );
    }

    /// Frames not right count before or after their own pair's first right pose; frames out of
    /// range do not count.
    #[test]
    fn missed_frames_split_at_each_pairs_first_right_pose() {
        let right = Some((0.1, 0.5));
        let wrong = Some((2.0, 0.5));
        let rs = [
            record(0, 1, 12.0, None),
            record(1, 1, 12.0, right),
            record(2, 1, 12.0, wrong),
            record(3, 1, 45.0, None),
            record(0, 2, 20.0, None),
            record(1, 2, 20.0, None),
            record(2, 2, 20.0, right),
            record(3, 2, 20.0, None),
            record(0, 3, 25.0, wrong),
        ];
        assert_eq!(missed(&rs), (4, 2));
        let row = rs[2].csv();
        assert_eq!(row.split(',').count(), PairRecord::CSV_HEADER.split(',').count(), "{row}");
        assert!(row.starts_with("2,1,0,12.00,true,tracked,"), "{row}");
    }
}
