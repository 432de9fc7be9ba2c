//! Issue 10, record and replay: `trackbus record` and `trackbus replay`
//! against live buses (the real binaries), the files checked with an
//! independent MCAP reader (the Python `mcap` package and `jsonschema`, in
//! target/py-venv: tests/setup.d/python.sh installs them), replay through
//! the fusion service compared with the recorded poses, a recorder killed
//! with `kill -9`, and the recordings committed in tests/data/record
//! replayed as regression tests.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use trackbus_record::Recording;
use trackbus_schema::{Measurement, PoseState, RawSample};
use trackbus_support::lab::{DEMO_LAB, DEMO_REGISTRATION};
use trackbus_tests::{Proc, TestBus, bin, wait_for};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

/// Runs the independent reader on `file`; its JSON report.
fn python_check(file: &Path) -> serde_json::Value {
    let python = root().join("target/py-venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run tests/setup.d/python.sh (tests/run.sh does)",
        python.display()
    );
    let out = Command::new(&python)
        .arg(root().join("tests/scripts/check_mcap.py"))
        .arg(file)
        .output()
        .expect("run the Python MCAP reader");
    assert!(
        out.status.success(),
        "the Python MCAP reader failed on {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        report["validated"], true,
        "jsonschema is not installed in the venv: run tests/setup.d/python.sh"
    );
    report
}

/// Every channel the independent reader saw: messages valid against their
/// schema, schema and encoding as documented; returns topic → count.
fn check_channels(report: &serde_json::Value) -> HashMap<String, u64> {
    let mut counts = HashMap::new();
    for (topic, c) in report["channels"].as_object().unwrap() {
        assert_eq!(c["message_encoding"], "json", "{topic}");
        assert_eq!(c["schema_encoding"], "jsonschema", "{topic}");
        let schema = c["schema"].as_str().unwrap();
        let want = match topic.split('/').nth(1).unwrap() {
            "raw" | "truth" => "trackbus.RawSample",
            "pose" => "trackbus.Pose",
            "status" => "trackbus.BusStatus",
            "frames" => "trackbus.FrameReport",
            other => panic!("unexpected channel kind {other}"),
        };
        assert_eq!(schema, want, "{topic}");
        assert_eq!(
            c["invalid"], 0,
            "{topic}: messages not valid against the schema: {}",
            c["first_error"]
        );
        counts.insert(topic.clone(), c["messages"].as_u64().unwrap());
    }
    counts
}

/// The demo lab and its registration in the test directory.
fn demo_lab(bus: &TestBus) -> PathBuf {
    bus.write("registration.toml", DEMO_REGISTRATION);
    bus.write("lab.toml", DEMO_LAB)
}

fn start_lab(bus: &TestBus, lab: &Path, devices: &[&str]) -> Vec<Proc> {
    let mut procs = vec![bus.fusion(lab)];
    for d in devices {
        procs.push(bus.sim(lab, d));
    }
    procs
}

fn record(bus: &TestBus, out: &Path, lab: &Path, extra: &[&str]) -> Proc {
    let mut args = vec![
        "record",
        out.to_str().unwrap(),
        "--bus",
        &bus.name,
        "--config",
        lab.to_str().unwrap(),
        "--overwrite",
        "--json",
    ];
    args.extend_from_slice(extra);
    bus.spawn("trackbus", &args)
}

/// Waits for a process to finish by itself; its stdout parsed as JSON.
fn finish_json(p: &mut Proc, what: &str) -> serde_json::Value {
    let (status, in_time) = p.wait(Duration::from_secs(120));
    assert!(in_time, "{what} did not finish:\n{}", p.stderr());
    assert!(
        status.is_some_and(|s| s.success()),
        "{what} failed: {status:?}\n{}",
        p.stderr()
    );
    serde_json::from_str(&p.stdout())
        .unwrap_or_else(|e| panic!("{what} printed no JSON ({e}): {}", p.stdout()))
}

fn iso(pos: [f64; 3], wxyz: [f64; 4]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Vector3::from(pos).into(),
        UnitQuaternion::new_normalize(nalgebra::Quaternion::new(
            wxyz[0], wxyz[1], wxyz[2], wxyz[3],
        )),
    )
}

fn truth_iso(s: &RawSample) -> Isometry3<f64> {
    match s.measurement() {
        Ok(Measurement::Pose(p)) => iso(p.pos_m, p.wxyz),
        other => panic!("truth is not a pose: {other:?}"),
    }
}

