//! `trackbus latency`: per-stage latency of every pose, and the age of the
//! latest pose as a renderer sees it, with a budget check.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_schema::PoseState;
use trackbus_support::BusArgs;

use crate::stats::{Dist, Percentiles, fmt_nanos, parse_duration};

/// Measure per-stage latency on a running bus and check it against a budget.
///
/// For every pose: each stage from the physical sample to this process
/// reading it (device → driver read → publish → fusion in → fusion out →
/// client read); and, reading the latest pose once per frame as a renderer
/// does, how old the pose it gets is.
///
/// Renderers that report their frames (photon feedback: the C, C#, Python
/// and Rust clients' frame reporters) add sample → read → photons per
/// renderer and target.
///
/// With --budget, exits with code 3 when the longest chain it can see goes
/// over it at p99, so a lab can put it in its own checks: sample → photons
/// where a renderer reports its frames, otherwise the age of the pose a
/// renderer-style reader gets; the output says which was checked. A target
/// with no fresh pose fails the check.
#[derive(Debug, clap::Args)]
pub struct LatencyArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file whose `[lab] bus` is the default bus (like `trackbus up LAB.TOML`)
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<std::path::PathBuf>,
    /// Only these targets (repeatable) [default: every target]
    #[arg(long = "target", value_name = "NAME")]
    targets: Vec<String>,
    /// How long to measure
    #[arg(long, default_value = "10s", value_parser = parse_duration)]
    duration: Duration,
    /// Fail (exit code 3) when the p99 of the longest chain seen exceeds this, e.g. 40ms
    #[arg(long, value_parser = parse_duration)]
    budget: Option<Duration>,
    /// Frame rate of the renderer-style reader, Hz
    #[arg(long, default_value_t = 90.0)]
    frame_hz: f64,
    /// Print JSON instead of a table
    #[arg(long)]
    json: bool,
}

// The stages and how they are computed from a pose's stamps are shared
// with `trackbus eval latency` (which reads them from recordings too).
use trackbus_eval::latency::{STAGES, stage_nanos};

#[derive(Debug, Default)]
struct TargetSamples {
    stages: [Dist; 6],
    transit: Dist,
    /// Bridged poses: origin bridge out → this host's bridge in.
    hop: Dist,
    renderer_age: Dist,
}

#[derive(Debug, Serialize)]
struct StageJson {
    stage: &'static str,
    #[serde(flatten)]
    p: Percentiles,
}

#[derive(Debug, Serialize)]
struct TargetJson {
    target: String,
    poses: usize,
    stages: Vec<StageJson>,
    serial_transit_p50_ns: u64,
    /// Poses that came over the network: the bridge hop (origin bridge out
    /// → this host's bridge in), part of "fusion out → client".
    #[serde(skip_serializing_if = "Option::is_none")]
    network_hop: Option<Percentiles>,
    /// Sample → client (e2e) as a text histogram, for the table.
    #[serde(skip)]
    histogram: Vec<String>,
    renderer_age: Percentiles,
    /// Which chain the budget was checked on, and its p99.
    checked: String,
    checked_p99_ns: u64,
}

/// Frames one renderer reported for one target.
#[derive(Debug, Default)]
struct FrameSamples {
    sample_to_read: Dist,
    read_to_photon: Dist,
    sample_to_photon: Dist,
    measured: usize,
    predicted: usize,
}

#[derive(Debug, Serialize)]
struct RendererJson {
    renderer: String,
    target: String,
    frames: usize,
    /// Frames whose photon time was measured rather than expected.
    photon_measured: usize,
    /// Frames drawn with a predicted pose.
    predicted: usize,
    sample_to_read: Percentiles,
    read_to_photon: Percentiles,
    sample_to_photon: Percentiles,
}

#[derive(Debug, Serialize)]
struct Report {
    bus: String,
    duration_s: f64,
    budget_ns: Option<u64>,
    over_budget: Vec<String>,
    targets: Vec<TargetJson>,
    renderers: Vec<RendererJson>,
}

