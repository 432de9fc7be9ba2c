//! The message encoding of a recording: one JSON object per message
//! (MCAP `message_encoding = "json"`), described by a JSON Schema per
//! channel (`schema_encoding = "jsonschema"`), so Foxglove and the MCAP CLI
//! show and plot every field without a plugin.
//!
//! Numbers are written so they read back exactly: integers as JSON integers
//! (u64 in full), floats in their shortest round-trip form; a non-finite
//! float, which JSON cannot hold, as the string `"NaN"`, `"Infinity"` or
//! `"-Infinity"` (a recording keeps bad input as it was on the bus, and a
//! MARG temperature is NaN when absent).

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use trackbus_schema::{
    Blob, Blobs, BusStatus, DeviceStatus, FrameReport, Lighthouse, LighthouseHit, MAX_BLOBS,
    MAX_DEVICES, MAX_LIGHTHOUSE_HITS, MAX_POSE_SOURCES, MAX_TARGETS, Marg, Measurement, Name,
    Orientation, Pose, Pose6, PoseHeader, PoseState, Position3, RawHeader, RawSample, RejectReason,
    SourceRef, TargetStatus,
};

/// Schema name of raw-sample channels (`/raw/<device>`, `/truth/<device>`).
pub const RAW_SCHEMA: &str = "trackbus.RawSample";
/// Schema name of pose channels (`/pose/<target>`).
pub const POSE_SCHEMA: &str = "trackbus.Pose";
/// Schema name of the status channel (`/status`).
pub const STATUS_SCHEMA: &str = "trackbus.BusStatus";
/// Schema name of frame-report channels (`/frames/<renderer>`).
pub const FRAME_SCHEMA: &str = "trackbus.FrameReport";
/// MCAP message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// MCAP schema encoding of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// The JSON Schema text of raw-sample channels.
pub const RAW_SCHEMA_TEXT: &str = include_str!("../schemas/RawSample.json");
/// The JSON Schema text of pose channels.
pub const POSE_SCHEMA_TEXT: &str = include_str!("../schemas/Pose.json");
/// The JSON Schema text of the status channel.
pub const STATUS_SCHEMA_TEXT: &str = include_str!("../schemas/BusStatus.json");
/// The JSON Schema text of frame-report channels.
pub const FRAME_SCHEMA_TEXT: &str = include_str!("../schemas/FrameReport.json");

/// Why a message cannot be turned back into a schema type.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The bytes are not the JSON this schema describes.
    #[error("not a valid {schema} message: {source}")]
    Json {
        /// The schema name.
        schema: &'static str,
        /// serde_json's error.
        #[source]
        source: serde_json::Error,
    },
    /// A device, target or renderer name is not a valid name.
    #[error("{field} {value:?} is not a valid name")]
    BadName {
        /// Which field.
        field: &'static str,
        /// Its text.
        value: String,
    },
    /// The sample's kind is not one this build knows (it was recorded as it
    /// was on the bus, without a body).
    #[error("the recorded sample has measurement kind {code}, which this build does not know")]
    UnknownKind {
        /// The kind code.
        code: u16,
    },
    /// The sample names a kind but carries no body for it.
    #[error("the recorded sample of kind {kind} has no {kind} body")]
    MissingBody {
        /// The kind.
        kind: String,
    },
    /// More entries than the schema type holds.
    #[error("{field} has {len} entries; at most {max} fit")]
    TooMany {
        /// Which field.
        field: &'static str,
        /// How many.
        len: usize,
        /// The most.
        max: usize,
    },
}

/// Why a sample cannot be recorded as it is.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The device or target name is not a valid name (it came corrupt off
    /// the bus).
    #[error("the {field} name is not a valid name")]
    BadName {
        /// Which field.
        field: &'static str,
    },
    /// serde_json failed (never expected: every value is representable).
    #[error("cannot write JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// An f64 that may be non-finite (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl Serialize for Num {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = self.0;
        if v.is_finite() {
            s.serialize_f64(v)
        } else if v.is_nan() {
            s.serialize_str("NaN")
        } else if v > 0.0 {
            s.serialize_str("Infinity")
        } else {
            s.serialize_str("-Infinity")
        }
    }
}

struct NumVisitor;

impl Visitor<'_> for NumVisitor {
    type Value = f64;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a number or \"NaN\", \"Infinity\", \"-Infinity\"")
    }
    fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
        Ok(v)
    }
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
        Ok(v as f64)
    }
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
        Ok(v as f64)
    }
    fn visit_str<E: de::Error>(self, v: &str) -> Result<f64, E> {
        match v {
            "NaN" => Ok(f64::NAN),
            "Infinity" => Ok(f64::INFINITY),
            "-Infinity" => Ok(f64::NEG_INFINITY),
            _ => Err(E::invalid_value(de::Unexpected::Str(v), &self)),
        }
    }
}

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(NumVisitor).map(Num)
    }
}

/// An f32 that may be non-finite (written like [`Num`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num32(pub f32);

impl Serialize for Num32 {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if self.0.is_finite() {
            s.serialize_f32(self.0)
        } else {
            Num(f64::from(self.0)).serialize(s)
        }
    }
}

