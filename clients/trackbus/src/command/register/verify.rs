//! `trackbus register --verify`: with the registration in force, where the
//! sensor (or, with --target, the mid-eye point of the glasses) is in display
//! coordinates, live, and how far from the known point when held there —
//! the one-minute morning check. `--once` takes one still capture and exits
//! 0 within the tolerance, 3 beyond it.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use nalgebra::Isometry3;
use trackbus_registration::file::DEFAULT_INTEROCULAR_M;
use trackbus_registration::solve::{Capture, eyes};
use trackbus_support::Shutdown;

use super::RegisterArgs;
use super::batch::{join, open_tap};
use super::capture::{Capturer, RawTap, Timing, now_s};
use super::readout::{Alignment, alignment, describe_move, describe_turn, fmt_cm};
use super::setup::{Setup, Subject};
use super::terminal::{self, BOLD, GREEN, RED, RESET, RawTerminal};

/// What is checked: a sensor, or the mid-eye point of glasses.
#[derive(Debug, Clone)]
pub struct Check {
    /// The sensor.
    pub subject: Subject,
    /// `M` of its system.
    pub m: Isometry3<f64>,
    /// `O` when it is the glasses.
    pub o: Option<Isometry3<f64>>,
    /// Where it should be when held at the known point.
    pub known: Isometry3<f64>,
    /// "sensor fastrak:0" or "mid-eye point of head".
    pub what: String,
    /// Interocular distance, metres.
    pub interocular_m: f64,
    /// Acceptable distance, metres.
    pub tolerance_m: f64,
    /// Acceptable angle, degrees.
    pub tolerance_deg: f64,
}

/// One verdict.
#[derive(Debug, Clone, Copy)]
pub struct Verdict {
    /// How far from the known pose.
    pub alignment: Alignment,
    /// Where it was, display coordinates.
    pub pose: Isometry3<f64>,
    /// Within both tolerances.
    pub pass: bool,
}

impl Check {
    /// The check for `--verify` (with `--target`: the glasses).
    pub fn from_setup(setup: &Setup, args: &RegisterArgs) -> anyhow::Result<Self> {
        let glasses = args.target.as_ref().and(setup.glasses.as_ref());
        let subject = match glasses {
            Some(g) => g.subject.clone(),
            None => setup.basic.clone().context("no sensor to verify")?,
        };
        let m = setup.current_m(&subject.system).with_context(|| {
            format!(
                "{} has no registration of tracking system {:?}{}: register first",
                setup.path.display(),
                subject.system,
                setup
                    .current_problem
                    .as_ref()
                    .map(|p| format!(" ({p})"))
                    .unwrap_or_default()
            )
        })?;
        let (o, known, what) = match glasses {
            Some(g) => (
                Some(setup.current_o(&g.target).with_context(|| {
                    format!(
                        "{} has no offset for target {:?}: do the glasses registration first",
                        setup.path.display(),
                        g.target
                    )
                })?),
                setup.k_eyes(),
                format!("the mid-eye point of {}", g.target),
            ),
            None => (None, setup.k_sensor(), format!("sensor {}", subject.source)),
        };
        Ok(Self {
            subject,
            m,
            o,
            known,
            what,
            interocular_m: setup
                .current
                .as_ref()
                .map_or(DEFAULT_INTEROCULAR_M, |r| r.interocular_m),
            tolerance_m: args.tolerance.metres,
            tolerance_deg: args.tolerance_deg,
        })
    }

    /// A tracker sample in display coordinates: `M · X (· O)`.
    pub fn in_display(&self, tracker_from_sensor: &Isometry3<f64>) -> Isometry3<f64> {
        let d = self.m * tracker_from_sensor;
        match &self.o {
            Some(o) => d * o,
            None => d,
        }
    }

    /// The verdict on a capture.
    pub fn judge(&self, c: &Capture) -> Verdict {
        let pose = self.in_display(&c.pose);
        let a = alignment(&pose, &self.known);
        Verdict {
            alignment: a,
            pose,
            pass: a.distance_m() <= self.tolerance_m && a.worst_axis_deg() <= self.tolerance_deg,
        }
    }

