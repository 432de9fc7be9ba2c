//! Fastrak record parser throughput.
//!
//! `cargo bench -p trackbus_fastrak --bench parse`
//!
//! Feeds a pre-built byte stream to [`Parser::feed`] in chunks of a given
//! size and reports records per second and nanoseconds per record, the
//! median of several runs. Plain `std::time`, no harness.

use std::hint::black_box;
use std::time::Instant;

use trackbus_fastrak::protocol::{Arrival, Parser, RECORD_LEN, encode};
use trackbus_support::lab::fastrak::Units;

const RECORDS: usize = 500_000;
const RUNS: usize = 7;

fn stream(garbage_every: Option<usize>) -> (Vec<u8>, usize) {
    let mut v = Vec::with_capacity(RECORDS * (RECORD_LEN + 4));
    let mut good = 0;
    for i in 0..RECORDS {
        let a = (i % 6283) as f32 * 0.001;
        let (s, c) = (a / 2.0).sin_cos();
        let station = 1 + (i % 4) as u8;
        v.extend_from_slice(&encode(
            station,
            b' ',
            [i as f32 * 0.001, -12.5, 30.0],
            [c, s * 0.48, s * 0.6, s * 0.64],
        ));
        good += 1;
        if let Some(n) = garbage_every
            && i % n == 0
        {
            // A torn record: header and half a body.
            v.extend_from_slice(b"01 \x12\x34\x56\x78\x00\x30\x30\x31");
        }
    }
    (v, good)
}

/// Median of `RUNS` timings, ns per record.
fn bench(name: &str, bytes: &[u8], chunk: usize, want: usize) {
    let mut times = Vec::with_capacity(RUNS);
    for _ in 0..RUNS {
        let mut p = Parser::new(115_200, Units::Inches);
        let mut n = 0usize;
        let mut sum = 0.0f64;
        let t0 = Instant::now();
        for (k, c) in bytes.chunks(chunk).enumerate() {
            p.feed(
                black_box(c),
                Arrival {
                    t_read_nanos: 1_000_000_000 + k as u64 * 1000,
                    t_floor_nanos: 0,
                },
                |r| {
                    n += 1;
                    sum += r.pos_m[0] + r.wxyz[0];
                },
            );
        }
        let dt = t0.elapsed();
        black_box(sum);
        assert_eq!(n, want, "{name}: parser lost records");
        times.push(dt.as_nanos() as f64 / want as f64);
    }
    times.sort_by(f64::total_cmp);
    let ns = times[RUNS / 2];
    println!(
        "{name:<44} {:>12.0} records/s  {ns:>7.1} ns/record  (min {:.1}, max {:.1})",
        1e9 / ns,
        times[0],
        times[RUNS - 1]
    );
}

fn main() {
    println!("fastrak parser: {RECORDS} records of {RECORD_LEN} bytes, median of {RUNS} runs");
    let (clean, n) = stream(None);
    bench("clean, 4096-byte reads", &clean, 4096, n);
    bench(
        "clean, one record per read (32 bytes)",
        &clean,
        RECORD_LEN,
        n,
    );
    bench("clean, 7-byte reads (records split)", &clean, 7, n);
    let (dirty, n) = stream(Some(10));
    bench("torn record every 10th, 4096-byte reads", &dirty, 4096, n);
}
