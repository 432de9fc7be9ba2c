//! Pose smoothing: the rectangular moving average of seed 001 (eq. 9) and
//! the One-Euro filter (Casiez, Roussel, Vogel, CHI 2012), for positions and
//! for orientations. Orientations are filtered on the sphere of rotations —
//! the moving average is the Karcher (intrinsic) mean, found by averaging
//! log-maps about the current mean; the One-Euro step is a slerp — never
//! component-wise on the quaternion.
//!
//! Every output comes with the **lag** the filter adds, in seconds: how far
//! behind the newest sample the smoothed pose is, so the pose's stamps can
//! say which instant it describes.
//! - Moving average over the last M samples (eq. 9 made causal,
//!   `y[i] = 1/M Σ_{j=0}^{M−1} x[i−j]`): `t_i − mean(t_{i−M+1..i})`, exactly
//!   the delay of a ramp through it ((M−1)/2 periods at a steady rate).
//! - One-Euro: a first-order low-pass of cutoff f_c, whose delay for a ramp
//!   is exactly τ = 1/(2π f_c) in the limit of small steps; f_c is the
//!   current adaptive cutoff `min_cutoff + beta·|ẋ|`.
//!
//! A gap longer than [`MAX_GAP_S`] (or a sample that is not later) restarts
//! the filter at that sample: nothing is smoothed across a dropout.

use std::collections::VecDeque;
use std::f64::consts::TAU;

use crate::quat::{self, Quat};

/// A gap after which the filter starts again, seconds.
pub const MAX_GAP_S: f64 = 0.5;
/// Longest moving-average window, samples.
pub const MAX_WINDOW: usize = 1000;

/// Which smoother, with its settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SmootherConfig {
    /// Seed 001's rectangular moving average over the last `window` samples.
    MovingAverage {
        /// M, samples (1 = no smoothing).
        window: usize,
    },
    /// The One-Euro filter.
    OneEuro(OneEuroConfig),
}

/// Settings of a One-Euro filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuroConfig {
    /// Cutoff at rest, Hz: lower = less jitter, more lag when slow.
    pub min_cutoff_hz: f64,
    /// Cutoff increase per unit of speed (Hz per m/s for positions): higher
    /// = less lag when fast.
    pub beta: f64,
    /// Cutoff of the speed estimate, Hz (1 is usual).
    pub d_cutoff_hz: f64,
    /// Cutoff at rest for orientations, Hz.
    pub min_cutoff_rot_hz: f64,
    /// Cutoff increase per rad/s for orientations.
    pub beta_rot: f64,
}

/// Why a smoother's settings are refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SmoothConfigError {
    /// The window is 0 or too long.
    #[error("window = {0} must be between 1 and {MAX_WINDOW} samples")]
    Window(usize),
    /// A One-Euro number is out of range.
    #[error("{name} = {value} must be {expected}")]
    OneEuro {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// The range.
        expected: &'static str,
    },
}

