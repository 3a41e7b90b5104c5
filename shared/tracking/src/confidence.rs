//! Calibrated confidence: the probability that an estimate is right (within 0.6 m / 5°, the paper's
//! success criterion), from the evidence a verification leaves. One logistic model per kind of
//! estimate (global or tracked), fitted on the validation towns (`fastreg fleet calibrate`); the
//! shipped fit is `models/confidence.json`.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Where an estimate came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Kind {
    /// FastReg from scratch (RANSAC on matched features), then refined.
    Global,
    /// Refined from the track's prediction.
    Tracked,
}

/// What verification says about one estimate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    pub kind: Kind,
    /// RANSAC inliers (global estimates; 0 when tracked).
    pub inliers: u32,
    /// Structure agreement after refinement ([`crate::Refined::agreement`]).
    pub agreement: f64,
    pub rmse: f64,
    /// How far refinement moved the prior (m, degrees).
    pub moved_m: f64,
    pub moved_deg: f64,
    /// The estimate's translation (m).
    pub distance_m: f64,
}

/// Feature count of the logistic models.
pub const FEATURES: usize = 7;
pub const FEATURE_NAMES: [&str; FEATURES] =
    ["bias", "ln(1+inliers)", "agreement", "rmse", "moved m", "moved deg / 10", "distance / 30 m"];

impl Evidence {
    /// The evidence a refinement leaves (`inliers`: RANSAC's, 0 when tracked).
    pub fn of(kind: Kind, inliers: u32, r: &crate::Refined) -> Self {
        Self {
            kind,
            inliers,
            agreement: r.agreement,
            rmse: r.rmse,
            moved_m: r.moved_m,
            moved_deg: r.moved_deg,
            distance_m: r.target_from_source.translation.vector.norm(),
        }
    }

    /// The model's inputs (bounded, so that one wild value cannot dominate).
    pub fn features(&self) -> [f64; FEATURES] {
        [
            1.0,
            f64::from(self.inliers).ln_1p(),
            self.agreement,
            self.rmse.min(2.0),
            self.moved_m.min(5.0),
            self.moved_deg.min(30.0) / 10.0,
            self.distance_m.min(100.0) / 30.0,
        ]
    }
}

/// `p = σ(w · x)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Logistic {
    pub weights: [f64; FEATURES],
}

impl Logistic {
    pub fn probability(&self, x: &[f64; FEATURES]) -> f64 {
        let z: f64 = self.weights.iter().zip(x).map(|(w, v)| w * v).sum();
        1.0 / (1.0 + (-z).exp())
    }

    /// Maximum likelihood with a small ridge (`l2`, not on the bias), by Newton's method (IRLS).
    pub fn fit(samples: &[([f64; FEATURES], bool)], l2: f64) -> Result<Self> {
        if samples.iter().all(|s| s.1) || samples.iter().all(|s| !s.1) {
            return Err(Error::Invalid(format!(
                "calibration needs right and wrong estimates; {} samples, all {}",
                samples.len(),
                if samples.first().is_some_and(|s| s.1) { "right" } else { "wrong" }
            )));
        }
        type M = nalgebra::SMatrix<f64, FEATURES, FEATURES>;
        type V = nalgebra::SVector<f64, FEATURES>;
        let mut w = V::zeros();
        for _ in 0..50 {
            let mut h = M::zeros();
            let mut g = V::zeros();
            for (x, y) in samples {
                let x = V::from_column_slice(x);
                let p = 1.0 / (1.0 + (-w.dot(&x)).exp());
                g += x * (p - f64::from(u8::from(*y)));
                h += x * x.transpose() * (p * (1.0 - p)).max(1e-9);
            }
            for i in 1..FEATURES {
                g[i] += l2 * w[i];
                h[(i, i)] += l2;
            }
            let Some(step) = h.lu().solve(&g) else {
                return Err(Error::Invalid("calibration: singular Hessian".into()));
            };
            w -= step;
            if step.norm() < 1e-9 {
                break;
            }
        }
        Ok(Self { weights: w.into() })
    }
}

/// The two models and the publishing threshold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceModel {
    pub global: Logistic,
    pub tracked: Logistic,
    /// Estimates below this confidence are published as "no registration".
    pub threshold: f64,
    /// How the fit was made (command, towns, sample counts).
    pub provenance: String,
}

