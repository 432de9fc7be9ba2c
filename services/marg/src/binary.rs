//! The binary framed protocol, for rates the text lines cannot carry.
//!
//! ```text
//! byte  0     1     2     3     4 .. 4+len-1   4+len  5+len
//!       0xA5  0x5A  type  len   payload        CRC-16 (little-endian)
//! ```
//!
//! The CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, initial value 0xFFFF,
//! no reflection, no final XOR; `"123456789"` gives 0x29B1) over `type`,
//! `len` and the payload. Every multi-byte field is little-endian.
//!
//! Frame type 0x01, a MARG sample, has a 48-byte payload:
//!
//! | offset | type | field |
//! |---|---|---|
//! | 0 | u16 | sequence number, +1 per sample (wraps) |
//! | 2 | u16 | flags: bit 0 gyro, 1 accel, 2 mag, 3 temperature, 4 timestamp valid |
//! | 4 | u32 | device timestamp, µs (wraps after 71.6 min) |
//! | 8 | 3 × f32 | gyro x, y, z, in `units.gyro` |
//! | 20 | 3 × f32 | accel x, y, z, in `units.accel` |
//! | 32 | 3 × f32 | mag x, y, z, in `units.mag` |
//! | 44 | f32 | temperature, °C |
//!
//! Frames of other types with a good CRC are counted and skipped, so a
//! firmware may send other frames on the same link.

use crate::reading::{ParseCounters, Reading, Record};

/// First sync byte.
pub const SYNC0: u8 = 0xA5;
/// Second sync byte.
pub const SYNC1: u8 = 0x5A;
/// Frame type of a MARG sample.
pub const TYPE_MARG: u8 = 0x01;
/// Payload length of a MARG sample.
pub const MARG_PAYLOAD: usize = 48;
/// Sync, type and length bytes.
const HEADER: usize = 4;
/// Length of a whole MARG frame.
pub const MARG_FRAME: usize = HEADER + MARG_PAYLOAD + 2;

/// Flag: the gyro values are valid.
pub const FLAG_GYRO: u16 = 1;
/// Flag: the accel values are valid.
pub const FLAG_ACCEL: u16 = 2;
/// Flag: the mag values are valid.
pub const FLAG_MAG: u16 = 4;
/// Flag: the temperature is valid.
pub const FLAG_TEMPERATURE: u16 = 8;
/// Flag: the timestamp is valid.
pub const FLAG_TIME: u16 = 16;

/// Width of the frame's timestamp counter, bits.
pub const TIME_BITS: u8 = 32;

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
/// xor) of `bytes`, by the `crc` crate's table-driven implementation of the
/// catalogued algorithm.
pub fn crc16(bytes: &[u8]) -> u16 {
    const CCITT_FALSE: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);
    CCITT_FALSE.checksum(bytes)
}

/// A MARG frame for `r` with sequence number `seq`, as a device sends it.
/// Absent sensors are sent as zeros with their flag clear.
pub fn encode(seq: u16, r: &Reading) -> [u8; MARG_FRAME] {
    let mut f = [0u8; MARG_FRAME];
    f[0] = SYNC0;
    f[1] = SYNC1;
    f[2] = TYPE_MARG;
    f[3] = MARG_PAYLOAD as u8;
    let mut flags = 0;
    let p = &mut f[HEADER..HEADER + MARG_PAYLOAD];
    p[0..2].copy_from_slice(&seq.to_le_bytes());
    if let Some(t) = r.t_device_ticks {
        flags |= FLAG_TIME;
        p[4..8].copy_from_slice(&(t as u32).to_le_bytes());
    }
    for (i, (v, flag)) in [
        (r.gyro, FLAG_GYRO),
        (r.accel, FLAG_ACCEL),
        (r.mag, FLAG_MAG),
    ]
    .into_iter()
    .enumerate()
    {
        if let Some(v) = v {
            flags |= flag;
            for (k, x) in v.iter().enumerate() {
                let at = 8 + 12 * i + 4 * k;
                p[at..at + 4].copy_from_slice(&(*x as f32).to_le_bytes());
            }
        }
    }
    if let Some(t) = r.temperature_c {
        flags |= FLAG_TEMPERATURE;
        p[44..48].copy_from_slice(&(t as f32).to_le_bytes());
    }
    p[2..4].copy_from_slice(&flags.to_le_bytes());
    let crc = crc16(&f[2..HEADER + MARG_PAYLOAD]);
    f[HEADER + MARG_PAYLOAD..].copy_from_slice(&crc.to_le_bytes());
    f
}

