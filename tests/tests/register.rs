//! `trackbus register` against simulated "pose me" scenarios and the live
//! fusion service: a tracker whose frame is offset from the display by a
//! known transform, a simulated person holding a sensor at the known point
//! with tremor and a small placement error, glasses with a sensor mounted at
//! an arbitrary offset. The non-interactive wizard registers them; the
//! recovered `M`, `O` and eyes are checked against the truth, and so are the
//! poses the fusion service publishes afterwards. A broken file never takes
//! effect and the previous file is kept.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::collections::HashMap;
use std::path::Path;
use std::process::ExitStatus;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use iceoryx2::prelude::ipc;
use nalgebra::{Isometry3, Point3, Similarity3, Translation3, Vector3};
use trackbus_client::PoseStream;
use trackbus_registration::file::backup_path;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_schema::{PoseState, RawHeader, RawSample};
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, truth_pose, truth_reader, wait_for};

/// Where the simulated tracker's frame is: `tracker_from_display`.
const T: Offset = Offset {
    translation_m: [0.3, -0.4, 0.1],
    rotation_deg: [10.0, 80.0, -30.0],
};
/// The sensor on the glasses: `sensor_from_target`.
const MOUNT: Offset = Offset {
    translation_m: [0.01, -0.07, 0.02],
    rotation_deg: [90.0, 0.0, 10.0],
};
/// How far off the simulated person holds the free sensor.
const HOLD_ERROR_M: [f64; 3] = [0.001, -0.0005, 0.0005];
const HOLD_ERROR_DEG: [f64; 3] = [0.3, 0.0, -0.2];
/// The known point: one foot in front of the screen centre.
const K: [f64; 3] = [0.0, 0.0, 0.3048];

fn offset(o: &Offset) -> String {
    format!(
        "{{ translation_m = {:?}, rotation_deg = {:?} }}",
        o.translation_m, o.rotation_deg
    )
}

/// A lab with one simulated tracker `tracker` whose sensors are `sensors`
/// (TOML inline tables), target `wand` on sensor 0 and glasses `head` on
/// sensor 1.
fn lab(sensors: &[String]) -> String {
    format!(
        r#"
[lab]
name = "register-test"
registration = "registration.toml"

[devices.tracker]
driver = "sim"
rate_hz = 120
[devices.tracker.sim]
seed = 7
position_noise_m = 0.0002
orientation_noise_deg = 0.03
tracker_from_display = {t}
sensors = [
  {sensors}
]

[targets.wand]
device = "tracker"
sensor = 0

[targets.head]
device = "tracker"
sensor = 1
glasses = true
"#,
        t = offset(&T),
        sensors = sensors.join(",\n  "),
    )
}

/// The free sensor held at the known point, a little off.
fn held_sensor() -> String {
    format!(
        "{{ trajectory = \"hold\", center_m = {K:?}, tremor_m = 0.0005, hold_error_m = {HOLD_ERROR_M:?}, hold_error_deg = {HOLD_ERROR_DEG:?} }}"
    )
}

/// The glasses held with the mid-eye point at the known point.
fn held_glasses() -> String {
    format!(
        "{{ trajectory = \"hold\", center_m = {K:?}, tremor_m = 0.0005, mount = {} }}",
        offset(&MOUNT)
    )
}

/// `M` as it really is.
fn m_true() -> Isometry3<f64> {
    T.isometry().inverse()
}

/// Error of a registration `m` at the known point (metres) and in rotation (degrees).
fn m_error(m: &Isometry3<f64>) -> (f64, f64) {
    let k = Point3::from(Vector3::from(K));
    let tracker_point = m_true().inverse_transform_point(&k);
    (
        (m * tracker_point - k).norm(),
        m.rotation.angle_to(&m_true().rotation).to_degrees(),
    )
}

