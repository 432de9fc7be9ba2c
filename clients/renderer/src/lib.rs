//! Read trackbus poses from shared memory.
//!
//! ```no_run
//! use std::time::Duration;
//!
//! // Join the bus named by TRACKBUS_BUS (default "trackbus").
//! let bus = trackbus_client::Bus::from_env()?;
//! // Wait up to 5 s for the fusion service to publish the target.
//! let mut head = bus.wait_for_target("head", Duration::from_secs(5))?;
//! loop {
//!     // Once per frame: the newest pose, never torn, no system call.
//!     if let Some(r) = head.latest() {
//!         let eyes = r.eyes();
//!         println!("{:?} age {:?} eyes {:?}", r.state(), r.age(), eyes);
//!     }
//!     std::thread::sleep(Duration::from_millis(11));
//! #   break;
//! }
//! # Ok::<(), trackbus_client::ClientError>(())
//! ```
//!
//! Print a [`ClientError`] with `{e:#}`: the message says what to do, the
//! causes after it what iceoryx2 reported.
//!
//! A reader keeps working when drivers restart or are swapped and when the
//! fusion service restarts: it sees the pose go stale (its age grows past
//! [`Pose::stale_after_nanos`]) and then fresh again, without reopening.
//!
//! This crate links only the schema, iceoryx2 and nalgebra: no async
//! runtime, no CLI parser, no logging subscriber, nothing of the drivers.

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{CallbackProgression, NodeBuilder, NodeName, SignalHandlingMode, ipc};
use iceoryx2::sample::Sample;
use iceoryx2::service::Service;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use trackbus_schema::{
    BUS_ENV, BusName, BusStatus, DEFAULT_BUS, Name, NameError, PoseSlot, SlotRead, explain,
    now_nanos, slot,
};

/// nalgebra, whose types this crate's API returns ([`PoseReading::isometry`],
/// [`Eyes`]); use these and a renderer needs no nalgebra dependency of its
/// own, nor can it end up with a second, mismatched version.
pub use nalgebra;
pub use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
pub use trackbus_schema;
/// The pose and its state, as read from the bus.
pub use trackbus_schema::{Pose, PoseHeader, PoseState};

mod frames;
mod predict;

pub use frames::{FRAME_QUEUE, FrameReader, FrameReporter};
pub use predict::{DEFAULT_MAX_HORIZON, PredictError, Predicted, extrapolate};

/// The underlying error of a [`ClientError`]: an iceoryx2 error, kept as
/// the error's [`source`](std::error::Error::source).
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why a reader cannot do what was asked.
///
/// `{e}` prints what went wrong and what to do; `{e:#}` adds the underlying
/// errors (`: `-separated, as `anyhow` prints with `{:#}`), and
/// [`std::error::Error::source`] gives them one by one.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The bus name is not valid.
    Bus(#[source] NameError),
    /// The target name is not valid.
    TargetName(#[source] NameError),
    /// The process could not join the bus.
    Join {
        /// The bus.
        bus: String,
        /// iceoryx2's error.
        #[source]
        source: Cause,
    },
    /// Nothing publishes this target.
    TargetNotFound {
        /// The target asked for.
        target: String,
        /// The bus.
        bus: String,
        /// Targets that are published.
        known: String,
    },
    /// A service exists but cannot be opened.
    Open {
        /// The service.
        service: String,
        /// What it means and what to do.
        hint: &'static str,
        /// iceoryx2's error.
        #[source]
        source: Cause,
    },
    /// A port cannot be created (the service is full), or a sample cannot
    /// be sent on it.
    Port {
        /// The service.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: Cause,
    },
    /// Waiting for an update failed.
    Wait(#[source] ListenerWaitError),
}

impl std::fmt::Display for ClientError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Bus(_) => write!(f, "invalid bus name"),
            Self::TargetName(_) => write!(f, "invalid target name"),
            Self::Join { bus, .. } => write!(
                f,
                "cannot join bus {bus} (all processes of a bus must run as the same user)"
            ),
            Self::TargetNotFound { target, bus, known } => write!(
                f,
                "target {target:?} is not published on bus {bus} (targets there now: {known}); is the fusion service running, and is the target in lab.toml?"
            ),
            Self::Open { service, hint, .. } => write!(f, "cannot open {service}: {hint}"),
            Self::Port { service, source } => {
                write!(f, "cannot use a port of {service}")?;
                if is_full(source.as_ref()) {
                    write!(
                        f,
                        " (every reader slot is taken: raise [fusion] max_readers in lab.toml)"
                    )?;
                }
                Ok(())
            }
            Self::Wait(_) => write!(f, "waiting for an update failed"),
        }?;
        if f.alternate() {
            let mut cause = std::error::Error::source(self);
            while let Some(c) = cause {
                write!(f, ": {c}")?;
                cause = c.source();
            }
        }
        Ok(())
    }
}

