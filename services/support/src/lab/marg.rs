//! `[devices.<id>.marg]`: options of the MARG IMU driver (gyroscope,
//! accelerometer, magnetometer) on a serial port or over HID.
//!
//! Serial, the documented text line protocol:
//!
//! ```toml
//! [devices.imu]
//! driver = "marg"
//! rate_hz = 200                       # nominal rate the device streams at
//! [devices.imu.marg]
//! transport = "serial"                # the default
//! port = "/dev/ttyACM0"
//! baud = 115200
//! format = "text"                     # or "binary" (checksummed frames)
//! [devices.imu.marg.units]            # what the device prints
//! gyro = "deg/s"
//! accel = "g"
//! mag = "uT"
//! [devices.imu.marg.axes]             # sensor axes -> published axes
//! mag = ["y", "x", "-z"]
//! [devices.imu.marg.mag_calibration]  # `trackbus-marg calibrate` prints this
//! offset_ut = [12.5, -3.1, 40.2]
//! matrix = [[1.02, 0.01, 0.0], [0.01, 0.98, 0.0], [0.0, 0.0, 1.0]]
//! ```
//!
//! HID, with the report layout described here so any HID IMU works without
//! code:
//!
//! ```toml
//! [devices.hidimu.marg]
//! transport = "hid"
//! units = { gyro = "deg/s", accel = "g", mag = "G" }
//! [devices.hidimu.marg.hid]
//! vid = 0x1209
//! pid = 0x4d41
//! report_id = 1
//! time = { offset = 1, type = "u32" }
//! gyro = { offset = 5, type = "i16", scale = 0.07 }
//! accel = { offset = 11, type = "i16", scale = 0.000732 }
//! mag = { offset = 17, type = "i16", scale = 0.00014 }
//! temperature = { offset = 23, type = "i16", scale = 0.0625, add = 25.0 }
//! ```

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Standard gravity, m/s² per g.
pub const STANDARD_GRAVITY: f64 = 9.80665;

/// Options of `driver = "marg"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MargOptions {
    /// How the device is connected.
    #[serde(default)]
    pub transport: Transport,
    /// Serial port (`transport = "serial"`), e.g. `/dev/ttyACM0`; a
    /// `/dev/serial/by-id/...` link survives re-plugging.
    #[serde(default)]
    pub port: Option<PathBuf>,
    /// Serial baud rate, 8N1, no flow control. It also gives the time a
    /// record spent on the wire (subtracted from `t_sample`); USB CDC
    /// devices ignore the rate, so give them 12000000 (USB full speed).
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// What the device sends on the serial port.
    #[serde(default)]
    pub format: Format,
    /// Text format: the first field of every sample line (`MARG,...`);
    /// lines with another first field are ignored (boot messages, debug
    /// prints). Empty: every line is a sample line, without a tag.
    #[serde(default = "default_line_tag")]
    pub line_tag: String,
    /// Text format: refuse lines without the `*HH` checksum.
    #[serde(default)]
    pub require_checksum: bool,
    /// HID device and report layout (`transport = "hid"`).
    #[serde(default)]
    pub hid: Option<HidOptions>,
    /// Sensor index the samples are published under.
    #[serde(default)]
    pub sensor: u16,
    /// Units the device sends; samples are published in rad/s, m/s², µT.
    #[serde(default)]
    pub units: Units,
    /// Axis remapping from the device's axes to the published sensor frame.
    #[serde(default)]
    pub axes: Axes,
    /// Magnetometer hard/soft-iron calibration, applied after units and
    /// axes: `mag = matrix · (raw − offset_ut)`.
    #[serde(default)]
    pub mag_calibration: Option<MagCalibration>,
    /// The device's timestamps.
    #[serde(default)]
    pub clock: ClockOptions,
    /// Plausibility limits that catch unit mix-ups and corrupt values.
    #[serde(default)]
    pub limits: Limits,
    /// Without a sample for this long, ms, the driver closes the device and
    /// opens it again.
    #[serde(default = "default_watchdog_ms")]
    pub watchdog_ms: u64,
    /// First wait before reopening a lost device, ms; doubles on each
    /// further failure in a row.
    #[serde(default = "default_backoff_ms")]
    pub reconnect_backoff_ms: u64,
    /// Longest wait between reopen attempts, ms: how soon a re-plugged
    /// device is picked up at worst.
    #[serde(default = "default_max_backoff_ms")]
    pub max_reconnect_backoff_ms: u64,
}

/// How the device is connected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// A serial port (UART adapter or USB CDC).
    #[default]
    Serial,
    /// A USB HID device, read through hidapi (hidraw).
    Hid,
}

impl Transport {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Serial => "serial",
            Self::Hid => "hid",
        }
    }
}

/// The serial stream's format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Text lines `MARG,t,gx,gy,gz,ax,ay,az,mx,my,mz[,temp][*HH]`.
    #[default]
    Text,
    /// Binary frames with sync bytes, length and CRC-16.
    Binary,
}

impl Format {
    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Text => "text",
            Self::Binary => "binary",
        }
    }
}

/// Angular-rate unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum GyroUnit {
    /// Radians per second.
    #[default]
    #[serde(rename = "rad/s")]
    RadPerS,
    /// Degrees per second.
    #[serde(rename = "deg/s", alias = "dps")]
    DegPerS,
    /// Millidegrees per second (ST datasheets' mdps).
    #[serde(rename = "mdeg/s", alias = "mdps")]
    MilliDegPerS,
}

