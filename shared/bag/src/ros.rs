//! The ROS 2 messages fastreg reads and writes, in CDR, with their `ros2msg` schema texts (a type's
//! definition, then each type it uses after a line of `=` and `MSG: pkg/Type`, as rosbag2 stores
//! them).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::cdr::{CdrError, Reader, Writer};
use fastreg_registration::Pose;

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    /// `builtin_interfaces/Time` as nanoseconds.
    pub stamp_ns: i64,
    pub frame_id: String,
}

impl Header {
    pub fn read(r: &mut Reader) -> Result<Self, CdrError> {
        let sec = r.i32()?;
        let nanosec = r.u32()?;
        let frame_id = r.string()?;
        Ok(Self { stamp_ns: i64::from(sec) * 1_000_000_000 + i64::from(nanosec), frame_id })
    }
    pub fn write(&self, w: &mut Writer) {
        let sec = self.stamp_ns.div_euclid(1_000_000_000);
        w.i32(sec as i32);
        w.u32(self.stamp_ns.rem_euclid(1_000_000_000) as u32);
        w.string(&self.frame_id);
    }
}

/// `sensor_msgs/PointField`.
#[derive(Debug, Clone, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/PointCloud2`, its `data` borrowed from the message.
#[derive(Debug, Clone)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: &'a [u8],
    pub is_dense: bool,
}

impl<'a> PointCloud2<'a> {
    pub fn decode(message: &'a [u8]) -> Result<Self, CdrError> {
        let mut r = Reader::new(message)?;
        let header = Header::read(&mut r)?;
        let height = r.u32()?;
        let width = r.u32()?;
        // a field is at least a 1-byte name, a u32 offset, a u8 type and a u32 count
        let n = r.count(13)?;
        let mut fields = Vec::with_capacity(n);
        for _ in 0..n {
            let name = r.string()?;
            let offset = r.u32()?;
            let datatype = r.u8()?;
            let count = r.u32()?;
            fields.push(PointField { name, offset, datatype, count });
        }
        let is_bigendian = r.bool()?;
        let point_step = r.u32()?;
        let row_step = r.u32()?;
        let data = r.byte_seq()?;
        let is_dense = r.bool()?;
        Ok(Self { header, height, width, fields, is_bigendian, point_step, row_step, data, is_dense })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new();
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.u32(self.fields.len() as u32);
        for f in &self.fields {
            w.string(&f.name);
            w.u32(f.offset);
            w.u8(f.datatype);
            w.u32(f.count);
        }
        w.bool(self.is_bigendian);
        w.u32(self.point_step);
        w.u32(self.row_step);
        w.byte_seq(self.data);
        w.bool(self.is_dense);
        w.finish()
    }
}

/// Only the header of a message whose first field is a `std_msgs/Header` (every stamped type).
pub fn decode_header(message: &[u8]) -> Result<Header, CdrError> {
    Header::read(&mut Reader::new(message)?)
}

fn read_pose(r: &mut Reader) -> Result<Pose, CdrError> {
    let t = [r.f64()?, r.f64()?, r.f64()?];
    let (x, y, z, w) = (r.f64()?, r.f64()?, r.f64()?, r.f64()?);
    let q = Quaternion::new(w, x, y, z);
    let norm = q.norm();
    if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3 && t.iter().all(|v| v.is_finite())) {
        return Err(CdrError { at: 0, what: format!("not a pose: translation {t:?}, quaternion norm {norm}") });
    }
    Ok(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_quaternion(q)))
}

fn write_pose(w: &mut Writer, p: &Pose) {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    for v in [t.x, t.y, t.z, q.i, q.j, q.k, q.w] {
        w.f64(v);
    }
}

/// One stamped pose of a pose topic: `parent_from_child` (a pose of `child` in `parent`).
#[derive(Debug, Clone, PartialEq)]
pub struct StampedPose {
    pub stamp_ns: i64,
    pub parent: String,
    pub child: String,
    pub parent_from_child: Pose,
}

/// The pose types a ground-truth topic may carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseType {
    /// `nav_msgs/msg/Odometry`: `header.frame_id` from `child_frame_id`.
    Odometry,
    /// `geometry_msgs/msg/PoseStamped`: `header.frame_id` from the pose's frame (no child name).
    PoseStamped,
    /// `tf2_msgs/msg/TFMessage`: any number of transforms, each parent from child.
    Tf,
}

impl PoseType {
    pub fn of_schema(name: &str) -> Option<Self> {
        match name {
            "nav_msgs/msg/Odometry" => Some(Self::Odometry),
            "geometry_msgs/msg/PoseStamped" => Some(Self::PoseStamped),
            "tf2_msgs/msg/TFMessage" => Some(Self::Tf),
            _ => None,
        }
    }

