//! The Fastrak wire protocol: command builders, the status answer, and the
//! parser of 32-byte binary records with its resynchronisation.
//!
//! No I/O here: [`Parser::feed`] takes the bytes of one read with the time
//! the read returned, and hands back every valid record with the estimated
//! arrival time of its first byte.
//!
//! A record (output list `2,11,0` in binary mode `f`, see
//! `shared/protocols/fastrak.md` §4.3):
//!
//! ```text
//! 0      '0'                 record type
//! 1      '1'..'4'            station
//! 2      ' ' or a letter     status / error code
//! 3..15  3 × f32 LE          x, y, z (inches, or cm after `u`)
//! 15..31 4 × f32 LE          quaternion w, x, y, z
//! 31     ' '                 end of record
//! ```

use std::time::Duration;

use trackbus_schema::UNIT_QUATERNION_TOLERANCE;
use trackbus_support::lab::fastrak::{Filter, Hemisphere, Units};

/// Length of one binary record.
pub const RECORD_LEN: usize = 32;
/// Bits on the wire per byte at 8N1: start, 8 data, stop.
pub const BITS_PER_BYTE: u64 = 10;
/// Largest position accepted, metres. The Fastrak's range is a few metres;
/// a bigger value is a corrupt record.
pub const MAX_POSITION_M: f64 = 25.0;
/// Length of a Fastrak status answer to `S`: 55 bytes (54 on some newer
/// InterSense units, which VRPN also accepts).
pub const STATUS_LEN: [usize; 2] = [55, 54];

/// Nanoseconds one byte takes on the wire at `baud` (8N1).
pub fn byte_nanos(baud: u32) -> u64 {
    BITS_PER_BYTE * 1_000_000_000 / u64::from(baud.max(1))
}

/// Nanoseconds a whole record takes on the wire at `baud`: the serial
/// transit time published with every sample.
pub fn record_transit_nanos(baud: u32) -> u64 {
    RECORD_LEN as u64 * BITS_PER_BYTE * 1_000_000_000 / u64::from(baud.max(1))
}

/// Command bytes. Single-letter commands take no carriage return; the
/// others end with one.
pub mod cmd {
    use super::*;

    /// Status request; the unit answers with a 55-byte status record.
    pub const STATUS: &[u8] = b"S";
    /// Leave continuous mode (polled mode).
    pub const STOP_CONTINUOUS: u8 = b'c';
    /// Carriage return: gets the unit out of a half-typed command.
    pub const CR: u8 = 0x0D;
    /// ^Y: re-initialise the unit (as after power-on).
    pub const REINIT: u8 = 0x19;
    /// Binary output format.
    pub const BINARY: &[u8] = b"f";
    /// Continuous output mode.
    pub const CONTINUOUS: &[u8] = b"C";

    /// Output list of `station`: position (2), quaternion (11), a space (0).
    pub fn output_list(station: u8) -> Vec<u8> {
        format!("O{station},2,11,0\r").into_bytes()
    }

    /// Hemisphere of `station`.
    pub fn hemisphere(station: u8, h: Hemisphere) -> Vec<u8> {
        let [p1, p2, p3] = h.vector();
        format!("H{station},{p1},{p2},{p3}\r").into_bytes()
    }

