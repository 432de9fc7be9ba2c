//! The evaluations of `trackbus eval static` and `eval dynamic` on a
//! [`Capture`]: which series is compared with which reference, and how.

use nalgebra::{UnitQuaternion, Vector3};

use crate::align::{AlignOptions, errors_against, hand_eye_errors};
use crate::report::{AccuracyReport, Evaluated};
use crate::series::{Capture, Series};
use crate::stats::{PoseError, accuracy, errors_about_mean, errors_against_fixed};

/// What a target is compared with.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// Nothing: only the spread around the mean (trueness unknown).
    None,
    /// A known fixed pose in display coordinates (a grid point, a jig).
    Fixed {
        /// Position, metres.
        pos_m: Vector3<f64>,
        /// Orientation.
        rot: UnitQuaternion<f64>,
    },
    /// The ground truth of the device sensor that feeds the target
    /// (simulated devices publish it).
    Truth,
    /// Another target: a second tracking system's sensor joined to this
    /// one. With `hand_eye`, `A_i·X = Z·B_i` is solved first (seed 002
    /// eq. 20–21); without, both are taken to be registered to the display
    /// already and the same point.
    Target {
        /// The reference target.
        name: String,
        /// Calibrate the two systems to each other first.
        hand_eye: bool,
    },
}

impl Reference {
    /// Words for the report.
    pub fn describe(&self) -> Option<String> {
        match self {
            Self::None => None,
            Self::Fixed { pos_m, rot } => {
                let (r, p, y) = rot.euler_angles();
                Some(format!(
                    "the fixed pose ({:.4}, {:.4}, {:.4}) m, ({:.2}, {:.2}, {:.2})°",
                    pos_m.x,
                    pos_m.y,
                    pos_m.z,
                    r.to_degrees(),
                    p.to_degrees(),
                    y.to_degrees()
                ))
            }
            Self::Truth => Some("the ground truth".into()),
            Self::Target { name, hand_eye } => Some(format!(
                "target {name}{}",
                if *hand_eye {
                    " after a hand-eye calibration"
                } else {
                    ""
                }
            )),
        }
    }
}

/// Why an evaluation cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// The target has too few poses.
    #[error(
        "target {target} has {poses} fresh poses ({rejected} refused as invalid, {not_fresh} not fresh): at least 2 are needed; is it tracked?"
    )]
    NoPoses {
        /// The target.
        target: String,
        /// Its fresh poses.
        poses: usize,
        /// Refused.
        rejected: usize,
        /// Not fresh.
        not_fresh: usize,
    },
    /// No ground truth for the target.
    #[error(
        "no ground truth arrived for target {target} (fed by: {fed_by}); only simulated devices publish it"
    )]
    NoTruth {
        /// The target.
        target: String,
        /// Its device sensor, if known.
        fed_by: String,
    },
    /// The reference target has no poses.
    #[error("the reference target {0} has no poses")]
    NoReference(String),
    /// Measurement and reference never overlap.
    #[error(
        "no pose of {target} has a reference at its instant ({skipped} without): do the two streams overlap in time (see --time-offset, --max-gap)?"
    )]
    NoOverlap {
        /// The target.
        target: String,
        /// Poses without a reference.
        skipped: usize,
    },
    /// The hand-eye calibration failed.
    #[error("the hand-eye calibration failed: {0}")]
    HandEye(String),
}

/// The errors of one series, as they went into a report (for plots).
#[derive(Debug, Clone)]
pub struct ErrorSeries {
    /// `filtered` or `unfiltered`.
    pub label: &'static str,
    /// Against the reference, if there is one.
    pub against_reference: Vec<PoseError>,
    /// Around the mean (static only).
    pub about_mean: Vec<PoseError>,
}

