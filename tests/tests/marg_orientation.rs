//! A MARG-only target end to end: the simulated IMU (trackbus-sim with an
//! `[imu]` table: gyro bias, noise, a field with 66° dip, a magnetometer
//! dropout) → raw MARG samples → the fusion service's Madgwick filter, with
//! the registration of the IMU's earth frame applied → a reader. The
//! orientation poses track the simulator's ground truth within a bound
//! measured here; a smoothed target also publishes its unfiltered poses and
//! stamps its filtered ones with the lag the filter adds.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::HashMap;
use std::time::Duration;

use nalgebra::{Similarity3, UnitQuaternion};
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::{Contributors, Name, Pose, PoseHeader, PoseState};
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, truth_pose, truth_reader, wait_for};

/// The IMU's earth frame (NWU) seen from the display: up is display y,
/// north is display x.
const EARTH_FROM_DISPLAY: Offset = Offset {
    translation_m: [0.0, 0.0, 0.0],
    rotation_deg: [90.0, 0.0, 0.0],
};

const LAB: &str = r#"
[lab]
registration = "registration.toml"

[devices.imu]
driver = "sim"
rate_hz = 200
[devices.imu.sim]
seed = 3
tracker_from_display = { rotation_deg = [90.0, 0.0, 0.0] }
sensors = [{ trajectory = "figure-eight", radius_m = 0.1, period_s = 5, rotation_deg = [20, -10, 30] }]
[devices.imu.sim.imu]
mag_dropouts_s = [[3.0, 4.0]]

[targets.hand]
device = "imu"
madgwick = { beta = 0.1, initial = "accel-mag" }
filter = { kind = "moving-average", window = 4 }

[targets.wrist]
device = "imu"
madgwick = { beta = 0.5 }
"#;

#[derive(Default)]
struct Errors {
    sum_sq: f64,
    n: usize,
    worst: f64,
}

impl Errors {
    fn add(&mut self, rad: f64) {
        self.sum_sq += rad * rad;
        self.n += 1;
        self.worst = self.worst.max(rad);
    }
    fn rmse_deg(&self) -> f64 {
        (self.sum_sq / self.n.max(1) as f64).sqrt().to_degrees()
    }
}