    /// Position units: `U` inches, `u` centimetres.
    pub fn units(u: Units) -> &'static [u8] {
        match u {
            Units::Inches => b"U",
            Units::Cm => b"u",
        }
    }

    /// Position filter (`x`).
    pub fn position_filter(f: &Filter) -> Vec<u8> {
        filter(b'x', f)
    }

    /// Attitude filter (`v`).
    pub fn attitude_filter(f: &Filter) -> Vec<u8> {
        filter(b'v', f)
    }

    fn filter(letter: u8, f: &Filter) -> Vec<u8> {
        let mut v = vec![letter];
        v.extend_from_slice(format!("{},{},{},{}\r", f.f, f.flow, f.fhigh, f.factor).as_bytes());
        v
    }

    /// One entry of `extra_commands`.
    #[derive(Debug, Clone, PartialEq)]
    pub enum Extra {
        /// Bytes to send (the command and its CR).
        Send(Vec<u8>),
        /// `*N`: sleep.
        Sleep(Duration),
    }

    /// An extra command as the driver sends it. The options were validated,
    /// so a sleep that does not parse cannot occur; it would sleep 0 s.
    pub fn extra(command: &str) -> Extra {
        match command.strip_prefix('*') {
            Some(secs) => Extra::Sleep(Duration::from_secs_f64(
                secs.trim().parse::<f64>().unwrap_or(0.0).clamp(0.0, 600.0),
            )),
            None => {
                let mut v = command.as_bytes().to_vec();
                v.push(CR);
                Extra::Send(v)
            }
        }
    }

    /// One byte of the escalating reset string and whether it is followed
    /// by the long re-initialisation wait.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct ResetByte {
        /// The byte.
        pub byte: u8,
        /// True for ^Y: wait `timing.reinit_ms` after it.
        pub reinit: bool,
    }

    /// The reset string for attempt `attempt` (1 = first), as VRPN builds
    /// it: `c` always; a CR first from the 2nd attempt; ^Y before `c` from
    /// the 3rd. VRPN's IS-900-only bytes (`t` toggles extended mode, `Y`
    /// tracking mode) are left out: this is a Fastrak driver and a toggle
    /// sent on every retry undoes itself.
    pub fn reset_string(attempt: u32) -> Vec<ResetByte> {
        let mut v = Vec::new();
        if attempt >= 2 {
            v.push(ResetByte {
                byte: CR,
                reinit: false,
            });
        }
        if attempt >= 3 {
            v.push(ResetByte {
                byte: REINIT,
                reinit: true,
            });
        }
        v.push(ResetByte {
            byte: STOP_CONTINUOUS,
            reinit: false,
        });
        v
    }
}

/// The unit's answer to `S`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StatusReport {
    /// The record as printable text (control characters dropped).
    pub text: String,
    /// Stray bytes before the record.
    pub skipped: usize,
}

/// Why the answer to `S` is not a status record.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StatusError {
    /// Nothing came back.
    #[error(
        "no answer to the status request (is the unit on, the cable in, and the baud rate the unit's?)"
    )]
    NoAnswer,
    /// Something came back that is not a status record.
    #[error(
        "bad status answer: {len} bytes {preview:?} (expected 55 bytes starting with '2' and ending in LF; garbage usually means a wrong baud rate)"
    )]
    Malformed {
        /// Bytes received.
        len: usize,
        /// The first bytes, escaped.
        preview: String,
    },
}

/// Finds the status record in `answer`: a `'2'` whose record ends with LF
/// exactly 55 (or 54) bytes later. Stray bytes before it are tolerated.
pub fn parse_status(answer: &[u8]) -> Result<StatusReport, StatusError> {
    if answer.is_empty() {
        return Err(StatusError::NoAnswer);
    }
    for (start, _) in answer.iter().enumerate().filter(|(_, b)| **b == b'2') {
        for len in STATUS_LEN {
            if answer.get(start + len - 1) == Some(&b'\n') {
                let rec = &answer[start..start + len];
                let text = rec
                    .iter()
                    .filter(|b| b.is_ascii_graphic() || **b == b' ')
                    .map(|b| char::from(*b))
                    .collect::<String>()
                    .trim_end()
                    .to_owned();
                return Ok(StatusReport {
                    text,
                    skipped: start,
                });
            }
        }
    }
    Err(StatusError::Malformed {
        len: answer.len(),
        preview: escape(&answer[..answer.len().min(24)]),
    })
}

/// Bytes as printable ASCII with escapes.
pub fn escape(bytes: &[u8]) -> String {
    bytes.escape_ascii().to_string()
}

/// One valid record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Station, 1 to 4.
    pub station: u8,
    /// Status character as received: `b' '` or a letter.
    pub status: u8,
    /// Position, metres.
    pub pos_m: [f64; 3],
    /// Orientation `[w, x, y, z]` as received (unit within
    /// [`UNIT_QUATERNION_TOLERANCE`]).
    pub wxyz: [f64; 4],
    /// Estimated monotonic time the first byte of the record arrived, ns.
    pub t_first_byte_nanos: u64,
}

