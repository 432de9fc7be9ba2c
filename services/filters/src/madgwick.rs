//! Madgwick's gradient-descent orientation filter for MARG (gyroscope,
//! accelerometer, magnetometer) and IMU (gyroscope, accelerometer) sensors,
//! with the gyroscope bias drift compensation of his report (S. O. H.
//! Madgwick, "An efficient orientation filter for inertial and
//! inertial/magnetic sensor arrays", 2010, §3.5 and §7; the filter seed 001
//! runs on its Mbed board).
//!
//! Conventions (those of `../shared/DESIGN.md`, the same as the PyPI `ahrs`
//! package, against which the tests were cross-checked):
//! - the estimate `q = [w, x, y, z]` maps the sensor frame to the earth
//!   frame: `v_earth = q ⊗ v_sensor ⊗ q*`;
//! - the earth frame is NWU: x north, y west, z up;
//! - the accelerometer reads +1 g **up** at rest (specific force); accel and
//!   mag are normalised, so they can be in any unit; gyro is rad/s;
//! - each step is an explicit Euler step `q += q̇·Δt` then a renormalisation;
//! - the initial estimate is the identity (or, with [`Initial::AccelMag`],
//!   the orientation the first accelerometer/magnetometer reading gives);
//! - a zero magnetometer makes that sample an IMU update; a zero
//!   accelerometer makes it pure gyroscope integration.
//!
//! Unlike `ahrs`, an exactly zero gyroscope is a valid reading (a sensor
//! at rest with a perfect gyro still converges), and a sample whose mag is
//! zero uses the Δt it was given (ahrs falls back to its nominal period).
//!
//! Every input is untrusted: a sample with a non-finite number, an absurd
//! rate, or a Δt that is not positive or longer than
//! [`MadgwickConfig::max_dt_s`] is skipped and counted, and never changes the
//! estimate.

use crate::quat::{self, Quat};

/// How the estimate starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Initial {
    /// The identity, as in Madgwick's report and `ahrs`: the filter
    /// converges from there at a rate set by β.
    #[default]
    Identity,
    /// The orientation the first sample with an accelerometer reading gives
    /// (tilt from gravity, heading from the magnetometer's horizontal part,
    /// or heading 0 without one): no convergence transient.
    AccelMag,
}

/// Settings of one filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MadgwickConfig {
    /// β: gain of the gradient step, rad/s. Madgwick's report derives
    /// β = √(3/4)·ω̃β from the gyroscope's mean measurement error ω̃β; 0.033
    /// (ω̃β ≈ 2.2°/s) to 0.1 are usual.
    pub beta: f64,
    /// ζ: gain of the gyroscope bias drift compensation, rad/s²
    /// (ζ = √(3/4)·ω̃ζ from the bias drift rate ω̃ζ); 0 turns it off.
    pub zeta: f64,
    /// Start from the identity or from the first reading.
    pub initial: Initial,
    /// Use the magnetometer; false runs the IMU update on every sample.
    pub use_mag: bool,
    /// A Δt longer than this (a gap in the stream, a driver restart) is not
    /// integrated: the sample is skipped, counted, and the clock resyncs.
    pub max_dt_s: f64,
    /// A gyroscope axis beyond this is absurd (a unit mix-up, a corrupt
    /// sample): skipped and counted, rad/s.
    pub max_gyro_rad_s: f64,
}

impl Default for MadgwickConfig {
    fn default() -> Self {
        Self {
            beta: 0.1,
            zeta: 0.0,
            initial: Initial::Identity,
            use_mag: true,
            max_dt_s: 1.0,
            max_gyro_rad_s: 100.0,
        }
    }
}

/// Why a configuration is refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// β must be finite and ≥ 0.
    #[error("beta = {0} must be a finite number >= 0 (0.033 to 0.1 are usual)")]
    Beta(f64),
    /// ζ must be finite and ≥ 0.
    #[error("zeta = {0} must be a finite number >= 0 (0 turns bias compensation off)")]
    Zeta(f64),
    /// `max_dt_s` must be positive and finite.
    #[error("max_dt_s = {0} must be a finite number > 0")]
    MaxDt(f64),
    /// `max_gyro_rad_s` must be positive and finite.
    #[error("max_gyro_rad_s = {0} must be a finite number > 0")]
    MaxGyro(f64),
}

