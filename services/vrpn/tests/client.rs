//! The VRPN client against the test server (tests/common), in process: both
//! connection modes, the handshake, poses of every sensor, ordering, pings,
//! velocity, and every kind of misbehaviour the issue lists.

// Test code: a failed call should fail the test loudly.
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::*;
use trackbus_support::Shutdown;
use trackbus_support::lab::VrpnOptions;
use trackbus_vrpn::timing::Channel;
use trackbus_vrpn::{Client, ClientConfig, PoseSample, Sink, Stats};

const T: Duration = Duration::from_secs(10);

#[derive(Clone, Default)]
struct Shared {
    poses: Arc<Mutex<Vec<PoseSample>>>,
    stats: Arc<Mutex<Stats>>,
}

impl Sink for Shared {
    fn pose(&mut self, s: &PoseSample) {
        self.poses.lock().unwrap().push(*s);
    }
    fn tick(&mut self, stats: &mut Stats) {
        *self.stats.lock().unwrap() = stats.clone();
    }
}

struct Running {
    shared: Shared,
    shutdown: Shutdown,
    handle: Option<JoinHandle<Stats>>,
}

impl Running {
    fn start(opts: VrpnOptions) -> Self {
        assert!(opts.problems().is_empty(), "{:?}", opts.problems());
        let cfg = ClientConfig::from_options(&opts).unwrap();
        let shared = Shared::default();
        let shutdown = Shutdown::manual();
        let (mut sink, stop) = (shared.clone(), shutdown.clone());
        let handle = std::thread::spawn(move || {
            let mut c = Client::new(cfg);
            c.run(&mut sink, &stop);
            c.stats().clone()
        });
        Self {
            shared,
            shutdown,
            handle: Some(handle),
        }
    }

    fn poses(&self) -> Vec<PoseSample> {
        self.shared.poses.lock().unwrap().clone()
    }

