//! Issue 7: no process on the bus can put a device out, publish a
//! non-finite pose through the fusion service, or fill its tables; a second
//! fusion service is refused; lab changes that cannot take effect while
//! readers run keep the lab running; bursts fit the queues.
//!
//! Every test runs the real `trackbus-fusion`, `trackbus-sim` and the
//! `trackbus-rogue` fixture (which publishes what any process of the user
//! could) on a bus of its own.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use trackbus_client::PoseReading;
use trackbus_schema::{
    BusStatus, DeviceStatus, PoseState, RejectReason, TARGET_SENSOR_SILENT, now_nanos,
};
use trackbus_tests::{Proc, TestBus, assert_running, sim_lab, wait_for};

const LONG: Duration = Duration::from_secs(20);

/// Starts `trackbus-rogue` on `bus` with `args`.
fn rogue(bus: &TestBus, args: &[&str]) -> Proc {
    let mut all = vec!["--bus", bus.name.as_str()];
    all.extend_from_slice(args);
    bus.spawn("trackbus-rogue", &all)
}

/// Runs `trackbus-rogue` to its end and checks it exited 0.
fn rogue_run(bus: &TestBus, args: &[&str]) {
    let mut p = rogue(bus, args);
    let (status, _) = p.wait(LONG);
    assert!(
        status.is_some_and(|s| s.success()),
        "trackbus-rogue {args:?} failed: {status:?}\n{}",
        p.stderr()
    );
}

fn device(s: &BusStatus, id: &str) -> Option<DeviceStatus> {
    s.devices()
        .iter()
        .find(|d| d.device.as_str() == id)
        .copied()
}

/// Every number finite, the quaternion unit, the position inside 1 km and
/// the stamps not ahead of the reader's clock: what a renderer may assume.
fn assert_sane(r: &PoseReading) {
    let p = &r.pose;
    let all = p
        .pos_m
        .iter()
        .chain(&p.wxyz)
        .chain(&p.lin_vel_m_s)
        .chain(&p.ang_vel_rad_s);
    for x in all {
        assert!(x.is_finite(), "non-finite number in {p:?}");
    }
    let n: f64 = p.wxyz.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!((n - 1.0).abs() < 1e-6, "quaternion norm {n} in {p:?}");
    let d: f64 = p.pos_m.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(d <= 1000.0, "position {d} m from the origin in {p:?}");
    assert!(
        r.header.t_sample_nanos <= r.t_read_nanos,
        "t_sample ahead of the reader's clock: {:?}",
        r.header
    );
}

/// Runs `trackbus status` on `bus` with `args`; returns its stdout.
fn status_cmd(bus: &TestBus, args: &[&str]) -> String {
    let mut all = vec!["status", "--bus", bus.name.as_str()];
    all.extend_from_slice(args);
    let mut p = bus.spawn("trackbus", &all);
    let (code, _) = p.wait(LONG);
    assert!(
        code.is_some_and(|c| c.success()),
        "trackbus status: {}",
        p.stderr()
    );
    p.stdout()
}

/// A lab with one simulated head tracker at 100 Hz and target `t-head`.
fn head_lab(extra: &str) -> String {
    sim_lab(
        &[("head", 100.0, "sensors = [{ trajectory = \"circle\" }]")],
        extra,
    )
}

/// Waits for a pose of `reader` that the fusion service published as fresh
/// and whose sample was taken after `after`. (The fusion service's state,
/// not the reader's: a pose from a short rogue run is soon old.)
fn fresh_after(
    reader: &mut trackbus_client::LatestPose<iceoryx2::prelude::ipc::Service>,
    after: u64,
    timeout: Duration,
    what: &str,
) -> PoseReading {
    wait_for(timeout, what, || {
        reader
            .latest()
            .filter(|r| r.pose.state() == PoseState::Ok && r.header.t_sample_nanos > after)
    })
}

