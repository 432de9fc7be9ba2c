//! Measurement rate (seed 002, section 2 and 7.5: "how many pose updates
//! can be generated in a defined time period") and its jitter, from the
//! measurement times of a stream.

use serde::Serialize;

/// Rate figures of one stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rate {
    /// Number of samples.
    pub n: usize,
    /// From the first to the last sample, seconds.
    pub span_s: f64,
    /// Updates per second: `(n − 1) / span`.
    pub rate_hz: f64,
    /// Mean interval between samples, ms.
    pub mean_interval_ms: f64,
    /// Jitter: standard deviation of the intervals, ms.
    pub jitter_ms: f64,
    /// Median interval, ms.
    pub p50_interval_ms: f64,
    /// 99th percentile of the intervals, ms.
    pub p99_interval_ms: f64,
    /// Longest interval, ms.
    pub max_interval_ms: f64,
    /// Intervals longer than 1.5 × the median: lost or late samples.
    pub gaps: usize,
    /// Samples with the same stamp as the one before (several sensors
    /// sampled at once count once).
    pub same_instant: usize,
}

/// Rate figures of the measurement times `stamps` (nanoseconds, any
/// order); `None` with fewer than two distinct times.
pub fn rate(stamps: &[u64]) -> Option<Rate> {
    let mut t: Vec<u64> = stamps.to_vec();
    t.sort_unstable();
    let n_all = t.len();
    t.dedup();
    let same_instant = n_all - t.len();
    if t.len() < 2 {
        return None;
    }
    let mut intervals: Vec<f64> = t.windows(2).map(|w| (w[1] - w[0]) as f64 * 1e-6).collect();
    let span_s = (t[t.len() - 1] - t[0]) as f64 * 1e-9;
    let m = intervals.len() as f64;
    let mean = intervals.iter().sum::<f64>() / m;
    let sd = (intervals.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / m).sqrt();
    intervals.sort_by(f64::total_cmp);
    let pick = |q: f64| {
        let r = (q * m).ceil() as usize;
        intervals[r.clamp(1, intervals.len()) - 1]
    };
    let p50 = pick(0.5);
    Some(Rate {
        n: t.len(),
        span_s,
        rate_hz: (t.len() - 1) as f64 / span_s,
        mean_interval_ms: mean,
        jitter_ms: sd,
        p50_interval_ms: p50,
        p99_interval_ms: pick(0.99),
        max_interval_ms: intervals[intervals.len() - 1],
        gaps: intervals.iter().filter(|d| **d > 1.5 * p50).count(),
        same_instant,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    #[test]
    fn a_known_rate_with_jitter_and_a_gap() {
        // 120 Hz (seed 002: one sweep per 8.333 ms), ±0.5 ms uniform jitter on
        // each stamp, one sample lost.
        let mut rng = StdRng::seed_from_u64(9);
        let period = 1e9 / 120.0;
        let mut stamps: Vec<u64> = (0..1200)
            .filter(|i| *i != 600)
            .map(|i| (1e9 + i as f64 * period + (rng.random::<f64>() - 0.5) * 1e6) as u64)
            .collect();
        // Two sensors of one tick: the same instant twice.
        stamps.push(stamps[10]);
        let r = rate(&stamps).unwrap();
        assert_eq!(r.n, 1199);
        assert_eq!(r.same_instant, 1);
        assert_eq!(r.gaps, 1);
        // 1199 samples over 1199 periods (one lost in the middle), ± the jitter.
        let want = 1198.0 / (1199.0 * period * 1e-9);
        assert!((r.rate_hz - want).abs() < 0.01, "{}", r.rate_hz);
        assert!(
            (r.p50_interval_ms - 8.333).abs() < 0.1,
            "{}",
            r.p50_interval_ms
        );
        // Uniform ±0.5 ms on both ends of each interval: sd √2 · 1/√12 ms ≈ 0.41,
        // plus the one 16.7 ms gap.
        assert!(r.jitter_ms > 0.38 && r.jitter_ms < 0.55, "{}", r.jitter_ms);
        assert!(
            (r.max_interval_ms - 16.67).abs() < 1.1,
            "{}",
            r.max_interval_ms
        );
    }

    #[test]
    fn too_few_samples_have_no_rate() {
        assert!(rate(&[]).is_none());
        assert!(rate(&[5, 5, 5]).is_none());
    }
}
