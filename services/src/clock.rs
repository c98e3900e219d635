//! The system's `CLOCK_MONOTONIC` as a [`teleop::time::Clock`], absolute-deadline sleeping,
//! and a periodic timer for fixed-rate loops.
//!
//! All stamps on the robot PC come from here, so they compare across processes. Nothing here
//! allocates.

use teleop::time::{Clock, NS_PER_S};

/// `CLOCK_MONOTONIC` now, ns.
#[inline]
pub fn monotonic_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    ts.tv_sec * NS_PER_S + ts.tv_nsec
}

/// The system's monotonic clock.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    #[inline]
    fn now_ns(&self) -> i64 {
        monotonic_ns()
    }
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (returns at once if it has passed).
/// Uses `clock_nanosleep(TIMER_ABSTIME)`, so a signal that interrupts the sleep does not shift
/// the deadline: the sleep is simply resumed.
pub fn sleep_until_ns(deadline_ns: i64) {
    let deadline_ns = deadline_ns.max(0);
    let ts = libc::timespec {
        tv_sec: deadline_ns / NS_PER_S,
        tv_nsec: deadline_ns % NS_PER_S,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        match rc {
            0 => return,
            libc::EINTR => continue,
            other => panic!("clock_nanosleep failed with error {other} for {deadline_ns} ns"),
        }
    }
}

/// One wake-up of a [`PeriodicTimer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Tick number, counting skipped deadlines too.
    pub index: u64,
    /// The deadline this tick was scheduled for, ns.
    pub deadline_ns: i64,
    /// When the thread actually woke, ns.
    pub woke_ns: i64,
    /// `woke_ns − deadline_ns`, ≥ 0.
    pub lateness_ns: i64,
    /// Deadlines skipped since the previous tick because the loop overran (0 normally).
    pub missed: u64,
}

/// A fixed-rate loop timer on absolute deadlines: deadline k = first + k·period, so sleep
/// jitter never accumulates. Overrun policy: when a tick wakes after the following deadline
/// has already passed, the missed deadlines are skipped (counted in [`Tick::missed`]) rather
/// than run back to back, so the loop never bursts to catch up.
#[derive(Debug, Clone)]
pub struct PeriodicTimer {
    period_ns: i64,
    next_deadline_ns: i64,
    next_index: u64,
}

impl PeriodicTimer {
    /// A timer whose first deadline is `first_deadline_ns`.
    pub fn new(period_ns: i64, first_deadline_ns: i64) -> Self {
        assert!(period_ns > 0, "period must be positive, got {period_ns} ns");
        Self {
            period_ns,
            next_deadline_ns: first_deadline_ns,
            next_index: 0,
        }
    }

    /// The period, ns.
    pub fn period_ns(&self) -> i64 {
        self.period_ns
    }

    /// The next deadline, ns.
    pub fn next_deadline_ns(&self) -> i64 {
        self.next_deadline_ns
    }

    /// Sleeps until the next deadline and returns the tick.
    pub fn wait(&mut self) -> Tick {
        sleep_until_ns(self.next_deadline_ns);
        self.advance(monotonic_ns())
    }

    /// Accounts a wake-up at `woke_ns` for the pending deadline and schedules the next one.
    /// Split from [`PeriodicTimer::wait`] so the overrun policy is testable without sleeping.
    pub fn advance(&mut self, woke_ns: i64) -> Tick {
        let deadline_ns = self.next_deadline_ns;
        let index = self.next_index;
        let lateness_ns = (woke_ns - deadline_ns).max(0);
        // Deadlines after this one that have already passed are skipped.
        let missed = u64::try_from(lateness_ns / self.period_ns).unwrap_or(0);
        let steps = missed + 1;
        self.next_deadline_ns = deadline_ns + self.period_ns * steps as i64;
        self.next_index = index + steps;
        Tick {
            index,
            deadline_ns,
            woke_ns,
            lateness_ns,
            missed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_never_goes_back() {
        let c = MonotonicClock;
        let mut last = c.now_ns();
        assert!(last > 0);
        for _ in 0..1000 {
            let t = c.now_ns();
            assert!(t >= last);
            last = t;
        }
    }

    #[test]
    fn sleep_until_reaches_the_deadline() {
        let deadline = monotonic_ns() + 5_000_000;
        sleep_until_ns(deadline);
        assert!(monotonic_ns() >= deadline);
    }

    #[test]
    fn sleep_until_past_deadline_returns_at_once() {
        let t0 = monotonic_ns();
        sleep_until_ns(t0 - 1_000_000_000);
        sleep_until_ns(-5);
        assert!(monotonic_ns() - t0 < 50_000_000);
    }

    #[test]
    fn sleep_until_survives_signals() {
        // SIGWINCH is ignored by default, so delivering it only interrupts the syscall.
        extern "C" fn noop(_: libc::c_int) {}
        // SAFETY: installs a handler that does nothing, without SA_RESTART, so the sleep
        // really sees EINTR.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = noop as *const () as usize;
            libc::sigaction(libc::SIGWINCH, &sa, std::ptr::null_mut());
        }
        // SAFETY: pthread_self is always valid.
        let me = unsafe { libc::pthread_self() } as usize;
        let deadline = monotonic_ns() + 60_000_000;
        let kicker = std::thread::spawn(move || {
            for _ in 0..5 {
                std::thread::sleep(std::time::Duration::from_millis(5));
                // SAFETY: `me` is the sleeping test thread, alive until join below.
                unsafe { libc::pthread_kill(me as libc::pthread_t, libc::SIGWINCH) };
            }
        });
        sleep_until_ns(deadline);
        assert!(monotonic_ns() >= deadline);
        kicker.join().unwrap();
    }

    #[test]
    fn timer_on_time_has_no_lateness_or_misses() {
        let mut t = PeriodicTimer::new(50, 1000);
        let a = t.advance(1000);
        assert_eq!(
            (a.index, a.deadline_ns, a.lateness_ns, a.missed),
            (0, 1000, 0, 0)
        );
        let b = t.advance(1010);
        assert_eq!(
            (b.index, b.deadline_ns, b.lateness_ns, b.missed),
            (1, 1050, 0, 0)
        );
        let c = t.advance(1107);
        assert_eq!(
            (c.index, c.deadline_ns, c.lateness_ns, c.missed),
            (2, 1100, 7, 0)
        );
        assert_eq!(t.next_deadline_ns(), 1150);
    }

    #[test]
    fn timer_overrun_skips_missed_deadlines_without_burst() {
        let mut t = PeriodicTimer::new(50, 0);
        t.advance(0);
        // Woke at 180 for the deadline at 50: deadlines 100 and 150 have passed too.
        let k = t.advance(180);
        assert_eq!((k.deadline_ns, k.lateness_ns, k.missed), (50, 130, 2));
        assert_eq!(t.next_deadline_ns(), 200);
        let n = t.advance(200);
        assert_eq!((n.index, n.missed), (4, 0));
    }

    #[test]
    fn timer_wait_sleeps_on_absolute_deadlines() {
        let start = monotonic_ns() + 1_000_000;
        let mut t = PeriodicTimer::new(2_000_000, start);
        for k in 0..5 {
            let tick = t.wait();
            assert!(tick.woke_ns >= tick.deadline_ns);
            assert_eq!(tick.deadline_ns, start + (tick.index as i64) * 2_000_000);
            assert!(tick.index >= k);
        }
    }
}
