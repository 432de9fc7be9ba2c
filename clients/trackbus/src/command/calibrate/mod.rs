//! `trackbus calibrate`: fit a lab's calibration constants from recorded
//! motion and write them into the lab file.
//!
//! - [`crosstalk`]: seed 001's z-crosstalk calibration (eq. 4–7), the slopes
//!   of x and y against z of an opto-inertial target's camera;
//! - [`labfile`]: writes them into `lab.toml` keeping the user's comments.

pub mod crosstalk;
pub mod labfile;

use std::process::ExitCode;

/// Fit calibration constants of a lab from recorded motion and write them
/// into the lab file.
#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    Crosstalk(crosstalk::CrosstalkArgs),
}

pub fn run(args: CalibrateArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        What::Crosstalk(a) => crosstalk::run(a),
    }
}
