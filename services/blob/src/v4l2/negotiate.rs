//! Choosing the camera's pixel format, frame size and frame interval from
//! what it offers, and turning its buffers into grey frames. Pure
//! functions: tested with the offers of real cameras written out, no
//! device needed.

use trackbus_support::lab::blob::PixelFormatChoice;

use super::sys::{PIX_FMT_GREY, PIX_FMT_MJPEG, PIX_FMT_UYVY, PIX_FMT_YUYV, fourcc_str};
use crate::frame::GrayFrame;

/// Frame sizes a camera offers for one format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SizeOffer {
    /// Exactly this size.
    Discrete(u32, u32),
    /// Any size in the ranges, on the steps (continuous: steps of 1).
    Stepwise {
        /// Narrowest.
        min_w: u32,
        /// Widest.
        max_w: u32,
        /// Width step.
        step_w: u32,
        /// Lowest.
        min_h: u32,
        /// Tallest.
        max_h: u32,
        /// Height step.
        step_h: u32,
    },
}

/// Frame intervals a camera offers at one format and size, seconds as
/// fractions `(numerator, denominator)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntervalOffer {
    /// Exactly this interval.
    Discrete(u32, u32),
    /// Any interval between `min` and `max` (on `step`; continuous: any).
    Stepwise {
        /// Shortest interval.
        min: (u32, u32),
        /// Longest interval.
        max: (u32, u32),
    },
}

/// What a camera offers, as the driver asks it.
pub trait Offers {
    /// Pixel formats, as fourcc codes.
    fn formats(&mut self) -> Vec<u32>;
    /// Frame sizes of `fourcc`.
    fn sizes(&mut self, fourcc: u32) -> Vec<SizeOffer>;
    /// Frame intervals of `fourcc` at `width × height`.
    fn intervals(&mut self, fourcc: u32, width: u32, height: u32) -> Vec<IntervalOffer>;
}

/// What the lab asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Want {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Frames per second.
    pub fps: f64,
    /// Pixel format.
    pub format: PixelFormatChoice,
}

/// The choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Choice {
    /// Pixel format.
    pub fourcc: u32,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Frame interval to ask for; `None` when the camera lists none.
    pub interval: Option<(u32, u32)>,
}

impl Choice {
    /// Frames per second of the chosen interval.
    pub fn fps(&self) -> Option<f64> {
        self.interval
            .filter(|(n, d)| *n > 0 && *d > 0)
            .map(|(n, d)| f64::from(d) / f64::from(n))
    }
}

/// Why no format can be chosen.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NegotiateError {
    /// The camera offers no format the driver decodes.
    #[error("the camera offers {offered}; the driver reads GREY, YUYV and UYVY{mjpeg}")]
    NoUsableFormat {
        /// What it offers.
        offered: String,
        /// A hint when it offers MJPEG.
        mjpeg: &'static str,
    },
    /// The format asked for is not offered.
    #[error("format = {asked:?} is not offered by the camera (it offers {offered})")]
    NotOffered {
        /// What the lab asks.
        asked: &'static str,
        /// What it offers.
        offered: String,
    },
    /// The format offers no frame size.
    #[error("the camera lists no frame size for {0}")]
    NoSize(String),
}

/// The formats the driver decodes, best first.
const DECODABLE: [u32; 3] = [PIX_FMT_GREY, PIX_FMT_YUYV, PIX_FMT_UYVY];

fn wanted_fourcc(c: PixelFormatChoice) -> Option<u32> {
    match c {
        PixelFormatChoice::Auto => None,
        PixelFormatChoice::Grey => Some(PIX_FMT_GREY),
        PixelFormatChoice::Yuyv => Some(PIX_FMT_YUYV),
        PixelFormatChoice::Uyvy => Some(PIX_FMT_UYVY),
    }
}

/// The size of `offers` nearest to `w × h` (exact when offered), by the
/// sum of the width and height differences, ties to the larger size.
pub fn best_size(offers: &[SizeOffer], w: u32, h: u32) -> Option<(u32, u32)> {
    let mut best: Option<((u32, u32), u64)> = None;
    let mut consider = |cw: u32, ch: u32| {
        let cost = u64::from(cw.abs_diff(w)) + u64::from(ch.abs_diff(h));
        let better = match best {
            None => true,
            Some(((bw, bh), bc)) => cost < bc || (cost == bc && cw * ch > bw * bh),
        };
        if better {
            best = Some(((cw, ch), cost));
        }
    };
    for o in offers {
        match *o {
            SizeOffer::Discrete(cw, ch) => consider(cw, ch),
            SizeOffer::Stepwise {
                min_w,
                max_w,
                step_w,
                min_h,
                max_h,
                step_h,
            } => {
                let snap = |v: u32, lo: u32, hi: u32, step: u32| {
                    let step = step.max(1);
                    let v = v.clamp(lo, hi.max(lo));
                    let k = (v - lo + step / 2) / step;
                    (lo + k * step).min(hi.max(lo))
                };
                consider(snap(w, min_w, max_w, step_w), snap(h, min_h, max_h, step_h));
            }
        }
    }
    best.map(|(s, _)| s)
}

