//! Read the head pose and the eyes once per frame, as a renderer would.
use std::{process::ExitCode, time::Duration};

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}"); // the message, then its causes
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), trackbus_client::ClientError> {
    let bus = trackbus_client::Bus::from_env()?; // TRACKBUS_BUS, default "trackbus"
    let mut head = bus.wait_for_target("head", Duration::from_secs(10))?;
    for _frame in 0..900 {
        // Never torn, no system call; stale if its driver or the fusion service died.
        if let Some(r) = head.latest() {
            let (state, age, at, eyes) = (r.state(), r.age(), r.pose.pos_m, r.eyes());
            println!("{state:?} age {age:?} at {at:.3?} eyes {eyes:.3?}");
        }
        std::thread::sleep(Duration::from_millis(11)); // ~90 Hz frame loop
    }
    Ok(())
}
