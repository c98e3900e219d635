//! The contract between Yonder's remote-site processes: every message that crosses iceoryx2
//! shared memory, its topic name and its port limits (QoS).
//!
//! Rules every type here follows, because two processes built at different times must agree
//! on every byte:
//! - `#[repr(C)]`, explicitly sized fields only (`u8`..`u64`, `i64`, `f64`), explicit `_pad`
//!   fields so that there is no implicit padding (checked at compile time by the crate's
//!   `message!` macro);
//! - a version in the Rust name (`VisionPoseV1`) and in the iceoryx2 type name
//!   (`yonder::v1::VisionPose`): a layout change is a new type with a new version, and
//!   iceoryx2 refuses to connect ports of different versions;
//! - every message starts with the common [`Header`].
//!
//! Stamps are `CLOCK_MONOTONIC` nanoseconds of the robot PC unless a field says otherwise.
//! Local stamps are `u64` (the monotonic clock is never negative); estimates that can be
//! negative, or that mix two clocks, are `i64`.
//!
//! This crate must never do I/O, read a clock or depend on anything but iceoryx2's derive.

#[macro_use]
mod macros;
pub mod fixed_str;
pub mod messages;
pub mod topics;

pub use fixed_str::{read_fixed_str, write_fixed_str};
pub use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
pub use messages::*;
pub use topics::*;

use iceoryx2_bb_derive_macros::ZeroCopySend;

/// Every message's first field. `origin_ns` is when the data it carries was captured or
/// created (so data age = now − `origin_ns`); `publish_ns` is when it was handed to iceoryx2
/// (so transport latency = receive − `publish_ns`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("yonder::v1::Header")]
pub struct Header {
    /// Per-publisher sequence number, starting at 0 and incremented by one per publish; a
    /// subscriber counts every skipped number as lost.
    pub seq: u64,
    /// `CLOCK_MONOTONIC` ns when the publisher sent the sample.
    pub publish_ns: u64,
    /// `CLOCK_MONOTONIC` ns when the carried data was captured or created.
    pub origin_ns: u64,
}

const _: () = assert!(core::mem::size_of::<Header>() == 24);

/// A message that starts with a [`Header`] and can cross iceoryx2 shared memory.
///
/// Implemented by every topic's message type; the IPC shell uses it to stamp and check
/// headers without knowing the payload.
pub trait HasHeader: Copy + core::fmt::Debug + ZeroCopySend + 'static {
    /// The versioned iceoryx2 type name, identical to the `#[type_name]` attribute (a test
    /// checks that), readable without `unsafe`.
    const TYPE_NAME: &'static str;
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, for the publisher to stamp.
    fn header_mut(&mut self) -> &mut Header;
}

/// A monotonic stamp from the `i64` event-time domain of `teleop::time` as a wire stamp.
/// Negative values (never produced by `CLOCK_MONOTONIC`) saturate to 0.
#[inline]
pub fn stamp_u64(ns: i64) -> u64 {
    u64::try_from(ns).unwrap_or(0)
}

/// A wire stamp in the `i64` event-time domain of `teleop::time`. Values above `i64::MAX`
/// (292 years of uptime) saturate.
#[inline]
pub fn stamp_i64(ns: u64) -> i64 {
    i64::try_from(ns).unwrap_or(i64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_layout_is_three_u64() {
        assert_eq!(core::mem::size_of::<Header>(), 24);
        assert_eq!(core::mem::align_of::<Header>(), 8);
        assert_eq!(core::mem::offset_of!(Header, seq), 0);
        assert_eq!(core::mem::offset_of!(Header, publish_ns), 8);
        assert_eq!(core::mem::offset_of!(Header, origin_ns), 16);
    }

    #[test]
    fn stamps_convert_and_saturate() {
        assert_eq!(stamp_u64(5), 5);
        assert_eq!(stamp_u64(-5), 0);
        assert_eq!(stamp_i64(7), 7);
        assert_eq!(stamp_i64(u64::MAX), i64::MAX);
    }
}
