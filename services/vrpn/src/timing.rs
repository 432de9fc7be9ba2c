//! Time handling of VRPN reports: mapping the server's wall clock to this
//! host's monotonic clock, ordering the poses of a connection's start, and
//! refusing poses that would make a sensor go back in time. Pure: every
//! function takes the times it needs.

/// A jump of the server clock larger than this (either way) re-anchors the
/// mapping instead of being taken as delay or reordering.
pub const CLOCK_STEP_NANOS: u64 = 1_000_000_000;

const BUCKETS: usize = 8;
const BUCKET_NANOS: u64 = 500_000_000;
/// Consecutive samples that must arrive more than a clock step late before
/// the mapping believes the server's clock went back.
const STEP_CONFIRM: u32 = 5;

/// Result of mapping one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Mapped {
    /// The sample time on the host's monotonic clock, ns.
    pub t_sample_nanos: u64,
    /// How much later than the fastest recent sample this one arrived, ns:
    /// network and server jitter above the minimum delay.
    pub excess_nanos: u64,
    /// The mapping was re-anchored because the server's clock jumped.
    pub stepped: bool,
}

/// Maps server wall-clock stamps to host monotonic time by minimum-delay
/// filtering: for each sample, `arrival − server time` is the clock offset
/// plus the delay; its minimum over the last ~4 s is the offset plus the
/// smallest delay, so `server time + that minimum` is the earliest the sample
/// could have been measured, never later than its arrival. The window is
/// kept short so the drift between the two clocks stays negligible.
#[derive(Debug, Clone)]
pub struct ClockMap {
    buckets: [i64; BUCKETS],
    current: usize,
    current_start: u64,
    anchored: bool,
    late_run: u32,
}

impl Default for ClockMap {
    fn default() -> Self {
        Self::new()
    }
}

impl ClockMap {
    /// A mapping with no samples yet.
    pub fn new() -> Self {
        Self {
            buckets: [i64::MAX; BUCKETS],
            current: 0,
            current_start: 0,
            anchored: false,
            late_run: 0,
        }
    }

    /// Forgets every sample (a new connection, or the server clock jumped).
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    fn min(&self) -> i64 {
        self.buckets.iter().copied().min().unwrap_or(i64::MAX)
    }

    /// Maps a sample stamped `t_device_nanos` (server wall clock) that
    /// arrived at `t_read_nanos` (host monotonic).
    pub fn observe(&mut self, t_device_nanos: u64, t_read_nanos: u64) -> Mapped {
        let offset = (t_read_nanos as i64).wrapping_sub(t_device_nanos as i64);
        if !self.anchored {
            self.anchored = true;
            self.current_start = t_read_nanos;
        }
        let mut rotations = 0;
        while t_read_nanos >= self.current_start + BUCKET_NANOS {
            self.current = (self.current + 1) % BUCKETS;
            self.buckets[self.current] = i64::MAX;
            self.current_start += BUCKET_NANOS;
            rotations += 1;
            if rotations >= BUCKETS {
                self.current_start = t_read_nanos;
                break;
            }
        }
        let mut stepped = false;
        let min = self.min();
        if min != i64::MAX {
            let step = CLOCK_STEP_NANOS as i64;
            if offset < min.saturating_sub(step) {
                // The server's clock jumped forward: older offsets are void.
                self.buckets = [i64::MAX; BUCKETS];
                stepped = true;
                self.late_run = 0;
            } else if offset > min.saturating_add(step) {
                self.late_run += 1;
                if self.late_run >= STEP_CONFIRM {
                    // Consistently a second late: the server's clock went back.
                    self.buckets = [i64::MAX; BUCKETS];
                    stepped = true;
                    self.late_run = 0;
                }
            } else {
                self.late_run = 0;
            }
        }
        let b = &mut self.buckets[self.current];
        *b = (*b).min(offset);
        let min = self.min();
        let t_sample = (t_device_nanos as i64).wrapping_add(min) as u64;
        Mapped {
            t_sample_nanos: t_sample.min(t_read_nanos),
            excess_nanos: offset.saturating_sub(min).max(0) as u64,
            stepped,
        }
    }
}

/// Collects the mapping's excess delays of one summary window.
#[derive(Debug, Clone, Default)]
pub struct ExcessWindow {
    values_us: Vec<u32>,
}

impl ExcessWindow {
    const MAX: usize = 100_000;

    /// Records one sample's excess delay.
    #[inline]
    pub fn push(&mut self, excess_nanos: u64) {
        if self.values_us.len() < Self::MAX {
            self.values_us
                .push(u32::try_from(excess_nanos / 1000).unwrap_or(u32::MAX));
        }
    }