impl<'de> Deserialize<'de> for Num32 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // The shortest f32 text read as f64 and rounded to f32 gives the
        // f32 back (f64 has more than twice f32's precision).
        d.deserialize_any(NumVisitor).map(|v| Num32(v as f32))
    }
}

fn nums<const N: usize>(a: [f64; N]) -> [Num; N] {
    a.map(Num)
}

fn floats<const N: usize>(a: [Num; N]) -> [f64; N] {
    a.map(|n| n.0)
}

fn name(field: &'static str, value: &str) -> Result<Name, DecodeError> {
    Name::new(value).map_err(|_| DecodeError::BadName {
        field,
        value: value.to_owned(),
    })
}

fn text(field: &'static str, n: &Name) -> Result<String, EncodeError> {
    if n.is_valid() {
        Ok(n.as_str().to_owned())
    } else {
        Err(EncodeError::BadName { field })
    }
}

/// JSON form of [`Pose6`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Pose6Json {
    /// Position, metres.
    pub pos_m: [Num; 3],
    /// Orientation `[w, x, y, z]`.
    pub wxyz: [Num; 4],
}

/// JSON form of [`Position3`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Position3Json {
    /// Position, metres.
    pub pos_m: [Num; 3],
}

/// JSON form of [`Orientation`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OrientationJson {
    /// Orientation `[w, x, y, z]`.
    pub wxyz: [Num; 4],
}

/// JSON form of [`Marg`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MargJson {
    /// rad/s.
    pub gyro_rad_s: [Num; 3],
    /// m/s².
    pub accel_m_s2: [Num; 3],
    /// µT.
    pub mag_ut: [Num; 3],
    /// °C, NaN when absent.
    pub temperature_c: Num,
    /// Valid-field bits.
    pub valid: u32,
}

/// JSON form of [`Blob`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BlobJson {
    /// Column, px.
    pub u_px: Num32,
    /// Row, px.
    pub v_px: Num32,
    /// Diameter, px.
    pub size_px: Num32,
    /// 0..1.
    pub intensity: Num32,
}

/// JSON form of [`Blobs`] (only the used blobs).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BlobsJson {
    /// Image width, px.
    pub image_w_px: u16,
    /// Image height, px.
    pub image_h_px: u16,
    /// The used blobs.
    pub blobs: Vec<BlobJson>,
}

/// JSON form of [`LighthouseHit`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HitJson {
    /// Photodiode.
    pub sensor_id: u16,
    /// 0 horizontal, 1 vertical.
    pub axis: u8,
    /// Base station.
    pub station: u8,
    /// Sync → pulse centre, ns.
    pub t_since_sync_nanos: u32,
    /// Pulse width, ns.
    pub pulse_width_nanos: u32,
}

/// JSON form of [`Lighthouse`] (only the used hits).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LighthouseJson {
    /// Sync flash, host time.
    pub t_sync_nanos: u64,
    /// Rotor period, ns.
    pub rotor_period_nanos: u32,
    /// The used hits.
    pub hits: Vec<HitJson>,
}

/// One raw sample with its header: the messages of `/raw/<device>` and
/// `/truth/<device>`. Exactly one body field is present, the one `kind`
/// names (none for a kind this build does not know).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RawJson {
    /// Device id.
    pub device: String,
    /// Driver session.
    pub session: u64,
    /// Sequence number.
    pub seq: u64,
    /// Sensor index.
    pub sensor: u16,
    /// `pose`, `position`, `orientation`, `marg`, `blobs`, `lighthouse` or `unknown`.
    pub kind: String,
    /// The kind's code as stored in shared memory.
    pub kind_code: u16,
    /// Device status word.
    pub device_status: u32,
    /// Physical measurement time.
    pub t_sample_nanos: u64,
    /// Bytes arrived at the driver.
    pub t_read_nanos: u64,
    /// Handed to the bus.
    pub t_publish_nanos: u64,
    /// Wire transit estimate.
    pub transit_nanos: u64,
    /// Device clock.
    pub t_device_nanos: u64,
    /// Nominal period.
    pub period_nanos: u64,
    /// Driver pid.
    pub driver_pid: u32,
    /// Clock domain.
    pub clock: u32,
    /// Body of a `pose` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<Pose6Json>,
    /// Body of a `position` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<Position3Json>,
    /// Body of an `orientation` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation: Option<OrientationJson>,
    /// Body of a `marg` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub marg: Option<MargJson>,
    /// Body of a `blobs` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blobs: Option<BlobsJson>,
    /// Body of a `lighthouse` sample.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lighthouse: Option<LighthouseJson>,
}

/// The kind code of a sample as stored (also for kinds this build does not know).
fn kind_code(s: &RawSample) -> u16 {
    match s.kind() {
        Ok(k) => k as u16,
        Err(e) => e.0,
    }
}

