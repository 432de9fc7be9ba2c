//! Sweep angles from timings (seed 002 eq. 5-6) and directions from angles
//! (eq. 14-16, or the two-plane model of a real base station).
//!
//! The station frame: x forward (out of the station's front), y to the
//! station's left, z up. Axis 0 is the horizontal sweep (the rotor turns
//! about z), axis 1 the vertical sweep.

use nalgebra::Vector3;
use trackbus_support::lab::lighthouse::{AngleModel, LighthouseOptions, SweepDirection};

/// Where each sweep starts and which way it runs, and how long a rotation
/// takes: everything eq. 5-6 needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepConvention {
    /// Angle of each axis's laser plane at its sync pulse, radians.
    pub start_rad: [f64; 2],
    /// +1 when the angle grows with time after the sync, −1 when it shrinks.
    pub sign: [f64; 2],
    /// `t_total` of eq. 5-6: one full rotation of the rotor, seconds.
    pub rotation_s: f64,
}

impl SweepConvention {
    /// The convention of eq. 5-6 as printed: the angle is 0 at the sync
    /// pulse and runs backwards, `(t_sync − t_hit) / t_total · 2π`.
    pub fn paper(rotation_s: f64) -> Self {
        Self {
            start_rad: [0.0; 2],
            sign: [-1.0; 2],
            rotation_s,
        }
    }

    /// The convention a lab's options describe.
    pub fn of(o: &LighthouseOptions) -> Self {
        let start = o.start_deg();
        let dir = o.direction();
        Self {
            start_rad: [start[0].to_radians(), start[1].to_radians()],
            sign: [dir[0].sign(), dir[1].sign()],
            rotation_s: 60.0 / o.rotor_rpm,
        }
    }

    /// One sweep: half a rotation, seconds (8.33 ms at 3600 rpm).
    pub fn sweep_s(&self) -> f64 {
        self.rotation_s / 2.0
    }

    /// Eq. 5 (axis 0) and 6 (axis 1): the angle of the laser plane when it
    /// crossed the photodiode, `dt_s = t_hit − t_sync` seconds after the sync:
    /// `start + sign · 2π · dt / t_total`.
    pub fn angle(&self, axis: usize, dt_s: f64) -> f64 {
        let a = axis.min(1);
        self.start_rad[a] + self.sign[a] * std::f64::consts::TAU * dt_s / self.rotation_s
    }

    /// The inverse of [`SweepConvention::angle`]: when, after the sync, the
    /// plane of `axis` is at `angle`.
    pub fn time_of(&self, axis: usize, angle: f64) -> f64 {
        let a = axis.min(1);
        (angle - self.start_rad[a]) * self.sign[a] * self.rotation_s / std::f64::consts::TAU
    }
}

/// Unit direction from the station to a photodiode seen at sweep angles
/// `h` (axis 0) and `v` (axis 1), or `None` when the angles name no
/// direction in front of the station.
pub fn direction(model: AngleModel, h: f64, v: f64) -> Option<Vector3<f64>> {
    if !(h.is_finite() && v.is_finite()) {
        return None;
    }
    let d = match model {
        AngleModel::Planes => {
            let half = std::f64::consts::FRAC_PI_2 - 1e-9;
            if h.abs() >= half || v.abs() >= half {
                return None;
            }
            Vector3::new(1.0, h.tan(), v.tan()).normalize()
        }
        // Eq. 14-16 with r = 1.
        AngleModel::Spherical => Vector3::new(v.sin() * h.cos(), v.sin() * h.sin(), v.cos()),
    };
    Some(d)
}

/// The sweep angles `(h, v)` at which the station sees the point `p`
/// (station frame), or `None` for a point it cannot see (behind it, or at
/// its centre).
pub fn angles_of(model: AngleModel, p: &Vector3<f64>) -> Option<(f64, f64)> {
    let r = p.norm();
    if !(r.is_finite() && r > 1e-12) {
        return None;
    }
    match model {
        AngleModel::Planes => {
            if p.x <= 0.0 {
                return None;
            }
            Some((p.y.atan2(p.x), p.z.atan2(p.x)))
        }
        AngleModel::Spherical => Some((p.y.atan2(p.x), (p.z / r).clamp(-1.0, 1.0).acos())),
    }
}

