//! `[devices.<id>.blob]`: options of the IR blob camera driver
//! (`driver = "blob"`, binary `trackbus-blob`).
//!
//! ```toml
//! [devices.cam]
//! driver = "blob"
//! rate_hz = 60                      # frames per second
//! [devices.cam.blob]
//! source = "v4l2"                   # "v4l2", "files" or "sim"
//! leds = 2                          # blobs a good frame has
//! threshold = 100                   # grey level: pixels >= threshold are LED
//! min_area_px = 3                   # smaller blobs are removed (specks)
//! max_area_px = 4000                # larger blobs are refused (lamps)
//! [devices.cam.blob.v4l2]
//! device = "/dev/video0"
//! width = 320
//! height = 240
//! format = "auto"                   # or "grey", "yuyv", "uyvy"
//! controls = [{ name = "exposure_auto", value = 1 }, { name = "exposure_absolute", value = 20 }]
//! ```
//!
//! Image sequences: `[devices.cam.blob.files] path = "frames"` (a directory
//! of `.pgm`/`.png` files, taken in name order, or one file). The simulated
//! camera: `[devices.cam.blob.sim]`, see [`BlobSimOptions`].

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::lab::sim::{Offset, SimSensor};
use crate::motion::TimeBase;

/// Most LEDs the driver tracks (identities are kept by trying every
/// assignment, which is cheap up to this many).
pub const MAX_LEDS: usize = 4;

/// Where the frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameSource {
    /// A Video4Linux2 camera (`[devices.<id>.blob.v4l2]`).
    V4l2,
    /// Image files on disk, PGM or PNG (`[devices.<id>.blob.files]`).
    Files,
    /// The simulated IR camera (`[devices.<id>.blob.sim]`).
    #[default]
    Sim,
}

impl FrameSource {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::V4l2 => "v4l2",
            Self::Files => "files",
            Self::Sim => "sim",
        }
    }
}

/// How a blob's centre is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CentroidMode {
    /// Each pixel weighs `grey − threshold + 1` (sub-pixel; the default).
    #[default]
    Weighted,
    /// Each pixel of the blob weighs 1 (the binary centre of mass).
    Binary,
}

/// Options of `driver = "blob"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlobOptions {
    /// Where the frames come from.
    #[serde(default)]
    pub source: FrameSource,
    /// Sensor index the samples are published under.
    #[serde(default)]
    pub sensor: u16,
    /// LEDs on the tracked body: a frame with another number of blobs is
    /// counted and not published.
    #[serde(default = "default_leds")]
    pub leds: usize,
    /// Grey level (0–255) at or above which a pixel belongs to an LED.
    #[serde(default = "default_threshold")]
    pub threshold: u8,
    /// Blobs of fewer pixels are removed (sensor specks, hot pixels).
    #[serde(default = "default_min_area")]
    pub min_area_px: u32,
    /// Blobs of more pixels (after hole filling) are not LEDs (a lamp, a
    /// window, a reflection): they count as blobs, so the frame is refused.
    #[serde(default = "default_max_area")]
    pub max_area_px: u32,
    /// Fill holes inside blobs (dark specks in a bright LED image).
    #[serde(default = "default_true")]
    pub fill_holes: bool,
    /// How the centre of a blob is computed.
    #[serde(default)]
    pub centroid: CentroidMode,
    /// LED identity: a blob farther than this from where an LED was
    /// predicted means the track is lost; identities are assigned afresh
    /// (LED 0 = leftmost), pixels.
    #[serde(default = "default_max_jump")]
    pub max_jump_px: f64,
    /// LED identity: after this long without a good frame the track is
    /// dropped and identities are assigned afresh, ms.
    #[serde(default = "default_track_timeout")]
    pub track_timeout_ms: u64,
    /// `source = "v4l2"`: the camera.
    #[serde(default)]
    pub v4l2: Option<V4l2Options>,
    /// `source = "files"`: the image sequence.
    #[serde(default)]
    pub files: Option<FilesOptions>,
    /// `source = "sim"`: the simulated camera.
    #[serde(default)]
    pub sim: Option<BlobSimOptions>,
}

fn default_true() -> bool {
    true
}
fn default_leds() -> usize {
    2
}
fn default_threshold() -> u8 {
    100
}
fn default_min_area() -> u32 {
    3
}
fn default_max_area() -> u32 {
    4000
}
fn default_max_jump() -> f64 {
    40.0
}
fn default_track_timeout() -> u64 {
    500
}