/// Record the demo lab; replay the recording onto a second bus with the
/// same lab and registration and record that; the fusion service there
/// computes the same poses from the same samples.
#[test]
fn issue10_record_replay_fusion_gives_the_same_poses() {
    let a = TestBus::new("rec-equiv-a");
    let b = TestBus::new("rec-equiv-b");
    let lab_a = demo_lab(&a);
    let lab_b = demo_lab(&b);
    let file_a = a.dir.join("a.mcap");
    let file_b = b.dir.join("b.mcap");
    {
        let _lab = start_lab(
            &a,
            &lab_a,
            &["head-tracker", "wand-tracker", "prop-tracker"],
        );
        // Wait until every target streams, then record 3 s.
        let client = a.client();
        for t in ["head", "wand", "prop"] {
            let mut r = wait_for(Duration::from_secs(30), "the target", || {
                client.target(t).ok()
            });
            wait_for(Duration::from_secs(30), "a fresh pose", || {
                r.latest().filter(|p| p.state() == PoseState::Ok)
            });
        }
        let summary = finish_json(
            &mut record(&a, &file_a, &lab_a, &["--duration", "3s"]),
            "trackbus record",
        );
        assert!(summary["messages"].as_u64().unwrap() > 1000, "{summary}");
    }
    let rec_a = Recording::load(&file_a).unwrap();
    assert!(!rec_a.truncated);
    assert_eq!(rec_a.lab_toml.as_deref(), Some(DEMO_LAB));
    assert_eq!(rec_a.registration_toml(), Some(DEMO_REGISTRATION));
    assert!(rec_a.summary.is_some(), "a clean stop writes the summary");

    // The independent reader agrees with the Rust reader, channel by channel.
    let report = python_check(&file_a);
    assert_eq!(report["complete"], true, "{report}");
    assert!(report["error"].is_null(), "{report}");
    let counts = check_channels(&report);
    for topic in [
        "/raw/head-tracker",
        "/raw/wand-tracker",
        "/raw/prop-tracker",
        "/truth/head-tracker",
        "/pose/head",
        "/pose/wand",
        "/pose/prop",
        "/status",
    ] {
        let rust = rec_a
            .messages
            .iter()
            .filter(|m| m.channel.topic == topic)
            .count() as u64;
        assert!(rust > 0, "no {topic}");
        assert_eq!(counts.get(topic), Some(&rust), "{topic}");
        assert_eq!(report["statistics_counts"][topic], rust, "{topic}");
    }
    assert_eq!(report["attachments"]["lab.toml"], DEMO_LAB);
    assert_eq!(
        report["attachments"]["registration.toml"],
        DEMO_REGISTRATION
    );
    assert_eq!(report["metadata"]["trackbus.recording"]["bus"], a.name);

    // Replay onto bus b, recording what its fusion service makes of it.
    {
        let _fusion = start_lab(&b, &lab_b, &[]);
        let mut recorder = record(&b, &file_b, &lab_b, &[]);
        wait_for(Duration::from_secs(30), "the recorder to start", || {
            recorder.stderr().contains("recording bus").then_some(())
        });
        let mut replay = b.spawn(
            "trackbus",
            &[
                "replay",
                file_a.to_str().unwrap(),
                "--bus",
                &b.name,
                "--json",
            ],
        );
        let replayed = finish_json(&mut replay, "trackbus replay");
        let raw_a = rec_a.raw().count() as u64;
        assert_eq!(replayed["published"], raw_a, "{replayed}");
        // A fresh fusion service: the recorded sessions are kept.
        for d in replayed["devices"].as_array().unwrap() {
            for s in d["sessions"].as_array().unwrap() {
                assert_eq!(s["recorded"], s["replayed"], "{d}");
            }
        }
        std::thread::sleep(Duration::from_millis(500));
        recorder.signal(libc::SIGTERM);
        finish_json(&mut recorder, "trackbus record of the replay");
    }
    let rec_b = Recording::load(&file_b).unwrap();

    // Pair the poses by the sample they came from.
    let key = |h: &trackbus_schema::PoseHeader, p: &trackbus_schema::Pose| {
        let s = h.used_sources()[0];
        (p.target, s.device, s.session, s.seq)
    };
    let recorded_raw: std::collections::HashSet<_> = rec_a
        .raw()
        .map(|(h, _)| (h.device, h.session, h.seq))
        .collect();
    let replayed: HashMap<_, _> = rec_b
        .poses()
        .filter(|(h, p)| p.state() == PoseState::Ok && h.source_count > 0)
        .map(|(h, p)| (key(h, p), *p))
        .collect();
    // A target that went stale restarts its velocity smoothing: when it
    // did depends on arrival times on a busy machine, not on the samples.
    // Velocities are compared where neither run had a stale pose of the
    // target in the 50 samples before.
    let mut unsettled: HashMap<_, Vec<u64>> = HashMap::new();
    for (h, p) in rec_a.poses().chain(rec_b.poses()) {
        if p.state() != PoseState::Ok && h.source_count > 0 {
            let s = h.used_sources()[0];
            unsettled
                .entry((p.target, s.device, s.session))
                .or_default()
                .push(s.seq);
        }
    }
    let settled = |t, d, s, q: u64| {
        unsettled
            .get(&(t, d, s))
            .is_none_or(|v| !v.iter().any(|&x| x < q && q - x <= 50))
    };
    let mut velocities = 0;
    let mut compared = 0;
    let mut candidates = 0;
    let mut per_target: HashMap<_, usize> = HashMap::new();
    let (mut worst_pos, mut worst_rot, mut worst_vel) = (0.0f64, 0.0f64, 0.0f64);
    for (h, p) in rec_a.poses() {
        if p.state() != PoseState::Ok || h.source_count == 0 {
            continue;
        }
        let (t, d, s, q) = key(h, p);
        if !recorded_raw.contains(&(d, s, q)) {
            continue; // its sample came before the recorder started
        }
        candidates += 1;
        let Some(r) = replayed.get(&(t, d, s, q)) else {
            continue;
        };
        compared += 1;
        let n = per_target.entry(t).or_default();
        *n += 1;
        let (pa, pb) = (iso(p.pos_m, p.wxyz), iso(r.pos_m, r.wxyz));
        worst_pos = worst_pos.max((pa.translation.vector - pb.translation.vector).norm());
        worst_rot = worst_rot.max(pa.rotation.angle_to(&pb.rotation));
        // Velocities need the previous sample too: from the third pose of
        // each target on, with the smoothing settled after 50.
        if *n > 50 && settled(t, d, s, q) {
            velocities += 1;
            let dv = (Vector3::from(p.lin_vel_m_s) - Vector3::from(r.lin_vel_m_s)).norm();
            worst_vel = worst_vel.max(dv);
        }
    }
    assert!(candidates > 1000, "only {candidates} recorded poses");
    assert!(
        compared * 100 >= candidates * 95,
        "only {compared} of {candidates} recorded poses were reproduced"
    );
    assert!(worst_pos < 1e-9, "positions differ by {worst_pos} m");
    assert!(worst_rot < 1e-9, "orientations differ by {worst_rot} rad");
    assert!(
        velocities * 2 > compared,
        "only {velocities} of {compared} velocities compared"
    );
    assert!(worst_vel < 1e-6, "velocities differ by {worst_vel} m/s");
    a.assert_clean();
    b.assert_clean();
}

