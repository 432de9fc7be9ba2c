//! Madgwick on generated IMU data with a known true orientation: accuracy,
//! bias compensation, the magnetometer dropout. The bounds are those
//! measured here (printed with `--nocapture`) with a margin of about 1.5×;
//! docs/filters.md lists the measured figures.

#![allow(clippy::unwrap_used)]

use trackbus_filters::generate::{
    Generated, HandMotion, ImuModel, ImuModelConfig, RotationProfile, Still, generate,
};
use trackbus_filters::madgwick::{Initial, Madgwick, MadgwickConfig, Update};
use trackbus_filters::quat::{self, angle_between};

const RATE: f64 = 200.0;

fn run(samples: &[Generated], config: MadgwickConfig) -> Vec<[f64; 4]> {
    let mut f = Madgwick::new(config).unwrap();
    samples
        .iter()
        .map(|s| {
            f.update_at(s.t_s, &s.sim.reading).unwrap();
            f.quaternion()
        })
        .collect()
}

/// RMS of the angle between estimate and truth over samples with t ≥ from.
fn rmse_deg(samples: &[Generated], q: &[[f64; 4]], from: f64, to: f64) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for (g, e) in samples.iter().zip(q) {
        if g.t_s >= from && g.t_s < to {
            s += angle_between(&g.truth, e).powi(2);
            n += 1.0;
        }
    }
    (s / n).sqrt().to_degrees()
}

fn cfg(beta: f64, zeta: f64) -> MadgwickConfig {
    MadgwickConfig {
        beta,
        zeta,
        ..MadgwickConfig::default()
    }
}

#[test]
fn marg_rmse_on_a_moving_hand_is_within_the_measured_bound() {
    let mut model = ImuModel::new(ImuModelConfig::default());
    let samples = generate(&HandMotion::default(), &mut model, RATE, 120.0);
    let q = run(&samples, cfg(0.1, 0.0));
    // From identity the filter converges in a few seconds (β = 0.1 rad/s
    // pulls at most 0.1 rad/s): judged after 20 s.
    let rmse = rmse_deg(&samples, &q, 20.0, 120.0);
    println!("MARG beta 0.1, moving hand, 200 Hz: RMSE {rmse:.3} deg");
    assert!(rmse < 0.6, "RMSE {rmse} deg");
    // Still: much better.
    let mut model = ImuModel::new(ImuModelConfig::default());
    let still = generate(
        &Still(quat::from_euler(0.3, -0.2, 2.0)),
        &mut model,
        RATE,
        60.0,
    );
    let q = run(&still, cfg(0.1, 0.0));
    let rmse_still = rmse_deg(&still, &q, 30.0, 60.0);
    println!("MARG beta 0.1, still: RMSE {rmse_still:.3} deg");
    assert!(rmse_still < 0.25, "still RMSE {rmse_still}");
    assert!(rmse_still < rmse);
}

#[test]
fn accel_mag_alignment_removes_the_start_transient() {
    let mut model = ImuModel::new(ImuModelConfig::default());
    let hand = HandMotion {
        base: quat::from_euler(0.5, -0.3, 2.0),
        ..HandMotion::default()
    };
    let samples = generate(&hand, &mut model, RATE, 5.0);
    let from_identity = run(&samples, cfg(0.1, 0.0));
    let aligned = run(
        &samples,
        MadgwickConfig {
            initial: Initial::AccelMag,
            ..cfg(0.1, 0.0)
        },
    );
    let a = rmse_deg(&samples, &from_identity, 0.0, 1.0);
    let b = rmse_deg(&samples, &aligned, 0.0, 1.0);
    println!("first second: from identity {a:.2} deg, aligned {b:.2} deg");
    assert!(b < 0.4, "aligned start {b} deg");
    assert!(a > 5.0 * b, "identity start {a} vs aligned {b}");
}

/// Angle between the true and the estimated "up" seen from the sensor:
/// the tilt error, the part gravity can correct.
fn tilt_error_deg(truth: &[f64; 4], est: &[f64; 4]) -> f64 {
    let up = [0.0, 0.0, 1.0];
    let a = quat::rotate(&quat::conj(truth), &up);
    let b = quat::rotate(&quat::conj(est), &up);
    let d = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0);
    d.acos().to_degrees()
}

fn bias_error_deg_s(f: &Madgwick, truth: &[f64; 3]) -> f64 {
    let b = f.gyro_bias();
    ((b[0] - truth[0]).powi(2) + (b[1] - truth[1]).powi(2) + (b[2] - truth[2]).powi(2))
        .sqrt()
        .to_degrees()
}

