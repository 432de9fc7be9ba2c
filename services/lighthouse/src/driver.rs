//! The live driver: a source of frames (the serial board or the simulated
//! station), the pipeline, and what is published — the pose (6-DOF raw
//! pose, like any tracker), the raw hits of every sweep with the status
//! bits, ground truth for the simulated station — plus the status log.

use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use nalgebra::Isometry3;
use trackbus_schema::{
    Lighthouse, LighthouseHit, MAX_LIGHTHOUSE_HITS, Measurement, Name, Pose6, RawHeader, RawSample,
    now_nanos,
};
use trackbus_support::lab::lighthouse::LighthouseOptions;
use trackbus_support::{RawPublisher, Stamps, Summary};

use crate::pipeline::{Pipeline, SweepReport};
use crate::solve::SolveError;
use crate::status;

/// Farthest a pose may be from the station, metres (a Lighthouse 1.0
/// station reaches about 5 m): anything beyond is not published.
pub const MAX_RANGE_M: f64 = 20.0;

/// Ground truth publisher (`<bus>/v1/truth/<device>`), simulated station only.
pub type TruthPublisher = trackbus_support::publish::TruthPublisher<ipc::Service>;

/// The model's ground truth (`display_from_target`) at a board time, seconds.
pub type TruthAt = Box<dyn Fn(f64) -> Isometry3<f64>>;

/// What the driver is doing, for the status log.
#[derive(Debug, Clone, PartialEq)]
enum State {
    Starting,
    Tracking,
    Failing(String),
}

/// The publishing end of the driver.
pub struct Output {
    /// The raw publisher.
    pub publisher: RawPublisher<ipc::Service>,
    /// Ground truth, with the model's truth at a board time (seconds).
    pub truth: Option<(TruthPublisher, TruthAt)>,
    /// The serial parser's counters, for the summary line (set by the
    /// serial loop).
    pub wire: Option<crate::wire::WireCounters>,
    options: LighthouseOptions,
    device: Name,
    state: State,
    summary: Summary,
    poses: u64,
    refused: u64,
    window_failures: u64,
    last_failure: Option<String>,
}

impl std::fmt::Debug for Output {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Output")
            .field("device", &self.device)
            .field("poses", &self.poses)
            .finish()
    }
}

impl Output {
    /// Publishes through `publisher` for `device` under `options`.
    pub fn new(
        publisher: RawPublisher<ipc::Service>,
        device: Name,
        options: LighthouseOptions,
    ) -> Self {
        Self {
            publisher,
            truth: None,
            wire: None,
            options,
            device,
            state: State::Starting,
            summary: Summary::new(Duration::from_secs(1)),
            poses: 0,
            refused: 0,
            window_failures: 0,
            last_failure: None,
        }
    }

    /// Poses published so far.
    pub fn poses(&self) -> u64 {
        self.poses
    }

    /// Publishes what one sweep gave (the frame that finished it arrived at
    /// `t_read`).
    pub fn on_report(&mut self, rep: &SweepReport, t_read: u64, pipeline: &Pipeline) {
        let mut bits = 0u32;
        if rep.sweep.axis == 1 {
            bits |= status::VERTICAL;
        }
        let mut pose_published = false;
        match &rep.solve {
            Some(Ok(s)) => {
                let pose = Pose6::from_isometry(&s.solution.pose);
                let finite = pose.pos_m.iter().chain(&pose.wxyz).all(|v| v.is_finite());
                let range = s.solution.pose.translation.vector.norm();
                if finite && range <= MAX_RANGE_M {
                    let t_sample = s.t_host.unwrap_or(t_read).min(t_read);
                    let stamps = Stamps {
                        t_sample_nanos: t_sample,
                        t_read_nanos: t_read,
                        transit_nanos: 0,
                        t_device_nanos: s.t_board_nanos,
                    };
                    let mut sample = RawSample::new(self.options.sensor, Measurement::Pose(pose));
                    sample.device_status = (s.solution.photodiodes as u32).min(status::COUNT_MASK)
                        | if s.solution.ambiguous {
                            status::AMBIGUOUS
                        } else {
                            0
                        }
                        | if s.solution.refined {
                            status::REFINED
                        } else {
                            0
                        };
                    match self.publisher.publish_deferred(stamps, &sample) {
                        Ok(seq) => {
                            self.poses += 1;
                            self.summary.count();
                            pose_published = true;
                            if let Some((truth, at)) = &self.truth {
                                publish_truth(
                                    truth,
                                    &self.publisher,
                                    self.device,
                                    seq,
                                    stamps,
                                    self.options.sensor,
                                    &at(s.t_board_nanos as f64 * 1e-9),
                                );
                            }
                        }
                        Err(e) => tracing::debug!("{e}"),
                    }
                    self.set_state(State::Tracking, rep);
                } else {
                    self.refused += 1;
                    self.set_state(
                        State::Failing(format!(
                            "a solved pose was refused ({range:.1} m from the station or not finite)"
                        )),
                        rep,
                    );
                }
            }
            Some(Err(e)) => {
                bits |= e.status_bit();
                self.window_failures += 1;
                let why = match e {
                    SolveError::TooFew { have, need } => format!(
                        "too few photodiodes hit: {have} with both sweeps, {need} needed ({} seen by one sweep or both)",
                        rep.seen
                    ),
                    other => other.to_string(),
                };
                self.set_state(State::Failing(why), rep);
            }
            None => {}
        }
        if pose_published {
            bits |= status::POSE;
        }
        if self.options.publish_hits {
            self.publish_hits(
                rep,
                t_read,
                self.options.hits_sensor,
                bits,
                pipeline.tick_hz(),
            );
        }
        self.publisher.wake();
        if let Some(rate) = self.summary.due() {
            let a = pipeline.assembly();
            let c = pipeline.counters();
            tracing::info!(
                rate_hz = (rate * 10.0).round() / 10.0,
                poses = self.poses,
                solves = c.attempted,
                too_few = c.too_few,
                no_solution = c.no_solution,
                residual = c.residual,
                ambiguous = c.ambiguous,
                refused = self.refused,
                sweeps = a.sweeps,
                orphan_hits = a.orphan_hits,
                late_hits = a.late_hits,
                lost_hits = a.lost_hits,
                missing_end = a.missing_end,
                other_station = pipeline.other_station(),
                crc_errors = self.wire.map(|w| w.crc_errors),
                truncated = self.wire.map(|w| w.truncated),
                skipped_bytes = self.wire.map(|w| w.skipped_bytes),
                lost_on_bus = self.publisher.lost_on_bus(),
                "summary"
            );
            self.window_failures = 0;
        }
    }

