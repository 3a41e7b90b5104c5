//! A vehicle's coarse GNSS position, as V2X messages carry it: the true sensor position plus an
//! error that wanders slowly (a first-order Gauss–Markov process per axis, the usual model of
//! multipath and atmospheric error: stationary σ, correlation time τ) and white noise on top.
//! The vertical error is `VERTICAL` times the horizontal one.
//!
//! Over a step of `dt`, with `a = e^{−dt/τ}`: `b ← a·b + σ·√(1 − a²)·n`, n ~ N(0, 1), which keeps
//! `b` at N(0, σ²) from a start drawn there.

use fastreg_registration::rng::SplitMix;

/// Vertical error over horizontal (receivers resolve height worse than position).
pub const VERTICAL: f64 = 1.5;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnssModel {
    /// Stationary 1σ of the wandering error per horizontal axis (m).
    pub sigma_m: f64,
    /// Its correlation time (s).
    pub correlation_s: f64,
    /// 1σ of the white noise per fix and horizontal axis (m).
    pub white_m: f64,
}

impl Default for GnssModel {
    /// A consumer receiver on a car in a town: metres, correlated over tens of seconds.
    fn default() -> Self {
        Self { sigma_m: 2.0, correlation_s: 30.0, white_m: 0.3 }
    }
}

impl GnssModel {
    /// A model of total horizontal 1σ `sigma_m` per axis, split as the default's.
    pub fn with_sigma(sigma_m: f64) -> Self {
        let d = Self::default();
        let k = sigma_m / d.total_sigma_m();
        Self { sigma_m: d.sigma_m * k, white_m: d.white_m * k, ..d }
    }
    /// The fix's whole 1σ per horizontal axis (m).
    pub fn total_sigma_m(&self) -> f64 {
        self.sigma_m.hypot(self.white_m)
    }
}

/// One receiver's error over time.
#[derive(Clone, Debug)]
pub struct Gnss {
    model: GnssModel,
    rng: SplitMix,
    bias: [f64; 3],
    last_t: Option<f64>,
}

impl Gnss {
    /// The receiver of `vehicle` in the scene of `seed` (its error is reproducible).
    pub fn new(model: GnssModel, seed: u64, vehicle: u64) -> Self {
        let mut rng = SplitMix::for_index(seed ^ 0x6e55_0000_0000_0000, vehicle);
        let s = [model.sigma_m, model.sigma_m, model.sigma_m * VERTICAL];
        let bias = std::array::from_fn(|i| rng.normal() * s[i]);
        Self { model, rng, bias, last_t: None }
    }

    pub fn model(&self) -> &GnssModel {
        &self.model
    }

    /// The fix at time `t_s` (s) of a sensor truly at `true_xyz` (world, m). Fixes are taken in
    /// time order; the error moves by the time since the previous fix.
    pub fn fix(&mut self, t_s: f64, true_xyz: [f64; 3]) -> [f64; 3] {
        let dt = self.last_t.map_or(0.0, |l| (t_s - l).abs());
        self.last_t = Some(t_s);
        let m = self.model;
        let a = if m.correlation_s > 0.0 { (-dt / m.correlation_s).exp() } else { 0.0 };
        let scale = [1.0, 1.0, VERTICAL];
        std::array::from_fn(|i| {
            let s = m.sigma_m * scale[i];
            self.bias[i] = a * self.bias[i] + s * (1.0 - a * a).sqrt() * self.rng.normal();
            true_xyz[i] + self.bias[i] + m.white_m * scale[i] * self.rng.normal()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Over many receivers and a long drive the error has the model's σ per axis, wanders slowly
    /// (consecutive fixes at 5 Hz correlate near 1, fixes a correlation time apart near e⁻¹), and
    /// repeats for the same seed and vehicle.
    #[test]
    fn the_error_has_the_models_spread_and_correlation() {
        let m = GnssModel::default();
        let (mut e, mut lag1, mut lag_tau) = (Vec::new(), Vec::new(), Vec::new());
        for v in 0..40 {
            let mut g = Gnss::new(m, 3, v);
            let xs: Vec<f64> = (0..1500).map(|k| g.fix(k as f64 * 0.2, [100.0, -50.0, 2.0])[0] - 100.0).collect();
            for k in 0..xs.len() - 150 {
                lag1.push((xs[k], xs[k + 1]));
                lag_tau.push((xs[k], xs[k + 150]));
            }
            e.extend(xs);
        }
        let sd = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
        assert!((sd / m.total_sigma_m() - 1.0).abs() < 0.15, "σ {sd} vs {}", m.total_sigma_m());
        let corr = |v: &[(f64, f64)]| {
            let (xy, xx): (f64, f64) = v.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x * y, b + x * x));
            xy / xx
        };
        assert!(corr(&lag1) > 0.95, "lag 0.2 s: {}", corr(&lag1));
        let c = corr(&lag_tau);
        assert!((c - (-1f64).exp() * m.sigma_m.powi(2) / m.total_sigma_m().powi(2)).abs() < 0.12, "lag τ: {c}");
        let mut a = Gnss::new(m, 3, 7);
        let mut b = Gnss::new(m, 3, 7);
        let mut c = Gnss::new(m, 3, 8);
        let (fa, fb, fc) = (a.fix(0.0, [0.0; 3]), b.fix(0.0, [0.0; 3]), c.fix(0.0, [0.0; 3]));
        assert_eq!(fa, fb);
        assert_ne!(fa, fc);
        assert!((GnssModel::with_sigma(5.0).total_sigma_m() - 5.0).abs() < 1e-12);
    }
}
