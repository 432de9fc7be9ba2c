//! `trackbus calibrate crosstalk` (seed 001 eq. 4–7) against the real
//! binaries: the simulated blob camera is tilted relative to the tracking z
//! axis (its `camera.rotation_deg`, docs/blob.md), the hand is moved
//! straight up and down, the command fits the slopes from the camera's
//! centroids and writes them into the lab file (keeping its comments); the
//! fitted slopes match the ones the tilt implies, and once the fusion
//! service runs with them the opto-inertial target's x and y no longer
//! drift with z. Then the command's refusals: no such target, a target
//! that is not optical, no samples, too few samples, a malformed lab file
//! (never overwritten), `--dry-run`, and the offline `--from` mode.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests unwrap: a failure is the report

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use nalgebra::{Point3, Vector3};
use trackbus_filters::opto::{LedPair, PinholeModel, fit_crosstalk};
use trackbus_schema::Contributors;
use trackbus_support::lab::{Lab, Offset};
use trackbus_tests::{Proc, TestBus, bin, wait_for};

/// The camera's tilt: 5° about display x (the LED baseline, so the LEDs stay
/// parallel to the image) and 3° about display z.
const CAMERA_ROTATION_DEG: [f64; 3] = [95.0, 0.0, 3.0];

/// Hand held level, moved straight along display y (up) over 30 cm and back
/// in 6 s.
const SCRIPT: &str = "t_s,x_m,y_m,z_m,qw,qx,qy,qz
0,0.0,-0.15,0.5,1,0,0,0
3,0.0,0.15,0.5,1,0,0,0
6,0.0,-0.15,0.5,1,0,0,0
";

fn lab_text() -> String {
    let [rx, ry, rz] = CAMERA_ROTATION_DEG;
    format!(
        r#"# Opto-inertial lab of the crosstalk test. This comment must survive.
[devices.cam]
driver = "blob"   # the simulated IR camera
rate_hz = 60
[devices.cam.blob]
source = "sim"
[devices.cam.blob.sim]
seed = 11
camera = {{ translation_m = [0.0, 0.5, 0.5], rotation_deg = [{rx}, {ry}, {rz}] }}
hand = {{ trajectory = "csv", csv = "script.csv" }}

[devices.imu]
driver = "sim"
rate_hz = 200
[devices.imu.sim]
seed = 3
tracker_from_display = {{ rotation_deg = [90.0, 0.0, 0.0] }}
sensors = [{{ trajectory = "static", center_m = [0.0, 0.0, 0.5] }}]
[devices.imu.sim.imu]

[targets.hand]
device = "imu"
madgwick = {{ beta = 0.1, initial = "accel-mag" }}
[targets.hand.optical]
camera = "cam"        # LEDs seen by the blob camera
model = "pinhole"
[targets.hand.optical.pinhole]
fx = 300.0
fy = 300.0
cx = 160.0
cy = 120.0
camera_height_m = 0.5
[targets.hand.optical.crosstalk]   # fitted by the calibration below
mx = 0.0   # metres of x per metre of z
my = 0.0
"#
    )
}

/// The slopes the tilt implies: the hand's LEDs at heights over the
/// motion, projected through the tilted camera exactly (the simulated
/// camera's pinhole, without noise), turned into positions by the lab's
/// pinhole model and fitted. (For the tilt about the LED baseline alone
/// this is exactly the tangent of the tilt, see `analytic_slopes`.)
fn expected_slopes() -> [f64; 2] {
    let camera_from_display = camera().inverse();
    let model = PinholeModel {
        focal: [300.0, 300.0],
        principal: [160.0, 120.0],
        led_spacing_m: 0.06,
        camera_height_m: 0.5,
    };
    let project = |p: Point3<f64>| {
        let c = camera_from_display * p;
        [300.0 * c.x / c.z + 160.0, 300.0 * c.y / c.z + 120.0]
    };
    let positions: Vec<[f64; 3]> = (0..=30)
        .map(|k| {
            let y = -0.15 + 0.01 * f64::from(k);
            let leds = LedPair {
                p1: project(Point3::new(-0.03, y, 0.5)),
                p2: project(Point3::new(0.03, y, 0.5)),
            };
            model.position(&leds, 1.0).unwrap()
        })
        .collect();
    slopes(&positions)
}