impl GyroUnit {
    /// rad/s per unit.
    pub fn rad_s_per_unit(self) -> f64 {
        match self {
            Self::RadPerS => 1.0,
            Self::DegPerS => std::f64::consts::PI / 180.0,
            Self::MilliDegPerS => std::f64::consts::PI / 180_000.0,
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::RadPerS => "rad/s",
            Self::DegPerS => "deg/s",
            Self::MilliDegPerS => "mdeg/s",
        }
    }

    /// Every unit.
    pub const ALL: [GyroUnit; 3] = [Self::RadPerS, Self::DegPerS, Self::MilliDegPerS];
}

/// Acceleration unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AccelUnit {
    /// Metres per second squared.
    #[default]
    #[serde(rename = "m/s2", alias = "m/s^2")]
    MPerS2,
    /// Standard gravity (9.80665 m/s²).
    #[serde(rename = "g")]
    G,
    /// Thousandths of standard gravity.
    #[serde(rename = "mg")]
    MilliG,
}

impl AccelUnit {
    /// m/s² per unit.
    pub fn m_s2_per_unit(self) -> f64 {
        match self {
            Self::MPerS2 => 1.0,
            Self::G => STANDARD_GRAVITY,
            Self::MilliG => STANDARD_GRAVITY / 1000.0,
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::MPerS2 => "m/s2",
            Self::G => "g",
            Self::MilliG => "mg",
        }
    }

    /// Every unit.
    pub const ALL: [AccelUnit; 3] = [Self::MPerS2, Self::G, Self::MilliG];
}

/// Magnetic flux density unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum MagUnit {
    /// Microtesla.
    #[default]
    #[serde(rename = "uT", alias = "µT")]
    MicroTesla,
    /// Nanotesla.
    #[serde(rename = "nT")]
    NanoTesla,
    /// Gauss (100 µT).
    #[serde(rename = "G", alias = "gauss")]
    Gauss,
    /// Milligauss (0.1 µT).
    #[serde(rename = "mG", alias = "mgauss")]
    MilliGauss,
}

impl MagUnit {
    /// µT per unit.
    pub fn ut_per_unit(self) -> f64 {
        match self {
            Self::MicroTesla => 1.0,
            Self::NanoTesla => 0.001,
            Self::Gauss => 100.0,
            Self::MilliGauss => 0.1,
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::MicroTesla => "uT",
            Self::NanoTesla => "nT",
            Self::Gauss => "G",
            Self::MilliGauss => "mG",
        }
    }

    /// Every unit.
    pub const ALL: [MagUnit; 4] = [
        Self::MicroTesla,
        Self::NanoTesla,
        Self::Gauss,
        Self::MilliGauss,
    ];
}

/// `[devices.<id>.marg.units]`: what the device sends. Temperatures are
/// always °C.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Units {
    /// Angular rate: `rad/s` (default), `deg/s`, `mdeg/s`.
    #[serde(default)]
    pub gyro: GyroUnit,
    /// Acceleration: `m/s2` (default), `g`, `mg`.
    #[serde(default)]
    pub accel: AccelUnit,
    /// Magnetic field: `uT` (default), `nT`, `G`, `mG`.
    #[serde(default)]
    pub mag: MagUnit,
}

/// One published axis: which device axis it is, and its sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SignedAxis {
    /// Device +x.
    #[serde(rename = "x", alias = "+x")]
    X,
    /// Device −x.
    #[serde(rename = "-x")]
    NegX,
    /// Device +y.
    #[serde(rename = "y", alias = "+y")]
    Y,
    /// Device −y.
    #[serde(rename = "-y")]
    NegY,
    /// Device +z.
    #[serde(rename = "z", alias = "+z")]
    Z,
    /// Device −z.
    #[serde(rename = "-z")]
    NegZ,
}

impl SignedAxis {
    /// Device axis index (0 = x) and sign.
    pub fn index_sign(self) -> (usize, f64) {
        match self {
            Self::X => (0, 1.0),
            Self::NegX => (0, -1.0),
            Self::Y => (1, 1.0),
            Self::NegY => (1, -1.0),
            Self::Z => (2, 1.0),
            Self::NegZ => (2, -1.0),
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::X => "x",
            Self::NegX => "-x",
            Self::Y => "y",
            Self::NegY => "-y",
            Self::Z => "z",
            Self::NegZ => "-z",
        }
    }
}

/// Where each published axis comes from: `["-y", "x", "z"]` publishes
/// device −y as x, device x as y, device z as z.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct AxisMap(pub [SignedAxis; 3]);

impl Default for AxisMap {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl AxisMap {
    /// Every axis as the device has it.
    pub const IDENTITY: AxisMap = AxisMap([SignedAxis::X, SignedAxis::Y, SignedAxis::Z]);

    /// The remapped vector.
    #[inline]
    pub fn apply(&self, v: [f64; 3]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (o, a) in out.iter_mut().zip(self.0) {
            let (i, s) = a.index_sign();
            *o = s * v[i];
        }
        out
    }

