//! SIMULATED MARG IMU: with `[devices.<id>.sim.imu]`, each sensor of the
//! simulated device is a gyroscope + accelerometer + magnetometer carried
//! by its body, published as raw `Marg` samples for the fusion service's
//! Madgwick filter.
//!
//! The tracker frame of such a device is the IMU's earth frame, NWU (x
//! north, y west, z up); `tracker_from_display` places it in the display
//! frame, so the registration of the device's system is its inverse. The
//! true orientation of the sensor is the exact (noise-free) measurement of
//! the tracker model; its body rate is the mean rate over the last sample
//! interval (`log(q_prev* ⊗ q) / Δt`, what an integrating MEMS gyro
//! reports); the sensor model (bias, noise, field with dip, dropouts) is
//! `trackbus_filters::generate::ImuModel`.

use nalgebra::UnitQuaternion;
use trackbus_filters::generate::{ImuModel, ImuModelConfig};
use trackbus_filters::quat::{self, Quat};
use trackbus_schema::Marg;
use trackbus_support::lab::sim::SimImu;

/// The sensor model of `[imu]` for sensor `sensor`, seeded from `seed`.
pub fn model_config(imu: &SimImu, seed: u64, sensor: usize) -> ImuModelConfig {
    ImuModelConfig {
        gyro_bias_rad_s: imu.gyro_bias_deg_s.map(f64::to_radians),
        gyro_bias_walk: 0.0,
        gyro_noise_rad_s: imu.gyro_noise_deg_s.to_radians(),
        accel_noise_m_s2: imu.accel_noise_m_s2,
        mag_noise_ut: imu.mag_noise_ut,
        field_ut: imu.field_ut,
        dip_deg: imu.dip_deg,
        mag_dropouts: imu.mag_dropouts_s.iter().map(|[a, b]| (*a, *b)).collect(),
        seed: seed ^ (sensor as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        ..ImuModelConfig::default()
    }
}

/// The simulated IMUs of one device, one per sensor.
#[derive(Debug)]
pub struct SimulatedImus {
    sensors: Vec<(ImuModel, Option<(f64, Quat)>)>,
}

impl SimulatedImus {
    /// One IMU per sensor.
    pub fn new(imu: &SimImu, seed: u64, sensors: usize) -> Self {
        Self {
            sensors: (0..sensors)
                .map(|i| (ImuModel::new(model_config(imu, seed, i)), None))
                .collect(),
        }
    }

    /// The reading of `sensor` at motion time `t_s` when its true
    /// orientation (sensor → earth) is `earth_from_sensor`.
    pub fn sample(
        &mut self,
        sensor: usize,
        t_s: f64,
        earth_from_sensor: &UnitQuaternion<f64>,
    ) -> Marg {
        let (model, prev) = &mut self.sensors[sensor];
        let q = [
            earth_from_sensor.w,
            earth_from_sensor.i,
            earth_from_sensor.j,
            earth_from_sensor.k,
        ];
        let omega = match prev {
            Some((t0, q0)) if t_s > *t0 => {
                let v = quat::log(&quat::mul(&quat::conj(q0), &q));
                let dt = t_s - *t0;
                [v[0] / dt, v[1] / dt, v[2] / dt]
            }
            _ => [0.0; 3],
        };
        *prev = Some((t_s, q));
        let r = model.reading(t_s, &q, &omega);
        let mut valid = Marg::GYRO | Marg::ACCEL;
        if r.mag_valid {
            valid |= Marg::MAG | Marg::MAG_CALIBRATED;
        }
        Marg {
            gyro_rad_s: r.reading.gyro,
            accel_m_s2: r.reading.accel,
            mag_ut: r.reading.mag,
            temperature_c: f64::NAN,
            valid,
            reserved: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_filters::madgwick::{ImuReading, Initial, Madgwick, MadgwickConfig};

    #[test]
    fn madgwick_on_the_simulated_imu_tracks_the_orientation() {
        let imu = SimImu::default();
        let mut s = SimulatedImus::new(&imu, 7, 1);
        let mut f = Madgwick::new(MadgwickConfig {
            initial: Initial::AccelMag,
            ..MadgwickConfig::default()
        })
        .unwrap();
        let mut worst: f64 = 0.0;
        for k in 0..4000 {
            let t = k as f64 * 0.005;
            let truth = UnitQuaternion::from_euler_angles(
                0.5 * (0.7 * t).sin(),
                0.3 * (0.5 * t).cos(),
                0.4 * t,
            );
            let m = s.sample(0, t, &truth);
            assert_eq!(m.valid & Marg::MAG, Marg::MAG);
            f.update_at(
                t,
                &ImuReading {
                    gyro: m.gyro_rad_s,
                    accel: m.accel_m_s2,
                    mag: m.mag_ut,
                },
            )
            .unwrap();
            let q = f.quaternion();
            let est =
                UnitQuaternion::new_normalize(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
            if t > 2.0 {
                worst = worst.max(est.angle_to(&truth).to_degrees());
            }
        }
        assert!(worst < 3.0, "worst {worst} deg");
    }

    #[test]
    fn dropouts_clear_the_mag_bit() {
        let imu = SimImu {
            mag_dropouts_s: vec![[1.0, 2.0]],
            ..SimImu::default()
        };
        let mut s = SimulatedImus::new(&imu, 7, 2);
        let q = UnitQuaternion::identity();
        assert_ne!(s.sample(1, 0.5, &q).valid & Marg::MAG, 0);
        let m = s.sample(1, 1.5, &q);
        assert_eq!(m.valid & Marg::MAG, 0);
        assert_eq!(m.mag_ut, [0.0; 3]);
        // +1 g up at rest.
        assert!((m.accel_m_s2[2] - 9.80665).abs() < 0.2);
    }
}
