//! Registration of tracking systems to the display.
//!
//! - [`file`](mod@file): `registration.toml`, the result of a registration: per
//!   tracking system the 4×4 `display_from_tracker` matrix `M`, per target the
//!   mount offset `O`, the interocular distance, and how and when each was
//!   captured. Read with validation, written atomically.
//! - [`solve`]: the solvers that produce it (seed 000 registration by example,
//!   averaged captures, multi-point fits, seed 002 hand-eye `A·X = Z·B`).

pub mod file;
pub mod solve;

pub use file::{
    LoadError, Registration, SaveError, SystemRegistration, TargetRegistration, TransformError,
};
