//! Recordings: an MCAP of ROS 2 messages (CDR, with their `ros2msg` schemas) that Foxglove, rerun and
//! the ROS 2 tools open, and a Foxglove layout beside it.
//!
//! | topic | type | frame |
//! |---|---|---|
//! | `/fastreg/agent_<id>/cloud` | `sensor_msgs/msg/PointCloud2` (voxelised, decimated) | `agent_<id>` |
//! | `/fastreg/agent_<id>/keypoints` | `sensor_msgs/msg/PointCloud2` | `agent_<id>` |
//! | `/fastreg/inliers` | `visualization_msgs/msg/Marker` (LINE_LIST, one per pair: `ns` = `<source>_to_<target>`) | `agent_<target>` |
//! | `/fastreg/pairs` | `fastreg_msgs/msg/PairEstimate` (status, confidence, inliers, estimate, ground truth) | `agent_<target>` |
//! | `/fastreg/poses` | `fastreg_msgs/msg/FusedPose` (status, confidence, covariance) | `ego` |
//! | `/tf` | `tf2_msgs/msg/TFMessage`: `ego` → `agent_<id>`, the fused poses that are registered or tracked | |
//! | `/fastreg/ground_truth` | `tf2_msgs/msg/TFMessage`: `ego` → `ground_truth/agent_<id>` | |
//!
//! Messages are logged at their sensor stamps.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use fastreg_registration::{PointCloud, Pose};

use crate::ros::{self, FusedPose, Header, PairEstimate};
use crate::{Error, POINT_CLOUD2};

/// Clouds are decimated (every n-th point) to at most this many points.
pub const MAX_RECORDED_POINTS: usize = 30_000;

pub const TF: &str = "/tf";
pub const GROUND_TRUTH: &str = "/fastreg/ground_truth";
pub const PAIRS: &str = "/fastreg/pairs";
pub const POSES: &str = "/fastreg/poses";
pub const INLIERS: &str = "/fastreg/inliers";

pub fn cloud_topic(agent: u32) -> String {
    format!("/fastreg/agent_{agent}/cloud")
}
pub fn keypoints_topic(agent: u32) -> String {
    format!("/fastreg/agent_{agent}/keypoints")
}
pub fn agent_frame(agent: u32) -> String {
    format!("agent_{agent}")
}
pub const EGO_FRAME: &str = "ego";

/// Writes one recording.
pub struct Recorder {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    /// Messages written per topic.
    pub counts: BTreeMap<String, u64>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("path", &self.path).field("counts", &self.counts).finish_non_exhaustive()
    }
}

fn mcap_err(path: &Path, e: mcap::McapError) -> Error {
    Error::Bag { path: path.to_path_buf(), what: format!("writing: {e}") }
}

impl Recorder {
    /// Creates `path` (zstd-compressed chunks, indexed) and its layout, `<path without .mcap>.layout.json`.
    pub fn create(path: &Path) -> Result<Self, Error> {
        Self::with_chunk_size(path, None)
    }

