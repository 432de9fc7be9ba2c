//! Runs the offline Madgwick filter (the code behind `trackbus filter
//! madgwick`) on stdin at a fixed rate: `filter_csv BETA RATE_HZ < imu.csv > q.csv`.

use trackbus_filters::csv::{Timing, run};
use trackbus_filters::madgwick::MadgwickConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut a = std::env::args().skip(1);
    let beta: f64 = a.next().ok_or("BETA")?.parse()?;
    let rate: f64 = a.next().ok_or("RATE_HZ")?.parse()?;
    let config = MadgwickConfig {
        beta,
        ..MadgwickConfig::default()
    };
    let stdin = std::io::stdin();
    let s = run(
        stdin.lock(),
        std::io::stdout().lock(),
        config,
        Timing::Rate(rate),
        |_| {},
    )?;
    eprintln!("{s:?}");
    Ok(())
}
