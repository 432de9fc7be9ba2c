//! The fusion service: owns the bus's services, takes raw samples off the
//! raw queue, turns them into poses in display coordinates and publishes
//! them; tracks devices, staleness and the registration file.

use std::time::Duration;

use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::notifier::NotifierCreateError;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::CallbackProgression;
use iceoryx2::service::Service;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::PortFactory;
use nalgebra::{Isometry3, Similarity3};
use trackbus_schema::{
    BusName, BusStatus, ClockDomain, Contributors, InvalidMeasurement, MAX_DEVICES, MAX_TARGETS,
    Marg, Measurement, Name, Pose, PoseHeader, PoseState, RawHeader, RawSample, RejectReason,
    TARGET_SENSOR_SILENT, TARGET_UNREGISTERED, explain, now_nanos,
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
    /// Another fusion service runs on this bus.
    #[error(
        "another fusion service ({owner}) is already running on bus {bus}: stop it first (`trackbus status` shows it); two would publish every pose twice"
    )]
    AlreadyRunning {
        /// The bus.
        bus: BusName,
        /// Who holds it, e.g. "pid 1234".
        owner: String,
    },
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
/// Least depth of the pose stream per reader; it holds at least a second
/// of every target's poses, and at least the raw queue's depth, too.
const STREAM_BUFFER_MIN: usize = 512;
const STREAM_SECONDS: f64 = 1.0;
const RAW_SUBSCRIBERS: usize = 8;
/// A target whose sensor has sent nothing this long while its device
/// streams other sensors is reported (a station that does not exist).
const SENSOR_SILENT_AFTER: u64 = 3_000_000_000;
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
    unpublishable: u64,
    e2e: Vec<u64>,
}

impl Fusion<iceoryx2::prelude::ipc::Service> {
    /// Lets the anticipating wait (`wait = "event"`, `anticipate = true`)
    /// sleep on the raw listener's socket with a timeout that ends on time:
    /// the listener's own timed wait ends only on the kernel's next tick
    /// after its timeout (a socket receive timeout), too late to open a
    /// polling window just before a sample.
    pub fn precise_waits(&mut self) {
        use iceoryx2::prelude::FileDescriptorBased;
        // SAFETY: the descriptor is only polled for readability while the
        // listener, which owns it, lives in `self`.
        self.wait_fd = Some(unsafe { self.raw_listener.file_descriptor().native_handle() });
    }
}

/// The running fusion service.
pub struct Fusion<S: Service> {
    node: Node<S>,
    settings: FusionSettings,
    session: u64,
    devices: DeviceTable,
    targets: Vec<TargetState>,
    /// Per target with an `optical` table: its camera device's index and
    /// the opto-inertial state (seed 001).
    opto: Vec<Option<(usize, crate::opto::OptoFusion)>>,
    /// Per device index: contributor bits its driver kind adds to every
    /// reading (a `lighthouse` device's poses are [`Contributors::LIGHTHOUSE`]).
    source_kinds: Vec<u32>,
    frames: Vec<Frames>,
    registration: RegistrationState,
    raw: Subscriber<S, RawSample, RawHeader>,
    raw_listener: Listener<S>,
    poses: Vec<PoseOut<S>>,
    /// Per target: its latest-value slot (issue 13).
    slots: Vec<crate::slot::SlotOut<S>>,
    /// Per target with a smoothing filter: its poses before the filter,
    /// on `<bus>/v1/pose/<target>/unfiltered`.
    unfiltered: Vec<Option<PoseOut<S>>>,
    stream: PoseOut<S>,
    status: Publisher<S, BusStatus, ()>,
    next_status: u64,
    next_reload: u64,
    next_sweep: u64,
    next_summary: u64,
    window: Window,
    receive_errors: u64,
    limits: Limits,
    /// Per target: its system has no registration.
    unregistered: Vec<bool>,
    /// Per target: its sensor was reported silent.
    sensor_silent: Vec<bool>,
    /// Bus-level refusals not yet logged.
    unlogged_invalid: u64,
    /// Dead-node sweeps so far.
    sweeps: u64,
    /// When periodic devices' next samples are due (`wait = "event"`).
    anticipate: crate::anticipate::Anticipator,
    /// The raw listener's file descriptor, for sleeps that end on time
    /// (see [`Fusion::precise_waits`]).
    wait_fd: Option<i32>,
    /// Held while running: the bus's one fusion-service slot.
    _owner: Notifier<S>,
}

/// What a sample's numbers and stamps must stay within.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Workspace bound, metres from the origin of the frame.
    pub workspace_m: f64,
    /// Most a stamp may be ahead of the fusion clock, ns.
    pub max_future_nanos: u64,
    /// Most a stamp may be behind the fusion clock, ns.
    pub max_age_nanos: u64,
}

