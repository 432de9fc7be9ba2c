//! The driver loop's reconnect logic against a fake backend behind the same
//! traits as serial and HID: a device that disappears and comes back
//! (hot-plug), one that refuses for a while, one that goes silent, one that
//! sends bytes that never parse.

#![allow(clippy::unwrap_used)]

use std::collections::VecDeque;
use std::io;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use trackbus_marg::driver::{Driver, Sink};
use trackbus_marg::transport::{OpenError, Opener, Transport};
use trackbus_schema::{Marg, Measurement, RawSample};
use trackbus_support::lab::marg::MargOptions;
use trackbus_support::{Shutdown, Stamps};

/// What a fake device does on each read.
#[derive(Debug)]
enum Read {
    /// Returns these bytes (one HID report, or a chunk of a stream).
    Data(Vec<u8>),
    /// Nothing arrives for a read timeout.
    Quiet,
    /// The device is gone.
    Fail(io::ErrorKind),
}

#[derive(Debug)]
struct FakePort {
    reads: VecDeque<Read>,
}

impl Transport for FakePort {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.reads.pop_front() {
            Some(Read::Data(d)) => {
                buf[..d.len()].copy_from_slice(&d);
                Ok(d.len())
            }
            Some(Read::Quiet) | None => {
                std::thread::sleep(Duration::from_millis(2));
                Ok(0)
            }
            Some(Read::Fail(kind)) => Err(io::Error::new(kind, "device disconnected")),
        }
    }
}

/// The outcome of each open attempt, in turn; when the script is done, the
/// shutdown is triggered.
#[derive(Debug)]
struct FakeOpener {
    script: VecDeque<Result<FakePort, OpenError>>,
    opens: Arc<Mutex<u32>>,
    shutdown: Shutdown,
}

impl Opener for FakeOpener {
    type Port = FakePort;
    fn open(&mut self) -> Result<FakePort, OpenError> {
        *self.opens.lock().unwrap() += 1;
        match self.script.pop_front() {
            Some(r) => r,
            None => {
                self.shutdown.trigger();
                Err(absent())
            }
        }
    }
    fn describe(&self) -> String {
        "fake device".into()
    }
}

fn absent() -> OpenError {
    OpenError::NotFound {
        device: "HID device 1209:4d41".into(),
        what: "is not connected",
        hint: "plug it in".into(),
    }
}

#[derive(Debug, Default)]
struct VecSink {
    got: Vec<(Stamps, RawSample)>,
    skipped: u64,
    period: Option<u64>,
}

impl Sink for VecSink {
    fn publish(&mut self, stamps: Stamps, sample: &RawSample) -> bool {
        self.got.push((stamps, *sample));
        true
    }
    fn skip(&mut self, n: u64) {
        self.skipped += n;
    }
    fn set_period_nanos(&mut self, p: u64) {
        self.period = Some(p);
    }
}

fn marg(s: &RawSample) -> Marg {
    match s.measurement() {
        Ok(Measurement::Marg(m)) => m,
        other => panic!("{other:?}"),
    }
}

fn hid_options() -> MargOptions {
    toml::from_str(
        r#"
transport = "hid"
units = { gyro = "mdeg/s", accel = "mg", mag = "mG" }
watchdog_ms = 100
reconnect_backoff_ms = 1
max_reconnect_backoff_ms = 4
[hid]
vid = 0x1209
pid = 0x4d41
report_id = 1
time = { offset = 1, type = "u16" }
gyro = { offset = 3, type = "i16", scale = 70.0 }
accel = { offset = 9, type = "i16", scale = 0.061 }
mag = { offset = 15, type = "i16", scale = 0.14 }
"#,
    )
    .unwrap()
}

/// A report at device time `t_us` (16-bit counter).
fn report(t_us: u16) -> Vec<u8> {
    let mut r = vec![1u8];
    r.extend_from_slice(&t_us.to_le_bytes());
    for v in [100i16, -200, 300, 0, 0, 16384, 2000, -1000, -4000] {
        r.extend_from_slice(&v.to_le_bytes());
    }
    r
}

fn port(reads: impl IntoIterator<Item = Read>) -> Result<FakePort, OpenError> {
    Ok(FakePort {
        reads: reads.into_iter().collect(),
    })
}