    /// True when every device axis is used exactly once.
    pub fn is_permutation(&self) -> bool {
        let mut seen = [false; 3];
        for a in self.0 {
            seen[a.index_sign().0] = true;
        }
        seen.iter().all(|s| *s)
    }

    /// +1 for a rotation, −1 for a mapping that mirrors (turns a
    /// right-handed frame into a left-handed one). Only meaningful for a
    /// permutation.
    pub fn determinant(&self) -> f64 {
        let mut m = [[0.0; 3]; 3];
        for (row, a) in m.iter_mut().zip(self.0) {
            let (i, s) = a.index_sign();
            row[i] = s;
        }
        det3(&m)
    }

    /// As written in lab.toml.
    pub fn describe(&self) -> String {
        format!(
            "[\"{}\", \"{}\", \"{}\"]",
            self.0[0].as_str(),
            self.0[1].as_str(),
            self.0[2].as_str()
        )
    }
}

/// `[devices.<id>.marg.axes]`: axis remapping per sensor, applied after the
/// unit conversion. Sensors whose axes differ from each other (the
/// magnetometer of an LSM9DS1, for one) each get their own map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axes {
    /// Gyroscope.
    #[serde(default)]
    pub gyro: AxisMap,
    /// Accelerometer.
    #[serde(default)]
    pub accel: AxisMap,
    /// Magnetometer.
    #[serde(default)]
    pub mag: AxisMap,
}

/// `[devices.<id>.marg.mag_calibration]`: hard iron (`offset_ut`) and soft
/// iron (`matrix`), in the published frame (after units and axes):
/// `mag = matrix · (raw − offset_ut)`. `trackbus-marg calibrate` fits it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagCalibration {
    /// Hard-iron offset, µT: the centre of the ellipsoid the raw readings
    /// lie on.
    pub offset_ut: [f64; 3],
    /// Soft-iron matrix, row-major: maps the ellipsoid onto a sphere.
    #[serde(default = "identity3")]
    pub matrix: [[f64; 3]; 3],
    /// The local field strength the fit found, µT (informative; also
    /// narrows the plausible field band to ±50 % of it).
    #[serde(default)]
    pub field_ut: Option<f64>,
    /// RMS residual of the fit, µT (informative).
    #[serde(default)]
    pub residual_ut: Option<f64>,
    /// Samples the fit used (informative).
    #[serde(default)]
    pub samples: Option<u64>,
}

fn identity3() -> [[f64; 3]; 3] {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

impl MagCalibration {
    /// The corrected field.
    #[inline]
    pub fn apply(&self, raw: [f64; 3]) -> [f64; 3] {
        let d = [
            raw[0] - self.offset_ut[0],
            raw[1] - self.offset_ut[1],
            raw[2] - self.offset_ut[2],
        ];
        let m = &self.matrix;
        [
            m[0][0] * d[0] + m[0][1] * d[1] + m[0][2] * d[2],
            m[1][0] * d[0] + m[1][1] * d[1] + m[1][2] * d[2],
            m[2][0] * d[0] + m[2][1] * d[1] + m[2][2] * d[2],
        ]
    }
}

/// Unit of the device's timestamps (a counter of ticks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeUnit {
    /// Nanoseconds.
    Ns,
    /// Microseconds (Arduino `micros()`).
    #[default]
    Us,
    /// Milliseconds (Arduino `millis()`).
    Ms,
}

impl TimeUnit {
    /// Nanoseconds per tick.
    pub fn nanos_per_tick(self) -> u64 {
        match self {
            Self::Ns => 1,
            Self::Us => 1_000,
            Self::Ms => 1_000_000,
        }
    }

    /// Name as written in lab.toml.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ns => "ns",
            Self::Us => "us",
            Self::Ms => "ms",
        }
    }
}

/// `[devices.<id>.marg.clock]`: the device's timestamps and how they are
/// mapped to the host clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClockOptions {
    /// Unit of the text protocol's timestamp field and of a HID `time`
    /// field (after its `scale`). Binary frames are always µs.
    #[serde(default)]
    pub unit: TimeUnit,
    /// Width of the device's counter in bits, when it wraps (32 for
    /// Arduino `micros()`). Absent: text timestamps are taken as 64-bit; a
    /// wrap of a 16-, 24- or 32-bit counter is still recognised from the
    /// host's clock. Binary frames are 32-bit; a HID `time` field's width
    /// is its type's.
    #[serde(default)]
    pub bits: Option<u8>,
    /// Delay from the physical measurement to the device's timestamp (or,
    /// without timestamps, to the record leaving the device), µs;
    /// subtracted from `t_sample`.
    #[serde(default)]
    pub device_latency_us: u64,
    /// Ignore the device's timestamps and stamp samples on arrival.
    #[serde(default)]
    pub ignore_device_time: bool,
    /// Span of arrivals the offset/drift estimate is fitted over, s.
    #[serde(default = "default_clock_window_s")]
    pub window_s: u32,
}

impl Default for ClockOptions {
    fn default() -> Self {
        Self {
            unit: TimeUnit::default(),
            bits: None,
            device_latency_us: 0,
            ignore_device_time: false,
            window_s: default_clock_window_s(),
        }
    }
}

fn default_clock_window_s() -> u32 {
    30
}