impl Limits {
    /// The limits of a lab's `[fusion]` section.
    pub fn of(f: &trackbus_support::lab::FusionSection) -> Self {
        Self {
            workspace_m: f.workspace_m,
            max_future_nanos: f.max_future_ms * 1_000_000,
            max_age_nanos: f.max_sample_age_ms * 1_000_000,
        }
    }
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

/// What a pub-sub service the fusion service creates must have room for.
#[derive(Debug, Clone, Copy)]
struct Room {
    publishers: usize,
    readers: usize,
    buffer: usize,
    history: usize,
    nodes: usize,
}

impl Room {
    /// A service the fusion service publishes (two publishers: one more for
    /// a restarted fusion service before the old one is cleaned) for
    /// `readers`.
    fn readers(readers: usize, buffer: usize, history: usize) -> Self {
        Self {
            publishers: 2,
            readers,
            buffer,
            history,
            nodes: readers + 8,
        }
    }
}

/// What to do when a service's readers hold it with less room than asked.
const READERS_REMEDY: &str = "restart the renderers and tools, or the whole lab";

/// The service exists but was created with less room than asked for.
fn qos_too_small(e: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenError as E;
    matches!(
        e,
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            E::DoesNotSupportRequestedAmountOfPublishers
                | E::DoesNotSupportRequestedAmountOfSubscribers
                | E::DoesNotSupportRequestedAmountOfNodes
                | E::DoesNotSupportRequestedMinBufferSize
                | E::DoesNotSupportRequestedMinHistorySize
                | E::DoesNotSupportRequestedMinSubscriberBorrowedSamples
        )
    )
}

fn open_or_create_error(service: &str, e: PublishSubscribeOpenOrCreateError) -> FusionError {
    FusionError::Service {
        service: service.to_owned(),
        hint: explain::pubsub_open_or_create(e),
    }
}

impl<S: Service> Fusion<S> {
    /// Creates (or, after a restart, reopens) every service of the bus with
    /// the QoS the lab needs, and loads the registration. Refuses to start
    /// when another fusion service holds the bus.
    pub fn start(node: Node<S>, settings: FusionSettings) -> Result<Self, FusionError> {
        let owner = Self::claim_bus(&node, &settings.bus)?;
        let lab = &settings.lab;
        let bus = &settings.bus;
        let readers = lab.fusion.max_readers;
        let device_slots = (lab.devices.len() + lab.fusion.spare_devices).clamp(1, MAX_DEVICES);
        let max_publishers = 2 * device_slots;
        let raw_queue = lab.fusion.raw_queue_for(&lab.devices, &lab.targets);

        // Raw queue: one publisher per driver, room for a make-before-break
        // swap of every device.
        let raw_name = bus.raw_service()?;
        let raw_str = raw_name.to_string();
        let raw_service = Self::pubsub::<RawSample, RawHeader>(
            &node,
            &raw_name,
            Room {
                publishers: max_publishers,
                readers: RAW_SUBSCRIBERS,
                buffer: raw_queue,
                history: 0,
                nodes: max_publishers + RAW_SUBSCRIBERS + 8,
            },
            "drivers or queue depth",
            "stop every driver (or the whole lab) to apply the new size",
        )?;
        let raw_event =
            Self::event_service(&node, &raw_name, max_publishers, RAW_SUBSCRIBERS, "drivers")?;
        let buffer = raw_service
            .static_config()
            .subscriber_max_buffer_size()
            .min(raw_queue);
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
        let mut slots = Vec::with_capacity(lab.targets.len());
        let mut unfiltered = Vec::with_capacity(lab.targets.len());
        for t in &lab.targets {
            unfiltered.push(match t.config.filter {
                Some(_) => Some(Self::pose_out(
                    &node,
                    &bus.unfiltered_pose_service(&t.name)?,
                    readers,
                    1,
                    1,
                )?),
                None => None,
            });
            // Before the pose service: a reader that finds the pose service
            // finds the slot too.
            slots.push(crate::slot::SlotOut::create(
                &node,
                &bus.pose_slot_service(&t.name)?,
                t.name,
                readers,
            )?);
            poses.push(Self::pose_out(
                &node,
                &bus.pose_service(&t.name)?,
                readers,
                1,
                1,
            )?);
        }
        // Every pose of every target for a second (at least).
        let poses_per_second: f64 = lab
            .targets
            .iter()
            .map(|t| {
                lab.devices
                    .iter()
                    .find(|d| d.id == t.device)
                    .and_then(|d| d.config.rate_hz)
                    .unwrap_or(100.0)
                    .max(0.0)
            })
            .sum();
        // A backlog burst that fits the raw queue fits the stream too.
        let stream_buffer = ((poses_per_second * STREAM_SECONDS).ceil() as usize)
            .max(raw_queue)
            .clamp(STREAM_BUFFER_MIN, 65536);
        let stream = Self::pose_out(
            &node,
            &bus.pose_stream_service()?,
            STREAM_SUBSCRIBERS,
            stream_buffer,
            0,
        )?;

        let status_name = bus.status_service()?;
        // Every driver reads its own losses from the status.
        let status_readers = STATUS_SUBSCRIBERS + 2 * device_slots;
        let status_service = Self::pubsub::<BusStatus, ()>(
            &node,
            &status_name,
            Room::readers(status_readers, 1, 1),
            "status readers",
            READERS_REMEDY,
        )?;
        let status = status_service
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| FusionError::Port {
                service: status_name.to_string(),
                detail: format!("{e:?}"),
            })?;

