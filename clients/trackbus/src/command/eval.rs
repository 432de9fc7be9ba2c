//! `trackbus eval`: the papers' evaluations of a tracker on the live bus or
//! a recording — static and dynamic accuracy (seed 001 Table 1, seed 002
//! Table 1), tracking volume, update rate, per-stage latency. The figures
//! come from `trackbus_eval`; this file only gathers the data and prints.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_eval::Capture;
use trackbus_eval::align::AlignOptions;
use trackbus_eval::evaluate::{Reference, evaluate};
use trackbus_eval::hull::{Hull, convex_hull};
use trackbus_eval::latency::{STAGES, StageReport, stages_of};
use trackbus_eval::live::{LiveOptions, collect};
use trackbus_eval::plot;
use trackbus_eval::rate::{Rate, rate};
use trackbus_support::BusArgs;
use trackbus_support::lab::Lab;

use crate::stats::fmt_nanos;

/// Evaluate trackers as the papers do: static and dynamic accuracy
/// (trueness, precision, RMSE, jitter), tracking volume, update rate and
/// per-stage latency, from the live bus or a recording (--from).
///
/// Every subcommand prints tables (or JSON with --json) and, with --plot
/// DIR, writes its plots there as SVG and PNG. Live measurements show a
/// progress bar on a terminal; Ctrl-C stops early and reports what was
/// measured so far.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    Static(StaticArgs),
    Dynamic(DynamicArgs),
    Volume(VolumeArgs),
    Rate(RateArgs),
    Latency(LatencyArgs),
}

/// Where the data comes from and where results go.
#[derive(Debug, clap::Args)]
struct Source {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file: its bus, and the devices' configured rates for `rate`
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    /// Read a recording made by `trackbus record` instead of the live bus
    #[arg(long, value_name = "REC.MCAP")]
    from: Option<PathBuf>,
    /// Print JSON instead of tables
    #[arg(long)]
    json: bool,
    /// Write plots (SVG and PNG) into this directory
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
}

/// Static accuracy of a target held still (seed 001 eq. 10 and Table 1;
/// seed 002 Table 1, "Static").
///
/// Records the target for --duration (the paper: 10 minutes) and reports
/// per-axis position and orientation RMSE around the mean, before and after
/// the target's filter where the fusion service publishes its unfiltered
/// poses; with a reference (--truth, --at, --reference-target) also the
/// trueness (bias of the mean) and precision (spread).
#[derive(Debug, clap::Args)]
struct StaticArgs {
    #[command(flatten)]
    source: Source,
    /// The target held still
    #[arg(long, value_name = "NAME")]
    target: String,
    /// How long to record, e.g. 30s, 10m
    #[arg(long, default_value = "10m", value_parser = humantime::parse_duration)]
    duration: Duration,
    #[command(flatten)]
    reference: ReferenceArgs,
    /// Known true position of the target, display coordinates, metres: X,Y,Z
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_triple, allow_hyphen_values = true)]
    at: Option<[f64; 3]>,
    /// Known true orientation with --at, degrees: RX,RY,RZ (applied Rz·Ry·Rx)
    #[arg(long, value_name = "RX,RY,RZ", value_parser = parse_triple, allow_hyphen_values = true, requires = "at")]
    at_rotation_deg: Option<[f64; 3]>,
}

/// Dynamic accuracy of a moving target against a reference (seed 002
/// Table 1, "Dynamic").
///
/// The reference is interpolated at each pose's measurement time (linear in
/// position, slerp in orientation); reports trueness, precision, RMSE and
/// jitter, before and after the filter where both are published.
#[derive(Debug, clap::Args)]
struct DynamicArgs {
    #[command(flatten)]
    source: Source,
    /// The moving target
    #[arg(long, value_name = "NAME")]
    target: String,
    /// How long to record
    #[arg(long, default_value = "30s", value_parser = humantime::parse_duration)]
    duration: Duration,
    #[command(flatten)]
    reference: ReferenceArgs,
}

