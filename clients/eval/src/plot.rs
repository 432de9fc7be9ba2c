//! Plots, each written as SVG and PNG: error over time, error histograms,
//! per-stage latency histograms, trajectory projections with the hull.
//!
//! Drawn with `plotters` (no default features: SVG and bitmap backends, and
//! text through `ab_glyph` rather than font-kit, so nothing links
//! fontconfig or freetype). The text font is DejaVu Sans from the `dejavu`
//! crate, embedded in the binary (DejaVu's licence is permissive: free
//! use, copying and redistribution).

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::hull::{Hull, outline_2d};
use crate::stats::PoseError;

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The output directory cannot be created.
    #[error("cannot create {dir}")]
    Dir {
        /// The directory.
        dir: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Drawing or writing the file failed.
    #[error("cannot draw {file}: {detail}")]
    Draw {
        /// The file.
        file: PathBuf,
        /// What the drawing library said.
        detail: String,
    },
}

/// Size of every plot, pixels.
const SIZE: (u32, u32) = (1200, 800);
const FONT: &str = "sans-serif";
/// Colours of the x, y and z axes.
const AXIS_COLOURS: [RGBColor; 3] = [
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(31, 119, 180),
];
const AXIS_NAMES: [&str; 3] = ["x", "y", "z"];
/// What a turn about each display axis is called (x right, y up, z out of
/// the screen).
const TURN_NAMES: [&str; 3] = ["pitch (about x)", "yaw (about y)", "roll (about z)"];

/// Values per axis, the y label and the names of the three lines.
type Panel<'a> = (Vec<[f64; 3]>, &'a str, &'a [&'a str; 3]);

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Something that can be drawn on any backend.
pub trait Figure {
    /// Size in pixels.
    fn size(&self) -> (u32, u32) {
        SIZE
    }

    /// Draws the figure on `root` (already filled white).
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB>;
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font always parses; if it did not, text would be
        // missing from the plots but nothing else would break.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

/// Writes `figure` as `<dir>/<stem>.svg` and `<dir>/<stem>.png`; returns
/// the two paths.
pub fn write(figure: &impl Figure, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Dir {
        dir: dir.to_owned(),
        source,
    })?;
    let svg = dir.join(format!("{stem}.svg"));
    let png = dir.join(format!("{stem}.png"));
    let fail = |file: &Path, e: &dyn std::fmt::Display| PlotError::Draw {
        file: file.to_owned(),
        detail: e.to_string(),
    };
    {
        let root = SVGBackend::new(&svg, figure.size()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&svg, &e))?;
        figure.draw(&root).map_err(|e| fail(&svg, &e))?;
        root.present().map_err(|e| fail(&svg, &e))?;
    }
    {
        let root = BitMapBackend::new(&png, figure.size()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&png, &e))?;
        figure.draw(&root).map_err(|e| fail(&png, &e))?;
        root.present().map_err(|e| fail(&png, &e))?;
    }
    Ok(vec![svg, png])
}

/// A range around `values` with a margin, never empty.
fn range_of(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let span = (hi - lo).max(1e-9);
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// Error over time: position error per axis (mm) above, orientation error
/// per axis (°) below.
#[derive(Debug, Clone)]
pub struct ErrorOverTime<'a> {
    /// Title.
    pub title: String,
    /// The errors.
    pub errors: &'a [PoseError],
}

impl Figure for ErrorOverTime<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled(&self.title, (FONT, 26))?;
        let rows = root.split_evenly((2, 1));
        let t_end = self.errors.last().map_or(1.0, |e| e.t_s).max(1e-3);
        let series: [Panel<'_>; 2] = [
            (
                self.errors.iter().map(|e| (e.dp_m * 1e3).into()).collect(),
                "position error [mm]",
                &AXIS_NAMES,
            ),
            (
                self.errors.iter().map(|e| e.dr_deg().into()).collect(),
                "orientation error [°]",
                &TURN_NAMES,
            ),
        ];
        for ((values, label, names), area) in series.iter().zip(rows.iter()) {
            let (lo, hi) = range_of(values.iter().flatten().copied());
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..t_end, lo..hi)?;
            chart
                .configure_mesh()
                .x_desc("time [s]")
                .y_desc(*label)
                .y_label_formatter(&|v| tick(*v, hi - lo))
                .label_style((FONT, 16))
                .axis_desc_style((FONT, 18))
                .draw()?;
            for k in 0..3 {
                let c = AXIS_COLOURS[k];
                chart
                    .draw_series(LineSeries::new(
                        self.errors.iter().zip(values).map(|(e, v)| (e.t_s, v[k])),
                        c.stroke_width(1),
                    ))?
                    .label(names[k])
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                    });
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font((FONT, 16))
                .draw()?;
        }
        Ok(())
    }
}

