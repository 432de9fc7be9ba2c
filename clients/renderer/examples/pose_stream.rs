//! Every pose of every target, in order: what a recorder or an analysis
//! tool reads (a renderer wants only the latest pose; see `head`).
//!
//! `cargo run -p trackbus_client --example pose_stream`
use std::{collections::BTreeMap, process::ExitCode, time::Duration};

use trackbus_client::{Bus, ClientError};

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
    let mut stream = bus.pose_stream()?;
    // Per target: poses seen, and gaps in its `seq` (poses this reader lost
    // because it fell more than the stream's queue behind).
    let mut seen: BTreeMap<String, (u64, u64, u64)> = BTreeMap::new();
    for _ in 0..2000 {
        let Some(r) = stream.next(Duration::from_secs(2))? else {
            println!("no pose for 2 s: is the fusion service running?");
            break;
        };
        let target = r.pose.target.as_str().to_owned();
        let (count, gaps, last) = seen.entry(target).or_insert((0, 0, r.header.seq));
        if *count > 0 && r.header.seq > *last + 1 {
            *gaps += r.header.seq - *last - 1;
        }
        (*count, *last) = (*count + 1, r.header.seq);
    }
    for (target, (count, gaps, last)) in &seen {
        println!("{target}: {count} poses, newest #{last}, {gaps} lost");
    }
    Ok(())
}
