//! A [`Capture`] from a recording written by `trackbus record`
//! (`trackbus_record`'s MCAP files): poses, ground truth and raw samples,
//! with the recorder's read time as each pose's client stamp.

use trackbus_record::{Body, CLOCK_OFFSET_KEY, Recording};
use trackbus_schema::{Measurement, PoseState};

use crate::series::{Capture, Series, Stamps, sensor_key, truth_key};

/// The capture of `recording`; `targets` empty = every target.
pub fn capture_of(recording: &Recording, targets: &[String], origin: &str) -> Capture {
    let offset: i128 = recording
        .info
        .get(CLOCK_OFFSET_KEY)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let monotonic = |unix: u64| -> u64 {
        if unix == 0 || offset == 0 {
            return 0;
        }
        (i128::from(unix) - offset).clamp(0, u64::MAX as i128) as u64
    };
    let wanted = |t: &str| targets.is_empty() || targets.iter().any(|w| w == t);
    let mut c = Capture {
        origin: format!(
            "recording {origin}{}",
            if recording.truncated {
                " (cut short: the recorder did not stop cleanly)"
            } else {
                ""
            }
        ),
        ..Capture::default()
    };
    for t in targets {
        c.poses.insert(t.clone(), Series::new(t.clone()));
    }
    let (mut first, mut last) = (u64::MAX, 0u64);
    for m in &recording.messages {
        if m.log_time > 0 {
            first = first.min(m.log_time);
            last = last.max(m.log_time);
        }
        match &m.body {
            Body::Pose(h, p) => {
                let name = p.target.as_str();
                if name.is_empty() || !wanted(name) {
                    continue;
                }
                let series = c
                    .poses
                    .entry(name.to_owned())
                    .or_insert_with(|| Series::new(name));
                if p.state() == PoseState::Ok {
                    let _ = series.push(p.pos_m, p.wxyz, Stamps::of_pose(h, monotonic(m.log_time)));
                } else {
                    series.not_fresh += 1;
                }
                if let Some(src) = h.used_sources().first()
                    && src.device.is_valid()
                {
                    c.sources
                        .entry(name.to_owned())
                        .or_insert_with(|| sensor_key(src.device.as_str(), src.sensor));
                }
            }
            Body::Truth(h, s) => {
                if !h.device.is_valid() {
                    continue;
                }
                let key = truth_key(h.device.as_str(), s.sensor);
                let series = c
                    .truth
                    .entry(key.clone())
                    .or_insert_with(|| Series::new(format!("truth of {key}")));
                match s.measurement() {
                    Ok(Measurement::Pose(p)) => {
                        let stamps = Stamps {
                            t_sample: h.t_sample_nanos,
                            t_read: h.t_read_nanos,
                            t_publish: h.t_publish_nanos,
                            ..Stamps::default()
                        };
                        let _ = series.push(p.pos_m, p.wxyz, stamps);
                    }
                    _ => series.rejected += 1,
                }
            }
            Body::Raw(h, s) => {
                if !h.device.is_valid() || h.t_sample_nanos == 0 {
                    c.raw_rejected += 1;
                    continue;
                }
                c.raw
                    .entry(sensor_key(h.device.as_str(), s.sensor))
                    .or_default()
                    .push(h.t_sample_nanos);
            }
            _ => {}
        }
    }
    if last > first {
        c.duration_s = (last - first) as f64 * 1e-9;
    }
    c.finish();
    c
}
