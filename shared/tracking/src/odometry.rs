//! One agent's lidar odometry: each new cloud is registered against the agent's previous cloud from
//! a constant-velocity prior (kiss-icp's motion model), which chains `odom_from_sensor` per frame.
//! Consecutive scans of one lidar overlap almost entirely, so this ICP is easy and computed once per
//! agent and frame, for every pair the agent is in. A pair's track then predicts across frames from
//! the two agents' own motions (`PairTracker::prediction`):
//! `target(n)_from_source(n) = Δₜ⁻¹ · target(k)_from_source(k) · Δₛ`, `Δ = sensor(k)_from_sensor(n)`.
//!
//! ICP aligns the structure above the ground ([`crate::SourcePoints::Structure`]). A step may
//! move its prior only as far as a vehicle's acceleration allows, unless the clouds agree clearly
//! better where it went; one that slid further is the prior itself when the clouds agree with it
//! (dead reckoning through degenerate geometry). A step without a current velocity starts from the
//! best travel along the sensor's forward axis (at highway speed a step is 4-5 m, beyond ICP's
//! basin from standing still). A step that does not verify (the clouds disagree with every
//! candidate) breaks the chain: motions are only composed within one chain. Its best candidate,
//! if the clouds agree with it at all (`bridge_agreement`), stays as a bridge: a pair's track may
//! still start its prediction from motions composed across bridges ([`Odometry::bridged`]), and
//! verify it against the pair's own clouds, where a broken chain would leave it nothing but its
//! own constant velocity.

use std::collections::VecDeque;
use std::sync::Arc;

use fastreg_posegraph::lie::{exp, log};
use fastreg_registration::Pose;

use crate::Result;
use crate::cloud::TrackCloud;
use crate::refine::{RefineConfig, agreement, refine, travel_search, yaw_search};

#[derive(Clone, Debug, PartialEq)]
pub struct OdometryConfig {
    /// ICP from a constant-velocity prior.
    pub refine: RefineConfig,
    /// ICP without a velocity (the first step, or after a gap): wide enough for a vehicle's travel
    /// in one frame.
    pub acquire: RefineConfig,
    /// A step whose structure agreement is below this breaks the chain.
    pub min_agreement: f64,
    /// A broken step whose best candidate agrees at least this well bridges the two chains.
    pub bridge_agreement: f64,
    /// How far a step may move its constant-velocity prior: `max_correction_m + max_accel · dt²`
    /// (m; a vehicle's speed changes by at most `max_accel · dt` in a step of `dt` seconds), and
    /// `max_correction_deg`. ICP that moves further has slid along a degenerate direction (a
    /// straight road between walls, a vehicle driving alongside); when the prior itself agrees
    /// with the clouds, the step is dead-reckoned at the prior.
    pub max_correction_m: f64,
    pub max_accel: f64,
    pub max_correction_deg: f64,
    /// A step beyond that bound stands when its agreement exceeds the prior's by this much.
    pub slide_margin: f64,
    /// A step whose agreement falls below this share of the agent's recent agreement (or below
    /// `min_agreement`) searches its yaw: it may have missed a turn. Agreement between consecutive
    /// scans depends on the surroundings (0.5-0.8), a missed turn drops it by half.
    pub search_drop: f64,
    /// When a step does not verify, the yaw hypotheses tried about its prior: ±this (degrees) in
    /// `yaw_step_deg` steps (a vehicle turns up to ~25° between two frames at 5 Hz).
    pub yaw_search_deg: f64,
    pub yaw_step_deg: f64,
    /// A step without a velocity starts from the best travel along the sensor's forward axis within
    /// ±`max_speed · dt` (m/s), in `travel_step_m` steps ([`travel_search`]).
    pub max_speed: f64,
    pub travel_step_m: f64,
    /// Frames kept (a pair's last verified frame must still be here to be predicted from).
    pub keep: usize,
    /// A gap longer than this (s) gives no velocity: the prior is the identity.
    pub max_gap_s: f64,
    /// A chain whose last frame is at most this many frames before a global registration's frame
    /// continues up to it; a restarted chain starts at most `restart_before` frames before it
    /// ([`Odometry::resume`]).
    pub resume_behind: u64,
    pub restart_before: u64,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            refine: RefineConfig::structure(&[(1.5, 6), (0.6, 6)]),
            acquire: RefineConfig::structure(&[(5.0, 10), (1.5, 6), (0.6, 6)]),
            min_agreement: 0.42,
            bridge_agreement: 0.34,
            max_correction_m: 0.25,
            max_accel: 10.0,
            max_correction_deg: 10.0,
            slide_margin: 0.03,
            search_drop: 0.85,
            yaw_search_deg: 36.0,
            yaw_step_deg: 3.0,
            max_speed: 40.0,
            travel_step_m: 0.5,
            keep: 32,
            max_gap_s: 1.0,
            resume_behind: 3,
            restart_before: 2,
        }
    }
}

