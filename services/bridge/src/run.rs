//! The running bridge: a zenoh session, a clock responder and estimator, and
//! one thread per direction (iceoryx2 ports are not `Send`: every thread
//! makes its own node and ports).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{ServiceName, ipc};
use iceoryx2::service::port_factory::PortFactory as _;
use trackbus_schema::{
    BRIDGE_ROLE_RENDER, BRIDGE_ROLE_TRACKING, BRIDGED_EXPORTING, BRIDGED_IMPORTING,
    BRIDGED_REFUSED, BRIDGED_WAITING, BridgeStatus, BridgedTarget, BusName, BusStatus, ClockDomain,
    MAX_BRIDGE_PEERS, MAX_BRIDGE_TARGETS, MAX_TARGETS, Name, PeerClock, Pose, PoseHeader, PoseSlot,
    PoseState, RawHeader, RawSample, UNIT_QUATERNION_TOLERANCE, now_nanos, slot,
};
use trackbus_support::{Shutdown, join};
use zenoh::Wait;

use crate::clock::{ClockFilter, Estimate, Exchange, Pending, to_local};
use crate::wire::{self, Header, Kind};

/// Which side of the link this bridge is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// The tracking host: exports poses and status, takes remote drivers'
    /// samples into the local raw queue.
    Tracking,
    /// A render node: imports poses, sends local drivers' samples out.
    Render,
}

impl Role {
    fn code(self) -> u32 {
        match self {
            Self::Tracking => BRIDGE_ROLE_TRACKING,
            Self::Render => BRIDGE_ROLE_RENDER,
        }
    }
}

/// Everything a bridge needs to run.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// The local bus.
    pub bus: BusName,
    /// Name of this host: its clock domain and the name of its status
    /// service `<bus>/v1/bridge/<host>`.
    pub host: Name,
    /// Tracking host or render node.
    pub role: Role,
    /// zenoh endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// zenoh endpoints to connect to.
    pub connect: Vec<String>,
    /// Key prefix of every message, e.g. `trackbus/lab`.
    pub key_prefix: String,
    /// Targets to export (tracking) or import (render); `None`: all.
    pub targets: Option<Vec<Name>>,
    /// Devices whose raw samples are taken in (tracking) or sent (render).
    pub devices: Vec<Name>,
    /// Renderers a bridged target has room for.
    pub max_readers: usize,
    /// Limits raw samples are checked against (the fusion service's).
    pub limits: trackbus_fusion::service::Limits,
    /// How often the clock is exchanged with every peer.
    pub clock_every: Duration,
    /// A zenoh configuration file (json5) to start from: access control,
    /// TLS, authentication (docs/bridge.md); the endpoints above replace its
    /// own.
    pub zenoh_config: Option<std::path::PathBuf>,
    /// TEST ONLY: pretend this host's clock is this far ahead of
    /// CLOCK_MONOTONIC (simulates a second machine on one machine).
    pub test_clock_offset_nanos: i64,
}

