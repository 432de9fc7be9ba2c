//! Poses in display coordinates: what the fusion service publishes on
//! `<bus>/v1/pose/<target>` (latest value) and `<bus>/v1/poses` (every pose).
//!
//! Display frame: origin at the screen centre, x right, y up, z out of the
//! screen towards the viewer; metres and radians.

use iceoryx2::prelude::ZeroCopySend;

use crate::name::Name;

/// Most source samples a pose names in its header.
pub const MAX_POSE_SOURCES: usize = 4;

/// One raw sample a pose was computed from.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct SourceRef {
    /// Device id.
    pub device: Name,
    /// Driver session of the sample.
    pub session: u64,
    /// Sequence number of the sample.
    pub seq: u64,
    /// Sensor index of the sample.
    pub sensor: u16,
    /// Reserved, zero.
    pub reserved: [u16; 3],
}

/// Stamps of every stage a pose passed: the iceoryx2 user header of the pose
/// services. The `t_sample`, `t_read`, `t_publish` and `transit` stamps are
/// those of the newest source sample (`sources[0]`).
///
/// A pose that came over the network from another host (through
/// `trackbus bridge`) has every stamp converted into this host's clock, its
/// origin's [`crate::ClockDomain`] in `clock` (never `LOCAL`), and the hop as
/// its own stage: `t_bridge_out_nanos` (the exporting bridge took it off the
/// origin's bus) and `t_bridge_in_nanos` (the importing bridge published it
/// here); both are 0 for a pose of this host's own fusion service
/// ([`PoseHeader::is_bridged`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::PoseHeader/v2")]
pub struct PoseHeader {
    /// Per-target sequence number within one fusion session.
    pub seq: u64,
    /// Changes every time the fusion service starts.
    pub fusion_session: u64,
    /// Physical measurement time of the newest source sample.
    pub t_sample_nanos: u64,
    /// When its bytes arrived at the driver.
    pub t_read_nanos: u64,
    /// When the driver published it.
    pub t_publish_nanos: u64,
    /// When the fusion service took it off the bus.
    pub t_fusion_in_nanos: u64,
    /// When the fusion service published this pose.
    pub t_fusion_out_nanos: u64,
    /// Estimated wire transit of the source sample, ns.
    pub transit_nanos: u64,
    /// The samples this pose was computed from, newest first.
    pub sources: [SourceRef; MAX_POSE_SOURCES],
    /// How many entries of `sources` are used.
    pub source_count: u32,
    /// [`crate::ClockDomain`] the stamps came from: `LOCAL` (0) for a pose
    /// of this host's fusion service; for a bridged pose the origin host's
    /// domain (the stamps are already converted into this host's clock).
    pub clock: u32,
    /// When the exporting bridge on the origin host took the pose off its
    /// bus (converted into this host's clock); 0 unless bridged.
    pub t_bridge_out_nanos: u64,
    /// When the importing bridge published the pose on this bus; 0 unless
    /// bridged.
    pub t_bridge_in_nanos: u64,
}

const _: () = assert!(core::mem::size_of::<PoseHeader>() == 312);

impl Default for PoseHeader {
    fn default() -> Self {
        Self {
            seq: 0,
            fusion_session: 0,
            t_sample_nanos: 0,
            t_read_nanos: 0,
            t_publish_nanos: 0,
            t_fusion_in_nanos: 0,
            t_fusion_out_nanos: 0,
            transit_nanos: 0,
            sources: [SourceRef::default(); MAX_POSE_SOURCES],
            source_count: 0,
            clock: 0,
            t_bridge_out_nanos: 0,
            t_bridge_in_nanos: 0,
        }
    }
}

impl PoseHeader {
    /// The used source entries.
    pub fn used_sources(&self) -> &[SourceRef] {
        let n = usize::try_from(self.source_count).unwrap_or(usize::MAX);
        &self.sources[..n.min(MAX_POSE_SOURCES)]
    }

    /// True when the pose came over the network through a bridge (its
    /// stamps were converted from another host's clock).
    pub fn is_bridged(&self) -> bool {
        self.t_bridge_in_nanos != 0
    }

    /// The network hop: origin bridge out → this host's bridge in, ns
    /// (this host's clock); `None` unless bridged.
    pub fn hop_nanos(&self) -> Option<u64> {
        self.is_bridged().then(|| {
            self.t_bridge_in_nanos
                .saturating_sub(self.t_bridge_out_nanos)
        })
    }
}

/// How much a pose can be trusted.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PoseState {
    /// No pose was ever computed for this target.
    None = 0,
    /// Computed from fresh samples.
    Ok = 1,
    /// Extrapolated past the newest sample.
    Predicted = 2,
    /// The sources went silent for more than `stale_after_nanos`; this is the
    /// last good pose.
    Stale = 3,
    /// Stale for so long that the pose should not be used.
    Lost = 4,
}

