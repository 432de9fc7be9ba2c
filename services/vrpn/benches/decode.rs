//! VRPN frame decoding throughput, for BENCHMARKS.md.
//!
//! `cargo bench -p trackbus_vrpn --bench decode`
//!
//! Three cases, each the median of 11 runs over 200 000 `Pos_Quat` frames
//! of 3 sensors:
//! - `tcp-stream`: bytes fed to the TCP reassembly buffer in 64 KiB reads,
//!   each frame framed, dispatched (id → name) and decoded to a pose with
//!   the quaternion reordered to w, x, y, z;
//! - `udp-datagrams`: the same in 1408-byte datagrams of 16 frames;
//! - `tcp+timing`: `tcp-stream` plus the per-pose work the client does
//!   after decoding (per-sensor time order, server-clock mapping).
//!
//! No sockets and no bus: what is measured is the driver's own decoding.

use std::hint::black_box;
use std::time::Instant;

use trackbus_vrpn::codec::{
    self, Dispatcher, Message, POS_QUAT, PosQuat, SENDER_DESCRIPTION, StreamBuffer,
    TYPE_DESCRIPTION, Timeval,
};
use trackbus_vrpn::timing::{ClockMap, Order, SensorOrder};

const FRAMES: usize = 200_000;
const RUNS: usize = 11;
const PER_DATAGRAM: usize = 16;

fn descriptions() -> Vec<u8> {
    let mut b = Vec::new();
    let t = Timeval::default();
    codec::encode_description(&mut b, t, SENDER_DESCRIPTION, 0, "VRPN Control", 0);
    codec::encode_description(&mut b, t, SENDER_DESCRIPTION, 1, "Tracker0", 1);
    codec::encode_description(&mut b, t, TYPE_DESCRIPTION, 4, POS_QUAT, 2);
    b
}

fn pose_frames() -> Vec<Vec<u8>> {
    let base = Timeval::now();
    (0..FRAMES)
        .map(|i| {
            let mut f = Vec::with_capacity(88);
            let us = u64::from(base.usec) + (i / 3) as u64 * 1000;
            let t = Timeval {
                sec: base.sec + (us / 1_000_000) as u32,
                usec: (us % 1_000_000) as u32,
            };
            let a = i as f64 * 1e-3;
            let p = PosQuat {
                sensor: (i % 3) as u32,
                pos_m: [a.sin(), a.cos(), 1.5],
                quat_xyzw: [0.0, 0.0, (a / 2.0).sin(), (a / 2.0).cos()],
            };
            codec::encode_pos_quat(&mut f, t, 1, 4, i as u32, &p);
            f
        })
        .collect()
}

/// Decodes every frame of `stream` (TCP case); returns a checksum.
fn decode_stream(stream: &[u8], timing: bool) -> (usize, f64) {
    let mut buf = StreamBuffer::new();
    let mut d = Dispatcher::new("Tracker0");
    let mut order = SensorOrder::default();
    let mut clock = ClockMap::new();
    let mut n = 0;
    let mut sum = 0.0;
    let mut t_read = 1_000_000_000u64;
    for chunk in stream.chunks(65_536) {
        let mut rest = chunk;
        while !rest.is_empty() {
            let k = buf.extend(rest);
            rest = &rest[k..];
            t_read += 1000;
            while let Some(f) = buf.next_frame().expect("valid stream") {
                if let Message::Pose(p) = d.dispatch(&f).expect("valid frame") {
                    let wxyz = p.wxyz();
                    sum += wxyz[0] + p.pos_m[0];
                    if timing {
                        let t_dev = f.header.time_nanos();
                        if order.check(p.sensor as u16, t_dev) == Order::InOrder {
                            sum += clock.observe(t_dev, t_read).t_sample_nanos as f64 * 1e-30;
                        }
                    }
                    n += 1;
                }
            }
        }
    }
    (n, sum)
}

fn decode_datagrams(datagrams: &[Vec<u8>], desc: &[u8]) -> (usize, f64) {
    let mut d = Dispatcher::new("Tracker0");
    for f in codec::datagram_frames(desc) {
        d.dispatch(&f.expect("valid")).expect("valid");
    }
    let mut n = 0;
    let mut sum = 0.0;
    for dg in datagrams {
        for f in codec::datagram_frames(dg) {
            if let Message::Pose(p) = d.dispatch(&f.expect("valid")).expect("valid") {
                sum += p.wxyz()[0] + p.pos_m[0];
                n += 1;
            }
        }
    }
    (n, sum)
}

fn report(name: &str, bytes: usize, mut run: impl FnMut() -> (usize, f64)) {
    let mut ns = Vec::with_capacity(RUNS);
    for _ in 0..RUNS {
        let t = Instant::now();
        let (n, sum) = black_box(run());
        let dt = t.elapsed();
        assert_eq!(n, FRAMES);
        black_box(sum);
        ns.push(dt.as_nanos() as f64);
    }
    ns.sort_by(f64::total_cmp);
    let median = ns[RUNS / 2];
    let per_frame = median / FRAMES as f64;
    println!(
        "{name:<14} {:>7.1} M frames/s  {per_frame:>6.1} ns/frame  {:>7.0} MB/s  \
         (median of {RUNS}; min {:.1}, max {:.1} ns/frame)",
        FRAMES as f64 / median * 1e3,
        bytes as f64 / median * 1e3,
        ns[0] / FRAMES as f64,
        ns[RUNS - 1] / FRAMES as f64,
    );
}

fn main() {
    let desc = descriptions();
    let frames = pose_frames();
    let mut stream = desc.clone();
    for f in &frames {
        stream.extend_from_slice(f);
    }
    let datagrams: Vec<Vec<u8>> = frames.chunks(PER_DATAGRAM).map(|c| c.concat()).collect();
    assert!(datagrams[0].len() <= codec::MAX_MESSAGE_LEN.min(1472));
    println!(
        "VRPN decode, {FRAMES} Pos_Quat frames of 88 bytes ({} datagrams of {PER_DATAGRAM})",
        datagrams.len()
    );
    report("tcp-stream", stream.len(), || decode_stream(&stream, false));
    report("udp-datagrams", stream.len(), || {
        decode_datagrams(&datagrams, &desc)
    });
    report("tcp+timing", stream.len(), || decode_stream(&stream, true));
}