/// Counts of `values` in `bins` equal bins over `range`, and how many fell
/// outside it.
fn bin(values: &[f64], range: (f64, f64), bins: usize) -> (Vec<u32>, usize) {
    let mut counts = vec![0u32; bins];
    let mut outside = 0;
    let w = (range.1 - range.0) / bins as f64;
    for v in values {
        let i = ((v - range.0) / w).floor();
        if i >= 0.0 && (i as usize) < bins {
            counts[i as usize] += 1;
        } else {
            outside += 1;
        }
    }
    (counts, outside)
}

/// A tick label with as many decimals as a span of `span` needs.
fn tick(v: f64, span: f64) -> String {
    let v = if v.abs() < span * 1e-9 { 0.0 } else { v };
    if span >= 20.0 {
        format!("{v:.0}")
    } else if span >= 2.0 {
        format!("{v:.1}")
    } else if span >= 0.2 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// One histogram panel.
fn histogram<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    x_desc: &str,
    values: &[f64],
    range: (f64, f64),
    colour: RGBColor,
) -> DrawResult<DB> {
    let bins = 40;
    let (counts, outside) = bin(values, range, bins);
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    let caption = if outside > 0 {
        format!("{caption} ({outside} beyond the axis)")
    } else {
        caption.to_owned()
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 18))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(range.0..range.1, 0.0..top)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_desc(x_desc)
        .y_desc("count")
        .x_labels(5)
        .x_label_formatter(&|v| tick(*v, range.1 - range.0))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 15))
        .draw()?;
    let w = (range.1 - range.0) / bins as f64;
    chart.draw_series(counts.iter().enumerate().map(|(i, c)| {
        let x0 = range.0 + i as f64 * w;
        Rectangle::new(
            [(x0, 0.0), (x0 + w, f64::from(*c))],
            colour.mix(0.75).filled(),
        )
    }))?;
    Ok(())
}

/// Error histograms: position per axis above (mm), orientation per axis
/// below (°).
#[derive(Debug, Clone)]
pub struct ErrorHistograms<'a> {
    /// Title.
    pub title: String,
    /// The errors.
    pub errors: &'a [PoseError],
}

impl Figure for ErrorHistograms<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled(&self.title, (FONT, 26))?;
        let panels = root.split_evenly((2, 3));
        let pos: Vec<[f64; 3]> = self.errors.iter().map(|e| (e.dp_m * 1e3).into()).collect();
        let rot: Vec<[f64; 3]> = self.errors.iter().map(|e| e.dr_deg().into()).collect();
        // One common range per row, so the axes compare at a glance.
        let pr = range_of(pos.iter().flatten().copied());
        let rr = range_of(rot.iter().flatten().copied());
        for k in 0..3 {
            let v: Vec<f64> = pos.iter().map(|p| p[k]).collect();
            histogram(
                &panels[k],
                &format!("position {}", AXIS_NAMES[k]),
                "error [mm]",
                &v,
                pr,
                AXIS_COLOURS[k],
            )?;
            let v: Vec<f64> = rot.iter().map(|p| p[k]).collect();
            histogram(
                &panels[3 + k],
                TURN_NAMES[k],
                "error [°]",
                &v,
                rr,
                AXIS_COLOURS[k],
            )?;
        }
        Ok(())
    }
}

/// Per-stage latency histograms of one target (µs).
#[derive(Debug, Clone)]
pub struct LatencyHistograms<'a> {
    /// Title.
    pub title: String,
    /// Stage names.
    pub stages: &'a [&'a str],
    /// Per stage, the durations in µs.
    pub micros: &'a [Vec<f64>],
}

impl Figure for LatencyHistograms<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled(&self.title, (FONT, 26))?;
        let panels = root.split_evenly((2, 3));
        for ((name, v), area) in self.stages.iter().zip(self.micros).zip(panels.iter()) {
            // Up to the 99.5th percentile: the tail is counted, not drawn.
            let mut sorted = v.clone();
            sorted.sort_by(f64::total_cmp);
            let hi = sorted
                .get(((sorted.len() as f64) * 0.995) as usize)
                .or(sorted.last())
                .copied()
                .unwrap_or(0.0);
            // A stage the stamps cannot resolve (a simulated device reads
            // its samples the instant it takes them) is all zero.
            let (hi, caption) = if hi <= 0.0 {
                (1.0, format!("{name}: all 0"))
            } else {
                (hi, (*name).to_owned())
            };
            histogram(area, &caption, "µs", v, (0.0, hi * 1.02), AXIS_COLOURS[2])?;
        }
        Ok(())
    }
}

