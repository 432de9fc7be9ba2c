//! The bridge's messages on zenoh: a fixed 32-byte header and the bus's own
//! `#[repr(C)]` records, little-endian, each of an exact size.
//!
//! Everything that arrives is untrusted. [`decode`] refuses anything that is
//! not exactly one well-formed message (magic, version, kind, size) as
//! *malformed*; the callers then check the contents (names, numbers, stamps)
//! and refuse what is implausible. Only plain-old-data records cross the
//! wire (every bit pattern of them is a value), so reading one from bytes
//! cannot produce an invalid Rust value — only implausible numbers, which
//! the checks catch.
//!
//! | kind | body |
//! |---|---|
//! | poses | `count: u32`, message sequence `u32` (per sender session, from 1, wrapping past 0; 0 = not numbered), then `count` × ([`PoseHeader`] + [`Pose`]), 1 ≤ count ≤ [`MAX_BATCH`] |
//! | raw | [`RawHeader`] + [`RawSample`] |
//! | status | [`BusStatus`] |
//! | clock request | a nonce `u64` (the requester keeps its `t1`) |
//! | clock reply | the request's nonce, `t2`, `t3` + host [`Name`] |

use trackbus_schema::{BusStatus, Name, Pose, PoseHeader, RawHeader, RawSample};

/// `"TBZ1"` read as a little-endian u32.
pub const MAGIC: u32 = u32::from_le_bytes(*b"TBZ1");
/// Version of the message layout.
pub const VERSION: u16 = 1;
/// Bytes of the common header.
pub const HEADER_BYTES: usize = 32;
/// Most poses one message carries (everything one wake-up of the exporting
/// bridge found, so 64 targets at 1 kHz cost one message per millisecond).
pub const MAX_BATCH: usize = 64;
/// Bytes of one pose record in a poses message.
pub const POSE_RECORD_BYTES: usize = size_of::<PoseHeader>() + size_of::<Pose>();

/// What a message carries.
#[repr(u16)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Poses and their stamps (a batch).
    Pose = 1,
    /// A raw sample of a remote driver.
    Raw = 2,
    /// The bus status of the tracking host.
    Status = 3,
    /// A clock exchange request (a nonce).
    ClockRequest = 4,
    /// A clock exchange reply (the nonce, `t2`, `t3`, host name).
    ClockReply = 5,
}

impl Kind {
    fn from_u16(v: u16) -> Option<Self> {
        Some(match v {
            1 => Self::Pose,
            2 => Self::Raw,
            3 => Self::Status,
            4 => Self::ClockRequest,
            5 => Self::ClockReply,
            _ => return None,
        })
    }

    /// Bytes of the body of this kind.
    pub fn body_bytes(self) -> usize {
        match self {
            Self::Pose => 8 + POSE_RECORD_BYTES,
            Self::Raw => size_of::<RawHeader>() + size_of::<RawSample>(),
            Self::Status => size_of::<BusStatus>(),
            Self::ClockRequest => 8,
            Self::ClockReply => 24 + Name::CAPACITY,
        }
    }
}

/// The common header of every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// What follows.
    pub kind: Kind,
    /// The sender's clock domain (never 0).
    pub domain: u32,
    /// The sender bridge's session (changes when it restarts).
    pub session: u64,
    /// When the sender sent it, sender's clock.
    pub t_send_nanos: u64,
}

