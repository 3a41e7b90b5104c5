//! A per-frame pose graph over agents. Unknowns: `ego_from_agent` for every agent but the ego (fixed
//! at the identity). An edge measures `target_from_source = X_t⁻¹ X_s`; its error is
//! `e = log(X_t⁻¹ X_s Z⁻¹)` (a left perturbation of the measurement, the convention of ICP's
//! information matrix), weighted by the edge's information and a Cauchy kernel, minimised by damped
//! Gauss-Newton. Edges are first screened by triangle cycles, then by their final χ².

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use crate::cycles::{CycleTolerance, check};
use crate::lie::{Pose, adjoint, exp, log};

/// One pairwise registration.
#[derive(Clone, Debug, PartialEq)]
pub struct Edge {
    pub source: usize,
    pub target: usize,
    pub target_from_source: Pose,
    /// Information of `target_from_source` for a left perturbation, order (ωx, ωy, ωz, tx, ty, tz).
    pub information: Matrix6<f64>,
}

impl Edge {
    /// An edge whose information comes from isotropic standard deviations (m, degrees).
    pub fn isotropic(source: usize, target: usize, target_from_source: Pose, sigma_t: f64, sigma_r_deg: f64) -> Self {
        let (wr, wt) = (1.0 / sigma_r_deg.to_radians().powi(2), 1.0 / sigma_t.powi(2));
        Self {
            source,
            target,
            target_from_source,
            information: Matrix6::from_diagonal(&Vector6::new(wr, wr, wr, wt, wt, wt)),
        }
    }
}

