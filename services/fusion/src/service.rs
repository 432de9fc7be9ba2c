//! The fusion service: owns the bus's services, takes raw samples off the
//! raw queue, turns them into poses in display coordinates and publishes
//! them; tracks devices, staleness and the registration file.

use std::time::Duration;

use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::CallbackProgression;
use iceoryx2::service::Service;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::PortFactory;
use nalgebra::{Isometry3, Similarity3};
use trackbus_schema::{
    BusName, BusStatus, Contributors, MAX_DEVICES, MAX_TARGETS, Measurement, Name, Pose,
    PoseHeader, PoseState, RawHeader, RawSample, explain, now_nanos,
};
use trackbus_support::lab::{Lab, WaitStrategy};
use trackbus_support::shutdown::Shutdown;
use trackbus_support::stats::Percentiles;

use crate::devices::{Admission, DeviceTable};
use crate::reload::{RegistrationState, Reload};
use crate::targets::{Frames, Reading, TargetSpec, TargetState};

/// Why the fusion service cannot start or go on.
#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    /// A service of the bus cannot be created or opened.
    #[error("cannot set up {service}: {hint}")]
    Service {
        /// The service name.
        service: String,
        /// What it means.
        hint: &'static str,
    },
    /// A port cannot be created.
    #[error("cannot create a port on {service}: {detail}")]
    Port {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A name built from the lab is invalid.
    #[error("invalid service name")]
    Name(#[from] trackbus_schema::NameError),
    /// Waiting for samples failed.
    #[error("waiting for samples failed: {0}")]
    Wait(String),
}

/// Settings of a fusion run.
#[derive(Debug, Clone)]
pub struct FusionSettings {
    /// The bus.
    pub bus: BusName,
    /// The lab.
    pub lab: Lab,
    /// Wait strategy.
    pub wait: WaitStrategy,
    /// Spin time for spin-then-block, ns.
    pub spin_nanos: u64,
    /// Registration file.
    pub registration_path: std::path::PathBuf,
}

const STATUS_SUBSCRIBERS: usize = 16;
const STREAM_SUBSCRIBERS: usize = 4;
const STREAM_BUFFER: usize = 512;
const RAW_SUBSCRIBERS: usize = 8;
const RELOAD_EVERY: u64 = 250_000_000;
const SWEEP_EVERY: u64 = 500_000_000;
const SUMMARY_EVERY: u64 = 1_000_000_000;
const MAX_BLOCK: u64 = 50_000_000;

struct PoseOut<S: Service> {
    publisher: Publisher<S, Pose, PoseHeader>,
    notifier: Notifier<S>,
}

#[derive(Debug, Default)]
struct Window {
    raw: u64,
    poses: u64,
    e2e: Vec<u64>,
}

/// The running fusion service.
pub struct Fusion<S: Service> {
    node: Node<S>,
    settings: FusionSettings,
    session: u64,
    devices: DeviceTable,
    targets: Vec<TargetState>,
    frames: Vec<Frames>,
    registration: RegistrationState,
    raw: Subscriber<S, RawSample, RawHeader>,
    raw_listener: Listener<S>,
    poses: Vec<PoseOut<S>>,
    stream: PoseOut<S>,
    status: Publisher<S, BusStatus, ()>,
    next_status: u64,
    next_reload: u64,
    next_sweep: u64,
    next_summary: u64,
    window: Window,
    last_reject: Vec<Option<String>>,
    receive_errors: u64,
}

impl<S: Service> std::fmt::Debug for Fusion<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fusion")
            .field("bus", &self.settings.bus)
            .field("session", &self.session)
            .field("targets", &self.targets.len())
            .finish()
    }
}

fn open_or_create_error(service: &str, e: PublishSubscribeOpenOrCreateError) -> FusionError {
    FusionError::Service {
        service: service.to_owned(),
        hint: explain::pubsub_open_or_create(e),
    }
}

