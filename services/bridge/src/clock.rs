//! NTP-style estimation of a peer's clock offset.
//!
//! One exchange: this bridge stamps `t1` and sends a request; the peer stamps
//! `t2` on arrival and `t3` just before it replies; this bridge stamps `t4`
//! on the reply's arrival. With `θ = peer − local`:
//!
//! ```text
//! θ = ((t2 − t1) + (t3 − t4)) / 2        δ = (t4 − t1) − (t3 − t2)
//! ```
//!
//! Whatever the two one-way delays are, the true offset lies within
//! `θ ± δ/2` (exactly, up to the clocks' drift during the exchange). Delays
//! from queueing and scheduling only ever add to δ, so of the exchanges in a
//! sliding window the one with the smallest round trip is the best estimate
//! (minimum-delay filtering, as NTP's clock filter); its `δ/2` is the
//! uncertainty reported. The window slides, so the estimate follows drift.

use std::collections::VecDeque;

/// One finished exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    /// Peer clock minus local clock, ns.
    pub offset_nanos: i64,
    /// Round trip less the peer's own time, ns.
    pub delay_nanos: u64,
    /// Local clock at `t4`.
    pub t_local_nanos: u64,
}

impl Exchange {
    /// The exchange of stamps `t1..t4` (`t1`, `t4` local; `t2`, `t3` the
    /// peer's); `None` when they are impossible (a reply before its request,
    /// a peer that replied before it received).
    pub fn of(t1: u64, t2: u64, t3: u64, t4: u64) -> Option<Self> {
        if t4 < t1 || t3 < t2 {
            return None;
        }
        let (t1, t2, t3, t4) = (t1 as i128, t2 as i128, t3 as i128, t4 as i128);
        let delay = (t4 - t1) - (t3 - t2);
        if delay < 0 {
            return None;
        }
        let offset = ((t2 - t1) + (t3 - t4)) / 2;
        Some(Self {
            offset_nanos: i64::try_from(offset).ok()?,
            delay_nanos: u64::try_from(delay).ok()?,
            t_local_nanos: u64::try_from(t4).ok()?,
        })
    }
}

/// The estimate of one peer's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Estimate {
    /// Peer clock minus local clock, ns.
    pub offset_nanos: i64,
    /// The true offset lies within `offset ± uncertainty`, ns.
    pub uncertainty_nanos: u64,
    /// Round trip of the newest exchange, ns.
    pub rtt_nanos: u64,
}

/// Sliding-window minimum-delay filter over a peer's exchanges.
#[derive(Debug, Clone)]
pub struct ClockFilter {
    window: VecDeque<Exchange>,
    capacity: usize,
    max_age_nanos: u64,
    /// Exchanges taken.
    pub exchanges: u64,
}

impl ClockFilter {
    /// A filter over the newest `capacity` exchanges no older than
    /// `max_age_nanos`.
    pub fn new(capacity: usize, max_age_nanos: u64) -> Self {
        Self {
            window: VecDeque::with_capacity(capacity.max(1)),
            capacity: capacity.max(1),
            max_age_nanos,
            exchanges: 0,
        }
    }

    /// Takes one exchange.
    pub fn add(&mut self, e: Exchange) {
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back(e);
        self.exchanges += 1;
    }

    /// The estimate at local time `now`: the exchange of least delay among
    /// the recent ones; `None` before the first (or after all aged out).
    pub fn estimate(&mut self, now: u64) -> Option<Estimate> {
        while self
            .window
            .front()
            .is_some_and(|e| now.saturating_sub(e.t_local_nanos) > self.max_age_nanos)
        {
            self.window.pop_front();
        }
        let best = self.window.iter().min_by_key(|e| e.delay_nanos)?;
        let newest = self.window.back()?;
        Some(Estimate {
            offset_nanos: best.offset_nanos,
            uncertainty_nanos: best.delay_nanos.div_ceil(2),
            rtt_nanos: newest.delay_nanos,
        })
    }
}

