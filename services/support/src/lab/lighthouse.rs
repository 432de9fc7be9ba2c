//! `[devices.<id>.lighthouse]`: options of the Lighthouse sweep driver
//! (`driver = "lighthouse"`, binary `trackbus-lighthouse`).
//!
//! ```toml
//! [devices.lh]
//! driver = "lighthouse"
//! rate_hz = 120                        # 120 with update = "sweep", 60 with "rotation"
//! [devices.lh.lighthouse]
//! source = "serial"                    # or "sim": a simulated base station
//! port = "/dev/ttyACM0"                # the timing board (docs/lighthouse.md)
//! baud = 921600
//! layout = "wand-layout.toml"          # photodiode positions, or `photodiodes = [...]`
//! update = "sweep"                     # a pose per sweep (120 Hz) or per rotation (60 Hz)
//! angle_model = "planes"               # or "spherical" (seed 002 eq. 14-16)
//! ```
//!
//! Frames and conventions (see docs/lighthouse.md): the base station's own
//! frame has x forward (out of its front), y to its left, z up. The
//! horizontal rotor turns about z, the vertical one about y. A sweep angle
//! is `start_deg + direction · 360° · (t_hit − t_sync) / t_rotation`, which
//! is seed 002 eq. 5-6 with the sweep's start made explicit: eq. 5 itself
//! is `start_deg = 0, direction = "decreasing"`.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::sim::{Offset, SimSensor, Trajectory};

/// Where sweep timings come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LighthouseSource {
    /// A timing board on a serial port, speaking the framed protocol of
    /// docs/lighthouse.md.
    #[default]
    Serial,
    /// A simulated base station (`[devices.<id>.lighthouse.sim]`), with its
    /// ground truth on `<bus>/v1/truth/<id>`.
    Sim,
}

/// When a pose is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UpdateMode {
    /// After every sweep, with the newest angle of the other axis: 120 Hz at
    /// 3600 rpm (seed 002 §7.1: "updating the pose every sweep").
    #[default]
    Sweep,
    /// After every vertical sweep, with the horizontal sweep just before it:
    /// one pose per full rotation, 60 Hz at 3600 rpm.
    Rotation,
}

impl UpdateMode {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sweep => "sweep",
            Self::Rotation => "rotation",
        }
    }
}

/// How the two sweep angles of a photodiode give its direction from the
/// base station.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AngleModel {
    /// Two laser planes, rotating about z (horizontal sweep, angle
    /// `atan2(y, x)`) and about y (vertical sweep, angle `atan2(z, x)`); the
    /// direction is where the planes meet, `(1, tan h, tan v)`. A real base
    /// station.
    #[default]
    Planes,
    /// Spherical angles as in seed 002 eq. 14-16: the horizontal sweep gives
    /// the azimuth φ about z, the vertical one the polar angle θ from z;
    /// direction `(sin θ cos φ, sin θ sin φ, cos θ)`.
    Spherical,
}

impl AngleModel {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Planes => "planes",
            Self::Spherical => "spherical",
        }
    }
}

/// Which way a sweep angle runs as time passes after the sync pulse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SweepDirection {
    /// The angle grows with time.
    Increasing,
    /// The angle shrinks with time (eq. 5-6: `t_sync − t_hit`).
    Decreasing,
}

impl SweepDirection {
    /// +1 or −1.
    pub fn sign(self) -> f64 {
        match self {
            Self::Increasing => 1.0,
            Self::Decreasing => -1.0,
        }
    }
}

/// One photodiode of the tracked body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Photodiode {
    /// Position in the body's frame, metres.
    pub position_m: [f64; 3],
    /// Direction the photodiode faces in the body's frame (need not be
    /// unit); absent: it sees every direction. Used to pick, among the
    /// solutions of the law-of-cosines system, those that face the station,
    /// and by the simulated station to hide photodiodes turned away.
    #[serde(default)]
    pub normal: Option<[f64; 3]>,
}

/// A layout file (`layout = "..."`): `[[photodiode]]` tables.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutFile {
    /// Photodiode `i` is entry `i` (its sensor id on the timing board).
    #[serde(default)]
    pub photodiode: Vec<Photodiode>,
}

/// Most photodiodes a body may have (sensor ids are a byte on the wire; the
/// raw hit sample holds 16 per sweep).
pub const MAX_PHOTODIODES: usize = 32;

