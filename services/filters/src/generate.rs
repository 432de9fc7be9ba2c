//! SIMULATION, not a device: a model of a MARG IMU (gyroscope,
//! accelerometer, magnetometer) carried along a known orientation, for tests
//! and for the simulated IMU of `trackbus-sim`.
//!
//! The model, per sample at time `t` with true orientation `q(t)` (sensor →
//! earth, NWU) and true body rate `ω(t)` (sensor frame):
//! - gyro = ω + b + n_g, with a constant bias `b` plus an optional random
//!   walk of the bias, and white noise `n_g`;
//! - accel = q* ⊗ (0, 0, g) ⊗ q + n_a: the specific force of a sensor that
//!   does not accelerate, +1 g up (the Madgwick convention);
//! - mag = q* ⊗ B ⊗ q + n_m, with the earth field `B = F·(cos δ, 0, −sin δ)`
//!   of strength F and dip (inclination) δ below the horizon, north along x;
//! - during a magnetometer dropout the mag reads all zeros (and the sample
//!   says so), as a MARG driver publishes a sample whose mag is invalid.
//!
//! Everything is a pure function of the configuration, the seed and the
//! times asked for.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use crate::madgwick::ImuReading;
use crate::quat::{self, Quat};

/// Standard gravity, m/s².
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// Settings of the simulated sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuModelConfig {
    /// Constant gyroscope bias, rad/s.
    pub gyro_bias_rad_s: [f64; 3],
    /// Random walk of the bias: its standard deviation grows by this per
    /// √s, rad/s/√s (0 = constant bias).
    pub gyro_bias_walk: f64,
    /// White gyroscope noise per sample, standard deviation, rad/s.
    pub gyro_noise_rad_s: f64,
    /// White accelerometer noise per sample and axis, m/s².
    pub accel_noise_m_s2: f64,
    /// White magnetometer noise per sample and axis, µT.
    pub mag_noise_ut: f64,
    /// Gravity, m/s².
    pub gravity_m_s2: f64,
    /// Strength of the earth's field, µT (25 to 65 on earth).
    pub field_ut: f64,
    /// Dip (inclination) of the field below the horizon, degrees (about
    /// 66° in Liverpool, where seed 001's tracker was built).
    pub dip_deg: f64,
    /// Intervals `[start, end)` of seconds in which the magnetometer
    /// delivers nothing.
    pub mag_dropouts: Vec<(f64, f64)>,
    /// Random seed.
    pub seed: u64,
}

impl Default for ImuModelConfig {
    /// A consumer MEMS MARG like the LSM9DS0 of seed 001, roughly: 0.5°/s
    /// bias on each axis, 0.3°/s noise per sample, 0.03 m/s², 0.3 µT.
    fn default() -> Self {
        Self {
            gyro_bias_rad_s: [
                0.5_f64.to_radians(),
                -0.4_f64.to_radians(),
                0.3_f64.to_radians(),
            ],
            gyro_bias_walk: 0.0,
            gyro_noise_rad_s: 0.3_f64.to_radians(),
            accel_noise_m_s2: 0.03,
            mag_noise_ut: 0.3,
            gravity_m_s2: STANDARD_GRAVITY,
            field_ut: 49.0,
            dip_deg: 66.0,
            mag_dropouts: Vec::new(),
            seed: 1,
        }
    }
}

impl ImuModelConfig {
    /// A noise-free, bias-free sensor (for exactness tests).
    pub fn ideal() -> Self {
        Self {
            gyro_bias_rad_s: [0.0; 3],
            gyro_noise_rad_s: 0.0,
            accel_noise_m_s2: 0.0,
            mag_noise_ut: 0.0,
            ..Self::default()
        }
    }

    /// The earth field in NWU, µT.
    pub fn field_earth(&self) -> [f64; 3] {
        let d = self.dip_deg.to_radians();
        [self.field_ut * d.cos(), 0.0, -self.field_ut * d.sin()]
    }

    /// Problems with the numbers, for a user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (name, v) in [
            ("gyro_bias_walk", self.gyro_bias_walk),
            ("gyro_noise", self.gyro_noise_rad_s),
            ("accel_noise", self.accel_noise_m_s2),
            ("mag_noise", self.mag_noise_ut),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                out.push(format!("{name} = {v} must be a finite number >= 0"));
            }
        }
        if !(self.field_ut.is_finite() && self.field_ut > 0.0) {
            out.push(format!("field_ut = {} must be > 0", self.field_ut));
        }
        if !(self.gravity_m_s2.is_finite() && self.gravity_m_s2 > 0.0) {
            out.push(format!("gravity = {} must be > 0", self.gravity_m_s2));
        }
        if !(self.dip_deg.is_finite() && self.dip_deg.abs() <= 90.0) {
            out.push(format!("dip_deg = {} must be within ±90", self.dip_deg));
        }
        if self.gyro_bias_rad_s.iter().any(|b| !b.is_finite()) {
            out.push("gyro bias holds a non-finite number".to_owned());
        }
        for (a, b) in &self.mag_dropouts {
            if !(a.is_finite() && b.is_finite() && a < b) {
                out.push(format!(
                    "magnetometer dropout [{a}, {b}) is not an interval"
                ));
            }
        }
        out
    }
}

