//! The simulated IR camera: a model of the paper's set-up (a webcam with
//! its IR filter removed, above two IR LEDs on a hand).
//!
//! Each frame: the hand's pose at the frame's motion time (the shared
//! trajectories of [`trackbus_support::motion`]), each LED projected
//! through a pinhole camera (`u = fx·x/z + cx`, `v = fy·y/z + cy`, camera
//! frame x right, y down, z forward; u, v from the image's left and top
//! edges), drawn as a spot whose size is the LED's radius seen at its
//! depth blurred by the lens (`σ² = blur² + (r/2)²`), overdriving the
//! sensor by `led_gain` so the core saturates, with a glare halo, each
//! pixel integrated over its area (3×3 samples), on a background with
//! Gaussian sensor noise, quantised to 8 bits. Optionally a stray
//! reflection (a third blob) and scheduled occlusion of one LED. The exact
//! projections are the ground truth.

use std::path::Path;

use nalgebra::{Isometry3, Point3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use trackbus_support::lab::Trajectory;
use trackbus_support::lab::blob::{BlobSimOptions, MAX_LEDS};
use trackbus_support::motion::{self, Script, ScriptError};

use crate::frame::GrayFrame;

/// Why the simulated camera cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The hand's CSV script cannot be used.
    #[error("the hand's CSV script cannot be used")]
    Script(#[from] ScriptError),
}

/// What the simulated camera knows about one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimTruth {
    /// The hand's pose, display coordinates (`display_from_hand`).
    pub hand: Isometry3<f64>,
    /// Each LED's exact projection (u, v pixels), `None` when it is not
    /// seen: hidden, behind the camera or off the image.
    pub leds: [Option<[f64; 2]>; MAX_LEDS],
    /// Each LED's projection whether seen or not (`None` behind the camera).
    pub projected: [Option<[f64; 2]>; MAX_LEDS],
    /// Spot radius of each LED, pixels.
    pub radius_px: [f64; MAX_LEDS],
    /// LEDs in the model.
    pub count: usize,
    /// A stray reflection was drawn.
    pub stray: bool,
}

impl SimTruth {
    /// LEDs seen.
    pub fn visible(&self) -> usize {
        self.leds[..self.count].iter().flatten().count()
    }
}

const NOISE_TABLE: usize = 1 << 14;
const SUB: usize = 3;

/// The simulated camera.
#[derive(Debug)]
pub struct SimCamera {
    o: BlobSimOptions,
    camera_from_display: Isometry3<f64>,
    script: Option<Script>,
    tremor: [f64; 6],
    rng: StdRng,
    noise: Vec<f32>,
}

impl SimCamera {
    /// The camera of `options`; a CSV script path is resolved against
    /// `base_dir`. `seed` drives the noise (the tremor of a `hold` comes
    /// from the options' seed, as a simulated IMU's would).
    pub fn new(options: &BlobSimOptions, base_dir: &Path, seed: u64) -> Result<Self, SimError> {
        let script = match (&options.hand.trajectory, &options.hand.csv) {
            (Trajectory::Csv, Some(p)) => {
                let path = if p.is_absolute() {
                    p.clone()
                } else {
                    base_dir.join(p)
                };
                Some(Script::load(&path)?)
            }
            _ => None,
        };
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = (0..NOISE_TABLE)
            .map(|_| (rng.sample::<f64, _>(StandardNormal) * options.noise) as f32)
            .collect();
        Ok(Self {
            camera_from_display: options.camera.isometry().inverse(),
            tremor: motion::tremor_phases(options.seed, 0),
            o: options.clone(),
            script,
            rng,
            noise,
        })
    }

    /// Image size.
    pub fn size(&self) -> (u32, u32) {
        (self.o.width, self.o.height)
    }

    /// The hand's pose at motion time `t_s`.
    pub fn hand(&self, t_s: f64) -> Isometry3<f64> {
        motion::path_pose(&self.o.hand, t_s, self.script.as_ref(), &self.tremor).unwrap_or_else(
            || {
                // Refused by the options' check; hold still if it comes anyway.
                Isometry3::translation(
                    self.o.hand.center_m[0],
                    self.o.hand.center_m[1],
                    self.o.hand.center_m[2],
                )
            },
        )
    }

    /// Projection of a display point: pixels and depth; `None` behind the
    /// camera (or closer than 1 cm).
    pub fn project(&self, p_display: &Point3<f64>) -> Option<([f64; 2], f64)> {
        let p = self.camera_from_display * p_display;
        if p.z < 0.01 {
            return None;
        }
        Some((
            [
                self.o.fx_px * p.x / p.z + self.o.cx(),
                self.o.fy_px * p.y / p.z + self.o.cy(),
            ],
            p.z,
        ))
    }

