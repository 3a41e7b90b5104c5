//! A procedural multi-vehicle lidar simulator faithful to how CODD was made (spec §9).

pub mod bvh;
pub mod lidar;
pub mod mesh;
pub mod snippet;
pub mod town;