/// Options of the simulated base station (`source = "sim"`, and the board
/// emulator `trackbus-lighthouse emulate-board`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LighthouseSim {
    /// Where the base station is: `display_from_station`. Registration has
    /// to find this.
    #[serde(default = "default_station")]
    pub station_in_display: Offset,
    /// The tracked body's path in display coordinates, as a sim sensor's
    /// (`mount` is where the photodiode frame sits on the body). Every
    /// trajectory but `random-walk`.
    #[serde(default = "default_body")]
    pub body: SimSensor,
    /// Standard deviation of the timing jitter of each sync and hit, ns.
    #[serde(default = "default_jitter")]
    pub jitter_ns: f64,
    /// Probability that a photodiode misses one sweep (occluded for that
    /// sweep), 0 to 1.
    #[serde(default)]
    pub occlusion: f64,
    /// Photodiodes that are never hit (covered), by index.
    #[serde(default)]
    pub occluded: Vec<u16>,
    /// Half of the station's field of view, degrees, for both sweeps.
    #[serde(default = "default_half_fov")]
    pub half_fov_deg: f64,
    /// A photodiode with a normal is hit only within this angle of it, degrees.
    #[serde(default = "default_acceptance")]
    pub acceptance_deg: f64,
    /// Random seed; 0 picks one from the clock.
    #[serde(default)]
    pub seed: u64,
}

fn default_station() -> Offset {
    // 2 m in front of the screen, 0.3 m up, looking at it: station x
    // (forward) = display −z, station z (up) = display y.
    Offset {
        translation_m: [0.0, 0.3, 2.5],
        rotation_deg: [0.0, 90.0, 90.0],
    }
}
fn default_body() -> SimSensor {
    SimSensor {
        center_m: [0.0, 0.0, 0.5],
        radius_m: 0.15,
        period_s: 6.0,
        // The photodiodes (in the body's x-y plane, facing +z) face the
        // station behind the viewer.
        ..SimSensor::default()
    }
}
fn default_jitter() -> f64 {
    20.0
}
fn default_half_fov() -> f64 {
    60.0
}
fn default_acceptance() -> f64 {
    80.0
}

impl Default for LighthouseSim {
    fn default() -> Self {
        Self {
            station_in_display: default_station(),
            body: default_body(),
            jitter_ns: default_jitter(),
            occlusion: 0.0,
            occluded: Vec::new(),
            half_fov_deg: default_half_fov(),
            acceptance_deg: default_acceptance(),
            seed: 0,
        }
    }
}

/// Options of `driver = "lighthouse"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LighthouseOptions {
    /// Where the sweep timings come from.
    #[serde(default)]
    pub source: LighthouseSource,
    /// Serial port of the timing board (`source = "serial"`).
    #[serde(default)]
    pub port: Option<PathBuf>,
    /// Baud rate of the timing board, 8N1 (a USB CDC board ignores it).
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Which base station's sweeps are solved (the `station` byte of the
    /// wire format); sweeps of other stations are counted and ignored.
    #[serde(default)]
    pub station: u8,
    /// Rotor speed, revolutions per minute (Lighthouse 1.0: 3600).
    #[serde(default = "default_rpm")]
    pub rotor_rpm: f64,
    /// Frequency of the timing board's counter, Hz, until the board's INFO
    /// frame says otherwise.
    #[serde(default = "default_tick_hz")]
    pub tick_hz: f64,
    /// A pose per sweep or per full rotation.
    #[serde(default)]
    pub update: UpdateMode,
    /// How sweep angles become directions.
    #[serde(default)]
    pub angle_model: AngleModel,
    /// Angle of each sweep (horizontal, vertical) at its sync pulse,
    /// degrees. Default: planes `[90, 90]`, spherical `[90, 0]`.
    #[serde(default)]
    pub start_deg: Option<[f64; 2]>,
    /// Which way each sweep's angle runs. Default: planes both
    /// `decreasing`; spherical `["decreasing", "increasing"]`.
    #[serde(default)]
    pub direction: Option<[SweepDirection; 2]>,
    /// Photodiode layout file (relative to the lab file), `[[photodiode]]`
    /// tables; or give `photodiodes` inline.
    #[serde(default)]
    pub layout: Option<PathBuf>,
    /// Photodiodes inline (instead of `layout`).
    #[serde(default)]
    pub photodiodes: Vec<Photodiode>,
    /// Fewest photodiodes (with both angles) a pose is solved from; at
    /// least 3 (the law-of-cosines system has three unknowns).
    #[serde(default = "default_min_photodiodes")]
    pub min_photodiodes: usize,
    /// A pose whose RMS sweep-angle residual exceeds this is not published,
    /// degrees.
    #[serde(default = "default_max_residual")]
    pub max_residual_deg: f64,
    /// How long a previous pose guides the choice among the solutions, ms
    /// (the nearest solution to it is taken).
    #[serde(default = "default_memory_ms")]
    pub memory_ms: u64,
    /// Sensor index the pose is published under.
    #[serde(default)]
    pub sensor: u16,
    /// Sensor index the raw hits of every sweep are published under (with
    /// the driver's status bits).
    #[serde(default = "default_hits_sensor")]
    pub hits_sensor: u16,
    /// Publish the raw hits of every sweep (false: only poses; the device
    /// then looks silent to the fusion service while no pose is solved).
    #[serde(default = "default_true")]
    pub publish_hits: bool,
    /// Without a valid frame for this long, the driver reopens the port, ms.
    #[serde(default = "default_watchdog")]
    pub watchdog_ms: u64,
    /// First wait before reopening the port, ms; doubles per failure.
    #[serde(default = "default_backoff")]
    pub reconnect_backoff_ms: u64,
    /// Longest wait before reopening, ms.
    #[serde(default = "default_max_backoff")]
    pub max_reconnect_backoff_ms: u64,
    /// The simulated base station (`source = "sim"`, `emulate-board`).
    #[serde(default)]
    pub sim: Option<LighthouseSim>,
}

