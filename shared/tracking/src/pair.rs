//! One pair's tracker: the state machine from "unknown" through a global registration to "tracked",
//! and back when the evidence fails. The track predicts `target_from_source` at constant velocity
//! from the two agents' own lidar odometry since its last verified frame ([`crate::odometry`]), or,
//! without odometry, at constant velocity from its last two verified estimates:
//! `T(t) = T₂ · exp(ξ (t − t₂))` with the body twist `ξ = log(T₁⁻¹ T₂) / (t₂ − t₁)`
//! (`fastreg_posegraph::lie`), the relative motion of two vehicles.

use fastreg_posegraph::lie::{exp, log};
use fastreg_registration::{Pose, RegistrationResult};

use crate::Result;
use crate::cloud::TrackCloud;
use crate::confidence::{ConfidenceModel, Evidence, Kind};
use crate::odometry::Odometry;
use crate::refine::{RefineConfig, refine};

/// What an estimate is, as published (the fleet's one status code).
pub use fastreg_messages::Status;

/// Why no registered or tracked pose was published.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Abstain {
    /// RANSAC found fewer consistent matches than a registration needs.
    TooFewInliers,
    /// The verified confidence is below the threshold.
    LowConfidence,
    /// A confident global estimate that contradicts a confident track, or a tracked frame whose
    /// odometry and constant-velocity predictions verify at different poses.
    DisagreesWithTrack,
    /// The estimate puts the agents beyond the pair range.
    OutOfRange,
}

impl Abstain {
    /// The published reason code of an outcome that abstained for `why` (or did not abstain).
    pub fn reason(why: Option<Self>) -> fastreg_messages::Reason {
        use fastreg_messages::Reason;
        match why {
            None => Reason::None,
            Some(Self::TooFewInliers) => Reason::TooFewInliers,
            Some(Self::LowConfidence) => Reason::LowConfidence,
            Some(Self::DisagreesWithTrack) => Reason::DisagreesWithTrack,
            Some(Self::OutOfRange) => Reason::OutOfRange,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PairConfig {
    /// Refinement of a global estimate, and of a constant-velocity prediction.
    pub refine: RefineConfig,
    /// Refinement of a prediction from the agents' odometry (off by its drift only).
    pub refine_odometry: RefineConfig,
    /// Global estimates with fewer RANSAC inliers are not verified.
    pub min_inliers: u32,
    /// Estimates farther than this are out of range (m): the paper's pairs are up to 30 m apart,
    /// with margin for the lidar's reach.
    pub max_range_m: f64,
    /// A global estimate within this of the track confirms it (m, degrees).
    pub agree_m: f64,
    pub agree_deg: f64,
    /// When an odometry prediction fails to verify, the constant-velocity prediction is refined
    /// as well if it lies farther than this from it (m, degrees).
    pub fallback_apart_m: f64,
    pub fallback_apart_deg: f64,
    /// Consecutive failed tracking frames before the track is dropped.
    pub lost_after: u32,
    /// Two estimates further apart than this (s) give no velocity: the track holds still.
    pub max_velocity_gap_s: f64,
    /// When the refinements from the odometry and the constant-velocity predictions both verify
    /// but end further apart than this (m, degrees), the clouds do not constrain the pose (a
    /// straight road along which an odometry step slid): the frame is not published as tracked.
    pub ambiguous_apart_m: f64,
    pub ambiguous_apart_deg: f64,
}

impl Default for PairConfig {
    fn default() -> Self {
        Self {
            refine: RefineConfig::default(),
            refine_odometry: RefineConfig::stages(&[(1.5, 6), (0.5, 6)]),
            min_inliers: 6,
            max_range_m: 50.0,
            agree_m: 1.0,
            agree_deg: 5.0,
            fallback_apart_m: 0.5,
            fallback_apart_deg: 2.0,
            lost_after: 2,
            max_velocity_gap_s: 1.0,
            ambiguous_apart_m: 1.0,
            ambiguous_apart_deg: 5.0,
        }
    }
}

/// Where a track's prediction came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Predicted {
    /// The agents' odometry on one chain each since the last verified frame: off by its drift only.
    Odometry,
    /// The agents' odometry across a broken step's best candidate: possibly off by more.
    Bridged,
    /// The pair's own constant velocity.
    ConstantVelocity,
}

/// One frame's result for a pair.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub status: Status,
    /// The pose published with the status (none when unknown).
    pub target_from_source: Option<Pose>,
    /// The calibrated probability that this frame's estimate is right (0 when none was made).
    pub confidence: f64,
    pub reason: Option<Abstain>,
    pub evidence: Option<Evidence>,
    /// The estimate that was verified, published or not (for evaluation).
    pub candidate: Option<Pose>,
}

impl Outcome {
    /// No estimate at all (no track, nothing registered).
    pub fn unknown() -> Self {
        Self {
            status: Status::Unknown,
            target_from_source: None,
            confidence: 0.0,
            reason: None,
            evidence: None,
            candidate: None,
        }
    }
}

/// One frame of a pair: when, which frames, the two clouds, and the agents' odometry if any.
#[derive(Clone, Copy, Debug)]
pub struct PairFrame<'a> {
    /// Sensor time (s).
    pub t: f64,
    /// (source seq, target seq).
    pub frames: (u64, u64),
    pub source: &'a TrackCloud,
    pub target: &'a TrackCloud,
    /// (source, target) odometry, holding both frames and the track's last verified ones.
    pub motion: Option<(&'a Odometry, &'a Odometry)>,
}

