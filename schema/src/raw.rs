//! Raw samples: what a driver publishes on `<bus>/v1/raw`.
//!
//! Units: metres, radians, seconds as `u64` nanoseconds of `CLOCK_MONOTONIC`.
//! Quaternions are `[w, x, y, z]`, Hamilton convention, and rotate vectors
//! from the sensor frame into the tracker frame.

use core::fmt;

use iceoryx2::prelude::ZeroCopySend;

use crate::name::Name;

/// Most optical blobs one sample can carry.
pub const MAX_BLOBS: usize = 16;
/// Most Lighthouse sweep hits one sample can carry.
pub const MAX_LIGHTHOUSE_HITS: usize = 16;

/// Identity and stamps of one raw sample: the iceoryx2 user header of
/// `<bus>/v1/raw`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("trackbus::RawHeader/v1")]
pub struct RawHeader {
    /// Logical device id from the lab config (not the driver binary).
    pub device: Name,
    /// Changes every time a driver process starts for this device; lets the
    /// fusion service tell a restart from a sequence gap.
    pub session: u64,
    /// Per-device, per-session sequence number; +1 for every sample of any
    /// sensor of the device.
    pub seq: u64,
    /// Best estimate of when the physical measurement happened.
    pub t_sample_nanos: u64,
    /// When the bytes of this sample arrived at the driver.
    pub t_read_nanos: u64,
    /// When the driver handed the sample to the bus.
    pub t_publish_nanos: u64,
    /// Estimated time the sample spent on the wire (serial transmission of
    /// the whole record); 0 when unknown or negligible.
    pub transit_nanos: u64,
    /// The device's own clock for this sample, mapped to nanoseconds; 0 when
    /// the device has no clock.
    pub t_device_nanos: u64,
    /// Nominal sample period of the device; 0 when irregular.
    pub period_nanos: u64,
    /// Process id of the publishing driver.
    pub driver_pid: u32,
    /// [`crate::ClockDomain`] of every stamp above.
    pub clock: u32,
}

const _: () = assert!(core::mem::size_of::<RawHeader>() == 104);

impl RawHeader {
    /// A header for `device` with every stamp zero.
    pub fn new(device: Name) -> Self {
        Self {
            device,
            session: 0,
            seq: 0,
            t_sample_nanos: 0,
            t_read_nanos: 0,
            t_publish_nanos: 0,
            transit_nanos: 0,
            t_device_nanos: 0,
            period_nanos: 0,
            driver_pid: 0,
            clock: 0,
        }
    }
}

impl Default for RawHeader {
    fn default() -> Self {
        Self::new(Name::EMPTY)
    }
}

/// A full 6-DOF pose of a sensor in the tracker's frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Pose6 {
    /// Position in metres.
    pub pos_m: [f64; 3],
    /// Orientation, `[w, x, y, z]`.
    pub wxyz: [f64; 4],
}

/// A 3-DOF position in the tracker's frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Position3 {
    /// Position in metres.
    pub pos_m: [f64; 3],
}

/// A 3-DOF orientation relative to the tracker's frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Orientation {
    /// Orientation, `[w, x, y, z]`.
    pub wxyz: [f64; 4],
}

/// One MARG (magnetic, angular rate, gravity) IMU reading in the sensor frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Marg {
    /// Angular rate, rad/s.
    pub gyro_rad_s: [f64; 3],
    /// Specific force, m/s² (reads +9.81 up at rest).
    pub accel_m_s2: [f64; 3],
    /// Magnetic field, microtesla (calibrated when [`Marg::MAG_CALIBRATED`] is set).
    pub mag_ut: [f64; 3],
    /// Sensor temperature, °C; NaN when absent.
    pub temperature_c: f64,
    /// Which fields hold data: `GYRO | ACCEL | MAG | ...`.
    pub valid: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl Marg {
    /// `gyro_rad_s` holds data.
    pub const GYRO: u32 = 1;
    /// `accel_m_s2` holds data.
    pub const ACCEL: u32 = 2;
    /// `mag_ut` holds data.
    pub const MAG: u32 = 4;
    /// `temperature_c` holds data.
    pub const TEMPERATURE: u32 = 8;
    /// Hard/soft-iron calibration was applied to `mag_ut`.
    pub const MAG_CALIBRATED: u32 = 16;
}

/// One optical blob: the centroid of a bright spot in a camera image.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct Blob {
    /// Centroid column, pixels from the left edge.
    pub u_px: f32,
    /// Centroid row, pixels from the top edge.
    pub v_px: f32,
    /// Blob diameter, pixels.
    pub size_px: f32,
    /// Relative brightness, 0..1.
    pub intensity: f32,
}