/// Why a candidate record was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// Byte 1 is not a station `'1'..'4'`.
    Station,
    /// Byte 2 is neither a space nor a letter.
    Status,
    /// Byte 31 is not a space.
    Trailer,
    /// A float is NaN or infinite.
    NotFinite,
    /// The position is further than [`MAX_POSITION_M`].
    OutOfRange,
    /// The quaternion's norm is not 1.
    NotUnit,
}

impl Reject {
    /// Short name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Station => "bad station",
            Self::Status => "bad status byte",
            Self::Trailer => "no trailing space",
            Self::NotFinite => "non-finite value",
            Self::OutOfRange => "position out of range",
            Self::NotUnit => "quaternion not unit",
        }
    }
}

/// Counters of a [`Parser`] since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParserCounters {
    /// Valid records.
    pub records: u64,
    /// Times the parser lost (or had not yet found) the record boundary and
    /// searched for the next one: one per run of skipped bytes.
    pub resyncs: u64,
    /// Bytes thrown away while searching.
    pub bytes_skipped: u64,
    /// Candidates that started with `'0'` but failed a check.
    pub rejected: u64,
}

/// When the bytes of one read arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Arrival {
    /// Monotonic time the read returned, ns: the last byte arrived no later.
    pub t_read_nanos: u64,
    /// Earliest time any of these bytes can have arrived, ns: when the
    /// previous read found the input empty; 0 when unknown.
    pub t_floor_nanos: u64,
}

/// Pending bytes of one read.
#[derive(Debug, Clone, Copy)]
struct Segment {
    /// End (exclusive) of the read's bytes in the pending buffer.
    end: usize,
    arrival: Arrival,
}

/// The record parser and its resynchronisation state machine.
///
/// It looks for `'0'`, and once 32 bytes from there are in hand checks the
/// whole record (station, status byte, trailing space, finite floats,
/// position in range, unit quaternion). A record that fails is not the
/// start of a record: the search goes on from the *next byte* of the bytes
/// already received, so a bad byte costs at most the record it hit, never
/// the good records behind it (VRPN flushes the whole input buffer). Header
/// checks that need fewer bytes (station, status) are done as soon as the
/// bytes are there.
///
/// Arrival times: a byte at index `i` of a read of `n` bytes that returned
/// at `t` arrived no later than `t - (n - 1 - i) × byte time` (the bytes
/// after it needed that long on the wire) and no earlier than the previous
/// read that found the input empty; the parser takes the first, clamped to
/// the second.
#[derive(Debug)]
pub struct Parser {
    pending: Vec<u8>,
    segments: Vec<Segment>,
    byte_nanos: u64,
    metres_per_unit: f64,
    searching: bool,
    counters: ParserCounters,
    last_reject: Option<Reject>,
}

impl Parser {
    /// A parser for a link at `baud` whose positions are in `units`.
    pub fn new(baud: u32, units: Units) -> Self {
        Self {
            pending: Vec::with_capacity(4 * RECORD_LEN),
            segments: Vec::with_capacity(RECORD_LEN),
            byte_nanos: byte_nanos(baud),
            metres_per_unit: units.metres_per_unit(),
            searching: false,
            counters: ParserCounters::default(),
            last_reject: None,
        }
    }

    /// Forgets pending bytes (after reopening the port); counters stay.
    pub fn clear(&mut self) {
        self.pending.clear();
        self.segments.clear();
        self.searching = false;
    }

    /// Counters so far.
    pub fn counters(&self) -> ParserCounters {
        self.counters
    }

    /// Why the last refused candidate was refused.
    pub fn last_reject(&self) -> Option<Reject> {
        self.last_reject
    }

