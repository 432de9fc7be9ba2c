//! From frames to sweeps, and from sweeps to the angle sets a pose is
//! solved from: sweeps are assembled from SYNC, HIT and END frames (a hit
//! belongs to the sweep whose counter it carries), each photodiode's newest
//! angle per axis is kept, and a solve is due after every sweep (120 Hz at
//! 3600 rpm) or after every vertical sweep (one per rotation, 60 Hz).

use trackbus_support::lab::lighthouse::UpdateMode;

use crate::angles::SweepConvention;
use crate::solve::Observation;
use crate::wire::Frame;

/// Most photodiodes a sweep can report (sensor ids are a byte).
pub const MAX_SENSORS: usize = 256;

/// A 32-bit board counter made monotonic (it wraps every 89 s at 48 MHz).
#[derive(Debug, Clone, Copy, Default)]
pub struct Unwrap {
    last: Option<u32>,
    high: u64,
}

impl Unwrap {
    /// The 64-bit count of `t`, assuming it is less than half a wrap from
    /// the previous one (earlier or later).
    pub fn unwrap(&mut self, t: u32) -> u64 {
        if let Some(last) = self.last {
            let forward = t.wrapping_sub(last);
            if forward < 1 << 31 {
                if t < last {
                    self.high += 1 << 32;
                }
            } else {
                // Slightly earlier than the last one (perhaps across a
                // wrap): its value, without moving the state back.
                let back = u64::from(last.wrapping_sub(t));
                return (self.high + u64::from(last)).saturating_sub(back);
            }
        }
        self.last = Some(t);
        self.high + u64::from(t)
    }
}

/// Maps board time to the host's monotonic clock: the offset between them
/// is the smallest seen (arrival time minus board time) over the last two
/// windows, so USB and scheduling delays, which only ever add, drop out.
#[derive(Debug, Clone)]
pub struct BoardClock {
    window_nanos: u64,
    window_start: u64,
    current: Option<i128>,
    previous: Option<i128>,
}

impl BoardClock {
    /// A clock whose offset estimate forgets what is older than two
    /// windows of `window_nanos`.
    pub fn new(window_nanos: u64) -> Self {
        Self {
            window_nanos,
            window_start: 0,
            current: None,
            previous: None,
        }
    }

    /// Forgets everything (the board restarted).
    pub fn reset(&mut self) {
        self.current = None;
        self.previous = None;
    }

    /// A frame made at board time `board_nanos` arrived at `host_nanos`.
    /// An offset more than [`BoardClock::JUMP_NANOS`] from the estimate
    /// means the board restarted (its counter began again) or a stall
    /// delivered old frames: the estimate starts over from it, and the
    /// smallest delay wins again from there.
    pub fn observe(&mut self, board_nanos: u64, host_nanos: u64) {
        let off = i128::from(host_nanos) - i128::from(board_nanos);
        if let Some(est) = self.offset()
            && (off - est).abs() > i128::from(Self::JUMP_NANOS)
        {
            self.reset();
            self.window_start = host_nanos;
        }
        if host_nanos.saturating_sub(self.window_start) > self.window_nanos {
            self.previous = self.current;
            self.current = None;
            self.window_start = host_nanos;
        }
        self.current = Some(self.current.map_or(off, |c| c.min(off)));
    }

    /// Larger changes of the offset than this restart the estimate, ns.
    pub const JUMP_NANOS: u64 = 100_000_000;

    fn offset(&self) -> Option<i128> {
        match (self.current, self.previous) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (Some(a), None) | (None, Some(a)) => Some(a),
            (None, None) => None,
        }
    }

    /// Host time of board time `board_nanos`, once anything was observed.
    pub fn host(&self, board_nanos: f64) -> Option<u64> {
        let off = self.offset()?;
        let t = board_nanos.round() as i128 + off;
        u64::try_from(t).ok()
    }
}

/// One photodiode hit within a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepHit {
    /// Photodiode.
    pub sensor: u8,
    /// Centre of the pulse after the sync, ticks.
    pub dt_ticks: f64,
    /// Pulse width, ticks.
    pub width_ticks: u16,
}

/// A finished sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// Base station.
    pub station: u8,
    /// 0 horizontal, 1 vertical.
    pub axis: u8,
    /// Sync pulse, board ticks (unwrapped).
    pub t_sync_ticks: u64,
    /// The hits, at most one per photodiode.
    pub hits: Vec<SweepHit>,
    /// Hits the board said it saw (from END), if it said.
    pub board_hits: Option<u8>,
}