impl RawJson {
    /// The JSON form of a sample. Fails only for a corrupt device name.
    pub fn encode(h: &RawHeader, s: &RawSample) -> Result<Self, EncodeError> {
        let mut out = RawJson {
            device: text("device", &h.device)?,
            session: h.session,
            seq: h.seq,
            sensor: s.sensor,
            kind: "unknown".to_owned(),
            kind_code: kind_code(s),
            device_status: s.device_status,
            t_sample_nanos: h.t_sample_nanos,
            t_read_nanos: h.t_read_nanos,
            t_publish_nanos: h.t_publish_nanos,
            transit_nanos: h.transit_nanos,
            t_device_nanos: h.t_device_nanos,
            period_nanos: h.period_nanos,
            driver_pid: h.driver_pid,
            clock: h.clock,
            pose: None,
            position: None,
            orientation: None,
            marg: None,
            blobs: None,
            lighthouse: None,
        };
        let Ok(m) = s.measurement() else {
            return Ok(out);
        };
        out.kind = m.kind().as_str().to_owned();
        match m {
            Measurement::Pose(p) => {
                out.pose = Some(Pose6Json {
                    pos_m: nums(p.pos_m),
                    wxyz: nums(p.wxyz),
                })
            }
            Measurement::Position(p) => {
                out.position = Some(Position3Json {
                    pos_m: nums(p.pos_m),
                })
            }
            Measurement::Orientation(o) => {
                out.orientation = Some(OrientationJson { wxyz: nums(o.wxyz) })
            }
            Measurement::Marg(g) => {
                out.marg = Some(MargJson {
                    gyro_rad_s: nums(g.gyro_rad_s),
                    accel_m_s2: nums(g.accel_m_s2),
                    mag_ut: nums(g.mag_ut),
                    temperature_c: Num(g.temperature_c),
                    valid: g.valid,
                })
            }
            Measurement::Blobs(b) => {
                out.blobs = Some(BlobsJson {
                    image_w_px: b.image_w_px,
                    image_h_px: b.image_h_px,
                    blobs: b
                        .used()
                        .iter()
                        .map(|b| BlobJson {
                            u_px: Num32(b.u_px),
                            v_px: Num32(b.v_px),
                            size_px: Num32(b.size_px),
                            intensity: Num32(b.intensity),
                        })
                        .collect(),
                })
            }
            Measurement::Lighthouse(l) => {
                out.lighthouse = Some(LighthouseJson {
                    t_sync_nanos: l.t_sync_nanos,
                    rotor_period_nanos: l.rotor_period_nanos,
                    hits: l
                        .used()
                        .iter()
                        .map(|h| HitJson {
                            sensor_id: h.sensor_id,
                            axis: h.axis,
                            station: h.station,
                            t_since_sync_nanos: h.t_since_sync_nanos,
                            pulse_width_nanos: h.pulse_width_nanos,
                        })
                        .collect(),
                })
            }
        }
        Ok(out)
    }

    /// The header and sample this message holds.
    pub fn decode(&self) -> Result<(RawHeader, RawSample), DecodeError> {
        let mut h = RawHeader::new(name("device", &self.device)?);
        h.session = self.session;
        h.seq = self.seq;
        h.t_sample_nanos = self.t_sample_nanos;
        h.t_read_nanos = self.t_read_nanos;
        h.t_publish_nanos = self.t_publish_nanos;
        h.transit_nanos = self.transit_nanos;
        h.t_device_nanos = self.t_device_nanos;
        h.period_nanos = self.period_nanos;
        h.driver_pid = self.driver_pid;
        h.clock = self.clock;
        let missing = || DecodeError::MissingBody {
            kind: self.kind.clone(),
        };
        let m = match self.kind.as_str() {
            "pose" => {
                let p = self.pose.as_ref().ok_or_else(missing)?;
                Measurement::Pose(Pose6 {
                    pos_m: floats(p.pos_m),
                    wxyz: floats(p.wxyz),
                })
            }
            "position" => {
                let p = self.position.as_ref().ok_or_else(missing)?;
                Measurement::Position(Position3 {
                    pos_m: floats(p.pos_m),
                })
            }
            "orientation" => {
                let o = self.orientation.as_ref().ok_or_else(missing)?;
                Measurement::Orientation(Orientation {
                    wxyz: floats(o.wxyz),
                })
            }
            "marg" => {
                let g = self.marg.as_ref().ok_or_else(missing)?;
                Measurement::Marg(Marg {
                    gyro_rad_s: floats(g.gyro_rad_s),
                    accel_m_s2: floats(g.accel_m_s2),
                    mag_ut: floats(g.mag_ut),
                    temperature_c: g.temperature_c.0,
                    valid: g.valid,
                    reserved: 0,
                })
            }
            "blobs" => {
                let b = self.blobs.as_ref().ok_or_else(missing)?;
                if b.blobs.len() > MAX_BLOBS {
                    return Err(DecodeError::TooMany {
                        field: "blobs",
                        len: b.blobs.len(),
                        max: MAX_BLOBS,
                    });
                }
                let mut out = Blobs {
                    image_w_px: b.image_w_px,
                    image_h_px: b.image_h_px,
                    count: b.blobs.len() as u16,
                    reserved: 0,
                    blobs: [Blob::default(); MAX_BLOBS],
                };
                for (o, j) in out.blobs.iter_mut().zip(&b.blobs) {
                    *o = Blob {
                        u_px: j.u_px.0,
                        v_px: j.v_px.0,
                        size_px: j.size_px.0,
                        intensity: j.intensity.0,
                    };
                }
                Measurement::Blobs(out)
            }
            "lighthouse" => {
                let l = self.lighthouse.as_ref().ok_or_else(missing)?;
                if l.hits.len() > MAX_LIGHTHOUSE_HITS {
                    return Err(DecodeError::TooMany {
                        field: "hits",
                        len: l.hits.len(),
                        max: MAX_LIGHTHOUSE_HITS,
                    });
                }
                let mut out = Lighthouse {
                    t_sync_nanos: l.t_sync_nanos,
                    rotor_period_nanos: l.rotor_period_nanos,
                    count: l.hits.len() as u16,
                    reserved: 0,
                    hits: [LighthouseHit::default(); MAX_LIGHTHOUSE_HITS],
                };
                for (o, j) in out.hits.iter_mut().zip(&l.hits) {
                    *o = LighthouseHit {
                        sensor_id: j.sensor_id,
                        axis: j.axis,
                        station: j.station,
                        t_since_sync_nanos: j.t_since_sync_nanos,
                        pulse_width_nanos: j.pulse_width_nanos,
                        reserved: 0,
                    };
                }
                Measurement::Lighthouse(out)
            }
            _ => {
                return Err(DecodeError::UnknownKind {
                    code: self.kind_code,
                });
            }
        };
        let mut s = RawSample::new(self.sensor, m);
        s.device_status = self.device_status;
        Ok((h, s))
    }
}

