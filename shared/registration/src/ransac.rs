//! RANSAC over putative correspondences `(source[i], target[i])` (semantics §4, Open3D 0.13
//! `registration_ransac_based_on_correspondence`), made deterministic and parallel:
//!
//! - each iteration draws 3 distinct correspondences from its own counter-based stream (seed,
//!   iteration index), fits Kabsch, and passes only if every sampled pair lands within κ (the distance
//!   checker); an optional edge-length checker (Open3D's `CorrespondenceCheckerBasedOnEdgeLength`)
//!   rejects samples before the fit;
//! - a hypothesis is scored over all pairs: inliers have `‖T s − t‖² < κ²`; better means more inliers,
//!   then lower rmse, then the lower iteration index, so the winner does not depend on thread count;
//! - iterations run in rounds; after each round the required count
//!   `k = ⌈log(1 − p) / log(1 − fitness³)⌉` is updated from the best so far, capped at `max_iterations`;
//! - optionally (on by default; Open3D 0.13 omits it) the winner is refitted by least squares on its
//!   inliers while that improves the score.
//!
//! No convergence is a result (`converged = false`, identity if no sample ever passed), not an error.

use rayon::prelude::*;

use crate::procrustes::kabsch_subset;
use crate::rng::SplitMix;
use crate::transform::to_f32_rows;
use crate::{Error, Pose, Result};

/// RANSAC settings; the defaults are the paper's (κ = 0.5 m, p = 0.999, at most 1e5 iterations).
#[derive(Clone, Debug, PartialEq)]
pub struct RansacConfig {
    /// Inlier threshold κ (m).
    pub max_correspondence_distance: f64,
    pub max_iterations: u64,
    pub confidence: f64,
    /// Least-squares refit on the winner's inliers.
    pub refit: bool,
    /// Reject samples whose edge lengths differ by more than this ratio (e.g. 0.9); `None` = official.
    pub edge_length_ratio: Option<f64>,
    pub seed: u64,
    /// Iterations per parallel round.
    pub round: usize,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            max_correspondence_distance: 0.5,
            max_iterations: 100_000,
            confidence: 0.999,
            refit: true,
            edge_length_ratio: None,
            seed: 0,
            round: 256,
        }
    }
}

/// The outcome of a registration (RANSAC here; ICP has its own richer result).
#[derive(Clone, Debug, PartialEq)]
pub struct RegistrationResult {
    pub target_from_source: Pose,
    /// Correspondences within κ under `target_from_source`.
    pub inliers: usize,
    /// `inliers / correspondences`.
    pub fitness: f64,
    /// Root mean square inlier distance (m).
    pub rmse: f64,
    pub iterations: u64,
    /// A hypothesis passed the checks and the confidence criterion was met within the cap.
    pub converged: bool,
}

#[derive(Clone, Copy)]
struct Hyp {
    pose: Pose,
    inliers: usize,
    sum_d2: f64,
    iter: u64,
}

impl Hyp {
    fn rmse(&self) -> f64 {
        if self.inliers == 0 { 0.0 } else { (self.sum_d2 / self.inliers as f64).sqrt() }
    }
    fn better_than(&self, o: &Hyp) -> bool {
        if self.inliers != o.inliers {
            return self.inliers > o.inliers;
        }
        let (a, b) = (self.rmse(), o.rmse());
        if a != b {
            return a < b;
        }
        self.iter < o.iter
    }
}

struct Soa {
    s: [Vec<f32>; 3],
    t: [Vec<f32>; 3],
}

impl Soa {
    /// Inlier count and the sum of inlier d² under `pose`.
    fn score(&self, pose: &Pose, k2: f32) -> (usize, f64) {
        let m = to_f32_rows(pose);
        let n = self.s[0].len();
        let (mut cnt, mut sum) = (0usize, 0.0f64);
        // Blocks of 64 let the compiler vectorise the transform and distance.
        let mut d2 = [0f32; 64];
        let mut base = 0;
        while base < n {
            let len = (n - base).min(64);
            for j in 0..len {
                let i = base + j;
                let (x, y, z) = (self.s[0][i], self.s[1][i], self.s[2][i]);
                let dx = m[0][0] * x + m[0][1] * y + m[0][2] * z + m[0][3] - self.t[0][i];
                let dy = m[1][0] * x + m[1][1] * y + m[1][2] * z + m[1][3] - self.t[1][i];
                let dz = m[2][0] * x + m[2][1] * y + m[2][2] * z + m[2][3] - self.t[2][i];
                d2[j] = dx * dx + dy * dy + dz * dz;
            }
            for &d in &d2[..len] {
                if d < k2 {
                    cnt += 1;
                    sum += f64::from(d);
                }
            }
            base += len;
        }
        (cnt, sum)
    }
}

/// Runs RANSAC on the pairs `(source[i], target[i])`.
pub fn ransac(source: &[[f32; 3]], target: &[[f32; 3]], cfg: &RansacConfig) -> Result<RegistrationResult> {
    crate::pool::in_pool(|| ransac_in_pool(source, target, cfg))
}

