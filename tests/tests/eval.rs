//! `trackbus eval` against the simulated lab on a bus of its own: the
//! figures it reports match what the sim was configured with.
//!
//! The sim (`services/sim/src/model.rs`) adds Gaussian position noise of
//! `position_noise_m` per axis and turns each orientation about a random
//! axis by an angle of standard deviation `orientation_noise_deg`. The
//! registration is exact except for a deliberate 3 mm shift along x, so
//! through the fusion service the static target must show:
//! - position trueness 3 mm (the bias), precision σ per axis;
//! - orientation trueness ~0, σ/√3 about each axis, σ in all.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use nalgebra::{Similarity3, Translation3};
use serde_json::Value;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::PoseState;
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, wait_for};

const LONG: Duration = Duration::from_secs(60);
const SIGMA_M: f64 = 0.001;
const SIGMA_DEG: f64 = 0.2;
const BIAS_X_M: f64 = 0.003;
const TRACKER: Offset = Offset {
    translation_m: [0.3, -0.4, 1.1],
    rotation_deg: [10.0, -30.0, 75.0],
};

fn lab() -> String {
    let t = &TRACKER;
    format!(
        r#"
[lab]
registration = "registration.toml"

[devices.still]
driver = "sim"
rate_hz = 200
[devices.still.sim]
seed = 11
tracker_from_display = {{ translation_m = {:?}, rotation_deg = {:?} }}
position_noise_m = {SIGMA_M}
orientation_noise_deg = {SIGMA_DEG}
sensors = [{{ trajectory = "static", center_m = [0.1, 0.2, 0.5], rotation_deg = [10, 20, 30] }}]

[devices.moving]
driver = "sim"
rate_hz = 200
[devices.moving.sim]
seed = 12
tracker_from_display = {{ translation_m = {:?}, rotation_deg = {:?} }}
position_noise_m = {SIGMA_M}
orientation_noise_deg = {SIGMA_DEG}
sensors = [{{ trajectory = "figure-eight", radius_m = 0.15, period_s = 3 }}]

[targets.still]
device = "still"

[targets.moving]
device = "moving"
"#,
        t.translation_m, t.rotation_deg, t.translation_m, t.rotation_deg
    )
}

/// The registration a perfect registration would find, shifted by
/// `BIAS_X_M` along the display's x for the static device only.
fn registration() -> Registration {
    let mut r = Registration::default();
    let exact = TRACKER.isometry().inverse();
    let shifted = Translation3::new(BIAS_X_M, 0.0, 0.0) * exact;
    r.systems.insert(
        "still".into(),
        SystemRegistration::new(Similarity3::from_isometry(shifted, 1.0)),
    );
    r.systems.insert(
        "moving".into(),
        SystemRegistration::new(Similarity3::from_isometry(exact, 1.0)),
    );
    r
}

