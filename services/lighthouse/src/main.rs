//! `trackbus-lighthouse`: the Lighthouse driver, `trackbus-lighthouse
//! solve` (offline) and `trackbus-lighthouse emulate-board` (the timing
//! board's emulator on a pseudo-terminal).

mod emulate;

use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use iceoryx2::prelude::ipc;
use trackbus_lighthouse::driver::{Output, Silence, sleep_until};
use trackbus_lighthouse::offline::{self, Format};
use trackbus_lighthouse::pipeline::Pipeline;
use trackbus_lighthouse::solve::Layout;
use trackbus_lighthouse::station::{self, StationModel};
use trackbus_lighthouse::wire::Parser as WireParser;
use trackbus_lighthouse::{angles::SweepConvention, layout};
use trackbus_marg::transport::serial::SerialOpener;
use trackbus_marg::transport::{OpenError, Opener, Transport as _};
use trackbus_schema::now_nanos;
use trackbus_support::lab::lighthouse::{
    AngleModel, LighthouseOptions, LighthouseSource, UpdateMode,
};
use trackbus_support::port::{self, WaitEnd};
use trackbus_support::publish::open_truth;
use trackbus_support::{
    Backoff, DriverArgs, DriverKind, LogFormat, RawPublisher, Shutdown, driver_node_name, join,
    logging,
};

/// Lighthouse driver: sweep timings from a serial timing board (or a
/// simulated base station) become sweep angles and the pose of the
/// photodiode body, published as a 6-DOF raw pose (like any tracker), with
/// the raw hits of every sweep and the driver's status bits.
///
/// Options come from the lab file's [devices.<ID>.lighthouse] table
/// (--config): source, port, photodiode layout, update per sweep (120 Hz)
/// or per rotation (60 Hz), angle model and sweep conventions. See
/// docs/lighthouse.md for the timing board's wire format.
#[derive(Debug, Parser)]
#[command(
    name = "trackbus-lighthouse",
    version,
    after_help = "Offline: trackbus-lighthouse solve --help\nTiming board emulator: trackbus-lighthouse emulate-board --help"
)]
struct Cli {
    #[command(flatten)]
    driver: DriverArgs,
    /// Serial port of the timing board, overriding the lab file's `port`
    /// (and its source)
    #[arg(long, value_name = "PATH", conflicts_with = "sim")]
    port: Option<PathBuf>,
    /// Run the simulated base station instead of reading a board
    #[arg(long)]
    sim: bool,
    /// Check the options, print the effective settings, and exit
    #[arg(long)]
    check: bool,
}

