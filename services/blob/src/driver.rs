//! From a frame to a raw `Blobs` sample: the pipeline, the blob count
//! check, LED identity, and the counters of the driver's summary.
//!
//! A frame whose blob count is not the LED count (an LED occluded or off
//! the image, two LEDs merged, a stray reflection, a lamp) is counted by
//! its reason and not published: the fusion service never sees a guess.
//! The next published sample says how many frames before it were refused
//! in its `device_status` (low 16 bits, saturating), so a consumer can tell
//! an occlusion from a camera that stopped.

use trackbus_schema::{Blob, Blobs, MAX_BLOBS};
use trackbus_support::lab::blob::{BlobOptions, MAX_LEDS};

use crate::frame::GrayFrame;
use crate::identity::{Assigned, LedTracker, LostBecause};
use crate::pipeline::{FrameStats, Pipeline, PipelineConfig};

/// What became of one frame.
// A good frame carries its sample by value: it goes to the bus next.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// The LEDs, in identity order, to publish.
    Good {
        /// The sample's body.
        blobs: Blobs,
        /// How identities were given.
        assigned: Assigned,
        /// Frames refused since the previous good one (for `device_status`).
        refused_before: u32,
    },
    /// Fewer blobs than LEDs.
    TooFew {
        /// Blobs found.
        found: u32,
    },
    /// More blobs than LEDs (or an oversize blob among them).
    TooMany {
        /// Blobs found.
        found: u32,
    },
    /// More bright runs than the pipeline handles: overexposed.
    Overloaded,
}

/// The driver's counters, for its summary line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Frames processed.
    pub frames: u64,
    /// Frames with the right blob count.
    pub good: u64,
    /// Frames with too few blobs (occlusion, LEDs merged or off the image).
    pub too_few: u64,
    /// Frames with too many blobs (reflections, lamps).
    pub too_many: u64,
    /// Frames refused as overexposed.
    pub overloaded: u64,
    /// Times the LED numbering started again (track lost).
    pub reacquired: u64,
    /// Small blobs removed.
    pub removed_small: u64,
    /// Hole pixels filled.
    pub filled_px: u64,
}

/// Turns frames into samples.
#[derive(Debug)]
pub struct FrameProcessor {
    pipeline: Pipeline,
    tracker: LedTracker,
    leds: usize,
    counters: Counters,
    refused_since_good: u32,
    last: FrameStats,
}

