//! Waiting for the next sample of a periodic device without paying for the
//! wake-up (issue 13).
//!
//! In `wait = "event"` the fusion service sleeps until a driver's event
//! wakes it. On a virtual machine that wake-up is the largest part of a
//! pose's age: 22–29 µs p50, hundreds of µs p99, for an idle vCPU to be
//! woken and scheduled. A periodic device's next sample is predictable, so
//! after each sample the service sleeps (still on the event, so an early
//! sample still wakes it) until just before the next one is due, then polls
//! the raw queue for a short, bounded window and sees the sample as soon as
//! the driver sends it. When the window passes without a sample the device
//! is late or has gone quiet: the service blocks on the event as before.
//! With no device streaming there is no window at all: idle costs nothing.
//!
//! The prediction follows the lower envelope of a device's send times on its
//! period's grid (a driver's pacer ticks on absolute deadlines and is late by
//! its wake-up, rarely early), so the window opens when the earliest sample
//! could come and stays open for the lateness the device usually shows.
//! [`Anticipator`] holds no clock: every call gets the time, so it is tested
//! with made-up times.

/// Shortest period anticipated, ns: faster devices (over 4 kHz) would keep
/// the service polling nearly all the time.
const MIN_PERIOD: u64 = 250_000;
/// Longest period anticipated, ns (10 Hz): a slower device's wake-up is a
/// small part of its samples' age.
const MAX_PERIOD: u64 = 100_000_000;
/// Least time the window opens before the expected sample, ns.
const MIN_LEAD: u64 = 10_000;
/// Least time it stays open after the expected sample, ns.
const MIN_ALLOWANCE: u64 = 20_000;
/// Most it stays open after it, ns: the bound on polling per sample.
const MAX_ALLOWANCE: u64 = 150_000;
/// Consecutive windows that pass without a sample after which a device is
/// taken as quiet until its next sample.
const MAX_MISSES: u32 = 3;
/// Weight of a new observation in the smoothed figures.
const GAIN: f64 = 1.0 / 32.0;

/// Timer slack of the service's thread with anticipation, ns. Linux lets a
/// sleep of a normal thread end up to 50 µs late so timers can be merged;
/// a window that opens just before a sample needs the sleep to end on time.
const TIMER_SLACK: libc::c_ulong = 1_000;

/// Makes the calling thread's timed sleeps end within [`TIMER_SLACK`] of
/// their deadline (`PR_SET_TIMERSLACK`). Best effort: where it fails the
/// windows open earlier, as the measured lateness of wake-ups says.
pub fn precise_timers() {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and changes only
    // the calling thread's timer slack.
    let r = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, TIMER_SLACK, 0, 0, 0) };
    if r != 0 {
        tracing::debug!(
            "cannot set the timer slack: {}",
            std::io::Error::last_os_error()
        );
    }
}

/// Waits up to `timeout_nanos` for `fd` to become readable, to the
/// microsecond (`ppoll`, a high-resolution timer); true if it is. A signal
/// or an error ends the wait early as if it timed out.
pub fn readable_within(fd: i32, timeout_nanos: u64) -> bool {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_nanos / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_nanos % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    r > 0 && pfd.revents & libc::POLLIN != 0
}

/// What the service does next while no sample is waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Next {
    /// Poll: a sample is due now.
    Poll,
    /// Sleep on the event, at most until this time (the next window).
    SleepUntil(u64),
    /// Nothing is expected: sleep on the event.
    Sleep,
}

/// One device's schedule.
#[derive(Debug, Clone, Copy, Default)]
struct Track {
    /// Period, ns; 0 while the device is not anticipated.
    period: u64,
    /// When its next sample is expected at the earliest, ns.
    expected: u64,
    /// Send time of the first sample of its newest tick, ns.
    last_tick: u64,
    /// Smoothed lateness behind `expected`, ns, and its mean deviation.
    late: f64,
    late_dev: f64,
    /// Ticks in a row that passed without a sample.
    misses: u32,
    /// The window of the tick at `expected` passed without its sample.
    window_over: bool,
}

impl Track {
    fn allowance(&self) -> u64 {
        let a = (self.late + 3.0 * self.late_dev) as u64 + MIN_ALLOWANCE;
        a.min(MAX_ALLOWANCE).min(self.period / 4)
    }
}

/// Counters of the anticipation, for the service's summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Samples that arrived while the service polled for them.
    pub caught: u64,
    /// Windows that passed without their sample.
    pub missed: u64,
    /// Time spent polling, ns.
    pub polled_nanos: u64,
}

/// Predicts when each periodic device's next sample comes.
#[derive(Debug, Default)]
pub struct Anticipator {
    tracks: Vec<Track>,
    /// Smoothed lateness of the service's own timed wake-ups, ns, and its
    /// mean deviation.
    wake_late: f64,
    wake_dev: f64,
    /// Start of the current polling stretch, if polling.
    polling_since: Option<u64>,
    /// Counters since the last [`Anticipator::take_counters`].
    counters: Counters,
}

