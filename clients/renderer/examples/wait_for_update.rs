//! Sleep until each new pose instead of polling: for a tool that reacts to
//! poses (logging, an experiment's trigger), not for a frame loop — a frame
//! loop calls `latest()` once per frame (see the `head` example).
//!
//! `cargo run -p trackbus_client --example wait_for_update -- wand`
use std::{process::ExitCode, time::Duration};

use trackbus_client::{Bus, ClientError};

fn main() -> ExitCode {
    let target = std::env::args().nth(1).unwrap_or_else(|| "head".into());
    match run(&target) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(target: &str) -> Result<(), ClientError> {
    let bus = Bus::from_env()?;
    let mut pose = bus.wait_for_target(target, Duration::from_secs(10))?;
    let mut last_seq = None;
    for _ in 0..200 {
        // Blocks in the kernel until the fusion service publishes a newer
        // pose of this target, or a second passes (then: None).
        match pose.wait_for_update(Duration::from_secs(1))? {
            Some(r) => {
                let seq = r.header.seq;
                // A gap in `seq` is a pose this reader slept through: latest
                // value, not a queue (use the pose stream to see every pose).
                let missed = last_seq.map_or(0, |l: u64| seq.saturating_sub(l + 1));
                last_seq = Some(seq);
                println!(
                    "{target} #{seq} {:?} age {:?} missed {missed}",
                    r.state(),
                    r.age()
                );
            }
            None => println!("{target}: no new pose for 1 s (driver or fusion service stopped?)"),
        }
    }
    Ok(())
}
