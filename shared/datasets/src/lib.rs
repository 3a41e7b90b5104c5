//! Data for FastReg: a CODD-like multi-vehicle lidar simulator, and the CODD reader and writer with
//! the paper's pair protocol (semantics §9).

pub mod codd;
pub mod kitti;
pub mod sim;
pub mod split;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {what}")]
    File { path: PathBuf, what: String },
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error(transparent)]
    Registration(#[from] fastreg_registration::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
