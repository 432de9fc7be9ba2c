//! `trackbus-blob` as a process on a bus of its own, with the simulated
//! camera: its `blobs` samples against the ground truth it publishes.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use trackbus_schema::{Blobs, BusName, Measurement, Name, RawHeader, RawSample};

const BIN: &str = env!("CARGO_BIN_EXE_trackbus-blob");

struct Driver {
    child: Child,
    log: Arc<Mutex<String>>,
}

impl Driver {
    fn spawn(args: &[&str]) -> Driver {
        let mut child = Command::new(BIN)
            .args(args)
            .env("TRACKBUS_LOG", "info")
            .env_remove("TRACKBUS_BUS")
            .env_remove("TRACKBUS_LOG_FORMAT")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn trackbus-blob");
        let log = Arc::new(Mutex::new(String::new()));
        for pipe in [
            child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
            child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let log = log.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines() {
                    let Ok(line) = line else { break };
                    let mut l = log.lock().unwrap();
                    l.push_str(&line);
                    l.push('\n');
                }
            });
        }
        Driver { child, log }
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    fn stop(&mut self) -> Option<std::process::ExitStatus> {
        // SAFETY: signalling our own child.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

struct Dir(PathBuf);
impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

type Sub = Subscriber<ipc::Service, RawSample, RawHeader>;

fn blobs(s: &RawSample) -> Blobs {
    match s.measurement() {
        Ok(Measurement::Blobs(b)) => b,
        other => panic!("not blobs: {other:?}"),
    }
}

/// The simulated camera's samples match the truth projections it
/// publishes, LED identities never swap, and frames with an occluded LED
/// are counted, not published. Measured here: rms ~0.01-0.02 px, worst
/// ~0.03-0.05 px over ~300 frames (moving hand, default noise and glare).
#[test]
fn simulated_camera_publishes_blobs_matching_the_truth() {
    let bus_name = format!("bl-sim-{}", std::process::id());
    let bus = BusName::new(&bus_name).unwrap();
    let _cleanup = trackbus_support::shutdown::BusCleanup(bus.iceoryx_config());
    let dir = Dir(std::env::temp_dir().join(format!("blob-test-{bus_name}")));
    let _ = std::fs::remove_dir_all(&dir.0);
    std::fs::create_dir_all(&dir.0).unwrap();
    let lab = dir.0.join("lab.toml");
    std::fs::write(
        &lab,
        "[devices.cam]\ndriver = \"blob\"\nrate_hz = 60\n[devices.cam.blob]\nsource = \"sim\"\n[devices.cam.blob.sim]\nseed = 11\nocclude_every_s = 2.0\nocclude_for_s = 0.25\nocclude_led = 1\n",
    )
    .unwrap();

    // The raw service, made here as the fusion service would.
    let node = NodeBuilder::new()
        .config(&bus.iceoryx_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let raw = bus.raw_service().unwrap();
    let service = node
        .service_builder(&raw)
        .publish_subscribe::<RawSample>()
        .user_header::<RawHeader>()
        .max_publishers(4)
        .subscriber_max_buffer_size(4096)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .unwrap();
    let _event = node.service_builder(&raw).event().open_or_create().unwrap();
    let raw_sub = service
        .subscriber_builder()
        .buffer_size(4096)
        .create()
        .unwrap();

    let mut driver = Driver::spawn(&[
        "--config",
        lab.to_str().unwrap(),
        "--device-id",
        "cam",
        "--bus",
        &bus_name,
    ]);
    let truth_name = bus.truth_service(&Name::new("cam").unwrap()).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let truth_sub: Sub = loop {
        if let Ok(s) = node
            .service_builder(&truth_name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .open()
        {
            break s.subscriber_builder().buffer_size(1024).create().unwrap();
        }
        assert!(
            Instant::now() < deadline,
            "no truth service:\n{}",
            driver.log()
        );
        std::thread::sleep(Duration::from_millis(10));
    };

    let mut got: Vec<(RawHeader, RawSample)> = Vec::new();
    let mut truth: HashMap<u64, Blobs> = HashMap::new();
    while got.len() < 300 {
        while let Some(s) = raw_sub.receive().unwrap() {
            got.push((*s.user_header(), *s.payload()));
        }
        while let Some(s) = truth_sub.receive().unwrap() {
            if s.payload().sensor == 1 {
                truth.insert(s.user_header().t_sample_nanos, blobs(s.payload()));
            }
        }
        assert!(
            Instant::now() < deadline,
            "{} samples in 30 s:\n{}",
            got.len(),
            driver.log()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // Let the summary line of the occluded frames come.
    std::thread::sleep(Duration::from_millis(1200));
    while let Some(s) = truth_sub.receive().unwrap() {
        if s.payload().sensor == 1 {
            truth.insert(s.user_header().t_sample_nanos, blobs(s.payload()));
        }
    }

    let mut map: Option<[usize; 2]> = None;
    let (mut worst, mut sum2, mut n) = (0.0f64, 0.0, 0);
    let mut last_seq = None;
    let mut matched = 0;
    for (h, s) in &got {
        assert_eq!(h.device.as_str(), "cam");
        assert!(h.t_sample_nanos <= h.t_read_nanos && h.t_read_nanos <= h.t_publish_nanos);
        if let Some(l) = last_seq {
            assert!(h.seq > l, "sequence went back");
        }
        last_seq = Some(h.seq);
        let b = blobs(s);
        assert_eq!((b.image_w_px, b.image_h_px, b.count), (320, 240, 2));
        let Some(t) = truth.get(&h.t_sample_nanos) else {
            continue;
        };
        matched += 1;
        // Never published with an LED hidden.
        assert!(
            t.blobs[0].intensity == 1.0 && t.blobs[1].intensity == 1.0,
            "seq {} published with a hidden LED",
            h.seq
        );
        let d = |i: usize, j: usize| {
            ((b.blobs[i].u_px - t.blobs[j].u_px).powi(2)
                + (b.blobs[i].v_px - t.blobs[j].v_px).powi(2))
            .sqrt() as f64
        };
        let m = if d(0, 0) + d(1, 1) <= d(0, 1) + d(1, 0) {
            [0, 1]
        } else {
            [1, 0]
        };
        match map {
            None => map = Some(m),
            Some(want) => assert_eq!(m, want, "LED identities swapped at seq {}", h.seq),
        }
        for (i, &mi) in m.iter().enumerate() {
            let e = d(i, mi);
            worst = worst.max(e);
            sum2 += e * e;
            n += 1;
        }
    }
    assert!(matched >= 250, "only {matched} samples had truth");
    let rms = (sum2 / n as f64).sqrt();
    eprintln!("{matched} frames: centroid error rms {rms:.4} px, worst {worst:.4} px");
    assert!(worst < 0.1, "worst centroid error {worst} px (rms {rms})");
    // LED 0 is the one leftmost at the start (smaller u).
    let first = blobs(&got[0].1);
    assert!(first.blobs[0].u_px < first.blobs[1].u_px);

    // Occluded frames: truth says hidden, no sample has their seq, and the
    // summary counts them.
    // (Truth is matched by the frame's sample time: a refused frame uses
    // no sequence number.)
    let published: std::collections::HashSet<u64> =
        got.iter().map(|(h, _)| h.t_sample_nanos).collect();
    let last = got.last().unwrap().0.t_sample_nanos;
    let hidden: Vec<u64> = truth
        .iter()
        .filter(|(s, t)| **s <= last && t.blobs[1].intensity == 0.0)
        .map(|(s, _)| *s)
        .collect();
    assert!(hidden.len() >= 10, "{} occluded frames", hidden.len());
    assert!(hidden.iter().all(|s| !published.contains(s)));
    assert!(
        got.iter().any(|(_, s)| s.device_status > 0),
        "no sample says frames were refused before it"
    );
    let log = driver.log();
    assert!(
        log.lines()
            .any(|l| l.contains("summary") && l.contains("too_few=") && !l.contains("too_few=0")),
        "{log}"
    );
    let status = driver.stop().expect("stops on SIGTERM");
    assert!(status.success(), "{status:?}\n{}", driver.log());
}

#[test]
fn bad_options_are_clear_errors() {
    let dir = Dir(std::env::temp_dir().join(format!("blob-test-opts-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&dir.0);
    std::fs::create_dir_all(&dir.0).unwrap();
    let lab = dir.0.join("lab.toml");
    for (text, needle) in [
        (
            "[devices.cam]\ndriver = \"blob\"\n[devices.cam.blob]\nleds = 7\n",
            "leds = 7",
        ),
        (
            "[devices.cam]\ndriver = \"blob\"\n[devices.cam.blob]\nsource = \"files\"\n[devices.cam.blob.files]\npath = \"nowhere\"\n",
            "nowhere",
        ),
        (
            "[devices.cam]\ndriver = \"blob\"\n[devices.cam.blob]\ncolour = 3\n",
            "colour",
        ),
    ] {
        std::fs::write(&lab, text).unwrap();
        let out = Command::new(BIN)
            .args([
                "--config",
                lab.to_str().unwrap(),
                "--device-id",
                "cam",
                "--bus",
                "bl-none",
            ])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{needle}: {err}");
    }
    let out = Command::new(BIN).arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for s in [
        "--device-id",
        "--config",
        "--check",
        "V4L2",
        "PGM/PNG",
        "docs/blob.md",
    ] {
        assert!(help.contains(s), "{s} not in --help:\n{help}");
    }
    std::fs::write(&lab, "[devices.cam]\ndriver = \"blob\"\n").unwrap();
    let out = Command::new(BIN)
        .args([
            "--config",
            lab.to_str().unwrap(),
            "--device-id",
            "cam",
            "--check",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("source sim at 60 Hz: 2 LEDs"));
}
