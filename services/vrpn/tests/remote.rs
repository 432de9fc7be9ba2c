//! `Remote`, the per-frame VRPN client, against the test server
//! (tests/common): `mainloop()` never waits, keeps the newest pose of each
//! sensor, reassembles a message cut across reads, answers pings, and
//! reports the end of the connection.

// Test code: a failed call should fail the test loudly.
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::*;
use trackbus_support::lab::VrpnOptions;
use trackbus_vrpn::{ClientConfig, Remote, SessionError};

const T: Duration = Duration::from_secs(10);

fn options(tracker: String) -> VrpnOptions {
    let mut o = VrpnOptions::new(tracker);
    o.connect_timeout_ms = 5000;
    // Long: a `mainloop()` that waited for data would sit here, not fail.
    o.stall_timeout_ms = 120_000;
    o
}

/// A connected `Remote` and the server's end of it.
fn connect(server: &Server, mode: Mode) -> (Remote, Conn) {
    let cfg = ClientConfig::from_options(&options(server.tracker(mode))).unwrap();
    let client = std::thread::spawn(move || Remote::connect(&cfg).unwrap());
    let mut c = server.accept(T);
    assert_eq!(c.mode, mode);
    c.handshake();
    let remote = client.join().unwrap();
    if mode == Mode::Udp {
        c.wait_client_udp();
    }
    c.wait_client_described();
    (remote, c)
}

/// Runs `f` on `remote` in a thread; panics if it has not returned within
/// `T` (a `mainloop()` that blocks).
fn within<R: Send + 'static>(
    remote: Remote,
    f: impl FnOnce(&mut Remote) -> R + Send + 'static,
) -> (Remote, R) {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut remote = remote;
        let r = f(&mut remote);
        let _ = tx.send((remote, r));
    });
    rx.recv_timeout(T)
        .expect("mainloop() did not return: it waits for data")
}

