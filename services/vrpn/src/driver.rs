//! The driver process: options (command line over lab file), the bus sink
//! and the once-per-second summary line.

use std::net::Ipv4Addr;
use std::time::Instant;

use anyhow::{Context, bail};
use iceoryx2::service::ipc;
use trackbus_schema::{Measurement, RawSample};
use trackbus_support::lab::VrpnOptions;
use trackbus_support::publish::OpenRawError;
use trackbus_support::{
    DriverArgs, DriverKind, DriverSetup, RawPublisher, Shutdown, Summary, driver_node_name, join,
    logging,
};
use trackbus_vrpn::{Client, ClientConfig, PoseSample, Sink, Stats};

/// Reads one device of a VRPN tracker server and publishes the pose of each
/// of its sensors on the trackbus (sensor n of the tracker is sensor n of the
/// device).
///
/// Connects like a VRPN client: by default with a UDP "lob" that makes the
/// server call back over TCP and then send poses over UDP; with `tcp://` (or
/// --prefer-tcp) over one TCP connection. Answers pings, pings the server,
/// and reconnects with backoff whenever the server goes away or breaks the
/// protocol. Options come from `[devices.<id>.vrpn]` of the lab file; the
/// options below override them.
#[derive(Debug, clap::Parser)]
#[command(name = "trackbus-vrpn", version, verbatim_doc_comment)]
#[command(after_help = "Examples:\n  \
    trackbus-vrpn --device-id optitrack --tracker Rigid0@10.0.0.5\n  \
    trackbus-vrpn --device-id wand --tracker Wand@tcp://tracker-pc:3883 --sensors 0,1\n  \
    trackbus-vrpn --config lab.toml --device-id optitrack --check")]
pub struct Args {
    #[command(flatten)]
    pub driver: DriverArgs,
    /// The VRPN device to read: DEVICE@HOST[:PORT] for VRPN's default UDP
    /// mode, DEVICE@tcp://HOST[:PORT] for TCP only; the port defaults to
    /// 3883. Overrides `tracker` of the lab file
    #[arg(long, value_name = "DEVICE@HOST[:PORT]")]
    pub tracker: Option<String>,
    /// Connect in TCP-only mode even when the address does not say tcp://
    /// (for servers behind NAT or a firewall that drops UDP)
    #[arg(long)]
    pub prefer_tcp: bool,
    /// Publish only these sensors, comma-separated [default: every sensor
    /// the server reports]
    #[arg(long, value_delimiter = ',', value_name = "N,N,...")]
    pub sensors: Option<Vec<u16>>,
    /// UDP mode: local IPv4 address of the interface the server calls back
    /// to and sends UDP to [default: the address that routes to the server]
    #[arg(long, value_name = "IPV4")]
    pub bind: Option<Ipv4Addr>,
    /// How long one connection attempt may take, ms [default: 3000]
    #[arg(long, value_name = "MS")]
    pub connect_timeout_ms: Option<u64>,
    /// First reconnect delay, ms; doubles after each failed attempt
    /// [default: 250]
    #[arg(long, value_name = "MS")]
    pub retry_initial_ms: Option<u64>,
    /// Longest reconnect delay, ms [default: 8000]
    #[arg(long, value_name = "MS")]
    pub retry_max_ms: Option<u64>,
    /// How often to ping the server, ms [default: 1000]
    #[arg(long, value_name = "MS")]
    pub ping_interval_ms: Option<u64>,
    /// Drop the connection and reconnect after this long without any
    /// message (a live server answers every ping), ms [default: 5000]
    #[arg(long, value_name = "MS")]
    pub stall_timeout_ms: Option<u64>,
    /// UDP mode: hold the poses of the first this-many ms after connecting
    /// and publish them in time order (the server's first poses come over
    /// TCP, later ones over UDP and may overtake them); 0 = off [default: 50]
    #[arg(long, value_name = "MS")]
    pub startup_reorder_ms: Option<u64>,
    /// Check the options and the lab file, print the effective VRPN options
    /// as TOML, and exit
    #[arg(long)]
    pub check: bool,
}

