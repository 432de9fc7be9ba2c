//! Joining the bus and publishing raw samples with their stamps.

use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{NodeBuilder, NodeName, SignalHandlingMode};
use iceoryx2::service::Service;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use trackbus_schema::{
    BusName, BusStatus, ClockDomain, Name, RawHeader, RawSample, explain, now_nanos,
};

use crate::shutdown::Shutdown;

/// Why a process cannot join a bus.
#[derive(Debug, thiserror::Error)]
pub enum JoinError {
    /// iceoryx2 could not create a node (permissions, full disk).
    #[error(
        "cannot join bus {bus}: iceoryx2 node creation failed ({detail}); all processes of a bus must run as the same user"
    )]
    Node {
        /// The bus.
        bus: String,
        /// iceoryx2's error.
        detail: String,
    },
}

/// Creates this process's node on `bus`, named `node_name` (for example
/// `driver/<device>`), with iceoryx2's own signal handling off: trackbus
/// processes handle SIGINT/SIGTERM through [`Shutdown`].
pub fn join<S: Service>(bus: &BusName, node_name: &str) -> Result<Node<S>, JoinError> {
    let fail = |detail: String| JoinError::Node {
        bus: bus.to_string(),
        detail,
    };
    let name = NodeName::new(node_name).map_err(|e| fail(format!("{e:?}")))?;
    NodeBuilder::new()
        .name(&name)
        .config(&bus.iceoryx_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| fail(format!("{e:?}")))
}

/// The node name of the driver for `device`.
pub fn driver_node_name(device: &Name) -> String {
    format!("driver/{device}")
}

/// Why a driver cannot publish on the raw service.
#[derive(Debug, thiserror::Error)]
pub enum OpenRawError {
    /// The raw service exists but cannot be opened.
    #[error("cannot open {service}: {hint}")]
    Open {
        /// The service.
        service: String,
        /// What it means.
        hint: &'static str,
        /// iceoryx2's error.
        #[source]
        source: PublishSubscribeOpenError,
    },
    /// The raw event service cannot be opened.
    #[error("cannot open the event service {service}: {hint}")]
    Event {
        /// The service.
        service: String,
        /// What it means.
        hint: &'static str,
        /// iceoryx2's error.
        #[source]
        source: EventOpenError,
    },
    /// No more publishers fit on the raw service.
    #[error(
        "{service} has no room for another driver even after cleaning dead ones; raise [fusion] spare_devices in lab.toml and restart the fusion service"
    )]
    Full {
        /// The service.
        service: String,
    },
    /// The publisher or notifier could not be created.
    #[error("cannot create a publisher on {service}: {detail}")]
    Port {
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A stop was requested while waiting for the fusion service.
    #[error("stopped while waiting for the fusion service")]
    Stopped,
}

/// Why one sample could not be published. The sample is lost, but its
/// sequence number was used, so the fusion service counts the loss.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// No shared-memory chunk was free.
    #[error("cannot loan a sample: {0}")]
    Loan(String),
    /// Delivery failed.
    #[error("cannot send a sample: {0}")]
    Send(String),
}

/// The stamps a driver knows when it has a sample in hand.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stamps {
    /// Best estimate of the physical measurement time.
    pub t_sample_nanos: u64,
    /// When the bytes arrived at the driver.
    pub t_read_nanos: u64,
    /// Estimated wire transit time, ns.
    pub transit_nanos: u64,
    /// The device's own clock for the sample, ns (0 if none).
    pub t_device_nanos: u64,
}

impl Stamps {
    /// Stamps for a sample measured and read just now.
    pub fn now() -> Self {
        let t = now_nanos();
        Self {
            t_sample_nanos: t,
            t_read_nanos: t,
            transit_nanos: 0,
            t_device_nanos: 0,
        }
    }
}

/// Counters of a [`RawPublisher`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PublishCounters {
    /// Samples handed to the bus.
    pub published: u64,
    /// Samples that could not be handed to the bus.
    pub failed: u64,
    /// Sequence numbers skipped on purpose (samples lost before the driver).
    pub skipped: u64,
}

