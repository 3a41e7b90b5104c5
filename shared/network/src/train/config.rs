//! Training settings (semantics §5) with the official defaults; read from TOML with unknown keys refused.

use serde::{Deserialize, Serialize};

use super::model::AttentionMode;

/// Every hyper-parameter of a training run. Units: metres, degrees, minutes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Epochs over the training pairs (official 50).
    pub epochs: usize,
    /// Pairs per batch (official 6); the last partial batch of an epoch is dropped.
    pub batch: usize,
    /// Adam learning rate (official 0.1, hard-coded in `train.py`).
    pub lr: f64,
    /// The learning rate is multiplied by `lr_gamma` every `lr_step_epochs` epochs (StepLR 5, 0.5).
    pub lr_step_epochs: usize,
    pub lr_gamma: f64,
    pub adam_eps: f64,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    /// Softmax temperature T and the weight λ of the negative term (semantics §3).
    pub temperature: f64,
    pub lambda: f64,
    /// Ground-truth correspondence radius between keypoints (m).
    pub gt_radius: f64,
    /// Standard deviation of the random yaw drawn per cloud (degrees; official 40).
    pub yaw_sigma_deg: f64,
    /// Voxel size (m) before encoding.
    pub voxel: f64,
    /// BatchNorm running-statistics momentum (PyTorch 0.1).
    pub bn_momentum: f64,
    /// Which attention layers the model has.
    pub attention: AttentionMode,
    /// Seed of the initialisation, the data order and the augmentation.
    pub seed: u64,
    /// Minutes between checkpoints (there is one at every validation and epoch end as well).
    pub checkpoint_minutes: f64,
    /// Validation pairs evaluated per epoch (an evenly spread subset; 0: all).
    pub val_pairs: usize,
    /// Stop after this many batches in total (0: no limit); a run can be resumed past it.
    pub max_batches: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 50,
            batch: 6,
            lr: 0.1,
            lr_step_epochs: 5,
            lr_gamma: 0.5,
            adam_eps: 1e-4,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            temperature: 0.01,
            lambda: 10.0,
            gt_radius: 1.6,
            yaw_sigma_deg: 40.0,
            voxel: 0.3,
            bn_momentum: 0.1,
            attention: AttentionMode::OneWay,
            seed: 0,
            checkpoint_minutes: 5.0,
            val_pairs: 200,
            max_batches: 0,
        }
    }
}

impl TrainConfig {
    /// `lr_e = lr · γ^⌊e / step⌋` (StepLR stepped once per epoch).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.lr * self.lr_gamma.powi((epoch / self.lr_step_epochs.max(1)) as i32)
    }

    pub fn validate(&self) -> Result<(), String> {
        let pos =
            |v: f64, n: &str| if v > 0.0 && v.is_finite() { Ok(()) } else { Err(format!("{n} must be > 0, got {v}")) };
        if self.batch == 0 || self.epochs == 0 {
            return Err("batch and epochs must be at least 1".into());
        }
        pos(self.lr, "lr")?;
        pos(self.temperature, "temperature")?;
        pos(self.gt_radius, "gt_radius")?;
        pos(self.voxel, "voxel")?;
        pos(self.adam_eps, "adam_eps")?;
        if !(0.0..1.0).contains(&self.bn_momentum) {
            return Err(format!("bn_momentum must be in [0, 1), got {}", self.bn_momentum));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_halves_every_five_epochs() {
        let c = TrainConfig::default();
        assert_eq!(c.lr_at(0), 0.1);
        assert_eq!(c.lr_at(4), 0.1);
        assert_eq!(c.lr_at(5), 0.05);
        assert_eq!(c.lr_at(12), 0.025);
    }
}