/// True when `e` says a service has no room for another port.
fn is_full(e: &(dyn std::error::Error + 'static)) -> bool {
    use iceoryx2::port::listener::ListenerCreateError;
    use iceoryx2::port::subscriber::SubscriberCreateError;
    matches!(
        e.downcast_ref::<SubscriberCreateError>(),
        Some(SubscriberCreateError::ExceedsMaxSupportedSubscribers)
    ) || matches!(
        e.downcast_ref::<ListenerCreateError>(),
        Some(ListenerCreateError::ExceedsMaxSupportedListeners)
    )
}

/// A connection to one bus. Open targets from it; it can be dropped only
/// after them.
pub struct Bus<S: Service = ipc::Service> {
    name: BusName,
    node: Node<S>,
}

impl<S: Service> std::fmt::Debug for Bus<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("name", &self.name).finish()
    }
}

impl Bus<ipc::Service> {
    /// Joins the bus named by `TRACKBUS_BUS`, or `trackbus`.
    pub fn from_env() -> Result<Self, ClientError> {
        let name = std::env::var(BUS_ENV).unwrap_or_else(|_| DEFAULT_BUS.to_owned());
        Self::open(&name)
    }

    /// Joins bus `name`.
    pub fn open(name: &str) -> Result<Self, ClientError> {
        Self::join(name, "client")
    }

    /// Joins bus `name` with a node name of your choice (shown by `trackbus status`).
    pub fn open_as(name: &str, node_name: &str) -> Result<Self, ClientError> {
        Self::join(name, node_name)
    }
}