fn default_baud() -> u32 {
    921_600
}
fn default_rpm() -> f64 {
    3600.0
}
fn default_tick_hz() -> f64 {
    48e6
}
fn default_min_photodiodes() -> usize {
    3
}
fn default_max_residual() -> f64 {
    0.5
}
fn default_memory_ms() -> u64 {
    200
}
fn default_hits_sensor() -> u16 {
    1
}
fn default_true() -> bool {
    true
}
fn default_watchdog() -> u64 {
    1000
}
fn default_backoff() -> u64 {
    100
}
fn default_max_backoff() -> u64 {
    2000
}

/// A square of four photodiodes, 8 cm on a side, facing +z: the layout
/// used when none is given (`source = "sim"` only).
pub fn default_photodiodes() -> Vec<Photodiode> {
    [
        [-0.04, -0.04, 0.0],
        [0.04, -0.04, 0.0],
        [0.04, 0.04, 0.0],
        [-0.04, 0.04, 0.005],
    ]
    .into_iter()
    .map(|position_m| Photodiode {
        position_m,
        normal: Some([0.0, 0.0, 1.0]),
    })
    .collect()
}

impl Default for LighthouseOptions {
    fn default() -> Self {
        Self {
            source: LighthouseSource::default(),
            port: None,
            baud: default_baud(),
            station: 0,
            rotor_rpm: default_rpm(),
            tick_hz: default_tick_hz(),
            update: UpdateMode::default(),
            angle_model: AngleModel::default(),
            start_deg: None,
            direction: None,
            layout: None,
            photodiodes: Vec::new(),
            min_photodiodes: default_min_photodiodes(),
            max_residual_deg: default_max_residual(),
            memory_ms: default_memory_ms(),
            sensor: 0,
            hits_sensor: default_hits_sensor(),
            publish_hits: true,
            watchdog_ms: default_watchdog(),
            reconnect_backoff_ms: default_backoff(),
            max_reconnect_backoff_ms: default_max_backoff(),
            sim: None,
        }
    }
}

impl LighthouseOptions {
    /// The sweep start angles (horizontal, vertical), degrees.
    pub fn start_deg(&self) -> [f64; 2] {
        self.start_deg.unwrap_or(match self.angle_model {
            AngleModel::Planes => [90.0, 90.0],
            AngleModel::Spherical => [90.0, 0.0],
        })
    }

    /// The sweep directions (horizontal, vertical).
    pub fn direction(&self) -> [SweepDirection; 2] {
        self.direction.unwrap_or(match self.angle_model {
            AngleModel::Planes => [SweepDirection::Decreasing; 2],
            AngleModel::Spherical => [SweepDirection::Decreasing, SweepDirection::Increasing],
        })
    }

    /// The simulated station's options (defaults when the table is absent).
    pub fn sim_or_default(&self) -> LighthouseSim {
        self.sim.clone().unwrap_or_default()
    }

