//! The paper's image pipeline (seed 001, §2.1, Figure 3): threshold,
//! morphology (remove small blobs, fill holes), connected components,
//! intensity-weighted sub-pixel centroids, blob count.
//!
//! One pass over the pixels does the threshold and the labelling: each row
//! is cut into runs of pixels at or above the threshold (background is
//! skipped 32 pixels at a time), each run is joined to the runs of the row
//! above that touch it (8-connectivity) with a union-find, and every run
//! adds its moments (Σw, Σw·x, Σw·y, area, grey sum, peak, bounding box) to
//! its component as it is found, so no label image and no second pass are
//! needed. Then, per component (a handful): blobs under `min_area_px` are
//! removed; holes (background not 4-connected to the outside of the blob's
//! bounding box) are filled, each hole pixel weighing the blob's mean
//! weight so a dark speck in an LED neither pulls nor pushes its centre;
//! blobs over `max_area_px` are kept as "oversize" (they count, so the
//! frame is refused, but are no LED). All buffers live in the pipeline and
//! keep their capacity: no allocation per frame once warmed up.
//!
//! Pixel coordinates: the left edge of the image is u = 0, the top edge
//! v = 0; pixel (x, y) has its centre at (x + 0.5, y + 0.5).

use trackbus_support::lab::blob::{BlobOptions, CentroidMode};

use crate::frame::GrayFrame;

/// Most runs (horizontal stretches of bright pixels) one frame may have; a
/// frame with more is refused as overexposed without finishing it.
pub const MAX_RUNS: usize = 1 << 16;
/// Most blobs one frame reports (more are counted, not described).
pub const MAX_DETECTIONS: usize = 64;
/// Largest bounding box, pixels, whose holes are filled (a blob this big is
/// far over any sensible `max_area_px`).
const MAX_FILL_BOX: usize = 1 << 16;

/// The settings of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineConfig {
    /// Pixels at or above this grey level are bright.
    pub threshold: u8,
    /// Smaller blobs are removed.
    pub min_area_px: u32,
    /// Larger blobs (after filling) are oversize.
    pub max_area_px: u32,
    /// Fill holes in blobs.
    pub fill_holes: bool,
    /// How centres are weighted.
    pub centroid: CentroidMode,
}

impl PipelineConfig {
    /// The settings of a lab's blob options.
    pub fn from_options(o: &BlobOptions) -> Self {
        Self {
            threshold: o.threshold.max(1),
            min_area_px: o.min_area_px.max(1),
            max_area_px: o.max_area_px,
            fill_holes: o.fill_holes,
            centroid: o.centroid,
        }
    }
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self::from_options(&BlobOptions::default())
    }
}

/// One blob found in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Detection {
    /// Centre, pixels from the left edge.
    pub u_px: f64,
    /// Centre, pixels from the top edge.
    pub v_px: f64,
    /// Pixels of the blob, holes filled.
    pub area_px: u32,
    /// Pixels that were holes and were filled.
    pub filled_px: u32,
    /// Mean grey level of its bright pixels.
    pub mean_grey: f64,
    /// Brightest pixel.
    pub peak: u8,
    /// More than `max_area_px`: not an LED.
    pub oversize: bool,
}

impl Detection {
    /// Diameter of a disc of the blob's area, pixels.
    pub fn diameter_px(&self) -> f64 {
        2.0 * (f64::from(self.area_px) / std::f64::consts::PI).sqrt()
    }
}

/// What one frame gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameStats {
    /// Components before any filtering.
    pub components: u32,
    /// Components removed as too small.
    pub removed_small: u32,
    /// Blobs that count (kept ones, oversize included).
    pub blobs: u32,
    /// Of which oversize.
    pub oversize: u32,
    /// Hole pixels filled.
    pub filled_px: u32,
    /// The frame had more than [`MAX_RUNS`] runs and was not finished.
    pub overloaded: bool,
}

#[derive(Debug, Clone, Copy)]
struct Run {
    x0: u32,
    /// Exclusive.
    x1: u32,
    label: u32,
}

