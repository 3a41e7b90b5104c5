//! Where a run stands, its checkpoint (weights, Adam's state, position, settings) and its logs.

use std::fmt::Write as _;
use std::path::Path;

use fastreg_network::train::adam::Adam;
use fastreg_network::train::config::TrainConfig;
use fastreg_network::train::model::{Arch, TrainModel};
use fastreg_network::weights::{Tensor, Weights};
use serde::{Deserialize, Serialize};

use crate::{Error, Result, config_text, file_error};

/// One validation row of the log.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LogRow {
    pub epoch: f64,
    pub batches: usize,
    pub train_loss: f64,
    pub train_acc: f64,
    pub val_loss: f64,
    pub val_acc: f64,
    pub val_recall: f64,
    pub lr: f64,
    pub wall_s: f64,
}

/// Where a run stands; stored in the checkpoint's metadata.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct State {
    pub epoch: usize,
    /// Next batch within the epoch.
    pub batch: usize,
    /// Batches done in total.
    pub total: usize,
    /// The running sums of the current epoch (loss, correct, positives, batches).
    pub sums: (f64, usize, usize, usize),
    pub best_recall: f64,
    /// Validation loss of the best checkpoint (`None` before the first validation).
    pub best_loss: Option<f64>,
    pub wall_s: f64,
    pub skipped: usize,
    pub log: Vec<LogRow>,
    /// Per batch: (total, loss, accuracy).
    pub batch_log: Vec<(usize, f64, f64)>,
}

/// The resume checkpoint of a run folder.
pub(crate) fn checkpoint_path(dir: &Path) -> std::path::PathBuf {
    dir.join("checkpoint.safetensors")
}

pub(crate) fn save_checkpoint(
    dir: &Path,
    model: &TrainModel<f32>,
    adam: &Adam,
    st: &State,
    cfg: &TrainConfig,
) -> Result<()> {
    let mut w = model.to_weights();
    let n = adam.m.len();
    w.tensors.insert("adam.m".into(), Tensor::f32(vec![n], adam.m.clone()));
    w.tensors.insert("adam.v".into(), Tensor::f32(vec![n], adam.v.clone()));
    let state = serde_json::to_string(st).map_err(|e| Error::Invalid(format!("run state: {e}")))?;
    w.metadata.insert("fastreg.state".into(), state);
    w.metadata.insert("fastreg.adam_t".into(), adam.t.to_string());
    w.metadata.insert("fastreg.config".into(), config_text(cfg)?);
    // `save` writes beside and renames: an interruption never leaves a torn checkpoint
    w.save(checkpoint_path(dir))?;
    Ok(())
}

/// A run's settings, model, optimiser and position from its checkpoint.
pub(crate) fn load_checkpoint(dir: &Path) -> Result<(TrainConfig, TrainModel<f32>, Adam, State)> {
    let path = checkpoint_path(dir);
    let bad = |what: String| Error::Checkpoint { path: path.clone(), what };
    let w = Weights::load(&path)?;
    let meta = |k: &str| w.metadata.get(k).ok_or_else(|| bad(format!("no `{k}` metadata")));
    let cfg: TrainConfig = toml::from_str(meta("fastreg.config")?).map_err(|e| bad(format!("settings: {e}")))?;
    let model = TrainModel::<f32>::from_weights(Arch::official(cfg.attention), &w)?;
    let n = model.params.len();
    let mut adam = Adam::new(n, cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps);
    adam.m = w.get("adam.m", &[n])?.to_vec();
    adam.v = w.get("adam.v", &[n])?.to_vec();
    adam.t = meta("fastreg.adam_t")?.parse().map_err(|e| bad(format!("adam_t: {e}")))?;
    let st: State = serde_json::from_str(meta("fastreg.state")?).map_err(|e| bad(format!("state: {e}")))?;
    Ok((cfg, model, adam, st))
}

/// Shipped-weights form: official tensor names, provenance metadata, no optimiser state.
pub(crate) fn save_weights(
    path: &Path,
    model: &TrainModel<f32>,
    st: &State,
    cfg: &TrainConfig,
    what: &str,
) -> Result<()> {
    let mut w = model.to_weights();
    w.metadata.insert("fastreg.trained_by".into(), "fastreg train".into());
    w.metadata.insert("fastreg.batches".into(), st.total.to_string());
    w.metadata.insert("fastreg.epoch".into(), st.epoch.to_string());
    w.metadata.insert("fastreg.selection".into(), what.into());
    w.metadata.insert("fastreg.config".into(), config_text(cfg)?);
    w.save(path)?;
    Ok(())
}

/// `log.csv` (one row per validation) and `batches.csv` (one per batch).
pub(crate) fn write_logs(dir: &Path, st: &State) -> Result<()> {
    let mut csv = String::from("epoch,batches,train_loss,train_acc,val_loss,val_acc,val_recall,lr,wall_s\n");
    for r in &st.log {
        let _ = writeln!(
            csv,
            "{:.4},{},{:.6},{:.4},{:.6},{:.4},{:.4},{:.6},{:.0}",
            r.epoch, r.batches, r.train_loss, r.train_acc, r.val_loss, r.val_acc, r.val_recall, r.lr, r.wall_s
        );
    }
    let path = dir.join("log.csv");
    std::fs::write(&path, csv).map_err(file_error(&path))?;
    let mut b = String::from("batch,loss,match_accuracy\n");
    for (k, l, a) in &st.batch_log {
        let _ = writeln!(b, "{k},{l:.6},{a:.4}");
    }
    let path = dir.join("batches.csv");
    std::fs::write(&path, b).map_err(file_error(&path))
}