/// What one update did.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// The first frame of a chain (no previous cloud, a reordered frame, or a broken step).
    Started,
    /// Registered against the previous frame: `previous_from_current` and its agreement.
    Moved { previous_from_current: Pose, agreement: f64 },
    /// The step did not verify; a new chain starts at this frame.
    Broken { agreement: f64 },
}

/// One kept frame: its pose in the frame of its span (chains joined by bridges), the span, and the
/// bridges crossed before it. Two frames are on one chain when both numbers agree.
#[derive(Clone, Copy, Debug)]
struct Kept {
    seq: u64,
    span: u32,
    bridges: u32,
    span_from_sensor: Pose,
}

#[derive(Debug)]
pub struct Odometry {
    cfg: OdometryConfig,
    /// The previous frame: (seq, sensor time, cloud).
    last: Option<(u64, f64, Arc<TrackCloud>)>,
    /// The last accepted step's motion and its duration, for the next prior, and whether a step
    /// broke since (then the prior is only a starting point: not a bound, nor a fallback).
    velocity: Option<(Pose, f64)>,
    velocity_stale: bool,
    /// The kept frames, oldest first.
    poses: VecDeque<Kept>,
    /// Chains joined by bridges share a span; the bridges crossed so far.
    span: u32,
    bridges: u32,
    /// Moving average of the accepted steps' agreement.
    recent_agreement: Option<f64>,
}

impl Odometry {
    pub fn new(cfg: OdometryConfig) -> Self {
        Self {
            cfg,
            last: None,
            velocity: None,
            velocity_stale: false,
            poses: VecDeque::new(),
            span: 0,
            bridges: 0,
            recent_agreement: None,
        }
    }

    /// A new chain at frame `seq`; `bridge`: the broken step's `previous_from_current`, which
    /// keeps the span.
    fn restart(&mut self, seq: u64, t: f64, cloud: Arc<TrackCloud>, bridge: Option<Pose>) {
        let span_from_sensor = match (bridge, self.poses.back()) {
            (Some(b), Some(k)) => {
                self.bridges += 1;
                k.span_from_sensor * b
            }
            _ => {
                self.span += 1;
                Pose::identity()
            }
        };
        self.push(seq, span_from_sensor);
        self.last = Some((seq, t, cloud));
    }

    fn push(&mut self, seq: u64, span_from_sensor: Pose) {
        let (span, bridges) = (self.span, self.bridges);
        self.poses.push_back(Kept { seq, span, bridges, span_from_sensor });
        while self.poses.len() > self.cfg.keep {
            self.poses.pop_front();
        }
    }