/// `[devices.<id>.marg.limits]`: what the driver believes a sample can
/// be. Values beyond a sensor's range mark that sensor's part of the
/// sample invalid; a median norm outside its band (unit mix-up: g for m/s²,
/// mG for µT) does the same until it is back inside. See docs/marg.md.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Largest plausible angular rate on any axis, rad/s (default 35,
    /// about 2000 °/s, the widest common gyro range).
    #[serde(default = "default_gyro_limit")]
    pub gyro_rad_s: f64,
    /// Largest plausible acceleration on any axis, m/s² (default 160,
    /// about 16 g).
    #[serde(default = "default_accel_limit")]
    pub accel_m_s2: f64,
    /// Largest plausible field on any axis, µT (default 1600, 16 gauss).
    #[serde(default = "default_mag_limit")]
    pub mag_ut: f64,
    /// Band the median accelerometer norm must lie in, m/s² (default 0.5 g
    /// to 2 g): at rest or in hand-held motion it stays near 9.81.
    #[serde(default = "default_gravity_band")]
    pub gravity_m_s2: [f64; 2],
    /// Band the median magnetometer norm must lie in, µT (default 10 to
    /// 200; Earth's field is 25 to 65 µT).
    #[serde(default = "default_field_band")]
    pub field_ut: [f64; 2],
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            gyro_rad_s: default_gyro_limit(),
            accel_m_s2: default_accel_limit(),
            mag_ut: default_mag_limit(),
            gravity_m_s2: default_gravity_band(),
            field_ut: default_field_band(),
        }
    }
}

fn default_gyro_limit() -> f64 {
    35.0
}
fn default_accel_limit() -> f64 {
    160.0
}
fn default_mag_limit() -> f64 {
    1600.0
}
fn default_gravity_band() -> [f64; 2] {
    [0.5 * STANDARD_GRAVITY, 2.0 * STANDARD_GRAVITY]
}
fn default_field_band() -> [f64; 2] {
    [10.0, 200.0]
}

/// Byte order of a HID field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Endian {
    /// Least significant byte first (most devices).
    #[default]
    Little,
    /// Most significant byte first.
    Big,
}

/// Number type of a HID field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NumType {
    /// Signed 8-bit.
    I8,
    /// Unsigned 8-bit.
    U8,
    /// Signed 16-bit.
    I16,
    /// Unsigned 16-bit.
    U16,
    /// Signed 24-bit (packed sensor registers).
    I24,
    /// Unsigned 24-bit.
    U24,
    /// Signed 32-bit.
    I32,
    /// Unsigned 32-bit.
    U32,
    /// Signed 64-bit.
    I64,
    /// Unsigned 64-bit.
    U64,
    /// IEEE 754 single precision.
    F32,
    /// IEEE 754 double precision.
    F64,
}

impl NumType {
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I24 | Self::U24 => 3,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }

    /// True for the integer types.
    pub fn is_integer(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }

    /// True for the unsigned integer types.
    pub fn is_unsigned(self) -> bool {
        matches!(
            self,
            Self::U8 | Self::U16 | Self::U24 | Self::U32 | Self::U64
        )
    }
}

/// One scalar field of a HID report: `value = raw × scale + add`, in the
/// unit `[units]` names (°C for the temperature, `clock.unit` ticks for
/// the time).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HidField {
    /// Byte offset from the first byte of the report as read (with
    /// numbered reports that byte is the report id, so data starts at 1).
    pub offset: usize,
    /// Number type.
    #[serde(rename = "type")]
    pub ty: NumType,
    /// Byte order (default: the layout's `endian`).
    #[serde(default)]
    pub endian: Option<Endian>,
    /// Factor from the raw number to the unit.
    #[serde(default = "one")]
    pub scale: f64,
    /// Added after scaling.
    #[serde(default)]
    pub add: f64,
}

/// A three-axis field of a HID report: x, y, z at `offset`, `offset +
/// size`, `offset + 2·size`, or each where `offsets` says.
/// `value = raw × scale`, in the unit `[units]` names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HidVector {
    /// Byte offset of x; y and z follow it.
    #[serde(default)]
    pub offset: Option<usize>,
    /// Byte offsets of x, y, z, when they are not consecutive.
    #[serde(default)]
    pub offsets: Option<[usize; 3]>,
    /// Number type of each axis.
    #[serde(rename = "type")]
    pub ty: NumType,
    /// Byte order (default: the layout's `endian`).
    #[serde(default)]
    pub endian: Option<Endian>,
    /// Factor from the raw number to the unit.
    #[serde(default = "one")]
    pub scale: f64,
}

impl HidVector {
    /// Byte offsets of x, y, z, if the field says where they are.
    pub fn axis_offsets(&self) -> Option<[usize; 3]> {
        match (self.offset, self.offsets) {
            (Some(o), None) => {
                let s = self.ty.size();
                Some([o, o + s, o + 2 * s])
            }
            (None, Some(o)) => Some(o),
            _ => None,
        }
    }
}

fn one() -> f64 {
    1.0
}

