#![allow(dead_code)] // each fuzz target uses one harness

//! One harness per parser: each takes arbitrary bytes and must return (an error is fine) without a
//! panic, an abort or unbounded memory. The cargo-fuzz targets call these, and the regression test
//! in `tests/fuzz_corpora.rs` runs them over the committed corpora and crash reproducers.

use std::path::Path;

/// A harness: arbitrary bytes in, nothing out.
pub type Harness = fn(&[u8]);

/// The parsers, by the name of their fuzz target.
pub const TARGETS: [(&str, Harness); 9] = [
    ("kitti_bin", kitti_bin),
    ("pcd", pcd),
    ("ply", ply),
    ("safetensors", safetensors),
    ("pth", pth),
    ("codd_hdf5", codd_hdf5),
    ("link_frame", link_frame),
    ("fleet_toml", fleet_toml),
    ("transform", transform),
];

fn cloud(name: &str, data: &[u8]) {
    let _ = fastreg_registration::io::read_bytes(Path::new(name), data);
}

pub fn kitti_bin(data: &[u8]) {
    cloud("fuzz.bin", data);
}

pub fn pcd(data: &[u8]) {
    cloud("fuzz.pcd", data);
}

pub fn ply(data: &[u8]) {
    cloud("fuzz.ply", data);
}

/// Parsed weights are also checked against the architecture, as loading does.
pub fn safetensors(data: &[u8]) {
    if let Ok(w) = fastreg_network::Weights::from_safetensors(data) {
        let _ = fastreg_network::Network::from_weights(&w);
    }
}

pub fn pth(data: &[u8]) {
    let _ = fastreg_network::pth::read_pth_bytes(Path::new("fuzz.pth"), data);
}

/// A snippet is opened and its first two frames are read.
pub fn codd_hdf5(data: &[u8]) {
    if let Ok(f) = fastreg_datasets::codd::CoddFile::from_bytes(Path::new("fuzz.hdf5"), data.to_vec()) {
        for frame in 0..f.frames.min(2) {
            let _ = f.read_frame(frame);
        }
    }
}

pub fn link_frame(data: &[u8]) {
    let _ = fastreg_messages::wire::decode(data);
}

/// The fleet description and the link configuration (both TOML).
pub fn fleet_toml(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = fastreg_supervisor::FleetFile::from_toml(Path::new("fuzz/fleet.toml"), text);
        let _ = fastreg_link::config::LinkConfig::from_toml(Path::new("fuzz/link.toml"), text);
    }
}

/// Transform files (4×4 or 3×4 rows, KITTI's 12 numbers).
pub fn transform(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = fastreg_registration::transform::parse(text);
    }
}