/// Decodes a MARG payload (48 bytes).
pub fn decode_marg(p: &[u8]) -> Option<Reading> {
    if p.len() != MARG_PAYLOAD {
        return None;
    }
    let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
    let f32_at = |i: usize| f64::from(f32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]));
    let v3 = |i: usize| [f32_at(i), f32_at(i + 4), f32_at(i + 8)];
    let flags = u16_at(2);
    let has = |f: u16| flags & f != 0;
    Some(Reading {
        t_device_ticks: has(FLAG_TIME)
            .then(|| u64::from(u32::from_le_bytes([p[4], p[5], p[6], p[7]]))),
        seq: Some(u16_at(0)),
        gyro: has(FLAG_GYRO).then(|| v3(8)),
        accel: has(FLAG_ACCEL).then(|| v3(20)),
        mag: has(FLAG_MAG).then(|| v3(32)),
        temperature_c: has(FLAG_TEMPERATURE).then(|| f32_at(44)),
    })
}

/// Finds frames in a byte stream, checks their CRC, and resynchronises on
/// the next sync pair after any defect.
#[derive(Debug, Clone)]
pub struct BinaryParser {
    buf: Vec<u8>,
    /// The last frame parsed fine: skipping bytes now is a resync.
    in_sync: bool,
    counters: ParseCounters,
}

impl Default for BinaryParser {
    fn default() -> Self {
        Self::new()
    }
}

impl BinaryParser {
    /// A parser with nothing buffered.
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(4096),
            in_sync: false,
            counters: ParseCounters::default(),
        }
    }

    /// Forgets buffered bytes (after the device was reopened).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.in_sync = false;
    }

    /// Counters so far.
    pub fn counters(&self) -> ParseCounters {
        self.counters
    }

    /// Parses `bytes`, calling `out` for every MARG frame completed.
    pub fn feed(&mut self, bytes: &[u8], out: &mut impl FnMut(Record)) {
        if self.buf.is_empty() {
            let used = self.scan(bytes, bytes.len(), out);
            self.buf.extend_from_slice(&bytes[used..]);
        } else {
            let mut buf = std::mem::take(&mut self.buf);
            buf.extend_from_slice(bytes);
            let used = self.scan(&buf, bytes.len(), out);
            buf.drain(..used);
            self.buf = buf;
        }
        // Never hold more than a frame's worth of undecided bytes.
        if self.buf.len() > 2 * (HEADER + 255 + 2) {
            let drop = self.buf.len() - (HEADER + 255 + 2);
            self.skip(drop);
            self.buf.drain(..drop);
        }
    }

    fn skip(&mut self, n: usize) {
        if n == 0 {
            return;
        }
        if self.in_sync {
            self.counters.resyncs += 1;
            self.in_sync = false;
        }
        self.counters.skipped_bytes += n as u64;
    }

    /// Parses frames from `data`, of which the last `new` bytes arrived in
    /// this chunk; returns how many bytes were used up.
    fn scan(&mut self, data: &[u8], new: usize, out: &mut impl FnMut(Record)) -> usize {
        let mut at = 0;
        loop {
            // Find the next sync pair.
            let Some(s) = find_sync(&data[at..]) else {
                // Keep a trailing SYNC0, it may start a frame.
                let keep = usize::from(data.len() > at && data.last() == Some(&SYNC0));
                let end = data.len() - keep;
                self.skip(end - at);
                return end;
            };
            self.skip(s);
            at += s;
            let rest = &data[at..];
            if rest.len() < HEADER {
                return at;
            }
            let (ty, len) = (rest[2], usize::from(rest[3]));
            let total = HEADER + len + 2;
            if rest.len() < total {
                return at;
            }
            let crc = u16::from_le_bytes([rest[HEADER + len], rest[HEADER + len + 1]]);
            if crc16(&rest[2..HEADER + len]) != crc {
                self.counters.checksum += 1;
                // The sync pair may have been data: look again one byte on.
                self.skip(1);
                at += 1;
                continue;
            }
            self.in_sync = true;
            let payload = &rest[HEADER..HEADER + len];
            let bytes_after = (data.len() - (at + total)).min(new);
            match (ty, decode_marg(payload)) {
                (TYPE_MARG, Some(reading)) => {
                    self.counters.records += 1;
                    out(Record {
                        reading,
                        wire_len: total,
                        bytes_after,
                    });
                }
                (TYPE_MARG, None) => self.counters.malformed += 1,
                _ => self.counters.ignored += 1,
            }
            at += total;
        }
    }
}