#[derive(Debug, Clone, Copy, Default)]
struct Component {
    sum_w: u64,
    sum_wx: u64,
    sum_wy: u64,
    area: u32,
    sum_grey: u64,
    peak: u8,
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
}

impl Component {
    fn absorb(&mut self, o: &Component) {
        self.sum_w += o.sum_w;
        self.sum_wx += o.sum_wx;
        self.sum_wy += o.sum_wy;
        self.area += o.area;
        self.sum_grey += o.sum_grey;
        self.peak = self.peak.max(o.peak);
        self.x0 = self.x0.min(o.x0);
        self.x1 = self.x1.max(o.x1);
        self.y0 = self.y0.min(o.y0);
        self.y1 = self.y1.max(o.y1);
    }
}

/// The pipeline with its buffers.
#[derive(Debug, Clone)]
pub struct Pipeline {
    config: PipelineConfig,
    runs: Vec<Run>,
    /// Index of the first run of each row, and one past the last row.
    row_start: Vec<u32>,
    parent: Vec<u32>,
    comps: Vec<Component>,
    detections: Vec<Detection>,
    mask: Vec<u8>,
    stack: Vec<u32>,
    stats: FrameStats,
}

impl Pipeline {
    /// A pipeline with `config`.
    pub fn new(config: PipelineConfig) -> Self {
        Self {
            config,
            runs: Vec::with_capacity(1024),
            row_start: Vec::with_capacity(481),
            parent: Vec::with_capacity(1024),
            comps: Vec::with_capacity(1024),
            detections: Vec::with_capacity(MAX_DETECTIONS),
            mask: Vec::new(),
            stack: Vec::new(),
            stats: FrameStats::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Runs the pipeline on `frame`; the blobs found, in scan order (top to
    /// bottom by first pixel). At most [`MAX_DETECTIONS`] are described;
    /// [`Pipeline::stats`] has the full count.
    pub fn process(&mut self, frame: &GrayFrame) -> &[Detection] {
        self.stats = FrameStats::default();
        self.detections.clear();
        if !self.label(frame) {
            self.stats.overloaded = true;
            return &self.detections;
        }
        self.measure(frame);
        &self.detections
    }

    /// What the last frame gave.
    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let p = self.parent[i as usize];
            let gp = self.parent[p as usize];
            self.parent[i as usize] = gp;
            i = gp;
        }
        i
    }

    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra == rb {
            return;
        }
        let (keep, gone) = if ra < rb { (ra, rb) } else { (rb, ra) };
        self.parent[gone as usize] = keep;
        let g = self.comps[gone as usize];
        self.comps[keep as usize].absorb(&g);
    }

    /// Threshold and label in one pass; false when the frame has too many runs.
    fn label(&mut self, frame: &GrayFrame) -> bool {
        self.runs.clear();
        self.row_start.clear();
        self.parent.clear();
        self.comps.clear();
        let thr = self.config.threshold;
        let weighted = self.config.centroid == CentroidMode::Weighted;
        let w = frame.width() as usize;
        let mut prev_start = 0usize;
        for y in 0..frame.height() {
            let row = frame.row(y);
            let cur_start = self.runs.len();
            self.row_start.push(cur_start as u32);
            let mut j = prev_start;
            let mut x = 0usize;
            while x < w {
                // Skip background a block at a time (the max of a block
                // vectorises), then pixel by pixel to the first bright one.
                while x + 32 <= w && block_max(&row[x..x + 32]) < thr {
                    x += 32;
                }
                while x < w && row[x] < thr {
                    x += 1;
                }
                if x >= w {
                    break;
                }
                let x0 = x;
                let mut c = Component {
                    peak: 0,
                    x0: x0 as u32,
                    y0: y,
                    y1: y,
                    ..Component::default()
                };
                let mut sum_w = 0u64;
                let mut sum_wx = 0u64;
                let mut sum_grey = 0u64;
                while x < w && row[x] >= thr {
                    let g = row[x];
                    let wt = if weighted { u64::from(g - thr) + 1 } else { 1 };
                    sum_w += wt;
                    sum_wx += wt * x as u64;
                    sum_grey += u64::from(g);
                    c.peak = c.peak.max(g);
                    x += 1;
                }
                if self.runs.len() >= MAX_RUNS {
                    return false;
                }
                c.x1 = (x - 1) as u32;
                c.sum_w = sum_w;
                c.sum_wx = sum_wx;
                c.sum_wy = sum_w * u64::from(y);
                c.area = (x - x0) as u32;
                c.sum_grey = sum_grey;
                let label = self.comps.len() as u32;
                self.comps.push(c);
                self.parent.push(label);
                let (rx0, rx1) = (x0 as u32, x as u32);
                self.runs.push(Run {
                    x0: rx0,
                    x1: rx1,
                    label,
                });
                // Runs of the row above touching [x0 - 1, x1] (8-connected).
                while j < cur_start && self.runs[j].x1 < rx0 {
                    j += 1;
                }
                let mut k = j;
                while k < cur_start && self.runs[k].x0 <= rx1 {
                    let other = self.runs[k].label;
                    self.union(label, other);
                    k += 1;
                }
            }
            prev_start = cur_start;
        }
        self.row_start.push(self.runs.len() as u32);
        true
    }

