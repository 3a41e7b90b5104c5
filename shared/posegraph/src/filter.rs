//! Per-agent temporal filtering on SE(3): a constant-velocity Kalman filter whose state is the pose
//! `ego_from_agent` and its body-frame twist (per second), `X ← X · exp(v·dt)` — a vehicle's arc. Errors
//! are body-frame (right) perturbations, so a rotation uncertainty carries no lever arm to the ego;
//! covariances in and out are in the left (ego-frame) convention of the pose graph. It bridges frames without a registration,
//! gates out jumps by their Mahalanobis distance, and reports an agent that was never registered as
//! unknown rather than at the origin.

use nalgebra::{Matrix6, SMatrix, SVector, Vector6};

use crate::lie::{Pose, adjoint, exp, log};

type M12 = SMatrix<f64, 12, 12>;
type V12 = SVector<f64, 12>;

#[derive(Clone, Debug, PartialEq)]
pub struct FilterConfig {
    /// Process noise: white acceleration spectral density (rotation rad²/s³, translation m²/s³).
    pub accel_rot: f64,
    pub accel_trans: f64,
    /// Innovations with a squared Mahalanobis distance above this are rejected (χ²₆ 99.9 %).
    pub gate: f64,
    /// After this many consecutive rejections the filter restarts at the measurement.
    pub max_rejections: usize,
    /// Two consecutive rejected measurements that agree with each other — differ by no more than a
    /// plausible relative motion in between, `agree_trans + agree_speed·dt` (m) and
    /// `agree_rot + agree_turn·dt` (rad) — are a real manoeuvre the motion model missed, not
    /// outliers (wrong registrations rarely agree): the filter restarts at the second.
    pub agree_trans: f64,
    pub agree_rot: f64,
    pub agree_speed: f64,
    pub agree_turn: f64,
    /// A track not updated for longer than this (s) is lost.
    pub max_coast: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        // The state is the relative pose of two vehicles, which both turn: white angular acceleration
        // of 0.5 rad²/s³ is a 1σ yaw-rate change of 0.3-0.5 rad/s within 0.2-0.5 s frames. The ego's
        // turn swings the other vehicle's relative position with a lever arm (0.8 rad/s at 12 m is
        // 10 m/s sideways), so 25 m²/s³: a 1σ relative speed change of 2-3.5 m/s per frame.
        Self {
            accel_rot: 0.5,
            accel_trans: 25.0,
            gate: 22.46,
            max_rejections: 3,
            agree_trans: 1.0,
            agree_rot: 5f64.to_radians(),
            agree_speed: 15.0,
            agree_turn: 60f64.to_radians(),
            max_coast: 2.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackStatus {
    /// Never registered: no pose is reported.
    Unknown,
    /// Updated by a registration at the last step.
    Registered,
    /// Coasting on the motion model.
    Predicted,
    /// Not updated for longer than `max_coast`.
    Lost,
}

/// Outcome of offering a measurement to the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Update {
    Accepted { mahalanobis2: f64 },
    Rejected { mahalanobis2: f64 },
    Reinitialised,
}

#[derive(Clone, Debug)]
pub struct AgentFilter {
    cfg: FilterConfig,
    pose: Option<Pose>,
    vel: Vector6<f64>,
    p: M12,
    age: f64,
    rejections: usize,
    /// The last rejected measurement and the time since it.
    last_rejected: Option<(Pose, f64)>,
    updated: bool,
}

impl AgentFilter {
    pub fn new(cfg: FilterConfig) -> Self {
        Self {
            cfg,
            pose: None,
            vel: Vector6::zeros(),
            p: M12::zeros(),
            age: 0.0,
            rejections: 0,
            last_rejected: None,
            updated: false,
        }
    }

    pub fn status(&self) -> TrackStatus {
        match self.pose {
            None => TrackStatus::Unknown,
            Some(_) if self.updated => TrackStatus::Registered,
            Some(_) if self.age > self.cfg.max_coast => TrackStatus::Lost,
            Some(_) => TrackStatus::Predicted,
        }
    }

    /// The current estimate, if the agent was ever registered.
    pub fn pose(&self) -> Option<Pose> {
        self.pose
    }

