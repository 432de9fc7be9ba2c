//! The model of a simulated 6-DOF tracker: bodies moving along trajectories
//! in display coordinates, sensors mounted on them, a tracker frame offset
//! from the display, Gaussian noise, quantisation and faults.
//!
//! Everything here is a pure function of the options, the seed and time, so
//! the model is tested without a bus.

use std::path::Path;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal, StandardNormal};
use trackbus_support::lab::{SimOptions, SimSensor, Trajectory};

use trackbus_support::motion::{self, Script, ScriptError, euler_deg};

/// Why the model cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A CSV script cannot be used.
    #[error("sensor {sensor}: cannot use its CSV script")]
    Script {
        /// The sensor.
        sensor: usize,
        /// Why.
        #[source]
        source: ScriptError,
    },
}

/// One measurement of one sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    /// Exact pose of the body (`display_from_target`).
    pub truth: Isometry3<f64>,
    /// What the tracker reports: the sensor's pose in the tracker's frame,
    /// with noise and quantisation (`tracker_from_sensor`).
    pub measured: Isometry3<f64>,
    /// The same without noise or quantisation (what a simulated IMU
    /// senses, through its own sensor model).
    pub exact: Isometry3<f64>,
}

struct SensorModel {
    spec: SimSensor,
    target_from_sensor: Isometry3<f64>,
    script: Option<Script>,
    tremor_phase: [f64; 6],
    walk: Option<(f64, Vector3<f64>, Vector3<f64>)>,
}

/// A simulated tracker with all its sensors.
pub struct TrackerModel {
    sensors: Vec<SensorModel>,
    tracker_from_display: Isometry3<f64>,
    position_noise: Option<Normal<f64>>,
    orientation_noise_rad: f64,
    quantization_m: f64,
    rng: StdRng,
}

impl std::fmt::Debug for TrackerModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackerModel")
            .field("sensors", &self.sensors.len())
            .field("tracker_from_display", &self.tracker_from_display)
            .finish()
    }
}

impl TrackerModel {
    /// The model for `options`; CSV paths are resolved against `base_dir`.
    pub fn new(options: &SimOptions, base_dir: &Path, seed: u64) -> Result<Self, ModelError> {
        let rng = StdRng::seed_from_u64(seed);
        let mut sensors = Vec::with_capacity(options.sensors.len());
        for (i, spec) in options.sensors.iter().enumerate() {
            let script = match (&spec.trajectory, &spec.csv) {
                (Trajectory::Csv, Some(p)) => {
                    let path = if p.is_absolute() {
                        p.clone()
                    } else {
                        base_dir.join(p)
                    };
                    Some(
                        Script::load(&path)
                            .map_err(|source| ModelError::Script { sensor: i, source })?,
                    )
                }
                _ => None,
            };
            // From the seed alone, so another simulated device with the
            // same seed (a camera seeing this body) has the same tremor.
            let tremor_phase = motion::tremor_phases(seed, i);
            sensors.push(SensorModel {
                spec: spec.clone(),
                target_from_sensor: spec.mount.isometry().inverse(),
                script,
                tremor_phase,
                walk: None,
            });
        }
        let position_noise = (options.position_noise_m > 0.0)
            .then(|| Normal::new(0.0, options.position_noise_m).ok())
            .flatten();
        Ok(Self {
            sensors,
            tracker_from_display: options.tracker_from_display.isometry(),
            position_noise,
            orientation_noise_rad: options.orientation_noise_deg.to_radians(),
            quantization_m: options.quantization_m,
            rng,
        })
    }

    /// Number of sensors.
    pub fn sensor_count(&self) -> usize {
        self.sensors.len()
    }

    /// Truth and measurement of `sensor` at `t_s` seconds since the start.
    /// Calls for one sensor must come with non-decreasing `t_s` (the random
    /// walk integrates between them).
    pub fn measure(&mut self, sensor: usize, t_s: f64) -> Measured {
        let truth = self.truth(sensor, t_s);
        let s = &self.sensors[sensor];
        let display_from_sensor = truth * s.target_from_sensor;
        let exact = self.tracker_from_display * display_from_sensor;
        Measured {
            truth,
            measured: self.corrupt(exact),
            exact,
        }
    }

    fn corrupt(&mut self, exact: Isometry3<f64>) -> Isometry3<f64> {
        let mut t = exact.translation.vector;
        if let Some(n) = &self.position_noise {
            for v in t.iter_mut() {
                *v += n.sample(&mut self.rng);
            }
        }
        if self.quantization_m > 0.0 {
            t = t.map(|v| (v / self.quantization_m).round() * self.quantization_m);
        }
        let mut r = exact.rotation;
        if self.orientation_noise_rad > 0.0 {
            let axis = Vector3::new(
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
            );
            if let Some(axis) = Unit::try_new(axis, 1e-9) {
                let angle: f64 =
                    self.orientation_noise_rad * self.rng.sample::<f64, _>(StandardNormal);
                r = UnitQuaternion::from_axis_angle(&axis, angle) * r;
            }
        }
        Isometry3::from_parts(Translation3::from(t), r)
    }