#[derive(Debug, clap::Args)]
struct ReferenceArgs {
    /// Compare with the ground truth of the device sensor feeding the target
    /// (published by simulated devices)
    #[arg(long, conflicts_with = "reference_target")]
    truth: bool,
    /// Compare with another target: a second tracking system's sensor joined
    /// rigidly to this one
    #[arg(long, value_name = "NAME")]
    reference_target: Option<String>,
    /// With --reference-target: first solve the hand-eye calibration
    /// A·X = Z·B between the two (seed 002 eq. 20–21) on the recorded poses
    /// (they must turn about two different axes); without it both targets
    /// are taken to be registered to the display and at the same point
    #[arg(long, requires = "reference_target")]
    hand_eye: bool,
    /// Reference clock minus target clock, e.g. 30ms or -5ms
    #[arg(long, value_name = "DURATION", default_value = "0s", value_parser = parse_signed_duration, allow_hyphen_values = true)]
    time_offset: i64,
    /// Do not interpolate the reference across a gap longer than this
    #[arg(long, value_name = "DURATION", default_value = "50ms", value_parser = humantime::parse_duration)]
    max_gap: Duration,
}

/// Tracking volume: the convex hull of each target's trajectory (seed 002
/// section 7.6), with its projections plotted.
#[derive(Debug, clap::Args)]
struct VolumeArgs {
    #[command(flatten)]
    source: Source,
    /// Only these targets (repeatable) [default: every target]
    #[arg(long = "target", value_name = "NAME")]
    targets: Vec<String>,
    /// How long to record
    #[arg(long, default_value = "60s", value_parser = humantime::parse_duration)]
    duration: Duration,
}

/// Measured update rate and its jitter per device sensor (raw samples) and
/// per target (poses), from the measurement times.
#[derive(Debug, clap::Args)]
struct RateArgs {
    #[command(flatten)]
    source: Source,
    /// How long to measure
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration)]
    duration: Duration,
}

/// Per-stage latency from the poses' stamps (the stages of `trackbus
/// latency`), live or over a recording, with histograms.
#[derive(Debug, clap::Args)]
struct LatencyArgs {
    #[command(flatten)]
    source: Source,
    /// Only these targets (repeatable) [default: every target]
    #[arg(long = "target", value_name = "NAME")]
    targets: Vec<String>,
    /// How long to measure
    #[arg(long, default_value = "10s", value_parser = humantime::parse_duration)]
    duration: Duration,
}

fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{s:?} is not three numbers X,Y,Z"))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|x| x.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("{s:?} is not three finite numbers X,Y,Z")),
    }
}

fn parse_signed_duration(s: &str) -> Result<i64, String> {
    let (sign, rest) = match s.trim().strip_prefix('-') {
        Some(r) => (-1, r),
        None => (1, s.trim().trim_start_matches('+')),
    };
    let d = humantime::parse_duration(rest).map_err(|e| format!("{s:?}: {e}"))?;
    i64::try_from(d.as_nanos())
        .map(|n| sign * n)
        .map_err(|_| format!("{s:?} is too long"))
}

/// What to read from the live bus.
struct Want {
    targets: Vec<String>,
    truth: bool,
    unfiltered: bool,
    raw: bool,
    duration: Duration,
}

/// The data: a recording, or the live bus for `want.duration`.
fn gather(source: &Source, want: Want) -> anyhow::Result<(Capture, Option<Lab>)> {
    let lab = match &source.config {
        Some(p) => Some(Lab::load(p).with_context(|| format!("cannot use {}", p.display()))?),
        None => None,
    };
    if let Some(path) = &source.from {
        let (capture, recorded_lab) = read_recording(path, &want.targets)?;
        return Ok((capture, lab.or(recorded_lab)));
    }
    let bus_name = source
        .bus
        .resolve(lab.as_ref())
        .context("invalid bus name")?;
    let bus = Bus::open_as(bus_name.as_str(), "eval")
        .with_context(|| format!("cannot join bus {bus_name}"))?;
    let shutdown = trackbus_support::Shutdown::install().ok();
    let bar = progress_bar(want.duration, source.json);
    let options = LiveOptions {
        targets: want.targets,
        unfiltered: want.unfiltered,
        truth: want.truth,
        raw: want.raw,
        duration: want.duration,
    };
    let capture = collect(
        &bus,
        &options,
        |f| {
            if let Some(b) = &bar {
                b.set_position((f * 1000.0) as u64);
            }
        },
        || shutdown.as_ref().is_some_and(|s| s.requested()),
    )
    .with_context(|| format!("cannot measure on bus {bus_name}"))?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if shutdown.as_ref().is_some_and(|s| s.requested()) {
        trackbus_support::errln!(
            "stopped after {:.1} s: reporting what was measured",
            capture.duration_s
        );
    }
    Ok((capture, lab))
}