impl SmootherConfig {
    /// Checks the numbers.
    pub fn validate(&self) -> Result<(), SmoothConfigError> {
        match self {
            Self::MovingAverage { window } => {
                if *window == 0 || *window > MAX_WINDOW {
                    return Err(SmoothConfigError::Window(*window));
                }
            }
            Self::OneEuro(c) => {
                for (name, value, positive) in [
                    ("min_cutoff_hz", c.min_cutoff_hz, true),
                    ("d_cutoff_hz", c.d_cutoff_hz, true),
                    ("min_cutoff_rot_hz", c.min_cutoff_rot_hz, true),
                    ("beta", c.beta, false),
                    ("beta_rot", c.beta_rot, false),
                ] {
                    let ok = (0.0..=1e6).contains(&value);
                    if !ok || (positive && value <= 0.0) {
                        return Err(SmoothConfigError::OneEuro {
                            name,
                            value,
                            expected: if positive {
                                "a finite number > 0 (Hz)"
                            } else {
                                "a finite number >= 0"
                            },
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// A smoothed pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothed {
    /// Smoothed position (the input's, when it had none).
    pub position: Option<[f64; 3]>,
    /// Smoothed orientation.
    pub orientation: Option<Quat>,
    /// Lag the filter adds, seconds (≥ 0): the smoothed pose describes the
    /// body about this long before the newest sample.
    pub lag_s: f64,
}

/// A smoother for one target's poses: position and orientation filtered
/// independently, each with the same kind of filter.
#[derive(Debug, Clone)]
pub struct PoseSmoother {
    config: SmootherConfig,
    position: Channel<[f64; 3]>,
    orientation: Channel<Quat>,
}

impl PoseSmoother {
    /// A smoother with `config`.
    pub fn new(config: SmootherConfig) -> Result<Self, SmoothConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            position: Channel::new(&config, false),
            orientation: Channel::new(&config, true),
        })
    }

    /// The settings.
    pub fn config(&self) -> &SmootherConfig {
        &self.config
    }

    /// Forgets every sample.
    pub fn reset(&mut self) {
        self.position = Channel::new(&self.config, false);
        self.orientation = Channel::new(&self.config, true);
    }

    /// A new sample at `t_s`: the smoothed pose. Parts that are `None` are
    /// not filtered (and keep their state). Inputs are expected finite (the
    /// fusion service validated them); a non-finite one restarts its channel.
    pub fn update(
        &mut self,
        t_s: f64,
        position: Option<[f64; 3]>,
        orientation: Option<Quat>,
    ) -> Smoothed {
        let mut lag: f64 = 0.0;
        let position = position.map(|p| {
            let (v, l) = self.position.update(t_s, p);
            lag = lag.max(l);
            v
        });
        let orientation = orientation.map(|q| {
            let (v, l) = self.orientation.update(t_s, q);
            lag = lag.max(l);
            v
        });
        Smoothed {
            position,
            orientation,
            lag_s: lag,
        }
    }
}

/// What a channel filters: 3-vectors or unit quaternions.
trait Value: Copy + std::fmt::Debug {
    fn finite(&self) -> bool;
    /// The mean of `items`, starting from `guess`.
    fn mean(items: &VecDeque<(f64, Self)>, guess: Self) -> Self;
    /// Rate of change from `from` to `to` over `dt`: a 3-vector.
    fn rate(from: &Self, to: &Self, dt: f64) -> [f64; 3];
    /// `from + a·(to − from)`.
    fn blend(from: &Self, to: &Self, a: f64) -> Self;
}

impl Value for [f64; 3] {
    fn finite(&self) -> bool {
        self.iter().all(|v| v.is_finite())
    }
    fn mean(items: &VecDeque<(f64, Self)>, _guess: Self) -> Self {
        let n = items.len().max(1) as f64;
        let mut s = [0.0; 3];
        for (_, v) in items {
            for k in 0..3 {
                s[k] += v[k];
            }
        }
        [s[0] / n, s[1] / n, s[2] / n]
    }
    fn rate(from: &Self, to: &Self, dt: f64) -> [f64; 3] {
        [
            (to[0] - from[0]) / dt,
            (to[1] - from[1]) / dt,
            (to[2] - from[2]) / dt,
        ]
    }
    fn blend(from: &Self, to: &Self, a: f64) -> Self {
        [
            from[0] + a * (to[0] - from[0]),
            from[1] + a * (to[1] - from[1]),
            from[2] + a * (to[2] - from[2]),
        ]
    }
}

impl Value for Quat {
    fn finite(&self) -> bool {
        self.iter().all(|v| v.is_finite()) && quat::norm(self) > 0.0
    }
    /// Karcher mean: m ← m ⊗ exp(1/n Σ log(m* ⊗ q_j)) until the step is
    /// below 1e-12 rad (two or three rounds for a spread of a few degrees).
    fn mean(items: &VecDeque<(f64, Self)>, guess: Self) -> Self {
        let n = items.len().max(1) as f64;
        let mut m = guess;
        for _ in 0..8 {
            let mut d = [0.0; 3];
            let mi = quat::conj(&m);
            for (_, q) in items {
                let l = quat::log(&quat::mul(&mi, q));
                for k in 0..3 {
                    d[k] += l[k] / n;
                }
            }
            m = quat::normalized(&quat::mul(&m, &quat::exp(&d))).unwrap_or(m);
            if quat::norm3(&d) < 1e-12 {
                break;
            }
        }
        m
    }
    fn rate(from: &Self, to: &Self, dt: f64) -> [f64; 3] {
        let v = quat::log(&quat::mul(&quat::conj(from), to));
        [v[0] / dt, v[1] / dt, v[2] / dt]
    }
    fn blend(from: &Self, to: &Self, a: f64) -> Self {
        quat::slerp(from, to, a)
    }
}

#[derive(Debug, Clone)]
enum Channel<V> {
    Average {
        window: usize,
        items: VecDeque<(f64, V)>,
        mean: Option<V>,
    },
    OneEuro {
        min_cutoff: f64,
        beta: f64,
        d_cutoff: f64,
        state: Option<(f64, V, [f64; 3])>,
    },
}

/// Smoothing factor of a first-order low-pass of cutoff `fc` for step `dt`.
fn alpha(fc: f64, dt: f64) -> f64 {
    let tau = 1.0 / (TAU * fc);
    1.0 / (1.0 + tau / dt)
}

impl<V: Value> Channel<V> {
    fn new(c: &SmootherConfig, rotation: bool) -> Self {
        match c {
            SmootherConfig::MovingAverage { window } => Self::Average {
                window: *window,
                items: VecDeque::with_capacity(*window),
                mean: None,
            },
            SmootherConfig::OneEuro(o) => Self::OneEuro {
                min_cutoff: if rotation {
                    o.min_cutoff_rot_hz
                } else {
                    o.min_cutoff_hz
                },
                beta: if rotation { o.beta_rot } else { o.beta },
                d_cutoff: o.d_cutoff_hz,
                state: None,
            },
        }
    }

    /// The smoothed value and the lag it adds.
    fn update(&mut self, t: f64, x: V) -> (V, f64) {
        if !x.finite() || !t.is_finite() {
            self.restart();
            return (x, 0.0);
        }
        match self {
            Self::Average {
                window,
                items,
                mean,
            } => {
                if let Some((last, _)) = items.back()
                    && !(t > *last && t - *last <= MAX_GAP_S)
                {
                    items.clear();
                    *mean = None;
                }
                if items.len() == *window {
                    items.pop_front();
                }
                items.push_back((t, x));
                let m = V::mean(items, mean.unwrap_or(x));
                *mean = Some(m);
                let t_mean = items.iter().map(|(ti, _)| ti - t).sum::<f64>() / items.len() as f64;
                (m, (-t_mean).max(0.0))
            }
            Self::OneEuro {
                min_cutoff,
                beta,
                d_cutoff,
                state,
            } => {
                let Some((last, prev, dprev)) = *state else {
                    *state = Some((t, x, [0.0; 3]));
                    return (x, 0.0);
                };
                let dt = t - last;
                if !(dt > 0.0 && dt <= MAX_GAP_S) {
                    *state = Some((t, x, [0.0; 3]));
                    return (x, 0.0);
                }
                let rate = V::rate(&prev, &x, dt);
                let ad = alpha(*d_cutoff, dt);
                let d = [
                    dprev[0] + ad * (rate[0] - dprev[0]),
                    dprev[1] + ad * (rate[1] - dprev[1]),
                    dprev[2] + ad * (rate[2] - dprev[2]),
                ];
                let fc = *min_cutoff + *beta * quat::norm3(&d);
                let y = V::blend(&prev, &x, alpha(fc, dt));
                *state = Some((t, y, d));
                (y, 1.0 / (TAU * fc))
            }
        }
    }

    fn restart(&mut self) {
        match self {
            Self::Average { items, mean, .. } => {
                items.clear();
                *mean = None;
            }
            Self::OneEuro { state, .. } => *state = None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    const RATE: f64 = 100.0;

    fn one_euro(min_cutoff_hz: f64, beta: f64) -> SmootherConfig {
        SmootherConfig::OneEuro(OneEuroConfig {
            min_cutoff_hz,
            beta,
            d_cutoff_hz: 1.0,
            min_cutoff_rot_hz: min_cutoff_hz,
            beta_rot: beta,
        })
    }

    /// Variance of the output over input variance, for white noise on a
    /// still position (after the start-up transient).
    fn variance_ratio(c: SmootherConfig) -> f64 {
        let mut s = PoseSmoother::new(c).unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        let (mut vin, mut vout, mut n) = (0.0, 0.0, 0.0);
        for k in 0..200_000 {
            let x: f64 = rng.sample(StandardNormal);
            let y = s.update(k as f64 / RATE, Some([x, 0.0, 0.0]), None);
            if k > 1000 {
                vin += x * x;
                vout += y.position.unwrap()[0].powi(2);
                n += 1.0;
            }
        }
        (vout / n) / (vin / n)
    }

    #[test]
    fn moving_average_divides_white_noise_variance_by_m() {
        for m in [2usize, 5, 16] {
            let r = variance_ratio(SmootherConfig::MovingAverage { window: m });
            let want = 1.0 / m as f64;
            assert!(
                (r / want - 1.0).abs() < 0.03,
                "M = {m}: ratio {r}, theory {want}"
            );
        }
    }

    #[test]
    fn one_euro_at_rest_is_a_low_pass_with_the_theoretical_variance() {
        // beta = 0: a first-order low-pass, y += α(x − y); white noise
        // variance ratio α / (2 − α).
        let fc = 2.0;
        let r = variance_ratio(one_euro(fc, 0.0));
        let a = alpha(fc, 1.0 / RATE);
        let want = a / (2.0 - a);
        assert!((r / want - 1.0).abs() < 0.03, "ratio {r}, theory {want}");
    }

    /// Measured lag on a ramp (the time shift that maps output onto
    /// input) next to the filter's estimate.
    fn ramp_lag(c: SmootherConfig, rotation: bool) -> (f64, f64) {
        let mut s = PoseSmoother::new(c).unwrap();
        let v = 0.3; // m/s or rad/s
        let mut out = (0.0, 0.0);
        for k in 0..2000 {
            let t = k as f64 / RATE;
            let y = if rotation {
                let q = quat::exp(&[0.0, 0.0, v * t]);
                let o = s.update(t, None, Some(q));
                let behind = quat::angle_between(&o.orientation.unwrap(), &q);
                (behind / v, o.lag_s)
            } else {
                let o = s.update(t, Some([v * t, 0.0, 0.0]), None);
                ((v * t - o.position.unwrap()[0]) / v, o.lag_s)
            };
            out = y;
        }
        out
    }

    #[test]
    fn lag_estimates_match_the_measured_lag_on_a_ramp() {
        for rotation in [false, true] {
            for m in [1usize, 4, 9] {
                let (measured, estimate) =
                    ramp_lag(SmootherConfig::MovingAverage { window: m }, rotation);
                let theory = (m as f64 - 1.0) / 2.0 / RATE;
                assert!((measured - theory).abs() < 1e-9, "M = {m}: {measured}");
                assert!((estimate - measured).abs() < 1e-9, "M = {m}: {estimate}");
            }
            for (fc, beta) in [(1.0, 0.0), (0.5, 2.0)] {
                let (measured, estimate) = ramp_lag(one_euro(fc, beta), rotation);
                // τ = 1/(2π f_c) holds for dt ≪ τ; at 100 Hz the discrete
                // filter's delay is (1 − α)/α · dt = τ exactly.
                assert!(
                    (measured / estimate - 1.0).abs() < 1e-3,
                    "fc {fc} beta {beta} rotation {rotation}: measured {measured}, estimated {estimate}"
                );
            }
        }
        // The speed term shortens the lag: β > 0 lags less than β = 0.
        let slow = ramp_lag(one_euro(0.5, 0.0), false).0;
        let fast = ramp_lag(one_euro(0.5, 2.0), false).0;
        assert!(fast < 0.7 * slow, "{fast} vs {slow}");
    }

    #[test]
    fn orientation_average_is_on_the_sphere_not_component_wise() {
        // Two rotations of ±170° about z: the component-wise mean of their
        // quaternions is near the identity (wrong); the mean on the sphere is
        // the 180° rotation between them.
        let a = quat::exp(&[0.0, 0.0, 170f64.to_radians()]);
        let b = quat::exp(&[0.0, 0.0, -170f64.to_radians()]);
        let mut s = PoseSmoother::new(SmootherConfig::MovingAverage { window: 2 }).unwrap();
        s.update(0.0, None, Some(a));
        let m = s.update(0.01, None, Some(b)).orientation.unwrap();
        let yaw = quat::log(&m)[2].abs();
        assert!((yaw - std::f64::consts::PI).abs() < 1e-9, "{yaw}");
        // And a sign flip of the input quaternion changes nothing.
        let q = quat::exp(&[0.1, 0.2, 0.3]);
        let nq = q.map(|v| -v);
        let mut s = PoseSmoother::new(SmootherConfig::MovingAverage { window: 4 }).unwrap();
        for k in 0..4 {
            let x = if k % 2 == 0 { q } else { nq };
            let m = s
                .update(k as f64 * 0.01, None, Some(x))
                .orientation
                .unwrap();
            assert!(quat::angle_between(&m, &q) < 1e-12);
        }
    }

    #[test]
    fn orientation_noise_is_reduced_like_position_noise() {
        let m = 8;
        let mut s = PoseSmoother::new(SmootherConfig::MovingAverage { window: m }).unwrap();
        let mut rng = StdRng::seed_from_u64(5);
        let base = quat::from_euler(0.3, 0.2, 1.0);
        let sigma = 0.5f64.to_radians();
        let (mut vin, mut vout, mut n) = (0.0, 0.0, 0.0);
        for k in 0..50_000 {
            let e: [f64; 3] = std::array::from_fn(|_| sigma * rng.sample::<f64, _>(StandardNormal));
            let q = quat::mul(&base, &quat::exp(&e));
            let y = s
                .update(k as f64 / RATE, None, Some(q))
                .orientation
                .unwrap();
            if k > 100 {
                vin += quat::angle_between(&q, &base).powi(2);
                vout += quat::angle_between(&y, &base).powi(2);
                n += 1.0;
            }
        }
        let r = vout / vin;
        assert!((r * m as f64 - 1.0).abs() < 0.05, "ratio {r}");
        let _ = n;
    }

    #[test]
    fn a_gap_restarts_the_filter_and_bad_settings_are_refused() {
        for c in [
            SmootherConfig::MovingAverage { window: 10 },
            one_euro(1.0, 0.0),
        ] {
            let mut s = PoseSmoother::new(c).unwrap();
            for k in 0..50 {
                s.update(k as f64 / RATE, Some([0.0; 3]), None);
            }
            // After a 2 s dropout the body is elsewhere: no memory of before.
            let y = s.update(2.5, Some([1.0, 0.0, 0.0]), None);
            assert_eq!(y.position, Some([1.0, 0.0, 0.0]));
            assert_eq!(y.lag_s, 0.0);
            // A non-finite input passes through alone and restarts too.
            let y = s.update(2.51, Some([f64::NAN, 0.0, 0.0]), None);
            assert!(y.position.unwrap()[0].is_nan());
            assert_eq!(
                s.update(2.52, Some([2.0, 0.0, 0.0]), None).position,
                Some([2.0, 0.0, 0.0])
            );
        }
        assert!(PoseSmoother::new(SmootherConfig::MovingAverage { window: 0 }).is_err());
        assert!(PoseSmoother::new(one_euro(0.0, 0.0)).is_err());
        assert!(PoseSmoother::new(one_euro(1.0, -1.0)).is_err());
        assert!(PoseSmoother::new(one_euro(f64::NAN, 0.0)).is_err());
    }
}
