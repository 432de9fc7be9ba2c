//! `trackbus-blob`: the IR blob camera driver, one process per camera.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::ipc;
use trackbus_blob::driver::{FrameProcessor, Outcome, device_status, lost_reason};
use trackbus_blob::frame::GrayFrame;
use trackbus_blob::sim::{SimCamera, SimTruth};
use trackbus_blob::source::{FilesSource, FrameSource, SimSource, SourceError};
use trackbus_blob::v4l2::V4l2Source;
use trackbus_schema::{
    Blob, Blobs, MAX_BLOBS, Measurement, Pose6, RawHeader, RawSample, now_nanos,
};
use trackbus_support::lab::blob::{BlobOptions, FrameSource as SourceKind};
use trackbus_support::{
    DriverArgs, DriverKind, RawPublisher, Shutdown, Stamps, Summary, driver_node_name, join,
    logging,
};

/// IR blob camera driver: finds the bright spots of IR LEDs in camera
/// frames (threshold, removal of small blobs, hole filling, connected
/// components, intensity-weighted sub-pixel centres, blob count), keeps
/// each LED's identity from frame to frame, and publishes the LED centres
/// in pixels with each frame's exposure time as raw `blobs` samples.
///
/// Frames come from a V4L2 camera, a directory of PGM/PNG images, or the
/// simulated camera (which also publishes the ground truth on
/// BUS/v1/truth/DEVICE-ID), as the lab file's [devices.<ID>.blob] table
/// says (--config); without a lab file the simulated camera runs. Frames
/// with the wrong number of blobs are counted (too few / too many in the
/// summary line) and not published. See docs/blob.md.
#[derive(Debug, Parser)]
#[command(name = "trackbus-blob", version)]
struct Args {
    #[command(flatten)]
    driver: DriverArgs,
    /// Check the options, print the effective settings, and exit without
    /// opening the camera or joining the bus
    #[arg(long)]
    check: bool,
    /// Random seed of the simulated camera, overriding the lab's `seed`
    /// (0 = from the clock)
    #[arg(long)]
    seed: Option<u64>,
}

const MIN_RATE_HZ: f64 = 1.0;
const MAX_RATE_HZ: f64 = 1000.0;
const DEFAULT_RATE_HZ: f64 = 60.0;

