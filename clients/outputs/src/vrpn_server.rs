//! `trackbus-vrpn-serve`: bus targets as VRPN trackers, for every VRPN
//! client (`vrpn_Tracker_Remote`, Unity/Unreal/Vizard/MotionBuilder plugins).
//!
//! Protocol facts: `shared/protocols/vrpn.md`; the wire format is the input
//! driver's codec (`trackbus_vrpn::codec`).
//!
//! Threads:
//! - one **bus thread per target**: waits for the target's next pose,
//!   encodes its `Pos_Quat` and `Velocity` frames once, and offers the bytes
//!   to every client's bounded queue with `try_send`; a full queue drops the
//!   pose for that client only and counts it. The bus thread never blocks
//!   on the network, so no client can slow it, and it only reads the bus;
//! - a **TCP accept thread** (VRPN's `tcp://` mode) and a **UDP lob
//!   thread** (VRPN's default mode: the client asks over UDP to be called
//!   back over TCP);
//! - per client, a **reader** (cookie, the client's descriptions, pings,
//!   its UDP description; anything malformed closes this client only) and
//!   a **writer** (the queue to TCP, or to the client's UDP port once it
//!   described one). A writer blocked longer than the stall timeout on a
//!   client that stopped reading closes that client.
//!
//! Numbering (ours; VRPN lets every peer number its own names): sender 0
//! "VRPN Control", sender 1.. the trackers; types in [`TYPES`] order. The
//! same bytes go to every client.

use std::collections::{HashMap, HashSet};
use std::io::{Read, Write};
use std::net::{
    IpAddr, Ipv4Addr, Shutdown as NetShutdown, SocketAddr, SocketAddrV4, TcpListener, TcpStream,
    UdpSocket,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use trackbus_client::{Bus, ClientError, PoseReading};
use trackbus_support::Shutdown;
use trackbus_vrpn::codec::{
    self, CONTROL_SENDER, CONTROL_TYPES, COOKIE_LEN, PosQuat, Rate, SENDER_DESCRIPTION,
    StreamBuffer, SystemMessage, TYPE_DESCRIPTION, Timeval,
};

use crate::feed;
use crate::wall::WallClock;

/// Type ids of this server, in order.
pub const TYPES: [&str; 9] = [
    CONTROL_TYPES[0],
    CONTROL_TYPES[1],
    CONTROL_TYPES[2],
    CONTROL_TYPES[3],
    codec::POS_QUAT,
    codec::VELOCITY,
    codec::PING,
    codec::PONG,
    codec::TEXT,
];
const T_POS_QUAT: i32 = 4;
const T_VELOCITY: i32 = 5;
const T_PONG: i32 = 7;

/// The rotation interval of `Velocity` reports: the rotation over 10 ms
/// stays below half a turn up to 314 rad/s.
pub const VEL_QUAT_DT_S: f64 = 0.01;

/// Kernel send buffer of a client's TCP socket. Small on purpose: what a
/// slow client has not read yet waits in its bounded queue, where it is
/// dropped and counted, instead of in megabytes of kernel buffer that
/// would hand it seconds-old poses.
const TCP_SEND_BUFFER: libc::c_int = 32 * 1024;

/// Names a client may define before it is refused as abusive.
const MAX_REMOTE_NAMES: usize = 1024;

/// How targets become VRPN devices.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Layout {
    /// One tracker per target, named after it (`head@host`), sensor 0.
    PerTarget,
    /// One tracker of this name; target i of the list is sensor i.
    Sensors(String),
}

/// One VRPN device of this server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tracker {
    /// Device (sender) name.
    pub name: String,
    /// Target of each sensor, from sensor 0.
    pub sensors: Vec<String>,
}

/// The devices for `targets` under `layout`.
pub fn trackers(targets: &[String], layout: &Layout) -> Vec<Tracker> {
    match layout {
        Layout::PerTarget => targets
            .iter()
            .map(|t| Tracker {
                name: t.clone(),
                sensors: vec![t.clone()],
            })
            .collect(),
        Layout::Sensors(name) => vec![Tracker {
            name: name.clone(),
            sensors: targets.to_vec(),
        }],
    }
}

