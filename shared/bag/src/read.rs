//! Reading a bag front to back, one record at a time: chunks are decompressed (zstd, lz4) one at a
//! time as the reader reaches them, so memory holds one chunk, whatever the bag's size. Bags
//! without a summary or index (a recorder that was killed) read the same way.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::Error;

/// No single record (a message, a schema) may claim more than this; a corrupt length is refused
/// before anything is allocated for it.
pub const RECORD_LIMIT: usize = 1 << 30;

/// A channel of the bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    pub topic: Arc<str>,
    /// The schema's name (`sensor_msgs/msg/PointCloud2`), empty when the channel has none.
    pub schema: Arc<str>,
    /// The schema's encoding (`ros2msg`) and the messages' (`cdr`).
    pub schema_encoding: Arc<str>,
    pub message_encoding: Arc<str>,
}

/// One message, its bytes owned.
#[derive(Debug, Clone)]
pub struct Message {
    pub channel: Channel,
    /// The message's index on its topic (0 for the topic's first).
    pub index: u64,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// The messages of a bag in file order (rosbag2 writes them in receive order), optionally only those
/// of some topics (the others are skipped without being copied).
pub struct Messages {
    path: PathBuf,
    file: Box<dyn Read + Send>,
    reader: LinearReader,
    schemas: HashMap<u16, (Arc<str>, Arc<str>)>,
    channels: HashMap<u16, Channel>,
    counts: HashMap<u16, u64>,
    topics: Option<Vec<String>>,
    /// The last message read, for errors: topic and index.
    last: Option<(Arc<str>, u64)>,
    offset: u64,
    failed: bool,
}

impl std::fmt::Debug for Messages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Messages").field("path", &self.path).field("offset", &self.offset).finish_non_exhaustive()
    }
}

impl Messages {
    /// Opens `path`; `topics` limits the messages yielded (channels are known either way).
    pub fn open(path: &Path, topics: Option<&[String]>) -> Result<Self, Error> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        Ok(Self::over(path, Box::new(BufReader::with_capacity(1 << 20, file)), topics))
    }

    /// A bag already in memory; `name` names it in errors.
    pub fn from_bytes(name: &Path, bytes: Vec<u8>, topics: Option<&[String]>) -> Self {
        Self::over(name, Box::new(std::io::Cursor::new(bytes)), topics)
    }

    fn over(path: &Path, file: Box<dyn Read + Send>, topics: Option<&[String]>) -> Self {
        let options = LinearReaderOptions::default().with_record_length_limit(RECORD_LIMIT);
        Self {
            path: path.to_path_buf(),
            file,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: HashMap::new(),
            topics: topics.map(<[String]>::to_vec),
            last: None,
            offset: 0,
            failed: false,
        }
    }

    /// The channels seen so far (all of them once the stream has ended).
    pub fn channels(&self) -> impl Iterator<Item = (&Channel, u64)> {
        self.channels.iter().map(|(id, c)| (c, self.counts.get(id).copied().unwrap_or(0)))
    }

    fn next_message(&mut self) -> Result<Option<Message>, Error> {
        self.next_inner().map_err(|what| {
            self.failed = true;
            let after = match &self.last {
                Some((t, i)) => format!("after message {i} of {t}"),
                None => "before the first message".into(),
            };
            Error::Bag { path: self.path.clone(), what: format!("{what} (at byte {}, {after})", self.offset) }
        })
    }

    fn next_inner(&mut self) -> Result<Option<Message>, String> {
        loop {
            let Some(event) = self.reader.next_event() else { return Ok(None) };
            let event = match event {
                Ok(e) => e,
                Err(mcap::McapError::UnexpectedEof) => {
                    return Err("the bag is truncated: it ends in the middle of a record".into());
                }
                Err(e) => return Err(format!("not a readable MCAP bag: {e}")),
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(n) => {
                    let got = self.file.read(self.reader.insert(n));
                    let got = match got {
                        Ok(g) => g,
                        Err(e) => return Err(format!("reading: {e}")),
                    };
                    self.offset += got as u64;
                    self.reader.notify_read(got);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            // a message of a topic not asked for is neither parsed nor copied
            if opcode == mcap::records::op::MESSAGE && data.len() >= 2 {
                let id = u16::from_le_bytes([data[0], data[1]]);
                let wanted = match (&self.topics, self.channels.get(&id)) {
                    (Some(t), Some(c)) => t.iter().any(|t| **t == *c.topic),
                    _ => true,
                };
                if !wanted {
                    *self.counts.entry(id).or_default() += 1;
                    continue;
                }
            }
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => return Err(format!("a corrupt record (opcode {opcode:#04x}): {e}")),
            };
            match record {
                Record::Schema { header, .. } => {
                    self.schemas.insert(header.id, (header.name.as_str().into(), header.encoding.as_str().into()));
                }
                Record::Channel(c) => {
                    let (schema, schema_encoding) = if c.schema_id == 0 {
                        (Arc::from(""), Arc::from(""))
                    } else {
                        match self.schemas.get(&c.schema_id) {
                            Some(s) => s.clone(),
                            None => {
                                return Err(format!(
                                    "channel {} names schema {}, which the bag does not define before it",
                                    c.topic, c.schema_id
                                ));
                            }
                        }
                    };
                    let ch = Channel {
                        topic: c.topic.as_str().into(),
                        schema,
                        schema_encoding,
                        message_encoding: c.message_encoding.as_str().into(),
                    };
                    self.channels.insert(c.id, ch);
                }
                Record::Message { header, data } => {
                    let Some(channel) = self.channels.get(&header.channel_id).cloned() else {
                        return Err(format!("a message on channel {}, which is not defined", header.channel_id));
                    };
                    let n = self.counts.entry(header.channel_id).or_default();
                    let index = *n;
                    *n += 1;
                    self.last = Some((channel.topic.clone(), index));
                    return Ok(Some(Message { channel, index, log_time_ns: header.log_time, data: data.into_owned() }));
                }
                _ => {}
            }
        }
    }
}