impl<S: Service> Bus<S> {
    /// Joins bus `name` over the iceoryx2 service variant `S` (`ipc::Service`
    /// between processes, `local::Service` inside one process for tests).
    pub fn join(name: &str, node_name: &str) -> Result<Self, ClientError> {
        let name = BusName::new(name).map_err(ClientError::Bus)?;
        let fail = |source: Cause| ClientError::Join {
            bus: name.to_string(),
            source,
        };
        let node_name = NodeName::new(node_name).map_err(|e| fail(e.into()))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&name.iceoryx_config())
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| fail(e.into()))?;
        Ok(Self { name, node })
    }

    /// The bus name.
    pub fn name(&self) -> &BusName {
        &self.name
    }

    /// The underlying iceoryx2 node, for tools that need more.
    pub fn node(&self) -> &Node<S> {
        &self.node
    }

    /// Names of the targets published on the bus now.
    pub fn targets(&self) -> Vec<String> {
        let prefix = format!("{}/{}/pose/", self.name, trackbus_schema::LAYOUT_VERSION);
        let mut out = Vec::new();
        let _ = S::list(self.node.config(), |details| {
            // `pose/<target>/unfiltered` is a target's pose before its
            // filter, not a target of its own.
            if let Some(t) = details.static_details.name().as_str().strip_prefix(&prefix)
                && !t.contains('/')
                && !out.iter().any(|o| o == t)
            {
                out.push(t.to_owned());
            }
            CallbackProgression::Continue
        });
        out.sort();
        out
    }

    /// Opens the latest pose of `target`. Fails with
    /// [`ClientError::TargetNotFound`] if nothing publishes it.
    pub fn target(&self, target: &str) -> Result<LatestPose<S>, ClientError> {
        let t = Name::new(target).map_err(ClientError::TargetName)?;
        let name = self
            .name
            .pose_service(&t)
            .map_err(ClientError::TargetName)?;
        let service = match self
            .node
            .service_builder(&name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .open()
        {
            Ok(s) => s,
            Err(PublishSubscribeOpenError::DoesNotExist) => {
                let known = self.targets();
                return Err(ClientError::TargetNotFound {
                    target: target.to_owned(),
                    bus: self.name.to_string(),
                    known: if known.is_empty() {
                        "none".into()
                    } else {
                        known.join(", ")
                    },
                });
            }
            Err(e) => {
                return Err(ClientError::Open {
                    service: name.to_string(),
                    hint: explain::pubsub_open(e),
                    source: e.into(),
                });
            }
        };
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })?;
        let slot_subscriber = self.slot_subscriber(&t)?;
        let event = self.node.service_builder(&name).event().open().map_err(
            |e: EventOpenError| match e {
                // The fusion service creates the event service just
                // after the pose service: caught in between, the target
                // is not there yet (`wait_for_target` retries).
                EventOpenError::DoesNotExist => ClientError::TargetNotFound {
                    target: target.to_owned(),
                    bus: self.name.to_string(),
                    known: "the fusion service is creating it".into(),
                },
                e => ClientError::Open {
                    service: format!("{name} (event)"),
                    hint: explain::event_open(e),
                    source: e.into(),
                },
            },
        )?;
        Ok(LatestPose {
            event,
            service_name: name,
            subscriber,
            slot_subscriber,
            slot: None,
            in_place: false,
            listener: None,
            last: None,
            last_waited: None,
        })
    }

    /// The subscriber of `target`'s latest-value slot; `None` when the
    /// fusion service publishes none (then poses come through the pose
    /// service's subscriber alone).
    fn slot_subscriber(
        &self,
        target: &Name,
    ) -> Result<Option<Subscriber<S, PoseSlot, ()>>, ClientError> {
        let name = self
            .name
            .pose_slot_service(target)
            .map_err(ClientError::TargetName)?;
        let service = match self
            .node
            .service_builder(&name)
            .publish_subscribe::<PoseSlot>()
            .open()
        {
            Ok(s) => s,
            Err(PublishSubscribeOpenError::DoesNotExist) => return Ok(None),
            Err(e) => {
                return Err(ClientError::Open {
                    service: name.to_string(),
                    hint: explain::pubsub_open(e),
                    source: e.into(),
                });
            }
        };
        service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map(Some)
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })
    }

    /// Like [`Bus::target`], but waits up to `timeout` for the target to
    /// appear (a renderer started before the fusion service).
    pub fn wait_for_target(
        &self,
        target: &str,
        timeout: Duration,
    ) -> Result<LatestPose<S>, ClientError> {
        let deadline = now_nanos() + timeout.as_nanos() as u64;
        loop {
            match self.target(target) {
                Err(ClientError::TargetNotFound { .. }) if now_nanos() < deadline => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                other => return other,
            }
        }
    }

    /// Opens the stream of every pose of every target, in order.
    pub fn pose_stream(&self) -> Result<PoseStream<S>, ClientError> {
        let mut stream = self.polled_pose_stream()?;
        stream.listen()?;
        Ok(stream)
    }

    /// Like [`Bus::pose_stream`], for a reader that drains the stream on
    /// its own clock (a monitor): no listener until the first
    /// [`PoseStream::wait`], so the fusion service does not wake this
    /// process for every pose. The stream holds about a second of poses.
    pub fn polled_pose_stream(&self) -> Result<PoseStream<S>, ClientError> {
        let name = self
            .name
            .pose_stream_service()
            .map_err(ClientError::TargetName)?;
        let open_err = |e: PublishSubscribeOpenError| ClientError::Open {
            service: name.to_string(),
            hint: explain::pubsub_open(e),
            source: e.into(),
        };
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .open()
            .map_err(open_err)?;
        let buffer = iceoryx2::service::port_factory::PortFactory::static_config(&service)
            .subscriber_max_buffer_size();
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })?;
        let event = open_event(&self.node, &name)?;
        Ok(PoseStream {
            subscriber,
            event,
            name,
            listener: None,
        })
    }

    /// Opens the bus status published by the fusion service.
    pub fn status(&self) -> Result<StatusReader<S>, ClientError> {
        let name = self
            .name
            .status_service()
            .map_err(ClientError::TargetName)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<BusStatus>()
            .open()
            .map_err(|e| ClientError::Open {
                service: name.to_string(),
                hint: explain::pubsub_open(e),
                source: e.into(),
            })?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })?;
        Ok(StatusReader { subscriber })
    }
}