#[test]
fn bias_compensation_reduces_drift_measurably() {
    // A gyro bias larger than β can pull back: without ζ the estimate
    // drifts away; with ζ the filter learns the bias and stays put.
    let c = ImuModelConfig {
        gyro_bias_rad_s: [1f64.to_radians(), -1f64.to_radians(), 2f64.to_radians()],
        ..ImuModelConfig::default()
    };
    let truth = quat::from_euler(0.2, 0.1, 0.5);
    let mut model = ImuModel::new(c.clone());
    let samples = generate(&Still(truth), &mut model, RATE, 120.0);
    let beta = 0.01; // 0.57 deg/s of correction against 2.4 deg/s of bias
    let plain = run(&samples, cfg(beta, 0.0));
    let mut f = Madgwick::new(cfg(beta, 0.01)).unwrap();
    let comp: Vec<_> = samples
        .iter()
        .map(|s| {
            f.update_at(s.t_s, &s.sim.reading).unwrap();
            f.quaternion()
        })
        .collect();
    let last = samples.len() - 1;
    let drift_plain = angle_between(&samples[last].truth, &plain[last]).to_degrees();
    let drift_comp = angle_between(&samples[last].truth, &comp[last]).to_degrees();
    let bias_err = bias_error_deg_s(&f, &c.gyro_bias_rad_s);
    println!(
        "MARG, beta {beta}, 2.4 deg/s bias, after 120 s: error zeta 0 {drift_plain:.1} deg, zeta 0.01 {drift_comp:.2} deg; bias estimate off by {bias_err:.3} deg/s"
    );
    assert!(drift_plain > 20.0, "plain drift {drift_plain}");
    assert!(
        drift_comp < 0.1 * drift_plain,
        "{drift_comp} vs {drift_plain}"
    );
    assert!(bias_err < 0.3, "bias estimate off by {bias_err} deg/s");

    // With a β that keeps up, the bias still leaves a steady error that ζ
    // removes.
    let plain = run(&samples, cfg(0.05, 0.0));
    let comp = run(&samples, cfg(0.05, 0.01));
    let e_plain = rmse_deg(&samples, &plain, 60.0, 120.0);
    let e_comp = rmse_deg(&samples, &comp, 60.0, 120.0);
    println!(
        "MARG, beta 0.05, same bias, 60-120 s: RMSE zeta 0 {e_plain:.2} deg, zeta 0.01 {e_comp:.2} deg"
    );
    assert!(e_comp < 0.5 * e_plain, "{e_comp} vs {e_plain}");

    // IMU only: the bias about the vertical is unobservable without a
    // magnetometer (heading drifts either way), but the tilt drift that a
    // small β lets the horizontal bias cause is removed.
    let mut no_mag = samples.clone();
    for s in &mut no_mag {
        s.sim.reading.mag = [0.0; 3];
    }
    let plain = run(&no_mag, cfg(beta, 0.0));
    let comp = run(&no_mag, cfg(beta, 0.01));
    let t_plain = tilt_error_deg(&no_mag[last].truth, &plain[last]);
    let t_comp = tilt_error_deg(&no_mag[last].truth, &comp[last]);
    println!(
        "IMU only, beta {beta}, after 120 s: tilt error zeta 0 {t_plain:.2} deg, zeta 0.01 {t_comp:.2} deg"
    );
    assert!(t_comp < 0.5 * t_plain, "{t_comp} vs {t_plain}");
}

#[test]
fn stable_through_a_magnetometer_dropout() {
    // 10 s without magnetometer in the middle of a moving run: the filter
    // runs IMU updates, heading drifts only a little, and re-converges.
    let c = ImuModelConfig {
        mag_dropouts: vec![(40.0, 50.0)],
        ..ImuModelConfig::default()
    };
    let mut model = ImuModel::new(c);
    let samples = generate(&HandMotion::default(), &mut model, RATE, 90.0);
    let mut f = Madgwick::new(cfg(0.1, 0.0)).unwrap();
    let mut q = Vec::new();
    let mut imu_updates = 0;
    for s in &samples {
        let u = f.update_at(s.t_s, &s.sim.reading).unwrap();
        if s.t_s >= 40.0 && s.t_s < 50.0 {
            assert!(!s.sim.mag_valid);
            imu_updates += usize::from(u == Update::Imu);
        }
        q.push(f.quaternion());
    }
    assert_eq!(imu_updates, 2000, "every dropout sample is an IMU update");
    let before = rmse_deg(&samples, &q, 20.0, 40.0);
    let during = rmse_deg(&samples, &q, 40.0, 50.0);
    let after = rmse_deg(&samples, &q, 60.0, 90.0);
    let worst = samples
        .iter()
        .zip(&q)
        .filter(|(s, _)| s.t_s >= 20.0)
        .map(|(s, e)| angle_between(&s.truth, e).to_degrees())
        .fold(0.0, f64::max);
    println!(
        "dropout 40-50 s: RMSE before {before:.2}, during {during:.2}, after {after:.2} deg; worst {worst:.2} deg"
    );
    assert!(during < 2.1, "during {during}");
    assert!(worst < 3.5, "worst {worst}");
    assert!(
        after < 1.5 * before.max(0.5),
        "after {after} vs before {before}"
    );
}

#[test]
fn ideal_sensor_tracks_to_discretisation_error() {
    // No noise, no bias: what is left is the Euler step of a moving body.
    let mut model = ImuModel::new(ImuModelConfig::ideal());
    let p = HandMotion::default();
    let samples = generate(&p, &mut model, 1000.0, 30.0);
    let q = run(
        &samples,
        MadgwickConfig {
            initial: Initial::AccelMag,
            ..cfg(0.1, 0.0)
        },
    );
    let rmse = rmse_deg(&samples, &q, 0.0, 30.0);
    println!("ideal sensor, 1 kHz: RMSE {rmse:.4} deg");
    assert!(rmse < 0.1, "{rmse}");
    let _ = p.body_rate(0.0);
}
