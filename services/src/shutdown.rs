//! Cooperative shutdown: a [`Shutdown`] handle that loops poll once per iteration, triggered
//! by SIGINT/SIGTERM or, in tests, by [`Shutdown::trigger`].
//!
//! Why not just iceoryx2's own handling: iceoryx2 0.10 keeps a process-wide `SignalHandler`
//! singleton, created lazily the first time a node or WaitSet waits (`Node::wait`,
//! `WaitSet::wait_and_process*`) or a zero-filled shared-memory segment is created. On
//! creation it installs its own handler for SIGINT, SIGTERM and the other non-fatal signals,
//! *replacing without chaining* whatever was installed, and that handler only records the
//! signal for `Node::wait`/`WaitSet`. So a handler installed before that moment silently stops
//! working, and a loop that sleeps in `clock_nanosleep` never learns of Ctrl-C (the
//! replacement is pinned by a test in `tests/ipc_processes.rs`). [`Shutdown::install_signal_handlers`] creates the singleton
//! first and then registers ours on top; signal-hook chains to the previous handler, so both
//! see every signal: our flag for `clock_nanosleep` loops, iceoryx2's record for
//! `Node::wait`/`WaitSet` users.
//!
//! A second SIGINT/SIGTERM while shutdown is already requested exits the process at once with
//! status 130 (SIGINT) or 143 (SIGTERM), for a loop that is stuck.
//!
//! SIGHUP requests shutdown too, but any number of them only sets the flag: it is what a
//! launcher's child gets when the launcher dies (`PR_SET_PDEATHSIG`), and Linux sends that
//! signal again each time the child is handed to another of the dying launcher's threads, so a
//! "second one exits at once" rule would cut every clean shutdown short.
//!
//! This module must never do more inside a signal handler than store to an atomic flag.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Why signal handlers could not be installed.
#[derive(Debug, thiserror::Error)]
pub enum ShutdownError {
    /// Registering a handler for the named signal failed.
    #[error("installing the {signal} handler failed: {source}")]
    Register {
        /// Signal name.
        signal: &'static str,
        /// OS error.
        source: std::io::Error,
    },
}

/// A shutdown request shared by everything that must stop: cheap to clone, polled with
/// [`Shutdown::is_requested`] (one relaxed atomic load), never global.
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    flag: Arc<AtomicBool>,
}

impl Shutdown {
    /// A handle that only [`Shutdown::trigger`] sets (tests, or a service's own logic).
    pub fn new() -> Self {
        Self::default()
    }

    /// A handle set by SIGINT, SIGTERM and SIGHUP. Call once, in `main`, before opening the
    /// bus.
    pub fn install_signal_handlers() -> Result<Self, ShutdownError> {
        // Initialise iceoryx2's signal singleton now, so that it cannot later overwrite the
        // handlers registered below (see the module documentation). The returned value (a
        // signal seen so far) is irrelevant at start-up.
        let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();

        let s = Self::new();
        for (signal, name, status) in [
            (signal_hook::consts::SIGINT, "SIGINT", 130),
            (signal_hook::consts::SIGTERM, "SIGTERM", 143),
        ] {
            let err = |source| ShutdownError::Register {
                signal: name,
                source,
            };
            // Registered first, so it sees the flag as it was before this signal set it.
            signal_hook::flag::register_conditional_shutdown(signal, status, Arc::clone(&s.flag))
                .map_err(err)?;
            signal_hook::flag::register(signal, Arc::clone(&s.flag)).map_err(err)?;
        }
        signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(&s.flag)).map_err(
            |source| ShutdownError::Register {
                signal: "SIGHUP",
                source,
            },
        )?;
        Ok(s)
    }

    /// Requests shutdown.
    pub fn trigger(&self) {
        self.flag.store(true, Ordering::Relaxed);
    }

    /// Whether shutdown was requested.
    #[inline]
    pub fn is_requested(&self) -> bool {
        self.flag.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shutdown_trigger_is_seen_by_every_clone() {
        let s = Shutdown::new();
        let c = s.clone();
        assert!(!c.is_requested());
        s.trigger();
        assert!(c.is_requested());
        assert!(!Shutdown::new().is_requested());
    }

    #[test]
    fn shutdown_trigger_crosses_threads() {
        let s = Shutdown::new();
        let c = s.clone();
        let h = std::thread::spawn(move || {
            let mut spins = 0u64;
            while !c.is_requested() {
                std::thread::sleep(std::time::Duration::from_millis(1));
                spins += 1;
                assert!(spins < 10_000, "shutdown never seen");
            }
        });
        s.trigger();
        h.join().unwrap();
    }
}