/// Why an edge was kept or dropped.
#[derive(Clone, Debug, PartialEq)]
pub enum EdgeVerdict {
    Accepted {
        chi2: f64,
    },
    /// Blamed by triangle cycle consistency.
    RejectedCycle,
    /// Its χ² under the solution exceeds the threshold.
    RejectedResidual {
        chi2: f64,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct SolveConfig {
    pub max_iterations: usize,
    /// Cauchy kernel scale on the χ² (6 degrees of freedom).
    pub cauchy: f64,
    /// Edges with a final χ² above this are rejected (χ²₆ at 99.9 %: 22.46).
    pub chi2_reject: f64,
    pub cycles: CycleTolerance,
}

impl Default for SolveConfig {
    fn default() -> Self {
        Self { max_iterations: 30, cauchy: 5.0, chi2_reject: 22.46, cycles: CycleTolerance::default() }
    }
}

/// A fused agent pose.
#[derive(Clone, Debug, PartialEq)]
pub struct FusedPose {
    pub ego_from_agent: Pose,
    /// Covariance (left perturbation, (ω, t) order) from the inverse of the normal equations.
    pub covariance: Matrix6<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    /// Per agent; `None` for an agent no accepted edge connects to the ego.
    pub poses: Vec<Option<FusedPose>>,
    pub verdicts: Vec<EdgeVerdict>,
    pub iterations: usize,
}

#[derive(Clone, Debug, Default)]
pub struct PoseGraph {
    pub agents: usize,
    pub ego: usize,
    pub edges: Vec<Edge>,
}

impl PoseGraph {
    pub fn new(agents: usize, ego: usize) -> Self {
        Self { agents, ego, edges: Vec::new() }
    }

    /// Breadth-first initial guess through the most informative usable edges.
    fn initial(&self, usable: &[bool]) -> Vec<Option<Pose>> {
        let mut x: Vec<Option<Pose>> = vec![None; self.agents];
        x[self.ego] = Some(Pose::identity());
        let mut order: Vec<usize> = (0..self.edges.len()).filter(|&k| usable[k]).collect();
        order.sort_by(|&a, &b| self.edges[b].information.trace().total_cmp(&self.edges[a].information.trace()));
        loop {
            let mut grew = false;
            for &k in &order {
                let e = &self.edges[k];
                match (x[e.source], x[e.target]) {
                    (Some(_), Some(_)) | (None, None) => {}
                    (None, Some(xt)) => {
                        x[e.source] = Some(xt * e.target_from_source);
                        grew = true;
                    }
                    (Some(xs), None) => {
                        x[e.target] = Some(xs * e.target_from_source.inverse());
                        grew = true;
                    }
                }
            }
            if !grew {
                return x;
            }
        }
    }

    fn error(e: &Edge, x: &[Option<Pose>]) -> Option<Vector6<f64>> {
        let (xs, xt) = (x[e.source]?, x[e.target]?);
        Some(log(&(xt.inverse() * xs * e.target_from_source.inverse())))
    }

    /// Gauss-Newton with a Cauchy kernel over the usable edges; returns the normal matrix too.
    fn optimise(
        &self,
        usable: &[bool],
        cfg: &SolveConfig,
        x: &mut [Option<Pose>],
    ) -> (usize, Option<DMatrix<f64>>, Vec<Option<usize>>) {
        // variable index per agent (ego and unreached agents have none)
        let mut var = vec![None; self.agents];
        let mut n = 0;
        for a in 0..self.agents {
            if a != self.ego && x[a].is_some() {
                var[a] = Some(n);
                n += 1;
            }
        }
        let mut last_h = None;
        let mut it = 0;
        let mut lambda = 1e-6;
        for _ in 0..cfg.max_iterations {
            it += 1;
            let mut h = DMatrix::<f64>::zeros(6 * n, 6 * n);
            let mut g = DVector::<f64>::zeros(6 * n);
            let mut cost = 0.0;
            for (k, e) in self.edges.iter().enumerate() {
                if !usable[k] {
                    continue;
                }
                let Some(err) = Self::error(e, x) else { continue };
                let chi2 = (err.transpose() * e.information * err)[0];
                let w = 1.0 / (1.0 + chi2 / (cfg.cauchy * cfg.cauchy));
                cost += cfg.cauchy * cfg.cauchy * (1.0 + chi2 / (cfg.cauchy * cfg.cauchy)).ln();
                let xt = x[e.target].unwrap_or_else(Pose::identity);
                let a = adjoint(&xt.inverse());
                let blocks = [(var[e.source], a), (var[e.target], -a)];
                for (vi, ji) in &blocks {
                    let Some(i) = vi else { continue };
                    let gi = ji.transpose() * e.information * err * w;
                    for r in 0..6 {
                        g[6 * i + r] += gi[r];
                    }
                    for (vj, jj) in &blocks {
                        let Some(j) = vj else { continue };
                        let hij = ji.transpose() * e.information * jj * w;
                        h.view_mut((6 * i, 6 * j), (6, 6)).add_assign(&hij);
                    }
                }
            }
            if n == 0 {
                break;
            }
            let mut hd = h.clone();
            for d in 0..6 * n {
                hd[(d, d)] += lambda * (1.0 + h[(d, d)]);
            }
            let Some(ch) = hd.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = ch.solve(&(-&g));
            let trial: Vec<Option<Pose>> = (0..self.agents)
                .map(|a| match (var[a], x[a]) {
                    (Some(i), Some(p)) => Some(exp(&Vector6::from_iterator(step.rows(6 * i, 6).iter().copied())) * p),
                    (_, p) => p,
                })
                .collect();
            let trial_cost: f64 = self
                .edges
                .iter()
                .enumerate()
                .filter(|(k, _)| usable[*k])
                .filter_map(|(_, e)| Self::error(e, &trial).map(|err| (err.transpose() * e.information * err)[0]))
                .map(|chi2| cfg.cauchy * cfg.cauchy * (1.0 + chi2 / (cfg.cauchy * cfg.cauchy)).ln())
                .sum();
            last_h = Some(h);
            if trial_cost <= cost {
                x.copy_from_slice(&trial);
                lambda = (lambda * 0.3).max(1e-9);
                if step.norm() < 1e-10 {
                    break;
                }
            } else {
                lambda *= 10.0;
            }
        }
        (it, last_h, var)
    }

    /// Solves for every agent's pose in the ego frame.
    pub fn solve(&self, cfg: &SolveConfig) -> Solution {
        let cyc = check(&self.edges, self.agents, cfg.cycles);
        let mut usable: Vec<bool> = (0..self.edges.len()).map(|k| !cyc.rejected.contains(&k)).collect();
        let mut x = self.initial(&usable);
        let (mut iterations, _, _) = self.optimise(&usable, cfg, &mut x);
        // drop edges whose residual remains large, then re-solve from a fresh spanning tree
        let mut verdicts: Vec<EdgeVerdict> = vec![EdgeVerdict::Accepted { chi2: 0.0 }; self.edges.len()];
        for (k, e) in self.edges.iter().enumerate() {
            if !usable[k] {
                verdicts[k] = EdgeVerdict::RejectedCycle;
                continue;
            }
            if let Some(err) = Self::error(e, &x) {
                let chi2 = (err.transpose() * e.information * err)[0];
                if chi2 > cfg.chi2_reject {
                    usable[k] = false;
                    verdicts[k] = EdgeVerdict::RejectedResidual { chi2 };
                }
            }
        }
        let mut x2 = self.initial(&usable);
        for a in 0..self.agents {
            if x2[a].is_some() && x[a].is_some() {
                x2[a] = x[a];
            }
        }
        let (it2, h, var) = self.optimise(&usable, cfg, &mut x2);
        iterations += it2;
        for (k, e) in self.edges.iter().enumerate() {
            if usable[k] {
                let chi2 =
                    Self::error(e, &x2).map(|err| (err.transpose() * e.information * err)[0]).unwrap_or(f64::NAN);
                verdicts[k] = EdgeVerdict::Accepted { chi2 };
            }
        }
        let cov = h.and_then(|h| h.try_inverse());
        let poses = (0..self.agents)
            .map(|a| {
                let p = x2[a]?;
                let covariance = match (var[a], &cov) {
                    (Some(i), Some(c)) => c.fixed_view::<6, 6>(6 * i, 6 * i).into_owned(),
                    _ => Matrix6::zeros(),
                };
                Some(FusedPose { ego_from_agent: p, covariance })
            })
            .collect();
        Solution { poses, verdicts, iterations }
    }
}

trait AddAssignView {
    fn add_assign(&mut self, m: &Matrix6<f64>);
}

impl AddAssignView for nalgebra::DMatrixViewMut<'_, f64> {
    fn add_assign(&mut self, m: &Matrix6<f64>) {
        for r in 0..6 {
            for c in 0..6 {
                self[(r, c)] += m[(r, c)];
            }
        }
    }
}
