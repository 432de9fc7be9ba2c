//! Solves per second, and the cost of a solve against the 8.33 ms a sweep
//! lasts at 3600 rpm (a pose is due after every sweep).
//!
//! `cargo bench -p trackbus_lighthouse --bench solve`
//!
//! The angle sets come from the simulated base station (the body on a
//! figure-eight 2 m away, 20 ns jitter), so the solver sees what it sees
//! live. Measured in the same run as a baseline: parsing and assembling the
//! frames of one sweep (the driver's work per sweep besides solving).

use std::hint::black_box;
use std::time::Instant;

use trackbus_lighthouse::angles::SweepConvention;
use trackbus_lighthouse::solve::{Layout, Observation, Solver};
use trackbus_lighthouse::station::{self, StationModel};
use trackbus_lighthouse::sweep::{Angles, Assembler};
use trackbus_lighthouse::wire::Parser;
use trackbus_support::lab::lighthouse::{
    LighthouseOptions, LighthouseSim, LighthouseSource, Photodiode, UpdateMode,
};

fn ring(n: usize) -> Vec<Photodiode> {
    (0..n)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / n as f64;
            Photodiode {
                position_m: [
                    0.05 * a.cos(),
                    0.05 * a.sin(),
                    if i % 2 == 0 { 0.0 } else { 0.01 },
                ],
                normal: Some([0.0, 0.0, 1.0]),
            }
        })
        .collect()
}

fn main() {
    let options = LighthouseOptions {
        source: LighthouseSource::Sim,
        ..LighthouseOptions::default()
    };
    let conv = SweepConvention::of(&options);
    let sweep_ns = conv.sweep_s() * 1e9;
    println!("sweep period {:.3} ms (3600 rpm)", sweep_ns * 1e-6);
    println!(
        "{:>12} {:>12} {:>14} {:>16} {:>20}",
        "photodiodes", "solves", "solves/s", "ns/solve (p50)", "solve / sweep period"
    );
    for n in [3usize, 4, 8, 16] {
        let pd = ring(n);
        let sim = LighthouseSim {
            seed: 5,
            ..LighthouseSim::default()
        };
        let mut model = StationModel::new(
            &sim,
            &pd,
            conv,
            options.angle_model,
            std::path::Path::new("."),
            5,
        )
        .expect("model");
        // Angle sets of 2000 sweeps.
        let mut asm = Assembler::new(options.tick_hz, &conv);
        let mut angles = Angles::new(conv, UpdateMode::Sweep, 0);
        let mut sets: Vec<(f64, Vec<Observation>)> = Vec::new();
        let mut frame_bytes: Vec<Vec<u8>> = Vec::new();
        for k in 0..2000 {
            let s = model.sweep(k);
            let frames = station::frames(&s, 0, options.tick_hz);
            frame_bytes.push(frames.iter().flat_map(|f| f.encode()).collect());
            for f in &frames {
                if let Some(sw) = asm.push(f)
                    && let Some(d) = angles.push(&sw, options.tick_hz)
                {
                    sets.push((d.t_ticks / options.tick_hz, d.observations));
                }
            }
        }
        let mut solver = Solver::new(Layout::new(&pd), options.angle_model);
        let mut per = Vec::with_capacity(sets.len() * 5);
        let t0 = Instant::now();
        let mut ok = 0;
        for _ in 0..5 {
            solver.forget();
            for (t, obs) in &sets {
                let a = Instant::now();
                if black_box(solver.solve(*t, black_box(obs))).is_ok() {
                    ok += 1;
                }
                per.push(a.elapsed().as_nanos() as f64);
            }
        }
        let total = t0.elapsed().as_secs_f64();
        per.sort_by(f64::total_cmp);
        let p50 = per[per.len() / 2];
        let p99 = per[per.len() * 99 / 100];
        println!(
            "{n:>12} {:>12} {:>14.0} {:>16.0} {:>19.5}  (p99 {:.0} ns, {} of {} solved)",
            per.len(),
            per.len() as f64 / total,
            p50,
            p50 / sweep_ns,
            p99,
            ok,
            per.len()
        );
        if n == 8 {
            // Baseline in the same run: parse and assemble one sweep's frames.
            let mut parser = Parser::new(u64::MAX);
            let mut asm = Assembler::new(options.tick_hz, &conv);
            let mut out = Vec::new();
            let mut per_sweep = Vec::new();
            for b in frame_bytes.iter().cycle().take(10_000) {
                let a = Instant::now();
                out.clear();
                parser.push(black_box(b), 0, &mut out);
                for f in &out {
                    black_box(asm.push(f));
                }
                per_sweep.push(a.elapsed().as_nanos() as f64);
            }
            per_sweep.sort_by(f64::total_cmp);
            let base = per_sweep[per_sweep.len() / 2];
            println!(
                "baseline: parsing + assembling one sweep of 8 photodiodes p50 {base:.0} ns; an 8-photodiode solve costs {:.1}x that",
                p50 / base
            );
        }
    }
}
