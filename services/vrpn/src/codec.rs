//! The VRPN wire format, protocol 07.xx (see `shared/protocols/vrpn.md`):
//! the cookie, message framing, system messages, BaseClass messages and
//! tracker reports, plus the client's map from the server's ids to names.
//!
//! Pure: no I/O and no clock, so every rule here is unit-tested on bytes.
//!
//! Framing (all big-endian): `u32 length` (24 + payload length, *not*
//! counting the payload padding), `u32 tv_sec`, `u32 tv_usec`, `i32 sender`,
//! `i32 type`, `u32 sequence`, then the payload padded with 0–7 bytes of
//! garbage to a multiple of 8.

use std::net::Ipv4Addr;

/// The cookie magic this client sends.
pub const MAGIC: &[u8; 16] = b"vrpn: ver. 07.38";
/// Cookie length on the wire: the magic, two spaces, the log mode, NULs.
pub const COOKIE_LEN: usize = 24;
/// Header length of every message (5 × 4 bytes plus the sequence number).
pub const HEADER_LEN: usize = 24;
/// Payloads are padded to this many bytes.
pub const ALIGN: usize = 8;
/// Largest `length` a message may have: VRPN's TCP buffer is 64000 bytes
/// and a peer with a smaller buffer fails with "Message too long".
pub const MAX_MESSAGE_LEN: usize = 64_000;
/// Largest payload of a sender or type description (`sizeof(cName)`).
pub const MAX_DESCRIPTION_LEN: usize = 100;
/// Remote ids above this are refused (VRPN registers ids in order from 0 and
/// historically allowed at most 2000 of each).
pub const MAX_REMOTE_ID: i32 = 65_535;
/// Largest text a text message carries, including the NUL.
pub const MAX_TEXT_LEN: usize = 1024;

/// `SENDER_DESCRIPTION`: the sender field is the id being defined.
pub const SENDER_DESCRIPTION: i32 = -1;
/// `TYPE_DESCRIPTION`: the sender field is the id being defined.
pub const TYPE_DESCRIPTION: i32 = -2;
/// `UDP_DESCRIPTION`: the sender field is the UDP port to send to.
pub const UDP_DESCRIPTION: i32 = -3;
/// `LOG_DESCRIPTION`: remote logging request.
pub const LOG_DESCRIPTION: i32 = -4;
/// `DISCONNECT_MESSAGE`: only ever written into log files.
pub const DISCONNECT_MESSAGE: i32 = -5;

/// Sender id 0 of every VRPN connection.
pub const CONTROL_SENDER: &str = "VRPN Control";
/// Type ids 0–3 of every VRPN connection (local pseudo-messages).
pub const CONTROL_TYPES: [&str; 4] = [
    "VRPN_Connection_Got_First_Connection",
    "VRPN_Connection_Got_Connection",
    "VRPN_Connection_Dropped_Connection",
    "VRPN_Connection_Dropped_Last_Connection",
];
/// BaseClass ping (client → server, empty).
pub const PING: &str = "vrpn_Base ping_message";
/// BaseClass pong (answer to a ping, empty).
pub const PONG: &str = "vrpn_Base pong_message";
/// BaseClass text message.
pub const TEXT: &str = "vrpn_Base text_message";
/// Tracker pose report.
pub const POS_QUAT: &str = "vrpn_Tracker Pos_Quat";
/// Tracker velocity report.
pub const VELOCITY: &str = "vrpn_Tracker Velocity";
/// Tracker acceleration report.
pub const ACCELERATION: &str = "vrpn_Tracker Acceleration";

/// Payload bytes of a `Pos_Quat` report.
pub const POS_QUAT_LEN: usize = 64;
/// Payload bytes of a velocity or acceleration report.
pub const VELOCITY_LEN: usize = 72;

/// `n` rounded up to a multiple of [`ALIGN`].
#[inline]
pub const fn padded(n: usize) -> usize {
    (n + ALIGN - 1) & !(ALIGN - 1)
}

// ---------------------------------------------------------------- cookie

/// What a good cookie from the peer says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CookieInfo {
    /// The peer's version, `"07.38"`.
    pub version: [u8; 5],
    /// The remote logging mode the peer asks for (0–3).
    pub log_mode: u8,
}

impl CookieInfo {
    /// The version as text.
    pub fn version_str(&self) -> &str {
        std::str::from_utf8(&self.version).unwrap_or("?")
    }