impl ConfidenceModel {
    /// A model under which every estimate is confident (threshold 0): what calibration runs the
    /// tracker with, so that its samples do not depend on an earlier fit.
    pub fn accept_all() -> Self {
        let zero = Logistic { weights: [0.0; FEATURES] };
        Self { global: zero.clone(), tracked: zero, threshold: 0.0, provenance: "accepts every estimate".into() }
    }

    pub fn from_json(s: &str) -> Result<Self> {
        let m: Self = serde_json::from_str(s).map_err(|e| Error::Invalid(format!("confidence model: {e}")))?;
        let ok = m.global.weights.iter().chain(&m.tracked.weights).all(|w| w.is_finite());
        if !ok || !(0.0..=1.0).contains(&m.threshold) {
            return Err(Error::Invalid("confidence model: weights must be finite and the threshold in [0, 1]".into()));
        }
        Ok(m)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    pub fn confidence(&self, e: &Evidence) -> f64 {
        let x = e.features();
        match e.kind {
            Kind::Global => self.global.probability(&x),
            Kind::Tracked => self.tracked.probability(&x),
        }
    }
}

/// One row of a precision–recall curve: publishing the estimates at or above `threshold`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PrPoint {
    pub threshold: f64,
    pub published: usize,
    pub right: usize,
    /// Right among published.
    pub precision: f64,
    /// Right published among all right estimates.
    pub recall: f64,
}

/// Precision and recall by threshold over `(confidence, right)` samples.
pub fn pr_curve(samples: &[(f64, bool)], thresholds: &[f64]) -> Vec<PrPoint> {
    let total_right = samples.iter().filter(|s| s.1).count();
    thresholds
        .iter()
        .map(|&t| {
            let published = samples.iter().filter(|s| s.0 >= t).count();
            let right = samples.iter().filter(|s| s.0 >= t && s.1).count();
            PrPoint {
                threshold: t,
                published,
                right,
                precision: if published == 0 { 1.0 } else { right as f64 / published as f64 },
                recall: if total_right == 0 { 0.0 } else { right as f64 / total_right as f64 },
            }
        })
        .collect()
}

/// A calibration: both kinds' models fitted on labelled samples, their precision–recall curves over
/// the thresholds 0.01..0.99, and the lowest threshold at which both reach the precision asked for.
#[derive(Clone, Debug)]
pub struct Calibration {
    pub model: ConfidenceModel,
    pub global_curve: Vec<PrPoint>,
    pub tracked_curve: Vec<PrPoint>,
    /// Samples of each kind, and those right: (global, global right, tracked, tracked right).
    pub counts: (usize, usize, usize, usize),
}

/// Fits the global and tracked models (L2-regularised logistic regression, λ = 0.01) on `samples`
/// (evidence, whether the estimate was right) and chooses the threshold for `precision`.
pub fn calibrate(samples: &[(Evidence, bool)], precision: f64, provenance: String) -> Result<Calibration> {
    let split =
        |k: Kind| -> Vec<_> { samples.iter().filter(|s| s.0.kind == k).map(|(e, y)| (e.features(), *y)).collect() };
    let (g, t) = (split(Kind::Global), split(Kind::Tracked));
    let global = Logistic::fit(&g, 1e-2)?;
    let tracked = Logistic::fit(&t, 1e-2)?;
    let scored = |k: Kind, m: &Logistic| -> Vec<(f64, bool)> {
        samples.iter().filter(|s| s.0.kind == k).map(|(e, y)| (m.probability(&e.features()), *y)).collect()
    };
    let (sg, st) = (scored(Kind::Global, &global), scored(Kind::Tracked, &tracked));
    let grid: Vec<f64> = (1..100).map(|i| f64::from(i) / 100.0).collect();
    let (cg, ct) = (pr_curve(&sg, &grid), pr_curve(&st, &grid));
    // the lowest threshold at which both kinds reach the precision asked for
    let threshold = grid
        .iter()
        .enumerate()
        .find(|(i, _)| cg[*i].precision >= precision && ct[*i].precision >= precision)
        .map(|(_, t)| *t)
        .ok_or_else(|| Error::Invalid(format!("calibration: no threshold reaches precision {precision}")))?;
    let right = |v: &[([f64; FEATURES], bool)]| v.iter().filter(|x| x.1).count();
    Ok(Calibration {
        counts: (g.len(), right(&g), t.len(), right(&t)),
        model: ConfidenceModel { global, tracked, threshold, provenance },
        global_curve: cg,
        tracked_curve: ct,
    })
}

