//! `[devices.<id>.fastrak]`: options of the Polhemus Fastrak driver.
//!
//! ```toml
//! [devices.fastrak]
//! driver = "fastrak"
//! [devices.fastrak.fastrak]
//! port = "/dev/ttyUSB0"
//! baud = 38400                 # must match the unit's switches
//! stations = [1, 2]            # published as sensors 0 and 1
//! hemisphere = "X+"            # the paper's setting
//! units = "inches"             # or "cm"; published in metres either way
//! position_filter = { f = 0.2, flow = 0.2, fhigh = 0.8, factor = 0.8 }
//! attitude_filter = { f = 0.2, flow = 0.2, fhigh = 0.8, factor = 0.8 }
//! extra_commands = ["*1"]      # sent with CR before binary mode; "*N" sleeps N s
//! device_latency_us = 4000
//! watchdog_ms = 2000
//! [devices.fastrak.fastrak.timing]
//! byte_delay_ms = 2000
//! ```

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Baud rates the driver accepts (those VRPN's serial layer accepts from
/// 9600 up; the unit's own switches choose one).
pub const FASTRAK_BAUDS: [u32; 5] = [9600, 19200, 38400, 57600, 115200];

/// Highest station number of a Fastrak (it has four receiver ports).
pub const FASTRAK_MAX_STATIONS: u8 = 4;

/// Options of `driver = "fastrak"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastrakOptions {
    /// Serial port, e.g. `/dev/ttyUSB0` (a `/dev/serial/by-id/...` link
    /// survives re-plugging a USB adapter).
    pub port: PathBuf,
    /// Baud rate; must match the unit's switches (the driver never changes
    /// the unit's rate). 8 data bits, no parity, 1 stop bit, no flow control.
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Stations (receiver ports 1 to 4) whose records are published; station
    /// `n` is published as sensor `n - 1`. All four are configured anyway,
    /// so every record on the wire has the same length; records of stations
    /// not listed here are counted and dropped.
    #[serde(default = "default_stations")]
    pub stations: Vec<u8>,
    /// Tracking hemisphere sent to every station (`H<n>,<p1>,<p2>,<p3>`).
    #[serde(default)]
    pub hemisphere: Hemisphere,
    /// Units the unit reports positions in (`U` inches, `u` centimetres).
    /// Positions are published in metres either way.
    #[serde(default)]
    pub units: Units,
    /// Position filter (`x` command); absent: not sent, the unit keeps its
    /// own setting.
    #[serde(default)]
    pub position_filter: Option<Filter>,
    /// Attitude filter (`v` command); absent: not sent.
    #[serde(default)]
    pub attitude_filter: Option<Filter>,
    /// Extra commands sent after the filters and before binary mode, each
    /// followed by a carriage return; an entry `"*N"` sleeps N seconds
    /// instead (VRPN's convention). Must not change the output list or the
    /// output mode (`O`, `F`, `f`, `C`, `c`): the driver sets those.
    #[serde(default)]
    pub extra_commands: Vec<String>,
    /// Delay from the physical measurement to the start of the record on
    /// the wire, µs; subtracted from `t_sample`. The default is Polhemus's
    /// specified Fastrak latency (4 ms); 0 turns the correction off.
    #[serde(default = "default_device_latency_us")]
    pub device_latency_us: u64,
    /// Without a valid record for this long, ms, the driver reopens the port
    /// and resets the unit.
    #[serde(default = "default_watchdog_ms")]
    pub watchdog_ms: u64,
    /// Wait before the first reopen after a failure, ms; doubles on each
    /// further failure in a row.
    #[serde(default = "default_backoff_ms")]
    pub reconnect_backoff_ms: u64,
    /// Longest wait between reopen attempts, ms.
    #[serde(default = "default_max_backoff_ms")]
    pub max_reconnect_backoff_ms: u64,
    /// Waits of the reset sequence.
    #[serde(default)]
    pub timing: ResetTiming,
}

