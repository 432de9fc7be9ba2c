//! `trackbus-vrpn-serve`: bus targets as VRPN trackers.

use std::net::Ipv4Addr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use trackbus_outputs::vrpn_server::{Layout, Server, ServerConfig, summary, trackers};
use trackbus_support::lab::VrpnLayout;
use trackbus_support::{BusArgs, Lab, LogFormat, Shutdown, logging};

/// Serves bus targets as VRPN trackers, for every VRPN client (Unity,
/// Unreal, Vizard, MotionBuilder plugins, vrpn_print_devices).
///
/// Listens on TCP and UDP (VRPN's default UDP "lob" and its tcp:// mode),
/// sends each target's poses (Pos_Quat, metres, quaternion x y z w) and
/// velocities with wall-clock times of the measurement, and answers pings.
/// A client that reads too slowly loses poses (counted), never slows the
/// others or the bus. Listens on loopback only unless --listen says
/// otherwise: a render PC on the network needs --listen 0.0.0.0 (or the
/// address of the lab network's interface).
#[derive(Debug, clap::Parser)]
#[command(name = "trackbus-vrpn-serve", version, verbatim_doc_comment)]
#[command(after_help = "Examples:\n  \
    trackbus-vrpn-serve --target head --target wand          # head@localhost, wand@localhost\n  \
    trackbus-vrpn-serve --target head,wand --sensors Tracker0 # Tracker0@localhost, sensors 0 and 1\n  \
    trackbus-vrpn-serve --target head --listen 0.0.0.0        # reachable from other machines")]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file: options come from its [outputs.vrpn] table (the options
    /// below override them) and targets default to every target of the lab
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    /// Targets to serve, in sensor order with --sensors [default with
    /// --config: the table's `targets`, else every target of the lab]
    #[arg(long, value_delimiter = ',', value_name = "TARGET")]
    target: Option<Vec<String>>,
    /// One tracker of this name with a sensor per target, instead of one
    /// tracker per target named after it
    #[arg(long, value_name = "TRACKER")]
    sensors: Option<String>,
    /// IPv4 address to listen on (TCP and UDP); 0.0.0.0 = every interface
    /// [default: 127.0.0.1]
    #[arg(long, value_name = "ADDR")]
    listen: Option<Ipv4Addr>,
    /// TCP and UDP port; 0 picks a free one [default: 3883, VRPN's]
    #[arg(long)]
    port: Option<u16>,
    /// Clients at once; more are refused [default: 64]
    #[arg(long)]
    max_clients: Option<usize>,
    /// Reports queued per client before its poses are dropped [default: 64]
    #[arg(long)]
    queue: Option<usize>,
    /// Close a client whose socket accepted nothing for this long, ms
    /// [default: 5000]
    #[arg(long, value_name = "MS")]
    stall_timeout_ms: Option<u64>,
    /// Do not send Velocity reports
    #[arg(long)]
    no_velocity: bool,
    /// Check the options and the lab file, print the trackers, and exit
    #[arg(long)]
    check: bool,
    /// Log line format on stderr
    #[arg(long, value_enum, env = trackbus_support::logging::LOG_FORMAT_ENV, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

fn run(args: Args) -> anyhow::Result<()> {
    let lab = args.config.as_deref().map(Lab::load).transpose()?;
    let bus = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let table = lab
        .as_ref()
        .and_then(|l| l.outputs.vrpn.as_ref())
        .map(|t| t.get_ref().clone())
        .unwrap_or_default();
    let targets = match (args.target, &table.targets, &lab) {
        (Some(t), _, _) => t,
        (None, Some(t), _) => t.clone(),
        (None, None, Some(l)) => l.targets.iter().map(|t| t.name.to_string()).collect(),
        (None, None, None) => bail!("name the targets to serve with --target (or give --config)"),
    };
    if targets.is_empty() {
        bail!("no targets to serve");
    }
    for t in &targets {
        trackbus_schema::Name::new(t).with_context(|| format!("invalid target name {t:?}"))?;
    }
    let layout = match (args.sensors, table.layout) {
        (Some(name), _) => Layout::Sensors(name),
        (None, VrpnLayout::Sensors) => Layout::Sensors(table.tracker.clone()),
        (None, VrpnLayout::PerTarget) => Layout::PerTarget,
    };
    let listen = args.listen.unwrap_or(table.listen);
    let queue = args.queue.unwrap_or(table.queue);
    let max_clients = args.max_clients.unwrap_or(table.max_clients);
    if queue == 0 || max_clients == 0 {
        bail!("--queue and --max-clients must be at least 1");
    }
    let cfg = ServerConfig {
        bus: bus.to_string(),
        listen,
        port: args.port.unwrap_or(table.port),
        trackers: trackers(&targets, &layout),
        max_clients,
        queue_len: queue,
        handshake_timeout: Duration::from_secs(5),
        stall_timeout: Duration::from_millis(
            args.stall_timeout_ms
                .unwrap_or(table.stall_timeout_ms)
                .max(1),
        ),
        velocity: table.velocity && !args.no_velocity,
    };
    let devices: Vec<String> = cfg
        .trackers
        .iter()
        .map(|t| format!("{}({})", t.name, t.sensors.join(",")))
        .collect();
    if args.check {
        println!(
            "bus {bus}; listen {listen}:{}; trackers {}",
            cfg.port,
            devices.join(" ")
        );
        return Ok(());
    }
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let mut server = Server::start(cfg, &shutdown)?;
    tracing::info!(
        bus = %bus,
        listen = %listen,
        port = server.port,
        trackers = ?devices,
        "VRPN server listening"
    );
    if !listen.is_loopback() {
        tracing::info!(
            "listening beyond loopback: any host that reaches this port reads the poses"
        );
    }
    let mut next = std::time::Instant::now() + Duration::from_secs(1);
    while !shutdown.requested() {
        if !server.check()? {
            bail!("a server thread stopped");
        }
        if !shutdown.sleep_until(next) {
            break;
        }
        next += Duration::from_secs(1);
        tracing::info!(summary = %summary(&server.hub), "vrpn-serve");
    }
    tracing::info!(summary = %summary(&server.hub), "VRPN server stopped");
    Ok(())
}

fn main() -> ExitCode {
    let args: Args = clap::Parser::parse();
    let span = logging::init("vrpn-serve", None, args.log_format);
    let _g = span.enter();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
