//! The bridge hop, measured: `cargo bench -p trackbus_bridge --bench hop`
//! (build the bridge first: `cargo build --release -p trackbus_bridge`).
//!
//! Two buses on this machine stand in for two hosts. This process plays the
//! fusion service on bus A (it publishes `<A>/v1/poses` as the fusion
//! service does) and a renderer on bus B (it reads B's pose stream, woken by
//! its event); two `trackbus-bridge` processes carry the poses over zenoh on
//! loopback TCP. One-way latency is measured against the send time of each
//! pose, remembered by sequence number (no clock estimate involved).
//!
//! Baselines, in the same run:
//! - the local bus alone: the same poses read on A's own stream;
//! - a plain zenoh pub/sub hop: two zenoh sessions in this process, the
//!   same 504-byte messages, express (no batching), one subscriber thread,
//!   with the bridge's congestion control (`Block`) and, to show what it
//!   changes, zenoh's default for data (`Drop`).
//!
//! Loss is counted after the readers drained (no pose for 1 s, at most
//! 15 s after the last send), so a late pose is not counted as lost; the
//! bridges' own counters then say where any loss happened.
//!
//! Then 64 targets × 1 kHz (loss, CPU of each bridge), and 5 s idle (CPU).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a failure is the report

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use trackbus_schema::{BridgeStatus, BusName, Name, Pose, PoseHeader, PoseState, now_nanos};
use zenoh::Wait;

const SECONDS: u64 = 10;

fn bridge_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let mut dir = exe.parent().unwrap().to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let p = dir.join("trackbus-bridge");
    assert!(
        p.is_file(),
        "{} missing: cargo build --release -p trackbus_bridge",
        p.display()
    );
    p
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// CPU seconds (user + system) of a process so far.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    // SAFETY: sysconf has no preconditions.
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

struct Bridges {
    a: Child,
    b: Child,
}

impl Drop for Bridges {
    fn drop(&mut self) {
        for c in [&mut self.a, &mut self.b] {
            // SAFETY: kill has no memory preconditions.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let _ = c.wait();
        }
    }
}

fn pose(target: Name, seq: u64, t: u64) -> (PoseHeader, Pose) {
    let mut p = Pose::empty(target);
    p.pos_m = [0.1, 1.6, 0.3];
    p.state = PoseState::Ok as u32;
    p.quality = 1.0;
    p.stale_after_nanos = 20_000_000;
    let h = PoseHeader {
        seq,
        fusion_session: 7,
        t_sample_nanos: t,
        t_read_nanos: t,
        t_publish_nanos: t,
        t_fusion_in_nanos: t,
        t_fusion_out_nanos: t,
        ..PoseHeader::default()
    };
    (h, p)
}

fn pct(h: &Histogram<u64>) -> String {
    format!(
        "p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs (n {})",
        h.value_at_quantile(0.5) as f64 / 1e3,
        h.value_at_quantile(0.99) as f64 / 1e3,
        h.max() as f64 / 1e3,
        h.len()
    )
}

/// Sleeps until `next` (ns of now_nanos), then returns.
fn pace(next: u64) {
    let now = now_nanos();
    if next > now + 100_000 {
        std::thread::sleep(Duration::from_nanos(next - now - 80_000));
    }
    while now_nanos() < next {
        std::hint::spin_loop();
    }
}

/// A reader thread on `bus`'s pose stream: per received (target, seq) the
/// one-way latency against `sent`.
fn reader(
    bus: String,
    sent: Arc<Mutex<HashMap<(Name, u64), u64>>>,
    stop: Arc<AtomicBool>,
    got: Arc<AtomicU64>,
    hist: Arc<Mutex<Histogram<u64>>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let client = trackbus_client::Bus::<ipc::Service>::open_as(&bus, "bench-reader").unwrap();
        let mut stream = loop {
            match client.pose_stream() {
                Ok(s) => break s,
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        };
        while !stop.load(Ordering::Relaxed) {
            let Ok(Some(first)) = stream.next(Duration::from_millis(100)) else {
                continue;
            };
            let mut r = Some(first);
            while let Some(p) = r {
                let t = now_nanos();
                if let Some(t0) = sent.lock().unwrap().get(&(p.pose.target, p.header.seq)) {
                    let _ = hist.lock().unwrap().record(t.saturating_sub(*t0));
                    got.fetch_add(1, Ordering::Relaxed);
                }
                r = stream.try_next();
            }
        }
    })
}

