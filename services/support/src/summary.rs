//! The one-line-per-second summary every process logs instead of a line per
//! sample.

use std::time::{Duration, Instant};

/// Counts events and says when a summary line is due.
#[derive(Debug)]
pub struct Summary {
    every: Duration,
    window_start: Instant,
    events: u64,
}

impl Summary {
    /// A summary due every `every`.
    pub fn new(every: Duration) -> Self {
        Self {
            every,
            window_start: Instant::now(),
            events: 0,
        }
    }

    /// Counts one event (a sample published, a record parsed).
    pub fn count(&mut self) {
        self.events += 1;
    }

    /// When a line is due, the rate of events over the window (Hz), and a
    /// new window starts.
    pub fn due(&mut self) -> Option<f64> {
        let elapsed = self.window_start.elapsed();
        if elapsed < self.every {
            return None;
        }
        let rate = self.events as f64 / elapsed.as_secs_f64();
        self.window_start = Instant::now();
        self.events = 0;
        Some(rate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn due_only_after_the_interval() {
        let mut s = Summary::new(Duration::from_millis(30));
        for _ in 0..10 {
            s.count();
        }
        assert_eq!(s.due(), None);
        std::thread::sleep(Duration::from_millis(35));
        let rate = s.due().unwrap();
        assert!(rate > 0.0 && rate <= 10.0 / 0.030, "{rate}");
        assert_eq!(s.due(), None);
    }
}