/// JSON form of [`SourceRef`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SourceJson {
    /// Device id.
    pub device: String,
    /// Driver session.
    pub session: u64,
    /// Sequence number.
    pub seq: u64,
    /// Sensor index.
    pub sensor: u16,
}

/// One pose with its header: the messages of `/pose/<target>`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PoseJson {
    /// Target name.
    pub target: String,
    /// Fusion session.
    pub fusion_session: u64,
    /// Per-target sequence number.
    pub seq: u64,
    /// Stamps of the newest source sample and the fusion stages.
    pub t_sample_nanos: u64,
    /// Driver read.
    pub t_read_nanos: u64,
    /// Driver publish.
    pub t_publish_nanos: u64,
    /// Fusion in.
    pub t_fusion_in_nanos: u64,
    /// Fusion out.
    pub t_fusion_out_nanos: u64,
    /// Wire transit of the source sample.
    pub transit_nanos: u64,
    /// Clock domain the stamps came from (0: this host).
    pub clock: u32,
    /// A bridged pose: the exporting bridge took it off the origin's bus
    /// (0 unless bridged; absent in recordings before PoseHeader/v2).
    #[serde(default)]
    pub t_bridge_out_nanos: u64,
    /// A bridged pose: the importing bridge published it here (0 unless bridged).
    #[serde(default)]
    pub t_bridge_in_nanos: u64,
    /// The samples the pose was computed from, newest first.
    pub sources: Vec<SourceJson>,
    /// Position in the display frame, metres.
    pub pos_m: [Num; 3],
    /// Orientation `[w, x, y, z]`.
    pub wxyz: [Num; 4],
    /// m/s.
    pub lin_vel_m_s: [Num; 3],
    /// rad/s.
    pub ang_vel_rad_s: [Num; 3],
    /// Stale after, ns.
    pub stale_after_nanos: u64,
    /// 0..1.
    pub quality: Num32,
    /// [`PoseState`] code.
    pub state: u32,
    /// Its name (for people; ignored when read).
    #[serde(default)]
    pub state_name: String,
    /// Contributor bits.
    pub contributors: u32,
    /// Their names (for people; ignored when read).
    #[serde(default)]
    pub contributor_names: String,
    /// Interocular distance, metres.
    pub interocular_m: Num32,
}

impl PoseJson {
    /// The JSON form of a pose.
    pub fn encode(h: &PoseHeader, p: &Pose) -> Result<Self, EncodeError> {
        let sources = h
            .used_sources()
            .iter()
            .map(|s| {
                Ok(SourceJson {
                    device: text("source device", &s.device)?,
                    session: s.session,
                    seq: s.seq,
                    sensor: s.sensor,
                })
            })
            .collect::<Result<Vec<_>, EncodeError>>()?;
        Ok(Self {
            target: text("target", &p.target)?,
            fusion_session: h.fusion_session,
            seq: h.seq,
            t_sample_nanos: h.t_sample_nanos,
            t_read_nanos: h.t_read_nanos,
            t_publish_nanos: h.t_publish_nanos,
            t_fusion_in_nanos: h.t_fusion_in_nanos,
            t_fusion_out_nanos: h.t_fusion_out_nanos,
            transit_nanos: h.transit_nanos,
            clock: h.clock,
            t_bridge_out_nanos: h.t_bridge_out_nanos,
            t_bridge_in_nanos: h.t_bridge_in_nanos,
            sources,
            pos_m: nums(p.pos_m),
            wxyz: nums(p.wxyz),
            lin_vel_m_s: nums(p.lin_vel_m_s),
            ang_vel_rad_s: nums(p.ang_vel_rad_s),
            stale_after_nanos: p.stale_after_nanos,
            quality: Num32(p.quality),
            state: p.state,
            state_name: p.state().as_str().to_owned(),
            contributors: p.contributors,
            contributor_names: p.contributors().describe(),
            interocular_m: Num32(p.interocular_m),
        })
    }