/// Everything the server needs, validated.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Bus to read.
    pub bus: String,
    /// Address to listen on (TCP and UDP).
    pub listen: Ipv4Addr,
    /// Port (TCP and UDP); 0 picks a free one.
    pub port: u16,
    /// The devices.
    pub trackers: Vec<Tracker>,
    /// Clients at once; more are refused.
    pub max_clients: usize,
    /// Frames queued per client before poses are dropped for it.
    pub queue_len: usize,
    /// Time a new client has for its cookie.
    pub handshake_timeout: Duration,
    /// A client whose socket accepted nothing for this long is closed.
    pub stall_timeout: Duration,
    /// Send `Velocity` reports after each pose.
    pub velocity: bool,
}

/// Counters shown by the summary line.
#[derive(Debug, Default)]
pub struct Stats {
    /// Poses read from the bus and offered to the clients.
    pub poses: AtomicU64,
    /// Poses not sent because they were stale or lost.
    pub not_fresh: AtomicU64,
    /// Client connections accepted over the whole run.
    pub accepted: AtomicU64,
    /// Connections refused (too many clients, bad lob).
    pub refused: AtomicU64,
    /// Clients closed for malformed traffic.
    pub malformed: AtomicU64,
    /// Clients closed because they stopped reading.
    pub stalled: AtomicU64,
    /// Poses dropped from full client queues, all clients.
    pub dropped: AtomicU64,
    /// Pings answered.
    pub pings: AtomicU64,
}

/// What the writer sends.
enum Out {
    /// Tracker reports (VRPN's LOW_LATENCY class): UDP when the client has
    /// a UDP port, else TCP.
    Report(Arc<[u8]>),
    /// Replies (RELIABLE): always TCP.
    Reliable(Vec<u8>),
}

struct Client {
    id: u64,
    tx: SyncSender<Out>,
    dropped: Arc<AtomicU64>,
}

/// A client's end of its queue.
struct Registered {
    id: u64,
    rx: Receiver<Out>,
    tx: SyncSender<Out>,
    dropped: Arc<AtomicU64>,
}

/// The set of connected clients.
pub struct Hub {
    clients: Mutex<Vec<Client>>,
    next_id: AtomicU64,
    /// Counters.
    pub stats: Stats,
    cfg: ServerConfig,
    /// Lob call-backs in progress or connected, so repeated lobs of one
    /// client are ignored.
    lobs: Mutex<HashSet<SocketAddrV4>>,
}

impl std::fmt::Debug for Hub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Hub").field("stats", &self.stats).finish()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicking client thread must not take the server down with it.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Hub {
    fn new(cfg: ServerConfig) -> Self {
        Self {
            clients: Mutex::new(Vec::new()),
            next_id: AtomicU64::new(1),
            stats: Stats::default(),
            cfg,
            lobs: Mutex::new(HashSet::new()),
        }
    }

    /// Connected clients.
    pub fn clients(&self) -> usize {
        lock(&self.clients).len()
    }

    fn register(&self) -> Option<Registered> {
        let mut clients = lock(&self.clients);
        if clients.len() >= self.cfg.max_clients {
            return None;
        }
        let id = self.next_id.fetch_add(1, Relaxed);
        let (tx, rx) = sync_channel(self.cfg.queue_len);
        let dropped = Arc::new(AtomicU64::new(0));
        clients.push(Client {
            id,
            tx: tx.clone(),
            dropped: dropped.clone(),
        });
        Some(Registered {
            id,
            rx,
            tx,
            dropped,
        })
    }

    fn unregister(&self, id: u64) {
        lock(&self.clients).retain(|c| c.id != id);
    }

    /// Offers report bytes to every client; never blocks.
    fn broadcast(&self, bytes: Arc<[u8]>) {
        let clients = lock(&self.clients);
        for c in clients.iter() {
            if let Err(TrySendError::Full(_)) = c.tx.try_send(Out::Report(bytes.clone())) {
                c.dropped.fetch_add(1, Relaxed);
                self.stats.dropped.fetch_add(1, Relaxed);
            }
        }
    }

    /// The descriptions every client gets before any report.
    fn descriptions(&self, out: &mut Vec<u8>, seq: &mut u32) {
        let t = Timeval::now();
        let mut next = || {
            let s = *seq;
            *seq = seq.wrapping_add(1);
            s
        };
        codec::encode_description(out, t, SENDER_DESCRIPTION, 0, CONTROL_SENDER, next());
        for (i, tr) in self.cfg.trackers.iter().enumerate() {
            codec::encode_description(out, t, SENDER_DESCRIPTION, i as i32 + 1, &tr.name, next());
        }
        for (id, name) in TYPES.iter().enumerate() {
            codec::encode_description(out, t, TYPE_DESCRIPTION, id as i32, name, next());
        }
    }

    fn tracker_id(&self, name: &[u8]) -> Option<i32> {
        self.cfg
            .trackers
            .iter()
            .position(|t| t.name.as_bytes() == name)
            .map(|i| i as i32 + 1)
    }
}

