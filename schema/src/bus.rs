//! Bus names and the names of every service on a bus.
//!
//! A bus is an iceoryx2 domain of its own (its own file prefix) and every
//! service on it is named `<bus>/v1/...`. The only way to build a service name
//! is through [`BusName`], so no process can disagree about them.

use core::fmt;

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, SemanticString, ServiceName};

use crate::name::{Name, NameError, validate_identifier};

/// Bus used when neither `--bus` nor `TRACKBUS_BUS` says otherwise.
pub const DEFAULT_BUS: &str = "trackbus";
/// Environment variable naming the bus.
pub const BUS_ENV: &str = "TRACKBUS_BUS";
/// Version of the shared-memory layout; part of every service name and type
/// name. Bump it whenever any payload or header changes.
pub const LAYOUT_VERSION: &str = "v1";

/// A validated bus name: 1..=32 bytes of `A-Z a-z 0-9 _ -`.
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct BusName(String);

impl BusName {
    /// Longest bus name in bytes.
    pub const MAX_LEN: usize = 32;

    /// A validated bus name.
    pub fn new(name: &str) -> Result<Self, NameError> {
        validate_identifier(name, Self::MAX_LEN)?;
        Ok(Self(name.to_owned()))
    }

    /// The name as given.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The iceoryx2 `global.prefix` of this bus: every file the bus creates in
    /// `/dev/shm` and in iceoryx2's root directory starts with it, so two buses
    /// never share a resource.
    pub fn file_prefix(&self) -> String {
        format!("tb_{}_", self.0)
    }

    /// The iceoryx2 configuration every process of this bus uses: the
    /// defaults with [`BusName::file_prefix`] as `global.prefix`. Built in
    /// code, so no process depends on (or warns about) a config file.
    pub fn iceoryx_config(&self) -> Config {
        let mut config = Config::default();
        // The prefix is `tb_` + a validated identifier + `_`: always a valid
        // file name, so the fallback is never taken.
        if let Ok(prefix) = FileName::new(self.file_prefix().as_bytes()) {
            config.global.prefix = prefix;
        }
        config
    }

    fn service(&self, rest: &str) -> Result<ServiceName, NameError> {
        let full = format!("{}/{LAYOUT_VERSION}/{rest}", self.0);
        // Every component was validated, and the longest possible name is far
        // below iceoryx2's 255-byte limit; a failure here is a schema bug.
        ServiceName::new(&full).map_err(|_| NameError::TooLong {
            len: full.len(),
            name: full,
            max: 255,
        })
    }

    /// `<bus>/v1/raw`: the queue every driver publishes raw samples into.
    pub fn raw_service(&self) -> Result<ServiceName, NameError> {
        self.service("raw")
    }

    /// `<bus>/v1/pose/<target>`: the latest pose of one target.
    pub fn pose_service(&self, target: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("pose/{}", checked(target)?))
    }

    /// `<bus>/v1/pose/<target>/unfiltered`: the latest pose of a target with
    /// a smoothing filter, before the filter (same payload and header as the
    /// pose service), so an evaluation can compare before and after.
    pub fn unfiltered_pose_service(&self, target: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("pose/{}/unfiltered", checked(target)?))
    }

    /// `<bus>/v1/slot/<target>`: the latest-value slot of one target (see
    /// [`crate::slot`]).
    pub fn pose_slot_service(&self, target: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("slot/{}", checked(target)?))
    }

    /// `<bus>/v1/poses`: every pose of every target, in order, for recorders
    /// and the latency tool.
    pub fn pose_stream_service(&self) -> Result<ServiceName, NameError> {
        self.service("poses")
    }

    /// `<bus>/v1/status`: the latest [`crate::BusStatus`] snapshot.
    pub fn status_service(&self) -> Result<ServiceName, NameError> {
        self.service("status")
    }

    /// `<bus>/v1/fusion`: an event service whose single notifier slot the
    /// running fusion service holds, so a second one on the bus is refused
    /// (and a crashed one's slot is freed by iceoryx2's dead-node cleanup).
    pub fn fusion_owner_service(&self) -> Result<ServiceName, NameError> {
        self.service("fusion")
    }

    /// `<bus>/v1/frames/<renderer>`: the frame reports of one renderer.
    pub fn frames_service(&self, renderer: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("frames/{}", checked(renderer)?))
    }

    /// The prefix of every frames service of this bus, `<bus>/v1/frames/`.
    pub fn frames_prefix(&self) -> String {
        format!("{}/{LAYOUT_VERSION}/frames/", self.0)
    }

    /// `<bus>/v1/bridge/<name>`: the latest [`crate::BridgeStatus`] of one
    /// cross-host bridge.
    pub fn bridge_status_service(&self, name: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("bridge/{}", checked(name)?))
    }

    /// The prefix of every bridge status service of this bus,
    /// `<bus>/v1/bridge/`.
    pub fn bridge_prefix(&self) -> String {
        format!("{}/{LAYOUT_VERSION}/bridge/", self.0)
    }

    /// `<bus>/v1/import/<target>`: an event service whose single notifier
    /// slot the bridge importing `target` holds, so a second bridge
    /// importing the same target is refused (a crashed holder's slot is
    /// freed by iceoryx2's dead-node cleanup).
    pub fn import_owner_service(&self, target: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("import/{}", checked(target)?))
    }

    /// `<bus>/v1/driver/<device>`: the latest [`crate::DriverReport`] of a
    /// device's driver (its newest warning or error).
    pub fn driver_report_service(&self, device: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("driver/{}", checked(device)?))
    }

    /// `<bus>/v1/truth/<device>`: ground truth published by a simulated device.
    pub fn truth_service(&self, device: &Name) -> Result<ServiceName, NameError> {
        self.service(&format!("truth/{}", checked(device)?))
    }
}

fn checked(name: &Name) -> Result<&str, NameError> {
    let s = name.as_str();
    if s.is_empty() {
        Err(NameError::Empty)
    } else {
        Ok(s)
    }
}

impl fmt::Debug for BusName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "BusName({:?})", self.0)
    }
}

impl fmt::Display for BusName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl core::str::FromStr for BusName {
    type Err = NameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        BusName::new(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_are_versioned_under_the_bus() {
        let bus = BusName::new("lab-1").unwrap();
        let head = Name::new("head").unwrap();
        assert_eq!(bus.raw_service().unwrap().as_str(), "lab-1/v1/raw");
        assert_eq!(
            bus.pose_service(&head).unwrap().as_str(),
            "lab-1/v1/pose/head"
        );
        assert_eq!(
            bus.pose_stream_service().unwrap().as_str(),
            "lab-1/v1/poses"
        );
        assert_eq!(bus.status_service().unwrap().as_str(), "lab-1/v1/status");
        assert_eq!(
            bus.truth_service(&head).unwrap().as_str(),
            "lab-1/v1/truth/head"
        );
        assert_eq!(bus.file_prefix(), "tb_lab-1_");
    }

    #[test]
    fn bus_names_are_validated() {
        assert!(BusName::new("a/b").is_err());
        assert!(BusName::new("").is_err());
        assert!(BusName::new(&"b".repeat(33)).is_err());
        assert!(BusName::new(&"b".repeat(32)).is_ok());
    }

    #[test]
    fn empty_target_is_refused() {
        let bus = BusName::new("x").unwrap();
        assert_eq!(bus.pose_service(&Name::EMPTY), Err(NameError::Empty));
    }
}
