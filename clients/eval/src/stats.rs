//! Accuracy figures: trueness and precision as ISO 5725 defines them (seed
//! 002, section 2 and Table 1) and the RMSE around the mean of seed 001
//! eq. 10, for positions and orientations.
//!
//! Everything is computed from a series of pose errors `e_i`: the
//! difference between a measured pose and the reference at the same
//! instant (position `p_i − p_ref`, orientation the rotation `δ_i = q_i ·
//! q_ref⁻¹` that turns the reference into the measurement, in display
//! axes), or — without a reference — between each pose and the mean pose.
//!
//! - **bias**: the mean error per axis; **trueness**: its length, how far
//!   the mean of the measurements is from the true value.
//! - **sd** per axis: `√(Σ(e_i − ē)²/n)`, eq. 10 (the paper's "RMSE"
//!   around the mean); **precision**: `√(sd_x² + sd_y² + sd_z²)`, the 3-D
//!   spread of the measurements around their own mean.
//! - **RMSE**: `√(Σ|e_i|²/n)` (includes the bias: `RMSE² = trueness² +
//!   precision²`).
//! - **jitter**: `√(Σ|e_i − e_{i−1}|²/(2(n−1)))`, the rapidly changing part
//!   of the error (seed 001 section 2.3). It equals the precision for white
//!   noise and is much smaller for an error that drifts slowly.
//!
//! Orientation errors are rotation vectors (axis × angle) in the display
//! frame: their x, y, z components are turns about the display's x (right:
//! pitch), y (up: yaw) and z (towards the viewer: roll) axes. The mean
//! orientation is the Markley average (the eigenvector of `Σ q·qᵀ`), so the
//! sign of a quaternion never matters.

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use trackbus_registration::solve::capture::average_rotation;

use crate::series::Series;

/// The error of one measured pose against its reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseError {
    /// When, seconds from the start of the series.
    pub t_s: f64,
    /// Position error `p − p_ref`, metres.
    pub dp_m: Vector3<f64>,
    /// Orientation error `q · q_ref⁻¹`.
    pub dr: UnitQuaternion<f64>,
}

impl PoseError {
    /// The orientation error as a rotation vector in display axes, degrees.
    pub fn dr_deg(&self) -> Vector3<f64> {
        self.dr.scaled_axis().map(f64::to_degrees)
    }
}

/// The figures of one quantity (position in metres, or orientation in
/// degrees).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Figures {
    /// Mean error per axis; `None` without a reference.
    pub bias: Option<[f64; 3]>,
    /// Length of the mean error; `None` without a reference.
    pub trueness: Option<f64>,
    /// Spread around the mean per axis (eq. 10).
    pub sd: [f64; 3],
    /// 3-D spread around the mean.
    pub precision: f64,
    /// Root mean square of the error (around the mean without a reference).
    pub rmse: f64,
    /// Sample-to-sample part of the error.
    pub jitter: f64,
    /// Largest error.
    pub max: f64,
}

/// Position and orientation figures of one series.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Accuracy {
    /// Number of poses the figures come from.
    pub n: usize,
    /// Time they span, seconds.
    pub span_s: f64,
    /// Position, metres.
    pub position_m: Figures,
    /// Orientation, degrees.
    pub orientation_deg: Figures,
}

/// Why figures cannot be computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StatsError {
    /// Fewer than two poses.
    #[error("{found} poses are too few: at least 2 are needed")]
    TooFew {
        /// How many there were.
        found: usize,
    },
}

/// Mean and per-axis spread (eq. 10) of vectors.
fn mean_sd(v: &[Vector3<f64>]) -> (Vector3<f64>, [f64; 3]) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().fold(Vector3::zeros(), |a, x| a + x) / n;
    let mut sd = [0.0; 3];
    for (k, s) in sd.iter_mut().enumerate() {
        *s = (v.iter().map(|x| (x[k] - mean[k]).powi(2)).sum::<f64>() / n).sqrt();
    }
    (mean, sd)
}

fn rms(values: impl Iterator<Item = f64>) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v * v;
        n += 1;
    }
    if n == 0 { 0.0 } else { (sum / n as f64).sqrt() }
}

fn jitter(values: &[f64]) -> f64 {
    if values.len() < 2 {
        return 0.0;
    }
    rms(values.iter().copied()) / std::f64::consts::SQRT_2
}

