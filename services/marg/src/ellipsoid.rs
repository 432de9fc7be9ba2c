//! Magnetometer hard/soft-iron calibration by ellipsoid fitting.
//!
//! Turned through every orientation in a constant field, a magnetometer's
//! readings lie on an ellipsoid: its centre is the hard-iron offset (fields
//! of magnetised parts that turn with the sensor), its shape the soft-iron
//! distortion (nearby iron bending the field) and unequal axis gains. The
//! fit:
//!
//! 1. centre and scale the points (for conditioning);
//! 2. least-squares general quadric `v · [x², y², z², 2yz, 2xz, 2xy, 2x,
//!    2y, 2z, 1] = 0`, `|v| = 1`: the eigenvector of the smallest
//!    eigenvalue of `DᵀD`;
//! 3. the quadric must be an ellipsoid (its 3×3 part definite);
//! 4. centre `c = −A⁻¹b`, and `(m − c)ᵀ M (m − c) = 1` with `M = A / (cᵀAc
//!    − d)`;
//! 5. the field strength `R` is the geometric mean of the radii
//!    (`det(M)^(−1/6)`), and the soft-iron matrix `W = R · M^(1/2)`, the
//!    symmetric square root: `|W (m − c)| = R` on the ellipsoid, and
//!    `det W = 1`, so the calibration only reshapes, never rescales.
//!
//! The residual `|W (m − c)| − R` of every point, and how many of 26
//! directions the corrected readings cover, say whether the recording was
//! good.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};

/// Fewest distinct readings a fit accepts.
pub const MIN_POINTS: usize = 30;

/// Directions the coverage is counted over: the 26 neighbours of a cube
/// cell (faces, edges, corners).
pub const DIRECTIONS: usize = 26;

/// Why no calibration can be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Too few readings.
    #[error(
        "{got} distinct magnetometer readings; a fit needs at least {MIN_POINTS}, from turning the device through every orientation"
    )]
    TooFew {
        /// How many there were.
        got: usize,
    },
    /// The points do not lie on an ellipsoid (turned about one axis only,
    /// or no field).
    #[error(
        "the readings do not lie on an ellipsoid (quadric eigenvalues {eigenvalues:?}): the device was probably turned about one axis only; turn it through every orientation, each face up in turn"
    )]
    NotEllipsoid {
        /// Eigenvalues of the quadric's 3×3 part.
        eigenvalues: [f64; 3],
    },
}

/// A fitted calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// Hard-iron offset, µT.
    pub offset_ut: [f64; 3],
    /// Soft-iron matrix, row-major, symmetric, determinant 1.
    pub matrix: [[f64; 3]; 3],
    /// Local field strength, µT.
    pub field_ut: f64,
    /// RMS of `|W (m − c)| − R`, µT.
    pub residual_rms_ut: f64,
    /// Largest `||W (m − c)| − R|`, µT.
    pub residual_max_ut: f64,
    /// Semi-axes of the raw ellipsoid, µT, smallest first.
    pub radii_ut: [f64; 3],
    /// Of [`DIRECTIONS`] directions, how many the corrected readings reach.
    pub coverage: usize,
    /// Readings used.
    pub samples: usize,
}

impl Fit {
    /// Applies the calibration to a raw reading.
    pub fn apply(&self, m: [f64; 3]) -> [f64; 3] {
        let d = Vector3::new(
            m[0] - self.offset_ut[0],
            m[1] - self.offset_ut[1],
            m[2] - self.offset_ut[2],
        );
        let w = Matrix3::from_fn(|r, c| self.matrix[r][c]);
        let v = w * d;
        [v.x, v.y, v.z]
    }

