//! The known point of registration by example (seed 000) and the matrix `K`
//! that moves the display origin to it; lengths with units for the CLI.
//!
//! The paper holds the tracker one foot in front of the screen centre with a
//! ruler and adds the distance from the tracker's housing edge (which
//! touches the ruler's end) to the sensor's origin (eq. 6: `z = 1 + 0.021`
//! ft). [`KnownPoint`] describes exactly that, in metres, display frame
//! (origin at the screen centre, x right, y up, z out of the screen).

use std::str::FromStr;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::util;

/// One foot in metres: the paper's ruler.
pub const FOOT_M: f64 = 0.3048;
/// One inch in metres.
pub const INCH_M: f64 = 0.0254;

/// Where a sensor is held during a capture, in display coordinates.
///
/// `K = Trans(point_in_display_m) · Rot(display_from_sensor_rotation) ·
/// Trans(edge_to_origin_m)`: the ruler marks a point, the sensor's housing
/// edge touches it, and the sensor's own origin lies `edge_to_origin_m`
/// further on, measured in the sensor's axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnownPoint {
    /// The point the ruler marks, display coordinates, metres. Default
    /// `(0, 0, 0.3048)`: one foot in front of the screen centre.
    pub point_in_display_m: Vector3<f64>,
    /// From the point of the housing that touches the ruler's end to the
    /// sensor's origin, in the sensor's axes, metres. Default zero; the
    /// paper's Fastrak sensor has a quarter inch along +z (see
    /// [`KnownPoint::with_edge_to_origin_m`]). Measure it for your sensor.
    pub edge_to_origin_m: Vector3<f64>,
    /// Orientation of the sensor's axes in display axes while it is held
    /// there. Identity (the default) is the paper's case: sensor axes
    /// aligned with the display's, `K` a pure translation.
    pub display_from_sensor_rotation: UnitQuaternion<f64>,
}

impl Default for KnownPoint {
    fn default() -> Self {
        Self::in_front_of_centre(FOOT_M)
    }
}

/// Why a known point cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KnownPointError {
    /// A coordinate or the rotation is NaN or infinite, or the rotation is
    /// not a unit quaternion: fix the known-point settings.
    #[error("the known point has NaN, infinite or non-unit values; check its settings")]
    NotFinite,
}

impl KnownPoint {
    /// The sensor aligned with the display, `distance_m` in front of the
    /// screen centre (along +z), no edge offset.
    pub fn in_front_of_centre(distance_m: f64) -> Self {
        Self {
            point_in_display_m: Vector3::new(0.0, 0.0, distance_m),
            edge_to_origin_m: Vector3::zeros(),
            display_from_sensor_rotation: UnitQuaternion::identity(),
        }
    }

    /// The sensor aligned with the display at an arbitrary marked point.
    pub fn at(point_in_display_m: Vector3<f64>) -> Self {
        Self {
            point_in_display_m,
            ..Self::in_front_of_centre(0.0)
        }
    }

    /// The same point with the sensor's origin `along_z_m` beyond the
    /// housing edge, along the sensor's +z (the paper's case: the sensor
    /// faces the screen with its back edge on the ruler's end).
    pub fn with_edge_to_origin_m(self, along_z_m: f64) -> Self {
        Self {
            edge_to_origin_m: Vector3::new(0.0, 0.0, along_z_m),
            ..self
        }
    }

    /// The paper's example (eq. 6): one foot in front of the screen centre
    /// plus a quarter inch from the housing edge to the sensor's centre.
    pub fn paper_example() -> Self {
        Self::in_front_of_centre(FOOT_M).with_edge_to_origin_m(0.25 * INCH_M)
    }

    /// `K`: the pose of the sensor in display coordinates when it is held
    /// at the known point (`display_from_sensor` at the capture).
    pub fn display_from_sensor(&self) -> Result<Isometry3<f64>, KnownPointError> {
        if !util::vector_ok(&self.point_in_display_m)
            || !util::vector_ok(&self.edge_to_origin_m)
            || !util::rotation_ok(&self.display_from_sensor_rotation)
        {
            return Err(KnownPointError::NotFinite);
        }
        let r = self.display_from_sensor_rotation;
        let t = self.point_in_display_m + r * self.edge_to_origin_m;
        Ok(Isometry3::from_parts(Translation3::from(t), r))
    }

    /// Where the sensor's origin is, display coordinates (the translation
    /// of `K`).
    pub fn sensor_origin_in_display_m(&self) -> Result<Point3<f64>, KnownPointError> {
        Ok(Point3::from(self.display_from_sensor()?.translation.vector))
    }

    /// True when `K` is a pure translation (sensor axes aligned with the
    /// display), the case in which eq. 9 and eq. 21 of the paper hold.
    pub fn is_translation(&self) -> bool {
        self.display_from_sensor_rotation.angle() == 0.0
    }
}

/// Why a length given on the command line was not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LengthError {
    /// Nothing was given.
    #[error("no length given; write e.g. 0.3048, 30.48cm, 304.8mm, 12in or 1ft")]
    Empty,
    /// The number part is not a number.
    #[error("{text:?} is not a length; write e.g. 0.3048, 30.48cm, 304.8mm, 12in or 1ft")]
    NotANumber {
        /// What was given.
        text: String,
    },
    /// The unit is not one this parser knows.
    #[error("unknown unit {unit:?}; use m, cm, mm, in or ft (no unit means metres)")]
    UnknownUnit {
        /// The unit given.
        unit: String,
    },
    /// The number overflows or is not finite.
    #[error("{text:?} is not a finite length")]
    NotFinite {
        /// What was given.
        text: String,
    },
}