/// What assembling sweeps skipped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssemblyCounters {
    /// Sweeps finished.
    pub sweeps: u64,
    /// Sweeps finished by the next SYNC because their END was lost.
    pub missing_end: u64,
    /// Hits for a sweep other than the open one (its SYNC was lost).
    pub orphan_hits: u64,
    /// Hits later than a sweep lasts after their sync.
    pub late_hits: u64,
    /// Second hits of one photodiode in one sweep (reflections).
    pub duplicate_hits: u64,
    /// SYNC frames with an axis other than 0 or 1.
    pub bad_axis: u64,
    /// Sweeps with fewer hits than their END announced (HIT frames lost).
    pub lost_hits: u64,
}

/// Builds sweeps out of frames.
#[derive(Debug, Clone)]
pub struct Assembler {
    tick_hz: f64,
    sweep_ticks: f64,
    clock: Unwrap,
    open: Option<(u8, Sweep)>,
    counters: AssemblyCounters,
}

impl Assembler {
    /// An assembler for a board counting at `tick_hz` under `conv`.
    pub fn new(tick_hz: f64, conv: &SweepConvention) -> Self {
        Self {
            tick_hz,
            sweep_ticks: conv.sweep_s() * tick_hz,
            clock: Unwrap::default(),
            open: None,
            counters: AssemblyCounters::default(),
        }
    }

    /// The counter frequency in use.
    pub fn tick_hz(&self) -> f64 {
        self.tick_hz
    }

    /// Uses another counter frequency (from the board's INFO frame).
    pub fn set_tick_hz(&mut self, tick_hz: f64, conv: &SweepConvention) {
        self.tick_hz = tick_hz;
        self.sweep_ticks = conv.sweep_s() * tick_hz;
    }

    /// Counters so far.
    pub fn counters(&self) -> AssemblyCounters {
        self.counters
    }

    /// Forgets the open sweep (after a reconnect).
    pub fn reset(&mut self) {
        self.open = None;
        self.clock = Unwrap::default();
    }

    /// Board time of a raw counter value, ticks (unwrapped).
    pub fn unwrap(&mut self, t: u32) -> u64 {
        self.clock.unwrap(t)
    }

    /// Takes one frame; a sweep it finishes is returned.
    pub fn push(&mut self, frame: &Frame) -> Option<Sweep> {
        match *frame {
            Frame::Info { .. } => None,
            Frame::Sync {
                sweep,
                station,
                axis,
                t_sync,
                ..
            } => {
                let done = self.open.take().map(|(_, s)| {
                    self.counters.missing_end += 1;
                    s
                });
                if axis > 1 {
                    self.counters.bad_axis += 1;
                } else {
                    let t = self.clock.unwrap(t_sync);
                    self.open = Some((
                        sweep,
                        Sweep {
                            station,
                            axis,
                            t_sync_ticks: t,
                            hits: Vec::new(),
                            board_hits: None,
                        },
                    ));
                }
                done.inspect(|_| self.counters.sweeps += 1)
            }
            Frame::Hit {
                sweep,
                sensor,
                width,
                t_rise,
            } => {
                let Some((open_id, s)) = self.open.as_mut() else {
                    self.counters.orphan_hits += 1;
                    return None;
                };
                if *open_id != sweep {
                    self.counters.orphan_hits += 1;
                    return None;
                }
                let sync_raw = (s.t_sync_ticks & 0xFFFF_FFFF) as u32;
                let dt = f64::from(t_rise.wrapping_sub(sync_raw)) + f64::from(width) / 2.0;
                if dt > self.sweep_ticks {
                    self.counters.late_hits += 1;
                    return None;
                }
                if s.hits.iter().any(|h| h.sensor == sensor) {
                    self.counters.duplicate_hits += 1;
                    return None;
                }
                s.hits.push(SweepHit {
                    sensor,
                    dt_ticks: dt,
                    width_ticks: width,
                });
                None
            }
            Frame::End { sweep, hits, .. } => {
                match self.open.take() {
                    Some((id, mut s)) if id == sweep => {
                        s.board_hits = Some(hits);
                        if s.hits.len() < usize::from(hits) {
                            self.counters.lost_hits += 1;
                        }
                        self.counters.sweeps += 1;
                        Some(s)
                    }
                    other => {
                        // An END for another sweep: the open one (if any)
                        // stays open for its own END or the next SYNC.
                        self.open = other;
                        None
                    }
                }
            }
        }
    }
}

