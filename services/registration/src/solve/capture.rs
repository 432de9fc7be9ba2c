//! Averaged captures: a window of timestamped samples instead of the
//! paper's single sample, refused when the sensor moved.
//!
//! Position is the mean; rotation is the Markley average (the principal
//! eigenvector of `Σ q·qᵀ`, which does not care about the sign of each
//! quaternion). Averaging removes tremor and tracker noise; it cannot remove
//! an error in where the user held the sensor.

use nalgebra::{Isometry3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};

use super::util;
use crate::file::Quality;

/// One tracker sample with its time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    /// Seconds on one monotonic clock (e.g. `t_sample_nanos as f64 * 1e-9`).
    pub t_s: f64,
    /// The sample, `tracker_from_sensor`.
    pub pose: Isometry3<f64>,
}

/// How a capture window is taken and when it is refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureLimits {
    /// Length of the window ending at the last sample, seconds. Default 0.5.
    pub window_s: f64,
    /// Largest distance of any sample from the mean position, metres.
    /// Default 3 mm.
    pub max_motion_m: f64,
    /// Largest angle of any sample from the mean rotation, degrees.
    /// Default 1°.
    pub max_motion_deg: f64,
    /// Fewest samples the window must hold. Default 5.
    pub min_samples: usize,
}

impl Default for CaptureLimits {
    fn default() -> Self {
        Self {
            window_s: 0.5,
            max_motion_m: 0.003,
            max_motion_deg: 1.0,
            min_samples: 5,
        }
    }
}

/// An averaged capture and how still the sensor was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capture {
    /// The averaged sample, `tracker_from_sensor`.
    pub pose: Isometry3<f64>,
    /// Samples averaged.
    pub samples: usize,
    /// Time from the first to the last sample averaged, seconds.
    pub span_s: f64,
    /// Largest distance of a sample from the mean position, metres.
    pub motion_m: f64,
    /// Largest angle of a sample from the mean rotation, degrees.
    pub motion_deg: f64,
    /// RMS distance of the samples from the mean position, metres.
    pub std_m: f64,
    /// RMS angle of the samples from the mean rotation, degrees.
    pub std_deg: f64,
}

impl Capture {
    /// The fields of `registration.toml`'s quality table this capture fills.
    pub fn quality(&self) -> Quality {
        Quality {
            samples: Some(u32::try_from(self.samples).unwrap_or(u32::MAX)),
            motion_m: Some(self.motion_m),
            motion_deg: Some(self.motion_deg),
            std_m: Some(self.std_m),
            std_deg: Some(self.std_deg),
            ..Quality::default()
        }
    }
}

/// Why a capture was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CaptureError {
    /// Too few samples in the window: the tracker is not sending, or the
    /// window is too short for its rate.
    #[error("only {found} samples in the capture window, at least {needed} needed")]
    TooFewSamples {
        /// Samples in the window.
        found: usize,
        /// [`CaptureLimits::min_samples`].
        needed: usize,
    },
    /// A sample has NaN, infinite or non-unit values (tracker lost the
    /// sensor): capture again.
    #[error("sample {index} has NaN, infinite or non-unit values; capture again")]
    NotFinite {
        /// Index in the slice given.
        index: usize,
    },
    /// The timestamps are not increasing: samples are out of order or from
    /// two clocks.
    #[error("sample {index} is not later than the one before it")]
    TimeNotIncreasing {
        /// Index in the slice given.
        index: usize,
    },
    /// The sensor moved during the window: hold it still and capture again.
    #[error(
        "the sensor moved {:.1} mm and turned {motion_deg:.2}° during the capture \
         (limits {:.1} mm, {max_motion_deg:.2}°); hold it still and capture again",
        motion_m * 1e3, max_motion_m * 1e3
    )]
    Moved {
        /// Largest distance from the mean, metres.
        motion_m: f64,
        /// Largest angle from the mean, degrees.
        motion_deg: f64,
        /// The limit, metres.
        max_motion_m: f64,
        /// The limit, degrees.
        max_motion_deg: f64,
    },
    /// The limits are not usable (negative, NaN or zero minimum samples).
    #[error("the capture limits are not usable (negative, NaN, or min_samples = 0)")]
    InvalidLimits,
}

