//! Collecting a [`Capture`] from the live bus: every pose of the wanted
//! targets (the pose stream), their unfiltered poses where the fusion
//! service publishes them, the ground truth of the device sensors that feed
//! them (simulated devices publish it), and the raw samples' times of every
//! device (for rates).
//!
//! Everything read is untrusted: invalid poses are counted and left out
//! (see [`Series::push`]).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{CallbackProgression, ServiceName, ipc};
use iceoryx2::service::Service;
use trackbus_client::Bus;
use trackbus_schema::{
    BusName, LAYOUT_VERSION, Measurement, Name, NameError, Pose, PoseHeader, PoseState, RawHeader,
    RawSample, now_nanos,
};

use crate::series::{Capture, Series, Stamps, sensor_key, truth_key};

/// The service carrying the poses of `target` before its filter:
/// `<bus>/v1/pose/<target>/unfiltered` ([`BusName::unfiltered_pose_service`]),
/// [`Pose`] + [`PoseHeader`], published by the fusion service for targets
/// that have a filter. The one place the collector names it.
pub fn unfiltered_service(bus: &BusName, target: &Name) -> Result<ServiceName, NameError> {
    bus.unfiltered_pose_service(target)
}

/// What to collect.
#[derive(Debug, Clone, Default)]
pub struct LiveOptions {
    /// Targets whose poses to keep; empty = every target.
    pub targets: Vec<String>,
    /// Also read the unfiltered poses of the targets.
    pub unfiltered: bool,
    /// Also read the ground truth of the device sensors feeding the targets.
    pub truth: bool,
    /// Also read the raw samples of every device (for rates).
    pub raw: bool,
    /// How long to collect.
    pub duration: Duration,
}

/// Why collecting failed.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The pose stream cannot be read.
    #[error("cannot read the poses on bus {bus}: is the fusion service running?")]
    Stream {
        /// The bus.
        bus: String,
        /// Why.
        #[source]
        source: trackbus_client::ClientError,
    },
    /// A name is not valid.
    #[error("invalid name")]
    Name(#[from] NameError),
}

type PoseSub = Subscriber<ipc::Service, Pose, PoseHeader>;
type RawSub = Subscriber<ipc::Service, RawSample, RawHeader>;

/// Opens a pub-sub service for reading with the deepest buffer it allows.
fn open_sub<P, H>(bus: &Bus, name: &ServiceName) -> Option<Subscriber<ipc::Service, P, H>>
where
    P: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    H: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
{
    let service = bus
        .node()
        .service_builder(name)
        .publish_subscribe::<P>()
        .user_header::<H>()
        .open()
        .ok()?;
    let depth = iceoryx2::service::port_factory::PortFactory::static_config(&service)
        .subscriber_max_buffer_size();
    service
        .subscriber_builder()
        .buffer_size(depth)
        .create()
        .ok()
}

/// The names of the services on `bus` whose names start with `prefix`,
/// without it.
fn list_with_prefix(bus: &Bus, prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    let _ = ipc::Service::list(bus.node().config(), |details| {
        if let Some(rest) = details.static_details.name().as_str().strip_prefix(prefix)
            && !out.iter().any(|o| o == rest)
        {
            out.push(rest.to_owned());
        }
        CallbackProgression::Continue
    });
    out
}

