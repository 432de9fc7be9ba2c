//! The C# binding (`clients/csharp/Trackbus.cs`), compiled with Mono's
//! `mcs` together with a console program and run with `mono` against the
//! built cdylib: its structs have the library's size and field offsets, the
//! display → Unity conversion puts known poses where they belong, and it
//! reads a live bus with the same numbers as the Rust client. Unity itself
//! is not tested (no Unity here): `unity/TrackbusPose.cs` is compiled
//! against a small stand-in of the UnityEngine types it uses and driven
//! through one frame.
//!
//! `mcs` and `mono` come from Debian's `mono-mcs` and `mono-runtime`
//! (`tests/setup.d/csharp.sh` installs them).

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

mod common;

use std::mem::offset_of;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use trackbus_c::{TrackbusEyes, TrackbusPose};

fn csharp(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../csharp")
        .join(rel)
}

fn tool(name: &str) {
    let ok = Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {name}"))
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "{name} is missing: tests/setup.d/csharp.sh installs it (apt-get install mono-mcs mono-runtime)"
    );
}

/// Compiles `sources` into `dir/<exe>` with mcs.
fn mcs(dir: &Path, exe: &str, sources: &[PathBuf]) -> PathBuf {
    tool("mcs");
    tool("mono");
    let out = dir.join(exe);
    let mut cmd = Command::new("mcs");
    cmd.arg("-warnaserror")
        .arg(format!("-out:{}", out.display()))
        .args(sources);
    build(cmd);
    out
}

/// Runs a compiled program under mono with the built library on its path.
fn mono(exe: &Path, args: &[&str], bus: Option<&str>) -> String {
    let mut cmd = Command::new("mono");
    cmd.arg(exe).args(args).env("LD_LIBRARY_PATH", lib_dir());
    if let Some(b) = bus {
        cmd.env("TRACKBUS_BUS", b);
    }
    let out = run_with_deadline(cmd, Duration::from_secs(120));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "mono {args:?} failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn console(dir: &Path) -> PathBuf {
    mcs(
        dir,
        "TrackbusConsole.exe",
        &[csharp("Trackbus.cs"), csharp("tests/TrackbusConsole.cs")],
    )
}

macro_rules! offsets {
    ($t:ty; $($f:ident),* $(,)?) => {
        vec![$((stringify!($f).to_owned(), offset_of!($t, $f))),*]
    };
}