    /// Problems a parser cannot see, described for the user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.source == LighthouseSource::Serial
            && self.port.as_ref().is_none_or(|p| p.as_os_str().is_empty())
        {
            out.push(
                "lighthouse source = \"serial\" needs `port` (the timing board, e.g. \"/dev/ttyACM0\"), or use source = \"sim\""
                    .into(),
            );
        }
        if self.baud == 0 {
            out.push("lighthouse baud = 0; give the board's rate, e.g. 921600".into());
        }
        if !(self.rotor_rpm.is_finite() && (60.0..=60_000.0).contains(&self.rotor_rpm)) {
            out.push(format!(
                "lighthouse rotor_rpm = {} is out of range: 60 to 60000 (Lighthouse 1.0: 3600)",
                self.rotor_rpm
            ));
        }
        if !(self.tick_hz.is_finite() && (1e3..=1e10).contains(&self.tick_hz)) {
            out.push(format!(
                "lighthouse tick_hz = {} is out of range: 1e3 to 1e10",
                self.tick_hz
            ));
        }
        if self.start_deg().iter().any(|v| !v.is_finite()) {
            out.push("lighthouse start_deg holds a non-finite number".into());
        }
        if self.layout.is_some() && !self.photodiodes.is_empty() {
            out.push("lighthouse: give either `layout` (a file) or `photodiodes`, not both".into());
        }
        if self.layout.is_none()
            && self.photodiodes.is_empty()
            && self.source == LighthouseSource::Serial
        {
            out.push(
                "lighthouse needs the photodiode layout: `layout = \"file.toml\"` or `photodiodes = [{ position_m = [x, y, z] }, ...]`"
                    .into(),
            );
        }
        out.extend(layout_problems(&self.photodiodes));
        if self.min_photodiodes < 3 {
            out.push(format!(
                "lighthouse min_photodiodes = {} must be at least 3 (three ranges are unknown)",
                self.min_photodiodes
            ));
        }
        if !(self.max_residual_deg.is_finite() && self.max_residual_deg > 0.0) {
            out.push(format!(
                "lighthouse max_residual_deg = {} must be > 0",
                self.max_residual_deg
            ));
        }
        if self.memory_ms > 60_000 {
            out.push(format!(
                "lighthouse memory_ms = {} is out of range: 0 to 60000",
                self.memory_ms
            ));
        }
        if self.publish_hits && self.hits_sensor == self.sensor {
            out.push(format!(
                "lighthouse hits_sensor = {} is the pose's sensor; give another index (or publish_hits = false)",
                self.sensor
            ));
        }
        for (name, v) in [("sensor", self.sensor), ("hits_sensor", self.hits_sensor)] {
            if v >= 32 {
                out.push(format!("lighthouse {name} = {v} is out of range: 0 to 31"));
            }
        }
        for (name, v, lo, hi) in [
            ("watchdog_ms", self.watchdog_ms, 10, 600_000),
            (
                "reconnect_backoff_ms",
                self.reconnect_backoff_ms,
                1,
                600_000,
            ),
            (
                "max_reconnect_backoff_ms",
                self.max_reconnect_backoff_ms,
                self.reconnect_backoff_ms,
                600_000,
            ),
        ] {
            if !(lo..=hi).contains(&v) {
                out.push(format!(
                    "lighthouse {name} = {v} is out of range: {lo} to {hi}"
                ));
            }
        }
        if let Some(sim) = &self.sim {
            out.extend(sim.problems());
        }
        out
    }
}

/// Problems of a photodiode list.
pub fn layout_problems(photodiodes: &[Photodiode]) -> Vec<String> {
    let mut out = Vec::new();
    if photodiodes.len() > MAX_PHOTODIODES {
        out.push(format!(
            "{} photodiodes; at most {MAX_PHOTODIODES} are supported",
            photodiodes.len()
        ));
    }
    for (i, p) in photodiodes.iter().enumerate() {
        if p.position_m
            .iter()
            .any(|v| !(v.is_finite() && v.abs() <= 10.0))
        {
            out.push(format!(
                "photodiode {i}: position_m must be finite and within 10 m of the body's origin"
            ));
        }
        if let Some(n) = p.normal
            && !(n.iter().all(|v| v.is_finite()) && n.iter().map(|v| v * v).sum::<f64>() > 1e-12)
        {
            out.push(format!(
                "photodiode {i}: normal must be a finite non-zero vector"
            ));
        }
        for (j, q) in photodiodes[..i].iter().enumerate() {
            let d2: f64 = (0..3)
                .map(|k| (p.position_m[k] - q.position_m[k]).powi(2))
                .sum();
            if d2 < 1e-6 {
                out.push(format!(
                    "photodiodes {j} and {i} are less than 1 mm apart; a layout needs distinct points"
                ));
            }
        }
    }
    out
}