/// Why the server cannot start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// A listen socket could not be opened.
    #[error(
        "cannot listen on {addr} ({what}); is another VRPN server running there? choose another port with --port"
    )]
    Listen {
        /// TCP or UDP.
        what: &'static str,
        /// The address.
        addr: SocketAddrV4,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Reading the bus failed.
    #[error(transparent)]
    Bus(#[from] ClientError),
}

/// A running server: its sockets are open, its threads run until shutdown.
#[derive(Debug)]
pub struct Server {
    /// The shared state and counters.
    pub hub: Arc<Hub>,
    /// The port both sockets listen on.
    pub port: u16,
    threads: Vec<std::thread::JoinHandle<Result<(), ServerError>>>,
}

fn bind_pair(listen: Ipv4Addr, port: u16) -> Result<(TcpListener, UdpSocket), ServerError> {
    // Port 0: a free TCP port, then UDP on the same number (retried when
    // that number is taken for UDP).
    let tries = if port == 0 { 20 } else { 1 };
    let mut last = None;
    for _ in 0..tries {
        let addr = SocketAddrV4::new(listen, port);
        let tcp = TcpListener::bind(addr).map_err(|source| ServerError::Listen {
            what: "TCP",
            addr,
            source,
        })?;
        let port = tcp.local_addr().map(|a| a.port()).unwrap_or(port);
        let uaddr = SocketAddrV4::new(listen, port);
        match UdpSocket::bind(uaddr) {
            Ok(udp) => return Ok((tcp, udp)),
            Err(source) => {
                last = Some(ServerError::Listen {
                    what: "UDP",
                    addr: uaddr,
                    source,
                })
            }
        }
    }
    Err(last.unwrap_or(ServerError::Listen {
        what: "UDP",
        addr: SocketAddrV4::new(listen, port),
        source: std::io::Error::other("no port"),
    }))
}

impl Server {
    /// Opens the sockets and starts every thread.
    pub fn start(cfg: ServerConfig, shutdown: &Shutdown) -> Result<Self, ServerError> {
        Self::start_with(cfg, shutdown, true)
    }

    /// The server without its bus threads: the network side only, for a
    /// source of poses other than the bus, which offers each pose with a
    /// [`PoseFeed`] per sensor (the benchmark's synthetic tracker does).
    /// `cfg.bus` is not read.
    pub fn start_fed(cfg: ServerConfig, shutdown: &Shutdown) -> Result<Self, ServerError> {
        Self::start_with(cfg, shutdown, false)
    }

    fn start_with(cfg: ServerConfig, shutdown: &Shutdown, bus: bool) -> Result<Self, ServerError> {
        let (tcp, udp) = bind_pair(cfg.listen, cfg.port)?;
        let port = tcp.local_addr().map(|a| a.port()).unwrap_or(cfg.port);
        let hub = Arc::new(Hub::new(cfg));
        let mut threads = Vec::new();
        let bus_trackers = if bus {
            hub.cfg.trackers.as_slice()
        } else {
            &[]
        };
        for (ti, tr) in bus_trackers.iter().enumerate() {
            for (si, target) in tr.sensors.iter().enumerate() {
                let (hub, sd, target) = (hub.clone(), shutdown.clone(), target.clone());
                let sender = ti as i32 + 1;
                let sensor = si as u32;
                threads.push(spawn(format!("bus-{target}"), move || {
                    bus_thread(&hub, &target, sender, sensor, &sd)
                }));
            }
        }
        {
            let (hub, sd) = (hub.clone(), shutdown.clone());
            threads.push(spawn("tcp-accept".into(), move || {
                accept_thread(&hub, tcp, &sd);
                Ok(())
            }));
        }
        {
            let (hub, sd) = (hub.clone(), shutdown.clone());
            threads.push(spawn("udp-lob".into(), move || {
                lob_thread(&hub, udp, &sd);
                Ok(())
            }));
        }
        Ok(Self { hub, port, threads })
    }

    /// True while every thread runs; a bus thread that failed ends it.
    pub fn check(&mut self) -> Result<bool, ServerError> {
        if let Some(i) = self.threads.iter().position(|t| t.is_finished()) {
            let t = self.threads.swap_remove(i);
            match t.join() {
                Ok(r) => r?,
                Err(_) => return Ok(false),
            }
            return Ok(false);
        }
        Ok(true)
    }
}

fn spawn<T: Send + 'static>(
    name: String,
    f: impl FnOnce() -> T + Send + 'static,
) -> std::thread::JoinHandle<T> {
    // Thread creation fails only when the system is out of resources.
    #[expect(clippy::expect_used, reason = "no thread = no server")]
    std::thread::Builder::new()
        .name(name)
        .spawn(f)
        .expect("spawn a thread")
}

