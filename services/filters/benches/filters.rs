//! Per-sample cost of the filters against a baseline measured in the same
//! run: one Hamilton quaternion product (the cheapest thing any orientation
//! code does per sample). Prints ns per sample and the ratio.
//!
//! `cargo bench -p trackbus_filters`

use std::hint::black_box;
use std::time::Instant;

use trackbus_filters::generate::{HandMotion, ImuModel, ImuModelConfig, generate};
use trackbus_filters::madgwick::{Madgwick, MadgwickConfig};
use trackbus_filters::quat;
use trackbus_filters::smooth::{OneEuroConfig, PoseSmoother, SmootherConfig};

const N: usize = 200_000;
const ROUNDS: usize = 7;

/// Median over rounds of ns per call of `f` called `N` times.
fn time(mut f: impl FnMut(usize)) -> f64 {
    let mut v: Vec<f64> = (0..ROUNDS)
        .map(|_| {
            let t = Instant::now();
            for i in 0..N {
                f(i);
            }
            t.elapsed().as_nanos() as f64 / N as f64
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[ROUNDS / 2]
}

fn main() {
    let mut model = ImuModel::new(ImuModelConfig::default());
    let samples = generate(&HandMotion::default(), &mut model, 200.0, 60.0);
    let readings: Vec<_> = samples.iter().map(|s| s.sim.reading).collect();
    let truths: Vec<_> = samples.iter().map(|s| s.truth).collect();
    let n = readings.len();

    let mut acc = quat::IDENTITY;
    let base = time(|i| {
        acc = quat::mul(black_box(&acc), black_box(&truths[i % n]));
    });
    black_box(acc);

    let mut rows: Vec<(String, f64)> = Vec::new();
    for (name, config) in [
        ("madgwick MARG", MadgwickConfig::default()),
        (
            "madgwick MARG + zeta",
            MadgwickConfig {
                zeta: 0.01,
                ..MadgwickConfig::default()
            },
        ),
        (
            "madgwick IMU",
            MadgwickConfig {
                use_mag: false,
                ..MadgwickConfig::default()
            },
        ),
    ] {
        let mut f = Madgwick::new(config).expect("valid");
        let ns = time(|i| {
            let _ = f.update_dt(0.005, black_box(&readings[i % n]));
        });
        black_box(f.quaternion());
        rows.push((name.into(), ns));
    }
    for (name, config) in [
        (
            "moving average M=8 (pose)",
            SmootherConfig::MovingAverage { window: 8 },
        ),
        (
            "moving average M=32 (pose)",
            SmootherConfig::MovingAverage { window: 32 },
        ),
        (
            "one-euro (pose)",
            SmootherConfig::OneEuro(OneEuroConfig {
                min_cutoff_hz: 1.0,
                beta: 0.5,
                d_cutoff_hz: 1.0,
                min_cutoff_rot_hz: 1.0,
                beta_rot: 0.5,
            }),
        ),
    ] {
        let mut s = PoseSmoother::new(config).expect("valid");
        let ns = time(|i| {
            let t = i as f64 * 0.005;
            black_box(s.update(t, Some([t.sin(), 0.0, 0.0]), Some(truths[i % n])));
        });
        rows.push((name.into(), ns));
    }
    println!("| per sample | ns | × quaternion product |");
    println!("|---|---:|---:|");
    println!("| quaternion product (baseline) | {base:.1} | 1.0 |");
    for (name, ns) in rows {
        println!("| {name} | {ns:.1} | {:.1} |", ns / base);
    }
}