/// Opens the event service `name`; the fusion service creates it just after
/// the pub-sub service of the same name, so a brief absence is waited out.
fn open_event<S: Service>(
    node: &Node<S>,
    name: &iceoryx2::prelude::ServiceName,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, ClientError> {
    let deadline = now_nanos() + 2_000_000_000;
    loop {
        match node.service_builder(name).event().open() {
            Ok(e) => return Ok(e),
            Err(EventOpenError::DoesNotExist) if now_nanos() < deadline => {
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => {
                return Err(ClientError::Open {
                    service: format!("{name} (event)"),
                    hint: explain::event_open(e),
                    source: e.into(),
                });
            }
        }
    }
}

fn create_listener<S: Service>(
    event: &iceoryx2::service::port_factory::event::PortFactory<S>,
    name: &iceoryx2::prelude::ServiceName,
) -> Result<Listener<S>, ClientError> {
    event
        .listener_builder()
        .create()
        .map_err(|e| ClientError::Port {
            service: format!("{name} (event)"),
            source: e.into(),
        })
}

/// A pose as a reader got it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseReading {
    /// The pose.
    pub pose: Pose,
    /// Its stamps.
    pub header: PoseHeader,
    /// When this reader looked at it (monotonic ns).
    pub t_read_nanos: u64,
}

impl PoseReading {
    /// Time since the physical measurement the pose comes from.
    pub fn age(&self) -> Duration {
        Duration::from_nanos(self.t_read_nanos.saturating_sub(self.header.t_sample_nanos))
    }

    /// The state as the reader should treat it: the fusion service's state,
    /// made `Stale` once the pose is older than its `stale_after_nanos`
    /// (the fusion service may be gone and unable to say so) and `Lost`
    /// a second later.
    pub fn state(&self) -> PoseState {
        let s = self.pose.state();
        let age = self.t_read_nanos.saturating_sub(self.header.t_sample_nanos);
        let stale_after = self.pose.stale_after_nanos;
        match s {
            PoseState::Ok | PoseState::Predicted
                if stale_after > 0 && age > stale_after + 1_000_000_000 =>
            {
                PoseState::Lost
            }
            PoseState::Ok | PoseState::Predicted if stale_after > 0 && age > stale_after => {
                PoseState::Stale
            }
            other => other,
        }
    }

    /// The pose as an isometry: display ← target.
    pub fn isometry(&self) -> Isometry3<f64> {
        self.pose.isometry()
    }

    /// Eye positions in display coordinates for glasses targets: `H·(∓d/2, 0, 0, 1)`
    /// (seed 000 eq. 7–8) with the interocular distance `d` from the
    /// registration. `None` for targets that are not glasses.
    pub fn eyes(&self) -> Option<Eyes> {
        let d = f64::from(self.pose.interocular_m);
        (d > 0.0).then(|| eyes(&self.isometry(), d))
    }
}

/// Left and right eye positions in display coordinates, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eyes {
    /// Left eye.
    pub left: Point3<f64>,
    /// Right eye.
    pub right: Point3<f64>,
}

/// Eye positions of a head frame `H` (origin at the mid-eye point, x towards
/// the right eye) for interocular distance `d`: `H·(∓d/2, 0, 0, 1)`.
pub fn eyes(h: &Isometry3<f64>, d: f64) -> Eyes {
    Eyes {
        left: h * Point3::new(-d / 2.0, 0.0, 0.0),
        right: h * Point3::new(d / 2.0, 0.0, 0.0),
    }
}

