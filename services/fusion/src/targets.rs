//! Per-target processing: registration applied, velocity estimated,
//! staleness tracked, poses produced.

use nalgebra::{Isometry3, Point3, Quaternion, Similarity3, Translation3, UnitQuaternion, Vector3};
use trackbus_filters::smooth::{OneEuroConfig, PoseSmoother, SmootherConfig};
use trackbus_schema::{
    ClockDomain, Contributors, Marg, Pose, PoseHeader, PoseState, RawHeader, SourceRef,
};
use trackbus_support::lab::{FilterOptions, MadgwickOptions};

use crate::inertial::{Inertial, InertialSkip};

/// The transforms that turn a sensor reading into a target pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frames {
    /// `M`: the tracking system's registration.
    pub display_from_tracker: Similarity3<f64>,
    /// `O`: the target's offset from its sensor.
    pub sensor_from_target: Isometry3<f64>,
    /// Interocular distance for glasses, metres (0 otherwise).
    pub interocular_m: f64,
}

impl Frames {
    /// Identity registration and offset.
    pub fn identity() -> Self {
        Self {
            display_from_tracker: Similarity3::identity(),
            sensor_from_target: Isometry3::identity(),
            interocular_m: 0.0,
        }
    }

    /// `M · X · O` as a pose: the target in display coordinates.
    pub fn apply(&self, tracker_from_sensor: &Isometry3<f64>) -> Isometry3<f64> {
        let m = &self.display_from_tracker;
        let o = &self.sensor_from_target;
        let p_tracker = tracker_from_sensor * Point3::from(o.translation.vector);
        let p_display = m * p_tracker;
        let r = m.isometry.rotation * tracker_from_sensor.rotation * o.rotation;
        Isometry3::from_parts(Translation3::from(p_display.coords), r)
    }
}

/// A validated reading of one sensor, in the tracker's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Position, if measured.
    pub position: Option<Vector3<f64>>,
    /// Orientation, if measured.
    pub rotation: Option<UnitQuaternion<f64>>,
    /// Contributor bits.
    pub contributors: u32,
}

/// Why a reading did not give a publishable pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BadPose {
    /// A component of the pose came out NaN or infinite.
    NonFinite,
    /// The pose is this far from the display origin, beyond the workspace.
    OutsideWorkspace(f64),
}

impl std::fmt::Display for BadPose {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NonFinite => f.write_str("the pose in display coordinates is not finite"),
            Self::OutsideWorkspace(d) => write!(
                f,
                "the pose in display coordinates is {d:.3e} m from the origin, beyond the workspace bound"
            ),
        }
    }
}

/// Settings of one target from the lab.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSpec {
    /// Name.
    pub name: trackbus_schema::Name,
    /// Index of the feeding device in the device table.
    pub device: usize,
    /// Sensor of that device.
    pub sensor: u16,
    /// Glasses: poses carry the interocular distance.
    pub glasses: bool,
    /// Offset used when the registration has none.
    pub lab_offset: Option<Isometry3<f64>>,
    /// Stale after this many periods without a sample.
    pub stale_after_periods: f64,
    /// Lost after this long stale, ns.
    pub lost_after_nanos: u64,
    /// Weight of the newest velocity estimate.
    pub velocity_smoothing: f64,
    /// Orientation filter settings for MARG samples.
    pub madgwick: MadgwickOptions,
    /// Smoothing of the poses, if any.
    pub filter: Option<FilterOptions>,
}

/// The smoother of a target's `filter` table.
pub fn smoother_config(f: &FilterOptions) -> SmootherConfig {
    match *f {
        FilterOptions::MovingAverage { window } => SmootherConfig::MovingAverage { window },
        FilterOptions::OneEuro {
            min_cutoff_hz,
            beta,
            d_cutoff_hz,
            min_cutoff_rot_hz,
            beta_rot,
        } => SmootherConfig::OneEuro(OneEuroConfig {
            min_cutoff_hz,
            beta,
            d_cutoff_hz,
            min_cutoff_rot_hz: min_cutoff_rot_hz.unwrap_or(min_cutoff_hz),
            beta_rot: beta_rot.unwrap_or(beta),
        }),
    }
}