impl Iterator for Messages {
    type Item = Result<Message, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        self.next_message().transpose()
    }
}

/// A topic of a bag, as `fastreg info` lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    pub channel: Channel,
    pub messages: u64,
}

/// Every topic of the bag with its message count, from one pass over the bag.
pub fn topics(path: &Path) -> Result<Vec<Topic>, Error> {
    let mut m = Messages::open(path, Some(&[]))?;
    for r in m.by_ref() {
        r?;
    }
    let mut v: Vec<Topic> = m.channels().map(|(c, n)| Topic { channel: c.clone(), messages: n }).collect();
    v.sort_by(|a, b| a.channel.topic.cmp(&b.channel.topic));
    Ok(v)
}

/// A topic with its time span and, for a point cloud topic, the layout of its first cloud.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSummary {
    pub topic: Topic,
    /// Log times of the first and last message (ns).
    pub span_ns: Option<(u64, u64)>,
    /// `W×H points, point_step S: name TYPE@offset …` of the first PointCloud2.
    pub layout: Option<String>,
}

/// Every topic of the bag with its span and cloud layout (one pass; messages are not kept).
pub fn describe(path: &Path) -> Result<Vec<TopicSummary>, Error> {
    let mut m = Messages::open(path, None)?;
    let mut seen: HashMap<Arc<str>, (u64, u64, Option<String>)> = HashMap::new();
    for msg in m.by_ref() {
        let msg = msg?;
        let e = seen.entry(msg.channel.topic.clone()).or_insert((msg.log_time_ns, msg.log_time_ns, None));
        e.0 = e.0.min(msg.log_time_ns);
        e.1 = e.1.max(msg.log_time_ns);
        if e.2.is_none() && &*msg.channel.schema == crate::POINT_CLOUD2 {
            e.2 = Some(match crate::ros::PointCloud2::decode(&msg.data) {
                Ok(c) => {
                    let fields: Vec<String> = c
                        .fields
                        .iter()
                        .map(|f| format!("{} {}@{}", f.name, crate::cloud::datatype::name(f.datatype), f.offset))
                        .collect();
                    format!(
                        "{}×{} points, point_step {}, {}, dense {}: {}",
                        c.width,
                        c.height,
                        c.point_step,
                        if c.is_bigendian { "big-endian" } else { "little-endian" },
                        c.is_dense,
                        fields.join(", ")
                    )
                }
                Err(e) => format!("message {}: {e}", msg.index),
            });
        }
    }
    let mut v: Vec<TopicSummary> = m
        .channels()
        .map(|(c, n)| {
            let s = seen.get(&c.topic);
            TopicSummary {
                topic: Topic { channel: c.clone(), messages: n },
                span_ns: s.map(|s| (s.0, s.1)),
                layout: s.and_then(|s| s.2.clone()),
            }
        })
        .collect();
    v.sort_by(|a, b| a.topic.channel.topic.cmp(&b.topic.channel.topic));
    Ok(v)
}