/// A trajectory in three projections with the outline of its convex hull.
#[derive(Debug, Clone)]
pub struct Trajectory<'a> {
    /// Title.
    pub title: String,
    /// The positions, metres.
    pub points: &'a [[f64; 3]],
    /// Its hull, if it has one.
    pub hull: Option<&'a Hull>,
}

impl Figure for Trajectory<'_> {
    fn size(&self) -> (u32, u32) {
        // Three panels side by side whose plotting areas are about square,
        // so one metre is as long on both axes.
        (1500, 590)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
        let root = root.titled(&self.title, (FONT, 26))?;
        let panels = root.split_evenly((1, 3));
        // front (x right, y up), top (x right, z towards the viewer: down),
        // side (z towards the viewer, y up).
        let views: [(usize, usize, &str); 3] = [
            (0, 1, "front: x–y"),
            (0, 2, "top: x–z"),
            (2, 1, "side: z–y"),
        ];
        // One scale for every view: equal metres per pixel on both axes.
        let mut span: f64 = 1e-3;
        let mut centre = [0.0; 3];
        for (k, c) in centre.iter_mut().enumerate() {
            let (lo, hi) = range_of(self.points.iter().map(|p| p[k]));
            span = span.max(hi - lo);
            *c = 0.5 * (lo + hi);
        }
        let half = 0.5 * span;
        for ((a, b, name), area) in views.iter().zip(panels.iter()) {
            let xr = (centre[*a] - half)..(centre[*a] + half);
            let yr = (centre[*b] - half)..(centre[*b] + half);
            let mut chart = ChartBuilder::on(area)
                .caption(*name, (FONT, 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(xr, yr)?;
            chart
                .configure_mesh()
                .x_desc(format!("{} [m]", AXIS_NAMES[*a]))
                .y_desc(format!("{} [m]", AXIS_NAMES[*b]))
                .x_labels(5)
                .y_labels(5)
                .label_style((FONT, 14))
                .axis_desc_style((FONT, 15))
                .draw()?;
            if let Some(h) = self.hull {
                let proj: Vec<[f64; 2]> = h.vertices.iter().map(|v| [v[*a], v[*b]]).collect();
                let outline: Vec<(f64, f64)> =
                    outline_2d(&proj).iter().map(|p| (p[0], p[1])).collect();
                if outline.len() >= 3 {
                    chart.draw_series(std::iter::once(Polygon::new(
                        outline.clone(),
                        AXIS_COLOURS[1].mix(0.15).filled(),
                    )))?;
                    let mut closed = outline.clone();
                    closed.push(outline[0]);
                    chart.draw_series(std::iter::once(PathElement::new(
                        closed,
                        AXIS_COLOURS[1].stroke_width(2),
                    )))?;
                }
            }
            // At most ~20 000 points drawn: a long recording stays readable
            // and the SVG stays small.
            let step = (self.points.len() / 20_000).max(1);
            chart.draw_series(
                self.points
                    .iter()
                    .step_by(step)
                    .map(|p| Circle::new((p[*a], p[*b]), 1, AXIS_COLOURS[2].mix(0.5).filled())),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_count_every_value_once() {
        let v: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let (c, out) = bin(&v, (0.0, 50.0), 10);
        assert_eq!(c.iter().sum::<u32>(), 50);
        assert_eq!(out, 50);
        assert!(c.iter().all(|n| *n == 5));
    }

    #[test]
    fn plots_are_written_as_svg_and_png() {
        let dir = std::env::temp_dir().join(format!("trackbus-eval-plot-{}", std::process::id()));
        let errors: Vec<PoseError> = (0..500)
            .map(|i| {
                let t = i as f64 * 0.01;
                PoseError {
                    t_s: t,
                    dp_m: nalgebra::Vector3::new(1e-3 * t.sin(), 5e-4 * t.cos(), 2e-4),
                    dr: nalgebra::UnitQuaternion::from_euler_angles(0.001 * t, 0.0, 0.002),
                }
            })
            .collect();
        let files = write(
            &ErrorOverTime {
                title: "test".into(),
                errors: &errors,
            },
            &dir,
            "error",
        )
        .unwrap();
        assert_eq!(files.len(), 2);
        let svg = std::fs::read_to_string(&files[0]).unwrap();
        assert!(svg.contains("<svg") && svg.contains("position error"));
        let png = std::fs::read(&files[1]).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