    fn measure(&mut self, frame: &GrayFrame) {
        let n = self.comps.len() as u32;
        for i in 0..n {
            if self.parent[i as usize] != i {
                continue;
            }
            self.stats.components += 1;
            let c = self.comps[i as usize];
            if c.area < self.config.min_area_px {
                self.stats.removed_small += 1;
                continue;
            }
            let mean_w = c.sum_w as f64 / f64::from(c.area);
            let (mut sw, mut swx, mut swy) = (c.sum_w as f64, c.sum_wx as f64, c.sum_wy as f64);
            let mut filled = 0u32;
            if self.config.fill_holes
                && let Some((n_holes, hx, hy)) = self.holes(i, &c)
                && n_holes > 0
            {
                filled = n_holes;
                sw += mean_w * f64::from(n_holes);
                swx += mean_w * hx;
                swy += mean_w * hy;
            }
            let area = c.area + filled;
            let oversize = area > self.config.max_area_px;
            self.stats.blobs += 1;
            self.stats.filled_px += filled;
            if oversize {
                self.stats.oversize += 1;
            }
            if self.detections.len() < MAX_DETECTIONS {
                self.detections.push(Detection {
                    u_px: swx / sw + 0.5,
                    v_px: swy / sw + 0.5,
                    area_px: area,
                    filled_px: filled,
                    mean_grey: c.sum_grey as f64 / f64::from(c.area),
                    peak: c.peak,
                    oversize,
                });
            }
        }
        let _ = frame;
    }

    /// Holes of component `root`: their pixel count and the sums of their
    /// x and y. `None` when the bounding box is too large to fill.
    fn holes(&mut self, root: u32, c: &Component) -> Option<(u32, f64, f64)> {
        let bw = (c.x1 - c.x0 + 1) as usize + 2;
        let bh = (c.y1 - c.y0 + 1) as usize + 2;
        if bw * bh > MAX_FILL_BOX {
            return None;
        }
        // Too thin to hold a hole.
        if bw < 5 || bh < 5 {
            return Some((0, 0.0, 0.0));
        }
        self.mask.clear();
        self.mask.resize(bw * bh, 0);
        // 1 = the blob.
        for y in c.y0..=c.y1 {
            let (a, b) = (
                self.row_start[y as usize] as usize,
                self.row_start[y as usize + 1] as usize,
            );
            for r in a..b {
                let run = self.runs[r];
                if run.x1 <= c.x0 || run.x0 > c.x1 {
                    continue;
                }
                if self.find(run.label) != root {
                    continue;
                }
                let my = (y - c.y0) as usize + 1;
                let from = (run.x0 - c.x0) as usize + 1;
                let to = (run.x1 - c.x0) as usize + 1;
                self.mask[my * bw + from..my * bw + to].fill(1);
            }
        }
        // 2 = background reached from the border (4-connected).
        self.stack.clear();
        self.stack.push(0);
        self.mask[0] = 2;
        while let Some(p) = self.stack.pop() {
            let p = p as usize;
            let (px, py) = (p % bw, p / bw);
            let visit = |q: usize, mask: &mut Vec<u8>, stack: &mut Vec<u32>| {
                if mask[q] == 0 {
                    mask[q] = 2;
                    stack.push(q as u32);
                }
            };
            if px > 0 {
                visit(p - 1, &mut self.mask, &mut self.stack);
            }
            if px + 1 < bw {
                visit(p + 1, &mut self.mask, &mut self.stack);
            }
            if py > 0 {
                visit(p - bw, &mut self.mask, &mut self.stack);
            }
            if py + 1 < bh {
                visit(p + bw, &mut self.mask, &mut self.stack);
            }
        }
        // 0 left = holes.
        let (mut n, mut sx, mut sy) = (0u32, 0.0, 0.0);
        for my in 1..bh - 1 {
            for mx in 1..bw - 1 {
                if self.mask[my * bw + mx] == 0 {
                    n += 1;
                    sx += (c.x0 as usize + mx - 1) as f64;
                    sy += (c.y0 as usize + my - 1) as f64;
                }
            }
        }
        Some((n, sx, sy))
    }
}

