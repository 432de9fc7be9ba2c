//! The shared-memory contract of the trackbus.
//!
//! Every process on a bus (drivers, the fusion service, renderers, tools)
//! links this crate and nothing else decides the layout of what crosses
//! shared memory. All payloads are `#[repr(C)]`, `Copy`, fixed-size and
//! [`iceoryx2::prelude::ZeroCopySend`], carry a versioned type name
//! (`trackbus::<Type>/v1`) and a compile-time size assertion.
//!
//! Units and conventions:
//! - metres, radians, metres per second, radians per second;
//! - stamps are `u64` nanoseconds of `CLOCK_MONOTONIC`, read by [`now_nanos`];
//! - quaternions are stored `[w, x, y, z]` (field names end in `wxyz`),
//!   Hamilton convention, unit norm;
//! - raw samples are in the tracker's own frame; poses are in the display
//!   frame: origin at the screen centre, x right, y up, z out of the screen.
//!
//! Services on bus `B` (built only by [`BusName`]):
//!
//! | service | pattern | payload |
//! |---|---|---|
//! | `B/v1/raw` | pub-sub queue, one publisher per driver | [`RawHeader`] + [`RawSample`] |
//! | `B/v1/pose/<target>` | pub-sub latest value (+ event) | [`PoseHeader`] + [`Pose`] |
//! | `B/v1/slot/<target>` | pub-sub, one sample sent once and rewritten in place (seqlock) | [`PoseSlot`] |
//! | `B/v1/poses` | pub-sub queue of every pose (+ event) | [`PoseHeader`] + [`Pose`] |
//! | `B/v1/status` | pub-sub latest value | [`BusStatus`] |
//! | `B/v1/frames/<renderer>` | pub-sub queue, one per renderer | [`FrameReport`] |
//! | `B/v1/bridge/<name>` | pub-sub latest value | [`BridgeStatus`] |
//! | `B/v1/truth/<device>` | pub-sub queue (simulated devices only) | [`RawHeader`] + [`RawSample`] |

pub mod bridge;
pub mod bus;
pub mod clock;
pub mod convert;
pub mod explain;
pub mod frame;
pub mod name;
pub mod pose;
pub mod raw;
pub mod slot;
pub mod status;

pub use bridge::{
    BRIDGE_ROLE_RENDER, BRIDGE_ROLE_TRACKING, BRIDGED_EXPORTING, BRIDGED_IMPORTING,
    BRIDGED_REFUSED, BRIDGED_WAITING, BridgeStatus, BridgedTarget, MAX_BRIDGE_PEERS,
    MAX_BRIDGE_TARGETS, PeerClock,
};
pub use bus::{BUS_ENV, BusName, DEFAULT_BUS, LAYOUT_VERSION};
pub use clock::{ClockDomain, elapsed_nanos, now_nanos};
pub use convert::{InvalidMeasurement, UNIT_QUATERNION_TOLERANCE};
pub use frame::{FRAME_PHOTON_MEASURED, FRAME_PREDICTED, FrameReport};
pub use name::{Name, NameError};
pub use pose::{Contributors, MAX_POSE_SOURCES, Pose, PoseHeader, PoseState, SourceRef};
pub use raw::{
    Blob, Blobs, Lighthouse, LighthouseHit, MAX_BLOBS, MAX_LIGHTHOUSE_HITS, Marg, Measurement,
    MeasurementKind, Orientation, Pose6, Position3, RawHeader, RawSample, UnknownKind,
};
pub use slot::{PoseSlot, SlotRead};
pub use status::{
    BusStatus, DeviceState, DeviceStatus, DriverReport, MAX_DEVICES, MAX_TARGETS, REPORT_MESSAGE,
    RejectReason, TARGET_SENSOR_SILENT, TARGET_UNREGISTERED, TargetStatus,
};
