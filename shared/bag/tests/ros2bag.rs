//! Bags written by an independent writer (`ros2bag.py`: the Python `rosbags` library; recompressed
//! by the Python `mcap` library) from the real scans, in every field layout, read back here.

use std::path::{Path, PathBuf};
use std::process::Command;

use fastreg_bag::plan::{FrameReader, Plan, PoseTopic, Selection};
use fastreg_bag::read::{Messages, topics};
use fastreg_registration::io;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fastreg-bag-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn run(cmd: &mut Command) {
    let out = cmd.output().expect("python3 runs");
    assert!(out.status.success(), "{cmd:?}: {}", String::from_utf8_lossy(&out.stderr));
}

/// A two-vehicle bag of real scans: `/veh_a/lidar` = 000000, 000001; `/veh_b/lidar` = 000005,
/// 000004; odometry for veh_b from `poses`.
fn write_bag(tool: &Path, real: &Path, dir: &Path, layout: &str, nan_rows: f64) -> PathBuf {
    let kitti = real.join("kitti-ppp");
    let f = |n: &str| kitti.join(format!("{n}.bin")).display().to_string();
    let poses = dir.join("b.txt");
    std::fs::write(&poses, "1 0 0 10 0 1 0 0 0 0 1 0\n1 0 0 11 0 1 0 0 0 0 1 0\n").expect("poses");
    let out = dir.join(layout);
    run(Command::new("python3").arg(tool).args(["write"]).arg(&out).args([
        "--topic",
        &format!("/veh_a/lidar={},{}", f("000000"), f("000001")),
        "--topic",
        &format!("/veh_b/lidar={},{}", f("000005"), f("000004")),
        "--layout",
        layout,
        "--nan-rows",
        &nan_rows.to_string(),
        "--odom",
        &format!("/veh_b/odom={}", poses.display()),
    ]));
    out.join(format!("{layout}.mcap"))
}