/// Solves poses offline from a CSV of sweep timings or of angles, with the
/// live driver's code, and writes them as CSV.
///
/// timings: t_sync_s,station,axis,sensor,t_hit_s (one row per hit).
/// angles:  t_s,sensor,h_rad,v_rad (one row per photodiode and solve).
/// Output:  t_s,x_m,y_m,z_m,qw,qx,qy,qz,photodiodes,rms_residual_deg,flags
/// (a `# t_s: reason` line where no pose was solved).
#[derive(Debug, Parser)]
#[command(name = "trackbus-lighthouse solve", version)]
struct SolveCli {
    /// Input CSV (timings or angles)
    #[arg(long = "in", value_name = "CSV")]
    input: PathBuf,
    /// Output CSV of poses ("-" for standard output)
    #[arg(long, value_name = "CSV", default_value = "-")]
    out: PathBuf,
    /// Photodiode layout file ([[photodiode]] tables); overrides the lab's
    #[arg(long, value_name = "LAYOUT.TOML")]
    layout: Option<PathBuf>,
    /// Input format
    #[arg(long, value_enum, default_value_t = Format::Auto)]
    format: Format,
    /// Lab file whose [devices.<ID>.lighthouse] table gives the options
    #[arg(long, value_name = "LAB.TOML", requires = "device_id")]
    config: Option<PathBuf>,
    /// The device in the lab file
    #[arg(long, value_name = "ID")]
    device_id: Option<String>,
    /// A pose per sweep or per rotation, overriding the lab
    #[arg(long, value_enum)]
    update: Option<UpdateArg>,
    /// Angle model, overriding the lab
    #[arg(long, value_enum)]
    angle_model: Option<ModelArg>,
    /// Rotor speed, rpm, overriding the lab [default: 3600]
    #[arg(long, value_name = "RPM")]
    rpm: Option<f64>,
    /// Log line format on stderr
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum UpdateArg {
    /// After every sweep (120 Hz at 3600 rpm)
    Sweep,
    /// After every vertical sweep (60 Hz)
    Rotation,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum ModelArg {
    /// Two rotating planes (a real base station)
    Planes,
    /// Spherical angles, seed 002 eq. 14-16
    Spherical,
}

fn main() -> ExitCode {
    let args: Vec<OsString> = std::env::args_os().collect();
    match args.get(1).and_then(|a| a.to_str()) {
        Some("solve") => {
            let cli = SolveCli::parse_from(
                std::iter::once(OsString::from("trackbus-lighthouse solve"))
                    .chain(args[2..].iter().cloned()),
            );
            let span = logging::init("lighthouse", cli.device_id.as_deref(), cli.log_format);
            let _e = span.enter();
            return finish("trackbus-lighthouse solve", run_solve(&cli));
        }
        Some("emulate-board") => {
            let cli = emulate::EmulateCli::parse_from(
                std::iter::once(OsString::from("trackbus-lighthouse emulate-board"))
                    .chain(args[2..].iter().cloned()),
            );
            let span = logging::init("lighthouse-board", cli.device_id.as_deref(), cli.log_format);
            let _e = span.enter();
            return finish("trackbus-lighthouse emulate-board", emulate::run(&cli));
        }
        _ => {}
    }
    let cli = Cli::parse();
    let span = logging::init(
        "lighthouse",
        Some(&cli.driver.device_id),
        cli.driver.log_format,
    );
    let _e = span.enter();
    finish("trackbus-lighthouse", run(&cli))
}

fn finish(name: &str, r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            trackbus_support::errln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The device's options from a lab file (`None`: no lab given).
pub(crate) fn lab_options(
    config: Option<&Path>,
    device_id: Option<&str>,
) -> anyhow::Result<(Option<LighthouseOptions>, PathBuf)> {
    let (Some(path), Some(id)) = (config, device_id) else {
        return Ok((None, PathBuf::from(".")));
    };
    let lab = trackbus_support::Lab::load(path).context("cannot use the lab file")?;
    let d = lab.device(id).with_context(|| {
        format!(
            "device {id:?} is not in {} (devices there: {})",
            path.display(),
            lab.devices
                .iter()
                .map(|d| d.id.as_str().to_owned())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    if d.config.kind() != DriverKind::Lighthouse {
        bail!(
            "device {id:?} is configured for driver {:?}, not lighthouse",
            d.config.kind().as_str()
        );
    }
    let o = d
        .config
        .lighthouse
        .as_ref()
        .map(|o| o.get_ref().clone())
        .unwrap_or_default();
    Ok((Some(o), lab.base_dir()))
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let setup = cli
        .driver
        .setup(DriverKind::Lighthouse)
        .context("invalid options")?;
    let base_dir = setup
        .lab
        .as_ref()
        .map(|l| l.base_dir())
        .unwrap_or_else(|| ".".into());
    let mut options = setup
        .device
        .as_ref()
        .and_then(|d| d.config.lighthouse.as_ref())
        .map(|o| o.get_ref().clone())
        .unwrap_or_default();
    if let Some(p) = &cli.port {
        options.port = Some(p.clone());
        options.source = LighthouseSource::Serial;
    }
    if cli.sim {
        options.source = LighthouseSource::Sim;
    }
    if let Some(problem) = options.problems().into_iter().next() {
        bail!("invalid lighthouse options: {problem}");
    }
    let photodiodes = layout::of_options(&options, &base_dir)?;
    let conv = SweepConvention::of(&options);
    let natural_hz = match options.update {
        UpdateMode::Sweep => 2.0 / conv.rotation_s,
        UpdateMode::Rotation => 1.0 / conv.rotation_s,
    };
    let rate_hz = setup
        .rate_in(0.1, 10_000.0, natural_hz)
        .context("invalid options")?;
    if cli.check {
        println!(
            "source {:?}, {} photodiodes, {} rpm (rotation {:.3} ms, sweep {:.3} ms), update per {} ({:.1} Hz), angle model {}, start_deg {:?}, direction {:?}, station {}",
            options.source,
            photodiodes.len(),
            options.rotor_rpm,
            conv.rotation_s * 1e3,
            conv.sweep_s() * 1e3,
            options.update.as_str(),
            natural_hz,
            options.angle_model.as_str(),
            options.start_deg(),
            options.direction(),
            options.station
        );
        return Ok(());
    }
    let shutdown = Shutdown::install().context("cannot install the Ctrl-C/SIGTERM handler")?;
    let node = join::<ipc::Service>(&setup.bus, &driver_node_name(&setup.device_id))?;
    let publisher = match RawPublisher::open(
        &node,
        &setup.bus,
        setup.device_id,
        (1e9 / rate_hz).round() as u64,
        &shutdown,
    ) {
        Ok(p) => p,
        Err(trackbus_support::publish::OpenRawError::Stopped) => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("cannot publish on bus {}", setup.bus)),
    };
    let mut out = Output::new(publisher, setup.device_id, options.clone());
    let pipeline = Pipeline::new(&options, Layout::new(&photodiodes));
    tracing::info!(
        bus = %setup.bus,
        source = ?options.source,
        photodiodes = photodiodes.len(),
        update = options.update.as_str(),
        rate_hz = (natural_hz * 10.0).round() / 10.0,
        session = out.publisher.session(),
        "streaming"
    );
    match options.source {
        LighthouseSource::Sim => {
            let sim = options.sim_or_default();
            let seed = match sim.seed {
                0 => now_nanos(),
                s => s,
            };
            let model = StationModel::new(
                &sim,
                &photodiodes,
                conv,
                options.angle_model,
                &base_dir,
                seed,
            )
            .context("cannot build the simulated base station")?;
            out.truth = Some((
                open_truth(&node, &setup.bus, &setup.device_id)?,
                Box::new({
                    let m = StationModel::new(
                        &sim,
                        &photodiodes,
                        conv,
                        options.angle_model,
                        &base_dir,
                        seed,
                    )?;
                    move |t| m.truth(t)
                }),
            ));
            run_sim(model, pipeline, &mut out, &options, &shutdown);
        }
        LighthouseSource::Serial => {
            let port = options.port.clone().unwrap_or_default();
            run_serial(
                SerialOpener::new(&port, options.baud),
                pipeline,
                &mut out,
                &options,
                &shutdown,
            );
        }
    }
    tracing::info!(poses = out.poses(), "stopping");
    Ok(())
}

/// The simulated station in real time: each sweep's frames are handed to
/// the pipeline when the sweep is over, as a board would send them.
fn run_sim(
    mut model: StationModel,
    mut pipeline: Pipeline,
    out: &mut Output,
    options: &LighthouseOptions,
    shutdown: &Shutdown,
) {
    let tick_hz = options.tick_hz;
    let start = now_nanos();
    let half_ns = model.convention().sweep_s() * 1e9;
    let mut k = 0u64;
    let mut skipped = 0u64;
    loop {
        let s = model.sweep(k);
        let due = start + (s.t_end_s * 1e9) as u64;
        if !sleep_until(due, shutdown) {
            return;
        }
        let now = now_nanos();
        for f in station::frames(&s, options.station, tick_hz) {
            if let Some(rep) = pipeline.push(&f, now) {
                out.on_report(&rep, now, &pipeline);
            }
        }
        k += 1;
        // Descheduled for long: a real station does not wait; neither does
        // its model.
        let behind = now.saturating_sub(due) as f64 / half_ns;
        if behind > 12.0 {
            skipped += behind as u64;
            k += behind as u64;
            tracing::debug!(skipped, "the simulated station fell behind; sweeps skipped");
        }
    }
}

/// The serial board: read, parse, assemble, solve, publish; reopen on
/// silence or failure.
fn run_serial(
    mut opener: SerialOpener,
    mut pipeline: Pipeline,
    out: &mut Output,
    options: &LighthouseOptions,
    shutdown: &Shutdown,
) {
    let what = opener.describe();
    let mut backoff = Backoff::new(
        Duration::from_millis(options.reconnect_backoff_ms),
        Duration::from_millis(options.max_reconnect_backoff_ms),
    );
    // A frame is 14 bytes: 10 bits a byte at `baud`. A partial frame that
    // is not completed in three frame times (at least 20 ms) is a stall.
    let frame_ns = 14.0 * 10.0 / f64::from(options.baud.max(1)) * 1e9;
    let mut parser = WireParser::new((3.0 * frame_ns).max(20e6) as u64);
    let mut frames = Vec::with_capacity(64);
    let mut buf = vec![0u8; 4096];
    let mut reconnects = 0u64;
    loop {
        let opened = port::wait_for(
            &what,
            shutdown,
            &mut backoff,
            || opener.open(),
            OpenError::failure,
        );
        let mut p = match opened {
            Ok(o) => o.port,
            Err(WaitEnd::Stopped) => return,
            Err(WaitEnd::Failed(e)) => {
                let wait = backoff.next_wait();
                tracing::warn!("{e}; retrying in {:.1} s", wait.as_secs_f64());
                if !shutdown.sleep(wait) {
                    return;
                }
                continue;
            }
        };
        tracing::info!("reading the timing board on {what}");
        p.discard_input();
        parser.reset();
        pipeline.reset();
        let mut silence = Silence::new(Duration::from_millis(options.watchdog_ms));
        let mut good_before = parser.counters().frames;
        let why = loop {
            if shutdown.requested() {
                return;
            }
            match p.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    let t_read = now_nanos();
                    frames.clear();
                    parser.push(&buf[..n], t_read, &mut frames);
                    out.wire = Some(parser.counters());
                    for f in &frames {
                        if let Some(rep) = pipeline.push(f, t_read) {
                            out.on_report(&rep, t_read, &pipeline);
                        }
                    }
                }
                Err(e) => break format!("the board failed ({e})"),
            }
            let good = parser.counters().frames;
            if good > good_before {
                good_before = good;
                silence.heard();
                backoff.reset();
            } else if silence.too_long() {
                let c = parser.counters();
                break format!(
                    "no valid frame for {} ms ({} bytes, {} CRC errors, {} skipped bytes so far): wrong port or baud?",
                    options.watchdog_ms, c.bytes, c.crc_errors, c.skipped_bytes
                );
            }
        };
        drop(p);
        reconnects += 1;
        let c = parser.counters();
        let wait = backoff.next_wait();
        tracing::warn!(
            crc_errors = c.crc_errors,
            truncated = c.truncated,
            skipped_bytes = c.skipped_bytes,
            "{why}: reopening {what} in {:.1} s (reconnect {reconnects})",
            wait.as_secs_f64()
        );
        if !shutdown.sleep(wait) {
            return;
        }
    }
}

fn run_solve(cli: &SolveCli) -> anyhow::Result<()> {
    let (lab, base_dir) = lab_options(cli.config.as_deref(), cli.device_id.as_deref())?;
    let mut options = lab.unwrap_or_default();
    // Offline there is no board: the options only need what solving needs.
    options.source = LighthouseSource::Sim;
    if let Some(u) = cli.update {
        options.update = match u {
            UpdateArg::Sweep => UpdateMode::Sweep,
            UpdateArg::Rotation => UpdateMode::Rotation,
        };
    }
    if let Some(m) = cli.angle_model {
        options.angle_model = match m {
            ModelArg::Planes => AngleModel::Planes,
            ModelArg::Spherical => AngleModel::Spherical,
        };
    }
    if let Some(r) = cli.rpm {
        options.rotor_rpm = r;
    }
    if let Some(problem) = options.problems().into_iter().next() {
        bail!("invalid lighthouse options: {problem}");
    }
    let photodiodes = match &cli.layout {
        Some(p) => layout::load(p)?,
        None if options.layout.is_some() || !options.photodiodes.is_empty() => {
            layout::of_options(&options, &base_dir)?
        }
        None => bail!(
            "no photodiode layout: give --layout, or --config and --device-id of a lab that has one"
        ),
    };
    let text = std::fs::read_to_string(&cli.input)
        .with_context(|| format!("cannot read {}", cli.input.display()))?;
    let format = match cli.format {
        Format::Auto => offline::detect(&text, &cli.input)?,
        f => f,
    };
    let layout = Layout::new(&photodiodes);
    let (rows, inputs) = match format {
        Format::Timings | Format::Auto => {
            let sweeps = offline::parse_timings(&text, &cli.input)?;
            let n = sweeps.len();
            (
                offline::solve_timings(&options, layout, &sweeps),
                format!("{n} sweeps"),
            )
        }
        Format::Angles => {
            let solves = offline::parse_angles(&text, &cli.input)?;
            let n = solves.len();
            (
                offline::solve_angles(&options, layout, &solves),
                format!("{n} angle sets"),
            )
        }
    };
    let mut w: Box<dyn Write> = if cli.out.as_os_str() == "-" {
        Box::new(std::io::BufWriter::new(std::io::stdout().lock()))
    } else {
        Box::new(std::io::BufWriter::new(
            std::fs::File::create(&cli.out)
                .with_context(|| format!("cannot create {}", cli.out.display()))?,
        ))
    };
    writeln!(w, "{}", offline::HEADER)?;
    let mut poses = 0;
    for r in &rows {
        if matches!(r, offline::Row::Pose(..)) {
            poses += 1;
        }
        writeln!(w, "{}", r.to_csv())?;
    }
    w.flush()
        .with_context(|| format!("cannot write {}", cli.out.display()))?;
    trackbus_support::errln!(
        "solved {poses} poses of {} solves from {inputs} ({} without a pose)",
        rows.len(),
        rows.len() - poses
    );
    Ok(())
}
