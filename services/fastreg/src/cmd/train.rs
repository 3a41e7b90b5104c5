//! `fastreg train`: the official training recipe (semantics §5) over CODD-layout snippets, with
//! checkpoints that resume exactly, a progress bar, CSV logs and a PNG of the curves.
//!
//! Determinism: epoch e visits the pairs in the order of a seeded shuffle of (seed, e), and every
//! cloud's yaw is drawn from (seed, e, pair, side); so a checkpoint needs only the weights, Adam's
//! state and the position (epoch, batch) to continue exactly.

use std::fmt::Write as _;
use std::path::Path;
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use fastreg_network::train::adam::Adam;
use fastreg_network::train::config::TrainConfig;
use fastreg_network::train::model::{Arch, AttentionMode, LossConfig, PreparedPair, TrainModel, ground_truth};
use fastreg_network::train::ops::match_loss;
use fastreg_network::weights::{Tensor, Weights};
use fastreg_network::{FastReg, Network, pipeline::FastRegConfig};
use fastreg_registration::metrics::{is_success, rotation_error_deg, translation_error};
use fastreg_registration::rng::{SplitMix, splitmix64 as mix};
use fastreg_registration::transform::yaw;
use fastreg_registration::{PointCloud, Pose};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::cli::TrainArgs;
use crate::plot::{LinePanel, line_png};
use fastreg_datasets::split::{Reader, Split};

fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut r = SplitMix::new(mix(seed ^ mix(epoch as u64 + 1)));
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, r.below(i + 1));
    }
    v
}

/// A training pair with its random yaws applied: `p' = Rz(y)·p`, `T' = R1 · T · R0⁻¹` (semantics §5).
fn augmented(reader: &mut Reader, arch: &Arch, cfg: &TrainConfig, epoch: usize, k: usize) -> Result<PreparedPair> {
    let (s, t, gt) = reader.clouds(k)?;
    let mut r = SplitMix::new(mix(cfg.seed ^ mix((epoch as u64) << 32 ^ k as u64) ^ 0x5eed));
    let sigma = cfg.yaw_sigma_deg.to_radians();
    let (r0, r1) = (yaw(r.normal() * sigma), yaw(r.normal() * sigma));
    let rot = |c: &PointCloud, m: &Pose| -> Vec<[f32; 3]> { c.transformed(m).xyz() };
    let (xs, xt) = (rot(&s, &r0), rot(&t, &r1));
    let gt = r1 * gt * r0.inverse();
    let is: Vec<f32> = s.points.iter().map(|p| p.intensity).collect();
    let it: Vec<f32> = t.points.iter().map(|p| p.intensity).collect();
    Ok(PreparedPair::new(arch, (&xs, &is), (&xt, &it), &gt, cfg.gt_radius)?)
}

/// Re-estimates BatchNorm running statistics of `w` from `batches` training batches of `DATA/train`,
/// as the cumulative mean of the batch statistics (SWA's `update_bn`: the running statistics of
/// averaged weights are not the average of the running statistics). Batches follow epoch 0's order
/// with its augmentation; the weights are not changed. Returns the weights with the new statistics.
pub fn recalibrate_bn(w: &Weights, data: &Path, batches: usize, cfg: &TrainConfig) -> Result<Weights> {
    let arch = Arch::official(AttentionMode::of_weights(w)?);
    let mut model = TrainModel::<f32>::from_weights(arch.clone(), w)?;
    let train = Split::load(&data.join("train"))?;
    let order = epoch_order(train.pairs.len(), cfg.seed, 0);
    if order.len() < cfg.batch || batches == 0 {
        bail!("BN recalibration: {} training pairs, {batches} batches of {}: nothing to run", order.len(), cfg.batch);
    }
    let mut reader = Reader::with_cache(&train, cfg.voxel, 0);
    let loss_cfg = LossConfig { temperature: cfg.temperature, lambda: cfg.lambda, ..Default::default() };
    let mut done = 0usize;
    for chunk in order.chunks_exact(cfg.batch).take(batches) {
        let batch: Vec<PreparedPair> = chunk
            .iter()
            .filter_map(|&k| match augmented(&mut reader, &arch, cfg, 0, k) {
                Ok(p) => Some(p),
                Err(e) => {
                    eprintln!("warning: skipping training pair {k}: {e:#}");
                    None
                }
            })
            .collect();
        // the forward pass in training mode gives the batch statistics
        if let Some(out) = model.forward_stats(&batch, &loss_cfg) {
            model.apply_stats(&out.stats, 1.0 / (done + 1) as f64);
            done += 1;
        }
    }
    if done == 0 {
        bail!("BN recalibration: no batch had a ground-truth correspondence");
    }
    let mut out = model.to_weights();
    out.metadata = w.metadata.clone();
    out.metadata.insert("fastreg.bn_recalibrated".into(), format!("{done} batches of {}", cfg.batch));
    Ok(out)
}