    /// The header and pose this message holds.
    pub fn decode(&self) -> Result<(PoseHeader, Pose), DecodeError> {
        if self.sources.len() > MAX_POSE_SOURCES {
            return Err(DecodeError::TooMany {
                field: "sources",
                len: self.sources.len(),
                max: MAX_POSE_SOURCES,
            });
        }
        let mut h = PoseHeader {
            seq: self.seq,
            fusion_session: self.fusion_session,
            t_sample_nanos: self.t_sample_nanos,
            t_read_nanos: self.t_read_nanos,
            t_publish_nanos: self.t_publish_nanos,
            t_fusion_in_nanos: self.t_fusion_in_nanos,
            t_fusion_out_nanos: self.t_fusion_out_nanos,
            transit_nanos: self.transit_nanos,
            source_count: self.sources.len() as u32,
            clock: self.clock,
            t_bridge_out_nanos: self.t_bridge_out_nanos,
            t_bridge_in_nanos: self.t_bridge_in_nanos,
            ..PoseHeader::default()
        };
        for (o, s) in h.sources.iter_mut().zip(&self.sources) {
            *o = SourceRef {
                device: name("source device", &s.device)?,
                session: s.session,
                seq: s.seq,
                sensor: s.sensor,
                reserved: [0; 3],
            };
        }
        let mut p = Pose::empty(name("target", &self.target)?);
        p.pos_m = floats(self.pos_m);
        p.wxyz = floats(self.wxyz);
        p.lin_vel_m_s = floats(self.lin_vel_m_s);
        p.ang_vel_rad_s = floats(self.ang_vel_rad_s);
        p.stale_after_nanos = self.stale_after_nanos;
        p.quality = self.quality.0;
        p.state = self.state;
        p.contributors = self.contributors;
        p.interocular_m = self.interocular_m.0;
        Ok((h, p))
    }
}

/// JSON form of [`DeviceStatus`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct DeviceStatusJson {
    pub device: String,
    pub driver_pid: u32,
    pub state: u32,
    #[serde(default)]
    pub state_name: String,
    pub session: u64,
    pub last_seq: u64,
    pub t_last_nanos: u64,
    pub received: u64,
    pub dropped: u64,
    pub rejected: u64,
    pub superseded: u64,
    pub restarts: u32,
    pub rate_hz: Num32,
    pub expected_rate_hz: Num32,
    pub sensors: u32,
    pub bus_p50_nanos: u64,
    pub configured: u32,
    pub last_reject: u32,
    #[serde(default)]
    pub last_reject_name: String,
}

/// JSON form of [`TargetStatus`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct TargetStatusJson {
    pub target: String,
    pub state: u32,
    #[serde(default)]
    pub state_name: String,
    pub contributors: u32,
    pub t_sample_nanos: u64,
    pub poses: u64,
    pub rate_hz: Num32,
    pub flags: u32,
    #[serde(default)]
    pub system: String,
    #[serde(default)]
    pub flaps: u32,
    #[serde(default)]
    pub stale_after_us: u32,
}

/// One bus status snapshot: the messages of `/status` (only the used
/// device and target entries).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct StatusJson {
    pub t_nanos: u64,
    pub fusion_session: u64,
    pub registration_generation: u64,
    pub registration_refused: u64,
    pub untracked_samples: u64,
    pub invalid_samples: u64,
    pub expired_devices: u32,
    pub last_invalid: u32,
    pub fusion_pid: u32,
    pub wait_strategy: u32,
    pub devices: Vec<DeviceStatusJson>,
    pub targets: Vec<TargetStatusJson>,
}

/// A name from the status, or `""` when corrupt (a status entry is
/// recorded even then: it is the fusion service's own report).
fn lenient(n: &Name) -> String {
    n.as_str().to_owned()
}

/// A name read back, `Name::EMPTY` for `""`.
fn lenient_name(field: &'static str, s: &str) -> Result<Name, DecodeError> {
    if s.is_empty() {
        Ok(Name::EMPTY)
    } else {
        name(field, s)
    }
}

