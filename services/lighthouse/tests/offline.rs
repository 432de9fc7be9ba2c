//! `trackbus-lighthouse solve` on a timings CSV and an angles CSV written
//! from the simulated base station: the poses match the truth (the same
//! pipeline as the live driver), and bad rows are refused with their line.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::process::Command;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use trackbus_lighthouse::angles::SweepConvention;
use trackbus_lighthouse::layout;
use trackbus_lighthouse::station::StationModel;
use trackbus_support::lab::lighthouse::{LighthouseOptions, LighthouseSim, default_photodiodes};

const BIN: &str = env!("CARGO_BIN_EXE_trackbus-lighthouse");

fn dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("lh-offline-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn poses(csv: &str) -> Vec<(f64, Isometry3<f64>)> {
    csv.lines()
        .skip(1)
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l.split(',').take(8).map(|x| x.parse().unwrap()).collect();
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[4], v[5], v[6], v[7]));
            (
                v[0],
                Isometry3::from_parts(Translation3::from(Vector3::new(v[1], v[2], v[3])), q),
            )
        })
        .collect()
}

#[test]
fn offline_solve_of_timings_and_angles_matches_the_truth() {
    let d = dir("truth");
    let pd = default_photodiodes();
    std::fs::write(d.join("layout.toml"), layout::to_toml(&pd)).unwrap();
    let o = LighthouseOptions::default();
    let conv = SweepConvention::of(&o);
    let sim = LighthouseSim {
        seed: 11,
        ..LighthouseSim::default()
    };
    let mut model = StationModel::new(
        &sim,
        &pd,
        conv,
        o.angle_model,
        std::path::Path::new("."),
        11,
    )
    .unwrap();
    let mut timings = String::from("t_sync_s,station,axis,sensor,t_hit_s\n");
    let mut angles = String::from("t_s,sensor,h_rad,v_rad\n");
    // Start 100 s in, so the times are not small numbers.
    for k in 12_000..12_600u64 {
        let s = model.sweep(k);
        for h in &s.hits {
            timings.push_str(&format!(
                "{:.12},0,{},{},{:.12}\n",
                s.t_sync_s, s.axis, h.sensor, h.t_center_s
            ));
        }
    }
    // Exact angles of a still body at a few times.
    for t in [1.0f64, 2.0, 3.0] {
        let pose = model.station_from_sensor(t);
        for (i, p) in pd.iter().enumerate() {
            let q = pose * nalgebra::Point3::from(Vector3::from(p.position_m));
            let (h, v) = trackbus_lighthouse::angles::angles_of(o.angle_model, &q.coords).unwrap();
            angles.push_str(&format!("{t},{i},{h:.15},{v:.15}\n"));
        }
    }
    std::fs::write(d.join("timings.csv"), &timings).unwrap();
    std::fs::write(d.join("angles.csv"), &angles).unwrap();
    for (input, bound) in [("timings.csv", 0.004), ("angles.csv", 1e-9)] {
        let out = Command::new(BIN)
            .args([
                "solve",
                "--in",
                input,
                "--layout",
                "layout.toml",
                "--out",
                "poses.csv",
            ])
            .current_dir(&d)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let got = poses(&std::fs::read_to_string(d.join("poses.csv")).unwrap());
        assert!(
            got.len() >= if input == "angles.csv" { 3 } else { 590 },
            "{} poses",
            got.len()
        );
        let mut worst: f64 = 0.0;
        for (t, p) in &got {
            let truth = model.station_from_sensor(*t);
            worst = worst.max((p.translation.vector - truth.translation.vector).norm());
        }
        assert!(worst < bound, "{input}: worst {worst} m");
    }
    // A bad row: refused with its file and line.
    std::fs::write(
        d.join("bad.csv"),
        "t_sync_s,station,axis,sensor,t_hit_s\n0.1,0,0,1,0.101\n0.2,0,5,1,0.201\n",
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["solve", "--in", "bad.csv", "--layout", "layout.toml"])
        .current_dir(&d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.csv, line 3: axis = \"5\""), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
