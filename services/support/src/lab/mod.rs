//! `lab.toml`: the lab — devices, targets, registration file, fusion and
//! restart settings. Typed structs, unknown keys are errors with their line.
//!
//! ```toml
//! [lab]
//! name = "fishtank"
//! registration = "registration.toml"   # relative to this file
//!
//! [devices.fastrak]
//! driver = "fastrak"                   # runs the binary trackbus-fastrak
//! rate_hz = 120
//! [devices.fastrak.fastrak]            # options of that driver
//! port = "/dev/ttyUSB0"
//!
//! [targets.head]
//! device = "fastrak"
//! sensor = 0
//! glasses = true
//! ```

pub mod blob;
pub mod bridge;
pub mod fastrak;
pub mod filter;
pub mod lighthouse;
pub mod marg;
pub mod opto;
pub mod outputs;
pub mod sim;
pub mod vrpn;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::Spanned;
use trackbus_schema::{BusName, Name, NameError};

pub use blob::BlobOptions;
pub use bridge::{BridgeRole, BridgeSection};
pub use fastrak::FastrakOptions;
pub use filter::{FilterOptions, InitialAlignment, MadgwickOptions};
pub use lighthouse::LighthouseOptions;
pub use marg::MargOptions;
pub use opto::OpticalOptions;
pub use outputs::{OutputsSection, UdpFormat, UdpOutOptions, VrpnLayout, VrpnServeOptions};
pub use sim::{Offset, SimOptions, SimSensor, Trajectory};
pub use vrpn::VrpnOptions;

/// The demo lab `trackbus up` runs when no file is given.
pub const DEMO_LAB: &str = include_str!("demo_lab.toml");
/// The registration that goes with [`DEMO_LAB`].
pub const DEMO_REGISTRATION: &str = include_str!("demo_registration.toml");

/// How the fusion service waits for samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WaitStrategy {
    /// Sleep until a driver's event wakes it: no CPU while idle, ~50 µs wake-up.
    #[default]
    Event,
    /// Poll the bus continuously: ~1 µs, burns a core.
    Spin,
    /// Poll for `spin_us` after each sample, then sleep until woken.
    SpinThenBlock,
}

impl WaitStrategy {
    /// Name as written in configs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::Spin => "spin",
            Self::SpinThenBlock => "spin-then-block",
        }
    }

    /// Wire value used in [`trackbus_schema::BusStatus::wait_strategy`].
    pub fn code(self) -> u32 {
        match self {
            Self::Event => 0,
            Self::Spin => 1,
            Self::SpinThenBlock => 2,
        }
    }
}

impl std::str::FromStr for WaitStrategy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "event" => Ok(Self::Event),
            "spin" => Ok(Self::Spin),
            "spin-then-block" => Ok(Self::SpinThenBlock),
            other => Err(format!(
                "unknown wait strategy {other:?}; use event, spin or spin-then-block"
            )),
        }
    }
}

/// `[lab]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabSection {
    /// A name for humans.
    #[serde(default)]
    pub name: Option<String>,
    /// Bus to join when neither `--bus` nor `TRACKBUS_BUS` is given.
    #[serde(default)]
    pub bus: Option<String>,
    /// Registration file, relative to the lab file.
    #[serde(default)]
    pub registration: Option<PathBuf>,
}