/// Why the bridge cannot run.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// zenoh refused the configuration or could not open its session.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// An iceoryx2 service or port could not be made.
    #[error("{service}: {detail}")]
    Bus {
        /// The service.
        service: String,
        /// What went wrong.
        detail: String,
    },
    /// A name could not be made.
    #[error(transparent)]
    Name(#[from] trackbus_schema::NameError),
    /// Joining the bus failed.
    #[error(transparent)]
    Join(#[from] trackbus_support::publish::JoinError),
    /// A worker thread failed.
    #[error("{0}")]
    Worker(String),
}

fn zerr(e: impl std::fmt::Display) -> BridgeError {
    BridgeError::Zenoh(e.to_string())
}

fn bus_err(service: &ServiceName, e: impl std::fmt::Debug) -> BridgeError {
    BridgeError::Bus {
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

/// Most peers (other bridges) a bridge keeps a clock for: as many as its
/// status shows. A clock domain is only a number in a message's header, so
/// any host can make up fresh ones; a peer is kept only after a genuine
/// clock exchange with it, and once all are taken further domains are
/// counted (`peers_dropped`) and dropped.
pub const MAX_PEERS: usize = MAX_BRIDGE_PEERS;
/// A peer silent this long (no message of its domain) is forgotten when a
/// new one needs its place (`peers_expired`): as old as the clock window.
pub const PEER_EXPIRY_NANOS: u64 = CLOCK_MAX_AGE_NANOS;
/// Most target names a render node's bridge handles (imports, or keeps
/// trying to): as many as a fusion service has (`MAX_TARGETS`). Poses of
/// further names are counted (`targets_dropped`) and dropped.
pub const MAX_IMPORTED_TARGETS: usize = MAX_TARGETS;
/// A peer silent this long is forgotten as the origin of a target, so
/// another may take over.
const ORIGIN_TIMEOUT_NANOS: u64 = 1_000_000_000;
/// Clock requests kept for their replies (a request is answered within
/// the query timeout, one clock period: normally one or two are
/// outstanding).
const MAX_PENDING_CLOCK_REQUESTS: usize = 16;
/// Exchanges the clock filter keeps.
const CLOCK_WINDOW: usize = 32;
/// The clock filter forgets exchanges older than this.
const CLOCK_MAX_AGE_NANOS: u64 = 30_000_000_000;
/// Most a pose's stamp may be ahead of the time it was sent, ns.
const MAX_AHEAD_NANOS: u64 = 1_000_000_000;
/// Most a fresh pose may be older than the time it was sent, ns.
const MAX_FRESH_AGE_NANOS: u64 = 10_000_000_000;
/// A message sent longer ago than this (after conversion) is refused.
const MAX_DELIVERY_NANOS: u64 = 10_000_000_000;
/// Farthest position any bridged pose may have, metres.
const MAX_POSITION_M: f64 = 10_000.0;
/// Longest `stale_after_nanos` a bridged pose may carry.
const MAX_STALE_AFTER_NANOS: u64 = 60_000_000_000;

/// What every thread counts, and the peers' clocks.
#[derive(Debug)]
struct State {
    received: u64,
    sent: u64,
    malformed: u64,
    refused: u64,
    unsynced: u64,
    publish_errors: u64,
    raw_in: u64,
    raw_out: u64,
    lost_network: u64,
    lost_stream: u64,
    lost_local: u64,
    peers: HashMap<u32, Peer>,
    targets: Vec<BridgedTarget>,
    /// Clock requests that may still be answered.
    pending: Pending,
    /// New clock domains dropped: all [`MAX_PEERS`] were live.
    peers_dropped: u64,
    /// Peers forgotten after [`PEER_EXPIRY_NANOS`] of silence.
    peers_expired: u64,
    /// Poses of new target names dropped: [`MAX_IMPORTED_TARGETS`] handled.
    targets_dropped: u64,
    /// The newest such name, for the log.
    target_dropped: Name,
    /// Target claims whose services could not be made (tried again).
    claim_errors: u64,
}

#[derive(Debug)]
struct Peer {
    host: Name,
    filter: ClockFilter,
    estimate: Option<Estimate>,
    session: u64,
    t_last: u64,
}

impl State {
    /// Nothing counted yet; clock requests are answered within
    /// `clock_timeout` or forgotten.
    fn new(clock_timeout: Duration) -> Self {
        Self {
            received: 0,
            sent: 0,
            malformed: 0,
            refused: 0,
            unsynced: 0,
            publish_errors: 0,
            raw_in: 0,
            raw_out: 0,
            lost_network: 0,
            lost_stream: 0,
            lost_local: 0,
            peers: HashMap::new(),
            targets: Vec::new(),
            peers_dropped: 0,
            peers_expired: 0,
            targets_dropped: 0,
            target_dropped: Name::EMPTY,
            claim_errors: 0,
            pending: Pending::new(
                MAX_PENDING_CLOCK_REQUESTS,
                MAX_BRIDGE_PEERS,
                // Twice zenoh's timeout: zenoh drops later replies itself.
                u64::try_from(clock_timeout.as_nanos())
                    .unwrap_or(u64::MAX)
                    .saturating_mul(2),
            ),
        }
    }

    fn target(&mut self, name: Name) -> Option<&mut BridgedTarget> {
        if let Some(i) = self.targets.iter().position(|t| t.target == name) {
            return self.targets.get_mut(i);
        }
        if self.targets.len() >= MAX_BRIDGE_TARGETS {
            return None;
        }
        self.targets.push(BridgedTarget {
            target: name,
            ..BridgedTarget::default()
        });
        self.targets.last_mut()
    }

    fn offset_of(&self, domain: u32) -> Option<i64> {
        self.peers
            .get(&domain)
            .and_then(|p| p.estimate)
            .map(|e| e.offset_nanos)
    }

    /// A clock reply that arrived at `t4` (this host's clock as the network
    /// sees it; `now`: the bus clock).
    fn clock_reply(&mut self, own: u32, h: &Header, body: &[u8], t4: u64, now: u64) {
        if h.kind != Kind::ClockReply {
            self.refused += 1;
            return;
        }
        if h.domain == own {
            // Our own responder (a second bridge of this host name).
            return;
        }
        let ([nonce, t2, t3], host) = wire::clock_reply_body(body);
        // A domain is its host name's: a reply cannot speak for another.
        if !host.is_valid() || ClockDomain::of_host(host.as_str()).0 != h.domain {
            self.refused += 1;
            return;
        }
        // Only an answer to a request of ours, with our own t1.
        let Some(t1) = self.pending.answer(nonce, h.domain, t4) else {
            self.refused += 1;
            if self.pending.unmatched == 1 {
                tracing::warn!(
                    host = %host,
                    "a clock reply matching no request was dropped (forged, replayed or late; counted as clock_unmatched)"
                );
            }
            return;
        };
        let Some(e) = Exchange::of(t1, t2, t3, t4) else {
            self.refused += 1;
            return;
        };
        let Some(p) = self.admit(h.domain, h.session, now) else {
            return;
        };
        p.host = host;
        p.filter.add(e);
        p.estimate = p.filter.estimate(e.t_local_nanos);
    }

    /// A message of `domain` arrived at `now`: a known peer is updated;
    /// `false` for a domain with no clock exchange yet — nothing is made
    /// for it, so made-up domains cost no memory (their messages are
    /// `unsynced`).
    fn seen(&mut self, domain: u32, session: u64, now: u64) -> bool {
        match self.peers.get_mut(&domain) {
            Some(p) => {
                p.session = session;
                p.t_last = now;
                true
            }
            None => false,
        }
    }

    /// The peer of `domain` after a genuine clock exchange at `now`, made if
    /// new: when all [`MAX_PEERS`] are taken, peers silent for
    /// [`PEER_EXPIRY_NANOS`] are forgotten first; if all are live, the new
    /// domain is counted and dropped.
    fn admit(&mut self, domain: u32, session: u64, now: u64) -> Option<&mut Peer> {
        if !self.peers.contains_key(&domain) && self.peers.len() >= MAX_PEERS {
            let before = self.peers.len();
            self.peers
                .retain(|_, p| now.saturating_sub(p.t_last) <= PEER_EXPIRY_NANOS);
            let expired = before - self.peers.len();
            if expired > 0 {
                self.peers_expired += expired as u64;
                tracing::info!(expired, "silent peers forgotten");
            }
            if self.peers.len() >= MAX_PEERS {
                self.peers_dropped += 1;
                self.refused += 1;
                if self.peers_dropped == 1 {
                    tracing::warn!(
                        domain = format_args!("{domain:08x}"),
                        "{MAX_PEERS} peers live: a new clock domain is dropped (counted as peers_dropped)"
                    );
                }
                return None;
            }
        }
        let p = self.peers.entry(domain).or_insert_with(|| Peer {
            host: Name::EMPTY,
            filter: ClockFilter::new(CLOCK_WINDOW, CLOCK_MAX_AGE_NANOS),
            estimate: None,
            session,
            t_last: now,
        });
        p.session = session;
        p.t_last = now;
        Some(p)
    }
}

/// This bridge's identity and clock, shared by its threads.
#[derive(Debug)]
struct Ctx {
    cfg: BridgeConfig,
    domain: u32,
    session: u64,
    state: Mutex<State>,
    shutdown: Shutdown,
}

impl Ctx {
    fn state(&self) -> MutexGuard<'_, State> {
        // A panicking worker poisons the lock; the counters stay usable.
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// This host's clock as the network sees it (CLOCK_MONOTONIC plus the
    /// test offset, normally 0).
    fn wire_now(&self) -> u64 {
        self.out_stamp(now_nanos())
    }

    /// A bus stamp in this host's clock as the network sees it.
    fn out_stamp(&self, s: u64) -> u64 {
        if s == 0 {
            return 0;
        }
        let v = i128::from(s) + i128::from(self.cfg.test_clock_offset_nanos);
        u64::try_from(v.max(1)).unwrap_or(u64::MAX)
    }

    /// A peer stamp, `offset` = peer − this host as the network sees it,
    /// in this bus's clock.
    fn in_stamp(&self, r: u64, offset: i64) -> u64 {
        to_local(r, offset.saturating_add(self.cfg.test_clock_offset_nanos))
    }

    fn header(&self, kind: Kind) -> Header {
        Header {
            kind,
            domain: self.domain,
            session: self.session,
            t_send_nanos: self.wire_now(),
        }
    }

    fn key(&self, rest: &str) -> String {
        format!("{}/{rest}", self.cfg.key_prefix)
    }

    fn wants_target(&self, t: &Name) -> bool {
        self.cfg.targets.as_ref().is_none_or(|l| l.contains(t))
    }
}

/// The zenoh configuration of a bridge: peer mode, no multicast scouting
/// (peers are named by endpoints), only the given endpoints.
pub fn zenoh_config(
    base: Option<&std::path::Path>,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, BridgeError> {
    let mut c = match base {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| BridgeError::Zenoh(format!("{}: {e}", p.display())))?,
        None => zenoh::Config::default(),
    };
    let list = |v: &[String]| serde_json::to_string(v).map_err(zerr);
    c.insert_json5("mode", "\"peer\"").map_err(zerr)?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(zerr)?;
    c.insert_json5("listen/endpoints", &list(listen)?)
        .map_err(zerr)?;
    c.insert_json5("connect/endpoints", &list(connect)?)
        .map_err(zerr)?;
    // Keep retrying a peer that is not up yet or went away.
    c.insert_json5("connect/timeout_ms", "-1").map_err(zerr)?;
    c.insert_json5("connect/exit_on_failure", "false")
        .map_err(zerr)?;
    c.insert_json5("listen/exit_on_failure", "true")
        .map_err(zerr)?;
    Ok(c)
}

/// Runs the bridge until `shutdown`.
pub fn run(cfg: BridgeConfig, shutdown: &Shutdown) -> Result<(), BridgeError> {
    let session = zenoh::open(zenoh_config(
        cfg.zenoh_config.as_deref(),
        &cfg.listen,
        &cfg.connect,
    )?)
    .wait()
    .map_err(zerr)?;
    let domain = ClockDomain::of_host(cfg.host.as_str()).0;
    let ctx = Arc::new(Ctx {
        domain,
        session: now_nanos() ^ (u64::from(std::process::id()) << 40),
        state: Mutex::new(State::new(clock_timeout(&cfg))),
        shutdown: shutdown.clone(),
        cfg,
    });
    tracing::info!(
        bus = %ctx.cfg.bus,
        host = %ctx.cfg.host,
        domain = format_args!("{:08x}", domain),
        role = ?ctx.cfg.role,
        listen = ?ctx.cfg.listen,
        connect = ?ctx.cfg.connect,
        prefix = %ctx.cfg.key_prefix,
        "bridge running"
    );
    if ctx.cfg.test_clock_offset_nanos != 0 {
        tracing::warn!(
            offset_ns = ctx.cfg.test_clock_offset_nanos,
            "TEST ONLY: this bridge shifts its clock (--test-clock-offset-ms)"
        );
    }

    let _responder = clock_responder(&ctx, &session)?;
    let mut workers: Vec<(
        &'static str,
        std::thread::JoinHandle<Result<(), BridgeError>>,
    )> = Vec::new();
    let spawn = |name: &'static str, f: fn(Arc<Ctx>, zenoh::Session) -> Result<(), BridgeError>| {
        let (c, s) = (ctx.clone(), session.clone());
        std::thread::Builder::new()
            .name(format!("bridge-{name}"))
            .spawn(move || {
                let r = f(c.clone(), s);
                if r.is_err() {
                    c.shutdown.trigger();
                }
                r
            })
            .map(|h| (name, h))
            .map_err(|e| BridgeError::Worker(format!("cannot start the {name} thread: {e}")))
    };
    workers.push(spawn("clock", clock_client)?);
    match ctx.cfg.role {
        Role::Tracking => {
            workers.push(spawn("poses-out", poses_out)?);
            if !ctx.cfg.devices.is_empty() {
                workers.push(spawn("raw-in", raw_in)?);
            }
        }
        Role::Render => {
            workers.push(spawn("poses-in", poses_in)?);
            if !ctx.cfg.devices.is_empty() {
                workers.push(spawn("raw-out", raw_out)?);
            }
        }
    }

    let result = status_loop(&ctx);
    shutdown.trigger();
    let mut first_err = result.err();
    for (name, h) in workers {
        match h.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::error!(thread = name, "{e}");
                first_err.get_or_insert(e);
            }
            Err(_) => {
                first_err.get_or_insert(BridgeError::Worker(format!("the {name} thread panicked")));
            }
        }
    }
    let _ = session.close().wait();
    let s = ctx.state();
    tracing::info!(
        received = s.received,
        sent = s.sent,
        malformed = s.malformed,
        refused = s.refused,
        unsynced = s.unsynced,
        peers_dropped = s.peers_dropped,
        peers_expired = s.peers_expired,
        clock_unmatched = s.pending.unmatched,
        targets_dropped = s.targets_dropped,
        claim_errors = s.claim_errors,
        "bridge stopped"
    );
    drop(s);
    first_err.map_or(Ok(()), Err)
}