fn evaluate_series(
    test: &'static str,
    series: &Series,
    reference: &Reference,
    reference_series: Option<&Series>,
    align: &AlignOptions,
    notes: &mut Vec<String>,
) -> Result<(Evaluated, ErrorSeries), EvalError> {
    let label = if series.name.contains("unfiltered") {
        "unfiltered"
    } else {
        "filtered"
    };
    let about = if test == "static" {
        errors_about_mean(series)
    } else {
        Vec::new()
    };
    let mut no_reference = 0;
    let against: Vec<PoseError> = match (reference, reference_series) {
        (Reference::None, _) => Vec::new(),
        (Reference::Fixed { pos_m, rot }, _) => errors_against_fixed(series, pos_m, rot),
        (Reference::Target { hand_eye: true, .. }, Some(r)) => {
            let c =
                hand_eye_errors(series, r, align).map_err(|e| EvalError::HandEye(e.to_string()))?;
            notes.push(format!(
                "{label}: hand-eye calibration on {} pairs: residual {:.3} mm / {:.3}° RMS; the calibration's own error is part of the trueness (seed 002 section 7.7)",
                c.errors.len(),
                c.solve.rms_m * 1e3,
                c.solve.rms_deg
            ));
            no_reference = c.skipped;
            c.errors
        }
        (_, Some(r)) => {
            let (e, skipped) = errors_against(series, r, align);
            no_reference = skipped;
            e
        }
        (_, None) => Vec::new(),
    };
    if !matches!(reference, Reference::None) && against.len() < 2 {
        return Err(EvalError::NoOverlap {
            target: series.name.clone(),
            skipped: no_reference,
        });
    }
    let evaluated = Evaluated {
        series: series.name.clone(),
        poses: series.len(),
        rejected: series.rejected,
        not_fresh: series.not_fresh,
        no_reference,
        about_mean: accuracy(&about, false).ok(),
        against_reference: accuracy(&against, true).ok(),
    };
    Ok((
        evaluated,
        ErrorSeries {
            label,
            against_reference: against,
            about_mean: about,
        },
    ))
}

