//! One pair's tracker: the state machine from "unknown" through a global registration to "tracked",
//! and back when the evidence fails. The track predicts `target_from_source` at constant velocity
//! from its last two verified estimates: `T(t) = T₂ · exp(ξ (t − t₂))` with the body twist
//! `ξ = log(T₁⁻¹ T₂) / (t₂ − t₁)` (`fastreg_fusion::lie`), the relative motion of two vehicles.

use fastreg_fusion::lie::{exp, log};
use fastreg_registration::{Pose, RegistrationResult};

use crate::Result;
use crate::cloud::TrackCloud;
use crate::confidence::{ConfidenceModel, Evidence, Kind};
use crate::refine::{RefineConfig, refine};

/// What an estimate is, as published.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// No pose: never registered, or the track was lost.
    Unknown,
    /// A global registration (prior-free) that passed verification.
    Registered,
    /// Refined from the track's prediction and verified.
    Tracked,
    /// The track's prediction; this frame's estimate did not pass (see the reason).
    Predicted,
}

/// Why no registered or tracked pose was published.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Abstain {
    /// RANSAC found fewer consistent matches than a registration needs.
    TooFewInliers,
    /// The verified confidence is below the threshold.
    LowConfidence,
    /// A confident global estimate that contradicts a confident track.
    DisagreesWithTrack,
    /// The estimate puts the agents beyond the pair range.
    OutOfRange,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PairConfig {
    pub refine: RefineConfig,
    /// Global estimates with fewer RANSAC inliers are not verified.
    pub min_inliers: u32,
    /// Estimates farther than this are out of range (m): the paper's pairs are up to 30 m apart,
    /// with margin for the lidar's reach.
    pub max_range_m: f64,
    /// A global estimate within this of the track confirms it (m, degrees).
    pub agree_m: f64,
    pub agree_deg: f64,
    /// Consecutive failed tracking frames before the track is dropped.
    pub lost_after: u32,
    /// Two estimates further apart than this (s) give no velocity: the track holds still.
    pub max_velocity_gap_s: f64,
}

impl Default for PairConfig {
    fn default() -> Self {
        Self {
            refine: RefineConfig::default(),
            min_inliers: 6,
            max_range_m: 50.0,
            agree_m: 1.0,
            agree_deg: 5.0,
            lost_after: 2,
            max_velocity_gap_s: 1.0,
        }
    }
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

#[derive(Clone, Debug)]
pub struct PairTracker {
    cfg: PairConfig,
    /// The last two verified estimates (sensor time, pose), oldest first; empty without a track.
    history: Vec<(f64, Pose)>,
    misses: u32,
    /// Sensor time of the last global check that agreed with the track (or started it).
    last_global: Option<f64>,
    /// Sensor time of the last global attempt, and consecutive failed attempts.
    last_attempt: Option<f64>,
    failed_attempts: u32,
    /// Consecutive confident global estimates that contradicted the track.
    disagreements: u32,
}

impl PairTracker {
    pub fn new(cfg: PairConfig) -> Self {
        Self {
            cfg,
            history: Vec::new(),
            misses: 0,
            last_global: None,
            last_attempt: None,
            failed_attempts: 0,
            disagreements: 0,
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

    fn accept(&mut self, t: f64, pose: &Pose) {
        if self.history.last().is_some_and(|(l, _)| (t - l).abs() < 1e-6) {
            self.history.pop();
        }
        self.history.push((t, *pose));
        if self.history.len() > 2 {
            self.history.remove(0);
        }
        self.misses = 0;
    }

    fn start(&mut self, t: f64, pose: &Pose) {
        self.history.clear();
        self.accept(t, pose);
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
    pub fn track(
        &mut self,
        t: f64,
        source: &TrackCloud,
        target: &TrackCloud,
        model: &ConfidenceModel,
    ) -> Result<Outcome> {
        let Some(prediction) = self.predict(t) else {
            return Ok(Outcome::unknown());
        };
        let r = refine(source, target, &prediction, &self.cfg.refine)?;
        let e = Evidence::of(Kind::Tracked, 0, &r);
        let distance_m = e.distance_m;
        let c = model.confidence(&e);
        if c >= model.threshold && distance_m <= self.cfg.max_range_m {
            self.accept(t, &r.target_from_source);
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
        let reason = if distance_m > self.cfg.max_range_m { Abstain::OutOfRange } else { Abstain::LowConfidence };
        let mut out = self.abstain(Some(prediction), reason, Some(e), c);
        out.candidate = Some(r.target_from_source);
        if self.misses >= self.cfg.lost_after {
            self.history.clear();
            self.last_global = None;
            out.status = Status::Unknown;
            out.target_from_source = None;
        }
        Ok(out)
    }

    /// A frame with a global registration (`ransac` on the pair's features at sensor time `t`):
    /// verify it; start, confirm or replace the track.
    pub fn global(
        &mut self,
        t: f64,
        ransac: &RegistrationResult,
        source: &TrackCloud,
        target: &TrackCloud,
        model: &ConfidenceModel,
    ) -> Result<Outcome> {
        self.last_attempt = Some(t);
        let prediction = self.predict(t);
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
        let r = refine(source, target, &ransac.target_from_source, &self.cfg.refine)?;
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
                    self.accept(t, &r.target_from_source);
                    self.last_global = Some(t);
                } else {
                    self.start(t, &r.target_from_source);
                }
            } else {
                // A confident global estimate against the track: either the track slid into a wrong
                // basin or this estimate is a confident mistake. One is not enough to say which; a
                // second confident disagreement in a row replaces the track.
                self.disagreements += 1;
                if self.disagreements < 2 {
                    return Ok(self.abstain(prediction, Abstain::DisagreesWithTrack, Some(e), c));
                }
                self.start(t, &r.target_from_source);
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
