//! Mapping the device's timestamps to the host clock.
//!
//! Every sample gives one point: its device time `d` (the counter,
//! unwrapped, in ns) and its arrival `r` on the host clock. `r − d` is the
//! clock offset plus the delay on the way (serial transmission, USB
//! polling, scheduling). Delays are never below some minimum but are
//! often far above it, so the estimate follows the **lower envelope**: the
//! smallest `r − d` of each bucket of arrivals (`clock.window_s / 15` s
//! long), over the last 15 buckets. Crystal drift makes the offset a line,
//! not a constant, so a straight line is fitted (least squares) through
//! the bucket minima for its slope (the drift) and then lowered until no
//! minimum is below it. A sample's time on the host clock is
//! `d + envelope(d)`, never later than its arrival.
//!
//! The counter is unwrapped with its known width, or, when unknown, by
//! trying 16-, 24- and 32-bit wraps; whole wraps are counted up to the
//! latest device time the envelope allows (so a long pause is bridged, and
//! a delay shorter than three quarters of a wrap never adds one). A
//! counter that jumps (the device was reset, or a wrap cannot be
//! explained) re-anchors the mapping; until two buckets have been seen
//! the drift is taken as zero and the sample is marked settling.
//!
//! Quality, reported once per second: drift in ppm, the RMS of the bucket
//! minima about the fitted line (how straight the envelope is), and the
//! p50/p99 of each sample's excess delay above the envelope (the jitter
//! the mapping removed).

use std::collections::VecDeque;

/// A device time more than this beyond the latest the envelope allows (a
/// jump forward, or back where no wrap explains it) re-anchors the mapping.
pub const STEP_NANOS: u64 = 1_000_000_000;
/// Completed buckets kept; the window is this many buckets long.
const BUCKETS: usize = 15;
/// Largest drift believed, as a fraction (2 %: a ceramic resonator is
/// 0.5 %, an RC oscillator 1 to 2 %).
const MAX_DRIFT: f64 = 0.02;
/// Most excess values kept per summary window.
const MAX_EXCESS: usize = 100_000;

/// What happened to the mapping at one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockEvent {
    /// Nothing special.
    None,
    /// The counter wrapped.
    Wrapped,
    /// The counter jumped; the mapping started again.
    Reset,
}

/// One sample's time on the host clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mapped {
    /// When the sample would have arrived with the smallest delay seen:
    /// its device time on the host clock, ns.
    pub t_host_nanos: u64,
    /// The device time, unwrapped, ns (what `t_device_nanos` carries).
    pub t_device_nanos: u64,
    /// How much later than the envelope this sample arrived, ns.
    pub excess_nanos: u64,
    /// The drift is estimated (two buckets seen since the last anchor).
    pub settled: bool,
    /// Wrap or reset at this sample.
    pub event: ClockEvent,
}

/// The mapping's quality over one summary window.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClockWindow {
    /// Samples mapped.
    pub samples: u64,
    /// Median excess delay, µs.
    pub excess_p50_us: f64,
    /// 99th percentile excess delay, µs.
    pub excess_p99_us: f64,
    /// Device clock drift against the host, ppm (positive: the device's
    /// clock is slow, the offset grows).
    pub drift_ppm: f64,
    /// RMS of the bucket minima about the fitted line, µs.
    pub envelope_rms_us: f64,
    /// Wraps of the counter.
    pub wraps: u64,
    /// Re-anchorings (counter reset or jump).
    pub resets: u64,
    /// The drift is estimated.
    pub settled: bool,
}

#[derive(Debug, Clone, Copy)]
struct Point {
    dev: u64,
    /// `r − d − base`, ns.
    off: i64,
}

#[derive(Debug, Clone, Copy)]
struct Last {
    ticks: u64,
    dev: u64,
}

/// The device-time → host-clock mapping of one device.
#[derive(Debug, Clone)]
pub struct ClockMapper {
    nanos_per_tick: u64,
    modulus: Option<u64>,
    bucket_nanos: u64,
    last: Option<Last>,
    base: i64,
    done: VecDeque<Point>,
    current: Option<Point>,
    current_start: u64,
    /// Envelope: `off(dev) = a + b · (dev − t_ref)`.
    a: f64,
    b: f64,
    t_ref: u64,
    rms: f64,
    wraps: u64,
    resets: u64,
    samples: u64,
    excess_ns: Vec<u64>,
}

