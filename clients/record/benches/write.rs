//! How fast a recording is written and read back, against the rate of the
//! demo lab (`trackbus up` with no file: 240 + 200 + 90 Hz of raw samples,
//! as many poses and as many ground-truth samples, 5 status snapshots a
//! second), measured in the same run; and how big it gets per minute.
//!
//! `cargo bench -p trackbus_record --bench write`

use std::time::Instant;

use trackbus_record::{Recording, RecordingWriter};
use trackbus_schema::{
    BusStatus, Measurement, Name, Pose, Pose6, PoseHeader, RawHeader, RawSample,
};

/// The demo lab: devices and their rates.
const DEMO: [(&str, &str, f64); 3] = [
    ("head-tracker", "head", 240.0),
    ("wand-tracker", "wand", 200.0),
    ("prop-tracker", "prop", 90.0),
];

fn main() {
    let seconds = 60.0;
    let dir = std::env::temp_dir().join(format!("trackbus-record-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let path = dir.join("bench.mcap");

    // One simulated minute of the demo lab, in time order.
    let mut events: Vec<(u64, usize)> = Vec::new();
    for (i, (_, _, rate)) in DEMO.iter().enumerate() {
        let n = (rate * seconds) as u64;
        for k in 0..n {
            events.push(((k as f64 * 1e9 / rate) as u64, i));
        }
    }
    events.sort();
    let t0 = 1_000_000_000_000u64;
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut noise = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };

    let start = Instant::now();
    let mut w = RecordingWriter::create(&path).expect("create");
    let mut messages = 0u64;
    let mut seqs = [0u64; 3];
    let mut next_status = 0u64;
    let mut next_flush = 0u64;
    for (t, i) in &events {
        let (dev, target, rate) = DEMO[*i];
        let t = t0 + t;
        let phase = (t - t0) as f64 * 1e-9;
        let mut h = RawHeader::new(Name::new(dev).expect("name"));
        h.session = t0 - 5_000_000_000;
        h.seq = seqs[*i];
        seqs[*i] += 1;
        h.t_sample_nanos = t - 4_000_000;
        h.t_read_nanos = t;
        h.t_publish_nanos = t + 20_000;
        h.period_nanos = (1e9 / rate) as u64;
        h.driver_pid = 4242 + *i as u32;
        let pos = [
            0.1 * phase.sin() + 0.0003 * noise(),
            0.1 * (2.0 * phase).sin() + 0.0003 * noise(),
            0.6 + 0.0003 * noise(),
        ];
        let (s, c) = ((phase * 0.5).sin(), (phase * 0.5).cos());
        let sample = RawSample::new(
            0,
            Measurement::Pose(Pose6 {
                pos_m: pos,
                wxyz: [c, 0.0, 0.0, s],
            }),
        );
        w.write_raw(false, &h, &sample, t + 30_000, t + 20_000)
            .expect("raw");
        w.write_raw(true, &h, &sample, t + 31_000, t + 20_000)
            .expect("truth");
        let mut p = Pose::empty(Name::new(target).expect("name"));
        p.pos_m = pos;
        p.wxyz = [c, 0.0, 0.0, s];
        p.lin_vel_m_s = [0.1 * phase.cos(), 0.2 * (2.0 * phase).cos(), 0.0];
        p.quality = 1.0;
        p.state = 1;
        p.contributors = 1;
        let mut ph = PoseHeader {
            seq: h.seq,
            fusion_session: t0 - 9_000_000_000,
            t_sample_nanos: h.t_sample_nanos,
            t_read_nanos: h.t_read_nanos,
            t_publish_nanos: h.t_publish_nanos,
            t_fusion_in_nanos: t + 70_000,
            t_fusion_out_nanos: t + 90_000,
            source_count: 1,
            ..PoseHeader::default()
        };
        ph.sources[0].device = h.device;
        ph.sources[0].session = h.session;
        ph.sources[0].seq = h.seq;
        w.write_pose(&ph, &p, t + 100_000, t + 90_000)
            .expect("pose");
        messages += 3;
        if t >= next_status {
            next_status = t + 200_000_000;
            let mut st = BusStatus::empty();
            st.t_nanos = t;
            st.device_count = 3;
            st.target_count = 3;
            for (k, (d, tg, r)) in DEMO.iter().enumerate() {
                st.devices[k].device = Name::new(d).expect("name");
                st.devices[k].rate_hz = *r as f32;
                st.devices[k].received = seqs[k];
                st.targets[k].target = Name::new(tg).expect("name");
            }
            w.write_status(&st, t, t).expect("status");
            messages += 1;
        }
        // The recorder flushes a chunk a second.
        if t >= next_flush {
            next_flush = t + 1_000_000_000;
            w.flush().expect("flush");
        }
    }
    w.finish().expect("finish");
    let write_s = start.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&path).expect("size").len();

    let start = Instant::now();
    let rec = Recording::load(&path).expect("load");
    let read_s = start.elapsed().as_secs_f64();
    assert_eq!(rec.messages.len() as u64, messages);

    let demo_rate = messages as f64 / seconds;
    println!("one simulated minute of the demo lab: {messages} messages ({demo_rate:.0}/s)");
    println!(
        "write: {:.0} messages/s = {:.1}x the demo lab's rate ({:.1} % of a core at the demo rate)",
        messages as f64 / write_s,
        seconds / write_s,
        100.0 * write_s / seconds
    );
    println!(
        "read (decoded into schema types): {:.0} messages/s = {:.1}x the demo rate",
        messages as f64 / read_s,
        seconds / read_s
    );
    println!(
        "file: {:.2} MB per minute, {:.0} bytes per message",
        bytes as f64 / 1e6,
        bytes as f64 / messages as f64
    );
    let _ = std::fs::remove_dir_all(&dir);
}