fn camera() -> nalgebra::Isometry3<f64> {
    Offset {
        translation_m: [0.0, 0.5, 0.5],
        rotation_deg: CAMERA_ROTATION_DEG,
    }
    .isometry()
}

/// `|tan|` of the camera's tilt off the vertical about display z and x:
/// the motion direction (display +y) in the camera frame `d`, `|d_x / d_z|`
/// and `|d_y / d_z|` (signs depend on the model's axis conventions).
fn analytic_slopes() -> [f64; 2] {
    let d = camera().rotation.inverse() * Vector3::y();
    [(d.x / d.z).abs(), (d.y / d.z).abs()]
}

/// Positions of `target`'s optical poses until `until` (given the count so
/// far) says stop; panics after `deadline`.
fn collect_positions(
    bus: &TestBus,
    target: &str,
    deadline: Duration,
    mut until: impl FnMut(usize) -> bool,
) -> Vec<[f64; 3]> {
    let client = bus.client();
    let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
        client.pose_stream().ok()
    });
    let start = Instant::now();
    let mut out = Vec::new();
    while !until(out.len()) {
        assert!(
            start.elapsed() < deadline,
            "only {} optical poses of {target} in {deadline:?}",
            out.len()
        );
        while let Some(r) = stream.try_next() {
            if r.pose.target.as_str() == target
                && r.pose.contributors & Contributors::OPTICAL != 0
                && r.pose.pos_m.iter().all(|v| v.is_finite())
            {
                out.push(r.pose.pos_m);
            }
        }
        let _ = stream.wait(Duration::from_millis(50));
    }
    out
}

fn slopes(positions: &[[f64; 3]]) -> [f64; 2] {
    let f = fit_crosstalk(positions).unwrap();
    [f.crosstalk.mx, f.crosstalk.my]
}

fn blob(bus: &TestBus, lab: &Path) -> Proc {
    bus.spawn(
        "trackbus-blob",
        &[
            "--bus",
            &bus.name,
            "--config",
            lab.to_str().unwrap(),
            "--device-id",
            "cam",
        ],
    )
}

