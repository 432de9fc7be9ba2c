//! Captures from the bus: the unregistered samples of one device's sensor,
//! taken off `<bus>/v1/raw`, and the state machine that turns "hold it
//! there" into an averaged capture — armed by space or by the tracker
//! having moved (hands-free), started once it is still, after a countdown,
//! with no time limit to get into position.
//!
//! Every time here is seconds of `CLOCK_MONOTONIC`, the clock of the
//! samples' `t_sample_nanos`.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ipc;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::PortFactory;
use nalgebra::Isometry3;
use trackbus_client::Bus;
use trackbus_registration::solve::{
    Capture, CaptureError, CaptureLimits, TimedPose, average_capture,
};
use trackbus_schema::{Measurement, Name, RawHeader, RawSample, explain, now_nanos};

/// Samples older than this are dropped from the buffer, seconds.
const KEEP_S: f64 = 10.0;
/// A source that sent nothing for this long is shown as silent, seconds.
const SILENT_AFTER_S: f64 = 0.5;
/// Stillness is judged over sliding windows this long, seconds.
const STILL_PROBE_S: f64 = 0.25;
/// Hands-free: the tracker must have moved this far since the step began
/// (or since the last capture) before a capture starts by itself.
pub const ARM_MOVE_M: f64 = 0.02;
/// Hands-free: ... or turned this far, degrees.
pub const ARM_TURN_DEG: f64 = 10.0;
/// Largest subscriber buffer asked of the raw service.
const RAW_BUFFER: usize = 256;

/// The current time on the samples' clock, seconds.
pub fn now_s() -> f64 {
    now_nanos() as f64 * 1e-9
}

/// One device's sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Source {
    /// Device id.
    pub device: Name,
    /// Sensor index.
    pub sensor: u16,
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.device, self.sensor)
    }
}

/// What the tap saw of a source it was not asked to keep.
#[derive(Debug, Clone, Copy, Default)]
pub struct Seen {
    /// Samples seen.
    pub samples: u64,
    /// `t_sample` of the newest, seconds.
    pub last_s: f64,
}

/// The last seconds of one source's samples, in time order.
#[derive(Debug, Clone, Default)]
pub struct Track {
    samples: VecDeque<TimedPose>,
}

impl Track {
    /// Appends a sample; one not later than the newest is dropped (samples
    /// must be in time order for the averaging; a repeated stamp comes from a
    /// driver restart). Returns whether it was kept.
    pub fn push(&mut self, s: TimedPose) -> bool {
        if self.samples.back().is_some_and(|last| s.t_s <= last.t_s) {
            return false;
        }
        self.samples.push_back(s);
        while self.samples.front().is_some_and(|f| f.t_s < s.t_s - KEEP_S) {
            self.samples.pop_front();
        }
        true
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// The newest sample.
    pub fn latest(&self) -> Option<&TimedPose> {
        self.samples.back()
    }

    /// Samples with `t_s >= from_s`, oldest first.
    pub fn since(&self, from_s: f64) -> Vec<TimedPose> {
        let start = self.samples.partition_point(|s| s.t_s < from_s);
        self.samples.range(start..).copied().collect()
    }
}

/// A subscriber on the raw queue that keeps the last seconds of one source.
pub struct RawTap {
    subscriber: Subscriber<ipc::Service, RawSample, RawHeader>,
    source: Source,
    track: Track,
    seen: BTreeMap<Source, Seen>,
    /// Samples of the source refused (not a 6-DOF pose, NaN, non-unit).
    pub refused: u64,
    /// Why the last one was refused.
    pub last_refusal: Option<String>,
}

impl std::fmt::Debug for RawTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawTap")
            .field("source", &self.source)
            .field("samples", &self.track.samples.len())
            .finish()
    }
}

