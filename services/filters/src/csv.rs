//! The offline Madgwick run behind `trackbus filter madgwick`: IMU rows in,
//! one orientation row out per input row — the estimate after that row —
//! with exactly the filter the fusion service runs live.
//!
//! Input: `t,gx,gy,gz,ax,ay,az,mx,my,mz` per line (t in seconds, gyro in
//! rad/s, accel and mag in any unit; a zero mag is "no magnetometer" for
//! that row, a zero accel "no accelerometer"). Empty lines and lines
//! starting with `#` are skipped, and so is a first line of column names.
//! Output: `t,qw,qx,qy,qz` (sensor → earth, NWU), `t` copied as written.

use std::io::{BufRead, Write};

use crate::madgwick::{ConfigError, Counters, ImuReading, Madgwick, MadgwickConfig};

/// Where each row's Δt comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Timing {
    /// A fixed rate, Hz: every row (the first included) is one period.
    Rate(f64),
    /// Differences of the `t` column (seconds); the first row starts the clock.
    FromT,
}

/// Why an offline run failed.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// The filter settings are refused.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// `--rate` is not a positive finite number.
    #[error("rate {0} Hz must be a finite number > 0")]
    Rate(f64),
    /// A row does not have the ten numbers.
    #[error("line {line}: {problem}: {found:?} (expected t,gx,gy,gz,ax,ay,az,mx,my,mz)")]
    Malformed {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        problem: String,
        /// The line as read.
        found: String,
    },
    /// Reading the input failed.
    #[error("cannot read line {line}")]
    Read {
        /// 1-based line number.
        line: usize,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Writing the output failed.
    #[error("cannot write the output")]
    Write(#[source] std::io::Error),
}

/// What an offline run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSummary {
    /// Rows filtered (= rows written).
    pub rows: u64,
    /// The filter's counters (updates of each kind, skipped rows).
    pub counters: Counters,
    /// The final gyro bias estimate, rad/s.
    pub gyro_bias: [f64; 3],
    /// The first skipped row and why, if any.
    pub first_skip: Option<(usize, crate::madgwick::Skip)>,
}

/// Filters every row of `input` into `output`; `progress` is called with
/// the number of bytes read so far, every 4096 rows.
pub fn run(
    input: impl BufRead,
    mut output: impl Write,
    config: MadgwickConfig,
    timing: Timing,
    mut progress: impl FnMut(u64),
) -> Result<RunSummary, CsvError> {
    if let Timing::Rate(hz) = timing
        && !(hz.is_finite() && hz > 0.0)
    {
        return Err(CsvError::Rate(hz));
    }
    let mut filter = Madgwick::new(config)?;
    writeln!(output, "t,qw,qx,qy,qz").map_err(CsvError::Write)?;
    let mut rows = 0u64;
    let mut bytes = 0u64;
    let mut seen_data = false;
    let mut first_skip = None;
    for (i, line) in input.lines().enumerate() {
        let n = i + 1;
        let text = line.map_err(|source| CsvError::Read { line: n, source })?;
        bytes += text.len() as u64 + 1;
        let trimmed = text.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = trimmed.split(',').map(str::trim).collect();
        let malformed = |problem: String| CsvError::Malformed {
            line: n,
            problem,
            found: text.clone(),
        };
        let parsed: Result<Vec<f64>, usize> = fields
            .iter()
            .enumerate()
            .map(|(k, f)| f.parse::<f64>().map_err(|_| k))
            .collect();
        let values = match parsed {
            Ok(v) => v,
            // Column names before the first row.
            Err(_)
                if !seen_data
                    && fields
                        .first()
                        .is_some_and(|f| f.starts_with(|c: char| c.is_ascii_alphabetic())) =>
            {
                continue;
            }
            Err(k) => {
                return Err(malformed(format!(
                    "column {} ({}) is not a number",
                    k + 1,
                    COLUMNS.get(k).copied().unwrap_or("extra")
                )));
            }
        };
        if values.len() != COLUMNS.len() {
            return Err(malformed(format!(
                "{} columns instead of {}",
                values.len(),
                COLUMNS.len()
            )));
        }
        seen_data = true;
        let r = ImuReading {
            gyro: [values[1], values[2], values[3]],
            accel: [values[4], values[5], values[6]],
            mag: [values[7], values[8], values[9]],
        };
        let result = match timing {
            Timing::Rate(hz) => filter.update_dt(1.0 / hz, &r),
            Timing::FromT => filter.update_at(values[0], &r),
        };
        if let Err(skip) = result
            && first_skip.is_none()
        {
            first_skip = Some((n, skip));
        }
        let q = filter.quaternion();
        writeln!(output, "{},{},{},{},{}", fields[0], q[0], q[1], q[2], q[3])
            .map_err(CsvError::Write)?;
        rows += 1;
        if rows.is_multiple_of(4096) {
            progress(bytes);
        }
    }
    output.flush().map_err(CsvError::Write)?;
    progress(bytes);
    Ok(RunSummary {
        rows,
        counters: filter.counters(),
        gyro_bias: filter.gyro_bias(),
        first_skip,
    })
}

