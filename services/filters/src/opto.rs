//! Opto-inertial position and heading of seed 001 (Maereg et al. 2017):
//! a mono camera looking along the world z axis sees two IR LEDs on the
//! palm; an IMU gives the orientation.
//!
//! - eq. 1: `x_m = C_x·(u1+u2)/2`, `y_m = C_y·(v1+v2)/2` — position from the
//!   two centroids ([`ScaleModel`], with the principal point `u0, v0`
//!   subtracted so the origin is on the optical axis as in the paper's grid);
//! - eq. 2: `d = C_z·√((v2−v1)² + (u2−u1)²)` — depth from the pixel distance;
//! - eq. 3: `z_m = d / cos θ` — the distance corrected by the roll θ from the
//!   IMU ([`foreshortening`] gives `cos θ` for any orientation: the in-image
//!   share of the LED baseline);
//! - eq. 4–6: the least-squares line `f = m·x + b` ([`fit_line`]);
//! - eq. 7: the z-crosstalk correction `x_cal = x_m − m_x·z_m`,
//!   `y_cal = y_m − m_y·z_m` ([`Crosstalk`], fitted by [`fit_crosstalk`]);
//! - eq. 8: `yaw = atan2(v2−v1, u2−u1)` ([`optical_yaw`]), blended into the
//!   IMU heading by [`HeadingCorrector`].
//!
//! [`PinholeModel`] is the option for users who calibrated their camera
//! (intrinsics `f_x, f_y, c_x, c_y` and the LED spacing in metres): it
//! inverts the projection exactly instead of the paper's linear scale.
//! [`project_pinhole`] is its forward model, used to generate test data.
//!
//! Frames: the camera looks along world −z (mounted above the workspace),
//! the world frame right-handed with z up towards the camera. Image `u`
//! (columns, rightwards) grows along world x and image `v` (rows,
//! downwards) along world **−y**, as for any real, unmirrored camera seen
//! from above: the pinhole model is that camera; the scale model's `C_y`
//! is negative for it (the default), and other mountings pick the signs of
//! `C_x`, `C_y`. The eq. 8 yaw is measured in the world's x-y plane
//! ([`CameraModel::world_yaw`]) so it is the heading the IMU's yaw is
//! compared with. Output positions are metres.

use crate::quat::{self, Quat};

/// The two LED centroids of one camera frame, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LedPair {
    /// LED 1 centroid `(u1, v1)`.
    pub p1: [f64; 2],
    /// LED 2 centroid `(u2, v2)`.
    pub p2: [f64; 2],
}

impl LedPair {
    /// Pixel distance `√((v2−v1)² + (u2−u1)²)` (the root of eq. 2).
    pub fn pixel_distance(&self) -> f64 {
        (self.p2[0] - self.p1[0]).hypot(self.p2[1] - self.p1[1])
    }

    /// Midpoint `((u1+u2)/2, (v1+v2)/2)` (eq. 1 before scaling).
    pub fn midpoint(&self) -> [f64; 2] {
        [
            0.5 * (self.p1[0] + self.p2[0]),
            0.5 * (self.p1[1] + self.p2[1]),
        ]
    }

    fn is_finite(&self) -> bool {
        self.p1.iter().chain(self.p2.iter()).all(|v| v.is_finite())
    }
}

/// Why a frame gave no position.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum OptoError {
    /// A centroid or the orientation is not finite.
    #[error("a centroid or the orientation is not finite")]
    NonFinite,
    /// The two centroids coincide (or are closer than a pixel).
    #[error("the two LED centroids are {0:.2} px apart (need at least 1 px)")]
    TooClose(f64),
    /// The LED baseline points too far out of the image plane for eq. 3.
    #[error("the LED baseline is foreshortened to {0:.2} (cos θ); below the limit")]
    Foreshortened(f64),
    /// A model parameter is zero, negative or not finite.
    #[error("invalid camera model: {0}")]
    Model(&'static str),
}

/// Smallest `cos θ` eq. 3 divides by: beyond ±78° of roll the correction
/// amplifies pixel noise more than 5×, so the frame is refused.
pub const MIN_FORESHORTENING: f64 = 0.2;

/// `cos θ` of eq. 3 for orientation `q` (sensor → world): the length of the
/// image-plane (world x, y) share of the unit LED baseline `baseline` (sensor
/// frame). For a pure roll θ about the axis across the baseline this is
/// exactly `cos θ`; for yaw it is 1; it is correct for any combination.
pub fn foreshortening(q: &Quat, baseline: &[f64; 3]) -> f64 {
    let n = quat::norm3(baseline);
    if n.is_nan() || n <= 0.0 {
        return f64::NAN;
    }
    let b = [baseline[0] / n, baseline[1] / n, baseline[2] / n];
    let w = quat::rotate(q, &b);
    w[0].hypot(w[1])
}