#[test]
fn issue7_a_second_driver_with_a_lab_id_cannot_put_the_device_out() {
    let bus = TestBus::new("second-driver");
    let lab = bus.write("lab.toml", &head_lab(""));
    let mut fusion = bus.fusion(&lab);
    let mut supervised = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.target("t-head").unwrap();
        let first = fresh_after(&mut reader, 0, LONG, "a fresh pose");
        let supervised_session = first.header.sources[0].session;

        // A second driver started by hand with the same id takes over...
        let mut by_hand = bus.sim(&lab, "head");
        wait_for(LONG, "the second driver in force", || {
            reader
                .latest()
                .filter(|r| r.header.sources[0].session != supervised_session)
        });
        std::thread::sleep(Duration::from_millis(1500));
        // ...and is stopped: the device follows the driver still publishing.
        by_hand.terminate(LONG);
        let t_stop = now_nanos();
        let back = fresh_after(
            &mut reader,
            t_stop,
            Duration::from_secs(5),
            "a fresh pose from the supervised driver after the second one stopped",
        );
        assert_eq!(back.header.sources[0].session, supervised_session);
        // And it stays fresh.
        std::thread::sleep(Duration::from_millis(500));
        let later = reader.latest().unwrap();
        assert_eq!(later.state(), PoseState::Ok, "{later:?}");
        assert_eq!(later.header.sources[0].session, supervised_session);
        let d = wait_for(LONG, "status", || {
            status.try_latest().and_then(|s| device(&s, "head"))
        });
        assert_eq!(d.driver_pid, supervised.pid());
        assert_running(&mut [&mut fusion, &mut supervised]);
    }
    supervised.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_an_impossible_session_cannot_lock_a_device_out() {
    let bus = TestBus::new("session-max");
    let lab = bus.write("lab.toml", &head_lab(""));
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.target("t-head").unwrap();
        let first = fresh_after(&mut reader, 0, LONG, "a fresh pose");
        let session = first.header.sources[0].session;
        for s in ["max", "18446744073709551000"] {
            rogue_run(
                &bus,
                &["--device-id", "head", "--session", s, "--count", "3"],
            );
        }
        // A session a second ahead of the clock is no driver start either.
        let ahead = (now_nanos() + 5_000_000_000).to_string();
        rogue_run(
            &bus,
            &["--device-id", "head", "--session", &ahead, "--count", "3"],
        );
        let t = now_nanos();
        let r = fresh_after(&mut reader, t, Duration::from_secs(5), "fresh poses go on");
        assert_eq!(r.header.sources[0].session, session);
        let d = wait_for(LONG, "the refusals in the status", || {
            status
                .try_latest()
                .and_then(|s| device(&s, "head"))
                .filter(|d| d.rejected >= 9)
        });
        assert_eq!(d.rejected, 9);
        assert_eq!(d.session, session);
        assert_eq!(d.last_reject(), RejectReason::ImplausibleSession);
        assert_eq!(d.restarts, 0);
        assert_running(&mut [&mut fusion, &mut sim]);
    }
    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_absurd_numbers_and_stamps_never_become_poses() {
    let bus = TestBus::new("absurd");
    // A device with no driver: only the rogue publishes under its id.
    let lab = bus.write(
        "lab.toml",
        "[devices.probe]\ndriver = \"sim\"\nrate_hz = 100\n[targets.p]\ndevice = \"probe\"\n",
    );
    let mut fusion = bus.fusion(&lab);
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.target("p").unwrap();
        let mut stream = client.pose_stream().unwrap();
        let cases: [&[&str]; 5] = [
            &["--pos", "1e308,-1e308,1e308"],
            &["--pos", "0,0,1500"],
            &["--pos", "nan,0,0"],
            &["--t-sample-offset-ms", "3600000"],
            &["--t-sample-offset-ms", "-60000"],
        ];
        for case in cases {
            let mut args = vec!["--device-id", "probe", "--count", "20", "--rate", "1000"];
            args.extend_from_slice(case);
            rogue_run(&bus, &args);
        }
        let d = wait_for(LONG, "100 refusals in the status", || {
            status
                .try_latest()
                .and_then(|s| device(&s, "probe"))
                .filter(|d| d.rejected >= 100)
        });
        assert_eq!(d.rejected, 100, "{d:?}");
        assert_eq!(d.last_reject(), RejectReason::OldStamp);
        // `trackbus status` says so, in text and JSON.
        let text = status_cmd(&bus, &[]);
        assert!(
            text.contains("device probe: 100 samples refused, the last one because: old-stamp"),
            "{text}"
        );
        let json: serde_json::Value = serde_json::from_str(&status_cmd(&bus, &["--json"])).unwrap();
        let probe = &json["devices"][0];
        assert_eq!(probe["id"], "probe");
        assert_eq!(probe["rejected"], 100);
        assert_eq!(probe["last_reject"], "old-stamp");
        // Nothing was published for the target.
        assert!(reader.latest().is_none(), "{:?}", reader.latest());
        while let Some(p) = stream.try_next() {
            assert_ne!(p.pose.target.as_str(), "p", "published: {p:?}");
        }
        // A good sample from the same process does become a pose.
        rogue_run(
            &bus,
            &[
                "--device-id",
                "probe",
                "--count",
                "5",
                "--pos",
                "0.1,0.2,0.3",
            ],
        );
        let r = fresh_after(&mut reader, 0, LONG, "a pose from a good sample");
        assert_sane(&r);
        assert_eq!(r.pose.pos_m, [0.1, 0.2, 0.3]);
        // A jump to the edge of the workspace and back: velocities stay finite.
        for pos in ["0,0,999", "0.1,0.2,0.3"] {
            rogue_run(
                &bus,
                &["--device-id", "probe", "--count", "2", "--pos", pos],
            );
        }
        let t = now_nanos();
        rogue_run(
            &bus,
            &[
                "--device-id",
                "probe",
                "--count",
                "3",
                "--pos",
                "0.1,0.2,0.3",
            ],
        );
        assert_sane(&fresh_after(&mut reader, t, LONG, "a pose after the jump"));
        while let Some(p) = stream.try_next() {
            assert_sane(&p);
        }
        assert_running(&mut [&mut fusion]);
    }
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_an_absurd_registration_is_refused_like_a_singular_one() {
    let bus = TestBus::new("absurd-reg");
    let lab = bus.write("lab.toml", &head_lab(""));
    bus.write(
        "registration.toml",
        "format = 1\n[systems.head]\ndisplay_from_tracker = [[1,0,0,1e308],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
    );
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.target("t-head").unwrap();
        let mut stream = client.pose_stream().unwrap();
        let s = wait_for(LONG, "status", || status.try_latest());
        assert_eq!(s.registration_refused, 1);
        assert_eq!(s.registration_generation, 0);
        let r = fresh_after(&mut reader, 0, LONG, "a fresh pose");
        assert_sane(&r);
        std::thread::sleep(Duration::from_millis(300));
        let mut n = 0;
        while let Some(p) = stream.try_next() {
            assert_sane(&p);
            n += 1;
        }
        assert!(n > 10, "only {n} poses on the stream");
        assert!(fusion.stderr().contains("workspace"), "{}", fusion.stderr());
        assert_running(&mut [&mut fusion, &mut sim]);
    }
    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_garbage_on_the_raw_service_cannot_fill_the_device_table() {
    let bus = TestBus::new("garbage");
    let lab = bus.write("lab.toml", &head_lab(""));
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.target("t-head").unwrap();
        fresh_after(&mut reader, 0, LONG, "a fresh pose");

        // A second of random bytes: refused before any table entry.
        rogue_run(
            &bus,
            &[
                "--random-bytes",
                "--duration",
                "1",
                "--rate",
                "2000",
                "--seed",
                "7",
            ],
        );
        let s = wait_for(LONG, "the invalid samples counted", || {
            status.try_latest().filter(|s| s.invalid_samples > 100)
        });
        assert_eq!(s.device_count, 1, "{:?}", s.devices());
        assert_eq!(s.last_invalid, RejectReason::BadDeviceId as u32);
        let json: serde_json::Value = serde_json::from_str(&status_cmd(&bus, &["--json"])).unwrap();
        assert!(json["invalid_samples"].as_u64().unwrap() > 100, "{json}");
        assert_eq!(json["last_invalid"], "bad-device-id");
        assert!(status_cmd(&bus, &[]).contains("refused before reaching any device"));

        // Valid-looking random ids do get entries: the table fills...
        rogue_run(
            &bus,
            &[
                "--random-ids",
                "--count",
                "200",
                "--rate",
                "2000",
                "--seed",
                "8",
            ],
        );
        wait_for(LONG, "a full table", || {
            status
                .try_latest()
                .filter(|s| s.untracked_samples > 0 && s.device_count == 64)
        });
        // ...and a real driver not in the lab, started now, is tracked once
        // the strangers have expired. (It may take the first slot that
        // frees: on a loaded machine the strangers' last samples, and so
        // their expiries, spread out; wait for all of them to go.)
        let mut late = bus.spawn(
            "trackbus-sim",
            &["--bus", &bus.name, "--device-id", "late", "--rate", "50"],
        );
        let s = wait_for(
            Duration::from_secs(30),
            "the late driver in the status and the strangers gone",
            || {
                status.try_latest().filter(|s| {
                    device(s, "late").is_some_and(|d| d.received > 0) && s.device_count <= 3
                })
            },
        );
        assert!(s.expired_devices >= 60, "expired {}", s.expired_devices);
        // The lab's device never left.
        assert!(device(&s, "head").is_some());
        fresh_after(&mut reader, now_nanos(), LONG, "the head is still fresh");
        assert_running(&mut [&mut fusion, &mut sim, &mut late]);
        late.terminate(LONG);
    }
    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_a_second_fusion_service_is_refused_and_a_crashed_one_never_blocks() {
    let bus = TestBus::new("two-fusions");
    let lab = bus.write("lab.toml", &head_lab(""));
    let mut first = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut reader = client.wait_for_target("t-head", LONG).unwrap();
        fresh_after(&mut reader, 0, LONG, "a fresh pose");
        let mut second = bus.fusion(&lab);
        let (code, _) = second.wait(LONG);
        assert_eq!(code.and_then(|c| c.code()), Some(1), "{}", second.stderr());
        let err = second.stderr();
        assert!(err.contains("already running"), "{err}");
        assert!(err.contains(&format!("pid {}", first.pid())), "{err}");
        // The first one never noticed.
        let t = now_nanos();
        let r = fresh_after(&mut reader, t, LONG, "poses go on");
        let session = r.header.fusion_session;

        // A crashed owner leaves its slot to a successor.
        first.kill9();
        let mut third = bus.fusion(&lab);
        let r = wait_for(LONG, "a pose of the new fusion service", || {
            reader
                .latest()
                .filter(|r| r.state() == PoseState::Ok && r.header.fusion_session != session)
        });
        assert_sane(&r);
        assert_running(&mut [&mut third, &mut sim]);
        third.terminate(LONG);
    }
    sim.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_raising_max_readers_while_a_renderer_runs_keeps_the_lab_running() {
    let bus = TestBus::new("max-readers");
    let lab = bus.write("lab.toml", &head_lab("[fusion]\nmax_readers = 4\n"));
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut reader = client.wait_for_target("t-head", LONG).unwrap();
        let r = fresh_after(&mut reader, 0, LONG, "a fresh pose");
        let session = r.header.fusion_session;
        // The user raises max_readers; the fusion service restarts.
        bus.write("lab.toml", &head_lab("[fusion]\nmax_readers = 16\n"));
        fusion.terminate(LONG);
        let mut again = bus.fusion(&lab);
        let r = wait_for(LONG, "a pose of the restarted fusion service", || {
            reader
                .latest()
                .filter(|r| r.state() == PoseState::Ok && r.header.fusion_session != session)
        });
        assert_sane(&r);
        assert_running(&mut [&mut again, &mut sim]);
        let log = again.stderr();
        assert!(log.contains("running with the old size"), "{log}");
        again.terminate(LONG);
    }
    sim.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_a_backlog_burst_fits_the_raw_queue_and_the_pose_stream() {
    let bus = TestBus::new("burst");
    let lab = bus.write(
        "lab.toml",
        "[devices.probe]\ndriver = \"sim\"\nrate_hz = 120\n[targets.p]\ndevice = \"probe\"\n",
    );
    let mut fusion = bus.fusion(&lab);
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut stream = client.pose_stream().unwrap();
        // A Fastrak's backlog at its start command: 1300 records at once.
        // SIGSTOP the fusion service so that all of them queue up.
        // The driver stays on the bus, as a real one does.
        fusion.signal(libc::SIGSTOP);
        let mut driver = rogue(
            &bus,
            &[
                "--device-id",
                "probe",
                "--count",
                "1300",
                "--rate",
                "1000000",
                "--linger",
                "30",
            ],
        );
        wait_for(LONG, "the burst sent", || {
            driver.stdout().contains("lingering").then_some(())
        });
        fusion.signal(libc::SIGCONT);
        let d = wait_for(LONG, "the whole burst in the status", || {
            status
                .try_latest()
                .and_then(|s| device(&s, "probe"))
                .filter(|d| d.received + d.dropped >= 1300)
        });
        assert_eq!((d.received, d.dropped), (1300, 0), "{d:?}");
        // The stream reader, which did not read during the burst, lost none.
        std::thread::sleep(Duration::from_millis(200));
        let mut seqs = Vec::new();
        while let Some(p) = stream.try_next() {
            if p.pose.target.as_str() == "p" && p.pose.state() == PoseState::Ok {
                seqs.push(p.header.seq);
            }
        }
        assert_eq!(seqs.len(), 1300, "poses on the stream");
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1));
        assert_running(&mut [&mut fusion]);
        driver.terminate(LONG);
    }
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_a_target_whose_sensor_never_sends_is_flagged() {
    let bus = TestBus::new("silent-sensor");
    // The device has one sensor; the lab also wires a target to sensor 2.
    let lab = bus.write(
        "lab.toml",
        &head_lab("[targets.ghost]\ndevice = \"head\"\nsensor = 2\n"),
    );
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let s = wait_for(LONG, "the silent sensor flagged", || {
            status.try_latest().filter(|s| {
                s.targets()
                    .iter()
                    .any(|t| t.target.as_str() == "ghost" && t.flags & TARGET_SENSOR_SILENT != 0)
            })
        });
        let head = s
            .targets()
            .iter()
            .find(|t| t.target.as_str() == "t-head")
            .unwrap();
        assert_eq!(head.flags & TARGET_SENSOR_SILENT, 0);
        assert!(
            fusion.stderr().contains("never sent"),
            "{}",
            fusion.stderr()
        );
        let json: serde_json::Value = serde_json::from_str(&status_cmd(&bus, &["--json"])).unwrap();
        let ghost = json["targets"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["name"] == "ghost")
            .unwrap();
        assert_eq!(ghost["sensor_silent"], true);
        assert!(status_cmd(&bus, &[]).contains("target ghost: its device streams"));
        assert_running(&mut [&mut fusion, &mut sim]);
    }
    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn issue7_samples_lost_to_a_full_raw_queue_show_on_the_driver_and_the_device() {
    let bus = TestBus::new("overflow");
    // A deliberately small queue: 16 samples.
    let lab = bus.write(
        "lab.toml",
        &sim_lab(
            &[("head", 1000.0, "sensors = [{ trajectory = \"circle\" }]")],
            "[fusion]\nraw_queue = 16\nraw_queue_ms = 1\n",
        ),
    );
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "head");
    {
        let client = bus.client();
        let mut status = wait_for(LONG, "the status service", || client.status().ok());
        let mut reader = client.wait_for_target("t-head", LONG).unwrap();
        fresh_after(&mut reader, 0, LONG, "a fresh pose");
        // The fusion service stalls for 300 ms: about 300 samples for 16 places.
        fusion.signal(libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(300));
        fusion.signal(libc::SIGCONT);
        let d = wait_for(LONG, "the losses on the device", || {
            status
                .try_latest()
                .and_then(|s| device(&s, "head"))
                .filter(|d| d.dropped > 100)
        });
        assert!(d.dropped < 400, "{d:?}");
        // The driver's summary line reports them too.
        let lost = wait_for(LONG, "lost_on_bus in the driver's summary", || {
            sim.stderr()
                .lines()
                .filter_map(|l| l.split("lost_on_bus=").nth(1))
                .filter_map(|v| v.split_whitespace().next()?.parse::<u64>().ok())
                .find(|n| *n > 100)
        });
        assert!(lost <= d.dropped + 50, "driver says {lost}, device {d:?}");
        assert_running(&mut [&mut fusion, &mut sim]);
    }
    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}
