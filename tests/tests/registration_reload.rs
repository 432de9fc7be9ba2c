//! The running fusion service reloads registration.toml when it changes; a
//! broken file is refused with a clear log line and the last good one stays.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::path::Path;
use std::time::Duration;

use nalgebra::{Isometry3, Similarity3, Translation3, Vector3};
use trackbus_client::PoseStream;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::PoseState;
use trackbus_tests::{TestBus, assert_running, sim_lab, wait_for};

fn registration(shift_x_m: f64) -> Registration {
    let mut r = Registration::default();
    r.systems.insert(
        "a".into(),
        SystemRegistration::new(Similarity3::from_isometry(
            Isometry3::from_parts(Translation3::new(shift_x_m, 0.0, 0.0), Default::default()),
            1.0,
        )),
    );
    r
}

/// Waits for `n` fresh poses and returns the largest distance of their
/// position from the static body at (0.1, 0.2, 0.3) shifted by `shift_x_m`.
fn worst_error(stream: &mut PoseStream, shift_x_m: f64, n: usize) -> f64 {
    let want = Vector3::new(0.1 + shift_x_m, 0.2, 0.3);
    let mut seen = 0;
    let mut worst: f64 = 0.0;
    // Poses already queued were computed with the registration before.
    while stream.try_next().is_some() {}
    wait_for(Duration::from_secs(10), "fresh poses", || {
        while let Some(p) = stream.try_next() {
            if p.pose.state() == PoseState::Ok {
                worst = worst.max((Vector3::from(p.pose.pos_m) - want).norm());
                seen += 1;
            }
        }
        (seen >= n).then_some(())
    });
    worst
}

fn wait_log(fusion: &trackbus_tests::Proc, needle: &str, count: usize) {
    wait_for(Duration::from_secs(10), needle, || {
        (fusion.stderr().matches(needle).count() >= count).then_some(())
    });
}

#[test]
fn a_corrupt_registration_is_refused_and_the_last_good_one_stays() {
    let bus = TestBus::new("reg-reload");
    let reg_path = bus.dir.join("registration.toml");
    registration(0.5).save_atomic(&reg_path).unwrap();
    let lab = bus.write(
        "lab.toml",
        &sim_lab(
            &[(
                "a",
                200.0,
                "sensors = [{ trajectory = \"static\", center_m = [0.1, 0.2, 0.3] }]",
            )],
            "",
        ),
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
        wait_for(Duration::from_secs(20), "a first pose", || {
            stream.try_next()
        });
        assert!(worst_error(&mut stream, 0.5, 20) < 1e-9);

        // Half a file, as an editor that crashed mid-write would leave it.
        let good = registration(0.7).to_toml();
        std::fs::write(&reg_path, &good[..good.len() / 2]).unwrap();
        wait_log(&fusion, "registration file refused", 1);
        assert!(
            worst_error(&mut stream, 0.5, 20) < 1e-9,
            "the broken file took effect"
        );

        // A matrix that is not a rigid transform.
        let sheared = registration(0.7)
            .to_toml()
            .replacen("1.0, 0.0, 0.0", "1.0, 0.4, 0.0", 1);
        assert_ne!(sheared, registration(0.7).to_toml());
        std::fs::write(&reg_path, sheared).unwrap();
        wait_log(&fusion, "registration file refused", 2);
        assert!(
            fusion.stderr().contains("not orthonormal"),
            "{}",
            fusion.stderr()
        );
        assert!(
            worst_error(&mut stream, 0.5, 20) < 1e-9,
            "the sheared file took effect"
        );

        // A good file, written atomically, takes effect without a restart.
        registration(0.7).save_atomic(&reg_path).unwrap();
        wait_log(&fusion, "registration loaded", 2);
        assert!(
            worst_error(&mut stream, 0.7, 20) < 1e-9,
            "the new registration did not take effect"
        );
        let s = wait_for(Duration::from_secs(5), "status", || {
            status
                .try_latest()
                .filter(|s| s.registration_generation == 2)
        });
        assert_eq!(s.registration_refused, 2);
        assert!(Path::new(&format!("{}.bak", reg_path.display())).exists());
        assert_running(&mut [&mut fusion, &mut driver]);
    }
    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}