/// The plain zenoh hop at 1 kHz for `SECONDS`: latency and messages
/// delivered out of `SECONDS * 1000`.
fn zenoh_baseline(cc: zenoh::qos::CongestionControl) -> (Histogram<u64>, u64) {
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let a = zenoh::open(
        trackbus_bridge::run::zenoh_config(None, std::slice::from_ref(&ep), &[]).unwrap(),
    )
    .wait()
    .unwrap();
    let b = zenoh::open(trackbus_bridge::run::zenoh_config(None, &[], &[ep]).unwrap())
        .wait()
        .unwrap();
    let hist = Arc::new(Mutex::new(Histogram::<u64>::new(3).unwrap()));
    let h2 = hist.clone();
    let sub = b
        .declare_subscriber("bench/zenoh/pose")
        .with(zenoh::handlers::FifoChannel::new(65536))
        .wait()
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let th = std::thread::spawn(move || {
        while !s2.load(Ordering::Relaxed) {
            if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(100)) {
                let t = now_nanos();
                let b = s.payload().to_bytes();
                let mut t0 = [0u8; 8];
                t0.copy_from_slice(&b[..8]);
                let mut i = [0u8; 8];
                i.copy_from_slice(&b[8..16]);
                // The first 2 s warm up.
                if u64::from_le_bytes(i) < 2000 {
                    continue;
                }
                let _ = h2
                    .lock()
                    .unwrap()
                    .record(t.saturating_sub(u64::from_le_bytes(t0)));
            }
        }
    });
    let publisher = a
        .declare_publisher("bench/zenoh/pose")
        .express(true)
        .congestion_control(cc)
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let mut msg = vec![0u8; 504];
    let start = now_nanos();
    for i in 0..(SECONDS + 2) * 1000 {
        pace(start + i * 1_000_000);
        msg[..8].copy_from_slice(&now_nanos().to_le_bytes());
        msg[8..16].copy_from_slice(&i.to_le_bytes());
        publisher.put(msg.clone()).wait().unwrap();
    }
    let n = || hist.lock().unwrap().len();
    drain(&n);
    stop.store(true, Ordering::Relaxed);
    th.join().unwrap();
    let _ = a.close().wait();
    let _ = b.close().wait();
    let h = hist.lock().unwrap().clone();
    let len = h.len();
    (h, len)
}

/// Waits until `count` stops growing for 1 s (at most 15 s).
fn drain(count: &dyn Fn() -> u64) {
    let end = Instant::now() + Duration::from_secs(15);
    let mut last = count();
    let mut since = Instant::now();
    while Instant::now() < end && since.elapsed() < Duration::from_secs(1) {
        std::thread::sleep(Duration::from_millis(50));
        let c = count();
        if c != last {
            last = c;
            since = Instant::now();
        }
    }
}