fn check_cos(cos_theta: f64) -> Result<f64, OptoError> {
    if !cos_theta.is_finite() {
        return Err(OptoError::NonFinite);
    }
    if cos_theta.abs() < MIN_FORESHORTENING {
        return Err(OptoError::Foreshortened(cos_theta));
    }
    Ok(cos_theta.abs())
}

/// The paper's linear camera model (eq. 1–3): scale factors from pixels to
/// metres, found by moving the tracker over a known grid. The default
/// because it needs no camera calibration — a ruler and the paper's grid —
/// and is what the paper evaluates; it is accurate over a shallow workspace
/// (the paper's 30 cm of height) where the pixel distance is close to linear
/// in depth. Use [`PinholeModel`] after calibrating the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleModel {
    /// `C_x`, metres per pixel along u.
    pub cx: f64,
    /// `C_y`, metres per pixel along v.
    pub cy: f64,
    /// `C_z`, metres of depth per pixel of LED distance.
    pub cz: f64,
    /// Principal point `(u0, v0)`: the pixel on the optical axis (the
    /// paper's grid origin); x, y are measured from it.
    pub principal: [f64; 2],
    /// Added to `z_m` so that z is the height in the workspace frame.
    pub z_offset: f64,
}

impl ScaleModel {
    /// Refuses zero or non-finite scale factors.
    pub fn validate(&self) -> Result<(), OptoError> {
        for (v, what) in [
            (self.cx, "C_x must be finite and non-zero"),
            (self.cy, "C_y must be finite and non-zero"),
            (self.cz, "C_z must be finite and non-zero"),
        ] {
            if !v.is_finite() || v == 0.0 {
                return Err(OptoError::Model(what));
            }
        }
        if !self.principal.iter().all(|v| v.is_finite()) || !self.z_offset.is_finite() {
            return Err(OptoError::Model(
                "principal point and z offset must be finite",
            ));
        }
        Ok(())
    }

    /// Eq. 1–3: `[x_m, y_m, z_m]` from the centroids and `cos θ`.
    pub fn position(&self, leds: &LedPair, cos_theta: f64) -> Result<[f64; 3], OptoError> {
        self.validate()?;
        if !leds.is_finite() {
            return Err(OptoError::NonFinite);
        }
        let cos_theta = check_cos(cos_theta)?;
        let d_px = leds.pixel_distance();
        if d_px < 1.0 {
            return Err(OptoError::TooClose(d_px));
        }
        let [u, v] = leds.midpoint();
        let x = self.cx * (u - self.principal[0]);
        let y = self.cy * (v - self.principal[1]);
        let d_measured = self.cz * d_px; // eq. 2
        let z = d_measured / cos_theta + self.z_offset; // eq. 3
        Ok([x, y, z])
    }
}

/// A calibrated pinhole camera (intrinsics in pixels) and the LED spacing.
/// Output: x, y in the workspace frame from the optical axis, z the height
/// `camera_height − depth` (up positive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeModel {
    /// Focal lengths `(f_x, f_y)`, pixels.
    pub focal: [f64; 2],
    /// Principal point `(c_x, c_y)`, pixels.
    pub principal: [f64; 2],
    /// Distance between the two LEDs, metres.
    pub led_spacing_m: f64,
    /// Height of the camera's centre above the workspace origin, metres.
    pub camera_height_m: f64,
}

impl PinholeModel {
    /// Refuses non-positive focal lengths or LED spacing.
    pub fn validate(&self) -> Result<(), OptoError> {
        if !self.focal.iter().all(|f| f.is_finite() && *f > 0.0) {
            return Err(OptoError::Model("focal lengths must be finite and > 0"));
        }
        if !(self.led_spacing_m.is_finite() && self.led_spacing_m > 0.0) {
            return Err(OptoError::Model("LED spacing must be finite and > 0"));
        }
        if !self.principal.iter().all(|v| v.is_finite()) || !self.camera_height_m.is_finite() {
            return Err(OptoError::Model(
                "principal point and camera height must be finite",
            ));
        }
        Ok(())
    }

