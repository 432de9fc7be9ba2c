//! Parser throughput of the MARG driver, records per second: text lines,
//! binary frames, HID reports, and the whole per-sample path after
//! parsing (conditioning and device-time mapping).
//!
//! `cargo bench -p trackbus_marg --bench parse` (median of 11 runs of
//! 200 000 records each, fed in 4 KiB chunks as the serial port reads).

use std::hint::black_box;
use std::time::Instant;

use trackbus_marg::binary::{self, BinaryParser};
use trackbus_marg::clock::ClockMapper;
use trackbus_marg::condition::Conditioner;
use trackbus_marg::reading::Reading;
use trackbus_marg::report::ReportDecoder;
use trackbus_marg::text::{TextParser, format_line};
use trackbus_support::lab::marg::{Axes, Limits, MargOptions, Units};

const RECORDS: usize = 200_000;
const RUNS: usize = 11;
const CHUNK: usize = 4096;

fn reading(i: usize) -> Reading {
    let a = i as f64 * 1e-3;
    Reading {
        t_device_ticks: Some(i as u64 * 1000),
        seq: Some(i as u16),
        gyro: Some([0.123456 * a.sin(), -0.654321 * a.cos(), 0.011 * a]),
        accel: Some([0.0123 * a.cos(), -0.0456, 9.80665 + 0.01 * a.sin()]),
        mag: Some([21.5 + a.sin(), -3.25 * a.cos(), -40.125]),
        temperature_c: Some(24.5),
    }
}

/// Median records/s of `RUNS` runs of `run` over `RECORDS` records.
fn bench(name: &str, bytes_per_record: f64, mut run: impl FnMut() -> usize) {
    let mut rates = Vec::with_capacity(RUNS);
    for _ in 0..RUNS {
        let t = Instant::now();
        let n = run();
        let secs = t.elapsed().as_secs_f64();
        assert_eq!(n, RECORDS, "{name}: parsed {n} of {RECORDS}");
        rates.push(n as f64 / secs);
    }
    rates.sort_by(f64::total_cmp);
    let median = rates[RUNS / 2];
    let mb = if bytes_per_record > 0.0 {
        format!("; {:.0} MB/s", median * bytes_per_record / 1e6)
    } else {
        String::new()
    };
    println!(
        "{name:<36} {:>6.2} M records/s (median of {RUNS}; min {:.2}, max {:.2}); {:.0} ns/record{mb}",
        median / 1e6,
        rates[0] / 1e6,
        rates[RUNS - 1] / 1e6,
        1e9 / median
    );
}

fn main() {
    let text: Vec<u8> = (0..RECORDS)
        .flat_map(|i| format_line("MARG", &reading(i)).into_bytes())
        .collect();
    bench(
        "text lines (with checksum)",
        text.len() as f64 / RECORDS as f64,
        || {
            let mut p = TextParser::new("MARG", true);
            let mut n = 0;
            for c in text.chunks(CHUNK) {
                p.feed(c, &mut |r| {
                    black_box(&r);
                    n += 1;
                });
            }
            n
        },
    );

    let bin: Vec<u8> = (0..RECORDS)
        .flat_map(|i| binary::encode(i as u16, &reading(i)))
        .collect();
    bench("binary frames (CRC-16)", binary::MARG_FRAME as f64, || {
        let mut p = BinaryParser::new();
        let mut n = 0;
        for c in bin.chunks(CHUNK) {
            p.feed(c, &mut |r| {
                black_box(&r);
                n += 1;
            });
        }
        n
    });

    let opts: MargOptions = toml::from_str(
        r#"
transport = "hid"
[hid]
vid = 0x1209
pid = 0x4d41
report_id = 1
time = { offset = 1, type = "u32" }
gyro = { offset = 5, type = "i16", scale = 70.0 }
accel = { offset = 11, type = "i16", scale = 0.061 }
mag = { offset = 17, type = "i16", scale = 0.14 }
temperature = { offset = 23, type = "i16", scale = 0.0625, add = 25.0 }
"#,
    )
    .expect("layout");
    let reports: Vec<[u8; 32]> = (0..RECORDS)
        .map(|i| {
            let mut r = [0u8; 32];
            r[0] = 1;
            r[1..5].copy_from_slice(&(i as u32 * 1000).to_le_bytes());
            for k in 0..10 {
                let v = ((i * 7 + k * 13) % 4000) as i16 - 2000;
                r[5 + 2 * k..7 + 2 * k].copy_from_slice(&v.to_le_bytes());
            }
            r
        })
        .collect();
    let hid = opts.hid.as_ref().expect("hid");
    bench("HID reports (32 B, i16 + u32 layout)", 32.0, || {
        let mut d = ReportDecoder::new(hid);
        let mut n = 0;
        for r in &reports {
            d.feed(r, &mut |r| {
                black_box(&r);
                n += 1;
            });
        }
        n
    });

    let readings: Vec<Reading> = (0..RECORDS).map(reading).collect();
    bench("conditioning + clock mapping", 0.0, || {
        let mut c = Conditioner::new(Units::default(), Axes::default(), None, Limits::default());
        let mut m = ClockMapper::new(1000, Some(32), 30);
        let mut n = 0;
        for (i, r) in readings.iter().enumerate() {
            let out = c.condition(r);
            let t = m.observe(
                r.t_device_ticks.unwrap_or(0),
                1_000_000_000 + i as u64 * 1_000_000 + 300_000,
            );
            black_box((out, t));
            n += 1;
        }
        n
    });
}
