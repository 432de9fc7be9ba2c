//! Issue 10, the Lighthouse driver as separate processes: the simulated
//! base station through the fusion service matches its ground truth; the
//! driver reads its timing-board emulator over a pseudo-terminal (with
//! garbage, cut and damaged frames and stalls on the line) and publishes
//! the right pose; two of three photodiodes covered gives the clear status.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::HashMap;
use std::time::Duration;

use nalgebra::{Isometry3, Similarity3};
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::{Contributors, PoseState};
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, truth_pose, truth_reader, wait_for};

const STATION: Offset = Offset {
    translation_m: [0.2, 0.4, 2.2],
    rotation_deg: [0.0, 90.0, 95.0],
};

fn offset(o: &Offset) -> String {
    format!(
        "{{ translation_m = {:?}, rotation_deg = {:?} }}",
        o.translation_m, o.rotation_deg
    )
}

/// The registration a perfect registration would find: display_from_station.
fn registration(bus: &TestBus) {
    let mut r = Registration::default();
    r.systems.insert(
        "lh".into(),
        SystemRegistration::new(Similarity3::from_isometry(STATION.isometry(), 1.0)),
    );
    r.save_atomic(&bus.dir.join("registration.toml")).unwrap();
}

fn lab(source: &str, body: &str, extra: &str) -> String {
    format!(
        r#"
[lab]
registration = "registration.toml"

[devices.lh]
driver = "lighthouse"
[devices.lh.lighthouse]
{source}
{extra}
[devices.lh.lighthouse.sim]
seed = 9
station_in_display = {station}
body = {body}

[targets.wand]
device = "lh"
"#,
        station = offset(&STATION)
    )
}

