//! The opto-inertial hand of seed 001 end to end, from a lab file: the
//! simulated IR camera (`trackbus-blob`, source "sim": two LEDs on the hand,
//! rendered, blurred, noisy, found by the blob pipeline) and the simulated
//! MARG IMU (`trackbus-sim` with an `[imu]` table) move ONE hand — the same
//! trajectory spec, seed and `time_base = "monotonic"` epoch, so both
//! processes compute the same pose for the same instant — and feed the
//! fusion service's `[targets.hand.optical]` target; a reader (the client
//! library) compares the fused poses with the camera's ground truth.
//!
//! Frames: the camera sim's default mounting (0.5 m above the hand looking
//! down display −y, image up towards the screen) makes the optical world
//! frame x = display x, y = display −z (image up), z = display y (towards
//! the camera): the IMU's NWU earth frame is put there with
//! `tracker_from_display` = Rx(90°) and a translation that puts the camera
//! 0.5 m above the earth origin (`camera_height_m`). The registration of the
//! IMU's system is that transform's inverse.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use nalgebra::{Isometry3, Similarity3};
use serde_json::Value;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::{Contributors, Name, Pose, PoseHeader, PoseState, RejectReason, now_nanos};
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, truth_pose, truth_reader, wait_for};

const LONG: Duration = Duration::from_secs(120);

/// Where the IMU's earth frame (= the optical world frame) is, seen from
/// the display.
const EARTH_FROM_DISPLAY: Offset = Offset {
    translation_m: [0.0, 0.5, 0.0],
    rotation_deg: [90.0, 0.0, 0.0],
};

/// The lab: `hand` is the hand's trajectory (an inline table), `camera`
/// extra keys of the camera sim, `target` extra tables of the target.
fn lab(epoch_s: f64, hand: &str, imu: &str, camera: &str, target: &str) -> String {
    format!(
        r#"
[lab]
registration = "registration.toml"

[devices.imu]
driver = "sim"
rate_hz = 200
[devices.imu.sim]
seed = 11
time_base = "monotonic"
epoch_s = {epoch_s}
tracker_from_display = {{ translation_m = [0.0, 0.5, 0.0], rotation_deg = [90.0, 0.0, 0.0] }}
sensors = [{hand}]
{imu}
[devices.imu.sim.imu]

[devices.cam]
driver = "blob"
rate_hz = 60
[devices.cam.blob]
source = "sim"
{camera_blob}
[devices.cam.blob.sim]
seed = 11
time_base = "monotonic"
epoch_s = {epoch_s}
hand = {hand}
{camera}

[targets.hand]
device = "imu"
{target}
[targets.hand.madgwick]
initial = "accel-mag"
[targets.hand.optical]
camera = "cam"
model = "pinhole"
[targets.hand.optical.pinhole]
fx = 300.0
fy = 300.0
cx = 160.0
cy = 120.0
camera_height_m = 0.5
"#,
        camera_blob = if camera.contains("noise = 6") {
            "centroid = \"binary\""
        } else {
            ""
        }
    )
}

fn registration(bus: &TestBus) {
    let mut reg = Registration::default();
    reg.systems.insert(
        "imu".into(),
        SystemRegistration::new(Similarity3::from_isometry(
            EARTH_FROM_DISPLAY.isometry().inverse(),
            1.0,
        )),
    );
    reg.save_atomic(&bus.dir.join("registration.toml")).unwrap();
}

/// The CLOCK_MONOTONIC second that is motion time 0: now, so the occlusion
/// schedule starts with the test.
fn epoch_now() -> f64 {
    (now_nanos() as f64 * 1e-9).floor()
}

/// The camera's ground truth by sample time, interpolated.
#[derive(Default)]
struct Truth(BTreeMap<u64, Isometry3<f64>>);

impl Truth {
    fn at(&self, t: u64) -> Option<Isometry3<f64>> {
        let (ta, a) = self.0.range(..=t).next_back()?;
        let (tb, b) = self.0.range(t..).next()?;
        if tb == ta {
            return Some(*a);
        }
        // Frames are 16.7 ms apart; a gap means the truth was missed.
        if tb - ta > 40_000_000 {
            return None;
        }
        let f = (t - ta) as f64 / (tb - ta) as f64;
        Some(a.lerp_slerp(b, f))
    }
}

#[derive(Default)]
struct Errors {
    pos_sq: f64,
    rot_sq: f64,
    n: usize,
    worst_pos: f64,
    worst_rot: f64,
}