    /// Bytes held back as the start of a record not yet complete.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Parses the bytes of one read and calls `emit` for every valid record
    /// they complete, in order.
    pub fn feed(&mut self, bytes: &[u8], arrival: Arrival, mut emit: impl FnMut(Record)) {
        if bytes.is_empty() {
            return;
        }
        if self.pending.is_empty() {
            // Fast path: parse straight from the caller's buffer.
            let seg = [Segment {
                end: bytes.len(),
                arrival,
            }];
            let used = self.scan(bytes, &seg, &mut emit);
            if used < bytes.len() {
                self.pending.extend_from_slice(&bytes[used..]);
                self.segments.push(Segment {
                    end: bytes.len() - used,
                    arrival,
                });
            }
        } else {
            self.pending.extend_from_slice(bytes);
            self.segments.push(Segment {
                end: self.pending.len(),
                arrival,
            });
            // Taken out for the scan and put back: no allocation.
            let mut pending = std::mem::take(&mut self.pending);
            let mut segments = std::mem::take(&mut self.segments);
            let used = self.scan(&pending, &segments, &mut emit);
            pending.drain(..used);
            segments.retain_mut(|s| {
                if s.end > used {
                    s.end -= used;
                    true
                } else {
                    false
                }
            });
            self.pending = pending;
            self.segments = segments;
        }
    }

    /// Estimated arrival time of byte `i` of the scanned bytes.
    fn arrival_of(&self, segments: &[Segment], i: usize) -> u64 {
        let seg = segments
            .iter()
            .find(|s| s.end > i)
            .or(segments.last())
            .copied()
            .unwrap_or(Segment {
                end: i + 1,
                arrival: Arrival::default(),
            });
        let after = (seg.end.saturating_sub(i + 1)) as u64;
        seg.arrival
            .t_read_nanos
            .saturating_sub(after.saturating_mul(self.byte_nanos))
            .max(seg.arrival.t_floor_nanos)
    }

    /// Scans `data`, emitting records; returns how many bytes were used up
    /// (the rest is the start of an incomplete record).
    fn scan(&mut self, data: &[u8], segments: &[Segment], emit: &mut impl FnMut(Record)) -> usize {
        let mut p = 0;
        while p < data.len() {
            if data[p] != b'0' {
                let next = data[p..]
                    .iter()
                    .position(|b| *b == b'0')
                    .map_or(data.len(), |k| p + k);
                self.skip(next - p);
                p = next;
                continue;
            }
            let rest = &data[p..];
            if rest.len() < RECORD_LEN {
                // Check what can be checked now; wait for the rest.
                let early = match rest {
                    [_, s, ..] if !is_station(*s) => Some(Reject::Station),
                    [_, _, st, ..] if !is_status(*st) => Some(Reject::Status),
                    _ => None,
                };
                match early {
                    Some(r) => {
                        self.reject(r);
                        p += 1;
                        continue;
                    }
                    None => return p,
                }
            }
            let candidate: &[u8; RECORD_LEN] = match rest[..RECORD_LEN].try_into() {
                Ok(c) => c,
                Err(_) => return p,
            };
            match decode(candidate, self.metres_per_unit) {
                Ok((station, status, pos_m, wxyz)) => {
                    self.searching = false;
                    self.counters.records += 1;
                    emit(Record {
                        station,
                        status,
                        pos_m,
                        wxyz,
                        t_first_byte_nanos: self.arrival_of(segments, p),
                    });
                    p += RECORD_LEN;
                }
                Err(r) => {
                    self.reject(r);
                    p += 1;
                }
            }
        }
        p
    }

    /// A candidate at the current byte failed: that byte is skipped.
    fn reject(&mut self, r: Reject) {
        self.counters.rejected += 1;
        self.last_reject = Some(r);
        self.skip(1);
    }

    fn skip(&mut self, n: usize) {
        if n == 0 {
            return;
        }
        if !self.searching {
            self.searching = true;
            self.counters.resyncs += 1;
        }
        self.counters.bytes_skipped += n as u64;
    }
}

fn is_station(b: u8) -> bool {
    (b'1'..=b'4').contains(&b)
}

fn is_status(b: u8) -> bool {
    b == b' ' || b.is_ascii_alphabetic()
}