fn main() -> ExitCode {
    let args = Args::parse();
    let span = logging::init("blob", Some(&args.driver.device_id), args.driver.log_format);
    let _enter = span.enter();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            trackbus_support::errln!("trackbus-blob: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args
        .driver
        .setup(DriverKind::Blob)
        .context("invalid options")?;
    let rate_hz = setup
        .rate_in(MIN_RATE_HZ, MAX_RATE_HZ, DEFAULT_RATE_HZ)
        .context("invalid options")?;
    let options: BlobOptions = setup
        .device
        .as_ref()
        .map(|d| d.config.blob_options())
        .unwrap_or_default();
    if let Some(problem) = options.problems().into_iter().next() {
        anyhow::bail!("invalid blob options: {problem}");
    }
    let base_dir = setup
        .lab
        .as_ref()
        .map(|l| l.base_dir())
        .unwrap_or_else(|| ".".into());
    if args.check {
        trackbus_support::outln!(
            "device {} source {} at {rate_hz} Hz: {} LEDs, threshold {}, blobs {}..{} px, fill holes {}, centroid {:?}, max jump {} px, track timeout {} ms",
            setup.device_id,
            options.source.as_str(),
            options.leds,
            options.threshold,
            options.min_area_px,
            options.max_area_px,
            options.fill_holes,
            options.centroid,
            options.max_jump_px,
            options.track_timeout_ms
        );
        return Ok(());
    }
    let mut source: Box<dyn FrameSource> = match options.source {
        SourceKind::Sim => {
            let sim = options.sim.clone().unwrap_or_default();
            let seed = match args.seed.unwrap_or(sim.seed) {
                0 => now_nanos(),
                s => s,
            };
            let camera = SimCamera::new(&sim, &base_dir, seed)
                .context("cannot build the simulated camera")?;
            Box::new(SimSource::new(camera, &sim, rate_hz))
        }
        SourceKind::Files => {
            let files = options
                .files
                .as_ref()
                .context("source = \"files\" needs a [files] table")?;
            Box::new(
                FilesSource::new(files, &base_dir, rate_hz).map_err(|e| anyhow::anyhow!("{e}"))?,
            )
        }
        SourceKind::V4l2 => Box::new(V4l2Source::new(
            &options.v4l2.clone().unwrap_or_default(),
            rate_hz,
        )),
    };
    let is_sim = options.source == SourceKind::Sim;

    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let node = join::<ipc::Service>(&setup.bus, &driver_node_name(&setup.device_id))?;
    let mut publisher = RawPublisher::open(
        &node,
        &setup.bus,
        setup.device_id,
        source.period_nanos(),
        &shutdown,
    )
    .with_context(|| format!("cannot publish on bus {}", setup.bus))?;
    let truth = if is_sim {
        Some(trackbus_support::publish::open_truth(
            &node,
            &setup.bus,
            &setup.device_id,
        )?)
    } else {
        None
    };
    tracing::info!(
        bus = %setup.bus,
        rate_hz,
        source = %source.describe(),
        session = publisher.session(),
        "publishing on the bus"
    );

    let mut processor = FrameProcessor::new(&options);
    let mut frame = GrayFrame::default();
    let mut summary = Summary::new(Duration::from_secs(1));
    let mut cost = Vec::<u32>::with_capacity(1024);
    let mut bad_frames = 0u64;
    loop {
        let captured = match source.next(&mut frame, &shutdown) {
            Ok(Some(c)) => c,
            Ok(None) => break,
            Err(SourceError::BadFrame(e)) => {
                bad_frames += 1;
                let detail = std::error::Error::source(&e)
                    .map(|s| format!(": {s}"))
                    .unwrap_or_default();
                tracing::warn!("skipping a frame: {e}{detail}");
                continue;
            }
            Err(e) => return Err(anyhow::anyhow!("{e}")),
        };
        let started = std::time::Instant::now();
        let outcome = processor.process(&frame, captured.t_sample_nanos);
        cost.push(started.elapsed().as_micros().min(u128::from(u32::MAX)) as u32);
        let stamps = Stamps {
            t_sample_nanos: captured.t_sample_nanos,
            t_read_nanos: captured.t_read_nanos,
            transit_nanos: 0,
            t_device_nanos: captured.t_device_nanos,
        };
        let seq = publisher.next_seq();
        match outcome {
            Outcome::Good {
                blobs,
                assigned,
                refused_before,
            } => {
                if let Some(why) = lost_reason(assigned) {
                    tracing::info!("LED identities assigned afresh (LED 0 = leftmost): {why}");
                }
                let mut sample = RawSample::new(options.sensor, Measurement::Blobs(blobs));
                sample.device_status = device_status(refused_before);
                match publisher.publish(stamps, &sample) {
                    Ok(_) => summary.count(),
                    Err(e) => tracing::debug!("{e}"),
                }
            }
            // Counted by the processor, reported in the summary.
            Outcome::TooFew { .. } | Outcome::TooMany { .. } | Outcome::Overloaded => {}
        }
        if let (Some(truth_pub), Some(t)) = (&truth, &captured.truth) {
            publish_truth(
                truth_pub,
                &publisher,
                setup.device_id,
                seq,
                stamps,
                t,
                &frame,
            );
        }
        if let Some(rate) = summary.due() {
            let c = processor.counters();
            cost.sort_unstable();
            let pct = |p: f64| {
                cost.get(((cost.len() as f64 - 1.0) * p) as usize)
                    .copied()
                    .unwrap_or(0)
            };
            tracing::info!(
                rate_hz = (rate * 10.0).round() / 10.0,
                frames = c.frames,
                published = publisher.counters().published,
                too_few = c.too_few,
                too_many = c.too_many,
                overexposed = c.overloaded,
                reacquired = c.reacquired,
                bad_files = bad_frames,
                pipeline_p50_us = pct(0.5),
                pipeline_p99_us = pct(0.99),
                lost_on_bus = publisher.lost_on_bus(),
                "summary"
            );
            cost.clear();
        }
    }
    let c = processor.counters();
    tracing::info!(
        frames = c.frames,
        published = publisher.counters().published,
        too_few = c.too_few,
        too_many = c.too_many,
        "stopping"
    );
    Ok(())
}

type TruthPublisher = trackbus_support::publish::TruthPublisher<ipc::Service>;

/// Two truth samples per frame, with the frame's sample time (match them
/// by `t_sample_nanos`) and the sequence number its sample has (a refused
/// frame uses none: its truth carries the next one): sensor 0 the hand's
/// pose (display coordinates), sensor 1 the exact LED projections in the
/// model's LED order (`intensity` 1 seen, 0 hidden or off the image).
fn publish_truth(
    truth: &TruthPublisher,
    raw: &RawPublisher<ipc::Service>,
    device: trackbus_schema::Name,
    seq: u64,
    stamps: Stamps,
    t: &SimTruth,
    frame: &GrayFrame,
) {
    let mut blobs = Blobs {
        image_w_px: frame.width() as u16,
        image_h_px: frame.height() as u16,
        count: t.count.min(MAX_BLOBS) as u16,
        reserved: 0,
        blobs: [Blob::default(); MAX_BLOBS],
    };
    for i in 0..t.count.min(MAX_BLOBS) {
        if let Some(p) = t.projected[i] {
            blobs.blobs[i] = Blob {
                u_px: p[0] as f32,
                v_px: p[1] as f32,
                size_px: (2.0 * t.radius_px[i]) as f32,
                intensity: if t.leds[i].is_some() { 1.0 } else { 0.0 },
            };
        }
    }
    for (sensor, m) in [
        (0u16, Measurement::Pose(Pose6::from_isometry(&t.hand))),
        (1u16, Measurement::Blobs(blobs)),
    ] {
        let Ok(mut chunk) = truth.loan_uninit() else {
            return;
        };
        let h = chunk.user_header_mut();
        *h = RawHeader::new(device);
        h.session = raw.session();
        h.seq = seq;
        h.t_sample_nanos = stamps.t_sample_nanos;
        h.t_read_nanos = stamps.t_read_nanos;
        h.t_publish_nanos = now_nanos();
        h.driver_pid = std::process::id();
        let chunk = chunk.write_payload(RawSample::new(sensor, m));
        // Ground truth is best effort: nobody may be listening.
        let _ = chunk.send();
    }
}
