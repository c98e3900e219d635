//! Macros that keep the wire layout honest. They only generate code at compile time.

/// Defines a wire struct and asserts at compile time that its size is exactly the sum of its
/// fields' sizes, i.e. that `#[repr(C)]` inserted no implicit padding (padding bytes would be
/// uninitialised in shared memory and would silently change with field order).
macro_rules! message {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        pub struct $name {
            $( $(#[$fmeta])* pub $field : $ty ),*
        }

        const _: () = assert!(
            core::mem::size_of::<$name>() == 0 $( + core::mem::size_of::<$ty>() )*,
            concat!(stringify!($name), " has implicit padding: add explicit _pad fields"),
        );
    };
}

/// Implements [`crate::HasHeader`] for a message whose first field is `header`.
macro_rules! has_header {
    ($name:ident, $type_name:literal) => {
        impl $crate::HasHeader for $name {
            const TYPE_NAME: &'static str = $type_name;
            #[inline]
            fn header(&self) -> &$crate::Header {
                &self.header
            }
            #[inline]
            fn header_mut(&mut self) -> &mut $crate::Header {
                &mut self.header
            }
        }
    };
}
