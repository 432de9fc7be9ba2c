//! `registration.toml`: what a registration produced, validated on read and
//! written atomically.
//!
//! ```toml
//! format = 1
//! interocular_m = 0.063
//!
//! [systems.fastrak]                 # a tracking system (a device id, or a lab `system`)
//! display_from_tracker = [          # M, row-major 4x4, metres
//!   [1.0, 0.0, 0.0, 0.0],
//!   [0.0, 1.0, 0.0, 0.0],
//!   [0.0, 0.0, 1.0, 0.3048],
//!   [0.0, 0.0, 0.0, 1.0],
//! ]
//! method = "averaged"
//!
//! [targets.head]                    # a target of the lab
//! sensor_from_target = [            # O: from the tracker sensor to the mid-eye point
//!   [1.0, 0.0, 0.0, 0.0],
//!   [0.0, 1.0, 0.0, -0.05],
//!   [0.0, 0.0, 1.0, 0.0],
//!   [0.0, 0.0, 0.0, 1.0],
//! ]
//! ```
//!
//! `M` must be a similarity (rotation, uniform scale, translation; scale 1 for
//! every solver except the optional similarity fit), `O` a rigid transform.
//! Anything else is refused with the entry and the reason, so a broken file
//! never takes effect.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Rotation3, Similarity3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

/// File format version this build reads and writes.
pub const FORMAT: u32 = 1;
/// Interocular distance used when a file does not give one: 63 mm, the
/// adult mean.
pub const DEFAULT_INTEROCULAR_M: f64 = 0.063;
/// How far a rotation part may be from orthonormal (after removing scale).
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-6;

/// Why a 4×4 matrix is not an acceptable transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransformError {
    /// NaN or infinity.
    #[error("it contains NaN or infinity")]
    NotFinite,
    /// The last row is not `[0, 0, 0, 1]`.
    #[error("its last row is {0:?}, not [0, 0, 0, 1]")]
    NotAffine([f64; 4]),
    /// The upper-left 3×3 has (near) zero scale.
    #[error("its rotation part has zero scale (singular)")]
    Singular,
    /// The upper-left 3×3 is not a scaled rotation.
    #[error(
        "its rotation part is not orthonormal (deviation {deviation:.2e}): shear or non-uniform scale"
    )]
    NotOrthonormal {
        /// max |RᵀR/s² − I|.
        deviation: f64,
    },
    /// The determinant is negative: a mirror, not a rotation.
    #[error("it is a reflection (negative determinant), not a rotation")]
    Reflection,
    /// A rigid transform was required but the matrix scales.
    #[error("it scales by {scale}, but a rigid transform (scale 1) is required")]
    Scaled {
        /// The scale found.
        scale: f64,
    },
}

/// Why a registration file cannot be loaded. The last good registration
/// stays in force whenever this is returned.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid TOML for this format (the message names the line).
    #[error("{path} is not a valid registration file")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The cause, with line and column.
        #[source]
        source: toml::de::Error,
    },
    /// The file is from another format version.
    #[error("{path} has format {found}; this build reads format {FORMAT}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The version found.
        found: u32,
    },
    /// A transform in the file is not acceptable.
    #[error("{path}: {entry} is refused")]
    Transform {
        /// The file.
        path: PathBuf,
        /// `systems.<name>.display_from_tracker` or `targets.<name>.sensor_from_target`.
        entry: String,
        /// Why.
        #[source]
        source: TransformError,
    },
    /// The interocular distance is not a plausible distance.
    #[error("{path}: interocular_m = {value} is not between 0 and 0.2 m")]
    Interocular {
        /// The file.
        path: PathBuf,
        /// The value found.
        value: f64,
    },
}

