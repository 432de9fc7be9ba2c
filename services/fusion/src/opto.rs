//! Opto-inertial fusion of seed 001 for one target fed by a blob camera
//! (two IR LEDs) and a MARG IMU: the math is `trackbus_filters::opto`; this
//! is the state around it.
//!
//! - Time alignment by `t_sample`: a camera frame is held until the IMU's
//!   history covers its sample time, then the orientation is slerped at
//!   exactly that time ([`Inertial::orientation_at`]) for the roll
//!   correction (eq. 3), the exact pinhole solve and the yaw comparison
//!   (eq. 8). Arrival order does not matter.
//! - Heading: [`HeadingCorrector`] pulls the IMU yaw to the optical yaw
//!   while the LEDs are visible, so a magnetic disturbance does not move the
//!   heading; while occluded the correction is held.
//! - Occlusion: a frame with fewer than two blobs (or no optical frame for
//!   `occluded_after_nanos`) turns the target inertial-only: the pose keeps
//!   coming at the IMU rate with the last position held, its contributors
//!   lacking [`Contributors::OPTICAL`]. The next frame with two blobs
//!   re-converges it.
//!
//! Contributor bits of an [`OptoReading`]: optical + inertial (+ magnetic)
//! when the position is fresh; inertial (+ magnetic) when it is held.

use std::collections::VecDeque;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use trackbus_filters::opto::{self, CameraModel, Crosstalk, HeadingCorrector, LedPair, OptoError};
use trackbus_filters::opto::{PinholeModel, ScaleModel};
use trackbus_filters::quat::{self, Quat};
use trackbus_schema::{Blob, Blobs, Contributors, Marg};
use trackbus_support::lab::MadgwickOptions;
use trackbus_support::lab::opto::{OpticalModel, OpticalOptions};

use crate::inertial::{Inertial, InertialSkip};

/// Camera frames waiting for the IMU to catch up, at most.
const MAX_PENDING: usize = 32;

/// Settings of an opto-inertial target.
#[derive(Debug, Clone, PartialEq)]
pub struct OptoSpec {
    /// Scale (eq. 1–3) or pinhole camera model.
    pub model: CameraModel,
    /// LED 1 → LED 2 direction in the IMU's frame.
    pub baseline: [f64; 3],
    /// Eq. 7 correction (zero slopes: none).
    pub crosstalk: Crosstalk,
    /// Share of the optical yaw error removed per frame, (0, 1].
    pub yaw_gain: f64,
    /// Image yaw of the baseline at body yaw 0, radians.
    pub yaw_offset: f64,
    /// Without a two-blob frame for this long, the target is inertial-only.
    pub occluded_after_nanos: u64,
    /// A frame waits at most this long (of IMU time) for IMU samples past it;
    /// then it is dropped as unaligned.
    pub max_wait_nanos: u64,
    /// Orientation filter settings.
    pub madgwick: MadgwickOptions,
}

/// The settings of a target's `optical` table.
pub fn spec_of(o: &OpticalOptions, madgwick: MadgwickOptions) -> OptoSpec {
    let model = match (o.model, o.pinhole) {
        (OpticalModel::Pinhole, Some(p)) => CameraModel::Pinhole(PinholeModel {
            focal: [p.fx, p.fy],
            principal: [p.cx, p.cy],
            led_spacing_m: o.led_spacing_m,
            camera_height_m: p.camera_height_m,
        }),
        // The lab check refuses pinhole without intrinsics.
        _ => CameraModel::Scale(ScaleModel {
            cx: o.scale.cx,
            cy: o.scale.cy,
            cz: o.scale.cz,
            principal: o.scale.principal,
            z_offset: o.scale.z_offset_m,
        }),
    };
    OptoSpec {
        model,
        baseline: o.baseline,
        crosstalk: Crosstalk {
            mx: o.crosstalk.mx,
            my: o.crosstalk.my,
        },
        yaw_gain: o.yaw_gain,
        yaw_offset: o.yaw_offset_deg.to_radians(),
        occluded_after_nanos: o.occluded_after_ms.saturating_mul(1_000_000),
        max_wait_nanos: 100_000_000,
        madgwick,
    }
}

