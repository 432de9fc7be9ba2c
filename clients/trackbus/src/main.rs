//! `trackbus`: run a lab, look at the bus, measure its latency.

mod command;
mod monitor;
mod runtime;
mod screen;
mod stats;
mod supervisor;
mod tui;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use trackbus_support::{LogFormat, logging};

/// trackbus: a zero-copy shared-memory bus for 6-DOF tracking.
///
/// Device drivers publish raw samples into shared memory, the fusion service
/// turns them into poses in display coordinates, renderers read the latest
/// pose without a system call. Every process of a lab joins one bus
/// (--bus or TRACKBUS_BUS, default "trackbus").
#[derive(Debug, Parser)]
#[command(name = "trackbus", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
// Each subcommand's help is its Args struct's own doc comment (a doc comment
// on a variant would replace it).
enum Command {
    Up(command::up::UpArgs),
    Status(command::status::StatusArgs),
    Latency(command::latency::LatencyArgs),
    Register(Box<command::register::RegisterArgs>),
    VrpnServe(command::vrpn_serve::Args),
    UdpOut(command::udp_out::Args),
    Eval(command::eval::EvalArgs),
    Record(command::record::RecordArgs),
    Replay(command::replay::ReplayArgs),
    Bridge(command::bridge::Args),
    Filter(command::filter::FilterArgs),
    Calibrate(command::calibrate::CalibrateArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Subcommands print for humans; library warnings still go to stderr.
    let span = logging::init("trackbus", None, LogFormat::from_env());
    let _enter = span.enter();
    let result = match cli.command {
        Command::Up(a) => command::up::run(a).map(|()| ExitCode::SUCCESS),
        Command::Status(a) => command::status::run(a).map(|()| ExitCode::SUCCESS),
        Command::Latency(a) => command::latency::run(a),
        Command::Register(a) => command::register::run(*a),
        Command::VrpnServe(a) => command::vrpn_serve::run(a),
        Command::UdpOut(a) => command::udp_out::run(a),
        Command::Eval(a) => command::eval::run(a),
        Command::Record(a) => command::record::run(a).map(|()| ExitCode::SUCCESS),
        Command::Replay(a) => command::replay::run(a).map(|()| ExitCode::SUCCESS),
        Command::Bridge(a) => command::bridge::run(a),
        Command::Filter(a) => command::filter::run_command(a).map(|()| ExitCode::SUCCESS),
        Command::Calibrate(a) => command::calibrate::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            trackbus_support::errln!("trackbus: {e:#}");
            ExitCode::FAILURE
        }
    }
}