/// A new track's first estimate, the global registration that started it, stands as registered
/// only when the track's next frame verifies (`next_verified`; `None`: no next frame yet). When it
/// does not, the clouds of the next frame do not bear the estimate out, and it goes out as
/// predicted at low confidence: a confident global estimate of two agents far apart, in a town whose
/// streets repeat, is such a case.
pub fn confirm_start(start: &mut Outcome, next_verified: Option<bool>) {
    if start.status == Status::Registered && next_verified == Some(false) {
        start.status = Status::Predicted;
        start.reason = Some(Abstain::LowConfidence);
    }
}

#[derive(Clone, Debug)]
pub struct PairTracker {
    cfg: PairConfig,
    /// The last two verified estimates (sensor time, pose), oldest first; empty without a track.
    history: Vec<(f64, Pose)>,
    /// (source seq, target seq) of the newest verified estimate.
    anchor: Option<(u64, u64)>,
    misses: u32,
    /// Sensor time of the last global check that agreed with the track (or started it).
    last_global: Option<f64>,
    /// Sensor time of the last global attempt, and consecutive failed attempts.
    last_attempt: Option<f64>,
    failed_attempts: u32,
    /// Consecutive confident global estimates that contradicted the track. While one stands, the
    /// track is in doubt: its frames go out as predicted, not tracked, until the next global
    /// estimate confirms or replaces it.
    disagreements: u32,
    /// Whether a tracked frame has verified since the global registration that started the track.
    confirmed: bool,
}

impl PairTracker {
    pub fn new(cfg: PairConfig) -> Self {
        Self {
            cfg,
            history: Vec::new(),
            anchor: None,
            misses: 0,
            last_global: None,
            last_attempt: None,
            failed_attempts: 0,
            disagreements: 0,
            confirmed: false,
        }
    }

    pub fn is_tracking(&self) -> bool {
        !self.history.is_empty()
    }

    /// Seconds from the last confirming global check to `t` (`None` without a track).
    pub fn global_age(&self, t: f64) -> Option<f64> {
        if self.history.is_empty() {
            return None;
        }
        self.last_global.map(|g| t - g)
    }

    /// Consecutive tracking frames that failed verification.
    pub fn misses(&self) -> u32 {
        self.misses
    }

    /// Whether a confident global estimate contradicted the track and no later one settled it.
    pub fn in_doubt(&self) -> bool {
        self.is_tracking() && self.disagreements > 0
    }

    /// Sensor time of the last global attempt and how many failed in a row.
    pub fn attempts(&self) -> (Option<f64>, u32) {
        (self.last_attempt, self.failed_attempts)
    }

    /// The track's prediction at `t`.
    pub fn predict(&self, t: f64) -> Option<Pose> {
        let &(t2, p2) = self.history.last()?;
        let xi = match self.history.as_slice() {
            [(t1, p1), _] if t2 - t1 > 1e-6 && t2 - t1 <= self.cfg.max_velocity_gap_s => {
                log(&(p1.inverse() * p2)) / (t2 - t1)
            }
            _ => return Some(p2),
        };
        Some(p2 * exp(&(xi * (t - t2))))
    }

