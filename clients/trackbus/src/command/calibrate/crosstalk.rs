//! `trackbus calibrate crosstalk`: seed 001's z-crosstalk calibration
//! (Maereg et al. 2017, eq. 4–7). A camera whose optical axis is not
//! exactly the tracking z axis sees a tracker moved straight along z drift
//! in x and y; the slopes `m_x`, `m_y` of that drift, fitted by least
//! squares, make the matrix of eq. 7 that the fusion service applies
//! (`x − m_x·z`, `y − m_y·z`).
//!
//! What is recorded: the LED centroids of the target's blob camera (the
//! paper's raw data), turned into positions by the target's own camera
//! model (`[targets.<t>.optical]`, scale or pinhole) with the tracker held
//! level (`cos θ = 1` in eq. 3), without any crosstalk correction. The fused
//! pose is not used: it is already corrected by the matrix in force,
//! registered to the display and filtered. So the slopes fitted are the
//! whole matrix and replace the old one (the paper's iteration, step 3, is
//! running the command again: the new slopes come out the same).

use std::io::{IsTerminal, Write as _};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ipc;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::PortFactory;
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_filters::opto::{
    CameraModel, Crosstalk, CrosstalkFit, LedPair, LineFit, OptoError, PinholeModel, ScaleModel,
    fit_crosstalk,
};
use trackbus_schema::{Blobs, Measurement, Name, RawHeader, RawSample, explain};
use trackbus_support::BusArgs;
use trackbus_support::lab::Lab;
use trackbus_support::lab::opto::{OpticalModel, OpticalOptions};

use super::labfile;

/// Seed 001's z-crosstalk calibration (eq. 4–7): record an opto-inertial
/// target while it is moved straight along z, fit the slopes of x and y
/// against z by least squares, and write them into the lab file's
/// [targets.<T>.optical.crosstalk] (mx, my), which the fusion service
/// applies as x − mx·z, y − my·z.
///
/// Hold the tracker level (LEDs parallel to the image) and move it slowly
/// up and down along the tracking z axis over the whole working height
/// while it records (the paper: a vertical rail or a plumb line). Positions
/// come from the target's blob camera centroids and its camera model
/// ([targets.<T>.optical]), uncorrected, so the slopes replace the old
/// ones. The fit quality is printed (R², RMS and largest residual, the z
/// range covered, the sample count) with a warning when the range is small
/// or the fit poor. Comments and layout of the lab file are kept; the file
/// is replaced atomically. Restart the fusion service (trackbus up) to
/// apply the new slopes.
///
/// Offline (--from): the samples of a CSV file instead of the live bus. A
/// first line names the columns, in any order, others ignored: u1,v1,u2,v2
/// (the two LED centroids, pixels; turned into positions by the target's
/// camera model) or else x,y,z (positions in metres from that model,
/// uncorrected); t (seconds) is optional. Empty lines and lines starting
/// with '#' are skipped. --save writes a recording in that format
/// (t,u1,v1,u2,v2,x,y,z).
///
/// Example: trackbus calibrate crosstalk --config lab.toml --target hand --duration 30s
#[derive(Debug, clap::Args)]
pub struct CrosstalkArgs {
    /// The lab file: the target's camera and model, and where the slopes
    /// are written
    #[arg(long, value_name = "LAB.TOML")]
    config: PathBuf,
    /// The opto-inertial target (one with a [targets.<T>.optical] table)
    #[arg(long, value_name = "NAME")]
    target: String,
    #[command(flatten)]
    bus: BusArgs,
    /// How long to record, e.g. 20s, 1m (Ctrl-C stops early and fits what
    /// was recorded)
    #[arg(long, default_value = "20s", value_parser = humantime::parse_duration)]
    duration: Duration,
    /// Fit the samples of this CSV file instead of recording
    #[arg(long, value_name = "SAMPLES.CSV")]
    from: Option<PathBuf>,
    /// Also write the samples used to this CSV file (for --from)
    #[arg(long, value_name = "SAMPLES.CSV")]
    save: Option<PathBuf>,
    /// Fit and report, but do not change the lab file
    #[arg(long)]
    dry_run: bool,
    /// Fewer usable samples than this is an error
    #[arg(long, value_name = "N", default_value_t = 30)]
    min_samples: usize,
    /// Warn when the z range covered is smaller than this, metres
    #[arg(long, value_name = "METRES", default_value_t = 0.10)]
    min_range: f64,
    /// Warn when the RMS residual of x or y is larger than this, metres
    #[arg(long, value_name = "METRES", default_value_t = 0.005)]
    max_rms: f64,
    /// Print the report as JSON on standard output
    #[arg(long)]
    json: bool,
}

