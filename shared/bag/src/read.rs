//! Reading a bag front to back, one record at a time: chunks are decompressed (zstd, lz4) one at a
//! time as the reader reaches them, so memory holds one chunk, whatever the bag's size. Bags
//! without a summary or index (a recorder that was killed) read the same way.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::Error;

/// No single record (a message, a schema) may claim more than this; a corrupt length is refused
/// before anything is allocated for it.
pub const RECORD_LIMIT: usize = 256 << 20;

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
    /// The bag's length: a read past it is a truncated bag, refused before anything is allocated.
    len: u64,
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
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        Ok(Self::over(path, Box::new(BufReader::with_capacity(1 << 20, file)), len, topics))
    }

    /// A bag already in memory; `name` names it in errors.
    pub fn from_bytes(name: &Path, bytes: Vec<u8>, topics: Option<&[String]>) -> Self {
        let len = bytes.len() as u64;
        Self::over(name, Box::new(std::io::Cursor::new(bytes)), len, topics)
    }

    fn over(path: &Path, file: Box<dyn Read + Send>, len: u64, topics: Option<&[String]>) -> Self {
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
            len,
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
                    // the reader asks for what a record header declares, before it is checked
                    if n > RECORD_LIMIT {
                        return Err(format!("a record claims {n} bytes (the limit is {RECORD_LIMIT})"));
                    }
                    if n as u64 > self.len.saturating_sub(self.offset) {
                        return Err(format!(
                            "the bag is truncated: a record needs {n} more bytes, {} are left",
                            self.len.saturating_sub(self.offset)
                        ));
                    }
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
            // only the three record types used here are parsed, by hand, every length checked
            // against the record (the `mcap` crate's own parser reserves a string's declared
            // length before looking at the bytes: a 4 GB allocation from a 30-byte record)
            match opcode {
                mcap::records::op::SCHEMA => {
                    let mut r = Fields::new(data);
                    let id = r.u16()?;
                    let name = r.string()?;
                    let encoding = r.string()?;
                    self.schemas.insert(id, (name.into(), encoding.into()));
                }
                mcap::records::op::CHANNEL => {
                    let mut r = Fields::new(data);
                    let (id, schema_id) = (r.u16()?, r.u16()?);
                    let topic = r.string()?;
                    let message_encoding = r.string()?;
                    let (schema, schema_encoding) = if schema_id == 0 {
                        (Arc::from(""), Arc::from(""))
                    } else {
                        match self.schemas.get(&schema_id) {
                            Some(s) => s.clone(),
                            None => {
                                return Err(format!(
                                    "channel {topic} names schema {schema_id}, which the bag does not define before it"
                                ));
                            }
                        }
                    };
                    let ch = Channel {
                        topic: topic.into(),
                        schema,
                        schema_encoding,
                        message_encoding: message_encoding.into(),
                    };
                    self.channels.insert(id, ch);
                }
                mcap::records::op::MESSAGE => {
                    let mut r = Fields::new(data);
                    let channel_id = r.u16()?;
                    let _sequence = r.u32()?;
                    let log_time = r.u64()?;
                    let _publish_time = r.u64()?;
                    let Some(channel) = self.channels.get(&channel_id).cloned() else {
                        return Err(format!("a message on channel {channel_id}, which is not defined"));
                    };
                    let n = self.counts.entry(channel_id).or_default();
                    let index = *n;
                    *n += 1;
                    // a message of a topic not asked for is counted, not copied
                    let wanted = self.topics.as_ref().is_none_or(|t| t.iter().any(|t| **t == *channel.topic));
                    if !wanted {
                        continue;
                    }
                    self.last = Some((channel.topic.clone(), index));
                    return Ok(Some(Message { channel, index, log_time_ns: log_time, data: r.rest().to_vec() }));
                }
                _ => {}
            }
        }
    }
}

/// Little-endian fields of one MCAP record, each read checked against what the record holds.
struct Fields<'a> {
    b: &'a [u8],
}

impl<'a> Fields<'a> {
    fn new(b: &'a [u8]) -> Self {
        Self { b }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        if n > self.b.len() {
            return Err(format!("a corrupt record: {what} claims {n} bytes, {} are left", self.b.len()));
        }
        let (h, t) = self.b.split_at(n);
        self.b = t;
        Ok(h)
    }

    fn u16(&mut self) -> Result<u16, String> {
        let b = self.take(2, "a u16")?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, String> {
        let mut a = [0u8; 4];
        a.copy_from_slice(self.take(4, "a u32")?);
        Ok(u32::from_le_bytes(a))
    }

    fn u64(&mut self) -> Result<u64, String> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8, "a u64")?);
        Ok(u64::from_le_bytes(a))
    }

    fn string(&mut self) -> Result<String, String> {
        let n = self.u32()? as usize;
        let b = self.take(n, "a string")?;
        String::from_utf8(b.to_vec()).map_err(|_| "a corrupt record: a string that is not UTF-8".to_string())
    }

    fn rest(&self) -> &'a [u8] {
        self.b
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