// ---------------------------------------------------------------- bus side

/// The frames of one pose: `Pos_Quat`, then `Velocity` if wanted.
pub fn encode_pose(
    out: &mut Vec<u8>,
    time: Timeval,
    sender: i32,
    sensor: u32,
    seq: u32,
    r: &PoseReading,
    velocity: bool,
) {
    let [w, x, y, z] = r.pose.wxyz;
    let pq = PosQuat {
        sensor,
        pos_m: r.pose.pos_m,
        quat_xyzw: [x, y, z, w],
    };
    codec::encode_pos_quat(out, time, sender, T_POS_QUAT, seq, &pq);
    if velocity {
        let rate = Rate {
            sensor,
            linear: r.pose.lin_vel_m_s,
            quat_xyzw: rotation_over(r.pose.ang_vel_rad_s, VEL_QUAT_DT_S),
            dt_s: VEL_QUAT_DT_S,
        };
        codec::encode_rate(out, time, sender, T_VELOCITY, seq.wrapping_add(1), &rate);
    }
}

/// The rotation `(x, y, z, w)` by angular velocity `w` (rad/s) over `dt` s.
pub fn rotation_over(w: [f64; 3], dt: f64) -> [f64; 4] {
    let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if !n.is_finite() || n == 0.0 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let half = n * dt / 2.0;
    let s = half.sin() / n;
    [w[0] * s, w[1] * s, w[2] * s, half.cos()]
}

fn bus_thread(
    hub: &Hub,
    target: &str,
    sender: i32,
    sensor: u32,
    shutdown: &Shutdown,
) -> Result<(), ServerError> {
    let bus = Bus::open_as(&hub.cfg.bus, "vrpn-serve")?;
    let mut feed = PoseFeed::new(sender, sensor);
    feed::follow(&bus, target, shutdown, |r| {
        if !feed::usable(r, true) {
            hub.stats.not_fresh.fetch_add(1, Relaxed);
            return;
        }
        feed.offer(hub, r);
    })?;
    Ok(())
}

