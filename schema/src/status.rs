//! The bus status snapshot the fusion service publishes on `<bus>/v1/status`
//! (latest value, about every 200 ms), read by `trackbus status` and `up`.

use iceoryx2::prelude::ZeroCopySend;

use crate::name::Name;

/// Most devices one status snapshot describes.
pub const MAX_DEVICES: usize = 64;
/// Most targets one status snapshot describes.
pub const MAX_TARGETS: usize = 64;

/// Where a device's driver is in its life.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DeviceState {
    /// Unused slot.
    Unknown = 0,
    /// A driver process for the device is on the bus but has not published yet.
    Starting = 1,
    /// Samples arrive at about the expected rate.
    Streaming = 2,
    /// No sample for more than two expected periods.
    Stale = 3,
    /// No driver process for the device is on the bus.
    Gone = 4,
    /// In the lab file with `enabled = false`: nobody runs its driver, and
    /// that is not a fault.
    Disabled = 5,
}

impl DeviceState {
    /// The state for a wire value; unknown values read as `Unknown`.
    pub fn from_u32(v: u32) -> Self {
        match v {
            1 => Self::Starting,
            2 => Self::Streaming,
            3 => Self::Stale,
            4 => Self::Gone,
            5 => Self::Disabled,
            _ => Self::Unknown,
        }
    }

    /// Lower-case name for tables.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Starting => "starting",
            Self::Streaming => "streaming",
            Self::Stale => "stale",
            Self::Gone => "gone",
            Self::Disabled => "disabled",
        }
    }
}

/// Why the fusion service refused a raw sample (stored as `u32` in the
/// status: [`DeviceStatus::last_reject`], [`BusStatus::last_invalid`]).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub enum RejectReason {
    /// Nothing refused.
    #[default]
    None = 0,
    /// A NaN or infinite number in the measurement.
    NonFinite = 1,
    /// A quaternion whose norm is not 1.
    NotUnit = 2,
    /// A position farther from the origin than the lab's workspace bound.
    OutsideWorkspace = 3,
    /// `t_sample` later than the fusion service's clock allows.
    FutureStamp = 4,
    /// `t_sample` older than the fusion service accepts.
    OldStamp = 5,
    /// A measurement kind this version does not know.
    UnknownKind = 6,
    /// A device id that is not a valid name.
    BadDeviceId = 7,
    /// A driver session number no real driver start could have.
    ImplausibleSession = 8,
    /// The pose computed from the sample (registration applied) was
    /// non-finite or outside the workspace: not published.
    BadOutput = 9,
    /// Stamps in a clock domain the fusion service cannot convert.
    ForeignClock = 10,
    /// A sensor index outside `0..32`.
    BadSensor = 11,
    /// A MARG sample the orientation filter skipped: not later than the
    /// previous one, after a gap too long to integrate, without a gyroscope,
    /// or with an absurd rate.
    ImuSkipped = 12,
    /// A sample without `t_sample` for a source that is aligned with
    /// another by sample time (an opto-inertial target's camera frames and
    /// IMU samples): its arrival time would mix two clocks' senses.
    NoSampleTime = 13,
}

impl RejectReason {
    /// The reason for a wire value; unknown values read as `None`.
    pub fn from_u32(v: u32) -> Self {
        const ALL: [RejectReason; 14] = [
            RejectReason::None,
            RejectReason::NonFinite,
            RejectReason::NotUnit,
            RejectReason::OutsideWorkspace,
            RejectReason::FutureStamp,
            RejectReason::OldStamp,
            RejectReason::UnknownKind,
            RejectReason::BadDeviceId,
            RejectReason::ImplausibleSession,
            RejectReason::BadOutput,
            RejectReason::ForeignClock,
            RejectReason::BadSensor,
            RejectReason::ImuSkipped,
            RejectReason::NoSampleTime,
        ];
        ALL.get(v as usize).copied().unwrap_or(RejectReason::None)
    }

    /// Short kebab-case name for tables and JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::NonFinite => "non-finite",
            Self::NotUnit => "non-unit-quaternion",
            Self::OutsideWorkspace => "outside-workspace",
            Self::FutureStamp => "future-stamp",
            Self::OldStamp => "old-stamp",
            Self::UnknownKind => "unknown-kind",
            Self::BadDeviceId => "bad-device-id",
            Self::ImplausibleSession => "implausible-session",
            Self::BadOutput => "bad-output",
            Self::ForeignClock => "foreign-clock",
            Self::BadSensor => "bad-sensor",
            Self::ImuSkipped => "imu-sample-skipped",
            Self::NoSampleTime => "no-sample-time",
        }
    }
}

