//! `[devices.<id>.sim]`: options of the simulated tracker (`driver = "sim"`).

use std::path::PathBuf;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform written as a translation and three angles.
///
/// `rotation_deg = [rx, ry, rz]` is applied as `Rz · Ry · Rx` (roll about x
/// first, then pitch about y, then yaw about z, all about fixed axes).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Offset {
    /// Translation, metres.
    #[serde(default)]
    pub translation_m: [f64; 3],
    /// Rotation angles, degrees.
    #[serde(default)]
    pub rotation_deg: [f64; 3],
}

impl Offset {
    /// The transform.
    pub fn isometry(&self) -> Isometry3<f64> {
        let [rx, ry, rz] = self.rotation_deg.map(f64::to_radians);
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.translation_m)),
            UnitQuaternion::from_euler_angles(rx, ry, rz),
        )
    }

    /// True when every number is finite.
    pub fn is_finite(&self) -> bool {
        self.translation_m
            .iter()
            .chain(&self.rotation_deg)
            .all(|v| v.is_finite())
    }
}

/// The path a simulated sensor's body follows, in display coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Trajectory {
    /// Stays at `center_m` with orientation `rotation_deg`.
    Static,
    /// A circle of `radius_m` in the screen-parallel (x-y) plane around
    /// `center_m`, one turn per `period_s`, turning about z as it goes.
    Circle,
    /// A figure-eight (1:2 Lissajous) in the x-y plane with `radius_m`
    /// half-width, one loop per `period_s`, nodding and turning as it goes.
    #[default]
    FigureEight,
    /// A bounded random walk around `center_m` (an Ornstein–Uhlenbeck process
    /// with `radius_m` spread and `period_s` correlation time).
    RandomWalk,
    /// Poses scripted in the CSV file `csv`: `t_s,x_m,y_m,z_m,qw,qx,qy,qz`
    /// per line, interpolated, repeated after the last row.
    Csv,
    /// Held still at `center_m` by a simulated person: hand tremor of
    /// `tremor_m` at 8–12 Hz plus a constant placement error (`hold_error_m`,
    /// `hold_error_deg`). The "pose me" scenario of registration. With
    /// `hold_s > 0` the person holds for `hold_s`, then takes `move_s` to
    /// move to the next of `hold_points_m` (or, with one point, away and
    /// back), and so on, as someone doing a multi-point registration or
    /// repeating a capture would.
    Hold,
}

/// One simulated sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSensor {
    /// Path of the tracked body.
    #[serde(default)]
    pub trajectory: Trajectory,
    /// Centre of the path in display coordinates, metres.
    #[serde(default = "default_center")]
    pub center_m: [f64; 3],
    /// Size of the path, metres.
    #[serde(default = "default_radius")]
    pub radius_m: f64,
    /// Time for one loop (or correlation time of the random walk), seconds.
    #[serde(default = "default_period")]
    pub period_s: f64,
    /// Phase along the path, degrees.
    #[serde(default)]
    pub phase_deg: f64,
    /// Base orientation of the body, `[rx, ry, rz]` degrees as in [`Offset`].
    #[serde(default)]
    pub rotation_deg: [f64; 3],
    /// Script for `trajectory = "csv"`; relative paths are relative to the lab file.
    #[serde(default)]
    pub csv: Option<PathBuf>,
    /// Where the sensor sits on the body: `sensor_from_target`, the same
    /// meaning as a target offset in `registration.toml`. The ground truth is
    /// the body's pose; the tracker measures the sensor's.
    #[serde(default)]
    pub mount: Offset,
    /// Hand tremor amplitude for `trajectory = "hold"`, metres.
    #[serde(default = "default_tremor")]
    pub tremor_m: f64,
    /// Constant placement error for `trajectory = "hold"`, metres.
    #[serde(default)]
    pub hold_error_m: [f64; 3],
    /// Constant misalignment for `trajectory = "hold"`, degrees.
    #[serde(default)]
    pub hold_error_deg: [f64; 3],
    /// For `trajectory = "hold"`: the points held in turn, display
    /// coordinates, metres; empty (the default) means `center_m` only.
    #[serde(default)]
    pub hold_points_m: Vec<[f64; 3]>,
    /// For `trajectory = "hold"`: how long each hold lasts, seconds; 0 (the
    /// default) holds the first point for ever.
    #[serde(default)]
    pub hold_s: f64,
    /// For `trajectory = "hold"` with `hold_s > 0`: how long the move to the
    /// next point (or away and back) takes, seconds.
    #[serde(default = "default_move")]
    pub move_s: f64,
}

impl SimSensor {
    /// The points `trajectory = "hold"` visits: `hold_points_m`, or `center_m`.
    pub fn hold_points(&self) -> Vec<[f64; 3]> {
        if self.hold_points_m.is_empty() {
            vec![self.center_m]
        } else {
            self.hold_points_m.clone()
        }
    }
}

fn default_center() -> [f64; 3] {
    [0.0, 0.0, 0.5]
}
fn default_radius() -> f64 {
    0.15
}
fn default_period() -> f64 {
    4.0
}
fn default_tremor() -> f64 {
    0.0005
}
fn default_move() -> f64 {
    1.0
}