/// The clock requests this bridge sent and that may still be answered.
///
/// A request carries a random nonce, not `t1`: `t1` stays here, so a reply
/// is an exchange only if it echoes the nonce of a request still
/// outstanding, and then with the `t1` this bridge took, never one the
/// reply claims. A request goes to every peer, so each peer domain may
/// answer it once (at most `max_answers` domains); a second answer of the
/// same domain (a replay), an answer to a request that expired, and one
/// whose nonce was never sent (forged) match nothing and are counted in
/// [`Pending::unmatched`]. At most `capacity` requests are kept (the oldest
/// is forgotten first) and none longer than `max_age_nanos`.
#[derive(Debug, Clone)]
pub struct Pending {
    out: VecDeque<Outstanding>,
    capacity: usize,
    max_answers: usize,
    max_age_nanos: u64,
    /// Replies that matched no outstanding request, dropped.
    pub unmatched: u64,
    /// Requests forgotten with no answer at all.
    pub unanswered: u64,
}

#[derive(Debug, Clone)]
struct Outstanding {
    nonce: u64,
    t1: u64,
    answered: Vec<u32>,
}

impl Pending {
    /// Room for `capacity` outstanding requests of at most `max_age_nanos`,
    /// each answered by at most `max_answers` peer domains.
    pub fn new(capacity: usize, max_answers: usize, max_age_nanos: u64) -> Self {
        Self {
            out: VecDeque::with_capacity(capacity.max(1)),
            capacity: capacity.max(1),
            max_answers,
            max_age_nanos,
            unmatched: 0,
            unanswered: 0,
        }
    }

    fn forget_front(&mut self) {
        if let Some(o) = self.out.pop_front()
            && o.answered.is_empty()
        {
            self.unanswered += 1;
        }
    }

    /// Forgets the requests older than the maximum age at `now`.
    pub fn expire(&mut self, now: u64) {
        while self
            .out
            .front()
            .is_some_and(|o| now.saturating_sub(o.t1) > self.max_age_nanos)
        {
            self.forget_front();
        }
    }

    /// Records the request with `nonce` sent at local time `t1`.
    pub fn sent(&mut self, nonce: u64, t1: u64) {
        self.expire(t1);
        if self.out.len() == self.capacity {
            self.forget_front();
        }
        self.out.push_back(Outstanding {
            nonce,
            t1,
            answered: Vec::new(),
        });
    }

    /// Requests outstanding.
    pub fn len(&self) -> usize {
        self.out.len()
    }

    /// Whether no request is outstanding.
    pub fn is_empty(&self) -> bool {
        self.out.is_empty()
    }

    /// The `t1` of the request `nonce` as answered by peer `domain` at
    /// local time `t4`; `None` (counted) when the reply matches no
    /// outstanding request or this domain answered it already.
    pub fn answer(&mut self, nonce: u64, domain: u32, t4: u64) -> Option<u64> {
        self.expire(t4);
        let max_answers = self.max_answers;
        let found = self
            .out
            .iter_mut()
            .find(|o| o.nonce == nonce)
            .filter(|o| !o.answered.contains(&domain) && o.answered.len() < max_answers)
            .map(|o| {
                o.answered.push(domain);
                o.t1
            });
        if found.is_none() {
            self.unmatched += 1;
        }
        found
    }
}

