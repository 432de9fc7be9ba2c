//! The connection to a VRPN server, as a VRPN client makes it: TCP-only
//! (`tcp://`) or VRPN's default UDP lob with a TCP call-back; the cookie
//! exchange; sender, type and UDP descriptions; the receive loop over TCP and
//! UDP; pings and pongs; and reconnecting with backoff when anything goes
//! wrong. Poses go to a [`Sink`]; the driver's sink publishes them on the bus.
//!
//! One thread, blocking sockets and `poll(2)`: a report is handled as soon
//! as it arrives, with no thread hop and no busy wait.

use std::convert::Infallible;
use std::io::{self, Read, Write};
use std::net::{
    IpAddr, Ipv4Addr, SocketAddr, SocketAddrV4, TcpListener, TcpStream, ToSocketAddrs, UdpSocket,
};
use std::os::fd::AsRawFd;
use std::time::Duration;

use trackbus_schema::{Pose6, UNIT_QUATERNION_TOLERANCE, now_nanos};
use trackbus_support::lab::vrpn::{AddressError, TrackerAddress, VrpnOptions, VrpnTransport};
use trackbus_support::publish::Stamps;
use trackbus_support::{Backoff, Shutdown};

use crate::codec::{
    self, CONTROL_SENDER, CONTROL_TYPES, CookieError, Dispatcher, Frame, FrameError, Message,
    PayloadError, PosQuat, SENDER_DESCRIPTION, StreamBuffer, SystemMessage, TYPE_DESCRIPTION,
    Timeval,
};
use crate::timing::{Channel, ClockMap, ExcessWindow, Order, SensorOrder, StartupReorder};

/// How often the lob is re-sent while waiting for the server's call-back.
const LOB_RESEND_NANOS: u64 = 1_000_000_000;
/// How often the sink gets a [`Sink::tick`] at least.
const TICK_NANOS: u64 = 100_000_000;
/// A session that stayed up this long resets the backoff.
const HEALTHY_NANOS: u64 = 5_000_000_000;
/// Connected this long with no report of the wanted device: say why.
const NO_DATA_WARN_NANOS: u64 = 3_000_000_000;
/// A repeated connect failure is logged at warn level again after this long.
const REWARN_NANOS: u64 = 30_000_000_000;

/// Sender ids this client registers (and describes to the server).
const OUR_TRACKER: i32 = 1;
/// Type ids this client registers, in order.
const OUR_TYPES: [&str; 10] = [
    CONTROL_TYPES[0],
    CONTROL_TYPES[1],
    CONTROL_TYPES[2],
    CONTROL_TYPES[3],
    codec::PING,
    codec::PONG,
    codec::TEXT,
    codec::POS_QUAT,
    codec::VELOCITY,
    codec::ACCELERATION,
];
const OUR_PING: i32 = 4;
const OUR_PONG: i32 = 5;

/// Everything the client needs to know, validated.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Server and device.
    pub address: TrackerAddress,
    /// `Some`: publish only the sensors whose entry is true.
    pub sensors: Option<Vec<bool>>,
    /// Local interface for UDP mode.
    pub bind: Option<Ipv4Addr>,
    /// One connection attempt, ns.
    pub connect_timeout_nanos: u64,
    /// First reconnect delay, ns.
    pub retry_initial_nanos: u64,
    /// Longest reconnect delay, ns.
    pub retry_max_nanos: u64,
    /// Ping period, ns.
    pub ping_interval_nanos: u64,
    /// Silence after which the connection is dropped, ns.
    pub stall_timeout_nanos: u64,
    /// Start-up reorder window in UDP mode, ns.
    pub startup_reorder_nanos: u64,
}

const MS: u64 = 1_000_000;

impl ClientConfig {
    /// The configuration for checked options.
    pub fn from_options(o: &VrpnOptions) -> Result<Self, AddressError> {
        let sensors = o.sensors.as_ref().map(|list| {
            let mut v = vec![false; list.iter().copied().max().map_or(0, usize::from) + 1];
            for s in list {
                v[usize::from(*s)] = true;
            }
            v
        });
        Ok(Self {
            address: o.address()?,
            sensors,
            bind: o.bind,
            connect_timeout_nanos: o.connect_timeout_ms * MS,
            retry_initial_nanos: o.retry_initial_ms * MS,
            retry_max_nanos: o.retry_max_ms * MS,
            ping_interval_nanos: o.ping_interval_ms * MS,
            stall_timeout_nanos: o.stall_timeout_ms * MS,
            startup_reorder_nanos: o.startup_reorder_ms * MS,
        })
    }

    fn wants(&self, sensor: u16) -> bool {
        self.sensors
            .as_ref()
            .is_none_or(|v| v.get(usize::from(sensor)).copied().unwrap_or(false))
    }
}

/// One pose ready for the bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Sensor of the device (the tracker's sensor number).
    pub sensor: u16,
    /// The pose, quaternion `[w, x, y, z]`.
    pub pose: Pose6,
    /// Stamps: `t_device` is the server's wall clock, `t_read` the arrival,
    /// `t_sample` the server time mapped to this host's clock.
    pub stamps: Stamps,
    /// Where it came from.
    pub channel: Channel,
}

/// Where the client delivers what it receives.
pub trait Sink {
    /// A pose, in order for its sensor, from a well-formed message.
    fn pose(&mut self, sample: &PoseSample);
    /// Called after the poses of one read (one TCP read, one datagram, or
    /// the release of the start-up window) were delivered: the place to wake
    /// the consumer once for all of them.
    fn flush(&mut self) {}
    /// Called at least every 100 ms, connected or not: the place for the
    /// summary line.
    fn tick(&mut self, _stats: &mut Stats) {}
}

/// State of the link to the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Link {
    /// Not connected, waiting to retry.
    #[default]
    Down,
    /// A connection attempt is under way.
    Connecting,
    /// Connected: cookies exchanged.
    Up,
}

impl Link {
    /// Name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Down => "down",
            Self::Connecting => "connecting",
            Self::Up => "up",
        }
    }
}

