//! `[devices.<id>.vrpn]`: options of the VRPN tracker input driver.
//!
//! ```toml
//! [devices.optitrack]
//! driver = "vrpn"
//! rate_hz = 240                       # the server's report rate (per sensor)
//! [devices.optitrack.vrpn]
//! tracker = "Rigid0@10.0.0.5"         # or "Rigid0@tcp://10.0.0.5:3883"
//! sensors = [0, 1]                    # default: every sensor the server reports
//! ```

use std::net::Ipv4Addr;

use serde::{Deserialize, Serialize};

/// VRPN's default port (`vrpn_DEFAULT_LISTEN_PORT_NO`), TCP and UDP.
pub const DEFAULT_PORT: u16 = 3883;
/// Longest device (sender) name a VRPN peer accepts: a description payload
/// is at most 100 bytes, 4 of them the length and 1 the NUL.
pub const MAX_SENDER_LEN: usize = 95;

/// How the driver reaches the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VrpnTransport {
    /// VRPN's default: a UDP "lob" asks the server to call back over TCP;
    /// pose reports then arrive over UDP.
    Udp,
    /// `tcp://`: one TCP connection carries everything.
    Tcp,
}

impl VrpnTransport {
    /// Name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Udp => "udp",
            Self::Tcp => "tcp",
        }
    }
}

/// A parsed `Tracker0@host[:port]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrackerAddress {
    /// The device name on the server (`Tracker0`), everything before the last `@`.
    pub sender: String,
    /// Host name or dotted-quad address.
    pub host: String,
    /// TCP and UDP port of the server.
    pub port: u16,
    /// How to connect.
    pub transport: VrpnTransport,
}

impl std::fmt::Display for TrackerAddress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.transport {
            VrpnTransport::Udp => write!(f, "{}@{}:{}", self.sender, self.host, self.port),
            VrpnTransport::Tcp => write!(f, "{}@tcp://{}:{}", self.sender, self.host, self.port),
        }
    }
}

/// Why a tracker address cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AddressError {
    /// No `@`.
    #[error("{0:?} has no '@': write it as Tracker0@host[:port] or Tracker0@tcp://host[:port]")]
    NoAt(String),
    /// Nothing before the `@`.
    #[error("{0:?} has no device name before the '@' (for example Tracker0@host)")]
    EmptySender(String),
    /// The device name is longer than VRPN allows.
    #[error("device name {name:?} is {len} bytes; VRPN allows at most {MAX_SENDER_LEN}")]
    SenderTooLong {
        /// The name.
        name: String,
        /// Its length.
        len: usize,
    },
    /// No host after the `@`.
    #[error("{0:?} has no host after the '@'")]
    EmptyHost(String),
    /// The port is not a number in range.
    #[error("port {port:?} in {addr:?} is not a number from 1 to 65535")]
    BadPort {
        /// The whole address.
        addr: String,
        /// The port text.
        port: String,
    },
    /// The host has characters no host name or IPv4 address has.
    #[error("host {host:?} in {addr:?} is not a host name or IPv4 address (VRPN is IPv4 only)")]
    BadHost {
        /// The whole address.
        addr: String,
        /// The host text.
        host: String,
    },
    /// A VRPN location form this driver does not speak.
    #[error(
        "{scheme} locations ({addr:?}) are not supported: use Tracker0@host[:port] or Tracker0@tcp://host[:port]"
    )]
    Unsupported {
        /// The whole address.
        addr: String,
        /// The scheme found.
        scheme: String,
    },
}

