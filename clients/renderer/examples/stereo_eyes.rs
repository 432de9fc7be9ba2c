//! A stereo renderer's per-frame read: predict the glasses' pose to the time
//! the frame will be on the display, then take both eyes from it (seed 000:
//! `H·(∓d/2, 0, 0, 1)` with the interocular distance of the registration).
//!
//! Run it while `trackbus up` runs the demo lab (its "head" target is a pair
//! of glasses): `cargo run -p trackbus_client --example stereo_eyes`.
use std::{process::ExitCode, time::Duration};

use trackbus_client::{Bus, ClientError, Point3, trackbus_schema::now_nanos};

/// How long after the read a frame reaches the display (render + scan-out).
const DISPLAY_DELAY: Duration = Duration::from_millis(16);

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), ClientError> {
    let bus = Bus::from_env()?;
    let mut head = bus.wait_for_target("head", Duration::from_secs(10))?;
    for _frame in 0..300 {
        let t_photon = now_nanos() + DISPLAY_DELAY.as_nanos() as u64;
        if let Some(r) = head.latest() {
            // A fresh pose moved on to the display time; else the pose as it is
            // (its state says whether it can be trusted).
            let eyes = match r.predict(t_photon) {
                Ok(p) => p.eyes(),
                Err(_) => r.eyes(),
            };
            match eyes {
                Some(e) => draw(e.left, e.right),
                None => eprintln!("target \"head\" is not a pair of glasses (glasses = true)"),
            }
        }
        std::thread::sleep(Duration::from_millis(11)); // ~90 Hz frame loop
    }
    Ok(())
}

/// Stands in for rendering one view per eye from its position (display
/// coordinates, metres: origin at the screen centre, x right, y up, z out).
fn draw(left: Point3<f64>, right: Point3<f64>) {
    let d_mm = (right - left).norm() * 1e3;
    println!("left {left:.3?} right {right:.3?} ({d_mm:.1} mm apart)");
}