/// `[fusion]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionSection {
    /// How the fusion service waits for samples.
    #[serde(default)]
    pub wait: WaitStrategy,
    /// For `spin-then-block`: how long to keep polling after a sample, µs.
    #[serde(default = "default_spin_us")]
    pub spin_us: u64,
    /// For `event`: poll briefly just before a periodic device's next sample
    /// is due instead of waiting to be woken for it (issue 13: the wake-up
    /// is most of a pose's age on a virtual machine). Costs CPU only while a
    /// periodic device streams; nothing while idle. Off by default: it
    /// doubles the service's CPU per 1 kHz device and its p99 is worse on a
    /// loaded machine, for ~30 µs at p50 (BENCHMARKS.md (f)).
    #[serde(default = "default_anticipate")]
    pub anticipate: bool,
    /// How many renderer processes may read one target at once.
    #[serde(default = "default_readers")]
    pub max_readers: usize,
    /// Least depth of each driver's queue on the raw service, samples. The
    /// queue holds at least `raw_queue_ms` of the fastest device's samples
    /// too: a device that sends its backlog at once (a Fastrak after its
    /// start command, a VRPN TCP stream after a network stall) must not
    /// overflow it.
    #[serde(default = "default_raw_queue")]
    pub raw_queue: usize,
    /// Time the raw queue holds at the fastest device's rate, ms.
    #[serde(default = "default_raw_queue_ms")]
    pub raw_queue_ms: u64,
    /// Workspace bound, metres: a sample or pose farther than this from the
    /// origin of its frame is refused (no lab is a kilometre wide).
    #[serde(default = "default_workspace_m")]
    pub workspace_m: f64,
    /// A sample stamped later than the fusion service's clock by more than
    /// this is refused, ms (all stamps are this machine's monotonic clock).
    #[serde(default = "default_max_future_ms")]
    pub max_future_ms: u64,
    /// A sample stamped earlier than this is refused, ms.
    #[serde(default = "default_max_sample_age_ms")]
    pub max_sample_age_ms: u64,
    /// How often the bus status snapshot is published, ms.
    #[serde(default = "default_status_ms")]
    pub status_interval_ms: u64,
    /// Devices the raw service must have room for, beyond those configured
    /// (drivers started by hand, make-before-break swaps).
    #[serde(default = "default_spare")]
    pub spare_devices: usize,
    /// Least silence before a target is declared stale, ms, whatever its
    /// device's rate (the two-period rule alone flags a 240 Hz device after
    /// 8 ms); 0: no floor.
    #[serde(default)]
    pub stale_floor_ms: u64,
    /// For this long after a stale target turned fresh again, ms, it takes
    /// twice the usual silence to declare it stale again (a lab on a loaded
    /// machine flaps ok/stale less); 0: no hysteresis.
    #[serde(default = "default_stale_hysteresis_ms")]
    pub stale_hysteresis_ms: u64,
}

fn default_stale_hysteresis_ms() -> u64 {
    10_000
}

fn default_spin_us() -> u64 {
    200
}
fn default_anticipate() -> bool {
    false
}
fn default_readers() -> usize {
    64
}
fn default_raw_queue() -> usize {
    2048
}
fn default_raw_queue_ms() -> u64 {
    1000
}
fn default_workspace_m() -> f64 {
    1000.0
}
fn default_max_future_ms() -> u64 {
    20
}
fn default_max_sample_age_ms() -> u64 {
    2000
}
fn default_status_ms() -> u64 {
    200
}
fn default_spare() -> usize {
    8
}

impl Default for FusionSection {
    fn default() -> Self {
        Self {
            wait: WaitStrategy::default(),
            spin_us: default_spin_us(),
            anticipate: default_anticipate(),
            max_readers: default_readers(),
            raw_queue: default_raw_queue(),
            raw_queue_ms: default_raw_queue_ms(),
            workspace_m: default_workspace_m(),
            max_future_ms: default_max_future_ms(),
            max_sample_age_ms: default_max_sample_age_ms(),
            status_interval_ms: default_status_ms(),
            spare_devices: default_spare(),
            stale_floor_ms: 0,
            stale_hysteresis_ms: default_stale_hysteresis_ms(),
        }
    }
}

/// When the launcher restarts a process that exited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never restart.
    Never,
    /// Restart when it crashed or exited with an error.
    #[default]
    OnFailure,
    /// Restart whenever it exits.
    Always,
}

/// `[restart]`: how `trackbus up` supervises its processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestartSection {
    /// When to restart.
    #[serde(default)]
    pub policy: RestartPolicy,
    /// First restart delay, ms; doubles on each further restart.
    #[serde(default = "default_initial_backoff")]
    pub initial_backoff_ms: u64,
    /// Longest restart delay, ms.
    #[serde(default = "default_max_backoff")]
    pub max_backoff_ms: u64,
    /// Give up after this many restarts within `window_s`.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Window for counting restarts, s.
    #[serde(default = "default_window")]
    pub window_s: u64,
    /// How long a process gets to stop after SIGTERM before SIGKILL, ms.
    #[serde(default = "default_stop_timeout")]
    pub stop_timeout_ms: u64,
}

fn default_initial_backoff() -> u64 {
    250
}
fn default_max_backoff() -> u64 {
    8000
}
fn default_max_restarts() -> u32 {
    5
}
fn default_window() -> u64 {
    60
}
fn default_stop_timeout() -> u64 {
    3000
}