/// Runs `trackbus register --bus <bus> --config <lab> <args>` to the end.
fn register(bus: &TestBus, lab: &Path, args: &[&str]) -> (ExitStatus, String, String) {
    let mut all = vec![
        "register",
        "--bus",
        &bus.name,
        "--config",
        lab.to_str().expect("utf-8 path"),
    ];
    all.extend_from_slice(args);
    let mut p = bus.spawn("trackbus", &all);
    let (status, in_time) = p.wait(Duration::from_secs(90));
    assert!(in_time, "trackbus register {args:?} hung:\n{}", p.stdout());
    // The output readers finish a moment after the process.
    let mut last = (String::new(), String::new());
    wait_for(Duration::from_secs(5), "the output to settle", || {
        std::thread::sleep(Duration::from_millis(100));
        let now = (p.stdout(), p.stderr());
        let settled = now == last;
        last = now;
        settled.then_some(())
    });
    (status.expect("exit status"), last.0, last.1)
}

fn register_ok(bus: &TestBus, lab: &Path, args: &[&str]) -> String {
    let (status, out, err) = register(bus, lab, args);
    assert!(
        status.success(),
        "trackbus register {args:?} failed ({status}):\n{out}\n{err}"
    );
    out
}

/// Worst errors of fused poses against the truth, per target.
#[derive(Debug, Default, Clone, Copy)]
struct Worst {
    poses: usize,
    position_m: f64,
    rotation_deg: f64,
    eyes_m: f64,
}

/// Compares `n` fresh poses per target with the simulator's truth. For
/// glasses the eyes (at the poses' interocular distance) are compared too.
fn compare_with_truth(
    stream: &mut PoseStream,
    truth: &iceoryx2::port::subscriber::Subscriber<ipc::Service, RawSample, RawHeader>,
    n: usize,
) -> HashMap<String, Worst> {
    let mut seen: HashMap<(u64, u64), Isometry3<f64>> = HashMap::new();
    let mut worst: HashMap<String, Worst> = HashMap::new();
    while stream.try_next().is_some() {}
    wait_for(
        Duration::from_secs(30),
        "poses matched with the truth",
        || {
            while let Ok(Some(s)) = truth.receive() {
                let h = s.user_header();
                seen.insert((h.session, h.seq), truth_pose(&s));
            }
            while let Some(p) = stream.try_next() {
                if p.pose.state() != PoseState::Ok {
                    continue;
                }
                let src = p.header.sources[0];
                let Some(t) = seen.get(&(src.session, src.seq)) else {
                    continue;
                };
                let got = p.pose.isometry();
                let w = worst.entry(p.pose.target.to_string()).or_default();
                w.poses += 1;
                w.position_m = w
                    .position_m
                    .max((got.translation.vector - t.translation.vector).norm());
                w.rotation_deg = w
                    .rotation_deg
                    .max(got.rotation.angle_to(&t.rotation).to_degrees());
                if let Some(e) = p.eyes() {
                    let d = f64::from(p.pose.interocular_m);
                    let te = trackbus_client::eyes(t, d);
                    w.eyes_m = w
                        .eyes_m
                        .max((e.left - te.left).norm().max((e.right - te.right).norm()));
                }
            }
            (worst.len() == 2 && worst.values().all(|w| w.poses >= n)).then_some(())
        },
    );
    worst
}

