//! A simulated Lighthouse base station: a model of the real device, used
//! by `source = "sim"` and by the timing-board emulator.
//!
//! The station sits at a known pose in the display frame; its rotor turns
//! at `rotor_rpm` (3600: a rotation every 16.7 ms) and sweeps the
//! horizontal and the vertical laser plane in turn, one per half rotation
//! (8.33 ms), each sweep starting with a sync pulse. Photodiodes on a rigid
//! body that follows a sim trajectory are hit when the plane crosses them:
//! the hit time is solved for the body's position at that very instant
//! (the body moves during a sweep). A photodiode is not hit when it is
//! outside the field of view, turned away from the station (beyond
//! `acceptance_deg` of its normal), covered (`occluded`), or occluded for
//! that sweep by chance (`occlusion`). Sync and hit times carry Gaussian
//! jitter; the pulse width is the time the 5 mm beam takes to cross the
//! photodiode at its distance.

use std::path::Path;

use nalgebra::{Isometry3, Point3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use trackbus_support::lab::lighthouse::{AngleModel, LighthouseSim, Photodiode};
use trackbus_support::lab::{SimSensor, Trajectory};
use trackbus_support::motion::{self, Script, ScriptError};

use crate::angles::{SweepConvention, angles_of};
use crate::wire::Frame;

/// Width of the laser beam where it crosses a photodiode, metres.
pub const BEAM_WIDTH_M: f64 = 0.005;

/// Why the model cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum StationError {
    /// The body's CSV script cannot be used.
    #[error("cannot use the body's CSV script")]
    Script(#[source] ScriptError),
    /// A trajectory that is not a function of time.
    #[error("trajectory = \"random-walk\" is not supported for a Lighthouse body")]
    RandomWalk,
}

/// One simulated hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimHit {
    /// Photodiode.
    pub sensor: u8,
    /// Centre of the pulse, motion time, seconds (with jitter).
    pub t_center_s: f64,
    /// Pulse width, seconds.
    pub width_s: f64,
}

/// One simulated sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSweep {
    /// Sweep index since the start (axis = index % 2).
    pub index: u64,
    /// 0 horizontal, 1 vertical.
    pub axis: u8,
    /// Sync pulse, motion time, seconds (with jitter).
    pub t_sync_s: f64,
    /// When the sweep is over (the END frame), motion time, seconds.
    pub t_end_s: f64,
    /// Hits, in time order.
    pub hits: Vec<SimHit>,
}

/// The simulated station and body.
pub struct StationModel {
    conv: SweepConvention,
    model: AngleModel,
    station_from_display: Isometry3<f64>,
    body: SimSensor,
    script: Option<Script>,
    tremor: [f64; 6],
    target_from_sensor: Isometry3<f64>,
    photodiodes: Vec<Photodiode>,
    jitter: Option<Normal<f64>>,
    occlusion: f64,
    occluded: Vec<u16>,
    half_fov: f64,
    cos_acceptance: f64,
    rng: StdRng,
}

impl std::fmt::Debug for StationModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StationModel")
            .field("photodiodes", &self.photodiodes.len())
            .field("station_from_display", &self.station_from_display)
            .finish()
    }
}

impl StationModel {
    /// The model of `sim` seeing `photodiodes` under `conv` and `model`;
    /// a CSV script path is resolved against `base_dir`.
    pub fn new(
        sim: &LighthouseSim,
        photodiodes: &[Photodiode],
        conv: SweepConvention,
        model: AngleModel,
        base_dir: &Path,
        seed: u64,
    ) -> Result<Self, StationError> {
        let script = match (&sim.body.trajectory, &sim.body.csv) {
            (Trajectory::RandomWalk, _) => return Err(StationError::RandomWalk),
            (Trajectory::Csv, Some(p)) => {
                let path = if p.is_absolute() {
                    p.clone()
                } else {
                    base_dir.join(p)
                };
                Some(Script::load(&path).map_err(StationError::Script)?)
            }
            _ => None,
        };
        Ok(Self {
            conv,
            model,
            station_from_display: sim.station_in_display.isometry().inverse(),
            body: sim.body.clone(),
            script,
            tremor: motion::tremor_phases(seed, 0),
            target_from_sensor: sim.body.mount.isometry().inverse(),
            photodiodes: photodiodes.to_vec(),
            jitter: (sim.jitter_ns > 0.0)
                .then(|| Normal::new(0.0, sim.jitter_ns * 1e-9).ok())
                .flatten(),
            occlusion: sim.occlusion,
            occluded: sim.occluded.clone(),
            half_fov: sim.half_fov_deg.to_radians(),
            cos_acceptance: sim.acceptance_deg.to_radians().cos(),
            rng: StdRng::seed_from_u64(seed),
        })
    }

    /// The sweep convention.
    pub fn convention(&self) -> &SweepConvention {
        &self.conv
    }

    /// Covers photodiode `sensor` (never hit from now on) or uncovers it.
    pub fn set_occluded(&mut self, sensor: u16, occluded: bool) {
        self.occluded.retain(|s| *s != sensor);
        if occluded {
            self.occluded.push(sensor);
        }
    }