impl Anticipator {
    /// An anticipator that expects nothing yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// A sample of device `dev` with period `period` (ns) was taken off the
    /// queue at `t_in`; its driver says it sent it at `t_publish` (untrusted:
    /// used only when it lies within one period before `t_in`).
    pub fn on_sample(&mut self, dev: usize, period: u64, t_publish: u64, t_in: u64) {
        if dev >= self.tracks.len() {
            // The device table is bounded; so is this.
            self.tracks.resize(dev + 1, Track::default());
        }
        if let Some(since) = self.polling_since.take() {
            self.counters.caught += 1;
            self.counters.polled_nanos += t_in.saturating_sub(since);
        }
        let t = &mut self.tracks[dev];
        if !(MIN_PERIOD..=MAX_PERIOD).contains(&period) {
            *t = Track::default();
            return;
        }
        let sent = if t_publish <= t_in && t_in - t_publish < period {
            t_publish
        } else {
            t_in
        };
        if t.period == period && sent < t.last_tick.saturating_add(period / 2) {
            // Another sensor of the same tick.
            return;
        }
        let in_step = t.period == period
            && t.expected > 0
            && sent + period / 2 > t.expected
            && sent <= t.expected + period / 2;
        if in_step {
            let err = sent as i64 - t.expected as i64;
            if err < 0 {
                // Earlier than ever: the envelope moves to it.
                t.expected = sent;
                t.late = (t.late - err as f64).max(0.0);
            } else {
                let e = err as f64;
                t.late_dev += GAIN * ((e - t.late).abs() - t.late_dev);
                t.late += GAIN * (e - t.late);
                // Creep after a driver whose phase drifts later.
                t.expected += err as u64 / 64;
            }
            t.expected += period;
        } else {
            // First sample, a new period, or a gap: start over on this one.
            *t = Track {
                period,
                expected: sent + period,
                late: 0.0,
                late_dev: 0.0,
                ..Track::default()
            };
        }
        t.last_tick = sent;
        t.misses = 0;
        t.window_over = false;
    }

    /// What to do at `now` while no sample is waiting.
    pub fn next(&mut self, now: u64) -> Next {
        let lead = (self.wake_late + 3.0 * self.wake_dev) as u64 + MIN_LEAD;
        let mut soonest: Option<u64> = None;
        let mut poll = false;
        for t in self.tracks.iter_mut().filter(|t| t.period > 0) {
            // A tick half a period gone without its sample: the device
            // dropped it, or stopped.
            while now > t.expected + t.period / 2 {
                if !t.window_over {
                    self.counters.missed += 1;
                }
                t.window_over = false;
                t.misses += 1;
                t.expected += t.period;
                if t.misses >= MAX_MISSES {
                    t.period = 0;
                    break;
                }
            }
            if t.period == 0 {
                continue;
            }
            let lead = lead.min(t.period / 4);
            let start = if now > t.expected + t.allowance() {
                // This tick's window passed: the sample is late (the event
                // wakes the service for it); the next tick's window.
                if !t.window_over {
                    t.window_over = true;
                    self.counters.missed += 1;
                }
                t.expected + t.period - lead
            } else {
                t.expected.saturating_sub(lead)
            };
            if now >= start {
                poll = true;
            } else {
                soonest = Some(soonest.map_or(start, |s: u64| s.min(start)));
            }
        }
        if poll {
            self.polling_since.get_or_insert(now);
            return Next::Poll;
        }
        if let Some(since) = self.polling_since.take() {
            self.counters.polled_nanos += now.saturating_sub(since);
        }
        match soonest {
            Some(s) => Next::SleepUntil(s),
            None => Next::Sleep,
        }
    }

    /// A timed sleep that was to end at `deadline` ended at `now` without an
    /// event: how late the service's own wake-up was sets how early a window
    /// opens.
    pub fn woke_by_timer(&mut self, deadline: u64, now: u64) {
        let late = now.saturating_sub(deadline) as f64;
        // A wake-up far later than any timer's (the service was preempted)
        // says nothing about the timer.
        if late < MAX_ALLOWANCE as f64 {
            self.wake_dev += GAIN * ((late - self.wake_late).abs() - self.wake_dev);
            self.wake_late += GAIN * (late - self.wake_late);
        }
    }

    /// How late the service's timed wake-ups come, smoothed, ns.
    pub fn wake_late_nanos(&self) -> u64 {
        self.wake_late as u64
    }

