//! Conversions between the shared-memory types and nalgebra, and the checks
//! every consumer applies to a sample before trusting it.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::pose::Pose;
use crate::raw::{Orientation, Pose6, Position3};

/// How far from 1 a quaternion's norm may be before the sample is refused.
/// Drivers that send single-precision quaternions are within 1e-6; 1e-3 allows
/// for devices that quantise their output.
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;

/// Why a measurement cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InvalidMeasurement {
    /// A value is NaN or infinite.
    #[error("non-finite value in {field}")]
    NotFinite {
        /// Which field.
        field: &'static str,
    },
    /// The quaternion's norm is too far from 1.
    #[error("quaternion norm {norm:.6} is not 1 (tolerance {UNIT_QUATERNION_TOLERANCE})")]
    NotUnit {
        /// The norm found.
        norm: f64,
    },
}

fn finite(values: &[f64], field: &'static str) -> Result<(), InvalidMeasurement> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(InvalidMeasurement::NotFinite { field })
    }
}

/// Checks a `[w, x, y, z]` quaternion and returns it renormalised.
pub fn unit_quaternion(wxyz: [f64; 4]) -> Result<UnitQuaternion<f64>, InvalidMeasurement> {
    finite(&wxyz, "orientation")?;
    let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
    let norm = q.norm();
    if (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
        return Err(InvalidMeasurement::NotUnit { norm });
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// `[w, x, y, z]` of a unit quaternion.
pub fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Checks a position and returns it as a vector.
pub fn position(pos_m: [f64; 3]) -> Result<Vector3<f64>, InvalidMeasurement> {
    finite(&pos_m, "position")?;
    Ok(Vector3::from(pos_m))
}

impl Pose6 {
    /// The pose as an isometry (tracker ← sensor), after validation.
    pub fn to_isometry(&self) -> Result<Isometry3<f64>, InvalidMeasurement> {
        let t = position(self.pos_m)?;
        let r = unit_quaternion(self.wxyz)?;
        Ok(Isometry3::from_parts(Translation3::from(t), r))
    }

    /// A pose from an isometry.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self {
            pos_m: iso.translation.vector.into(),
            wxyz: wxyz(&iso.rotation),
        }
    }
}

impl Position3 {
    /// The position, after validation.
    pub fn to_vector(&self) -> Result<Vector3<f64>, InvalidMeasurement> {
        position(self.pos_m)
    }
}

impl Orientation {
    /// The orientation, after validation.
    pub fn to_unit_quaternion(&self) -> Result<UnitQuaternion<f64>, InvalidMeasurement> {
        unit_quaternion(self.wxyz)
    }
}

impl Pose {
    /// The pose as an isometry (display ← target). Poses from the fusion
    /// service are always valid; a corrupt one reads as the identity.
    pub fn isometry(&self) -> Isometry3<f64> {
        let t = Vector3::from(self.pos_m);
        let q = Quaternion::new(self.wxyz[0], self.wxyz[1], self.wxyz[2], self.wxyz[3]);
        if !t.iter().all(|v| v.is_finite()) || !q.coords.iter().all(|v| v.is_finite()) {
            return Isometry3::identity();
        }
        Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_quaternion(q))
    }

    /// Sets position and orientation from an isometry.
    pub fn set_isometry(&mut self, iso: &Isometry3<f64>) {
        self.pos_m = iso.translation.vector.into();
        self.wxyz = wxyz(&iso.rotation);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Name;
    use proptest::prelude::*;

    fn arb_isometry() -> impl Strategy<Value = Isometry3<f64>> {
        (
            prop::array::uniform3(-10.0f64..10.0),
            prop::array::uniform3(-std::f64::consts::PI..std::f64::consts::PI),
        )
            .prop_map(|(t, r)| {
                Isometry3::from_parts(
                    Translation3::from(Vector3::from(t)),
                    UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
                )
            })
    }

    proptest! {
        #[test]
        fn pose6_round_trips(iso in arb_isometry()) {
            let back = Pose6::from_isometry(&iso).to_isometry().unwrap();
            prop_assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
            prop_assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
        }

        #[test]
        fn pose_round_trips(iso in arb_isometry()) {
            let mut p = Pose::empty(Name::new("t").unwrap());
            p.set_isometry(&iso);
            let back = p.isometry();
            prop_assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
            prop_assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
        }

        #[test]
        fn wxyz_order_is_hamilton_w_first(angle in -3.0f64..3.0) {
            // A rotation about +z by `angle` is (cos a/2, 0, 0, sin a/2).
            let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
            let v = wxyz(&q);
            prop_assert!((v[0] - (angle / 2.0).cos()).abs() < 1e-12);
            prop_assert!((v[3] - (angle / 2.0).sin()).abs() < 1e-12);
            // and it turns x into y for a quarter turn direction (right-handed)
            let r = q * Vector3::x();
            prop_assert!((r.y - angle.sin()).abs() < 1e-12);
        }
    }

    #[test]
    fn rejects_nan_and_non_unit() {
        assert_eq!(
            unit_quaternion([f64::NAN, 0.0, 0.0, 0.0]),
            Err(InvalidMeasurement::NotFinite {
                field: "orientation"
            })
        );
        assert!(matches!(
            unit_quaternion([2.0, 0.0, 0.0, 0.0]),
            Err(InvalidMeasurement::NotUnit { .. })
        ));
        assert_eq!(
            position([0.0, f64::INFINITY, 0.0]),
            Err(InvalidMeasurement::NotFinite { field: "position" })
        );
        let q = unit_quaternion([1.0005, 0.0, 0.0, 0.0]).unwrap();
        assert!((q.into_inner().norm() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn corrupt_pose_reads_as_identity() {
        let mut p = Pose::empty(Name::new("t").unwrap());
        p.pos_m[1] = f64::NAN;
        assert_eq!(p.isometry(), Isometry3::identity());
    }
}