impl RawTap {
    /// Subscribes to the raw queue of `bus`. `Ok(None)` while the raw
    /// service does not exist: the fusion service creates it, so it is not
    /// running (yet).
    pub fn try_open(bus: &Bus, source: Source) -> anyhow::Result<Option<Self>> {
        let name = bus.name().raw_service()?;
        let service = match bus
            .node()
            .service_builder(&name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .open()
        {
            Ok(s) => s,
            Err(PublishSubscribeOpenError::DoesNotExist) => return Ok(None),
            // Being created right now, or left by a fusion service that died
            // while creating it: both look like "not running yet".
            Err(PublishSubscribeOpenError::HangsInCreation) => return Ok(None),
            Err(e) => anyhow::bail!("cannot open {name}: {}", explain::pubsub_open(e)),
        };
        let buffer = service
            .static_config()
            .subscriber_max_buffer_size()
            .min(RAW_BUFFER);
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot read {name}: {e:?}; the raw service has no room for another reader \
                     (the fusion service allows 8): close other `trackbus register` windows"
                )
            })?;
        Ok(Some(Self {
            subscriber,
            source,
            track: Track::default(),
            seen: BTreeMap::new(),
            refused: 0,
            last_refusal: None,
        }))
    }

    /// The source kept.
    pub fn source(&self) -> Source {
        self.source
    }

    /// Keeps another source from now on (the buffer starts empty).
    pub fn select(&mut self, source: Source) {
        if source != self.source {
            self.source = source;
            self.track.clear();
            self.refused = 0;
            self.last_refusal = None;
        }
    }

    /// Takes every waiting sample off the queue; returns how many of the
    /// kept source arrived.
    pub fn poll(&mut self) -> usize {
        let mut got = 0;
        loop {
            let sample = match self.subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) | Err(_) => break,
            };
            let h = *sample.user_header();
            let source = Source {
                device: h.device,
                sensor: sample.payload().sensor,
            };
            let t_s = h.t_sample_nanos as f64 * 1e-9;
            let seen = self.seen.entry(source).or_default();
            seen.samples += 1;
            seen.last_s = seen.last_s.max(t_s);
            if source != self.source {
                continue;
            }
            let pose = match sample.payload().measurement() {
                Ok(Measurement::Pose(p)) => p.to_isometry().map_err(|e| e.to_string()),
                Ok(other) => Err(format!(
                    "it sends {} samples, not 6-DOF poses",
                    other.kind().as_str()
                )),
                Err(e) => Err(e.to_string()),
            };
            match pose {
                Ok(pose) => {
                    if self.track.push(TimedPose { t_s, pose }) {
                        got += 1;
                    }
                }
                Err(why) => {
                    self.refused += 1;
                    self.last_refusal = Some(why);
                }
            }
        }
        got
    }

    /// The kept source's recent samples.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// Sources that sent something in the last second, in order.
    pub fn live_sources(&self, now_s: f64) -> Vec<Source> {
        self.seen
            .iter()
            .filter(|(_, s)| now_s - s.last_s < 1.0)
            .map(|(k, _)| *k)
            .collect()
    }
}

/// How captures are started and when they are refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// From "still" to the capture; zero for none.
    pub countdown: Duration,
    /// How long the tracker must be still before the countdown starts.
    pub still_for: Duration,
    /// Start by itself once the tracker has moved and is held still.
    pub hands_free: bool,
}

/// How still the tracker is over a short window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// Largest distance from the mean, metres.
    pub motion_m: f64,
    /// Largest angle from the mean, degrees.
    pub motion_deg: f64,
}

/// Where a capture is.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// No sample of the source yet, or none for a while.
    NoSamples,
    /// Not armed: waiting for space (or, hands-free, for the tracker to be
    /// picked up).
    Idle,
    /// Armed: waiting for the tracker to be still; `still_s` so far.
    Settling {
        /// How long it has been still, seconds.
        still_s: f64,
    },
    /// Still: counting down to the capture.
    Countdown {
        /// When the capture starts, seconds.
        until_s: f64,
    },
    /// Collecting the window.
    Capturing {
        /// When the window started, seconds.
        from_s: f64,
    },
    /// Done.
    Captured(Capture),
}

/// What happened in one update, for sounds and messages.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Armed by the tracker having moved.
    ArmedByMotion,
    /// A countdown number appeared (3, 2, 1).
    Tick(u32),
    /// The window started.
    CaptureStarted,
    /// The tracker moved during the countdown: it restarts when still.
    CountdownCancelled,
    /// The capture was refused (moved during the window); armed again.
    Refused(CaptureError),
    /// The capture is done.
    Captured,
}

/// The capture state machine of one step.
#[derive(Debug, Clone)]
pub struct Capturer {
    timing: Timing,
    limits: CaptureLimits,
    phase: Phase,
    armed: bool,
    /// Pose the hands-free rule measures movement from.
    reference: Option<Isometry3<f64>>,
    still_since_s: Option<f64>,
    last_tick: Option<u32>,
    /// The last problem, in words, until the next capture.
    pub last_problem: Option<String>,
}

impl Capturer {
    /// A capturer for one step.
    pub fn new(timing: Timing, limits: CaptureLimits) -> Self {
        Self {
            timing,
            limits,
            phase: Phase::NoSamples,
            armed: false,
            reference: None,
            still_since_s: None,
            last_tick: None,
            last_problem: None,
        }
    }

