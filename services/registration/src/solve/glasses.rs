//! Tracked glasses (seed 000, eq. 7–21): the mount offset `O` from the
//! sensor on the glasses to the mid-eye point, the head pose `H` and the eyes.
//!
//! With the glasses posed so that the mid-eye point is at the known point and
//! the lenses are parallel to the screen, a registered sample `D`
//! (`display_from_sensor`) is taken and decomposed as `D = T · R`. Then
//! (eq. 9) `O = R⁻¹ · (K · T⁻¹)`, `H = X_reg · O` and the eyes are
//! `H · (∓d/2, 0, 0, 1)` (eq. 7–8).
//!
//! Eq. 9 is derived (eq. 17–18) by commuting the translations `K` and `T`,
//! so it holds only when `K` is a pure translation; it then equals eq. 21,
//! `O = D⁻¹ · K`. For a `K` with a rotation (glasses posed at an angle),
//! [`mount_offset`] solves eq. 13 (`K = D · O`) directly: `O = D⁻¹ · K`.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};

use super::basic::{BasicError, basic_registration, register_sample};
use super::util;

/// Why a mount offset cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GlassesError {
    /// The sample `D` has NaN, infinite or non-unit values: the tracker
    /// lost the sensor; capture again.
    #[error("the glasses sample D has NaN, infinite or non-unit values; capture again")]
    SampleNotFinite,
    /// `K` has NaN, infinite or non-unit values: fix the known-point settings.
    #[error("the known point K has NaN, infinite or non-unit values; check its settings")]
    KnownNotFinite,
    /// The basic registration before it failed.
    #[error("the basic registration failed")]
    Basic(#[from] BasicError),
}

/// Why eye positions cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EyesError {
    /// The head pose has NaN, infinite or non-unit values.
    #[error("the head pose has NaN, infinite or non-unit values")]
    HeadNotFinite,
    /// The interocular distance is not a plausible distance between eyes:
    /// give it in metres (0.063 for 63 mm).
    #[error("interocular distance {interocular_m} m is not between 0 and 0.2 m")]
    Interocular {
        /// The value given, metres.
        interocular_m: f64,
    },
}

/// `D = T · R`: the translation and rotation of a pose, as the paper
/// decomposes the glasses sample.
pub fn decompose(pose: &Isometry3<f64>) -> (Translation3<f64>, UnitQuaternion<f64>) {
    (pose.translation, pose.rotation)
}

/// Eq. 9 as printed: `O = R⁻¹ · (K · T⁻¹)` with `D = T · R`, for a purely
/// translational `K` (`display_from_target` at the capture) and the
/// registered glasses sample `D` (`display_from_sensor`). Returns `O`, the
/// `sensor_from_target` offset.
pub fn mount_offset_eq9(
    display_from_sensor: &Isometry3<f64>,
    known: &Translation3<f64>,
) -> Result<Isometry3<f64>, GlassesError> {
    if !util::isometry_ok(display_from_sensor) {
        return Err(GlassesError::SampleNotFinite);
    }
    if !util::vector_ok(&known.vector) {
        return Err(GlassesError::KnownNotFinite);
    }
    let (t, r) = decompose(display_from_sensor);
    let r_inv = Isometry3::from_parts(Translation3::identity(), r.inverse());
    let k = Isometry3::from_parts(*known, UnitQuaternion::identity());
    let t_inv = Isometry3::from_parts(t.inverse(), UnitQuaternion::identity());
    Ok(r_inv * (k * t_inv))
}

/// The mount offset `O` (`sensor_from_target`) from the registered glasses
/// sample `D` and the known pose `K` of the mid-eye frame: eq. 9 when `K` is
/// a pure translation, otherwise the solution of eq. 13, `O = D⁻¹ · K`.
/// Either way `D · O = K`: at the capture the head pose is the known pose.
pub fn mount_offset(
    display_from_sensor: &Isometry3<f64>,
    known: &Isometry3<f64>,
) -> Result<Isometry3<f64>, GlassesError> {
    if !util::isometry_ok(known) {
        return Err(GlassesError::KnownNotFinite);
    }
    if known.rotation == UnitQuaternion::identity() {
        return mount_offset_eq9(display_from_sensor, &known.translation);
    }
    if !util::isometry_ok(display_from_sensor) {
        return Err(GlassesError::SampleNotFinite);
    }
    Ok(display_from_sensor.inverse() * known)
}

/// `H = X_reg · O` (eq. 9–10): the mid-eye pose in display coordinates from a
/// registered sample of the glasses' sensor and the mount offset.
pub fn head_pose(
    display_from_sensor: &Isometry3<f64>,
    sensor_from_target: &Isometry3<f64>,
) -> Isometry3<f64> {
    display_from_sensor * sensor_from_target
}