/// The latest pose of one target.
pub struct LatestPose<S: Service = ipc::Service> {
    event: iceoryx2::service::port_factory::event::PortFactory<S>,
    service_name: iceoryx2::prelude::ServiceName,
    subscriber: Subscriber<S, Pose, PoseHeader>,
    /// Hands over the fusion service's latest-value slot (and, after a
    /// fusion restart, the new one's).
    slot_subscriber: Option<Subscriber<S, PoseSlot, ()>>,
    /// The slot in hand: read in place, never released while it is good.
    slot: Option<Sample<S, PoseSlot, ()>>,
    /// The last pull took the fast path.
    in_place: bool,
    listener: Option<Listener<S>>,
    last: Option<(PoseHeader, Pose)>,
    last_waited: Option<(u64, u64)>,
}

impl<S: Service> std::fmt::Debug for LatestPose<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LatestPose")
            .field("service", &self.service_name)
            .field("last", &self.last)
            .finish()
    }
}

impl<S: Service> LatestPose<S> {
    /// The newest pose, with its age at this moment; `None` until the first
    /// pose arrives. Reads shared memory only: no system call, no lock, and
    /// never a torn pose. Keeps the last pose when nothing new came.
    pub fn latest(&mut self) -> Option<PoseReading> {
        self.pull();
        self.last.map(|(header, pose)| PoseReading {
            pose,
            header,
            t_read_nanos: now_nanos(),
        })
    }

    /// Takes the newest pose into `last`; true when it is a new one.
    ///
    /// The fast path (issue 13) reads the slot in hand: a few cache lines,
    /// no iceoryx2 call. Only when that slot is missing, empty, closed or
    /// its pose has gone stale (a fusion service that died or restarted,
    /// a silent driver) does it ask iceoryx2: for a newer slot, and for
    /// the pose service's newest sample (a fusion service without slots,
    /// or a pose published before the slot reached this reader).
    #[inline]
    fn pull(&mut self) -> bool {
        if let Some(got) = self.read_slot(true) {
            self.in_place = true;
            return got;
        }
        self.pull_slow()
    }

    /// [`Self::pull`] off its fast path; kept out of line so the fast path
    /// is a few instructions in the caller (its code pages are cold too).
    #[cold]
    #[inline(never)]
    fn pull_slow(&mut self) -> bool {
        self.in_place = false;
        let mut got = false;
        if let Some(sub) = &self.slot_subscriber {
            // The old slot is released only once a newer one is in hand.
            while let Ok(Some(sample)) = sub.receive() {
                self.slot = Some(sample);
            }
        }
        if let Some(g) = self.read_slot(false) {
            got = g;
        }
        // Drain: with a buffer of one this is at most the newest sample, but
        // a publisher that restarted may leave one more.
        while let Ok(Some(sample)) = self.subscriber.receive() {
            got |= self.take(*sample.user_header(), *sample.payload());
        }
        got
    }

    /// Reads the slot in hand into `last`. `Some(new)` when it held a pose
    /// and, if `only_fresh`, that pose is fresh and its writer runs;
    /// `None` sends [`Self::pull`] down its slow path.
    #[inline]
    fn read_slot(&mut self, only_fresh: bool) -> Option<bool> {
        let sample = self.slot.as_ref()?;
        let at: *const PoseSlot = sample.payload();
        // SAFETY: the sample keeps the fusion service's data segment mapped
        // while this reader holds it; `slot::read` only loads from it.
        let SlotRead::Pose { header, pose, open } = (unsafe { slot::read(at) }) else {
            return None;
        };
        let fresh = open
            && matches!(pose.state(), PoseState::Ok | PoseState::Predicted)
            && (pose.stale_after_nanos == 0
                || now_nanos().saturating_sub(header.t_sample_nanos) <= pose.stale_after_nanos);
        let got = self.take(header, pose);
        (fresh || !only_fresh).then_some(got)
    }

    /// Keeps `(header, pose)` if it is newer than the pose in `last` (a
    /// later session, or a later pose of the same one); true if it was.
    #[inline]
    fn take(&mut self, header: PoseHeader, pose: Pose) -> bool {
        let key = |h: &PoseHeader| (h.fusion_session, h.seq);
        if self.last.is_some_and(|(h, _)| key(&h) >= key(&header)) {
            return false;
        }
        self.last = Some((header, pose));
        true
    }