/// A peer stamp `remote` in the local clock, for offset `offset_nanos`
/// (peer − local); 0 (an unset stamp) stays 0.
pub fn to_local(remote: u64, offset_nanos: i64) -> u64 {
    if remote == 0 {
        return 0;
    }
    let v = i128::from(remote) - i128::from(offset_nanos);
    u64::try_from(v.max(1)).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A simulated exchange over a link with one-way delays `up` and `down`
    /// to a peer whose clock is `offset` ahead and that takes `hold` to
    /// answer.
    fn exchange(t1: u64, offset: i64, up: u64, hold: u64, down: u64) -> Exchange {
        let t2 = (t1 as i64 + up as i64 + offset) as u64;
        let t3 = t2 + hold;
        let t4 = t1 + up + hold + down;
        Exchange::of(t1, t2, t3, t4).unwrap()
    }

    #[test]
    fn symmetric_delays_give_the_exact_offset() {
        let e = exchange(1_000_000, 5_000_000, 100_000, 20_000, 100_000);
        assert_eq!(e.offset_nanos, 5_000_000);
        assert_eq!(e.delay_nanos, 200_000);
    }

    #[test]
    fn the_true_offset_is_within_half_the_delay_whatever_the_asymmetry() {
        for (up, down) in [(1_000, 400_000), (400_000, 1_000), (50_000, 60_000)] {
            let e = exchange(10_000_000, -3_000_000, up, 5_000, down);
            let err = (e.offset_nanos - -3_000_000).unsigned_abs();
            assert!(err <= e.delay_nanos.div_ceil(2), "{e:?}");
        }
    }

    #[test]
    fn the_least_delayed_exchange_wins_and_old_ones_age_out() {
        let mut f = ClockFilter::new(8, 1_000_000_000);
        assert_eq!(f.estimate(0), None);
        // A queued (asymmetric, slow) exchange, then a clean one.
        f.add(exchange(1_000, 7_000, 900_000, 1_000, 10_000));
        f.add(exchange(2_000_000, 7_000, 20_000, 1_000, 20_000));
        f.add(exchange(3_000_000, 7_000, 10_000, 1_000, 700_000));
        let e = f.estimate(4_000_000).unwrap();
        assert_eq!(e.offset_nanos, 7_000);
        assert_eq!(e.uncertainty_nanos, 20_000);
        assert_eq!(e.rtt_nanos, 710_000);
        // Two seconds later only the last is young enough.
        let e = f
            .estimate(3_000_000 + 710_000 + 1_000 + 1_000_000_000)
            .unwrap();
        assert_eq!(e.uncertainty_nanos, 355_000);
        assert_eq!(f.estimate(10_000_000_000), None);
    }

    #[test]
    fn impossible_stamps_are_no_exchange() {
        assert_eq!(Exchange::of(10, 5, 4, 20), None);
        assert_eq!(Exchange::of(10, 5, 6, 9), None);
        // Peer held it longer than the whole round trip.
        assert_eq!(Exchange::of(10, 100, 200, 20), None);
    }

    #[test]
    fn only_replies_to_outstanding_requests_are_exchanges() {
        let mut p = Pending::new(4, 2, 1_000);
        p.sent(11, 100);
        // Forged: a nonce never sent.
        assert_eq!(p.answer(12, 7, 150), None);
        // Genuine: the t1 kept here, whatever the reply says.
        assert_eq!(p.answer(11, 7, 150), Some(100));
        // Replayed: the same domain again.
        assert_eq!(p.answer(11, 7, 160), None);
        // A second peer answers the same request; a third is one too many.
        assert_eq!(p.answer(11, 8, 170), Some(100));
        assert_eq!(p.answer(11, 9, 170), None);
        assert_eq!(p.unmatched, 3);
        // Too late: the request expired.
        p.sent(21, 2_000);
        assert_eq!(p.answer(21, 7, 3_001), None);
        assert!(p.is_empty());
        assert_eq!((p.unmatched, p.unanswered), (4, 1));
        // Bounded: the oldest request is forgotten first.
        for n in 0..10 {
            p.sent(100 + n, 5_000 + n);
        }
        assert_eq!(p.len(), 4);
        assert_eq!(p.answer(100, 7, 5_010), None);
        assert_eq!(p.answer(109, 7, 5_010), Some(5_009));
    }

    #[test]
    fn conversion_keeps_unset_stamps_and_saturates() {
        assert_eq!(to_local(0, 5), 0);
        assert_eq!(to_local(1_000, 400), 600);
        assert_eq!(to_local(1_000, -400), 1_400);
        assert_eq!(to_local(10, 1_000), 1);
        assert_eq!(to_local(u64::MAX, -5), u64::MAX);
    }
}
