//! Timing of a driver's publish loop: a drift-free schedule at a fixed rate,
//! a limiter that thins a faster device stream down to the rate asked for,
//! and the backoff between reconnect attempts.

use std::time::Duration;

use trackbus_schema::now_nanos;

use crate::shutdown::Shutdown;

/// Ticks at a fixed rate on absolute deadlines (no drift). After a stall
/// longer than a few periods (the process was descheduled) it does not burst
/// to catch up: a real device would not have sampled in between.
#[derive(Debug, Clone)]
pub struct Pacer {
    period_nanos: u64,
    next: u64,
    /// Ticks that came more than `MAX_LATE` periods late and were skipped.
    pub late: u64,
}

const MAX_LATE: u64 = 5;

impl Pacer {
    /// A pacer at `rate_hz`, first tick now.
    pub fn new(rate_hz: f64) -> Self {
        Self {
            period_nanos: (1e9 / rate_hz).round().max(1.0) as u64,
            next: now_nanos(),
            late: 0,
        }
    }

    /// The period, ns.
    pub fn period_nanos(&self) -> u64 {
        self.period_nanos
    }

    /// Sleeps until the next tick; false if a stop was requested meanwhile.
    pub fn wait(&mut self, shutdown: &Shutdown) -> bool {
        loop {
            if shutdown.requested() {
                return false;
            }
            let now = now_nanos();
            if now >= self.next {
                break;
            }
            std::thread::sleep(Duration::from_nanos((self.next - now).min(50_000_000)));
        }
        self.next += self.period_nanos;
        let now = now_nanos();
        if now > self.next + MAX_LATE * self.period_nanos {
            self.late += 1;
            self.next = now;
        }
        true
    }
}

/// Lets through at most one sample per period of `rate_hz`, for devices that
/// stream faster than the lab wants; counts what it held back.
#[derive(Debug, Clone)]
pub struct RateLimit {
    period_nanos: u64,
    next: u64,
    /// Samples held back.
    pub thinned: u64,
}

impl RateLimit {
    /// A limiter at `rate_hz` (0 or less: no limit).
    pub fn new(rate_hz: f64) -> Self {
        Self {
            period_nanos: if rate_hz > 0.0 {
                (1e9 / rate_hz) as u64
            } else {
                0
            },
            next: 0,
            thinned: 0,
        }
    }

    /// True when a sample taken at `t_nanos` should be published.
    pub fn admit(&mut self, t_nanos: u64) -> bool {
        if self.period_nanos == 0 || t_nanos >= self.next {
            // Keep the schedule on the grid; a long gap restarts it.
            self.next = if t_nanos > self.next + self.period_nanos {
                t_nanos + self.period_nanos
            } else {
                self.next + self.period_nanos
            };
            true
        } else {
            self.thinned += 1;
            false
        }
    }
}

/// Delays between reconnect attempts: `initial`, doubling after every
/// failure up to `max`; back to `initial` after a healthy session.
#[derive(Debug, Clone)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    /// Starts at `initial`, doubles up to `max`.
    pub fn new(initial: Duration, max: Duration) -> Self {
        Self {
            initial,
            max: max.max(initial),
            next: initial,
        }
    }

    /// The wait to use now; the one after is twice as long.
    pub fn next_wait(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }

    /// Back to the initial wait (after the device streamed again).
    pub fn reset(&mut self) {
        self.next = self.initial;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(250), Duration::from_secs(1));
        let waits: Vec<_> = (0..5).map(|_| b.next_wait().as_millis()).collect();
        assert_eq!(waits, [250, 500, 1000, 1000, 1000]);
        b.reset();
        assert_eq!(b.next_wait().as_millis(), 250);
        let mut odd = Backoff::new(Duration::from_millis(100), Duration::from_millis(350));
        let waits: Vec<_> = (0..4).map(|_| odd.next_wait().as_millis()).collect();
        assert_eq!(waits, [100, 200, 350, 350]);
    }

    #[test]
    fn rate_limit_thins_a_fast_stream_to_the_rate() {
        // A 1 kHz device limited to 250 Hz keeps every 4th sample.
        let mut r = RateLimit::new(250.0);
        let kept = (0..1000u64).filter(|i| r.admit(i * 1_000_000)).count();
        assert_eq!(kept, 250);
        assert_eq!(r.thinned, 750);
        let mut none = RateLimit::new(0.0);
        assert!((0..10u64).all(|i| none.admit(i)));
    }

    #[test]
    fn pacer_ticks_at_the_rate() {
        let s = Shutdown::manual();
        let mut p = Pacer::new(200.0);
        let start = now_nanos();
        for _ in 0..21 {
            assert!(p.wait(&s));
        }
        // 20 periods of 5 ms after the first tick: at least 100 ms.
        assert!(now_nanos() - start >= 100_000_000);
        s.trigger();
        assert!(!p.wait(&s));
    }
}