/// The interval of `offers` nearest to `1 / fps` (ties to the faster).
pub fn best_interval(offers: &[IntervalOffer], fps: f64) -> Option<(u32, u32)> {
    let want = 1.0 / fps.max(0.001);
    let secs = |(n, d): (u32, u32)| {
        if d == 0 {
            f64::INFINITY
        } else {
            f64::from(n) / f64::from(d)
        }
    };
    let mut best: Option<((u32, u32), f64)> = None;
    for o in offers {
        let cand = match *o {
            IntervalOffer::Discrete(n, d) => (n, d),
            IntervalOffer::Stepwise { min, max } => {
                let (lo, hi) = (secs(min), secs(max));
                if want <= lo {
                    min
                } else if want >= hi {
                    max
                } else {
                    // 1 / fps as a fraction with microsecond resolution.
                    ((want * 1e6).round() as u32, 1_000_000)
                }
            }
        };
        let cost = (secs(cand) - want).abs();
        if best.is_none_or(|(b, c)| cost < c - 1e-12 || (cost <= c + 1e-12 && secs(cand) < secs(b)))
        {
            best = Some((cand, cost));
        }
    }
    best.map(|(i, _)| i)
}

/// Chooses format, size and interval: the format asked for, or with
/// `auto` the first of GREY, YUYV, UYVY that has the size asked for at a
/// rate of at least 95 % of the one asked for, else the first that has the
/// size, else the first decodable one at its nearest size.
pub fn negotiate(cam: &mut impl Offers, want: &Want) -> Result<Choice, NegotiateError> {
    let offered = cam.formats();
    let names = || {
        if offered.is_empty() {
            "no formats".to_owned()
        } else {
            offered
                .iter()
                .map(|f| fourcc_str(*f))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    let candidates: Vec<u32> = match wanted_fourcc(want.format) {
        Some(f) if offered.contains(&f) => vec![f],
        Some(_) => {
            return Err(NegotiateError::NotOffered {
                asked: want.format.as_str(),
                offered: names(),
            });
        }
        None => DECODABLE
            .iter()
            .copied()
            .filter(|f| offered.contains(f))
            .collect(),
    };
    if candidates.is_empty() {
        return Err(NegotiateError::NoUsableFormat {
            offered: names(),
            mjpeg: if offered.contains(&PIX_FMT_MJPEG) {
                " (MJPEG is not read: it costs a JPEG decode per frame and blurs LED edges; most webcams also offer YUYV at lower rates or sizes)"
            } else {
                ""
            },
        });
    }
    let mut options = Vec::new();
    for f in candidates {
        let sizes = cam.sizes(f);
        let Some((w, h)) = best_size(&sizes, want.width, want.height) else {
            options.push(Err(NegotiateError::NoSize(fourcc_str(f))));
            continue;
        };
        let intervals = cam.intervals(f, w, h);
        let choice = Choice {
            fourcc: f,
            width: w,
            height: h,
            interval: best_interval(&intervals, want.fps),
        };
        options.push(Ok(choice));
    }
    let exact = |c: &Choice| c.width == want.width && c.height == want.height;
    let fast = |c: &Choice| c.fps().is_none_or(|fps| fps >= 0.95 * want.fps);
    let ok: Vec<Choice> = options.iter().filter_map(|o| o.clone().ok()).collect();
    if let Some(c) = ok.iter().find(|c| exact(c) && fast(c)) {
        return Ok(*c);
    }
    if let Some(c) = ok.iter().find(|c| exact(c)) {
        return Ok(*c);
    }
    match ok.first() {
        Some(c) => Ok(*c),
        None => Err(options
            .into_iter()
            .find_map(|o| o.err())
            .unwrap_or(NegotiateError::NoSize(names()))),
    }
}

/// Why a buffer cannot be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Fewer bytes than the format and size need.
    #[error(
        "frame of {got} bytes; {need} needed for {width}×{height} {format} at {stride} bytes per line"
    )]
    Short {
        /// Bytes in the buffer.
        got: usize,
        /// Bytes needed.
        need: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Format.
        format: String,
        /// Bytes per line.
        stride: usize,
    },
    /// The driver cannot decode this format.
    #[error("pixel format {0} is not decoded")]
    Format(String),
}