pub fn run(args: LatencyArgs) -> anyhow::Result<ExitCode> {
    let lab = match &args.config {
        Some(p) => Some(trackbus_support::lab::Lab::load(p)?),
        None => None,
    };
    let bus_name = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let bus = Bus::open_as(bus_name.as_str(), "latency")?;
    let mut stream = bus
        .pose_stream()
        .with_context(|| format!("cannot read poses on bus {bus_name}"))?;
    let wanted = if args.targets.is_empty() {
        bus.targets()
    } else {
        args.targets.clone()
    };
    if wanted.is_empty() {
        anyhow::bail!("no target is published on bus {bus_name}; is `trackbus up` running?");
    }
    let samples: Arc<Mutex<BTreeMap<String, TargetSamples>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));

    // The renderer-style reader: its own thread, its own ports.
    let renderer = {
        let (samples, stop, bus_name, wanted) = (
            samples.clone(),
            stop.clone(),
            bus_name.to_string(),
            wanted.clone(),
        );
        let period = Duration::from_secs_f64(1.0 / args.frame_hz.clamp(1.0, 10_000.0));
        std::thread::spawn(move || -> anyhow::Result<()> {
            let bus = Bus::open_as(&bus_name, "latency-renderer")?;
            let mut readers = Vec::new();
            for t in &wanted {
                readers.push((t.clone(), bus.target(t)?));
            }
            let mut next = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                for (name, r) in &mut readers {
                    if let Some(p) = r.latest()
                        && p.state() == PoseState::Ok
                        && let Ok(mut m) = samples.lock()
                    {
                        m.entry(name.clone())
                            .or_default()
                            .renderer_age
                            .push(p.age().as_nanos() as u64);
                    }
                }
                next += period;
                std::thread::sleep(next.saturating_duration_since(Instant::now()));
            }
            Ok(())
        })
    };

    if !args.json {
        trackbus_support::errln!(
            "measuring {} on bus {bus_name} for {:?}...",
            wanted.join(", "),
            args.duration
        );
    }
    let end = Instant::now() + args.duration;
    let mut frame_readers = BTreeMap::new();
    let mut frames: BTreeMap<(String, String), FrameSamples> = BTreeMap::new();
    let mut next_scan = Instant::now();
    while Instant::now() < end {
        if Instant::now() >= next_scan {
            next_scan = Instant::now() + Duration::from_millis(500);
            for r in bus.frame_renderers() {
                if !frame_readers.contains_key(&r)
                    && let Ok(reader) = bus.frame_reader(&r)
                {
                    frame_readers.insert(r, reader);
                }
            }
        }
        for (renderer, reader) in &mut frame_readers {
            while let Some(f) = reader.try_next() {
                let target = f.target.as_str();
                if !wanted.iter().any(|w| w == target) {
                    continue;
                }
                let e = frames
                    .entry((renderer.clone(), target.to_owned()))
                    .or_default();
                e.sample_to_read
                    .push(f.t_read_nanos.saturating_sub(f.t_sample_nanos));
                e.read_to_photon
                    .push(f.t_photon_nanos.saturating_sub(f.t_read_nanos));
                e.sample_to_photon.push(f.motion_to_photon_nanos());
                e.measured += usize::from(f.photon_measured());
                e.predicted += usize::from(f.predicted_horizon_nanos != 0);
            }
        }
        let Some(first) = stream.next(Duration::from_millis(50))? else {
            continue;
        };
        let Ok(mut m) = samples.lock() else { break };
        let mut r = Some(first);
        while let Some(p) = r {
            let name = p.pose.target.as_str();
            if p.pose.state() == PoseState::Ok && wanted.iter().any(|w| w == name) {
                let h = &p.header;
                let e = m.entry(name.to_owned()).or_default();
                for (k, x) in stage_nanos(h, p.t_read_nanos).into_iter().enumerate() {
                    e.stages[k].push(x);
                }
                e.transit.push(h.transit_nanos);
                if let Some(hop) = h.hop_nanos() {
                    e.hop.push(hop);
                }
            }
            r = stream.try_next();
        }
    }
    stop.store(true, Ordering::Relaxed);
    match renderer.join() {
        Ok(Err(e)) => return Err(e.context("the renderer-style reader failed")),
        Err(_) => anyhow::bail!("the renderer-style reader panicked"),
        Ok(Ok(())) => {}
    }

    let mut map = samples.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
    let mut report = Report {
        bus: bus_name.to_string(),
        duration_s: args.duration.as_secs_f64(),
        budget_ns: args.budget.map(|b| b.as_nanos() as u64),
        over_budget: Vec::new(),
        targets: Vec::new(),
        renderers: frames
            .iter_mut()
            .map(|((renderer, target), f)| RendererJson {
                renderer: renderer.clone(),
                target: target.clone(),
                frames: usize::try_from(f.sample_to_photon.len()).unwrap_or(usize::MAX),
                photon_measured: f.measured,
                predicted: f.predicted,
                sample_to_read: f.sample_to_read.percentiles(),
                read_to_photon: f.read_to_photon.percentiles(),
                sample_to_photon: f.sample_to_photon.percentiles(),
            })
            .collect(),
    };
    for name in &wanted {
        let Some(s) = map.get_mut(name) else {
            if report.budget_ns.is_some() {
                report.over_budget.push(name.clone());
            }
            report.targets.push(TargetJson {
                target: name.clone(),
                poses: 0,
                stages: Vec::new(),
                serial_transit_p50_ns: 0,
                network_hop: None,
                histogram: Vec::new(),
                renderer_age: Percentiles::default(),
                checked: "no fresh pose".into(),
                checked_p99_ns: 0,
            });
            continue;
        };
        let stages: Vec<StageJson> = STAGES
            .iter()
            .zip(s.stages.iter_mut())
            .map(|(stage, v)| StageJson {
                stage,
                p: v.percentiles(),
            })
            .collect();
        let e2e = stages[5].p;
        let renderer_age = s.renderer_age.percentiles();
        // The longest chain seen: sample → photons of the slowest renderer
        // that reports frames of this target; else the age of the pose a
        // renderer-style reader got.
        let photon = report
            .renderers
            .iter()
            .filter(|r| r.target == *name && r.frames > 0)
            .max_by_key(|r| r.sample_to_photon.p99);
        let (checked, checked_p99, seen) = match photon {
            Some(r) => (
                format!("sample → photon ({})", r.renderer),
                r.sample_to_photon.p99,
                r.frames,
            ),
            None => (
                "renderer-style pose age at read".to_owned(),
                renderer_age.p99,
                renderer_age.n,
            ),
        };
        if let Some(b) = report.budget_ns
            && (e2e.n == 0 || seen == 0 || checked_p99 > b)
        {
            report.over_budget.push(name.clone());
        }
        report.targets.push(TargetJson {
            target: name.clone(),
            poses: e2e.n,
            serial_transit_p50_ns: s.transit.percentiles().p50,
            network_hop: (!s.hop.is_empty()).then(|| s.hop.percentiles()),
            histogram: s.stages[5].bars(10, 40),
            renderer_age,
            stages,
            checked,
            checked_p99_ns: checked_p99,
        });
    }
    drop(map);

    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    if report.targets.iter().all(|t| t.poses == 0) {
        anyhow::bail!(
            "no fresh pose arrived in {:?}: are the drivers streaming?",
            args.duration
        );
    }
    if !report.over_budget.is_empty() {
        let why: Vec<String> = report
            .targets
            .iter()
            .filter(|t| report.over_budget.contains(&t.target))
            .map(|t| {
                format!(
                    "{} ({}: p99 {})",
                    t.target,
                    t.checked,
                    fmt_nanos(t.checked_p99_ns)
                )
            })
            .collect();
        trackbus_support::errln!(
            "over budget {}: {}",
            fmt_nanos(report.budget_ns.unwrap_or(0)),
            why.join(", ")
        );
        return Ok(ExitCode::from(3));
    }
    Ok(ExitCode::SUCCESS)
}

