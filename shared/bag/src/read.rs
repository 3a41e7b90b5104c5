//! Reading a bag front to back, one record at a time: chunks are decompressed (zstd, lz4) one at a
//! time as the reader reaches them, so memory holds one chunk, whatever the bag's size. Bags
//! without a summary or index (a recorder that was killed) read the same way.
//!
//! The `mcap` crate frames the file's top-level records (its sans-io `LinearReader`); the records
//! used here (chunks, schemas, channels, messages) are parsed and decompressed here, every length
//! checked against the bytes present. The crate's own record parser reserves a string's declared
//! length before it reads it (4 GB for a 30-byte record), and its chunk decompression loops forever
//! on a chunk whose data ends before its declared size (both found by the `ros2_bag` fuzz target).

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::op;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::Error;

/// No single record (a message, a schema) nor a chunk's decompressed records may claim more than
/// this; a corrupt length is refused before anything is allocated for it, and a decompression
/// bomb after at most this much output.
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

/// What the records read so far define: schemas, channels, per-topic counts.
#[derive(Default)]
struct State {
    schemas: HashMap<u16, (Arc<str>, Arc<str>)>,
    channels: HashMap<u16, Channel>,
    counts: HashMap<u16, u64>,
    topics: Option<Vec<String>>,
    /// The last message read, for errors: topic and index.
    last: Option<(Arc<str>, u64)>,
}

impl State {
    /// A schema, channel or message record; a message of a wanted topic is returned.
    fn record(&mut self, opcode: u8, data: &[u8]) -> Result<Option<Message>, String> {
        let mut r = Fields::new(data);
        match opcode {
            op::SCHEMA => {
                let id = r.u16()?;
                let name = r.string()?;
                let encoding = r.string()?;
                self.schemas.insert(id, (name.into(), encoding.into()));
            }
            op::CHANNEL => {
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
                let ch =
                    Channel { topic: topic.into(), schema, schema_encoding, message_encoding: message_encoding.into() };
                self.channels.insert(id, ch);
            }
            op::MESSAGE => {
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
                if self.topics.as_ref().is_some_and(|t| !t.iter().any(|t| **t == *channel.topic)) {
                    return Ok(None);
                }
                self.last = Some((channel.topic.clone(), index));
                return Ok(Some(Message { channel, index, log_time_ns: log_time, data: r.rest().to_vec() }));
            }
            _ => {}
        }
        Ok(None)
    }
}

/// A chunk record's records, decompressed (at most `limit` bytes) and checked against its CRC.
fn unchunk(data: &[u8], limit: usize) -> Result<Vec<u8>, String> {
    let mut r = Fields::new(data);
    let (_start, _end) = (r.u64()?, r.u64()?);
    let size = r.u64()?;
    let crc = r.u32()?;
    let compression = r.string()?;
    let compressed = r.u64()?;
    let records = r.take(usize::try_from(compressed).unwrap_or(usize::MAX), "the chunk's records")?;
    if size > limit as u64 {
        return Err(format!("a chunk declares {size} bytes of records (the limit is {limit})"));
    }
    let size = size as usize;
    let read_all = |mut d: Box<dyn Read + '_>| -> Result<Vec<u8>, String> {
        let mut out = Vec::with_capacity(size.min(records.len().saturating_mul(64)));
        // one byte more than declared tells a chunk that holds more than it says
        d.by_ref()
            .take(size as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| format!("a corrupt {compression} chunk: {e}"))?;
        Ok(out)
    };
    let out = match compression.as_str() {
        "" => records.to_vec(),
        "zstd" => {
            read_all(Box::new(zstd::stream::read::Decoder::with_buffer(records).map_err(|e| format!("zstd: {e}"))?))?
        }
        "lz4" => read_all(Box::new(lz4::Decoder::new(records).map_err(|e| format!("lz4: {e}"))?))?,
        other => return Err(format!("chunk compression `{other}` is not supported (zstd, lz4 or none)")),
    };
    if out.len() != size {
        return Err(format!("a chunk declares {size} bytes of records and holds {}", out.len()));
    }
    if crc != 0 && crc32fast::hash(&out) != crc {
        return Err("a chunk whose records do not match its CRC".into());
    }
    Ok(out)
}

