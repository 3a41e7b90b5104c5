#![allow(dead_code)] // each fuzz target uses one harness

//! One harness per parser: each takes arbitrary bytes and must return (an error is fine) without a
//! panic, an abort or unbounded memory. The cargo-fuzz targets call these, and the regression test
//! in `tests/fuzz_corpora.rs` runs them over the committed corpora and crash reproducers.

use std::path::Path;

/// A harness: arbitrary bytes in, nothing out.
pub type Harness = fn(&[u8]);

/// The parsers, by the name of their fuzz target.
pub const TARGETS: [(&str, Harness); 11] = [
    ("kitti_bin", kitti_bin),
    ("pcd", pcd),
    ("ply", ply),
    ("safetensors", safetensors),
    ("pth", pth),
    ("codd_hdf5", codd_hdf5),
    ("link_frame", link_frame),
    ("fleet_toml", fleet_toml),
    ("transform", transform),
    ("ros2_bag", ros2_bag),
    ("ros2_cdr", ros2_cdr),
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

/// A ROS 2 bag (MCAP): every record read front to back, each message decoded as its schema says.
pub fn ros2_bag(data: &[u8]) {
    // 16 MiB per record or chunk: the production limit (256 MiB) scales a decompression bomb's
    // cost, not its outcome (refused once the limit is passed)
    let m = fastreg_bag::read::Messages::from_bytes(Path::new("fuzz.mcap"), data.to_vec(), None)
        .with_record_limit(16 << 20);
    for msg in m.take(256) {
        let Ok(msg) = msg else { break };
        message(&msg.channel.schema, &msg.data);
    }
}

/// One ROS 2 message in CDR; the first byte picks the type (PointCloud2, Odometry, PoseStamped, TF).
pub fn ros2_cdr(data: &[u8]) {
    let Some((&kind, body)) = data.split_first() else { return };
    let schema = [
        "sensor_msgs/msg/PointCloud2",
        "nav_msgs/msg/Odometry",
        "geometry_msgs/msg/PoseStamped",
        "tf2_msgs/msg/TFMessage",
    ];
    message(schema[kind as usize % schema.len()], body);
}

fn message(schema: &str, data: &[u8]) {
    if schema == fastreg_bag::POINT_CLOUD2 {
        if let Ok(c) = fastreg_bag::ros::PointCloud2::decode(data) {
            let _ = c.to_cloud();
        }
    } else if let Some(t) = fastreg_bag::ros::PoseType::of_schema(schema) {
        let _ = t.decode(data);
    }
}