/// Figures of the errors `errors`; `with_reference` is false when they are
/// deviations from the mean pose (then bias and trueness mean nothing and
/// are left out).
pub fn accuracy(errors: &[PoseError], with_reference: bool) -> Result<Accuracy, StatsError> {
    if errors.len() < 2 {
        return Err(StatsError::TooFew {
            found: errors.len(),
        });
    }
    // Position.
    let dp: Vec<Vector3<f64>> = errors.iter().map(|e| e.dp_m).collect();
    let (mean_p, sd_p) = mean_sd(&dp);
    let steps_p: Vec<f64> = dp.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
    let position_m = Figures {
        bias: with_reference.then(|| mean_p.into()),
        trueness: with_reference.then(|| mean_p.norm()),
        sd: sd_p,
        precision: sd_p.iter().map(|s| s * s).sum::<f64>().sqrt(),
        rmse: rms(dp.iter().map(|e| e.norm())),
        jitter: jitter(&steps_p),
        max: dp.iter().map(|e| e.norm()).fold(0.0, f64::max),
    };
    // Orientation: the mean error rotation, then each error around it.
    let rotations: Vec<UnitQuaternion<f64>> = errors.iter().map(|e| e.dr).collect();
    let mean_r = average_rotation(&rotations).unwrap_or_else(UnitQuaternion::identity);
    let residual: Vec<Vector3<f64>> = rotations
        .iter()
        .map(|r| (r * mean_r.inverse()).scaled_axis().map(f64::to_degrees))
        .collect();
    let (_, sd_r) = mean_sd(&residual);
    let steps_r: Vec<f64> = rotations
        .windows(2)
        .map(|w| w[1].angle_to(&w[0]).to_degrees())
        .collect();
    let bias_r = mean_r.scaled_axis().map(f64::to_degrees);
    let orientation_deg = Figures {
        bias: with_reference.then(|| bias_r.into()),
        trueness: with_reference.then(|| mean_r.angle().to_degrees()),
        sd: sd_r,
        precision: sd_r.iter().map(|s| s * s).sum::<f64>().sqrt(),
        rmse: rms(rotations.iter().map(|r| r.angle().to_degrees())),
        jitter: jitter(&steps_r),
        max: rotations
            .iter()
            .map(|r| r.angle().to_degrees())
            .fold(0.0, f64::max),
    };
    let span_s = errors.last().map_or(0.0, |l| l.t_s) - errors[0].t_s;
    Ok(Accuracy {
        n: errors.len(),
        span_s,
        position_m,
        orientation_deg,
    })
}

/// The mean pose of a series: mean position and Markley mean rotation.
pub fn mean_pose(series: &Series) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
    if series.is_empty() {
        return None;
    }
    let n = series.len() as f64;
    let p = series
        .samples
        .iter()
        .fold(Vector3::zeros(), |a, s| a + s.pos_m)
        / n;
    let rotations: Vec<UnitQuaternion<f64>> = series.samples.iter().map(|s| s.rot).collect();
    Some((p, average_rotation(&rotations)?))
}

/// The errors of every pose of `series` against one fixed pose.
pub fn errors_against_fixed(
    series: &Series,
    pos_m: &Vector3<f64>,
    rot: &UnitQuaternion<f64>,
) -> Vec<PoseError> {
    let t0 = series.samples.first().map_or(0, |s| s.t_nanos);
    series
        .samples
        .iter()
        .map(|s| PoseError {
            t_s: (s.t_nanos - t0) as f64 * 1e-9,
            dp_m: s.pos_m - pos_m,
            dr: s.rot * rot.inverse(),
        })
        .collect()
}