        let mut devices = DeviceTable::new(lab.devices.iter().map(|d| {
            (
                d.id,
                d.config.system_or(d.id.as_str()).to_owned(),
                d.period_nanos(),
            )
        }));
        devices.mark_disabled(
            lab.devices
                .iter()
                .filter(|d| !d.config.enabled)
                .map(|d| &d.id),
        );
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
                    madgwick: t.config.madgwick.unwrap_or_default(),
                    filter: t.config.filter,
                })
                .with_stale_policy(
                    lab.fusion.stale_floor_ms.saturating_mul(1_000_000),
                    lab.fusion.stale_hysteresis_ms.saturating_mul(1_000_000),
                )
            })
            .collect();
        let opto = lab
            .targets
            .iter()
            .map(|t| {
                let o = t.config.optical.as_ref()?;
                let camera = devices.index_of(&Name::new(&o.camera).ok()?)?;
                let spec = crate::opto::spec_of(o, t.config.madgwick.unwrap_or_default());
                Some((camera, crate::opto::OptoFusion::new(spec)?))
            })
            .collect();
        let mut source_kinds = vec![0; devices.entries().len()];
        for d in &lab.devices {
            if let Some(i) = devices.index_of(&d.id)
                && let Some(k) = source_kinds.get_mut(i)
            {
                *k = source_kind_contributors(*d.config.driver.get_ref());
            }
        }
        let limits = Limits::of(&lab.fusion);
        let registration =
            RegistrationState::open(settings.registration_path.clone(), limits.workspace_m);
        let now = now_nanos();
        let n_dev = devices.entries().len();
        let n_targets = targets.len();
        let mut fusion = Self {
            node,
            session: now,
            devices,
            frames: vec![Frames::identity(); n_targets],
            targets,
            opto,
            source_kinds,
            registration,
            raw,
            raw_listener,
            poses,
            slots,
            unfiltered,
            stream,
            status,
            next_status: now,
            next_reload: now + RELOAD_EVERY,
            next_sweep: now,
            next_summary: now + SUMMARY_EVERY,
            window: Window::default(),
            receive_errors: 0,
            limits,
            unregistered: vec![false; n_targets],
            sensor_silent: vec![false; n_targets],
            unlogged_invalid: 0,
            sweeps: 0,
            anticipate: crate::anticipate::Anticipator::new(),
            wait_fd: None,
            _owner: owner,
            settings,
        };
        fusion.apply_registration(true);
        tracing::info!(
            bus = %fusion.settings.bus,
            wait = fusion.settings.wait.as_str(),
            devices = n_dev,
            targets = fusion.targets.len(),
            raw_queue = buffer,
            pose_stream = stream_buffer,
            max_readers = readers,
            "fusion service running"
        );
        Ok(fusion)
    }

    /// Takes the bus's single fusion-service slot (a notifier of
    /// `<bus>/v1/fusion`, which allows one). A crashed holder's slot is
    /// freed by the dead-node cleanup that runs first.
    fn claim_bus(node: &Node<S>, bus: &BusName) -> Result<Notifier<S>, FusionError> {
        let _ = node.try_cleanup_dead_nodes();
        let name = bus.fusion_owner_service()?;
        let service = node
            .service_builder(&name)
            .event()
            .max_notifiers(1)
            .max_listeners(4)
            .max_nodes(16)
            .open_or_create()
            .map_err(|e| FusionError::Service {
                service: name.to_string(),
                hint: explain::event_open_or_create(e),
            })?;
        match service.notifier_builder().create() {
            Ok(n) => Ok(n),
            Err(NotifierCreateError::ExceedsMaxSupportedNotifiers) => {
                let me = std::process::id();
                let mut pids = Vec::new();
                let _ = Node::<S>::list(node.config(), |state| {
                    if let NodeState::Alive(view) = state
                        && let Some(d) = view.details()
                        && d.name().as_str() == "fusion"
                        && d.process_id().value() as u32 != me
                    {
                        pids.push(d.process_id().value());
                    }
                    CallbackProgression::Continue
                });
                let owner = match pids.as_slice() {
                    [] => "its pid is not listed".to_owned(),
                    [p] => format!("pid {p}"),
                    many => format!(
                        "pids {}",
                        many.iter()
                            .map(|p| p.to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                };
                Err(FusionError::AlreadyRunning {
                    bus: bus.clone(),
                    owner,
                })
            }
            Err(e) => Err(FusionError::Port {
                service: name.to_string(),
                detail: format!("{e:?}"),
            }),
        }
    }

    /// Opens or creates a pub-sub service with room for `readers`. When it
    /// exists with less room (readers still hold the services an earlier
    /// fusion service created, e.g. after `max_readers` was raised), it is
    /// used as it is and the warning says what to do: a change that cannot
    /// take effect while readers run must not stop the lab.
    fn pubsub<
        P: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
        H: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    >(
        node: &Node<S>,
        name: &iceoryx2::prelude::ServiceName,
        room: Room,
        who: &'static str,
        remedy: &'static str,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, P, H>, FusionError>
    {
        let created = node
            .service_builder(name)
            .publish_subscribe::<P>()
            .user_header::<H>()
            .max_publishers(room.publishers)
            .max_subscribers(room.readers)
            .subscriber_max_buffer_size(room.buffer)
            .history_size(room.history)
            .enable_safe_overflow(true)
            .max_nodes(room.nodes)
            .open_or_create();
        match created {
            Ok(s) => Ok(s),
            Err(e) if qos_too_small(&e) => {
                let s = node
                    .service_builder(name)
                    .publish_subscribe::<P>()
                    .user_header::<H>()
                    .open()
                    .map_err(|e| FusionError::Service {
                        service: name.to_string(),
                        hint: explain::pubsub_open(e),
                    })?;
                let c = s.static_config();
                tracing::warn!(
                    service = %name,
                    wanted_readers = room.readers,
                    readers = c.max_subscribers(),
                    wanted_publishers = room.publishers,
                    publishers = c.max_publishers(),
                    wanted_buffer = room.buffer,
                    buffer = c.subscriber_max_buffer_size(),
                    "the lab asks for more {who} than this service was created for, and processes still hold it: running with the old size. It takes effect once they have closed: {remedy}"
                );
                Ok(s)
            }
            Err(e) => Err(open_or_create_error(name.as_str(), e)),
        }
    }

    /// Opens or creates the event service beside a pub-sub service, like
    /// [`Self::pubsub`] (used as it is when it exists with less room).
    fn event_service(
        node: &Node<S>,
        name: &iceoryx2::prelude::ServiceName,
        notifiers: usize,
        listeners: usize,
        who: &'static str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, FusionError> {
        let created = node
            .service_builder(name)
            .event()
            .max_notifiers(notifiers)
            .max_listeners(listeners)
            .max_nodes(notifiers + listeners + 8)
            .open_or_create();
        let hint = |e| FusionError::Service {
            service: format!("{name} (event)"),
            hint: explain::event_open_or_create(e),
        };
        match created {
            Ok(s) => Ok(s),
            Err(EventOpenOrCreateError::EventOpenError(
                EventOpenError::DoesNotSupportRequestedAmountOfListeners
                | EventOpenError::DoesNotSupportRequestedAmountOfNotifiers
                | EventOpenError::DoesNotSupportRequestedAmountOfNodes,
            )) => {
                tracing::warn!(
                    service = %name,
                    "the lab asks for more {who} than this event service was created for, and processes still hold it: running with the old size until every process of the bus has closed"
                );
                node.service_builder(name)
                    .event()
                    .open()
                    .map_err(|e| FusionError::Service {
                        service: format!("{name} (event)"),
                        hint: explain::event_open(e),
                    })
            }
            Err(e) => Err(hint(e)),
        }
    }

    fn pose_out(
        node: &Node<S>,
        name: &iceoryx2::prelude::ServiceName,
        readers: usize,
        buffer: usize,
        history: usize,
    ) -> Result<PoseOut<S>, FusionError> {
        let service = Self::pubsub::<Pose, PoseHeader>(
            node,
            name,
            Room::readers(readers, buffer, history),
            "readers",
            READERS_REMEDY,
        )?;
        let event = Self::event_service(node, name, 2, readers, "readers")?;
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
            self.unregistered[i] = system.is_none();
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
                systems = ?unregistered,
                "no registration for these tracking systems: their samples are used as display coordinates"
            );
        }
    }

    /// Runs until `shutdown` is triggered.
    pub fn run(&mut self, shutdown: &Shutdown) -> Result<(), FusionError> {
        let mut last_activity = now_nanos();
        if self.settings.wait == WaitStrategy::Event && self.settings.lab.fusion.anticipate {
            crate::anticipate::precise_timers();
        }
        while !shutdown.requested() {
            let n = self.drain();
            let now = now_nanos();
            if n > 0 {
                last_activity = now;
            }
            self.housekeeping(now);
            match self.settings.wait {
                WaitStrategy::Spin => std::hint::spin_loop(),
                WaitStrategy::Event if n == 0 && self.settings.lab.fusion.anticipate => {
                    use crate::anticipate::Next;
                    match self.anticipate.next(now) {
                        Next::Poll => std::hint::spin_loop(),
                        Next::SleepUntil(t) => {
                            let deadline = self.next_deadline().min(t);
                            let woken = match self.wait_fd {
                                Some(fd) => self.sleep_on_fd(fd, now, deadline)?,
                                None => self.block_until(now, deadline)?,
                            };
                            let after = now_nanos();
                            // Woken by the timer, or by a sample after the
                            // timer should have fired: it was that late.
                            if deadline == t && (!woken || after > t) {
                                self.anticipate.woke_by_timer(t, after);
                            }
                        }
                        Next::Sleep => self.block(now)?,
                    }
                }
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
        self.block_until(now, deadline).map(|_| ())
    }

    /// Sleeps until a driver's event or `deadline`, to the microsecond (a
    /// listener's own timed wait ends only on the kernel's next tick after
    /// its timeout); true if an event came, which is then taken.
    fn sleep_on_fd(&mut self, fd: i32, now: u64, deadline: u64) -> Result<bool, FusionError> {
        let timeout = deadline.saturating_sub(now).clamp(1, MAX_BLOCK);
        if crate::anticipate::readable_within(fd, timeout) {
            match self.raw_listener.try_wait(|_| {}) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(true),
                Err(e) => Err(FusionError::Wait(format!("{e:?}"))),
            }
        } else {
            Ok(false)
        }
    }

    /// Sleeps until a driver's event or `deadline`; true if an event came.
    fn block_until(&mut self, now: u64, deadline: u64) -> Result<bool, FusionError> {
        let mut woken = false;
        match self
            .raw_listener
            .timed_wait(|_| woken = true, listener_timeout(now, deadline))
        {
            // A signal ends the wait early; the loop then sees the stop request.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(woken),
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
        let Some(idx) = idx else {
            if matches!(admission, Admission::Refused(_)) {
                self.unlogged_invalid += 1;
            }
            return;
        };
        if admission != Admission::Use {
            return;
        }
        let p = self.devices.entries()[idx].period_nanos();
        self.anticipate.on_sample(idx, p, h.t_publish_nanos, t_in);
        let input = match validate(h, s, t_in, &self.limits) {
            Ok(Some(r)) => r,
            Ok(None) => return,
            Err((why, detail)) => {
                self.devices.reject(idx, why, || detail);
                return;
            }
        };
        let period = self.devices.entries()[idx].period_nanos();
        if let Input::Blobs(b) = &input {
            // Camera frames feed the opto-inertial targets' state; their
            // poses come at the IMU's samples. Frames and IMU samples are
            // aligned by t_sample alone.
            let mut used = false;
            for (camera, o) in self.opto.iter_mut().flatten() {
                if *camera == idx {
                    match opto_sample_time(h) {
                        Ok(t) => o.frame(t, b),
                        Err((why, detail)) if !used => {
                            self.devices.reject(idx, why, || detail);
                        }
                        Err(_) => {}
                    }
                    used = true;
                }
            }
            return;
        }
        for ti in 0..self.targets.len() {
            let spec = &self.targets[ti].spec;
            if spec.device != idx || spec.sensor != s.sensor {
                continue;
            }
            let reading = match &input {
                Input::Reading(r) => *r,
                Input::Blobs(_) => continue,
                Input::Marg(m) if self.opto.get(ti).is_some_and(Option::is_some) => {
                    let Some(Some((_, o))) = self.opto.get_mut(ti) else {
                        continue;
                    };
                    let t = match opto_sample_time(h) {
                        Ok(t) => t,
                        Err((why, detail)) => {
                            self.devices.reject(idx, why, || detail);
                            continue;
                        }
                    };
                    match o.marg(t, m) {
                        Ok(r) => Reading {
                            position: r.position,
                            rotation: Some(r.rotation),
                            contributors: r.contributors,
                        },
                        Err(why) => {
                            let target = self.targets[ti].spec.name;
                            self.devices.reject(idx, marg_skip_reason(&why), || {
                                format!("target {target}: {why}")
                            });
                            continue;
                        }
                    }
                }
                // The target's own Madgwick filter, in t_sample order.
                Input::Marg(m) => match self.targets[ti].marg_reading(sample_time(h), m) {
                    Ok(r) => r,
                    Err(why) => {
                        let target = self.targets[ti].spec.name;
                        self.devices.reject(idx, marg_skip_reason(&why), || {
                            format!("target {target}: {why}")
                        });
                        continue;
                    }
                },
            };
            let mut reading = reading;
            reading.contributors |= self.source_kinds.get(idx).copied().unwrap_or(0);
            match self.targets[ti].update(
                &reading,
                h,
                s.sensor,
                t_in,
                &self.frames[ti],
                period,
                self.session,
                self.limits.workspace_m,
            ) {
                Ok((header, pose)) => {
                    self.publish(ti, header, &pose, true);
                    if let Some((h, p)) = self.targets[ti].take_unfiltered() {
                        self.publish_unfiltered(ti, h, &p);
                    }
                }
                Err(bad) => {
                    let target = self.targets[ti].spec.name;
                    self.devices.reject(idx, RejectReason::BadOutput, || {
                        format!("target {target}: {bad} (check the registration of this tracking system)")
                    });
                }
            }
        }
    }

    /// A filtered target's pose before its filter, on its unfiltered
    /// service (latest value, with a wake-up).
    fn publish_unfiltered(&mut self, ti: usize, mut header: PoseHeader, pose: &Pose) {
        let Some(out) = self.unfiltered.get(ti).and_then(Option::as_ref) else {
            return;
        };
        if !publishable(pose, self.limits.workspace_m) {
            self.window.unpublishable += 1;
            return;
        }
        header.t_fusion_out_nanos = now_nanos();
        if let Ok(chunk) = out.publisher.loan_uninit() {
            let mut chunk = chunk.write_payload(*pose);
            *chunk.user_header_mut() = header;
            let _ = chunk.send();
            let _ = out.notifier.notify();
        }
    }

    fn publish(&mut self, ti: usize, mut header: PoseHeader, pose: &Pose, notify: bool) {
        // The last line of defence: whatever path produced it, a pose with a
        // non-finite number never leaves the fusion service.
        if !publishable(pose, self.limits.workspace_m) {
            self.window.unpublishable += 1;
            return;
        }
        header.t_fusion_out_nanos = now_nanos();
        // The slot first: a renderer that reads at frame time gets it
        // without waiting for the notifies below (each a system call).
        let slot = &self.slots[ti];
        slot.write(&header, pose);
        slot.connect();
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
        self.devices.expire(now_nanos());
        // Node directories of processes killed while they joined, which
        // iceoryx2's cleanup cannot see (only their details, no lock file,
        // their pid dead): every tenth sweep, about every 5 s.
        self.sweeps += 1;
        if self.sweeps.is_multiple_of(10) {
            let removed = trackbus_support::shutdown::remove_stale_node_dirs(self.node.config());
            if removed > 0 {
                tracing::info!(
                    directories = removed,
                    "removed node directories of processes killed while joining the bus"
                );
            }
        }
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
        s.invalid_samples = self.devices.invalid;
        s.last_invalid = self.devices.last_invalid as u32;
        s.expired_devices = self.devices.expired;
        s.fusion_pid = std::process::id();
        s.wait_strategy = self.settings.wait.code();
        for (i, e) in self.devices.entries().iter().take(MAX_DEVICES).enumerate() {
            s.devices[i] = e.status(now);
            s.device_count = i as u32 + 1;
        }
        for (i, t) in self.targets.iter().take(MAX_TARGETS).enumerate() {
            s.targets[i] = t.status();
            if let Some(dev) = self.devices.entries().get(t.spec.device) {
                s.targets[i].system = Name::new(&dev.system).unwrap_or_default();
            }
            if self.unregistered[i] {
                s.targets[i].flags |= TARGET_UNREGISTERED;
            }
            if self.sensor_silent[i] {
                s.targets[i].flags |= TARGET_SENSOR_SILENT;
            }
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
        let a = self.anticipate.take_counters();
        let mut e2e = w.e2e;
        let p = Percentiles::of(&mut e2e);
        let dropped: u64 = self.devices.entries().iter().map(|e| e.dropped).sum();
        let rejected: u64 = self.devices.entries().iter().map(|e| e.rejected).sum();
        tracing::info!(
            raw_hz = w.raw,
            poses_hz = w.poses,
            sample_to_out_p50_us = p.p50 / 1000,
            sample_to_out_p99_us = p.p99 / 1000,
            anticipated = a.caught,
            anticipation_missed = a.missed,
            polled_us = a.polled_nanos / 1000,
            wake_late_us = self.anticipate.wake_late_nanos() / 1000,
            dropped,
            rejected,
            "summary"
        );
        if w.unpublishable > 0 {
            tracing::error!(
                poses = w.unpublishable,
                "poses with non-finite numbers were not published (a bug: please report it)"
            );
        }
        for i in 0..self.devices.entries().len() {
            let e = self.devices.entry_mut(i);
            if let Some(why) = e.unlogged_reject.take() {
                tracing::warn!(
                    device = %e.id,
                    rejected_total = e.rejected,
                    reason = e.last_reject.as_str(),
                    "samples refused, for example because: {why}"
                );
            }
        }
        if self.unlogged_invalid > 0 {
            tracing::warn!(
                samples = self.unlogged_invalid,
                total = self.devices.invalid,
                reason = self.devices.last_invalid.as_str(),
                "raw samples refused before reaching any device (a process publishes garbage on the raw service?)"
            );
            self.unlogged_invalid = 0;
        }
        self.check_silent_sensors(now);
    }

    /// A target whose sensor never sent while its device streams others:
    /// warned once, and flagged in the status.
    fn check_silent_sensors(&mut self, now: u64) {
        for ti in 0..self.targets.len() {
            let spec = &self.targets[ti].spec;
            let e = &self.devices.entries()[spec.device];
            let sensor_bit = 1u32.checked_shl(u32::from(spec.sensor)).unwrap_or(0);
            let silent = e.t_first_nanos > 0
                && now.saturating_sub(e.t_first_nanos) > SENSOR_SILENT_AFTER
                && e.state(now) == trackbus_schema::DeviceState::Streaming
                && e.sensors & sensor_bit == 0;
            if silent && !self.sensor_silent[ti] {
                tracing::warn!(
                    target = %spec.name,
                    device = %e.id,
                    sensor = spec.sensor,
                    "the device streams, but the sensor this target reads has never sent a sample: is that station plugged in and enabled, and is `sensor` right in lab.toml?"
                );
            }
            self.sensor_silent[ti] = silent;
        }
    }
}

/// Whether every number of `pose` is finite and its position inside the
/// workspace.
/// Contributor bits a device's driver kind adds to its readings: the pose
/// a Lighthouse driver solves is a 6-DOF reading made from sweeps.
fn source_kind_contributors(kind: trackbus_support::lab::DriverKind) -> u32 {
    match kind {
        trackbus_support::lab::DriverKind::Lighthouse => Contributors::LIGHTHOUSE,
        _ => 0,
    }
}

fn publishable(pose: &Pose, workspace_m: f64) -> bool {
    let numbers = pose
        .pos_m
        .iter()
        .chain(&pose.wxyz)
        .chain(&pose.lin_vel_m_s)
        .chain(&pose.ang_vel_rad_s);
    let norm2: f64 = pose.pos_m.iter().map(|x| x * x).sum();
    numbers.clone().all(|x| x.is_finite())
        && pose.quality.is_finite()
        && pose.interocular_m.is_finite()
        && norm2.sqrt() <= workspace_m
}

/// How a MARG sample the orientation filter refused is counted: a
/// non-finite number as `non-finite` (as for every other kind of sample),
/// anything else the filter skipped as `imu-sample-skipped`. The same for
/// a plain MARG target and an opto-inertial one.
pub fn marg_skip_reason(why: &crate::inertial::InertialSkip) -> RejectReason {
    match why {
        crate::inertial::InertialSkip::Filter(trackbus_filters::Skip::NonFinite) => {
            RejectReason::NonFinite
        }
        _ => RejectReason::ImuSkipped,
    }
}

/// The time an opto-inertial target aligns a camera frame or an IMU sample
/// by: its `t_sample`, never the arrival time (`t_read` is another sense of
/// time; mixing it with the other device's `t_sample` would misalign the
/// orientation used for a frame). A sample without `t_sample` is refused.
pub fn opto_sample_time(h: &RawHeader) -> Result<u64, (RejectReason, String)> {
    if h.t_sample_nanos > 0 {
        Ok(h.t_sample_nanos)
    } else {
        Err((
            RejectReason::NoSampleTime,
            "a sample without t_sample for an opto-inertial target (camera frames and IMU samples are aligned by t_sample only)".to_owned(),
        ))
    }
}

/// `t_sample`, or `t_read` for a driver that sets none.
fn sample_time(h: &RawHeader) -> u64 {
    if h.t_sample_nanos > 0 {
        h.t_sample_nanos
    } else {
        h.t_read_nanos
    }
}

/// What a validated raw sample gives a target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// A pose, position or orientation reading.
    Reading(Reading),
    /// A MARG IMU reading, for the target's orientation filter (its numbers
    /// are checked there, per valid part).
    Marg(Marg),
    /// A blob camera frame, for opto-inertial targets (blobs are checked
    /// there).
    Blobs(trackbus_schema::Blobs),
}

/// Checks a raw sample arriving at fusion-clock `now`: `Ok(Some)` a usable
/// input, `Ok(None)` a kind that feeds no target yet, `Err` a refused
/// sample with the reason and a sentence for the log.
pub fn validate(
    h: &RawHeader,
    s: &RawSample,
    now: u64,
    limits: &Limits,
) -> Result<Option<Input>, (RejectReason, String)> {
    if h.clock != ClockDomain::LOCAL.0 {
        return Err((
            RejectReason::ForeignClock,
            format!(
                "stamps in clock domain {} (only this machine's monotonic clock is accepted)",
                h.clock
            ),
        ));
    }
    if s.sensor >= 32 {
        return Err((
            RejectReason::BadSensor,
            format!("sensor index {} (0 to 31 allowed)", s.sensor),
        ));
    }
    let t_sample = if h.t_sample_nanos > 0 {
        h.t_sample_nanos
    } else {
        h.t_read_nanos
    };
    if t_sample > now.saturating_add(limits.max_future_nanos) {
        return Err((
            RejectReason::FutureStamp,
            format!(
                "t_sample is {:.3} s ahead of the fusion clock ([fusion] max_future_ms = {})",
                (t_sample - now) as f64 * 1e-9,
                limits.max_future_nanos / 1_000_000
            ),
        ));
    }
    if t_sample == 0 || now.saturating_sub(t_sample) > limits.max_age_nanos {
        return Err((
            RejectReason::OldStamp,
            format!(
                "t_sample is {:.3} s old ([fusion] max_sample_age_ms = {})",
                now.saturating_sub(t_sample) as f64 * 1e-9,
                limits.max_age_nanos / 1_000_000
            ),
        ));
    }
    let measurement = |e: InvalidMeasurement| {
        let why = match e {
            InvalidMeasurement::NotFinite { .. } => RejectReason::NonFinite,
            InvalidMeasurement::NotUnit { .. } => RejectReason::NotUnit,
        };
        (why, e.to_string())
    };
    let bounded = |p: nalgebra::Vector3<f64>| {
        // `!(<=)` so NaN is refused too.
        if p.norm() <= limits.workspace_m {
            Ok(p)
        } else {
            Err((
                RejectReason::OutsideWorkspace,
                format!(
                    "position {:.3e} m from the tracker's origin, beyond the workspace bound of {} m ([fusion] workspace_m)",
                    p.norm(),
                    limits.workspace_m
                ),
            ))
        }
    };
    let m = s
        .measurement()
        .map_err(|e| (RejectReason::UnknownKind, e.to_string()))?;
    Ok(Some(Input::Reading(match m {
        Measurement::Marg(m) => return Ok(Some(Input::Marg(m))),
        Measurement::Pose(p) => {
            let iso = p.to_isometry().map_err(measurement)?;
            Reading {
                position: Some(bounded(iso.translation.vector)?),
                rotation: Some(iso.rotation),
                contributors: Contributors::TRACKER_6DOF,
            }
        }
        Measurement::Position(p) => Reading {
            position: Some(bounded(p.to_vector().map_err(measurement)?)?),
            rotation: None,
            contributors: Contributors::POSITION,
        },
        Measurement::Orientation(o) => Reading {
            position: None,
            rotation: Some(o.to_unit_quaternion().map_err(measurement)?),
            contributors: Contributors::ORIENTATION,
        },
        Measurement::Blobs(b) => return Ok(Some(Input::Blobs(b))),
        Measurement::Lighthouse(_) => {
            return Ok(None);
        }
    })))
}

/// The timeout of a listener's timed wait from `now` to `deadline`. The
/// listener waits with a socket receive timeout (`SO_RCVTIMEO`), which has
/// microsecond resolution and means "no timeout" at zero: a deadline less
/// than a microsecond away must not become a wait for ever (with a device
/// that never publishes, the service would hang and miss its stop signal).
fn listener_timeout(now: u64, deadline: u64) -> Duration {
    Duration::from_nanos(deadline.saturating_sub(now).clamp(1_000, MAX_BLOCK))
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_schema::{Orientation, Pose6};

    #[test]
    fn a_listener_wait_is_never_shorter_than_its_resolution() {
        // SO_RCVTIMEO takes whole microseconds; zero waits for ever.
        for (now, deadline) in [(10, 10), (10, 11), (10, 999), (0, 0), (5, 1)] {
            let t = listener_timeout(now, deadline);
            assert!(t.as_micros() >= 1, "{now}..{deadline}: {t:?}");
        }
        assert_eq!(listener_timeout(0, 2_000).as_micros(), 2);
        assert_eq!(listener_timeout(0, u64::MAX).as_nanos(), MAX_BLOCK as u128);
    }

    const NOW: u64 = 100_000_000_000;

    fn limits() -> Limits {
        Limits {
            workspace_m: 1000.0,
            max_future_nanos: 20_000_000,
            max_age_nanos: 2_000_000_000,
        }
    }

    fn header(t_sample: u64) -> RawHeader {
        let mut h = RawHeader::new(Name::new("d").unwrap());
        h.t_sample_nanos = t_sample;
        h
    }

    fn pose(pos_m: [f64; 3]) -> RawSample {
        RawSample::new(
            0,
            Measurement::Pose(Pose6 {
                pos_m,
                wxyz: [1.0, 0.0, 0.0, 0.0],
            }),
        )
    }

    fn why(h: &RawHeader, s: &RawSample) -> RejectReason {
        validate(h, s, NOW, &limits()).unwrap_err().0
    }

    #[test]
    fn validation_refuses_nan_and_non_unit_and_accepts_good() {
        let h = header(NOW - 1000);
        assert!(
            validate(&h, &pose([0.1, 0.2, 0.3]), NOW, &limits())
                .unwrap()
                .is_some()
        );
        assert_eq!(
            why(&h, &pose([f64::NAN, 0.2, 0.3])),
            RejectReason::NonFinite
        );
        let big = RawSample::new(
            0,
            Measurement::Orientation(Orientation {
                wxyz: [2.0, 0.0, 0.0, 0.0],
            }),
        );
        assert_eq!(why(&h, &big), RejectReason::NotUnit);
        assert!(
            validate(&h, &big, NOW, &limits())
                .unwrap_err()
                .1
                .contains("norm")
        );
    }

    #[test]
    fn validation_refuses_absurd_positions_and_impossible_stamps() {
        let h = header(NOW - 1000);
        assert_eq!(
            why(&h, &pose([1e308, -1e308, 1e308])),
            RejectReason::OutsideWorkspace
        );
        assert_eq!(
            why(&h, &pose([0.0, 1001.0, 0.0])),
            RejectReason::OutsideWorkspace
        );
        assert!(validate(&h, &pose([0.0, 999.0, 0.0]), NOW, &limits()).is_ok());
        let ok = pose([0.1, 0.2, 0.3]);
        // An hour ahead; a little ahead is tolerated.
        assert_eq!(
            why(&header(NOW + 3_600_000_000_000), &ok),
            RejectReason::FutureStamp
        );
        assert!(validate(&header(NOW + 5_000_000), &ok, NOW, &limits()).is_ok());
        // Far in the past, or no stamp at all.
        assert_eq!(
            why(&header(NOW - 3_000_000_000), &ok),
            RejectReason::OldStamp
        );
        assert_eq!(why(&header(0), &ok), RejectReason::OldStamp);
        let mut foreign = header(NOW);
        foreign.clock = 7;
        assert_eq!(why(&foreign, &ok), RejectReason::ForeignClock);
        let mut s = ok;
        s.sensor = 40;
        assert_eq!(why(&h, &s), RejectReason::BadSensor);
    }

    #[test]
    fn a_non_finite_marg_sample_is_counted_as_non_finite_on_every_target() {
        use crate::inertial::InertialSkip;
        assert_eq!(
            marg_skip_reason(&InertialSkip::Filter(trackbus_filters::Skip::NonFinite)),
            RejectReason::NonFinite
        );
        assert_eq!(
            marg_skip_reason(&InertialSkip::NoGyro),
            RejectReason::ImuSkipped
        );
    }

    #[test]
    fn opto_samples_are_aligned_by_t_sample_only() {
        let mut h = header(0);
        h.t_read_nanos = NOW;
        let (why, _) = opto_sample_time(&h).unwrap_err();
        assert_eq!(why, RejectReason::NoSampleTime);
        h.t_sample_nanos = NOW - 5;
        assert_eq!(opto_sample_time(&h), Ok(NOW - 5));
    }

    #[test]
    fn nothing_non_finite_is_publishable() {
        let mut p = Pose::empty(Name::new("t").unwrap());
        assert!(publishable(&p, 1000.0));
        p.lin_vel_m_s[1] = f64::INFINITY;
        assert!(!publishable(&p, 1000.0));
        p.lin_vel_m_s[1] = 0.0;
        p.pos_m = [0.0, 0.0, 1e4];
        assert!(!publishable(&p, 1000.0));
    }
}
