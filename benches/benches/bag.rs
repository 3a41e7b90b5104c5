//! ROS 2 bag decoding: a 100-frame bag of real KITTI scans (one PointCloud2 topic, the six scans of
//! the reference folder in turn), written by `ros2bag.py` (the Python `rosbags` library) in each
//! field layout and rewritten with zstd and lz4 chunks by the Python `mcap` writer, read through
//! `fastreg_bag::FrameReader` into clouds (what ingest does). Reports clouds per second and MB/s of
//! bag, the median of alternating rounds.
//!
//! `cargo bench -p fastreg-benches --bench bag [-- ROUNDS]` (needs `FASTREG_REFERENCE` and
//! `pip install rosbags mcap mcap-ros2-support numpy lz4 zstandard`)

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use fastreg_bag::{FrameReader, Plan, Selection};

const FRAMES: usize = 100;

fn python(args: &[&str]) {
    let out = Command::new("python3").args(args).output().expect("python3");
    assert!(out.status.success(), "python3 {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn make_bags(tool: &Path, real: &Path, dir: &Path) -> Vec<(String, PathBuf)> {
    let scans: Vec<String> =
        (0..FRAMES).map(|i| real.join(format!("kitti-ppp/{:06}.bin", i % 6)).display().to_string()).collect();
    let mut bags = Vec::new();
    for layout in ["plain", "f64", "padded"] {
        let out = dir.join(layout);
        let topic = format!("/lidar={}", scans.join(","));
        let t = tool.display().to_string();
        let o = out.display().to_string();
        python(&[&t, "write", &o, "--topic", &topic, "--layout", layout, "--rate-hz", "10"]);
        bags.push((format!("{layout}, uncompressed"), out.join(format!("{layout}.mcap"))));
    }
    let plain = bags[0].1.display().to_string();
    for mode in ["zstd", "lz4"] {
        let out = dir.join(format!("plain-{mode}.mcap"));
        fastreg_testkit::rewrite_bag(Path::new(&plain), &out, mode, 4 << 20);
        bags.push((format!("plain, {mode} chunks"), out));
    }
    bags
}

/// Plans the bag (one pass: headers and poses), then reads every frame into clouds (the second
/// pass); returns both passes' seconds and the points read.
fn read_all(bag: &Path) -> (f64, f64, usize) {
    let t = Instant::now();
    let plan = Plan::build(bag, &Selection::default()).expect("plan");
    let planned = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let n = plan.frames.len();
    assert_eq!(n, FRAMES);
    let mut r = FrameReader::new(Arc::new(plan));
    let mut points = 0;
    for k in 0..n {
        for c in r.frame(k).expect("frame").into_iter().flatten() {
            points += c.expect("cloud").0.len();
        }
    }
    (planned, t.elapsed().as_secs_f64(), points)
}

fn main() {
    let rounds: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(3);
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let dir = std::env::temp_dir().join(format!("fastreg-bench-bag-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bags = make_bags(&tool, &real, &dir);
    let mut plans: Vec<Vec<f64>> = vec![Vec::new(); bags.len()];
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); bags.len()];
    let mut points = vec![0; bags.len()];
    // alternate the bags round by round, so that a noisy moment hits all of them alike
    for _ in 0..rounds {
        for (i, (_, b)) in bags.iter().enumerate() {
            let (plan, s, p) = read_all(b);
            plans[i].push(plan);
            times[i].push(s);
            points[i] = p;
        }
    }
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    println!("bag decoding, {FRAMES} clouds of real KITTI scans, median of {rounds} rounds ({cpu}, one thread)");
    println!("| bag | size (MB) | plan pass (s) | read pass (s) | clouds/s | MB/s | points/s (M) |");
    println!("|---|---|---|---|---|---|---|");
    let median = |v: &[f64]| {
        let mut t = v.to_vec();
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    for (i, (name, b)) in bags.iter().enumerate() {
        let (p, s) = (median(&plans[i]), median(&times[i]));
        let mb = std::fs::metadata(b).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
        println!(
            "| {name} | {mb:.0} | {p:.2} | {s:.2} | {:.0} | {:.0} | {:.1} |",
            FRAMES as f64 / s,
            mb / s,
            points[i] as f64 / s / 1e6
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
