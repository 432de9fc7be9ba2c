//! The pose of the photodiode body from sweep angles (seed 002 eq. 7-19):
//! the ranges to three photodiodes by Newton's method on the law-of-cosines
//! system (eq. 10-12, the cosines from eq. 13 / 17-19), the pose from the
//! three points, and for more photodiodes a least-squares refinement of the
//! pose on every sweep angle.
//!
//! The law-of-cosines system has several solutions (up to four; two are
//! usually in front of the station). The solver finds them from several
//! starting points and keeps, in this order: those in front of the station
//! whose photodiodes face it, then the one nearest the previous pose (while
//! [`Solver::memory_s`] says it is recent), else the one with the smallest
//! residual on the other photodiodes, else (three photodiodes, no previous
//! pose) the one that faces the station most squarely, flagged ambiguous.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use trackbus_support::lab::lighthouse::{AngleModel, Photodiode};

use crate::angles::{angles_of, direction};

/// The photodiodes of the tracked body.
#[derive(Debug, Clone)]
pub struct Layout {
    points: Vec<Vector3<f64>>,
    normals: Vec<Option<Vector3<f64>>>,
    /// Index triples, largest triangle first.
    triples: Vec<[usize; 3]>,
}

impl Layout {
    /// The layout of `photodiodes` (sensor id `i` is entry `i`).
    pub fn new(photodiodes: &[Photodiode]) -> Self {
        let points: Vec<Vector3<f64>> = photodiodes
            .iter()
            .map(|p| Vector3::from(p.position_m))
            .collect();
        let normals = photodiodes
            .iter()
            .map(|p| p.normal.map(|n| Vector3::from(n).normalize()))
            .collect();
        let n = points.len();
        let mut triples = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    triples.push([a, b, c]);
                }
            }
        }
        let area = |t: &[usize; 3]| {
            (points[t[1]] - points[t[0]])
                .cross(&(points[t[2]] - points[t[0]]))
                .norm()
        };
        triples.sort_by(|x, y| area(y).total_cmp(&area(x)));
        Self {
            points,
            normals,
            triples,
        }
    }

    /// Number of photodiodes.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True without photodiodes.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Position of photodiode `i` in the body frame.
    pub fn point(&self, i: usize) -> Vector3<f64> {
        self.points[i]
    }

    /// Facing direction of photodiode `i`, if known.
    pub fn normal(&self, i: usize) -> Option<Vector3<f64>> {
        self.normals[i]
    }
}

/// The sweep angles of one photodiode: horizontal (axis 0) and vertical
/// (axis 1), radians; either may be missing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Photodiode index (sensor id).
    pub sensor: usize,
    /// Horizontal sweep angle.
    pub h: Option<f64>,
    /// Vertical sweep angle.
    pub v: Option<f64>,
}

/// Why no pose was solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    /// Fewer photodiodes than needed have both angles.
    #[error("too few photodiodes: {have} with both sweep angles, {need} needed")]
    TooFew {
        /// Photodiodes seen by both sweeps.
        have: usize,
        /// Fewest needed.
        need: usize,
    },
    /// A photodiode's angles name no direction in front of the station.
    #[error("photodiode {sensor}: its sweep angles are outside the station's field of view")]
    OutOfView {
        /// The photodiode.
        sensor: usize,
    },
    /// Newton's method found no solution with positive ranges.
    #[error("the law-of-cosines system has no solution in front of the station")]
    NoSolution,
    /// The best solution does not explain the angles.
    #[error(
        "the best pose leaves an RMS sweep-angle residual of {rms_deg:.3}° (more than {max_deg}°)"
    )]
    Residual {
        /// RMS residual, degrees.
        rms_deg: f64,
        /// The limit, degrees.
        max_deg: f64,
    },
}

impl SolveError {
    /// The status bit of [`crate::status`] this error sets.
    pub fn status_bit(&self) -> u32 {
        match self {
            Self::TooFew { .. } => crate::status::TOO_FEW_PHOTODIODES,
            Self::OutOfView { .. } => crate::status::OUT_OF_VIEW,
            Self::NoSolution => crate::status::NO_SOLUTION,
            Self::Residual { .. } => crate::status::RESIDUAL_TOO_HIGH,
        }
    }
}