/// Why bytes are not a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Malformed {
    /// Shorter than the header.
    #[error("{0} bytes: shorter than a header")]
    Short(usize),
    /// Not a trackbus bridge message.
    #[error("wrong magic")]
    Magic,
    /// A layout version this build does not speak.
    #[error("version {0} (this bridge speaks {VERSION})")]
    Version(u16),
    /// An unknown kind.
    #[error("unknown kind {0}")]
    Kind(u16),
    /// The size does not match the kind.
    #[error("{got} bytes for a {kind:?} message of {want}")]
    Size {
        /// The kind.
        kind: Kind,
        /// Bytes received.
        got: usize,
        /// Bytes it must have.
        want: usize,
    },
    /// Domain 0 (the local clock) cannot come from a peer.
    #[error("sender clock domain 0")]
    Domain,
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// A message's header and its body bytes, if `bytes` is exactly one
/// well-formed message.
pub fn decode(bytes: &[u8]) -> Result<(Header, &[u8]), Malformed> {
    if bytes.len() < HEADER_BYTES {
        return Err(Malformed::Short(bytes.len()));
    }
    if u32_at(bytes, 0) != MAGIC {
        return Err(Malformed::Magic);
    }
    let version = u16_at(bytes, 4);
    if version != VERSION {
        return Err(Malformed::Version(version));
    }
    let raw_kind = u16_at(bytes, 6);
    let kind = Kind::from_u16(raw_kind).ok_or(Malformed::Kind(raw_kind))?;
    let want = if kind == Kind::Pose && bytes.len() >= HEADER_BYTES + 8 {
        let count = u32_at(bytes, HEADER_BYTES) as usize;
        if count == 0 || count > MAX_BATCH {
            return Err(Malformed::Size {
                kind,
                got: bytes.len(),
                want: HEADER_BYTES + kind.body_bytes(),
            });
        }
        HEADER_BYTES + 8 + count * POSE_RECORD_BYTES
    } else {
        HEADER_BYTES + kind.body_bytes()
    };
    if bytes.len() != want {
        return Err(Malformed::Size {
            kind,
            got: bytes.len(),
            want,
        });
    }
    let domain = u32_at(bytes, 8);
    if domain == 0 {
        return Err(Malformed::Domain);
    }
    Ok((
        Header {
            kind,
            domain,
            session: u64_at(bytes, 16),
            t_send_nanos: u64_at(bytes, 24),
        },
        &bytes[HEADER_BYTES..],
    ))
}

/// Appends the header of a message of `kind`.
fn put_header(out: &mut Vec<u8>, h: &Header) {
    out.clear();
    out.extend_from_slice(&MAGIC.to_le_bytes());
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(h.kind as u16).to_le_bytes());
    out.extend_from_slice(&h.domain.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&h.session.to_le_bytes());
    out.extend_from_slice(&h.t_send_nanos.to_le_bytes());
}

/// Marker for the plain-old-data records that cross the wire.
///
/// # Safety
/// Implementors are `#[repr(C)]`, hold only integers, floats, byte arrays
/// and unions or arrays of such (every bit pattern is a value).
pub unsafe trait Pod: Copy {}
// SAFETY: repr(C) records of integers, floats and byte-array names.
unsafe impl Pod for PoseHeader {}
// SAFETY: as above.
unsafe impl Pod for Pose {}
// SAFETY: as above.
unsafe impl Pod for RawHeader {}
// SAFETY: integers and a repr(C) union of repr(C) float/integer records and
// a byte array.
unsafe impl Pod for RawSample {}
// SAFETY: integers and arrays of repr(C) integer/float/name records.
unsafe impl Pod for BusStatus {}

/// Appends the bytes of `v` (read straight from its memory, so a record
/// that lives in shared memory is copied as the writer left it).
///
/// # Safety
/// `v` points to a readable `T`.
pub unsafe fn put_pod<T: Pod>(out: &mut Vec<u8>, v: *const T) {
    let n = size_of::<T>();
    out.reserve(n);
    let at = out.len();
    // SAFETY: `v` is readable for `n` bytes (caller), the vector has room for
    // `n` more bytes, and the regions cannot overlap.
    unsafe {
        core::ptr::copy_nonoverlapping(v.cast::<u8>(), out.as_mut_ptr().add(at), n);
        out.set_len(at + n);
    }
}

/// The `T` at the start of `bytes`.
///
/// # Panics
/// When `bytes` is shorter than a `T` (callers slice exact bodies).
pub fn get_pod<T: Pod>(bytes: &[u8]) -> T {
    assert!(bytes.len() >= size_of::<T>());
    // SAFETY: long enough (checked), unaligned read, and every bit pattern is
    // a `T` (`Pod`).
    unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) }
}

/// Starts a poses message in `out` (then [`push_pose`], then
/// [`finish_poses`]).
pub fn start_poses(out: &mut Vec<u8>, h: &Header) {
    put_header(out, h);
    out.extend_from_slice(&[0u8; 8]);
}

/// Appends one pose to the message begun by [`start_poses`].
///
/// # Safety
/// `header` and `pose` point to readable records.
pub unsafe fn push_pose(out: &mut Vec<u8>, header: *const PoseHeader, pose: *const Pose) {
    // SAFETY: the caller's guarantee.
    unsafe {
        put_pod(out, header);
        put_pod(out, pose);
    }
}

/// Poses in the message begun by [`start_poses`].
pub fn batch_len(out: &[u8]) -> usize {
    out.len().saturating_sub(HEADER_BYTES + 8) / POSE_RECORD_BYTES
}