    /// True when LED `i` is hidden at motion time `t_s`.
    pub fn occluded(&self, i: usize, t_s: f64) -> bool {
        let o = &self.o;
        i == o.occlude_led
            && o.occlude_for_s > 0.0
            && o.occlude_every_s > 0.0
            && t_s.rem_euclid(o.occlude_every_s) < o.occlude_for_s
    }

    /// The exact LED projections at motion time `t_s`, without drawing.
    pub fn truth(&self, t_s: f64) -> SimTruth {
        let hand = self.hand(t_s);
        let n = self.o.leds_m.len().min(MAX_LEDS);
        let mut t = SimTruth {
            hand,
            leds: [None; MAX_LEDS],
            projected: [None; MAX_LEDS],
            radius_px: [0.0; MAX_LEDS],
            count: n,
            stray: false,
        };
        let (w, h) = (f64::from(self.o.width), f64::from(self.o.height));
        for i in 0..n {
            let p = hand * Point3::from(self.o.leds_m[i]);
            if let Some((uv, z)) = self.project(&p) {
                t.projected[i] = Some(uv);
                t.radius_px[i] = self.o.fx_px * self.o.led_radius_m / z;
                let inside = uv[0] >= 0.0 && uv[0] < w && uv[1] >= 0.0 && uv[1] < h;
                if inside && !self.occluded(i, t_s) {
                    t.leds[i] = Some(uv);
                }
            }
        }
        t
    }

    /// Draws the frame at motion time `t_s` into `frame`; its ground truth.
    pub fn render(&mut self, t_s: f64, frame: &mut GrayFrame) -> SimTruth {
        let (w, h) = (self.o.width, self.o.height);
        frame.resize(w, h);
        // Background with sensor noise, a random stretch of the table per row.
        let bg = self.o.background as f32;
        for y in 0..h {
            let start = self.rng.random_range(0..NOISE_TABLE - w as usize);
            let row = &mut frame.data_mut()[(y * w) as usize..((y + 1) * w) as usize];
            for (px, n) in row.iter_mut().zip(&self.noise[start..start + w as usize]) {
                *px = (bg + n).round().clamp(0.0, 255.0) as u8;
            }
        }
        let mut truth = self.truth(t_s);
        for i in 0..truth.count {
            if let (Some(uv), true) = (truth.projected[i], !self.occluded(i, t_s)) {
                let sigma = (self.o.blur_px.powi(2) + (truth.radius_px[i] / 2.0).powi(2)).sqrt();
                self.spot(frame, uv, sigma.max(0.3), self.o.led_gain, self.o.glare);
            }
        }
        if self.o.stray > 0.0 && self.rng.random::<f64>() < self.o.stray {
            let u = self.rng.random_range(8.0..f64::from(w) - 8.0);
            let v = self.rng.random_range(8.0..f64::from(h) - 8.0);
            self.spot(frame, [u, v], 1.2, 3.0, 0.0);
            truth.stray = true;
        }
        truth
    }