impl Default for RestartSection {
    fn default() -> Self {
        Self {
            policy: RestartPolicy::default(),
            initial_backoff_ms: default_initial_backoff(),
            max_backoff_ms: default_max_backoff(),
            max_restarts: default_max_restarts(),
            window_s: default_window(),
            stop_timeout_ms: default_stop_timeout(),
        }
    }
}

/// The driver kinds trackbus ships; `exec` runs any other program.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriverKind {
    /// `trackbus-sim`: simulated tracker.
    Sim,
    /// `trackbus-fastrak`: Polhemus Fastrak on a serial port.
    Fastrak,
    /// `trackbus-marg`: MARG IMU on a serial port or HID.
    Marg,
    /// `trackbus-vrpn`: any VRPN tracker server.
    Vrpn,
    /// `trackbus-lighthouse`: Lighthouse sweeps from a timing board or a
    /// simulated base station.
    Lighthouse,
    /// `trackbus-blob`: IR LED blobs from a camera (V4L2, image files, or
    /// the simulated camera).
    Blob,
    /// A program of your own, given by `command`.
    Exec,
}

impl DriverKind {
    /// Name as written in configs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Fastrak => "fastrak",
            Self::Marg => "marg",
            Self::Vrpn => "vrpn",
            Self::Lighthouse => "lighthouse",
            Self::Blob => "blob",
            Self::Exec => "exec",
        }
    }

    /// Whether a driver of this kind can send MARG IMU samples (a `sim`
    /// only with an `[imu]` table, which the caller checks separately).
    pub fn may_send_marg(self) -> bool {
        matches!(self, Self::Marg | Self::Sim | Self::Exec)
    }

    /// The binary the launcher runs for this kind (`exec` names its own).
    pub fn binary(self) -> Option<&'static str> {
        match self {
            Self::Sim => Some("trackbus-sim"),
            Self::Fastrak => Some("trackbus-fastrak"),
            Self::Marg => Some("trackbus-marg"),
            Self::Vrpn => Some("trackbus-vrpn"),
            Self::Lighthouse => Some("trackbus-lighthouse"),
            Self::Blob => Some("trackbus-blob"),
            Self::Exec => None,
        }
    }
}

/// `[devices.<id>]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    /// Which driver runs the device.
    pub driver: Spanned<DriverKind>,
    /// Sample rate the device runs at (or is expected to), Hz.
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// Tracking system whose registration applies (default: the device id).
    #[serde(default)]
    pub system: Option<String>,
    /// For `driver = "exec"`: the program to run.
    #[serde(default)]
    pub command: Option<PathBuf>,
    /// For `driver = "exec"`: extra arguments before the standard ones.
    #[serde(default)]
    pub args: Vec<String>,
    /// Set false to keep the device in the file without running it.
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// Options of `driver = "sim"`.
    #[serde(default)]
    pub sim: Option<Spanned<SimOptions>>,
    /// Options of `driver = "fastrak"`.
    #[serde(default)]
    pub fastrak: Option<Spanned<FastrakOptions>>,
    /// Options of `driver = "marg"`.
    #[serde(default)]
    pub marg: Option<Spanned<MargOptions>>,
    /// Options of `driver = "vrpn"`.
    #[serde(default)]
    pub vrpn: Option<Spanned<VrpnOptions>>,
    /// Options of `driver = "lighthouse"`.
    #[serde(default)]
    pub lighthouse: Option<Spanned<LighthouseOptions>>,
    /// Options of `driver = "blob"`.
    #[serde(default)]
    pub blob: Option<Spanned<BlobOptions>>,
}

fn default_true() -> bool {
    true
}

impl DeviceConfig {
    /// The driver kind.
    pub fn kind(&self) -> DriverKind {
        *self.driver.get_ref()
    }

    /// Options of the sim driver (defaults when the table is absent).
    pub fn sim_options(&self) -> SimOptions {
        self.sim
            .as_ref()
            .map(|s| s.get_ref().clone())
            .unwrap_or_default()
    }

    /// Options of the blob camera driver (defaults, the simulated camera,
    /// when the table is absent).
    pub fn blob_options(&self) -> BlobOptions {
        self.blob
            .as_ref()
            .map(|s| s.get_ref().clone())
            .unwrap_or_default()
    }

