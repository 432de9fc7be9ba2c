//! `trackbus-bridge`: carries a bus across machines over zenoh.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use trackbus_bridge::{BridgeConfig, Role};
use trackbus_schema::Name;
use trackbus_support::lab::{BridgeRole, bridge::endpoint_is_loopback};
use trackbus_support::{BusArgs, Lab, LogFormat, Shutdown, logging};

/// Carries a bus across machines over zenoh (docs/bridge.md).
///
/// Run one per host. On the tracking host (--role tracking) it sends every
/// pose and the bus status to the network, and takes the raw samples of
/// remote drivers (--device) into the local raw queue. On a render node
/// (--role render) it republishes the poses on the local bus under the same
/// names, so renderers read them unchanged, and sends the samples of local
/// drivers (--device) to the tracking host. Every stamp is converted into
/// the receiving host's clock with an offset estimated continuously
/// (NTP-style, minimum round trip); `trackbus status` shows it.
///
/// Listens on loopback only unless --listen says otherwise; a link between
/// two machines needs --listen tcp/0.0.0.0:7447 (or the lab interface's
/// address) on one side and --connect tcp/ADDR:7447 on the other.
#[derive(Debug, clap::Parser)]
#[command(name = "trackbus-bridge", version, verbatim_doc_comment)]
#[command(after_help = "Examples:\n  \
    trackbus-bridge --role tracking --listen tcp/0.0.0.0:7447                # tracking PC\n  \
    trackbus-bridge --role render --connect tcp/192.168.10.1:7447 --target head  # render PC\n  \
    trackbus-bridge --config lab.toml                                         # the lab's [bridge] table")]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file: options come from its [bridge] table (the options below
    /// override them)
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    /// tracking: export poses, take remote drivers in; render: import poses,
    /// send local drivers out [default: the table's, else tracking]
    #[arg(long, value_enum)]
    role: Option<Role>,
    /// This host's name (its clock domain and status service) [default: the
    /// machine's host name]
    #[arg(long)]
    host: Option<String>,
    /// zenoh endpoint to listen on (repeatable) [default: tcp/127.0.0.1:7447]
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// zenoh endpoint to connect to (repeatable)
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Key prefix of every message [default: trackbus/<bus>]
    #[arg(long, value_name = "PREFIX")]
    key_prefix: Option<String>,
    /// Targets to export (tracking) or import (render) [default: all]
    #[arg(long = "target", value_delimiter = ',', value_name = "TARGET")]
    targets: Option<Vec<String>>,
    /// Devices to take in from other hosts (tracking) or send to the
    /// tracking host (render)
    #[arg(long = "device", value_delimiter = ',', value_name = "DEVICE")]
    devices: Option<Vec<String>>,
    /// zenoh configuration file (json5) to start from: access control, TLS,
    /// authentication (docs/bridge.md, Security); --listen/--connect replace
    /// its endpoints
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Clock exchanges per second with every peer [default: 10]
    #[arg(long, value_name = "HZ")]
    clock_hz: Option<f64>,
    /// TEST ONLY: shift this bridge's clock by this many ms, to simulate a
    /// second machine's clock on one machine
    #[arg(long, value_name = "MS", hide = true, allow_hyphen_values = true)]
    test_clock_offset_ms: Option<f64>,
    /// Check the options and the lab file, print what would run, and exit
    #[arg(long)]
    check: bool,
    /// Log line format on stderr
    #[arg(long, value_enum, env = trackbus_support::logging::LOG_FORMAT_ENV, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

/// This machine's host name as a valid name (other bytes become '-').
fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is writable for its length.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    let len = buf.iter().position(|b| *b == 0).unwrap_or(buf.len());
    let raw = if rc == 0 {
        &buf[..len]
    } else {
        b"host" as &[u8]
    };
    let s: String = raw
        .iter()
        .take(Name::MAX_LEN)
        .map(|b| {
            if b.is_ascii_alphanumeric() || *b == b'-' || *b == b'_' {
                *b as char
            } else {
                '-'
            }
        })
        .collect();
    if s.is_empty() { "host".into() } else { s }
}

fn names(list: &[String], what: &str) -> anyhow::Result<Vec<Name>> {
    list.iter()
        .map(|n| Name::new(n).with_context(|| format!("invalid {what} name {n:?}")))
        .collect()
}

