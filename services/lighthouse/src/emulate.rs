//! `trackbus-lighthouse emulate-board`: the timing board, emulated on a
//! pseudo-terminal. It runs the simulated base station of the lab's
//! `[devices.<id>.lighthouse.sim]` table (or the defaults) in real time and
//! writes what a board would: an INFO frame every second, and per sweep its
//! SYNC, HIT and END frames, when the sweep is over. On request it damages
//! the line the ways a real one fails: garbage between frames, frames cut
//! short, flipped bytes, stalls in the middle of a frame.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trackbus_lighthouse::angles::SweepConvention;
use trackbus_lighthouse::driver::sleep_until;
use trackbus_lighthouse::layout;
use trackbus_lighthouse::station::{self, StationModel};
use trackbus_lighthouse::wire::{FRAME_LEN, Frame, VERSION};
use trackbus_schema::now_nanos;
use trackbus_support::{LogFormat, Shutdown};

/// Emulates the timing board on a pseudo-terminal: a simulated base station
/// and photodiode body, framed as docs/lighthouse.md specifies, in real
/// time. The driver reads it like the real board (`port = LINK`).
#[derive(Debug, clap::Parser)]
#[command(name = "trackbus-lighthouse emulate-board", version)]
pub struct EmulateCli {
    /// Where to put the symlink to the pseudo-terminal (the driver's `port`)
    #[arg(long, value_name = "PATH")]
    pub link: PathBuf,
    /// Lab file whose [devices.<ID>.lighthouse] table (layout, rotor,
    /// conventions, sim) the board follows
    #[arg(long, value_name = "LAB.TOML", requires = "device_id")]
    pub config: Option<PathBuf>,
    /// The device in the lab file
    #[arg(long, value_name = "ID")]
    pub device_id: Option<String>,
    /// After every Nth sweep, write 1 to 40 random bytes (0 = never)
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub garbage_every: u64,
    /// In every Nth sweep, cut one frame short (0 = never)
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub truncate_every: u64,
    /// In every Nth sweep, flip a byte of one frame (0 = never)
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub corrupt_every: u64,
    /// After every Nth sweep, stop in the middle of a frame for --stall-ms
    /// (0 = never)
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub stall_every: u64,
    /// Length of a stall, ms
    #[arg(long, value_name = "MS", default_value_t = 60)]
    pub stall_ms: u64,
    /// Stop after this many seconds (0 = run until stopped)
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0)]
    pub seconds: f64,
    /// Random seed of the damage (0 = from the clock)
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Log line format on stderr
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// A pseudo-terminal: the emulator writes the master; the driver opens the
/// slave's path (through the link).
struct Pty {
    master: OwnedFd,
    _slave: OwnedFd,
    path: PathBuf,
}

fn openpty() -> anyhow::Result<Pty> {
    let mut master = -1;
    let mut slave = -1;
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: valid out-pointers and a buffer large enough for a pts path.
    let r = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error()).context("cannot open a pseudo-terminal");
    }
    // SAFETY: openpty returned two fresh descriptors we now own.
    let (master, slave) = unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
    // SAFETY: `name` was NUL-terminated by openpty.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    // Raw mode (no echo, no line editing), and a master that never blocks.
    // SAFETY: valid terminal descriptors and a termios to fill.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        libc::tcgetattr(slave.as_raw_fd(), &mut t);
        libc::cfmakeraw(&mut t);
        libc::tcsetattr(slave.as_raw_fd(), libc::TCSANOW, &t);
        let flags = libc::fcntl(master.as_raw_fd(), libc::F_GETFL);
        libc::fcntl(master.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK);
    }
    Ok(Pty {
        master,
        _slave: slave,
        path: PathBuf::from(path),
    })
}