/// Bytes per pixel of a decodable format.
pub fn bytes_per_pixel(fourcc: u32) -> Option<usize> {
    match fourcc {
        PIX_FMT_GREY => Some(1),
        PIX_FMT_YUYV | PIX_FMT_UYVY => Some(2),
        _ => None,
    }
}

/// Decodes one captured buffer into an 8-bit grey frame: GREY as is, YUYV
/// and UYVY by their luma (Y) bytes. `stride` is the driver's bytes per
/// line (0 = packed); rows may be padded.
pub fn decode(
    fourcc: u32,
    data: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    frame: &mut GrayFrame,
) -> Result<(), DecodeError> {
    let bpp = bytes_per_pixel(fourcc).ok_or_else(|| DecodeError::Format(fourcc_str(fourcc)))?;
    let line = width as usize * bpp;
    let stride = if stride == 0 { line } else { stride.max(line) };
    let need = if height == 0 {
        0
    } else {
        stride * (height as usize - 1) + line
    };
    if data.len() < need || width == 0 || height == 0 {
        return Err(DecodeError::Short {
            got: data.len(),
            need,
            width,
            height,
            format: fourcc_str(fourcc),
            stride,
        });
    }
    frame.resize(width, height);
    let w = width as usize;
    let out = frame.data_mut();
    for y in 0..height as usize {
        let src = &data[y * stride..y * stride + line];
        let dst = &mut out[y * w..(y + 1) * w];
        match fourcc {
            PIX_FMT_GREY => dst.copy_from_slice(src),
            PIX_FMT_YUYV => {
                for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                    *d = s[0];
                }
            }
            _ => {
                for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                    *d = s[1];
                }
            }
        }
    }
    Ok(())
}

/// Where a frame's sample time came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampSource {
    /// The kernel's monotonic buffer timestamp (start of exposure).
    KernelStartOfExposure,
    /// The kernel's monotonic buffer timestamp (end of frame).
    KernelEndOfFrame,
    /// No usable kernel stamp: the time the driver got the buffer.
    Read,
}