fn find_sync(data: &[u8]) -> Option<usize> {
    data.windows(2).position(|w| w[0] == SYNC0 && w[1] == SYNC1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: u64) -> Reading {
        Reading {
            t_device_ticks: Some(1_000 * i),
            seq: Some(i as u16),
            gyro: Some([0.5, -0.25, 0.125]),
            accel: Some([0.0, 0.0, 9.75]),
            mag: Some([20.0, -5.5, -40.0]),
            temperature_c: Some(31.5),
        }
    }

    fn feed_all(p: &mut BinaryParser, bytes: &[u8]) -> Vec<Record> {
        let mut got = Vec::new();
        p.feed(bytes, &mut |r| got.push(r));
        got
    }

    #[test]
    fn crc_is_ccitt_false() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
        // The bitwise definition this parser used before the `crc` crate:
        // the same result on every frame the tests encode and on random bytes.
        let bitwise = |bytes: &[u8]| {
            let mut c: u16 = 0xFFFF;
            for &b in bytes {
                c ^= u16::from(b) << 8;
                for _ in 0..8 {
                    c = if c & 0x8000 != 0 {
                        (c << 1) ^ 0x1021
                    } else {
                        c << 1
                    };
                }
            }
            c
        };
        let mut x: u32 = 12345;
        for len in 0..200 {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    (x >> 16) as u8
                })
                .collect();
            assert_eq!(crc16(&bytes), bitwise(&bytes), "{len} bytes");
        }
    }

    #[test]
    fn a_frame_round_trips() {
        let f = encode(7, &sample(7));
        assert_eq!(f.len(), 54);
        assert_eq!(&f[..4], &[0xA5, 0x5A, 0x01, 48]);
        let got = feed_all(&mut BinaryParser::new(), &f);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].reading, sample(7));
        assert_eq!((got[0].wire_len, got[0].bytes_after), (54, 0));
    }

    #[test]
    fn a_known_frame_decodes_to_known_values() {
        // Written out by hand, as a firmware author would check it.
        let mut p = vec![0u8; 48];
        p[0..2].copy_from_slice(&0x0102u16.to_le_bytes());
        p[2..4].copy_from_slice(&(FLAG_GYRO | FLAG_TIME).to_le_bytes());
        p[4..8].copy_from_slice(&0xDEADBEEFu32.to_le_bytes());
        p[8..12].copy_from_slice(&1.5f32.to_le_bytes());
        p[12..16].copy_from_slice(&(-2.0f32).to_le_bytes());
        p[16..20].copy_from_slice(&0.25f32.to_le_bytes());
        let mut f = vec![0xA5, 0x5A, 0x01, 48];
        f.extend_from_slice(&p);
        let crc = crc16(&f[2..]);
        f.extend_from_slice(&crc.to_le_bytes());
        let r = feed_all(&mut BinaryParser::new(), &f)[0].reading;
        assert_eq!(r.seq, Some(0x0102));
        assert_eq!(r.t_device_ticks, Some(0xDEADBEEF));
        assert_eq!(r.gyro, Some([1.5, -2.0, 0.25]));
        assert_eq!((r.accel, r.mag, r.temperature_c), (None, None, None));
    }

    #[test]
    fn frames_split_anywhere_are_joined() {
        let mut stream = Vec::new();
        for i in 0..20 {
            stream.extend_from_slice(&encode(i, &sample(u64::from(i))));
        }
        for chunk in [1, 3, 53, 54, 55, 100] {
            let mut p = BinaryParser::new();
            let mut got = Vec::new();
            for c in stream.chunks(chunk) {
                got.extend(feed_all(&mut p, c));
            }
            assert_eq!(got.len(), 20, "chunk {chunk}");
            assert_eq!(got[19].reading, sample(19));
            assert_eq!(p.counters().skipped_bytes, 0);
            assert_eq!(p.counters().resyncs, 0);
        }
    }

    #[test]
    fn a_corrupt_frame_is_counted_and_the_next_one_found() {
        let mut stream = Vec::new();
        stream.extend_from_slice(&[0x00, 0xA5, 0x11, 0x5A]); // junk before
        stream.extend_from_slice(&encode(1, &sample(1)));
        let mut bad = encode(2, &sample(2));
        bad[20] ^= 0x40;
        stream.extend_from_slice(&bad);
        stream.extend_from_slice(&encode(3, &sample(3)));
        let mut p = BinaryParser::new();
        let got = feed_all(&mut p, &stream);
        assert_eq!(
            got.iter().map(|r| r.reading.seq).collect::<Vec<_>>(),
            [Some(1), Some(3)]
        );
        let c = p.counters();
        assert_eq!(c.checksum, 1);
        assert_eq!(c.resyncs, 1);
        assert_eq!(c.skipped_bytes, 4 + 54);
    }

    #[test]
    fn a_lost_byte_costs_one_frame() {
        let mut stream = Vec::new();
        for i in 0..5 {
            let f = encode(i, &sample(u64::from(i)));
            if i == 2 {
                stream.extend_from_slice(&f[..30]);
                stream.extend_from_slice(&f[31..]);
            } else {
                stream.extend_from_slice(&f);
            }
        }
        let mut p = BinaryParser::new();
        let mut got = Vec::new();
        for c in stream.chunks(16) {
            got.extend(feed_all(&mut p, c));
        }
        assert_eq!(
            got.iter()
                .map(|r| r.reading.seq.unwrap())
                .collect::<Vec<_>>(),
            [0, 1, 3, 4]
        );
        assert_eq!(p.counters().checksum, 1);
    }

    #[test]
    fn other_frame_types_are_skipped() {
        let mut other = vec![0xA5, 0x5A, 0x07, 3, 1, 2, 3];
        let crc = crc16(&other[2..]);
        other.extend_from_slice(&crc.to_le_bytes());
        other.extend_from_slice(&encode(9, &sample(9)));
        let mut p = BinaryParser::new();
        let got = feed_all(&mut p, &other);
        assert_eq!(got.len(), 1);
        assert_eq!(p.counters().ignored, 1);
    }

    #[test]
    fn a_frame_ending_in_a_sync_byte_is_not_kept() {
        // Find a frame whose CRC ends in 0xA5: the parser must not keep
        // that byte as the start of the next frame.
        let f = (0u16..)
            .map(|i| encode(i, &sample(u64::from(i))))
            .find(|f| f[MARG_FRAME - 1] == SYNC0)
            .unwrap();
        let mut p = BinaryParser::new();
        assert_eq!(feed_all(&mut p, &f).len(), 1);
        assert_eq!(feed_all(&mut p, &f).len(), 1);
        assert_eq!(p.counters().skipped_bytes, 0);
    }

    #[test]
    fn garbage_never_grows_the_buffer() {
        let mut p = BinaryParser::new();
        let junk: Vec<u8> = (0..100_000u32).map(|i| (i * 7 + 3) as u8).collect();
        for c in junk.chunks(1000) {
            assert!(feed_all(&mut p, c).is_empty());
            assert!(p.buf.len() <= 2 * (HEADER + 255 + 2));
        }
        let got = feed_all(&mut p, &encode(1, &sample(1)));
        assert_eq!(got.len(), 1);
    }
}
