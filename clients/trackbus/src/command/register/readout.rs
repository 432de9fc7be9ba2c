//! What the live readout shows and how results are put in words: how far a
//! pose is from the known pose (per display axis), how the user should move
//! and turn, capture quality, transforms in plain terms.

use nalgebra::{Isometry3, Vector3};
use trackbus_registration::solve::{Capture, CaptureLimits};

/// Below these the pose counts as right (shown as "ok").
pub const GOOD_M: f64 = 0.005;
/// ... and this, degrees.
pub const GOOD_DEG: f64 = 2.0;

/// Moves smaller than this are not worth telling, metres.
const MOVE_SHOWN_M: f64 = 0.001;
/// Turns smaller than this are not worth telling, degrees.
const TURN_SHOWN_DEG: f64 = 0.5;

/// How a pose differs from the known pose, display coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// Angle between each of the pose's axes and the known pose's (x, y, z), degrees.
    pub axis_deg: [f64; 3],
    /// The turn that would align it, as a rotation vector in display axes, degrees.
    pub turn_deg: Vector3<f64>,
    /// From the pose to the known point, display coordinates, metres.
    pub offset_m: Vector3<f64>,
}

impl Alignment {
    /// Distance to the known point, metres.
    pub fn distance_m(&self) -> f64 {
        self.offset_m.norm()
    }

    /// Largest axis angle, degrees.
    pub fn worst_axis_deg(&self) -> f64 {
        self.axis_deg.iter().copied().fold(0.0, f64::max)
    }

    /// True when position and orientation are both close enough.
    pub fn good(&self) -> bool {
        self.distance_m() <= GOOD_M && self.worst_axis_deg() <= GOOD_DEG
    }
}

/// How `pose` (`display_from_x`) differs from `known` (`display_from_x` as it should be).
pub fn alignment(pose: &Isometry3<f64>, known: &Isometry3<f64>) -> Alignment {
    let axes = [Vector3::x(), Vector3::y(), Vector3::z()];
    let axis_deg = axes.map(|a| {
        let got = pose.rotation * a;
        let want = known.rotation * a;
        got.angle(&want).to_degrees()
    });
    let turn = known.rotation * pose.rotation.inverse();
    Alignment {
        axis_deg,
        turn_deg: turn.scaled_axis().map(f64::to_degrees),
        offset_m: known.translation.vector - pose.translation.vector,
    }
}

/// "move 12 mm left, 3 mm up, 5 mm towards the screen" for an offset from
/// the pose to the target (display axes); "in place" when all are tiny.
pub fn describe_move(offset_m: &Vector3<f64>) -> String {
    let words = [
        ("right", "left"),
        ("up", "down"),
        ("towards you", "towards the screen"),
    ];
    let parts: Vec<String> = offset_m
        .iter()
        .zip(words)
        .filter(|(v, _)| v.abs() >= MOVE_SHOWN_M)
        .map(|(v, (pos, neg))| {
            format!(
                "{:.0} mm {}",
                v.abs() * 1e3,
                if *v > 0.0 { pos } else { neg }
            )
        })
        .collect();
    if parts.is_empty() {
        "in place (within 1 mm)".into()
    } else {
        format!("move {}", parts.join(", "))
    }
}

/// "turn 2.1° about x (top towards you), 0.4° about y (right side away)" for a
/// rotation vector in display axes; "aligned" when all are tiny.
pub fn describe_turn(turn_deg: &Vector3<f64>) -> String {
    // Positive about x takes +y (up) towards +z (you); about y takes +x
    // (right) towards -z (the screen); about z takes +x towards +y.
    let words = [
        ("top towards you", "top away from you"),
        ("right side away from you", "right side towards you"),
        ("counter-clockwise", "clockwise"),
    ];
    let parts: Vec<String> = turn_deg
        .iter()
        .zip(["x", "y", "z"])
        .zip(words)
        .filter(|((v, _), _)| v.abs() >= TURN_SHOWN_DEG)
        .map(|((v, axis), (pos, neg))| {
            format!(
                "{:.1}° about {axis} ({})",
                v.abs(),
                if *v > 0.0 { pos } else { neg }
            )
        })
        .collect();
    if parts.is_empty() {
        "aligned (within 0.5°)".into()
    } else {
        format!("turn {}", parts.join(", "))
    }
}