/// One simulated reading and the truth it was made from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimReading {
    /// What the sensor reports.
    pub reading: ImuReading,
    /// The magnetometer delivered (false during a dropout).
    pub mag_valid: bool,
    /// The gyro bias at this sample, rad/s.
    pub bias: [f64; 3],
}

/// A simulated MARG sensor.
#[derive(Debug, Clone)]
pub struct ImuModel {
    config: ImuModelConfig,
    rng: StdRng,
    walk: [f64; 3],
    last_t: Option<f64>,
}

impl ImuModel {
    /// A sensor with `config`.
    pub fn new(config: ImuModelConfig) -> Self {
        let rng = StdRng::seed_from_u64(config.seed);
        Self {
            config,
            rng,
            walk: [0.0; 3],
            last_t: None,
        }
    }

    /// The settings.
    pub fn config(&self) -> &ImuModelConfig {
        &self.config
    }

    /// The magnetometer is in a dropout at `t_s`.
    pub fn mag_dropped(&self, t_s: f64) -> bool {
        self.config
            .mag_dropouts
            .iter()
            .any(|(a, b)| t_s >= *a && t_s < *b)
    }

    fn normal(&mut self, sigma: f64) -> f64 {
        if sigma > 0.0 {
            sigma * self.rng.sample::<f64, _>(StandardNormal)
        } else {
            0.0
        }
    }

    /// The reading at `t_s` of a sensor with true orientation `q` (sensor →
    /// earth) turning at body rate `omega` (rad/s, sensor frame). Calls must
    /// come with non-decreasing `t_s` (the bias walk integrates).
    pub fn reading(&mut self, t_s: f64, q: &Quat, omega: &[f64; 3]) -> SimReading {
        let dt = self.last_t.map(|l| (t_s - l).max(0.0)).unwrap_or(0.0);
        self.last_t = Some(t_s);
        if self.config.gyro_bias_walk > 0.0 && dt > 0.0 {
            let s = self.config.gyro_bias_walk * dt.sqrt();
            for k in 0..3 {
                self.walk[k] += self.normal(s);
            }
        }
        let c = &self.config;
        let bias = [
            c.gyro_bias_rad_s[0] + self.walk[0],
            c.gyro_bias_rad_s[1] + self.walk[1],
            c.gyro_bias_rad_s[2] + self.walk[2],
        ];
        let (gn, an, mn) = (c.gyro_noise_rad_s, c.accel_noise_m_s2, c.mag_noise_ut);
        let qi = quat::conj(q);
        let accel_true = quat::rotate(&qi, &[0.0, 0.0, c.gravity_m_s2]);
        let mag_true = quat::rotate(&qi, &c.field_earth());
        let mag_valid = !self.mag_dropped(t_s);
        let mut r = ImuReading::default();
        for k in 0..3 {
            r.gyro[k] = omega[k] + bias[k] + self.normal(gn);
            r.accel[k] = accel_true[k] + self.normal(an);
        }
        for (out, truth) in r.mag.iter_mut().zip(mag_true) {
            let noise = self.normal(mn);
            *out = if mag_valid { truth + noise } else { 0.0 };
        }
        SimReading {
            reading: r,
            mag_valid,
            bias,
        }
    }
}

/// A rotation over time: the true orientation of the sensor, sensor →
/// earth (NWU).
pub trait RotationProfile {
    /// Orientation at `t_s`.
    fn orientation(&self, t_s: f64) -> Quat;

    /// Body rate at `t_s`, rad/s in the sensor frame, by a central
    /// difference of [`RotationProfile::orientation`] (ω = log(q(t−h)* ⊗
    /// q(t+h)) / 2h, accurate to ~1e-9 rad/s for smooth profiles).
    fn body_rate(&self, t_s: f64) -> [f64; 3] {
        let h = 1e-5;
        let a = self.orientation(t_s - h);
        let b = self.orientation(t_s + h);
        let v = quat::log(&quat::mul(&quat::conj(&a), &b));
        [v[0] / (2.0 * h), v[1] / (2.0 * h), v[2] / (2.0 * h)]
    }
}

/// A sensor held still at one orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Still(pub Quat);

impl RotationProfile for Still {
    fn orientation(&self, _t_s: f64) -> Quat {
        self.0
    }
    fn body_rate(&self, _t_s: f64) -> [f64; 3] {
        [0.0; 3]
    }
}

