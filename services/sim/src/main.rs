//! `trackbus-sim`: a simulated 6-DOF tracker, one process per device.
//!
//! Publishes the sensors' poses, in the simulated tracker's own frame and
//! with its noise, on `<bus>/v1/raw` under `--device-id`, and the exact pose
//! of every tracked body on `<bus>/v1/truth/<device-id>`, so accuracy can be
//! measured end to end.

mod imu;
mod model;

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::ipc;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trackbus_schema::{Measurement, Pose6, RawHeader, RawSample, now_nanos};
use trackbus_support::lab::{DriverKind, SimOptions};
use trackbus_support::{
    DriverArgs, Pacer, RawPublisher, Shutdown, Stamps, Summary, driver_node_name, join, logging,
};

use crate::model::TrackerModel;

/// A simulated 6-DOF tracker: a real model of a tracking device (several
/// sensors on trajectories, Gaussian noise, quantisation, dropouts, latency,
/// its own frame offset from the display), publishing on a trackbus.
///
/// With an `[devices.<id>.sim.imu]` table its sensors are simulated MARG
/// IMUs instead: raw gyroscope, accelerometer and magnetometer samples of
/// the same motion (bias, noise, a dipped magnetic field, dropouts), for the
/// fusion service's Madgwick filter.
///
/// Its options come from `[devices.<id>.sim]` in the lab file given with
/// --config; without one it runs one sensor on a figure-eight. Ground truth
/// is published on BUS/v1/truth/DEVICE-ID.
#[derive(Debug, Parser)]
#[command(name = "trackbus-sim", version)]
struct Args {
    #[command(flatten)]
    driver: DriverArgs,
    /// Random seed, overriding the lab's `seed` (0 = from the clock)
    #[arg(long)]
    seed: Option<u64>,
}

const MIN_RATE_HZ: f64 = 1.0;
const MAX_RATE_HZ: f64 = 2000.0;
const DEFAULT_RATE_HZ: f64 = 100.0;

