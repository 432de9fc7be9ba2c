//! Per-frame cost of the blob pipeline (threshold, labelling, morphology
//! and centroids) on rendered IR frames at 320×240 and 640×480, one core,
//! against two baselines measured in the same run on the same frame: a
//! plain pass summing every pixel, and a memcpy of the frame.
//!
//! `cargo bench -p trackbus_blob --bench pipeline`

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use trackbus_blob::frame::GrayFrame;
use trackbus_blob::pipeline::{Pipeline, PipelineConfig};
use trackbus_blob::sim::SimCamera;
use trackbus_support::lab::blob::BlobSimOptions;

fn median_ns(mut f: impl FnMut(), reps: usize) -> f64 {
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f();
        v.push(t.elapsed().as_nanos() as f64);
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let reps = 2000;
    println!(
        "| frame | pipeline p50 | sum pass p50 | memcpy p50 | pipeline / sum | pipeline / memcpy | blobs |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (w, h, scale, label) in [
        (320, 240, 1.0, "320×240"),
        (640, 480, 2.0, "640×480"),
        (640, 480, 2.0, "640×480, 3 glare spots"),
    ] {
        let o = BlobSimOptions {
            width: w,
            height: h,
            fx_px: 300.0 * scale,
            fy_px: 300.0 * scale,
            stray: if label.contains("glare") { 1.0 } else { 0.0 },
            ..BlobSimOptions::default()
        };
        let mut cam = SimCamera::new(&o, Path::new("."), 1).expect("camera");
        let mut frame = GrayFrame::default();
        cam.render(0.3, &mut frame);
        if label.contains("glare") {
            // Two more bright reflections.
            cam.render(0.3, &mut frame);
        }
        let mut p = Pipeline::new(PipelineConfig::default());
        let blobs = p.process(&frame).len();
        let mut copy = vec![0u8; frame.data().len()];
        // Interleave the three so machine noise hits them alike.
        let mut pipe = Vec::new();
        let mut sum = Vec::new();
        let mut mcp = Vec::new();
        for _ in 0..5 {
            pipe.push(median_ns(
                || {
                    black_box(p.process(black_box(&frame)).len());
                },
                reps,
            ));
            sum.push(median_ns(
                || {
                    let s: u64 = black_box(frame.data()).iter().map(|&b| u64::from(b)).sum();
                    black_box(s);
                },
                reps,
            ));
            mcp.push(median_ns(
                || {
                    copy.copy_from_slice(black_box(frame.data()));
                    black_box(&copy);
                },
                reps,
            ));
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (a, b, c) = (med(&mut pipe), med(&mut sum), med(&mut mcp));
        println!(
            "| {label} | {:.1} µs | {:.1} µs | {:.1} µs | {:.2}× | {:.2}× | {blobs} |",
            a / 1e3,
            b / 1e3,
            c / 1e3,
            a / b,
            a / c
        );
    }
}
