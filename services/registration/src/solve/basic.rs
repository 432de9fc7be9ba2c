//! Basic registration (seed 000, eq. 1–5): `M = K · C⁻¹`.
//!
//! `C` is the tracker's sample (`tracker_from_sensor`) taken while the
//! sensor is held at the known point with its axes aligned to the display;
//! `K` is that pose in display coordinates (`display_from_sensor`, see
//! [`KnownPoint`](super::KnownPoint)). Then `K = M · C` (eq. 3), so
//! `M = K · C⁻¹` (eq. 5) and every later sample registers as
//! `X_reg = M · X_unreg` (eq. 2).

use nalgebra::{Isometry3, Matrix4};

use super::util;
use crate::file::{TransformError, isometry_from_rows, rows_of};

/// Why a basic registration cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BasicError {
    /// `K` has NaN, infinite or non-unit values: fix the known-point settings.
    #[error("the known point K has NaN, infinite or non-unit values; check its settings")]
    KnownNotFinite,
    /// `C` has NaN, infinite or non-unit values: the tracker lost the
    /// sensor; capture again.
    #[error("the capture C has NaN, infinite or non-unit values; capture again")]
    CaptureNotFinite,
    /// `C`, given as a matrix, is not a rigid transform (singular, shear,
    /// scale or a reflection): check the tracker's output format and units.
    #[error("the capture C is not a rigid transform; check the tracker's output format")]
    CaptureNotRigid(#[source] TransformError),
}

/// `M = K · C⁻¹` (eq. 5): `display_from_tracker` from the known pose
/// `K = display_from_sensor` and the capture `C = tracker_from_sensor`.
pub fn basic_registration(
    known: &Isometry3<f64>,
    capture: &Isometry3<f64>,
) -> Result<Isometry3<f64>, BasicError> {
    if !util::isometry_ok(known) {
        return Err(BasicError::KnownNotFinite);
    }
    if !util::isometry_ok(capture) {
        return Err(BasicError::CaptureNotFinite);
    }
    Ok(known * capture.inverse())
}

/// A capture given as a 4×4 matrix (column vectors, as in the paper), checked
/// to be rigid: finite, last row `[0, 0, 0, 1]`, orthonormal rotation part
/// with determinant +1 (no shear, scale or mirror). Uses the same checks as
/// `registration.toml` ([`isometry_from_rows`]).
pub fn capture_from_matrix(capture: &Matrix4<f64>) -> Result<Isometry3<f64>, BasicError> {
    isometry_from_rows(&rows_of(capture)).map_err(|e| match e {
        TransformError::NotFinite => BasicError::CaptureNotFinite,
        other => BasicError::CaptureNotRigid(other),
    })
}

/// [`basic_registration`] for a capture given as a 4×4 matrix.
pub fn basic_registration_from_matrix(
    known: &Isometry3<f64>,
    capture: &Matrix4<f64>,
) -> Result<Isometry3<f64>, BasicError> {
    basic_registration(known, &capture_from_matrix(capture)?)
}

/// `X_reg = M · X_unreg` (eq. 2): a tracker sample in display coordinates.
pub fn register_sample(
    display_from_tracker: &Isometry3<f64>,
    tracker_from_sensor: &Isometry3<f64>,
) -> Isometry3<f64> {
    display_from_tracker * tracker_from_sensor
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::solve::KnownPoint;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use proptest::prelude::*;

    /// A pose from a translation and Euler angles.
    pub(crate) fn pose(t: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(t)),
            UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
        )
    }

    /// Largest element difference of two transforms' matrices.
    pub(crate) fn diff(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        (a.to_homogeneous() - b.to_homogeneous()).abs().max()
    }

    #[test]
    fn paper_example_numbers() {
        // Tracker source 0.5 m left of and 0.2 m below the screen centre,
        // turned 90° about display y; the user holds the sensor at the
        // paper's K. C is what the tracker reports then.
        let m_true = pose([-0.5, -0.2, 0.1], [0.0, std::f64::consts::FRAC_PI_2, 0.0]);
        let k = KnownPoint::paper_example().display_from_sensor().unwrap();
        let c = m_true.inverse() * k;
        let m = basic_registration(&k, &c).unwrap();
        assert!(diff(&m, &m_true) < 1e-12);
        // The captured sample itself registers to the known point.
        let x = register_sample(&m, &c);
        assert!((x.translation.vector - Vector3::new(0.0, 0.0, 0.3048 + 0.00635)).norm() < 1e-12);
    }

    proptest! {
        #[test]
        fn recovers_any_m_exactly(
            mt in prop::array::uniform3(-3.0f64..3.0),
            mr in prop::array::uniform3(-3.0f64..3.0),
            kt in prop::array::uniform3(-1.0f64..1.0),
            kr in prop::array::uniform3(-3.0f64..3.0),
            probe_t in prop::array::uniform3(-2.0f64..2.0),
            probe_r in prop::array::uniform3(-3.0f64..3.0),
        ) {
            let m_true = pose(mt, mr);
            let k = pose(kt, kr);
            let c = m_true.inverse() * k;
            let m = basic_registration(&k, &c).unwrap();
            prop_assert!(diff(&m, &m_true) < 1e-9);
            // Any other sample registers as the true M would register it.
            let probe = pose(probe_t, probe_r);
            prop_assert!(diff(&register_sample(&m, &probe), &(m_true * probe)) < 1e-9);
            // The matrix path gives the same answer.
            let m2 = basic_registration_from_matrix(&k, &c.to_homogeneous()).unwrap();
            prop_assert!(diff(&m2, &m_true) < 1e-9);
        }
    }

    #[test]
    fn impossible_captures_are_refused() {
        let k = KnownPoint::default().display_from_sensor().unwrap();
        let mut shear = Matrix4::identity();
        shear[(0, 1)] = 0.3;
        let mut mirror = Matrix4::identity();
        mirror[(0, 0)] = -1.0;
        let mut singular = Matrix4::zeros();
        singular[(3, 3)] = 1.0;
        let mut scaled = Matrix4::identity() * 2.0;
        scaled[(3, 3)] = 1.0;
        let mut projective = Matrix4::identity();
        projective[(3, 2)] = 1.0;
        for (m, want) in [
            (shear, "orthonormal"),
            (mirror, "reflection"),
            (singular, "singular"),
            (scaled, "scales"),
            (projective, "last row"),
        ] {
            let err = basic_registration_from_matrix(&k, &m).unwrap_err();
            let BasicError::CaptureNotRigid(source) = &err else {
                panic!("{want}: {err:?}");
            };
            assert!(source.to_string().contains(want), "{want}: {source}");
        }
        let mut nan = Matrix4::identity();
        nan[(2, 3)] = f64::NAN;
        assert_eq!(
            basic_registration_from_matrix(&k, &nan),
            Err(BasicError::CaptureNotFinite)
        );
        let mut c = Isometry3::identity();
        c.translation.x = f64::INFINITY;
        assert_eq!(
            basic_registration(&k, &c),
            Err(BasicError::CaptureNotFinite)
        );
        let mut bad_k = k;
        bad_k.translation.z = f64::NAN;
        assert_eq!(
            basic_registration(&bad_k, &Isometry3::identity()),
            Err(BasicError::KnownNotFinite)
        );
    }
}