impl TrackerAddress {
    /// Parses `Sender@location` the way VRPN does: the sender is everything
    /// before the *last* `@`; the location is `host[:port]`,
    /// `x-vrpn://host[:port]` (UDP lob mode) or `tcp://host[:port]` /
    /// `tcp:host[:port]` (TCP only). The default port is 3883. Host names are
    /// resolved later, when connecting.
    pub fn parse(addr: &str) -> Result<Self, AddressError> {
        let Some(at) = addr.rfind('@') else {
            return Err(AddressError::NoAt(addr.to_owned()));
        };
        let sender = &addr[..at];
        let location = &addr[at + 1..];
        if sender.is_empty() {
            return Err(AddressError::EmptySender(addr.to_owned()));
        }
        if sender.len() > MAX_SENDER_LEN || sender.contains('\0') {
            return Err(AddressError::SenderTooLong {
                name: sender.to_owned(),
                len: sender.len(),
            });
        }
        let lower = location.to_ascii_lowercase();
        let (transport, rest) = if let Some(r) = strip_prefix_ci(location, &lower, "tcp://") {
            (VrpnTransport::Tcp, r)
        } else if let Some(r) = strip_prefix_ci(location, &lower, "tcp:") {
            (VrpnTransport::Tcp, r)
        } else if let Some(r) = strip_prefix_ci(location, &lower, "x-vrpn://") {
            (VrpnTransport::Udp, r)
        } else {
            for scheme in ["x-vrsh:", "file:", "loopback:", "mpi:"] {
                if lower.starts_with(scheme) {
                    return Err(AddressError::Unsupported {
                        addr: addr.to_owned(),
                        scheme: scheme.trim_end_matches(':').to_owned(),
                    });
                }
            }
            if let Some(i) = location.find("://") {
                return Err(AddressError::Unsupported {
                    addr: addr.to_owned(),
                    scheme: location[..i].to_owned(),
                });
            }
            (VrpnTransport::Udp, location)
        };
        let rest = rest.strip_suffix('/').unwrap_or(rest);
        let (host, port) = match rest.rsplit_once(':') {
            Some((h, p)) => {
                let port = p.parse::<u16>().ok().filter(|p| *p != 0).ok_or_else(|| {
                    AddressError::BadPort {
                        addr: addr.to_owned(),
                        port: p.to_owned(),
                    }
                })?;
                (h, port)
            }
            None => (rest, DEFAULT_PORT),
        };
        if host.is_empty() {
            return Err(AddressError::EmptyHost(addr.to_owned()));
        }
        if !host
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'-' || b == b'_')
        {
            return Err(AddressError::BadHost {
                addr: addr.to_owned(),
                host: host.to_owned(),
            });
        }
        Ok(Self {
            sender: sender.to_owned(),
            host: host.to_owned(),
            port,
            transport,
        })
    }
}

fn strip_prefix_ci<'a>(s: &'a str, lower: &str, prefix: &str) -> Option<&'a str> {
    lower.starts_with(prefix).then(|| &s[prefix.len()..])
}

/// Options of `driver = "vrpn"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VrpnOptions {
    /// `Tracker0@host[:port]`, or `Tracker0@tcp://host[:port]` for TCP only.
    pub tracker: String,
    /// Connect in TCP-only mode even when `tracker` does not say `tcp://`
    /// (for servers behind NAT or a firewall that drops UDP). UDP mode has
    /// lower latency and is VRPN's default.
    #[serde(default)]
    pub prefer_tcp: bool,
    /// The sensors to publish; default: every sensor the server reports.
    /// Sensor `n` of the tracker is sensor `n` of the device.
    #[serde(default)]
    pub sensors: Option<Vec<u16>>,
    /// Local IPv4 address of the network interface to use in UDP mode (the
    /// address written into the lob, where the server calls back, and where
    /// the UDP reports arrive). Default: the address that routes to the server.
    #[serde(default)]
    pub bind: Option<Ipv4Addr>,
    /// How long one connection attempt may take, ms (TCP connect, or the
    /// server's call-back in UDP mode, plus the cookie exchange).
    #[serde(default = "default_connect_timeout")]
    pub connect_timeout_ms: u64,
    /// Delay before the first reconnect attempt, ms; it doubles after each
    /// failed attempt.
    #[serde(default = "default_retry_initial")]
    pub retry_initial_ms: u64,
    /// Longest delay between reconnect attempts, ms.
    #[serde(default = "default_retry_max")]
    pub retry_max_ms: u64,
    /// How often the driver pings the server, ms (VRPN clients ping once a second).
    #[serde(default = "default_ping_interval")]
    pub ping_interval_ms: u64,
    /// The connection is dropped and retried when nothing at all arrived for
    /// this long, ms (a live server answers every ping).
    #[serde(default = "default_stall_timeout")]
    pub stall_timeout_ms: u64,
    /// In UDP mode, poses of the first this-many ms after the first pose are
    /// held and released in time order (a VRPN server sends its first poses
    /// over TCP and later ones over UDP, which can overtake them). 0 turns it off.
    #[serde(default = "default_startup_reorder")]
    pub startup_reorder_ms: u64,
}