    /// Every pose in one message.
    pub fn decode(self, message: &[u8]) -> Result<Vec<StampedPose>, CdrError> {
        let mut r = Reader::new(message)?;
        match self {
            Self::Odometry => {
                let h = Header::read(&mut r)?;
                let child = r.string()?;
                let p = read_pose(&mut r)?;
                Ok(vec![StampedPose { stamp_ns: h.stamp_ns, parent: h.frame_id, child, parent_from_child: p }])
            }
            Self::PoseStamped => {
                let h = Header::read(&mut r)?;
                let p = read_pose(&mut r)?;
                Ok(vec![StampedPose {
                    stamp_ns: h.stamp_ns,
                    parent: h.frame_id,
                    child: String::new(),
                    parent_from_child: p,
                }])
            }
            Self::Tf => {
                // a transform is at least a header (4 + 4 + 4) and 7 doubles
                let n = r.count(68)?;
                (0..n)
                    .map(|_| {
                        let h = Header::read(&mut r)?;
                        let child = r.string()?;
                        let p = read_pose(&mut r)?;
                        Ok(StampedPose { stamp_ns: h.stamp_ns, parent: h.frame_id, child, parent_from_child: p })
                    })
                    .collect()
            }
        }
    }
}

/// `tf2_msgs/TFMessage` of `(header, child, parent_from_child)`.
pub fn encode_tf(transforms: &[(Header, String, Pose)]) -> Vec<u8> {
    let mut w = Writer::new();
    w.u32(transforms.len() as u32);
    for (h, child, p) in transforms {
        h.write(&mut w);
        w.string(child);
        write_pose(&mut w, p);
    }
    w.finish()
}

/// `visualization_msgs/Marker` of type LINE_LIST (5): one segment per pair of points, in `rgba`.
pub fn encode_line_list(
    header: &Header,
    ns: &str,
    id: i32,
    width: f64,
    rgba: [f32; 4],
    points: &[[f32; 3]],
) -> Vec<u8> {
    let mut w = Writer::new();
    header.write(&mut w);
    w.string(ns);
    w.i32(id);
    w.i32(5); // LINE_LIST
    w.i32(0); // ADD
    write_pose(&mut w, &Pose::identity());
    for v in [width, 0.0, 0.0] {
        w.f64(v);
    }
    for c in rgba {
        w.f32(c);
    }
    w.i32(0); // lifetime: forever
    w.u32(0);
    w.bool(false); // frame_locked
    w.u32(points.len() as u32);
    for p in points {
        for v in p {
            w.f64(f64::from(*v));
        }
    }
    w.u32(0); // colors
    w.string(""); // text
    w.string(""); // mesh_resource
    w.bool(false); // mesh_use_embedded_materials
    w.finish()
}

/// `fastreg_msgs/PairEstimate`: one pair estimate with its status and confidence.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEstimate {
    /// Stamp of the newer cloud; frame `agent_<target>`.
    pub header: Header,
    /// The fleet's frame sequence number (the newer cloud's).
    pub frame: u64,
    pub source_agent: u32,
    pub target_agent: u32,
    pub status: String,
    pub reason: String,
    pub confidence: f64,
    pub inliers: u32,
    pub target_from_source: Pose,
    /// The ground truth when both clouds had one.
    pub ground_truth: Option<Pose>,
}

impl PairEstimate {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new();
        self.header.write(&mut w);
        w.u64(self.frame);
        w.u32(self.source_agent);
        w.u32(self.target_agent);
        w.string(&self.status);
        w.string(&self.reason);
        w.f64(self.confidence);
        w.u32(self.inliers);
        write_pose(&mut w, &self.target_from_source);
        w.bool(self.ground_truth.is_some());
        write_pose(&mut w, &self.ground_truth.unwrap_or_else(Pose::identity));
        w.finish()
    }
}

/// `fastreg_msgs/FusedPose`: one agent's fused pose in the ego frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedPose {
    /// Frame `ego`.
    pub header: Header,
    /// The fleet's frame sequence number.
    pub frame: u64,
    pub agent: u32,
    pub status: String,
    pub reason: String,
    pub confidence: f64,
    pub ego_from_agent: Pose,
    /// Diagonal of the 6×6 covariance over (ωx, ωy, ωz, tx, ty, tz).
    pub covariance_diagonal: [f64; 6],
}

impl FusedPose {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new();
        self.header.write(&mut w);
        w.u64(self.frame);
        w.u32(self.agent);
        w.string(&self.status);
        w.string(&self.reason);
        w.f64(self.confidence);
        write_pose(&mut w, &self.ego_from_agent);
        for v in self.covariance_diagonal {
            w.f64(v);
        }
        w.finish()
    }
}

const SEP: &str = "================================================================================\n";

const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const POINT_FIELD: &str = "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n";
const POSE: &str = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n";
const POINT: &str = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const VECTOR3: &str = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n";
const TRANSFORM: &str = "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n";
const TRANSFORM_STAMPED: &str =
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\nTransform transform\n";
const COLOR: &str = "MSG: std_msgs/ColorRGBA\nfloat32 r\nfloat32 g\nfloat32 b\nfloat32 a\n";
const DURATION: &str = "MSG: builtin_interfaces/Duration\nint32 sec\nuint32 nanosec\n";

