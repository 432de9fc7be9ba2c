//! The Polhemus Fastrak driver of trackbus.
//!
//! - [`protocol`]: command builders, the status answer, the 32-byte binary
//!   record parser with resynchronisation and first-byte timestamps;
//! - [`device`]: the serial port (8N1, no flow control) and the reset
//!   sequence;
//! - [`driver`]: the loop that streams, publishes, watches for stalls and
//!   reconnects with backoff.
//!
//! The binary `trackbus-fastrak` wires these to the command line and the
//! bus; see docs/fastrak.md for the lab.toml section.

pub mod device;
pub mod driver;
pub mod protocol;

use std::path::PathBuf;

use trackbus_support::lab::Device;
use trackbus_support::lab::fastrak::FastrakOptions;

/// Why the driver's options cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    /// Neither `--port` nor a lab file gave a port.
    #[error(
        "no serial port: give --port, or --config with a [devices.<id>.fastrak] table that sets `port`"
    )]
    NoPort,
    /// The options are inconsistent or out of range.
    #[error("{}", .0.join("; "))]
    Problems(Vec<String>),
}

/// The driver's options: the lab file's `[devices.<id>.fastrak]` table (or
/// the defaults), with `--port` and `--baud` on top, validated.
pub fn resolve_options(
    device: Option<&Device>,
    port: Option<PathBuf>,
    baud: Option<u32>,
) -> Result<FastrakOptions, OptionsError> {
    let from_lab = device
        .and_then(|d| d.config.fastrak.as_ref())
        .map(|o| o.get_ref().clone());
    let mut opts = match (from_lab, port) {
        (Some(mut o), Some(p)) => {
            o.port = p;
            o
        }
        (Some(o), None) => o,
        (None, Some(p)) => FastrakOptions::new(p),
        (None, None) => return Err(OptionsError::NoPort),
    };
    if let Some(b) = baud {
        opts.baud = b;
    }
    let problems = opts.problems();
    if problems.is_empty() {
        Ok(opts)
    } else {
        Err(OptionsError::Problems(problems))
    }
}

/// The default rate announced per sample when neither `--rate` nor
/// `rate_hz` is given: the Fastrak measures 120 times a second, shared
/// between the active stations.
pub fn default_rate_hz(opts: &FastrakOptions) -> f64 {
    120.0 / opts.stations.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_line_overrides_the_lab() {
        let lab = trackbus_support::Lab::parse(
            "[devices.ft]\ndriver = \"fastrak\"\n[devices.ft.fastrak]\nport = \"/dev/ttyS0\"\nbaud = 9600\nstations = [1, 2]\n",
            None,
        )
        .unwrap();
        let d = lab.device("ft");
        let o = resolve_options(d, None, None).unwrap();
        assert_eq!((o.port.to_str(), o.baud), (Some("/dev/ttyS0"), 9600));
        assert_eq!(default_rate_hz(&o), 60.0);
        let o = resolve_options(d, Some("/dev/ttyUSB1".into()), Some(115200)).unwrap();
        assert_eq!((o.port.to_str(), o.baud), (Some("/dev/ttyUSB1"), 115200));
        assert!(matches!(
            resolve_options(None, None, None),
            Err(OptionsError::NoPort)
        ));
        let e = resolve_options(None, Some("/dev/x".into()), Some(1234)).unwrap_err();
        assert!(e.to_string().contains("baud = 1234"), "{e}");
    }
}
