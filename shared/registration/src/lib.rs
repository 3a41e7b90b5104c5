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
