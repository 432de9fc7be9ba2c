//! Reading a recording.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use trackbus_schema::{BusStatus, FrameReport, Pose, PoseHeader, RawHeader, RawSample};

use crate::codec::{
    DecodeError, FRAME_SCHEMA, FrameJson, MESSAGE_ENCODING, POSE_SCHEMA, PoseJson, RAW_SCHEMA,
    RawJson, STATUS_SCHEMA, StatusJson, parse,
};
use crate::{INFO_METADATA, LAB_ATTACHMENT, REGISTRATION_ATTACHMENT, SUMMARY_METADATA, Topic};

/// Why a recording cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file cannot be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not MCAP, or is damaged before its end.
    #[error("{path} is not a readable MCAP file: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The MCAP reader's error.
        #[source]
        source: McapError,
    },
}

/// One channel of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    /// MCAP channel id.
    pub id: u16,
    /// The topic as written (`/raw/head-tracker`).
    pub topic: String,
    /// What the topic means, when it is one trackbus writes.
    pub kind: Option<Topic>,
    /// Schema name (`trackbus.RawSample`), empty when none.
    pub schema: String,
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// Channel metadata.
    pub metadata: BTreeMap<String, String>,
}

/// A message decoded into the schema types.
#[derive(Debug, Clone)]
pub enum Body {
    /// A raw sample (`/raw/<device>`).
    Raw(RawHeader, RawSample),
    /// Ground truth of a simulated device (`/truth/<device>`).
    Truth(RawHeader, RawSample),
    /// A pose (`/pose/<target>`).
    Pose(PoseHeader, Pose),
    /// A bus status snapshot (`/status`).
    Status(Box<BusStatus>),
    /// A frame report (`/frames/<renderer>`).
    Frame(FrameReport),
    /// A trackbus message that does not decode (a kind this build does not
    /// know, or a damaged message): skipped by replay, counted.
    Undecodable(String),
    /// A channel trackbus does not write (another tool added it).
    Foreign(Vec<u8>),
}

/// One message.
#[derive(Debug, Clone)]
pub struct Message {
    /// Its channel.
    pub channel: Arc<ChannelInfo>,
    /// MCAP sequence number within the channel.
    pub sequence: u32,
    /// When the recorder received it (see [`crate::Clock`]).
    pub log_time: u64,
    /// When it was published on the bus (same clock as `log_time`).
    pub publish_time: u64,
    /// The decoded message.
    pub body: Body,
}

/// What a recording holds, in file order.
// Messages are nearly every entry: boxing them would cost an allocation
// each for the rare attachment's sake.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Entry {
    /// A message.
    Message(Message),
    /// An attached file (`lab.toml`, `registration.toml`).
    Attachment {
        /// File name.
        name: String,
        /// Media type.
        media_type: String,
        /// When it was in force.
        log_time: u64,
        /// Its bytes.
        data: Vec<u8>,
    },
    /// A metadata record.
    Metadata {
        /// Record name (`trackbus.recording`, `trackbus.summary`).
        name: String,
        /// Its entries.
        entries: BTreeMap<String, String>,
    },
}

fn decode(kind: &Option<Topic>, schema: &str, encoding: &str, data: &[u8]) -> Body {
    if encoding != MESSAGE_ENCODING {
        return Body::Foreign(data.to_vec());
    }
    let result: Result<Body, DecodeError> = match (kind, schema) {
        (Some(Topic::Raw(_)), RAW_SCHEMA) => parse::<RawJson>(RAW_SCHEMA, data)
            .and_then(|j| j.decode())
            .map(|(h, s)| Body::Raw(h, s)),
        (Some(Topic::Truth(_)), RAW_SCHEMA) => parse::<RawJson>(RAW_SCHEMA, data)
            .and_then(|j| j.decode())
            .map(|(h, s)| Body::Truth(h, s)),
        (Some(Topic::Pose(_)), POSE_SCHEMA) => parse::<PoseJson>(POSE_SCHEMA, data)
            .and_then(|j| j.decode())
            .map(|(h, p)| Body::Pose(h, p)),
        (Some(Topic::Status), STATUS_SCHEMA) => parse::<StatusJson>(STATUS_SCHEMA, data)
            .and_then(|j| j.decode())
            .map(Body::Status),
        (Some(Topic::Frames(_)), FRAME_SCHEMA) => parse::<FrameJson>(FRAME_SCHEMA, data)
            .and_then(|j| j.decode())
            .map(Body::Frame),
        _ => return Body::Foreign(data.to_vec()),
    };
    result.unwrap_or_else(|e| Body::Undecodable(e.to_string()))
}