/// Why a registration file cannot be saved. Nothing on disk changed unless
/// the error says so.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// Writing the temporary file, the backup or the rename failed.
    #[error("cannot write {path}")]
    Io {
        /// The file being written.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

/// How good a capture or fit was; every field optional, written by the solvers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quality {
    /// Samples averaged.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub samples: Option<u32>,
    /// Known points fitted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub points: Option<u32>,
    /// How far the tracker moved during the capture window, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub motion_m: Option<f64>,
    /// How far the tracker turned during the capture window, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub motion_deg: Option<f64>,
    /// RMS residual of a fit, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_rms_m: Option<f64>,
    /// Largest residual of a fit, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_max_m: Option<f64>,
    /// RMS distance of the samples from their mean position during the
    /// capture window, metres (how steady the hold was).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub std_m: Option<f64>,
    /// RMS angle of the samples from their mean rotation during the capture
    /// window, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub std_deg: Option<f64>,
    /// RMS rotation residual of a fit, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_rms_deg: Option<f64>,
    /// Largest rotation residual of a fit, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_max_deg: Option<f64>,
    /// Time offset between two streams estimated before a hand-eye solve, s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_offset_s: Option<f64>,
    /// Free text: warnings the solver raised.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// Registration of one tracking system to the display.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemRegistration {
    /// `M`: maps tracker coordinates to display coordinates.
    pub display_from_tracker: Similarity3<f64>,
    /// Which method produced it (`basic`, `averaged`, `multi-point`, `hand-eye`, `manual`).
    pub method: Option<String>,
    /// When it was captured (RFC 3339, UTC).
    pub captured: Option<String>,
    /// Devices and sensors used for the capture.
    pub devices: Vec<String>,
    /// Capture and fit quality.
    pub quality: Quality,
}

impl SystemRegistration {
    /// A registration with only a transform.
    pub fn new(display_from_tracker: Similarity3<f64>) -> Self {
        Self {
            display_from_tracker,
            method: None,
            captured: None,
            devices: Vec::new(),
            quality: Quality::default(),
        }
    }
}

/// Registration of one target: the offset from its tracker sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetRegistration {
    /// `O`: from the sensor frame to the target frame (for glasses: the
    /// mid-eye point, axes of the display when the lenses face the screen).
    pub sensor_from_target: Isometry3<f64>,
    /// Which method produced it.
    pub method: Option<String>,
    /// When it was captured.
    pub captured: Option<String>,
    /// Devices and sensors used for the capture.
    pub devices: Vec<String>,
    /// Capture quality.
    pub quality: Quality,
}

impl TargetRegistration {
    /// A target registration with only an offset.
    pub fn new(sensor_from_target: Isometry3<f64>) -> Self {
        Self {
            sensor_from_target,
            method: None,
            captured: None,
            devices: Vec::new(),
            quality: Quality::default(),
        }
    }
}

/// The whole registration file.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// Interocular distance of the user, metres.
    pub interocular_m: f64,
    /// When the file was written.
    pub created: Option<String>,
    /// Per tracking system.
    pub systems: BTreeMap<String, SystemRegistration>,
    /// Per target.
    pub targets: BTreeMap<String, TargetRegistration>,
}

impl Default for Registration {
    fn default() -> Self {
        Self {
            interocular_m: DEFAULT_INTEROCULAR_M,
            created: None,
            systems: BTreeMap::new(),
            targets: BTreeMap::new(),
        }
    }
}