/// The newest angle of one photodiode on one axis.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Latest {
    sweep: u64,
    angle: f64,
    t_ticks: f64,
}

/// What to solve, after a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Due {
    /// The angles, one entry per photodiode seen by either sweep.
    pub observations: Vec<Observation>,
    /// Mean board time of the hits used, ticks: the pose's sample time.
    pub t_ticks: f64,
}

/// Keeps the newest angles and says when a solve is due.
#[derive(Debug, Clone)]
pub struct Angles {
    conv: SweepConvention,
    update: UpdateMode,
    station: u8,
    latest: Vec<[Option<Latest>; 2]>,
    /// Index of the newest sweep per axis and its sync time (ticks).
    last_sweep: [Option<(u64, u64)>; 2],
    sweeps: u64,
    /// Sweeps of other stations, ignored.
    pub other_station: u64,
}

impl Angles {
    /// Angles for `station`'s sweeps under `conv`.
    pub fn new(conv: SweepConvention, update: UpdateMode, station: u8) -> Self {
        Self {
            conv,
            update,
            station,
            latest: vec![[None, None]; MAX_SENSORS],
            last_sweep: [None, None],
            sweeps: 0,
            other_station: 0,
        }
    }

    /// The convention in use.
    pub fn convention(&self) -> &SweepConvention {
        &self.conv
    }

    /// Forgets every angle (after a reconnect).
    pub fn reset(&mut self) {
        self.latest.iter_mut().for_each(|l| *l = [None, None]);
        self.last_sweep = [None, None];
    }