fn f32_at(c: &[u8; RECORD_LEN], at: usize) -> f32 {
    f32::from_le_bytes([c[at], c[at + 1], c[at + 2], c[at + 3]])
}

/// Checks and decodes one candidate: station, status, position (metres)
/// and quaternion.
#[allow(clippy::type_complexity)]
pub fn decode(
    c: &[u8; RECORD_LEN],
    metres_per_unit: f64,
) -> Result<(u8, u8, [f64; 3], [f64; 4]), Reject> {
    debug_assert_eq!(c[0], b'0');
    if !is_station(c[1]) {
        return Err(Reject::Station);
    }
    if !is_status(c[2]) {
        return Err(Reject::Status);
    }
    if c[31] != b' ' {
        return Err(Reject::Trailer);
    }
    let mut f = [0f64; 7];
    for (i, v) in f.iter_mut().enumerate() {
        *v = f64::from(f32_at(c, 3 + 4 * i));
    }
    if !f.iter().all(|v| v.is_finite()) {
        return Err(Reject::NotFinite);
    }
    let pos_m = [f[0], f[1], f[2]].map(|v| v * metres_per_unit);
    if pos_m.iter().any(|v| v.abs() > MAX_POSITION_M) {
        return Err(Reject::OutOfRange);
    }
    let wxyz = [f[3], f[4], f[5], f[6]];
    let norm = wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
        return Err(Reject::NotUnit);
    }
    Ok((c[1] - b'0', c[2], pos_m, wxyz))
}

