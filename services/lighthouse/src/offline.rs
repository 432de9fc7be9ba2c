//! `trackbus-lighthouse solve`: the live driver's pipeline on CSV files,
//! for reprocessing recordings.
//!
//! Two inputs (a header line is optional; `#` lines and empty lines are
//! skipped; times in seconds on any clock, at least 0):
//!
//! - **timings**, one row per hit, `t_sync_s,station,axis,sensor,t_hit_s`:
//!   consecutive rows with the same `t_sync_s`, `station` and `axis` form one
//!   sweep; a sweep nobody saw is a row with `sensor` and `t_hit_s` empty.
//!   `t_hit_s` is the centre of the pulse. Sweeps must come in time order.
//!   These go through the same sweep pairing (`update`) and solver as the
//!   live driver.
//! - **angles**, one row per photodiode, `t_s,sensor,h_rad,v_rad`: rows with
//!   the same `t_s` are one solve; an empty angle is a missed sweep.
//!
//! The output, one row per solve, is `t_s,x_m,y_m,z_m,qw,qx,qy,qz,
//! photodiodes,rms_residual_deg,flags` — its first eight columns are a sim
//! CSV script — with a `# t_s: why` comment where no pose was solved.

use std::path::{Path, PathBuf};

use trackbus_support::lab::lighthouse::LighthouseOptions;

use crate::pipeline::Pipeline;
use crate::solve::{Layout, Observation, Solution, SolveError, Solver};
use crate::sweep::{Sweep, SweepHit};

/// Why an input file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    /// The file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A row is wrong.
    #[error("{path}, line {line}: {message}")]
    Row {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The header names neither format, and the column count does not tell.
    #[error(
        "{path}: cannot tell the format: expected a timings file (t_sync_s,station,axis,sensor,t_hit_s) or an angles file (t_s,sensor,h_rad,v_rad); give --format"
    )]
    Format {
        /// The file.
        path: PathBuf,
    },
}

/// Input formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// By the header, else by the number of columns.
    Auto,
    /// `t_sync_s,station,axis,sensor,t_hit_s`.
    Timings,
    /// `t_s,sensor,h_rad,v_rad`.
    Angles,
}

/// A parsed timings file: sweeps in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedSweep {
    /// Sync pulse, seconds.
    pub t_sync_s: f64,
    /// Base station.
    pub station: u8,
    /// Axis.
    pub axis: u8,
    /// (sensor, centre of the pulse, seconds).
    pub hits: Vec<(u8, f64)>,
}

/// Data lines with their 1-based numbers; a first line that starts with a
/// letter is a header and returned apart.
fn lines(text: &str) -> (Option<String>, Vec<(usize, Vec<&str>)>) {
    let mut header = None;
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        // A header names its first column (`t_s`, `t_sync_s`): it starts
        // with a letter, which no number does (nor "nan" or "inf" rows,
        // which are refused as data).
        let first = line
            .split(',')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        if out.is_empty()
            && header.is_none()
            && first.starts_with(|c: char| c.is_ascii_alphabetic())
            && !["nan", "inf", "-inf", "infinity"].contains(&first.as_str())
        {
            header = Some(line.to_owned());
            continue;
        }
        out.push((i + 1, line.split(',').map(str::trim).collect()));
    }
    (header, out)
}

/// Which format `text` is in.
pub fn detect(text: &str, path: &Path) -> Result<Format, OfflineError> {
    let (header, rows) = lines(text);
    if let Some(h) = header {
        if h.contains("t_sync") {
            return Ok(Format::Timings);
        }
        if h.contains("h_rad") || h.contains("v_rad") {
            return Ok(Format::Angles);
        }
    }
    match rows.first().map(|(_, f)| f.len()) {
        Some(5) => Ok(Format::Timings),
        Some(4) => Ok(Format::Angles),
        _ => Err(OfflineError::Format {
            path: path.to_owned(),
        }),
    }
}

fn row_err(path: &Path, line: usize, message: String) -> OfflineError {
    OfflineError::Row {
        path: path.to_owned(),
        line,
        message,
    }
}

fn num(path: &Path, line: usize, field: &str, name: &str) -> Result<f64, OfflineError> {
    let v: f64 = field
        .parse()
        .map_err(|_| row_err(path, line, format!("{name} = {field:?} is not a number")))?;
    if !v.is_finite() {
        return Err(row_err(
            path,
            line,
            format!("{name} = {field} is not finite"),
        ));
    }
    Ok(v)
}

