//! The time offset between two pose streams, before a hand-eye solve.
//!
//! Two rigidly joined sensors turn at the same angular speed whatever the
//! frames of their tracking systems, so the offset between the two clocks is
//! where the angular speeds of the two streams correlate best. Both speeds
//! are measured on a common time grid (each over a short centred baseline
//! of interpolated poses, which averages out tracker noise) and compared by
//! normalised cross-correlation over the search range; the peak is refined to a
//! fraction of a grid step by a parabola through it and its neighbours.
//!
//! A skew of a few tens of milliseconds silently spoils a hand-eye
//! calibration of a moving sensor (at 90°/s, 37 ms is 3.3° of rotation).

use nalgebra::{Isometry3, Translation3};

use super::capture::TimedPose;
use super::hand_eye::HandEyePair;
use super::util;
use crate::file::Quality;

/// Which stream an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// The first stream (`a`).
    A,
    /// The second stream (`b`).
    B,
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::A => "A",
            Self::B => "B",
        })
    }
}

/// How the offset is searched for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeOffsetOptions {
    /// Step of the common grid, seconds. Default 5 ms.
    pub grid_step_s: f64,
    /// Offsets from `−max_offset_s` to `+max_offset_s` are searched.
    /// Default 0.5 s.
    pub max_offset_s: f64,
    /// Baseline over which the angular speed is measured (see
    /// [`angular_speed`]), seconds. Default 50 ms.
    pub speed_baseline_s: f64,
    /// The streams must overlap at least this long at every offset
    /// searched, seconds. Default 2 s.
    pub min_overlap_s: f64,
    /// A peak correlation below this is refused as no clear match.
    /// Default 0.5.
    pub min_correlation: f64,
}

impl Default for TimeOffsetOptions {
    fn default() -> Self {
        Self {
            grid_step_s: 0.005,
            max_offset_s: 0.5,
            speed_baseline_s: 0.05,
            min_overlap_s: 2.0,
            min_correlation: 0.5,
        }
    }
}

/// The estimated offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeOffset {
    /// Seconds by which stream B's timestamps are late: the instant A
    /// stamps `t` is stamped `t + offset_s` by B. Subtract it from B's
    /// stamps to align them with A's.
    pub offset_s: f64,
    /// Normalised cross-correlation at the peak, in `[−1, 1]`: the
    /// confidence (near 1 for a clean match).
    pub correlation: f64,
    /// How long the streams overlap at that offset, seconds.
    pub overlap_s: f64,
}

impl TimeOffset {
    /// The field of `registration.toml`'s quality table this estimate fills.
    pub fn quality(&self) -> Quality {
        Quality {
            time_offset_s: Some(self.offset_s),
            ..Quality::default()
        }
    }
}

/// Why the offset cannot be estimated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TimeOffsetError {
    /// A stream has too few samples: record longer.
    #[error("stream {stream} has {found} samples, at least {needed} needed")]
    TooFewSamples {
        /// Which stream.
        stream: Stream,
        /// Samples given.
        found: usize,
        /// Samples needed.
        needed: usize,
    },
    /// A sample has NaN, infinite or non-unit values: drop it.
    #[error("stream {stream}: sample {index} has NaN, infinite or non-unit values")]
    NotFinite {
        /// Which stream.
        stream: Stream,
        /// Index in that stream.
        index: usize,
    },
    /// The timestamps are not increasing: sort the stream.
    #[error("stream {stream}: sample {index} is not later than the one before it")]
    TimeNotIncreasing {
        /// Which stream.
        stream: Stream,
        /// Index in that stream.
        index: usize,
    },
    /// A stream's angular speed does not vary: turn the sensors back and
    /// forth at varying speed while recording.
    #[error("stream {stream} shows no varying rotation; turn the sensors at varying speed")]
    NoMotion {
        /// Which stream.
        stream: Stream,
    },
    /// The streams overlap too little in time for the search range: record
    /// both at the same time, longer, or search a smaller range.
    #[error(
        "the streams overlap {overlap_s:.1} s at some offset searched, at least {min_overlap_s:.1} s needed"
    )]
    TooLittleOverlap {
        /// The shortest overlap over the offsets searched, seconds.
        overlap_s: f64,
        /// [`TimeOffsetOptions::min_overlap_s`].
        min_overlap_s: f64,
    },
    /// The best match is at the edge of the search range, so the true
    /// offset may lie beyond it: search a larger range.
    #[error("the best match is at the search limit ({offset_s:+.3} s); search a larger range")]
    PeakAtSearchLimit {
        /// The offset at the limit, seconds.
        offset_s: f64,
    },
    /// No offset matches the two streams well: they are not from joined
    /// sensors, or the motion was too slow or too noisy.
    #[error(
        "no clear match between the streams (peak correlation {correlation:.2}, need {min_correlation:.2})"
    )]
    WeakCorrelation {
        /// The best correlation found.
        correlation: f64,
        /// [`TimeOffsetOptions::min_correlation`].
        min_correlation: f64,
    },
    /// An option is zero, negative or NaN.
    #[error("the time-offset options are not usable")]
    InvalidOptions,
}