impl ClockMapper {
    /// A mapping for a counter of `nanos_per_tick` ns per tick that wraps
    /// after `bits` bits (`None` or 64: unknown or never), estimated over
    /// `window_s` seconds of arrivals.
    pub fn new(nanos_per_tick: u64, bits: Option<u8>, window_s: u32) -> Self {
        let window = u64::from(window_s.max(2)) * 1_000_000_000;
        Self {
            nanos_per_tick: nanos_per_tick.max(1),
            modulus: bits.filter(|b| *b < 64).map(|b| 1u64 << b),
            bucket_nanos: window / BUCKETS as u64,
            last: None,
            base: 0,
            done: VecDeque::with_capacity(BUCKETS + 1),
            current: None,
            current_start: 0,
            a: 0.0,
            b: 0.0,
            t_ref: 0,
            rms: 0.0,
            wraps: 0,
            resets: 0,
            samples: 0,
            excess_ns: Vec::new(),
        }
    }

    /// Forgets everything but the counters (the device was reopened).
    pub fn reset(&mut self) {
        self.last = None;
        self.forget();
    }

    fn forget(&mut self) {
        self.done.clear();
        self.current = None;
        self.a = 0.0;
        self.b = 0.0;
        self.rms = 0.0;
    }

    /// Current drift estimate, ppm.
    pub fn drift_ppm(&self) -> f64 {
        self.b * 1e6
    }

    /// Maps a sample with counter value `ticks` that arrived at `t_read_nanos`.
    pub fn observe(&mut self, ticks: u64, t_read_nanos: u64) -> Mapped {
        let ticks = match self.modulus {
            Some(m) => ticks & (m - 1),
            None => ticks,
        };
        let (dev, event) = self.unwrap(ticks, t_read_nanos);
        self.last = Some(Last { ticks, dev });
        match event {
            ClockEvent::Reset => {
                self.resets += 1;
                self.forget();
            }
            ClockEvent::Wrapped => self.wraps += 1,
            ClockEvent::None => {}
        }
        let off = (i128::from(t_read_nanos) - i128::from(dev))
            .clamp(i128::from(i64::MIN / 2), i128::from(i64::MAX / 2)) as i64;
        if self.done.is_empty() && self.current.is_none() {
            self.base = off;
        }
        self.update(
            Point {
                dev,
                off: off - self.base,
            },
            t_read_nanos,
        );
        let env = self.a + self.b * (dev as f64 - self.t_ref as f64);
        let t_host = i128::from(dev) + i128::from(self.base) + env.round() as i128;
        let t_host = t_host.clamp(0, i128::from(t_read_nanos)) as u64;
        let excess = t_read_nanos - t_host;
        self.samples += 1;
        if self.excess_ns.len() < MAX_EXCESS {
            self.excess_ns.push(excess);
        }
        Mapped {
            t_host_nanos: t_host,
            t_device_nanos: dev,
            excess_nanos: excess,
            settled: self.done.len() >= 2,
            event,
        }
    }

    /// The unwrapped device time in ns, and whether the counter wrapped or
    /// jumped.
    ///
    /// The envelope says the latest device time the sample can have: its
    /// arrival minus the smallest offset seen (a sample is never early).
    /// Whole wraps are counted up to that (with a quarter wrap, at most a
    /// second, of tolerance), so a delay below three quarters of a wrap
    /// period is never mistaken for a wrap; a device time more than a
    /// second beyond it is a jump.
    fn unwrap(&self, ticks: u64, host: u64) -> (u64, ClockEvent) {
        let npt = self.nanos_per_tick;
        let Some(l) = self.last else {
            return (ticks.saturating_mul(npt), ClockEvent::None);
        };
        let env =
            i128::from(self.base) + (self.a + self.b * (l.dev as f64 - self.t_ref as f64)) as i128;
        let latest = i128::from(host) - env;
        // How far the device can have advanced since the last sample, ns.
        let slack = (latest - i128::from(l.dev)).max(0);
        let step = i128::from(STEP_NANOS);
        let wrapped_at = |m: u64| -> u64 {
            let d0 = ticks.wrapping_sub(l.ticks) & (m - 1);
            let tol = (i128::from(m) * i128::from(npt) / 4).min(step);
            let max_ticks = ((slack + tol) / i128::from(npt)) as u64;
            let extra = if max_ticks > d0 {
                (max_ticks - d0) / m
            } else {
                0
            };
            d0 + extra * m
        };
        let plausible = |d: u64| i128::from(d) * i128::from(npt) <= slack + step;
        let found = match self.modulus {
            Some(m) => {
                let d = wrapped_at(m);
                plausible(d).then_some((d, d >= m || ticks < l.ticks))
            }
            None if ticks >= l.ticks => {
                let d = ticks - l.ticks;
                plausible(d).then_some((d, false))
            }
            None => [16u32, 24, 32].into_iter().find_map(|bits| {
                let m = 1u64 << bits;
                if l.ticks >= m {
                    return None;
                }
                let d = wrapped_at(m);
                plausible(d).then_some((d, true))
            }),
        };
        match found {
            Some((d, wrapped)) => (
                l.dev.saturating_add(d.saturating_mul(npt)),
                if wrapped {
                    ClockEvent::Wrapped
                } else {
                    ClockEvent::None
                },
            ),
            None => (ticks.saturating_mul(npt), ClockEvent::Reset),
        }
    }