/// The VRPN options: the lab file's table, then the command line.
fn options(args: &Args, setup: &DriverSetup) -> anyhow::Result<VrpnOptions> {
    let from_lab = setup
        .device
        .as_ref()
        .and_then(|d| d.config.vrpn.as_ref())
        .map(|o| o.get_ref().clone());
    let mut o = match (from_lab, &args.tracker) {
        (Some(mut o), Some(t)) => {
            o.tracker = t.clone();
            o
        }
        (Some(o), None) => o,
        (None, Some(t)) => VrpnOptions::new(t.clone()),
        (None, None) => bail!(
            "no VRPN device given: pass --tracker DEVICE@HOST[:PORT], or --config LAB.TOML \
             with a [devices.{}.vrpn] table",
            setup.device_id
        ),
    };
    o.prefer_tcp |= args.prefer_tcp;
    if let Some(s) = &args.sensors {
        o.sensors = Some(s.clone());
    }
    if let Some(b) = args.bind {
        o.bind = Some(b);
    }
    let ms = [
        (args.connect_timeout_ms, &mut o.connect_timeout_ms),
        (args.retry_initial_ms, &mut o.retry_initial_ms),
        (args.retry_max_ms, &mut o.retry_max_ms),
        (args.ping_interval_ms, &mut o.ping_interval_ms),
        (args.stall_timeout_ms, &mut o.stall_timeout_ms),
        (args.startup_reorder_ms, &mut o.startup_reorder_ms),
    ];
    for (given, field) in ms {
        if let Some(v) = given {
            *field = v;
        }
    }
    let problems = o.problems();
    if !problems.is_empty() {
        bail!("invalid VRPN options:\n  {}", problems.join("\n  "));
    }
    Ok(o)
}

/// Runs the driver until SIGINT/SIGTERM.
pub fn run(args: Args) -> anyhow::Result<()> {
    let setup = args
        .driver
        .setup(DriverKind::Vrpn)
        .context("invalid driver options")?;
    let opts = options(&args, &setup)?;
    let cfg = ClientConfig::from_options(&opts).context("invalid VRPN tracker address")?;
    let period_nanos = match setup.rate_hz {
        Some(_) => {
            let r = setup
                .rate_in(0.1, 10_000.0, 0.0)
                .context("invalid --rate / rate_hz")?;
            (1e9 / r).round() as u64
        }
        None => 0,
    };
    if args.check {
        let text = toml::to_string(&opts).context("cannot print the options")?;
        println!(
            "# device {} on bus {}: {} in {} mode, {}\n{text}",
            setup.device_id,
            setup.bus.as_str(),
            cfg.address,
            cfg.address.transport.as_str(),
            match setup.rate_hz {
                Some(r) => format!("expected rate {r} Hz"),
                None => "rate not announced".to_owned(),
            }
        );
        return Ok(());
    }

    let span = logging::init(
        "vrpn",
        Some(setup.device_id.as_str()),
        args.driver.log_format,
    );
    let _entered = span.entered();
    let shutdown = Shutdown::install().context("cannot install the SIGINT/SIGTERM handler")?;
    let node = join::<ipc::Service>(&setup.bus, &driver_node_name(&setup.device_id))
        .context("cannot join the bus")?;
    tracing::info!(
        bus = setup.bus.as_str(),
        server = %cfg.address,
        mode = cfg.address.transport.as_str(),
        "starting"
    );
    let publisher =
        match RawPublisher::open(&node, &setup.bus, setup.device_id, period_nanos, &shutdown) {
            Ok(p) => p,
            Err(OpenRawError::Stopped) => return Ok(()),
            Err(e) => return Err(e).context("cannot publish on the bus"),
        };
    let mut sink = BusSink::new(publisher);
    let mut client = Client::new(cfg);
    client.run(&mut sink, &shutdown);
    let excess = client.stats().excess.clone().take();
    sink.line(None, client.stats(), excess, "stopped");
    Ok(())
}

