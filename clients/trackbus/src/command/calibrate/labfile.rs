//! Writing the fitted eq. 7 slopes into the lab file's
//! `[targets.<t>.optical.crosstalk]`, keeping everything else of the file
//! as the user wrote it (comments, order, spacing, the comment after a
//! value): `toml_edit` edits the document in place.
//!
//! The new text must parse as a valid lab again and read back the slopes
//! written, or nothing is written. The file is replaced atomically (a
//! temporary file in the same directory, fsync, rename, fsync of the
//! directory: `trackbus_registration::file::write_atomic`), through a
//! symbolic link to the file it points at, and only if nobody changed it
//! since it was read.

use std::path::{Path, PathBuf};

use toml_edit::{DocumentMut, InlineTable, Item, Table, TableLike, Value};
use trackbus_support::lab::Lab;

/// Why the slopes cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file is not TOML (it was not changed).
    #[error("{path} is not valid TOML (not changed): {detail}")]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message, with the line.
        detail: String,
    },
    /// A key on the way to the crosstalk table is not a table.
    #[error("{path}: `{key}` is not a table (not changed)")]
    NotATable {
        /// The file.
        path: PathBuf,
        /// The dotted key.
        key: String,
    },
    /// The table of the target does not exist.
    #[error("{path} has no [targets.{target}.optical] table (not changed)")]
    NoOptical {
        /// The file.
        path: PathBuf,
        /// The target.
        target: String,
    },
    /// The edited text does not read back (a bug; nothing was written).
    #[error("{path}: the edited lab does not read back as written (not changed): {detail}")]
    ReadBack {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        detail: String,
    },
    /// The file changed while the calibration ran.
    #[error(
        "{path} changed while the calibration ran (not overwritten): run it again, or put mx = {mx}, my = {my} into [targets.{target}.optical.crosstalk] yourself"
    )]
    Changed {
        /// The file.
        path: PathBuf,
        /// The target.
        target: String,
        /// Slope to write.
        mx: f64,
        /// Slope to write.
        my: f64,
    },
    /// Reading or writing the file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The atomic write failed.
    #[error("cannot write {path}: {detail}")]
    Save {
        /// The file.
        path: PathBuf,
        /// Why.
        detail: String,
    },
}

/// A slope as written: rounded to 1e-6 (a micrometre of x per metre of z,
/// far below any camera's noise), no negative zero.
pub fn rounded(x: f64) -> f64 {
    let r = (x * 1e6).round() / 1e6;
    if r == 0.0 { 0.0 } else { r }
}

/// Sets `key` of `t` to `x`, keeping the decoration (spacing, a trailing
/// comment) of the value it replaces.
fn set_number(t: &mut dyn TableLike, key: &str, x: f64) {
    let mut new = Value::from(x);
    if let Some(old) = t.get_mut(key).and_then(Item::as_value_mut) {
        *new.decor_mut() = old.decor().clone();
        *old = new;
    } else {
        t.insert(key, Item::Value(new));
    }
}

fn table_like<'a>(
    item: &'a mut Item,
    path: &Path,
    key: &str,
) -> Result<&'a mut dyn TableLike, WriteError> {
    item.as_table_like_mut()
        .ok_or_else(|| WriteError::NotATable {
            path: path.to_owned(),
            key: key.to_owned(),
        })
}