    /// True when the minor version differs from ours (VRPN only notes it).
    pub fn minor_differs(&self) -> bool {
        self.version[3..] != MAGIC[14..]
    }
}

/// Why the peer's cookie is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CookieError {
    /// Not a VRPN cookie at all.
    #[error("the server did not send a VRPN cookie (got {0:?}); is this a VRPN server?")]
    NotVrpn(String),
    /// A VRPN cookie with another major version.
    #[error(
        "the server speaks VRPN {found}, this driver speaks 07.xx; the major versions must match"
    )]
    WrongMajor {
        /// The version the peer sent.
        found: String,
    },
    /// The log-mode byte is not `'0'..='3'`.
    #[error("the server's cookie has an invalid log mode byte {0:#04x} (must be '0' to '3')")]
    BadLogMode(u8),
}

/// The cookie this client sends: `vrpn: ver. 07.38`, two spaces, the log
/// mode as an ASCII digit, NULs.
pub fn cookie(log_mode: u8) -> [u8; COOKIE_LEN] {
    let mut c = [0u8; COOKIE_LEN];
    c[..16].copy_from_slice(MAGIC);
    c[16] = b' ';
    c[17] = b' ';
    c[18] = b'0' + (log_mode & 3);
    c
}

/// Checks the peer's cookie as VRPN does: the magic up to and including the
/// last `.` (`vrpn: ver. 07.`) must match; another minor version is fine;
/// the log mode must be `'0'..='3'`.
pub fn check_cookie(c: &[u8; COOKIE_LEN]) -> Result<CookieInfo, CookieError> {
    let shown = || {
        String::from_utf8_lossy(&c[..])
            .trim_end_matches('\0')
            .to_owned()
    };
    let digits = |r: std::ops::Range<usize>| c[r].iter().all(u8::is_ascii_digit);
    if &c[..11] != b"vrpn: ver. " || !digits(11..13) || c[13] != b'.' || !digits(14..16) {
        return Err(CookieError::NotVrpn(shown()));
    }
    let mut version = [0u8; 5];
    version.copy_from_slice(&c[11..16]);
    if c[11..14] != MAGIC[11..14] {
        return Err(CookieError::WrongMajor {
            found: String::from_utf8_lossy(&version).into_owned(),
        });
    }
    let mode = c[18];
    if !(b'0'..=b'3').contains(&mode) {
        return Err(CookieError::BadLogMode(mode));
    }
    Ok(CookieInfo {
        version,
        log_mode: mode - b'0',
    })
}

// ---------------------------------------------------------------- framing

/// A message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// `24 + payload length` (padding not counted).
    pub len: u32,
    /// Sender's wall clock, seconds.
    pub tv_sec: u32,
    /// Sender's wall clock, microseconds (< 1 000 000).
    pub tv_usec: u32,
    /// Sender id in the sending peer's numbering (system messages: see the constants).
    pub sender: i32,
    /// Type id in the sending peer's numbering; negative for system messages.
    pub kind: i32,
    /// Per-channel sequence number (informative only).
    pub seq: u32,
}

/// Why bytes are not a valid message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The length field is less than the header.
    #[error("message length {len} is shorter than the 24-byte header")]
    TooShort {
        /// The length field.
        len: u32,
    },
    /// The length field is more than any VRPN peer sends.
    #[error("message length {len} exceeds VRPN's limit of {MAX_MESSAGE_LEN} bytes")]
    TooLong {
        /// The length field.
        len: u32,
    },
    /// The microseconds field is not a microsecond count.
    #[error("message time has {usec} microseconds (must be below 1000000)")]
    BadMicroseconds {
        /// The field.
        usec: u32,
    },
    /// The bytes end inside a message.
    #[error("message truncated: {have} of {need} bytes")]
    Truncated {
        /// Bytes present.
        have: usize,
        /// Bytes the header announced, with padding.
        need: usize,
    },
}

impl Header {
    /// Parses and checks a header.
    pub fn parse(b: &[u8; HEADER_LEN]) -> Result<Self, FrameError> {
        let u = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let h = Self {
            len: u(0),
            tv_sec: u(4),
            tv_usec: u(8),
            sender: u(12) as i32,
            kind: u(16) as i32,
            seq: u(20),
        };
        if (h.len as usize) < HEADER_LEN {
            return Err(FrameError::TooShort { len: h.len });
        }
        if h.len as usize > MAX_MESSAGE_LEN {
            return Err(FrameError::TooLong { len: h.len });
        }
        if h.tv_usec >= 1_000_000 {
            return Err(FrameError::BadMicroseconds { usec: h.tv_usec });
        }
        Ok(h)
    }