    /// Adds the agent's cloud of frame `seq` taken at sensor time `t` (s).
    pub fn update(&mut self, seq: u64, t: f64, cloud: Arc<TrackCloud>) -> Result<Step> {
        let Some((last_seq, last_t, last_cloud)) = self.last.clone() else {
            self.restart(seq, t, cloud, None);
            return Ok(Step::Started);
        };
        if seq <= last_seq {
            // a restarted source or a reordered frame: nothing to chain onto
            self.poses.clear();
            self.velocity = None;
            self.restart(seq, t, cloud, None);
            return Ok(Step::Started);
        }
        let dt = t - last_t;
        // constant velocity: the last step's twist over this step's duration
        let prior = match self.velocity {
            Some((d, d_dt)) if d_dt > 1e-6 && dt <= self.cfg.max_gap_s => Some(exp(&(log(&d) * (dt / d_dt)))),
            _ => None,
        };
        let bound = prior.filter(|_| !self.velocity_stale);
        let mut r = match &bound {
            Some(p) => refine(&cloud, &last_cloud, p, &self.cfg.refine)?,
            None => {
                // no current velocity: the best travel along the sensor's axis, and the stale
                // velocity if there is one, each refined widely; the better agreement stands
                let travel = self.cfg.max_speed * dt.clamp(0.0, self.cfg.max_gap_s);
                let init = travel_search(&cloud, &last_cloud, &Pose::identity(), travel, self.cfg.travel_step_m, 1.0);
                let mut r = refine(&cloud, &last_cloud, &init, &self.cfg.acquire)?;
                if let Some(p) = &prior {
                    let q = refine(&cloud, &last_cloud, p, &self.cfg.refine)?;
                    if q.agreement > r.agreement {
                        r = q;
                    }
                }
                r
            }
        };
        let max_m = self.cfg.max_correction_m + self.cfg.max_accel * dt * dt;
        // a pose's travel from the prior, less what a turn explains: a searched yaw may be far
        // from the prior on purpose, and a turn of δ more than the prior foresaw moves a step of
        // length l sideways by up to l·sin δ
        let off_m = |pose: &Pose| {
            bound.map_or(0.0, |p| {
                let d = p.inverse() * pose;
                let turn = d.rotation.angle().min(std::f64::consts::FRAC_PI_2);
                d.translation.vector.norm() - p.translation.vector.norm() * turn.sin()
            })
        };
        // beyond the bound, ICP slid unless the clouds agree clearly better where it went than
        // at the prior (a prior that missed the start of a turn): sliding along a degenerate
        // direction keeps the agreement level
        let beyond = r.moved_m > max_m || r.moved_deg > self.cfg.max_correction_deg;
        // the clouds' agreement at the prior, computed once when needed
        let mut at_prior: Option<f64> = None;
        let mut prior_agreement = |p: &Pose| {
            *at_prior.get_or_insert_with(|| agreement(&cloud, &last_cloud, p, self.cfg.refine.agree_distance))
        };
        let mut slid = match bound {
            Some(p) if beyond => r.agreement < prior_agreement(&p) + self.cfg.slide_margin,
            _ => false,
        };
        let expected = self.recent_agreement.map_or(self.cfg.min_agreement, |a| a * self.cfg.search_drop);
        let search_below = expected.max(self.cfg.min_agreement);
        if r.agreement < search_below || slid {
            // a turn the prior did not foresee: the best yaw about the prior (and about standing
            // still), refined widely
            for base in prior.iter().copied().chain([Pose::identity()]) {
                let init = yaw_search(&cloud, &last_cloud, &base, self.cfg.yaw_search_deg, self.cfg.yaw_step_deg, 1.0);
                let y = refine(&cloud, &last_cloud, &init, &self.cfg.acquire)?;
                // found by search, far from the prior in yaw on purpose, but not in travel
                if off_m(&y.target_from_source) <= max_m && (slid || y.agreement > r.agreement) {
                    (r, slid) = (y, false);
                }
                if !slid && r.agreement >= search_below {
                    break;
                }
            }
        }
        if let Some(p) = bound.filter(|_| slid || r.agreement < self.cfg.min_agreement) {
            // degenerate geometry: ICP slid, or found nothing better; the prior, if the clouds
            // agree with it, is the step
            let a = prior_agreement(&p);
            if a >= self.cfg.min_agreement {
                (r.target_from_source, r.agreement, slid) = (p, a, false);
            }
        }
        if r.agreement < self.cfg.min_agreement || slid {
            // the chain breaks; the velocity stays the best guess for the next step's start
            self.velocity_stale = true;
            // a step that slid along a degenerate direction is no bridge
            let bridge = (!slid && r.agreement >= self.cfg.bridge_agreement).then_some(r.target_from_source);
            self.restart(seq, t, cloud, bridge);
            return Ok(Step::Broken { agreement: r.agreement });
        }
        let span_from_previous = self.poses.back().map_or_else(Pose::identity, |k| k.span_from_sensor);
        self.push(seq, span_from_previous * r.target_from_source);
        self.velocity = Some((r.target_from_source, dt));
        self.velocity_stale = false;
        self.recent_agreement = Some(self.recent_agreement.map_or(r.agreement, |a| 0.7 * a + 0.3 * r.agreement));
        self.last = Some((seq, t, cloud));
        Ok(Step::Moved { previous_from_current: r.target_from_source, agreement: r.agreement })
    }