    /// Pose covariance (6×6, left perturbation in the ego frame).
    pub fn covariance(&self) -> Matrix6<f64> {
        let a = self.pose.map(|x| adjoint(&x)).unwrap_or_else(Matrix6::identity);
        a * self.p.fixed_view::<6, 6>(0, 0) * a.transpose()
    }

    /// Seconds since the last accepted registration.
    pub fn age(&self) -> f64 {
        self.age
    }

    /// Advances the motion model by `dt` seconds.
    pub fn predict(&mut self, dt: f64) {
        self.updated = false;
        let Some(x) = self.pose else { return };
        self.pose = Some(x * exp(&(self.vel * dt)));
        self.last_rejected = self.last_rejected.map(|(z, t)| (z, t + dt));
        let mut f = M12::identity();
        for i in 0..6 {
            f[(i, i + 6)] = dt;
        }
        let mut q = M12::zeros();
        for i in 0..6 {
            let s = if i < 3 { self.cfg.accel_rot } else { self.cfg.accel_trans };
            q[(i, i)] = s * dt.powi(3) / 3.0;
            q[(i, i + 6)] = s * dt.powi(2) / 2.0;
            q[(i + 6, i)] = s * dt.powi(2) / 2.0;
            q[(i + 6, i + 6)] = s * dt;
        }
        self.p = f * self.p * f.transpose() + q;
        self.age += dt;
    }

    fn reset(&mut self, z: &Pose, r_body: &Matrix6<f64>) {
        self.pose = Some(*z);
        self.vel = Vector6::zeros();
        self.p = M12::zeros();
        self.p.fixed_view_mut::<6, 6>(0, 0).copy_from(r_body);
        for i in 6..12 {
            self.p[(i, i)] = if i < 9 { 0.5 } else { 100.0 };
        }
        self.age = 0.0;
        self.rejections = 0;
        self.last_rejected = None;
        self.updated = true;
    }

    /// Offers a registration `z` with covariance `r` (6×6, left perturbation in the ego frame).
    pub fn update(&mut self, z: &Pose, r: &Matrix6<f64>) -> Update {
        // ξ_left = Ad_Z ξ_body, so R_body = Ad_Z⁻¹ R Ad_Z⁻ᵀ
        let ai = adjoint(&z.inverse());
        let r = &(ai * r * ai.transpose());
        let Some(x) = self.pose else {
            self.reset(z, r);
            return Update::Reinitialised;
        };
        let y = log(&(x.inverse() * z));
        let s = self.p.fixed_view::<6, 6>(0, 0).into_owned() + r;
        let Some(sinv) = s.try_inverse() else {
            return Update::Rejected { mahalanobis2: f64::INFINITY };
        };
        let d2 = (y.transpose() * sinv * y)[0];
        if d2 > self.cfg.gate {
            self.rejections += 1;
            let c = &self.cfg;
            let agrees = self.last_rejected.is_some_and(|(q, t)| {
                let e = log(&(q.inverse() * z));
                e.fixed_rows::<3>(0).norm() < c.agree_rot + c.agree_turn * t
                    && (q.translation.vector - z.translation.vector).norm() < c.agree_trans + c.agree_speed * t
            });
            if agrees || self.rejections >= self.cfg.max_rejections {
                self.reset(z, r);
                return Update::Reinitialised;
            }
            self.last_rejected = Some((*z, 0.0));
            return Update::Rejected { mahalanobis2: d2 };
        }
        // K = P Hᵀ S⁻¹ with H = [I 0]
        let k: SMatrix<f64, 12, 6> = self.p.fixed_view::<12, 6>(0, 0) * sinv;
        let dx: V12 = k * y;
        self.pose = Some(x * exp(&Vector6::from_iterator(dx.rows(0, 6).iter().copied())));
        self.vel += Vector6::from_iterator(dx.rows(6, 6).iter().copied());
        let mut h = SMatrix::<f64, 6, 12>::zeros();
        for i in 0..6 {
            h[(i, i)] = 1.0;
        }
        self.p = (M12::identity() - k * h) * self.p;
        self.age = 0.0;
        self.rejections = 0;
        self.last_rejected = None;
        self.updated = true;
        Update::Accepted { mahalanobis2: d2 }
    }
}