    /// Payload length.
    #[inline]
    pub fn payload_len(&self) -> usize {
        self.len as usize - HEADER_LEN
    }

    /// Bytes the whole message takes on the wire, padding included.
    #[inline]
    pub fn wire_len(&self) -> usize {
        HEADER_LEN + padded(self.payload_len())
    }

    /// The message time in nanoseconds since the Unix epoch (0 when the
    /// sender left it zero).
    #[inline]
    pub fn time_nanos(&self) -> u64 {
        u64::from(self.tv_sec) * 1_000_000_000 + u64::from(self.tv_usec) * 1000
    }
}

/// One message: its header and its payload without padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// The header.
    pub header: Header,
    /// The payload, `header.payload_len()` bytes.
    pub payload: &'a [u8],
}

/// Parses the message at the start of `buf`. `Ok(None)` when `buf` holds
/// only part of it; the header is checked as soon as its 24 bytes are there,
/// so an oversized length is refused before its body arrives.
pub fn parse_frame(buf: &[u8]) -> Result<Option<(Frame<'_>, usize)>, FrameError> {
    let Some(head) = buf.first_chunk::<HEADER_LEN>() else {
        return Ok(None);
    };
    let header = Header::parse(head)?;
    let wire = header.wire_len();
    if buf.len() < wire {
        return Ok(None);
    }
    let payload = &buf[HEADER_LEN..HEADER_LEN + header.payload_len()];
    Ok(Some((Frame { header, payload }, wire)))
}

/// The messages of one UDP datagram: one or more whole messages back to back.
pub fn datagram_frames(datagram: &[u8]) -> DatagramFrames<'_> {
    DatagramFrames {
        rest: datagram,
        failed: false,
    }
}

/// Iterator returned by [`datagram_frames`]; yields an error (and stops)
/// when the datagram ends inside a message or a header is bad.
#[derive(Debug)]
pub struct DatagramFrames<'a> {
    rest: &'a [u8],
    failed: bool,
}

impl<'a> Iterator for DatagramFrames<'a> {
    type Item = Result<Frame<'a>, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() || self.failed {
            return None;
        }
        match parse_frame(self.rest) {
            Ok(Some((frame, used))) => {
                self.rest = &self.rest[used..];
                Some(Ok(frame))
            }
            Ok(None) => {
                self.failed = true;
                let need = match self.rest.first_chunk::<HEADER_LEN>() {
                    Some(h) => Header::parse(h).map_or(HEADER_LEN, |h| h.wire_len()),
                    None => HEADER_LEN,
                };
                Some(Err(FrameError::Truncated {
                    have: self.rest.len(),
                    need,
                }))
            }
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// Reassembles messages from a TCP byte stream. Read into
/// [`StreamBuffer::spare`], [`StreamBuffer::commit`] what was read, then
/// take messages with [`StreamBuffer::next_frame`] until it returns `None`.
pub struct StreamBuffer {
    buf: Box<[u8]>,
    start: usize,
    end: usize,
}

impl std::fmt::Debug for StreamBuffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamBuffer")
            .field("buffered", &self.buffered())
            .finish()
    }
}

impl Default for StreamBuffer {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamBuffer {
    const CAPACITY: usize = 2 * MAX_MESSAGE_LEN + 4096;

    /// An empty buffer that holds at least one message of any legal size.
    pub fn new() -> Self {
        Self {
            buf: vec![0u8; Self::CAPACITY].into_boxed_slice(),
            start: 0,
            end: 0,
        }
    }

    /// Bytes received and not yet taken.
    pub fn buffered(&self) -> usize {
        self.end - self.start
    }

