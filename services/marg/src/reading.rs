//! What the parsers produce: one record as the device sent it, and the
//! parsers' counters.

/// One sample as the device sent it: in the device's units and axes,
/// before any conversion. A sensor the record does not carry is `None`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reading {
    /// The device's timestamp, in ticks of its counter.
    pub t_device_ticks: Option<u64>,
    /// The device's own sequence number (binary frames), to count samples
    /// lost on the way.
    pub seq: Option<u16>,
    /// Angular rate x, y, z.
    pub gyro: Option<[f64; 3]>,
    /// Acceleration x, y, z.
    pub accel: Option<[f64; 3]>,
    /// Magnetic field x, y, z.
    pub mag: Option<[f64; 3]>,
    /// Temperature, °C.
    pub temperature_c: Option<f64>,
}

/// A record and where it was in the bytes the parser was given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// The record.
    pub reading: Reading,
    /// Its length on the wire, bytes.
    pub wire_len: usize,
    /// Bytes of the same chunk that came after the record's last byte (so
    /// its arrival can be dated back from the chunk's).
    pub bytes_after: usize,
}

/// What the parsers counted since they were made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParseCounters {
    /// Records decoded.
    pub records: u64,
    /// Lines or reports with the right tag but a bad field, field count or
    /// length.
    pub malformed: u64,
    /// Lines or frames whose checksum did not match.
    pub checksum: u64,
    /// Text lines without a checksum although `require_checksum` is set.
    pub unchecked: u64,
    /// Lines, frames or reports that are not samples (other tags,
    /// comments, other report ids, unknown frame types): ignored.
    pub ignored: u64,
    /// Times the parser lost the framing and searched for the next record
    /// (an over-long line, bytes skipped to find a frame).
    pub resyncs: u64,
    /// Bytes thrown away while resynchronising.
    pub skipped_bytes: u64,
}

impl ParseCounters {
    /// The counters accumulated since `earlier`.
    pub fn since(&self, earlier: &ParseCounters) -> ParseCounters {
        ParseCounters {
            records: self.records - earlier.records,
            malformed: self.malformed - earlier.malformed,
            checksum: self.checksum - earlier.checksum,
            unchecked: self.unchecked - earlier.unchecked,
            ignored: self.ignored - earlier.ignored,
            resyncs: self.resyncs - earlier.resyncs,
            skipped_bytes: self.skipped_bytes - earlier.skipped_bytes,
        }
    }

    /// Records refused for a defect (malformed, checksum, unchecked).
    pub fn errors(&self) -> u64 {
        self.malformed + self.checksum + self.unchecked
    }
}
