//! The stages of a pose's way from the physical sample to a reader, from
//! the stamps every pose carries: the same stages `trackbus latency` shows
//! live (it uses these functions), here also over a recording.

use serde::Serialize;
use trackbus_schema::PoseHeader;
use trackbus_support::stats::Percentiles;

use crate::series::{Series, Stamps};

/// Number of stages.
pub const STAGE_COUNT: usize = 6;

/// The stages, in order; the last is the whole way.
pub const STAGES: [&str; STAGE_COUNT] = [
    "sample → driver read",
    "driver read → publish",
    "publish → fusion in",
    "fusion in → out",
    "fusion out → client",
    "sample → client (e2e)",
];

/// Each stage's duration, nanoseconds, for stamps `s` (0 where a stamp is
/// missing or out of order).
pub fn stage_nanos_of(s: &Stamps) -> [u64; STAGE_COUNT] {
    let d = |a: u64, b: u64| b.saturating_sub(a);
    [
        d(s.t_sample, s.t_read),
        d(s.t_read, s.t_publish),
        d(s.t_publish, s.t_fusion_in),
        d(s.t_fusion_in, s.t_fusion_out),
        d(s.t_fusion_out, s.t_client),
        d(s.t_sample, s.t_client),
    ]
}

/// Each stage's duration for a pose with header `h` read at `t_read_nanos`.
pub fn stage_nanos(h: &PoseHeader, t_read_nanos: u64) -> [u64; STAGE_COUNT] {
    stage_nanos_of(&Stamps::of_pose(h, t_read_nanos))
}

/// Percentiles of one stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    /// The stage's name.
    pub stage: &'static str,
    /// Its percentiles, ns.
    #[serde(flatten)]
    pub p: Percentiles,
}

/// The stages of every pose of a series: percentiles, and the values
/// themselves (microseconds) for histograms.
#[derive(Debug, Clone)]
pub struct StageValues {
    /// Per stage, the durations in µs.
    pub micros: [Vec<f64>; STAGE_COUNT],
    /// Per stage, the percentiles.
    pub reports: Vec<StageReport>,
}

/// Stage durations of every pose of `series` that has every stamp.
pub fn stages_of(series: &Series) -> StageValues {
    let mut nanos: [Vec<u64>; STAGE_COUNT] = Default::default();
    for s in &series.samples {
        let st = &s.stamps;
        let complete = [
            st.t_sample,
            st.t_read,
            st.t_publish,
            st.t_fusion_in,
            st.t_fusion_out,
            st.t_client,
        ]
        .windows(2)
        .all(|w| w[0] > 0 && w[1] >= w[0]);
        if !complete {
            continue;
        }
        for (k, v) in stage_nanos_of(st).into_iter().enumerate() {
            nanos[k].push(v);
        }
    }
    let micros = std::array::from_fn(|k| nanos[k].iter().map(|v| *v as f64 * 1e-3).collect());
    let reports = STAGES
        .iter()
        .zip(nanos.iter_mut())
        .map(|(stage, v)| StageReport {
            stage,
            p: Percentiles::of(v),
        })
        .collect();
    StageValues { micros, reports }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_add_up_and_incomplete_poses_are_left_out() {
        let mut s = Series::new("t");
        let id = [1.0, 0.0, 0.0, 0.0];
        for i in 0..100u64 {
            let t = 1_000_000 + i * 10_000;
            let st = Stamps {
                t_sample: t,
                t_read: t + 1000,
                t_publish: t + 1500,
                t_fusion_in: t + 1500 + 40 + i,
                t_fusion_out: t + 1600 + 40 + i,
                t_client: t + 1700 + 40 + i,
                transit: 0,
            };
            s.push([0.0; 3], id, st).unwrap();
        }
        // A pose without a client stamp (as a recording of raw data has).
        s.push(
            [0.0; 3],
            id,
            Stamps {
                t_sample: 5,
                ..Stamps::default()
            },
        )
        .unwrap();
        let v = stages_of(&s);
        assert_eq!(v.reports[0].p.n, 100);
        assert_eq!(v.reports[0].p.p50, 1000);
        assert_eq!(v.reports[1].p.max, 500);
        assert_eq!(v.reports[2].p.max, 40 + 99);
        assert_eq!(v.reports[5].p.p50, 1700 + 40 + 49);
        let sum: f64 = (0..5).map(|k| v.micros[k][3]).sum();
        assert!((sum - v.micros[5][3]).abs() < 1e-9);
    }
}
