//! Photodiode layouts: inline in lab.toml (`photodiodes = [...]`) or in a
//! layout file (`layout = "file.toml"`, `[[photodiode]]` tables).

use std::path::{Path, PathBuf};

use trackbus_support::lab::lighthouse::{
    LayoutFile, LighthouseOptions, LighthouseSource, Photodiode, default_photodiodes,
    layout_problems,
};

/// Why a layout cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// The file cannot be read.
    #[error("cannot read the photodiode layout {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a layout (the cause names the line).
    #[error("{path} is not a photodiode layout")]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        #[source]
        source: Box<toml::de::Error>,
    },
    /// The layout is not usable.
    #[error("{where_}: {problem}")]
    Invalid {
        /// The file, or "lab.toml photodiodes".
        where_: String,
        /// What is wrong.
        problem: String,
    },
    /// No layout given.
    #[error(
        "no photodiode layout: set `layout` or `photodiodes` in [devices.<id>.lighthouse], or give --layout"
    )]
    Missing,
}

/// Reads a layout file.
pub fn load(path: &Path) -> Result<Vec<Photodiode>, LayoutError> {
    let text = std::fs::read_to_string(path).map_err(|source| LayoutError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse(&text, path)
}

/// Parses layout text; `path` is for messages.
pub fn parse(text: &str, path: &Path) -> Result<Vec<Photodiode>, LayoutError> {
    let f: LayoutFile = toml::from_str(text).map_err(|source| LayoutError::Syntax {
        path: path.to_owned(),
        source: Box::new(source),
    })?;
    check(f.photodiode, &path.display().to_string())
}

fn check(p: Vec<Photodiode>, where_: &str) -> Result<Vec<Photodiode>, LayoutError> {
    if p.len() < 3 {
        return Err(LayoutError::Invalid {
            where_: where_.to_owned(),
            problem: format!(
                "{} photodiodes; a pose needs at least 3 (give a [[photodiode]] table for each)",
                p.len()
            ),
        });
    }
    if let Some(problem) = layout_problems(&p).into_iter().next() {
        return Err(LayoutError::Invalid {
            where_: where_.to_owned(),
            problem,
        });
    }
    Ok(p)
}

/// The layout the options name: the file (resolved against `base_dir`),
/// the inline list, or for a simulated station the default square.
pub fn of_options(o: &LighthouseOptions, base_dir: &Path) -> Result<Vec<Photodiode>, LayoutError> {
    if let Some(f) = &o.layout {
        let path = if f.is_absolute() {
            f.clone()
        } else {
            base_dir.join(f)
        };
        return load(&path);
    }
    if !o.photodiodes.is_empty() {
        return check(o.photodiodes.clone(), "lab.toml photodiodes");
    }
    if o.source == LighthouseSource::Sim {
        return Ok(default_photodiodes());
    }
    Err(LayoutError::Missing)
}

/// The layout as a layout file's text.
pub fn to_toml(p: &[Photodiode]) -> String {
    let mut s = String::from("# Photodiode layout: positions in the body frame, metres.\n");
    for d in p {
        s.push_str(&format!(
            "\n[[photodiode]]\nposition_m = {:?}\n",
            d.position_m
        ));
        if let Some(n) = d.normal {
            s.push_str(&format!("normal = {n:?}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_layout_file_round_trips_and_errors_name_the_line() {
        let p = default_photodiodes();
        let text = to_toml(&p);
        assert_eq!(parse(&text, Path::new("l.toml")).unwrap(), p);
        let e = parse(
            "[[photodiode]]\nposition = [0, 0, 0]\n",
            Path::new("l.toml"),
        )
        .unwrap_err();
        let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
        assert!(msg.contains("line 2"), "{msg}");
        let e = parse(
            "[[photodiode]]\nposition_m = [0, 0, 0]\n",
            Path::new("l.toml"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("at least 3"), "{e}");
    }
}