impl LighthouseSim {
    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if !self.station_in_display.is_finite() {
            out.push("lighthouse sim station_in_display holds a non-finite number".into());
        }
        if self.body.trajectory == Trajectory::RandomWalk {
            out.push(
                "lighthouse sim body: trajectory = \"random-walk\" is not supported (every other trajectory is)"
                    .into(),
            );
        }
        if self.body.trajectory == Trajectory::Csv && self.body.csv.is_none() {
            out.push("lighthouse sim body has trajectory = \"csv\" but no csv file".into());
        }
        if !(self.body.period_s.is_finite() && self.body.period_s > 0.0) {
            out.push(format!(
                "lighthouse sim body.period_s = {} must be > 0",
                self.body.period_s
            ));
        }
        let body_numbers = self
            .body
            .center_m
            .iter()
            .chain(&self.body.rotation_deg)
            .chain([&self.body.radius_m, &self.body.phase_deg]);
        if body_numbers.into_iter().any(|v| !v.is_finite()) || !self.body.mount.is_finite() {
            out.push("lighthouse sim body holds a non-finite number".into());
        }
        if !(self.jitter_ns.is_finite() && (0.0..=1e6).contains(&self.jitter_ns)) {
            out.push(format!(
                "lighthouse sim jitter_ns = {} is out of range: 0 to 1000000",
                self.jitter_ns
            ));
        }
        if !(0.0..=1.0).contains(&self.occlusion) {
            out.push(format!(
                "lighthouse sim occlusion = {} must be between 0 and 1",
                self.occlusion
            ));
        }
        for (name, v) in [
            ("half_fov_deg", self.half_fov_deg),
            ("acceptance_deg", self.acceptance_deg),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 90.0) {
                out.push(format!(
                    "lighthouse sim {name} = {v} is out of range: more than 0, less than 90"
                ));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lab_with_a_lighthouse_device_parses_and_refuses_what_is_wrong() {
        let ok = "[devices.lh]\ndriver = \"lighthouse\"\n[devices.lh.lighthouse]\nsource = \"sim\"\n[devices.lh.lighthouse.sim]\noccluded = [1]\n";
        let lab = crate::Lab::parse(ok, None).unwrap();
        let d = lab.device("lh").unwrap();
        assert_eq!(d.config.kind(), crate::DriverKind::Lighthouse);
        assert_eq!(d.config.kind().binary(), Some("trackbus-lighthouse"));
        let unknown = ok.replace("occluded", "ocluded");
        let e = crate::Lab::parse(&unknown, None).unwrap_err();
        let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
        assert!(msg.contains("line 6") && msg.contains("ocluded"), "{msg}");
        let serial = "[devices.lh]\ndriver = \"lighthouse\"\n[devices.lh.lighthouse]\nport = \"/dev/ttyACM0\"\n";
        let e = crate::Lab::parse(serial, None).unwrap_err().to_string();
        assert!(e.contains("photodiode layout"), "{e}");
    }

    #[test]
    fn defaults_depend_on_the_angle_model() {
        let mut o = LighthouseOptions::default();
        assert_eq!(o.start_deg(), [90.0, 90.0]);
        o.angle_model = AngleModel::Spherical;
        assert_eq!(o.start_deg(), [90.0, 0.0]);
        assert_eq!(o.direction()[1], SweepDirection::Increasing);
        o.start_deg = Some([0.0, 0.0]);
        assert_eq!(o.start_deg(), [0.0, 0.0]);
    }

    #[test]
    fn problems_are_explained() {
        let o = LighthouseOptions::default();
        let p = o.problems().join("\n");
        assert!(p.contains("needs `port`"), "{p}");
        assert!(p.contains("layout"), "{p}");
        let o = LighthouseOptions {
            source: LighthouseSource::Sim,
            min_photodiodes: 2,
            photodiodes: vec![
                Photodiode {
                    position_m: [0.0; 3],
                    normal: None,
                },
                Photodiode {
                    position_m: [0.0, 0.0, 0.0001],
                    normal: Some([0.0; 3]),
                },
            ],
            ..LighthouseOptions::default()
        };
        let p = o.problems().join("\n");
        assert!(p.contains("at least 3"), "{p}");
        assert!(p.contains("less than 1 mm"), "{p}");
        assert!(p.contains("non-zero"), "{p}");
        let sim = LighthouseOptions {
            source: LighthouseSource::Sim,
            ..LighthouseOptions::default()
        };
        assert_eq!(sim.problems(), Vec::<String>::new());
    }
}
