//! `fastreg average`: stochastic weight averaging of a run's checkpoints, optionally with the BN
//! running statistics re-estimated on training data.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use fastreg_network::Weights;
use fastreg_network::train::config::TrainConfig;

pub fn run(inputs: &[PathBuf], out: &Path, recalibrate: Option<&Path>, bn_batches: usize) -> Result<()> {
    super::not_an_input(out, &inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>())?;
    let mut sets = Vec::with_capacity(inputs.len());
    let mut sources = Vec::with_capacity(inputs.len());
    for p in inputs {
        let w = Weights::load(p).with_context(|| format!("reading {}", p.display()))?;
        w.validate().with_context(|| format!("{} is not a FastReg checkpoint", p.display()))?;
        let name = p.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
        sources.push(match w.metadata.get("fastreg.batches") {
            Some(b) => format!("{name} (batch {b})"),
            None => name,
        });
        sets.push(w);
    }
    let mut avg = Weights::average(&sets).context("averaging")?;
    avg.metadata.insert("fastreg.selection".into(), format!("average of {} weight sets", sets.len()));
    avg.metadata.insert("fastreg.averaged_from".into(), sources.join(", "));
    if let Some(data) = recalibrate {
        // the batch size, voxel, seed and augmentation of the run that made the weights, else the defaults
        let cfg: TrainConfig = match avg.metadata.get("fastreg.config") {
            Some(t) => toml::from_str(t).context("the weights' fastreg.config metadata")?,
            None => TrainConfig::default(),
        };
        avg = fastreg_train::recalibrate_bn(&avg, data, bn_batches, &cfg, &mut |w| eprintln!("warning: {w}"))
            .context("BN recalibration")?;
    }
    avg.save(out).with_context(|| format!("writing {}", out.display()))?;
    println!("average of {}: {} → {}", sets.len(), sources.join(", "), out.display());
    Ok(())
}