#[test]
fn the_non_interactive_wizard_recovers_m_o_and_the_eyes_and_poses_then_match_the_truth() {
    let bus = TestBus::new("reg-batch");
    let lab_path = bus.write("lab.toml", &lab(&[held_sensor(), held_glasses()]));
    let reg_path = bus.dir.join("registration.toml");
    let mut fusion = bus.fusion(&lab_path);
    let mut driver = bus.sim(&lab_path, "tracker");
    {
        // 1. Basic registration: the free sensor, held at the known point.
        let out = register_ok(
            &bus,
            &lab_path,
            &[
                "--capture",
                "basic",
                "--device",
                "tracker",
                "--sensor",
                "0",
                "--known-point",
                "0,0,30.48cm",
                "--yes",
            ],
        );
        assert!(out.contains("captured: "), "{out}");
        assert!(out.contains("the fusion service loaded it"), "{out}");
        let reg = Registration::load(&reg_path).unwrap();
        let sys = &reg.systems["tracker"];
        let (err_m, err_deg) = m_error(&sys.display_from_tracker.isometry);
        let hold_m = Vector3::from(HOLD_ERROR_M).norm();
        eprintln!(
            "basic: M off by {:.2} mm at the known point and {:.3}° (placement error {:.2} mm, {:.2}°)",
            err_m * 1e3,
            err_deg,
            hold_m * 1e3,
            0.36
        );
        // What is left is the person's placement error; tremor and noise
        // are averaged away.
        assert!((err_m - hold_m).abs() < 0.0005, "M error {err_m} m");
        assert!(err_deg < 0.5, "M error {err_deg}°");
        assert_eq!(sys.method.as_deref(), Some("averaged"));
        assert_eq!(sys.devices, ["tracker:0"]);
        let q = &sys.quality;
        assert!(q.samples.unwrap() >= 50, "{q:?}");
        assert!(
            q.std_m.unwrap() < 0.002 && q.motion_m.unwrap() < 0.003,
            "{q:?}"
        );
        assert!(sys.captured.as_deref().is_some_and(|c| c.ends_with('Z')));
        assert!(!backup_path(&reg_path).exists());

        // The morning check: at the known point it passes; elsewhere not.
        let out = register_ok(&bus, &lab_path, &["--verify", "--once"]);
        assert!(out.contains("PASS"), "{out}");
        let (status, out, _) = register(
            &bus,
            &lab_path,
            &["--verify", "--once", "--known-point", "0,0,35cm"],
        );
        assert_eq!(status.code(), Some(3), "{out}");
        assert!(out.contains("BEYOND TOLERANCE"), "{out}");

        // 2. Glasses registration, through the M just saved.
        let out = register_ok(
            &bus,
            &lab_path,
            &["--capture", "glasses", "--target", "head", "--yes"],
        );
        assert!(out.contains("eyes at the capture"), "{out}");
        let reg = Registration::load(&reg_path).unwrap();
        let head = &reg.targets["head"];
        let o = head.sensor_from_target;
        let o_err_m = (o.translation.vector - MOUNT.isometry().translation.vector).norm();
        let o_err_deg = o.rotation.angle_to(&MOUNT.isometry().rotation).to_degrees();
        eprintln!(
            "glasses: O off by {:.2} mm and {:.3}°",
            o_err_m * 1e3,
            o_err_deg
        );
        // O inherits M's error (the glasses are registered through M).
        assert!(o_err_m < 0.004 && o_err_deg < 0.6, "O {o}");
        assert_eq!(head.devices, ["tracker:1"]);
        assert_eq!(head.method.as_deref(), Some("glasses"));
        assert!(
            reg.systems.contains_key("tracker"),
            "the basic result stays"
        );
        assert!(backup_path(&reg_path).exists());

        // 3. Interocular distance.
        register_ok(
            &bus,
            &lab_path,
            &["--capture", "interocular", "--interocular", "64mm", "--yes"],
        );
        let reg = Registration::load(&reg_path).unwrap();
        assert!((reg.interocular_m - 0.064).abs() < 1e-12);
        assert!(reg.targets.contains_key("head") && reg.systems.contains_key("tracker"));
        let verify = register_ok(&bus, &lab_path, &["--verify", "--once", "--target", "head"]);
        assert!(verify.contains("PASS"), "{verify}");

        // 4. Poses in display coordinates now match the truth: first the
        //    held poses, then the same tracker moving through the room.
        let client = bus.client();
        let mut stream = wait_for(Duration::from_secs(20), "the pose stream", || {
            client.pose_stream().ok()
        });
        let truth = truth_reader(&client, "tracker");
        let held = compare_with_truth(&mut stream, &truth, 100);
        eprintln!("held: {held:?}");
        // Held at the known point the eyes are right even though M and O each
        // carry the placement error: the errors cancel there.
        assert!(held["head"].eyes_m < 0.002, "{held:?}");
        assert!(held["wand"].position_m < 0.004, "{held:?}");

        driver.terminate(Duration::from_secs(5));
        let moving = bus.write(
            "lab-moving.toml",
            &lab(&[
                "{ trajectory = \"figure-eight\", center_m = [0.0, 0.0, 0.4], radius_m = 0.15, period_s = 3 }".into(),
                format!(
                    "{{ trajectory = \"circle\", center_m = [0.0, 0.05, 0.5], radius_m = 0.1, period_s = 4, mount = {} }}",
                    offset(&MOUNT)
                ),
            ]),
        );
        driver = bus.sim(&moving, "tracker");
        let worst = compare_with_truth(&mut stream, &truth, 200);
        eprintln!("moving: {worst:?}");
        // M and O each carry the person's 0.36° misalignment: away from the
        // known point they add up to at most 0.72°, plus tracker noise.
        for (target, w) in &worst {
            assert!(w.position_m < 0.006, "{target}: {w:?}");
            assert!(w.rotation_deg < 1.0, "{target}: {w:?}");
        }
        assert!(worst["head"].eyes_m < 0.006, "{worst:?}");
        let mut head = client.target("head").unwrap();
        let r = wait_for(Duration::from_secs(5), "a head pose", || head.latest());
        assert!((f64::from(r.pose.interocular_m) - 0.064).abs() < 1e-6);
    }
    for p in [&mut driver, &mut fusion] {
        let (status, in_time) = p.terminate(Duration::from_secs(5));
        assert!(
            in_time && status.is_some_and(|s| s.success()),
            "unclean exit: {}",
            p.stderr()
        );
    }
    bus.assert_clean();
}

