//! Per-device bookkeeping: which driver session is in force, sequence gaps,
//! rejected samples, rates and bus latency.

use trackbus_schema::{DeviceState, DeviceStatus, MAX_DEVICES, Name, RawHeader};

/// What to do with a sample after the device table has seen its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Use it.
    Use,
    /// It comes from an older driver session than the one in force (a
    /// make-before-break swap): ignore it.
    Superseded,
    /// Its sequence number is not newer than the last one used: ignore it.
    Duplicate,
    /// The device table is full: ignore it (counted in the bus status).
    Untracked,
}

const LATENCY_RING: usize = 256;

/// One device.
#[derive(Debug, Clone)]
pub struct DeviceEntry {
    /// Device id.
    pub id: Name,
    /// In the lab config.
    pub configured: bool,
    /// Tracking system whose registration applies.
    pub system: String,
    /// Period from the lab config, ns.
    pub lab_period_nanos: Option<u64>,
    /// Period the driver announced, ns (0 = none).
    pub announced_period_nanos: u64,
    /// Session in force (0 = none yet).
    pub session: u64,
    /// Newest sequence number used.
    pub last_seq: u64,
    /// Pid of the driver of the session in force.
    pub driver_pid: u32,
    /// A driver node for this device is alive on the bus.
    pub node_alive: bool,
    /// Fusion-clock time of the newest sample.
    pub t_last_nanos: u64,
    /// Counters.
    pub received: u64,
    /// Samples missing from gaps.
    pub dropped: u64,
    /// Samples refused.
    pub rejected: u64,
    /// Samples of an older session.
    pub superseded: u64,
    /// Samples repeated or out of order.
    pub duplicates: u64,
    /// Sessions after the first.
    pub restarts: u32,
    /// Bit per sensor seen.
    pub sensors: u32,
    window_start_nanos: u64,
    window_count: u64,
    /// Rate over the last full window, Hz.
    pub rate_hz: f32,
    latency: [u64; LATENCY_RING],
    latency_len: usize,
    latency_next: usize,
    /// Smoothed inter-arrival time, ns, for devices that announce no period.
    measured_period_nanos: f64,
}

impl DeviceEntry {
    fn new(id: Name, configured: bool, system: String, lab_period_nanos: Option<u64>) -> Self {
        Self {
            id,
            configured,
            system,
            lab_period_nanos,
            announced_period_nanos: 0,
            session: 0,
            last_seq: 0,
            driver_pid: 0,
            node_alive: false,
            t_last_nanos: 0,
            received: 0,
            dropped: 0,
            rejected: 0,
            superseded: 0,
            duplicates: 0,
            restarts: 0,
            sensors: 0,
            window_start_nanos: 0,
            window_count: 0,
            rate_hz: 0.0,
            latency: [0; LATENCY_RING],
            latency_len: 0,
            latency_next: 0,
            measured_period_nanos: 0.0,
        }
    }

    /// The expected sample period: the driver's announcement, else the lab's
    /// `rate_hz`, else the measured inter-arrival time, else 100 ms.
    pub fn period_nanos(&self) -> u64 {
        if self.announced_period_nanos > 0 {
            self.announced_period_nanos
        } else if let Some(p) = self.lab_period_nanos {
            p
        } else if self.measured_period_nanos > 0.0 {
            self.measured_period_nanos as u64
        } else {
            100_000_000
        }
    }

    /// State at fusion-clock time `now`.
    pub fn state(&self, now: u64) -> DeviceState {
        let silent = self.t_last_nanos == 0
            || now.saturating_sub(self.t_last_nanos) > 2 * self.period_nanos();
        match (self.node_alive, self.t_last_nanos > 0, silent) {
            (_, true, false) => DeviceState::Streaming,
            (true, false, _) => DeviceState::Starting,
            (true, true, true) => DeviceState::Stale,
            (false, _, _) => DeviceState::Gone,
        }
    }

    fn bus_p50_nanos(&self) -> u64 {
        if self.latency_len == 0 {
            return 0;
        }
        let mut v = self.latency[..self.latency_len].to_vec();
        let mid = v.len() / 2;
        *v.select_nth_unstable(mid).1
    }