/// Parses a length with an explicit unit into metres: `"0.3048"` (no unit:
/// metres), `"0.3048m"`, `"30.48cm"`, `"304.8mm"`, `"12in"`, `"1ft"`;
/// spaces between number and unit are allowed, signs too (offsets can be
/// negative). Unit words: `m`, `cm`, `mm`, `in`/`inch`/`inches`/`"`,
/// `ft`/`foot`/`feet`/`'`.
pub fn parse_length_m(text: &str) -> Result<f64, LengthError> {
    let s = text.trim();
    if s.is_empty() {
        return Err(LengthError::Empty);
    }
    let split = s
        .char_indices()
        .rev()
        .take_while(|(_, c)| c.is_ascii_alphabetic() || *c == '"' || *c == '\'')
        .last()
        .map_or(s.len(), |(i, _)| i);
    let (number, unit) = s.split_at(split);
    let number = number.trim_end();
    let per_unit_m = match unit.to_ascii_lowercase().as_str() {
        "" | "m" => 1.0,
        "cm" => 0.01,
        "mm" => 0.001,
        "in" | "inch" | "inches" | "\"" => INCH_M,
        "ft" | "foot" | "feet" | "'" => FOOT_M,
        _ => {
            return Err(LengthError::UnknownUnit {
                unit: unit.to_owned(),
            });
        }
    };
    let value: f64 = number.parse().map_err(|_| LengthError::NotANumber {
        text: text.to_owned(),
    })?;
    let metres = value * per_unit_m;
    if !metres.is_finite() {
        return Err(LengthError::NotFinite {
            text: text.to_owned(),
        });
    }
    Ok(metres)
}

/// A length in metres that parses from text with units (see
/// [`parse_length_m`]); usable directly as a `clap` value type.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct Length {
    /// The length, metres.
    pub metres: f64,
}

impl FromStr for Length {
    type Err = LengthError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        parse_length_m(s).map(|metres| Self { metres })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_with_units() {
        for (text, m) in [
            ("0.3048", 0.3048),
            ("0.3048m", 0.3048),
            ("30.48cm", 0.3048),
            ("304.8mm", 0.3048),
            ("12in", 0.3048),
            ("1ft", 0.3048),
            (" 1 ft ", 0.3048),
            ("12\"", 0.3048),
            ("1'", 0.3048),
            ("0.25in", 0.00635),
            ("-5mm", -0.005),
            ("3e-1m", 0.3),
            ("2FT", 0.6096),
        ] {
            let got = parse_length_m(text).unwrap();
            assert!((got - m).abs() < 1e-12, "{text}: {got} != {m}");
        }
        assert_eq!("12in".parse::<Length>().unwrap().metres, 12.0 * INCH_M);
    }

    #[test]
    fn bad_lengths_say_why() {
        assert_eq!(parse_length_m("  "), Err(LengthError::Empty));
        assert!(matches!(
            parse_length_m("12yd"),
            Err(LengthError::UnknownUnit { unit }) if unit == "yd"
        ));
        assert!(matches!(
            parse_length_m("1ft2in"),
            Err(LengthError::NotANumber { .. })
        ));
        assert!(matches!(
            parse_length_m("cm"),
            Err(LengthError::NotANumber { .. })
        ));
        assert!(matches!(
            parse_length_m("abc"),
            Err(LengthError::UnknownUnit { .. })
        ));
        assert!(matches!(
            parse_length_m("nan"),
            Err(LengthError::UnknownUnit { .. })
        ));
        assert!(matches!(
            parse_length_m("1e400mm"),
            Err(LengthError::NotFinite { .. })
        ));
        let msg = parse_length_m("12yd").unwrap_err().to_string();
        assert!(msg.contains("mm"), "{msg}");
    }

    #[test]
    fn paper_eq_6() {
        // In feet the paper's K has z = 1 + 0.021 (a quarter inch is 0.0208 ft).
        let k = KnownPoint::paper_example().display_from_sensor().unwrap();
        let z_ft = k.translation.z / FOOT_M;
        assert!((z_ft - (1.0 + 0.25 / 12.0)).abs() < 1e-12);
        assert!((z_ft - 1.021).abs() < 0.001);
        assert_eq!(k.translation.x, 0.0);
        assert_eq!(k.translation.y, 0.0);
        assert_eq!(k.rotation, UnitQuaternion::identity());
        assert!(KnownPoint::paper_example().is_translation());
    }

    #[test]
    fn default_is_one_foot_in_front_of_the_centre() {
        let k = KnownPoint::default().display_from_sensor().unwrap();
        assert_eq!(k.translation.vector, Vector3::new(0.0, 0.0, 0.3048));
    }

    #[test]
    fn edge_offset_follows_the_sensor_axes() {
        // Sensor turned 90° about y: its +z points along display +x.
        let kp = KnownPoint {
            display_from_sensor_rotation: UnitQuaternion::from_euler_angles(
                0.0,
                std::f64::consts::FRAC_PI_2,
                0.0,
            ),
            ..KnownPoint::default().with_edge_to_origin_m(0.01)
        };
        let o = kp.sensor_origin_in_display_m().unwrap();
        assert!((o - Point3::new(0.01, 0.0, 0.3048)).norm() < 1e-12, "{o}");
        assert!(!kp.is_translation());
    }

    #[test]
    fn nan_known_point_is_refused() {
        let kp = KnownPoint::in_front_of_centre(f64::NAN);
        assert_eq!(kp.display_from_sensor(), Err(KnownPointError::NotFinite));
    }
}