    /// Free space to read into: at least 64 KiB once every complete message
    /// has been taken.
    pub fn spare(&mut self) -> &mut [u8] {
        if self.start == self.end {
            self.start = 0;
            self.end = 0;
        } else if self.buf.len() - self.end < MAX_MESSAGE_LEN {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        &mut self.buf[self.end..]
    }

    /// Marks `n` bytes of [`StreamBuffer::spare`] as received.
    pub fn commit(&mut self, n: usize) {
        debug_assert!(self.end + n <= self.buf.len());
        self.end = (self.end + n).min(self.buf.len());
    }

    /// Appends `data` (tests and benchmarks; the driver reads into `spare`).
    /// Returns how many bytes fitted.
    pub fn extend(&mut self, data: &[u8]) -> usize {
        let spare = self.spare();
        let n = data.len().min(spare.len());
        spare[..n].copy_from_slice(&data[..n]);
        self.commit(n);
        n
    }

    /// Takes the 24-byte cookie from the front, once it is all there.
    pub fn take_cookie(&mut self) -> Option<[u8; COOKIE_LEN]> {
        let c = *self.buf[self.start..self.end].first_chunk::<COOKIE_LEN>()?;
        self.start += COOKIE_LEN;
        Some(c)
    }

    /// The next complete message, `None` when more bytes are needed. After
    /// an error the stream cannot be resynchronised: close the connection.
    pub fn next_frame(&mut self) -> Result<Option<Frame<'_>>, FrameError> {
        let avail = &self.buf[self.start..self.end];
        let Some(head) = avail.first_chunk::<HEADER_LEN>() else {
            return Ok(None);
        };
        let header = Header::parse(head)?;
        let wire = header.wire_len();
        if avail.len() < wire {
            return Ok(None);
        }
        let at = self.start + HEADER_LEN;
        self.start += wire;
        Ok(Some(Frame {
            header,
            payload: &self.buf[at..at + header.payload_len()],
        }))
    }

    /// Checks the stream ended cleanly (between messages) when the peer
    /// closed it.
    pub fn finish(&self) -> Result<(), FrameError> {
        let avail = &self.buf[self.start..self.end];
        if avail.is_empty() {
            return Ok(());
        }
        let need = match avail.first_chunk::<HEADER_LEN>() {
            Some(h) => Header::parse(h)?.wire_len(),
            None => HEADER_LEN,
        };
        Err(FrameError::Truncated {
            have: avail.len(),
            need,
        })
    }
}

// ---------------------------------------------------------------- payloads

/// Why a well-framed message has an unusable payload.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PayloadError {
    /// The payload has the wrong size for its type.
    #[error("{what} payload is {len} bytes, expected {expected}")]
    WrongLength {
        /// Message type.
        what: &'static str,
        /// Payload length.
        len: usize,
        /// Required length.
        expected: usize,
    },
    /// A tracker report names a negative sensor.
    #[error("{what} names sensor {sensor}; sensors are numbered from 0")]
    NegativeSensor {
        /// Message type.
        what: &'static str,
        /// The sensor field.
        sensor: i32,
    },
    /// A sender or type description is malformed.
    #[error("malformed {what} description: {reason}")]
    BadDescription {
        /// `sender` or `type`.
        what: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
    /// A description defines an id out of range.
    #[error("{what} description defines id {id}; ids must be 0 to {MAX_REMOTE_ID}")]
    BadId {
        /// `sender` or `type`.
        what: &'static str,
        /// The id.
        id: i32,
    },
    /// The UDP description is malformed.
    #[error("malformed UDP description: {reason}")]
    BadUdpDescription {
        /// What is wrong.
        reason: &'static str,
    },
    /// The log description is malformed.
    #[error("malformed log description")]
    BadLogDescription,
    /// A text message is malformed.
    #[error("malformed text message: {reason}")]
    BadText {
        /// What is wrong.
        reason: &'static str,
    },
    /// A negative type no VRPN version defines.
    #[error("unknown system message type {0}")]
    UnknownSystem(i32),
}

#[inline]
fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

#[inline]
fn be_f64(b: &[u8], at: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    f64::from_be_bytes(a)
}

/// A system message (type < 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SystemMessage<'a> {
    /// Remote sender `id` is called `name`.
    SenderDescription {
        /// The id.
        id: i32,
        /// The name, without NUL.
        name: &'a [u8],
    },
    /// Remote type `id` is called `name`.
    TypeDescription {
        /// The id.
        id: i32,
        /// The name, without NUL.
        name: &'a [u8],
    },
    /// The peer receives UDP at `ip:port`.
    UdpDescription {
        /// Its address.
        ip: Ipv4Addr,
        /// Its port.
        port: u16,
    },
    /// The peer asks for remote logging.
    LogDescription {
        /// Log mode bits.
        mode: i32,
    },
    /// Disconnect marker (log files only).
    Disconnect,
}