/// One sample: the centroids (when known) and the position of the
/// target's camera model, uncorrected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Seconds (from the first sample when recorded live).
    pub t_s: f64,
    /// The two LED centroids, pixels.
    pub leds: Option<LedPair>,
    /// `[x_m, y_m, z_m]`, metres.
    pub position: [f64; 3],
}

/// The camera model of a target's `optical` table (as the fusion service
/// builds it).
pub fn camera_model(o: &OpticalOptions) -> CameraModel {
    match (o.model, o.pinhole) {
        (OpticalModel::Pinhole, Some(p)) => CameraModel::Pinhole(PinholeModel {
            focal: [p.fx, p.fy],
            principal: [p.cx, p.cy],
            led_spacing_m: o.led_spacing_m,
            camera_height_m: p.camera_height_m,
        }),
        // The lab check refuses pinhole without intrinsics.
        _ => CameraModel::Scale(ScaleModel {
            cx: o.scale.cx,
            cy: o.scale.cy,
            cz: o.scale.cz,
            principal: o.scale.principal,
            z_offset: o.scale.z_offset_m,
        }),
    }
}

/// Eq. 1–3 for a tracker held level (`cos θ = 1`): the LED baseline is
/// parallel to the image, so the image length alone gives the depth.
pub fn level_position(model: &CameraModel, leds: &LedPair) -> Result<[f64; 3], OptoError> {
    match model {
        CameraModel::Scale(m) => m.position(leds, 1.0),
        CameraModel::Pinhole(m) => m.position(leds, 1.0),
    }
}

/// One axis of the fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AxisReport {
    /// The slope written (`mx` or `my`), rounded as written.
    pub slope: f64,
    /// Half width of its 95 % interval (1.96 standard errors).
    pub slope_95: f64,
    /// Intercept, metres.
    pub intercept_m: f64,
    /// R² of the line (near 0 when there is little crosstalk: judge the
    /// fit by the residuals).
    pub r2: f64,
    /// RMS residual, metres.
    pub rms_m: f64,
    /// Largest residual, metres.
    pub max_m: f64,
    /// How far the axis drifts over the z range before the correction,
    /// metres (`|slope| · range`).
    pub drift_m: f64,
}

/// The fit and its quality.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The target.
    pub target: String,
    /// Where the samples came from.
    pub source: String,
    /// Samples fitted.
    pub samples: usize,
    /// Seconds between the first and the last sample.
    pub duration_s: f64,
    /// Lowest z, metres.
    pub z_min_m: f64,
    /// Highest z, metres.
    pub z_max_m: f64,
    /// `z_max − z_min`.
    pub z_range_m: f64,
    /// x against z.
    pub x: AxisReport,
    /// y against z.
    pub y: AxisReport,
    /// The slopes in the lab file before.
    pub previous: [f64; 2],
    /// What to look at before trusting the slopes.
    pub warnings: Vec<String>,
    /// The lab file written (`None`: --dry-run).
    pub written: Option<PathBuf>,
}

/// Thresholds of the warnings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Fewer samples is an error.
    pub min_samples: usize,
    /// A smaller z range is warned about, metres.
    pub min_range_m: f64,
    /// A larger RMS residual is warned about, metres.
    pub max_rms_m: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            min_samples: 30,
            min_range_m: 0.10,
            max_rms_m: 0.005,
        }
    }
}

/// Why no slopes came out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrateError {
    /// Nothing recorded.
    #[error("no samples{0}")]
    NoSamples(String),
    /// Too little recorded.
    #[error(
        "only {got} samples (at least {need} needed, --min-samples): record longer, with both LEDs in view"
    )]
    TooFew {
        /// Samples.
        got: usize,
        /// Needed.
        need: usize,
    },
    /// The line fit failed.
    #[error("cannot fit the slopes: {0}")]
    Fit(#[from] trackbus_filters::opto::FitError),
}

