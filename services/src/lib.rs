//! Yonder's processes and tools as one multi-call binary (`yonder <subcommand>`): thin shells
//! that bind the pure `teleop` core to files, shared memory, serial ports and sockets.
//!
//! The shell shared by the services: iceoryx2 wiring ([`bus`]), the monotonic clock and
//! absolute-deadline sleeping ([`clock`]), health reporting and latency histograms ([`health`])
//! and signal-driven shutdown ([`shutdown`]); the stack configuration's bridge to them
//! ([`stack`]); systemd readiness and watchdog ([`sd_notify`]).
//!
//! The tools: `yonder config check` ([`config_cmd`]), the supervising launcher `yonder
//! launch` ([`launch`]), the live monitor `yonder stats` ([`stats`]), and recording, replay and
//! the live Foxglove view ([`recording`]); what they print goes through [`output`], so a closed
//! pipe never fails them. The checks of the fuzz targets and the hostile-input test
//! ([`fuzzing`]); headless Chromium for the browser console's tests and benchmark
//! ([`browser`]).
//!
//! Services are thin: read inputs from the bus, call a pure `teleop` step, publish outputs,
//! record timing. Everything that can allocate or fail for configuration reasons happens at
//! start-up (`Bus::open`, `publisher`, `subscriber`, `HealthReporter::new`); the per-tick
//! calls (`Sub::latest`, `Sub::drain`, `LoopStats::record`, `HealthReporter::tick`,
//! `Watchdog::tick`) do not allocate, and `Pub::publish` allocates only the one 48-byte block
//! iceoryx2 0.10 boxes per loan (freed at send), as `tests/no_alloc.rs` pins.
//!
//! This library must never contain a service's algorithm (that is `teleop`), and never turns
//! configuration into OS settings itself (that is `rt-config`).

pub mod browser;
pub mod bus;
pub mod clock;
pub mod config_cmd;
pub mod demo;
pub mod experiment;
pub mod fuzzing;
pub mod health;
pub mod inject;
pub mod keygen;
pub mod launch;
pub mod logging;
pub mod netem;
pub mod operator;
pub mod output;
pub mod plot;
pub mod recording;
pub mod run;
pub mod scenario_io;
pub mod sd_notify;
pub mod serial;
pub mod shutdown;
pub mod stack;
pub mod stack_claim;
pub mod stats;
#[cfg(test)]
pub(crate) mod test_support;

/// The internet link's protocol (the `link` crate), under the name the services always used.
pub use ::link;

pub use bus::{Bus, BusConfig, BusError, PortError, Pub, PublishError, Sub};
pub use clock::{MonotonicClock, PeriodicTimer, Tick, monotonic_ns, sleep_until_ns};
pub use health::{HealthConfig, HealthReporter, LoopStats, PortStats};
pub use sd_notify::Watchdog;
pub use shutdown::Shutdown;