/// A solved pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// `station_from_body`.
    pub pose: Isometry3<f64>,
    /// Photodiodes with both angles that went into it.
    pub photodiodes: usize,
    /// RMS of the sweep-angle residuals over every angle used, radians.
    pub rms_residual_rad: f64,
    /// Distinct solutions of the three-point system that were in front of
    /// the station and facing it.
    pub candidates: usize,
    /// More than one candidate fit and nothing (previous pose, a fourth
    /// photodiode) told them apart: the pick is a guess.
    pub ambiguous: bool,
    /// The least-squares refinement over more than three photodiodes ran.
    pub refined: bool,
}

/// Eq. 10-12 for ranges `r` (A, B, C), with `c = [cos α_AB, cos α_BC,
/// cos α_AC]` and the squared distances `d2 = [AB², BC², AC²]`.
pub fn law_of_cosines(r: [f64; 3], c: [f64; 3], d2: [f64; 3]) -> [f64; 3] {
    let [a, b, cc] = r;
    [
        a * a + b * b - 2.0 * a * b * c[0] - d2[0],
        b * b + cc * cc - 2.0 * b * cc * c[1] - d2[1],
        a * a + cc * cc - 2.0 * a * cc * c[2] - d2[2],
    ]
}

/// Newton's method on eq. 10-12 from the ranges `r0`; `None` when it does
/// not converge (singular Jacobian, divergence) or ends with a range that is
/// not positive.
pub fn newton(r0: [f64; 3], c: [f64; 3], d2: [f64; 3]) -> Option<[f64; 3]> {
    let scale = d2.iter().copied().fold(0.0, f64::max).max(1e-12);
    let mut r = r0;
    for _ in 0..60 {
        let f = law_of_cosines(r, c, d2);
        let norm_f = f.iter().map(|x| x.abs()).fold(0.0, f64::max);
        if norm_f <= 1e-13 * scale {
            break;
        }
        let [a, b, cc] = r;
        let j = Matrix3::new(
            2.0 * a - 2.0 * b * c[0],
            2.0 * b - 2.0 * a * c[0],
            0.0,
            0.0,
            2.0 * b - 2.0 * cc * c[1],
            2.0 * cc - 2.0 * b * c[1],
            2.0 * a - 2.0 * cc * c[2],
            0.0,
            2.0 * cc - 2.0 * a * c[2],
        );
        let step = j.lu().solve(&Vector3::new(-f[0], -f[1], -f[2]))?;
        // Damped: halve the step until the residual shrinks.
        let mut t = 1.0;
        let mut next = r;
        for _ in 0..20 {
            next = [r[0] + t * step[0], r[1] + t * step[1], r[2] + t * step[2]];
            let nf = law_of_cosines(next, c, d2)
                .iter()
                .map(|x| x.abs())
                .fold(0.0, f64::max);
            if nf < norm_f {
                break;
            }
            t *= 0.5;
        }
        if next.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let moved = (0..3).map(|k| (next[k] - r[k]).abs()).fold(0.0, f64::max);
        r = next;
        if moved <= 1e-15 * r.iter().copied().fold(1.0, f64::max) {
            break;
        }
    }
    let f = law_of_cosines(r, c, d2);
    let ok = f.iter().all(|x| x.abs() <= 1e-9 * scale) && r.iter().all(|x| *x > 0.0);
    ok.then_some(r)
}

