//! The one place that turns Yonder's configuration into operating-system settings.
//!
//! [`rt`] applies a service's real-time settings (scheduling policy and priority, CPU
//! affinity, locked memory, `/dev/cpu_dma_latency`) and verifies each by reading it back.
//! [`config`] is the stack-wide TOML configuration: one file for every service, validated
//! into a [`StackConfig`] that cannot be built otherwise; [`link`] and [`serial`] hold the
//! parameter types of the internet link and of the robot PC's serial links. [`files`] reads
//! every file a configuration or a command line names: regular files only, size-limited.
//!
//! This crate must never run a service loop or talk to another process; it only reads
//! configuration files and configures the calling thread and process.

pub mod config;
pub mod files;
pub mod link;
pub mod rt;
pub mod serial;

pub use config::{
    AcquisitionSection, ConfigError, ConfigFiles, DiskFiles, GatewaySection, RecordSection,
    ServiceKind, StackConfig, StackFile,
};

pub use files::{FileKind, ReadFileError, read_text};

pub use rt::{
    CPU_DMA_LATENCY_PATH, CpuDmaLatencyGuard, PolicyReadBack, RtError, RtReport, RtSettings,
    SchedPolicy, apply, read_affinity, read_policy,
};