fn axis(l: &LineFit, slope: f64, n: usize, sxx: f64, range: f64) -> AxisReport {
    // Standard error of a least-squares slope: √(Σr²/(n−2) / Σ(z−z̄)²).
    let dof = n.saturating_sub(2).max(1) as f64;
    let ss_res = l.rms_residual.powi(2) * n as f64;
    AxisReport {
        slope,
        slope_95: 1.96 * (ss_res / dof / sxx).sqrt(),
        intercept_m: l.intercept,
        r2: l.r2,
        rms_m: l.rms_residual,
        max_m: l.max_residual,
        drift_m: slope.abs() * range,
    }
}

/// Fits the slopes of `samples` and judges the fit.
pub fn fit_report(
    target: &str,
    source: &str,
    samples: &[Sample],
    previous: Crosstalk,
    limits: &Limits,
) -> Result<(Report, CrosstalkFit), CalibrateError> {
    if samples.is_empty() {
        return Err(CalibrateError::NoSamples(String::new()));
    }
    if samples.len() < limits.min_samples.max(2) {
        return Err(CalibrateError::TooFew {
            got: samples.len(),
            need: limits.min_samples.max(2),
        });
    }
    let positions: Vec<[f64; 3]> = samples.iter().map(|s| s.position).collect();
    let fit = fit_crosstalk(&positions)?;
    let n = positions.len();
    let z_min = positions.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
    let z_max = positions
        .iter()
        .map(|p| p[2])
        .fold(f64::NEG_INFINITY, f64::max);
    let range = z_max - z_min;
    let z_mean = positions.iter().map(|p| p[2]).sum::<f64>() / n as f64;
    let sxx: f64 = positions.iter().map(|p| (p[2] - z_mean).powi(2)).sum();
    let mx = labfile::rounded(fit.crosstalk.mx);
    let my = labfile::rounded(fit.crosstalk.my);
    let x = axis(&fit.x, mx, n, sxx, range);
    let y = axis(&fit.y, my, n, sxx, range);
    let mut warnings = Vec::new();
    if range < limits.min_range_m {
        warnings.push(format!(
            "the tracker moved only {:.3} m along z (--min-range {:.3} m): the slopes are uncertain; move it over the whole working height",
            range, limits.min_range_m
        ));
    }
    for (name, a) in [("x", &x), ("y", &y)] {
        if a.rms_m > limits.max_rms_m {
            warnings.push(format!(
                "the {name} residual RMS is {:.1} mm (--max-rms {:.1} mm): the fit is poor; the tracker did not move straight along z, or it tilted on the way",
                a.rms_m * 1e3,
                limits.max_rms_m * 1e3
            ));
        }
        if a.max_m > 6.0 * a.rms_m && a.max_m > 0.002 {
            warnings.push(format!(
                "the largest {name} residual, {:.1} mm, is {:.0}× the RMS: a jump in the recording (a stray blob, a bump); record again",
                a.max_m * 1e3,
                a.max_m / a.rms_m.max(f64::MIN_POSITIVE)
            ));
        }
        if a.slope.abs() > 1.0 {
            warnings.push(format!(
                "m{name} = {:.3} is steeper than 45°: the tracker moved sideways, not along z",
                a.slope
            ));
        }
    }
    let duration_s = samples.last().map_or(0.0, |s| s.t_s) - samples[0].t_s;
    Ok((
        Report {
            target: target.to_owned(),
            source: source.to_owned(),
            samples: n,
            duration_s,
            z_min_m: z_min,
            z_max_m: z_max,
            z_range_m: range,
            x,
            y,
            previous: [previous.mx, previous.my],
            warnings,
            written: None,
        },
        fit,
    ))
}

/// Human-readable report.
pub fn render(r: &Report) -> String {
    let mut s = format!(
        "z-crosstalk of target {} from {}: {} samples over {:.1} s, z {:.3} .. {:.3} m (range {:.3} m)\n",
        r.target, r.source, r.samples, r.duration_s, r.z_min_m, r.z_max_m, r.z_range_m
    );
    s.push_str(
        "       slope         ±95%      R²      RMS       max       drift over the z range\n",
    );
    for (name, a) in [("x", &r.x), ("y", &r.y)] {
        s.push_str(&format!(
            "  m{name} = {:>10.6}  {:>9.6}  {:>6.4}  {:>6.2} mm  {:>6.2} mm  {:>7.2} mm (0 after)\n",
            a.slope,
            a.slope_95,
            a.r2,
            a.rms_m * 1e3,
            a.max_m * 1e3,
            a.drift_m * 1e3
        ));
    }
    s.push_str(&format!(
        "previous: mx = {}, my = {}\n",
        r.previous[0], r.previous[1]
    ));
    for w in &r.warnings {
        s.push_str(&format!("warning: {w}\n"));
    }
    s
}