/// What the fusion reports for a target at an IMU sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OptoReading {
    /// Position of the LED midpoint, once any frame gave one (held while
    /// occluded).
    pub position: Option<Vector3<f64>>,
    /// Orientation with the optical heading correction applied.
    pub rotation: UnitQuaternion<f64>,
    /// Contributor bits.
    pub contributors: u32,
    /// The current tracking mode.
    pub mode: OptoMode,
}

/// How a target's pose is being measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptoMode {
    /// Fresh optical position and IMU orientation.
    OpticalInertial,
    /// LEDs occluded: IMU orientation, last position held.
    InertialOnly,
    /// No optical position yet: orientation only.
    OrientationOnly,
}

impl OptoMode {
    /// Lower-case name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::OpticalInertial => "optical+inertial",
            Self::InertialOnly => "inertial-only",
            Self::OrientationOnly => "orientation-only",
        }
    }
}

/// Counters of refused or unused input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OptoCounters {
    /// Frames used for a position.
    pub frames_used: u64,
    /// Frames with fewer than two blobs.
    pub frames_occluded: u64,
    /// Frames with a non-finite or out-of-image blob.
    pub frames_bad: u64,
    /// Frames older than the IMU history, or never covered by it.
    pub frames_unaligned: u64,
    /// Frames whose geometry the camera model refused.
    pub frames_refused: u64,
}

#[derive(Debug, Clone, Copy)]
enum Frame {
    Leds(LedPair),
    Occluded,
}

/// One opto-inertial target's state.
#[derive(Debug, Clone)]
pub struct OptoFusion {
    spec: OptoSpec,
    inertial: Inertial,
    heading: HeadingCorrector,
    pending: VecDeque<(u64, Frame)>,
    position: Option<Vector3<f64>>,
    /// `t_sample` of the newest frame that gave a position.
    t_position: Option<u64>,
    /// `t_sample` of the newest frame that showed no LEDs.
    t_occluded: Option<u64>,
    t_imu: Option<u64>,
    counters: OptoCounters,
}

fn to_arr(q: &UnitQuaternion<f64>) -> Quat {
    [q.w, q.i, q.j, q.k]
}

fn to_unit(q: &Quat) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// A blob with a non-finite value or a centroid outside the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a blob is not finite or lies outside the image")]
pub struct BadBlob;

/// The two LED blobs of a frame: the two largest (by size, then
/// brightness); `Ok(None)` with fewer than two; `Err` when a used blob is
/// non-finite or outside the image.
pub fn led_blobs(b: &Blobs) -> Result<Option<LedPair>, BadBlob> {
    let (w, h) = (f32::from(b.image_w_px), f32::from(b.image_h_px));
    // The two largest in one pass, no allocation (one call per frame): a
    // blob ranks above another by size, then brightness; equal ones keep
    // their order.
    let rank = |x: &Blob| (x.size_px, x.intensity);
    let above =
        |a: &Blob, c: &Blob| rank(a).partial_cmp(&rank(c)) == Some(std::cmp::Ordering::Greater);
    let mut best: [Option<&Blob>; 2] = [None, None];
    for x in b.used() {
        let ok = [x.u_px, x.v_px, x.size_px, x.intensity]
            .iter()
            .all(|v| v.is_finite())
            && x.u_px >= 0.0
            && x.v_px >= 0.0
            && (w == 0.0 || x.u_px <= w)
            && (h == 0.0 || x.v_px <= h);
        if !ok {
            return Err(BadBlob);
        }
        match best {
            [None, _] => best[0] = Some(x),
            [Some(first), _] if above(x, first) => best = [Some(x), best[0]],
            [Some(_), None] => best[1] = Some(x),
            [Some(_), Some(second)] if above(x, second) => best[1] = Some(x),
            _ => {}
        }
    }
    let [Some(a), Some(c)] = best else {
        return Ok(None);
    };
    Ok(Some(LedPair {
        p1: [f64::from(a.u_px), f64::from(a.v_px)],
        p2: [f64::from(c.u_px), f64::from(c.v_px)],
    }))
}

impl OptoFusion {
    /// A target's fusion; `None` when the filter settings are refused.
    pub fn new(spec: OptoSpec) -> Option<Self> {
        Some(Self {
            inertial: Inertial::new(&spec.madgwick)?,
            heading: HeadingCorrector::new(spec.yaw_gain, spec.yaw_offset),
            spec,
            pending: VecDeque::new(),
            position: None,
            t_position: None,
            t_occluded: None,
            t_imu: None,
            counters: OptoCounters::default(),
        })
    }

