use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastreg_registration::{Pose, transform};

use crate::cli::{Cli, Command};

mod bench;
mod icp;
mod info;
mod register;
mod simulate;
mod stats;
mod train;

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Info { files, json } => info::run(&files, json),
        Command::Icp(a) => icp::run(&a),
        Command::Convert { src, dst } => register::convert(&src, &dst),
        Command::Register(a) => register::run(&a),
        Command::Features { cloud, weights, out } => register::features(&cloud, weights.as_deref(), &out),
        Command::Bench(a) => bench::run(&a),
        Command::Simulate(a) => simulate::run(&a),
        Command::Train(a) => train::run(&a),
        Command::DatasetStats { dir, plot, json } => stats::run(&dir, plot.as_deref(), json),
    }
}

/// A transform given on the command line: a file path, or the numbers themselves.
pub fn parse_pose(arg: &str) -> Result<Pose> {
    let p = Path::new(arg);
    if p.is_file() {
        Ok(transform::read(p)?)
    } else {
        transform::parse(arg).with_context(|| format!("`{arg}` is neither a readable file nor a transform"))
    }
}

pub fn pose_json(p: &Pose) -> serde_json::Value {
    serde_json::json!(transform::to_rows(p))
}

/// The weights to use: the flag, else `FASTREG_WEIGHTS`, else the shipped model.
pub fn weights_path(flag: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("FASTREG_WEIGHTS") {
        return Ok(PathBuf::from(p));
    }
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/fastreg-sim.safetensors");
    if shipped.is_file() {
        return Ok(shipped);
    }
    bail!("no weights: pass --weights FILE (.safetensors or .pth), or set FASTREG_WEIGHTS")
}