impl Default for SimSensor {
    fn default() -> Self {
        Self {
            trajectory: Trajectory::default(),
            center_m: default_center(),
            radius_m: default_radius(),
            period_s: default_period(),
            phase_deg: 0.0,
            rotation_deg: [0.0; 3],
            csv: None,
            mount: Offset::default(),
            tremor_m: default_tremor(),
            hold_error_m: [0.0; 3],
            hold_error_deg: [0.0; 3],
            hold_points_m: Vec::new(),
            hold_s: 0.0,
            move_s: default_move(),
        }
    }
}

/// Options of a simulated tracker: a model of a real 6-DOF tracker with its
/// own frame, noise, quantisation, dropouts and latency.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimOptions {
    /// The sensors; sensor `i` is entry `i`. Default: one figure-eight.
    #[serde(default = "default_sensors")]
    pub sensors: Vec<SimSensor>,
    /// Where the simulated tracker's own frame is: `tracker_from_display`.
    /// Registration has to find the inverse of this.
    #[serde(default)]
    pub tracker_from_display: Offset,
    /// Standard deviation of Gaussian position noise per axis, metres.
    #[serde(default)]
    pub position_noise_m: f64,
    /// Standard deviation of Gaussian orientation noise, degrees.
    #[serde(default)]
    pub orientation_noise_deg: f64,
    /// Position quantisation step, metres (0 = none).
    #[serde(default)]
    pub quantization_m: f64,
    /// Probability that a sample is lost between device and driver (its
    /// sequence number is used up, so the fusion service counts the gap).
    #[serde(default)]
    pub dropout: f64,
    /// Device latency: each sample describes the body this long before it is
    /// read, milliseconds.
    #[serde(default)]
    pub latency_ms: f64,
    /// Random seed; 0 picks one from the clock.
    #[serde(default)]
    pub seed: u64,
    /// Fault injection: every Nth sample carries NaN in its position (0 = never).
    #[serde(default)]
    pub nan_every: u64,
    /// Fault injection: every Nth sample carries a quaternion of norm 2 (0 = never).
    #[serde(default)]
    pub non_unit_every: u64,
    /// Where motion time 0 is: `start` (when this process starts
    /// streaming, the default) or `monotonic` (`CLOCK_MONOTONIC − epoch_s`,
    /// the same in every process, so a simulated camera in another process
    /// sees the same motion at the same instant; see docs/filters.md).
    #[serde(default)]
    pub time_base: crate::motion::TimeBase,
    /// For `time_base = "monotonic"`: the `CLOCK_MONOTONIC` second that is
    /// motion time 0.
    #[serde(default)]
    pub epoch_s: f64,
    /// Simulate a MARG IMU instead of a 6-DOF tracker: each sensor publishes
    /// raw gyroscope, accelerometer and magnetometer samples of its body's
    /// motion (the tracker frame is then the IMU's earth frame, NWU:
    /// `tracker_from_display` says where north and up are).
    #[serde(default)]
    pub imu: Option<SimImu>,
}

/// `[devices.<id>.sim.imu]`: the sensor model of a simulated MARG IMU (see
/// `trackbus_filters::generate`). Defaults are a consumer MEMS part like
/// seed 001's LSM9DS0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimImu {
    /// Constant gyroscope bias per axis, °/s.
    #[serde(default = "default_gyro_bias")]
    pub gyro_bias_deg_s: [f64; 3],
    /// White gyroscope noise per sample, °/s.
    #[serde(default = "default_gyro_noise")]
    pub gyro_noise_deg_s: f64,
    /// White accelerometer noise per sample and axis, m/s².
    #[serde(default = "default_accel_noise")]
    pub accel_noise_m_s2: f64,
    /// White magnetometer noise per sample and axis, µT.
    #[serde(default = "default_mag_noise")]
    pub mag_noise_ut: f64,
    /// Strength of the earth's field, µT.
    #[serde(default = "default_field")]
    pub field_ut: f64,
    /// Dip (inclination) of the field below the horizon, degrees.
    #[serde(default = "default_dip")]
    pub dip_deg: f64,
    /// Magnetometer dropouts: `[start, end)` intervals of motion time,
    /// seconds, in which samples carry no magnetometer.
    #[serde(default)]
    pub mag_dropouts_s: Vec<[f64; 2]>,
}

fn default_gyro_bias() -> [f64; 3] {
    [0.5, -0.4, 0.3]
}
fn default_gyro_noise() -> f64 {
    0.3
}
fn default_accel_noise() -> f64 {
    0.03
}
fn default_mag_noise() -> f64 {
    0.3
}
fn default_field() -> f64 {
    49.0
}
fn default_dip() -> f64 {
    66.0
}

impl Default for SimImu {
    fn default() -> Self {
        Self {
            gyro_bias_deg_s: default_gyro_bias(),
            gyro_noise_deg_s: default_gyro_noise(),
            accel_noise_m_s2: default_accel_noise(),
            mag_noise_ut: default_mag_noise(),
            field_ut: default_field(),
            dip_deg: default_dip(),
            mag_dropouts_s: Vec::new(),
        }
    }
}

