//! Recordings of a trackbus bus: MCAP files that `trackbus record` writes
//! and `trackbus replay` and `trackbus eval --from` read.
//!
//! A recording holds every raw sample (`/raw/<device>`), the ground truth of
//! simulated devices (`/truth/<device>`), every pose (`/pose/<target>`),
//! the bus status (`/status`), renderers' frame reports
//! (`/frames/<renderer>`), and the `lab.toml` and `registration.toml` in
//! force as attachments. Messages are JSON ([`codec`]), one JSON Schema per
//! message type, chunks compressed with zstd. `docs/record.md` describes
//! the format for people and other tools.
//!
//! Writing: [`RecordingWriter`] (used by `trackbus record`).
//!
//! Reading, two ways:
//! - [`Recording::load`] reads a whole file into memory, decoded into the
//!   schema types, with the lab and registration text:
//!
//!   ```no_run
//!   use trackbus_record::Recording;
//!   let rec = Recording::load("session.mcap".as_ref())?;
//!   println!("lab: {:?}", rec.lab_toml);
//!   for (header, pose) in rec.poses() {
//!       println!("{} {:?} at {}", pose.target, pose.pos_m, header.t_sample_nanos);
//!   }
//!   for (header, sample) in rec.truth() {
//!       println!("truth of {} seq {}: {:?}", header.device, header.seq, sample.measurement());
//!   }
//!   # Ok::<(), trackbus_record::ReadError>(())
//!   ```
//!
//! - [`RecordingReader`] streams [`Entry`]s (messages, attachments,
//!   metadata) in file order without loading the file, for long recordings.
//!
//! Both read files a crashed recorder left (no summary or footer) up to the
//! last complete record and say so ([`Recording::truncated`]).
//!
//! Stamps inside messages are `CLOCK_MONOTONIC` nanoseconds of the
//! recording host, exactly as on the bus. An MCAP message's `log_time` and
//! `publish_time` are Unix-epoch nanoseconds (what Foxglove shows as the
//! time of day): the monotonic stamp plus the offset
//! [`Clock::unix_minus_monotonic_nanos`], stored in the
//! `trackbus.recording` metadata.

pub mod codec;
mod read;
mod write;

use std::fmt;

pub use read::{Body, ChannelInfo, Entry, Message, ReadError, Recording, RecordingReader};
pub use write::{CHUNK_BYTES, ChannelCount, RecordingWriter, WriteError, ZSTD_LEVEL};

/// MCAP profile of trackbus recordings.
pub const PROFILE: &str = "trackbus";
/// Attachment name of the lab file.
pub const LAB_ATTACHMENT: &str = "lab.toml";
/// Attachment name of the registration file (one per version in force).
pub const REGISTRATION_ATTACHMENT: &str = "registration.toml";
/// Media type of both attachments.
pub const TOML_MEDIA_TYPE: &str = "application/toml";
/// Metadata record written at the start: bus, host, clock, command line.
pub const INFO_METADATA: &str = "trackbus.recording";
/// Metadata record written on a clean stop: counts and drops.
pub const SUMMARY_METADATA: &str = "trackbus.summary";
/// Key of [`INFO_METADATA`] holding [`Clock::unix_minus_monotonic_nanos`].
pub const CLOCK_OFFSET_KEY: &str = "unix_minus_monotonic_nanos";

/// What a channel of a recording carries.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// `/raw/<device>`: raw samples of one device.
    Raw(String),
    /// `/truth/<device>`: ground truth of one simulated device.
    Truth(String),
    /// `/pose/<target>`: every pose of one target.
    Pose(String),
    /// `/status`: bus status snapshots.
    Status,
    /// `/frames/<renderer>`: frame reports of one renderer.
    Frames(String),
}

impl Topic {
    /// The topic for a channel name, if it is one trackbus writes.
    pub fn parse(topic: &str) -> Option<Self> {
        if topic == "/status" {
            return Some(Self::Status);
        }
        let rest = topic.strip_prefix('/')?;
        let (kind, name) = rest.split_once('/')?;
        if name.is_empty() || name.contains('/') {
            return None;
        }
        let name = name.to_owned();
        Some(match kind {
            "raw" => Self::Raw(name),
            "truth" => Self::Truth(name),
            "pose" => Self::Pose(name),
            "frames" => Self::Frames(name),
            _ => return None,
        })
    }

    /// `raw`, `truth`, `pose`, `status` or `frames`.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Raw(_) => "raw",
            Self::Truth(_) => "truth",
            Self::Pose(_) => "pose",
            Self::Status => "status",
            Self::Frames(_) => "frames",
        }
    }

    /// The device, target or renderer name, if the topic has one.
    pub fn name(&self) -> Option<&str> {
        match self {
            Self::Raw(n) | Self::Truth(n) | Self::Pose(n) | Self::Frames(n) => Some(n),
            Self::Status => None,
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.name() {
            Some(n) => write!(f, "/{}/{n}", self.kind()),
            None => write!(f, "/{}", self.kind()),
        }
    }
}

/// The mapping from the bus's monotonic stamps to MCAP's Unix-epoch times,
/// measured once when recording starts (so log times never jump when the
/// wall clock is adjusted).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Clock {
    /// Unix time minus monotonic time, ns.
    pub unix_minus_monotonic_nanos: i128,
}

impl Clock {
    /// Measures the offset now.
    pub fn measure() -> Self {
        let mono = trackbus_schema::now_nanos();
        // The one wall-clock read: MCAP times are Unix time; every stamp on
        // the bus stays monotonic.
        #[allow(clippy::disallowed_methods)]
        let unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i128)
            .unwrap_or(0);
        Self {
            unix_minus_monotonic_nanos: unix - i128::from(mono),
        }
    }

    /// The Unix time of a monotonic stamp (0 for 0: no stamp).
    pub fn unix(&self, monotonic_nanos: u64) -> u64 {
        if monotonic_nanos == 0 {
            return 0;
        }
        (i128::from(monotonic_nanos) + self.unix_minus_monotonic_nanos).clamp(0, u64::MAX as i128)
            as u64
    }

    /// The monotonic stamp of a Unix time.
    pub fn monotonic(&self, unix_nanos: u64) -> u64 {
        (i128::from(unix_nanos) - self.unix_minus_monotonic_nanos).clamp(0, u64::MAX as i128) as u64
    }
}

#[cfg(test)]
mod tests;
