//! `[bridge]`: the cross-host bridge `trackbus up` runs beside the drivers
//! (`services/bridge`, docs/bridge.md).
//!
//! ```toml
//! [bridge]                              # trackbus-bridge
//! role = "tracking"                     # or "render"
//! host = "tracker-pc"                   # this host's name (clock domain); default: hostname
//! listen = ["tcp/127.0.0.1:7447"]       # zenoh endpoints; loopback unless told otherwise
//! connect = []                          # e.g. ["tcp/192.168.10.2:7447"]
//! key_prefix = "trackbus/lab"           # default "trackbus/<bus>"
//! targets = ["head"]                    # tracking: exported; render: imported; default all
//! devices = ["wand-imu"]                # tracking: remote devices accepted; render: local devices sent
//! ```

use serde::{Deserialize, Serialize};

/// Which side of the link a bridge is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BridgeRole {
    /// The host with the fusion service: exports poses and status, takes
    /// remote drivers' samples in.
    #[default]
    Tracking,
    /// A render node: imports poses, sends its local drivers' samples out.
    Render,
}

impl BridgeRole {
    /// The name used on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Tracking => "tracking",
            Self::Render => "render",
        }
    }
}

/// `[bridge]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeSection {
    /// Tracking host or render node.
    #[serde(default)]
    pub role: BridgeRole,
    /// This host's name: its clock domain and status service; default the
    /// machine's host name.
    #[serde(default)]
    pub host: Option<String>,
    /// zenoh endpoints to listen on.
    #[serde(default = "default_listen")]
    pub listen: Vec<String>,
    /// zenoh endpoints to connect to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Key prefix of every message; default `trackbus/<bus>`.
    #[serde(default)]
    pub key_prefix: Option<String>,
    /// Targets exported (tracking) or imported (render); default all.
    #[serde(default)]
    pub targets: Option<Vec<String>>,
    /// Devices accepted from other hosts (tracking) or sent to the tracking
    /// host (render).
    #[serde(default)]
    pub devices: Vec<String>,
    /// A zenoh configuration file (json5, relative to the lab file) to
    /// start from: access control, TLS, authentication.
    #[serde(default)]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// Clock exchanges per second with every peer.
    #[serde(default = "default_clock_hz")]
    pub clock_hz: f64,
    /// Set false to keep the table without running the bridge.
    #[serde(default = "default_true")]
    pub enabled: bool,
}

impl Default for BridgeSection {
    fn default() -> Self {
        Self {
            role: BridgeRole::default(),
            host: None,
            listen: default_listen(),
            connect: Vec::new(),
            key_prefix: None,
            targets: None,
            devices: Vec::new(),
            zenoh_config: None,
            clock_hz: default_clock_hz(),
            enabled: true,
        }
    }
}

fn default_listen() -> Vec<String> {
    vec!["tcp/127.0.0.1:7447".into()]
}
fn default_clock_hz() -> f64 {
    10.0
}
fn default_true() -> bool {
    true
}

/// Whether a zenoh endpoint binds loopback only.
pub fn endpoint_is_loopback(e: &str) -> bool {
    let Some((_, rest)) = e.split_once('/') else {
        return false;
    };
    let host = rest.rsplit_once(':').map_or(rest, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// A valid zenoh key prefix: non-empty chunks of `A-Z a-z 0-9 _ -` split by
/// `/`, no wildcards.
pub fn key_prefix_problem(p: &str) -> Option<String> {
    let ok = !p.is_empty()
        && p.split('/').all(|c| {
            !c.is_empty()
                && c.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        });
    (!ok).then(|| {
        format!(
            "[bridge] key_prefix {p:?}: use non-empty parts of letters, digits, '-' and '_' split by '/'"
        )
    })
}

impl BridgeSection {
    /// What is wrong with the table, given the lab's devices.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        for e in self.listen.iter().chain(&self.connect) {
            let known = ["tcp/", "udp/", "tls/"].iter().any(|p| e.starts_with(p));
            if !known || !e.contains(':') {
                out.push(format!(
                    "[bridge] endpoint {e:?}: use tcp/ADDR:PORT or udp/ADDR:PORT (tls/ADDR:PORT with a bridge built with --features tls)"
                ));
            }
        }
        if self.listen.is_empty() && self.connect.is_empty() {
            out.push("[bridge] needs at least one endpoint in listen or connect".into());
        }
        if let Some(p) = &self.key_prefix
            && let Some(m) = key_prefix_problem(p)
        {
            out.push(m);
        }
        if let Some(h) = &self.host
            && trackbus_schema::Name::new(h).is_err()
        {
            out.push(format!(
                "[bridge] host {h:?}: up to 31 letters, digits, '-' and '_'"
            ));
        }
        for n in self.targets.iter().flatten().chain(&self.devices) {
            if trackbus_schema::Name::new(n).is_err() {
                out.push(format!(
                    "[bridge] {n:?} is not a valid target or device name"
                ));
            }
        }
        if !(self.clock_hz.is_finite() && self.clock_hz >= 0.1 && self.clock_hz <= 100.0) {
            out.push(format!(
                "[bridge] clock_hz = {} is out of range: 0.1 to 100",
                self.clock_hz
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_listen_on_loopback() {
        let b = BridgeSection::default();
        assert!(b.listen.iter().all(|e| endpoint_is_loopback(e)));
        assert!(b.problems().is_empty());
        assert!(!endpoint_is_loopback("tcp/0.0.0.0:7447"));
        assert!(endpoint_is_loopback("tcp/[::1]:7447"));
    }

    #[test]
    fn problems_name_bad_endpoints_prefixes_and_names() {
        let b = BridgeSection {
            listen: vec!["quic/1.2.3.4:1".into()],
            key_prefix: Some("a/*".into()),
            devices: vec!["bad name".into()],
            clock_hz: 0.0,
            ..BridgeSection::default()
        };
        let p = b.problems();
        assert_eq!(p.len(), 4, "{p:?}");
        assert!(p[0].contains("quic/"));
    }
}