/// Writes the count and message sequence `msg_seq` of the message begun by
/// [`start_poses`] and stamps its send time.
pub fn finish_poses(out: &mut [u8], t_send_nanos: u64, msg_seq: u32) {
    let n = batch_len(out) as u32;
    out[HEADER_BYTES..HEADER_BYTES + 4].copy_from_slice(&n.to_le_bytes());
    out[HEADER_BYTES + 4..HEADER_BYTES + 8].copy_from_slice(&msg_seq.to_le_bytes());
    out[24..32].copy_from_slice(&t_send_nanos.to_le_bytes());
}

/// Encodes a message of one pose into `out`.
///
/// # Safety
/// `header` and `pose` point to readable records (they may be in shared
/// memory).
pub unsafe fn encode_pose(
    out: &mut Vec<u8>,
    h: &Header,
    header: *const PoseHeader,
    pose: *const Pose,
) {
    start_poses(out, h);
    // SAFETY: the caller's guarantee.
    unsafe { push_pose(out, header, pose) };
    finish_poses(out, h.t_send_nanos, 0);
}

/// Encodes a raw-sample message into `out`.
///
/// # Safety
/// As for [`encode_pose`].
pub unsafe fn encode_raw(
    out: &mut Vec<u8>,
    h: &Header,
    header: *const RawHeader,
    sample: *const RawSample,
) {
    put_header(out, h);
    // SAFETY: the caller's guarantee.
    unsafe {
        put_pod(out, header);
        put_pod(out, sample);
    }
}

/// Encodes a status message into `out`.
pub fn encode_status(out: &mut Vec<u8>, h: &Header, status: &BusStatus) {
    put_header(out, h);
    // SAFETY: a reference is readable.
    unsafe { put_pod(out, status) };
}

/// Encodes a clock request carrying `nonce`.
pub fn encode_clock_request(out: &mut Vec<u8>, h: &Header, nonce: u64) {
    put_header(out, h);
    out.extend_from_slice(&nonce.to_le_bytes());
}

/// Encodes a clock reply: `t` is the request's nonce, `t2`, `t3`.
pub fn encode_clock_reply(out: &mut Vec<u8>, h: &Header, t: [u64; 3], host: &Name) {
    put_header(out, h);
    for x in t {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out.extend_from_slice(host.raw_bytes());
}

/// The poses of a poses message body (as [`decode`] checked it).
pub fn poses_body(body: &[u8]) -> impl Iterator<Item = (PoseHeader, Pose)> + '_ {
    body.get(8..)
        .unwrap_or(&[])
        .chunks_exact(POSE_RECORD_BYTES)
        .map(|r| (get_pod(r), get_pod(&r[size_of::<PoseHeader>()..])))
}

