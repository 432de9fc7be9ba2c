//! Issue 10, `trackbus replay`'s options against a live fusion service (the
//! real binaries), on the recordings committed in tests/data/record:
//! `--loop` (every pass a new driver session the fusion service accepts,
//! no false loss), `--speed X` (stamps spaced by the recorded spacing / X),
//! `--asap` and `--from`/`--until` (exactly the samples of that window).
//! What reached the bus is read back with `trackbus record`; nothing here
//! asserts on wall-clock timing except that `--asap` is not slower than the
//! recording itself.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Duration;

use trackbus_record::Recording;
use trackbus_schema::{DeviceStatus, PoseState, RawHeader};
use trackbus_tests::{Proc, TestBus, wait_for};

fn recording(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/record")
        .join(name)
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

/// A bus with a fusion service built from the recording's own lab and
/// registration, and a recorder on it.
struct Replayed {
    bus: TestBus,
    fusion: Proc,
    recorder: Proc,
    out: PathBuf,
}

fn setup(test: &str, rec: &Recording) -> Replayed {
    let bus = TestBus::new(test);
    let lab = bus.write("lab.toml", rec.lab_toml.as_deref().unwrap());
    bus.write("registration.toml", rec.registration_toml().unwrap());
    let out = bus.dir.join("replayed.mcap");
    let fusion = bus.fusion(&lab);
    let recorder = bus.spawn(
        "trackbus",
        &[
            "record",
            out.to_str().unwrap(),
            "--bus",
            &bus.name,
            "--config",
            lab.to_str().unwrap(),
            "--overwrite",
            "--json",
        ],
    );
    wait_for(Duration::from_secs(30), "the recorder to start", || {
        recorder.stderr().contains("recording bus").then_some(())
    });
    Replayed {
        bus,
        fusion,
        recorder,
        out,
    }
}

impl Replayed {
    fn replay(&self, file: &Path, extra: &[&str]) -> Proc {
        let mut args = vec![
            "replay",
            file.to_str().unwrap(),
            "--bus",
            &self.bus.name,
            "--json",
            "--no-truth",
        ];
        args.extend_from_slice(extra);
        self.bus.spawn("trackbus", &args)
    }

    fn status(&self, device: &str) -> DeviceStatus {
        let s = self
            .bus
            .client()
            .status()
            .unwrap()
            .latest(Duration::from_secs(5))
            .expect("a bus status");
        *s.devices()
            .iter()
            .find(|d| d.device.as_str() == device)
            .unwrap_or_else(|| panic!("{device} not in the status"))
    }

    /// Stops the recorder and the fusion service; what was recorded.
    fn finish(mut self) -> (Recording, TestBus) {
        std::thread::sleep(Duration::from_millis(400));
        self.recorder.signal(libc::SIGTERM);
        let summary = finish_json(&mut self.recorder, "trackbus record of the replay");
        assert_eq!(
            summary["losses"]["raw_lost_by_recorder"]
                .as_u64()
                .unwrap_or(0),
            0,
            "the recorder lost samples: {summary}"
        );
        self.fusion.terminate(Duration::from_secs(10));
        let rec = Recording::load(&self.out).unwrap();
        (rec, self.bus)
    }
}

/// Replayed session → (recorded session, seq offset, pass), for one device.
fn session_map(summary: &serde_json::Value, device: &str) -> HashMap<u64, (u64, u64, u64)> {
    let d = summary["devices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["device"] == device)
        .unwrap_or_else(|| panic!("{device} not in the summary {summary}"));
    d["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["replayed"].as_u64().unwrap(),
                (
                    s["recorded"].as_u64().unwrap(),
                    s["seq_offset"].as_u64().unwrap(),
                    s["pass"].as_u64().unwrap(),
                ),
            )
        })
        .collect()
}

/// Raw headers of one device by session, in sequence order.
fn by_session<'a>(
    raw: impl Iterator<Item = &'a RawHeader>,
    device: &str,
) -> BTreeMap<u64, Vec<RawHeader>> {
    let mut m: BTreeMap<u64, Vec<RawHeader>> = BTreeMap::new();
    for h in raw.filter(|h| h.device.as_str() == device) {
        m.entry(h.session).or_default().push(*h);
    }
    for v in m.values_mut() {
        v.sort_by_key(|h| h.seq);
    }
    m
}