    /// Inverse projection from the image length alone: depth
    /// `Z = f·L·cos θ / d_px` (eq. 2–3 made metric), then
    /// `X = (ū − c_x)·Z / f_x`, `Y = (v̄ − c_y)·Z / f_y`. Exact for a
    /// baseline parallel to the image plane; off the optical axis a tilted
    /// baseline adds an error of about `(X/Z)·L·sin θ` to the image length,
    /// which [`PinholeModel::position_with_baseline`] avoids.
    pub fn position(&self, leds: &LedPair, cos_theta: f64) -> Result<[f64; 3], OptoError> {
        self.validate()?;
        if !leds.is_finite() {
            return Err(OptoError::NonFinite);
        }
        let cos_theta = check_cos(cos_theta)?;
        // Pixel distance in units of f: normalise each axis by its focal
        // length so non-square pixels are handled.
        let du = (leds.p2[0] - leds.p1[0]) / self.focal[0];
        let dv = (leds.p2[1] - leds.p1[1]) / self.focal[1];
        let d_norm = du.hypot(dv);
        let d_px = leds.pixel_distance();
        if d_px < 1.0 {
            return Err(OptoError::TooClose(d_px));
        }
        let depth = self.led_spacing_m * cos_theta / d_norm;
        let [u, v] = leds.midpoint();
        let x = (u - self.principal[0]) * depth / self.focal[0];
        let y = -(v - self.principal[1]) * depth / self.focal[1];
        Ok([x, y, self.camera_height_m - depth])
    }

    /// Exact inverse projection when the IMU gives the LED baseline's world
    /// direction `w` (unit, LED 1 → LED 2): the two rays from the camera
    /// centre through the centroids meet the LEDs at ranges `s1, s2` with
    /// `s2·r2 − s1·r1 = L·w` (least squares over the 3 equations); the
    /// result is the midpoint of the two LEDs. Which blob is LED 1 is not
    /// known to the camera, so `−w` is tried when `w` puts an LED behind it.
    pub fn position_with_baseline(
        &self,
        leds: &LedPair,
        w: &[f64; 3],
    ) -> Result<[f64; 3], OptoError> {
        self.validate()?;
        if !leds.is_finite() || !w.iter().all(|v| v.is_finite()) {
            return Err(OptoError::NonFinite);
        }
        let d_px = leds.pixel_distance();
        if d_px < 1.0 {
            return Err(OptoError::TooClose(d_px));
        }
        let cos_theta = check_cos(w[0].hypot(w[1]) / quat::norm3(w).max(f64::MIN_POSITIVE))?;
        // Image v grows downwards: along world −y (see the module notes).
        let ray = |p: &[f64; 2]| {
            [
                (p[0] - self.principal[0]) / self.focal[0],
                -(p[1] - self.principal[1]) / self.focal[1],
                -1.0,
            ]
        };
        let r1 = ray(&leds.p1);
        let r2 = ray(&leds.p2);
        let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        // Columns a = −r1, b = r2; normal equations of [a b]·s = L·w.
        let a = [-r1[0], -r1[1], -r1[2]];
        let (aa, ab, bb) = (dot(&a, &a), dot(&a, &r2), dot(&r2, &r2));
        let det = aa * bb - ab * ab;
        if det.is_nan() || det <= 1e-12 {
            return Err(OptoError::Foreshortened(cos_theta));
        }
        for sign in [1.0, -1.0] {
            let lw = [
                sign * self.led_spacing_m * w[0],
                sign * self.led_spacing_m * w[1],
                sign * self.led_spacing_m * w[2],
            ];
            let (ra, rb) = (dot(&a, &lw), dot(&r2, &lw));
            let s1 = (bb * ra - ab * rb) / det;
            let s2 = (aa * rb - ab * ra) / det;
            if s1 > 0.0 && s2 > 0.0 {
                let c = [0.0, 0.0, self.camera_height_m];
                let mid = |k: usize| c[k] + 0.5 * (s1 * r1[k] + s2 * r2[k]);
                return Ok([mid(0), mid(1), mid(2)]);
            }
        }
        Err(OptoError::Foreshortened(cos_theta))
    }
}

/// The forward model of [`PinholeModel`]: the pixel of world point `p`.
/// `None` behind the camera.
pub fn project_pinhole(m: &PinholeModel, p: &[f64; 3]) -> Option<[f64; 2]> {
    let depth = m.camera_height_m - p[2];
    if depth.is_nan() || depth <= 0.0 {
        return None;
    }
    Some([
        m.principal[0] + m.focal[0] * p[0] / depth,
        m.principal[1] - m.focal[1] * p[1] / depth,
    ])
}

/// Which camera model a target uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraModel {
    /// The paper's linear scale factors (eq. 1–3); the default.
    Scale(ScaleModel),
    /// A calibrated pinhole camera.
    Pinhole(PinholeModel),
}

