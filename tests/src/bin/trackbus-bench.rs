//! `trackbus-bench`: the trackbus benchmarks, all in one run, each figure
//! next to a baseline measured in the same run on the same machine.
//!
//! For each wait strategy (busy-poll and event-driven):
//! - (a) two raw iceoryx2 pub-sub hops between three processes, same payload;
//! - (b) the trackbus path: driver publish → fusion service → client read;
//! - (c) two UDP loopback hops between three processes, same payload;
//!
//! then (d) the cost of `LatestPose::latest()` with 1 and with 64 reader
//! processes, and (e) the fusion service's CPU and loss with 64 simulated
//! devices at 1 kHz. Prints a Markdown report with ratios.
//!
//! Every role runs in a process of its own: this binary spawns itself.

use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{NodeBuilder, SignalHandlingMode, ipc};
use trackbus_schema::{
    BusName, Measurement, Name, Pose, Pose6, PoseHeader, RawHeader, RawSample, now_nanos,
};
use trackbus_support::stats::Percentiles;
use trackbus_support::{RawPublisher, Shutdown, Stamps};

#[derive(Debug, Parser)]
#[command(
    name = "trackbus-bench",
    about = "trackbus benchmarks with same-run baselines (see BENCHMARKS.md)"
)]
struct Args {
    #[command(subcommand)]
    role: Option<Role>,
    /// Samples per latency measurement (after warm-up)
    #[arg(long, default_value_t = 10_000)]
    samples: u64,
    /// Sample rate of the latency measurements, Hz
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Seconds of the 64-device load test
    #[arg(long, default_value_t = 10)]
    load_seconds: u64,
    /// Reader processes for the crowded latest() measurement
    #[arg(long, default_value_t = 64)]
    readers: usize,
    /// Skip (e), the 64-device load test
    #[arg(long)]
    no_load: bool,
    /// Frames of the renderer-frame measurement (f), at 90 Hz
    #[arg(long, default_value_t = 2700)]
    frames: u64,
    /// Run only (f), the renderer-frame measurement
    #[arg(long)]
    frames_only: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Wait {
    Spin,
    Event,
}

#[derive(Debug, Subcommand)]
enum Role {
    /// (internal) raw iceoryx2 source
    #[command(hide = true)]
    RawSrc {
        bus: String,
        wait: Wait,
        rate: f64,
        count: u64,
    },
    /// (internal) raw iceoryx2 relay
    #[command(hide = true)]
    RawRelay { bus: String, wait: Wait, count: u64 },
    /// (internal) raw iceoryx2 sink
    #[command(hide = true)]
    RawSink {
        bus: String,
        wait: Wait,
        count: u64,
        warmup: u64,
    },
    /// (internal) UDP source
    #[command(hide = true)]
    UdpSrc { to: String, rate: f64, count: u64 },
    /// (internal) UDP relay
    #[command(hide = true)]
    UdpRelay {
        bind: String,
        to: String,
        wait: Wait,
        count: u64,
    },
    /// (internal) UDP sink
    #[command(hide = true)]
    UdpSink {
        bind: String,
        wait: Wait,
        count: u64,
        warmup: u64,
    },
    /// (internal) trackbus driver publishing through the driver-support path
    #[command(hide = true)]
    TbSrc {
        bus: String,
        devices: String,
        rate: f64,
        count: u64,
    },
    /// (internal) trackbus client reading a target as a renderer would
    #[command(hide = true)]
    TbSink {
        bus: String,
        target: String,
        wait: Wait,
        count: u64,
        warmup: u64,
    },
    /// (internal) latest() cost measurement
    #[command(hide = true)]
    Latest {
        bus: String,
        target: String,
        calls: u64,
    },
    /// (internal) a renderer sleeping to a 90 Hz frame clock, fetching the
    /// newest pose once per frame (`tb`: trackbus, `udp`: drain a socket)
    #[command(hide = true)]
    Frame {
        mode: String,
        /// Bus name (tb) or bind address (udp)
        at: String,
        target: String,
        frames: u64,
    },
    /// (internal) a pose sender on a plain UDP socket at `rate` Hz, until stopped
    #[command(hide = true)]
    UdpPoses { to: String, rate: f64 },
    /// (internal) the VRPN server output serving a synthetic tracker
    /// `Tracker0` (one sensor) at `rate` Hz on 127.0.0.1:`port`, until stopped
    #[command(hide = true)]
    VrpnPoses { port: u16, rate: f64 },
}

fn main() -> Result<()> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let args = Args::parse();
    match args.role {
        None => run_all(&args),
        Some(Role::RawSrc {
            bus,
            wait,
            rate,
            count,
        }) => raw_src(&bus, wait, rate, count),
        Some(Role::RawRelay { bus, wait, count }) => raw_relay(&bus, wait, count),
        Some(Role::RawSink {
            bus,
            wait,
            count,
            warmup,
        }) => raw_sink(&bus, wait, count, warmup),
        Some(Role::UdpSrc { to, rate, count }) => udp_src(&to, rate, count),
        Some(Role::UdpRelay {
            bind,
            to,
            wait,
            count,
        }) => udp_relay(&bind, &to, wait, count),
        Some(Role::UdpSink {
            bind,
            wait,
            count,
            warmup,
        }) => udp_sink(&bind, wait, count, warmup),
        Some(Role::TbSrc {
            bus,
            devices,
            rate,
            count,
        }) => tb_src(&bus, &devices, rate, count),
        Some(Role::TbSink {
            bus,
            target,
            wait,
            count,
            warmup,
        }) => tb_sink(&bus, &target, wait, count, warmup),
        Some(Role::Latest { bus, target, calls }) => latest_cost(&bus, &target, calls),
        Some(Role::Frame {
            mode,
            at,
            target,
            frames,
        }) => frame_reader(&mode, &at, &target, frames),
        Some(Role::UdpPoses { to, rate }) => udp_poses(&to, rate),
        Some(Role::VrpnPoses { port, rate }) => vrpn_poses(port, rate),
    }
}

// ---------------------------------------------------------------- helpers

/// Nearest-rank percentiles, ns.
fn emit(p: &Percentiles, extra: &str) {
    println!(
        "RESULT n={} p50={} p90={} p99={} max={} {extra}",
        p.n, p.p50, p.p90, p.p99, p.max
    );
}

fn parse_result(line: &str) -> Option<(Percentiles, String)> {
    let rest = line.strip_prefix("RESULT ")?;
    let mut p = Percentiles::default();
    let mut extra = Vec::new();
    for kv in rest.split_whitespace() {
        let (k, v) = kv.split_once('=')?;
        match k {
            "n" => p.n = v.parse().ok()?,
            "p50" => p.p50 = v.parse().ok()?,
            "p90" => p.p90 = v.parse().ok()?,
            "p99" => p.p99 = v.parse().ok()?,
            "max" => p.max = v.parse().ok()?,
            _ => extra.push(kv.to_owned()),
        }
    }
    Some((p, extra.join(" ")))
}