/// Eq. 17-19: the cosine of the angle between the directions to two
/// photodiodes from their spherical angles `(φ, θ)`.
pub fn cos_between_spherical(a: (f64, f64), b: (f64, f64)) -> f64 {
    let (p1, t1) = a;
    let (p2, t2) = b;
    t1.sin() * p1.cos() * t2.sin() * p2.cos()
        + t1.sin() * p1.sin() * t2.sin() * p2.sin()
        + t1.cos() * t2.cos()
}

/// Name of a direction for the docs and logs.
pub fn direction_name(d: SweepDirection) -> &'static str {
    match d {
        SweepDirection::Increasing => "increasing",
        SweepDirection::Decreasing => "decreasing",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 1.0 / 60.0;

    #[test]
    fn eq_5_as_printed() {
        let c = SweepConvention::paper(T);
        // A hit a quarter rotation after the sync is at −90°.
        let a = c.angle(0, T / 4.0);
        assert!((a + std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{a}");
        // Directly from eq. 5: (t_sync − t_hit) / t_total · 2π.
        let (t_sync, t_hit) = (10.0, 10.0 + 0.003);
        let eq5 = (t_sync - t_hit) / T * std::f64::consts::TAU;
        assert!((c.angle(0, t_hit - t_sync) - eq5).abs() < 1e-12);
    }

    #[test]
    fn generated_timings_give_their_angles_back() {
        // For every start angle and direction, a timing generated from an
        // angle gives that angle back, for both axes.
        for start in [-90.0f64, -86.4, 0.0, 90.0] {
            for sign in [1.0, -1.0] {
                let c = SweepConvention {
                    start_rad: [start.to_radians(), (start / 2.0).to_radians()],
                    sign: [sign, -sign],
                    rotation_s: T,
                };
                for axis in 0..2 {
                    for k in 0..50 {
                        let want = c.start_rad[axis]
                            + c.sign[axis] * (k as f64 / 50.0) * std::f64::consts::PI;
                        let dt = c.time_of(axis, want);
                        assert!((0.0..=c.sweep_s() + 1e-12).contains(&dt), "{dt}");
                        assert!((c.angle(axis, dt) - want).abs() < 1e-12);
                    }
                }
            }
        }
        // 3600 rpm: a sweep takes 8.33 ms, a rotation 16.67 ms.
        let c = SweepConvention::paper(60.0 / 3600.0);
        assert!((c.sweep_s() - 0.008_333_333).abs() < 1e-9);
    }

    #[test]
    fn directions_and_angles_are_inverse() {
        for model in [AngleModel::Planes, AngleModel::Spherical] {
            for p in [
                Vector3::new(2.0, 0.3, -0.4),
                Vector3::new(1.0, -0.7, 0.2),
                Vector3::new(0.5, 0.0, 0.0),
            ] {
                let (h, v) = angles_of(model, &p).unwrap();
                let d = direction(model, h, v).unwrap();
                assert!((d - p.normalize()).norm() < 1e-12, "{model:?} {p}");
            }
        }
        assert!(angles_of(AngleModel::Planes, &Vector3::new(-1.0, 0.0, 0.0)).is_none());
        assert!(direction(AngleModel::Planes, 2.0, 0.0).is_none());
    }

    #[test]
    fn eq_17_is_the_dot_product_of_eq_14_16() {
        for (a, b) in [((0.3, 1.2), (-0.4, 1.7)), ((1.0, 0.2), (2.0, 2.9))] {
            let da = direction(AngleModel::Spherical, a.0, a.1).unwrap();
            let db = direction(AngleModel::Spherical, b.0, b.1).unwrap();
            assert!((cos_between_spherical(a, b) - da.dot(&db)).abs() < 1e-12);
        }
    }
}