    /// True when the last [`Self::latest`] read the fusion service's
    /// latest-value slot in place, the fast path that touches no iceoryx2
    /// state (false before the slot reached this reader, or while the pose
    /// is stale or its fusion service gone). For tests and diagnostics.
    pub fn reads_in_place(&self) -> bool {
        self.in_place
    }

    /// Blocks until a pose newer than the one the previous call returned
    /// arrives, or `timeout` passes (`Ok(None)`). Sleeps in the kernel while
    /// waiting.
    pub fn wait_for_update(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<PoseReading>, ClientError> {
        if self.listener.is_none() {
            // Created on first use only: every listener costs the fusion
            // service a wake-up per pose, readers that poll should not pay it.
            let listener =
                self.event
                    .listener_builder()
                    .create()
                    .map_err(|e| ClientError::Port {
                        service: format!("{} (event)", self.service_name),
                        source: e.into(),
                    })?;
            self.listener = Some(listener);
        }
        let deadline = now_nanos() + timeout.as_nanos() as u64;
        loop {
            // One read: the pose returned is the pose remembered as
            // returned (reading again could take a newer one in between,
            // which the next call would then return a second time).
            self.pull();
            if let Some((header, pose)) = self.last {
                let key = (header.fusion_session, header.seq);
                if self.last_waited != Some(key) {
                    self.last_waited = Some(key);
                    return Ok(Some(PoseReading {
                        pose,
                        header,
                        t_read_nanos: now_nanos(),
                    }));
                }
            }
            let now = now_nanos();
            if now >= deadline {
                return Ok(None);
            }
            let Some(listener) = &self.listener else {
                return Ok(None);
            };
            timed_wait(listener, Duration::from_nanos(deadline - now))?;
        }
    }
}

/// Waits on `listener` until it is notified or `timeout` passes. A signal
/// the process handles interrupts the wait (EINTR); that is not an error of
/// the bus, so the loop above simply looks again and waits for the rest of
/// its deadline.
fn timed_wait<S: Service>(listener: &Listener<S>, timeout: Duration) -> Result<(), ClientError> {
    match listener.timed_wait(|_| {}, timeout) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(ClientError::Wait(e)),
    }
}

/// Every pose of every target, in publication order.
pub struct PoseStream<S: Service = ipc::Service> {
    subscriber: Subscriber<S, Pose, PoseHeader>,
    event: iceoryx2::service::port_factory::event::PortFactory<S>,
    name: iceoryx2::prelude::ServiceName,
    listener: Option<Listener<S>>,
}

impl<S: Service> std::fmt::Debug for PoseStream<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseStream").finish()
    }
}

impl<S: Service> PoseStream<S> {
    /// The next pose if one is waiting (no blocking).
    pub fn try_next(&mut self) -> Option<PoseReading> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Some(PoseReading {
                pose: *s.payload(),
                header: *s.user_header(),
                t_read_nanos: now_nanos(),
            }),
            _ => None,
        }
    }

    /// Sleeps until a pose may be waiting or `timeout` passes (a signal the
    /// process handles ends the sleep early, without an error).
    pub fn wait(&mut self, timeout: Duration) -> Result<(), ClientError> {
        let listener = self.listen()?;
        timed_wait(listener, timeout)
    }

    fn listen(&mut self) -> Result<&Listener<S>, ClientError> {
        match &mut self.listener {
            Some(l) => Ok(l),
            empty => Ok(empty.insert(create_listener(&self.event, &self.name)?)),
        }
    }

    /// The next pose, waiting up to `timeout`.
    pub fn next(&mut self, timeout: Duration) -> Result<Option<PoseReading>, ClientError> {
        if let Some(r) = self.try_next() {
            return Ok(Some(r));
        }
        self.wait(timeout)?;
        Ok(self.try_next())
    }
}

/// The bus status snapshot.
pub struct StatusReader<S: Service = ipc::Service> {
    subscriber: Subscriber<S, BusStatus, ()>,
}

impl<S: Service> std::fmt::Debug for StatusReader<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatusReader").finish()
    }
}

impl<S: Service> StatusReader<S> {
    /// The newest snapshot, if one arrived since the last call.
    pub fn try_latest(&mut self) -> Option<Box<BusStatus>> {
        let mut last = None;
        while let Ok(Some(s)) = self.subscriber.receive() {
            last = Some(Box::new(*s.payload()));
        }
        last
    }