    /// The frame of the last update, if any.
    pub fn last_seq(&self) -> Option<u64> {
        self.last.as_ref().map(|l| l.0)
    }

    /// Forgets every frame: the next update starts a new chain (an agent whose odometry was left
    /// idle and is resumed at a later frame).
    pub fn reset(&mut self) {
        self.last = None;
        self.velocity = None;
        self.poses.clear();
        self.recent_agreement = None;
    }

    /// Where to resume an odometry that may have been left idle, given the frames of the clouds
    /// still held (oldest first): the first frame to step through.
    ///
    /// - The chain continues when its last frame is still held (or newer than every held one) and
    ///   at most `resume_behind` frames before `from` (a global registration's frame): stepping
    ///   up to `from` with the chain's velocity costs about what one step without a velocity does,
    ///   and keeps that velocity for the steps after `from`.
    /// - Otherwise it is reset and restarts at the held frame before `from` (or before the newest
    ///   held frame without one) when that is at most `restart_before` frames earlier, so that the
    ///   step into that frame finds the velocity and the next one has it as its prior: a chain's
    ///   first step, without a velocity, is the one most likely to break.
    ///
    /// `None` when nothing is held.
    pub fn resume(&mut self, held: &[u64], from: Option<u64>) -> Option<u64> {
        let &newest = held.last()?;
        match self.last_seq() {
            Some(l) if from.is_none_or(|f| l + self.cfg.resume_behind >= f) && (l >= newest || held.contains(&l)) => {
                Some(l + 1)
            }
            _ => {
                self.reset();
                let at = from.unwrap_or(newest);
                Some(
                    held.iter()
                        .rev()
                        .find(|&&s| s < at)
                        .copied()
                        .filter(|&s| s + self.cfg.restart_before >= at)
                        .unwrap_or(at),
                )
            }
        }
    }

    fn kept(&self, seq: u64) -> Option<&Kept> {
        self.poses.iter().find(|k| k.seq == seq)
    }

    /// `sensor(from)_from_sensor(to)`, when both frames are kept and on one chain.
    pub fn between(&self, from: u64, to: u64) -> Option<Pose> {
        self.bridged(from, to).filter(|&(_, bridges)| bridges == 0).map(|(pose, _)| pose)
    }

