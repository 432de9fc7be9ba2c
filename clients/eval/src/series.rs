//! The in-memory data every evaluation works on: time series of poses with
//! their stamps, collected live ([`crate::live`]) or read from a recording.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;
use trackbus_schema::{PoseHeader, UNIT_QUATERNION_TOLERANCE};

/// Largest distance from the origin a pose may have and still be counted,
/// metres: no lab is a kilometre wide (anything farther is a corrupt sample).
pub const WORKSPACE_M: f64 = 1000.0;

/// The stamps of one sample, nanoseconds of `CLOCK_MONOTONIC`; 0 = unknown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Stamps {
    /// Physical measurement time of the (newest) source sample.
    pub t_sample: u64,
    /// Its bytes arrived at the driver.
    pub t_read: u64,
    /// The driver published it.
    pub t_publish: u64,
    /// The fusion service took it off the bus.
    pub t_fusion_in: u64,
    /// The fusion service published the pose.
    pub t_fusion_out: u64,
    /// The evaluating reader (or the recorder) read it.
    pub t_client: u64,
    /// Estimated wire transit of the source sample.
    pub transit: u64,
}

impl Stamps {
    /// The stamps of a pose as a reader got it at `t_client`.
    pub fn of_pose(h: &PoseHeader, t_client: u64) -> Self {
        Self {
            t_sample: h.t_sample_nanos,
            t_read: h.t_read_nanos,
            t_publish: h.t_publish_nanos,
            t_fusion_in: h.t_fusion_in_nanos,
            t_fusion_out: h.t_fusion_out_nanos,
            t_client,
            transit: h.transit_nanos,
        }
    }
}

/// One pose of a series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// When the pose was true: the physical measurement time (`t_sample`).
    pub t_nanos: u64,
    /// Position, metres.
    pub pos_m: Vector3<f64>,
    /// Orientation.
    pub rot: UnitQuaternion<f64>,
    /// Every stamp known.
    pub stamps: Stamps,
}

impl PoseSample {
    /// The pose as an isometry.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.pos_m), self.rot)
    }
}

/// Why a sample was not added to a series.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejected {
    /// A number is NaN or infinite.
    #[error("a number is not finite")]
    NotFinite,
    /// The quaternion is not of unit length.
    #[error("the orientation is not a unit quaternion")]
    NotUnit,
    /// The position is farther than [`WORKSPACE_M`] from the origin.
    #[error("the position is outside the workspace")]
    Outside,
    /// The sample has no time stamp.
    #[error("the sample has no time stamp")]
    NoTime,
}

/// Checks a position and a `[w, x, y, z]` quaternion from untrusted input.
pub fn checked_pose(
    pos_m: [f64; 3],
    wxyz: [f64; 4],
) -> Result<(Vector3<f64>, UnitQuaternion<f64>), Rejected> {
    if !pos_m.iter().chain(&wxyz).all(|v| v.is_finite()) {
        return Err(Rejected::NotFinite);
    }
    let p = Vector3::from(pos_m);
    if p.norm() > WORKSPACE_M {
        return Err(Rejected::Outside);
    }
    let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
    if (q.norm() - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
        return Err(Rejected::NotUnit);
    }
    Ok((p, UnitQuaternion::from_quaternion(q)))
}

/// A time series of poses of one target (or one reference), in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// What it is: a target name, `truth of <device> sensor <n>`, ...
    pub name: String,
    /// The poses, sorted by `t_nanos` once [`Series::finish`] ran.
    pub samples: Vec<PoseSample>,
    /// Samples refused as invalid (non-finite, not unit, absurd, no stamp).
    pub rejected: usize,
    /// Samples skipped because their state was not fresh (predicted, stale,
    /// lost).
    pub not_fresh: usize,
}

