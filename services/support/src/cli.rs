//! The command-line options every trackbus process shares.

use std::path::PathBuf;

use trackbus_schema::{BUS_ENV, BusName, DEFAULT_BUS, Name, NameError};

use crate::lab::{Device, Lab, LabError};
use crate::logging::LogFormat;

/// `--bus`: which bus to join.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BusArgs {
    /// Bus to join; every process of one lab uses the same bus, two buses
    /// never see each other [default: the lab file's `bus`, else "trackbus"]
    #[arg(long, env = BUS_ENV, value_name = "NAME")]
    pub bus: Option<String>,
}

impl BusArgs {
    /// The bus: `--bus`, else `TRACKBUS_BUS`, else the lab's `[lab] bus`,
    /// else `trackbus`.
    pub fn resolve(&self, lab: Option<&Lab>) -> Result<BusName, NameError> {
        let name = self
            .bus
            .as_deref()
            .or_else(|| lab.and_then(|l| l.lab.bus.as_deref()))
            .unwrap_or(DEFAULT_BUS);
        BusName::new(name)
    }
}

/// The options of every driver binary.
#[derive(Debug, Clone, clap::Args)]
pub struct DriverArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// Logical device id the samples are published under (the key of
    /// `[devices.<id>]` in lab.toml); it stays the same when the driver is
    /// restarted or swapped for another
    #[arg(long, value_name = "ID")]
    pub device_id: String,
    /// Sample rate in Hz, overriding the lab file's `rate_hz`
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Lab file to read the device's options from (`[devices.<id>]`)
    #[arg(long, value_name = "LAB.TOML")]
    pub config: Option<PathBuf>,
    /// Log line format on stderr
    #[arg(long, value_enum, env = crate::logging::LOG_FORMAT_ENV, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// Why a driver cannot start from its options.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// `--device-id` is not a valid id.
    #[error("--device-id {id:?} is not a valid device id")]
    DeviceId {
        /// The id given.
        id: String,
        /// Why.
        #[source]
        source: NameError,
    },
    /// `--bus` is not a valid bus name.
    #[error("invalid bus name")]
    Bus(#[source] NameError),
    /// The lab file cannot be used.
    #[error("cannot use the lab file")]
    Lab(#[source] LabError),
    /// The lab file has no such device.
    #[error("device {id:?} is not in {path} (devices there: {known})")]
    NotInLab {
        /// The id.
        id: String,
        /// The lab file.
        path: PathBuf,
        /// The ids it has.
        known: String,
    },
    /// The lab configures the device for another driver.
    #[error("device {id:?} is configured for driver {configured:?} in the lab file, not {this:?}")]
    WrongDriver {
        /// The id.
        id: String,
        /// What the lab says.
        configured: &'static str,
        /// This binary.
        this: &'static str,
    },
    /// `--rate` or `rate_hz` is out of the driver's range.
    #[error("rate {rate} Hz is out of range: this driver runs at {min} to {max} Hz")]
    Rate {
        /// The rate asked for.
        rate: f64,
        /// Lowest rate.
        min: f64,
        /// Highest rate.
        max: f64,
    },
}

/// What a driver knows after reading its options.
#[derive(Debug, Clone)]
pub struct DriverSetup {
    /// The bus.
    pub bus: BusName,
    /// The device id.
    pub device_id: Name,
    /// The rate: `--rate`, else the lab's `rate_hz`.
    pub rate_hz: Option<f64>,
    /// The lab file, when `--config` was given.
    pub lab: Option<Lab>,
    /// The device's section of the lab, when `--config` was given.
    pub device: Option<Device>,
}

impl DriverArgs {
    /// Validates the options and reads the device's section of the lab file.
    /// `this` is the driver kind of the calling binary.
    pub fn setup(&self, this: crate::lab::DriverKind) -> Result<DriverSetup, SetupError> {
        let device_id = Name::new(&self.device_id).map_err(|source| SetupError::DeviceId {
            id: self.device_id.clone(),
            source,
        })?;
        let lab = match &self.config {
            Some(p) => Some(Lab::load(p).map_err(SetupError::Lab)?),
            None => None,
        };
        let device = match &lab {
            Some(l) => {
                let d = l
                    .device(device_id.as_str())
                    .ok_or_else(|| SetupError::NotInLab {
                        id: self.device_id.clone(),
                        path: l.path.clone().unwrap_or_default(),
                        known: l
                            .devices
                            .iter()
                            .map(|d| d.id.as_str().to_owned())
                            .collect::<Vec<_>>()
                            .join(", "),
                    })?;
                if d.config.kind() != this && d.config.kind() != crate::lab::DriverKind::Exec {
                    return Err(SetupError::WrongDriver {
                        id: self.device_id.clone(),
                        configured: d.config.kind().as_str(),
                        this: this.as_str(),
                    });
                }
                Some(d.clone())
            }
            None => None,
        };
        let bus = self.bus.resolve(lab.as_ref()).map_err(SetupError::Bus)?;
        let rate_hz = self
            .rate
            .or_else(|| device.as_ref().and_then(|d| d.config.rate_hz));
        Ok(DriverSetup {
            bus,
            device_id,
            rate_hz,
            lab,
            device,
        })
    }
}

impl DriverSetup {
    /// The rate, checked against the driver's range, or `default` when none was given.
    pub fn rate_in(&self, min: f64, max: f64, default: f64) -> Result<f64, SetupError> {
        let rate = self.rate_hz.unwrap_or(default);
        if rate.is_finite() && rate >= min && rate <= max {
            Ok(rate)
        } else {
            Err(SetupError::Rate { rate, min, max })
        }
    }
}