/// The sample time of a buffer: the kernel's timestamp when it is in
/// `CLOCK_MONOTONIC` (the clock of every trackbus stamp) and plausible (not
/// after the read, not more than a second before it), plus the lab's
/// `timestamp_offset_ms`; otherwise the read time.
pub fn sample_time(
    flags: u32,
    tv_sec: i64,
    tv_usec: i64,
    t_read_nanos: u64,
    offset_nanos: i64,
) -> (u64, StampSource) {
    use super::sys::{
        BUF_FLAG_TIMESTAMP_MASK, BUF_FLAG_TIMESTAMP_MONOTONIC, BUF_FLAG_TSTAMP_SRC_MASK,
        BUF_FLAG_TSTAMP_SRC_SOE,
    };
    let monotonic = flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC;
    let valid = tv_sec > 0 && (0..1_000_000).contains(&tv_usec);
    if monotonic && valid {
        let t = (tv_sec as u64)
            .saturating_mul(1_000_000_000)
            .saturating_add(tv_usec as u64 * 1000);
        if t <= t_read_nanos && t_read_nanos - t <= 1_000_000_000 {
            let shifted = if offset_nanos >= 0 {
                t.saturating_add(offset_nanos as u64)
            } else {
                t.saturating_sub(offset_nanos.unsigned_abs())
            };
            let src = if flags & BUF_FLAG_TSTAMP_SRC_MASK == BUF_FLAG_TSTAMP_SRC_SOE {
                StampSource::KernelStartOfExposure
            } else {
                StampSource::KernelEndOfFrame
            };
            return (shifted.min(t_read_nanos), src);
        }
    }
    (t_read_nanos, StampSource::Read)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::v4l2::sys::{BUF_FLAG_TIMESTAMP_MONOTONIC, BUF_FLAG_TSTAMP_SRC_SOE};

    /// A camera described by its offers.
    struct Fake {
        formats: Vec<(u32, Vec<SizeOffer>, Vec<IntervalOffer>)>,
    }

    impl Offers for Fake {
        fn formats(&mut self) -> Vec<u32> {
            self.formats.iter().map(|f| f.0).collect()
        }
        fn sizes(&mut self, fourcc: u32) -> Vec<SizeOffer> {
            self.formats
                .iter()
                .find(|f| f.0 == fourcc)
                .map(|f| f.1.clone())
                .unwrap_or_default()
        }
        fn intervals(&mut self, fourcc: u32, _w: u32, _h: u32) -> Vec<IntervalOffer> {
            self.formats
                .iter()
                .find(|f| f.0 == fourcc)
                .map(|f| f.2.clone())
                .unwrap_or_default()
        }
    }

    fn want(w: u32, h: u32, fps: f64) -> Want {
        Want {
            width: w,
            height: h,
            fps,
            format: PixelFormatChoice::Auto,
        }
    }

    /// The PS3 Eye (ov534): YUYV only, 640×480 and 320×240, many rates.
    fn ps3_eye() -> Fake {
        let rates = [187, 150, 137, 125, 100, 75, 60, 50, 40, 30, 15]
            .map(|f| IntervalOffer::Discrete(1, f))
            .to_vec();
        Fake {
            formats: vec![(
                PIX_FMT_YUYV,
                vec![SizeOffer::Discrete(640, 480), SizeOffer::Discrete(320, 240)],
                rates,
            )],
        }
    }

    /// A UVC webcam: MJPEG at every size at 30 fps, YUYV slower.
    fn uvc_webcam() -> Fake {
        Fake {
            formats: vec![
                (
                    PIX_FMT_MJPEG,
                    vec![
                        SizeOffer::Discrete(1280, 720),
                        SizeOffer::Discrete(640, 480),
                    ],
                    vec![IntervalOffer::Discrete(1, 30)],
                ),
                (
                    PIX_FMT_YUYV,
                    vec![
                        SizeOffer::Discrete(1280, 720),
                        SizeOffer::Discrete(640, 480),
                        SizeOffer::Discrete(352, 288),
                    ],
                    vec![
                        IntervalOffer::Discrete(1, 10),
                        IntervalOffer::Discrete(1, 30),
                    ],
                ),
            ],
        }
    }

    #[test]
    fn ps3_eye_gives_the_paper_setting() {
        let c = negotiate(&mut ps3_eye(), &want(320, 240, 60.0)).unwrap();
        assert_eq!(
            c,
            Choice {
                fourcc: PIX_FMT_YUYV,
                width: 320,
                height: 240,
                interval: Some((1, 60))
            }
        );
        let c = negotiate(&mut ps3_eye(), &want(640, 480, 70.0)).unwrap();
        assert_eq!(c.interval, Some((1, 75)));
    }

    #[test]
    fn webcam_without_the_size_gets_the_nearest_yuyv() {
        let c = negotiate(&mut uvc_webcam(), &want(320, 240, 60.0)).unwrap();
        assert_eq!(c.fourcc, PIX_FMT_YUYV);
        assert_eq!((c.width, c.height), (352, 288));
        assert_eq!(c.interval, Some((1, 30)));
    }

    #[test]
    fn grey_is_preferred_and_stepwise_sizes_snap() {
        let mut cam = Fake {
            formats: vec![
                (
                    PIX_FMT_YUYV,
                    vec![SizeOffer::Discrete(320, 240)],
                    vec![IntervalOffer::Discrete(1, 60)],
                ),
                (
                    PIX_FMT_GREY,
                    vec![SizeOffer::Stepwise {
                        min_w: 64,
                        max_w: 1280,
                        step_w: 16,
                        min_h: 64,
                        max_h: 1024,
                        step_h: 8,
                    }],
                    vec![IntervalOffer::Stepwise {
                        min: (1, 120),
                        max: (1, 1),
                    }],
                ),
            ],
        };
        let c = negotiate(&mut cam, &want(330, 241, 90.0)).unwrap();
        // Not exact (stepwise snapping) so the exact YUYV wins? No: neither
        // is exact for 330×241; GREY comes first.
        assert_eq!(c.fourcc, PIX_FMT_GREY);
        assert_eq!((c.width, c.height), (336, 240));
        let fps = c.fps().unwrap();
        assert!((fps - 90.0).abs() < 0.01, "{fps}");
        // Exact size asked: GREY at 320×240 and 90 fps clamps to its max 120.
        let c = negotiate(&mut cam, &want(320, 240, 200.0)).unwrap();
        assert_eq!((c.fourcc, c.interval), (PIX_FMT_GREY, Some((1, 120))));
    }

    #[test]
    fn explicit_format_and_unusable_cameras_are_clear() {
        let mut w = uvc_webcam();
        let e = negotiate(
            &mut w,
            &Want {
                format: PixelFormatChoice::Grey,
                ..want(320, 240, 30.0)
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("MJPG, YUYV"), "{e}");
        let mut mjpeg_only = Fake {
            formats: vec![(
                PIX_FMT_MJPEG,
                vec![SizeOffer::Discrete(640, 480)],
                vec![IntervalOffer::Discrete(1, 30)],
            )],
        };
        let e = negotiate(&mut mjpeg_only, &want(640, 480, 30.0)).unwrap_err();
        assert!(e.to_string().contains("MJPEG is not read"), "{e}");
        let mut none = Fake { formats: vec![] };
        let e = negotiate(&mut none, &want(640, 480, 30.0)).unwrap_err();
        assert!(e.to_string().contains("no formats"), "{e}");
        let mut no_sizes = Fake {
            formats: vec![(PIX_FMT_GREY, vec![], vec![])],
        };
        let e = negotiate(&mut no_sizes, &want(640, 480, 30.0)).unwrap_err();
        assert!(e.to_string().contains("no frame size for GREY"), "{e}");
    }

    #[test]
    fn decode_grey_yuyv_uyvy_with_padded_rows() {
        // 3×2 image, luma 10·(y·3 + x) + 1, rows padded to 8 (GREY) / 16 bytes.
        let luma = |x: usize, y: usize| (10 * (y * 3 + x) + 1) as u8;
        let mut grey = vec![0xee; 8 * 2];
        let mut yuyv = vec![0xee; 16 * 2];
        let mut uyvy = vec![0xee; 16 * 2];
        for y in 0..2 {
            for x in 0..3 {
                grey[y * 8 + x] = luma(x, y);
                yuyv[y * 16 + 2 * x] = luma(x, y);
                yuyv[y * 16 + 2 * x + 1] = 128;
                uyvy[y * 16 + 2 * x] = 128;
                uyvy[y * 16 + 2 * x + 1] = luma(x, y);
            }
        }
        let want: Vec<u8> = (0..2)
            .flat_map(|y| (0..3).map(move |x| luma(x, y)))
            .collect();
        let mut f = GrayFrame::default();
        for (fmt, data, stride) in [
            (PIX_FMT_GREY, &grey, 8),
            (PIX_FMT_YUYV, &yuyv, 16),
            (PIX_FMT_UYVY, &uyvy, 16),
        ] {
            decode(fmt, data, 3, 2, stride, &mut f).unwrap();
            assert_eq!(f.data(), &want[..], "{}", fourcc_str(fmt));
        }
        // The last row need not be padded.
        decode(PIX_FMT_GREY, &grey[..11], 3, 2, 8, &mut f).unwrap();
        let e = decode(PIX_FMT_GREY, &grey[..10], 3, 2, 8, &mut f).unwrap_err();
        assert!(e.to_string().contains("10 bytes; 11 needed"), "{e}");
        assert!(decode(PIX_FMT_MJPEG, &grey, 3, 2, 8, &mut f).is_err());
        // Packed when the driver says 0 bytes per line.
        decode(PIX_FMT_GREY, &want, 3, 2, 0, &mut f).unwrap();
        assert_eq!(f.data(), &want[..]);
    }

    #[test]
    fn kernel_stamps_are_used_only_when_monotonic_and_plausible() {
        let t_read = 50_000_000_000u64;
        let mono_soe = BUF_FLAG_TIMESTAMP_MONOTONIC | BUF_FLAG_TSTAMP_SRC_SOE;
        // 49.99 s: 10 ms before the read.
        assert_eq!(
            sample_time(mono_soe, 49, 990_000, t_read, 0),
            (49_990_000_000, StampSource::KernelStartOfExposure)
        );
        assert_eq!(
            sample_time(
                BUF_FLAG_TIMESTAMP_MONOTONIC,
                49,
                990_000,
                t_read,
                -8_000_000
            ),
            (49_982_000_000, StampSource::KernelEndOfFrame)
        );
        // Offset never pushes it past the read.
        assert_eq!(
            sample_time(mono_soe, 49, 990_000, t_read, 50_000_000).0,
            t_read
        );
        // Not monotonic, in the future, too old, garbage: the read time.
        for (flags, s, us) in [
            (0, 49, 990_000),
            (mono_soe, 51, 0),
            (mono_soe, 40, 0),
            (mono_soe, 49, 2_000_000),
            (mono_soe, -3, 0),
        ] {
            assert_eq!(
                sample_time(flags, s, us, t_read, 0),
                (t_read, StampSource::Read),
                "{flags:x} {s} {us}"
            );
        }
    }
}