fn small(path: &Path, line: usize, field: &str, name: &str, max: u32) -> Result<u8, OfflineError> {
    match field.parse::<u32>() {
        Ok(v) if v <= max => Ok(v as u8),
        _ => Err(row_err(
            path,
            line,
            format!("{name} = {field:?} is not a whole number from 0 to {max}"),
        )),
    }
}

/// Parses a timings file.
pub fn parse_timings(text: &str, path: &Path) -> Result<Vec<TimedSweep>, OfflineError> {
    let (_, rows) = lines(text);
    let mut out: Vec<TimedSweep> = Vec::new();
    for (line, f) in rows {
        if f.len() != 5 {
            return Err(row_err(
                path,
                line,
                format!(
                    "expected 5 fields t_sync_s,station,axis,sensor,t_hit_s, found {}",
                    f.len()
                ),
            ));
        }
        let t_sync = num(path, line, f[0], "t_sync_s")?;
        if t_sync < 0.0 {
            return Err(row_err(
                path,
                line,
                format!("t_sync_s = {t_sync} is negative"),
            ));
        }
        let station = small(path, line, f[1], "station", 255)?;
        let axis = small(path, line, f[2], "axis", 1)?;
        let hit = match (f[3].is_empty(), f[4].is_empty()) {
            (true, true) => None,
            (false, false) => {
                let sensor = small(path, line, f[3], "sensor", 255)?;
                let t_hit = num(path, line, f[4], "t_hit_s")?;
                if t_hit < t_sync {
                    return Err(row_err(
                        path,
                        line,
                        format!("t_hit_s = {t_hit} is before its sync at {t_sync}"),
                    ));
                }
                Some((sensor, t_hit))
            }
            _ => {
                return Err(row_err(
                    path,
                    line,
                    "sensor and t_hit_s must both be given, or both be empty (a sweep with no hit)"
                        .into(),
                ));
            }
        };
        let same = out
            .last()
            .is_some_and(|s| s.t_sync_s == t_sync && s.station == station && s.axis == axis);
        if !same {
            if let Some(last) = out.last()
                && t_sync < last.t_sync_s
            {
                return Err(row_err(
                    path,
                    line,
                    format!(
                        "t_sync_s = {t_sync} is before the previous sweep's {}: sweeps must be in time order",
                        last.t_sync_s
                    ),
                ));
            }
            out.push(TimedSweep {
                t_sync_s: t_sync,
                station,
                axis,
                hits: Vec::new(),
            });
        }
        if let (Some(h), Some(s)) = (hit, out.last_mut()) {
            s.hits.push(h);
        }
    }
    Ok(out)
}

/// Parses an angles file into solves `(t_s, observations)`.
pub fn parse_angles(text: &str, path: &Path) -> Result<Vec<(f64, Vec<Observation>)>, OfflineError> {
    let (_, rows) = lines(text);
    let mut out: Vec<(f64, Vec<Observation>)> = Vec::new();
    for (line, f) in rows {
        if f.len() != 4 {
            return Err(row_err(
                path,
                line,
                format!(
                    "expected 4 fields t_s,sensor,h_rad,v_rad, found {}",
                    f.len()
                ),
            ));
        }
        let t = num(path, line, f[0], "t_s")?;
        let sensor = usize::from(small(path, line, f[1], "sensor", 255)?);
        let angle = |k: usize, name: &str| -> Result<Option<f64>, OfflineError> {
            if f[k].is_empty() {
                Ok(None)
            } else {
                num(path, line, f[k], name).map(Some)
            }
        };
        let obs = Observation {
            sensor,
            h: angle(2, "h_rad")?,
            v: angle(3, "v_rad")?,
        };
        match out.last_mut() {
            Some((t_last, v)) if *t_last == t => v.push(obs),
            _ => out.push((t, vec![obs])),
        }
    }
    Ok(out)
}

/// One output row.
#[derive(Debug, Clone, PartialEq)]
pub enum Row {
    /// A pose at `t_s`.
    Pose(f64, Solution),
    /// No pose at `t_s`, and why.
    Failed(f64, SolveError),
}