/// Counters of a client; totals since it started.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    /// The link now.
    pub link: Link,
    /// Poses delivered to the sink.
    pub poses: u64,
    /// Of which arrived over UDP.
    pub poses_udp: u64,
    /// Velocity reports of the device (decoded and checked; not published).
    pub velocity: u64,
    /// Acceleration reports of the device (decoded and checked; not published).
    pub acceleration: u64,
    /// Protocol errors: bad cookie, malformed, oversized or truncated
    /// messages, bad payloads. Each one closed the connection.
    pub errors: u64,
    /// Times the server-clock mapping was re-anchored because the server's
    /// clock jumped by more than a second.
    pub resyncs: u64,
    /// Connections made after the first one (recoveries).
    pub reconnects: u64,
    /// Connection attempts that failed.
    pub failed_attempts: u64,
    /// Poses dropped because a newer pose of the same sensor was already
    /// published.
    pub late: u64,
    /// Poses dropped because a value is NaN/infinite or the quaternion is
    /// not unit length.
    pub invalid: u64,
    /// Poses of sensors not selected by `sensors` (or above 65535).
    pub filtered: u64,
    /// Well-formed messages for other devices or of types not used.
    pub ignored: u64,
    /// Datagrams from hosts other than the server, dropped.
    pub foreign_datagrams: u64,
    /// Server pings answered with a pong.
    pub pings_answered: u64,
    /// Pongs received for this client's pings.
    pub pongs: u64,
    /// Round trip of the newest answered ping.
    pub rtt_nanos: Option<u64>,
    /// Bit `i` set when sensor `i` (< 64) delivered a pose.
    pub sensors_seen: u64,
    /// Excess delays for the clock-mapping quality of the current window.
    pub excess: ExcessWindow,
    /// The server's VRPN version, once connected.
    pub server_version: Option<String>,
    /// The most recent reason the connection ended or failed.
    pub last_error: Option<String>,
}

/// Why a connection attempt failed or a connection ended.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The host name does not resolve to an IPv4 address.
    #[error("cannot resolve {host:?} to an IPv4 address")]
    Resolve {
        /// The host.
        host: String,
        /// The resolver's error, if any.
        #[source]
        source: Option<io::Error>,
    },
    /// A socket operation failed.
    #[error("{what}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// UDP mode: the server never called back.
    #[error("no call-back from the server within {ms} ms of the UDP lob to port {port}{hint}")]
    NoCallback {
        /// How long was waited.
        ms: u64,
        /// The server's UDP port.
        port: u16,
        /// What it probably means.
        hint: &'static str,
    },
    /// The server did not send its cookie in time.
    #[error("no cookie from the server within {ms} ms")]
    CookieTimeout {
        /// How long was waited.
        ms: u64,
    },
    /// The server's cookie was refused.
    #[error("bad cookie")]
    Cookie(#[source] CookieError),
    /// The server closed the connection before its cookie was complete.
    #[error("the server closed the connection during the cookie exchange after {have} of 24 bytes")]
    CookieTruncated {
        /// Bytes received.
        have: usize,
    },
    /// A message could not be framed.
    #[error("bad message framing on {channel}")]
    Frame {
        /// `TCP` or `UDP`.
        channel: &'static str,
        /// What is wrong.
        #[source]
        source: FrameError,
    },
    /// A message had a bad payload.
    #[error("bad message on {channel}")]
    Payload {
        /// `TCP` or `UDP`.
        channel: &'static str,
        /// What is wrong.
        #[source]
        source: PayloadError,
    },
    /// The server closed the connection between messages.
    #[error("the server closed the connection")]
    Closed,
    /// Nothing arrived for too long.
    #[error("nothing from the server for {ms} ms (not even a pong)")]
    Stalled {
        /// The stall timeout.
        ms: u64,
    },
    /// A stop was requested.
    #[error("stopped")]
    Stopped,
}

impl SessionError {
    /// True for violations of the VRPN protocol by the server.
    pub fn is_protocol(&self) -> bool {
        match self {
            Self::Cookie(_) | Self::Frame { .. } | Self::Payload { .. } => true,
            // Hanging up before saying anything is not a protocol error; a
            // cut-off cookie is.
            Self::CookieTruncated { have } => *have > 0,
            _ => false,
        }
    }

    /// The error for `what` failing; `what` becomes a `String` only if it
    /// does (this is built on every receive-loop pass).
    fn io<W: Into<String>>(what: W) -> impl FnOnce(io::Error) -> Self {
        move |source| Self::Io {
            what: what.into(),
            source,
        }
    }
}

/// `error: cause: cause` on one line.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s.push_str(": ");
        s.push_str(&c.to_string());
        src = c.source();
    }
    s
}

fn channel_name(c: Channel) -> &'static str {
    match c {
        Channel::Tcp => "TCP",
        Channel::Udp => "UDP",
    }
}

// ---------------------------------------------------------------- poll

struct Ready {
    tcp: bool,
    udp: bool,
}

/// Waits until `a` or `b` is readable, or `timeout_nanos` pass.
fn wait_readable(
    a: &impl AsRawFd,
    b: Option<&impl AsRawFd>,
    timeout_nanos: u64,
) -> io::Result<Ready> {
    let ev = libc::POLLIN;
    let mut fds = [
        libc::pollfd {
            fd: a.as_raw_fd(),
            events: ev,
            revents: 0,
        },
        libc::pollfd {
            fd: b.map_or(-1, |b| b.as_raw_fd()),
            events: ev,
            revents: 0,
        },
    ];
    let n: libc::nfds_t = if b.is_some() { 2 } else { 1 };
    let ms = timeout_nanos.div_ceil(1_000_000).min(i32::MAX as u64) as libc::c_int;
    // SAFETY: `fds` is a valid, writable array of at least `n` pollfd structs
    // that lives for the whole call; poll only writes their `revents`.
    let r = unsafe { libc::poll(fds.as_mut_ptr(), n, ms) };
    if r < 0 {
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::Interrupted {
            return Ok(Ready {
                tcp: false,
                udp: false,
            });
        }
        return Err(e);
    }
    Ok(Ready {
        tcp: fds[0].revents != 0,
        udp: n == 2 && fds[1].revents != 0,
    })
}

