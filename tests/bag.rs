//! ROS 2 bags through the fleet: bags written from the real scans by an independent writer
//! (`ros2bag.py`, the Python `rosbags` library) in every field layout are replayed by `fleet up`,
//! and its recordings are read back by independent readers (the Python `mcap` and
//! `mcap-ros2-support` packages): every message decodes and the fused poses match the bag's
//! odometry.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

/// Decodes every message of a recording with `mcap-ros2-support` (a message that does not decode
/// raises) and prints the pair estimates, fused poses and ground truth as JSON.
const DUMP: &str = r#"
import sys, json
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
out = {"counts": {}, "pairs": [], "poses": [], "truth": []}
def pose(p):
    return [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
with open(sys.argv[1], "rb") as f:
    for schema, channel, message, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        out["counts"][channel.topic] = out["counts"].get(channel.topic, 0) + 1
        if channel.topic == "/fastreg/pairs":
            out["pairs"].append({"frame": m.frame, "source": m.source_agent, "target": m.target_agent, "status": m.status,
                                 "confidence": m.confidence, "estimate": pose(m.target_from_source)})
        elif channel.topic == "/fastreg/poses":
            out["poses"].append({"frame": m.frame, "agent": m.agent, "status": m.status, "confidence": m.confidence,
                                 "ego_from_agent": pose(m.ego_from_agent)})
        elif channel.topic == "/fastreg/ground_truth":
            for t in m.transforms:
                q, r = t.transform.translation, t.transform.rotation
                out["truth"].append({"child": t.child_frame_id, "pose": [q.x, q.y, q.z, r.x, r.y, r.z, r.w]})
print(json.dumps(out))
"#;

fn python(args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new("python3").args(args).output().expect("python3 runs");
    assert!(out.status.success(), "python3 {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The real pair's ground truth `target_from_source` as 12 row-major numbers.
fn real_truth(real: &Path) -> String {
    let t = std::fs::read_to_string(real.join("kitti-ppp/target_from_source_000005_to_000000.txt")).expect("truth");
    t.split_whitespace().take(12).collect::<Vec<_>>().join(" ")
}

/// A bag of `frames` frames at 2 Hz: `/veh_a/lidar` = scan 000000, `/veh_b/lidar` = scan 000005,
/// with odometry for both (veh_a at the origin, veh_b at the real pair's ground truth).
fn real_bag(tool: &Path, real: &Path, dir: &Path, layout: &str, nan_rows: f64, frames: usize) -> PathBuf {
    let scan = |n: &str| vec![real.join(format!("kitti-ppp/{n}.bin")).display().to_string(); frames].join(",");
    let (a, b) = (dir.join("a.txt"), dir.join("b.txt"));
    std::fs::write(&a, "1 0 0 0 0 1 0 0 0 0 1 0\n".repeat(frames)).expect("odometry");
    std::fs::write(&b, format!("{}\n", real_truth(real)).repeat(frames)).expect("odometry");
    let out = dir.join(layout);
    python(&[
        tool.as_os_str(),
        "write".as_ref(),
        out.as_os_str(),
        "--topic".as_ref(),
        format!("/veh_a/lidar={}", scan("000000")).as_ref(),
        "--topic".as_ref(),
        format!("/veh_b/lidar={}", scan("000005")).as_ref(),
        "--rate-hz".as_ref(),
        "2".as_ref(),
        "--layout".as_ref(),
        layout.as_ref(),
        "--nan-rows".as_ref(),
        nan_rows.to_string().as_ref(),
        "--odom".as_ref(),
        format!("/veh_a/odom={}", a.display()).as_ref(),
        "--odom".as_ref(),
        format!("/veh_b/odom={}", b.display()).as_ref(),
    ]);
    out.join(format!("{layout}.mcap"))
}

fn pose7(v: &serde_json::Value) -> fastreg_registration::Pose {
    let n: Vec<f64> = v.as_array().expect("pose").iter().map(|x| x.as_f64().expect("number")).collect();
    let q = nalgebra_quat(n[6], n[3], n[4], n[5]);
    fastreg_registration::Pose::from_parts(nalgebra::Translation3::new(n[0], n[1], n[2]), q)
}

fn nalgebra_quat(w: f64, x: f64, y: f64, z: f64) -> nalgebra::UnitQuaternion<f64> {
    nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
}

/// `fleet up --record` on a bag of the real pair in every field layout: ingest reads the bag, the
/// fleet registers and tracks veh_b against veh_a, and the recording (read back in Python) has every
/// topic, with fused poses and ground truth that match the bag's odometry.
#[test]
fn fleet_up_replays_bags_in_every_layout_and_records_poses_that_match_the_odometry() {
    use fastreg_registration::metrics::{rotation_error_deg, translation_error};
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let truth = fastreg_registration::transform::parse(&real_truth(&real)).expect("truth");
    let d = common::temp_dir("bag-fleet");
    for (layout, nan) in [("plain", 0.0), ("f64", 0.0), ("padded", 0.01)] {
        let bag = real_bag(&tool, &real, &d, layout, nan, 3);
        let prefix = format!("bag{layout}{}_", std::process::id());
        let _leftovers = common::Leftovers(vec![prefix.clone()]);
        let idle = ["--idle-exit-s", "3"];
        let source = format!("mcap:{}", bag.display());
        let file = d.join(format!("{layout}.toml"));
        common::FleetToml::new(&prefix, &fastreg_testkit::shipped_weights())
            .process("fusion", "fastreg-fusion", &["--ego", "0", idle[0], idle[1]])
            .process("matcher", "fastreg-matcher", &["--ego", "0", "--global-deadline-ms", "0", idle[0], idle[1]])
            .process("encoder", "fastreg-encoder", &idle)
            .delay(0.3)
            .process("ingest", "fastreg-ingest", &["--source", &source, "--frames", "0", "--start-delay-s", "2"])
            .restart("never")
            .write(&file);
        let rec = d.join(format!("{layout}-rec.mcap"));
        let logs = d.join(format!("{layout}-logs"));
        let token = fastreg_messages::ipc::new_token();
        let mut up = common::fleet_up(&file, &logs, &token, &["--record".as_ref(), rec.as_os_str()]);
        let t = std::time::Instant::now();
        let status = loop {
            if let Some(s) = up.try_wait().expect("wait") {
                break s;
            }
            assert!(t.elapsed().as_secs() < 120, "fleet up did not finish; logs in {}", logs.display());
            std::thread::sleep(std::time::Duration::from_millis(200));
        };
        assert!(status.success(), "{layout}: fleet up {status}; logs in {}", logs.display());
        assert!(fastreg_bag::record::layout_path(&rec).is_file(), "the Foxglove layout");
        // the independent reader decodes every message of the recording
        let listed = python(&[tool.as_os_str(), "read".as_ref(), rec.as_os_str()]);
        assert!(
            listed.contains("sensor_msgs/msg/PointCloud2") && listed.contains("tf2_msgs/msg/TFMessage"),
            "{listed}"
        );
        let dump: serde_json::Value =
            serde_json::from_str(&python(&["-c".as_ref(), DUMP.as_ref(), rec.as_os_str()])).expect("json");
        let counts = &dump["counts"];
        for topic in [
            "/fastreg/agent_0/cloud",
            "/fastreg/agent_1/cloud",
            "/fastreg/agent_0/keypoints",
            "/fastreg/inliers",
            "/fastreg/pairs",
            "/fastreg/poses",
            "/tf",
            "/fastreg/ground_truth",
        ] {
            assert!(counts[topic].as_u64().is_some_and(|n| n > 0), "{layout}: no {topic} in {counts}");
        }
        // every registered or tracked fused pose of veh_b is right against the odometry
        let reported: Vec<&serde_json::Value> = dump["poses"]
            .as_array()
            .expect("poses")
            .iter()
            .filter(|p| p["agent"] == 1 && (p["status"] == "registered" || p["status"] == "tracked"))
            .collect();
        assert!(!reported.is_empty(), "{layout}: no registered or tracked pose: {}", dump["poses"]);
        for p in &reported {
            let e = pose7(&p["ego_from_agent"]);
            let (te, re) = (translation_error(&e, &truth), rotation_error_deg(&e, &truth));
            assert!(te < 0.6 && re < 5.0, "{layout}: frame {}: TE {te:.3} m, RE {re:.2}°", p["frame"]);
            assert!(p["confidence"].as_f64().is_some_and(|c| (0.0..=1.0).contains(&c)), "{p}");
        }
        // the recorded ground truth is the odometry's
        let gt = dump["truth"].as_array().expect("truth");
        assert!(gt.iter().any(|t| t["child"] == "ground_truth/agent_1"));
        for t in gt.iter().filter(|t| t["child"] == "ground_truth/agent_1") {
            assert!(translation_error(&pose7(&t["pose"]), &truth) < 1e-3, "{t}");
        }
    }
    std::fs::remove_dir_all(&d).ok();
}

/// `register` on two clouds of a bag (`BAG.mcap:TOPIC:INDEX`) registers the real pair, and its
/// `--record` output decodes in Python; `info` lists the bag's topics and layouts.
#[test]
fn register_and_info_read_bag_clouds() {
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let d = common::temp_dir("bag-register");
    let bag = real_bag(&tool, &real, &d, "f64", 0.0, 2);
    let b = bag.display().to_string();
    let truth = d.join("truth.txt");
    std::fs::write(&truth, real_truth(&real)).expect("truth");
    let rec = d.join("pair.mcap");
    let out = common::run(
        "fastreg",
        &[
            "register",
            &format!("{b}:/veh_b/lidar:1"),
            &format!("{b}:/veh_a/lidar"),
            "--gt",
            &truth.display().to_string(),
            "--json",
            "--record",
            &rec.display().to_string(),
        ],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["success"], true, "{v}");
    let listed = python(&[tool.as_os_str(), "read".as_ref(), rec.as_os_str()]);
    for topic in ["/fastreg/agent_0/cloud", "/fastreg/agent_1/keypoints", "/fastreg/inliers", "/fastreg/pairs", "/tf"] {
        assert!(listed.contains(topic), "{topic} not in {listed}");
    }
    let out = common::run("fastreg", &["info", &b, "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let topics = v[0]["topics"].as_array().expect("topics");
    assert_eq!(topics.len(), 4, "{v}");
    assert!(topics.iter().any(|t| t["topic"] == "/veh_a/lidar"
        && t["messages"] == 2
        && t["layout"].as_str().is_some_and(|l| l.contains("x FLOAT64@0") && l.contains("intensity UINT16@24"))));
    // a message the bag does not have
    let out = common::run("fastreg", &["info", &format!("{b}:/veh_a/lidar:9")]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/veh_a/lidar has 2 messages: there is no message 9"), "{err}");
    std::fs::remove_dir_all(&d).ok();
}

/// Bad bags into ingest: a malformed cloud is skipped with a warning naming its topic and message
/// index while the other agent goes on; a truncated bag publishes the frames before the cut; a
/// topic that is not in the bag is a configuration error (`EX_CONFIG`) naming it.
#[test]
fn ingest_names_bad_messages_and_keeps_the_other_agents() {
    use fastreg_bag::ros::{Header, PointCloud2};
    use fastreg_registration::{Point, PointCloud};
    let d = common::temp_dir("bag-bad");
    let path = d.join("bad.mcap");
    // a chunk per message or two, so that a cut leaves whole chunks before it
    let mut rec = fastreg_bag::Recorder::with_chunk_size(&path, Some(16 << 10)).expect("create");
    let c = PointCloud::new((0..2000).map(|i| Point::new((i % 50) as f32, (i / 50) as f32, 0.5, 0.0)).collect());
    for k in 0..3i64 {
        let t = 1_700_000_000_000_000_000 + k * 100_000_000;
        rec.cloud(0, t, &c).expect("cloud");
        let mut bytes = fastreg_bag::cloud::encode_cloud(Header { stamp_ns: t, frame_id: "agent_1".into() }, &c);
        if k == 1 {
            // a width that disagrees with the data
            let mut m = PointCloud2::decode(&bytes).expect("decodes");
            m.width += 7;
            m.row_step = m.width * m.point_step;
            bytes = m.encode();
        }
        rec.write("/fastreg/agent_1/cloud", fastreg_bag::POINT_CLOUD2, t, &bytes).expect("write");
    }
    rec.finish().expect("finish");
    let prefix = format!("bagbad{}_", std::process::id());
    let _leftovers = common::Leftovers(vec![prefix.clone()]);
    let ingest = |bag: &Path, extra: &[&str]| {
        // the CLI's ingest subcommand: `cargo test` builds the bins of packages with integration
        // tests only, and `fastreg` is one
        let mut c = Command::new(common::bin("fastreg"));
        c.arg("ingest")
            .env(fastreg_messages::ipc::PREFIX_ENV, &prefix)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .args(["--source", &format!("mcap:{}", bag.display()), "--frames", "0", "--rate-hz", "0"])
            .args(["--start-delay-s", "0"])
            .args(extra);
        c.output().expect("ingest runs")
    };
    let out = ingest(&path, &[]);
    let log = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("/fastreg/agent_1/cloud, message 1") && log.contains("data has"), "{log}");
    assert!(log.contains("published=5") && log.contains("unreadable=1"), "{log}");
    // truncated: the frames before the cut still go out
    let bytes = std::fs::read(&path).expect("bag");
    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let out = ingest(&cut, &[]);
    let log = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("truncated") && log.contains("cut.mcap"), "{log}");
    // a topic the bag does not have
    let out = ingest(&path, &["--topics", "/veh_z/lidar=0"]);
    let log = String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(78), "{log}");
    assert!(log.contains("/veh_z/lidar is not in the bag"), "{log}");
    std::fs::remove_dir_all(&d).ok();
}
