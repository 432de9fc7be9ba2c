//! The timing board's serial protocol: small frames a microcontroller can
//! emit as the events happen (docs/lighthouse.md has the full spec).
//!
//! ```text
//! A5 5A | len | type | payload (len bytes) | crc16 (little endian)
//! ```
//!
//! The CRC is CRC-16/IBM-3740 (also called CCITT-FALSE: polynomial 0x1021,
//! initial value 0xFFFF, no reflection, no final XOR) over `len`, `type`
//! and the payload. Every multi-byte field is little endian. Times are the
//! board's free-running counter (`tick_hz`, 48 MHz by default), wrapping
//! at 2³².
//!
//! | type | name | payload (8 bytes) |
//! |---|---|---|
//! | 0x00 | INFO | version u8 (1), photodiodes u8, reserved u16, tick_hz u32 |
//! | 0x01 | SYNC | sweep u8, station u8, axis u8 (0 horizontal, 1 vertical), flags u8, t_sync u32 |
//! | 0x02 | HIT  | sweep u8, sensor u8, width u16 (ticks), t_rise u32 |
//! | 0x03 | END  | sweep u8, station u8, axis u8, hits u8, t_end u32 |
//!
//! `sweep` is a counter the board increments with every sync pulse; HIT and
//! END carry the value of their SYNC, so a hit is never paired with the
//! wrong sweep after a lost frame.
//!
//! The [`Parser`] never fails: garbage is skipped byte by byte until the
//! next sync pattern, a frame with a bad CRC is dropped (and the search for
//! the next frame starts one byte after its start, so a real frame hidden
//! in it is found), a partial frame left when the line stalls is dropped,
//! and each of these is counted.

use crc::{CRC_16_IBM_3740, Crc};

/// The two bytes every frame starts with.
pub const SYNC_BYTES: [u8; 2] = [0xA5, 0x5A];
/// The protocol version INFO frames carry.
pub const VERSION: u8 = 1;
/// Largest payload a frame may announce; a larger `len` is garbage.
pub const MAX_PAYLOAD: usize = 64;
/// Bytes of a frame around its payload: sync (2), len, type, CRC (2).
pub const OVERHEAD: usize = 6;
/// Bytes of every frame this version defines.
pub const FRAME_LEN: usize = OVERHEAD + 8;

const CRC: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);

/// Frame types.
pub mod kind {
    /// INFO.
    pub const INFO: u8 = 0x00;
    /// SYNC.
    pub const SYNC: u8 = 0x01;
    /// HIT.
    pub const HIT: u8 = 0x02;
    /// END.
    pub const END: u8 = 0x03;
}

/// One frame of the timing board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// What the board is; sent at start and about once a second.
    Info {
        /// Protocol version.
        version: u8,
        /// Photodiode inputs the board has.
        sensors: u8,
        /// Counter frequency, Hz.
        tick_hz: u32,
    },
    /// A sync pulse: a sweep of `axis` by `station` starts.
    Sync {
        /// Sweep counter.
        sweep: u8,
        /// Base station.
        station: u8,
        /// 0 horizontal, 1 vertical.
        axis: u8,
        /// Reserved, zero (a Lighthouse 1.0 board may pass the skip/data bits).
        flags: u8,
        /// Counter at the sync pulse's rising edge.
        t_sync: u32,
    },
    /// A photodiode saw the sweeping laser.
    Hit {
        /// Sweep counter of the sweep's SYNC.
        sweep: u8,
        /// Photodiode index.
        sensor: u8,
        /// Pulse width, ticks.
        width: u16,
        /// Counter at the pulse's rising edge.
        t_rise: u32,
    },
    /// The sweep is over.
    End {
        /// Sweep counter.
        sweep: u8,
        /// Base station.
        station: u8,
        /// Axis.
        axis: u8,
        /// Hits the board saw in this sweep (saturating at 255).
        hits: u8,
        /// Counter when the frame was made.
        t_end: u32,
    },
}