    /// The phase.
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// The timing.
    pub fn timing(&self) -> Timing {
        self.timing
    }

    /// True once armed (space, or hands-free after movement).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Space: capture as soon as the tracker is still.
    pub fn arm(&mut self) {
        if !matches!(self.phase, Phase::Captured(_)) {
            self.armed = true;
        }
    }

    /// Starts over (redo): not armed, hands-free measures movement from the
    /// next sample.
    pub fn reset(&mut self) {
        *self = Self::new(self.timing, self.limits);
    }

    /// Starts over but measures movement from `pose` (after a capture: the
    /// next one starts by itself only once the tracker went somewhere else).
    pub fn reset_from(&mut self, pose: Isometry3<f64>) {
        self.reset();
        self.reference = Some(pose);
    }

    /// The capture, when done.
    pub fn captured(&self) -> Option<&Capture> {
        match &self.phase {
            Phase::Captured(c) => Some(c),
            _ => None,
        }
    }

    /// Motion over the last `window_s` seconds up to `now_s`, if enough
    /// samples cover it.
    pub fn motion(tap: &Track, now_s: f64, window_s: f64) -> Option<Motion> {
        let recent = tap.since(now_s - window_s);
        let (first, last) = (recent.first()?, recent.last()?);
        if recent.len() < 2 || last.t_s - first.t_s < 0.6 * window_s {
            return None;
        }
        let probe = CaptureLimits {
            window_s,
            max_motion_m: f64::MAX,
            max_motion_deg: f64::MAX,
            min_samples: 2,
        };
        average_capture(&recent, &probe).ok().map(|c| Motion {
            motion_m: c.motion_m,
            motion_deg: c.motion_deg,
        })
    }

    fn is_still(&self, m: &Option<Motion>) -> bool {
        m.is_some_and(|m| {
            m.motion_m <= self.limits.max_motion_m && m.motion_deg <= self.limits.max_motion_deg
        })
    }

    /// Advances the state machine with what the tap holds at `now_s`.
    pub fn update(&mut self, tap: &Track, now_s: f64) -> Vec<Event> {
        let mut events = Vec::new();
        if matches!(self.phase, Phase::Captured(_)) {
            return events;
        }
        let Some(latest) = tap.latest().copied() else {
            self.phase = Phase::NoSamples;
            return events;
        };
        if now_s - latest.t_s > SILENT_AFTER_S {
            self.phase = Phase::NoSamples;
            self.still_since_s = None;
            return events;
        }
        if matches!(self.phase, Phase::NoSamples) {
            self.phase = Phase::Idle;
        }
        // Hands-free: armed once the tracker has been picked up or moved on.
        let reference = *self.reference.get_or_insert(latest.pose);
        if self.timing.hands_free && !self.armed {
            let moved = (latest.pose.translation.vector - reference.translation.vector).norm();
            let turned = latest
                .pose
                .rotation
                .angle_to(&reference.rotation)
                .to_degrees();
            if moved > ARM_MOVE_M || turned > ARM_TURN_DEG {
                self.armed = true;
                events.push(Event::ArmedByMotion);
            }
        }
        let probe = Self::motion(
            tap,
            now_s,
            STILL_PROBE_S.min(self.timing.still_for.as_secs_f64().max(0.1)),
        );
        let still = self.is_still(&probe);
        if still {
            self.still_since_s.get_or_insert(now_s);
        } else {
            self.still_since_s = None;
        }
        let still_s = self.still_since_s.map_or(0.0, |t| now_s - t);
        match self.phase.clone() {
            Phase::NoSamples | Phase::Idle | Phase::Settling { .. } => {
                if !self.armed {
                    self.phase = Phase::Idle;
                    return events;
                }
                let need = self.timing.still_for.as_secs_f64();
                // The whole still window must hold, not only its pieces
                // (a slow drift passes every short probe).
                let whole = need <= STILL_PROBE_S || self.is_still(&Self::motion(tap, now_s, need));
                if still_s >= need && (still || need == 0.0) && whole {
                    self.start_countdown(now_s, &mut events);
                } else {
                    self.phase = Phase::Settling { still_s };
                }
            }
            Phase::Countdown { until_s } => {
                if !still && self.timing.countdown > Duration::ZERO {
                    self.phase = Phase::Settling { still_s: 0.0 };
                    self.last_tick = None;
                    self.last_problem = Some(
                        "you moved during the countdown: it starts again when you hold still"
                            .into(),
                    );
                    events.push(Event::CountdownCancelled);
                } else if now_s >= until_s {
                    self.phase = Phase::Capturing { from_s: now_s };
                    events.push(Event::CaptureStarted);
                } else {
                    let n = (until_s - now_s).ceil().max(1.0) as u32;
                    if self.last_tick != Some(n) {
                        self.last_tick = Some(n);
                        events.push(Event::Tick(n));
                    }
                }
            }
            Phase::Capturing { from_s } => {
                let window_s = self.limits.window_s;
                if latest.t_s >= from_s + window_s {
                    let samples = tap.since(from_s);
                    match average_capture(&samples, &self.limits) {
                        Ok(c) => {
                            self.phase = Phase::Captured(c);
                            self.last_problem = None;
                            events.push(Event::Captured);
                        }
                        Err(e) => {
                            self.last_problem = Some(e.to_string());
                            self.phase = Phase::Settling { still_s: 0.0 };
                            self.still_since_s = None;
                            self.last_tick = None;
                            events.push(Event::Refused(e));
                        }
                    }
                }
            }
            Phase::Captured(_) => {}
        }
        events
    }

