//! Short names in fixed-size, NUL-padded byte arrays, so that messages stay `Copy` and fixed
//! size. Never allocates.

/// Writes `s` into `dst`, NUL-padded. A string longer than `N` bytes is cut at the last char
/// boundary that fits; returns `false` when it was cut.
pub fn write_fixed_str<const N: usize>(dst: &mut [u8; N], s: &str) -> bool {
    let mut len = s.len().min(N);
    while !s.is_char_boundary(len) {
        len -= 1;
    }
    dst[..len].copy_from_slice(&s.as_bytes()[..len]);
    dst[len..].fill(0);
    len == s.len()
}

/// Reads the string in `src` up to the first NUL. Bytes that are not UTF-8 (a corrupt or
/// foreign writer) end the string at the last valid character.
pub fn read_fixed_str<const N: usize>(src: &[u8; N]) -> &str {
    let len = src.iter().position(|&b| b == 0).unwrap_or(N);
    match core::str::from_utf8(&src[..len]) {
        Ok(s) => s,
        Err(e) => core::str::from_utf8(&src[..e.valid_up_to()]).unwrap_or(""),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_str_short_round_trips_and_pads() {
        let mut b = [0xffu8; 8];
        assert!(write_fixed_str(&mut b, "ctl"));
        assert_eq!(&b, b"ctl\0\0\0\0\0");
        assert_eq!(read_fixed_str(&b), "ctl");
    }

    #[test]
    fn fixed_str_exact_length_has_no_nul() {
        let mut b = [0u8; 4];
        assert!(write_fixed_str(&mut b, "abcd"));
        assert_eq!(read_fixed_str(&b), "abcd");
    }

    #[test]
    fn fixed_str_too_long_is_cut_on_char_boundary() {
        let mut b = [0u8; 4];
        // "aé€" is 1 + 2 + 3 bytes: only "aé" (3 bytes) fits in 4.
        assert!(!write_fixed_str(&mut b, "aé€"));
        assert_eq!(read_fixed_str(&b), "aé");
        assert_eq!(b[3], 0);
    }

    #[test]
    fn fixed_str_invalid_utf8_reads_valid_prefix() {
        let b = [b'o', b'k', 0xff, b'x'];
        assert_eq!(read_fixed_str(&b), "ok");
    }
}