/// One validation row of the log.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct LogRow {
    epoch: f64,
    batches: usize,
    train_loss: f64,
    train_acc: f64,
    val_loss: f64,
    val_acc: f64,
    val_recall: f64,
    lr: f64,
    wall_s: f64,
}

/// Where a run stands; stored in the checkpoint's metadata.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct State {
    epoch: usize,
    /// Next batch within the epoch.
    batch: usize,
    /// Batches done in total.
    total: usize,
    /// The running sums of the current epoch (loss, correct, positives, batches).
    sums: (f64, usize, usize, usize),
    best_recall: f64,
    /// Validation loss of the best checkpoint (`None` before the first validation).
    best_loss: Option<f64>,
    wall_s: f64,
    skipped: usize,
    log: Vec<LogRow>,
    /// Per batch: (total, loss, accuracy).
    batch_log: Vec<(usize, f64, f64)>,
}

fn save_checkpoint(dir: &Path, model: &TrainModel<f32>, adam: &Adam, st: &State, cfg: &TrainConfig) -> Result<()> {
    let mut w = model.to_weights();
    let n = adam.m.len();
    w.tensors.insert("adam.m".into(), Tensor::f32(vec![n], adam.m.clone()));
    w.tensors.insert("adam.v".into(), Tensor::f32(vec![n], adam.v.clone()));
    w.metadata.insert("fastreg.state".into(), serde_json::to_string(st)?);
    w.metadata.insert("fastreg.adam_t".into(), adam.t.to_string());
    w.metadata.insert("fastreg.config".into(), toml::to_string(cfg)?);
    // `save` writes beside and renames: an interruption never leaves a torn checkpoint
    w.save(dir.join("checkpoint.safetensors"))?;
    Ok(())
}

/// Shipped-weights form: official tensor names, provenance metadata, no optimiser state.
fn save_weights(path: &Path, model: &TrainModel<f32>, st: &State, cfg: &TrainConfig, what: &str) -> Result<()> {
    let mut w = model.to_weights();
    w.metadata.insert("fastreg.trained_by".into(), "fastreg train".into());
    w.metadata.insert("fastreg.batches".into(), st.total.to_string());
    w.metadata.insert("fastreg.epoch".into(), st.epoch.to_string());
    w.metadata.insert("fastreg.selection".into(), what.into());
    w.metadata.insert("fastreg.config".into(), toml::to_string(cfg)?);
    w.save(path)?;
    Ok(())
}

