//! The one clock every trackbus process reads.
//!
//! All stamps are `u64` nanoseconds of `CLOCK_MONOTONIC` on the host that took
//! them. Every process on one machine reads the same clock, so a stamp taken
//! in a driver can be subtracted from one taken in a renderer. Stamps never go
//! across hosts unchanged: a bridge rewrites them and sets [`ClockDomain`].

/// Nanoseconds of `CLOCK_MONOTONIC`. Never goes backwards; not wall time.
///
/// Reads the vDSO clock: no system call on Linux.
#[inline]
pub fn now_nanos() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_MONOTONIC always exists
    // on the platforms trackbus supports; clock_gettime cannot fail for it.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// Which clock a set of stamps is in.
///
/// `LOCAL` means this host's `CLOCK_MONOTONIC`; a cross-host bridge writes the
/// id of the host whose clock it translated from, after rewriting the stamps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockDomain(pub u32);

impl ClockDomain {
    /// This host's `CLOCK_MONOTONIC`.
    pub const LOCAL: ClockDomain = ClockDomain(0);

    /// The domain of the host named `host` as bridges name it: a 32-bit
    /// FNV-1a hash of the name, never 0 (`LOCAL`). Every bridge computes
    /// the same domain for the same host name.
    pub fn of_host(host: &str) -> ClockDomain {
        let mut h: u32 = 0x811c_9dc5;
        for b in host.as_bytes() {
            h ^= u32::from(*b);
            h = h.wrapping_mul(0x0100_0193);
        }
        ClockDomain(if h == 0 { 1 } else { h })
    }

    /// True for stamps that came from another host (through a bridge).
    pub fn is_remote(self) -> bool {
        self.0 != 0
    }
}

/// Nanoseconds between two stamps, saturating at zero when `later` is not later.
#[inline]
pub fn elapsed_nanos(earlier: u64, later: u64) -> u64 {
    later.saturating_sub(earlier)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_and_moves() {
        let a = now_nanos();
        let mut b = now_nanos();
        while b == a {
            b = now_nanos();
        }
        assert!(b > a);
        assert!(a > 0);
    }

    #[test]
    fn elapsed_saturates() {
        assert_eq!(elapsed_nanos(10, 25), 15);
        assert_eq!(elapsed_nanos(25, 10), 0);
    }
}