    /// The prediction at a frame, and where it came from: composed from the agents' odometry
    /// since the last verified frame when both hold it on one chain each, else across the bridges
    /// of broken steps, else at constant velocity.
    pub fn prediction(&self, f: &PairFrame) -> Option<(Pose, Predicted)> {
        let &(_, last) = self.history.last()?;
        if let (Some((os, ot)), Some((ks, kt))) = (f.motion, self.anchor)
            && let (Some((ds, bs)), Some((dt, bt))) = (os.bridged(ks, f.frames.0), ot.bridged(kt, f.frames.1))
        {
            let from = if bs + bt == 0 { Predicted::Odometry } else { Predicted::Bridged };
            return Some((dt.inverse() * last * ds, from));
        }
        self.predict(f.t).map(|p| (p, Predicted::ConstantVelocity))
    }

    fn accept(&mut self, t: f64, frames: (u64, u64), pose: &Pose) {
        self.anchor = Some(frames);
        if self.history.last().is_some_and(|(l, _)| (t - l).abs() < 1e-6) {
            self.history.pop();
        }
        self.history.push((t, *pose));
        if self.history.len() > 2 {
            self.history.remove(0);
        }
        self.misses = 0;
    }

    fn start(&mut self, t: f64, frames: (u64, u64), pose: &Pose) {
        self.history.clear();
        self.accept(t, frames, pose);
        self.confirmed = false;
        self.last_global = Some(t);
    }

    fn abstain(
        &self,
        prediction: Option<Pose>,
        reason: Abstain,
        evidence: Option<Evidence>,
        confidence: f64,
    ) -> Outcome {
        Outcome {
            status: if prediction.is_some() { Status::Predicted } else { Status::Unknown },
            target_from_source: prediction,
            confidence,
            reason: Some(reason),
            evidence,
            candidate: None,
        }
    }

    /// A frame with a track: refine from the prediction and verify.
    pub fn track(&mut self, f: &PairFrame, model: &ConfidenceModel) -> Result<Outcome> {
        let Some((mut prediction, from)) = self.prediction(f) else {
            return Ok(Outcome::unknown());
        };
        let cfg = if from == Predicted::Odometry { &self.cfg.refine_odometry } else { &self.cfg.refine };
        let mut r = refine(f.source, f.target, &prediction, cfg)?;
        let mut e = Evidence::of(Kind::Tracked, 0, &r);
        let mut c = model.confidence(&e);
        let mut ok = true;
        if from != Predicted::ConstantVelocity
            && let Some(cv) = self.predict(f.t)
        {
            // an odometry step may have slid: the pair's own constant velocity, where it differs
            let d = prediction.inverse() * cv;
            if d.translation.vector.norm() > self.cfg.fallback_apart_m
                || d.rotation.angle().to_degrees() > self.cfg.fallback_apart_deg
            {
                let r2 = refine(f.source, f.target, &cv, &self.cfg.refine)?;
                let e2 = Evidence::of(Kind::Tracked, 0, &r2);
                let c2 = model.confidence(&e2);
                let apart = r.target_from_source.inverse() * r2.target_from_source;
                if c >= model.threshold && c2 >= model.threshold {
                    // both verify: one pose, or the clouds leave a direction free
                    ok = apart.translation.vector.norm() <= self.cfg.ambiguous_apart_m
                        && apart.rotation.angle().to_degrees() <= self.cfg.ambiguous_apart_deg;
                } else if c2 > c {
                    (prediction, r, e, c) = (cv, r2, e2, c2);
                }
            }
        }
        let distance_m = e.distance_m;
        if c >= model.threshold && ok && distance_m <= self.cfg.max_range_m {
            self.accept(f.t, f.frames, &r.target_from_source);
            self.confirmed = true;
            if self.disagreements > 0 {
                // verified against the clouds, but a confident global estimate says otherwise
                let mut out = self.abstain(Some(r.target_from_source), Abstain::DisagreesWithTrack, Some(e), c);
                out.candidate = Some(r.target_from_source);
                return Ok(out);
            }
            return Ok(Outcome {
                status: Status::Tracked,
                target_from_source: Some(r.target_from_source),
                confidence: c,
                reason: None,
                evidence: Some(e),
                candidate: Some(r.target_from_source),
            });
        }
        self.misses += 1;
        let reason = if distance_m > self.cfg.max_range_m {
            Abstain::OutOfRange
        } else if c >= model.threshold && !ok {
            Abstain::DisagreesWithTrack
        } else {
            Abstain::LowConfidence
        };
        let mut out = self.abstain(Some(prediction), reason, Some(e), c);
        out.candidate = Some(r.target_from_source);
        // a track whose first frame fails was never borne out by the clouds (`confirm_start`): it
        // is dropped at once
        if self.misses >= self.cfg.lost_after || !self.confirmed {
            self.history.clear();
            self.anchor = None;
            self.last_global = None;
            self.disagreements = 0;
            out.status = Status::Unknown;
            out.target_from_source = None;
        }
        Ok(out)
    }