impl Row {
    /// The row as CSV text (without the newline).
    pub fn to_csv(&self) -> String {
        match self {
            Row::Pose(t, s) => {
                let p = s.pose.translation.vector;
                let q = s.pose.rotation.quaternion();
                let flags = if s.ambiguous { "ambiguous" } else { "" };
                format!(
                    "{t:.9},{:.9},{:.9},{:.9},{:.12},{:.12},{:.12},{:.12},{},{:.6},{flags}",
                    p.x,
                    p.y,
                    p.z,
                    q.w,
                    q.i,
                    q.j,
                    q.k,
                    s.photodiodes,
                    s.rms_residual_rad.to_degrees()
                )
            }
            Row::Failed(t, e) => format!("# {t:.9}: {e}"),
        }
    }
}

/// The header of the output.
pub const HEADER: &str = "t_s,x_m,y_m,z_m,qw,qx,qy,qz,photodiodes,rms_residual_deg,flags";

/// Solves a timings file with the live driver's pipeline (board ticks are
/// nanoseconds of the file's clock).
pub fn solve_timings(
    options: &LighthouseOptions,
    layout: Layout,
    sweeps: &[TimedSweep],
) -> Vec<Row> {
    let mut o = options.clone();
    o.tick_hz = 1e9;
    let mut p = Pipeline::new(&o, layout);
    let mut rows = Vec::new();
    for s in sweeps {
        let t_sync_ticks = (s.t_sync_s * 1e9).round() as u64;
        let sweep = Sweep {
            station: s.station,
            axis: s.axis,
            t_sync_ticks,
            hits: s
                .hits
                .iter()
                .map(|&(sensor, t)| SweepHit {
                    sensor,
                    dt_ticks: (t - s.t_sync_s) * 1e9,
                    width_ticks: 0,
                })
                .collect(),
            board_hits: None,
        };
        let rep = p.on_sweep(sweep);
        match rep.solve {
            Some(Ok(solved)) => rows.push(Row::Pose(
                solved.t_board_nanos as f64 * 1e-9,
                solved.solution,
            )),
            Some(Err(e)) => rows.push(Row::Failed(s.t_sync_s, e)),
            None => {}
        }
    }
    rows
}

/// Solves an angles file with the live driver's solver.
pub fn solve_angles(
    options: &LighthouseOptions,
    layout: Layout,
    solves: &[(f64, Vec<Observation>)],
) -> Vec<Row> {
    let mut solver = Solver::new(layout, options.angle_model);
    solver.min_photodiodes = options.min_photodiodes;
    solver.max_residual_rad = options.max_residual_deg.to_radians();
    solver.memory_s = options.memory_ms as f64 * 1e-3;
    solves
        .iter()
        .map(|(t, obs)| match solver.solve(*t, obs) {
            Ok(s) => Row::Pose(*t, s),
            Err(e) => Row::Failed(*t, e),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_file_and_line() {
        let p = Path::new("t.csv");
        let e = parse_timings(
            "t_sync_s,station,axis,sensor,t_hit_s\n0.0,0,0,1,0.001\n0.0,0,2,1,0.001\n",
            p,
        )
        .unwrap_err();
        assert!(e.to_string().contains("t.csv, line 3: axis"), "{e}");
        let e = parse_timings("0.5,0,0,1,0.6\n0.1,0,1,1,0.2\n", p).unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("time order"),
            "{e}"
        );
        let e = parse_timings("0.5,0,0,1,0.4\n", p).unwrap_err();
        assert!(e.to_string().contains("before its sync"), "{e}");
        let e = parse_angles("t_s,sensor,h_rad,v_rad\n1,0,0.1\n", p).unwrap_err();
        assert!(e.to_string().contains("line 2: expected 4 fields"), "{e}");
        let e = parse_angles("1,0,x,0.2\n", p).unwrap_err();
        assert!(e.to_string().contains("line 1: h_rad = \"x\""), "{e}");
        assert!(matches!(
            detect("1,2,3\n", p),
            Err(OfflineError::Format { .. })
        ));
        assert_eq!(
            detect("t_s,sensor,h_rad,v_rad\n", p).unwrap(),
            Format::Angles
        );
        assert_eq!(detect("1,0,0,1,1.1\n", p).unwrap(), Format::Timings);
    }

    #[test]
    fn timings_group_into_sweeps() {
        let s = parse_timings(
            "# a comment\n0.0,0,0,0,0.004\n0.0,0,0,1,0.0041\n0.008,0,1,,\n0.016,0,0,2,0.02\n",
            Path::new("t.csv"),
        )
        .unwrap();
        assert_eq!(s.len(), 3);
        assert_eq!(s[0].hits.len(), 2);
        assert!(s[1].hits.is_empty());
        assert_eq!(s[2].hits, vec![(2, 0.02)]);
    }
}
