//! Per-device bookkeeping: which driver session is in force, sequence gaps,
//! rejected samples, rates and bus latency.
//!
//! Every header field comes from an untrusted process: a device id must be a
//! canonical name before it gets a table entry, a session number must be one
//! a driver started on this machine could have, and a device follows the
//! driver that is actually publishing (see [`DeviceTable::admit`]).

use trackbus_schema::{DeviceState, DeviceStatus, MAX_DEVICES, Name, RawHeader, RejectReason};

/// What to do with a sample after the device table has seen its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Use it.
    Use,
    /// It comes from an older driver session than the one in force while
    /// that one is still publishing (a make-before-break swap, or a second
    /// driver with the same id): ignore it.
    Superseded,
    /// Its sequence number is not newer than the last one used: ignore it.
    Duplicate,
    /// The device table is full: ignore it (counted in the bus status).
    Untracked,
    /// The header is impossible (bad device id, session or sequence
    /// number): refused and counted with the reason.
    Refused(RejectReason),
}

const LATENCY_RING: usize = 256;
/// Older sessions remembered per device, to fall back to.
const STANDBY_SESSIONS: usize = 4;
/// A session number is a driver's start time on this machine's monotonic
/// clock: one later than now plus this cannot be real.
pub const SESSION_AHEAD_NANOS: u64 = 1_000_000_000;
/// No driver publishes faster than one sample per microsecond: a sequence
/// number larger than the session's age in microseconds (plus slack) is not
/// one a driver could have reached.
const MIN_SAMPLE_SPACING_NANOS: u64 = 1_000;
const SEQ_SLACK: u64 = 1_000_000;
/// A device that is not in the lab is forgotten after this long silent with
/// no driver node (and at least ten of its periods).
pub const EXPIRE_AFTER_NANOS: u64 = 5_000_000_000;
const EXPIRE_PERIODS: u64 = 10;
/// The longest sample period a device may have (0.1 Hz): longer announced
/// or measured periods are taken as this.
pub const MAX_PERIOD_NANOS: u64 = 10_000_000_000;
/// A standby session silent this long is forgotten.
const STANDBY_FORGET_NANOS: u64 = 10_000_000_000;

/// An older session of a device that is still (or was recently) publishing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Standby {
    session: u64,
    last_seq: u64,
    driver_pid: u32,
    t_last_nanos: u64,
}