fn description<'a>(
    what: &'static str,
    id: i32,
    payload: &'a [u8],
) -> Result<&'a [u8], PayloadError> {
    let bad = |reason| PayloadError::BadDescription { what, reason };
    if !(0..=MAX_REMOTE_ID).contains(&id) {
        return Err(PayloadError::BadId { what, id });
    }
    if payload.len() > MAX_DESCRIPTION_LEN {
        return Err(bad("longer than VRPN's 100-byte limit"));
    }
    if payload.len() < 5 {
        return Err(bad("too short for a length and a NUL-terminated name"));
    }
    let n = be_u32(payload, 0) as usize;
    if n != payload.len() - 4 {
        return Err(bad("name length does not match the payload length"));
    }
    let (name, nul) = payload[4..].split_at(n - 1);
    if nul != [0] {
        return Err(bad("name is not NUL-terminated"));
    }
    if name.contains(&0) {
        return Err(bad("name contains a NUL"));
    }
    Ok(name)
}

/// Decodes a system message (a frame whose type is negative).
pub fn decode_system<'a>(frame: &Frame<'a>) -> Result<SystemMessage<'a>, PayloadError> {
    let p = frame.payload;
    let id = frame.header.sender;
    match frame.header.kind {
        SENDER_DESCRIPTION => Ok(SystemMessage::SenderDescription {
            id,
            name: description("sender", id, p)?,
        }),
        TYPE_DESCRIPTION => Ok(SystemMessage::TypeDescription {
            id,
            name: description("type", id, p)?,
        }),
        UDP_DESCRIPTION => {
            let bad = |reason| PayloadError::BadUdpDescription { reason };
            let port = u16::try_from(id)
                .ok()
                .filter(|p| *p != 0)
                .ok_or(bad("port (sender field) is not 1 to 65535"))?;
            let Some((&0, text)) = p.split_last() else {
                return Err(bad("address is not NUL-terminated"));
            };
            let ip = std::str::from_utf8(text)
                .ok()
                .and_then(|s| s.parse::<Ipv4Addr>().ok())
                .ok_or(bad("address is not a dotted-quad IPv4 address"))?;
            Ok(SystemMessage::UdpDescription { ip, port })
        }
        LOG_DESCRIPTION => {
            if p.len() < 10 {
                return Err(PayloadError::BadLogDescription);
            }
            let a = be_u32(p, 0) as usize;
            let b = be_u32(p, 4) as usize;
            let ok = a
                .checked_add(b)
                .and_then(|s| s.checked_add(10))
                .is_some_and(|total| total == p.len())
                && p[8 + a] == 0
                && p[p.len() - 1] == 0;
            if !ok {
                return Err(PayloadError::BadLogDescription);
            }
            Ok(SystemMessage::LogDescription { mode: id })
        }
        DISCONNECT_MESSAGE => Ok(SystemMessage::Disconnect),
        other => Err(PayloadError::UnknownSystem(other)),
    }
}

/// A tracker pose report, as sent (`vrpn_Tracker Pos_Quat`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosQuat {
    /// Sensor number, from 0.
    pub sensor: u32,
    /// Position, metres.
    pub pos_m: [f64; 3],
    /// Orientation in VRPN's order `(x, y, z, w)`.
    pub quat_xyzw: [f64; 4],
}

impl PosQuat {
    /// The orientation in trackbus order `[w, x, y, z]`.
    #[inline]
    pub fn wxyz(&self) -> [f64; 4] {
        let [x, y, z, w] = self.quat_xyzw;
        [w, x, y, z]
    }
}

fn sensor(what: &'static str, p: &[u8]) -> Result<u32, PayloadError> {
    let s = be_u32(p, 0) as i32;
    u32::try_from(s).map_err(|_| PayloadError::NegativeSensor { what, sensor: s })
}

/// Decodes a `Pos_Quat` payload: `i32 sensor, i32 pad, f64 pos[3], f64
/// quat[4]` (x, y, z, w), exactly 64 bytes.
#[inline]
pub fn decode_pos_quat(p: &[u8]) -> Result<PosQuat, PayloadError> {
    if p.len() != POS_QUAT_LEN {
        return Err(PayloadError::WrongLength {
            what: POS_QUAT,
            len: p.len(),
            expected: POS_QUAT_LEN,
        });
    }
    Ok(PosQuat {
        sensor: sensor(POS_QUAT, p)?,
        pos_m: [be_f64(p, 8), be_f64(p, 16), be_f64(p, 24)],
        quat_xyzw: [be_f64(p, 32), be_f64(p, 40), be_f64(p, 48), be_f64(p, 56)],
    })
}