    /// [`create`](Self::create) with chunks of about `bytes` (the writer's default when `None`).
    pub fn with_chunk_size(path: &Path, bytes: Option<u64>) -> Result<Self, Error> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let mut options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("fastreg ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd));
        if bytes.is_some() {
            options = options.chunk_size(bytes);
        }
        let w = options.create(BufWriter::with_capacity(1 << 20, file)).map_err(|e| mcap_err(path, e))?;
        let layout = layout_path(path);
        std::fs::write(&layout, foxglove_layout()).map_err(|e| Error::io(&layout, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            counts: BTreeMap::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn channel(&mut self, topic: &str, schema: &'static str) -> Result<u16, Error> {
        if let Some(&c) = self.channels.get(topic) {
            return Ok(c);
        }
        let s = match self.schemas.get(schema) {
            Some(&s) => s,
            None => {
                let text = ros::schema_text(schema).unwrap_or_default();
                let s = self.w.add_schema(schema, "ros2msg", text.as_bytes()).map_err(|e| mcap_err(&self.path, e))?;
                self.schemas.insert(schema, s);
                s
            }
        };
        let c = self.w.add_channel(s, topic, "cdr", &BTreeMap::new()).map_err(|e| mcap_err(&self.path, e))?;
        self.channels.insert(topic.to_string(), c);
        Ok(c)
    }

    /// Writes one CDR message on `topic`, logged at `stamp_ns` (Unix time).
    pub fn write(&mut self, topic: &str, schema: &'static str, stamp_ns: i64, data: &[u8]) -> Result<(), Error> {
        let channel_id = self.channel(topic, schema)?;
        self.sequence += 1;
        let t = stamp_ns.max(0) as u64;
        let header = mcap::records::MessageHeader { channel_id, sequence: self.sequence, log_time: t, publish_time: t };
        self.w.write_to_known_channel(&header, data).map_err(|e| mcap_err(&self.path, e))?;
        *self.counts.entry(topic.to_string()).or_default() += 1;
        Ok(())
    }

    /// An agent's cloud in its sensor frame, decimated to [`MAX_RECORDED_POINTS`].
    pub fn cloud(&mut self, agent: u32, stamp_ns: i64, cloud: &PointCloud) -> Result<(), Error> {
        let step = cloud.len().div_ceil(MAX_RECORDED_POINTS).max(1);
        let kept = if step == 1 {
            cloud.clone()
        } else {
            PointCloud::new(cloud.points.iter().step_by(step).copied().collect())
        };
        let data = crate::cloud::encode_cloud(Header { stamp_ns, frame_id: agent_frame(agent) }, &kept);
        self.write(&cloud_topic(agent), POINT_CLOUD2, stamp_ns, &data)
    }

    /// An agent's keypoints in its sensor frame.
    pub fn keypoints(&mut self, agent: u32, stamp_ns: i64, keypoints: &[[f32; 3]]) -> Result<(), Error> {
        let c = PointCloud::new(
            keypoints.iter().map(|p| fastreg_registration::Point::new(p[0], p[1], p[2], 0.0)).collect(),
        );
        let data = crate::cloud::encode_cloud(Header { stamp_ns, frame_id: agent_frame(agent) }, &c);
        self.write(&keypoints_topic(agent), POINT_CLOUD2, stamp_ns, &data)
    }

    /// A pair's RANSAC inliers as lines in the target's frame, from each target keypoint to its
    /// source keypoint placed by `target_from_source` (the ground truth when known: then a wrong
    /// correspondence is a long line).
    pub fn inliers(
        &mut self,
        source: u32,
        target: u32,
        stamp_ns: i64,
        pairs: &[([f32; 3], [f32; 3])],
        target_from_source: &Pose,
    ) -> Result<(), Error> {
        let mut pts = Vec::with_capacity(pairs.len() * 2);
        for (s, t) in pairs {
            let p = target_from_source * nalgebra::Point3::new(f64::from(s[0]), f64::from(s[1]), f64::from(s[2]));
            pts.push(*t);
            pts.push([p.x as f32, p.y as f32, p.z as f32]);
        }
        let h = Header { stamp_ns, frame_id: agent_frame(target) };
        let data = ros::encode_line_list(&h, &format!("{source}_to_{target}"), 0, 0.05, [0.1, 0.9, 0.2, 1.0], &pts);
        self.write(INLIERS, "visualization_msgs/msg/Marker", stamp_ns, &data)
    }

    pub fn pair(&mut self, p: &PairEstimate) -> Result<(), Error> {
        self.write(PAIRS, "fastreg_msgs/msg/PairEstimate", p.header.stamp_ns, &p.encode())
    }

    /// A fused pose; registered and tracked ones also go on `/tf` (`ego` → `agent_<id>`).
    pub fn fused(&mut self, p: &FusedPose, on_tf: bool) -> Result<(), Error> {
        self.write(POSES, "fastreg_msgs/msg/FusedPose", p.header.stamp_ns, &p.encode())?;
        if on_tf {
            self.transform(p.header.stamp_ns, p.agent, &p.ego_from_agent)?;
        }
        Ok(())
    }

    /// `ego` → `agent_<agent>` on `/tf`.
    pub fn transform(&mut self, stamp_ns: i64, agent: u32, ego_from_agent: &Pose) -> Result<(), Error> {
        let h = Header { stamp_ns, frame_id: EGO_FRAME.into() };
        let data = ros::encode_tf(&[(h, agent_frame(agent), *ego_from_agent)]);
        self.write(TF, "tf2_msgs/msg/TFMessage", stamp_ns, &data)
    }

    /// `ego` → `agent_<ego>` (the identity) on `/tf`, so the ego's own cloud has a place in the tree.
    pub fn ego(&mut self, ego: u32, stamp_ns: i64) -> Result<(), Error> {
        let h = Header { stamp_ns, frame_id: EGO_FRAME.into() };
        let data = ros::encode_tf(&[(h, agent_frame(ego), Pose::identity())]);
        self.write(TF, "tf2_msgs/msg/TFMessage", stamp_ns, &data)
    }

    /// True `ego_from_agent` poses of one instant on `/fastreg/ground_truth`.
    pub fn ground_truth(&mut self, stamp_ns: i64, ego_from_agent: &[(u32, Pose)]) -> Result<(), Error> {
        let tf: Vec<(Header, String, Pose)> = ego_from_agent
            .iter()
            .map(|(a, p)| {
                (Header { stamp_ns, frame_id: EGO_FRAME.into() }, format!("ground_truth/{}", agent_frame(*a)), *p)
            })
            .collect();
        self.write(GROUND_TRUTH, "tf2_msgs/msg/TFMessage", stamp_ns, &ros::encode_tf(&tf))
    }

    /// Writes the summary and index; the file is complete.
    pub fn finish(mut self) -> Result<PathBuf, Error> {
        self.w.finish().map_err(|e| mcap_err(&self.path, e))?;
        Ok(self.path)
    }
}

/// The layout file beside a recording.
pub fn layout_path(recording: &Path) -> PathBuf {
    recording.with_extension("layout.json")
}

/// A Foxglove layout: a 3D panel in the `ego` frame with the clouds, keypoints, inlier lines and both
/// TF trees, the pair estimates and fused poses as raw messages, and the pairs' confidence plotted.
pub fn foxglove_layout() -> String {
    let v = serde_json::json!({
        "configById": {
            "3D!fleet": {
                "followTf": EGO_FRAME,
                "scene": {"transforms": {"showLabel": true, "axisScale": 2}},
                "transforms": {},
                "topics": {
                    "/fastreg/agent_0/cloud": {"visible": true, "colorField": "intensity", "pointSize": 2},
                    "/fastreg/agent_1/cloud": {"visible": true, "colorField": "intensity", "pointSize": 2},
                    "/fastreg/agent_2/cloud": {"visible": true, "colorField": "intensity", "pointSize": 2},
                    "/fastreg/agent_3/cloud": {"visible": true, "colorField": "intensity", "pointSize": 2},
                    "/fastreg/agent_0/keypoints": {"visible": false, "pointSize": 5},
                    "/fastreg/agent_1/keypoints": {"visible": false, "pointSize": 5},
                    INLIERS: {"visible": true},
                    GROUND_TRUTH: {"visible": true}
                },
                "cameraState": {"distance": 80, "perspective": true, "phi": 45, "thetaOffset": 45, "targetOffset": [0, 0, 0]}
            },
            "RawMessages!pairs": {"topicPath": PAIRS, "diffEnabled": false, "expansion": "all"},
            "RawMessages!poses": {"topicPath": POSES, "diffEnabled": false, "expansion": "all"},
            "Plot!confidence": {
                "paths": [
                    {"value": format!("{PAIRS}.confidence"), "enabled": true, "timestampMethod": "receiveTime"},
                    {"value": format!("{POSES}.confidence"), "enabled": true, "timestampMethod": "receiveTime"}
                ],
                "showLegend": true,
                "xAxisVal": "timestamp"
            }
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "first": "3D!fleet",
            "second": {
                "first": {"first": "RawMessages!pairs", "second": "RawMessages!poses", "direction": "column"},
                "second": "Plot!confidence",
                "direction": "column",
                "splitPercentage": 66
            },
            "direction": "row",
            "splitPercentage": 65
        }
    });
    serde_json::to_string_pretty(&v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::read::Messages;

    #[test]
    fn a_recording_reads_back_with_every_topic() {
        let dir = std::env::temp_dir().join(format!("fastreg-bag-rec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("r.mcap");
        let mut r = Recorder::create(&path).expect("create");
        let c =
            PointCloud::new((0..70_000).map(|i| fastreg_registration::Point::new(i as f32, 0.0, 1.0, 0.0)).collect());
        r.cloud(1, 1_000, &c).expect("cloud");
        r.keypoints(1, 1_000, &[[1.0, 2.0, 3.0]]).expect("keypoints");
        r.inliers(1, 0, 1_000, &[([0.0; 3], [1.0; 3])], &Pose::identity()).expect("inliers");
        let pe = PairEstimate {
            header: Header { stamp_ns: 1_000, frame_id: agent_frame(0) },
            frame: 3,
            source_agent: 1,
            target_agent: 0,
            status: "registered".into(),
            reason: String::new(),
            confidence: 0.9,
            inliers: 40,
            target_from_source: Pose::identity(),
            ground_truth: None,
        };
        r.pair(&pe).expect("pair");
        let fp = FusedPose {
            header: Header { stamp_ns: 1_000, frame_id: EGO_FRAME.into() },
            frame: 3,
            agent: 1,
            status: "tracked".into(),
            reason: String::new(),
            confidence: 0.95,
            ego_from_agent: Pose::identity(),
            covariance_diagonal: [0.0; 6],
        };
        r.fused(&fp, true).expect("fused");
        r.ground_truth(1_000, &[(1, Pose::identity())]).expect("gt");
        r.finish().expect("finish");
        assert!(layout_path(&path).is_file());
        let msgs: Vec<_> = Messages::open(&path, None).expect("open").collect::<Result<_, _>>().expect("reads");
        let topics: std::collections::BTreeSet<&str> = msgs.iter().map(|m| &*m.channel.topic).collect();
        assert_eq!(topics.len(), 7, "{topics:?}");
        let cloud = msgs.iter().find(|m| &*m.channel.topic == cloud_topic(1).as_str()).expect("cloud");
        let (back, _) = ros::PointCloud2::decode(&cloud.data).expect("decodes").to_cloud().expect("converts");
        assert!(back.len() <= MAX_RECORDED_POINTS && back.len() > MAX_RECORDED_POINTS / 2, "{}", back.len());
        let tf = msgs.iter().find(|m| &*m.channel.topic == TF).expect("tf");
        let t = ros::PoseType::Tf.decode(&tf.data).expect("tf decodes");
        assert_eq!((t[0].parent.as_str(), t[0].child.as_str()), ("ego", "agent_1"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