    /// A frame with a global registration (`ransac` on the pair's features of the frame): verify it;
    /// start, confirm or replace the track.
    pub fn global(&mut self, f: &PairFrame, ransac: &RegistrationResult, model: &ConfidenceModel) -> Result<Outcome> {
        let t = f.t;
        self.last_attempt = Some(t);
        let prediction = self.prediction(f).map(|p| p.0);
        let fail = |s: &mut Self, o: Outcome| {
            if !s.is_tracking() {
                s.failed_attempts += 1;
            }
            o
        };
        if ransac.inliers < self.cfg.min_inliers as usize {
            let o = self.abstain(prediction, Abstain::TooFewInliers, None, 0.0);
            return Ok(fail(self, o));
        }
        let r = refine(f.source, f.target, &ransac.target_from_source, &self.cfg.refine)?;
        let e = Evidence::of(Kind::Global, ransac.inliers as u32, &r);
        let distance_m = e.distance_m;
        let c = model.confidence(&e);
        let mut o = if distance_m > self.cfg.max_range_m {
            self.abstain(prediction, Abstain::OutOfRange, Some(e), c)
        } else if c < model.threshold {
            self.abstain(prediction, Abstain::LowConfidence, Some(e), c)
        } else {
            let agrees = prediction.is_none_or(|p| {
                let d = p.inverse() * r.target_from_source;
                d.translation.vector.norm() <= self.cfg.agree_m && d.rotation.angle().to_degrees() <= self.cfg.agree_deg
            });
            if agrees {
                if self.is_tracking() {
                    // a check of an older frame (the track moved on while it ran) confirms the track
                    // and leaves its history as it is
                    if self.history.last().is_none_or(|&(l, _)| t >= l - 1e-6) {
                        self.accept(t, f.frames, &r.target_from_source);
                    }
                    self.last_global = Some(t);
                } else {
                    self.start(t, f.frames, &r.target_from_source);
                }
            } else {
                // A confident global estimate against the track: either the track slid into a wrong
                // basin or this estimate is a confident mistake. One is not enough to say which; a
                // second confident disagreement in a row replaces the track.
                self.disagreements += 1;
                if self.disagreements < 2 {
                    return Ok(self.abstain(prediction, Abstain::DisagreesWithTrack, Some(e), c));
                }
                self.start(t, f.frames, &r.target_from_source);
            }
            self.disagreements = 0;
            self.failed_attempts = 0;
            Outcome {
                status: Status::Registered,
                target_from_source: Some(r.target_from_source),
                confidence: c,
                reason: None,
                evidence: Some(e),
                candidate: Some(r.target_from_source),
            }
        };
        o.candidate = Some(r.target_from_source);
        Ok(if o.status == Status::Registered { o } else { fail(self, o) })
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::cloud::CloudConfig;
    use crate::odometry::OdometryConfig;
    use crate::replay::{Scene, scene};
    use crate::schedule::{Apart, Schedule, Want};
    use fastreg_registration::metrics::is_success;

    fn ransac(pose: Pose, inliers: usize) -> RegistrationResult {
        RegistrationResult {
            target_from_source: pose,
            inliers,
            fitness: 0.5,
            rmse: 0.1,
            iterations: 1,
            converged: true,
        }
    }

    /// Agents 0 and 1 of a validation drive, three frames, with their odometry.
    struct Drive {
        sc: Scene,
        clouds: Vec<[Arc<TrackCloud>; 2]>,
        odometry: [Odometry; 2],
    }

    fn drive() -> Drive {
        Drive::new(scene(17, 1, 2, 3, 5.0, 0.3).expect("scene"), OdometryConfig::default()).0
    }

    impl Drive {
        /// Agents 0 and 1 of `sc` with their odometry, and its steps (`[frame][agent]`, flattened).
        fn new(sc: Scene, odo: OdometryConfig) -> (Drive, Vec<crate::odometry::Step>) {
            let cfg = CloudConfig::default();
            let mut odometry = [0, 1].map(|_| Odometry::new(odo.clone()));
            let mut clouds = Vec::new();
            let mut steps = Vec::new();
            for (f, frame) in sc.clouds.iter().enumerate() {
                let c = [0, 1].map(|a| Arc::new(TrackCloud::new(&frame[a], &cfg).expect("cloud")));
                for a in 0..2 {
                    steps.push(odometry[a].update(f as u64, f as f64 / 5.0, c[a].clone()).expect("odometry"));
                }
                clouds.push(c);
            }
            (Drive { sc, clouds, odometry }, steps)
        }

        fn frame(&self, f: usize) -> PairFrame<'_> {
            PairFrame {
                t: f as f64 / 5.0,
                frames: (f as u64, f as u64),
                source: &self.clouds[f][1],
                target: &self.clouds[f][0],
                motion: Some((&self.odometry[1], &self.odometry[0])),
            }
        }
    }