/// Whether `h`'s session and sequence number are ones a driver started on
/// this machine could have at fusion-clock `now`.
pub fn plausible_session(h: &RawHeader, now: u64) -> bool {
    if h.session == 0 || h.session > now.saturating_add(SESSION_AHEAD_NANOS) {
        return false;
    }
    let age = now.saturating_sub(h.session);
    h.seq <= age / MIN_SAMPLE_SPACING_NANOS + SEQ_SLACK
}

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
    /// Why the newest refused sample was refused.
    pub last_reject: RejectReason,
    /// The reason of a refusal not yet logged (the summary logs it once).
    pub unlogged_reject: Option<String>,
    /// Fusion-clock time the entry was made (the first sample).
    pub t_first_nanos: u64,
    standby: Vec<Standby>,
    window_start_nanos: u64,
    window_count: u64,
    /// Rate over the last full window, Hz.
    pub rate_hz: f32,
    latency: [u64; LATENCY_RING],
    latency_len: usize,
    latency_next: usize,
    /// Smoothed inter-arrival time, ns, for devices that announce no period.
    measured_period_nanos: f64,
    /// In the lab with `enabled = false`: reported as disabled, not gone,
    /// while no driver streams for it.
    pub disabled: bool,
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
            last_reject: RejectReason::None,
            unlogged_reject: None,
            t_first_nanos: 0,
            standby: Vec::new(),
            window_start_nanos: 0,
            window_count: 0,
            rate_hz: 0.0,
            latency: [0; LATENCY_RING],
            latency_len: 0,
            latency_next: 0,
            measured_period_nanos: 0.0,
            disabled: false,
        }
    }

    /// The expected sample period: the driver's announcement, else the lab's
    /// `rate_hz`, else the measured inter-arrival time, else 100 ms; never
    /// more than [`MAX_PERIOD_NANOS`] (an announcement comes from an
    /// untrusted header, and every deadline is a multiple of it).
    pub fn period_nanos(&self) -> u64 {
        let p = if self.announced_period_nanos > 0 {
            self.announced_period_nanos
        } else if let Some(p) = self.lab_period_nanos {
            p
        } else if self.measured_period_nanos > 0.0 {
            self.measured_period_nanos as u64
        } else {
            100_000_000
        };
        p.min(MAX_PERIOD_NANOS)
    }

    /// The in-force session has sent nothing for two expected periods.
    fn in_force_silent(&self, now: u64) -> bool {
        now.saturating_sub(self.t_last_nanos) > 2 * self.period_nanos()
    }

    /// Remembers (or refreshes) an older session that is publishing.
    fn note_standby(&mut self, h: &RawHeader, t_in: u64) {
        self.standby
            .retain(|s| t_in.saturating_sub(s.t_last_nanos) < STANDBY_FORGET_NANOS);
        if let Some(s) = self.standby.iter_mut().find(|s| s.session == h.session) {
            s.last_seq = s.last_seq.max(h.seq);
            s.t_last_nanos = t_in;
            s.driver_pid = h.driver_pid;
            return;
        }
        self.push_standby(Standby {
            session: h.session,
            last_seq: h.seq,
            driver_pid: h.driver_pid,
            t_last_nanos: t_in,
        });
    }

    /// The session in force, as a standby entry.
    fn in_force(&self) -> Standby {
        Standby {
            session: self.session,
            last_seq: self.last_seq,
            driver_pid: self.driver_pid,
            t_last_nanos: self.t_last_nanos,
        }
    }

    /// Adds a standby session, forgetting the longest-silent one when full.
    fn push_standby(&mut self, s: Standby) {
        if self.standby.len() >= STANDBY_SESSIONS
            && let Some(oldest) =
                (0..self.standby.len()).min_by_key(|&i| self.standby[i].t_last_nanos)
        {
            self.standby.swap_remove(oldest);
        }
        self.standby.push(s);
    }

    /// State at fusion-clock time `now`.
    pub fn state(&self, now: u64) -> DeviceState {
        let silent = self.t_last_nanos == 0
            || now.saturating_sub(self.t_last_nanos) > 2 * self.period_nanos();
        match (self.node_alive, self.t_last_nanos > 0, silent) {
            (_, true, false) => DeviceState::Streaming,
            _ if self.disabled => DeviceState::Disabled,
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
            last_reject: self.last_reject as u32,
        }
    }
}

/// All devices the fusion service knows, lab devices first.
#[derive(Debug, Default)]
pub struct DeviceTable {
    entries: Vec<DeviceEntry>,
    /// Samples from devices that did not fit in the table.
    pub untracked: u64,
    /// Samples refused before reaching any entry (bad device id, or an
    /// impossible session of a device the table does not hold).
    pub invalid: u64,
    /// Why the newest of `invalid` was refused.
    pub last_invalid: RejectReason,
    /// Devices not in the lab that were forgotten after falling silent.
    pub expired: u32,
}

impl DeviceTable {
    /// A table holding the lab's devices: `(id, system, period)`.
    pub fn new(lab_devices: impl IntoIterator<Item = (Name, String, Option<u64>)>) -> Self {
        Self {
            entries: lab_devices
                .into_iter()
                .map(|(id, system, period)| DeviceEntry::new(id, true, system, period))
                .collect(),
            ..Self::default()
        }
    }