/// The hemisphere of operation: the half-space around the transmitter the
/// receivers are in. The Fastrak cannot tell the two halves apart; the
/// paper's setup used `X+`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Hemisphere {
    /// `+x` half-space (`H<n>,1,0,0`).
    #[default]
    #[serde(rename = "X+")]
    XPlus,
    /// `-x` half-space (`H<n>,-1,0,0`).
    #[serde(rename = "X-")]
    XMinus,
    /// `+y` half-space (`H<n>,0,1,0`).
    #[serde(rename = "Y+")]
    YPlus,
    /// `-y` half-space (`H<n>,0,-1,0`).
    #[serde(rename = "Y-")]
    YMinus,
    /// `+z` half-space (`H<n>,0,0,1`).
    #[serde(rename = "Z+")]
    ZPlus,
    /// `-z` half-space (`H<n>,0,0,-1`).
    #[serde(rename = "Z-")]
    ZMinus,
}

impl Hemisphere {
    /// The vector pointing into the hemisphere, as sent in the `H` command.
    pub fn vector(self) -> [i8; 3] {
        match self {
            Self::XPlus => [1, 0, 0],
            Self::XMinus => [-1, 0, 0],
            Self::YPlus => [0, 1, 0],
            Self::YMinus => [0, -1, 0],
            Self::ZPlus => [0, 0, 1],
            Self::ZMinus => [0, 0, -1],
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::XPlus => "X+",
            Self::XMinus => "X-",
            Self::YPlus => "Y+",
            Self::YMinus => "Y-",
            Self::ZPlus => "Z+",
            Self::ZMinus => "Z-",
        }
    }
}

/// Position units of the unit's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    /// Inches (`U`, the unit's default).
    #[default]
    Inches,
    /// Centimetres (`u`).
    Cm,
}

impl Units {
    /// Metres per output unit.
    pub fn metres_per_unit(self) -> f64 {
        match self {
            Self::Inches => 0.0254,
            Self::Cm => 0.01,
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Inches => "inches",
            Self::Cm => "cm",
        }
    }
}

/// Parameters of the Fastrak's adaptive filter (`x` position, `v`
/// attitude): `<cmd>F,FLOW,FHIGH,FACTOR`. The manual's recommended starting
/// values, which VRPN always sends, are 0.2, 0.2, 0.8, 0.8.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Filter {
    /// Sensitivity of the adaptation, 0 to 1.
    pub f: f64,
    /// Heaviest filtering (lowest weight of a new sample), 0 to 1.
    pub flow: f64,
    /// Lightest filtering (highest weight of a new sample), `flow` to 1.
    pub fhigh: f64,
    /// Largest change of the weight per update, 0 to 1.
    pub factor: f64,
}

/// Waits of the reset sequence, ms. The defaults are VRPN's, which work on
/// a real unit; a unit on a fast link or an emulator needs far less.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetTiming {
    /// After each byte of the escalating reset string (`c`, CR, ^Y).
    #[serde(default = "default_byte_delay_ms")]
    pub byte_delay_ms: u64,
    /// After ^Y (re-initialise), sent from the third attempt on; 10 s is
    /// enough for a Fastrak.
    #[serde(default = "default_reinit_ms")]
    pub reinit_ms: u64,
    /// Settle time before the status check, with the input flushed on both
    /// sides of it.
    #[serde(default = "default_settle_ms")]
    pub settle_ms: u64,
    /// How long to wait for the answer to the status request `S`.
    #[serde(default = "default_status_ms")]
    pub status_ms: u64,
    /// After each output-list, hemisphere and units command.
    #[serde(default = "default_command_ms")]
    pub command_ms: u64,
    /// After each filter command.
    #[serde(default = "default_filter_ms")]
    pub filter_ms: u64,
    /// After the extra commands, before the input is flushed.
    #[serde(default = "default_extra_ms")]
    pub extra_ms: u64,
}

