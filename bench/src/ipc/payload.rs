//! The benchmark's messages: Yonder's common header, a tag the echo peer returns, and filler
//! up to exactly 64 B or 4 KiB. Bench-only type names (`yonder::bench::v1::…`), so no
//! production topic can ever open them.

use iceoryx2::prelude::*;
use ipc_types::{HasHeader, Header};

/// The tag that tells an echo peer to exit instead of answering.
pub const STOP_TAG: u64 = u64::MAX;

/// A benchmark message: `#[repr(C)]`, starts with the common header, carries a tag.
pub trait BenchPayload: HasHeader {
    /// Bytes, header included.
    const SIZE: usize;
    /// A message carrying `tag`, zero elsewhere.
    fn with_tag(tag: u64) -> Self;
    fn tag(&self) -> u64;
}

/// 64 bytes: header (24) + tag (8) + 32 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("yonder::bench::v1::Payload64")]
pub struct Payload64 {
    pub header: Header,
    pub tag: u64,
    pub data: [u8; 32],
}

/// 4096 bytes: header (24) + tag (8) + 4064 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("yonder::bench::v1::Payload4K")]
pub struct Payload4K {
    pub header: Header,
    pub tag: u64,
    pub data: [u8; 4064],
}

const _: () = assert!(core::mem::size_of::<Payload64>() == 64);
const _: () = assert!(core::mem::size_of::<Payload4K>() == 4096);

macro_rules! bench_payload {
    ($name:ident, $type_name:literal) => {
        impl HasHeader for $name {
            const TYPE_NAME: &'static str = $type_name;
            #[inline]
            fn header(&self) -> &Header {
                &self.header
            }
            #[inline]
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }

        impl BenchPayload for $name {
            const SIZE: usize = core::mem::size_of::<$name>();
            #[inline]
            fn with_tag(tag: u64) -> Self {
                Self {
                    header: Header::default(),
                    tag,
                    data: [0; core::mem::size_of::<$name>() - 32],
                }
            }
            #[inline]
            fn tag(&self) -> u64 {
                self.tag
            }
        }
    };
}

bench_payload!(Payload64, "yonder::bench::v1::Payload64");
bench_payload!(Payload4K, "yonder::bench::v1::Payload4K");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_are_exactly_64_and_4096_bytes_with_tag_after_header() {
        assert_eq!(Payload64::SIZE, 64);
        assert_eq!(Payload4K::SIZE, 4096);
        assert_eq!(core::mem::offset_of!(Payload64, tag), 24);
        assert_eq!(core::mem::offset_of!(Payload4K, tag), 24);
        assert_eq!(Payload4K::with_tag(7).tag(), 7);
    }

    #[test]
    fn type_names_match_the_iceoryx2_attribute() {
        // SAFETY: type_name only reads a static string.
        unsafe {
            assert_eq!(Payload64::type_name(), Payload64::TYPE_NAME);
            assert_eq!(Payload4K::type_name(), Payload4K::TYPE_NAME);
        }
    }
}
