//! The fuzz corpora and every crash reproducer, through the same harnesses as the cargo-fuzz
//! targets (`fuzz/targets.rs`): no input may panic. `fuzz/seeds/<target>/` holds each target's
//! hand-made seeds, `fuzz/corpus/<target>/` what fuzzing kept (minimised), and
//! `fuzz/regressions/<target>/` the inputs that once crashed.

use std::path::{Path, PathBuf};

#[path = "../fuzz/targets.rs"]
mod targets;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

fn inputs(kind: &str, target: &str) -> Vec<PathBuf> {
    let dir = fuzz_dir().join(kind).join(target);
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(&dir).into_iter().flatten().flatten().map(|e| e.path()).filter(|p| p.is_file()).collect();
    v.sort();
    v
}

#[test]
fn every_corpus_input_and_crash_reproducer_returns_without_a_panic() {
    for (name, harness) in targets::TARGETS {
        let seeds = inputs("seeds", name);
        assert!(!seeds.is_empty(), "fuzz/seeds/{name} has no inputs");
        for p in seeds.iter().chain(&inputs("corpus", name)).chain(&inputs("regressions", name)) {
            let data = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let run = std::panic::catch_unwind(|| harness(&data));
            assert!(run.is_ok(), "{name}: {} panicked", p.display());
        }
    }
}

