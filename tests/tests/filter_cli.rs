//! `trackbus filter madgwick`, the real binary: on SIMULATED IMU data of
//! known true orientation (the generator of `trackbus_filters::generate`) it
//! writes one orientation row per input row that tracks the truth, gives
//! the same numbers as the library filter (the code the fusion service
//! runs), and refuses a malformed row with its line number.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::fmt::Write as _;
use std::process::Command;

use trackbus_filters::generate::{HandMotion, ImuModel, ImuModelConfig, generate};
use trackbus_filters::madgwick::{Initial, Madgwick, MadgwickConfig};
use trackbus_filters::quat::{self, angle_between};
use trackbus_tests::{TestBus, bin};

fn run(bus: &TestBus, args: &[&str]) -> std::process::Output {
    Command::new(bin("trackbus"))
        .args(["filter", "madgwick"])
        .args(args)
        .current_dir(&bus.dir)
        .output()
        .unwrap()
}

fn parse_q(text: &str) -> Vec<(String, [f64; 4])> {
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 5, "{l}");
            let q = [1, 2, 3, 4].map(|k| f[k].parse::<f64>().unwrap());
            (f[0].to_owned(), q)
        })
        .collect()
}

#[test]
fn filter_madgwick_tracks_generated_data_and_matches_the_library() {
    let bus = TestBus::new("filtercli");
    let mut model = ImuModel::new(ImuModelConfig {
        mag_dropouts: vec![(20.0, 25.0)],
        ..ImuModelConfig::default()
    });
    let hand = HandMotion {
        base: quat::from_euler(0.5, -0.3, 2.0),
        ..HandMotion::default()
    };
    let samples = generate(&hand, &mut model, 200.0, 40.0);
    let mut csv = String::from("t,gx,gy,gz,ax,ay,az,mx,my,mz\n");
    for s in &samples {
        let r = &s.sim.reading;
        writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{}",
            s.t_s,
            r.gyro[0],
            r.gyro[1],
            r.gyro[2],
            r.accel[0],
            r.accel[1],
            r.accel[2],
            r.mag[0],
            r.mag[1],
            r.mag[2]
        )
        .unwrap();
    }
    bus.write("imu.csv", &csv);

    for timing in [&["--rate", "200"][..], &["--dt-from-t"][..]] {
        let mut args = vec![
            "--in",
            "imu.csv",
            "--out",
            "q.csv",
            "--beta",
            "0.1",
            "--zeta",
            "0.002",
            "--initial",
            "accel-mag",
        ];
        args.extend_from_slice(timing);
        let out = run(&bus, &args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let summary = String::from_utf8_lossy(&out.stderr);
        assert!(
            summary.contains("8000 rows") && summary.contains("1000 IMU"),
            "{summary}"
        );
        let rows = parse_q(&std::fs::read_to_string(bus.dir.join("q.csv")).unwrap());
        assert_eq!(rows.len(), samples.len(), "one row out per row in");
        // The library filter fed the same rows gives the same numbers.
        let mut f = Madgwick::new(MadgwickConfig {
            beta: 0.1,
            zeta: 0.002,
            initial: Initial::AccelMag,
            ..MadgwickConfig::default()
        })
        .unwrap();
        let (mut sq, mut n) = (0.0, 0.0);
        for (s, (t, q)) in samples.iter().zip(&rows) {
            assert_eq!(t.parse::<f64>().unwrap(), s.t_s);
            // The CSV holds the shortest round-trip text of each number.
            let r = &s.sim.reading;
            if timing[0] == "--rate" {
                f.update_dt(1.0 / 200.0, r).unwrap();
            } else {
                let _ = f.update_at(s.t_s, r);
            }
            assert_eq!(*q, f.quaternion(), "row t = {t} ({timing:?})");
            if s.t_s >= 10.0 {
                sq += angle_between(q, &s.truth).powi(2);
                n += 1.0;
            }
        }
        let rmse = (sq / n).sqrt().to_degrees();
        println!("trackbus filter madgwick {timing:?}: RMSE after 10 s {rmse:.3} deg");
        assert!(rmse < 0.8, "RMSE {rmse} deg");
    }

    // --no-mag: every row an IMU update (the first only starts the clock).
    let out = run(
        &bus,
        &["--in", "imu.csv", "--out", "-", "--beta", "0.1", "--no-mag"],
    );
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("0 MARG, 7999 IMU"));
    assert_eq!(parse_q(&String::from_utf8_lossy(&out.stdout)).len(), 8000);

    // A malformed row: a clear error naming its line, exit status 1.
    bus.write(
        "bad.csv",
        "t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,0,9.8,20,0,-40\n0.01,0,0,0,0,0,9.8,20,0\n",
    );
    let out = run(
        &bus,
        &["--in", "bad.csv", "--out", "o.csv", "--beta", "0.1"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("9 columns"), "{err}");
    // Bad settings and a missing file are refused too.
    let out = run(&bus, &["--in", "imu.csv", "--out", "o.csv", "--beta", "-1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("beta"));
    let out = run(
        &bus,
        &["--in", "nope.csv", "--out", "o.csv", "--beta", "0.1"],
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot open nope.csv"));
}