/// `[devices.<id>.marg.hid]`: which HID device, and its input report's
/// layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HidOptions {
    /// USB vendor id (`0x1209`).
    #[serde(default)]
    pub vid: Option<u16>,
    /// USB product id.
    #[serde(default)]
    pub pid: Option<u16>,
    /// Serial number, to pick one of several identical devices.
    #[serde(default)]
    pub serial: Option<String>,
    /// Device path instead of ids, e.g. `/dev/hidraw3` (does not survive
    /// re-plugging as reliably as ids).
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Only reports whose first byte is this id are decoded; others are
    /// counted and ignored. Absent: every report is decoded.
    #[serde(default)]
    pub report_id: Option<u8>,
    /// Default byte order of the fields.
    #[serde(default)]
    pub endian: Endian,
    /// Device timestamp (an integer counter).
    #[serde(default)]
    pub time: Option<HidField>,
    /// Angular rate.
    #[serde(default)]
    pub gyro: Option<HidVector>,
    /// Acceleration.
    #[serde(default)]
    pub accel: Option<HidVector>,
    /// Magnetic field.
    #[serde(default)]
    pub mag: Option<HidVector>,
    /// Temperature, °C.
    #[serde(default)]
    pub temperature: Option<HidField>,
}

/// Largest HID report the driver reads, bytes.
pub const MAX_HID_REPORT: usize = 1024;

impl HidOptions {
    /// Shortest report that holds every configured field, bytes.
    pub fn min_report_len(&self) -> usize {
        let mut end = 0;
        for f in [&self.time, &self.temperature].into_iter().flatten() {
            end = end.max(f.offset + f.ty.size());
        }
        for v in [&self.gyro, &self.accel, &self.mag].into_iter().flatten() {
            if let Some(o) = v.axis_offsets() {
                end = end.max(o.iter().max().copied().unwrap_or(0) + v.ty.size());
            }
        }
        end
    }

    /// Which device: `vid:pid`, with the serial number, or the path.
    pub fn describe(&self) -> String {
        match (&self.path, self.vid, self.pid) {
            (Some(p), _, _) => p.display().to_string(),
            (None, Some(v), Some(p)) => match &self.serial {
                Some(s) => format!("{v:04x}:{p:04x} serial {s:?}"),
                None => format!("{v:04x}:{p:04x}"),
            },
            _ => "(no HID device configured)".into(),
        }
    }

    fn problems(&self, out: &mut Vec<String>) {
        match (&self.path, self.vid, self.pid) {
            (Some(p), None, None) => {
                if p.as_os_str().is_empty() {
                    out.push("marg hid.path is empty".into());
                }
                if self.serial.is_some() {
                    out.push("marg hid.serial only works with vid and pid, not path".into());
                }
            }
            (Some(_), _, _) => {
                out.push("marg hid: give either path or vid and pid, not both".into());
            }
            (None, Some(_), Some(_)) => {}
            (None, _, _) => out.push(
                "marg hid needs vid and pid (e.g. vid = 0x1209, pid = 0x4d41) or path (e.g. \"/dev/hidraw3\")"
                    .into(),
            ),
        }
        if self.gyro.is_none() && self.accel.is_none() && self.mag.is_none() {
            out.push("marg hid: the layout has none of gyro, accel, mag".into());
        }
        let first = if self.report_id.is_some() { 1 } else { 0 };
        if let Some(t) = &self.time {
            if !t.ty.is_integer() {
                out.push("marg hid.time must be an integer type (a counter)".into());
            }
            field_problems("time", t.offset, t.ty, t.scale, first, out);
            if t.scale.is_nan() || t.scale <= 0.0 {
                out.push(format!(
                    "marg hid.time.scale = {} must be positive",
                    t.scale
                ));
            }
            if t.add != 0.0 {
                out.push("marg hid.time.add is not supported; a counter has no offset".into());
            }
        }
        if let Some(t) = &self.temperature {
            field_problems("temperature", t.offset, t.ty, t.scale, first, out);
            if !t.add.is_finite() {
                out.push("marg hid.temperature.add is not a number".into());
            }
        }
        for (name, v) in [
            ("gyro", &self.gyro),
            ("accel", &self.accel),
            ("mag", &self.mag),
        ] {
            let Some(v) = v else { continue };
            match v.axis_offsets() {
                Some(o) => {
                    for (axis, off) in ["x", "y", "z"].iter().zip(o) {
                        field_problems(&format!("{name}.{axis}"), off, v.ty, v.scale, first, out);
                    }
                }
                None => out.push(format!(
                    "marg hid.{name}: give offset (x, y, z consecutive) or offsets = [x, y, z], not both or neither"
                )),
            }
        }
    }
}

fn field_problems(
    name: &str,
    offset: usize,
    ty: NumType,
    scale: f64,
    first: usize,
    out: &mut Vec<String>,
) {
    if offset < first {
        out.push(format!(
            "marg hid.{name} starts at byte {offset}, which is the report id; data starts at byte 1"
        ));
    }
    if offset + ty.size() > MAX_HID_REPORT {
        out.push(format!(
            "marg hid.{name} ends past byte {MAX_HID_REPORT}, the longest report the driver reads"
        ));
    }
    if !(scale.is_finite() && scale != 0.0) {
        out.push(format!(
            "marg hid.{name}: scale = {scale} must be a non-zero number"
        ));
    }
}

fn default_baud() -> u32 {
    115_200
}
fn default_line_tag() -> String {
    "MARG".into()
}
fn default_watchdog_ms() -> u64 {
    1000
}
fn default_backoff_ms() -> u64 {
    100
}
fn default_max_backoff_ms() -> u64 {
    2000
}