    fn right(o: &Outcome, gt: &Pose) -> bool {
        o.target_from_source.is_some_and(|p| {
            let d = gt.inverse() * p;
            is_success(d.translation.vector.norm(), d.rotation.angle().to_degrees())
        })
    }

    /// unknown → registered (a verified global) → tracked from the odometry prediction; a global
    /// check that agrees confirms the track; a track that stops agreeing is predicted, then lost.
    #[test]
    fn the_tracker_registers_tracks_and_loses_a_pair() {
        let d = drive();
        let model = crate::confidence::shipped();
        let mut p = PairTracker::new(PairConfig::default());
        assert!(!p.is_tracking() && p.predict(0.0).is_none());
        // a RANSAC estimate off by half a metre, as the network gives: verified and refined
        let gt0 = d.sc.gt(0, 1, 0);
        let est = nalgebra::Isometry3::translation(0.4, -0.3, 0.0) * gt0;
        let o = p.global(&d.frame(0), &ransac(est, 40), &model).expect("global");
        assert_eq!((o.status, o.reason), (Status::Registered, None), "{o:?}");
        assert!(right(&o, &gt0) && o.confidence >= model.threshold && p.is_tracking());
        let o = p.track(&d.frame(1), &model).expect("track");
        assert_eq!(o.status, Status::Tracked, "{o:?}");
        assert!(right(&o, &d.sc.gt(1, 1, 0)), "{o:?}");
        // the check of an older frame agrees: confirmed, the history is untouched
        let o = p.global(&d.frame(0), &ransac(gt0, 40), &model).expect("check");
        assert_eq!(o.status, Status::Registered);
        assert_eq!(p.global_age(0.2), Some(0.2));
        let o = p.track(&d.frame(2), &model).expect("track");
        assert!(o.status == Status::Tracked && right(&o, &d.sc.gt(2, 1, 0)), "{o:?}");
        // the target's cloud replaced by one from another town: nothing agrees
        let elsewhere = scene(19, 3, 1, 1, 5.0, 0.3).expect("scene");
        let other = TrackCloud::new(&elsewhere.clouds[0][0], &CloudConfig::default()).expect("cloud");
        let mut f = d.frame(2);
        f.target = &other;
        let o = p.track(&f, &model).expect("track");
        assert_eq!((o.status, o.reason), (Status::Predicted, Some(Abstain::LowConfidence)), "{o:?}");
        assert!(o.target_from_source.is_some() && p.misses() == 1);
        let o = p.track(&f, &model).expect("track");
        assert_eq!(o.status, Status::Unknown, "lost after two misses: {o:?}");
        assert!(!p.is_tracking() && o.target_from_source.is_none());
        // a new track whose first frame fails is dropped at once
        p.global(&d.frame(1), &ransac(d.sc.gt(1, 1, 0), 40), &model).expect("global");
        assert!(p.is_tracking());
        let o = p.track(&f, &model).expect("track");
        assert_eq!(o.status, Status::Unknown, "an unconfirmed start: {o:?}");
        assert!(!p.is_tracking());
    }