/// The shipped calibration, `models/confidence.json`, for tests.
#[cfg(test)]
pub(crate) fn shipped() -> ConfidenceModel {
    let path = fastreg_testkit::shipped("confidence.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    ConfidenceModel::from_json(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_model_loads_and_orders_evidence() {
        let m = shipped();
        let good = Evidence {
            kind: Kind::Global,
            inliers: 80,
            agreement: 0.8,
            rmse: 0.15,
            moved_m: 0.1,
            moved_deg: 0.3,
            distance_m: 12.0,
        };
        let bad = Evidence { inliers: 4, agreement: 0.1, rmse: 0.4, moved_m: 3.0, moved_deg: 10.0, ..good };
        assert!(m.confidence(&good) > m.threshold, "{}", m.confidence(&good));
        assert!(m.confidence(&bad) < m.threshold, "{}", m.confidence(&bad));
        let t = Evidence { kind: Kind::Tracked, inliers: 0, ..good };
        assert!(m.confidence(&t) > m.threshold);
        assert!(ConfidenceModel::from_json("{}").is_err());
    }

    /// Right when agreement is high (with label noise in the middle): the chosen threshold is the
    /// lowest that reaches the precision asked for on both kinds, and one out of reach is an error.
    #[test]
    fn calibration_chooses_the_lowest_threshold_that_reaches_the_precision() {
        let base = Evidence {
            kind: Kind::Global,
            inliers: 40,
            agreement: 0.0,
            rmse: 0.2,
            moved_m: 0.1,
            moved_deg: 0.2,
            distance_m: 10.0,
        };
        let mut samples = Vec::new();
        for kind in [Kind::Global, Kind::Tracked] {
            for i in 0..400 {
                let a = f64::from(i) / 400.0;
                let right = a > 0.5 || (a > 0.4 && i % 3 == 0);
                samples.push((Evidence { kind, agreement: a, ..base }, right));
            }
        }
        let c = calibrate(&samples, 0.99, "test".into()).expect("calibration");
        assert_eq!(c.counts.0 + c.counts.2, samples.len());
        let at = |curve: &[PrPoint], t: f64| curve.iter().find(|p| (p.threshold - t).abs() < 1e-9).copied();
        let t = c.model.threshold;
        for curve in [&c.global_curve, &c.tracked_curve] {
            assert!(at(curve, t).is_some_and(|p| p.precision >= 0.99), "{t}");
        }
        let below = t - 0.01;
        assert!(
            [&c.global_curve, &c.tracked_curve].iter().any(|curve| at(curve, below).is_none_or(|p| p.precision < 0.99)),
            "{below} would do"
        );
        assert!(calibrate(&samples, 1.01, String::new()).is_err());
    }

    #[test]
    fn fitting_recovers_a_separating_rule() {
        // right when agreement is high: the fit must rank by agreement
        let mut s = Vec::new();
        for i in 0..200 {
            let a = f64::from(i) / 200.0;
            let noise = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
            let e = Evidence {
                kind: Kind::Tracked,
                inliers: 0,
                agreement: a,
                rmse: 0.2,
                moved_m: 0.1,
                moved_deg: 0.1,
                distance_m: 10.0,
            };
            s.push((e.features(), a + 0.1 * noise > 0.5));
        }
        let w = Logistic::fit(&s, 1e-3).expect("fit");
        assert!(w.weights[2] > 5.0, "{:?}", w.weights);
        let lo = w.probability(&s[20].0);
        let hi = w.probability(&s[180].0);
        assert!(lo < 0.1 && hi > 0.9, "{lo} {hi}");
        assert!(Logistic::fit(&s[..50], 1e-3).is_err(), "all wrong");
    }

    #[test]
    fn pr_curve_counts() {
        let s = [(0.9, true), (0.8, false), (0.7, true), (0.2, true)];
        let c = pr_curve(&s, &[0.0, 0.75, 1.0]);
        assert_eq!((c[0].published, c[0].right), (4, 3));
        assert!((c[1].precision - 0.5).abs() < 1e-12 && (c[1].recall - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(c[2].published, 0);
    }
}