/// `text` with `[targets.<target>.optical.crosstalk]` set to `mx`, `my`
/// (already [`rounded`]): the table's existing keys are changed in place;
/// a missing table is added (after the other tables of `optical`, or as an
/// inline table when `optical` is inline) with `note` as its comment.
pub fn with_crosstalk(
    text: &str,
    path: &Path,
    target: &str,
    mx: f64,
    my: f64,
    note: &str,
) -> Result<String, WriteError> {
    let mut doc: DocumentMut =
        text.parse()
            .map_err(|e: toml_edit::TomlError| WriteError::Syntax {
                path: path.to_owned(),
                detail: e.to_string().trim_end().to_owned(),
            })?;
    let no_optical = || WriteError::NoOptical {
        path: path.to_owned(),
        target: target.to_owned(),
    };
    let targets = doc.get_mut("targets").ok_or_else(no_optical)?;
    let targets = table_like(targets, path, "targets")?;
    let t = targets.get_mut(target).ok_or_else(no_optical)?;
    let t = table_like(t, path, &format!("targets.{target}"))?;
    let optical = t.get_mut("optical").ok_or_else(no_optical)?;
    let optical_key = format!("targets.{target}.optical");
    let inline_optical = optical.is_inline_table();
    let optical = table_like(optical, path, &optical_key)?;
    match optical.get_mut("crosstalk") {
        Some(c) => {
            let c = table_like(c, path, &format!("{optical_key}.crosstalk"))?;
            set_number(c, "mx", mx);
            set_number(c, "my", my);
        }
        None if inline_optical => {
            let mut c = InlineTable::new();
            c.insert("mx", Value::from(mx));
            c.insert("my", Value::from(my));
            c.fmt();
            optical.insert("crosstalk", Item::Value(Value::InlineTable(c)));
        }
        None => {
            let mut c = Table::new();
            c.insert("mx", toml_edit::value(mx));
            c.insert("my", toml_edit::value(my));
            c.decor_mut().set_prefix("\n");
            c.decor_mut().set_suffix(format!("  # {note}"));
            optical.insert("crosstalk", Item::Table(c));
        }
    }
    let out = doc.to_string();
    // It must still be a lab, and say what was meant.
    let lab = Lab::parse(&out, Some(path)).map_err(|e| WriteError::ReadBack {
        path: path.to_owned(),
        detail: format!("{e:#}"),
    })?;
    let back = lab
        .targets
        .iter()
        .find(|t| t.name.as_str() == target)
        .and_then(|t| t.config.optical.as_ref())
        .map(|o| (o.crosstalk.mx, o.crosstalk.my));
    if back != Some((mx, my)) {
        return Err(WriteError::ReadBack {
            path: path.to_owned(),
            detail: format!("wrote mx = {mx}, my = {my}, read back {back:?}"),
        });
    }
    Ok(out)
}