impl Frame {
    /// The frame's bytes on the wire.
    pub fn encode(&self) -> [u8; FRAME_LEN] {
        let (ty, p): (u8, [u8; 8]) = match *self {
            Frame::Info {
                version,
                sensors,
                tick_hz,
            } => {
                let t = tick_hz.to_le_bytes();
                (kind::INFO, [version, sensors, 0, 0, t[0], t[1], t[2], t[3]])
            }
            Frame::Sync {
                sweep,
                station,
                axis,
                flags,
                t_sync,
            } => {
                let t = t_sync.to_le_bytes();
                (
                    kind::SYNC,
                    [sweep, station, axis, flags, t[0], t[1], t[2], t[3]],
                )
            }
            Frame::Hit {
                sweep,
                sensor,
                width,
                t_rise,
            } => {
                let w = width.to_le_bytes();
                let t = t_rise.to_le_bytes();
                (
                    kind::HIT,
                    [sweep, sensor, w[0], w[1], t[0], t[1], t[2], t[3]],
                )
            }
            Frame::End {
                sweep,
                station,
                axis,
                hits,
                t_end,
            } => {
                let t = t_end.to_le_bytes();
                (
                    kind::END,
                    [sweep, station, axis, hits, t[0], t[1], t[2], t[3]],
                )
            }
        };
        let mut out = [0u8; FRAME_LEN];
        out[..2].copy_from_slice(&SYNC_BYTES);
        out[2] = 8;
        out[3] = ty;
        out[4..12].copy_from_slice(&p);
        let crc = CRC.checksum(&out[2..12]);
        out[12..14].copy_from_slice(&crc.to_le_bytes());
        out
    }

    /// The frame of a type and an 8-byte payload.
    fn decode(ty: u8, p: &[u8]) -> Option<Frame> {
        if p.len() != 8 {
            return None;
        }
        let u32_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
        Some(match ty {
            kind::INFO => Frame::Info {
                version: p[0],
                sensors: p[1],
                tick_hz: u32_at(4),
            },
            kind::SYNC => Frame::Sync {
                sweep: p[0],
                station: p[1],
                axis: p[2],
                flags: p[3],
                t_sync: u32_at(4),
            },
            kind::HIT => Frame::Hit {
                sweep: p[0],
                sensor: p[1],
                width: u16::from_le_bytes([p[2], p[3]]),
                t_rise: u32_at(4),
            },
            kind::END => Frame::End {
                sweep: p[0],
                station: p[1],
                axis: p[2],
                hits: p[3],
                t_end: u32_at(4),
            },
            _ => return None,
        })
    }
}

/// CRC-16/IBM-3740 of `bytes`, as the board computes it.
pub fn crc16(bytes: &[u8]) -> u16 {
    CRC.checksum(bytes)
}

/// What the parser skipped and why.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WireCounters {
    /// Bytes received.
    pub bytes: u64,
    /// Good frames.
    pub frames: u64,
    /// Bytes skipped while looking for a frame start (garbage, noise).
    pub skipped_bytes: u64,
    /// Frames with a bad CRC.
    pub crc_errors: u64,
    /// Partial frames dropped when the line stalled.
    pub truncated: u64,
    /// Frames with a good CRC but a length their type does not have.
    pub bad_length: u64,
    /// Frames with a good CRC and a type this version does not know.
    pub unknown_type: u64,
}

/// Splits a byte stream into frames.
#[derive(Debug, Clone)]
pub struct Parser {
    buf: Vec<u8>,
    last_nanos: u64,
    stall_nanos: u64,
    counters: WireCounters,
}

