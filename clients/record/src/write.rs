//! Writing a recording.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::Metadata;
use mcap::{Attachment, Compression, WriteOptions, Writer};
use serde::Serialize;
use trackbus_schema::{BusStatus, FrameReport, Pose, PoseHeader, RawHeader, RawSample};

use crate::codec::{
    EncodeError, FRAME_SCHEMA, FRAME_SCHEMA_TEXT, FrameJson, MESSAGE_ENCODING, POSE_SCHEMA,
    POSE_SCHEMA_TEXT, PoseJson, RAW_SCHEMA, RAW_SCHEMA_TEXT, RawJson, SCHEMA_ENCODING,
    STATUS_SCHEMA, STATUS_SCHEMA_TEXT, StatusJson,
};
use crate::{PROFILE, Topic};

/// Chunks are closed at this size even before the next [`RecordingWriter::flush`].
pub const CHUNK_BYTES: u64 = 4 << 20;
/// zstd level of the chunks: level 3 is zstd's default, far faster than the
/// recorder needs and within 10–20 % of the best ratio on this JSON.
pub const ZSTD_LEVEL: u32 = 3;

/// Why a recording cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file cannot be created.
    #[error("cannot create {path}: {source}")]
    Create {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP writer failed (disk full, I/O error).
    #[error("cannot write the recording: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A message could not be encoded.
    #[error("cannot encode a message: {0}")]
    Encode(#[from] EncodeError),
}

/// Messages and bytes written to one channel.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChannelCount {
    /// Messages.
    pub messages: u64,
    /// Bytes of message data (JSON, before compression).
    pub bytes: u64,
}

#[derive(Debug)]
struct ChannelState {
    id: u16,
    sequence: u32,
    count: ChannelCount,
}

/// Writes a recording: MCAP with zstd-compressed chunks, JSON messages and
/// one JSON Schema per message type.
///
/// Chunks are built in memory and written whole, so the file on disk always
/// ends at a record boundary except while a write is under way: a recorder
/// killed with `kill -9` leaves a file readable up to its last chunk.
/// [`RecordingWriter::flush`] closes the chunk in progress and hands it to
/// the OS; the recorder calls it about once a second, which bounds what a
/// crash loses.
pub struct RecordingWriter {
    mcap: Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, ChannelState>,
    buf: Vec<u8>,
    path: PathBuf,
}

impl std::fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("path", &self.path)
            .field("channels", &self.channels.len())
            .finish()
    }
}

impl RecordingWriter {
    /// Creates (or truncates) `path` and writes the MCAP header.
    pub fn create(path: &Path) -> Result<Self, WriteError> {
        let file = File::create(path).map_err(|source| WriteError::Create {
            path: path.to_owned(),
            source,
        })?;
        let mcap = WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("trackbus_record ", env!("CARGO_PKG_VERSION")))
            .compression(Some(Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            .compression_threads(0)
            .chunk_size(Some(CHUNK_BYTES))
            // Chunks are assembled in memory and written in one piece: no
            // seeking back into a half-written chunk, so a crash cannot
            // leave one with a placeholder header.
            .disable_seeking(true)
            .create(BufWriter::new(file))?;
        Ok(Self {
            mcap,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            buf: Vec::with_capacity(1024),
            path: path.to_owned(),
        })
    }

    /// Stores a file (`lab.toml`, `registration.toml`) as an MCAP attachment.
    /// `log_time` is when it was in force (see [`crate::Clock`]).
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
        log_time: u64,
    ) -> Result<(), WriteError> {
        self.mcap.attach(&Attachment {
            log_time,
            create_time: log_time,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
            data: std::borrow::Cow::Borrowed(data),
        })?;
        Ok(())
    }