impl Default for BlobOptions {
    fn default() -> Self {
        Self {
            source: FrameSource::default(),
            sensor: 0,
            leds: default_leds(),
            threshold: default_threshold(),
            min_area_px: default_min_area(),
            max_area_px: default_max_area(),
            fill_holes: true,
            centroid: CentroidMode::default(),
            max_jump_px: default_max_jump(),
            track_timeout_ms: default_track_timeout(),
            v4l2: None,
            files: None,
            sim: None,
        }
    }
}

/// Pixel format asked of a V4L2 camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PixelFormatChoice {
    /// The best the camera offers at the size and rate: grey, then YUYV,
    /// then UYVY.
    #[default]
    Auto,
    /// 8-bit grey (`GREY`, IR cameras).
    Grey,
    /// YUYV 4:2:2 (most webcams, the PS3 Eye); the Y plane is used.
    Yuyv,
    /// UYVY 4:2:2; the Y plane is used.
    Uyvy,
}

impl PixelFormatChoice {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Grey => "grey",
            Self::Yuyv => "yuyv",
            Self::Uyvy => "uyvy",
        }
    }
}

/// One camera control set before streaming.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSetting {
    /// A control name (`exposure_auto`, `exposure_absolute`, `gain`,
    /// `autogain`, `brightness`, `contrast`, `power_line_frequency`,
    /// `white_balance_automatic`) or a numeric V4L2 control id (`0x009a0902`).
    pub name: String,
    /// Its value.
    pub value: i32,
}

/// `[devices.<id>.blob.v4l2]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct V4l2Options {
    /// The video device; a `/dev/v4l/by-id/...` link survives re-plugging.
    #[serde(default = "default_video_device")]
    pub device: PathBuf,
    /// Frame width asked for, pixels.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Frame height asked for, pixels.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Pixel format asked for.
    #[serde(default)]
    pub format: PixelFormatChoice,
    /// Controls set before streaming, in order (manual exposure first
    /// turns automatic exposure off on most UVC cameras).
    #[serde(default)]
    pub controls: Vec<ControlSetting>,
    /// Added to the kernel's frame timestamp to give the sample time, ms:
    /// for cameras that stamp the end of the frame, minus half a frame
    /// period puts the stamp at mid-exposure. May be negative.
    #[serde(default)]
    pub timestamp_offset_ms: f64,
    /// Without a frame for this long the camera is closed and opened again, ms.
    #[serde(default = "default_frame_timeout")]
    pub frame_timeout_ms: u64,
}

fn default_video_device() -> PathBuf {
    PathBuf::from("/dev/video0")
}
fn default_width() -> u32 {
    320
}
fn default_height() -> u32 {
    240
}
fn default_frame_timeout() -> u64 {
    2000
}

impl Default for V4l2Options {
    fn default() -> Self {
        Self {
            device: default_video_device(),
            width: default_width(),
            height: default_height(),
            format: PixelFormatChoice::default(),
            controls: Vec::new(),
            timestamp_offset_ms: 0.0,
            frame_timeout_ms: default_frame_timeout(),
        }
    }
}

/// `[devices.<id>.blob.files]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilesOptions {
    /// A directory of `.pgm` and `.png` files (taken in name order: pad the
    /// numbers, `frame_0001.png`), or one image file. Relative to the lab file.
    pub path: PathBuf,
    /// Start again after the last frame; otherwise the driver stops there.
    #[serde(default, rename = "loop")]
    pub repeat: bool,
}