/// Calls `mainloop()` until `done`, summing the poses it took.
fn mainloop_until(remote: &mut Remote, mut done: impl FnMut(&Remote) -> bool) -> usize {
    let deadline = Instant::now() + T;
    let mut taken = 0;
    while !done(remote) {
        taken += remote.mainloop().unwrap();
        assert!(
            Instant::now() < deadline,
            "never done: {:?}, {:?}",
            remote.poses(),
            remote.stats()
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    taken
}

fn nothing_available(mode: Mode) {
    let server = Server::bind();
    let (remote, _c) = connect(&server, mode);
    let (remote, results) = within(remote, |r| {
        (0..20)
            .map(|_| r.mainloop().map_err(|e| e.to_string()))
            .collect::<Vec<_>>()
    });
    assert!(results.iter().all(|r| *r == Ok(0)), "{results:?}");
    assert!(remote.poses().is_empty());
    assert!(remote.newest(0).is_none());
    assert!(remote.is_up());
}

#[test]
fn nothing_available_returns_at_once_tcp() {
    nothing_available(Mode::Tcp);
}

#[test]
fn nothing_available_returns_at_once_udp() {
    nothing_available(Mode::Udp);
}

/// Poses of two sensors queued before one `mainloop()`: the newest of
/// each is kept, every one is counted.
fn several_queued(mode: Mode, via: Via) {
    let server = Server::bind();
    let (mut remote, mut c) = connect(&server, mode);
    let base = now_tv();
    let mut batch = Vec::new();
    for i in 0..5u64 {
        let tv = tv_plus(base, 1 + i);
        let f0 = c.pose_frame(via, tv, 0, [i as f64, 0.0, 0.0], quat_z(i as f64));
        let f1 =
            (i < 3).then(|| c.pose_frame(via, tv, 1, [10.0 + i as f64, 0.0, 0.0], quat_z(0.0)));
        match via {
            // One write: the client reads all of it at once or not at all.
            Via::Tcp => {
                batch.extend(f0);
                batch.extend(f1.unwrap_or_default());
            }
            Via::Udp => {
                c.send_udp(&f0);
                if let Some(f1) = f1 {
                    c.send_udp(&f1);
                }
            }
        }
    }
    if via == Via::Tcp {
        c.send_tcp(&batch);
    }
    let mut seen = Vec::new();
    let taken = mainloop_until(&mut remote, |r| {
        if let Some(p) = r.newest(0) {
            seen.push(p.pose.pos_m[0]);
        }
        r.newest(0).is_some_and(|p| p.pose.pos_m[0] == 4.0)
            && r.newest(1).is_some_and(|p| p.pose.pos_m[0] == 12.0)
    });
    assert_eq!(taken, 8, "every pose counted");
    assert!(seen.windows(2).all(|w| w[0] <= w[1]), "went back: {seen:?}");
    let p0 = remote.newest(0).unwrap();
    assert_eq!(p0.stamps.t_device_nanos, tv_nanos(tv_plus(base, 5)));
    let q = quat_z(4.0);
    assert_eq!(p0.pose.wxyz, [q[3], q[0], q[1], q[2]]);
    assert_eq!(remote.poses().len(), 2);
    assert_eq!(remote.stats().poses, 8);
    // Nothing more came: the next call takes nothing and keeps the poses.
    assert_eq!(remote.mainloop().unwrap(), 0);
    assert_eq!(remote.newest(1).unwrap().pose.pos_m[0], 12.0);
}

#[test]
fn several_queued_newest_per_sensor_tcp() {
    several_queued(Mode::Tcp, Via::Tcp);
}

#[test]
fn several_queued_newest_per_sensor_udp() {
    several_queued(Mode::Udp, Via::Udp);
}

#[test]
fn a_message_cut_across_reads_waits_for_its_rest() {
    let server = Server::bind();
    let (mut remote, mut c) = connect(&server, Mode::Tcp);
    let tv = now_tv();
    let mut bytes = c.pose_frame(Via::Tcp, tv, 0, [1.0, 2.0, 3.0], quat_z(30.0));
    bytes.extend(c.pose_frame(Via::Tcp, tv_plus(tv, 1), 0, [4.0, 5.0, 6.0], quat_z(30.0)));
    // The first message and 10 bytes of the second, then its header's rest,
    // then the payload: each piece read by its own mainloop() calls.
    let cuts = [bytes.len() / 2 + 10, bytes.len() / 2 + 20, bytes.len()];
    let mut from = 0;
    for (k, to) in cuts.into_iter().enumerate() {
        c.send_tcp(&bytes[from..to]);
        from = to;
        for _ in 0..20 {
            remote.mainloop().unwrap();
            std::thread::sleep(Duration::from_millis(1));
        }
        if k < 2 {
            let p = remote.newest(0);
            assert!(
                p.is_none_or(|p| p.pose.pos_m == [1.0, 2.0, 3.0]),
                "a pose out of half a message: {p:?}"
            );
        }
    }
    mainloop_until(&mut remote, |r| {
        r.newest(0).is_some_and(|p| p.pose.pos_m == [4.0, 5.0, 6.0])
    });
    assert_eq!(remote.stats().poses, 2);
    assert_eq!(remote.stats().errors, 0);
}

#[test]
fn pings_are_answered_from_mainloop() {
    let server = Server::bind();
    let (mut remote, mut c) = connect(&server, Mode::Udp);
    c.ping();
    let deadline = Instant::now() + T;
    while c.client_pongs.is_empty() {
        remote.mainloop().unwrap();
        c.pump(Duration::from_millis(2));
        assert!(Instant::now() < deadline, "no pong");
    }
    assert_eq!(c.client_pongs[0].0, "Tracker0");
    assert_eq!(remote.stats().pings_answered, 1);
}

#[test]
fn the_end_of_the_connection_is_an_error_and_the_poses_stay() {
    let server = Server::bind();
    let (mut remote, mut c) = connect(&server, Mode::Tcp);
    c.pose(Via::Tcp, now_tv(), 3, [7.0, 0.0, 0.0], quat_z(0.0));
    mainloop_until(&mut remote, |r| r.newest(3).is_some());
    drop(c);
    let deadline = Instant::now() + T;
    let e = loop {
        match remote.mainloop() {
            Ok(_) => assert!(Instant::now() < deadline, "the end was not seen"),
            Err(e) => break e,
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    // A close with the client's pings unread is a reset, not a FIN.
    assert!(
        matches!(e, SessionError::Closed | SessionError::Io { .. }),
        "{e:?}"
    );
    assert!(!remote.is_up());
    assert!(matches!(remote.mainloop(), Err(SessionError::Closed)));
    assert_eq!(remote.newest(3).unwrap().pose.pos_m[0], 7.0);
}