#[test]
fn csharp_structs_have_the_layout_of_the_library() {
    let dir = tempdir("cs-layout");
    let exe = console(&dir);
    let out = mono(&exe, &["layout"], None);
    let pose = offsets!(TrackbusPose;
        x_m, y_m, z_m, qw, qx, qy, qz, vx_m_s, vy_m_s, vz_m_s, wx_rad_s, wy_rad_s, wz_rad_s,
        age_nanos, stale_after_nanos, seq, fusion_session, t_sample_nanos, t_driver_read_nanos,
        t_publish_nanos, t_fusion_in_nanos, t_fusion_out_nanos, transit_nanos, t_read_nanos,
        t_pose_nanos, horizon_nanos, source_seq, source_session, state, contributors, quality,
        interocular_m, source_count, clock, t_bridge_out_nanos, t_bridge_in_nanos);
    let eyes = offsets!(TrackbusEyes;
        left_x_m, left_y_m, left_z_m, right_x_m, right_y_m, right_z_m);
    let mut want = vec![format!("size Pose {}", size_of::<TrackbusPose>())];
    want.extend(pose.iter().map(|(f, o)| format!("offset Pose {f} {o}")));
    want.push(format!("size Eyes {}", size_of::<TrackbusEyes>()));
    want.extend(eyes.iter().map(|(f, o)| format!("offset Eyes {f} {o}")));
    let got: Vec<&str> = out.lines().collect();
    assert_eq!(got, want, "C# layout differs from the Rust library's");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `S = diag(1, 1, -1)` applied to a point.
fn mirror(p: Point3<f64>) -> Point3<f64> {
    Point3::new(p.x, p.y, -p.z)
}

#[test]
fn display_to_unity_conversion_puts_known_poses_where_they_belong() {
    let dir = tempdir("cs-convert");
    let exe = console(&dir);
    let out = mono(&exe, &["convert"], None);
    let line = |tag: &str| -> Vec<f64> {
        let l = out
            .lines()
            .find(|l| l.starts_with(&format!("{tag} ")))
            .unwrap_or_else(|| panic!("no {tag} line in {out}"));
        numbers(l)
    };
    let close = |a: &[f64], b: &[f64], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{what}: got {a:?}, want {b:?}");
        }
    };
    // 0.6 m in front of the screen is 0.6 m before it in Unity: z = -0.6.
    close(&line("position"), &[0.1, 0.2, -0.6], "position");
    let s = 0.5f64.sqrt();
    // Turned 90° left: Unity's rotation of -90° about y, forward to -x.
    close(&line("rotation"), &[s, 0.0, -s, 0.0], "rotation");
    close(
        &line("forward"),
        &[-1.0, 0.0, 0.0],
        "forward after a left turn",
    );
    // Tilted up 30°: forward goes up and stays into the screen.
    close(
        &line("forward_up"),
        &[0.0, 0.5, 3f64.sqrt() / 2.0],
        "forward after tilting up",
    );
    // A general pose: Unity's position + rotation * S v is S (p + q v).
    let q = UnitQuaternion::from_quaternion(Quaternion::new(0.9, 0.1, -0.3, 0.2));
    let h = Isometry3::from_parts(Translation3::new(0.12, -0.05, 0.7), q);
    let world = mirror(h * Point3::new(0.032, 0.01, -0.05));
    close(&line("point"), &[world.x, world.y, world.z], "point");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn csharp_reads_the_same_live_poses_as_the_rust_client() {
    let live = LiveBus::start("cs-live");
    let exe = console(&live.bus.dir);
    let bus_name = live.bus.name.clone();
    let program = exe.clone();
    let (seen, out) = record_while(&live.bus, "t-a", move || {
        mono(&program, &["read", "t-a", "20"], Some(&bus_name))
    });
    assert!(
        out.starts_with(&format!("abi {}\n", trackbus_c::TRACKBUS_ABI_VERSION)),
        "{out}"
    );
    let poses: Vec<&str> = out.lines().filter(|l| l.starts_with("pose ")).collect();
    assert_eq!(poses.len(), 20, "{out}");
    for l in &poses {
        check_pose_line(l, &seen);
    }
    for l in out.lines().filter(|l| l.starts_with("eyes ")) {
        let i = ints(l, 2);
        let e = trackbus_client::eyes(&seen[&(i[0], i[1])].pose.isometry(), 0.064);
        let n = numbers(l);
        assert!(
            (Point3::new(n[2], n[3], n[4]) - e.left).norm() < 1e-12,
            "{l}"
        );
        assert!(
            (Point3::new(n[5], n[6], n[7]) - e.right).norm() < 1e-12,
            "{l}"
        );
    }
    // The prediction: state Predicted, t_pose = t_sample + horizon, and the
    // pose the Rust client extrapolates from the same pose by as much.
    let l = out.lines().find(|l| l.starts_with("predicted ")).unwrap();
    let i = ints(l, 5);
    let n = numbers(l);
    assert_eq!(i[2], trackbus_c::TrackbusPoseState::Predicted as u64, "{l}");
    let horizon = l.split_whitespace().nth(4).unwrap().parse::<i64>().unwrap();
    assert!(horizon > 20_000_000 && horizon <= 50_000_000, "{l}");
    let from = seen
        .get(&(i[0], i[1]))
        .unwrap_or_else(|| panic!("predicted from a pose the Rust client never saw: {l}"));
    assert_eq!(
        i[4],
        from.header.t_sample_nanos + horizon as u64,
        "t_pose: {l}"
    );
    let want = trackbus_client::extrapolate(&from.pose, horizon as f64 * 1e-9);
    let got_p = Vector3::new(n[5], n[6], n[7]);
    assert!(
        (got_p - want.translation.vector).norm() < 1e-9,
        "{l}: {want:?}"
    );
    let got_q = UnitQuaternion::from_quaternion(Quaternion::new(n[8], n[9], n[10], n[11]));
    assert!(got_q.angle_to(&want.rotation) < 1e-9, "{l}: {want:?}");
    assert!(
        out.contains("missing TargetNotFound: target \"no-such-target\" is not published on bus"),
        "{out}"
    );
    assert!(
        out.contains(
            "other thread WrongThread: this target belongs to the thread that opened its bus"
        ),
        "{out}"
    );
    assert!(out.contains("close bus first Busy\n"), "{out}");
    assert!(out.ends_with("done\n"), "{out}");
    live.finish();
}

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackbus-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Unity's (x, y, z, w) of a display rotation, as (w, x, y, z): S·R·S.
fn unity_rotation(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, -q.i, -q.j, q.k]
}