fn ransac_in_pool(source: &[[f32; 3]], target: &[[f32; 3]], cfg: &RansacConfig) -> Result<RegistrationResult> {
    if source.len() != target.len() {
        return Err(Error::Invalid(format!(
            "ransac: {} source points but {} target points",
            source.len(),
            target.len()
        )));
    }
    if source.iter().chain(target).flatten().any(|v| !v.is_finite()) {
        return Err(Error::Invalid("ransac: a correspondence has a non-finite coordinate".into()));
    }
    let kappa = cfg.max_correspondence_distance;
    if !(kappa.is_finite() && kappa > 0.0 && cfg.confidence > 0.0 && cfg.confidence < 1.0) {
        return Err(Error::Invalid(format!(
            "ransac: need κ > 0 and 0 < confidence < 1, got κ = {kappa}, confidence = {}",
            cfg.confidence
        )));
    }
    let n = source.len();
    let none = RegistrationResult {
        target_from_source: Pose::identity(),
        inliers: 0,
        fitness: 0.0,
        rmse: 0.0,
        iterations: 0,
        converged: false,
    };
    if n < 3 {
        return Ok(none);
    }
    let soa = Soa {
        s: std::array::from_fn(|a| source.iter().map(|p| p[a]).collect()),
        t: std::array::from_fn(|a| target.iter().map(|p| p[a]).collect()),
    };
    let k2 = (kappa * kappa) as f32;
    let check2 = kappa * kappa;
    let try_iter = |iter: u64| -> Option<Hyp> {
        let mut rng = SplitMix::for_index(cfg.seed, iter);
        let i0 = rng.below(n);
        let mut i1 = rng.below(n - 1);
        if i1 >= i0 {
            i1 += 1;
        }
        let (lo, hi) = (i0.min(i1), i0.max(i1));
        let mut i2 = rng.below(n - 2);
        if i2 >= lo {
            i2 += 1;
        }
        if i2 >= hi {
            i2 += 1;
        }
        let idx = [i0, i1, i2];
        // Exact pruning: a rigid T preserves lengths, so if two sampled pairs both land within κ their
        // edge lengths differ by at most 2κ; a sample violating that cannot pass the distance check.
        for (a, b) in [(0, 1), (1, 2), (2, 0)] {
            let ls = f64::from(crate::search::dist2(source[idx[a]], source[idx[b]])).sqrt();
            let lt = f64::from(crate::search::dist2(target[idx[a]], target[idx[b]])).sqrt();
            if (ls - lt).abs() > 2.0 * kappa * (1.0 + 1e-6) {
                return None;
            }
        }
        if let Some(ratio) = cfg.edge_length_ratio {
            for (a, b) in [(0, 1), (1, 2), (2, 0)] {
                let ls = crate::search::dist2(source[idx[a]], source[idx[b]]).sqrt() as f64;
                let lt = crate::search::dist2(target[idx[a]], target[idx[b]]).sqrt() as f64;
                if ls < ratio * lt || lt < ratio * ls {
                    return None;
                }
            }
        }
        let pose = kabsch_subset(source, target, &idx)?;
        for &i in &idx {
            let s = nalgebra::Point3::new(source[i][0] as f64, source[i][1] as f64, source[i][2] as f64);
            let t = nalgebra::Point3::new(target[i][0] as f64, target[i][1] as f64, target[i][2] as f64);
            if (pose * s - t).norm_squared() > check2 {
                return None;
            }
        }
        let (inliers, sum_d2) = soa.score(&pose, k2);
        Some(Hyp { pose, inliers, sum_d2, iter })
    };
    let pick = |a: Option<Hyp>, b: Option<Hyp>| match (a, b) {
        (Some(a), Some(b)) => Some(if b.better_than(&a) { b } else { a }),
        (a, None) => a,
        (None, b) => b,
    };
    let mut best: Option<Hyp> = None;
    let mut done = 0u64;
    let mut needed = cfg.max_iterations;
    let required = |h: &Hyp| -> u64 {
        let f = h.inliers as f64 / n as f64;
        let k = (1.0 - cfg.confidence).ln() / (1.0 - f.powi(3)).ln();
        if k.is_nan() || k >= cfg.max_iterations as f64 { u64::MAX } else { k.ceil().max(0.0) as u64 }
    };
    let round = cfg.round.max(1) as u64;
    while done < needed {
        let end = (done + round).min(needed);
        let r = (done..end).into_par_iter().map(try_iter).reduce(|| None, pick);
        best = pick(best, r);
        done = end;
        if let Some(b) = &best {
            needed = needed.min(required(b));
        }
    }
    let Some(mut b) = best else {
        return Ok(RegistrationResult { iterations: done, ..none });
    };
    let converged = required(&b) <= done;
    if cfg.refit {
        for _ in 0..10 {
            let m = to_f32_rows(&b.pose);
            let idx: Vec<usize> = (0..n)
                .filter(|&i| {
                    let q = crate::transform::apply_f32(&m, source[i]);
                    crate::search::dist2(q, target[i]) < k2
                })
                .collect();
            let Some(pose) = kabsch_subset(source, target, &idx) else {
                break;
            };
            let (inliers, sum_d2) = soa.score(&pose, k2);
            let cand = Hyp { pose, inliers, sum_d2, iter: b.iter };
            if cand.inliers > b.inliers || (cand.inliers == b.inliers && cand.rmse() < b.rmse()) {
                b = cand;
            } else {
                break;
            }
        }
    }
    Ok(RegistrationResult {
        target_from_source: b.pose,
        inliers: b.inliers,
        fitness: b.inliers as f64 / n as f64,
        rmse: b.rmse(),
        iterations: done,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transform::{apply_f32, from_translation_rotvec};

    fn problem(n: usize, outlier_frac: f64, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Pose) {
        let mut r = SplitMix::new(seed);
        let gt = from_translation_rotvec([3.0, -1.5, 0.2], [0.02, -0.03, 0.8]);
        let m = to_f32_rows(&gt);
        let mut s = Vec::new();
        let mut t = Vec::new();
        for i in 0..n {
            let p = [r.unit() * 60.0 - 30.0, r.unit() * 60.0 - 30.0, r.unit() * 5.0].map(|v| v as f32);
            s.push(p);
            if (i as f64) < outlier_frac * n as f64 {
                t.push([r.unit() * 60.0 - 30.0, r.unit() * 60.0 - 30.0, r.unit() * 5.0].map(|v| v as f32));
            } else {
                let q = apply_f32(&m, p);
                t.push([q[0] + (r.normal() * 0.05) as f32, q[1] + (r.normal() * 0.05) as f32, q[2]]);
            }
        }
        (s, t, gt)
    }

    fn err(a: &Pose, b: &Pose) -> (f64, f64) {
        let d = a.inverse() * b;
        (d.translation.vector.norm(), d.rotation.angle().to_degrees())
    }

    #[test]
    fn recovers_transform_with_80_percent_outliers() {
        let (s, t, gt) = problem(512, 0.8, 11);
        let r = ransac(&s, &t, &RansacConfig::default()).expect("valid input");
        assert!(r.converged);
        let (te, re) = err(&r.target_from_source, &gt);
        assert!(te < 0.05 && re < 0.2, "te {te} re {re}");
        assert!(r.inliers >= 95 && r.inliers <= 110, "inliers {}", r.inliers);
        assert!(r.iterations < 100_000);
    }

    #[test]
    fn deterministic_for_a_seed_and_independent_of_threads() {
        let (s, t, _) = problem(300, 0.7, 5);
        let cfg = RansacConfig { seed: 42, ..Default::default() };
        let a = ransac(&s, &t, &cfg).expect("ok");
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let b = pool.install(|| ransac(&s, &t, &cfg)).expect("ok");
        assert_eq!(a, b);
        let c = ransac(&s, &t, &RansacConfig { seed: 43, ..cfg }).expect("ok");
        // with the refit both seeds end on the same least-squares fit of the same inliers; without it
        // the winning 3-point hypotheses differ, so the seed is really used
        assert_eq!(a.target_from_source, c.target_from_source);
        let raw = RansacConfig { refit: false, ..cfg.clone() };
        let (ra, rc) =
            (ransac(&s, &t, &raw).expect("ok"), ransac(&s, &t, &RansacConfig { seed: 43, ..raw.clone() }).expect("ok"));
        assert_ne!(ra.target_from_source, rc.target_from_source, "another seed draws other samples");
        assert!(err(&a.target_from_source, &c.target_from_source).0 < 0.05);
    }

    #[test]
    fn refit_is_switchable_and_helps() {
        let (s, t, gt) = problem(512, 0.6, 9);
        let with = ransac(&s, &t, &RansacConfig::default()).expect("ok");
        let without = ransac(&s, &t, &RansacConfig { refit: false, ..Default::default() }).expect("ok");
        assert!(with.inliers >= without.inliers);
        assert!(err(&with.target_from_source, &gt).0 <= err(&without.target_from_source, &gt).0 + 1e-3);
    }

    #[test]
    fn no_convergence_is_a_result() {
        let mut r = SplitMix::new(3);
        let s: Vec<[f32; 3]> = (0..100).map(|_| [r.unit() as f32 * 100.0, r.unit() as f32 * 100.0, 0.0]).collect();
        let t: Vec<[f32; 3]> = (0..100).map(|_| [r.unit() as f32 * 100.0, r.unit() as f32 * 100.0, 50.0]).collect();
        let res = ransac(&s, &t, &RansacConfig { max_iterations: 2000, ..Default::default() }).expect("ok");
        assert!(!res.converged);
        assert!(res.inliers <= 3);
        let tiny = ransac(&s[..2], &t[..2], &RansacConfig::default()).expect("ok");
        assert!(!tiny.converged && tiny.target_from_source == Pose::identity());
        assert!(ransac(&s, &t[..5], &RansacConfig::default()).is_err());
        let mut bad = s.clone();
        bad[4][1] = f32::NAN;
        assert!(ransac(&bad, &t, &RansacConfig::default()).is_err());
    }
}