/// Writes `b`, waiting a little while the pty is full; the bytes that did
/// not fit (nobody reads) are counted as dropped.
fn write_all(fd: &OwnedFd, mut b: &[u8]) -> usize {
    let deadline = Instant::now() + Duration::from_millis(100);
    while !b.is_empty() {
        // SAFETY: writing from a valid buffer to a descriptor we own.
        let n = unsafe { libc::write(fd.as_raw_fd(), b.as_ptr().cast(), b.len()) };
        if n > 0 {
            b = &b[n as usize..];
        } else if Instant::now() > deadline {
            return b.len();
        } else {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    0
}

/// What the emulator did, reported when it stops.
#[derive(Debug, Default)]
struct Injected {
    sweeps: u64,
    frames: u64,
    garbage: u64,
    truncated: u64,
    corrupted: u64,
    stalls: u64,
    dropped_bytes: u64,
}

pub fn run(cli: &EmulateCli) -> anyhow::Result<()> {
    let (options, base_dir) = crate::lab_options(cli.config.as_deref(), cli.device_id.as_deref())?;
    let options = options.unwrap_or_default();
    let sim = options.sim_or_default();
    if let Some(p) = sim.problems().into_iter().next() {
        bail!("invalid lighthouse sim options: {p}");
    }
    let mut sim_only = options.clone();
    sim_only.source = trackbus_support::lab::lighthouse::LighthouseSource::Sim;
    let photodiodes = layout::of_options(&sim_only, &base_dir)?;
    let conv = SweepConvention::of(&options);
    let seed = match sim.seed {
        0 => now_nanos(),
        s => s,
    };
    let mut model = StationModel::new(
        &sim,
        &photodiodes,
        conv,
        options.angle_model,
        &base_dir,
        seed,
    )
    .context("cannot build the simulated base station")?;
    let mut rng = StdRng::seed_from_u64(if cli.seed == 0 { now_nanos() } else { cli.seed });
    let tick_hz = options.tick_hz;
    let pty = openpty()?;
    let _ = std::fs::remove_file(&cli.link);
    std::os::unix::fs::symlink(&pty.path, &cli.link)
        .with_context(|| format!("cannot create the link {}", cli.link.display()))?;
    let shutdown = Shutdown::install().context("cannot install the Ctrl-C/SIGTERM handler")?;
    tracing::info!(
        link = %cli.link.display(),
        pty = %pty.path.display(),
        photodiodes = photodiodes.len(),
        rpm = options.rotor_rpm,
        "emulating a Lighthouse timing board"
    );
    let start = now_nanos();
    let every = |n: u64, k: u64| n > 0 && k % n == n - 1;
    let mut did = Injected::default();
    let mut next_info = start;
    let mut k = 0u64;
    loop {
        let s = model.sweep(k);
        let due = start + (s.t_end_s * 1e9) as u64;
        if !sleep_until(due, &shutdown) {
            break;
        }
        if cli.seconds > 0.0 && (due - start) as f64 * 1e-9 > cli.seconds {
            break;
        }
        let mut bytes: Vec<u8> = Vec::with_capacity(FRAME_LEN * (s.hits.len() + 3));
        if due >= next_info {
            bytes.extend_from_slice(
                &Frame::Info {
                    version: VERSION,
                    sensors: photodiodes.len() as u8,
                    tick_hz: tick_hz.round() as u32,
                }
                .encode(),
            );
            did.frames += 1;
            next_info = due + 1_000_000_000;
        }
        let frames = station::frames(&s, options.station, tick_hz);
        let damage_at = rng.random_range(0..frames.len());
        for (i, f) in frames.iter().enumerate() {
            let mut b = f.encode().to_vec();
            if i == damage_at && every(cli.truncate_every, k) {
                b.truncate(rng.random_range(1..FRAME_LEN));
                did.truncated += 1;
            } else if i == damage_at && every(cli.corrupt_every, k) {
                let at = rng.random_range(2..FRAME_LEN);
                b[at] ^= rng.random_range(1..=255u8);
                did.corrupted += 1;
            } else {
                did.frames += 1;
            }
            bytes.extend_from_slice(&b);
        }
        if every(cli.garbage_every, k) {
            let n = rng.random_range(1..=40);
            bytes.extend((0..n).map(|_| rng.random::<u8>()));
            did.garbage += 1;
        }
        if every(cli.stall_every, k) {
            // Half a frame, a pause, then the line goes on.
            let half = Frame::Sync {
                sweep: 0,
                station: options.station,
                axis: 0,
                flags: 0,
                t_sync: 0,
            }
            .encode();
            bytes.extend_from_slice(&half[..FRAME_LEN / 2]);
            did.dropped_bytes += write_all(&pty.master, &bytes) as u64;
            bytes.clear();
            did.stalls += 1;
            if !shutdown.sleep(Duration::from_millis(cli.stall_ms)) {
                break;
            }
        }
        did.dropped_bytes += write_all(&pty.master, &bytes) as u64;
        did.sweeps += 1;
        k += 1;
        let behind = now_nanos().saturating_sub(due) as f64 / (conv.sweep_s() * 1e9);
        if behind > 12.0 {
            k += behind as u64;
        }
    }
    let _ = std::fs::remove_file(&cli.link);
    tracing::info!(
        sweeps = did.sweeps,
        frames = did.frames,
        garbage = did.garbage,
        truncated = did.truncated,
        corrupted = did.corrupted,
        stalls = did.stalls,
        dropped_bytes = did.dropped_bytes,
        "emulator stopped"
    );
    Ok(())
}
