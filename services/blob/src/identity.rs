//! LED identity from frame to frame.
//!
//! The fusion service needs LED 0 and LED 1 to be the same physical LEDs
//! in every sample (the yaw of eq. 8 is the angle from LED 0 to LED 1). The
//! rule:
//!
//! - **At the start** (the first good frame, or after the track was lost),
//!   LEDs are numbered left to right in the image: LED 0 has the smallest u
//!   (ties: the smaller v). Hold the hand the documented way round when the
//!   driver starts.
//! - **Then** each LED's position is predicted at the new frame's time with
//!   a constant velocity (from its last two good frames), and the blobs are
//!   given to the LEDs by the assignment with the least total squared
//!   distance to the predictions (every assignment is tried: at most 4! of
//!   them). A crossing, or a near-crossing where the LEDs merge into one
//!   blob for a few frames (those frames are refused for their blob count),
//!   keeps the identities: the prediction carries each LED across.
//! - **The track is lost**, and numbering starts again left to right, when
//!   a good frame comes more than `track_timeout_ms` after the last one, or
//!   when the best assignment moves an LED more than `max_jump_px` from its
//!   prediction. Each restart is counted (`reacquired` in the driver's
//!   summary) so a lab sees how often identity could have changed.

// Positions, velocities and predictions are parallel arrays by LED.
#![allow(clippy::needless_range_loop)]

use trackbus_support::lab::blob::MAX_LEDS;

/// How a frame's blobs were given their LED numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Assigned {
    /// Continued the track: nearest to the predictions.
    Tracked,
    /// First frame: numbered left to right.
    Started,
    /// The track was lost (timeout or jump) and numbering started again.
    Reacquired(LostBecause),
}

/// Why a track was lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LostBecause {
    /// No good frame for longer than the timeout.
    Timeout,
    /// An LED would have jumped farther than `max_jump_px`.
    Jump,
}

#[derive(Debug, Clone, Copy)]
struct Track {
    pos: [[f64; 2]; MAX_LEDS],
    vel: [[f64; 2]; MAX_LEDS],
    has_vel: bool,
    t_nanos: u64,
}

/// Keeps LED identities across frames.
#[derive(Debug, Clone)]
pub struct LedTracker {
    leds: usize,
    max_jump_px: f64,
    timeout_nanos: u64,
    perms: Vec<[u8; MAX_LEDS]>,
    track: Option<Track>,
}

impl LedTracker {
    /// A tracker of `leds` LEDs (1 to [`MAX_LEDS`]).
    pub fn new(leds: usize, max_jump_px: f64, timeout_nanos: u64) -> Self {
        let leds = leds.clamp(1, MAX_LEDS);
        Self {
            leds,
            max_jump_px,
            timeout_nanos,
            perms: permutations(leds),
            track: None,
        }
    }

    /// Forgets the track: the next frame is numbered left to right.
    pub fn reset(&mut self) {
        self.track = None;
    }

    /// Gives the `leds` blobs `at` of a good frame taken at `t_nanos` their
    /// LED numbers: `order[i]` is the index in `at` of LED `i`.
    /// `at.len()` must be the tracker's LED count.
    pub fn assign(&mut self, t_nanos: u64, at: &[[f64; 2]]) -> ([usize; MAX_LEDS], Assigned) {
        debug_assert_eq!(at.len(), self.leds);
        let n = self.leds.min(at.len());
        let how = match &self.track {
            None => Assigned::Started,
            Some(tr) if t_nanos.saturating_sub(tr.t_nanos) > self.timeout_nanos => {
                Assigned::Reacquired(LostBecause::Timeout)
            }
            Some(_) => Assigned::Tracked,
        };
        let mut order = [0usize; MAX_LEDS];
        if how == Assigned::Tracked
            && let Some(tr) = self.track
        {
            let dt = t_nanos.saturating_sub(tr.t_nanos) as f64 * 1e-9;
            let mut pred = tr.pos;
            if tr.has_vel {
                for i in 0..n {
                    pred[i][0] += tr.vel[i][0] * dt;
                    pred[i][1] += tr.vel[i][1] * dt;
                }
            }
            let mut best = f64::INFINITY;
            let mut best_perm = &self.perms[0];
            for p in &self.perms {
                let mut cost = 0.0;
                for i in 0..n {
                    cost += dist2(at[p[i] as usize], pred[i]);
                }
                if cost < best {
                    best = cost;
                    best_perm = p;
                }
            }
            let worst = (0..n)
                .map(|i| dist2(at[best_perm[i] as usize], pred[i]))
                .fold(0.0, f64::max)
                .sqrt();
            if worst <= self.max_jump_px {
                for i in 0..n {
                    order[i] = best_perm[i] as usize;
                }
                self.update(t_nanos, at, &order, dt);
                return (order, Assigned::Tracked);
            }
            let how = Assigned::Reacquired(LostBecause::Jump);
            self.start(t_nanos, at, &mut order);
            return (order, how);
        }
        self.start(t_nanos, at, &mut order);
        (order, how)
    }