/// `[devices.<id>.blob.sim]`: a simulated IR camera, a real model of one: a
/// pinhole camera looking at the LEDs on a moving hand, with lens blur,
/// sensor saturation, noise, 8-bit quantisation, glare, stray reflections
/// and occlusion. It publishes the ground truth on `<bus>/v1/truth/<id>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlobSimOptions {
    /// Image width, pixels.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Image height, pixels.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Focal length along u, pixels.
    #[serde(default = "default_focal")]
    pub fx_px: f64,
    /// Focal length along v, pixels.
    #[serde(default = "default_focal")]
    pub fy_px: f64,
    /// Principal point u, pixels from the left edge [default: width / 2].
    #[serde(default)]
    pub cx_px: Option<f64>,
    /// Principal point v, pixels from the top edge [default: height / 2].
    #[serde(default)]
    pub cy_px: Option<f64>,
    /// Where the camera is: `display_from_camera`. The camera frame is
    /// x right in the image, y down in the image, z along the optical axis.
    /// Default: 0.5 m above the default hand position looking straight
    /// down (display −y), image up towards the screen.
    #[serde(default = "default_camera")]
    pub camera: Offset,
    /// The hand's motion (the same trajectories and CSV scripts as the
    /// simulated tracker's sensors; its `mount` is not used).
    #[serde(default = "default_hand")]
    pub hand: SimSensor,
    /// LED positions on the hand, metres, in the hand's frame; LED `i` of
    /// the ground truth is entry `i`.
    #[serde(default = "default_leds_m")]
    pub leds_m: Vec<[f64; 3]>,
    /// Radius of an LED's bright spot (LED and diffuser), metres.
    #[serde(default = "default_led_radius")]
    pub led_radius_m: f64,
    /// Lens blur: standard deviation of the point spread, pixels.
    #[serde(default = "default_blur")]
    pub blur_px: f64,
    /// How far the LED overdrives the sensor: the spot's peak is this many
    /// times full scale (clipped at 255), so the core saturates.
    #[serde(default = "default_gain")]
    pub led_gain: f64,
    /// Background grey level.
    #[serde(default = "default_background")]
    pub background: f64,
    /// Sensor noise: standard deviation, grey levels.
    #[serde(default = "default_noise")]
    pub noise: f64,
    /// Glare: a halo around each LED, its peak as a fraction of full scale.
    #[serde(default = "default_glare")]
    pub glare: f64,
    /// Glare halo radius (standard deviation), pixels.
    #[serde(default = "default_glare_radius")]
    pub glare_radius_px: f64,
    /// Probability that a frame has a stray bright reflection (a third blob).
    #[serde(default)]
    pub stray: f64,
    /// Occlusion: every `occlude_every_s` of motion time ...
    #[serde(default)]
    pub occlude_every_s: f64,
    /// ... LED `occlude_led` is hidden for this long, s (0 = never).
    #[serde(default)]
    pub occlude_for_s: f64,
    /// The LED hidden.
    #[serde(default)]
    pub occlude_led: usize,
    /// Time from the middle of the exposure to the frame reaching the
    /// driver, ms (frames are stamped with the exposure time).
    #[serde(default = "default_latency")]
    pub latency_ms: f64,
    /// Where motion time 0 is: `start` (when the driver starts streaming) or
    /// `monotonic` (`CLOCK_MONOTONIC − epoch_s`, the same in every process:
    /// use it with a simulated IMU of the same hand).
    #[serde(default)]
    pub time_base: TimeBase,
    /// For `time_base = "monotonic"`: the `CLOCK_MONOTONIC` second that is
    /// motion time 0.
    #[serde(default)]
    pub epoch_s: f64,
    /// Random seed; 0 picks one from the clock.
    #[serde(default)]
    pub seed: u64,
}

fn default_focal() -> f64 {
    300.0
}
fn default_camera() -> Offset {
    Offset {
        translation_m: [0.0, 0.5, 0.5],
        rotation_deg: [90.0, 0.0, 0.0],
    }
}
fn default_hand() -> SimSensor {
    SimSensor {
        trajectory: crate::lab::Trajectory::FigureEight,
        center_m: [0.0, 0.0, 0.5],
        radius_m: 0.08,
        period_s: 6.0,
        ..SimSensor::default()
    }
}
fn default_leds_m() -> Vec<[f64; 3]> {
    vec![[-0.03, 0.0, 0.0], [0.03, 0.0, 0.0]]
}
fn default_led_radius() -> f64 {
    0.003
}
fn default_blur() -> f64 {
    0.8
}
fn default_gain() -> f64 {
    3.0
}
fn default_background() -> f64 {
    12.0
}
fn default_noise() -> f64 {
    2.0
}
fn default_glare() -> f64 {
    0.15
}
fn default_glare_radius() -> f64 {
    5.0
}
fn default_latency() -> f64 {
    8.0
}

impl Default for BlobSimOptions {
    fn default() -> Self {
        Self {
            width: default_width(),
            height: default_height(),
            fx_px: default_focal(),
            fy_px: default_focal(),
            cx_px: None,
            cy_px: None,
            camera: default_camera(),
            hand: default_hand(),
            leds_m: default_leds_m(),
            led_radius_m: default_led_radius(),
            blur_px: default_blur(),
            led_gain: default_gain(),
            background: default_background(),
            noise: default_noise(),
            glare: default_glare(),
            glare_radius_px: default_glare_radius(),
            stray: 0.0,
            occlude_every_s: 0.0,
            occlude_for_s: 0.0,
            occlude_led: 0,
            latency_ms: default_latency(),
            time_base: TimeBase::default(),
            epoch_s: 0.0,
            seed: 0,
        }
    }
}

