//! `trackbus filter`: run trackbus's filters offline on recorded data.

use std::fs::File;
use std::io::{BufReader, BufWriter, IsTerminal, Read, Write};
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use trackbus_filters::csv::{Timing, run};
use trackbus_filters::madgwick::{Initial, MadgwickConfig};

/// Run trackbus's filters offline, for tuning on recorded data.
#[derive(Debug, Args)]
pub struct FilterArgs {
    #[command(subcommand)]
    filter: Filter,
}

#[derive(Debug, Subcommand)]
enum Filter {
    Madgwick(MadgwickArgs),
}

/// Where the Madgwick estimate starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum InitialArg {
    /// The identity (Madgwick's report; converges at a rate set by beta).
    Identity,
    /// The orientation of the first row's accelerometer and magnetometer.
    AccelMag,
}

/// The Madgwick MARG/IMU orientation filter over a CSV file — the same code
/// the fusion service runs on a MARG device's samples.
///
/// Input columns: t,gx,gy,gz,ax,ay,az,mx,my,mz (t in seconds, gyro in
/// rad/s, accelerometer and magnetometer in any unit; a row whose mag is
/// 0,0,0 gets the IMU update, one whose accel is 0,0,0 gyro integration
/// only). A first line of column names, empty lines and lines starting with
/// '#' are skipped. Output: t,qw,qx,qy,qz, one row per input row, the
/// estimate after that row (sensor → earth, earth frame NWU: x north, y
/// west, z up; accelerometer +1 g up at rest). A row the filter must skip
/// (a NaN, time not increasing, a gap longer than --max-gap) keeps the
/// previous estimate and is counted in the summary on stderr.
///
/// Example: trackbus filter madgwick --in imu.csv --out q.csv --beta 0.1 --rate 200
#[derive(Debug, Args)]
struct MadgwickArgs {
    /// Input CSV ("-" for standard input)
    #[arg(long = "in", value_name = "IMU.CSV")]
    input: PathBuf,
    /// Output CSV ("-" for standard output)
    #[arg(long = "out", value_name = "Q.CSV")]
    output: PathBuf,
    /// β, rad/s: gain of the gradient step (0.033 to 0.1 are usual; more
    /// converges faster and drifts less, with more noise)
    #[arg(long)]
    beta: f64,
    /// ζ, rad/s²: gyroscope bias drift compensation (0 = off)
    #[arg(long, default_value_t = 0.0)]
    zeta: f64,
    /// Fixed sample rate, Hz: every row is one period (the first included)
    #[arg(long, value_name = "HZ", conflicts_with = "dt_from_t")]
    rate: Option<f64>,
    /// Δt from the t column (the default): the first row starts the clock
    #[arg(long)]
    dt_from_t: bool,
    /// Ignore the magnetometer: IMU update on every row (heading drifts)
    #[arg(long)]
    no_mag: bool,
    /// Where the estimate starts
    #[arg(long, value_enum, default_value_t = InitialArg::Identity)]
    initial: InitialArg,
    /// A time step longer than this is not integrated (with --dt-from-t),
    /// seconds
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    max_gap: f64,
}

pub fn run_command(args: FilterArgs) -> anyhow::Result<()> {
    match args.filter {
        Filter::Madgwick(a) => madgwick(a),
    }
}

fn madgwick(a: MadgwickArgs) -> anyhow::Result<()> {
    let config = MadgwickConfig {
        beta: a.beta,
        zeta: a.zeta,
        initial: match a.initial {
            InitialArg::Identity => Initial::Identity,
            InitialArg::AccelMag => Initial::AccelMag,
        },
        use_mag: !a.no_mag,
        max_dt_s: a.max_gap,
        ..MadgwickConfig::default()
    };
    config.validate().context("invalid filter settings")?;
    let timing = match a.rate {
        Some(hz) => Timing::Rate(hz),
        None => Timing::FromT,
    };
    let stdin = a.input.as_os_str() == "-";
    let (input, total): (Box<dyn Read>, Option<u64>) = if stdin {
        (Box::new(std::io::stdin().lock()), None)
    } else {
        let f =
            File::open(&a.input).with_context(|| format!("cannot open {}", a.input.display()))?;
        let len = f.metadata().ok().map(|m| m.len());
        (Box::new(f), len)
    };
    let output: Box<dyn Write> = if a.output.as_os_str() == "-" {
        Box::new(std::io::stdout().lock())
    } else {
        Box::new(
            File::create(&a.output)
                .with_context(|| format!("cannot create {}", a.output.display()))?,
        )
    };
    let bar = match total {
        Some(n) if std::io::stderr().is_terminal() => {
            let b = indicatif::ProgressBar::new(n);
            if let Ok(style) =
                indicatif::ProgressStyle::with_template("{bar:40} {bytes}/{total_bytes} {eta} left")
            {
                b.set_style(style);
            }
            Some(b)
        }
        _ => None,
    };
    let summary = run(
        BufReader::new(input),
        BufWriter::new(output),
        config,
        timing,
        |bytes| {
            if let Some(b) = &bar {
                b.set_position(bytes);
            }
        },
    )
    .with_context(|| format!("filtering {}", a.input.display()))?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let c = summary.counters;
    let b = summary.gyro_bias.map(|v| v.to_degrees());
    eprintln!(
        "{} rows: {} MARG, {} IMU, {} gyro-only updates, {} skipped{}",
        summary.rows,
        c.marg,
        c.imu,
        c.gyro_only,
        c.skipped(),
        if a.zeta > 0.0 {
            format!(
                "; gyro bias estimate [{:.4}, {:.4}, {:.4}] deg/s",
                b[0], b[1], b[2]
            )
        } else {
            String::new()
        }
    );
    if let Some((line, why)) = summary.first_skip {
        eprintln!(
            "first skipped row: line {line}: {why} (non-finite {}, absurd gyro {}, time not increasing {}, gaps {})",
            c.non_finite, c.absurd, c.not_later, c.gaps
        );
    }
    Ok(())
}