fn column(names: &[&str], want: &str) -> Option<usize> {
    names.iter().position(|n| n.eq_ignore_ascii_case(want))
}

/// Reads samples from CSV text (see the command's help): centroid columns
/// u1,v1,u2,v2 through `model`, else positions x,y,z. A row the camera
/// model refuses (LEDs closer than a pixel) is skipped and counted.
pub fn read_csv(text: &str, model: &CameraModel) -> anyhow::Result<(Vec<Sample>, usize)> {
    let mut rows = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (header_line, header) = rows.next().context("the CSV file is empty")?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let t = column(&names, "t");
    let pixels: Option<Vec<usize>> = ["u1", "v1", "u2", "v2"]
        .iter()
        .map(|c| column(&names, c))
        .collect();
    let metres: Option<Vec<usize>> = ["x", "y", "z"].iter().map(|c| column(&names, c)).collect();
    if pixels.is_none() && metres.is_none() {
        anyhow::bail!(
            "line {header_line}: the first line must name the columns u1,v1,u2,v2 (pixels) or x,y,z (metres), got {header:?}"
        );
    }
    let mut out = Vec::new();
    let mut refused = 0;
    for (line, row) in rows {
        let fields: Vec<&str> = row.split(',').map(str::trim).collect();
        let num = |k: usize| -> anyhow::Result<f64> {
            let f = fields
                .get(k)
                .with_context(|| format!("line {line}: no column {}", names[k]))?;
            let v: f64 = f
                .parse()
                .with_context(|| format!("line {line}: {}: {f:?} is not a number", names[k]))?;
            anyhow::ensure!(v.is_finite(), "line {line}: {} is not finite", names[k]);
            Ok(v)
        };
        let t_s = match t {
            Some(k) => num(k)?,
            None => out.len() as f64,
        };
        if let Some(c) = &pixels {
            let leds = LedPair {
                p1: [num(c[0])?, num(c[1])?],
                p2: [num(c[2])?, num(c[3])?],
            };
            match level_position(model, &leds) {
                Ok(position) => out.push(Sample {
                    t_s,
                    leds: Some(leds),
                    position,
                }),
                Err(_) => refused += 1,
            }
        } else if let Some(c) = &metres {
            out.push(Sample {
                t_s,
                leds: None,
                position: [num(c[0])?, num(c[1])?, num(c[2])?],
            });
        }
    }
    Ok((out, refused))
}

/// The samples as CSV (`t,u1,v1,u2,v2,x,y,z`; empty centroids when not
/// known).
pub fn to_csv(samples: &[Sample]) -> String {
    let mut s = String::from("t,u1,v1,u2,v2,x,y,z\n");
    for x in samples {
        let leds = x.leds.map_or_else(
            || ",,,".to_owned(),
            |l| format!("{},{},{},{}", l.p1[0], l.p1[1], l.p2[0], l.p2[1]),
        );
        s.push_str(&format!(
            "{:.6},{leds},{},{},{}\n",
            x.t_s, x.position[0], x.position[1], x.position[2]
        ));
    }
    s
}

/// The two LEDs of a frame with exactly two finite blobs inside the image.
fn two_leds(b: &Blobs) -> Option<LedPair> {
    let used = b.used();
    if used.len() != 2 || usize::from(b.count) != 2 {
        return None;
    }
    let (w, h) = (f64::from(b.image_w_px), f64::from(b.image_h_px));
    let p = |k: usize| {
        let (u, v) = (f64::from(used[k].u_px), f64::from(used[k].v_px));
        let inside = u.is_finite()
            && v.is_finite()
            && (w == 0.0 || (0.0..=w).contains(&u))
            && (h == 0.0 || (0.0..=h).contains(&v));
        inside.then_some([u, v])
    };
    Some(LedPair {
        p1: p(0)?,
        p2: p(1)?,
    })
}