/// The message sequence of a poses message body (0: the sender does not
/// number its messages).
pub fn poses_seq(body: &[u8]) -> u32 {
    body.get(4..8)
        .map_or(0, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// Poses messages missing between the previous sequence `prev` and `seq`
/// of one sender session (0 when in order, a repeat, or not numbered).
pub fn seq_gap(prev: u32, seq: u32) -> u64 {
    if prev == 0 || seq == 0 {
        return 0;
    }
    // Sequences skip 0 when they wrap.
    let d = seq.wrapping_sub(prev);
    let d = if seq < prev { d.wrapping_sub(1) } else { d };
    if d == 0 || d > u32::MAX / 2 {
        0
    } else {
        u64::from(d - 1)
    }
}

/// The sample in a raw message body.
pub fn raw_body(body: &[u8]) -> (RawHeader, RawSample) {
    let n = size_of::<RawHeader>();
    (get_pod(body), get_pod(&body[n..]))
}

/// The nonce of a clock request body.
pub fn clock_request_body(body: &[u8]) -> u64 {
    u64_at(body, 0)
}

/// `([nonce, t2, t3], host)` of a clock reply body.
pub fn clock_reply_body(body: &[u8]) -> ([u64; 3], Name) {
    let mut name = [0u8; Name::CAPACITY];
    name.copy_from_slice(&body[24..24 + Name::CAPACITY]);
    (
        [u64_at(body, 0), u64_at(body, 8), u64_at(body, 16)],
        Name::from_raw_bytes(name),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(kind: Kind) -> Header {
        Header {
            kind,
            domain: 7,
            session: 11,
            t_send_nanos: 13,
        }
    }

    #[test]
    fn a_pose_round_trips_bit_for_bit() {
        let mut pose = Pose::empty(Name::new("head").unwrap());
        pose.pos_m = [0.1, -0.2, 1.5];
        pose.wxyz = [0.5, 0.5, -0.5, 0.5];
        let ph = PoseHeader {
            seq: 42,
            fusion_session: 9,
            t_sample_nanos: 1_000,
            ..PoseHeader::default()
        };
        let mut out = Vec::new();
        unsafe { encode_pose(&mut out, &header(Kind::Pose), &ph, &pose) };
        let (h, body) = decode(&out).unwrap();
        assert_eq!(h, header(Kind::Pose));
        assert_eq!(poses_body(body).collect::<Vec<_>>(), vec![(ph, pose)]);
    }

    #[test]
    fn sequence_gaps_count_missing_messages_across_the_wrap() {
        assert_eq!(seq_gap(5, 6), 0);
        assert_eq!(seq_gap(5, 8), 2);
        assert_eq!(seq_gap(u32::MAX, 1), 0);
        assert_eq!(seq_gap(u32::MAX - 1, 2), 2);
        // A repeat, an older message and unnumbered senders are no loss.
        assert_eq!(seq_gap(8, 8), 0);
        assert_eq!(seq_gap(8, 5), 0);
        assert_eq!(seq_gap(0, 9), 0);
        assert_eq!(seq_gap(9, 0), 0);
    }

    #[test]
    fn a_batch_round_trips_and_a_bad_count_is_malformed() {
        let mut out = Vec::new();
        start_poses(&mut out, &header(Kind::Pose));
        let poses: Vec<(PoseHeader, Pose)> = (0..3)
            .map(|i| {
                let mut p = Pose::empty(Name::new(&format!("t{i}")).unwrap());
                p.pos_m = [i as f64; 3];
                (
                    PoseHeader {
                        seq: i,
                        ..PoseHeader::default()
                    },
                    p,
                )
            })
            .collect();
        for (h, p) in &poses {
            unsafe { push_pose(&mut out, h, p) };
        }
        finish_poses(&mut out, 99, 7);
        assert_eq!(poses_seq(&out[HEADER_BYTES..]), 7);
        let (h, body) = decode(&out).unwrap();
        assert_eq!(h.t_send_nanos, 99);
        assert_eq!(poses_body(body).collect::<Vec<_>>(), poses);
        let mut bad = out.clone();
        bad[HEADER_BYTES..HEADER_BYTES + 4].copy_from_slice(&4u32.to_le_bytes());
        assert!(matches!(decode(&bad), Err(Malformed::Size { .. })));
        bad[HEADER_BYTES..HEADER_BYTES + 4].copy_from_slice(&0u32.to_le_bytes());
        assert!(matches!(decode(&bad), Err(Malformed::Size { .. })));
    }

    #[test]
    fn anything_but_one_whole_message_is_malformed() {
        let mut out = Vec::new();
        encode_clock_request(&mut out, &header(Kind::ClockRequest), 5);
        assert_eq!(clock_request_body(decode(&out).unwrap().1), 5);
        let mut long = out.clone();
        long.push(0);
        assert!(matches!(decode(&long), Err(Malformed::Size { .. })));
        assert!(matches!(
            decode(&out[..out.len() - 1]),
            Err(Malformed::Size { .. })
        ));
        assert_eq!(decode(&out[..10]), Err(Malformed::Short(10)));
        let mut bad = out.clone();
        bad[0] ^= 1;
        assert_eq!(decode(&bad), Err(Malformed::Magic));
        let mut bad = out.clone();
        bad[4] = 9;
        assert_eq!(decode(&bad), Err(Malformed::Version(9)));
        let mut bad = out.clone();
        bad[6] = 99;
        assert_eq!(decode(&bad), Err(Malformed::Kind(99)));
        let mut bad = out;
        bad[8..12].copy_from_slice(&0u32.to_le_bytes());
        assert_eq!(decode(&bad), Err(Malformed::Domain));
    }

    #[test]
    fn clock_reply_round_trips() {
        let mut out = Vec::new();
        let host = Name::new("render-1").unwrap();
        encode_clock_reply(&mut out, &header(Kind::ClockReply), [1, 2, 3], &host);
        let (_, body) = decode(&out).unwrap();
        assert_eq!(clock_reply_body(body), ([1, 2, 3], host));
    }
}