/// Longest wait the options accept, ms (ten minutes).
const MAX_WAIT_MS: u64 = 600_000;

impl Default for MargOptions {
    fn default() -> Self {
        Self {
            transport: Transport::default(),
            port: None,
            baud: default_baud(),
            format: Format::default(),
            line_tag: default_line_tag(),
            require_checksum: false,
            hid: None,
            sensor: 0,
            units: Units::default(),
            axes: Axes::default(),
            mag_calibration: None,
            clock: ClockOptions::default(),
            limits: Limits::default(),
            watchdog_ms: default_watchdog_ms(),
            reconnect_backoff_ms: default_backoff_ms(),
            max_reconnect_backoff_ms: default_max_backoff_ms(),
        }
    }
}

impl MargOptions {
    /// Serial options for `port` with every other setting at its default.
    pub fn serial(port: impl Into<PathBuf>) -> Self {
        Self {
            port: Some(port.into()),
            ..Self::default()
        }
    }

    /// Problems a parser cannot see.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        match self.transport {
            Transport::Serial => {
                match &self.port {
                    None => out.push(
                        "marg needs `port` (e.g. port = \"/dev/ttyACM0\"), or transport = \"hid\" with a [hid] table"
                            .into(),
                    ),
                    Some(p) if p.as_os_str().is_empty() => {
                        out.push("marg port is empty; give the serial device, e.g. \"/dev/ttyACM0\"".into())
                    }
                    Some(_) => {}
                }
                if self.hid.is_some() {
                    out.push(
                        "marg has a [hid] table but transport = \"serial\"; set transport = \"hid\" or remove the table"
                            .into(),
                    );
                }
            }
            Transport::Hid => {
                if self.port.is_some() {
                    out.push(
                        "marg port is for transport = \"serial\"; a HID device is chosen in [hid] by vid/pid or path"
                            .into(),
                    );
                }
                match &self.hid {
                    None => out.push(
                        "marg transport = \"hid\" needs a [devices.<id>.marg.hid] table with the device and its report layout"
                            .into(),
                    ),
                    Some(h) => h.problems(&mut out),
                }
            }
        }
        if !(300..=12_000_000).contains(&self.baud) {
            out.push(format!(
                "marg baud = {} is out of range: 300 to 12000000",
                self.baud
            ));
        }
        if !self.line_tag.is_ascii() || self.line_tag.contains([',', '*', '$', '\r', '\n', ' ']) {
            out.push(format!(
                "marg line_tag = {:?} must be plain ASCII without ',', '*', '$' or spaces",
                self.line_tag
            ));
        }
        for (name, map) in [
            ("gyro", &self.axes.gyro),
            ("accel", &self.axes.accel),
            ("mag", &self.axes.mag),
        ] {
            if !map.is_permutation() {
                out.push(format!(
                    "marg axes.{name} = {} uses a device axis twice; each of x, y, z must appear once (with or without -)",
                    map.describe()
                ));
            }
        }
        if let Some(c) = &self.mag_calibration {
            let all = c.offset_ut.iter().chain(c.matrix.iter().flatten());
            if all.clone().any(|v| !v.is_finite()) {
                out.push("marg mag_calibration has a value that is not a number".into());
            } else {
                let det = det3(&c.matrix);
                if det.abs() < 1e-6 {
                    out.push(format!(
                        "marg mag_calibration.matrix is singular (determinant {det:.3e}); run `trackbus-marg calibrate` again"
                    ));
                } else if det < 0.0 {
                    out.push(
                        "marg mag_calibration.matrix mirrors the field (negative determinant); a soft-iron matrix is symmetric positive definite"
                            .into(),
                    );
                }
            }
            if let Some(f) = c.field_ut
                && !(f.is_finite() && f > 0.0)
            {
                out.push(format!(
                    "marg mag_calibration.field_ut = {f} must be positive"
                ));
            }
        }
        if let Some(b) = self.clock.bits
            && !(8..=64).contains(&b)
        {
            out.push(format!("marg clock.bits = {b} is out of range: 8 to 64"));
        }
        if self.clock.device_latency_us > 1_000_000 {
            out.push(format!(
                "marg clock.device_latency_us = {} is more than a second",
                self.clock.device_latency_us
            ));
        }
        if !(2..=3600).contains(&self.clock.window_s) {
            out.push(format!(
                "marg clock.window_s = {} is out of range: 2 to 3600",
                self.clock.window_s
            ));
        }
        let l = &self.limits;
        for (name, v) in [
            ("gyro_rad_s", l.gyro_rad_s),
            ("accel_m_s2", l.accel_m_s2),
            ("mag_ut", l.mag_ut),
        ] {
            if !(v.is_finite() && v > 0.0) {
                out.push(format!("marg limits.{name} = {v} must be positive"));
            }
        }
        for (name, [lo, hi]) in [("gravity_m_s2", l.gravity_m_s2), ("field_ut", l.field_ut)] {
            if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi) {
                out.push(format!(
                    "marg limits.{name} = [{lo}, {hi}] must be [low, high] with 0 <= low < high"
                ));
            }
        }
        if !(50..=60_000).contains(&self.watchdog_ms) {
            out.push(format!(
                "marg watchdog_ms = {} is out of range: 50 to 60000",
                self.watchdog_ms
            ));
        }
        if self.reconnect_backoff_ms == 0
            || self.reconnect_backoff_ms > self.max_reconnect_backoff_ms
        {
            out.push(format!(
                "marg reconnect_backoff_ms = {} must be at least 1 and at most max_reconnect_backoff_ms = {}",
                self.reconnect_backoff_ms, self.max_reconnect_backoff_ms
            ));
        }
        if self.max_reconnect_backoff_ms > MAX_WAIT_MS {
            out.push(format!(
                "marg max_reconnect_backoff_ms = {} is more than ten minutes",
                self.max_reconnect_backoff_ms
            ));
        }
        out
    }

    /// Where the device is, for messages: the port or the HID device.
    pub fn describe_device(&self) -> String {
        match self.transport {
            Transport::Serial => match &self.port {
                Some(p) => p.display().to_string(),
                None => "(no port)".into(),
            },
            Transport::Hid => match &self.hid {
                Some(h) => format!("HID {}", h.describe()),
                None => "HID (no [hid] table)".into(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<MargOptions, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn a_port_alone_is_enough() {
        let o = parse("port = \"/dev/ttyACM0\"\n").unwrap();
        assert_eq!(o, MargOptions::serial("/dev/ttyACM0"));
        assert_eq!(o.baud, 115_200);
        assert_eq!(o.format, Format::Text);
        assert_eq!(o.line_tag, "MARG");
        assert_eq!(o.axes.gyro, AxisMap::IDENTITY);
        assert!(o.problems().is_empty(), "{:?}", o.problems());
    }

    #[test]
    fn every_option_parses() {
        let o = parse(
            r#"
transport = "serial"
port = "/dev/ttyUSB1"
baud = 921600
format = "binary"
line_tag = ""
require_checksum = true
sensor = 2
units = { gyro = "deg/s", accel = "g", mag = "mG" }
axes = { gyro = ["-y", "x", "z"], accel = ["y", "-x", "+z"], mag = ["x", "-y", "-z"] }
watchdog_ms = 300
reconnect_backoff_ms = 10
max_reconnect_backoff_ms = 500
[mag_calibration]
offset_ut = [1.0, 2.0, 3.0]
matrix = [[1.0, 0.1, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 0.9]]
field_ut = 48.0
residual_ut = 0.3
samples = 1000
[clock]
unit = "ms"
bits = 32
device_latency_us = 500
window_s = 10
[limits]
gyro_rad_s = 10.0
accel_m_s2 = 80.0
mag_ut = 500.0
gravity_m_s2 = [5.0, 15.0]
field_ut = [20.0, 80.0]
"#,
        )
        .unwrap();
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        assert_eq!(o.units.accel.m_s2_per_unit(), STANDARD_GRAVITY);
        assert_eq!(o.units.mag.ut_per_unit(), 0.1);
        assert_eq!(o.axes.gyro.apply([1.0, 2.0, 3.0]), [-2.0, 1.0, 3.0]);
        assert_eq!(o.axes.gyro.determinant(), 1.0);
        assert_eq!(o.axes.mag.determinant(), 1.0);
        assert_eq!(o.clock.unit.nanos_per_tick(), 1_000_000);
        let c = o.mag_calibration.unwrap();
        assert_eq!(c.apply([2.0, 2.0, 3.0]), [1.0, 0.1, 0.0]);
    }

    #[test]
    fn a_hid_layout_parses() {
        let o = parse(
            r#"
transport = "hid"
[hid]
vid = 0x1209
pid = 0x4d41
report_id = 1
endian = "big"
time = { offset = 1, type = "u32", scale = 1.0 }
gyro = { offset = 5, type = "i16", scale = 0.07 }
accel = { offsets = [11, 15, 13], type = "i16", endian = "little" }
mag = { offset = 17, type = "f32" }
temperature = { offset = 29, type = "i16", scale = 0.0625, add = 25.0 }
"#,
        )
        .unwrap();
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        let h = o.hid.as_ref().unwrap();
        assert_eq!(h.vid, Some(0x1209));
        assert_eq!(h.gyro.unwrap().axis_offsets(), Some([5, 7, 9]));
        assert_eq!(h.accel.unwrap().axis_offsets(), Some([11, 15, 13]));
        assert_eq!(h.min_report_len(), 31);
        assert_eq!(o.describe_device(), "HID 1209:4d41");
    }

    #[test]
    fn unknown_and_misspelt_values_are_parse_errors() {
        for (text, needle) in [
            ("port = \"p\"\nformat = \"csv\"\n", "text"),
            ("port = \"p\"\ntransport = \"usb\"\n", "serial"),
            ("port = \"p\"\nbaudrate = 9600\n", "baudrate"),
            ("port = \"p\"\nunits = { gyro = \"rpm\" }\n", "deg/s"),
            ("port = \"p\"\nunits = { accel = \"ft/s2\" }\n", "m/s2"),
            ("port = \"p\"\nunits = { mag = \"T\" }\n", "uT"),
            (
                "port = \"p\"\naxes = { gyro = [\"x\", \"y\", \"w\"] }\n",
                "-z",
            ),
            ("port = \"p\"\naxes = { gyro = [\"x\", \"y\"] }\n", "3"),
            ("port = \"p\"\n[limits]\ngyro = 3.0\n", "gyro"),
            (
                "port = \"p\"\n[mag_calibration]\nmatrix = [[1.0]]\n",
                "length 3",
            ),
            (
                "port = \"p\"\n[mag_calibration]\nfield_ut = 48.0\n",
                "offset_ut",
            ),
            ("port = \"p\"\n[clock]\nunit = \"s\"\n", "us"),
            (
                "transport = \"hid\"\n[hid]\nvid = 1\npid = 2\ngyro = { offset = 1, type = \"i12\" }\n",
                "i16",
            ),
            (
                "transport = \"hid\"\n[hid]\nvid = 1\npid = 2\ngyro = { offset = 1, type = \"i16\", scal = 1.0 }\n",
                "scal",
            ),
            (
                "transport = \"hid\"\n[hid]\nvid = 70000\npid = 2\n",
                "70000",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }

    #[test]
    fn problems_name_the_option() {
        let base = MargOptions::serial("/dev/ttyACM0");
        let hid = |h: &str| parse(&format!("transport = \"hid\"\n[hid]\n{h}\n")).unwrap();
        let cases: Vec<(MargOptions, &str)> = vec![
            (MargOptions::default(), "needs `port`"),
            (MargOptions::serial(""), "port is empty"),
            (
                MargOptions {
                    baud: 7,
                    ..base.clone()
                },
                "baud = 7",
            ),
            (
                MargOptions {
                    line_tag: "A,B".into(),
                    ..base.clone()
                },
                "line_tag",
            ),
            (
                MargOptions {
                    axes: Axes {
                        mag: AxisMap([SignedAxis::X, SignedAxis::NegX, SignedAxis::Z]),
                        ..Axes::default()
                    },
                    ..base.clone()
                },
                "axes.mag",
            ),
            (
                MargOptions {
                    mag_calibration: Some(MagCalibration {
                        offset_ut: [0.0; 3],
                        matrix: [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                        field_ut: None,
                        residual_ut: None,
                        samples: None,
                    }),
                    ..base.clone()
                },
                "singular",
            ),
            (
                MargOptions {
                    mag_calibration: Some(MagCalibration {
                        offset_ut: [f64::NAN, 0.0, 0.0],
                        matrix: identity3(),
                        field_ut: None,
                        residual_ut: None,
                        samples: None,
                    }),
                    ..base.clone()
                },
                "not a number",
            ),
            (
                MargOptions {
                    clock: ClockOptions {
                        bits: Some(4),
                        ..ClockOptions::default()
                    },
                    ..base.clone()
                },
                "clock.bits = 4",
            ),
            (
                MargOptions {
                    limits: Limits {
                        gravity_m_s2: [20.0, 5.0],
                        ..Limits::default()
                    },
                    ..base.clone()
                },
                "limits.gravity_m_s2",
            ),
            (
                MargOptions {
                    limits: Limits {
                        gyro_rad_s: -1.0,
                        ..Limits::default()
                    },
                    ..base.clone()
                },
                "limits.gyro_rad_s",
            ),
            (
                MargOptions {
                    watchdog_ms: 1,
                    ..base.clone()
                },
                "watchdog_ms = 1",
            ),
            (
                MargOptions {
                    reconnect_backoff_ms: 5000,
                    ..base.clone()
                },
                "reconnect_backoff_ms = 5000",
            ),
            (
                MargOptions {
                    transport: Transport::Hid,
                    port: None,
                    ..base.clone()
                },
                "needs a [devices.<id>.marg.hid] table",
            ),
            (
                MargOptions {
                    transport: Transport::Hid,
                    ..base.clone()
                },
                "port is for transport = \"serial\"",
            ),
            (
                hid("gyro = { offset = 1, type = \"i16\" }"),
                "needs vid and pid",
            ),
            (
                hid(
                    "vid = 1\npid = 2\npath = \"/dev/hidraw0\"\ngyro = { offset = 1, type = \"i16\" }",
                ),
                "not both",
            ),
            (hid("vid = 1\npid = 2"), "none of gyro, accel, mag"),
            (
                hid("vid = 1\npid = 2\ngyro = { type = \"i16\" }"),
                "hid.gyro: give offset",
            ),
            (
                hid("vid = 1\npid = 2\nreport_id = 3\ngyro = { offset = 0, type = \"i16\" }"),
                "report id",
            ),
            (
                hid("vid = 1\npid = 2\ngyro = { offset = 1, type = \"i16\", scale = 0.0 }"),
                "scale = 0",
            ),
            (
                hid("vid = 1\npid = 2\ngyro = { offset = 1020, type = \"i16\" }"),
                "ends past byte",
            ),
            (
                hid(
                    "vid = 1\npid = 2\ngyro = { offset = 1, type = \"i16\" }\ntime = { offset = 7, type = \"f32\" }",
                ),
                "integer type",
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

    #[test]
    fn a_mirroring_axis_map_has_negative_determinant() {
        let m = AxisMap([SignedAxis::Y, SignedAxis::X, SignedAxis::Z]);
        assert!(m.is_permutation());
        assert_eq!(m.determinant(), -1.0);
        assert_eq!(m.describe(), "[\"y\", \"x\", \"z\"]");
    }
}