impl Default for ResetTiming {
    fn default() -> Self {
        Self {
            byte_delay_ms: default_byte_delay_ms(),
            reinit_ms: default_reinit_ms(),
            settle_ms: default_settle_ms(),
            status_ms: default_status_ms(),
            command_ms: default_command_ms(),
            filter_ms: default_filter_ms(),
            extra_ms: default_extra_ms(),
        }
    }
}

fn default_baud() -> u32 {
    38400
}
fn default_stations() -> Vec<u8> {
    (1..=FASTRAK_MAX_STATIONS).collect()
}
fn default_device_latency_us() -> u64 {
    4000
}
fn default_watchdog_ms() -> u64 {
    2000
}
fn default_backoff_ms() -> u64 {
    250
}
fn default_max_backoff_ms() -> u64 {
    8000
}
fn default_byte_delay_ms() -> u64 {
    2000
}
fn default_reinit_ms() -> u64 {
    10_000
}
fn default_settle_ms() -> u64 {
    2000
}
fn default_status_ms() -> u64 {
    1000
}
fn default_command_ms() -> u64 {
    50
}
fn default_filter_ms() -> u64 {
    1000
}
fn default_extra_ms() -> u64 {
    2000
}

/// Longest wait of any kind the options accept, ms (ten minutes).
const MAX_WAIT_MS: u64 = 600_000;

impl FastrakOptions {
    /// Options for `port` with every other setting at its default.
    pub fn new(port: impl Into<PathBuf>) -> Self {
        Self {
            port: port.into(),
            baud: default_baud(),
            stations: default_stations(),
            hemisphere: Hemisphere::default(),
            units: Units::default(),
            position_filter: None,
            attitude_filter: None,
            extra_commands: Vec::new(),
            device_latency_us: default_device_latency_us(),
            watchdog_ms: default_watchdog_ms(),
            reconnect_backoff_ms: default_backoff_ms(),
            max_reconnect_backoff_ms: default_max_backoff_ms(),
            timing: ResetTiming::default(),
        }
    }

    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.port.as_os_str().is_empty() {
            out.push("fastrak port is empty; give the serial device, e.g. \"/dev/ttyUSB0\"".into());
        }
        if !FASTRAK_BAUDS.contains(&self.baud) {
            out.push(format!(
                "fastrak baud = {} is not one of 9600, 19200, 38400, 57600, 115200",
                self.baud
            ));
        }
        if self.stations.is_empty() {
            out.push("fastrak stations is empty; list at least one of 1, 2, 3, 4".into());
        }
        for (i, s) in self.stations.iter().enumerate() {
            if !(1..=FASTRAK_MAX_STATIONS).contains(s) {
                out.push(format!(
                    "fastrak stations: {s} is not a station; a Fastrak has stations 1 to 4"
                ));
            } else if self.stations[..i].contains(s) {
                out.push(format!("fastrak stations: station {s} is listed twice"));
            }
        }
        for (name, filter) in [
            ("position_filter", &self.position_filter),
            ("attitude_filter", &self.attitude_filter),
        ] {
            if let Some(f) = filter {
                out.extend(f.problems(name));
            }
        }
        for cmd in &self.extra_commands {
            if let Some(p) = extra_command_problem(cmd) {
                out.push(format!("fastrak extra_commands: {cmd:?} {p}"));
            }
        }
        if self.device_latency_us > 1_000_000 {
            out.push(format!(
                "fastrak device_latency_us = {} is more than a second; the Fastrak's is about 4000",
                self.device_latency_us
            ));
        }
        if !(100..=60_000).contains(&self.watchdog_ms) {
            out.push(format!(
                "fastrak watchdog_ms = {} is out of range: 100 to 60000",
                self.watchdog_ms
            ));
        }
        if self.reconnect_backoff_ms > self.max_reconnect_backoff_ms {
            out.push(format!(
                "fastrak reconnect_backoff_ms = {} is more than max_reconnect_backoff_ms = {}",
                self.reconnect_backoff_ms, self.max_reconnect_backoff_ms
            ));
        }
        if self.max_reconnect_backoff_ms > MAX_WAIT_MS {
            out.push(format!(
                "fastrak max_reconnect_backoff_ms = {} is more than ten minutes",
                self.max_reconnect_backoff_ms
            ));
        }
        let t = &self.timing;
        for (name, v) in [
            ("byte_delay_ms", t.byte_delay_ms),
            ("reinit_ms", t.reinit_ms),
            ("settle_ms", t.settle_ms),
            ("status_ms", t.status_ms),
            ("command_ms", t.command_ms),
            ("filter_ms", t.filter_ms),
            ("extra_ms", t.extra_ms),
        ] {
            if v > MAX_WAIT_MS {
                out.push(format!(
                    "fastrak timing.{name} = {v} is more than ten minutes"
                ));
            }
        }
        if t.status_ms == 0 {
            out.push("fastrak timing.status_ms = 0 leaves no time for the status answer".into());
        }
        out
    }
}

