//! The epoch loop: batches prepared on a loader thread two ahead, Adam steps, validation at each
//! epoch's end (and every `val_every` batches), the best weights by validation recall, and timed
//! checkpoints.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use fastreg_datasets::split::{Reader, Split};
use fastreg_network::train::adam::Adam;
use fastreg_network::train::config::TrainConfig;
use fastreg_network::train::model::{Arch, LossConfig, PreparedPair, TrainModel};
use fastreg_network::weights::Weights;

use crate::state::{load_checkpoint, save_checkpoint, save_weights, write_logs};
use crate::{Error, LogRow, Result, State, augmented, config_text, epoch_order, file_error, validate};

/// What a run is about to do.
#[derive(Clone, Debug)]
pub struct RunInfo {
    pub train_pairs: usize,
    pub train_files: usize,
    pub val_pairs: usize,
    pub per_epoch: usize,
    pub batch: usize,
    pub epochs: usize,
    pub attention: &'static str,
    /// Batches in the whole run, and those already done (a resumed run).
    pub total_batches: usize,
    pub done: usize,
}

/// One stepped batch.
#[derive(Clone, Debug)]
pub struct BatchEvent {
    pub epoch: usize,
    /// The batch within its epoch, and the batches done in total after it.
    pub batch: usize,
    pub total: usize,
    pub loss: f64,
    pub accuracy: f64,
    /// The epoch's running means.
    pub mean_loss: f64,
    pub mean_accuracy: f64,
    pub lr: f64,
    pub seconds: f64,
    /// Encoder forward, attention + loss forward, attention backward, encoder backward (s).
    pub times: [f64; 4],
}

/// What the caller shows of a run; every method has a default that shows nothing.
pub trait Observer {
    fn start(&mut self, _info: &RunInfo) {}
    /// A pair or batch skipped, and why.
    fn warn(&mut self, _message: &str) {}
    fn batch(&mut self, _event: &BatchEvent) {}
    /// A skipped batch still advances the position.
    fn position(&mut self, _total: usize) {}
    fn validating(&mut self, _pairs: usize) {}
    fn validated(&mut self, _row: &LogRow) {}
    /// The CSV logs in `dir` were rewritten from `state` (a caller may draw its curves).
    fn logs(&mut self, _dir: &Path, _state: &State) {}
    /// The loader keeps this many bytes of voxelised clouds for later epochs.
    fn loader_cache(&mut self, _bytes: usize) {}
}

/// How a run ended.
#[derive(Clone, Debug)]
pub enum Outcome {
    /// `--bench`: throughput after one warm-up batch.
    Bench { pairs_per_s: f64, batches: usize, batch: usize, s_per_batch: f64 },
    /// The run stopped (all epochs, or `max_batches`); its checkpoint and last weights are written.
    Stopped { batches: usize, wall_s: f64, best_recall: f64, skipped: usize },
}

enum Load {
    Batch { epoch: usize, batch: usize, pairs: Vec<PreparedPair>, warnings: Vec<String> },
    Cached(usize),
}

/// A training run in a run folder.
#[derive(Debug)]
pub struct Trainer {
    pub cfg: TrainConfig,
    out: PathBuf,
    model: TrainModel<f32>,
    adam: Adam,
    st: State,
    /// Validate every this many batches as well as at each epoch's end (0: only there).
    pub val_every: usize,
    /// Time this many batches after a warm-up, then stop: no validation, nothing written.
    pub bench: Option<usize>,
    /// Bytes of voxelised training clouds the loader keeps for later epochs.
    pub cache_bytes: usize,
}

impl Trainer {
    /// A new run in `out` from `init` (ours or official weights) or a fresh initialisation.
    pub fn new(cfg: TrainConfig, init: Option<&Weights>, out: &Path) -> Result<Self> {
        cfg.validate().map_err(Error::Invalid)?;
        let arch = Arch::official(cfg.attention);
        let model = match init {
            Some(w) => TrainModel::<f32>::from_weights(arch, w)?,
            None => TrainModel::<f32>::init(arch, cfg.seed)?,
        };
        let adam = Adam::new(model.params.len(), cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps);
        Ok(Self::with(cfg, out, model, adam, State::default()))
    }

    /// The run in `out`, exactly where its checkpoint stopped; `max_batches` and `epochs` may be
    /// changed to run further.
    pub fn resume(out: &Path, max_batches: Option<usize>, epochs: Option<usize>) -> Result<Self> {
        let (mut cfg, model, adam, st) = load_checkpoint(out)?;
        if let Some(v) = max_batches {
            cfg.max_batches = v;
        }
        if let Some(v) = epochs {
            cfg.epochs = v;
        }
        Ok(Self::with(cfg, out, model, adam, st))
    }

