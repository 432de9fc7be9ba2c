//! Motion of simulated bodies, shared by every simulated device so that two
//! processes (a simulated tracker or IMU and a simulated camera) can move
//! the same body the same way at the same instant.
//!
//! - [`script`]: poses scripted in a CSV file, interpolated and repeated;
//! - [`path_pose`]: the pose of a [`SimSensor`]'s body on its trajectory at
//!   a motion time, a pure function of the spec and the time (every
//!   trajectory but `random-walk`, which integrates noise);
//! - [`TimeBase`]: where motion time 0 is. With `time_base = "monotonic"`
//!   the motion time is a function of `CLOCK_MONOTONIC` alone
//!   (`now_nanos() · 1e-9 − epoch_s`), so every process of the machine that
//!   uses the same spec, epoch and seed computes the same pose for the same
//!   stamp.

pub mod script;

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::lab::{SimSensor, Trajectory};
pub use script::{Script, ScriptError};

/// Where motion time 0 is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeBase {
    /// When the process started streaming: each process has its own motion.
    #[default]
    Start,
    /// `CLOCK_MONOTONIC` minus `epoch_s`: every process on the machine
    /// agrees, so a simulated camera and a simulated IMU see one motion.
    Monotonic,
}

impl TimeBase {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Start => "start",
            Self::Monotonic => "monotonic",
        }
    }

    /// Motion time, seconds, of the stamp `t_nanos` (`CLOCK_MONOTONIC`) for
    /// a process that started at `start_nanos`.
    pub fn motion_time_s(self, t_nanos: u64, start_nanos: u64, epoch_s: f64) -> f64 {
        match self {
            Self::Start => t_nanos.saturating_sub(start_nanos) as f64 * 1e-9,
            Self::Monotonic => t_nanos as f64 * 1e-9 - epoch_s,
        }
    }
}

/// Phases of the six tremor components of `trajectory = "hold"`, derived
/// from a seed alone (a process that knows the seed knows the tremor).
pub fn tremor_phases(seed: u64, sensor: usize) -> [f64; 6] {
    // SplitMix64: a fixed, documented sequence of well-mixed numbers.
    let mut x = seed ^ (sensor as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    std::array::from_fn(|_| {
        x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * TAU
    })
}

/// Exact pose of the body of `spec` (display coordinates) at motion time
/// `t_s`; `script` is the loaded CSV of `trajectory = "csv"`. `None` for
/// `trajectory = "random-walk"`, which is not a function of time.
pub fn path_pose(
    spec: &SimSensor,
    t_s: f64,
    script: Option<&Script>,
    tremor_phase: &[f64; 6],
) -> Option<Isometry3<f64>> {
    let c = Vector3::from(spec.center_m);
    let base = euler_deg(spec.rotation_deg);
    let w = TAU / spec.period_s;
    let phase = spec.phase_deg.to_radians();
    let a = w * t_s + phase;
    Some(match spec.trajectory {
        Trajectory::Static => Isometry3::from_parts(Translation3::from(c), base),
        Trajectory::Circle => {
            let p = c + spec.radius_m * Vector3::new(a.cos(), a.sin(), 0.0);
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a) * base;
            Isometry3::from_parts(Translation3::from(p), r)
        }
        Trajectory::FigureEight => {
            let p = c + spec.radius_m * Vector3::new(a.sin(), 0.5 * (2.0 * a).sin(), 0.0);
            let r = UnitQuaternion::from_euler_angles(
                0.2 * (2.0 * a).sin(),
                0.35 * a.sin(),
                0.1 * a.cos(),
            ) * base;
            Isometry3::from_parts(Translation3::from(p), r)
        }
        Trajectory::RandomWalk => return None,
        Trajectory::Csv => match script {
            Some(script) => script.at(t_s),
            None => Isometry3::from_parts(Translation3::from(c), base),
        },
        Trajectory::Hold => {
            // Physiological tremor: 8–12 Hz, a few tenths of a millimetre,
            // on top of a constant placement error.
            let tremor = |k: usize, f: f64| (TAU * f * t_s + tremor_phase[k]).sin();
            let amp = spec.tremor_m / 3f64.sqrt();
            let jitter = Vector3::new(
                amp * (tremor(0, 8.3) + 0.5 * tremor(3, 11.7)),
                amp * (tremor(1, 9.6) + 0.5 * tremor(4, 10.2)),
                amp * (tremor(2, 10.9) + 0.5 * tremor(5, 8.8)),
            );
            let (held, turn) = hold_place(spec, t_s);
            let p = held + Vector3::from(spec.hold_error_m) + jitter;
            let ang_amp = (0.1f64).to_radians() * spec.tremor_m / 0.0005;
            let wobble = UnitQuaternion::from_euler_angles(
                ang_amp * tremor(3, 9.1),
                ang_amp * tremor(4, 10.4),
                ang_amp * tremor(5, 11.3),
            );
            let r = wobble * turn * euler_deg(spec.hold_error_deg) * base;
            Isometry3::from_parts(Translation3::from(p), r)
        }
    })
}