    /// Marks the lab devices with `enabled = false`.
    pub fn mark_disabled<'a>(&mut self, ids: impl IntoIterator<Item = &'a Name>) {
        for id in ids {
            if let Some(i) = self.index_of(id) {
                self.entries[i].disabled = true;
            }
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

    fn refuse_invalid(&mut self, why: RejectReason) -> (Option<usize>, Admission) {
        self.invalid += 1;
        self.last_invalid = why;
        (None, Admission::Refused(why))
    }

    /// Looks at a sample's header arriving at fusion-clock `t_in` and decides
    /// whether to use it; updates sessions, gaps and rates. Returns the
    /// device index (when tracked) and the decision.
    ///
    /// Sessions: the newest plausible session is in force while it publishes.
    /// An older session that keeps publishing is remembered; when the session
    /// in force has been silent for two expected periods, the device falls
    /// back to the older one (a second driver started by hand and stopped
    /// again, or a rogue sample with a new session, cannot put a device out).
    pub fn admit(&mut self, h: &RawHeader, sensor: u16, t_in: u64) -> (Option<usize>, Admission) {
        if !h.device.is_valid() {
            return self.refuse_invalid(RejectReason::BadDeviceId);
        }
        let plausible = plausible_session(h, t_in);
        let idx = match self.index_of(&h.device) {
            Some(i) => i,
            None if !plausible => return self.refuse_invalid(RejectReason::ImplausibleSession),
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
        if !plausible {
            e.rejected += 1;
            e.last_reject = RejectReason::ImplausibleSession;
            if e.unlogged_reject.is_none() {
                e.unlogged_reject = Some(format!(
                    "session {} / sequence {} is not one a driver started on this machine could have",
                    h.session, h.seq
                ));
            }
            return (
                Some(idx),
                Admission::Refused(RejectReason::ImplausibleSession),
            );
        }
        if h.session < e.session && !e.in_force_silent(t_in) {
            e.note_standby(h, t_in);
            e.superseded += 1;
            return (Some(idx), Admission::Superseded);
        }
        if h.session != e.session {
            // A newer session takes over, or — the one in force having gone
            // quiet for two periods — an older one that still publishes.
            let fallback = h.session < e.session;
            if e.session != 0 {
                if fallback {
                    tracing::warn!(
                        device = %e.id,
                        silent_pid = e.driver_pid,
                        live_pid = h.driver_pid,
                        "the newest driver session stopped publishing; falling back to an older session that still publishes"
                    );
                } else {
                    tracing::info!(device = %e.id, old_pid = e.driver_pid, new_pid = h.driver_pid, "a new driver session took over");
                }
                e.restarts += 1;
                // The session left may resume later: then it is no gap.
                let left = e.in_force();
                match e.standby.iter().position(|s| s.session == h.session) {
                    Some(k) => {
                        let s = e.standby.swap_remove(k);
                        // A session we fell back from that returns: its
                        // samples since it left are the gap.
                        if !fallback {
                            e.dropped += h.seq.saturating_sub(s.last_seq + 1);
                        }
                    }
                    // Samples 0..seq of a new session were sent while we
                    // were listening and never arrived. (When the fusion
                    // service itself just started, earlier samples were
                    // simply before its time.)
                    None if !fallback => e.dropped += h.seq,
                    None => {}
                }
                e.push_standby(left);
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
        if e.t_first_nanos == 0 {
            e.t_first_nanos = t_in;
        }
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

    /// Forgets devices that are not in the lab once they have been silent
    /// (and without a live driver node) for [`EXPIRE_AFTER_NANOS`], so
    /// garbage ids or drivers long gone never keep a slot. Lab devices are
    /// never removed, and stay first (targets refer to them by index).
    /// Returns how many entries were removed.
    pub fn expire(&mut self, now: u64) -> usize {
        let before = self.entries.len();
        self.entries.retain(|e| {
            let limit = EXPIRE_AFTER_NANOS.max(EXPIRE_PERIODS * e.period_nanos());
            let keep = e.configured
                || e.node_alive
                || now.saturating_sub(e.t_last_nanos) <= limit;
            if !keep {
                tracing::info!(device = %e.id, "forgot a device that is not in the lab and stopped publishing");
            }
            keep
        });
        let removed = before - self.entries.len();
        self.expired = self.expired.saturating_add(removed as u32);
        removed
    }

    /// Counts a refused sample of device `i`, with the reason (logged once
    /// per summary, with the detail of the newest).
    pub fn reject(&mut self, i: usize, why: RejectReason, detail: impl FnOnce() -> String) {
        let e = &mut self.entries[i];
        e.rejected += 1;
        e.last_reject = why;
        if e.unlogged_reject.is_none() {
            e.unlogged_reject = Some(detail());
        }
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
    fn an_older_session_that_keeps_publishing_takes_over_when_the_newest_falls_silent() {
        let mut t = table();
        let ms = 1_000_000u64;
        let base = 10_000 * ms;
        // The supervised driver (session 7) streams at 100 Hz.
        for i in 0..5 {
            t.admit(&header("a", 7, i), 0, base + i * 10 * ms);
        }
        // A second driver with the same id (session 9) starts and runs...
        assert_eq!(
            t.admit(&header("a", 9, 0), 0, base + 50 * ms).1,
            Admission::Use
        );
        assert_eq!(
            t.admit(&header("a", 7, 5), 0, base + 51 * ms).1,
            Admission::Superseded
        );
        assert_eq!(
            t.admit(&header("a", 9, 1), 0, base + 60 * ms).1,
            Admission::Use
        );
        // ...and stops. Within two periods the old driver is still superseded;
        assert_eq!(
            t.admit(&header("a", 7, 6), 0, base + 75 * ms).1,
            Admission::Superseded
        );
        // after two silent periods of session 9 it is in force again.
        assert_eq!(
            t.admit(&header("a", 7, 7), 0, base + 81 * ms).1,
            Admission::Use
        );
        let e = &t.entries()[0];
        assert_eq!(e.session, 7);
        assert_eq!(e.dropped, 0, "a fallback is not a gap");
        assert_eq!(
            t.admit(&header("a", 7, 8), 0, base + 91 * ms).1,
            Admission::Use
        );
        // Session 9 coming back takes over again.
        assert_eq!(
            t.admit(&header("a", 9, 2), 0, base + 95 * ms).1,
            Admission::Use
        );
        assert_eq!(t.entries()[0].dropped, 0);
    }

    #[test]
    fn impossible_sessions_and_sequences_cannot_win() {
        let mut t = table();
        let now = 10_000_000_000u64;
        t.admit(&header("a", 7, 0), 0, now);
        let (_, a) = t.admit(&header("a", u64::MAX, 0), 0, now + 1);
        assert_eq!(a, Admission::Refused(RejectReason::ImplausibleSession));
        // A session a second or more ahead of the clock is not a driver start.
        let (_, a) = t.admit(&header("a", now + 2_000_000_000, 0), 0, now + 2);
        assert_eq!(a, Admission::Refused(RejectReason::ImplausibleSession));
        // Neither is a sequence number beyond one sample per microsecond.
        let (_, a) = t.admit(&header("a", now - 1_000_000_000, u64::MAX / 2), 0, now + 3);
        assert_eq!(a, Admission::Refused(RejectReason::ImplausibleSession));
        let e = &t.entries()[0];
        assert_eq!((e.session, e.rejected, e.dropped), (7, 3, 0));
        assert_eq!(e.last_reject, RejectReason::ImplausibleSession);
        assert_eq!(t.admit(&header("a", 7, 1), 0, now + 4).1, Admission::Use);
        // An unknown device with an impossible session gets no entry.
        let (i, _) = t.admit(&header("zz", u64::MAX, 0), 0, now + 5);
        assert!(i.is_none());
        assert_eq!(t.entries().len(), 1);
        assert_eq!(t.invalid, 1);
    }

    #[test]
    fn corrupt_ids_get_no_entry_and_strangers_expire() {
        let mut t = table();
        let mut h = header("b", 7, 0);
        // A name with garbage after its terminator.
        let mut bytes = [0u8; 32];
        bytes[0] = b'b';
        bytes[9] = 0xff;
        h.device = Name::from_raw_bytes(bytes);
        assert_eq!(
            t.admit(&h, 0, 1).1,
            Admission::Refused(RejectReason::BadDeviceId)
        );
        assert_eq!(t.entries().len(), 1);
        assert_eq!((t.invalid, t.last_invalid), (1, RejectReason::BadDeviceId));
        // A stranger joins, falls silent, and is forgotten; the lab device stays.
        let s = 1_000_000_000u64;
        t.admit(&header("b", 7, 0), 0, 10 * s);
        assert_eq!(t.entries().len(), 2);
        assert_eq!(t.expire(11 * s), 0, "not silent long enough");
        assert_eq!(t.expire(16 * s), 1);
        assert_eq!(t.entries().len(), 1);
        assert_eq!(t.entries()[0].id.as_str(), "a");
        assert_eq!(t.expired, 1);
    }

    #[test]
    fn an_absurd_announced_period_overflows_no_deadline() {
        let mut t = table();
        let mut h = header("a", 7, 0);
        h.period_nanos = u64::MAX;
        assert_eq!(t.admit(&h, 0, 1_000).1, Admission::Use);
        let e = &t.entries()[0];
        assert_eq!(e.period_nanos(), MAX_PERIOD_NANOS);
        // Neither the state nor expiry overflow (debug builds would panic).
        assert_eq!(e.state(u64::MAX), DeviceState::Gone);
        assert_eq!(t.expire(u64::MAX), 0);
        h.seq = 1;
        assert_eq!(t.admit(&h, 0, u64::MAX / 2).1, Admission::Use);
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