/// A hand turning about: roll, pitch and yaw each a sine of its own
/// amplitude and frequency about a base orientation, plus a steady turn in
/// heading (`yaw_rate_rad_s`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandMotion {
    /// Amplitudes of roll, pitch, yaw, radians.
    pub amplitude_rad: [f64; 3],
    /// Frequencies of roll, pitch, yaw, Hz.
    pub frequency_hz: [f64; 3],
    /// Steady heading turn, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Orientation at the centre of the motion.
    pub base: Quat,
}

impl Default for HandMotion {
    /// ±40° roll at 0.3 Hz, ±25° pitch at 0.23 Hz, ±60° yaw at 0.11 Hz.
    fn default() -> Self {
        Self {
            amplitude_rad: [40f64.to_radians(), 25f64.to_radians(), 60f64.to_radians()],
            frequency_hz: [0.3, 0.23, 0.11],
            yaw_rate_rad_s: 0.0,
            base: quat::IDENTITY,
        }
    }
}

impl RotationProfile for HandMotion {
    fn orientation(&self, t_s: f64) -> Quat {
        let tau = std::f64::consts::TAU;
        let a = |k: usize| self.amplitude_rad[k] * (tau * self.frequency_hz[k] * t_s).sin();
        let q = quat::from_euler(a(0), a(1), a(2) + self.yaw_rate_rad_s * t_s);
        quat::mul(&self.base, &q)
    }
}

/// One generated sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Generated {
    /// Time, seconds from the start.
    pub t_s: f64,
    /// True orientation, sensor → earth (NWU).
    pub truth: Quat,
    /// The simulated reading.
    pub sim: SimReading,
}

/// `duration_s` of samples at `rate_hz` from `profile` through `model`,
/// the first at t = 0.
pub fn generate(
    profile: &dyn RotationProfile,
    model: &mut ImuModel,
    rate_hz: f64,
    duration_s: f64,
) -> Vec<Generated> {
    let n = (duration_s * rate_hz).floor().max(0.0) as usize;
    (0..n)
        .map(|k| {
            let t_s = k as f64 / rate_hz;
            let truth = profile.orientation(t_s);
            let sim = model.reading(t_s, &truth, &profile.body_rate(t_s));
            Generated { t_s, truth, sim }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_still_sensor_reads_gravity_up_and_the_dipped_field() {
        let mut m = ImuModel::new(ImuModelConfig::ideal());
        let r = m.reading(0.0, &quat::IDENTITY, &[0.0; 3]).reading;
        assert!((r.accel[2] - STANDARD_GRAVITY).abs() < 1e-12);
        // Dip 66°: the field points north and down.
        let dip = (-r.mag[2]).atan2(r.mag[0]).to_degrees();
        assert!((dip - 66.0).abs() < 1e-9, "{dip}");
        assert!((quat::norm3(&r.mag) - 49.0).abs() < 1e-9);
        // Turned 90° about z (facing west), north is now along −y.
        let q = quat::exp(&[0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let r = m.reading(0.1, &q, &[0.0; 3]).reading;
        assert!(r.mag[0].abs() < 1e-9 && r.mag[1] < -19.0, "{:?}", r.mag);
    }

    #[test]
    fn body_rate_integrates_back_to_the_profile() {
        let p = HandMotion::default();
        let mut q = p.orientation(0.0);
        let dt = 1e-4;
        for k in 0..20_000 {
            let w = p.body_rate((k as f64 + 0.5) * dt);
            q = quat::mul(&q, &quat::exp(&[w[0] * dt, w[1] * dt, w[2] * dt]));
        }
        let err = quat::angle_between(&q, &p.orientation(2.0));
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn noise_bias_and_dropout_are_as_configured() {
        let c = ImuModelConfig {
            mag_dropouts: vec![(1.0, 2.0)],
            ..ImuModelConfig::default()
        };
        let mut m = ImuModel::new(c.clone());
        let n = 20_000;
        let (mut mean, mut sq) = (0.0, 0.0);
        for k in 0..n {
            let r = m.reading(3.0 + k as f64 * 1e-3, &quat::IDENTITY, &[0.0; 3]);
            let g = r.reading.gyro[0];
            mean += g;
            sq += (g - c.gyro_bias_rad_s[0]).powi(2);
        }
        mean /= n as f64;
        let sigma = (sq / n as f64).sqrt();
        assert!((mean - c.gyro_bias_rad_s[0]).abs() < 4.0 * c.gyro_noise_rad_s / (n as f64).sqrt());
        assert!((sigma / c.gyro_noise_rad_s - 1.0).abs() < 0.03, "{sigma}");
        let mut m = ImuModel::new(c);
        assert!(m.reading(0.5, &quat::IDENTITY, &[0.0; 3]).mag_valid);
        let d = m.reading(1.5, &quat::IDENTITY, &[0.0; 3]);
        assert!(!d.mag_valid);
        assert_eq!(d.reading.mag, [0.0; 3]);
        assert!(m.reading(2.0, &quat::IDENTITY, &[0.0; 3]).mag_valid);
    }
}
