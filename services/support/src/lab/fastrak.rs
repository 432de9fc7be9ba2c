//! `[devices.<id>.fastrak]`: options of the Polhemus Fastrak driver.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Options of `driver = "fastrak"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastrakOptions {
    /// Serial port, e.g. `/dev/ttyUSB0`.
    pub port: PathBuf,
    /// Baud rate; must match the unit's switches.
    #[serde(default = "default_baud")]
    pub baud: u32,
}

fn default_baud() -> u32 {
    38400
}

impl FastrakOptions {
    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if ![9600, 19200, 38400, 57600, 115200].contains(&self.baud) {
            out.push(format!(
                "fastrak baud = {} is not one of 9600, 19200, 38400, 57600, 115200",
                self.baud
            ));
        }
        out
    }
}
