//! `[devices.<id>.marg]`: options of the MARG IMU driver (serial or HID).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Options of `driver = "marg"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MargOptions {
    /// Serial port, e.g. `/dev/ttyACM0`.
    #[serde(default)]
    pub port: Option<PathBuf>,
}

impl MargOptions {
    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.port.is_none() {
            out.push("marg needs `port`".to_owned());
        }
        out
    }
}