fn default_connect_timeout() -> u64 {
    3000
}
fn default_retry_initial() -> u64 {
    250
}
fn default_retry_max() -> u64 {
    8000
}
fn default_ping_interval() -> u64 {
    1000
}
fn default_stall_timeout() -> u64 {
    5000
}
fn default_startup_reorder() -> u64 {
    50
}

impl VrpnOptions {
    /// Options for `tracker` with every other option at its default.
    pub fn new(tracker: impl Into<String>) -> Self {
        Self {
            tracker: tracker.into(),
            prefer_tcp: false,
            sensors: None,
            bind: None,
            connect_timeout_ms: default_connect_timeout(),
            retry_initial_ms: default_retry_initial(),
            retry_max_ms: default_retry_max(),
            ping_interval_ms: default_ping_interval(),
            stall_timeout_ms: default_stall_timeout(),
            startup_reorder_ms: default_startup_reorder(),
        }
    }

    /// The parsed tracker address, with `prefer_tcp` applied.
    pub fn address(&self) -> Result<TrackerAddress, AddressError> {
        let mut a = TrackerAddress::parse(&self.tracker)?;
        if self.prefer_tcp {
            a.transport = VrpnTransport::Tcp;
        }
        Ok(a)
    }

    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Err(e) = self.address() {
            out.push(format!("vrpn tracker: {e}"));
        }
        if let Some(s) = &self.sensors {
            if s.is_empty() {
                out.push(
                    "vrpn sensors = [] selects nothing; leave it out to publish every sensor"
                        .into(),
                );
            }
            let mut sorted = s.clone();
            sorted.sort_unstable();
            if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
                out.push(format!("vrpn sensors lists sensor {} twice", w[0]));
            }
        }
        if let Some(ip) = self.bind
            && (ip.is_unspecified() || ip.is_multicast() || ip.is_broadcast())
        {
            out.push(format!(
                "vrpn bind = \"{ip}\" must be the address of one local interface (the server calls back to it)"
            ));
        }
        let mut range = |key: &str, v: u64, min: u64, max: u64| {
            if !(min..=max).contains(&v) {
                out.push(format!(
                    "vrpn {key} = {v} is out of range: {min} to {max} ms"
                ));
            }
        };
        range("connect_timeout_ms", self.connect_timeout_ms, 50, 60_000);
        range("retry_initial_ms", self.retry_initial_ms, 10, 60_000);
        range("retry_max_ms", self.retry_max_ms, 10, 600_000);
        range("ping_interval_ms", self.ping_interval_ms, 50, 60_000);
        range("stall_timeout_ms", self.stall_timeout_ms, 100, 600_000);
        range("startup_reorder_ms", self.startup_reorder_ms, 0, 1000);
        if self.retry_max_ms < self.retry_initial_ms {
            out.push(format!(
                "vrpn retry_max_ms = {} is less than retry_initial_ms = {}",
                self.retry_max_ms, self.retry_initial_ms
            ));
        }
        if self.stall_timeout_ms <= self.ping_interval_ms {
            out.push(format!(
                "vrpn stall_timeout_ms = {} must be longer than ping_interval_ms = {} (pings keep an idle server talking)",
                self.stall_timeout_ms, self.ping_interval_ms
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_supported_location_form() {
        let a = TrackerAddress::parse("Tracker0@localhost").unwrap();
        assert_eq!(
            a,
            TrackerAddress {
                sender: "Tracker0".into(),
                host: "localhost".into(),
                port: DEFAULT_PORT,
                transport: VrpnTransport::Udp
            }
        );
        let a = TrackerAddress::parse("Tracker0@10.0.0.5:3884").unwrap();
        assert_eq!((a.host.as_str(), a.port), ("10.0.0.5", 3884));
        let a = TrackerAddress::parse("Tracker0@x-vrpn://h:4000").unwrap();
        assert_eq!((a.transport, a.port), (VrpnTransport::Udp, 4000));
        let a = TrackerAddress::parse("Tracker0@tcp://h:4000").unwrap();
        assert_eq!((a.transport, a.host.as_str()), (VrpnTransport::Tcp, "h"));
        let a = TrackerAddress::parse("Tracker0@tcp:h").unwrap();
        assert_eq!((a.transport, a.port), (VrpnTransport::Tcp, DEFAULT_PORT));
        // The sender is everything before the last '@'.
        let a = TrackerAddress::parse("Dev@lab@h").unwrap();
        assert_eq!((a.sender.as_str(), a.host.as_str()), ("Dev@lab", "h"));
        assert_eq!(a.to_string(), "Dev@lab@h:3883");
    }

    #[test]
    fn refuses_what_it_cannot_connect_to() {
        assert!(matches!(
            TrackerAddress::parse("Tracker0"),
            Err(AddressError::NoAt(_))
        ));
        assert!(matches!(
            TrackerAddress::parse("@host"),
            Err(AddressError::EmptySender(_))
        ));
        assert!(matches!(
            TrackerAddress::parse("T@"),
            Err(AddressError::EmptyHost(_))
        ));
        assert!(matches!(
            TrackerAddress::parse("T@h:0"),
            Err(AddressError::BadPort { .. })
        ));
        assert!(matches!(
            TrackerAddress::parse("T@h:70000"),
            Err(AddressError::BadPort { .. })
        ));
        assert!(matches!(
            TrackerAddress::parse("T@[::1]:3883"),
            Err(AddressError::BadHost { .. })
        ));
        assert!(matches!(
            TrackerAddress::parse("T@file:/tmp/x.vrpn"),
            Err(AddressError::Unsupported { .. })
        ));
        assert!(matches!(
            TrackerAddress::parse("T@x-vrsh://h/prog"),
            Err(AddressError::Unsupported { .. })
        ));
        assert!(matches!(
            TrackerAddress::parse(&format!("{}@h", "a".repeat(96))),
            Err(AddressError::SenderTooLong { .. })
        ));
    }

    #[test]
    fn prefer_tcp_switches_the_transport() {
        let mut o = VrpnOptions::new("Tracker0@h");
        assert_eq!(o.address().unwrap().transport, VrpnTransport::Udp);
        o.prefer_tcp = true;
        assert_eq!(o.address().unwrap().transport, VrpnTransport::Tcp);
    }

    #[test]
    fn problems_name_the_option() {
        assert!(VrpnOptions::new("Tracker0@h").problems().is_empty());
        let mut o = VrpnOptions::new("Tracker0@h");
        o.sensors = Some(vec![1, 2, 1]);
        o.bind = Some(Ipv4Addr::UNSPECIFIED);
        o.retry_initial_ms = 5000;
        o.retry_max_ms = 1000;
        o.stall_timeout_ms = 500;
        let p = o.problems().join("\n");
        for key in ["sensors", "bind", "retry_max_ms", "stall_timeout_ms"] {
            assert!(p.contains(key), "{key} missing in {p}");
        }
        assert!(!VrpnOptions::new("nope").problems().is_empty());
    }

    #[test]
    fn toml_keys_are_checked() {
        let o: VrpnOptions =
            toml::from_str("tracker = \"T@h\"\nsensors = [0, 2]\nbind = \"127.0.0.1\"").unwrap();
        assert_eq!(o.sensors, Some(vec![0, 2]));
        assert_eq!(o.bind, Some(Ipv4Addr::LOCALHOST));
        assert_eq!(o.connect_timeout_ms, 3000);
        assert!(toml::from_str::<VrpnOptions>("tracker = \"T@h\"\nport = 1").is_err());
        assert!(toml::from_str::<VrpnOptions>("tracker = \"T@h\"\nbind = \"nope\"").is_err());
    }
}