/// Answers clock requests on `<prefix>/clock/<host>`, stamping `t2` on
/// arrival and `t3` just before the reply, inside zenoh's own thread.
fn clock_responder(
    ctx: &Arc<Ctx>,
    session: &zenoh::Session,
) -> Result<zenoh::query::Queryable<()>, BridgeError> {
    let c = ctx.clone();
    session
        .declare_queryable(ctx.key(&format!("clock/{}", ctx.cfg.host)))
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |query| {
            let t2 = c.wire_now();
            let Some(payload) = query.payload() else {
                c.state().malformed += 1;
                return;
            };
            let bytes = payload.to_bytes();
            // The requester's nonce, echoed where NTP has t1.
            let nonce = match wire::decode(&bytes) {
                Ok((h, body)) if h.kind == Kind::ClockRequest && h.domain != c.domain => {
                    wire::clock_request_body(body)
                }
                // Our own request (a second bridge of this host name).
                Ok((h, _)) if h.kind == Kind::ClockRequest => return,
                Ok(_) => {
                    c.state().refused += 1;
                    return;
                }
                Err(_) => {
                    c.state().malformed += 1;
                    return;
                }
            };
            let mut out = Vec::with_capacity(wire::HEADER_BYTES + 56);
            let h = c.header(Kind::ClockReply);
            let t3 = c.wire_now();
            wire::encode_clock_reply(&mut out, &h, [nonce, t2, t3], &c.cfg.host);
            let _ = query.reply(query.key_expr().clone(), out).wait();
        })
        .wait()
        .map_err(zerr)
}

/// A fresh clock-request nonce: SipHash, keyed by std's `RandomState`
/// (random keys from the OS, once per process), of a counter — a keyed PRF,
/// so nobody on the network can predict the next one, without a random
/// number crate.
fn clock_nonce() -> u64 {
    use std::hash::BuildHasher as _;
    static KEYS: std::sync::OnceLock<std::collections::hash_map::RandomState> =
        std::sync::OnceLock::new();
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    KEYS.get_or_init(std::collections::hash_map::RandomState::new)
        .hash_one(n)
}

/// How long a clock request waits for its replies.
fn clock_timeout(cfg: &BridgeConfig) -> Duration {
    cfg.clock_every.max(Duration::from_millis(100))
}

/// Exchanges stamps with every peer every `clock_every`.
fn clock_client(ctx: Arc<Ctx>, session: zenoh::Session) -> Result<(), BridgeError> {
    let key = ctx.key("clock/*");
    let mut req = Vec::with_capacity(wire::HEADER_BYTES + 8);
    while !ctx.shutdown.requested() {
        let h = ctx.header(Kind::ClockRequest);
        // The request carries a nonce; its t1 stays here (clock::Pending).
        let nonce = clock_nonce();
        ctx.state().pending.sent(nonce, h.t_send_nanos);
        wire::encode_clock_request(&mut req, &h, nonce);
        let c = ctx.clone();
        let sent = session
            .get(&key)
            .payload(req.clone())
            .timeout(clock_timeout(&ctx.cfg))
            .callback(move |reply| {
                let t4 = c.wire_now();
                let Ok(sample) = reply.result() else { return };
                let bytes = sample.payload().to_bytes();
                match wire::decode(&bytes) {
                    Ok((h, body)) => c.state().clock_reply(c.domain, &h, body, t4, now_nanos()),
                    Err(_) => c.state().malformed += 1,
                }
            })
            .allowed_destination(zenoh::sample::Locality::Remote)
            .wait();
        if let Err(e) = sent {
            tracing::debug!("clock request failed: {e}");
        }
        ctx.shutdown.sleep(ctx.cfg.clock_every);
    }
    Ok(())
}

/// Publishes this bridge's [`BridgeStatus`] every 200 ms until shutdown.
fn status_loop(ctx: &Arc<Ctx>) -> Result<(), BridgeError> {
    let node = join::<ipc::Service>(&ctx.cfg.bus, &format!("bridge/{}", ctx.cfg.host))?;
    let name = ctx.cfg.bus.bridge_status_service(&ctx.cfg.host)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<BridgeStatus>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .max_publishers(2)
        .max_subscribers(16)
        .open_or_create()
        .map_err(|e| bus_err(&name, e))?;
    let publisher = service
        .publisher_builder()
        .create()
        .map_err(|e| bus_err(&name, e))?;
    let mut next_log = now_nanos() + 10_000_000_000;
    while ctx.shutdown.sleep(Duration::from_millis(200)) {
        let now = now_nanos();
        let snapshot = {
            let mut s = ctx.state();
            let mut out = BridgeStatus::empty();
            out.t_nanos = now;
            out.session = ctx.session;
            out.received = s.received;
            out.sent = s.sent;
            out.malformed = s.malformed;
            out.refused = s.refused;
            out.unsynced = s.unsynced;
            out.publish_errors = s.publish_errors;
            out.raw_in = s.raw_in;
            out.raw_out = s.raw_out;
            out.lost_network = s.lost_network;
            out.lost_stream = s.lost_stream;
            out.lost_local = s.lost_local;
            out.pid = std::process::id();
            out.role = ctx.cfg.role.code();
            out.domain = ctx.domain;
            let mut peers: Vec<(&u32, &mut Peer)> = s.peers.iter_mut().collect();
            peers.sort_by_key(|(d, _)| **d);
            for (i, (d, p)) in peers.into_iter().take(MAX_BRIDGE_PEERS).enumerate() {
                p.estimate = p.filter.estimate(now).or(p.estimate);
                out.peers[i] = PeerClock {
                    host: p.host,
                    domain: *d,
                    synced: u32::from(p.estimate.is_some()),
                    offset_nanos: p.estimate.map_or(0, |e| e.offset_nanos),
                    uncertainty_nanos: p.estimate.map_or(0, |e| e.uncertainty_nanos),
                    rtt_nanos: p.estimate.map_or(0, |e| e.rtt_nanos),
                    exchanges: p.filter.exchanges,
                    t_last_nanos: p.t_last,
                    session: p.session,
                };
                out.peer_count = i as u32 + 1;
            }
            for (i, t) in s.targets.iter().take(MAX_BRIDGE_TARGETS).enumerate() {
                out.targets[i] = *t;
                out.target_count = i as u32 + 1;
            }
            out
        };
        match publisher.loan_uninit() {
            Ok(sample) => {
                let _ = sample.write_payload(snapshot).send();
            }
            Err(e) => tracing::debug!("cannot publish the bridge status: {e:?}"),
        }
        if now >= next_log {
            next_log = now + 10_000_000_000;
            let p = snapshot.peers();
            let (dropped, last) = {
                let s = ctx.state();
                (
                    [
                        s.peers_dropped,
                        s.peers_expired,
                        s.pending.unmatched,
                        s.targets_dropped,
                        s.claim_errors,
                    ],
                    s.target_dropped,
                )
            };
            if dropped.iter().any(|&n| n > 0) {
                tracing::warn!(
                    peers_dropped = dropped[0],
                    peers_expired = dropped[1],
                    clock_unmatched = dropped[2],
                    targets_dropped = dropped[3],
                    last_target_dropped = %last,
                    claim_errors = dropped[4],
                    "bridge limits"
                );
            }
            tracing::info!(
                received = snapshot.received,
                sent = snapshot.sent,
                malformed = snapshot.malformed,
                refused = snapshot.refused,
                unsynced = snapshot.unsynced,
                lost_network = snapshot.lost_network,
                lost_stream = snapshot.lost_stream,
                lost_local = snapshot.lost_local,
                peers = p.len(),
                offset_us = p.first().map_or(0.0, |p| p.offset_nanos as f64 / 1e3),
                uncertainty_us = p.first().map_or(0.0, |p| p.uncertainty_nanos as f64 / 1e3),
                "bridge"
            );
        }
    }
    Ok(())
}