#[test]
fn every_layout_reads_as_the_scans_with_ground_truth() {
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let dir = tmp("layouts");
    let scan = |n: &str| io::read(real.join(format!("kitti-ppp/{n}.bin"))).expect("scan").0;
    let (a0, b0) = (scan("000000"), scan("000005"));
    for (layout, nan) in [("plain", 0.0), ("f64", 0.0), ("padded", 0.02)] {
        let bag = write_bag(&tool, &real, &dir, layout, nan);
        let plan = Plan::build(&bag, &Selection::default()).expect("plan");
        assert_eq!(plan.agents.iter().map(|a| a.topic.as_str()).collect::<Vec<_>>(), ["/veh_a/lidar", "/veh_b/lidar"]);
        assert_eq!(plan.agents.iter().map(|a| a.agent).collect::<Vec<_>>(), [0, 1]);
        assert_eq!(plan.frames.len(), 2, "{layout}");
        assert_eq!(plan.period_ns, 100_000_000);
        assert!(plan.bad.is_empty() && plan.truncated.is_none());
        // veh_b's odometry (child frame veh_b/lidar) is its ground truth; veh_a has none
        assert!(plan.poses[0].is_none());
        let gt = plan.pose(1, plan.frames[1].stamp_ns()).expect("veh_b ground truth");
        assert!((gt.translation.x - 11.0).abs() < 1e-9, "{gt:?}");
        let mut r = FrameReader::new(std::sync::Arc::new(plan));
        let f0 = r.frame(0).expect("frame 0");
        let (a, ai) = f0[0].clone().expect("veh_a in frame 0").expect("veh_a decodes");
        let (b, bi) = f0[1].clone().expect("veh_b in frame 0").expect("veh_b decodes");
        assert_eq!(ai.points_in_message, a0.len());
        if nan == 0.0 {
            assert_eq!(ai.dropped_non_finite, 0);
            assert_eq!(a.len(), a0.len());
            assert_eq!(b.len(), b0.len());
            for (p, q) in a.points.iter().zip(&a0.points).chain(b.points.iter().zip(&b0.points)) {
                assert_eq!((p.x, p.y, p.z), (q.x, q.y, q.z), "{layout}");
            }
        } else {
            // the NaN rows are dropped and counted, the other rows are the scan's
            assert!(bi.dropped_non_finite > b0.len() / 100, "{bi:?}");
            assert_eq!(b.len() + bi.dropped_non_finite, b0.len());
        }
        // frames read in order, and again from the start
        assert!(r.frame(1).expect("frame 1").iter().all(|c| c.as_ref().is_some_and(|c| c.is_ok())));
        assert_eq!(r.frame(0).expect("frame 0 again")[0].clone().expect("a").expect("a").0.len(), a.len());
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn compressed_chunked_and_unindexed_bags_read_alike() {
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let dir = tmp("compression");
    let bag = write_bag(&tool, &real, &dir, "plain", 0.0);
    let reference: Vec<(String, Vec<u8>)> = Messages::open(&bag, None)
        .expect("open")
        .map(|m| m.map(|m| (m.channel.topic.to_string(), m.data)))
        .collect::<Result<_, _>>()
        .expect("reads");
    assert_eq!(reference.len(), 6);
    for mode in ["zstd", "lz4", "none", "unchunked"] {
        let out = dir.join(format!("{mode}.mcap"));
        fastreg_testkit::rewrite_bag(&bag, &out, mode, 1 << 20);
        let got: Vec<(String, Vec<u8>)> = Messages::open(&out, None)
            .expect("open")
            .map(|m| m.map(|m| (m.channel.topic.to_string(), m.data)))
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("{mode}: {e}"));
        assert!(got == reference, "{mode}: the messages differ");
        if mode == "zstd" {
            let small = std::fs::metadata(&out).expect("size").len();
            assert!(small < std::fs::metadata(&bag).expect("size").len(), "zstd did not compress");
        }
        let t = topics(&out).expect("topics");
        assert_eq!(t.iter().map(|t| t.messages).collect::<Vec<_>>(), [2, 2, 2], "{mode}: {t:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_bags_say_what_and_where() {
    let Some(tool) = fastreg_testkit::ros2bag_or_skip() else { return };
    let real = tool.parent().and_then(Path::parent).expect("reference").join("data/real");
    let dir = tmp("bad");
    let bag = write_bag(&tool, &real, &dir, "plain", 0.0);
    let bytes = std::fs::read(&bag).expect("bag");
    // truncated in the middle of veh_b's second cloud: the frames before it still plan
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).expect("write");
    let plan = Plan::build(&cut, &Selection::default()).expect("a truncated bag plans up to the cut");
    let why = plan.truncated.clone().expect("truncation reported");
    assert!(why.contains("truncated") && why.contains("after message") && why.contains("cut.mcap"), "{why}");
    assert!(!plan.frames.is_empty());
    let err = Messages::open(&cut, None).expect("open").find_map(Result::err).expect("an error at the cut");
    assert!(err.to_string().contains("truncated"), "{err}");
    // not a bag at all
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"this is no mcap file at all").expect("write");
    let e = Plan::build(&junk, &Selection::default()).expect_err("junk");
    assert!(e.to_string().contains("junk.mcap"), "{e}");
    // a topic that is not in the bag, and one that is not a cloud
    let sel = Selection { clouds: vec![("/veh_c/lidar".into(), 2)], poses: vec![] };
    let e = Plan::build(&bag, &sel).expect_err("missing topic").to_string();
    assert!(e.contains("/veh_c/lidar is not in the bag") && e.contains("/veh_a/lidar"), "{e}");
    let sel = Selection { clouds: vec![("/veh_b/odom".into(), 0)], poses: vec![] };
    let e = Plan::build(&bag, &sel).expect_err("odometry as a cloud").to_string();
    assert!(e.contains("nav_msgs/msg/Odometry"), "{e}");
    let sel = Selection { clouds: vec![], poses: vec!["/veh_a/lidar=0".parse::<PoseTopic>().expect("parses")] };
    let e = Plan::build(&bag, &sel).expect_err("a cloud as poses").to_string();
    assert!(e.contains("pose topic /veh_a/lidar"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_cloud_names_its_topic_and_index_and_the_other_agents_go_on() {
    use fastreg_bag::ros::{Header, PointCloud2};
    use fastreg_registration::{Point, PointCloud};
    let dir = tmp("badcloud");
    let path = dir.join("x.mcap");
    let mut rec = fastreg_bag::Recorder::create(&path).expect("create");
    let c = PointCloud::new((0..100).map(|i| Point::new(i as f32, 1.0, 2.0, 0.0)).collect());
    for k in 0..2i64 {
        let t = 1_700_000_000_000_000_000 + k * 100_000_000;
        rec.cloud(0, t, &c).expect("cloud");
        if k == 0 {
            rec.cloud(1, t, &c).expect("cloud");
        } else {
            // width says 200 points, data holds 100
            let bytes = fastreg_bag::cloud::encode_cloud(Header { stamp_ns: t, frame_id: "agent_1".into() }, &c);
            let mut m = PointCloud2::decode(&bytes).expect("decodes");
            m.width = 200;
            m.row_step = 200 * 16;
            rec.write("/fastreg/agent_1/cloud", fastreg_bag::POINT_CLOUD2, t, &m.encode()).expect("write");
        }
    }
    rec.finish().expect("finish");
    let plan = Plan::build(&path, &Selection::default()).expect("plan");
    assert_eq!(plan.frames.len(), 2);
    let mut r = FrameReader::new(std::sync::Arc::new(plan));
    let f1 = r.frame(1).expect("frame 1");
    assert_eq!(f1[0].clone().expect("agent 0").expect("agent 0 decodes").0.len(), 100);
    let e = f1[1].clone().expect("agent 1 is in the frame").expect_err("agent 1's cloud is malformed");
    assert!(e.contains("/fastreg/agent_1/cloud, message 1") && e.contains("data has 1600 bytes"), "{e}");

    // a channel in an encoding other than CDR
    let other = dir.join("json.mcap");
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(std::fs::File::create(&other).expect("file")))
        .expect("writer");
    let s = w.add_schema(fastreg_bag::POINT_CLOUD2, "ros2msg", b"").expect("schema");
    let ch = w.add_channel(s, "/lidar", "json", &Default::default()).expect("channel");
    let h = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&h, b"{}").expect("message");
    w.finish().expect("finish");
    let e = Plan::build(&other, &Selection::default()).expect_err("json").to_string();
    assert!(e.contains("/lidar") && e.contains("`json`"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Ground truth from a TF topic (a named child frame, or the cloud's own frame by default) and from a
/// PoseStamped topic named for an agent, interpolated to the clouds' stamps.
#[test]
fn tf_and_pose_stamped_topics_give_ground_truth() {
    use fastreg_bag::cdr::Writer;
    use fastreg_bag::ros::{Header, encode_tf};
    use fastreg_registration::{Point, PointCloud, Pose};
    let dir = tmp("poses");
    let path = dir.join("p.mcap");
    let mut rec = fastreg_bag::Recorder::create(&path).expect("create");
    let c = PointCloud::new((0..10).map(|i| Point::new(i as f32, 0.0, 0.0, 0.0)).collect());
    let t0 = 1_700_000_000_000_000_000i64;
    let at = |x: f64| Pose::translation(x, 0.0, 0.0);
    for k in 0..3i64 {
        let t = t0 + k * 100_000_000;
        for (topic, frame) in [("/veh_a/points", "veh_a/lidar"), ("/veh_b/points", "veh_b/lidar")] {
            let bytes =
                fastreg_bag::cloud::encode_cloud(Header { stamp_ns: t + 50_000_000, frame_id: frame.into() }, &c);
            rec.write(topic, fastreg_bag::POINT_CLOUD2, t + 50_000_000, &bytes).expect("cloud");
        }
        // TF at the whole 100 ms: veh_a moves 1 m per step, an unrelated frame beside it
        let h = Header { stamp_ns: t, frame_id: "map".into() };
        let tf = encode_tf(&[(h.clone(), "veh_a/lidar".into(), at(k as f64)), (h, "elsewhere".into(), at(99.0))]);
        rec.write("/tf", "tf2_msgs/msg/TFMessage", t, &tf).expect("tf");
        // PoseStamped of veh_b: 10 m + 2 m per step
        let mut w = Writer::new();
        Header { stamp_ns: t, frame_id: "map".into() }.write(&mut w);
        for v in [10.0 + 2.0 * k as f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(v);
        }
        rec.write("/veh_b/pose", "geometry_msgs/msg/PoseStamped", t, &w.finish()).expect("pose");
    }
    rec.finish().expect("finish");
    // named: a TF child frame for agent 0, the PoseStamped for agent 1
    let sel = Selection {
        clouds: vec![],
        poses: ["/tf:veh_a/lidar=0", "/veh_b/pose=1"].iter().map(|p| p.parse().expect("parses")).collect(),
    };
    let plan = Plan::build(&path, &sel).expect("plan");
    assert_eq!(plan.frames.len(), 3);
    let s = plan.frames[0].stamp_ns();
    let a = plan.pose(0, s).expect("agent 0 from /tf");
    let b = plan.pose(1, s).expect("agent 1 from /veh_b/pose");
    // halfway between the samples at 0 and 100 ms
    assert!((a.translation.x - 0.5).abs() < 1e-9, "{a:?}");
    assert!((b.translation.x - 11.0).abs() < 1e-9, "{b:?}");
    // by default: /tf by the cloud's frame for agent 0; a PoseStamped has no child frame to match
    let plan = Plan::build(&path, &Selection::default()).expect("plan");
    assert!((plan.pose(0, s).expect("agent 0").translation.x - 0.5).abs() < 1e-9);
    assert!(plan.pose(1, s).is_none());
    // after the last sample by more than the extrapolation bound: none
    assert!(plan.pose(0, t0 + 300_000_000).is_none());
    std::fs::remove_dir_all(&dir).ok();
}