    /// The counters.
    pub fn counters(&self) -> OptoCounters {
        self.counters
    }

    /// The current heading correction about world z, radians.
    pub fn heading_correction(&self) -> f64 {
        self.heading.correction()
    }

    /// A camera frame taken at `t_sample` (ns). It is used once the IMU
    /// history covers `t_sample` (now, if it already does).
    pub fn frame(&mut self, t_sample: u64, blobs: &Blobs) {
        let f = match led_blobs(blobs) {
            Err(BadBlob) => {
                self.counters.frames_bad += 1;
                return;
            }
            Ok(Some(l)) => Frame::Leds(l),
            Ok(None) => Frame::Occluded,
        };
        if self.pending.len() == MAX_PENDING {
            self.pending.pop_front();
            self.counters.frames_unaligned += 1;
        }
        let k = self.pending.partition_point(|(t, _)| *t <= t_sample);
        self.pending.insert(k, (t_sample, f));
        self.drain();
    }

    /// A MARG sample at `t_sample` (ns): the reading at that time.
    pub fn marg(&mut self, t_sample: u64, m: &Marg) -> Result<OptoReading, InertialSkip> {
        let (q_imu, bits) = self.inertial.update(t_sample, m)?;
        self.t_imu = Some(t_sample);
        self.drain();
        let rotation = to_unit(&self.heading.apply(&to_arr(&q_imu)));
        let mode = self.mode_at(t_sample);
        let contributors = match mode {
            OptoMode::OpticalInertial => bits | Contributors::OPTICAL | Contributors::POSITION,
            _ => bits,
        };
        Ok(OptoReading {
            position: self.position,
            rotation,
            contributors,
            mode,
        })
    }

    /// The mode at IMU time `t`.
    pub fn mode_at(&self, t: u64) -> OptoMode {
        match (self.position, self.t_position) {
            (None, _) | (_, None) => OptoMode::OrientationOnly,
            (Some(_), Some(tp)) => {
                let occluded_later = self.t_occluded.is_some_and(|to| to > tp);
                if occluded_later || t.saturating_sub(tp) > self.spec.occluded_after_nanos {
                    OptoMode::InertialOnly
                } else {
                    OptoMode::OpticalInertial
                }
            }
        }
    }

    /// Uses the pending frames the IMU history now covers.
    fn drain(&mut self) {
        let Some(t_imu) = self.t_imu else { return };
        while let Some(&(t, f)) = self.pending.front() {
            if t > t_imu {
                // Not covered yet; drop it only if it waited too long (a
                // frame stamped far in the IMU's future).
                if t - t_imu > self.spec.max_wait_nanos {
                    self.pending.pop_front();
                    self.counters.frames_unaligned += 1;
                    continue;
                }
                break;
            }
            self.pending.pop_front();
            match f {
                Frame::Occluded => {
                    self.counters.frames_occluded += 1;
                    self.t_occluded = Some(self.t_occluded.map_or(t, |o| o.max(t)));
                }
                Frame::Leds(leds) => match self.inertial.orientation_at(t) {
                    None => self.counters.frames_unaligned += 1,
                    Some(q) => match self.use_leds(t, &leds, &to_arr(&q)) {
                        Ok(()) => self.counters.frames_used += 1,
                        Err(_) => self.counters.frames_refused += 1,
                    },
                },
            }
        }
    }