/// Optical blobs of one camera frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Blobs {
    /// Image width, pixels.
    pub image_w_px: u16,
    /// Image height, pixels.
    pub image_h_px: u16,
    /// How many entries of `blobs` are used.
    pub count: u16,
    /// Reserved, zero.
    pub reserved: u16,
    /// The blobs; entries at `count..` are zero.
    pub blobs: [Blob; MAX_BLOBS],
}

impl Blobs {
    /// The used blobs.
    pub fn used(&self) -> &[Blob] {
        &self.blobs[..usize::from(self.count).min(MAX_BLOBS)]
    }
}

/// One photodiode hit by a Lighthouse sweep.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct LighthouseHit {
    /// Photodiode index on the tracked object.
    pub sensor_id: u16,
    /// Sweep axis: 0 = horizontal (sweeps along x), 1 = vertical.
    pub axis: u8,
    /// Base station index.
    pub station: u8,
    /// Time from the sync flash to the centre of the sweep pulse, ns.
    pub t_since_sync_nanos: u32,
    /// Width of the sweep pulse, ns.
    pub pulse_width_nanos: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Lighthouse sweep hits of one sweep.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Lighthouse {
    /// Host time of the sync flash.
    pub t_sync_nanos: u64,
    /// Rotor period of the sweeping laser, ns (1/60 s for Lighthouse 1.0).
    pub rotor_period_nanos: u32,
    /// How many entries of `hits` are used.
    pub count: u16,
    /// Reserved, zero.
    pub reserved: u16,
    /// The hits; entries at `count..` are zero.
    pub hits: [LighthouseHit; MAX_LIGHTHOUSE_HITS],
}

impl Lighthouse {
    /// The used hits.
    pub fn used(&self) -> &[LighthouseHit] {
        &self.hits[..usize::from(self.count).min(MAX_LIGHTHOUSE_HITS)]
    }
}

/// What kind of measurement a [`RawSample`] holds.
#[repr(u16)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MeasurementKind {
    /// [`Pose6`].
    Pose = 1,
    /// [`Position3`].
    Position = 2,
    /// [`Orientation`].
    Orientation = 3,
    /// [`Marg`].
    Marg = 4,
    /// [`Blobs`].
    Blobs = 5,
    /// [`Lighthouse`].
    Lighthouse = 6,
}

impl MeasurementKind {
    /// The kind for a wire discriminant.
    pub fn from_u16(v: u16) -> Option<Self> {
        Some(match v {
            1 => Self::Pose,
            2 => Self::Position,
            3 => Self::Orientation,
            4 => Self::Marg,
            5 => Self::Blobs,
            6 => Self::Lighthouse,
            _ => return None,
        })
    }

    /// Lower-case name, as used in configs and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pose => "pose",
            Self::Position => "position",
            Self::Orientation => "orientation",
            Self::Marg => "marg",
            Self::Blobs => "blobs",
            Self::Lighthouse => "lighthouse",
        }
    }
}

/// A measurement, as Rust code handles it. Stored in shared memory as a
/// [`RawSample`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// A 6-DOF pose.
    Pose(Pose6),
    /// A 3-DOF position.
    Position(Position3),
    /// A 3-DOF orientation.
    Orientation(Orientation),
    /// A MARG IMU reading.
    Marg(Marg),
    /// Optical blobs.
    Blobs(Blobs),
    /// Lighthouse hits.
    Lighthouse(Lighthouse),
}

impl Measurement {
    /// The kind of this measurement.
    pub fn kind(&self) -> MeasurementKind {
        match self {
            Self::Pose(_) => MeasurementKind::Pose,
            Self::Position(_) => MeasurementKind::Position,
            Self::Orientation(_) => MeasurementKind::Orientation,
            Self::Marg(_) => MeasurementKind::Marg,
            Self::Blobs(_) => MeasurementKind::Blobs,
            Self::Lighthouse(_) => MeasurementKind::Lighthouse,
        }
    }
}

const BODY_BYTES: usize = 272;

/// Storage of a measurement; which field is live is [`RawSample::kind`].
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend)]
union RawBody {
    pose: Pose6,
    position: Position3,
    orientation: Orientation,
    marg: Marg,
    blobs: Blobs,
    lighthouse: Lighthouse,
    bytes: [u8; BODY_BYTES],
}

const _: () = assert!(core::mem::size_of::<RawBody>() == BODY_BYTES);

/// Returned when a sample carries a kind this build does not know.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown measurement kind {0} (written by a newer or corrupt driver)")]
pub struct UnknownKind(pub u16);

/// One raw sample of one sensor: the payload of `<bus>/v1/raw`.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend)]
#[type_name("trackbus::RawSample/v1")]
pub struct RawSample {
    /// Sensor (station, marker, receiver) index within the device.
    pub sensor: u16,
    kind: u16,
    /// Device-specific status word kept as received (for example the Fastrak
    /// status character); 0 when the device reports none.
    pub device_status: u32,
    /// Reserved, zero.
    pub reserved: u64,
    body: RawBody,
}

