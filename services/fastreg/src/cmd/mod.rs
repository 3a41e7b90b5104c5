use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use fastreg_registration::{Pose, transform};

use crate::cli::{Cli, Command};

mod average;
mod bench;
mod convert;
mod dataset_stats;
mod demo;
mod eval;
mod features;
mod fleet_bench;
mod fleet_soak;
mod icp;
mod info;
mod register;
mod replay;
mod simulate;
mod stats;
mod train;

pub fn run(cli: Cli) -> Result<()> {
    // a misspelt FASTREG_SIMD is refused before any work, not silently run at the detected level
    fastreg_simd::check_env().context(fastreg_simd::ENV)?;
    match cli.command {
        Command::Info { files, json } => info::run(&files, json),
        Command::Icp(a) => icp::run(&a),
        Command::Convert { src, dst } => convert::run(&src, &dst),
        Command::Register(a) => register::run(&a),
        Command::Features { cloud, weights, keypoints, out } => {
            features::run(&cloud, weights.as_deref(), keypoints, &out)
        }
        Command::Bench(a) => bench::run(&a),
        Command::Simulate(a) => simulate::run(&a),
        Command::Train(a) => train::run(&a),
        Command::Average { weights, out, recalibrate_bn, bn_batches } => {
            average::run(&weights, &out, recalibrate_bn.as_deref(), bn_batches)
        }
        Command::Eval(a) => eval::run(&a),
        Command::Demo(a) => demo::run(&a),
        Command::Stats(a) => stats::run(&a),
        Command::Fleet { command: crate::cli::FleetCommand::Up { file, logs, record } } => {
            fastreg_supervisor::up(&file, logs.as_deref(), record.as_deref())
        }
        Command::Fleet { command: crate::cli::FleetCommand::Replay(a) } => replay::replay(&a),
        Command::Fleet { command: crate::cli::FleetCommand::Calibrate(a) } => replay::calibrate(&a),
        Command::Fleet { command: crate::cli::FleetCommand::Bench(a) } => fleet_bench::run(&a),
        Command::Fleet { command: crate::cli::FleetCommand::Soak(a) } => fleet_soak::run(&a),
        Command::Ingest(a) => service(|| fastreg_ingest::run(&a)),
        Command::Encoder(a) => service(|| fastreg_encoder::run(&a)),
        Command::Matcher(a) => service(|| fastreg_matcher::run(&a)),
        Command::Fusion(a) => service(|| fastreg_fusion::run(&a)),
        Command::Recorder(a) => service(|| fastreg_recorder::run(&a)),
        Command::Link(a) => service(|| fastreg_link::run(&a)),
        Command::LinkCerts { out, vehicles, days } => {
            for f in fastreg_link::certs::make(&out, &vehicles, days)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Command::DatasetStats { dir, plot, json } => dataset_stats::run(&dir, plot.as_deref(), json),
    }
}

/// A fleet process run as `fastreg <process>` (what the supervisor starts when the separate binaries
/// are not installed beside `fastreg`).
fn service(f: impl FnOnce() -> Result<()>) -> Result<()> {
    fastreg_messages::log::init();
    let r = f();
    fastreg_messages::ipc::leave();
    if let Err(e) = r {
        // the exit status tells the supervisor whether a restart can help (`EX_CONFIG`: no)
        eprintln!("fastreg: error: {e:#}");
        std::process::exit(i32::from(fastreg_messages::exit_status(e.as_ref())));
    }
    Ok(())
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

/// Refuses to write `out` when it is one of the command's inputs (the same file, by any path).
pub fn not_an_input(out: &Path, inputs: &[&Path]) -> Result<()> {
    let Ok(o) = std::fs::canonicalize(out) else { return Ok(()) }; // not there yet: not an input
    for i in inputs {
        if std::fs::canonicalize(i).is_ok_and(|i| i == o) {
            anyhow::bail!("{} is also an input: refusing to write over it", out.display());
        }
    }
    Ok(())
}

/// The weights to use: the flag, else `FASTREG_WEIGHTS`, else the shipped model.
pub fn weights_path(flag: Option<&Path>) -> Result<PathBuf> {
    Ok(fastreg_network::weights::resolve(flag)?)
}

/// A cloud named on the command line: a point-cloud file (`.bin`, `.pcd`, `.ply`) or a message of a
/// ROS 2 bag (`BAG.mcap[:TOPIC[:INDEX]]`).
pub fn read_cloud(path: &Path) -> Result<fastreg_registration::PointCloud> {
    let arg = path.to_string_lossy();
    match fastreg_bag::CloudRef::parse(&arg) {
        Some(r) => Ok(r.map_err(anyhow::Error::msg)?.read()?.0),
        None => Ok(fastreg_registration::io::read(path)?.0),
    }
}