fn stop_all(procs: &mut [&mut trackbus_tests::Proc]) {
    for p in procs.iter_mut() {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
}

#[test]
fn the_simulated_station_through_fusion_matches_the_truth() {
    // Bound measured here: a figure-eight 1.7 m from the station, 20 ns
    // jitter, a pose per sweep, through the fusion service with the exact
    // registration: every fused pose within 4 mm and 1.5° of the truth at
    // its sample time (worst seen: about 2 mm and 0.6°).
    let bus = TestBus::new("lh-fusion");
    registration(&bus);
    let lab = bus.write(
        "lab.toml",
        &lab(
            "source = \"sim\"",
            "{ trajectory = \"figure-eight\", center_m = [0.0, 0.0, 0.5], radius_m = 0.15, period_s = 6 }",
            "",
        ),
    );
    let mut fusion = bus.fusion(&lab);
    let mut driver = bus.spawn(
        "trackbus-lighthouse",
        &[
            "--bus",
            &bus.name,
            "--config",
            lab.to_str().unwrap(),
            "--device-id",
            "lh",
        ],
    );
    {
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let truth_sub = truth_reader(&client, "lh");
        let mut truth: HashMap<(u64, u64), Isometry3<f64>> = HashMap::new();
        let (mut checked, mut worst_m, mut worst_rad) = (0, 0.0f64, 0.0f64);
        wait_for(Duration::from_secs(40), "360 checked poses", || {
            while let Ok(Some(s)) = truth_sub.receive() {
                let h = s.user_header();
                truth.insert((h.session, h.seq), truth_pose(&s));
            }
            while let Some(p) = stream.try_next() {
                if p.pose.state() != PoseState::Ok {
                    continue;
                }
                let src = p.header.sources[0];
                let Some(t) = truth.get(&(src.session, src.seq)) else {
                    continue;
                };
                // A pose solved from sweeps: 6-DOF, and from a Lighthouse.
                assert_eq!(
                    p.pose.contributors,
                    Contributors::TRACKER_6DOF | Contributors::LIGHTHOUSE,
                    "contributors {}",
                    Contributors(p.pose.contributors).describe()
                );
                let got = p.pose.isometry();
                worst_m = worst_m.max((got.translation.vector - t.translation.vector).norm());
                worst_rad = worst_rad.max(got.rotation.angle_to(&t.rotation));
                checked += 1;
            }
            (checked >= 360).then_some(())
        });
        println!(
            "lighthouse through fusion: worst {:.3} mm, {:.3} deg over {checked} poses",
            worst_m * 1e3,
            worst_rad.to_degrees()
        );
        assert!(worst_m < 0.004, "position off by {worst_m} m");
        assert!(
            worst_rad < 1.5f64.to_radians(),
            "orientation off by {worst_rad} rad"
        );
    }
    stop_all(&mut [&mut driver, &mut fusion]);
    bus.assert_clean();
}

#[test]
fn the_driver_reads_its_board_emulator_over_a_pty() {
    let bus = TestBus::new("lh-pty");
    registration(&bus);
    let link = bus.dir.join("ttyLH");
    let lab = bus.write(
        "lab.toml",
        &lab(
            &format!("source = \"serial\"\nport = \"{}\"\nwatchdog_ms = 500", link.display()),
            "{ trajectory = \"static\", center_m = [0.05, -0.02, 0.4], rotation_deg = [10, -5, 20] }",
            "photodiodes = [{ position_m = [-0.04, -0.04, 0.0], normal = [0, 0, 1] }, { position_m = [0.04, -0.04, 0.0], normal = [0, 0, 1] }, { position_m = [0.04, 0.04, 0.0], normal = [0, 0, 1] }, { position_m = [-0.04, 0.04, 0.005], normal = [0, 0, 1] }]",
        ),
    );
    let lab_s = lab.to_str().unwrap();
    let mut board = bus.spawn(
        "trackbus-lighthouse",
        &[
            "emulate-board",
            "--link",
            link.to_str().unwrap(),
            "--config",
            lab_s,
            "--device-id",
            "lh",
            "--garbage-every",
            "5",
            "--truncate-every",
            "7",
            "--corrupt-every",
            "11",
            "--stall-every",
            "40",
            "--seed",
            "3",
        ],
    );
    wait_for(Duration::from_secs(20), "the emulator's pty", || {
        link.exists().then_some(())
    });
    let mut fusion = bus.fusion(&lab);
    let mut driver = bus.spawn(
        "trackbus-lighthouse",
        &["--bus", &bus.name, "--config", lab_s, "--device-id", "lh"],
    );
    // The body is still at a known place: the fused pose is that place.
    let expected = Isometry3::from_parts(
        nalgebra::Translation3::new(0.05, -0.02, 0.4),
        nalgebra::UnitQuaternion::from_euler_angles(
            10f64.to_radians(),
            -5f64.to_radians(),
            20f64.to_radians(),
        ),
    );
    {
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let (mut n, mut worst_m, mut worst_rad) = (0, 0.0f64, 0.0f64);
        wait_for(Duration::from_secs(40), "300 poses from the board", || {
            while let Some(p) = stream.try_next() {
                if p.pose.state() != PoseState::Ok {
                    continue;
                }
                let got = p.pose.isometry();
                worst_m =
                    worst_m.max((got.translation.vector - expected.translation.vector).norm());
                worst_rad = worst_rad.max(got.rotation.angle_to(&expected.rotation));
                n += 1;
            }
            (n >= 300).then_some(())
        });
        println!(
            "board over pty: worst {:.3} mm, {:.3} deg over {n} poses",
            worst_m * 1e3,
            worst_rad.to_degrees()
        );
        // Bound measured here: still body 1.9 m away, 20 ns jitter, damaged
        // line: within 2 mm and 0.5° (worst seen 1.2 mm, 0.13°: depth is the
        // weak axis of an 8 cm square at that range; a damaged frame costs
        // a hit or a sweep, never a wrong pose).
        assert!(worst_m < 0.002, "position off by {worst_m} m");
        assert!(
            worst_rad < 0.5f64.to_radians(),
            "orientation off by {worst_rad} rad"
        );
        // The damage was seen and counted: wait for a summary line that
        // shows CRC errors and stalls.
        wait_for(
            Duration::from_secs(10),
            "a summary with the line's damage",
            || {
                let log = driver.stderr();
                let line = log.lines().rev().find(|l| l.contains("summary"))?;
                let count = |key: &str| -> u64 {
                    line.split(&format!("{key}="))
                        .nth(1)
                        .and_then(|r| {
                            r.split(|c: char| !c.is_ascii_digit())
                                .find(|s| !s.is_empty())
                        })
                        .and_then(|v| v.parse().ok())
                        .unwrap_or(0)
                };
                (count("crc_errors") > 0 && count("truncated") > 0 && count("skipped_bytes") > 0)
                    .then_some(())
            },
        );
    }
    stop_all(&mut [&mut driver, &mut fusion, &mut board]);
    bus.assert_clean();
}

#[test]
fn two_of_three_photodiodes_covered_gives_the_clear_status() {
    let bus = TestBus::new("lh-toofew");
    registration(&bus);
    let lab = bus.write(
        "lab.toml",
        &lab(
            "source = \"sim\"",
            "{ trajectory = \"static\", center_m = [0.0, 0.0, 0.5] }",
            "photodiodes = [{ position_m = [-0.05, -0.03, 0.0] }, { position_m = [0.06, -0.02, 0.0] }, { position_m = [0.0, 0.05, 0.0] }]",
        )
        .replace("seed = 9", "seed = 9\noccluded = [0, 2]"),
    );
    let mut fusion = bus.fusion(&lab);
    let mut driver = bus.spawn(
        "trackbus-lighthouse",
        &[
            "--bus",
            &bus.name,
            "--config",
            lab.to_str().unwrap(),
            "--device-id",
            "lh",
        ],
    );
    wait_for(
        Duration::from_secs(20),
        "the too-few status in the log",
        || {
            driver
                .stderr()
                .contains("no pose: too few photodiodes hit: 1 with both sweeps, 3 needed")
                .then_some(())
        },
    );
    {
        // The device streams (its raw hits keep it alive) while the target
        // never gets a pose.
        let client = bus.client();
        let mut status = client.status().unwrap();
        let s = wait_for(Duration::from_secs(20), "the device streaming", || {
            let s = status.try_latest()?;
            let d = s.devices().iter().find(|d| d.device.as_str() == "lh")?;
            (d.state() == trackbus_schema::DeviceState::Streaming && d.received > 50).then_some(s)
        });
        let t = s
            .targets()
            .iter()
            .find(|t| t.target.as_str() == "wand")
            .unwrap();
        assert_eq!(t.poses, 0);
        let d = s
            .devices()
            .iter()
            .find(|d| d.device.as_str() == "lh")
            .unwrap();
        assert_eq!(d.sensors, 1 << 1, "only the hits sensor published");
    }
    assert!(
        driver
            .stderr()
            .lines()
            .filter(|l| l.contains("no pose:"))
            .count()
            == 1,
        "said once:\n{}",
        driver.stderr()
    );
    stop_all(&mut [&mut driver, &mut fusion]);
    bus.assert_clean();
}

/// `trackbus up` with a lab holding a simulated Lighthouse device launches
/// trackbus-lighthouse next to the fusion service; fused poses of its
/// target arrive, made from sweeps; a SIGTERM stops it all.
#[test]
fn up_runs_a_simulated_lighthouse_device_from_the_lab() {
    let bus = TestBus::new("lh-up");
    registration(&bus);
    let lab = bus.write(
        "lab.toml",
        &lab(
            "source = \"sim\"",
            "{ trajectory = \"circle\", center_m = [0.0, 0.0, 0.5], radius_m = 0.1, period_s = 4 }",
            "",
        ),
    );
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    let client = bus.client();
    let mut stream = wait_for(Duration::from_secs(30), "the pose stream", || {
        assert!(up.running(), "trackbus up stopped: {}", up.stderr());
        client.pose_stream().ok()
    });
    let mut poses = 0;
    wait_for(Duration::from_secs(40), "20 fused lighthouse poses", || {
        assert!(up.running(), "trackbus up stopped: {}", up.stderr());
        while let Some(p) = stream.try_next() {
            if p.pose.state() == PoseState::Ok && p.header.sources[0].device.as_str() == "lh" {
                assert_eq!(
                    p.pose.contributors,
                    Contributors::TRACKER_6DOF | Contributors::LIGHTHOUSE
                );
                assert!(p.pose.pos_m.iter().all(|v| v.is_finite()));
                poses += 1;
            }
        }
        (poses >= 20).then_some(())
    });
    // The device's driver is a process `up` started (not this test).
    let status = client
        .status()
        .unwrap()
        .latest(Duration::from_secs(5))
        .expect("a bus status");
    let d = status
        .devices()
        .iter()
        .find(|d| d.device.as_str() == "lh")
        .expect("lh in the status");
    assert!(d.driver_pid > 0 && d.driver_pid != std::process::id());
    let driver = d.driver_pid;
    drop(stream);
    drop(client);
    let (st, in_time) = up.terminate(Duration::from_secs(15));
    assert!(
        in_time && st.is_some_and(|s| s.success()),
        "{}",
        up.stderr()
    );
    assert!(
        !trackbus_tests::pid_alive(driver),
        "trackbus-lighthouse (pid {driver}) survived trackbus up"
    );
    bus.assert_clean();
}
