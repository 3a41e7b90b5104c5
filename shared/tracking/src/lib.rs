//! Pair tracking: what the fleet knows about a pair of agents from one frame to the next.
//!
//! A pair is registered globally (FastReg, prior-free) once; later frames start from the track's
//! prediction (the two agents' own lidar odometry, [`odometry`]) and refine it by ICP on the voxelised clouds ([`refine`](mod@refine)), which costs
//! a few milliseconds instead of two encodings and a cross attention. Every estimate, global or
//! tracked, is verified against the clouds and given a calibrated confidence ([`confidence`]); below
//! the threshold it is published as "no registration" with its reason, never as a pose. Global
//! registrations run when a pair has no track, when tracking confidence drops, and on a schedule
//! that catches a drifting track ([`schedule`]).
//!
//! No I/O, logging or timing lives here; the matcher process and the offline replay drive it.

pub mod cloud;
pub mod confidence;
pub mod odometry;
pub mod pair;
pub mod refine;
pub mod replay;
pub mod schedule;

pub use cloud::TrackCloud;
pub use confidence::{ConfidenceModel, Evidence};
pub use odometry::{Odometry, OdometryConfig};
pub use pair::{Abstain, Outcome, PairConfig, PairFrame, PairTracker, Predicted, Status, confirm_start};
pub use refine::{RefineConfig, Refined, SourcePoints, refine};
pub use schedule::{Apart, Schedule, Want};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Registration(#[from] fastreg_registration::Error),
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;