    /// The counters since the last call.
    pub fn take_counters(&mut self) -> Counters {
        std::mem::take(&mut self.counters)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 1_000_000;

    /// Samples of one device at 1 kHz, each `late(k)` ns behind its tick.
    fn stream(a: &mut Anticipator, ticks: std::ops::Range<u64>, late: impl Fn(u64) -> u64) {
        for k in ticks {
            let sent = 10 * P + k * P + late(k);
            a.on_sample(0, P, sent, sent + 2_000);
        }
    }

    #[test]
    fn polls_just_before_the_next_sample_and_sleeps_until_then() {
        let mut a = Anticipator::new();
        stream(&mut a, 0..100, |k| 50_000 + (k % 5) * 2_000);
        let last = 10 * P + 99 * P + 50_000 + 4 * 2_000;
        // Right after the sample: sleep until shortly before the next tick's
        // earliest sample (tick + 50 µs).
        let next_early = 10 * P + 100 * P + 50_000;
        match a.next(last + 5_000) {
            Next::SleepUntil(t) => {
                assert!(t < next_early, "{t} vs {next_early}");
                assert!(t > next_early - P / 4, "{t} vs {next_early}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(a.next(next_early), Next::Poll);
        // The window is bounded: long after, the device is late.
        assert!(matches!(a.next(next_early + 300_000), Next::SleepUntil(_)));
    }

    #[test]
    fn a_device_that_stops_is_not_polled_for_after_three_periods() {
        let mut a = Anticipator::new();
        stream(&mut a, 0..50, |_| 50_000);
        let last = 10 * P + 49 * P + 50_000;
        let mut polled_at = Vec::new();
        let mut now = last + 1_000;
        // Step through the next ten periods as the service would.
        while now < last + 10 * P {
            match a.next(now) {
                Next::Poll => {
                    polled_at.push(now);
                    now += 1_000;
                }
                Next::SleepUntil(t) => now = t.max(now + 1),
                Next::Sleep => break,
            }
        }
        assert_eq!(a.next(now), Next::Sleep, "still anticipating at {now}");
        assert!(now < last + 4 * P, "gave up only at {}", now - last);
        assert!(!polled_at.is_empty());
        assert_eq!(a.take_counters().missed, 3);
        // Idle: nothing to poll for, however much time passes.
        assert_eq!(a.next(now + 1_000 * P), Next::Sleep);
        // Its next sample starts anticipation again.
        let back = now + 1_000 * P;
        a.on_sample(0, P, back, back + 1_000);
        assert!(matches!(a.next(back + 2_000), Next::SleepUntil(_)));
    }

    #[test]
    fn a_dropped_sample_costs_one_window_not_the_schedule() {
        let mut a = Anticipator::new();
        stream(&mut a, 0..50, |_| 40_000);
        // Tick 50 is dropped; tick 51 comes on time.
        let tick51 = 10 * P + 51 * P + 40_000;
        let mut now = 10 * P + 49 * P + 41_000;
        while now < tick51 {
            now = match a.next(now) {
                Next::Poll => now + 1_000,
                Next::SleepUntil(t) => t.max(now + 1),
                Next::Sleep => panic!("gave up after one dropped sample"),
            };
        }
        assert_eq!(a.next(tick51), Next::Poll);
        a.on_sample(0, P, tick51, tick51 + 500);
        let c = a.take_counters();
        assert_eq!((c.missed, c.caught), (1, 1));
    }

    #[test]
    fn other_sensors_of_a_tick_and_lying_stamps_do_not_move_the_schedule() {
        let mut a = Anticipator::new();
        stream(&mut a, 0..20, |_| 30_000);
        let before = a.tracks[0].expected;
        let last = 10 * P + 19 * P + 30_000;
        // A second sensor of the same tick, and a stamp far in the future.
        a.on_sample(0, P, last + 3_000, last + 4_000);
        a.on_sample(0, P, u64::MAX, last + 5_000);
        assert_eq!(a.tracks[0].expected, before);
    }

    #[test]
    fn fast_slow_and_unknown_periods_are_not_anticipated() {
        let mut a = Anticipator::new();
        for (i, period) in [0, 100_000, 1_000_000_000].into_iter().enumerate() {
            for k in 0..10 {
                a.on_sample(i, period, k * period, k * period + 10);
            }
        }
        assert_eq!(a.next(5), Next::Sleep);
    }

    #[test]
    fn late_own_wake_ups_open_the_window_earlier() {
        let lead_at = |wake_late: u64| {
            let mut a = Anticipator::new();
            stream(&mut a, 0..20, |_| 0);
            for _ in 0..200 {
                a.woke_by_timer(0, wake_late);
            }
            match a.next(10 * P + 19 * P + 1_000) {
                Next::SleepUntil(t) => 10 * P + 20 * P - t,
                other => panic!("{other:?}"),
            }
        };
        assert!(lead_at(30_000) > lead_at(0) + 25_000);
        // Never more than a quarter period.
        assert!(lead_at(140_000) <= P / 4);
    }
}
