use anyhow::{Context, Result};
use fastreg_registration::{Pose, transform};

use crate::cli::{Cli, Command};

mod icp;
mod info;

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Info { files, json } => info::run(&files, json),
        Command::Icp(a) => icp::run(&a),
    }
}

/// A transform given on the command line: a file path, or the numbers themselves.
pub fn parse_pose(arg: &str) -> Result<Pose> {
    let p = std::path::Path::new(arg);
    if p.is_file() {
        Ok(transform::read(p)?)
    } else {
        transform::parse(arg)
            .with_context(|| format!("`{arg}` is neither a readable file nor a transform"))
    }
}

pub fn pose_json(p: &Pose) -> serde_json::Value {
    serde_json::json!(transform::to_rows(p))
}
