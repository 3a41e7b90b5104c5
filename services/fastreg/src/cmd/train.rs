//! `fastreg train`: runs the training protocol of `fastreg_train` with a progress bar, and draws
//! the run's curves (`curves.png`) beside its CSV logs.

use std::path::Path;

use anyhow::{Context, Result};
use fastreg_network::train::config::TrainConfig;
use fastreg_network::train::model::AttentionMode;
use fastreg_network::weights::Weights;
use fastreg_train::{BatchEvent, LogRow, Observer, Outcome, RunInfo, State, Trainer};
use indicatif::{ProgressBar, ProgressStyle};

use crate::cli::TrainArgs;
use crate::plot::{LinePanel, line_png};

/// Batch loss (moving mean over 50) with validation loss; accuracy and recall.
fn write_curves(dir: &Path, st: &State) -> Result<()> {
    // curves: batch loss (moving mean over 50) with validation loss; accuracy and recall
    let smooth = |f: fn(&(usize, f64, f64)) -> f64| -> Vec<(f64, f64)> {
        let v = &st.batch_log;
        (0..v.len())
            .map(|i| {
                let lo = i.saturating_sub(49);
                (v[i].0 as f64, v[lo..=i].iter().map(f).sum::<f64>() / (i - lo + 1) as f64)
            })
            .collect()
    };
    let val = |f: fn(&LogRow) -> f64| -> Vec<(f64, f64)> { st.log.iter().map(|r| (r.batches as f64, f(r))).collect() };
    line_png(
        &dir.join("curves.png"),
        &[
            LinePanel {
                title: "loss",
                xlabel: "batch",
                ylabel: "official loss",
                series: vec![
                    ("train (mean of 50)".into(), smooth(|b| b.1)),
                    ("validation".into(), val(|r| r.val_loss)),
                ],
            },
            LinePanel {
                title: "matching",
                xlabel: "batch",
                ylabel: "fraction",
                series: vec![
                    ("train match accuracy (mean of 50)".into(), smooth(|b| b.2)),
                    ("validation match accuracy".into(), val(|r| r.val_acc)),
                    ("validation recall".into(), val(|r| r.val_recall)),
                ],
            },
        ],
        1400,
        500,
    )
}

fn load_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg: TrainConfig = match &a.config {
        Some(p) => toml::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
            .with_context(|| format!("{}", p.display()))?,
        None => TrainConfig::default(),
    };
    if let Some(m) = &a.attention {
        cfg.attention =
            AttentionMode::parse(m).with_context(|| format!("--attention {m}: expected one-way, symmetric or none"))?;
    }
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.batch {
        cfg.batch = v;
    }
    if let Some(v) = a.max_batches {
        cfg.max_batches = v;
    }
    if let Some(v) = a.val_pairs {
        cfg.val_pairs = v;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    Ok(cfg)
}

struct Progress {
    bar: ProgressBar,
    quiet: bool,
    bench: bool,
}

impl Observer for Progress {
    fn start(&mut self, i: &RunInfo) {
        eprintln!(
            "training: {} train pairs ({} files), {} val pairs, {} batches of {} per epoch, {} epochs, attention {}",
            i.train_pairs, i.train_files, i.val_pairs, i.per_epoch, i.batch, i.epochs, i.attention
        );
        if !self.quiet {
            self.bar = ProgressBar::new(i.total_batches as u64);
        }
        self.bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} batches, ETA {eta} | {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        self.bar.set_position(i.done as u64);
    }
    fn warn(&mut self, m: &str) {
        self.bar.suspend(|| eprintln!("warning: {m}"));
    }
    fn batch(&mut self, e: &BatchEvent) {
        self.bar.set_message(format!(
            "epoch {} loss {:.4} (mean {:.4}) acc {:.3} lr {:.4} {:.1} s/batch",
            e.epoch, e.loss, e.mean_loss, e.mean_accuracy, e.lr, e.seconds
        ));
        if self.quiet && (e.total.is_multiple_of(10) || self.bench) {
            let [a, b, c, d] = e.times;
            eprintln!(
                "epoch {} batch {} loss {:.4} acc {:.3} {:.1} s/batch (encoder {a:.2} + attention/loss {b:.2} s forward, attention {c:.2} + encoder {d:.2} s backward)",
                e.epoch, e.batch, e.loss, e.accuracy, e.seconds
            );
        }
    }
    fn position(&mut self, total: usize) {
        self.bar.set_position(total as u64);
    }
    fn validating(&mut self, pairs: usize) {
        self.bar.suspend(|| eprintln!("validating on {pairs} pairs..."));
    }
    fn validated(&mut self, row: &LogRow) {
        self.bar.suspend(|| eprintln!("validation: {row:?}"));
    }
    fn logs(&mut self, dir: &Path, st: &State) {
        if let Err(e) = write_curves(dir, st) {
            self.warn(&format!("curves.png: {e:#}"));
        }
    }
    fn loader_cache(&mut self, bytes: usize) {
        if self.quiet {
            eprintln!("loader: {} MiB of voxelised clouds kept for later epochs", bytes >> 20);
        }
    }
}

pub fn run(a: &TrainArgs) -> Result<()> {
    fastreg_train::keep_freed_memory();
    let mut trainer = if a.resume {
        Trainer::resume(&a.out, a.max_batches, a.epochs).context("--resume")?
    } else {
        let cfg = load_config(a)?;
        let init = a.init.as_deref().map(|p| Weights::load(p).with_context(|| format!("--init {}", p.display())));
        Trainer::new(cfg, init.transpose()?.as_ref(), &a.out)
            .with_context(|| format!("training into {}", a.out.display()))?
    };
    trainer.val_every = a.val_every;
    trainer.bench = a.bench;
    trainer.cache_bytes = a.cache_mb << 20;
    let mut progress = Progress { bar: ProgressBar::hidden(), quiet: a.quiet, bench: a.bench.is_some() };
    let outcome = trainer.run(&a.data, &mut progress);
    progress.bar.finish_and_clear();
    match outcome? {
        Outcome::Bench { pairs_per_s, batches, batch, s_per_batch } => println!(
            "training throughput: {pairs_per_s:.2} pairs/s ({batches} batches of {batch} after one warm-up, {s_per_batch:.2} s/batch; forward + backward + Adam)"
        ),
        Outcome::Stopped { batches, wall_s, best_recall, skipped } => eprintln!(
            "stopped after {batches} batches ({wall_s:.0} s); best validation recall {best_recall:.3}; {skipped} pairs skipped"
        ),
    }
    Ok(())
}
