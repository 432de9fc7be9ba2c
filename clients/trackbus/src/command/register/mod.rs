//! `trackbus register`: register a tracking system and tracked glasses to
//! the display by example (seed 000) — a terminal wizard, a non-interactive
//! mode for scripts, and a quick check of the registration in force.
//!
//! - [`capture`]: samples of one sensor from `<bus>/v1/raw`, the capture
//!   state machine (space or hands-free, stillness, countdown, window);
//! - `setup`: which lab, bus, file, devices and known points;
//! - `readout`: alignment to the display axes and results in words;
//! - `session`: the steps' solves and what gets saved;
//! - `batch`: `--capture STEP` for scripts and tests;
//! - `wizard`: the interactive terminal UI (`terminal` for raw mode);
//! - `verify`: `--verify`.

mod batch;
pub mod capture;
mod readout;
mod session;
mod setup;
mod terminal;
mod verify;
mod wizard;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use nalgebra::Vector3;
use trackbus_registration::solve::{Length, parse_length_m};
use trackbus_support::BusArgs;

use crate::stats::parse_duration;

/// Register the tracker and the glasses to the display (wizard, --capture STEP, --verify)
///
/// Without --capture or --verify this is a step-by-step terminal wizard:
/// (1) basic registration: hold a tracker sensor at a known point in front of
/// the screen with its axes along the screen's (x right, y up, z towards
/// you); (2) glasses registration: hold the glasses with the point between
/// the eyes at the known point, lenses parallel to the screen; (3) the
/// interocular distance; (4) optionally several known points for a
/// least-squares fit. Space does everything (start, capture, accept, save);
/// hands-free, a capture starts by itself once the tracker has been moved
/// and is then held still, after a countdown with bell ticks. Nothing is
/// saved before you say so; the previous registration.toml is kept as
/// registration.toml.bak and the running fusion service picks the new one up.
///
/// The fusion service must be running on the bus (`trackbus up LAB.TOML`):
/// registration reads the raw tracker samples it receives.
#[derive(Debug, clap::Args)]
#[command(after_long_help = AFTER_HELP)]
pub struct RegisterArgs {
    /// Lab file: which devices, sensors and targets exist, and where the registration file is
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    #[command(flatten)]
    bus: BusArgs,
    /// Registration file to update [default: the lab's `registration`, else ./registration.toml]
    #[arg(long, value_name = "FILE")]
    registration: Option<PathBuf>,
    /// Device whose sensor is held at the known point (basic step, multi-point, --verify;
    /// with --capture glasses, the glasses' device) [default: from the lab]
    #[arg(long, value_name = "ID")]
    device: Option<String>,
    /// Sensor of that device [default: from the lab, else 0]
    #[arg(long, value_name = "N")]
    sensor: Option<u16>,
    /// Name of the tracking system the result is saved under [default: the device's `system` in the lab, else the device id]
    #[arg(long, value_name = "NAME")]
    system: Option<String>,
    /// Glasses target: a target with `glasses = true` in the lab [default: the lab's glasses target]
    #[arg(long, value_name = "NAME")]
    target: Option<String>,
    /// Sensor on the glasses, when there is no lab file [default: --sensor, i.e. one tracker
    /// used for both steps]
    #[arg(long, value_name = "N")]
    glasses_sensor: Option<u16>,
    /// The known point, display coordinates x,y,z (units: m, cm, mm, in, ft; no unit = metres)
    /// [default: 0,0,1ft — one foot (30.48 cm) in front of the screen centre]
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_point)]
    known_point: Option<Vector3<f64>>,
    /// From the edge of the sensor's housing that touches the ruler's end to the sensor's
    /// origin, along the sensor's z, e.g. 0.25in (the paper's Fastrak sensor)
    #[arg(long, value_name = "LENGTH", default_value = "0")]
    edge_offset: Length,
    /// A known point of the multi-point mode, x,y,z (repeat for each point)
    /// [default: the known point and 10 cm left, right, above and below it]
    #[arg(long = "point", value_name = "X,Y,Z", value_parser = parse_point)]
    points: Vec<Vector3<f64>>,
    /// Multi-point: fit positions only (the sensor's axes were not aligned at the points; needs 3
    /// points not on one line)
    #[arg(long)]
    positions_only: bool,
    /// Interocular distance, e.g. 63mm or 6.4cm [default: the file's, else 63 mm]
    #[arg(long, value_name = "LENGTH")]
    interocular: Option<Length>,
    /// Countdown from "held still" to the capture, e.g. 3s; 0 for none [default: 3s in the
    /// wizard, 0 with --capture]
    #[arg(long, value_name = "DURATION", value_parser = parse_duration)]
    countdown: Option<Duration>,
    /// How long the tracker must be held still before the countdown starts
    #[arg(long, value_name = "DURATION", default_value = "1s", value_parser = parse_duration)]
    still_for: Duration,
    /// Ring the terminal bell on each countdown tick and when a capture is taken (the default)
    #[arg(long, overrides_with = "no_beep")]
    beep: bool,
    /// Silence the bell
    #[arg(long, overrides_with = "beep")]
    no_beep: bool,
    /// Don't start a capture by itself when the tracker has been moved and is held still; wait
    /// for space
    #[arg(long)]
    no_hands_free: bool,
    /// Length of the capture window averaged into one sample
    #[arg(long, value_name = "DURATION", default_value = "0.5s", value_parser = parse_duration)]
    window: Duration,
    /// Largest movement allowed during a capture (from the window's mean)
    #[arg(long, value_name = "LENGTH", default_value = "3mm")]
    max_motion: Length,
    /// Largest turn allowed during a capture, degrees
    #[arg(long, value_name = "DEG", default_value_t = 1.0)]
    max_turn_deg: f64,
    /// Non-interactive: do one step and exit (for scripts and tests)
    #[arg(long, value_enum, value_name = "STEP")]
    capture: Option<Step>,
    /// Save without asking (with --capture)
    #[arg(long)]
    yes: bool,
    /// Check the registration in force: live position of the sensor (or, with --target, the
    /// mid-eye point) in display coordinates and its distance from the known point
    #[arg(long)]
    verify: bool,
    /// With --verify: take one still capture, print the result and exit: code 0 within
    /// --tolerance, 3 beyond it
    #[arg(long)]
    once: bool,
    /// With --verify: largest acceptable distance from the known point
    #[arg(long, value_name = "LENGTH", default_value = "5mm")]
    tolerance: Length,
    /// With --verify: largest acceptable angle between the sensor's and the display's axes, degrees
    #[arg(long, value_name = "DEG", default_value_t = 2.0)]
    tolerance_deg: f64,
    /// With --capture or --verify --once: give up after this long without a capture
    #[arg(long, value_name = "DURATION", default_value = "60s", value_parser = parse_duration)]
    timeout: Duration,
}

