//! A bag as a fleet source: which PointCloud2 topic is which agent, the frames (the clouds of every
//! agent taken at one instant, grouped by `header.stamp`), and each agent's ground truth from a pose
//! topic. [`Plan::build`] reads the bag once, decoding only headers and poses; [`FrameReader`] then
//! reads the frames' clouds in order, a few messages at a time.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use fastreg_registration::{PointCloud, Pose};

use crate::cloud::CloudInfo;
use crate::poses::PoseTrack;
use crate::read::{Channel, Messages};
use crate::ros::{self, PointCloud2, PoseType};
use crate::{Error, POINT_CLOUD2};

/// A ground-truth pose topic for an agent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PoseTopic {
    pub topic: String,
    /// For `tf2_msgs/TFMessage`: the child frame whose pose is the agent's (else every transform
    /// whose child is the agent's cloud frame).
    pub frame: Option<String>,
    /// The agent; none: the agent whose cloud frame is the pose's child frame.
    pub agent: Option<u32>,
}

impl std::str::FromStr for PoseTopic {
    type Err = String;

    /// `TOPIC[:FRAME][=AGENT]` (ROS names have no `:` or `=`).
    fn from_str(s: &str) -> Result<Self, String> {
        let (rest, agent) = match s.rsplit_once('=') {
            Some((r, a)) => (r, Some(a.parse::<u32>().map_err(|_| format!("`{s}`: `{a}` is not an agent id"))?)),
            None => (s, None),
        };
        let (topic, frame) = match rest.split_once(':') {
            Some((t, f)) => (t, Some(f.to_string())),
            None => (rest, None),
        };
        if !topic.starts_with('/') {
            return Err(format!("`{s}`: a topic starts with `/`"));
        }
        Ok(Self { topic: topic.into(), frame, agent })
    }
}

/// Which topics to use.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Selection {
    /// `(topic, agent)`; empty: every PointCloud2 topic, in name order, gets the next id from 0.
    pub clouds: Vec<(String, u32)>,
    /// Ground truth; empty: every Odometry or TF topic whose child frame is an agent's cloud frame.
    pub poses: Vec<PoseTopic>,
}

impl Selection {
    /// `TOPIC=AGENT,TOPIC=AGENT` as in `--topics /veh_a/lidar=0,/veh_b/lidar=1`.
    pub fn parse_clouds(list: &[String]) -> Result<Vec<(String, u32)>, String> {
        list.iter()
            .filter(|l| !l.is_empty())
            .map(|l| {
                let (t, a) = l.rsplit_once('=').ok_or_else(|| format!("`{l}`: expected TOPIC=AGENT"))?;
                let a = a.parse::<u32>().map_err(|_| format!("`{l}`: `{a}` is not an agent id"))?;
                Ok((t.to_string(), a))
            })
            .collect()
    }
}

/// One agent's topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentTopic {
    pub agent: u32,
    pub topic: String,
    /// `header.frame_id` of its first cloud.
    pub frame_id: String,
    pub messages: u64,
}

/// One agent's cloud in a frame: the message's index on its topic and its stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Member {
    pub index: u64,
    pub stamp_ns: i64,
}

/// The clouds of one instant, indexed like [`Plan::agents`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannedFrame {
    pub members: Vec<Option<Member>>,
}

impl PlannedFrame {
    /// The frame's instant: its latest member's stamp.
    pub fn stamp_ns(&self) -> i64 {
        self.members.iter().flatten().map(|m| m.stamp_ns).max().unwrap_or(0)
    }
}

/// A bag planned as a fleet source.
#[derive(Debug, Clone)]
pub struct Plan {
    pub path: PathBuf,
    pub agents: Vec<AgentTopic>,
    pub frames: Vec<PlannedFrame>,
    /// Each agent's ground truth (`world_from_sensor`), indexed like `agents`.
    pub poses: Vec<Option<(String, PoseTrack)>>,
    /// The nominal period between an agent's clouds (the median step).
    pub period_ns: i64,
    /// Messages whose header did not decode, as `topic, message index: error` (also read errors).
    pub bad: Vec<String>,
    /// Why the bag ended early (a truncated bag): the frames before it are usable.
    pub truncated: Option<String>,
}

/// A cloud topic seen while planning: its channel, `(message index, stamp)` of each cloud, and the
/// frame id of the first.
type CloudTopic = (Channel, Vec<(u64, i64)>, Option<String>);

fn median(mut v: Vec<i64>) -> Option<i64> {
    v.sort_unstable();
    v.get(v.len() / 2).copied()
}