impl BlobSimOptions {
    /// Principal point u.
    pub fn cx(&self) -> f64 {
        self.cx_px.unwrap_or(f64::from(self.width) / 2.0)
    }
    /// Principal point v.
    pub fn cy(&self) -> f64 {
        self.cy_px.unwrap_or(f64::from(self.height) / 2.0)
    }
}

/// Largest frame side the driver accepts, pixels.
pub const MAX_SIDE_PX: u32 = 4096;

impl BlobOptions {
    /// Problems a parser cannot see, described for the user.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.leds == 0 || self.leds > MAX_LEDS {
            out.push(format!("leds = {} must be 1 to {MAX_LEDS}", self.leds));
        }
        if self.threshold == 0 {
            out.push("threshold = 0 makes every pixel an LED; use 1 to 255".into());
        }
        if self.min_area_px == 0 {
            out.push("min_area_px = 0: use at least 1".into());
        }
        if self.max_area_px < self.min_area_px {
            out.push(format!(
                "max_area_px = {} is below min_area_px = {}",
                self.max_area_px, self.min_area_px
            ));
        }
        if !(self.max_jump_px.is_finite() && self.max_jump_px > 0.0) {
            out.push(format!("max_jump_px = {} must be > 0", self.max_jump_px));
        }
        if self.track_timeout_ms > 3_600_000 {
            out.push(format!(
                "track_timeout_ms = {} must be at most 3600000",
                self.track_timeout_ms
            ));
        }
        let tables = [
            (FrameSource::V4l2, self.v4l2.is_some()),
            (FrameSource::Files, self.files.is_some()),
            (FrameSource::Sim, self.sim.is_some()),
        ];
        for (src, present) in tables {
            if present && src != self.source {
                out.push(format!(
                    "a [blob.{}] table but source = {:?}; remove the table or change the source",
                    src.as_str(),
                    self.source.as_str()
                ));
            }
        }
        match self.source {
            FrameSource::V4l2 => {
                let v = self.v4l2.clone().unwrap_or_default();
                for (k, n) in [("width", v.width), ("height", v.height)] {
                    if n == 0 || n > MAX_SIDE_PX {
                        out.push(format!("v4l2.{k} = {n} must be 1 to {MAX_SIDE_PX}"));
                    }
                }
                if !(v.timestamp_offset_ms.is_finite() && v.timestamp_offset_ms.abs() <= 1000.0) {
                    out.push(format!(
                        "v4l2.timestamp_offset_ms = {} must be within ±1000",
                        v.timestamp_offset_ms
                    ));
                }
                if !(10..=600_000).contains(&v.frame_timeout_ms) {
                    out.push(format!(
                        "v4l2.frame_timeout_ms = {} must be 10 to 600000",
                        v.frame_timeout_ms
                    ));
                }
            }
            FrameSource::Files => {
                if self.files.is_none() {
                    out.push(
                        "source = \"files\" needs a [devices.<id>.blob.files] table with `path`"
                            .into(),
                    );
                }
            }
            FrameSource::Sim => {
                let s = self.sim.clone().unwrap_or_default();
                out.extend(s.problems(self.leds));
            }
        }
        out
    }
}

