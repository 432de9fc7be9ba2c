//! Clean shutdown on Ctrl-C and SIGTERM.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Set when the process was asked to stop. Cheap to clone and to poll.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A flag that only [`Shutdown::trigger`] sets (for tests and tools).
    pub fn manual() -> Self {
        Self::default()
    }

    /// Installs the SIGINT/SIGTERM/SIGHUP handler. Call once per process.
    pub fn install() -> Result<Self, ctrlc::Error> {
        let flag = Self::default();
        let f = flag.clone();
        ctrlc::set_handler(move || f.trigger())?;
        Ok(flag)
    }

    /// Asks everyone holding this flag to stop.
    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// True once a stop was requested.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Sleeps until `deadline`, waking early when a stop is requested.
    /// Returns false when it woke because of a stop.
    pub fn sleep_until(&self, deadline: Instant) -> bool {
        const SLICE: Duration = Duration::from_millis(50);
        loop {
            if self.requested() {
                return false;
            }
            let now = Instant::now();
            if now >= deadline {
                return true;
            }
            std::thread::sleep((deadline - now).min(SLICE));
        }
    }

    /// Sleeps for `d`, waking early when a stop is requested.
    pub fn sleep(&self, d: Duration) -> bool {
        self.sleep_until(Instant::now() + d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trigger_wakes_sleepers() {
        let s = Shutdown::manual();
        assert!(s.sleep(Duration::from_millis(1)));
        let t = s.clone();
        let h = std::thread::spawn(move || t.sleep(Duration::from_secs(30)));
        s.trigger();
        assert!(!h.join().unwrap());
        assert!(s.requested());
    }
}