fn json_of(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

/// The lab's crosstalk slopes.
fn lab_slopes(lab: &Path) -> [f64; 2] {
    let lab = Lab::load(lab).unwrap();
    let o = lab.targets[0].config.optical.as_ref().unwrap();
    [o.crosstalk.mx, o.crosstalk.my]
}

/// `text` and `original` differ only in the values of the `mx =` and `my =`
/// lines (their comments kept).
fn assert_only_slopes_changed(text: &str, original: &str) {
    let a: Vec<&str> = text.lines().collect();
    let b: Vec<&str> = original.lines().collect();
    assert_eq!(a.len(), b.len(), "{text}");
    for (x, y) in a.iter().zip(&b) {
        if y.starts_with("mx = ") || y.starts_with("my = ") {
            assert_eq!(x[..5], y[..5]);
            assert_eq!(
                x.split_once('#').map(|c| c.1),
                y.split_once('#').map(|c| c.1),
                "comment lost: {x}"
            );
        } else {
            assert_eq!(x, y, "a line other than the slopes changed");
        }
    }
}

#[test]
fn fitted_slopes_match_the_camera_tilt_and_remove_the_drift() {
    let bus = TestBus::new("xtalk");
    bus.write("script.csv", SCRIPT);
    let original = lab_text();
    let lab = bus.write("lab.toml", &original);
    let lab_s = lab.to_str().unwrap();
    let expected = expected_slopes();
    let analytic = analytic_slopes();
    for k in 0..2 {
        assert!(
            (expected[k].abs() - analytic[k]).abs() < 0.002,
            "{expected:?} vs {analytic:?}"
        );
    }
    let mut fusion = bus.fusion(&lab);
    let mut cam = blob(&bus, &lab);
    let mut imu = bus.sim(&lab, "imu");

    // Optical poses flow; then the calibration records while the test
    // reads the fused positions (still uncorrected).
    collect_positions(&bus, "hand", Duration::from_secs(60), |n| n >= 20);
    let mut cal = bus.spawn(
        "trackbus",
        &[
            "calibrate",
            "crosstalk",
            "--config",
            lab_s,
            "--target",
            "hand",
            "--bus",
            &bus.name,
            "--duration",
            "8s",
            "--save",
            "recorded.csv",
            "--json",
        ],
    );
    let before = collect_positions(&bus, "hand", Duration::from_secs(120), |_| !cal.running());
    let (status, _) = cal.wait(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "calibrate failed: {}",
        cal.stderr()
    );
    let report = json_of(&cal.stdout());
    let fitted = [
        report["x"]["slope"].as_f64().unwrap(),
        report["y"]["slope"].as_f64().unwrap(),
    ];
    let samples = report["samples"].as_u64().unwrap();
    let range = report["z_range_m"].as_f64().unwrap();
    let before_slopes = slopes(&before);
    eprintln!(
        "expected {expected:?} (tilt: {analytic:?}), fitted {fitted:?} ({samples} samples, z range {range:.3} m, rms x {:.3} mm y {:.3} mm, R² y {:.5}), fused before {before_slopes:?} ({} poses)",
        report["x"]["rms_m"].as_f64().unwrap() * 1e3,
        report["y"]["rms_m"].as_f64().unwrap() * 1e3,
        report["y"]["r2"].as_f64().unwrap(),
        before.len()
    );
    assert!(samples >= 200, "{report}");
    assert!(range > 0.25, "{report}");
    assert!(
        report["warnings"].as_array().unwrap().is_empty(),
        "{report}"
    );
    for k in 0..2 {
        assert!(
            // Measured: 2e-5 (x), 3e-4 (y).
            (fitted[k] - expected[k]).abs() < 0.002,
            "slope {k}: fitted {} expected {}",
            fitted[k],
            expected[k]
        );
        assert!(
            (before_slopes[k] - expected[k]).abs() < 0.01,
            "the fusion's drift before: {before_slopes:?}, expected {expected:?}"
        );
    }
    // Written, comments and layout kept.
    assert_eq!(lab_slopes(&lab), fitted);
    assert_only_slopes_changed(&std::fs::read_to_string(&lab).unwrap(), &original);
    assert!(report["written"].as_str().is_some(), "{report}");

    // The recording, fitted offline: the same slopes (a dry run).
    let out = Command::new(bin("trackbus"))
        .args([
            "calibrate",
            "crosstalk",
            "--config",
            lab_s,
            "--target",
            "hand",
        ])
        .args(["--from", "recorded.csv", "--dry-run", "--json"])
        .current_dir(&bus.dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let offline = json_of(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(offline["x"]["slope"].as_f64(), Some(fitted[0]));
    assert_eq!(offline["y"]["slope"].as_f64(), Some(fitted[1]));
    assert!(offline["written"].is_null());

    // After: the fusion service with the new slopes; x and y stay put.
    let (st, _) = fusion.terminate(Duration::from_secs(20));
    assert!(st.is_some(), "fusion did not stop");
    let mut fusion = bus.fusion(&lab);
    // Skip what the new service publishes while it converges.
    collect_positions(&bus, "hand", Duration::from_secs(60), |n| n >= 200);
    let after = collect_positions(&bus, "hand", Duration::from_secs(120), |n| n >= 1800);
    let after_slopes = slopes(&after);
    eprintln!("fused after {after_slopes:?} ({} poses)", after.len());
    for k in 0..2 {
        assert!(
            // Measured: 4e-6 (x), 1e-5 (y), from 0.052 and 0.087 before.
            after_slopes[k].abs() < 0.002,
            "the fusion's drift after: {after_slopes:?} (before {before_slopes:?})"
        );
    }

    for p in [&mut cam, &mut imu, &mut fusion] {
        let (st, _) = p.terminate(Duration::from_secs(20));
        assert!(st.is_some(), "a process did not stop");
    }
    bus.assert_clean();
}

fn run(bus: &TestBus, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(bin("trackbus"))
        .args(["calibrate", "crosstalk"])
        .args(args)
        .current_dir(&bus.dir)
        .env_remove("TRACKBUS_BUS")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn clear_errors_dry_run_and_the_offline_mode() {
    let bus = TestBus::new("xtalk-err");
    bus.write("script.csv", SCRIPT);
    let original = format!("{}\n[targets.plain]\ndevice = \"imu\"\n", lab_text());
    let lab = bus.write("lab.toml", &original);
    let lab_s = lab.to_str().unwrap();

    let (ok, _, err) = run(
        &bus,
        &["--config", lab_s, "--target", "nope", "--from", "x.csv"],
    );
    assert!(!ok);
    assert!(
        err.contains("has no target \"nope\" (targets: hand, plain)"),
        "{err}"
    );
    let (ok, _, err) = run(&bus, &["--config", lab_s, "--target", "plain"]);
    assert!(!ok);
    assert!(
        err.contains("target plain is not an opto-inertial target"),
        "{err}"
    );

    // Offline: exact lines of known slopes (x = 0.02·z + 0.01,
    // y = −0.03·z), 100 samples over 0.3 m of z.
    let mut csv = String::from("# a recording\nt,x,y,z\n");
    for i in 0..100 {
        let z = 0.2 + 0.003 * f64::from(i);
        csv.push_str(&format!(
            "{},{},{},{z}\n",
            f64::from(i) / 60.0,
            0.02 * z + 0.01,
            -0.03 * z
        ));
    }
    bus.write("line.csv", &csv);
    bus.write(
        "few.csv",
        &csv.lines().take(7).collect::<Vec<_>>().join("\n"),
    );
    bus.write("empty.csv", "t,x,y,z\n");

    let (ok, out, err) = run(
        &bus,
        &["--config", lab_s, "--target", "hand", "--from", "few.csv"],
    );
    assert!(!ok, "{out}");
    assert!(err.contains("only 5 samples (at least 30 needed"), "{err}");
    let (ok, _, err) = run(
        &bus,
        &["--config", lab_s, "--target", "hand", "--from", "empty.csv"],
    );
    assert!(!ok);
    assert!(err.contains("no samples in the file"), "{err}");

    let (ok, out, err) = run(
        &bus,
        &[
            "--config",
            lab_s,
            "--target",
            "hand",
            "--from",
            "line.csv",
            "--dry-run",
        ],
    );
    assert!(ok, "{err}");
    assert!(out.contains("100 samples"), "{out}");
    assert!(out.contains("dry run"), "{out}");
    assert!(!out.contains("warning:"), "{out}");
    assert_eq!(std::fs::read_to_string(&lab).unwrap(), original);

    let (ok, out, err) = run(
        &bus,
        &["--config", lab_s, "--target", "hand", "--from", "line.csv"],
    );
    assert!(ok, "{err}");
    assert!(out.contains("wrote mx = 0.02, my = -0.03"), "{out}");
    assert_eq!(lab_slopes(&lab), [0.02, -0.03]);
    assert_only_slopes_changed(&std::fs::read_to_string(&lab).unwrap(), &original);

    // A small z range is written, with a warning.
    let short: String = csv.lines().take(20).map(|l| format!("{l}\n")).collect();
    bus.write("short.csv", &short);
    let (ok, out, err) = run(
        &bus,
        &[
            "--config",
            lab_s,
            "--target",
            "hand",
            "--from",
            "short.csv",
            "--min-samples",
            "10",
            "--dry-run",
        ],
    );
    assert!(ok, "{err}");
    assert!(
        out.contains("warning: the tracker moved only 0.051 m along z"),
        "{out}"
    );

    // A malformed lab file: refused, left as it is.
    let broken = original.replace("[targets.plain]", "[targets.plain");
    std::fs::write(&lab, &broken).unwrap();
    let (ok, _, err) = run(
        &bus,
        &["--config", lab_s, "--target", "hand", "--from", "line.csv"],
    );
    assert!(!ok);
    assert!(
        err.contains("cannot use") && err.contains("lab.toml"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&lab).unwrap(), broken);

    // Live, with nothing publishing: no samples, and says why.
    std::fs::write(&lab, &original).unwrap();
    let mut fusion = bus.fusion(&lab);
    let (ok, _, err) = run(
        &bus,
        &[
            "--config",
            lab_s,
            "--target",
            "hand",
            "--bus",
            &bus.name,
            "--duration",
            "2s",
        ],
    );
    assert!(!ok);
    assert!(
        err.contains("no samples: no frames from camera cam on bus"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(&lab).unwrap(), original);
    let (st, _) = fusion.terminate(Duration::from_secs(20));
    assert!(st.is_some(), "fusion did not stop");
    bus.assert_clean();
}