    /// Writes an MCAP metadata record.
    pub fn metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        self.mcap.write_metadata(&Metadata {
            name: name.to_owned(),
            metadata: entries,
        })?;
        Ok(())
    }

    fn schema_id(&mut self, topic: &Topic) -> Result<u16, WriteError> {
        let (name, text) = match topic {
            Topic::Raw(_) | Topic::Truth(_) => (RAW_SCHEMA, RAW_SCHEMA_TEXT),
            Topic::Pose(_) => (POSE_SCHEMA, POSE_SCHEMA_TEXT),
            Topic::Status => (STATUS_SCHEMA, STATUS_SCHEMA_TEXT),
            Topic::Frames(_) => (FRAME_SCHEMA, FRAME_SCHEMA_TEXT),
        };
        if let Some(id) = self.schemas.get(name) {
            return Ok(*id);
        }
        let id = self
            .mcap
            .add_schema(name, SCHEMA_ENCODING, text.as_bytes())?;
        self.schemas.insert(name, id);
        Ok(id)
    }

    fn write_json<T: Serialize>(
        &mut self,
        topic: &Topic,
        value: &T,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        let key = topic.to_string();
        if !self.channels.contains_key(&key) {
            let schema = self.schema_id(topic)?;
            let mut meta = BTreeMap::new();
            meta.insert("trackbus.kind".to_owned(), topic.kind().to_owned());
            if let Some(n) = topic.name() {
                meta.insert("trackbus.name".to_owned(), n.to_owned());
            }
            let id = self
                .mcap
                .add_channel(schema, &key, MESSAGE_ENCODING, &meta)?;
            self.channels.insert(
                key.clone(),
                ChannelState {
                    id,
                    sequence: 0,
                    count: ChannelCount::default(),
                },
            );
        }
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value).map_err(EncodeError::Json)?;
        let Some(ch) = self.channels.get_mut(&key) else {
            return Ok(());
        };
        let header = mcap::records::MessageHeader {
            channel_id: ch.id,
            sequence: ch.sequence,
            log_time,
            publish_time,
        };
        ch.sequence = ch.sequence.wrapping_add(1);
        ch.count.messages += 1;
        ch.count.bytes += self.buf.len() as u64;
        self.mcap.write_to_known_channel(&header, &self.buf)?;
        Ok(())
    }

    /// Writes a raw sample (on `/raw/<device>`, or `/truth/<device>` when
    /// `truth`). Fails with [`EncodeError::BadName`] for a corrupt device id.
    pub fn write_raw(
        &mut self,
        truth: bool,
        h: &RawHeader,
        s: &RawSample,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        let json = RawJson::encode(h, s)?;
        let topic = if truth {
            Topic::Truth(json.device.clone())
        } else {
            Topic::Raw(json.device.clone())
        };
        self.write_json(&topic, &json, log_time, publish_time)
    }

    /// Writes a pose on `/pose/<target>`.
    pub fn write_pose(
        &mut self,
        h: &PoseHeader,
        p: &Pose,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        let json = PoseJson::encode(h, p)?;
        let topic = Topic::Pose(json.target.clone());
        self.write_json(&topic, &json, log_time, publish_time)
    }

    /// Writes a status snapshot on `/status`.
    pub fn write_status(
        &mut self,
        s: &BusStatus,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        self.write_json(
            &Topic::Status,
            &StatusJson::encode(s),
            log_time,
            publish_time,
        )
    }

    /// Writes a frame report on `/frames/<renderer>`.
    pub fn write_frame(
        &mut self,
        f: &FrameReport,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), WriteError> {
        let json = FrameJson::encode(f)?;
        let topic = Topic::Frames(json.renderer.clone());
        self.write_json(&topic, &json, log_time, publish_time)
    }

    /// Closes the chunk in progress and hands everything to the OS.
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.mcap.flush()?;
        Ok(())
    }

    /// Per channel (by topic): messages and bytes written.
    pub fn counts(&self) -> BTreeMap<String, ChannelCount> {
        self.channels
            .iter()
            .map(|(k, v)| (k.clone(), v.count))
            .collect()
    }

    /// Writes the summary section and footer, and closes the file.
    pub fn finish(mut self) -> Result<(), WriteError> {
        self.mcap.finish()?;
        let mut file = self.mcap.into_inner();
        std::io::Write::flush(&mut file).map_err(|e| WriteError::Mcap(e.into()))?;
        Ok(())
    }
}