    /// An odometry step that took a turn the source agent did not make (its cloud of frame 2 fed to
    /// the odometry rotated by 15°) predicts the pair metres off; the pair's own constant velocity,
    /// refined as well, verifies the frame, and without that fallback the frame is lost.
    #[test]
    fn a_track_falls_back_to_its_constant_velocity_when_the_odometry_misleads_it() {
        let d = drive();
        let model = crate::confidence::shipped();
        let cfg = CloudConfig::default();
        let turned = {
            let mut pts = d.sc.clouds[2][1].clone();
            let (s, c) = 15f32.to_radians().sin_cos();
            for q in &mut pts.points {
                (q.x, q.y) = (c * q.x - s * q.y, s * q.x + c * q.y);
            }
            Arc::new(TrackCloud::new(&pts, &cfg).expect("cloud"))
        };
        let mut misled = Odometry::new(OdometryConfig::default());
        for f in 0..3 {
            let c = if f == 2 { turned.clone() } else { d.clouds[f][1].clone() };
            misled.update(f as u64, f as f64 / 5.0, c).expect("odometry");
        }
        let step = misled.between(1, 2).expect("the misleading step is chained");
        assert!(step.rotation.angle().to_degrees() > 10.0, "the odometry took the turn: {step:?}");
        let without =
            PairConfig { fallback_apart_m: f64::INFINITY, fallback_apart_deg: 360.0, ..PairConfig::default() };
        for (cfg, tracked) in [(PairConfig::default(), true), (without, false)] {
            let mut p = PairTracker::new(cfg.clone());
            p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
            assert_eq!(p.track(&d.frame(1), &model).expect("track").status, Status::Tracked);
            let mut f = d.frame(2);
            f.motion = Some((&misled, &d.odometry[0]));
            let o = p.track(&f, &model).expect("track");
            assert_eq!(o.status == Status::Tracked, tracked, "fallback {}: {o:?}", cfg.fallback_apart_deg);
            assert_eq!(right(&o, &d.sc.gt(2, 1, 0)), tracked, "{o:?}");
        }
    }

    /// A new track's registration stands when its next frame verifies, or before there is one; it
    /// goes out as predicted when the next frame fails. Other statuses are left as they are.
    #[test]
    fn a_new_tracks_registration_stands_only_if_its_next_frame_verifies() {
        let registered = Outcome { status: Status::Registered, confidence: 0.99, ..Outcome::unknown() };
        for (next, status) in
            [(Some(true), Status::Registered), (None, Status::Registered), (Some(false), Status::Predicted)]
        {
            let mut o = registered.clone();
            confirm_start(&mut o, next);
            assert_eq!(o.status, status, "{next:?}");
            assert_eq!(o.reason, (status == Status::Predicted).then_some(Abstain::LowConfidence));
            assert_eq!(o.confidence, 0.99);
        }
        let mut unknown = Outcome::unknown();
        confirm_start(&mut unknown, Some(false));
        assert_eq!(unknown, Outcome::unknown());
    }