/// A velocity or acceleration report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate {
    /// Sensor number, from 0.
    pub sensor: u32,
    /// Linear rate: m/s (velocity) or m/s² (acceleration).
    pub linear: [f64; 3],
    /// Rotation per `dt_s`, `(x, y, z, w)`.
    pub quat_xyzw: [f64; 4],
    /// Interval the rotation applies to, s.
    pub dt_s: f64,
}

impl Rate {
    /// The rotation rate as a vector (axis × angle / dt), rad/s (rad/s² for
    /// acceleration); `None` when `dt_s` is not positive, values are not
    /// finite, or the rate is too large to be finite.
    pub fn angular(&self) -> Option<[f64; 3]> {
        let [x, y, z, w] = self.quat_xyzw;
        let norm = (x * x + y * y + z * z + w * w).sqrt();
        if self.dt_s.is_nan() || self.dt_s <= 0.0 || !norm.is_finite() || norm == 0.0 {
            return None;
        }
        let (x, y, z, w) = (x / norm, y / norm, z / norm, w / norm);
        // q and -q are the same rotation; take the short way round.
        let (x, y, z, w) = if w < 0.0 {
            (-x, -y, -z, -w)
        } else {
            (x, y, z, w)
        };
        let s = (x * x + y * y + z * z).sqrt();
        let angle = 2.0 * s.atan2(w);
        if s < 1e-12 {
            return Some([0.0; 3]);
        }
        let k = angle / s / self.dt_s;
        let w = [x * k, y * k, z * k];
        // A tiny `dt_s` overflows: no finite rate, not an infinite one.
        w.iter().all(|v| v.is_finite()).then_some(w)
    }
}

/// Decodes a velocity or acceleration payload: `i32 sensor, i32 pad, f64
/// v[3], f64 quat[4], f64 dt`, exactly 72 bytes.
pub fn decode_rate(what: &'static str, p: &[u8]) -> Result<Rate, PayloadError> {
    if p.len() != VELOCITY_LEN {
        return Err(PayloadError::WrongLength {
            what,
            len: p.len(),
            expected: VELOCITY_LEN,
        });
    }
    Ok(Rate {
        sensor: sensor(what, p)?,
        linear: [be_f64(p, 8), be_f64(p, 16), be_f64(p, 24)],
        quat_xyzw: [be_f64(p, 32), be_f64(p, 40), be_f64(p, 48), be_f64(p, 56)],
        dt_s: be_f64(p, 64),
    })
}

/// A BaseClass text message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Text<'a> {
    /// 0 normal, 1 warning, 2 error.
    pub severity: u32,
    /// Level (device-specific).
    pub level: u32,
    /// The text, without NUL.
    pub message: &'a [u8],
}

/// Decodes a text message: `u32 severity, u32 level`, then a NUL-terminated
/// string of at most 1024 bytes (the rest of the 1032-byte buffer is undefined).
pub fn decode_text(p: &[u8]) -> Result<Text<'_>, PayloadError> {
    if p.len() < 9 {
        return Err(PayloadError::BadText {
            reason: "shorter than severity, level and a NUL",
        });
    }
    if p.len() > 8 + MAX_TEXT_LEN {
        return Err(PayloadError::BadText {
            reason: "longer than VRPN's 1032-byte text buffer",
        });
    }
    let body = &p[8..];
    let end = body
        .iter()
        .position(|b| *b == 0)
        .ok_or(PayloadError::BadText {
            reason: "text is not NUL-terminated",
        })?;
    Ok(Text {
        severity: be_u32(p, 0),
        level: be_u32(p, 4),
        message: &body[..end],
    })
}

// ---------------------------------------------------------------- dispatch

/// What a remote type id means to this client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Known {
    /// A name this client does not handle.
    Other,
    PosQuat,
    Velocity,
    Acceleration,
    Ping,
    Pong,
    Text,
}

impl Known {
    fn of(name: &[u8]) -> Self {
        match name {
            n if n == POS_QUAT.as_bytes() => Self::PosQuat,
            n if n == VELOCITY.as_bytes() => Self::Velocity,
            n if n == ACCELERATION.as_bytes() => Self::Acceleration,
            n if n == PING.as_bytes() => Self::Ping,
            n if n == PONG.as_bytes() => Self::Pong,
            n if n == TEXT.as_bytes() => Self::Text,
            _ => Self::Other,
        }
    }
}