    /// Waits until at least `n` poses were delivered.
    fn wait_poses(&self, n: usize) -> Vec<PoseSample> {
        let deadline = Instant::now() + T;
        loop {
            let p = self.poses();
            if p.len() >= n {
                return p;
            }
            assert!(
                Instant::now() < deadline,
                "only {} of {n} poses: {p:?}",
                p.len()
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Waits until the stats (as of the last tick) satisfy `f`.
    fn wait_stats(&self, what: &str, f: impl Fn(&Stats) -> bool) -> Stats {
        let deadline = Instant::now() + T;
        loop {
            let s = self.shared.stats.lock().unwrap().clone();
            if f(&s) {
                return s;
            }
            assert!(Instant::now() < deadline, "never {what}: {s:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn stop(mut self) -> Stats {
        self.shutdown.trigger();
        self.handle.take().unwrap().join().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.shutdown.trigger();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn fast(tracker: String) -> VrpnOptions {
    let mut o = VrpnOptions::new(tracker);
    o.retry_initial_ms = 50;
    o.retry_max_ms = 400;
    o.connect_timeout_ms = 2000;
    o
}

fn peer(f: impl FnOnce() + Send + 'static) -> JoinHandle<()> {
    std::thread::spawn(f)
}

fn x_of(p: &PoseSample) -> f64 {
    p.pose.pos_m[0]
}

#[test]
fn tcp_mode_handshake_and_every_sensor() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Tcp)));
    let base = now_tv();
    let p = peer(move || {
        let mut c = server.accept(T);
        assert_eq!(c.mode, Mode::Tcp, "tcp:// must connect directly, no lob");
        c.handshake();
        c.wait_client_described();
        assert_eq!(
            c.client_senders.get(&0).map(String::as_str),
            Some("VRPN Control")
        );
        // Another device on the same server, and a type never described.
        c.pose(Via::Tcp, base, 0, [99.0; 3], quat_z(0.0));
        let seq = 0;
        c.send_tcp(&frame(base, S_TRACKER, T_UNDESCRIBED, seq, &[0; 8]));
        c.send_tcp(&frame(
            base,
            S_OTHER,
            T_POS_QUAT,
            seq,
            &pos_quat_payload(0, [98.0; 3], quat_z(0.0)),
        ));
        for i in 0..10u64 {
            for sensor in 0..3 {
                let tv = tv_plus(base, 1 + i);
                let pos = [sensor as f64, i as f64, -(i as f64)];
                c.pose(Via::Tcp, tv, sensor, pos, quat_z(10.0 * i as f64));
            }
        }
        c.pump(Duration::from_millis(300));
        assert_eq!(c.undescribed_from_client, 0);
    });
    let poses = run.wait_poses(31);
    p.join().unwrap();
    let stats = run.stop();
    // The first pose (x = 99) is ours; the other device's (98) is not.
    assert_eq!(poses.len(), 31, "{poses:?}");
    assert_eq!(x_of(&poses[0]), 99.0);
    assert!(poses.iter().all(|p| x_of(p) != 98.0));
    for sensor in 0..3u16 {
        let mine: Vec<_> = poses[1..].iter().filter(|p| p.sensor == sensor).collect();
        assert_eq!(mine.len(), 10);
        for (i, p) in mine.iter().enumerate() {
            assert_eq!(p.pose.pos_m, [sensor as f64, i as f64, -(i as f64)]);
            let q = quat_z(10.0 * i as f64);
            assert_eq!(p.pose.wxyz, [q[3], q[0], q[1], q[2]], "x,y,z,w → w,x,y,z");
            assert_eq!(
                p.stamps.t_device_nanos,
                tv_nanos(tv_plus(base, 1 + i as u64))
            );
            assert!(p.stamps.t_sample_nanos <= p.stamps.t_read_nanos);
            assert_eq!(
                p.stamps.transit_nanos,
                p.stamps.t_read_nanos - p.stamps.t_sample_nanos
            );
            assert_eq!(p.channel, Channel::Tcp);
        }
    }
    assert_eq!(stats.errors, 0);
    assert!(stats.ignored >= 2, "{stats:?}");
    assert_eq!(stats.sensors_seen, 0b111);
    assert_eq!(stats.server_version.as_deref(), Some("07.38"));
}

#[test]
fn udp_mode_lob_call_back_and_udp_reports() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Udp)));
    let base = now_tv();
    let p = peer(move || {
        let mut c = server.accept(T);
        assert_eq!(c.mode, Mode::Udp, "the default mode lobs a UDP datagram");
        let lob = String::from_utf8(c.lob.clone().unwrap()).unwrap();
        assert!(
            lob.starts_with("127.0.0.1 ") && lob.ends_with('\0'),
            "{lob:?}"
        );
        c.handshake();
        c.wait_client_udp();
        let udp = c.client_udp.unwrap();
        assert_eq!(udp.ip().to_string(), "127.0.0.1");
        c.wait_client_described();
        // Several frames per datagram, as VRPN packs them.
        for i in 0..20u64 {
            let mut d = Vec::new();
            for sensor in 0..3 {
                d.extend(c.pose_frame(
                    Via::Udp,
                    tv_plus(base, i),
                    sensor,
                    [i as f64, 0.0, 0.0],
                    quat_z(0.0),
                ));
            }
            c.send_udp(&d);
            std::thread::sleep(Duration::from_millis(2));
        }
        c.pump(Duration::from_millis(300));
    });
    let poses = run.wait_poses(60);
    p.join().unwrap();
    let stats = run.stop();
    assert_eq!(poses.len(), 60);
    assert!(poses.iter().all(|p| p.channel == Channel::Udp));
    for sensor in 0..3 {
        let xs: Vec<f64> = poses
            .iter()
            .filter(|p| p.sensor == sensor)
            .map(x_of)
            .collect();
        assert_eq!(xs, (0..20).map(|i| i as f64).collect::<Vec<_>>());
    }
    assert_eq!(stats.poses_udp, 60);
    assert_eq!(stats.errors, 0);
}

#[test]
fn start_up_poses_are_published_in_time_order() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Udp)));
    let base = now_tv();
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        c.wait_client_udp();
        // As a real server: reports 3 and 4 went over UDP and are read
        // first; reports 1 and 2 were packed on TCP before the server saw
        // the client's UDP description.
        c.pose(Via::Udp, tv_plus(base, 3), 0, [3.0; 3], quat_z(0.0));
        c.pose(Via::Udp, tv_plus(base, 4), 0, [4.0; 3], quat_z(0.0));
        std::thread::sleep(Duration::from_millis(10));
        c.pose(Via::Tcp, tv_plus(base, 1), 0, [1.0; 3], quat_z(0.0));
        c.pose(Via::Tcp, tv_plus(base, 2), 0, [2.0; 3], quat_z(0.0));
        // After the window: a straggler older than what was published is
        // dropped, never published out of order.
        std::thread::sleep(Duration::from_millis(300));
        c.pose(Via::Tcp, tv_plus(base, 0), 0, [0.5; 3], quat_z(0.0));
        c.pose(Via::Udp, tv_plus(base, 5), 0, [5.0; 3], quat_z(0.0));
        c.pump(Duration::from_millis(300));
    });
    let poses = run.wait_poses(5);
    p.join().unwrap();
    let stats = run.stop();
    let xs: Vec<f64> = poses.iter().map(x_of).collect();
    assert_eq!(xs, [1.0, 2.0, 3.0, 4.0, 5.0]);
    assert_eq!(stats.late, 1);
}

