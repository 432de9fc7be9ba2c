//! The few quaternion operations the filters need, on plain `[w, x, y, z]`
//! arrays (Hamilton convention), in `f64`. Kept free of a linear-algebra
//! crate so the filter code reads like Madgwick's report.

/// A quaternion `[w, x, y, z]`.
pub type Quat = [f64; 4];

/// The identity rotation.
pub const IDENTITY: Quat = [1.0, 0.0, 0.0, 0.0];

/// Hamilton product `a ⊗ b`.
#[inline]
pub fn mul(a: &Quat, b: &Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Conjugate (the inverse of a unit quaternion).
#[inline]
pub fn conj(q: &Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

/// Euclidean norm.
#[inline]
pub fn norm(q: &Quat) -> f64 {
    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt()
}

/// Euclidean norm of a 3-vector.
#[inline]
pub fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// `q / |q|`; `None` when the norm is zero or not finite.
#[inline]
pub fn normalized(q: &Quat) -> Option<Quat> {
    let n = norm(q);
    (n > 0.0 && n.is_finite()).then(|| [q[0] / n, q[1] / n, q[2] / n, q[3] / n])
}

/// Rotates vector `v` by unit quaternion `q`: `q ⊗ (0, v) ⊗ q*`.
#[inline]
pub fn rotate(q: &Quat, v: &[f64; 3]) -> [f64; 3] {
    let r = mul(&mul(q, &[0.0, v[0], v[1], v[2]]), &conj(q));
    [r[1], r[2], r[3]]
}

/// The rotation vector (axis × angle, radians) of unit quaternion `q`,
/// taking the shorter way round (`q` and `−q` give the same result).
pub fn log(q: &Quat) -> [f64; 3] {
    let q = if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        *q
    };
    let s = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if s < 1e-12 {
        // sin(θ/2)/(θ/2) → 1: the vector part is θ/2 · axis.
        return [2.0 * q[1], 2.0 * q[2], 2.0 * q[3]];
    }
    let angle = 2.0 * s.atan2(q[0]);
    let k = angle / s;
    [k * q[1], k * q[2], k * q[3]]
}

/// The unit quaternion of rotation vector `v` (axis × angle, radians).
pub fn exp(v: &[f64; 3]) -> Quat {
    let angle = norm3(v);
    if angle < 1e-12 {
        let q = [1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]];
        return normalized(&q).unwrap_or(IDENTITY);
    }
    let (s, c) = (0.5 * angle).sin_cos();
    let k = s / angle;
    [c, k * v[0], k * v[1], k * v[2]]
}

/// Angle between two unit quaternions as rotations, radians (0..=π).
pub fn angle_between(a: &Quat, b: &Quat) -> f64 {
    norm3(&log(&mul(&conj(a), b)))
}

/// Spherical linear interpolation from `a` (f = 0) to `b` (f = 1), the
/// shorter way round.
pub fn slerp(a: &Quat, b: &Quat, f: f64) -> Quat {
    let d = log(&mul(&conj(a), b));
    mul(a, &exp(&[f * d[0], f * d[1], f * d[2]]))
}

/// Rotation matrix (row-major) of unit quaternion `q`: `R · v = rotate(q, v)`.
pub fn to_matrix(q: &Quat) -> [[f64; 3]; 3] {
    let [w, x, y, z] = *q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Unit quaternion of a rotation matrix (row-major, orthonormal), by
/// Shepperd's method (numerically safe for every rotation).
pub fn from_matrix(m: &[[f64; 3]; 3]) -> Quat {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    normalized(&q).unwrap_or(IDENTITY)
}

/// Unit quaternion from roll (about x), pitch (about y), yaw (about z),
/// radians, applied as `Rz(yaw) · Ry(pitch) · Rx(roll)` (fixed axes).
pub fn from_euler(roll: f64, pitch: f64, yaw: f64) -> Quat {
    let (sr, cr) = (0.5 * roll).sin_cos();
    let (sp, cp) = (0.5 * pitch).sin_cos();
    let (sy, cy) = (0.5 * yaw).sin_cos();
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

/// Roll, pitch, yaw (radians) of unit quaternion `q`, the inverse of
/// [`from_euler`] (pitch within ±π/2).
pub fn to_euler(q: &Quat) -> [f64; 3] {
    let [w, x, y, z] = *q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_and_rotation() {
        for v in [
            [0.1, -0.2, 0.3],
            [3.0, 0.0, 0.0],
            [1e-14, 0.0, 0.0],
            [0.0; 3],
        ] {
            let back = log(&exp(&v));
            for k in 0..3 {
                assert!((back[k] - v[k]).abs() < 1e-12, "{v:?} -> {back:?}");
            }
        }
        // A quarter turn about z takes x to y.
        let q = exp(&[0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let r = rotate(&q, &[1.0, 0.0, 0.0]);
        assert!((r[0]).abs() < 1e-15 && (r[1] - 1.0).abs() < 1e-15);
        let m = to_matrix(&q);
        assert!((m[1][0] - 1.0).abs() < 1e-15);
        let back = from_matrix(&m);
        assert!(angle_between(&back, &q) < 1e-12);
    }

    #[test]
    fn euler_round_trip_and_slerp_halfway() {
        let q = from_euler(0.3, -0.4, 2.0);
        let e = to_euler(&q);
        assert!((e[0] - 0.3).abs() < 1e-12 && (e[1] + 0.4).abs() < 1e-12);
        assert!((e[2] - 2.0).abs() < 1e-12);
        let a = IDENTITY;
        let b = exp(&[0.0, 1.0, 0.0]);
        let h = slerp(&a, &b, 0.5);
        assert!((angle_between(&a, &h) - 0.5).abs() < 1e-12);
        // −b is the same rotation: slerp still takes the short way.
        let nb = [-b[0], -b[1], -b[2], -b[3]];
        assert!((angle_between(&a, &slerp(&a, &nb, 0.5)) - 0.5).abs() < 1e-12);
        // The matrix agrees with the rotation for an arbitrary quaternion.
        let v = [0.3, -1.2, 0.7];
        let m = to_matrix(&q);
        let r = rotate(&q, &v);
        for i in 0..3 {
            let mv = m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2];
            assert!((mv - r[i]).abs() < 1e-12);
        }
    }
}