#[test]
fn multi_point_captures_each_point_and_fits_them() {
    let bus = TestBus::new("reg-multi");
    // Sensor 0 is held at the known point (the basic step, which tells
    // which point each later capture is at); sensor 1 is taken to five
    // marked points in turn by a person with a steady hand.
    let points = [
        [0.0, 0.0, 0.3048],
        [-0.1, 0.0, 0.3048],
        [0.1, 0.0, 0.3048],
        [0.0, 0.1, 0.3048],
        [0.0, -0.1, 0.3048],
    ];
    let tour = format!(
        "{{ trajectory = \"hold\", tremor_m = 0.0005, hold_points_m = {points:?}, hold_s = 2.5, move_s = 0.6 }}"
    );
    let lab_path = bus.write("lab.toml", &lab(&[held_sensor(), tour]));
    let reg_path = bus.dir.join("registration.toml");
    let mut fusion = bus.fusion(&lab_path);
    let mut driver = bus.sim(&lab_path, "tracker");
    {
        register_ok(
            &bus,
            &lab_path,
            &[
                "--capture",
                "basic",
                "--device",
                "tracker",
                "--sensor",
                "0",
                "--yes",
            ],
        );
        let basic = Registration::load(&reg_path).unwrap().systems["tracker"]
            .display_from_tracker
            .isometry;
        let out = register_ok(
            &bus,
            &lab_path,
            &[
                "--capture",
                "multi-point",
                "--device",
                "tracker",
                "--sensor",
                "1",
                "--still-for",
                "0.6s",
                "--yes",
            ],
        );
        for i in 1..=5 {
            assert!(out.contains(&format!("point {i} captured")), "{out}");
        }
        let reg = Registration::load(&reg_path).unwrap();
        let sys = &reg.systems["tracker"];
        assert_eq!(sys.method.as_deref(), Some("multi-point"));
        assert_eq!(sys.devices, ["tracker:1"]);
        assert_eq!(sys.quality.points, Some(5));
        let rms = sys.quality.residual_rms_m.unwrap();
        assert!(rms < 0.001, "residual RMS {rms}");
        assert!(sys.quality.residual_max_deg.unwrap() < 0.5);
        let (err_m, err_deg) = m_error(&sys.display_from_tracker.isometry);
        let (basic_m, basic_deg) = m_error(&basic);
        eprintln!(
            "multi-point: M off by {:.2} mm, {:.3}° (basic before: {:.2} mm, {:.3}°), residual RMS {:.2} mm",
            err_m * 1e3,
            err_deg,
            basic_m * 1e3,
            basic_deg,
            rms * 1e3
        );
        assert!(err_m < 0.001 && err_deg < 0.15, "{err_m} m, {err_deg}°");
        assert!(
            err_m < basic_m,
            "the points did not improve on one held point"
        );
        // The previous (basic) file is the backup.
        let bak = Registration::load(&backup_path(&reg_path)).unwrap();
        assert_eq!(bak.systems["tracker"].method.as_deref(), Some("averaged"));
    }
    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}