const _: () = assert!(core::mem::size_of::<RawSample>() == 288);

impl RawSample {
    /// A sample of `sensor` holding `measurement`; unused bytes are zero.
    pub fn new(sensor: u16, measurement: Measurement) -> Self {
        let mut body = RawBody {
            bytes: [0; BODY_BYTES],
        };
        match measurement {
            Measurement::Pose(v) => body.pose = v,
            Measurement::Position(v) => body.position = v,
            Measurement::Orientation(v) => body.orientation = v,
            Measurement::Marg(v) => body.marg = v,
            Measurement::Blobs(v) => body.blobs = v,
            Measurement::Lighthouse(v) => body.lighthouse = v,
        }
        Self {
            sensor,
            kind: measurement.kind() as u16,
            device_status: 0,
            reserved: 0,
            body,
        }
    }

    /// The kind tag as stored.
    pub fn kind(&self) -> Result<MeasurementKind, UnknownKind> {
        MeasurementKind::from_u16(self.kind).ok_or(UnknownKind(self.kind))
    }

    /// The measurement, or [`UnknownKind`] when the tag is not one this build knows.
    pub fn measurement(&self) -> Result<Measurement, UnknownKind> {
        // SAFETY: every field of the union is plain old data made of integers
        // and floats, for which every bit pattern is valid, and the union is
        // always fully initialised (`new` zeroes it). Reading the field the tag
        // names is therefore sound even if a writer lied about the tag.
        unsafe {
            Ok(match self.kind()? {
                MeasurementKind::Pose => Measurement::Pose(self.body.pose),
                MeasurementKind::Position => Measurement::Position(self.body.position),
                MeasurementKind::Orientation => Measurement::Orientation(self.body.orientation),
                MeasurementKind::Marg => Measurement::Marg(self.body.marg),
                MeasurementKind::Blobs => Measurement::Blobs(self.body.blobs),
                MeasurementKind::Lighthouse => Measurement::Lighthouse(self.body.lighthouse),
            })
        }
    }
}

impl fmt::Debug for RawSample {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RawSample")
            .field("sensor", &self.sensor)
            .field("device_status", &self.device_status)
            .field("measurement", &self.measurement())
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn every_kind() -> Vec<Measurement> {
        let mut blobs = Blobs {
            image_w_px: 640,
            image_h_px: 480,
            count: 2,
            reserved: 0,
            blobs: [Blob::default(); MAX_BLOBS],
        };
        blobs.blobs[1].u_px = 12.5;
        let mut lh = Lighthouse {
            t_sync_nanos: 99,
            rotor_period_nanos: 16_666_667,
            count: 1,
            reserved: 0,
            hits: [LighthouseHit::default(); MAX_LIGHTHOUSE_HITS],
        };
        lh.hits[0].axis = 1;
        vec![
            Measurement::Pose(Pose6 {
                pos_m: [1.0, -2.0, 3.5],
                wxyz: [0.5, 0.5, -0.5, 0.5],
            }),
            Measurement::Position(Position3 {
                pos_m: [0.1, 0.2, 0.3],
            }),
            Measurement::Orientation(Orientation {
                wxyz: [1.0, 0.0, 0.0, 0.0],
            }),
            Measurement::Marg(Marg {
                gyro_rad_s: [0.1, 0.2, 0.3],
                accel_m_s2: [0.0, 0.0, 9.81],
                mag_ut: [20.0, 0.0, -40.0],
                temperature_c: 25.0,
                valid: Marg::GYRO | Marg::ACCEL | Marg::MAG,
                reserved: 0,
            }),
            Measurement::Blobs(blobs),
            Measurement::Lighthouse(lh),
        ]
    }

    #[test]
    fn every_kind_round_trips() {
        for (i, m) in every_kind().into_iter().enumerate() {
            let s = RawSample::new(i as u16, m);
            assert_eq!(s.sensor, i as u16);
            assert_eq!(s.kind(), Ok(m.kind()));
            assert_eq!(s.measurement(), Ok(m));
        }
    }

    #[test]
    fn unknown_kind_is_an_error_not_garbage() {
        let mut s = RawSample::new(0, every_kind()[0]);
        s.kind = 77;
        assert_eq!(s.measurement(), Err(UnknownKind(77)));
        s.kind = 0;
        assert_eq!(s.kind(), Err(UnknownKind(0)));
    }

    #[test]
    fn used_slices_never_overrun() {
        let Measurement::Blobs(mut b) = every_kind()[4] else {
            unreachable!()
        };
        assert_eq!(b.used().len(), 2);
        b.count = 500;
        assert_eq!(b.used().len(), MAX_BLOBS);
    }
}
