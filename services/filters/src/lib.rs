//! Filters shared by the fusion service and the `trackbus` command:
//!
//! - [`madgwick`]: Madgwick's MARG/IMU gradient-descent orientation filter
//!   with gyroscope bias drift compensation (β, ζ), the conventions of
//!   DESIGN.md (NWU, accel +1 g up, sensor → earth quaternion);
//! - [`smooth`]: pose smoothing — seed 001's moving average (eq. 9) and the
//!   One-Euro filter, for positions and on the sphere for orientations, each
//!   with the lag it adds;
//! - [`generate`]: a SIMULATED MARG IMU with known true orientation (bias,
//!   noise, a dipped magnetic field, magnetometer dropouts) for tests and
//!   for the simulated IMU of `trackbus-sim`;
//! - [`csv`]: the offline `t,gx,gy,gz,ax,ay,az,mx,my,mz` → `t,qw,qx,qy,qz`
//!   run of the same filter behind `trackbus filter madgwick`;
//! - [`opto`]: seed 001's opto-inertial position (eq. 1–3, pinhole option),
//!   z-crosstalk fit (eq. 4–7) and optical yaw (eq. 8);
//! - [`quat`]: the quaternion helpers they share.

pub mod csv;
pub mod generate;
pub mod madgwick;
pub mod opto;
pub mod quat;
pub mod smooth;

pub use madgwick::{ImuReading, Initial, Madgwick, MadgwickConfig, Skip, Update};
pub use smooth::{OneEuroConfig, PoseSmoother, Smoothed, SmootherConfig};