impl Series {
    /// An empty series.
    pub fn new(name: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            ..Self::default()
        }
    }

    /// Adds a pose from untrusted input; an invalid one is counted in
    /// [`Series::rejected`] and left out.
    pub fn push(
        &mut self,
        pos_m: [f64; 3],
        wxyz: [f64; 4],
        stamps: Stamps,
    ) -> Result<(), Rejected> {
        let r = if stamps.t_sample == 0 {
            Err(Rejected::NoTime)
        } else {
            checked_pose(pos_m, wxyz)
        };
        match r {
            Ok((pos_m, rot)) => {
                self.samples.push(PoseSample {
                    t_nanos: stamps.t_sample,
                    pos_m,
                    rot,
                    stamps,
                });
                Ok(())
            }
            Err(e) => {
                self.rejected += 1;
                Err(e)
            }
        }
    }

    /// Sorts by time and drops exact duplicates (the same stamp twice: a
    /// pose seen again after a reconnect).
    pub fn finish(&mut self) {
        self.samples.sort_by_key(|s| s.t_nanos);
        self.samples.dedup_by_key(|s| s.t_nanos);
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True when there is no pose.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Time from the first to the last pose, seconds.
    pub fn span_s(&self) -> f64 {
        match (self.samples.first(), self.samples.last()) {
            (Some(a), Some(b)) => (b.t_nanos - a.t_nanos) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// The measurement times, nanoseconds.
    pub fn times(&self) -> Vec<u64> {
        self.samples.iter().map(|s| s.t_nanos).collect()
    }

    /// The positions, metres.
    pub fn positions(&self) -> Vec<[f64; 3]> {
        self.samples.iter().map(|s| s.pos_m.into()).collect()
    }
}

/// Everything collected over one measurement window, from the live bus or a
/// recording: what every `trackbus eval` subcommand computes its figures from.
#[derive(Debug, Clone, Default)]
pub struct Capture {
    /// Poses per target, as published (after the target's filter).
    pub poses: BTreeMap<String, Series>,
    /// Poses per target before its filter, where the fusion service
    /// publishes them.
    pub unfiltered: BTreeMap<String, Series>,
    /// Ground truth per source, keyed by [`truth_key`].
    pub truth: BTreeMap<String, Series>,
    /// Measurement times of the raw samples per device sensor, keyed by
    /// [`sensor_key`], nanoseconds in arrival order.
    pub raw: BTreeMap<String, Vec<u64>>,
    /// Raw samples per device sensor whose stamps were unusable.
    pub raw_rejected: usize,
    /// For each target, the device sensor its poses came from (from the
    /// poses' source references), keyed by target.
    pub sources: BTreeMap<String, String>,
    /// How long the window lasted, seconds.
    pub duration_s: f64,
    /// Where the data came from, for the report.
    pub origin: String,
}

/// The key of a device sensor: `device:sensor`.
pub fn sensor_key(device: &str, sensor: u16) -> String {
    format!("{device}:{sensor}")
}

/// The key of the ground truth of a device sensor (the same as its
/// [`sensor_key`]).
pub fn truth_key(device: &str, sensor: u16) -> String {
    sensor_key(device, sensor)
}

impl Capture {
    /// Sorts every series (see [`Series::finish`]) and the raw stamps.
    pub fn finish(&mut self) {
        for s in self
            .poses
            .values_mut()
            .chain(self.unfiltered.values_mut())
            .chain(self.truth.values_mut())
        {
            s.finish();
        }
        for v in self.raw.values_mut() {
            v.sort_unstable();
        }
    }

    /// The ground truth of `target`: the truth of the device sensor its
    /// poses came from.
    pub fn truth_of(&self, target: &str) -> Option<&Series> {
        self.sources.get(target).and_then(|k| self.truth.get(k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamps(t: u64) -> Stamps {
        Stamps {
            t_sample: t,
            ..Stamps::default()
        }
    }

    #[test]
    fn bad_samples_are_counted_and_left_out() {
        let mut s = Series::new("t");
        let id = [1.0, 0.0, 0.0, 0.0];
        assert!(s.push([0.0, 0.0, 0.0], id, stamps(1)).is_ok());
        assert_eq!(
            s.push([f64::NAN, 0.0, 0.0], id, stamps(2)),
            Err(Rejected::NotFinite)
        );
        assert_eq!(
            s.push([0.0; 3], [2.0, 0.0, 0.0, 0.0], stamps(3)),
            Err(Rejected::NotUnit)
        );
        assert_eq!(
            s.push([1e6, 0.0, 0.0], id, stamps(4)),
            Err(Rejected::Outside)
        );
        assert_eq!(s.push([0.0; 3], id, stamps(0)), Err(Rejected::NoTime));
        assert_eq!((s.len(), s.rejected), (1, 4));
    }

    #[test]
    fn finish_sorts_and_drops_duplicates() {
        let mut s = Series::new("t");
        let id = [1.0, 0.0, 0.0, 0.0];
        for t in [30, 10, 20, 10] {
            s.push([t as f64, 0.0, 0.0], id, stamps(t)).unwrap();
        }
        s.finish();
        assert_eq!(s.times(), vec![10, 20, 30]);
        assert!((s.span_s() - 20e-9).abs() < 1e-15);
    }
}