    /// `sensor(from)_from_sensor(to)` composed across the bridges of broken steps, and how many
    /// it crossed (0: one chain, as [`Odometry::between`]), when both frames are kept and no
    /// unbridged break lies between them.
    pub fn bridged(&self, from: u64, to: u64) -> Option<(Pose, u32)> {
        let (a, b) = (self.kept(from)?, self.kept(to)?);
        (a.span == b.span).then(|| (a.span_from_sensor.inverse() * b.span_from_sensor, b.bridges.abs_diff(a.bridges)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::CloudConfig;
    use crate::replay::scene;
    use fastreg_registration::metrics::{rotation_error_deg, translation_error};

    /// Steps that break the chain but agree with the clouds somewhat bridge it: their motion is
    /// composed across the break for a pair's prediction, never within [`Odometry::between`]; a
    /// reordered frame is an unbridged break.
    #[test]
    fn broken_steps_bridge_the_chains() {
        let sc = scene(17, 1, 1, 4, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        // every step breaks (no agreement reaches 0.99), and any that agrees at 0.3 bridges
        let mut odo =
            Odometry::new(OdometryConfig { min_agreement: 0.99, bridge_agreement: 0.3, ..Default::default() });
        let mut strict =
            Odometry::new(OdometryConfig { min_agreement: 0.99, bridge_agreement: 1.0, ..Default::default() });
        for f in 0..4 {
            let c = Arc::new(TrackCloud::new(&sc.clouds[f][0], &cfg).expect("cloud"));
            let step = odo.update(f as u64, f as f64 / 5.0, c.clone()).expect("update");
            assert!(f == 0 || matches!(step, Step::Broken { .. }), "frame {f}: {step:?}");
            strict.update(f as u64, f as f64 / 5.0, c).expect("update");
        }
        assert!(odo.between(0, 3).is_none(), "no chain spans a broken step");
        let (est, bridges) = odo.bridged(0, 3).expect("bridged");
        assert_eq!(bridges, 3);
        let gt = sc.world_from_sensor[0][0].inverse() * sc.world_from_sensor[3][0];
        let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
        assert!(te < 0.3 && re < 1.0, "bridged 0 → 3: TE {te:.3} m, RE {re:.3}°");
        assert_eq!(odo.bridged(2, 2).map(|b| b.1), Some(0));
        assert!(strict.bridged(0, 3).is_none(), "a step that agrees too little is no bridge");
        let c = Arc::new(TrackCloud::new(&sc.clouds[1][0], &cfg).expect("cloud"));
        assert_eq!(odo.update(1, 0.2, c).expect("update"), Step::Started);
        assert!(odo.bridged(0, 1).is_none(), "a reordered frame is not bridged");
    }

    /// A simulated drive: the chained motion between frames matches the true motion, a reordered
    /// frame starts a new chain, and frames on different chains are not composed.
    #[test]
    fn odometry_follows_the_true_motion_and_breaks_on_reordering() {
        let sc = scene(17, 1, 2, 6, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        let mut odo = Odometry::new(OdometryConfig::default());
        for f in 0..6 {
            let c = Arc::new(TrackCloud::new(&sc.clouds[f][0], &cfg).expect("cloud"));
            let step = odo.update(f as u64, f as f64 / 5.0, c).expect("update");
            assert!(f == 0 || matches!(step, Step::Moved { .. }), "frame {f}: {step:?}");
        }
        for (k, n) in [(0, 1), (1, 3), (0, 5), (5, 2)] {
            let est = odo.between(k, n).expect("on one chain");
            let gt = sc.world_from_sensor[k as usize][0].inverse() * sc.world_from_sensor[n as usize][0];
            let (te, re) = (translation_error(&est, &gt), rotation_error_deg(&est, &gt));
            // the steps' errors add up: a few centimetres per frame of about 2 m
            let steps = k.abs_diff(n) as f64;
            assert!(te < 0.06 * steps && re < 0.3 + 0.1 * steps, "{k} → {n}: TE {te:.3} m, RE {re:.3}°");
        }
        let c = Arc::new(TrackCloud::new(&sc.clouds[2][0], &cfg).expect("cloud"));
        assert_eq!(odo.update(2, 0.4, c).expect("update"), Step::Started);
        assert!(odo.between(0, 2).is_none() && odo.between(3, 2).is_none());
        assert!(odo.between(2, 2).is_some_and(|p| p.translation.vector.norm() < 1e-9));
        // an idle agent resumed later: reset forgets every frame, and the chain restarts at the
        // frame it resumes from
        odo.reset();
        assert_eq!(odo.last_seq(), None);
        assert!(odo.between(2, 2).is_none());
        for f in [4u64, 5] {
            let c = Arc::new(TrackCloud::new(&sc.clouds[f as usize][0], &cfg).expect("cloud"));
            let step = odo.update(f, f as f64 / 5.0, c).expect("update");
            assert_eq!(f == 4, step == Step::Started, "frame {f}: {step:?}");
        }
        assert_eq!(odo.last_seq(), Some(5));
        // resuming: the chain continues from a held last frame, and restarts at `from` when that is
        // newer than its last frame, or at the newest held frame when its last is no longer held
        assert_eq!(odo.resume(&[3, 4, 5], None), Some(6));
        assert_eq!(odo.resume(&[3, 4, 5], Some(4)), Some(6));
        assert!(odo.between(4, 5).is_some(), "continuing keeps the chain");
        assert_eq!(odo.resume(&[], None), None);
        let est = odo.between(4, 5).expect("one chain");
        let gt = sc.world_from_sensor[4][0].inverse() * sc.world_from_sensor[5][0];
        assert!(translation_error(&est, &gt) < 0.1, "{:.3} m", translation_error(&est, &gt));
        let mut idle = Odometry::new(OdometryConfig::default());
        let c = Arc::new(TrackCloud::new(&sc.clouds[0][0], &cfg).expect("cloud"));
        idle.update(0, 0.0, c).expect("update");
        assert_eq!(
            idle.resume(&[3, 4, 5], Some(4)),
            Some(3),
            "a newer global's frame restarts the chain a frame before it"
        );
        assert_eq!(idle.last_seq(), None);
        let c = Arc::new(TrackCloud::new(&sc.clouds[0][0], &cfg).expect("cloud"));
        idle.update(0, 0.0, c).expect("update");
        assert_eq!(idle.resume(&[3, 4, 5], None), Some(4), "an idle chain restarts a frame before the newest cloud");
        assert_eq!(idle.last_seq(), None);
        let c = Arc::new(TrackCloud::new(&sc.clouds[0][0], &cfg).expect("cloud"));
        idle.update(0, 0.0, c).expect("update");
        assert_eq!(idle.resume(&[1, 4], Some(4)), Some(4), "no frame close enough before it: the chain starts at it");
        assert_eq!(idle.resume(&[3], None), Some(3));
        // a chain a few frames behind a global's frame steps up to it: its velocity carries over
        let c = Arc::new(TrackCloud::new(&sc.clouds[0][0], &cfg).expect("cloud"));
        idle.update(5, 1.0, c).expect("update");
        assert_eq!(idle.resume(&[4, 5, 6, 7, 8], Some(8)), Some(6));
        assert_eq!(idle.last_seq(), Some(5), "continuing keeps the chain");
        assert_eq!(idle.resume(&[5, 6, 7, 8, 9], Some(9)), Some(8), "too far behind: it restarts");
        assert_eq!(idle.last_seq(), None);
    }

    /// Agent 2 of this drive turns 23° between frames 1 and 2, where the constant-velocity prior
    /// expects none: the yaw search puts the step back in ICP's basin and the chain holds.
    #[test]
    fn odometry_follows_a_turn_the_prior_did_not_foresee() {
        let sc = scene(18, 2, 4, 25, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        let mut odo = Odometry::new(OdometryConfig::default());
        for f in 0..7 {
            let c = Arc::new(TrackCloud::new(&sc.clouds[f][2], &cfg).expect("cloud"));
            let step = odo.update(f as u64, f as f64 / 5.0, c).expect("update");
            if f == 0 {
                continue;
            }
            let gt = sc.world_from_sensor[f - 1][2].inverse() * sc.world_from_sensor[f][2];
            let Step::Moved { previous_from_current: p, .. } = step else { panic!("frame {f}: {step:?}") };
            let (te, re) = (translation_error(&p, &gt), rotation_error_deg(&p, &gt));
            assert!(
                te < 0.4 && re < 1.0,
                "frame {f}: TE {te:.3} m, RE {re:.3}° (true yaw {:.1}°)",
                gt.rotation.angle().to_degrees()
            );
        }
        let gt = sc.world_from_sensor[0][2].inverse() * sc.world_from_sensor[6][2];
        let est = odo.between(0, 6).expect("one chain");
        assert!(gt.rotation.angle().to_degrees() > 60.0, "the drive turns");
        assert!(rotation_error_deg(&est, &gt) < 3.0, "{:.2}°", rotation_error_deg(&est, &gt));
    }

    /// Town 24's first agent, frames 58-69, drives straight among the fleet's other vehicles. ICP
    /// on the whole sample, ground and the lidar's rings on it included, comes out 0.3-2.3 m off
    /// the 2 m steps, or breaks, on every step; on the structure above the ground (the default)
    /// most steps are within 0.2 m. (Alone on the same streets, both follow it: what
    /// tips the whole sample toward standing still there is not known.)
    #[test]
    fn odometry_is_not_held_back_by_the_lidars_ground_rings() {
        let sc = scene(24, 3, 8, 70, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        let clouds: Vec<Arc<TrackCloud>> =
            sc.clouds.iter().map(|f| Arc::new(TrackCloud::new(&f[0], &cfg).expect("cloud"))).collect();
        let run = |odometry: OdometryConfig| {
            let mut odo = Odometry::new(odometry);
            let mut errors = Vec::new();
            for (f, c) in clouds.iter().enumerate().skip(58) {
                let step = odo.update(f as u64, f as f64 / 5.0, c.clone()).expect("update");
                if let Step::Moved { previous_from_current: p, .. } = step {
                    let gt = sc.world_from_sensor[f - 1][0].inverse() * sc.world_from_sensor[f][0];
                    errors.push(translation_error(&p, &gt));
                } else if f > 58 {
                    errors.push(f64::INFINITY);
                }
            }
            errors
        };
        let structure = run(OdometryConfig::default());
        let whole = run(OdometryConfig {
            refine: RefineConfig::stages(&[(1.5, 6), (0.6, 6)]),
            acquire: RefineConfig::stages(&[(5.0, 10), (1.5, 6), (0.6, 6)]),
            ..OdometryConfig::default()
        });
        let within = |e: &[f64], m: f64| e.iter().filter(|x| **x < m).count();
        assert_eq!(structure.len(), 11);
        assert!(within(&structure, 0.2) >= 7, "structure: {structure:.2?}");
        assert!(within(&whole, 0.2) <= 4, "whole sample: {whole:.2?}");
    }

    /// Probe for `docs/RESULTS.md` ("Vehicles through junctions, and odometry at highway speed"):
    /// per test and validation town (8 agents, 100 frames, seed 1), the agent frames whose
    /// position's second difference exceeds 1 m (25 m/s² at 5 Hz); and in town 19, agents 0-3 over
    /// 60 frames, the odometry steps within 0.3 m and 1° of the truth, off by more, and broken,
    /// with the travel fan (the default) and without it (`max_speed` 0).
    #[test]
    #[ignore = "probe: cargo test -p fastreg-tracking odometry::tests::probe -- --ignored --nocapture"]
    fn probe_the_drives_and_the_highway_steps() {
        for town in 17..=24 {
            let sc = scene(town, 1, 8, 100, 5.0, 0.3).expect("scene");
            let p = |f: usize, a: usize| sc.world_from_sensor[f][a].translation.vector;
            let jumps = (0..8)
                .flat_map(|a| (1..99).map(move |f| (f, a)))
                .filter(|&(f, a)| (p(f + 1, a) - 2.0 * p(f, a) + p(f - 1, a)).norm() > 1.0)
                .count();
            println!("town {town}: {jumps} of 784 agent frames with a second difference over 1 m");
        }
        let sc = scene(19, 1, 8, 60, 5.0, 0.3).expect("scene");
        let cfg = CloudConfig::default();
        for (name, odometry) in [
            ("travel fan", OdometryConfig::default()),
            ("from standing still", OdometryConfig { max_speed: 0.0, ..OdometryConfig::default() }),
        ] {
            for a in 0..4 {
                let mut odo = Odometry::new(odometry.clone());
                let (mut right, mut off, mut broken) = (0, 0, 0);
                for f in 0..60 {
                    let c = Arc::new(TrackCloud::new(&sc.clouds[f][a], &cfg).expect("cloud"));
                    match odo.update(f as u64, f as f64 / 5.0, c).expect("update") {
                        Step::Moved { previous_from_current: p, .. } => {
                            let gt = sc.world_from_sensor[f - 1][a].inverse() * sc.world_from_sensor[f][a];
                            if translation_error(&p, &gt) < 0.3 && rotation_error_deg(&p, &gt) < 1.0 {
                                right += 1;
                            } else {
                                off += 1;
                            }
                        }
                        Step::Broken { .. } => broken += 1,
                        Step::Started => {}
                    }
                }
                println!("town 19 agent {a}, {name}: {right} steps right, {off} off, {broken} broken");
            }
        }
    }
}
