//! Small helpers shared by the solvers: validity checks, the nearest
//! rotation to a matrix, angles.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};

/// How far a quaternion's norm may be from 1 before a pose is refused.
pub(crate) const UNIT_TOLERANCE: f64 = 1e-6;

/// True when every number in the pose is finite and its rotation is a unit
/// quaternion (an `Isometry3` built with `new_unchecked` may hold anything).
pub(crate) fn isometry_ok(iso: &Isometry3<f64>) -> bool {
    let q = iso.rotation.quaternion().coords;
    iso.translation.vector.iter().all(|v| v.is_finite())
        && q.iter().all(|v| v.is_finite())
        && (q.norm() - 1.0).abs() <= UNIT_TOLERANCE
}

/// True when the rotation is finite and unit.
pub(crate) fn rotation_ok(q: &UnitQuaternion<f64>) -> bool {
    let c = q.quaternion().coords;
    c.iter().all(|v| v.is_finite()) && (c.norm() - 1.0).abs() <= UNIT_TOLERANCE
}

/// True when all three coordinates are finite.
pub(crate) fn point_ok(p: &Point3<f64>) -> bool {
    p.coords.iter().all(|v| v.is_finite())
}

/// True when all three components are finite.
pub(crate) fn vector_ok(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The rotation nearest (Frobenius) to `m`: `U·diag(1, 1, det(U·Vᵀ))·Vᵀ` from
/// the SVD `m = U·S·Vᵀ`. `None` if the SVD fails or `m` is not finite.
pub(crate) fn nearest_rotation(m: &Matrix3<f64>) -> Option<UnitQuaternion<f64>> {
    if m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let u = svd.u?;
    let v_t = svd.v_t?;
    let d = (u * v_t).determinant().signum();
    let fix = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = u * fix * v_t;
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(r),
    ))
}

/// Rotation angle of `q` in degrees, in `[0, 180]`.
pub(crate) fn angle_deg(q: &UnitQuaternion<f64>) -> f64 {
    q.angle().to_degrees()
}

/// Angle between two rotations in degrees, in `[0, 180]`.
pub(crate) fn angle_between_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).to_degrees()
}

/// Root mean square of the values; 0 for none.
pub(crate) fn rms(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt()
}

/// Largest value; 0 for none.
pub(crate) fn max(values: &[f64]) -> f64 {
    values.iter().copied().fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rotation_recovers_a_rotation_and_fixes_reflections() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let r = q.to_rotation_matrix().into_inner();
        let back = nearest_rotation(&(r * 2.5)).unwrap();
        assert!(back.angle_to(&q) < 1e-12);
        // A mirror image is projected onto a proper rotation.
        let mirrored = r * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let p = nearest_rotation(&mirrored).unwrap();
        assert!((p.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn non_unit_quaternions_are_refused() {
        let bad = Isometry3::from_parts(
            Vector3::zeros().into(),
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0)),
        );
        assert!(!isometry_ok(&bad));
        assert!(isometry_ok(&Isometry3::identity()));
    }
}
