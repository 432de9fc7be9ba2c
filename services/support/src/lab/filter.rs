//! Per-target filter settings in `lab.toml`: the Madgwick orientation filter
//! of a target fed by a MARG IMU, and the smoothing filter any target can
//! have.
//!
//! ```toml
//! [targets.hand]
//! device = "imu"                      # a MARG device (driver marg, or sim with [imu])
//! madgwick = { beta = 0.1, zeta = 0.0, initial = "accel-mag" }
//! filter = { kind = "moving-average", window = 8 }
//! # filter = { kind = "one-euro", min_cutoff_hz = 1.0, beta = 0.5, d_cutoff_hz = 1.0 }
//! ```
//!
//! See `docs/filters.md` for what each number does and how to choose it.

use serde::{Deserialize, Serialize};

/// How the Madgwick estimate starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitialAlignment {
    /// The identity (Madgwick's report, the `ahrs` package): the estimate
    /// converges in the first seconds at a rate set by `beta`.
    #[default]
    Identity,
    /// The orientation of the first accelerometer (+ magnetometer) reading:
    /// right from the first pose.
    AccelMag,
}

/// `madgwick = { ... }` of a target on a MARG device.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MadgwickOptions {
    /// β, rad/s: how hard gravity and the magnetometer pull the estimate
    /// (more = faster convergence and less drift, more noise).
    #[serde(default = "default_beta")]
    pub beta: f64,
    /// ζ, rad/s²: gyroscope bias drift compensation (0 = off).
    #[serde(default)]
    pub zeta: f64,
    /// Where the estimate starts.
    #[serde(default)]
    pub initial: InitialAlignment,
    /// Use the magnetometer (false: IMU update only; heading then drifts).
    #[serde(default = "default_true")]
    pub use_mag: bool,
    /// A gap between samples longer than this is not integrated, ms.
    #[serde(default = "default_max_gap_ms")]
    pub max_gap_ms: u64,
}

fn default_beta() -> f64 {
    0.1
}
fn default_true() -> bool {
    true
}
fn default_max_gap_ms() -> u64 {
    1000
}

impl Default for MadgwickOptions {
    fn default() -> Self {
        Self {
            beta: default_beta(),
            zeta: 0.0,
            initial: InitialAlignment::default(),
            use_mag: true,
            max_gap_ms: default_max_gap_ms(),
        }
    }
}

impl MadgwickOptions {
    /// Problems with the numbers, for the user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if !(self.beta.is_finite() && (0.0..=10.0).contains(&self.beta)) {
            out.push(format!(
                "madgwick.beta = {} must be between 0 and 10 rad/s (0.033 to 0.1 are usual)",
                self.beta
            ));
        }
        if !(self.zeta.is_finite() && (0.0..=10.0).contains(&self.zeta)) {
            out.push(format!(
                "madgwick.zeta = {} must be between 0 and 10 (0 turns bias compensation off)",
                self.zeta
            ));
        }
        if !(1..=60_000).contains(&self.max_gap_ms) {
            out.push(format!(
                "madgwick.max_gap_ms = {} must be between 1 and 60000",
                self.max_gap_ms
            ));
        }
        out
    }
}

/// `filter = { kind = ..., ... }`: smoothing of a target's poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum FilterOptions {
    /// Seed 001's rectangular moving average (eq. 9) over the last
    /// `window` poses; adds (window − 1)/2 sample periods of lag.
    MovingAverage {
        /// M, poses averaged (1 to 1000).
        window: usize,
    },
    /// The One-Euro filter: little jitter at rest, little lag in motion.
    OneEuro {
        /// Cutoff at rest, Hz.
        #[serde(alias = "min_cutoff")]
        min_cutoff_hz: f64,
        /// Cutoff increase per m/s of speed, Hz·s/m.
        #[serde(default)]
        beta: f64,
        /// Cutoff of the speed estimate, Hz.
        #[serde(default = "default_d_cutoff", alias = "d_cutoff")]
        d_cutoff_hz: f64,
        /// Cutoff at rest for the orientation, Hz (default: `min_cutoff_hz`).
        #[serde(default)]
        min_cutoff_rot_hz: Option<f64>,
        /// Cutoff increase per rad/s for the orientation (default: `beta`).
        #[serde(default)]
        beta_rot: Option<f64>,
    },
}