    fn set_state(&mut self, next: State, rep: &SweepReport) {
        if next == self.state {
            return;
        }
        match &next {
            State::Tracking => tracing::info!(
                photodiodes = rep
                    .solve
                    .as_ref()
                    .and_then(|r| r.as_ref().ok())
                    .map(|s| s.solution.photodiodes),
                "tracking"
            ),
            State::Failing(why) => {
                // One line per change of reason, not per sweep.
                if self.last_failure.as_deref() != Some(why) {
                    tracing::warn!("no pose: {why}");
                    self.last_failure = Some(why.clone());
                }
            }
            State::Starting => {}
        }
        if next == State::Tracking {
            self.last_failure = None;
        }
        self.state = next;
    }

    fn publish_hits(
        &mut self,
        rep: &SweepReport,
        t_read: u64,
        sensor: u16,
        mut bits: u32,
        tick_hz: f64,
    ) {
        let mut lh = Lighthouse {
            t_sync_nanos: rep.t_sync_host.unwrap_or(t_read),
            rotor_period_nanos: (1e9 * 60.0 / self.options.rotor_rpm).round() as u32,
            count: 0,
            reserved: 0,
            hits: [LighthouseHit::default(); MAX_LIGHTHOUSE_HITS],
        };
        let n = rep.sweep.hits.len();
        if n > MAX_LIGHTHOUSE_HITS {
            bits |= status::HITS_TRUNCATED;
        }
        for (slot, h) in lh.hits.iter_mut().zip(&rep.sweep.hits) {
            *slot = LighthouseHit {
                sensor_id: u16::from(h.sensor),
                axis: rep.sweep.axis,
                station: rep.sweep.station,
                t_since_sync_nanos: (h.dt_ticks / tick_hz * 1e9)
                    .round()
                    .clamp(0.0, f64::from(u32::MAX)) as u32,
                pulse_width_nanos: (f64::from(h.width_ticks) / tick_hz * 1e9)
                    .round()
                    .min(f64::from(u32::MAX)) as u32,
                reserved: 0,
            };
        }
        lh.count = n.min(MAX_LIGHTHOUSE_HITS) as u16;
        let mut sample = RawSample::new(sensor, Measurement::Lighthouse(lh));
        sample.device_status = (n as u32).min(status::COUNT_MASK) | bits;
        let stamps = Stamps {
            t_sample_nanos: lh.t_sync_nanos.min(t_read),
            t_read_nanos: t_read,
            transit_nanos: 0,
            t_device_nanos: rep.t_sync_board_nanos,
        };
        if let Err(e) = self.publisher.publish_deferred(stamps, &sample) {
            tracing::debug!("{e}");
        }
    }
}

fn publish_truth(
    truth: &TruthPublisher,
    raw: &RawPublisher<ipc::Service>,
    device: Name,
    seq: u64,
    stamps: Stamps,
    sensor: u16,
    pose: &Isometry3<f64>,
) {
    let Ok(mut chunk) = truth.loan_uninit() else {
        return;
    };
    let h = chunk.user_header_mut();
    *h = RawHeader::new(device);
    h.session = raw.session();
    h.seq = seq;
    h.t_sample_nanos = stamps.t_sample_nanos;
    h.t_read_nanos = stamps.t_read_nanos;
    h.t_device_nanos = stamps.t_device_nanos;
    h.t_publish_nanos = now_nanos();
    h.driver_pid = std::process::id();
    let chunk = chunk.write_payload(RawSample::new(
        sensor,
        Measurement::Pose(Pose6::from_isometry(pose)),
    ));
    // Ground truth is best effort: nobody may be listening.
    let _ = chunk.send();
}

/// Sleeps until host time `t_nanos`; false when a stop was requested.
pub fn sleep_until(t_nanos: u64, shutdown: &trackbus_support::Shutdown) -> bool {
    loop {
        if shutdown.requested() {
            return false;
        }
        let now = now_nanos();
        if now >= t_nanos {
            return true;
        }
        std::thread::sleep(Duration::from_nanos((t_nanos - now).min(50_000_000)));
    }
}

/// A wall-clock deadline helper for loops that must notice silence.
#[derive(Debug)]
pub struct Silence {
    since: Instant,
    limit: Duration,
}

impl Silence {
    /// Silence is too long after `limit`.
    pub fn new(limit: Duration) -> Self {
        Self {
            since: Instant::now(),
            limit,
        }
    }
    /// Something arrived.
    pub fn heard(&mut self) {
        self.since = Instant::now();
    }
    /// True when nothing arrived for longer than the limit.
    pub fn too_long(&self) -> bool {
        self.since.elapsed() > self.limit
    }
}