#[test]
fn pings_are_answered_and_the_server_is_pinged() {
    let server = Server::bind();
    let mut o = fast(server.tracker(Mode::Tcp));
    o.ping_interval_ms = 100;
    let run = Running::start(o);
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        c.wait_client_described();
        c.ping();
        assert!(
            c.pump_until(|c| !c.client_pongs.is_empty(), T),
            "no pong for the server's ping"
        );
        assert_eq!(
            c.client_pongs[0],
            ("Tracker0".to_owned(), "vrpn_Base pong_message".to_owned())
        );
        // The client pings on its own, and keeps doing so.
        assert!(c.pump_until(|c| c.client_pings >= 3, T));
        // A ping to another device is not answered by this client.
        c.message(S_OTHER, T_PING, &[]);
        c.pump(Duration::from_millis(200));
        assert_eq!(c.client_pongs.len(), 1);
        c.pump(Duration::from_millis(300));
    });
    p.join().unwrap();
    let stats = run.wait_stats("a pong", |s| s.pongs >= 1 && s.rtt_nanos.is_some());
    let stats2 = run.stop();
    assert_eq!(stats2.pings_answered, 1);
    assert!(stats.rtt_nanos.unwrap() < 5_000_000_000);
}

#[test]
fn minor_version_difference_is_accepted() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Tcp)));
    let p = peer(move || {
        let mut c = server.accept(T);
        c.exchange_cookie(b"vrpn: ver. 07.35  0\0\0\0\0\0").unwrap();
        c.describe();
        c.pose(Via::Tcp, now_tv(), 0, [1.0; 3], quat_z(0.0));
        c.pump(Duration::from_millis(300));
    });
    run.wait_poses(1);
    p.join().unwrap();
    let s = run.stop();
    assert_eq!(s.server_version.as_deref(), Some("07.35"));
    assert_eq!(s.errors, 0);
}

#[test]
fn velocity_acceleration_and_text_are_decoded_and_counted() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Tcp)));
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        for s in 0..5 {
            c.message(
                S_TRACKER,
                T_VELOCITY,
                &rate_payload(s, [0.1, 0.2, 0.3], quat_z(1.0), 0.01),
            );
        }
        for s in 0..2 {
            c.message(
                S_TRACKER,
                T_ACCELERATION,
                &rate_payload(s, [0.0; 3], quat_z(0.0), 0.01),
            );
        }
        // A text message (always 1032 bytes) is logged, not an error.
        let mut text = vec![0u8; 1032];
        text[3] = 1;
        text[8..22].copy_from_slice(b"tracker warmed");
        c.message(S_TRACKER, T_TEXT, &text);
        c.pose(Via::Tcp, now_tv(), 0, [1.0; 3], quat_z(0.0));
        c.pump(Duration::from_millis(300));
    });
    run.wait_poses(1);
    p.join().unwrap();
    let s = run.stop();
    assert_eq!(s.errors, 0);
    assert_eq!((s.velocity, s.acceleration), (5, 2));
    assert_eq!(s.poses, 1);
}

#[test]
fn sensor_selection_and_invalid_values() {
    let server = Server::bind();
    let mut o = fast(server.tracker(Mode::Tcp));
    o.sensors = Some(vec![1, 3]);
    let run = Running::start(o);
    let base = now_tv();
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        for s in 0..4 {
            c.pose(Via::Tcp, tv_plus(base, 1), s, [s as f64; 3], quat_z(0.0));
        }
        c.pose(
            Via::Tcp,
            tv_plus(base, 2),
            1,
            [f64::NAN, 0.0, 0.0],
            quat_z(0.0),
        );
        c.pose(
            Via::Tcp,
            tv_plus(base, 3),
            1,
            [0.0; 3],
            [0.0, 0.0, 0.0, 0.0],
        );
        c.pose(
            Via::Tcp,
            tv_plus(base, 4),
            1,
            [0.0; 3],
            [0.0, 0.0, 0.0, 1.5],
        );
        c.pose(Via::Tcp, tv_plus(base, 5), 3, [30.0; 3], quat_z(45.0));
        c.pump(Duration::from_millis(300));
    });
    let poses = run.wait_poses(3);
    p.join().unwrap();
    let s = run.stop();
    let got: Vec<(u16, f64)> = poses.iter().map(|p| (p.sensor, x_of(p))).collect();
    assert_eq!(got, [(1, 1.0), (3, 3.0), (3, 30.0)]);
    assert_eq!(s.filtered, 2);
    assert_eq!(s.invalid, 3);
}