impl StatusJson {
    /// The JSON form of a status snapshot.
    pub fn encode(s: &BusStatus) -> Self {
        Self {
            t_nanos: s.t_nanos,
            fusion_session: s.fusion_session,
            registration_generation: s.registration_generation,
            registration_refused: s.registration_refused,
            untracked_samples: s.untracked_samples,
            invalid_samples: s.invalid_samples,
            expired_devices: s.expired_devices,
            last_invalid: s.last_invalid,
            fusion_pid: s.fusion_pid,
            wait_strategy: s.wait_strategy,
            devices: s
                .devices()
                .iter()
                .map(|d| DeviceStatusJson {
                    device: lenient(&d.device),
                    driver_pid: d.driver_pid,
                    state: d.state,
                    state_name: d.state().as_str().to_owned(),
                    session: d.session,
                    last_seq: d.last_seq,
                    t_last_nanos: d.t_last_nanos,
                    received: d.received,
                    dropped: d.dropped,
                    rejected: d.rejected,
                    superseded: d.superseded,
                    restarts: d.restarts,
                    rate_hz: Num32(d.rate_hz),
                    expected_rate_hz: Num32(d.expected_rate_hz),
                    sensors: d.sensors,
                    bus_p50_nanos: d.bus_p50_nanos,
                    configured: d.configured,
                    last_reject: d.last_reject,
                    last_reject_name: RejectReason::from_u32(d.last_reject).as_str().to_owned(),
                })
                .collect(),
            targets: s
                .targets()
                .iter()
                .map(|t| TargetStatusJson {
                    target: lenient(&t.target),
                    state: t.state,
                    state_name: PoseState::from_u32(t.state).as_str().to_owned(),
                    contributors: t.contributors,
                    t_sample_nanos: t.t_sample_nanos,
                    poses: t.poses,
                    rate_hz: Num32(t.rate_hz),
                    flags: t.flags,
                    system: lenient(&t.system),
                    flaps: t.flaps,
                    stale_after_us: t.stale_after_us,
                })
                .collect(),
        }
    }

    /// The snapshot this message holds.
    pub fn decode(&self) -> Result<Box<BusStatus>, DecodeError> {
        if self.devices.len() > MAX_DEVICES {
            return Err(DecodeError::TooMany {
                field: "devices",
                len: self.devices.len(),
                max: MAX_DEVICES,
            });
        }
        if self.targets.len() > MAX_TARGETS {
            return Err(DecodeError::TooMany {
                field: "targets",
                len: self.targets.len(),
                max: MAX_TARGETS,
            });
        }
        let mut s = Box::new(BusStatus::empty());
        s.t_nanos = self.t_nanos;
        s.fusion_session = self.fusion_session;
        s.registration_generation = self.registration_generation;
        s.registration_refused = self.registration_refused;
        s.untracked_samples = self.untracked_samples;
        s.invalid_samples = self.invalid_samples;
        s.expired_devices = self.expired_devices;
        s.last_invalid = self.last_invalid;
        s.fusion_pid = self.fusion_pid;
        s.wait_strategy = self.wait_strategy;
        s.device_count = self.devices.len() as u32;
        s.target_count = self.targets.len() as u32;
        for (o, d) in s.devices.iter_mut().zip(&self.devices) {
            *o = DeviceStatus {
                device: lenient_name("device", &d.device)?,
                driver_pid: d.driver_pid,
                state: d.state,
                session: d.session,
                last_seq: d.last_seq,
                t_last_nanos: d.t_last_nanos,
                received: d.received,
                dropped: d.dropped,
                rejected: d.rejected,
                superseded: d.superseded,
                restarts: d.restarts,
                rate_hz: d.rate_hz.0,
                expected_rate_hz: d.expected_rate_hz.0,
                sensors: d.sensors,
                bus_p50_nanos: d.bus_p50_nanos,
                configured: d.configured,
                last_reject: d.last_reject,
            };
        }
        for (o, t) in s.targets.iter_mut().zip(&self.targets) {
            *o = TargetStatus {
                target: lenient_name("target", &t.target)?,
                state: t.state,
                contributors: t.contributors,
                t_sample_nanos: t.t_sample_nanos,
                poses: t.poses,
                rate_hz: t.rate_hz.0,
                flags: t.flags,
                system: lenient_name("system", &t.system)?,
                flaps: t.flaps,
                stale_after_us: t.stale_after_us,
                ..TargetStatus::default()
            };
        }
        Ok(s)
    }
}

/// One frame report: the messages of `/frames/<renderer>`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct FrameJson {
    pub renderer: String,
    pub target: String,
    pub frame: u64,
    pub fusion_session: u64,
    pub pose_seq: u64,
    pub t_sample_nanos: u64,
    pub t_fusion_out_nanos: u64,
    pub t_read_nanos: u64,
    pub t_photon_nanos: u64,
    pub predicted_horizon_nanos: i64,
    pub flags: u32,
}

impl FrameJson {
    /// The JSON form of a frame report.
    pub fn encode(f: &FrameReport) -> Result<Self, EncodeError> {
        Ok(Self {
            renderer: text("renderer", &f.renderer)?,
            target: text("target", &f.target)?,
            frame: f.frame,
            fusion_session: f.fusion_session,
            pose_seq: f.pose_seq,
            t_sample_nanos: f.t_sample_nanos,
            t_fusion_out_nanos: f.t_fusion_out_nanos,
            t_read_nanos: f.t_read_nanos,
            t_photon_nanos: f.t_photon_nanos,
            predicted_horizon_nanos: f.predicted_horizon_nanos,
            flags: f.flags,
        })
    }

    /// The report this message holds.
    pub fn decode(&self) -> Result<FrameReport, DecodeError> {
        Ok(FrameReport {
            renderer: name("renderer", &self.renderer)?,
            target: name("target", &self.target)?,
            frame: self.frame,
            fusion_session: self.fusion_session,
            pose_seq: self.pose_seq,
            t_sample_nanos: self.t_sample_nanos,
            t_fusion_out_nanos: self.t_fusion_out_nanos,
            t_read_nanos: self.t_read_nanos,
            t_photon_nanos: self.t_photon_nanos,
            predicted_horizon_nanos: self.predicted_horizon_nanos,
            flags: self.flags,
            reserved: 0,
        })
    }
}