/// What the server does with each pose of one sensor: its `Pos_Quat` (and
/// `Velocity`) frames encoded once, stamped with the measurement time in
/// wall-clock time, and offered to every client.
#[derive(Debug)]
pub struct PoseFeed {
    wall: WallClock,
    seq: u32,
    sender: i32,
    sensor: u32,
}

impl PoseFeed {
    /// The feed of `sensor` of tracker `sender` (1 for the first tracker
    /// of [`ServerConfig::trackers`]).
    pub fn new(sender: i32, sensor: u32) -> Self {
        Self {
            wall: WallClock::new(),
            seq: 0,
            sender,
            sensor,
        }
    }

    /// Offers `r` to every client of `hub`; never blocks.
    pub fn offer(&mut self, hub: &Hub, r: &PoseReading) {
        self.wall.refresh(r.t_read_nanos);
        let mut out = Vec::with_capacity(184);
        // VRPN reports carry the measurement time in wall-clock time.
        encode_pose(
            &mut out,
            self.wall.timeval(r.header.t_sample_nanos),
            self.sender,
            self.sensor,
            self.seq,
            r,
            hub.cfg.velocity,
        );
        self.seq = self.seq.wrapping_add(2);
        hub.stats.poses.fetch_add(1, Relaxed);
        hub.broadcast(out.into());
    }
}

// ---------------------------------------------------------------- network side

