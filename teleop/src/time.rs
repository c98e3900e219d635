//! Time on one monotonic clock, in integer nanoseconds so that event arithmetic is exact
//! (the Command Filter's closed form o_k = max(a_k, o_{k−1}) + T holds bit for bit).

/// Nanoseconds per second.
pub const NS_PER_S: i64 = 1_000_000_000;

/// A source of monotonic time. Services read the system's `CLOCK_MONOTONIC`; the simulation
/// and the tests use [`ManualClock`]. Nothing in this crate reads time by itself.
pub trait Clock {
    /// Monotonic nanoseconds.
    fn now_ns(&self) -> i64;
}

/// A clock that moves only when told to.
#[derive(Debug, Default, Clone)]
pub struct ManualClock {
    now_ns: std::cell::Cell<i64>,
}

impl ManualClock {
    pub fn new(start_ns: i64) -> Self {
        Self {
            now_ns: std::cell::Cell::new(start_ns),
        }
    }

    pub fn set_ns(&self, t: i64) {
        self.now_ns.set(t);
    }

    pub fn advance_ns(&self, dt: i64) {
        self.now_ns.set(self.now_ns.get() + dt);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> i64 {
        self.now_ns.get()
    }
}

/// Seconds to nanoseconds, rounded to the nearest nanosecond.
#[inline]
pub fn s_to_ns(s: f64) -> i64 {
    (s * NS_PER_S as f64).round() as i64
}

/// Nanoseconds to seconds.
#[inline]
pub fn ns_to_s(ns: i64) -> f64 {
    ns as f64 / NS_PER_S as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip_common_periods() {
        assert_eq!(s_to_ns(0.4), 400_000_000);
        assert_eq!(s_to_ns(0.05), 50_000_000);
        assert_eq!(ns_to_s(400_000_000), 0.4);
    }

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(5);
        assert_eq!(c.now_ns(), 5);
        c.advance_ns(10);
        assert_eq!(c.now_ns(), 15);
    }
}
