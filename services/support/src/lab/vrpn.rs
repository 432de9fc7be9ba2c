//! `[devices.<id>.vrpn]`: options of the VRPN tracker input driver.

use serde::{Deserialize, Serialize};

/// Options of `driver = "vrpn"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VrpnOptions {
    /// `Tracker0@host[:port]`, or `Tracker0@tcp://host[:port]` for TCP only.
    pub tracker: String,
}

impl VrpnOptions {
    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if !self.tracker.contains('@') {
            out.push(format!(
                "vrpn tracker = {:?} must look like Tracker0@host[:port]",
                self.tracker
            ));
        }
        out
    }
}
