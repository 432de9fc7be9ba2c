//! Time alignment of a measured series with a reference series (seed 002
//! dynamic accuracy): the reference is interpolated at each measurement's
//! instant — linearly in position, by slerp in orientation — never across a
//! gap in the reference and never outside its span.
//!
//! When the reference is a second tracking system whose sensor is rigidly
//! joined to the measured one, [`hand_eye_errors`] first solves seed 002's
//! `A_i·X = Z·B_i` (eq. 20–21) on the aligned pairs and compares `A_i·X`
//! with `Z·B_i`, as the paper does after its calibration.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use trackbus_registration::solve::hand_eye::{
    HandEye, HandEyeError, HandEyeOptions, HandEyePair, solve_hand_eye,
};

use crate::series::Series;
use crate::stats::PoseError;

/// How a measurement is matched with the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignOptions {
    /// Added to every measurement time before the reference is looked up,
    /// nanoseconds: the reference clock minus the measured clock.
    pub offset_nanos: i64,
    /// The reference is not interpolated between two samples further apart
    /// than this, nanoseconds.
    pub max_gap_nanos: u64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        Self {
            offset_nanos: 0,
            max_gap_nanos: 50_000_000,
        }
    }
}

/// The reference's pose at `t_nanos`: interpolated between the samples
/// around it; `None` outside its span or across a gap.
pub fn pose_at(
    reference: &Series,
    t_nanos: u64,
    max_gap_nanos: u64,
) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
    let s = &reference.samples;
    let i = s.partition_point(|x| x.t_nanos <= t_nanos);
    if i == 0 {
        return None;
    }
    let a = &s[i - 1];
    if a.t_nanos == t_nanos {
        return Some((a.pos_m, a.rot));
    }
    let b = s.get(i)?;
    if b.t_nanos - a.t_nanos > max_gap_nanos {
        return None;
    }
    let u = (t_nanos - a.t_nanos) as f64 / (b.t_nanos - a.t_nanos) as f64;
    let p = a.pos_m.lerp(&b.pos_m, u);
    let r = a.rot.try_slerp(&b.rot, u, 1e-12).unwrap_or(a.rot);
    Some((p, r))
}

/// The errors of `measured` against `reference`, interpolated at each
/// measurement's time, and how many measurements had no reference.
pub fn errors_against(
    measured: &Series,
    reference: &Series,
    options: &AlignOptions,
) -> (Vec<PoseError>, usize) {
    let t0 = measured.samples.first().map_or(0, |s| s.t_nanos);
    let mut skipped = 0;
    let mut out = Vec::with_capacity(measured.len());
    for s in &measured.samples {
        let t_ref = s.t_nanos.saturating_add_signed(options.offset_nanos);
        match pose_at(reference, t_ref, options.max_gap_nanos) {
            Some((p, r)) => out.push(PoseError {
                t_s: (s.t_nanos - t0) as f64 * 1e-9,
                dp_m: s.pos_m - p,
                dr: s.rot * r.inverse(),
            }),
            None => skipped += 1,
        }
    }
    (out, skipped)
}

/// The result of a hand-eye comparison.
#[derive(Debug, Clone)]
pub struct HandEyeComparison {
    /// The calibration found (`X`: reference sensor → measured sensor; `Z`:
    /// reference frame → measured frame).
    pub solve: HandEye,
    /// The errors of `A_i·X` against `Z·B_i`, in the measured frame.
    pub errors: Vec<PoseError>,
    /// Measurements with no reference at their instant.
    pub skipped: usize,
}