fn accept_thread(hub: &Arc<Hub>, listener: TcpListener, shutdown: &Shutdown) {
    // Non-blocking accept polled every 50 ms so shutdown is seen.
    let _ = listener.set_nonblocking(true);
    while !shutdown.requested() {
        match listener.accept() {
            Ok((stream, peer)) => {
                let _ = stream.set_nonblocking(false);
                let hub = hub.clone();
                spawn(format!("client-{peer}"), move || {
                    session(&hub, stream, true)
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => {
                tracing::warn!(error = %e, "accept failed");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// Parses a lob datagram: `"<ipv4> <port>"` and a NUL, as VRPN checks it
/// (`%199s %d`, port ≥ 1024, host of digits, letters and dots).
pub fn parse_lob(d: &[u8]) -> Option<SocketAddrV4> {
    let end = d.iter().position(|b| *b == 0).unwrap_or(d.len());
    let text = std::str::from_utf8(&d[..end]).ok()?;
    let mut parts = text.split_ascii_whitespace();
    let host = parts.next()?;
    let port: u16 = parts.next()?.parse().ok()?;
    if parts.next().is_some() || port < 1024 {
        return None;
    }
    let ip: Ipv4Addr = host.parse().ok()?;
    Some(SocketAddrV4::new(ip, port))
}

fn lob_thread(hub: &Arc<Hub>, socket: UdpSocket, shutdown: &Shutdown) {
    let _ = socket.set_read_timeout(Some(Duration::from_millis(100)));
    let mut buf = [0u8; 1500];
    while !shutdown.requested() {
        let Ok((n, from)) = socket.recv_from(&mut buf) else {
            continue;
        };
        let Some(back) = parse_lob(&buf[..n]) else {
            hub.stats.refused.fetch_add(1, Relaxed);
            tracing::debug!(%from, "not a VRPN connection request: ignored");
            continue;
        };
        // VRPN dials whatever address the datagram names; this server only
        // calls back the host the request came from, so a datagram cannot
        // make it connect to a third machine.
        if IpAddr::V4(*back.ip()) != from.ip() {
            hub.stats.refused.fetch_add(1, Relaxed);
            tracing::warn!(%from, callback = %back, "a connection request asks for a call-back to another host: refused");
            continue;
        }
        if !lock(&hub.lobs).insert(back) {
            // A client re-lobs every 2 s until it is called back.
            continue;
        }
        let hub = hub.clone();
        spawn(format!("lob-{back}"), move || {
            match TcpStream::connect_timeout(&SocketAddr::V4(back), Duration::from_secs(2)) {
                Ok(stream) => session(&hub, stream, false),
                Err(e) => {
                    tracing::info!(callback = %back, error = %e, "cannot call the client back");
                }
            }
            lock(&hub.lobs).remove(&back);
        });
    }
}

/// Why a client was closed.
#[derive(Debug)]
enum Closed {
    /// It closed the connection or the socket failed.
    Gone,
    /// It broke the protocol.
    Malformed(String),
}

/// State the reader shares with the writer.
struct Shared {
    /// Where reports go once the client described its UDP port.
    udp_to: Mutex<Option<SocketAddrV4>>,
    closed: AtomicBool,
}

fn session(hub: &Arc<Hub>, stream: TcpStream, tcp_only: bool) {
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "?".to_owned(), |a| a.to_string());
    let mode = if tcp_only { "tcp" } else { "udp" };
    match run_session(hub, stream, tcp_only) {
        Ok(Closed::Gone) => tracing::info!(client = %peer, mode, "client left"),
        Ok(Closed::Malformed(why)) => {
            hub.stats.malformed.fetch_add(1, Relaxed);
            tracing::warn!(client = %peer, mode, reason = %why, "client broke the VRPN protocol: closed");
        }
        Err(e) => tracing::info!(client = %peer, mode, error = %e, "client connection failed"),
    }
}

fn set_send_buffer(stream: &TcpStream, bytes: libc::c_int) {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid socket descriptor and a c_int option value that
    // outlives the call. Failure only leaves the kernel's default.
    unsafe {
        libc::setsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            (&bytes as *const libc::c_int).cast(),
            size_of::<libc::c_int>() as libc::socklen_t,
        );
    }
}

fn run_session(hub: &Arc<Hub>, mut stream: TcpStream, tcp_only: bool) -> std::io::Result<Closed> {
    let cfg = &hub.cfg;
    stream.set_nodelay(true)?;
    set_send_buffer(&stream, TCP_SEND_BUFFER);
    stream.set_read_timeout(Some(cfg.handshake_timeout))?;
    stream.set_write_timeout(Some(cfg.stall_timeout))?;
    stream.write_all(&codec::cookie(0))?;
    let mut cookie = [0u8; COOKIE_LEN];
    if let Err(e) = stream.read_exact(&mut cookie) {
        return Ok(Closed::Malformed(format!("no cookie: {e}")));
    }
    if let Err(e) = codec::check_cookie(&cookie) {
        return Ok(Closed::Malformed(format!("bad cookie: {e}")));
    }
    let Some(Registered {
        id,
        rx,
        tx,
        dropped,
    }) = hub.register()
    else {
        hub.stats.refused.fetch_add(1, Relaxed);
        tracing::warn!(
            max_clients = cfg.max_clients,
            "too many VRPN clients: one refused"
        );
        return Ok(Closed::Gone);
    };
    hub.stats.accepted.fetch_add(1, Relaxed);
    let result = serve(hub, stream, tcp_only, rx, tx);
    hub.unregister(id);
    let d = dropped.load(Relaxed);
    if d > 0 {
        tracing::info!(
            dropped = d,
            "poses dropped for this client (it read too slowly)"
        );
    }
    result
}

fn serve(
    hub: &Arc<Hub>,
    stream: TcpStream,
    tcp_only: bool,
    rx: Receiver<Out>,
    tx: SyncSender<Out>,
) -> std::io::Result<Closed> {
    let mut seq = 0u32;
    let mut hello = Vec::new();
    let udp = if tcp_only {
        None
    } else {
        let local = match stream.local_addr()?.ip() {
            IpAddr::V4(ip) => ip,
            IpAddr::V6(_) => Ipv4Addr::LOCALHOST,
        };
        let udp = UdpSocket::bind(SocketAddrV4::new(local, 0))?;
        let port = udp.local_addr()?.port();
        codec::encode_udp_description(&mut hello, Timeval::now(), local, port, seq);
        seq += 1;
        Some(udp)
    };
    hub.descriptions(&mut hello, &mut seq);
    let mut w = stream.try_clone()?;
    w.write_all(&hello)?;
    let shared = Arc::new(Shared {
        udp_to: Mutex::new(None),
        closed: AtomicBool::new(false),
    });
    let writer = {
        let (shared, hub) = (shared.clone(), hub.clone());
        spawn("client-writer".into(), move || {
            let r = writer(w, udp, &rx, &shared);
            if let Err(e) = &r
                && matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                )
            {
                hub.stats.stalled.fetch_add(1, Relaxed);
                tracing::warn!("a client accepted nothing for the stall timeout: closed");
            }
            shared.closed.store(true, Relaxed);
            r
        })
    };
    let peer_ip = stream.peer_addr().ok().map(|a| a.ip());
    let closed = reader(hub, &stream, &tx, &shared, peer_ip);
    shared.closed.store(true, Relaxed);
    let _ = stream.shutdown(NetShutdown::Both);
    drop(tx);
    let _ = writer.join();
    Ok(closed)
}

fn writer(
    mut tcp: TcpStream,
    udp: Option<UdpSocket>,
    rx: &Receiver<Out>,
    shared: &Shared,
) -> std::io::Result<()> {
    let mut batch = Vec::new();
    let mut udp_batch = Vec::new();
    while !shared.closed.load(Relaxed) {
        let first = match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(o) => o,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let udp_to = *lock(&shared.udp_to);
        let mut item = Some(first);
        // Everything queued goes out in one write (and one datagram per
        // UDP report batch that fits VRPN's 1472 bytes).
        while let Some(o) = item {
            match o {
                Out::Reliable(b) => batch.extend_from_slice(&b),
                Out::Report(b) => match (udp_to, &udp) {
                    (Some(to), Some(sock)) => {
                        if udp_batch.len() + b.len() > 1472 {
                            let _ = sock.send_to(&udp_batch, to);
                            udp_batch.clear();
                        }
                        udp_batch.extend_from_slice(&b);
                    }
                    _ => batch.extend_from_slice(&b),
                },
            }
            item = rx.try_recv().ok();
        }
        if let (Some(to), Some(sock)) = (udp_to, &udp)
            && !udp_batch.is_empty()
        {
            // A refused or full datagram is lost like any UDP datagram.
            let _ = sock.send_to(&udp_batch, to);
            udp_batch.clear();
        }
        if !batch.is_empty() {
            if let Err(e) = tcp.write_all(&batch) {
                let _ = tcp.shutdown(NetShutdown::Both);
                return Err(e);
            }
            batch.clear();
        }
    }
    Ok(())
}

fn reader(
    hub: &Hub,
    stream: &TcpStream,
    tx: &SyncSender<Out>,
    shared: &Shared,
    peer_ip: Option<IpAddr>,
) -> Closed {
    let mut s = stream;
    // After the handshake a client may stay silent for ever (VRPN clients
    // ping every second, others never do): no read timeout.
    if s.set_read_timeout(None).is_err() {
        return Closed::Gone;
    }
    let mut buf = StreamBuffer::new();
    let mut senders: HashMap<i32, Vec<u8>> = HashMap::new();
    let mut types: HashMap<i32, Vec<u8>> = HashMap::new();
    let mut seq = 0u32;
    loop {
        let spare = buf.spare();
        let n = match s.read(spare) {
            Ok(0) | Err(_) => return Closed::Gone,
            Ok(n) => n,
        };
        if shared.closed.load(Relaxed) {
            return Closed::Gone;
        }
        buf.commit(n);
        loop {
            let frame = match buf.next_frame() {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(e) => return Closed::Malformed(e.to_string()),
            };
            let h = frame.header;
            if h.kind < 0 {
                match codec::decode_system(&frame) {
                    Ok(SystemMessage::SenderDescription { id, name }) => {
                        senders.insert(id, name.to_vec());
                    }
                    Ok(SystemMessage::TypeDescription { id, name }) => {
                        types.insert(id, name.to_vec());
                    }
                    Ok(SystemMessage::UdpDescription { ip, port }) => {
                        if peer_ip == Some(IpAddr::V4(ip)) {
                            *lock(&shared.udp_to) = Some(SocketAddrV4::new(ip, port));
                        } else {
                            tracing::warn!(%ip, port, "the client asks for UDP to another host: its reports stay on TCP");
                        }
                    }
                    Ok(_) => {}
                    Err(e) => return Closed::Malformed(e.to_string()),
                }
                if senders.len() + types.len() > MAX_REMOTE_NAMES {
                    return Closed::Malformed("too many names described".into());
                }
                continue;
            }
            let Some(kind) = types.get(&h.kind) else {
                // VRPN drops messages of undescribed types silently.
                continue;
            };
            if kind.as_slice() == codec::PING.as_bytes() {
                if !frame.payload.is_empty() {
                    return Closed::Malformed(format!(
                        "ping with a {}-byte payload",
                        frame.payload.len()
                    ));
                }
                let ours = senders.get(&h.sender).and_then(|n| hub.tracker_id(n));
                if let Some(sender) = ours {
                    let mut pong = Vec::with_capacity(24);
                    codec::encode_frame(&mut pong, Timeval::now(), sender, T_PONG, seq, &[]);
                    seq = seq.wrapping_add(1);
                    hub.stats.pings.fetch_add(1, Relaxed);
                    // A client whose queue is full is not reading: its pong
                    // goes the way of its poses.
                    let _ = tx.try_send(Out::Reliable(pong));
                }
            }
        }
    }
}

/// One summary line's worth of figures.
pub fn summary(hub: &Hub) -> String {
    let s = &hub.stats;
    format!(
        "clients={} accepted={} poses={} dropped={} not_fresh={} refused={} malformed={} stalled={} pings={}",
        hub.clients(),
        s.accepted.load(Relaxed),
        s.poses.load(Relaxed),
        s.dropped.load(Relaxed),
        s.not_fresh.load(Relaxed),
        s.refused.load(Relaxed),
        s.malformed.load(Relaxed),
        s.stalled.load(Relaxed),
        s.pings.load(Relaxed),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lob_parsing_follows_vrpn() {
        assert_eq!(
            parse_lob(b"127.0.0.1 38353\0"),
            Some("127.0.0.1:38353".parse().unwrap())
        );
        assert_eq!(parse_lob(b"127.0.0.1 80\0"), None);
        assert_eq!(parse_lob(b"127.0.0.1\0"), None);
        assert_eq!(parse_lob(b"evil;host 4000\0"), None);
        assert_eq!(parse_lob(b"1.2.3.4 5000 extra\0"), None);
        assert_eq!(parse_lob(&[0xff, 0xfe, 0]), None);
    }

    #[test]
    fn rotation_over_matches_the_decoder() {
        let w = [0.3, -1.2, 2.0];
        let q = rotation_over(w, VEL_QUAT_DT_S);
        let rate = Rate {
            sensor: 0,
            linear: [0.0; 3],
            quat_xyzw: q,
            dt_s: VEL_QUAT_DT_S,
        };
        let back = rate.angular().unwrap();
        for i in 0..3 {
            assert!((back[i] - w[i]).abs() < 1e-9, "{back:?} vs {w:?}");
        }
        assert_eq!(rotation_over([0.0; 3], 0.01), [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn layouts() {
        let t = vec!["head".to_owned(), "wand".to_owned()];
        let per = trackers(&t, &Layout::PerTarget);
        assert_eq!(per.len(), 2);
        assert_eq!(per[1].name, "wand");
        assert_eq!(per[1].sensors, vec!["wand".to_owned()]);
        let one = trackers(&t, &Layout::Sensors("Tracker0".into()));
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].sensors, t);
    }
}