/// Parses `bytes` as the JSON of `schema`.
pub(crate) fn parse<'a, T: Deserialize<'a>>(
    schema: &'static str,
    bytes: &'a [u8],
) -> Result<T, DecodeError> {
    serde_json::from_slice(bytes).map_err(|source| DecodeError::Json { schema, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> RawHeader {
        let mut h = RawHeader::new(Name::new("dev-1").unwrap());
        h.session = 123_456_789_012_345;
        h.seq = u64::MAX - 3;
        h.t_sample_nanos = 1;
        h.t_read_nanos = 2;
        h.t_publish_nanos = 3;
        h.transit_nanos = 4;
        h.t_device_nanos = 5;
        h.period_nanos = 6;
        h.driver_pid = 7;
        h.clock = 0;
        h
    }

    fn samples() -> Vec<RawSample> {
        let mut blobs = Blobs {
            image_w_px: 640,
            image_h_px: 480,
            count: 2,
            reserved: 0,
            blobs: [Blob::default(); MAX_BLOBS],
        };
        blobs.blobs[0].u_px = 0.1;
        blobs.blobs[1].v_px = f32::NAN;
        let mut lh = Lighthouse {
            t_sync_nanos: 99,
            rotor_period_nanos: 16_666_667,
            count: 1,
            reserved: 0,
            hits: [LighthouseHit::default(); MAX_LIGHTHOUSE_HITS],
        };
        lh.hits[0] = LighthouseHit {
            sensor_id: 3,
            axis: 1,
            station: 1,
            t_since_sync_nanos: 4_000_000,
            pulse_width_nanos: 9000,
            reserved: 0,
        };
        vec![
            RawSample::new(
                1,
                Measurement::Pose(Pose6 {
                    pos_m: [0.1, -2.0 / 3.0, f64::INFINITY],
                    wxyz: [0.5, 0.5, -0.5, f64::NAN],
                }),
            ),
            RawSample::new(
                2,
                Measurement::Position(Position3 {
                    pos_m: [1e-300, f64::NEG_INFINITY, 3.0],
                }),
            ),
            RawSample::new(
                0,
                Measurement::Orientation(Orientation {
                    wxyz: [1.0, 0.0, 0.0, 0.0],
                }),
            ),
            RawSample::new(
                0,
                Measurement::Marg(Marg {
                    gyro_rad_s: [0.1, 0.2, 0.3],
                    accel_m_s2: [0.0, 0.0, 9.81],
                    mag_ut: [20.0, 0.0, -40.0],
                    temperature_c: f64::NAN,
                    valid: Marg::GYRO | Marg::ACCEL,
                    reserved: 0,
                }),
            ),
            RawSample::new(4, Measurement::Blobs(blobs)),
            RawSample::new(5, Measurement::Lighthouse(lh)),
        ]
    }

    /// Bitwise equality, so NaN compares equal to NaN.
    fn same_bits(a: &RawSample, b: &RawSample) -> bool {
        format!("{a:?}") == format!("{b:?}")
    }

    #[test]
    fn every_kind_round_trips_through_json_exactly() {
        for s in samples() {
            let mut s = s;
            s.device_status = 0x41;
            let j = RawJson::encode(&header(), &s).unwrap();
            let bytes = serde_json::to_vec(&j).unwrap();
            let back: RawJson = parse(RAW_SCHEMA, &bytes).unwrap();
            let (h, s2) = back.decode().unwrap();
            assert_eq!(h, header());
            assert!(same_bits(&s, &s2), "{s:?} != {s2:?}");
            assert_eq!(s2.device_status, 0x41);
        }
    }

    #[test]
    fn non_finite_numbers_are_strings_and_read_back() {
        let j = RawJson::encode(&header(), &samples()[0]).unwrap();
        let text = serde_json::to_string(&j).unwrap();
        assert!(
            text.contains("\"Infinity\"") && text.contains("\"NaN\""),
            "{text}"
        );
        let back: RawJson = parse(RAW_SCHEMA, text.as_bytes()).unwrap();
        let (_, s) = back.decode().unwrap();
        let Ok(Measurement::Pose(p)) = s.measurement() else {
            panic!("not a pose")
        };
        assert!(p.pos_m[2].is_infinite() && p.wxyz[3].is_nan());
        // Floats come back bit for bit.
        assert_eq!(p.pos_m[1].to_bits(), (-2.0f64 / 3.0).to_bits());
    }

    #[test]
    fn a_corrupt_device_name_is_refused_not_recorded_as_something_else() {
        let mut h = header();
        h.device = Name::from_raw_bytes([b'x'; 32]);
        assert!(matches!(
            RawJson::encode(&h, &samples()[0]),
            Err(EncodeError::BadName { .. })
        ));
    }

    #[test]
    fn bad_messages_are_errors() {
        let mut j = RawJson::encode(&header(), &samples()[0]).unwrap();
        j.kind = "warp-drive".into();
        j.kind_code = 99;
        assert!(matches!(
            j.decode(),
            Err(DecodeError::UnknownKind { code: 99 })
        ));
        j.kind = "marg".into();
        assert!(matches!(j.decode(), Err(DecodeError::MissingBody { .. })));
        j.kind = "pose".into();
        j.device = "a/b".into();
        assert!(matches!(j.decode(), Err(DecodeError::BadName { .. })));
        assert!(parse::<RawJson>(RAW_SCHEMA, b"{\"device\": 3}").is_err());
    }

    #[test]
    fn poses_status_and_frames_round_trip() {
        let mut h = PoseHeader {
            seq: 9,
            fusion_session: 8,
            t_sample_nanos: 7,
            t_read_nanos: 6,
            t_publish_nanos: 5,
            t_fusion_in_nanos: 4,
            t_fusion_out_nanos: 3,
            transit_nanos: 2,
            source_count: 2,
            ..PoseHeader::default()
        };
        h.sources[0].device = Name::new("a").unwrap();
        h.sources[0].seq = 77;
        h.sources[1].device = Name::new("b").unwrap();
        h.sources[1].session = 66;
        h.t_bridge_out_nanos = 11;
        h.t_bridge_in_nanos = 12;
        let mut p = Pose::empty(Name::new("head").unwrap());
        p.pos_m = [0.1, 0.2, 0.3];
        p.wxyz = [0.0, 1.0, 0.0, 0.0];
        p.lin_vel_m_s = [1.0 / 3.0, 0.0, -0.0];
        p.quality = 0.7;
        p.state = PoseState::Predicted as u32;
        p.interocular_m = 0.064;
        let bytes = serde_json::to_vec(&PoseJson::encode(&h, &p).unwrap()).unwrap();
        let (h2, p2) = parse::<PoseJson>(POSE_SCHEMA, &bytes)
            .unwrap()
            .decode()
            .unwrap();
        assert_eq!((h2, p2), (h, p));

        let mut s = BusStatus::empty();
        s.t_nanos = 5;
        s.device_count = 1;
        s.devices[0].device = Name::new("d").unwrap();
        s.devices[0].rate_hz = 239.5;
        s.devices[0].dropped = 3;
        s.target_count = 1;
        s.targets[0].target = Name::new("t").unwrap();
        s.targets[0].poses = 10;
        s.targets[0].system = Name::new("sys").unwrap();
        s.targets[0].flaps = 2;
        s.targets[0].stale_after_us = 20_000;
        let bytes = serde_json::to_vec(&StatusJson::encode(&s)).unwrap();
        let s2 = parse::<StatusJson>(STATUS_SCHEMA, &bytes)
            .unwrap()
            .decode()
            .unwrap();
        assert_eq!(*s2, s);

        let f = FrameReport {
            renderer: Name::new("wall").unwrap(),
            target: Name::new("head").unwrap(),
            frame: 1,
            predicted_horizon_nanos: -5,
            ..FrameReport::default()
        };
        let bytes = serde_json::to_vec(&FrameJson::encode(&f).unwrap()).unwrap();
        let f2 = parse::<FrameJson>(FRAME_SCHEMA, &bytes)
            .unwrap()
            .decode()
            .unwrap();
        assert_eq!(f2, f);
    }

    #[test]
    fn schemas_are_json_and_name_every_field_written() {
        for (text, example) in [
            (
                RAW_SCHEMA_TEXT,
                serde_json::to_value(RawJson::encode(&header(), &samples()[3]).unwrap()).unwrap(),
            ),
            (
                POSE_SCHEMA_TEXT,
                serde_json::to_value(
                    PoseJson::encode(
                        &PoseHeader::default(),
                        &Pose::empty(Name::new("t").unwrap()),
                    )
                    .unwrap(),
                )
                .unwrap(),
            ),
            (
                STATUS_SCHEMA_TEXT,
                serde_json::to_value(StatusJson::encode(&BusStatus::empty())).unwrap(),
            ),
            (
                FRAME_SCHEMA_TEXT,
                serde_json::to_value(
                    FrameJson::encode(&FrameReport {
                        renderer: Name::new("r").unwrap(),
                        target: Name::new("t").unwrap(),
                        ..FrameReport::default()
                    })
                    .unwrap(),
                )
                .unwrap(),
            ),
        ] {
            let schema: serde_json::Value = serde_json::from_str(text).unwrap();
            let props = schema["properties"].as_object().unwrap();
            for key in example.as_object().unwrap().keys() {
                assert!(props.contains_key(key), "schema lacks {key}");
            }
            for key in schema["required"].as_array().unwrap() {
                assert!(
                    example.get(key.as_str().unwrap()).is_some(),
                    "required {key} is not written"
                );
            }
        }
        // Every body kind is in the raw schema.
        let schema: serde_json::Value = serde_json::from_str(RAW_SCHEMA_TEXT).unwrap();
        for s in samples() {
            let kind = s.kind().unwrap().as_str();
            assert!(schema["properties"].get(kind).is_some(), "no {kind}");
        }
    }
}