/// One target's running state.
#[derive(Debug, Clone)]
pub struct TargetState {
    /// Settings.
    pub spec: TargetSpec,
    tracker_from_sensor: Isometry3<f64>,
    has_reading: bool,
    pose: Pose,
    header: PoseHeader,
    /// Fusion-clock arrival of the newest sample used.
    t_in_last: u64,
    seq: u64,
    /// Poses produced.
    pub poses: u64,
    window_start: u64,
    window_count: u64,
    /// Pose rate over the last window, Hz.
    pub rate_hz: f32,
    /// Least silence before the target is declared stale, ns.
    stale_floor_nanos: u64,
    /// For this long after a stale target turned fresh again, it takes twice
    /// the silence to declare it stale again, ns.
    hysteresis_nanos: u64,
    /// Fusion-clock time the target last turned fresh again after being
    /// stale (0: never).
    recovered_at: u64,
    /// Stale → fresh again transitions.
    pub flaps: u32,
    /// The device period of the newest update or check, ns.
    period_seen: u64,
    /// The orientation filter, once a MARG sample arrived.
    inertial: Option<Inertial>,
    /// The smoothing filter, if the target has one.
    smoother: Option<PoseSmoother>,
    /// The newest pose before the smoother, not yet taken for publishing.
    unfiltered: Option<(PoseHeader, Pose)>,
    /// Lag the smoother added to the newest pose, ns.
    pub filter_lag_nanos: u64,
}

impl TargetState {
    /// A target with no pose yet.
    pub fn new(spec: TargetSpec) -> Self {
        let pose = Pose::empty(spec.name);
        // The lab check refuses bad settings; a refused one here means none.
        let smoother = spec
            .filter
            .as_ref()
            .and_then(|f| PoseSmoother::new(smoother_config(f)).ok());
        Self {
            inertial: None,
            smoother,
            unfiltered: None,
            filter_lag_nanos: 0,
            spec,
            tracker_from_sensor: Isometry3::identity(),
            has_reading: false,
            pose,
            header: PoseHeader::default(),
            t_in_last: 0,
            seq: 0,
            poses: 0,
            window_start: 0,
            window_count: 0,
            rate_hz: 0.0,
            stale_floor_nanos: 0,
            hysteresis_nanos: 0,
            recovered_at: 0,
            flaps: 0,
            period_seen: 0,
        }
    }

    /// Staleness beyond the two-period rule (`[fusion] stale_floor_ms`,
    /// `stale_hysteresis_ms`): a floor on the silence that declares a target
    /// stale, and, for `hysteresis_nanos` after a stale target turned fresh
    /// again, twice the silence before it is declared stale again, so a
    /// device whose samples arrive just around the threshold on a loaded
    /// machine does not flap ok/stale/ok on every screen and reader.
    pub fn with_stale_policy(mut self, floor_nanos: u64, hysteresis_nanos: u64) -> Self {
        self.stale_floor_nanos = floor_nanos;
        self.hysteresis_nanos = hysteresis_nanos;
        self
    }

    /// A MARG sample of this target's sensor taken at `t_sample` (ns): the
    /// reading its orientation filter gives (orientation only; inertial,
    /// and magnetic when the magnetometer was used).
    pub fn marg_reading(&mut self, t_sample: u64, m: &Marg) -> Result<Reading, InertialSkip> {
        let spec = &self.spec;
        let inertial = match &mut self.inertial {
            Some(i) => i,
            None => {
                let made = Inertial::new(&spec.madgwick)
                    .or_else(|| Inertial::new(&MadgwickOptions::default()))
                    .ok_or(InertialSkip::NoGyro)?;
                self.inertial.insert(made)
            }
        };
        let (rotation, contributors) = inertial.update(t_sample, m)?;
        Ok(Reading {
            position: None,
            rotation: Some(rotation),
            contributors,
        })
    }

    /// The orientation filter, once the target had a MARG sample (for
    /// fusing it with another source at that source's sample time).
    pub fn inertial(&self) -> Option<&Inertial> {
        self.inertial.as_ref()
    }

    /// The pose before the smoother that the last [`TargetState::update`]
    /// produced, once (targets without a filter have none).
    pub fn take_unfiltered(&mut self) -> Option<(PoseHeader, Pose)> {
        self.unfiltered.take()
    }