/// First connection: a good pose (x = 1), then `bad`; the client must close
/// it without publishing anything from the bad frame, count one error and
/// reconnect; the second connection delivers x = 2.
fn misbehaviour(
    mode: Mode,
    expect_in_error: &'static str,
    bad: impl FnOnce(&mut Conn) + Send + 'static,
) {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(mode)));
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        if mode == Mode::Udp {
            c.wait_client_udp();
        }
        c.pose(Via::Tcp, now_tv(), 0, [1.0; 3], quat_z(0.0));
        std::thread::sleep(Duration::from_millis(100));
        bad(&mut c);
        assert!(
            c.wait_closed(T),
            "the client did not close the connection after bad input"
        );
        let mut c = server.accept(T);
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [2.0; 3], quat_z(0.0));
        // Stay up until the client stops.
        c.wait_closed(T);
    });
    let poses = run.wait_poses(2);
    let s = run.wait_stats("the reconnect", |s| s.reconnects == 1);
    let stats = run.stop();
    p.join().unwrap();
    let xs: Vec<f64> = poses.iter().map(x_of).collect();
    assert_eq!(
        xs,
        [1.0, 2.0],
        "nothing may be published from the bad frame"
    );
    assert_eq!(stats.errors, 1, "{stats:?}");
    assert_eq!(s.reconnects, 1);
    let err = stats.last_error.clone().unwrap_or_default();
    assert!(
        err.contains(expect_in_error),
        "{err:?} lacks {expect_in_error:?}"
    );
}

#[test]
fn garbage_on_tcp_closes_and_reconnects() {
    misbehaviour(Mode::Tcp, "exceeds VRPN's limit", |c| {
        c.send_tcp(b"\xde\xad\xbe\xef garbage garbage garbage garbage garbage!");
    });
}

#[test]
fn oversized_length_is_refused_at_once() {
    misbehaviour(Mode::Tcp, "64001 exceeds", |c| {
        let mut f = frame(now_tv(), S_TRACKER, T_POS_QUAT, 9, &[]);
        f[..4].copy_from_slice(&64_001u32.to_be_bytes());
        // Only the header: the client must not wait for 64 kB of body.
        c.send_tcp(&f);
    });
}

#[test]
fn truncated_message_then_close() {
    misbehaviour(Mode::Tcp, "truncated: 40 of 88", |c| {
        let f = c.pose_frame(Via::Tcp, now_tv(), 0, [666.0; 3], quat_z(0.0));
        c.send_tcp(&f[..40]);
        let _ = c.tcp.shutdown(std::net::Shutdown::Write);
    });
}

#[test]
fn pos_quat_of_the_wrong_size() {
    misbehaviour(Mode::Tcp, "Pos_Quat payload is 56 bytes", |c| {
        let p = pos_quat_payload(0, [666.0; 3], quat_z(0.0));
        c.message(S_TRACKER, T_POS_QUAT, &p[..56]);
    });
}

#[test]
fn malformed_description() {
    misbehaviour(Mode::Tcp, "malformed type description", |c| {
        let mut p = name_payload("vrpn_Tracker Pos_Quat");
        p.pop(); // no NUL
        c.message(40, -2, &p);
    });
}

#[test]
fn garbage_datagram_in_udp_mode() {
    misbehaviour(Mode::Udp, "UDP", |c| {
        // A good frame, then a datagram whose second frame is cut short.
        let mut d = c.pose_frame(Via::Udp, now_tv(), 0, [666.0; 3], quat_z(0.0));
        let second = c.pose_frame(Via::Udp, now_tv(), 0, [667.0; 3], quat_z(0.0));
        d.extend(&second[..50]);
        c.send_udp(&d);
    });
}