    /// The verdict in one line.
    pub fn describe(&self, v: &Verdict) -> String {
        format!(
            "{}: {} {:.1} mm from the known point ({}), axes within {:.2}° ({}); tolerance {:.1} mm, {:.1}°",
            if v.pass { "PASS" } else { "BEYOND TOLERANCE" },
            self.what,
            v.alignment.distance_m() * 1e3,
            describe_move(&v.alignment.offset_m),
            v.alignment.worst_axis_deg(),
            describe_turn(&v.alignment.turn_deg),
            self.tolerance_m * 1e3,
            self.tolerance_deg,
        )
    }

    /// Live lines: where it is now and, when still, the verdict.
    pub fn live_lines(
        &self,
        tap: &RawTap,
        timing: &Timing,
        limits_motion: (f64, f64),
    ) -> Vec<String> {
        let mut out = Vec::new();
        let now = now_s();
        let Some(latest) = tap.track().latest() else {
            out.push(format!(
                "  waiting for samples of {} …",
                self.subject.source
            ));
            return out;
        };
        if now - latest.t_s > 0.5 {
            out.push(format!(
                "  {RED}no samples of {} for {:.1} s: is its driver running?{RESET}",
                self.subject.source,
                now - latest.t_s
            ));
            return out;
        }
        let pose = self.in_display(&latest.pose);
        let a = alignment(&pose, &self.known);
        out.push(format!(
            "  {} is at {} in display coordinates",
            self.what,
            fmt_cm(&pose.translation.vector)
        ));
        out.push(format!(
            "  {:.1} mm from the known point: {}",
            a.distance_m() * 1e3,
            describe_move(&a.offset_m)
        ));
        out.push(format!(
            "  axes off by x {:.1}°  y {:.1}°  z {:.1}°: {}",
            a.axis_deg[0],
            a.axis_deg[1],
            a.axis_deg[2],
            describe_turn(&a.turn_deg)
        ));
        if self.o.is_some()
            && let Ok(e) = eyes(&pose, self.interocular_m)
        {
            out.push(format!(
                "  eyes ({:.1} mm apart): left {}, right {}",
                self.interocular_m * 1e3,
                fmt_cm(&e.left_in_display_m.coords),
                fmt_cm(&e.right_in_display_m.coords)
            ));
        }
        let window = timing.still_for.as_secs_f64().max(0.25);
        match Capturer::motion(tap.track(), now, window) {
            Some(m) if m.motion_m <= limits_motion.0 && m.motion_deg <= limits_motion.1 => {
                let held = tap.track().since(now - window);
                let still = trackbus_registration::solve::average_capture(
                    &held,
                    &trackbus_registration::solve::CaptureLimits {
                        window_s: window,
                        max_motion_m: f64::MAX,
                        max_motion_deg: f64::MAX,
                        min_samples: 2,
                    },
                );
                if let Ok(c) = still {
                    let v = self.judge(&c);
                    let colour = if v.pass { GREEN } else { RED };
                    out.push(String::new());
                    out.push(format!("  {BOLD}{colour}held still — {}{RESET}", self.describe(&v)));
                }
            }
            Some(m) => out.push(format!(
                "  moving ({:.1} mm, {:.1}° over {:.1} s): hold it still at the known point for a verdict",
                m.motion_m * 1e3,
                m.motion_deg,
                window
            )),
            None => {}
        }
        out
    }
}