/// [`TargetStatus::flags`]: the target's sensor has never sent a sample
/// although its device is streaming (a station wired in the lab file that
/// does not exist or is unplugged).
pub const TARGET_SENSOR_SILENT: u32 = 1;
/// [`TargetStatus::flags`]: no registration is in force for the tracking
/// system of the target's device (raw tracker coordinates are published).
pub const TARGET_UNREGISTERED: u32 = 2;

/// Bytes of [`DriverReport::message`].
pub const REPORT_MESSAGE: usize = 400;

/// A driver's own word on how it is doing, on `<bus>/v1/driver/<device>`
/// (latest value, about every 250 ms): its newest warning or error, which
/// the fusion service cannot know (a VRPN server that has no such tracker,
/// a serial port that cannot be opened). Read by `trackbus status`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::DriverReport/v1")]
pub struct DriverReport {
    /// Device id.
    pub device: Name,
    /// Pid of the driver.
    pub pid: u32,
    /// Level of the newest problem: 0 none, 1 warning, 2 error.
    pub level: u32,
    /// When the report was made.
    pub t_nanos: u64,
    /// When the newest problem was logged (0: none).
    pub t_problem_nanos: u64,
    /// Warnings and errors logged since the driver started.
    pub problems: u64,
    /// The newest problem, UTF-8, NUL-padded (cut at a character boundary).
    pub message: [u8; REPORT_MESSAGE],
}

impl DriverReport {
    /// A report of `device` with no problem.
    pub fn new(device: Name) -> Self {
        Self {
            device,
            pid: 0,
            level: 0,
            t_nanos: 0,
            t_problem_nanos: 0,
            problems: 0,
            message: [0; REPORT_MESSAGE],
        }
    }

    /// Stores `text`, cut at a character boundary to fit.
    pub fn set_message(&mut self, text: &str) {
        let mut end = text.len().min(REPORT_MESSAGE);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.message = [0; REPORT_MESSAGE];
        self.message[..end].copy_from_slice(&text.as_bytes()[..end]);
    }

    /// The message (invalid UTF-8 from a foreign writer is replaced).
    pub fn message(&self) -> String {
        let end = self
            .message
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(REPORT_MESSAGE);
        String::from_utf8_lossy(&self.message[..end]).into_owned()
    }

    /// `warning`, `error`, or `none`.
    pub fn level_str(&self) -> &'static str {
        match self.level {
            1 => "warning",
            2 => "error",
            _ => "none",
        }
    }
}

/// What the fusion service knows about one device.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct DeviceStatus {
    /// Device id.
    pub device: Name,
    /// Pid of the newest driver process seen for the device; 0 if none.
    pub driver_pid: u32,
    /// [`DeviceState`] as stored.
    pub state: u32,
    /// Driver session currently accepted.
    pub session: u64,
    /// Sequence number of the newest accepted sample.
    pub last_seq: u64,
    /// When the newest sample arrived at the fusion service.
    pub t_last_nanos: u64,
    /// Samples received, all sessions.
    pub received: u64,
    /// Samples missing from sequence gaps (lost somewhere between the driver
    /// and the fusion service).
    pub dropped: u64,
    /// Samples received but refused: NaN, non-unit quaternion, unknown kind,
    /// outside the workspace, impossible stamps or sessions.
    pub rejected: u64,
    /// Samples from an older session after a newer one took over.
    pub superseded: u64,
    /// Driver sessions seen after the first (restarts and swaps).
    pub restarts: u32,
    /// Measured sample rate over the last second, Hz.
    pub rate_hz: f32,
    /// Rate the lab config or the driver announces, Hz; 0 if unknown.
    pub expected_rate_hz: f32,
    /// Bit `i` set when sensor `i` (< 32) has published.
    pub sensors: u32,
    /// p50 of driver publish → fusion in over the last second, ns.
    pub bus_p50_nanos: u64,
    /// 1 when the device is in the lab config, 0 when it just appeared.
    pub configured: u32,
    /// [`RejectReason`] of the newest refused sample (0: none refused).
    pub last_reject: u32,
}

impl DeviceStatus {
    /// The state.
    pub fn state(&self) -> DeviceState {
        DeviceState::from_u32(self.state)
    }

    /// Why the newest refused sample was refused.
    pub fn last_reject(&self) -> RejectReason {
        RejectReason::from_u32(self.last_reject)
    }
}