/// A recorder killed with `kill -9` leaves a file both readers read up to
/// its last chunk.
#[test]
fn issue10_a_killed_recorder_leaves_a_readable_file() {
    let bus = TestBus::new("rec-kill9");
    let lab = demo_lab(&bus);
    let file = bus.dir.join("killed.mcap");
    {
        let _lab = start_lab(&bus, &lab, &["head-tracker", "wand-tracker"]);
        let mut recorder = record(&bus, &file, &lab, &[]);
        // Two chunks on disk (one a second).
        wait_for(Duration::from_secs(60), "two chunks of raw samples", || {
            let n = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
            assert!(
                recorder.running(),
                "the recorder stopped: {}",
                recorder.stderr()
            );
            (n > 40_000).then_some(())
        });
        std::thread::sleep(Duration::from_millis(700));
        recorder.kill9();
    }
    let rec = Recording::load(&file).unwrap();
    assert!(rec.summary.is_none(), "a killed recorder wrote no summary");
    assert!(rec.raw().count() > 100, "{} raw samples", rec.raw().count());
    assert_eq!(rec.lab_toml.as_deref(), Some(DEMO_LAB));
    // Sequence numbers within what was read are in order per device.
    let mut last: HashMap<_, u64> = HashMap::new();
    for (h, _) in rec.raw() {
        if let Some(l) = last.insert((h.device, h.session), h.seq) {
            assert!(h.seq > l);
        }
    }

    let report = python_check(&file);
    assert_eq!(report["complete"], false, "no summary after kill -9");
    let counts = check_channels(&report);
    let raw_py: u64 = counts
        .iter()
        .filter(|(t, _)| t.starts_with("/raw/"))
        .map(|(_, n)| n)
        .sum();
    assert_eq!(raw_py, rec.raw().count() as u64, "{report}");
    assert_eq!(report["attachments"]["lab.toml"], DEMO_LAB);
    bus.assert_clean();
}