fn default_d_cutoff() -> f64 {
    1.0
}

impl FilterOptions {
    /// Short description for `trackbus up --check` and logs.
    pub fn describe(&self) -> String {
        match self {
            Self::MovingAverage { window } => format!("moving-average window {window}"),
            Self::OneEuro {
                min_cutoff_hz,
                beta,
                d_cutoff_hz,
                ..
            } => format!(
                "one-euro min_cutoff {min_cutoff_hz} Hz, beta {beta}, d_cutoff {d_cutoff_hz} Hz"
            ),
        }
    }

    /// Problems with the numbers, for the user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        match self {
            Self::MovingAverage { window } => {
                if !(1..=1000).contains(window) {
                    out.push(format!(
                        "filter.window = {window} must be between 1 and 1000 poses"
                    ));
                }
            }
            Self::OneEuro {
                min_cutoff_hz,
                beta,
                d_cutoff_hz,
                min_cutoff_rot_hz,
                beta_rot,
            } => {
                for (name, v, positive) in [
                    ("min_cutoff_hz", Some(*min_cutoff_hz), true),
                    ("d_cutoff_hz", Some(*d_cutoff_hz), true),
                    ("min_cutoff_rot_hz", *min_cutoff_rot_hz, true),
                    ("beta", Some(*beta), false),
                    ("beta_rot", *beta_rot, false),
                ] {
                    let Some(v) = v else { continue };
                    let ok = v.is_finite() && (0.0..=1e6).contains(&v) && !(positive && v == 0.0);
                    if !ok {
                        out.push(format!(
                            "filter.{name} = {v} must be {}",
                            if positive {
                                "a number > 0 (Hz)"
                            } else {
                                "a number >= 0"
                            }
                        ));
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct T {
        filter: FilterOptions,
        #[serde(default)]
        madgwick: MadgwickOptions,
    }

    #[test]
    fn both_kinds_parse_and_unknown_keys_are_refused() {
        let t: T = toml::from_str("filter = { kind = \"moving-average\", window = 8 }").unwrap();
        assert_eq!(t.filter, FilterOptions::MovingAverage { window: 8 });
        assert_eq!(t.madgwick, MadgwickOptions::default());
        let t: T = toml::from_str(
            "filter = { kind = \"one-euro\", min_cutoff = 1.5, beta = 0.2 }\nmadgwick = { beta = 0.05, zeta = 0.01, initial = \"accel-mag\" }",
        )
        .unwrap();
        assert!(matches!(
            t.filter,
            FilterOptions::OneEuro { min_cutoff_hz, d_cutoff_hz, .. } if min_cutoff_hz == 1.5 && d_cutoff_hz == 1.0
        ));
        assert_eq!(t.madgwick.initial, InitialAlignment::AccelMag);
        for bad in [
            "filter = { kind = \"moving-average\", window = 8, size = 2 }",
            "filter = { kind = \"median\", window = 8 }",
            "filter = { window = 8 }",
            "filter = { kind = \"moving-average\" }",
            "filter = { kind = \"moving-average\", window = 4 }\nmadgwick = { gain = 1 }",
        ] {
            assert!(toml::from_str::<T>(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn out_of_range_numbers_are_problems() {
        assert!(
            !FilterOptions::MovingAverage { window: 0 }
                .problems()
                .is_empty()
        );
        assert!(
            FilterOptions::MovingAverage { window: 5 }
                .problems()
                .is_empty()
        );
        let e = FilterOptions::OneEuro {
            min_cutoff_hz: 0.0,
            beta: -1.0,
            d_cutoff_hz: 1.0,
            min_cutoff_rot_hz: Some(f64::NAN),
            beta_rot: None,
        };
        assert_eq!(e.problems().len(), 3);
        let m = MadgwickOptions {
            beta: f64::NAN,
            zeta: -1.0,
            max_gap_ms: 0,
            ..MadgwickOptions::default()
        };
        assert_eq!(m.problems().len(), 3);
    }
}