/// How long [`RawPublisher::open`] waits for the status service while a
/// fusion service holds the bus (it creates the status last, a moment after
/// the raw service). Without a fusion service (a test's tap on the raw
/// service) the status is looked for once: a driver never waits for it.
const STATUS_WAIT: Duration = Duration::from_secs(1);

/// A driver's publisher on `<bus>/v1/raw`: numbers and stamps every sample,
/// and wakes the fusion service.
pub struct RawPublisher<S: Service> {
    publisher: Publisher<S, RawSample, RawHeader>,
    notifier: Notifier<S>,
    template: RawHeader,
    counters: PublishCounters,
    pending_wake: bool,
    status: Option<Subscriber<S, BusStatus, ()>>,
    lost_on_bus: Option<u64>,
    /// The driver's newest warning on the bus, for `trackbus status`.
    _report: crate::report::DriverReporter,
}

impl<S: Service> std::fmt::Debug for RawPublisher<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawPublisher")
            .field("device", &self.template.device)
            .field("session", &self.template.session)
            .field("seq", &self.template.seq)
            .field("counters", &self.counters)
            .finish()
    }
}

impl<S: Service> RawPublisher<S> {
    /// Opens the raw service of `bus` for `device`. The fusion service creates
    /// it; when it does not exist yet this waits (saying so once) until it
    /// does or `shutdown` is triggered.
    pub fn open(
        node: &Node<S>,
        bus: &BusName,
        device: Name,
        period_nanos: u64,
        shutdown: &Shutdown,
    ) -> Result<Self, OpenRawError> {
        let name = bus.raw_service().map_err(|e| OpenRawError::Port {
            service: "raw".into(),
            detail: e.to_string(),
        })?;
        let service_str = name.to_string();
        // Reported from the start: while it waits for the fusion service
        // too, and whatever keeps it from connecting to its device.
        let report = crate::report::DriverReporter::start(bus, device);
        let mut last_said: Option<Instant> = None;
        let mut transient_until: Option<Instant> = None;
        let service = loop {
            match node
                .service_builder(&name)
                .publish_subscribe::<RawSample>()
                .user_header::<RawHeader>()
                .open()
            {
                Ok(s) => break s,
                // Not there yet: the fusion service is starting or
                // restarting. Keep waiting, saying so every 10 s.
                Err(PublishSubscribeOpenError::DoesNotExist)
                | Err(PublishSubscribeOpenError::IsMarkedForDestruction) => {
                    if last_said.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
                        tracing::info!(service = %service_str, "waiting for the fusion service to create the raw service");
                        last_said = Some(Instant::now());
                    }
                    if !shutdown.sleep(Duration::from_millis(50)) {
                        return Err(OpenRawError::Stopped);
                    }
                }
                // Caught half-way through its creation: retry for a while.
                Err(
                    PublishSubscribeOpenError::ServiceInCorruptedState
                    | PublishSubscribeOpenError::HangsInCreation
                    | PublishSubscribeOpenError::InternalFailure,
                ) if *transient_until
                    .get_or_insert_with(|| Instant::now() + Duration::from_secs(10))
                    > Instant::now() =>
                {
                    if !shutdown.sleep(Duration::from_millis(20)) {
                        return Err(OpenRawError::Stopped);
                    }
                }
                Err(source) => {
                    return Err(OpenRawError::Open {
                        service: service_str,
                        hint: explain::pubsub_open(source),
                        source,
                    });
                }
            }
        };
        // The fusion service creates the event service right after the
        // pub-sub one: give it a moment.
        let deadline = Instant::now() + Duration::from_secs(10);
        let event = loop {
            match node.service_builder(&name).event().open() {
                Ok(e) => break e,
                Err(EventOpenError::DoesNotExist) if Instant::now() < deadline => {
                    if !shutdown.sleep(Duration::from_millis(10)) {
                        return Err(OpenRawError::Stopped);
                    }
                }
                Err(source) => {
                    return Err(OpenRawError::Event {
                        service: service_str.clone(),
                        hint: explain::event_open(source),
                        source,
                    });
                }
            }
        };
        let publisher = {
            let mut attempt = 0;
            loop {
                match service.publisher_builder().create() {
                    Ok(p) => break p,
                    Err(PublisherCreateError::ExceedsMaxSupportedPublishers) if attempt < 20 => {
                        // A crashed driver may still hold a slot: clean dead
                        // nodes and retry (the iceoryx2 FAQ recipe).
                        attempt += 1;
                        node.try_cleanup_dead_nodes();
                        if !shutdown.sleep(Duration::from_millis(50)) {
                            return Err(OpenRawError::Stopped);
                        }
                    }
                    Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                        return Err(OpenRawError::Full {
                            service: service_str,
                        });
                    }
                    Err(e) => {
                        return Err(OpenRawError::Port {
                            service: service_str,
                            detail: format!("{e:?}"),
                        });
                    }
                }
            }
        };
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| OpenRawError::Port {
                service: service_str.clone(),
                detail: format!("{e:?}"),
            })?;
        let mut template = RawHeader::new(device);
        template.session = now_nanos();
        template.driver_pid = std::process::id();
        template.period_nanos = period_nanos;
        template.clock = ClockDomain::LOCAL.0;
        Ok(Self {
            publisher,
            notifier,
            template,
            counters: PublishCounters::default(),
            pending_wake: false,
            status: open_status(node, bus, shutdown),
            lost_on_bus: None,
            _report: report,
        })
    }

    /// Publishes one sample: gives it the next sequence number, stamps
    /// `t_publish` just before it is sent, and wakes the fusion service.
    /// Returns the sequence number used.
    pub fn publish(&mut self, stamps: Stamps, sample: &RawSample) -> Result<u64, PublishError> {
        let seq = self.publish_deferred(stamps, sample)?;
        self.wake();
        Ok(seq)
    }

    /// Like [`RawPublisher::publish`] but without waking the fusion service:
    /// for several samples that arrived together (one serial read holding
    /// records of several stations), publish each deferred, then call
    /// [`RawPublisher::wake`] once. A wake-up costs far more than a sample.
    pub fn publish_deferred(
        &mut self,
        stamps: Stamps,
        sample: &RawSample,
    ) -> Result<u64, PublishError> {
        let seq = self.template.seq;
        self.template.seq += 1;
        let result = self.send(seq, stamps, sample);
        match result {
            Ok(()) => {
                self.counters.published += 1;
                self.pending_wake = true;
            }
            Err(_) => self.counters.failed += 1,
        }
        result.map(|()| seq)
    }

    /// Wakes the fusion service if samples were published since the last wake.
    pub fn wake(&mut self) {
        if self.pending_wake {
            self.pending_wake = false;
            // A failed wake-up only delays the samples until the fusion
            // service's next wake-up; they are not lost.
            let _ = self.notifier.notify();
        }
    }

    fn send(&mut self, seq: u64, stamps: Stamps, sample: &RawSample) -> Result<(), PublishError> {
        let mut chunk = self
            .publisher
            .loan_uninit()
            .map_err(|e| PublishError::Loan(format!("{e:?}")))?;
        let header = chunk.user_header_mut();
        *header = self.template;
        header.seq = seq;
        header.t_sample_nanos = stamps.t_sample_nanos;
        header.t_read_nanos = stamps.t_read_nanos;
        header.transit_nanos = stamps.transit_nanos;
        header.t_device_nanos = stamps.t_device_nanos;
        let mut chunk = chunk.write_payload(*sample);
        chunk.user_header_mut().t_publish_nanos = now_nanos();
        chunk
            .send()
            .map_err(|e| PublishError::Send(format!("{e:?}")))?;
        Ok(())
    }

    /// Uses up `n` sequence numbers without publishing: for samples the device
    /// lost before they reached the driver, so the fusion service counts them.
    pub fn skip(&mut self, n: u64) {
        self.template.seq += n;
        self.counters.skipped += n;
    }

    /// The next sequence number.
    pub fn next_seq(&self) -> u64 {
        self.template.seq
    }

    /// This driver's session id.
    pub fn session(&self) -> u64 {
        self.template.session
    }

    /// Changes the nominal period announced with each sample.
    pub fn set_period_nanos(&mut self, period_nanos: u64) {
        self.template.period_nanos = period_nanos;
    }

    /// Counters so far.
    pub fn counters(&self) -> PublishCounters {
        self.counters
    }

    /// Samples of this driver session that never reached the fusion service
    /// (its raw queue overflowed, or they were lost between the two), as the
    /// fusion service counts them from the sequence numbers: read from the
    /// bus status, for the driver's summary line. `None` while there is no
    /// status (no fusion service) or it does not list this session yet.
    /// Call it about once a second, not per sample.
    pub fn lost_on_bus(&mut self) -> Option<u64> {
        let status = self.status.as_ref()?;
        let mut newest = None;
        while let Ok(Some(s)) = status.receive() {
            newest = Some(s);
        }
        if let Some(s) = newest {
            self.lost_on_bus = s
                .devices()
                .iter()
                .find(|d| d.device == self.template.device && d.session == self.template.session)
                .map(|d| d.dropped);
        }
        self.lost_on_bus
    }
}

