//! Drivers and the fusion service die (`kill -9`) and come back; readers
//! carry on without reopening anything.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use trackbus_schema::{DeviceState, PoseState};
use trackbus_tests::{TestBus, assert_running, pid_alive, sim_lab, wait_for};

const RATE_HZ: f64 = 50.0;
const PERIOD_NANOS: u64 = 20_000_000;

fn lab() -> String {
    sim_lab(
        &[("a", RATE_HZ, "sensors = [{ trajectory = \"circle\" }]")],
        "",
    )
}

#[test]
fn a_killed_driver_goes_stale_within_two_periods_and_a_replacement_resumes() {
    let bus = TestBus::new("kill-driver");
    let lab = bus.write("lab.toml", &lab());
    let mut fusion = bus.fusion(&lab);
    let mut first = bus.sim(&lab, "a");
    {
        let client = bus.client();
        // The fusion service creates the status service last: once it is
        // there, every other service is too.
        let mut status = wait_for(Duration::from_secs(20), "the status service", || {
            client.status().ok()
        });
        let mut reader = client.target("t-a").unwrap();
        let mut stream = client.pose_stream().unwrap();
        let fresh = wait_for(Duration::from_secs(20), "a fresh pose", || {
            reader.latest().filter(|r| r.state() == PoseState::Ok)
        });
        let old_session = fresh.header.sources[0].session;
        assert_running(&mut [&mut fusion, &mut first]);

        // A fresh pose on the stream first; a VM stall before the kill may
        // also make the target stale for a moment, so only a stale pose
        // declared after the kill counts.
        let mut last_ok_in = 0;
        wait_for(
            Duration::from_secs(10),
            "a fresh pose on the stream",
            || {
                while let Some(p) = stream.try_next() {
                    if p.pose.target.as_str() == "t-a" && p.pose.state() == PoseState::Ok {
                        last_ok_in = p.header.t_fusion_in_nanos;
                    }
                }
                (last_ok_in > 0).then_some(())
            },
        );
        let t_kill = trackbus_schema::now_nanos();
        first.kill9();
        let stale = wait_for(
            Duration::from_secs(10),
            "a stale pose on the stream",
            || {
                while let Some(p) = stream.try_next() {
                    if p.pose.target.as_str() != "t-a" {
                        continue;
                    }
                    match p.pose.state() {
                        PoseState::Ok => last_ok_in = p.header.t_fusion_in_nanos,
                        PoseState::Stale if p.header.t_fusion_in_nanos > t_kill => return Some(p),
                        _ => {}
                    }
                }
                None
            },
        );
        // The stale pose is stamped when the fusion service declared it: no
        // earlier than two periods after the last sample, and within two
        // periods plus scheduling slack on a loaded machine.
        assert!(last_ok_in > 0, "no fresh pose seen before the stale one");
        let silent = stale.header.t_fusion_in_nanos - last_ok_in;
        assert!(
            silent > 2 * PERIOD_NANOS,
            "declared stale after {silent} ns, before two periods"
        );
        assert!(
            silent < 2 * PERIOD_NANOS + 100_000_000,
            "declared stale after {silent} ns; two periods are {} ns",
            2 * PERIOD_NANOS
        );

        // The reader keeps reading the last pose, flagged stale, ageing.
        let r1 = reader.latest().unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let r2 = reader.latest().unwrap();
        assert_eq!(r1.state(), PoseState::Stale);
        assert!(
            r2.age() > r1.age(),
            "age does not grow: {:?} then {:?}",
            r1.age(),
            r2.age()
        );
        assert_eq!(
            r2.pose.pos_m, r1.pose.pos_m,
            "a stale pose keeps the last position"
        );

        // The bus status says so too.
        wait_for(
            Duration::from_secs(5),
            "device a stale or gone in the status",
            || {
                let s = status.try_latest()?;
                let d = s.devices().iter().find(|d| d.device.as_str() == "a")?;
                matches!(d.state(), DeviceState::Stale | DeviceState::Gone).then_some(())
            },
        );

        // A replacement driver under the same device id: fresh poses in the
        // same reader, from a new session.
        let mut second = bus.sim(&lab, "a");
        let resumed = wait_for(
            Duration::from_secs(20),
            "a fresh pose from the new driver",
            || {
                reader.latest().filter(|r| {
                    r.state() == PoseState::Ok && r.header.sources[0].session != old_session
                })
            },
        );
        assert!(resumed.age() < Duration::from_secs(1));
        let restarts = wait_for(Duration::from_secs(5), "the restart in the status", || {
            let s = status.try_latest()?;
            let d = *s.devices().iter().find(|d| d.device.as_str() == "a")?;
            (d.state() == DeviceState::Streaming && d.driver_pid == second.pid())
                .then_some(d.restarts)
        });
        assert_eq!(restarts, 1);
        assert_eq!(
            wait_for(Duration::from_secs(5), "status", || status.try_latest()).devices()[0].dropped,
            0,
            "a restart is not a sequence gap"
        );
        second.terminate(Duration::from_secs(5));
    }
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}

#[test]
fn readers_see_a_fusion_restart_as_stale_then_fresh() {
    let bus = TestBus::new("kill-fusion");
    let lab = bus.write("lab.toml", &lab());
    let mut fusion = bus.fusion(&lab);
    let mut driver = bus.sim(&lab, "a");
    {
        let client = bus.client();
        let mut reader = wait_for(Duration::from_secs(20), "target t-a", || {
            client.target("t-a").ok()
        });
        let first = wait_for(Duration::from_secs(20), "a fresh pose", || {
            reader.latest().filter(|r| r.state() == PoseState::Ok)
        });
        let fusion_pid = fusion.pid();
        fusion.kill9();
        assert!(!pid_alive(fusion_pid));

        // Nobody announces anything now; the reader itself sees the pose age
        // past its stale limit.
        let stale = wait_for(
            Duration::from_secs(10),
            "the reader to see the pose stale",
            || reader.latest().filter(|r| r.state() == PoseState::Stale),
        );
        assert_eq!(stale.header.fusion_session, first.header.fusion_session);

        let mut second = bus.fusion(&lab);
        let fresh = wait_for(
            Duration::from_secs(20),
            "a fresh pose from the new fusion service",
            || {
                reader.latest().filter(|r| {
                    r.state() == PoseState::Ok
                        && r.header.fusion_session != first.header.fusion_session
                })
            },
        );
        assert!(fresh.age() < Duration::from_secs(1));
        assert_running(&mut [&mut driver, &mut second]);
        driver.terminate(Duration::from_secs(5));
        second.terminate(Duration::from_secs(5));
    }
    bus.assert_clean();
}
