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
    /// Per-cloud augmentation for sensor traits (all off by default, as in the official recipe).
    pub augment: SensorAugment,
}

/// Per-cloud augmentation for the traits that tell lidars apart (semantics §5, "Sensor traits"),
/// applied to the raw cloud in its sensor frame before voxelisation. Each cloud of a pair draws its
/// own. All zero: off, and a run is bit for bit the official recipe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorAugment {
    /// Probability that a cloud keeps every second or fourth of its laser rings (rings told apart
    /// by elevation; never fewer than `min_rings` kept).
    pub thin_p: f64,
    pub min_rings: usize,
    /// Probability of a vertical field-of-view crop, and the largest share of the elevation span
    /// cut (split at random between the top and the bottom).
    pub fov_crop_p: f64,
    pub fov_crop_max: f64,
    /// Share of the points dropped at random: uniform in [0, `dropout_max`].
    pub dropout_max: f64,
    /// Range noise σ (m): uniform in [0, `noise_max_m`], along each point's ray.
    pub noise_max_m: f64,
    /// The sensor sits this much higher than recorded, uniform in [`mount_min_m`, `mount_max_m`]:
    /// the cloud moves down by it (and the ground truth with it).
    pub mount_min_m: f64,
    pub mount_max_m: f64,
}

impl Default for SensorAugment {
    fn default() -> Self {
        Self {
            thin_p: 0.0,
            min_rings: 16,
            fov_crop_p: 0.0,
            fov_crop_max: 0.0,
            dropout_max: 0.0,
            noise_max_m: 0.0,
            mount_min_m: 0.0,
            mount_max_m: 0.0,
        }
    }
}

impl SensorAugment {
    /// Whether any augmentation is on.
    pub fn enabled(&self) -> bool {
        self.thin_p > 0.0
            || self.fov_crop_p > 0.0
            || self.dropout_max > 0.0
            || self.noise_max_m > 0.0
            || self.mount_min_m != 0.0
            || self.mount_max_m != 0.0
    }

    pub fn validate(&self) -> Result<(), String> {
        let unit = |v: f64, n: &str| {
            if (0.0..=1.0).contains(&v) { Ok(()) } else { Err(format!("augment.{n} must be in [0, 1], got {v}")) }
        };
        unit(self.thin_p, "thin_p")?;
        unit(self.fov_crop_p, "fov_crop_p")?;
        unit(self.fov_crop_max, "fov_crop_max")?;
        unit(self.dropout_max, "dropout_max")?;
        if !(self.noise_max_m >= 0.0 && self.noise_max_m.is_finite()) {
            return Err(format!("augment.noise_max_m must be ≥ 0, got {}", self.noise_max_m));
        }
        if !(self.mount_min_m.is_finite() && self.mount_max_m.is_finite() && self.mount_min_m <= self.mount_max_m) {
            return Err(format!(
                "augment.mount_min_m ({}) must not exceed mount_max_m ({})",
                self.mount_min_m, self.mount_max_m
            ));
        }
        if self.min_rings == 0 {
            return Err("augment.min_rings must be at least 1".into());
        }
        Ok(())
    }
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
            augment: SensorAugment::default(),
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
        self.augment.validate()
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