    /// A confident global that contradicts a confident track is held back once; a second replaces
    /// the track. RANSAC with too few inliers is not verified at all.
    #[test]
    fn contradictions_and_thin_ransac_results_are_not_published() {
        let d = drive();
        let model = crate::confidence::shipped();
        let mut p = PairTracker::new(PairConfig::default());
        let o = p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 3), &model).expect("global");
        assert_eq!((o.status, o.reason), (Status::Unknown, Some(Abstain::TooFewInliers)));
        assert_eq!(p.attempts(), (Some(0.0), 1));
        // a right track, then contradicted by confident estimates against a target cloud shifted by
        // 6 m (as if the track had slid into a wrong basin)
        let o = p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
        assert_eq!(o.status, Status::Registered);
        assert_eq!(p.attempts(), (Some(0.0), 0), "a success resets the backoff");
        let shift = nalgebra::Isometry3::translation(6.0, 0.0, 0.0);
        let shifted = {
            let mut pts = d.sc.clouds[1][0].clone();
            for q in &mut pts.points {
                q.x += 6.0;
            }
            TrackCloud::new(&pts, &CloudConfig::default()).expect("cloud")
        };
        // in the shifted target's frame the truth is 6 m away from the track's prediction
        let mut f = d.frame(1);
        f.target = &shifted;
        f.motion = None;
        let truth = shift * d.sc.gt(1, 1, 0);
        let o = p.global(&f, &ransac(truth, 40), &model).expect("global");
        assert_eq!((o.status, o.reason), (Status::Predicted, Some(Abstain::DisagreesWithTrack)), "{o:?}");
        // the track in doubt: a frame it verifies goes out as predicted, and a rescue is due
        assert!(p.in_doubt());
        assert_eq!(Schedule::default().want(1.0, &p, None), Some(Want::Rescue));
        let o = p.track(&d.frame(1), &model).expect("track");
        assert_eq!((o.status, o.reason), (Status::Predicted, Some(Abstain::DisagreesWithTrack)), "{o:?}");
        assert!(o.confidence >= model.threshold, "the clouds agree: {o:?}");
        let o = p.global(&f, &ransac(truth, 40), &model).expect("global");
        assert_eq!(o.status, Status::Registered, "a second contradiction replaces the track");
        assert!(right(&o, &truth));
        assert!(!p.in_doubt());
    }

    /// Pairs without a track come first, then failing tracks, then the oldest checks, within the
    /// budget; failed acquisitions back off exponentially, and while they wait take only a slot that
    /// no other pair wants.
    #[test]
    fn the_schedule_orders_by_value_and_backs_off() {
        let d = drive();
        let model = crate::confidence::shipped();
        let s = Schedule { globals_per_frame: 3, recheck_s: 0.3, idle_retries: false, ..Default::default() };
        let fresh = PairTracker::new(PairConfig::default());
        let mut healthy = PairTracker::new(PairConfig::default());
        healthy.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
        assert_eq!(healthy.track(&d.frame(1), &model).expect("track").status, Status::Tracked);
        let mut failing = healthy.clone();
        let elsewhere = scene(19, 3, 1, 1, 5.0, 0.3).expect("scene");
        let other = TrackCloud::new(&elsewhere.clouds[0][0], &CloudConfig::default()).expect("cloud");
        let mut f = d.frame(2);
        f.target = &other;
        failing.track(&f, &model).expect("track");
        assert_eq!(failing.misses(), 1);
        let all = [("healthy", &healthy), ("failing", &failing), ("fresh", &fresh)];
        assert_eq!(s.want(0.2, &healthy, None), None, "checked 0.2 s ago");
        let picked = s.pick(0.4, all.iter().map(|(k, p)| (*k, *p, None)));
        assert_eq!(picked, vec![("fresh", Want::Acquire), ("failing", Want::Rescue), ("healthy", Want::Recheck)]);
        let one = Schedule { globals_per_frame: 1, ..s.clone() };
        assert_eq!(one.pick(0.4, all.iter().map(|(k, p)| (*k, *p, None))), vec![("fresh", Want::Acquire)]);
        // failed acquisitions at t = 0 and 0.2: the next is due 0.4 s after the last
        let mut p = PairTracker::new(PairConfig::default());
        p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 2), &model).expect("global");
        assert_eq!(s.want(0.1, &p, None), None);
        assert_eq!(s.want(0.2, &p, None), Some(Want::Acquire));
        let mut f = d.frame(1);
        f.t = 0.2;
        p.global(&f, &ransac(d.sc.gt(1, 1, 0), 2), &model).expect("global");
        assert_eq!(s.want(0.5, &p, None), None);
        assert_eq!(s.want(0.6, &p, None), Some(Want::Acquire));
        // by default a pair in its backoff takes only a slot that no other pair wants
        let idle = Schedule { idle_retries: true, ..s.clone() };
        assert_eq!(idle.want(0.5, &p, None), Some(Want::Retry));
        let with = [("backed off", &p), ("fresh", &fresh), ("healthy", &healthy)];
        assert_eq!(
            idle.pick(0.5, with.iter().map(|(k, p)| (*k, *p, None))),
            vec![("fresh", Want::Acquire), ("healthy", Want::Recheck), ("backed off", Want::Retry)]
        );
        let two = Schedule { globals_per_frame: 2, ..idle };
        assert_eq!(
            two.pick(0.5, with.iter().map(|(k, p)| (*k, *p, None))),
            vec![("fresh", Want::Acquire), ("healthy", Want::Recheck)]
        );
    }

    /// A pair without a track that GNSS puts clearly beyond range is not registered, one within
    /// the margin is, and among pairs of one class the nearest go first; a track is kept whatever
    /// GNSS says.
    #[test]
    fn gnss_leaves_out_pairs_clearly_beyond_range_and_orders_the_rest() {
        let d = drive();
        let model = crate::confidence::shipped();
        let s = Schedule { globals_per_frame: 3, ..Default::default() };
        let fresh = PairTracker::new(PairConfig::default());
        // both receivers at 2 m: the distance's σ is 2√2 ≈ 2.83 m, so the gate is at 38.5 m
        let at = |x: f64| Some(Apart::between(([0.0, 0.0, 1.8], 2.0), ([x, 0.0, 1.8], 2.0)));
        assert!((at(0.0).map_or(0.0, |a| a.sigma_m) - 8f64.sqrt()).abs() < 1e-12);
        assert_eq!(s.want(0.0, &fresh, at(38.0)), Some(Want::Acquire));
        assert_eq!(s.want(0.0, &fresh, at(39.0)), None);
        assert_eq!(s.want(0.0, &fresh, None), Some(Want::Acquire), "no position: registered as before");
        let mut healthy = PairTracker::new(PairConfig::default());
        healthy.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
        assert_eq!(s.want(6.0, &healthy, at(80.0)), Some(Want::Recheck), "a track is kept");
        let picked = s.pick(
            0.0,
            [
                ("far", &fresh, at(60.0)),
                ("unknown", &fresh, None),
                ("mid", &fresh, at(25.0)),
                ("near", &fresh, at(8.0)),
            ],
        );
        assert_eq!(picked, vec![("near", Want::Acquire), ("mid", Want::Acquire), ("unknown", Want::Acquire)]);
        let ignoring = Schedule { gnss_sigmas: -1.0, ..s };
        assert_eq!(ignoring.want(0.0, &fresh, at(60.0)), Some(Want::Acquire), "GNSS ignored");
    }

    /// Town 23 at its first frames: the ego's odometry breaks at its first step (its scans agree
    /// on 0.41 of their structure, below the chain's 0.42), while agent 1 drives away from it at
    /// 4 m a frame. The track predicts across the broken step's bridge and holds; without bridges
    /// it has only its own constant velocity (one estimate: standing still) and is lost.
    #[test]
    fn a_track_predicts_across_a_broken_odometry_step() {
        let model = crate::confidence::shipped();
        let track = |bridge_agreement: f64| {
            let sc = scene(23, 3, 2, 2, 5.0, 0.3).expect("scene");
            let (d, steps) = Drive::new(sc, OdometryConfig { bridge_agreement, ..Default::default() });
            let mut p = PairTracker::new(PairConfig::default());
            let o = p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
            assert_eq!(o.status, Status::Registered);
            let from = p.prediction(&d.frame(1)).expect("a prediction").1;
            let o = p.track(&d.frame(1), &model).expect("track");
            let is_right = right(&o, &d.sc.gt(1, 1, 0));
            (steps, from, o, is_right)
        };
        let (steps, from, o, is_right) = track(OdometryConfig::default().bridge_agreement);
        assert!(matches!(steps[2], crate::odometry::Step::Broken { .. }), "the ego's step: {:?}", steps[2]);
        assert_eq!(from, Predicted::Bridged);
        assert_eq!(o.status, Status::Tracked, "{o:?}");
        assert!(is_right, "{o:?}");
        let (_, from, o, _) = track(1.0);
        assert_eq!(from, Predicted::ConstantVelocity);
        assert_ne!(o.status, Status::Tracked, "{o:?}");
    }

    /// Town 23, agent 1 driving away from the ego at 4.7 m a frame along a straight road: at frame
    /// 5 the ego's odometry step slides (1 m for 2.4 m), and the pair's clouds, 38 m apart, do not
    /// constrain the road's direction; the refined estimate, 2-3 m short, verifies. The refinement
    /// from the pair's constant velocity verifies too, elsewhere: the frame is not published as
    /// tracked.
    #[test]
    fn a_frame_whose_two_predictions_verify_apart_is_not_published() {
        // eight vehicles: the drive of the fleet bench (the simulation depends on the count)
        let (d, _) = Drive::new(scene(23, 3, 8, 6, 5.0, 0.3).expect("scene"), OdometryConfig::default());
        let model = crate::confidence::shipped();
        let run = |pc: PairConfig| {
            let mut p = PairTracker::new(pc);
            p.global(&d.frame(0), &ransac(d.sc.gt(0, 1, 0), 40), &model).expect("global");
            (1..6).map(|f| p.track(&d.frame(f), &model).expect("track")).collect::<Vec<_>>()
        };
        let reported_wrong = |o: &Outcome, f: usize| o.status == Status::Tracked && !right(o, &d.sc.gt(f, 1, 0));
        let ungated = run(PairConfig { ambiguous_apart_m: f64::INFINITY, ..PairConfig::default() });
        assert!(
            (1..6).any(|f| reported_wrong(&ungated[f - 1], f)),
            "without the check a wrong estimate is tracked: {ungated:?}"
        );
        let gated = run(PairConfig::default());
        for f in 1..6 {
            assert!(!reported_wrong(&gated[f - 1], f), "frame {f}: {:?}", gated[f - 1]);
        }
        assert!(gated.iter().take(3).all(|o| o.status == Status::Tracked), "the early frames hold: {gated:?}");
    }
}
