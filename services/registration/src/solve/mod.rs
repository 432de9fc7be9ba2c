//! Solvers that produce a registration: pure functions over `nalgebra` f64
//! types, all in metres, display frame (origin at the screen centre, x right,
//! y up, z out of the screen towards the viewer), Hamilton quaternions.
//!
//! - [`known_point`]: the known point and `K` (seed 000 eq. 6); lengths with units.
//! - [`basic`]: `M = K · C⁻¹` (seed 000 eq. 1–5).
//! - [`glasses`]: mount offset `O`, head pose `H`, eyes (seed 000 eq. 7–21).
//! - [`capture`]: averaged capture windows, refused when the sensor moved.
//! - [`multipoint`]: least-squares fits of several known points (Kabsch,
//!   Umeyama), optionally with the aligned orientations.
//! - [`hand_eye`]: two tracking systems, `A_i · X = Z · B_i` (seed 002 eq. 20–21).
//! - [`time_offset`]: the clock skew between two pose streams, by
//!   cross-correlating angular speed.

pub mod basic;
pub mod capture;
pub mod glasses;
pub mod hand_eye;
pub mod known_point;
pub mod multipoint;
pub mod time_offset;
mod util;

pub use basic::{
    BasicError, basic_registration, basic_registration_from_matrix, capture_from_matrix,
    register_sample,
};
pub use capture::{
    Capture, CaptureError, CaptureLimits, TimedPose, average_capture, average_rotation,
};
pub use glasses::{
    Eyes, EyesError, GlassesError, SystemAndGlasses, decompose, eyes, head_pose, mount_offset,
    mount_offset_eq9, register_system_and_glasses,
};
pub use hand_eye::{
    HandEye, HandEyeError, HandEyeOptions, HandEyePair, MotionCheck, check_motions, solve_hand_eye,
};
pub use known_point::{KnownPoint, KnownPointError, Length, LengthError, parse_length_m};
pub use multipoint::{
    FitError, FitWarning, PointFit, PointFitOptions, PointPair, PoseFit, PoseFitOptions, PosePair,
    fit_points, fit_poses,
};
pub use time_offset::{
    Stream, TimeOffset, TimeOffsetError, TimeOffsetOptions, angular_speed, estimate_time_offset,
    pair_streams, pose_at,
};
