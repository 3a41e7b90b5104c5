//! A procedural multi-vehicle lidar simulator faithful to how CODD was made (spec §9).

pub mod bvh;
pub mod lidar;
pub mod mesh;
pub mod snippet;
pub mod town;

use town::TownStyle;

/// Which towns (maps) a split uses. Train, validation and test never share a map; every split mixes
/// styles (map `m` has style `m mod 8` and town seed `m`).
pub fn split_maps(split: &str) -> Option<Vec<u32>> {
    match split {
        "train" => Some((1..=16).collect()),
        "val" | "validation" => Some((17..=20).collect()),
        "test" => Some((21..=24).collect()),
        _ => None,
    }
}

/// The style of map `m`.
pub fn map_style(m: u32) -> TownStyle {
    TownStyle::ALL[m as usize % TownStyle::ALL.len()]
}

/// Half size (m) of every generated town.
pub const TOWN_HALF: f64 = 300.0;