    /// The TOML table to paste into lab.toml for device `id`.
    pub fn to_toml(&self, id: &str) -> String {
        let m = &self.matrix;
        let row = |r: &[f64; 3]| format!("[{:.6}, {:.6}, {:.6}]", r[0], r[1], r[2]);
        format!(
            "[devices.{id}.marg.mag_calibration]\noffset_ut = [{:.3}, {:.3}, {:.3}]\nmatrix = [{}, {}, {}]\nfield_ut = {:.3}\nresidual_ut = {:.3}\nsamples = {}\n",
            self.offset_ut[0],
            self.offset_ut[1],
            self.offset_ut[2],
            row(&m[0]),
            row(&m[1]),
            row(&m[2]),
            self.field_ut,
            self.residual_rms_ut,
            self.samples
        )
    }
}

/// Fits the ellipsoid through `points` (µT).
pub fn fit(points: &[[f64; 3]]) -> Result<Fit, FitError> {
    let n = points.len();
    if n < MIN_POINTS {
        return Err(FitError::TooFew { got: n });
    }
    let nf = n as f64;
    let mean = points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
        / nf;
    let scale = (points
        .iter()
        .map(|p| (Vector3::from(*p) - mean).norm_squared())
        .sum::<f64>()
        / nf)
        .sqrt()
        .max(f64::MIN_POSITIVE);
    let mut dtd = SMatrix::<f64, 10, 10>::zeros();
    for p in points {
        let q = (Vector3::from(*p) - mean) / scale;
        let (x, y, z) = (q.x, q.y, q.z);
        let row = SMatrix::<f64, 10, 1>::from_column_slice(&[
            x * x,
            y * y,
            z * z,
            2.0 * y * z,
            2.0 * x * z,
            2.0 * x * y,
            2.0 * x,
            2.0 * y,
            2.0 * z,
            1.0,
        ]);
        dtd += row * row.transpose();
    }
    let eig = SymmetricEigen::new(dtd);
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .fold(
            (0, f64::INFINITY),
            |best, (i, v)| {
                if *v < best.1 { (i, *v) } else { best }
            },
        );
    let mut v = eig.eigenvectors.column(k).into_owned();
    let mut a = Matrix3::new(v[0], v[5], v[4], v[5], v[1], v[3], v[4], v[3], v[2]);
    let ev = SymmetricEigen::new(a).eigenvalues;
    let ev = [ev[0], ev[1], ev[2]];
    let not = FitError::NotEllipsoid { eigenvalues: ev };
    if ev.iter().all(|e| *e < 0.0) {
        v = -v;
        a = -a;
    } else if !ev.iter().all(|e| *e > 0.0) {
        return Err(not);
    }
    // Tiny eigenvalues against the largest: a cylinder, not an ellipsoid.
    let aev = SymmetricEigen::new(a).eigenvalues;
    let (lo, hi) = aev.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), e| {
        (lo.min(*e), hi.max(*e))
    });
    if lo < 1e-3 * hi {
        return Err(not);
    }
    let b = Vector3::new(v[6], v[7], v[8]);
    let d = v[9];
    let Some(a_inv) = a.try_inverse() else {
        return Err(not);
    };
    let cq = -(a_inv * b);
    let kq = (cq.transpose() * a * cq)[0] - d;
    if kq.is_nan() || kq <= 0.0 {
        return Err(not);
    }
    let centre = mean + cq * scale;
    let m = a / (kq * scale * scale);
    let me = SymmetricEigen::new(m);
    if me.eigenvalues.iter().any(|e| e.is_nan() || *e <= 0.0) {
        return Err(not);
    }
    let mut radii = [0.0; 3];
    for (r, e) in radii.iter_mut().zip(me.eigenvalues.iter()) {
        *r = 1.0 / e.sqrt();
    }
    radii.sort_by(f64::total_cmp);
    let field = (radii[0] * radii[1] * radii[2]).cbrt();
    let sqrt_m = me.eigenvectors
        * Matrix3::from_diagonal(&me.eigenvalues.map(f64::sqrt))
        * me.eigenvectors.transpose();
    let w = sqrt_m * field;
    let mut bins = [0usize; DIRECTIONS];
    let dirs = directions();
    let (mut ss, mut worst) = (0.0, 0.0f64);
    for p in points {
        let c = w * (Vector3::from(*p) - centre);
        let r = c.norm() - field;
        ss += r * r;
        worst = worst.max(r.abs());
        if let Some(u) = c.try_normalize(1e-12) {
            let best = dirs
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.dot(&u).total_cmp(&y.1.dot(&u)))
                .map(|(i, _)| i)
                .unwrap_or(0);
            bins[best] += 1;
        }
    }
    // A direction counts when it holds a fair share of the readings.
    let need = (n / (4 * DIRECTIONS)).max(1);
    let coverage = bins.iter().filter(|b| **b >= need).count();
    let mut matrix = [[0.0; 3]; 3];
    for (r, row) in matrix.iter_mut().enumerate() {
        for (c, x) in row.iter_mut().enumerate() {
            // Symmetrise exactly: the printed matrix is symmetric.
            *x = 0.5 * (w[(r, c)] + w[(c, r)]);
        }
    }
    Ok(Fit {
        offset_ut: [centre.x, centre.y, centre.z],
        matrix,
        field_ut: field,
        residual_rms_ut: (ss / nf).sqrt(),
        residual_max_ut: worst,
        radii_ut: radii,
        coverage,
        samples: n,
    })
}

