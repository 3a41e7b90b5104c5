//! Pose fusion: every agent's pose in the ego frame from many noisy pairwise registrations.
//!
//! - [`graph`]: a per-frame pose graph over agents; Gauss-Newton on SE(3) with a robust kernel, the
//!   ego fixed at the identity; edges weighted by their information.
//! - [`cycles`]: triangle cycle consistency, which flags edges a robust kernel alone cannot (two
//!   agents joined by a single wrong edge).
//! - [`filter`]: per-agent constant-velocity filtering over SE(3) that bridges frames where
//!   registration failed, rejects jumps, and carries a covariance.

pub mod cycles;
pub mod filter;
pub mod fleet;
pub mod graph;
pub mod lie;

pub use filter::{AgentFilter, FilterConfig, TrackStatus};
pub use fleet::{AgentState, FleetFusion, FrameReport, PairEstimate, merge_clouds};
pub use graph::{Edge, EdgeVerdict, FusedPose, PoseGraph, Solution, SolveConfig};