/// How a pass of the receive loop reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pass {
    /// Wait in `poll(2)` for the next report or deadline.
    Wait,
    /// Never wait: read everything there is now.
    Drain,
}

/// `recv(2)` with `MSG_DONTWAIT`: a read that never blocks, on a socket
/// that stays blocking for its writes.
fn recv_dontwait(s: &TcpStream, buf: &mut [u8]) -> io::Result<usize> {
    // SAFETY: `buf` is valid and writable for `buf.len()` bytes for the
    // whole call, and the descriptor belongs to `s`, which outlives it.
    let n = unsafe {
        libc::recv(
            s.as_raw_fd(),
            buf.as_mut_ptr().cast(),
            buf.len(),
            libc::MSG_DONTWAIT,
        )
    };
    if n < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(n as usize)
    }
}

// ---------------------------------------------------------------- client

/// A VRPN client for one device that keeps reconnecting until stopped.
#[derive(Debug)]
pub struct Client {
    cfg: ClientConfig,
    stats: Stats,
}

impl Client {
    /// A client; nothing happens until [`Client::run`].
    pub fn new(cfg: ClientConfig) -> Self {
        Self {
            cfg,
            stats: Stats::default(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Connects, streams poses into `sink`, and reconnects with backoff
    /// whenever the connection fails, until `shutdown` is triggered.
    pub fn run(&mut self, sink: &mut impl Sink, shutdown: &Shutdown) {
        let cfg = &self.cfg;
        let stats = &mut self.stats;
        let mut backoff = Backoff::new(
            Duration::from_nanos(cfg.retry_initial_nanos),
            Duration::from_nanos(cfg.retry_max_nanos),
        );
        let mut ever_connected = false;
        let mut last_failure: Option<(String, u64)> = None;
        while !shutdown.requested() {
            stats.link = Link::Connecting;
            let started = now_nanos();
            let delay;
            match Session::open(cfg, stats, sink, shutdown) {
                Ok(mut session) => {
                    if ever_connected {
                        stats.reconnects += 1;
                    }
                    ever_connected = true;
                    last_failure = None;
                    stats.link = Link::Up;
                    let Err(e) = session.run(stats, sink, shutdown);
                    session.flush(stats, sink);
                    sink.flush();
                    stats.link = Link::Down;
                    if matches!(e, SessionError::Stopped) {
                        break;
                    }
                    if e.is_protocol() {
                        stats.errors += 1;
                    }
                    if now_nanos() - started >= HEALTHY_NANOS {
                        backoff.reset();
                    }
                    delay = backoff.next_wait().as_nanos() as u64;
                    let msg = error_chain(&e);
                    tracing::warn!(
                        server = %cfg.address,
                        error = %msg,
                        retry_in_ms = delay / MS,
                        "connection to the VRPN server ended; reconnecting"
                    );
                    stats.last_error = Some(msg);
                }
                Err(SessionError::Stopped) => break,
                Err(e) => {
                    delay = backoff.next_wait().as_nanos() as u64;
                    stats.link = Link::Down;
                    stats.failed_attempts += 1;
                    if e.is_protocol() {
                        stats.errors += 1;
                    }
                    let msg = error_chain(&e);
                    let now = now_nanos();
                    let repeat = last_failure
                        .as_ref()
                        .is_some_and(|(m, at)| *m == msg && now - at < REWARN_NANOS);
                    if repeat {
                        tracing::debug!(server = %cfg.address, error = %msg, retry_in_ms = delay / MS, "cannot connect to the VRPN server");
                    } else {
                        tracing::warn!(server = %cfg.address, error = %msg, retry_in_ms = delay / MS, "cannot connect to the VRPN server; retrying with backoff");
                        last_failure = Some((msg.clone(), now));
                    }
                    stats.last_error = Some(msg);
                }
            }
            // Back off, still ticking the sink so the summary keeps coming.
            let until = now_nanos() + delay;
            loop {
                sink.tick(stats);
                let now = now_nanos();
                if now >= until {
                    break;
                }
                if !shutdown.sleep(Duration::from_nanos((until - now).min(TICK_NANOS))) {
                    return;
                }
            }
        }
        stats.link = Link::Down;
    }
}

// ---------------------------------------------------------------- per frame

/// Most sensors a [`Remote`] keeps a newest pose for; poses of further
/// sensors are counted in [`Stats::filtered`].
pub const REMOTE_MAX_SENSORS: usize = 256;

/// The newest pose of each sensor, for [`Remote`].
#[derive(Debug, Default)]
struct Newest {
    poses: Vec<PoseSample>,
    /// Poses taken since the last [`Remote::mainloop`] began.
    fresh: usize,
    /// Poses of sensors beyond [`REMOTE_MAX_SENSORS`].
    refused: u64,
}

impl Sink for Newest {
    fn pose(&mut self, s: &PoseSample) {
        // Poses come in order per sensor: the last one is the newest.
        if let Some(p) = self.poses.iter_mut().find(|p| p.sensor == s.sensor) {
            *p = *s;
        } else if self.poses.len() < REMOTE_MAX_SENSORS {
            self.poses.push(*s);
        } else {
            self.refused += 1;
            return;
        }
        self.fresh += 1;
    }
}

/// A VRPN tracker client read once per frame, as a renderer reads VRPN's
/// `vrpn_Tracker_Remote`: [`Remote::connect`], then [`Remote::mainloop`]
/// each frame, which reads whatever the server sent since — without
/// waiting — and keeps the newest pose of each sensor.
///
/// The same protocol code as the driver's [`Client`] (handshake, UDP lob
/// or `tcp://`, pings, clock mapping, start-up reorder, per-sensor order,
/// validation); only the receive loop differs: `Client` waits in `poll(2)`
/// and hands every report on as it arrives, `Remote` never waits.
///
/// No reconnecting: when [`Remote::mainloop`] fails, the connection is
/// gone (its poses stay readable) and the caller connects again when it
/// sees fit.
#[derive(Debug)]
pub struct Remote {
    session: Option<Session>,
    stats: Stats,
    newest: Newest,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("server", &self.core.cfg.address)
            .finish_non_exhaustive()
    }
}

impl Remote {
    /// Connects and exchanges cookies and descriptions; blocks for at most
    /// the configured connect timeout (each attempt of [`Client`] takes as
    /// long).
    pub fn connect(cfg: &ClientConfig) -> Result<Self, SessionError> {
        let mut stats = Stats {
            link: Link::Connecting,
            ..Stats::default()
        };
        let mut newest = Newest::default();
        let mut session = Session::open(cfg, &mut stats, &mut newest, &Shutdown::manual())?;
        session.begin(&mut stats, &mut newest)?;
        stats.link = Link::Up;
        Ok(Self {
            session: Some(session),
            stats,
            newest,
        })
    }

    /// Reads everything the server sent since the last call, without
    /// waiting, answers its pings and pings it, and returns how many poses
    /// were taken (0 when nothing came: not an error). After an error the
    /// connection is closed; further calls return [`SessionError::Closed`].
    pub fn mainloop(&mut self) -> Result<usize, SessionError> {
        self.newest.fresh = 0;
        let Some(session) = self.session.as_mut() else {
            return Err(SessionError::Closed);
        };
        match session.pass(&mut self.stats, &mut self.newest, Pass::Drain) {
            Ok(()) => Ok(self.newest.fresh),
            Err(e) => {
                // Poses held by the start-up window came before the end.
                session.flush(&mut self.stats, &mut self.newest);
                self.session = None;
                self.stats.link = Link::Down;
                if e.is_protocol() {
                    self.stats.errors += 1;
                }
                self.stats.last_error = Some(error_chain(&e));
                Err(e)
            }
        }
    }

    /// The newest pose of `sensor`, if one came.
    pub fn newest(&self, sensor: u16) -> Option<&PoseSample> {
        self.newest.poses.iter().find(|p| p.sensor == sensor)
    }

    /// The newest pose of every sensor that sent one, in order of first
    /// arrival.
    pub fn poses(&self) -> &[PoseSample] {
        &self.newest.poses
    }

    /// The counters (poses of sensors beyond [`REMOTE_MAX_SENSORS`] are in
    /// `filtered`).
    pub fn stats(&self) -> Stats {
        let mut s = self.stats.clone();
        s.filtered += self.newest.refused;
        s
    }

    /// True while connected.
    pub fn is_up(&self) -> bool {
        self.session.is_some()
    }
}

/// A pose waiting for its turn (start-up reorder window).
#[derive(Debug, Clone, Copy)]
struct Pending {
    sensor: u16,
    pose: Pose6,
    t_device: u64,
    t_read: u64,
    channel: Channel,
}

/// Everything about one connection except its sockets and receive buffer.
struct Core {
    cfg: ClientConfig,
    dispatcher: Dispatcher,
    out: Vec<u8>,
    tcp_seq: u32,
    last_rx: u64,
    next_ping: u64,
    ping_sent: Option<u64>,
    reorder: StartupReorder<Pending>,
    order: SensorOrder,
    clock: ClockMap,
    texts_this_second: u32,
    texts_window: u64,
    /// Poses of the datagram being read: a datagram is published whole or
    /// not at all.
    staged: Vec<Pending>,
    staging: bool,
}

struct Session {
    tcp: TcpStream,
    udp: Option<UdpSocket>,
    server_ip: IpAddr,
    rx: StreamBuffer,
    udp_buf: Box<[u8]>,
    core: Core,
    /// Receive-loop state: the next summary tick.
    next_tick: u64,
    connected_at: u64,
    poses_at_start: u64,
    said_silent: bool,
}

fn resolve(a: &TrackerAddress) -> Result<SocketAddrV4, SessionError> {
    let addrs = (a.host.as_str(), a.port)
        .to_socket_addrs()
        .map_err(|e| SessionError::Resolve {
            host: a.host.clone(),
            source: Some(e),
        })?;
    addrs
        .filter_map(|s| match s {
            SocketAddr::V4(v4) => Some(v4),
            SocketAddr::V6(_) => None,
        })
        .next()
        .ok_or_else(|| SessionError::Resolve {
            host: a.host.clone(),
            source: None,
        })
}

/// The local address that routes to `server` (what VRPN writes in its lob).
fn route_to(server: SocketAddrV4) -> Result<Ipv4Addr, SessionError> {
    let probe = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))
        .map_err(SessionError::io("cannot open a UDP socket"))?;
    probe
        .connect(server)
        .map_err(SessionError::io(format!("no route to {server}")))?;
    match probe
        .local_addr()
        .map_err(SessionError::io("cannot read the local address"))?
    {
        SocketAddr::V4(a) if !a.ip().is_unspecified() => Ok(*a.ip()),
        _ => Err(SessionError::Io {
            what: format!("no local IPv4 address routes to {server}"),
            source: io::Error::from(io::ErrorKind::AddrNotAvailable),
        }),
    }
}