/// Why a well-formed message was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ignored {
    /// Its type id was never described (VRPN drops these silently).
    Undescribed,
    /// It is from another device on the same server.
    OtherSender,
    /// A type this client does not handle.
    OtherType,
}

/// A decoded message from the server.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message<'a> {
    /// A pose of the wanted device.
    Pose(PosQuat),
    /// A velocity report of the wanted device.
    Velocity(Rate),
    /// An acceleration report of the wanted device.
    Acceleration(Rate),
    /// A ping addressed to the wanted device.
    Ping,
    /// A pong from the wanted device.
    Pong,
    /// A text message from the wanted device.
    Text(Text<'a>),
    /// A system message (descriptions are already applied).
    System(SystemMessage<'a>),
    /// Not for this client.
    Ignored(Ignored),
}

/// The client's view of the server's numbering: which remote sender id is
/// the wanted device and what each remote type id means. Feed every frame
/// through [`Dispatcher::dispatch`].
#[derive(Debug, Clone)]
pub struct Dispatcher {
    wanted: Vec<u8>,
    senders: Vec<bool>,
    /// Names of the senders the server described (at most 64), to tell a
    /// user who asked for a name the server does not have which it has.
    names: Vec<String>,
    /// `None`: never described.
    types: Vec<Option<Known>>,
}

impl Dispatcher {
    /// A dispatcher for device (sender) `wanted`, knowing no ids yet.
    pub fn new(wanted: &str) -> Self {
        Self {
            wanted: wanted.as_bytes().to_vec(),
            senders: Vec::new(),
            names: Vec::new(),
            types: Vec::new(),
        }
    }

    /// True once the server has described the wanted device.
    pub fn knows_device(&self) -> bool {
        self.senders.iter().any(|s| *s)
    }

    /// The sender (device) names the server described, in order, without
    /// the server's own connection-control sender.
    pub fn described_senders(&self) -> &[String] {
        &self.names
    }

    fn set<T: Copy + Default>(v: &mut Vec<T>, id: i32, value: T) {
        // `id` was checked to be 0..=MAX_REMOTE_ID.
        let i = id as usize;
        if v.len() <= i {
            v.resize(i + 1, T::default());
        }
        v[i] = value;
    }

    /// Decodes one frame. Errors mean the server broke the protocol: VRPN
    /// itself drops the connection then.
    #[inline]
    pub fn dispatch<'a>(&mut self, frame: &Frame<'a>) -> Result<Message<'a>, PayloadError> {
        let h = &frame.header;
        if h.kind < 0 {
            let m = decode_system(frame)?;
            match m {
                SystemMessage::SenderDescription { id, name } => {
                    Self::set(&mut self.senders, id, name == self.wanted.as_slice());
                    let text = String::from_utf8_lossy(name).into_owned();
                    if self.names.len() < 64
                        && !text.starts_with("VRPN Control")
                        && !self.names.contains(&text)
                    {
                        self.names.push(text);
                    }
                }
                SystemMessage::TypeDescription { id, name } => {
                    Self::set(&mut self.types, id, Some(Known::of(name)));
                }
                _ => {}
            }
            return Ok(Message::System(m));
        }
        let Some(known) = self.types.get(h.kind as usize).copied().flatten() else {
            return Ok(Message::Ignored(Ignored::Undescribed));
        };
        if known == Known::Other {
            return Ok(Message::Ignored(Ignored::OtherType));
        }
        let ours = usize::try_from(h.sender)
            .ok()
            .and_then(|s| self.senders.get(s).copied())
            .unwrap_or(false);
        if !ours {
            return Ok(Message::Ignored(Ignored::OtherSender));
        }
        let p = frame.payload;
        Ok(match known {
            Known::PosQuat => Message::Pose(decode_pos_quat(p)?),
            Known::Velocity => Message::Velocity(decode_rate(VELOCITY, p)?),
            Known::Acceleration => Message::Acceleration(decode_rate(ACCELERATION, p)?),
            Known::Ping | Known::Pong => {
                if !p.is_empty() {
                    return Err(PayloadError::WrongLength {
                        what: if known == Known::Ping { PING } else { PONG },
                        len: p.len(),
                        expected: 0,
                    });
                }
                if known == Known::Ping {
                    Message::Ping
                } else {
                    Message::Pong
                }
            }
            Known::Text => Message::Text(decode_text(p)?),
            Known::Other => Message::Ignored(Ignored::OtherType),
        })
    }
}

// ---------------------------------------------------------------- encoding