    /// The newest snapshot, waiting up to `timeout` for one.
    pub fn latest(&mut self, timeout: Duration) -> Option<Box<BusStatus>> {
        let deadline = now_nanos() + timeout.as_nanos() as u64;
        loop {
            if let Some(s) = self.try_latest() {
                return Some(s);
            }
            if now_nanos() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn eyes_are_half_the_interocular_distance_along_head_x() {
        // Head 0.6 m in front of the screen, turned 90° left (about +y).
        let h = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.6),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2),
        );
        let e = eyes(&h, 0.064);
        // Head x now points to display -z.
        assert!((e.left - Point3::new(0.0, 0.0, 0.632)).norm() < 1e-12);
        assert!((e.right - Point3::new(0.0, 0.0, 0.568)).norm() < 1e-12);
        assert!(((e.left - e.right).norm() - 0.064).abs() < 1e-12);
    }

    fn reading(state: PoseState, stale_after: u64, age: u64) -> PoseReading {
        let mut pose = Pose::empty(Name::new("t").unwrap());
        pose.state = state as u32;
        pose.stale_after_nanos = stale_after;
        let header = PoseHeader {
            t_sample_nanos: 1_000,
            ..PoseHeader::default()
        };
        PoseReading {
            pose,
            header,
            t_read_nanos: 1_000 + age,
        }
    }

    #[test]
    fn state_turns_stale_then_lost_with_age() {
        assert_eq!(reading(PoseState::Ok, 10_000, 5_000).state(), PoseState::Ok);
        assert_eq!(
            reading(PoseState::Ok, 10_000, 10_001).state(),
            PoseState::Stale
        );
        assert_eq!(
            reading(PoseState::Ok, 10_000, 1_000_010_001).state(),
            PoseState::Lost
        );
        assert_eq!(
            reading(PoseState::Stale, 10_000, 5).state(),
            PoseState::Stale
        );
        assert_eq!(
            reading(PoseState::Ok, 10_000, 5_000).age(),
            Duration::from_nanos(5_000)
        );
    }

    /// Issue 12: a missing target printed `TargetNotFound { target: .. }`
    /// (the example's `main` returned the error, which prints its Debug);
    /// `{e}` and `{e:#}` say what is wrong and what to do.
    #[test]
    fn a_missing_target_prints_its_message_and_an_invalid_bus_its_cause() {
        let bus_name = format!("t-clerr-{}", std::process::id());
        let bus = Bus::<iceoryx2::prelude::local::Service>::join(&bus_name, "client").unwrap();
        let e = bus.target("head").unwrap_err();
        let (plain, alt) = (format!("{e}"), format!("{e:#}"));
        assert!(matches!(e, ClientError::TargetNotFound { .. }), "{e:?}");
        assert!(
            plain.starts_with(&format!(
                "target \"head\" is not published on bus {bus_name} (targets there now: none)"
            )),
            "{plain}"
        );
        assert!(plain.contains("is the fusion service running"), "{plain}");
        assert!(
            !alt.contains("TargetNotFound") && !alt.contains('{'),
            "{alt}"
        );
        assert_eq!(plain, alt, "no cause to add");

        // The cause is kept as the error's source, not flattened into a string.
        let e = Bus::<iceoryx2::prelude::local::Service>::join("no spaces", "client").unwrap_err();
        assert!(matches!(e, ClientError::Bus(_)), "{e:?}");
        let source = std::error::Error::source(&e).expect("a source").to_string();
        assert!(source.contains("' '"), "{source}");
        assert_eq!(e.to_string(), "invalid bus name");
        assert_eq!(format!("{e:#}"), format!("invalid bus name: {source}"));
    }

    #[test]
    fn eyes_only_for_glasses() {
        let mut r = reading(PoseState::Ok, 1, 0);
        assert!(r.eyes().is_none());
        r.pose.interocular_m = 0.063;
        let e = r.eyes().unwrap();
        assert!(((e.right - e.left).norm() - 0.063).abs() < 1e-6);
    }
}