impl Session {
    fn open(
        cfg: &ClientConfig,
        stats: &mut Stats,
        sink: &mut impl Sink,
        shutdown: &Shutdown,
    ) -> Result<Self, SessionError> {
        let server = resolve(&cfg.address)?;
        let start = now_nanos();
        let deadline = start + cfg.connect_timeout_nanos;
        let (tcp, local_ip) = match cfg.address.transport {
            VrpnTransport::Tcp => (connect_tcp(server, deadline, shutdown)?, None),
            VrpnTransport::Udp => {
                let local = match cfg.bind {
                    Some(ip) => ip,
                    None => route_to(server)?,
                };
                (
                    lob_and_accept(server, local, deadline, stats, sink, shutdown)?,
                    Some(local),
                )
            }
        };
        tcp.set_nodelay(true)
            .map_err(SessionError::io("cannot set TCP_NODELAY"))?;
        tcp.set_write_timeout(Some(Duration::from_nanos(cfg.connect_timeout_nanos)))
            .map_err(SessionError::io("cannot set the write timeout"))?;
        let server_ip = tcp
            .peer_addr()
            .map_err(SessionError::io("cannot read the server's address"))?
            .ip();
        let mut rx = StreamBuffer::new();
        let info = exchange_cookies(&tcp, &mut rx, deadline, start, stats, sink, shutdown)?;
        if info.minor_differs() {
            tracing::info!(
                server_version = info.version_str(),
                "the server's VRPN minor version differs from 07.38; this is not a problem"
            );
        }
        stats.server_version = Some(info.version_str().to_owned());

        let now = now_nanos();
        let mut core = Core {
            cfg: cfg.clone(),
            dispatcher: Dispatcher::new(&cfg.address.sender),
            out: Vec::with_capacity(1024),
            tcp_seq: 0,
            last_rx: now,
            next_ping: now,
            ping_sent: None,
            reorder: StartupReorder::new(match cfg.address.transport {
                VrpnTransport::Udp => cfg.startup_reorder_nanos,
                VrpnTransport::Tcp => 0,
            }),
            order: SensorOrder::default(),
            clock: ClockMap::new(),
            texts_this_second: 0,
            texts_window: now,
            staged: Vec::new(),
            staging: false,
        };
        // UDP mode: our inbound UDP socket, described to the server first.
        let udp = match local_ip {
            Some(ip) => {
                let s = UdpSocket::bind((ip, 0)).map_err(SessionError::io(format!(
                    "cannot open a UDP socket on {ip}"
                )))?;
                s.set_nonblocking(true)
                    .map_err(SessionError::io("cannot make the UDP socket non-blocking"))?;
                let port = s
                    .local_addr()
                    .map_err(SessionError::io("cannot read the UDP port"))?
                    .port();
                let seq = core.next_seq();
                codec::encode_udp_description(&mut core.out, Timeval::now(), ip, port, seq);
                Some(s)
            }
            None => None,
        };
        core.describe_ourselves();
        let mut session = Self {
            tcp,
            udp,
            server_ip,
            rx,
            udp_buf: vec![0u8; 65_536].into_boxed_slice(),
            core,
            next_tick: now,
            connected_at: now,
            poses_at_start: stats.poses,
            said_silent: false,
        };
        session.flush_out()?;
        tracing::info!(
            server = %cfg.address,
            mode = cfg.address.transport.as_str(),
            server_version = info.version_str(),
            "connected to the VRPN server"
        );
        Ok(session)
    }

