//! The non-learned half of FastReg (Arnold et al., RA-L 2022): point clouds and their file formats,
//! voxel downsampling, spatial search, farthest point sampling, Procrustes, RANSAC, ICP and the
//! evaluation metrics. No logging and no IPC live here; every function is a pure computation whose
//! exact semantics follow `docs/semantics.md` (cited as "semantics §n").

pub mod cloud;
pub mod error;
pub mod fps;
pub mod icp;
pub mod io;
pub mod metrics;
pub mod pool;
pub mod procrustes;
pub mod ransac;
pub mod rng;
pub mod search;
pub mod transform;
pub mod voxel;

pub use cloud::{Point, PointCloud};
pub use error::{Error, Result};
pub use icp::{IcpConfig, IcpMethod, IcpResult, icp};
pub use ransac::{RansacConfig, RegistrationResult, ransac};
pub use search::{AnyNearest, BruteForce, KdIndex, NearestSearch};
pub use transform::Pose;

/// The folder of reference material (`../shared` beside a checkout: real scans, golden tensors, official
/// checkpoints), from the environment variable `FASTREG_REFERENCE`. Tests that need it use this.
pub fn reference_dir() -> Option<std::path::PathBuf> {
    // a relative path would resolve against each test's package folder, not where cargo was started:
    // only a folder that holds the reference data counts
    std::env::var_os("FASTREG_REFERENCE").map(std::path::PathBuf::from).filter(|p| p.join("data/real").is_dir())
}

/// For tests: the reference folder, or `None` with a note on stderr when `FASTREG_REFERENCE` is not set.
/// Under CI (`CI` set) a missing folder is a failure, not a skip.
pub fn reference_or_skip() -> Option<std::path::PathBuf> {
    let dir = reference_dir();
    if dir.is_none() {
        assert!(
            std::env::var_os("CI").is_none(),
            "FASTREG_REFERENCE is not set or not the reference folder: CI must point it at ../shared (an absolute path)"
        );
        eprintln!("skipped: FASTREG_REFERENCE is not set to the reference folder (FASTREG_REFERENCE=$PWD/../shared)");
    }
    dir
}
