//! Test and bench support: where the reference material (`../shared` beside a checkout: real scans,
//! golden tensors, official checkpoints) and the shipped artefacts of this checkout are. Only
//! tests, benches and examples depend on this crate.

use std::path::PathBuf;

/// The workspace root of this checkout.
pub fn workspace() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// A file of the shipped models folder (`models/NAME`).
pub fn shipped(name: &str) -> PathBuf {
    workspace().join("models").join(name)
}

/// The shipped weights, `models/fastreg-sim.safetensors`.
pub fn shipped_weights() -> PathBuf {
    shipped("fastreg-sim.safetensors")
}

/// The reference folder, from the environment variable `FASTREG_REFERENCE`, when it holds the
/// reference data (a relative path would resolve against each test's package folder, not where
/// cargo was started: only a folder with `data/real` counts).
pub fn reference_dir() -> Option<PathBuf> {
    std::env::var_os("FASTREG_REFERENCE").map(PathBuf::from).filter(|p| p.join("data/real").is_dir())
}

/// The reference folder, or `None` with a note on stderr when `FASTREG_REFERENCE` is not set.
/// Under CI (`CI` set) a missing folder is a failure, not a skip.
pub fn reference_or_skip() -> Option<PathBuf> {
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

/// `../shared/tools/ros2bag.py` (an independent ROS 2 bag writer and reader, in Python) when the
/// reference folder and the Python packages it needs (`rosbags`, `mcap`, `mcap-ros2-support`) are
/// there; `None` with a note otherwise. Under CI (`CI` set) a missing one is a failure.
pub fn ros2bag_or_skip() -> Option<PathBuf> {
    let tool = reference_or_skip()?.join("tools/ros2bag.py");
    let ok = tool.is_file()
        && std::process::Command::new("python3")
            .args(["-c", "import rosbags, mcap, mcap_ros2, numpy"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            std::env::var_os("CI").is_none(),
            "the bag tests need python3 with rosbags, mcap, mcap-ros2-support and numpy (pip install rosbags mcap mcap-ros2-support numpy)"
        );
        eprintln!("skipped: python3 with rosbags, mcap and mcap-ros2-support is not installed");
        return None;
    }
    Some(tool)
}

/// Rewrites a bag with the Python `mcap` writer (an independent writer): `zstd`, `lz4` or `none`
/// chunk compression in chunks of about `chunk_bytes`, or `unchunked` (no chunks, index or summary).
pub fn rewrite_bag(src: &std::path::Path, dst: &std::path::Path, mode: &str, chunk_bytes: usize) {
    const REWRITE: &str = r#"
import sys
from mcap.reader import make_reader
from mcap.writer import Writer, CompressionType, IndexType
src, dst, mode, chunk = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
with open(src, "rb") as f, open(dst, "wb") as o:
    if mode == "unchunked":
        w = Writer(o, use_chunking=False, index_types=IndexType.NONE, use_summary_offsets=False, use_statistics=False)
    else:
        w = Writer(o, chunk_size=chunk, compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[mode])
    w.start(profile="ros2")
    schemas, channels = {}, {}
    for schema, channel, message in make_reader(f).iter_messages():
        if schema.id not in schemas:
            schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata)
        w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
    w.finish()
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", REWRITE])
        .arg(src)
        .arg(dst)
        .arg(mode)
        .arg(chunk_bytes.to_string())
        .output()
        .expect("python3 runs");
    assert!(out.status.success(), "rewriting {} ({mode}): {}", src.display(), String::from_utf8_lossy(&out.stderr));
}