/// The committed recordings of the simulated lab: each replays through a
/// fusion service built from the lab and registration it carries, and the
/// poses match the recorded truth and the recorded poses; the stages of
/// each replayed pose are in order and keep the recorded driver latency.
#[test]
fn issue10_committed_recordings_replay_to_the_recorded_truth() {
    let dir = root().join("tests/data/record");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 2, "no recordings in {}", dir.display());
    for file in files {
        replay_regression(&file);
    }
}

fn replay_regression(file: &Path) {
    let name = file.file_stem().unwrap().to_string_lossy().into_owned();
    let rec = Recording::load(file).unwrap();
    let report = python_check(file);
    assert_eq!(report["complete"], true, "{name}");
    check_channels(&report);

    let bus = TestBus::new(&format!("rec-{}", &name[..name.len().min(12)]));
    let lab = bus.write("lab.toml", rec.lab_toml.as_deref().unwrap());
    bus.write("registration.toml", rec.registration_toml().unwrap());
    let out = bus.dir.join("replayed.mcap");
    let (replayed, status) = {
        let _fusion = start_lab(&bus, &lab, &[]);
        let mut recorder = record(&bus, &out, &lab, &[]);
        wait_for(Duration::from_secs(30), "the recorder to start", || {
            recorder.stderr().contains("recording bus").then_some(())
        });
        let mut replay = bus.spawn(
            "trackbus",
            &[
                "replay",
                file.to_str().unwrap(),
                "--bus",
                &bus.name,
                "--json",
                "--no-truth",
            ],
        );
        let replayed = finish_json(&mut replay, "trackbus replay");
        std::thread::sleep(Duration::from_millis(500));
        let status = bus
            .client()
            .status()
            .unwrap()
            .latest(Duration::from_secs(5));
        recorder.signal(libc::SIGTERM);
        finish_json(&mut recorder, "trackbus record of the replay");
        (replayed, status.expect("a bus status"))
    };
    // Replayed (device, session, seq) → recorded (session, seq).
    let mut sessions: HashMap<(String, u64), (u64, u64)> = HashMap::new();
    for d in replayed["devices"].as_array().unwrap() {
        for s in d["sessions"].as_array().unwrap() {
            sessions.insert(
                (
                    d["device"].as_str().unwrap().to_owned(),
                    s["replayed"].as_u64().unwrap(),
                ),
                (
                    s["recorded"].as_u64().unwrap(),
                    s["seq_offset"].as_u64().unwrap(),
                ),
            );
        }
    }
    let truth: HashMap<_, _> = rec
        .truth()
        .map(|(h, s)| ((h.device, h.session, h.seq), truth_iso(s)))
        .collect();
    let raw: HashMap<_, _> = rec
        .raw()
        .map(|(h, _)| ((h.device, h.session, h.seq), *h))
        .collect();
    let recorded_poses: HashMap<_, _> = rec
        .poses()
        .filter(|(h, p)| p.state() == PoseState::Ok && h.source_count > 0)
        .map(|(h, p)| {
            let s = h.used_sources()[0];
            ((p.target, s.device, s.session, s.seq), iso(p.pos_m, p.wxyz))
        })
        .collect();
    let back = Recording::load(&out).unwrap();
    let mut errors: Vec<f64> = Vec::new();
    let mut rot_errors: Vec<f64> = Vec::new();
    let mut same_as_recorded = 0;
    let mut worst_vs_recorded = 0.0f64;
    for (h, p) in back.poses() {
        if p.state() != PoseState::Ok || h.source_count == 0 {
            continue;
        }
        let s = h.used_sources()[0];
        let (session, offset) = sessions[&(s.device.to_string(), s.session)];
        let k = (s.device, session, s.seq + offset);
        // Stages in order; the driver's own latency kept exactly.
        assert!(
            h.t_sample_nanos <= h.t_read_nanos
                && h.t_read_nanos <= h.t_publish_nanos
                && h.t_publish_nanos <= h.t_fusion_in_nanos
                && h.t_fusion_in_nanos <= h.t_fusion_out_nanos,
            "{name}: stages out of order: {h:?}"
        );
        assert!(
            h.t_fusion_out_nanos - h.t_sample_nanos < 1_000_000_000,
            "{name}: a pose a second old: {h:?}"
        );
        let r = raw[&k];
        assert_eq!(
            h.t_read_nanos - h.t_sample_nanos,
            r.t_read_nanos - r.t_sample_nanos,
            "{name}: the sample → read interval changed"
        );
        let pose = iso(p.pos_m, p.wxyz);
        if let Some(t) = truth.get(&k) {
            errors.push((pose.translation.vector - t.translation.vector).norm());
            rot_errors.push(pose.rotation.angle_to(&t.rotation));
        }
        if let Some(rp) = recorded_poses.get(&(p.target, k.0, k.1, k.2)) {
            same_as_recorded += 1;
            worst_vs_recorded =
                worst_vs_recorded.max((pose.translation.vector - rp.translation.vector).norm());
        }
    }
    assert!(
        errors.len() > 100,
        "{name}: only {} poses with truth",
        errors.len()
    );
    errors.sort_by(f64::total_cmp);
    rot_errors.sort_by(f64::total_cmp);
    let p95 = errors[errors.len() * 95 / 100];
    let rot_p95 = rot_errors[rot_errors.len() * 95 / 100];
    // The labs' sensor noise is 0.3–1 mm and 0.05–0.1°; quantisation 0.5 mm.
    assert!(p95 < 0.004, "{name}: p95 position error {p95} m");
    assert!(
        rot_p95 < 0.01,
        "{name}: p95 orientation error {rot_p95} rad"
    );
    assert!(same_as_recorded > 100, "{name}: {same_as_recorded}");
    assert!(
        worst_vs_recorded < 1e-9,
        "{name}: {worst_vs_recorded} m from the recorded poses"
    );
    // The fusion service refused as many samples as the recording has bad
    // ones (NaN, non-unit quaternions).
    let bad = rec
        .raw()
        .filter(|(_, s)| match s.measurement() {
            Ok(Measurement::Pose(p)) => {
                p.pos_m.iter().chain(&p.wxyz).any(|v| !v.is_finite())
                    || (p.wxyz.iter().map(|v| v * v).sum::<f64>().sqrt() - 1.0).abs() > 1e-3
            }
            _ => false,
        })
        .count() as u64;
    let rejected: u64 = status.devices().iter().map(|d| d.rejected).sum();
    assert_eq!(rejected, bad, "{name}: rejected samples");
    bus.assert_clean();
}