type Rows = [[f64; 4]; 4];

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDoc {
    format: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    interocular_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    created: Option<String>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    systems: BTreeMap<String, SystemDoc>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    targets: BTreeMap<String, TargetDoc>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SystemDoc {
    #[serde(deserialize_with = "display_from_tracker_rows")]
    display_from_tracker: Rows,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    method: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    captured: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    devices: Vec<String>,
    #[serde(default, skip_serializing_if = "is_default")]
    quality: Quality,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetDoc {
    #[serde(deserialize_with = "sensor_from_target_rows")]
    sensor_from_target: Rows,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    method: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    captured: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    devices: Vec<String>,
    #[serde(default, skip_serializing_if = "is_default")]
    quality: Quality,
}

/// Reads a 4×4 matrix field as rows of any length and refuses every other
/// shape. (A plain `[[f64; 4]; 4]` reads the first four numbers of a row and
/// silently drops the rest.) The parser adds the line to the message.
fn rows_4x4<'de, D: serde::Deserializer<'de>>(d: D, field: &str) -> Result<Rows, D::Error> {
    use serde::de::Error;
    let found = Vec::<Vec<f64>>::deserialize(d)?;
    let shape = |detail: String| {
        D::Error::custom(format!(
            "{field} must be 4 rows of 4 numbers (a row-major 4x4 matrix), but {detail}"
        ))
    };
    if found.len() != 4 {
        return Err(shape(format!("it has {} rows", found.len())));
    }
    let mut rows = [[0.0; 4]; 4];
    for (i, (row, out)) in found.iter().zip(&mut rows).enumerate() {
        *out = row.as_slice().try_into().map_err(|_| {
            shape(format!(
                "row {} has {} number{}",
                i + 1,
                row.len(),
                if row.len() == 1 { "" } else { "s" }
            ))
        })?;
    }
    Ok(rows)
}

fn display_from_tracker_rows<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Rows, D::Error> {
    rows_4x4(d, "display_from_tracker")
}

fn sensor_from_target_rows<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Rows, D::Error> {
    rows_4x4(d, "sensor_from_target")
}

fn is_default(q: &Quality) -> bool {
    *q == Quality::default()
}

/// A similarity from row-major 4×4 rows, or why not.
pub fn similarity_from_rows(rows: &Rows) -> Result<Similarity3<f64>, TransformError> {
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err(TransformError::NotFinite);
    }
    let last = rows[3];
    if last != [0.0, 0.0, 0.0, 1.0] {
        return Err(TransformError::NotAffine(last));
    }
    let a = Matrix3::from_fn(|r, c| rows[r][c]);
    let det = a.determinant();
    if det.abs() < 1e-12 {
        return Err(TransformError::Singular);
    }
    if det < 0.0 {
        return Err(TransformError::Reflection);
    }
    let scale = det.cbrt();
    let r = a / scale;
    let deviation = (r.transpose() * r - Matrix3::identity()).abs().max();
    if deviation > ORTHONORMAL_TOLERANCE {
        return Err(TransformError::NotOrthonormal { deviation });
    }
    // Nearest rotation to r (already orthonormal to 1e-6), polished to
    // machine precision, starting from r made orthonormal: the polish only
    // turns its guess, so a guess off orthonormal stays off.
    let mut guess = Rotation3::from_matrix_unchecked(r);
    guess.renormalize();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_eps(
        &r,
        f64::EPSILON,
        200,
        guess,
    ));
    let t = Vector3::new(rows[0][3], rows[1][3], rows[2][3]);
    Ok(Similarity3::from_parts(
        Translation3::from(t),
        rotation,
        scale,
    ))
}

/// A rigid transform from row-major 4×4 rows, or why not.
pub fn isometry_from_rows(rows: &Rows) -> Result<Isometry3<f64>, TransformError> {
    let s = similarity_from_rows(rows)?;
    if (s.scaling() - 1.0).abs() > ORTHONORMAL_TOLERANCE {
        return Err(TransformError::Scaled { scale: s.scaling() });
    }
    Ok(s.isometry)
}

/// Row-major 4×4 rows of a transform.
pub fn rows_of(m: &Matrix4<f64>) -> Rows {
    let mut rows = [[0.0; 4]; 4];
    for (r, row) in rows.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    rows
}