/// Encodes a record as the unit sends it (for tests, the emulator and the
/// benchmark): position in the unit's units, quaternion `[w, x, y, z]`.
pub fn encode(station: u8, status: u8, pos: [f32; 3], wxyz: [f32; 4]) -> [u8; RECORD_LEN] {
    let mut r = [0u8; RECORD_LEN];
    r[0] = b'0';
    r[1] = b'0' + station;
    r[2] = status;
    for (i, v) in pos.iter().chain(wxyz.iter()).enumerate() {
        r[3 + 4 * i..7 + 4 * i].copy_from_slice(&v.to_le_bytes());
    }
    r[31] = b' ';
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    const BAUD: u32 = 38400;

    fn q(angle: f32) -> [f32; 4] {
        let (s, c) = (angle / 2.0).sin_cos();
        [c, 0.0, s * 0.6, s * 0.8]
    }

    fn rec(station: u8, i: u32) -> [u8; RECORD_LEN] {
        encode(
            station,
            b' ',
            [i as f32, -(i as f32) * 0.5, 10.0 + station as f32],
            q(i as f32 * 0.01),
        )
    }

    fn parse_all(p: &mut Parser, chunks: &[&[u8]]) -> Vec<Record> {
        let mut out = Vec::new();
        for (k, c) in chunks.iter().enumerate() {
            let t = 1_000_000_000 + k as u64 * 1_000_000;
            p.feed(
                c,
                Arrival {
                    t_read_nanos: t,
                    t_floor_nanos: 0,
                },
                |r| out.push(r),
            );
        }
        out
    }

    /// The x position of a record made by [`rec`], in inches.
    fn index_of(r: &Record) -> u32 {
        (r.pos_m[0] / 0.0254).round() as u32
    }

    #[test]
    fn decodes_a_record_into_metres_and_wxyz() {
        let bytes = encode(2, b'A', [10.0, -20.0, 5.5], [0.5, 0.5, -0.5, 0.5]);
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &[&bytes]);
        assert_eq!(out.len(), 1);
        let r = out[0];
        assert_eq!(r.station, 2);
        assert_eq!(r.status, b'A');
        assert_eq!(r.pos_m, [10.0 * 0.0254, -20.0 * 0.0254, 5.5 * 0.0254]);
        assert_eq!(r.wxyz, [0.5, 0.5, -0.5, 0.5]);
        assert_eq!(p.counters().records, 1);
        assert_eq!(p.counters().resyncs, 0);

        let mut p = Parser::new(BAUD, Units::Cm);
        let out = parse_all(&mut p, &[&bytes]);
        assert_eq!(out[0].pos_m, [0.1, -0.2, 0.055]);
    }

    #[test]
    fn every_check_refuses_a_bad_record() {
        let good = rec(1, 7);
        let mut cases: Vec<([u8; RECORD_LEN], Reject)> = Vec::new();
        let mut c = good;
        c[1] = b'5';
        cases.push((c, Reject::Station));
        let mut c = good;
        c[2] = b'#';
        cases.push((c, Reject::Status));
        let mut c = good;
        c[31] = b'x';
        cases.push((c, Reject::Trailer));
        cases.push((
            encode(1, b' ', [f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
            Reject::NotFinite,
        ));
        cases.push((
            encode(1, b' ', [0.0, f32::INFINITY, 0.0], [1.0, 0.0, 0.0, 0.0]),
            Reject::NotFinite,
        ));
        cases.push((
            encode(1, b' ', [5000.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
            Reject::OutOfRange,
        ));
        cases.push((
            encode(1, b' ', [0.0, 0.0, 0.0], [1.0, 0.1, 0.0, 0.0]),
            Reject::NotUnit,
        ));
        cases.push((encode(1, b' ', [0.0, 0.0, 0.0], [0.0; 4]), Reject::NotUnit));
        for (bytes, why) in cases {
            assert_eq!(decode(&bytes, 0.0254).map(|_| ()), Err(why));
            let mut p = Parser::new(BAUD, Units::Inches);
            let out = parse_all(&mut p, &[&bytes]);
            assert!(out.is_empty(), "{why:?}");
            assert!(p.counters().rejected >= 1);
        }
    }

    #[test]
    fn a_record_split_anywhere_is_reassembled_with_its_first_byte_time() {
        let stream: Vec<u8> = [rec(1, 1), rec(2, 2)].concat();
        for cut in 1..stream.len() {
            let mut p = Parser::new(BAUD, Units::Inches);
            let mut out = Vec::new();
            p.feed(
                &stream[..cut],
                Arrival {
                    t_read_nanos: 100_000_000,
                    t_floor_nanos: 0,
                },
                |r| out.push(r),
            );
            p.feed(
                &stream[cut..],
                Arrival {
                    t_read_nanos: 200_000_000,
                    t_floor_nanos: 100_000_000,
                },
                |r| out.push(r),
            );
            assert_eq!(out.len(), 2, "cut {cut}");
            assert_eq!(out.iter().map(index_of).collect::<Vec<_>>(), [1, 2]);
            assert_eq!(p.counters().resyncs, 0, "cut {cut}");
            assert_eq!(p.pending(), 0);
            let b = byte_nanos(BAUD);
            // First record starts in the first read at index 0.
            assert_eq!(
                out[0].t_first_byte_nanos,
                100_000_000 - (cut as u64 - 1) * b
            );
            // Second record starts at 32: in the first read if cut > 32.
            let want = if cut > 32 {
                100_000_000 - (cut as u64 - 33) * b
            } else {
                // In the second read, clamped to its floor.
                (200_000_000 - (stream.len() as u64 - 33) * b).max(100_000_000)
            };
            assert_eq!(out[1].t_first_byte_nanos, want, "cut {cut}");
        }
    }

    #[test]
    fn byte_by_byte_feeding_finds_every_record() {
        let stream: Vec<u8> = (0..20).flat_map(|i| rec(1 + (i % 4) as u8, i)).collect();
        let chunks: Vec<&[u8]> = stream.chunks(1).collect();
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &chunks);
        assert_eq!(
            out.iter().map(index_of).collect::<Vec<_>>(),
            (0..20).collect::<Vec<_>>()
        );
        // Each record's time is the time of the read that brought its '0'.
        for (i, r) in out.iter().enumerate() {
            assert_eq!(
                r.t_first_byte_nanos,
                1_000_000_000 + (i as u64 * 32) * 1_000_000
            );
        }
    }

    #[test]
    fn garbage_costs_only_itself_not_the_records_behind_it() {
        let mut stream = Vec::new();
        stream.extend_from_slice(&rec(1, 1));
        stream.extend_from_slice(b"\xff\x00garbage 0 00 0\r\n");
        stream.extend_from_slice(&rec(2, 2));
        stream.extend_from_slice(&rec(1, 3)[..17]); // a partial record
        stream.extend_from_slice(&rec(2, 4));
        stream.extend_from_slice(&rec(3, 5));
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &[&stream]);
        assert_eq!(out.iter().map(index_of).collect::<Vec<_>>(), [1, 2, 4, 5]);
        let c = p.counters();
        assert_eq!(c.records, 4);
        assert_eq!(c.resyncs, 2);
        assert_eq!(c.bytes_skipped, 18 + 17);
    }

    #[test]
    fn stray_text_before_the_stream_is_one_resync() {
        let mut stream = b"21S  status left over\r\n".to_vec();
        stream.extend_from_slice(&rec(1, 9));
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &[&stream]);
        assert_eq!(out.len(), 1);
        assert_eq!(p.counters().resyncs, 1);
        assert_eq!(p.counters().bytes_skipped, 23);
    }

    #[test]
    fn an_incomplete_candidate_with_a_bad_header_is_dropped_at_once() {
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &[b"09", b"0 #"]);
        assert!(out.is_empty());
        assert_eq!(p.pending(), 0);
        assert_eq!(p.counters().rejected, 2);
        // A plausible start is kept.
        let out = parse_all(&mut p, &[b"01 "]);
        assert!(out.is_empty());
        assert_eq!(p.pending(), 3);
    }

    #[test]
    fn pending_bytes_are_searched_again_after_a_failed_candidate() {
        // A partial record whose remaining bytes arrive as the start of a
        // good record: the good record starts inside what was pending.
        let good = rec(4, 11);
        let mut first = b"01 ".to_vec();
        first.extend_from_slice(&good[..10]);
        let mut p = Parser::new(BAUD, Units::Inches);
        let out = parse_all(&mut p, &[&first, &good[10..]]);
        assert_eq!(out.iter().map(index_of).collect::<Vec<_>>(), [11]);
        assert_eq!(p.counters().bytes_skipped, 3);
    }

    #[test]
    fn floor_clamps_arrival_of_a_burst() {
        let stream: Vec<u8> = (0..4).flat_map(|i| rec(1, i)).collect();
        let mut p = Parser::new(115200, Units::Inches);
        let mut out = Vec::new();
        p.feed(
            &stream,
            Arrival {
                t_read_nanos: 50_000_000,
                t_floor_nanos: 45_000_000,
            },
            |r| out.push(r),
        );
        let b = byte_nanos(115200);
        // The last record started 31 bytes before the read returned...
        assert_eq!(out[3].t_first_byte_nanos, 50_000_000 - 31 * b);
        // ...the earlier ones would have to predate the floor: clamped.
        for r in &out[..3] {
            assert_eq!(r.t_first_byte_nanos, 45_000_000);
        }
    }

    /// xorshift64*: a deterministic generator for the fuzz-style test.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    #[test]
    fn random_garbage_and_chunking_never_lose_or_invent_a_record() {
        for seed in 1..=300u64 {
            let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut stream = Vec::new();
            let mut good = Vec::new();
            for i in 0..60u32 {
                match rng.below(6) {
                    // Random bytes, often with '0' and plausible headers.
                    0 => {
                        for _ in 0..rng.below(70) {
                            let b = match rng.below(4) {
                                0 => b'0',
                                1 => b'1' + rng.below(4) as u8,
                                2 => b' ',
                                _ => rng.next() as u8,
                            };
                            stream.push(b);
                        }
                    }
                    // A truncated record.
                    1 => {
                        let r = rec(1 + rng.below(4) as u8, 10_000 + i);
                        stream.extend_from_slice(&r[..1 + rng.below(31) as usize]);
                    }
                    // A record with one byte replaced, at a framing byte or in
                    // the quaternion's exponent: detectable.
                    2 => {
                        let mut r = rec(1 + rng.below(4) as u8, 20_000 + i);
                        match [0usize, 1, 2, 18, 22, 26, 30, 31][rng.below(8) as usize] {
                            0 => r[0] = b'1',
                            1 => r[1] = b'9',
                            2 => r[2] = b'#',
                            31 => r[31] = b'x',
                            // The top exponent bit of a quaternion component
                            // (|v| <= 1 becomes >= 2): the norm is off.
                            at => r[at] ^= 0x40,
                        }
                        stream.extend_from_slice(&r);
                    }
                    _ => {
                        good.push(i);
                        stream.extend_from_slice(&rec(1 + (i % 4) as u8, i));
                    }
                }
            }
            let mut chunks = Vec::new();
            let mut at = 0;
            while at < stream.len() {
                let n = (1 + rng.below(80) as usize).min(stream.len() - at);
                chunks.push(&stream[at..at + n]);
                at += n;
            }
            let mut p = Parser::new(BAUD, Units::Inches);
            let out = parse_all(&mut p, &chunks);
            let got: Vec<u32> = out.iter().map(index_of).collect();
            assert_eq!(got, good, "seed {seed}");
            for r in &out {
                let want = rec(r.station, index_of(r));
                let (st, status, pos_m, wxyz) = decode(&want, 0.0254).unwrap();
                assert_eq!(
                    (r.station, r.status, r.pos_m, r.wxyz),
                    (st, status, pos_m, wxyz)
                );
            }
        }
    }

    #[test]
    fn transit_time_follows_the_baud_rate() {
        assert_eq!(byte_nanos(38400), 260_416);
        assert_eq!(record_transit_nanos(38400), 8_333_333);
        assert_eq!(record_transit_nanos(115200), 2_777_777);
        assert_eq!(record_transit_nanos(19200), 16_666_666);
    }

    #[test]
    fn commands_are_what_the_manual_and_vrpn_send() {
        assert_eq!(cmd::output_list(3), b"O3,2,11,0\r");
        assert_eq!(cmd::hemisphere(1, Hemisphere::XPlus), b"H1,1,0,0\r");
        assert_eq!(cmd::hemisphere(4, Hemisphere::ZMinus), b"H4,0,0,-1\r");
        assert_eq!(cmd::units(Units::Inches), b"U");
        assert_eq!(cmd::units(Units::Cm), b"u");
        let f = Filter {
            f: 0.2,
            flow: 0.2,
            fhigh: 0.8,
            factor: 0.8,
        };
        assert_eq!(cmd::position_filter(&f), b"x0.2,0.2,0.8,0.8\r");
        assert_eq!(cmd::attitude_filter(&f), b"v0.2,0.2,0.8,0.8\r");
        assert_eq!(cmd::extra("e1,0"), cmd::Extra::Send(b"e1,0\r".to_vec()));
        assert_eq!(
            cmd::extra("*1.5"),
            cmd::Extra::Sleep(Duration::from_millis(1500))
        );
        let bytes = |a| {
            cmd::reset_string(a)
                .iter()
                .map(|b| b.byte)
                .collect::<Vec<_>>()
        };
        assert_eq!(bytes(1), b"c");
        assert_eq!(bytes(2), b"\rc");
        assert_eq!(bytes(3), b"\r\x19c");
        assert!(cmd::reset_string(7)[1].reinit);
    }

    #[test]
    fn status_answers() {
        let mut status = b"21S".to_vec();
        status.extend_from_slice(&[b'x'; 50]);
        status.extend_from_slice(b"\r\n");
        assert_eq!(status.len(), 55);
        let r = parse_status(&status).unwrap();
        assert_eq!(r.skipped, 0);
        assert!(r.text.starts_with("21S"));
        let mut late = b"\x00junk".to_vec();
        late.extend_from_slice(&status);
        assert_eq!(parse_status(&late).unwrap().skipped, 5);
        assert_eq!(
            parse_status(&status[1..]).map(|_| ()),
            Err(StatusError::Malformed {
                len: 54,
                preview: "1Sxxxxxxxxxxxxxxxxxxxxxx".into()
            })
        );
        assert_eq!(parse_status(b""), Err(StatusError::NoAnswer));
        assert!(parse_status(&status[..40]).is_err());
    }
}