/// What the live recording saw besides the samples.
#[derive(Debug, Default)]
struct Seen {
    frames: u64,
    not_two: u64,
    refused: u64,
    other_devices: Vec<String>,
}

type RawSub = Subscriber<ipc::Service, RawSample, RawHeader>;

fn open_raw(bus: &Bus, deadline: Instant) -> anyhow::Result<RawSub> {
    let name = bus.name().raw_service()?;
    let service = loop {
        match bus
            .node()
            .service_builder(&name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .open()
        {
            Ok(s) => break s,
            Err(
                PublishSubscribeOpenError::DoesNotExist
                | PublishSubscribeOpenError::HangsInCreation,
            ) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Err(PublishSubscribeOpenError::DoesNotExist) => anyhow::bail!(
                "bus {} has no raw samples ({name} does not exist): start the lab first (trackbus up)",
                bus.name()
            ),
            Err(e) => anyhow::bail!("cannot open {name}: {}", explain::pubsub_open(e)),
        }
    };
    let depth = service.static_config().subscriber_max_buffer_size();
    service
        .subscriber_builder()
        .buffer_size(depth)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot read {name}: {e:?} (too many readers?)"))
}

struct Progress {
    bar: Option<indicatif::ProgressBar>,
    last_line: Instant,
}

impl Progress {
    fn new(duration: Duration, quiet: bool) -> Self {
        let bar = if std::io::stderr().is_terminal() && !quiet {
            let bar = indicatif::ProgressBar::new(1000);
            if let Ok(style) = indicatif::ProgressStyle::with_template(&format!(
                "recording {} [{{bar:30}}] {{percent}}% {{msg}} (Ctrl-C stops early)",
                humantime::format_duration(duration)
            )) {
                bar.set_style(style.progress_chars("=> "));
            }
            Some(bar)
        } else {
            trackbus_support::errln!(
                "recording for {}: move the tracker slowly up and down along z, held level",
                humantime::format_duration(duration)
            );
            None
        };
        Self {
            bar,
            last_line: Instant::now(),
        }
    }

    fn update(&mut self, done: f64, elapsed: Duration, samples: &[Sample]) {
        let (lo, hi) = samples
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, s| {
                (a.0.min(s.position[2]), a.1.max(s.position[2]))
            });
        let range = if samples.is_empty() { 0.0 } else { hi - lo };
        let msg = format!("{} samples, z range {:.3} m", samples.len(), range);
        match &self.bar {
            Some(b) => {
                b.set_position((done * 1000.0) as u64);
                b.set_message(msg);
            }
            None if self.last_line.elapsed() >= Duration::from_secs(2) => {
                self.last_line = Instant::now();
                trackbus_support::errln!("  {:.0} s: {msg}", elapsed.as_secs_f64());
            }
            None => {}
        }
    }

    fn finish(self) {
        if let Some(b) = self.bar {
            b.finish_and_clear();
        }
    }
}

fn record(
    bus: &Bus,
    camera: &Name,
    sensor: u16,
    model: &CameraModel,
    duration: Duration,
    quiet: bool,
) -> anyhow::Result<(Vec<Sample>, Seen)> {
    let shutdown = trackbus_support::Shutdown::install().ok();
    let sub = open_raw(bus, Instant::now() + Duration::from_secs(10))?;
    let mut progress = Progress::new(duration, quiet);
    let start = Instant::now();
    let mut samples = Vec::new();
    let mut seen = Seen::default();
    let mut t0: Option<u64> = None;
    while start.elapsed() < duration && !shutdown.as_ref().is_some_and(|s| s.requested()) {
        loop {
            let s = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) | Err(_) => break,
            };
            let h = *s.user_header();
            if h.device != *camera || s.payload().sensor != sensor {
                if h.device.is_valid() {
                    let d = h.device.as_str().to_owned();
                    if d != camera.as_str() && !seen.other_devices.contains(&d) {
                        seen.other_devices.push(d);
                    }
                }
                continue;
            }
            let Ok(Measurement::Blobs(b)) = s.payload().measurement() else {
                seen.not_two += 1;
                continue;
            };
            seen.frames += 1;
            let Some(leds) = two_leds(&b) else {
                seen.not_two += 1;
                continue;
            };
            let Ok(position) = level_position(model, &leds) else {
                seen.refused += 1;
                continue;
            };
            let t = *t0.get_or_insert(h.t_sample_nanos);
            samples.push(Sample {
                t_s: h.t_sample_nanos.saturating_sub(t) as f64 * 1e-9,
                leds: Some(leds),
                position,
            });
        }
        let el = start.elapsed();
        progress.update(
            (el.as_secs_f64() / duration.as_secs_f64().max(1e-9)).min(1.0),
            el,
            &samples,
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    progress.finish();
    if shutdown.as_ref().is_some_and(|s| s.requested()) {
        trackbus_support::errln!(
            "stopped after {:.1} s: fitting what was recorded",
            start.elapsed().as_secs_f64()
        );
    }
    Ok((samples, seen))
}