    /// Adds a saturating spot with a glare halo centred at `uv`.
    fn spot(&self, frame: &mut GrayFrame, uv: [f64; 2], sigma: f64, gain: f64, glare: f64) {
        let g = self.o.glare_radius_px;
        let reach = if glare > 0.0 {
            (4.0 * sigma).max(3.0 * g)
        } else {
            4.0 * sigma
        };
        let (w, h) = (frame.width() as i64, frame.height() as i64);
        let x0 = ((uv[0] - reach).floor() as i64).max(0);
        let x1 = ((uv[0] + reach).ceil() as i64).min(w - 1);
        let y0 = ((uv[1] - reach).floor() as i64).max(0);
        let y1 = ((uv[1] + reach).ceil() as i64).min(h - 1);
        let bg = self.o.background;
        let (k_spot, k_glare) = (-0.5 / (sigma * sigma), -0.5 / (g * g));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let mut acc = 0.0;
                for sy in 0..SUB {
                    let py = y as f64 + (sy as f64 + 0.5) / SUB as f64 - uv[1];
                    for sx in 0..SUB {
                        let px = x as f64 + (sx as f64 + 0.5) / SUB as f64 - uv[0];
                        let d2 = px * px + py * py;
                        let s = (gain * (k_spot * d2).exp()).min(1.0) * (255.0 - bg);
                        let halo = if glare > 0.0 {
                            glare * 255.0 * (k_glare * d2).exp()
                        } else {
                            0.0
                        };
                        acc += s + halo;
                    }
                }
                let add = acc / (SUB * SUB) as f64;
                let old = f64::from(frame.get(x as u32, y as u32));
                frame.set(
                    x as u32,
                    y as u32,
                    (old + add).round().clamp(0.0, 255.0) as u8,
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identity::LedTracker;
    use crate::pipeline::{Pipeline, PipelineConfig};
    use trackbus_support::lab::blob::BlobOptions;
    use trackbus_support::lab::{Offset, SimSensor};

    fn still(center: [f64; 3], rot_deg: [f64; 3]) -> SimSensor {
        SimSensor {
            trajectory: Trajectory::Static,
            center_m: center,
            rotation_deg: rot_deg,
            ..SimSensor::default()
        }
    }

    #[test]
    fn pinhole_projection_of_known_points() {
        let o = BlobSimOptions::default();
        let cam = SimCamera::new(&o, Path::new("."), 1).unwrap();
        // The default camera is 0.5 m above (0, 0, 0.5), looking down, image
        // up towards the screen (display −z), image right = display +x.
        let (uv, z) = cam.project(&Point3::new(0.0, 0.0, 0.5)).unwrap();
        assert!(
            (uv[0] - 160.0).abs() < 1e-9 && (uv[1] - 120.0).abs() < 1e-9,
            "{uv:?}"
        );
        assert!((z - 0.5).abs() < 1e-12);
        let (uv, _) = cam.project(&Point3::new(0.05, 0.0, 0.5)).unwrap();
        assert!(
            (uv[0] - (160.0 + 300.0 * 0.05 / 0.5)).abs() < 1e-9,
            "{uv:?}"
        );
        let (uv, _) = cam.project(&Point3::new(0.0, 0.0, 0.55)).unwrap();
        assert!(
            (uv[1] - (120.0 + 300.0 * 0.05 / 0.5)).abs() < 1e-9,
            "{uv:?}"
        );
        // Above the camera: not seen.
        assert!(cam.project(&Point3::new(0.0, 0.6, 0.5)).is_none());
    }

    /// The whole pipeline on rendered frames: sub-pixel accuracy against the
    /// rendered truth, over 40 sub-pixel positions and depths, default
    /// threshold (100). Measured: noise-free rms 0.022 px, worst 0.034 px;
    /// with the default noise (2 grey levels) and glare rms 0.011 px, worst
    /// 0.025 px. (At threshold 200 the worst is 0.12 to 0.14 px: a high
    /// threshold keeps only the saturated core, whose edge is pixel-locked.)
    #[test]
    fn centroids_match_the_rendered_truth_to_sub_pixel() {
        for (noise, glare, bound) in [(0.0, 0.0, 0.05), (2.0, 0.15, 0.05)] {
            let mut worst: f64 = 0.0;
            let mut sum2 = 0.0;
            let mut n = 0;
            for k in 0..40 {
                // Walk the hand across a few pixels in sub-pixel steps.
                let x = -0.01 + 0.0005 * k as f64;
                let o = BlobSimOptions {
                    noise,
                    glare,
                    hand: still([x, 0.0, 0.5 + 0.0003 * k as f64], [0.0, 0.0, 0.0]),
                    ..BlobSimOptions::default()
                };
                let mut cam = SimCamera::new(&o, Path::new("."), 3 + k).unwrap();
                let mut f = GrayFrame::default();
                let truth = cam.render(0.0, &mut f);
                let mut p = Pipeline::new(PipelineConfig::default());
                let d = p.process(&f).to_vec();
                assert_eq!(d.len(), 2, "noise {noise} k {k}: {d:?}");
                for led in truth.leds[..2].iter().flatten() {
                    let e = d
                        .iter()
                        .map(|b| ((b.u_px - led[0]).powi(2) + (b.v_px - led[1]).powi(2)).sqrt())
                        .fold(f64::INFINITY, f64::min);
                    worst = worst.max(e);
                    sum2 += e * e;
                    n += 1;
                }
            }
            let rms = (sum2 / n as f64).sqrt();
            eprintln!("noise {noise} glare {glare}: rms {rms:.4} px, worst {worst:.4} px");
            assert!(worst < bound, "noise {noise}: worst {worst} px (rms {rms})");
        }
    }

    #[test]
    fn occlusion_hides_one_led_and_the_frame_has_one_blob() {
        let o = BlobSimOptions {
            hand: still([0.0, 0.0, 0.5], [0.0, 0.0, 0.0]),
            occlude_every_s: 2.0,
            occlude_for_s: 0.5,
            occlude_led: 1,
            ..BlobSimOptions::default()
        };
        let mut cam = SimCamera::new(&o, Path::new("."), 4).unwrap();
        let mut f = GrayFrame::default();
        let mut p = Pipeline::new(PipelineConfig::default());
        let t = cam.render(2.2, &mut f);
        assert_eq!(t.visible(), 1);
        assert!(t.leds[1].is_none() && t.leds[0].is_some());
        assert_eq!(p.process(&f).len(), 1);
        let t = cam.render(2.7, &mut f);
        assert_eq!(t.visible(), 2);
        assert_eq!(p.process(&f).len(), 2);
    }

    #[test]
    fn stray_reflections_add_a_blob() {
        let o = BlobSimOptions {
            hand: still([0.0, 0.0, 0.5], [0.0, 0.0, 0.0]),
            stray: 1.0,
            ..BlobSimOptions::default()
        };
        let mut cam = SimCamera::new(&o, Path::new("."), 5).unwrap();
        let mut f = GrayFrame::default();
        let mut p = Pipeline::new(PipelineConfig::default());
        let mut three = 0;
        for k in 0..20 {
            let t = cam.render(k as f64 * 0.1, &mut f);
            assert!(t.stray);
            // A stray landing on an LED merges with it; most do not.
            if p.process(&f).len() == 3 {
                three += 1;
            }
        }
        assert!(
            three >= 15,
            "{three} of 20 frames had the stray as a third blob"
        );
    }

    #[test]
    fn leds_are_saturated_discs_with_the_configured_background() {
        let o = BlobSimOptions {
            hand: still([0.0, 0.0, 0.5], [0.0, 0.0, 0.0]),
            noise: 0.0,
            glare: 0.0,
            ..BlobSimOptions::default()
        };
        let mut cam = SimCamera::new(&o, Path::new("."), 6).unwrap();
        let mut f = GrayFrame::default();
        let t = cam.render(0.0, &mut f);
        let uv = t.leds[0].unwrap();
        assert_eq!(f.get(uv[0] as u32, uv[1] as u32), 255);
        assert_eq!(f.get(5, 5), o.background as u8);
        // LED 0 at hand x −3 cm: 18 px left of the centre at 0.5 m.
        assert!((uv[0] - (160.0 - 18.0)).abs() < 1e-9, "{uv:?}");
    }

    /// The hand turns half a turn about the optical axis and its LEDs swap
    /// sides in the image: pipeline plus tracker keep the identities (LED 0
    /// stays the physical LED that was leftmost at the start).
    #[test]
    fn rendered_turn_keeps_identity() {
        let o = BlobSimOptions {
            hand: SimSensor {
                trajectory: Trajectory::Circle,
                radius_m: 0.0,
                period_s: 4.0,
                center_m: [0.0, 0.0, 0.5],
                // Circle turns about display z; tip the hand so that turn
                // is about the camera's axis (display y).
                rotation_deg: [0.0, 0.0, 0.0],
                ..SimSensor::default()
            },
            camera: Offset {
                translation_m: [0.0, 0.0, 1.0],
                rotation_deg: [180.0, 0.0, 0.0],
            },
            ..BlobSimOptions::default()
        };
        let mut cam = SimCamera::new(&o, Path::new("."), 7).unwrap();
        let opts = BlobOptions::default();
        let mut p = Pipeline::new(PipelineConfig::from_options(&opts));
        let mut tracker = LedTracker::new(2, opts.max_jump_px, 500_000_000);
        let mut f = GrayFrame::default();
        let mut phys_of_led0 = None;
        for k in 0..240u64 {
            let t_s = k as f64 / 60.0;
            let truth = cam.render(t_s, &mut f);
            let d = p.process(&f).to_vec();
            assert_eq!(d.len(), 2, "frame {k}");
            let at = [[d[0].u_px, d[0].v_px], [d[1].u_px, d[1].v_px]];
            let (order, _) = tracker.assign(k * 16_666_667, &at);
            let led0 = at[order[0]];
            let phys = (0..2)
                .min_by(|&a, &b| {
                    let da = (truth.leds[a].unwrap()[0] - led0[0]).powi(2)
                        + (truth.leds[a].unwrap()[1] - led0[1]).powi(2);
                    let db = (truth.leds[b].unwrap()[0] - led0[0]).powi(2)
                        + (truth.leds[b].unwrap()[1] - led0[1]).powi(2);
                    da.total_cmp(&db)
                })
                .unwrap();
            match phys_of_led0 {
                None => phys_of_led0 = Some(phys),
                Some(p0) => assert_eq!(phys, p0, "LED 0 changed at frame {k}"),
            }
        }
    }
}