/// A zenoh publisher per key, made on first use; express (no batching):
/// latency over throughput. Congestion control is `Block`: zenoh's default
/// for data (`Drop`) discards a message whenever its transmission queue
/// stays full for longer than `wait_before_drop` (1 ms) — on a busy machine
/// a descheduled I/O thread is enough, and that was the bridge's whole
/// loss. Blocking only holds up this sender thread (the local pose stream
/// buffers meanwhile); a link that stays blocked is closed by zenoh after
/// `wait_before_close` (5 s) and the poses go stale on the far side, as
/// they must.
struct Publishers {
    session: zenoh::Session,
    by_key: HashMap<String, zenoh::pubsub::Publisher<'static>>,
}

impl Publishers {
    fn put(&mut self, key: String, bytes: &[u8]) -> bool {
        if !self.by_key.contains_key(&key) {
            match self
                .session
                .declare_publisher(key.clone())
                .express(true)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
            {
                Ok(p) => {
                    self.by_key.insert(key.clone(), p);
                }
                Err(e) => {
                    tracing::warn!(key, "cannot declare a zenoh publisher: {e}");
                    return false;
                }
            }
        }
        self.by_key
            .get(&key)
            .is_some_and(|p| p.put(bytes.to_vec()).wait().is_ok())
    }
}

/// Tracking host: every pose of the local pose stream (and the bus status
/// five times a second) out to `<prefix>/pose/<target>` (`<prefix>/status`).
fn poses_out(ctx: Arc<Ctx>, session: zenoh::Session) -> Result<(), BridgeError> {
    let bus = trackbus_client::Bus::<ipc::Service>::open_as(
        ctx.cfg.bus.as_str(),
        &format!("bridge/{}/poses-out", ctx.cfg.host),
    )
    .map_err(|e| BridgeError::Worker(e.to_string()))?;
    let mut out = Publishers {
        session,
        by_key: HashMap::new(),
    };
    let mut stream = None;
    let mut status = None;
    let mut said = false;
    let mut buf = Vec::with_capacity(wire::HEADER_BYTES + wire::Kind::Pose.body_bytes());
    let mut next_status = now_nanos();
    // Numbered poses messages (from 1, skipping 0 on wrap): the importing
    // bridge counts the gaps as lost on the network.
    let mut msg_seq = 0u32;
    // Per target (fusion session, newest seq): gaps are poses the local
    // stream dropped before this bridge read them.
    let mut last_seq: HashMap<Name, (u64, u64)> = HashMap::new();
    while !ctx.shutdown.requested() {
        let now = now_nanos();
        if stream.is_none() {
            match bus.pose_stream() {
                Ok(s) => {
                    tracing::info!("exporting the poses of bus {}", ctx.cfg.bus);
                    stream = Some(s);
                }
                Err(e) => {
                    if !said {
                        tracing::info!("waiting for the fusion service: {e}");
                        said = true;
                    }
                    ctx.shutdown.sleep(Duration::from_millis(100));
                    continue;
                }
            }
        }
        if now >= next_status {
            next_status = now + 200_000_000;
            if status.is_none() {
                status = bus.status().ok();
            }
            if let Some(s) = status.as_mut().and_then(|r| r.try_latest()) {
                wire::encode_status(&mut buf, &ctx.header(Kind::Status), &s);
                if out.put(ctx.key("status"), &buf) {
                    ctx.state().sent += 1;
                }
            }
        }
        let Some(st) = stream.as_mut() else { continue };
        let first = match st.next(Duration::from_millis(100)) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!("pose stream: {e}");
                None
            }
        };
        let mut r = first;
        let key = ctx.key(&format!("pose/{}", ctx.cfg.host));
        wire::start_poses(&mut buf, &ctx.header(Kind::Pose));
        let mut flush = |buf: &mut Vec<u8>, out: &mut Publishers| {
            let n = wire::batch_len(buf) as u64;
            if n == 0 {
                return;
            }
            msg_seq = msg_seq.wrapping_add(1).max(1);
            wire::finish_poses(buf, ctx.wire_now(), msg_seq);
            let ok = out.put(key.clone(), buf);
            let mut s = ctx.state();
            if ok {
                s.sent += n;
            } else {
                s.publish_errors += n;
            }
            wire::start_poses(buf, &ctx.header(Kind::Pose));
        };
        while let Some(p) = r {
            let t = p.pose.target;
            if ctx.wants_target(&t) {
                let mut h = p.header;
                let prev = last_seq.insert(t, (h.fusion_session, h.seq));
                if let Some((session, seq)) = prev
                    && session == h.fusion_session
                    && h.seq > seq.saturating_add(1)
                {
                    ctx.state().lost_local += h.seq - seq - 1;
                }
                for s in [
                    &mut h.t_sample_nanos,
                    &mut h.t_read_nanos,
                    &mut h.t_publish_nanos,
                    &mut h.t_fusion_in_nanos,
                    &mut h.t_fusion_out_nanos,
                ] {
                    *s = ctx.out_stamp(*s);
                }
                h.t_bridge_out_nanos = ctx.wire_now();
                // SAFETY: references to local copies are readable.
                unsafe { wire::push_pose(&mut buf, &h, &p.pose) };
                if let Some(e) = ctx.state().target(t) {
                    e.state = BRIDGED_EXPORTING;
                    e.poses += 1;
                    e.t_last_nanos = now_nanos();
                }
                if wire::batch_len(&buf) >= wire::MAX_BATCH {
                    flush(&mut buf, &mut out);
                }
            }
            r = st.try_next();
        }
        flush(&mut buf, &mut out);
    }
    Ok(())
}

/// Checks a pose that arrived from a peer (before its stamps are
/// converted): `Err` with why it is refused.
pub fn check_pose(h: &PoseHeader, p: &Pose) -> Result<(), &'static str> {
    if !p.target.is_valid() {
        return Err("target name invalid");
    }
    let finite = p
        .pos_m
        .iter()
        .chain(&p.wxyz)
        .chain(&p.lin_vel_m_s)
        .chain(&p.ang_vel_rad_s)
        .all(|v| v.is_finite())
        && p.quality.is_finite()
        && p.interocular_m.is_finite();
    if !finite {
        return Err("non-finite number");
    }
    let norm = p.wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
        return Err("orientation is not a unit quaternion");
    }
    if p.pos_m.iter().map(|v| v * v).sum::<f64>().sqrt() > MAX_POSITION_M {
        return Err("position absurdly far");
    }
    if !(0.0..=1.0).contains(&p.quality) || !(0.0..=1.0).contains(&p.interocular_m) {
        return Err("quality or interocular distance out of range");
    }
    if p.state > PoseState::Lost as u32 || p.state == PoseState::None as u32 {
        return Err("unknown or empty state");
    }
    if p.stale_after_nanos > MAX_STALE_AFTER_NANOS {
        return Err("stale_after beyond 60 s");
    }
    if h.source_count as usize > trackbus_schema::MAX_POSE_SOURCES
        || h.fusion_session == 0
        || h.t_sample_nanos == 0
    {
        return Err("header not of a fusion service");
    }
    if h.used_sources().iter().any(|s| !s.device.is_valid()) {
        return Err("a source names no valid device");
    }
    Ok(())
}