    fn start_countdown(&mut self, now_s: f64, events: &mut Vec<Event>) {
        let c = self.timing.countdown.as_secs_f64();
        if c <= 0.0 {
            self.phase = Phase::Capturing { from_s: now_s };
            events.push(Event::CaptureStarted);
        } else {
            self.phase = Phase::Countdown { until_s: now_s + c };
            let n = c.ceil() as u32;
            self.last_tick = Some(n);
            events.push(Event::Tick(n));
        }
    }

    /// Progress of the current phase in `[0, 1]` (for a bar).
    pub fn progress(&self, now_s: f64) -> f64 {
        match &self.phase {
            Phase::Settling { still_s } => {
                let need = self.timing.still_for.as_secs_f64();
                if need > 0.0 {
                    (still_s / need).clamp(0.0, 1.0)
                } else {
                    1.0
                }
            }
            Phase::Countdown { until_s } => {
                let c = self.timing.countdown.as_secs_f64();
                if c > 0.0 {
                    (1.0 - (until_s - now_s) / c).clamp(0.0, 1.0)
                } else {
                    1.0
                }
            }
            Phase::Capturing { from_s } => {
                ((now_s - from_s) / self.limits.window_s.max(1e-3)).clamp(0.0, 1.0)
            }
            Phase::Captured(_) => 1.0,
            Phase::NoSamples | Phase::Idle => 0.0,
        }
    }

