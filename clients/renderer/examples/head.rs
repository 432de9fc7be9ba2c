//! Read the head pose and the eyes once per frame, as a renderer would.
use std::time::Duration;

fn main() -> Result<(), trackbus_client::ClientError> {
    let bus = trackbus_client::Bus::from_env()?; // TRACKBUS_BUS, default "trackbus"
    let mut head = bus.wait_for_target("head", Duration::from_secs(10))?;
    for _frame in 0..900 {
        if let Some(r) = head.latest() {
            // Never torn, no system call; stale if its driver or the fusion service died.
            let p = r.pose.pos_m;
            let eyes = r.eyes().map(|e| (e.left, e.right));
            println!(
                "{:?} age {:?} at {p:.3?} eyes {eyes:.3?}",
                r.state(),
                r.age()
            );
        }
        std::thread::sleep(Duration::from_millis(11)); // ~90 Hz frame loop
    }
    Ok(())
}
