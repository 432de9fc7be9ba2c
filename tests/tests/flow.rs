//! Poses flow from two simulated drivers (separate processes) through the
//! fusion service to a reader, with the registration applied: every pose
//! matches the simulator's ground truth.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::HashMap;
use std::time::Duration;

use nalgebra::{Isometry3, Similarity3};
use trackbus_registration::{Registration, SystemRegistration, TargetRegistration};
use trackbus_schema::PoseState;
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, truth_pose, truth_reader, wait_for};

const T_A: Offset = Offset {
    translation_m: [0.3, -0.4, 0.1],
    rotation_deg: [0.0, 0.0, 90.0],
};
const T_B: Offset = Offset {
    translation_m: [-0.5, 0.2, 1.0],
    rotation_deg: [180.0, 20.0, -35.0],
};
const MOUNT: Offset = Offset {
    translation_m: [0.01, -0.07, 0.02],
    rotation_deg: [90.0, 0.0, 10.0],
};

fn lab(registration: &str) -> String {
    let t = |o: &Offset| {
        format!(
            "{{ translation_m = {:?}, rotation_deg = {:?} }}",
            o.translation_m, o.rotation_deg
        )
    };
    format!(
        r#"
[lab]
registration = "{registration}"

[devices.a]
driver = "sim"
rate_hz = 200
[devices.a.sim]
seed = 1
tracker_from_display = {ta}
sensors = [
  {{ trajectory = "circle", radius_m = 0.2, period_s = 2, mount = {mount} }},
  {{ trajectory = "static", center_m = [0.1, 0.2, 0.3], rotation_deg = [10, 20, 30] }},
]

[devices.b]
driver = "sim"
rate_hz = 100
[devices.b.sim]
seed = 2
tracker_from_display = {tb}
sensors = [{{ trajectory = "figure-eight", radius_m = 0.1, period_s = 3 }}]

[targets.head]
device = "a"
sensor = 0
glasses = true

[targets.prop]
device = "a"
sensor = 1

[targets.wand]
device = "b"
"#,
        ta = t(&T_A),
        tb = t(&T_B),
        mount = t(&MOUNT),
    )
}

/// The registration a perfect `trackbus register` would write for `lab()`.
pub fn exact_registration() -> Registration {
    let mut r = Registration {
        interocular_m: 0.064,
        ..Registration::default()
    };
    for (sys, o) in [("a", &T_A), ("b", &T_B)] {
        r.systems.insert(
            sys.into(),
            SystemRegistration::new(Similarity3::from_isometry(o.isometry().inverse(), 1.0)),
        );
    }
    r.targets
        .insert("head".into(), TargetRegistration::new(MOUNT.isometry()));
    r
}

#[test]
fn poses_from_two_drivers_match_the_truth_in_display_coordinates() {
    let bus = TestBus::new("flow");
    exact_registration()
        .save_atomic(&bus.dir.join("registration.toml"))
        .unwrap();
    let lab = bus.write("lab.toml", &lab("registration.toml"));
    let mut fusion = bus.fusion(&lab);
    let mut a = bus.sim(&lab, "a");
    let mut b = bus.sim(&lab, "b");
    {
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let truth_a = truth_reader(&client, "a");
        let truth_b = truth_reader(&client, "b");
        let mut truth: HashMap<(String, u64, u64), Isometry3<f64>> = HashMap::new();
        let mut checked: HashMap<String, usize> = HashMap::new();
        let mut worst_m: f64 = 0.0;
        let mut worst_rad: f64 = 0.0;
        wait_for(
            Duration::from_secs(30),
            "200 checked poses per target",
            || {
                for sub in [&truth_a, &truth_b] {
                    while let Ok(Some(s)) = sub.receive() {
                        let h = s.user_header();
                        truth.insert((h.device.to_string(), h.session, h.seq), truth_pose(&s));
                    }
                }
                while let Some(p) = stream.try_next() {
                    if p.pose.state() != PoseState::Ok {
                        continue;
                    }
                    let src = p.header.sources[0];
                    let Some(t) = truth.get(&(src.device.to_string(), src.session, src.seq)) else {
                        continue;
                    };
                    let got = p.pose.isometry();
                    worst_m = worst_m.max((got.translation.vector - t.translation.vector).norm());
                    worst_rad = worst_rad.max(got.rotation.angle_to(&t.rotation));
                    *checked.entry(p.pose.target.to_string()).or_default() += 1;
                    assert!(p.header.t_sample_nanos <= p.header.t_read_nanos);
                    assert!(p.header.t_read_nanos <= p.header.t_publish_nanos);
                    assert!(p.header.t_publish_nanos <= p.header.t_fusion_in_nanos);
                    assert!(p.header.t_fusion_in_nanos <= p.header.t_fusion_out_nanos);
                    assert!(p.header.t_fusion_out_nanos <= p.t_read_nanos);
                }
                (["head", "prop", "wand"]
                    .iter()
                    .all(|t| checked.get(*t).copied().unwrap_or(0) >= 200))
                .then_some(())
            },
        );
        assert!(
            worst_m < 1e-9,
            "position differs from the truth by {worst_m} m"
        );
        assert!(
            worst_rad < 1e-9,
            "orientation differs from the truth by {worst_rad} rad"
        );

        // A renderer reading the latest head pose gets the eyes 64 mm apart.
        let mut head = client.target("head").unwrap();
        let r = wait_for(Duration::from_secs(5), "a head pose", || head.latest());
        let eyes = r.eyes().expect("head is glasses");
        assert!(((eyes.right - eyes.left).norm() - 0.064).abs() < 1e-6);
        let mut wand = client.target("wand").unwrap();
        let w = wait_for(Duration::from_secs(5), "a wand pose", || wand.latest());
        assert!(w.eyes().is_none());
    }
    for p in [&mut a, &mut b, &mut fusion] {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
    bus.assert_clean();
}