/// Validation on eval-mode weights through the inference pipeline: the official loss, match accuracy
/// and recall (TE < 0.6 m, RE < 5°) over an evenly spread subset.
fn validate(model: &TrainModel<f32>, reader: &mut Reader, cfg: &TrainConfig) -> Result<(f64, f64, f64)> {
    let net = Network::from_weights(&model.to_weights())?;
    let fr = FastReg::new(net, FastRegConfig { voxel: cfg.voxel, ..Default::default() });
    let n = reader.len();
    let take = if cfg.val_pairs == 0 { n } else { cfg.val_pairs.min(n) };
    let (mut loss, mut w, mut correct, mut pos, mut ok) = (0.0, 0.0, 0usize, 0usize, 0usize);
    for i in 0..take {
        let k = i * n / take;
        let (s, t, gt) = reader.clouds(k)?;
        let (es, et) = rayon::join(|| fr.encode(&s), || fr.encode(&t));
        let (es, et) = (es?, et?);
        let cross = fr.net.cross_attention(&es.features, &et.features);
        let (f0, f1) =
            (fastreg_network::matching::l2_normalise(&cross.src), fastreg_network::matching::l2_normalise(&cross.tgt));
        let g = ground_truth(&es.keypoints, &et.keypoints, &gt, cfg.gt_radius);
        if let Some((l, _, np)) = match_loss(&f0, &f1, 128, &g, cfg.temperature as f32, cfg.lambda as f32, false) {
            loss += f64::from(l) * np as f64;
            w += np as f64;
            let (m, _) = fastreg_network::matching::argmax_matches(&f0, &f1);
            correct += g.iter().zip(&m).filter(|(g, m)| **g == Some(**m)).count();
            pos += np;
        }
        let r = fr.register_encoded(&es, &et)?;
        ok += usize::from(is_success(
            translation_error(&r.target_from_source, &gt),
            rotation_error_deg(&r.target_from_source, &gt),
        ));
    }
    Ok((loss / w.max(1.0), correct as f64 / pos.max(1) as f64, ok as f64 / take.max(1) as f64))
}

fn write_logs(dir: &Path, st: &State) -> Result<()> {
    let mut csv = String::from("epoch,batches,train_loss,train_acc,val_loss,val_acc,val_recall,lr,wall_s\n");
    for r in &st.log {
        writeln!(
            csv,
            "{:.4},{},{:.6},{:.4},{:.6},{:.4},{:.4},{:.6},{:.0}",
            r.epoch, r.batches, r.train_loss, r.train_acc, r.val_loss, r.val_acc, r.val_recall, r.lr, r.wall_s
        )?;
    }
    std::fs::write(dir.join("log.csv"), csv)?;
    let mut b = String::from("batch,loss,match_accuracy\n");
    for (k, l, a) in &st.batch_log {
        writeln!(b, "{k},{l:.6},{a:.4}")?;
    }
    std::fs::write(dir.join("batches.csv"), b)?;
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
    cfg.validate().map_err(anyhow::Error::msg)?;
    Ok(cfg)
}

/// Keeps freed memory in the process: training allocates and frees the same gigabyte-sized buffers
/// every batch, and glibc's default (mmap above 32 MB, returned on free) makes the kernel zero fresh
/// pages each time (a fifth of the run time, measured with perf).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before the training threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

