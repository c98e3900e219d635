//! The one place that turns Yonder's configuration into operating-system settings.
//!
//! [`rt`] applies a service's real-time settings (scheduling policy and priority, CPU
//! affinity, locked memory, `/dev/cpu_dma_latency`) and verifies each by reading it back.
//! The stack-wide TOML configuration will live here too.
//!
//! This crate must never run a service loop or talk to another process; it only configures
//! the calling thread and process.

pub mod rt;

pub use rt::{
    CPU_DMA_LATENCY_PATH, CpuDmaLatencyGuard, PolicyReadBack, RtError, RtReport, RtSettings,
    SchedPolicy, apply, read_affinity, read_policy,
};