    /// p50 and maximum of the window in µs, and a new window starts.
    pub fn take(&mut self) -> Option<(u32, u32)> {
        if self.values_us.is_empty() {
            return None;
        }
        let n = self.values_us.len();
        let max = self.values_us.iter().copied().max().unwrap_or(0);
        let (_, p50, _) = self.values_us.select_nth_unstable(n / 2);
        let p50 = *p50;
        self.values_us.clear();
        Some((p50, max))
    }
}

/// Which channel a report came on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Channel {
    /// The TCP stream (reliable messages, and everything in TCP-only mode).
    Tcp,
    /// A UDP datagram.
    Udp,
}

/// Holds the reports of a connection's first `window` ns and releases them
/// ordered by server time. A VRPN server sends the reports it makes before
/// it has read the client's UDP description over TCP and later ones over
/// UDP, and the UDP ones can be read first (the per-channel sequence numbers
/// cannot order the two channels; the message times can). Ties keep TCP
/// (sent first) before UDP, then arrival order.
#[derive(Debug)]
pub struct StartupReorder<T> {
    window_nanos: u64,
    deadline: Option<u64>,
    done: bool,
    held: Vec<(u64, Channel, u64, T)>,
    arrivals: u64,
}

impl<T> StartupReorder<T> {
    /// Holds reports for `window_nanos` after the first; 0 holds nothing.
    pub fn new(window_nanos: u64) -> Self {
        Self {
            window_nanos,
            deadline: None,
            done: window_nanos == 0,
            held: Vec::new(),
            arrivals: 0,
        }
    }

    /// Offers a report stamped `t_device_nanos` that arrived at `now_nanos`;
    /// returns it back when it is not held.
    pub fn offer(
        &mut self,
        now_nanos: u64,
        t_device_nanos: u64,
        channel: Channel,
        item: T,
    ) -> Option<T> {
        if self.done {
            return Some(item);
        }
        self.deadline.get_or_insert(now_nanos + self.window_nanos);
        self.arrivals += 1;
        self.held
            .push((t_device_nanos, channel, self.arrivals, item));
        None
    }

    /// When the held reports are due, if any are held.
    pub fn deadline(&self) -> Option<u64> {
        if self.done { None } else { self.deadline }
    }

    /// True when the window has closed at `now_nanos`.
    pub fn due(&self, now_nanos: u64) -> bool {
        self.deadline().is_some_and(|d| now_nanos >= d)
    }

    /// Ends the window and returns the held reports in order.
    pub fn release(&mut self) -> Vec<T> {
        self.done = true;
        let mut held = std::mem::take(&mut self.held);
        held.sort_by_key(|(t, c, a, _)| (*t, *c, *a));
        held.into_iter().map(|(_, _, _, item)| item).collect()
    }
}

/// What to do with a report of one sensor, given the newest report of that
/// sensor already published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// In order: publish.
    InOrder,
    /// Older than one already published, by less than a clock step: drop it.
    Late,
    /// Older by more than a clock step: the server's clock went back;
    /// re-anchor and publish.
    ClockStep,
}

/// Per-sensor time order: never publish a sensor's report older than one
/// already published.
#[derive(Debug, Clone, Default)]
pub struct SensorOrder {
    newest: Vec<u64>,
}

impl SensorOrder {
    /// Classifies a report of `sensor` stamped `t_device_nanos` and, unless
    /// it is late, records it as the newest.
    #[inline]
    pub fn check(&mut self, sensor: u16, t_device_nanos: u64) -> Order {
        let i = usize::from(sensor);
        if self.newest.len() <= i {
            self.newest.resize(i + 1, 0);
        }
        let newest = self.newest[i];
        if t_device_nanos >= newest {
            self.newest[i] = t_device_nanos;
            Order::InOrder
        } else if newest - t_device_nanos <= CLOCK_STEP_NANOS {
            Order::Late
        } else {
            self.newest.iter_mut().for_each(|t| *t = 0);
            self.newest[i] = t_device_nanos;
            Order::ClockStep
        }
    }

