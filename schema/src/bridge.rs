//! What a cross-host bridge (`trackbus bridge`) publishes about itself on
//! `<bus>/v1/bridge/<name>` (latest value, about every 200 ms): its peers'
//! clock offsets with their uncertainty, the targets it imports or exports,
//! and what it counted and dropped. Read by `trackbus status`.

use iceoryx2::prelude::ZeroCopySend;

use crate::name::Name;

/// Most peers (other bridges) one snapshot describes.
pub const MAX_BRIDGE_PEERS: usize = 8;
/// Most targets one snapshot describes.
pub const MAX_BRIDGE_TARGETS: usize = 64;

/// [`BridgeStatus::role`]: exports poses and status, takes remote drivers'
/// raw samples into the local raw queue (the tracking host).
pub const BRIDGE_ROLE_TRACKING: u32 = 1;
/// [`BridgeStatus::role`]: imports poses, sends local drivers' raw samples to
/// the tracking host (a render node).
pub const BRIDGE_ROLE_RENDER: u32 = 2;

/// [`BridgedTarget::state`]: exported to the network.
pub const BRIDGED_EXPORTING: u32 = 1;
/// [`BridgedTarget::state`]: imported and published on this bus.
pub const BRIDGED_IMPORTING: u32 = 2;
/// [`BridgedTarget::state`]: refused — another bridge (or the local fusion
/// service) already publishes this target on this bus.
pub const BRIDGED_REFUSED: u32 = 3;
/// [`BridgedTarget::state`]: wanted but nothing arrived yet.
pub const BRIDGED_WAITING: u32 = 4;

/// The clock of one peer bridge as this bridge estimates it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct PeerClock {
    /// The peer's host name.
    pub host: Name,
    /// The peer's [`crate::ClockDomain`] (never 0).
    pub domain: u32,
    /// 1 once an estimate exists.
    pub synced: u32,
    /// Peer clock minus this host's clock, ns.
    pub offset_nanos: i64,
    /// Half the round trip of the exchange the estimate comes from: the true
    /// offset lies within `offset ± uncertainty` (plus drift since), ns.
    pub uncertainty_nanos: u64,
    /// Round trip of the newest exchange, ns.
    pub rtt_nanos: u64,
    /// Clock exchanges answered.
    pub exchanges: u64,
    /// When the newest message of this peer arrived (this host's clock).
    pub t_last_nanos: u64,
    /// Bridge session of the peer (changes when it restarts).
    pub session: u64,
}

/// One target a bridge carries.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct BridgedTarget {
    /// Target name.
    pub target: Name,
    /// `BRIDGED_*`.
    pub state: u32,
    /// Domain of the peer it comes from (importing), 0 when exporting.
    pub domain: u32,
    /// Poses carried.
    pub poses: u64,
    /// When the newest was carried (this host's clock).
    pub t_last_nanos: u64,
    /// Newest network hop (bridge out → bridge in), ns; importing only.
    pub hop_nanos: u64,
    /// Poses of a second origin dropped while the first one is live.
    pub other_origin: u64,
}

/// Snapshot of one bridge.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::BridgeStatus/v2")]
pub struct BridgeStatus {
    /// When the snapshot was taken.
    pub t_nanos: u64,
    /// This bridge's session (changes when it restarts).
    pub session: u64,
    /// Messages received from the network and used.
    pub received: u64,
    /// Messages sent to the network.
    pub sent: u64,
    /// Messages that were not well-formed (size, magic, version, kind).
    pub malformed: u64,
    /// Well-formed messages refused: bad names, non-finite or absurd values,
    /// implausible stamps, devices or targets not configured, own messages.
    pub refused: u64,
    /// Messages dropped because the sender's clock offset is not known yet.
    pub unsynced: u64,
    /// Samples or poses that could not be published on this bus.
    pub publish_errors: u64,
    /// Raw samples taken into this bus's raw queue (remote drivers).
    pub raw_in: u64,
    /// Raw samples sent to the network (local drivers).
    pub raw_out: u64,
    /// Pid of the bridge.
    pub pid: u32,
    /// `BRIDGE_ROLE_*`.
    pub role: u32,
    /// This bridge's [`crate::ClockDomain`].
    pub domain: u32,
    /// Used entries of `peers`.
    pub peer_count: u32,
    /// Used entries of `targets`.
    pub target_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Peers.
    pub peers: [PeerClock; MAX_BRIDGE_PEERS],
    /// Targets.
    pub targets: [BridgedTarget; MAX_BRIDGE_TARGETS],
    /// Where poses were lost (importing): pose messages missing from a
    /// peer's message sequence — dropped between the two bridges (zenoh or
    /// the link).
    pub lost_network: u64,
    /// Poses that arrived but could not be put on this bus's pose stream
    /// `<bus>/v1/poses` (no sample to loan).
    pub lost_stream: u64,
    /// Exporting: poses the local pose stream dropped before this bridge
    /// read them (gaps in a target's pose sequence).
    pub lost_local: u64,
}

const _: () = assert!(core::mem::size_of::<PeerClock>() == 88);
const _: () = assert!(core::mem::size_of::<BridgedTarget>() == 72);
const _: () = assert!(
    core::mem::size_of::<BridgeStatus>()
        == 104 + 88 * MAX_BRIDGE_PEERS + 72 * MAX_BRIDGE_TARGETS + 24
);

impl BridgeStatus {
    /// An empty snapshot.
    pub fn empty() -> Self {
        Self {
            t_nanos: 0,
            session: 0,
            received: 0,
            sent: 0,
            malformed: 0,
            refused: 0,
            unsynced: 0,
            publish_errors: 0,
            raw_in: 0,
            raw_out: 0,
            pid: 0,
            role: 0,
            domain: 0,
            peer_count: 0,
            target_count: 0,
            reserved: 0,
            peers: [PeerClock::default(); MAX_BRIDGE_PEERS],
            targets: [BridgedTarget::default(); MAX_BRIDGE_TARGETS],
            lost_network: 0,
            lost_stream: 0,
            lost_local: 0,
        }
    }

    /// The used peer entries.
    pub fn peers(&self) -> &[PeerClock] {
        let n = usize::try_from(self.peer_count).unwrap_or(usize::MAX);
        &self.peers[..n.min(MAX_BRIDGE_PEERS)]
    }

    /// The used target entries.
    pub fn targets(&self) -> &[BridgedTarget] {
        let n = usize::try_from(self.target_count).unwrap_or(usize::MAX);
        &self.targets[..n.min(MAX_BRIDGE_TARGETS)]
    }

    /// Lower-case name of the role.
    pub fn role_str(&self) -> &'static str {
        match self.role {
            BRIDGE_ROLE_TRACKING => "tracking",
            BRIDGE_ROLE_RENDER => "render",
            _ => "unknown",
        }
    }
}

/// Lower-case name of a `BRIDGED_*` state.
pub fn bridged_state_str(state: u32) -> &'static str {
    match state {
        BRIDGED_EXPORTING => "exporting",
        BRIDGED_IMPORTING => "importing",
        BRIDGED_REFUSED => "refused",
        BRIDGED_WAITING => "waiting",
        _ => "unknown",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn used_entries_are_bounded() {
        let mut s = BridgeStatus::empty();
        s.peer_count = 2;
        s.target_count = 1000;
        assert_eq!(s.peers().len(), 2);
        assert_eq!(s.targets().len(), MAX_BRIDGE_TARGETS);
        assert_eq!(bridged_state_str(BRIDGED_REFUSED), "refused");
    }
}