impl Registration {
    /// Parses and validates the text of a registration file; `path` is only
    /// used in error messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self, LoadError> {
        let doc: FileDoc = toml::from_str(text).map_err(|source| LoadError::Parse {
            path: path.to_owned(),
            source,
        })?;
        if doc.format != FORMAT {
            return Err(LoadError::Format {
                path: path.to_owned(),
                found: doc.format,
            });
        }
        let interocular_m = doc.interocular_m.unwrap_or(DEFAULT_INTEROCULAR_M);
        if !(interocular_m > 0.0 && interocular_m < 0.2) {
            return Err(LoadError::Interocular {
                path: path.to_owned(),
                value: interocular_m,
            });
        }
        let refused = |entry: String, source| LoadError::Transform {
            path: path.to_owned(),
            entry,
            source,
        };
        let mut systems = BTreeMap::new();
        for (name, s) in doc.systems {
            let m = similarity_from_rows(&s.display_from_tracker)
                .map_err(|e| refused(format!("systems.{name}.display_from_tracker"), e))?;
            systems.insert(
                name,
                SystemRegistration {
                    display_from_tracker: m,
                    method: s.method,
                    captured: s.captured,
                    devices: s.devices,
                    quality: s.quality,
                },
            );
        }
        let mut targets = BTreeMap::new();
        for (name, t) in doc.targets {
            let o = isometry_from_rows(&t.sensor_from_target)
                .map_err(|e| refused(format!("targets.{name}.sensor_from_target"), e))?;
            targets.insert(
                name,
                TargetRegistration {
                    sensor_from_target: o,
                    method: t.method,
                    captured: t.captured,
                    devices: t.devices,
                    quality: t.quality,
                },
            );
        }
        Ok(Self {
            interocular_m,
            created: doc.created,
            systems,
            targets,
        })
    }

    /// Reads and validates a registration file.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let text = fs::read_to_string(path).map_err(|source| LoadError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// The file text.
    pub fn to_toml(&self) -> String {
        let doc = FileDoc {
            format: FORMAT,
            interocular_m: Some(self.interocular_m),
            created: self.created.clone(),
            systems: self
                .systems
                .iter()
                .map(|(k, s)| {
                    (
                        k.clone(),
                        SystemDoc {
                            display_from_tracker: rows_of(&s.display_from_tracker.to_homogeneous()),
                            method: s.method.clone(),
                            captured: s.captured.clone(),
                            devices: s.devices.clone(),
                            quality: s.quality.clone(),
                        },
                    )
                })
                .collect(),
            targets: self
                .targets
                .iter()
                .map(|(k, t)| {
                    (
                        k.clone(),
                        TargetDoc {
                            sensor_from_target: rows_of(&t.sensor_from_target.to_homogeneous()),
                            method: t.method.clone(),
                            captured: t.captured.clone(),
                            devices: t.devices.clone(),
                            quality: t.quality.clone(),
                        },
                    )
                })
                .collect(),
        };
        let body = toml::to_string(&doc).unwrap_or_default();
        format!(
            "# trackbus registration: written by `trackbus register`; see docs/registration.md.\n{body}"
        )
    }

    /// Writes the file atomically: the text goes to a temporary file in the
    /// same directory, is flushed to disk, and replaces `path` by a rename, so
    /// a reader sees the old file or the new one, never half of either. An
    /// existing file is kept as `<path>.bak` (written the same way).
    pub fn save_atomic(&self, path: &Path) -> Result<(), SaveError> {
        if path.exists() {
            let backup = backup_path(path);
            let old = fs::read(path).map_err(|source| SaveError::Io {
                path: path.to_owned(),
                source,
            })?;
            write_atomic(&backup, &old)?;
        }
        write_atomic(path, self.to_toml().as_bytes())
    }
}

