//! The MARG IMU driver of trackbus: gyroscope, accelerometer and
//! magnetometer samples from a serial port or a HID device, published raw
//! (all nine axes, in rad/s, m/s² and µT, with the device's time mapped to
//! the host clock). Orientation filtering belongs to the fusion service.
//!
//! - [`text`]: the documented text line protocol;
//! - [`binary`]: the binary framed protocol with CRC-16;
//! - [`report`]: HID reports decoded with a layout from lab.toml;
//! - [`decode`]: the three behind one interface;
//! - [`condition`]: units, axis remap, magnetometer calibration, and the
//!   plausibility checks that catch unit mix-ups;
//! - [`clock`]: device time → host clock (lower-envelope offset with drift,
//!   wrap and reset handling) and its quality;
//! - [`transport`]: the transport trait, serial and HID backends;
//! - [`driver`]: the loop, reconnect with backoff, the summary line;
//! - [`ellipsoid`]: the hard/soft-iron fit; [`calibrate`]: the command.
//!
//! The binary `trackbus-marg` wires these to the command line and the bus;
//! see docs/marg.md for the lab.toml section and the protocols.

pub mod binary;
pub mod calibrate;
pub mod clock;
pub mod condition;
pub mod decode;
pub mod driver;
pub mod ellipsoid;
pub mod reading;
pub mod report;
pub mod text;
pub mod transport;

use std::path::PathBuf;

use trackbus_support::lab::Device;
use trackbus_support::lab::marg::{Format, MargOptions, Transport};

/// Why the driver's options cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    /// Neither `--port` nor a lab file says where the device is.
    #[error(
        "no device: give --port, or --config with a [devices.<id>.marg] table that sets `port` (serial) or a [hid] table"
    )]
    NoDevice,
    /// `--port` given for a HID device.
    #[error(
        "--port is for serial devices, but the lab file sets transport = \"hid\" for this device"
    )]
    PortForHid,
    /// The options are inconsistent or out of range.
    #[error("{}", .0.join("; "))]
    Problems(Vec<String>),
}

/// Command-line overrides of the lab's `[devices.<id>.marg]` table.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--port`.
    pub port: Option<PathBuf>,
    /// `--baud`.
    pub baud: Option<u32>,
    /// `--format`.
    pub format: Option<Format>,
}

/// The driver's options: the lab file's `[devices.<id>.marg]` table (or the
/// defaults), with the command line on top, validated.
pub fn resolve_options(
    device: Option<&Device>,
    ov: &Overrides,
) -> Result<MargOptions, OptionsError> {
    let from_lab = device
        .and_then(|d| d.config.marg.as_ref())
        .map(|o| o.get_ref().clone());
    let mut opts = match (from_lab, &ov.port) {
        (Some(o), Some(_)) if o.transport == Transport::Hid => {
            return Err(OptionsError::PortForHid);
        }
        (Some(mut o), Some(p)) => {
            o.port = Some(p.clone());
            o
        }
        (Some(o), None) => o,
        (None, Some(p)) => MargOptions::serial(p.clone()),
        (None, None) => return Err(OptionsError::NoDevice),
    };
    if let Some(b) = ov.baud {
        opts.baud = b;
    }
    if let Some(f) = ov.format {
        opts.format = f;
    }
    let problems = opts.problems();
    if problems.is_empty() {
        Ok(opts)
    } else {
        Err(OptionsError::Problems(problems))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_overrides_the_lab() {
        let lab = trackbus_support::Lab::parse(
            "[devices.imu]\ndriver = \"marg\"\n[devices.imu.marg]\nport = \"/dev/ttyS0\"\nbaud = 9600\n",
            None,
        )
        .unwrap();
        let d = lab.device("imu");
        let o = resolve_options(d, &Overrides::default()).unwrap();
        assert_eq!(
            (o.port.as_deref(), o.baud),
            (Some("/dev/ttyS0".as_ref()), 9600)
        );
        let o = resolve_options(
            d,
            &Overrides {
                port: Some("/dev/ttyACM1".into()),
                baud: Some(921_600),
                format: Some(Format::Binary),
            },
        )
        .unwrap();
        assert_eq!(o.port.as_deref(), Some("/dev/ttyACM1".as_ref()));
        assert_eq!((o.baud, o.format), (921_600, Format::Binary));
        assert!(matches!(
            resolve_options(None, &Overrides::default()),
            Err(OptionsError::NoDevice)
        ));
        let e = resolve_options(
            None,
            &Overrides {
                port: Some("/dev/x".into()),
                baud: Some(1),
                format: None,
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("baud = 1"), "{e}");
    }

    #[test]
    fn a_port_for_a_hid_device_is_refused() {
        let lab = trackbus_support::Lab::parse(
            "[devices.imu]\ndriver = \"marg\"\n[devices.imu.marg]\ntransport = \"hid\"\n[devices.imu.marg.hid]\nvid = 1\npid = 2\ngyro = { offset = 0, type = \"i16\" }\n",
            None,
        )
        .unwrap();
        let ov = Overrides {
            port: Some("/dev/ttyS0".into()),
            ..Overrides::default()
        };
        assert!(matches!(
            resolve_options(lab.device("imu"), &ov),
            Err(OptionsError::PortForHid)
        ));
    }
}