fn run(args: Args) -> anyhow::Result<()> {
    let lab = args.config.as_deref().map(Lab::load).transpose()?;
    let bus = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let mut table = lab
        .as_ref()
        .and_then(|l| l.bridge.clone())
        .unwrap_or_default();
    if let Some(r) = args.role {
        table.role = match r {
            Role::Tracking => BridgeRole::Tracking,
            Role::Render => BridgeRole::Render,
        };
    }
    if args.host.is_some() {
        table.host = args.host;
    }
    if !args.listen.is_empty() || !args.connect.is_empty() {
        table.listen = args.listen;
        table.connect = args.connect;
    }
    if args.key_prefix.is_some() {
        table.key_prefix = args.key_prefix;
    }
    if args.targets.is_some() {
        table.targets = args.targets;
    }
    if let Some(d) = args.devices {
        table.devices = d;
    }
    if let Some(hz) = args.clock_hz {
        table.clock_hz = hz;
    }
    if let Some(p) = table.problems().into_iter().next() {
        bail!("{p}");
    }
    let role = match table.role {
        BridgeRole::Tracking => Role::Tracking,
        BridgeRole::Render => Role::Render,
    };
    let host = table.host.clone().unwrap_or_else(host_name);
    let host = Name::new(&host).with_context(|| format!("invalid host name {host:?}"))?;
    let key_prefix = table
        .key_prefix
        .clone()
        .unwrap_or_else(|| format!("trackbus/{bus}"));
    if let Some(p) = trackbus_support::lab::bridge::key_prefix_problem(&key_prefix) {
        bail!("{p}");
    }
    let targets = table
        .targets
        .as_deref()
        .map(|t| names(t, "target"))
        .transpose()?;
    let devices = names(&table.devices, "device")?;
    let test_offset = args.test_clock_offset_ms.unwrap_or(0.0);
    if !test_offset.is_finite() || test_offset.abs() > 1e9 {
        bail!("--test-clock-offset-ms must be a finite number of ms");
    }
    let fusion = lab.as_ref().map(|l| l.fusion.clone()).unwrap_or_default();
    let cfg = BridgeConfig {
        bus: bus.clone(),
        host,
        role,
        listen: table.listen.clone(),
        connect: table.connect.clone(),
        key_prefix,
        targets,
        devices,
        max_readers: fusion.max_readers,
        limits: trackbus_fusion::service::Limits::of(&fusion),
        clock_every: Duration::from_secs_f64(1.0 / table.clock_hz),
        zenoh_config: args.zenoh_config.or_else(|| {
            table
                .zenoh_config
                .as_ref()
                .map(|p| lab.as_ref().map_or_else(|| p.clone(), |l| l.resolve(p)))
        }),
        test_clock_offset_nanos: (test_offset * 1e6).round() as i64,
    };
    if args.check {
        println!(
            "bus {bus}; role {}; host {}; listen {:?}; connect {:?}; prefix {}; targets {}; devices {}",
            table.role.as_str(),
            cfg.host,
            cfg.listen,
            cfg.connect,
            cfg.key_prefix,
            cfg.targets.as_ref().map_or("all".into(), |t| t
                .iter()
                .map(Name::to_string)
                .collect::<Vec<_>>()
                .join(",")),
            if cfg.devices.is_empty() {
                "none".into()
            } else {
                cfg.devices
                    .iter()
                    .map(Name::to_string)
                    .collect::<Vec<_>>()
                    .join(",")
            }
        );
        return Ok(());
    }
    if cfg.listen.iter().any(|e| !endpoint_is_loopback(e)) {
        tracing::info!(
            "listening beyond loopback: restrict the link with a firewall, zenoh access control or TLS (docs/bridge.md, Security)"
        );
    }
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    trackbus_bridge::run(cfg, &shutdown).with_context(|| format!("bridge on bus {bus}"))?;
    Ok(())
}

fn main() -> ExitCode {
    let args: Args = clap::Parser::parse();
    let span = logging::init("bridge", None, args.log_format);
    let _g = span.enter();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            trackbus_support::errln!("trackbus-bridge: {e:#}");
            ExitCode::FAILURE
        }
    }
}