impl<S: Service> Fusion<S> {
    /// Creates (or, after a restart, reopens) every service of the bus with
    /// the QoS the lab needs, and loads the registration.
    pub fn start(node: Node<S>, settings: FusionSettings) -> Result<Self, FusionError> {
        let lab = &settings.lab;
        let bus = &settings.bus;
        let readers = lab.fusion.max_readers;
        let device_slots = (lab.devices.len() + lab.fusion.spare_devices).clamp(1, MAX_DEVICES);
        let max_publishers = 2 * device_slots;

        // Raw queue: one publisher per driver, room for a make-before-break
        // swap of every device.
        let raw_name = bus.raw_service()?;
        let raw_str = raw_name.to_string();
        let raw_service = match node
            .service_builder(&raw_name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .max_publishers(max_publishers)
            .max_subscribers(RAW_SUBSCRIBERS)
            .subscriber_max_buffer_size(lab.fusion.raw_queue)
            .history_size(0)
            .enable_safe_overflow(true)
            .max_nodes(max_publishers + RAW_SUBSCRIBERS + 8)
            .open_or_create()
        {
            Ok(s) => s,
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfPublishers
                | PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfNodes
                | PublishSubscribeOpenError::DoesNotSupportRequestedMinBufferSize,
            )) => {
                tracing::warn!(
                    service = %raw_str,
                    "the raw service was created earlier with less room than this lab asks for; using it as it is (stop every driver to apply the new size)"
                );
                node.service_builder(&raw_name)
                    .publish_subscribe::<RawSample>()
                    .user_header::<RawHeader>()
                    .open()
                    .map_err(|e| FusionError::Service {
                        service: raw_str.clone(),
                        hint: explain::pubsub_open(e),
                    })?
            }
            Err(e) => return Err(open_or_create_error(&raw_str, e)),
        };
        let raw_event = node
            .service_builder(&raw_name)
            .event()
            .max_notifiers(max_publishers)
            .max_listeners(RAW_SUBSCRIBERS)
            .max_nodes(max_publishers + RAW_SUBSCRIBERS + 8)
            .open_or_create()
            .map_err(|e| FusionError::Service {
                service: format!("{raw_str} (event)"),
                hint: explain::event_open_or_create(e),
            })?;
        let buffer = raw_service
            .static_config()
            .subscriber_max_buffer_size()
            .min(lab.fusion.raw_queue);
        let raw = raw_service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| FusionError::Port {
                service: raw_str.clone(),
                detail: format!("{e:?}"),
            })?;
        let raw_listener =
            raw_event
                .listener_builder()
                .create()
                .map_err(|e| FusionError::Port {
                    service: raw_str.clone(),
                    detail: format!("{e:?}"),
                })?;

        let mut poses = Vec::with_capacity(lab.targets.len());
        for t in &lab.targets {
            poses.push(Self::pose_out(
                &node,
                &bus.pose_service(&t.name)?,
                readers,
                1,
                1,
            )?);
        }
        let stream = Self::pose_out(
            &node,
            &bus.pose_stream_service()?,
            STREAM_SUBSCRIBERS,
            STREAM_BUFFER,
            0,
        )?;

        let status_name = bus.status_service()?;
        let status_service = node
            .service_builder(&status_name)
            .publish_subscribe::<BusStatus>()
            .max_publishers(2)
            .max_subscribers(STATUS_SUBSCRIBERS)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .max_nodes(STATUS_SUBSCRIBERS + 4)
            .open_or_create()
            .map_err(|e| open_or_create_error(&status_name.to_string(), e))?;
        let status = status_service
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| FusionError::Port {
                service: status_name.to_string(),
                detail: format!("{e:?}"),
            })?;

        let devices = DeviceTable::new(lab.devices.iter().map(|d| {
            (
                d.id,
                d.config.system_or(d.id.as_str()).to_owned(),
                d.period_nanos(),
            )
        }));
        let targets: Vec<TargetState> = lab
            .targets
            .iter()
            .map(|t| {
                TargetState::new(TargetSpec {
                    name: t.name,
                    device: devices.index_of(&t.device).unwrap_or(0),
                    sensor: t.config.sensor,
                    glasses: t.config.glasses,
                    lab_offset: t.config.offset.map(|o| o.isometry()),
                    stale_after_periods: t.config.stale_after_periods,
                    lost_after_nanos: t.config.lost_after_ms * 1_000_000,
                    velocity_smoothing: t.config.velocity_smoothing,
                })
            })
            .collect();
        let registration = RegistrationState::open(settings.registration_path.clone());
        let now = now_nanos();
        let n_dev = devices.entries().len();
        let mut fusion = Self {
            node,
            session: now,
            devices,
            frames: vec![Frames::identity(); targets.len()],
            targets,
            registration,
            raw,
            raw_listener,
            poses,
            stream,
            status,
            next_status: now,
            next_reload: now + RELOAD_EVERY,
            next_sweep: now,
            next_summary: now + SUMMARY_EVERY,
            window: Window::default(),
            last_reject: vec![None; n_dev],
            receive_errors: 0,
            settings,
        };
        fusion.apply_registration(true);
        tracing::info!(
            bus = %fusion.settings.bus,
            wait = fusion.settings.wait.as_str(),
            devices = n_dev,
            targets = fusion.targets.len(),
            raw_queue = buffer,
            max_readers = readers,
            "fusion service running"
        );
        Ok(fusion)
    }

    fn pose_out(
        node: &Node<S>,
        name: &iceoryx2::prelude::ServiceName,
        readers: usize,
        buffer: usize,
        history: usize,
    ) -> Result<PoseOut<S>, FusionError> {
        let service = node
            .service_builder(name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .max_publishers(2)
            .max_subscribers(readers)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .enable_safe_overflow(true)
            .max_nodes(readers + 8)
            .open_or_create()
            .map_err(|e| open_or_create_error(name.as_str(), e))?;
        let event = node
            .service_builder(name)
            .event()
            .max_notifiers(2)
            .max_listeners(readers)
            .max_nodes(readers + 8)
            .open_or_create()
            .map_err(|e| FusionError::Service {
                service: format!("{name} (event)"),
                hint: explain::event_open_or_create(e),
            })?;
        let port = |e: String| FusionError::Port {
            service: name.to_string(),
            detail: e,
        };
        Ok(PoseOut {
            publisher: service
                .publisher_builder()
                .create()
                .map_err(|e| port(format!("{e:?}")))?,
            notifier: event
                .notifier_builder()
                .create()
                .map_err(|e| port(format!("{e:?}")))?,
        })
    }

    /// Recomputes each target's frames from the registration in force.
    fn apply_registration(&mut self, first: bool) {
        let reg = self.registration.current();
        let mut unregistered: Vec<&str> = Vec::new();
        for (i, t) in self.targets.iter().enumerate() {
            let dev = &self.devices.entries()[t.spec.device];
            let system = reg.systems.get(&dev.system);
            if system.is_none() && !unregistered.contains(&dev.system.as_str()) {
                unregistered.push(&dev.system);
            }
            let m = system
                .map(|s| s.display_from_tracker)
                .unwrap_or_else(Similarity3::identity);
            let o = reg
                .targets
                .get(t.spec.name.as_str())
                .map(|r| r.sensor_from_target)
                .or(t.spec.lab_offset)
                .unwrap_or_else(Isometry3::identity);
            self.frames[i] = Frames {
                display_from_tracker: m,
                sensor_from_target: o,
                interocular_m: reg.interocular_m,
            };
        }
        if !unregistered.is_empty() && (first || self.registration.generation > 0) {
            tracing::warn!(
                systems = %unregistered.join(", "),
                "no registration for these tracking systems: their samples are used as display coordinates"
            );
        }
    }

    /// Runs until `shutdown` is triggered.
    pub fn run(&mut self, shutdown: &Shutdown) -> Result<(), FusionError> {
        let mut last_activity = now_nanos();
        while !shutdown.requested() {
            let n = self.drain();
            let now = now_nanos();
            if n > 0 {
                last_activity = now;
            }
            self.housekeeping(now);
            match self.settings.wait {
                WaitStrategy::Spin => std::hint::spin_loop(),
                WaitStrategy::Event => {
                    if n == 0 {
                        self.block(now)?;
                    }
                }
                WaitStrategy::SpinThenBlock => {
                    if now.saturating_sub(last_activity) > self.settings.spin_nanos {
                        self.block(now)?;
                    } else {
                        std::hint::spin_loop();
                    }
                }
            }
        }
        tracing::info!("fusion service stopping");
        Ok(())
    }

    fn block(&mut self, now: u64) -> Result<(), FusionError> {
        let deadline = self.next_deadline();
        let timeout = deadline.saturating_sub(now).clamp(1, MAX_BLOCK);
        match self
            .raw_listener
            .timed_wait(|_| {}, Duration::from_nanos(timeout))
        {
            // A signal ends the wait early; the loop then sees the stop request.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(FusionError::Wait(format!("{e:?}"))),
        }
    }

    fn next_deadline(&self) -> u64 {
        let mut d = self
            .next_status
            .min(self.next_reload)
            .min(self.next_sweep)
            .min(self.next_summary);
        for t in &self.targets {
            let period = self.devices.entries()[t.spec.device].period_nanos();
            if let Some(x) = t.deadline(period) {
                d = d.min(x);
            }
        }
        d
    }

    /// Takes every waiting raw sample off the queue; returns how many.
    pub fn drain(&mut self) -> usize {
        let mut n = 0;
        loop {
            match self.raw.receive() {
                Ok(Some(sample)) => {
                    let t_in = now_nanos();
                    let header = *sample.user_header();
                    let payload = *sample.payload();
                    drop(sample);
                    self.on_sample(&header, &payload, t_in);
                    n += 1;
                }
                Ok(None) => break,
                Err(e) => {
                    self.receive_errors += 1;
                    if self.receive_errors.is_power_of_two() {
                        tracing::warn!(
                            count = self.receive_errors,
                            "receiving from the raw service failed: {e:?}"
                        );
                    }
                    break;
                }
            }
        }
        self.window.raw += n as u64;
        n
    }

    fn on_sample(&mut self, h: &RawHeader, s: &RawSample, t_in: u64) {
        let (idx, admission) = self.devices.admit(h, s.sensor, t_in);
        let Some(idx) = idx else { return };
        if admission != Admission::Use {
            return;
        }
        let reading = match validate(s) {
            Ok(Some(r)) => r,
            Ok(None) => return,
            Err(why) => {
                self.devices.reject(idx);
                if idx >= self.last_reject.len() {
                    self.last_reject.resize(idx + 1, None);
                }
                self.last_reject[idx] = Some(why);
                return;
            }
        };
        let period = self.devices.entries()[idx].period_nanos();
        for ti in 0..self.targets.len() {
            let spec = &self.targets[ti].spec;
            if spec.device != idx || spec.sensor != s.sensor {
                continue;
            }
            let (header, pose) = self.targets[ti].update(
                &reading,
                h,
                s.sensor,
                t_in,
                &self.frames[ti],
                period,
                self.session,
            );
            self.publish(ti, header, &pose, true);
        }
    }

    fn publish(&mut self, ti: usize, mut header: PoseHeader, pose: &Pose, notify: bool) {
        header.t_fusion_out_nanos = now_nanos();
        for out in [&self.poses[ti], &self.stream] {
            if let Ok(chunk) = out.publisher.loan_uninit() {
                let mut chunk = chunk.write_payload(*pose);
                *chunk.user_header_mut() = header;
                let _ = chunk.send();
                if notify {
                    let _ = out.notifier.notify();
                }
            }
        }
        self.window.poses += 1;
        if pose.state() == PoseState::Ok {
            self.window.e2e.push(
                header
                    .t_fusion_out_nanos
                    .saturating_sub(header.t_sample_nanos),
            );
        }
    }

    fn housekeeping(&mut self, now: u64) {
        for ti in 0..self.targets.len() {
            let period = self.devices.entries()[self.targets[ti].spec.device].period_nanos();
            if let Some((header, pose)) = self.targets[ti].check(now, period) {
                tracing::info!(target = %pose.target, state = pose.state().as_str(), "target state changed");
                self.publish(ti, header, &pose, true);
            }
        }
        if now >= self.next_reload {
            self.next_reload = now + RELOAD_EVERY;
            if self.registration.check() == Reload::Accepted {
                self.apply_registration(false);
            }
        }
        if now >= self.next_sweep {
            self.next_sweep = now + SWEEP_EVERY;
            self.sweep();
        }
        if now >= self.next_status {
            self.next_status = now + self.settings.lab.fusion.status_interval_ms * 1_000_000;
            self.publish_status(now);
            // Re-send the last pose of targets that are not streaming, so a
            // reader that joins now still learns their state (no wake-up).
            for ti in 0..self.targets.len() {
                let (h, p) = self.targets[ti].last();
                if !matches!(p.state(), PoseState::Ok | PoseState::None) {
                    let (h, p) = (*h, *p);
                    self.publish(ti, h, &p, false);
                }
            }
        }
        if now >= self.next_summary {
            self.next_summary = now + SUMMARY_EVERY;
            self.summary(now);
        }
    }

    fn sweep(&mut self) {
        let mut live: Vec<(Name, u32)> = Vec::new();
        let listed = Node::<S>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = state
                && let Some(d) = view.details()
                && let Some(dev) = d.name().as_str().strip_prefix("driver/")
                && let Ok(name) = Name::new(dev)
            {
                live.push((name, d.process_id().value() as u32));
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            tracing::debug!("listing nodes failed: {e:?}");
        }
        self.devices.set_live_drivers(&live);
        let cleaned = self.node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 {
            tracing::info!(
                processes = cleaned.cleanups,
                "removed the bus resources of dead processes"
            );
        }
    }

    fn publish_status(&mut self, now: u64) {
        let Ok(chunk) = self.status.loan_uninit() else {
            return;
        };
        let mut s = BusStatus::empty();
        s.t_nanos = now;
        s.fusion_session = self.session;
        s.registration_generation = self.registration.generation;
        s.registration_refused = self.registration.refused;
        s.untracked_samples = self.devices.untracked;
        s.fusion_pid = std::process::id();
        s.wait_strategy = self.settings.wait.code();
        for (i, e) in self.devices.entries().iter().take(MAX_DEVICES).enumerate() {
            s.devices[i] = e.status(now);
            s.device_count = i as u32 + 1;
        }
        for (i, t) in self.targets.iter().take(MAX_TARGETS).enumerate() {
            s.targets[i] = t.status();
            s.target_count = i as u32 + 1;
        }
        let _ = chunk.write_payload(s).send();
    }

    fn summary(&mut self, now: u64) {
        self.devices.roll_rates(now);
        for t in &mut self.targets {
            t.roll_rate(now);
        }
        let w = std::mem::take(&mut self.window);
        let mut e2e = w.e2e;
        let p = Percentiles::of(&mut e2e);
        let dropped: u64 = self.devices.entries().iter().map(|e| e.dropped).sum();
        let rejected: u64 = self.devices.entries().iter().map(|e| e.rejected).sum();
        tracing::info!(
            raw_hz = w.raw,
            poses_hz = w.poses,
            sample_to_out_p50_us = p.p50 / 1000,
            sample_to_out_p99_us = p.p99 / 1000,
            dropped,
            rejected,
            "summary"
        );
        for (i, why) in self.last_reject.iter_mut().enumerate() {
            if let Some(why) = why.take() {
                let e = &self.devices.entries()[i];
                tracing::warn!(device = %e.id, rejected_total = e.rejected, "samples refused, last because: {why}");
            }
        }
    }
}