    /// Exact pose of the body at motion time `t_s` (`display_from_target`):
    /// the ground truth.
    pub fn truth(&self, t_s: f64) -> Isometry3<f64> {
        motion::path_pose(&self.body, t_s, self.script.as_ref(), &self.tremor)
            .unwrap_or_else(Isometry3::identity)
    }

    /// Exact pose of the photodiode frame in the station frame at `t_s`
    /// (`station_from_sensor`): what a perfect solver reports.
    pub fn station_from_sensor(&self, t_s: f64) -> Isometry3<f64> {
        self.station_from_display * self.truth(t_s) * self.target_from_sensor
    }

    /// Where photodiode `i` is at `t_s`, station frame.
    fn point(&self, i: usize, t_s: f64) -> Vector3<f64> {
        (self.station_from_sensor(t_s)
            * Point3::from(Vector3::from(self.photodiodes[i].position_m)))
        .coords
    }

    /// Whether photodiode `i` can be hit at `t_s` (field of view, facing).
    fn visible(&self, i: usize, t_s: f64) -> bool {
        let pose = self.station_from_sensor(t_s);
        let q = (pose * Point3::from(Vector3::from(self.photodiodes[i].position_m))).coords;
        let Some((h, v)) = angles_of(self.model, &q) else {
            return false;
        };
        let elevation = match self.model {
            AngleModel::Planes => v,
            AngleModel::Spherical => std::f64::consts::FRAC_PI_2 - v,
        };
        if h.abs() > self.half_fov || elevation.abs() > self.half_fov {
            return false;
        }
        match self.photodiodes[i].normal {
            Some(n) => {
                let n = pose.rotation * Vector3::from(n).normalize();
                n.dot(&(-q.normalize())) >= self.cos_acceptance
            }
            None => true,
        }
    }

    /// Sweep number `index` (the first at motion time 0).
    pub fn sweep(&mut self, index: u64) -> SimSweep {
        let axis = (index % 2) as usize;
        let half = self.conv.sweep_s();
        let t_sync = index as f64 * half;
        let omega = std::f64::consts::TAU / self.conv.rotation_s;
        let mut hits = Vec::new();
        for i in 0..self.photodiodes.len() {
            if self.occluded.contains(&(i as u16)) {
                continue;
            }
            if self.occlusion > 0.0 && self.rng.random::<f64>() < self.occlusion {
                continue;
            }
            // The time the plane crosses the photodiode, for the
            // photodiode's position at that time (fixed point: the body
            // moves a few millimetres during a sweep).
            let mut t = t_sync + half / 2.0;
            let mut hit = None;
            for _ in 0..4 {
                let Some((h, v)) = angles_of(self.model, &self.point(i, t)) else {
                    break;
                };
                let dt = self.conv.time_of(axis, if axis == 0 { h } else { v });
                if !(0.0..half).contains(&dt) {
                    hit = None;
                    break;
                }
                t = t_sync + dt;
                hit = Some(t);
            }
            let Some(t) = hit else { continue };
            if !self.visible(i, t) {
                continue;
            }
            let r = self.point(i, t).norm();
            let jitter = self.jitter.map_or(0.0, |n| n.sample(&mut self.rng));
            hits.push(SimHit {
                sensor: i as u8,
                t_center_s: t + jitter,
                width_s: BEAM_WIDTH_M / (r * omega),
            });
        }
        hits.sort_by(|a, b| a.t_center_s.total_cmp(&b.t_center_s));
        let sync_jitter = self.jitter.map_or(0.0, |n| n.sample(&mut self.rng));
        SimSweep {
            index,
            axis: axis as u8,
            t_sync_s: t_sync + sync_jitter,
            t_end_s: t_sync + half * 0.98,
            hits,
        }
    }
}

/// Board counter value of motion time `t_s` (the board's counter starts at
/// 0 at motion time 0 and wraps).
pub fn ticks(t_s: f64, tick_hz: f64) -> u32 {
    ((t_s * tick_hz).round().max(0.0) as u64 & 0xFFFF_FFFF) as u32
}

/// The frames a timing board sends for `s` from `station`: SYNC, the hits
/// in time order, END.
pub fn frames(s: &SimSweep, station: u8, tick_hz: f64) -> Vec<Frame> {
    let sweep = (s.index & 0xFF) as u8;
    let mut out = Vec::with_capacity(s.hits.len() + 2);
    out.push(Frame::Sync {
        sweep,
        station,
        axis: s.axis,
        flags: 0,
        t_sync: ticks(s.t_sync_s, tick_hz),
    });
    for h in &s.hits {
        let width = (h.width_s * tick_hz)
            .round()
            .clamp(0.0, f64::from(u16::MAX));
        out.push(Frame::Hit {
            sweep,
            sensor: h.sensor,
            width: width as u16,
            t_rise: ticks(h.t_center_s - width / tick_hz / 2.0, tick_hz),
        });
    }
    out.push(Frame::End {
        sweep,
        station,
        axis: s.axis,
        hits: s.hits.len().min(255) as u8,
        t_end: ticks(s.t_end_s, tick_hz),
    });
    out
}
