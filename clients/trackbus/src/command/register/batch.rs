//! `trackbus register --capture STEP`: one step without a terminal UI, for
//! scripts and tests. Waits (up to --timeout) for the sensor to be still,
//! captures, solves, prints the result and its quality, and saves with
//! --yes (or after asking, when stdin is a terminal).

use std::io::{BufRead, IsTerminal, Write};
use std::time::Duration;

use anyhow::Context;
use nalgebra::Isometry3;
use trackbus_client::Bus;
use trackbus_registration::file::DEFAULT_INTEROCULAR_M;
use trackbus_registration::solve::Capture;

use super::capture::{Capturer, Event, Phase, RawTap, Source, now_s};
use super::readout::{self, alignment, describe_capture, fmt_cm};
use super::session::{self, FusionWatch, Pending};
use super::setup::Setup;
use super::{RegisterArgs, Step};

/// A multi-point capture is matched to the nearest known point within this.
pub const MATCH_M: f64 = 0.05;

/// Joins the bus for a registration run.
pub fn join(setup: &Setup) -> anyhow::Result<Bus> {
    Bus::open_as(setup.bus.as_str(), "register")
        .with_context(|| format!("cannot join bus {}", setup.bus))
}

/// Opens the raw queue, waiting for the fusion service to create it.
pub fn open_tap(bus: &Bus, source: Source, deadline_s: f64) -> anyhow::Result<RawTap> {
    let mut said = false;
    loop {
        if let Some(t) = RawTap::try_open(bus, source)? {
            return Ok(t);
        }
        if !said {
            println!(
                "waiting for the fusion service on bus {} (it receives the tracker samples; start the lab with `trackbus up LAB.TOML`)",
                bus.name()
            );
            said = true;
        }
        if now_s() > deadline_s {
            anyhow::bail!(
                "the fusion service is not running on bus {}: registration reads the tracker samples it \
                 receives on {}/v1/raw; start the lab with `trackbus up LAB.TOML` and run this again",
                bus.name(),
                bus.name()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits for one capture of `tap`'s source; `reference`: the next capture
/// starts only after the sensor moved away from it (multi-point).
fn capture_one(
    tap: &mut RawTap,
    setup: &Setup,
    deadline_s: f64,
    reference: Option<Isometry3<f64>>,
) -> anyhow::Result<Capture> {
    let source = tap.source();
    let mut timing = setup.timing;
    let mut c = Capturer::new(timing, setup.limits);
    match reference {
        Some(r) => {
            timing.hands_free = true;
            c = Capturer::new(timing, setup.limits);
            c.reset_from(r);
            println!("move the sensor to the next point and hold it still there");
        }
        None => c.arm(),
    }
    let started_s = now_s();
    let mut said_silent = false;
    let mut said_settling = false;
    loop {
        tap.poll();
        let now = now_s();
        for e in c.update(tap.track(), now) {
            match e {
                Event::ArmedByMotion => println!("the sensor moved; waiting for it to be still"),
                Event::Tick(n) => println!("{n}…"),
                Event::CaptureStarted => println!(
                    "still for {:.1} s: capturing {:.2} s of samples",
                    timing.still_for.as_secs_f64(),
                    setup.limits.window_s
                ),
                Event::CountdownCancelled => println!("moved during the countdown; waiting again"),
                Event::Refused(e) => println!("capture refused: {e}"),
                Event::Captured => {}
            }
        }
        if let Some(cap) = c.captured() {
            return Ok(*cap);
        }
        match c.phase() {
            Phase::NoSamples
                if !said_silent && tap.track().latest().is_none() && now - started_s > 1.0 =>
            {
                said_silent = true;
                println!("waiting for samples of {source} (is its driver running?)");
            }
            Phase::Settling { .. } if !said_settling => {
                said_settling = true;
                println!("waiting for {source} to be held still");
            }
            _ => {}
        }
        if now > deadline_s {
            let live = tap.live_sources(now);
            let why = match (c.phase(), tap.track().latest()) {
                (_, None) => format!(
                    "no samples of {source} arrived{}; live on the bus: {}",
                    tap.last_refusal
                        .as_ref()
                        .map(|r| format!(" that could be used ({} refused: {r})", tap.refused))
                        .unwrap_or_default(),
                    if live.is_empty() {
                        "nothing".to_owned()
                    } else {
                        live.iter()
                            .map(ToString::to_string)
                            .collect::<Vec<_>>()
                            .join(", ")
                    }
                ),
                (Phase::NoSamples, Some(_)) => format!("{source} stopped sending samples"),
                _ => format!(
                    "{source} was never still for {:.1} s{}",
                    timing.still_for.as_secs_f64(),
                    c.last_problem
                        .as_ref()
                        .map(|p| format!(" (last: {p})"))
                        .unwrap_or_default()
                ),
            };
            anyhow::bail!("no capture within the timeout: {why}; nothing was saved");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Runs one step.
pub fn run(setup: &Setup, args: &RegisterArgs, step: Step) -> anyhow::Result<()> {
    for n in &setup.notes {
        println!("note: {n}");
    }
    if let Some(p) = &setup.current_problem {
        println!(
            "warning: the current registration file cannot be used ({p}); it will be kept as {} when the new one is saved",
            trackbus_registration::file::backup_path(&setup.path).display()
        );
    }
    let deadline_s = now_s() + args.timeout.as_secs_f64();
    let bus = join(setup)?;
    let mut pending = Pending::default();
    match step {
        Step::Interocular => {
            let d = setup
                .interocular_m
                .context("--capture interocular needs --interocular LENGTH, e.g. 64mm")?;
            println!("interocular distance: {:.1} mm", d * 1e3);
            pending.interocular_m = Some(d);
        }
        Step::Basic => {
            let subject = setup
                .basic
                .clone()
                .context("no sensor for the basic step")?;
            println!(
                "basic registration of tracking system {} with sensor {}: hold it at the known point, {}, its axes along the screen's (x right, y up, z towards you)",
                subject.system,
                subject.source,
                Setup::describe_point(&setup.known.point_in_display_m)
            );
            let mut tap = open_tap(&bus, subject.source, deadline_s)?;
            let old = setup.current_m(&subject.system);
            let cap = capture_one(&mut tap, setup, deadline_s, None)?;
            println!("captured: {}", describe_capture(&cap, &setup.limits));
            if let Some(old) = old {
                let a = alignment(&(old * cap.pose), &setup.k_sensor());
                println!(
                    "with the current registration the sensor was {:.1} mm from the known point, axes within {:.2}°",
                    a.distance_m() * 1e3,
                    a.worst_axis_deg()
                );
            }
            let b = session::solve_basic(setup, &subject, cap)?;
            println!("result: {}", readout::describe_system(&b.m));
            pending.basic = Some(b);
        }
        Step::Glasses => {
            let g = setup.glasses.clone().context("no glasses target")?;
            let system = &g.subject.system;
            let m = setup.need_m(system, "the glasses are registered through it")?;
            println!(
                "glasses registration of target {} (sensor {}): hold the glasses with the point between the eyes at the known point, {}, lenses parallel to the screen",
                g.target,
                g.subject.source,
                Setup::describe_point(&setup.known_eyes.point_in_display_m)
            );
            let mut tap = open_tap(&bus, g.subject.source, deadline_s)?;
            let cap = capture_one(&mut tap, setup, deadline_s, None)?;
            println!("captured: {}", describe_capture(&cap, &setup.limits));
            let r = session::solve_glasses(setup, &g, &m, cap)?;
            let o = r.o.translation.vector;
            println!(
                "result: the mid-eye point is {:.1} cm from the sensor, at {} in the sensor's axes; the glasses' frame is turned {:.1}° from the sensor's",
                o.norm() * 100.0,
                fmt_cm(&o),
                r.o.rotation.angle().to_degrees()
            );
            let d = setup
                .current
                .as_ref()
                .map_or(DEFAULT_INTEROCULAR_M, |c| c.interocular_m);
            if let Some(e) = session::eyes_at_capture(&r, &m, d) {
                println!(
                    "eyes at the capture ({:.1} mm apart): left {}, right {}",
                    d * 1e3,
                    fmt_cm(&e.left_in_display_m.coords),
                    fmt_cm(&e.right_in_display_m.coords)
                );
            }
            pending.glasses = Some(r);
        }
        Step::MultiPoint => {
            let subject = setup
                .basic
                .clone()
                .context("no sensor for the multi-point step")?;
            let m0 = setup.need_m(
                &subject.system,
                "it tells which known point each capture is at",
            )?;
            println!(
                "multi-point registration of tracking system {} with sensor {}: hold it at each of {} known points in any order, axes along the screen's:",
                subject.system,
                subject.source,
                setup.points.len()
            );
            for (i, p) in setup.points.iter().enumerate() {
                println!("  point {}: {}", i + 1, Setup::describe_point(p));
            }
            let mut tap = open_tap(&bus, subject.source, deadline_s)?;
            let mut got: Vec<Option<Capture>> = vec![None; setup.points.len()];
            let mut last: Option<Isometry3<f64>> = None;
            while got.iter().any(Option::is_none) {
                let cap = capture_one(&mut tap, setup, deadline_s, last)?;
                last = Some(cap.pose);
                let at = (m0 * cap.pose).translation.vector;
                let (i, d) = (0..setup.points.len())
                    .map(|i| (i, (setup.k_point(i).translation.vector - at).norm()))
                    .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
                if d > MATCH_M {
                    println!(
                        "captured at {} but no known point is within {:.0} cm (nearest: point {}, {:.1} cm away); hold it at one of the points",
                        fmt_cm(&at),
                        MATCH_M * 100.0,
                        i + 1,
                        d * 100.0
                    );
                    continue;
                }
                println!(
                    "point {} captured ({:.1} mm from where the current registration puts it): {}",
                    i + 1,
                    d * 1e3,
                    describe_capture(&cap, &setup.limits)
                );
                got[i] = Some(cap);
                let left = got.iter().filter(|g| g.is_none()).count();
                if left > 0 {
                    println!("{left} to go");
                }
            }
            let captures: Vec<(usize, Capture)> = got
                .into_iter()
                .enumerate()
                .filter_map(|(i, c)| c.map(|c| (i, c)))
                .collect();
            let r = session::solve_multi(setup, &subject, &captures)?;
            for (i, res_m, res_deg) in &r.residuals {
                println!(
                    "  point {}: residual {:.2} mm{}",
                    i + 1,
                    res_m * 1e3,
                    res_deg.map(|d| format!(", {d:.2}°")).unwrap_or_default()
                );
            }
            for w in &r.warnings {
                println!("warning: {w}");
            }
            println!(
                "result: residuals RMS {:.2} mm, largest {:.2} mm; {}",
                r.quality.residual_rms_m.unwrap_or(0.0) * 1e3,
                r.quality.residual_max_m.unwrap_or(0.0) * 1e3,
                readout::describe_system(&r.m)
            );
            pending.multi = Some(r);
        }
    }
    finish(setup, args, &bus, &pending)
}

fn finish(setup: &Setup, args: &RegisterArgs, bus: &Bus, pending: &Pending) -> anyhow::Result<()> {
    let reg = session::build(setup, pending)?;
    for line in session::describe_changes(setup, pending) {
        if line.starts_with("note:") {
            println!("{line}");
        } else {
            println!("to save: {line}");
        }
    }
    if !args.yes {
        if !std::io::stdin().is_terminal() {
            anyhow::bail!(
                "not saved: stdin is not a terminal to ask on; run again with --yes to save without asking"
            );
        }
        print!("save to {}? [y/N] ", setup.path.display());
        std::io::stdout().flush().ok();
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line)?;
        if !matches!(line.trim(), "y" | "Y" | "yes") {
            println!("not saved");
            return Ok(());
        }
    }
    let mut watch = FusionWatch::before_save(bus);
    let saved = session::save(setup, &reg)?;
    println!(
        "saved {} at {}{}",
        saved.path.display(),
        saved.at,
        saved
            .backup
            .as_ref()
            .map(|b| format!("; the previous file is kept as {}", b.display()))
            .unwrap_or_default()
    );
    println!(
        "{}",
        watch.after_save(Duration::from_secs(3)).describe(setup)
    );
    Ok(())
}