/// Checks a raw sample: `Ok(Some)` a usable reading, `Ok(None)` a kind that
/// feeds no target yet, `Err` a refused sample with the reason.
pub fn validate(s: &RawSample) -> Result<Option<Reading>, String> {
    let m = s.measurement().map_err(|e| e.to_string())?;
    Ok(Some(match m {
        Measurement::Pose(p) => {
            let iso = p.to_isometry().map_err(|e| e.to_string())?;
            Reading {
                position: Some(iso.translation.vector),
                rotation: Some(iso.rotation),
                contributors: Contributors::TRACKER_6DOF,
            }
        }
        Measurement::Position(p) => Reading {
            position: Some(p.to_vector().map_err(|e| e.to_string())?),
            rotation: None,
            contributors: Contributors::POSITION,
        },
        Measurement::Orientation(o) => Reading {
            position: None,
            rotation: Some(o.to_unit_quaternion().map_err(|e| e.to_string())?),
            contributors: Contributors::ORIENTATION,
        },
        Measurement::Marg(_) | Measurement::Blobs(_) | Measurement::Lighthouse(_) => {
            return Ok(None);
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_schema::{Orientation, Pose6};

    #[test]
    fn validation_refuses_nan_and_non_unit_and_accepts_good() {
        let good = RawSample::new(
            0,
            Measurement::Pose(Pose6 {
                pos_m: [0.1, 0.2, 0.3],
                wxyz: [1.0, 0.0, 0.0, 0.0],
            }),
        );
        assert!(validate(&good).unwrap().is_some());
        let nan = RawSample::new(
            0,
            Measurement::Pose(Pose6 {
                pos_m: [f64::NAN, 0.2, 0.3],
                wxyz: [1.0, 0.0, 0.0, 0.0],
            }),
        );
        assert!(validate(&nan).unwrap_err().contains("non-finite"));
        let big = RawSample::new(
            0,
            Measurement::Orientation(Orientation {
                wxyz: [2.0, 0.0, 0.0, 0.0],
            }),
        );
        assert!(validate(&big).unwrap_err().contains("norm"));
    }
}