impl MadgwickConfig {
    /// Checks the numbers.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return Err(ConfigError::Beta(self.beta));
        }
        if !(self.zeta.is_finite() && self.zeta >= 0.0) {
            return Err(ConfigError::Zeta(self.zeta));
        }
        if !(self.max_dt_s.is_finite() && self.max_dt_s > 0.0) {
            return Err(ConfigError::MaxDt(self.max_dt_s));
        }
        if !(self.max_gyro_rad_s.is_finite() && self.max_gyro_rad_s > 0.0) {
            return Err(ConfigError::MaxGyro(self.max_gyro_rad_s));
        }
        Ok(())
    }
}

/// One reading. A zero (or absent, all-zero) accelerometer or magnetometer
/// means "no reading" for that part.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImuReading {
    /// Angular rate, rad/s, sensor frame.
    pub gyro: [f64; 3],
    /// Specific force, any unit (+1 g up at rest); zero = absent.
    pub accel: [f64; 3],
    /// Magnetic field, any unit; zero = absent.
    pub mag: [f64; 3],
}

/// Which update a sample got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Update {
    /// The MARG update (gyro, accel and mag).
    Marg,
    /// The IMU update (gyro and accel; no or zero magnetometer).
    Imu,
    /// Gyroscope integration only (zero accelerometer).
    GyroOnly,
    /// The first sample of a clocked stream: it starts the clock (and, with
    /// [`Initial::AccelMag`], sets the estimate) but has no Δt to integrate.
    Started,
}

impl Update {
    /// The magnetometer contributed to the estimate.
    pub fn magnetic(self) -> bool {
        self == Self::Marg
    }
}

/// Why a sample was skipped. The estimate is unchanged.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Skip {
    /// A number of the sample is NaN or infinite (or its norm overflows).
    #[error("the sample holds a non-finite number")]
    NonFinite,
    /// A gyroscope axis is beyond `max_gyro_rad_s`.
    #[error("a gyroscope axis reads {0:.3e} rad/s, beyond the plausible range")]
    AbsurdGyro(f64),
    /// The sample is not later than the previous one.
    #[error("the sample is not later than the previous one (dt = {0:.3e} s)")]
    NotLater(f64),
    /// The gap since the previous sample is longer than `max_dt_s`; the
    /// clock resyncs on this sample.
    #[error("a gap of {0:.3} s since the previous sample: not integrated, clock resynced")]
    Gap(f64),
    /// Δt is not finite.
    #[error("dt is not a finite number")]
    BadDt,
}

/// Counts of what the filter did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// MARG updates.
    pub marg: u64,
    /// IMU updates.
    pub imu: u64,
    /// Gyro-only updates.
    pub gyro_only: u64,
    /// Samples skipped: non-finite numbers.
    pub non_finite: u64,
    /// Samples skipped: absurd gyroscope.
    pub absurd: u64,
    /// Samples skipped: not later than the previous one.
    pub not_later: u64,
    /// Samples skipped: a gap longer than `max_dt_s`.
    pub gaps: u64,
}

impl Counters {
    /// Every skipped sample.
    pub fn skipped(&self) -> u64 {
        self.non_finite + self.absurd + self.not_later + self.gaps
    }
}

/// A Madgwick filter: its estimate, gyro bias estimate, clock and counters.
#[derive(Debug, Clone, PartialEq)]
pub struct Madgwick {
    config: MadgwickConfig,
    q: Quat,
    bias: [f64; 3],
    last_t_s: Option<f64>,
    aligned: bool,
    counters: Counters,
}