impl CameraModel {
    /// Eq. 8 in the world frame: the heading `atan2(Δy, Δx)` of the LED
    /// 1 → LED 2 baseline in the world's x-y plane, radians (−π, π]. The
    /// image's `atan2(v2−v1, u2−u1)` turns the other way for a camera seen
    /// from above (v is down); this is the angle the IMU's yaw is compared
    /// with. The scale model uses the signs of `C_x`, `C_y`, the pinhole
    /// model its focal lengths.
    pub fn world_yaw(&self, leds: &LedPair) -> f64 {
        let du = leds.p2[0] - leds.p1[0];
        let dv = leds.p2[1] - leds.p1[1];
        match self {
            Self::Scale(m) => (m.cy * dv).atan2(m.cx * du),
            Self::Pinhole(m) => (-dv / m.focal[1]).atan2(du / m.focal[0]),
        }
    }

    /// Position of the LED midpoint for a frame, given the IMU orientation
    /// `q` (sensor → world) and the LED baseline in the sensor frame: the
    /// scale model uses eq. 3 with `cos θ` from [`foreshortening`], the
    /// pinhole model the exact [`PinholeModel::position_with_baseline`].
    pub fn position(
        &self,
        leds: &LedPair,
        q: &Quat,
        baseline: &[f64; 3],
    ) -> Result<[f64; 3], OptoError> {
        if !q.iter().all(|v| v.is_finite()) {
            return Err(OptoError::NonFinite);
        }
        match self {
            Self::Scale(m) => m.position(leds, foreshortening(q, baseline)),
            Self::Pinhole(m) => {
                let n = quat::norm3(baseline);
                if n.is_nan() || n <= 0.0 {
                    return Err(OptoError::Model("the LED baseline must be non-zero"));
                }
                let b = [baseline[0] / n, baseline[1] / n, baseline[2] / n];
                m.position_with_baseline(leds, &quat::rotate(q, &b))
            }
        }
    }
}

/// Eq. 8: the optical yaw `atan2(v2−v1, u2−u1)`, radians, of the LED
/// baseline in the image (−π, π].
pub fn optical_yaw(leds: &LedPair) -> f64 {
    (leds.p2[1] - leds.p1[1]).atan2(leds.p2[0] - leds.p1[0])
}

/// A least-squares straight line `f = m·x + b` (eq. 4–6) and its quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// Slope `m`.
    pub slope: f64,
    /// Intercept `b`.
    pub intercept: f64,
    /// Coefficient of determination R² (1 when y is constant and fitted).
    pub r2: f64,
    /// Root of the mean squared residual, eq. 6.
    pub rms_residual: f64,
    /// Largest absolute residual.
    pub max_residual: f64,
    /// Points used.
    pub n: usize,
}

/// Why a line could not be fitted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Fewer than two points.
    #[error("need at least 2 points to fit a line, got {0}")]
    TooFew(usize),
    /// All x are equal (the tracker did not move along z).
    #[error("the points span no range in x (spread {0:.3e}); move the tracker further")]
    NoSpread(f64),
    /// A point is not finite.
    #[error("point {0} is not finite")]
    NonFinite(usize),
}

/// Eq. 4–6: the `m, b` minimising `1/N·Σ(f_i − y_i)²` over points `(x, y)`
/// (closed form of the normal equations, centred for accuracy).
pub fn fit_line(points: &[(f64, f64)]) -> Result<LineFit, FitError> {
    let n = points.len();
    if n < 2 {
        return Err(FitError::TooFew(n));
    }
    if let Some(i) = points
        .iter()
        .position(|(x, y)| !x.is_finite() || !y.is_finite())
    {
        return Err(FitError::NonFinite(i));
    }
    let nf = n as f64;
    let mx = points.iter().map(|p| p.0).sum::<f64>() / nf;
    let my = points.iter().map(|p| p.1).sum::<f64>() / nf;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let syy: f64 = points.iter().map(|p| (p.1 - my).powi(2)).sum();
    let spread = (sxx / nf).sqrt();
    if spread.is_nan() || spread <= 1e-12 * (1.0 + mx.abs()) {
        return Err(FitError::NoSpread(spread));
    }
    let slope = sxy / sxx;
    let intercept = my - slope * mx;
    let mut ss_res = 0.0;
    let mut max_residual: f64 = 0.0;
    for (x, y) in points {
        let r = y - (slope * x + intercept);
        ss_res += r * r;
        max_residual = max_residual.max(r.abs());
    }
    let r2 = if syy > 0.0 { 1.0 - ss_res / syy } else { 1.0 };
    Ok(LineFit {
        slope,
        intercept,
        r2,
        rms_residual: (ss_res / nf).sqrt(),
        max_residual,
        n,
    })
}