/// The status service's subscriber for [`RawPublisher::lost_on_bus`],
/// waiting up to [`STATUS_WAIT`] for it while a fusion service holds the bus;
/// `None` when it does not come (the
/// driver works without it, its summary then has no bus losses).
fn open_status<S: Service>(
    node: &Node<S>,
    bus: &BusName,
    shutdown: &Shutdown,
) -> Option<Subscriber<S, BusStatus, ()>> {
    let name = bus.status_service().ok()?;
    let fusion_running = bus
        .fusion_owner_service()
        .ok()
        .is_some_and(|owner| node.service_builder(&owner).event().open().is_ok());
    let wait = if fusion_running {
        STATUS_WAIT
    } else {
        Duration::ZERO
    };
    let deadline = Instant::now() + wait;
    loop {
        match node
            .service_builder(&name)
            .publish_subscribe::<BusStatus>()
            .open()
        {
            Ok(service) => return service.subscriber_builder().buffer_size(1).create().ok(),
            Err(PublishSubscribeOpenError::DoesNotExist) if Instant::now() < deadline => {
                if !shutdown.sleep(Duration::from_millis(20)) {
                    return None;
                }
            }
            Err(e) => {
                tracing::debug!(
                    "the bus status cannot be read ({e:?}): no bus losses in the summary"
                );
                return None;
            }
        }
    }
}

