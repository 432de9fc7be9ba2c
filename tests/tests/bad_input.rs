//! Bad samples and bad files are refused and counted; nothing crashes and
//! the last good state stays.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use trackbus_schema::PoseState;
use trackbus_tests::{TestBus, assert_running, sim_lab, wait_for};

#[test]
fn nan_and_non_unit_samples_are_rejected_counted_and_fusion_keeps_going() {
    let bus = TestBus::new("bad-samples");
    let lab = bus.write(
        "lab.toml",
        &sim_lab(&[("a", 200.0, "nan_every = 5\nnon_unit_every = 7")], ""),
    );
    let mut fusion = bus.fusion(&lab);
    let mut driver = bus.sim(&lab, "a");
    {
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let mut status = wait_for(Duration::from_secs(20), "the status service", || {
            client.status().ok()
        });
        let mut good = 0;
        wait_for(Duration::from_secs(20), "200 good poses", || {
            while let Some(p) = stream.try_next() {
                assert!(
                    p.pose
                        .pos_m
                        .iter()
                        .chain(&p.pose.wxyz)
                        .all(|v| v.is_finite()),
                    "a pose with NaN was published: {:?}",
                    p.pose
                );
                let q = p.pose.wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
                assert!(
                    (q - 1.0).abs() < 1e-9,
                    "a non-unit orientation was published: {q}"
                );
                if p.pose.state() == PoseState::Ok {
                    good += 1;
                }
            }
            (good >= 200).then_some(())
        });
        let d = wait_for(Duration::from_secs(5), "rejections in the status", || {
            let s = status.try_latest()?;
            let d = *s.devices().first()?;
            (d.rejected >= 20).then_some(d)
        });
        // Every 5th and every 7th sample is bad (the 35th counts once):
        // 11 of every 35, so about 31 % of what arrived.
        let share = d.rejected as f64 / d.received as f64;
        assert!(
            (share - 11.0 / 35.0).abs() < 0.05,
            "rejected {} of {}",
            d.rejected,
            d.received
        );
        assert_eq!(d.dropped, 0);
        assert_running(&mut [&mut fusion, &mut driver]);
        wait_for(
            Duration::from_secs(5),
            "the refusal in the fusion log",
            || fusion.stderr().contains("samples refused").then_some(()),
        );
    }
    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}