    fn flush_out(&mut self) -> Result<(), SessionError> {
        if self.core.out.is_empty() {
            return Ok(());
        }
        let r = self.tcp.write_all(&self.core.out);
        self.core.out.clear();
        r.map_err(SessionError::io("cannot write to the server"))
    }

    /// The blocking receive loop of the driver: one [`Session::pass`] after
    /// another, each waiting in `poll(2)` until the next report or deadline.
    fn run(
        &mut self,
        stats: &mut Stats,
        sink: &mut impl Sink,
        shutdown: &Shutdown,
    ) -> Result<Infallible, SessionError> {
        self.begin(stats, sink)?;
        loop {
            if shutdown.requested() {
                return Err(SessionError::Stopped);
            }
            self.pass(stats, sink, Pass::Wait)?;
        }
    }

    /// Start of the receive loop: the bytes that came with the cookie.
    fn begin(&mut self, stats: &mut Stats, sink: &mut impl Sink) -> Result<(), SessionError> {
        self.take_tcp_frames(now_nanos(), stats, sink)?;
        let now = now_nanos();
        self.next_tick = now;
        self.connected_at = now;
        self.poses_at_start = stats.poses;
        self.said_silent = false;
        Ok(())
    }

    /// One pass of the receive loop: due releases, pings and ticks, then
    /// the sockets. [`Pass::Wait`] waits in `poll(2)` until a socket is
    /// readable or the next deadline and reads what `poll` reported (one
    /// datagram); [`Pass::Drain`] never waits: it reads everything the
    /// sockets hold now (what a per-frame `mainloop()` does).
    fn pass(
        &mut self,
        stats: &mut Stats,
        sink: &mut impl Sink,
        how: Pass,
    ) -> Result<(), SessionError> {
        let now = now_nanos();
        if self.core.reorder.due(now) {
            self.core.release_held(stats, sink);
        }
        // One wake-up of the consumer for everything the last read delivered.
        sink.flush();
        if now >= self.core.next_ping {
            self.core.queue_ping(now);
        }
        self.flush_out()?;
        let stall_at = self.core.last_rx + self.core.cfg.stall_timeout_nanos;
        // Past the stall deadline, look once more without waiting: data
        // that is already here (say, after this process was suspended)
        // is not a stall.
        let stalled = now >= stall_at;
        if now >= self.next_tick {
            if !self.said_silent
                && stats.poses == self.poses_at_start
                && now.saturating_sub(self.connected_at) > NO_DATA_WARN_NANOS
            {
                self.said_silent = true;
                self.core
                    .warn_no_data(now.saturating_sub(self.connected_at));
            }
            sink.tick(stats);
            self.next_tick = now + TICK_NANOS;
        }
        let got = match how {
            Pass::Wait => {
                let mut wake = self.core.next_ping.min(stall_at).min(self.next_tick);
                if let Some(d) = self.core.reorder.deadline() {
                    wake = wake.min(d);
                }
                let timeout = if stalled { 0 } else { wake.saturating_sub(now) };
                let ready = wait_readable(&self.tcp, self.udp.as_ref(), timeout)
                    .map_err(SessionError::io("poll failed"))?;
                // TCP first: in UDP mode it carries the older reports.
                if ready.tcp {
                    self.read_tcp(stats, sink, false)?;
                }
                if ready.udp {
                    self.read_udp(stats, sink, false)?;
                }
                ready.tcp || ready.udp
            }
            Pass::Drain => {
                let tcp = self.read_tcp(stats, sink, true)?;
                let udp = self.read_udp(stats, sink, true)?;
                if self.core.reorder.due(now_nanos()) {
                    self.core.release_held(stats, sink);
                }
                sink.flush();
                self.flush_out()?;
                tcp || udp
            }
        };
        if stalled && !got {
            return Err(SessionError::Stalled {
                ms: self.core.cfg.stall_timeout_nanos / MS,
            });
        }
        Ok(())
    }

