//! Writes SIMULATED IMU data (the generator of `trackbus_filters::generate`)
//! as CSV for `trackbus filter madgwick`: `t,gx,gy,gz,ax,ay,az,mx,my,mz`
//! on stdout, and the true orientation `t,qw,qx,qy,qz` into the file given
//! as the first argument (if any).
//!
//! `cargo run -p trackbus_filters --example imu_csv -- truth.csv > imu.csv`

use std::io::Write;

use trackbus_filters::generate::{HandMotion, ImuModel, ImuModelConfig, generate};
use trackbus_filters::quat;

fn main() -> std::io::Result<()> {
    let truth_path = std::env::args().nth(1);
    let mut model = ImuModel::new(ImuModelConfig {
        mag_dropouts: vec![(40.0, 50.0)],
        ..ImuModelConfig::default()
    });
    let hand = HandMotion {
        base: quat::from_euler(0.5, -0.3, 2.0),
        ..HandMotion::default()
    };
    let samples = generate(&hand, &mut model, 200.0, 60.0);
    let out = std::io::stdout();
    let mut out = std::io::BufWriter::new(out.lock());
    writeln!(out, "t,gx,gy,gz,ax,ay,az,mx,my,mz")?;
    let mut truth = truth_path
        .map(|p| std::fs::File::create(p).map(std::io::BufWriter::new))
        .transpose()?;
    if let Some(t) = &mut truth {
        writeln!(t, "t,qw,qx,qy,qz")?;
    }
    for s in &samples {
        let r = &s.sim.reading;
        writeln!(
            out,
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
        )?;
        if let Some(t) = &mut truth {
            let q = s.truth;
            writeln!(t, "{},{},{},{},{}", s.t_s, q[0], q[1], q[2], q[3])?;
        }
    }
    Ok(())
}