fn gaps(v: &[RawHeader]) -> u64 {
    v.windows(2).map(|w| w[1].seq - w[0].seq - 1).sum()
}

/// `--loop --speed 4`: each pass is a new driver session the fusion service
/// takes over to (a restart, no false loss) and makes poses from; each full
/// pass carries the whole recording; the stamps are the recorded spacing / 4.
#[test]
fn issue10_replay_loop_at_speed_4() {
    let file = recording("sim-faults.mcap");
    let rec = Recording::load(&file).unwrap();
    let device = "faulty";
    let original = by_session(rec.raw().map(|(h, _)| h), device);
    assert_eq!(original.len(), 1, "one recorded session");
    let original: Vec<RawHeader> = original.into_values().next().unwrap();
    let r = setup("replay-loop", &rec);
    let mut replay = r.replay(&file, &["--loop", "--speed", "4"]);
    // Four session changes the fusion service took: passes 1..=5 started.
    wait_for(Duration::from_secs(60), "four passes", || {
        assert!(replay.running(), "replay stopped: {}", replay.stderr());
        let s = r
            .bus
            .client()
            .status()
            .ok()?
            .latest(Duration::from_millis(500))?;
        s.devices()
            .iter()
            .any(|d| d.device.as_str() == device && d.restarts >= 4)
            .then_some(())
    });
    replay.signal(libc::SIGINT);
    let summary = finish_json(&mut replay, "trackbus replay --loop");
    std::thread::sleep(Duration::from_millis(400));
    let status = r.status(device);
    let (back, bus) = r.finish();

    let passes = summary["passes"].as_u64().unwrap();
    assert!(passes >= 4, "{summary}");
    let map = session_map(&summary, device);
    // Every pass has a session of its own, newer than the one before.
    let mut sessions: Vec<(u64, u64)> = map.iter().map(|(s, v)| (v.2, *s)).collect();
    sessions.sort();
    assert!(sessions.len() as u64 >= passes, "{summary}");
    assert!(
        sessions
            .windows(2)
            .all(|w| w[1].1 > w[0].1 && w[1].0 == w[0].0 + 1),
        "sessions not one per pass, increasing: {sessions:?}"
    );
    let replayed = by_session(back.raw().map(|(h, _)| h), device);
    let published: u64 = replayed.values().map(|v| v.len() as u64).sum();
    assert_eq!(published, summary["published"].as_u64().unwrap());
    assert_eq!(status.received, published, "{status:?}");
    // The fusion service took every pass as a restart, and lost nothing
    // the recording did not lack itself.
    assert_eq!(status.restarts as usize, replayed.len() - 1, "{status:?}");
    assert_eq!(status.superseded, 0, "{status:?}");
    let expected_gaps: u64 = replayed.values().map(|v| gaps(v)).sum();
    assert_eq!(status.dropped, expected_gaps, "false loss: {status:?}");
    for (session, v) in &replayed {
        let (recorded, offset, pass) = map[session];
        assert_eq!(recorded, original[0].session);
        if pass > 0 {
            assert_eq!(v[0].seq, 0, "pass {pass} does not start at sequence 0");
        }
        if pass < passes {
            // A full pass: the whole recording, sample for sample.
            assert_eq!(v.len(), original.len(), "pass {pass}");
            for (a, b) in v.iter().zip(&original) {
                assert_eq!(a.seq + offset, b.seq, "pass {pass}");
                assert_eq!(a.period_nanos, b.period_nanos / 4, "pass {pass}");
            }
            // Stamps spaced by the recorded spacing / 4 (the replay moves
            // its clock when it falls 200 ms behind: as many exceptions).
            let off = v
                .windows(2)
                .zip(original.windows(2))
                .filter(|(a, b)| {
                    let da = (a[1].t_sample_nanos - a[0].t_sample_nanos) as f64;
                    let db = (b[1].t_sample_nanos - b[0].t_sample_nanos) as f64;
                    (da - db / 4.0).abs() > 2.0
                })
                .count() as u64;
            assert!(
                off <= summary["fell_behind"].as_u64().unwrap(),
                "pass {pass}: {off} sample intervals are not the recorded ones / 4"
            );
            let span = |v: &[RawHeader]| v[v.len() - 1].t_sample_nanos - v[0].t_sample_nanos;
            if summary["fell_behind"] == 0 {
                let ratio = span(&original) as f64 / span(v) as f64;
                assert!((ratio - 4.0).abs() < 1e-6, "pass {pass}: {ratio}");
            }
        }
    }
    // The fusion service made poses from every full pass.
    for (session, (_, _, pass)) in &map {
        if *pass < passes {
            let n = back
                .poses()
                .filter(|(h, p)| {
                    p.state() == PoseState::Ok
                        && h.source_count > 0
                        && h.used_sources()[0].session == *session
                })
                .count();
            assert!(n > 50, "pass {pass}: {n} poses");
        }
    }
    bus.assert_clean();
}