    /// Forgets every sensor.
    pub fn reset(&mut self) {
        self.newest.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const WALL: u64 = 1_700_000_000_000_000_000;
    const MONO: u64 = 5_000_000_000_000;

    #[test]
    fn mapping_uses_the_minimum_delay() {
        let mut m = ClockMap::new();
        // Samples every ms, delays 300 µs, 100 µs (the minimum), 2 ms.
        let delays = [300_000u64, 100_000, 2_000_000, 500_000];
        let mut last = None;
        for (i, d) in delays.iter().enumerate() {
            let t = i as u64 * 1_000_000;
            last = Some(m.observe(WALL + t, MONO + t + d));
        }
        let last = last.unwrap();
        // offset min = MONO - WALL + 100 µs
        assert_eq!(last.t_sample_nanos, MONO + 3_000_000 + 100_000);
        assert_eq!(last.excess_nanos, 400_000);
        assert!(!last.stepped);
    }

    #[test]
    fn mapped_time_is_never_after_arrival() {
        let mut m = ClockMap::new();
        for i in 0..100u64 {
            let t_read = MONO + i * 1_000_000 + (i * 7919 % 500) * 1000;
            let r = m.observe(WALL + i * 1_000_000, t_read);
            assert!(r.t_sample_nanos <= t_read);
        }
    }

    #[test]
    fn old_minimum_expires_so_drift_is_followed() {
        let mut m = ClockMap::new();
        m.observe(WALL, MONO + 10_000);
        // 5 s later every sample is 50 µs slower (drift): the old minimum is gone.
        let t = 5_000_000_000;
        m.observe(WALL + t, MONO + t + 60_000);
        let r = m.observe(WALL + t + 1_000_000, MONO + t + 1_000_000 + 60_000);
        assert_eq!(r.excess_nanos, 0);
        assert_eq!(r.t_sample_nanos, MONO + t + 1_000_000 + 60_000);
    }

    #[test]
    fn server_clock_steps_re_anchor() {
        let mut m = ClockMap::new();
        m.observe(WALL, MONO);
        // The server's clock jumps 1 h forward.
        let r = m.observe(WALL + 3_600_000_000_000 + 1_000_000, MONO + 1_000_000);
        assert!(r.stepped);
        assert_eq!(r.t_sample_nanos, MONO + 1_000_000);
        // And back: confirmed after a few samples, not on the first.
        let mut stepped = Vec::new();
        for i in 2..10u64 {
            let r = m.observe(WALL + i * 1_000_000, MONO + i * 1_000_000);
            stepped.push(r.stepped);
        }
        assert_eq!(stepped.iter().filter(|s| **s).count(), 1);
        assert!(!stepped[0]);
        let r = m.observe(WALL + 20_000_000, MONO + 20_000_000);
        assert_eq!(r.t_sample_nanos, MONO + 20_000_000);
    }

    #[test]
    fn excess_window_reports_p50_and_max() {
        let mut w = ExcessWindow::default();
        assert_eq!(w.take(), None);
        for us in [5u64, 1, 3, 100, 2] {
            w.push(us * 1000);
        }
        assert_eq!(w.take(), Some((3, 100)));
        assert_eq!(w.take(), None);
    }

    #[test]
    fn startup_reports_come_out_in_time_order() {
        let mut r = StartupReorder::new(50);
        // UDP reports 2 and 3 are read before TCP reports 0 and 1.
        assert_eq!(r.offer(1000, 30, Channel::Udp, "udp3"), None);
        assert_eq!(r.offer(1001, 20, Channel::Udp, "udp2"), None);
        assert_eq!(r.offer(1002, 0, Channel::Tcp, "tcp0"), None);
        assert_eq!(r.offer(1003, 10, Channel::Tcp, "tcp1"), None);
        assert_eq!(r.offer(1004, 20, Channel::Tcp, "tcp2-same-time"), None);
        assert_eq!(r.deadline(), Some(1050));
        assert!(!r.due(1049));
        assert!(r.due(1050));
        assert_eq!(
            r.release(),
            vec!["tcp0", "tcp1", "tcp2-same-time", "udp2", "udp3"]
        );
        assert_eq!(r.deadline(), None);
        assert_eq!(r.offer(2000, 40, Channel::Udp, "later"), Some("later"));
        let mut off = StartupReorder::new(0);
        assert_eq!(off.offer(0, 0, Channel::Udp, 1), Some(1));
    }

    #[test]
    fn a_sensor_never_goes_back_in_time() {
        let mut o = SensorOrder::default();
        assert_eq!(o.check(0, WALL), Order::InOrder);
        assert_eq!(
            o.check(1, WALL - 5),
            Order::InOrder,
            "sensors are independent"
        );
        assert_eq!(o.check(0, WALL), Order::InOrder, "equal times are kept");
        assert_eq!(o.check(0, WALL - 1_000_000), Order::Late);
        assert_eq!(o.check(0, WALL + 1), Order::InOrder);
        assert_eq!(o.check(0, WALL - 2 * CLOCK_STEP_NANOS), Order::ClockStep);
        assert_eq!(o.check(1, WALL - 2 * CLOCK_STEP_NANOS), Order::InOrder);
    }
}