/// The newest status of bridge `host` on `bus`.
fn bridge_status(node: &Node<ipc::Service>, bus: &BusName, host: &str) -> Option<BridgeStatus> {
    let name = bus.bridge_status_service(&Name::new(host).unwrap()).ok()?;
    let service = node
        .service_builder(&ServiceName::new(name.as_str()).ok()?)
        .publish_subscribe::<BridgeStatus>()
        .open()
        .ok()?;
    let sub = service.subscriber_builder().create().ok()?;
    let mut got = None;
    for _ in 0..50 {
        while let Ok(Some(s)) = sub.receive() {
            got = Some(*s.payload());
        }
        if got.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    got
}

fn counters(s: Option<BridgeStatus>) -> String {
    s.map_or("no status".to_owned(), |s| {
        format!(
            "lost_network {}, lost_local {}, lost_stream {}, unsynced {}, refused {}, malformed {}, publish_errors {}",
            s.lost_network,
            s.lost_local,
            s.lost_stream,
            s.unsynced,
            s.refused,
            s.malformed,
            s.publish_errors
        )
    })
}

fn main() {
    let pid = std::process::id();
    let (bus_a, bus_b) = (format!("bh-a-{pid}"), format!("bh-b-{pid}"));
    let a = BusName::new(&bus_a).unwrap();
    let node = NodeBuilder::new()
        .config(&a.iceoryx_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    // This process is the fusion service of bus A: its pose stream.
    let name = a.pose_stream_service().unwrap();
    let service = node
        .service_builder(&name)
        .publish_subscribe::<Pose>()
        .user_header::<PoseHeader>()
        .max_publishers(2)
        .max_subscribers(4)
        .subscriber_max_buffer_size(65536)
        .history_size(0)
        .enable_safe_overflow(true)
        .create()
        .unwrap();
    let publisher = service
        .publisher_builder()
        .max_loaned_samples(128)
        .create()
        .unwrap();
    let event = node.service_builder(&name).event().create().unwrap();
    let notifier = event.notifier_builder().create().unwrap();

    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let prefix = format!("trackbus/bench{pid}");
    let spawn = |args: &[&str]| {
        Command::new(bridge_bin())
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let bridges = Bridges {
        a: spawn(&[
            "--bus",
            &bus_a,
            "--host",
            "bench-a",
            "--role",
            "tracking",
            "--listen",
            &ep,
            "--key-prefix",
            &prefix,
        ]),
        b: spawn(&[
            "--bus",
            &bus_b,
            "--host",
            "bench-b",
            "--role",
            "render",
            "--connect",
            &ep,
            "--key-prefix",
            &prefix,
        ]),
    };
    let (pa, pb) = (bridges.a.id(), bridges.b.id());

    let sent: Arc<Mutex<HashMap<(Name, u64), u64>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let (got_b, got_a) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let hist_b = Arc::new(Mutex::new(Histogram::<u64>::new(3).unwrap()));
    let hist_a = Arc::new(Mutex::new(Histogram::<u64>::new(3).unwrap()));
    let rb = reader(
        bus_b.clone(),
        sent.clone(),
        stop.clone(),
        got_b.clone(),
        hist_b.clone(),
    );
    let ra = reader(
        bus_a.clone(),
        sent.clone(),
        stop.clone(),
        got_a.clone(),
        hist_a.clone(),
    );

    let targets: Vec<Name> = (0..64)
        .map(|i| Name::new(&format!("t{i}")).unwrap())
        .collect();
    let mut seq = 0u64;
    let got = got_b.clone();
    let mut run = |n_targets: usize, secs: u64, measure: bool| -> (u64, f64, f64, f64) {
        let start = now_nanos();
        let (ca, cb, wall) = (cpu_seconds(pa), cpu_seconds(pb), Instant::now());
        let mut published = 0;
        for i in 0..secs * 1000 {
            pace(start + i * 1_000_000);
            seq += 1;
            for t in &targets[..n_targets] {
                let now = now_nanos();
                let (h, p) = pose(*t, seq, now);
                if measure {
                    sent.lock().unwrap().insert((*t, seq), now);
                }
                let mut s = publisher.loan_uninit().unwrap();
                *s.user_header_mut() = h;
                s.write_payload(p).send().unwrap();
                published += 1;
            }
            notifier.notify().unwrap();
        }
        let g = got.clone();
        drain(&move || g.load(Ordering::Relaxed));
        let w = wall.elapsed().as_secs_f64();
        (
            published,
            (cpu_seconds(pa) - ca) / w,
            (cpu_seconds(pb) - cb) / w,
            w,
        )
    };

    // Warm up: the bridges connect, sync their clocks and claim target t0.
    std::thread::sleep(Duration::from_secs(2));
    run(1, 3, false);
    let (n1, cpu_a1, cpu_b1, _) = run(1, SECONDS, true);
    let (lat_b, lat_a) = (
        hist_b.lock().unwrap().clone(),
        hist_a.lock().unwrap().clone(),
    );
    let (g1b, g1a) = (
        got_b.swap(0, Ordering::Relaxed),
        got_a.swap(0, Ordering::Relaxed),
    );
    sent.lock().unwrap().clear();
    hist_b.lock().unwrap().reset();
    hist_a.lock().unwrap().reset();
    // 64 targets: warm up once so every target is claimed on B first.
    run(64, 2, false);
    got_b.store(0, Ordering::Relaxed);
    got_a.store(0, Ordering::Relaxed);
    let (n64, cpu_a64, cpu_b64, _) = run(64, SECONDS, true);
    let (g64b, g64a) = (got_b.load(Ordering::Relaxed), got_a.load(Ordering::Relaxed));
    let lat64_b = hist_b.lock().unwrap().clone();
    // Idle.
    let (ia, ib, w) = (cpu_seconds(pa), cpu_seconds(pb), Instant::now());
    std::thread::sleep(Duration::from_secs(5));
    let w = w.elapsed().as_secs_f64();
    let (idle_a, idle_b) = ((cpu_seconds(pa) - ia) / w, (cpu_seconds(pb) - ib) / w);
    stop.store(true, Ordering::Relaxed);
    rb.join().unwrap();
    ra.join().unwrap();
    let b = BusName::new(&bus_b).unwrap();
    let node_b = NodeBuilder::new()
        .config(&b.iceoryx_config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let (status_a, status_b) = (
        bridge_status(&node, &a, "bench-a"),
        bridge_status(&node_b, &b, "bench-b"),
    );
    drop(bridges);

    let (z, zn) = zenoh_baseline(zenoh::qos::CongestionControl::Block);
    let (zd, zdn) = zenoh_baseline(zenoh::qos::CongestionControl::Drop);

    let added_p50 = lat_b.value_at_quantile(0.5) as f64 - lat_a.value_at_quantile(0.5) as f64;
    let added_p99 = lat_b.value_at_quantile(0.99) as f64 - lat_a.value_at_quantile(0.99) as f64;
    println!("bridge hop benchmark ({SECONDS} s per phase, loopback TCP, 504-byte pose messages)");
    println!("1 target x 1 kHz:");
    println!("  local bus only (A stream)      {}", pct(&lat_a));
    println!("  through the bridge (B stream)  {}", pct(&lat_b));
    println!(
        "  added by the hop: p50 {:.1} µs, p99 {:.1} µs",
        added_p50 / 1e3,
        added_p99 / 1e3
    );
    println!(
        "  plain zenoh hop, Block         {} delivered {zn}/{}",
        pct(&z),
        SECONDS * 1000
    );
    println!(
        "  plain zenoh hop, Drop (default) {} delivered {zdn}/{}",
        pct(&zd),
        SECONDS * 1000
    );
    println!(
        "  ratio bridge hop / zenoh hop: p50 {:.2}, p99 {:.2}",
        added_p50 / z.value_at_quantile(0.5) as f64,
        added_p99 / z.value_at_quantile(0.99) as f64
    );
    println!(
        "  delivered {g1b}/{n1} on B ({g1a} on A); CPU bridge A {:.1} %, B {:.1} % of a core",
        cpu_a1 * 100.0,
        cpu_b1 * 100.0
    );
    println!("64 targets x 1 kHz:");
    println!(
        "  delivered {g64b}/{n64} on B (lost {}), {g64a} on A; latency on B {}",
        n64.saturating_sub(g64b),
        pct(&lat64_b)
    );
    println!(
        "  CPU bridge A {:.1} %, B {:.1} % of a core",
        cpu_a64 * 100.0,
        cpu_b64 * 100.0
    );
    println!(
        "idle (5 s): CPU bridge A {:.2} %, B {:.2} % of a core",
        idle_a * 100.0,
        idle_b * 100.0
    );
    println!("bridge A counters (whole run): {}", counters(status_a));
    println!("bridge B counters (whole run): {}", counters(status_b));
    drop(notifier);
    drop(publisher);
    drop(event);
    drop(service);
    drop(node);
    drop(node_b);
    for bus in [&a, &b] {
        trackbus_support::shutdown::remove_global_mgmt_if_idle(&bus.iceoryx_config());
    }
}
