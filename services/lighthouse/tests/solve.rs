//! The solver against generated angles and the simulated base station:
//! Newton's method on eq. 10-12 recovers the pose, occlusion is handled,
//! and the choice among the solutions stays on the true one over a
//! trajectory.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use trackbus_lighthouse::angles::{SweepConvention, angles_of, direction};
use trackbus_lighthouse::pipeline::Pipeline;
use trackbus_lighthouse::solve::{Layout, Observation, SolveError, Solver, law_of_cosines, newton};
use trackbus_lighthouse::station::{self, StationModel};
use trackbus_support::lab::lighthouse::{
    AngleModel, LighthouseOptions, LighthouseSim, LighthouseSource, Photodiode, default_photodiodes,
};
use trackbus_support::lab::{Offset, SimSensor, Trajectory};

fn pd(points: &[[f64; 3]]) -> Vec<Photodiode> {
    points
        .iter()
        .map(|&position_m| Photodiode {
            position_m,
            normal: Some([0.0, 0.0, 1.0]),
        })
        .collect()
}

fn triangle() -> Vec<Photodiode> {
    pd(&[[-0.05, -0.03, 0.0], [0.06, -0.02, 0.0], [0.0, 0.05, 0.0]])
}

/// A random pose 0.5 to 4 m in front of the station, the body facing it
/// (its +z within 50° of the direction to the station).
fn random_pose(rng: &mut StdRng) -> Isometry3<f64> {
    let r = rng.random_range(0.5..4.0);
    let az: f64 = rng.random_range(-0.8..0.8);
    let el: f64 = rng.random_range(-0.6..0.6);
    let p = Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()) * r;
    // Body z towards the station, then a random tilt and spin.
    let face = UnitQuaternion::rotation_between(&Vector3::z(), &(-p)).unwrap();
    let tilt = UnitQuaternion::from_euler_angles(
        rng.random_range(-0.6..0.6),
        rng.random_range(-0.6..0.6),
        rng.random_range(-3.1..3.1),
    );
    Isometry3::from_parts(Translation3::from(p), face * tilt)
}

fn observe(model: AngleModel, layout: &[Photodiode], pose: &Isometry3<f64>) -> Vec<Observation> {
    layout
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let q = (pose * Point3::from(Vector3::from(d.position_m))).coords;
            let (h, v) = angles_of(model, &q).unwrap();
            Observation {
                sensor: i,
                h: Some(h),
                v: Some(v),
            }
        })
        .collect()
}

