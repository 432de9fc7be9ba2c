//! `[targets.<name>.optical]`: a target fed by a MARG device (`device`) and
//! an IR blob camera (`camera`), fused by seed 001's opto-inertial method
//! (`trackbus_filters::opto`, docs/opto.md).
//!
//! ```toml
//! [targets.hand]
//! device = "imu"                  # the MARG device: orientation
//! [targets.hand.optical]
//! camera = "cam"                  # the blob camera device: position, yaw
//! led_spacing_m = 0.06
//! model = "scale"                 # or "pinhole" with [..optical.pinhole]
//! [targets.hand.optical.scale]    # eq. 1–3 factors
//! cx = 0.0022
//! cy = -0.0022                   # image v grows downwards: world −y
//! cz = 0.0235
//! principal = [160.0, 120.0]
//! z_offset_m = -0.5
//! [targets.hand.optical.crosstalk]  # eq. 7 slopes
//! mx = 0.0
//! my = 0.0
//! ```
//!
//! `scale` is the default: it is the paper's model and needs only a ruler
//! and a grid to calibrate, no camera intrinsics. The default factors fit a
//! PS3 Eye (f ≈ 300 px at 320×240) ~65 cm above a hand with LEDs 6 cm apart.

use serde::{Deserialize, Serialize};

/// Which camera model turns the centroids into a position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OpticalModel {
    /// The paper's linear factors (eq. 1–3).
    #[default]
    Scale,
    /// A calibrated pinhole camera (`[..optical.pinhole]`).
    Pinhole,
}

/// Eq. 1–3 factors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScaleOptions {
    /// `C_x`, metres per pixel along u.
    pub cx: f64,
    /// `C_y`, metres per pixel along v.
    pub cy: f64,
    /// `C_z`, metres of height per pixel of LED distance.
    pub cz: f64,
    /// The pixel on the optical axis.
    pub principal: [f64; 2],
    /// Added to the height, metres.
    pub z_offset_m: f64,
}

impl Default for ScaleOptions {
    fn default() -> Self {
        Self {
            cx: 0.0022,
            cy: -0.0022,
            cz: 0.0235,
            principal: [160.0, 120.0],
            z_offset_m: -0.5,
        }
    }
}

/// Pinhole intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PinholeOptions {
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
    /// Height of the camera above the workspace origin, metres.
    pub camera_height_m: f64,
}

/// Eq. 7 slopes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CrosstalkOptions {
    /// Metres of x per metre of z.
    pub mx: f64,
    /// Metres of y per metre of z.
    pub my: f64,
}

/// `[targets.<name>.optical]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpticalOptions {
    /// The blob camera device.
    pub camera: String,
    /// Distance between the two LEDs, metres.
    #[serde(default = "default_spacing")]
    pub led_spacing_m: f64,
    /// LED 1 → LED 2 direction in the IMU's frame.
    #[serde(default = "default_baseline")]
    pub baseline: [f64; 3],
    /// Camera model.
    #[serde(default)]
    pub model: OpticalModel,
    /// Eq. 1–3 factors (`model = "scale"`).
    #[serde(default)]
    pub scale: ScaleOptions,
    /// Intrinsics (`model = "pinhole"`).
    #[serde(default)]
    pub pinhole: Option<PinholeOptions>,
    /// Eq. 7 slopes (`trackbus calibrate crosstalk` would fit them).
    #[serde(default)]
    pub crosstalk: CrosstalkOptions,
    /// Share of the optical yaw error removed per frame, (0, 1].
    #[serde(default = "default_gain")]
    pub yaw_gain: f64,
    /// Image yaw of the LED baseline at body yaw 0, degrees.
    #[serde(default)]
    pub yaw_offset_deg: f64,
    /// Without a two-LED frame for this long the target is inertial-only, ms.
    #[serde(default = "default_occluded_ms")]
    pub occluded_after_ms: u64,
}

fn default_spacing() -> f64 {
    0.06
}
fn default_baseline() -> [f64; 3] {
    [1.0, 0.0, 0.0]
}
fn default_gain() -> f64 {
    0.3
}
fn default_occluded_ms() -> u64 {
    100
}

impl OpticalOptions {
    /// What is wrong with the settings, for `trackbus up --check`.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let fin = |v: f64| v.is_finite();
        if !(fin(self.led_spacing_m) && self.led_spacing_m > 0.0) {
            out.push(format!(
                "optical.led_spacing_m = {} must be more than 0",
                self.led_spacing_m
            ));
        }
        let b = self.baseline;
        if !b.iter().all(|v| fin(*v)) || b.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            out.push("optical.baseline must be a finite non-zero direction".into());
        }
        if !(fin(self.yaw_gain) && self.yaw_gain > 0.0 && self.yaw_gain <= 1.0) {
            out.push(format!(
                "optical.yaw_gain = {} must be more than 0 and at most 1",
                self.yaw_gain
            ));
        }
        if !fin(self.yaw_offset_deg) || !fin(self.crosstalk.mx) || !fin(self.crosstalk.my) {
            out.push("optical.yaw_offset_deg and optical.crosstalk must be finite".into());
        }
        match self.model {
            OpticalModel::Scale => {
                let s = &self.scale;
                if ![s.cx, s.cy, s.cz].iter().all(|v| fin(*v) && *v != 0.0)
                    || !s.principal.iter().all(|v| fin(*v))
                    || !fin(s.z_offset_m)
                {
                    out.push("optical.scale: cx, cy, cz must be finite and non-zero, principal and z_offset_m finite".into());
                }
            }
            OpticalModel::Pinhole => match &self.pinhole {
                None => out.push("optical.model = \"pinhole\" needs an [optical.pinhole] table (fx, fy, cx, cy, camera_height_m)".into()),
                Some(p) => {
                    let ok = fin(p.fx)
                        && p.fx > 0.0
                        && fin(p.fy)
                        && p.fy > 0.0
                        && [p.cx, p.cy, p.camera_height_m].iter().all(|v| fin(*v));
                    if !ok {
                        out.push("optical.pinhole: fx, fy must be more than 0 and cx, cy, camera_height_m finite".into());
                    }
                }
            },
        }
        out
    }
}