/// Reads a recording from start to end without loading it whole (memory
/// grows with the largest chunk, not the file). Works on files a crashed
/// recorder left (no summary, no footer): it yields everything up to the
/// last complete record, then stops, and [`RecordingReader::truncated`]
/// says so.
pub struct RecordingReader<R: Read> {
    source: R,
    reader: LinearReader,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    path: PathBuf,
    done: bool,
    truncated: bool,
    bytes_read: u64,
}

impl<R: Read> std::fmt::Debug for RecordingReader<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingReader")
            .field("path", &self.path)
            .field("truncated", &self.truncated)
            .finish()
    }
}

impl RecordingReader<BufReader<File>> {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let file = File::open(path).map_err(|source| ReadError::Io {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self::new(BufReader::with_capacity(1 << 16, file), path))
    }
}

impl<R: Read> RecordingReader<R> {
    /// Reads from `source`; `path` names it in errors.
    pub fn new(source: R, path: &Path) -> Self {
        Self {
            source,
            // Stop at the data-end record (the summary repeats what was
            // read); a file without one (a crashed recorder) ends at EOF.
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default()
                    .with_skip_end_magic(true)
                    .with_validate_chunk_crcs(true),
            ),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            path: path.to_owned(),
            done: false,
            truncated: false,
            bytes_read: 0,
        }
    }

    /// The file ended inside a record: the recorder was killed (or the disk
    /// filled) while writing. Everything before it was read.
    pub fn truncated(&self) -> bool {
        self.truncated
    }

    /// Bytes read from the file so far.
    pub fn bytes_read(&self) -> u64 {
        self.bytes_read
    }

    /// The channels seen so far.
    pub fn channels(&self) -> impl Iterator<Item = &Arc<ChannelInfo>> {
        self.channels.values()
    }

    fn mcap_error(&self, source: McapError) -> ReadError {
        ReadError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn handle(&mut self, opcode: u8, data: &[u8]) -> Result<Option<Entry>, McapError> {
        Ok(match mcap::parse_record(opcode, data)? {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
                None
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                let info = ChannelInfo {
                    id: c.id,
                    kind: Topic::parse(&c.topic),
                    topic: c.topic,
                    schema,
                    message_encoding: c.message_encoding,
                    metadata: c.metadata,
                };
                self.channels.insert(c.id, Arc::new(info));
                None
            }
            Record::Message { header, data } => {
                let Some(channel) = self.channels.get(&header.channel_id).cloned() else {
                    return Err(McapError::UnknownChannel(
                        header.sequence,
                        header.channel_id,
                    ));
                };
                let body = decode(
                    &channel.kind,
                    &channel.schema,
                    &channel.message_encoding,
                    &data,
                );
                Some(Entry::Message(Message {
                    channel,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    body,
                }))
            }
            Record::Attachment { header, data, .. } => Some(Entry::Attachment {
                name: header.name,
                media_type: header.media_type,
                log_time: header.log_time,
                data: data.into_owned(),
            }),
            Record::Metadata(m) => Some(Entry::Metadata {
                name: m.name,
                entries: m.metadata,
            }),
            _ => None,
        })
    }
}

impl<R: Read> Iterator for RecordingReader<R> {
    type Item = Result<Entry, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return None;
                }
                Some(Ok(e)) => e,
                Some(Err(McapError::UnexpectedEof)) => {
                    self.done = true;
                    self.truncated = true;
                    return None;
                }
                Some(Err(e)) => {
                    self.done = true;
                    return Some(Err(self.mcap_error(e)));
                }
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let n = loop {
                        match self.source.read(self.reader.insert(need)) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(source) => {
                                self.done = true;
                                return Some(Err(ReadError::Io {
                                    path: self.path.clone(),
                                    source,
                                }));
                            }
                        }
                    };
                    self.bytes_read += n as u64;
                    self.reader.notify_read(n);
                }
                LinearReadEvent::Record { data, opcode } => {
                    // The record borrows the reader's buffer: copy what we keep.
                    let data = data.to_vec();
                    match self.handle(opcode, &data) {
                        Ok(Some(entry)) => return Some(Ok(entry)),
                        Ok(None) => {}
                        Err(e) => {
                            self.done = true;
                            return Some(Err(self.mcap_error(e)));
                        }
                    }
                }
            }
        }
    }
}