const AFTER_HELP: &str = "\
Keys in the wizard: space = the next thing (start, capture now, accept, save); r = redo the
step; b = back; n = skip; 1-4 = go to a step; q = quit (asks before dropping results).

Examples:
  trackbus register --config lab.toml
  trackbus register --config lab.toml --capture basic --device fastrak --sensor 0 --known-point 0,0,30.48cm --yes
  trackbus register --config lab.toml --capture glasses --target head --yes
  trackbus register --config lab.toml --capture interocular --interocular 64mm --yes
  trackbus register --config lab.toml --capture multi-point --device fastrak --sensor 0 --yes
  trackbus register --config lab.toml --verify
  trackbus register --config lab.toml --verify --once --tolerance 5mm

Exit codes: 0 done; 1 error (nothing saved); 3 --verify --once beyond the tolerance.";

/// A step of the registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Step {
    /// Basic registration: M from a sensor held at the known point, axes aligned
    Basic,
    /// Glasses registration: the mount offset O from the glasses held at the known point
    Glasses,
    /// Interocular distance (--interocular)
    Interocular,
    /// Several known points fitted by least squares (--point, repeated)
    MultiPoint,
}

/// `x,y,z` with a length (unit optional) per coordinate.
fn parse_point(s: &str) -> Result<Vector3<f64>, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!(
            "{s:?} is not a point; write x,y,z, e.g. 0,0,30.48cm or 0.1,-0.05,0.3"
        ));
    }
    let mut v = [0.0; 3];
    for (out, p) in v.iter_mut().zip(parts) {
        *out = parse_length_m(p).map_err(|e| e.to_string())?;
    }
    Ok(Vector3::from(v))
}

/// Runs `trackbus register`.
pub fn run(args: RegisterArgs) -> anyhow::Result<ExitCode> {
    let interactive_terminal = std::io::stdin().is_terminal() && std::io::stdout().is_terminal();
    if args.verify {
        let setup = setup::Setup::resolve(&args, setup::Mode::Verify)?;
        return if args.once || !interactive_terminal {
            verify::run_once(&setup, &args)
        } else {
            verify::run_live(&setup, &args)
        };
    }
    if let Some(step) = args.capture {
        let setup = setup::Setup::resolve(&args, setup::Mode::Batch(step))?;
        return batch::run(&setup, &args, step).map(|()| ExitCode::SUCCESS);
    }
    if !interactive_terminal {
        anyhow::bail!(
            "the wizard needs a terminal; for scripts use --capture STEP (basic, glasses, \
             interocular, multi-point) with --yes, or --verify --once"
        );
    }
    let setup = setup::Setup::resolve(&args, setup::Mode::Wizard)?;
    wizard::run(setup, &args).map(|()| ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_take_units() {
        let p = parse_point("0,0,30.48cm").unwrap();
        assert!((p - Vector3::new(0.0, 0.0, 0.3048)).norm() < 1e-12);
        let p = parse_point("-10cm, 2in ,1ft").unwrap();
        assert!((p - Vector3::new(-0.1, 0.0508, 0.3048)).norm() < 1e-12);
        assert!(parse_point("1,2").unwrap_err().contains("x,y,z"));
        assert!(parse_point("1,2,3yd").unwrap_err().contains("unit"));
    }
}
