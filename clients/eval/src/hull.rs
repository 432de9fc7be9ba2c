//! Tracking volume as the convex hull of a measured trajectory (seed 002,
//! section 7.6: "the convex volumes around the trajectories were
//! calculated", 10.22 m³ against 27.02 m³).
//!
//! The 3-D hull is parry's quickhull (`parry3d-f64`, dimforge: maintained,
//! f64, and `try_convex_hull` reports degenerate input instead of
//! panicking). The volume is the sum of the signed tetrahedra from an inner
//! point to each outward triangle (the divergence theorem).

use parry3d_f64::math::Vector;
use parry3d_f64::transformation::try_convex_hull;
use serde::Serialize;

/// A convex hull.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Hull {
    /// Its corners, metres.
    #[serde(skip)]
    pub vertices: Vec<[f64; 3]>,
    /// Its faces: indices into `vertices`, counter-clockwise seen from
    /// outside.
    #[serde(skip)]
    pub triangles: Vec<[u32; 3]>,
    /// Enclosed volume, cubic metres.
    pub volume_m3: f64,
    /// Surface area, square metres.
    pub area_m2: f64,
    /// Points the hull was computed from.
    pub points: usize,
    /// Corners of the hull.
    pub corners: usize,
    /// Smallest corner of the axis-aligned bounding box, metres.
    pub min_m: [f64; 3],
    /// Largest corner of the axis-aligned bounding box, metres.
    pub max_m: [f64; 3],
}

/// Why a hull cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HullError {
    /// Fewer than four points.
    #[error("{found} points are too few for a volume: at least 4 are needed")]
    TooFew {
        /// How many there were.
        found: usize,
    },
    /// A coordinate is not finite.
    #[error("point {index} has a coordinate that is not finite")]
    NotFinite {
        /// Which.
        index: usize,
    },
    /// The points lie on a plane or a line (or the hull failed otherwise).
    #[error(
        "the points span no volume (they lie on a line or a plane, or the target never moved): {detail}"
    )]
    Degenerate {
        /// What the hull algorithm said.
        detail: String,
    },
}

/// The convex hull of `points`.
pub fn convex_hull(points: &[[f64; 3]]) -> Result<Hull, HullError> {
    if let Some(index) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(HullError::NotFinite { index });
    }
    if points.len() < 4 {
        return Err(HullError::TooFew {
            found: points.len(),
        });
    }
    let pts: Vec<Vector> = points
        .iter()
        .map(|p| Vector::new(p[0], p[1], p[2]))
        .collect();
    let (verts, tris) = try_convex_hull(&pts).map_err(|e| HullError::Degenerate {
        detail: format!("{e:?}"),
    })?;
    if verts.len() < 4 || tris.len() < 4 {
        return Err(HullError::Degenerate {
            detail: format!("{} corners, {} faces", verts.len(), tris.len()),
        });
    }
    let vertices: Vec<[f64; 3]> = verts.iter().map(|v| [v.x, v.y, v.z]).collect();
    let centre = verts.iter().fold(Vector::ZERO, |a, v| a + *v) / verts.len() as f64;
    let mut volume: f64 = 0.0;
    let mut area: f64 = 0.0;
    for t in &tris {
        let [a, b, c] = t.map(|i| verts[i as usize]);
        volume += (a - centre).dot((b - centre).cross(c - centre)) / 6.0;
        area += (b - a).cross(c - a).length() / 2.0;
    }
    let mut min_m = [f64::INFINITY; 3];
    let mut max_m = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            min_m[k] = min_m[k].min(p[k]);
            max_m[k] = max_m[k].max(p[k]);
        }
    }
    if volume.abs() <= f64::EPSILON {
        return Err(HullError::Degenerate {
            detail: "zero volume".into(),
        });
    }
    Ok(Hull {
        corners: vertices.len(),
        vertices,
        triangles: tris,
        volume_m3: volume.abs(),
        area_m2: area,
        points: points.len(),
        min_m,
        max_m,
    })
}

/// The 2-D convex hull of `points` (Andrew's monotone chain), counter-
/// clockwise, for drawing the outline of a projected 3-D hull: the
/// projection of a convex body is the hull of its projected corners.
pub fn outline_2d(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = points
        .iter()
        .copied()
        .filter(|q| q[0].is_finite() && q[1].is_finite())
        .collect();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    #[test]
    fn the_hull_of_a_box_has_the_box_volume() {
        // A trajectory filling a 0.4 × 0.3 × 0.3 m box (seed 001's workspace),
        // its corners visited, plus points inside.
        let (lx, ly, lz) = (0.4, 0.3, 0.3);
        let mut rng = StdRng::seed_from_u64(3);
        let mut pts = Vec::new();
        for i in 0..8 {
            pts.push([
                if i & 1 == 0 { 0.0 } else { lx },
                if i & 2 == 0 { 0.0 } else { ly },
                if i & 4 == 0 { 0.0 } else { lz },
            ]);
        }
        for _ in 0..5000 {
            pts.push([
                rng.random::<f64>() * lx,
                rng.random::<f64>() * ly,
                rng.random::<f64>() * lz,
            ]);
        }
        let h = convex_hull(&pts).unwrap();
        assert!(
            (h.volume_m3 - lx * ly * lz).abs() < 1e-12,
            "{}",
            h.volume_m3
        );
        let area = 2.0 * (lx * ly + ly * lz + lx * lz);
        assert!((h.area_m2 - area).abs() < 1e-12, "{}", h.area_m2);
        assert_eq!(h.max_m, [lx, ly, lz]);
    }

    #[test]
    fn the_hull_of_points_on_a_sphere_approaches_the_ball() {
        let mut rng = StdRng::seed_from_u64(4);
        let r = 1.5;
        let pts: Vec<[f64; 3]> = (0..20_000)
            .map(|_| {
                let v = nalgebra::Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                )
                .normalize()
                    * r;
                [v.x + 3.0, v.y, v.z]
            })
            .collect();
        let h = convex_hull(&pts).unwrap();
        let ball = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
        // Inscribed polyhedron: a little smaller than the ball.
        assert!(
            h.volume_m3 < ball && h.volume_m3 > 0.99 * ball,
            "{} vs {ball}",
            h.volume_m3
        );
    }

    #[test]
    fn flat_and_short_inputs_are_refused() {
        assert!(matches!(
            convex_hull(&[[0.0; 3]; 3]),
            Err(HullError::TooFew { found: 3 })
        ));
        let flat: Vec<[f64; 3]> = (0..100)
            .map(|i| [(i % 10) as f64, (i / 10) as f64, 0.0])
            .collect();
        assert!(matches!(
            convex_hull(&flat),
            Err(HullError::Degenerate { .. })
        ));
        let still = vec![[0.1, 0.2, 0.3]; 50];
        assert!(convex_hull(&still).is_err());
        let mut bad = flat.clone();
        bad[7][2] = f64::NAN;
        assert_eq!(convex_hull(&bad), Err(HullError::NotFinite { index: 7 }));
    }

    #[test]
    fn outline_of_a_square_with_inner_points() {
        let mut pts = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        pts.extend([[0.5, 0.5], [0.2, 0.7], [0.5, 0.0]]);
        let o = outline_2d(&pts);
        assert_eq!(o, vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]);
    }
}