#[test]
fn a_marg_target_gets_orientation_poses_that_track_the_truth() {
    let bus = TestBus::new("marg");
    let mut reg = Registration::default();
    reg.systems.insert(
        "imu".into(),
        SystemRegistration::new(Similarity3::from_isometry(
            EARTH_FROM_DISPLAY.isometry().inverse(),
            1.0,
        )),
    );
    reg.save_atomic(&bus.dir.join("registration.toml")).unwrap();
    let lab = bus.write("lab.toml", LAB);
    let mut fusion = bus.fusion(&lab);
    let mut imu = bus.sim(&lab, "imu");
    {
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let truth_sub = truth_reader(&client, "imu");
        let unfiltered_name = client
            .name()
            .unfiltered_pose_service(&Name::new("hand").unwrap())
            .unwrap();
        let unfiltered_service =
            wait_for(Duration::from_secs(20), "the unfiltered service", || {
                client
                    .node()
                    .service_builder(&unfiltered_name)
                    .publish_subscribe::<Pose>()
                    .user_header::<PoseHeader>()
                    .open()
                    .ok()
            });
        let unfiltered = unfiltered_service.subscriber_builder().create().unwrap();
        // Truth by sample: (session, seq) → (t_sample, orientation).
        let mut truth: HashMap<(u64, u64), (u64, UnitQuaternion<f64>)> = HashMap::new();
        let mut wrist = Errors::default();
        let mut hand_raw = Errors::default();
        let mut hand = Errors::default();
        let mut magnetic = 0usize;
        let mut inertial_only = 0usize;
        let mut lags = Vec::new();
        let mut seen = 0usize;
        wait_for(
            Duration::from_secs(90),
            "enough poses of each target",
            || {
                while let Ok(Some(s)) = truth_sub.receive() {
                    let h = s.user_header();
                    truth.insert(
                        (h.session, h.seq),
                        (h.t_sample_nanos, truth_pose(&s).rotation),
                    );
                }
                let check = |p: &Pose,
                             h: &PoseHeader,
                             e: &mut Errors,
                             after: u64,
                             lag: Option<&mut Vec<u64>>| {
                    let src = h.sources[0];
                    let Some((t_sample, q)) = truth.get(&(src.session, src.seq)) else {
                        return;
                    };
                    if src.seq > after {
                        e.add(p.isometry().rotation.angle_to(q));
                    }
                    if let Some(l) = lag {
                        l.push(t_sample - h.t_sample_nanos);
                    }
                };
                while let Ok(Some(s)) = unfiltered.receive() {
                    check(s.payload(), s.user_header(), &mut hand_raw, 200, None);
                }
                while let Some(p) = stream.try_next() {
                    if p.pose.state() != PoseState::Ok {
                        continue;
                    }
                    seen += 1;
                    let c = p.pose.contributors;
                    assert_ne!(c & Contributors::INERTIAL, 0, "{c:#x}");
                    if c & Contributors::MAGNETIC != 0 {
                        magnetic += 1;
                    } else {
                        inertial_only += 1;
                    }
                    assert!(p.pose.wxyz.iter().all(|v| v.is_finite()));
                    match p.pose.target.as_str() {
                        // The wrist starts from the identity and converges at
                        // β = 0.5 rad/s: judged after 5 s. The hand starts
                        // aligned: judged after 1 s.
                        "wrist" => check(&p.pose, &p.header, &mut wrist, 1000, None),
                        "hand" => check(&p.pose, &p.header, &mut hand, 200, Some(&mut lags)),
                        other => panic!("unexpected target {other}"),
                    }
                }
                (wrist.n >= 800 && hand.n >= 1500 && hand_raw.n >= 500).then_some(())
            },
        );
        println!(
            "MARG over the bus: wrist (identity start, beta 0.5, after 5 s) RMSE {:.3} deg, worst {:.3} deg; hand unfiltered RMSE {:.3} deg; hand filtered (M = 4) RMSE {:.3} deg; {magnetic} magnetic, {inertial_only} inertial-only of {seen}",
            wrist.rmse_deg(),
            wrist.worst.to_degrees(),
            hand_raw.rmse_deg(),
            hand.rmse_deg(),
        );
        // Measured here: wrist 0.31° RMSE (worst 0.81°), hand 0.21°
        // unfiltered, 0.18° filtered; the bounds leave about 2×.
        assert!(wrist.rmse_deg() < 0.6, "wrist RMSE {}", wrist.rmse_deg());
        assert!(
            hand_raw.rmse_deg() < 0.5,
            "hand RMSE {}",
            hand_raw.rmse_deg()
        );
        assert!(
            hand.rmse_deg() < 0.5,
            "hand filtered RMSE {}",
            hand.rmse_deg()
        );
        assert!(
            wrist.worst.to_degrees() < 2.0,
            "wrist worst {}",
            wrist.worst.to_degrees()
        );
        // The dropout (motion time 3–4 s at 200 Hz, two targets) gave
        // inertial-only poses; the rest used the magnetometer.
        assert!(inertial_only >= 200, "{inertial_only} inertial-only poses");
        assert!(magnetic > inertial_only, "{magnetic} vs {inertial_only}");
        // A moving average of 4 at 200 Hz lags 1.5 periods: 7.5 ms at a
        // steady rate; the filtered poses' t_sample says so.
        lags.sort_unstable();
        let median = lags[lags.len() / 2];
        assert!(
            (5_000_000..=10_000_000).contains(&median),
            "median lag {median} ns"
        );
    }
    for p in [&mut imu, &mut fusion] {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
    bus.assert_clean();
}