/// `(+1.20, -0.30, +30.48) cm`.
pub fn fmt_cm(v: &Vector3<f64>) -> String {
    format!(
        "({:+.2}, {:+.2}, {:+.2}) cm",
        v.x * 100.0,
        v.y * 100.0,
        v.z * 100.0
    )
}

/// How still a capture was, in words, against its limits.
pub fn describe_capture(c: &Capture, limits: &CaptureLimits) -> String {
    format!(
        "{} samples over {:.2} s; steadiness: RMS {:.2} mm / {:.2}°, largest {:.2} mm / {:.2}° (limits {:.1} mm / {:.1}°)",
        c.samples,
        c.span_s,
        c.std_m * 1e3,
        c.std_deg,
        c.motion_m * 1e3,
        c.motion_deg,
        limits.max_motion_m * 1e3,
        limits.max_motion_deg,
    )
}

/// Where a tracker's origin is and how it is turned, from `M`.
pub fn describe_system(m: &Isometry3<f64>) -> String {
    let t = m.translation.vector;
    format!(
        "the tracker's origin is at {} in display coordinates, its axes turned {:.1}° from the display's",
        fmt_cm(&t),
        m.rotation.angle().to_degrees()
    )
}

/// How two registrations of one system differ where it matters: at the
/// known point `at_m` (distance, metres) and in rotation (degrees).
pub fn difference(old: &Isometry3<f64>, new: &Isometry3<f64>, at_m: &Vector3<f64>) -> (f64, f64) {
    // A point at `at_m` mapped by the new M comes from tracker point
    // new⁻¹·at; the old M sends that elsewhere.
    let p = new.inverse_transform_point(&nalgebra::Point3::from(*at_m));
    let moved = (old * p).coords - at_m;
    (
        moved.norm(),
        old.rotation.angle_to(&new.rotation).to_degrees(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn alignment_says_which_way() {
        let known =
            Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.3), UnitQuaternion::identity());
        // 1 cm right of the point and 3 mm too high, turned 5° about z.
        let pose = Isometry3::from_parts(
            Translation3::new(0.01, 0.003, 0.3),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 5f64.to_radians()),
        );
        let a = alignment(&pose, &known);
        assert!((a.distance_m() - (0.0001f64 + 0.000009).sqrt()).abs() < 1e-12);
        assert!((a.axis_deg[0] - 5.0).abs() < 1e-9);
        assert!((a.axis_deg[1] - 5.0).abs() < 1e-9);
        assert!(a.axis_deg[2] < 1e-9);
        assert!((a.turn_deg.z + 5.0).abs() < 1e-9);
        assert!(!a.good());
        assert_eq!(describe_move(&a.offset_m), "move 10 mm left, 3 mm down");
        assert_eq!(describe_turn(&a.turn_deg), "turn 5.0° about z (clockwise)");
        let same = alignment(&known, &known);
        assert!(same.good());
        assert_eq!(describe_move(&same.offset_m), "in place (within 1 mm)");
        assert_eq!(describe_turn(&same.turn_deg), "aligned (within 0.5°)");
    }

    #[test]
    fn difference_of_registrations_at_the_point() {
        let a = Isometry3::from_parts(Translation3::new(0.1, 0.0, 0.0), UnitQuaternion::identity());
        let b = Isometry3::from_parts(
            Translation3::new(0.102, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let (d, r) = difference(&a, &b, &Vector3::new(0.0, 0.0, 0.3));
        assert!((d - 0.002).abs() < 1e-12);
        assert!(r < 1e-9);
    }
}