    fn use_leds(&mut self, t: u64, leds: &LedPair, q_imu: &Quat) -> Result<(), OptoError> {
        // Which blob is LED 1 is unknown: take the order whose eq. 8 yaw is
        // nearer the current heading estimate.
        let predicted = quat::to_euler(&self.heading.apply(q_imu))[2] + self.spec.yaw_offset;
        let swapped = LedPair {
            p1: leds.p2,
            p2: leds.p1,
        };
        let model = self.spec.model;
        let err = |l: &LedPair| opto::wrap_angle(model.world_yaw(l) - predicted).abs();
        let leds = if err(&swapped) < err(leds) {
            swapped
        } else {
            *leds
        };
        let q = self.heading.update(q_imu, model.world_yaw(&leds));
        let p = self.spec.model.position(&leds, &q, &self.spec.baseline)?;
        let p = self.spec.crosstalk.apply(&p);
        if !p.iter().all(|v| v.is_finite()) {
            return Err(OptoError::NonFinite);
        }
        if self.t_position.is_none_or(|tp| t >= tp) {
            self.position = Some(Vector3::new(p[0], p[1], p[2]));
            self.t_position = Some(t);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_filters::generate::{ImuModel, ImuModelConfig};
    use trackbus_filters::opto::project_pinhole;
    use trackbus_schema::MAX_BLOBS;

    const SPACING: f64 = 0.06;

    fn camera() -> PinholeModel {
        PinholeModel {
            focal: [300.0, 300.0],
            principal: [160.0, 120.0],
            led_spacing_m: SPACING,
            camera_height_m: 0.8,
        }
    }

    fn spec() -> OptoSpec {
        OptoSpec {
            model: CameraModel::Pinhole(camera()),
            baseline: [1.0, 0.0, 0.0],
            crosstalk: Crosstalk::default(),
            yaw_gain: 0.3,
            yaw_offset: 0.0,
            occluded_after_nanos: 100_000_000,
            max_wait_nanos: 50_000_000,
            // The two LEDs give the yaw only up to a half turn; the
            // magnetometer's heading picks the LED order, so start from it.
            madgwick: MadgwickOptions {
                initial: trackbus_support::lab::InitialAlignment::AccelMag,
                ..MadgwickOptions::default()
            },
        }
    }

    /// The palm's true pose at `t` seconds: circling slowly, yawing at
    /// 0.8 rad/s, rolled by a slow sine.
    fn truth(t: f64) -> ([f64; 3], Quat, [f64; 3]) {
        let p = [0.1 * (0.5 * t).cos(), 0.08 * (0.5 * t).sin(), 0.15];
        let roll_rate = 0.3 * 1.0 * (1.0 * t).cos();
        let roll = 0.3 * (1.0 * t).sin();
        let yaw = 0.8 * t;
        let q = quat::from_euler(roll, 0.0, yaw);
        // Body rate of Rz(yaw)·Rx(roll): ω_body = Rx(−roll)·(0,0,ẏ) + (ṙ,0,0).
        let wz = quat::rotate(
            &quat::conj(&quat::from_euler(roll, 0.0, 0.0)),
            &[0.0, 0.0, 0.8],
        );
        (p, q, [wz[0] + roll_rate, wz[1], wz[2]])
    }

    /// The simulated camera's blob frame of the true pose: integer-pixel
    /// centroids (the paper's quantisation at 320×240), order by a coin.
    fn blobs_at(t: f64, swap: bool) -> Blobs {
        let (c, q, _) = truth(t);
        let h = quat::rotate(&q, &[0.5 * SPACING, 0.0, 0.0]);
        let m = camera();
        let a = project_pinhole(&m, &[c[0] - h[0], c[1] - h[1], c[2] - h[2]]).unwrap();
        let b = project_pinhole(&m, &[c[0] + h[0], c[1] + h[1], c[2] + h[2]]).unwrap();
        let mut blobs = [Blob {
            u_px: 0.0,
            v_px: 0.0,
            size_px: 0.0,
            intensity: 0.0,
        }; MAX_BLOBS];
        let (x, y) = if swap { (b, a) } else { (a, b) };
        for (k, p) in [x, y].iter().enumerate() {
            blobs[k] = Blob {
                u_px: p[0].round() as f32,
                v_px: p[1].round() as f32,
                size_px: 4.0,
                intensity: 1.0,
            };
        }
        Blobs {
            image_w_px: 320,
            image_h_px: 240,
            count: 2,
            reserved: 0,
            blobs,
        }
    }

    fn marg_at(imu: &mut ImuModel, t: f64) -> Marg {
        let (_, q, w) = truth(t);
        let r = imu.reading(t, &q, &w).reading;
        Marg {
            gyro_rad_s: r.gyro,
            accel_m_s2: r.accel,
            mag_ut: r.mag,
            temperature_c: f64::NAN,
            valid: Marg::GYRO | Marg::ACCEL | Marg::MAG,
            reserved: 0,
        }
    }

    fn ns(t: f64) -> u64 {
        (t * 1e9).round() as u64
    }

    /// Runs camera 60 Hz and IMU 200 Hz; camera frames are delivered
    /// `delay` seconds after their sample time (arrival order ≠ sample
    /// order); `visible(t)` chooses occlusion. Returns per IMU sample
    /// (t, reading).
    fn run(
        seconds: f64,
        delay: f64,
        visible: impl Fn(f64) -> bool,
    ) -> (OptoFusion, Vec<(f64, OptoReading)>) {
        let mut f = OptoFusion::new(spec()).unwrap();
        let mut imu = ImuModel::new(ImuModelConfig {
            gyro_noise_rad_s: 0.002,
            ..ImuModelConfig::ideal()
        });
        let t0 = 10.0;
        let mut out = Vec::new();
        let (mut k_imu, mut k_cam) = (0u64, 0u64);
        loop {
            let t_imu = t0 + k_imu as f64 / 200.0;
            // A skew: the camera clock's frames are stamped 1.7 ms off the
            // IMU's grid.
            let t_cam = t0 + 0.0017 + k_cam as f64 / 60.0;
            if t_imu > t0 + seconds {
                break;
            }
            if t_cam + delay <= t_imu {
                let mut b = blobs_at(t_cam, k_cam % 3 == 1);
                if !visible(t_cam) {
                    b.count = 0;
                }
                f.frame(ns(t_cam), &b);
                k_cam += 1;
            } else {
                let m = marg_at(&mut imu, t_imu);
                if let Ok(r) = f.marg(ns(t_imu), &m) {
                    out.push((t_imu - t0, r));
                }
                k_imu += 1;
            }
        }
        (f, out)
    }

    fn errors(t: f64, r: &OptoReading) -> (f64, f64) {
        let (c, q, _) = truth(t + 10.0);
        let p = r.position.unwrap();
        let dp = ((p.x - c[0]).powi(2) + (p.y - c[1]).powi(2) + (p.z - c[2]).powi(2)).sqrt();
        let da = quat::angle_between(&to_arr(&r.rotation), &q);
        (dp, da)
    }

    #[test]
    fn tracks_the_palm_with_skewed_rates_and_late_frames() {
        // Frames arrive 30 ms late: ~6 IMU samples after their sample time.
        let (f, out) = run(6.0, 0.030, |_| true);
        let c = f.counters();
        assert!(c.frames_used > 300, "{c:?}");
        assert_eq!(
            c.frames_unaligned + c.frames_refused + c.frames_bad,
            0,
            "{c:?}"
        );
        let mut worst = (0.0f64, 0.0f64);
        let (mut ss, mut n) = (0.0, 0.0);
        for (t, r) in out.iter().filter(|(t, _)| *t > 2.0) {
            assert_eq!(r.mode, OptoMode::OpticalInertial, "{t}");
            assert_ne!(r.contributors & Contributors::OPTICAL, 0);
            let (dp, da) = errors(*t, r);
            worst = (worst.0.max(dp), worst.1.max(da));
            ss += dp * dp;
            n += 1.0;
        }
        let rms = (ss / n).sqrt();
        eprintln!("position rms {rms:.4} m, worst {worst:?}");
        // Integer-pixel centroids at 320×240 with f = 300 px and the LEDs
        // 6 cm apart ~65 cm from the camera: the LED distance is ~28 px, so
        // a ±0.7 px error moves the depth by ~1.6 cm; the frames are also
        // 30–47 ms old at 5–8 cm/s. The bounds are those, not the tracker's.
        assert!(
            rms < 0.015 && worst.0 < 0.04,
            "position rms {rms}, worst {worst:?}"
        );
        assert!(worst.1 < 3f64.to_radians(), "orientation error {worst:?}");
    }

    #[test]
    fn frames_use_the_orientation_at_their_sample_time() {
        // Same frames, delivered 0 ms and 80 ms late: with alignment by
        // t_sample the heading correction sequence is identical up to
        // the IMU history being further ahead.
        let (a, _) = run(3.0, 0.0, |_| true);
        let (b, _) = run(3.0, 0.080, |_| true);
        assert!(
            (a.heading_correction() - b.heading_correction()).abs() < 0.02,
            "{} vs {}",
            a.heading_correction(),
            b.heading_correction()
        );
    }

    #[test]
    fn occlusion_holds_the_position_and_recovers() {
        let visible = |t: f64| !(3.0..4.0).contains(&(t - 10.0));
        let (_, out) = run(6.0, 0.010, visible);
        let during: Vec<_> = out
            .iter()
            .filter(|(t, _)| (3.2..3.95).contains(t))
            .collect();
        assert!(!during.is_empty());
        let held = during[0].1.position.unwrap();
        for (t, r) in &during {
            assert_eq!(r.mode, OptoMode::InertialOnly, "{t}");
            assert_eq!(r.contributors & Contributors::OPTICAL, 0);
            assert_ne!(r.contributors & Contributors::INERTIAL, 0);
            assert_eq!(r.position.unwrap(), held, "{t}");
            // Orientation continues from the IMU.
            let (_, da) = errors(*t, r);
            assert!(da < 3f64.to_radians(), "{t}: {da}");
        }
        for (t, r) in out.iter().filter(|(t, _)| *t > 4.2) {
            assert_eq!(r.mode, OptoMode::OpticalInertial, "{t}");
            let (dp, _) = errors(*t, r);
            assert!(dp < 0.04, "{t}: {dp}");
        }
    }

    #[test]
    fn led_blobs_takes_the_two_largest_then_brightest() {
        let blob = |u: f32, size: f32, intensity: f32| Blob {
            u_px: u,
            v_px: 10.0,
            size_px: size,
            intensity,
        };
        let mut blobs = [Blob::default(); MAX_BLOBS];
        blobs[..5].copy_from_slice(&[
            blob(1.0, 2.0, 0.5),
            blob(2.0, 5.0, 0.5),
            blob(3.0, 3.0, 0.5),
            blob(4.0, 5.0, 0.9),
            blob(5.0, 1.0, 1.0),
        ]);
        let b = Blobs {
            image_w_px: 320,
            image_h_px: 240,
            count: 5,
            reserved: 0,
            blobs,
        };
        let p = led_blobs(&b).unwrap().unwrap();
        assert_eq!((p.p1[0], p.p2[0]), (4.0, 2.0));
        // Fewer than two: none; a bad one anywhere: refused.
        let one = Blobs { count: 1, ..b };
        assert_eq!(led_blobs(&one), Ok(None));
        let mut bad = b;
        bad.blobs[4].v_px = f32::NAN;
        assert_eq!(led_blobs(&bad), Err(BadBlob));
        // Three equal blobs: the first two, in order.
        let mut equal = b;
        for k in 0..3 {
            equal.blobs[k] = blob(k as f32, 2.0, 0.5);
        }
        equal.count = 3;
        let p = led_blobs(&equal).unwrap().unwrap();
        assert_eq!((p.p1[0], p.p2[0]), (0.0, 1.0));
    }

    #[test]
    fn bad_blobs_are_counted_not_used() {
        let mut f = OptoFusion::new(spec()).unwrap();
        let mut b = blobs_at(10.0, false);
        b.blobs[0].u_px = f32::NAN;
        f.frame(1, &b);
        b.blobs[0].u_px = 400.0;
        f.frame(2, &b);
        assert_eq!(f.counters().frames_bad, 2);
        assert_eq!(f.mode_at(3), OptoMode::OrientationOnly);
    }

    #[test]
    fn a_frame_far_ahead_of_the_imu_is_dropped_after_the_documented_wait() {
        let mut f = OptoFusion::new(spec()).unwrap();
        let mut imu = ImuModel::new(ImuModelConfig::ideal());
        for k in 0..=200 {
            let t = 10.0 + f64::from(k) / 200.0;
            f.marg(ns(t), &marg_at(&mut imu, t)).unwrap();
        }
        // The newest IMU sample is at 11.0 s: a frame stamped 200 ms ahead
        // (spec: max_wait 50 ms) is dropped as unaligned, not kept waiting.
        f.frame(ns(11.2), &blobs_at(11.2, false));
        assert_eq!(f.counters().frames_unaligned, 1);
        // One 30 ms ahead waits for the IMU to catch up.
        f.frame(ns(11.03), &blobs_at(11.03, false));
        assert_eq!(f.counters().frames_unaligned, 1);
    }
}
