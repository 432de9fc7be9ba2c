//! The trackbus fusion service.
//!
//! One process per bus. It creates the bus's services with the QoS the lab
//! needs, takes raw samples of every driver off `<bus>/v1/raw`, checks them
//! (finite values, unit quaternions), applies the registration of their
//! tracking system and the target offset (`X_reg = M · X · O`, seed 000
//! eq. 1 and 9), estimates velocities, and publishes the latest pose of each
//! target on `<bus>/v1/pose/<target>` plus every pose on `<bus>/v1/poses`.
//! It marks targets stale when their samples stop, counts sequence gaps and
//! refused samples per device, publishes the bus status, reloads
//! `registration.toml` when it changes, and sweeps dead processes' resources.

pub mod anticipate;
pub mod devices;
pub mod inertial;
pub mod opto;
pub mod reload;
pub mod service;
pub mod slot;
pub mod targets;

pub use service::{Fusion, FusionError, FusionSettings};