/// Replay refuses a device a live driver publishes, and says how to go on.
#[test]
fn issue10_replay_refuses_a_device_a_live_driver_owns() {
    let bus = TestBus::new("rec-refuse");
    let file = root().join("tests/data/record/sim-two-trackers.mcap");
    let rec = Recording::load(&file).unwrap();
    let lab = bus.write("lab.toml", rec.lab_toml.as_deref().unwrap());
    bus.write("registration.toml", rec.registration_toml().unwrap());
    let device = rec.raw().next().unwrap().0.device.to_string();
    {
        let _lab = start_lab(&bus, &lab, &[&device]);
        let client = bus.client();
        wait_for(Duration::from_secs(30), "the driver", || {
            client
                .status()
                .ok()?
                .latest(Duration::from_millis(500))
                .and_then(|s| {
                    s.devices()
                        .iter()
                        .any(|d| d.device.as_str() == device && d.driver_pid > 0)
                        .then_some(())
                })
        });
        let out = Command::new(bin("trackbus"))
            .args(["replay", file.to_str().unwrap(), "--bus", &bus.name])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("a live driver already publishes") && err.contains(&device),
            "{err}"
        );
        assert!(err.contains("--force"), "{err}");
        // --force goes ahead (a short stretch).
        let out = Command::new(bin("trackbus"))
            .args([
                "replay",
                file.to_str().unwrap(),
                "--bus",
                &bus.name,
                "--force",
                "--until",
                "300ms",
                "--json",
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert!(summary["published"].as_u64().unwrap() > 0, "{summary}");
    }
    bus.assert_clean();
}