/// The two eye positions, display coordinates, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eyes {
    /// `H · (−d/2, 0, 0, 1)` (eq. 7).
    pub left_in_display_m: Point3<f64>,
    /// `H · (+d/2, 0, 0, 1)` (eq. 8).
    pub right_in_display_m: Point3<f64>,
}

/// Eye positions (eq. 7–8) from the head pose `H` (x axis from the left eye
/// to the right eye) and the interocular distance `d`, metres.
pub fn eyes(display_from_head: &Isometry3<f64>, interocular_m: f64) -> Result<Eyes, EyesError> {
    if !util::isometry_ok(display_from_head) {
        return Err(EyesError::HeadNotFinite);
    }
    if !(interocular_m > 0.0 && interocular_m < 0.2) {
        return Err(EyesError::Interocular { interocular_m });
    }
    let half = interocular_m / 2.0;
    Ok(Eyes {
        left_in_display_m: display_from_head * Point3::new(-half, 0.0, 0.0),
        right_in_display_m: display_from_head * Point3::new(half, 0.0, 0.0),
    })
}

/// A tracking system and its glasses, registered together.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SystemAndGlasses {
    /// `M = K_C · C⁻¹` (eq. 5).
    pub display_from_tracker: Isometry3<f64>,
    /// `O` (eq. 9), from the glasses' sensor to the mid-eye frame.
    pub sensor_from_target: Isometry3<f64>,
}