/// Evaluates `target` of `capture` against `reference`: its published
/// poses and, where the capture has them, its unfiltered poses.
/// `test` is `static` (also the spread around the mean, seed 001 Table 1)
/// or `dynamic`.
pub fn evaluate(
    test: &'static str,
    capture: &Capture,
    target: &str,
    reference: &Reference,
    align: &AlignOptions,
) -> Result<(AccuracyReport, Vec<ErrorSeries>), EvalError> {
    let empty = Series::new(target);
    let filtered = capture.poses.get(target).unwrap_or(&empty);
    if filtered.len() < 2 {
        return Err(EvalError::NoPoses {
            target: target.to_owned(),
            poses: filtered.len(),
            rejected: filtered.rejected,
            not_fresh: filtered.not_fresh,
        });
    }
    let reference_series = match reference {
        Reference::Truth => Some(
            capture
                .truth_of(target)
                .filter(|s| !s.is_empty())
                .ok_or_else(|| EvalError::NoTruth {
                    target: target.to_owned(),
                    fed_by: capture
                        .sources
                        .get(target)
                        .cloned()
                        .unwrap_or_else(|| "unknown".into()),
                })?,
        ),
        Reference::Target { name, .. } => Some(
            capture
                .poses
                .get(name)
                .filter(|s| s.len() >= 2)
                .ok_or_else(|| EvalError::NoReference(name.clone()))?,
        ),
        _ => None,
    };
    let mut notes = Vec::new();
    let mut all = Vec::new();
    let (f, fe) = evaluate_series(
        test,
        filtered,
        reference,
        reference_series,
        align,
        &mut notes,
    )?;
    all.push(fe);
    let unfiltered = match capture.unfiltered.get(target).filter(|s| s.len() >= 2) {
        Some(u) => {
            let (e, es) = evaluate_series(test, u, reference, reference_series, align, &mut notes)?;
            all.insert(0, es);
            Some(e)
        }
        None => {
            notes.push(format!(
                "no unfiltered poses of {target} were seen (the target has no filter, or the fusion service does not publish its unfiltered poses): \"Original\" is empty and the published poses are reported as \"Filtered\""
            ));
            None
        }
    };
    Ok((
        AccuracyReport {
            test,
            target: target.to_owned(),
            origin: capture.origin.clone(),
            duration_s: capture.duration_s,
            reference: reference.describe(),
            filtered: Some(f),
            unfiltered,
            notes,
        },
        all,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::series::{Stamps, sensor_key};
    use rand::{SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, Normal};

    /// A capture of a target moving on a circle, measured with noise, with
    /// its ground truth; the unfiltered poses carry twice the noise.
    fn capture(sigma_m: f64, bias_m: Vector3<f64>) -> Capture {
        let mut rng = StdRng::seed_from_u64(5);
        let n = Normal::new(0.0, sigma_m).unwrap();
        let mut c = Capture {
            origin: "test".into(),
            duration_s: 10.0,
            ..Capture::default()
        };
        let mut poses = Series::new("hand");
        let mut raw = Series::new("hand (unfiltered)");
        let mut truth = Series::new("truth");
        for i in 0..2000u64 {
            let t = 1_000_000_000 + i * 5_000_000;
            let ts = t as f64 * 1e-9;
            let p = Vector3::new(0.1 * ts.cos(), 0.1 * ts.sin(), 0.5);
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, ts);
            let st = Stamps {
                t_sample: t,
                ..Stamps::default()
            };
            let w = [q.w, q.i, q.j, q.k];
            let mut noise = |k: f64| {
                Vector3::new(n.sample(&mut rng), n.sample(&mut rng), n.sample(&mut rng)) * k
            };
            truth.push(p.into(), w, st).unwrap();
            poses.push((p + bias_m + noise(1.0)).into(), w, st).unwrap();
            raw.push((p + bias_m + noise(2.0)).into(), w, st).unwrap();
        }
        c.poses.insert("hand".into(), poses);
        c.unfiltered.insert("hand".into(), raw);
        c.truth.insert(sensor_key("sim", 0), truth);
        c.sources.insert("hand".into(), sensor_key("sim", 0));
        c.finish();
        c
    }

    #[test]
    fn dynamic_against_the_truth_reports_bias_and_noise_of_both_streams() {
        let c = capture(0.001, Vector3::new(0.0, 0.0, 0.002));
        let (r, errors) = evaluate(
            "dynamic",
            &c,
            "hand",
            &Reference::Truth,
            &AlignOptions::default(),
        )
        .unwrap();
        let f = r.filtered.unwrap().against_reference.unwrap();
        let u = r.unfiltered.unwrap().against_reference.unwrap();
        assert!((f.position_m.trueness.unwrap() - 0.002).abs() < 1e-4);
        assert!(
            (f.position_m.sd[0] - 0.001).abs() < 1e-4,
            "{:?}",
            f.position_m.sd
        );
        assert!(
            (u.position_m.sd[1] - 0.002).abs() < 2e-4,
            "{:?}",
            u.position_m.sd
        );
        assert_eq!(errors.len(), 2);
        assert_eq!(errors[0].label, "unfiltered");
        assert!(r.notes.is_empty(), "{:?}", r.notes);
    }

    #[test]
    fn missing_truth_and_missing_poses_say_so() {
        let mut c = capture(0.001, Vector3::zeros());
        c.truth.clear();
        assert!(matches!(
            evaluate(
                "static",
                &c,
                "hand",
                &Reference::Truth,
                &AlignOptions::default()
            ),
            Err(EvalError::NoTruth { .. })
        ));
        assert!(matches!(
            evaluate(
                "static",
                &c,
                "head",
                &Reference::None,
                &AlignOptions::default()
            ),
            Err(EvalError::NoPoses { poses: 0, .. })
        ));
    }
}