    fn start(&mut self, t_nanos: u64, at: &[[f64; 2]], order: &mut [usize; MAX_LEDS]) {
        let n = self.leds.min(at.len());
        let mut idx: [usize; MAX_LEDS] = std::array::from_fn(|i| i);
        idx[..n].sort_by(|&a, &b| {
            at[a][0]
                .total_cmp(&at[b][0])
                .then(at[a][1].total_cmp(&at[b][1]))
        });
        order[..n].copy_from_slice(&idx[..n]);
        let mut pos = [[0.0; 2]; MAX_LEDS];
        for i in 0..n {
            pos[i] = at[order[i]];
        }
        self.track = Some(Track {
            pos,
            vel: [[0.0; 2]; MAX_LEDS],
            has_vel: false,
            t_nanos,
        });
    }

    fn update(&mut self, t_nanos: u64, at: &[[f64; 2]], order: &[usize; MAX_LEDS], dt: f64) {
        let n = self.leds.min(at.len());
        let Some(tr) = &mut self.track else {
            return;
        };
        for i in 0..n {
            let new = at[order[i]];
            if dt > 0.0 {
                let v = [(new[0] - tr.pos[i][0]) / dt, (new[1] - tr.pos[i][1]) / dt];
                // Light smoothing: centroid noise must not make the
                // prediction jitter, a turn must still be followed.
                tr.vel[i] = if tr.has_vel {
                    [
                        0.5 * tr.vel[i][0] + 0.5 * v[0],
                        0.5 * tr.vel[i][1] + 0.5 * v[1],
                    ]
                } else {
                    v
                };
            }
            tr.pos[i] = new;
        }
        if dt > 0.0 {
            tr.has_vel = true;
        }
        tr.t_nanos = t_nanos;
    }
}