/// `--asap --from 500ms --until 1s`: exactly the recorded samples of that
/// window, each device's sample → read interval kept, in less time than
/// the window lasted.
#[test]
fn issue10_replay_asap_of_a_window() {
    let file = recording("sim-two-trackers.mcap");
    let rec = Recording::load(&file).unwrap();
    let first = rec.raw().map(|(h, _)| h.t_publish_nanos).min().unwrap();
    let t0: u64 = rec
        .info
        .get("start_monotonic_nanos")
        .and_then(|s| s.parse().ok())
        .unwrap_or(first)
        .min(first);
    let (from, until) = (t0 + 500_000_000, t0 + 1_000_000_000);
    let r = setup("replay-window", &rec);
    let mut replay = r.replay(&file, &["--asap", "--from", "500ms", "--until", "1s"]);
    let summary = finish_json(&mut replay, "trackbus replay --asap");
    let (back, bus) = r.finish();
    assert_eq!(summary["passes"], 1);
    let mut total = 0;
    for device in ["head-tracker", "wand-tracker"] {
        let map = session_map(&summary, device);
        let want: Vec<&RawHeader> = {
            let mut v: Vec<_> = rec
                .raw()
                .map(|(h, _)| h)
                .filter(|h| {
                    h.device.as_str() == device && (from..=until).contains(&h.t_publish_nanos)
                })
                .collect();
            v.sort_by_key(|h| (h.session, h.seq));
            v
        };
        assert!(want.len() > 20, "{device}: {} in the window", want.len());
        let recorded: HashMap<(u64, u64), &RawHeader> = rec
            .raw()
            .map(|(h, _)| h)
            .filter(|h| h.device.as_str() == device)
            .map(|h| ((h.session, h.seq), h))
            .collect();
        let got: Vec<(RawHeader, &RawHeader)> = back
            .raw()
            .map(|(h, _)| *h)
            .filter(|h| h.device.as_str() == device)
            .map(|h| {
                let (s, off, _) = map[&h.session];
                (h, recorded[&(s, h.seq + off)])
            })
            .collect();
        let mut keys: Vec<(u64, u64)> = got.iter().map(|(_, o)| (o.session, o.seq)).collect();
        keys.sort();
        let want_keys: Vec<(u64, u64)> = want.iter().map(|h| (h.session, h.seq)).collect();
        assert_eq!(keys, want_keys, "{device}: not exactly the window");
        for (h, o) in &got {
            assert_eq!(
                h.t_read_nanos - h.t_sample_nanos,
                o.t_read_nanos - o.t_sample_nanos,
                "{device}"
            );
            // --asap keeps the announced period.
            assert_eq!(h.period_nanos, o.period_nanos, "{device}");
        }
        let span = |it: &mut dyn Iterator<Item = u64>| {
            let v: Vec<u64> = it.collect();
            v.iter().max().unwrap() - v.iter().min().unwrap()
        };
        let replayed_span = span(&mut got.iter().map(|(h, _)| h.t_sample_nanos));
        let window_span = span(&mut want.iter().map(|h| h.t_sample_nanos));
        assert!(
            replayed_span < window_span,
            "{device}: --asap took {replayed_span} ns of stamps for {window_span} ns recorded"
        );
        total += got.len();
    }
    assert_eq!(total as u64, summary["published"].as_u64().unwrap());
    bus.assert_clean();
}