/// The capture of a recording, and the lab recorded in it: the one place
/// that reads recordings.
fn read_recording(path: &Path, targets: &[String]) -> anyhow::Result<(Capture, Option<Lab>)> {
    let rec = trackbus_record::Recording::load(path)
        .with_context(|| format!("cannot read the recording {}", path.display()))?;
    let lab = rec
        .lab_toml
        .as_deref()
        .and_then(|text| Lab::parse(text, None).ok());
    Ok((
        trackbus_eval::recorded::capture_of(&rec, targets, &path.display().to_string()),
        lab,
    ))
}

fn progress_bar(duration: Duration, json: bool) -> Option<indicatif::ProgressBar> {
    if !std::io::stderr().is_terminal() {
        if !json {
            trackbus_support::errln!("measuring for {}...", humantime::format_duration(duration));
        }
        return None;
    }
    let bar = indicatif::ProgressBar::new(1000);
    if let Ok(style) = indicatif::ProgressStyle::with_template(&format!(
        "measuring {} [{{bar:40}}] {{percent}}% (eta {{eta}}, Ctrl-C stops early)",
        humantime::format_duration(duration)
    )) {
        bar.set_style(style.progress_chars("=> "));
    }
    Some(bar)
}

fn print_json(v: &impl Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

fn plotted(source: &Source, files: Vec<PathBuf>) {
    if !source.json {
        for f in files {
            trackbus_support::errln!("wrote {}", f.display());
        }
    }
}

fn stem(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        What::Static(a) => run_accuracy(
            "static",
            &a.source,
            &a.target,
            a.duration,
            &a.reference,
            a.at.map(|p| (p, a.at_rotation_deg.unwrap_or([0.0; 3]))),
        ),
        What::Dynamic(a) => {
            if !a.reference.truth && a.reference.reference_target.is_none() {
                anyhow::bail!(
                    "eval dynamic needs a reference: --truth (a simulated device's ground truth) or --reference-target NAME"
                );
            }
            run_accuracy(
                "dynamic",
                &a.source,
                &a.target,
                a.duration,
                &a.reference,
                None,
            )
        }
        What::Volume(a) => run_volume(a),
        What::Rate(a) => run_rate(a),
        What::Latency(a) => run_latency(a),
    }
}