/// The Markley average of rotations: the unit quaternion maximising
/// `Σ (qᵢ·q)²`, i.e. the principal eigenvector of `Σ qᵢ·qᵢᵀ`. Each `qᵢ` and
/// `−qᵢ` count the same. `None` for an empty slice. The result has `w ≥ 0`.
pub fn average_rotation(rotations: &[UnitQuaternion<f64>]) -> Option<UnitQuaternion<f64>> {
    if rotations.is_empty() {
        return None;
    }
    let mut acc = Matrix4::<f64>::zeros();
    for q in rotations {
        let v = q.quaternion().coords;
        acc += v * v.transpose();
    }
    let eig = acc.symmetric_eigen();
    let (best, _) =
        eig.eigenvalues
            .iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |(bi, bv), (i, &v)| {
                if v > bv { (i, v) } else { (bi, bv) }
            });
    let mut v = eig.eigenvectors.column(best).into_owned();
    if v[3] < 0.0 {
        v = -v;
    }
    Some(UnitQuaternion::new_normalize(Quaternion::from(v)))
}

/// Averages the samples in the last [`CaptureLimits::window_s`] seconds of
/// `samples` (sorted by time): mean position, Markley rotation; refuses the
/// capture if any sample lies farther than the limits from the average.
pub fn average_capture(
    samples: &[TimedPose],
    limits: &CaptureLimits,
) -> Result<Capture, CaptureError> {
    let usable = |v: f64| v.is_finite() && v >= 0.0;
    if !usable(limits.window_s)
        || !usable(limits.max_motion_m)
        || !usable(limits.max_motion_deg)
        || limits.min_samples == 0
    {
        return Err(CaptureError::InvalidLimits);
    }
    for (index, s) in samples.iter().enumerate() {
        if !s.t_s.is_finite() || !util::isometry_ok(&s.pose) {
            return Err(CaptureError::NotFinite { index });
        }
        if index > 0 && s.t_s <= samples[index - 1].t_s {
            return Err(CaptureError::TimeNotIncreasing { index });
        }
    }
    let Some(last) = samples.last() else {
        return Err(CaptureError::TooFewSamples {
            found: 0,
            needed: limits.min_samples,
        });
    };
    // A little slack so a window of exactly n periods keeps n + 1 samples.
    let start_s = last.t_s - limits.window_s * (1.0 + 1e-9);
    let window: Vec<&TimedPose> = samples.iter().filter(|s| s.t_s >= start_s).collect();
    if window.len() < limits.min_samples {
        return Err(CaptureError::TooFewSamples {
            found: window.len(),
            needed: limits.min_samples,
        });
    }
    let n = window.len() as f64;
    let mean: Vector3<f64> = window
        .iter()
        .map(|s| s.pose.translation.vector)
        .sum::<Vector3<f64>>()
        / n;
    let rotations: Vec<UnitQuaternion<f64>> = window.iter().map(|s| s.pose.rotation).collect();
    let Some(rotation) = average_rotation(&rotations) else {
        return Err(CaptureError::TooFewSamples {
            found: 0,
            needed: limits.min_samples,
        });
    };
    let distances: Vec<f64> = window
        .iter()
        .map(|s| (s.pose.translation.vector - mean).norm())
        .collect();
    let angles: Vec<f64> = rotations
        .iter()
        .map(|q| util::angle_between_deg(q, &rotation))
        .collect();
    let capture = Capture {
        pose: Isometry3::from_parts(Translation3::from(mean), rotation),
        samples: window.len(),
        span_s: last.t_s - window[0].t_s,
        motion_m: util::max(&distances),
        motion_deg: util::max(&angles),
        std_m: util::rms(&distances),
        std_deg: util::rms(&angles),
    };
    if capture.motion_m > limits.max_motion_m || capture.motion_deg > limits.max_motion_deg {
        return Err(CaptureError::Moved {
            motion_m: capture.motion_m,
            motion_deg: capture.motion_deg,
            max_motion_m: limits.max_motion_m,
            max_motion_deg: limits.max_motion_deg,
        });
    }
    Ok(capture)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::basic::tests::{diff, pose};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, Normal};

    fn still(pose: Isometry3<f64>, n: usize, rate_hz: f64) -> Vec<TimedPose> {
        (0..n)
            .map(|i| TimedPose {
                t_s: 10.0 + i as f64 / rate_hz,
                pose,
            })
            .collect()
    }

    proptest! {
        #[test]
        fn still_sensor_averages_to_itself(
            t in prop::array::uniform3(-2.0f64..2.0),
            r in prop::array::uniform3(-3.0f64..3.0),
        ) {
            let p = pose(t, r);
            let c = average_capture(&still(p, 60, 120.0), &CaptureLimits::default()).unwrap();
            prop_assert!(diff(&c.pose, &p) < 1e-9);
            prop_assert_eq!(c.samples, 60);
            prop_assert!(c.motion_m < 1e-12 && c.motion_deg < 1e-5);
        }

        #[test]
        fn markley_ignores_quaternion_signs(
            r in prop::array::uniform3(-3.0f64..3.0),
            flips in prop::collection::vec(any::<bool>(), 3..20),
            spread in 0.0f64..0.05,
        ) {
            let centre = UnitQuaternion::from_euler_angles(r[0], r[1], r[2]);
            // Symmetric offsets about the centre: the average is the centre.
            let mut qs = Vec::new();
            for (i, flip) in flips.iter().enumerate() {
                let axis = nalgebra::Vector3::new(1.0, (i as f64).sin(), (i as f64).cos());
                for sign in [1.0, -1.0] {
                    let q = centre * UnitQuaternion::from_scaled_axis(axis.normalize() * spread * sign);
                    let q = if *flip { UnitQuaternion::new_unchecked(-q.into_inner()) } else { q };
                    qs.push(q);
                }
            }
            let avg = average_rotation(&qs).unwrap();
            prop_assert!(avg.angle_to(&centre) < 1e-6, "{}", avg.angle_to(&centre));
        }
    }

    #[test]
    fn averaging_shrinks_noise() {
        let truth = pose([0.1, 0.2, 0.3], [0.4, -0.5, 0.6]);
        let mut rng = StdRng::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.0005).unwrap();
        let rot_noise = Normal::new(0.0, 0.1f64.to_radians()).unwrap();
        let samples: Vec<TimedPose> = (0..60)
            .map(|i| {
                let dt = Vector3::from_fn(|_, _| noise.sample(&mut rng));
                let dr = Vector3::from_fn(|_, _| rot_noise.sample(&mut rng));
                let p = Isometry3::from_parts(
                    Translation3::from(truth.translation.vector + dt),
                    UnitQuaternion::from_scaled_axis(dr) * truth.rotation,
                );
                TimedPose {
                    t_s: i as f64 / 120.0,
                    pose: p,
                }
            })
            .collect();
        let c = average_capture(&samples, &CaptureLimits::default()).unwrap();
        let err_m = (c.pose.translation.vector - truth.translation.vector).norm();
        let err_deg = c.pose.rotation.angle_to(&truth.rotation).to_degrees();
        // One sample is off by ~0.87 mm and ~0.17° (3-D RMS); 60 averaged by
        // √60 ≈ 7.7 times less.
        assert!(err_m < 0.0003, "{err_m}");
        assert!(err_deg < 0.06, "{err_deg}");
        assert!(c.std_m > 0.0006 && c.std_m < 0.0012, "{}", c.std_m);
        let q = c.quality();
        assert_eq!(q.samples, Some(60));
        assert_eq!(q.motion_m, Some(c.motion_m));
    }

    #[test]
    fn only_the_last_window_is_used() {
        // The sensor arrives, then stays still for the last 0.5 s.
        let target = pose([0.0, 0.0, 0.3], [0.0, 0.0, 0.0]);
        let mut samples = Vec::new();
        for i in 0..240 {
            let t_s = i as f64 / 120.0;
            let arriving = (1.4 - t_s).max(0.0);
            let p = pose([arriving * 0.2, 0.0, 0.3], [0.0, arriving, 0.0]);
            samples.push(TimedPose { t_s, pose: p });
        }
        let c = average_capture(&samples, &CaptureLimits::default()).unwrap();
        assert_eq!(c.samples, 61);
        assert!(diff(&c.pose, &target) < 1e-12);
    }

    #[test]
    fn moving_sensor_is_refused_with_how_much_it_moved() {
        // 5 mm/s drift over 0.5 s: ±1.25 mm from the mean, under the 3 mm
        // limit; 20 mm/s: ±5 mm, refused.
        for (speed_m_s, refused) in [(0.005, false), (0.02, true)] {
            let samples: Vec<TimedPose> = (0..61)
                .map(|i| {
                    let t_s = i as f64 / 120.0;
                    TimedPose {
                        t_s,
                        pose: pose([speed_m_s * t_s, 0.0, 0.0], [0.0, 0.0, 0.0]),
                    }
                })
                .collect();
            let result = average_capture(&samples, &CaptureLimits::default());
            match (result, refused) {
                (Err(CaptureError::Moved { motion_m, .. }), true) => {
                    assert!((motion_m - speed_m_s * 0.25).abs() < 1e-9, "{motion_m}");
                }
                (Ok(c), false) => assert!((c.motion_m - speed_m_s * 0.25).abs() < 1e-9),
                (other, _) => panic!("{speed_m_s}: {other:?}"),
            }
        }
        // Turning 4° over the window: ±2°, over the 1° limit.
        let samples: Vec<TimedPose> = (0..61)
            .map(|i| {
                let t_s = i as f64 / 120.0;
                TimedPose {
                    t_s,
                    pose: pose([0.0; 3], [0.0, (8.0 * t_s).to_radians(), 0.0]),
                }
            })
            .collect();
        let err = average_capture(&samples, &CaptureLimits::default()).unwrap_err();
        let CaptureError::Moved { motion_deg, .. } = err else {
            panic!("{err:?}")
        };
        assert!((motion_deg - 2.0).abs() < 1e-6, "{motion_deg}");
        assert!(err.to_string().contains("2.00°"), "{err}");
    }

    #[test]
    fn bad_inputs_are_refused() {
        let p = Isometry3::identity();
        assert_eq!(
            average_capture(&[], &CaptureLimits::default()),
            Err(CaptureError::TooFewSamples {
                found: 0,
                needed: 5
            })
        );
        assert_eq!(
            average_capture(&still(p, 3, 120.0), &CaptureLimits::default()),
            Err(CaptureError::TooFewSamples {
                found: 3,
                needed: 5
            })
        );
        let mut nan = still(p, 10, 120.0);
        nan[4].pose.translation.x = f64::NAN;
        assert_eq!(
            average_capture(&nan, &CaptureLimits::default()),
            Err(CaptureError::NotFinite { index: 4 })
        );
        let mut late = still(p, 10, 120.0);
        late[6].t_s = late[2].t_s;
        assert_eq!(
            average_capture(&late, &CaptureLimits::default()),
            Err(CaptureError::TimeNotIncreasing { index: 6 })
        );
        let limits = CaptureLimits {
            window_s: f64::NAN,
            ..CaptureLimits::default()
        };
        assert_eq!(
            average_capture(&still(p, 10, 120.0), &limits),
            Err(CaptureError::InvalidLimits)
        );
        // The paper's single sample is a window of zero length.
        let single = CaptureLimits {
            window_s: 0.0,
            min_samples: 1,
            ..CaptureLimits::default()
        };
        let mut rng = StdRng::seed_from_u64(1);
        let mut moving = still(p, 10, 120.0);
        for s in &mut moving {
            s.pose.translation.x = rng.random_range(-0.1..0.1);
        }
        let c = average_capture(&moving, &single).unwrap();
        assert_eq!(c.samples, 1);
        assert_eq!(c.pose, moving[9].pose);
    }
}