    /// The newest pose and its header.
    pub fn last(&self) -> (&PoseHeader, &Pose) {
        (&self.header, &self.pose)
    }

    /// State of the newest pose.
    pub fn state(&self) -> PoseState {
        self.pose.state()
    }

    /// A new reading from the target's sensor: returns the pose to publish,
    /// or `Err` — and no change to the target — when the pose it would give
    /// is non-finite or farther than `workspace_m` from the display origin
    /// (an absurd registration, or a reading at the edge of `f64`).
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        reading: &Reading,
        raw: &RawHeader,
        sensor: u16,
        t_in: u64,
        frames: &Frames,
        period_nanos: u64,
        fusion_session: u64,
        workspace_m: f64,
    ) -> Result<(PoseHeader, Pose), BadPose> {
        // A reading may carry only position or only orientation: keep the
        // other part from the previous reading.
        let prev = self.tracker_from_sensor;
        let t = reading.position.unwrap_or(prev.translation.vector);
        let r = reading.rotation.unwrap_or(prev.rotation);
        let tracker_from_sensor = Isometry3::from_parts(Translation3::from(t), r);
        let display_from_target = frames.apply(&tracker_from_sensor);
        let p = display_from_target.translation.vector;
        let q = display_from_target.rotation.coords;
        if !(p.iter().chain(q.iter()).all(|v| v.is_finite())) {
            return Err(BadPose::NonFinite);
        }
        // NaN compares false: refused too.
        let within = p.norm() <= workspace_m;
        if !within {
            return Err(BadPose::OutsideWorkspace(p.norm()));
        }

        let t_measured = if raw.t_sample_nanos > 0 {
            raw.t_sample_nanos
        } else {
            raw.t_read_nanos
        };
        // Smoothing: the pose published is the filter's; it describes the
        // body `lag` before the newest sample, and its t_sample says so
        // (latency figures then include the filter). The pose before the
        // filter is kept for the unfiltered service.
        let raw_pose = display_from_target;
        let mut lag_nanos = 0;
        let display_from_target = match &mut self.smoother {
            None => raw_pose,
            Some(sm) => {
                let p = raw_pose.translation.vector;
                let q = raw_pose.rotation;
                let out = sm.update(
                    t_measured as f64 * 1e-9,
                    reading.position.map(|_| [p.x, p.y, p.z]),
                    reading.rotation.map(|_| [q.w, q.i, q.j, q.k]),
                );
                let prev = self.pose.isometry();
                let keep_prev = self.has_reading;
                let pos = match out.position {
                    Some(v) => Vector3::from(v),
                    None if keep_prev => prev.translation.vector,
                    None => p,
                };
                let rot = match out.orientation {
                    Some(v) => {
                        UnitQuaternion::new_normalize(Quaternion::new(v[0], v[1], v[2], v[3]))
                    }
                    None if keep_prev => prev.rotation,
                    None => q,
                };
                if !pos.iter().chain(rot.coords.iter()).all(|v| v.is_finite()) {
                    return Err(BadPose::NonFinite);
                }
                if out.lag_s.is_finite() && out.lag_s > 0.0 {
                    lag_nanos = ((out.lag_s * 1e9) as u64).min(t_measured.saturating_sub(1));
                }
                Isometry3::from_parts(Translation3::from(pos), rot)
            }
        };
        let t_sample = t_measured - lag_nanos;
        let (lin, ang) = self.velocity(&display_from_target, t_sample);
        self.tracker_from_sensor = tracker_from_sensor;
        self.has_reading = true;

        if self.pose.state() == PoseState::Stale {
            // Fresh again: a flap. The hysteresis counts from here.
            self.flaps = self.flaps.saturating_add(1);
            self.recovered_at = t_in;
        }
        self.t_in_last = t_in;
        self.period_seen = period_nanos;
        let stale_after = self.stale_after_nanos(period_nanos);
        let mut pose = Pose::empty(self.spec.name);
        pose.set_isometry(&display_from_target);
        pose.lin_vel_m_s = lin;
        pose.ang_vel_rad_s = ang;
        pose.stale_after_nanos = t_in.saturating_sub(t_sample) + stale_after;
        pose.quality = 1.0;
        pose.state = PoseState::Ok as u32;
        pose.contributors = reading.contributors;
        pose.interocular_m = if self.spec.glasses {
            frames.interocular_m as f32
        } else {
            0.0
        };

        let mut header = PoseHeader {
            seq: self.seq,
            fusion_session,
            t_sample_nanos: t_sample,
            t_read_nanos: raw.t_read_nanos,
            t_publish_nanos: raw.t_publish_nanos,
            t_fusion_in_nanos: t_in,
            t_fusion_out_nanos: 0,
            transit_nanos: raw.transit_nanos,
            clock: ClockDomain::LOCAL.0,
            ..PoseHeader::default()
        };
        header.sources[0] = SourceRef {
            device: raw.device,
            session: raw.session,
            seq: raw.seq,
            sensor,
            reserved: [0; 3],
        };
        header.source_count = 1;
        self.filter_lag_nanos = lag_nanos;
        self.unfiltered = self.smoother.as_ref().map(|_| {
            let mut raw_out = pose;
            raw_out.set_isometry(&raw_pose);
            raw_out.stale_after_nanos = t_in.saturating_sub(t_measured) + stale_after;
            let mut h = header;
            h.t_sample_nanos = t_measured;
            (h, raw_out)
        });
        self.seq += 1;
        self.count(t_in);
        self.pose = pose;
        self.header = header;
        Ok((header, pose))
    }

    /// Linear and angular velocity from the previous pose to `next` at
    /// `t_sample`, smoothed while the target streams. Never non-finite: an
    /// estimate that is not finite (a jump across the whole range of `f64`)
    /// is dropped and the estimator starts again from zero.
    fn velocity(&self, next: &Isometry3<f64>, t_sample: u64) -> ([f64; 3], [f64; 3]) {
        let zero = ([0.0; 3], [0.0; 3]);
        if !self.has_reading
            || self.header.t_sample_nanos == 0
            || t_sample <= self.header.t_sample_nanos
        {
            return zero;
        }
        let dt = (t_sample - self.header.t_sample_nanos) as f64 * 1e-9;
        if dt >= 0.5 {
            return zero;
        }
        let a = self.spec.velocity_smoothing;
        let prev_pose = self.pose.isometry();
        let v = (next.translation.vector - prev_pose.translation.vector) / dt;
        let w = (next.rotation * prev_pose.rotation.inverse()).scaled_axis() / dt;
        let old_v = Vector3::from(self.pose.lin_vel_m_s);
        let old_w = Vector3::from(self.pose.ang_vel_rad_s);
        let fresh = self.pose.state() == PoseState::Ok
            && old_v.iter().chain(old_w.iter()).all(|x| x.is_finite());
        let v = if fresh { a * v + (1.0 - a) * old_v } else { v };
        let w = if fresh { a * w + (1.0 - a) * old_w } else { w };
        if v.iter().chain(w.iter()).all(|x| x.is_finite()) {
            (v.into(), w.into())
        } else {
            zero
        }
    }

    /// The silence after which the target is stale: `stale_after_periods`
    /// periods (the detection rule), at least the floor, doubled while the
    /// newest sample came within the hysteresis time of a recovery.
    fn stale_after_nanos(&self, period_nanos: u64) -> u64 {
        let base = ((self.spec.stale_after_periods * period_nanos as f64) as u64)
            .max(self.stale_floor_nanos);
        let recovering = self.recovered_at > 0
            && self.t_in_last.saturating_sub(self.recovered_at) < self.hysteresis_nanos;
        if recovering {
            base.saturating_mul(2)
        } else {
            base
        }
    }

    fn count(&mut self, now: u64) {
        self.poses += 1;
        self.window_count += 1;
        if self.window_start == 0 {
            self.window_start = now;
        }
    }

    /// Rolls the rate window (about once a second).
    pub fn roll_rate(&mut self, now: u64) {
        if self.window_start == 0 {
            return;
        }
        let span = now.saturating_sub(self.window_start);
        if span >= 500_000_000 {
            self.rate_hz = (self.window_count as f64 / (span as f64 * 1e-9)) as f32;
            self.window_count = 0;
            self.window_start = now;
        }
    }

    /// When this target next needs looking at (fusion clock), if ever.
    pub fn deadline(&self, period_nanos: u64) -> Option<u64> {
        match self.pose.state() {
            PoseState::Ok | PoseState::Predicted => Some(
                self.t_in_last
                    .saturating_add(self.stale_after_nanos(period_nanos))
                    .saturating_add(1),
            ),
            PoseState::Stale => Some(
                self.t_in_last
                    .saturating_add(self.spec.lost_after_nanos)
                    .saturating_add(1),
            ),
            PoseState::None | PoseState::Lost => None,
        }
    }

    /// At fusion-clock `now`: if the target just became stale or lost,
    /// the pose announcing it (the last good pose, velocities zeroed).
    pub fn check(&mut self, now: u64, period_nanos: u64) -> Option<(PoseHeader, Pose)> {
        self.period_seen = period_nanos;
        let silent = now.saturating_sub(self.t_in_last);
        let next = match self.pose.state() {
            PoseState::Ok | PoseState::Predicted
                if silent > self.stale_after_nanos(period_nanos) =>
            {
                PoseState::Stale
            }
            PoseState::Stale if silent > self.spec.lost_after_nanos => PoseState::Lost,
            _ => return None,
        };
        self.pose.state = next as u32;
        self.pose.quality = if next == PoseState::Stale { 0.5 } else { 0.0 };
        self.pose.lin_vel_m_s = [0.0; 3];
        self.pose.ang_vel_rad_s = [0.0; 3];
        self.header.seq = self.seq;
        self.header.t_fusion_in_nanos = now;
        self.seq += 1;
        Some((self.header, self.pose))
    }

    /// Status record.
    pub fn status(&self) -> trackbus_schema::TargetStatus {
        trackbus_schema::TargetStatus {
            target: self.spec.name,
            state: self.pose.state,
            contributors: self.pose.contributors,
            t_sample_nanos: self.header.t_sample_nanos,
            poses: self.poses,
            rate_hz: self.rate_hz,
            flags: 0,
            flaps: self.flaps,
            stale_after_us: u32::try_from(self.stale_after_nanos(self.period_seen) / 1000)
                .unwrap_or(u32::MAX),
            ..trackbus_schema::TargetStatus::default()
        }
    }
}