impl PoseState {
    /// The state for a wire value; unknown values read as `Lost`.
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::None,
            1 => Self::Ok,
            2 => Self::Predicted,
            3 => Self::Stale,
            _ => Self::Lost,
        }
    }

    /// Lower-case name for logs and tables.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Ok => "ok",
            Self::Predicted => "predicted",
            Self::Stale => "stale",
            Self::Lost => "lost",
        }
    }
}

/// Which kinds of measurement contributed to a pose (bit flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Contributors(pub u32);

impl Contributors {
    /// A 6-DOF tracker (magnetic, optical or other) measured the full pose.
    pub const TRACKER_6DOF: u32 = 1;
    /// A 3-DOF position measurement.
    pub const POSITION: u32 = 2;
    /// A 3-DOF orientation measurement.
    pub const ORIENTATION: u32 = 4;
    /// Optical blobs.
    pub const OPTICAL: u32 = 8;
    /// Gyroscope and accelerometer.
    pub const INERTIAL: u32 = 16;
    /// Magnetometer.
    pub const MAGNETIC: u32 = 32;
    /// Lighthouse sweeps.
    pub const LIGHTHOUSE: u32 = 64;

    /// Short names of the set bits, `+`-separated.
    pub fn describe(self) -> String {
        const NAMES: [(u32, &str); 7] = [
            (Contributors::TRACKER_6DOF, "6dof"),
            (Contributors::POSITION, "position"),
            (Contributors::ORIENTATION, "orientation"),
            (Contributors::OPTICAL, "optical"),
            (Contributors::INERTIAL, "inertial"),
            (Contributors::MAGNETIC, "magnetic"),
            (Contributors::LIGHTHOUSE, "lighthouse"),
        ];
        let parts: Vec<&str> = NAMES
            .iter()
            .filter(|(bit, _)| self.0 & bit != 0)
            .map(|(_, n)| *n)
            .collect();
        if parts.is_empty() {
            "-".to_owned()
        } else {
            parts.join("+")
        }
    }
}

/// The pose of one target in display coordinates: the payload of the pose
/// services.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::Pose/v1")]
pub struct Pose {
    /// Target name from the lab config.
    pub target: Name,
    /// Position in the display frame, metres.
    pub pos_m: [f64; 3],
    /// Orientation in the display frame, `[w, x, y, z]`.
    pub wxyz: [f64; 4],
    /// Linear velocity in the display frame, m/s.
    pub lin_vel_m_s: [f64; 3],
    /// Angular velocity in the display frame, rad/s.
    pub ang_vel_rad_s: [f64; 3],
    /// A reader should treat the pose as stale once it is older than this
    /// (measured from `t_sample_nanos`), even if no stale pose arrives, for
    /// example because the fusion service is gone.
    pub stale_after_nanos: u64,
    /// Quality in 0..=1; 1 = fresh from a healthy source.
    pub quality: f32,
    /// [`PoseState`] as stored.
    pub state: u32,
    /// [`Contributors`] bits.
    pub contributors: u32,
    /// Interocular distance of the user wearing this target, metres, from the
    /// registration; 0 when the target is not a pair of glasses.
    pub interocular_m: f32,
}

const _: () = assert!(core::mem::size_of::<Pose>() == 160);

impl Pose {
    /// An identity pose of `target` in state `None`.
    pub fn empty(target: Name) -> Self {
        Self {
            target,
            pos_m: [0.0; 3],
            wxyz: [1.0, 0.0, 0.0, 0.0],
            lin_vel_m_s: [0.0; 3],
            ang_vel_rad_s: [0.0; 3],
            stale_after_nanos: 0,
            quality: 0.0,
            state: PoseState::None as u32,
            contributors: 0,
            interocular_m: 0.0,
        }
    }

    /// The state.
    pub fn state(&self) -> PoseState {
        PoseState::from_u32(self.state)
    }

    /// The contributing measurement kinds.
    pub fn contributors(&self) -> Contributors {
        Contributors(self.contributors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_round_trips_and_unknown_is_lost() {
        for s in [
            PoseState::None,
            PoseState::Ok,
            PoseState::Predicted,
            PoseState::Stale,
            PoseState::Lost,
        ] {
            assert_eq!(PoseState::from_u32(s as u32), s);
        }
        assert_eq!(PoseState::from_u32(99), PoseState::Lost);
    }

    #[test]
    fn contributors_describe_their_bits() {
        let c = Contributors(Contributors::OPTICAL | Contributors::INERTIAL);
        assert_eq!(c.describe(), "optical+inertial");
        assert_eq!(Contributors(0).describe(), "-");
    }

    #[test]
    fn used_sources_is_bounded() {
        let mut h = PoseHeader {
            source_count: 2,
            ..PoseHeader::default()
        };
        assert_eq!(h.used_sources().len(), 2);
        h.source_count = 1000;
        assert_eq!(h.used_sources().len(), MAX_POSE_SOURCES);
    }
}