/// Checks a pose's stamps against when it was sent (both in the sender's
/// clock).
fn check_pose_stamps(h: &PoseHeader, p: &Pose, t_send: u64) -> Result<(), &'static str> {
    let newest = h
        .t_sample_nanos
        .max(h.t_fusion_out_nanos)
        .max(h.t_bridge_out_nanos);
    if newest > t_send.saturating_add(MAX_AHEAD_NANOS) {
        return Err("stamps later than the message");
    }
    let fresh = matches!(p.state(), PoseState::Ok | PoseState::Predicted);
    if fresh && t_send.saturating_sub(h.t_sample_nanos) > MAX_FRESH_AGE_NANOS {
        return Err("a fresh pose with an old sample time");
    }
    Ok(())
}

/// One imported target's ports on the local bus.
struct TargetOut {
    name: Name,
    slot: Publisher<ipc::Service, PoseSlot, ()>,
    slot_at: *mut PoseSlot,
    pose: Publisher<ipc::Service, Pose, PoseHeader>,
    notifier: Notifier<ipc::Service>,
    _owner: Notifier<ipc::Service>,
    /// `(domain, t_last)` of the peer it is taken from.
    origin: Option<(u32, u64)>,
}

impl Drop for TargetOut {
    fn drop(&mut self) {
        // Tell readers to look for the next writer's slot.
        // SAFETY: `slot_at` points into `slot`'s data segment, alive until
        // `slot` drops after this.
        unsafe { slot::set_open(self.slot_at, false) };
    }
}

