//! Fuzz target: any bytes through the link's transport receive path, as a datagram and as the
//! plaintext of one sealed with the fuzz session's keys. Never a panic; a datagram that opens
//! is canonical and accepted once (`link::fuzz::transport` has the properties). The keys are
//! the golden transport keys of the wire tests, so the seeds in `corpus/decode/` (the golden
//! datagrams and their plaintexts) get past the tag. Depends on the `link` crate only.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = link::fuzz::transport(data);
});