#[test]
fn wrong_cookie_major_version_is_refused_and_retried() {
    let server = Server::bind();
    let run = Running::start(fast(server.tracker(Mode::Tcp)));
    let p = peer(move || {
        let mut c = server.accept(T);
        c.exchange_cookie(b"vrpn: ver. 08.01  0\0\0\0\0\0");
        // The client must not go on (no descriptions, no pings).
        c.describe();
        c.pose(Via::Tcp, now_tv(), 0, [666.0; 3], quat_z(0.0));
        assert!(c.wait_closed(T));
        assert!(c.client_types.is_empty() && c.client_pings == 0);
        let mut c = server.accept(T);
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [2.0; 3], quat_z(0.0));
        c.pump(Duration::from_millis(300));
    });
    let poses = run.wait_poses(1);
    p.join().unwrap();
    let s = run.stop();
    assert_eq!(poses.iter().map(x_of).collect::<Vec<_>>(), [2.0]);
    assert_eq!(s.errors, 1);
    assert_eq!(s.reconnects, 0, "the refused attempt never connected");
    assert!(s.failed_attempts >= 1);
}

#[test]
fn reconnects_when_the_server_goes_away_and_comes_back_tcp() {
    server_goes_away_and_comes_back(Mode::Tcp);
}

#[test]
fn reconnects_when_the_server_goes_away_and_comes_back_udp() {
    server_goes_away_and_comes_back(Mode::Udp);
}

fn server_goes_away_and_comes_back(mode: Mode) {
    let server = Server::bind();
    let port = server.port;
    let mut o = fast(server.tracker(mode));
    o.connect_timeout_ms = 300;
    let run = Running::start(o);
    let p = peer(move || {
        let mut c = server.accept(T);
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [1.0; 3], quat_z(0.0));
        c.pump(Duration::from_millis(100));
        // The whole server goes away: connection, TCP listener, UDP port.
        drop(c);
        drop(server);
    });
    run.wait_poses(1);
    p.join().unwrap();
    // Attempts fail while nothing listens.
    run.wait_stats("failed attempts", |s| s.failed_attempts >= 2);
    let p = peer(move || {
        let server = Server::bind_port(port);
        let mut c = server.accept(T);
        assert_eq!(c.mode, mode);
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [2.0; 3], quat_z(0.0));
        c.wait_closed(T);
    });
    let poses = run.wait_poses(2);
    let s = run.wait_stats("the reconnect", |s| s.reconnects == 1);
    run.stop();
    p.join().unwrap();
    assert_eq!(poses.iter().map(x_of).collect::<Vec<_>>(), [1.0, 2.0]);
    assert_eq!(s.errors, 0, "a server going away is not a protocol error");
}

#[test]
fn backoff_grows_between_attempts() {
    let server = Server::bind();
    let mut o = fast(server.tracker(Mode::Tcp));
    o.retry_initial_ms = 50;
    o.retry_max_ms = 400;
    let run = Running::start(o);
    // A server that accepts and hangs up at once, every time.
    let mut at = Vec::new();
    while at.len() < 6 {
        let c = server.accept(T);
        at.push(Instant::now());
        drop(c);
    }
    let s = run.stop();
    let gaps: Vec<u128> = at.windows(2).map(|w| (w[1] - w[0]).as_millis()).collect();
    // Lower bounds only (a slow machine makes gaps longer, never shorter).
    for (gap, want) in gaps.iter().zip([50u128, 100, 200, 400, 400]) {
        assert!(
            *gap >= want * 8 / 10,
            "gaps {gaps:?} ms should be at least 50, 100, 200, 400, 400"
        );
    }
    assert!(s.failed_attempts >= 5);
    let err = s.last_error.unwrap();
    assert!(err.contains("cookie"), "{err}");
}

#[test]
fn a_silent_server_is_dropped_and_retried() {
    let server = Server::bind();
    let mut o = fast(server.tracker(Mode::Tcp));
    o.ping_interval_ms = 100;
    o.stall_timeout_ms = 400;
    let run = Running::start(o);
    let p = peer(move || {
        let mut c = server.accept(T);
        c.answer_pings = false;
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [1.0; 3], quat_z(0.0));
        // Never answers, never sends: the client must give up on it.
        assert!(c.wait_closed(T), "a stalled connection must be closed");
        assert!(c.client_pings >= 2, "the client pings while waiting");
        let mut c = server.accept(T);
        c.handshake();
        c.pose(Via::Tcp, now_tv(), 0, [2.0; 3], quat_z(0.0));
        c.wait_closed(T);
    });
    let poses = run.wait_poses(2);
    let s = run.wait_stats("the reconnect", |s| s.reconnects == 1);
    run.stop();
    p.join().unwrap();
    assert_eq!(poses.iter().map(x_of).collect::<Vec<_>>(), [1.0, 2.0]);
    assert!(
        s.last_error
            .unwrap()
            .contains("nothing from the server for 400 ms")
    );
}