/// What the fusion service knows about one target.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct TargetStatus {
    /// Target name.
    pub target: Name,
    /// [`crate::PoseState`] as stored.
    pub state: u32,
    /// [`crate::Contributors`] bits of the newest pose.
    pub contributors: u32,
    /// `t_sample_nanos` of the newest pose.
    pub t_sample_nanos: u64,
    /// Poses published.
    pub poses: u64,
    /// Pose rate over the last second, Hz.
    pub rate_hz: f32,
    /// [`TARGET_SENSOR_SILENT`], [`TARGET_UNREGISTERED`] bits.
    pub flags: u32,
    /// Tracking system of the target's device (`system` in lab.toml, else
    /// the device id): the frame its registration maps to display coordinates.
    pub system: Name,
    /// Times the target went stale and then fresh again since the fusion
    /// service started (a lab's jitter: a healthy lab counts none).
    pub flaps: u32,
    /// Stale threshold in force, µs (the two-period rule, the floor and the
    /// hysteresis after a flap applied).
    pub stale_after_us: u32,
    /// Room for later fields; zero.
    pub reserved: [u32; 6],
}

/// Snapshot of the whole bus.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::BusStatus/v3")]
pub struct BusStatus {
    /// When the snapshot was taken.
    pub t_nanos: u64,
    /// Fusion session (changes when the fusion service restarts).
    pub fusion_session: u64,
    /// Generation of the registration in force: +1 on each accepted reload.
    pub registration_generation: u64,
    /// Registration reloads refused since start.
    pub registration_refused: u64,
    /// Raw samples received from devices not in the status table (table full).
    pub untracked_samples: u64,
    /// Raw samples refused before they could be counted for any device
    /// (a device id that is not a valid name).
    pub invalid_samples: u64,
    /// Devices not in the lab that stopped publishing and were removed from
    /// the table.
    pub expired_devices: u32,
    /// [`RejectReason`] of the newest sample counted in `invalid_samples`.
    pub last_invalid: u32,
    /// Pid of the fusion service.
    pub fusion_pid: u32,
    /// Wait strategy: 0 event, 1 spin, 2 spin-then-block.
    pub wait_strategy: u32,
    /// Used entries of `devices`.
    pub device_count: u32,
    /// Used entries of `targets`.
    pub target_count: u32,
    /// Devices.
    pub devices: [DeviceStatus; MAX_DEVICES],
    /// Targets.
    pub targets: [TargetStatus; MAX_TARGETS],
}

impl BusStatus {
    /// An empty snapshot.
    pub fn empty() -> Self {
        Self {
            t_nanos: 0,
            fusion_session: 0,
            registration_generation: 0,
            registration_refused: 0,
            untracked_samples: 0,
            invalid_samples: 0,
            expired_devices: 0,
            last_invalid: 0,
            fusion_pid: 0,
            wait_strategy: 0,
            device_count: 0,
            target_count: 0,
            devices: [DeviceStatus::default(); MAX_DEVICES],
            targets: [TargetStatus::default(); MAX_TARGETS],
        }
    }

    /// The used device entries.
    pub fn devices(&self) -> &[DeviceStatus] {
        let n = usize::try_from(self.device_count).unwrap_or(usize::MAX);
        &self.devices[..n.min(MAX_DEVICES)]
    }

    /// The used target entries.
    pub fn targets(&self) -> &[TargetStatus] {
        let n = usize::try_from(self.target_count).unwrap_or(usize::MAX);
        &self.targets[..n.min(MAX_TARGETS)]
    }
}

const _: () = assert!(core::mem::size_of::<DeviceStatus>() == 128);
const _: () = assert!(core::mem::size_of::<TargetStatus>() == 128);
const _: () =
    assert!(core::mem::size_of::<BusStatus>() == 72 + 128 * MAX_DEVICES + 128 * MAX_TARGETS);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn used_entries_are_bounded() {
        let mut s = BusStatus::empty();
        s.device_count = 3;
        s.target_count = 9999;
        assert_eq!(s.devices().len(), 3);
        assert_eq!(s.targets().len(), MAX_TARGETS);
    }

    #[test]
    fn device_state_round_trips() {
        for st in [
            DeviceState::Starting,
            DeviceState::Streaming,
            DeviceState::Stale,
            DeviceState::Gone,
            DeviceState::Disabled,
        ] {
            assert_eq!(DeviceState::from_u32(st as u32), st);
        }
        assert_eq!(DeviceState::from_u32(42), DeviceState::Unknown);
    }

    #[test]
    fn reject_reasons_round_trip() {
        for v in 0..14 {
            assert_eq!(RejectReason::from_u32(v) as u32, v);
        }
        assert_eq!(RejectReason::from_u32(999), RejectReason::None);
        assert_eq!(RejectReason::from_u32(3).as_str(), "outside-workspace");
    }
}