/// The z-crosstalk matrix of eq. 7: slopes `m_x`, `m_y` of x and y against z.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Crosstalk {
    /// `m_x`: metres of x per metre of z.
    pub mx: f64,
    /// `m_y`: metres of y per metre of z.
    pub my: f64,
}

impl Crosstalk {
    /// Eq. 7: `[x − m_x·z, y − m_y·z, z]`.
    pub fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        [p[0] - self.mx * p[2], p[1] - self.my * p[2], p[2]]
    }

    /// The 3×3 matrix of eq. 7, row-major.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        [[1.0, 0.0, -self.mx], [0.0, 1.0, -self.my], [0.0, 0.0, 1.0]]
    }
}

/// A crosstalk fit and the two lines it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrosstalkFit {
    /// The slopes for eq. 7.
    pub crosstalk: Crosstalk,
    /// z → x line.
    pub x: LineFit,
    /// z → y line.
    pub y: LineFit,
}

/// Step 1–2 of the paper's calibration: fit x and y against z over
/// positions `[x_m, y_m, z_m]` recorded while the tracker moves along z
/// only; the slopes become `m_x`, `m_y`. Positions should be uncorrected
/// (or corrected by the previous matrix, then add the slopes to it: the
/// paper's step 3 iterates).
pub fn fit_crosstalk(positions: &[[f64; 3]]) -> Result<CrosstalkFit, FitError> {
    let zx: Vec<(f64, f64)> = positions.iter().map(|p| (p[2], p[0])).collect();
    let zy: Vec<(f64, f64)> = positions.iter().map(|p| (p[2], p[1])).collect();
    let x = fit_line(&zx)?;
    let y = fit_line(&zy)?;
    Ok(CrosstalkFit {
        crosstalk: Crosstalk {
            mx: x.slope,
            my: y.slope,
        },
        x,
        y,
    })
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r -= t;
    }
    r
}

/// The heading of eq. 8 complementing the magnetometer: a rotation about
/// world z (the camera's optical axis) kept as state and applied on the
/// left of the IMU orientation. Each optical frame moves it by `gain` of
/// the yaw error, so while the LEDs are visible the heading follows the
/// camera (time constant ≈ 1/gain frames) and a magnetic disturbance
/// pulling the IMU yaw is cancelled; while they are occluded the last
/// correction is held and the IMU (gyro-integrated) heading continues.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingCorrector {
    /// Share of the yaw error removed per optical frame, (0, 1].
    pub gain: f64,
    /// Image yaw of the LED baseline when the body yaw is 0 (how the LEDs
    /// are mounted), radians.
    pub yaw_offset: f64,
    correction: f64,
    initialised: bool,
}

impl HeadingCorrector {
    /// A corrector; `gain` is clamped to (0, 1] (non-finite → 1).
    pub fn new(gain: f64, yaw_offset: f64) -> Self {
        let gain = if gain.is_finite() {
            gain.clamp(1e-6, 1.0)
        } else {
            1.0
        };
        Self {
            gain,
            yaw_offset: if yaw_offset.is_finite() {
                yaw_offset
            } else {
                0.0
            },
            correction: 0.0,
            initialised: false,
        }
    }

    /// The current correction about world z, radians.
    pub fn correction(&self) -> f64 {
        self.correction
    }

    /// `Rz(correction) ⊗ q`: the corrected orientation.
    pub fn apply(&self, q: &Quat) -> Quat {
        let rz = quat::exp(&[0.0, 0.0, self.correction]);
        quat::normalized(&quat::mul(&rz, q)).unwrap_or(*q)
    }