fn err(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

#[test]
fn newton_on_eq_10_12_finds_the_true_ranges() {
    let mut rng = StdRng::seed_from_u64(1);
    let layout = triangle();
    let p: Vec<Vector3<f64>> = layout.iter().map(|d| Vector3::from(d.position_m)).collect();
    let d2 = [
        (p[0] - p[1]).norm_squared(),
        (p[1] - p[2]).norm_squared(),
        (p[0] - p[2]).norm_squared(),
    ];
    let mut worst: f64 = 0.0;
    for model in [AngleModel::Planes, AngleModel::Spherical] {
        for _ in 0..500 {
            let pose = random_pose(&mut rng);
            let obs = observe(model, &layout, &pose);
            let u: Vec<Vector3<f64>> = obs
                .iter()
                .map(|o| direction(model, o.h.unwrap(), o.v.unwrap()).unwrap())
                .collect();
            let c = [u[0].dot(&u[1]), u[1].dot(&u[2]), u[0].dot(&u[2])];
            let truth: Vec<f64> = p
                .iter()
                .map(|q| (pose * Point3::from(*q)).coords.norm())
                .collect();
            let truth = [truth[0], truth[1], truth[2]];
            // The true ranges solve the system.
            let f = law_of_cosines(truth, c, d2);
            assert!(f.iter().all(|x| x.abs() < 1e-12), "{f:?}");
            // Newton from 10 % off converges to them.
            let r = newton(truth.map(|x| x * 1.1), c, d2).unwrap();
            for k in 0..3 {
                worst = worst.max((r[k] - truth[k]).abs());
            }
        }
    }
    assert!(worst < 1e-9, "ranges off by {worst} m");
}

#[test]
fn exact_angles_give_the_pose_back() {
    // Bound measured here: 4 photodiodes, no previous pose, exact angles:
    // position within 1e-9 m, rotation within 1e-9 rad, for 1000 random
    // poses under both angle models. With 3 photodiodes the true pose is
    // always one of the candidates; the nearest to a previous pose 1 cm and
    // 1° off is it.
    let mut rng = StdRng::seed_from_u64(2);
    let four = pd(&[
        [-0.04, -0.04, 0.0],
        [0.04, -0.04, 0.0],
        [0.04, 0.04, 0.0],
        [-0.04, 0.04, 0.01],
    ]);
    let (mut worst_m, mut worst_rad) = (0.0f64, 0.0f64);
    for model in [AngleModel::Planes, AngleModel::Spherical] {
        let mut solver = Solver::new(Layout::new(&four), model);
        solver.memory_s = 0.0;
        for i in 0..500 {
            let pose = random_pose(&mut rng);
            let s = solver
                .solve(i as f64, &observe(model, &four, &pose))
                .unwrap();
            assert_eq!(s.photodiodes, 4);
            assert!(s.refined && !s.ambiguous);
            let (m, r) = err(&s.pose, &pose);
            worst_m = worst_m.max(m);
            worst_rad = worst_rad.max(r);
        }
        let tri = triangle();
        let mut solver = Solver::new(Layout::new(&tri), model);
        for i in 0..500 {
            let pose = random_pose(&mut rng);
            // Prime the memory with a pose 1 cm and 1° away.
            let near = Isometry3::from_parts(
                Translation3::from(pose.translation.vector + Vector3::new(0.01, 0.0, 0.0)),
                UnitQuaternion::from_euler_angles(0.017, 0.0, 0.0) * pose.rotation,
            );
            let t = 10.0 * i as f64;
            solver.set_previous(t, near);
            let s = solver
                .solve(t + 0.008, &observe(model, &tri, &pose))
                .unwrap();
            let (m, r) = err(&s.pose, &pose);
            assert!(
                m < 1e-8 && r < 1e-8,
                "3 photodiodes: {m} m {r} rad off (candidates {})",
                s.candidates
            );
            assert!(!s.ambiguous);
        }
    }
    assert!(
        worst_m < 1e-9 && worst_rad < 1e-9,
        "{worst_m} m, {worst_rad} rad"
    );
}

fn sim_options(photodiodes: Vec<Photodiode>, sim: LighthouseSim) -> LighthouseOptions {
    LighthouseOptions {
        source: LighthouseSource::Sim,
        photodiodes,
        sim: Some(sim),
        ..LighthouseOptions::default()
    }
}

/// Runs the simulated station through the wire format and the pipeline
/// for `sweeps` sweeps; returns (solved, errors, worst position error m,
/// worst rotation error rad, too-few count).
fn run_pipeline(
    o: &LighthouseOptions,
    sweeps: u64,
    mut each: impl FnMut(u64, &mut StationModel),
) -> (usize, Vec<SolveError>, f64, f64) {
    let photodiodes = o.photodiodes.clone();
    let sim = o.sim.clone().unwrap();
    let conv = SweepConvention::of(o);
    let mut model = StationModel::new(
        &sim,
        &photodiodes,
        conv,
        o.angle_model,
        std::path::Path::new("."),
        sim.seed,
    )
    .unwrap();
    let mut p = Pipeline::new(o, Layout::new(&photodiodes));
    let (mut ok, mut errs, mut worst_m, mut worst_rad) = (0, Vec::new(), 0.0f64, 0.0f64);
    for k in 0..sweeps {
        each(k, &mut model);
        let s = model.sweep(k);
        let t_read = (s.t_end_s * 1e9) as u64 + 1_000_000_000;
        for f in station::frames(&s, 0, o.tick_hz) {
            let bytes = f.encode();
            let _ = bytes;
            if let Some(rep) = p.push(&f, t_read) {
                match rep.solve {
                    Some(Ok(solved)) => {
                        let truth = model.station_from_sensor(solved.t_board_nanos as f64 * 1e-9);
                        let (m, r) = err(&solved.solution.pose, &truth);
                        if m > 0.004 && std::env::var("LH_DEBUG").is_ok() {
                            println!(
                                "DIAG k {k} err {m:e} {r:e} {:?} seen {}",
                                solved.solution, rep.seen
                            );
                        }
                        worst_m = worst_m.max(m);
                        worst_rad = worst_rad.max(r);
                        ok += 1;
                    }
                    Some(Err(e)) => errs.push(e),
                    None => {}
                }
            }
        }
    }
    (ok, errs, worst_m, worst_rad)
}

#[test]
fn the_simulated_station_through_the_pipeline_matches_its_truth() {
    // Bound measured here: the default station (2.5 m from the screen),
    // the default four photodiodes on a figure-eight (0.24 m/s at most),
    // 20 ns of timing jitter, a pose per sweep: position within 4 mm and
    // rotation within 1.5° of the truth at the pose's sample time, for 10 s
    // of sweeps (measured: 2.2 mm, 0.56°; most of it is motion — the two
    // angles of a photodiode are 8.3 ms apart and the body moves up to
    // 0.16 m/s). Held still without jitter it is within 10 µm and 0.05°:
    // what is left is the 48 MHz counter (21 ns = 7.9 µrad of sweep).
    let sim = LighthouseSim {
        seed: 3,
        ..LighthouseSim::default()
    };
    let o = sim_options(default_photodiodes(), sim.clone());
    let (ok, errs, m, r) = run_pipeline(&o, 1200, |_, _| {});
    assert!(errs.is_empty(), "{errs:?}");
    assert!(ok >= 1190, "{ok} poses from 1200 sweeps");
    assert!(
        m < 0.004 && r < 1.5f64.to_radians(),
        "{m} m, {} deg",
        r.to_degrees()
    );
    println!(
        "moving, 20 ns jitter: worst {:.3} mm, {:.3} deg",
        m * 1e3,
        r.to_degrees()
    );

    let still = LighthouseSim {
        jitter_ns: 0.0,
        body: SimSensor {
            trajectory: Trajectory::Static,
            ..sim.body.clone()
        },
        ..sim
    };
    let o = sim_options(default_photodiodes(), still);
    let (ok, errs, m, r) = run_pipeline(&o, 200, |_, _| {});
    assert!(errs.is_empty() && ok >= 198, "{ok} {errs:?}");
    assert!(m < 1e-5 && r < 0.05f64.to_radians(), "{m} m, {r} rad");
}

#[test]
fn one_photodiode_of_four_occluded_still_gives_a_pose() {
    let sim = LighthouseSim {
        seed: 4,
        ..LighthouseSim::default()
    };
    let o = sim_options(default_photodiodes(), sim);
    // Photodiode 2 is covered for the second half.
    let (ok, errs, m, _) = run_pipeline(&o, 400, |k, model| model.set_occluded(2, k >= 200));
    assert!(errs.is_empty(), "{errs:?}");
    assert!(ok >= 395, "{ok}");
    assert!(m < 0.004, "{m}");
    // Random occlusion of single photodiodes (10 % per sweep): poses on
    // every sweep where three or more were seen by both sweeps.
    let sim = LighthouseSim {
        seed: 5,
        occlusion: 0.1,
        ..LighthouseSim::default()
    };
    let o = sim_options(default_photodiodes(), sim);
    let (ok, errs, m, _) = run_pipeline(&o, 1200, |_, _| {});
    assert!(ok > 900, "{ok} poses, {} errors", errs.len());
    assert!(
        errs.iter().all(|e| matches!(e, SolveError::TooFew { .. })),
        "{errs:?}"
    );
    assert!(m < 0.004, "{m}");
}

#[test]
fn two_of_three_occluded_is_too_few_and_says_so() {
    let sim = LighthouseSim {
        seed: 6,
        occluded: vec![0, 2],
        ..LighthouseSim::default()
    };
    let o = sim_options(triangle(), sim);
    let (ok, errs, _, _) = run_pipeline(&o, 100, |_, _| {});
    assert_eq!(ok, 0);
    assert!(errs.len() >= 98, "{}", errs.len());
    for e in &errs {
        assert_eq!(*e, SolveError::TooFew { have: 1, need: 3 });
        assert!(
            e.to_string()
                .contains("too few photodiodes: 1 with both sweep angles, 3 needed")
        );
        assert_eq!(
            e.status_bit(),
            trackbus_lighthouse::status::TOO_FEW_PHOTODIODES
        );
    }
}

#[test]
fn the_choice_among_solutions_is_stable_over_a_trajectory() {
    // Three photodiodes: the law-of-cosines system has two solutions in
    // front of the station all along; the previous pose keeps the solver on
    // the true one. 30 s of a figure-eight with 20 ns jitter and 2 %
    // occlusion (the memory bridges single missed sweeps): every pose is
    // within 5 mm of the truth, none on the mirror branch.
    let sim = LighthouseSim {
        seed: 7,
        occlusion: 0.02,
        body: SimSensor {
            trajectory: Trajectory::FigureEight,
            radius_m: 0.2,
            period_s: 5.0,
            ..LighthouseSim::default().body
        },
        station_in_display: Offset {
            translation_m: [0.3, 0.5, 2.0],
            rotation_deg: [0.0, 90.0, 100.0],
        },
        ..LighthouseSim::default()
    };
    let o = sim_options(triangle(), sim);
    let (ok, errs, m, r) = run_pipeline(&o, 3600, |_, _| {});
    assert!(ok > 3000, "{ok} poses, {} errors", errs.len());
    assert!(m < 0.005, "worst {m} m, {} deg", r.to_degrees());
    println!(
        "3 photodiodes over 30 s: worst {:.3} mm, {:.3} deg",
        m * 1e3,
        r.to_degrees()
    );
}

#[test]
fn per_rotation_updates_are_half_as_many() {
    let sim = LighthouseSim {
        seed: 8,
        ..LighthouseSim::default()
    };
    let mut o = sim_options(default_photodiodes(), sim);
    let (per_sweep, _, _, _) = run_pipeline(&o, 240, |_, _| {});
    o.update = trackbus_support::lab::lighthouse::UpdateMode::Rotation;
    let (per_rotation, _, m, _) = run_pipeline(&o, 240, |_, _| {});
    // 240 sweeps = 2 s at 3600 rpm: 239 poses per sweep (120 Hz), 120 per
    // rotation (60 Hz).
    assert_eq!(per_sweep, 239);
    assert_eq!(per_rotation, 120);
    assert!(m < 0.004, "{m}");
}
