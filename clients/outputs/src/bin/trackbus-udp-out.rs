//! `trackbus-udp-out`: poses of bus targets as UDP datagrams.

use std::net::{IpAddr, Ipv4Addr, SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use anyhow::{Context, bail};
use trackbus_outputs::udp_out::{Counters, Format, UdpOutConfig, run_target};
use trackbus_support::lab::UdpFormat;
use trackbus_support::{BusArgs, Lab, LogFormat, Shutdown, logging};

/// Sends the poses of bus targets as UDP datagrams to one host:port, on
/// every update (default) or at a fixed rate, in OpenTrack's format (six
/// little-endian doubles: x y z in cm, yaw pitch roll in degrees) or the
/// trackbus datagram (position, quaternion, velocities, state, stamps,
/// sequence; see docs/udp-out.md).
///
/// Sends from loopback unless --bind says otherwise: a destination on
/// another machine needs --bind 0.0.0.0:0 (or the lab interface's address).
#[derive(Debug, clap::Parser)]
#[command(name = "trackbus-udp-out", version, verbatim_doc_comment)]
#[command(after_help = "Examples:\n  \
    trackbus-udp-out --target head                              # OpenTrack on 127.0.0.1:4242\n  \
    trackbus-udp-out --target head --format trackbus --to 127.0.0.1:9000 --rate 90\n  \
    trackbus-udp-out --target head --to 10.0.0.7:4242 --bind 0.0.0.0:0")]
struct Args {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file with an [outputs.udp.NAME] table (needs --output); the
    /// options below override it
    #[arg(long, value_name = "LAB.TOML", requires = "output")]
    config: Option<PathBuf>,
    /// Which [outputs.udp.NAME] table of the lab file to run
    #[arg(long, value_name = "NAME", requires = "config")]
    output: Option<String>,
    /// Targets to send (one datagram per pose of each)
    #[arg(long, value_delimiter = ',', value_name = "TARGET")]
    target: Option<Vec<String>>,
    /// Destination HOST:PORT [default: 127.0.0.1:4242, OpenTrack's port]
    #[arg(long, value_name = "HOST:PORT")]
    to: Option<String>,
    /// Local address to send from [default: 127.0.0.1:0]
    #[arg(long, value_name = "ADDR:PORT")]
    bind: Option<SocketAddr>,
    /// Send the latest pose at this rate, Hz [default: on every update]
    #[arg(long, value_name = "HZ")]
    rate: Option<f64>,
    /// Datagram format [default: opentrack]
    #[arg(long, value_enum)]
    format: Option<Format>,
    /// Log line format on stderr
    #[arg(long, value_enum, env = trackbus_support::logging::LOG_FORMAT_ENV, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

fn run(args: Args) -> anyhow::Result<()> {
    let lab = args.config.as_deref().map(Lab::load).transpose()?;
    let bus = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let table = match (&lab, &args.output) {
        (Some(l), Some(name)) => Some(
            l.outputs
                .udp
                .get(name)
                .map(|t| t.get_ref().clone())
                .with_context(|| format!("the lab file has no [outputs.udp.{name}] table"))?,
        ),
        _ => None,
    };
    let targets = match (args.target, &table) {
        (Some(t), _) => t,
        (None, Some(t)) => t.targets.clone(),
        (None, None) => bail!("name the targets to send with --target"),
    };
    let to_text = args
        .to
        .or_else(|| table.as_ref().map(|t| t.to.to_string()))
        .unwrap_or_else(|| "127.0.0.1:4242".to_owned());
    let bind = args
        .bind
        .or_else(|| table.as_ref().map(|t| t.bind_or_default()))
        .unwrap_or_else(|| SocketAddr::from((Ipv4Addr::LOCALHOST, 0)));
    let rate = args.rate.or(table.as_ref().and_then(|t| t.rate_hz));
    let format = args
        .format
        .unwrap_or(match table.as_ref().map(|t| t.format) {
            Some(UdpFormat::Trackbus) => Format::Trackbus,
            _ => Format::Opentrack,
        });
    let to = to_text
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve --to {to_text}"))?
        .find(|a| a.is_ipv4() == bind.is_ipv4())
        .with_context(|| format!("--to {to_text} has no address of the --bind family"))?;
    if bind.ip().is_loopback() && !to.ip().is_loopback() {
        bail!(
            "--to {to} is not on this machine, but datagrams are sent from loopback by default: add --bind 0.0.0.0:0 (or the address of the interface towards {})",
            to.ip()
        );
    }
    if let Some(hz) = rate
        && !(hz.is_finite() && hz > 0.0 && hz <= 10_000.0)
    {
        bail!("--rate must be above 0 and at most 10000 Hz, got {hz}");
    }
    for t in &targets {
        trackbus_schema::Name::new(t).with_context(|| format!("invalid target name {t:?}"))?;
    }
    if format == Format::Opentrack && targets.len() > 1 {
        tracing::warn!(
            "several targets in OpenTrack's format to one port: the receiver cannot tell them apart"
        );
    }
    let cfg = Arc::new(UdpOutConfig {
        bus: bus.to_string(),
        targets,
        to,
        bind,
        rate_hz: rate,
        format,
    });
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let mut threads = Vec::new();
    let mut all = Vec::new();
    for t in &cfg.targets {
        let counters = Arc::new(Counters::default());
        all.push((t.clone(), counters.clone()));
        let (cfg, t, sd) = (cfg.clone(), t.clone(), shutdown.clone());
        threads.push(
            std::thread::Builder::new()
                .name(format!("udp-{t}"))
                .spawn(move || run_target(&cfg, &t, &counters, &sd))
                .context("cannot start a thread")?,
        );
    }
    let unspecified = IpAddr::V4(Ipv4Addr::UNSPECIFIED);
    tracing::info!(
        bus = %bus,
        to = %to,
        bind = %bind,
        format = format.as_str(),
        rate = %rate.map_or("every update".to_owned(), |r| format!("{r} Hz")),
        targets = ?cfg.targets,
        "UDP output running"
    );
    if bind.ip() == unspecified {
        tracing::info!("sending from every interface");
    }
    let mut next = std::time::Instant::now() + Duration::from_secs(1);
    while !shutdown.requested() {
        if let Some(i) = threads.iter().position(|t| t.is_finished()) {
            let t = threads.swap_remove(i);
            match t.join() {
                Ok(Ok(())) if shutdown.requested() => break,
                Ok(Ok(())) => bail!("a sender stopped"),
                Ok(Err(e)) => return Err(e.into()),
                Err(_) => bail!("a sender panicked"),
            }
        }
        if !shutdown.sleep_until(next) {
            break;
        }
        next += Duration::from_secs(1);
        let line: Vec<String> = all
            .iter()
            .map(|(t, c)| {
                format!(
                    "{t}: sent={} send_errors={} not_fresh={}",
                    c.sent.load(Relaxed),
                    c.send_errors.load(Relaxed),
                    c.not_fresh.load(Relaxed)
                )
            })
            .collect();
        tracing::info!(summary = %line.join("; "), "udp-out");
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Args = clap::Parser::parse();
    let span = logging::init("udp-out", None, args.log_format);
    let _g = span.enter();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