impl Filter {
    fn problems(&self, name: &str) -> Vec<String> {
        let mut out = Vec::new();
        for (field, v) in [
            ("f", self.f),
            ("flow", self.flow),
            ("fhigh", self.fhigh),
            ("factor", self.factor),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                out.push(format!(
                    "fastrak {name}.{field} = {v} is out of range: 0 to 1"
                ));
            }
        }
        if self.flow > self.fhigh {
            out.push(format!(
                "fastrak {name}: flow = {} is more than fhigh = {}; flow is the heavier filtering",
                self.flow, self.fhigh
            ));
        }
        out
    }
}

/// What is wrong with one extra command, if anything.
fn extra_command_problem(cmd: &str) -> Option<&'static str> {
    if let Some(secs) = cmd.strip_prefix('*') {
        return match secs.trim().parse::<f64>() {
            Ok(s) if s.is_finite() && (0.0..=600.0).contains(&s) => None,
            _ => Some("is a sleep but not a number of seconds from 0 to 600"),
        };
    }
    if cmd.is_empty() {
        return Some("is empty");
    }
    if !cmd.is_ascii() {
        return Some("is not ASCII");
    }
    if cmd.contains(['\r', '\n']) {
        return Some("contains a line break; the driver ends each command with CR itself");
    }
    match cmd.as_bytes()[0] {
        b'O' => {
            Some("changes the output list, which the driver sets (position, quaternion, space)")
        }
        b'F' | b'f' => Some("changes the output format; the driver switches to binary itself"),
        b'C' | b'c' => Some("changes the output mode; the driver starts continuous mode itself"),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<FastrakOptions, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn defaults_are_the_papers_and_vrpns() {
        let o = parse("port = \"/dev/ttyUSB0\"\n").unwrap();
        assert_eq!(o, FastrakOptions::new("/dev/ttyUSB0"));
        assert_eq!(o.baud, 38400);
        assert_eq!(o.stations, [1, 2, 3, 4]);
        assert_eq!(o.hemisphere, Hemisphere::XPlus);
        assert_eq!(o.units, Units::Inches);
        assert_eq!(o.timing.byte_delay_ms, 2000);
        assert_eq!(o.watchdog_ms, 2000);
        assert!(o.problems().is_empty(), "{:?}", o.problems());
    }

    #[test]
    fn every_option_parses() {
        let o = parse(
            r#"
port = "/dev/ttyS0"
baud = 115200
stations = [2, 1]
hemisphere = "Z-"
units = "cm"
position_filter = { f = 0.2, flow = 0.2, fhigh = 0.8, factor = 0.8 }
attitude_filter = { f = 0.1, flow = 0.1, fhigh = 0.9, factor = 0.5 }
extra_commands = ["e1,0", "*1.5"]
device_latency_us = 0
watchdog_ms = 500
reconnect_backoff_ms = 10
max_reconnect_backoff_ms = 100
[timing]
byte_delay_ms = 1
reinit_ms = 2
settle_ms = 3
status_ms = 4
command_ms = 5
filter_ms = 6
extra_ms = 7
"#,
        )
        .unwrap();
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        assert_eq!(o.hemisphere.vector(), [0, 0, -1]);
        assert_eq!(o.units.metres_per_unit(), 0.01);
        assert_eq!(o.timing.extra_ms, 7);
        assert_eq!(o.attitude_filter.unwrap().factor, 0.5);
    }

    #[test]
    fn unknown_and_misspelt_values_are_parse_errors() {
        for (text, needle) in [
            ("port = \"p\"\nhemisphere = \"X\"\n", "X+"),
            ("port = \"p\"\nunits = \"mm\"\n", "inches"),
            ("port = \"p\"\nbaudrate = 9600\n", "baudrate"),
            ("port = \"p\"\n[timing]\nbyte_ms = 1\n", "byte_ms"),
            ("port = \"p\"\nposition_filter = { f = 0.2 }\n", "flow"),
            ("baud = 9600\n", "port"),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }

    #[test]
    fn problems_name_the_option() {
        let base = FastrakOptions::new("/dev/ttyUSB0");
        let cases: Vec<(FastrakOptions, &str)> = vec![
            (
                FastrakOptions {
                    baud: 1234,
                    ..base.clone()
                },
                "baud = 1234",
            ),
            (
                FastrakOptions {
                    stations: vec![],
                    ..base.clone()
                },
                "stations is empty",
            ),
            (
                FastrakOptions {
                    stations: vec![5],
                    ..base.clone()
                },
                "5 is not a station",
            ),
            (
                FastrakOptions {
                    stations: vec![1, 1],
                    ..base.clone()
                },
                "listed twice",
            ),
            (
                FastrakOptions {
                    position_filter: Some(Filter {
                        f: 2.0,
                        flow: 0.2,
                        fhigh: 0.8,
                        factor: 0.8,
                    }),
                    ..base.clone()
                },
                "position_filter.f = 2",
            ),
            (
                FastrakOptions {
                    attitude_filter: Some(Filter {
                        f: 0.2,
                        flow: 0.9,
                        fhigh: 0.8,
                        factor: 0.8,
                    }),
                    ..base.clone()
                },
                "flow = 0.9 is more than fhigh",
            ),
            (
                FastrakOptions {
                    extra_commands: vec!["O1,2,4,1".into()],
                    ..base.clone()
                },
                "output list",
            ),
            (
                FastrakOptions {
                    extra_commands: vec!["*x".into()],
                    ..base.clone()
                },
                "sleep",
            ),
            (
                FastrakOptions {
                    extra_commands: vec!["a\rb".into()],
                    ..base.clone()
                },
                "line break",
            ),
            (
                FastrakOptions {
                    watchdog_ms: 10,
                    ..base.clone()
                },
                "watchdog_ms = 10",
            ),
            (
                FastrakOptions {
                    reconnect_backoff_ms: 9000,
                    ..base.clone()
                },
                "reconnect_backoff_ms = 9000",
            ),
            (
                FastrakOptions {
                    port: PathBuf::new(),
                    ..base.clone()
                },
                "port is empty",
            ),
            (
                FastrakOptions {
                    timing: ResetTiming {
                        status_ms: 0,
                        ..ResetTiming::default()
                    },
                    ..base.clone()
                },
                "status_ms = 0",
            ),
        ];
        for (o, needle) in cases {
            let p = o.problems();
            assert!(
                p.iter().any(|m| m.contains(needle)),
                "{needle:?} not in {p:?}"
            );
        }
    }
}