/// A message time: wall-clock seconds and microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Timeval {
    /// Seconds since the Unix epoch (32 bits on the wire).
    pub sec: u32,
    /// Microseconds.
    pub usec: u32,
}

impl Timeval {
    /// The wall clock now. VRPN messages carry the sender's wall-clock
    /// time; this is only ever written on the wire, never used as a stamp.
    #[expect(
        clippy::disallowed_methods,
        reason = "the VRPN wire format carries wall-clock time"
    )]
    pub fn now() -> Self {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            sec: d.as_secs() as u32,
            usec: d.subsec_micros(),
        }
    }
}

/// Appends one message: header, payload, zero padding.
pub fn encode_frame(
    out: &mut Vec<u8>,
    time: Timeval,
    sender: i32,
    kind: i32,
    seq: u32,
    payload: &[u8],
) {
    debug_assert!(HEADER_LEN + payload.len() <= MAX_MESSAGE_LEN);
    out.extend_from_slice(&((HEADER_LEN + payload.len()) as u32).to_be_bytes());
    out.extend_from_slice(&time.sec.to_be_bytes());
    out.extend_from_slice(&time.usec.to_be_bytes());
    out.extend_from_slice(&sender.to_be_bytes());
    out.extend_from_slice(&kind.to_be_bytes());
    out.extend_from_slice(&seq.to_be_bytes());
    out.extend_from_slice(payload);
    out.resize(out.len() + padded(payload.len()) - payload.len(), 0);
}

/// Appends a sender (`kind` = [`SENDER_DESCRIPTION`]) or type
/// ([`TYPE_DESCRIPTION`]) description of `id` = `name`.
pub fn encode_description(
    out: &mut Vec<u8>,
    time: Timeval,
    kind: i32,
    id: i32,
    name: &str,
    seq: u32,
) {
    let mut p = Vec::with_capacity(name.len() + 5);
    p.extend_from_slice(&(name.len() as u32 + 1).to_be_bytes());
    p.extend_from_slice(name.as_bytes());
    p.push(0);
    encode_frame(out, time, id, kind, seq, &p);
}

/// Appends a UDP description: "send your UDP messages to `ip:port`".
pub fn encode_udp_description(out: &mut Vec<u8>, time: Timeval, ip: Ipv4Addr, port: u16, seq: u32) {
    let mut p = ip.to_string().into_bytes();
    p.push(0);
    encode_frame(out, time, i32::from(port), UDP_DESCRIPTION, seq, &p);
}

/// Appends a `Pos_Quat` report.
pub fn encode_pos_quat(
    out: &mut Vec<u8>,
    time: Timeval,
    sender: i32,
    kind: i32,
    seq: u32,
    pose: &PosQuat,
) {
    let mut p = [0u8; POS_QUAT_LEN];
    p[0..4].copy_from_slice(&pose.sensor.to_be_bytes());
    p[4..8].copy_from_slice(&pose.sensor.to_be_bytes());
    for (i, v) in pose.pos_m.iter().chain(pose.quat_xyzw.iter()).enumerate() {
        p[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_be_bytes());
    }
    encode_frame(out, time, sender, kind, seq, &p);
}

/// Appends a `Velocity` (or `Acceleration`) report: `i32 sensor, i32 pad,
/// f64 v[3], f64 quat[4]` (x, y, z, w: the rotation over `dt_s`), `f64 dt`.
pub fn encode_rate(
    out: &mut Vec<u8>,
    time: Timeval,
    sender: i32,
    kind: i32,
    seq: u32,
    rate: &Rate,
) {
    let mut p = [0u8; VELOCITY_LEN];
    p[0..4].copy_from_slice(&rate.sensor.to_be_bytes());
    p[4..8].copy_from_slice(&rate.sensor.to_be_bytes());
    let dt = [rate.dt_s];
    let values = rate
        .linear
        .iter()
        .chain(rate.quat_xyzw.iter())
        .chain(dt.iter());
    for (i, v) in values.enumerate() {
        p[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_be_bytes());
    }
    encode_frame(out, time, sender, kind, seq, &p);
}

/// The UDP lob datagram: `"<ip> <tcp-port>"` and a NUL.
pub fn lob_message(ip: Ipv4Addr, tcp_port: u16) -> Vec<u8> {
    let mut m = format!("{ip} {tcp_port}").into_bytes();
    m.push(0);
    m
}

#[cfg(test)]
mod tests;