#[test]
fn unity_component_applies_the_converted_pose_and_eye_in_a_frame() {
    let live = LiveBus::start("cs-unity");
    let exe = mcs(
        &live.bus.dir,
        "UnityDriver.exe",
        &[
            csharp("Trackbus.cs"),
            csharp("unity/TrackbusPose.cs"),
            csharp("tests/UnityEngineStub.cs"),
            csharp("tests/UnityDriver.cs"),
        ],
    );
    let bus_name = live.bus.name.clone();
    let (seen, out) = record_while(&live.bus, "t-a", move || {
        mono(&exe, &["t-a"], Some(&bus_name))
    });
    let close = |got: &[f64], want: &[f64], what: &str| {
        for (g, w) in got.iter().zip(want) {
            // The Transform holds floats.
            assert!((g - w).abs() < 1e-6, "{what}: got {got:?}, want {want:?}");
        }
    };
    let parse = |tag: &str| {
        let l = out
            .lines()
            .find(|l| l.starts_with(&format!("{tag} ")))
            .unwrap_or_else(|| panic!("no {tag} line: {out}"));
        let i = ints(l, 3);
        let horizon: i64 = l.split_whitespace().nth(4).unwrap().parse().unwrap();
        let n = numbers(l);
        let r = *seen
            .get(&(i[0], i[1]))
            .unwrap_or_else(|| panic!("the Rust client never saw the pose of {l}"));
        (i[2], horizon, n[4..].to_vec(), r)
    };

    // The right eye: the head's rotation, the eye's position, both mirrored.
    let (state, _, got, r) = parse("eye");
    assert_ne!(state, trackbus_c::TrackbusPoseState::Predicted as u64);
    let eye = trackbus_client::eyes(&r.pose.isometry(), f64::from(0.064f32)).right;
    let p = mirror(eye);
    let q = unity_rotation(&r.pose.isometry().rotation);
    close(&got[..3], &[p.x, p.y, p.z], "right eye position");
    close(&got[3..], &q, "head rotation");

    // The predicted target pose, mirrored.
    let (state, horizon, got, r) = parse("predicted");
    assert_eq!(
        state,
        trackbus_c::TrackbusPoseState::Predicted as u64,
        "{out}"
    );
    assert!(horizon > 0, "{out}");
    let x = trackbus_client::extrapolate(&r.pose, horizon as f64 * 1e-9);
    let p = mirror(Point3::from(x.translation.vector));
    close(&got[..3], &[p.x, p.y, p.z], "predicted position");
    close(
        &got[3..],
        &unity_rotation(&x.rotation),
        "predicted rotation",
    );
    assert!(!out.contains("warning"), "{out}");
    assert!(out.ends_with("done\n"), "{out}");
    live.finish();
}