pub fn run(args: CrosstalkArgs) -> anyhow::Result<ExitCode> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let lab = Lab::parse(&text, Some(&args.config))
        .with_context(|| format!("cannot use {}", args.config.display()))?;
    let Some(target) = lab.targets.iter().find(|t| t.name.as_str() == args.target) else {
        let names: Vec<&str> = lab.targets.iter().map(|t| t.name.as_str()).collect();
        anyhow::bail!(
            "{} has no target {:?} (targets: {})",
            args.config.display(),
            args.target,
            if names.is_empty() {
                "none".to_owned()
            } else {
                names.join(", ")
            }
        );
    };
    let Some(optical) = &target.config.optical else {
        anyhow::bail!(
            "target {} is not an opto-inertial target: it has no [targets.{}.optical] table with a blob camera (docs/opto.md)",
            args.target,
            args.target
        );
    };
    let model = camera_model(optical);
    let previous = Crosstalk {
        mx: optical.crosstalk.mx,
        my: optical.crosstalk.my,
    };
    let limits = Limits {
        min_samples: args.min_samples,
        min_range_m: args.min_range,
        max_rms_m: args.max_rms,
    };
    let (samples, source, hint) = match &args.from {
        Some(path) => {
            let csv = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let (samples, refused) =
                read_csv(&csv, &model).with_context(|| format!("{}", path.display()))?;
            let hint = if refused > 0 {
                format!(
                    " ({refused} rows refused by the camera model: LEDs less than a pixel apart)"
                )
            } else {
                " in the file".to_owned()
            };
            (samples, path.display().to_string(), hint)
        }
        None => {
            let camera = Name::new(&optical.camera).context("invalid camera device name")?;
            let sensor = lab
                .device(&optical.camera)
                .map(|d| d.config.blob_options().sensor)
                .unwrap_or(0);
            let bus_name = args.bus.resolve(Some(&lab)).context("invalid bus name")?;
            let bus = Bus::open_as(bus_name.as_str(), "calibrate")
                .with_context(|| format!("cannot join bus {bus_name}"))?;
            let (samples, seen) = record(&bus, &camera, sensor, &model, args.duration, args.json)?;
            let hint = if seen.frames == 0 {
                format!(
                    ": no frames from camera {} on bus {bus_name} in {} (is trackbus-blob running? devices seen: {})",
                    optical.camera,
                    humantime::format_duration(args.duration),
                    if seen.other_devices.is_empty() {
                        "none".to_owned()
                    } else {
                        seen.other_devices.join(", ")
                    }
                )
            } else {
                format!(
                    ": {} frames from camera {}, {} without exactly two LEDs, {} refused by the camera model",
                    seen.frames, optical.camera, seen.not_two, seen.refused
                )
            };
            (
                samples,
                format!("camera {} on bus {bus_name}", optical.camera),
                hint,
            )
        }
    };
    if let Some(path) = &args.save {
        std::fs::write(path, to_csv(&samples))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let (mut report, _fit) = fit_report(&args.target, &source, &samples, previous, &limits)
        .map_err(|e| match e {
            CalibrateError::NoSamples(_) => anyhow::anyhow!("no samples{hint}"),
            e => anyhow::Error::new(e),
        })?;
    if !args.dry_run {
        let note = format!(
            "trackbus calibrate crosstalk: {} samples, z range {:.3} m, rms {:.2}/{:.2} mm",
            report.samples,
            report.z_range_m,
            report.x.rms_m * 1e3,
            report.y.rms_m * 1e3
        );
        let written = labfile::write_crosstalk(
            &args.config,
            &text,
            &args.target,
            report.x.slope,
            report.y.slope,
            &note,
        )?;
        report.written = Some(written);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let mut out = render(&report);
        match &report.written {
            Some(p) => out.push_str(&format!(
                "wrote mx = {}, my = {} into [targets.{}.optical.crosstalk] of {}; restart the fusion service (trackbus up) to apply them\n",
                report.x.slope,
                report.y.slope,
                args.target,
                p.display()
            )),
            None => out.push_str(&format!(
                "dry run: {} not changed\n",
                args.config.display()
            )),
        }
        let _ = std::io::stdout().write_all(out.as_bytes());
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on the lines `x = 0.01 + mx·z`, `y = −0.02 + my·z` over `z`,
    /// with uniform noise of ±`noise` (xorshift: deterministic).
    fn line_samples(mx: f64, my: f64, noise: f64, z: (f64, f64), n: usize) -> Vec<Sample> {
        let mut state = 0x9E37_79B9_7F4A_7C15_u64;
        let mut rng = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|i| {
                let zz = z.0 + (z.1 - z.0) * i as f64 / (n - 1) as f64;
                let mut e = || noise * (rng() * 2.0 - 1.0);
                Sample {
                    t_s: i as f64 / 60.0,
                    leds: None,
                    position: [0.01 + mx * zz + e(), -0.02 + my * zz + e(), zz],
                }
            })
            .collect()
    }

    #[test]
    fn known_slopes_are_fitted_with_their_quality() {
        let s = line_samples(0.05, -0.0875, 0.0005, (0.2, 0.5), 600);
        let (r, _) =
            fit_report("hand", "test", &s, Crosstalk::default(), &Limits::default()).unwrap();
        assert!((r.x.slope - 0.05).abs() < 0.001, "{r:?}");
        assert!((r.y.slope + 0.0875).abs() < 0.001, "{r:?}");
        // Uniform noise of ±0.5 mm: RMS 0.29 mm, worst about 0.5 mm (from the
        // fitted line, not the true one).
        assert!((r.x.rms_m - 0.000_289).abs() < 0.000_03, "{r:?}");
        assert!(r.x.max_m < 0.000_6, "{r:?}");
        assert!(r.y.r2 > 0.99, "{r:?}");
        assert!(r.x.slope_95 < 0.001 && r.x.slope_95 > 0.0, "{r:?}");
        assert!((r.z_range_m - 0.3).abs() < 1e-12);
        assert!((r.y.drift_m - r.y.slope.abs() * 0.3).abs() < 1e-12);
        assert_eq!(r.samples, 600);
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        let text = render(&r);
        assert!(text.contains("600 samples"), "{text}");
        assert!(text.contains("my =  -0.087"), "{text}");
    }

    #[test]
    fn a_small_range_a_poor_fit_and_a_jump_are_warned_about() {
        let s = line_samples(0.05, 0.0, 0.0005, (0.30, 0.34), 100);
        let (r, _) = fit_report("h", "t", &s, Crosstalk::default(), &Limits::default()).unwrap();
        assert!(
            r.warnings.iter().any(|w| w.contains("moved only 0.040 m")),
            "{:?}",
            r.warnings
        );
        let s = line_samples(0.05, 0.0, 0.02, (0.2, 0.5), 100);
        let (r, _) = fit_report("h", "t", &s, Crosstalk::default(), &Limits::default()).unwrap();
        assert!(
            r.warnings.iter().any(|w| w.contains("the fit is poor")),
            "{:?}",
            r.warnings
        );
        let mut s = line_samples(0.05, 0.0, 0.0002, (0.2, 0.5), 300);
        s[100].position[1] += 0.03;
        let (r, _) = fit_report("h", "t", &s, Crosstalk::default(), &Limits::default()).unwrap();
        assert!(
            r.warnings.iter().any(|w| w.contains("a jump")),
            "{:?}",
            r.warnings
        );
    }

    #[test]
    fn no_samples_too_few_and_no_motion_are_errors() {
        let l = Limits::default();
        assert!(matches!(
            fit_report("h", "t", &[], Crosstalk::default(), &l),
            Err(CalibrateError::NoSamples(_))
        ));
        let s = line_samples(0.0, 0.0, 0.0, (0.2, 0.5), 10);
        let e = fit_report("h", "t", &s, Crosstalk::default(), &l).unwrap_err();
        assert_eq!(e, CalibrateError::TooFew { got: 10, need: 30 });
        assert!(e.to_string().contains("only 10 samples"), "{e}");
        let s = line_samples(0.0, 0.0, 0.001, (0.3, 0.3), 50);
        let e = fit_report("h", "t", &s, Crosstalk::default(), &l).unwrap_err();
        assert!(e.to_string().contains("move the tracker further"), "{e}");
    }

    fn pinhole() -> CameraModel {
        CameraModel::Pinhole(PinholeModel {
            focal: [300.0, 300.0],
            principal: [160.0, 120.0],
            led_spacing_m: 0.06,
            camera_height_m: 1.0,
        })
    }

    #[test]
    fn csv_of_centroids_or_positions_reads_back() {
        // Centroids 30 px apart on the axis: depth f·L/d = 0.6 m, z 0.4 m.
        let csv =
            "# recorded\nv2,u2,t,u1,v1,extra\n120,175,0.0,145,120,9\n\n130,180,0.5,140,130,9\n";
        let (s, refused) = read_csv(csv, &pinhole()).unwrap();
        assert_eq!((s.len(), refused), (2, 0));
        assert!((s[0].position[2] - 0.4).abs() < 1e-9, "{s:?}");
        assert!(s[0].position[0].abs() < 1e-12);
        // 40 px apart: depth 0.45 m; 10 px off the axis: |y| = 10·0.45/300 (its sign is the model's convention).
        assert!(
            (s[1].position[1].abs() - 10.0 * 0.45 / 300.0).abs() < 1e-9,
            "{s:?}"
        );
        assert_eq!(s[1].t_s, 0.5);
        // Written and read again: the same positions (from the centroids).
        let (again, _) = read_csv(&to_csv(&s), &pinhole()).unwrap();
        for (a, b) in s.iter().zip(&again) {
            for k in 0..3 {
                assert!((a.position[k] - b.position[k]).abs() < 1e-9);
            }
        }
        // Positions only.
        let (s, _) = read_csv("x,y,z\n0.1,0.2,0.3\n", &pinhole()).unwrap();
        assert_eq!(s[0].position, [0.1, 0.2, 0.3]);
        // Coincident LEDs are refused by the model, counted.
        let (s, refused) = read_csv("u1,v1,u2,v2\n10,10,10,10\n", &pinhole()).unwrap();
        assert_eq!((s.len(), refused), (0, 1));
    }

    #[test]
    fn bad_csv_is_refused_with_its_line() {
        let e = read_csv("a,b\n1,2\n", &pinhole()).unwrap_err();
        assert!(format!("{e:#}").contains("line 1"), "{e:#}");
        let e = read_csv("x,y,z\n0.1,0.2,0.3\n0.1,oops,0.3\n", &pinhole()).unwrap_err();
        assert!(format!("{e:#}").contains("line 3: y"), "{e:#}");
        let e = read_csv("x,y,z\n0.1,0.2\n", &pinhole()).unwrap_err();
        assert!(format!("{e:#}").contains("line 2: no column z"), "{e:#}");
        let e = read_csv("x,y,z\nNaN,0.2,0.3\n", &pinhole()).unwrap_err();
        assert!(format!("{e:#}").contains("not finite"), "{e:#}");
        assert!(read_csv("", &pinhole()).is_err());
    }

    #[test]
    fn only_frames_of_two_finite_leds_in_the_image_count() {
        let mut b = Blobs {
            image_w_px: 320,
            image_h_px: 240,
            count: 2,
            reserved: 0,
            blobs: [trackbus_schema::Blob::default(); trackbus_schema::MAX_BLOBS],
        };
        b.blobs[0].u_px = 100.0;
        b.blobs[1].u_px = 130.0;
        assert!(two_leds(&b).is_some());
        b.blobs[1].v_px = f32::NAN;
        assert!(two_leds(&b).is_none());
        b.blobs[1].v_px = 500.0;
        assert!(two_leds(&b).is_none());
        b.blobs[1].v_px = 5.0;
        b.count = 3;
        assert!(two_leds(&b).is_none());
    }
}