/// Collects for `options.duration` (or until `stop` returns true, checked
/// every few milliseconds); `progress` is called with the fraction done.
pub fn collect(
    bus: &Bus,
    options: &LiveOptions,
    mut progress: impl FnMut(f64),
    mut stop: impl FnMut() -> bool,
) -> Result<Capture, LiveError> {
    let bus_name = bus.name().clone();
    let mut stream = bus.pose_stream().map_err(|source| LiveError::Stream {
        bus: bus_name.to_string(),
        source,
    })?;
    let wanted = |t: &str| options.targets.is_empty() || options.targets.iter().any(|w| w == t);
    let mut capture = Capture {
        origin: format!("live bus {bus_name}"),
        ..Capture::default()
    };
    for t in &options.targets {
        capture.poses.insert(t.clone(), Series::new(t.clone()));
    }
    let mut unfiltered: BTreeMap<String, Option<PoseSub>> = BTreeMap::new();
    let mut truth: BTreeMap<String, Option<RawSub>> = BTreeMap::new();
    let mut raw: Option<RawSub> = None;
    if options.raw {
        raw = open_sub(bus, &bus_name.raw_service()?);
    }
    if options.truth {
        let prefix = format!("{bus_name}/{LAYOUT_VERSION}/truth/");
        for device in list_with_prefix(bus, &prefix) {
            if let Ok(d) = Name::new(&device) {
                truth.insert(device, open_sub(bus, &bus_name.truth_service(&d)?));
            }
        }
    }

    let start = Instant::now();
    let t_start = now_nanos();
    let mut next_progress = start;
    while start.elapsed() < options.duration && !stop() {
        if Instant::now() >= next_progress {
            progress((start.elapsed().as_secs_f64() / options.duration.as_secs_f64()).min(1.0));
            next_progress = Instant::now() + Duration::from_millis(100);
        }
        let first = stream.next(Duration::from_millis(20)).ok().flatten();
        let mut r = first;
        while let Some(p) = r {
            let name = p.pose.target.as_str();
            // The stream holds about a second of poses from before the
            // window opened: they are not part of it.
            if p.header.t_fusion_out_nanos >= t_start && !name.is_empty() && wanted(name) {
                let series = capture
                    .poses
                    .entry(name.to_owned())
                    .or_insert_with(|| Series::new(name));
                if p.pose.state() == PoseState::Ok {
                    let _ = series.push(
                        p.pose.pos_m,
                        p.pose.wxyz,
                        Stamps::of_pose(&p.header, p.t_read_nanos),
                    );
                } else {
                    series.not_fresh += 1;
                }
                if let Some(src) = p.header.used_sources().first()
                    && src.device.is_valid()
                {
                    let key = sensor_key(src.device.as_str(), src.sensor);
                    capture.sources.entry(name.to_owned()).or_insert(key);
                    if options.truth && !truth.contains_key(src.device.as_str()) {
                        truth.insert(
                            src.device.as_str().to_owned(),
                            open_sub(bus, &bus_name.truth_service(&src.device)?),
                        );
                    }
                }
                if options.unfiltered && !unfiltered.contains_key(name) {
                    let sub = Name::new(name)
                        .ok()
                        .and_then(|t| unfiltered_service(&bus_name, &t).ok())
                        .and_then(|s| open_sub(bus, &s));
                    unfiltered.insert(name.to_owned(), sub);
                }
            }
            r = stream.try_next();
        }
        for (target, sub) in &mut unfiltered {
            let Some(sub) = sub else { continue };
            while let Ok(Some(s)) = sub.receive() {
                let (pose, header) = (s.payload(), s.user_header());
                if header.t_fusion_out_nanos < t_start {
                    continue;
                }
                let series = capture
                    .unfiltered
                    .entry(target.clone())
                    .or_insert_with(|| Series::new(format!("{target} (unfiltered)")));
                if pose.state() == PoseState::Ok && pose.target.as_str() == target {
                    let _ =
                        series.push(pose.pos_m, pose.wxyz, Stamps::of_pose(header, now_nanos()));
                } else {
                    series.not_fresh += 1;
                }
            }
        }
        for sub in truth.values_mut().flatten() {
            while let Ok(Some(s)) = sub.receive() {
                let h = s.user_header();
                if !h.device.is_valid() || h.t_publish_nanos < t_start {
                    continue;
                }
                let key = truth_key(h.device.as_str(), s.payload().sensor);
                let series = capture
                    .truth
                    .entry(key.clone())
                    .or_insert_with(|| Series::new(format!("truth of {key}")));
                match s.payload().measurement() {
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
        }
        if let Some(sub) = &mut raw {
            while let Ok(Some(s)) = sub.receive() {
                let h = s.user_header();
                if h.t_publish_nanos < t_start {
                    continue;
                }
                if !h.device.is_valid() || h.t_sample_nanos == 0 {
                    capture.raw_rejected += 1;
                    continue;
                }
                capture
                    .raw
                    .entry(sensor_key(h.device.as_str(), s.payload().sensor))
                    .or_default()
                    .push(h.t_sample_nanos);
            }
        }
    }
    progress(1.0);
    capture.duration_s = start.elapsed().as_secs_f64();
    capture.finish();
    Ok(capture)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unfiltered_service_sits_beside_the_pose_service() {
        let bus = BusName::new("lab").unwrap();
        let t = Name::new("hand").unwrap();
        assert_eq!(
            unfiltered_service(&bus, &t).unwrap().as_str(),
            "lab/v1/pose/hand/unfiltered"
        );
        assert_eq!(bus.pose_service(&t).unwrap().as_str(), "lab/v1/pose/hand");
    }
}