fn schema(main: &str, deps: &[&str]) -> String {
    let mut s = main.to_string();
    for d in deps {
        s.push_str(SEP);
        s.push_str(d);
    }
    s
}

/// The `ros2msg` schema text of a type this crate writes.
pub fn schema_text(name: &str) -> Option<String> {
    Some(match name {
        "sensor_msgs/msg/PointCloud2" => schema(
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
            &[HEADER, TIME, POINT_FIELD],
        ),
        "tf2_msgs/msg/TFMessage" => schema(
            "geometry_msgs/TransformStamped[] transforms\n",
            &[TRANSFORM_STAMPED, HEADER, TIME, TRANSFORM, VECTOR3, QUATERNION],
        ),
        "visualization_msgs/msg/Marker" => schema(
            "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\nstring mesh_resource\nbool mesh_use_embedded_materials\n",
            &[HEADER, TIME, POSE, POINT, QUATERNION, VECTOR3, COLOR, DURATION],
        ),
        "fastreg_msgs/msg/PairEstimate" => schema(
            "# One pair estimate of the fleet: target_from_source with its status and calibrated confidence.\nstd_msgs/Header header\n# the fleet's frame sequence number\nuint64 frame\nuint32 source_agent\nuint32 target_agent\n# registered, tracked, predicted or unknown\nstring status\n# why an estimate was withheld (empty when registered or tracked)\nstring reason\n# probability that the estimate is within 0.6 m / 5 deg\nfloat64 confidence\nuint32 inliers\ngeometry_msgs/Pose target_from_source\nbool has_ground_truth\ngeometry_msgs/Pose ground_truth\n",
            &[HEADER, TIME, POSE, POINT, QUATERNION],
        ),
        "fastreg_msgs/msg/FusedPose" => schema(
            "# One agent's fused pose in the ego frame.\nstd_msgs/Header header\nuint64 frame\nuint32 agent\nstring status\nstring reason\nfloat64 confidence\ngeometry_msgs/Pose ego_from_agent\n# covariance diagonal over (wx, wy, wz, tx, ty, tz)\nfloat64[6] covariance_diagonal\n",
            &[HEADER, TIME, POSE, POINT, QUATERNION],
        ),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_cloud2_round_trips() {
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let m = PointCloud2 {
            header: Header { stamp_ns: 1_700_000_000_123_456_789, frame_id: "veh_a/lidar".into() },
            height: 1,
            width: 2,
            fields: vec![PointField { name: "x".into(), offset: 0, datatype: 7, count: 1 }],
            is_bigendian: false,
            point_step: 4,
            row_step: 8,
            data: &data,
            is_dense: true,
        };
        let bytes = m.encode();
        let d = PointCloud2::decode(&bytes).expect("decodes");
        assert_eq!(d.header, m.header);
        assert_eq!(d.fields, m.fields);
        assert_eq!((d.width, d.point_step, d.row_step, d.data, d.is_dense), (2, 4, 8, &data[..], true));
        assert_eq!(decode_header(&bytes).expect("header").frame_id, "veh_a/lidar");
        // every truncation is an error, never a panic
        for n in 0..bytes.len() {
            assert!(PointCloud2::decode(&bytes[..n]).is_err(), "{n} bytes decoded");
        }
    }

    #[test]
    fn tf_round_trips_and_a_bad_quaternion_is_refused() {
        let p = Pose::from_parts(Translation3::new(1.0, -2.0, 0.5), UnitQuaternion::from_euler_angles(0.1, -0.2, 1.3));
        let h = Header { stamp_ns: 5, frame_id: "ego".into() };
        let m = encode_tf(&[(h.clone(), "agent_1".into(), p)]);
        let d = PoseType::Tf.decode(&m).expect("decodes");
        assert_eq!(d.len(), 1);
        assert_eq!((d[0].parent.as_str(), d[0].child.as_str(), d[0].stamp_ns), ("ego", "agent_1", 5));
        assert!((d[0].parent_from_child.to_homogeneous() - p.to_homogeneous()).abs().max() < 1e-12);
        let mut bad = m.clone();
        let n = bad.len();
        bad[n - 8..].copy_from_slice(&3.0f64.to_le_bytes()); // w = 3
        assert!(PoseType::Tf.decode(&bad).is_err());
    }

    #[test]
    fn every_written_type_has_a_schema() {
        for t in [
            "sensor_msgs/msg/PointCloud2",
            "tf2_msgs/msg/TFMessage",
            "visualization_msgs/msg/Marker",
            "fastreg_msgs/msg/PairEstimate",
            "fastreg_msgs/msg/FusedPose",
        ] {
            assert!(schema_text(t).is_some_and(|s| s.contains("MSG: std_msgs/Header")), "{t}");
        }
    }
}