    /// Seconds left in the countdown.
    pub fn countdown_left(&self, now_s: f64) -> Option<f64> {
        match self.phase {
            Phase::Countdown { until_s } => Some((until_s - now_s).max(0.0)),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    const RATE_HZ: f64 = 100.0;

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, 0.0, 0.3), UnitQuaternion::identity())
    }

    /// Runs `capturer` over samples of `pose_at(t)` from `t0` to `t1`,
    /// updating after every sample; returns the events with their times.
    fn run(
        c: &mut Capturer,
        track: &mut Track,
        t0: f64,
        t1: f64,
        pose_at: impl Fn(f64) -> Isometry3<f64>,
    ) -> Vec<(f64, Event)> {
        let mut out = Vec::new();
        let n = ((t1 - t0) * RATE_HZ).round() as usize;
        for k in 0..n {
            let t = t0 + k as f64 / RATE_HZ;
            track.push(TimedPose {
                t_s: t,
                pose: pose_at(t),
            });
            out.extend(c.update(track, t).into_iter().map(|e| (t, e)));
        }
        out
    }

    fn timing(hands_free: bool) -> Timing {
        Timing {
            countdown: Duration::from_secs(3),
            still_for: Duration::from_secs(1),
            hands_free,
        }
    }

    #[test]
    fn source_prints_as_device_colon_sensor() {
        let s = Source {
            device: Name::new("fastrak").unwrap(),
            sensor: 1,
        };
        assert_eq!(s.to_string(), "fastrak:1");
    }

    #[test]
    fn space_then_still_then_countdown_then_capture() {
        let mut c = Capturer::new(timing(false), CaptureLimits::default());
        let mut track = Track::default();
        // Not armed: nothing happens however still it is.
        let e = run(&mut c, &mut track, 0.0, 3.0, |_| at(0.0));
        assert!(e.is_empty(), "{e:?}");
        assert_eq!(c.phase(), &Phase::Idle);
        c.arm();
        let e = run(&mut c, &mut track, 3.0, 9.0, |_| at(0.0));
        let kinds: Vec<&Event> = e.iter().map(|(_, e)| e).collect();
        assert_eq!(
            kinds,
            [
                &Event::Tick(3),
                &Event::Tick(2),
                &Event::Tick(1),
                &Event::CaptureStarted,
                &Event::Captured
            ]
        );
        // Already still for over 1 s when armed: the countdown starts at once;
        // 3 s of countdown; 0.5 s window.
        let t_tick = e[0].0;
        assert!((3.0..3.05).contains(&t_tick), "{t_tick}");
        assert!((e[3].0 - t_tick - 3.0).abs() < 0.02);
        assert!((e[4].0 - e[3].0 - 0.5).abs() < 0.02);
        let cap = c.captured().unwrap();
        assert!(cap.samples >= 50, "{}", cap.samples);
        assert!((cap.pose.translation.vector - at(0.0).translation.vector).norm() < 1e-12);
    }

    #[test]
    fn moving_during_the_countdown_starts_it_again_without_a_time_limit() {
        let mut c = Capturer::new(timing(false), CaptureLimits::default());
        let mut track = Track::default();
        c.arm();
        // Still 1 s, countdown starts, then a 5 cm jump at t = 2.5 s.
        let e = run(&mut c, &mut track, 0.0, 4.0, |t| {
            at(if t < 2.5 { 0.0 } else { 0.05 })
        });
        assert!(
            e.iter().any(|(_, e)| *e == Event::CountdownCancelled),
            "{e:?}"
        );
        assert!(c.last_problem.is_some());
        // A long wait in between is fine: no time limit.
        let e = run(&mut c, &mut track, 4.0, 60.0, |_| at(0.05));
        assert!(e.iter().any(|(_, e)| *e == Event::Captured), "{e:?}");
        let cap = c.captured().unwrap();
        assert!((cap.pose.translation.x - 0.05).abs() < 1e-12);
    }

    #[test]
    fn hands_free_waits_for_the_tracker_to_be_picked_up() {
        let mut c = Capturer::new(timing(true), CaptureLimits::default());
        let mut track = Track::default();
        // Lying still on the table: never captured.
        let e = run(&mut c, &mut track, 0.0, 10.0, |_| at(0.5));
        assert!(e.is_empty(), "{e:?}");
        // Picked up and brought to the point over a second, then held.
        let e = run(&mut c, &mut track, 10.0, 20.0, |t| {
            at(if t < 11.0 {
                0.5 - 0.5 * (t - 10.0)
            } else {
                0.0
            })
        });
        assert_eq!(e[0].1, Event::ArmedByMotion);
        assert!(e.iter().any(|(_, e)| *e == Event::Captured), "{e:?}");
        let cap = *c.captured().unwrap();
        assert!(cap.pose.translation.x.abs() < 1e-12);
        // After the capture the next one needs another movement.
        c.reset_from(cap.pose);
        let e = run(&mut c, &mut track, 20.0, 30.0, |_| at(0.0));
        assert!(e.is_empty(), "{e:?}");
    }

    #[test]
    fn a_capture_that_moved_is_refused_and_taken_again() {
        let t = Timing {
            countdown: Duration::ZERO,
            still_for: Duration::from_millis(300),
            hands_free: false,
        };
        let mut c = Capturer::new(t, CaptureLimits::default());
        let mut track = Track::default();
        c.arm();
        // Still 0.3 s, the window opens at ~0.45 s; a slow 2 cm/s drift from
        // 0.35 s on: each short probe is within limits, the window is not.
        let e = run(&mut c, &mut track, 0.0, 1.2, |t| {
            at(0.02 * (t - 0.35).max(0.0))
        });
        assert!(
            e.iter()
                .any(|(_, e)| matches!(e, Event::Refused(CaptureError::Moved { .. }))),
            "{e:?}"
        );
        let e = run(&mut c, &mut track, 1.2, 5.0, |_| at(0.017));
        assert!(e.iter().any(|(_, e)| *e == Event::Captured), "{e:?}");
    }

    #[test]
    fn a_silent_source_shows_as_no_samples() {
        let mut c = Capturer::new(timing(false), CaptureLimits::default());
        let mut track = Track::default();
        assert!(c.update(&track, 0.0).is_empty());
        assert_eq!(c.phase(), &Phase::NoSamples);
        run(&mut c, &mut track, 0.0, 1.0, |_| at(0.0));
        assert_eq!(c.phase(), &Phase::Idle);
        c.update(&track, 2.0);
        assert_eq!(c.phase(), &Phase::NoSamples);
    }
}