#[inline]
fn block_max(b: &[u8]) -> u8 {
    b.iter().fold(0u8, |m, &p| m.max(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> PipelineConfig {
        PipelineConfig {
            threshold: 128,
            min_area_px: 3,
            max_area_px: 500,
            fill_holes: true,
            centroid: CentroidMode::Weighted,
        }
    }

    fn frame_from(rows: &[&str]) -> GrayFrame {
        let h = rows.len() as u32;
        let w = rows[0].len() as u32;
        let mut f = GrayFrame::new(w, h);
        for (y, r) in rows.iter().enumerate() {
            for (x, ch) in r.chars().enumerate() {
                let v = match ch {
                    '#' => 255,
                    '+' => 200,
                    'o' => 50,
                    _ => 0,
                };
                f.set(x as u32, y as u32, v);
            }
        }
        f
    }

    #[test]
    fn threshold_and_components_with_eight_connectivity() {
        let f = frame_from(&[
            "##......##",
            "##.......#",
            "..#.......",
            "..........",
            "....###...",
            "....#o#...",
            "....###...",
        ]);
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        // Top-left L joined diagonally (5 px), top-right (3 px), the ring.
        assert_eq!(p.stats().components, 3, "{d:?}");
        assert_eq!(d.len(), 3);
        assert_eq!(d[0].area_px, 5);
        assert_eq!(d[1].area_px, 3);
        // The ring's hole ('o' = 50, below threshold) is filled.
        assert_eq!(d[2].area_px, 9);
        assert_eq!(d[2].filled_px, 1);
        assert!((d[2].u_px - 5.5).abs() < 1e-12 && (d[2].v_px - 5.5).abs() < 1e-12);
    }

    #[test]
    fn u_shapes_merge_into_one_component() {
        // Two arms that join only at the bottom: labels must merge.
        let f = frame_from(&["#...#..#", "#...#..#", "#...#..#", "#####..#", "......##"]);
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        assert_eq!(p.stats().components, 2, "{d:?}");
        assert_eq!(d[0].area_px, 11);
        assert_eq!(d[1].area_px, 6);
    }

    #[test]
    fn speck_removed_and_hole_filled() {
        let mut f = GrayFrame::new(40, 30);
        // A 9×9 LED with a 2×2 dark hole off its centre, and a 2-pixel speck.
        for y in 5..14 {
            for x in 5..14 {
                f.set(x, y, 255);
            }
        }
        for (x, y) in [(10, 8), (11, 8), (10, 9), (11, 9)] {
            f.set(x, y, 20);
        }
        f.set(30, 20, 255);
        f.set(31, 20, 255);
        let mut with_fill = Pipeline::new(config());
        let d = with_fill.process(&f).to_vec();
        assert_eq!(d.len(), 1, "speck not removed: {d:?}");
        assert_eq!(with_fill.stats().removed_small, 1);
        assert_eq!(d[0].area_px, 81);
        assert_eq!(d[0].filled_px, 4);
        // Filled, the blob is the full square: centre exactly at its middle.
        assert!((d[0].u_px - 9.5).abs() < 1e-12, "{}", d[0].u_px);
        assert!((d[0].v_px - 9.5).abs() < 1e-12, "{}", d[0].v_px);

        let mut no_fill = Pipeline::new(PipelineConfig {
            fill_holes: false,
            ..config()
        });
        let d = no_fill.process(&f).to_vec();
        assert_eq!(d[0].area_px, 77);
        // The hole pulls the centre away from itself.
        assert!(d[0].u_px < 9.45, "{}", d[0].u_px);
    }

    #[test]
    fn a_gap_open_to_the_outside_is_not_a_hole() {
        let f = frame_from(&["#####", "#...#", "#...#", "##.##", "....."]);
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].filled_px, 0, "{d:?}");
    }

    #[test]
    fn weighted_centre_is_sub_pixel() {
        // Two bright columns of different brightness: the weighted centre
        // sits between them, nearer the brighter one; binary in the middle.
        let mut f = GrayFrame::new(10, 10);
        for y in 3..6 {
            f.set(4, y, 255);
            f.set(5, y, 160);
        }
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        let (wa, wb) = (255.0 - 128.0 + 1.0, 160.0 - 128.0 + 1.0);
        let want = (4.5 * wa + 5.5 * wb) / (wa + wb);
        assert!((d[0].u_px - want).abs() < 1e-12, "{} vs {want}", d[0].u_px);
        assert!((d[0].v_px - 4.5).abs() < 1e-12);
        let mut b = Pipeline::new(PipelineConfig {
            centroid: CentroidMode::Binary,
            ..config()
        });
        assert!((b.process(&f)[0].u_px - 5.0).abs() < 1e-12);
    }

    #[test]
    fn oversize_blobs_count_but_are_marked() {
        let mut f = GrayFrame::new(64, 64);
        for y in 0..40 {
            for x in 0..40 {
                f.set(x, y, 255);
            }
        }
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        assert_eq!(d.len(), 1);
        assert!(d[0].oversize);
        assert_eq!(p.stats().oversize, 1);
    }

    #[test]
    fn a_noise_storm_is_refused_not_finished() {
        // Every other pixel bright: w/2 runs per row.
        let mut f = GrayFrame::new(1024, 300);
        for y in 0..300 {
            for x in (0..1024).step_by(2) {
                f.set(x, y, 255);
            }
        }
        let mut p = Pipeline::new(config());
        assert!(p.process(&f).is_empty());
        assert!(p.stats().overloaded);
    }

    #[test]
    fn blobs_at_the_edges_and_in_the_last_column() {
        let mut f = GrayFrame::new(37, 5);
        for y in 0..5 {
            f.set(36, y, 255);
            f.set(0, y, 255);
        }
        let mut p = Pipeline::new(config());
        let d = p.process(&f).to_vec();
        assert_eq!(d.len(), 2, "{d:?}");
        let mut us: Vec<f64> = d.iter().map(|x| x.u_px).collect();
        us.sort_by(f64::total_cmp);
        assert!((us[0] - 0.5).abs() < 1e-12 && (us[1] - 36.5).abs() < 1e-12);
    }

    #[test]
    fn no_allocation_once_warm() {
        let mut f = GrayFrame::new(320, 240);
        for y in 100..110 {
            for x in 50..60 {
                f.set(x, y, 255);
            }
        }
        let mut p = Pipeline::new(config());
        p.process(&f);
        let caps = (
            p.runs.capacity(),
            p.comps.capacity(),
            p.parent.capacity(),
            p.row_start.capacity(),
            p.mask.capacity(),
        );
        for _ in 0..10 {
            p.process(&f);
        }
        let after = (
            p.runs.capacity(),
            p.comps.capacity(),
            p.parent.capacity(),
            p.row_start.capacity(),
            p.mask.capacity(),
        );
        assert_eq!(caps, after);
    }
}