impl Madgwick {
    /// A filter at its initial estimate.
    pub fn new(config: MadgwickConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            q: quat::IDENTITY,
            bias: [0.0; 3],
            last_t_s: None,
            aligned: false,
            counters: Counters::default(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &MadgwickConfig {
        &self.config
    }

    /// The estimate `[w, x, y, z]`, sensor → earth (NWU).
    pub fn quaternion(&self) -> Quat {
        self.q
    }

    /// The gyroscope bias estimate, rad/s (zero unless ζ > 0).
    pub fn gyro_bias(&self) -> [f64; 3] {
        self.bias
    }

    /// What the filter did so far.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Back to the initial estimate, with no clock (counters are kept).
    pub fn reset(&mut self) {
        self.q = quat::IDENTITY;
        self.bias = [0.0; 3];
        self.last_t_s = None;
        self.aligned = false;
    }

    /// A sample taken at `t_s` seconds (any origin): Δt comes from the
    /// previous accepted sample's time. The first sample starts the clock.
    pub fn update_at(&mut self, t_s: f64, r: &ImuReading) -> Result<Update, Skip> {
        if !t_s.is_finite() {
            self.counters.non_finite += 1;
            return Err(Skip::NonFinite);
        }
        self.check(r)?;
        let Some(last) = self.last_t_s else {
            self.last_t_s = Some(t_s);
            self.align(r);
            return Ok(Update::Started);
        };
        let dt = t_s - last;
        if dt <= 0.0 {
            self.counters.not_later += 1;
            return Err(Skip::NotLater(dt));
        }
        if dt > self.config.max_dt_s {
            self.counters.gaps += 1;
            self.last_t_s = Some(t_s);
            return Err(Skip::Gap(dt));
        }
        self.last_t_s = Some(t_s);
        Ok(self.integrate(r, dt))
    }

    /// A sample taken at `t_nanos` of a monotonic clock (a `t_sample`).
    pub fn update_at_nanos(&mut self, t_nanos: u64, r: &ImuReading) -> Result<Update, Skip> {
        // 1e5 s of uptime in f64 seconds still resolves 1e-11 s.
        self.update_at(t_nanos as f64 * 1e-9, r)
    }

    /// A sample `dt_s` seconds after the previous one (a fixed-rate stream:
    /// every sample, the first included, is integrated).
    pub fn update_dt(&mut self, dt_s: f64, r: &ImuReading) -> Result<Update, Skip> {
        if !dt_s.is_finite() {
            self.counters.non_finite += 1;
            return Err(Skip::BadDt);
        }
        self.check(r)?;
        if dt_s <= 0.0 {
            self.counters.not_later += 1;
            return Err(Skip::NotLater(dt_s));
        }
        if dt_s > self.config.max_dt_s {
            self.counters.gaps += 1;
            return Err(Skip::Gap(dt_s));
        }
        if !self.aligned {
            self.align(r);
        }
        Ok(self.integrate(r, dt_s))
    }

    fn check(&mut self, r: &ImuReading) -> Result<(), Skip> {
        let finite = r
            .gyro
            .iter()
            .chain(&r.accel)
            .chain(&r.mag)
            .all(|v| v.is_finite())
            && quat::norm3(&r.accel).is_finite()
            && quat::norm3(&r.mag).is_finite();
        if !finite {
            self.counters.non_finite += 1;
            return Err(Skip::NonFinite);
        }
        if let Some(g) = r
            .gyro
            .iter()
            .copied()
            .find(|g| g.abs() > self.config.max_gyro_rad_s)
        {
            self.counters.absurd += 1;
            return Err(Skip::AbsurdGyro(g));
        }
        Ok(())
    }

    fn align(&mut self, r: &ImuReading) {
        if self.aligned || self.config.initial != Initial::AccelMag {
            return;
        }
        let mag = if self.config.use_mag { r.mag } else { [0.0; 3] };
        if let Some(q) = orientation_from_accel_mag(&r.accel, &mag) {
            self.q = q;
            self.aligned = true;
        }
    }

    fn integrate(&mut self, r: &ImuReading, dt: f64) -> Update {
        let mag = if self.config.use_mag { r.mag } else { [0.0; 3] };
        let (q, bias, used) = step(
            &self.q,
            &self.bias,
            r,
            &mag,
            dt,
            self.config.beta,
            self.config.zeta,
        );
        // The step of finite, bounded inputs is finite; kept as a last line
        // of defence so the state can never be corrupted.
        if q.iter().chain(&bias).all(|v| v.is_finite()) {
            self.q = q;
            self.bias = bias;
        } else {
            self.counters.non_finite += 1;
            return Update::GyroOnly;
        }
        match used {
            Update::Marg => self.counters.marg += 1,
            Update::Imu => self.counters.imu += 1,
            _ => self.counters.gyro_only += 1,
        }
        used
    }
}

/// One filter step (Madgwick's report eq. 42–44 for the estimate, 47–49 for
/// the bias, as in his reference implementation): returns the new estimate,
/// the new bias estimate and which update it was.
#[allow(clippy::too_many_arguments)]
pub fn step(
    q: &Quat,
    bias: &[f64; 3],
    r: &ImuReading,
    mag: &[f64; 3],
    dt: f64,
    beta: f64,
    zeta: f64,
) -> (Quat, [f64; 3], Update) {
    let [qw, qx, qy, qz] = *q;
    let a_norm = quat::norm3(&r.accel);
    let mut used = Update::GyroOnly;
    // Normalised gradient ∇f/|∇f| (eq. 44); zero when there is none.
    let mut s = [0.0; 4];
    if a_norm > 0.0 {
        let a = [
            r.accel[0] / a_norm,
            r.accel[1] / a_norm,
            r.accel[2] / a_norm,
        ];
        // Objective function rows for gravity (eq. 25) and their Jacobian
        // (eq. 26), shared by both updates.
        let f1 = 2.0 * (qx * qz - qw * qy) - a[0];
        let f2 = 2.0 * (qw * qx + qy * qz) - a[1];
        let f3 = 2.0 * (0.5 - qx * qx - qy * qy) - a[2];
        let mut g = [
            -2.0 * qy * f1 + 2.0 * qx * f2,
            2.0 * qz * f1 + 2.0 * qw * f2 - 4.0 * qx * f3,
            -2.0 * qw * f1 + 2.0 * qz * f2 - 4.0 * qy * f3,
            2.0 * qx * f1 + 2.0 * qy * f2,
        ];
        let m_norm = quat::norm3(mag);
        if m_norm > 0.0 {
            used = Update::Marg;
            let m = [mag[0] / m_norm, mag[1] / m_norm, mag[2] / m_norm];
            // Magnetic distortion compensation (eq. 45–46): the measured
            // field in the earth frame, with its horizontal part put on
            // north, so the mag only corrects heading.
            let h = quat::rotate(q, &m);
            let bx = (h[0] * h[0] + h[1] * h[1]).sqrt();
            let bz = h[2];
            // Objective rows for the field (eq. 29 with b = [bx, 0, bz]).
            let f4 = 2.0 * bx * (0.5 - qy * qy - qz * qz) + 2.0 * bz * (qx * qz - qw * qy) - m[0];
            let f5 = 2.0 * bx * (qx * qy - qw * qz) + 2.0 * bz * (qw * qx + qy * qz) - m[1];
            let f6 = 2.0 * bx * (qw * qy + qx * qz) + 2.0 * bz * (0.5 - qx * qx - qy * qy) - m[2];
            // Jᵀ·f for those rows (eq. 30).
            g[0] +=
                -2.0 * bz * qy * f4 + (-2.0 * bx * qz + 2.0 * bz * qx) * f5 + 2.0 * bx * qy * f6;
            g[1] += 2.0 * bz * qz * f4
                + (2.0 * bx * qy + 2.0 * bz * qw) * f5
                + (2.0 * bx * qz - 4.0 * bz * qx) * f6;
            g[2] += (-4.0 * bx * qy - 2.0 * bz * qw) * f4
                + (2.0 * bx * qx + 2.0 * bz * qz) * f5
                + (2.0 * bx * qw - 4.0 * bz * qy) * f6;
            g[3] += (-4.0 * bx * qz + 2.0 * bz * qx) * f4
                + (-2.0 * bx * qw + 2.0 * bz * qy) * f5
                + 2.0 * bx * qx * f6;
        } else {
            used = Update::Imu;
        }
        // A zero gradient: the reading agrees exactly with the estimate
        // (nothing to correct, the reading was still used).
        if let Some(n) = quat::normalized(&g) {
            s = n;
        }
    }
    let mut b = *bias;
    if zeta > 0.0 && s != [0.0; 4] {
        // Direction of the gyroscope error (eq. 47): ω_ε = 2 q̂* ⊗ ŝ.
        let e = quat::mul(&quat::conj(q), &s);
        for k in 0..3 {
            b[k] += 2.0 * e[k + 1] * dt * zeta;
        }
    }
    // Bias-compensated rate (eq. 49) and its quaternion derivative (eq. 12).
    let w = [r.gyro[0] - b[0], r.gyro[1] - b[1], r.gyro[2] - b[2]];
    let dq = quat::mul(q, &[0.0, w[0], w[1], w[2]]);
    let mut next = [0.0; 4];
    for k in 0..4 {
        // Eq. 43–44: q̇ = ½ q ⊗ ω − β ŝ; explicit Euler step.
        next[k] = q[k] + (0.5 * dq[k] - beta * s[k]) * dt;
    }
    let next = quat::normalized(&next).unwrap_or(*q);
    (next, b, used)
}

/// The orientation (sensor → earth, NWU) one accelerometer reading and, if
/// nonzero, one magnetometer reading give: z from gravity, x (north) from
/// the field's horizontal part, or from the sensor's x axis without a field.
/// `None` without an accelerometer reading, or when the field is parallel
/// to gravity.
pub fn orientation_from_accel_mag(accel: &[f64; 3], mag: &[f64; 3]) -> Option<Quat> {
    let an = quat::norm3(accel);
    if !(an > 0.0 && an.is_finite()) {
        return None;
    }
    let z = [accel[0] / an, accel[1] / an, accel[2] / an];
    let horizontal = |v: &[f64; 3]| {
        let d = v[0] * z[0] + v[1] * z[1] + v[2] * z[2];
        let h = [v[0] - d * z[0], v[1] - d * z[1], v[2] - d * z[2]];
        let n = quat::norm3(&h);
        let scale = quat::norm3(v);
        (n > 1e-6 * scale && n.is_finite()).then(|| [h[0] / n, h[1] / n, h[2] / n])
    };
    let x = if quat::norm3(mag) > 0.0 {
        horizontal(mag)?
    } else {
        horizontal(&[1.0, 0.0, 0.0]).or_else(|| horizontal(&[0.0, 1.0, 0.0]))?
    };
    // y = z × x (west).
    let y = [
        z[1] * x[2] - z[2] * x[1],
        z[2] * x[0] - z[0] * x[2],
        z[0] * x[1] - z[1] * x[0],
    ];
    // Rows are the earth axes in sensor coordinates: v_earth = R · v_sensor.
    Some(quat::from_matrix(&[x, y, z]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quat::{angle_between, from_euler, rotate};

    fn reading_at_rest(q: &Quat, dip_deg: f64) -> ImuReading {
        // Sensor-frame readings of a still sensor with orientation q.
        let qi = quat::conj(q);
        let dip = dip_deg.to_radians();
        ImuReading {
            gyro: [0.0; 3],
            accel: rotate(&qi, &[0.0, 0.0, 9.81]),
            mag: rotate(&qi, &[20.0 * dip.cos(), 0.0, -20.0 * dip.sin()]),
        }
    }

    #[test]
    fn converges_to_a_still_orientation_from_identity() {
        let truth = from_euler(0.4, -0.3, 1.2);
        let r = reading_at_rest(&truth, 60.0);
        let mut f = Madgwick::new(MadgwickConfig {
            beta: 0.5,
            ..MadgwickConfig::default()
        })
        .unwrap();
        assert!(angle_between(&f.quaternion(), &truth) > 1.0);
        for _ in 0..5000 {
            assert_eq!(f.update_dt(0.01, &r), Ok(Update::Marg));
        }
        // The step is normalised: the estimate settles within about β·Δt
        // of the truth and chatters there.
        let err = angle_between(&f.quaternion(), &truth);
        assert!(err < 2.0 * 0.5 * 0.01, "error {err} rad");
    }

    #[test]
    fn imu_update_fixes_tilt_but_not_heading() {
        let truth = from_euler(0.4, -0.3, 1.2);
        let mut r = reading_at_rest(&truth, 60.0);
        r.mag = [0.0; 3];
        let mut f = Madgwick::new(MadgwickConfig {
            beta: 0.5,
            ..MadgwickConfig::default()
        })
        .unwrap();
        for _ in 0..5000 {
            assert_eq!(f.update_dt(0.01, &r), Ok(Update::Imu));
        }
        // Gravity direction right; heading whatever it converged to.
        let up = rotate(
            &f.quaternion(),
            &quat::rotate(&quat::conj(&truth), &[0.0, 0.0, 1.0]),
        );
        assert!(up[2] > (2.0 * 0.5 * 0.01f64).cos(), "{up:?}");
        let e = quat::to_euler(&f.quaternion());
        assert!((e[2] - 1.2).abs() > 0.1, "heading cannot come from gravity");
    }

    #[test]
    fn zero_accelerometer_is_pure_integration() {
        let mut f = Madgwick::new(MadgwickConfig::default()).unwrap();
        let r = ImuReading {
            gyro: [0.0, 0.0, 1.0],
            accel: [0.0; 3],
            mag: [10.0, 0.0, -10.0],
        };
        for _ in 0..100 {
            assert_eq!(f.update_dt(0.01, &r), Ok(Update::GyroOnly));
        }
        let e = quat::to_euler(&f.quaternion());
        // 1 rad/s for 1 s about z; Euler steps renormalised lose < 1e-4.
        assert!((e[2] - 1.0).abs() < 1e-4, "{e:?}");
    }

    #[test]
    fn accel_mag_alignment_starts_at_the_truth() {
        let truth = from_euler(-0.7, 0.2, -2.5);
        let r = reading_at_rest(&truth, 66.0);
        let mut f = Madgwick::new(MadgwickConfig {
            initial: Initial::AccelMag,
            ..MadgwickConfig::default()
        })
        .unwrap();
        assert_eq!(f.update_at(10.0, &r), Ok(Update::Started));
        assert!(angle_between(&f.quaternion(), &truth) < 1e-9);
        // And a following sample keeps it there.
        assert_eq!(f.update_at(10.01, &r), Ok(Update::Marg));
        assert!(angle_between(&f.quaternion(), &truth) < 2.0 * 0.1 * 0.01);
    }

    #[test]
    fn bad_samples_are_skipped_counted_and_change_nothing() {
        let truth = from_euler(0.1, 0.2, 0.3);
        let good = reading_at_rest(&truth, 60.0);
        let mut f = Madgwick::new(MadgwickConfig::default()).unwrap();
        f.update_at(1.0, &good).unwrap();
        f.update_at(1.01, &good).unwrap();
        let before = f.clone();
        let mut nan = good;
        nan.gyro[1] = f64::NAN;
        assert_eq!(f.update_at(1.02, &nan), Err(Skip::NonFinite));
        let mut inf = good;
        inf.mag[2] = f64::INFINITY;
        assert_eq!(f.update_at(1.02, &inf), Err(Skip::NonFinite));
        let mut huge = good;
        huge.accel = [1e200, 1e200, 1e200]; // its norm overflows
        assert_eq!(f.update_at(1.02, &huge), Err(Skip::NonFinite));
        let mut spin = good;
        spin.gyro[0] = 5000.0;
        assert!(matches!(f.update_at(1.02, &spin), Err(Skip::AbsurdGyro(_))));
        assert!(matches!(f.update_at(1.01, &good), Err(Skip::NotLater(_))));
        assert!(matches!(f.update_at(0.5, &good), Err(Skip::NotLater(_))));
        assert_eq!(f.update_at(f64::NAN, &good), Err(Skip::NonFinite));
        assert_eq!(f.update_dt(f64::INFINITY, &good), Err(Skip::BadDt));
        assert_eq!(f.quaternion(), before.quaternion());
        assert_eq!(f.gyro_bias(), before.gyro_bias());
        let c = f.counters();
        assert_eq!(c.non_finite, 5);
        assert_eq!(c.absurd, 1);
        assert_eq!(c.not_later, 2);
        // A gap: not integrated, the clock resyncs on it, the next is.
        assert!(matches!(f.update_at(5.0, &good), Err(Skip::Gap(_))));
        assert_eq!(f.quaternion(), before.quaternion());
        assert_eq!(f.update_at(5.01, &good), Ok(Update::Marg));
        assert_eq!(f.counters().gaps, 1);
        assert_eq!(f.counters().skipped(), 9);
    }

    #[test]
    fn refuses_bad_gains() {
        for (beta, zeta) in [
            (-1.0, 0.0),
            (f64::NAN, 0.0),
            (0.1, -0.1),
            (0.1, f64::INFINITY),
        ] {
            assert!(
                Madgwick::new(MadgwickConfig {
                    beta,
                    zeta,
                    ..MadgwickConfig::default()
                })
                .is_err()
            );
        }
    }
}