/// Claims `target` on the local bus (one bridge per target) and makes its
/// slot, pose and event services as the fusion service would.
fn target_out(
    node: &Node<ipc::Service>,
    bus: &BusName,
    target: Name,
    readers: usize,
) -> Result<Result<TargetOut, String>, BridgeError> {
    let owner_name = bus.import_owner_service(&target)?;
    let _ = node.try_cleanup_dead_nodes();
    let owner_service = node
        .service_builder(&owner_name)
        .event()
        .max_notifiers(1)
        .max_listeners(4)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| bus_err(&owner_name, e))?;
    let owner = match owner_service.notifier_builder().create() {
        Ok(n) => n,
        Err(_) => {
            return Ok(Err(format!(
                "another bridge already imports target {target} on bus {bus}"
            )));
        }
    };
    // A local fusion service that publishes the target holds its slot's
    // publishers: two writers would interleave.
    let slot_name = bus.pose_slot_service(&target)?;
    let slot_service = match node
        .service_builder(&slot_name)
        .publish_subscribe::<PoseSlot>()
        .max_publishers(2)
        .max_subscribers(readers)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .max_nodes(readers + 8)
        .open_or_create()
    {
        Ok(s) => s,
        Err(_) => node
            .service_builder(&slot_name)
            .publish_subscribe::<PoseSlot>()
            .open()
            .map_err(|e| bus_err(&slot_name, e))?,
    };
    if slot_service.dynamic_config().number_of_publishers() > 0 {
        return Ok(Err(format!(
            "target {target} is already published on bus {bus} (by its fusion service or a dead bridge not yet cleaned)"
        )));
    }
    let pose_name = bus.pose_service(&target)?;
    let pose_service = match node
        .service_builder(&pose_name)
        .publish_subscribe::<Pose>()
        .user_header::<PoseHeader>()
        .max_publishers(2)
        .max_subscribers(readers)
        .subscriber_max_buffer_size(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .max_nodes(readers + 8)
        .open_or_create()
    {
        Ok(s) => s,
        Err(_) => node
            .service_builder(&pose_name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .open()
            .map_err(|e| bus_err(&pose_name, e))?,
    };
    let pose = pose_service
        .publisher_builder()
        .create()
        .map_err(|e| bus_err(&pose_name, e))?;
    let event = match node
        .service_builder(&pose_name)
        .event()
        .max_notifiers(2)
        .max_listeners(readers)
        .max_nodes(readers + 10)
        .open_or_create()
    {
        Ok(e) => e,
        Err(_) => node
            .service_builder(&pose_name)
            .event()
            .open()
            .map_err(|e| bus_err(&pose_name, e))?,
    };
    let notifier = event
        .notifier_builder()
        .create()
        .map_err(|e| bus_err(&pose_name, e))?;
    // The slot last: once sent it is open, so every other step that can
    // fail comes first (a slot left open with no writer would hold readers).
    let slot = slot_service
        .publisher_builder()
        .max_loaned_samples(1)
        .create()
        .map_err(|e| bus_err(&slot_name, e))?;
    let sample = slot.loan_uninit().map_err(|e| bus_err(&slot_name, e))?;
    let mut sample = sample.write_payload(PoseSlot::empty(target));
    let slot_at: *mut PoseSlot = sample.payload_mut();
    sample.send().map_err(|e| bus_err(&slot_name, e))?;
    Ok(Ok(TargetOut {
        name: target,
        slot,
        slot_at,
        pose,
        notifier,
        _owner: owner,
        origin: None,
    }))
}

/// The local pose stream `<bus>/v1/poses`, if it can be had: a local fusion
/// service may own it (then this is its second publisher), or the bridge
/// creates it.
struct StreamOut {
    publisher: Publisher<ipc::Service, Pose, PoseHeader>,
    notifier: Option<Notifier<ipc::Service>>,
}

fn stream_out(node: &Node<ipc::Service>, bus: &BusName) -> Option<StreamOut> {
    let name = bus.pose_stream_service().ok()?;
    let service = match node
        .service_builder(&name)
        .publish_subscribe::<Pose>()
        .user_header::<PoseHeader>()
        .max_publishers(2)
        .max_subscribers(4)
        .subscriber_max_buffer_size(65536)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(12)
        .open_or_create()
    {
        Ok(s) => s,
        Err(_) => node
            .service_builder(&name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .open()
            .ok()?,
    };
    let publisher = service.publisher_builder().create().ok()?;
    let notifier = node
        .service_builder(&name)
        .event()
        .open_or_create()
        .ok()
        .and_then(|e| e.notifier_builder().create().ok());
    Some(StreamOut {
        publisher,
        notifier,
    })
}

/// Render node: poses from `<prefix>/pose/*` into the local bus, every
/// stamp converted to this host's clock.
fn poses_in(ctx: Arc<Ctx>, session: zenoh::Session) -> Result<(), BridgeError> {
    let node = join::<ipc::Service>(&ctx.cfg.bus, &format!("bridge/{}/poses-in", ctx.cfg.host))?;
    let sub = session
        .declare_subscriber(ctx.key("pose/*"))
        .with(zenoh::handlers::FifoChannel::new(65536))
        .wait()
        .map_err(zerr)?;
    let status_sub = session
        .declare_subscriber(ctx.key("status"))
        .with(zenoh::handlers::RingChannel::new(1))
        .wait()
        .map_err(zerr)?;
    let mut imports = Imports::new(MAX_IMPORTED_TARGETS);
    let mut stream: Option<StreamOut> = None;
    let mut next_retry = 0u64;
    let mut next_connect = 0u64;
    let prefix = ctx.key("pose/");
    // Per sending bridge (domain, session): the newest message sequence.
    let mut msg_seqs: HashMap<(u32, u64), u32> = HashMap::new();
    // Targets named in the config are claimed at once, so renderers find
    // them before the first pose.
    if let Some(list) = ctx.cfg.targets.clone() {
        for t in list {
            imports.claim(&ctx, &node, t);
        }
    }
    while !ctx.shutdown.requested() {
        let now = now_nanos();
        if now >= next_retry {
            next_retry = now + 1_000_000_000;
            if stream.is_none() {
                stream = stream_out(&node, &ctx.cfg.bus);
            }
            // A refused target is tried again: the other bridge may be gone.
            imports.retry(&ctx, &node);
        }
        if now >= next_connect {
            next_connect = now + 100_000_000;
            for t in &imports.targets {
                let _ = t.slot.update_connections();
            }
        }
        while let Ok(Some(s)) = status_sub.try_recv() {
            let bytes = s.payload().to_bytes();
            match wire::decode(&bytes) {
                Ok((h, _)) if h.kind == Kind::Status && h.domain != ctx.domain => {
                    let mut st = ctx.state();
                    st.seen(h.domain, h.session, now);
                    st.received += 1;
                }
                Ok(_) => ctx.state().refused += 1,
                Err(_) => ctx.state().malformed += 1,
            }
        }
        let sample = match sub.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => return Err(zerr(e)),
        };
        let t_in = now_nanos();
        let bytes = sample.payload().to_bytes();
        let key = sample.key_expr().as_str();
        let (h, body) = match wire::decode(&bytes) {
            Ok((h, body)) if h.kind == Kind::Pose => (h, body),
            Ok(_) | Err(_) => {
                ctx.state().malformed += 1;
                tracing::debug!(key, "malformed message dropped");
                continue;
            }
        };
        if h.domain == ctx.domain || key.strip_prefix(prefix.as_str()).is_none() {
            ctx.state().refused += 1;
            continue;
        }
        let seq = wire::poses_seq(body);
        if seq != 0 {
            if msg_seqs.len() > 4 * MAX_BRIDGE_PEERS {
                // Old sessions of restarted peers: forget them.
                msg_seqs.clear();
            }
            let prev = msg_seqs.insert((h.domain, h.session), seq).unwrap_or(0);
            let gap = wire::seq_gap(prev, seq);
            if gap > 0 {
                ctx.state().lost_network += gap;
                tracing::debug!(gap, "poses messages lost on the network");
            }
        }
        for (ph, pose) in wire::poses_body(body) {
            import_one(&ctx, &node, &mut imports, &mut stream, &h, t_in, ph, pose);
        }
    }
    Ok(())
}

/// One pose of a poses message into the local bus.
#[allow(clippy::too_many_arguments)]
fn import_one(
    ctx: &Ctx,
    node: &Node<ipc::Service>,
    imports: &mut Imports,
    stream: &mut Option<StreamOut>,
    h: &Header,
    t_in: u64,
    mut ph: PoseHeader,
    pose: Pose,
) {
    {
        if let Err(why) =
            check_pose(&ph, &pose).and_then(|()| check_pose_stamps(&ph, &pose, h.t_send_nanos))
        {
            ctx.state().refused += 1;
            tracing::debug!(why, "pose refused");
            return;
        }
        let target = pose.target;
        if !ctx.wants_target(&target) || imports.retrying.contains(&target) {
            return;
        }
        let offset = {
            let mut st = ctx.state();
            st.seen(h.domain, h.session, t_in);
            st.offset_of(h.domain)
        };
        let Some(offset) = offset else {
            ctx.state().unsynced += 1;
            return;
        };
        let t_send_local = ctx.in_stamp(h.t_send_nanos, offset);
        if t_send_local > t_in.saturating_add(MAX_AHEAD_NANOS)
            || t_in.saturating_sub(t_send_local) > MAX_DELIVERY_NANOS
        {
            ctx.state().refused += 1;
            return;
        }
        if !imports.targets.iter().any(|t| t.name == target) {
            imports.claim(ctx, node, target);
        }
        let Some(out) = imports.targets.iter_mut().find(|t| t.name == target) else {
            return;
        };
        // One origin per target: a second host exporting the same target
        // is dropped while the first is live, never interleaved.
        match out.origin {
            Some((d, t_last))
                if d != h.domain && t_in.saturating_sub(t_last) <= ORIGIN_TIMEOUT_NANOS =>
            {
                let mut st = ctx.state();
                st.refused += 1;
                if let Some(e) = st.target(target) {
                    e.other_origin += 1;
                }
                return;
            }
            _ => out.origin = Some((h.domain, t_in)),
        }
        for s in [
            &mut ph.t_sample_nanos,
            &mut ph.t_read_nanos,
            &mut ph.t_publish_nanos,
            &mut ph.t_fusion_in_nanos,
            &mut ph.t_fusion_out_nanos,
            &mut ph.t_bridge_out_nanos,
        ] {
            *s = ctx.in_stamp(*s, offset);
        }
        ph.clock = h.domain;
        let t_pub = now_nanos();
        ph.t_bridge_in_nanos = t_pub;
        let mut pose = pose;
        // The hop delays every pose: a pose is stale two periods after it
        // would have arrived, not two periods after its sample.
        let hop = t_pub.saturating_sub(ph.t_fusion_out_nanos);
        if pose.stale_after_nanos > 0 {
            pose.stale_after_nanos = pose.stale_after_nanos.saturating_add(hop);
        }
        // SAFETY: `slot_at` is this bridge's own slot, written only here.
        unsafe { slot::write(out.slot_at, &ph, &pose) };
        let mut ok = match out.pose.loan_uninit() {
            Ok(mut s) => {
                *s.user_header_mut() = ph;
                s.write_payload(pose).send().is_ok()
            }
            Err(_) => false,
        };
        ok &= out.notifier.notify().is_ok();
        if let Some(so) = stream.as_mut() {
            let sent = match so.publisher.loan_uninit() {
                Ok(mut s) => {
                    *s.user_header_mut() = ph;
                    s.write_payload(pose).send().is_ok()
                }
                Err(_) => false,
            };
            if !sent {
                ctx.state().lost_stream += 1;
            }
            if let Some(n) = &so.notifier {
                let _ = n.notify();
            }
        }
        let mut st = ctx.state();
        st.received += 1;
        if !ok {
            st.publish_errors += 1;
        }
        if let Some(e) = st.target(target) {
            e.state = BRIDGED_IMPORTING;
            e.domain = h.domain;
            e.poses += 1;
            e.t_last_nanos = t_pub;
            e.hop_nanos = t_pub.saturating_sub(ph.t_bridge_out_nanos);
        }
    }
}

/// What a render node's bridge imports: the targets it holds, and the names
/// it keeps trying every second — refused (another bridge or the local
/// fusion service holds them) or whose services could not be made — at most
/// `max` names in all. A name beyond is counted and dropped; a name whose
/// services fail is counted and tried again, never the end of the worker.
struct Imports {
    targets: Vec<TargetOut>,
    retrying: Vec<Name>,
    max: usize,
}

impl Imports {
    fn new(max: usize) -> Self {
        Self {
            targets: Vec::new(),
            retrying: Vec::new(),
            max,
        }
    }

    /// Claims `t` unless it is handled already or `max` names are.
    fn claim(&mut self, ctx: &Ctx, node: &Node<ipc::Service>, t: Name) {
        if self.targets.iter().any(|o| o.name == t) || self.retrying.contains(&t) {
            return;
        }
        if self.targets.len() + self.retrying.len() >= self.max {
            let mut st = ctx.state();
            st.targets_dropped += 1;
            st.refused += 1;
            st.target_dropped = t;
            if st.targets_dropped == 1 {
                tracing::warn!(
                    target = %t,
                    "{} target names handled already: poses of further names are dropped (counted as targets_dropped)",
                    self.max
                );
            }
            return;
        }
        self.try_claim(ctx, node, t);
    }

    /// Tries every name again that could not be claimed.
    fn retry(&mut self, ctx: &Ctx, node: &Node<ipc::Service>) {
        for t in std::mem::take(&mut self.retrying) {
            self.try_claim(ctx, node, t);
        }
    }

    fn try_claim(&mut self, ctx: &Ctx, node: &Node<ipc::Service>, t: Name) {
        let why = match target_out(node, &ctx.cfg.bus, t, ctx.cfg.max_readers) {
            Ok(Ok(out)) => {
                tracing::info!(target = %t, "importing");
                self.targets.push(out);
                if let Some(e) = ctx.state().target(t) {
                    e.state = BRIDGED_WAITING;
                }
                return;
            }
            Ok(Err(why)) => why,
            Err(e) => {
                let mut st = ctx.state();
                st.claim_errors += 1;
                st.publish_errors += 1;
                format!("its services cannot be made: {e}")
            }
        };
        self.retrying.push(t);
        let mut st = ctx.state();
        if let Some(e) = st.target(t) {
            if e.state != BRIDGED_REFUSED {
                tracing::warn!(target = %t, "refused, tried again every second: {why}");
            }
            e.state = BRIDGED_REFUSED;
        }
    }
}

/// The local raw queue's service, opened as a driver opens it.
fn open_raw(
    node: &Node<ipc::Service>,
    bus: &BusName,
) -> Option<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        RawSample,
        RawHeader,
    >,
> {
    let name = bus.raw_service().ok()?;
    node.service_builder(&name)
        .publish_subscribe::<RawSample>()
        .user_header::<RawHeader>()
        .open()
        .ok()
}

/// A publisher on the local raw queue and its event's notifier.
type RawPort = (
    Publisher<ipc::Service, RawSample, RawHeader>,
    Option<Notifier<ipc::Service>>,
);

/// Tracking host: remote drivers' samples from `<prefix>/raw/*` into the
/// local raw queue, checked as the fusion service checks them, device and
/// session kept, stamps converted.
fn raw_in(ctx: Arc<Ctx>, session: zenoh::Session) -> Result<(), BridgeError> {
    let node = join::<ipc::Service>(&ctx.cfg.bus, &format!("bridge/{}/raw-in", ctx.cfg.host))?;
    let sub = session
        .declare_subscriber(ctx.key("raw/*"))
        .with(zenoh::handlers::FifoChannel::new(65536))
        .wait()
        .map_err(zerr)?;
    let prefix = ctx.key("raw/");
    let mut port: Option<RawPort> = None;
    let mut said = false;
    while !ctx.shutdown.requested() {
        if port.is_none() {
            port = open_raw(&node, &ctx.cfg.bus).and_then(|s| {
                let p = s.publisher_builder().create().ok()?;
                let n = ctx
                    .cfg
                    .bus
                    .raw_service()
                    .ok()
                    .and_then(|name| node.service_builder(&name).event().open().ok())
                    .and_then(|e| e.notifier_builder().create().ok());
                Some((p, n))
            });
            if port.is_none() {
                if !said {
                    tracing::info!("waiting for the fusion service's raw queue");
                    said = true;
                }
                ctx.shutdown.sleep(Duration::from_millis(100));
                continue;
            }
        }
        let sample = match sub.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => return Err(zerr(e)),
        };
        let t_in = now_nanos();
        let bytes = sample.payload().to_bytes();
        let key_device = sample
            .key_expr()
            .as_str()
            .strip_prefix(prefix.as_str())
            .unwrap_or("");
        let (h, body) = match wire::decode(&bytes) {
            Ok((h, body)) if h.kind == Kind::Raw => (h, body),
            _ => {
                ctx.state().malformed += 1;
                continue;
            }
        };
        let (mut rh, rs) = wire::raw_body(body);
        if h.domain == ctx.domain
            || rh.device.as_str().is_empty()
            || rh.device.as_str() != key_device
            || !ctx.cfg.devices.contains(&rh.device)
        {
            ctx.state().refused += 1;
            continue;
        }
        let offset = {
            let mut st = ctx.state();
            st.seen(h.domain, h.session, t_in);
            st.offset_of(h.domain)
        };
        let Some(offset) = offset else {
            ctx.state().unsynced += 1;
            continue;
        };
        for s in [
            &mut rh.t_sample_nanos,
            &mut rh.t_read_nanos,
            &mut rh.t_publish_nanos,
        ] {
            *s = ctx.in_stamp(*s, offset);
        }
        rh.clock = ClockDomain::LOCAL.0;
        rh.driver_pid = std::process::id();
        if let Err((why, text)) =
            trackbus_fusion::service::validate(&rh, &rs, t_in, &ctx.cfg.limits)
        {
            ctx.state().refused += 1;
            tracing::debug!(device = %rh.device, why = why.as_str(), "{text}");
            continue;
        }
        let Some((p, n)) = port.as_ref() else {
            continue;
        };
        let ok = match p.loan_uninit() {
            Ok(mut s) => {
                *s.user_header_mut() = rh;
                s.write_payload(rs).send().is_ok()
            }
            Err(_) => false,
        };
        if let Some(n) = n {
            let _ = n.notify();
        }
        let mut st = ctx.state();
        if ok {
            st.raw_in += 1;
            st.received += 1;
        } else {
            st.publish_errors += 1;
        }
    }
    Ok(())
}

