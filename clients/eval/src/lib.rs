//! Evaluation of trackers (seeds 001 and 002): trueness, precision, RMSE,
//! jitter, tracking volume, rate and latency, with tables and plots.
//!
//! Everything works on a [`Capture`]: time series of poses with their
//! stamps ([`Series`]), the ground truth, and the raw samples' times,
//! collected from the live bus ([`live::collect`]) or read from a
//! recording. `trackbus eval` is the command around it.
//!
//! - [`stats`]: trueness and precision (ISO 5725, seed 002 Table 1), RMSE
//!   around the mean (seed 001 eq. 10), jitter;
//! - [`align`]: time alignment with a reference by interpolation (slerp
//!   for orientation), and the hand-eye comparison of two tracking systems;
//! - [`hull`]: the convex-hull tracking volume (seed 002 section 7.6);
//! - [`rate`]: update rate and its jitter;
//! - [`latency`]: the per-stage latency of poses from their stamps;
//! - [`plot`]: SVG and PNG plots; [`report`]: tables and JSON.

pub mod align;
pub mod evaluate;
pub mod hull;
pub mod latency;
pub mod live;
pub mod plot;
pub mod rate;
pub mod recorded;
pub mod report;
pub mod series;
pub mod stats;

pub use series::{Capture, PoseSample, Series, Stamps};