impl FrameProcessor {
    /// A processor for `options`.
    pub fn new(options: &BlobOptions) -> Self {
        let leds = options.leds.clamp(1, MAX_LEDS);
        Self {
            pipeline: Pipeline::new(PipelineConfig::from_options(options)),
            tracker: LedTracker::new(
                leds,
                options.max_jump_px,
                options.track_timeout_ms.saturating_mul(1_000_000),
            ),
            leds,
            counters: Counters::default(),
            refused_since_good: 0,
            last: FrameStats::default(),
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// What the pipeline saw in the last frame.
    pub fn last_stats(&self) -> FrameStats {
        self.last
    }

    /// Processes a frame taken at `t_sample_nanos`.
    #[allow(clippy::needless_range_loop)] // parallel arrays by LED
    pub fn process(&mut self, frame: &GrayFrame, t_sample_nanos: u64) -> Outcome {
        self.counters.frames += 1;
        let mut found = [[0.0f64; 2]; MAX_LEDS];
        let mut sizes = [0.0f64; MAX_LEDS];
        let mut grey = [0.0f64; MAX_LEDS];
        let n_desc = {
            let d = self.pipeline.process(frame);
            for (i, b) in d.iter().enumerate().take(MAX_LEDS) {
                found[i] = [b.u_px, b.v_px];
                sizes[i] = b.diameter_px();
                grey[i] = b.mean_grey;
            }
            d.len()
        };
        let stats = self.pipeline.stats();
        self.last = stats;
        self.counters.removed_small += u64::from(stats.removed_small);
        self.counters.filled_px += u64::from(stats.filled_px);
        if stats.overloaded {
            self.counters.overloaded += 1;
            self.refused();
            return Outcome::Overloaded;
        }
        let n = stats.blobs;
        if n < self.leds as u32 {
            self.counters.too_few += 1;
            self.refused();
            return Outcome::TooFew { found: n };
        }
        if n > self.leds as u32 || stats.oversize > 0 || n_desc != self.leds {
            self.counters.too_many += 1;
            self.refused();
            return Outcome::TooMany { found: n };
        }
        let (order, assigned) = self.tracker.assign(t_sample_nanos, &found[..self.leds]);
        if matches!(assigned, Assigned::Reacquired(_)) {
            self.counters.reacquired += 1;
        }
        let mut blobs = Blobs {
            image_w_px: frame.width().min(u32::from(u16::MAX)) as u16,
            image_h_px: frame.height().min(u32::from(u16::MAX)) as u16,
            count: self.leds as u16,
            reserved: 0,
            blobs: [Blob::default(); MAX_BLOBS],
        };
        for led in 0..self.leds {
            let j = order[led];
            blobs.blobs[led] = Blob {
                u_px: found[j][0] as f32,
                v_px: found[j][1] as f32,
                size_px: sizes[j] as f32,
                intensity: (grey[j] / 255.0).clamp(0.0, 1.0) as f32,
            };
        }
        self.counters.good += 1;
        let refused_before = std::mem::take(&mut self.refused_since_good);
        Outcome::Good {
            blobs,
            assigned,
            refused_before,
        }
    }

    fn refused(&mut self) {
        self.refused_since_good = self.refused_since_good.saturating_add(1);
    }
}

/// `device_status` of a published sample: frames refused since the
/// previous published sample, saturating at 65535.
pub fn device_status(refused_before: u32) -> u32 {
    refused_before.min(0xffff)
}

/// Why the track was lost, for logs.
pub fn lost_reason(a: Assigned) -> Option<&'static str> {
    match a {
        Assigned::Reacquired(LostBecause::Jump) => Some("an LED jumped farther than max_jump_px"),
        Assigned::Reacquired(LostBecause::Timeout) => {
            Some("no good frame for longer than track_timeout_ms")
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::SimCamera;
    use std::path::Path;
    use trackbus_support::lab::blob::BlobSimOptions;
    use trackbus_support::lab::{SimSensor, Trajectory};

    fn camera(o: BlobSimOptions) -> SimCamera {
        SimCamera::new(&o, Path::new("."), 9).unwrap()
    }

    /// One LED hidden for a while: those frames are counted as too few,
    /// never published as two blobs; publishing resumes after, with the same
    /// identities, and says how many frames it missed.
    #[test]
    fn occlusion_is_counted_not_published() {
        let mut cam = camera(BlobSimOptions {
            hand: SimSensor {
                trajectory: Trajectory::Circle,
                radius_m: 0.03,
                period_s: 3.0,
                ..SimSensor::default()
            },
            // Looking at the screen from 0.5 m in front of the hand: the
            // circle turns the hand about the optical axis.
            camera: trackbus_support::lab::Offset {
                translation_m: [0.0, 0.0, 1.0],
                rotation_deg: [180.0, 0.0, 0.0],
            },
            occlude_every_s: 2.0,
            occlude_for_s: 0.3,
            occlude_led: 1,
            ..BlobSimOptions::default()
        });
        let mut p = FrameProcessor::new(&BlobOptions::default());
        let mut f = GrayFrame::default();
        let mut map: Option<[usize; 2]> = None;
        let (mut hidden, mut resumed_with_gap) = (0, 0);
        for k in 0..300u64 {
            let t_s = k as f64 / 60.0;
            let truth = cam.render(t_s, &mut f);
            match p.process(&f, k * 16_666_667) {
                Outcome::Good {
                    blobs,
                    refused_before,
                    ..
                } => {
                    assert_eq!(truth.visible(), 2, "published while hidden at {k}");
                    assert_eq!(blobs.count, 2);
                    if refused_before > 0 {
                        resumed_with_gap += 1;
                    }
                    // Which true LED is each published one?
                    let m: [usize; 2] = std::array::from_fn(|i| {
                        let b = blobs.blobs[i];
                        (0..2)
                            .min_by(|&a, &c| {
                                let d = |j: usize| {
                                    let t = truth.leds[j].unwrap();
                                    (t[0] - f64::from(b.u_px)).powi(2)
                                        + (t[1] - f64::from(b.v_px)).powi(2)
                                };
                                d(a).total_cmp(&d(c))
                            })
                            .unwrap()
                    });
                    assert_ne!(m[0], m[1]);
                    match map {
                        None => map = Some(m),
                        Some(want) => assert_eq!(m, want, "identities swapped at frame {k}"),
                    }
                }
                Outcome::TooFew { found } => {
                    assert_eq!(truth.visible(), 1, "frame {k}");
                    assert_eq!(found, 1);
                    hidden += 1;
                }
                other => panic!("frame {k}: {other:?}"),
            }
        }
        let c = p.counters();
        assert_eq!(c.too_few, hidden);
        // 0.3 s of every 2 s, 5 s: three windows of 18 frames.
        assert!((50..=56).contains(&hidden), "{hidden}");
        assert_eq!(resumed_with_gap, 3);
        assert_eq!(c.good + c.too_few, 300);
    }

    #[test]
    fn stray_blobs_make_the_frame_too_many() {
        let mut cam = camera(BlobSimOptions {
            hand: SimSensor {
                trajectory: Trajectory::Static,
                ..SimSensor::default()
            },
            stray: 1.0,
            ..BlobSimOptions::default()
        });
        let mut p = FrameProcessor::new(&BlobOptions::default());
        let mut f = GrayFrame::default();
        let mut many = 0;
        for k in 0..30u64 {
            cam.render(k as f64 * 0.1, &mut f);
            if let Outcome::TooMany { found } = p.process(&f, k) {
                assert_eq!(found, 3);
                many += 1;
            }
        }
        assert!(many >= 20, "{many}");
        assert_eq!(p.counters().too_many, many);
    }

    #[test]
    fn status_word_saturates() {
        assert_eq!(device_status(3), 3);
        assert_eq!(device_status(1 << 20), 0xffff);
    }
}