#[test]
fn an_unplugged_hid_device_is_waited_for_and_reopened() {
    let opts = hid_options();
    assert!(opts.problems().is_empty(), "{:?}", opts.problems());
    let shutdown = Shutdown::manual();
    let reports = |from: u16| (0..5).map(move |i| Read::Data(report(from + 1000 * i)));
    let opens = Arc::new(Mutex::new(0));
    let opener = FakeOpener {
        script: VecDeque::from([
            // Streams, then is unplugged (hidraw reports POLLHUP).
            port(reports(0).chain([Read::Fail(io::ErrorKind::BrokenPipe)])),
            // Absent for three attempts.
            Err(absent()),
            Err(absent()),
            Err(absent()),
            // Back (its counter restarted), streams, is unplugged again.
            port(reports(50).chain([Read::Fail(io::ErrorKind::BrokenPipe)])),
        ]),
        opens: opens.clone(),
        shutdown: shutdown.clone(),
    };
    let mut d = Driver::new(&opts, opener, VecSink::default(), Some(1000.0), &shutdown);
    d.run(None);
    let c = d.counters();
    assert_eq!(c.published, 10);
    assert_eq!(c.reconnects, 2);
    // Three absent, plus the last one that ended the test.
    assert_eq!(c.failed_opens, 4);
    assert_eq!(*opens.lock().unwrap(), 6);
    let got = &d.sink().got;
    // Values through the layout: 100 × 70 mdeg/s = 7 deg/s, etc.
    let m = marg(&got[0].1);
    let d2r = std::f64::consts::PI / 180.0;
    assert!((m.gyro_rad_s[0] - 7.0 * d2r).abs() < 1e-9, "{m:?}");
    assert!((m.accel_m_s2[2] - 16384.0 * 0.061e-3 * 9.80665).abs() < 1e-9);
    assert!((m.mag_ut[0] - 28.0).abs() < 1e-9 && (m.mag_ut[2] + 56.0).abs() < 1e-9);
    assert_eq!(m.valid, Marg::GYRO | Marg::ACCEL | Marg::MAG);
    // Device times restart with the second connection: the mapping was
    // started again, not confused.
    assert_eq!(
        got[4].1.device_status & trackbus_marg::condition::status::CLOCK_RESET,
        0
    );
    assert_eq!(got[1].0.t_device_nanos - got[0].0.t_device_nanos, 1_000_000);
    assert_eq!(got[5].0.t_device_nanos, 50_000);
    for (s, _) in got {
        assert!(s.t_sample_nanos <= s.t_read_nanos);
        assert_eq!(s.transit_nanos, 0); // HID: no serial transmission
    }
}

#[test]
fn a_refusing_device_is_retried_until_it_opens() {
    let mut opts = MargOptions::serial("/dev/fake");
    opts.reconnect_backoff_ms = 1;
    opts.max_reconnect_backoff_ms = 2;
    let shutdown = Shutdown::manual();
    let busy = || {
        Err(OpenError::Busy {
            device: "serial port /dev/fake".into(),
            hint: "fuser".into(),
        })
    };
    let line = b"MARG,1000,0.1,0.2,0.3,0,0,9.81,20,0,-40\n".to_vec();
    let opener = FakeOpener {
        script: VecDeque::from([
            busy(),
            busy(),
            port([
                Read::Data(line.clone()),
                Read::Data(line.clone()),
                Read::Fail(io::ErrorKind::UnexpectedEof),
            ]),
        ]),
        opens: Arc::default(),
        shutdown: shutdown.clone(),
    };
    let mut d = Driver::new(&opts, opener, VecSink::default(), None, &shutdown);
    d.run(None);
    assert_eq!(d.counters().published, 2);
    assert_eq!(d.counters().failed_opens, 3);
    assert_eq!(d.counters().reconnects, 1);
}

#[test]
fn a_silent_device_trips_the_watchdog_and_is_reopened() {
    let mut opts = MargOptions::serial("/dev/fake");
    opts.watchdog_ms = 60;
    opts.reconnect_backoff_ms = 1;
    opts.max_reconnect_backoff_ms = 2;
    let shutdown = Shutdown::manual();
    let line = |t: u32| format!("MARG,{t},0.1,0.2,0.3,0,0,9.81,20,0,-40\n").into_bytes();
    let quiet = || (0..200).map(|_| Read::Quiet);
    let opener = FakeOpener {
        script: VecDeque::from([
            port(
                [Read::Data(line(0)), Read::Data(line(1000))]
                    .into_iter()
                    .chain(quiet()),
            ),
            // Bytes arrive, but nothing parses (wrong baud): also reopened.
            port((0..200).map(|_| Read::Data(vec![0xF0, 0x0F, b'\n']))),
            port([Read::Data(line(5000))].into_iter().chain(quiet())),
        ]),
        opens: Arc::default(),
        shutdown: shutdown.clone(),
    };
    let mut d = Driver::new(&opts, opener, VecSink::default(), None, &shutdown);
    d.run(None);
    let c = d.counters();
    assert_eq!(c.published, 3);
    assert_eq!(c.reconnects, 3);
    assert!(d.parse_counters().malformed + d.parse_counters().ignored > 0);
}

#[test]
fn a_stop_request_ends_the_wait_for_an_absent_device() {
    let mut opts = MargOptions::serial("/dev/fake");
    opts.reconnect_backoff_ms = 20;
    opts.max_reconnect_backoff_ms = 1000;
    let shutdown = Shutdown::manual();
    let opener = FakeOpener {
        script: (0..1000).map(|_| Err(absent())).collect(),
        opens: Arc::default(),
        shutdown: Shutdown::manual(),
    };
    let stopper = shutdown.clone();
    let t = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        stopper.trigger();
    });
    let started = std::time::Instant::now();
    let mut d = Driver::new(&opts, opener, VecSink::default(), None, &shutdown);
    d.run(None);
    t.join().unwrap();
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(d.counters().failed_opens >= 2);
    assert_eq!(d.counters().published, 0);
}