impl Plan {
    /// Reads the bag once: every cloud topic's stamps and every pose topic's poses.
    pub fn build(path: &Path, sel: &Selection) -> Result<Self, Error> {
        let err = |what: String| Error::Bag { path: path.to_path_buf(), what };
        let mut clouds: BTreeMap<String, CloudTopic> = BTreeMap::new();
        let mut poses: HashMap<String, (Channel, Vec<ros::StampedPose>)> = HashMap::new();
        let mut bad = Vec::new();
        let mut truncated = None;
        let is_pose_topic = |c: &Channel| {
            let listed = sel.poses.iter().any(|p| *p.topic == *c.topic);
            listed
                || (sel.poses.is_empty()
                    && matches!(PoseType::of_schema(&c.schema), Some(PoseType::Odometry | PoseType::Tf)))
        };
        let mut stream = Messages::open(path, None)?;
        for m in stream.by_ref() {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    truncated = Some(e.to_string());
                    break;
                }
            };
            let c = &m.channel;
            let listed = sel.clouds.iter().any(|(t, _)| **t == *c.topic);
            if listed || (sel.clouds.is_empty() && &*c.schema == POINT_CLOUD2) {
                let e = clouds.entry(c.topic.to_string()).or_insert_with(|| (c.clone(), Vec::new(), None));
                match ros::decode_header(&m.data) {
                    Ok(h) => {
                        e.1.push((m.index, h.stamp_ns));
                        e.2.get_or_insert(h.frame_id);
                    }
                    Err(x) => bad.push(format!("{}, message {}: {x}", c.topic, m.index)),
                }
            } else if is_pose_topic(c) {
                let Some(t) = PoseType::of_schema(&c.schema) else { continue };
                let e = poses.entry(c.topic.to_string()).or_insert_with(|| (c.clone(), Vec::new()));
                match t.decode(&m.data) {
                    Ok(p) => e.1.extend(p),
                    Err(x) => bad.push(format!("{}, message {}: {x}", c.topic, m.index)),
                }
            }
        }
        let known: Vec<String> = stream.channels().map(|(c, _)| format!("{} ({})", c.topic, c.schema)).collect();
        let channel_of = |t: &str| stream.channels().find(|(c, _)| &*c.topic == t).map(|(c, _)| c.clone());
        // the agents
        let mut agents = Vec::new();
        let order: Vec<(String, u32)> = if sel.clouds.is_empty() {
            clouds.keys().enumerate().map(|(i, t)| (t.clone(), i as u32)).collect()
        } else {
            sel.clouds.clone()
        };
        for (topic, agent) in &order {
            let Some(c) = channel_of(topic) else {
                return Err(err(format!("topic {topic} is not in the bag (topics: {})", known.join(", "))));
            };
            if &*c.schema != POINT_CLOUD2 {
                return Err(err(format!("topic {topic} carries {}, not {POINT_CLOUD2}", c.schema)));
            }
            if &*c.message_encoding != "cdr" {
                return Err(err(format!(
                    "topic {topic}: message encoding `{}` is not supported (only ROS 2 `cdr`)",
                    c.message_encoding
                )));
            }
            if agents.iter().any(|a: &AgentTopic| a.agent == *agent) {
                return Err(err(format!("agent {agent} is given two topics")));
            }
            let (_, stamps, frame) = clouds.get(topic).cloned().unwrap_or_else(|| (c.clone(), Vec::new(), None));
            agents.push(AgentTopic {
                agent: *agent,
                topic: topic.clone(),
                frame_id: frame.unwrap_or_default(),
                messages: stamps.len() as u64,
            });
        }
        if agents.is_empty() {
            return Err(err(format!("no {POINT_CLOUD2} topic in the bag (topics: {})", known.join(", "))));
        }
        for p in &sel.poses {
            let Some(c) = channel_of(&p.topic) else {
                return Err(err(format!("pose topic {} is not in the bag (topics: {})", p.topic, known.join(", "))));
            };
            if PoseType::of_schema(&c.schema).is_none() {
                return Err(err(format!(
                    "pose topic {} carries {}: expected nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or tf2_msgs/msg/TFMessage",
                    p.topic, c.schema
                )));
            }
            if p.agent.is_some_and(|a| !agents.iter().any(|x| x.agent == a)) {
                return Err(err(format!("pose topic {} names agent {:?}, which has no cloud topic", p.topic, p.agent)));
            }
        }
        // per-topic stamps in order; the period is the median step over all topics
        let series: Vec<Vec<(u64, i64)>> = agents
            .iter()
            .map(|a| {
                let mut s = clouds.get(&a.topic).map(|c| c.1.clone()).unwrap_or_default();
                s.sort_by_key(|x| x.1);
                s
            })
            .collect();
        let steps: Vec<i64> =
            series.iter().flat_map(|s| s.windows(2).map(|w| w[1].1 - w[0].1)).filter(|d| *d > 0).collect();
        let period_ns = median(steps).unwrap_or(100_000_000);
        // frames: from the earliest cloud not yet placed, each agent's first cloud within half a period
        let mut next = vec![0usize; series.len()];
        let mut frames = Vec::new();
        while let Some(t0) = series.iter().zip(&next).filter_map(|(s, &i)| s.get(i).map(|x| x.1)).min() {
            let members = series
                .iter()
                .zip(next.iter_mut())
                .map(|(s, i)| match s.get(*i) {
                    Some(&(index, stamp_ns)) if stamp_ns < t0 + period_ns / 2 => {
                        *i += 1;
                        Some(Member { index, stamp_ns })
                    }
                    _ => None,
                })
                .collect();
            frames.push(PlannedFrame { members });
        }
        // ground truth per agent
        let pose_for = |a: &AgentTopic| -> Option<(String, PoseTrack)> {
            let chosen: Vec<&PoseTopic> = sel.poses.iter().filter(|p| p.agent == Some(a.agent)).collect();
            let candidates: Vec<(&String, &(Channel, Vec<ros::StampedPose>))> = if chosen.is_empty() {
                let unnamed: Vec<&PoseTopic> = sel.poses.iter().filter(|p| p.agent.is_none()).collect();
                poses.iter().filter(|(t, _)| unnamed.is_empty() || unnamed.iter().any(|p| &p.topic == *t)).collect()
            } else {
                poses.iter().filter(|(t, _)| chosen.iter().any(|p| &p.topic == *t)).collect()
            };
            for (topic, (_, samples)) in candidates {
                let named = sel.poses.iter().find(|p| &p.topic == topic);
                let frame = named.and_then(|p| p.frame.clone());
                let explicit = named.is_some_and(|p| p.agent == Some(a.agent));
                let mine: Vec<&ros::StampedPose> = samples
                    .iter()
                    .filter(|s| match &frame {
                        Some(f) => s.child == *f,
                        None => {
                            explicit && s.child.is_empty() || s.child == a.frame_id || (explicit && frame.is_none())
                        }
                    })
                    .collect();
                if let Some(first) = mine.first() {
                    let parent = first.parent.clone();
                    let track = PoseTrack::new(
                        parent.clone(),
                        mine.iter().filter(|s| s.parent == parent).map(|s| (s.stamp_ns, s.parent_from_child)).collect(),
                    );
                    return Some((topic.clone(), track));
                }
            }
            None
        };
        let poses = agents.iter().map(pose_for).collect();
        Ok(Self { path: path.to_path_buf(), agents, frames, poses, period_ns, bad, truncated })
    }

    /// Agent `i`'s ground truth at a stamp.
    pub fn pose(&self, i: usize, stamp_ns: i64) -> Option<Pose> {
        self.poses.get(i)?.as_ref()?.1.at(stamp_ns)
    }
}