/// A registration that puts the tracker's frame 0.5 m off: the wand then
/// shows up at `truth + (0.5, 0, 0)`-ish, far from anything else.
fn wrong_registration() -> Registration {
    let mut r = Registration::default();
    let m = Translation3::new(0.5, 0.0, 0.0) * m_true();
    r.systems.insert(
        "tracker".into(),
        SystemRegistration::new(Similarity3::from_isometry(m, 1.0)),
    );
    r
}

#[test]
fn a_broken_registration_never_takes_effect_and_the_previous_file_is_kept() {
    let bus = TestBus::new("reg-atomic");
    let lab_path = bus.write("lab.toml", &lab(&[held_sensor(), held_glasses()]));
    let reg_path = bus.dir.join("registration.toml");
    wrong_registration().save_atomic(&reg_path).unwrap();
    let mut fusion = bus.fusion(&lab_path);
    let mut driver = bus.sim(&lab_path, "tracker");
    {
        let client = bus.client();
        let mut wand = wait_for(Duration::from_secs(20), "the wand", || {
            client.target("wand").ok()
        });
        let k = Vector3::from(K);
        let before = k + Vector3::new(0.5, 0.0, 0.0);
        // Every wand pose seen from here on is either the old registration's
        // or the new one's: never a third thing.
        let stop = Arc::new(AtomicBool::new(false));
        let odd = Arc::new(AtomicUsize::new(0));
        let seen = Arc::new(AtomicUsize::new(0));
        let watcher = {
            let (stop, odd, seen) = (stop.clone(), odd.clone(), seen.clone());
            let name = bus.name.clone();
            std::thread::spawn(move || {
                let client = trackbus_client::Bus::open_as(&name, "watch").unwrap();
                let mut wand = client.target("wand").unwrap();
                while !stop.load(Ordering::Relaxed) {
                    if let Some(r) = wand.latest()
                        && r.state() == PoseState::Ok
                    {
                        let p = Vector3::from(r.pose.pos_m);
                        if (p - before).norm() > 0.005 && (p - k).norm() > 0.005 {
                            odd.fetch_add(1, Ordering::Relaxed);
                        }
                        seen.fetch_add(1, Ordering::Relaxed);
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            })
        };
        wait_for(
            Duration::from_secs(20),
            "the wrong registration in force",
            || {
                wand.latest()
                    .filter(|r| (Vector3::from(r.pose.pos_m) - before).norm() < 0.005)
            },
        );

        // Half a file, as a crashed editor leaves it: refused, nothing changes.
        let text = std::fs::read_to_string(&reg_path).unwrap();
        let half = &text[..text.len() / 2];
        std::fs::write(&reg_path, half).unwrap();
        wait_for(Duration::from_secs(10), "the refusal", || {
            fusion
                .stderr()
                .contains("registration file refused")
                .then_some(())
        });

        // Without --yes and without a terminal to ask on, nothing is saved.
        let (status, out, err) = register(&bus, &lab_path, &["--capture", "basic"]);
        assert!(!status.success(), "{out}");
        assert!(err.contains("not saved") && err.contains("--yes"), "{err}");
        assert!(
            out.contains("cannot be used"),
            "the broken file is not mentioned: {out}"
        );
        assert_eq!(std::fs::read_to_string(&reg_path).unwrap(), half);

        // With --yes the wizard replaces the broken file; the broken one is
        // kept byte for byte as the backup, and the fusion service takes the
        // new one without a restart.
        let out = register_ok(&bus, &lab_path, &["--capture", "basic", "--yes"]);
        assert!(out.contains("the fusion service loaded it"), "{out}");
        assert_eq!(
            std::fs::read_to_string(backup_path(&reg_path)).unwrap(),
            half
        );
        let first = std::fs::read_to_string(&reg_path).unwrap();
        Registration::parse(&first, &reg_path).unwrap();
        wait_for(
            Duration::from_secs(10),
            "the new registration in force",
            || {
                wand.latest()
                    .filter(|r| (Vector3::from(r.pose.pos_m) - k).norm() < 0.004)
            },
        );

        // While the wizard saves, a reader polling the file never sees half
        // of it; no temporary file is left.
        let reading = Arc::new(AtomicBool::new(true));
        let reads = Arc::new(AtomicUsize::new(0));
        let bad = Arc::new(AtomicUsize::new(0));
        let reader = {
            let (reading, reads, bad) = (reading.clone(), reads.clone(), bad.clone());
            let path = reg_path.clone();
            std::thread::spawn(move || {
                while reading.load(Ordering::Relaxed) {
                    match Registration::load(&path) {
                        Ok(_) => reads.fetch_add(1, Ordering::Relaxed),
                        Err(_) => bad.fetch_add(1, Ordering::Relaxed),
                    };
                }
            })
        };
        for _ in 0..3 {
            register_ok(
                &bus,
                &lab_path,
                &["--capture", "basic", "--still-for", "0.3s", "--yes"],
            );
        }
        reading.store(false, Ordering::Relaxed);
        reader.join().unwrap();
        assert_eq!(bad.load(Ordering::Relaxed), 0, "a reader saw a broken file");
        assert!(reads.load(Ordering::Relaxed) > 100);
        let leftovers: Vec<_> = std::fs::read_dir(&bus.dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        let bak = Registration::load(&backup_path(&reg_path)).unwrap();
        assert!(bak.systems["tracker"].captured.is_some());

        stop.store(true, Ordering::Relaxed);
        watcher.join().unwrap();
        assert!(seen.load(Ordering::Relaxed) > 100);
        assert_eq!(
            odd.load(Ordering::Relaxed),
            0,
            "a wand pose matched neither registration"
        );
    }
    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}

#[test]
fn without_the_fusion_service_register_says_what_to_start() {
    let bus = TestBus::new("reg-nofusion");
    let lab_path = bus.write("lab.toml", &lab(&[held_sensor(), held_glasses()]));
    let (status, out, err) = register(
        &bus,
        &lab_path,
        &["--capture", "basic", "--timeout", "2s", "--yes"],
    );
    assert!(!status.success(), "{out}");
    assert!(
        err.contains("fusion service is not running") && err.contains("trackbus up"),
        "{err}"
    );
    assert!(!bus.dir.join("registration.toml").exists());
    // A step that needs a registration first says so.
    let (status, _, err) = register(&bus, &lab_path, &["--capture", "glasses", "--yes"]);
    assert!(!status.success());
    assert!(err.contains("--capture basic"), "{err}");
    bus.assert_clean();
}

#[test]
fn the_wizard_refuses_to_run_without_a_terminal() {
    let bus = TestBus::new("reg-notty");
    let lab_path = bus.write("lab.toml", &lab(&[held_sensor(), held_glasses()]));
    let (status, _, err) = register(&bus, &lab_path, &[]);
    assert!(!status.success());
    assert!(
        err.contains("needs a terminal") && err.contains("--capture"),
        "{err}"
    );
    bus.assert_clean();
}