impl Parser {
    /// A parser that drops a partial frame when no byte came for
    /// `stall_nanos`.
    pub fn new(stall_nanos: u64) -> Self {
        Self {
            buf: Vec::with_capacity(256),
            last_nanos: 0,
            stall_nanos,
            counters: WireCounters::default(),
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> WireCounters {
        self.counters
    }

    /// Forgets a partial frame (after a reconnect).
    pub fn reset(&mut self) {
        self.drop_partial();
    }

    fn drop_partial(&mut self) {
        if self.buf.is_empty() {
            return;
        }
        if self.buf.starts_with(&SYNC_BYTES[..self.buf.len().min(2)]) {
            self.counters.truncated += 1;
        } else {
            self.counters.skipped_bytes += self.buf.len() as u64;
        }
        self.buf.clear();
    }

    /// Bytes that arrived at `now_nanos`; complete frames are appended to `out`.
    pub fn push(&mut self, bytes: &[u8], now_nanos: u64, out: &mut Vec<Frame>) {
        if !self.buf.is_empty() && now_nanos.saturating_sub(self.last_nanos) > self.stall_nanos {
            self.drop_partial();
        }
        self.last_nanos = now_nanos;
        self.counters.bytes += bytes.len() as u64;
        self.buf.extend_from_slice(bytes);
        let mut at = 0;
        loop {
            // Find the next sync pattern.
            let rest = &self.buf[at..];
            let Some(start) = rest.windows(2).position(|w| w == SYNC_BYTES) else {
                // Keep a trailing 0xA5: it may be the first half of a sync.
                let keep = usize::from(rest.last() == Some(&SYNC_BYTES[0]));
                self.counters.skipped_bytes += (rest.len() - keep) as u64;
                at = self.buf.len() - keep;
                break;
            };
            self.counters.skipped_bytes += start as u64;
            at += start;
            let rest = &self.buf[at..];
            if rest.len() < 4 {
                break;
            }
            let len = usize::from(rest[2]);
            if len > MAX_PAYLOAD {
                // Not a frame: move past this sync pattern.
                self.counters.skipped_bytes += 1;
                at += 1;
                continue;
            }
            let total = OVERHEAD + len;
            if rest.len() < total {
                break;
            }
            let want = u16::from_le_bytes([rest[total - 2], rest[total - 1]]);
            if crc16(&rest[2..total - 2]) != want {
                self.counters.crc_errors += 1;
                self.counters.skipped_bytes += 1;
                at += 1;
                continue;
            }
            let ty = rest[3];
            match Frame::decode(ty, &rest[4..total - 2]) {
                Some(f) => {
                    self.counters.frames += 1;
                    out.push(f);
                }
                None if matches!(ty, kind::INFO | kind::SYNC | kind::HIT | kind::END) => {
                    self.counters.bad_length += 1;
                }
                None => self.counters.unknown_type += 1,
            }
            at += total;
        }
        self.buf.drain(..at);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frames() -> Vec<Frame> {
        vec![
            Frame::Info {
                version: VERSION,
                sensors: 8,
                tick_hz: 48_000_000,
            },
            Frame::Sync {
                sweep: 7,
                station: 0,
                axis: 1,
                flags: 0,
                t_sync: 0xA55A_A55A,
            },
            Frame::Hit {
                sweep: 7,
                sensor: 3,
                width: 500,
                t_rise: 0xFFFF_FFFF,
            },
            Frame::End {
                sweep: 7,
                station: 0,
                axis: 1,
                hits: 4,
                t_end: 12,
            },
        ]
    }

    #[test]
    fn the_crc_is_ccitt_false() {
        // The check value of CRC-16/IBM-3740 (CCITT-FALSE) for "123456789".
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn frames_round_trip_and_have_the_documented_layout() {
        let f = Frame::Hit {
            sweep: 1,
            sensor: 2,
            width: 0x0304,
            t_rise: 0x0807_0605,
        };
        let b = f.encode();
        assert_eq!(&b[..12], &[0xA5, 0x5A, 8, 2, 1, 2, 4, 3, 5, 6, 7, 8]);
        let mut p = Parser::new(u64::MAX);
        let mut out = Vec::new();
        for f in frames() {
            p.push(&f.encode(), 1, &mut out);
        }
        assert_eq!(out, frames());
        assert_eq!(p.counters().frames, 4);
        assert_eq!(p.counters().skipped_bytes, 0);
    }

    #[test]
    fn a_stall_drops_the_partial_frame_and_the_next_frame_is_kept() {
        let mut p = Parser::new(5_000_000);
        let mut out = Vec::new();
        let b = frames()[1].encode();
        p.push(&b[..7], 0, &mut out);
        p.push(&frames()[2].encode(), 100_000_000, &mut out);
        assert_eq!(out, vec![frames()[2]]);
        assert_eq!(p.counters().truncated, 1);
    }

    #[test]
    fn a_truncated_frame_without_a_stall_costs_only_itself() {
        let mut p = Parser::new(u64::MAX);
        let mut out = Vec::new();
        let mut bytes = frames()[1].encode()[..9].to_vec();
        bytes.extend_from_slice(&frames()[2].encode());
        bytes.extend_from_slice(&frames()[3].encode());
        p.push(&bytes, 0, &mut out);
        assert_eq!(out, vec![frames()[2], frames()[3]]);
        assert_eq!(p.counters().crc_errors, 1);
    }

    #[test]
    fn unknown_types_and_bad_lengths_are_counted() {
        let mut p = Parser::new(u64::MAX);
        let mut out = Vec::new();
        for (ty, len) in [(0x42u8, 3usize), (kind::HIT, 2)] {
            let mut b = vec![0xA5, 0x5A, len as u8, ty];
            b.extend(std::iter::repeat_n(9u8, len));
            let crc = crc16(&b[2..]);
            b.extend_from_slice(&crc.to_le_bytes());
            p.push(&b, 0, &mut out);
        }
        assert!(out.is_empty());
        assert_eq!(p.counters().unknown_type, 1);
        assert_eq!(p.counters().bad_length, 1);
    }

    fn arb_frame() -> impl Strategy<Value = Frame> {
        prop_oneof![
            (any::<u8>(), any::<u32>()).prop_map(|(s, t)| Frame::Info {
                version: VERSION,
                sensors: s,
                tick_hz: t
            }),
            (any::<u8>(), 0u8..4, 0u8..2, any::<u32>()).prop_map(|(s, st, a, t)| Frame::Sync {
                sweep: s,
                station: st,
                axis: a,
                flags: 0,
                t_sync: t
            }),
            (any::<u8>(), any::<u8>(), any::<u16>(), any::<u32>()).prop_map(|(s, n, w, t)| {
                Frame::Hit {
                    sweep: s,
                    sensor: n,
                    width: w,
                    t_rise: t,
                }
            }),
        ]
    }

    /// A piece of a line: a good frame, garbage, or a frame cut short.
    #[derive(Debug, Clone)]
    enum Piece {
        Good(Frame),
        Garbage(Vec<u8>),
        Cut(Frame, usize),
        Flipped(Frame, usize, u8),
    }

    fn arb_piece() -> impl Strategy<Value = Piece> {
        prop_oneof![
            4 => arb_frame().prop_map(Piece::Good),
            1 => proptest::collection::vec(any::<u8>(), 0..40).prop_map(Piece::Garbage),
            1 => (arb_frame(), 1usize..FRAME_LEN).prop_map(|(f, n)| Piece::Cut(f, n)),
            1 => (arb_frame(), 2usize..FRAME_LEN, 1u8..=255).prop_map(|(f, i, x)| Piece::Flipped(f, i, x)),
        ]
    }

    proptest! {
        /// Whatever surrounds them, the parser never panics, never returns
        /// a frame that was not sent whole, and every good frame that
        /// follows garbage or a damaged frame by a whole frame is returned.
        #[test]
        fn garbage_and_truncation_never_make_up_a_frame(
            pieces in proptest::collection::vec(arb_piece(), 0..40),
            chunk in 1usize..50,
        ) {
            let mut bytes = Vec::new();
            let mut sent = Vec::new();
            for p in &pieces {
                match p {
                    Piece::Good(f) => { bytes.extend_from_slice(&f.encode()); sent.push(*f); }
                    Piece::Garbage(g) => bytes.extend_from_slice(g),
                    Piece::Cut(f, n) => bytes.extend_from_slice(&f.encode()[..*n]),
                    Piece::Flipped(f, i, x) => {
                        let mut b = f.encode();
                        b[*i] ^= x;
                        bytes.extend_from_slice(&b);
                    }
                }
            }
            // The line goes on after the pieces (idle bytes): a candidate
            // frame that garbage started is then complete and refused.
            bytes.extend_from_slice(&[0u8; OVERHEAD + MAX_PAYLOAD]);
            let mut p = Parser::new(u64::MAX);
            let mut out = Vec::new();
            for c in bytes.chunks(chunk) {
                p.push(c, 0, &mut out);
            }
            // Every frame returned was sent: whole, or damaged in a way that
            // left it intact (a frame cut before its last byte whose next
            // byte happens to be that byte) — never made up, but for a
            // forged CRC (1 in 65536 per sync pattern in the garbage).
            let damaged: Vec<Frame> = pieces
                .iter()
                .filter_map(|p| match p {
                    Piece::Cut(f, _) | Piece::Flipped(f, _, _) => Some(*f),
                    _ => None,
                })
                .collect();
            let mut pool_sent = sent.clone();
            let mut pool_damaged = damaged.clone();
            let mut forged = 0;
            for f in &out {
                if let Some(i) = pool_sent.iter().position(|s| s == f) {
                    pool_sent.swap_remove(i);
                } else if let Some(i) = pool_damaged.iter().position(|s| s == f) {
                    pool_damaged.swap_remove(i);
                } else {
                    forged += 1;
                }
            }
            prop_assert!(forged <= 1, "{forged} frames made up: {out:?} vs {sent:?}");
            // A frame sent whole is lost only right after damage (its first
            // byte completing the damaged frame): at most one per damaged piece.
            prop_assert!(pool_sent.len() <= damaged.len(), "{} frames lost after {} damaged pieces: {out:?} vs {sent:?}", pool_sent.len(), damaged.len());
            if damaged.is_empty() {
                prop_assert_eq!(&out, &sent);
            }
            let c = p.counters();
            prop_assert_eq!(c.frames as usize, out.len());
        }
    }
}