/// Render node: the local drivers' samples of the configured devices out to
/// `<prefix>/raw/<device>`.
fn raw_out(ctx: Arc<Ctx>, session: zenoh::Session) -> Result<(), BridgeError> {
    let node = join::<ipc::Service>(&ctx.cfg.bus, &format!("bridge/{}/raw-out", ctx.cfg.host))?;
    let mut out = Publishers {
        session,
        by_key: HashMap::new(),
    };
    let mut said = false;
    let mut buf = Vec::with_capacity(wire::HEADER_BYTES + Kind::Raw.body_bytes());
    let (service, listener) = loop {
        if ctx.shutdown.requested() {
            return Ok(());
        }
        if let Some(s) = open_raw(&node, &ctx.cfg.bus) {
            let l = ctx
                .cfg
                .bus
                .raw_service()
                .ok()
                .and_then(|name| node.service_builder(&name).event().open().ok())
                .and_then(|e| e.listener_builder().create().ok());
            break (s, l);
        }
        if !said {
            tracing::info!("waiting for the local raw queue (a fusion service on this bus)");
            said = true;
        }
        ctx.shutdown.sleep(Duration::from_millis(100));
    };
    let name = ctx.cfg.bus.raw_service()?;
    let buffer = service.static_config().subscriber_max_buffer_size();
    let sub = service
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| bus_err(&name, e))?;
    while !ctx.shutdown.requested() {
        match &listener {
            Some(l) => {
                let _ = l.timed_wait(|_| {}, Duration::from_millis(100));
            }
            None => std::thread::sleep(Duration::from_millis(1)),
        }
        while let Ok(Some(s)) = sub.receive() {
            let rh = s.user_header();
            if !ctx.cfg.devices.contains(&rh.device) {
                continue;
            }
            let mut h = *rh;
            for t in [
                &mut h.t_sample_nanos,
                &mut h.t_read_nanos,
                &mut h.t_publish_nanos,
            ] {
                *t = ctx.out_stamp(*t);
            }
            let payload: *const RawSample = s.payload();
            // SAFETY: `h` is a local copy; `payload` points into the
            // received sample, readable while `s` lives.
            unsafe { wire::encode_raw(&mut buf, &ctx.header(Kind::Raw), &h, payload) };
            let ok = out.put(ctx.key(&format!("raw/{}", h.device)), &buf);
            let mut st = ctx.state();
            if ok {
                st.raw_out += 1;
                st.sent += 1;
            } else {
                st.publish_errors += 1;
            }
        }
    }
    Ok(())
}

/// The offsets and counters a bridge status holds, for tools.
pub fn describe_peer(p: &PeerClock) -> String {
    if p.synced == 0 {
        return format!("{} (not synced yet)", p.host);
    }
    format!(
        "{}: offset {:+.3} ms ± {:.3} ms (rtt {:.3} ms, {} exchanges)",
        p.host,
        p.offset_nanos as f64 / 1e6,
        p.uncertainty_nanos as f64 / 1e6,
        p.rtt_nanos as f64 / 1e6,
        p.exchanges
    )
}