/// Writes the slopes into the lab file at `path`, whose text was `read`
/// when the calibration started. Returns the file written (the target of
/// a symbolic link).
pub fn write_crosstalk(
    path: &Path,
    read: &str,
    target: &str,
    mx: f64,
    my: f64,
    note: &str,
) -> Result<PathBuf, WriteError> {
    let real = std::fs::canonicalize(path).map_err(|source| WriteError::Io {
        path: path.to_owned(),
        source,
    })?;
    let now = std::fs::read_to_string(&real).map_err(|source| WriteError::Io {
        path: real.clone(),
        source,
    })?;
    if now != read {
        return Err(WriteError::Changed {
            path: path.to_owned(),
            target: target.to_owned(),
            mx,
            my,
        });
    }
    let out = with_crosstalk(&now, path, target, mx, my, note)?;
    trackbus_registration::file::write_atomic(&real, out.as_bytes()).map_err(|e| {
        WriteError::Save {
            path: real.clone(),
            detail: e.to_string(),
        }
    })?;
    Ok(real)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAB: &str = r#"# My lab: keep this comment.
[devices.imu]
driver = "sim"   # a simulated IMU
[devices.imu.sim.imu]

[devices.cam]
driver = "blob"

[targets.hand]
device = "imu"
[targets.hand.optical]
camera = "cam"     # the blob camera
led_spacing_m = 0.06

[targets.hand.optical.crosstalk]  # fitted 2026-01-01
mx = 0.0   # x per z
my = 0.0

[targets.other]
device = "imu"
"#;

    fn p() -> &'static Path {
        Path::new("lab.toml")
    }

    #[test]
    fn slopes_are_written_in_place_keeping_comments_and_layout() {
        let out = with_crosstalk(LAB, p(), "hand", 0.0123, -0.0456, "note").unwrap();
        let expected = LAB
            .replace("mx = 0.0   # x per z", "mx = 0.0123   # x per z")
            .replace("my = 0.0\n", "my = -0.0456\n");
        assert_eq!(out, expected);
    }

    #[test]
    fn a_missing_table_is_added_after_the_optical_table() {
        let lab = LAB.replace(
            "[targets.hand.optical.crosstalk]  # fitted 2026-01-01\nmx = 0.0   # x per z\nmy = 0.0\n",
            "[targets.hand.optical.scale]\ncx = 0.0022\n",
        );
        let out = with_crosstalk(&lab, p(), "hand", 0.5, 0.25, "by trackbus").unwrap();
        let expected = lab.replace(
            "cx = 0.0022\n",
            "cx = 0.0022\n\n[targets.hand.optical.crosstalk]  # by trackbus\nmx = 0.5\nmy = 0.25\n",
        );
        assert_eq!(out, expected);
    }

    #[test]
    fn inline_and_dotted_tables_are_edited_in_place() {
        let lab = "[devices.imu]\ndriver = \"sim\"\n[devices.imu.sim.imu]\n[devices.cam]\ndriver = \"blob\"\n\
                   [targets.hand]\ndevice = \"imu\"\noptical = { camera = \"cam\", crosstalk = { mx = 1.0, my = 2.0 } } # inline\n";
        let out = with_crosstalk(lab, p(), "hand", 0.1, 0.2, "n").unwrap();
        assert!(
            out.ends_with(
                "optical = { camera = \"cam\", crosstalk = { mx = 0.1, my = 0.2 } } # inline\n"
            ),
            "{out}"
        );
        // No crosstalk yet in an inline optical table: added inline.
        let lab = lab.replace(", crosstalk = { mx = 1.0, my = 2.0 }", "");
        let out = with_crosstalk(&lab, p(), "hand", 0.1, 0.2, "n").unwrap();
        assert!(out.contains("crosstalk = { mx = 0.1, my = 0.2 }"), "{out}");
        // Dotted keys.
        let lab = lab.replace(
            "optical = { camera = \"cam\" } # inline\n",
            "optical.camera = \"cam\"\noptical.crosstalk.mx = 3.0 # dotted\n",
        );
        let out = with_crosstalk(&lab, p(), "hand", 0.1, 0.2, "n").unwrap();
        assert!(
            out.contains("optical.crosstalk.mx = 0.1 # dotted\n"),
            "{out}"
        );
        let back = Lab::parse(&out, None).unwrap();
        let o = back.targets[0].config.optical.as_ref().unwrap();
        assert_eq!((o.crosstalk.mx, o.crosstalk.my), (0.1, 0.2));
    }

    #[test]
    fn a_target_without_optical_or_a_malformed_file_is_refused() {
        let e = with_crosstalk(LAB, p(), "other", 0.1, 0.2, "n").unwrap_err();
        assert!(
            e.to_string()
                .contains("no [targets.other.optical] table (not changed)"),
            "{e}"
        );
        let e = with_crosstalk("[targets.hand\n", p(), "hand", 0.1, 0.2, "n").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("not valid TOML (not changed)"), "{msg}");
        assert!(msg.contains("line 1"), "{msg}");
        let e = with_crosstalk(
            &LAB.replace(
                "[targets.hand.optical.crosstalk]",
                "[targets.hand.optical.crosstalk]\nmz = 1",
            ),
            p(),
            "hand",
            0.1,
            0.2,
            "n",
        )
        .unwrap_err();
        assert!(matches!(e, WriteError::ReadBack { .. }), "{e}");
    }

    #[test]
    fn the_file_is_replaced_only_when_unchanged_and_valid() {
        let dir = std::env::temp_dir().join(format!("trackbus-labfile-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("lab.toml");
        std::fs::write(&path, LAB).unwrap();
        write_crosstalk(&path, LAB, "hand", 0.01, 0.02, "n").unwrap();
        let now = std::fs::read_to_string(&path).unwrap();
        assert!(now.contains("mx = 0.01   # x per z"), "{now}");
        assert!(now.starts_with("# My lab: keep this comment.\n"));
        // Changed since it was read: refused, left alone.
        let e = write_crosstalk(&path, LAB, "hand", 0.5, 0.5, "n").unwrap_err();
        assert!(matches!(e, WriteError::Changed { .. }), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), now);
        // Malformed: refused, left alone, no temporary file left behind.
        let bad = "[targets.hand.optical\nmx = 1\n";
        std::fs::write(&path, bad).unwrap();
        let e = write_crosstalk(&path, bad, "hand", 0.5, 0.5, "n").unwrap_err();
        assert!(matches!(e, WriteError::Syntax { .. }), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), bad);
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("lab.toml")]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rounding_keeps_micro_slopes_and_drops_negative_zero() {
        assert_eq!(rounded(0.012_345_678), 0.012_346);
        assert_eq!(rounded(-1e-9).to_string(), "0");
        assert_eq!(rounded(-0.25), -0.25);
    }
}
