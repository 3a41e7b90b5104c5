//! ROS 2 bags in and out.
//!
//! - In: a rosbag2 MCAP (chunked or not, zstd or lz4) is read front to back one chunk at a time
//!   ([`read`]); `sensor_msgs/PointCloud2` in any field layout becomes a
//!   [`PointCloud`](fastreg_registration::PointCloud) ([`cloud`]); a bag becomes a fleet source of
//!   frames and ground truth ([`plan`]).
//! - Out: [`Recorder`] writes what the fleet saw and estimated as ROS 2 messages in CDR (clouds,
//!   keypoints, inlier lines, pair estimates, the fused TF tree and the ground truth), with a Foxglove
//!   layout beside it.
//!
//! CDR is decoded by hand ([`cdr`]): the few types read here need a reader of aligned
//! little- or big-endian primitives, strings and sequences, and nothing else.

pub mod cdr;
pub mod cloud;
pub mod plan;
pub mod poses;
pub mod read;
pub mod record;
pub mod ros;

use std::path::{Path, PathBuf};

pub use plan::{FrameReader, Plan, PoseTopic, Selection};
pub use record::Recorder;

/// The schema of a point cloud topic.
pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";

/// Every error names the bag, and where it can, the topic and the message's index on it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {what}", path.display())]
    Bag { path: PathBuf, what: String },
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), source }
    }
}

/// A cloud named on a command line as `BAG.mcap[:TOPIC[:INDEX]]`: the bag, the topic (default: the
/// bag's first PointCloud2 topic by name) and the message's index on it (default 0).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CloudRef {
    pub bag: PathBuf,
    pub topic: Option<String>,
    pub index: u64,
}

impl CloudRef {
    /// `None` when `arg` does not name an `.mcap` file.
    pub fn parse(arg: &str) -> Option<Result<Self, String>> {
        let at = arg.find(".mcap")?;
        let (bag, rest) = arg.split_at(at + 5);
        let rest = rest.strip_prefix(':').unwrap_or(rest);
        if rest.is_empty() {
            return Some(Ok(Self { bag: bag.into(), topic: None, index: 0 }));
        }
        let (topic, index) = match rest.rsplit_once(':') {
            Some((t, i)) => match i.parse::<u64>() {
                Ok(i) => (t, i),
                Err(_) => return Some(Err(format!("`{arg}`: `{i}` is not a message index"))),
            },
            None => (rest, 0),
        };
        if !topic.starts_with('/') {
            return Some(Err(format!("`{arg}`: expected BAG.mcap[:/TOPIC[:INDEX]]")));
        }
        Some(Ok(Self { bag: bag.into(), topic: Some(topic.into()), index }))
    }

    /// Reads the cloud (one pass over the bag up to the message).
    pub fn read(&self) -> Result<(fastreg_registration::PointCloud, cloud::CloudInfo), Error> {
        let err = |what: String| Error::Bag { path: self.bag.clone(), what };
        let topic = match &self.topic {
            Some(t) => t.clone(),
            None => {
                let all = read::topics(&self.bag)?;
                let Some(t) = all.iter().find(|t| &*t.channel.schema == POINT_CLOUD2) else {
                    return Err(err(format!("no {POINT_CLOUD2} topic in the bag")));
                };
                t.channel.topic.to_string()
            }
        };
        let mut m = read::Messages::open(&self.bag, Some(std::slice::from_ref(&topic)))?;
        for msg in m.by_ref() {
            let msg = msg?;
            if &*msg.channel.schema != POINT_CLOUD2 {
                return Err(err(format!("topic {topic} carries {}, not {POINT_CLOUD2}", msg.channel.schema)));
            }
            if msg.index == self.index {
                return ros::PointCloud2::decode(&msg.data)
                    .map_err(|e| e.to_string())
                    .and_then(|c| c.to_cloud())
                    .map_err(|e| err(format!("{topic}, message {}: {e}", self.index)));
            }
        }
        let n = m.channels().find(|(c, _)| *c.topic == *topic).map(|(_, n)| n);
        Err(err(match n {
            None => format!("topic {topic} is not in the bag"),
            Some(n) => format!("topic {topic} has {n} messages: there is no message {}", self.index),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::CloudRef;

    #[test]
    fn cloud_refs_parse() {
        assert_eq!(CloudRef::parse("a.bin"), None);
        let r = CloudRef::parse("d/x.mcap:/veh_b/lidar:3").and_then(Result::ok).expect("parses");
        assert_eq!((r.bag.to_str(), r.topic.as_deref(), r.index), (Some("d/x.mcap"), Some("/veh_b/lidar"), 3));
        let r = CloudRef::parse("x.mcap").and_then(Result::ok).expect("parses");
        assert_eq!((r.topic, r.index), (None, 0));
        assert!(CloudRef::parse("x.mcap:/t:x").is_some_and(|r| r.is_err()));
        assert!(CloudRef::parse("x.mcap:t").is_some_and(|r| r.is_err()));
    }
}