/// The hand-made seeds are valid inputs, so that fuzzing starts inside each format.
#[test]
fn the_seeds_parse() {
    let c = fuzz_dir().join("seeds");
    let read = |p: &str| std::fs::read(c.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    let cloud = |p: &str| {
        let name = Path::new(p).file_name().map(PathBuf::from).unwrap_or_default();
        fastreg_registration::io::read_bytes(&name, &read(p)).unwrap_or_else(|e| panic!("{p}: {e}")).0.len()
    };
    assert_eq!(cloud("kitti_bin/64pts.bin"), 64);
    for p in ["pcd/ascii3.pcd", "pcd/binary3.pcd", "pcd/compressed3.pcd", "ply/ascii3.ply"] {
        assert_eq!(cloud(p), 3, "{p}");
    }
    assert_eq!(cloud("ply/be2.ply"), 2);
    assert_eq!(cloud("ply/binary40.ply"), 40);
    let w = fastreg_network::Weights::from_safetensors(&read("safetensors/tiny.safetensors")).expect("safetensors");
    assert_eq!(w.tensors.len(), 2);
    for p in ["pth/tiny.pth", "pth/nested.pth"] {
        let t = fastreg_network::pth::read_pth_bytes(Path::new(p), &read(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
        assert_eq!(t.len(), 3, "{p}");
    }
    let f = fastreg_datasets::codd::CoddFile::from_bytes(Path::new("m7"), read("codd_hdf5/m7v3p2s42.hdf5"))
        .expect("snippet");
    assert!(f.read_frame(0).is_ok_and(|v| v.len() == f.vehicles));
    for p in ["link_frame/features64.bin", "link_frame/features64_f32_gt.bin", "link_frame/hello.bin"] {
        fastreg_messages::wire::decode(&read(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    }
    let text = |p: &str| String::from_utf8(read(p)).unwrap_or_default();
    fastreg_supervisor::FleetFile::from_toml(Path::new("deploy/fleet.toml"), &text("fleet_toml/fleet.toml"))
        .expect("fleet description");
    fastreg_link::config::LinkConfig::from_toml(Path::new("veh-a/link.toml"), &text("fleet_toml/veh-a-link.toml"))
        .expect("link configuration");
    for p in ["transform/rows4x4.txt", "transform/kitti.txt", "transform/kitti12.txt"] {
        fastreg_registration::transform::parse(&text(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    }
    // bags from independent writers (rosbags, and the Python mcap writer's zstd, lz4 and unchunked)
    for p in ["ros2_bag/rosbags-padded.mcap", "ros2_bag/zstd.mcap", "ros2_bag/lz4.mcap", "ros2_bag/unchunked.mcap"] {
        let m = fastreg_bag::read::Messages::from_bytes(Path::new(p), read(p), None);
        let msgs: Vec<_> = m.collect::<Result<_, _>>().unwrap_or_else(|e| panic!("{p}: {e}"));
        assert_eq!(msgs.len(), 4, "{p}");
        let cloud = msgs.iter().find(|m| &*m.channel.schema == fastreg_bag::POINT_CLOUD2).expect("a cloud");
        let (c, info) = fastreg_bag::ros::PointCloud2::decode(&cloud.data).expect("cdr").to_cloud().expect("layout");
        assert_eq!(info.points_in_message, 64, "{p}");
        assert_eq!(c.len() + info.dropped_non_finite, 64, "{p}");
    }
    let cdr = |p: &str| {
        let d = read(p);
        d.split_first().map(|(_, body)| body.to_vec()).unwrap_or_default()
    };
    let (c, _) = fastreg_bag::ros::PointCloud2::decode(&cdr("ros2_cdr/pointcloud2.bin"))
        .expect("cdr")
        .to_cloud()
        .expect("layout");
    assert!(c.len() > 32);
    for (p, t, n) in [
        ("ros2_cdr/odometry.bin", "nav_msgs/msg/Odometry", 1),
        ("ros2_cdr/posestamped.bin", "geometry_msgs/msg/PoseStamped", 1),
        ("ros2_cdr/tfmessage.bin", "tf2_msgs/msg/TFMessage", 2),
    ] {
        let poses = fastreg_bag::ros::PoseType::of_schema(t).expect("pose type").decode(&cdr(p));
        assert_eq!(poses.unwrap_or_else(|e| panic!("{p}: {e}")).len(), n, "{p}");
    }
}

/// This process's peak resident memory (kB), Linux.
fn peak_rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find_map(|l| l.strip_prefix("VmHWM:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// The HDF5 inputs that once made the reader allocate gigabytes (a chunk or frame whose declared size
/// is far beyond the file) are refused with the limit named, before anything that size is allocated.
#[test]
fn hdf5_reproducers_are_refused_without_allocating_their_declared_size() {
    let before = peak_rss_kb();
    for p in inputs("regressions", "codd_hdf5").iter().filter(|p| p.to_string_lossy().contains("oom-")) {
        let data = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let r = fastreg_datasets::codd::CoddFile::from_bytes(p, data).and_then(|f| f.read_frame(0));
        let e = r.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("beyond the file") || e.contains("limit"), "{}: {e}", p.display());
    }
    if let (Some(a), Some(b)) = (before, peak_rss_kb()) {
        assert!(b.saturating_sub(a) < 512 << 10, "peak RSS grew from {a} to {b} kB");
    }
}

/// The link's seeds are frames the current encoder writes (a wire version bump rewrites them:
/// `FASTREG_WRITE_SEEDS=1 cargo test -p fastreg-tests --test fuzz_corpora link_seeds`).
#[test]
fn link_seeds_are_frames_of_the_current_wire_version() {
    use fastreg_messages::wire::{self, Body, Echo, Envelope, Features, Frame, Precision};
    let envelope = Envelope { boot: 7, seq: 3, sent_ns: 1_700_000_000_000_000_000, vehicle: "veh-a".into() };
    let n = fastreg_messages::MIN_KEYPOINTS.max(64);
    let features = |gt: bool| Features {
        agent: 1,
        frame: 12,
        stamps_ns: [1, 2, 3, 4],
        gt_world_from_sensor: gt.then_some([1.0, 0.0, 0.0, 5.0, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 1.0, 0.5]),
        gnss: gt.then_some(([6.1, -2.7, 0.4], 2.0)),
        xyz: (0..n * 3).map(|i| (i as f32 * 0.37).sin() * 30.0).collect(),
        features: (0..n * wire::DIM).map(|i| (i as f32 * 0.013).cos()).collect(),
    };
    let seeds = [
        (
            "link_frame/features64.bin",
            Frame { envelope: envelope.clone(), body: Body::Features(features(false)) },
            Precision::F16,
        ),
        (
            "link_frame/features64_f32_gt.bin",
            Frame { envelope: envelope.clone(), body: Body::Features(features(true)) },
            Precision::F32,
        ),
        (
            "link_frame/hello.bin",
            Frame {
                envelope,
                body: Body::Hello(vec![Echo { vehicle: "veh-b".into(), peer_sent_ns: 10, received_ns: 12 }]),
            },
            Precision::F16,
        ),
    ];
    let dir = fuzz_dir().join("seeds");
    for (p, frame, precision) in seeds {
        let bytes = wire::encode(&frame, precision);
        let decoded = wire::decode(&bytes).unwrap_or_else(|e| panic!("{p}: {e}"));
        assert!(wire::encode(&decoded, precision) == bytes, "{p} re-encodes to itself");
        if std::env::var_os("FASTREG_WRITE_SEEDS").is_some() {
            std::fs::write(dir.join(p), &bytes).unwrap_or_else(|e| panic!("{p}: {e}"));
        }
        let committed = std::fs::read(dir.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
        assert!(committed == bytes, "{p} is not the current encoder's frame (rewrite the seeds)");
    }
}