/// Contributor bits for a reading with position and/or orientation from a
/// full-pose tracker.
pub fn six_dof() -> u32 {
    Contributors::TRACKER_6DOF
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use trackbus_schema::Name;

    fn spec() -> TargetSpec {
        TargetSpec {
            name: Name::new("t").unwrap(),
            device: 0,
            sensor: 0,
            glasses: true,
            lab_offset: None,
            stale_after_periods: 2.0,
            lost_after_nanos: 1_000_000_000,
            velocity_smoothing: 1.0,
            madgwick: MadgwickOptions::default(),
            filter: None,
        }
    }

    fn iso(t: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(t)),
            UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
        )
    }

    fn reading(x: &Isometry3<f64>) -> Reading {
        Reading {
            position: Some(x.translation.vector),
            rotation: Some(x.rotation),
            contributors: six_dof(),
        }
    }

    fn raw(t_sample: u64) -> RawHeader {
        let mut h = RawHeader::new(Name::new("d").unwrap());
        h.t_sample_nanos = t_sample;
        h.t_read_nanos = t_sample + 10;
        h.t_publish_nanos = t_sample + 20;
        h
    }

    proptest! {
        // The 4x4 product M·X·O of the paper (seed 000, eq. 1 and 9).
        #[test]
        fn apply_is_the_matrix_product(
            mt in prop::array::uniform3(-2.0f64..2.0), mr in prop::array::uniform3(-3.0f64..3.0),
            xt in prop::array::uniform3(-2.0f64..2.0), xr in prop::array::uniform3(-3.0f64..3.0),
            ot in prop::array::uniform3(-0.2f64..0.2), or in prop::array::uniform3(-3.0f64..3.0),
            s in 0.5f64..2.0,
        ) {
            let m = Similarity3::from_isometry(iso(mt, mr), s);
            let x = iso(xt, xr);
            let o = iso(ot, or);
            let f = Frames { display_from_tracker: m, sensor_from_target: o, interocular_m: 0.063 };
            let got = f.apply(&x).to_homogeneous();
            let want = m.to_homogeneous() * x.to_homogeneous() * o.to_homogeneous();
            // Position: the last column; rotation: the 3x3 block without scale.
            for r in 0..3 {
                prop_assert!((got[(r, 3)] - want[(r, 3)]).abs() < 1e-9);
                for c in 0..3 {
                    prop_assert!((got[(r, c)] - want[(r, c)] / s).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn velocity_is_the_finite_difference() {
        let mut t = TargetState::new(spec());
        let f = Frames::identity();
        t.update(
            &reading(&iso([0.0; 3], [0.0; 3])),
            &raw(1_000_000_000),
            0,
            1,
            &f,
            10_000_000,
            1,
            1000.0,
        )
        .unwrap();
        let (_, p) = t
            .update(
                &reading(&iso([0.01, 0.0, -0.02], [0.0, 0.0, 0.01])),
                &raw(1_010_000_000),
                0,
                2,
                &f,
                10_000_000,
                1,
                1000.0,
            )
            .unwrap();
        assert!((p.lin_vel_m_s[0] - 1.0).abs() < 1e-9);
        assert!((p.lin_vel_m_s[2] + 2.0).abs() < 1e-9);
        assert!((p.ang_vel_rad_s[2] - 1.0).abs() < 1e-9);
        assert_eq!(p.state(), PoseState::Ok);
        assert!(
            (p.interocular_m - 0.0).abs() < 1e-9,
            "identity frames carry no IPD"
        );
    }

    /// One sample at fusion-clock `t_in` (period 10 ms).
    fn sample(t: &mut TargetState, t_in: u64) -> PoseState {
        t.update(
            &reading(&iso([0.0; 3], [0.0; 3])),
            &raw(t_in - 1000),
            0,
            t_in,
            &Frames::identity(),
            10_000_000,
            1,
            1000.0,
        )
        .unwrap()
        .1
        .state()
    }

    #[test]
    fn a_floor_in_ms_holds_off_stale_for_fast_devices() {
        let period = 10_000_000;
        let mut t = TargetState::new(spec()).with_stale_policy(50_000_000, 0);
        let t0 = 5_000_000_000;
        sample(&mut t, t0);
        // Two periods (20 ms) is below the 50 ms floor: not stale yet.
        assert!(t.check(t0 + 3 * period, period).is_none());
        assert_eq!(t.deadline(period), Some(t0 + 50_000_000 + 1));
        assert!(t.check(t0 + 50_000_000, period).is_none());
        let (_, p) = t
            .check(t0 + 50_000_001, period)
            .expect("stale past the floor");
        assert_eq!(p.state(), PoseState::Stale);
        // Without a floor the two-period rule alone decides, as before.
        let mut t = TargetState::new(spec());
        sample(&mut t, t0);
        assert!(t.check(t0 + 2 * period + 1, period).is_some());
    }

    #[test]
    fn hysteresis_after_a_flap_then_the_two_period_rule_again_and_flaps_are_counted() {
        let period = 10_000_000;
        let mut t = TargetState::new(spec()).with_stale_policy(0, 1_000_000_000);
        let t0 = 5_000_000_000;
        sample(&mut t, t0);
        assert!(
            t.check(t0 + 2 * period + 1, period).is_some(),
            "two-period rule"
        );
        assert_eq!(t.status().flaps, 0);
        // Fresh again: one flap.
        let t1 = t0 + 3 * period;
        assert_eq!(sample(&mut t, t1), PoseState::Ok);
        assert_eq!(t.status().flaps, 1);
        assert_eq!(t.status().stale_after_us, 40_000);
        // Right after the flap, three periods of silence is not stale (four are).
        assert!(t.check(t1 + 3 * period, period).is_none());
        assert!(t.check(t1 + 4 * period + 1, period).is_some());
        assert_eq!(sample(&mut t, t1 + 5 * period), PoseState::Ok);
        assert_eq!(t.status().flaps, 2);
        // A second of steady samples later, the two-period rule holds again.
        let mut now = t1 + 5 * period;
        while now < t1 + 5 * period + 1_000_000_000 {
            now += period;
            assert_eq!(sample(&mut t, now), PoseState::Ok);
        }
        assert_eq!(t.status().stale_after_us, 20_000);
        assert!(t.check(now + 2 * period + 1, period).is_some());
        assert_eq!(t.status().flaps, 2, "a stale without a recovery is no flap");
    }

    #[test]
    fn a_smoothed_target_publishes_the_filtered_pose_with_its_lag_and_keeps_the_raw_one() {
        let mut sp = spec();
        sp.filter = Some(FilterOptions::MovingAverage { window: 5 });
        let mut t = TargetState::new(sp);
        let f = Frames::identity();
        let period = 10_000_000u64;
        let t0 = 1_000_000_000u64;
        let mut last = None;
        for k in 0..20u64 {
            // A ramp at 1 m/s along x.
            let x = k as f64 * 0.01;
            let ts = t0 + k * period;
            let out = t
                .update(
                    &reading(&iso([x, 0.0, 0.0], [0.0; 3])),
                    &raw(ts),
                    0,
                    ts + 100,
                    &f,
                    period,
                    1,
                    1000.0,
                )
                .unwrap();
            let (uh, up) = t
                .take_unfiltered()
                .expect("a filtered target keeps its raw pose");
            assert!(t.take_unfiltered().is_none(), "taken once");
            assert_eq!(up.pos_m[0], x);
            assert_eq!(uh.t_sample_nanos, ts);
            last = Some((out, ts, x));
        }
        let ((h, p), ts, x) = last.unwrap();
        // Mean of the last five: two periods behind, and the stamp says so.
        assert!((p.pos_m[0] - (x - 0.02)).abs() < 1e-12, "{}", p.pos_m[0]);
        assert_eq!(t.filter_lag_nanos, 2 * period);
        assert_eq!(h.t_sample_nanos, ts - 2 * period);
        // Its velocity is that of the ramp.
        assert!((p.lin_vel_m_s[0] - 1.0).abs() < 1e-9);
        // Without a filter nothing is kept.
        let mut plain = TargetState::new(spec());
        plain
            .update(
                &reading(&Isometry3::identity()),
                &raw(t0),
                0,
                t0,
                &f,
                period,
                1,
                1000.0,
            )
            .unwrap();
        assert!(plain.take_unfiltered().is_none());
    }

    #[test]
    fn marg_samples_give_orientation_readings() {
        let mut t = TargetState::new(spec());
        let m = Marg {
            gyro_rad_s: [0.0; 3],
            accel_m_s2: [0.0, 0.0, 9.81],
            mag_ut: [20.0, 0.0, -40.0],
            temperature_c: f64::NAN,
            valid: Marg::GYRO | Marg::ACCEL | Marg::MAG,
            reserved: 0,
        };
        // The first sample starts the filter's clock; the second is a MARG update.
        let first = t.marg_reading(1_000_000_000, &m).unwrap();
        assert_eq!(first.contributors, Contributors::INERTIAL);
        let r = t.marg_reading(1_010_000_000, &m).unwrap();
        assert!(r.position.is_none());
        assert!(r.rotation.is_some());
        assert_eq!(
            r.contributors,
            Contributors::INERTIAL | Contributors::MAGNETIC
        );
        assert!(t.inertial().is_some());
        let mut bad = m;
        bad.gyro_rad_s[0] = f64::NAN;
        assert!(t.marg_reading(1_020_000_000, &bad).is_err());
        let mut no_mag = m;
        no_mag.valid = Marg::GYRO | Marg::ACCEL;
        let r = t.marg_reading(1_030_000_000, &no_mag).unwrap();
        assert_eq!(r.contributors, Contributors::INERTIAL);
    }

    #[test]
    fn goes_stale_after_two_periods_then_lost() {
        let mut t = TargetState::new(spec());
        let f = Frames::identity();
        let period = 10_000_000;
        let t_in = 5_000_000_000;
        t.update(
            &reading(&iso([0.0; 3], [0.0; 3])),
            &raw(t_in - 1000),
            0,
            t_in,
            &f,
            period,
            1,
            1000.0,
        )
        .unwrap();
        assert_eq!(t.deadline(period), Some(t_in + 2 * period + 1));
        assert!(
            t.check(t_in + 2 * period, period).is_none(),
            "not before two periods"
        );
        let (_, p) = t
            .check(t_in + 2 * period + 1, period)
            .expect("stale at two periods");
        assert_eq!(p.state(), PoseState::Stale);
        assert!(
            t.check(t_in + 3 * period, period).is_none(),
            "announced once"
        );
        let (_, p) = t.check(t_in + 1_000_000_001, period).expect("lost");
        assert_eq!(p.state(), PoseState::Lost);
        assert_eq!(t.deadline(period), None);
        // A fresh sample brings it back.
        let (_, p) = t
            .update(
                &reading(&iso([0.0; 3], [0.0; 3])),
                &raw(t_in + 2_000_000_000),
                0,
                t_in + 2_000_000_100,
                &f,
                period,
                1,
                1000.0,
            )
            .unwrap();
        assert_eq!(p.state(), PoseState::Ok);
    }

    #[test]
    fn partial_readings_keep_the_other_part() {
        let mut t = TargetState::new(spec());
        let f = Frames::identity();
        let full = iso([1.0, 2.0, 3.0], [0.3, 0.0, 0.0]);
        t.update(&reading(&full), &raw(1), 0, 1, &f, 1, 1, 1000.0)
            .unwrap();
        let pos_only = Reading {
            position: Some(Vector3::new(4.0, 5.0, 6.0)),
            rotation: None,
            contributors: Contributors::POSITION,
        };
        let (_, p) = t
            .update(&pos_only, &raw(2), 0, 2, &f, 1, 1, 1000.0)
            .unwrap();
        let got = p.isometry();
        assert!((got.translation.vector - Vector3::new(4.0, 5.0, 6.0)).norm() < 1e-12);
        assert!(got.rotation.angle_to(&full.rotation) < 1e-12);
    }

    #[test]
    fn absurd_poses_are_refused_and_leave_no_trace() {
        let mut t = TargetState::new(spec());
        let f = Frames::identity();
        t.update(
            &reading(&iso([1.0, 0.0, 0.0], [0.0; 3])),
            &raw(1_000_000_000),
            0,
            1,
            &f,
            1,
            1,
            1000.0,
        )
        .unwrap();
        // Finite but absurd: 1e308 in each axis overflows the norm to inf.
        let huge = reading(&iso([1e308, -1e308, 1e308], [0.0; 3]));
        assert_eq!(
            t.update(&huge, &raw(1_010_000_000), 0, 2, &f, 1, 1, 1000.0),
            Err(BadPose::OutsideWorkspace(f64::INFINITY))
        );
        // Beyond the bound.
        let far = reading(&iso([0.0, 2000.0, 0.0], [0.0; 3]));
        assert!(matches!(
            t.update(&far, &raw(1_020_000_000), 0, 3, &f, 1, 1, 1000.0),
            Err(BadPose::OutsideWorkspace(_))
        ));
        // An absurd registration: refused too.
        let m = Frames {
            display_from_tracker: Similarity3::from_isometry(
                iso([1e308, 0.0, 0.0], [0.0; 3]),
                1e10,
            ),
            ..Frames::identity()
        };
        assert!(
            t.update(
                &reading(&iso([1.0, 0.0, 0.0], [0.0; 3])),
                &raw(1_030_000_000),
                0,
                4,
                &m,
                1,
                1,
                1000.0
            )
            .is_err()
        );
        // The next good reading's velocity comes from the last good pose.
        let (_, p) = t
            .update(
                &reading(&iso([1.01, 0.0, 0.0], [0.0; 3])),
                &raw(1_040_000_000),
                0,
                5,
                &f,
                1,
                1,
                1000.0,
            )
            .unwrap();
        assert!(
            (p.lin_vel_m_s[0] - 0.25).abs() < 1e-9,
            "{:?}",
            p.lin_vel_m_s
        );
        assert_eq!(p.pos_m[0], 1.01);
    }

    #[test]
    fn stale_after_for_readers_is_measured_from_the_sample() {
        let mut t = TargetState::new(spec());
        let (_, p) = t
            .update(
                &reading(&Isometry3::identity()),
                &raw(1_000),
                0,
                5_000,
                &Frames::identity(),
                100,
                1,
                1000.0,
            )
            .unwrap();
        assert_eq!(p.stale_after_nanos, 4_000 + 200);
    }
}