    /// The tracking system name.
    pub fn system_or<'a>(&'a self, id: &'a str) -> &'a str {
        self.system.as_deref().unwrap_or(id)
    }

    /// Option tables present, with the driver each belongs to and its span.
    fn option_tables(&self) -> Vec<(DriverKind, std::ops::Range<usize>)> {
        let mut v = Vec::new();
        if let Some(s) = &self.sim {
            v.push((DriverKind::Sim, s.span()));
        }
        if let Some(s) = &self.fastrak {
            v.push((DriverKind::Fastrak, s.span()));
        }
        if let Some(s) = &self.marg {
            v.push((DriverKind::Marg, s.span()));
        }
        if let Some(s) = &self.vrpn {
            v.push((DriverKind::Vrpn, s.span()));
        }
        if let Some(s) = &self.lighthouse {
            v.push((DriverKind::Lighthouse, s.span()));
        }
        if let Some(s) = &self.blob {
            v.push((DriverKind::Blob, s.span()));
        }
        v
    }

    /// Problems in the driver's own options.
    fn option_problems(&self) -> Vec<String> {
        match self.kind() {
            DriverKind::Sim => self.sim_options().problems(),
            DriverKind::Fastrak => match &self.fastrak {
                Some(o) => o.get_ref().problems(),
                None => vec!["needs a [devices.<id>.fastrak] table with at least `port`".into()],
            },
            DriverKind::Marg => match &self.marg {
                Some(o) => o.get_ref().problems(),
                None => vec!["needs a [devices.<id>.marg] table".into()],
            },
            DriverKind::Vrpn => match &self.vrpn {
                Some(o) => o.get_ref().problems(),
                None => vec!["needs a [devices.<id>.vrpn] table with at least `tracker`".into()],
            },
            DriverKind::Lighthouse => match &self.lighthouse {
                Some(o) => o.get_ref().problems(),
                None => vec![
                    "needs a [devices.<id>.lighthouse] table (source = \"sim\", or a serial `port` and the photodiode `layout`)".into(),
                ],
            },
            DriverKind::Blob => self.blob_options().problems(),
            DriverKind::Exec => {
                if self.command.is_none() {
                    vec!["driver = \"exec\" needs `command`".into()]
                } else {
                    Vec::new()
                }
            }
        }
    }
}

/// `[targets.<name>]`: a tracked object the fusion service publishes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetConfig {
    /// Device whose samples feed the target.
    pub device: Spanned<String>,
    /// Sensor of that device.
    #[serde(default)]
    pub sensor: u16,
    /// The target is a pair of tracked glasses: poses carry the
    /// interocular distance and readers can ask for eye positions.
    #[serde(default)]
    pub glasses: bool,
    /// Offset from the sensor to the target used when `registration.toml` has
    /// none for this target (a stylus tip, a fixed mount).
    #[serde(default)]
    pub offset: Option<Offset>,
    /// The target is stale after this many expected sample periods without
    /// a sample.
    #[serde(default = "default_stale_periods")]
    pub stale_after_periods: f64,
    /// A stale target is lost after this long, ms.
    #[serde(default = "default_lost_ms")]
    pub lost_after_ms: u64,
    /// Smoothing of the velocity estimate: weight of the newest finite
    /// difference, 0 < a ≤ 1 (1 = no smoothing).
    #[serde(default = "default_velocity_smoothing")]
    pub velocity_smoothing: f64,
    /// The Madgwick orientation filter run on the target's MARG samples
    /// (defaults when absent and the device sends MARG samples).
    #[serde(default)]
    pub madgwick: Option<MadgwickOptions>,
    /// Smoothing of the target's poses (none when absent); the unfiltered
    /// poses stay available on `<bus>/v1/pose/<target>/unfiltered`.
    #[serde(default)]
    pub filter: Option<FilterOptions>,
    /// Opto-inertial fusion with an IR blob camera (seed 001; `device` is
    /// then the MARG device).
    #[serde(default)]
    pub optical: Option<OpticalOptions>,
}

fn default_stale_periods() -> f64 {
    2.0
}
fn default_lost_ms() -> u64 {
    1000
}
fn default_velocity_smoothing() -> f64 {
    0.5
}