    /// Reads the TCP connection once; `drain`: without waiting (the
    /// socket stays blocking for writes), again while a read filled the
    /// buffer. True if bytes came.
    fn read_tcp(
        &mut self,
        stats: &mut Stats,
        sink: &mut impl Sink,
        drain: bool,
    ) -> Result<bool, SessionError> {
        let mut got = false;
        loop {
            let spare = self.rx.spare();
            let room = spare.len();
            let r = if drain {
                recv_dontwait(&self.tcp, spare)
            } else {
                self.tcp.read(spare)
            };
            let n = match r {
                Ok(0) => {
                    self.rx.finish().map_err(|source| SessionError::Frame {
                        channel: "TCP",
                        source,
                    })?;
                    return Err(SessionError::Closed);
                }
                Ok(n) => n,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
                    ) =>
                {
                    return Ok(got);
                }
                Err(e) => return Err(SessionError::io("cannot read from the server")(e)),
            };
            got = true;
            let t_read = now_nanos();
            self.rx.commit(n);
            self.core.last_rx = t_read;
            self.take_tcp_frames(t_read, stats, sink)?;
            // A read that left room took everything there was.
            if !drain || n < room {
                return Ok(true);
            }
        }
    }

    fn take_tcp_frames(
        &mut self,
        t_read: u64,
        stats: &mut Stats,
        sink: &mut impl Sink,
    ) -> Result<(), SessionError> {
        let Self { rx, core, .. } = self;
        loop {
            let frame = match rx.next_frame() {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(source) => {
                    return Err(SessionError::Frame {
                        channel: "TCP",
                        source,
                    });
                }
            };
            core.handle(&frame, Channel::Tcp, t_read, stats, sink)?;
        }
        self.flush_out()
    }

    /// Reads one datagram (`drain`: every datagram queued, until the
    /// socket has none). True if a datagram of the server came.
    fn read_udp(
        &mut self,
        stats: &mut Stats,
        sink: &mut impl Sink,
        drain: bool,
    ) -> Result<bool, SessionError> {
        let mut got = false;
        loop {
            if !self.read_datagram(stats, sink, &mut got)? || !drain {
                return Ok(got);
            }
        }
    }

    /// One datagram; false when there was none to read.
    fn read_datagram(
        &mut self,
        stats: &mut Stats,
        sink: &mut impl Sink,
        got: &mut bool,
    ) -> Result<bool, SessionError> {
        let Self {
            udp: Some(udp),
            udp_buf,
            core,
            server_ip,
            ..
        } = self
        else {
            return Ok(false);
        };
        // Waiting with poll: one datagram per wake-up (poll says when there
        // is another, and a second recv would cost a syscall that fails
        // with EAGAIN at 1 kHz).
        let (n, from) = match udp.recv_from(udp_buf) {
            Ok(x) => x,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                        | io::ErrorKind::ConnectionRefused
                ) =>
            {
                return Ok(false);
            }
            Err(e) => return Err(SessionError::io("cannot read the UDP socket")(e)),
        };
        let t_read = now_nanos();
        if from.ip() != *server_ip {
            stats.foreign_datagrams += 1;
            return Ok(true);
        }
        *got = true;
        core.last_rx = t_read;
        core.staging = true;
        let mut result = Ok(());
        for frame in codec::datagram_frames(&udp_buf[..n]) {
            result = frame
                .map_err(|source| SessionError::Frame {
                    channel: "UDP",
                    source,
                })
                .and_then(|frame| core.handle(&frame, Channel::Udp, t_read, stats, sink));
            if result.is_err() {
                break;
            }
        }
        core.staging = false;
        if let Err(e) = result {
            core.staged.clear();
            return Err(e);
        }
        core.commit_staged(stats, sink);
        self.flush_out()?;
        Ok(true)
    }

    /// Publishes poses still held by the reorder window (they are good:
    /// they came before whatever ended the connection).
    fn flush(&mut self, stats: &mut Stats, sink: &mut impl Sink) {
        self.core.release_held(stats, sink);
    }
}

fn connect_tcp(
    server: SocketAddrV4,
    deadline: u64,
    shutdown: &Shutdown,
) -> Result<TcpStream, SessionError> {
    loop {
        if shutdown.requested() {
            return Err(SessionError::Stopped);
        }
        let left = deadline.saturating_sub(now_nanos()).max(MS);
        // Slices of at most 1 s so a stop is seen while a SYN goes unanswered.
        let slice = Duration::from_nanos(left.min(1_000 * MS));
        match TcpStream::connect_timeout(&SocketAddr::V4(server), slice) {
            Ok(s) => return Ok(s),
            Err(e) if e.kind() == io::ErrorKind::TimedOut && now_nanos() < deadline => continue,
            Err(e) => {
                return Err(SessionError::Io {
                    what: format!("cannot connect to {server} over TCP"),
                    source: e,
                });
            }
        }
    }
}