    fn update(&mut self, p: Point, host: u64) {
        let roll = match &self.current {
            None => true,
            Some(_) => host >= self.current_start + self.bucket_nanos,
        };
        if roll {
            if let Some(c) = self.current.take() {
                self.done.push_back(c);
                if self.done.len() > BUCKETS {
                    self.done.pop_front();
                }
            }
            self.current = Some(p);
            self.current_start = host;
            self.refit();
        } else if let Some(c) = &mut self.current
            && p.off < c.off
        {
            *c = p;
            self.refit();
        }
    }

    fn refit(&mut self) {
        let Some(first) = self.done.front().or(self.current.as_ref()) else {
            return;
        };
        self.t_ref = first.dev;
        let x = |p: &Point| p.dev as f64 - self.t_ref as f64;
        let y = |p: &Point| p.off as f64;
        let mut b = 0.0;
        self.rms = 0.0;
        if self.done.len() >= 2 {
            let n = self.done.len() as f64;
            let mx = self.done.iter().map(x).sum::<f64>() / n;
            let my = self.done.iter().map(y).sum::<f64>() / n;
            let sxx: f64 = self.done.iter().map(|p| (x(p) - mx).powi(2)).sum();
            let sxy: f64 = self.done.iter().map(|p| (x(p) - mx) * (y(p) - my)).sum();
            if sxx > 0.0 {
                b = (sxy / sxx).clamp(-MAX_DRIFT, MAX_DRIFT);
            }
            let c = my - b * mx;
            self.rms = (self
                .done
                .iter()
                .map(|p| (y(p) - (c + b * x(p))).powi(2))
                .sum::<f64>()
                / n)
                .sqrt();
        }
        let lowest = self
            .done
            .iter()
            .chain(self.current.as_ref())
            .map(|p| y(p) - b * x(p))
            .fold(f64::INFINITY, f64::min);
        self.a = lowest;
        self.b = b;
    }

