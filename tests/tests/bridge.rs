//! Two buses on one machine stand in for two hosts, bridged over zenoh on
//! loopback (a free port per test): a renderer on bus B reads the poses of
//! the fusion service on bus A through the unchanged client library; a
//! driver on bus B feeds the fusion service on bus A; the bridges and the
//! fusion service die and come back while B's renderer reads; a second
//! bridge importing the same target is refused; malformed and foreign
//! messages on the key space are counted and dropped.
//!
//! The tracking host's bridge runs with a simulated clock offset
//! (`--test-clock-offset-ms`): its stamps reach the network as if its
//! clock were that far ahead, so the render node must estimate the offset
//! and convert every stamp back.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use iceoryx2::prelude::{ServiceName, ipc};
use trackbus_schema::{
    BRIDGED_REFUSED, BridgeStatus, BusName, ClockDomain, Name, Pose, PoseHeader, PoseState,
};
use trackbus_tests::{Proc, TestBus, assert_running, sim_lab, wait_for};

/// The clock offset the tracking host's bridge simulates, ms.
const OFFSET_MS: f64 = 250.0;
const RATE_HZ: f64 = 100.0;

/// A TCP port nobody listens on right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Starts a bridge on `bus` with `args` after the common ones.
fn bridge(bus: &TestBus, prefix: &str, host: &str, args: &[&str]) -> Proc {
    let mut a = vec![
        "--bus",
        &bus.name,
        "--host",
        host,
        "--key-prefix",
        prefix,
        "--clock-hz",
        "20",
    ];
    a.extend_from_slice(args);
    bus.spawn("trackbus-bridge", &a)
}

/// The tracking host's bridge: listens on `port`, clock shifted by
/// [`OFFSET_MS`].
fn tracking(bus: &TestBus, prefix: &str, port: u16, extra: &[&str]) -> Proc {
    let listen = endpoint(port);
    let offset = OFFSET_MS.to_string();
    let mut a = vec![
        "--role",
        "tracking",
        "--listen",
        &listen,
        "--test-clock-offset-ms",
        &offset,
    ];
    a.extend_from_slice(extra);
    bridge(bus, prefix, "host-a", &a)
}

/// A render node's bridge: listens on `own` (for injected messages) and
/// connects to the tracking host on `port`.
fn render(bus: &TestBus, prefix: &str, host: &str, own: u16, port: u16, extra: &[&str]) -> Proc {
    let (l, c) = (endpoint(own), endpoint(port));
    let mut a = vec!["--role", "render", "--listen", &l, "--connect", &c];
    a.extend_from_slice(extra);
    bridge(bus, prefix, host, &a)
}