/// The ground-truth publisher of a simulated device: what the sim tracker,
/// the simulated camera and the simulated base station publish on
/// `<bus>/v1/truth/<device>` for tests and `trackbus eval` to compare with.
pub type TruthPublisher<S> = Publisher<S, RawSample, RawHeader>;

/// Why a simulated device cannot publish its ground truth.
#[derive(Debug, thiserror::Error)]
pub enum OpenTruthError {
    /// The device id makes no valid service name.
    #[error("no truth service for this device: {0}")]
    Name(#[from] trackbus_schema::NameError),
    /// The truth service cannot be opened or created.
    #[error("cannot open {service}: {hint}")]
    Open {
        /// The service.
        service: String,
        /// What it means.
        hint: &'static str,
    },
    /// The service is there but refuses another publisher.
    #[error("cannot publish ground truth on {service}")]
    Publisher {
        /// The service.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: PublisherCreateError,
    },
}

/// Opens (or creates) the ground-truth service of `device` with the QoS
/// every simulated device uses, and a publisher on it.
pub fn open_truth<S: Service>(
    node: &Node<S>,
    bus: &BusName,
    device: &Name,
) -> Result<TruthPublisher<S>, OpenTruthError> {
    let name = bus.truth_service(device)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<RawSample>()
        .user_header::<RawHeader>()
        .max_publishers(2)
        .max_subscribers(8)
        .subscriber_max_buffer_size(1024)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| OpenTruthError::Open {
            service: name.to_string(),
            hint: explain::pubsub_open_or_create(e),
        })?;
    service
        .publisher_builder()
        .create()
        .map_err(|source| OpenTruthError::Publisher {
            service: name.to_string(),
            source,
        })
}