/// UDP mode: listen on TCP, lob `"ip port\0"` to the server's UDP port
/// (again every second), and accept the server's call-back.
fn lob_and_accept(
    server: SocketAddrV4,
    local: Ipv4Addr,
    deadline: u64,
    stats: &mut Stats,
    sink: &mut impl Sink,
    shutdown: &Shutdown,
) -> Result<TcpStream, SessionError> {
    let listener = TcpListener::bind((local, 0)).map_err(SessionError::io(format!(
        "cannot listen for the call-back on {local}"
    )))?;
    listener
        .set_nonblocking(true)
        .map_err(SessionError::io("cannot make the listener non-blocking"))?;
    let port = listener
        .local_addr()
        .map_err(SessionError::io("cannot read the listen port"))?
        .port();
    let lob = UdpSocket::bind((local, 0)).map_err(SessionError::io(format!(
        "cannot open a UDP socket on {local}"
    )))?;
    lob.connect(server).map_err(SessionError::io(format!(
        "cannot address {server} over UDP"
    )))?;
    let msg = codec::lob_message(local, port);
    let mut next_lob = now_nanos();
    let mut refused = false;
    let start = now_nanos();
    loop {
        if shutdown.requested() {
            return Err(SessionError::Stopped);
        }
        let now = now_nanos();
        if now >= deadline {
            return Err(SessionError::NoCallback {
                ms: (now - start) / MS,
                port: server.port(),
                hint: if refused {
                    ": nothing listens on that UDP port (is the server running?)"
                } else {
                    " (is the server running? if UDP is blocked, use tcp:// or prefer_tcp)"
                },
            });
        }
        if now >= next_lob {
            match lob.send(&msg) {
                Ok(_) => {}
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => refused = true,
                Err(e) => {
                    return Err(SessionError::io(format!(
                        "cannot send the UDP lob to {server}"
                    ))(e));
                }
            }
            next_lob = now + LOB_RESEND_NANOS;
        }
        match listener.accept() {
            Ok((stream, from)) => {
                if from.ip() != IpAddr::V4(*server.ip()) {
                    tracing::debug!(%from, %server, "the call-back comes from another address than the server's");
                }
                stream
                    .set_nonblocking(false)
                    .map_err(SessionError::io("cannot make the connection blocking"))?;
                return Ok(stream);
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(SessionError::io("cannot accept the call-back")(e)),
        }
        sink.tick(stats);
        let wake = next_lob.min(deadline).min(now + TICK_NANOS);
        wait_readable(&listener, None::<&TcpListener>, wake.saturating_sub(now))
            .map_err(SessionError::io("poll failed"))?;
    }
}

fn exchange_cookies(
    tcp: &TcpStream,
    rx: &mut StreamBuffer,
    deadline: u64,
    start: u64,
    stats: &mut Stats,
    sink: &mut impl Sink,
    shutdown: &Shutdown,
) -> Result<codec::CookieInfo, SessionError> {
    (&*tcp)
        .write_all(&codec::cookie(0))
        .map_err(SessionError::io("cannot send the cookie"))?;
    loop {
        if let Some(c) = rx.take_cookie() {
            return codec::check_cookie(&c).map_err(SessionError::Cookie);
        }
        if shutdown.requested() {
            return Err(SessionError::Stopped);
        }
        let now = now_nanos();
        if now >= deadline {
            return Err(SessionError::CookieTimeout {
                ms: (now - start) / MS,
            });
        }
        sink.tick(stats);
        let ready = wait_readable(tcp, None::<&TcpStream>, (deadline - now).min(TICK_NANOS))
            .map_err(SessionError::io("poll failed"))?;
        if !ready.tcp {
            continue;
        }
        match (&*tcp).read(rx.spare()) {
            Ok(0) => {
                return Err(SessionError::CookieTruncated {
                    have: rx.buffered(),
                });
            }
            Ok(n) => rx.commit(n),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(SessionError::io("cannot read the cookie")(e)),
        }
    }
}

#[inline]
fn valid_pose(p: &Pose6) -> bool {
    if !p.pos_m.iter().chain(p.wxyz.iter()).all(|v| v.is_finite()) {
        return false;
    }
    let n2: f64 = p.wxyz.iter().map(|v| v * v).sum();
    (n2.sqrt() - 1.0).abs() <= UNIT_QUATERNION_TOLERANCE
}

impl Core {
    /// Connected for `for_nanos` and not one report of the wanted device:
    /// the reason, once per connection, as a warning (the launcher's screen
    /// and `trackbus status` show a driver's last warning).
    fn warn_no_data(&self, for_nanos: u64) {
        let wanted = &self.cfg.address.sender;
        let known = self.dispatcher.described_senders();
        let secs = for_nanos as f64 / 1e9;
        if self.dispatcher.knows_device() {
            tracing::warn!(
                server = %self.cfg.address,
                device = %wanted,
                connected_s = secs,
                "connected to the VRPN server, which has the device {wanted:?}, but it sent no report of it in {secs:.0} s (is the tracker on and tracking?)"
            );
        } else {
            tracing::warn!(
                server = %self.cfg.address,
                device = %wanted,
                connected_s = secs,
                announced = ?known,
                "connected to the VRPN server, but it has no device named {wanted:?}: it announced {} — check the name before the @ in `address`",
                if known.is_empty() {
                    "no device".to_owned()
                } else {
                    known.iter().map(|n| format!("{n:?}")).collect::<Vec<_>>().join(", ")
                }
            );
        }
    }

    fn next_seq(&mut self) -> u32 {
        let s = self.tcp_seq;
        self.tcp_seq = self.tcp_seq.wrapping_add(1);
        s
    }

    /// Sender and type descriptions of this client, as every VRPN peer sends.
    fn describe_ourselves(&mut self) {
        let t = Timeval::now();
        let device = self.cfg.address.sender.clone();
        let senders = [CONTROL_SENDER, device.as_str()];
        for (id, name) in senders.iter().enumerate() {
            let seq = self.next_seq();
            codec::encode_description(&mut self.out, t, SENDER_DESCRIPTION, id as i32, name, seq);
        }
        for (id, name) in OUR_TYPES.iter().enumerate() {
            let seq = self.next_seq();
            codec::encode_description(&mut self.out, t, TYPE_DESCRIPTION, id as i32, name, seq);
        }
    }

    fn queue_ping(&mut self, now: u64) {
        let seq = self.next_seq();
        codec::encode_frame(
            &mut self.out,
            Timeval::now(),
            OUR_TRACKER,
            OUR_PING,
            seq,
            &[],
        );
        self.ping_sent.get_or_insert(now);
        self.next_ping = now + self.cfg.ping_interval_nanos;
    }

    #[inline]
    fn handle(
        &mut self,
        frame: &Frame<'_>,
        channel: Channel,
        t_read: u64,
        stats: &mut Stats,
        sink: &mut impl Sink,
    ) -> Result<(), SessionError> {
        let msg = self
            .dispatcher
            .dispatch(frame)
            .map_err(|source| SessionError::Payload {
                channel: channel_name(channel),
                source,
            })?;
        match msg {
            Message::Pose(p) => {
                self.pose(frame.header.time_nanos(), &p, channel, t_read, stats, sink)
            }
            Message::Velocity(_) => stats.velocity += 1,
            Message::Acceleration(_) => stats.acceleration += 1,
            Message::Ping => {
                let seq = self.next_seq();
                codec::encode_frame(
                    &mut self.out,
                    Timeval::now(),
                    OUR_TRACKER,
                    OUR_PONG,
                    seq,
                    &[],
                );
                stats.pings_answered += 1;
            }
            Message::Pong => {
                stats.pongs += 1;
                if let Some(sent) = self.ping_sent.take() {
                    stats.rtt_nanos = Some(t_read.saturating_sub(sent));
                }
            }
            Message::Text(t) => self.text(t_read, &t),
            Message::System(SystemMessage::UdpDescription { ip, port }) => {
                tracing::debug!(%ip, port, "the server receives UDP at this address");
            }
            Message::System(SystemMessage::LogDescription { mode }) => {
                tracing::debug!(
                    mode,
                    "the server asked for remote logging; this client keeps no logs"
                );
            }
            Message::System(_) => {}
            Message::Ignored(_) => stats.ignored += 1,
        }
        Ok(())
    }

    fn text(&mut self, now: u64, t: &codec::Text<'_>) {
        if now - self.texts_window >= 1_000_000_000 {
            self.texts_window = now;
            self.texts_this_second = 0;
        }
        self.texts_this_second += 1;
        if self.texts_this_second > 5 {
            return;
        }
        let text = String::from_utf8_lossy(t.message);
        match t.severity {
            2 => tracing::error!(server_text = %text, level = t.level, "VRPN server says"),
            1 => tracing::warn!(server_text = %text, level = t.level, "VRPN server says"),
            _ => tracing::info!(server_text = %text, level = t.level, "VRPN server says"),
        }
    }

    #[inline]
    fn pose(
        &mut self,
        t_device: u64,
        p: &PosQuat,
        channel: Channel,
        t_read: u64,
        stats: &mut Stats,
        sink: &mut impl Sink,
    ) {
        let Ok(sensor) = u16::try_from(p.sensor) else {
            stats.filtered += 1;
            return;
        };
        if !self.cfg.wants(sensor) {
            stats.filtered += 1;
            return;
        }
        let pose = Pose6 {
            pos_m: p.pos_m,
            wxyz: p.wxyz(),
        };
        if !valid_pose(&pose) {
            stats.invalid += 1;
            return;
        }
        let pending = Pending {
            sensor,
            pose,
            t_device,
            t_read,
            channel,
        };
        if self.staging {
            self.staged.push(pending);
        } else {
            self.offer(pending, stats, sink);
        }
    }

    #[inline]
    fn offer(&mut self, p: Pending, stats: &mut Stats, sink: &mut impl Sink) {
        if let Some(p) = self.reorder.offer(p.t_read, p.t_device, p.channel, p) {
            self.release(p, stats, sink);
        }
    }

    fn commit_staged(&mut self, stats: &mut Stats, sink: &mut impl Sink) {
        let mut staged = std::mem::take(&mut self.staged);
        for p in staged.drain(..) {
            self.offer(p, stats, sink);
        }
        self.staged = staged;
    }

    fn release_held(&mut self, stats: &mut Stats, sink: &mut impl Sink) {
        for p in self.reorder.release() {
            self.release(p, stats, sink);
        }
    }

    #[inline]
    fn release(&mut self, p: Pending, stats: &mut Stats, sink: &mut impl Sink) {
        let stamps = if p.t_device == 0 {
            // The server left the time empty: no device clock.
            Stamps {
                t_sample_nanos: p.t_read,
                t_read_nanos: p.t_read,
                transit_nanos: 0,
                t_device_nanos: 0,
            }
        } else {
            match self.order.check(p.sensor, p.t_device) {
                Order::InOrder => {}
                Order::Late => {
                    stats.late += 1;
                    return;
                }
                Order::ClockStep => {
                    stats.resyncs += 1;
                    self.clock.reset();
                }
            }
            let m = self.clock.observe(p.t_device, p.t_read);
            if m.stepped {
                stats.resyncs += 1;
                self.order.reset();
                self.order.check(p.sensor, p.t_device);
            }
            stats.excess.push(m.excess_nanos);
            Stamps {
                t_sample_nanos: m.t_sample_nanos,
                t_read_nanos: p.t_read,
                transit_nanos: p.t_read - m.t_sample_nanos,
                t_device_nanos: p.t_device,
            }
        };
        stats.poses += 1;
        if p.channel == Channel::Udp {
            stats.poses_udp += 1;
        }
        if p.sensor < 64 {
            stats.sensors_seen |= 1 << p.sensor;
        }
        sink.pose(&PoseSample {
            sensor: p.sensor,
            pose: p.pose,
            stamps,
            channel: p.channel,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensor_selection() {
        let mut o = VrpnOptions::new("T@h");
        let all = ClientConfig::from_options(&o).unwrap();
        assert!(all.wants(0) && all.wants(65535));
        o.sensors = Some(vec![2, 5]);
        let some = ClientConfig::from_options(&o).unwrap();
        assert!(!some.wants(0) && some.wants(2) && some.wants(5) && !some.wants(6));
    }

    #[test]
    fn pose_validity() {
        let ok = Pose6 {
            pos_m: [1.0, 2.0, 3.0],
            wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        assert!(valid_pose(&ok));
        assert!(!valid_pose(&Pose6 {
            pos_m: [f64::INFINITY, 0.0, 0.0],
            ..ok
        }));
        assert!(!valid_pose(&Pose6 {
            wxyz: [0.0; 4],
            ..ok
        }));
        assert!(valid_pose(&Pose6 {
            wxyz: [1.0005, 0.0, 0.0, 0.0],
            ..ok
        }));
    }
}