impl BlobSimOptions {
    /// Problems of the simulated camera's options; `leds` is the driver's.
    pub fn problems(&self, leds: usize) -> Vec<String> {
        let mut out = Vec::new();
        for (k, n) in [("width", self.width), ("height", self.height)] {
            if !(8..=MAX_SIDE_PX).contains(&n) {
                out.push(format!("sim.{k} = {n} must be 8 to {MAX_SIDE_PX}"));
            }
        }
        let positive = [
            ("fx_px", self.fx_px),
            ("fy_px", self.fy_px),
            ("led_radius_m", self.led_radius_m),
            ("led_gain", self.led_gain),
            ("glare_radius_px", self.glare_radius_px),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                out.push(format!("sim.{k} = {v} must be a finite number > 0"));
            }
        }
        let non_negative = [
            ("blur_px", self.blur_px),
            ("noise", self.noise),
            ("glare", self.glare),
            ("occlude_every_s", self.occlude_every_s),
            ("occlude_for_s", self.occlude_for_s),
            ("latency_ms", self.latency_ms),
        ];
        for (k, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                out.push(format!("sim.{k} = {v} must be a finite number >= 0"));
            }
        }
        if !(self.background.is_finite() && (0.0..=255.0).contains(&self.background)) {
            out.push(format!(
                "sim.background = {} must be 0 to 255",
                self.background
            ));
        }
        if !(0.0..=1.0).contains(&self.stray) {
            out.push(format!("sim.stray = {} must be 0 to 1", self.stray));
        }
        if self.latency_ms > 1000.0 {
            out.push(format!(
                "sim.latency_ms = {} must be at most 1000",
                self.latency_ms
            ));
        }
        if self.blur_px > 50.0 || self.glare_radius_px > 100.0 {
            out.push("sim.blur_px must be at most 50 and sim.glare_radius_px at most 100".into());
        }
        for (k, v) in [("cx_px", self.cx_px), ("cy_px", self.cy_px)] {
            if let Some(v) = v
                && !v.is_finite()
            {
                out.push(format!("sim.{k} = {v} must be finite"));
            }
        }
        if !self.epoch_s.is_finite() {
            out.push(format!("sim.epoch_s = {} must be finite", self.epoch_s));
        }
        if self.leds_m.len() != leds {
            out.push(format!(
                "sim.leds_m has {} LEDs but leds = {leds}",
                self.leds_m.len()
            ));
        }
        if self.leds_m.iter().flatten().any(|v| !v.is_finite()) {
            out.push("sim.leds_m holds a non-finite number".into());
        }
        if self.occlude_for_s > 0.0 && self.occlude_led >= self.leds_m.len() {
            out.push(format!(
                "sim.occlude_led = {} but there are {} LEDs",
                self.occlude_led,
                self.leds_m.len()
            ));
        }
        if !self.camera.is_finite() {
            out.push("sim.camera holds a non-finite number".into());
        }
        // The hand is checked as a simulated tracker's sensor is.
        let as_sim = crate::lab::SimOptions {
            sensors: vec![self.hand.clone()],
            ..crate::lab::SimOptions::default()
        };
        for p in as_sim.problems() {
            out.push(format!("sim.hand: {}", p.replace("sensors[0]", "hand")));
        }
        if self.hand.trajectory == crate::lab::Trajectory::RandomWalk {
            out.push(
                "sim.hand: trajectory = \"random-walk\" is not a function of time; the camera needs one that is (static, circle, figure-eight, csv or hold)"
                    .into(),
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> BlobOptions {
        toml::from_str(text).expect("parses")
    }

    #[test]
    fn defaults_are_valid_and_the_paper_setup() {
        let o = parse("");
        assert_eq!(o.source, FrameSource::Sim);
        assert_eq!(o.leds, 2);
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        let s = BlobSimOptions::default();
        assert_eq!((s.width, s.height), (320, 240));
        assert_eq!((s.cx(), s.cy()), (160.0, 120.0));
    }

    #[test]
    fn mistakes_are_named() {
        let cases = [
            ("leds = 0", "leds = 0"),
            ("leds = 9", "leds = 9"),
            ("threshold = 0", "threshold = 0"),
            ("min_area_px = 10\nmax_area_px = 5", "below min_area_px"),
            ("source = \"files\"", "needs a [devices.<id>.blob.files]"),
            (
                "source = \"v4l2\"\n[sim]\nwidth = 10",
                "a [blob.sim] table but source",
            ),
            (
                "[sim]\nleds_m = [[0.0, 0.0, 0.0]]",
                "has 1 LEDs but leds = 2",
            ),
            ("[sim]\nfx_px = -1.0", "sim.fx_px"),
            ("[sim]\nstray = 2.0", "sim.stray"),
            (
                "[sim]\nhand = { trajectory = \"random-walk\" }",
                "random-walk",
            ),
            ("[sim]\nhand = { period_s = 0.0 }", "hand.period_s"),
            ("[sim]\nocclude_for_s = 1.0\nocclude_led = 5", "occlude_led"),
            ("source = \"v4l2\"\n[v4l2]\nwidth = 0", "v4l2.width"),
        ];
        for (text, needle) in cases {
            let p = parse(text).problems();
            assert!(
                p.iter().any(|m| m.contains(needle)),
                "{text:?}: wanted {needle:?} in {p:?}"
            );
        }
        assert!(toml::from_str::<BlobOptions>("colour = 1").is_err());
        assert!(toml::from_str::<BlobOptions>("source = \"webcam\"").is_err());
    }
}
