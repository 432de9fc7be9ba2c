//! Background readers of the bus used by `up` and `status`: the pose stream
//! (latency per target) and the status snapshot.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use trackbus_client::Bus;
use trackbus_schema::{PoseState, now_nanos};

use crate::stats::{Dist, Percentiles};

/// How often a polled stream reader drains the pose stream.
pub const POLL: Duration = Duration::from_millis(100);

/// Latency of a target's poses read in one slice of the window.
#[derive(Debug, Default, Clone)]
struct Slice {
    /// When the slice began (reader clock).
    t_start: u64,
    /// Sample → reader read; only when the reader is woken per pose (a
    /// polled reader's would be its polling period).
    end_to_end: Dist,
    /// Sample → fusion out.
    to_fusion_out: Dist,
}

/// Slices a window is cut into: the window slides by a quarter.
const SLICES: u64 = 4;

/// Latency of one target over a sliding window: HDR histograms of the
/// window's slices, merged when asked (no per-pose memory, no sort).
#[derive(Debug, Default, Clone)]
pub struct TargetWindow {
    slices: VecDeque<Slice>,
    /// `sample → reader` p50 of each slice that ended, oldest first (the
    /// `up` screen's sparkline), at most [`HISTORY`].
    pub history: VecDeque<u64>,
    /// Poses seen in all.
    pub poses: u64,
    /// Newest pose position.
    pub position: [f64; 3],
    /// Newest pose state.
    pub state: Option<PoseState>,
}

/// Latency per target, filled by [`spawn_stream_reader`].
pub type Windows = Arc<Mutex<BTreeMap<String, TargetWindow>>>;

/// Percentiles of a target's window.
#[derive(Debug, Clone, Copy, Default)]
pub struct WindowStats {
    /// Sample → reader read.
    pub end_to_end: Percentiles,
    /// Sample → fusion out.
    pub to_fusion_out: Percentiles,
}

/// Slices of history kept for a sparkline.
pub const HISTORY: usize = 120;

impl TargetWindow {
    /// Percentiles over the window.
    pub fn stats(&self) -> WindowStats {
        let (mut e2e, mut out) = (Dist::default(), Dist::default());
        for s in &self.slices {
            e2e.merge(&s.end_to_end);
            out.merge(&s.to_fusion_out);
        }
        WindowStats {
            end_to_end: e2e.percentiles(),
            to_fusion_out: out.percentiles(),
        }
    }

    /// Counts one fresh pose read at `t_read`.
    pub fn record(&mut self, t_read: u64, end_to_end: Option<u64>, to_fusion_out: u64, span: u64) {
        let slice = (span / SLICES).max(1);
        if self
            .slices
            .back()
            .is_none_or(|s| t_read.saturating_sub(s.t_start) >= slice)
        {
            self.slices.push_back(Slice {
                t_start: t_read,
                ..Slice::default()
            });
        }
        if let Some(s) = self.slices.back_mut() {
            if let Some(v) = end_to_end {
                s.end_to_end.push(v);
            }
            s.to_fusion_out.push(to_fusion_out);
        }
    }

    /// Forgets the slices older than `span` at `now`.
    pub fn expire(&mut self, now: u64, span: u64) {
        while self
            .slices
            .front()
            .is_some_and(|s| now.saturating_sub(s.t_start) > span)
        {
            if let Some(s) = self.slices.pop_front() {
                let p = if s.end_to_end.is_empty() {
                    s.to_fusion_out.percentiles().p50
                } else {
                    s.end_to_end.percentiles().p50
                };
                self.history.push_back(p);
                while self.history.len() > HISTORY {
                    self.history.pop_front();
                }
            }
        }
    }
}

/// Reads every pose off the pose stream in a thread of its own (iceoryx2
/// ports stay on the thread that made them) and keeps `window` of latency
/// per target. Retries until the stream exists; ends when `stop` is set.
///
/// `woken`: wait for every pose (the end-to-end figure of a woken reader,
/// for a screen someone watches), or drain the stream every [`POLL`] (the
/// launcher unattended: no wake-up per pose, for it or the fusion service).
pub fn spawn_stream_reader(
    bus: String,
    window: Duration,
    woken: bool,
    stop: Arc<AtomicBool>,
) -> (Windows, std::thread::JoinHandle<()>) {
    let windows: Windows = Arc::default();
    let w = windows.clone();
    let handle = std::thread::spawn(move || {
        let Ok(bus) = Bus::open_as(&bus, "monitor") else {
            return;
        };
        let mut stream = loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            // Polled, not woken per pose, unless asked: at 1 kHz a wake-up
            // per pose was most of the launcher's CPU, and cost the fusion
            // service a notify per pose (issue 13). The stream holds a
            // second of poses; a polled reader drains it every POLL.
            let stream = if woken {
                bus.pose_stream()
            } else {
                bus.polled_pose_stream()
            };
            match stream {
                Ok(s) => break s,
                Err(_) => std::thread::sleep(Duration::from_millis(200)),
            }
        };
        let span = window.as_nanos() as u64;
        while !stop.load(Ordering::Relaxed) {
            let first = if woken {
                stream.next(Duration::from_millis(100))
            } else {
                Ok(stream.try_next())
            };
            let Ok(Some(first)) = first else {
                if !woken {
                    std::thread::sleep(POLL);
                }
                continue;
            };
            let Ok(mut map) = w.lock() else { return };
            let mut r = Some(first);
            while let Some(p) = r {
                let name = p.pose.target.as_str().to_owned();
                let e = map.entry(name).or_default();
                e.poses += 1;
                e.position = p.pose.pos_m;
                e.state = Some(p.pose.state());
                if p.pose.state() == PoseState::Ok && p.header.t_sample_nanos > 0 {
                    e.record(
                        p.t_read_nanos,
                        woken.then(|| p.t_read_nanos.saturating_sub(p.header.t_sample_nanos)),
                        p.header
                            .t_fusion_out_nanos
                            .saturating_sub(p.header.t_sample_nanos),
                        span,
                    );
                }
                r = stream.try_next();
            }
            let now = now_nanos();
            for e in map.values_mut() {
                e.expire(now, span);
            }
        }
    });
    (windows, handle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_slides_and_old_slices_become_history() {
        let span = 2_000_000_000;
        let mut w = TargetWindow::default();
        // One second of poses at 1 ms e2e, then one at 5 ms.
        for i in 0..1000u64 {
            w.record(i * 1_000_000, Some(1_000_000), 500_000, span);
        }
        for i in 1000..2000u64 {
            w.record(i * 1_000_000, Some(5_000_000), 500_000, span);
        }
        w.expire(2_000_000_000, span);
        let st = w.stats();
        assert_eq!(st.end_to_end.n, 2000);
        assert!((st.end_to_end.p50 as f64 - 1e6).abs() < 1e3, "{st:?}");
        // Two seconds later only the 5 ms second is left in the window.
        w.expire(3_000_000_000, span);
        let st = w.stats();
        assert_eq!(st.end_to_end.n, 1000, "{st:?}");
        assert!((st.end_to_end.p50 as f64 - 5e6).abs() < 5e3, "{st:?}");
        assert_eq!(w.history.len(), 2);
        assert!((w.history[0] as f64 - 1e6).abs() < 1e3);
    }
}