    /// The quality of the samples since the last call; a new window starts.
    pub fn take_window(&mut self) -> ClockWindow {
        let mut ex = std::mem::take(&mut self.excess_ns);
        let pct = |ex: &mut [u64], q: f64| -> f64 {
            if ex.is_empty() {
                return 0.0;
            }
            let k = ((ex.len() - 1) as f64 * q).round() as usize;
            let (_, v, _) = ex.select_nth_unstable(k);
            *v as f64 / 1000.0
        };
        let w = ClockWindow {
            samples: self.samples,
            excess_p50_us: pct(&mut ex, 0.5),
            excess_p99_us: pct(&mut ex, 0.99),
            drift_ppm: self.drift_ppm(),
            envelope_rms_us: self.rms / 1000.0,
            wraps: self.wraps,
            resets: self.resets,
            settled: self.done.len() >= 2,
        };
        ex.clear();
        self.excess_ns = ex;
        self.samples = 0;
        self.wraps = 0;
        self.resets = 0;
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// A simulated device: a clock `drift` fast or slow, sampled every
    /// `period` ns, each sample delayed by a minimum plus exponential
    /// jitter plus rare long stalls.
    struct Sim {
        rng: StdRng,
        drift: f64,
        offset: u64,
        min_delay: u64,
        t_dev: u64,
        period: u64,
    }

    impl Sim {
        fn new(seed: u64, drift_ppm: f64) -> Self {
            Self {
                rng: StdRng::seed_from_u64(seed),
                drift: drift_ppm * 1e-6,
                offset: 5_000_000_000_000,
                min_delay: 500_000,
                t_dev: 0,
                period: 1_000_000,
            }
        }

        /// (device ns, when the device measured on the host clock, arrival).
        fn next(&mut self) -> (u64, u64, u64) {
            self.t_dev += self.period;
            let truth = self.offset + (self.t_dev as f64 * (1.0 + self.drift)) as u64;
            let u: f64 = self.rng.random_range(1e-9..1.0);
            let mut delay = self.min_delay + (-u.ln() * 1_000_000.0) as u64;
            if self.rng.random_bool(0.02) {
                delay += 30_000_000;
            }
            (self.t_dev, truth, truth + delay)
        }
    }

    /// Runs `secs` seconds through `m` with counter ticks of `tick` ns
    /// masked to `mask`, checking the error after `settle` seconds.
    fn run(m: &mut ClockMapper, sim: &mut Sim, secs: u64, tick: u64, mask: u64) -> (f64, u64) {
        let mut worst: f64 = 0.0;
        let n = secs * 1000;
        for i in 0..n {
            let (dev, truth, arrival) = sim.next();
            let got = m.observe((dev / tick) & mask, arrival);
            assert!(got.t_host_nanos <= arrival);
            assert_ne!(got.event, ClockEvent::Reset, "sample {i}");
            if i > 8000 {
                // The envelope is `truth + min_delay`.
                let err = got.t_host_nanos as f64 - (truth + sim.min_delay) as f64;
                worst = worst.max(err.abs());
            }
        }
        (worst, n)
    }

    #[test]
    fn jitter_and_drift_are_removed() {
        for (seed, ppm) in [(1, 80.0), (2, -150.0), (3, 0.0)] {
            let mut sim = Sim::new(seed, ppm);
            let mut m = ClockMapper::new(1000, None, 30);
            let (worst, _) = run(&mut m, &mut sim, 60, 1000, u64::MAX);
            assert!(worst < 150_000.0, "{ppm} ppm: worst error {worst} ns");
            assert!(
                (m.drift_ppm() - ppm).abs() < 5.0,
                "{ppm} ppm: estimated {}",
                m.drift_ppm()
            );
            let w = m.take_window();
            assert!(w.settled);
            // Exponential jitter of mean 1 ms: median about 0.7 ms.
            assert!(w.excess_p50_us > 400.0 && w.excess_p50_us < 1100.0, "{w:?}");
            assert!(w.excess_p99_us > 4000.0, "{w:?}");
            assert!(w.envelope_rms_us < 100.0, "{w:?}");
        }
    }

    #[test]
    fn a_16_bit_microsecond_counter_wraps_every_65_ms_without_harm() {
        let mut sim = Sim::new(4, 40.0);
        let mut m = ClockMapper::new(1000, Some(16), 30);
        let (worst, _) = run(&mut m, &mut sim, 40, 1000, 0xFFFF);
        assert!(worst < 150_000.0, "{worst}");
        assert!((m.drift_ppm() - 40.0).abs() < 5.0);
        let w = m.take_window();
        assert!(w.wraps >= 600, "{w:?}");
        assert_eq!(w.resets, 0);
    }

    #[test]
    fn an_unknown_32_bit_wrap_is_recognised() {
        let mut sim = Sim::new(5, 20.0);
        sim.t_dev = (1u64 << 32) * 1000 - 3_000_000_000; // 3 s before the wrap
        let mut m = ClockMapper::new(1000, None, 30);
        let (worst, _) = run(&mut m, &mut sim, 20, 1000, 0xFFFF_FFFF);
        assert!(worst < 150_000.0, "{worst}");
        let w = m.take_window();
        assert_eq!((w.wraps, w.resets), (1, 0));
    }

    #[test]
    fn a_pause_longer_than_the_wrap_is_bridged_by_the_host_clock() {
        let mut m = ClockMapper::new(1000, Some(16), 30);
        let host0 = 1_000_000_000_000;
        m.observe(100, host0);
        // 1.25 s later: 19 wraps of 65.536 ms and some.
        let dt_us = 1_250_000u64;
        let got = m.observe((100 + dt_us) & 0xFFFF, host0 + dt_us * 1000 + 2_000_000);
        assert_eq!(got.event, ClockEvent::Wrapped);
        assert_eq!(got.t_device_nanos, (100 + dt_us) * 1000);
    }

    #[test]
    fn a_device_reset_re_anchors_and_the_mapping_recovers() {
        let mut sim = Sim::new(6, 60.0);
        let mut m = ClockMapper::new(1000, Some(32), 30);
        for _ in 0..20_000 {
            let (dev, _, arr) = sim.next();
            m.observe(dev / 1000, arr);
        }
        // The device reboots: its counter starts from zero again.
        let shift = sim.t_dev;
        let mut resets = 0;
        let mut worst: f64 = 0.0;
        for i in 0..10_000 {
            let (dev, truth, arr) = sim.next();
            let got = m.observe((dev - shift) / 1000, arr);
            if got.event == ClockEvent::Reset {
                resets += 1;
                assert!(!got.settled);
            }
            if i > 5000 {
                let err = got.t_host_nanos as f64 - (truth + sim.min_delay) as f64;
                worst = worst.max(err.abs());
            }
        }
        assert_eq!(resets, 1);
        assert!(worst < 300_000.0, "{worst}");
    }

    #[test]
    fn a_forward_jump_re_anchors() {
        let mut m = ClockMapper::new(1000, None, 30);
        let h = 10_000_000_000;
        m.observe(1_000, h);
        assert_eq!(m.observe(2_000, h + 1_000_000).event, ClockEvent::None);
        assert_eq!(
            m.observe(20_000_000, h + 2_000_000).event,
            ClockEvent::Reset
        );
        // A step back that no wrap explains is a reset too.
        assert_eq!(
            m.observe(19_000_000, h + 3_000_000).event,
            ClockEvent::Reset
        );
    }
}