    /// The status record.
    pub fn status(&self, now: u64) -> DeviceStatus {
        let period = self.period_nanos();
        DeviceStatus {
            device: self.id,
            driver_pid: self.driver_pid,
            state: self.state(now) as u32,
            session: self.session,
            last_seq: self.last_seq,
            t_last_nanos: self.t_last_nanos,
            received: self.received,
            dropped: self.dropped,
            rejected: self.rejected,
            superseded: self.superseded + self.duplicates,
            restarts: self.restarts,
            rate_hz: self.rate_hz,
            expected_rate_hz: if period > 0 {
                (1e9 / period as f64) as f32
            } else {
                0.0
            },
            sensors: self.sensors,
            bus_p50_nanos: self.bus_p50_nanos(),
            configured: u32::from(self.configured),
            reserved: 0,
        }
    }
}

/// All devices the fusion service knows, lab devices first.
#[derive(Debug, Default)]
pub struct DeviceTable {
    entries: Vec<DeviceEntry>,
    /// Samples from devices that did not fit in the table.
    pub untracked: u64,
}

impl DeviceTable {
    /// A table holding the lab's devices: `(id, system, period)`.
    pub fn new(lab_devices: impl IntoIterator<Item = (Name, String, Option<u64>)>) -> Self {
        Self {
            entries: lab_devices
                .into_iter()
                .map(|(id, system, period)| DeviceEntry::new(id, true, system, period))
                .collect(),
            untracked: 0,
        }
    }

    /// Index of device `id`.
    pub fn index_of(&self, id: &Name) -> Option<usize> {
        self.entries.iter().position(|e| e.id == *id)
    }

    /// The entries.
    pub fn entries(&self) -> &[DeviceEntry] {
        &self.entries
    }

    /// Entry `i`.
    pub fn entry_mut(&mut self, i: usize) -> &mut DeviceEntry {
        &mut self.entries[i]
    }

    /// Looks at a sample's header arriving at fusion-clock `t_in` and decides
    /// whether to use it; updates sessions, gaps and rates. Returns the
    /// device index (when tracked) and the decision.
    pub fn admit(&mut self, h: &RawHeader, sensor: u16, t_in: u64) -> (Option<usize>, Admission) {
        let idx = match self.index_of(&h.device) {
            Some(i) => i,
            None if self.entries.len() < MAX_DEVICES => {
                tracing::info!(device = %h.device, pid = h.driver_pid, "a device that is not in the lab config appeared");
                let system = h.device.as_str().to_owned();
                self.entries
                    .push(DeviceEntry::new(h.device, false, system, None));
                self.entries.len() - 1
            }
            None => {
                self.untracked += 1;
                return (None, Admission::Untracked);
            }
        };
        let e = &mut self.entries[idx];
        e.received += 1;
        if h.session < e.session {
            e.superseded += 1;
            return (Some(idx), Admission::Superseded);
        }
        if h.session > e.session {
            if e.session != 0 {
                e.restarts += 1;
                // Samples 0..seq of the new session were sent while we were
                // listening and never arrived. (When the fusion service itself
                // just started, earlier samples were simply before its time.)
                e.dropped += h.seq;
                tracing::info!(device = %e.id, old_pid = e.driver_pid, new_pid = h.driver_pid, "a new driver session took over");
            }
            e.session = h.session;
            e.driver_pid = h.driver_pid;
            e.last_seq = h.seq;
        } else if h.seq <= e.last_seq {
            e.duplicates += 1;
            return (Some(idx), Admission::Duplicate);
        } else {
            e.dropped += h.seq - e.last_seq - 1;
            e.last_seq = h.seq;
        }
        e.announced_period_nanos = h.period_nanos;
        if e.t_last_nanos > 0 {
            let gap = t_in.saturating_sub(e.t_last_nanos) as f64;
            e.measured_period_nanos = if e.measured_period_nanos == 0.0 {
                gap
            } else {
                0.95 * e.measured_period_nanos + 0.05 * gap
            };
        }
        e.t_last_nanos = t_in;
        if sensor < 32 {
            e.sensors |= 1 << sensor;
        }
        e.latency[e.latency_next] = t_in.saturating_sub(h.t_publish_nanos);
        e.latency_next = (e.latency_next + 1) % LATENCY_RING;
        e.latency_len = (e.latency_len + 1).min(LATENCY_RING);
        e.window_count += 1;
        if e.window_start_nanos == 0 {
            e.window_start_nanos = t_in;
        }
        (Some(idx), Admission::Use)
    }

    /// Counts a refused sample of device `i`.
    pub fn reject(&mut self, i: usize) {
        self.entries[i].rejected += 1;
    }