/// Totals at the previous summary line, for per-window figures.
#[derive(Debug, Default, Clone, Copy)]
struct Previous {
    poses: u64,
    poses_udp: u64,
    velocity: u64,
}

/// Publishes every pose on `<bus>/v1/raw` and logs the summary line.
struct BusSink {
    publisher: RawPublisher<ipc::Service>,
    summary: Summary,
    window_start: Instant,
    window_sensors: u64,
    previous: Previous,
    warned_publish: bool,
}

impl BusSink {
    fn new(publisher: RawPublisher<ipc::Service>) -> Self {
        Self {
            publisher,
            summary: Summary::new(std::time::Duration::from_secs(1)),
            window_start: Instant::now(),
            window_sensors: 0,
            previous: Previous::default(),
            warned_publish: false,
        }
    }

    /// The summary line. `rate` is the publish rate of the window, when
    /// known; `excess` the clock-mapping quality of the window (p50, max µs).
    fn line(&mut self, rate: Option<f64>, stats: &Stats, excess: Option<(u32, u32)>, msg: &str) {
        let secs = self.window_start.elapsed().as_secs_f64().max(1e-3);
        let window_poses = stats.poses - self.previous.poses;
        let window_udp = stats.poses_udp - self.previous.poses_udp;
        // Numbers stay numbers in the JSON log (a field that is unknown in
        // this window is left out, not written as "-").
        let round1 = |x: f64| (x * 10.0).round() / 10.0;
        let udp_pct =
            (window_poses > 0).then(|| (100.0 * window_udp as f64 / window_poses as f64).round());
        let vel_hz = (stats.velocity - self.previous.velocity) as f64 / secs;
        let rate = rate.unwrap_or(window_poses as f64 / secs);
        let (p50, max) = (excess.map(|e| e.0), excess.map(|e| e.1));
        let rtt = stats.rtt_nanos.map(|r| (r as f64 / 1e4).round() / 100.0);
        let c = self.publisher.counters();
        let lost_on_bus = self.publisher.lost_on_bus();
        tracing::info!(
            lost_on_bus,
            link = stats.link.as_str(),
            rate_hz = round1(rate),
            sensors = self.window_sensors.count_ones(),
            published = c.published,
            publish_failed = c.failed,
            errors = stats.errors,
            resyncs = stats.resyncs,
            reconnects = stats.reconnects,
            failed_attempts = stats.failed_attempts,
            late = stats.late,
            invalid = stats.invalid,
            filtered = stats.filtered,
            foreign = stats.foreign_datagrams,
            udp_pct,
            vel_hz = round1(vel_hz),
            rtt_ms = rtt,
            clock_excess_p50_us = p50,
            clock_excess_max_us = max,
            "{msg}"
        );
        self.previous = Previous {
            poses: stats.poses,
            poses_udp: stats.poses_udp,
            velocity: stats.velocity,
        };
        self.window_start = Instant::now();
        self.window_sensors = 0;
    }
}

impl Sink for BusSink {
    #[inline]
    fn pose(&mut self, s: &PoseSample) {
        let sample = RawSample::new(s.sensor, Measurement::Pose(s.pose));
        match self.publisher.publish_deferred(s.stamps, &sample) {
            Ok(_) => self.summary.count(),
            Err(e) => {
                if !self.warned_publish {
                    tracing::warn!(error = %e, "cannot publish a sample (further failures are only counted)");
                    self.warned_publish = true;
                }
            }
        }
        if s.sensor < 64 {
            self.window_sensors |= 1 << s.sensor;
        }
    }

    fn flush(&mut self) {
        self.publisher.wake();
    }

    fn tick(&mut self, stats: &mut Stats) {
        if let Some(rate) = self.summary.due() {
            let excess = stats.excess.take();
            self.line(Some(rate), stats, excess, "summary");
        }
    }
}