/// Rigid transform `q = R·p + t` that best maps `body` points onto
/// `station` points (Kabsch); `None` for fewer than three points or a
/// degenerate (collinear) set.
pub fn kabsch(body: &[Vector3<f64>], station: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    let n = body.len();
    if n < 3 || station.len() != n {
        return None;
    }
    let cb = body.iter().sum::<Vector3<f64>>() / n as f64;
    let cs = station.iter().sum::<Vector3<f64>>() / n as f64;
    let mut h = Matrix3::zeros();
    for (b, s) in body.iter().zip(station) {
        h += (b - cb) * (s - cs).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    s.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if s[1] <= 1e-12 * s[0].max(1e-300) {
        return None;
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cs - rot * cb;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Solves poses from sweep angles for one layout.
#[derive(Debug, Clone)]
pub struct Solver {
    layout: Layout,
    model: AngleModel,
    /// Fewest photodiodes with both angles.
    pub min_photodiodes: usize,
    /// Largest accepted RMS residual, radians.
    pub max_residual_rad: f64,
    /// How long the previous pose guides the choice, seconds.
    pub memory_s: f64,
    previous: Option<(f64, Isometry3<f64>)>,
}

/// One candidate solution.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    pose: Isometry3<f64>,
    rms: f64,
    facing: f64,
}

impl Solver {
    /// A solver for `layout` under `model`.
    pub fn new(layout: Layout, model: AngleModel) -> Self {
        Self {
            layout,
            model,
            min_photodiodes: 3,
            max_residual_rad: 0.5f64.to_radians(),
            memory_s: 0.2,
            previous: None,
        }
    }

    /// The layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Forgets the previous pose (after a gap, a reconnect).
    pub fn forget(&mut self) {
        self.previous = None;
    }

    /// Takes `pose` as the previous pose at `t_s` (seeds the choice among
    /// the solutions, e.g. from another tracker).
    pub fn set_previous(&mut self, t_s: f64, pose: Isometry3<f64>) {
        self.previous = Some((t_s, pose));
    }

    /// The pose from `obs` taken at time `t_s` (any clock, seconds; only
    /// differences matter, for the previous-pose memory). Observations of
    /// photodiodes the layout does not have are ignored.
    pub fn solve(&mut self, t_s: f64, obs: &[Observation]) -> Result<Solution, SolveError> {
        let n = self.layout.len();
        let usable: Vec<Observation> = obs
            .iter()
            .copied()
            .filter(|o| o.sensor < n)
            .filter(|o| o.h.is_some_and(f64::is_finite) || o.v.is_some_and(f64::is_finite))
            .collect();
        // Directions of the photodiodes seen by both sweeps.
        let mut dirs: Vec<Option<Vector3<f64>>> = vec![None; n];
        let mut both = 0;
        for o in &usable {
            if let (Some(h), Some(v)) = (o.h, o.v) {
                let d = direction(self.model, h, v)
                    .ok_or(SolveError::OutOfView { sensor: o.sensor })?;
                if dirs[o.sensor].is_none() {
                    both += 1;
                }
                dirs[o.sensor] = Some(d);
            }
        }
        let need = self.min_photodiodes.max(3);
        if both < need {
            return Err(SolveError::TooFew { have: both, need });
        }
        let Some(tri) = self
            .layout
            .triples
            .iter()
            .find(|t| t.iter().all(|&i| dirs[i].is_some()))
            .copied()
        else {
            return Err(SolveError::TooFew { have: both, need });
        };
        let u = tri.map(|i| dirs[i].unwrap_or_else(Vector3::zeros));
        let p = tri.map(|i| self.layout.point(i));
        // Eq. 13: cos α from the dot products of the unit directions.
        let c = [u[0].dot(&u[1]), u[1].dot(&u[2]), u[0].dot(&u[2])];
        let d2 = [
            (p[0] - p[1]).norm_squared(),
            (p[1] - p[2]).norm_squared(),
            (p[0] - p[2]).norm_squared(),
        ];
        let prior = self
            .previous
            .filter(|(t, _)| (t_s - t).abs() <= self.memory_s)
            .map(|(_, pose)| pose);

        let refine = usable.len() > 3 || usable.iter().any(|o| o.h.is_none() || o.v.is_none());
        // Starting points: the equal-range estimate, each range in turn
        // halved and doubled, and the previous pose's ranges.
        let mut starts: Vec<[f64; 3]> = Vec::with_capacity(8);
        if let Some(pose) = prior {
            starts.push(p.map(|q| (pose * nalgebra::Point3::from(q)).coords.norm()));
        }
        let mut r_eq = 0.0;
        for k in 0..3 {
            r_eq += (d2[k] / (2.0 - 2.0 * c[k]).max(1e-15)).sqrt() / 3.0;
        }
        starts.push([r_eq; 3]);
        for k in 0..3 {
            for f in [0.5, 2.0] {
                let mut s = [r_eq; 3];
                s[k] *= f;
                starts.push(s);
            }
        }
        let mut roots: Vec<[f64; 3]> = Vec::new();
        for s in starts {
            if let Some(r) = newton(s, c, d2)
                && !roots
                    .iter()
                    .any(|q| (0..3).all(|k| (q[k] - r[k]).abs() <= 1e-7 * r[k].max(1.0)))
            {
                roots.push(r);
            }
        }
        if roots.is_empty() {
            return Err(SolveError::NoSolution);
        }
        // The three-point pose of every root, and how well it explains all
        // the angles before any refinement.
        let rough: Vec<(Isometry3<f64>, f64)> = roots
            .iter()
            .filter_map(|r| {
                let q: Vec<Vector3<f64>> = (0..3).map(|k| u[k] * r[k]).collect();
                kabsch(&p, &q).map(|pose| (pose, self.rms(&pose, &usable)))
            })
            .collect();
        let best_rough = rough.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        let mut candidates: Vec<Candidate> = Vec::with_capacity(rough.len());
        for (mut pose, rough_rms) in rough {
            if refine {
                // Refining costs most of a solve: only the roots that are
                // near the best before refinement are worth it.
                if rough_rms > 10.0 * best_rough + 1e-4 {
                    continue;
                }
                pose = self.refine(pose, &usable);
            }
            let rms = self.rms(&pose, &usable);
            // Two starting roots may refine to one pose: keep it once.
            if candidates.iter().any(|c| {
                (c.pose.translation.vector - pose.translation.vector).norm() < 1e-6
                    && c.pose.rotation.angle_to(&pose.rotation) < 1e-6
            }) {
                continue;
            }
            candidates.push(Candidate {
                pose,
                rms,
                facing: self.facing(&pose, &usable),
            });
        }
        // In front of the station and facing it, when the layout knows
        // which way its photodiodes face.
        let facing: Vec<Candidate> = candidates
            .iter()
            .copied()
            .filter(|c| c.facing > 0.0)
            .collect();
        let pool = if facing.is_empty() {
            candidates
        } else {
            facing
        };
        if pool.is_empty() {
            return Err(SolveError::NoSolution);
        }
        let best_rms = pool.iter().map(|c| c.rms).fold(f64::INFINITY, f64::min);
        // NaN (no candidate) fails too.
        if best_rms.is_nan() || best_rms > self.max_residual_rad {
            return Err(SolveError::Residual {
                rms_deg: best_rms.to_degrees(),
                max_deg: self.max_residual_rad.to_degrees(),
            });
        }
        // Candidates that explain the angles about as well as the best
        // (with three photodiodes every solution explains them exactly).
        let tol = best_rms + 1e-7;
        let fitting: Vec<Candidate> = pool
            .iter()
            .copied()
            .filter(|c| c.rms <= self.max_residual_rad && c.rms <= best_rms + tol)
            .collect();
        let (chosen, ambiguous) = match prior {
            Some(prev) => {
                let dist = |c: &Candidate| {
                    (c.pose.translation.vector - prev.translation.vector).norm()
                        + 0.1 * c.pose.rotation.angle_to(&prev.rotation)
                };
                let best = fitting
                    .iter()
                    .min_by(|a, b| dist(a).total_cmp(&dist(b)))
                    .copied();
                (best, false)
            }
            None if fitting.len() > 1 => (
                fitting
                    .iter()
                    .max_by(|a, b| a.facing.total_cmp(&b.facing))
                    .copied(),
                true,
            ),
            None => (fitting.first().copied(), false),
        };
        let chosen = chosen.ok_or(SolveError::NoSolution)?;
        self.previous = Some((t_s, chosen.pose));
        Ok(Solution {
            pose: chosen.pose,
            photodiodes: both,
            rms_residual_rad: chosen.rms,
            candidates: fitting.len(),
            ambiguous,
            refined: refine,
        })
    }

    /// Smallest cosine, over the photodiodes seen, between a photodiode's
    /// normal and the direction to the station; 1 when no normal is known,
    /// −1 for a pose with a photodiode behind the station.
    fn facing(&self, pose: &Isometry3<f64>, obs: &[Observation]) -> f64 {
        let mut worst: f64 = 1.0;
        for o in obs {
            let q = pose * nalgebra::Point3::from(self.layout.point(o.sensor));
            if q.x <= 0.0 && self.model == AngleModel::Planes {
                return -1.0;
            }
            if let Some(n) = self.layout.normal(o.sensor) {
                let n_station = pose.rotation * n;
                let to_station = -q.coords.normalize();
                worst = worst.min(n_station.dot(&to_station));
            }
        }
        worst
    }

    /// Sweep-angle residuals (measured − predicted) of `pose`, appended to `out`.
    fn residuals(&self, pose: &Isometry3<f64>, obs: &[Observation], out: &mut Vec<f64>) {
        out.clear();
        for o in obs {
            let q = (pose * nalgebra::Point3::from(self.layout.point(o.sensor))).coords;
            let predicted = angles_of(self.model, &q);
            for (k, m) in [o.h, o.v].into_iter().enumerate() {
                let Some(m) = m else { continue };
                let r = match predicted {
                    Some(pr) => wrap(m - if k == 0 { pr.0 } else { pr.1 }),
                    None => std::f64::consts::PI,
                };
                out.push(r);
            }
        }
    }

    fn rms(&self, pose: &Isometry3<f64>, obs: &[Observation]) -> f64 {
        let mut r = Vec::with_capacity(2 * obs.len());
        self.residuals(pose, obs, &mut r);
        if r.is_empty() {
            return 0.0;
        }
        (r.iter().map(|x| x * x).sum::<f64>() / r.len() as f64).sqrt()
    }

    /// Levenberg-Marquardt on the six pose parameters, minimising the sweep
    /// angle residuals of every observation.
    fn refine(&self, mut pose: Isometry3<f64>, obs: &[Observation]) -> Isometry3<f64> {
        let mut r0 = Vec::with_capacity(2 * obs.len());
        let mut r1 = Vec::with_capacity(2 * obs.len());
        self.residuals(&pose, obs, &mut r0);
        let m = r0.len();
        if m < 6 {
            return pose;
        }
        let mut cost: f64 = r0.iter().map(|x| x * x).sum();
        let mut lambda = 1e-3;
        let mut jac = nalgebra::DMatrix::<f64>::zeros(m, 6);
        for _ in 0..50 {
            // Numerical Jacobian (central differences) of the residuals
            // with respect to a small rotation and translation.
            for k in 0..6 {
                let e = if k < 3 {
                    1e-7
                } else {
                    1e-7 * pose.translation.vector.norm().max(1.0)
                };
                let plus = perturb(&pose, k, e);
                let minus = perturb(&pose, k, -e);
                self.residuals(&plus, obs, &mut r1);
                let rp = r1.clone();
                self.residuals(&minus, obs, &mut r1);
                for i in 0..m {
                    jac[(i, k)] = (rp[i] - r1[i]) / (2.0 * e);
                }
            }
            let r = nalgebra::DVector::from_column_slice(&r0);
            let jt = jac.transpose();
            let jtj = &jt * &jac;
            let g = &jt * &r;
            let mut improved = false;
            for _ in 0..10 {
                let mut a = jtj.clone();
                for k in 0..6 {
                    a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
                }
                let Some(step) = a.lu().solve(&(-&g)) else {
                    lambda *= 10.0;
                    continue;
                };
                let mut next = pose;
                for k in 0..6 {
                    next = perturb(&next, k, step[k]);
                }
                self.residuals(&next, obs, &mut r1);
                let c: f64 = r1.iter().map(|x| x * x).sum();
                if c < cost {
                    // Go on while the cost still falls by more than a
                    // millionth (noise-free data converges to ~1e-30).
                    let worth = cost - c > 1e-6 * cost && step.norm() > 1e-12;
                    pose = next;
                    cost = c;
                    std::mem::swap(&mut r0, &mut r1);
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = worth;
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                break;
            }
        }
        pose
    }
}

/// `pose` moved by `e` along parameter `k`: 0-2 a rotation about the
/// station's x, y, z; 3-5 a translation along them.
fn perturb(pose: &Isometry3<f64>, k: usize, e: f64) -> Isometry3<f64> {
    let mut v = Vector3::zeros();
    v[k % 3] = e;
    if k < 3 {
        let r = UnitQuaternion::from_scaled_axis(v);
        Isometry3::from_parts(pose.translation, r * pose.rotation)
    } else {
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + v),
            pose.rotation,
        )
    }
}

/// An angle difference brought into (−π, π].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut x = a % t;
    if x > std::f64::consts::PI {
        x -= t;
    } else if x <= -std::f64::consts::PI {
        x += t;
    }
    x
}