/// The deviations of every pose from the mean pose (a static test without
/// a reference, seed 001 eq. 10).
pub fn errors_about_mean(series: &Series) -> Vec<PoseError> {
    match mean_pose(series) {
        Some((p, r)) => errors_against_fixed(series, &p, &r),
        None => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::series::Stamps;
    use nalgebra::Unit;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, Normal, StandardNormal};

    /// A static target measured with known bias and Gaussian noise, as the
    /// sim models it: position noise `sigma_m` per axis, orientation noise a
    /// turn about a random axis by an angle of spread `sigma_deg`.
    #[allow(clippy::too_many_arguments)]
    fn noisy_static(
        n: usize,
        truth_p: Vector3<f64>,
        truth_r: UnitQuaternion<f64>,
        bias_m: Vector3<f64>,
        bias_r: UnitQuaternion<f64>,
        sigma_m: f64,
        sigma_deg: f64,
        seed: u64,
    ) -> Series {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma_m).unwrap();
        let mut s = Series::new("static");
        for i in 0..n {
            let p = truth_p
                + bias_m
                + Vector3::new(
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                );
            let axis = Vector3::new(
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
                StandardNormal.sample(&mut rng),
            );
            let angle = sigma_deg.to_radians() * rng.sample::<f64, _>(StandardNormal);
            let q = UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), angle)
                * bias_r
                * truth_r;
            let stamps = Stamps {
                t_sample: 1_000_000_000 + i as u64 * 10_000_000,
                ..Stamps::default()
            };
            s.push(p.into(), [q.w, q.i, q.j, q.k], stamps).unwrap();
        }
        s.finish();
        s
    }

    fn close(got: f64, want: f64, rel: f64, what: &str) {
        assert!(
            (got - want).abs() <= rel * want.abs().max(1e-12),
            "{what}: got {got}, want {want} ± {}%",
            rel * 100.0
        );
    }

    #[test]
    fn known_bias_is_trueness_and_known_noise_is_precision() {
        let truth_p = Vector3::new(0.1, 0.2, 0.5);
        let truth_r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0);
        let bias_m = Vector3::new(0.003, -0.004, 0.0); // 5 mm
        let bias_r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 2f64.to_radians());
        let (sigma_m, sigma_deg) = (0.0005, 0.2);
        let s = noisy_static(
            20_000, truth_p, truth_r, bias_m, bias_r, sigma_m, sigma_deg, 1,
        );
        let a = accuracy(&errors_against_fixed(&s, &truth_p, &truth_r), true).unwrap();
        let p = a.position_m;
        close(p.trueness.unwrap(), 0.005, 0.02, "position trueness");
        let b = p.bias.unwrap();
        close(b[0], 0.003, 0.02, "bias x");
        close(b[1], -0.004, 0.02, "bias y");
        assert!(b[2].abs() < 2e-5, "bias z {}", b[2]);
        for k in 0..3 {
            close(p.sd[k], sigma_m, 0.03, "position sd");
        }
        close(
            p.precision,
            sigma_m * 3f64.sqrt(),
            0.03,
            "position precision",
        );
        close(
            p.rmse,
            (0.005f64.powi(2) + 3.0 * sigma_m * sigma_m).sqrt(),
            0.03,
            "position rmse",
        );
        // White noise: jitter is the precision.
        close(p.jitter, p.precision, 0.03, "position jitter");

        let o = a.orientation_deg;
        close(o.trueness.unwrap(), 2.0, 0.02, "orientation trueness");
        let ob = o.bias.unwrap();
        close(ob[1], 2.0, 0.02, "orientation bias about y");
        assert!(ob[0].abs() < 0.01 && ob[2].abs() < 0.01, "{ob:?}");
        // A turn about a random axis by N(0, σ): σ/√3 about each axis, σ in all.
        for k in 0..3 {
            close(o.sd[k], sigma_deg / 3f64.sqrt(), 0.03, "orientation sd");
        }
        close(o.precision, sigma_deg, 0.03, "orientation precision");
    }

    #[test]
    fn without_a_reference_the_spread_is_around_the_mean() {
        let truth_p = Vector3::new(-0.2, 0.0, 0.4);
        let truth_r = UnitQuaternion::identity();
        // A bias cannot be seen without a reference: only the spread.
        let s = noisy_static(
            10_000,
            truth_p,
            truth_r,
            Vector3::new(0.01, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.1),
            0.001,
            0.5,
            2,
        );
        let a = accuracy(&errors_about_mean(&s), false).unwrap();
        assert_eq!(a.position_m.trueness, None);
        assert_eq!(a.orientation_deg.bias, None);
        for k in 0..3 {
            close(a.position_m.sd[k], 0.001, 0.04, "sd around the mean");
        }
        // Around the mean, the RMSE is the precision (eq. 10).
        close(a.position_m.rmse, a.position_m.precision, 1e-6, "rmse");
        close(a.orientation_deg.precision, 0.5, 0.04, "orientation spread");
    }

    #[test]
    fn a_slow_drift_has_little_jitter() {
        // 1 mm of drift over 1000 samples and no noise: spread but no jitter.
        let errors: Vec<PoseError> = (0..1000)
            .map(|i| PoseError {
                t_s: i as f64 * 0.01,
                dp_m: Vector3::new(i as f64 * 1e-6, 0.0, 0.0),
                dr: UnitQuaternion::identity(),
            })
            .collect();
        let a = accuracy(&errors, true).unwrap();
        assert!(
            a.position_m.precision > 2.5e-4,
            "{}",
            a.position_m.precision
        );
        assert!(a.position_m.jitter < 1e-6, "{}", a.position_m.jitter);
        assert_eq!(a.orientation_deg.rmse, 0.0);
    }

    #[test]
    fn too_few_poses_are_refused() {
        assert_eq!(accuracy(&[], true), Err(StatsError::TooFew { found: 0 }));
    }
}