fn main() -> ExitCode {
    let args = Args::parse();
    let span = logging::init("sim", Some(&args.driver.device_id), args.driver.log_format);
    let _enter = span.enter();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            trackbus_support::errln!("trackbus-sim: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args.driver.setup(DriverKind::Sim)?;
    let rate_hz = setup.rate_in(MIN_RATE_HZ, MAX_RATE_HZ, DEFAULT_RATE_HZ)?;
    let options: SimOptions = setup
        .device
        .as_ref()
        .map(|d| d.config.sim_options())
        .unwrap_or_default();
    if let Some(problem) = options.problems().into_iter().next() {
        anyhow::bail!("invalid sim options: {problem}");
    }
    let seed = match args.seed.unwrap_or(options.seed) {
        0 => now_nanos(),
        s => s,
    };
    let base_dir = setup
        .lab
        .as_ref()
        .map(|l| l.base_dir())
        .unwrap_or_else(|| ".".into());
    let mut model =
        TrackerModel::new(&options, &base_dir, seed).context("cannot build the tracker model")?;
    let mut faults = StdRng::seed_from_u64(seed ^ 0x5eed);
    // With an [imu] table the sensors are simulated MARG IMUs.
    let mut imus = options
        .imu
        .as_ref()
        .map(|i| imu::SimulatedImus::new(i, seed, model.sensor_count()));

    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let node = join::<ipc::Service>(&setup.bus, &driver_node_name(&setup.device_id))?;
    let period_nanos = Pacer::new(rate_hz).period_nanos();
    let mut publisher =
        RawPublisher::open(&node, &setup.bus, setup.device_id, period_nanos, &shutdown)
            .with_context(|| format!("cannot publish on bus {}", setup.bus))?;
    let truth = trackbus_support::publish::open_truth(&node, &setup.bus, &setup.device_id)?;
    let device = setup.device_id;
    tracing::info!(
        bus = %setup.bus,
        rate_hz,
        sensors = model.sensor_count(),
        seed,
        session = publisher.session(),
        "streaming"
    );

    let latency_nanos = (options.latency_ms * 1e6) as u64;
    let start = now_nanos();
    let mut pacer = Pacer::new(rate_hz);
    let mut summary = Summary::new(Duration::from_secs(1));
    let mut faults_injected = 0u64;
    let mut sample_index = 0u64;
    // Ground truth of the tick's samples, published after the wake-up so
    // the fusion service is not kept waiting for it (issue 13).
    let mut truths = Vec::with_capacity(model.sensor_count());
    // Once: `std::process::id()` is a system call each time.
    let pid = std::process::id();
    while pacer.wait(&shutdown) {
        let t_read = now_nanos();
        let t_sample = t_read.saturating_sub(latency_nanos).max(start);
        // Motion time: from this process's start, or from CLOCK_MONOTONIC
        // (time_base = "monotonic") so other simulated devices agree.
        let t_s = options
            .time_base
            .motion_time_s(t_sample, start, options.epoch_s);
        for sensor in 0..model.sensor_count() {
            let m = model.measure(sensor, t_s);
            sample_index += 1;
            if options.dropout > 0.0 && faults.random::<f64>() < options.dropout {
                publisher.skip(1);
                continue;
            }
            let mut pose = Pose6::from_isometry(&m.measured);
            if options.nan_every > 0 && sample_index.is_multiple_of(options.nan_every) {
                pose.pos_m[0] = f64::NAN;
                faults_injected += 1;
            } else if options.non_unit_every > 0
                && sample_index.is_multiple_of(options.non_unit_every)
            {
                pose.wxyz = pose.wxyz.map(|v| v * 2.0);
                faults_injected += 1;
            }
            let stamps = Stamps {
                t_sample_nanos: t_sample,
                t_read_nanos: t_read,
                transit_nanos: 0,
                t_device_nanos: t_sample - start,
            };
            let measurement = match &mut imus {
                Some(imus) => {
                    let mut marg = imus.sample(sensor, t_s, &m.exact.rotation);
                    // The NaN fault of a tracker lands in the gyro of an IMU.
                    if pose.pos_m[0].is_nan() {
                        marg.gyro_rad_s[0] = f64::NAN;
                    }
                    Measurement::Marg(marg)
                }
                None => Measurement::Pose(pose),
            };
            let sample = RawSample::new(sensor as u16, measurement);
            match publisher.publish_deferred(stamps, &sample) {
                Ok(seq) => {
                    summary.count();
                    truths.push((seq, stamps, sensor, m.truth));
                }
                Err(e) => tracing::debug!("{e}"),
            }
        }
        // All sensors of one tick were sampled together: one wake-up.
        publisher.wake();
        for (seq, stamps, sensor, pose) in truths.drain(..) {
            publish_truth(
                &truth,
                &publisher,
                (device, pid),
                seq,
                stamps,
                sensor,
                &pose,
            );
        }
        if let Some(rate) = summary.due() {
            let c = publisher.counters();
            tracing::info!(
                rate_hz = (rate * 10.0).round() / 10.0,
                lost_on_bus = publisher.lost_on_bus(),
                published = c.published,
                failed = c.failed,
                dropouts = c.skipped,
                faults = faults_injected,
                late_cycles = pacer.late,
                "summary"
            );
        }
    }
    tracing::info!(published = publisher.counters().published, "stopping");
    Ok(())
}

type TruthPublisher = trackbus_support::publish::TruthPublisher<ipc::Service>;

fn publish_truth(
    truth: &TruthPublisher,
    raw: &RawPublisher<ipc::Service>,
    (device, pid): (trackbus_schema::Name, u32),
    seq: u64,
    stamps: Stamps,
    sensor: usize,
    pose: &nalgebra::Isometry3<f64>,
) {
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
    h.driver_pid = pid;
    let chunk = chunk.write_payload(RawSample::new(
        sensor as u16,
        Measurement::Pose(Pose6::from_isometry(pose)),
    ));
    // Ground truth is best effort: nobody may be listening.
    let _ = chunk.send();
}
