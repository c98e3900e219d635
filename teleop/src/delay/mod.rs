//! The internet delay models of spec §3 (thesis Section 4.3), one direction of the link at a
//! time: the measured statistics of Tables 4.2/4.3 with their shifted log-normal fits, the
//! synthetic delay of §3.3 [A-2] (bursts on top of a base profile, a correlated two-state
//! model, trace replay), Bernoulli loss and TCP-like in-order delivery.
//!
//! Two users ask the same question, "a packet sent at `send_ns`: when does it arrive, or is it
//! lost?": the deterministic simulation (in-memory links) and the user-space UDP link emulator
//! (`yonder netem`), which holds each datagram until the arrival time [`Link::send`] returns.
//!
//! * [`spec`]: the serde description of a link (a TOML table in scenario files) and its
//!   validation; the thesis's tables and fits.
//! * [`link`]: [`Link`], the seeded runtime state of one direction. Pure and deterministic; no
//!   allocation after [`Link::new`].
//! * [`trace`]: delay traces (`t_s,delay_ms` CSV) for replay.
//!
//! This module must never read a clock, touch a file or socket, log, or allocate in `send`.
//! Times are `i64` nanoseconds on the caller's clock; delays in the specs are ms.

pub mod link;
pub mod spec;
pub mod trace;

pub use crate::stats::DelayStats;
pub use link::{Link, LinkCounters, SendOutcome};
pub use spec::{
    BurstShape, BurstSpec, DelayModelSpec, Delivery, LinkSpec, LogNormalSpec, MAX_DELAY_MS,
    MAX_TIME_S, OutageDirection, OutageMode, OutageSpec, Profile, TraceIndex,
    fit_shifted_lognormal,
};
pub use trace::{TraceError, TraceSample, parse_trace_csv};

/// Stream of the local→remote direction in [`stream_seed`].
pub const LOCAL_TO_REMOTE_STREAM: u64 = 1;
/// Stream of the remote→local direction in [`stream_seed`].
pub const REMOTE_TO_LOCAL_STREAM: u64 = 2;

/// SplitMix64: the seed of random stream `stream` derived from a scenario's seed. The
/// simulation, the link emulator and the injector all seed their links with it, so that one
/// scenario and seed draw the same delays everywhere.
pub fn stream_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