/// The lab file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LabDoc {
    #[serde(default)]
    lab: LabSection,
    #[serde(default)]
    fusion: FusionSection,
    #[serde(default)]
    restart: RestartSection,
    #[serde(default)]
    devices: BTreeMap<String, DeviceConfig>,
    #[serde(default)]
    targets: BTreeMap<String, TargetConfig>,
    #[serde(default)]
    outputs: OutputsSection,
    #[serde(default)]
    bridge: Option<BridgeSection>,
}

/// A device of a validated lab.
#[derive(Debug, Clone, PartialEq)]
pub struct Device {
    /// Device id.
    pub id: Name,
    /// Its configuration.
    pub config: DeviceConfig,
}

impl FusionSection {
    /// Depth of each driver's raw queue for `lab`: at least `raw_queue`
    /// samples and at least `raw_queue_ms` of the fastest device (every
    /// sensor its targets use), capped at 65536.
    pub fn raw_queue_for(&self, devices: &[Device], targets: &[Target]) -> usize {
        let fastest = devices
            .iter()
            .map(|d| {
                let mut sensors: Vec<u16> = targets
                    .iter()
                    .filter(|t| t.device == d.id)
                    .map(|t| t.config.sensor)
                    .collect();
                sensors.sort_unstable();
                sensors.dedup();
                d.config.rate_hz.unwrap_or(0.0).max(0.0) * sensors.len().max(1) as f64
            })
            .fold(0.0, f64::max);
        let by_time = (fastest * self.raw_queue_ms as f64 / 1000.0).ceil() as usize;
        self.raw_queue.max(by_time).min(65536)
    }
}

impl Device {
    /// Expected period, ns, if the rate is known.
    pub fn period_nanos(&self) -> Option<u64> {
        self.config
            .rate_hz
            .filter(|r| *r > 0.0)
            .map(|r| (1e9 / r).round() as u64)
    }
}

/// A target of a validated lab.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Target name.
    pub name: Name,
    /// Device id feeding it.
    pub device: Name,
    /// Its configuration.
    pub config: TargetConfig,
}

/// A validated lab.
#[derive(Debug, Clone, PartialEq)]
pub struct Lab {
    /// The file it came from (`None` for the embedded demo).
    pub path: Option<PathBuf>,
    /// The text it was parsed from, kept for recordings.
    pub text: String,
    /// `[lab]`.
    pub lab: LabSection,
    /// `[fusion]`.
    pub fusion: FusionSection,
    /// `[restart]`.
    pub restart: RestartSection,
    /// Devices, in id order.
    pub devices: Vec<Device>,
    /// Targets, in name order.
    pub targets: Vec<Target>,
    /// `[outputs]`: the VRPN server and UDP senders `trackbus up` runs.
    pub outputs: OutputsSection,
    /// `[bridge]`: the cross-host bridge `trackbus up` runs.
    pub bridge: Option<BridgeSection>,
}

/// What is wrong with a lab file whose syntax is fine.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LabProblem {
    /// A device id or target name is not a valid identifier.
    // The reason is part of the message, not a `source`: a problem is shown
    // inside `LabError::Invalid`'s own message, and a message that also
    // exposed its reason as a source would print it twice in a chain.
    #[error("{what} {name:?} is not a valid name: {reason}")]
    BadName {
        /// `device` or `target`.
        what: &'static str,
        /// The name.
        name: String,
        /// Why.
        reason: NameError,
    },
    /// `[lab] bus` is not a valid bus name.
    #[error("bus {name:?} is not a valid bus name: {reason}")]
    BadBus {
        /// The name.
        name: String,
        /// Why.
        reason: NameError,
    },
    /// A target names a device that does not exist.
    #[error("target {target:?} uses device {device:?}, which is not in [devices] (known: {known})")]
    UnknownDevice {
        /// The target.
        target: String,
        /// The device it names.
        device: String,
        /// The devices that exist.
        known: String,
    },
    /// A device carries options for another driver.
    #[error(
        "device {device:?} has driver = {driver:?} but a [devices.{device}.{table}] table; rename the table or change the driver"
    )]
    OptionsForOtherDriver {
        /// The device.
        device: String,
        /// Its driver.
        driver: &'static str,
        /// The table found.
        table: &'static str,
    },
    /// A driver's options are not usable.
    #[error("device {device:?}: {message}")]
    Options {
        /// The device.
        device: String,
        /// What is wrong.
        message: String,
    },
    /// A number is out of its range.
    #[error("{key} = {value} is out of range: {expected}")]
    OutOfRange {
        /// The key.
        key: String,
        /// The value.
        value: f64,
        /// The range.
        expected: &'static str,
    },
    /// A target's filter settings are not usable.
    #[error("target {target:?}: {message}")]
    Target {
        /// The target.
        target: String,
        /// What is wrong.
        message: String,
    },
    /// An `[outputs]` table is not usable.
    #[error("{message}")]
    Output {
        /// What is wrong.
        message: String,
    },
    /// Too many devices or targets for the status table.
    #[error("{count} {what} configured; at most {max} are supported")]
    TooMany {
        /// `devices` or `targets`.
        what: &'static str,
        /// How many.
        count: usize,
        /// The limit.
        max: usize,
    },
}