fn check_stream(stream: Stream, poses: &[TimedPose]) -> Result<(), TimeOffsetError> {
    for (index, s) in poses.iter().enumerate() {
        if !s.t_s.is_finite() || !util::isometry_ok(&s.pose) {
            return Err(TimeOffsetError::NotFinite { stream, index });
        }
        if index > 0 && s.t_s <= poses[index - 1].t_s {
            return Err(TimeOffsetError::TimeNotIncreasing { stream, index });
        }
    }
    if poses.len() < 3 {
        return Err(TimeOffsetError::TooFewSamples {
            stream,
            found: poses.len(),
            needed: 3,
        });
    }
    Ok(())
}

/// Angular speed of a sorted stream at `t_s`, rad/s, measured over a
/// centred baseline: the angle between the (interpolated) poses at
/// `t_s ∓ baseline_s/2`, divided by `baseline_s`. `None` if that interval is
/// not inside the stream. A longer baseline averages out more tracker noise
/// (and does not bias the magnitude the way smoothing noisy per-sample
/// speeds would); it must stay short against the motion.
pub fn angular_speed(stream: &[TimedPose], t_s: f64, baseline_s: f64) -> Option<f64> {
    let before = pose_at(stream, t_s - 0.5 * baseline_s)?;
    let after = pose_at(stream, t_s + 0.5 * baseline_s)?;
    Some(before.rotation.angle_to(&after.rotation) / baseline_s)
}

/// A series on the grid `t0 + j·h` for `j` in `first .. first + values.len()`.
struct Gridded {
    first: i64,
    values: Vec<f64>,
}

impl Gridded {
    fn last(&self) -> i64 {
        self.first + self.values.len() as i64 - 1
    }
}

/// The angular speed of a stream at the grid points where its baseline
/// fits inside the stream (one contiguous run).
fn speed_on_grid(stream: &[TimedPose], t0: f64, h: f64, baseline_s: f64) -> Gridded {
    let mut grid = Gridded {
        first: 0,
        values: Vec::new(),
    };
    let (Some(start), Some(end)) = (stream.first(), stream.last()) else {
        return grid;
    };
    let half = 0.5 * baseline_s;
    let lo = ((start.t_s + half - t0) / h).floor() as i64;
    let hi = ((end.t_s - half - t0) / h).ceil() as i64;
    for j in lo..=hi {
        match angular_speed(stream, t0 + j as f64 * h, baseline_s) {
            Some(v) => {
                if grid.values.is_empty() {
                    grid.first = j;
                }
                grid.values.push(v);
            }
            None if grid.values.is_empty() => {}
            None => break,
        }
    }
    grid
}