/// The paper's two steps in one: basic registration from `C` (the sensor
/// held at `known_sensor` with its axes aligned), then the glasses from the
/// unregistered sample `D_unreg` (mid-eye point at `known_eyes`), registered
/// with that `M` to give `D`.
///
/// This is also the "only one tracker" case: the same sensor is first held
/// at the known point for `C`, then mounted on the glasses (or left on them
/// and posed as in the paper's Figure 3) for `D_unreg`. With two sensors of
/// one tracking system (one free, one on the glasses) the math is the same,
/// with `C` from the free sensor.
pub fn register_system_and_glasses(
    known_sensor: &Isometry3<f64>,
    capture: &Isometry3<f64>,
    known_eyes: &Isometry3<f64>,
    glasses_capture: &Isometry3<f64>,
) -> Result<SystemAndGlasses, GlassesError> {
    let display_from_tracker = basic_registration(known_sensor, capture)?;
    if !util::isometry_ok(glasses_capture) {
        return Err(GlassesError::SampleNotFinite);
    }
    let d = register_sample(&display_from_tracker, glasses_capture);
    let sensor_from_target = mount_offset(&d, known_eyes)?;
    Ok(SystemAndGlasses {
        display_from_tracker,
        sensor_from_target,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::KnownPoint;
    use crate::solve::basic::tests::{diff, pose};
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn eq9_equals_eq21_for_translational_k(
            dt in prop::array::uniform3(-2.0f64..2.0),
            dr in prop::array::uniform3(-3.0f64..3.0),
            k in prop::array::uniform3(-1.0f64..1.0),
        ) {
            let d = pose(dt, dr);
            let k = Translation3::new(k[0], k[1], k[2]);
            let o9 = mount_offset_eq9(&d, &k).unwrap();
            // Eq. 21: H = X_reg · (D⁻¹ · K).
            let o21 = d.inverse() * Isometry3::from_parts(k, UnitQuaternion::identity());
            prop_assert!(diff(&o9, &o21) < 1e-9);
            // Eq. 13: at the capture the head is at K.
            prop_assert!((head_pose(&d, &o9).translation.vector - k.vector).norm() < 1e-9);
            prop_assert!(head_pose(&d, &o9).rotation.angle() < 1e-9);
        }

        #[test]
        fn recovers_m_o_and_eyes_from_noise_free_captures(
            mt in prop::array::uniform3(-3.0f64..3.0),
            mr in prop::array::uniform3(-3.0f64..3.0),
            ot in prop::array::uniform3(-0.1f64..0.1),
            or in prop::array::uniform3(-3.0f64..3.0),
            gt in prop::array::uniform3(-1.0f64..1.0),
            gr in prop::array::uniform3(-1.0f64..1.0),
            d_m in 0.05f64..0.075,
            edge_m in 0.0f64..0.02,
        ) {
            let m_true = pose(mt, mr);
            let o_true = pose(ot, or);
            let k_sensor = KnownPoint::default().with_edge_to_origin_m(edge_m)
                .display_from_sensor().unwrap();
            let k_eyes = KnownPoint::default().display_from_sensor().unwrap();
            // What the tracker reports: the sensor at K for C; for D the
            // mid-eye frame at K, so the sensor at K · O⁻¹.
            let c = m_true.inverse() * k_sensor;
            let d_unreg = m_true.inverse() * k_eyes * o_true.inverse();
            let got = register_system_and_glasses(&k_sensor, &c, &k_eyes, &d_unreg).unwrap();
            prop_assert!(diff(&got.display_from_tracker, &m_true) < 1e-9);
            prop_assert!(diff(&got.sensor_from_target, &o_true) < 1e-9);
            // Later the head is anywhere; the eyes follow it.
            let head_true = pose(gt, gr);
            let sample = m_true.inverse() * head_true * o_true.inverse();
            let h = head_pose(&register_sample(&got.display_from_tracker, &sample),
                &got.sensor_from_target);
            let e = eyes(&h, d_m).unwrap();
            let l = head_true * Point3::new(-d_m / 2.0, 0.0, 0.0);
            let r = head_true * Point3::new(d_m / 2.0, 0.0, 0.0);
            prop_assert!((e.left_in_display_m - l).norm() < 1e-9);
            prop_assert!((e.right_in_display_m - r).norm() < 1e-9);
            prop_assert!(((e.right_in_display_m - e.left_in_display_m).norm() - d_m).abs() < 1e-9);
        }

        #[test]
        fn rotated_k_needs_eq13_not_eq9(
            dt in prop::array::uniform3(0.5f64..2.0),
            dr in prop::array::uniform3(-3.0f64..3.0),
            kr in prop::array::uniform3(0.2f64..1.0),
        ) {
            let d = pose(dt, dr);
            let k = pose([0.0, 0.0, 0.3048], kr);
            let o = mount_offset(&d, &k).unwrap();
            prop_assert!(diff(&head_pose(&d, &o), &k) < 1e-9);
            // Eq. 9 taken literally with a rotating K gives H = T·K·T⁻¹ at
            // the capture, not K: the commutation of eq. 17–18 fails.
            let r_inv = Isometry3::from_parts(Translation3::identity(), d.rotation.inverse());
            let t_inv = Isometry3::from_parts(d.translation.inverse(), UnitQuaternion::identity());
            let o9 = r_inv * (k * t_inv);
            prop_assert!(diff(&head_pose(&d, &o9), &k) > 1e-3);
        }
    }

    #[test]
    fn eyes_in_the_paper_pose() {
        // Head at one foot in front of the centre, facing the screen: the
        // left eye is to the left (−x) of the right one.
        let h = KnownPoint::default().display_from_sensor().unwrap();
        let e = eyes(&h, 0.064).unwrap();
        assert!((e.left_in_display_m - Point3::new(-0.032, 0.0, 0.3048)).norm() < 1e-15);
        assert!((e.right_in_display_m - Point3::new(0.032, 0.0, 0.3048)).norm() < 1e-15);
    }

    #[test]
    fn mid_eye_mount_needs_no_offset() {
        // The paper's special case: the sensor at the mid-eye point with the
        // display's axes, so C and D are the same sample and O = I.
        let m_true = pose([0.3, -0.4, 1.0], [0.1, 2.0, -0.5]);
        let k = KnownPoint::default().display_from_sensor().unwrap();
        let c = m_true.inverse() * k;
        let got = register_system_and_glasses(&k, &c, &k, &c).unwrap();
        assert!(diff(&got.sensor_from_target, &Isometry3::identity()) < 1e-12);
    }

    #[test]
    fn impossible_inputs_are_refused() {
        let k = KnownPoint::default().display_from_sensor().unwrap();
        let mut nan = Isometry3::identity();
        nan.translation.y = f64::NAN;
        assert_eq!(mount_offset(&nan, &k), Err(GlassesError::SampleNotFinite));
        assert_eq!(
            mount_offset(&Isometry3::identity(), &nan),
            Err(GlassesError::KnownNotFinite)
        );
        assert_eq!(
            register_system_and_glasses(&k, &nan, &k, &Isometry3::identity()),
            Err(GlassesError::Basic(BasicError::CaptureNotFinite))
        );
        assert_eq!(
            register_system_and_glasses(&k, &Isometry3::identity(), &k, &nan),
            Err(GlassesError::SampleNotFinite)
        );
        assert_eq!(eyes(&nan, 0.063), Err(EyesError::HeadNotFinite));
        for bad in [0.0, -0.06, 63.0, f64::NAN] {
            assert!(matches!(eyes(&k, bad), Err(EyesError::Interocular { .. })));
        }
    }
}
