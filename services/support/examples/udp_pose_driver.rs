//! A driver of your own, complete: it receives pose lines over UDP from a
//! program that knows the device (a vendor SDK's sample, a script) and
//! publishes them as raw samples, with the same stamps, sequence numbers and
//! session handling as the drivers trackbus ships.
//!
//! Each datagram is one line, `SENSOR X Y Z QW QX QY QZ`: the sensor index,
//! the position in metres and the orientation as a unit quaternion, in the
//! tracker's own frame (registration turns it into display coordinates).
//!
//! Run it from a lab file (`driver = "exec"`; docs/writing-a-driver.md):
//!
//! ```toml
//! [devices.my-tracker]
//! driver = "exec"
//! command = "target/debug/examples/udp_pose_driver"
//! args = ["--listen", "127.0.0.1:5005"]
//! rate_hz = 100
//! ```
//!
//! and send it a pose: `echo "0 0.1 0.2 0.5 1 0 0 0" > /dev/udp/127.0.0.1/5005`.
use std::net::UdpSocket;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::ipc;
use trackbus_schema::{Measurement, Pose6, RawSample};
use trackbus_support::lab::DriverKind;
use trackbus_support::{
    DriverArgs, RawPublisher, Shutdown, Stamps, Summary, driver_node_name, join, logging,
};

/// Publishes poses received as text lines over UDP on a trackbus.
#[derive(Debug, Parser)]
#[command(name = "udp_pose_driver")]
struct Args {
    /// The standard options: --bus, --device-id, --config, --rate, --log-format
    #[command(flatten)]
    driver: DriverArgs,
    /// UDP address to receive "SENSOR X Y Z QW QX QY QZ" lines on
    #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:5005")]
    listen: String,
}

fn main() -> ExitCode {
    let args = Args::parse();
    // One root span per process; `trackbus up` reads the JSON lines it writes.
    let span = logging::init(
        "udp-pose",
        Some(&args.driver.device_id),
        args.driver.log_format,
    );
    let _enter = span.enter();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // The launcher shows the last error line of a driver that exited.
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    // Validates --device-id, reads [devices.<id>] of --config, picks the bus.
    let setup = args.driver.setup(DriverKind::Exec)?;
    // The period announced with every sample: the fusion service marks the
    // device stale after two periods without a sample. 0 = irregular.
    let period_nanos = setup.rate_hz.map_or(0, |hz| (1e9 / hz) as u64);
    let socket = UdpSocket::bind(&args.listen)
        .with_context(|| format!("cannot listen on UDP {}", args.listen))?;
    // Wake up now and then to notice a stop even when nothing arrives.
    socket.set_read_timeout(Some(Duration::from_millis(100)))?;

    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let node = join::<ipc::Service>(&setup.bus, &driver_node_name(&setup.device_id))?;
    // Waits for the fusion service if it is not up yet; a new session each start.
    let mut publisher =
        RawPublisher::open(&node, &setup.bus, setup.device_id, period_nanos, &shutdown)
            .with_context(|| format!("cannot publish on bus {}", setup.bus))?;
    tracing::info!(listen = %args.listen, session = publisher.session(), "streaming");

    let mut summary = Summary::new(Duration::from_secs(1));
    let mut bad_lines = 0u64;
    let mut buf = [0u8; 512];
    while !shutdown.requested() {
        let n = match socket.recv(&mut buf) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                0
            }
            Err(e) => return Err(e).context("UDP receive failed"),
        };
        if n > 0 {
            // Stamped on arrival: this device sends no time of its own.
            let stamps = Stamps::now();
            match parse(&buf[..n]) {
                // The sequence number is taken even if the bus refuses the
                // sample, so the fusion service counts the loss.
                Some(sample) => match publisher.publish(stamps, &sample) {
                    Ok(_) => summary.count(),
                    Err(e) => tracing::debug!("{e}"),
                },
                // Untrusted input: count it, never publish it.
                None => bad_lines += 1,
            }
        }
        if let Some(rate) = summary.due() {
            let c = publisher.counters();
            tracing::info!(
                rate_hz = (rate * 10.0).round() / 10.0,
                published = c.published,
                publish_failed = c.failed,
                bad_lines,
                "summary"
            );
        }
    }
    tracing::info!(published = publisher.counters().published, "stopping");
    Ok(())
}

/// One line, `SENSOR X Y Z QW QX QY QZ`; `None` unless every number is
/// finite, the position within 100 m and the quaternion of unit length.
fn parse(datagram: &[u8]) -> Option<RawSample> {
    let text = std::str::from_utf8(datagram).ok()?;
    let mut fields = text.split_ascii_whitespace();
    let sensor: u16 = fields.next()?.parse().ok().filter(|s| *s < 32)?;
    let mut v = [0.0f64; 7];
    for x in &mut v {
        *x = fields
            .next()?
            .parse()
            .ok()
            .filter(|x: &f64| x.is_finite())?;
    }
    if fields.next().is_some() {
        return None;
    }
    let (pos_m, wxyz) = ([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]]);
    let norm = wxyz.iter().map(|q| q * q).sum::<f64>().sqrt();
    if pos_m.iter().any(|p| p.abs() > 100.0) || (norm - 1.0).abs() > 1e-3 {
        return None;
    }
    Some(RawSample::new(
        sensor,
        Measurement::Pose(Pose6 { pos_m, wxyz }),
    ))
}