/// Normalised cross-correlation of `a[j]` with `b[j + lag]` over their
/// overlap; `None` if the overlap is shorter than `min_points` or flat.
fn ncc(a: &Gridded, b: &Gridded, lag: i64, min_points: usize) -> (Option<f64>, usize) {
    let lo = a.first.max(b.first - lag);
    let hi = a.last().min(b.last() - lag);
    if hi < lo {
        return (None, 0);
    }
    let n = usize::try_from(hi - lo + 1).unwrap_or(0);
    if n < min_points.max(3) {
        return (None, n);
    }
    let (mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for j in lo..=hi {
        let x = a.values[usize::try_from(j - a.first).unwrap_or(0)];
        let y = b.values[usize::try_from(j + lag - b.first).unwrap_or(0)];
        sx += x;
        sy += y;
        sxx += x * x;
        syy += y * y;
        sxy += x * y;
    }
    let nf = n as f64;
    let cov = sxy - sx * sy / nf;
    let vx = sxx - sx * sx / nf;
    let vy = syy - sy * sy / nf;
    if vx <= 0.0 || vy <= 0.0 {
        return (None, n);
    }
    (Some(cov / (vx * vy).sqrt()), n)
}

/// Variance of a series (0 if empty).
fn variance(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
}

/// Estimates by how much stream B's clock is late relative to stream A's
/// (see [`TimeOffset::offset_s`]) from the angular speed of both streams.
pub fn estimate_time_offset(
    a: &[TimedPose],
    b: &[TimedPose],
    options: &TimeOffsetOptions,
) -> Result<TimeOffset, TimeOffsetError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let non_negative = |v: f64| v.is_finite() && v >= 0.0;
    let usable = positive(options.grid_step_s)
        && positive(options.max_offset_s)
        && positive(options.speed_baseline_s)
        && non_negative(options.min_overlap_s)
        && !options.min_correlation.is_nan();
    if !usable {
        return Err(TimeOffsetError::InvalidOptions);
    }
    check_stream(Stream::A, a)?;
    check_stream(Stream::B, b)?;
    let h = options.grid_step_s;
    let t0 = a[0].t_s;
    let ga = speed_on_grid(a, t0, h, options.speed_baseline_s);
    let gb = speed_on_grid(b, t0, h, options.speed_baseline_s);
    // A flat or (numerically) still stream has nothing to correlate.
    for (stream, g) in [(Stream::A, &ga), (Stream::B, &gb)] {
        let mean = g.values.iter().sum::<f64>() / g.values.len().max(1) as f64;
        if g.values.len() < 3 || variance(&g.values) <= 1e-12 * mean.powi(2).max(1e-12) {
            return Err(TimeOffsetError::NoMotion { stream });
        }
    }
    let max_lag = (options.max_offset_s / h).ceil() as i64;
    let min_points = (options.min_overlap_s / h).ceil() as usize;
    let mut scores = Vec::with_capacity(usize::try_from(2 * max_lag + 1).unwrap_or(0));
    let mut shortest = usize::MAX;
    for lag in -max_lag..=max_lag {
        let (r, n) = ncc(&ga, &gb, lag, min_points);
        shortest = shortest.min(n);
        scores.push((lag, r, n));
    }
    if shortest < min_points {
        return Err(TimeOffsetError::TooLittleOverlap {
            overlap_s: shortest as f64 * h,
            min_overlap_s: options.min_overlap_s,
        });
    }
    let Some((best, &(lag, Some(peak), n))) = scores
        .iter()
        .enumerate()
        .filter(|(_, s)| s.1.is_some())
        .max_by(|x, y| x.1.1.unwrap_or(-1.0).total_cmp(&y.1.1.unwrap_or(-1.0)))
    else {
        return Err(TimeOffsetError::NoMotion { stream: Stream::A });
    };
    if lag.abs() == max_lag {
        return Err(TimeOffsetError::PeakAtSearchLimit {
            offset_s: lag as f64 * h,
        });
    }
    if peak < options.min_correlation {
        return Err(TimeOffsetError::WeakCorrelation {
            correlation: peak,
            min_correlation: options.min_correlation,
        });
    }
    // Parabola through the peak and its neighbours.
    let delta = match (scores[best - 1].1, scores[best + 1].1) {
        (Some(left), Some(right)) => {
            let curvature = left - 2.0 * peak + right;
            if curvature < 0.0 {
                (0.5 * (left - right) / curvature).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        }
        _ => 0.0,
    };
    Ok(TimeOffset {
        offset_s: (lag as f64 + delta) * h,
        correlation: peak,
        overlap_s: n as f64 * h,
    })
}

/// The pose of a sorted stream at time `t_s`: linear in position, slerp in
/// rotation between the two samples around it; `None` outside the stream.
pub fn pose_at(stream: &[TimedPose], t_s: f64) -> Option<Isometry3<f64>> {
    let (first, last) = (stream.first()?, stream.last()?);
    if !(first.t_s..=last.t_s).contains(&t_s) {
        return None;
    }
    let i = stream.partition_point(|s| s.t_s <= t_s);
    if i == stream.len() {
        return Some(last.pose);
    }
    let (a, b) = (&stream[i - 1], &stream[i]);
    let s = (t_s - a.t_s) / (b.t_s - a.t_s);
    let t = a
        .pose
        .translation
        .vector
        .lerp(&b.pose.translation.vector, s);
    let r = a
        .pose
        .rotation
        .try_slerp(&b.pose.rotation, s, 1e-12)
        .unwrap_or(a.pose.rotation);
    Some(Isometry3::from_parts(Translation3::from(t), r))
}

/// Hand-eye pairs from two streams: each sample of A with B interpolated at
/// the same instant (B's stamp `t + offset_s`), kept only where B's two
/// surrounding samples are at most `max_gap_s` apart (no interpolation
/// across dropouts).
pub fn pair_streams(
    a: &[TimedPose],
    b: &[TimedPose],
    offset_s: f64,
    max_gap_s: f64,
) -> Vec<HandEyePair> {
    a.iter()
        .filter_map(|s| {
            let t_b = s.t_s + offset_s;
            let i = b.partition_point(|x| x.t_s <= t_b);
            let gap_ok = i > 0 && (i == b.len() || b[i].t_s - b[i - 1].t_s <= max_gap_s);
            if !gap_ok {
                return None;
            }
            pose_at(b, t_b).map(|pb| HandEyePair { a: s.pose, b: pb })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::basic::tests::{diff, pose};
    use crate::solve::hand_eye::tests::noisy;
    use crate::solve::hand_eye::{HandEyeOptions, solve_hand_eye};
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{SeedableRng, rngs::StdRng};

    /// A hand waving the joined sensors: a smooth, non-periodic rotation and
    /// translation (sums of sines with incommensurate frequencies).
    fn motion(t: f64) -> Isometry3<f64> {
        let r = Vector3::new(
            0.9 * (1.3 * t).sin() + 0.4 * (3.7 * t + 1.0).sin(),
            0.7 * (0.9 * t + 0.5).sin() + 0.5 * (2.9 * t).sin(),
            1.1 * (0.6 * t + 2.0).sin() + 0.3 * (4.3 * t + 0.3).sin(),
        );
        let p = Vector3::new(
            0.2 * (0.7 * t).sin(),
            0.1 * (1.1 * t + 1.0).sin(),
            0.15 * (0.5 * t + 2.0).sin(),
        );
        Isometry3::from_parts(Translation3::from(p), UnitQuaternion::from_scaled_axis(r))
    }

    /// Stream A at `rate_a`, stream B (other frames) at `rate_b` with B's
    /// clock `skew_s` late, both with tracker noise.
    fn streams(
        skew_s: f64,
        rate_a: f64,
        rate_b: f64,
        seconds: f64,
    ) -> (Vec<TimedPose>, Vec<TimedPose>) {
        let x = pose([0.03, -0.02, 0.05], [0.3, -1.2, 2.0]);
        let z = pose([1.5, 0.2, -0.7], [0.1, 0.4, -2.5]);
        let mut rng = StdRng::seed_from_u64(21);
        let a = (0..(seconds * rate_a) as usize)
            .map(|i| {
                let t = i as f64 / rate_a;
                TimedPose {
                    t_s: 100.0 + t,
                    pose: noisy(&mut rng, &motion(t), 0.0005, 0.1),
                }
            })
            .collect();
        let b = (0..(seconds * rate_b) as usize)
            .map(|i| {
                let t = i as f64 / rate_b + 0.0031;
                // a = z·b·x⁻¹ ⇒ b = z⁻¹·a·x.
                TimedPose {
                    t_s: 100.0 + t + skew_s,
                    pose: noisy(&mut rng, &(z.inverse() * motion(t) * x), 0.0005, 0.1),
                }
            })
            .collect();
        (a, b)
    }

    #[test]
    fn recovers_a_known_skew() {
        for skew_s in [0.037, -0.0123, 0.0] {
            let (a, b) = streams(skew_s, 120.0, 90.0, 20.0);
            let got = estimate_time_offset(&a, &b, &TimeOffsetOptions::default()).unwrap();
            assert!(
                (got.offset_s - skew_s).abs() < 0.002,
                "{skew_s}: {}",
                got.offset_s
            );
            assert!(got.correlation > 0.9, "{}", got.correlation);
            assert!(got.quality().time_offset_s == Some(got.offset_s));
        }
    }

    #[test]
    fn skew_corrected_pairs_give_an_exact_hand_eye() {
        let skew_s = 0.037;
        let (a, b) = streams(skew_s, 120.0, 240.0, 20.0);
        let x = pose([0.03, -0.02, 0.05], [0.3, -1.2, 2.0]);
        let est = estimate_time_offset(&a, &b, &TimeOffsetOptions::default()).unwrap();
        let err_deg = |offset_s: f64| {
            let pairs = pair_streams(&a, &b, offset_s, 0.02);
            let got = solve_hand_eye(&pairs, &HandEyeOptions::default()).unwrap();
            got.sensor_a_from_sensor_b
                .rotation
                .angle_to(&x.rotation)
                .to_degrees()
        };
        let (skewed, corrected) = (err_deg(0.0), err_deg(est.offset_s));
        // Ignoring 37 ms of skew costs degrees; correcting it leaves the noise.
        assert!(skewed > 5.0 * corrected, "{skewed} vs {corrected}");
        assert!(corrected < 0.2, "{corrected}");
    }

    #[test]
    fn impossible_inputs_are_refused() {
        let opts = TimeOffsetOptions::default();
        let (a, b) = streams(0.3, 120.0, 90.0, 20.0);
        let narrow = TimeOffsetOptions {
            max_offset_s: 0.2,
            ..opts
        };
        assert!(matches!(
            estimate_time_offset(&a, &b, &narrow),
            Err(TimeOffsetError::PeakAtSearchLimit { offset_s }) if (offset_s - 0.2).abs() < 1e-9
        ));
        let still: Vec<TimedPose> = (0..2000)
            .map(|i| TimedPose {
                t_s: 100.0 + i as f64 / 100.0,
                pose: Isometry3::identity(),
            })
            .collect();
        assert_eq!(
            estimate_time_offset(&a, &still, &opts),
            Err(TimeOffsetError::NoMotion { stream: Stream::B })
        );
        let short = &b[..150];
        assert!(matches!(
            estimate_time_offset(&a, short, &opts),
            Err(TimeOffsetError::TooLittleOverlap { .. })
        ));
        let mut nan = a.clone();
        nan[10].pose.translation.x = f64::NAN;
        assert_eq!(
            estimate_time_offset(&nan, &b, &opts),
            Err(TimeOffsetError::NotFinite {
                stream: Stream::A,
                index: 10
            })
        );
        let mut unsorted = b.clone();
        unsorted.swap(5, 6);
        assert_eq!(
            estimate_time_offset(&a, &unsorted, &opts),
            Err(TimeOffsetError::TimeNotIncreasing {
                stream: Stream::B,
                index: 6
            })
        );
        assert!(matches!(
            estimate_time_offset(&a[..2], &b, &opts),
            Err(TimeOffsetError::TooFewSamples {
                stream: Stream::A,
                ..
            })
        ));
        // Unrelated motions: no clear match.
        let (c, _) = streams(0.0, 120.0, 90.0, 20.0);
        let other: Vec<TimedPose> = c
            .iter()
            .map(|s| TimedPose {
                t_s: s.t_s,
                pose: motion(3.1 * (s.t_s - 100.0) + 50.0),
            })
            .collect();
        assert!(matches!(
            estimate_time_offset(&a, &other, &opts),
            Err(TimeOffsetError::WeakCorrelation { .. } | TimeOffsetError::PeakAtSearchLimit { .. })
        ));
    }

    #[test]
    fn pose_at_interpolates() {
        let s = [
            TimedPose {
                t_s: 1.0,
                pose: pose([0.0; 3], [0.0; 3]),
            },
            TimedPose {
                t_s: 2.0,
                pose: pose([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            },
        ];
        let mid = pose_at(&s, 1.25).unwrap();
        assert!(diff(&mid, &pose([0.25, 0.0, 0.0], [0.0, 0.0, 0.25])) < 1e-12);
        assert!(pose_at(&s, 0.5).is_none() && pose_at(&s, 2.5).is_none());
        assert_eq!(pose_at(&s, 2.0), Some(s[1].pose));
    }
}
