//! Small formatting and parsing helpers shared by the subcommands.

pub use trackbus_support::stats::Percentiles;

use std::time::Duration;

use hdrhistogram::Histogram;

/// A distribution of nanosecond values in an HDR histogram (3 significant
/// figures: a percentile is within 0.1 % of the exact one) instead of a
/// vector sorted at the end: constant memory whatever the duration, and a
/// histogram to print.
#[derive(Debug, Clone)]
pub struct Dist(Histogram<u64>, u64, u64);

impl Default for Dist {
    fn default() -> Self {
        // Auto-resizing: any u64 fits. The exact least and largest values
        // are kept beside it (the histogram knows them to 0.1 %).
        Self(
            Histogram::new(3).unwrap_or_else(|_| unreachable!("3 significant figures is valid")),
            u64::MAX,
            0,
        )
    }
}

impl Dist {
    /// Counts one value.
    pub fn push(&mut self, v: u64) {
        // `record` grows the histogram (auto-resize); `saturating_record`
        // alone would clamp to its initial range.
        if self.0.record(v).is_err() {
            self.0.saturating_record(v);
        }
        self.1 = self.1.min(v);
        self.2 = self.2.max(v);
    }

    /// Values counted.
    pub fn len(&self) -> u64 {
        self.0.len()
    }

    /// No value counted.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Adds every value of `other`.
    pub fn merge(&mut self, other: &Dist) {
        let _ = self.0.add(&other.0);
        self.1 = self.1.min(other.1);
        self.2 = self.2.max(other.2);
    }

    /// Percentiles of the values counted.
    pub fn percentiles(&self) -> Percentiles {
        let h = &self.0;
        if h.is_empty() {
            return Percentiles::default();
        }
        // A percentile is never outside the values seen: a constant delay
        // reads exactly.
        let q = |x: f64| h.value_at_quantile(x).clamp(self.1, self.2);
        Percentiles {
            n: usize::try_from(h.len()).unwrap_or(usize::MAX),
            p50: q(0.50),
            p90: q(0.90),
            p99: q(0.99),
            p999: q(0.999),
            max: self.2,
        }
    }

    /// A text histogram: `rows` bins from the smallest to the largest
    /// value (log-spaced when they span more than a decade), each with its
    /// range, count and a bar of at most `width` characters.
    pub fn bars(&self, rows: usize, width: usize) -> Vec<String> {
        let h = &self.0;
        if h.is_empty() || rows == 0 {
            return Vec::new();
        }
        let (lo, hi) = (h.min().max(1) as f64, h.max().max(1) as f64);
        let log = hi / lo > 10.0;
        let edge = |i: usize| {
            let f = i as f64 / rows as f64;
            if log {
                lo * (hi / lo).powf(f)
            } else {
                lo + (hi - lo) * f
            }
        };
        let mut counts = vec![0u64; rows];
        for v in h.iter_recorded() {
            let x = (v.value_iterated_to() as f64).clamp(lo, hi);
            let i = (0..rows).rfind(|&i| x >= edge(i)).unwrap_or(0);
            counts[i] += v.count_at_value();
        }
        let most = counts.iter().copied().max().unwrap_or(1).max(1);
        counts
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let bar = (c as f64 / most as f64 * width as f64).round() as usize;
                format!(
                    "{:>10} – {:<10} {:>8} {}",
                    fmt_nanos(edge(i) as u64),
                    fmt_nanos(edge(i + 1) as u64),
                    c,
                    "█".repeat(if c > 0 { bar.max(1) } else { 0 })
                )
            })
            .collect()
    }
}

/// Nanoseconds in the unit that reads best: `850 ns`, `12.3 µs`, `4.56 ms`, `1.20 s`.
pub fn fmt_nanos(ns: u64) -> String {
    let v = ns as f64;
    if ns < 1_000 {
        format!("{ns} ns")
    } else if ns < 1_000_000 {
        format!("{:.1} µs", v / 1e3)
    } else if ns < 1_000_000_000 {
        format!("{:.2} ms", v / 1e6)
    } else {
        format!("{:.2} s", v / 1e9)
    }
}

/// Parses a duration such as `40ms`, `1.5s`, `250us`, `2m`, `1h 30m`
/// (humantime's syntax; a bare number is seconds).
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let parsed = if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit() || b == b'.') {
        humantime::parse_duration(&format!("{s}s"))
    } else {
        humantime::parse_duration(s)
    };
    parsed.map_err(|e| format!("{s:?} is not a duration ({e}); write e.g. 40ms, 1.5s, 250us, 2m"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_with_units() {
        assert_eq!(parse_duration("40ms").unwrap(), Duration::from_millis(40));
        assert_eq!(parse_duration("1.5s").unwrap(), Duration::from_millis(1500));
        assert_eq!(parse_duration("250us").unwrap(), Duration::from_micros(250));
        assert_eq!(parse_duration("3").unwrap(), Duration::from_secs(3));
        assert!(parse_duration("fast").is_err());
        assert!(parse_duration("10 parsecs").is_err());
        assert_eq!(parse_duration("2m").unwrap(), Duration::from_secs(120));
        assert_eq!(parse_duration("1m 30s").unwrap(), Duration::from_secs(90));
        assert!(parse_duration("").is_err());
        assert!(parse_duration("-1s").is_err());
    }

    #[test]
    fn histogram_percentiles_match_the_exact_ones_within_a_thousandth() {
        let mut d = Dist::default();
        let mut exact: Vec<u64> = Vec::new();
        let mut x: u64 = 7;
        for _ in 0..20_000 {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            let v = 10_000 + (x >> 40) % 50_000_000;
            d.push(v);
            exact.push(v);
        }
        let (h, e) = (d.percentiles(), Percentiles::of(&mut exact));
        assert_eq!(h.n, e.n);
        for (a, b) in [
            (h.p50, e.p50),
            (h.p90, e.p90),
            (h.p99, e.p99),
            (h.p999, e.p999),
            (h.max, e.max),
        ] {
            assert!((a as f64 - b as f64).abs() <= b as f64 * 1e-3, "{a} vs {b}");
        }
        assert_eq!(Dist::default().percentiles(), Percentiles::default());
        // A constant reads exactly (the histogram alone rounds up 0.05 %).
        let mut c = Dist::default();
        for _ in 0..100 {
            c.push(15_000_000);
        }
        let p = c.percentiles();
        assert_eq!((p.p50, p.p99, p.max), (15_000_000, 15_000_000, 15_000_000));
        let bars = d.bars(8, 40);
        assert_eq!(bars.len(), 8);
        let total: u64 = bars
            .iter()
            .map(|l| {
                l.split_whitespace()
                    .rev()
                    .nth(1)
                    .unwrap()
                    .parse::<u64>()
                    .unwrap_or_else(|_| l.split_whitespace().last().unwrap().parse().unwrap())
            })
            .sum();
        assert_eq!(total, 20_000, "{bars:#?}");
    }

    #[test]
    fn nanos_read_well() {
        assert_eq!(fmt_nanos(850), "850 ns");
        assert_eq!(fmt_nanos(12_345), "12.3 µs");
        assert_eq!(fmt_nanos(4_560_000), "4.56 ms");
    }
}