fn eval(bus: &TestBus, args: &[&str]) -> (Value, String) {
    let mut all = vec!["eval"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--bus", &bus.name, "--json"]);
    let mut p = bus.spawn("trackbus", &all);
    let (status, _) = p.wait(LONG);
    let ok = status.is_some_and(|s| s.success());
    assert!(
        ok,
        "trackbus {all:?} failed:\n{}\n{}",
        p.stdout(),
        p.stderr()
    );
    let json = serde_json::from_str(&p.stdout())
        .unwrap_or_else(|e| panic!("not JSON ({e}):\n{}", p.stdout()));
    (json, p.stderr())
}

fn num(v: &Value, path: &str) -> f64 {
    let mut cur = v;
    for k in path.split('.') {
        cur = match k.parse::<usize>() {
            Ok(i) => &cur[i],
            Err(_) => &cur[k],
        };
    }
    cur.as_f64()
        .unwrap_or_else(|| panic!("{path} is not a number in {v:#}"))
}

fn within(got: f64, want: f64, rel: f64, what: &str) {
    assert!(
        (got - want).abs() <= rel * want,
        "{what}: {got} is not within {}% of {want}",
        rel * 100.0
    );
}

#[test]
fn eval_static_and_dynamic_report_the_sims_noise_and_a_known_bias() {
    let bus = TestBus::new("eval");
    registration()
        .save_atomic(&bus.dir.join("registration.toml"))
        .unwrap();
    let lab = bus.write("lab.toml", &lab());
    let mut fusion = bus.fusion(&lab);
    let mut still = bus.sim(&lab, "still");
    let mut moving = bus.sim(&lab, "moving");
    {
        let client = bus.client();
        for t in ["still", "moving"] {
            let mut r = client.wait_for_target(t, LONG).unwrap();
            wait_for(LONG, "a fresh pose", || {
                r.latest().filter(|p| p.state() == PoseState::Ok)
            });
        }
    }
    let plots = bus.dir.join("plots");

    // Static, against the sim's ground truth.
    let (s, _) = eval(
        &bus,
        &[
            "static",
            "--target",
            "still",
            "--duration",
            "3s",
            "--truth",
            "--plot",
            plots.to_str().unwrap(),
        ],
    );
    let n = num(&s, "filtered.poses");
    assert!(n > 100.0, "only {n} poses in 3 s");
    let r = "filtered.against_reference";
    within(
        num(&s, &format!("{r}.position_m.trueness")),
        BIAS_X_M,
        0.05,
        "position trueness",
    );
    within(
        num(&s, &format!("{r}.position_m.bias.0")),
        BIAS_X_M,
        0.05,
        "bias x",
    );
    for k in 0..3 {
        within(
            num(&s, &format!("{r}.position_m.sd.{k}")),
            SIGMA_M,
            0.2,
            "position sd",
        );
        within(
            num(&s, &format!("{r}.orientation_deg.sd.{k}")),
            SIGMA_DEG / 3f64.sqrt(),
            0.2,
            "orientation sd",
        );
        // Around the mean (eq. 10) the same spread, without the bias.
        within(
            num(&s, &format!("filtered.about_mean.position_m.sd.{k}")),
            SIGMA_M,
            0.2,
            "eq. 10",
        );
    }
    within(
        num(&s, &format!("{r}.orientation_deg.precision")),
        SIGMA_DEG,
        0.2,
        "orientation precision",
    );
    assert!(
        num(&s, &format!("{r}.orientation_deg.trueness")) < 0.1 * SIGMA_DEG,
        "orientation trueness: {s:#}"
    );
    // No filter on the target: no unfiltered stream, and the report says so.
    assert!(s["unfiltered"].is_null());
    assert!(
        s["notes"][0]
            .as_str()
            .unwrap()
            .contains("no unfiltered poses")
    );
    for f in [
        "static-still-filtered-error-time.png",
        "static-still-filtered-error-time.svg",
        "static-still-filtered-error-histogram.png",
    ] {
        assert!(plots.join(f).is_file(), "{f} was not written");
    }

    // Dynamic, against the truth interpolated at each pose's instant.
    let (d, _) = eval(
        &bus,
        &[
            "dynamic",
            "--target",
            "moving",
            "--duration",
            "3s",
            "--truth",
        ],
    );
    // Every pose's instant is a truth sample's: interpolation is exact, so
    // only the noise remains (no bias: the registration is exact).
    assert!(
        num(&d, &format!("{r}.position_m.trueness")) < 0.2 * SIGMA_M,
        "{d:#}"
    );
    for k in 0..3 {
        within(
            num(&d, &format!("{r}.position_m.sd.{k}")),
            SIGMA_M,
            0.2,
            "dynamic sd",
        );
    }
    let p = num(&d, &format!("{r}.position_m.precision"));
    within(p, SIGMA_M * 3f64.sqrt(), 0.2, "dynamic precision");
    // White noise: the jitter is the precision.
    within(
        num(&d, &format!("{r}.position_m.jitter")),
        p,
        0.2,
        "dynamic jitter",
    );
    within(
        num(&d, &format!("{r}.orientation_deg.precision")),
        SIGMA_DEG,
        0.2,
        "dynamic orientation",
    );
    // Only poses at the very ends of the window can miss their truth
    // (it was read before the window opened, or after it closed).
    assert!(
        num(&d, "filtered.no_reference") < 0.05 * num(&d, "filtered.poses"),
        "{d:#}"
    );

    // Rate and latency reports cover both devices and targets.
    let (rates, _) = eval(&bus, &["rate", "--duration", "1s"]);
    let streams: Vec<&str> = rates
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["stream"].as_str().unwrap())
        .collect();
    for want in [
        "device still:0",
        "device moving:0",
        "target still",
        "target moving",
    ] {
        assert!(streams.contains(&want), "{want} missing from {streams:?}");
    }
    let (lat, _) = eval(&bus, &["latency", "--duration", "1s", "--target", "moving"]);
    assert!(num(&lat, "0.poses") > 10.0, "{lat:#}");
    assert_eq!(lat[0]["stages"].as_array().unwrap().len(), 6);

    for p in [&mut still, &mut moving, &mut fusion] {
        p.terminate(LONG);
    }
    bus.assert_clean();
}
