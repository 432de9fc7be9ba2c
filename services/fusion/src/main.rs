//! `trackbus-fusion`: the registration/fusion service of a bus.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::ipc;
use trackbus_fusion::{Fusion, FusionSettings};
use trackbus_support::lab::{Lab, WaitStrategy};
use trackbus_support::{BusArgs, LogFormat, Shutdown, join, logging};

/// The trackbus fusion service: turns every driver's raw samples into poses
/// in display coordinates, for renderers to read from shared memory.
///
/// Reads the devices and targets from the lab file; reloads the
/// registration file whenever it changes (a broken file is refused and the
/// last good registration stays). `trackbus up` runs it for you.
#[derive(Debug, Parser)]
#[command(name = "trackbus-fusion", version)]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file with the devices and targets [default: the embedded demo lab]
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    /// Registration file [default: the lab's `registration`, else
    /// registration.toml beside the lab file]
    #[arg(long, value_name = "FILE")]
    registration: Option<PathBuf>,
    /// How to wait for samples: event (no CPU when idle, ~50 µs wake-up),
    /// spin (~1 µs, burns a core), spin-then-block [default: the lab's
    /// [fusion] wait]
    #[arg(long, value_name = "STRATEGY")]
    wait: Option<WaitStrategy>,
    /// For spin-then-block: µs to keep spinning after a sample [default: the lab's spin_us]
    #[arg(long, value_name = "US")]
    spin_us: Option<u64>,
    /// Log line format on stderr
    #[arg(long, value_enum, env = logging::LOG_FORMAT_ENV, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let span = logging::init("fusion", None, args.log_format);
    let _enter = span.enter();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            trackbus_support::errln!("trackbus-fusion: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let lab = match &args.config {
        Some(p) => Lab::load(p)?,
        None => Lab::demo()?,
    };
    let bus = args.bus.resolve(Some(&lab)).context("invalid bus name")?;
    let registration_path = args
        .registration
        .clone()
        .unwrap_or_else(|| lab.registration_path());
    let settings = FusionSettings {
        wait: args.wait.unwrap_or(lab.fusion.wait),
        spin_nanos: args.spin_us.unwrap_or(lab.fusion.spin_us) * 1000,
        bus: bus.clone(),
        registration_path,
        lab,
    };
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let node = join::<ipc::Service>(&bus, "fusion")?;
    let mut fusion = Fusion::start(node, settings)
        .with_context(|| format!("cannot start the fusion service on bus {bus}"))?;
    fusion.precise_waits();
    fusion.run(&shutdown)?;
    Ok(())
}