impl Errors {
    fn add(&mut self, dp_m: f64, dr_rad: f64) {
        self.pos_sq += dp_m * dp_m;
        self.rot_sq += dr_rad * dr_rad;
        self.n += 1;
        self.worst_pos = self.worst_pos.max(dp_m);
        self.worst_rot = self.worst_rot.max(dr_rad);
    }
    fn rmse_mm(&self) -> f64 {
        (self.pos_sq / self.n.max(1) as f64).sqrt() * 1e3
    }
    fn rmse_deg(&self) -> f64 {
        (self.rot_sq / self.n.max(1) as f64).sqrt().to_degrees()
    }
}

/// Motion time (s) of a stamp.
fn motion_s(t_nanos: u64, epoch_s: f64) -> f64 {
    t_nanos as f64 * 1e-9 - epoch_s
}

#[test]
fn camera_and_imu_fuse_into_the_hand_pose_and_survive_occlusion() {
    let bus = TestBus::new("opto");
    registration(&bus);
    let epoch = epoch_now();
    // Every 6 s of motion time LED 1 is hidden for 1.5 s.
    let lab = bus.write(
        "lab.toml",
        &lab(
            epoch,
            r#"{ trajectory = "figure-eight", center_m = [0.0, 0.0, 0.5], radius_m = 0.05, period_s = 8.0 }"#,
            // A NaN in the gyro of every 97th sample: refused as non-finite.
            "nan_every = 97",
            "occlude_every_s = 6.0\nocclude_for_s = 1.5\nocclude_led = 1",
            "",
        ),
    );
    let mut fusion = bus.fusion(&lab);
    let mut imu = bus.sim(&lab, "imu");
    let lab_s = lab.to_str().unwrap();
    let mut cam = bus.spawn(
        "trackbus-blob",
        &["--bus", &bus.name, "--config", lab_s, "--device-id", "cam"],
    );
    {
        let client = bus.client();
        let mut stream = wait_for(LONG, "the pose stream", || client.pose_stream().ok());
        let cam_truth = truth_reader(&client, "cam");
        let imu_truth = truth_reader(&client, "imu");
        let mut truth = Truth::default();
        // IMU truth by sample: (session, seq) → (t_sample, pose).
        let mut imu_by_seq: HashMap<(u64, u64), (u64, Isometry3<f64>)> = HashMap::new();
        let mut tracking = Errors::default();
        let mut occluded = Errors::default();
        let mut consistency = Errors::default();
        // Per occlusion window (its index): the held position, poses seen.
        let mut held: BTreeMap<i64, ([f64; 3], usize)> = BTreeMap::new();
        let mut recovered_after_occlusion = 0usize;
        let mut pending = Vec::new();
        wait_for(LONG, "tracked poses, an occlusion and the recovery", || {
            while let Ok(Some(s)) = cam_truth.receive() {
                if s.sensor == 0 {
                    truth
                        .0
                        .insert(s.user_header().t_sample_nanos, truth_pose(&s));
                }
            }
            while let Ok(Some(s)) = imu_truth.receive() {
                let h = s.user_header();
                imu_by_seq.insert((h.session, h.seq), (h.t_sample_nanos, truth_pose(&s)));
            }
            while let Some(p) = stream.try_next() {
                if p.pose.target.as_str() == "hand" && p.pose.state() == PoseState::Ok {
                    pending.push(p);
                }
            }
            // Judge the poses whose time the camera truth covers.
            let newest = truth.0.keys().next_back().copied().unwrap_or(0);
            let mut keep = Vec::new();
            for p in pending.drain(..) {
                let t = p.header.t_sample_nanos;
                if t > newest {
                    keep.push(p);
                    continue;
                }
                let Some(want) = truth.at(t) else { continue };
                let got = p.pose.isometry();
                let c = p.pose.contributors;
                assert_ne!(c & Contributors::INERTIAL, 0, "{c:#x}");
                if let Some((ti, imu_pose)) =
                    imu_by_seq.get(&(p.header.sources[0].session, p.header.sources[0].seq))
                    && let Some(cam_pose) = truth.at(*ti)
                {
                    // One hand: the IMU's truth is the camera's.
                    consistency.add(
                        (imu_pose.translation.vector - cam_pose.translation.vector).norm(),
                        imu_pose.rotation.angle_to(&cam_pose.rotation),
                    );
                }
                let dp = (got.translation.vector - want.translation.vector).norm();
                let dr = got.rotation.angle_to(&want.rotation);
                let ms = motion_s(t, epoch);
                let phase = ms.rem_euclid(6.0);
                let window = (ms / 6.0).floor() as i64;
                if ms < 2.0 {
                    // Start-up: the first window's occlusion, convergence.
                    continue;
                }
                if (0.3..1.5).contains(&phase) {
                    // LED 1 hidden for > occluded_after_ms: inertial only.
                    assert_eq!(
                        c & Contributors::OPTICAL,
                        0,
                        "optical bit while occluded at {ms:.2} s: {c:#x}"
                    );
                    let pos = p.pose.pos_m;
                    let e = held.entry(window).or_insert((pos, 0));
                    assert_eq!(e.0, pos, "position not held at {ms:.2} s");
                    e.1 += 1;
                    occluded.add(dp, dr);
                } else if phase >= 2.0 {
                    assert_ne!(
                        c & Contributors::OPTICAL,
                        0,
                        "no optical bit while visible at {ms:.2} s: {c:#x}"
                    );
                    assert_ne!(c & Contributors::POSITION, 0, "{c:#x}");
                    tracking.add(dp, dr);
                    if held.contains_key(&window) {
                        recovered_after_occlusion += 1;
                    }
                }
            }
            pending = keep;
            (tracking.n >= 1500
                && held.values().any(|(_, n)| *n >= 100)
                && recovered_after_occlusion >= 300)
                .then_some(())
        });
        println!(
            "opto-inertial hand over the bus: tracking RMSE {:.2} mm (worst {:.2} mm), {:.3} deg (worst {:.3} deg) over {} poses; occluded (position held) RMSE {:.2} mm, {:.3} deg over {} poses; IMU truth vs camera truth {:.4} mm, {:.5} deg",
            tracking.rmse_mm(),
            tracking.worst_pos * 1e3,
            tracking.rmse_deg(),
            tracking.worst_rot.to_degrees(),
            tracking.n,
            occluded.rmse_mm(),
            occluded.rmse_deg(),
            occluded.n,
            consistency.rmse_mm(),
            consistency.rmse_deg(),
        );
        // The NaN samples: refused as non-finite, as on any other target
        // (they were counted as imu-sample-skipped on an opto target).
        let mut status = client.status().unwrap();
        let imu_status = wait_for(Duration::from_secs(10), "the IMU's status", || {
            let s = status.try_latest()?;
            s.devices()
                .iter()
                .find(|d| d.device.as_str() == "imu" && d.rejected > 0)
                .copied()
        });
        assert_eq!(
            RejectReason::from_u32(imu_status.last_reject),
            RejectReason::NonFinite,
            "{imu_status:?}"
        );
        assert!(consistency.n > 100, "IMU and camera truth never matched");
        assert!(
            consistency.worst_pos < 1e-4 && consistency.worst_rot < 1e-4,
            "the two simulated devices do not move one hand"
        );
        // Bounds: measured figures (see BENCHMARKS.md) with margin.
        assert!(
            tracking.rmse_mm() < 5.0,
            "position RMSE {} mm",
            tracking.rmse_mm()
        );
        assert!(
            tracking.rmse_deg() < 1.5,
            "orientation RMSE {} deg",
            tracking.rmse_deg()
        );
        // While occluded the held position drifts from the moving hand by
        // at most the figure-eight's travel in 1.5 s; orientation continues.
        assert!(
            occluded.rmse_deg() < 2.0,
            "occluded orientation RMSE {} deg",
            occluded.rmse_deg()
        );
    }
    for p in [&mut cam, &mut imu, &mut fusion] {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
    bus.assert_clean();
}

fn eval_static(bus: &TestBus, target: &str, duration: &str) -> Value {
    let mut p = bus.spawn(
        "trackbus",
        &[
            "eval",
            "static",
            "--target",
            target,
            "--duration",
            duration,
            "--bus",
            &bus.name,
            "--json",
        ],
    );
    let (status, _) = p.wait(LONG);
    assert!(
        status.is_some_and(|s| s.success()),
        "trackbus eval static failed:\n{}\n{}",
        p.stdout(),
        p.stderr()
    );
    serde_json::from_str(&p.stdout()).unwrap_or_else(|e| panic!("not JSON ({e}):\n{}", p.stdout()))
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

/// Seed 001's static evaluation (eq. 10, Table 1): the hand held still,
/// the camera's centroids pixel-locked (binary centroids of noisy discs at
/// 320×240), RMSE around the mean before (the unfiltered stream) and after
/// the target's moving average; the paper found smoothing roughly halves it.
#[test]
fn static_evaluation_shows_the_filter_halving_the_rmse() {
    let bus = TestBus::new("opto-static");
    registration(&bus);
    let lab = bus.write(
        "lab.toml",
        &lab(
            epoch_now(),
            r#"{ trajectory = "static", center_m = [0.01, 0.0, 0.49], rotation_deg = [0.0, 0.0, 10.0] }"#,
            "",
            "noise = 6.0\nglare = 0.0",
            "filter = { kind = \"moving-average\", window = 16 }",
        ),
    );
    let mut fusion = bus.fusion(&lab);
    let mut imu = bus.sim(&lab, "imu");
    let lab_s = lab.to_str().unwrap();
    let mut cam = bus.spawn(
        "trackbus-blob",
        &["--bus", &bus.name, "--config", lab_s, "--device-id", "cam"],
    );
    let lag_ms = {
        let client = bus.client();
        let mut r = client.wait_for_target("hand", LONG).unwrap();
        wait_for(LONG, "an optical+inertial pose", || {
            r.latest().filter(|p| {
                p.state() == PoseState::Ok && p.pose.contributors & Contributors::OPTICAL != 0
            })
        });
        // The lag the filter adds, as stamped: the filtered pose's
        // t_sample against the unfiltered pose of the same newest sample.
        let mut stream = client.pose_stream().unwrap();
        let name = client
            .name()
            .unfiltered_pose_service(&Name::new("hand").unwrap())
            .unwrap();
        let unfiltered = client
            .node()
            .service_builder(&name)
            .publish_subscribe::<Pose>()
            .user_header::<PoseHeader>()
            .open()
            .unwrap()
            .subscriber_builder()
            .create()
            .unwrap();
        let mut raw_t: HashMap<(u64, u64), u64> = HashMap::new();
        let mut lags = Vec::new();
        wait_for(
            LONG,
            "200 filtered poses with their unfiltered ones",
            || {
                while let Ok(Some(s)) = unfiltered.receive() {
                    let h = s.user_header();
                    raw_t.insert((h.sources[0].session, h.sources[0].seq), h.t_sample_nanos);
                }
                while let Some(p) = stream.try_next() {
                    let src = p.header.sources[0];
                    if p.pose.target.as_str() == "hand"
                        && let Some(t) = raw_t.get(&(src.session, src.seq))
                    {
                        lags.push(t.saturating_sub(p.header.t_sample_nanos));
                    }
                }
                (lags.len() >= 200).then_some(())
            },
        );
        lags.sort_unstable();
        lags[lags.len() / 2] as f64 * 1e-6
    };
    // Let the Madgwick filter settle (accel-mag start, β = 0.1).
    std::thread::sleep(Duration::from_secs(2));
    let s = eval_static(&bus, "hand", "6s");
    let mut before = [0.0; 4];
    let mut after = [0.0; 4];
    for (k, axis) in ["0", "1", "2"].iter().enumerate() {
        before[k] = num(&s, &format!("unfiltered.about_mean.position_m.sd.{axis}"));
        after[k] = num(&s, &format!("filtered.about_mean.position_m.sd.{axis}"));
    }
    before[3] = num(&s, "unfiltered.about_mean.orientation_deg.rmse");
    after[3] = num(&s, "filtered.about_mean.orientation_deg.rmse");
    println!("moving average of 16 at 200 Hz: median stamped lag {lag_ms:.2} ms");
    // (M − 1)/2 periods at a steady 200 Hz: 37.5 ms.
    assert!((30.0..=45.0).contains(&lag_ms), "lag {lag_ms} ms");
    println!(
        "static eval, hand still (binary centroids, noise 6 grey levels, 320x240, MA window 16 at 200 Hz): position RMSE x/y/z before {:.3}/{:.3}/{:.3} mm, after {:.3}/{:.3}/{:.3} mm; orientation RMSE before {:.4} deg, after {:.4} deg",
        before[0] * 1e3,
        before[1] * 1e3,
        before[2] * 1e3,
        after[0] * 1e3,
        after[1] * 1e3,
        after[2] * 1e3,
        before[3],
        after[3]
    );
    let norm = |v: &[f64; 4]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    assert!(norm(&before) > 0.0, "no spread at all: {s:#}");
    let ratio = norm(&after) / norm(&before);
    assert!(ratio < 0.75, "position RMSE after/before = {ratio}");
    // Measured: position 0.48, orientation 0.81 (the Madgwick output is
    // already low-passed; the moving average removes less of it).
    assert!(
        after[3] < 0.95 * before[3],
        "orientation RMSE after {} vs before {}",
        after[3],
        before[3]
    );
    for p in [&mut cam, &mut imu, &mut fusion] {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
    bus.assert_clean();
}

/// The lab of docs/opto.md is a valid lab (the one this file runs, less
/// the test's epoch, faults and occlusion).
#[test]
fn the_lab_of_docs_opto_is_valid() {
    let page = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/opto.md"),
    )
    .unwrap();
    let start = page.find("```toml\n[lab]").expect("the lab block") + "```toml\n".len();
    let text = &page[start..start + page[start..].find("```").unwrap()];
    let lab = trackbus_support::lab::Lab::parse(text, None).unwrap_or_else(|e| panic!("{e}"));
    let hand = lab
        .targets
        .iter()
        .find(|t| t.name.as_str() == "hand")
        .unwrap();
    assert_eq!(hand.config.optical.as_ref().unwrap().camera, "cam");
}