/// Why a lab cannot be used. Nothing was started when this is returned.
#[derive(Debug, thiserror::Error)]
pub enum LabError {
    /// The file cannot be read.
    #[error("cannot read lab file {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid TOML, or has an unknown key or a wrong type
    /// (the cause names the line and column).
    #[error("{path} is not a valid lab file")]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message with line, column and the offending key.
        #[source]
        source: Box<toml::de::Error>,
    },
    /// The file parses but describes an impossible lab.
    #[error("{}: {problem}", Located { path, line })]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the offending entry, when known.
        line: Option<usize>,
        /// What is wrong.
        problem: LabProblem,
    },
}

struct Located<'a> {
    path: &'a Path,
    line: &'a Option<usize>,
}

impl fmt::Display for Located<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}, line {l}", self.path.display()),
            None => write!(f, "{}", self.path.display()),
        }
    }
}

/// 1-based line of byte offset `at` in `text`.
pub fn line_of(text: &str, at: usize) -> usize {
    text.as_bytes()[..at.min(text.len())]
        .iter()
        .filter(|b| **b == b'\n')
        .count()
        + 1
}

impl Lab {
    /// Reads and validates a lab file.
    pub fn load(path: &Path) -> Result<Self, LabError> {
        let text = std::fs::read_to_string(path).map_err(|source| LabError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, Some(path))
    }

    /// The embedded demo lab.
    pub fn demo() -> Result<Self, LabError> {
        Self::parse(DEMO_LAB, None)
    }