fn dist2(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

/// Every ordering of `0..n`.
fn permutations(n: usize) -> Vec<[u8; MAX_LEDS]> {
    fn go(
        k: usize,
        n: usize,
        cur: &mut [u8; MAX_LEDS],
        used: &mut [bool; MAX_LEDS],
        out: &mut Vec<[u8; MAX_LEDS]>,
    ) {
        if k == n {
            out.push(*cur);
            return;
        }
        for i in 0..n {
            if !used[i] {
                used[i] = true;
                cur[k] = i as u8;
                go(k + 1, n, cur, used, out);
                used[i] = false;
            }
        }
    }
    let mut out = Vec::new();
    go(0, n, &mut [0; MAX_LEDS], &mut [false; MAX_LEDS], &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn permutations_are_all_there() {
        assert_eq!(permutations(1).len(), 1);
        assert_eq!(permutations(2).len(), 2);
        assert_eq!(permutations(4).len(), 24);
        let mut p = permutations(3);
        p.sort();
        p.dedup();
        assert_eq!(p.len(), 6);
    }

    #[test]
    fn led_zero_is_the_leftmost_at_start() {
        let mut t = LedTracker::new(2, 40.0, 500 * MS);
        let (o, how) = t.assign(0, &[[200.0, 50.0], [100.0, 60.0]]);
        assert_eq!(how, Assigned::Started);
        assert_eq!(&o[..2], &[1, 0]);
        // Ties on u: the upper one first.
        let mut t = LedTracker::new(2, 40.0, 500 * MS);
        let (o, _) = t.assign(0, &[[100.0, 90.0], [100.0, 10.0]]);
        assert_eq!(&o[..2], &[1, 0]);
    }

    /// Two LEDs on a hand turning about the optical axis: after a half turn
    /// LED 0 is on the right; the leftmost rule would swap them, the
    /// tracker must not.
    #[test]
    fn identity_survives_a_full_turn() {
        let mut t = LedTracker::new(2, 40.0, 500 * MS);
        let (cx, cy, r) = (160.0, 120.0, 18.0);
        let mut first_led0 = None;
        for k in 0..240 {
            let a = std::f64::consts::TAU * k as f64 / 120.0; // 0.5 turn/s at 60 fps
            let led_a = [cx - r * a.cos(), cy - r * a.sin()];
            let led_b = [cx + r * a.cos(), cy + r * a.sin()];
            // Detections come in any order.
            let at = if k % 3 == 0 {
                [led_b, led_a]
            } else {
                [led_a, led_b]
            };
            let (o, how) = t.assign(k * 16_667 * 1000, &at);
            let led0 = at[o[0]];
            let is_a = dist2(led0, led_a) < 1e-9;
            match first_led0 {
                None => {
                    assert_eq!(how, Assigned::Started);
                    first_led0 = Some(is_a);
                }
                Some(want) => {
                    assert_eq!(how, Assigned::Tracked, "frame {k}");
                    assert_eq!(is_a, want, "LEDs swapped at frame {k}");
                }
            }
        }
    }

    /// The LEDs pass each other 4 px apart and merge into one blob for
    /// several frames (refused, so the tracker does not see them); the
    /// prediction carries each across. Without the velocity term, nearest
    /// to the last position would swap them.
    #[test]
    fn identity_survives_a_near_crossing_with_merged_frames() {
        let mut t = LedTracker::new(2, 40.0, 500 * MS);
        let speed = 2.0; // px per frame, towards each other
        let mut swapped = false;
        let mut started_a_left = None;
        for k in 0..80u64 {
            let x = 20.0 + speed * k as f64;
            let led_a = [x, 100.0];
            let led_b = [180.0 - speed * k as f64, 104.0];
            if (led_a[0] - led_b[0]).abs() < 10.0 {
                continue; // merged: the frame is refused for its blob count
            }
            let at = [led_b, led_a];
            let (o, how) = t.assign(k * 16_667 * 1000, &at);
            assert_ne!(how, Assigned::Reacquired(LostBecause::Jump), "frame {k}");
            let a_is_0 = dist2(at[o[0]], led_a) < 1e-9;
            match started_a_left {
                None => started_a_left = Some(a_is_0),
                Some(w) => swapped |= w != a_is_0,
            }
        }
        assert_eq!(started_a_left, Some(true), "A starts on the left");
        assert!(!swapped, "identities swapped at the crossing");
    }

    #[test]
    fn timeout_and_jump_restart_the_numbering() {
        let mut t = LedTracker::new(2, 20.0, 100 * MS);
        t.assign(0, &[[10.0, 10.0], [50.0, 10.0]]);
        t.assign(10 * MS, &[[11.0, 10.0], [51.0, 10.0]]);
        // Long gap: numbering starts again, left to right.
        let (o, how) = t.assign(500 * MS, &[[80.0, 10.0], [40.0, 10.0]]);
        assert_eq!(how, Assigned::Reacquired(LostBecause::Timeout));
        assert_eq!(&o[..2], &[1, 0]);
        // A jump far from both predictions.
        let (_, how) = t.assign(510 * MS, &[[200.0, 200.0], [40.0, 10.0]]);
        assert_eq!(how, Assigned::Reacquired(LostBecause::Jump));
        // And it tracks from there.
        let (_, how) = t.assign(520 * MS, &[[200.5, 200.0], [40.0, 10.5]]);
        assert_eq!(how, Assigned::Tracked);
    }

    #[test]
    fn four_leds_keep_their_numbers_through_a_turn() {
        let mut t = LedTracker::new(4, 30.0, 500 * MS);
        let pts = |a: f64| -> [[f64; 2]; 4] {
            std::array::from_fn(|i| {
                let b = a + i as f64 * std::f64::consts::FRAC_PI_2;
                [100.0 + 25.0 * b.cos(), 100.0 + 25.0 * b.sin()]
            })
        };
        let (o0, _) = t.assign(0, &pts(0.1));
        let phys0: Vec<usize> = o0[..4].to_vec();
        for k in 1..200u64 {
            let p = pts(0.1 + 0.03 * k as f64);
            // Shuffle the detection order.
            let s = [
                p[(k as usize) % 4],
                p[(k as usize + 1) % 4],
                p[(k as usize + 2) % 4],
                p[(k as usize + 3) % 4],
            ];
            let (o, how) = t.assign(k * 16 * MS, &s);
            assert_eq!(how, Assigned::Tracked);
            for led in 0..4 {
                // Which physical point is LED `led` now?
                let phys = (0..4).find(|&j| dist2(s[o[led]], p[j]) < 1e-9).unwrap();
                assert_eq!(phys, phys0[led], "frame {k} led {led}");
            }
        }
    }
}
