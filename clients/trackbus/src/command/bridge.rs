//! `trackbus bridge`: runs `trackbus-bridge` with the same arguments.

use std::ffi::OsString;
use std::os::unix::process::CommandExt;

use crate::supervisor::find_binary;

/// Runs trackbus-bridge: a bus across machines over zenoh (docs/bridge.md).
///
/// `trackbus bridge ARGS` is `trackbus-bridge ARGS`; `trackbus bridge --help` shows
/// its options.
#[derive(Debug, clap::Args)]
#[command(disable_help_flag = true)]
pub struct Args {
    /// Arguments of trackbus-bridge
    #[arg(
        trailing_var_arg = true,
        allow_hyphen_values = true,
        value_name = "ARGS"
    )]
    args: Vec<OsString>,
}

/// Replaces this process with `trackbus-bridge`; returns only when that fails.
pub fn run(a: Args) -> anyhow::Result<std::process::ExitCode> {
    let program = find_binary("trackbus-bridge").map_err(anyhow::Error::msg)?;
    let err = std::process::Command::new(&program).args(&a.args).exec();
    Err(anyhow::Error::new(err).context(format!("cannot run {}", program.display())))
}