/// The record at `pos` of a chunk's records: opcode, body, and where the next one starts.
fn inner_record(buf: &[u8], pos: usize) -> Result<(u8, &[u8], usize), String> {
    let mut r = Fields::new(&buf[pos..]);
    let opcode = r.take(1, "a record's opcode")?[0];
    let len = r.u64()?;
    let body = r.take(usize::try_from(len).unwrap_or(usize::MAX), "a record in a chunk")?;
    Ok((opcode, body, pos + 9 + body.len()))
}

/// The messages of a bag in file order (rosbag2 writes them in receive order), optionally only those
/// of some topics (the others are skipped without being copied).
pub struct Messages {
    path: PathBuf,
    file: Box<dyn Read + Send>,
    reader: LinearReader,
    state: State,
    /// The chunk being read: its records and the position of the next.
    chunk: Option<(Vec<u8>, usize)>,
    offset: u64,
    /// The bag's length: a read past it is a truncated bag, refused before anything is allocated.
    len: u64,
    limit: usize,
    failed: bool,
}

impl std::fmt::Debug for Messages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Messages").field("path", &self.path).field("offset", &self.offset).finish_non_exhaustive()
    }
}

fn reader_options(limit: usize) -> LinearReaderOptions {
    // chunks come whole and are decompressed here ([`unchunk`]); the record limit also keeps the
    // reader's own `opcode + length + len` from overflowing (a length near 2⁶⁴ panicked in it)
    LinearReaderOptions::default().with_emit_chunks(true).with_record_length_limit(limit)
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
        Self {
            path: path.to_path_buf(),
            file,
            reader: LinearReader::new_with_options(reader_options(RECORD_LIMIT)),
            state: State { topics: topics.map(<[String]>::to_vec), ..Default::default() },
            chunk: None,
            offset: 0,
            len,
            limit: RECORD_LIMIT,
            failed: false,
        }
    }

    /// A lower record limit than [`RECORD_LIMIT`] (a process with less memory to give, the fuzz
    /// harness); before the first read.
    pub fn with_record_limit(mut self, bytes: usize) -> Self {
        self.limit = bytes.min(RECORD_LIMIT);
        self.reader = LinearReader::new_with_options(reader_options(self.limit));
        self
    }

    /// The channels seen so far (all of them once the stream has ended).
    pub fn channels(&self) -> impl Iterator<Item = (&Channel, u64)> {
        self.state.channels.iter().map(|(id, c)| (c, self.state.counts.get(id).copied().unwrap_or(0)))
    }

    fn next_message(&mut self) -> Result<Option<Message>, Error> {
        self.next_inner().map_err(|what| {
            self.failed = true;
            let after = match &self.state.last {
                Some((t, i)) => format!("after message {i} of {t}"),
                None => "before the first message".into(),
            };
            Error::Bag { path: self.path.clone(), what: format!("{what} (at byte {}, {after})", self.offset) }
        })
    }

    fn next_inner(&mut self) -> Result<Option<Message>, String> {
        loop {
            // the records of the chunk being read first
            if let Some((buf, pos)) = self.chunk.take() {
                if pos < buf.len() {
                    let (opcode, body, next) = inner_record(&buf, pos)?;
                    let m = self.state.record(opcode, body)?;
                    self.chunk = Some((buf, next));
                    if m.is_some() {
                        return Ok(m);
                    }
                }
                continue;
            }
            let Some(event) = self.reader.next_event() else { return Ok(None) };
            let event = match event {
                Ok(e) => e,
                Err(mcap::McapError::UnexpectedEof) => {
                    return Err("the bag is truncated: it ends in the middle of a record".into());
                }
                Err(e) => return Err(format!("not a readable MCAP bag: {e}")),
            };
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    // the reader asks for what a record header declares, before it is checked
                    if n > self.limit {
                        return Err(format!("a record claims {n} bytes (the limit is {})", self.limit));
                    }
                    if n as u64 > self.len.saturating_sub(self.offset) {
                        return Err(format!(
                            "the bag is truncated: a record needs {n} more bytes, {} are left",
                            self.len.saturating_sub(self.offset)
                        ));
                    }
                    let got = match self.file.read(self.reader.insert(n)) {
                        Ok(g) => g,
                        Err(e) => return Err(format!("reading: {e}")),
                    };
                    self.offset += got as u64;
                    self.reader.notify_read(got);
                }
                LinearReadEvent::Record { opcode: op::CHUNK, data } => {
                    self.chunk = Some((unchunk(data, self.limit)?, 0));
                }
                LinearReadEvent::Record { opcode, data } => {
                    if let Some(m) = self.state.record(opcode, data)? {
                        return Ok(Some(m));
                    }
                }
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