const COLUMNS: [&str; 10] = ["t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"];

#[cfg(test)]
mod tests {
    use super::*;

    fn go(text: &str, timing: Timing) -> Result<(String, RunSummary), CsvError> {
        let mut out = Vec::new();
        let s = run(
            text.as_bytes(),
            &mut out,
            MadgwickConfig::default(),
            timing,
            |_| {},
        )?;
        Ok((String::from_utf8(out).unwrap(), s))
    }

    #[test]
    fn one_row_out_per_row_in_and_the_same_numbers_as_the_filter() {
        let text = "t,gx,gy,gz,ax,ay,az,mx,my,mz\n# still\n0.00,0.1,0,0,0,0,9.8,20,0,-40\n\n0.01,0.1,0,0,0,0,9.8,20,0,-40\n0.02,0.1,0,0,0,0,9.8,0,0,0\n";
        let (out, s) = go(text, Timing::FromT).unwrap();
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines[0], "t,qw,qx,qy,qz");
        assert_eq!(lines.len(), 4);
        assert_eq!(s.rows, 3);
        assert_eq!(s.counters.marg, 1);
        assert_eq!(s.counters.imu, 1);
        assert!(lines[1].starts_with("0.00,1,0,0,0"), "{}", lines[1]);
        // The same as the library filter fed by hand.
        let mut f = Madgwick::new(MadgwickConfig::default()).unwrap();
        let r = ImuReading {
            gyro: [0.1, 0.0, 0.0],
            accel: [0.0, 0.0, 9.8],
            mag: [20.0, 0.0, -40.0],
        };
        f.update_at(0.0, &r).unwrap();
        f.update_at(0.01, &r).unwrap();
        let q = f.quaternion();
        assert_eq!(
            lines[2],
            format!("0.01,{},{},{},{}", q[0], q[1], q[2], q[3])
        );
        // At a fixed rate the first row is integrated too.
        let (out, s) = go(text, Timing::Rate(100.0)).unwrap();
        assert_eq!(s.counters.marg, 2);
        assert!(!out.lines().nth(1).unwrap().starts_with("0.00,1,0,0,0"));
    }

    #[test]
    fn malformed_rows_name_their_line() {
        let cases = [
            (
                "0,0,0,0,0,0,1,0,0,0\n0,0,0,x,0,0,1,0,0,0\n",
                "line 2",
                "column 4 (gz)",
            ),
            ("0,0,0,0,0,0,1,0,0\n", "line 1", "9 columns"),
            ("# c\n\n0,0,0,0,0,0,1,0,0,0,7\n", "line 3", "11 columns"),
            ("0,0,0,0,0,0,1,0,0,0\nt,gx\n", "line 2", "column 1 (t)"),
        ];
        for (text, line, what) in cases {
            let e = go(text, Timing::FromT).unwrap_err().to_string();
            assert!(e.contains(line) && e.contains(what), "{e}");
        }
        assert!(matches!(go("", Timing::Rate(0.0)), Err(CsvError::Rate(_))));
    }

    #[test]
    fn skipped_rows_keep_the_estimate_and_are_reported() {
        let text = "0,0,0,0,0,0,1,0,0,0\n0.01,0.5,0,0,0,0,1,0,0,0\n0.01,0.5,0,0,0,0,1,0,0,0\n0.02,nan,0,0,0,0,1,0,0,0\n";
        let (out, s) = go(text, Timing::FromT).unwrap();
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines.len(), 5);
        let q = |l: &str| l.split_once(',').unwrap().1.to_owned();
        assert_eq!(q(lines[2]), q(lines[3]));
        assert_eq!(q(lines[2]), q(lines[4]));
        assert_eq!(s.counters.skipped(), 2);
        assert_eq!(s.first_skip.map(|(l, _)| l), Some(3));
    }
}