/// Where [`Registration::save_atomic`] keeps the previous file.
pub fn backup_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".bak");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through a temporary file in the same directory
/// (tempfile: a name nobody else holds, removed on any failure), fsync of
/// the file, an atomic rename (`persist`), and fsync of the directory so the
/// rename itself survives a power cut.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SaveError> {
    use std::os::unix::fs::PermissionsExt;
    let io = |source| SaveError::Io {
        path: path.to_owned(),
        source,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}.tmp-"))
        // Readable like a file an editor writes (tempfile's default is 0600).
        .permissions(fs::Permissions::from_mode(0o644))
        .tempfile_in(&dir)
        .map_err(io)?;
    tmp.write_all(bytes).map_err(io)?;
    tmp.as_file().sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    fs::File::open(&dir).and_then(|d| d.sync_all()).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample() -> Registration {
        let mut r = Registration::default();
        let m = Similarity3::from_parts(
            Translation3::new(0.1, -0.2, 0.3048),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
            1.0,
        );
        let mut sys = SystemRegistration::new(m);
        sys.method = Some("averaged".into());
        sys.devices = vec!["fastrak:0".into()];
        sys.quality.samples = Some(60);
        sys.quality.motion_m = Some(0.0004);
        r.systems.insert("fastrak".into(), sys);
        let mut head = TargetRegistration::new(Isometry3::from_parts(
            Translation3::new(0.0, -0.05, 0.02),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 1.0),
        ));
        head.devices = vec!["fastrak:1".into()];
        head.quality.std_m = Some(0.0002);
        head.quality.std_deg = Some(0.03);
        r.targets.insert("head".into(), head);
        r.interocular_m = 0.061;
        r
    }

    fn close(a: &Registration, b: &Registration) -> bool {
        a.systems.len() == b.systems.len()
            && a.systems
                .iter()
                .zip(&b.systems)
                .all(|((ka, sa), (kb, sb))| {
                    ka == kb
                        && (sa.display_from_tracker.to_homogeneous()
                            - sb.display_from_tracker.to_homogeneous())
                        .abs()
                        .max()
                            < 1e-12
                        && sa.quality == sb.quality
                        && sa.devices == sb.devices
                })
            && a.targets
                .iter()
                .zip(&b.targets)
                .all(|((ka, ta), (kb, tb))| {
                    ka == kb
                        && ta.devices == tb.devices
                        && ta.quality == tb.quality
                        && (ta.sensor_from_target.to_homogeneous()
                            - tb.sensor_from_target.to_homogeneous())
                        .abs()
                        .max()
                            < 1e-12
                })
            && a.interocular_m == b.interocular_m
    }

    #[test]
    fn round_trips_through_text() {
        let r = sample();
        let back = Registration::parse(&r.to_toml(), Path::new("x")).unwrap();
        assert!(close(&r, &back), "{r:?}\n{back:?}");
    }

    #[test]
    fn refuses_non_rigid_and_broken_matrices() {
        let base = |rows: &str| format!("format = 1\n[systems.s]\ndisplay_from_tracker = {rows}\n");
        let cases = [
            ("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]", "last row"),
            ("[[1,0,0,0],[0,2,0,0],[0,0,1,0],[0,0,0,1]]", "orthonormal"),
            ("[[1,0.3,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "orthonormal"),
            ("[[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "reflection"),
            ("[[0,0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,1]]", "singular"),
            ("[[1,0,0,nan],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "NaN"),
        ];
        for (rows, why) in cases {
            let err = Registration::parse(&base(rows), Path::new("r.toml")).unwrap_err();
            let msg = format!("{err}: {}", std::error::Error::source(&err).unwrap());
            assert!(msg.contains("systems.s.display_from_tracker"), "{msg}");
            // Issue 7: the reason once (the message did not repeat its source).
            assert_eq!(msg.matches(why).count(), 1, "{why}: {msg}");
        }
    }

    /// Issue 7: a row of 5 numbers was accepted and the extra one ignored.
    #[test]
    fn issue_7_wrong_matrix_shapes_are_refused_naming_the_field_and_line() {
        let good = "[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]";
        let cases = [
            (
                "[[1,0,0,0.25,9.0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
                "row 1 has 5",
            ),
            ("[[1,0,0,0.25],[0,1,0],[0,0,1,0],[0,0,0,1]]", "row 2 has 3"),
            ("[[1,0,0,0],[0,1,0,0],[0,0,1,0]]", "3 rows"),
            (
                "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1],[0,0,0,1]]",
                "5 rows",
            ),
            ("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1,0]]", "row 4 has 5"),
        ];
        for (field, section) in [
            ("display_from_tracker", "systems.s"),
            ("sensor_from_target", "targets.t"),
        ] {
            let text = format!("format = 1\n\n[{section}]\n{field} = [{good}]\n");
            assert!(Registration::parse(&text, Path::new("r.toml")).is_ok());
            for (rows, why) in cases {
                let text = format!("format = 1\n\n[{section}]\n{field} = {rows}\n");
                let err = Registration::parse(&text, Path::new("r.toml")).unwrap_err();
                let msg = format!("{err}: {}", std::error::Error::source(&err).unwrap());
                assert!(msg.contains(field), "{rows}: {msg}");
                assert!(msg.contains(why), "{rows}: {why}: {msg}");
                assert!(msg.contains("line 4"), "{rows}: {msg}");
            }
        }
    }

    #[test]
    fn uniform_scale_is_allowed_for_systems_but_not_targets() {
        let text = "format = 1\n[systems.s]\ndisplay_from_tracker = [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]\n";
        let r = Registration::parse(text, Path::new("r")).unwrap();
        assert!((r.systems["s"].display_from_tracker.scaling() - 2.0).abs() < 1e-12);
        let text = "format = 1\n[targets.t]\nsensor_from_target = [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]\n";
        let err = Registration::parse(text, Path::new("r")).unwrap_err();
        assert!(matches!(
            err,
            LoadError::Transform {
                source: TransformError::Scaled { .. },
                ..
            }
        ));
    }

    #[test]
    fn syntax_errors_name_the_line() {
        let text = "format = 1\n\n[systems.s]\ndisplay_from_tracker = [[1,0,0,0],\n";
        let err = Registration::parse(text, Path::new("r.toml")).unwrap_err();
        let source = std::error::Error::source(&err).unwrap().to_string();
        assert!(source.contains("line"), "{source}");
        let text = "format = 1\nbogus = 3\n";
        let err = Registration::parse(text, Path::new("r.toml")).unwrap_err();
        let source = std::error::Error::source(&err).unwrap().to_string();
        assert!(source.contains("bogus"), "{source}");
    }

    #[test]
    fn wrong_format_and_bad_interocular_are_refused() {
        assert!(matches!(
            Registration::parse("format = 2\n", Path::new("r")),
            Err(LoadError::Format { found: 2, .. })
        ));
        assert!(matches!(
            Registration::parse("format = 1\ninterocular_m = 63.0\n", Path::new("r")),
            Err(LoadError::Interocular { .. })
        ));
    }

    /// Found by AFL++ on the fuzz registration target (tests/fuzz, corpus
    /// `registration/crash-*`): a rotation part off orthonormal by less than
    /// the tolerance was "polished" from itself, which keeps its error, so the
    /// quaternion was not unit and the file did not read back the same.
    #[test]
    fn a_nearly_orthonormal_rotation_gives_a_unit_quaternion_and_reads_back() {
        let rows = [
            [1.000000446049, 0.0, 0.0, 0.0],
            [0.0, 2.220446049250313e-16, -1.0, -0.07],
            [0.0, 1.0, 2.220446049250313e-16, 0.02],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let o = isometry_from_rows(&rows).unwrap();
        let n = o.rotation.quaternion().norm();
        assert!((n - 1.0).abs() < 1e-12, "quaternion norm {n}");
        let r = o.rotation.to_rotation_matrix().into_inner();
        let dev = (r.transpose() * r - Matrix3::identity()).abs().max();
        assert!(dev < 1e-12, "rotation off orthonormal by {dev}");
        let again = isometry_from_rows(&rows_of(&o.to_homogeneous())).unwrap();
        assert!((again.to_homogeneous() - o.to_homogeneous()).abs().max() < 1e-12);
        let rows = [
            [0.0, 0.0, -1.000_000_011, -0.07],
            [0.0, 1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let s = similarity_from_rows(&rows).unwrap();
        assert!((s.isometry.rotation.quaternion().norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn save_is_atomic_and_keeps_a_backup() {
        let dir = std::env::temp_dir().join(format!("tb-reg-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("registration.toml");
        let first = sample();
        first.save_atomic(&path).unwrap();
        assert!(!backup_path(&path).exists());
        let mut second = sample();
        second.interocular_m = 0.065;
        second.save_atomic(&path).unwrap();
        let now = Registration::load(&path).unwrap();
        let bak = Registration::load(&backup_path(&path)).unwrap();
        assert_eq!(now.interocular_m, 0.065);
        assert_eq!(bak.interocular_m, 0.061);
        let leftovers: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty());
        use std::os::unix::fs::PermissionsExt;
        let mode = fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o644, 0o644, "mode {mode:o}");
        // A write that cannot happen leaves the file in force as it was.
        let before = fs::read(&path).unwrap();
        assert!(write_atomic(&dir.join("no-such-dir/registration.toml"), b"x").is_err());
        assert_eq!(fs::read(&path).unwrap(), before);
        fs::remove_dir_all(&dir).unwrap();
    }

    proptest! {
        #[test]
        fn any_similarity_survives_rows(
            t in prop::array::uniform3(-5.0f64..5.0),
            r in prop::array::uniform3(-3.0f64..3.0),
            s in 0.2f64..5.0,
        ) {
            let m = Similarity3::from_parts(
                Translation3::from(Vector3::from(t)),
                UnitQuaternion::from_euler_angles(r[0], r[1], r[2]),
                s,
            );
            let back = similarity_from_rows(&rows_of(&m.to_homogeneous())).unwrap();
            prop_assert!((back.to_homogeneous() - m.to_homogeneous()).abs().max() < 1e-9);
        }
    }
}
