use std::collections::BTreeMap;

use trackbus_schema::{
    BusStatus, Measurement, Name, Pose, Pose6, PoseHeader, RawHeader, RawSample,
};

use super::*;

fn raw(device: &str, seq: u64) -> (RawHeader, RawSample) {
    let mut h = RawHeader::new(Name::new(device).unwrap());
    h.session = 1000;
    h.seq = seq;
    h.t_sample_nanos = 5_000 + seq * 10;
    h.t_publish_nanos = 5_001 + seq * 10;
    let s = RawSample::new(
        0,
        Measurement::Pose(Pose6 {
            pos_m: [seq as f64 * 0.001, 0.2, 0.3],
            wxyz: [1.0, 0.0, 0.0, 0.0],
        }),
    );
    (h, s)
}

/// Writes `n` raw samples of two devices and a pose per sample, flushing
/// every `flush_every`; returns the writer unfinished.
fn write_some(path: &std::path::Path, n: u64, flush_every: u64) -> RecordingWriter {
    let mut w = RecordingWriter::create(path).unwrap();
    let mut info = BTreeMap::new();
    info.insert("bus".to_owned(), "x".to_owned());
    w.metadata(INFO_METADATA, info).unwrap();
    w.attach(LAB_ATTACHMENT, TOML_MEDIA_TYPE, b"[lab]\nname = \"t\"\n", 1)
        .unwrap();
    w.attach(REGISTRATION_ATTACHMENT, TOML_MEDIA_TYPE, b"# reg\n", 1)
        .unwrap();
    for i in 0..n {
        let dev = if i % 2 == 0 { "a" } else { "b" };
        let (h, s) = raw(dev, i);
        w.write_raw(false, &h, &s, 10 + i, 10 + i).unwrap();
        let mut p = Pose::empty(Name::new("t").unwrap());
        p.pos_m = [i as f64, 0.0, 0.0];
        let ph = PoseHeader {
            seq: i,
            ..PoseHeader::default()
        };
        w.write_pose(&ph, &p, 10 + i, 10 + i).unwrap();
        if (i + 1) % flush_every == 0 {
            w.flush().unwrap();
        }
    }
    w
}

#[test]
fn a_finished_recording_reads_back_decoded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.mcap");
    let mut w = write_some(&path, 100, 30);
    let mut s = BusStatus::empty();
    s.t_nanos = 77;
    w.write_status(&s, 200, 200).unwrap();
    let counts = w.counts();
    assert_eq!(counts["/raw/a"].messages, 50);
    assert_eq!(counts["/pose/t"].messages, 100);
    w.finish().unwrap();

    let rec = Recording::load(&path).unwrap();
    assert!(!rec.truncated);
    assert_eq!(rec.lab_toml.as_deref(), Some("[lab]\nname = \"t\"\n"));
    assert_eq!(rec.registration_toml(), Some("# reg\n"));
    assert_eq!(rec.info.get("bus").map(String::as_str), Some("x"));
    let raws: Vec<_> = rec.raw().collect();
    assert_eq!(raws.len(), 100);
    for (i, (h, s)) in raws.iter().enumerate() {
        let (h0, s0) = raw(if i % 2 == 0 { "a" } else { "b" }, i as u64);
        assert_eq!(**h, h0);
        assert_eq!(s.measurement(), s0.measurement());
    }
    assert_eq!(rec.poses().count(), 100);
    assert_eq!(rec.statuses().next().map(|s| s.t_nanos), Some(77));
    let topics: Vec<_> = rec
        .messages
        .iter()
        .map(|m| m.channel.kind.clone())
        .collect();
    assert!(topics.contains(&Some(Topic::Raw("b".into()))));
}

#[test]
fn a_file_cut_anywhere_reads_up_to_its_last_complete_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.mcap");
    // Never finished, as after kill -9: no summary, no footer.
    let w = write_some(&path, 90, 30);
    // Dropping an unfinished writer would write the summary: forget it,
    // as a killed process does.
    std::mem::forget(w);
    let full = std::fs::read(&path).unwrap();
    let whole = Recording::load(&path).unwrap();
    // Three flushed chunks of 30 samples; the last flush ends the file.
    assert_eq!(whole.raw().count(), 90);
    let mut previous = 0;
    let mut seen = std::collections::BTreeSet::new();
    for cut in (0..full.len()).step_by(97).chain([full.len() - 1]) {
        let cut_path = dir.path().join("cut.mcap");
        std::fs::write(&cut_path, &full[..cut]).unwrap();
        match Recording::load(&cut_path) {
            Ok(rec) => {
                let n = rec.raw().count();
                assert!(n >= previous, "cut at {cut}: {n} < {previous}");
                assert!(n <= 90);
                previous = n;
                seen.insert(n);
                // Whatever was read is right.
                for (i, (h, _)) in rec.raw().enumerate() {
                    assert_eq!(h.seq, i as u64);
                }
            }
            // Only a cut inside the 8-byte magic can fail.
            Err(e) => assert!(cut < 8, "cut at {cut}: {e}"),
        }
    }
    // Only whole chunks are read (the chunk CRC rejects a cut one), and a
    // cut after the last chunk (in its message index) loses nothing.
    assert_eq!(
        seen.into_iter().collect::<Vec<_>>(),
        vec![0, 30, 60, 90],
        "messages readable from the cut files"
    );
}

#[test]
fn topics_parse_and_print() {
    for t in [
        Topic::Raw("head-tracker".into()),
        Topic::Truth("d".into()),
        Topic::Pose("head".into()),
        Topic::Status,
        Topic::Frames("wall".into()),
    ] {
        assert_eq!(Topic::parse(&t.to_string()), Some(t));
    }
    assert_eq!(Topic::parse("/raw/"), None);
    assert_eq!(Topic::parse("/raw/a/b"), None);
    assert_eq!(Topic::parse("/camera/x"), None);
}

#[test]
fn clock_maps_both_ways() {
    let c = Clock {
        unix_minus_monotonic_nanos: 1_700_000_000_000_000_000,
    };
    assert_eq!(c.monotonic(c.unix(123_456)), 123_456);
    assert_eq!(c.unix(0), 0);
}