/// Where a person doing `trajectory = "hold"` has the body at `t_s`, and
/// how it is turned on the way: holds of `hold_s` at each point in turn,
/// moves of `move_s` between them (lifted towards the viewer and turned a
/// little on the way; with one point, away and back).
fn hold_place(spec: &SimSensor, t_s: f64) -> (Vector3<f64>, UnitQuaternion<f64>) {
    let points = spec.hold_points();
    let first = Vector3::from(points[0]);
    if spec.hold_s <= 0.0 || spec.move_s <= 0.0 {
        return (first, UnitQuaternion::identity());
    }
    let cycle = spec.hold_s + spec.move_s;
    let k = (t_s.max(0.0) / cycle).floor();
    let u = t_s.max(0.0) - k * cycle;
    let n = points.len();
    let i = (k as usize) % n;
    let from = Vector3::from(points[i]);
    let to = Vector3::from(points[(i + 1) % n]);
    if u < spec.hold_s {
        return (from, UnitQuaternion::identity());
    }
    let s = ((u - spec.hold_s) / spec.move_s).clamp(0.0, 1.0);
    let ease = s * s * (3.0 - 2.0 * s);
    let bump = (std::f64::consts::PI * s).sin();
    let away = if n == 1 {
        Vector3::new(0.10, 0.05, 0.15)
    } else {
        Vector3::new(0.0, 0.03, 0.10)
    };
    let p = from + (to - from) * ease + away * bump;
    let turn = UnitQuaternion::from_euler_angles(0.3 * bump, -0.4 * bump, 0.2 * bump);
    (p, turn)
}

/// `[rx, ry, rz]` degrees applied as Rz·Ry·Rx, as in lab offsets.
pub fn euler_deg(d: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(d[0].to_radians(), d[1].to_radians(), d[2].to_radians())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_time_base_is_the_same_for_every_process() {
        let t = 5_000_000_000_123u64;
        // Two processes started at different times agree on monotonic
        // motion time, and not on start-relative time.
        let a = TimeBase::Monotonic.motion_time_s(t, 1_000, 4000.0);
        let b = TimeBase::Monotonic.motion_time_s(t, 9_000_000, 4000.0);
        assert_eq!(a, b);
        assert!((a - 1000.000000123).abs() < 1e-6, "{a}");
        let s1 = TimeBase::Start.motion_time_s(t, t - 2_000_000_000, 0.0);
        let s2 = TimeBase::Start.motion_time_s(t, t - 3_000_000_000, 0.0);
        assert!((s1 - 2.0).abs() < 1e-9 && (s2 - 3.0).abs() < 1e-9);
        assert_eq!(TimeBase::Start.motion_time_s(5, 10, 0.0), 0.0);
    }

    #[test]
    fn tremor_phases_depend_on_the_seed_only() {
        assert_eq!(tremor_phases(7, 0), tremor_phases(7, 0));
        assert_ne!(tremor_phases(7, 0), tremor_phases(8, 0));
        assert_ne!(tremor_phases(7, 0), tremor_phases(7, 1));
        for p in tremor_phases(123, 2) {
            assert!((0.0..TAU).contains(&p), "{p}");
        }
    }

    #[test]
    fn path_pose_is_a_function_of_time() {
        let spec = SimSensor::default();
        let ph = tremor_phases(1, 0);
        let a = path_pose(&spec, 1.25, None, &ph).unwrap();
        let b = path_pose(&spec, 1.25, None, &ph).unwrap();
        assert_eq!(a, b);
        let c = path_pose(&spec, 1.25 + spec.period_s, None, &ph).unwrap();
        assert!((a.translation.vector - c.translation.vector).norm() < 1e-9);
        let walk = SimSensor {
            trajectory: Trajectory::RandomWalk,
            ..SimSensor::default()
        };
        assert!(path_pose(&walk, 0.0, None, &ph).is_none());
    }
}