    /// Takes a finished sweep (ticks at `tick_hz`); returns the solve it
    /// makes due, if any.
    pub fn push(&mut self, s: &Sweep, tick_hz: f64) -> Option<Due> {
        if s.station != self.station {
            self.other_station += 1;
            return None;
        }
        let axis = usize::from(s.axis.min(1));
        self.sweeps += 1;
        let k = self.sweeps;
        // A photodiode not hit by this sweep has no angle on this axis now.
        for l in self.latest.iter_mut() {
            l[axis] = None;
        }
        for h in &s.hits {
            let dt_s = h.dt_ticks / tick_hz;
            self.latest[usize::from(h.sensor)][axis] = Some(Latest {
                sweep: k,
                angle: self.conv.angle(axis, dt_s),
                t_ticks: s.t_sync_ticks as f64 + h.dt_ticks,
            });
        }
        self.last_sweep[axis] = Some((k, s.t_sync_ticks));
        let other = 1 - axis;
        // The other axis's sweep must be the one just before this one, no
        // more than a sweep and a half earlier.
        let paired = self.last_sweep[other].is_some_and(|(ko, t)| {
            ko + 1 == k
                && (s.t_sync_ticks.saturating_sub(t) as f64) <= 1.5 * self.conv.sweep_s() * tick_hz
        });
        let due = match self.update {
            UpdateMode::Sweep => paired,
            UpdateMode::Rotation => paired && axis == 1,
        };
        if !due {
            return None;
        }
        let mut observations = Vec::new();
        let mut t_sum = 0.0;
        let mut t_n = 0usize;
        for (sensor, l) in self.latest.iter().enumerate() {
            let pick = |x: Option<Latest>| x.filter(|x| x.sweep + 1 >= k);
            let (h, v) = (pick(l[0]), pick(l[1]));
            if h.is_none() && v.is_none() {
                continue;
            }
            for x in [h, v].into_iter().flatten() {
                t_sum += x.t_ticks;
                t_n += 1;
            }
            observations.push(Observation {
                sensor,
                h: h.map(|x| x.angle),
                v: v.map(|x| x.angle),
            });
        }
        if t_n == 0 {
            return Some(Due {
                observations,
                t_ticks: s.t_sync_ticks as f64,
            });
        }
        Some(Due {
            observations,
            t_ticks: t_sum / t_n as f64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_counter_unwraps_forwards_and_a_little_backwards() {
        let mut u = Unwrap::default();
        assert_eq!(u.unwrap(u32::MAX - 10), u64::from(u32::MAX - 10));
        assert_eq!(u.unwrap(5), (1u64 << 32) + 5);
        assert_eq!(u.unwrap(u32::MAX - 2), u64::from(u32::MAX - 2));
        assert_eq!(u.unwrap(100), (1u64 << 32) + 100);
    }

    #[test]
    fn the_clock_keeps_the_smallest_delay() {
        let mut c = BoardClock::new(1_000_000_000);
        c.observe(1_000, 5_000 + 300);
        c.observe(2_000, 6_000 + 50);
        c.observe(3_000, 7_000 + 900);
        assert_eq!(c.host(10_000.0), Some(14_050));
    }

    #[test]
    fn the_clock_follows_a_board_restart() {
        let mut c = BoardClock::new(1_000_000_000);
        let s = 1_000_000_000u64;
        c.observe(50 * s, 60 * s + 100);
        assert_eq!(c.host((50 * s) as f64), Some(60 * s + 100));
        // The board restarted: its counter is near 0 again.
        c.observe(1_000, 61 * s + 1_000 + 80);
        assert_eq!(c.host(2_000.0), Some(61 * s + 2_000 + 80));
    }

    fn conv() -> SweepConvention {
        SweepConvention::paper(1.0 / 60.0)
    }

    fn sweep(axis: u8, t: u64, hits: &[(u8, f64)]) -> Sweep {
        Sweep {
            station: 0,
            axis,
            t_sync_ticks: t,
            hits: hits
                .iter()
                .map(|&(sensor, dt)| SweepHit {
                    sensor,
                    dt_ticks: dt,
                    width_ticks: 0,
                })
                .collect(),
            board_hits: None,
        }
    }

    #[test]
    fn per_sweep_updates_pair_each_sweep_with_the_one_before() {
        let tick = 1e6;
        let half = 8333u64;
        let mut a = Angles::new(conv(), UpdateMode::Sweep, 0);
        assert!(
            a.push(&sweep(0, 0, &[(0, 100.0), (1, 200.0)]), tick)
                .is_none()
        );
        let d = a.push(&sweep(1, half, &[(0, 300.0)]), tick).unwrap();
        assert_eq!(d.observations.len(), 2);
        assert_eq!(d.observations[0].sensor, 0);
        assert!(d.observations[0].h.is_some() && d.observations[0].v.is_some());
        assert!(d.observations[1].v.is_none());
        // The next horizontal sweep misses sensor 1: it has no angle left.
        let d = a.push(&sweep(0, 2 * half, &[(0, 110.0)]), tick).unwrap();
        assert_eq!(d.observations.len(), 1);
        // A gap (a lost sweep) breaks the pairing.
        assert!(a.push(&sweep(0, 4 * half, &[(0, 110.0)]), tick).is_none());
    }

    #[test]
    fn per_rotation_updates_come_after_vertical_sweeps_only() {
        let tick = 1e6;
        let half = 8333u64;
        let mut a = Angles::new(conv(), UpdateMode::Rotation, 0);
        let mut due = 0;
        for k in 0..10u64 {
            if a.push(&sweep((k % 2) as u8, k * half, &[(0, 50.0)]), tick)
                .is_some()
            {
                due += 1;
                assert_eq!(k % 2, 1);
            }
        }
        assert_eq!(due, 5);
        let mut other = sweep(1, 99 * half, &[]);
        other.station = 1;
        assert!(a.push(&other, tick).is_none());
        assert_eq!(a.other_station, 1);
    }

    #[test]
    fn hits_of_a_lost_sync_are_not_paired_with_the_wrong_sweep() {
        let c = conv();
        let mut asm = Assembler::new(1e6, &c);
        let sync = |sweep, t| Frame::Sync {
            sweep,
            station: 0,
            axis: 0,
            flags: 0,
            t_sync: t,
        };
        let hit = |sweep, t| Frame::Hit {
            sweep,
            sensor: 0,
            width: 10,
            t_rise: t,
        };
        assert!(asm.push(&sync(1, 1000)).is_none());
        assert!(asm.push(&hit(1, 2000)).is_none());
        // Sync 2 is lost; its hit must not join sweep 1.
        assert!(asm.push(&hit(2, 10_000)).is_none());
        let s = asm
            .push(&Frame::End {
                sweep: 1,
                station: 0,
                axis: 0,
                hits: 1,
                t_end: 9000,
            })
            .unwrap();
        assert_eq!(s.hits.len(), 1);
        assert_eq!(s.hits[0].dt_ticks, 1005.0);
        assert_eq!(asm.counters().orphan_hits, 1);
        // A hit later than a sweep lasts is refused.
        asm.push(&sync(3, 20_000));
        asm.push(&hit(3, 20_000 + 9000));
        assert_eq!(asm.counters().late_hits, 1);
    }
}