fn bus_node(bus: &str) -> Result<Node<ipc::Service>> {
    let b = BusName::new(bus)?;
    NodeBuilder::new()
        .config(&b.iceoryx_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("node: {e:?}"))
}

struct Me(PathBuf);

impl Me {
    fn spawn(&self, args: &[String]) -> Result<Child> {
        Command::new(&self.0)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("spawn a bench role")
    }
}

fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let p = exe.parent().context("exe dir")?.join(name);
    if !p.is_file() {
        bail!(
            "{} is not built; run `cargo build --release --workspace --bins`",
            p.display()
        );
    }
    Ok(p)
}

fn collect_result(child: &mut Child) -> Result<(Percentiles, String)> {
    let out = child.stdout.take().context("stdout")?;
    let mut found = None;
    for line in BufReader::new(out).lines() {
        let line = line?;
        if let Some(r) = parse_result(&line) {
            found = Some(r);
        }
    }
    let status = child.wait()?;
    if !status.success() {
        bail!("a bench role failed: {status}");
    }
    found.context("a bench role printed no result")
}

fn stop(mut c: Child) {
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(c.id() as i32, libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = c.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = c.kill();
    let _ = c.wait();
}

fn pace(start: Instant, i: u64, rate: f64) {
    let due = start + Duration::from_secs_f64(i as f64 / rate);
    let now = Instant::now();
    if due > now {
        std::thread::sleep(due - now);
    }
}

fn sample() -> RawSample {
    RawSample::new(
        0,
        Measurement::Pose(Pose6 {
            pos_m: [0.1, 0.2, 0.3],
            wxyz: [1.0, 0.0, 0.0, 0.0],
        }),
    )
}

const PAYLOAD_BYTES: usize = size_of::<RawHeader>() + size_of::<RawSample>();

// ------------------------------------------------------- raw iceoryx2 hops

type Pub = Publisher<ipc::Service, RawSample, RawHeader>;
type Sub = Subscriber<ipc::Service, RawSample, RawHeader>;

fn hop(
    node: &Node<ipc::Service>,
    bus: &str,
    name: &str,
) -> Result<(Pub, Sub, Notifier<ipc::Service>, Listener<ipc::Service>)> {
    let sname = format!("{bus}/bench/{name}");
    let sname =
        iceoryx2::prelude::ServiceName::new(&sname).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let svc = node
        .service_builder(&sname)
        .publish_subscribe::<RawSample>()
        .user_header::<RawHeader>()
        .max_publishers(2)
        .max_subscribers(4)
        .subscriber_max_buffer_size(256)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let ev = node
        .service_builder(&sname)
        .event()
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok((
        svc.publisher_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
        svc.subscriber_builder()
            .buffer_size(256)
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
        ev.notifier_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
        ev.listener_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
    ))
}

fn send(p: &Pub, n: Option<&Notifier<ipc::Service>>, h: RawHeader, s: &RawSample) {
    if let Ok(c) = p.loan_uninit() {
        let mut c = c.write_payload(*s);
        *c.user_header_mut() = h;
        c.user_header_mut().t_publish_nanos = now_nanos();
        let _ = c.send();
        if let Some(n) = n {
            let _ = n.notify();
        }
    }
}

fn raw_src(bus: &str, wait: Wait, rate: f64, count: u64) -> Result<()> {
    let node = bus_node(bus)?;
    let (p, _s, n, _l) = hop(&node, bus, "hop1")?;
    // Let relay and sink connect.
    std::thread::sleep(Duration::from_millis(500));
    let s = sample();
    let start = Instant::now();
    for i in 0..count {
        pace(start, i, rate);
        let h = RawHeader {
            seq: i,
            ..RawHeader::default()
        };
        send(&p, (wait == Wait::Event).then_some(&n), h, &s);
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

fn raw_relay(bus: &str, wait: Wait, count: u64) -> Result<()> {
    let node = bus_node(bus)?;
    let (_p1, s1, _n1, l1) = hop(&node, bus, "hop1")?;
    let (p2, _s2, n2, _l2) = hop(&node, bus, "hop2")?;
    let mut seen = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while seen < count && Instant::now() < deadline {
        if wait == Wait::Event {
            let _ = l1.timed_wait(|_| {}, Duration::from_millis(100));
        }
        while let Ok(Some(x)) = s1.receive() {
            let h = *x.user_header();
            let v = *x.payload();
            drop(x);
            // Forward with the source's stamp: the sink measures both hops.
            if let Ok(c) = p2.loan_uninit() {
                let mut c = c.write_payload(v);
                *c.user_header_mut() = h;
                let _ = c.send();
                if wait == Wait::Event {
                    let _ = n2.notify();
                }
            }
            seen += 1;
        }
        if wait == Wait::Spin {
            std::hint::spin_loop();
        }
    }
    Ok(())
}

fn raw_sink(bus: &str, wait: Wait, count: u64, warmup: u64) -> Result<()> {
    let node = bus_node(bus)?;
    let (_p, s2, _n, l2) = hop(&node, bus, "hop2")?;
    let mut lat = Vec::with_capacity(count as usize);
    let mut last_seq = None;
    let mut lost = 0u64;
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last_new = Instant::now() + Duration::from_secs(10);
    while (lat.len() as u64) < count - warmup
        && Instant::now() < deadline
        && last_new.elapsed() < Duration::from_secs(2)
    {
        if wait == Wait::Event {
            let _ = l2.timed_wait(|_| {}, Duration::from_millis(100));
        }
        while let Ok(Some(x)) = s2.receive() {
            let t = now_nanos();
            let h = x.user_header();
            if let Some(l) = last_seq
                && h.seq > l + 1
            {
                lost += h.seq - l - 1;
            }
            last_seq = Some(h.seq);
            last_new = Instant::now();
            if h.seq >= warmup {
                lat.push(t.saturating_sub(h.t_publish_nanos));
            }
        }
        if wait == Wait::Spin {
            std::hint::spin_loop();
        }
    }
    emit(&Percentiles::of(&mut lat), &format!("lost={lost}"));
    Ok(())
}

// --------------------------------------------------------------- UDP hops

fn udp_src(to: &str, rate: f64, count: u64) -> Result<()> {
    let sock = UdpSocket::bind("127.0.0.1:0")?;
    sock.connect(to)?;
    std::thread::sleep(Duration::from_millis(500));
    let mut buf = [0u8; PAYLOAD_BYTES];
    let start = Instant::now();
    for i in 0..count {
        pace(start, i, rate);
        buf[8..16].copy_from_slice(&i.to_le_bytes());
        buf[..8].copy_from_slice(&now_nanos().to_le_bytes());
        let _ = sock.send(&buf);
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

fn udp_relay(bind: &str, to: &str, wait: Wait, count: u64) -> Result<()> {
    let rx = UdpSocket::bind(bind)?;
    let tx = UdpSocket::bind("127.0.0.1:0")?;
    tx.connect(to)?;
    rx.set_nonblocking(wait == Wait::Spin)?;
    rx.set_read_timeout(Some(Duration::from_millis(100)))?;
    let mut buf = [0u8; 2048];
    let mut seen = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while seen < count && Instant::now() < deadline {
        match rx.recv(&mut buf) {
            Ok(n) => {
                let _ = tx.send(&buf[..n]);
                seen += 1;
            }
            Err(_) => std::hint::spin_loop(),
        }
    }
    Ok(())
}

fn udp_sink(bind: &str, wait: Wait, count: u64, warmup: u64) -> Result<()> {
    let rx = UdpSocket::bind(bind)?;
    rx.set_nonblocking(wait == Wait::Spin)?;
    rx.set_read_timeout(Some(Duration::from_millis(100)))?;
    let mut buf = [0u8; 2048];
    let mut lat = Vec::with_capacity(count as usize);
    let mut last = None;
    let mut lost = 0u64;
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last_new = Instant::now() + Duration::from_secs(10);
    while (lat.len() as u64) < count - warmup
        && Instant::now() < deadline
        && last_new.elapsed() < Duration::from_secs(2)
    {
        if let Ok(n) = rx.recv(&mut buf) {
            let t = now_nanos();
            if n < 16 {
                continue;
            }
            let sent = u64::from_le_bytes(buf[..8].try_into()?);
            let seq = u64::from_le_bytes(buf[8..16].try_into()?);
            if let Some(l) = last
                && seq > l + 1
            {
                lost += seq - l - 1;
            }
            last = Some(seq);
            last_new = Instant::now();
            if seq >= warmup {
                lat.push(t.saturating_sub(sent));
            }
        } else if wait == Wait::Spin {
            std::hint::spin_loop();
        }
    }
    emit(&Percentiles::of(&mut lat), &format!("lost={lost}"));
    Ok(())
}

// ------------------------------------------------------------ trackbus path

fn tb_src(bus: &str, devices: &str, rate: f64, count: u64) -> Result<()> {
    let bus = BusName::new(bus)?;
    let shutdown = Shutdown::install()?;
    let node = trackbus_support::join::<ipc::Service>(&bus, "driver/bench")?;
    let period = (1e9 / rate) as u64;
    let mut pubs = Vec::new();
    for d in devices.split(',') {
        pubs.push(RawPublisher::open(
            &node,
            &bus,
            Name::new(d)?,
            period,
            &shutdown,
        )?);
    }
    std::thread::sleep(Duration::from_millis(500));
    let s = sample();
    let start = Instant::now();
    let mut i = 0;
    while i < count && !shutdown.requested() {
        pace(start, i, rate);
        for p in &mut pubs {
            let _ = p.publish(Stamps::now(), &s);
        }
        i += 1;
    }
    let published: u64 = pubs.iter().map(|p| p.counters().published).sum();
    println!("RESULT n={published} p50=0 p90=0 p99=0 max=0 published={published}");
    Ok(())
}

fn tb_sink(bus: &str, target: &str, wait: Wait, count: u64, warmup: u64) -> Result<()> {
    let client = trackbus_client::Bus::open_as(bus, "bench-sink")?;
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut reader = loop {
        match client.target(target) {
            Ok(r) => break r,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(e.into()),
        }
    };
    let mut lat = Vec::with_capacity(count as usize);
    let mut last: Option<(u64, u64)> = None;
    let mut lost = 0u64;
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last_new = Instant::now() + Duration::from_secs(10);
    while (lat.len() as u64) < count - warmup
        && Instant::now() < deadline
        && last_new.elapsed() < Duration::from_secs(2)
    {
        let r = match wait {
            Wait::Spin => reader.latest(),
            Wait::Event => reader.wait_for_update(Duration::from_millis(100))?,
        };
        let Some(r) = r else { continue };
        let src = r.header.sources[0];
        let key = (src.session, src.seq);
        if last == Some(key) {
            continue;
        }
        if let Some((s, l)) = last
            && s == key.0
            && key.1 > l + 1
        {
            lost += key.1 - l - 1;
        }
        last = Some(key);
        last_new = Instant::now();
        if src.seq >= warmup {
            lat.push(r.t_read_nanos.saturating_sub(r.header.t_publish_nanos));
        }
    }
    emit(&Percentiles::of(&mut lat), &format!("superseded={lost}"));
    Ok(())
}

fn latest_cost(bus: &str, target: &str, calls: u64) -> Result<()> {
    let client = trackbus_client::Bus::open_as(bus, "bench-latest")?;
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut reader = loop {
        match client.target(target) {
            Ok(r) => break r,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(e.into()),
        }
    };
    while reader.latest().is_none() {
        std::thread::sleep(Duration::from_millis(5));
    }
    // Start together: the parent writes a line when every reader is ready.
    println!("READY");
    std::io::stdout().flush()?;
    let mut go = String::new();
    std::io::stdin().read_line(&mut go)?;
    let mut v = Vec::with_capacity(calls as usize);
    let mut sink = 0.0;
    for _ in 0..calls {
        let t0 = now_nanos();
        let r = reader.latest();
        let t1 = now_nanos();
        if let Some(r) = r {
            sink += r.pose.pos_m[0];
        }
        v.push(t1 - t0);
    }
    // Cost of the clock pair alone, to subtract.
    let mut clock = Vec::with_capacity(10_000);
    for _ in 0..10_000 {
        let t0 = now_nanos();
        let t1 = now_nanos();
        clock.push(t1 - t0);
    }
    let c = Percentiles::of(&mut clock);
    emit(
        &Percentiles::of(&mut v),
        &format!("clock_p50={} sink={}", c.p50, (sink > 0.0) as u8),
    );
    Ok(())
}

// ------------------------------------------------------- renderer frames

/// The frame clock of the renderer-frame measurement (f).
const FRAME_HZ: f64 = 90.0;
/// A pose as it would cross a socket: the size of a pose and its stamps.
const POSE_BYTES: usize = size_of::<PoseHeader>() + size_of::<Pose>();
/// Set in the environment of a frame reader run under strace: no second,
/// hot fetch per frame, so the count is the one fetch's.
const NO_HOT_ENV: &str = "TRACKBUS_BENCH_NO_HOT";

/// How a frame reader gets the newest pose.
enum Fetcher {
    /// The reader, then its bus (dropped in this order).
    Trackbus {
        reader: Box<trackbus_client::LatestPose>,
        _bus: trackbus_client::Bus,
        /// Stamps of the newest pose: where its age comes from.
        stamps: Box<Option<PoseHeader>>,
    },
    Udp {
        sock: UdpSocket,
        buf: Vec<u8>,
        last: Option<u64>,
    },
    /// Reads one cache line of a private page, untouched since the last
    /// frame: the floor of any fetch after a frame's sleep on this machine
    /// (a cold TLB entry and cache line).
    Line(Vec<u64>),
    /// An iceoryx2 subscriber on the pose service, drained as `latest()`
    /// did before the slot: what iceoryx2's subscriber path costs cold.
    Iox {
        sub: Subscriber<ipc::Service, Pose, PoseHeader>,
        _node: Node<ipc::Service>,
        last: Option<u64>,
    },
    /// The VRPN input driver's client, per frame: one `mainloop()` reads
    /// whatever came and keeps the newest pose of sensor 0.
    Vrpn(Box<trackbus_vrpn::Remote>),
}

impl Fetcher {
    /// The newest pose's `(t_sample, t_read)`, if any pose came yet.
    fn fetch(&mut self) -> Option<(u64, u64)> {
        match self {
            Fetcher::Trackbus { reader, stamps, .. } => reader.latest().map(|r| {
                **stamps = Some(r.header);
                (r.header.t_sample_nanos, r.t_read_nanos)
            }),
            Fetcher::Udp { sock, buf, last } => {
                // What a renderer that reads a socket does once per frame:
                // drain it, keep the newest.
                while let Ok(n) = sock.recv(buf) {
                    if n >= 8 {
                        let mut t = [0u8; 8];
                        t.copy_from_slice(&buf[..8]);
                        *last = Some(u64::from_le_bytes(t));
                    }
                }
                last.map(|t| (t, now_nanos()))
            }
            Fetcher::Line(page) => {
                // SAFETY: an index inside the vector.
                std::hint::black_box(unsafe { std::ptr::read_volatile(&page[page.len() / 2]) });
                let t = now_nanos();
                Some((t, t))
            }
            Fetcher::Iox { sub, last, .. } => {
                while let Ok(Some(s)) = sub.receive() {
                    let h = *s.user_header();
                    let p = *s.payload();
                    *last = Some(h.t_sample_nanos);
                    std::hint::black_box(p);
                }
                last.map(|t| (t, now_nanos()))
            }
            Fetcher::Vrpn(remote) => {
                if let Err(e) = remote.mainloop() {
                    eprintln!("trackbus-bench: VRPN client: {e}");
                }
                // The report's time stamp is the sender's sample time on
                // CLOCK_REALTIME (VRPN carries wall time, µs): the age is
                // read against the same clock of this machine.
                let p = remote.newest(0)?;
                std::hint::black_box(p.pose);
                Some((p.stamps.t_device_nanos, realtime_nanos()))
            }
        }
    }
}

fn frame_reader(mode: &str, at: &str, target: &str, frames: u64) -> Result<()> {
    let mut f = match mode {
        "tb" => {
            let client = trackbus_client::Bus::open_as(at, "bench-frame")?;
            let r = client.wait_for_target(target, Duration::from_secs(30))?;
            Fetcher::Trackbus {
                reader: Box::new(r),
                _bus: client,
                stamps: Box::new(None),
            }
        }
        "udp" => {
            let sock = UdpSocket::bind(at)?;
            sock.set_nonblocking(true)?;
            Fetcher::Udp {
                sock,
                buf: vec![0u8; 2048],
                last: None,
            }
        }
        "line" => Fetcher::Line(vec![1; 4 * 4096]),
        "vrpn" => {
            let mut o = trackbus_support::lab::VrpnOptions::new(at);
            // The bench's reader never misses a frame's mainloop() for long.
            o.connect_timeout_ms = 10_000;
            let cfg = trackbus_vrpn::ClientConfig::from_options(&o)?;
            Fetcher::Vrpn(Box::new(trackbus_vrpn::Remote::connect(&cfg)?))
        }
        "iox" => {
            let node = bus_node(at)?;
            let name = BusName::new(at)?.pose_service(&Name::new(target)?)?;
            let deadline = Instant::now() + Duration::from_secs(30);
            let svc = loop {
                match node
                    .service_builder(&name)
                    .publish_subscribe::<Pose>()
                    .user_header::<PoseHeader>()
                    .open()
                {
                    Ok(s) => break s,
                    Err(_) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) => bail!("open {name}: {e:?}"),
                }
            };
            let sub = svc
                .subscriber_builder()
                .buffer_size(1)
                .create()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            Fetcher::Iox {
                sub,
                _node: node,
                last: None,
            }
        }
        other => bail!("unknown frame mode {other}"),
    };
    // Warm up: a second of frames once fresh poses flow.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some((t_sample, t_read)) = f.fetch()
            && t_read.saturating_sub(t_sample) < 50_000_000
        {
            break;
        }
        if Instant::now() > deadline {
            bail!("no fresh pose within 30 s");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let start = Instant::now();
    for i in 0..FRAME_HZ as u64 {
        pace(start, i + 1, FRAME_HZ);
        let _ = f.fetch();
    }
    println!("READY");
    std::io::stdout().flush()?;
    let hot = std::env::var_os(NO_HOT_ENV).is_none();
    let n = frames as usize;
    let (mut fetch, mut second, mut age) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let mut none = 0u64;
    let mut stages: [Vec<u64>; 3] = Default::default();
    // A marker for the syscall count of the strace pass.
    // SAFETY: getppid has no preconditions.
    unsafe { libc::getppid() };
    let start = Instant::now();
    for i in 0..frames {
        // Sleep to the next frame, as a renderer waiting for vsync.
        pace(start, i + 1, FRAME_HZ);
        let t0 = now_nanos();
        let r = f.fetch();
        let t1 = now_nanos();
        fetch.push(t1 - t0);
        match r {
            Some((t_sample, t_read)) => age.push(t_read.saturating_sub(t_sample)),
            None => none += 1,
        }
        if let Fetcher::Trackbus { stamps, .. } = &f
            && let Some(h) = stamps.as_ref()
        {
            // sample → driver publish → fusion in (its wake-up) → fusion out.
            stages[0].push(h.t_publish_nanos.saturating_sub(h.t_sample_nanos));
            stages[1].push(h.t_fusion_in_nanos.saturating_sub(h.t_publish_nanos));
            stages[2].push(h.t_fusion_out_nanos.saturating_sub(h.t_fusion_in_nanos));
        }
        if hot {
            let t2 = now_nanos();
            let _ = f.fetch();
            second.push(now_nanos() - t2);
        }
    }
    // SAFETY: as above.
    unsafe { libc::getppid() };
    let (f50, a) = (Percentiles::of(&mut fetch), Percentiles::of(&mut age));
    let h = Percentiles::of(&mut second);
    let [s0, s1, s2] = stages.map(|mut v| Percentiles::of(&mut v));
    println!(
        "FRAME n={} fetch_p50={} fetch_p99={} hot_p50={} age_p50={} age_p99={} none={none} publish_p50={} wake_p50={} wake_p99={} fusion_p50={}",
        f50.n, f50.p50, f50.p99, h.p50, a.p50, a.p99, s0.p50, s1.p50, s1.p99, s2.p50
    );
    Ok(())
}

/// Nanoseconds of CLOCK_REALTIME, the clock of VRPN's time stamps.
fn realtime_nanos() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_REALTIME always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The project's VRPN server (`trackbus vrpn-serve`'s network side and
/// per-pose encoding) fed by a synthetic tracker instead of the bus: a pose
/// stamped when it is made, at `rate` Hz, as the UDP sender does.
fn vrpn_poses(port: u16, rate: f64) -> Result<()> {
    use trackbus_outputs::vrpn_server::{PoseFeed, Server, ServerConfig, Tracker};
    let cfg = ServerConfig {
        bus: String::new(),
        listen: std::net::Ipv4Addr::LOCALHOST,
        port,
        trackers: vec![Tracker {
            name: "Tracker0".into(),
            sensors: vec!["t0".into()],
        }],
        max_clients: 4,
        queue_len: 64,
        handshake_timeout: Duration::from_secs(5),
        stall_timeout: Duration::from_secs(5),
        // `trackbus vrpn-serve`'s default: a Velocity report after each pose.
        velocity: true,
    };
    let shutdown = Shutdown::manual();
    let server = Server::start_fed(cfg, &shutdown)?;
    let mut feed = PoseFeed::new(1, 0);
    let mut pose = Pose::empty(Name::new("t0")?);
    pose.pos_m = [0.1, 1.6, -0.2];
    let start = Instant::now();
    let mut i = 0u64;
    loop {
        i += 1;
        pace(start, i, rate);
        // Stamped when the sample is taken, as the sim driver does.
        let t = now_nanos();
        pose.pos_m[0] = (i % 1000) as f64 * 1e-3;
        let header = PoseHeader {
            seq: i,
            t_sample_nanos: t,
            t_read_nanos: t,
            ..PoseHeader::default()
        };
        let r = trackbus_client::PoseReading {
            pose,
            header,
            t_read_nanos: t,
        };
        feed.offer(&server.hub, &r);
    }
}

fn udp_poses(to: &str, rate: f64) -> Result<()> {
    let sock = UdpSocket::bind("127.0.0.1:0")?;
    sock.connect(to)?;
    let mut buf = [0u8; POSE_BYTES];
    let start = Instant::now();
    let mut i = 0u64;
    loop {
        i += 1;
        pace(start, i, rate);
        // Stamped when the sample is taken, as the sim driver does.
        buf[..8].copy_from_slice(&now_nanos().to_le_bytes());
        buf[8..16].copy_from_slice(&i.to_le_bytes());
        let _ = sock.send(&buf);
    }
}

// ------------------------------------------------------------ orchestration

fn lab_text(devices: usize, wait: &str) -> String {
    let mut s = format!(
        "[lab]\nname = \"bench\"\n\n[fusion]\nwait = \"{wait}\"\nraw_queue = 1024\nspare_devices = 4\n\n[restart]\npolicy = \"never\"\n"
    );
    for i in 0..devices {
        s.push_str(&format!(
            "\n[devices.d{i}]\ndriver = \"exec\"\ncommand = \"true\"\nrate_hz = 1000\n\n[targets.t{i}]\ndevice = \"d{i}\"\n"
        ));
    }
    s
}

struct Run {
    label: String,
    result: (Percentiles, String),
}

fn run_raw(me: &Me, bus: &str, wait: Wait, args: &Args) -> Result<Run> {
    let w = format!("{wait:?}").to_lowercase();
    let count = args.samples + 500;
    let sink = me.spawn(&[
        "raw-sink".into(),
        bus.into(),
        w.clone(),
        count.to_string(),
        "500".into(),
    ])?;
    let relay = me.spawn(&["raw-relay".into(), bus.into(), w.clone(), count.to_string()])?;
    let src = me.spawn(&[
        "raw-src".into(),
        bus.into(),
        w.clone(),
        args.rate.to_string(),
        count.to_string(),
    ])?;

    let mut sink = sink;
    let r = collect_result(&mut sink)?;
    stop(src);
    stop(relay);
    trackbus_tests::sweep_bus(bus);
    Ok(Run {
        label: format!("(a) raw iceoryx2, 2 hops, {w}"),
        result: r,
    })
}

fn run_udp(me: &Me, wait: Wait, args: &Args, port: u16) -> Result<Run> {
    let w = format!("{wait:?}").to_lowercase();
    let count = args.samples + 500;
    let relay_addr = format!("127.0.0.1:{port}");
    let sink_addr = format!("127.0.0.1:{}", port + 1);
    let mut sink = me.spawn(&[
        "udp-sink".into(),
        sink_addr.clone(),
        w.clone(),
        count.to_string(),
        "500".into(),
    ])?;
    let relay = me.spawn(&[
        "udp-relay".into(),
        relay_addr.clone(),
        sink_addr,
        w.clone(),
        count.to_string(),
    ])?;
    let src = me.spawn(&[
        "udp-src".into(),
        relay_addr,
        args.rate.to_string(),
        count.to_string(),
    ])?;

    let r = collect_result(&mut sink)?;
    stop(src);
    stop(relay);
    Ok(Run {
        label: format!("(c) UDP loopback, 2 hops, {w}"),
        result: r,
    })
}

fn fusion(dir: &Path, bus: &str, devices: usize, wait: &str) -> Result<Child> {
    let lab = dir.join(format!("lab-{devices}-{wait}.toml"));
    std::fs::write(&lab, lab_text(devices, wait))?;
    Command::new(sibling("trackbus-fusion")?)
        .args(["--bus", bus, "--config"])
        .arg(&lab)
        .env("TRACKBUS_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("start trackbus-fusion")
}

fn run_trackbus(me: &Me, dir: &Path, bus: &str, wait: Wait, args: &Args) -> Result<Run> {
    let w = format!("{wait:?}").to_lowercase();
    let f = fusion(dir, bus, 1, &w)?;
    let count = args.samples + 500;
    let mut sink = me.spawn(&[
        "tb-sink".into(),
        bus.into(),
        "t0".into(),
        w.clone(),
        count.to_string(),
        "500".into(),
    ])?;
    let src = me.spawn(&[
        "tb-src".into(),
        bus.into(),
        "d0".into(),
        args.rate.to_string(),
        count.to_string(),
    ])?;

    let r = collect_result(&mut sink)?;
    stop(src);
    stop(f);
    trackbus_tests::sweep_bus(bus);
    Ok(Run {
        label: format!("(b) trackbus driver → fusion → client, {w}"),
        result: r,
    })
}

fn run_latest(me: &Me, dir: &Path, bus: &str, readers: usize) -> Result<(Percentiles, u64)> {
    let f = fusion(dir, bus, 1, "event")?;
    let src = me.spawn(&[
        "tb-src".into(),
        bus.into(),
        "d0".into(),
        "1000".into(),
        "100000000".into(),
    ])?;
    let calls = 200_000u64;
    let mut kids = Vec::new();
    for _ in 0..readers {
        let c = Command::new(&me.0)
            .args(["latest", bus, "t0", &calls.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()?;
        kids.push(c);
    }
    let mut outs = Vec::new();
    for k in &mut kids {
        let mut r = BufReader::new(k.stdout.take().context("stdout")?);
        let mut line = String::new();
        r.read_line(&mut line)?;
        if line.trim() != "READY" {
            bail!("a latest() reader did not get ready: {line:?}");
        }
        outs.push(r);
    }
    for k in &mut kids {
        writeln!(k.stdin.as_mut().context("stdin")?, "go")?;
    }
    let mut p50s = Vec::new();
    let mut p99 = 0;
    let mut clock = Vec::new();
    for (k, r) in kids.iter_mut().zip(outs) {
        for line in r.lines() {
            if let Some((p, extra)) = parse_result(&line?) {
                p50s.push(p.p50);
                p99 = p99.max(p.p99);
                if let Some(c) = extra
                    .split_whitespace()
                    .find_map(|kv| kv.strip_prefix("clock_p50="))
                {
                    clock.push(c.parse::<u64>().unwrap_or(0));
                }
            }
        }
        k.wait()?;
    }
    stop(src);
    stop(f);
    trackbus_tests::sweep_bus(bus);
    let p = Percentiles::of(&mut p50s);
    let c = Percentiles::of(&mut clock);
    Ok((
        Percentiles {
            n: readers,
            p50: p.p50,
            p90: p.p90,
            p99,
            p999: p99, // only the median of p50s and the worst p99 are aggregated
            max: p.max,
        },
        c.p50,
    ))
}

fn proc_cpu_ticks(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = s.rsplit(')').next()?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 after ')'.
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

fn run_load(me: &Me, dir: &Path, bus: &str, args: &Args, wait: &str) -> Result<String> {
    let devices = 64;
    let f = fusion(dir, bus, devices, wait)?;
    let fpid = f.id();
    let count = args.load_seconds * 1000;
    let mut srcs = Vec::new();
    for g in 0..4 {
        let ids: Vec<String> = (g * 16..(g + 1) * 16).map(|i| format!("d{i}")).collect();
        srcs.push(me.spawn(&[
            "tb-src".into(),
            bus.into(),
            ids.join(","),
            "1000".into(),
            count.to_string(),
        ])?);
    }
    // Measure the fusion service's CPU over the steady part of the run.
    std::thread::sleep(Duration::from_secs(2));
    let t0 = Instant::now();
    let c0 = proc_cpu_ticks(fpid).unwrap_or(0);
    std::thread::sleep(Duration::from_secs(
        args.load_seconds.saturating_sub(4).max(2),
    ));
    let c1 = proc_cpu_ticks(fpid).unwrap_or(0);
    let wall = t0.elapsed().as_secs_f64();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let cpu = (c1 - c0) as f64 / hz / wall * 100.0;
    let mut published = 0;
    for mut s in srcs {
        let (_, extra) = collect_result(&mut s)?;
        published += extra
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix("published="))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0);
    }
    std::thread::sleep(Duration::from_millis(500));
    // What the fusion service saw, from its status.
    let client = trackbus_client::Bus::open_as(bus, "bench-status")?;
    let mut status = client.status()?;
    let s = status.latest(Duration::from_secs(3)).context("no status")?;
    let received: u64 = s.devices().iter().map(|d| d.received).sum();
    let dropped: u64 = s.devices().iter().map(|d| d.dropped).sum();
    drop(status);
    drop(client);
    stop(f);
    trackbus_tests::sweep_bus(bus);
    Ok(format!(
        "| {wait} | 64 × 1 kHz | {published} | {received} | {dropped} | {:.1} % |",
        cpu
    ))
}

/// `key=value` figures of a frame reader.
type Figures = Vec<(String, u64)>;
/// `(process, % of a core)`.
type Cpu = Vec<(String, f64)>;

/// What one renderer-frame run measured.
struct FrameRun {
    label: &'static str,
    /// `key=value` pairs of the reader's FRAME line.
    figures: Figures,
    syscalls_per_frame: f64,
    /// `(process, % of a core)` of every process of the delivery chain.
    cpu: Cpu,
}

impl FrameRun {
    fn get(&self, key: &str) -> u64 {
        self.figures
            .iter()
            .find(|(k, _)| k == key)
            .map_or(0, |(_, v)| *v)
    }
}

/// The children of `pid` with their command names.
fn children(pid: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Some(p) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else {
            continue;
        };
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let ppid = stat[close + 1..]
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse::<u32>().ok());
        if ppid == Some(pid) {
            out.push((p, stat[open + 1..close].to_owned()));
        }
    }
    out
}

/// Runs a frame reader to its READY line, measures the CPU of `chain`
/// over its frames, and parses its FRAME line.
fn frame_pass(me: &Me, args: &[String], chain: &[(u32, String)]) -> Result<(Figures, Cpu)> {
    let mut reader = me.spawn(args)?;
    let out = reader.stdout.take().context("stdout")?;
    let mut lines = BufReader::new(out).lines();
    let mut ready = false;
    for line in lines.by_ref() {
        if line?.trim() == "READY" {
            ready = true;
            break;
        }
    }
    if !ready {
        let _ = reader.wait();
        bail!("the frame reader did not get ready");
    }
    let t0 = Instant::now();
    let c0: Vec<u64> = chain
        .iter()
        .map(|(p, _)| proc_cpu_ticks(*p).unwrap_or(0))
        .collect();
    let mut figures = Vec::new();
    for line in lines {
        let line = line?;
        if let Some(rest) = line.strip_prefix("FRAME ") {
            for kv in rest.split_whitespace() {
                if let Some((k, v)) = kv.split_once('=') {
                    figures.push((k.to_owned(), v.parse().unwrap_or(0)));
                }
            }
            // CPU over the frames only, not the reader's exit.
            break;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let cpu = chain
        .iter()
        .zip(c0)
        .map(|((p, name), c0)| {
            let c1 = proc_cpu_ticks(*p).unwrap_or(c0);
            (name.clone(), (c1 - c0) as f64 / hz / wall * 100.0)
        })
        .collect();
    let status = reader.wait()?;
    if !status.success() || figures.is_empty() {
        bail!("the frame reader failed: {status}");
    }
    Ok((figures, cpu))
}

/// System calls the reader's frame loop makes per frame, besides its
/// sleep: the reader runs under `strace -f` and the calls between its two
/// `getppid` markers are counted.
fn syscalls_per_frame(me: &Me, dir: &Path, args: &[String], frames: u64) -> Result<f64> {
    let log = dir.join(format!("strace-{}.txt", args[1]));
    let status = Command::new("strace")
        .args(["-f", "-qq", "-o"])
        .arg(&log)
        .arg(&me.0)
        .args(args)
        .env(NO_HOT_ENV, "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .context("run strace (apt-get install strace)")?;
    if !status.success() {
        bail!("the frame reader under strace failed: {status}");
    }
    let text = std::fs::read_to_string(&log)?;
    let _ = std::fs::remove_file(&log);
    let mut inside = false;
    let mut calls = 0u64;
    for line in text.lines() {
        let call = line.split_whitespace().nth(1).unwrap_or("");
        if call.starts_with("getppid(") {
            if inside {
                break;
            }
            inside = true;
            continue;
        }
        if inside
            && !call.starts_with("clock_nanosleep(")
            && !call.starts_with("<...")
            && !call.starts_with("+++")
            && !call.starts_with("---")
        {
            calls += 1;
        }
    }
    Ok(calls as f64 / frames as f64)
}

fn frame_lab() -> &'static str {
    "[lab]\nname = \"bench-frames\"\n\n[fusion]\nwait = \"event\"\n\n[restart]\npolicy = \"never\"\n\n[devices.d0]\ndriver = \"sim\"\nrate_hz = 1000\n\n[targets.t0]\ndevice = \"d0\"\n"
}

/// (f) The renderer's view: a reader sleeping to a 90 Hz frame clock,
/// fetching the newest pose once per frame, through trackbus (one sim
/// device at 1 kHz under `trackbus up`) and by draining a UDP socket fed at
/// 1 kHz, in the same run.
fn run_frames(me: &Me, dir: &Path, args: &Args, pid: u32) -> Result<Vec<FrameRun>> {
    let frames = args.frames.to_string();
    let strace_frames = 300u64;
    let mut runs = Vec::new();

    // trackbus
    let bus = format!("bench-frame-{pid}");
    let lab = dir.join("lab-frames.toml");
    std::fs::write(&lab, frame_lab())?;
    let up = Command::new(sibling("trackbus")?)
        .args(["up", "--no-ui", "--bus", &bus])
        .arg(&lab)
        .env("TRACKBUS_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .context("start trackbus up")?;
    let result = (|| -> Result<(FrameRun, FrameRun)> {
        let reader = |mode: &str, n: &str| {
            vec![
                "frame".into(),
                mode.into(),
                bus.clone(),
                "t0".into(),
                n.into(),
            ]
        };
        let strace_n = strace_frames.to_string();
        // Fusion and the driver are up once a fresh pose can be read.
        frame_pass(me, &reader("tb", "10"), &[])?;
        let mut chain = vec![(up.id(), "trackbus up".to_owned())];
        chain.extend(children(up.id()));
        let (figures, cpu) = frame_pass(me, &reader("tb", &frames), &chain)?;
        let sys = syscalls_per_frame(me, dir, &reader("tb", &strace_n), strace_frames)?;
        let tb = FrameRun {
            label: "trackbus `latest()`",
            figures,
            syscalls_per_frame: sys,
            cpu,
        };
        // The same chain read through a plain iceoryx2 subscriber.
        let (figures, _) = frame_pass(me, &reader("iox", &frames), &[])?;
        let sys = syscalls_per_frame(me, dir, &reader("iox", &strace_n), strace_frames)?;
        let iox = FrameRun {
            label: "iceoryx2 subscriber drain (`latest()` before the slot)",
            figures,
            syscalls_per_frame: sys,
            cpu: Vec::new(),
        };
        Ok((tb, iox))
    })();
    stop(up);
    trackbus_tests::sweep_bus(&bus);
    // No node of the bus is left: its global management segment goes too.
    trackbus_support::shutdown::remove_global_mgmt_if_idle(&BusName::new(&bus)?.iceoryx_config());
    let (tb, iox) = result?;
    runs.push(tb);

    // UDP drain
    let port = 41000 + (pid % 1000) as u16 * 2;
    let at = format!("127.0.0.1:{port}");
    let sender = me.spawn(&["udp-poses".into(), at.clone(), "1000".into()])?;
    let result = (|| -> Result<FrameRun> {
        let reader = |n: &str| {
            vec![
                "frame".into(),
                "udp".into(),
                at.clone(),
                "-".into(),
                n.into(),
            ]
        };
        let chain = vec![(sender.id(), "sender".to_owned())];
        let (figures, cpu) = frame_pass(me, &reader(&frames), &chain)?;
        let sys = syscalls_per_frame(me, dir, &reader(&strace_frames.to_string()), strace_frames)?;
        Ok(FrameRun {
            label: "UDP drain",
            figures,
            syscalls_per_frame: sys,
            cpu,
        })
    })();
    stop(sender);
    runs.push(result?);
    runs.push(iox);
    let floor = |n: &str| {
        vec![
            "frame".into(),
            "line".into(),
            "-".into(),
            "-".into(),
            n.into(),
        ]
    };
    let (figures, _) = frame_pass(me, &floor(&frames), &[])?;
    runs.push(FrameRun {
        label: "floor: one cache line of a page untouched for a frame",
        figures,
        syscalls_per_frame: 0.0,
        cpu: Vec::new(),
    });
    runs.extend(run_frames_vrpn(me, dir, args, pid)?);
    Ok(runs)
}

/// (f), VRPN: the VRPN input driver's client read per frame with
/// `mainloop()`, against the project's VRPN server serving a synthetic
/// tracker at 1 kHz, in VRPN's default UDP mode and in `tcp://` mode.
fn run_frames_vrpn(me: &Me, dir: &Path, args: &Args, pid: u32) -> Result<Vec<FrameRun>> {
    let frames = args.frames.to_string();
    let strace_frames = 300u64;
    let port = 43000 + (pid % 1000) as u16 * 2;
    let sender = me.spawn(&["vrpn-poses".into(), port.to_string(), "1000".into()])?;
    let result = (|| -> Result<Vec<FrameRun>> {
        let mut runs = Vec::new();
        let modes: [(&'static str, String); 2] = [
            (
                "VRPN client `mainloop()`, UDP",
                format!("Tracker0@127.0.0.1:{port}"),
            ),
            (
                "VRPN client `mainloop()`, TCP",
                format!("Tracker0@tcp://127.0.0.1:{port}"),
            ),
        ];
        for (label, at) in modes {
            let reader = |n: &str| {
                vec![
                    "frame".into(),
                    "vrpn".into(),
                    at.clone(),
                    "-".into(),
                    n.into(),
                ]
            };
            let chain = vec![(sender.id(), "server".to_owned())];
            let (figures, cpu) = frame_pass(me, &reader(&frames), &chain)?;
            let sys =
                syscalls_per_frame(me, dir, &reader(&strace_frames.to_string()), strace_frames)?;
            runs.push(FrameRun {
                label,
                figures,
                syscalls_per_frame: sys,
                cpu,
            });
        }
        Ok(runs)
    })();
    stop(sender);
    result
}

fn print_frames(runs: &[FrameRun], frames: u64) {
    println!(
        "\n## (f) Renderer frames: {frames} frames at 90 Hz, the first fetch after each frame's sleep\n"
    );
    println!(
        "| path | fetch p50 µs | fetch p99 µs | second fetch p50 µs | system calls per fetch | pose age at read p50 µs | p99 µs | CPU of the delivery chain, % of a core |\n|---|---|---|---|---|---|---|---|"
    );
    for r in runs {
        let total: f64 = r.cpu.iter().map(|c| c.1).sum();
        let parts: Vec<String> = r.cpu.iter().map(|(n, c)| format!("{n} {c:.2}")).collect();
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.1} | {} | {} | {total:.2} ({}) |",
            r.label,
            r.get("fetch_p50") as f64 / 1000.0,
            r.get("fetch_p99") as f64 / 1000.0,
            r.get("hot_p50") as f64 / 1000.0,
            r.syscalls_per_frame,
            us(r.get("age_p50")),
            us(r.get("age_p99")),
            parts.join(", ")
        );
    }
    if let [tb, udp, iox, floor, ..] = runs {
        let sup = tb
            .cpu
            .iter()
            .find(|c| c.0 == "trackbus up")
            .map_or(0.0, |c| c.1);
        println!(
            "\nWhere a trackbus pose's age comes from (p50 of the poses read): sample → driver publish {:.1} µs, publish → fusion in {:.1} µs (p99 {:.1}), fusion in → out {:.1} µs; the rest is the frame's phase against the 1 kHz samples.",
            tb.get("publish_p50") as f64 / 1000.0,
            tb.get("wake_p50") as f64 / 1000.0,
            tb.get("wake_p99") as f64 / 1000.0,
            tb.get("fusion_p50") as f64 / 1000.0,
        );
        println!(
            "\nUDP drain / trackbus fetch p50: **{:.1}×** (iceoryx2 subscriber / trackbus: {:.1}×; trackbus / floor: {:.1}×); pose age trackbus / UDP: p50 **{:.3}**, p99 **{:.3}**; supervisor {sup:.2} % of a core.",
            udp.get("fetch_p50") as f64 / tb.get("fetch_p50").max(1) as f64,
            iox.get("fetch_p50") as f64 / tb.get("fetch_p50").max(1) as f64,
            tb.get("fetch_p50") as f64 / floor.get("fetch_p50").max(1) as f64,
            tb.get("age_p50") as f64 / udp.get("age_p50").max(1) as f64,
            tb.get("age_p99") as f64 / udp.get("age_p99").max(1) as f64,
        );
    }
}

/// The same run's VRPN client against trackbus and the UDP drain.
fn print_frames_vrpn(runs: &[FrameRun]) {
    let (Some(tb), Some(udp)) = (runs.first(), runs.get(1)) else {
        return;
    };
    let ratio = |a: u64, b: u64| a as f64 / b.max(1) as f64;
    for v in runs.iter().filter(|r| r.label.starts_with("VRPN")) {
        println!(
            "\n{} / trackbus, same run: fetch p50 **{:.1}×**, p99 {:.1}×; pose age trackbus / VRPN: p50 **{:.3}**, p99 **{:.3}**; VRPN / UDP drain fetch p50 {:.2}×.",
            v.label,
            ratio(v.get("fetch_p50"), tb.get("fetch_p50")),
            ratio(v.get("fetch_p99"), tb.get("fetch_p99")),
            ratio(tb.get("age_p50"), v.get("age_p50")),
            ratio(tb.get("age_p99"), v.get("age_p99")),
            ratio(v.get("fetch_p50"), udp.get("fetch_p50")),
        );
    }
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

fn run_all(args: &Args) -> Result<()> {
    // What earlier, interrupted runs left behind.
    trackbus_tests::sweep_dead_buses("bench-");
    let me = Me(std::env::current_exe()?);
    let dir = std::env::temp_dir().join(format!("trackbus-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let pid = std::process::id();
    eprintln!(
        "trackbus-bench: {} samples at {} Hz per latency run; payload {} bytes",
        args.samples, args.rate, PAYLOAD_BYTES
    );
    if args.frames_only {
        eprintln!("  (f) renderer frames...");
        let runs = run_frames(&me, &dir, args, pid)?;
        let _ = std::fs::remove_dir_all(&dir);
        print_frames(&runs, args.frames);
        print_frames_vrpn(&runs);
        return Ok(());
    }
    let mut rows = Vec::new();
    let mut ratios = Vec::new();
    for (k, wait) in [Wait::Spin, Wait::Event].into_iter().enumerate() {
        eprintln!("  {wait:?}: raw iceoryx2...");
        let a = run_raw(&me, &format!("bench-raw-{k}-{pid}"), wait, args)?;
        eprintln!("  {wait:?}: trackbus...");
        let b = run_trackbus(&me, &dir, &format!("bench-tb-{k}-{pid}"), wait, args)?;
        eprintln!("  {wait:?}: UDP...");
        let c = run_udp(
            &me,
            wait,
            args,
            39000 + (pid % 1000) as u16 * 4 + k as u16 * 2,
        )?;
        let (pa, pb, pc) = (a.result.0, b.result.0, c.result.0);
        ratios.push(format!(
            "| {} | {:.2} | {:.2} | {:.1} | {:.1} |",
            format!("{wait:?}").to_lowercase(),
            pb.p50 as f64 / pa.p50.max(1) as f64,
            pb.p99 as f64 / pa.p99.max(1) as f64,
            pc.p50 as f64 / pb.p50.max(1) as f64,
            pc.p99 as f64 / pb.p99.max(1) as f64,
        ));
        for r in [a, b, c] {
            let (p, extra) = &r.result;
            rows.push(format!(
                "| {} | {} | {} | {} | {} | {} | {} |",
                r.label,
                p.n,
                us(p.p50),
                us(p.p90),
                us(p.p99),
                us(p.max),
                extra
            ));
        }
    }
    eprintln!("  latest() with 1 reader...");
    let (one, clock1) = run_latest(&me, &dir, &format!("bench-l1-{pid}"), 1)?;
    eprintln!("  latest() with {} readers...", args.readers);
    let (many, clock64) = run_latest(&me, &dir, &format!("bench-l64-{pid}"), args.readers)?;
    let mut load = Vec::new();
    if !args.no_load {
        for wait in ["event", "spin"] {
            eprintln!("  64 devices at 1 kHz, fusion {wait}...");
            load.push(run_load(
                &me,
                &dir,
                &format!("bench-load-{wait}-{pid}"),
                args,
                wait,
            )?);
        }
    }
    eprintln!("  (f) renderer frames...");
    let frame_runs = run_frames(&me, &dir, args, pid)?;
    let _ = std::fs::remove_dir_all(&dir);

    println!(
        "## One-way latency, µs ({} samples at {} Hz, {} B payload)\n",
        args.samples, args.rate, PAYLOAD_BYTES
    );
    println!("| path | n | p50 | p90 | p99 | max | notes |\n|---|---|---|---|---|---|---|");
    for r in rows {
        println!("{r}");
    }
    println!("\n## Ratios (same run)\n");
    println!(
        "| wait | trackbus / raw iceoryx2 p50 | trackbus / raw iceoryx2 p99 | UDP / trackbus p50 | UDP / trackbus p99 |\n|---|---|---|---|---|"
    );
    for r in ratios {
        println!("{r}");
    }
    println!(
        "\n## latest() cost, ns per call (clock pair p50 included: {clock1} / {clock64} ns)\n"
    );
    println!("| readers | median of readers' p50 | worst reader's p99 |\n|---|---|---|");
    println!("| 1 | {} | {} |", one.p50, one.p99);
    println!("| {} | {} | {} |", many.n, many.p50, many.p99);
    if !load.is_empty() {
        println!(
            "\n## 64 devices × 1 kHz into one fusion service ({} s)\n",
            args.load_seconds
        );
        println!(
            "| fusion wait | load | published | received by fusion | dropped (sequence gaps) | fusion CPU |\n|---|---|---|---|---|---|"
        );
        for l in load {
            println!("{l}");
        }
    }
    print_frames(&frame_runs, args.frames);
    print_frames_vrpn(&frame_runs);
    Ok(())
}