/// The newest status of the bridge of `host` on `bus`.
fn bridge_status(client: &trackbus_client::Bus, host: &str) -> Option<BridgeStatus> {
    let name = BusName::new(client.name().as_str())
        .unwrap()
        .bridge_status_service(&Name::new(host).unwrap())
        .unwrap();
    let service = client
        .node()
        .service_builder(&ServiceName::new(name.as_str()).unwrap())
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

fn lab_a() -> String {
    sim_lab(
        &[("a", RATE_HZ, "sensors = [{ trajectory = \"circle\" }]")],
        "",
    )
}

/// Every fresh pose of `t-a` on a stream, by `(fusion_session, seq)`.
fn drain(
    stream: &mut trackbus_client::PoseStream<ipc::Service>,
    into: &mut std::collections::HashMap<(u64, u64), (PoseHeader, Pose)>,
) {
    while let Some(p) = stream.try_next() {
        if p.pose.target.as_str() == "t-a" {
            into.insert((p.header.fusion_session, p.header.seq), (p.header, p.pose));
        }
    }
}

#[test]
fn a_renderer_on_bus_b_reads_fusion_on_bus_a_with_values_identical_and_stamps_converted() {
    let a = TestBus::new("bridge-poses-a");
    let b = TestBus::new("bridge-poses-b");
    let prefix = format!("trackbus/{}", a.name);
    let lab = a.write("lab.toml", &lab_a());
    let mut fusion = a.fusion(&lab);
    let mut sim = a.sim(&lab, "a");
    let port = free_port();
    let mut bridge_a = tracking(&a, &prefix, port, &[]);
    let mut bridge_b = render(
        &b,
        &prefix,
        "host-b",
        free_port(),
        port,
        &["--target", "t-a"],
    );
    {
        let client_a = a.client();
        let client_b = b.client();
        let mut origin = wait_for(Duration::from_secs(30), "the pose stream on A", || {
            client_a.pose_stream().ok()
        });
        // The renderer on B: the unchanged client library.
        let mut reader = wait_for(Duration::from_secs(30), "target t-a on bus B", || {
            client_b.target("t-a").ok()
        });
        let fresh = wait_for(Duration::from_secs(30), "a fresh bridged pose on B", || {
            reader
                .latest()
                .filter(|r| r.state() == PoseState::Ok && r.header.is_bridged())
        });
        assert_eq!(fresh.header.clock, ClockDomain::of_host("host-a").0);
        assert_running(&mut [&mut fusion, &mut sim, &mut bridge_a, &mut bridge_b]);

        // Poses on B are those of A: compare the same poses, matched by
        // (fusion session, seq), until 50 matched.
        let mut seen = std::collections::HashMap::new();
        let mut matched = 0;
        let mut worst_stamp_err: u64 = 0;
        let status = bridge_status(&client_b, "host-b").expect("B's bridge status");
        let peer = *status
            .peers()
            .iter()
            .find(|p| p.host.as_str() == "host-a")
            .expect("B knows host-a");
        wait_for(
            Duration::from_secs(30),
            "50 poses matched across the bridge",
            || {
                drain(&mut origin, &mut seen);
                if let Some(r) = reader.latest()
                    && let Some((h, p)) = seen.get(&(r.header.fusion_session, r.header.seq))
                {
                    assert_eq!(r.pose.pos_m, p.pos_m);
                    assert_eq!(r.pose.wxyz, p.wxyz);
                    assert_eq!(r.pose.lin_vel_m_s, p.lin_vel_m_s);
                    assert_eq!(r.pose.ang_vel_rad_s, p.ang_vel_rad_s);
                    assert_eq!(r.pose.state, p.state);
                    assert_eq!(r.pose.quality, p.quality);
                    assert_eq!(r.header.sources, h.sources);
                    // Stale as many periods after it arrived as the fusion
                    // service said after it was made: the hop is added.
                    assert_eq!(
                        r.pose.stale_after_nanos,
                        p.stale_after_nanos
                            + (r.header.t_bridge_in_nanos - r.header.t_fusion_out_nanos)
                    );
                    // Converted back from a clock 250 ms ahead: within the
                    // estimate's uncertainty of the original stamps.
                    for (got, want) in [
                        (r.header.t_sample_nanos, h.t_sample_nanos),
                        (r.header.t_publish_nanos, h.t_publish_nanos),
                        (r.header.t_fusion_out_nanos, h.t_fusion_out_nanos),
                    ] {
                        worst_stamp_err = worst_stamp_err.max(got.abs_diff(want));
                    }
                    assert!(r.header.is_bridged() && !h.is_bridged());
                    assert_eq!(r.header.clock, ClockDomain::of_host("host-a").0);
                    matched += 1;
                }
                std::thread::sleep(Duration::from_millis(3));
                (matched >= 50).then_some(())
            },
        );
        // The offset estimate: NTP's bound says the true offset lies within
        // offset ± half the least round trip (no drift on one machine); a
        // few µs for the wire's whole-nanosecond rounding.
        let status = bridge_status(&client_b, "host-b").unwrap();
        // Reliable, blocking publishers: no poses message went missing
        // between the bridges, and every pose found a sample on B's stream.
        assert_eq!(
            (status.lost_network, status.lost_stream),
            (0, 0),
            "poses lost on the network / on B's pose stream"
        );
        let p = status
            .peers()
            .iter()
            .find(|p| p.host.as_str() == "host-a")
            .copied()
            .unwrap_or(peer);
        let err = (p.offset_nanos - (OFFSET_MS * 1e6) as i64).unsigned_abs();
        eprintln!(
            "offset estimate {:.3} ms (true {OFFSET_MS} ms): error {:.1} µs, uncertainty {:.1} µs, rtt {:.1} µs, {} exchanges; worst converted-stamp error {:.1} µs",
            p.offset_nanos as f64 / 1e6,
            err as f64 / 1e3,
            p.uncertainty_nanos as f64 / 1e3,
            p.rtt_nanos as f64 / 1e3,
            p.exchanges,
            worst_stamp_err as f64 / 1e3
        );
        assert_eq!(p.synced, 1);
        assert!(
            err <= p.uncertainty_nanos + 5_000,
            "offset error {err} ns beyond the uncertainty {} ns",
            p.uncertainty_nanos
        );
        // Converted stamps are the originals within the bound of every
        // estimate the bridge used (the window's worst uncertainty is far
        // below a millisecond on loopback; 2 ms is that bound with room).
        assert!(
            worst_stamp_err < 2_000_000,
            "stamp error {worst_stamp_err} ns"
        );
        // The renderer reads the slot in place, as from a local fusion.
        reader.latest();
        assert!(reader.reads_in_place());
        assert_eq!(status.malformed, 0);
    }
    for p in [&mut bridge_b, &mut bridge_a, &mut sim, &mut fusion] {
        p.terminate(Duration::from_secs(10));
    }
    a.assert_clean();
    b.assert_clean();
}

/// Waits until `reader`'s pose is in state `want` (as the reader judges it
/// by age), returning it.
fn until_state(
    reader: &mut trackbus_client::LatestPose<ipc::Service>,
    want: PoseState,
    what: &str,
) -> trackbus_client::PoseReading {
    wait_for(Duration::from_secs(30), what, || {
        reader.latest().filter(|r| r.state() == want)
    })
}

/// A fresh pose newer than `after` (a later session, or a later seq).
fn until_fresh_after(
    reader: &mut trackbus_client::LatestPose<ipc::Service>,
    after: (u64, u64),
    what: &str,
) -> trackbus_client::PoseReading {
    wait_for(Duration::from_secs(40), what, || {
        reader.latest().filter(|r| {
            r.state() == PoseState::Ok && (r.header.fusion_session, r.header.seq) > after
        })
    })
}

#[test]
fn bridges_and_fusion_die_and_come_back_while_b_reads_without_reopening() {
    let a = TestBus::new("bridge-live-a");
    let b = TestBus::new("bridge-live-b");
    let prefix = format!("trackbus/{}", a.name);
    let lab = a.write("lab.toml", &lab_a());
    let mut fusion = a.fusion(&lab);
    let mut sim = a.sim(&lab, "a");
    let port = free_port();
    let own_b = free_port();
    let mut bridge_a = tracking(&a, &prefix, port, &[]);
    let mut bridge_b = render(&b, &prefix, "host-b", own_b, port, &["--target", "t-a"]);
    {
        let client_b = b.client();
        let mut reader = wait_for(Duration::from_secs(30), "target t-a on bus B", || {
            client_b.target("t-a").ok()
        });
        let key = |r: &trackbus_client::PoseReading| (r.header.fusion_session, r.header.seq);
        let first = until_fresh_after(&mut reader, (0, 0), "a fresh bridged pose");

        // 1. The tracking host's bridge dies: stale, then lost, then fresh
        //    once it is back.
        bridge_a.kill9();
        let stale = until_state(&mut reader, PoseState::Stale, "stale after the bridge died");
        until_state(&mut reader, PoseState::Lost, "lost after the bridge died");
        let mut bridge_a = tracking(&a, &prefix, port, &[]);
        let back = until_fresh_after(&mut reader, key(&stale), "fresh after the bridge came back");
        assert_eq!(back.header.fusion_session, first.header.fusion_session);

        // 2. The render node's own bridge dies and comes back: the reader
        //    takes the new bridge's slot by itself.
        bridge_b.kill9();
        let stale = until_state(&mut reader, PoseState::Stale, "stale after B's bridge died");
        let mut bridge_b = render(&b, &prefix, "host-b", own_b, port, &["--target", "t-a"]);
        until_fresh_after(&mut reader, key(&stale), "fresh after B's bridge came back");

        // 3. The fusion service on A dies and comes back: a new session.
        fusion.kill9();
        let stale = until_state(&mut reader, PoseState::Stale, "stale after fusion died");
        let mut fusion2 = a.fusion(&lab);
        let fresh = until_fresh_after(&mut reader, key(&stale), "fresh after fusion came back");
        assert_ne!(fresh.header.fusion_session, first.header.fusion_session);

        // 4. A second bridge importing the same target on B is refused.
        let mut second = render(
            &b,
            &prefix,
            "host-c",
            free_port(),
            port,
            &["--target", "t-a"],
        );
        let refused = wait_for(
            Duration::from_secs(30),
            "the second bridge refusing",
            || {
                bridge_status(&client_b, "host-c").filter(|s| {
                    s.targets()
                        .iter()
                        .any(|t| t.target.as_str() == "t-a" && t.state == BRIDGED_REFUSED)
                })
            },
        );
        assert_eq!(refused.targets()[0].poses, 0);
        // The reader keeps getting fresh poses of one writer, in order.
        let mut last = key(&fresh);
        for _ in 0..20 {
            let r = until_fresh_after(&mut reader, last, "poses while two bridges run");
            assert!(key(&r) > last);
            last = key(&r);
        }
        assert_running(&mut [
            &mut fusion2,
            &mut sim,
            &mut bridge_a,
            &mut bridge_b,
            &mut second,
        ]);
        for p in [
            &mut second,
            &mut bridge_b,
            &mut bridge_a,
            &mut sim,
            &mut fusion2,
        ] {
            p.terminate(Duration::from_secs(10));
        }
    }
    fusion.terminate(Duration::from_secs(1));
    a.assert_clean();
    b.assert_clean();
}

#[test]
fn a_driver_on_bus_b_feeds_the_fusion_service_on_bus_a() {
    let a = TestBus::new("bridge-raw-a");
    let b = TestBus::new("bridge-raw-b");
    let prefix = format!("trackbus/{}", a.name);
    // Device `r` is configured on A (its target t-r is fused there), but
    // its driver runs on B. B's own fusion service only provides B's raw
    // queue (its lab has the device and no target).
    let device = ("r", RATE_HZ, "sensors = [{ trajectory = \"circle\" }]");
    let lab_a = a.write("lab.toml", &sim_lab(&[device], ""));
    let lab_b = b.write(
        "lab.toml",
        "[devices.r]\ndriver = \"sim\"\nrate_hz = 100\n[devices.r.sim]\nsensors = [{ trajectory = \"circle\" }]\n",
    );
    let mut fusion_a = a.fusion(&lab_a);
    let mut fusion_b = b.fusion(&lab_b);
    let mut sim_b = b.sim(&lab_b, "r");
    let port = free_port();
    let mut bridge_a = tracking(&a, &prefix, port, &["--device", "r"]);
    // B's clock is the one shifted here: A must convert B's stamps, or its
    // fusion service refuses them as 250 ms in the future.
    let (own, conn, off) = (endpoint(free_port()), endpoint(port), OFFSET_MS.to_string());
    let mut bridge_b = bridge(
        &b,
        &prefix,
        "host-b",
        &[
            "--role",
            "render",
            "--listen",
            &own,
            "--connect",
            &conn,
            "--device",
            "r",
            "--test-clock-offset-ms",
            &off,
        ],
    );
    {
        let client_a = a.client();
        let client_b = b.client();
        let mut reader = wait_for(Duration::from_secs(30), "target t-r on A", || {
            client_a.target("t-r").ok()
        });
        let fresh = wait_for(Duration::from_secs(40), "a fresh pose of t-r on A", || {
            reader.latest().filter(|r| r.state() == PoseState::Ok)
        });
        // The session of the driver on B is kept.
        let mut status_b = client_b.status().unwrap();
        let sb = wait_for(Duration::from_secs(20), "B's status with device r", || {
            status_b.latest(Duration::from_secs(1)).filter(|s| {
                s.devices()
                    .iter()
                    .any(|d| d.device.as_str() == "r" && d.session != 0)
            })
        });
        let session_b = sb
            .devices()
            .iter()
            .find(|d| d.device.as_str() == "r")
            .unwrap()
            .session;
        assert_eq!(fresh.header.sources[0].session, session_b);
        assert_eq!(fresh.header.sources[0].device.as_str(), "r");
        // Stamps converted into A's clock: the sample is from the last
        // second of A's clock, not 250 ms ahead of it.
        let now = trackbus_schema::now_nanos();
        assert!(fresh.header.t_sample_nanos <= now);
        assert!(now - fresh.header.t_sample_nanos < 1_000_000_000);
        let mut status_a = client_a.status().unwrap();
        let sa = status_a.latest(Duration::from_secs(5)).unwrap();
        let d = sa
            .devices()
            .iter()
            .find(|d| d.device.as_str() == "r")
            .unwrap();
        assert!(d.received > 0);
        assert_eq!(
            d.rejected,
            0,
            "A's fusion refused bridged samples: {:?}",
            d.last_reject()
        );
        let st = bridge_status(&client_a, "host-a").unwrap();
        assert!(st.raw_in > 0);
        assert_running(&mut [
            &mut fusion_a,
            &mut fusion_b,
            &mut sim_b,
            &mut bridge_a,
            &mut bridge_b,
        ]);
    }
    for p in [
        &mut bridge_b,
        &mut bridge_a,
        &mut sim_b,
        &mut fusion_b,
        &mut fusion_a,
    ] {
        p.terminate(Duration::from_secs(10));
    }
    a.assert_clean();
    b.assert_clean();
}

#[test]
fn malformed_and_foreign_messages_on_the_key_space_are_counted_and_dropped() {
    let b = TestBus::new("bridge-bad");
    let prefix = format!("trackbus/{}", b.name);
    let own = free_port();
    // A render node with no tracking host at all: only the injected
    // messages arrive.
    let mut bridge_b = render(&b, &prefix, "host-b", own, free_port(), &[]);
    {
        let client = b.client();
        wait_for(Duration::from_secs(20), "B's bridge status", || {
            bridge_status(&client, "host-b")
        });
        let ep = endpoint(own);
        // 1. Bytes that are no message at all.
        trackbus_bridge::testing::put_bytes(&ep, &format!("{prefix}/pose/evil"), b"not a pose")
            .unwrap();
        // 2. A well-formed message whose pose is NaN (a foreign or broken
        //    peer): refused before any clock or target is looked at.
        let mut pose = Pose::empty(Name::new("evil").unwrap());
        pose.pos_m = [f64::NAN, 0.0, 0.0];
        pose.state = PoseState::Ok as u32;
        let ph = PoseHeader {
            fusion_session: 1,
            seq: 1,
            t_sample_nanos: 1,
            ..PoseHeader::default()
        };
        let mut bytes = Vec::new();
        let h = trackbus_bridge::wire::Header {
            kind: trackbus_bridge::wire::Kind::Pose,
            domain: 99,
            session: 1,
            t_send_nanos: 2,
        };
        // SAFETY: references are readable.
        unsafe { trackbus_bridge::wire::encode_pose(&mut bytes, &h, &ph, &pose) };
        trackbus_bridge::testing::put_bytes(&ep, &format!("{prefix}/pose/evil"), &bytes).unwrap();
        let s = wait_for(Duration::from_secs(20), "both messages counted", || {
            bridge_status(&client, "host-b").filter(|s| s.malformed >= 1 && s.refused >= 1)
        });
        assert_eq!((s.malformed, s.refused, s.received), (1, 1, 0));
        // Nothing was published: no pose service for the target.
        assert!(!client.targets().iter().any(|t| t == "evil"));
        assert_running(&mut [&mut bridge_b]);
    }
    bridge_b.terminate(Duration::from_secs(10));
    b.assert_clean();
}