/// `--verify --once` (or without a terminal): one still capture, a verdict,
/// exit code 0 or 3.
pub fn run_once(setup: &Setup, args: &RegisterArgs) -> anyhow::Result<ExitCode> {
    let check = Check::from_setup(setup, args)?;
    let deadline_s = now_s() + args.timeout.as_secs_f64();
    let bus = join(setup)?;
    let mut tap = open_tap(&bus, check.subject.source, deadline_s)?;
    println!(
        "verify: hold {} at the known point, {}; waiting for it to be still",
        check.what,
        Setup::describe_point(&check.known.translation.vector)
    );
    let timing = Timing {
        countdown: Duration::ZERO,
        ..setup.timing
    };
    let mut c = Capturer::new(timing, setup.limits);
    c.arm();
    loop {
        tap.poll();
        let now = now_s();
        c.update(tap.track(), now);
        if let Some(cap) = c.captured() {
            let v = check.judge(cap);
            println!(
                "{} is at {} in display coordinates",
                check.what,
                fmt_cm(&v.pose.translation.vector)
            );
            println!("{}", check.describe(&v));
            return Ok(if v.pass {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(3)
            });
        }
        if now > deadline_s {
            anyhow::bail!(
                "no still capture of {} within {:.0} s{}",
                check.subject.source,
                args.timeout.as_secs_f64(),
                if tap.track().latest().is_none() {
                    " (no samples arrived: is its driver running?)"
                } else {
                    ""
                }
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// `--verify` on a terminal: the live screen; space notes a verdict, q quits.
pub fn run_live(setup: &Setup, args: &RegisterArgs) -> anyhow::Result<ExitCode> {
    let check = Check::from_setup(setup, args)?;
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let bus = join(setup)?;
    let mut tap = open_tap(
        &bus,
        check.subject.source,
        now_s() + args.timeout.as_secs_f64(),
    )?;
    let mut noted: Vec<String> = Vec::new();
    {
        let mut term =
            RawTerminal::enter(&shutdown).context("cannot put the terminal in raw mode")?;
        loop {
            if shutdown.requested() {
                break;
            }
            let keys = term.keys(Duration::from_millis(50))?;
            let mut quit = false;
            tap.poll();
            let mut lines = verify_lines(setup, &check, &tap, &noted);
            for k in keys {
                match k {
                    terminal::Key::Char('q') | terminal::Key::Esc | terminal::Key::Interrupt => {
                        quit = true
                    }
                    terminal::Key::Char(' ') => {
                        if let Some(v) = lines.iter().find(|l| l.contains("held still")) {
                            noted.push(strip(v));
                            if setup.beep {
                                term.bell();
                            }
                        }
                    }
                    _ => {}
                }
            }
            if quit {
                break;
            }
            lines = verify_lines(setup, &check, &tap, &noted);
            term.draw(&lines)?;
        }
    }
    for n in &noted {
        println!("{n}");
    }
    let pass = !noted.is_empty() && noted.iter().all(|n| n.contains("PASS"));
    Ok(if noted.is_empty() || pass {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    })
}

/// The verify screen.
pub fn verify_lines(setup: &Setup, check: &Check, tap: &RawTap, noted: &[String]) -> Vec<String> {
    let mut lines = vec![
        format!(
            "{BOLD}trackbus register --verify{RESET} — {} — bus {} — {}",
            setup.lab_label(),
            setup.bus,
            setup.path.display()
        ),
        String::new(),
        format!(
            "Hold {} at the known point, {}, {}.",
            check.what,
            Setup::describe_point(&check.known.translation.vector),
            if check.o.is_some() {
                "lenses parallel to the screen"
            } else {
                "its axes along the screen's (x right, y up, z towards you)"
            }
        ),
        String::new(),
    ];
    lines.extend(check.live_lines(
        tap,
        &setup.timing,
        (setup.limits.max_motion_m, setup.limits.max_motion_deg),
    ));
    if !noted.is_empty() {
        lines.push(String::new());
        lines.push("Noted:".into());
        lines.extend(noted.iter().map(|n| format!("  {n}")));
    }
    lines.push(String::new());
    lines.push(format!(
        "{BOLD}space{RESET}: note the verdict · {BOLD}q{RESET}: quit"
    ));
    lines
}

/// `s` without ANSI escapes, trimmed.
pub fn strip(s: &str) -> String {
    let mut out = String::new();
    let mut esc = false;
    for c in s.chars() {
        if esc {
            if c.is_ascii_alphabetic() {
                esc = false;
            }
        } else if c == '\x1b' {
            esc = true;
        } else {
            out.push(c);
        }
    }
    out.trim().to_owned()
}
