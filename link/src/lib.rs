//! Yonder's internet link between the operator PC and the robot PC, as pure protocol code
//! (format and rationale: `docs/wire-protocol.md`):
//!
//! * [`wire`]: the datagram format, version 2; stateless `seal` / `open` of transport datagrams.
//! * [`handshake`]: Noise IKpsk2 (WireGuard's handshake) with its MACs and cookie replies.
//! * [`session`]: one session's keys, counters and replay window ([`replay`]).
//! * [`robot`]: the robot's end: allow list, handshakes, sessions, floods.
//! * [`operator`]: the operator's end: when to hand-shake, the robot's answers, sessions.
//! * [`ratelimit`]: token buckets. [`stats`]: [`DropReason`] and the receive counters.
//! * [`clocksync`]: the four-stamp offset and RTT estimator.
//! * [`keys`]: key pairs, the pre-shared key, their files, fingerprints.
//! * [`params`]: the configuration's parameters. [`fuzz`]: the checks of the fuzz targets.
//!
//! It must never open a socket, read a clock or allocate on the per-datagram path after a
//! handshake: the gateway and the operator own the sockets and the clocks and pass times in.
//! It must never print, log or format key material.

#![forbid(unsafe_code)]

pub mod clocksync;
pub mod fuzz;
pub mod handshake;
pub mod keys;
pub mod operator;
pub mod params;
pub mod ratelimit;
pub mod replay;
pub mod robot;
pub mod session;
pub mod stats;
pub mod wire;

pub use clocksync::{ClockSync, ClockSyncCounters, SampleOutcome};
pub use keys::{Fingerprint, KeyFileError, Psk, PublicKey, SecretKey};
pub use operator::{OperatorEvent, OperatorLink, Phase};
pub use params::{ClockSyncParams, LinkParams, RateLimitParams, SessionParams};
pub use robot::{OperatorEntry, PeerId, PeerInfo, RobotEvent, RobotLink, SessionStart};
pub use stats::{DropReason, RxCounters};
pub use wire::{Decoded, Direction, Message, MessageType};