    /// One optical frame: `q_imu` is the IMU orientation at the frame's
    /// `t_sample`; `optical` the eq. 8 yaw. The first frame snaps (gain 1).
    /// A non-finite input is ignored. Returns the corrected orientation.
    pub fn update(&mut self, q_imu: &Quat, optical: f64) -> Quat {
        if optical.is_finite() && q_imu.iter().all(|v| v.is_finite()) {
            let yaw_now = quat::to_euler(&self.apply(q_imu))[2];
            let err = wrap_angle(optical - self.yaw_offset - yaw_now);
            let g = if self.initialised { self.gain } else { 1.0 };
            self.correction = wrap_angle(self.correction + g * err);
            self.initialised = true;
        }
        self.apply(q_imu)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const SPACING: f64 = 0.06;

    fn pinhole() -> PinholeModel {
        // A PS3 Eye at 320×240 has a ~56° horizontal field: f ≈ 300 px.
        PinholeModel {
            focal: [300.0, 300.0],
            principal: [160.0, 120.0],
            led_spacing_m: SPACING,
            camera_height_m: 0.8,
        }
    }

    /// The LED pair of a palm at `centre` with orientation `q`, baseline
    /// along body x, through the pinhole camera.
    fn leds_of(m: &PinholeModel, centre: &[f64; 3], q: &Quat) -> LedPair {
        let h = quat::rotate(q, &[0.5 * SPACING, 0.0, 0.0]);
        let a = [centre[0] - h[0], centre[1] - h[1], centre[2] - h[2]];
        let b = [centre[0] + h[0], centre[1] + h[1], centre[2] + h[2]];
        LedPair {
            p1: project_pinhole(m, &a).unwrap(),
            p2: project_pinhole(m, &b).unwrap(),
        }
    }

    #[test]
    fn eq1_position_is_the_scaled_midpoint() {
        let m = ScaleModel {
            cx: 0.001,
            cy: -0.002,
            cz: 0.01,
            principal: [160.0, 120.0],
            z_offset: 0.0,
        };
        let leds = LedPair {
            p1: [170.0, 100.0],
            p2: [190.0, 100.0],
        };
        let p = m.position(&leds, 1.0).unwrap();
        assert!((p[0] - 0.001 * 20.0).abs() < 1e-12);
        assert!((p[1] - (-0.002) * (-20.0)).abs() < 1e-12);
        // eq. 2: 20 px apart.
        assert!((p[2] - 0.2).abs() < 1e-12);
    }

    #[test]
    fn eq2_3_roll_correction_restores_the_depth() {
        let m = ScaleModel {
            cx: 0.001,
            cy: 0.001,
            cz: 0.01,
            principal: [0.0, 0.0],
            z_offset: 0.1,
        };
        // Rolled by θ about body y, the baseline (body x) shrinks to cos θ.
        for theta_deg in [0.0f64, 20.0, 45.0, 70.0] {
            let theta = theta_deg.to_radians();
            let q = quat::from_euler(0.0, theta, 0.3);
            let c = foreshortening(&q, &[1.0, 0.0, 0.0]);
            assert!((c - theta.cos()).abs() < 1e-12, "{theta_deg}: {c}");
            let d = 40.0 * c;
            let leds = LedPair {
                p1: [100.0, 100.0],
                p2: [100.0 + d * 0.3f64.cos(), 100.0 + d * 0.3f64.sin()],
            };
            let uncorrected = m.position(&leds, 1.0).unwrap()[2];
            let z = m.position(&leds, c).unwrap()[2];
            assert!((z - (0.4 + 0.1)).abs() < 1e-9, "{theta_deg}: {z}");
            if theta_deg > 0.0 {
                assert!(uncorrected < z - 1e-3);
            }
        }
        let leds = LedPair {
            p1: [0.0, 0.0],
            p2: [10.0, 0.0],
        };
        assert!(matches!(
            m.position(&leds, 0.1),
            Err(OptoError::Foreshortened(_))
        ));
        assert!(matches!(
            m.position(
                &LedPair {
                    p1: [5.0, 5.0],
                    p2: [5.2, 5.0]
                },
                1.0
            ),
            Err(OptoError::TooClose(_))
        ));
        assert_eq!(
            m.position(
                &LedPair {
                    p1: [f64::NAN, 0.0],
                    p2: [10.0, 0.0]
                },
                1.0
            ),
            Err(OptoError::NonFinite)
        );
    }

    #[test]
    fn pinhole_inverts_the_projection_with_roll() {
        let m = pinhole();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..2000 {
            let c = [
                rng.random_range(-0.2..0.2),
                rng.random_range(-0.15..0.15),
                rng.random_range(0.0..0.3),
            ];
            let q = quat::from_euler(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.6..0.6),
                rng.random_range(-3.0..3.0),
            );
            let leds = leds_of(&m, &c, &q);
            let cos = foreshortening(&q, &[1.0, 0.0, 0.0]);
            let model = CameraModel::Pinhole(m);
            let p = model.position(&leds, &q, &[1.0, 0.0, 0.0]).unwrap();
            let err =
                ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
            assert!(err < 1e-9, "{c:?} {q:?} -> {p:?} ({err})");
            // The blob order is unknown: swapped blobs give the same point.
            let swapped = LedPair {
                p1: leds.p2,
                p2: leds.p1,
            };
            let p2 = model.position(&swapped, &q, &[1.0, 0.0, 0.0]).unwrap();
            assert!((p2[2] - c[2]).abs() < 1e-9);
            // The length-only inverse (eq. 2–3) is close; without the roll
            // correction the depth is far off when tilted.
            // (Near the optical axis only: off it, the tilt changes the
            // image length, the error the exact solve removes.)
            if c[0].hypot(c[1]) > 0.02 {
                continue;
            }
            let approx = m.position(&leds, cos).unwrap();
            assert!((approx[2] - c[2]).abs() < 0.03, "{approx:?} vs {c:?}");
            if cos < 0.9 {
                let wrong = m.position(&leds, 1.0).unwrap();
                assert!(
                    (wrong[2] - c[2]).abs() > 2.0 * (approx[2] - c[2]).abs(),
                    "{wrong:?} {approx:?} vs {c:?}"
                );
            }
        }
    }