/// One agent's cloud of a frame, or why it is missing (naming the topic and message index).
pub type AgentCloud = Result<(PointCloud, CloudInfo), String>;

/// Reads a plan's frames in order; a frame before the last read starts the bag over.
#[derive(Debug)]
pub struct FrameReader {
    plan: Arc<Plan>,
    stream: Option<Messages>,
    /// Decoded clouds read ahead of their frame, by (agent slot, message index).
    pending: HashMap<(usize, u64), AgentCloud>,
    next: usize,
}

impl FrameReader {
    pub fn new(plan: Arc<Plan>) -> Self {
        Self { plan, stream: None, pending: HashMap::new(), next: 0 }
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    fn decode(topic: &str, index: u64, data: &[u8]) -> AgentCloud {
        PointCloud2::decode(data)
            .map_err(|e| e.to_string())
            .and_then(|m| m.to_cloud())
            .map_err(|e| format!("{topic}, message {index}: {e}"))
    }

    /// Frame `k`'s clouds, indexed like the plan's agents (`None`: the agent has no cloud in it).
    pub fn frame(&mut self, k: usize) -> Result<Vec<Option<AgentCloud>>, Error> {
        let plan = self.plan.clone();
        let Some(f) = plan.frames.get(k) else {
            return Err(Error::Bag { path: plan.path.clone(), what: format!("frame {k} of {}", plan.frames.len()) });
        };
        if k < self.next || self.stream.is_none() {
            let topics: Vec<String> = plan.agents.iter().map(|a| a.topic.clone()).collect();
            self.stream = Some(Messages::open(&plan.path, Some(&topics))?);
            self.pending.clear();
        }
        self.next = k + 1;
        let slot: HashMap<&str, usize> = plan.agents.iter().enumerate().map(|(i, a)| (a.topic.as_str(), i)).collect();
        let need: Vec<Option<u64>> = f.members.iter().map(|m| m.map(|m| m.index)).collect();
        let missing = |p: &HashMap<(usize, u64), AgentCloud>| {
            need.iter().enumerate().any(|(i, n)| n.is_some_and(|n| !p.contains_key(&(i, n))))
        };
        if let Some(stream) = self.stream.as_mut() {
            while missing(&self.pending) {
                let Some(m) = stream.next() else { break };
                let m = m?;
                let Some(&i) = slot.get(&*m.channel.topic) else { continue };
                // clouds of frames already passed are dropped unread
                if need[i].is_some_and(|n| m.index < n) {
                    continue;
                }
                let c = Self::decode(&m.channel.topic, m.index, &m.data);
                self.pending.insert((i, m.index), c);
            }
        }
        Ok(need
            .iter()
            .enumerate()
            .map(|(i, n)| {
                n.map(|n| {
                    self.pending.remove(&(i, n)).unwrap_or_else(|| {
                        Err(format!("{}, message {n}: not found when the bag was read again", plan.agents[i].topic))
                    })
                })
            })
            .collect())
    }
}