impl SimImu {
    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (name, v) in [
            ("gyro_noise_deg_s", self.gyro_noise_deg_s),
            ("accel_noise_m_s2", self.accel_noise_m_s2),
            ("mag_noise_ut", self.mag_noise_ut),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                out.push(format!("imu.{name} = {v} must be a finite number >= 0"));
            }
        }
        if !(self.field_ut.is_finite() && self.field_ut > 0.0 && self.field_ut < 1e4) {
            out.push(format!(
                "imu.field_ut = {} must be > 0 (25 to 65 on earth)",
                self.field_ut
            ));
        }
        if !(self.dip_deg.is_finite() && self.dip_deg.abs() <= 90.0) {
            out.push(format!("imu.dip_deg = {} must be within ±90", self.dip_deg));
        }
        if self
            .gyro_bias_deg_s
            .iter()
            .any(|b| !(b.is_finite() && b.abs() < 1000.0))
        {
            out.push("imu.gyro_bias_deg_s must be finite numbers below 1000 °/s".to_owned());
        }
        for [a, b] in &self.mag_dropouts_s {
            if !(a.is_finite() && b.is_finite() && a < b) {
                out.push(format!(
                    "imu.mag_dropouts_s: [{a}, {b}] is not an interval (start < end)"
                ));
            }
        }
        out
    }
}

fn default_sensors() -> Vec<SimSensor> {
    vec![SimSensor::default()]
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            sensors: default_sensors(),
            tracker_from_display: Offset::default(),
            position_noise_m: 0.0,
            orientation_noise_deg: 0.0,
            quantization_m: 0.0,
            dropout: 0.0,
            latency_ms: 0.0,
            seed: 0,
            nan_every: 0,
            non_unit_every: 0,
            time_base: crate::motion::TimeBase::default(),
            epoch_s: 0.0,
            imu: None,
        }
    }
}

impl SimOptions {
    /// Problems a parser cannot see, described for the user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.sensors.is_empty() {
            out.push("sensors is empty; give at least one sensor".to_owned());
        }
        if self.sensors.len() > 32 {
            out.push(format!(
                "{} sensors; at most 32 are supported",
                self.sensors.len()
            ));
        }
        for (name, v) in [
            ("position_noise_m", self.position_noise_m),
            ("orientation_noise_deg", self.orientation_noise_deg),
            ("quantization_m", self.quantization_m),
            ("latency_ms", self.latency_ms),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                out.push(format!("{name} = {v} must be a finite number >= 0"));
            }
        }
        if !(0.0..=1.0).contains(&self.dropout) {
            out.push(format!(
                "dropout = {} must be between 0 and 1",
                self.dropout
            ));
        }
        if let Some(imu) = &self.imu {
            out.extend(imu.problems());
        }
        if !self.epoch_s.is_finite() {
            out.push(format!(
                "epoch_s = {} must be a finite number",
                self.epoch_s
            ));
        }
        if !self.tracker_from_display.is_finite() {
            out.push("tracker_from_display holds a non-finite number".to_owned());
        }
        for (i, s) in self.sensors.iter().enumerate() {
            if !(s.period_s.is_finite() && s.period_s > 0.0) {
                out.push(format!(
                    "sensors[{i}].period_s = {} must be > 0",
                    s.period_s
                ));
            }
            if !(s.radius_m.is_finite() && s.radius_m >= 0.0) {
                out.push(format!(
                    "sensors[{i}].radius_m = {} must be >= 0",
                    s.radius_m
                ));
            }
            if s.trajectory == Trajectory::Csv && s.csv.is_none() {
                out.push(format!(
                    "sensors[{i}] has trajectory = \"csv\" but no csv file"
                ));
            }
            if !s.mount.is_finite() {
                out.push(format!("sensors[{i}].mount holds a non-finite number"));
            }
            if !(s.hold_s.is_finite() && s.hold_s >= 0.0) {
                out.push(format!("sensors[{i}].hold_s = {} must be >= 0", s.hold_s));
            }
            if s.hold_s > 0.0 && !(s.move_s.is_finite() && s.move_s > 0.0) {
                out.push(format!(
                    "sensors[{i}].move_s = {} must be > 0 when hold_s is set",
                    s.move_s
                ));
            }
            let pose_numbers = s
                .center_m
                .iter()
                .chain(&s.rotation_deg)
                .chain(&s.hold_error_m)
                .chain(&s.hold_error_deg)
                .chain([&s.phase_deg, &s.tremor_m, &s.move_s]);
            if pose_numbers.into_iter().any(|v| !v.is_finite()) {
                out.push(format!(
                    "sensors[{i}] holds a non-finite number (center_m, rotation_deg, phase_deg, tremor_m, hold_error_m, hold_error_deg or move_s)"
                ));
            }
            if s.hold_points_m.iter().flatten().any(|v| !v.is_finite()) {
                out.push(format!(
                    "sensors[{i}].hold_points_m holds a non-finite number"
                ));
            }
        }
        out
    }
}