/// A whole recording in memory: for evaluation of recordings that fit
/// (a minute of the demo lab is a few MB).
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// Every message, in file order (the order the recorder received them).
    pub messages: Vec<Message>,
    /// The `lab.toml` in force when recording started, if the recorder had one.
    pub lab_toml: Option<String>,
    /// Every `registration.toml` in force during the recording, with the
    /// time it came into force (the first at the start).
    pub registrations: Vec<(u64, String)>,
    /// Other attachments: `(name, log_time, bytes)`.
    pub other_attachments: Vec<(String, u64, Vec<u8>)>,
    /// The `trackbus.recording` metadata (bus, host, clock offset, ...).
    pub info: BTreeMap<String, String>,
    /// The `trackbus.summary` metadata the recorder writes when it stops
    /// cleanly (counts, drops); `None` after a crash.
    pub summary: Option<BTreeMap<String, String>>,
    /// The file ended inside a record (the recorder crashed).
    pub truncated: bool,
}

impl Recording {
    /// Reads all of `path`.
    pub fn load(path: &Path) -> Result<Self, ReadError> {
        let mut reader = RecordingReader::open(path)?;
        let mut out = Recording::default();
        for entry in reader.by_ref() {
            match entry? {
                Entry::Message(m) => out.messages.push(m),
                Entry::Attachment {
                    name,
                    log_time,
                    data,
                    ..
                } => match name.as_str() {
                    LAB_ATTACHMENT if out.lab_toml.is_none() => {
                        out.lab_toml = Some(String::from_utf8_lossy(&data).into_owned())
                    }
                    REGISTRATION_ATTACHMENT => out
                        .registrations
                        .push((log_time, String::from_utf8_lossy(&data).into_owned())),
                    _ => out.other_attachments.push((name, log_time, data)),
                },
                Entry::Metadata { name, entries } => match name.as_str() {
                    INFO_METADATA => out.info = entries,
                    SUMMARY_METADATA => out.summary = Some(entries),
                    _ => {}
                },
            }
        }
        out.truncated = reader.truncated();
        Ok(out)
    }

    /// The registration in force at the start, if one was recorded.
    pub fn registration_toml(&self) -> Option<&str> {
        self.registrations.first().map(|(_, t)| t.as_str())
    }

    /// Raw samples, in file order.
    pub fn raw(&self) -> impl Iterator<Item = (&RawHeader, &RawSample)> {
        self.messages.iter().filter_map(|m| match &m.body {
            Body::Raw(h, s) => Some((h, s)),
            _ => None,
        })
    }

    /// Ground-truth samples, in file order.
    pub fn truth(&self) -> impl Iterator<Item = (&RawHeader, &RawSample)> {
        self.messages.iter().filter_map(|m| match &m.body {
            Body::Truth(h, s) => Some((h, s)),
            _ => None,
        })
    }

    /// Poses, in file order.
    pub fn poses(&self) -> impl Iterator<Item = (&PoseHeader, &Pose)> {
        self.messages.iter().filter_map(|m| match &m.body {
            Body::Pose(h, p) => Some((h, p)),
            _ => None,
        })
    }

    /// Status snapshots, in file order.
    pub fn statuses(&self) -> impl Iterator<Item = &BusStatus> {
        self.messages.iter().filter_map(|m| match &m.body {
            Body::Status(s) => Some(&**s),
            _ => None,
        })
    }

    /// Frame reports, in file order.
    pub fn frames(&self) -> impl Iterator<Item = &FrameReport> {
        self.messages.iter().filter_map(|m| match &m.body {
            Body::Frame(f) => Some(f),
            _ => None,
        })
    }
}
