//! Scripted trajectories from a CSV file (`trajectory = "csv"` of the
//! simulated devices).
//!
//! One pose per line: `t_s,x_m,y_m,z_m,qw,qx,qy,qz`, times strictly
//! increasing, in display coordinates. Empty lines, lines starting with `#`
//! and a first line that is a header are skipped. Between rows the pose is
//! interpolated (positions linearly, orientations by slerp); after the last
//! row the script repeats.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// Why a script cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    /// The file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A line is not 8 numbers.
    #[error("{path}, line {line}: expected 8 numbers t_s,x_m,y_m,z_m,qw,qx,qy,qz, found {found:?}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The line.
        found: String,
    },
    /// A value is not finite or a quaternion is zero.
    #[error("{path}, line {line}: non-finite value or zero quaternion")]
    BadValue {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
    },
    /// Times do not increase.
    #[error("{path}, line {line}: time {t} is not after the previous row's")]
    NotIncreasing {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The time found.
        t: f64,
    },
    /// Fewer than two rows.
    #[error("{path} has {rows} pose rows; a script needs at least 2")]
    TooShort {
        /// The file.
        path: PathBuf,
        /// Rows found.
        rows: usize,
    },
}

/// A loaded script.
#[derive(Debug, Clone)]
pub struct Script {
    times: Vec<f64>,
    poses: Vec<Isometry3<f64>>,
}

impl Script {
    /// Loads and checks a script file.
    pub fn load(path: &Path) -> Result<Self, ScriptError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScriptError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses script text; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ScriptError> {
        let mut times = Vec::new();
        let mut poses = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Result<Vec<f64>, _> =
                line.split(',').map(|f| f.trim().parse::<f64>()).collect();
            let v = match fields {
                Ok(v) if v.len() == 8 => v,
                // A header line (words) before the first row is allowed.
                Err(_)
                    if times.is_empty()
                        && line.chars().any(|c| c.is_ascii_alphabetic())
                        && !line.contains("nan")
                        && !line.contains("inf") =>
                {
                    continue;
                }
                _ => {
                    return Err(ScriptError::Malformed {
                        path: path.to_owned(),
                        line: i + 1,
                        found: line.to_owned(),
                    });
                }
            };
            let q = Quaternion::new(v[4], v[5], v[6], v[7]);
            if v.iter().any(|x| !x.is_finite()) || q.norm() < 1e-9 {
                return Err(ScriptError::BadValue {
                    path: path.to_owned(),
                    line: i + 1,
                });
            }
            if let Some(last) = times.last()
                && v[0] <= *last
            {
                return Err(ScriptError::NotIncreasing {
                    path: path.to_owned(),
                    line: i + 1,
                    t: v[0],
                });
            }
            times.push(v[0]);
            poses.push(Isometry3::from_parts(
                Translation3::from(Vector3::new(v[1], v[2], v[3])),
                UnitQuaternion::from_quaternion(q),
            ));
        }
        if times.len() < 2 {
            return Err(ScriptError::TooShort {
                path: path.to_owned(),
                rows: times.len(),
            });
        }
        Ok(Self { times, poses })
    }

    /// The pose at `t_s` seconds, repeating after the last row.
    pub fn at(&self, t_s: f64) -> Isometry3<f64> {
        let t0 = self.times[0];
        let span = self.times[self.times.len() - 1] - t0;
        let t = t0 + (t_s - t0).rem_euclid(span);
        let k = self
            .times
            .partition_point(|x| *x <= t)
            .clamp(1, self.times.len() - 1);
        let (ta, tb) = (self.times[k - 1], self.times[k]);
        let f = ((t - ta) / (tb - ta)).clamp(0.0, 1.0);
        let (a, b) = (&self.poses[k - 1], &self.poses[k]);
        let p = a.translation.vector.lerp(&b.translation.vector, f);
        let r = a.rotation.slerp(&b.rotation, f);
        Isometry3::from_parts(Translation3::from(p), r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "t_s,x_m,y_m,z_m,qw,qx,qy,qz\n# comment\n0,0,0,0,1,0,0,0\n1,1,0,0,0.7071067811865476,0,0,0.7071067811865476\n2,1,1,0,0,0,0,1\n";

    #[test]
    fn interpolates_and_repeats() {
        let s = Script::parse(TEXT, Path::new("s.csv")).unwrap();
        let mid = s.at(0.5);
        assert!((mid.translation.vector - Vector3::new(0.5, 0.0, 0.0)).norm() < 1e-12);
        assert!((mid.rotation.angle() - std::f64::consts::FRAC_PI_4).abs() < 1e-9);
        let again = s.at(2.5);
        assert!((again.translation.vector - mid.translation.vector).norm() < 1e-12);
        assert!((s.at(1.5).translation.vector - Vector3::new(1.0, 0.5, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn refuses_bad_scripts_with_the_line() {
        let cases = [
            ("0,0,0,0,1,0,0,0\n1,1,0\n", "line 2"),
            ("0,0,0,0,1,0,0,0\n0,1,0,0,1,0,0,0\n", "not after"),
            ("0,0,0,0,1,0,0,0\n1,nan,0,0,1,0,0,0\n", "line 2"),
            ("0,0,0,0,0,0,0,0\n1,0,0,0,1,0,0,0\n", "zero quaternion"),
            ("0,0,0,0,1,0,0,0\n", "at least 2"),
        ];
        for (text, needle) in cases {
            let e = Script::parse(text, Path::new("s.csv"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{needle}: {e}");
        }
    }
}