/// Aligns the two series, solves `A_i·X = Z·B_i` over every aligned pair
/// (`A_i` measured, `B_i` the reference) and returns the errors after the
/// calibration. The sensors must have turned about at least two different
/// axes (the solver says so when they did not).
pub fn hand_eye_errors(
    measured: &Series,
    reference: &Series,
    options: &AlignOptions,
) -> Result<HandEyeComparison, HandEyeError> {
    let t0 = measured.samples.first().map_or(0, |s| s.t_nanos);
    let mut pairs = Vec::new();
    let mut times = Vec::new();
    let mut skipped = 0;
    for s in &measured.samples {
        let t_ref = s.t_nanos.saturating_add_signed(options.offset_nanos);
        match pose_at(reference, t_ref, options.max_gap_nanos) {
            Some((p, r)) => {
                pairs.push(HandEyePair {
                    a: s.isometry(),
                    b: Isometry3::from_parts(Translation3::from(p), r),
                });
                times.push((s.t_nanos - t0) as f64 * 1e-9);
            }
            None => skipped += 1,
        }
    }
    let solve = solve_hand_eye(&pairs, &HandEyeOptions::default())?;
    let errors = pairs
        .iter()
        .zip(times)
        .map(|(pair, t_s)| {
            let ax = pair.a * solve.sensor_a_from_sensor_b;
            let zb = solve.a_from_b * pair.b;
            PoseError {
                t_s,
                dp_m: ax.translation.vector - zb.translation.vector,
                dr: ax.rotation * zb.rotation.inverse(),
            }
        })
        .collect();
    Ok(HandEyeComparison {
        solve,
        errors,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::series::Stamps;
    use crate::stats::accuracy;

    fn series(name: &str, f: impl Fn(f64) -> Isometry3<f64>, t0: u64, dt: u64, n: usize) -> Series {
        let mut s = Series::new(name);
        for i in 0..n {
            let t = t0 + i as u64 * dt;
            let pose = f(t as f64 * 1e-9);
            let q = pose.rotation;
            s.push(
                pose.translation.vector.into(),
                [q.w, q.i, q.j, q.k],
                Stamps {
                    t_sample: t,
                    ..Stamps::default()
                },
            )
            .unwrap();
        }
        s.finish();
        s
    }

    fn motion(t: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(
                0.2 * (1.3 * t).sin(),
                0.1 * (0.7 * t).cos(),
                0.5 + 0.05 * t.sin(),
            ),
            UnitQuaternion::from_euler_angles(
                0.4 * (0.9 * t).sin(),
                0.3 * (1.7 * t).cos(),
                0.8 * t.sin(),
            ),
        )
    }

    #[test]
    fn interpolation_between_samples_is_close_to_the_motion() {
        // Reference at 100 Hz, measurements at 90 Hz in between its samples.
        let reference = series("ref", motion, 1_000_000_000, 10_000_000, 500);
        let measured = series("m", motion, 1_003_000_000, 11_111_111, 400);
        let (errors, skipped) = errors_against(&measured, &reference, &AlignOptions::default());
        assert!(skipped <= 1, "skipped {skipped}");
        let a = accuracy(&errors, true).unwrap();
        // Interpolation error of a smooth motion over 10 ms: well under 0.1 mm.
        assert!(a.position_m.rmse < 1e-4, "{:?}", a.position_m);
        assert!(a.orientation_deg.rmse < 0.01, "{:?}", a.orientation_deg);
    }

    #[test]
    fn a_clock_offset_is_undone_by_the_offset_option() {
        // The reference's clock runs 30 ms ahead.
        let offset = 30_000_000u64;
        let reference = series(
            "ref",
            |t| motion(t - 0.03),
            1_000_000_000 + offset,
            10_000_000,
            500,
        );
        let measured = series("m", motion, 1_100_000_000, 10_000_000, 300);
        let (wrong, _) = errors_against(&measured, &reference, &AlignOptions::default());
        let (right, _) = errors_against(
            &measured,
            &reference,
            &AlignOptions {
                offset_nanos: offset as i64,
                ..AlignOptions::default()
            },
        );
        let w = accuracy(&wrong, true).unwrap().position_m.rmse;
        let r = accuracy(&right, true).unwrap().position_m.rmse;
        assert!(w > 1e-3, "30 ms off should show: {w}");
        assert!(r < 1e-6, "aligned: {r}");
    }

    #[test]
    fn gaps_and_the_outside_are_not_interpolated() {
        let mut reference = series("ref", motion, 1_000_000_000, 10_000_000, 300);
        // A 200 ms dropout in the middle.
        reference
            .samples
            .retain(|s| !(2_000_000_000..2_200_000_000).contains(&s.t_nanos));
        let measured = series("m", motion, 500_000_000, 10_000_000, 400);
        let (errors, skipped) = errors_against(&measured, &reference, &AlignOptions::default());
        // 50 before the reference starts, ~21 in the gap, 50 after it ends.
        assert!(skipped >= 50 + 19 + 50, "skipped {skipped}");
        assert_eq!(errors.len() + skipped, 400);
    }

    #[test]
    fn hand_eye_finds_the_joint_and_leaves_only_the_noise() {
        // The reference system sees the joined sensor from another frame.
        let a_from_b = Isometry3::from_parts(
            Translation3::new(0.5, -0.2, 1.0),
            UnitQuaternion::from_euler_angles(0.1, 1.2, -0.4),
        );
        let sa_from_sb = Isometry3::from_parts(
            Translation3::new(0.02, 0.05, -0.01),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 1.5),
        );
        let measured = series("m", motion, 1_000_000_000, 10_000_000, 1500);
        let reference = series(
            "ref",
            |t| a_from_b.inverse() * motion(t) * sa_from_sb,
            1_000_000_000,
            10_000_000,
            1500,
        );
        // Without the calibration the error is the whole frame offset.
        let (raw, _) = errors_against(&measured, &reference, &AlignOptions::default());
        assert!(accuracy(&raw, true).unwrap().position_m.trueness.unwrap() > 0.1);
        let c = hand_eye_errors(&measured, &reference, &AlignOptions::default()).unwrap();
        let a = accuracy(&c.errors, true).unwrap();
        assert!(a.position_m.rmse < 1e-6, "{:?}", a.position_m);
        assert!(a.orientation_deg.rmse < 1e-4, "{:?}", a.orientation_deg);
        let dz = c.solve.a_from_b.translation.vector - a_from_b.translation.vector;
        assert!(dz.norm() < 1e-6, "Z off by {dz}");
    }
}