fn run_accuracy(
    test: &'static str,
    source: &Source,
    target: &str,
    duration: Duration,
    r: &ReferenceArgs,
    at: Option<([f64; 3], [f64; 3])>,
) -> anyhow::Result<ExitCode> {
    let reference = if let Some((p, d)) = at {
        Reference::Fixed {
            pos_m: Vector3::from(p),
            rot: UnitQuaternion::from_euler_angles(
                d[0].to_radians(),
                d[1].to_radians(),
                d[2].to_radians(),
            ),
        }
    } else if r.truth {
        Reference::Truth
    } else if let Some(name) = &r.reference_target {
        Reference::Target {
            name: name.clone(),
            hand_eye: r.hand_eye,
        }
    } else {
        Reference::None
    };
    let mut targets = vec![target.to_owned()];
    if let Some(t) = &r.reference_target {
        targets.push(t.clone());
    }
    let (capture, _) = gather(
        source,
        Want {
            targets,
            truth: r.truth,
            unfiltered: true,
            raw: false,
            duration,
        },
    )?;
    let align = AlignOptions {
        offset_nanos: r.time_offset,
        max_gap_nanos: u64::try_from(r.max_gap.as_nanos()).unwrap_or(u64::MAX),
    };
    let (report, errors) = evaluate(test, &capture, target, &reference, &align)?;
    if source.json {
        print_json(&report)?;
    } else {
        print!("{}", report.to_table());
    }
    if let Some(dir) = &source.plot {
        for e in &errors {
            let (errs, what) = if e.against_reference.is_empty() {
                (&e.about_mean, "deviation from the mean")
            } else {
                (&e.against_reference, "error against the reference")
            };
            let name = format!("{test}-{}-{}", stem(target), e.label);
            let title = format!("{test}: {target} ({}), {what}", e.label);
            plotted(
                source,
                plot::write(
                    &plot::ErrorOverTime {
                        title: title.clone(),
                        errors: errs,
                    },
                    dir,
                    &format!("{name}-error-time"),
                )?,
            );
            plotted(
                source,
                plot::write(
                    &plot::ErrorHistograms {
                        title,
                        errors: errs,
                    },
                    dir,
                    &format!("{name}-error-histogram"),
                )?,
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Serialize)]
struct VolumeRow {
    target: String,
    #[serde(flatten)]
    hull: Option<Hull>,
    error: Option<String>,
}

fn run_volume(a: VolumeArgs) -> anyhow::Result<ExitCode> {
    let (capture, _) = gather(
        &a.source,
        Want {
            targets: a.targets.clone(),
            truth: false,
            unfiltered: false,
            raw: false,
            duration: a.duration,
        },
    )?;
    let mut rows = Vec::new();
    for (target, series) in &capture.poses {
        let points = series.positions();
        let hull = convex_hull(&points);
        if let (Some(dir), Ok(h)) = (&a.source.plot, &hull) {
            plotted(
                &a.source,
                plot::write(
                    &plot::Trajectory {
                        title: format!(
                            "{target}: {} positions, convex hull {:.4} m³",
                            points.len(),
                            h.volume_m3
                        ),
                        points: &points,
                        hull: Some(h),
                    },
                    dir,
                    &format!("volume-{}", stem(target)),
                )?,
            );
        }
        rows.push(VolumeRow {
            target: target.clone(),
            error: hull.as_ref().err().map(|e| e.to_string()),
            hull: hull.ok(),
        });
    }
    if rows.is_empty() {
        anyhow::bail!("no target had poses in {}", capture.origin);
    }
    if a.source.json {
        return print_json(&rows).map(|()| ExitCode::SUCCESS);
    }
    println!(
        "tracking volume: convex hull of each trajectory (seed 002 section 7.6), {}",
        capture.origin
    );
    println!(
        "  {:<16} {:>8} {:>12} {:>10} {:>8}   {:<26}",
        "target", "points", "volume [m³]", "area [m²]", "corners", "bounding box x × y × z [m]"
    );
    for r in &rows {
        match &r.hull {
            Some(h) => println!(
                "  {:<16} {:>8} {:>12} {:>10.4} {:>8}   {:.3} × {:.3} × {:.3}",
                r.target,
                h.points,
                if h.volume_m3 >= 0.01 {
                    format!("{:.4}", h.volume_m3)
                } else {
                    format!("{:.3e}", h.volume_m3)
                },
                h.area_m2,
                h.corners,
                h.max_m[0] - h.min_m[0],
                h.max_m[1] - h.min_m[1],
                h.max_m[2] - h.min_m[2]
            ),
            None => println!(
                "  {:<16} {}",
                r.target,
                r.error.as_deref().unwrap_or("no volume")
            ),
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Serialize)]
struct RateRow {
    stream: String,
    kind: &'static str,
    configured_hz: Option<f64>,
    #[serde(flatten)]
    rate: Option<Rate>,
}

fn run_rate(a: RateArgs) -> anyhow::Result<ExitCode> {
    let (capture, lab) = gather(
        &a.source,
        Want {
            targets: Vec::new(),
            truth: false,
            unfiltered: false,
            raw: true,
            duration: a.duration,
        },
    )?;
    let configured = |device: &str| {
        lab.as_ref()
            .and_then(|l| l.device(device))
            .and_then(|d| d.config.rate_hz)
    };
    let mut rows = Vec::new();
    for (key, stamps) in &capture.raw {
        let device = key.split(':').next().unwrap_or(key);
        rows.push(RateRow {
            stream: format!("device {key}"),
            kind: "raw samples",
            configured_hz: configured(device),
            rate: rate(stamps),
        });
    }
    for (target, series) in &capture.poses {
        let device = capture
            .sources
            .get(target)
            .and_then(|k| k.split(':').next());
        rows.push(RateRow {
            stream: format!("target {target}"),
            kind: "poses",
            configured_hz: device.and_then(configured),
            rate: rate(&series.times()),
        });
    }
    if rows.is_empty() {
        anyhow::bail!("nothing arrived in {}", capture.origin);
    }
    if a.source.json {
        return print_json(&rows).map(|()| ExitCode::SUCCESS);
    }
    println!(
        "update rate from measurement times (seed 002 section 7.5), {}",
        capture.origin
    );
    println!(
        "  {:<24} {:>7} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>5}",
        "stream",
        "n",
        "rate [Hz]",
        "config.",
        "mean [ms]",
        "jitter",
        "p99 [ms]",
        "max [ms]",
        "gaps"
    );
    for r in &rows {
        let conf = r
            .configured_hz
            .map_or_else(|| "—".to_owned(), |c| format!("{c:.1}"));
        match &r.rate {
            Some(x) => println!(
                "  {:<24} {:>7} {:>10.2} {:>10} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>5}",
                r.stream,
                x.n,
                x.rate_hz,
                conf,
                x.mean_interval_ms,
                x.jitter_ms,
                x.p99_interval_ms,
                x.max_interval_ms,
                x.gaps
            ),
            None => println!("  {:<24} too few samples", r.stream),
        }
    }
    println!(
        "  (jitter: standard deviation of the intervals, ms; gaps: intervals over 1.5 × the median)"
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Serialize)]
struct LatencyRow {
    target: String,
    poses: usize,
    stages: Vec<StageReport>,
}

fn run_latency(a: LatencyArgs) -> anyhow::Result<ExitCode> {
    let (capture, _) = gather(
        &a.source,
        Want {
            targets: a.targets.clone(),
            truth: false,
            unfiltered: false,
            raw: false,
            duration: a.duration,
        },
    )?;
    let mut rows = Vec::new();
    let mut values = BTreeMap::new();
    for (target, series) in &capture.poses {
        let v = stages_of(series);
        rows.push(LatencyRow {
            target: target.clone(),
            poses: v.reports[0].p.n,
            stages: v.reports.clone(),
        });
        values.insert(target.clone(), v);
    }
    if rows.iter().all(|r| r.poses == 0) {
        anyhow::bail!(
            "no pose with every stamp in {}: are the drivers streaming?",
            capture.origin
        );
    }
    if let Some(dir) = &a.source.plot {
        for (target, v) in &values {
            if v.micros[0].is_empty() {
                continue;
            }
            plotted(
                &a.source,
                plot::write(
                    &plot::LatencyHistograms {
                        title: format!("{target}: latency per stage ({})", capture.origin),
                        stages: &STAGES,
                        micros: &v.micros,
                    },
                    dir,
                    &format!("latency-{}", stem(target)),
                )?,
            );
        }
    }
    if a.source.json {
        return print_json(&rows).map(|()| ExitCode::SUCCESS);
    }
    println!(
        "latency per stage from the poses' stamps, {}",
        capture.origin
    );
    for r in &rows {
        println!("\ntarget {}  ({} poses)", r.target, r.poses);
        if r.poses == 0 {
            println!("  no pose with every stamp");
            continue;
        }
        println!(
            "  {:<24} {:>10} {:>10} {:>10} {:>10} {:>10}",
            "stage", "p50", "p90", "p99", "p99.9", "max"
        );
        for s in &r.stages {
            let p = &s.p;
            println!(
                "  {:<24} {:>10} {:>10} {:>10} {:>10} {:>10}",
                s.stage,
                fmt_nanos(p.p50),
                fmt_nanos(p.p90),
                fmt_nanos(p.p99),
                fmt_nanos(p.p999),
                fmt_nanos(p.max)
            );
        }
    }
    if a.source.from.is_some() {
        println!("\n(\"client\" is the recorder: when it took the pose off the bus)");
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arguments_parse() {
        assert_eq!(parse_triple("0.1,-0.2, 3").unwrap(), [0.1, -0.2, 3.0]);
        assert!(parse_triple("1,2").is_err());
        assert!(parse_triple("1,2,nan").is_err());
        assert_eq!(parse_signed_duration("-30ms").unwrap(), -30_000_000);
        assert_eq!(parse_signed_duration("2s").unwrap(), 2_000_000_000);
        assert!(parse_signed_duration("soon").is_err());
        assert_eq!(stem("a/b c"), "a_b_c");
    }
}
