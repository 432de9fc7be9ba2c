//! The Lighthouse driver of trackbus: sweep timings from a serial timing
//! board (or a simulated base station) become sweep angles (seed 002
//! eq. 5-6) and the pose of a rigid body of photodiodes (eq. 7-19, Newton's
//! method on the law-of-cosines system, least-squares refinement with more
//! than three photodiodes), published as a 6-DOF raw pose like any tracker.
//!
//! - [`wire`]: the timing board's framed, CRC-checked serial protocol;
//! - [`sweep`]: frames → sweeps → the angle sets a solve is due on, the
//!   board clock;
//! - [`angles`]: eq. 5-6 with an explicit sweep start, eq. 14-16 and the
//!   two-plane model;
//! - [`solve`]: eq. 10-19 and the choice among their solutions;
//! - [`pipeline`]: the path every source shares;
//! - [`station`]: the simulated base station;
//! - [`offline`]: `trackbus-lighthouse solve` on CSV files;
//! - [`layout`]: photodiode layouts from lab.toml or a layout file.
//!
//! docs/lighthouse.md has the wire format, the options and the conventions.

pub mod angles;
pub mod driver;
pub mod layout;
pub mod offline;
pub mod pipeline;
pub mod solve;
pub mod station;
pub mod sweep;
pub mod wire;

/// Bits of `RawSample::device_status` of the samples this driver publishes.
///
/// The low byte is a count: on a pose sample, the photodiodes it was solved
/// from; on a hits sample, the hits of that sweep.
pub mod status {
    /// Mask of the count in the low byte.
    pub const COUNT_MASK: u32 = 0xFF;
    /// Pose: more than one solution fitted and nothing told them apart
    /// (three photodiodes, no recent previous pose).
    pub const AMBIGUOUS: u32 = 1 << 8;
    /// Pose: refined by least squares over more than three photodiodes.
    pub const REFINED: u32 = 1 << 9;
    /// Hits: the sweep was vertical (clear: horizontal).
    pub const VERTICAL: u32 = 1 << 12;
    /// Hits: a pose was published from this sweep.
    pub const POSE: u32 = 1 << 13;
    /// Hits: a solve was due and too few photodiodes had both angles.
    pub const TOO_FEW_PHOTODIODES: u32 = 1 << 16;
    /// Hits: a photodiode's angles were outside the field of view.
    pub const OUT_OF_VIEW: u32 = 1 << 17;
    /// Hits: the law-of-cosines system had no solution in front.
    pub const NO_SOLUTION: u32 = 1 << 18;
    /// Hits: the best pose's residual exceeded `max_residual_deg`.
    pub const RESIDUAL_TOO_HIGH: u32 = 1 << 19;
    /// Hits: the sweep held more hits than one sample carries (16); the
    /// rest are not in the sample (they were used for the pose).
    pub const HITS_TRUNCATED: u32 = 1 << 20;
}