/// The 26 unit directions (a, b, c) ∈ {−1, 0, 1}³ \ {0}, normalised.
fn directions() -> Vec<Vector3<f64>> {
    let mut v = Vec::with_capacity(DIRECTIONS);
    for a in -1i32..=1 {
        for b in -1i32..=1 {
            for c in -1i32..=1 {
                if (a, b, c) != (0, 0, 0) {
                    v.push(Vector3::new(f64::from(a), f64::from(b), f64::from(c)).normalize());
                }
            }
        }
    }
    v
}

/// How many of the [`DIRECTIONS`] directions unit vectors `u` reach (at
/// least `need` each): a progress figure while recording.
pub fn coverage_of(dirs_seen: &[[f64; 3]], need: usize) -> usize {
    let dirs = directions();
    let mut bins = [0usize; DIRECTIONS];
    for u in dirs_seen {
        let Some(u) = Vector3::from(*u).try_normalize(1e-12) else {
            continue;
        };
        let best = dirs
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.dot(&u).total_cmp(&y.1.dot(&u)))
            .map(|(i, _)| i)
            .unwrap_or(0);
        bins[best] += 1;
    }
    bins.iter().filter(|b| **b >= need.max(1)).count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal, UnitSphere};

    /// Readings of a field of `r` µT seen through soft iron `s` and hard
    /// iron `o`, with Gaussian noise `sigma`, in `n` random orientations.
    fn synthetic(
        n: usize,
        r: f64,
        s: Matrix3<f64>,
        o: Vector3<f64>,
        sigma: f64,
        seed: u64,
    ) -> Vec<[f64; 3]> {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        (0..n)
            .map(|_| {
                let u: [f64; 3] = UnitSphere.sample(&mut rng);
                let m = s * (Vector3::from(u) * r)
                    + o
                    + Vector3::new(
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                    );
                [m.x, m.y, m.z]
            })
            .collect()
    }

    fn soft() -> Matrix3<f64> {
        Matrix3::new(1.10, 0.05, -0.02, 0.05, 0.93, 0.04, -0.02, 0.04, 1.02)
    }

    #[test]
    fn known_hard_and_soft_iron_are_recovered() {
        let (r, o) = (48.0, Vector3::new(12.0, -30.0, 45.0));
        let s = soft();
        let pts = synthetic(3000, r, s, o, 0.3, 7);
        let f = fit(&pts).unwrap();
        let det_cbrt = s.determinant().cbrt();
        for (got, want) in f.offset_ut.iter().zip(o.iter()) {
            assert!((got - want).abs() < 0.1, "offset {:?}", f.offset_ut);
        }
        assert!(
            (f.field_ut - r * det_cbrt).abs() < 0.1,
            "field {}",
            f.field_ut
        );
        // W undoes S up to its overall scale.
        let w = Matrix3::from_fn(|i, j| f.matrix[i][j]);
        let e = (w * s / det_cbrt - Matrix3::identity()).abs().max();
        assert!(e < 0.005, "W·S/det^(1/3) − I: {e}");
        assert!((w.determinant() - 1.0).abs() < 1e-9);
        assert!(
            f.residual_rms_ut > 0.2 && f.residual_rms_ut < 0.4,
            "{}",
            f.residual_rms_ut
        );
        assert_eq!(f.coverage, DIRECTIONS);
        // Corrected readings have the same norm.
        for p in pts.iter().take(50) {
            let c = f.apply(*p);
            let norm = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
            assert!((norm - f.field_ut).abs() < 2.0, "{norm}");
        }
    }

    #[test]
    fn a_sphere_gives_the_identity() {
        let pts = synthetic(500, 50.0, Matrix3::identity(), Vector3::zeros(), 0.0, 1);
        let f = fit(&pts).unwrap();
        let w = Matrix3::from_fn(|i, j| f.matrix[i][j]);
        assert!((w - Matrix3::identity()).abs().max() < 1e-9, "{w}");
        assert!(f.offset_ut.iter().all(|c| c.abs() < 1e-9));
        assert!((f.field_ut - 50.0).abs() < 1e-9);
        assert!(f.residual_rms_ut < 1e-9);
    }

    #[test]
    fn turning_about_one_axis_is_refused() {
        let mut rng = StdRng::seed_from_u64(3);
        let pts: Vec<[f64; 3]> = (0..500)
            .map(|_| {
                let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                [
                    20.0 * a.cos() + 5.0,
                    20.0 * a.sin() - 3.0,
                    -40.0 + rng.random_range(-0.1..0.1),
                ]
            })
            .collect();
        let e = fit(&pts).unwrap_err();
        assert!(matches!(e, FitError::NotEllipsoid { .. }), "{e}");
        assert!(e.to_string().contains("every orientation"));
    }

    #[test]
    fn a_half_turned_recording_has_low_coverage() {
        // Only the upper hemisphere of orientations.
        let pts: Vec<[f64; 3]> = synthetic(2000, 48.0, soft(), Vector3::new(5.0, 5.0, 5.0), 0.2, 9)
            .into_iter()
            .filter(|p| p[2] > 5.0)
            .collect();
        let f = fit(&pts).unwrap();
        assert!(f.coverage < 20, "{}", f.coverage);
    }

    #[test]
    fn too_few_readings_are_refused() {
        assert_eq!(fit(&[[1.0, 2.0, 3.0]; 5]), Err(FitError::TooFew { got: 5 }));
    }

    #[test]
    fn the_toml_snippet_parses_as_options() {
        let pts = synthetic(1000, 48.0, soft(), Vector3::new(1.0, 2.0, 3.0), 0.1, 2);
        let f = fit(&pts).unwrap();
        let text = f.to_toml("imu");
        let lab = format!(
            "[devices.imu]\ndriver = \"marg\"\n[devices.imu.marg]\nport = \"/dev/ttyACM0\"\n{text}"
        );
        let lab = trackbus_support::Lab::parse(&lab, None).unwrap();
        let c = lab.devices[0]
            .config
            .marg
            .as_ref()
            .unwrap()
            .get_ref()
            .mag_calibration
            .clone()
            .unwrap();
        let (a, b) = (c.apply(pts[0]), f.apply(pts[0]));
        for i in 0..3 {
            assert!((a[i] - b[i]).abs() < 1e-3);
        }
        assert_eq!(c.samples, Some(1000));
    }

    #[test]
    fn coverage_counts_directions() {
        assert_eq!(
            coverage_of(&[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 1.0, 1.0]], 1),
            3
        );
        assert_eq!(coverage_of(&[[0.0, 0.0, 1.0]], 2), 0);
    }
}