    /// Parses and validates lab text; `path` is where it came from.
    pub fn parse(text: &str, path: Option<&Path>) -> Result<Self, LabError> {
        let shown = path
            .map(Path::to_owned)
            .unwrap_or_else(|| PathBuf::from("<embedded demo lab>"));
        let doc: LabDoc = toml::from_str(text).map_err(|source| LabError::Syntax {
            path: shown.clone(),
            source: Box::new(source),
        })?;
        let invalid = |span: Option<std::ops::Range<usize>>, problem| LabError::Invalid {
            path: shown.clone(),
            line: span.map(|s| line_of(text, s.start)),
            problem,
        };

        if let Some(bus) = &doc.lab.bus {
            BusName::new(bus).map_err(|source| {
                invalid(
                    None,
                    LabProblem::BadBus {
                        name: bus.clone(),
                        reason: source,
                    },
                )
            })?;
        }
        let f = &doc.fusion;
        if f.max_readers == 0 || f.max_readers > 1024 {
            return Err(invalid(
                None,
                LabProblem::OutOfRange {
                    key: "fusion.max_readers".into(),
                    value: f.max_readers as f64,
                    expected: "1 to 1024",
                },
            ));
        }
        if f.raw_queue == 0 || f.raw_queue > 65536 {
            return Err(invalid(
                None,
                LabProblem::OutOfRange {
                    key: "fusion.raw_queue".into(),
                    value: f.raw_queue as f64,
                    expected: "1 to 65536",
                },
            ));
        }
        let r = &doc.restart;
        let ranges: [(&str, f64, f64, f64, &'static str); 10] = [
            (
                "fusion.raw_queue_ms",
                f.raw_queue_ms as f64,
                1.0,
                60_000.0,
                "1 to 60000",
            ),
            (
                "fusion.workspace_m",
                f.workspace_m,
                0.01,
                1e6,
                "0.01 to 1000000",
            ),
            (
                "fusion.max_future_ms",
                f.max_future_ms as f64,
                0.0,
                10_000.0,
                "0 to 10000",
            ),
            (
                "fusion.max_sample_age_ms",
                f.max_sample_age_ms as f64,
                1.0,
                3_600_000.0,
                "1 to 3600000",
            ),
            // Durations are turned into nanoseconds and added to clocks:
            // bounded so that never overflows.
            (
                "fusion.spin_us",
                f.spin_us as f64,
                0.0,
                1_000_000.0,
                "0 to 1000000",
            ),
            (
                "fusion.status_interval_ms",
                f.status_interval_ms as f64,
                1.0,
                3_600_000.0,
                "1 to 3600000",
            ),
            (
                "restart.initial_backoff_ms",
                r.initial_backoff_ms as f64,
                1.0,
                3_600_000.0,
                "1 to 3600000",
            ),
            (
                "restart.max_backoff_ms",
                r.max_backoff_ms as f64,
                r.initial_backoff_ms as f64,
                3_600_000.0,
                "restart.initial_backoff_ms to 3600000",
            ),
            (
                "restart.window_s",
                r.window_s as f64,
                1.0,
                86_400.0,
                "1 to 86400",
            ),
            (
                "restart.stop_timeout_ms",
                r.stop_timeout_ms as f64,
                1.0,
                600_000.0,
                "1 to 600000",
            ),
        ];
        for (key, value, lo, hi, expected) in ranges {
            // `!(..)` so NaN is out of range too.
            if !(value >= lo && value <= hi) {
                return Err(invalid(
                    None,
                    LabProblem::OutOfRange {
                        key: key.into(),
                        value,
                        expected,
                    },
                ));
            }
        }
        if doc.devices.len() > trackbus_schema::MAX_DEVICES {
            return Err(invalid(
                None,
                LabProblem::TooMany {
                    what: "devices",
                    count: doc.devices.len(),
                    max: trackbus_schema::MAX_DEVICES,
                },
            ));
        }
        if doc.targets.len() > trackbus_schema::MAX_TARGETS {
            return Err(invalid(
                None,
                LabProblem::TooMany {
                    what: "targets",
                    count: doc.targets.len(),
                    max: trackbus_schema::MAX_TARGETS,
                },
            ));
        }

        let mut devices = Vec::new();
        for (id, config) in &doc.devices {
            let span = Some(config.driver.span());
            let name = Name::new(id).map_err(|source| {
                invalid(
                    span.clone(),
                    LabProblem::BadName {
                        what: "device",
                        name: id.clone(),
                        reason: source,
                    },
                )
            })?;
            let kind = config.kind();
            for (table, tspan) in config.option_tables() {
                if table != kind {
                    return Err(invalid(
                        Some(tspan),
                        LabProblem::OptionsForOtherDriver {
                            device: id.clone(),
                            driver: kind.as_str(),
                            table: table.as_str(),
                        },
                    ));
                }
            }
            if let Some(rate) = config.rate_hz
                && !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0)
            {
                return Err(invalid(
                    span,
                    LabProblem::OutOfRange {
                        key: format!("devices.{id}.rate_hz"),
                        value: rate,
                        expected: "more than 0 and at most 10000 Hz",
                    },
                ));
            }
            if let Some(message) = config.option_problems().into_iter().next() {
                return Err(invalid(
                    span,
                    LabProblem::Options {
                        device: id.clone(),
                        message,
                    },
                ));
            }
            devices.push(Device {
                id: name,
                config: config.clone(),
            });
        }

        let mut targets = Vec::new();
        for (name, config) in &doc.targets {
            let span = Some(config.device.span());
            let tname = Name::new(name).map_err(|source| {
                invalid(
                    span.clone(),
                    LabProblem::BadName {
                        what: "target",
                        name: name.clone(),
                        reason: source,
                    },
                )
            })?;
            let dev = config.device.get_ref();
            let Some(device) = devices.iter().find(|d| d.id.as_str() == dev) else {
                let known = doc.devices.keys().cloned().collect::<Vec<_>>().join(", ");
                return Err(invalid(
                    span,
                    LabProblem::UnknownDevice {
                        target: name.clone(),
                        device: dev.clone(),
                        known: if known.is_empty() {
                            "none".into()
                        } else {
                            known
                        },
                    },
                ));
            };
            let a = config.velocity_smoothing;
            if !(a > 0.0 && a <= 1.0) {
                return Err(invalid(
                    span,
                    LabProblem::OutOfRange {
                        key: format!("targets.{name}.velocity_smoothing"),
                        value: a,
                        expected: "more than 0 and at most 1",
                    },
                ));
            }
            let p = config.stale_after_periods;
            if !(p.is_finite() && p >= 1.0) {
                return Err(invalid(
                    span,
                    LabProblem::OutOfRange {
                        key: format!("targets.{name}.stale_after_periods"),
                        value: p,
                        expected: "at least 1",
                    },
                ));
            }
            if config.lost_after_ms > 86_400_000 {
                return Err(invalid(
                    span,
                    LabProblem::OutOfRange {
                        key: format!("targets.{name}.lost_after_ms"),
                        value: config.lost_after_ms as f64,
                        expected: "0 to 86400000",
                    },
                ));
            }
            let filter_problems = config
                .madgwick
                .iter()
                .flat_map(MadgwickOptions::problems)
                .chain(config.filter.iter().flat_map(FilterOptions::problems))
                .chain(config.optical.iter().flat_map(OpticalOptions::problems))
                .chain(config.optical.iter().filter_map(|o| {
                    match devices.iter().find(|d| d.id.as_str() == o.camera) {
                        None => Some(format!("optical.camera {:?} is not a device", o.camera)),
                        Some(d) if d.config.kind() != DriverKind::Blob => Some(format!(
                            "optical.camera {:?} is a {} device, not a blob camera",
                            o.camera,
                            d.config.kind().as_str()
                        )),
                        Some(_) => None,
                    }
                }));
            if let Some(message) = filter_problems.into_iter().next() {
                return Err(invalid(
                    span,
                    LabProblem::Target {
                        target: name.clone(),
                        message,
                    },
                ));
            }
            let sends_marg = match device.config.kind() {
                DriverKind::Sim => device.config.sim_options().imu.is_some(),
                k => k.may_send_marg(),
            };
            if config.madgwick.is_some() && !sends_marg {
                return Err(invalid(
                    span,
                    LabProblem::Target {
                        target: name.clone(),
                        message: format!(
                            "has a madgwick table, but its device {dev:?} (driver {}) sends no MARG samples: use a marg device, a sim device with an [imu] table, or an exec driver",
                            device.config.kind().as_str()
                        ),
                    },
                ));
            }
            if let Some(o) = &config.offset
                && let Some(v) = o
                    .translation_m
                    .iter()
                    .chain(&o.rotation_deg)
                    .find(|v| !v.is_finite())
            {
                return Err(invalid(
                    span,
                    LabProblem::OutOfRange {
                        key: format!("targets.{name}.offset"),
                        value: *v,
                        expected: "finite numbers",
                    },
                ));
            }
            targets.push(Target {
                name: tname,
                device: device.id,
                config: config.clone(),
            });
        }

        let names: Vec<&str> = targets.iter().map(|t| t.name.as_str()).collect();
        if let Some((span, message)) = doc.outputs.problems(&names).into_iter().next() {
            return Err(invalid(Some(span), LabProblem::Output { message }));
        }
        if let Some(message) = doc.bridge.iter().flat_map(|b| b.problems()).next() {
            return Err(invalid(None, LabProblem::Output { message }));
        }

        Ok(Self {
            path: path.map(Path::to_owned),
            text: text.to_owned(),
            lab: doc.lab,
            fusion: doc.fusion,
            restart: doc.restart,
            devices,
            targets,
            outputs: doc.outputs,
            bridge: doc.bridge,
        })
    }

    /// The device with id `id`.
    pub fn device(&self, id: &str) -> Option<&Device> {
        self.devices.iter().find(|d| d.id.as_str() == id)
    }

    /// Directory relative paths in the file are resolved against.
    pub fn base_dir(&self) -> PathBuf {
        self.path
            .as_deref()
            .and_then(Path::parent)
            .filter(|p| !p.as_os_str().is_empty())
            .map(Path::to_owned)
            .unwrap_or_else(|| PathBuf::from("."))
    }

    /// `path` resolved against the lab file's directory.
    pub fn resolve(&self, path: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_owned()
        } else {
            self.base_dir().join(path)
        }
    }

    /// The registration file, resolved; default `registration.toml` beside
    /// the lab file.
    pub fn registration_path(&self) -> PathBuf {
        self.resolve(
            self.lab
                .registration
                .as_deref()
                .unwrap_or(Path::new("registration.toml")),
        )
    }
}

#[cfg(test)]
mod tests;