    /// Exact pose of the body of `sensor` at `t_s` (display coordinates).
    pub fn truth(&mut self, sensor: usize, t_s: f64) -> Isometry3<f64> {
        let s = &mut self.sensors[sensor];
        let spec = &s.spec;
        if let Some(pose) = motion::path_pose(spec, t_s, s.script.as_ref(), &s.tremor_phase) {
            return pose;
        }
        // Random walk (the one trajectory that is not a function of time):
        // Ornstein–Uhlenbeck, mean-reverting to the centre with stationary
        // spread `radius_m`, correlation time `period_s`.
        let c = Vector3::from(spec.center_m);
        let base = euler_deg(spec.rotation_deg);
        let tau = spec.period_s;
        let sigma = spec.radius_m;
        let (t_prev, pos, ang) = s
            .walk
            .get_or_insert((t_s, Vector3::zeros(), Vector3::zeros()));
        let dt = (t_s - *t_prev).max(0.0);
        *t_prev = t_s;
        if dt > 0.0 {
            let decay = (-dt / tau).exp();
            let spread = sigma * (1.0 - decay * decay).sqrt();
            let ang_spread = 0.3 * (1.0 - decay * decay).sqrt();
            for k in 0..3 {
                let n: f64 = self.rng.sample(StandardNormal);
                pos[k] = pos[k] * decay + spread * n;
                let m: f64 = self.rng.sample(StandardNormal);
                ang[k] = ang[k] * decay + ang_spread * m;
            }
        }
        let r = UnitQuaternion::from_scaled_axis(*ang) * base;
        Isometry3::from_parts(Translation3::from(c + *pos), r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_support::lab::Offset;

    fn options(trajectory: Trajectory) -> SimOptions {
        SimOptions {
            sensors: vec![SimSensor {
                trajectory,
                ..SimSensor::default()
            }],
            ..SimOptions::default()
        }
    }

    #[test]
    fn noise_free_measurement_is_the_truth_seen_from_the_tracker_frame() {
        let mut o = options(Trajectory::FigureEight);
        o.tracker_from_display = Offset {
            translation_m: [0.3, -0.2, 1.0],
            rotation_deg: [10.0, 80.0, -30.0],
        };
        o.sensors[0].mount = Offset {
            translation_m: [0.0, 0.05, 0.0],
            rotation_deg: [90.0, 0.0, 0.0],
        };
        let mut m = TrackerModel::new(&o, Path::new("."), 1).unwrap();
        for i in 0..50 {
            let got = m.measure(0, i as f64 * 0.01);
            // Undo the tracker frame and the mount: back to the truth.
            let back = o.tracker_from_display.isometry().inverse()
                * got.measured
                * o.sensors[0].mount.isometry();
            assert!((back.translation.vector - got.truth.translation.vector).norm() < 1e-12);
            assert!(back.rotation.angle_to(&got.truth.rotation) < 1e-12);
        }
    }

    #[test]
    fn trajectories_move_as_described() {
        let mut m = TrackerModel::new(&options(Trajectory::Circle), Path::new("."), 1).unwrap();
        let spec = SimSensor::default();
        for k in 0..8 {
            let t = k as f64 * 0.37;
            let p = m.truth(0, t).translation.vector;
            let r = (p - Vector3::from(spec.center_m)).norm();
            assert!((r - spec.radius_m).abs() < 1e-12, "circle radius {r}");
        }
        let a = m.truth(0, 0.0);
        let b = m.truth(0, spec.period_s);
        assert!(
            (a.translation.vector - b.translation.vector).norm() < 1e-9,
            "periodic"
        );

        let mut s = TrackerModel::new(&options(Trajectory::Static), Path::new("."), 1).unwrap();
        assert_eq!(s.truth(0, 0.0), s.truth(0, 12.5));

        let mut f =
            TrackerModel::new(&options(Trajectory::FigureEight), Path::new("."), 1).unwrap();
        let far = (0..100)
            .map(|k| {
                (f.truth(0, k as f64 * 0.04).translation.vector - Vector3::from(spec.center_m))
                    .x
                    .abs()
            })
            .fold(0.0, f64::max);
        assert!(
            (far - spec.radius_m).abs() < 0.01,
            "figure-eight half-width {far}"
        );
    }

    #[test]
    fn random_walk_stays_bounded_and_moves() {
        let mut m = TrackerModel::new(&options(Trajectory::RandomWalk), Path::new("."), 7).unwrap();
        let c = Vector3::from(SimSensor::default().center_m);
        let mut max: f64 = 0.0;
        let mut sum_sq = 0.0;
        let n = 20_000;
        for k in 0..n {
            let d = (m.truth(0, k as f64 * 0.01).translation.vector - c).norm();
            max = max.max(d);
            sum_sq += d * d;
        }
        let rms = (sum_sq / n as f64).sqrt();
        // Three axes of spread 0.15 m: rms distance ~0.26 m.
        assert!(rms > 0.1 && rms < 0.45, "rms {rms}");
        assert!(max < 1.5, "max {max}");
    }

    #[test]
    fn hold_stays_near_the_point_with_tremor() {
        let mut o = options(Trajectory::Hold);
        o.sensors[0].hold_error_m = [0.002, 0.0, 0.0];
        let mut m = TrackerModel::new(&o, Path::new("."), 3).unwrap();
        let c = Vector3::from(o.sensors[0].center_m) + Vector3::new(0.002, 0.0, 0.0);
        let ds: Vec<f64> = (0..500)
            .map(|k| (m.truth(0, k as f64 * 0.002).translation.vector - c).norm())
            .collect();
        let max = ds.iter().cloned().fold(0.0, f64::max);
        assert!(max < 0.0015, "tremor max {max}");
        assert!(max > 0.0001, "no tremor at all");
    }

    #[test]
    fn hold_visits_each_point_in_turn_and_moves_in_between() {
        let mut o = options(Trajectory::Hold);
        o.sensors[0].tremor_m = 0.0;
        o.sensors[0].hold_points_m = vec![[0.0, 0.0, 0.3], [0.1, 0.0, 0.3], [0.0, 0.1, 0.3]];
        o.sensors[0].hold_s = 2.0;
        o.sensors[0].move_s = 0.5;
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        let mut m = TrackerModel::new(&o, Path::new("."), 3).unwrap();
        let at = |m: &mut TrackerModel, t: f64| m.truth(0, t).translation.vector;
        for (k, want) in [
            [0.0, 0.0, 0.3],
            [0.1, 0.0, 0.3],
            [0.0, 0.1, 0.3],
            [0.0, 0.0, 0.3],
        ]
        .iter()
        .enumerate()
        {
            // Still for the whole hold, at the point.
            for dt in [0.0, 1.0, 1.99] {
                let p = at(&mut m, k as f64 * 2.5 + dt);
                assert!(
                    (p - Vector3::from(*want)).norm() < 1e-12,
                    "hold {k} at +{dt}: {p}"
                );
            }
            // Away from both ends in the middle of the move.
            let mid = at(&mut m, k as f64 * 2.5 + 2.25);
            assert!(
                (mid - Vector3::from(*want)).norm() > 0.05,
                "move {k}: {mid}"
            );
        }
        // One point: away and back.
        let mut o = options(Trajectory::Hold);
        o.sensors[0].tremor_m = 0.0;
        o.sensors[0].hold_s = 1.0;
        let mut m = TrackerModel::new(&o, Path::new("."), 3).unwrap();
        let c = Vector3::from(o.sensors[0].center_m);
        assert!((at(&mut m, 0.5) - c).norm() < 1e-12);
        assert!((at(&mut m, 1.5) - c).norm() > 0.1);
        assert!((at(&mut m, 2.5) - c).norm() < 1e-12);
        assert!(m.truth(0, 1.5).rotation.angle() > 0.3);
        let mut bad = o.clone();
        bad.sensors[0].move_s = 0.0;
        assert!(!bad.problems().is_empty());
    }

    #[test]
    fn noise_has_the_configured_spread_and_quantisation_snaps() {
        let mut o = options(Trajectory::Static);
        o.position_noise_m = 0.001;
        let mut m = TrackerModel::new(&o, Path::new("."), 11).unwrap();
        let truth = m.truth(0, 0.0).translation.vector;
        let n = 20_000;
        let var: f64 = (0..n)
            .map(|_| {
                (m.measure(0, 0.0).measured.translation.vector - truth)
                    .x
                    .powi(2)
            })
            .sum::<f64>()
            / n as f64;
        assert!((var.sqrt() - 0.001).abs() < 0.00005, "sigma {}", var.sqrt());

        let mut o = options(Trajectory::Circle);
        o.quantization_m = 0.01;
        let mut m = TrackerModel::new(&o, Path::new("."), 11).unwrap();
        for k in 0..20 {
            let p = m.measure(0, k as f64 * 0.1).measured.translation.vector;
            for v in p.iter() {
                assert!(((v / 0.01) - (v / 0.01).round()).abs() < 1e-6, "{v}");
            }
        }
    }

    #[test]
    fn same_seed_same_samples() {
        let mut o = options(Trajectory::RandomWalk);
        o.position_noise_m = 0.001;
        let mut a = TrackerModel::new(&o, Path::new("."), 5).unwrap();
        let mut b = TrackerModel::new(&o, Path::new("."), 5).unwrap();
        for k in 0..100 {
            assert_eq!(a.measure(0, k as f64 * 0.01), b.measure(0, k as f64 * 0.01));
        }
    }
}