pub fn run(a: &TrainArgs) -> Result<()> {
    keep_freed_memory();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let ckpt = a.out.join("checkpoint.safetensors");
    let (cfg, mut model, mut adam, mut st) = if a.resume {
        let w = Weights::load(&ckpt).with_context(|| format!("--resume: reading {}", ckpt.display()))?;
        let text = w.metadata.get("fastreg.config").context("checkpoint has no config")?;
        let mut cfg: TrainConfig = toml::from_str(text)?;
        if let Some(v) = a.max_batches {
            cfg.max_batches = v;
        }
        if let Some(v) = a.epochs {
            cfg.epochs = v;
        }
        let model = TrainModel::<f32>::from_weights(Arch::official(cfg.attention), &w)?;
        let n = model.params.len();
        let mut adam = Adam::new(n, cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps);
        adam.m = w.get("adam.m", &[n])?.to_vec();
        adam.v = w.get("adam.v", &[n])?.to_vec();
        adam.t = w.metadata.get("fastreg.adam_t").context("no adam_t")?.parse()?;
        let st: State = serde_json::from_str(w.metadata.get("fastreg.state").context("no state")?)?;
        (cfg, model, adam, st)
    } else {
        let cfg = load_config(a)?;
        let arch = Arch::official(cfg.attention);
        let model = match &a.init {
            Some(p) => TrainModel::<f32>::from_weights(arch, &Weights::load(p)?)
                .with_context(|| format!("--init {}", p.display()))?,
            None => TrainModel::<f32>::init(arch, cfg.seed)?,
        };
        let adam = Adam::new(model.params.len(), cfg.adam_beta1, cfg.adam_beta2, cfg.adam_eps);
        let st = State::default();
        (cfg, model, adam, st)
    };
    std::fs::write(a.out.join("config.toml"), toml::to_string(&cfg)?)?;
    let train = Split::load(&a.data.join("train"))?;
    let val = Split::load(&a.data.join("val"))?;
    // the validation subset is the same every time: its clouds stay in memory (100 pairs: about 60 MB)
    let mut val_reader = Reader::with_cache(&val, cfg.voxel, usize::MAX);
    let per_epoch = train.pairs.len() / cfg.batch;
    if per_epoch == 0 {
        bail!("{} training pairs: fewer than one batch of {}", train.pairs.len(), cfg.batch);
    }
    let arch = model.arch.clone();
    let loss_cfg = LossConfig { temperature: cfg.temperature, lambda: cfg.lambda, ..Default::default() };
    eprintln!(
        "training: {} train pairs ({} files), {} val pairs, {} batches of {} per epoch, {} epochs, attention {}",
        train.pairs.len(),
        train.files.len(),
        val.pairs.len(),
        per_epoch,
        cfg.batch,
        cfg.epochs,
        cfg.attention.as_str()
    );

    // batches are prepared on a loader thread, two ahead
    let (tx, rx) = mpsc::sync_channel::<(usize, usize, Vec<PreparedPair>, usize)>(2);
    let (start_epoch, start_batch, epochs) = (st.epoch, st.batch, cfg.epochs);
    let loader_cfg = cfg.clone();
    let loader_arch = arch.clone();
    let train_ref = &train;
    let bench = a.bench;
    let (cache_bytes, quiet) = (a.cache_mb << 20, a.quiet);
    std::thread::scope(|scope| -> Result<()> {
        scope.spawn(move || {
            let mut reader = Reader::with_cache(train_ref, loader_cfg.voxel, cache_bytes);
            for epoch in start_epoch..epochs {
                let order = epoch_order(train_ref.pairs.len(), loader_cfg.seed, epoch);
                let first = if epoch == start_epoch { start_batch } else { 0 };
                for b in first..per_epoch {
                    let mut batch = Vec::new();
                    let mut bad = 0;
                    for &k in &order[b * loader_cfg.batch..(b + 1) * loader_cfg.batch] {
                        match augmented(&mut reader, &loader_arch, &loader_cfg, epoch, k) {
                            Ok(p) => batch.push(p),
                            Err(e) => {
                                eprintln!("warning: skipping training pair {k}: {e:#}");
                                bad += 1;
                            }
                        }
                    }
                    if tx.send((epoch, b, batch, bad)).is_err() {
                        return;
                    }
                }
                if quiet {
                    eprintln!("loader: {} MiB of voxelised clouds kept for later epochs", reader.cached_bytes() >> 20);
                }
            }
        });

        let total_batches = per_epoch * cfg.epochs;
        let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(total_batches as u64) };
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} batches, ETA {eta} | {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_position(st.total as u64);
        let mut last_ckpt = Instant::now();
        let run_start = Instant::now();
        let wall0 = st.wall_s;
        // --bench: batches stepped, and the clock and pair count from the end of the first (warm-up)
        let (mut bench_batches, mut bench_start, mut bench_pairs) = (0usize, Instant::now(), 0usize);
        for (epoch, b, batch, bad) in rx.iter() {
            if cfg.max_batches > 0 && st.total >= cfg.max_batches {
                break;
            }
            if bench.is_some_and(|n| bench_batches > n) {
                break;
            }
            st.skipped += bad;
            let lr = cfg.lr_at(epoch);
            let t = Instant::now();
            match model.step(&batch, &loss_cfg) {
                None => {
                    st.skipped += batch.len();
                    eprintln!("warning: batch {b} of epoch {epoch} has no ground-truth correspondence; skipped");
                }
                Some(out) if !out.loss.is_finite() || out.grads.iter().any(|g| !g.is_finite()) => {
                    st.skipped += batch.len();
                    eprintln!("warning: batch {b} of epoch {epoch}: non-finite loss or gradient; skipped");
                }
                Some(out) => {
                    let mut params = std::mem::take(&mut model.params);
                    adam.step(&mut params, &out.grads, lr);
                    model.params = params;
                    model.apply_stats(&out.stats, cfg.bn_momentum);
                    let acc = out.correct as f64 / out.positives.max(1) as f64;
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
                    let n = st.sums.3.max(1) as f64;
                    bar.set_message(format!(
                        "epoch {epoch} loss {:.4} (mean {:.4}) acc {:.3} lr {lr:.4} {:.1} s/batch",
                        out.loss,
                        st.sums.0 / n,
                        st.sums.1 as f64 / st.sums.2.max(1) as f64,
                        t.elapsed().as_secs_f64()
                    ));
                    if a.quiet && (st.total % 10 == 0 || bench.is_some()) {
                        let [e, f, g, h] = out.times;
                        eprintln!(
                            "epoch {epoch} batch {b} loss {:.4} acc {acc:.3} {:.1} s/batch (encoder {e:.2} + attention/loss {f:.2} s forward, attention {g:.2} + encoder {h:.2} s backward)",
                            out.loss,
                            t.elapsed().as_secs_f64()
                        );
                    }
                }
            }
            st.total += 1;
            st.batch = b + 1;
            st.epoch = epoch;
            bar.set_position(st.total as u64);
            st.wall_s = wall0 + run_start.elapsed().as_secs_f64();
            let end_of_epoch = b + 1 == per_epoch;
            let periodic = a.val_every > 0 && st.total % a.val_every == 0;
            if bench.is_none() && (end_of_epoch || periodic) {
                bar.suspend(|| eprintln!("validating on {} pairs...", cfg.val_pairs));
                let (vl, va, vr) = validate(&model, &mut val_reader, &cfg)?;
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
                bar.suspend(|| eprintln!("validation: {row:?}"));
                if st.best_loss.is_none_or(|bl| vr > st.best_recall || (vr == st.best_recall && vl < bl)) {
                    st.best_recall = vr;
                    st.best_loss = Some(vl);
                    save_weights(&a.out.join("best.safetensors"), &model, &st, &cfg, "best validation recall")?;
                }
                st.log.push(row);
                write_logs(&a.out, &st)?;
            }
            if end_of_epoch {
                st.epoch = epoch + 1;
                st.batch = 0;
                st.sums = (0.0, 0, 0, 0);
            }
            // a checkpoint (and `last.safetensors`) at every validation too, so that each logged row's
            // weights stay on disk until the next timed checkpoint, and can be evaluated
            let timed = last_ckpt.elapsed().as_secs_f64() > cfg.checkpoint_minutes * 60.0;
            if bench.is_none() && (end_of_epoch || periodic || timed) {
                save_checkpoint(&a.out, &model, &adam, &st, &cfg)?;
                save_weights(&a.out.join("last.safetensors"), &model, &st, &cfg, "last")?;
                write_logs(&a.out, &st)?;
                last_ckpt = Instant::now();
            }
        }
        drop(rx);
        bar.finish_and_clear();
        if bench.is_some() {
            let s = bench_start.elapsed().as_secs_f64();
            let timed = bench_batches.saturating_sub(1);
            println!(
                "training throughput: {:.2} pairs/s ({timed} batches of {} after one warm-up, {:.2} s/batch; forward + backward + Adam)",
                bench_pairs as f64 / s,
                cfg.batch,
                s / timed.max(1) as f64
            );
        } else {
            save_checkpoint(&a.out, &model, &adam, &st, &cfg)?;
            save_weights(&a.out.join("last.safetensors"), &model, &st, &cfg, "last")?;
            write_logs(&a.out, &st)?;
            eprintln!(
                "stopped after {} batches ({:.0} s); best validation recall {:.3}; {} pairs skipped",
                st.total, st.wall_s, st.best_recall, st.skipped
            );
        }
        Ok(())
    })
}