fn print_table(r: &Report) {
    for t in &r.targets {
        println!("\ntarget {}  ({} poses)", t.target, t.poses);
        if t.poses == 0 {
            println!("  no fresh pose arrived");
            continue;
        }
        println!(
            "  {:<24} {:>10} {:>10} {:>10} {:>10} {:>10}",
            "stage", "p50", "p90", "p99", "p99.9", "max"
        );
        let row = |name: &str, p: &Percentiles| {
            println!(
                "  {:<24} {:>10} {:>10} {:>10} {:>10} {:>10}",
                name,
                fmt_nanos(p.p50),
                fmt_nanos(p.p90),
                fmt_nanos(p.p99),
                fmt_nanos(p.p999),
                fmt_nanos(p.max)
            );
        };
        for s in &t.stages {
            row(s.stage, &s.p);
        }
        row("renderer sees age", &t.renderer_age);
        if !t.histogram.is_empty() {
            println!("  sample → client (e2e), poses:");
            for l in &t.histogram {
                println!("    {l}");
            }
        }
        for f in r.renderers.iter().filter(|f| f.target == t.target) {
            let how = if f.photon_measured == f.frames {
                "measured"
            } else if f.photon_measured == 0 {
                "expected"
            } else {
                "partly measured"
            };
            println!(
                "  renderer {} ({} frames, photon times {how}{}):",
                f.renderer,
                f.frames,
                if f.predicted > 0 {
                    format!(", {} predicted", f.predicted)
                } else {
                    String::new()
                }
            );
            row("  sample → read", &f.sample_to_read);
            row("  read → photon", &f.read_to_photon);
            row("  sample → photon", &f.sample_to_photon);
        }
        if r.budget_ns.is_some() {
            println!("  budget checked on: {}", t.checked);
        }
        if t.serial_transit_p50_ns > 0 {
            println!(
                "  (serial transit included in the first stage: {})",
                fmt_nanos(t.serial_transit_p50_ns)
            );
        }
        if let Some(h) = &t.network_hop {
            row("  network hop (bridge out → in)", h);
            println!("  (the pose came over the network: the hop is part of fusion out → client)");
        }
    }
    if let Some(b) = r.budget_ns {
        let verdict = if r.over_budget.is_empty() {
            "within"
        } else {
            "OVER"
        };
        println!("\nbudget {}: {verdict}", fmt_nanos(b));
    }
}