    fn with(cfg: TrainConfig, out: &Path, model: TrainModel<f32>, adam: Adam, st: State) -> Self {
        Self { cfg, out: out.to_path_buf(), model, adam, st, val_every: 0, bench: None, cache_bytes: 0 }
    }

    fn checkpoint(&mut self, obs: &mut dyn Observer) -> Result<()> {
        save_checkpoint(&self.out, &self.model, &self.adam, &self.st, &self.cfg)?;
        save_weights(&self.out.join("last.safetensors"), &self.model, &self.st, &self.cfg, "last")?;
        write_logs(&self.out, &self.st)?;
        obs.logs(&self.out, &self.st);
        Ok(())
    }

    /// Trains on `data/train`, validating on `data/val`.
    pub fn run(mut self, data: &Path, obs: &mut dyn Observer) -> Result<Outcome> {
        std::fs::create_dir_all(&self.out).map_err(file_error(&self.out))?;
        let settings = self.out.join("config.toml");
        std::fs::write(&settings, config_text(&self.cfg)?).map_err(file_error(&settings))?;
        let train = Split::load(&data.join("train"))?;
        let val = Split::load(&data.join("val"))?;
        let cfg = self.cfg.clone();
        // the validation subset is the same every time: its clouds stay in memory (100 pairs: about 60 MB)
        let mut val_reader = Reader::with_cache(&val, cfg.voxel, usize::MAX);
        let per_epoch = train.pairs.len() / cfg.batch;
        if per_epoch == 0 {
            return Err(Error::Invalid(format!(
                "{} training pairs: fewer than one batch of {}",
                train.pairs.len(),
                cfg.batch
            )));
        }
        let arch = self.model.arch.clone();
        let loss_cfg = LossConfig { temperature: cfg.temperature, lambda: cfg.lambda, ..Default::default() };
        obs.start(&RunInfo {
            train_pairs: train.pairs.len(),
            train_files: train.files.len(),
            val_pairs: val.pairs.len(),
            per_epoch,
            batch: cfg.batch,
            epochs: cfg.epochs,
            attention: cfg.attention.as_str(),
            total_batches: per_epoch * cfg.epochs,
            done: self.st.total,
        });

        // batches are prepared on a loader thread, two ahead
        let (tx, rx) = mpsc::sync_channel::<Load>(2);
        let (start_epoch, start_batch) = (self.st.epoch, self.st.batch);
        let (loader_cfg, train_ref, cache_bytes) = (&cfg, &train, self.cache_bytes);
        std::thread::scope(|scope| -> Result<Outcome> {
            scope.spawn(move || {
                let mut reader = Reader::with_cache(train_ref, loader_cfg.voxel, cache_bytes);
                for epoch in start_epoch..loader_cfg.epochs {
                    let order = epoch_order(train_ref.pairs.len(), loader_cfg.seed, epoch);
                    let first = if epoch == start_epoch { start_batch } else { 0 };
                    for b in first..per_epoch {
                        let (mut pairs, mut warnings) = (Vec::new(), Vec::new());
                        for &k in &order[b * loader_cfg.batch..(b + 1) * loader_cfg.batch] {
                            match augmented(&mut reader, &arch, loader_cfg, epoch, k) {
                                Ok(p) => pairs.push(p),
                                Err(e) => warnings.push(format!("skipping training pair {k}: {e}")),
                            }
                        }
                        if tx.send(Load::Batch { epoch, batch: b, pairs, warnings }).is_err() {
                            return;
                        }
                    }
                    if tx.send(Load::Cached(reader.cached_bytes())).is_err() {
                        return;
                    }
                }
            });
            let mut last_ckpt = Instant::now();
            let run_start = Instant::now();
            let wall0 = self.st.wall_s;
            // bench: batches stepped, and the clock and pair count from the end of the first (warm-up)
            let (mut bench_batches, mut bench_start, mut bench_pairs) = (0usize, Instant::now(), 0usize);
            for msg in rx.iter() {
                let (epoch, b, batch, bad) = match msg {
                    Load::Cached(bytes) => {
                        obs.loader_cache(bytes);
                        continue;
                    }
                    Load::Batch { epoch, batch, pairs, warnings } => {
                        warnings.iter().for_each(|w| obs.warn(w));
                        (epoch, batch, pairs, warnings.len())
                    }
                };
                if cfg.max_batches > 0 && self.st.total >= cfg.max_batches {
                    break;
                }
                if self.bench.is_some_and(|n| bench_batches > n) {
                    break;
                }
                self.st.skipped += bad;
                let lr = cfg.lr_at(epoch);
                let t = Instant::now();
                match self.model.step(&batch, &loss_cfg) {
                    None => {
                        self.st.skipped += batch.len();
                        obs.warn(&format!("batch {b} of epoch {epoch} has no ground-truth correspondence; skipped"));
                    }
                    Some(out) if !out.loss.is_finite() || out.grads.iter().any(|g| !g.is_finite()) => {
                        self.st.skipped += batch.len();
                        obs.warn(&format!("batch {b} of epoch {epoch}: non-finite loss or gradient; skipped"));
                    }
                    Some(out) => {
                        let mut params = std::mem::take(&mut self.model.params);
                        self.adam.step(&mut params, &out.grads, lr);
                        self.model.params = params;
                        self.model.apply_stats(&out.stats, cfg.bn_momentum);
                        let acc = out.correct as f64 / out.positives.max(1) as f64;
                        let st = &mut self.st;
                        st.sums.0 += out.loss;
                        st.sums.1 += out.correct;
                        st.sums.2 += out.positives;
                        st.sums.3 += 1;
                        st.batch_log.push((st.total, out.loss, acc));
                        bench_batches += 1;
                        if bench_batches == 1 {
                            bench_start = Instant::now();
                        } else {
                            bench_pairs += batch.len();
                        }
                        obs.batch(&BatchEvent {
                            epoch,
                            batch: b,
                            total: st.total,
                            loss: out.loss,
                            accuracy: acc,
                            mean_loss: st.sums.0 / st.sums.3.max(1) as f64,
                            mean_accuracy: st.sums.1 as f64 / st.sums.2.max(1) as f64,
                            lr,
                            seconds: t.elapsed().as_secs_f64(),
                            times: out.times,
                        });
                    }
                }
                let st = &mut self.st;
                st.total += 1;
                st.batch = b + 1;
                st.epoch = epoch;
                obs.position(st.total);
                st.wall_s = wall0 + run_start.elapsed().as_secs_f64();
                let end_of_epoch = b + 1 == per_epoch;
                let periodic = self.val_every > 0 && st.total.is_multiple_of(self.val_every);
                if self.bench.is_none() && (end_of_epoch || periodic) {
                    obs.validating(cfg.val_pairs);
                    let (vl, va, vr) = validate(&self.model, &mut val_reader, &cfg)?;
                    let st = &mut self.st;
                    let n = st.sums.3.max(1) as f64;
                    let row = LogRow {
                        epoch: epoch as f64 + (b + 1) as f64 / per_epoch as f64,
                        batches: st.total,
                        train_loss: st.sums.0 / n,
                        train_acc: st.sums.1 as f64 / st.sums.2.max(1) as f64,
                        val_loss: vl,
                        val_acc: va,
                        val_recall: vr,
                        lr,
                        wall_s: st.wall_s,
                    };
                    obs.validated(&row);
                    if st.best_loss.is_none_or(|bl| vr > st.best_recall || (vr == st.best_recall && vl < bl)) {
                        st.best_recall = vr;
                        st.best_loss = Some(vl);
                        let best = self.out.join("best.safetensors");
                        save_weights(&best, &self.model, &self.st, &cfg, "best validation recall")?;
                    }
                    self.st.log.push(row);
                    write_logs(&self.out, &self.st)?;
                    obs.logs(&self.out, &self.st);
                }
                if end_of_epoch {
                    let st = &mut self.st;
                    st.epoch = epoch + 1;
                    st.batch = 0;
                    st.sums = (0.0, 0, 0, 0);
                }
                // a checkpoint (and `last.safetensors`) at every validation too, so that each logged row's
                // weights stay on disk until the next timed checkpoint, and can be evaluated
                let timed = last_ckpt.elapsed().as_secs_f64() > cfg.checkpoint_minutes * 60.0;
                if self.bench.is_none() && (end_of_epoch || periodic || timed) {
                    self.checkpoint(obs)?;
                    last_ckpt = Instant::now();
                }
            }
            drop(rx);
            if self.bench.is_some() {
                let s = bench_start.elapsed().as_secs_f64();
                let timed = bench_batches.saturating_sub(1);
                return Ok(Outcome::Bench {
                    pairs_per_s: bench_pairs as f64 / s,
                    batches: timed,
                    batch: cfg.batch,
                    s_per_batch: s / timed.max(1) as f64,
                });
            }
            self.checkpoint(obs)?;
            let st = &self.st;
            Ok(Outcome::Stopped {
                batches: st.total,
                wall_s: st.wall_s,
                best_recall: st.best_recall,
                skipped: st.skipped,
            })
        })
    }
}