    #[test]
    fn eq4_6_least_squares_line() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let pts: Vec<(f64, f64)> = (0..50)
            .map(|i| {
                let x = i as f64 * 0.01;
                (x, 0.7 * x - 0.2 + rng.random_range(-1e-3..1e-3))
            })
            .collect();
        let f = fit_line(&pts).unwrap();
        assert!((f.slope - 0.7).abs() < 5e-3, "{f:?}");
        assert!((f.intercept + 0.2).abs() < 1e-3, "{f:?}");
        assert!(f.r2 > 0.999 && f.r2 <= 1.0);
        assert!(f.rms_residual < 1e-3 && f.max_residual < 2e-3);
        // The fit minimises eq. 6: nudging it makes the residue grow.
        let residue = |m: f64, b: f64| {
            pts.iter()
                .map(|(x, y)| (m * x + b - y).powi(2))
                .sum::<f64>()
                / pts.len() as f64
        };
        let best = residue(f.slope, f.intercept);
        assert!((best.sqrt() - f.rms_residual).abs() < 1e-12);
        for (dm, db) in [(1e-3, 0.0), (-1e-3, 0.0), (0.0, 1e-4), (0.0, -1e-4)] {
            assert!(residue(f.slope + dm, f.intercept + db) > best);
        }
        assert_eq!(fit_line(&[(1.0, 2.0)]), Err(FitError::TooFew(1)));
        assert!(matches!(
            fit_line(&[(1.0, 2.0), (1.0, 3.0)]),
            Err(FitError::NoSpread(_))
        ));
        assert_eq!(
            fit_line(&[(1.0, 2.0), (f64::NAN, 3.0)]),
            Err(FitError::NonFinite(1))
        );
    }

    #[test]
    fn eq7_crosstalk_fit_removes_the_z_induced_x_y() {
        // A tracker at fixed (x, y) moved along z; an off-axis camera makes
        // x and y drift linearly with z (slopes 0.08, −0.05), plus
        // quantisation-sized noise.
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let (x0, y0) = (0.05, -0.03);
        let recorded: Vec<[f64; 3]> = (0..10)
            .map(|i| {
                let z = 0.03 * i as f64;
                [
                    x0 + 0.08 * z + rng.random_range(-3e-4..3e-4),
                    y0 - 0.05 * z + rng.random_range(-3e-4..3e-4),
                    z,
                ]
            })
            .collect();
        let fit = fit_crosstalk(&recorded).unwrap();
        assert!((fit.crosstalk.mx - 0.08).abs() < 5e-3, "{fit:?}");
        assert!((fit.crosstalk.my + 0.05).abs() < 5e-3, "{fit:?}");
        assert!(fit.x.r2 > 0.95 && fit.y.r2 > 0.9, "{fit:?}");
        let spread = |v: Vec<f64>| {
            let max = v.iter().cloned().fold(f64::MIN, f64::max);
            let min = v.iter().cloned().fold(f64::MAX, f64::min);
            max - min
        };
        let before = spread(recorded.iter().map(|p| p[0]).collect());
        let after = spread(recorded.iter().map(|p| fit.crosstalk.apply(p)[0]).collect());
        assert!(before > 0.02 && after < 2e-3, "{before} -> {after}");
        let m = fit.crosstalk.matrix();
        let p = [0.1, 0.2, 0.3];
        let via_matrix = [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2],
            p[2],
        ];
        let applied = fit.crosstalk.apply(&p);
        for k in 0..3 {
            assert!((via_matrix[k] - applied[k]).abs() < 1e-15);
        }
    }

    /// A real camera above the workspace looking down (world −z) is not a
    /// mirror: image u grows along world x and image v (rows, downwards)
    /// along world −y. The pinhole model and the eq. 8 yaw must give world
    /// coordinates for it (they gave y and the yaw mirrored).
    #[test]
    fn a_physical_camera_looking_down_gives_world_coordinates() {
        let m = pinhole();
        let physical = |p: [f64; 3]| {
            let d = m.camera_height_m - p[2];
            [
                m.principal[0] + m.focal[0] * p[0] / d,
                m.principal[1] - m.focal[1] * p[1] / d,
            ]
        };
        let centre = [0.05, 0.08, 0.1];
        for yaw in [-2.5f64, -0.3, 0.6, 2.0] {
            let q = quat::from_euler(0.1, -0.05, yaw);
            let h = quat::rotate(&q, &[0.5 * SPACING, 0.0, 0.0]);
            let leds = LedPair {
                p1: physical([centre[0] - h[0], centre[1] - h[1], centre[2] - h[2]]),
                p2: physical([centre[0] + h[0], centre[1] + h[1], centre[2] + h[2]]),
            };
            let model = CameraModel::Pinhole(m);
            let p = model.position(&leds, &q, &[1.0, 0.0, 0.0]).unwrap();
            for k in 0..3 {
                assert!((p[k] - centre[k]).abs() < 1e-9, "{yaw}: {p:?}");
            }
            // The baseline's heading in the world's x-y plane.
            let want = h[1].atan2(h[0]);
            let err = wrap_angle(model.world_yaw(&leds) - want);
            assert!(err.abs() < 0.01, "{yaw}: yaw error {err}");
            // The scale model with the default signs (C_y < 0: v is down).
            let scale = CameraModel::Scale(ScaleModel {
                cx: 0.0022,
                cy: -0.0022,
                cz: 0.0235,
                principal: [160.0, 120.0],
                z_offset: -0.5,
            });
            let err = wrap_angle(scale.world_yaw(&leds) - want);
            assert!(err.abs() < 0.01, "{yaw}: scale yaw error {err}");
            let ps = scale.position(&leds, &q, &[1.0, 0.0, 0.0]).unwrap();
            assert!(ps[1] > 0.0 && ps[0] > 0.0, "{ps:?}");
        }
    }

    #[test]
    fn eq8_optical_yaw_of_the_led_baseline() {
        let m = pinhole();
        for yaw in [-3.0f64, -1.0, 0.0, 0.5, 2.9] {
            let q = quat::from_euler(0.0, 0.0, yaw);
            let leds = leds_of(&m, &[0.05, 0.02, 0.1], &q);
            let world = CameraModel::Pinhole(m).world_yaw(&leds);
            let err = wrap_angle(world - yaw);
            assert!(err.abs() < 1e-9, "{yaw}: {world}");
            // In the image (v down) the same baseline turns the other way.
            let err = wrap_angle(optical_yaw(&leds) + yaw);
            assert!(err.abs() < 1e-9, "{yaw}: {}", optical_yaw(&leds));
        }
    }

    #[test]
    fn heading_follows_the_camera_not_a_disturbed_magnetometer() {
        let truth_yaw = 0.4;
        let mut h = HeadingCorrector::new(0.3, 0.0);
        // The IMU yaw is pulled by a magnetic disturbance growing to 0.5 rad.
        let mut imu_err = 0.0;
        for k in 0..120 {
            if k > 20 {
                imu_err = (imu_err + 0.01f64).min(0.5);
            }
            let q_imu = quat::from_euler(0.1, -0.05, truth_yaw + imu_err);
            let q = h.update(&q_imu, truth_yaw);
            let e = quat::to_euler(&q);
            // While visible the heading stays within the per-frame pull.
            assert!(
                wrap_angle(e[2] - truth_yaw).abs() < 0.05,
                "frame {k}: {} vs {truth_yaw}",
                e[2]
            );
            // Roll and pitch stay the IMU's.
            assert!((e[0] - 0.1).abs() < 1e-9 && (e[1] + 0.05).abs() < 1e-9);
        }
        // Occluded: the correction is held, so a gyro-tracked turn of the
        // IMU carries through.
        let held = h.correction();
        let q = h.apply(&quat::from_euler(0.1, -0.05, truth_yaw + 0.5 + 0.2));
        assert!((wrap_angle(quat::to_euler(&q)[2] - (truth_yaw + 0.2))).abs() < 0.05);
        assert_eq!(h.correction(), held);
        // A NaN optical yaw changes nothing.
        h.update(&quat::IDENTITY, f64::NAN);
        assert_eq!(h.correction(), held);
    }
}