/// The bus status a tracking host sent, for tests and tools.
pub fn status_body(body: &[u8]) -> BusStatus {
    wire::get_pod(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> (PoseHeader, Pose) {
        let h = PoseHeader {
            fusion_session: 7,
            t_sample_nanos: 1_000,
            ..PoseHeader::default()
        };
        let p = Pose {
            quality: 1.0,
            state: PoseState::Ok as u32,
            ..Pose::empty(Name::new("head").expect("valid name"))
        };
        (h, p)
    }

    /// A clock reply of `host` echoing `first` (the nonce of the request),
    /// with the peer's stamps `t2`, `t3`.
    fn clock_reply(host: &str, first: u64, t2: u64, t3: u64) -> (Header, Vec<u8>) {
        let h = Header {
            kind: Kind::ClockReply,
            domain: ClockDomain::of_host(host).0,
            session: 5,
            t_send_nanos: t3,
        };
        let mut out = Vec::new();
        wire::encode_clock_reply(&mut out, &h, [first, t2, t3], &Name::new(host).unwrap());
        (h, out[wire::HEADER_BYTES..].to_vec())
    }

    #[test]
    fn a_forged_or_replayed_clock_reply_does_not_move_the_offset() {
        let mut st = State::new(Duration::from_millis(100));
        let own = ClockDomain::of_host("me").0;
        let peer = ClockDomain::of_host("host-a").0;
        // A genuine exchange: request 77 sent at t1, the peer 5 ms ahead,
        // 200 µs round trip.
        let t1 = 1_000_000_000;
        st.pending.sent(77, t1);
        let (h, body) = clock_reply("host-a", 77, t1 + 5_100_000, t1 + 5_100_000);
        st.clock_reply(own, &h, &body, t1 + 200_000, t1 + 200_000);
        let genuine = st.peers[&peer].estimate.unwrap();
        assert_eq!(genuine.offset_nanos, 5_000_000);
        // A forger answers no request of ours but picks t1 itself, just
        // before it arrives, so that its round trip looks tiny and the
        // minimum-delay filter would prefer its offset of 1 s.
        let t4 = t1 + 50_000_000;
        st.pending.sent(78, t4 - 1_000_000);
        let (h, body) = clock_reply("host-a", t4 - 10, t4 + 1_000_000_000, t4 + 1_000_000_000);
        st.clock_reply(own, &h, &body, t4, t4);
        // And a replay of the genuine reply, later.
        let (h, body) = clock_reply("host-a", 77, t1 + 5_100_000, t1 + 5_100_000);
        st.clock_reply(own, &h, &body, t4 + 1_000, t4 + 1_000);
        let p = &st.peers[&peer];
        assert_eq!(p.filter.exchanges, 1, "only the genuine exchange is used");
        assert_eq!(p.estimate, Some(genuine));
        assert_eq!(st.pending.unmatched, 2);
        // A reply speaking for a domain that is not its host name's.
        let (mut h, body) = clock_reply("host-b", 78, t4, t4);
        h.domain = peer;
        st.clock_reply(own, &h, &body, t4 + 2_000, t4 + 2_000);
        assert_eq!(st.peers[&peer].filter.exchanges, 1);
        // Two unmatched, one speaking for another domain.
        assert_eq!(st.refused, 3);
    }

    #[test]
    fn a_flood_of_fresh_clock_domains_keeps_the_peer_table_bounded() {
        let mut st = State::new(Duration::from_millis(100));
        let own = ClockDomain::of_host("me").0;
        // Poses, status or raw messages of 10 000 made-up domains: nothing
        // is kept for a domain without a clock exchange.
        for d in 1..=10_000u32 {
            assert!(!st.seen(d, 1, 1_000 + u64::from(d)));
        }
        assert!(st.peers.is_empty());
        // A genuine peer, then a rogue that sees our requests answering
        // each under ever new host names (so ever new domains), as many
        // times as a request may be answered.
        let t1 = 1_000_000_000;
        st.pending.sent(1, t1);
        let (h, body) = clock_reply("host-a", 1, t1 + 100_000, t1 + 100_000);
        st.clock_reply(own, &h, &body, t1 + 200_000, t1 + 200_000);
        for r in 0..1_000u64 {
            let t = t1 + 1_000_000 * (r + 1);
            st.pending.sent(100 + r, t);
            for i in 0..MAX_BRIDGE_PEERS - 1 {
                let (h, body) = clock_reply(&format!("rogue-{r}-{i}"), 100 + r, t, t);
                st.clock_reply(own, &h, &body, t + 100, t + 100);
            }
            // The genuine peer keeps answering: it is never pushed out.
            let (h, body) = clock_reply("host-a", 100 + r, t + 100_000, t + 100_000);
            st.clock_reply(own, &h, &body, t + 200_000, t + 200_000);
        }
        assert_eq!(st.peers.len(), MAX_PEERS);
        assert!(st.peers.contains_key(&ClockDomain::of_host("host-a").0));
        assert!(st.peers_dropped > 5_000, "{} dropped", st.peers_dropped);
        // Peers silent for the expiry time make room for a new one.
        let late = t1 + 2_000_000_000 + PEER_EXPIRY_NANOS;
        st.pending.sent(5_000, late);
        let (h, body) = clock_reply("host-c", 5_000, late, late);
        st.clock_reply(own, &h, &body, late + 100, late + 100);
        assert!(st.peers.contains_key(&ClockDomain::of_host("host-c").0));
        assert_eq!(st.peers_expired, MAX_PEERS as u64);
        assert_eq!(st.peers.len(), 1);
    }

    /// A bridge context on a bus of its own, for tests that touch iceoryx2.
    fn test_ctx(bus: &str) -> Ctx {
        let cfg = BridgeConfig {
            bus: BusName::new(&format!("t-{bus}-{}", std::process::id())).unwrap(),
            host: Name::new("me").unwrap(),
            role: Role::Render,
            listen: Vec::new(),
            connect: Vec::new(),
            key_prefix: "trackbus/test".into(),
            targets: None,
            devices: Vec::new(),
            max_readers: 4,
            limits: trackbus_fusion::service::Limits {
                workspace_m: 100.0,
                max_future_nanos: 1_000_000_000,
                max_age_nanos: 1_000_000_000,
            },
            clock_every: Duration::from_millis(100),
            zenoh_config: None,
            test_clock_offset_nanos: 0,
        };
        Ctx {
            domain: ClockDomain::of_host("me").0,
            session: 1,
            state: Mutex::new(State::new(Duration::from_millis(100))),
            shutdown: Shutdown::manual(),
            cfg,
        }
    }

    /// Files of `bus` left in shared memory or iceoryx2's directories,
    /// after its process-wide management segment is removed (as TestBus
    /// does once no node of the bus is left).
    fn leftovers(bus: &BusName) -> Vec<String> {
        trackbus_support::shutdown::remove_global_mgmt_if_idle(&bus.iceoryx_config());
        let prefix = bus.file_prefix();
        let mut found = Vec::new();
        for dir in ["/dev/shm", "/tmp/iceoryx2", "/tmp/iceoryx2/nodes"] {
            for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if name.contains(&prefix) {
                    found.push(format!("{dir}/{name}"));
                }
            }
        }
        found
    }

    #[test]
    fn a_target_whose_services_cannot_be_made_is_skipped_not_fatal() {
        let ctx = test_ctx("bridge-claim");
        {
            let node = join::<ipc::Service>(&ctx.cfg.bus, "bridge/test").unwrap();
            // Someone holds the target's pose service with another type:
            // the bridge cannot make it.
            let clash = Name::new("clash").unwrap();
            let pose_name = ctx.cfg.bus.pose_service(&clash).unwrap();
            let _other = node
                .service_builder(&pose_name)
                .publish_subscribe::<u64>()
                .create()
                .unwrap();
            let mut imports = Imports::new(MAX_IMPORTED_TARGETS);
            imports.claim(&ctx, &node, clash);
            assert_eq!(ctx.state().claim_errors, 1);
            assert_eq!(imports.retrying, vec![clash]);
            // The next target is imported as usual; the failed one is tried
            // again (and fails again), counted each time.
            imports.claim(&ctx, &node, Name::new("fine").unwrap());
            assert_eq!(imports.targets.len(), 1);
            imports.retry(&ctx, &node);
            assert_eq!(ctx.state().claim_errors, 2);
            assert_eq!(imports.retrying, vec![clash]);
            let st = ctx.state();
            let t = st.targets.iter().find(|t| t.target == clash).unwrap();
            assert_eq!(t.state, BRIDGED_REFUSED);
        }
        assert_eq!(leftovers(&ctx.cfg.bus), Vec::<String>::new());
    }

    #[test]
    fn a_flood_of_new_target_names_is_bounded() {
        let ctx = test_ctx("bridge-flood");
        {
            let node = join::<ipc::Service>(&ctx.cfg.bus, "bridge/test").unwrap();
            let mut imports = Imports::new(3);
            for i in 0..70 {
                imports.claim(&ctx, &node, Name::new(&format!("flood-{i}")).unwrap());
            }
            assert_eq!(imports.targets.len(), 3);
            let st = ctx.state();
            assert_eq!((st.targets_dropped, st.refused), (67, 67));
            assert_eq!(st.target_dropped.as_str(), "flood-69");
        }
        assert_eq!(leftovers(&ctx.cfg.bus), Vec::<String>::new());
    }

    #[test]
    fn a_look_alike_target_name_from_the_network_is_refused() {
        let (h, p) = good();
        assert_eq!(check_pose(&h, &p), Ok(()));
        // Prints as "head" but carries bytes after its terminator: it would
        // compare unequal to the real "head" and fill the target table.
        let mut bytes = *p.target.raw_bytes();
        bytes[10] = b'x';
        let look_alike = Pose {
            target: Name::from_raw_bytes(bytes),
            ..p
        };
        assert_eq!(look_alike.target.as_str(), "head");
        assert_eq!(check_pose(&h, &look_alike), Err("target name invalid"));
    }
}
