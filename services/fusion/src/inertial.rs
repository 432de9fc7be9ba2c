//! Orientation from a MARG IMU: the Madgwick filter of `trackbus_filters`
//! run on one target's MARG samples in `t_sample` order, with a short
//! history of its estimates so another source (an optical frame) can ask for
//! the orientation at its own sample time.

use std::collections::VecDeque;

use nalgebra::{Quaternion, UnitQuaternion};
use trackbus_filters::madgwick::{Counters, ImuReading, Initial, Madgwick, MadgwickConfig, Skip};
use trackbus_filters::quat;
use trackbus_schema::{Contributors, Marg};
use trackbus_support::lab::{InitialAlignment, MadgwickOptions};

/// Estimates kept for [`Inertial::orientation_at`].
const HISTORY: usize = 512;

/// Why a MARG sample gave no orientation.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InertialSkip {
    /// The sample has no gyroscope reading (`valid` lacks `GYRO`).
    #[error("the MARG sample carries no gyroscope reading")]
    NoGyro,
    /// The filter skipped it.
    #[error(transparent)]
    Filter(#[from] Skip),
}

/// One target's orientation filter.
#[derive(Debug, Clone)]
pub struct Inertial {
    filter: Madgwick,
    history: VecDeque<(u64, UnitQuaternion<f64>)>,
}

/// The filter settings of a target's `madgwick` table.
pub fn config_of(o: &MadgwickOptions) -> MadgwickConfig {
    MadgwickConfig {
        beta: o.beta,
        zeta: o.zeta,
        initial: match o.initial {
            InitialAlignment::Identity => Initial::Identity,
            InitialAlignment::AccelMag => Initial::AccelMag,
        },
        use_mag: o.use_mag,
        max_dt_s: o.max_gap_ms as f64 * 1e-3,
        ..MadgwickConfig::default()
    }
}

impl Inertial {
    /// A filter with a target's settings; `None` when they are refused (the
    /// lab check refuses them first).
    pub fn new(o: &MadgwickOptions) -> Option<Self> {
        Some(Self {
            filter: Madgwick::new(config_of(o)).ok()?,
            history: VecDeque::with_capacity(HISTORY),
        })
    }

    /// The next sample, taken at `t_sample` (ns): the new orientation
    /// (sensor → earth, NWU) and the contributor bits (inertial, and
    /// magnetic when the magnetometer was used).
    pub fn update(
        &mut self,
        t_sample: u64,
        m: &Marg,
    ) -> Result<(UnitQuaternion<f64>, u32), InertialSkip> {
        if m.valid & Marg::GYRO == 0 {
            return Err(InertialSkip::NoGyro);
        }
        // A part whose bit is clear is absent: zero for the filter.
        let part = |bit: u32, v: [f64; 3]| if m.valid & bit != 0 { v } else { [0.0; 3] };
        let r = ImuReading {
            gyro: m.gyro_rad_s,
            accel: part(Marg::ACCEL, m.accel_m_s2),
            mag: part(Marg::MAG, m.mag_ut),
        };
        let used = self.filter.update_at_nanos(t_sample, &r)?;
        let q = self.filter.quaternion();
        let rotation = UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]));
        if self.history.len() == HISTORY {
            self.history.pop_front();
        }
        self.history.push_back((t_sample, rotation));
        let mut bits = Contributors::INERTIAL;
        if used.magnetic() {
            bits |= Contributors::MAGNETIC;
        }
        Ok((rotation, bits))
    }

    /// The filter's counters.
    pub fn counters(&self) -> Counters {
        self.filter.counters()
    }

    /// The orientation at `t_nanos`, slerped between the two estimates
    /// around it; `None` outside the history.
    pub fn orientation_at(&self, t_nanos: u64) -> Option<UnitQuaternion<f64>> {
        let k = self.history.partition_point(|(t, _)| *t <= t_nanos);
        if k == 0 {
            return None;
        }
        let (ta, a) = self.history[k - 1];
        if ta == t_nanos {
            return Some(a);
        }
        let (tb, b) = *self.history.get(k)?;
        let f = (t_nanos - ta) as f64 / (tb - ta) as f64;
        let qa = [a.w, a.i, a.j, a.k];
        let qb = [b.w, b.i, b.j, b.k];
        let q = quat::slerp(&qa, &qb, f);
        Some(UnitQuaternion::new_normalize(Quaternion::new(
            q[0], q[1], q[2], q[3],
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn marg(gyro: [f64; 3], valid: u32) -> Marg {
        Marg {
            gyro_rad_s: gyro,
            accel_m_s2: [0.0, 0.0, 9.81],
            mag_ut: [20.0, 0.0, -40.0],
            temperature_c: f64::NAN,
            valid,
            reserved: 0,
        }
    }

    #[test]
    fn valid_bits_choose_the_update_and_the_contributors() {
        let mut f = Inertial::new(&MadgwickOptions::default()).unwrap();
        let all = Marg::GYRO | Marg::ACCEL | Marg::MAG;
        f.update(1_000_000_000, &marg([0.0; 3], all)).unwrap();
        let (_, bits) = f.update(1_010_000_000, &marg([0.0; 3], all)).unwrap();
        assert_eq!(bits, Contributors::INERTIAL | Contributors::MAGNETIC);
        let (_, bits) = f
            .update(1_020_000_000, &marg([0.0; 3], Marg::GYRO | Marg::ACCEL))
            .unwrap();
        assert_eq!(bits, Contributors::INERTIAL);
        assert_eq!(
            f.update(1_030_000_000, &marg([0.0; 3], Marg::ACCEL)),
            Err(InertialSkip::NoGyro)
        );
        assert!(matches!(
            f.update(1_020_000_000, &marg([0.0; 3], all)),
            Err(InertialSkip::Filter(Skip::NotLater(_)))
        ));
    }

    #[test]
    fn orientation_at_interpolates_between_estimates() {
        let mut f = Inertial::new(&MadgwickOptions {
            beta: 0.0,
            ..MadgwickOptions::default()
        })
        .unwrap();
        let m = marg([0.0, 0.0, 1.0], Marg::GYRO);
        for k in 0..11u64 {
            f.update(1_000_000_000 + k * 10_000_000, &m).unwrap();
        }
        // 1 rad/s about z from the first sample: at +45 ms, halfway between
        // the estimates at +40 and +50 ms, the yaw is 0.045.
        let q = f.orientation_at(1_045_000_000).unwrap();
        assert!((q.euler_angles().2 - 0.045).abs() < 1e-5, "{q:?}");
        assert!(f.orientation_at(999_000_000).is_none());
        assert!(f.orientation_at(2_000_000_000).is_none());
    }
}