    /// Rolls the rate windows at fusion-clock `now` (call about once a second).
    pub fn roll_rates(&mut self, now: u64) {
        for e in &mut self.entries {
            if e.window_start_nanos == 0 {
                e.rate_hz = 0.0;
                continue;
            }
            let span = now.saturating_sub(e.window_start_nanos);
            if span >= 500_000_000 {
                e.rate_hz = (e.window_count as f64 / (span as f64 * 1e-9)) as f32;
                e.window_count = 0;
                e.window_start_nanos = now;
            }
        }
    }

    /// Marks which devices have a live driver node, from a node listing:
    /// `(device, pid)` of every live `driver/<device>` node.
    pub fn set_live_drivers(&mut self, live: &[(Name, u32)]) {
        for e in &mut self.entries {
            let node = live.iter().find(|(d, _)| *d == e.id);
            e.node_alive = node.is_some();
            if e.session == 0
                && let Some((_, pid)) = node
            {
                e.driver_pid = *pid;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(dev: &str, session: u64, seq: u64) -> RawHeader {
        let mut h = RawHeader::new(Name::new(dev).unwrap());
        h.session = session;
        h.seq = seq;
        h.driver_pid = 42;
        h.period_nanos = 10_000_000;
        h
    }

    fn table() -> DeviceTable {
        DeviceTable::new([(Name::new("a").unwrap(), "a".into(), Some(10_000_000))])
    }

    #[test]
    fn gaps_are_counted_exactly() {
        let mut t = table();
        for (i, seq) in [0u64, 1, 2, 5, 6, 10].iter().enumerate() {
            let (_, a) = t.admit(&header("a", 7, *seq), 0, 1_000 + i as u64);
            assert_eq!(a, Admission::Use);
        }
        let e = &t.entries()[0];
        assert_eq!(e.dropped, 2 + 3);
        assert_eq!(e.received, 6);
        assert_eq!(e.last_seq, 10);
    }

    #[test]
    fn a_restart_is_not_a_gap_and_old_sessions_are_superseded() {
        let mut t = table();
        t.admit(&header("a", 7, 0), 0, 1);
        t.admit(&header("a", 7, 1), 0, 2);
        // New driver (later session) starts at seq 0.
        assert_eq!(t.admit(&header("a", 9, 0), 0, 3).1, Admission::Use);
        // The old one is still publishing during a make-before-break swap.
        assert_eq!(t.admit(&header("a", 7, 2), 0, 4).1, Admission::Superseded);
        assert_eq!(t.admit(&header("a", 9, 1), 0, 5).1, Admission::Use);
        let e = &t.entries()[0];
        assert_eq!(e.dropped, 0);
        assert_eq!(e.restarts, 1);
        assert_eq!(e.superseded, 1);
        // A new session whose first samples were lost counts them.
        t.admit(&header("a", 11, 3), 0, 6);
        assert_eq!(t.entries()[0].dropped, 3);
    }

    #[test]
    fn duplicates_are_ignored() {
        let mut t = table();
        t.admit(&header("a", 7, 4), 0, 1);
        assert_eq!(t.admit(&header("a", 7, 4), 0, 2).1, Admission::Duplicate);
        assert_eq!(t.admit(&header("a", 7, 3), 0, 3).1, Admission::Duplicate);
    }

    #[test]
    fn unknown_devices_join_until_the_table_is_full() {
        let mut t = table();
        for i in 0..MAX_DEVICES + 3 {
            t.admit(&header(&format!("d{i}"), 1, 0), 0, 1);
        }
        assert_eq!(t.entries().len(), MAX_DEVICES);
        assert_eq!(t.untracked, 4);
        assert!(!t.entries()[1].configured);
    }

    #[test]
    fn state_follows_samples_and_nodes() {
        let mut t = table();
        assert_eq!(t.entries()[0].state(0), DeviceState::Gone);
        t.set_live_drivers(&[(Name::new("a").unwrap(), 99)]);
        assert_eq!(t.entries()[0].state(0), DeviceState::Starting);
        assert_eq!(t.entries()[0].driver_pid, 99);
        t.admit(&header("a", 7, 0), 0, 1_000_000_000);
        assert_eq!(t.entries()[0].state(1_005_000_000), DeviceState::Streaming);
        // Silent for more than two periods (20 ms): stale while the node lives...
        assert_eq!(t.entries()[0].state(1_021_000_000), DeviceState::Stale);
        // ...gone once it does not.
        t.set_live_drivers(&[]);
        assert_eq!(t.entries()[0].state(1_021_000_000), DeviceState::Gone);
    }
}
